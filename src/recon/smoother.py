"""Rauch-Tung-Striebel fixed-interval smoother on the MEKF error state (Bak 1999 eq. 7.2-7.5;
Rauch, Tung & Striebel 1965).

Backward recursion, with the forward pass's stored ``x_k|k, P_k|k, x_k+1|k, P_k+1|k, Phi(k+1,k)``::

    C_k   = P_k|k Phi^T P_k+1|k^-1                      (7.4)
    d_k+1 = x^s_k+1 ⊖ x_k+1|k                            (attitude: rotvec(q_pred^-1 ⊗ q_s), body)
    x^s_k = x_k|k ⊕ C_k d_k+1                            (7.5; attitude: q_filt ⊗ exp(dtheta/2))
    P^s_k = P_k|k + C_k (P^s_k+1 - P_k+1|k) C_k^T

so the smoothed corrections are applied multiplicatively; ``P^s <= P_k|k`` because
``P^s_k+1 <= P_k+1|k``.  The same kernel with ``manifold=False`` is the textbook linear RTS
(tested against filterpy's ``rts_smoother``).  :func:`_rts_gains` and :func:`_rts_recursion` are compiled with numba
and allocation-free per step; :func:`_rts_reference` is the same recursion in readable numpy
(``rts(..., reference=True)``; the tests compare them).
"""

from __future__ import annotations

import logging
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numba
import numpy as np

from .dynamics import Layout, nb_quat_mul, nb_quat_rotvec, nb_rotvec_quat
from .rotations_nb import nb_quat_rotvec3, nb_quat_times_exp
from .errors import ConvergenceError
from .rotations import quat_positive

log = logging.getLogger(__name__)

__all__ = ["Smoothed", "rts", "rts_linear", "rts_linear_reference"]

_PJ, _PE, _PM, _PR = 0, 1, 4, 7  # recon.mekf's par order (J, e(3), m(3), r)


@dataclass(frozen=True)
class Smoothed:
    """Smoothed products.  ``q_gcrs_from_body (N,4)`` (qw >= 0), ``w_body_rad_s (N,3)``,
    ``h_body_Nms (N,3)``, ``par (N,8)`` = [J, e_gcrs_nT(3), m_body_Am2(3), r (J rate, kg m^2/s)], ``P (N,n,n)`` smoothed
    error covariance, ``sigma_body_deg (N,3)``, ``spin_inertia_kgm2 (N,)``, ``spin_inertia_sigma_kgm2
    (N,)``, ``field_error_gcrs_nT (N,3)``, ``dipole_body_Am2 (N,3)``."""

    q_gcrs_from_body: np.ndarray
    w_body_rad_s: np.ndarray
    h_body_Nms: np.ndarray
    par: np.ndarray
    P: np.ndarray
    sigma_body_deg: np.ndarray
    spin_inertia_kgm2: np.ndarray
    spin_inertia_sigma_kgm2: np.ndarray
    field_error_gcrs_nT: np.ndarray
    dipole_body_Am2: np.ndarray


