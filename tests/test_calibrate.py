"""Magnetometer calibration: recover known offsets, gains and non-orthogonality from synthetic
passes with a slow, correlated reference-field error (20-40 nT) and auroral disturbances.

The synthetic generator below is independent of recon's code: a centred dipole field along a
circular polar orbit (inertial frame), an Ornstein-Uhlenbeck model error vector (correlation
time minutes) that the sensor sees but the reference does not, field-aligned-current-like
disturbances (100-600 nT) at high latitude, a random attitude history (tumbler or spinner),
and the sensor model ``raw = G^-1 b + o + noise`` with ``G^-1`` built from unit coil
directions (the physical non-orthogonality convention).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.signal import lfilter
from scipy.spatial.transform import Rotation as R

from recon.calibrate import (
    CalibrationOptions,
    _linear_seed,
    _lq_positive,
    apply_calibration,
    calibrate_scalar,
    calibrate_vector,
    correlated_score_covariance,
    correlation_inflation,
    magnetic_latitude_weights,
    physical_parameters,
    spin_axis_correction,
    spin_plane_alignment,
)
from recon.config import Magnetometer
from recon.errors import ConfigError, InputError

# targets of issue 4, as physical tolerances
OFFSET_TOL_NT = 2.0          # offsets, field equivalent
SCALE_TOL_REL = 1e-3         # gains, 0.1 %
NONORTH_TOL_DEG = 0.02       # non-orthogonality
N_SIGMA = 3.5                # an honest 1-sigma: true error within this many sigmas

PRIOR = Magnetometer(gain_nT_per_unit=((2.0, 0, 0), (0, 2.0, 0), (0, 0, 2.0)), offset_units=(0.0, 0.0, 0.0))


def coil_gain(scale, nonorth_deg):
    """``G = E^-1 diag(scale)``; rows of E are the unit coil directions (x; y in the xy plane)."""
    a, b, c = np.radians(nonorth_deg)
    ex = [1.0, 0.0, 0.0]
    ey = [math.sin(a), math.cos(a), 0.0]
    ez = [math.sin(b), math.sin(c), math.sqrt(1 - math.sin(b) ** 2 - math.sin(c) ** 2)]
    return np.linalg.inv(np.array([ex, ey, ez])) @ np.diag(scale)


def ou_noise(n, dt, tau, sigma, rng):
    """Stationary Ornstein-Uhlenbeck vector process (N, 3), std ``sigma`` per axis."""
    a = math.exp(-dt / tau)
    e = rng.normal(size=(n, 3)) * sigma * math.sqrt(1 - a * a)
    e[0] = rng.normal(size=3) * sigma
    return lfilter([1.0], [1.0, -a], e, axis=0)


def synthetic_pass(kind="tumble", n=6000, dt=1.0, seed=0, model_err_nT=30.0, tau_s=180.0, aurora=True,
                   noise_nT=1.5, temp_coeff=None, duration_phase=None):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    period = 5900.0
    u = 2 * np.pi * t / period + (rng.uniform(0, 2 * np.pi) if duration_phase is None else duration_phase)
    rhat = np.column_stack([np.cos(u), np.zeros(n), np.sin(u)])
    mhat = np.array([0.0, 0.0, -1.0])
    b0 = 30000.0 * (6371.0 / 7000.0) ** 3
    b_model = b0 * (3 * (rhat @ mhat)[:, None] * rhat - mhat)
    b_true = b_model + ou_noise(n, dt, tau_s, model_err_nT / math.sqrt(3), rng)
    lat = np.degrees(np.arcsin(rhat[:, 2]))
    if aurora:
        bh = b_model / np.linalg.norm(b_model, axis=1, keepdims=True)
        perp = np.cross(bh, [0.0, 1.0, 0.0])
        for lo in (60.0, 75.0):
            m = (np.abs(lat) > lo) & (np.abs(lat) < lo + 8)
            amp = rng.uniform(100, 600) * np.sin(np.pi * (np.abs(lat[m]) - lo) / 8)
            b_true[m] += amp[:, None] * (perp[m] + 0.3 * bh[m])
    if kind == "tumble":
        rot = (R.from_rotvec(rng.normal(size=3)) * R.from_rotvec(np.outer(t, [0, 0, 2 * np.pi / 97.0]))
               * R.from_rotvec(np.outer(t, [2 * np.pi / 371.0, 0, 0])) * R.from_rotvec(rng.normal(size=3)))
    elif kind == "spinner":
        rot = R.from_rotvec(rng.normal(size=3)) * R.from_rotvec(np.outer(t, [0, 0, 2 * np.pi / 6.1]))
    elif kind == "fixed":
        rot = R.from_rotvec(np.tile(rng.normal(size=3), (n, 1)))
    else:
        raise ValueError(kind)
    b_sensor = rot.inv().apply(b_true)
    scale = 2.0 * (1 + rng.normal(size=3) * 0.01)
    nonorth = rng.normal(size=3) * 0.3
    g = coil_gain(scale, nonorth)
    o = rng.normal(size=3) * 30.0
    temp = None
    off = np.broadcast_to(o, (n, 3))
    if temp_coeff is not None:
        temp = 20.0 + 15.0 * np.sin(2 * np.pi * t / period)
        off = o + np.outer(temp - 20.0, temp_coeff)
    raw = (b_sensor + rng.normal(size=(n, 3)) * noise_nT) @ np.linalg.inv(g).T + off
    return dict(t_ns=(t * 1e9).astype(np.int64), raw=raw, bref=np.linalg.norm(b_model, axis=1), gain=g, offset=o,
                scale=scale, nonorth=nonorth, lat=lat, temp=temp, b_model_sensor=rot.inv().apply(b_model),
                rot=rot)


def high_lat_weights(d, w=0.1):
    return np.where(np.abs(d["lat"]) > 60, w, 1.0)


def errors(cal, d):
    scale, nonorth = physical_parameters(d["gain"])
    return dict(
        offset_nT=(cal.offset - d["offset"]) * scale,
        offset_sig_nT=cal.offset_sigma * scale,
        scale_rel=cal.scale_nT_per_unit / scale - 1,
        scale_sig_rel=cal.scale_sigma / scale,
        nonorth_deg=cal.nonorth_deg - nonorth,
        nonorth_sig_deg=cal.nonorth_sigma_deg,
    )


# ------------------------------------------------------------------------ scalar fit


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tumbler_meets_targets_with_honest_sigmas(seed):
    d = synthetic_pass("tumble", seed=seed)
    cal = calibrate_scalar(d["raw"], d["bref"], high_lat_weights(d), PRIOR, t_ns=d["t_ns"])
    e = errors(cal, d)
    assert np.all(np.abs(e["offset_nT"]) < OFFSET_TOL_NT), e
    assert np.all(np.abs(e["scale_rel"]) < SCALE_TOL_REL), e
    assert np.all(np.abs(e["nonorth_deg"]) < NONORTH_TOL_DEG), e
    for k in ("offset", "scale", "nonorth"):
        err = e[k + "_nT" if k == "offset" else k + ("_rel" if k == "scale" else "_deg")]
        sig = e[k + ("_sig_nT" if k == "offset" else "_sig_rel" if k == "scale" else "_sig_deg")]
        assert np.all(np.abs(err) < N_SIGMA * sig), (k, err, sig)
    # the residual is at the level of the unmodelled field (|e . b_hat| ~ 30/sqrt(3) nT), not of
    # the prior's miscalibration or the disturbances
    assert cal.residual_rms_after_nT < 30.0
    assert cal.residual_rms_before_nT > 5 * cal.residual_rms_after_nT
    assert all(cal.observable)
    # the sensor rotation is not observable from |b|: the reported gain keeps the prior's frame,
    # so for a diagonal prior it is lower-triangular like the coil model
    assert np.allclose(np.triu(cal.gain, 1), 0.0)
    np.testing.assert_allclose(cal.gain, d["gain"], atol=2e-3 * 2.0)


def test_robust_loss_is_not_biased_by_aurora():
    d = synthetic_pass("tumble", seed=6)
    robust = calibrate_scalar(d["raw"], d["bref"], None, PRIOR, t_ns=d["t_ns"])
    plain = calibrate_scalar(d["raw"], d["bref"], None, PRIOR, CalibrationOptions(loss="l2"), t_ns=d["t_ns"])
    er, ep = errors(robust, d), errors(plain, d)
    # the robust loss alone (no latitude prior weights here) stays near the targets
    assert np.all(np.abs(er["offset_nT"]) < 1.5 * OFFSET_TOL_NT)
    assert np.all(np.abs(er["scale_rel"]) < SCALE_TOL_REL)
    # least squares absorbs the disturbances (no latitude weights given here): offsets off by
    # several nT, residual inflated
    assert np.max(np.abs(ep["offset_nT"])) > 2 * OFFSET_TOL_NT
    assert plain.residual_rms_after_nT > 1.2 * robust.residual_rms_after_nT
    assert robust.n_used < d["raw"].shape[0]
    assert any("rejected by the robust loss" in w for w in robust.warnings)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_spinner_spin_axis_offset_is_honest(seed):
    d = synthetic_pass("spinner", n=4800, dt=0.5, seed=seed)
    cal = calibrate_scalar(d["raw"], d["bref"], high_lat_weights(d), PRIOR, t_ns=d["t_ns"])
    e = errors(cal, d)
    # spin plane: modulated at the spin period, well observed
    assert np.all(np.abs(e["offset_nT"][:2]) < OFFSET_TOL_NT), e
    assert np.all(np.abs(e["nonorth_deg"]) < NONORTH_TOL_DEG), e
    # spin axis: only the slow orbital variation, confounded with the reference error
    assert abs(e["offset_nT"][2]) < N_SIGMA * e["offset_sig_nT"][2], e
    assert e["offset_sig_nT"][2] > 10 * e["offset_sig_nT"][:2].max()
    assert any("offset_z is poorly observable" in w for w in cal.warnings), cal.warnings


def test_short_spinner_pass_holds_spin_axis_terms_at_prior():
    # 5 minutes of a spinner: the spin-axis field hardly changes, the spin-axis offset and
    # scale are not observable from |b|; sigma must stay near the prior's and cover the error
    d = synthetic_pass("spinner", n=600, dt=0.5, seed=11, aurora=False, duration_phase=0.3)
    opt = CalibrationOptions(prior_offset_sigma_nT=100.0)
    cal = calibrate_scalar(d["raw"], d["bref"], None, PRIOR, opt, t_ns=d["t_ns"])
    e = errors(cal, d)
    assert e["offset_sig_nT"][2] > 30.0
    assert abs(e["offset_nT"][2]) < N_SIGMA * e["offset_sig_nT"][2]
    assert not cal.observable[2]
    assert any("offset_z is not observable" in w for w in cal.warnings), cal.warnings
    assert abs(cal.offset[2] - PRIOR.offset[2]) * 2.0 < 100.0  # held near the prior, not a wild value
    assert np.all(np.abs(e["offset_nT"][:2]) < OFFSET_TOL_NT)


def test_fixed_attitude_everything_weak_but_no_crash():
    d = synthetic_pass("fixed", n=300, dt=1.0, seed=3, aurora=False, duration_phase=0.2)
    cal = calibrate_scalar(d["raw"], d["bref"], None, PRIOR, t_ns=d["t_ns"])
    assert sum(cal.observable) <= 3
    assert any("degenerate" in w or "not observable" in w for w in cal.warnings)
    e = errors(cal, d)
    assert np.all(np.abs(e["offset_nT"]) < N_SIGMA * e["offset_sig_nT"])


def test_temperature_model_recovers_coefficients():
    k_true = np.array([0.4, -0.3, 0.25])   # units per degC
    d = synthetic_pass("tumble", seed=7, temp_coeff=k_true)
    opt = CalibrationOptions(temperature_model="on", prior_temp_coeff_sigma_nT_per_C=2.0)
    cal = calibrate_scalar(d["raw"], d["bref"], high_lat_weights(d), PRIOR, opt, t_ns=d["t_ns"],
                           temperature_C=d["temp"])
    t_ref = cal.temp_ref_C
    o_ref_true = d["offset"] + (t_ref - 20.0) * k_true
    # the offset at T_ref competes with the orbit-periodic temperature: honest, a few nT
    assert np.all(np.abs(cal.offset - o_ref_true) < N_SIGMA * cal.offset_sigma)
    assert np.all(np.abs(cal.offset - o_ref_true) * 2.0 < 2 * OFFSET_TOL_NT)
    assert np.all(np.abs(cal.temp_coeff - k_true) < N_SIGMA * cal.temp_coeff_sigma)
    # orbit-periodic temperature is partly confounded with the reference error: the estimate is
    # honest (above) and clearly informative
    assert np.all(np.abs(cal.temp_coeff - k_true) < 0.5 * np.abs(k_true))
    without = calibrate_scalar(d["raw"], d["bref"], high_lat_weights(d), PRIOR,
                               CalibrationOptions(temperature_model="off"), t_ns=d["t_ns"], temperature_C=d["temp"])
    assert without.temp_coeff is None
    auto = calibrate_scalar(d["raw"], d["bref"], high_lat_weights(d), PRIOR, t_ns=d["t_ns"], temperature_C=d["temp"])
    assert auto.temp_coeff is not None                    # 30 degC swing: fitted by default
    assert cal.residual_rms_after_nT < without.residual_rms_after_nT


# --------------------------------------------------------------------- vector fit


def test_vector_calibration_recovers_full_gain_including_rotation():
    d = synthetic_pass("tumble", seed=2)
    mis = R.from_rotvec(np.radians([0.3, -0.2, 0.5]))         # sensor misalignment (unknown)
    g_true = mis.as_matrix() @ d["gain"]                        # the reference sees the rotated frame
    b_ref_sensor = d["b_model_sensor"] @ mis.as_matrix().T
    prior = Magnetometer(gain_nT_per_unit=((2.0, 0, 0), (0, 2.0, 0), (0, 0, 2.0)), offset_units=(0, 0, 0),
                         sensor_to_body_quat_xyzw=(0.0, 0.0, 0.0, 1.0))
    cal = calibrate_vector(d["raw"], b_ref_sensor, high_lat_weights(d), prior, t_ns=d["t_ns"], frame="sensor")
    # gain elements to 0.1 % of the scale (rotation included), offsets to 2 nT
    assert np.max(np.abs(cal.gain - g_true)) < SCALE_TOL_REL * 2.0
    assert np.all(np.abs(cal.offset - d["offset"]) * 2.0 < OFFSET_TOL_NT)
    assert np.all(np.abs(cal.offset - d["offset"]) < N_SIGMA * cal.offset_sigma)
    # the misalignment the scalar fit cannot see: recovered here
    _, q0 = _lq_positive(cal.gain)
    assert np.degrees(R.from_matrix(q0).magnitude()) == pytest.approx(np.degrees(mis.magnitude()), abs=0.02)
    # body-frame input is rotated with the prior's sensor_to_body
    q_sb = R.from_rotvec([0.1, 0.2, -0.3])
    prior_b = Magnetometer(gain_nT_per_unit=prior.gain_nT_per_unit, offset_units=(0, 0, 0),
                           sensor_to_body_quat_xyzw=tuple(q_sb.as_quat()))
    cal_b = calibrate_vector(d["raw"], q_sb.apply(b_ref_sensor), high_lat_weights(d), prior_b, t_ns=d["t_ns"])
    np.testing.assert_allclose(cal_b.gain, cal.gain, atol=1e-9)


# -------------------------------------------------------------------- building blocks


def test_linear_seed_is_exact_without_errors():
    d = synthetic_pass("tumble", n=2000, seed=4, model_err_nT=0.0, aurora=False, noise_nT=0.0)
    l0, q0 = _lq_positive(PRIOR.gain)
    o, lm = _linear_seed(d["raw"], d["bref"], np.ones(len(d["bref"])), q0, PRIOR.offset, l0)
    np.testing.assert_allclose(o, d["offset"], atol=1e-6)
    np.testing.assert_allclose((lm @ q0).T @ (lm @ q0), d["gain"].T @ d["gain"], rtol=1e-9)


def test_noise_free_fit_is_exact():
    d = synthetic_pass("tumble", n=2000, seed=4, model_err_nT=0.0, aurora=False, noise_nT=0.0)
    cal = calibrate_scalar(d["raw"], d["bref"], None, PRIOR, t_ns=d["t_ns"])
    np.testing.assert_allclose(cal.offset, d["offset"], atol=1e-6)
    np.testing.assert_allclose(cal.gain, d["gain"], atol=1e-9)
    assert cal.residual_rms_after_nT < 1e-6


def test_correlation_inflation_of_ar1():
    # AR(1) with coefficient a: sum of autocorrelations 1 + 2 a/(1-a) = (1+a)/(1-a)
    rng = np.random.default_rng(0)
    a = 0.9
    x = lfilter([1.0], [1.0, -a], rng.normal(size=200_000))
    f, dt = correlation_inflation(x, np.arange(x.size, dtype=float), tau_floor_s=0.0)
    assert f == pytest.approx((1 + a) / (1 - a), rel=0.1)
    assert dt == 1.0


@pytest.mark.parametrize("n, dt, tau, m", [(300, 2.0, 15.0, 4), (100, 1.0, 50.0, 13)])  # lag 45; lag n-1
def test_correlated_score_covariance_matches_double_sum(n, dt, tau, m):
    rng = np.random.default_rng(1)
    a = rng.normal(size=(n, m))
    sw, sc = 1.3, 7.0
    lag = np.abs(np.subtract.outer(np.arange(n), np.arange(n))) * dt
    cmat = sw ** 2 * np.eye(n) + sc ** 2 * np.exp(-lag / tau) * (lag <= 6 * tau)
    np.testing.assert_allclose(correlated_score_covariance(a, dt, sw, sc, tau), a.T @ cmat @ a, rtol=1e-6)


def test_effective_information_does_not_depend_on_parameter_units():
    """Rescaling the parameters (offsets in units, gain terms times raw readings of ~1e4) must
    rescale the information and nothing else: I(J D) = D I(J) D to 1e-8.  The unscaled
    pseudo-inverse with numpy's 1e-15 cut failed this (two equal S to 2e-15 gave freja offset
    sigmas 10 % apart, 2026-12-23); a nearly degenerate pair of columns is included."""
    from recon.calibrate import _effective_information

    rng = np.random.default_rng(8)
    n = 3000
    t = np.arange(n) * 0.125
    x = np.column_stack([np.cos(1.05 * t), np.sin(1.05 * t), 0.3 + 0.01 * np.sin(t / 200),
                         np.cos(1.05 * t) * (1 + 1e-4 * t), rng.normal(size=n), np.sin(t / 300)])
    r = rng.normal(0.0, 2.0, n)
    wt = np.ones(n)
    em = dict(dt=0.125, s_white=1.5, s_corr=10.0, tau=300.0)
    info, grad = _effective_information(x, wt, r, em)
    D = np.diag([1.0, 3.0, 1e4, 2e4, 0.5, 1e3])
    info_d, grad_d = _effective_information(x @ D, wt, r, em)
    np.testing.assert_allclose(info_d, D @ info @ D, rtol=1e-8, atol=1e-8 * np.max(np.abs(D @ info @ D)))
    np.testing.assert_allclose(grad_d, D @ grad, rtol=1e-6, atol=1e-6 * np.max(np.abs(D @ grad)))  # cond(S) ~1e9


def test_physical_parameters_of_coil_model():
    g = coil_gain([2.1, 1.9, 2.05], [0.5, -0.3, 0.2])
    scale, nonorth = physical_parameters(g)
    np.testing.assert_allclose(scale, [2.1, 1.9, 2.05], rtol=1e-12)
    assert nonorth[0] == pytest.approx(0.5, abs=1e-12)        # between x and y coils
    assert nonorth[1] == pytest.approx(-0.3, abs=1e-12)       # x-z
    # y-z: 90 - angle(ey, ez), ey.ez = sin a sin b + cos a sin c
    a, b, c = np.radians([0.5, -0.3, 0.2])
    assert nonorth[2] == pytest.approx(90 - math.degrees(math.acos(math.sin(a) * math.sin(b) + math.cos(a) * math.sin(c))))
    # rotation invariant
    s2, n2 = physical_parameters(R.from_rotvec([0.3, 1.0, -0.2]).as_matrix() @ g)
    np.testing.assert_allclose(s2, scale, rtol=1e-12)
    np.testing.assert_allclose(n2, nonorth, atol=1e-10)


def test_magnetic_latitude_weights_of_a_dipole():
    lat = np.radians(np.array([0.0, 30.0, 57.5, 62.0, 70.0, -80.0]))
    rhat = np.column_stack([np.cos(lat), np.zeros(lat.size), np.sin(lat)])
    mhat = np.array([0.0, 0.0, -1.0])
    b = 3 * (rhat @ mhat)[:, None] * rhat - mhat
    w, mlat = magnetic_latitude_weights(b, rhat * 7000.0, 60.0, 0.1)
    np.testing.assert_allclose(mlat, np.degrees(lat), atol=1e-9)
    np.testing.assert_allclose(w[[0, 1, 3, 4, 5]], [1.0, 1.0, 0.1, 0.1, 0.1])   # 5-deg taper from 55 deg
    assert w[2] == pytest.approx(0.1 + 0.9 * 0.5, abs=1e-9)


def test_spin_plane_alignment_finds_tilt_and_xy_angle():
    rng = np.random.default_rng(2)
    n, dt = 6000, 0.05
    t = np.arange(n) * dt
    b_in = np.array([12000.0, 3000.0, -25000.0])
    spin_axis = R.from_rotvec([0.4, -0.3, 0.0])
    rot = spin_axis * R.from_rotvec(np.outer(t, [0, 0, 2 * np.pi / 6.1]))
    b_spin = rot.inv().apply(b_in)                              # exact spin frame (z = spin axis)
    tilt = R.from_rotvec(np.radians([0.3, 0.0, 0.0]))            # sensor z tilted 0.3 deg from spin axis
    b_sensor = tilt.inv().apply(b_spin) + rng.normal(size=(n, 3)) * 0.5
    sa = spin_plane_alignment((t * 1e9).astype(np.int64), b_sensor)
    assert sa.spin_period_s == pytest.approx(6.1, rel=1e-3)
    assert sa.z_tilt_deg == pytest.approx(0.3, abs=0.02)
    assert sa.xy_angle_deg == pytest.approx(90.0, abs=0.02)
    # a y coil tilted 0.2 deg towards x shows as an 89.8 deg phase lag
    g = coil_gain([1.0, 1.0, 1.0], [0.2, 0.0, 0.0])
    sa2 = spin_plane_alignment((t * 1e9).astype(np.int64), b_spin @ np.linalg.inv(g).T)
    assert sa2.xy_angle_deg == pytest.approx(89.8, abs=0.02)


@pytest.mark.parametrize("spin_axis", [2, 0])
def test_spin_axis_correction_undoes_a_mounting_tilt(spin_axis):
    """A magnetometer mounted 0.4 deg off nominal on a spinner: the correction puts the measured
    spin axis back on the principal axis to within 0.01 deg (a rotation about the spin axis is
    unobservable and stays); without a tilt the found one is within 3 sigma of zero."""
    rng = np.random.default_rng(3)
    n, dt = 6000, 0.05
    t = np.arange(n) * dt
    e = np.zeros(3)
    e[spin_axis] = 1.0
    b_in = np.array([12000.0, 3000.0, -25000.0])
    rot = R.from_rotvec([0.4, -0.3, 0.1]) * R.from_rotvec(np.outer(t, e * 2 * np.pi / 6.1))
    b_body = rot.inv().apply(b_in)                              # principal frame, spin about axis e
    mount = R.from_rotvec(np.radians([0.3, -0.25, 0.1]))       # nominal -> true mounting error
    t_ns = (t * 1e9).astype(np.int64)
    meas = mount.apply(b_body) + rng.normal(size=(n, 3)) * 0.5  # what the nominal mounting gives
    c = spin_axis_correction(t_ns, meas, spin_axis)
    tilt_true = np.degrees(np.arccos(mount.apply(e) @ e))
    assert c.tilt_deg == pytest.approx(tilt_true, abs=0.01)
    assert np.degrees(np.arccos(R.from_quat(c.q_xyzw).apply(mount.apply(e)) @ e)) < 0.01
    c0 = spin_axis_correction(t_ns, b_body + rng.normal(size=(n, 3)) * 0.5, spin_axis)
    assert c0.tilt_deg < 3.0 * c0.alignment.axis_sigma_deg
    with pytest.raises(InputError, match="spin_axis"):
        spin_axis_correction(t_ns, meas, 3)


@pytest.mark.parametrize("seed", [0, 3])
def test_unobservable_ring_current_is_held_at_its_prior_mean(seed):
    """A 10-minute spinner pass cannot tell a uniform external field along the dipole axis from a
    common scale: the term is reported unobservable and refitted at its prior mean (0 nT), and
    the joint fit's covariance (which carries the term's 50 nT prior into the scales, so they are
    less certain than in a fit without the regressor) is what is reported."""
    d = synthetic_pass("spinner", n=600, dt=1.0, seed=seed, aurora=False)
    b_in = d["rot"].apply(d["b_model_sensor"])
    proj = (b_in @ np.array([0.0, 0.0, -1.0])) / np.linalg.norm(b_in, axis=1)
    kw = dict(t_ns=d["t_ns"], nuisance=proj[:, None], nuisance_names=("ring_current_nT",))
    held = calibrate_scalar(d["raw"], d["bref"], None, PRIOR, **kw)
    joint = calibrate_scalar(d["raw"], d["bref"], None, PRIOR, options=CalibrationOptions(hold_unobservable_external=False), **kw)
    without = calibrate_scalar(d["raw"], d["bref"], None, PRIOR, t_ns=d["t_ns"])
    assert held.extra["external_field_observable"] == {"ring_current_nT": False}
    assert abs(held.extra["external_field_nT"]["ring_current_nT"]) < 1e-6           # nT
    assert abs(joint.extra["external_field_nT"]["ring_current_nT"]) > 1.0           # the joint fit moved it
    assert any("held at its prior mean" in w for w in held.warnings)
    assert np.allclose(held.scale_sigma, joint.scale_sigma, rtol=1e-3)   # the same covariance (Jacobian at the new gain)
    assert np.all(held.scale_sigma[:2] > 1.2 * without.scale_sigma[:2])  # spin-plane scales: the common-scale degeneracy
    e = errors(held, d)
    assert np.all(np.abs(e["scale_rel"]) < N_SIGMA * e["scale_sig_rel"]), e


def test_bad_inputs_raise():
    d = synthetic_pass("tumble", n=200, seed=0)
    with pytest.raises(InputError, match=r"mag_raw must have shape \(N, 3\)"):
        calibrate_scalar(d["raw"][:, :2], d["bref"], None, PRIOR)
    with pytest.raises(InputError, match="b_ref_mag_nT must have shape"):
        calibrate_scalar(d["raw"], d["bref"][:-1], None, PRIOR)
    with pytest.raises(InputError, match="usable samples"):
        calibrate_scalar(d["raw"], d["bref"], np.zeros(200), PRIOR)
    raw = d["raw"].copy()
    raw[::2] = np.nan                                        # bad samples are skipped, not fatal
    cal = calibrate_scalar(raw, d["bref"], None, PRIOR, t_ns=d["t_ns"])
    assert cal.n_used <= 100


def test_to_dict_is_json_and_apply_roundtrip():
    d = synthetic_pass("tumble", n=1500, seed=9)
    cal = calibrate_scalar(d["raw"], d["bref"], None, PRIOR, t_ns=d["t_ns"])
    out = json.loads(json.dumps(cal.to_dict()))
    for k in ("gain_nT_per_unit", "offset_units", "offset_sigma_units", "residual_rms_nT",
              "residual_rms_before_nT", "gain_sigma_nT_per_unit", "nonorthogonality_deg", "n_used", "warnings"):
        assert k in out
    b = apply_calibration(cal, d["raw"])
    np.testing.assert_allclose(b, (d["raw"] - cal.offset) @ cal.gain.T)
    b0 = apply_calibration(PRIOR, d["raw"])
    np.testing.assert_allclose(b0, d["raw"] * 2.0)


# ------------------------------------------------------- simulator scenarios and the CLI


def _simulated(tmp_path_factory, name, seed, **kw):
    import recon.sim.truth as sim_truth
    from recon.sim.writer import write_simulation

    d = tmp_path_factory.mktemp(f"{name}{seed}")
    write_simulation(sim_truth.simulate(name, seed=seed, **kw), d)
    return d


def _check_against_truth(out, truth, *, observable_offsets):
    g = np.array(truth["gain_nT_per_unit"])
    scale, nonorth = physical_parameters(g)
    t_ref = out.get("temp_ref_C", truth["offset_reference_temp_C"])
    o_true = np.array(truth["offset_units"]) + (t_ref - truth["offset_reference_temp_C"]) * np.array(
        truth["offset_temp_units_per_C"])
    err_nT = (np.array(out["offset_units"]) - o_true) * scale
    sig_nT = np.array(out["offset_sigma_units"]) * scale
    for i in range(3):
        if i in observable_offsets:
            assert abs(err_nT[i]) < OFFSET_TOL_NT, (i, err_nT, sig_nT)
        assert abs(err_nT[i]) < max(OFFSET_TOL_NT, N_SIGMA * sig_nT[i]), (i, err_nT, sig_nT)
    # scales and non-orthogonality: on target where the geometry determines them (sigma well
    # below the target), and within the stated uncertainty everywhere
    for est, sig, true, tol in (
        (np.array(out["scale_nT_per_unit"]) / scale - 1, np.array(out["scale_sigma_nT_per_unit"]) / scale, 0.0,
         SCALE_TOL_REL),
        (np.array(list(out["nonorthogonality_deg"].values())), np.array(list(out["nonorthogonality_sigma_deg"].values())),
         nonorth, NONORTH_TOL_DEG),
    ):
        err = est - true
        assert np.all(np.abs(err) < np.maximum(tol, N_SIGMA * sig)), (err, sig)
        assert np.all(np.abs(err[sig < tol / 3]) < tol), (err, sig)
    return err_nT, sig_nT


@pytest.mark.slow
def test_freja_scenario_via_cli(tmp_path_factory):
    from click.testing import CliRunner

    from recon.cli import main

    d = _simulated(tmp_path_factory, "freja", 3, duration_s=1200.0, rate_hz=8.0)
    out_path = d / "calibration.json"
    res = CliRunner().invoke(main, ["calibrate", str(d / "telemetry.parquet"), "--tle", str(d / "tle.txt"),
                                    "--mission", str(d / "mission.toml"), "-o", str(out_path)])
    assert res.exit_code == 0, res.output
    out = json.loads(out_path.read_text())
    truth = json.loads((d / "truth.json").read_text())
    err, sig = _check_against_truth(out, truth, observable_offsets=(0, 1))
    # spinner: the spin-axis (z) offset is the poorly observed one, and says so
    assert sig[2] > 10 * max(sig[0], sig[1])
    assert any("offset_z" in w for w in out["warnings"])
    assert out["residual_rms_nT"] < 0.2 * out["residual_rms_before_nT"]
    assert len(out["provenance"]["inputs"]["telemetry"]["sha256"]) == 64
    assert out["provenance"]["eop"].startswith("none")
    assert "spin_plane_alignment" in out


def _calibrate_pass(d):
    """What ``recon calibrate`` writes, through the pipeline's stage functions."""
    from recon.pipeline import calibrate_stage, calibration_document, prepare

    inp = prepare(d / "telemetry.parquet", d / "tle.txt", d / "mission.toml")
    return calibration_document(inp, calibrate_stage(inp))


