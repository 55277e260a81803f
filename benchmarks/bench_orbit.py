"""Benchmark: recon.orbit.propagate (vectorised sgp4_array, nearest-epoch grouping) against a
per-sample Python loop over ``Satrec.sgp4`` in the same process; prints samples/s and the ratio.

Run: .venv/bin/python benchmarks/bench_orbit.py
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import numpy as np

from recon.io.tle import NS_PER_DAY, read_elements
from recon.orbit import orbit_gcrs, propagate

SETS = read_elements(Path(__file__).parent.parent / "tests" / "data" / "tle" / "iss_two_epochs.3le")


def loop_baseline(t_ns: np.ndarray) -> np.ndarray:
    epochs = np.array([s.epoch_ns for s in SETS])
    out = np.empty((t_ns.size, 3))
    for i, t in enumerate(t_ns):
        s = SETS[int(np.argmin(np.abs(epochs - t)))]
        d = t / NS_PER_DAY
        _, r, _ = s.satrec.sgp4(2440587.5 + np.floor(d), d - np.floor(d))
        out[i] = r
    return out


def timed(f, *a, repeat=3):
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        f(*a)
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    warnings.simplefilter("ignore")
    t0, t1 = SETS[0].epoch_ns, SETS[1].epoch_ns
    n_fast, n_slow = 1_000_000, 20_000
    t_fast = np.linspace(t0, t1, n_fast).astype(np.int64)
    t_slow = t_fast[:: n_fast // n_slow]
    np.testing.assert_allclose(propagate(SETS, t_slow).r_teme_km, loop_baseline(t_slow), atol=1e-5)  # 1 cm: the loop splits days in float
    slow = timed(loop_baseline, t_slow, repeat=1) / t_slow.size
    fast = timed(propagate, SETS, t_fast) / n_fast
    gcrs = timed(orbit_gcrs, SETS, t_fast[:200_000], repeat=1) / 200_000
    print(f"python loop      : {1 / slow:12.0f} samples/s")
    print(f"propagate        : {1 / fast:12.0f} samples/s   ratio {slow / fast:6.1f}x")
    print(f"orbit_gcrs       : {1 / gcrs:12.0f} samples/s   ratio {slow / gcrs:6.1f}x")


if __name__ == "__main__":
    main()
