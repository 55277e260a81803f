"""Estimator robustness features of recon.init / recon.mekf on synthetic truth made here.

* the multi-minimum spin-axis search (``init._axis_minima``, ``_axis_cost_grid``) and the extra
  "spin axis minimum k" hypotheses;
* tempered hypothesis weights (``mekf.hypothesis_weights``) and the mixture covariance of
  alternatives the data cannot tell apart;
* the auroral-zone taper and the quiet start (``auroral_weight``, ``quiet_start_index``), and the
  time-reversed segment of ``estimate`` (``_join_forward``, ``_join_smoothed``);
* the calibration-offset consider covariance (``estimate(..., field_bias_cov_body_nT2=...)``).

Truth: a torque-free major-axis spinner (constant body rate about body z, the exact solution of
Euler's equations for a spin about a principal axis) in an axial dipole field along a 7000 km,
63 deg circular orbit (as ``benchmarks/bench_filter.py::synthetic_pass``), 1.5 nT white noise;
the estimator runs with ``gravity_gradient=False`` because the truth has no gravity-gradient
torque.  Direction-cosine geometries for the axis search are built from explicit arcs of unit
field directions, where the minima of ``|A s - c|^2`` are known by construction.
"""

import math
import re
import warnings
from dataclasses import fields, replace

import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st
from scipy.spatial.transform import Rotation

from recon import init, mekf
from recon.detect import DetectorOptions
from recon.rotations import quat_conj, quat_multiply, quat_to_dcm, quat_to_rotvec
from recon.sim.synthetic import dipole_spinner_pass
from recon.smoother import Smoothed

INERTIA = np.array([118.0, 131.0, 159.7])  # Freja, kg m^2 (as tests/test_mekf.py)
T0_NS = 765_000_000_000_000_000  # 1994-03-29, an arbitrary epoch (as tests/test_mekf.py)
SPIN_RAD_S = 1.047  # 10 rpm, Freja's nominal spin
NOISE_NT = 1.5
# a torque-free truth: the filter must not add a gravity-gradient torque the truth lacks
OPTS = mekf.EstimatorOptions(gravity_gradient=False)


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _ang_deg(a, b):
    return math.degrees(math.acos(float(np.clip(np.dot(a, b), -1.0, 1.0))))


def _arc(n, span_deg, tilt_deg, curv=0.0):
    """``n`` unit field directions along a small circle at elevation ``tilt_deg`` above the x-y
    plane, azimuth spanning ``span_deg`` (``curv`` bends it: elevation += curv * azimuth^2).  At
    ``tilt_deg = 0`` the arc is a great circle: ``s`` and its mirror in the x-y plane give identical
    direction cosines (an exact two-fold ambiguity)."""
    th = np.radians(np.linspace(-0.5 * span_deg, 0.5 * span_deg, n))
    el = math.radians(tilt_deg) + curv * th**2
    return np.stack([np.cos(th) * np.cos(el), np.sin(th) * np.cos(el), np.sin(el)], 1)