@pytest.mark.slow
def test_orsted_scenario(tmp_path_factory):
    d = _simulated(tmp_path_factory, "orsted", 3)                 # the scenario's 4 orbits at 1 Hz
    out = _calibrate_pass(d)
    truth = json.loads((d / "truth.json").read_text())
    _check_against_truth(out, truth, observable_offsets=())
    assert out["residual_rms_nT"] < 15.0                     # unmodelled field level, not 100s of nT
    # robust loss keeps most of the (decimated) samples: the disturbances are few at Orsted's latitudes
    assert out["n_used"] > 0.8 * min(out["data"]["n_usable"], CalibrationOptions().max_samples)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 13, 14])
def test_short_spinner_pass_spin_axis_offset_sigma_is_honest(tmp_path_factory, seed):
    """600 s freja passes at 8 Hz: the field magnitude hardly separates the spin-axis offset from a
    slow reference error, which the fit absorbs (post-fit residuals ~1.5 nT white, ~0 correlated).
    Measured 2026-12-20 with the residual-based error model alone: z offset off by 415, -24, -102,
    35 nT at reported 1-sigma 24, 1.5, 4.2, 1.6 nT (17-24 sigma) on these seeds.  With the
    covariance's floor of slow reference error (``ref_error_sigma_nT``) the error is within 3 sigma,
    and the spin-plane offsets keep their accuracy (they are not re-estimated)."""
    d = _simulated(tmp_path_factory, "freja", seed, duration_s=600.0, rate_hz=8.0)
    out = _calibrate_pass(d)
    truth = json.loads((d / "truth.json").read_text())
    scale = physical_parameters(np.array(truth["gain_nT_per_unit"]))[0]
    t_ref = out.get("temp_ref_C", truth["offset_reference_temp_C"])
    o_true = np.array(truth["offset_units"]) + (t_ref - truth["offset_reference_temp_C"]) * np.array(
        truth["offset_temp_units_per_C"])
    err_nT = (np.array(out["offset_units"]) - o_true) * scale
    sig_nT = np.array(out["offset_sigma_units"]) * scale
    assert abs(err_nT[2]) <= N_SIGMA * sig_nT[2], (err_nT, sig_nT)
    assert np.all(np.abs(err_nT[:2]) < 3.0), err_nT                      # nT, spin plane
    assert sig_nT[2] > 20.0                                                  # nT: says it is not determined


