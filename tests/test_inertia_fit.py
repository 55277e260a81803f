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
    2026-12-25: 12.996 kg m^2, sigma 0.13, direction (-0.67, 0.74, 0), 21 filter runs."""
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
    measured -0.012 +- 0.13 kg m^2 on 2026-12-25."""
    true = _true_moments(clean_spinner)
    fit = _fit(clean_spinner, true)
    assert fit is not None
    assert abs(fit.shift_kgm2) <= max(3.0 * fit.sigma_kgm2, 0.05) and abs(fit.shift_kgm2) <= 0.25, fit
