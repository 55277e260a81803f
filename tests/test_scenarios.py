"""End-to-end scenario tests: simulate -> ``recon.pipeline.run_pass`` -> score against truth.

These are the targets of recon issue 5 ("Targets" section), measured on the simulator with an
unknown initial attitude, self-calibration, model error, orbit error, disturbances and the
inertia change all present (the scenarios' defaults, ``docs/scenarios.md``; freja sampled at
16 Hz instead of 32 Hz to halve the cost). The truth comes
from the simulator (``truth.parquet`` / ``truth.json``), which shares no code with the
estimator's dynamics or field-error models.

A target the estimator meets today is asserted with its tolerance in physical units. A target it
does not meet yet is still tested, marked ``xfail(strict=False)`` with the value measured on the
date in the reason, so the gap stays visible (``pytest -rxX`` lists it) and the test turns into
an XPASS the day the estimator reaches it. ``docs/validation.md`` has the numbers and commands.

Each scenario is simulated and run once per module (fixtures below); the first test of a scenario
pays ~20-30 s, the others reuse the product. Reproduce one pass by hand with::

    recon simulate freja --out /tmp/f1 --seed 1 --rate-hz 16
    recon run /tmp/f1/telemetry.parquet --tle /tmp/f1/tle.txt --mission /tmp/f1/mission.toml --out /tmp/f1/out
"""

from __future__ import annotations

import json
import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

import pyarrow.parquet as pq

from recon.validation import attitude_error_body_deg, detection_rates, score

pytestmark = pytest.mark.slow

MU_KM3_S2 = 398600.4418          # WGS84 / EGM96 GM, km^3/s^2 (Vallado 2013 table D-1)
MEASURED_ON = "2026-12-21 (ring current in the reference, wide-start spinner hypotheses, pointer inertia state, sheet edges, pointer start, dipole prior 0.7)"  # when the numbers quoted in the xfail reasons were taken


# ----------------------------------------------------------------------------------------------
# one pass per scenario, shared by the tests of this module
# ----------------------------------------------------------------------------------------------
@dataclass
class Scored:
    """A simulated pass, its ``run_pass`` product and the last :class:`recon.mekf.Estimate`."""

    dir: Path
    att: dict            # attitude.parquet columns as numpy arrays
    truth: dict          # truth.parquet columns as numpy arrays
    truth_json: dict
    cal: dict            # calibration.json
    summary: dict
    estimate: object     # the final recon.mekf.Estimate of run_pass (forward filter + smoother)


def _columns(path: Path) -> dict:
    t = pq.read_table(path)
    return {n: t.column(n).to_numpy() for n in t.column_names if not n.startswith("__")}


def _run_scenario(root: Path, scenario: str, seed: int, mission_extra: str = "", mission_inertia_kgm2=None,
                  **kw) -> Scored:
    """Simulate and run the whole pipeline; capture the final Estimate by wrapping the
    estimator entry point that ``recon.pipeline`` calls (run_pass itself is unchanged).
    ``mission_extra``: TOML appended to the simulated mission file; ``mission_inertia_kgm2``: its
    principal moments replaced."""
    import recon.pipeline as pipeline
    from recon.sim import simulate, write_simulation

    d = root / f"{scenario}-{seed}"
    write_simulation(simulate(scenario, seed=seed, **kw), d)
    m = d / "mission.toml"
    if mission_inertia_kgm2 is not None:
        text, n = re.subn(r"principal_inertia_kgm2 = \[[^\]]*\]",
                          "principal_inertia_kgm2 = [%s]" % ", ".join(map(repr, map(float, mission_inertia_kgm2))),
                          m.read_text())
        assert n == 1  # the simulator's own mission file: one such key
        m.write_text(text)
    if mission_extra:
        m.write_text(m.read_text() + "\n" + mission_extra)
    captured = []
    real = pipeline.estimate_stage

    def spy(*a, **k):
        est = real(*a, **k)
        captured.append(est)
        return est

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pipeline, "estimate_stage", spy)
        res = pipeline.run_pass(d / "telemetry.parquet", d / "tle.txt", d / "mission.toml", d / "out")
    return Scored(dir=d, att=_columns(res.attitude_path), truth=_columns(d / "truth.parquet"),
                  truth_json=json.loads((d / "truth.json").read_text()),
                  cal=json.loads(res.calibration_path.read_text()), summary=res.summary, estimate=captured[-1])


FREJA_RATE_HZ = 16.0  # the default pass (1800 s) at Freja's lowest rate instead of 32 Hz: half the cost


@pytest.fixture(scope="module")
def freja(tmp_path_factory) -> Scored:
    """``freja`` seed 1, the default 1800 s pass (an eclipse entry and an auroral-oval crossing,
    docs/scenarios.md) sampled at 16 Hz."""
    return _run_scenario(tmp_path_factory.mktemp("scen"), "freja", 1, rate_hz=FREJA_RATE_HZ)


@pytest.fixture(scope="module")
def orsted(tmp_path_factory) -> Scored:
    """``orsted`` seed 1 at its defaults: 4 orbits (23800 s) at 1 Hz, no prior attitude."""
    return _run_scenario(tmp_path_factory.mktemp("scen"), "orsted", 1)


def _q(cols: dict) -> np.ndarray:
    return np.stack([cols[c] for c in ("qx", "qy", "qz", "qw")], axis=1).astype(float)


def _sigma(cols: dict) -> np.ndarray:
    return np.stack([cols[f"sigma_{a}_deg"] for a in "xyz"], axis=1).astype(float)


def _t_s(cols: dict) -> np.ndarray:
    t = cols["time"].astype("datetime64[ns]").astype(np.int64)
    return (t - t[0]) * 1e-9


def _iso_s(iso: str, cols: dict) -> float:
    """Seconds from the first sample to an ISO UTC time from truth.json."""
    t0 = cols["time"].astype("datetime64[ns]").astype(np.int64)[0]
    return (np.datetime64(iso.rstrip("Z"), "ns").astype(np.int64) - t0) * 1e-9


def _period_s(tj: dict) -> float:
    return 2 * math.pi * math.sqrt(tj["orbit"]["a_km"] ** 3 / MU_KM3_S2)


def _same_grid(s: Scored) -> None:
    # the product has one row per telemetry sample, the truth one row per sample too
    np.testing.assert_array_equal(s.att["time"].astype("datetime64[ns]"), s.truth["time"].astype("datetime64[ns]"))


def _inertia_change_error(s: Scored) -> tuple[float, float]:
    """RMS and max |dJ_est - dJ_true| (kg m^2) after the first eclipse transition, where dJ is the
    change of the spin-axis moment from its mean over the 120 s before the transition. The change,
    not the absolute value, is scored: the absolute moment of a torque-free spinner is not
    observable (the mission file's moments are 0.65-1.95 % off by design)."""
    tr = s.truth_json["eclipse_transitions"]
    assert tr, "scenario has no eclipse transition"
    t = _t_s(s.att)
    t_tr = _iso_s(tr[0]["time"], s.att)
    before = (t >= t_tr - 120.0) & (t < t_tr)
    after = t >= t_tr + 180.0  # two thermal lag constants (2 x 90 s) into the change
    assert before.sum() > 10 and after.sum() > 10, "transition too close to an end of the pass"
    j_est, j_true = s.att["spin_inertia_kgm2"].astype(float), s.truth["spin_inertia_kgm2"].astype(float)
    d = (j_est[after] - np.mean(j_est[before])) - (j_true[after] - np.mean(j_true[before]))
    return float(np.sqrt(np.mean(d ** 2))), float(np.max(np.abs(d)))