def _lm_axis_min(A, c, s0):
    """Independent reference: the local minimum of ``mean((A s - c)^2)`` on the unit sphere next
    to ``s0`` by MINPACK's Levenberg-Marquardt (scipy ``least_squares(method="lm")``) on a tangent
    plane chart at ``s0``, converged to rounding.  Returns ``(s, rms)``."""
    from scipy.optimize import least_squares

    s0 = _unit(s0)
    e1 = _unit(np.cross(s0, [1.0, 0.0, 0.0] if abs(s0[0]) < 0.9 else [0.0, 1.0, 0.0]))
    e2 = np.cross(s0, e1)
    f = lambda u: A @ _unit(s0 + u[0] * e1 + u[1] * e2) - c  # noqa: E731
    sol = least_squares(f, np.zeros(2), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return _unit(s0 + sol.x[0] * e1 + sol.x[1] * e2), float(np.sqrt(np.mean(f(sol.x) ** 2)))


def synthetic_pass(n_steps, rate_hz, spin_rad_s=SPIN_RAD_S, seed=0):
    """The benchmark's pass (:func:`recon.sim.synthetic.dipole_spinner_pass`): torque-free major-axis
    spinner, dipole field, circular 63 deg orbit.  Returns ``t_ns, z_body_nT, b_gcrs_nT, r_gcrs_km,
    q_true, w_body``."""
    return dipole_spinner_pass(n_steps, rate_hz, spin_rad_s, noise_nT=NOISE_NT, seed=seed, t0_ns=T0_NS)


def _att_err_deg(q_est, q_true):
    """(N,3) body-axis attitude error, deg."""
    return np.degrees(quat_to_rotvec(quat_multiply(quat_conj(q_est), q_true)))


# ============================================================================================
# spin-axis search on the unit sphere
# ============================================================================================
def test_axis_cost_grid_equals_direct_mean_square():
    """The quadratic-form grid cost ``s^T M s - 2 b.s + <c^2>`` is the mean square residual
    ``mean((A s - c)^2)`` for any ``s`` (unit or not): rounding-level agreement."""
    rng = np.random.default_rng(21)
    A = _unit(rng.normal(size=(300, 3)))
    c = A @ _unit(rng.normal(size=3)) + 0.01 * rng.normal(size=300)
    s = np.vstack([_unit(rng.normal(size=(50, 3))), rng.normal(size=(10, 3)) * 3.0])
    direct = np.mean((s @ A.T - c[None, :]) ** 2, axis=1)
    np.testing.assert_allclose(init._axis_cost_grid(A, c, s), direct, rtol=0, atol=1e-12)


# direction-cosine noise 1e-3 ~ 20 nT on a 20,000 nT field: the field-model error of a real pass
COS_NOISE = 1e-3
# a refined minimum within this of the truth counts as "found": the noise above moves the
# least-squares axis by < 0.1 deg on these 400-sample arcs (and the 1-deg de-duplication of
# _axis_minima must not merge the truth into a neighbour)
FOUND_DEG = 0.5


@pytest.mark.parametrize("span_deg, tilt_deg, curv, n_min", [
    (20.0, 10.0, 0.0, 2),   # narrow small-circle arc: a second (valley) minimum fits almost as well
    (60.0, 0.0, 0.0, 2),    # great circle: the mirror in the arc's plane fits exactly as well
    (180.0, 30.0, 0.5, 1),  # wide, bent sweep: the axis is determined, one minimum
])
def test_axis_minima_contain_truth(span_deg, tilt_deg, curv, n_min):
    rng = np.random.default_rng(5)
    s_true = _unit([0.4, -0.3, 0.8])
    A = _arc(400, span_deg, tilt_deg, curv)
    c = A @ s_true + COS_NOISE * rng.standard_normal(400)
    mins = init._axis_minima(A, c)
    assert len(mins) == n_min if n_min == 1 else len(mins) >= n_min, [r for _, r in mins]
    angs = [_ang_deg(s, s_true) for s, _ in mins]
    assert min(angs) < FOUND_DEG, angs
    if n_min == 1:
        assert angs[0] < FOUND_DEG
    if tilt_deg == 0.0:  # the exact mirror must be offered too
        mirror = s_true * np.array([1.0, 1.0, -1.0])
        assert min(_ang_deg(s, mirror) for s, _ in mins) < FOUND_DEG
    # best first, unit vectors, reported rms is the direct rms, distinct minima (> 1 deg apart)
    rms = [r for _, r in mins]
    assert rms == sorted(rms)
    for s, r in mins:
        assert abs(np.linalg.norm(s) - 1.0) < 1e-12
        assert r == pytest.approx(float(np.sqrt(np.mean((A @ s - c) ** 2))), rel=1e-12)
    for i in range(len(mins)):
        for j in range(i):
            assert _ang_deg(mins[i][0], mins[j][0]) > 1.0


# slack for the refinement (Gauss-Newton with step halving, converged: see
# test_axis_minimum_is_a_converged_minimum); a missed basin (the defect this property guards
# against) is off by tens of degrees and a factor in rms
REFINE_RMS_SLACK = 0.01  # measured worst 0.6 % (8-deg arc: the valley floor is flat)
REFINE_DEG = 0.2


@settings(max_examples=25)
@given(az=st.floats(-math.pi, math.pi), el=st.floats(-1.5, 1.5), span=st.floats(8.0, 120.0),
       tilt=st.floats(5.0, 40.0), seed=st.integers(0, 2**16))
def test_axis_minima_best_is_global_property(az, el, span, tilt, seed):
    """At a realistic noise level the best returned minimum fits at least as well as the local
    minimum next to the truth (:func:`_lm_axis_min`: the global minimum is not missed), and that
    minimum is among the returned ones.  Left out: the field within 20 deg of the axis (the cost
    is quartic about its minimum, a flat floor on which "the" minimum is not defined to 0.5 deg,
    and the spin-plane field is too weak for a spin fit; see
    test_axis_refinement_never_worse_than_its_seed), and great-circle arcs (tilt < 5 deg), where an
    axis in the arc's plane is a fold of the two mirror minima (a saddle a local minimiser from the
    truth stalls on; covered by test_axis_minima_contain_truth with the axis off the plane).
    The tolerances carry the slack of the refinement defect (REFINE_RMS_SLACK, REFINE_DEG)."""
    s_true = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    A = _arc(400, span, tilt)
    assume(float(np.max(np.abs(A @ s_true))) < math.cos(math.radians(20.0)))
    c = A @ s_true + COS_NOISE * np.random.default_rng(seed).standard_normal(400)
    mins = init._axis_minima(A, c)
    s_ref, rms_ref = _lm_axis_min(A, c, s_true)
    assert mins[0][1] <= rms_ref * (1 + REFINE_RMS_SLACK)
    assert min(_ang_deg(s, s_ref) for s, _ in mins) < REFINE_DEG


def test_axis_minima_exact_data_on_narrow_arc_find_the_exact_axis():
    """Noise-free direction cosines: the exact axis (rms 0) must be found."""
    s_true = _unit([-0.1822, 0.5356, 0.8246])
    A = _arc(400, 5.0, 10.0)
    c = A @ s_true
    mins = init._axis_minima(A, c)
    assert mins[0][1] < 1e-9  # direction-cosine rms of the exact solution
    assert _ang_deg(mins[0][0], s_true) < 0.01


def test_axis_refinement_never_worse_than_its_seed():
    """Whatever the geometry, refining a grid seed must not make its fit worse: the best returned
    minimum fits at least as well as the best grid direction."""
    s_true = np.array([1.0, 0.0, 0.0])
    A = _arc(400, 8.0, 0.0)
    c = A @ s_true + COS_NOISE * np.random.default_rng(3).standard_normal(400)
    grid = init._fibonacci_sphere(init.AXIS_GRID)
    best_grid_rms = math.sqrt(max(float(init._axis_cost_grid(A, c, grid).min()), 0.0))
    mins = init._axis_minima(A, c, grid)
    assert mins[0][1] <= best_grid_rms * (1 + 1e-9)


def test_axis_minimum_is_a_converged_minimum():
    """A well-conditioned geometry: the best returned axis must be the local minimum next to the
    truth (a converged Levenberg-Marquardt reference), to 0.01 deg."""
    s_true = _unit([-0.7532, 0.6301, -0.1889])
    A = _arc(400, 30.0, 14.0)
    c = A @ s_true + COS_NOISE * np.random.default_rng(7).standard_normal(400)
    s_ref, rms_ref = _lm_axis_min(A, c, s_true)
    assert _ang_deg(s_ref, s_true) < FOUND_DEG  # the reference is the minimum next to the truth
    mins = init._axis_minima(A, c)
    assert mins[0][1] <= rms_ref * (1 + 1e-9)
    assert _ang_deg(mins[0][0], s_ref) < 0.01


def _static_arc_spinner(s_true, seed, n=600, rate_hz=4.0, noise_nT=90.0):
    """A body spinning at 1 rad/s about body z, with body z along ``s_true`` (GCRS), in a field
    of 30,000 nT whose direction sweeps a 5-deg arc at 3 deg elevation (a short pass: a narrow,
    ambiguous sweep); ``noise_nT`` white per axis (90 nT = 3e-3 in direction cosine).  The
    position returned is along the field (only the dip latitude reads it: 90 deg, outside the
    auroral zone; no gravity gradient is modelled)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate_hz
    A = _arc(n, 5.0, 3.0)
    B = 30000.0 * A
    R_t = Rotation.align_vectors([s_true], [[0.0, 0.0, 1.0]])[0] * Rotation.from_rotvec(np.outer(t, [0.0, 0.0, 1.0]))
    z = R_t.inv().apply(B) + noise_nT * rng.standard_normal((n, 3))
    t_ns = np.round(t * 1e9).astype(np.int64) + T0_NS
    return t_ns, z, B, 7000.0 * A, R_t.as_quat()


def test_hypotheses_include_other_axis_minima():
    """On a narrow sweep whose best direction-cosine minimum is ~20 deg from the truth, the other
    minimum is offered as "spin axis minimum k", its axis is that minimum of the spin fit, and the
    truth is among the hypotheses."""
    s_true = _unit([-0.8984, -0.3808, -0.2188])
    t_ns, z, B, r, _ = _static_arc_spinner(s_true, seed=8)
    use = np.ones(t_ns.size, bool)
    sf = init.fit_spin(t_ns, z, B, use, 2, 600.0)
    hyps, msgs = init.hypotheses(t_ns, z, B, r, use, INERTIA, "spinner")
    labels = [h.label for h in hyps]
    extra = [h for h in hyps if h.label.startswith("spin axis minimum")]
    assert extra, labels
    for h in extra:
        k = int(re.match(r"spin axis minimum (\d+)", h.label).group(1))
        s_k, rms_k = sf.minima[k - 1]
        np.testing.assert_allclose(quat_to_dcm(h.q_gcrs_from_body)[:, 2], s_k, atol=1e-9)
        assert rms_k <= init.AXIS_MINIMA_RMS_RATIO * sf.rms
    axes = [quat_to_dcm(h.q_gcrs_from_body)[:, 2] for h in hyps]
    assert min(_ang_deg(a, s_true) for a in axes) < FOUND_DEG
    assert len(set(labels)) == len(labels)
    assert any(f"{len(hyps)} initial hypotheses" in m for m in msgs)


def _spin_fit_of(A, c, s_fit, rms, n_ind):
    return init.SpinFit(rate_rad_s=1.0, axis=2, s_gcrs=s_fit, s_alt_gcrs=-s_fit, rms=rms, rms_alt=1.0,
                        coherent=True, message="", field_moment=A.T @ A / len(c), n_independent=n_ind)


@pytest.mark.parametrize("span_deg, tilt_deg", [(30.0, 14.0), (12.0, 5.0)])
def test_axis_covariance_matches_the_scatter_of_repeated_fits(span_deg, tilt_deg):
    """White direction-cosine errors (n_independent = N): the covariance SpinFit.axis_covariance
    reports is the scatter of the fitted axis over 300 noise draws, along the weak and the strong
    direction (to 15 %: 300 draws give a sigma to ~6 % at 1-sigma), and is perpendicular to the
    axis.  Noise 1e-5 keeps the fit in its linear regime (at 1e-3 the weak direction of the wider
    arc is 1.2 deg and the valley's curvature biases the strong one)."""
    s_true = _unit([-0.7532, 0.6301, -0.1889])
    A = _arc(400, span_deg, tilt_deg)
    rng = np.random.default_rng(11)
    noise = 1e-5
    fits = []
    for _ in range(300):
        c = A @ s_true + noise * rng.standard_normal(400)
        fits.append(init._refine_axis(s_true, A, c)[0])
    d = np.array(fits) - s_true
    cov = _spin_fit_of(A, A @ s_true, s_true, noise, 400.0).axis_covariance()
    np.testing.assert_allclose(cov @ s_true, 0.0, atol=1e-12)
    lam, vec = np.linalg.eigh(cov)
    for i in (1, 2):  # the two non-zero eigenvalues
        emp = math.sqrt(np.mean((d @ vec[:, i]) ** 2))
        assert emp == pytest.approx(math.sqrt(lam[i]), rel=0.15), (i, emp, math.sqrt(lam[i]))


@pytest.mark.parametrize("angle_deg", [20.0, 45.0, 160.0])
def test_triad_covariance_turns_a_tilt_out_of_the_field_plane_into_phase(angle_deg):
    """TRIAD with the spin axis first: tilting the axis by d out of the plane of axis and field
    turns the attitude about the spin axis by d / tan(angle(B, s)) (spherical geometry: the
    field's azimuth about the axis moves by that), tilting it within the plane does not."""
    s = np.array([0.0, 0.0, 1.0])
    a = math.radians(angle_deg)
    b_ref = np.array([math.sin(a), 0.0, math.cos(a)])
    e = np.array([0.0, 0.0, 1.0])
    b_body = b_ref.copy()  # body = GCRS at the hypothesis
    d = 1e-3
    out_of_plane = init.triad_attitude_covariance(e, s, b_body, b_ref, np.zeros(3), 0.0, d**2 * np.diag([0.0, 1.0, 0.0]))
    in_plane = init.triad_attitude_covariance(e, s, b_body, b_ref, np.zeros(3), 0.0, d**2 * np.diag([1.0, 0.0, 0.0]))
    assert math.sqrt(out_of_plane[2, 2]) == pytest.approx(d / abs(math.tan(a)), rel=1e-3)
    assert math.sqrt(in_plane[2, 2]) < 1e-6 * d
    assert math.sqrt(in_plane[1, 1]) == pytest.approx(d, rel=1e-3)  # the tilt itself


def test_narrow_sweep_offers_a_wide_start_with_the_axis_covariance():
    """On the narrow 5-deg sweep the axis is weakly determined along one direction: besides each
    spin-axis hypothesis, a "(wide start)" one with the same state and the TRIAD-propagated axis
    covariance is offered; its largest sigma exceeds WIDE_START_RATIO x the isotropic one."""
    s_true = _unit([-0.8984, -0.3808, -0.2188])
    t_ns, z, B, r, _ = _static_arc_spinner(s_true, seed=8)
    use = np.ones(t_ns.size, bool)
    hyps, _ = init.hypotheses(t_ns, z, B, r, use, INERTIA, "spinner")
    wide = [h for h in hyps if h.label.endswith("(wide start)")]
    assert wide
    by_label = {h.label: h for h in hyps}
    for h in wide:
        base = by_label[h.label[: -len(" (wide start)")]]
        np.testing.assert_array_equal(h.q_gcrs_from_body, base.q_gcrs_from_body)
        assert base.att_cov_extra_rad2 is None
        assert math.sqrt(np.linalg.eigvalsh(h.att_cov_extra_rad2)[-1]) > init.WIDE_START_RATIO * h.att_sigma_rad
        P0 = mekf._hypothesis_P0(h, mekf.choose_layout("spinner", INERTIA, OPTS), INERTIA, h.att_sigma_rad,
                                 h.rate_sigma_rad_s, OPTS)
        np.testing.assert_allclose(P0[0:3, 0:3], h.att_sigma_rad**2 * np.eye(3) + h.att_cov_extra_rad2, rtol=1e-12)


# ============================================================================================
# hypothesis weights
# ============================================================================================
def test_hypothesis_weights_basic_properties():
    w = mekf.hypothesis_weights([3.1, 3.0, 3.4, 5.0], 300.0, 60.0)
    assert w.sum() == pytest.approx(1.0, abs=1e-15)
    assert np.all(w >= 0) and int(np.argmax(w)) == 1
    np.testing.assert_allclose(mekf.hypothesis_weights([2.5] * 4, 300.0, 60.0), 0.25, rtol=0, atol=1e-15)
    # diverged runs (NaN, inf scores) get no weight; the rest still sum to one
    w = mekf.hypothesis_weights([3.0, np.nan, 3.2, np.inf], 300.0, 60.0)
    assert w[1] == 0.0 and w[3] == 0.0 and w.sum() == pytest.approx(1.0, abs=1e-15)
    # all diverged: nothing to prefer
    np.testing.assert_allclose(mekf.hypothesis_weights([np.nan, np.nan], 300.0, 60.0), 0.5)


def test_hypothesis_weights_add_the_prior():
    """Equal scores: the weights are the normalised prior probabilities exp(log_prior)."""
    lp = np.array([0.0, -0.5, -2.0, -np.inf])
    w = mekf.hypothesis_weights([3.0] * 4, 300.0, 60.0, lp)
    np.testing.assert_allclose(w, np.exp(lp) / np.exp(lp).sum(), rtol=1e-12, atol=0)
    # a likelihood difference and a prior difference of the same size cancel
    n_eff = 3.0 * 300.0 / 60.0
    w = mekf.hypothesis_weights([3.0, 3.0 - 2.0 / n_eff], 300.0, 60.0, [0.0, -1.0])
    assert w[0] == pytest.approx(w[1], rel=1e-12)


@pytest.mark.parametrize("theta_deg", [20.0, 45.0, 90.0])
def test_pointer_yaw_bank_and_its_prior(theta_deg):
    """A pointer's bank: each boom sign's TRIAD state turned about the boom to 8 yaws, the boom's
    direction kept, and the yaw prior ``-psi^2 / (2 sigma^2)`` with ``sigma = atan(tan(10 deg) /
    sin(theta))`` for a field ``theta`` from the vertical (20 deg -> 27.3 deg, 90 deg -> 10 deg)."""
    n = 50
    t_ns = np.arange(n, dtype=np.int64) * 1_000_000_000
    ang = 1.1e-3 * np.arange(n)
    r = 7000.0 * np.stack([np.cos(ang), np.sin(ang), np.zeros(n)], axis=1)  # km, GCRS, circular
    th = math.radians(theta_deg)
    up = np.array([1.0, 0.0, 0.0])
    b_ref = 40000.0 * (math.cos(th) * up + math.sin(th) * np.array([0.0, 0.0, 1.0]))  # nT, at t0
    b_ref = np.broadcast_to(b_ref, (n, 3)).copy()
    b_body = np.broadcast_to([0.0, 40000.0 * math.sin(th), 40000.0 * math.cos(th)], (n, 3)).copy()  # boom = z
    inr = np.array([181.0, 182.0, 1.3])
    hyps, msgs = init.hypotheses(t_ns, b_body, b_ref, r, np.ones(n, bool), inr, "gravity_gradient",
                                 pointer_yaws=8, pointer_tilt_sigma_deg=10.0)
    assert len(hyps) == 16 and any("pointer yaw bank" in m for m in msgs)
    sig = math.atan(math.tan(math.radians(10.0)) / math.sin(th))
    for sign, group in ((1.0, hyps[:8]), (-1.0, hyps[8:])):
        for j, h in enumerate(group):
            boom_gcrs = Rotation.from_quat(h.q_gcrs_from_body).apply([0.0, 0.0, 1.0])
            np.testing.assert_allclose(boom_gcrs, sign * up, atol=1e-12)  # the boom stays on +-zenith
            psi = math.remainder(2 * math.pi * j / 8, 2 * math.pi)
            assert h.log_prior == pytest.approx(-0.5 * (psi / sig) ** 2, rel=1e-12, abs=1e-15)
        # neighbours 45 deg apart about the boom
        d = quat_to_rotvec(quat_multiply(quat_conj(group[0].q_gcrs_from_body), group[1].q_gcrs_from_body))
        assert math.degrees(np.linalg.norm(d)) == pytest.approx(45.0, abs=1e-9)
    single, _ = init.hypotheses(t_ns, b_body, b_ref, r, np.ones(n, bool), inr, "gravity_gradient")
    assert [h.label for h in single] == ["boom up", "boom down"] and all(h.log_prior == 0.0 for h in single)
    np.testing.assert_allclose(single[0].q_gcrs_from_body, hyps[0].q_gcrs_from_body, atol=1e-15)


@pytest.mark.parametrize("span_s, corr_s", [(300.0, 60.0), (300.0, 7.5), (20.0, 60.0)])
def test_hypothesis_weight_ratio_is_tempered_likelihood(span_s, corr_s):
    """``w_i / w_j = exp(-0.5 (s_i - s_j) n_eff)`` with ``n_eff = 3 max(1, span / corr)``
    (three axes, one independent innovation per correlation time)."""
    n_eff = 3.0 * max(1.0, span_s / corr_s)
    scores = np.array([3.0, 3.05, 3.3])
    w = mekf.hypothesis_weights(scores, span_s, corr_s)
    for i in (1, 2):
        d = scores[i] - scores[0]
        assert w[i] / w[0] == pytest.approx(math.exp(-0.5 * d * n_eff), rel=1e-12)


def test_longer_correlation_time_tempers_towards_uniform():
    scores = [3.0, 3.02, 3.1]
    corr = [1.0, 10.0, 60.0, 300.0, 1000.0]
    wmax = [mekf.hypothesis_weights(scores, 300.0, c).max() for c in corr]
    # strictly less confident while corr < span; n_eff = 3 (its floor) from corr >= span on
    assert all(a > b for a, b in zip(wmax[:3], wmax[1:4])), wmax
    assert wmax[3] == pytest.approx(wmax[4], rel=1e-15)
    assert wmax[-1] < 0.5  # a 0.02-0.1 difference per innovation is no certainty at n_eff = 3


# ============================================================================================
# auroral zone and quiet start
# ============================================================================================
def test_auroral_weight_taper_on_geomagnetic_latitude():
    """Zone (60, 80) deg with 5-deg linear tapers centred on its edges; |latitude| (both
    hemispheres); given ``mag_lat_deg`` the field and position are not used (NaN here)."""
    lat = np.array([0.0, 57.5, 58.75, 60.0, 61.25, 62.5, 70.0, 77.5, 80.0, 82.5, 89.0, -60.0, -70.0])
    expect = np.array([0.0, 0.0, 0.25, 0.5, 0.75, 1.0, 1.0, 1.0, 0.5, 0.0, 0.0, 0.5, 1.0])
    nan3 = np.full((lat.size, 3), np.nan)
    w = mekf.auroral_weight(nan3, nan3, mekf.EstimatorOptions(), mag_lat_deg=lat)
    np.testing.assert_allclose(w, expect, rtol=0, atol=1e-12)


def _lat_track(n, k_cross, lat0=70.0, lat1=40.0):
    """``n`` latitudes: ``lat0`` before sample ``k_cross``, ``lat1`` from it on."""
    return np.where(np.arange(n) < k_cross, lat0, lat1)


def test_quiet_start_index_is_first_usable_sample_outside_the_zone():
    n = 1000
    t_ns = T0_NS + np.arange(n, dtype=np.int64) * 1_000_000_000  # 1 Hz, 999 s
    dummy = np.zeros((n, 3))
    use = np.ones(n, bool)
    opts = mekf.EstimatorOptions()
    # latitude falling 70 -> 40 deg, 0.1 deg per sample: 60 deg exactly at sample 100
    lat = 70.0 - 0.1 * np.arange(n)
    lat[100] = 60.0  # pin it (no rounding): the weight there is exactly 0.5, still "in the zone"
    assert mekf.auroral_weight(dummy, dummy, opts, lat)[100] == 0.5
    assert mekf.quiet_start_index(t_ns, dummy, dummy, use, opts, lat) == 101
    # the first sample outside is unusable: the next usable one
    u2 = use.copy()
    u2[101:105] = False
    assert mekf.quiet_start_index(t_ns, dummy, dummy, u2, opts, lat) == 105
    # a step 70 -> 40 at k = 300
    assert mekf.quiet_start_index(t_ns, dummy, dummy, use, opts, _lat_track(n, 300)) == 300
    # the pass starts outside the zone (below it, or in the polar cap above it): no quiet start
    assert mekf.quiet_start_index(t_ns, dummy, dummy, use, opts, np.full(n, 40.0)) == 0
    assert mekf.quiet_start_index(t_ns, dummy, dummy, use, opts, np.full(n, 85.0)) == 0
    # never leaves the zone
    assert mekf.quiet_start_index(t_ns, dummy, dummy, use, opts, np.full(n, 70.0)) == 0


def test_quiet_start_needs_enough_data_after_the_zone():
    """At least ``min(init_window_s, 0.25 * duration)`` must remain after the start index."""
    n = 1001
    t_ns = T0_NS + np.arange(n, dtype=np.int64) * 1_000_000_000  # 1000 s
    dummy = np.zeros((n, 3))
    use = np.ones(n, bool)
    opts = mekf.EstimatorOptions(init_window_s=600.0)  # limit min(600, 250) = 250 s
    assert mekf.quiet_start_index(t_ns, dummy, dummy, use, opts, _lat_track(n, 750)) == 750  # 250 s left
    assert mekf.quiet_start_index(t_ns, dummy, dummy, use, opts, _lat_track(n, 751)) == 0    # 249 s left
    short = mekf.EstimatorOptions(init_window_s=100.0)  # limit min(100, 250) = 100 s
    assert mekf.quiet_start_index(t_ns, dummy, dummy, use, short, _lat_track(n, 900)) == 900
    assert mekf.quiet_start_index(t_ns, dummy, dummy, use, short, _lat_track(n, 901)) == 0


def test_quiet_start_from_dip_latitude_without_mag_lat():
    """Without ``mag_lat_deg`` the zone comes from the model field's dip; for an axial dipole the
    dip latitude is the geocentric latitude, so the start is where the orbit crosses 60 deg."""
    n = 600
    t_ns = T0_NS + np.arange(n, dtype=np.int64) * 1_000_000_000
    lat = np.radians(75.0 - 0.05 * np.arange(n))  # 75 -> 45 deg, 60 deg at sample 300
    r = 7000.0 * np.stack([np.cos(lat), np.zeros(n), np.sin(lat)], 1)
    u = r / 7000.0
    m = np.array([0.0, 0.0, -1.0])
    b = 30000.0 * (6371.2 / 7000.0) ** 3 * (3 * (u @ m)[:, None] * u - m)
    k = mekf.quiet_start_index(t_ns, b, r, np.ones(n, bool), mekf.EstimatorOptions(init_window_s=100.0))
    assert k in (300, 301)  # 60.000 deg at sample 300 up to rounding of the dip angle


# ============================================================================================
# time-reversed segment: a pass that starts in the auroral zone
# ============================================================================================
N_PASS, RATE_HZ = 600, 3.0  # 200 s at 3 Hz: 18 samples per spin, ~33 spins
K_ZONE = int(0.3 * N_PASS)  # the first 30 % at 70 deg magnetic latitude, then 40 deg
# attitude tolerance: the clean 200-s pass gives 0.016 deg RMS (3 axes); a broken time reversal
# (rates not negated, wrong start state) loses the spin phase within seconds at 60 deg/s
ATT_TOL_DEG = 0.5


@pytest.fixture(scope="module")
def spin_pass():
    return synthetic_pass(N_PASS, RATE_HZ, seed=0)


@pytest.fixture(scope="module")
def zone_and_quiet(spin_pass):
    t_ns, z, b, r, q, w = spin_pass
    zone = mekf.estimate(t_ns, z, b, r, None, None, INERTIA, "spinner", NOISE_NT, options=OPTS,
                         mag_lat_deg=_lat_track(N_PASS, K_ZONE))
    quiet = mekf.estimate(t_ns, z, b, r, None, None, INERTIA, "spinner", NOISE_NT, options=OPTS,
                          mag_lat_deg=np.full(N_PASS, 40.0))
    return zone, quiet


def test_quiet_start_reported_and_only_when_starting_in_the_zone(zone_and_quiet):
    zone, quiet = zone_and_quiet
    assert any("pass starts in the auroral zone: the filter starts where it leaves it" in m for m in zone.log)
    assert any(f"t0+{K_ZONE / RATE_HZ:.0f} s" in m for m in zone.log)
    assert not any("auroral zone" in m for m in quiet.log)


def test_time_reversed_pass_is_as_accurate_as_a_forward_one(spin_pass, zone_and_quiet):
    t_ns, z, b, r, q, w = spin_pass
    zone, quiet = zone_and_quiet
    ez, eq = _att_err_deg(zone.q_gcrs_from_body, q), _att_err_deg(quiet.q_gcrs_from_body, q)
    rms = lambda e: float(np.sqrt(np.mean(np.sum(e**2, axis=1))))  # noqa: E731
    back = slice(0, K_ZONE)
    assert rms(ez) < ATT_TOL_DEG and rms(ez[back]) < ATT_TOL_DEG
    assert rms(ez) <= 2.0 * rms(eq), (rms(ez), rms(eq))
    assert rms(ez[back]) <= 2.0 * rms(eq[back]), (rms(ez[back]), rms(eq[back]))
    # honest covariance through the reversed part too: error within 3 sigma per axis, >= 95 %
    assert np.all(np.mean(np.abs(ez) < 3 * zone.sigma_body_deg, axis=0) >= 0.95)


def test_time_reversed_pass_products_are_time_ordered_with_forward_rates(spin_pass, zone_and_quiet):
    t_ns, z, b, r, q, w = spin_pass
    zone, _ = zone_and_quiet
    np.testing.assert_array_equal(zone.t_ns, t_ns)
    for name in ("q_gcrs_from_body", "w_body_rad_s", "sigma_body_deg", "q_filt", "w_filt", "residual_body_nT"):
        assert getattr(zone, name).shape[0] == N_PASS, name
    np.testing.assert_array_equal(zone.forward.t_ns, t_ns)
    assert zone.forward.P_filt.shape[0] == N_PASS and zone.smoothed.P.shape[0] == N_PASS
    # the backward part's rates are reported in forward time: +1.047 rad/s about body z
    # (2e-4 rad/s: the smoothed-rate accuracy the forward-only tests ask for, tests/test_mekf.py)
    np.testing.assert_allclose(zone.w_body_rad_s, np.tile(w, (N_PASS, 1)), atol=2e-4)
    assert np.all(zone.w_filt[:, 2] > 0)
    # attitude continuous across the join: consecutive samples one spin step apart
    step = np.degrees(np.linalg.norm(quat_to_rotvec(quat_multiply(quat_conj(zone.q_gcrs_from_body[:-1]),
                                                                  zone.q_gcrs_from_body[1:])), axis=1))
    np.testing.assert_allclose(step, math.degrees(SPIN_RAD_S / RATE_HZ), atol=0.05)  # deg per sample
    assert np.all(np.isfinite(zone.sigma_body_deg)) and np.all(zone.sigma_body_deg > 0)
    # the joined P is a covariance everywhere (the sign flips of T keep it positive definite), on the
    # components it has any variance for: the inertia's rate has exactly none (no eclipse transition)
    P = zone.smoothed.P
    known = np.all(np.diagonal(P, axis1=1, axis2=2) == 0.0, axis=0)
    assert np.flatnonzero(known).tolist() == [zone.forward.layout.i_r]
    assert np.all(P[:, known, :] == 0.0)
    assert np.all(np.linalg.eigvalsh(P[:, ~known][:, :, ~known]) > 0)
    assert zone.used.all() and not zone.disturbed.any()  # a clean pass


def _fake_forward(n, lay, seed):
    rng = np.random.default_rng(seed)
    nn = lay.n
    P = rng.normal(size=(n, nn, nn))
    P = P @ np.swapaxes(P, 1, 2)
    vals = dict(t_ns=T0_NS + np.arange(n, dtype=np.int64), layout=lay, inertia_kgm2=INERTIA,
                q_pred=rng.normal(size=(n, 4)), h_pred=rng.normal(size=(n, 3)), par_pred=rng.normal(size=(n, mekf._NPAR)),
                q_filt=rng.normal(size=(n, 4)), h_filt=rng.normal(size=(n, 3)), par_filt=rng.normal(size=(n, mekf._NPAR)),
                P_pred=P, P_filt=P + 1.0, phi=rng.normal(size=(n, nn, nn)), innov_nT=rng.normal(size=(n, 3)),
                s_pred_nT2=rng.uniform(1, 2, (n, 3)), cusum_g=rng.uniform(0, 1, (n, 3)),
                used=rng.random(n) > 0.5, tripped=rng.random(n) > 0.5, gated=rng.random(n) > 0.5,
                forced=rng.random(n) > 0.5)
    return mekf.ForwardPass(**vals)


def test_join_forward_puts_the_shared_sample_once():
    lay = mekf.choose_layout("spinner", INERTIA, OPTS)
    nb, nf = 7, 11  # backward pass: samples ks, ks-1, ..., 0 (ks = 6); forward: ks .. N-1
    fb, ff = _fake_forward(nb, lay, 1), _fake_forward(nf, lay, 2)
    T = np.ones(lay.n)
    T[3:6] = -1.0
    t_all = T0_NS + np.arange(nb - 1 + nf, dtype=np.int64) * 10
    j = mekf._join_forward(fb, ff, T, t_all)
    ks = nb - 1
    N = ks + nf
    np.testing.assert_array_equal(j.t_ns, t_all)
    for f in fields(mekf.ForwardPass):
        a = getattr(j, f.name)
        if not isinstance(a, np.ndarray) or f.name in ("t_ns", "inertia_kgm2"):
            continue
        assert a.shape[0] == N, f.name
        np.testing.assert_array_equal(a[ks:], getattr(ff, f.name), err_msg=f.name)  # forward part as is
        b = getattr(fb, f.name)[1:][::-1]  # backward part: the shared sample dropped, reversed
        if f.name in ("h_pred", "h_filt"):
            b = -b  # momentum changes sign with the direction of time
        elif f.name in ("par_pred", "par_filt"):
            b = b * mekf.PAR_REV  # ... and so does the inertia's rate
        elif f.name in ("P_pred", "P_filt"):
            b = b * np.outer(T, T)[None]
        elif f.name == "phi":
            b = np.zeros_like(b)  # its transitions run the other way: not usable by a forward smoother
        np.testing.assert_array_equal(a[:ks], b, err_msg=f.name)
    # sample ks - 1 of the join is the backward pass's second sample (one step before ks)
    np.testing.assert_array_equal(j.q_filt[ks - 1], fb.q_filt[1])
    np.testing.assert_array_equal(j.h_filt[0], -fb.h_filt[-1])


def test_join_smoothed_puts_the_shared_sample_once():
    lay = mekf.choose_layout("spinner", INERTIA, OPTS)
    rng = np.random.default_rng(3)

    def fake(n):
        P = rng.normal(size=(n, lay.n, lay.n))
        return Smoothed(q_gcrs_from_body=rng.normal(size=(n, 4)), w_body_rad_s=rng.normal(size=(n, 3)),
                        h_body_Nms=rng.normal(size=(n, 3)), par=rng.normal(size=(n, mekf._NPAR)), P=P @ np.swapaxes(P, 1, 2),
                        sigma_body_deg=rng.uniform(0, 1, (n, 3)), spin_inertia_kgm2=rng.normal(size=n),
                        spin_inertia_sigma_kgm2=rng.uniform(0, 1, n), field_error_gcrs_nT=rng.normal(size=(n, 3)),
                        dipole_body_Am2=rng.normal(size=(n, 3)))
    sb, sf = fake(5), fake(8)
    T = np.ones(lay.n)
    T[3:6] = -1.0
    j = mekf._join_smoothed(sb, sf, T)
    for f in fields(Smoothed):
        a, b = getattr(j, f.name), getattr(sb, f.name)[1:][::-1]
        assert a.shape[0] == 4 + 8, f.name
        np.testing.assert_array_equal(a[4:], getattr(sf, f.name), err_msg=f.name)
        if f.name in ("w_body_rad_s", "h_body_Nms"):
            b = -b
        elif f.name == "par":
            b = b * mekf.PAR_REV
            assert mekf.PAR_REV[mekf._PR] == -1.0 and (mekf.PAR_REV[:mekf._PR] == 1.0).all()
        elif f.name == "P":
            b = b * np.outer(T, T)[None]
        np.testing.assert_array_equal(a[:4], b, err_msg=f.name)


# ============================================================================================
# consider covariance of calibration offsets, mixture covariance of hypotheses
# ============================================================================================
BIAS_SIGMA_NT = 50.0  # a poorly determined offset along the spin axis (body z)
BIAS_COV = np.diag([0.0, 0.0, BIAS_SIGMA_NT**2])


@pytest.fixture(scope="module")
def considered(spin_pass):
    t_ns, z, b, r, q, w = spin_pass
    base = mekf.estimate(t_ns, z, b, r, None, None, INERTIA, "spinner", NOISE_NT, options=OPTS)
    cons = mekf.estimate(t_ns, z, b, r, None, None, INERTIA, "spinner", NOISE_NT, options=OPTS,
                         field_bias_cov_body_nT2=BIAS_COV)
    return base, cons


def test_consider_covariance_grows_sigma_not_attitude(considered):
    base, cons = considered
    np.testing.assert_array_equal(cons.q_gcrs_from_body, base.q_gcrs_from_body)
    np.testing.assert_array_equal(cons.w_body_rad_s, base.w_body_rad_s)
    assert np.all(cons.sigma_body_deg >= base.sigma_body_deg - 1e-12)
    assert np.any(cons.sigma_body_deg > base.sigma_body_deg + 1e-6)  # deg
    assert any("calibration offset direction" in m and f"1-sigma {BIAS_SIGMA_NT:.1f} nT" in m for m in cons.log)
    assert not any("calibration offset direction" in m for m in base.log)


def test_consider_covariance_matches_independent_offset_runs(spin_pass, considered):
    """The added variance is the squared half-difference of the attitude estimated with the
    field shifted by +-1 sigma of the offset: checked against two independent ``estimate`` runs
    on shifted data (detector off, as the consider runs are).  Those runs re-initialise from the
    shifted data, so agreement is to the initialisation's influence (measured 0.92-1.01 per
    sample and axis, 0.987 on the total), not to rounding: 15 % on the pass total (a missing or
    doubled 1/2 of the central difference is a factor 4)."""
    t_ns, z, b, r, q, w = spin_pass
    base, cons = considered
    nod = DetectorOptions(enabled=False)
    dz = np.array([0.0, 0.0, BIAS_SIGMA_NT])
    ep = mekf.estimate(t_ns, z + dz, b, r, None, None, INERTIA, "spinner", NOISE_NT, options=OPTS, detector=nod)
    en = mekf.estimate(t_ns, z - dz, b, r, None, None, INERTIA, "spinner", NOISE_NT, options=OPTS, detector=nod)
    d = 0.5 * quat_to_rotvec(quat_multiply(quat_conj(en.q_gcrs_from_body), ep.q_gcrs_from_body))  # rad
    added = np.radians(cons.sigma_body_deg) ** 2 - np.radians(base.sigma_body_deg) ** 2
    assert float(added.sum()) == pytest.approx(float((d**2).sum()), rel=0.15)
    # the offset really moves the attitude here (measured 0.044 deg RMS for 50 nT on a
    # 22,000-29,000 nT field), so the comparison above is not of two zeros
    assert math.degrees(float(np.sqrt(np.mean(np.sum(d * d, 1))))) > 0.01


def test_consider_covariance_ignores_offsets_below_the_floor(spin_pass, considered):
    t_ns, z, b, r, q, w = spin_pass
    base, _ = considered
    tiny = np.eye(3) * (0.5 * OPTS.consider_bias_min_nT) ** 2  # every direction below the floor
    est = mekf.estimate(t_ns, z, b, r, None, None, INERTIA, "spinner", NOISE_NT, options=OPTS,
                        field_bias_cov_body_nT2=tiny)
    np.testing.assert_array_equal(est.sigma_body_deg, base.sigma_body_deg)
    assert not any("calibration offset direction" in m for m in est.log)


def test_mixture_covariance_is_the_weighted_spread_of_alternatives():
    """Narrow sweep (see test_hypotheses_include_other_axis_minima): two axis minima 20 deg apart
    fit the data about equally (weights ~0.5 each, over the init window and over the whole pass).  The reported covariance adds the weighted
    second moment of the alternative's attitude about the chosen one -- checked against the
    weights and RMS spreads the log reports -- the attitude itself is the chosen hypothesis', and
    the true error stays within 3 sigma."""
    s_true = _unit([-0.8984, -0.3808, -0.2188])
    t_ns, z, B, r, q_true = _static_arc_spinner(s_true, seed=8)
    noise = 90.0
    mix = mekf.estimate(t_ns, z, B, r, None, None, INERTIA, "spinner", noise, options=OPTS)
    bare = mekf.estimate(t_ns, z, B, r, None, None, INERTIA, "spinner", noise,
                         options=mekf.EstimatorOptions(gravity_gradient=False, hypothesis_min_weight=1.1))
    amb = [re.search(r"\(weight ([\d.]+) over the whole pass\) ends ([\d.]+) deg RMS", m)
           for m in mix.log if "ambiguous" in m]
    assert amb and all(amb)
    assert not any("ambiguous" in m for m in bare.log)
    # the hypothesis that fits the whole pass best is kept (here the same as the window's choice)
    assert not any("kept instead" in m for m in mix.log)
    np.testing.assert_array_equal(mix.q_gcrs_from_body, bare.q_gcrs_from_body)
    assert np.all(mix.sigma_body_deg >= bare.sigma_body_deg - 1e-12)
    # mean over the pass of trace(extra) [deg^2] = sum_k W_k D_k^2 (log rounding: W to 0.01 of
    # ~0.5, D to 0.1 of ~50 deg: ~1 %)
    added = float(np.mean(np.sum(mix.sigma_body_deg**2 - bare.sigma_body_deg**2, axis=1)))
    expect = sum(float(m.group(1)) * float(m.group(2)) ** 2 for m in amb)
    assert added == pytest.approx(expect, rel=0.03)
    e = _att_err_deg(mix.q_gcrs_from_body, q_true)
    assert np.all(np.mean(np.abs(e) < 3 * mix.sigma_body_deg, axis=0) >= 0.95)


def test_undetected_current_consider_grows_sigma_in_the_zone_only(spin_pass):
    """``auroral_consider_nT``: a 300 nT perturbation perpendicular to B inside the auroral zone
    propagated into the covariance: the attitude is unchanged and the sigma never shrinks, and it
    grows inside the zone."""
    t_ns, z, b, r, q, w = spin_pass
    lat = np.where(np.arange(N_PASS) < N_PASS // 2, 40.0, 70.0)  # the second half in the zone
    base = mekf.estimate(t_ns, z, b, r, None, None, INERTIA, "spinner", NOISE_NT,
                         options=replace(OPTS, auroral_consider_nT=0.0), mag_lat_deg=lat)  # off
    cons = mekf.estimate(t_ns, z, b, r, None, None, INERTIA, "spinner", NOISE_NT,
                         options=replace(OPTS, auroral_consider_nT=300.0), mag_lat_deg=lat)
    np.testing.assert_array_equal(cons.q_gcrs_from_body, base.q_gcrs_from_body)
    assert np.all(cons.sigma_body_deg >= base.sigma_body_deg - 1e-12)
    zone = np.arange(N_PASS) >= N_PASS // 2
    assert np.max(cons.sigma_body_deg[zone] - base.sigma_body_deg[zone]) > 1e-3  # deg
    assert any("undetected field-aligned currents" in m for m in cons.log)


def test_deferred_covariance_terms_equal_immediate_ones(spin_pass):
    """``covariance_terms=False`` then ``with_covariance_terms()`` gives what the default gives."""
    t_ns, z, b, r, q, w = spin_pass
    kw = dict(options=OPTS, field_bias_cov_body_nT2=BIAS_COV)
    now = mekf.estimate(t_ns, z, b, r, None, None, INERTIA, "spinner", NOISE_NT, **kw)
    later = mekf.estimate(t_ns, z, b, r, None, None, INERTIA, "spinner", NOISE_NT, covariance_terms=False, **kw)
    assert np.all(later.sigma_body_deg <= now.sigma_body_deg + 1e-12)
    done = later.with_covariance_terms()
    np.testing.assert_allclose(done.sigma_body_deg, now.sigma_body_deg, rtol=0, atol=1e-12)
    np.testing.assert_allclose(done.attitude_cov_rad2, now.attitude_cov_rad2, rtol=0, atol=1e-18)
    assert done.with_covariance_terms() is done


def _scored_pass(innov_nT, s_pred_nT2, used):
    """The fields of a ForwardPass the whole-pass weighing reads."""
    from types import SimpleNamespace

    return SimpleNamespace(innov_nT=np.asarray(innov_nT, float), s_pred_nT2=np.asarray(s_pred_nT2, float),
                           used=np.asarray(used, bool))


def test_whole_pass_weights_count_only_gross_misfits_where_every_run_rejected():
    """Two runs (two starts) that fit the quiet samples alike and differ only inside a stretch both
    rejected, by how closely their H1 updates follow a current (200 vs 350 nT innovations), weigh
    about the same; counted in full, one would look ~1000 times likelier.  A run off by degrees
    there (5000 nT) still loses; and where only one run rejects the field and its innovations are
    large (it lost the lock), those samples count against it in full."""
    n = 2000
    rng = np.random.default_rng(7)
    S = np.full((n, 3), 100.0)  # nT^2
    cur = slice(800, 1200)
    S[cur] = 20000.0  # the predicted variance grows while the field is not used
    quiet = rng.normal(0.0, 10.0, (n, 3))  # the same innovations of both runs outside the current
    a, b, c = quiet.copy(), quiet.copy(), quiet.copy()
    a[cur] = rng.normal(0.0, 200.0, (400, 3))
    b[cur] = rng.normal(0.0, 350.0, (400, 3))
    c[cur] = rng.normal(0.0, 5000.0, (400, 3))
    used = np.ones(n, bool)
    used[cur] = False  # every run flagged the current
    usable = np.ones(n, bool)
    span_s, corr_s = 1800.0, 300.0
    pa, pb, pc = (_scored_pass(x, S, used) for x in (a, b, c))
    np.testing.assert_array_equal(mekf.shared_rejections([pa, pb, pc], usable), ~used)
    w = mekf.whole_pass_weights([pa, pb], usable, span_s, corr_s)
    assert abs(w[0] - 0.5) < 0.05, w
    # the same scores compare a restart with the first estimate (recon.pipeline.restart_after_divergence)
    s_a, s_b = mekf.whole_pass_scores([pa, pb])
    assert abs(s_a - s_b) < 0.05 < 0.5 < abs(mekf._robust_score(pa, usable) - mekf._robust_score(pb, usable))
    # counted in full (the weighing before 2026-12-24): the run that followed the current more
    # closely wins by orders of magnitude
    w_all = mekf.hypothesis_weights([mekf._robust_score(p, usable) for p in (pa, pb)], span_s, corr_s)
    assert w_all[0] / w_all[1] > 300.0
    # degrees off inside the current: still told apart
    w = mekf.whole_pass_weights([pa, pc], usable, span_s, corr_s)
    assert w[0] > 0.999
    # run b lost the lock after the current: it rejects what run a uses, with innovations of 300 nT
    b2 = b.copy()
    b2[1200:1600] = 300.0
    used_b = used.copy()
    used_b[1200:1600] = False
    w = mekf.whole_pass_weights([pa, _scored_pass(b2, S, used_b)], usable, span_s, corr_s)
    assert w[0] > 0.999
    # nothing rejected anywhere: every sample counts as before
    all_used = np.ones(n, bool)
    w = mekf.whole_pass_weights([_scored_pass(a, S, all_used), _scored_pass(b, S, all_used)], usable,
                                span_s, corr_s)
    np.testing.assert_allclose(w, w_all, rtol=1e-12)


def test_field_error_excess_counts_only_what_exceeds_the_prior():
    """``field_error_excess``: mean ``e^2/var`` over usable samples and axes, less 1, floored at 0;
    NaN samples and unusable ones are left out.  Added to a run's ``whole_pass_scores`` before
    ``hypothesis_weights`` it lowers its log-weight by ``0.5 x n_eff x excess`` (``n_eff = 3 span/corr``) when added to
    its whole-pass score, as ``estimate`` does for the mixture's weights."""
    n = 1000
    var = np.full(n, 900.0)  # nT^2: a 30 nT prior sigma
    usable = np.ones(n, bool)
    assert mekf.field_error_excess(np.full((n, 3), 20.0), usable, var) == 0.0  # within the prior
    e = np.full((n, 3), 60.0)  # 2 sigma everywhere: mean e^2/var = 4
    assert mekf.field_error_excess(e, usable, var) == pytest.approx(3.0, abs=1e-12)
    e[:500] = 0.0
    assert mekf.field_error_excess(e, usable, var) == pytest.approx(1.0, abs=1e-12)  # mean 2
    e[:500] = np.nan  # left out: the 60 nT half alone
    assert mekf.field_error_excess(e, usable, var) == pytest.approx(3.0, abs=1e-12)
    assert mekf.field_error_excess(e, usable & (np.arange(n) < 500), var) == 0.0  # no finite usable sample
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a lost run (field error 1e200 nT): inf, without an overflow warning
        assert mekf.field_error_excess(np.full((n, 3), 1e200), usable, var) == np.inf
    assert mekf.hypothesis_weights([1.0 + np.inf, 1.0], 1800.0, 300.0).tolist() == [0.0, 1.0]
    # in the weighing: two runs that fit alike, one with an excess of 1 over 1800 s at 300 s
    S = np.full((n, 3), 100.0)
    innov = np.random.default_rng(3).normal(0.0, 10.0, (n, 3))
    runs = [_scored_pass(innov, S, usable), _scored_pass(innov, S, usable)]
    w = mekf.hypothesis_weights(np.asarray(mekf.whole_pass_scores(runs, usable)) + [0.0, 1.0], 1800.0, 300.0)
    np.testing.assert_allclose(w[1] / w[0], math.exp(-0.5 * 18.0 * 1.0), rtol=1e-9)