@numba.njit(cache=True, error_model="numpy")
def _chol_into(A, L, Linv, jitter):
    """Lower Cholesky factor of symmetric ``A`` into ``L`` (lower triangle written) and the
    reciprocals of its diagonal into ``Linv`` (the solves multiply instead of divide); with
    ``jitter`` the diagonal is first raised by ``jitter |A_ii| + 1e-300``.  False if a pivot is
    not positive (or NaN)."""
    n = A.shape[0]
    for j in range(n):
        s = A[j, j]
        if jitter > 0.0:
            s = s + (jitter * abs(A[j, j]) + 1e-300)
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        L[j, j] = d
        r = 1.0 / d
        Linv[j] = r
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s * r
    return True


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _rts_gains(Pf, Pp, phi, cut, drop, k0, k1, Xb):
    """The transposed RTS gains ``X_k = C_k^T = P-_k+1^-1 (Phi_k P_k|k)`` (eq. 7.4) for ``k`` in
    ``[k0, k1)`` into ``Xb[k - k0]`` (``Xb (>= k1 - k0, n, n)``).  They do not depend on the
    backward recursion, so :func:`_rts_backward` computes the next chunk's gains on a second
    core while :func:`_rts_recursion` runs.  Returns the number of steps whose ``P-`` was not
    positive definite (there ``X = 0``: the filtered values are kept).  ``cut (N,)`` int8, ``drop
    (4, n)`` bool: at a step with ``cut[k] = c > 0`` the gain conditions only on the components of
    ``x_k+1`` that ``drop[c]`` keeps (:func:`cut_masks`).

    Per step, without heap allocation: one Cholesky factorisation of ``P-`` and two triangular
    solves on the rows of ``Phi P`` (``P`` symmetric).  ``Phi P`` goes to BLAS (``np.dot`` into
    the preallocated output): at ``n = 10-13`` dgemm is ~3x the hand-written loops, whose short
    rows do not vectorise (kernel A/B 2026-12-21: 2.8 -> 1.9 us/step at n = 10)."""
    n = Pf.shape[1]
    L = np.zeros((n, n))
    Linv = np.empty(n)
    Pw = np.empty((n, n))
    nbad = 0
    for k in range(k1 - 1, k0 - 1, -1):
        X = Xb[k - k0]
        F = phi[k]
        P = Pf[k]
        Pn = Pp[k + 1]
        Pc = Pn
        ck = cut[k]
        dk = drop[ck]
        # a component of exactly zero predicted variance (the inertia's rate before any eclipse
        # transition) carries no information to condition on: left out like a cut's
        zv = False
        for r in range(n):
            if Pn[r, r] == 0.0:
                zv = True
        if ck > 0 or zv:
            # condition on the kept components of x_k+1 only (cut_masks): their block of P-,
            # identity elsewhere, and below the dropped rows of X = C^T zeroed
            for r in range(n):
                for c in range(n):
                    Pw[r, c] = 0.0 if (dk[r] or dk[c] or Pn[r, r] == 0.0 or Pn[c, c] == 0.0) else Pn[r, c]
                if dk[r] or Pn[r, r] == 0.0:
                    Pw[r, r] = 1.0
            Pc = Pw
        good = _chol_into(Pc, L, Linv, 0.0)
        if not good:
            # rounding made P- indefinite: retry with a relative jitter, else keep the filtered value
            good = _chol_into(Pc, L, Linv, 1e-9)
        if good:
            np.dot(F, P, X)  # X = Phi P (BLAS: ~3x the hand loop at n = 10-13)
            # solve L Y = X, then L^T X = Y
            for i in range(n):
                for l in range(i):
                    a = L[i, l]
                    for c in range(n):
                        X[i, c] -= a * X[l, c]
                dd = Linv[i]
                for c in range(n):
                    X[i, c] *= dd
            for i in range(n - 1, -1, -1):
                for l in range(i + 1, n):
                    a = L[l, i]
                    for c in range(n):
                        X[i, c] -= a * X[l, c]
                dd = Linv[i]
                for c in range(n):
                    X[i, c] *= dd
        else:
            nbad += 1
            for r in range(n):
                for c in range(n):
                    X[r, c] = 0.0
        if ck > 0 or zv:
            for r in range(n):
                if dk[r] or Pn[r, r] == 0.0:
                    for c in range(n):
                        X[r, c] = 0.0
    return nbad


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _rts_recursion(xf, Pf, xp, Pp, manifold, layout, xs, Ps, Xb, k0, k1):
    """The backward recursion (eq. 7.5) for ``k = k1 - 1 .. k0`` with the gains ``Xb[k - k0]`` of
    :func:`_rts_gains`, into ``xs`` (= ``xf`` on entry) and ``Ps`` (``Ps[k1]`` already smoothed;
    ``Ps[N-1] = Pf[N-1]``).  ``xf, xp (N, d)``: for ``manifold`` the full state rows ``[q(4),
    h(3), par(8)]``, else the linear state.  Per step, without heap allocation: ``dx = X^T d``
    and ``P^s = P + X^T ((P^s_k+1 - P-_k+1) X)`` on the upper triangle (mirrored, so exactly
    symmetric), its two ``n^3`` products in BLAS."""
    n = Pf.shape[1]
    W = np.empty((n, n))
    Dd = np.empty((n, n))
    M = np.empty((n, n))
    d = np.empty(n)
    dx = np.empty(n)
    i_j = layout[1]
    i_e = layout[2]
    i_m = layout[3]
    i_r = layout[5] if layout.shape[0] > 5 else -1
    for k in range(k1 - 1, k0 - 1, -1):
        X = Xb[k - k0]
        P = Pf[k]
        Pn = Pp[k + 1]
        Sn = Ps[k + 1]
        if manifold:
            # attitude: rotvec(q_pred^-1 ⊗ q_s) (body); the rest additive
            px, py, pz, pw = -xp[k + 1, 0], -xp[k + 1, 1], -xp[k + 1, 2], xp[k + 1, 3]
            sx, sy, sz, sw = xs[k + 1, 0], xs[k + 1, 1], xs[k + 1, 2], xs[k + 1, 3]
            rx = pw * sx + sw * px + py * sz - pz * sy
            ry = pw * sy + sw * py + pz * sx - px * sz
            rz = pw * sz + sw * pz + px * sy - py * sx
            rw = pw * sw - px * sx - py * sy - pz * sz
            d[0], d[1], d[2] = nb_quat_rotvec3(rx, ry, rz, rw)
            for i in range(3):
                d[3 + i] = xs[k + 1, 4 + i] - xp[k + 1, 4 + i]
            if i_j >= 0:
                d[i_j] = xs[k + 1, 7 + _PJ] - xp[k + 1, 7 + _PJ]
            if i_r >= 0:
                d[i_r] = xs[k + 1, 7 + _PR] - xp[k + 1, 7 + _PR]
            if i_e >= 0:
                for i in range(3):
                    d[i_e + i] = xs[k + 1, 7 + _PE + i] - xp[k + 1, 7 + _PE + i]
            if i_m >= 0:
                for i in range(3):
                    d[i_m + i] = xs[k + 1, 7 + _PM + i] - xp[k + 1, 7 + _PM + i]
        else:
            for i in range(n):
                d[i] = xs[k + 1, i] - xp[k + 1, i]
        # dx = C d = X^T d
        for c in range(n):
            dx[c] = 0.0
        for r in range(n):
            a = d[r]
            for c in range(n):
                dx[c] += X[r, c] * a
        if manifold:
            xs[k, 0], xs[k, 1], xs[k, 2], xs[k, 3] = nb_quat_times_exp(xf[k, 0], xf[k, 1], xf[k, 2], xf[k, 3],
                                                                       dx[0], dx[1], dx[2])
            for i in range(3):
                xs[k, 4 + i] = xf[k, 4 + i] + dx[3 + i]
            if i_j >= 0:
                xs[k, 7 + _PJ] = xf[k, 7 + _PJ] + dx[i_j]
            if i_r >= 0:
                xs[k, 7 + _PR] = xf[k, 7 + _PR] + dx[i_r]
            if i_e >= 0:
                for i in range(3):
                    xs[k, 7 + _PE + i] = xf[k, 7 + _PE + i] + dx[i_e + i]
            if i_m >= 0:
                for i in range(3):
                    xs[k, 7 + _PM + i] = xf[k, 7 + _PM + i] + dx[i_m + i]
        else:
            for i in range(n):
                xs[k, i] = xf[k, i] + dx[i]
        # W = (P^s_k+1 - P-_k+1) X, then P^s_k = P_k|k + X^T W (upper triangle, mirrored)
        for r in range(n):
            for c in range(n):
                Dd[r, c] = Sn[r, c] - Pn[r, c]
        np.dot(Dd, X, W)
        np.dot(X.T, W, M)
        Sk = Ps[k]
        for i in range(n):
            for c in range(i, n):
                Sk[i, c] = M[i, c] + P[i, c]
        for i in range(n):
            for c in range(i + 1, n):
                Sk[c, i] = Sk[i, c]