def _offset_error_nT(s: Scored) -> np.ndarray:
    """(3,) RMS over the pass of the offset error in sensor-frame nT, ``G_true @ (o_est(T) -
    o_true(T))`` with each side's own temperature model at the true sensor temperature."""
    tj, cal = s.truth_json, s.cal
    T = s.truth["sensor_temp_C"].astype(float)
    o_true = np.asarray(tj["offset_units"]) + np.outer(T - tj["offset_reference_temp_C"],
                                                       tj["offset_temp_units_per_C"])
    tc = cal.get("offset_temp_coeff_units_per_C") or [0.0, 0.0, 0.0]
    tref = cal.get("temp_ref_C") if cal.get("temp_ref_C") is not None else tj["offset_reference_temp_C"]
    o_est = np.asarray(cal["offset_units"]) + np.outer(T - tref, tc)
    e = (o_est - o_true) @ np.asarray(tj["gain_nT_per_unit"]).T
    return np.sqrt(np.mean(e ** 2, axis=0))


def _gain_error_rel(s: Scored) -> np.ndarray:
    """(3,) per sensor axis: max over the row of |G_est - G_true| / G_true[i, i] (dimensionless)."""
    g_t = np.asarray(s.truth_json["gain_nT_per_unit"], float)
    g_e = np.asarray(s.cal["gain_nT_per_unit"], float)
    return np.max(np.abs(g_e - g_t), axis=1) / np.abs(np.diag(g_t))


# ----------------------------------------------------------------------------------------------
# numbers measured on MEASURED_ON (seed 1, default scenario parameters), quoted in xfail reasons
# ----------------------------------------------------------------------------------------------
def _gap(measured: str, target: str):
    return pytest.mark.xfail(strict=False, reason=f"measured {measured} on {MEASURED_ON} vs target {target}")


# ----------------------------------------------------------------------------------------------
# freja: spinner, eclipse entry (inertia change), auroral-oval crossing
# ----------------------------------------------------------------------------------------------
def test_freja_product_is_on_the_truth_grid(freja):
    _same_grid(freja)
    q = _q(freja.att)
    assert np.all(np.isfinite(q))
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)


# measured 0.049 deg on 2026-12-21 (x, y, z 0.009, 0.009, 0.047 deg; 0.057 before the smoother
# conditioned on the tilt only across H1-held stretches); 0.096 deg before the fitted ring current
# entered the reference and the spin-axis fit's covariance entered a second start (0.082 deg with
# the second start alone)
def test_freja_total_error_rms(freja):
    s = score(_q(freja.att), _q(freja.truth))
    assert s["total_rms_deg"] <= 0.08, s


# measured 0.012 deg on 2026-12-21 (0.053 deg on 2026-12-20, 0.045 with the second start alone, 0.040
# with the ring current alone): the ring current (-37.9 +- 13.9 nT fitted, -36.6 nT true) is nearly
# constant over the pass, which the 300 s field-error states cannot hold at the ends of the pass
def test_freja_spin_axis_error_rms(freja):
    s = score(_q(freja.att), _q(freja.truth), spin_axis=2)
    assert s["spin_axis_rms_deg"] <= 0.05, s


# measured 0.050 kg m^2 RMS, max 0.089 kg m^2 (commit 717a41f)
def test_freja_inertia_change_tracked(freja):
    rms, mx = _inertia_change_error(freja)
    assert rms <= 0.3, (rms, mx)


# measured 100 % (mean NEES 2.4 with the product's diagonal sigmas; commit 717a41f)
def test_freja_error_within_3_sigma(freja):
    s = score(_q(freja.att), _q(freja.truth), _sigma(freja.att))
    assert s["within_3sigma"] >= 0.95, s


def test_nominal_passes_pass_the_integrity_test(freja, orsted):
    """The whole-pass integrity test (``summary["integrity"]``) finds the nominal passes consistent: measured 2026-12-25 ratios 0.15 (freja seed 1, 16 Hz) and 0.14
    (orsted seed 1) of the modelled reference error; 108 nominal Monte Carlo passes at most 1.49."""
    for sc in (freja, orsted):
        chk = sc.summary["integrity"]
        assert chk["consistent"] and chk["ratio"] < 1.0 and chk["calm_unused_fraction"] < 0.05, chk
        assert chk["calm_samples"] > 1000, chk


# measured 97.2 % on 2026-12-20 (93.3 % of 6497 samples at 717a41f; 86.9 % at 53ec409)
def test_freja_detection_rate(freja):
    r = detection_rates(freja.att["disturbed"], freja.truth["fac_nT"])
    assert r["n_disturbed"] > 0
    assert r["detected"] >= 0.90, r


# measured 1.4 % on 2026-12-20 (2.3 % on 2026-12-14, before the CUSUM of a spinner was normalised
# by the per-sample scatter)
def test_freja_false_alarms(freja):
    r = detection_rates(freja.att["disturbed"], freja.truth["fac_nT"])
    assert r["false_alarm"] <= 0.02, r


def test_freja_alarm_after_a_crossing_to_the_pass_end_is_found_quiet(tmp_path):
    """freja seed 9, 1800 s at the scenario's 32 Hz: the first run's alarm lasts from the crossing
    (450-1100 s) to the pass end, so its backward test has no quiet data to start from; the re-run
    recovers at 1384 s, and its own alarm is tested backward from there.  Measured 2026-12-24:
    24.7 % of the quiet samples flagged before, 0.4 % after, 99.4 % of the > 50 nT samples
    flagged, the attitude unchanged (0.175 deg).  With the 1800 s inertia walk of the
    twenty-fifth session the inertia still walked after the crossing and the re-run's alarm after
    it (1080-1250 s) was not found quiet (12.9 % of the quiet samples flagged, 0.144 deg), so this
    ran with ``inertia_window_s = 900``; with the walk on the inertia's rate (twenty-sixth
    session, the default) it passes as it is: 0.4 % flagged, 99.4 % detected, 0.174 deg."""
    sc = _run_scenario(tmp_path, "freja", 9, duration_s=1800.0, rate_hz=32.0)
    r = detection_rates(sc.att["disturbed"], sc.truth["fac_nT"])
    assert r["false_alarm"] <= 0.02 and r["detected"] >= 0.95, r


def test_freja_alarm_the_re_run_adds_after_a_crossing_is_found_quiet(tmp_path):
    """freja seed 9, 1800 s at 8 Hz from 2024-12-21T06:00Z: the first run's alarm over the crossing
    (650-1433 s) ends where the current ends and its tail is tested; the re-run, which bridges the
    crossing on the flags, trips again from 1433 s to 1609 s, across an eclipse exit at 1450 s, on
    quiet data.  That alarm is tested backward from the quiet data after it as well: measured
    2026-12-24, 17.3 % of the quiet samples flagged before, 0.7 % after, every > 50 nT sample
    flagged, the attitude unchanged (0.372 deg; the other Monte Carlo passes unchanged)."""
    sc = _run_scenario(tmp_path, "freja", 9, start="2024-12-21T06:00:00Z", duration_s=1800.0, rate_hz=8.0)
    r = detection_rates(sc.att["disturbed"], sc.truth["fac_nT"])
    assert r["false_alarm"] <= 0.02 and r["detected"] >= 0.99, r