@pytest.mark.slow
def test_reference_models_own_error_keeps_the_gains_honest_on_a_partial_orbit(tmp_path_factory):
    """freja seed 16, 30 minutes at 4 Hz (0.3 orbit).  The simulated reference carries IGRF's own
    coefficient error (3 nT x 0.8^(n-1), degrees 1-13); degrees 4-6 of it look, over this arc,
    like a ring current plus a common scale.  Measured 2026-12-24 without the consider term
    (``internal_error_nmax = 0``): ring current +64.6 +- 23.4 nT against -20.4 nT simulated
    (3.6 sigma, and taken as observable), x/y gains 0.172 % low at a 0.055 % sigma (3.1 sigma).
    With it (default, degrees 1-9 at 30 nT RMS at the surface): the ring current is not
    observable (held at 0 nT), the gains 0.028 % low at 0.075 %."""
    d = _simulated(tmp_path_factory, "freja", 16, duration_s=1800.0, rate_hz=4.0)
    truth = json.loads((d / "truth.json").read_text())
    g_true = np.diag(np.array(truth["gain_nT_per_unit"]))
    from recon.pipeline import calibrate_stage, prepare

    def fit(nmax):
        (d / "m.toml").write_text((d / "mission.toml").read_text() + f"\n[calibration]\ninternal_error_nmax = {nmax}\n")
        cal = calibrate_stage(prepare(d / "telemetry.parquet", d / "tle.txt", d / "m.toml"))
        return cal, np.diag(cal.gain) / g_true - 1.0, np.diag(cal.gain_sigma) / g_true

    without, e0, s0 = fit(0)
    assert np.max(np.abs(e0[:2]) / s0[:2]) > 2.5, (e0, s0)              # the failure this term is for
    cal, e, s = fit(9)
    assert np.all(np.abs(e) <= 3.0 * s), (e, s)
    assert np.all(np.abs(e) <= 5e-4), e                                  # the 0.05 % target
    ring = truth["ring_current"]["mean_nT"]
    fitted = cal.extra["external_field_nT"]["ring_current_nT"]
    sig = cal.extra["external_field_sigma_nT"]["ring_current_nT"]
    assert abs(fitted - ring) <= 3.0 * sig, (fitted, sig, ring)
    assert cal.extra["reference_model_error"]["terms"] == 99
    assert np.all(s >= s0)                                               # a consider term only widens


