"""``recon run`` on one day of 1 Hz telemetry, stage by stage (issue 5 target: < 5 s in total).

Run: ``.venv/bin/python benchmarks/bench_run_day.py [--scenario orsted] [--duration-s 86400]
[--rate-hz 1] [--seed 1] [--repeat 2] [--no-process] [--block-max-s 4]``.

1. Simulates the pass (``recon.sim``; not timed against the target) and writes the contract files.
2. Warms up (numba compilation / cache load) on the first 10 minutes of the same pass, so the
   in-process numbers are steady-state; the first call's compile time is printed separately.
3. Runs ``recon.pipeline.run_pass`` ``--repeat`` times in this process, timing each stage by
   wrapping the stage functions the pipeline calls (prepare = ingest + orbit + field + eclipse;
   calibrate; estimate = initialisation + forward MEKF + RTS smoother + detection second pass,
   once before and once after the calibration refinement; refine; products) and, inside the
   estimator, every call of the forward filter (``recon.mekf.run_forward``) and the smoother
   (``recon.smoother.rts``) with the number of steps it processed.
4. Runs ``recon run`` as a separate process (what a user times: interpreter start, imports,
   numba cache load, the pipeline, products) unless ``--no-process``.

Prints each stage's seconds, the total, and the ratio against the 5 s target (< 1 meets it),
plus microseconds per step of the forward filter and of the smoother. Timings are wall-clock
on a shared 2-core machine: compare ratios within one run, not across days.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

TARGET_S = 5.0


def _simulate(scenario: str, seed: int, duration_s: float, rate_hz: float, out: Path) -> float:
    from recon.sim import simulate, write_simulation

    t0 = time.perf_counter()
    write_simulation(simulate(scenario, seed=seed, duration_s=duration_s, rate_hz=rate_hz), out)
    return time.perf_counter() - t0


def _first_minutes(src: Path, dst: Path, seconds: float) -> Path:
    import shutil

    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    dst.mkdir(parents=True, exist_ok=True)
    for n in ("tle.txt", "mission.toml"):
        shutil.copy(src / n, dst / n)
    t = pq.read_table(src / "telemetry.parquet")
    t0 = t.column("time")[0]
    ts = pc.divide(pc.cast(pc.subtract(t.column("time"), t0), "int64"), 1_000_000_000)
    pq.write_table(t.filter(pc.less(ts, int(seconds))), dst / "telemetry.parquet")
    return dst


class StageTimer:
    """Wraps the pipeline's stage functions and the estimator's filter/smoother to time them."""

    STAGES = ("prepare", "calibrate_stage", "estimate_stage", "refine_stage", "write_products")

    def __init__(self):
        self.seconds = defaultdict(float)
        self.calls = defaultdict(int)
        self.steps = defaultdict(int)
        self._undo = []

    def _wrap(self, module, name, label, steps_of=None):
        real = getattr(module, name)

        def timed(*a, **k):
            t0 = time.perf_counter()
            try:
                return real(*a, **k)
            finally:
                self.seconds[label] += time.perf_counter() - t0
                self.calls[label] += 1
                if steps_of is not None:
                    self.steps[label] += steps_of(a, k)

        setattr(module, name, timed)
        self._undo.append((module, name, real))

    def __enter__(self):
        from recon import mekf, pipeline, smoother

        for s in self.STAGES:
            self._wrap(pipeline, s, s)
        self._wrap(mekf, "run_forward", "forward filter", lambda a, k: len(a[0]))
        self._wrap(smoother, "rts", "smoother", lambda a, k: len(a[0].t_ns))
        return self

    def __exit__(self, *exc):
        for module, name, real in reversed(self._undo):
            setattr(module, name, real)


def _run_in_process(d: Path, out: Path) -> tuple[float, StageTimer, dict]:
    from recon.pipeline import run_pass

    with StageTimer() as st:
        t0 = time.perf_counter()
        res = run_pass(d / "telemetry.parquet", d / "tle.txt", d / "mission.toml", out)
        total = time.perf_counter() - t0
    return total, st, res.summary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="orsted", help="simulator scenario (orsted, tumble, ...)")
    ap.add_argument("--duration-s", type=float, default=86400.0)
    ap.add_argument("--rate-hz", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=2, help="in-process runs (best is reported)")
    ap.add_argument("--no-process", action="store_true", help="skip the `recon run` subprocess timing")
    ap.add_argument("--keep", type=Path, default=None, help="keep the simulated pass and products here")
    ap.add_argument("--block-max-s", type=float, default=None,
                    help="set [estimator] block_max_s in the mission (the quick-look block means, recon.blocks)")
    args = ap.parse_args(argv)

    import logging

    logging.getLogger("recon").setLevel(logging.ERROR)  # the stages log at INFO; keep the table clean
    tmp = tempfile.TemporaryDirectory(prefix="bench_run_day_")
    root = args.keep or Path(tmp.name)
    d = root / "pass"
    sim_s = _simulate(args.scenario, args.seed, args.duration_s, args.rate_hz, d)
    if args.block_max_s is not None:
        mission = d / "mission.toml"
        mission.write_text(mission.read_text() + f"\n[estimator]\nblock_max_s = {args.block_max_s!r}\n")
        print(f"[estimator] block_max_s = {args.block_max_s:g} (block means; recon.blocks)")
    import pyarrow.parquet as pq

    n = pq.read_metadata(d / "telemetry.parquet").num_rows
    print(f"{args.scenario} seed {args.seed}: {args.duration_s:.0f} s at {args.rate_hz:g} Hz = {n} samples "
          f"(simulated in {sim_s:.1f} s, not timed)")

    warm = _first_minutes(d, root / "warm", 600.0)
    t0 = time.perf_counter()
    _run_in_process(warm, root / "warm_out")
    print(f"warm-up on the first 600 s (numba compile / cache load): {time.perf_counter() - t0:.2f} s")

    best = None
    for i in range(max(1, args.repeat)):
        total, st, summary = _run_in_process(d, root / f"out{i}")
        if best is None or total < best[0]:
            best = (total, st, summary)
    total, st, summary = best
    print(f"\nrecon.pipeline.run_pass in-process, best of {max(1, args.repeat)}:")
    print(f"  {'stage':<34} {'calls':>5} {'seconds':>9} {'share':>7}")
    for s in StageTimer.STAGES:
        print(f"  {s:<34} {st.calls[s]:>5} {st.seconds[s]:>9.3f} {100 * st.seconds[s] / total:>6.1f}%")
    other = total - sum(st.seconds[s] for s in StageTimer.STAGES)
    print(f"  {'(glue)':<34} {'':>5} {other:>9.3f} {100 * other / total:>6.1f}%")
    print(f"  {'total':<34} {'':>5} {total:>9.3f}   ratio vs {TARGET_S:g} s target: {total / TARGET_S:.2f} "
          f"({'meets' if total < TARGET_S else 'misses'} it)")
    print("\n  inside estimate_stage:")
    for lab in ("forward filter", "smoother"):
        us = 1e6 * st.seconds[lab] / max(st.steps[lab], 1)
        print(f"  {lab:<34} {st.calls[lab]:>5} {st.seconds[lab]:>9.3f}   {st.steps[lab]} steps, {us:.2f} us/step")
    fs = st.seconds["forward filter"] + st.seconds["smoother"]
    main_steps = st.steps["smoother"]
    print(f"  forward filter + smoother: {fs:.3f} s over {main_steps} smoothed steps "
          f"= {1e6 * fs / max(main_steps, 1):.2f} us per smoothed step (all forward calls included)")
    print(f"  converged: {summary['converged']}, fraction used {summary['fraction_used']:.3f}, "
          f"residual RMS {summary['residual_rms_nT']:.1f} nT")

    if not args.no_process:
        recon = str(Path(sys.executable).with_name("recon"))
        cmd = [recon, "run", str(d / "telemetry.parquet"), "--tle", str(d / "tle.txt"), "--mission",
               str(d / "mission.toml"), "--out", str(root / "out_cli"), "--quiet"]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        print(f"\n`recon run` as a process (start-up, imports, numba cache load included): {wall:.2f} s, "
              f"exit {proc.returncode}; ratio vs {TARGET_S:g} s target: {wall / TARGET_S:.2f}")
        if proc.returncode != 0:
            print(proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "(no stderr)")
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
