"""recon.init: spin fit, TRIAD and the initial hypotheses on synthetic truth."""

import math
import re

import numpy as np
import pytest
from hypothesis import given, strategies as st
from scipy.spatial.transform import Rotation

from recon import init
from recon.config import options_from_mapping
from recon.errors import ConfigError, ConvergenceError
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
    labels = [h.label for h in hyps]
    # this synthetic spinner nutates by 0.46 deg (w0 = 0.01, -0.005, 1.047 rad/s): a start on its cone too
    assert labels[0] == "spin axis" and labels[-1] == "opposite spin axis" and len(labels) == 3
    assert re.fullmatch(r"spin axis \(nutating 0\.(4[0-9]|5[0-5]) deg\)", labels[1]), labels
    err = math.degrees(quat_angle_rad(hyps[0].q_gcrs_from_body, d["q"][0]))
    assert err < math.degrees(hyps[0].att_sigma_rad) * 3
    err_n = math.degrees(quat_angle_rad(hyps[1].q_gcrs_from_body, d["q"][0]))   # measured 0.11 vs 0.75 deg
    assert err_n < 0.3 * err
    assert np.linalg.norm(hyps[1].w_body_rad_s - d["w"][0]) < 0.5 * np.linalg.norm(hyps[0].w_body_rad_s - d["w"][0])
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


# --- spin-rate fit at low sample rates, with gaps and disturbances ------------------------------
# The body field of a spinner turns in the spin plane at -w (minus the slow inertial drift of the
# field, ~0.007 rad/s in this pass; the existing test uses 0.01), so the fitted rate must match the truth at
# any sample rate with >= ~3 samples per spin (10 rpm = 0.167 Hz spin: 1 Hz is 6, 0.5 Hz is 3).
RATE_TOL_RAD_S = 0.01
T0_NS = 765_000_000_000_000_000  # an arbitrary epoch (as in test_mekf)


@pytest.mark.parametrize("decim, rate_hz", [(8, 1.0), (16, 0.5)])
def test_spin_fit_at_low_sample_rate(spinner, decim, rate_hz):
    d = spinner
    s = slice(None, None, decim)
    f = init.fit_spin(d["t_ns"][s], d["z"][s], d["b"][s], np.ones(d["t_ns"][s].size, bool), 2, 600.0)
    assert f.coherent, f.message
    assert f.rate_rad_s == pytest.approx(d["w"][0, 2], abs=RATE_TOL_RAD_S)
    h_gcrs = quat_rotate(d["q"], d["w"] * INERTIA)
    s_true = h_gcrs.mean(axis=0) / np.linalg.norm(h_gcrs.mean(axis=0))
    assert math.degrees(math.acos(np.clip(f.s_gcrs @ s_true, -1, 1))) < 1.0


def test_spin_fit_tolerates_gaps_spikes_and_a_disturbed_first_window(spinner):
    d = spinner
    rng = np.random.default_rng(11)
    s = slice(None, None, 8)  # 1 Hz
    t, z, b = d["t_ns"][s], d["z"][s].copy(), d["b"][s]
    use = rng.random(t.size) > 0.3          # 30 % random gaps
    use[30:90] = False                      # and a 60 s outage
    k = rng.random(t.size) < 0.05
    z[k] += rng.normal(0.0, 3000.0, (k.sum(), 3))  # 5 % spikes of 3000 nT
    f = init.fit_spin(t, z, b, use, 2, 600.0)
    assert f.coherent, f.message
    assert f.rate_rad_s == pytest.approx(d["w"][0, 2], abs=RATE_TOL_RAD_S)
    # first 120 s swamped by 20000 nT noise: the fit must widen its window and still find the spin
    z2 = d["z"][s].copy()
    z2[:120] += rng.normal(0.0, 20000.0, (120, 3))
    f2 = init.fit_spin(t, z2, b, np.ones(t.size, bool), 2, 600.0)
    assert f2.coherent, f2.message
    assert f2.rate_rad_s == pytest.approx(d["w"][0, 2], abs=RATE_TOL_RAD_S)
    span_s = float(re.search(r"turns in (\d+) s", f2.message).group(1))
    assert span_s > 200.0, f2.message