def test_freja_spin_axis_offset_the_magnitude_missed_is_found_and_detection_rerun(tmp_path):
    """freja seed 12, 1800 s at 8 Hz from 2024-12-21T06:00Z: the spin axis 4 deg from GCRS -y, the
    field magnitude leaves the spin-axis offset 186 nT off (1.2 of its sigma), and the
    attitude-dependent fit, which takes the estimate's tilt (it absorbed part of that error), finds
    the same offset.  Every quiet sample after the crossing then tripped the test (52 % of the
    quiet samples flagged).  The spin-axis component fitted with a free tilt finds the error to 3 nT
    (`recon.pipeline.with_spin_axis_offset`), and the re-estimate with a calibration that moves the
    field by 118 nT runs its own detection: measured 2026-12-24, 2.1 % flagged, every > 50 nT
    sample flagged, spin axis 0.136 -> 0.040 deg."""
    from recon.validation import score

    sc = _run_scenario(tmp_path, "freja", 12, start="2024-12-21T06:00:00Z", duration_s=1800.0, rate_hz=8.0)
    r = detection_rates(sc.att["disturbed"], sc.truth["fac_nT"])
    assert r["false_alarm"] <= 0.04 and r["detected"] >= 0.99, r
    cal = json.loads((sc.dir / "out" / "calibration.json").read_text())
    assert "attitude-dependent" in cal["kind"]
    # the spin-axis field error of the products' calibration against the truth, mean over the pass
    err_z = float(np.mean(sc.att["b_meas_body_z_nT"] - sc.truth["b_body_z_nT"]))
    assert abs(err_z) < 30.0, err_z
    s = score(np.column_stack([sc.att[k] for k in ("qx", "qy", "qz", "qw")]),
              np.column_stack([sc.truth[k] for k in ("qx", "qy", "qz", "qw")]),
              np.column_stack([sc.att[f"sigma_{a}_deg"] for a in "xyz"]), spin_axis=2)
    assert s["spin_axis_rms_deg"] < 0.08 and s["within_3sigma"] >= 0.99, s


def test_freja_current_plateau_between_distant_sheet_edges_is_reported(tmp_path):
    """freja seed 14, 1800 s at 8 Hz: a 130-156 nT plateau of current (800-950 s) passes the filter's
    own test (absorbed into the attitude and the field-error states, which fit it to 2 nT), between
    sheet edges 165 s apart.  Reported from edge to edge only since the report-only group gap is
    180 s (``[detector] step_report_group_gap_s``; 120 s before): measured 2026-12-24, 54.9 -> 99.5 %
    of the > 50 nT samples flagged, 1.0 % of the quiet ones, the attitude unchanged (0.049 deg)."""
    sc = _run_scenario(tmp_path, "freja", 14, duration_s=1800.0, rate_hz=8.0)
    r = detection_rates(sc.att["disturbed"], sc.truth["fac_nT"])
    assert r["detected"] >= 0.95 and r["false_alarm"] <= 0.02, r


def test_freja_alarm_of_the_second_iteration_after_a_crossing_is_found_quiet(tmp_path):
    """freja seed 8, 1800 s at 8 Hz: the first estimate's test ends with the current (1095 s); its
    second iteration, a re-estimate on those flags from the smoothed start, trips again on the
    quiet data from 1100 to 1157 s.  That alarm is tested backward from the quiet data after it, as
    the first estimate's are: measured 2026-12-24, 5.6 -> 1.1 % of the quiet samples flagged, every
    > 50 nT sample flagged, the attitude unchanged (0.109 deg)."""
    sc = _run_scenario(tmp_path, "freja", 8, duration_s=1800.0, rate_hz=8.0)
    r = detection_rates(sc.att["disturbed"], sc.truth["fac_nT"])
    assert r["false_alarm"] <= 0.02 and r["detected"] >= 0.99, r


def test_freja_transverse_moments_fitted_to_the_nutation(tmp_path):
    """freja seed 3, 1800 s at 8 Hz: the mission file's transverse moments (118.97, 130.12 kg m^2)
    are 0.8 % over and 0.7 % under the simulator's (118, 131).  The model then nutates at the wrong
    rate, and with the field 8-30 deg from the spin axis after the eclipse entry the spin phase
    drifted 0.5-0.65 deg (0.315 deg over the pass; 0.310 on the same pass without currents or
    reference error).  The fit to the nutation (``recon.inertia_fit``) moves the difference of the
    two moments to the truth within 0.3 kg m^2 and the pass is estimated again with them: measured
    2026-12-25, (118.09, 131.10) kg m^2, 0.055 deg (spin axis 0.075 -> 0.031 deg), 100 % within 3
    sigma; with ``transverse_inertia_fit = "off"`` the pass is as before (0.315 deg)."""
    from conftest import score_product

    sc = _run_scenario(tmp_path, "freja", 3, duration_s=1800.0, rate_hz=8.0)
    fit = sc.summary["transverse_inertia_fit"]
    assert fit is not None
    true = sc.truth_json["principal_inertia_sunlit_kgm2"]
    got = fit["fitted_inertia_kgm2"]
    assert abs((got[1] - got[0]) - (true[1] - true[0])) < 0.3, (got, true)
    assert sc.summary["inertia_kgm2"] == got and got[2] == fit["mission_inertia_kgm2"][2]
    rms, within = score_product(sc.dir / "out", sc.dir)
    assert rms < 0.1 and within >= 0.99, (rms, within)


def test_freja_transverse_moments_ten_percent_off(tmp_path):
    """freja seed 3, 1800 s at 8 Hz, the mission file's transverse moments 10 % under and over the
    simulator's (106.2 / 144.1 kg m^2 against 118 / 131: I_y - I_x 37.9 against 13.0).  The model's own
    nutation error then trips the detector on 94 % of the samples: the first estimate is 0.82 deg
    off and, before the thirtieth session, the fit had no quiet stretch to run on.  It now runs on
    the samples outside the auroral zone when the estimate used fewer than half, and searches along
    the difference of the moments beyond its grid: measured 2026-12-25 (thirtieth session) 116.85 /
    129.65 kg m^2 (difference 12.80), 0.058 deg, 100 % within 3 sigma (0.056 deg with the true
    moments)."""
    from conftest import score_product

    sc = _run_scenario(tmp_path, "freja", 3, mission_inertia_kgm2=(106.2, 144.1, 159.7), duration_s=1800.0,
                       rate_hz=8.0)
    fit = sc.summary["transverse_inertia_fit"]
    assert fit is not None and fit["mission_inertia_kgm2"][:2] == [106.2, 144.1]
    true = sc.truth_json["principal_inertia_sunlit_kgm2"]
    got = fit["fitted_inertia_kgm2"]
    assert abs((got[1] - got[0]) - (true[1] - true[0])) < 1.0, (got, true)
    rms, within = score_product(sc.dir / "out", sc.dir)
    assert rms < 0.1 and within >= 0.99, (rms, within)


