"""Complementary sliding-mode observer (Fourati 2010) - recon.gyro.csmo."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from recon import rotations as rot
from recon.errors import InputError
from recon.gyro.csmo import CsmoGains, csmo_filter, csmo_filter_reference, gains_for_bandwidth

DEG = math.pi / 180


def _random_inputs(n=400, seed=0):
    rng = np.random.default_rng(seed)
    dt = np.full(n, 0.01)
    dt[0] = 0.0
    w = rng.normal(scale=0.5, size=(n, 3))
    q_m = Rotation.random(n, random_state=rng).as_quat()
    q_m[rng.random(n) < 0.2] = np.nan  # missing vector-pair attitudes
    k = rng.uniform(0.0, 2.0, size=(n, 3))
    gains = CsmoGains(0.3 * k * 0.02, 0.7 * k, (k / 2) ** 2, 0.02, heading_gate_rad=math.radians(60),
                      max_reject_s=0.05)
    return dt, w, q_m, gains


def test_compiled_loop_matches_reference_loop():
    dt, w, q_m, gains = _random_inputs()
    q0 = np.array([0.1, -0.2, 0.3, 0.9])
    rng = np.random.default_rng(1)
    z1 = rng.normal(size=(len(dt), 3))  # single-vector fallback where q_m is missing
    r1 = rng.normal(size=(len(dt), 3))
    qa, ba = csmo_filter(dt, w, q_m, gains, q0, np.array([0.01, 0.0, -0.02]), z1_body=z1, r1_nav=r1)
    qb, bb = csmo_filter_reference(dt, w, q_m, gains, q0, np.array([0.01, 0.0, -0.02]), z1_body=z1, r1_nav=r1)
    assert np.max(np.abs(qa - qb)) < 1e-12
    assert np.max(np.abs(ba - bb)) < 1e-12


def test_zero_gains_is_exact_gyro_integration():
    """With no correction the observer integrates a constant rate exactly (scipy rotvec as reference)."""
    n, dt_s = 1000, 0.01
    w = np.array([0.3, -0.2, 0.5])
    g = gains_for_bandwidth(n, 0.0, bias_damping=None)
    q0 = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_quat()
    q, _ = csmo_filter(np.r_[0.0, np.full(n - 1, dt_s)], np.broadcast_to(w, (n, 3)),
                       np.full((n, 4), np.nan), g, q0)
    t = np.arange(n) * dt_s
    ref = (Rotation.from_quat(q0) * Rotation.from_rotvec(w[None] * t[:, None])).as_quat()
    assert np.max(rot.quat_angle_rad(q, ref)) < 1e-9


def test_linear_region_is_first_order_low_pass_with_bandwidth_K():
    """Eq. 20: a small step in q_m decays as exp(-K t) with K = K1/rho + K2."""
    k_bw, n, dt_s = 0.5, 2000, 0.005
    g = gains_for_bandwidth(n, k_bw, switch_fraction=0.4, rho=0.05, bias_damping=None)
    step = 0.5 * DEG  # q_e,v = 0.0044 < rho: linear region
    q_m = np.broadcast_to(rot.rotvec_to_quat(np.array([step, 0, 0])), (n, 4))
    q, _ = csmo_filter(np.r_[0.0, np.full(n - 1, dt_s)], np.zeros((n, 3)), q_m, g, np.array([0, 0, 0, 1.0]))
    t = np.arange(n) * dt_s
    err = rot.quat_angle_rad(q, q_m)
    expected = step * np.exp(-k_bw * t)
    assert np.max(np.abs(err - expected)) < 0.01 * step


def test_switching_term_limits_the_correction_rate_for_large_errors():
    """Outside the boundary layer the pull is at most 2 (K1 + K2 |q_e,v|) rad/s per axis."""
    n, dt_s = 200, 0.01
    k1, k2, rho = 0.02, 0.05, 0.01
    g = CsmoGains(np.full((n, 3), k1), np.full((n, 3), k2), np.zeros((n, 3)), rho)
    big = 40 * DEG
    q_m = np.broadcast_to(rot.rotvec_to_quat(np.array([0, 0, big])), (n, 4))
    q, _ = csmo_filter(np.r_[0.0, np.full(n - 1, dt_s)], np.zeros((n, 3)), q_m, g, np.array([0, 0, 0, 1.0]))
    moved = rot.quat_angle_rad(q[-1], np.array([0, 0, 0, 1.0]))
    bound = 2 * (k1 + k2 * math.sin(big / 2)) * (n - 1) * dt_s
    assert 0.8 * bound < moved <= bound * (1 + 1e-6)


def test_bias_integrator_recovers_a_constant_gyro_bias():
    rng = np.random.default_rng(5)
    n, dt_s = 20000, 0.01
    bias = np.array([0.5, -0.3, 0.2]) * DEG
    t = np.arange(n) * dt_s
    w_true = np.stack([0.4 * np.sin(0.3 * t), 0.3 * np.cos(0.2 * t), 0.2 * np.sin(0.1 * t + 1)], 1)
    q_true = np.empty((n, 4))
    q_true[0] = [0, 0, 0, 1.0]
    for k in range(1, n):
        q_true[k] = rot.quat_multiply(q_true[k - 1], rot.rotvec_to_quat(w_true[k] * dt_s))
    q_m = rot.quat_multiply(q_true, rot.rotvec_to_quat(rng.normal(scale=0.5 * DEG, size=(n, 3))))
    g = gains_for_bandwidth(n, 0.3, bias_damping=1.0)
    q, b = csmo_filter(np.r_[0.0, np.full(n - 1, dt_s)], w_true + bias, q_m, g, q_m[0])
    tail = slice(n // 2, None)
    assert np.max(np.abs(b[tail].mean(axis=0) - bias)) < 0.01 * DEG  # deg/s
    rms = math.sqrt(np.mean(rot.quat_angle_rad(q[tail], q_true[tail]) ** 2))
    assert rms < 0.15 * DEG  # 0.5 deg measurement noise filtered by the 0.3 rad/s loop


def test_bad_inputs_raise():
    dt, w, q_m, gains = _random_inputs(10)
    with pytest.raises(InputError, match="initial quaternion"):
        csmo_filter(dt, w, q_m, gains, np.array([np.nan, 0, 0, 1]))
    with pytest.raises(InputError, match="dt"):
        csmo_filter(dt[:5], w, q_m, gains, np.array([0, 0, 0, 1.0]))
    with pytest.raises(InputError):
        gains_for_bandwidth(3, -1.0)
