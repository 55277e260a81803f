"""The contract of ``recon run`` (``../shared/contract.md``) and of the stage commands.

What outside checks rely on: the columns and dtypes of ``attitude.parquet``, one row per
telemetry sample at the telemetry times, ``qw >= 0`` and unit quaternions, the ``recon:``
provenance metadata, the keys of ``calibration.json``, exit status 0 on success and non-zero
with ONE line on stderr for input that cannot be processed, no partial product when a stage
fails, CSV telemetry equivalent to Parquet, and ``recon estimate`` / ``recon detect`` from a
``recon calibrate`` output. Also a robustness set (sample rates, gaps, NaN/spike samples,
unsorted rows, a TLE file with several epochs): each runs to exit status 0 with flags that say
what happened. The estimator's accuracy is not judged here (``tests/test_scenarios.py`` does).

Passes are short simulations (``recon.sim``) made once per module.
"""

from __future__ import annotations

import hashlib
import dataclasses
import json
import types
import logging
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
from click.testing import CliRunner

from recon.cli import main
from recon.sim import simulate, write_simulation

from conftest import score_product

RECON = str(Path(sys.executable).with_name("recon"))
CONTRACT_COLUMNS = ("time", "qx", "qy", "qz", "qw", "wx", "wy", "wz", "sigma_x_deg", "sigma_y_deg",
                    "sigma_z_deg", "disturbed", "eclipse", "res_x_nT", "res_y_nT", "res_z_nT", "spin_inertia_kgm2")
FLOAT_COLUMNS = tuple(c for c in CONTRACT_COLUMNS if c not in ("time", "disturbed", "eclipse"))


# ----------------------------------------------------------------------------------------------
# fixtures and helpers
# ----------------------------------------------------------------------------------------------
def _simulate(folder: Path, scenario: str = "freja", seed: int = 3, duration_s: float = 120.0,
              rate_hz: float = 4.0) -> Path:
    write_simulation(simulate(scenario, seed=seed, duration_s=duration_s, rate_hz=rate_hz), folder)
    return folder


