"""Process newly downlinked passes as they complete: ``recon watch INBOX --out DIR``.

Every ``interval_s`` the inbox is scanned. A pass folder counts as **complete** when

* its marker file (default ``PASS_COMPLETE``) exists — the downlink software writes it last; or,
  without a marker (unless ``require_marker``), when the three inputs are present and nothing in
  the folder has changed (names, sizes, mtimes) for ``settle_s`` seconds: both between two
  polls of this process and by file age, so a restarted watcher needs no memory.

Complete passes go through :func:`recon.batch.run_batch` into ``DIR`` with the same durable
ledger (``DIR/.recon/ledger.sqlite``): done passes are skipped (and, while their folder stays
untouched, not even re-hashed on later scans), bad input is recorded once as a permanent failure, other failures are retried with exponential back-off
(``retry_delay_s * 2**(attempts-1)``) up to ``max_attempts``. Killing the watcher at any moment
(SIGKILL included) loses nothing: a pass interrupted while ``running`` is requeued and redone on
restart, its half-built staging folder discarded, and publication replaces files in place, so
no pass is published twice. SIGTERM/SIGINT stop it cleanly after the current pass.
"""

from __future__ import annotations

import datetime as _dt
import logging
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from .batch import DEFAULT_RUNNER, TELEMETRY_NAMES, BatchReport, ledger_path, run_batch
from .errors import InputError
from .ledger import Ledger
from .recipe import Recipe

log = logging.getLogger("recon.watch")

DEFAULT_MARKER = "PASS_COMPLETE"


def _signature(folder: Path) -> tuple:
    items = []
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            st = p.stat()
            items.append((p.relative_to(folder).as_posix(), st.st_size, st.st_mtime_ns))
    return tuple(items)


def _has_inputs(folder: Path) -> bool:
    return any((folder / n).is_file() for n in TELEMETRY_NAMES) and (folder / "tle.txt").is_file() \
        and (folder / "mission.toml").is_file()


@dataclass
class CompletionTracker:
    """Decides when a pass folder is complete (marker, or stable for ``settle_s``)."""

    marker: str | None = DEFAULT_MARKER
    settle_s: float = 30.0
    require_marker: bool = False
    _seen: dict[str, tuple[tuple, float]] = field(default_factory=dict)

    def complete(self, folder: Path, now: float | None = None) -> bool:
        """True when ``folder`` holds a finished pass."""
        now = time.time() if now is None else now
        if self.marker and (folder / self.marker).is_file():
            return True
        if self.require_marker or not _has_inputs(folder):
            return False
        sig = _signature(folder)
        newest = max((m for _, _, m in sig), default=0) / 1e9
        prev = self._seen.get(folder.name)
        if prev is None or prev[0] != sig:
            self._seen[folder.name] = (sig, now)
            first_seen = now
        else:
            first_seen = prev[1]
        # stable by age (works after a restart) or unchanged across polls for settle_s
        return now - newest >= self.settle_s or (prev is not None and prev[0] == sig and now - first_seen >= self.settle_s)


def _retry_due(out: Path, max_attempts: int, retry_delay_s: float, now: float) -> set[str]:
    """Pass ids whose retryable failure is still inside its back-off window."""
    lp = ledger_path(out)
    if not lp.is_file() or retry_delay_s <= 0:
        return set()
    waiting = set()
    with Ledger(lp) as led:  # this watcher's own ledger; a normal connection is safe alongside writers
        for r in led.all():
            if r.state == "failed" and not r.permanent and r.attempts < max_attempts and r.finished_at:
                t = _dt.datetime.strptime(r.finished_at, "%Y-%m-%dT%H:%M:%S.%fZ").replace(
                    tzinfo=_dt.timezone.utc).timestamp()
                if now - t < retry_delay_s * 2 ** max(0, r.attempts - 1):
                    waiting.add(r.pass_id)
    return waiting


@dataclass
class WatchReport:
    """What a watch session did (summed over its cycles)."""

    cycles: int = 0
    processed: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """True when no pass failed in the last cycle that saw it."""
        return not self.failed


def watch(
    inbox: str | Path,
    out_root: str | Path,
    *,
    once: bool = False,
    interval_s: float = 10.0,
    settle_s: float = 30.0,
    marker: str | None = DEFAULT_MARKER,
    require_marker: bool = False,
    recipe: Recipe | None = None,
    eop: str | Path | None = None,
    runner: str | Callable = DEFAULT_RUNNER,
    workers: int = 1,
    max_attempts: int = 3,
    retry_delay_s: float = 60.0,
    max_cycles: int | None = None,
    stop: Callable[[], bool] | None = None,
    progress: Callable[[int, int, str], None] | None = None,
) -> WatchReport:
    """Watch ``inbox`` and process complete passes into ``out_root``; see the module docstring."""
    ib = Path(inbox)
    if not ib.is_dir():
        raise InputError(f"{ib}: inbox folder does not exist; create it or point recon watch at the downlink folder")
    out = Path(out_root)
    tracker = CompletionTracker(marker=marker, settle_s=settle_s, require_marker=require_marker)
    rep = WatchReport()
    settled: dict[str, tuple] = {}
    stopping = {"flag": False}

    def _on_signal(signum, frame):  # noqa: ARG001
        log.info("signal %d: stopping after the current pass", signum)
        stopping["flag"] = True

    old = {}
    for s in (signal.SIGTERM, signal.SIGINT):
        try:
            old[s] = signal.signal(s, _on_signal)
        except ValueError:  # not the main thread
            pass
    try:
        while True:
            now = time.time()
            folders = [p for p in sorted(ib.iterdir()) if p.is_dir() and not p.name.startswith((".", "_"))]
            ready = [p for p in folders if tracker.complete(p, now)]
            waiting = _retry_due(out, max_attempts, retry_delay_s, now) if not once else set()
            ready = [p for p in ready if p.name not in waiting]
            sigs = {p.name: _signature(p) for p in ready}
            # passes settled earlier (done, or failed for good) and untouched since: not re-hashed
            ready = [p for p in ready if settled.get(p.name) != sigs[p.name]]
            if ready:
                br: BatchReport = run_batch(ready, out, workers=workers, recipe=recipe, eop=eop, runner=runner,
                                            max_attempts=max_attempts, progress=progress,
                                            log_known_failures=rep.cycles == 0)
                rep.processed += br.processed
                for pid in br.processed:
                    rep.failed.pop(pid, None)
                rep.failed.update(br.failed)
                for p in ready:
                    oc = br.outcomes.get(p.name)
                    if p.name in br.skipped or (oc is not None and (oc.ok or oc.permanent)) or \
                            (p.name in br.failed and oc is None):
                        settled[p.name] = sigs[p.name]
            rep.cycles += 1
            if once or stopping["flag"] or (stop is not None and stop()) or \
                    (max_cycles is not None and rep.cycles >= max_cycles):
                return rep
            t_end = time.monotonic() + interval_s
            while time.monotonic() < t_end and not stopping["flag"]:
                time.sleep(min(0.2, interval_s))
            if stopping["flag"]:
                return rep
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def ledger_summary(out_root: str | Path) -> dict[str, Any]:
    """Counts per state and the failed passes with reasons (``recon watch INBOX --out DIR --status``)."""
    lp = ledger_path(out_root)
    if not lp.is_file():
        return {"counts": {}, "failed": {}}
    with Ledger(lp, readonly=True) as led:
        return {"counts": led.counts(), "failed": {r.pass_id: r.error for r in led.all() if r.state == "failed"}}
