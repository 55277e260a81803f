"""recon.init: spin fit, TRIAD and the initial hypotheses on synthetic truth."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from recon import init
from recon.config import options_from_mapping
from recon.errors import ConfigError
from recon.rotations import quat_angle_rad, quat_rotate, quat_to_dcm
from test_mekf import INERTIA, synth_spinner


@pytest.fixture(scope="module")
def spinner():
    return synth_spinner(duration_s=600.0, rate_hz=8.0, seed=7)


def test_spin_fit_recovers_rate_and_axis(spinner):
    d = spinner
    f = init.fit_spin(d["t_ns"], d["z"], d["b"], np.ones(len(d["t_ns"]), bool), 2, 600.0)
    assert f.coherent
    # the body field turns at the spin rate minus the (slow) inertial field rotation
    assert f.rate_rad_s == pytest.approx(d["w"][0, 2], abs=0.01)
    h_gcrs = quat_rotate(d["q"], d["w"] * INERTIA)  # inertial angular momentum = mean spin axis
    s_true = h_gcrs.mean(axis=0) / np.linalg.norm(h_gcrs.mean(axis=0))
    assert math.degrees(math.acos(np.clip(f.s_gcrs @ s_true, -1, 1))) < 1.0
    assert f.rms < f.rms_alt


def test_triad_against_scipy_align_vectors():
    rng = np.random.default_rng(2)
    R = Rotation.random(random_state=4)
    v1, v2 = rng.normal(size=3), rng.normal(size=3)
    M = init.triad_dcm(v1, R.apply(v1), v2, R.apply(v2))
    np.testing.assert_allclose(M, R.as_matrix(), atol=1e-12)
    # primary exact, secondary best effort with noise (scipy's Wahba solution, weights 1e6:1)
    w2n = R.apply(v2) + 0.05 * rng.normal(size=3)
    M = init.triad_dcm(v1, R.apply(v1), v2, w2n)
    np.testing.assert_allclose(M @ v1, R.apply(v1), atol=1e-12)
    Rs, _ = Rotation.align_vectors([R.apply(v1), w2n], [v1, v2], weights=[1e6, 1.0])
    assert np.degrees(np.linalg.norm((Rs.inv() * Rotation.from_matrix(M)).as_rotvec())) < 0.01


def test_spinner_hypotheses_contain_truth(spinner):
    d = spinner
    hyps, msgs = init.hypotheses(d["t_ns"], d["z"], d["b"], d["r"], np.ones(len(d["t_ns"]), bool), INERTIA, "spinner")
    assert [h.label for h in hyps] == ["spin axis", "opposite spin axis"]
    err = math.degrees(quat_angle_rad(hyps[0].q_gcrs_from_body, d["q"][0]))
    assert err < math.degrees(hyps[0].att_sigma_rad) * 3
    assert any("spin fit" in m for m in msgs)


def test_gravity_gradient_hypotheses_put_boom_on_zenith(spinner):
    d = spinner
    hyps, _ = init.hypotheses(d["t_ns"], d["z"], d["b"], d["r"], np.ones(len(d["t_ns"]), bool),
                              np.array([180.0, 180.0, 2.0]), "gravity_gradient")
    assert [h.label for h in hyps] == ["boom up", "boom down"]
    up = d["r"][0] / np.linalg.norm(d["r"][0])
    for h, sign in zip(hyps, (1, -1)):
        boom_gcrs = quat_to_dcm(h.q_gcrs_from_body)[:, 2]
        assert boom_gcrs @ (sign * up) > math.cos(math.radians(1.0))


def test_prior_section_used(spinner):
    d = spinner
    p = options_from_mapping(init.PriorOptions, {"q_gcrs_from_body_xyzw": list(d["q"][0]),
                                                 "w_body_rad_s": list(d["w"][0]), "att_sigma_deg": 1.0}, "prior")
    hyps, msgs = init.hypotheses(d["t_ns"], d["z"], d["b"], d["r"], np.ones(len(d["t_ns"]), bool), INERTIA,
                                 "spinner", prior=p)
    assert len(hyps) == 1 and hyps[0].label == "prior"
    np.testing.assert_allclose(hyps[0].q_gcrs_from_body, d["q"][0])
    with pytest.raises(ConfigError, match="unit"):
        options_from_mapping(init.PriorOptions, {"q_gcrs_from_body_xyzw": [0, 0, 0, 2]}, "prior")


def test_free_body_bank_covers_rotation_about_field(spinner):
    d = spinner
    # a body at rest: the field-aligned bank must contain an attitude within 15 deg of truth
    n = 400
    q = np.tile(d["q"][0], (n, 1))
    z = quat_rotate(np.array([-1, -1, -1, 1]) * q, d["b"][:n])
    hyps, _ = init.hypotheses(d["t_ns"][:n], z, d["b"][:n], d["r"][:n], np.ones(n, bool), INERTIA, "free")
    errs = [math.degrees(quat_angle_rad(h.q_gcrs_from_body, q[0])) for h in hyps]
    assert min(errs) < 15.0