# steps per chunk of gains: 1024 x 13 x 13 doubles = 1.4 MB, read back while still in cache
_CHUNK = 1024
_helper = None
_helper_lock = threading.Lock()


def _helper_pool():
    global _helper
    if _helper is None:
        _helper = ThreadPoolExecutor(max_workers=1, thread_name_prefix="recon-rts")
    return _helper


def _rts_backward(xf, Pf, xp, Pp, phi, manifold, layout, xs, Ps, cut, drop, chunk: int = 0,
                  parallel: bool = True) -> int:
    """Eq. 7.4-7.5 backwards over chunks of :data:`_CHUNK` steps.  With two or more cores
    (``numba.config.NUMBA_NUM_THREADS``; ``recon batch`` sets 1 per worker) and no other smoother
    using the helper thread, the gains of the next chunk are computed on the helper while this
    thread runs the recursion of the current one (both release the GIL); otherwise, or with
    ``parallel=False``, one after the other.  The arithmetic is the same either way (bit-identical
    results; tested).  ``chunk``: steps per chunk (0: :data:`_CHUNK`).  Returns ``nbad``.
    Measured on one day at 1 Hz (orsted, n = 13, six alternating in-process runs): ``run_pass``
    0.24-1.16 s faster (mean 0.7 s of 5.6-6.6 s)."""
    N, n = Pf.shape[0], Pf.shape[1]
    size = int(chunk) if chunk > 0 else _CHUNK
    chunks = []
    k1 = N - 1
    while k1 > 0:
        k0 = max(0, k1 - size)
        chunks.append((k0, k1))
        k1 = k0
    if not chunks:
        return 0
    m = min(size, N - 1)
    bufs = [np.empty((m, n, n))]
    parallel = (parallel and len(chunks) >= 3 and int(numba.config.NUMBA_NUM_THREADS) >= 2
                and _helper_lock.acquire(blocking=False))
    if not parallel:
        nbad = 0
        for k0, k1 in chunks:
            nbad += _rts_gains(Pf, Pp, phi, cut, drop, k0, k1, bufs[0])
            _rts_recursion(xf, Pf, xp, Pp, manifold, layout, xs, Ps, bufs[0], k0, k1)
        return nbad
    try:
        pool = _helper_pool()
        bufs.append(np.empty((m, n, n)))
        k0, k1 = chunks[0]
        nbad = _rts_gains(Pf, Pp, phi, cut, drop, k0, k1, bufs[0])
        for i, (k0, k1) in enumerate(chunks):
            nxt = None
            if i + 1 < len(chunks):
                a, b = chunks[i + 1]
                nxt = pool.submit(_rts_gains, Pf, Pp, phi, cut, drop, a, b, bufs[(i + 1) % 2])
            try:
                _rts_recursion(xf, Pf, xp, Pp, manifold, layout, xs, Ps, bufs[i % 2], k0, k1)
            finally:
                if nxt is not None:
                    nbad += nxt.result()
        return nbad
    finally:
        _helper_lock.release()


