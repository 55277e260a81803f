"""Benchmark: ingest of one day of 128 Hz telemetry (11 059 200 rows), Parquet and CSV.

Generates the files itself in a temporary folder (a spinning-sensor signal in whole counts
with a few injected defects), then times ``recon.io.telemetry.read_telemetry`` (read + all
checks) against the pandas baseline (``pandas.read_parquet`` / ``pandas.read_csv`` with
``parse_dates``, reading only), in the same process. Peak RSS per phase is sampled from
``/proc/self/statm``.

    .venv/bin/python benchmarks/bench_ingest.py [--rows N] [--formats parquet,csv]

Target (issue 4): < 60 s for 11 M rows on the 2-core machine, memory bounded.
"""

from __future__ import annotations

import argparse
import gc
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

PAGE = os.sysconf("SC_PAGE_SIZE")


class PeakRSS:
    """Context manager sampling the resident set size every 20 ms; ``peak_mb`` afterwards."""

    def __enter__(self):
        self._stop = False
        self.base_mb = self._rss()
        self.peak_mb = self.base_mb
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    @staticmethod
    def _rss() -> float:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * PAGE / 2**20

    def _run(self):
        while not self._stop:
            self.peak_mb = max(self.peak_mb, self._rss())
            time.sleep(0.02)

    def __exit__(self, *exc):
        self._stop = True
        self._t.join()
        self.peak_mb = max(self.peak_mb, self._rss())


def make_table(n: int, seed: int = 0) -> pa.Table:
    rng = np.random.default_rng(seed)
    t0 = np.datetime64("2024-03-01T00:00:00", "ns").astype(np.int64)
    t = t0 + np.arange(n, dtype=np.int64) * 7_812_500
    s = np.arange(n) / 128.0
    ph = 2 * np.pi * s / 6.1
    env = 1.0 + 0.3 * np.sin(2 * np.pi * s / 5900.0)
    mag = np.empty((n, 3))
    mag[:, 0] = 12000 * env * np.cos(ph)
    mag[:, 1] = 12000 * env * np.sin(ph)
    mag[:, 2] = -8000 * np.cos(2 * np.pi * s / 5900.0)
    mag += rng.normal(size=(n, 3)) * 1.5
    np.round(mag, out=mag)
    # a few defects so that every check has work to do
    k = rng.choice(n, 50, replace=False)
    mag[k, 1] += 900.0
    mag[rng.choice(n, 20, replace=False), 0] = np.nan
    t[1000:1010] = t[1000]                               # duplicates
    keep = np.ones(n, bool)
    keep[5_000_000:5_001_000] = False                    # a gap
    t, mag = t[keep], mag[keep]
    return pa.table({"time": pa.array(t, pa.timestamp("ns", tz="UTC")),
                     "mag_x": mag[:, 0], "mag_y": mag[:, 1], "mag_z": mag[:, 2]})


def bench(fmt: str, path: Path, n: int) -> None:
    import pandas as pd

    import logging

    from recon.io.telemetry import read_telemetry

    logging.getLogger("recon.ingest").setLevel(logging.ERROR)  # decisions are in tel.log

    gc.collect()
    with PeakRSS() as m1:
        t0 = time.perf_counter()
        tel = read_telemetry(path)
        el = time.perf_counter() - t0
    n_read = len(tel)
    flags = {k: v for k, v in __import__("recon.ingest", fromlist=["describe_flags"]).describe_flags(tel.quality).items()}
    del tel
    gc.collect()
    with PeakRSS() as m2:
        t0 = time.perf_counter()
        if fmt == "parquet":
            df = pd.read_parquet(path)
        else:
            df = pd.read_csv(path, parse_dates=["time"])
        el_pd = time.perf_counter() - t0
    del df
    gc.collect()
    print(f"{fmt:8s} rows {n_read:>10d}  recon {el:7.2f} s ({n_read / el / 1e6:6.2f} M rows/s, peak +{m1.peak_mb - m1.base_mb:6.0f} MB)"
          f"  pandas {el_pd:7.2f} s (peak +{m2.peak_mb - m2.base_mb:6.0f} MB)  time ratio recon/pandas {el / el_pd:5.2f}"
          f"  {'OK' if el < 60 else 'SLOW'} (< 60 s target)")
    print(f"         flags: {flags}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=86400 * 128)
    ap.add_argument("--formats", default="parquet,csv")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        tab = make_table(a.rows)
        fmts = a.formats.split(",")
        paths = {}
        if "parquet" in fmts:
            paths["parquet"] = Path(d) / "telemetry.parquet"
            pq.write_table(tab, paths["parquet"], row_group_size=1 << 20)
        if "csv" in fmts:
            paths["csv"] = Path(d) / "telemetry.csv"
            # Arrow's %S prints the fraction of a ns timestamp: 2024-03-01T00:00:00.007812500Z
            iso = pa.compute.strftime(tab.column("time"), format="%Y-%m-%dT%H:%M:%SZ")
            pacsv.write_csv(tab.set_column(0, "time", iso), paths["csv"])
        del tab
        gc.collect()
        sizes = ", ".join(f"{k} {p.stat().st_size / 2**20:.0f} MB" for k, p in paths.items())
        print(f"generated {a.rows} rows in {time.perf_counter() - t0:.1f} s ({sizes}); {os.cpu_count()} CPUs")
        for fmt, p in paths.items():
            bench(fmt, p, a.rows)


if __name__ == "__main__":
    main()
