"""recon.rotations (numpy) against scipy's Rotation, and recon.rotations_nb (numba) against both.

Reference: scipy.spatial.transform.Rotation, an independent implementation with the same
scalar-last convention (``Rotation.from_quat(q).apply(v)``).
"""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation as R

from recon import rotations as rot
from recon import rotations_nb as nb

TOL = 1e-12  # dimensionless (unit vectors, matrix entries)


@pytest.fixture(scope="module")
def sample():
    rng = np.random.default_rng(7)
    q = R.random(200, random_state=1).as_quat()
    p = R.random(200, random_state=2).as_quat()
    v = rng.normal(size=(200, 3))
    return q, p, v


def test_rotate_matrix_product_match_scipy(sample):
    q, p, v = sample
    assert np.abs(rot.quat_rotate(q, v) - R.from_quat(q).apply(v)).max() < TOL * 10
    assert np.abs(rot.quat_to_dcm(q) - R.from_quat(q).as_matrix()).max() < TOL
    comp = (R.from_quat(p) * R.from_quat(q)).apply(v)
    assert np.abs(rot.quat_rotate(rot.quat_multiply(p, q), v) - comp).max() < TOL * 10


def test_dcm_to_quat_round_trip_including_180_degrees(sample):
    q, _, _ = sample
    assert rot.quat_angle_rad(rot.dcm_to_quat(rot.quat_to_dcm(q)), q).max() < 1e-14
    # rotations by pi (where dividing by w fails): Shepperd's choice keeps them exact
    for rv in ([np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi], [np.pi / np.sqrt(2), np.pi / np.sqrt(2), 0]):
        m = R.from_rotvec(rv).as_matrix()
        assert rot.quat_angle_rad(rot.dcm_to_quat(m), R.from_rotvec(rv).as_quat()) < 1e-12


@given(st.tuples(*[st.floats(-3.0, 3.0) for _ in range(3)]))
def test_exp_log_inverse(phi):
    phi = np.array(phi)
    if np.linalg.norm(phi) >= np.pi:
        phi = phi / np.linalg.norm(phi) * 3.0
    back = rot.quat_to_rotvec(rot.rotvec_to_quat(phi))
    assert np.abs(back - phi).max() < 1e-12
    assert np.abs(rot.rotvec_to_quat(phi) - rot.quat_positive(R.from_rotvec(phi).as_quat())).max() < 1e-12


def test_compiled_kernels_match_numpy(sample):
    q, p, v = sample
    for i in range(20):
        assert np.abs(nb.nb_quat_mul(p[i], q[i]) - rot.quat_multiply(p[i], q[i])).max() < TOL
        assert np.abs(nb.nb_dcm(q[i]) - rot.quat_to_dcm(q[i])).max() < TOL
        assert np.abs(nb.nb_to_body(q[i], v[i]) - rot.quat_rotate(rot.quat_conj(q[i]), v[i])).max() < TOL * 10
        assert np.abs(nb.nb_quat_rotvec(q[i]) - rot.quat_to_rotvec(q[i])).max() < 1e-12
        phi = rot.quat_to_rotvec(q[i])
        assert np.abs(nb.nb_rotvec_quat(phi) - rot.rotvec_to_quat(phi)).max() < 1e-12
        assert np.abs(nb.nb_cross(p[i, :3], v[i]) - np.cross(p[i, :3], v[i])).max() < TOL
        assert abs(np.linalg.norm(nb.nb_quat_normalize(2.5 * q[i])) - 1) < TOL


def test_slerp_matches_scipy(sample):
    from scipy.spatial.transform import Slerp

    q, p, _ = sample
    f = np.linspace(0, 1, 20)
    s = rot.quat_slerp(q[:20], p[:20], f)
    ref = np.array([Slerp([0, 1], R.from_quat([q[i], p[i]]))(f[i]).as_quat() for i in range(20)])
    assert rot.quat_angle_rad(s, ref).max() < 1e-12


def test_zero_quaternion_is_rejected():
    with pytest.raises(ValueError, match="zero or non-finite"):
        rot.quat_normalize(np.zeros(4))


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-4, 0.3, 3.0])
def test_nb_quat_times_exp_matches_numpy_path(scale):
    """The allocation-free multiplicative update equals quat_multiply(q, rotvec_to_quat(p))
    (normalised) to 1e-14, across the small-angle series switch at 1e-6 rad."""
    from recon.rotations import quat_multiply, quat_normalize, rotvec_to_quat
    from recon.rotations_nb import nb_quat_times_exp

    rng = np.random.default_rng(7)
    for _ in range(20):
        q = quat_normalize(rng.standard_normal(4))
        p = scale * quat_normalize(rng.standard_normal(4))[:3]
        want = quat_normalize(quat_multiply(q, rotvec_to_quat(p)))
        got = np.array(nb_quat_times_exp(*q, *p))
        np.testing.assert_allclose(got, want, atol=1e-14)