def _run_rts(xf, Pf, xp, Pp, phi, manifold, layout, out=None, cut=None, drop=None):
    """Allocate the outputs with numpy (huge-page backed: fewer page faults than numba's
    allocator for ``N x n x n``) and run the compiled kernel.  Returns ``(xs, Ps, nbad)``.
    ``out``: a C-contiguous float64 array shaped like ``Pf`` (e.g. a view of a whole-pass
    buffer) that receives ``Ps``."""
    xf = np.ascontiguousarray(xf, float)
    Pf = np.ascontiguousarray(Pf, float)
    xs = xf.copy()
    if out is None:
        Ps = np.empty_like(Pf)
    else:
        Ps = out
        if (Ps.shape != Pf.shape or Ps.dtype != np.float64 or not Ps.flags.c_contiguous
                or not Ps.flags.writeable or np.may_share_memory(Ps, Pf)):
            raise ValueError(f"out must be a writeable C-contiguous float64 array of shape {Pf.shape} "
                             "not overlapping the filtered covariances")
    Ps[-1] = Pf[-1]
    nbad = _rts_backward(xf, Pf, np.ascontiguousarray(xp, float), np.ascontiguousarray(Pp, float),
                         np.ascontiguousarray(phi, float), manifold, np.asarray(layout, np.int64), xs, Ps,
                         np.zeros(len(xf), np.int8) if cut is None else np.ascontiguousarray(cut, np.int8),
                         np.zeros((4, Pf.shape[1]), np.bool_) if drop is None else np.ascontiguousarray(drop, np.bool_))
    return xs, Ps, nbad


