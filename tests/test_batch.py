"""recon batch: idempotent re-runs, a corrupt pass among good ones, retries, manifests, recovery.

Mechanism tests use ``conftest.mechanism_runner`` (real telemetry in, contract products out);
the end-to-end tests use the real ``recon.pipeline.run_pass`` once it exists.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import RUNNER, cli_env, have_pipeline, snapshot

from recon.batch import discover_passes, ledger_path, run_batch
from recon.io.dataset import attitude_dataset
from recon.ledger import Ledger
from recon.recipe import load_recipe

RECON = [str(Path(sys.executable).parent / "recon")]


def _rows(passes: Path, names) -> int:
    import pyarrow.parquet as pq

    return sum(pq.read_metadata(passes / n / "telemetry.parquet").num_rows for n in names)


def test_second_run_does_no_work_and_changes_no_file(passes_dir, tmp_path):
    out = tmp_path / "out"
    rep = run_batch(passes_dir, out, workers=1, runner=RUNNER)
    assert sorted(rep.processed) == ["p1", "p2", "p3"]
    assert list(rep.failed) == ["bad"] and "TelemetryError" in rep.failed["bad"]
    assert attitude_dataset(out).to_table().num_rows == _rows(passes_dir, ["p1", "p2", "p3"])
    before = snapshot(out)
    assert any(k.endswith("ledger.sqlite") for k in before)
    rep2 = run_batch(passes_dir, out, workers=1, runner=RUNNER)
    assert rep2.processed == [] and sorted(rep2.skipped) == ["p1", "p2", "p3"]
    assert list(rep2.failed) == ["bad"] and "not retried" in rep2.failed["bad"]
    assert snapshot(out) == before  # same files, sizes, mtimes and hashes: ledger included
    with Ledger(ledger_path(out)) as led:
        assert {r.pass_id: (r.state, r.attempts) for r in led.all()} == \
            {"p1": ("done", 1), "p2": ("done", 1), "p3": ("done", 1), "bad": ("failed", 1)}
        assert led.get("bad").permanent


def test_cli_corrupt_pass_named_and_others_processed_twice(passes_dir, tmp_path):
    out = tmp_path / "out"
    cmd = RECON + ["batch", str(passes_dir), "--out", str(out), "--workers", "2", "--runner", RUNNER]
    r1 = subprocess.run(cmd, capture_output=True, text=True, env=cli_env(), timeout=120)
    assert r1.returncode == 1, r1.stderr
    fail_lines = [ln for ln in r1.stderr.splitlines() if "failed:" in ln]
    assert fail_lines and all(" bad " in ln for ln in fail_lines), r1.stderr
    assert "3 processed" in r1.stderr and "1 failed" in r1.stderr
    n = attitude_dataset(out).to_table().num_rows
    assert n == _rows(passes_dir, ["p1", "p2", "p3"])
    before = snapshot(out)
    cmd = cmd[:-4] + ["--runner", RUNNER]  # default workers from here on
    r2 = subprocess.run(cmd, capture_output=True, text=True, env=cli_env(), timeout=120)
    assert r2.returncode == 1
    assert "bad" in r2.stderr and "0 processed, 3 up to date, 1 failed" in r2.stderr
    assert snapshot(out) == before
    # all good -> exit 0, JSON lines on stderr with --log-json
    shutil.rmtree(passes_dir / "bad")
    r3 = subprocess.run(cmd + ["--log-json"], capture_output=True, text=True, env=cli_env(), timeout=120)
    assert r3.returncode == 0, r3.stderr
    import json

    last = json.loads(r3.stderr.strip().splitlines()[-1])
    assert last["level"] == "info" and last["batch"]["skipped"] == ["p1", "p2", "p3"]


def test_changed_inputs_and_recipe_are_reprocessed(passes_dir, tmp_path):
    out = tmp_path / "out"
    shutil.rmtree(passes_dir / "bad")
    run_batch(passes_dir, out, workers=1, runner=RUNNER)
    with (passes_dir / "p2" / "mission.toml").open("a") as fh:
        fh.write("\n# edited by an operator\n")
    rep = run_batch(passes_dir, out, workers=1, runner=RUNNER)
    assert rep.processed == ["p2"] and sorted(rep.skipped) == ["p1", "p3"]
    rep = run_batch(passes_dir, out, workers=1, runner=RUNNER, recipe=load_recipe("demo"))
    assert sorted(rep.processed) == ["p1", "p2", "p3"]
    # the demo recipe asks for a report: it is published with the pass
    assert len(list(out.rglob("report/summary.md"))) == 3
    assert attitude_dataset(out).to_table().num_rows == _rows(passes_dir, ["p1", "p2", "p3"])


def test_transient_failure_is_retried_next_run(passes_dir, tmp_path, monkeypatch):
    out = tmp_path / "out"
    shutil.rmtree(passes_dir / "bad")
    monkeypatch.setenv("RECON_TEST_FAIL_PASS", "p3")
    rep = run_batch(passes_dir, out, workers=1, runner=RUNNER)
    assert list(rep.failed) == ["p3"] and "injected transient failure" in rep.failed["p3"]
    monkeypatch.delenv("RECON_TEST_FAIL_PASS")
    rep = run_batch(passes_dir, out, workers=1, runner=RUNNER)
    assert rep.processed == ["p3"] and rep.ok
    with Ledger(ledger_path(out)) as led:
        assert [h[2] for h in led.history("p3")] == ["queued", "running", "failed", "queued", "running", "done"]
        assert led.get("p3").attempts == 2


def test_max_attempts_stops_retries(passes_dir, tmp_path, monkeypatch):
    out = tmp_path / "out"
    monkeypatch.setenv("RECON_TEST_FAIL_PASS", "p1")
    for _ in range(3):
        run_batch([passes_dir / "p1"], out, workers=1, runner=RUNNER, max_attempts=2)
    with Ledger(ledger_path(out)) as led:
        assert led.get("p1").attempts == 2


def test_manifests_and_missing_inputs(passes_dir, tmp_path):
    m = passes_dir / "manifest.txt"
    m.write_text("# tonight's passes\np1\np3\n")
    assert [s.pass_id for s in discover_passes(m)] == ["p1", "p3"]
    c = tmp_path / "m.csv"
    c.write_text(f"pass_id,telemetry,tle,mission\nx,{passes_dir}/p2/telemetry.parquet,{passes_dir}/p2/tle.txt,"
                 f"{passes_dir}/p2/mission.toml\n")
    (spec,) = discover_passes(c)
    assert spec.pass_id == "x" and spec.tle.endswith("p2/tle.txt")
    (passes_dir / "p2" / "tle.txt").unlink()
    rep = run_batch([passes_dir / "p2", passes_dir / "p1"], tmp_path / "out", workers=1, runner=RUNNER)
    assert rep.processed == ["p1"]
    assert "missing tle.txt" in rep.failed["p2"]


def test_interrupted_run_is_recovered(passes_dir, tmp_path):
    out = tmp_path / "out"
    shutil.rmtree(passes_dir / "bad")
    run_batch(passes_dir, out, workers=1, runner=RUNNER)
    # simulate a SIGKILL mid-pass: a 'running' row and a half-built staging folder
    with Ledger(ledger_path(out)) as led:
        led.db.execute("UPDATE passes SET state = 'running' WHERE pass_id = 'p2'")
    junk = out / ".recon" / "staging" / "p2-deadbeef0000"
    junk.mkdir(parents=True)
    (junk / "attitude.parquet").write_bytes(b"half")
    rep = run_batch(passes_dir, out, workers=1, runner=RUNNER)
    assert rep.processed == ["p2"]
    assert not junk.exists()
    assert attitude_dataset(out).to_table().num_rows == _rows(passes_dir, ["p1", "p2", "p3"])
    with Ledger(ledger_path(out)) as led:
        assert [h[2] for h in led.history("p2")][-4:] == ["queued", "queued", "running", "done"]
        assert "interrupted" in led.history("p2")[-4][3]


@pytest.mark.slow
@pytest.mark.skipif(not have_pipeline(), reason="recon.pipeline.run_pass not written yet")
def test_real_pipeline_batch_twice(passes_dir, tmp_path):
    out = tmp_path / "out"
    cmd = RECON + ["batch", str(passes_dir), "--out", str(out), "--workers", "2"]
    r1 = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r1.returncode == 1 and "bad" in r1.stderr, r1.stderr
    t = attitude_dataset(out).to_table()
    assert t.num_rows == _rows(passes_dir, ["p1", "p2", "p3"])
    before = snapshot(out)
    r2 = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r2.returncode == 1 and "bad" in r2.stderr
    assert snapshot(out) == before




def test_out_inside_passes_and_single_pass_folder(passes_dir, pass_templates, tmp_path):
    shutil.rmtree(passes_dir / "bad")
    rep = run_batch(passes_dir, passes_dir / "products", workers=1, runner=RUNNER)
    assert sorted(rep.processed) == ["p1", "p2", "p3"] and rep.ok  # the output folder is not a pass
    rep = run_batch(pass_templates["p1"], tmp_path / "one", workers=1, runner=RUNNER)
    assert rep.processed == ["p1"]


def test_logging_json_lines_and_progress_only_on_a_tty():
    import io
    import json
    import logging

    from recon.logsetup import ProgressBar, make_progress, setup_logging

    buf = io.StringIO()
    log = setup_logging(log_json=True, stream=buf)
    logging.getLogger("recon.batch").error("pass %s failed: %s", "bad", "TelemetryError", extra={"pass_id": "bad"})
    logging.getLogger("recon.batch").debug("hidden")
    (line,) = buf.getvalue().splitlines()
    d = json.loads(line)
    assert (d["level"], d["logger"], d["msg"], d["pass_id"]) == ("error", "recon.batch", "pass bad failed: TelemetryError", "bad")
    assert d["ts"].endswith("+00:00")
    setup_logging(quiet=True, stream=buf)
    assert log.getEffectiveLevel() == logging.WARNING

    class Tty(io.StringIO):
        def isatty(self):
            return True

    assert make_progress(stream=io.StringIO()) is None            # not a terminal: no bar
    assert make_progress(stream=Tty(), quiet=True) is None
    assert make_progress(stream=Tty(), log_json=True) is None
    tty = Tty()
    bar = make_progress(stream=tty)
    assert isinstance(bar, ProgressBar)
    bar(3, 3, "p3")
    assert "3/3" in tty.getvalue() and tty.getvalue().endswith("\n")
    setup_logging()


@pytest.mark.slow
@pytest.mark.skipif(not have_pipeline(), reason="recon.pipeline.run_pass not written yet")
def test_real_pipeline_products_round_trip(pass_templates, tmp_path):
    """Every product of a real pass read back: attitude (contract), events, calibration, AEM, report."""
    import json

    import numpy as np
    import pyarrow.parquet as pq

    from recon.io.aem import read_aem, to_q_gcrs_from_body
    from recon.io.atomic import read_provenance
    from recon.products import EVENTS_SCHEMA, read_attitude, read_events

    rep = run_batch([pass_templates["p1"]], tmp_path / "out", workers=1, recipe=load_recipe("freja"))
    assert rep.ok, rep.failed
    part = tmp_path / "out" / rep.outcomes["p1"].partition
    att, prov = read_attitude(part / "attitude.parquet")
    n = pq.read_metadata(pass_templates["p1"] / "telemetry.parquet").num_rows
    assert att.t_ns.size == n and np.all(att.q_gcrs_from_body[:, 3] >= 0)
    assert prov["recon:recipe_hash"] == load_recipe("freja").hash
    assert set(prov["recon:input_hashes"]) >= {"telemetry", "tle", "mission"}
    assert pq.read_schema(part / "events.parquet").equals(EVENTS_SCHEMA, check_metadata=False)
    read_events(part / "events.parquet")
    assert read_provenance(part / "events.parquet")["recon:version"]
    cal = json.loads((part / "calibration.json").read_text())
    assert np.asarray(cal["gain_nT_per_unit"]).shape == (3, 3) and len(cal["offset_sigma_units"]) == 3
    segs = read_aem(part / "attitude.aem").segments
    q_aem = np.concatenate([to_q_gcrs_from_body(s) for s in segs])
    ok = np.all(np.isfinite(att.q_gcrs_from_body), axis=1)
    np.testing.assert_allclose(q_aem, att.q_gcrs_from_body[ok], atol=2e-15)
    assert (part / "report" / "summary.md").is_file() and (part / "report" / "spin_axis.png").is_file()
    manifest = json.loads((part / "pass.json").read_text())
    assert manifest["products"].keys() >= {"attitude.parquet", "events.parquet", "calibration.json", "attitude.aem"}
