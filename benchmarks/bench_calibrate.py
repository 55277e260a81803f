"""Benchmark: scalar calibration accuracy and speed against a scipy baseline, same process.

Synthetic tumbling passes (dipole field along a polar orbit, a 30 nT Ornstein-Uhlenbeck model
error with a 3-minute correlation time, 100-600 nT auroral disturbances, known offsets / gains /
non-orthogonality; the generator of tests/test_calibrate.py). recon's ``calibrate_scalar``
against ``scipy.optimize.least_squares(loss="soft_l1")`` on the same residual, started at the
prior. Prints the worst offset (nT), scale (%) and non-orthogonality (deg) errors and times.

    .venv/bin/python benchmarks/bench_calibrate.py [--seeds 5] [--n 6000]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_calibrate import PRIOR, high_lat_weights, synthetic_pass  # noqa: E402

from recon.calibrate import calibrate_scalar, physical_parameters  # noqa: E402


def scipy_baseline(raw, bref):
    def res(p):
        g = np.array([[p[3], 0, 0], [p[4], p[5], 0], [p[6], p[7], p[8]]])
        return np.linalg.norm((raw - p[:3]) @ g.T, axis=1) - bref

    p0 = np.array([0, 0, 0, 2.0, 0, 2.0, 0, 0, 2.0])
    sol = least_squares(res, p0, loss="soft_l1", f_scale=30.0)
    p = sol.x
    return p[:3], np.array([[p[3], 0, 0], [p[4], p[5], 0], [p[6], p[7], p[8]]])


def errs(offset, gain, d):
    s, n = physical_parameters(d["gain"])
    s2, n2 = physical_parameters(gain)
    return (np.max(np.abs((offset - d["offset"]) * s)), 100 * np.max(np.abs(s2 / s - 1)), np.max(np.abs(n2 - n)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--n", type=int, default=6000)
    a = ap.parse_args()
    tr = tb = 0.0
    worst_r = np.zeros(3)
    worst_b = np.zeros(3)
    for seed in range(a.seeds):
        d = synthetic_pass("tumble", n=a.n, seed=seed)
        t0 = time.perf_counter()
        cal = calibrate_scalar(d["raw"], d["bref"], high_lat_weights(d), PRIOR, t_ns=d["t_ns"])
        tr += time.perf_counter() - t0
        t0 = time.perf_counter()
        o_b, g_b = scipy_baseline(d["raw"], d["bref"])
        tb += time.perf_counter() - t0
        er, eb = errs(cal.offset, cal.gain, d), errs(o_b, g_b, d)
        worst_r, worst_b = np.maximum(worst_r, er), np.maximum(worst_b, eb)
        print(f"seed {seed}: recon offset {er[0]:5.2f} nT scale {er[1]:6.4f} % nonorth {er[2]:6.4f} deg | "
              f"scipy soft_l1 offset {eb[0]:5.2f} nT scale {eb[1]:6.4f} % nonorth {eb[2]:6.4f} deg")
    print(f"worst: recon {worst_r.round(4).tolist()}  scipy {worst_b.round(4).tolist()}  "
          f"(targets 2 nT, 0.1 %, 0.02 deg)")
    print(f"time per pass: recon {tr / a.seeds:.3f} s, scipy {tb / a.seeds:.3f} s, ratio {tr / tb:.2f} "
          "(recon also computes the honest covariance and observability)")


if __name__ == "__main__":
    main()
