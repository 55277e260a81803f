"""Many passes in one go: idempotent, failure-isolated, on a local pool or a Dask cluster.

``run_batch(PASSES, OUT)`` processes every pass folder (``telemetry.parquet``/``.csv``,
``tle.txt``, ``mission.toml``) into the Hive dataset of :mod:`recon.io.dataset`:

* **idempotent** — a pass whose inputs (SHA-256 of each file) and recipe (hash of its canonical
  content) match a ``done`` ledger row whose published files still hash the same is skipped.
  When every pass is skipped nothing on disk is written or touched: the ledger is read
  through an immutable read-only connection and no temporary file is made;
* **isolated** — a pass that raises is recorded as ``failed`` with its reason, named on stderr
  (logger ``recon.batch`` at ERROR), and the others go on; :attr:`BatchReport.ok` is false.
  Bad input (:class:`~recon.errors.InputError`/:class:`~recon.errors.ConfigError`) is
  *permanent*: it is not re-run while the inputs stay the same (still reported as failed);
  other failures are retried on later runs up to ``max_attempts``;
* **crash-safe** — each pass is built in ``OUT/.recon/staging/`` and published by renames;
  the ledger (:mod:`recon.ledger`) commits each transition, so a killed batch resumes;
* **parallel** — ``workers`` local processes (forked from a clean forkserver that has imported
  the pipeline, so no threads of this process are forked and imports are paid once),
  or a Dask distributed ``Client`` / scheduler address: the same :func:`process_pass` runs
  there and only small outcome records travel back.

Only one batch or watch works on an output folder at a time (``fcntl`` lock on
``OUT/.recon/lock``).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import fcntl
import hashlib
import importlib
import json
import logging
import os
import shutil
import sqlite3
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

from . import __version__
from .products import file_sha256
from .errors import ConfigError, InputError, ReconError
from .io.dataset import STATE_DIR, orbit_number_from_tle, partition_dir, publish, remove_partition, verify_partition
from .ledger import Ledger
from .recipe import Recipe, recipe_hash

log = logging.getLogger("recon.batch")

DEFAULT_RUNNER = "recon.pipeline:run_pass"
_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")
TELEMETRY_NAMES = ("telemetry.parquet", "telemetry.csv")


@dataclass(frozen=True)
class PassSpec:
    """One pass: its id (folder name) and input files (None when missing)."""

    pass_id: str
    folder: str
    telemetry: str | None
    tle: str | None
    mission: str | None

    def missing(self) -> list[str]:
        """Names of required inputs that are absent."""
        out = []
        if self.telemetry is None:
            out.append("telemetry.parquet (or telemetry.csv)")
        if self.tle is None:
            out.append("tle.txt")
        if self.mission is None:
            out.append("mission.toml")
        return out


@dataclass(frozen=True)
class PassOutcome:
    """What one pass produced (travels back from a worker: small, picklable)."""

    pass_id: str
    ok: bool
    partition: str | None = None
    products: dict[str, str] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)
    error: str | None = None
    permanent: bool = False
    elapsed_s: float = 0.0


@dataclass
class BatchReport:
    """Result of a batch run: pass ids processed, skipped and failed (with reasons)."""

    processed: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    outcomes: dict[str, PassOutcome] = field(default_factory=dict)
    elapsed_s: float = 0.0

    @property
    def ok(self) -> bool:
        """True when no pass failed."""
        return not self.failed


# ------------------------------------------------------------------------------ discovery
def spec_for_folder(folder: str | Path, pass_id: str | None = None) -> PassSpec:
    """The :class:`PassSpec` of a pass folder."""
    f = Path(folder)
    tel = next((str(f / n) for n in TELEMETRY_NAMES if (f / n).is_file()), None)
    tle = str(f / "tle.txt") if (f / "tle.txt").is_file() else None
    mis = str(f / "mission.toml") if (f / "mission.toml").is_file() else None
    return PassSpec(pass_id or f.name, str(f), tel, tle, mis)


def discover_passes(source: str | Path | Sequence[str | Path]) -> list[PassSpec]:
    """Pass specs from a folder of pass folders, a manifest file, or a list of folders.

    A manifest is a text file with one pass folder per line (relative to the manifest; ``#``
    comments), or a CSV with a header ``pass_id,telemetry,tle,mission``. Hidden folders are
    ignored; a folder lacking an input is still listed (it fails, named, when processed).
    """
    if isinstance(source, (list, tuple)):
        return _unique([spec_for_folder(p) for p in source])
    src = Path(source)
    if src.is_dir() and (src / "mission.toml").is_file() and (src / "tle.txt").is_file():
        return [spec_for_folder(src)]  # PASSES is itself one pass folder
    if src.is_dir():
        return _unique([spec_for_folder(p) for p in sorted(src.iterdir())
                        if p.is_dir() and not p.name.startswith((".", "_"))])
    if not src.is_file():
        raise InputError(f"{src}: no such folder or manifest; give a folder of pass folders or a manifest file")
    text = src.read_text(encoding="utf-8")
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if lines and lines[0].replace(" ", "").lower().startswith("pass_id,"):
        out = []
        for i, row in enumerate(csv.DictReader(lines), 2):
            try:
                pid, tel, tle, mis = (row[k].strip() for k in ("pass_id", "telemetry", "tle", "mission"))
            except (KeyError, AttributeError):
                raise InputError(f"{src}:{i}: manifest rows need pass_id,telemetry,tle,mission") from None

            def rel(p: str) -> str | None:
                q = (src.parent / p) if not os.path.isabs(p) else Path(p)
                return str(q) if q.is_file() else None

            out.append(PassSpec(pid, str(src.parent), rel(tel), rel(tle), rel(mis)))
        return _unique(out)
    return _unique([spec_for_folder(src.parent / ln.strip()) for ln in lines])


def _unique(specs: list[PassSpec]) -> list[PassSpec]:
    from .io.dataset import safe_value

    seen: dict[str, PassSpec] = {}
    for s in specs:
        k = safe_value(s.pass_id)  # the partition name: "a b" and "a_b" would share one
        if k in seen:
            raise InputError(f"two passes are both named {k!r} in the dataset ({seen[k].folder}, {s.folder}); "
                             "rename one of the pass folders")
        seen[k] = s
    return list(seen.values())


# ------------------------------------------------------------------------------ keys
def input_hashes(spec: PassSpec, eop: str | None = None) -> dict[str, str]:
    """SHA-256 of each input file by role (``missing`` for an absent one)."""
    d = {}
    for role, p in (("telemetry", spec.telemetry), ("tle", spec.tle), ("mission", spec.mission), ("eop", eop)):
        if role == "eop" and p is None:
            continue
        d[role] = file_sha256(p) if p is not None else "missing"
    if spec.telemetry is not None:
        d["telemetry_name"] = Path(spec.telemetry).name  # .csv and .parquet of the same bytes differ
    return d


def input_key(hashes: Mapping[str, str], rhash: str) -> str:
    """The key a pass is done for: SHA-256 over the input hashes and the recipe hash."""
    return hashlib.sha256(json.dumps({"inputs": dict(hashes), "recipe": rhash}, sort_keys=True).encode()).hexdigest()


# ------------------------------------------------------------------------------ one pass
def resolve_runner(runner: str | Callable) -> Callable:
    """A callable from ``"module:function"`` (or the callable itself)."""
    if callable(runner):
        return runner
    mod, _, name = str(runner).partition(":")
    try:
        return getattr(importlib.import_module(mod), name)
    except (ImportError, AttributeError) as e:
        raise ConfigError(f"pipeline entry point {runner!r} cannot be loaded ({e}); expected 'module:function'") from None


def _get(summary: Mapping[str, Any], *names: str) -> Any:
    for n in names:
        if n in summary and summary[n] is not None:
            return summary[n]
    return None


def _first_ns(summary: Mapping[str, Any], attitude: Path) -> int:
    v = _get(summary, "first_sample_ns", "first_time_ns", "t0_ns", "first_sample", "first_sample_time", "first_time")
    if v is not None:
        if isinstance(v, (int,)) and not isinstance(v, bool):
            return int(v)
        from .time import to_ns

        return int(to_ns([str(v)])[0])
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    col = pq.read_table(attitude, columns=["time"]).column("time")
    return int(pc.min(col).cast("int64").as_py())


def finish_outputs(out_dir: str | Path, recipe: Recipe | None, summary: Mapping[str, Any],
                   object_name: str, tle_text: str | None) -> list[str]:
    """Write the recipe's extra outputs (AEM, quick-look report) beside a pass's products."""
    made = []
    d = Path(out_dir)
    if recipe is not None and recipe.outputs.aem and (d / "attitude.parquet").is_file():
        # (re)written here so the file carries the recipe's frame, the TLE's international
        # designator and a new segment at each gap, whatever the pipeline wrote
        from .io.aem import aem_from_attitude, international_designator

        aem_from_attitude(d / "attitude.parquet", d / "attitude.aem", object_name=object_name,
                          object_id=international_designator(tle_text) or "UNKNOWN",
                          ref_frame=recipe.outputs.aem_frame, split_gap_s=60.0)
        made.append("attitude.aem")
    if recipe is not None and recipe.outputs.report:
        name = "summary.md" if recipe.outputs.report_format == "markdown" else "summary.html"
        if not (d / "report" / name).is_file():
            from .report import make_report

            make_report(d, d / "report", summary=dict(summary), fmt=recipe.outputs.report_format)
            made.append("report")
    return made


def process_pass(spec: PassSpec, out_root: str, key: str, hashes: Mapping[str, str], rhash: str,
                 recipe: Recipe | None = None, eop: str | None = None,
                 runner: str | Callable = DEFAULT_RUNNER) -> PassOutcome:
    """Run one pass into staging, add the recipe's extras, publish it; never raises.

    Runs anywhere (this process, a pool worker, a Dask worker): it needs only the shared file
    system. Returns a :class:`PassOutcome` with the published partition (relative to
    ``out_root``) and product hashes, or the error.
    """
    t0 = time.perf_counter()
    root = Path(out_root)
    staging = root / STATE_DIR / "staging" / f"{spec.pass_id}-{key[:12]}"
    try:
        missing = spec.missing()
        if missing:
            raise InputError(f"{spec.folder}: missing {', '.join(missing)}; a pass folder needs "
                             "telemetry.parquet or telemetry.csv, tle.txt and mission.toml")
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True)
        run = resolve_runner(runner)
        result = run(spec.telemetry, spec.tle, spec.mission, staging,
                     eop_path=eop, recipe=recipe)
        summary = dict(getattr(result, "summary", {}) or {})
        attitude = staging / "attitude.parquet"
        if not attitude.is_file():
            raise ReconError(f"pipeline finished without writing attitude.parquet for {spec.pass_id}")
        from .config import load_mission

        mission = load_mission(spec.mission)
        satellite = str(_get(summary, "satellite", "satellite_name", "name") or mission.name)
        first = _first_ns(summary, attitude)
        tle_text = Path(spec.tle).read_text(encoding="utf-8", errors="replace")
        orbit = _get(summary, "orbit_number", "orbit")
        if orbit is None:
            orbit = _orbit_number(tle_text, first)
        finish_outputs(staging, recipe, summary, satellite, tle_text)
        dest = partition_dir(root, satellite, first, None if orbit is None else int(orbit), spec.pass_id)
        manifest = {"pass_id": spec.pass_id, "source": spec.folder, "input_key": key, "input_hashes": dict(hashes),
                    "recipe_hash": rhash, "recipe": None if recipe is None else recipe.name,
                    "recon_version": __version__, "summary": summary}
        products = publish(staging, dest, manifest)
        shutil.rmtree(staging, ignore_errors=True)
        summary.setdefault("satellite", satellite)
        summary.setdefault("orbit_number", orbit)
        summary.setdefault("first_sample_ns", first)
        return PassOutcome(spec.pass_id, True, dest.relative_to(root).as_posix(), products,
                           json.loads(json.dumps(summary, default=str)), elapsed_s=time.perf_counter() - t0)
    except Exception as e:  # noqa: BLE001 - one pass must never stop the others
        shutil.rmtree(staging, ignore_errors=True)
        permanent = isinstance(e, (InputError, ConfigError))
        msg = f"{type(e).__name__}: {e}".strip()
        if not isinstance(e, ReconError):
            tb = traceback.extract_tb(e.__traceback__)
            if tb:
                msg += f" (at {Path(tb[-1].filename).name}:{tb[-1].lineno})"
        return PassOutcome(spec.pass_id, False, error=" ".join(msg.split()), permanent=permanent,
                           elapsed_s=time.perf_counter() - t0)


def _orbit_number(tle_text: str, first_ns: int) -> int | None:
    """Revolution number at the first sample: ``recon.orbit.orbit_number`` on the nearest-epoch
    set, else the element-set count of :func:`recon.io.dataset.orbit_number_from_tle`."""
    import numpy as np

    from .io.tle import read_elements
    from .orbit import orbit_number

    try:
        sets = read_elements(tle_text)
        best = min(sets, key=lambda s: abs(int(s.epoch_ns) - int(first_ns)))
        n = int(orbit_number(best, np.array([first_ns], dtype=np.int64))[0])
    except ReconError:  # element sets too far from the pass for a node count: fall back
        n = -1
    return n if n >= 0 else orbit_number_from_tle(tle_text, first_ns)


# ------------------------------------------------------------------------------ the batch
@contextlib.contextmanager
def output_lock(out_root: str | Path) -> Iterator[None]:
    """Exclusive lock on ``OUT/.recon/lock`` for the duration (waits for a running batch/watch)."""
    d = Path(out_root) / STATE_DIR
    d.mkdir(parents=True, exist_ok=True)
    p = d / "lock"
    fh = open(p, "a+")
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log.info("waiting for another recon batch/watch to release %s", p)
            fcntl.flock(fh, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fh, fcntl.LOCK_UN)
        fh.close()


def ledger_path(out_root: str | Path) -> Path:
    """``OUT/.recon/ledger.sqlite``."""
    return Path(out_root) / STATE_DIR / "ledger.sqlite"


@dataclass(frozen=True)
class _Plan:
    spec: PassSpec
    hashes: dict[str, str]
    key: str


def plan(specs: Iterable[PassSpec], out_root: str | Path, rhash: str, eop: str | None,
         max_attempts: int) -> tuple[list[_Plan], list[str], dict[str, str]]:
    """Split passes into (to do, skipped as done, known permanent/exhausted failures)."""
    lp = ledger_path(out_root)
    led = None
    if lp.is_file():
        wal = lp.with_name(lp.name + "-wal")
        # a clean close leaves no WAL: read immutably, touching nothing; a killed writer leaves
        # one, which only a normal connection replays (this run then writes anyway)
        clean = not wal.exists() or wal.stat().st_size == 0
        try:
            led = Ledger(lp, readonly=clean)
            led.counts()
        except sqlite3.DatabaseError:
            if led is not None:
                led.close()
            led = Ledger(lp)
    todo, skipped, failed = [], [], {}
    try:
        for s in specs:
            h = input_hashes(s, eop)
            k = input_key(h, rhash)
            rec = None if led is None else led.get(s.pass_id)
            if rec is not None and rec.input_key == k:
                if rec.state == "done" and rec.partition and \
                        verify_partition(Path(out_root) / rec.partition, rec.products):
                    skipped.append(s.pass_id)
                    continue
                if rec.state == "failed" and (rec.permanent or rec.attempts >= max_attempts):
                    failed[s.pass_id] = f"{rec.error} (inputs unchanged since attempt {rec.attempts} at " \
                                        f"{rec.finished_at}; not retried)"
                    continue
            todo.append(_Plan(s, h, k))
    finally:
        if led is not None:
            led.close()
    return todo, skipped, failed


def _executor(workers: int, scheduler: str | None, client: Any, runner: str | Callable = DEFAULT_RUNNER):
    """(submit(fn, *args) -> future, as_completed, close) for the chosen backend."""
    if client is not None or scheduler is not None:
        from distributed import Client
        from distributed import as_completed as das_completed

        own = client is None
        try:
            c = client if client is not None else Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError) as e:
            raise ReconError(f"cannot connect to the Dask scheduler {scheduler!r} ({type(e).__name__}: {e}); "
                             "start one (`dask scheduler`) or drop --scheduler to use local processes") from None
        if not isinstance(c, Client):  # a cluster object: connect a client to it
            c, own = Client(c), True

        def submit(fn, *args):
            return c.submit(fn, *args, pure=False)

        return submit, das_completed, (c.close if own else (lambda: None))
    import multiprocessing as mp

    # forkserver: a clean server process (no threads of ours, unlike fork) imports the pipeline
    # once and forks each worker from it, so workers do not pay the imports again (spawn would)
    ctx = mp.get_context("forkserver")
    if isinstance(runner, str):
        ctx.set_forkserver_preload([runner.partition(":")[0]])
    rl = logging.getLogger("recon")
    from .logsetup import JsonLineFormatter

    as_json = any(isinstance(h.formatter, JsonLineFormatter) for h in rl.handlers)
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker_logging,
                               initargs=(rl.getEffectiveLevel(), as_json, bool(rl.handlers)))
    # one BLAS/OpenMP thread per worker (N workers x N threads would oversubscribe the cores);
    # the forkserver takes its environment when it starts, i.e. at the first submit below
    set_here = {k: "1" for k in _THREAD_VARS if k not in os.environ}
    os.environ.update(set_here)
    try:
        pool.submit(os.getpid).result()
    finally:
        for k in set_here:
            os.environ.pop(k, None)
    return pool.submit, as_completed, (lambda: pool.shutdown(wait=True, cancel_futures=True))


def _inside(p: Path, root: Path) -> bool:
    try:
        p.resolve().relative_to(root.resolve())
    except ValueError:
        return False
    return True


def _init_worker_logging(level: int, as_json: bool, configured: bool) -> None:
    """Give a pool worker the parent's ``recon`` logging (level and text/JSON format)."""
    if configured:
        from .logsetup import setup_logging

        setup_logging(log_json=as_json)
        logging.getLogger("recon").setLevel(level)


