"""Block means: the attitude filter on the means of short runs of samples of a slowly turning body.

Issue 5 allows the filter to run at a decimated rate "if the output is interpolated consistently
and the uncertainty stays honest".  A gravity-gradient pointer sampled at 1 Hz turns its body-frame
field by ~0.1 deg per sample; a block of ``k`` consecutive samples then carries the information of
its ``k`` samples in their mean, to second order:

* the mean of ``z(t_j)`` differs from ``z`` at the mean time by ``z''/2 * var(t_j)`` (Taylor to
  second order; ``var(t_j) = dt^2 (k^2 - 1) / 12`` for ``k`` equally spaced samples), and for a
  field vector turning at ``w`` rad/s, ``|z''| <= w^2 |b|`` -- :func:`block_length` keeps that
  below ``tol_nT``, measured on the data;
* the reference field and the orbit are averaged over the same samples, so model and
  measurement carry the same second-order term;
* the white measurement variance of a mean of ``n`` samples is ``1/n`` of the per-sample one
  (``recon.mekf.run_forward(r_scale=...)``); the slow reference-field error is not averaged away
  and the filter's Gauss-Markov states carry it as before.

The products stay at every sample: the smoothed attitude is interpolated between block times
(spherical-linear, the rotation between neighbouring blocks is a fraction of a degree), the
covariance linearly, and the residuals are recomputed per sample (``recon.pipeline.expand_blocks``).
Pure functions on arrays (time first); no pandas.

What it costs (measured 2026-12-21, docs/validation.md): the filter's field-error states (a
Gauss-Markov process, 30 nT, 300 s) move by ~2.4 nT per second, against a per-sample variance of
~10 nT^2 -- a filter time constant of ~1 s, shorter than a 4 s mean.  Under the filter's own model a
mean then carries less than its samples did: on orsted the sigmas grow ~25 %, and over 30 seeds
the median error went 0.85 -> 0.89 deg with one seed lost (honestly: its sigma said so), for a
1 Hz day run 1.8x faster.  Hence a quick-look option (``[estimator] block_max_s``), off by default.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .rotations import quat_conj, quat_multiply, quat_positive, quat_to_rotvec, rotvec_to_quat


@dataclass(frozen=True)
class BlockPlan:
    """Which samples are averaged into which filter step.

    ``block (N,)`` int64: the block of each sample (-1: not in any block, i.e. unusable); ``count
    (M,)`` usable samples per block (>= 1); ``first (M,)`` the first sample of each block; ``t_ns
    (M,)`` int64 the mean time of each block's samples (strictly increasing); ``k`` the nominal
    block length in samples; ``rate_hz`` the sample rate the per-sample variance belongs to."""

    block: np.ndarray
    count: np.ndarray
    first: np.ndarray
    t_ns: np.ndarray
    k: int
    rate_hz: float

    @property
    def size(self) -> int:
        return int(self.count.size)


def field_turn_rate_rad_s(t_ns: np.ndarray, b_nT: np.ndarray, usable: np.ndarray, percentile: float = 99.0) -> float:
    """How fast the measured field turns: the ``percentile`` of the angle between consecutive usable
    samples ``(N,3)`` (any frame fixed to the sensor) per second.  Sensor noise adds to it (the
    estimate errs towards shorter blocks)."""
    t = np.asarray(t_ns, np.int64)
    b = np.asarray(b_nT, float)
    ok = np.asarray(usable, bool) & np.all(np.isfinite(b), axis=1)
    pair = ok[1:] & ok[:-1]
    if pair.sum() < 10:
        return float("inf")
    b0, b1 = b[:-1][pair], b[1:][pair]
    dt = np.diff(t)[pair] * 1e-9
    c = np.einsum("ij,ij->i", b0, b1)
    s = np.linalg.norm(np.cross(b0, b1), axis=1)
    rate = np.arctan2(s, c) / np.maximum(dt, 1e-9)
    return float(np.percentile(rate, percentile))


def block_length(t_ns: np.ndarray, b_nT: np.ndarray, usable: np.ndarray, max_block_s: float, tol_nT: float,
                 b_mag_nT: np.ndarray | None = None) -> int:
    """Samples per block: the largest ``k`` with ``w^2 |b| dt^2 (k^2 - 1) / 24 <= tol_nT`` (the
    second-order error of a mean, module docstring; ``w`` :func:`field_turn_rate_rad_s` of ``b_nT
    (N,3)`` -- raw readings will do, only directions count --, ``|b|`` the 99th percentile of
    ``b_mag_nT (N,)`` (default ``|b_nT|``), ``dt`` the median interval) and ``k dt <= max_block_s``.
    1 (no averaging) for fast spinners, short passes or ``max_block_s <= 0``."""
    t = np.asarray(t_ns, np.int64)
    if max_block_s <= 0 or t.size < 100:
        return 1
    dt = float(np.median(np.diff(t))) * 1e-9
    if not dt > 0:
        return 1
    use = np.asarray(usable, bool)
    w = field_turn_rate_rad_s(t, b_nT, use)
    mag = (np.linalg.norm(np.asarray(b_nT, float), axis=1) if b_mag_nT is None else np.asarray(b_mag_nT, float))[use]
    bmax = float(np.nanpercentile(mag, 99.0)) if mag.size else float("nan")
    if not (np.isfinite(w) and np.isfinite(bmax)) or bmax <= 0:
        return 1
    curv = w * w * bmax * dt * dt / 24.0
    k_tol = np.sqrt(1.0 + tol_nT / curv) if curv > 0 else np.inf
    k = int(min(np.floor(k_tol), np.floor(max_block_s / dt + 1e-9)))
    return max(k, 1)


def plan_blocks(t_ns: np.ndarray, usable: np.ndarray, k: int, rate_hz: float | None = None) -> BlockPlan:
    """Consecutive usable samples ``k`` at a time; a block also ends at a gap (an interval longer
    than 1.5 median intervals), so it never spans missing data.  Unusable samples belong to no
    block (the products interpolate over them, as the sample-by-sample filter propagates)."""
    t = np.asarray(t_ns, np.int64)
    use = np.asarray(usable, bool)
    n = t.size
    dt = float(np.median(np.diff(t))) if n > 1 else 1e9
    rate = 1e9 / dt if rate_hz is None else float(rate_hz)
    k = max(int(k), 1)
    idx = np.flatnonzero(use)
    block = np.full(n, -1, np.int64)
    if idx.size == 0:
        return BlockPlan(block, np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), k, rate)
    # runs of usable samples without a gap between them (an unusable sample is not a gap: its time is there)
    brk = np.zeros(idx.size, bool)
    brk[1:] = np.diff(t[idx]) > 1.5 * dt * (idx[1:] - idx[:-1])
    run = np.cumsum(brk)
    run_start = np.flatnonzero(np.r_[True, brk[1:]])
    rank = np.arange(idx.size) - run_start[run]
    blk_local = rank // k
    # global block number: blocks of earlier runs first
    nblk_run = np.bincount(run, weights=None, minlength=run.max() + 1)  # samples per run
    nblk_run = (nblk_run + k - 1) // k
    offset = np.concatenate([[0], np.cumsum(nblk_run)[:-1]])
    b = offset[run] + blk_local
    block[idx] = b
    M = int(b[-1]) + 1
    count = np.bincount(b, minlength=M).astype(np.int64)
    first = np.full(M, n, np.int64)
    np.minimum.at(first, b, idx)
    t0 = t[first]
    dsum = np.bincount(b, weights=(t[idx] - t0[b]).astype(float), minlength=M)
    t_blk = t0 + np.round(dsum / count).astype(np.int64)
    return BlockPlan(block, count, first, t_blk, k, rate)


def block_mean(x: np.ndarray, plan: BlockPlan) -> np.ndarray:
    """Mean ``(M, ...)`` over each block's samples of ``x (N, ...)`` (float)."""
    x = np.asarray(x, float)
    m = plan.block >= 0
    b = plan.block[m]
    flat = x[m].reshape(b.size, -1)
    out = np.zeros((plan.size, flat.shape[1]))
    np.add.at(out, b, flat)
    out /= plan.count[:, None]
    return out.reshape((plan.size,) + x.shape[1:])


