"""Adaptive-noise MEKF (recon.gyro.akf), the IMU entry point and the spacecraft entry point.

Synthetic truth is generated here, independently of the filters: a smooth body rate profile
integrated with the exact exponential map at 4x the output rate, sensors
``gyro = w + bias + noise``, ``acc = R^T (a_lin - g) + noise`` (NED, g down), ``mag = R^T m``.
"""

import math
from dataclasses import replace
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from recon import rotations as rot
from recon.errors import ConvergenceError, InputError
from recon.gyro import (AkfOptions, ImuOptions, akf_filter, akf_filter_reference,
                        estimate_imu, estimate_spacecraft)
from recon.gyro.common import F_UP_NED, heading_invariant_error_deg, mag_ref_ned, ned_to_enu
from recon.gyro.estimate import SpacecraftOptions

from conftest import simulate_run_score

DEG = math.pi / 180
G = 9.80665
DIP = 67 * DEG
BROAD = Path(__file__).resolve().parents[2] / "shared" / "data" / "broad" / "02_undisturbed_slow_rotation_B.hdf5"


def truth_motion(n, dt_s, seed=0, amp=0.6, f_hz=(0.05, 0.3)):
    """Truth ``q_nav_from_body (n, 4)`` and body rates ``(n, 3)`` (rad/s) of a smooth tumbling motion.

    The rate of sample ``k`` is the mean over ``(t_k-1, t_k]`` (what an integrating gyro reports
    and what the filters assume).
    """
    rng = np.random.default_rng(seed)
    f = rng.uniform(*f_hz, size=3)
    ph = rng.uniform(0, 2 * np.pi, size=3)
    sub = 4
    tt = np.arange(n * sub) * dt_s / sub
    w = amp * np.sin(2 * np.pi * f[None] * tt[:, None] + ph[None])
    q0 = Rotation.from_euler("zyx", rng.uniform(-60, 60, 3), degrees=True).as_quat()
    # exact strapdown product q_k = q0 (x) dq_0 (x) ... (x) dq_k-1 as a parallel prefix scan
    dq = rot.rotvec_to_quat(w * dt_s / sub)
    dq = np.concatenate([[[0.0, 0.0, 0.0, 1.0]], dq[:-1]])
    s = 1
    while s < len(dq):
        dq[s:] = rot.quat_multiply(dq[:-s], dq[s:])
        s *= 2
    q = rot.quat_normalize(rot.quat_multiply(np.broadcast_to(q0, dq.shape), dq))[::sub]
    w_mean = np.empty((n, 3))
    w_mean[0] = w[0]
    w_mean[1:] = w[: (n - 1) * sub].reshape(n - 1, sub, 3).mean(axis=1)
    return q, w_mean


def imu_sensors(q, w, seed=1, bias=(0.0, 0.0, 0.0), acc_lin_ned=None, mag_scale=None, mag_extra_ned=None):
    rng = np.random.default_rng(seed)
    n = len(q)
    rt = np.swapaxes(rot.quat_to_dcm(q), 1, 2)
    a_lin = np.zeros((n, 3)) if acc_lin_ned is None else acc_lin_ned
    f_ned = a_lin - np.array([0.0, 0.0, G])  # specific force = a - g, g = +G down
    acc = np.einsum("nij,nj->ni", rt, f_ned) + rng.normal(scale=0.03, size=(n, 3))
    m_ned = 48.0 * np.broadcast_to(mag_ref_ned(DIP), (n, 3)).copy()
    if mag_extra_ned is not None:
        m_ned = m_ned + mag_extra_ned
    mag = np.einsum("nij,nj->ni", rt, m_ned) + rng.normal(scale=0.2, size=(n, 3))
    gyr = w + np.asarray(bias) + rng.normal(scale=0.003, size=(n, 3))
    return gyr, acc, mag


def rms_deg(q, q_true, sl=slice(None)):
    return math.degrees(math.sqrt(np.nanmean(rot.quat_angle_rad(q[sl], q_true[sl]) ** 2)))