def run_batch(
    source: str | Path | Sequence[str | Path],
    out_root: str | Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    client: Any = None,
    recipe: Recipe | None = None,
    eop: str | Path | None = None,
    runner: str | Callable = DEFAULT_RUNNER,
    max_attempts: int = 3,
    progress: Callable[[int, int, str], None] | None = None,
    log_known_failures: bool = True,
) -> BatchReport:
    """Process every pass of ``source`` into the dataset at ``out_root``; see the module docstring.

    ``workers`` local processes (default: one per CPU, at most one per pass; 1 = in this
    process); ``scheduler`` a Dask address such as ``tcp://127.0.0.1:8786``; ``client`` a Dask
    ``Client`` or cluster object (either overrides ``workers``). ``runner`` is the pipeline entry
    point with the signature of :func:`recon.pipeline.run_pass`. ``log_known_failures`` logs
    passes that failed earlier with the same inputs (not re-run) at ERROR rather than DEBUG.
    """
    t0 = time.perf_counter()
    out = Path(out_root)
    specs = [s for s in discover_passes(source) if not _inside(Path(s.folder), out)]  # --out inside PASSES
    rhash = recipe_hash(recipe)
    eop_s = None if eop is None else str(eop)
    rep = BatchReport()
    if not out.exists():
        out.mkdir(parents=True)
    with output_lock(out):
        todo, skipped, known_failed = plan(specs, out, rhash, eop_s, max_attempts)
        rep.skipped = skipped
        for pid, err in known_failed.items():
            rep.failed[pid] = err
            log.log(logging.ERROR if log_known_failures else logging.DEBUG, "pass %s failed: %s", pid, err)
        for pid in skipped:
            log.debug("pass %s: products up to date, skipped", pid)
        if not todo:
            rep.elapsed_s = time.perf_counter() - t0
            return rep
        n_workers = workers if workers is not None else max(1, min(os.cpu_count() or 1, len(todo)))
        with Ledger(ledger_path(out)) as led:
            for pid in led.recover():
                log.warning("pass %s was interrupted in an earlier run; it is redone", pid)
            shutil.rmtree(out / STATE_DIR / "staging", ignore_errors=True)
            previous = {p.spec.pass_id: led.get(p.spec.pass_id) for p in todo}
            for p in todo:
                led.enqueue(p.spec.pass_id, p.spec.folder, p.key, p.hashes, rhash)
            done = 0

            def tick(pid: str) -> None:
                nonlocal done
                done += 1
                if progress is not None:
                    progress(done, len(todo), pid)

            if client is None and scheduler is None and n_workers <= 1:
                for p in todo:  # in this process: record each pass as soon as it is finished
                    led.start(p.spec.pass_id)
                    oc = process_pass(p.spec, str(out), p.key, p.hashes, rhash, recipe, eop_s, runner)
                    _record(led, out, oc, previous.get(p.spec.pass_id), rep)
                    tick(p.spec.pass_id)
            else:
                submit, completed, close = _executor(n_workers, scheduler, client, runner)
                futures = {}
                try:
                    for p in todo:
                        led.start(p.spec.pass_id)
                        try:
                            futures[submit(process_pass, p.spec, str(out), p.key, p.hashes, rhash, recipe,
                                           eop_s, runner)] = p
                        except Exception as e:  # noqa: BLE001 - e.g. a pickling or scheduler error
                            oc = PassOutcome(p.spec.pass_id, False, error=f"cannot submit: {type(e).__name__}: {e}")
                            _record(led, out, oc, previous.get(p.spec.pass_id), rep)
                            tick(p.spec.pass_id)
                    for fut in completed(list(futures)):
                        p = futures[fut]
                        try:
                            oc = fut.result()
                        except Exception as e:  # noqa: BLE001 - a dead worker process, a lost Dask worker
                            oc = PassOutcome(p.spec.pass_id, False, error=f"worker failed: {type(e).__name__}: {e}")
                        _record(led, out, oc, previous.get(p.spec.pass_id), rep)
                        tick(p.spec.pass_id)
                finally:
                    close()
    rep.elapsed_s = time.perf_counter() - t0
    return rep


def _record(led: Ledger, out: Path, oc: PassOutcome, prev, rep: BatchReport) -> None:
    rep.outcomes[oc.pass_id] = oc
    if oc.ok:
        if prev is not None and prev.partition and prev.partition != oc.partition:
            remove_partition(out / prev.partition)  # inputs changed and the pass moved: drop the stale one
        led.finish(oc.pass_id, oc.partition or "", oc.products, oc.summary)
        rep.processed.append(oc.pass_id)
        log.info("pass %s done in %.1f s -> %s", oc.pass_id, oc.elapsed_s, oc.partition)
    else:
        led.fail(oc.pass_id, oc.error or "unknown error", permanent=oc.permanent)
        rep.failed[oc.pass_id] = oc.error or "unknown error"
        log.error("pass %s failed: %s", oc.pass_id, oc.error)


def summary_json(rep: BatchReport) -> dict[str, Any]:
    """A JSON-able account of a batch run (for ``--log-json`` and tests)."""
    return {"processed": rep.processed, "skipped": rep.skipped, "failed": rep.failed,
            "elapsed_s": round(rep.elapsed_s, 3),
            "outcomes": {k: dataclasses.asdict(v) for k, v in rep.outcomes.items()}}