def test_reference_model_error_prior_has_the_stated_surface_rms():
    """The coefficient sigmas of ``internal_error_sigmas_nT`` give the configured RMS vector error
    over the reference sphere through degree 13 (Lowes-Mauersberger: ``R_n = (n+1)(2n+1) s_n^2``),
    checked by sampling coefficients and synthesising their field on a uniform sphere."""
    from recon.calibrate import internal_error_sigmas_nT
    from recon.field import IGRF_REFERENCE_RADIUS_KM, internal_basis_itrs, internal_basis_names

    s = internal_error_sigmas_nT(13, 30.0, 0.8)
    np.testing.assert_allclose(s[2:] / s[1:-1], 0.8)
    n = np.arange(1, 14)
    np.testing.assert_allclose(np.sqrt(np.sum((n + 1) * (2 * n + 1) * s[1:] ** 2)), 30.0, rtol=1e-12)
    rng = np.random.default_rng(11)
    u = rng.normal(size=(3000, 3))
    r = IGRF_REFERENCE_RADIUS_KM * u / np.linalg.norm(u, axis=1, keepdims=True)
    basis = internal_basis_itrs(r, 13)
    sig = np.array([s[int(k[1:].split("_")[0])] for k in internal_basis_names(13)])
    rms = [np.sqrt(np.mean(np.sum(np.einsum("k,knj->nj", sig * rng.normal(size=sig.size), basis) ** 2, axis=1)))
           for _ in range(60)]
    assert abs(np.sqrt(np.mean(np.square(rms))) - 30.0) < 2.0, rms          # nT; sampling error ~1 nT
    for bad in (dict(internal_error_nmax=14), dict(internal_error_nmax=2.5), dict(internal_error_rms_nT=0.0)):
        with pytest.raises(ConfigError, match="internal_error"):
            CalibrationOptions(**bad)


