"""The transverse-inertia fit (recon.inertia_fit): quiet segments, and the moments recovered from a
simulated spinner's nutation.

Reference: the simulator's truth (``recon.sim``: Euler's equations with the true moments,
integrated by RK4 at <= 0.05 s, nutation 0.2 deg), an implementation independent of the
estimator's dynamics.  The pass is made clean (no reference-model error, ring current or
currents) and the filter gets the true field as its reference, so what the fit sees is the
moments' effect alone.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from recon.inertia_fit import fit_transverse_inertia, quiet_segments


def test_quiet_segments_split_at_gaps_and_drop_short_stretches():
    t = (np.arange(1000) * 1e9).astype(np.int64)  # 1 Hz
    used = np.ones(1000, bool)
    used[300:320] = False   # a 21 s hole: splits
    used[500:505] = False   # a 6 s hole: does not (max_gap_s 10)
    used[900:] = False
    used[850:860] = False   # leaves 860..899, 40 s: too short
    segs = quiet_segments(t, used, 0, max_gap_s=10.0, min_len_s=120.0)
    assert segs == [(0, 300), (320, 850)]
    assert quiet_segments(t, used, start=400, max_gap_s=10.0, min_len_s=120.0) == [(400, 850)]
    assert quiet_segments(t, np.zeros(1000, bool)) == []


@pytest.fixture(scope="module")
def clean_spinner():
    from recon.sim import simulate
    from recon.sim.scenarios import get

    sc = dataclasses.replace(get("freja"), model_error_sigma_nT=0.0, internal_core_sigma_nT=0.0,
                             internal_crustal_Rn_nT2=0.0, ring_current_nT=(0.0, 0.0), fac_amplitude_scale=0.0)
    sim = simulate(sc, seed=3, duration_s=600.0, rate_hz=4.0)
    return sim


def _fit(sim, inertia, seed=0):
    rng = np.random.default_rng(seed)
    n = sim.t_ns.size
    b_body = sim.b_body_nT + rng.normal(0.0, 1.5, (n, 3))
    return fit_transverse_inertia(
        sim.t_ns, b_body, sim.b_gcrs_nT, sim.r_gcrs_km, sim.eclipse, np.ones(n, bool), inertia,
        q_start=sim.q_gcrs_from_body, w_start_body_rad_s=sim.w_body_rad_s,
        spin_inertia_start_kgm2=np.asarray(sim.inertia_kgm2, float).reshape(n, -1)[:, -1],
        field_error_start_gcrs_nT=np.zeros((n, 3)), noise_nT=1.5)


def _true_moments(sim) -> np.ndarray:
    return np.asarray(sim.inertia_kgm2, float).reshape(sim.t_ns.size, -1)[0]


def test_fit_recovers_the_difference_of_the_transverse_moments(clean_spinner):
    """Mission moments 1.2 kg m^2 over and 1.0 under the truth on the transverse axes (the
    simulator's mission files are 0.65-1.95 % off, 0.8-2.5 kg m^2): the fit moves the difference
    ``I_y - I_x`` (true 13.0 kg m^2; the mission's 10.8) back to the truth within 0.25 kg m^2, along a
    direction that is mostly that difference, with a formal sigma below 0.25 kg m^2.  Measured
    2026-12-25: 12.996 kg m^2, sigma 0.13, direction (-0.67, 0.74, 0), 21 filter runs; thirtieth
    session (bracketing line search, sigma from the second derivative): 12.955, 0.094."""
    true = _true_moments(clean_spinner)
    mission = true + np.array([1.2, -1.0, 0.0])
    fit = _fit(clean_spinner, mission)
    assert fit is not None
    d_true = true[1] - true[0]
    d_fit = fit.inertia_kgm2[1] - fit.inertia_kgm2[0]
    assert abs(d_fit - d_true) <= 0.25, (fit.inertia_kgm2, true)
    assert abs(fit.direction_kgm2 @ np.array([-1.0, 1.0, 0.0]) / np.sqrt(2.0)) > 0.9, fit.direction_kgm2
    assert fit.inertia_kgm2[2] == mission[2]  # the spin-axis moment is the filter's own state
    assert fit.sigma_kgm2 < 0.25 and fit.significance > 3.0 and fit.nll_gain > 0.0, fit


def test_fit_leaves_true_moments_in_place(clean_spinner):
    """Given the true moments, the fitted shift is within 3 formal sigma of zero (and of 0.25 kg m^2):
    measured -0.012 +- 0.13 kg m^2 on 2026-12-25, 0.000 +- 0.094 in the thirtieth session."""
    true = _true_moments(clean_spinner)
    fit = _fit(clean_spinner, true)
    assert fit is not None
    assert abs(fit.shift_kgm2) <= max(3.0 * fit.sigma_kgm2, 0.05) and abs(fit.shift_kgm2) <= 0.25, fit


def test_line_minimum_brackets_far_minima_and_stops_at_the_search_edge():
    """``_line_minimum`` on analytic objectives (grid steps): a quadratic minimum 7.3 steps out is
    bracketed by doubling steps and found within the 0.2-step tolerance; one inside the first
    bracket (-0.4) too; one beyond ``max_steps`` returns the edge; a non-finite value counts as
    uphill.  Each within its evaluation budget."""
    from recon.inertia_fit import _line_minimum

    def counted(fn):
        calls = []

        def f(a):
            calls.append(a)
            return fn(a)
        return f, calls

    for x0 in (7.3, -0.4, -12.6):
        f, calls = counted(lambda a, x0=x0: 3.0 * (a - x0) ** 2 + 0.1 * (a - x0) ** 3 * (abs(a - x0) < 5))
        a = _line_minimum(f, max_steps=30.0, tol_steps=0.2, max_evals=16)
        assert abs(a - x0) <= 0.2, (x0, a, calls)
        assert len(set(calls) - {0.0}) <= 16
    f, _ = counted(lambda a: (a - 50.0) ** 2)
    assert _line_minimum(f, max_steps=30.0, tol_steps=0.2, max_evals=16) == 30.0
    f, _ = counted(lambda a: math.inf if a > 2.5 else (a - 4.0) ** 2)
    assert _line_minimum(f, max_steps=30.0, tol_steps=0.2, max_evals=16) <= 2.5


@pytest.mark.parametrize("factors", [(0.92, 1.08), (1.08, 0.92), (0.90, 1.10)])
def test_fit_recovers_moments_far_off(clean_spinner, factors):
    """Mission moments 8-10 % under and over the truth on the transverse axes (I_y - I_x 32.9, -6.9,
    37.9 kg m^2 against the true 13.0; the simulator's mission files are 0.65-1.95 % off, a CAD
    model's a few percent).  At 10 % off a 3 x 3 grid at the mission's moments finds no convex
    direction (eigenvalues -28 and 0.4 NLL per step^2: the robust NLL saturates); the search along
    the difference first, bracketed well beyond the 1 % grid, brings the grid near the minimum.  The
    difference comes back within 0.3 kg m^2.  Measured 2026-12-25 (thirtieth session): 12.88, 12.87,
    12.80 kg m^2, formal sigma 0.09-0.10, 32-34 filter runs."""
    true = _true_moments(clean_spinner)
    mission = true * np.array([factors[0], factors[1], 1.0])
    fit = _fit(clean_spinner, mission)
    assert fit is not None and fit.significance > 3.0
    d_fit = fit.inertia_kgm2[1] - fit.inertia_kgm2[0]
    assert abs(d_fit - (true[1] - true[0])) <= 0.3, (fit.inertia_kgm2, true)


def test_fit_keeps_the_priors_spin_axis_when_a_transverse_moment_reached_it(clean_spinner):
    """A fit from a lost estimate can carry a transverse moment up to the spin axis' (freja 1800 s
    seed 9, the mission's transverse moments 15 % off: 96.1 / 157.4 / 157.6 kg m^2 after the first
    round); a later round started from moments whose largest is now a transverse one keeps the
    prior's spin axis, so it never moves the spin-axis moment (the filter's own state), and a
    minimum at or beyond it is no fit (a spinner spins about its largest moment).  Before the fix
    the third round took axis 1 as the spin axis and moved axis 2 157.6 -> 141.2."""
    true = _true_moments(clean_spinner)
    start = np.array([true[0], true[2] + 0.5, true[2]])  # axis 1 above the spin axis' moment
    rng = np.random.default_rng(0)
    n = clean_spinner.t_ns.size
    sim = clean_spinner
    fit = fit_transverse_inertia(
        sim.t_ns, sim.b_body_nT + rng.normal(0.0, 1.5, (n, 3)), sim.b_gcrs_nT, sim.r_gcrs_km, sim.eclipse,
        np.ones(n, bool), start, prior_kgm2=true, q_start=sim.q_gcrs_from_body,
        w_start_body_rad_s=sim.w_body_rad_s,
        spin_inertia_start_kgm2=np.asarray(sim.inertia_kgm2, float).reshape(n, -1)[:, -1],
        field_error_start_gcrs_nT=np.zeros((n, 3)), noise_nT=1.5)
    # measured 2026-12-25: 129.8 / 144.1 / 159.68 kg m^2 (true 118 / 131 / 159.68), significance 186
    assert fit is not None
    assert fit.inertia_kgm2[2] == start[2], fit.inertia_kgm2
    assert fit.direction_kgm2[2] == 0.0 and np.all(fit.inertia_kgm2[:2] < start[2]), fit