def test_freja_transverse_moments_twelve_percent_off_first_estimate_lost(tmp_path):
    """freja seed 9, 1800 s at 8 Hz, the mission file's transverse moments 12 % under and over the
    simulator's (103.84 / 146.72 kg m^2 against 118 / 131).  The first estimate is lost: 99.6 % of the
    samples flagged, not converged, 87 deg off (measured 2026-12-25, the thirtieth session, before the
    change that follows; 2.5 % within 3 sigma).  The fit then started its stretches from an estimate
    made without detection, which follows the data, with wider start sigmas: measured (116.43, 128.93)
    kg m^2 (difference 12.50 against 13.0), 0.148 deg, 100 % within 3 sigma (the nominal pass, its
    mission file 0.65-1.95 % off, is 0.15 deg).  Since the thirty-seventh session the integrity test
    finds the first estimate lost (23167 nT outside the auroral zone against 30 nT) and estimates
    the pass again without detection and then with it from that state, and the fit starts from
    that: measured 2026-12-25 (115.65, 128.85) kg m^2 (difference 13.21), 0.150 deg, 100 %."""
    from conftest import score_product

    sc = _run_scenario(tmp_path, "freja", 9, mission_inertia_kgm2=(103.84, 146.72, 157.57), duration_s=1800.0,
                       rate_hz=8.0)
    fit = sc.summary["transverse_inertia_fit"]
    assert fit is not None
    got = fit["fitted_inertia_kgm2"]
    assert abs((got[1] - got[0]) - 13.0) < 1.5, got  # the simulator's 131 - 118 kg m^2
    rms, within = score_product(sc.dir / "out", sc.dir)
    assert rms < 0.25 and within >= 0.99, (rms, within)


def test_freja_lost_estimate_found_by_its_calm_residual_and_estimated_again(tmp_path, caplog):
    """freja seed 9, 1800 s at 8 Hz, the mission file's transverse moments 15 % under and over the
    simulator's (100.3 / 150.65 kg m^2 against 118 / 131) and the alarm-time variance of before the
    thirty-sixth session (``[detector] deweight_rate_hz = 1e9``: no growth with the rate).  The
    first estimate is lost: it flags 99 % of the samples, and outside the auroral zone its smoothed
    residual is thousands of nT RMS per axis against the 30 nT reference-field error the filter
    models.  Before the thirty-seventh session the product was 11.7 deg off and said "converged"
    with sigmas of about 2 deg (45.6 % within 3 sigma).  The integrity test
    (``recon.pipeline.recover_lost_estimate``) estimates the pass again without detection and
    then runs the detection again from that state; from there the transverse moments are fitted
    (115.2 / 128.2 kg m^2): measured 2026-12-25 0.154 deg, 100 % within 3 sigma."""
    from conftest import score_product

    caplog.set_level(logging.INFO, logger="recon")
    sc = _run_scenario(tmp_path, "freja", 9, mission_inertia_kgm2=(100.3, 150.65, 157.57), duration_s=1800.0,
                       rate_hz=8.0, mission_extra="[detector]\ndeweight_rate_hz = 1e9\n")
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("integrity:")]
    assert any("estimating the pass again without detection" in x for x in lines), lines
    assert any(x.startswith("integrity: detection again") and x.endswith("kept") for x in lines), lines
    chk = sc.summary["integrity"]
    assert chk["consistent"] and chk["ratio"] < 2.0, chk
    rms, within = score_product(sc.dir / "out", sc.dir)
    assert rms < 0.25 and within >= 0.99, (rms, within)


def test_inconsistent_estimate_reported_not_determined(freja):
    """The reporting side of the integrity test (``recon.pipeline.integrity_check``) on the freja
    seed-1 pass: its own estimate is consistent (ratio 0.15) and returned as it is; the same
    estimate with every residual 200 times larger is reported not converged, with a divergence
    event over the pass and a 180 deg sigma (covariance pi^2 I) at every sample."""
    import dataclasses

    import recon.pipeline as pipeline

    d = freja.dir
    inp = pipeline.prepare(d / "telemetry.parquet", d / "tle.txt", d / "mission.toml")
    est = freja.estimate.with_covariance_terms()
    same, chk = pipeline.integrity_check(inp, est)
    assert same is est and chk["consistent"] and chk["ratio"] < 0.5, chk
    lost = dataclasses.replace(est, residual_body_nT=est.residual_body_nT * 200.0)
    out, chk = pipeline.integrity_check(inp, lost)
    assert not chk["consistent"] and chk["ratio"] > 20.0, chk
    assert out.converged_ns is None and out.events[-1].kind == "divergence" and "integrity" in out.events[-1].detail
    assert np.all(out.sigma_body_deg == 180.0)
    np.testing.assert_allclose(out.attitude_cov_rad2, np.broadcast_to(np.eye(3) * np.pi ** 2, out.attitude_cov_rad2.shape))
    np.testing.assert_array_equal(out.q_gcrs_from_body, est.q_gcrs_from_body)


def test_recover_lost_estimate_keeps_the_run_that_explains_the_calm_data(freja, monkeypatch):
    """``recon.pipeline.recover_lost_estimate``'s choice, with the re-estimates stood in for by the
    freja seed-1 estimate with its residuals scaled (x200: inconsistent; x1: ratio 0.15): the
    detection re-run when it passes the test; else the estimate without detection when that one
    does; else, when neither does, the smallest calm residual of the three (the first estimate if
    the one without detection fits the calm data worse, and then no detection re-run is made).  A
    consistent first estimate is returned as it is, with no re-estimate."""
    import dataclasses

    import recon.pipeline as pipeline

    d = freja.dir
    inp = pipeline.prepare(d / "telemetry.parquet", d / "tle.txt", d / "mission.toml")
    base = freja.estimate

    def scaled(f):
        return dataclasses.replace(base, residual_body_nT=base.residual_body_nT * f)

    def run(first, free, again):
        calls = []

        def fake(inp_, cal_, *, detect=True, **kw):
            calls.append("again" if detect else "free")
            return again if detect else free

        monkeypatch.setattr(pipeline, "estimate_stage", fake)
        return pipeline.recover_lost_estimate(inp, None, first), calls

    lost, good, worse = scaled(200.0), scaled(1.0), scaled(300.0)
    assert run(good, lost, lost) == (good, [])
    out, calls = run(lost, scaled(150.0), good)  # free inconsistent but better: the re-run is made, and kept
    assert calls == ["free", "again"] and out.residual_body_nT is good.residual_body_nT
    out, _ = run(lost, good, scaled(100.0))
    assert out.residual_body_nT is good.residual_body_nT  # the re-run fails the test: the estimate without detection
    out, calls = run(lost, worse, good)  # without detection fits worse: no re-run, the first kept
    assert calls == ["free"] and out.residual_body_nT is lost.residual_body_nT


def test_freja_current_after_an_eclipse_exit_is_not_followed_by_the_inertia(tmp_path):
    """freja seed 4, 1800 s at 8 Hz from 2024-12-21T12:00Z: 625 s after an eclipse exit a current
    rises 20 -> 215 nT in 20 s.  With the spin-axis inertia itself random-walking after the exit
    (before the twenty-sixth session) the filter let the inertia move 0.14 kg m^2 in those 20 s
    (the truth 0.01), the spin phase followed the current and its innovations stayed at 2 nT:
    measured 2026-12-24, 51 % of the > 50 nT samples flagged.  With the inertia's rate as the
    state that walks (``[estimator] inertia_rate_state``) the inertia moves smoothly, the current
    is inconsistent with the dynamics and is flagged: 99.6 %, 1.1 % of the quiet samples, 0.106
    deg (0.119 before)."""
    from conftest import score_product

    sc = _run_scenario(tmp_path, "freja", 4, start="2024-12-21T12:00:00Z", duration_s=1800.0, rate_hz=8.0)
    r = detection_rates(sc.att["disturbed"], sc.truth["fac_nT"])
    assert r["detected"] >= 0.95 and r["false_alarm"] <= 0.03, r
    assert score_product(sc.dir / "out", sc.dir)[0] < 0.15


