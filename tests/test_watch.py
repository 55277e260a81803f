"""recon watch: completion by marker or stable size, durable ledger, SIGKILL mid-pass and restart."""

from __future__ import annotations

import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import RUNNER, cli_env, have_pipeline, snapshot

from recon.batch import ledger_path
from recon.io.dataset import attitude_dataset, attitude_files
from recon.ledger import Ledger
from recon.watch import CompletionTracker, watch

RECON = [str(Path(sys.executable).parent / "recon")]


def _rows(folders) -> int:
    import pyarrow.parquet as pq

    return sum(pq.read_metadata(Path(f) / "telemetry.parquet").num_rows for f in folders)


def _inbox(tmp_path, pass_templates, names=("p1", "p2", "p3"), marker=True) -> Path:
    ib = tmp_path / "inbox"
    ib.mkdir()
    for n in names:
        shutil.copytree(pass_templates[n], ib / n)
        _age(ib / n, 0)  # as if just downlinked (copytree keeps the templates' old mtimes)
        if marker:
            (ib / n / "PASS_COMPLETE").touch()
    return ib


def _age(folder: Path, seconds: float) -> None:
    t = time.time() - seconds
    for p in folder.rglob("*"):
        os.utime(p, (t, t))


def test_completion_by_marker_and_by_stable_size(tmp_path, pass_templates):
    ib = _inbox(tmp_path, pass_templates, marker=False)
    tr = CompletionTracker(marker="PASS_COMPLETE", settle_s=30.0)
    now = time.time()
    assert not tr.complete(ib / "p1", now)               # just written
    (ib / "p1" / "PASS_COMPLETE").touch()
    assert tr.complete(ib / "p1", now)                   # marker
    _age(ib / "p2", 60)
    assert tr.complete(ib / "p2", now)                   # unchanged for longer than settle (restart-safe)
    assert not tr.complete(ib / "p3", now)
    assert not tr.complete(ib / "p3", now + 10)
    with (ib / "p3" / "telemetry.parquet").open("ab") as fh:  # still growing: the clock restarts
        fh.write(b"\0")
    assert not tr.complete(ib / "p3", now + 29)
    assert tr.complete(ib / "p3", now + 60)
    (ib / "p2" / "tle.txt").unlink()                     # stable but an input is missing
    assert not CompletionTracker(settle_s=0.0).complete(ib / "p2", now)
    assert not CompletionTracker(require_marker=True, settle_s=0.0).complete(ib / "p3", now + 100)


def test_once_processes_only_complete_passes(tmp_path, pass_templates):
    ib = _inbox(tmp_path, pass_templates, marker=False)
    (ib / "p1" / "PASS_COMPLETE").touch()
    _age(ib / "p2", 120)
    out = tmp_path / "out"
    rep = watch(ib, out, once=True, settle_s=30.0, runner=RUNNER)
    assert sorted(rep.processed) == ["p1", "p2"] and rep.ok
    assert attitude_dataset(out).to_table().num_rows == _rows([ib / "p1", ib / "p2"])


def test_loop_picks_up_a_pass_that_arrives_later(tmp_path, pass_templates):
    ib = _inbox(tmp_path, pass_templates, names=("p1",))
    out = tmp_path / "out"
    calls = []

    def arrive() -> bool:
        calls.append(1)
        if len(calls) == 1:  # downlink of p2 lands between two scans
            shutil.copytree(pass_templates["p2"], ib / "p2")
            (ib / "p2" / "PASS_COMPLETE").touch()
        return False

    rep = watch(ib, out, interval_s=0.05, max_cycles=3, stop=arrive, runner=RUNNER)
    assert rep.processed == ["p1", "p2"] and rep.cycles == 3
    with Ledger(ledger_path(out)) as led:
        assert [r.state for r in led.all()] == ["done", "done"]


