"""The ``recon`` console script (``recon.cli:entry``): it ends the process without the
interpreter's teardown, so check that nothing a user relies on at exit is lost: the exit status,
output written to a pipe, the log, and ``atexit`` handlers."""

from __future__ import annotations

import subprocess
import sys

from recon import __version__
from recon.cli import main


def _entry(*args: str, prelude: str = "") -> subprocess.CompletedProcess:
    code = f"import sys\n{prelude}\nfrom recon.cli import entry\nsys.argv[:] = ['recon', *{list(args)!r}]\nentry()\n"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def test_entry_exit_status_and_output():
    ok = _entry("--version")
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.strip() == f"recon, version {__version__}"
    bad = _entry("no-such-command")
    assert bad.returncode == 2
    assert "No such command 'no-such-command'" in bad.stderr


def test_entry_reports_recon_errors_with_status_2(tmp_path):
    (tmp_path / "tle.txt").write_text("not a TLE\n")
    (tmp_path / "mission.toml").write_text("")
    proc = _entry("run", str(tmp_path / "missing.parquet"), "--tle", str(tmp_path / "tle.txt"),
                  "--mission", str(tmp_path / "mission.toml"), "--out", str(tmp_path / "out"))
    assert proc.returncode == 2
    assert proc.stderr.strip()  # click's usage error: the telemetry file does not exist


def test_entry_flushes_piped_output_in_full():
    """``recon --help`` through a pipe (block-buffered stdout): every line arrives."""
    proc = _entry("--help")
    assert proc.returncode == 0
    assert proc.stdout.startswith("Usage: recon [OPTIONS] COMMAND")
    listed = {ln.split()[0] for ln in proc.stdout.split("Commands:")[1].splitlines() if ln.strip()}
    assert listed == set(main.list_commands(None)), listed  # the whole list, to its last line


def test_entry_runs_atexit_handlers(tmp_path):
    mark = tmp_path / "atexit-ran"
    proc = _entry("--version", prelude=f"import atexit, pathlib\natexit.register(pathlib.Path({str(mark)!r}).touch)")
    assert proc.returncode == 0, proc.stderr
    assert mark.is_file()