def _rotating_field(rate_rad_s, fs_hz, duration_s, seed, gap_frac=0.0, noise_nT=5.0):
    """Exact body field of a body spinning at ``rate_rad_s`` about z in a constant inertial field
    (b_body = Rz(-w t) b0): the fitted rate must equal ``rate_rad_s`` (no drift term)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, 1.0 / fs_hz)
    b0 = np.array([18000.0, 0.0, 25000.0])
    a = -rate_rad_s * t
    z = np.stack([np.cos(a) * b0[0], np.sin(a) * b0[0], np.full(t.size, b0[2])], 1)
    z += noise_nT * rng.standard_normal(z.shape)
    use = rng.random(t.size) >= gap_frac
    use[0] = True
    return np.round(t * 1e9).astype(np.int64) + T0_NS, z, np.tile(b0, (t.size, 1)), use



@given(rpm=st.floats(1.0, 30.0), samples_per_spin=st.floats(3.0, 40.0), sign=st.sampled_from([-1.0, 1.0]),
       gap_frac=st.floats(0.0, 0.4), seed=st.integers(0, 2**16))
def test_spin_fit_rate_property(rpm, samples_per_spin, sign, gap_frac, seed):
    w = sign * rpm * 2 * math.pi / 60
    fs = samples_per_spin * abs(w) / (2 * math.pi)
    dur = max(600.0, 30 / fs)
    t, z, b, use = _rotating_field(w, fs, dur, seed, gap_frac)
    f = init.fit_spin(t, z, b, use, 2, dur)
    assert f.coherent, f.message
    # resolution of the refined peak is far below 1/T; 1e-4 rad/s is ~1/100 of a bin at 600 s
    assert f.rate_rad_s == pytest.approx(w, abs=1e-4)


def test_no_rotation_is_not_coherent_and_spinner_init_raises(spinner):
    d = spinner
    n = 2000
    rng = np.random.default_rng(5)
    z = np.tile(d["z"][0], (n, 1)) + 1.5 * rng.standard_normal((n, 3))
    f = init.fit_spin(d["t_ns"][:n], z, d["b"][:n], np.ones(n, bool), 2, 600.0)
    assert not f.coherent
    with pytest.raises(ConvergenceError, match="does not rotate"):
        init.hypotheses(d["t_ns"][:n], z, d["b"][:n], d["r"][:n], np.ones(n, bool), INERTIA, "spinner")
    # a libration (+-30 deg about z, 20 s period) is an oscillation, not a spin
    ang = np.radians(30) * np.sin(2 * np.pi * 0.05 * (d["t_ns"][:n] - d["t_ns"][0]) * 1e-9)
    zl = np.stack([np.cos(ang) * z[:, 0] - np.sin(ang) * z[:, 1], np.sin(ang) * z[:, 0] + np.cos(ang) * z[:, 1],
                   z[:, 2]], 1)
    assert not init.fit_spin(d["t_ns"][:n], zl, d["b"][:n], np.ones(n, bool), 2, 600.0).coherent


def test_spin_about_other_axis_is_found_when_largest_inertia_axis_does_not_spin(spinner):
    d = spinner
    s = slice(None, None, 8)
    use = np.ones(d["t_ns"][s].size, bool)
    # about body x the spin-plane field is a one-dimensional oscillation (mirror peak): not a spin
    assert not init.fit_spin(d["t_ns"][s], d["z"][s], d["b"][s], use, 0, 600.0).coherent
    # inertia declared with x largest: the initialiser must fall back to the axis that spins (z)
    hyps, msgs = init.hypotheses(d["t_ns"][s], d["z"][s], d["b"][s], d["r"][s], use,
                                 np.array([200.0, 150.0, 100.0]), "spinner")
    assert hyps[0].w_body_rad_s[2] == pytest.approx(d["w"][0, 2], abs=RATE_TOL_RAD_S)
    assert abs(hyps[0].w_body_rad_s[0]) == 0.0
    err = math.degrees(quat_angle_rad(hyps[0].q_gcrs_from_body, d["q"][0]))
    assert err < math.degrees(hyps[0].att_sigma_rad) * 3


def test_grid_spectrum_matches_direct_dft():
    # reference path: the gridded FFT periodogram equals the direct sum at its own frequencies
    rng = np.random.default_rng(3)
    t = np.arange(200) * 0.5
    keep = rng.random(200) > 0.2
    u = rng.normal(size=200) + 1j * rng.normal(size=200)
    f, p = init._grid_spectrum(t[keep], u[keep], 1.0)
    for i in rng.choice(f.size, 10, replace=False):
        assert p[i] == pytest.approx(init._power(t[keep], u[keep], f[i]) * keep.sum(), rel=1e-9)


def test_second_hypothesis_is_mirror_only_when_it_fits_as_well(spinner):
    d = spinner
    use = np.ones(d["t_ns"].size, bool)
    f = init.fit_spin(d["t_ns"], d["z"], d["b"], use, 2, 600.0)
    assert f.rms <= f.rms_alt
    hyps, _ = init.hypotheses(d["t_ns"], d["z"], d["b"], d["r"], use, INERTIA, "spinner")
    s2 = quat_to_dcm(next(h for h in hyps if h.label == "opposite spin axis").q_gcrs_from_body)[:, 2]
    if f.rms_alt > init.ALT_RMS_RATIO * f.rms:  # here 0.017 vs 0.0032: the mirror is not offered
        np.testing.assert_allclose(s2, -f.s_gcrs, atol=1e-9)
    # field directions exactly on a great circle (the x-y plane): s and its mirror (z flipped)
    # give identical direction cosines, so both must be offered and one must be the truth
    n, w, om = 2400, 1.0, 2 * math.pi / 6000.0
    t = np.arange(n) * 0.25
    B = 30000.0 * np.stack([np.cos(om * t), np.sin(om * t), np.zeros(n)], 1)
    s_true = np.array([math.sin(math.radians(50)), 0.0, math.cos(math.radians(50))])
    R_al = Rotation.align_vectors([s_true], [[0.0, 0.0, 1.0]])[0]
    R_t = R_al * Rotation.from_rotvec(np.outer(w * t, [0.0, 0.0, 1.0]))
    z = R_t.inv().apply(B)
    tn = np.round(t * 1e9).astype(np.int64) + T0_NS
    r = 7000.0 * np.stack([np.cos(om * t), np.sin(om * t), np.zeros(n)], 1)
    hyps, _ = init.hypotheses(tn, z, B, r, np.ones(n, bool), INERTIA, "spinner")
    axes = [quat_to_dcm(h.q_gcrs_from_body)[:, 2] for h in hyps]
    mirror = s_true * np.array([1.0, 1.0, -1.0])
    assert min(math.degrees(math.acos(np.clip(a @ s_true, -1, 1))) for a in axes) < 0.5
    assert min(math.degrees(math.acos(np.clip(a @ mirror, -1, 1))) for a in axes) < 0.5
    q_true = R_t[0].as_quat()
    assert min(math.degrees(quat_angle_rad(h.q_gcrs_from_body, q_true)) for h in hyps) < 1.0


# ------------------------------------------------------------------ nutation (torque-free coning)

def _torque_free(inertia, w0, q0, t_s):
    """Rigid-body torque-free motion by RK4 on (q, h): reference trajectory for the nutation
    tests (independent of recon's filter dynamics)."""
    inr = np.asarray(inertia, float)

    def deriv(q, h):
        w = h / inr
        x, y, z, qw = q
        dq = 0.5 * np.array([qw * w[0] + y * w[2] - z * w[1], qw * w[1] + z * w[0] - x * w[2],
                             qw * w[2] + x * w[1] - y * w[0], -x * w[0] - y * w[1] - z * w[2]])
        return dq, -np.cross(w, h)

    q, h = np.array(q0, float), inr * np.asarray(w0, float)
    qs, ws = [q.copy()], [h / inr]
    for dt in np.diff(t_s):
        n = max(1, int(math.ceil(dt / 0.01)))
        for _ in range(n):
            d = dt / n
            k1 = deriv(q, h)
            k2 = deriv(q + 0.5 * d * k1[0], h + 0.5 * d * k1[1])
            k3 = deriv(q + 0.5 * d * k2[0], h + 0.5 * d * k2[1])
            k4 = deriv(q + d * k3[0], h + d * k3[1])
            q = q + d / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            h = h + d / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
            q /= np.linalg.norm(q)
        qs.append(q.copy())
        ws.append(h / inr)
    return np.array(qs), np.array(ws)


@pytest.mark.parametrize("theta_deg, spin", [(1.0, 1.08), (0.5, -1.08), (2.0, 0.6)])
def test_nutation_fit_recovers_the_cone_and_the_state(theta_deg, spin):
    """A torque-free freja-like body (118/131/159.7 kg m^2) nutating by ``theta``: the coning
    fit finds the mean half-cone to 10 % and the body axis direction at the reference epoch to
    0.25 theta; the state built from it is within 0.3 theta in attitude and 25 % of the
    transverse rate of the truth, with its angular momentum along sign(spin) s."""
    inertia = np.array([118.0, 131.0, 159.679])
    th = math.radians(theta_deg)
    # body rates with the angular momentum tilted by theta from the body z axis
    h_perp = inertia[2] * spin * math.tan(th)
    w0 = np.array([h_perp / inertia[0], 0.0, spin])
    q0 = Rotation.from_euler("xyz", [20.0, -35.0, 10.0], degrees=True).as_quat()
    t = np.arange(0.0, 200.0, 0.125)
    q, w = _torque_free(inertia, w0, q0, t)
    # a reference field that sweeps 15 deg over the window
    ang = np.radians(60.0 + 15.0 * t / t[-1])
    b_ref = 30000.0 * np.column_stack([np.cos(ang), 0.3 * np.ones_like(ang), np.sin(ang)])
    b_body = quat_rotate(np.asarray([qq * [-1, -1, -1, 1] for qq in q]), b_ref)   # R^T b_ref
    h_gcrs = quat_rotate(q[:1], (inertia * w[0])[None, :])[0]
    s = math.copysign(1.0, spin) * h_gcrs / np.linalg.norm(h_gcrs)        # mean axis of body +z
    c = b_body[:, 2] / np.linalg.norm(b_body, axis=1)
    a = b_ref / np.linalg.norm(b_ref, axis=1, keepdims=True)
    nut = init.fit_nutation(t, c, a, s, spin, inertia, 2, 0.0)
    assert nut is not None and nut.r2 > 0.9
    # the cone of an asymmetric body is elliptical (here 1.0-1.27 deg for theta = 1 deg): the fit
    # is a circle through it, compared with the mean half-cone
    z = np.array([quat_to_dcm(qq)[:, 2] for qq in q])
    cone = float(np.mean(np.arccos(np.clip(z @ s, -1.0, 1.0))))
    assert abs(nut.theta_rad - cone) < 0.1 * cone
    assert math.copysign(1.0, nut.rate_rad_s) == math.copysign(1.0, spin)   # positive about H
    assert math.acos(min(1.0, float(z[0] @ nut.axis_gcrs_at))) < 0.25 * th
    qn, wn = init.nutating_state(s, nut, spin, 2, inertia, b_body[0], b_ref[0])
    assert quat_angle_rad(qn, q[0]) < 0.3 * th + 1e-4
    assert abs(wn[2] - spin) < 1e-12
    # within the rate sigma the hypotheses give the nutating start (the circle through an
    # elliptical cone is ~20 % off in the transverse rate at one epoch)
    assert np.linalg.norm(wn[:2] - w[0, :2]) < 0.25 * np.linalg.norm(w[0, :2]) + 1e-3
    hn = quat_rotate(qn, inertia * wn)
    assert math.degrees(math.acos(min(1.0, float(hn @ (math.copysign(1.0, spin) * s)) / np.linalg.norm(hn)))) < 1e-9


def test_no_nutation_is_not_fitted_as_one():
    """A pure spin (no coning) with white noise on the direction cosines: the coning fit explains
    little of the residual, below the hypotheses' threshold."""
    rng = np.random.default_rng(4)
    t = np.arange(0.0, 200.0, 0.125)
    ang = np.radians(60.0 + 15.0 * t / t[-1])
    a = np.column_stack([np.cos(ang), 0.3 * np.ones_like(ang), np.sin(ang)])
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    s = np.array([0.2, 0.9, 0.1]) / np.linalg.norm([0.2, 0.9, 0.1])
    c = a @ s + rng.normal(0.0, 1e-3, t.size)
    nut = init.fit_nutation(t, c, a, s, 1.08, np.array([118.0, 131.0, 159.679]), 2, 0.0)
    assert nut is None or nut.r2 < init.NUTATION_MIN_R2


@pytest.mark.parametrize("spin", [0.0, 0.02])
def test_nutation_fit_needs_two_coning_periods(spin):
    """No spin, or a spin so slow that the window holds less than two coning periods: no fit."""
    t = np.arange(0.0, 200.0, 0.5)
    a = np.tile([0.6, 0.0, 0.8], (t.size, 1))
    s = np.array([0.0, 0.0, 1.0])
    c = a @ s + 1e-3 * np.sin(0.03 * t)
    assert init.fit_nutation(t, c, a, s, spin, np.array([118.0, 131.0, 159.679]), 2, 0.0) is None