def test_freja_long_crossing_the_filter_absorbs_is_reported(tmp_path):
    """freja seed 22, 1800 s at 8 Hz: 240 s of a 140-200 nT current plateau (770-1010 s) passes the
    filter's own test, which absorbs it into the spin phase (0.15 deg, within its sigma).  The
    crossing's sheet edges find it, and it is reported disturbed from edge to edge while the re-run
    keeps using what the test passes (``[detector] step_edges = "report"``, the spinners' default):
    measured 2026-12-24, 100 % of the > 50 nT samples flagged (34 % before), no quiet sample
    flagged, 2661 samples disturbed and used, 0.074 deg; with the H1 updates in the sheet frame
    (``deweight_sheet``, the twenty-fourth session) the filter's own test rejects more of the
    plateau: 563 samples disturbed and used, 0.060 deg."""
    sc = _run_scenario(tmp_path, "freja", 22, duration_s=1800.0, rate_hz=8.0)
    r = detection_rates(sc.att["disturbed"], sc.truth["fac_nT"])
    assert r["detected"] >= 0.90 and r["false_alarm"] <= 0.02, r
    both = sc.att["disturbed"] & sc.att["used"]
    assert both.sum() > 200  # reported, processed as without the flag
    assert not (sc.att["disturbed"] & sc.att["used"] & ~sc.estimate.reported).any()
    assert score(_q(sc.att), _q(sc.truth))["total_rms_deg"] < 0.1


@_gap("0.03, 0.08, 2.54 nT (x, y, z; z = spin axis; z sigma 6.9 nT: not determined by this pass)",
      "<= 2 nT on every axis")
def test_freja_calibration_offsets(freja):
    e = _offset_error_nT(freja)
    assert np.all(e <= 2.0), e


@_gap("0.062 %, 0.063 %, 0.007 % (x, y, z; reported 1-sigma 0.045 % on x, y, 0.037 % before the reference "
      "model's own error entered it on 2026-12-24). The reference's own error sets it: with IGRF at the true "
      "position and the true ring current 0.059 %, with the true field 0.0006 % (docs/validation.md)",
      "<= 0.05 % on every axis")
def test_freja_calibration_gains(freja):
    # truth vs calibration.json: within 0.05 % of the axis scale on every sensor axis
    e = _gain_error_rel(freja)
    assert np.all(e <= 5e-4), e


def _offsets_met_where_determined(s: Scored) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Issue 5's calibration target read as written: "offsets to 2 nT ... on every axis the pass
    geometry determines, honest uncertainty elsewhere".  An axis counts as determined when its
    reported 1-sigma (field equivalent) is at most the 2 nT target; there the error must be within
    2 nT, elsewhere within the reported 3 sigma.  The error is the RMS over the pass's temperatures
    (:func:`_offset_error_nT`), so the sigma is too: the offset's and, with a temperature model,
    its temperature coefficients' times the RMS of ``T - T_ref`` (orsted seed 1 with the
    reference's time shift: 1.0 nT at T_ref, 2.1 nT over the pass from a 0.23 units/degC
    coefficient sigma).  Returns ``(ok (3,), error nT, sigma nT)``."""
    g = np.asarray(s.cal["gain_nT_per_unit"], float)
    col = np.linalg.norm(g, axis=0)
    sig_u = np.asarray(s.cal["offset_sigma_units"], float)
    tc_sig = s.cal.get("offset_temp_coeff_sigma_units_per_C")
    if tc_sig is not None and s.cal.get("temp_ref_C") is not None:
        dT = s.truth["sensor_temp_C"].astype(float) - float(s.cal["temp_ref_C"])
        sig_u = np.sqrt(sig_u**2 + (np.asarray(tc_sig, float) ** 2) * np.mean(dT**2))
    sig = sig_u * col
    err_ref = np.abs(np.asarray(s.cal["offset_units"]) - np.asarray(s.truth_json["offset_units"])) * np.linalg.norm(g, axis=0)
    err = _offset_error_nT(s)
    return np.where(sig <= 2.0, err <= 2.0, err_ref <= 3 * sig), err, sig


# measured 2026-12-20: x, y determined (sigma 0.1 nT), 0.03 / 0.08 nT off; z (spin axis) 6.9 nT
# sigma since the calibration covariance's slow-reference-error floor, 2.5 nT off (1.5 nT sigma before)
def test_freja_calibration_offsets_where_determined(freja):
    ok, err, sig = _offsets_met_where_determined(freja)
    assert np.all(ok), (err, sig)


def test_freja_ring_current_within_3_sigma(freja):
    """The scalar calibration's ring current (``calibration.json`` external_field_nT; it enters the
    reference field) against the simulator's Dst over the pass: within 3 sigma, and determined
    (measured -37.9 +- 13.9 nT vs -36.6 nT true on 2026-12-21)."""
    d = freja.cal["external_field_nT"]["ring_current_nT"]
    sig = freja.cal["external_field_sigma_nT"]["ring_current_nT"]
    assert freja.cal["external_field_observable"]["ring_current_nT"]
    assert abs(d - float(np.mean(freja.truth["dst_nT"]))) <= 3 * sig, (d, sig)
    assert sig < 25.0  # nT, half its 50 nT prior


def test_freja_calibration_offset_sigma_honest(freja):
    """The offset error at the reference temperature lies within the reported 3 sigma
    (measured 0.53, 1.22, 1.47 sigma on x, y, z; commit 717a41f)."""
    err = np.abs(np.asarray(freja.cal["offset_units"]) - np.asarray(freja.truth_json["offset_units"]))
    sig = np.asarray(freja.cal["offset_sigma_units"], float)
    assert np.all(err <= 3 * sig), (err, sig)


# ----------------------------------------------------------------------------------------------
# orsted: gravity-gradient pointer, boom = body z (yaw), body y = orbit normal (pitch)
# ----------------------------------------------------------------------------------------------
def test_orsted_product_is_on_the_truth_grid(orsted):
    _same_grid(orsted)
    assert np.all(np.isfinite(_q(orsted.att)))


def _orsted_axis_rms(s: Scored) -> np.ndarray:
    return np.asarray(score(_q(s.att), _q(s.truth))["axis_rms_deg"])


# measured roll 0.29 deg, pitch 0.26 deg with the pointer's inertia state, the sheet-edge crossings of the
# second pass, the start off the vertical and the 0.7 A m^2 dipole prior (0.56 / 0.68 before them; 20-seed
# Monte Carlo median 0.18 / 0.18 deg, all seeds <= 1 deg)
def test_orsted_roll_pitch_rms(orsted):
    rms = _orsted_axis_rms(orsted)
    assert np.all(rms[:2] <= 1.0), rms


def test_orsted_roll_pitch_within_orsted_requirement(orsted):
    # the Orsted mission requirement (2 deg roll/pitch), twice the recon target: a regression guard
    rms = _orsted_axis_rms(orsted)
    assert np.all(rms[:2] <= 2.0), rms


# measured yaw 1.03 deg with the reference's time shift in the calibration (2.14 deg before it, with the
# 0.7 A m^2 dipole prior). 30-seed Monte Carlo: median 0.80 deg, 27/30 seeds <= 2 deg (seeds 2, 12, 20:
# 2.09-2.72 deg)
def test_orsted_yaw_rms(orsted):
    rms = _orsted_axis_rms(orsted)
    assert rms[2] <= 2.0, rms


def _forward_rms_after_deg(s: Scored, t_after_s: float) -> np.ndarray:
    """(3,) RMS about body x, y, z of the FORWARD filter's error (not the smoothed one) over the
    samples from ``t_after_s`` to the end of the pass."""
    err = attitude_error_body_deg(s.estimate.q_filt, _q(s.truth))
    sel = _t_s(s.att) >= t_after_s
    return np.sqrt(np.mean(err[sel] ** 2, axis=0))


# measured forward RMS from T/4 on (first estimate): roll 0.33, pitch 0.36, yaw 2.48 deg with the pointer's
# inertia state, the sheet-edge crossings, the start off the vertical and the 0.7 A m^2 dipole prior
# (0.61, 0.64, 3.45 before them; 0.55, 0.62, 3.18 at 717a41f)
def test_orsted_forward_filter_converges_within_quarter_orbit(orsted):
    """Converged within a quarter orbit: from T/4 to the end the forward filter's error RMS is
    inside the Orsted requirement (2 deg roll/pitch, 4 deg yaw) - with no prior attitude."""
    rms = _forward_rms_after_deg(orsted, _period_s(orsted.truth_json) / 4)
    assert np.all(rms <= np.array([2.0, 2.0, 4.0])), rms


# measured 740 s (the filter starts at t0+739 s, where the field is 20 deg off the vertical outside the
# auroral zone; 497 s before that start); 20-seed Monte Carlo: 20/20 report, median 746 s, 14/20 within a
# quarter orbit.  Before that start: 17/20
# within a quarter orbit (seeds 12 and 18: 1631 and 1528 s).  20955 s before the
# report was judged on the forward run only and on 75 % of the later samples (yaw is unobservable
# where the field lies along the boom, 20-30 % of each orbit)
def test_orsted_reported_convergence_within_quarter_orbit(orsted):
    """The pipeline's own convergence report (summary.json) agrees with the truth above."""
    tc = orsted.summary["converged_after_s"]
    assert tc is not None and tc <= _period_s(orsted.truth_json) / 4, tc


