"""TRIAD and the optimal Wahba solution (recon.gyro.wahba).

Independent references: scipy's ``Rotation`` (random rotations, ``align_vectors`` - a separate
Kabsch/SVD implementation) and a Monte-Carlo estimate of the attitude error covariance.
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from recon import rotations as rot
from recon.errors import InputError
from recon.gyro.wahba import quest, triad, wahba_svd

EXACT_RAD = 1e-9  # noise-free inputs: only rounding error


def _angle(p, q):
    return rot.quat_angle_rad(p, q)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_triad_recovers_random_rotations(seed):
    rng = np.random.default_rng(seed)
    r = Rotation.random(20, random_state=rng)
    v1 = rng.normal(size=(20, 3))
    v2 = rng.normal(size=(20, 3))
    q = triad(r.inv().apply(v1), r.inv().apply(v2), v1, v2)
    assert np.all(_angle(q, r.as_quat()) < EXACT_RAD)


def test_triad_near_180_degrees_where_the_seed_formula_divides_by_zero():
    # seed eq. 16-19 divide by q0 = cos(angle/2) -> 0; Shepperd's method must stay exact
    axes = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3]])
    rv = axes / np.linalg.norm(axes, axis=1, keepdims=True) * (math.pi - 1e-12)
    r = Rotation.from_rotvec(rv)
    v1 = np.array([0.3, -0.2, 0.9])
    v2 = np.array([0.8, 0.5, -0.1])
    q = triad(r.inv().apply(v1), r.inv().apply(v2), v1, v2)
    assert np.all(_angle(q, r.as_quat()) < EXACT_RAD)


def test_triad_matches_first_vector_exactly_with_noisy_second():
    rng = np.random.default_rng(1)
    r = Rotation.random(100, random_state=rng)
    v1, v2 = np.array([0.0, 0.0, -1.0]), np.array([0.4, 0.0, 0.9])
    b1 = r.inv().apply(v1)
    b2 = r.inv().apply(v2) + rng.normal(scale=0.05, size=(100, 3))
    q = triad(b1, b2, v1, v2)
    mapped = rot.quat_rotate(q, b1)
    assert np.max(np.linalg.norm(mapped - v1, axis=1)) < 1e-12


def test_degenerate_pairs_are_flagged_with_nan_not_raised():
    v = np.array([[1.0, 0, 0], [0, 0, 0], [np.nan, 0, 0]])
    q = triad(v, np.array([[2.0, 0, 0], [0, 1, 0], [0, 1, 0]]), [0, 0, 1], [1, 0, 0])
    assert np.isnan(q).all()
    sol = wahba_svd(np.stack([v, 2 * v], 1), np.stack([v, 2 * v], 1))
    assert np.isnan(sol.q_ref_from_body).all()


def test_wahba_svd_matches_scipy_align_vectors_with_weights():
    rng = np.random.default_rng(7)
    n, k = 50, 5
    r = Rotation.random(n, random_state=rng)
    ref = rng.normal(size=(n, k, 3))
    sig = rng.uniform(0.005, 0.05, size=k)
    body = np.stack([r[i].inv().apply(ref[i]) for i in range(n)])
    body = body / np.linalg.norm(body, axis=-1, keepdims=True) + rng.normal(size=(n, k, 3)) * sig[:, None]
    sol = wahba_svd(body, ref, sig)
    for i in range(n):
        ru = ref[i] / np.linalg.norm(ref[i], axis=1, keepdims=True)
        bu = body[i] / np.linalg.norm(body[i], axis=1, keepdims=True)
        est, _ = Rotation.align_vectors(ru, bu, weights=sig ** -2)
        assert _angle(sol.q_ref_from_body[i], est.as_quat()) < 1e-8


def test_wahba_covariance_matches_monte_carlo():
    """Fisher-information P agrees with the scatter of 4000 noisy solutions (2 vectors)."""
    rng = np.random.default_rng(42)
    n = 4000
    true = Rotation.from_euler("zyx", [30, -20, 10], degrees=True)
    ref = np.array([[0.0, 0.0, -1.0], [0.45, 0.0, 0.89]])
    s = np.array([0.01, 0.03])
    b_true = true.inv().apply(ref)
    b_true /= np.linalg.norm(b_true, axis=1, keepdims=True)
    noise = rng.normal(size=(n, 2, 3)) * s[None, :, None]
    # isotropic errors perpendicular to each direction (the model behind P)
    noise -= np.sum(noise * b_true[None], axis=-1, keepdims=True) * b_true[None]
    body = b_true[None] + noise
    sol = wahba_svd(body, np.broadcast_to(ref, (n, 2, 3)), s)
    err = rot.quat_to_rotvec(rot.quat_multiply(np.broadcast_to(true.inv().as_quat(), (n, 4)),
                                               sol.q_ref_from_body))
    emp = np.cov(err.T)  # body-axes error rotation vectors (sign does not matter for a covariance)
    p = np.mean(sol.cov_body_rad2, axis=0)
    # compare standard deviations along P's principal axes (10 % = ~4.5 sigma of the MC scatter)
    w, v = np.linalg.eigh(p)
    emp_axes = np.sqrt(np.diag(v.T @ emp @ v))
    assert np.allclose(emp_axes, np.sqrt(w), rtol=0.10)


def test_quest_weights_tend_to_triad_when_second_vector_is_poor():
    rng = np.random.default_rng(3)
    r = Rotation.random(30, random_state=rng)
    v1, v2 = np.array([0.0, 0.0, -1.0]), np.array([0.4, 0.0, 0.9])
    b1 = r.inv().apply(v1)
    b2 = r.inv().apply(v2) + rng.normal(scale=0.05, size=(30, 3))
    qt = triad(b1, b2, v1, v2)
    qq = quest(b1, b2, v1, v2, sigma1_rad=1e-4, sigma2_rad=1.0).q_ref_from_body
    assert np.max(_angle(qt, qq)) < math.radians(0.01)
    assert np.all(np.isfinite(quest(b1, b2, v1, v2).sigma_body_deg))


def test_bad_shapes_and_sigmas_raise_input_errors():
    with pytest.raises(InputError, match="shape"):
        triad(np.zeros((3, 2)), np.zeros((3, 3)), [0, 0, 1], [1, 0, 0])
    with pytest.raises(InputError, match="sigma_rad must be positive"):
        wahba_svd(np.ones((1, 2, 3)), np.ones((1, 2, 3)), 0.0)
