"""Benchmark: vectorised TEME -> GCRS for 1,000,000 epochs vs a per-sample ERFA loop.

Baseline (same process): a Python loop calling, per epoch, ``erfa.c2t06a`` (the full IAU
2006/2000A celestial-to-terrestrial matrix) and ``erfa.gmst82`` + the TEME rotation, i.e. what
a straightforward implementation would do. The loop runs on a subsample and is scaled to N.
Requirement (issue 2): ratio >= 20. Also prints the accuracy of the vectorised route against
the loop (micro-arcseconds), and the vectorised Sun ephemeris speed.

Run: ``.venv/bin/python benchmarks/bench_frames.py [N] [N_LOOP]``
"""

from __future__ import annotations

import sys
import time

import erfa
import numpy as np

from recon import frames as F
from recon import sun as S
from recon import time as T


def per_sample_teme_to_gcrs(t_ns: np.ndarray, eop) -> np.ndarray:
    tt1, tt2 = T.jd_tt(t_ns)
    u1, u2 = T.jd_ut1(t_ns, eop)
    xp, yp = eop.polar_motion_rad(t_ns)
    out = np.empty((t_ns.size, 3, 3))
    for i in range(t_ns.size):
        c2t = erfa.c2t06a(tt1[i], tt2[i], u1[i], u2[i], xp[i], yp[i])  # GCRS -> ITRS
        g = erfa.gmst82(u1[i], u2[i])
        teme_to_pef = erfa.rz(g, np.eye(3))
        w = erfa.pom00(xp[i], yp[i], 0.0)
        out[i] = c2t.T @ (w @ teme_to_pef)
    return out


def main(n: int = 1_000_000, n_loop: int = 5_000) -> float:
    eop = T.load_eop(T.default_eop_path())
    eop_nodxdy = T.EOP(eop.node_mjd_utc, eop.node_ut1_minus_utc_s, eop.node_xp_arcsec,
                       eop.node_yp_arcsec, source="finals2000A without dX/dY (as c2t06a)")
    t0 = np.datetime64("2020-03-01T00:00:00", "ns").astype(np.int64)
    t = t0 + np.arange(n, dtype=np.int64) * 1_000_000_000  # 1 Hz, ~11.6 days

    start = time.perf_counter()
    m = F.teme_to_gcrs_matrix(t, eop_nodxdy)
    t_vec = time.perf_counter() - start

    idx = np.linspace(0, n - 1, n_loop).astype(int)
    start = time.perf_counter()
    ref = per_sample_teme_to_gcrs(t[idx], eop_nodxdy)
    t_loop = (time.perf_counter() - start) * n / n_loop

    d = np.matmul(np.swapaxes(m[idx], 1, 2), ref)
    w = np.stack([d[:, 2, 1] - d[:, 1, 2], d[:, 0, 2] - d[:, 2, 0], d[:, 1, 0] - d[:, 0, 1]], 1)
    err_uas = np.linalg.norm(w, axis=1).max() / 2 / (np.pi / 648000) * 1e6

    start = time.perf_counter()
    F.teme_to_gcrs(t, np.tile([7000.0, 0, 0], (n, 1)), np.tile([0, 7.5, 0.0], (n, 1)), eop)
    t_state = time.perf_counter() - start
    start = time.perf_counter()
    S.sun_gcrs_km(t)
    t_sun = time.perf_counter() - start

    ratio = t_loop / t_vec
    print(f"N = {n:,} epochs at 1 Hz")
    print(f"vectorised teme_to_gcrs_matrix : {t_vec:8.3f} s")
    print(f"per-sample ERFA loop (scaled)  : {t_loop:8.3f} s  (from {n_loop:,} samples)")
    print(f"ratio                          : {ratio:8.1f} x   (requirement >= 20 x)")
    print(f"max angle vs loop              : {err_uas:8.3f} micro-arcsec (requirement < 1000)")
    print(f"teme_to_gcrs state (r, v)      : {t_state:8.3f} s")
    print(f"sun_gcrs_km                    : {t_sun:8.3f} s")
    return ratio


if __name__ == "__main__":
    args = [int(a) for a in sys.argv[1:]]
    main(*args)