# measured 100 % with the reference's time shift in the calibration (ninth session); 96.9 % with the pointer's inertia state (random constant on the larger transverse moment:
# it carries the error of I_yy - I_xx, the gravity-gradient torque about the boom), the sheet-edge
# crossings, the start off the vertical and the 0.7 A m^2 dipole prior (95.3 % with the state alone,
# 94.5 % before them, 92.1 % before the ring current entered the reference).  20-seed Monte Carlo 99.5 %
# pooled, 19/20 seeds >= 95 % (seed 16: 94.2 %; 97.4 %, 17/20 before)
def test_orsted_error_within_3_sigma(orsted):
    s = score(_q(orsted.att), _q(orsted.truth), _sigma(orsted.att))
    assert s["within_3sigma"] >= 0.95, s


def test_orsted_detection_rate(orsted):
    # measured 100 % with the sheet-edge crossings (96.5 % before; 20-seed Monte Carlo mean 98.8 %, worst
    # 95.2 %, from 64.2 %)
    r = detection_rates(orsted.att["disturbed"], orsted.truth["fac_nT"])
    assert r["n_disturbed"] > 0
    assert r["detected"] >= 0.90, r


# measured 1.8 % of quiet samples flagged with the sheet-edge crossings (0.5 % before; 20-seed Monte Carlo
# mean 1.4 %, seeds 7, 10 and 11 at 2.5, 2.1 and 2.1 %)
def test_orsted_false_alarms(orsted):
    r = detection_rates(orsted.att["disturbed"], orsted.truth["fac_nT"])
    assert r["false_alarm"] <= 0.02, r


# measured 0.014 %, 0.026 %, 0.029 % (x, y, z; commit 717a41f)
def test_orsted_calibration_gains(orsted):
    e = _gain_error_rel(orsted)
    assert np.all(e <= 5e-4), e


# measured 2026-12-20: sigma 7.4 / 8.0 / 2.6 nT, so no axis counts as determined to 2 nT; errors
# 2.1 / 1.7 / 0.9 nT, within 3 sigma
def test_orsted_calibration_offsets_where_determined(orsted):
    ok, err, sig = _offsets_met_where_determined(orsted)
    assert np.all(ok), (err, sig)


@_gap("1.46, 0.89, 2.12 nT (x, y, z; 2.10, 1.68, 0.89 before the reference's time shift); the scalar fit "
      "with the true field as reference: 0.03, 0.14, 0.10 nT "
      "(the reference's own error, docs/validation.md)", "<= 2 nT on every axis")
def test_orsted_calibration_offsets(orsted):
    e = _offset_error_nT(orsted)
    assert np.all(e <= 2.0), e


# ----------------------------------------------------------------------------------------------
# a pointer librating 10 deg: the boom-up TRIAD yaw is far off where the filter starts
# ----------------------------------------------------------------------------------------------
def test_orsted_transverse_moments_four_percent_off_inertia_recentred(tmp_path):
    """orsted seed 15, 4 orbits at 1 Hz, the mission file's two transverse moments 4 % under and
    over the simulator's (174.0 / 189.05 kg m^2 against 181.25 / 181.78 in truth.json: I_yy - I_xx
    15.05 against 0.53, the gravity-gradient torque about the boom 28 times too large).  The
    pointer's inertia state finds the moment (189.05 -> 174.9 kg m^2), but the pass ran on the wrong
    torque until it had: measured 2026-12-25 (thirty-first session) before the re-centring 3.89 deg
    (yaw 3.68), 89.1 % within 3 sigma.  Estimated again with the moment centred on that estimate:
    0.341 deg (yaw 0.32), 100 %, the same as with the simulator's own mission file (0.344 deg)."""
    sc = _run_scenario(tmp_path, "orsted", 15, mission_inertia_kgm2=(174.0, 189.05, 1.2659))
    rc = sc.summary["inertia_recentre"]
    assert rc is not None and rc["axis"] == 1, rc
    true = sc.truth_json["principal_inertia_sunlit_kgm2"]
    got = sc.summary["inertia_kgm2"]
    assert got[0] == 174.0 and got[2] == 1.2659, got  # only the state's moment moves
    assert abs((got[1] - got[0]) - (true[1] - true[0])) < 2.0, (got, true)
    s = score(_q(sc.att), _q(sc.truth), _sigma(sc.att))
    assert np.all(np.asarray(s["axis_rms_deg"]) <= [1.0, 1.0, 2.0]) and s["within_3sigma"] >= 0.95, s


def test_orsted_pointer_restarted_from_its_best_determined_state(tmp_path, caplog):
    """orsted seed 56, 4 orbits at 1 Hz: the yaw takes ~8000 s to settle (smoothed yaw errors of 5-20
    deg in the first two orbits), and the re-estimate from the first estimate's start state keeps
    that: measured 2026-12-25 (thirty-first session) 5.72 deg (yaw 5.48), 99.3 % within 3 sigma, body
    field residual 12.53 nT RMS against the scalar calibration's 10.17.  Estimated again from the
    first estimate's best-determined sample (t0+17169 s), forward to the end and backward in time
    to the start, it fits 7.10 nT and is 0.259 deg (yaw 0.24), 100 % within 3 sigma."""
    with caplog.at_level(logging.INFO, logger="recon.pipeline"):
        sc = _run_scenario(tmp_path, "orsted", 56)
    assert "best-determined state (t0+" in caplog.text and "common samples, kept" in caplog.text
    s = score(_q(sc.att), _q(sc.truth), _sigma(sc.att))
    assert np.all(np.asarray(s["axis_rms_deg"]) <= [1.0, 1.0, 2.0]) and s["within_3sigma"] >= 0.95, s