def _copy_pass(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for n in ("telemetry.parquet", "tle.txt", "mission.toml"):
        shutil.copy(src / n, dst / n)
    return dst


def _args(p: Path, out: Path, telemetry: str = "telemetry.parquet") -> list[str]:
    """``recon run`` arguments for the pass in folder ``p``."""
    return ["run", str(p / telemetry), "--tle", str(p / "tle.txt"), "--mission", str(p / "mission.toml"), "--out", str(out)]


def _subprocess(args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([RECON, *args], capture_output=True, text=True, timeout=300)


def _cli(args: list[str]):
    """In-process ``recon`` (click's runner: separate stdout/stderr, the real exit code); the
    logging handlers the command installs on the runner's streams are removed afterwards."""
    try:
        return CliRunner().invoke(main, args, catch_exceptions=True)
    finally:
        for name in ("recon", "py.warnings"):
            lg = logging.getLogger(name)
            for h in list(lg.handlers):
                lg.removeHandler(h)
            lg.propagate = True
        logging.captureWarnings(False)


def _columns(path: Path) -> dict:
    t = pq.read_table(path)
    return {n: t.column(n).to_numpy() for n in t.column_names}


def _telemetry_times_ns(p: Path, name: str = "telemetry.parquet") -> np.ndarray:
    return pq.read_table(p / name).column("time").cast(pa.timestamp("ns", tz="UTC")).cast(pa.int64()).to_numpy()


def _sha256(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    """freja seed 3, 300 s at 4 Hz: a small pass with the contract inputs (and the truth) on
    which the forward filter converges, so every stage (refinement included) runs."""
    return _simulate(tmp_path_factory.mktemp("pipe") / "good", duration_s=300.0)


@pytest.fixture(scope="module")
def cli_run(good, tmp_path_factory):
    """``recon run`` as a user runs it: a real process."""
    out = tmp_path_factory.mktemp("pipe") / "out"
    proc = _subprocess(_args(good, out))
    return proc, out


# ----------------------------------------------------------------------------------------------
# recon run: success contract
# ----------------------------------------------------------------------------------------------
def test_run_exits_zero_and_writes_products(cli_run):
    proc, out = cli_run
    assert proc.returncode == 0, proc.stderr
    assert (out / "attitude.parquet").is_file()
    assert (out / "calibration.json").is_file()
    assert not any(p.name.startswith(".tmp-") for p in out.iterdir()), "temporary files left behind"


def test_run_process_imports_no_pandas_nor_scipy_ndimage(good, tmp_path):
    """Start-up (benchmarks/bench_run_day.py): ``recon run`` needs neither pandas (0.25 s; pyarrow
    imports it on its first numpy conversion, which recon.io.arrow_np avoids) nor scipy.ndimage."""
    code = ("import sys\nfrom recon.cli import main\ntry:\n    main(sys.argv[1:])\n"
            "except SystemExit as e:\n    assert not e.code, e.code\n"
            "print(sorted(m for m in ('pandas', 'scipy.ndimage') if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", code, *_args(good, tmp_path / "out"), "--quiet"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "[]"


def test_attitude_columns_and_dtypes(cli_run):
    _, out = cli_run
    schema = pq.read_schema(out / "attitude.parquet")
    names = schema.names
    for c in CONTRACT_COLUMNS:
        assert c in names, f"missing contract column {c}"
    assert schema.field("time").type == pa.timestamp("ns", tz="UTC")
    for c in FLOAT_COLUMNS:
        assert schema.field(c).type == pa.float64(), c
    for c in ("disturbed", "eclipse"):
        assert schema.field(c).type == pa.bool_(), c


def test_one_row_per_telemetry_sample(cli_run, good):
    _, out = cli_run
    t_tel = _telemetry_times_ns(good)
    t_att = pq.read_table(out / "attitude.parquet").column("time").cast(pa.int64()).to_numpy()
    np.testing.assert_array_equal(t_att, t_tel)


def test_repeated_time_tags_become_rows_of_their_first_sample(cli_run, good, tmp_path):
    """Five rows repeated in the telemetry (same time tag, same data): ingest flags them DUPLICATE,
    the estimator runs on the samples with a time of their own (it needs increasing time; before
    2026-12-20 ``recon run`` stopped with 't_ns must be strictly increasing'), and each repeated row
    gets its first sample's attitude, no residual and no disturbance flag."""
    p = _copy_pass(good, tmp_path / "dups")
    t = pq.read_table(p / "telemetry.parquet")
    pq.write_table(pa.concat_tables([t, t.slice(100, 5)]).sort_by("time"), p / "telemetry.parquet")
    res = _cli(_args(p, tmp_path / "out"))
    assert res.exit_code == 0, res.output
    a = _columns(tmp_path / "out" / "attitude.parquet")
    ref = _columns(cli_run[1] / "attitude.parquet")
    assert a["time"].size == ref["time"].size + 5
    tt = a["time"].astype("datetime64[ns]").astype(np.int64)
    rep = np.r_[False, tt[1:] == tt[:-1]]
    assert rep.sum() == 5
    q = np.stack([a[c] for c in ("qx", "qy", "qz", "qw")], 1)
    np.testing.assert_array_equal(q[rep], q[np.flatnonzero(rep) - 1])
    assert np.all(np.isnan(a["res_x_nT"][rep])) and not np.any(a["disturbed"][rep])
    q_ref = np.stack([ref[c] for c in ("qx", "qy", "qz", "qw")], 1)
    np.testing.assert_allclose(q[~rep], q_ref, atol=1e-9)   # the same estimate as without the repeats


def _run_with_hole(p: Path, out: Path, start_s: float, stop_s: float):
    """Cut the telemetry of pass ``p`` between ``start_s`` and ``stop_s`` after its first sample,
    run ``recon run`` into ``out`` and score it: ``(rms_deg, within_3sigma, keep (N,), t_ns (N,))``."""
    t = pq.read_table(p / "telemetry.parquet")
    ts = _telemetry_times_ns(p)
    keep = ~((ts - ts[0] > start_s * 1e9) & (ts - ts[0] < stop_s * 1e9))
    pq.write_table(t.filter(pa.array(keep)), p / "telemetry.parquet")
    res = _cli(_args(p, out))
    assert res.exit_code == 0, res.output
    return (*score_product(out, p), keep, ts)


def test_pass_that_starts_inside_a_thermal_lag_walks_from_its_start(tmp_path):
    """freja seed 7, 1500 s at 4 Hz, simulated from the scenario's start (eclipse exit at 307 s),
    then cut to start 60 s after the exit: the boom's thermal lag is under way at the first sample.
    ``prepare`` finds the exit from the orbit (the simulator's own eclipse puts it at 307 s; a 10 s
    grid), and the inertia walks from the start (its rate with the reset's variance).  Measured
    2026-12-24: 108 deg, 0 % within 3 sigma and 99.2 % of the quiet samples flagged with the
    inertia held constant from the start (no transition in the data); 0.31 deg, 100 %, 5.0 % (all
    current samples flagged either way) with the walk.  The same cut of a 3000 s pass: 101 deg ->
    0.89 deg."""
    from recon.validation import detection_rates
    from recon import pipeline

    p = _simulate(tmp_path / "pass", seed=7, duration_s=1500.0, rate_hz=4.0)
    tr = pq.read_table(p / "truth.parquet").to_pandas()
    tt = tr["time"].astype("int64").to_numpy()
    ecl = tr["eclipse"].to_numpy()
    exit_ns = int(tt[np.flatnonzero(ecl[1:] != ecl[:-1])[0] + 1])
    assert abs((exit_ns - tt[0]) * 1e-9 - 307.0) < 1.0
    t = pq.read_table(p / "telemetry.parquet")
    ts = _telemetry_times_ns(p)
    pq.write_table(t.filter(pa.array(ts > exit_ns + 60_000_000_000)), p / "telemetry.parquet")
    inp = pipeline.prepare(p / "telemetry.parquet", p / "tle.txt", p / "mission.toml")
    assert inp.eclipse_before_ns is not None and abs(inp.eclipse_before_ns - exit_ns) < 10e9
    assert not inp.eclipse[0]  # after the exit
    res = _cli(_args(p, tmp_path / "out"))
    assert res.exit_code == 0, res.output
    rms, inside = score_product(tmp_path / "out", p)
    a = _columns(tmp_path / "out" / "attitude.parquet")
    idx = np.searchsorted(tt, a["time"].astype("datetime64[ns]").astype(np.int64))
    r = detection_rates(a["disturbed"], tr["fac_nT"].to_numpy()[idx])
    assert rms < 1.0 and inside >= 0.95 and r["false_alarm"] < 0.10 and r["detected"] >= 0.9, (rms, inside, r)


def test_data_gap_restarts_detection(tmp_path):
    """A 60 s hole in a freja pass (seed 5, 600 s at 8 Hz, 400-460 s).  The spinner is propagated
    across it on the dynamics; the first innovations after it then carry the propagated error.
    Measured 2026-12-20: when the CUSUM simply ran on, it took them for a disturbance and rejected
    good data (1.27 deg 3-axis RMS; 0.025 deg without the hole).  Detection now restarts after a
    gap longer than ``gap_reset_s``, as at the pass start: 0.17 deg.  (Not covered: a hole that
    contains an eclipse transition while the rest of the pass before it is disturbed - 200-320 s
    here - stays degrees off: the spin rate changes unseen and the disturbed data only give
    H1-weighted updates.)"""
    p = _simulate(tmp_path / "pass", seed=5, duration_s=600.0, rate_hz=8.0)
    assert _cli(_args(p, tmp_path / "base")).exit_code == 0
    rms, inside, keep, ts = _run_with_hole(p, tmp_path / "out", 400.0, 460.0)
    assert rms < 0.3 and inside >= 0.95, (rms, inside)
    after = ((ts - ts[0] >= 460e9) & (ts - ts[0] < 520e9))[keep]
    flagged = _columns(tmp_path / "out" / "attitude.parquet")["disturbed"][after]
    flagged_base = _columns(tmp_path / "base" / "attitude.parquet")["disturbed"][keep][after]
    assert np.mean(flagged != flagged_base) < 0.05, (flagged.mean(), flagged_base.mean())


def test_data_gap_splits_the_gyro_aided_record(tmp_path):
    """The cubesat (gyro path, tumbling at 1-4 deg/s; seed 3, 600 s at 4 Hz) with a 120 s hole.
    Measured 2026-12-20: integrating the gyro across the hole with the rates at its two ends left
    the forward pass after it and the backward pass before it degrees off with gyro-noise sigmas
    (1.89 deg 3-axis RMS, 0 % within 3 sigma); each stretch between gaps longer than
    ``[gyro] gap_s`` is now initialised on its own: 0.11 deg, 100 %."""
    p = _simulate(tmp_path / "pass", scenario="cubesat", seed=3, duration_s=600.0, rate_hz=4.0)
    rms, inside, _, _ = _run_with_hole(p, tmp_path / "out", 200.0, 320.0)
    assert rms < 0.3 and inside >= 0.95, (rms, inside)


def test_quaternions_unit_with_nonnegative_scalar(cli_run):
    _, out = cli_run
    c = _columns(out / "attitude.parquet")
    q = np.stack([c["qx"], c["qy"], c["qz"], c["qw"]], 1)
    assert np.all(np.isfinite(q))
    assert np.all(c["qw"] >= 0.0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)


def test_sigmas_positive_and_rates_finite(cli_run):
    _, out = cli_run
    c = _columns(out / "attitude.parquet")
    for a in "xyz":
        s = c[f"sigma_{a}_deg"]
        assert np.all(np.isfinite(s)) and np.all(s > 0.0), a
        assert np.all(np.isfinite(c[f"w{a}"])), a
    # a 10 rpm spinner: |w| within 20 % of 9.94 rpm = 1.041 rad/s (docs/scenarios.md)
    w = np.linalg.norm(np.stack([c["wx"], c["wy"], c["wz"]], 1), axis=1)
    assert np.median(w) == pytest.approx(9.94 * 2 * math.pi / 60, rel=0.2)


def test_provenance_metadata(cli_run, good):
    from recon import __version__
    from recon.io.atomic import read_provenance

    _, out = cli_run
    md = read_provenance(out / "attitude.parquet")
    for k in ("version", "configuration", "input_hashes", "field_model", "calibration", "eop_source"):
        assert f"recon:{k}" in md, f"missing recon:{k}; have {sorted(md)}"
    assert md["recon:version"] == __version__
    hashes = md["recon:input_hashes"]
    for role, name in (("telemetry", "telemetry.parquet"), ("tle", "tle.txt"), ("mission", "mission.toml")):
        assert hashes[role] == _sha256(good / name), role
    assert "IGRF" in str(md["recon:field_model"]).upper()
    # no --eop: the metadata must say UT1 = UTC was used
    assert "none" in str(md["recon:eop_source"]).lower()
    conf = md["recon:configuration"]
    assert conf["spacecraft"]["kind"] == "spinner"
    assert "gain_nT_per_unit" in md["recon:calibration"]


def test_calibration_json_contract(cli_run):
    _, out = cli_run
    d = json.loads((out / "calibration.json").read_text())
    g = np.asarray(d["gain_nT_per_unit"], float)
    assert g.shape == (3, 3) and np.all(np.isfinite(g))
    # the simulator's nominal is 2 nT/count with 1.5 % scale error: the diagonal must be near it
    np.testing.assert_allclose(np.diag(g), 2.0, rtol=0.05)
    o = np.asarray(d["offset_units"], float)
    assert o.shape == (3,) and np.all(np.isfinite(o))
    s = np.asarray(d["offset_sigma_units"], float)
    assert s.shape == (3,) and np.all(s > 0)
    assert isinstance(d["residual_rms_nT"], float) and d["residual_rms_nT"] >= 0


# ----------------------------------------------------------------------------------------------
# recon run: bad input -> non-zero exit, one line on stderr, no product
# ----------------------------------------------------------------------------------------------
def _drop_column(p: Path) -> None:
    t = pq.read_table(p / "telemetry.parquet")
    pq.write_table(t.drop(["mag_z"]), p / "telemetry.parquet")


def _corrupt_parquet(p: Path) -> None:
    b = (p / "telemetry.parquet").read_bytes()
    (p / "telemetry.parquet").write_bytes(b[: len(b) // 3])


def _bad_checksum(p: Path) -> None:
    lines = (p / "tle.txt").read_text().splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.startswith("1 "))
    ln = lines[i]
    lines[i] = ln[:-1] + str((int(ln[-1]) + 1) % 10)
    (p / "tle.txt").write_text("\n".join(lines) + "\n")


def _bad_mission_key(p: Path) -> None:
    with open(p / "mission.toml", "a") as f:
        f.write("\n[estimator]\nno_such_key = 1.0\n")


BAD_INPUTS = {
    "missing_column": (_drop_column, "mag_z"),
    "corrupt_parquet": (_corrupt_parquet, "telemetry.parquet"),
    "bad_tle_checksum": (_bad_checksum, "checksum"),
    "bad_mission_key": (_bad_mission_key, "no_such_key"),
}


def _error_line(stderr: str) -> str:
    """The reason on stderr: exactly one line starting ``recon: error:`` and nothing after it.
    Earlier lines may be the run's own ``recon: ...`` log messages (INFO goes to stderr)."""
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    err = [i for i, ln in enumerate(lines) if ln.startswith("recon: error:")]
    assert len(err) == 1, f"want one 'recon: error:' line, got {stderr!r}"
    assert err[0] == len(lines) - 1, f"the reason must be ONE line; continuation lines follow it: {lines[err[0]:]!r}"
    assert all(ln.startswith("recon: ") for ln in lines), f"stray output on stderr: {stderr!r}"
    return lines[-1]


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_fails_with_one_line(case, good, tmp_path):
    spoil, must_mention = BAD_INPUTS[case]
    p = _copy_pass(good, tmp_path / "in")
    spoil(p)
    out = tmp_path / "out"
    r = _cli(_args(p, out))
    assert r.exit_code not in (0, None), r.output
    assert "Traceback" not in r.stderr
    assert not (out / "attitude.parquet").exists()
    assert not (out / "calibration.json").exists()
    line = _error_line(r.stderr)
    assert must_mention.lower() in line.lower(), line


def test_bad_input_real_process(good, tmp_path):
    """The same through a real process: exit status 2, a one-line reason, no traceback."""
    p = _copy_pass(good, tmp_path / "in")
    _corrupt_parquet(p)
    proc = _subprocess(_args(p, tmp_path / "out"))
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "telemetry.parquet" in _error_line(proc.stderr)


# ----------------------------------------------------------------------------------------------
# no partial product when a stage fails
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("stage", ["prepare", "calibrate_stage", "estimate_stage", "refine_stage"])
def test_stage_failure_leaves_no_product(stage, good, tmp_path, monkeypatch):
    import recon.pipeline as pipeline

    def boom(*a, **k):
        raise RuntimeError(f"injected failure in {stage}")

    monkeypatch.setattr(pipeline, stage, boom)
    out = tmp_path / "out"
    with pytest.raises(RuntimeError, match="injected"):
        pipeline.run_pass(good / "telemetry.parquet", good / "tle.txt", good / "mission.toml", out)
    left = sorted(p.name for p in out.iterdir()) if out.exists() else []
    assert left == [], f"left behind after a failed {stage}: {left}"


def test_product_writer_failure_leaves_no_product(good, tmp_path, monkeypatch):
    import recon.pipeline as pipeline
    import recon.products as products

    def boom(*a, **k):
        raise OSError("injected: disk full while writing events")

    monkeypatch.setattr(products, "write_events", boom)
    out = tmp_path / "out"
    with pytest.raises(OSError, match="injected"):
        pipeline.run_pass(good / "telemetry.parquet", good / "tle.txt", good / "mission.toml", out)
    left = sorted(p.name for p in out.iterdir()) if out.exists() else []
    assert left == [], f"left behind: {left}"


# ----------------------------------------------------------------------------------------------
# CSV telemetry == Parquet telemetry
# ----------------------------------------------------------------------------------------------
def _write_csv(p: Path) -> Path:
    """telemetry.csv from telemetry.parquet, times as ISO 8601 with 'Z' (nanoseconds)."""
    t = pq.read_table(p / "telemetry.parquet")
    t_ns = t.column("time").cast(pa.timestamp("ns", tz="UTC")).cast(pa.int64()).to_numpy()
    iso = np.datetime_as_string(t_ns.astype("datetime64[ns]"), unit="ns")
    cols = {"time": pa.array([s + "Z" for s in iso])}
    for n in t.column_names:
        if n != "time":
            cols[n] = t.column(n)
    pacsv.write_csv(pa.table(cols), p / "telemetry.csv")
    return p / "telemetry.csv"


def test_csv_input_equivalent_to_parquet(cli_run, good, tmp_path):
    from recon.pipeline import run_pass

    _, out_pq = cli_run
    p = _copy_pass(good, tmp_path / "in")
    _write_csv(p)
    res = run_pass(p / "telemetry.csv", p / "tle.txt", p / "mission.toml", tmp_path / "out")
    a, b = _columns(out_pq / "attitude.parquet"), _columns(res.attitude_path)
    np.testing.assert_array_equal(a["time"], b["time"])
    # raw counts are whole numbers and times exact to the ns: the same inputs -> the same answer
    for c in FLOAT_COLUMNS:
        np.testing.assert_allclose(b[c], a[c], rtol=1e-9, atol=1e-12, err_msg=c)
    for c in ("disturbed", "eclipse"):
        np.testing.assert_array_equal(a[c], b[c])


# ----------------------------------------------------------------------------------------------
# stage commands from a `recon calibrate` output
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def calibrated(good, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("stages")
    cal = out / "calibration.json"
    r = _cli(["calibrate", str(good / "telemetry.parquet"), "--tle", str(good / "tle.txt"),
              "--mission", str(good / "mission.toml"), "-o", str(cal)])
    assert r.exit_code == 0, r.stderr
    return cal


def test_calibrate_output_contract(calibrated):
    d = json.loads(calibrated.read_text())
    assert np.asarray(d["gain_nT_per_unit"]).shape == (3, 3)
    assert np.asarray(d["offset_units"]).shape == (3,)
    assert np.asarray(d["offset_sigma_units"]).shape == (3,)
    assert d["residual_rms_nT"] >= 0


def test_estimate_from_calibration(calibrated, good, tmp_path):
    out = tmp_path / "est"
    r = _cli(["estimate", str(good / "telemetry.parquet"), "--tle", str(good / "tle.txt"), "--mission",
              str(good / "mission.toml"), "--calibration", str(calibrated), "--out", str(out)])
    assert r.exit_code == 0, r.stderr
    c = _columns(out / "attitude.parquet")
    for col in CONTRACT_COLUMNS:
        assert col in c
    assert c["time"].size == _telemetry_times_ns(good).size
    assert np.all(c["qw"] >= 0)
    # the estimate stage used the given calibration: its gain is in the product's provenance
    from recon.io.atomic import read_provenance

    md = read_provenance(out / "attitude.parquet")
    given = json.loads(calibrated.read_text())["gain_nT_per_unit"]
    np.testing.assert_allclose(md["recon:calibration"]["gain_nT_per_unit"], given, rtol=1e-12)


def test_detect_from_calibration(calibrated, good, tmp_path):
    ev, flags = tmp_path / "events.parquet", tmp_path / "flags.parquet"
    r = _cli(["detect", str(good / "telemetry.parquet"), "--tle", str(good / "tle.txt"), "--mission",
              str(good / "mission.toml"), "--calibration", str(calibrated), "-o", str(ev), "--flags", str(flags)])
    assert r.exit_code == 0, r.stderr
    es = pq.read_schema(ev)
    assert es.names[:4] == ["start", "stop", "kind", "detail"]
    f = _columns(flags)
    assert f["time"].size == _telemetry_times_ns(good).size
    assert f["disturbed"].dtype == bool
    for a in "xyz":
        assert np.all(f[f"cusum_{a}"][np.isfinite(f[f"cusum_{a}"])] >= 0)


# ----------------------------------------------------------------------------------------------
# robustness: each odd-but-valid input runs to exit status 0 with flags that say what happened
# ----------------------------------------------------------------------------------------------
def _run_ok(p: Path, out: Path, telemetry: str = "telemetry.parquet") -> dict:
    r = _cli([*_args(p, out, telemetry), "--quiet"])
    assert r.exit_code == 0, (r.exit_code, r.stderr[-2000:], r.exception)
    c = _columns(out / "attitude.parquet")
    q = np.stack([c["qx"], c["qy"], c["qz"], c["qw"]], 1)
    assert np.all(np.isfinite(q)) and np.all(c["qw"] >= 0)
    return c


@pytest.mark.slow
@pytest.mark.parametrize("rate_hz", [
    1.0, 16.0, 64.0])
def test_sample_rates(rate_hz, tmp_path):
    """freja seed 2 at 1, 16 and 64 Hz (Freja had 16-128 Hz; 1 Hz is 6 samples per spin turn)."""
    p = _simulate(tmp_path / "in", seed=2, duration_s=120.0 if rate_hz > 1 else 600.0, rate_hz=rate_hz)
    c = _run_ok(p, tmp_path / "out")
    assert c["time"].size == _telemetry_times_ns(p).size


def _spoil_rows(src: Path, dst: Path, case: str) -> tuple[Path, dict]:
    """Copy the pass in ``src`` with ``case`` applied to its telemetry rows: "gap" drops the
    minute 120-180 s, "nan_spike" puts NaN in 3 samples and +1e5 counts (2e5 nT: no field near
    the Earth is that strong) in 2, "unsorted" shuffles the rows, "all" does everything."""
    p = _copy_pass(src, dst)
    t = pq.read_table(p / "telemetry.parquet")
    t_ns = t.column("time").cast(pa.timestamp("ns", tz="UTC")).cast(pa.int64()).to_numpy()
    ts = (t_ns - t_ns[0]) * 1e-9
    cols = {k: t.column(k).to_numpy().astype(float) for k in t.column_names if k != "time"}
    keep = np.ones(ts.size, bool)
    nan_idx, spike_idx = [10, 11, 1000], [20, 900]
    if case in ("gap", "all"):
        keep = (ts < 120.0) | (ts >= 180.0)
    if case in ("nan_spike", "all"):
        cols["mag_y"][nan_idx] = np.nan
        cols["mag_x"][spike_idx] += 1.0e5
    idx = np.flatnonzero(keep)
    if case in ("unsorted", "all"):
        idx = np.random.default_rng(7).permutation(idx)
    tab = pa.table({"time": t.column("time").take(pa.array(idx)), **{k: pa.array(v[idx]) for k, v in cols.items()}})
    pq.write_table(tab, p / "telemetry.parquet")
    spoiled = case in ("nan_spike", "all")
    return p, {"t_ns": t_ns, "keep": keep, "nan": [k for k in nan_idx if keep[k]] if spoiled else [],
               "spike": [k for k in spike_idx if keep[k]] if spoiled else []}


@pytest.mark.slow
@pytest.mark.parametrize("case", ["gap", "nan_spike", "unsorted", "all"])
def test_gap_nan_spike_unsorted(case, good, cli_run, tmp_path):
    """Exit 0; one row per surviving sample, in time order; NaN/spike samples flagged in
    ``quality`` and not used; a gap event for the dropped minute; shuffled rows give the same
    attitude as sorted ones."""
    p, info = _spoil_rows(good, tmp_path / "in", case)
    c = _run_ok(p, tmp_path / "out")
    t_out = c["time"].astype("datetime64[ns]").astype(np.int64)
    assert np.all(np.diff(t_out) > 0), "output must be in time order"
    np.testing.assert_array_equal(t_out, info["t_ns"][info["keep"]])
    from recon.ingest import Flag

    for kind, bit in (("nan", Flag.NONFINITE), ("spike", Flag.SPIKE)):
        if info[kind]:
            at = np.searchsorted(t_out, info["t_ns"][info[kind]])
            assert not np.any(c["used"][at]), f"{kind} samples must not be used"
            assert np.all(c["quality"][at] & int(bit)), f"{kind} samples must carry the {bit.name} quality bit"
    if case in ("gap", "all"):
        ev = pq.read_table(tmp_path / "out" / "events.parquet").to_pydict()
        assert "gap" in ev["kind"], ev["kind"]
    if case == "unsorted":
        ref = _columns(cli_run[1] / "attitude.parquet")
        for k in ("qx", "qy", "qz", "qw", "sigma_x_deg", "res_x_nT"):
            np.testing.assert_allclose(c[k], ref[k], rtol=1e-9, atol=1e-12, err_msg=k)


@pytest.mark.slow
def test_tle_file_with_several_epochs(good, tmp_path):
    """The user TLE plus a copy 1.5 days later (epoch field edited, checksum recomputed): the
    pipeline picks the nearest set per sample and runs to exit 0, citing the set it used."""
    from recon.io.atomic import read_provenance

    p = _copy_pass(good, tmp_path / "in")
    lines = [ln for ln in (p / "tle.txt").read_text().splitlines() if ln.strip()]
    name, l1, l2 = (lines if len(lines) == 3 else [None, *lines])
    ep = float(l1[18:32])
    l1b = l1[:18] + f"{ep + 1.5:014.8f}" + l1[32:68]
    l1b += str(_checksum(l1b))
    text = "\n".join(x for x in (name, l1, l2, name, l1b, l2) if x is not None) + "\n"
    (p / "tle.txt").write_text(text)
    _run_ok(p, tmp_path / "out")
    md = read_provenance(tmp_path / "out" / "attitude.parquet")
    assert l1 in md["recon:tle"]  # the pass starts 0.4 day after the original epoch, 1.1 day before the copy


def _checksum(line68: str) -> int:
    """TLE checksum (modulo-10 sum of digits, '-' counts 1; Hoots & Roehrich 1980, STR#3)."""
    return sum(int(ch) if ch.isdigit() else 1 if ch == "-" else 0 for ch in line68) % 10


@pytest.mark.slow
def test_csv_input_real_process(good, tmp_path):
    p = _copy_pass(good, tmp_path / "in")
    _write_csv(p)
    os.remove(p / "telemetry.parquet")
    proc = _subprocess(_args(p, tmp_path / "out", "telemetry.csv") + ["--quiet"])
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "out" / "attitude.parquet").is_file()


# ----------------------------------------------------------------------------------------------
# recipe [outputs] residuals = "columns" | "table" | "none"
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["columns", "table", "none"])
def test_residual_outputs(mode, good, tmp_path):
    """The residual detail goes where the recipe says, and measured - modelled = res_* exactly."""
    import pyarrow.parquet as pq

    from recon.pipeline import run_pass
    from recon.recipe import recipe_from_mapping

    recipe = recipe_from_mapping({"recipe": {"name": f"res-{mode}"}, "outputs": {"residuals": mode}})
    out = tmp_path / "out"
    run_pass(good / "telemetry.parquet", good / "tle.txt", good / "mission.toml", out, recipe=recipe)
    att = pq.read_table(out / "attitude.parquet")
    detail = [f"b_{k}_body_{a}_nT" for k in ("meas", "model") for a in "xyz"]
    assert all(c in att.column_names for c in ("res_x_nT", "res_y_nT", "res_z_nT"))  # contract, always
    assert all(c in att.column_names for c in detail) == (mode == "columns")
    assert (out / "residuals.parquet").exists() == (mode == "table")
    src = att if mode == "columns" else pq.read_table(out / "residuals.parquet") if mode == "table" else None
    if src is not None:
        d = src.to_pandas()
        for a in "xyz":
            diff = d[f"b_meas_body_{a}_nT"] - d[f"b_model_body_{a}_nT"] - d[f"res_{a}_nT"]
            assert np.nanmax(np.abs(diff)) < 1e-6  # nT


def test_refinement_skipped_when_the_estimate_used_too_few_samples(good, caplog):
    """The attitude-dependent calibration needs undisturbed samples the estimate used; with too
    few it is skipped with a warning (returns None) instead of failing the run (it did, with
    "only 3 usable samples for the vector calibration", on a 300 s freja pass)."""
    import logging

    import recon.pipeline as pipeline

    inp = pipeline.prepare(good / "telemetry.parquet", good / "tle.txt", good / "mission.toml")
    scalar = pipeline.calibrate_stage(inp)
    est = pipeline.estimate_stage(inp, scalar)
    starved = dataclasses.replace(est, used=np.zeros_like(est.used))
    with caplog.at_level(logging.WARNING, logger="recon"):
        assert pipeline.refine_stage(inp, starved, scalar) is None
    assert "calibration refinement skipped" in caplog.text
    assert pipeline.refine_stage(inp, est, scalar) is not None


def _with_ring(cal, d_nT: float, observable: bool):
    extra = {**cal.extra, "external_field_nT": {"ring_current_nT": d_nT},
             "external_field_sigma_nT": {"ring_current_nT": 5.0},
             "external_field_observable": {"ring_current_nT": observable}}
    return dataclasses.replace(cal, extra=extra)


def test_reference_field_includes_the_fitted_ring_current(good):
    """``with_external_field`` adds ``D m_hat`` to the reference (ITRS) and its rotation to GCRS,
    with ``m_hat`` the IGRF-14 dipole axis computed here from the degree-1 Gauss coefficients
    (g10, g11, h11, Langel 1987 eq. 4.7: north geomagnetic pole at -(g11, h11, g10)/|.|); the
    rest of the pass inputs is unchanged."""
    import recon.pipeline as pipeline
    from recon.field import coefficients_at
    from recon.frames import itrs_to_gcrs_matrix
    from recon.time import decimal_year

    inp = pipeline.prepare(good / "telemetry.parquet", good / "tle.txt", good / "mission.toml")
    cal = _with_ring(pipeline.calibrate_stage(inp), -30.0, True)
    out = pipeline.with_external_field(inp, cal)
    g, h = coefficients_at(float(decimal_year(np.array([inp.t_ns[inp.t_ns.size // 2]]))[0]), nmax=1)
    m_hat = -np.array([g[1, 1], h[1, 1], g[1, 0]]) / math.sqrt(g[1, 1] ** 2 + h[1, 1] ** 2 + g[1, 0] ** 2)
    np.testing.assert_allclose(out.b_ref_itrs_nT - inp.b_ref_itrs_nT, np.broadcast_to(-30.0 * m_hat, inp.b_ref_itrs_nT.shape),
                               atol=1e-9)  # nT
    d_gcrs = np.einsum("nij,j->ni", itrs_to_gcrs_matrix(inp.t_ns), -30.0 * m_hat)
    np.testing.assert_allclose(out.b_ref_gcrs_nT - inp.b_ref_gcrs_nT, d_gcrs, atol=1e-9)
    # the rotation prepare computed is the one the later stages reuse (PassInputs.itrs_to_gcrs)
    assert out.itrs_to_gcrs() is inp.gcrs_from_itrs
    np.testing.assert_array_equal(inp.gcrs_from_itrs, itrs_to_gcrs_matrix(inp.t_ns))
    np.testing.assert_array_equal(out.quality, inp.quality)
    np.testing.assert_array_equal(out.ephemeris.r_gcrs_km, inp.ephemeris.r_gcrs_km)


def test_reference_field_unchanged_where_the_ring_current_is_not_determined(good, tmp_path):
    """A ring current the field magnitude did not determine (posterior sigma near its prior) is
    not applied, nor any with ``[calibration] external_field_reference = false``; the terms survive
    a calibration.json round trip (``recon estimate`` applies the same reference as ``recon run``)."""
    import recon.pipeline as pipeline

    inp = pipeline.prepare(good / "telemetry.parquet", good / "tle.txt", good / "mission.toml")
    scalar = pipeline.calibrate_stage(inp)
    assert pipeline.with_external_field(inp, _with_ring(scalar, -30.0, False)) is inp
    mission = (good / "mission.toml").read_text() + "\n[calibration]\nexternal_field_reference = false\n"
    (tmp_path / "mission.toml").write_text(mission)
    off = pipeline.prepare(good / "telemetry.parquet", good / "tle.txt", tmp_path / "mission.toml")
    assert pipeline.with_external_field(off, _with_ring(scalar, -30.0, True)) is off
    cal = _with_ring(scalar, -30.0, True)
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps({k: v for k, v in cal.to_dict().items() if k != "covariance"}, default=float))
    loaded = pipeline.load_calibration(path)
    np.testing.assert_allclose(pipeline.with_external_field(inp, loaded).b_ref_gcrs_nT,
                               pipeline.with_external_field(inp, cal).b_ref_gcrs_nT, atol=0)


def test_external_field_modes_are_the_fitted_ring_currents_sigma_along_the_dipole_axis(good):
    """The covariance pattern of the ring current added to the reference
    (``external_field_modes_gcrs``): its 1-sigma (5 nT here) along the same GCRS dipole direction
    ``with_external_field`` adds it along, at every sample; none where no term was added."""
    import recon.pipeline as pipeline

    inp = pipeline.prepare(good / "telemetry.parquet", good / "tle.txt", good / "mission.toml")
    scalar = pipeline.calibrate_stage(inp)
    cal = _with_ring(scalar, -30.0, True)
    modes = pipeline.external_field_modes_gcrs(inp, cal)
    assert modes.shape == (1, inp.t_ns.size, 3)
    added = pipeline.with_external_field(inp, cal).b_ref_gcrs_nT - inp.b_ref_gcrs_nT  # -30 nT along m_hat
    np.testing.assert_allclose(modes[0], added * (5.0 / -30.0), atol=1e-9)  # nT
    np.testing.assert_allclose(np.linalg.norm(modes[0], axis=1), 5.0, rtol=1e-12)
    assert pipeline.external_field_modes_gcrs(inp, _with_ring(scalar, -30.0, False)) is None


@pytest.mark.parametrize("shift_s, sigma_s, observable, kept", [
    (0.10, 0.20, True, True),    # determined to time_shift_max_sigma_s = 0.25 s
    (0.50, 0.30, True, False),   # 1.7 sigma at a 0.30 s sigma: left out
    (2.04, 0.29, True, True),    # orsted 2 orbits, element set 10 km off along track: 7 sigma
    (3.00, 0.60, True, False),   # 5 sigma, but the sigma above time_shift_max_sigma_significant_s = 0.5 s
    (0.10, 0.20, False, False),  # not observable
])
def test_reference_time_shift_kept_where_determined_or_significant(shift_s, sigma_s, observable, kept):
    """The scalar fit's time shift of the reference is kept where the pass determines it to
    0.25 s, or where it is at least 4 sigma from zero at a sigma under 0.5 s (defaults)."""
    import recon.pipeline as pipeline
    from recon.calibrate import CalibrationOptions

    extra = {"external_field_nT": {pipeline.TIME_SHIFT: shift_s},
             "external_field_sigma_nT": {pipeline.TIME_SHIFT: sigma_s},
             "external_field_observable": {pipeline.TIME_SHIFT: observable}}
    cal = types.SimpleNamespace(extra=extra)
    assert pipeline._time_shift_determined(cal, CalibrationOptions()) is kept


def test_external_field_modes_include_the_kept_time_shift(good, tmp_path):
    """A kept time shift's covariance pattern is its sigma times the reference's rate along the
    orbit: 0.3 x what a 1 s shift adds, and of the size of a numerical time derivative of the
    reference (np.gradient on the ITRS samples, rotated to GCRS) to 1 %."""
    import recon.pipeline as pipeline
    from recon.frames import apply

    inp = pipeline.prepare(good / "telemetry.parquet", good / "tle.txt", good / "mission.toml")
    scalar = pipeline.calibrate_stage(inp)
    extra = {**scalar.extra, "external_field_nT": {pipeline.TIME_SHIFT: 1.0},
             "external_field_sigma_nT": {pipeline.TIME_SHIFT: 0.3},
             "external_field_observable": {pipeline.TIME_SHIFT: True}}
    cal = dataclasses.replace(scalar, extra=extra)
    modes = pipeline.external_field_modes_gcrs(inp, cal)
    assert modes.shape == (1, inp.t_ns.size, 3)
    added = pipeline.with_external_field(inp, cal).b_ref_gcrs_nT - inp.b_ref_gcrs_nT  # a 1 s shift
    np.testing.assert_allclose(modes[0], 0.3 * added, atol=1e-9)  # nT
    # kept by the fit but not applied ([calibration] external_field_reference = false): all of it
    (tmp_path / "mission.toml").write_text((good / "mission.toml").read_text()
                                           + "\n[calibration]\nexternal_field_reference = false\n")
    off = pipeline.prepare(good / "telemetry.parquet", good / "tle.txt", tmp_path / "mission.toml")
    assert pipeline.with_external_field(off, cal) is off
    np.testing.assert_allclose(pipeline.external_field_modes_gcrs(off, cal)[0], np.hypot(1.0, 0.3) * added, atol=1e-9)
    t_s = (inp.t_ns - inp.t_ns[0]) * 1e-9
    rate = apply(inp.itrs_to_gcrs(), np.gradient(inp.b_ref_itrs_nT, t_s, axis=0))  # nT/s
    inner = slice(1, -1)
    np.testing.assert_allclose(np.linalg.norm(modes[0][inner], axis=1), 0.3 * np.linalg.norm(rate[inner], axis=1),
                               rtol=0.01)


def test_external_field_modes_include_a_measured_time_shift_left_out(good, tmp_path):
    """A time shift the scalar fit measured but did not keep (``time_shift_left_out_s``: estimate
    1.2 s, sigma 0.5 s) enters the covariance as a pattern of hypot(1.2, 0.5) = 1.3 times what a
    1 s shift of the reference adds, also where no external term was added to the reference."""
    import recon.pipeline as pipeline

    inp = pipeline.prepare(good / "telemetry.parquet", good / "tle.txt", good / "mission.toml")
    scalar = pipeline.calibrate_stage(inp)
    one_s = {**scalar.extra, "external_field_nT": {pipeline.TIME_SHIFT: 1.0},
             "external_field_sigma_nT": {pipeline.TIME_SHIFT: 0.3},
             "external_field_observable": {pipeline.TIME_SHIFT: True}}
    added = pipeline.with_external_field(inp, dataclasses.replace(scalar, extra=one_s)).b_ref_gcrs_nT - inp.b_ref_gcrs_nT
    left = {**scalar.extra, "external_field_nT": {}, "external_field_sigma_nT": {}, "external_field_observable": {},
            "time_shift_left_out_s": [1.2, 0.5]}
    modes = pipeline.external_field_modes_gcrs(inp, dataclasses.replace(scalar, extra=left))
    assert modes.shape == (1, inp.t_ns.size, 3)
    np.testing.assert_allclose(modes[0], 1.3 * added, atol=1e-9)  # nT
    # a calibration.json round trip keeps it (recon estimate's covariance is recon run's)
    path = tmp_path / "calibration.json"
    cal = dataclasses.replace(scalar, extra=left)
    path.write_text(json.dumps({k: v for k, v in cal.to_dict().items() if k != "covariance"}, default=float))
    np.testing.assert_allclose(pipeline.external_field_modes_gcrs(inp, pipeline.load_calibration(path)), modes, atol=0)


@pytest.mark.parametrize("section", ["external_field = false", "internal_error_nmax = 0",
                                     "external_field = false\ninternal_error_nmax = 0"])
def test_calibration_stage_runs_with_either_reference_error_term_off(good, tmp_path, section):
    """The ring-current regressor and IGRF's own error (the consider term) are independent
    switches: with either or both off the scalar calibration runs, reports what it used, and
    the consider term only widens the sigmas (with both on, before this test, `external_field =
    false` raised a KeyError)."""
    import recon.pipeline as pipeline

    m = tmp_path / "mission.toml"
    m.write_text((good / "mission.toml").read_text() + "\n[calibration]\n" + section + "\n")
    cal = pipeline.calibrate_stage(pipeline.prepare(good / "telemetry.parquet", good / "tle.txt", m))
    assert np.all(np.isfinite(cal.gain)) and np.all(np.isfinite(cal.offset_sigma))
    assert ("reference_model_error" in cal.extra) == ("internal_error_nmax = 0" not in section)
    assert (cal.extra["external_field_nT"] == {}) == ("external_field = false" in section)
    if section == "internal_error_nmax = 0":
        full = pipeline.calibrate_stage(pipeline.prepare(good / "telemetry.parquet", good / "tle.txt",
                                                         good / "mission.toml"))
        assert np.all(full.offset_sigma >= cal.offset_sigma * (1 - 1e-9))


def test_cli_help_summaries_match_the_commands_and_import_nothing():
    """``recon --help`` lists every sub-command from COMMAND_SUMMARY without importing its module;
    each summary must equal the command's own short help (the docstring is the source)."""
    import click

    from recon.cli._commands import COMMAND_MODULES, COMMAND_SUMMARY

    assert set(COMMAND_SUMMARY) == set(COMMAND_MODULES)
    ctx = click.Context(main)
    for name in COMMAND_MODULES:
        assert COMMAND_SUMMARY[name] == main.get_command(ctx, name).get_short_help_str(limit=1000), name
    code = ("import sys; from click.testing import CliRunner; from recon.cli import main; "
            "r = CliRunner().invoke(main, ['--help']); assert r.exit_code == 0, r.output; "
            "mods = sorted(m for m in sys.modules if m.startswith('recon.cli.') and m != 'recon.cli._commands'); "
            "print(mods); print(r.output)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.splitlines()[0] == "[]", out.splitlines()[0]
    for name in COMMAND_MODULES:
        assert f"  {name} " in out


@pytest.fixture(scope="module")
def pointer_pass(tmp_path_factory) -> Path:
    """orsted seed 1, one orbit at 1 Hz: the calibration refinement re-estimates on it."""
    return _simulate(tmp_path_factory.mktemp("pointer") / "pass", scenario="orsted", seed=1, duration_s=6000.0,
                     rate_hz=1.0)


def test_pointer_estimate_from_a_state_within_its_first_consider_step(pointer_pass):
    """A re-estimate from a given state at sample 3 of a 1 Hz pointer pass (e.g. the best-determined
    one, ``best_determined_index``) computes its covariance terms: the consider runs keep every
    10th sample, and their backward run from sample 3 must still reach the pass start (it had one
    sample and raised InputError).  The reported covariance is finite on every sample."""
    import recon.pipeline as pipeline

    inp = pipeline.prepare(pointer_pass / "telemetry.parquet", pointer_pass / "tle.txt", pointer_pass / "mission.toml")
    cal = pipeline.calibrate_stage(inp)
    est = pipeline.estimate_stage(inp, cal, covariance_terms=False)
    again = pipeline.estimate_stage(inp, cal, q0=est.q_gcrs_from_body[3], w0_body_rad_s=est.w_body_rad_s[3],
                                    q0_index=3, exclude=pipeline.reestimate_exclude(est), covariance_terms=True)
    assert again.start_index == 3
    assert np.all(np.isfinite(again.attitude_cov_rad2)) and np.all(np.isfinite(again.sigma_body_deg))


# the tests of the re-estimate's adoption count estimate_stage calls and scale its residuals: without
# the restart from the best-determined state (tested on its own below), which those residuals trigger
NO_BEST_STATE = '\n[estimator]\nbest_state_restart = "off"\n'


def test_pointer_restart_from_the_best_determined_state_not_kept_unless_it_fits_better(pointer_pass, tmp_path,
                                                                                       caplog):
    """``run_pass`` on a pointer (``[estimator] best_state_restart`` auto: on): when the re-estimate
    after the refinement fits no better than 0.95 times the scalar calibration's residual, the pass
    is estimated once more from each of the first estimate's best-determined samples (the forward
    filter's, ``best_determined_index``, and the smoothed one's, over the samples it used and did
    not report disturbed), and such an estimate is kept only if it converged and fits the common
    samples 5 % better.  On this one-orbit pass neither converges (measured 2026-12-25, thirty-second
    session: they start in the last quarter, t0+4399 and t0+4436 s) and the second iteration's
    estimate is written; with "off" there is no third estimate."""
    import recon.pipeline as pipeline

    runs = {}
    for setting in ("auto", "off"):
        p = tmp_path / setting
        shutil.copytree(pointer_pass, p)
        if setting == "off":
            (p / "mission.toml").write_text((p / "mission.toml").read_text() + NO_BEST_STATE)
        calls = []
        real = pipeline.estimate_stage

        def spy(*a, **k):
            calls.append(real(*a, **k))
            return calls[-1]

        caplog.clear()
        with pytest.MonkeyPatch.context() as mp, caplog.at_level(logging.INFO, logger="recon.pipeline"):
            mp.setattr(pipeline, "estimate_stage", spy)
            res = pipeline.run_pass(p / "telemetry.parquet", p / "tle.txt", p / "mission.toml", tmp_path / f"{setting}_out")
        runs[setting] = (calls, caplog.text, res)
    calls, text, res = runs["auto"]
    first = calls[0]
    cand = first.used & ~first.disturbed
    starts = []  # the forward filter's best-determined sample, then the smoothed one's
    for k in (pipeline.best_determined_index(first.t_ns, first.sigma_filt_deg, cand, first.start_index),
              pipeline.best_determined_index(first.t_ns, first.sigma_body_deg, cand, head_s=0.0)):
        if k is not None and k != first.start_index and k not in starts:
            starts.append(k)
    assert starts and len(calls) == 2 + len(starts) and len(runs["off"][0]) == 2
    assert [c.start_index for c in calls[2:]] == starts
    assert "best-determined state (t0+" in text and ": not kept" in text
    # the written product is the second iteration's, the same as without the restart
    a_on = pq.read_table(res.attitude_path).to_pandas()
    a_off = pq.read_table(runs["off"][2].attitude_path).to_pandas()
    np.testing.assert_array_equal(a_on[["qx", "qy", "qz", "qw"]].to_numpy(), a_off[["qx", "qy", "qz", "qw"]].to_numpy())


@pytest.mark.parametrize("factor, ratio, adopted", [(1.1, None, True), (1.1, 1.0, False), (1.4, None, False),
                                                    (0.9, 1.0, True)])
def test_refined_calibration_kept_unless_its_fit_is_clearly_worse(pointer_pass, tmp_path, factor, ratio, adopted,
                                                                   caplog):
    """``run_pass`` keeps the refined calibration unless the re-estimate with it fits the data worse
    than the first estimate by more than ``[calibration] refine_reject_ratio`` (default 1.25) in
    residual RMS.  The re-estimate's residuals are set to ``factor`` times the first estimate's,
    so the comparison sees exactly that ratio."""
    import recon.pipeline as pipeline

    p = tmp_path / "pass"
    shutil.copytree(pointer_pass, p)
    m = p / "mission.toml"
    m.write_text(m.read_text() + NO_BEST_STATE)
    if ratio is not None:
        m.write_text(m.read_text() + f"\n[calibration]\nrefine_reject_ratio = {ratio}\n")
    calls = []
    real = pipeline.estimate_stage

    def spy(*a, **k):
        est = real(*a, **k)
        if calls:  # the re-estimate with the refined calibration
            est = dataclasses.replace(est, residual_body_nT=calls[0].residual_body_nT * factor)
        calls.append(est)
        return est

    pipeline_log = logging.getLogger("recon.pipeline")
    with pytest.MonkeyPatch.context() as mp, caplog.at_level(logging.INFO, logger=pipeline_log.name):
        mp.setattr(pipeline, "estimate_stage", spy)
        res = pipeline.run_pass(p / "telemetry.parquet", p / "tle.txt", p / "mission.toml", tmp_path / "out")
    assert len(calls) == 2
    kind = json.loads(res.calibration_path.read_text())["kind"]
    assert ("attitude-dependent" in kind) is adopted, kind
    assert ("refined calibration adopted" in caplog.text) is adopted
    assert ("refined calibration rejected" in caplog.text) is (not adopted)
    assert ("within [calibration] refine_reject_ratio" in caplog.text) is (adopted and factor > 1)


@pytest.mark.parametrize("setting", ["auto", "off"])
def test_second_iteration_when_the_refinement_adopts_nothing(pointer_pass, tmp_path, setting, caplog):
    """A pointer pass (``[estimator] second_iteration`` auto: on) is re-estimated once from the
    first estimate's smoothed state at its start even when the calibration refinement adopts no
    offset; the calibration stays the scalar one either way, and "off" runs one estimate."""
    import recon.pipeline as pipeline

    p = tmp_path / "pass"
    shutil.copytree(pointer_pass, p)
    m = p / "mission.toml"
    m.write_text(m.read_text() + NO_BEST_STATE + (f'second_iteration = "{setting}"\n' if setting != "auto" else ""))
    calls, results = [], []
    real = pipeline.estimate_stage

    def spy(*a, **k):
        calls.append(k)
        results.append(real(*a, **k))
        return results[-1]

    pipeline_log = logging.getLogger("recon.pipeline")
    with pytest.MonkeyPatch.context() as mp, caplog.at_level(logging.INFO, logger=pipeline_log.name):
        mp.setattr(pipeline, "estimate_stage", spy)
        mp.setattr(pipeline, "merge_refinement", lambda scalar, vec: scalar)  # the refinement adopts nothing
        res = pipeline.run_pass(p / "telemetry.parquet", p / "tle.txt", p / "mission.toml", tmp_path / "out")
    assert "attitude-dependent" not in json.loads(res.calibration_path.read_text())["kind"]
    if setting == "off":
        assert len(calls) == 1 and "second iteration" not in caplog.text
        return
    assert len(calls) == 2
    assert calls[1]["q0"] is not None and calls[1]["exclude"] is not None  # from the first estimate's state and flags
    # ... and with its initial-hypothesis alternatives, whose spread it keeps in its covariance
    first_alt, passed = results[0].alternatives(), calls[1]["alternatives"]
    assert (passed is None) if first_alt is None else (passed[:2] == first_alt[:2] and passed[2] is first_alt[2])
    assert "second iteration (same calibration) adopted" in caplog.text or \
        "second iteration (same calibration) rejected" in caplog.text


def test_reestimate_that_drops_most_samples_is_rejected(pointer_pass, tmp_path, caplog):
    """A re-estimate that uses fewer than ``REESTIMATE_MIN_USED`` (75 %) of the first estimate's
    samples is not kept, however well it fits the few samples both used (a re-estimate that
    tripped the test on most of the pass): here the re-estimate is made to use a third of them."""
    import recon.pipeline as pipeline

    p = tmp_path / "pass"
    shutil.copytree(pointer_pass, p)
    (p / "mission.toml").write_text((p / "mission.toml").read_text() + NO_BEST_STATE)
    calls = []
    real = pipeline.estimate_stage

    def spy(*a, **k):
        est = real(*a, **k)
        if calls:
            used = est.used & (np.arange(est.used.size) % 3 == 0)
            est = dataclasses.replace(est, used=used, residual_body_nT=calls[0].residual_body_nT * 0.5)
        calls.append(est)
        return est

    with pytest.MonkeyPatch.context() as mp, caplog.at_level(logging.INFO, logger="recon.pipeline"):
        mp.setattr(pipeline, "estimate_stage", spy)
        res = pipeline.run_pass(p / "telemetry.parquet", p / "tle.txt", p / "mission.toml", tmp_path / "out")
    assert len(calls) == 2
    assert "the re-estimate used" in caplog.text and " rejected: residual RMS" in caplog.text
    assert "attitude-dependent" not in json.loads(res.calibration_path.read_text())["kind"]
    assert res.summary["fraction_used"] == pytest.approx(float(calls[0].used.mean()), rel=1e-12)  # the first kept


def test_refine_reject_ratio_must_be_positive():
    from recon.calibrate import CalibrationOptions
    from recon.errors import ConfigError

    with pytest.raises(ConfigError, match="refine_reject_ratio"):
        CalibrationOptions(refine_reject_ratio=0.0)


@pytest.mark.parametrize("better, lost", [(True, False), (False, False), (True, True)])
def test_a_divergence_is_answered_by_a_restart_kept_if_it_fits_better(pointer_pass, tmp_path, better, lost, caplog,
                                                                      monkeypatch):
    """When the first estimate reports a divergence (here an injected forced-resume event at
    t0+100 s, or t0+2000 s), ``run_pass`` estimates the pass again with the filter started at the first quiet
    stretch of ``restart_quiet_s`` (1200 s for a pointer) after it, and keeps the run with the lower
    whole-pass robust NLL (here set by a stand-in score).  ``lost``: also a stretch from the pass
    start where the smoother gave no finite attitude (``mekf.LOST_DETAIL``), which runs back to
    the start whatever broke it and does not move the restart."""
    import recon.pipeline as pipeline
    from recon.mekf import LOST_DETAIL, Event, quiet_stretch_start, resolve_options

    p = pointer_pass
    resume_ns = (2000 if lost else 100) * 1_000_000_000  # with the lost stretch: a resume far from the start
    calls = []
    real = pipeline.estimate_stage

    def spy(*a, **k):
        est = real(*a, **k)
        if not calls:
            t0 = int(est.t_ns[0])
            extra = (Event("resume", t0 + resume_ns, t0 + resume_ns, "injected"),)
            if lost:
                extra = (Event("divergence", t0, t0 + 4000_000_000_000, LOST_DETAIL + ": injected"),) + extra
            est = dataclasses.replace(est, events=est.events + extra)
        calls.append((k.get("start_at"), est))
        return est

    monkeypatch.setattr(pipeline, "estimate_stage", spy)
    monkeypatch.setattr(pipeline, "whole_pass_scores", lambda passes: [4.0, 3.0] if better else [3.0, 4.0])
    with caplog.at_level(logging.INFO, logger="recon.pipeline"):
        pipeline.run_pass(p / "telemetry.parquet", p / "tle.txt", p / "mission.toml", tmp_path / "out")
    inp = pipeline.prepare(p / "telemetry.parquet", p / "tle.txt", p / "mission.toml")
    inp = pipeline.with_external_field(inp, pipeline.calibrate_stage(inp))  # as run_pass: its reference field
    opt = resolve_options(pipeline._options(pipeline.EstimatorOptions, inp.mission, "estimator"), "gravity_gradient")
    k = quiet_stretch_start(inp.t_ns, inp.b_ref_gcrs_nT, inp.ephemeris.r_gcrs_km, inp.usable, opt,
                            pipeline.geomagnetic_latitude_deg(inp),
                            after_index=int(np.searchsorted(inp.t_ns, int(inp.t_ns[0]) + resume_ns)), min_s=1200.0,
                            min_field_from_vertical_deg=opt.pointer_start_field_deg)
    k_start = quiet_stretch_start(inp.t_ns, inp.b_ref_gcrs_nT, inp.ephemeris.r_gcrs_km, inp.usable, opt,
                                  pipeline.geomagnetic_latitude_deg(inp), after_index=0, min_s=1200.0,
                                  min_field_from_vertical_deg=opt.pointer_start_field_deg)
    assert k is not None and calls[1][0] == k and (k != k_start or not lost)
    assert calls[1][1].start_index == k
    assert ("fits the whole pass better" in caplog.text) is better
    assert ("fits the pass no better" in caplog.text) is (not better)
    # the refinement then works on the estimate kept: its re-estimate starts where that one did
    if len(calls) > 2:
        assert calls[2][1].start_index == (k if better else calls[0][1].start_index)


def test_magnetic_east_is_the_dipole_east_in_gcrs():
    """``recon.pipeline.magnetic_east_gcrs`` on the shipped demo pass: unit vectors perpendicular to
    the position and to the IGRF dipole axis, both taken to GCRS with the frames module's own
    matrix (to 1e-12), pointing east (``m x r``, so a positive rotation of r about m).  Against
    the normal to the horizontal IGRF field (``B x r``, the local magnetic east) it is within 15 deg
    where the dipole dominates (|geomagnetic latitude| < 40 deg; measured 2026-12-24: 7.2 deg there,
    13.1 deg at 40-60 deg and 15.3 deg above, where IGRF's non-dipole terms turn the local
    meridian, the reason the filter takes the dipole's east)."""
    from recon.frames import apply, itrs_to_gcrs_matrix
    from recon.pipeline import _dipole_axis_itrs, geomagnetic_latitude_deg, magnetic_east_gcrs, prepare

    demo = Path(__file__).resolve().parents[1] / "data" / "demo"
    inp = prepare(demo / "telemetry.parquet", demo / "tle.txt", demo / "mission.toml")
    e = magnetic_east_gcrs(inp)
    r = inp.ephemeris.r_gcrs_km
    m = apply(itrs_to_gcrs_matrix(inp.telemetry.t_ns), np.broadcast_to(_dipole_axis_itrs(inp), r.shape))
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.sum(e * r, axis=1) / np.linalg.norm(r, axis=1), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.sum(e * m, axis=1), 0.0, atol=1e-12)
    assert np.all(np.sum(np.cross(m, r) * e, axis=1) > 0)
    local = np.cross(inp.b_ref_gcrs_nT, r)
    local /= np.linalg.norm(local, axis=1, keepdims=True)
    low = np.abs(geomagnetic_latitude_deg(inp)) < 40.0
    assert low.sum() > 100
    ang = np.degrees(np.arccos(np.clip(np.sum(local[low] * e[low], axis=1), -1, 1)))
    assert ang.max() < 15.0, ang.max()


def test_transverse_moments_in_the_summary_and_the_switch_off(cli_run, good, tmp_path):
    """The `good` pass (freja seed 3, 300 s at 4 Hz; mission moments 118.97 / 130.12 kg m^2 on the
    transverse axes, the simulator's 118 / 131): ``recon run`` fits the transverse moments, estimates
    with them and records both in summary.json (measured 2026-12-25: 118.11 / 131.08 kg m^2, shift
    1.29 +- 0.32 kg m^2 formal); with ``[estimator] transverse_inertia_fit = "off"`` the mission's
    moments are used and no fit is recorded."""
    proc, out = cli_run
    summary = json.loads((out / "summary.json").read_text())
    fit = summary["transverse_inertia_fit"]
    assert fit is not None and summary["inertia_kgm2"] == fit["fitted_inertia_kgm2"]
    got = fit["fitted_inertia_kgm2"]
    assert abs((got[1] - got[0]) - 13.0) < 0.5, got  # the truth's difference, 131 - 118 kg m^2
    assert fit["shift_kgm2"] / fit["sigma_kgm2"] >= 3.0
    p = _copy_pass(good, tmp_path / "off")
    (p / "mission.toml").write_text((p / "mission.toml").read_text() + '\n[estimator]\ntransverse_inertia_fit = "off"\n')
    _run_ok(p, tmp_path / "off_out")
    off = json.loads((tmp_path / "off_out" / "summary.json").read_text())
    assert off["transverse_inertia_fit"] is None
    assert off["inertia_kgm2"] == fit["mission_inertia_kgm2"]


def test_transverse_moments_used_only_when_significant(good, monkeypatch):
    """``with_transverse_inertia``: a fit below ``[estimator] transverse_inertia_significance`` (3
    formal sigma) keeps the PassInputs as they are; one above it changes the moments the estimator
    uses (``PassInputs.inertia_kgm2``) and leaves the mission itself as given; a pointer is not
    fitted."""
    from recon import pipeline
    from recon.inertia_fit import TransverseInertiaFit

    inp = pipeline.prepare(good / "telemetry.parquet", good / "tle.txt", good / "mission.toml")
    prior = inp.mission.inertia
    fitted = prior + np.array([-0.5, 0.5, 0.0])
    u = np.array([-1.0, 1.0, 0.0]) / np.sqrt(2.0)

    def fake(significance):
        shift = float(np.hypot(0.5, 0.5))
        return TransverseInertiaFit(fitted, prior, u, shift, shift / significance, 10.0, ((0, 100),), 9)

    monkeypatch.setattr(pipeline, "transverse_inertia_stage", lambda *a: fake(2.9))
    assert pipeline.with_transverse_inertia(inp, None, None) is inp
    monkeypatch.setattr(pipeline, "transverse_inertia_stage", lambda *a: fake(3.1))
    out = pipeline.with_transverse_inertia(inp, None, None)
    np.testing.assert_allclose(out.inertia_kgm2, fitted)
    np.testing.assert_allclose(out.mission.inertia, prior)
    monkeypatch.undo()
    pointer = dataclasses.replace(inp, mission=dataclasses.replace(inp.mission, kind="gravity_gradient"))
    assert pipeline.transverse_inertia_stage(pointer, None, None) is None


def test_inertia_state_recentred_while_it_moves_significantly(good, monkeypatch):
    """``estimate_with_inertia_recentred``: while the random-constant inertia state's estimate lies
    at least ``min_sigma`` (default ``[estimator] inertia_recentre_sigma``, 0.5) prior sigmas from the
    moment the estimate ran with, the pass is estimated again with the moment replaced (``PassInputs.inertia_kgm2``; the
    mission itself as given), up to ``RECENTRE_ROUNDS`` (3) times; a re-estimate that did not
    converge is not kept; the spinner's state (reset at eclipse transitions) is not re-centred."""
    from recon import pipeline

    inp = pipeline.prepare(good / "telemetry.parquet", good / "tle.txt", good / "mission.toml")
    prior = inp.mission.inertia.copy()
    log = []

    def run(shifts, converged=None, min_sigma=None):
        log.clear()
        converged = converged or [True] * 4

        def stage(inp_, est, rounds=1):
            new = inp_.inertia_kgm2.copy()
            new[1] += shifts[rounds - 1]
            log.append(("stage", rounds, est))
            return pipeline.InertiaRecentre(inp_.inertia_kgm2.copy(), new, 1, shifts[rounds - 1], 0.5, 5.0, rounds)

        def again(inp_, est):
            log.append(("estimate", est + 1, float(inp_.inertia_kgm2[1])))
            return types.SimpleNamespace(converged_ns=1 if converged[est] else None, n=est + 1)

        monkeypatch.setattr(pipeline, "inertia_recentre_stage", stage)
        out, est = pipeline.estimate_with_inertia_recentred(inp, 0, lambda i, e: again(i, e if e == 0 else e.n),
                                                            min_sigma)
        return out, est

    out, est = run([2.45, 0.3])
    assert out is inp and est == 0 and log == [("stage", 1, 0)]  # 0.49 prior sigma: kept
    out, est = run([9.9, 0.3], min_sigma=2.0)
    assert out is inp and est == 0  # 1.98 prior sigma against recon run's 2 for a whole re-estimate
    out, est = run([-14.0, -2.4])
    assert [e[0] for e in log] == ["stage", "estimate", "stage"]
    np.testing.assert_allclose(out.inertia_kgm2, prior + [0.0, -14.0, 0.0])
    np.testing.assert_allclose(out.mission.inertia, prior)
    assert out.inertia_recentre.rounds == 1 and est.n == 1
    out, est = run([-14.0, 12.0, 11.0, 10.0])
    assert [e[0] for e in log].count("estimate") == pipeline.RECENTRE_ROUNDS == 3
    np.testing.assert_allclose(out.inertia_kgm2[1], prior[1] - 14.0 + 12.0 + 11.0)
    assert out.inertia_recentre.rounds == 3  # numbered from the re-centring the inputs carry
    out, est = run([-14.0, 12.0], converged=[True, False])
    np.testing.assert_allclose(out.inertia_kgm2[1], prior[1] - 14.0)  # the second re-estimate is not kept
    assert est.n == 1
    monkeypatch.undo()
    assert inp.mission.kind == "spinner"
    assert pipeline.inertia_recentre_stage(inp, pipeline.estimate_stage(inp, pipeline.calibrate_stage(inp))) is None


def test_best_determined_index_is_the_smallest_filtered_sigma_between_head_and_tail():
    """``best_determined_index``: the used sample with the smallest norm of the forward filter's
    attitude sigma about the body axes, at least ``BEST_STATE_HEAD_S`` (600 s) after the filter's
    start sample (a bank start collapses its covariance on its first updates; before the start is
    the run backward in time, whose covariance starts from the smoothed one) and
    ``BEST_STATE_TAIL_S`` (600 s) before the pass end (the forward run from it needs data to settle
    on); None without such a sample."""
    from recon.pipeline import BEST_STATE_HEAD_S, BEST_STATE_TAIL_S, best_determined_index

    t_ns = np.arange(3600, dtype=np.int64) * 1_000_000_000  # 1 Hz, 1 h
    sig = np.full((3600, 3), 2.0)
    sig[:, 2] = np.linspace(20.0, 1.0, 3600)  # yaw settles over the pass
    used = np.ones(3600, bool)
    assert BEST_STATE_TAIL_S == 600.0 and BEST_STATE_HEAD_S == 600.0
    assert best_determined_index(t_ns, sig, used) == 2999  # the last sample 600 s before the end (3599 s)
    sig[1200, :] = [0.1, 0.1, 0.1]
    assert best_determined_index(t_ns, sig, used) == 1200
    used[1200] = False  # a sample the estimate did not use is no start
    assert best_determined_index(t_ns, sig, used) == 2999
    sig[2000, 0] = np.nan
    sig[2000, 1:] = 0.0  # NaN sigma: not a candidate
    assert best_determined_index(t_ns, sig, used) == 2999
    assert best_determined_index(t_ns, sig, used, tail_s=0.0) == 3599
    assert best_determined_index(t_ns, sig, np.zeros(3600, bool)) is None
    # the filter started at 1000 s: samples before 1600 s are not candidates
    sig[300, :] = sig[1500, :] = [0.05, 0.05, 0.05]
    assert best_determined_index(t_ns, sig, used, start_index=1000) == 2999
    assert best_determined_index(t_ns, sig, used, start_index=900) == 1500
    assert best_determined_index(t_ns, sig, used) == 1500  # from the pass start: 600 s on
    assert best_determined_index(t_ns, sig, used, start_index=3000) is None  # 600 s later is the tail


def test_transverse_moments_fitted_again_after_a_fit_from_a_poor_estimate(good, monkeypatch):
    """``estimate_with_transverse_inertia``: a fit adopted from a poor estimate (not converged, or
    using under half of the usable samples) is followed by another from the re-estimate, until a
    fit starts from a good estimate, one is not adopted, or ``FIT_ROUNDS`` (3) fits are made; each
    adopted fit is followed by one re-estimate, and the rounds are numbered."""
    from recon import pipeline

    inp = pipeline.prepare(good / "telemetry.parquet", good / "tle.txt", good / "mission.toml")
    log = []

    def run(poor, adopt):
        log.clear()
        state = {"est": 0}
        monkeypatch.setattr(pipeline, "_poor_estimate", lambda inp_, cal, est: poor[est])

        def fit(inp_, est, cal, rounds=1):
            log.append(("fit", rounds, est))
            return dataclasses.replace(inp_) if adopt[rounds - 1] else inp_

        def again(inp_, est):
            state["est"] += 1
            log.append(("estimate", state["est"]))
            return state["est"]

        monkeypatch.setattr(pipeline, "with_transverse_inertia", fit)
        return pipeline.estimate_with_transverse_inertia(inp, 0, None, again)

    run([True, False], [True, True, True])
    assert log == [("fit", 1, 0), ("estimate", 1), ("fit", 2, 1), ("estimate", 2)]
    run([False], [True, True, True])
    assert log == [("fit", 1, 0), ("estimate", 1)]
    run([True, True, True, True], [True, True, True])
    assert [e for e in log if e[0] == "fit"] == [("fit", 1, 0), ("fit", 2, 1), ("fit", 3, 2)]
    assert pipeline.FIT_ROUNDS == 3 and log[-1] == ("estimate", 3)
    run([True, True], [True, False, True])
    assert log == [("fit", 1, 0), ("estimate", 1), ("fit", 2, 1)]
    out, est = run([True], [False, True, True])
    assert log == [("fit", 1, 0)] and out is inp and est == 0
