"""Batch throughput: speed-up of 2 local workers over 1, and the per-pass overhead of Dask.

    .venv/bin/python benchmarks/bench_batch.py [--passes 8] [--duration-s S] [--rate-hz F]

Simulates ``--passes`` Freja passes once (the scenario's full 30 min at 32 Hz by default), then in this one process times, each into a fresh
output folder (so nothing is skipped):

1. ``run_batch(workers=1)``  — the baseline, passes one after the other in this process;
2. ``run_batch(workers=2)``  — two spawned worker processes (target >= 1.8x on 2 cores);
3. ``run_batch(client=...)`` — a Dask ``LocalCluster`` on loopback with one single-threaded
   worker process: ``(t_dask - t_serial) / passes`` is the per-pass cost of the Dask path
   (scheduling, pickling the spec and the outcome; its worker start-up is outside the timing).

Prints the ratios. ``--runner module:function`` swaps the pipeline entry point.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--passes", type=int, default=8)
    ap.add_argument("--duration-s", type=float, default=None, help="default: the scenario's (1800 s)")
    ap.add_argument("--rate-hz", type=float, default=None, help="default: the scenario's (32 Hz)")
    ap.add_argument("--runner", default="recon.pipeline:run_pass")
    ap.add_argument("--no-dask", action="store_true")
    args = ap.parse_args()

    from recon.batch import run_batch
    from recon.sim.truth import simulate
    from recon.sim.writer import write_simulation

    tmp = Path(tempfile.mkdtemp(prefix="bench_batch_"))
    try:
        passes = tmp / "passes"
        for i in range(args.passes):
            write_simulation(simulate("freja", seed=100 + i, duration_s=args.duration_s, rate_hz=args.rate_hz),
                             passes / f"p{i:02d}")
        print(f"{args.passes} Freja passes of {args.duration_s or 'default'} s at {args.rate_hz or 'default'} Hz; "
              f"{os.cpu_count()} CPUs; runner {args.runner}")
        print("load average before: %.2f %.2f %.2f (other processes share the cores: the ratios need an idle machine)"
              % os.getloadavg())

        def timed(label: str, **kw) -> float:
            out = tmp / f"out_{label}"
            t0 = time.perf_counter()
            rep = run_batch(passes, out, runner=args.runner, **kw)
            dt = time.perf_counter() - t0
            if rep.failed:
                raise SystemExit(f"{label}: passes failed: {rep.failed}")
            per = " ".join(f"{o.elapsed_s:.1f}" for _, o in sorted(rep.outcomes.items()))
            print(f"  {label:<10s} {dt:8.2f} s  ({dt / args.passes:6.2f} s per pass; each, in its worker: {per} s)")
            shutil.rmtree(out)
            return dt

        # warm-up: imports and numba compilation here, then the same in a 2-worker pool (starts the
        # forkserver and checks the on-disk numba cache is current), outside the timings
        run_batch([passes / "p00"], tmp / "out_warm1", workers=1, runner=args.runner)
        run_batch([passes / "p00", passes / "p01"], tmp / "out_warm2", workers=2, runner=args.runner)
        t1 = timed("serial", workers=1)
        t2 = timed("2 workers", workers=2)
        print(f"speed-up with 2 workers: {t1 / t2:.2f}x (target >= 1.8x on 2 cores)")
        if not args.no_dask:
            from distributed import Client, LocalCluster

            with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                              dashboard_address=None) as cluster, Client(cluster) as client:
                client.run(lambda: __import__("recon.pipeline"))  # import cost outside the timing
                td = timed("dask", client=client)
            print(f"Dask path: {td / t1:.2f}x the serial time, overhead {(td - t1) / args.passes * 1e3:+.0f} ms per pass")
        print("load average after:  %.2f %.2f %.2f" % os.getloadavg())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
