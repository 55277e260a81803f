"""Forward MEKF + RTS smoother vs filterpy's KalmanFilter + rts_smoother at the same state size.

Run: ``.venv/bin/python benchmarks/bench_filter.py [--steps N] [--repeat K] [--no-day]``.  Prints
microseconds per step for both and the ratio (issue 5 target: recon >= 30x faster per step), the
same for recon into output arrays allocated once and reused (the kernels without first touch), and
the time of a full ``recon.mekf.estimate`` on one day of 1 Hz telemetry (target: < 5 s for the
whole run).  Each side is timed ``K`` times and its best run reported (the machine is shared:
single runs vary by tens of percent); both sides get the same treatment.

Both sides run at the same state size and keep every step's covariance: filterpy's standard
``KalmanFilter.predict``/``update`` loop storing ``x, P`` per step, then ``rts_smoother``; recon's
``run_forward`` (which stores ``P-, P+`` and ``Phi`` per step, the smoother's inputs) and
``smoother.rts``, both timed from their Python entry points.  The filterpy baseline does
strictly less work per step than recon (a linear predict with a fixed F and Q, a 3-vector
update, and its RTS smoother); recon's step also integrates the nonlinear dynamics, builds the
Jacobian, discretises the process noise and runs CUSUM/gating.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from filterpy.kalman import KalmanFilter, rts_smoother

from recon import mekf, smoother
from recon.sim.synthetic import dipole_spinner_pass


def synthetic_pass(n_steps: int, rate_hz: float, spin_rad_s: float, seed: int = 0):
    """Torque-free major-axis spinner in a dipole field along a 7000 km, 63 deg orbit."""
    return dipole_spinner_pass(n_steps, rate_hz, spin_rad_s, seed=seed)


def bench_recon(n_steps: int, rate_hz: float, spin: float, repeat: int = 1):
    t_ns, z, b, r, q, w = synthetic_pass(n_steps, rate_hz, spin)
    inr = np.array([118.0, 131.0, 159.7])
    kw = dict(q0=q[0], w0_body_rad_s=w, kind="spinner", noise_nT=1.5)
    fw = mekf.run_forward(t_ns[:50], z[:50], b[:50], r[:50], None, None, inr, **kw)  # compile
    smoother.rts(fw)
    n = fw.layout.n
    fwd = smo = np.inf
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        fw = mekf.run_forward(t_ns, z, b, r, None, None, inr, **kw)
        t1 = time.perf_counter()
        smoother.rts(fw)
        t2 = time.perf_counter()
        fwd, smo = min(fwd, (t1 - t0) / n_steps), min(smo, (t2 - t1) / n_steps)
        del fw
    return n, fwd, smo


def bench_recon_reused(n_steps: int, rate_hz: float, spin: float, repeat: int = 1):
    """As :func:`bench_recon`, into ``(N, n, n)`` arrays allocated once and reused (what the
    pipeline's re-estimates do): the kernels alone, without the first touch of fresh memory
    (1.8-2.1 ms per MB on this host)."""
    t_ns, z, b, r, q, w = synthetic_pass(n_steps, rate_hz, spin)
    inr = np.array([118.0, 131.0, 159.7])
    kw = dict(q0=q[0], w0_body_rad_s=w, kind="spinner", noise_nT=1.5)
    fw = mekf.run_forward(t_ns[:50], z[:50], b[:50], r[:50], None, None, inr, **kw)
    bufs = [np.zeros((n_steps, fw.layout.n, fw.layout.n)) for _ in range(4)]  # zeros: touched once here
    fwd = smo = np.inf
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        fw = mekf.run_forward(t_ns, z, b, r, None, None, inr, out=tuple(bufs[:3]), **kw)
        t1 = time.perf_counter()
        smoother.rts(fw, out=bufs[3])
        t2 = time.perf_counter()
        fwd, smo = min(fwd, (t1 - t0) / n_steps), min(smo, (t2 - t1) / n_steps)
        del fw
    return fwd, smo


def bench_filterpy(n: int, n_steps: int, repeat: int = 1):
    """Best of ``repeat`` runs of :func:`_filterpy_once`."""
    runs = [_filterpy_once(n, n_steps) for _ in range(max(1, repeat))]
    return min(r[0] for r in runs), min(r[1] for r in runs)


def _filterpy_once(n: int, n_steps: int):
    rng = np.random.default_rng(1)
    kf = KalmanFilter(dim_x=n, dim_z=3)
    A = rng.standard_normal((n, n)) * 1e-3
    kf.F = np.eye(n) + A
    kf.Q = np.eye(n) * 1e-6
    kf.H = rng.standard_normal((3, n))
    kf.R = np.eye(3) * 2.0
    kf.P = np.eye(n)
    zs = rng.standard_normal((n_steps, 3))
    t0 = time.perf_counter()
    xs, ps = np.empty((n_steps, n)), np.empty((n_steps, n, n))
    for k in range(n_steps):
        kf.predict()
        kf.update(zs[k])
        xs[k] = kf.x[:, 0]
        ps[k] = kf.P
    t1 = time.perf_counter()
    rts_smoother(xs, ps, [kf.F] * n_steps, [kf.Q] * n_steps)
    t2 = time.perf_counter()
    return (t1 - t0) / n_steps, (t2 - t1) / n_steps


def bench_day():
    """One day of 1 Hz telemetry through the whole estimator (init, forward, smoother, 2nd pass)."""
    n = 86400
    t_ns, z, b, r, q, w = synthetic_pass(n, 1.0, 0.0011)  # a slowly turning (orbit-rate) body
    inr = np.array([118.0, 131.0, 159.7])
    mekf.estimate(t_ns[:400], z[:400], b[:400], r[:400], None, None, inr, "spinner", 1.5, q0=q[0], w0_body_rad_s=w)
    t0 = time.perf_counter()
    est = mekf.estimate(t_ns, z, b, r, None, None, inr, "spinner", 1.5, q0=q[0], w0_body_rad_s=w)
    dt = time.perf_counter() - t0
    return dt, est


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--repeat", type=int, default=3, help="runs per side; the best is reported")
    ap.add_argument("--no-day", action="store_true")
    a = ap.parse_args()
    n, fwd, smo = bench_recon(a.steps, 16.0, 1.05, a.repeat)
    fpf, fps = bench_filterpy(n, min(a.steps, 5000), a.repeat)
    ours, theirs = fwd + smo, fpf + fps
    print(f"state size n={n}, {a.steps} steps (spinner 10 rpm at 16 Hz), best of {max(1, a.repeat)} runs per side")
    print(f"recon   forward {fwd * 1e6:8.2f} us/step  smoother {smo * 1e6:8.2f} us/step  total {ours * 1e6:8.2f}")
    print(f"filterpy predict+update {fpf * 1e6:8.2f} us/step  rts {fps * 1e6:8.2f} us/step  total {theirs * 1e6:8.2f}")
    print(f"ratio filterpy/recon per step: {theirs / ours:.1f}x  (target >= 30x)")
    rf, rs = bench_recon_reused(a.steps, 16.0, 1.05, a.repeat)
    print(f"recon into reused arrays (the pipeline's re-estimates; no first touch): forward {rf * 1e6:.2f} + "
          f"smoother {rs * 1e6:.2f} us/step, {theirs / (rf + rs):.1f}x filterpy (its own arrays fresh)")
    if not a.no_day:
        dt, est = bench_day()
        print(f"one day of 1 Hz telemetry (86400 steps), whole estimate(): {dt:.2f} s  (target < 5 s)")


if __name__ == "__main__":
    main()