def _rts_reference(xf, Pf, xp, Pp, phi, manifold, layout, cut=None, drop=None):
    """Readable numpy form of :func:`_rts_backward` (the compiled-vs-reference test): eq. 7.4
    with a Cholesky solve, the same jitter retry, eq. 7.5 in matrix form."""
    qmul, rotvec, expq = nb_quat_mul.py_func, nb_quat_rotvec.py_func, nb_rotvec_quat.py_func
    N, n = Pf.shape[0], Pf.shape[1]
    i_j, i_e, i_m = int(layout[1]), int(layout[2]), int(layout[3])
    i_r = int(layout[5]) if len(layout) > 5 else -1
    xs = np.array(xf, float)
    Ps = np.array(Pf, float)
    nbad = 0
    for k in range(N - 2, -1, -1):
        B = Pf[k] @ phi[k].T
        C = None
        Pk1 = Pp[k + 1]
        keep = np.diag(Pk1) != 0.0  # exactly zero variance: no information to condition on
        if cut is not None and cut[k] > 0:
            keep &= ~np.asarray(drop, bool)[cut[k]]
        if not keep.all():
            Pk1 = np.where(keep[:, None] & keep[None, :], Pk1, 0.0) + np.diag((~keep).astype(float))
        for jit in (0.0, 1e-9):
            A = Pk1 + np.diag(jit * np.abs(np.diag(Pk1)) + (1e-300 if jit > 0 else 0.0))
            try:
                Lc = np.linalg.cholesky(A)
            except np.linalg.LinAlgError:
                continue
            C = np.linalg.solve(Lc.T, np.linalg.solve(Lc, B.T)).T   # B A^-1
            break
        if C is None:
            nbad += 1
            C = np.zeros((n, n))
        C = C * keep[None, :]
        if manifold:
            d = np.zeros(n)
            qpc = xp[k + 1, 0:4] * np.array([-1.0, -1.0, -1.0, 1.0])
            d[0:3] = rotvec(qmul(qpc, xs[k + 1, 0:4]))
            d[3:6] = xs[k + 1, 4:7] - xp[k + 1, 4:7]
            if i_j >= 0:
                d[i_j] = xs[k + 1, 7 + _PJ] - xp[k + 1, 7 + _PJ]
            if i_r >= 0:
                d[i_r] = xs[k + 1, 7 + _PR] - xp[k + 1, 7 + _PR]
            if i_e >= 0:
                d[i_e:i_e + 3] = xs[k + 1, 7 + _PE:10 + _PE] - xp[k + 1, 7 + _PE:10 + _PE]
            if i_m >= 0:
                d[i_m:i_m + 3] = xs[k + 1, 7 + _PM:10 + _PM] - xp[k + 1, 7 + _PM:10 + _PM]
            dx = C @ d
            q = qmul(xf[k, 0:4], expq(dx[0:3]))
            xs[k, 0:4] = q / np.linalg.norm(q)
            xs[k, 4:7] = xf[k, 4:7] + dx[3:6]
            if i_j >= 0:
                xs[k, 7 + _PJ] = xf[k, 7 + _PJ] + dx[i_j]
            if i_r >= 0:
                xs[k, 7 + _PR] = xf[k, 7 + _PR] + dx[i_r]
            if i_e >= 0:
                xs[k, 7 + _PE:10 + _PE] = xf[k, 7 + _PE:10 + _PE] + dx[i_e:i_e + 3]
            if i_m >= 0:
                xs[k, 7 + _PM:10 + _PM] = xf[k, 7 + _PM:10 + _PM] + dx[i_m:i_m + 3]
        else:
            xs[k] = xf[k] + C @ (xs[k + 1] - xp[k + 1])
        Pk = Pf[k] + C @ (Ps[k + 1] - Pp[k + 1]) @ C.T
        Ps[k] = 0.5 * (Pk + Pk.T)
    return xs, Ps, nbad