# ------------------------------------------------------------------ conventions


@pytest.mark.parametrize("method", ["triad", "quest", "csmo", "akf"])
def test_static_level_facing_north_is_identity(method):
    """Body x north, z down, at rest: acc = (0, 0, -g), mag = m0 (cos dip, 0, sin dip) -> identity."""
    n = 300
    t = np.arange(n) / 100.0
    acc = np.broadcast_to([0.0, 0.0, -G], (n, 3))
    mag = np.broadcast_to(40.0 * mag_ref_ned(DIP), (n, 3))
    q = estimate_imu(t, np.zeros((n, 3)), acc, mag, method).q_ned_from_body
    assert np.max(rot.quat_angle_rad(q, np.array([0, 0, 0, 1.0]))) < 1e-6


@pytest.mark.parametrize("method", ["triad", "csmo", "akf"])
def test_static_facing_east_pitched_up(method):
    """Heading 90 deg (nose east), pitch +20 deg: scipy 'ZYX' yaw-pitch-roll in NED."""
    truth = Rotation.from_euler("ZYX", [90, 20, 0], degrees=True)
    n = 300
    t = np.arange(n) / 100.0
    acc = np.broadcast_to(truth.inv().apply([0.0, 0.0, -G]), (n, 3))
    mag = np.broadcast_to(truth.inv().apply(40.0 * mag_ref_ned(DIP)), (n, 3))
    q = estimate_imu(t, np.zeros((n, 3)), acc, mag, method).q_ned_from_body
    # the nose (body x) points east and up
    nose = Rotation.from_quat(q[-1]).apply([1.0, 0, 0])
    assert np.allclose(nose, [0.0, math.cos(20 * DEG), -math.sin(20 * DEG)], atol=1e-6)


def test_ned_to_enu_maps_north_east_down():
    q_enu = ned_to_enu(np.array([0, 0, 0, 1.0]))
    r = Rotation.from_quat(q_enu)
    assert np.allclose(r.apply([1.0, 0, 0]), [0, 1, 0])  # north
    assert np.allclose(r.apply([0, 1.0, 0]), [1, 0, 0])  # east
    assert np.allclose(r.apply([0, 0, 1.0]), [0, 0, -1])  # down


# ------------------------------------------------------------------ filter core


def test_compiled_loop_matches_reference_loop():
    q, w = truth_motion(600, 0.01, seed=3)
    gyr, acc, mag = imu_sensors(q, w, bias=(0.01, -0.02, 0.005))
    acc[50:60] = np.nan
    mag[100:110] = np.nan
    mag[200:450] += np.array([15.0, -10.0, 5.0])  # exercises the gates and the recovery
    dt = np.r_[0.0, np.full(599, 0.01)]
    opt = AkfOptions(mag_norm_ref=48.0, mag_dip_ref_rad=DIP, max_reject_s=1.0)
    a = akf_filter(dt, gyr, acc, F_UP_NED, mag, [1.0, 0, 0], q[0], None, opt)
    b = akf_filter_reference(dt, gyr, acc, F_UP_NED, mag, [1.0, 0, 0], q[0], None, opt)
    assert np.max(np.abs(a.q_nav_from_body - b.q_nav_from_body)) < 1e-10
    assert np.max(np.abs(a.bias_body_rad_s - b.bias_body_rad_s)) < 1e-10
    assert np.max(np.abs(a.sigma_body_rad - b.sigma_body_rad)) < 1e-10
    assert np.array_equal(a.used2, b.used2)