def test_librating_pointer_found_by_the_yaw_bank(tmp_path):
    """orsted seed 1 librating 10 deg per axis (the scenario has 3), two orbits at 1 Hz.  The
    filter starts where the field is 20 deg from the vertical, so the boom's 12 deg tilt puts the
    boom-up TRIAD yaw about 55 deg off, and the filter settles on a wrong attitude with small
    sigmas: with the TRIAD yaw alone the pass was 25.9 deg RMS at 62.2 % within 3 sigma (measured
    2026-12-21).  The yaw bank, weighed on the whole pass with the TRIAD yaw's prior, finds it:
    measured 4.1 deg, 100 % within 3 sigma.  Since the restart from the forward filter's
    best-determined state (thirty-second session, 2026-12-25: the pass re-estimated from t0+7621
    s) 0.31 deg, 99.9 %."""
    from dataclasses import replace

    from conftest import score_product
    from recon import pipeline
    from recon.sim import simulate, write_simulation
    from recon.sim.scenarios import get

    write_simulation(simulate(replace(get("orsted"), libration_deg=10.0), seed=1, duration_s=11900.0), tmp_path)
    pipeline.run_pass(tmp_path / "telemetry.parquet", tmp_path / "tle.txt", tmp_path / "mission.toml", tmp_path / "out")
    rms_deg, within = score_product(tmp_path / "out", tmp_path)
    assert within >= 0.95, (rms_deg, within)
    assert rms_deg <= 2.0, (rms_deg, within)  # 25.9 deg with the TRIAD yaw alone, 4.1 with the bank


def test_librating_pointer_restarted_where_its_filter_settled(tmp_path, caplog):
    """orsted seed 4 librating 6 deg (the scenario has 3), 4 orbits at 1 Hz.  The yaw bank's start
    collapses its covariance on the first updates, and the first estimate's smoothed yaw is 13-21
    deg off over its first 3000 s at sigmas of 4-6 deg; its smallest smoothed sigma (0.33 deg at
    t0+157 s, 4.7 deg off) lies in that stretch, so a restart from it repeated the error: measured
    2026-12-25 (thirty-second session) 5.71 deg RMS, 86.9 % within 3 sigma.  The restart from the
    forward filter's smallest sigma at least 600 s after its start (t0+6357 s, 0.2 deg off) fits
    12.19 -> 7.10 nT and is 0.238 deg, 100 % within 3 sigma."""
    from dataclasses import replace

    from conftest import score_product
    from recon import pipeline
    from recon.sim import simulate, write_simulation
    from recon.sim.scenarios import get

    write_simulation(simulate(replace(get("orsted"), libration_deg=6.0), seed=4), tmp_path)
    with caplog.at_level(logging.INFO, logger="recon.pipeline"):
        pipeline.run_pass(tmp_path / "telemetry.parquet", tmp_path / "tle.txt", tmp_path / "mission.toml",
                          tmp_path / "out")
    assert "best-determined state (t0+" in caplog.text and "common samples, kept" in caplog.text
    rms_deg, within = score_product(tmp_path / "out", tmp_path)
    assert rms_deg <= 1.0 and within >= 0.95, (rms_deg, within)


def test_a_failed_smoother_does_not_set_the_divergence_restart(tmp_path, caplog):
    """orsted seed 9 librating 10 deg, 4 orbits at 1 Hz: the filter loses the attitude coasting
    through a crossing at t0+1500-2400 s, is forced to resume at t0+4775 s, and its smoother gives
    no finite attitude from t0+23092 s back to the pass start (the NaN runs back through the RTS
    recursion).  That stretch set the divergence restart at t0+0 s, which fitted no better, and the
    pass was 106 deg off (measured 2026-12-25, thirty-second session).  Restarted at the quiet
    stretch after the first forced resume (t0+5270 s) it fits the whole pass better (robust NLL 6.54
    against 14.66) and is 0.42 deg, 100 % within 3 sigma."""
    from dataclasses import replace

    from conftest import score_product
    from recon import pipeline
    from recon.sim import simulate, write_simulation
    from recon.sim.scenarios import get

    write_simulation(simulate(replace(get("orsted"), libration_deg=10.0), seed=9), tmp_path)
    with caplog.at_level(logging.INFO, logger="recon.pipeline"):
        pipeline.run_pass(tmp_path / "telemetry.parquet", tmp_path / "tle.txt", tmp_path / "mission.toml",
                          tmp_path / "out")
    assert "divergence reported from t0+4775 s: the filter restarted at" in caplog.text
    rms_deg, within = score_product(tmp_path / "out", tmp_path)
    assert rms_deg <= 2.0 and within >= 0.95, (rms_deg, within)


# ----------------------------------------------------------------------------------------------
# a spinner nutating 1 deg: its axis cones about the angular momentum at ~1.3 rad/s
# ----------------------------------------------------------------------------------------------
def test_nutating_spinner_is_started_on_its_cone(tmp_path, caplog):
    """freja seed 2 with a 1 deg nutation (the scenario has 0.2), 600 s at 8 Hz.  The pure-spin
    starts put the body axis on the mean axis with no transverse rate (1.7 deg and 0.022 rad/s
    off here), the bank chose the opposite axis, and the pass came out 37 deg RMS (measured
    2026-12-23).  The coning fitted in the direction cosines (recon.init.fit_nutation) starts the
    filter on the cone: measured 0.56 deg, 100 % within 3 sigma."""
    import logging
    from dataclasses import replace

    from conftest import score_product
    from recon import pipeline
    from recon.sim import simulate, write_simulation
    from recon.sim.scenarios import get

    write_simulation(simulate(replace(get("freja"), nutation_deg=1.0), seed=2, duration_s=600.0, rate_hz=8.0),
                     tmp_path)
    with caplog.at_level(logging.INFO, logger="recon"):
        pipeline.run_pass(tmp_path / "telemetry.parquet", tmp_path / "tle.txt", tmp_path / "mission.toml",
                          tmp_path / "out")
    assert any("nutation about 'spin axis': half-cone" in r.getMessage() for r in caplog.records)
    rms_deg, within = score_product(tmp_path / "out", tmp_path)
    assert within >= 0.95, (rms_deg, within)
    assert rms_deg <= 1.0, (rms_deg, within)  # 37 deg from the pure-spin starts


def test_spinner_consider_runs_follow_the_estimate_through_its_crossing(tmp_path, caplog):
    """freja seed 16, 1800 s at 8 Hz: a 14-minute auroral crossing, 31 % of the samples flagged.
    The consider runs (covariance sensitivities) used to leave the flagged samples out; bridging
    minutes of them on the dynamics, both runs lost the spin phase (20-100 deg off the truth) and
    their difference put 23-41 deg into the median reported sigma of a 0.3 deg estimate
    (measured 2026-12-24).  They now process those samples with H1 updates as the estimate did
    (``[estimator] consider_h1``): 0.12-0.26 deg.  Its scalar calibration had fitted the ring
    current 81 nT (3.4 sigma) off, which tilted the spin axis by 0.1-0.2 deg: 90.5 % of the samples
    within 3 sigma.  With the reference model's own error in the calibration's covariance
    (``[calibration] internal_error_nmax``) the ring current is not observable on this pass and is
    held at 0 nT: 0.150 deg, 100 % within 3 sigma (measured 2026-12-24)."""
    import logging

    from recon import pipeline
    from recon.sim import simulate, write_simulation

    write_simulation(simulate("freja", seed=16, duration_s=1800.0, rate_hz=8.0), tmp_path)
    with caplog.at_level(logging.INFO, logger="recon"):
        res = pipeline.run_pass(tmp_path / "telemetry.parquet", tmp_path / "tle.txt", tmp_path / "mission.toml",
                                tmp_path / "out")
    assert any("ring_current_nT" in r.getMessage() and "not observable" in r.getMessage() for r in caplog.records)
    att, truth = _columns(res.attitude_path), _columns(tmp_path / "truth.parquet")
    err = attitude_error_body_deg(_q(att), _q(truth))
    sig = _sigma(att)
    assert float(np.sqrt(np.mean(np.sum(err**2, axis=1)))) <= 0.3  # deg; 0.150 measured (0.30 with the ring current)
    assert np.all(np.median(sig, axis=0) <= 1.0), np.median(sig, axis=0)  # deg; 23-41 before
    assert np.mean(np.all(np.abs(err) <= 3.0 * sig, axis=1)) >= 0.95      # 100 % measured (90.5 % before)