def test_consider_term_widens_the_covariance_by_the_scores_it_moves():
    """``_effective_information`` with a consider column: a reference error along a column that
    the fit's own regressor already has (here the common scale: ``X = |B_ref|``) adds exactly
    ``sigma^2 (A^T X)(A^T X)^T`` to the score covariance, so the information of that direction
    drops and a column orthogonal to every score changes nothing."""
    from recon.calibrate import _effective_information

    rng = np.random.default_rng(5)
    n, p = 400, 3
    j = rng.normal(size=(n, p))
    wt = np.ones(n)
    r = rng.normal(size=n)
    em = dict(dt=1.0, s_white=2.0, s_corr=0.0, tau=60.0)
    base, _ = _effective_information(j, wt, r, em)
    x = j[:, :1] * 1.0                                                   # along the first regressor
    wide, _ = _effective_information(j, wt, r, em, consider=(x, np.array([0.5])))
    h = j.T @ j
    s = 4.0 * h + 0.25 * (j.T @ x) @ (j.T @ x).T                         # nT^2
    np.testing.assert_allclose(wide, h @ np.linalg.inv(s) @ h, rtol=1e-8)
    assert wide[0, 0] < base[0, 0]
    q, _ = np.linalg.qr(np.column_stack([j, rng.normal(size=n)]))
    none, _ = _effective_information(j, wt, r, em, consider=(q[:, 3:], np.array([100.0])))
    np.testing.assert_allclose(none, base, rtol=1e-8)