def rts_linear(x_filt, P_filt, x_pred, P_pred, phi):
    """Textbook linear RTS (compiled).  ``x_filt, x_pred (N,n)``, ``P_* (N,n,n)`` (symmetric),
    ``phi[k]`` the transition k -> k+1.  Returns ``(x_smooth (N,n), P_smooth (N,n,n))``."""
    xs, Ps, nbad = _run_rts(x_filt, P_filt, x_pred, P_pred, phi, False, np.array([0, -1, -1, -1, 0, -1], np.int64))
    if nbad:
        raise ConvergenceError("RTS smoother: a predicted covariance is not positive definite; "
                               "increase the process noise")
    return xs, Ps


def rts_linear_reference(x_filt, P_filt, x_pred, P_pred, phi):
    """Plain numpy linear RTS (eq. 7.4-7.5 with ``numpy.linalg.inv``)."""
    xs = np.array(x_filt, float)
    Ps = np.array(P_filt, float)
    for k in range(len(xs) - 2, -1, -1):
        C = P_filt[k] @ phi[k].T @ np.linalg.inv(P_pred[k + 1])
        xs[k] = x_filt[k] + C @ (xs[k + 1] - x_pred[k + 1])
        Ps[k] = P_filt[k] + C @ (Ps[k + 1] - P_pred[k + 1]) @ C.T
    return xs, Ps


def largest_element(M: np.ndarray) -> np.ndarray:
    """(N,) the largest absolute element of each matrix ``M (N, m, m)``, 1 where that is 0 or not
    finite: the unit to take a covariance in before closed-form minors or a whitening, so that a
    lost filter's 1e200-1e307 rad^2 does not overflow them (scale-free tests and clips)."""
    big = np.max(np.abs(M.reshape(M.shape[0], -1)), axis=1)
    return np.where(np.isfinite(big) & (big > 0), big, 1.0)