def test_failed_pass_waits_for_backoff(tmp_path, pass_templates, monkeypatch):
    ib = _inbox(tmp_path, pass_templates, names=("p1",))
    out = tmp_path / "out"
    monkeypatch.setenv("RECON_TEST_FAIL_PASS", "p1")
    rep = watch(ib, out, interval_s=0.05, max_cycles=3, retry_delay_s=3600, runner=RUNNER)
    assert "p1" in rep.failed
    with Ledger(ledger_path(out)) as led:
        assert led.get("p1").attempts == 1                 # not retried inside the back-off window
    monkeypatch.delenv("RECON_TEST_FAIL_PASS")
    rep = watch(ib, out, once=True, runner=RUNNER)         # --once ignores the back-off
    assert rep.processed == ["p1"] and rep.ok


def _ledger_states(out: Path) -> dict[str, str]:
    p = ledger_path(out)
    if not p.exists():
        return {}
    try:
        con = sqlite3.connect(f"file:{p}?mode=ro", uri=True, timeout=5)
        try:
            return dict(con.execute("SELECT pass_id, state FROM passes").fetchall())
        finally:
            con.close()
    except sqlite3.Error:
        return {}


def _kill_mid_pass_and_restart(tmp_path, ib: Path, runner_args: list[str], env: dict, timeout_s: float,
                               after_done: int = 1):
    out = tmp_path / "out"
    cmd = RECON + ["watch", str(ib), "--out", str(out), "--interval", "0.2"] + runner_args
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env,
                            start_new_session=True)
    killed_while = None
    t_end = time.monotonic() + timeout_s
    try:
        while time.monotonic() < t_end:
            st = _ledger_states(out)
            # kill once `after_done` passes are done and the next one is in the middle of its work
            if list(st.values()).count("done") >= after_done and "running" in st.values():
                killed_while = {k for k, v in st.items() if v == "running"}
                os.killpg(proc.pid, signal.SIGKILL)
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None and killed_while is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    assert killed_while, f"watch never reached a running pass: {proc.stderr.read().decode()[-2000:]}"
    assert proc.returncode == -signal.SIGKILL
    st = _ledger_states(out)
    assert {k for k, v in st.items() if v == "running"} == killed_while  # the kill left it mid-pass
    # restart: finishes the work
    r = subprocess.run(RECON + ["watch", str(ib), "--out", str(out), "--once"] + runner_args,
                       capture_output=True, text=True, env={k: v for k, v in env.items()
                                                            if k != "RECON_TEST_RUNNER_SLEEP_S"}, timeout=600)
    assert r.returncode == 0, r.stderr
    return out, killed_while


@pytest.mark.slow
def test_sigkill_mid_pass_then_restart_loses_and_duplicates_nothing(tmp_path, pass_templates):
    ib = _inbox(tmp_path, pass_templates)
    out, killed = _kill_mid_pass_and_restart(tmp_path, ib, ["--runner", RUNNER],
                                             cli_env(RECON_TEST_RUNNER_SLEEP_S="1.5"), timeout_s=60)
    names = ["p1", "p2", "p3"]
    with Ledger(ledger_path(out)) as led:
        recs = {r.pass_id: r for r in led.all()}
        assert {k: r.state for k, r in recs.items()} == dict.fromkeys(names, "done")
        for pid in killed:
            hist = [h[2] for h in led.history(pid)]
            assert hist.count("done") == 1 and hist.count("running") == 2
            assert any("interrupted" in (h[3] or "") for h in led.history(pid))
        for pid in set(names) - killed:
            assert [h[2] for h in led.history(pid)].count("running") <= 1
    # exactly one published partition per pass, every sample once, no temporary leftovers
    files = attitude_files(out)
    assert sorted(f.parent.name for f in files) == [f"pass={n}" for n in names]
    t = attitude_dataset(out).to_table()
    assert t.num_rows == _rows([ib / n for n in names])
    assert len(set(zip(t.column("pass").to_pylist(), t.column("time").cast("int64").to_pylist()))) == t.num_rows
    assert not list(out.rglob(".tmp-*"))
    assert not (out / ".recon" / "staging").exists() or not any((out / ".recon" / "staging").iterdir())
    # and a further restart has nothing to do
    before = snapshot(out)
    r = subprocess.run(RECON + ["watch", str(ib), "--out", str(out), "--once", "--runner", RUNNER],
                       capture_output=True, text=True, env=cli_env(), timeout=120)
    assert r.returncode == 0 and snapshot(out) == before