def block_any(x: np.ndarray, plan: BlockPlan) -> np.ndarray:
    """``(M,)`` True where any of a block's samples is True in ``x (N,)`` bool."""
    m = plan.block >= 0
    return np.bincount(plan.block[m], weights=np.asarray(x, bool)[m].astype(float), minlength=plan.size) > 0


def _bracket(t_blk: np.ndarray, t: np.ndarray):
    """Neighbouring block indices ``(j0, j1)`` of each time and the fraction ``f`` in [0, 1] from
    ``j0`` to ``j1`` (clamped at the ends)."""
    j1 = np.clip(np.searchsorted(t_blk, t, side="left"), 1, max(t_blk.size - 1, 1))
    j0 = j1 - 1
    if t_blk.size == 1:
        z = np.zeros(t.size, np.int64)
        return z, z, np.zeros(t.size)
    span = (t_blk[j1] - t_blk[j0]).astype(float)
    f = np.clip((t - t_blk[j0]).astype(float) / np.maximum(span, 1.0), 0.0, 1.0)
    return j0, j1, f


def interp_linear(t_blk: np.ndarray, x: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``x (M, ...)`` at block times, linearly interpolated to ``t (N,)`` (held beyond the ends)."""
    j0, j1, f = _bracket(np.asarray(t_blk, np.int64), np.asarray(t, np.int64))
    x = np.asarray(x, float)
    fs = f.reshape((-1,) + (1,) * (x.ndim - 1))
    return x[j0] * (1.0 - fs) + x[j1] * fs


def interp_attitude(t_blk: np.ndarray, q_blk: np.ndarray, w_blk: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Attitude ``q_gcrs_from_body (M,4)`` at block times at every ``t (N,)``: spherical-linear
    between neighbouring blocks; before the first / after the last block rotated on with that
    block's body rate ``w_blk (M,3)`` rad/s (``q(t) = q_b ⊗ exp(w (t - t_b) / 2)``)."""
    tb = np.asarray(t_blk, np.int64)
    tt = np.asarray(t, np.int64)
    q = np.asarray(q_blk, float)
    j0, j1, f = _bracket(tb, tt)
    d = quat_to_rotvec(quat_multiply(quat_conj(q[j0]), q[j1]))  # body-frame rotation j0 -> j1
    out = quat_multiply(q[j0], rotvec_to_quat(d * f[:, None]))
    for sel, j in ((tt < tb[0], 0), (tt > tb[-1], tb.size - 1)):
        if np.any(sel):
            dt = (tt[sel] - tb[j]) * 1e-9
            out[sel] = quat_multiply(np.broadcast_to(q[j], (int(sel.sum()), 4)),
                                     rotvec_to_quat(np.asarray(w_blk, float)[j][None, :] * dt[:, None]))
    return quat_positive(out)


def members_value(x: np.ndarray, plan: BlockPlan, fill=np.nan) -> np.ndarray:
    """``x (M, ...)`` per block spread to the samples of each block; ``fill`` elsewhere."""
    x = np.asarray(x)
    out = np.full((plan.block.size,) + x.shape[1:], fill, dtype=np.result_type(x.dtype, np.asarray(fill).dtype))
    m = plan.block >= 0
    out[m] = x[plan.block[m]]
    return out
