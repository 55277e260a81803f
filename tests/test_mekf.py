"""recon.mekf: the forward MEKF and the estimator entry point on synthetic truth made here
(a torque-free Freja-like spinner at 10 rpm in a dipole field along a circular orbit,
integrated independently with scipy's DOP853), compiled vs reference path, input errors."""

import dataclasses
import math

import numba
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from recon import mekf
from recon.config import options_from_mapping
from recon.detect import DetectorOptions
from recon.errors import ConfigError, InputError, MemoryBudgetError
from recon.rotations import quat_conj, quat_multiply, quat_rotate, quat_to_rotvec, rotvec_to_quat

INERTIA = np.array([118.0, 131.0, 159.7])  # Freja, kg m^2 (thesis table 7.2 era values)
T0_NS = 765_000_000_000_000_000  # 1994-03-29, an arbitrary epoch


def dipole_field_nT(r_km):
    """Axial dipole, 30000 nT at the equator at 6371.2 km (a stand-in for IGRF's main term)."""
    m = np.array([0.0, 0.0, -1.0])
    rn = np.linalg.norm(r_km, axis=1, keepdims=True)
    u = r_km / rn
    return 30000.0 * (6371.2 / rn) ** 3 * (3 * (u @ m)[:, None] * u - m)


def synth_spinner(duration_s=600.0, rate_hz=8.0, w0=(0.01, -0.005, 1.047), noise_nT=1.5, seed=1,
                  inertia_change_at_s=None, new_spin_inertia=153.4, fac=None, fac_dir="east"):
    """Truth and measurements.  ``inertia_change_at_s``: the spin-axis inertia changes to
    ``new_spin_inertia`` with the body momentum conserved, and eclipse starts there.
    ``fac = (t_start_s, t_stop_s, amp_nT)``: a field-aligned-current-like perturbation
    perpendicular to B, smooth-edged: along B x r (magnetic east of this axial dipole, where an
    oval-aligned current sheet puts it) or, with ``fac_dir="north"``, turned 90 deg about B."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    R, mu, inc = 7000.0, 398600.4418, math.radians(63.0)
    ang = math.sqrt(mu / R**3) * t
    r = R * np.stack([np.cos(ang), np.sin(ang) * np.cos(inc), np.sin(ang) * np.sin(inc)], 1)
    q0 = rotvec_to_quat(np.array([0.3, -0.5, 0.2]))
    inr_a = INERTIA.copy()
    inr_b = INERTIA.copy()
    inr_b[2] = new_spin_inertia

    def rhs(inr):
        def f(_, y):
            q, h = y[:4], y[4:]
            w = h / inr
            return np.r_[0.5 * quat_multiply(q, np.r_[w, 0.0]), np.cross(h, w)]
        return f

    tc = duration_s + 1 if inertia_change_at_s is None else inertia_change_at_s
    y0 = np.r_[q0, INERTIA * np.asarray(w0)]
    seg1 = t[t < tc]
    s1 = solve_ivp(rhs(inr_a), (0, max(tc, t[-1]) if tc > t[-1] else tc), y0, t_eval=seg1, rtol=1e-12,
                   atol=1e-12, method="DOP853", dense_output=True)
    Y = s1.y.T
    inr_t = np.tile(inr_a, (t.size, 1))
    if tc <= t[-1]:
        yc = s1.sol(tc)
        seg2 = t[t >= tc]
        s2 = solve_ivp(rhs(inr_b), (tc, t[-1]), yc, t_eval=seg2, rtol=1e-12, atol=1e-12, method="DOP853")
        Y = np.vstack([Y, s2.y.T])
        inr_t[t >= tc] = inr_b
    q = Y[:, :4] / np.linalg.norm(Y[:, :4], axis=1, keepdims=True)
    h = Y[:, 4:]
    b = dipole_field_nT(r)
    pert = np.zeros_like(b)
    disturbed = np.zeros(t.size, bool)
    if fac is not None:
        a, z, amp = fac
        d = np.cross(b, r)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        if fac_dir == "north":
            d = np.cross(b / np.linalg.norm(b, axis=1, keepdims=True), d)
        shape = np.clip(np.minimum(t - a, z - t) / 5.0, 0, 1) * (1 + 0.5 * np.sin(2 * np.pi * t / 20.0))
        pert = amp * shape[:, None] * d
        disturbed = np.linalg.norm(pert, axis=1) > 50.0
    z_body = quat_rotate(quat_conj(q), b + pert) + noise_nT * rng.standard_normal((t.size, 3))
    t_ns = np.round(t * 1e9).astype(np.int64) + T0_NS
    return dict(t_ns=t_ns, z=z_body, b=b, r=r, q=q, w=h / inr_t, inertia_t=inr_t, eclipse=t >= tc,
                disturbed=disturbed)


def axis_err_deg(q_est, q_true):
    """Body-axis error angles (deg): rotvec of q_est^-1 ⊗ q_true."""
    return np.degrees(quat_to_rotvec(quat_multiply(quat_conj(q_est), q_true)))


@pytest.fixture(scope="module")
def quiet_pass():
    return synth_spinner(duration_s=900.0)


@pytest.fixture(scope="module")
def quiet_estimate(quiet_pass):
    d = quiet_pass
    return mekf.estimate(d["t_ns"], d["z"], d["b"], d["r"], d["eclipse"], None, INERTIA, "spinner", 1.5)


def test_no_prior_spinner_converges_and_is_accurate(quiet_pass, quiet_estimate):
    d, est = quiet_pass, quiet_estimate
    e = axis_err_deg(est.q_gcrs_from_body, d["q"])
    rms = np.sqrt(np.mean(e**2, axis=0))
    # issue target for freja is 0.08 deg 3-axis RMS; a clean dipole-field pass must do far better
    assert np.sqrt(np.sum(rms**2)) < 0.03
    # honest uncertainty: the true error within 3 sigma on each axis for >= 95 % of samples
    assert np.all(np.mean(np.abs(e) < 3 * est.sigma_body_deg, axis=0) >= 0.95)
    assert est.converged_ns is not None and est.converged_ns - d["t_ns"][0] < 60e9
    assert any("chose 'spin axis" in m for m in est.log)   # the pure spin or, nutating 0.46 deg, its cone
    np.testing.assert_allclose(est.w_body_rad_s, d["w"], atol=2e-4)  # rad/s
    assert est.disturbed.mean() < 0.02


def test_quaternions_unit_and_positive(quiet_estimate):
    for q in (quiet_estimate.q_gcrs_from_body, quiet_estimate.q_filt):
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
        assert np.all(q[:, 3] >= 0)


def test_smoothed_sigma_not_above_filtered(quiet_estimate):
    """The RTS smoother's covariance never exceeds the filtered one; the product's sigma is that
    plus the terms the filter does not carry (here the spread of an initial hypothesis the data
    cannot tell apart, ~1e-4 deg), never less."""
    est = quiet_estimate
    assert np.all(est.smoothed.sigma_body_deg <= est.sigma_filt_deg * (1 + 1e-9) + 1e-12)
    assert np.all(est.sigma_body_deg >= est.smoothed.sigma_body_deg * (1 - 1e-9))


def test_residuals_are_measured_minus_model(quiet_pass, quiet_estimate):
    d, est = quiet_pass, quiet_estimate
    model = quat_rotate(quat_conj(est.q_gcrs_from_body), d["b"])
    np.testing.assert_allclose(est.residual_body_nT, d["z"] - model, atol=1e-9)
    # nT; noise is 1.5 nT per axis.  The field-error states take up a few nT of this clean pass
    # (the pass has a 0.55 deg nutation the initialiser does not model): RMS 2.5 nT from a 5 deg
    # initial sigma, 3.4 nT from the initialiser's own (0.9 deg here), which the Monte Carlo set
    # prefers (freja 600 s, 20 seeds: median 0.27 -> 0.22 deg, within 3 sigma 78 -> 85 %)
    assert np.sqrt(np.mean(est.residual_body_nT**2)) < 4.0


@pytest.mark.parametrize("gap, rate", [(False, False), (True, False), (False, True), (True, True)])
def test_compiled_matches_reference_path(gap, rate):
    """``rate``: with the inertia-rate state (the kernel's eight dynamic rows, the rate's reset at
    the eclipse transition and its drive after it; with ``gap``, J's own walk after the gap)."""
    d = synth_spinner(duration_s=40.0, rate_hz=4.0, fac=(15.0, 30.0, 400.0), seed=4)
    if gap:  # a 3 s hole before the disturbance: detection restarts after it (gap_reset_s = 2 s)
        t_s = (d["t_ns"] - d["t_ns"][0]) * 1e-9
        keep = (t_s < 7.0) | (t_s > 10.0)
        d = {k: (v[keep] if isinstance(v, np.ndarray) and v.shape[:1] == keep.shape else v) for k, v in d.items()}
    kw = dict(q0=d["q"][0], w0_body_rad_s=d["w"][0] + [0, 0, 1e-3], kind="spinner", noise_nT=1.5,
              detector=DetectorOptions(start_after_s=5.0, max_outage_s=8.0, gap_reset_s=2.0),
              # every noise path on: inertia-error torque, slow aero torque, an auroral zone entered
              # at ~1 deg latitude within the 40 s (field-error variance step), H1 updates
              # and a boom-axis torque noise of its own from 12 s after the start
              options=mekf.EstimatorOptions(dipole_states="on", outage_att_noise_rad_rtHz=1e-3, inertia_rel_sigma=1e-4,
                                            aero_torque_sigma_Nm=1e-5, auroral_field_sigma_nT=50.0,
                                            auroral_maglat_deg=(1.0, 60.0), boom_torque_noise_Nm_rtHz=2e-5,
                                            boom_torque_after_s=12.0, inertia_rate_state=rate),
              dipole_Am2=np.tile([0.5, -0.2, 1.0], (len(d["t_ns"]), 1)),
              # steps that are means of 1-4 samples (recon.blocks): R scaled per step
              r_scale=1.0 / np.random.default_rng(7).integers(1, 5, len(d["t_ns"])),
              # samples a re-run knows to be quiet (recon.detect.run_tails): short stretches, some
              # inside the disturbance
              released=np.arange(len(d["t_ns"])) % 41 < 4)
    eclipse = np.arange(len(d["t_ns"])) > 60
    a = mekf.run_forward(d["t_ns"], d["z"], d["b"], d["r"], eclipse, None, INERTIA, **kw)
    b = mekf.run_forward_reference(d["t_ns"], d["z"], d["b"], d["r"], eclipse, None, INERTIA, **kw)
    assert a.tripped.any() and a.used.any() and (~a.used).any()  # the detection branches ran
    assert (a.layout.i_r >= 0) == rate
    for name in ("q_pred", "q_filt", "h_filt", "par_filt", "P_pred", "P_filt", "phi", "innov_nT", "s_pred_nT2",
                 "cusum_g"):
        x, y = getattr(a, name), getattr(b, name)
        scale = max(np.nanmax(np.abs(y)), 1e-300)
        np.testing.assert_allclose(x / scale, y / scale, atol=1e-9, err_msg=name)
    for name in ("used", "tripped", "gated", "forced", "h1_held", "released"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.h1_held.any() and not (a.h1_held & a.used).any()  # H1-held updates ran, never on used samples
    rel = kw["released"]
    # released samples are used, untested: the CUSUM is 0 there and they never trip or gate
    assert np.all(a.used[rel]) and np.all(a.cusum_g[rel] == 0.0)
    assert not (a.tripped[rel] | a.gated[rel]).any()


def _sheet_run(fac_dir, sheet, zone=(0.0, 90.0), reference=False, duration_s=400.0):
    d = synth_spinner(duration_s=duration_s, rate_hz=4.0, fac=(100.0, 300.0, 400.0), seed=2, fac_dir=fac_dir)
    run = mekf.run_forward_reference if reference else mekf.run_forward
    f = run(d["t_ns"], d["z"], d["b"], d["r"], None, None, INERTIA, q0=d["q"][0], w0_body_rad_s=d["w"][0],
            kind="spinner", noise_nT=1.5, detector=DetectorOptions(deweight_sheet=sheet),
            options=mekf.EstimatorOptions(auroral_maglat_deg=zone))
    t_s = (d["t_ns"] - d["t_ns"][0]) * 1e-9
    err = np.linalg.norm(axis_err_deg(f.q_filt, d["q"]), axis=1)
    inside = (t_s > 100.0) & (t_s < 320.0)
    return f, float(np.sqrt(np.mean(err[inside] ** 2)))


def test_h1_updates_in_the_sheet_frame_keep_north_through_an_east_current():
    """A 400 nT perturbation along magnetic east perpendicular to B (where an oval-aligned current
    sheet puts it; B x r of this axial dipole) for 200 s of a 10 rpm spinner, forward filter from
    the true state: with the H1 variance on the east component only (``deweight_sheet="on"``) the
    north component keeps the spin phase, and the RMS attitude error over the disturbance is at
    most 0.6 of the body-axis H1 update's (measured 2026-12-24: 0.80 vs 1.61 deg).  The same
    perturbation turned 90 deg about B (along north, a sheet the frame does not fit): north's own
    running innovation test hands it the H1 variance too, and the error is no more than 10 %
    above the body-axis update's (1.08 vs 1.18 deg)."""
    _, on = _sheet_run("east", "on")
    _, off = _sheet_run("east", "off")
    assert on <= 0.6 * off, (on, off)
    _, on_n = _sheet_run("north", "on")
    _, off_n = _sheet_run("north", "off")
    assert on_n <= 1.1 * off_n, (on_n, off_n)


@pytest.mark.parametrize("fac_dir, zone", [("east", (0.0, 90.0)), ("north", (0.0, 90.0)), ("east", (75.0, 80.0))])
def test_sheet_frame_compiled_matches_reference_path(fac_dir, zone):
    """The sheet-frame H1 update, its north fallback and, outside the auroral zone (75-80 deg
    here, never reached), the unheld spin axis: the compiled and the plain-Python forward pass
    agree to 1e-9 of scale."""
    a, _ = _sheet_run(fac_dir, "on", zone, duration_s=160.0)
    b, _ = _sheet_run(fac_dir, "on", zone, reference=True, duration_s=160.0)
    assert a.tripped.any()
    assert a.h1_held.any() == (zone[0] == 0.0)  # the axis is held inside the zone only
    for name in ("q_filt", "h_filt", "par_filt", "P_filt", "innov_nT", "cusum_g"):
        x, y = getattr(a, name), getattr(b, name)
        scale = max(np.nanmax(np.abs(y)), 1e-300)
        np.testing.assert_allclose(x / scale, y / scale, atol=1e-9, err_msg=name)
    for name in ("used", "tripped", "gated", "forced", "h1_held"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_bound_state_scales_only_what_exceeds_its_cap():
    """``nb_bound_state``: the momentum clamped to ``rate_cap * inertia`` per axis; a diagonal
    element over its cap (attitude rad^2; momentum ``(rate_cap I)^2``) brought to the cap by
    scaling its row and column, so the covariance stays symmetric and positive semi-definite and
    the correlations are kept; a state inside every cap is left bit for bit."""
    rng = np.random.default_rng(3)
    inr = np.array([184.5, 178.87, 1.27])
    A = 0.3 * rng.standard_normal((9, 9))
    P = A @ A.T       # every variance under 3 (rad^2 / (N m s)^2)
    P[0, :] *= 40.0
    P[:, 0] *= 40.0   # attitude x variance far above pi^2
    P[5, :] *= 1e3
    P[:, 5] *= 1e3    # boom-axis momentum far above (0.2 * 1.27)^2
    h = np.array([0.01, -50.0, 3.0])  # N m s: y at -0.28 rad/s, z at 2.4 rad/s
    P1, h1 = P.copy(), h.copy()
    assert mekf.nb_bound_state(h1, P1, inr, math.pi ** 2, 0.2)
    np.testing.assert_allclose(h1, [0.01, -0.2 * 178.87, 0.2 * 1.27], rtol=1e-15)
    np.testing.assert_allclose(P1[0, 0], math.pi ** 2, rtol=1e-12)
    np.testing.assert_allclose(P1[5, 5], (0.2 * 1.27) ** 2, rtol=1e-12)
    np.testing.assert_array_equal(P1, P1.T)
    assert np.linalg.eigvalsh(P1).min() > -1e-9 * np.abs(P1).max()
    corr = lambda M: M / np.sqrt(np.outer(np.diag(M), np.diag(M)))  # noqa: E731
    np.testing.assert_allclose(corr(P1), corr(P), atol=1e-12)
    keep = np.ones(9, bool)
    keep[[0, 5]] = False
    np.testing.assert_array_equal(P1[np.ix_(keep, keep)], P[np.ix_(keep, keep)])
    # inside the caps: nothing moves
    Q = np.eye(9) * 1e-4
    h2 = np.array([0.1, 0.1, 0.1])
    assert not mekf.nb_bound_state(h2, Q, inr, math.pi ** 2, 0.2)
    np.testing.assert_array_equal(Q, np.eye(9) * 1e-4)
    np.testing.assert_array_equal(h2, [0.1, 0.1, 0.1])


def test_rate_bound_binds_alike_in_both_paths(monkeypatch):
    """With the body-rate cap forced below the spin rate (1 rad/s against 0.5 rad/s) the bound acts
    on every step: the compiled and the reference forward pass still agree (1e-9 of scale), stay
    finite, and no filtered rate exceeds the cap.  (On a filter that tracks it never binds: the cap
    is 5x the initial rate and at least 0.2 rad/s; the Monte Carlo sets are unchanged by it except
    orsted seed 58, whose lost filter had run to NaN: 10.8 -> 0.91 deg.)"""
    monkeypatch.setattr(mekf, "RATE_CAP_FACTOR", 0.0)
    monkeypatch.setattr(mekf, "RATE_CAP_MIN_RAD_S", 0.5)
    d = synth_spinner(duration_s=20.0, rate_hz=4.0, seed=4)
    kw = dict(q0=d["q"][0], w0_body_rad_s=d["w"][0], kind="spinner", noise_nT=1.5,
              detector=DetectorOptions(enabled=False))
    a = mekf.run_forward(d["t_ns"], d["z"], d["b"], d["r"], None, None, INERTIA, **kw)
    b = mekf.run_forward_reference(d["t_ns"], d["z"], d["b"], d["r"], None, None, INERTIA, **kw)
    assert np.abs(d["w"]).max() > 0.9
    for name in ("q_filt", "h_filt", "P_pred", "P_filt"):
        x, y = getattr(a, name), getattr(b, name)
        assert np.all(np.isfinite(x))
        scale = max(np.nanmax(np.abs(y)), 1e-300)
        np.testing.assert_allclose(x / scale, y / scale, atol=1e-9, err_msg=name)
    # the momentum is bounded against the step's inertia; the spin-axis inertia state the update
    # moves (a few %) sets the rate it is reported at
    w = a.h_filt / a.inertia_series("filt")
    assert 0.45 < np.abs(w).max() < 0.5 * 1.05


def test_boom_axis_torque_noise_applies_after_the_start_only():
    """``boom_torque_noise_Nm_rtHz`` replaces the white torque PSD about the smallest-moment axis
    only, and only ``boom_torque_after_s`` after the filter's start: the momentum-error variance
    that one step adds about the boom axis is ``q dt`` with ``q`` the torque PSD (N^2 m^2 s)."""
    inr = np.array([181.25, 181.78, 1.28])  # kg m^2, the boom along body z
    o = mekf.EstimatorOptions(torque_noise_Nm_rtHz=7e-5, boom_torque_noise_Nm_rtHz=2e-5)
    np.testing.assert_allclose(mekf._torque_psd(o, inr), [7e-5 ** 2, 7e-5 ** 2, 2e-5 ** 2], rtol=1e-15)
    np.testing.assert_allclose(mekf._torque_psd(mekf.EstimatorOptions(torque_noise_Nm_rtHz=7e-5), inr),
                               [7e-5 ** 2] * 3, rtol=1e-15)
    w = mekf._converged_torque_weight.py_func
    assert w(99.9, 100.0) == 0.0 and w(100.0, 100.0) == 1.0 and w(0.0, 0.0) == 1.0
    # a free body at rest without the gravity-gradient torque and without measurements: P- - P+ of
    # the momentum is the torque noise (nothing couples the attitude error into the momentum)
    n = 40
    t_ns = np.arange(n, dtype=np.int64) * 1_000_000_000
    b = np.tile([2e4, 0.0, 3e4], (n, 1))
    r = np.tile([7000.0, 0.0, 0.0], (n, 1))
    kw = dict(q0=np.array([0.0, 0.0, 0.0, 1.0]), w0_body_rad_s=np.zeros(3), kind="free", noise_nT=1.0,
              detector=DetectorOptions(enabled=False), usable=np.zeros(n, bool),
              options=mekf.EstimatorOptions(torque_noise_Nm_rtHz=7e-5, boom_torque_noise_Nm_rtHz=2e-5,
                                            boom_torque_after_s=20.0, field_error_states=False,
                                            inertia_rel_sigma=0.0, dipole_states="off", inertia_state="off",
                                            gravity_gradient=False))
    fw = mekf.run_forward(t_ns, np.full((n, 3), np.nan), b, r, None, kw.pop("usable"), inr, **kw)
    dq = fw.P_pred[1:, 3:6, 3:6] - fw.P_filt[:-1, 3:6, 3:6]  # N^2 m^2 s^2 added over 1 s
    before, after = dq[:19], dq[21:]
    np.testing.assert_allclose(np.diagonal(before, axis1=1, axis2=2), 7e-5 ** 2, rtol=1e-6)
    np.testing.assert_allclose(np.diagonal(after, axis1=1, axis2=2)[:, :2], 7e-5 ** 2, rtol=1e-6)
    np.testing.assert_allclose(np.diagonal(after, axis1=1, axis2=2)[:, 2], 2e-5 ** 2, rtol=1e-6)


def test_released_samples_are_used_through_a_disturbance():
    """``released`` (samples a re-run knows to be quiet) bypasses the CUSUM and the gate: a 400 nT
    current over them is used at full weight (so the release must come from an attitude that fits
    the field there), while without the release the same samples trip the test."""
    d = synth_spinner(duration_s=60.0, rate_hz=4.0, fac=(30.0, 45.0, 400.0), seed=4)
    t_s = (d["t_ns"] - d["t_ns"][0]) * 1e-9
    kw = dict(q0=d["q"][0], w0_body_rad_s=d["w"][0], kind="spinner", noise_nT=1.5,
              detector=DetectorOptions(start_after_s=5.0))
    eclipse = np.zeros(t_s.size, bool)
    cur = (t_s >= 31.0) & (t_s <= 44.0)
    plain = mekf.run_forward(d["t_ns"], d["z"], d["b"], d["r"], eclipse, None, INERTIA, **kw)
    rel = mekf.run_forward(d["t_ns"], d["z"], d["b"], d["r"], eclipse, None, INERTIA, released=cur, **kw)
    assert plain.tripped[cur].mean() > 0.8 and plain.used[cur].mean() < 0.2
    assert np.all(rel.used[cur]) and not rel.tripped[cur].any()
    # flagged wins over released where both are given
    both = mekf.run_forward(d["t_ns"], d["z"], d["b"], d["r"], eclipse, None, INERTIA, released=cur, flagged=cur, **kw)
    assert not both.used[cur].any()


def test_inertia_change_at_eclipse_is_tracked():
    d = synth_spinner(duration_s=900.0, inertia_change_at_s=400.0, new_spin_inertia=153.4, seed=2)
    est = mekf.estimate(d["t_ns"], d["z"], d["b"], d["r"], d["eclipse"], None, INERTIA, "spinner", 1.5)
    t = (d["t_ns"] - d["t_ns"][0]) * 1e-9
    before = (t > 100) & (t < 380)
    after = t > 450
    # issue target: the inertia change tracked to 0.3 kg m^2
    assert abs(np.median(est.spin_inertia_kgm2[before]) - 159.7) < 0.3
    assert abs(np.median(est.spin_inertia_kgm2[after]) - 153.4) < 0.3
    e = axis_err_deg(est.q_gcrs_from_body, d["q"])
    assert np.sqrt(np.mean(np.sum(e**2, axis=1))) < 0.08
    assert any(ev.kind == "eclipse_transition" for ev in est.events)


@pytest.mark.parametrize("deweight, max_false_alarm, max_err_deg", [
    ("off", 0.02, 0.08),  # thesis 7.7: rejected samples, state bridged on the dynamics (issue targets)
    # default for a spinner: H1-variance updates (phase and rate only, variance x4) while tripped or
    # flagged; measured here 0.099 deg and 7.9 % false alarms (the 300 nT box for 120 s pulls the
    # phase a little and the alarm outlasts it by ~60 s while the phase re-converges; variance x1:
    # 0.175 deg / 3.1 %), while on the simulator's freja passes it is what keeps the phase: 20 seeds
    # of 600 s at 717a41f, median 0.27 deg, 99.5 % within 3 sigma, 2.7 % false alarms (x1: 93.9 %, 1.4 %;
    # bridging alone: 2.9 deg phase errors on seeds 4 and 12).  Since the backward test (2026-12-23,
    # sixteenth session) the alarm's tail after the box is reported quiet: 0.073 deg, 5.9 -> 0.7 %
    ("auto", 0.02, 0.12),
])
def test_disturbance_detected_and_bridged(deweight, max_false_alarm, max_err_deg):
    d = synth_spinner(duration_s=900.0, fac=(400.0, 520.0, 300.0), seed=3)
    est = mekf.estimate(d["t_ns"], d["z"], d["b"], d["r"], d["eclipse"], None, INERTIA, "spinner", 1.5,
                        detector=DetectorOptions(deweight=deweight))
    dist = d["disturbed"]
    t = (d["t_ns"] - d["t_ns"][0]) * 1e-9
    quiet = ~dist & (np.abs(t - 460) > 80)
    assert est.disturbed[dist].mean() >= 0.9   # issue target: >= 90 % of > 50 nT samples
    assert est.disturbed[quiet].mean() <= max_false_alarm
    e = axis_err_deg(est.q_gcrs_from_body, d["q"])
    assert np.sqrt(np.mean(np.sum(e**2, axis=1))) < max_err_deg  # the disturbed stretch included
    assert any(ev.kind == "disturbance" for ev in est.events)
    qf = est.quiet_flagged
    if deweight == "auto":
        # the alarm's tail after the box: found quiet by the backward run (from dilate_s = 5 s after
        # the current's last > 50 nT sample), still not used (the filter processes it as before),
        # reported as not disturbed, with a note event
        assert qf.sum() * 0.125 >= 40.0 and t[qf].min() >= t[dist].max() + 5.0 and not est.used[qf].any()
        assert not est.disturbed[qf].any()
        assert any(ev.kind == "note" and "backward" in ev.detail for ev in est.events)
    else:
        assert not qf.any()  # no H1 updates, no release, no backward test (pointers and deweight off)


def test_bad_samples_become_flags_not_crashes():
    d = synth_spinner(duration_s=60.0, rate_hz=4.0)
    z = d["z"].copy()
    z[10] = np.nan
    usable = np.ones(len(z), bool)
    usable[20:25] = False
    est = mekf.estimate(d["t_ns"], z, d["b"], d["r"], None, usable, INERTIA, "spinner", 1.5,
                        q0=d["q"][0], w0_body_rad_s=d["w"][0])
    assert not est.used[10] and not est.used[20:25].any()
    assert np.all(np.isfinite(est.q_gcrs_from_body))


@pytest.mark.parametrize("change, match", [
    (lambda a: a.update(t_ns=a["t_ns"][::-1].copy()), "strictly increasing"),
    (lambda a: a.update(t_ns=a["t_ns"].astype(float)), "int64"),
    (lambda a: a.update(z=a["z"][:, :2]), r"b_body_meas_nT must have shape"),
    (lambda a: a.update(inertia=np.array([1.0, -2.0, 3.0])), "positive"),
])
def test_bad_input_raises_input_error(change, match):
    d = synth_spinner(duration_s=10.0, rate_hz=2.0)
    a = dict(t_ns=d["t_ns"], z=d["z"], inertia=INERTIA)
    change(a)
    with pytest.raises(InputError, match=match):
        mekf.estimate(a["t_ns"], a["z"], d["b"], d["r"], None, None, a["inertia"], "spinner", 1.5)


def test_options_from_mission_section():
    o = options_from_mapping(mekf.EstimatorOptions, {"torque_noise_Nm_rtHz": 2e-5, "inertia_state": "on"}, "estimator")
    assert o.torque_noise_Nm_rtHz == 2e-5 and o.inertia_state == "on"
    with pytest.raises(ConfigError, match="inertia_state"):
        options_from_mapping(mekf.EstimatorOptions, {"inertia_state": "maybe"}, "estimator")
    with pytest.raises(ConfigError, match="unknown"):
        options_from_mapping(mekf.EstimatorOptions, {"no_such_key": 1}, "estimator")
    assert options_from_mapping(mekf.EstimatorOptions, {"pointer_yaw_hypotheses": 4}, "estimator").pointer_yaw_hypotheses == 4
    for bad in ({"pointer_yaw_hypotheses": 0}, {"pointer_yaw_hypotheses": 2.5}, {"pointer_tilt_sigma_deg": 90.0}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            options_from_mapping(mekf.EstimatorOptions, bad, "estimator")


def test_initial_covariance_knows_only_the_spin_rate_not_h_and_j_separately():
    """``h_s = J w_s``: with ``w_s`` and ``J`` independent a priori, the prior must give the
    rate its own sigma and leave ``J`` at its prior sigma (a prior on ``h`` alone would pin ``J``
    to ``sigma_w / w``); checked on the linearised map ``dw_s = dh_s/J - (w_s/J) dJ``."""
    opts = mekf.EstimatorOptions(inertia_sigma_kgm2=5.0)
    lay = mekf.choose_layout("spinner", INERTIA, opts)
    w0 = np.array([0.0, 0.0, 1.047])
    P = mekf.initial_covariance(lay, INERTIA, math.radians(5.0), 1e-4, opts, w0)
    s, ij, J = lay.spin_axis, lay.i_j, INERTIA[lay.spin_axis]
    g = np.zeros(lay.n)
    g[3 + s], g[ij] = 1.0 / J, -w0[s] / J
    assert math.isclose(g @ P @ g, 1e-8, rel_tol=1e-9)        # var w_s = (1e-4 rad/s)^2
    assert math.isclose(P[ij, ij], 25.0)                        # J keeps its prior sigma (5 kg m^2)
    # the inertia's rate: exactly zero outside a thermal-lag window, the transition's reset inside one
    ir = lay.i_r
    assert ir >= 0 and P[ir, ir] == 0.0 and not P[ir].any()
    keep = np.arange(lay.n) != ir
    assert np.all(np.linalg.eigvalsh(P[np.ix_(keep, keep)]) > 0)
    Pw = mekf.initial_covariance(lay, INERTIA, math.radians(5.0), 1e-4, opts, w0, in_walk=True)
    assert math.isclose(Pw[ir, ir], (opts.inertia_rate_reset_sigma_kgm2 / opts.inertia_rate_tau_s) ** 2)
    assert np.all(np.linalg.eigvalsh(Pw) > 0)


def test_auroral_field_error_variance_follows_dipole_latitude():
    """Magnetic latitude from the dip of an axial dipole (``dipole_field_nT``, pole on GCRS z) is
    the geocentric latitude exactly, so the auroral term must switch on between 60 and 80 deg
    (5-deg tapers centred on the edges) and nowhere else."""
    lat = np.radians(np.array([0.0, 30.0, 55.0, 60.0, 65.0, 70.0, 79.0, 85.0, -70.0]))
    r = 7000.0 * np.stack([np.cos(lat), np.zeros_like(lat), np.sin(lat)], 1)
    opts = mekf.EstimatorOptions(field_error_sigma_nT=30.0, auroral_field_sigma_nT=100.0)
    v = mekf.field_error_variance_nT2(dipole_field_nT(r), r, opts)
    expect = 900.0 + 1e4 * np.array([0, 0, 0, 0.5, 1, 1, 0.7, 0, 1])
    np.testing.assert_allclose(v, expect, rtol=1e-9, atol=1e-6)
    off = mekf.field_error_variance_nT2(dipole_field_nT(r), r, mekf.EstimatorOptions(auroral_field_sigma_nT=0.0))
    np.testing.assert_allclose(off, 900.0)


# --------------------------------------------------------------------------------------------
# the compiled kernel's block-structured pieces against dense matrix algebra
# --------------------------------------------------------------------------------------------
# (inertia, field error, dipole, inertia rate): the rate only with the inertia state
_LAYOUTS = [(j, e, m, r) for j in (False, True) for e in (False, True) for m in (False, True)
            for r in ((False, True) if j else (False,))]


def _layout(blocks):
    j, e, m, r = blocks
    return mekf.make_layout(j, e, m, spin_axis=2, inertia_rate_state=r)


def _internal_jacobian(lay, seed):
    """A realistic F (gravity gradient, magnetic torque) in the kernel's internal order, and the
    permutation back to the original order."""
    from recon.dynamics import nb_error_jacobian_into

    rng = np.random.default_rng(seed)
    lay2, perm, nd, m = mekf._kernel_order(lay.as_array())
    q = rotvec_to_quat(rng.normal(size=3))
    h = INERTIA * np.array([0.02, -0.03, 1.05])
    args = (q, h, INERTIA, np.array([6500.0, 2100.0, 1700.0]), np.array([21000.0, -9000.0, 30000.0]),
            np.array([2.0, -1.5, 3.0]), True)
    F = np.zeros((lay.n, lay.n))
    F[:6] = rng.normal(size=(6, lay.n))  # junk the into-version must overwrite
    nb_error_jacobian_into(F, *args, lay2, 300.0, 450.0)
    return F, mekf.nb_error_jacobian(*args, lay.as_array(), 300.0, 450.0), perm, nd, m


@pytest.mark.parametrize("blocks", _LAYOUTS)
def test_internal_order_is_a_permutation_of_the_jacobian(blocks):
    """The kernel works in the order [dtheta, dh, (dJ, dr) | dJ, dm | de]: its Jacobian must be
    the original one permuted (exactly: same arithmetic), with zero rows for the constants and a
    diagonal field-error block, which the structured products rely on; with the inertia rate,
    dJ/dt = dr and dr/dt = -dr / tau_r are the only entries of the rows of J and r."""
    lay = _layout(blocks)
    F2, F, perm, nd, m = _internal_jacobian(lay, 1)
    np.testing.assert_array_equal(F2, F[np.ix_(perm, perm)])
    assert nd == (8 if lay.i_r >= 0 else 6)
    assert not F2[nd:m].any()
    if lay.i_r >= 0:
        expect = np.zeros((2, lay.n))
        expect[0, 7] = 1.0
        expect[1, 7] = -1.0 / 450.0
        np.testing.assert_array_equal(F2[6:8], expect)
    assert not F2[:m, m:].any() and not (F2[m:] - np.diag(np.diag(F2))[m:]).any()


@pytest.mark.parametrize("blocks", _LAYOUTS)
@pytest.mark.parametrize("nsub", [1, 3, 8])
def test_structured_phi_q_and_sandwich_match_dense_algebra(blocks, nsub):
    """``_phi_q`` (series + doubling on the blocks) against the dense reference formulas
    (``nb_discretise`` then ``Q <- Phi Q Phi^T + Q``, ``Phi <- Phi^2``), and ``_sandwich_blocks``
    against ``Phi P Phi^T + Qd``; rounding-level agreement (1e-13 of each matrix's scale)."""
    from recon.dynamics import nb_discretise

    lay = _layout(blocks)
    n = lay.n
    Fi, _, perm, nd, m = _internal_jacobian(lay, 2)
    rng = np.random.default_rng(3)
    qc = rng.uniform(0.1, 2.0, n) * 1e-6
    dt = 2.0  # s; |F dt| ~ 2 rad at nsub = 1 would be outside the series' range, but the
    # comparison is of two implementations of the same formula, not of its accuracy
    work = [np.zeros((n, n)) for _ in range(4)] + [np.zeros((nd, n)), np.zeros((n, nd)), np.zeros(n)]
    Phi, Qd, F2, W, T, U, acc = work
    for _ in range(2):  # twice: the work arrays' zero patterns must survive a call
        mekf._phi_q(Fi, qc, dt, nsub, nd, m, Phi, Qd, F2, W, T, U, acc)
    levels = int(math.ceil(math.log2(nsub))) if nsub > 1 else 0
    Phi_ref, Qd_ref = nb_discretise.py_func(Fi, qc, dt / 2**levels)
    for _ in range(levels):
        Qd_ref = Phi_ref @ Qd_ref @ Phi_ref.T + Qd_ref
        Phi_ref = Phi_ref @ Phi_ref
    np.testing.assert_allclose(Phi, Phi_ref, rtol=0, atol=1e-13 * np.abs(Phi_ref).max())
    np.testing.assert_allclose(Qd, Qd_ref, rtol=0, atol=1e-13 * np.abs(Qd_ref).max())
    A = rng.normal(size=(n, n))
    P = A @ A.T
    expect = Phi_ref @ P @ Phi_ref.T + Qd_ref
    mekf._sandwich_blocks(Phi, P, Qd, nd, m, T, U, acc)
    np.testing.assert_allclose(P, expect, rtol=0, atol=1e-13 * np.abs(expect).max())
    np.testing.assert_array_equal(P, P.T)


def test_compiled_covariances_exactly_symmetric():
    """The compiled kernel keeps P exactly symmetric (its row-wise ``P h`` relies on it)."""
    d = synth_spinner(duration_s=30.0, rate_hz=4.0, seed=6)
    fw = mekf.run_forward(d["t_ns"], d["z"], d["b"], d["r"], None, None, INERTIA, q0=d["q"][0],
                          w0_body_rad_s=d["w"][0], kind="spinner", noise_nT=1.5,
                          options=mekf.EstimatorOptions(dipole_states="on"))
    np.testing.assert_array_equal(fw.P_pred, np.swapaxes(fw.P_pred, 1, 2))
    np.testing.assert_array_equal(fw.P_filt, np.swapaxes(fw.P_filt, 1, 2))
    assert not fw.phi[-1].any()  # the last transition is unused and zero


def test_linearisation_variance_matches_closed_form_and_sampling():
    """Second-order measurement variance (Gaussian second-order filter): against the closed form
    for an isotropic attitude covariance, and against the sample variance of the second-order
    term ``1/2 (dtheta x (dtheta x z))`` for a correlated one (seeded, 200k draws)."""
    zhat = np.array([21000.0, -13000.0, 30000.0])  # nT
    out = np.empty(3)
    sig = np.radians(5.0)
    mekf.linearisation_variance_nT2(zhat, np.eye(10) * sig**2, out)
    closed = sig**4 * (zhat @ zhat + 3 * zhat**2) / 4
    np.testing.assert_allclose(out, closed, rtol=1e-12)
    rng = np.random.default_rng(7)
    a = rng.standard_normal((3, 3)) * np.radians(2.0)
    pa = a @ a.T
    P = np.eye(10)
    P[:3, :3] = pa
    mekf.linearisation_variance_nT2(zhat, P, out)
    np.testing.assert_allclose(out, mekf._linearisation_variance_reference(zhat, pa), rtol=1e-12)
    d = rng.multivariate_normal(np.zeros(3), pa, size=200_000)
    second = 0.5 * np.cross(d, np.cross(d, zhat))
    np.testing.assert_allclose(out, second.var(axis=0), rtol=0.03)  # sampling error ~1 %


def test_linearisation_options_are_validated():
    with pytest.raises(ValueError, match="linearisation_cap_deg"):
        mekf.EstimatorOptions(linearisation_cap_deg=-1.0)
    with pytest.raises(ValueError, match="linearisation_variance"):
        mekf.EstimatorOptions(linearisation_variance=-0.5)


def test_reestimate_into_released_buffers_is_identical():
    """The pipeline's calibration refinement re-estimates into the first estimate's covariance
    buffers (``Estimate.release_covariances``): same result as fresh memory, bit for bit, and the
    released estimate keeps its products."""
    d = synth_spinner(duration_s=120.0, rate_hz=4.0, seed=6)
    args = (d["t_ns"], d["z"], d["b"], d["r"], d["eclipse"], None, INERTIA, "spinner", 1.5)
    first = mekf.estimate(*args)
    sigma = first.sigma_body_deg.copy()
    kept, bufs = first.release_covariances()
    assert bufs is not None and kept.forward.P_filt is None and kept.smoothed.P is None
    kw = dict(q0=first.q_gcrs_from_body[0], w0_body_rad_s=first.w_body_rad_s[0], exclude=first.disturbed)
    fresh = mekf.estimate(*args, **kw)
    reused = mekf.estimate(*args, buffers=bufs, **kw)
    assert np.shares_memory(reused.smoothed.P, bufs[3]) and np.shares_memory(reused.forward.P_filt, bufs[1])
    np.testing.assert_array_equal(reused.q_gcrs_from_body, fresh.q_gcrs_from_body)
    np.testing.assert_array_equal(reused.smoothed.P, fresh.smoothed.P)
    np.testing.assert_array_equal(reused.sigma_body_deg, fresh.sigma_body_deg)
    np.testing.assert_array_equal(kept.sigma_body_deg, sigma)  # the released estimate's products stay
    assert reused.release_covariances()[1] is not None
    with pytest.raises(ValueError, match="buffers must be four"):
        mekf.estimate(*args, buffers=bufs[:3], **kw)


def test_white_reference_variance_has_a_fixed_psd_above_its_rate():
    o = mekf.EstimatorOptions(ref_white_nT=3.0, ref_white_rate_hz=1.0)
    assert mekf.white_reference_variance_nT2(o, 0.2) == pytest.approx(9.0)    # nT^2: independent samples
    assert mekf.white_reference_variance_nT2(o, 1.0) == pytest.approx(9.0)
    assert mekf.white_reference_variance_nT2(o, 16.0) == pytest.approx(144.0)  # 9 nT^2 s * 16 Hz
    with pytest.raises(ValueError, match="ref_white_rate_hz"):
        mekf.EstimatorOptions(ref_white_rate_hz=0.0)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 3])
def test_pointer_at_4hz_within_2_deg(tmp_path, seed):
    """orsted, 6000 s (one orbit) at 4 Hz, 3-axis RMS.  Seed 3, measured 2026-12-20 with the white
    reference error at the same per-sample level at any rate: 1.76 deg at 1 Hz, 5.17 deg (53 %
    within 3 sigma) at 4 Hz; with its PSD fixed above 1 Hz 1.59 deg (87 %).  2026-12-21 with the
    pointer's inertia state, the sheet-edge crossings, the start off the vertical and the 0.7 A m^2
    dipole prior: seed 1 4.16 -> 1.13 deg (88 -> 100 % within 3 sigma), seed 3 1.15 deg (2.47 with
    the sheet edges alone: its offset refinement was not taken and the first 1000 s were 1-3 deg
    off); seed 2, not tested, 3.96 -> 2.36 deg."""
    from conftest import simulate_run_score

    rms, _ = simulate_run_score(tmp_path, "orsted", seed, 6000.0, 4.0)
    assert rms < 2.0, rms                                                    # deg


def test_non_finite_smoothed_samples_become_flagged_not_nan(monkeypatch):
    """A numerical failure of the smoother at some samples (NaN injected here) must not put NaN in
    the product: the filtered attitude is reported there with a 180 deg sigma and a divergence event."""
    import dataclasses

    from recon import smoother

    real = smoother.rts

    def broken(fw, *a, **k):
        sm = real(fw, *a, **k)
        q, sig, w = sm.q_gcrs_from_body.copy(), sm.sigma_body_deg.copy(), sm.w_body_rad_s.copy()
        q[100:120] = np.nan
        sig[100:120] = np.nan
        w[100:120] = np.nan
        return dataclasses.replace(sm, q_gcrs_from_body=q, sigma_body_deg=sig, w_body_rad_s=w)

    monkeypatch.setattr(smoother, "rts", broken)
    d = synth_spinner(duration_s=120.0, rate_hz=4.0, seed=6)
    est = mekf.estimate(d["t_ns"], d["z"], d["b"], d["r"], d["eclipse"], None, INERTIA, "spinner", 1.5)
    assert np.all(np.isfinite(est.q_gcrs_from_body)) and np.all(np.isfinite(est.sigma_body_deg))
    assert np.all(np.isfinite(est.w_body_rad_s))
    np.testing.assert_array_equal(est.sigma_body_deg[100:120], 180.0)
    np.testing.assert_allclose(np.abs(np.sum(est.q_gcrs_from_body[100:120] * est.q_filt[100:120], axis=1)), 1.0)
    assert any(e.kind == "divergence" and "finite" in e.detail for e in est.events)
    assert np.all(est.sigma_body_deg[:100] < 180.0)


def _random_unit_quats(rng, n):
    q = rng.standard_normal((n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_smoother_filter_split_leaves_a_consistent_pair_alone():
    """Smoothed = filtered (x) exp(d) with d drawn from N(0, P_f - P_s): a right model.  About
    0.27 % of samples exceed the chi-square(3) 99.73 % point by chance; nowhere else does the
    covariance change (seeded draw: 4000 samples)."""
    rng = np.random.default_rng(5)
    n = 4000
    q_f = _random_unit_quats(rng, n)
    A = rng.standard_normal((3, 3)) * 1e-3
    P_f = np.broadcast_to(A @ A.T + 1e-6 * np.eye(3), (n, 3, 3))
    P_s = 0.3 * P_f
    L = np.linalg.cholesky(P_f[0] - P_s[0])
    d = rng.standard_normal((n, 3)) @ L.T
    q_s = quat_multiply(q_f, rotvec_to_quat(d))
    out, k = mekf.smoother_filter_split(q_f, P_f, q_s, P_s)
    assert k <= 0.01 * n  # expected ~0.0027 n, chi-square(3) beyond 14.16
    S = P_f[0] - P_s[0] + mekf.SPLIT_FLOOR * P_f[0]
    m2 = np.einsum("ni,ij,nj->n", d, np.linalg.inv(S), d)
    np.testing.assert_array_equal(np.any(out != P_s, axis=(1, 2)), m2 > mekf.SPLIT_CHI2)


def test_smoother_filter_split_covers_a_smoother_gone_wrong():
    """A smoothed attitude 0.75 deg from a filtered one with a 0.1 deg sigma (freja 1800 s seed 10
    before an eclipse exit): that difference enters the covariance, so the smoothed estimate's
    distance to the filtered one is now inside its 1-sigma ellipsoid (d^T (P + d d^T)^-1 d =
    m / (1 + m) < 1, Sherman-Morrison)."""
    q_f = np.array([[0.0, 0.0, 0.0, 1.0]])
    P_f = np.eye(3)[None] * math.radians(0.1) ** 2
    P_s = 0.5 * P_f
    d = np.array([[0.0, 0.0, math.radians(0.75)]])
    q_s = quat_multiply(q_f, rotvec_to_quat(d))
    out, k = mekf.smoother_filter_split(q_f, P_f, q_s, P_s)
    assert k == 1
    np.testing.assert_allclose(out[0], P_s[0] + np.outer(d[0], d[0]), rtol=1e-9)
    assert float(d[0] @ np.linalg.solve(out[0], d[0])) < 1.0


def test_smoother_filter_split_tests_against_what_the_smoother_added():
    """Where the smoother adds little (``P_s = 0.95 P_f``), a smoothed phase 2 filtered sigmas
    (0.2 deg at 0.1 deg) from the filtered one is a model failure: with a right model ``d`` has
    covariance ``P_f - P_s``, and 2 sigma of ``P_f`` is 8.9 sigma of that (8.2 with the 1 % floor;
    freja 1800 s seed 17 before an eclipse entry).  A test against ``P_f`` alone (chi-square 4 < 14.16) let it pass."""
    q_f = np.array([[0.0, 0.0, 0.0, 1.0]])
    P_f = np.eye(3)[None] * math.radians(0.1) ** 2
    P_s = 0.95 * P_f
    d = np.array([[0.0, 0.0, math.radians(0.2)]])
    assert float(d[0] @ np.linalg.solve(P_f[0], d[0])) < mekf.SPLIT_CHI2  # the old test's verdict
    out, k = mekf.smoother_filter_split(q_f, P_f, quat_multiply(q_f, rotvec_to_quat(d)), P_s)
    assert k == 1
    np.testing.assert_allclose(out[0], P_s[0] + np.outer(d[0], d[0]), rtol=1e-9)
    # half a sigma of P_f - P_s there is no failure
    d_ok = d * 0.5 * math.sqrt(0.05) / 2.0
    _, k_ok = mekf.smoother_filter_split(q_f, P_f, quat_multiply(q_f, rotvec_to_quat(d_ok)), P_s)
    assert k_ok == 0


def _spinner_in_a_current(current_nT: float, start_s: float, stop_s: float):
    """A spinner (1 rad/s about body z, 4 Hz, 600 s) in a fixed GCRS field ``b`` with an 80 nT
    reference error ``e`` perpendicular to it and a current of ``current_nT`` from ``start_s`` to
    ``stop_s``, perpendicular to both.  Returns ``(t_ns, q_gcrs_from_body, b, e, z_body, inside)``."""
    n = 2400
    t = np.arange(n, dtype=np.int64) * 250_000_000
    ts = t * 1e-9
    q = np.stack([np.zeros(n), np.zeros(n), np.sin(ts / 2), np.cos(ts / 2)], axis=1)
    b = np.tile([0.0, 20000.0, 30000.0], (n, 1))
    e = np.tile([80.0, 0.0, 0.0], (n, 1))
    inside = (ts >= start_s) & (ts < stop_s)
    cur = np.zeros((n, 3))
    cur[inside] = [0.0, current_nT * 0.8320503, -current_nT * 0.5547002]
    return t, q, b, e, quat_rotate(quat_conj(q), b + e + cur), inside


def test_spinner_second_pass_anomaly_takes_out_the_smoothed_field_error():
    """A spinner (1 rad/s about body z) in a fixed GCRS field with an 80 nT reference error
    perpendicular to it, which the smoother's field-error states estimated.  In the body frame
    that error turns at the spin rate, so the 300 s high-pass of the residual against the attitude
    alone keeps all of it (80 nT: above a 30 nT floor, a false alarm on quiet data); against the
    attitude and field-error states nothing is left (< 1e-6 nT), while a 10 s, 150 nT current the
    states did not absorb still reads 150 nT +- 5 %.  A pointer's anomaly stays on the residual
    against the attitude alone (its body frame turns once an orbit)."""
    t, q, b, e, z, inside = _spinner_in_a_current(150.0, 300.0, 310.0)
    use = np.ones(t.size, bool)
    an_s, res, res_e, bmod = mekf.second_pass_anomaly_nT(t, z, b, use, q, e, "spinner", 300.0)
    an_p, *_ = mekf.second_pass_anomaly_nT(t, z, b, use, q, e, "gravity_gradient", 300.0)
    ts = t * 1e-9
    quiet = (ts < 140.0) | (ts > 470.0)  # beyond the high-pass window (150 s a side) of the current
    assert an_s[quiet].max() < 1e-6
    assert an_p[quiet].min() > 75.0
    np.testing.assert_allclose(an_s[inside], 150.0, rtol=0.05)
    np.testing.assert_allclose(np.linalg.norm(res_e[quiet], axis=1), 0.0, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(res[quiet], axis=1), 80.0, rtol=1e-9)


def test_spinner_sheet_edges_are_found_in_gcrs():
    """The sheet-edge search (``[detector] step_edges``: the caller passes the auroral ``zone``; the
    anomaly test is turned off here, so only steps flag) on a spinner (1 rad/s, 4 Hz, 600 s, all
    of it in the zone): a 300 nT current from 250 to 350 s with sharp edges, on top of an 80 nT
    reference error fixed in GCRS.  In GCRS the error is constant and the current a plateau: the
    crossing is flagged from edge to edge and no quiet sample is (the step statistic removes a
    constant).  In the body frame (a pointer's, ``kind="free"`` here) both turn at the spin rate
    and the 10 s window means of that rotating structure read as steps on most quiet samples (the
    reason a spinner's are looked for in GCRS).  With ``step_edges = "report"`` (a spinner's
    default) the same crossing is reported, edge peak to edge peak plus ``dilate_s``, and not
    flagged for the re-run."""
    from types import SimpleNamespace

    t, q, b, e, z, inside = _spinner_in_a_current(300.0, 250.0, 350.0)
    n, ts = t.size, t * 1e-9
    use = np.ones(n, bool)
    det = DetectorOptions(step_edges="on", release_quiet="off", anomaly_floor_nT=1e9)
    fw = SimpleNamespace(cusum_g=np.zeros((n, 3)), tripped=np.zeros(n, bool))
    sm = SimpleNamespace(q_gcrs_from_body=q, field_error_gcrs_nT=np.zeros((n, 3)), P=np.zeros((n, 13, 13)))
    opts = mekf.resolve_options(mekf.EstimatorOptions(), "spinner")
    quiet = (ts < 100.0) | (ts > 500.0)
    f_s, _, _, r_s = mekf._second_pass_flags(t, z, b, use, fw, sm, 1.5, opts, det, zone=np.ones(n, bool),
                                             kind="spinner")
    f_b, _, _, _ = mekf._second_pass_flags(t, z, b, use, fw, sm, 1.5, opts, det, zone=np.ones(n, bool), kind="free")
    assert f_s[inside].all()
    assert not f_s[quiet].any() and not r_s.any()
    assert f_b[quiet].mean() > 0.5
    rep = dataclasses.replace(det, step_edges="report")
    f_r, _, _, r_r = mekf._second_pass_flags(t, z, b, use, fw, sm, 1.5, opts, rep, zone=np.ones(n, bool),
                                             kind="spinner")
    assert not f_r.any()
    assert r_r[inside].all()
    assert not r_r[(ts < 250.0 - rep.dilate_s - 0.5) | (ts > 350.0 + rep.dilate_s + 0.5)].any()
    assert f_s[(ts > 250.0 - 9.0) & (ts < 250.0 - rep.dilate_s - 0.5)].any()  # "on" starts a window early


def test_mahalanobis3_matches_a_pseudo_inverse_also_where_singular():
    """The closed-form 3x3 ``d^T S^-1 d`` against numpy's SVD pseudo-inverse (independent path),
    on well-conditioned covariances of 1e-6..1 rad^2 and on rank-2 ones (a direction the filter
    has no information about tests nothing there): relative 1e-6 (random draws reach condition 1e8)."""
    rng = np.random.default_rng(11)
    n = 2000
    A = rng.standard_normal((n, 3, 3)) * 10.0 ** rng.uniform(-3, 0, (n, 1, 1))
    S = A @ np.swapaxes(A, 1, 2)
    S[:200, 2, :] = 0.0
    S[:200, :, 2] = 0.0
    d = rng.standard_normal((n, 3)) * 1e-3
    ref = np.einsum("ni,nij,nj->n", d, np.linalg.pinv(S, hermitian=True), d)
    np.testing.assert_allclose(mekf._mahalanobis3(S, d), ref, rtol=1e-6)
    # a lost filter's covariance, 1e200 rad^2 (the freja 12 %-off scenario's first estimate reaches
    # that): the same distances / 1e200, without overflow (cofactors of 1e200 entries are 1e400)
    with np.errstate(over="raise", invalid="raise"):
        np.testing.assert_allclose(mekf._mahalanobis3(S[200:] * 1e200, d[200:] * 1e100), ref[200:], rtol=1e-6)


def test_consider_runs_on_threads_match_one_thread(monkeypatch):
    """The consider runs behind the reported covariance (here a 20 nT calibration-offset sigma
    along the spin axis) run on up to NUMBA_NUM_THREADS threads: the same covariance, bit for
    bit, as one thread, and the offset term is really in it (sigma above the run without it)."""
    d = synth_spinner(duration_s=120.0, rate_hz=4.0, seed=6)
    args = (d["t_ns"], d["z"], d["b"], d["r"], d["eclipse"], None, INERTIA, "spinner", 1.5)
    cov = np.diag([1.0, 1.0, 400.0])  # nT^2, body
    monkeypatch.setattr(numba.config, "NUMBA_NUM_THREADS", 1)
    one = mekf.estimate(*args, field_bias_cov_body_nT2=cov)
    monkeypatch.setattr(numba.config, "NUMBA_NUM_THREADS", 2)
    two = mekf.estimate(*args, field_bias_cov_body_nT2=cov)
    np.testing.assert_array_equal(two.sigma_body_deg, one.sigma_body_deg)
    np.testing.assert_array_equal(two.q_gcrs_from_body, one.q_gcrs_from_body)
    bare = mekf.estimate(*args)
    # a positive semi-definite term added: nowhere smaller, somewhere > 1 % larger
    assert np.all(one.sigma_body_deg >= bare.sigma_body_deg - 1e-12)
    assert np.any(one.sigma_body_deg > 1.01 * bare.sigma_body_deg)
    assert any("calibration offset direction" in m for m in one.log)
    assert mekf.thread_map(lambda x: x * x, range(5)) == [0, 1, 4, 9, 16]


def test_pointer_gets_a_random_constant_inertia_state_by_default():
    """``inertia_state = "auto"``: a gravity-gradient pointer gets the inertia state on its larger
    transverse moment without eclipse resets (it carries the error of I_yy - I_xx: orsted seed 1
    yaw 2.95 -> 2.27 deg, docs/validation.md); "on" keeps the resets, "off" has no state, a
    spinner keeps its spin-axis state with resets, a free body has none."""
    inr = np.array([184.5, 178.87, 1.27])
    auto = mekf.resolve_options(mekf.EstimatorOptions(), "gravity_gradient")
    lay = mekf.choose_layout("gravity_gradient", inr, auto)
    assert lay.i_j >= 0 and lay.spin_axis == 0 and not auto.eclipse_resets
    on = mekf.resolve_options(mekf.EstimatorOptions(inertia_state="on"), "gravity_gradient")
    assert on.eclipse_resets
    off = mekf.resolve_options(mekf.EstimatorOptions(inertia_state="off"), "gravity_gradient")
    assert mekf.choose_layout("gravity_gradient", inr, off).i_j == -1
    spin = mekf.resolve_options(mekf.EstimatorOptions(), "spinner")
    assert spin.eclipse_resets and mekf.choose_layout("spinner", inr, spin).i_j >= 0
    free = mekf.resolve_options(mekf.EstimatorOptions(), "free")
    assert mekf.choose_layout("free", inr, free).i_j == -1


def test_perpendicular_attitude_variance_matches_sampling():
    """``tr cov(dtheta x b)`` against 200000 seeded draws of dtheta ~ N(0, P) (independent path),
    for a pointer-like covariance (0.2 / 0.2 / 3 deg about x / y / z) with the field 5 deg from z
    and along x: 2 % (sampling error ~0.5 %).  A rotation about the field adds nothing."""
    rng = np.random.default_rng(3)
    P = np.diag(np.radians([0.2, 0.2, 3.0]) ** 2)
    for b in (45000.0 * np.array([math.sin(math.radians(5.0)), 0.0, math.cos(math.radians(5.0))]),
              np.array([30000.0, 0.0, 0.0])):
        d = rng.multivariate_normal(np.zeros(3), P, 200_000)
        ref = np.sum(np.var(np.cross(d, b), axis=0))  # nT^2
        got = mekf.perpendicular_attitude_variance_nT2(P[None], b[None])[0]
        assert got == pytest.approx(ref, rel=0.02)
    u = np.array([0.0, 0.6, 0.8])
    assert mekf.perpendicular_attitude_variance_nT2((1e-4 * np.outer(u, u))[None], 40000.0 * u[None])[0] == pytest.approx(0.0, abs=1e-6)


def test_pointer_starts_where_the_field_is_off_the_vertical():
    """``quiet_start_index`` with ``min_field_from_vertical_deg``: a pass that starts with the
    field 10 deg from the radial direction (near the pole: the TRIAD yaw of a boom-up/down start is
    ill-conditioned) starts at the first sample with the field >= 20 deg from it; a pass that starts
    with the field 60 deg off starts at 0; without the option both start at 0 (no auroral zone)."""
    t = T0_NS + np.arange(4000, dtype=np.int64) * 1_000_000_000
    r = np.tile([7000.0, 0.0, 0.0], (t.size, 1))
    ang = np.radians(np.linspace(10.0, 60.0, t.size))          # field angle from the radial direction
    b = 40000.0 * np.stack([np.cos(ang), np.sin(ang), np.zeros(t.size)], axis=1)
    mlat = np.zeros(t.size)                                      # outside the auroral zone throughout
    use = np.ones(t.size, bool)
    opts = mekf.EstimatorOptions(init_window_s=600.0)
    k = mekf.quiet_start_index(t, b, r, use, opts, mlat, min_field_from_vertical_deg=20.0)
    assert np.degrees(ang[k]) >= 20.0 and np.degrees(ang[k - 1]) < 20.0
    assert mekf.quiet_start_index(t, b, r, use, opts, mlat) == 0
    assert mekf.quiet_start_index(t, b[::-1].copy(), r, use, opts, mlat, min_field_from_vertical_deg=20.0) == 0
    with pytest.raises(ValueError, match="pointer_start_field_deg"):
        mekf.EstimatorOptions(pointer_start_field_deg=-1.0)


def test_quiet_stretch_start_finds_the_first_long_quiet_stretch_after_an_index():
    """``quiet_stretch_start``: the first usable sample of the first stretch outside the auroral
    zone that begins at or after ``after_index``, lasts ``min_s`` and leaves ``init_window_s`` of
    data; None when there is none."""
    t = T0_NS + np.arange(6000, dtype=np.int64) * 1_000_000_000
    t_s = np.arange(6000.0)
    r = np.tile([7000.0, 0.0, 0.0], (t.size, 1))
    b = np.tile([20000.0, 30000.0, 0.0], (t.size, 1))
    zone = ((t_s >= 500.0) & (t_s < 900.0)) | ((t_s >= 2000.0) & (t_s < 2300.0)) | (t_s >= 5500.0)
    mlat = np.where(zone, 80.0, 0.0)
    use = np.ones(t.size, bool)
    opts = mekf.EstimatorOptions(init_window_s=600.0)

    def at(**kw):
        k = mekf.quiet_stretch_start(t, b, r, use, opts, mlat, **kw)
        return None if k is None else t_s[k]

    assert at(after_index=0, min_s=400.0) == 0.0        # the pass starts in a long enough stretch
    assert at(after_index=0, min_s=1000.0) == 900.0     # 900-2000 s is the first that long
    assert at(after_index=950, min_s=1000.0) == 2300.0  # begins after the index: 2300-5500 s
    assert at(after_index=2400, min_s=100.0) is None    # nothing begins after 2400 s
    assert at(after_index=0, min_s=4000.0) is None
    use[900:910] = False
    assert at(after_index=0, min_s=1000.0) == 910.0     # its first usable sample
    assert mekf.resolve_options(mekf.EstimatorOptions(), "gravity_gradient").restart_quiet_s == 1200.0
    assert mekf.resolve_options(mekf.EstimatorOptions(), "spinner").restart_quiet_s == 600.0


def test_estimate_started_inside_the_pass_covers_it_all():
    """``estimate(start_at=k)`` initialises at sample ``k`` (no given state), filters forward to
    the end and backward in time to the start: ``start_index`` is ``k`` and the attitude is finite
    and accurate on both sides."""
    d = synth_spinner(duration_s=240.0, rate_hz=4.0, seed=5)
    k = 400
    est = mekf.estimate(d["t_ns"], d["z"], d["b"], d["r"], d["eclipse"], None, INERTIA, "spinner", 1.5, start_at=k)
    assert est.start_index == k
    assert any("start_at" in m for m in est.log)
    err = np.degrees(np.linalg.norm(quat_to_rotvec(quat_multiply(quat_conj(d["q"]), est.q_gcrs_from_body)), axis=1))
    assert np.sqrt(np.mean(err[:k] ** 2)) < 0.1 and np.sqrt(np.mean(err[k:] ** 2)) < 0.1  # deg
    with pytest.raises(InputError, match="start_at"):
        mekf.estimate(d["t_ns"], d["z"], d["b"], d["r"], d["eclipse"], None, INERTIA, "spinner", 1.5,
                      start_at=len(d["t_ns"]))
    with pytest.raises(InputError, match="cannot be combined with q0"):
        mekf.estimate(d["t_ns"], d["z"], d["b"], d["r"], d["eclipse"], None, INERTIA, "spinner", 1.5,
                      start_at=k, q0=d["q"][0])


@pytest.mark.parametrize("kind", ["spinner", "free"])
def test_mounting_sigma_enters_the_reported_covariance(kind):
    """``[estimator] mounting_sigma_deg``: its variance is added to the reported attitude covariance,
    about a spinner's spin axis only (its tilt is measured) and on every axis otherwise; the
    attitude itself does not move."""
    d = synth_spinner(duration_s=60.0, rate_hz=4.0, seed=3)
    kw = dict(q0=d["q"][0], w0_body_rad_s=d["w"][0])
    a = mekf.estimate(d["t_ns"], d["z"], d["b"], d["r"], None, None, INERTIA, kind, 1.5, **kw)
    b = mekf.estimate(d["t_ns"], d["z"], d["b"], d["r"], None, None, INERTIA, kind, 1.5,
                      options=mekf.EstimatorOptions(mounting_sigma_deg=0.5), **kw)
    np.testing.assert_array_equal(a.q_gcrs_from_body, b.q_gcrs_from_body)
    v = np.radians(0.5) ** 2  # rad^2
    add = np.diag([0.0, 0.0, v]) if kind == "spinner" else np.eye(3) * v  # INERTIA's largest moment is z
    np.testing.assert_allclose(b.attitude_cov_rad2 - a.attitude_cov_rad2, np.broadcast_to(add, a.attitude_cov_rad2.shape),
                               rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="mounting_sigma_deg"):
        mekf.EstimatorOptions(mounting_sigma_deg=-1.0)


def test_a_reestimate_carries_the_first_estimates_alternatives():
    """A re-estimate from an earlier estimate's state runs no hypothesis bank; given that estimate's
    alternatives (``Estimate.alternatives()``) it adds their spread about its own attitude to the
    reported covariance, ``w d d^T`` with ``d`` the alternative's rotation from this estimate
    (body frame), as the first estimate did; the attitude itself does not move."""
    d = synth_spinner(duration_s=60.0, rate_hz=4.0, seed=3)
    args = (d["t_ns"], d["z"], d["b"], d["r"], None, None, INERTIA, "spinner", 1.5)
    kw = dict(q0=d["q"][0], w0_body_rad_s=d["w"][0])
    a = mekf.estimate(*args, **kw)
    assert a.alternatives() is None  # a given start: no bank, no mixture
    # an alternative 2 deg about body x from the estimate, weight 0.3
    rot = np.radians([2.0, 0.0, 0.0])
    q_alt = quat_multiply(a.q_gcrs_from_body, np.broadcast_to(rotvec_to_quat(rot), (d["t_ns"].size, 4)))
    alt = (("spin axis (wide start)",), (0.3,), q_alt[:, None, :])
    b = mekf.estimate(*args, alternatives=alt, **kw)
    np.testing.assert_array_equal(a.q_gcrs_from_body, b.q_gcrs_from_body)
    add = 0.3 * np.outer(rot, rot)  # rad^2
    np.testing.assert_allclose(b.attitude_cov_rad2 - a.attitude_cov_rad2, np.broadcast_to(add, a.attitude_cov_rad2.shape),
                               rtol=0, atol=1e-12)
    assert any("'spin axis (wide start)' (weight 0.30" in m for m in b.log)
    # and b carries them on, as the same attitudes
    labels, weights, q_b = b.alternatives()
    assert labels == ("spin axis (wide start)",) and weights == (0.3,)
    np.testing.assert_allclose(np.abs(np.sum(q_b[:, 0] * q_alt, axis=1)), 1.0, rtol=0, atol=1e-12)
    with pytest.raises(InputError, match=r"alternatives must be .* shape \(240, K, 4\)"):
        mekf.estimate(*args, alternatives=(("x",), (0.3,), q_alt), **kw)


def test_a_pass_too_large_for_memory_is_refused_before_allocating():
    # 10 Hz for a day at n = 13: 864001 steps x 10.8 kB = 9.3 GB against 4 GB available (4e9 / 10816 B
    # per step = 369822 steps, 10.3 h at 10 Hz)
    with pytest.raises(MemoryBudgetError, match=r"9\.3 GB .* 4\.0 GB are available.*at most ~369822 samples \(10\.3 h at 10 Hz\)"):
        mekf.check_memory(864001, 13, 0.0, rate_hz=10.0, available_bytes=4 * 10**9)
    assert mekf.check_memory(86401, 13, 0.0, available_bytes=4 * 10**9) == 64 * 169 * 86401
    assert mekf.check_memory(864001, 13, -1.0, available_bytes=1) == 64 * 169 * 864001  # check off
    # through estimate(): the mission file's limit, with the advice in the message
    d = synth_spinner(duration_s=20.0, rate_hz=2.0)
    with pytest.raises(MemoryBudgetError, match=r"memory_limit_gb.*Split the telemetry"):
        mekf.estimate(d["t_ns"], d["z"], d["b"], d["r"], None, None, INERTIA, "spinner", 1.5,
                      options=mekf.EstimatorOptions(memory_limit_gb=1e-6))


def _second_pass_case(current_until_s):
    """A 1 Hz pass, 1000 s, with a CUSUM alarm run over 400-600 s and a 60 nT current
    perpendicular to B over 400 s .. ``current_until_s``; the smoothed attitude is the truth
    (60 nT: above the anomaly floor after the 300 s high-pass, its echo in the high-pass below)."""
    from types import SimpleNamespace

    t_s = np.arange(1000.0)
    t = (t_s * 1e9).astype(np.int64)
    ang = 2 * math.pi * t_s / 5900.0
    bref = 30000.0 * np.stack([np.cos(ang), np.sin(ang), 0.3 * np.ones_like(ang)], 1)
    q = np.tile(rotvec_to_quat(np.array([0.2, -0.1, 0.3])), (t.size, 1))
    b_body = quat_rotate(quat_conj(q), bref)
    east = np.cross(b_body, [0.0, 0.0, 1.0])
    east /= np.linalg.norm(east, axis=1, keepdims=True)
    cur = (t_s >= 400) & (t_s < current_until_s)
    z = b_body + 60.0 * cur[:, None] * east + np.random.default_rng(5).normal(0, 1.5, b_body.shape)
    g = np.zeros((t.size, 3))
    run = (t_s >= 400) & (t_s <= 600)
    g[run] = 40.0
    fw = SimpleNamespace(cusum_g=g, tripped=run.copy())
    n = 10
    P = np.tile(np.eye(n) * 1e-10, (t.size, 1, 1))
    sm = SimpleNamespace(q_gcrs_from_body=q, P=P, field_error_gcrs_nT=np.zeros((t.size, 3)))
    return t, t_s, z, bref, fw, sm, cur, run


@pytest.mark.parametrize("kind, release", [("spinner", True), ("gravity_gradient", False)])
def test_second_pass_releases_the_quiet_tail_of_an_alarm(kind, release):
    """The samples of a first-pass alarm after the last one that carries a current (smoothed
    residual perpendicular to B above the floor) are released for the re-run (spinners,
    ``release_quiet = "auto"``); the current itself, and everything on a pointer, stays flagged."""
    t, t_s, z, bref, fw, sm, cur, run = _second_pass_case(current_until_s=500.0)
    use = np.ones(t.size, bool)
    det = DetectorOptions()
    flagged, released, quiet, _ = mekf._second_pass_flags(t, z, bref, use, fw, sm, 1.5, mekf.EstimatorOptions(), det,
                                                       kind=kind)
    assert not quiet.any()  # no backward test without the backward run
    assert np.all(flagged[cur]) and not released[cur].any()
    tail = run & (t_s > 500 + det.dilate_s)
    if release:
        assert np.all(released[tail]) and not flagged[tail].any()
        assert not (released & ~run).any()
    else:
        assert not released.any() and np.all(flagged[tail])
    off = mekf._second_pass_flags(t, z, bref, use, fw, sm, 1.5, mekf.EstimatorOptions(),
                                  DetectorOptions(release_quiet="off"), kind="spinner")
    assert not off[1].any() and np.all(off[0][run])
    # no release where the current lasts to the end of the alarm
    t, t_s, z, bref, fw, sm, cur, run = _second_pass_case(current_until_s=601.0)
    flagged, released, _, _ = mekf._second_pass_flags(t, z, bref, use, fw, sm, 1.5, mekf.EstimatorOptions(), det,
                                                   kind=kind)
    assert not released.any() and np.all(flagged[run])


def test_second_pass_keeps_a_tail_of_few_samples_flagged():
    """A tail of 6 samples at 1 Hz (longer than release_min_s = 3 s) is too little evidence of a
    quiet field to use untested: it stays flagged unless ``release_min_samples`` allows it (freja
    seed 2, 6000 s at 1 Hz: 6 released samples of a 45 nT current, 2.0 -> 4.6 deg)."""
    t, t_s, z, bref, fw, sm, cur, run = _second_pass_case(current_until_s=500.0)
    run &= t_s <= 510.0  # the alarm ends 10 s after the current: a tail of 505-510 s
    fw.tripped[~run] = False
    fw.cusum_g[~run] = 0.0
    use = np.ones(t.size, bool)
    tail = run & (t_s > 500.0 + 4.0)
    assert tail.sum() == 6
    flagged, released, _, _ = mekf._second_pass_flags(t, z, bref, use, fw, sm, 1.5, mekf.EstimatorOptions(),
                                                   DetectorOptions(), kind="spinner")
    assert not released.any() and np.all(flagged[run])
    flagged, released, _, _ = mekf._second_pass_flags(t, z, bref, use, fw, sm, 1.5, mekf.EstimatorOptions(),
                                                   DetectorOptions(release_min_samples=4), kind="spinner")
    np.testing.assert_array_equal(released, tail)


@pytest.mark.parametrize("kind, seconds, expect", [("spinner", 300.0, True), ("spinner", 0.0, False),
                                                   ("gravity_gradient", 300.0, False)])
def test_second_pass_backward_test_reports_the_tail_after_a_current(kind, seconds, expect):
    """A current over 400-500 s and an alarm over 400-600 s, with a release floor below the noise
    (as where the smoothed attitude in the tail is off): nothing is released, and a backward run
    whose latest alarm ends at 500 s makes the run's samples from 505 s quiet (spinners, with the
    release; ``backward_test_s = 0`` or a pointer: none).  They stay flagged."""
    t, t_s, z, bref, fw, sm, cur, run = _second_pass_case(current_until_s=500.0)
    use = np.ones(t.size, bool)
    det = DetectorOptions(backward_test_s=seconds, release_floor_nT=0.01)
    flagged, released, quiet, _ = mekf._second_pass_flags(
        t, z, bref, use, fw, sm, 1.5, mekf.EstimatorOptions(), det, kind=kind,
        backward=lambda k, lo: t_s[lo:k + 1] <= 500.0)
    assert not released.any() and np.all(flagged[run])
    if expect:
        np.testing.assert_array_equal(quiet, run & (t_s > 505.0))
    else:
        assert not quiet.any()


def _backward_case(run_s=(400.0, 500.0), quiet_after_s=None, rate_hz=4.0, duration_s=900.0):
    """Times (1 Hz-ish grid), a CUSUM run over ``run_s`` and the flags the second pass would
    give it (the run dilated by 5 s), plus a second alarm ``quiet_after_s`` after the run's end."""
    t_s = np.arange(0.0, duration_s, 1.0 / rate_hz)
    t = (t_s * 1e9).astype(np.int64)
    runs = (t_s >= run_s[0]) & (t_s <= run_s[1])
    if quiet_after_s is not None:
        runs |= (t_s >= run_s[1] + quiet_after_s) & (t_s <= run_s[1] + quiet_after_s + 20.0)
    flagged = mekf._detect.dilate(t, runs, 5.0)
    return t, t_s, np.ones(t.size, bool), flagged, runs


def _recording_backward(t_s, current_end_s, calls):
    """A stand-in for the backward detection run: records ``(k, lo)`` and raises its alarm over
    ``lo..`` the current's end at ``current_end_s``."""
    def backward(k, lo):
        calls.append((k, lo))
        return t_s[lo:k + 1] <= current_end_s
    return backward


def test_backward_quiet_takes_the_run_after_the_backward_alarm():
    """A backward detection run from the quiet data after an alarm: the alarm's samples after the
    backward run's latest alarm (the current's end seen from after it, plus ``dilate_s``) are quiet,
    and nothing else is; the backward run starts at the first unflagged sample after the alarm and
    reaches ``backward_test_s`` back."""
    t, t_s, use, flagged, runs = _backward_case()
    det = DetectorOptions()
    calls = []  # the current ended at 440 s: the backward run's alarm covers lo..440 s
    quiet = mekf._backward_quiet(t, use, flagged, runs, _recording_backward(t_s, 440.0, calls), det)
    (k, lo), = calls
    assert flagged[k - 1] and not flagged[k] and t_s[k] == pytest.approx(505.25)  # first sample after the flags
    assert t_s[lo] == pytest.approx(t_s[k] - det.backward_test_s, abs=0.25)
    expect = runs & (t_s > 440.0 + det.dilate_s)
    np.testing.assert_array_equal(quiet, expect)


@pytest.mark.parametrize("case, why", [
    (dict(run_s=(400.0, 420.0)), "an alarm shorter than MIN_QUIET_RUN_S is a sheet edge's answer, not a tail"),
    (dict(quiet_after_s=60.0), "the anchor must open ANCHOR_QUIET_S of unflagged data"),
    (dict(run_s=(400.0, 899.0)), "no anchor after the alarm"),
])
def test_backward_quiet_needs_a_long_alarm_and_a_quiet_anchor(case, why):
    t, t_s, use, flagged, runs = _backward_case(**case)
    called = []
    quiet = mekf._backward_quiet(t, use, flagged, runs, lambda k, lo: called.append(k) or np.ones(k - lo + 1, bool),
                                 DetectorOptions())
    assert not quiet.any() and not called, why


def test_backward_quiet_tests_a_long_alarm_with_short_re_trips_after_it_as_one():
    """Alarms 3.3 and 5.3 s after a long one (freja 1800 s seed 10: the test re-tripped twice for a
    few seconds after a 585 s alarm, which then had no anchor with ANCHOR_QUIET_S of quiet data
    after it) are one run with it: tested from after the last, its samples after the backward
    alarm are quiet, and the samples between the alarms (not in any run) are not returned."""
    t, t_s, use, _, runs = _backward_case()
    runs = runs | ((t_s >= 503.3) & (t_s <= 505.0)) | ((t_s >= 510.3) & (t_s <= 512.0))
    flagged = mekf._detect.dilate(t, runs, 5.0)
    calls = []
    backward = _recording_backward(t_s, 440.0, calls)
    det = DetectorOptions()
    quiet = mekf._backward_quiet(t, use, flagged, runs, backward, det)
    (k, lo), = calls
    assert t_s[k] == pytest.approx(517.25)  # after the last re-trip's flags
    np.testing.assert_array_equal(quiet, runs & (t_s > 440.0 + det.dilate_s))
    # 20 s apart they are separate alarms: the long one's anchor has no quiet stretch after it
    runs2 = _backward_case()[4] | ((t_s >= 520.0) & (t_s <= 522.0))
    calls.clear()
    quiet2 = mekf._backward_quiet(t, use, mekf._detect.dilate(t, runs2, 5.0), runs2, backward, det)
    assert not quiet2.any() and not calls


def test_backward_quiet_is_no_evidence_without_a_backward_alarm():
    """A backward run that raises no alarm may have absorbed the current: nothing is quiet."""
    t, t_s, use, flagged, runs = _backward_case()
    none = mekf._backward_quiet(t, use, flagged, runs, lambda k, lo: np.zeros(k - lo + 1, bool), DetectorOptions())
    assert not none.any()


def test_backward_quiet_reaches_back_over_an_alarm_longer_than_backward_test_s():
    """The backward run reaches ``backward_test_s`` back, and at least ``dilate_s`` before the alarm's
    start: an alarm of 1400 s (a spinner's test kept tripped for as long after a long crossing, freja
    5400 s seed 8 at 4 Hz) whose current ended at 1000 s is quiet from 1005 s (it had stayed
    reported disturbed: 1100 s of false alarms)."""
    t, t_s, use, flagged, runs = _backward_case(run_s=(400.0, 1800.0), duration_s=2400.0)
    calls = []
    det = DetectorOptions()
    quiet = mekf._backward_quiet(t, use, flagged, runs, _recording_backward(t_s, 1000.0, calls), det)
    (k, lo), = calls
    assert t_s[lo] == pytest.approx(400.0 - det.dilate_s, abs=0.25)
    np.testing.assert_array_equal(quiet, runs & (t_s > 1000.0 + det.dilate_s))


def test_reestimate_reports_the_quiet_samples_it_is_given():
    """A re-estimate given an earlier estimate's ``quiet_flagged`` samples (in ``exclude`` too)
    processes them exactly as flagged ones and reports them as not disturbed."""
    d = synth_spinner(duration_s=200.0, rate_hz=4.0, fac=(60.0, 100.0, 400.0), seed=6)
    t_s = (d["t_ns"] - d["t_ns"][0]) * 1e-9
    flags = (t_s >= 58.0) & (t_s <= 102.0)
    qf = (t_s > 102.0) & (t_s < 130.0)
    kw = dict(q0=d["q"][0], w0_body_rad_s=d["w"][0], exclude=flags | qf, covariance_terms=False)
    base = mekf.estimate(d["t_ns"], d["z"], d["b"], d["r"], d["eclipse"], None, INERTIA, "spinner", 1.5, **kw)
    est = mekf.estimate(d["t_ns"], d["z"], d["b"], d["r"], d["eclipse"], None, INERTIA, "spinner", 1.5,
                        quiet_flagged=qf, **kw)
    np.testing.assert_array_equal(est.q_gcrs_from_body, base.q_gcrs_from_body)
    np.testing.assert_array_equal(est.used, base.used)
    np.testing.assert_array_equal(est.quiet_flagged, qf)
    np.testing.assert_array_equal(est.disturbed, base.disturbed & ~qf)
    assert np.all(base.disturbed[qf]) and np.all(est.disturbed[flags])


def test_reestimate_releases_what_the_first_estimate_released():
    """A re-estimate with an earlier estimate's flags (``exclude``) and released samples
    (``release``) uses the released ones untested, the flagged ones not at all, and reports the
    release it made (``Estimate.released``); with ``release_quiet = "off"`` nothing is released."""
    d = synth_spinner(duration_s=200.0, rate_hz=4.0, fac=(60.0, 100.0, 400.0), seed=6)
    t_s = (d["t_ns"] - d["t_ns"][0]) * 1e-9
    flags = (t_s >= 58.0) & (t_s <= 102.0)
    rel = (t_s > 120.0) & (t_s < 140.0)
    kw = dict(q0=d["q"][0], w0_body_rad_s=d["w"][0], exclude=flags, release=rel, covariance_terms=False)
    est = mekf.estimate(d["t_ns"], d["z"], d["b"], d["r"], d["eclipse"], None, INERTIA, "spinner", 1.5, **kw)
    np.testing.assert_array_equal(est.released, rel)
    assert np.all(est.used[rel]) and not est.used[flags].any() and np.all(est.disturbed[flags])
    assert np.all(est.forward.cusum_g[rel] == 0.0)
    off = mekf.estimate(d["t_ns"], d["z"], d["b"], d["r"], d["eclipse"], None, INERTIA, "spinner", 1.5,
                        detector=DetectorOptions(release_quiet="off"), **kw)
    assert not off.released.any()


def test_inertia_walk_runs_from_a_transition_before_the_pass():
    """``inertia_walk_psd``: after each transition J may walk for ``inertia_window_s`` at
    ``reset_sigma^2 / window``; a transition before the first sample (``transition_before_ns``)
    walks the rest of its window from the start; without eclipse resets there is none."""
    opts = mekf.EstimatorOptions(inertia_window_s=600.0, inertia_reset_sigma_kgm2=3.0)
    t_ns = np.int64(7e17) + np.arange(0, 1200, 1, dtype=np.int64) * 1_000_000_000
    ecl = np.arange(t_ns.size) >= 900  # eclipse entry at 900 s
    q = 9.0 / 600.0  # kg^2 m^4 / s
    tr, jq = mekf.inertia_walk_psd(t_ns, ecl, opts)
    assert np.flatnonzero(tr).tolist() == [900]
    np.testing.assert_array_equal(jq, np.where(np.arange(t_ns.size) >= 900, q, 0.0))
    _, jq2 = mekf.inertia_walk_psd(t_ns, ecl, opts, transition_before_ns=int(t_ns[0]) - 200_000_000_000)
    np.testing.assert_array_equal(jq2, jq + np.where(np.arange(t_ns.size) < 400, q, 0.0))
    _, jq3 = mekf.inertia_walk_psd(t_ns, ecl, mekf.EstimatorOptions(eclipse_resets=False),
                                   transition_before_ns=int(t_ns[0]))
    assert not jq3.any()


def test_rate_prior_scale_decays_from_the_last_transition():
    """The inertia rate's start variance share ``exp(-2 dt / tau_r)`` from the last transition at or
    before the start (in the data, else ``transition_before_ns``); 0 outside the window."""
    opts = mekf.EstimatorOptions(inertia_window_s=600.0, inertia_rate_tau_s=150.0)
    t_ns = np.int64(7e17) + np.arange(0, 1200, dtype=np.int64) * 1_000_000_000
    tr = np.zeros(t_ns.size, bool)
    tr[100] = True
    assert math.isclose(mekf.rate_prior_scale(t_ns, 160, tr, opts), math.exp(-2.0 * 60.0 / 150.0))
    assert mekf.rate_prior_scale(t_ns, 100, tr, opts) == 1.0
    assert mekf.rate_prior_scale(t_ns, 50, tr, opts) == 0.0  # no transition yet, none before the data
    before = int(t_ns[0]) - 30_000_000_000
    assert math.isclose(mekf.rate_prior_scale(t_ns, 50, tr, opts, before), math.exp(-2.0 * 80.0 / 150.0))
    assert mekf.rate_prior_scale(t_ns, 800, tr, opts) == 0.0  # the window (600 s) is over
    assert mekf.rate_prior_scale(t_ns, 160, tr, mekf.EstimatorOptions(eclipse_resets=False)) == 0.0


def test_h1_variance_grows_with_the_rate_above_deweight_rate_hz():
    """``[detector] deweight_rate_hz`` (default 4 Hz): a spinner's alarm-time H1 variance is per
    sample up to that rate and grows with the rate above it, so a current carries the same
    information per second at 8 or 32 Hz as at 4 Hz.  Kernel parameter 27 (the H1 multiplier) is
    ``deweight_factor`` at 1, 2 and 4 Hz and 2x / 8x it at 8 / 32 Hz; the sheet frame's cross terms
    (42, 43) do not change with the rate; a higher ``deweight_rate_hz`` leaves it per sample.  Zero
    or below is refused with the option's name."""
    opts = mekf.EstimatorOptions()
    det = DetectorOptions()

    def prm(d, rate_hz):
        return mekf._params(opts, d, 1.5, False, INERTIA, 2, "spinner", rate_hz)

    for rate_hz, scale in ((1.0, 1.0), (2.0, 1.0), (4.0, 1.0), (8.0, 2.0), (32.0, 8.0)):
        p = prm(det, rate_hz)
        assert p[27] == pytest.approx(det.deweight_factor * scale)
        assert p[42] == det.deweight_cross_factor and p[43] == pytest.approx(det.deweight_cross_east ** 2)
        assert prm(DetectorOptions(deweight_rate_hz=64.0), rate_hz)[27] == det.deweight_factor
    with pytest.raises(ValueError, match="deweight_rate_hz"):
        DetectorOptions(deweight_rate_hz=0.0)