@pytest.mark.slow
@pytest.mark.skipif(not have_pipeline(), reason="recon.pipeline.run_pass not written yet")
def test_real_pipeline_sigkill_and_restart(tmp_path, pass_templates):
    ib = _inbox(tmp_path, pass_templates, names=("p1", "p2"))
    # real passes take ~0.3 s once warm: kill during the first one (imports + first pass)
    out, killed = _kill_mid_pass_and_restart(tmp_path, ib, [], dict(os.environ), timeout_s=300, after_done=0)
    with Ledger(ledger_path(out)) as led:
        assert [r.state for r in led.all()] == ["done"] * 2
        for pid in killed:
            assert [h[2] for h in led.history(pid)].count("done") == 1
    assert sorted(f.parent.name for f in attitude_files(out)) == ["pass=p1", "pass=p2"]
    assert attitude_dataset(out).to_table().num_rows == _rows([ib / n for n in ("p1", "p2")])


def test_sigterm_stops_cleanly(tmp_path, pass_templates):
    ib = _inbox(tmp_path, pass_templates, names=("p1",))
    out = tmp_path / "out"
    proc = subprocess.Popen(RECON + ["watch", str(ib), "--out", str(out), "--interval", "0.2", "--runner", RUNNER],
                            stderr=subprocess.PIPE, env=cli_env(), start_new_session=True)
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end and _ledger_states(out).get("p1") != "done":
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 0
    assert _ledger_states(out) == {"p1": "done"}
    import json

    r = subprocess.run(RECON + ["watch", str(ib), "--out", str(out), "--status"], capture_output=True, text=True,
                       timeout=60)
    assert json.loads(r.stdout)["counts"]["done"] == 1


def test_settled_passes_are_not_rehashed_every_scan(tmp_path, pass_templates, monkeypatch):
    import recon.batch as B

    ib = _inbox(tmp_path, pass_templates, names=("p1", "p2"))
    calls = []
    real = B.input_hashes
    monkeypatch.setattr(B, "input_hashes", lambda spec, eop=None: calls.append(spec.pass_id) or real(spec, eop))
    watch(ib, tmp_path / "out", interval_s=0.02, max_cycles=5, runner=RUNNER)
    assert sorted(calls) == ["p1", "p2"]                   # hashed once, not on each of 5 scans
    (ib / "p2" / "mission.toml").write_text((ib / "p2" / "mission.toml").read_text() + "\n# edited\n")
    rep = watch(ib, tmp_path / "out", interval_s=0.02, max_cycles=2, runner=RUNNER)
    assert rep.processed == ["p2"]                         # a new process re-checks all, redoes the edited one


def test_status_reads_records_still_in_the_write_ahead_log(tmp_path):
    """``ledger_summary`` (``recon watch --status``) sees what a writer committed but has not yet
    checkpointed into the database file (its connection still open, as a runner's can be right
    after the watch stops; an immutable read printed an empty ledger then), and a cleanly closed
    ledger is still read without writing anything."""
    from recon.watch import ledger_summary

    lp = ledger_path(tmp_path)
    writer = Ledger(lp)
    writer.db.execute("PRAGMA wal_autocheckpoint=0")  # keep every commit in the WAL
    writer.enqueue("p1", "src", "k1", {"telemetry": "h"}, "r")
    writer.start("p1")
    writer.finish("p1", "pass=p1", {}, {})
    wal = lp.with_name(lp.name + "-wal")
    assert wal.stat().st_size > 0
    try:
        assert ledger_summary(tmp_path)["counts"]["done"] == 1
    finally:
        writer.close()
    assert not wal.exists() or wal.stat().st_size == 0  # the last close checkpointed it
    before = {p.name: p.stat().st_mtime_ns for p in lp.parent.iterdir()}
    assert ledger_summary(tmp_path)["counts"]["done"] == 1
    assert {p.name: p.stat().st_mtime_ns for p in lp.parent.iterdir()} == before