def test_measurement_noise_follows_ra0_plus_kr_alpha():
    """Seed eq. 41-42: the variance used is R_a0 + K_R * alpha with alpha = angle(pred. gravity, f)."""
    n = 400
    q, w = truth_motion(n, 0.01, seed=4)
    gyr, acc, mag = imu_sensors(q, w)
    opt = AkfOptions(sigma1_0=0.05, k_r_per_rad=0.4, mag_norm_ref=48.0, mag_dip_ref_rad=DIP)
    r = akf_filter(np.r_[0.0, np.full(n - 1, 0.01)], gyr, acc, F_UP_NED, mag, [1.0, 0, 0], q[0], None, opt)
    # predicted gravity at step k = propagation of the previous estimate: recompute independently
    alpha = np.empty(n)
    qprev = q[0]
    for k in range(n):
        qp = rot.quat_multiply(qprev, rot.rotvec_to_quat((gyr[k] - (r.bias_body_rad_s[k - 1] if k else 0))
                                                         * (0.01 if k else 0.0)))
        up = Rotation.from_quat(qp).inv().apply(F_UP_NED)
        alpha[k] = math.acos(np.clip(up @ acc[k] / np.linalg.norm(acc[k]), -1, 1))
        qprev = r.q_nav_from_body[k]
    assert np.allclose(r.r1_var, 0.05 ** 2 + 0.4 * alpha, rtol=0, atol=1e-9)


def _incl_rms_deg(q, q_true):
    up = Rotation.from_quat(q).inv().apply(F_UP_NED)
    up_true = Rotation.from_quat(q_true).inv().apply(F_UP_NED)
    return math.degrees(math.sqrt(np.mean(np.arccos(np.clip(np.sum(up * up_true, axis=1), -1, 1)) ** 2)))


def test_adaptive_noise_reduces_tilt_error_under_linear_acceleration():
    """Sustained 2 m/s^2 horizontal accelerations (4 s of every 12 s): the causal filter with
    K_R > 0 tilts less than with constant R (the seed's claim, sec. 3.2 and 4.2, for roll/pitch).
    Measured: 5.4 vs 6.9 deg inclination RMS."""
    n, dt_s = 6000, 0.01
    q, w = truth_motion(n, dt_s, seed=6, amp=0.3)
    t = np.arange(n) * dt_s
    a_lin = np.zeros((n, 3))
    on = (np.sin(2 * np.pi * t / 12.0) > 0.3)
    a_lin[on, 0] = 2.0
    gyr, acc, mag = imu_sensors(q, w, acc_lin_ned=a_lin)
    e_const = _incl_rms_deg(estimate_imu(t, gyr, acc, mag, "akf", ImuOptions(
        smooth=False, akf=AkfOptions(sigma1_0=0.05, k_r_per_rad=0.0))).q_ned_from_body, q)
    e_adapt = _incl_rms_deg(estimate_imu(t, gyr, acc, mag, "akf", ImuOptions(
        smooth=False, akf=AkfOptions(sigma1_0=0.05, k_r_per_rad=0.25))).q_ned_from_body, q)
    assert e_adapt < 0.85 * e_const