def test_cli_reports_bad_telemetry_in_one_line(tmp_path):
    from click.testing import CliRunner

    from recon.cli import main

    bad = tmp_path / "telemetry.csv"
    bad.write_text("Time,magx,mag_y,mag_z\n2024-01-01T00:00:00Z,1,2,3\n")
    mission = tmp_path / "mission.toml"
    mission.write_text('[spacecraft]\nprincipal_inertia_kgm2 = [1.0, 2.0, 3.0]\n[magnetometer]\n')
    tle = tmp_path / "tle.txt"
    tle.write_text("x\n")
    res = CliRunner().invoke(main, ["calibrate", str(bad), "--tle", str(tle), "--mission", str(mission),
                                    "-o", str(tmp_path / "c.json")])
    assert res.exit_code != 0
    assert "did you mean 'Time'" in res.output
    assert not (tmp_path / "c.json").exists()


@pytest.mark.parametrize("kw", [dict(ref_error_sigma_nT=-1.0), dict(ref_error_tau_s=0.0)])
def test_reference_error_floor_options_are_validated(kw):
    from recon.errors import ConfigError

    with pytest.raises(ConfigError, match="ref_error"):
        CalibrationOptions(**kw)


def _spin_axis_case(seed: int, d_nT: float, tilt_rad, sweep_deg: float, corr_nT: float = 20.0):
    """A spin axis fixed in GCRS and a reference field whose direction sweeps ``sweep_deg`` over
    1800 s at 8 Hz (a dipole's turns about twice the orbit arc: ~185 deg in 1800 s at 1180 km), the spin-axis component measured with a
    constant error ``d_nT``, 2 nT white noise and ``corr_nT`` of 300 s Gauss-Markov reference error;
    the estimate's axis is the true one tilted by ``tilt_rad`` (about GCRS x and y)."""
    rng = np.random.default_rng(seed)
    n = 14400
    t_ns = (np.arange(n) * 0.125e9).astype(np.int64)
    ang = np.radians(np.linspace(0.0, sweep_deg, n))
    bref = 30000.0 * np.column_stack([np.cos(ang), 0.3 * np.ones(n), np.sin(ang)])
    h_true = np.array([0.5, -0.8, 0.3])
    h_true /= np.linalg.norm(h_true)
    a = np.exp(-0.125 / 300.0)
    gm = lfilter([math.sqrt(1 - a * a) * corr_nT], [1.0, -a], rng.standard_normal(n))
    b_spin = bref @ h_true + d_nT + gm + 2.0 * rng.standard_normal(n)
    h_est = R.from_rotvec([tilt_rad[0], tilt_rad[1], 0.0]).apply(h_true)
    return t_ns, b_spin, np.tile(h_est, (n, 1)), bref


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_spin_axis_offset_fit_recovers_the_error_with_a_tilted_axis(seed):
    """A 150 nT spin-axis error (what the magnitude fit left on freja 1800 s 2024-12-21T06Z seed 12)
    under a 0.3 deg tilt of the estimate's axis, with 20 nT of 300 s reference error: found within
    3 sigma, and that sigma is below 25 nT where the field sweeps 180 deg (measured 18 nT: six
    correlation times of the reference error in the pass; the post-fit residual is 8-17 nT, the
    fit absorbs the rest)."""
    from recon.calibrate import spin_axis_offset_fit

    t_ns, b_spin, axis, bref = _spin_axis_case(seed, 150.0, (math.radians(0.3), math.radians(-0.2)), 180.0)
    fit = spin_axis_offset_fit(t_ns, b_spin, axis, bref, np.ones(t_ns.size), 20.0, 300.0)
    assert fit is not None
    assert abs(fit.error_nT - 150.0) < 3.0 * fit.sigma_nT
    assert 5.0 < fit.sigma_nT < 25.0
    assert fit.rms_nT < 40.0