@pytest.mark.parametrize("duration_s, decimated", [(120.0, False), (400.0, True)])
def test_short_pointer_pass_weighs_its_yaw_bank_and_stays_honest(tmp_path, caplog, duration_s, decimated):
    """orsted seed 3, 2-7 minutes at 1 Hz: the yaw bank's alternatives are weighed on decimated
    whole-pass runs (one sample per 10 s) only when those keep at least 20 samples; a shorter pass
    runs each in full.  Either way the spread the data cannot resolve goes into the covariance
    (measured 2026-12-21: 8.5 deg at 100 % within 3 sigma over 120 s)."""
    import logging

    from conftest import score_product
    from recon import pipeline
    from recon.sim import simulate, write_simulation

    write_simulation(simulate("orsted", seed=3, duration_s=duration_s), tmp_path)
    with caplog.at_level(logging.INFO, logger="recon.mekf"):
        pipeline.run_pass(tmp_path / "telemetry.parquet", tmp_path / "tle.txt", tmp_path / "mission.toml",
                          tmp_path / "out")
    assert any("pointer yaw bank" in r.getMessage() for r in caplog.records)
    assert any("whole-pass weights" in r.getMessage() for r in caplog.records) == decimated
    rms_deg, within = score_product(tmp_path / "out", tmp_path)
    assert within >= 0.95, (rms_deg, within)


# ----------------------------------------------------------------------------------------------
# a start where the field lies near the spin axis (a weakly determined spin-axis fit)
# ----------------------------------------------------------------------------------------------
def test_freja_start_with_weak_axis_fit_is_honest(tmp_path):
    """freja seed 7's 1800 s geometry, first 600 s at 8 Hz: the field is 21 deg from the
    (anti-)spin axis at the start and sweeps a narrow arc, so the direction-cosine fit leaves the
    axis 3.7 deg off along its weak direction (0.0016 of the strong direction's information) and the
    TRIAD phase 9.5 deg off.  Started with the isotropic 0.66 deg sigma, the filter settled 3.0 deg
    off with 0 % of samples within 3 sigma (measured 2026-12-21); the "(wide start)" hypothesis with
    the propagated axis covariance ends 0.5 deg off, and the spread of the two starts is in the
    covariance: measured 3.0 deg total RMS, 100 % within 3 sigma."""
    import pyarrow as pa

    from conftest import score_product
    from recon import pipeline
    from recon.sim import simulate, write_simulation

    full = tmp_path / "full"
    write_simulation(simulate("freja", seed=7, duration_s=1800.0, rate_hz=8.0), full)
    d = tmp_path / "first600"
    d.mkdir()
    for n in ("tle.txt", "mission.toml", "truth.parquet", "truth.json"):
        (d / n).write_bytes((full / n).read_bytes())
    tel = pq.read_table(full / "telemetry.parquet")
    t = tel.column("time").cast(pa.int64()).to_numpy()
    pq.write_table(tel.filter(pa.array((t - t[0]) < 600 * 10**9)), d / "telemetry.parquet")
    pipeline.run_pass(d / "telemetry.parquet", d / "tle.txt", d / "mission.toml", d / "out")
    rms, within = score_product(d / "out", d)
    assert within >= 0.95, (rms, within)
    assert rms <= 3.5, rms  # deg: the chosen start may be either; the honesty is what is asserted


def test_freja_pass_leaving_eclipse_is_honest(tmp_path):
    """freja seed 10, 1800 s at 8 Hz: the pass starts in eclipse and leaves it at 612 s, where the
    spin-axis moment rises 6.3 kg m^2 through the thermal lag.  The forward filter's phase is right
    to 0.03 deg up to the exit; the smoother bends the rate by up to 80 urad/s before it and puts the
    phase 0.75 deg off at a 0.10 deg sigma (83 % within 3 sigma, measured 2026-12-21).  The
    smoothed-vs-filtered consistency test (``mekf.smoother_filter_split``) adds the difference to
    the covariance there: measured 0.46 deg total RMS, 100 % within 3 sigma.  Since the smoother
    conditions on the tilt only across H1-held stretches (``smoother.cut_masks``, kind ``CUT_H1``): 0.131 deg,
    100 % (2026-12-21)."""
    from conftest import simulate_run_score

    rms, within = simulate_run_score(tmp_path, "freja", 10, 1800.0, 8.0)
    assert within >= 0.95, (rms, within)
    assert rms <= 0.3, rms  # deg (0.46 before the H1 cut)


def test_freja_with_a_mounting_tilt_is_corrected(tmp_path):
    """freja seed 1, 1800 s at 8 Hz, magnetometer mounted 0.5 deg off its nominal orientation
    (``MagSpec.misalignment_deg``). The spin axis the data show is then 0.4 deg from the principal
    axis, which the rigid-body model cannot follow. Without the correction the estimate was lost
    (47 deg, 92 % of quiet samples flagged; measured 2026-12-21); with it, 0.104 deg and 100 %
    within 3 sigma. The mounting error about the spin axis is a constant phase nobody can see, so
    only the tilt is asserted tightly."""
    import dataclasses
    import json

    from conftest import score_product
    from recon import pipeline
    from recon.sim import simulate, write_simulation
    from recon.sim.scenarios import get

    sc = get("freja")
    sc = dataclasses.replace(sc, mag=dataclasses.replace(sc.mag, misalignment_deg=0.5))
    write_simulation(simulate(sc, seed=1, duration_s=1800.0, rate_hz=8.0), tmp_path)
    pipeline.run_pass(tmp_path / "telemetry.parquet", tmp_path / "tle.txt", tmp_path / "mission.toml", tmp_path / "out")
    corr = json.loads((tmp_path / "out" / "calibration.json").read_text())["spin_axis_correction"]
    q_true = np.array(json.loads((tmp_path / "truth.json").read_text())["sensor_to_body_quat_xyzw"])
    from scipy.spatial.transform import Rotation

    tilt_true = np.degrees(np.arccos(Rotation.from_quat(q_true).apply([0, 0, 1.0])[2]))
    assert corr["applied"] and abs(corr["tilt_deg"] - tilt_true) < 0.02, (corr, tilt_true)
    # recon estimate --calibration reads the correction back
    assert pipeline.load_calibration(tmp_path / "out" / "calibration.json").extra["spin_axis_correction"]["applied"]
    rms, within = score_product(tmp_path / "out", tmp_path)
    assert rms <= 0.3, rms  # deg
    assert within >= 0.95, within
