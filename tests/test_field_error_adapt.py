"""A reference field far worse than the filter's field-error model: the residual check
(recon.mekf.adapt_field_error_sigma, recon.pipeline.field_error_check) re-estimates the pass with a
field-error sigma its residuals call for, so the uncertainty stays honest."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from recon.mekf import EstimatorOptions, adapt_field_error_sigma, resolve_options


def _residuals(sigma_nT: float, n: int = 2000, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(0.0, sigma_nT, (n, 3))


def test_adaptation_only_beyond_the_margin():
    opts = resolve_options(EstimatorOptions(), "gravity_gradient")  # auto: factor 2, margin 1.5, 30 nT
    quiet = np.ones(2000, bool)
    # 15 nT per axis: 2 x 15 = 30 nT is what the model already has -> no change
    sigma, r = adapt_field_error_sigma(_residuals(15.0), quiet, opts)
    assert sigma is None and abs(r - 15.0) < 0.5
    # 40 nT per axis: 80 nT > 1.5 x 30 nT -> re-estimate with 2 r
    sigma, r = adapt_field_error_sigma(_residuals(40.0), quiet, opts)
    assert abs(r - 40.0) < 1.5 and sigma == pytest.approx(2.0 * r)
    # capped
    sigma, _ = adapt_field_error_sigma(_residuals(400.0), quiet, opts)
    assert sigma == opts.field_error_sigma_max_nT
    # too few quiet samples, or the check off (spinners by default)
    few = np.zeros(2000, bool)
    few[:50] = True
    assert adapt_field_error_sigma(_residuals(40.0), few, opts)[0] is None
    assert adapt_field_error_sigma(_residuals(40.0), quiet, resolve_options(EstimatorOptions(), "spinner"))[0] is None
    # non-finite residuals (unusable samples) do not count
    res = _residuals(40.0)
    res[::2] = np.nan
    assert adapt_field_error_sigma(res, quiet, opts)[1] == pytest.approx(40.0, abs=2.0)


@pytest.mark.slow
def test_large_reference_error_is_covered(tmp_path):
    """orsted seed 3, 2 orbits, with a 60 nT reference-field model error (the scenario has 3 nT).
    Measured 2026-12-21: with the check off 0.81 / 1.08 / 4.05 deg and 61.6 % within 3 sigma; with
    it (residuals 43.5 nT -> 87 nT field-error sigma) 0.39 / 0.43 / 1.57 deg and 100 %."""
    import pyarrow.parquet as pq

    from recon import pipeline
    from recon.sim import simulate, write_simulation
    from recon.sim.scenarios import get
    from recon.validation import attitude_error_body_deg

    sc = dataclasses.replace(get("orsted"), model_error_sigma_nT=60.0)
    d = tmp_path / "orsted"
    write_simulation(simulate(sc, seed=3, duration_s=11900.0), d)
    (d / "mission_off.toml").write_text((d / "mission.toml").read_text() + "\n[estimator]\nfield_error_adapt = 0.0\n")
    truth = pq.read_table(d / "truth.parquet").to_pandas()
    out = {}
    for label, mission in (("on", "mission.toml"), ("off", "mission_off.toml")):
        res = pipeline.run_pass(d / "telemetry.parquet", d / "tle.txt", d / mission, d / f"out_{label}")
        a = pq.read_table(res.attitude_path).to_pandas()
        e = attitude_error_body_deg(a[["qx", "qy", "qz", "qw"]].to_numpy(), truth[["qx", "qy", "qz", "qw"]].to_numpy())
        sig = a[["sigma_x_deg", "sigma_y_deg", "sigma_z_deg"]].to_numpy()
        out[label] = (np.sqrt(np.mean(e**2, 0)), np.mean(np.all(np.abs(e) < 3 * sig, 1)))
    rms_on, within_on = out["on"]
    rms_off, _ = out["off"]
    assert within_on >= 0.95
    assert np.all(rms_on[:2] < 0.6) and rms_on[2] < 2.5  # deg: roll, pitch; yaw
    assert np.linalg.norm(rms_on) < np.linalg.norm(rms_off)


@pytest.mark.slow
def test_reference_time_shift_matches_the_element_set_error(tmp_path):
    """orsted seed 1, 4 orbits, the user's element set ~10 km off along track: the scalar
    calibration's time shift of the reference agrees with the along-track offset between the true
    and the given element sets (both propagated with SGP4 here; truth.json's ``truth_tle``)."""
    import json

    from recon import pipeline
    from recon.io.tle import read_elements
    from recon.orbit import orbit_gcrs
    from recon.sim import simulate, write_simulation
    from recon.sim.scenarios import get

    sc = get("orsted")
    sc = dataclasses.replace(sc, orbit=dataclasses.replace(sc.orbit, tle_along_track_km=10.0, tle_cross_track_km=5.0))
    d = tmp_path / "orsted"
    write_simulation(simulate(sc, seed=1), d)
    mission = d / "mission.toml"
    mission.write_text(mission.read_text() + "\n[calibration]\nreference_time_shift = true\n")
    inp = pipeline.prepare(d / "telemetry.parquet", d / "tle.txt", d / "mission.toml")
    cal = pipeline.calibrate_stage(inp)
    shift = cal.extra["external_field_nT"][pipeline.TIME_SHIFT]
    sigma = cal.extra["external_field_sigma_nT"][pipeline.TIME_SHIFT]
    true_sets = read_elements(json.loads((d / "truth.json").read_text())["truth_tle"])
    t = inp.t_ns[::60]
    given = orbit_gcrs(inp.elements, t)
    true = orbit_gcrs(true_sets, t)
    v = given.v_gcrs_km_s
    # the given track reaches the true position dt later: dt = (r_true - r_given) . v / |v|^2
    dt_true = float(np.mean(np.einsum("ij,ij->i", true.r_gcrs_km - given.r_gcrs_km, v) / np.einsum("ij,ij->i", v, v)))
    assert abs(dt_true) > 0.5  # s: the case is what it claims (~10 km)
    assert sigma < 0.25  # s: kept (time_shift_max_sigma_s); with the reference model's own error in it
    assert abs(shift - dt_true) < 3 * sigma + 0.1, (shift, sigma, dt_true)  # s; 0.1 s for the cross-track part


def _run_with_element_set_10_km_off(tmp_path, scenario: str, seed: int, **sim_kw):
    """Simulate ``scenario`` with the user's element set ~10 km off along track (5 km across) and run
    the pipeline: ``(pass dir, PassResult, calibration.json as a dict)``."""
    import json

    from recon import pipeline
    from recon.sim import simulate, write_simulation
    from recon.sim.scenarios import get

    sc = get(scenario)
    sc = dataclasses.replace(sc, orbit=dataclasses.replace(sc.orbit, tle_along_track_km=10.0, tle_cross_track_km=5.0))
    d = tmp_path / scenario
    write_simulation(simulate(sc, seed=seed, **sim_kw), d)
    res = pipeline.run_pass(d / "telemetry.parquet", d / "tle.txt", d / "mission.toml", d / "out")
    return d, res, json.loads(res.calibration_path.read_text())


def _within_3sigma(d, res) -> float:
    """Fraction of the samples whose true error is within the reported 3 sigma on every axis."""
    import pyarrow.parquet as pq

    from recon.validation import attitude_error_body_deg

    a = pq.read_table(res.attitude_path).to_pandas()
    truth = pq.read_table(d / "truth.parquet").to_pandas()
    e = attitude_error_body_deg(a[["qx", "qy", "qz", "qw"]].to_numpy(), truth[["qx", "qy", "qz", "qw"]].to_numpy())
    sig = a[["sigma_x_deg", "sigma_y_deg", "sigma_z_deg"]].to_numpy()
    return float(np.mean(np.all(np.abs(e) <= 3 * sig, axis=1)))


@pytest.mark.slow
@pytest.mark.parametrize("scenario, duration_s", [("orsted", 11900.0), ("cubesat", 3600.0)])
def test_a_significant_time_shift_is_kept_and_the_attitude_stays_honest(tmp_path, scenario, duration_s):
    """Seed 1, the user's element set ~10 km off along track (truth.json's ``truth_tle``), on
    orsted's 2 orbits and the cubesat's 0.6 orbit: the scalar fit's shift is not determined to
    0.25 s but is many sigma from zero, so it is kept (``time_shift_significance``,
    ``time_shift_min_orbits = 0.5``), it agrees with the along-track offset between the true and the
    given element sets (SGP4 on both), and the attitude is within the reported 3 sigma on every
    axis for >= 95 % of the samples (with the shift left out, 2026-12-25: orsted 75.6 %, the
    cubesat's gyro-aided estimate 26.4 %)."""
    import json

    from recon import pipeline
    from recon.io.tle import read_elements
    from recon.orbit import orbit_gcrs

    d, res, cal = _run_with_element_set_10_km_off(tmp_path, scenario, 1, duration_s=duration_s)
    shift = cal["external_field_nT"][pipeline.TIME_SHIFT]
    sigma = cal["external_field_sigma_nT"][pipeline.TIME_SHIFT]
    inp = pipeline.prepare(d / "telemetry.parquet", d / "tle.txt", d / "mission.toml")
    t = inp.t_ns[::60]
    given, true = orbit_gcrs(inp.elements, t), orbit_gcrs(read_elements(json.loads((d / "truth.json").read_text())["truth_tle"]), t)
    v = given.v_gcrs_km_s
    dt_true = float(np.mean(np.einsum("ij,ij->i", true.r_gcrs_km - given.r_gcrs_km, v) / np.einsum("ij,ij->i", v, v)))
    assert 0.25 < sigma < 0.5 and abs(shift) > 4 * sigma, (shift, sigma)  # s: the case the rule is for
    assert abs(shift - dt_true) < 3 * sigma + 0.1, (shift, sigma, dt_true)  # s; 0.1 s for the cross-track part
    assert _within_3sigma(d, res) >= 0.95


@pytest.mark.slow
def test_a_measured_time_shift_left_out_is_in_the_covariance(tmp_path):
    """freja seed 1, 90 minutes, the user's element set ~10 km off along track: the scalar fit
    measures the shift (+1.8 +- 0.65 s, observable) but not to 4 sigma, so the reference is not
    shifted; the calibration keeps the estimate and its sigma (``time_shift_left_out_s``), and
    with them in the covariance >= 95 % of the samples are within 3 sigma on every axis (80.8 %
    without, 2026-12-25)."""
    from recon import pipeline

    d, res, cal = _run_with_element_set_10_km_off(tmp_path, "freja", 1, duration_s=5400.0, rate_hz=8.0)
    assert pipeline.TIME_SHIFT not in cal["external_field_nT"]
    shift, sigma = cal["time_shift_left_out_s"]
    assert 0.5 < sigma < 1.0 and 2.0 * sigma < shift < 4.0 * sigma, (shift, sigma)  # s: measured, not kept
    assert _within_3sigma(d, res) >= 0.95


@pytest.mark.slow
def test_the_gyro_path_carries_a_measured_time_shift_left_out(tmp_path):
    """cubesat seed 2 (gyro-aided estimator), 1 h, the element set ~10 km off along track: the
    scalar fit measures the shift (-1.2 +- 0.7 s) but not to 4 sigma; the gyro-aided estimate
    adds its effect (consider runs) to the sigmas, and >= 95 % of the samples are within 3 sigma
    on every axis (87.5 % without, 2026-12-25)."""
    d, res, cal = _run_with_element_set_10_km_off(tmp_path, "cubesat", 2)
    shift, sigma = cal["time_shift_left_out_s"]
    assert abs(shift) > sigma, (shift, sigma)  # s: measured, not kept
    assert _within_3sigma(d, res) >= 0.95


def _spinner_inputs(residual_nT: float, mission_extra: dict | None = None):
    """The two fields reference_error_check reads: the mission's [estimator] table and kind, and
    the scalar calibration's residual RMS."""
    from types import SimpleNamespace

    table = dict(mission_extra or {})
    mission = SimpleNamespace(kind="spinner", section=lambda name: table if name == "estimator" else {})
    return SimpleNamespace(mission=mission), SimpleNamespace(residual_rms_after_nT=residual_nT)


def test_reference_error_check_triggers_on_a_large_scalar_residual():
    from recon import pipeline

    # nominal freja passes: 1.6-9.3 nT (32 seeds) -> nothing considered
    assert pipeline.reference_error_check(*_spinner_inputs(9.3)) is None
    # a reference 10x worse (freja 1800 s seed 1: 16.6 nT) -> 3 x 16.6 nT considered
    assert pipeline.reference_error_check(*_spinner_inputs(16.6)) == pytest.approx(49.8)
    assert pipeline.reference_error_check(*_spinner_inputs(500.0)) == 300.0  # capped (field_error_sigma_max_nT)
    assert pipeline.reference_error_check(*_spinner_inputs(float("nan"))) is None  # a file without its residual
    # off, or given in the mission file (then always that)
    assert pipeline.reference_error_check(*_spinner_inputs(50.0, {"reference_consider_factor": 0.0})) is None
    assert pipeline.reference_error_check(*_spinner_inputs(1.0, {"reference_consider_nT": 40.0})) == 40.0
    # a pointer's residual check is the vector one (field_error_adapt): auto off here
    inp, cal = _spinner_inputs(50.0)
    inp.mission.kind = "gravity_gradient"
    assert pipeline.reference_error_check(inp, cal) is None


def test_reference_consider_term_widens_sigma_without_moving_the_estimate():
    from recon import mekf
    from tests.test_mekf import INERTIA, synth_spinner

    d = synth_spinner(duration_s=300.0, rate_hz=4.0, seed=2)
    runs = {}
    for amp in (0.0, 60.0):
        runs[amp] = mekf.estimate(d["t_ns"], d["z"], d["b"], d["r"], d["eclipse"], None, INERTIA, "spinner", 1.5,
                                  options=mekf.EstimatorOptions(reference_consider_nT=amp))
    a, b = runs[0.0], runs[60.0]
    np.testing.assert_array_equal(a.q_gcrs_from_body, b.q_gcrs_from_body)  # a consider term: same estimate
    assert np.all(b.sigma_body_deg >= a.sigma_body_deg - 1e-12)
    # 60 nT against a ~23,500 nT field: ~0.15 deg; its effect on the spin axis must show
    assert np.median(b.sigma_body_deg[:, 0]) > 2.0 * np.median(a.sigma_body_deg[:, 0])  # 3.6x measured
    assert any("reference-field error (60 nT" in m for m in b.log)


@pytest.mark.slow
def test_spinner_with_a_much_worse_reference_stays_honest(tmp_path):
    """freja seed 3, 1800 s at 8 Hz, with a reference-field error 10x the scenario's (core 30 nT,
    crustal power 300 nT^2, coloured 30 nT; 58 nT RMS against IGRF).  Measured 2026-12-23: without
    the reference consider term 0.38 deg and 51.5 % within 3 sigma (spin-axis tilt 0.14 deg against
    a 0.09 deg sigma); with it (scalar residual 21.6 nT -> 65 nT considered) 100 %, the attitude
    unchanged."""
    import pyarrow.parquet as pq

    from recon import pipeline
    from recon.sim import simulate, write_simulation
    from recon.sim.scenarios import get
    from recon.validation import attitude_error_body_deg

    sc = dataclasses.replace(get("freja"), model_error_sigma_nT=30.0, internal_core_sigma_nT=30.0,
                             internal_crustal_Rn_nT2=300.0)
    d = tmp_path / "freja"
    write_simulation(simulate(sc, seed=3, duration_s=1800.0, rate_hz=8.0), d)
    res = pipeline.run_pass(d / "telemetry.parquet", d / "tle.txt", d / "mission.toml", d / "out")
    a = pq.read_table(res.attitude_path).to_pandas()
    truth = pq.read_table(d / "truth.parquet").to_pandas()
    e = attitude_error_body_deg(a[["qx", "qy", "qz", "qw"]].to_numpy(), truth[["qx", "qy", "qz", "qw"]].to_numpy())
    sig = a[["sigma_x_deg", "sigma_y_deg", "sigma_z_deg"]].to_numpy()
    assert res.summary["scalar_calibration_residual_rms_nT"] > 12.0  # the case is what it claims
    assert np.mean(np.all(np.abs(e) <= 3 * sig, 1)) >= 0.95
    assert np.sqrt(np.mean(np.sum(e ** 2, 1))) < 0.6  # deg (0.38 measured)
