"""Benchmark: recon.field IGRF-14 synthesis vs ppigrf on the same 100,000 LEO points.

Run: ``.venv/bin/python benchmarks/bench_field.py [N]``.  Prints both timings, the ratio and
the largest difference (nT) in one process.  Points: uniform on the sphere, geodetic altitude
300-800 km, one epoch (2021-03-28, ppigrf evaluates one date per call); recon is also timed
with a distinct time per point (a telemetry-like 1 Hz series), which ppigrf cannot do.
The numba kernel is compiled (or loaded from cache) before timing.
"""

from __future__ import annotations

import datetime as dt
import sys
import time

import numpy as np
import ppigrf

from recon import field


def best_of(fn, repeat: int) -> tuple[float, object]:
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main(n: int = 100_000) -> None:
    rng = np.random.default_rng(20240601)
    lat = np.degrees(np.arcsin(rng.uniform(-1.0, 1.0, n)))
    lon = rng.uniform(-180.0, 180.0, n)
    alt = rng.uniform(300.0, 800.0, n)
    date = dt.datetime(2021, 3, 28)
    t0_ns = np.datetime64("2021-03-28T00:00:00", "ns").astype(np.int64)
    t_one = np.full(n, t0_ns)
    t_series = t0_ns + np.arange(n, dtype=np.int64) * 1_000_000_000  # 1 Hz

    field.igrf_ned(t_one[:10], lat[:10], lon[:10], alt_km=alt[:10])  # JIT compile / cache load

    t_pp, (be, bn, bu) = best_of(lambda: ppigrf.igrf(lon, lat, alt, date), 1)
    b_pp = np.c_[bn.ravel(), be.ravel(), -bu.ravel()]
    t_nb, b_nb = best_of(lambda: field.igrf_ned(t_one, lat, lon, alt_km=alt), 5)
    t_np, b_np = best_of(lambda: field.igrf_ned(t_one, lat, lon, alt_km=alt, backend="numpy"), 2)
    t_ser, _ = best_of(lambda: field.igrf_ned(t_series, lat, lon, alt_km=alt), 5)

    # ppigrf interpolates coefficients linearly in time, IGRF (and recon) in decimal year;
    # on 2021-03-28 the two differ by ~1e-4 yr, so compare recon at ppigrf's effective year.
    e2020, e2025 = np.datetime64("2020-01-01"), np.datetime64("2025-01-01")
    frac = (np.datetime64("2021-03-28") - e2020) / (e2025 - e2020)
    y_pp = 2020.0 + 5.0 * float(frac)
    b_eq = field.igrf_ned_decimal_year(y_pp, lat, lon, alt_km=alt)
    d_nT = np.abs(b_eq - b_pp).max()

    print(f"points: {n}, nmax = 13, LEO geodetic altitudes 300-800 km")
    print(f"ppigrf.igrf (one date)           : {t_pp*1e3:9.1f} ms  ({t_pp/n*1e9:7.0f} ns/point)")
    print(f"recon numba  (one date)          : {t_nb*1e3:9.1f} ms  ({t_nb/n*1e9:7.0f} ns/point)")
    print(f"recon numba  (a time per point)  : {t_ser*1e3:9.1f} ms  ({t_ser/n*1e9:7.0f} ns/point)")
    print(f"recon numpy reference (one date) : {t_np*1e3:9.1f} ms  ({t_np/n*1e9:7.0f} ns/point)")
    print(f"speed-up numba vs ppigrf         : {t_pp/t_nb:9.1f} x (per-point times: {t_pp/t_ser:.1f} x)")
    print(f"speed-up numpy vs ppigrf         : {t_pp/t_np:9.1f} x")
    print(f"max |recon - ppigrf| (NED)       : {d_nT:.2e} nT")
    print(f"max |numba - numpy|              : {np.abs(b_nb - b_np).max():.2e} nT")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 100_000)