def _psd(m: int, D: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """(N,) bool: the symmetric part of ``D (N, m, m)`` is positive semi-definite, for the samples
    ``ok (N,)`` (False elsewhere).  For ``m = 3`` in closed form: every principal minor >= 0 (the
    criterion for semi-definiteness; the leading minors alone are not enough); otherwise from the
    smallest eigenvalue."""
    out = np.zeros(D.shape[0], bool)
    if not ok.any():
        return out
    Dk = 0.5 * (D[ok] + np.swapaxes(D[ok], 1, 2))
    if m != 3:
        out[ok] = np.linalg.eigvalsh(Dk)[:, 0] >= 0.0
        return out
    Dk = Dk / largest_element(Dk)[:, None, None]  # semi-definiteness is scale-free
    a, b, c = Dk[:, 0, 0], Dk[:, 0, 1], Dk[:, 0, 2]
    e, f, i = Dk[:, 1, 1], Dk[:, 1, 2], Dk[:, 2, 2]
    det = a * (e * i - f * f) - b * (b * i - c * f) + c * (b * f - c * e)
    z = -1e-12  # rounding of a singular matrix (1e-12 of its largest element: far below rtol's 1e-9)
    out[ok] = ((a >= z) & (e >= z) & (i >= z) & (a * e - b * b >= z) & (a * i - c * c >= z) & (e * i - f * f >= z)
               & (det >= z))
    return out


def covariance_not_above(P: np.ndarray, bound: np.ndarray, rtol: float = 1e-9) -> tuple[np.ndarray, int]:
    """``(P', n)``: the ``(N, m, m)`` covariances ``P`` brought down to not above ``bound (N, m, m)``
    in the Loewner order, and the number of samples changed.  In the metric of the bound
    (``bound = L L^T``, ``W = L^-1 P L^-T = U diag(mu) U^T``) every eigenvalue above 1 is taken to 1:
    ``P' = L U diag(min(mu, 1)) U^T L^T``.  So ``P'`` is positive semi-definite, ``P' <= P`` and
    ``P' <= bound``, and ``P`` is unchanged along every direction in which it is already below
    (clipping the eigenvalues of ``bound - P`` instead can leave ``P'`` indefinite).  ``P`` is
    returned where it is not above (``mu <= 1 + rtol``) and where either is not finite or the bound
    not positive definite.  The RTS covariance of the optimal smoother never exceeds the filtered
    one (Rauch, Tung and Striebel 1965: ``P^s_k - P_k = C (P^s_k+1 - P-_k+1) C^T <= 0``); a forward
    pass whose H1 updates are Schmidt updates is not that filter: on freja passes up to 3 % of the
    samples came out above, by up to 28 % in variance (docs/validation.md, thirty-fourth to
    thirty-sixth sessions)."""
    P = np.asarray(P, float)
    B = np.asarray(bound, float)
    ok = np.all(np.isfinite(P.reshape(P.shape[0], -1)), axis=1) & np.all(np.isfinite(B.reshape(B.shape[0], -1)), axis=1)
    # the factorisations only where P may be above: (1 + rtol) B - P not positive semi-definite
    # (a batched eigen-decomposition over a day of samples costs 0.27 s; most samples are below)
    idx = np.flatnonzero(ok & ~_psd(P.shape[-1], (1.0 + rtol) * B - P, ok))
    if idx.size == 0:
        return P, 0
    Bs = 0.5 * (B[idx] + np.swapaxes(B[idx], 1, 2))
    pd = np.linalg.eigvalsh(Bs)[:, 0] > 0.0
    idx, Bs = idx[pd], Bs[pd]
    if idx.size == 0:
        return P, 0
    L = np.linalg.cholesky(Bs)
    Li = np.linalg.inv(L)
    Pk = P[idx]
    # W in units of P's largest element, its eigenvalues scaled back: a lost filter's 1e307 rad^2
    # overflowed W to inf and the eigen-decomposition raised (freja 1800 s, transverse moments 20 % off)
    u = largest_element(Pk)
    W = Li @ (0.5 * (Pk + np.swapaxes(Pk, 1, 2)) / u[:, None, None]) @ np.swapaxes(Li, 1, 2)
    fin = np.all(np.isfinite(W.reshape(W.shape[0], -1)), axis=1)
    idx, L, W, u = idx[fin], L[fin], W[fin], u[fin]
    mu, U = np.linalg.eigh(W)
    with np.errstate(over="ignore"):
        mu = mu * u[:, None]  # (inf where P is beyond the float range: clipped to 1 below)
    above = mu[:, -1] > 1.0 + rtol
    if not above.any():
        return P, 0
    LU = L[above] @ U[above]
    out = P.copy()
    out[idx[above]] = np.einsum("nij,nj,nkj->nik", LU, np.minimum(mu[above], 1.0), LU)
    return out, int(above.sum())


def _pack(q, h, par):
    return np.ascontiguousarray(np.concatenate([q, h, par], axis=1))


CUT_H1, CUT_TRANSITION = 1, 2  # cut kinds (bits): cut[k] = 3 is both


def cut_masks(forward) -> tuple:
    """Where the backward pass conditions on part of ``x_k+1`` only, and on which part.

    Two kinds of step, as bits of ``cut[k]``:

    * ``CUT_H1`` - into an H1-held stretch.  A spinner's filter updates phase, spin rate and
      inertia through a long disturbance with the H1 variance and holds the spin-axis direction
      and the field-error states (a Schmidt update, ``mekf`` H1 updates).  The RTS gain (eq. 7.4)
      assumes optimal updates: across such a stretch it moves the field-error states by the
      currents' size (a 400 nT current read as ~200 nT of reference error, with the phase turned
      0.5 deg to match, over the quiet samples before it; measured on freja seed 8, 600 s).  So at
      the last sample before a held stretch (in the filter's direction of time) the smoother
      conditions on the tilt of the smoothed ``x_k+1`` only - the held, current-free part.  freja
      Monte Carlo (2026-12-21): 20 x 600 s median 0.203 -> 0.153 deg, 12 x 1800 s pooled 0.302 ->
      0.155 deg, 100 % within 3 sigma.
    * ``CUT_TRANSITION`` - across an eclipse transition where the filter reset the inertia
      covariance (``ForwardPass.transition``).  The spin-axis moment then follows a thermal lag the
      filter models as a random walk; its lagging rate after the transition, carried back through
      the momentum, bent the smoothed rate before it by up to 56 urad/s while the filter there was
      right (freja 1800 s seed 10 without currents: phase -0.35 deg at a 0.11 deg sigma, 92 %
      within 3 sigma).  The step conditions on everything but the momentum and the inertia:
      the attitude at the transition still ties the two sides.

    Each is an RTS step on a marginal, ``C = (P Phi^T)[:, kept] (P-[kept, kept])^-1`` and ``P^s =
    P + C (P^s - P-)[kept, kept] C^T``: it conditions on less, so its covariance stays consistent.
    Returns ``(cut (N,) int8, drop (4, n) bool)`` (``drop[c]`` the components a step of kind ``c``
    leaves out), or ``(None, None)`` when there is no such step."""
    lay = forward.layout
    N = forward.t_ns.size
    cut = np.zeros(N, np.int8)
    drop = np.zeros((4, lay.n), bool)
    hold = forward.h1_held
    if hold is not None and hold.any():
        cut[:-1] |= np.where(~hold[:-1] & hold[1:], CUT_H1, 0).astype(np.int8)
        drop[CUT_H1] = True
        drop[CUT_H1, [a for a in range(3) if a != lay.spin_axis]] = False
    tr = forward.transition
    if tr is not None and lay.i_j >= 0 and np.any(tr[1:]):
        cut[:-1] |= np.where(np.asarray(tr, bool)[1:], CUT_TRANSITION, 0).astype(np.int8)
        drop[CUT_TRANSITION, 3:6] = True
        drop[CUT_TRANSITION, lay.i_j] = True
        if lay.i_r >= 0:
            drop[CUT_TRANSITION, lay.i_r] = True
    if not cut.any():
        return None, None
    drop[3] = drop[CUT_H1] | drop[CUT_TRANSITION]
    return cut, drop


def rts(forward, reference: bool = False, out=None, cuts: bool = True) -> Smoothed:
    """Smooth a :class:`recon.mekf.ForwardPass` (thesis 7.3.1).  ``reference=True`` runs the
    readable numpy recursion :func:`_rts_reference` for the compiled-vs-reference test.
    ``out``: preallocated ``(N, n, n)`` array the smoothed covariance is written into (compiled
    path only; :func:`recon.mekf.estimate` passes a view of a whole-pass buffer).  ``cuts``:
    condition on part of the state only into H1-held stretches and across eclipse transitions
    (:func:`cut_masks`)."""
    lay: Layout = forward.layout
    xf = _pack(forward.q_filt, forward.h_filt, forward.par_filt)
    xp = _pack(forward.q_pred, forward.h_pred, forward.par_pred)
    kern = _rts_reference if reference else _run_rts
    cut, drop = (None, None) if not cuts else cut_masks(forward)
    kw = {} if out is None or reference else {"out": out}
    xs, Ps, nbad = kern(xf, forward.P_filt, xp, forward.P_pred, forward.phi, True, lay.as_array(), cut=cut, drop=drop, **kw)
    if nbad:
        # a bad sample becomes a flag, not a crash: those steps keep their filtered values
        log.warning("RTS smoother: %d predicted covariances not positive definite; filtered values kept there "
                    "(increase [estimator] att_noise_rad_rtHz or torque_noise_Nm_rtHz)", nbad)
    q = quat_positive(xs[:, 0:4])
    h = xs[:, 4:7]
    par = xs[:, 7:]
    inr = np.broadcast_to(forward.inertia_kgm2, (len(q), 3)).copy()
    if lay.i_j >= 0:
        inr[:, lay.spin_axis] = par[:, _PJ]
        j_sig = np.sqrt(np.maximum(Ps[:, lay.i_j, lay.i_j], 0.0))
    else:
        j_sig = np.zeros(len(q))
    sig = np.degrees(np.sqrt(np.maximum(np.stack([Ps[:, i, i] for i in range(3)], axis=1), 0.0)))
    return Smoothed(q_gcrs_from_body=q, w_body_rad_s=h / inr, h_body_Nms=h, par=par, P=Ps, sigma_body_deg=sig,
                    spin_inertia_kgm2=inr[:, lay.spin_axis].copy(), spin_inertia_sigma_kgm2=j_sig,
                    field_error_gcrs_nT=par[:, _PE:_PE + 3].copy(), dipole_body_Am2=par[:, _PM:_PM + 3].copy())