def test_spin_axis_offset_fit_sigma_grows_on_a_narrow_sweep():
    """With the field direction sweeping 20 deg instead of 180 the tilt and the error trade: the
    sigma says so (>= 3x the wide sweep's) rather than reporting the white-noise accuracy."""
    from recon.calibrate import spin_axis_offset_fit

    wide = spin_axis_offset_fit(*_spin_axis_case(4, 50.0, (0.0, 0.0), 180.0), np.ones(14400), 20.0, 300.0)
    narrow = spin_axis_offset_fit(*_spin_axis_case(4, 50.0, (0.0, 0.0), 20.0), np.ones(14400), 20.0, 300.0)
    assert narrow.sigma_nT > 3.0 * wide.sigma_nT
    assert abs(narrow.error_nT - 50.0) < 3.0 * narrow.sigma_nT


def test_spin_axis_offset_fit_needs_samples():
    from recon.calibrate import spin_axis_offset_fit

    t_ns, b_spin, axis, bref = _spin_axis_case(5, 0.0, (0.0, 0.0), 180.0)
    w = np.zeros(t_ns.size)
    w[:5] = 1.0
    assert spin_axis_offset_fit(t_ns, b_spin, axis, bref, w, 20.0, 300.0) is None


def test_spin_axis_offset_fit_says_which_input_has_the_wrong_shape():
    from recon.calibrate import spin_axis_offset_fit

    t_ns, b_spin, axis, bref = _spin_axis_case(5, 0.0, (0.0, 0.0), 180.0)
    with pytest.raises(InputError, match=r"axis_gcrs must have shape \(14400, 3\)"):
        spin_axis_offset_fit(t_ns, b_spin, axis[:, :2], bref, np.ones(t_ns.size), 20.0, 300.0)
    with pytest.raises(InputError, match="weights"):
        spin_axis_offset_fit(t_ns, b_spin, axis, bref, np.ones(3), 20.0, 300.0)
    with pytest.raises(InputError, match="ref_tau_s"):
        spin_axis_offset_fit(t_ns, b_spin, axis, bref, np.ones(t_ns.size), 20.0, 0.0)