@pytest.mark.slow
@pytest.mark.parametrize("method", ["csmo", "akf"])
def test_gyro_bias_is_estimated(method):
    n, dt_s = 30000, 0.01  # 300 s from a moving start: the csmo heading loop (1/K = 25 s) is slow
    bias = np.array([0.5, -0.35, 0.2]) * DEG
    q, w = truth_motion(n, dt_s, seed=8)
    gyr, acc, mag = imu_sensors(q, w, bias=bias)
    t = np.arange(n) * dt_s
    # csmo: the default bias loop (damping 2) is tuned for logs that start at rest; from a moving
    # start with an unknown 0.5 deg/s bias use the faster critically damped loop (zeta = 1)
    opt = ImuOptions(smooth=False, csmo_bias_damping=1.0) if method == "csmo" else ImuOptions(smooth=False)
    res = estimate_imu(t, gyr, acc, mag, method, opt)
    tail = slice(2 * n // 3, None)
    assert np.max(np.abs(res.bias_body_rad_s[tail].mean(axis=0) - bias)) < 0.02 * DEG
    assert rms_deg(res.q_ned_from_body, q, tail) < 0.3


@pytest.mark.parametrize("method", ["csmo", "akf"])
def test_magnetic_disturbance_is_rejected(method):
    """A 10 s, 30 uT field disturbance (norm and dip change): heading stays, TRIAD is thrown off."""
    n, dt_s = 6000, 0.01
    q, w = truth_motion(n, dt_s, seed=9, amp=0.3)
    t = np.arange(n) * dt_s
    extra = np.zeros((n, 3))
    extra[(t > 25) & (t < 35)] = [0.0, 30.0, -10.0]
    gyr, acc, mag = imu_sensors(q, w, mag_extra_ned=extra)
    dist = (t > 25) & (t < 35)
    e = estimate_imu(t, gyr, acc, mag, method).q_ned_from_body
    e_triad = estimate_imu(t, gyr, acc, mag, "triad").q_ned_from_body
    assert rms_deg(e_triad, q, dist) > 15.0
    assert rms_deg(e, q, dist) < 1.5
    assert rms_deg(e, q) < 1.0


def test_unknown_method_and_bad_time_raise():
    t = np.arange(5.0)
    z = np.zeros((5, 3))
    with pytest.raises(InputError, match="unknown IMU method"):
        estimate_imu(t, z, z, z, "ukf")
    with pytest.raises(InputError, match="strictly increasing"):
        estimate_imu(np.array([0, 1, 1, 2, 3.0]), z, z, z, "akf")


# ------------------------------------------------------------------ spacecraft


def spacecraft_case(seed=11, hours=1.5, step_s=2.0, bias_deg_s=0.01):
    """LEO-like case: inertial references rotate once per 95 min orbit, the body tumbles slowly."""
    rng = np.random.default_rng(seed)
    n = int(hours * 3600 / step_s)
    t_s = np.arange(n) * step_s
    q, w = truth_motion(n, step_s, seed=seed, amp=0.01, f_hz=(0.0005, 0.003))
    u = 2 * np.pi * t_s / (95 * 60.0)
    # field direction sweeps like a dipole seen from a polar orbit; Sun fixed in inertial space
    b_ref = 30000.0 * np.stack([np.cos(u) * 0.5, 0.3 * np.sin(2 * u), -np.sin(u) - 0.2], 1)
    sun_ref = np.broadcast_to(np.array([0.6, 0.7, 0.39]) / np.linalg.norm([0.6, 0.7, 0.39]), (n, 3)).copy()
    rt = np.swapaxes(rot.quat_to_dcm(q), 1, 2)
    b_body = np.einsum("nij,nj->ni", rt, b_ref) + rng.normal(scale=100.0, size=(n, 3))  # IGRF error ~100 nT
    sun_body = np.einsum("nij,nj->ni", rt, sun_ref) + rng.normal(scale=0.05 * DEG, size=(n, 3))
    eclipse = np.cos(u - 1.0) < -0.6  # ~35 % of the orbit
    sun_body[eclipse] = np.nan
    gyro = w + np.full(3, bias_deg_s * DEG) * np.array([1, -1, 0.5]) + rng.normal(scale=1e-4 / math.sqrt(step_s),
                                                                                size=(n, 3))
    t_ns = (1_700_000_000 * 10**9 + t_s * 1e9).astype(np.int64)
    return t_ns, gyro, b_body, b_ref, sun_body, sun_ref, q, eclipse


@pytest.mark.parametrize("method", ["akf", "csmo"])
def test_spacecraft_three_axis_error_below_half_degree(method):
    t_ns, gyro, b_body, b_ref, sun_body, sun_ref, q_true, ecl = spacecraft_case()
    # truth_motion's gyro reports the mean rate of each interval (an integrating gyro)
    q, sig, bias = estimate_spacecraft(t_ns, gyro, b_body, b_ref, sun_body, sun_ref, method=method,
                                       options=SpacecraftOptions(gyro_samples="interval_mean"))
    err = rms_deg(q, q_true)
    assert err < 0.5
    assert rms_deg(q, q_true, ecl) < 0.5  # gyro-propagated through eclipse
    assert sig.shape == (len(t_ns), 3) and np.all(np.isfinite(sig))
    if method == "akf":
        # the filter's sigma is honest within a factor of 2.5 over the pass
        per_axis = math.degrees(math.sqrt(np.mean(rot.quat_angle_rad(q, q_true) ** 2) / 3))
        assert 0.4 < per_axis / np.sqrt(np.mean(sig ** 2)) < 2.5


def test_spacecraft_without_any_two_vector_epoch_raises():
    t_ns, gyro, b_body, b_ref, sun_body, sun_ref, *_ = spacecraft_case(hours=0.1)
    sun_body[:] = np.nan
    with pytest.raises(ConvergenceError, match="magnetometer-only"):
        estimate_spacecraft(t_ns, gyro, b_body, b_ref, sun_body, sun_ref)


# ------------------------------------------------------------------ real data (BROAD)


def _broad():
    h5py = pytest.importorskip("h5py")
    if not BROAD.exists():
        pytest.skip(f"BROAD trial not found at {BROAD}")
    with h5py.File(BROAD, "r") as f:
        d = {k: f[k][()] for k in ("imu_gyr", "imu_acc", "imu_mag", "opt_quat", "movement")}
        fs = float(f.attrs["sampling_rate"])
    return d, fs


# Measured on 02_undisturbed_slow_rotation_B (recon 0.1.0, same process, benchmarks/bench_broad.py):
# csmo 0.52 / akf 0.42 deg forward-backward, 0.94 / 0.81 deg causal; vqf.offlineVQF 0.44,
# vqf.VQF (online) 0.83, ahrs Madgwick (default gain) 1.15 deg. Targets: 1.2 x VQF (offline
# VQF for the offline products = 0.53, online VQF for causal ones = 1.0) and below Madgwick; the
# bounds are the achieved numbers plus a few hundredths of a degree for platform rounding.
BROAD_BOUND_DEG = {("csmo", True): 0.55, ("akf", True): 0.46, ("csmo", False): 0.99, ("akf", False): 0.86}


@pytest.mark.slow
@pytest.mark.parametrize("method,smooth", list(BROAD_BOUND_DEG))
def test_broad_heading_invariant_rmse(method, smooth):
    d, fs = _broad()
    t = np.arange(len(d["imu_gyr"])) / fs
    res = estimate_imu(t, d["imu_gyr"], d["imu_acc"], d["imu_mag"], method, ImuOptions(smooth=smooth))
    s = heading_invariant_error_deg(ned_to_enu(res.q_ned_from_body), d["opt_quat"][:, [1, 2, 3, 0]],
                                    d["movement"].astype(bool))
    assert s["total_rmse_deg"] < BROAD_BOUND_DEG[(method, smooth)]


# ------------------------------------------------------------------ simulator (recon.sim) cubesat


@pytest.mark.slow
@pytest.mark.parametrize("method,bound_deg", [("akf", 0.5), ("csmo", 0.5)])
def test_simulated_cubesat_three_axis_error(method, bound_deg):
    """The simulator's ``cubesat`` pass (gyro bias ~0.01 deg/s, coarse Sun sensors, eclipse):
    magnetometer calibrated attitude-independently, IGRF and the Sun ephemeris along the TLE orbit.

    Measured (seed 1, 30 min at 2 Hz): akf 0.20 deg, csmo 0.30 deg RMS 3-axis error.  Through
    ``recon run`` (akf, 2026-12-20): 0.27 deg with end-point rate propagation, 0.12 deg (and 24 ->
    100 % of samples within 3 sigma) with :func:`recon.gyro.common.interval_rates`.
    """
    import recon.sim.truth as truth_mod
    from recon.calibrate import apply_calibration, calibrate_scalar
    from recon.field import igrf_gcrs
    from recon.io.tle import read_elements
    from recon.orbit import orbit_gcrs
    from recon.sun import sun_gcrs_unit

    from recon.config import load_mission
    from recon.sim.writer import write_simulation

    sim = truth_mod.simulate("cubesat", seed=1, duration_s=1800.0, rate_hz=2.0)

    with tempfile.TemporaryDirectory() as d:
        write_simulation(sim, d)
        tel = pd.read_parquet(f"{d}/telemetry.parquet")
        tru = pd.read_parquet(f"{d}/truth.parquet")
        mission = load_mission(f"{d}/mission.toml")
        elements = read_elements(open(f"{d}/tle.txt").read())
    t_ns = tel["time"].dt.tz_convert("UTC").dt.tz_localize(None).to_numpy().astype("datetime64[ns]").astype(np.int64)
    raw = tel[["mag_x", "mag_y", "mag_z"]].to_numpy(float)
    mg = mission.magnetometer
    b_ref = igrf_gcrs(t_ns, orbit_gcrs(elements, t_ns).r_gcrs_km)
    cal = calibrate_scalar(raw, np.linalg.norm(b_ref, axis=1), prior=mg, t_ns=t_ns)
    b_body = rot.quat_rotate(np.asarray(mg.sensor_to_body_quat_xyzw), apply_calibration(cal, raw))
    q, sig, bias = estimate_spacecraft(t_ns, tel[["gyro_x", "gyro_y", "gyro_z"]].to_numpy(float), b_body, b_ref,
                                       tel[["sun_x", "sun_y", "sun_z"]].to_numpy(float), sun_gcrs_unit(t_ns),
                                       method=method)
    q_true = tru[["qx", "qy", "qz", "qw"]].to_numpy()
    assert tru["eclipse"].any()  # the case includes an eclipse
    assert rms_deg(q, q_true) < bound_deg
    true_bias = tru[["gyro_bias_x_rad_s", "gyro_bias_y_rad_s", "gyro_bias_z_rad_s"]].to_numpy()
    assert np.max(np.abs(bias[-1] - true_bias[-1])) < 0.005 * DEG  # deg/s


@pytest.mark.parametrize("method", ["csmo", "akf"])
def test_missing_magnetometer_samples_keep_the_tilt_corrected(method):
    """20 s without magnetometer (NaN, e.g. a dropped sensor): tilt stays locked to gravity."""
    n, dt_s = 6000, 0.01
    q, w = truth_motion(n, dt_s, seed=12, amp=0.3)
    gyr, acc, mag = imu_sensors(q, w, bias=(0.002, -0.002, 0.001))  # ~0.1 deg/s, unknown at start
    t = np.arange(n) * dt_s
    gap = (t > 20) & (t < 40)
    mag[gap] = np.nan
    e = estimate_imu(t, gyr, acc, mag, method, ImuOptions(smooth=False)).q_ned_from_body
    assert _incl_rms_deg(e[gap], q[gap]) < 0.5


@pytest.mark.parametrize("method", ["csmo", "akf"])
def test_attached_magnet_is_rejected_by_the_heading_gate(method):
    """A body-fixed 19 uT offset for 30 s (a magnet on the sensor): norm and dip stay plausible at
    some attitudes, the heading-innovation gate still rejects it. Measured: akf 0.3, csmo 0.6 deg;
    without the gate (heading_gate 0) 5-10 deg."""
    n, dt_s = 6000, 0.01
    q, w = truth_motion(n, dt_s, seed=13, amp=0.5)
    gyr, acc, mag = imu_sensors(q, w)
    t = np.arange(n) * dt_s
    dist = (t > 20) & (t < 50)
    mag[dist] += np.array([15.0, -10.0, 5.0])
    e = estimate_imu(t, gyr, acc, mag, method, ImuOptions(smooth=False)).q_ned_from_body
    off = ImuOptions(smooth=False, csmo_heading_gate_deg=0.0,
                     akf=replace(ImuOptions().akf, heading_gate=0.0))
    e_off = estimate_imu(t, gyr, acc, mag, method, off).q_ned_from_body
    assert rms_deg(e, q, dist) < 1.5
    assert rms_deg(e_off, q, dist) > 2 * rms_deg(e, q, dist)


@pytest.mark.parametrize("method", ["csmo", "akf"])
def test_heading_recovers_after_a_permanent_field_change(method):
    """The field turns by 40 deg about the vertical at t = 20 s and stays (a new place): after the
    gate's max_reject_s the estimate follows the new magnetic north."""
    n, dt_s = 9000, 0.01
    q, w = truth_motion(n, dt_s, seed=14, amp=0.3)
    t = np.arange(n) * dt_s
    gyr, acc, mag = imu_sensors(q, w)
    turn = Rotation.from_euler("z", 40, degrees=True)
    late = t > 20
    # the body sees the field of a frame turned by 40 deg: truth in that frame = turn^-1 * q
    q_new = (turn.inv() * Rotation.from_quat(q[late])).as_quat()
    mag[late] = Rotation.from_quat(q_new).inv().apply(48.0 * mag_ref_ned(DIP))
    e = estimate_imu(t, gyr, acc, mag, method, ImuOptions(smooth=False)).q_ned_from_body
    tail = t > 75
    assert rms_deg(e[tail], q_new[t[late] > 75]) < 2.0


def test_interval_rates_integrate_a_tumbling_body_to_third_order():
    """Torque-free asymmetric body (a 3U CubeSat's inertia, 4 deg/s tumble) integrated with
    scipy's RK45 at 1e-12 tolerance, gyro sampled at 1 Hz (instantaneous rate).  Propagating each
    interval with its end-point rate drifts by degrees in 120 s; the two-sample trapezoid + coning
    rule of ``interval_rates`` stays within 0.05 deg (measured 0.036 deg; 0.072 deg without the
    coning term)."""
    from scipy.integrate import solve_ivp

    from recon.gyro.common import interval_rates

    inertia = np.array([0.033, 0.034, 0.008])

    def rhs(_, y):
        w, q = y[:3], y[3:]
        dw = -np.cross(w, inertia * w) / inertia
        wx, wy, wz = w
        omega = 0.5 * np.array([[0, wz, -wy, wx], [-wz, 0, wx, wy], [wy, -wx, 0, wz], [-wx, -wy, -wz, 0]])
        return np.concatenate([dw, omega @ q])     # dq/dt = q (x) (w/2), scalar-last

    w0 = np.radians([3.0, 1.0, 2.5])
    t = np.arange(0.0, 121.0, 1.0)
    sol = solve_ivp(rhs, (0, 120), np.concatenate([w0, [0, 0, 0, 1.0]]), t_eval=t, rtol=1e-12, atol=1e-12)
    w, q_true = sol.y[:3].T, sol.y[3:].T
    dt = np.r_[0.0, np.diff(t)]

    def propagate(rates):
        q = np.empty((t.size, 4))
        q[0] = q_true[0]
        for k in range(1, t.size):
            q[k] = rot.quat_normalize(rot.quat_multiply(q[k - 1], rot.rotvec_to_quat(rates[k] * dt[k])))
        return q

    def err_deg(q):
        return np.degrees(np.linalg.norm(rot.quat_to_rotvec(rot.quat_multiply(rot.quat_conj(q_true), q)), axis=1))

    assert err_deg(propagate(w)).max() > 1.0                       # deg: end-point rule
    assert err_deg(propagate(interval_rates(dt, w))).max() < 0.05  # deg


@pytest.mark.slow
def test_cubesat_pass_at_1hz_accurate_and_honest(tmp_path):
    """``recon run`` on the simulator's cubesat (tumbling at 1-4 deg/s) sampled at 1 Hz, 54 %
    in eclipse.  Measured 2026-12-20, seed 1: with end-point rate propagation 0.41 deg 3-axis RMS
    and 40 % of samples within 3 sigma (seeds 1-6: 0.34-0.96 deg, 0-62 %); with
    ``interval_rates`` 0.082 deg and 100 % (seeds 1-6: 0.075-0.126 deg, 99.3-100 %)."""
    rms, inside = simulate_run_score(tmp_path, "cubesat", 1, 3600.0, 1.0)
    assert rms < 0.15 and inside >= 0.95, (rms, inside)                     # deg


def test_gyro_samples_option_is_validated():
    with pytest.raises(InputError, match="gyro_samples"):
        SpacecraftOptions(gyro_samples="average")


@pytest.mark.slow
def test_cubesat_pass_at_10hz_is_honest(tmp_path):
    """Same cubesat (seed 2, 60 % in eclipse) at 10 Hz.  Measured 2026-12-20: with the vector
    sigmas per sample at any rate the 10x more samples were taken as 10x more information about a
    slow error: 0.112 deg with 68 % of samples within 3 sigma; stated at 1 Hz and scaled by
    sqrt(rate) (``sigma_ref_rate_hz``): 0.105 deg, 99.1 %."""
    rms, inside = simulate_run_score(tmp_path, "cubesat", 2, 3600.0, 10.0)
    assert rms < 0.15 and inside >= 0.95, (rms, inside)                     # deg


def test_stretch_after_a_gap_without_two_vectors_is_reported_unknown():
    """A gap, then only the magnetometer (no Sun): nothing ties the attitude after the gap to the
    one before it, so that stretch is reported with a 180 deg sigma instead of a confident value."""
    t_ns, gyro, b_body, b_ref, sun_body, sun_ref, q_true, ecl = spacecraft_case(hours=0.5)
    n = len(t_ns)
    t_ns = t_ns.copy()
    t_ns[n // 2:] += 60 * 10**9                                   # a 60 s gap at the middle
    sun_body = sun_body.copy()
    sun_body[n // 2:] = np.nan                                    # no Sun after it
    q, sig, _ = estimate_spacecraft(t_ns, gyro, b_body, b_ref, sun_body, sun_ref, method="akf",
                                    options=SpacecraftOptions(gyro_samples="interval_mean"))
    assert np.all(sig[n // 2:] == 180.0)
    assert np.all(sig[: n // 2] < 5.0) and np.all(np.isfinite(q))


def test_integrate_quat_matches_a_loop_of_strapdown_steps():
    from recon.gyro.common import integrate_quat, propagate_quat

    rng = np.random.default_rng(3)
    w = rng.normal(0.0, 0.1, (37, 3))
    dt = rng.uniform(0.1, 1.0, 37)
    q0 = rot.quat_normalize(rng.normal(size=4))
    q = integrate_quat(q0, w, dt)
    ref = [q0]
    for k in range(1, 37):
        ref.append(rot.quat_normalize(propagate_quat(ref[-1], w[k], dt[k])))
    np.testing.assert_allclose(q, np.array(ref), atol=1e-12)


def test_non_finite_samples_of_the_gyro_path_are_reported_unknown(monkeypatch):
    import recon.gyro.estimate as ge

    real = ge._one_record

    def broken(*a, **k):
        q, s, b = real(*a, **k)
        q, s = q.copy(), s.copy()
        q[50:60] = np.nan
        return q, s, b

    monkeypatch.setattr(ge, "_one_record", broken)
    t_ns, gyro, b_body, b_ref, sun_body, sun_ref, q_true, ecl = spacecraft_case(hours=0.5)
    q, sig, _ = estimate_spacecraft(t_ns, gyro, b_body, b_ref, sun_body, sun_ref, method="akf",
                                    options=SpacecraftOptions(gyro_samples="interval_mean"))
    assert np.all(np.isfinite(q)) and np.all(sig[50:60] == 180.0) and np.all(sig[:50] < 180.0)
