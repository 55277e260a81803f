"""Rauch-Tung-Striebel fixed-interval smoother on the MEKF error state (Bak 1999 eq. 7.2-7.5;
Rauch, Tung & Striebel 1965).

Backward recursion, with the forward pass's stored ``x_k|k, P_k|k, x_k+1|k, P_k+1|k, Phi(k+1,k)``::

    C_k   = P_k|k Phi^T P_k+1|k^-1                      (7.4)
    d_k+1 = x^s_k+1 ⊖ x_k+1|k                            (attitude: rotvec(q_pred^-1 ⊗ q_s), body)
    x^s_k = x_k|k ⊕ C_k d_k+1                            (7.5; attitude: q_filt ⊗ exp(dtheta/2))
    P^s_k = P_k|k + C_k (P^s_k+1 - P_k+1|k) C_k^T

so the smoothed corrections are applied multiplicatively; ``P^s <= P_k|k`` because
``P^s_k+1 <= P_k+1|k``.  The same kernel with ``manifold=False`` is the textbook linear RTS
(tested against filterpy's ``rts_smoother``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numba
import numpy as np

from .dynamics import Layout, nb_mmt, nb_quat_mul, nb_quat_rotvec, nb_rotvec_quat, nb_sandwich
from .errors import ConvergenceError
from .rotations import quat_positive

log = logging.getLogger(__name__)

__all__ = ["Smoothed", "rts", "rts_linear", "rts_linear_reference"]

_PJ, _PE, _PM = 0, 1, 4


@dataclass(frozen=True)
class Smoothed:
    """Smoothed products.  ``q_gcrs_from_body (N,4)`` (qw >= 0), ``w_body_rad_s (N,3)``,
    ``h_body_Nms (N,3)``, ``par (N,7)`` = [J, e_gcrs_nT(3), m_body_Am2(3)], ``P (N,n,n)`` smoothed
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


@numba.njit(cache=True)
def _chol_solve_T(Pp, B):
    """``X = B Pp^-1`` for symmetric positive definite ``Pp`` (Cholesky); returns (X, ok)."""
    n = Pp.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        s = Pp[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if s <= 0.0:
            return B * np.nan, False
        L[j, j] = np.sqrt(s)
        for i in range(j + 1, n):
            s = Pp[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    # solve Pp X^T = B^T  ->  X = (Pp^-1 B^T)^T
    m = B.shape[0]
    X = np.empty((m, n))
    y = np.empty(n)
    for r in range(m):
        for i in range(n):
            s = B[r, i]
            for k in range(i):
                s -= L[i, k] * y[k]
            y[i] = s / L[i, i]
        for i in range(n - 1, -1, -1):
            s = y[i]
            for k in range(i + 1, n):
                s -= L[k, i] * X[r, k]
            X[r, i] = s / L[i, i]
    return X, True


@numba.njit(cache=True)
def _rts_kernel(xf, Pf, xp, Pp, phi, manifold, layout):
    """Backward pass.  ``xf, xp (N, d)``: for ``manifold`` the full state rows
    ``[q(4), h(3), par(7)]``, else the linear state.  Returns ``(xs, Ps, ok)``."""
    N = xf.shape[0]
    n = Pf.shape[1]
    xs = xf.copy()
    Ps = Pf.copy()
    nbad = 0
    for k in range(N - 2, -1, -1):
        B = nb_mmt(Pf[k], phi[k])
        C, good = _chol_solve_T(Pp[k + 1], B)
        if not good:
            # rounding made P- indefinite: retry with a relative jitter, else keep the filtered value
            J = Pp[k + 1].copy()
            for i in range(n):
                J[i, i] += 1e-9 * abs(J[i, i]) + 1e-300
            C, good = _chol_solve_T(J, B)
            if not good:
                nbad += 1
                C = np.zeros((n, n))
        d = np.empty(n)
        if manifold:
            qp = xp[k + 1, 0:4]
            qs = xs[k + 1, 0:4]
            qpc = np.array([-qp[0], -qp[1], -qp[2], qp[3]])
            d[0:3] = nb_quat_rotvec(nb_quat_mul(qpc, qs))
            d[3:6] = xs[k + 1, 4:7] - xp[k + 1, 4:7]
            if layout[1] >= 0:
                d[layout[1]] = xs[k + 1, 7 + _PJ] - xp[k + 1, 7 + _PJ]
            if layout[2] >= 0:
                for i in range(3):
                    d[layout[2] + i] = xs[k + 1, 7 + _PE + i] - xp[k + 1, 7 + _PE + i]
            if layout[3] >= 0:
                for i in range(3):
                    d[layout[3] + i] = xs[k + 1, 7 + _PM + i] - xp[k + 1, 7 + _PM + i]
            dx = C @ d
            q = nb_quat_mul(xf[k, 0:4], nb_rotvec_quat(dx[0:3]))
            q = q / np.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
            xs[k, 0:4] = q
            xs[k, 4:7] = xf[k, 4:7] + dx[3:6]
            if layout[1] >= 0:
                xs[k, 7 + _PJ] = xf[k, 7 + _PJ] + dx[layout[1]]
            if layout[2] >= 0:
                for i in range(3):
                    xs[k, 7 + _PE + i] = xf[k, 7 + _PE + i] + dx[layout[2] + i]
            if layout[3] >= 0:
                for i in range(3):
                    xs[k, 7 + _PM + i] = xf[k, 7 + _PM + i] + dx[layout[3] + i]
        else:
            d = xs[k + 1] - xp[k + 1]
            xs[k] = xf[k] + C @ d
        Ps[k] = nb_sandwich(C, Ps[k + 1] - Pp[k + 1], Pf[k])
    return xs, Ps, nbad


def rts_linear(x_filt, P_filt, x_pred, P_pred, phi):
    """Textbook linear RTS (compiled).  ``x_filt, x_pred (N,n)``, ``P_* (N,n,n)``, ``phi[k]`` the
    transition k -> k+1.  Returns ``(x_smooth (N,n), P_smooth (N,n,n))``."""
    xs, Ps, nbad = _rts_kernel(np.ascontiguousarray(x_filt, float), np.ascontiguousarray(P_filt, float),
                               np.ascontiguousarray(x_pred, float), np.ascontiguousarray(P_pred, float),
                               np.ascontiguousarray(phi, float), False, np.array([0, -1, -1, -1, 0], np.int64))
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


def _pack(q, h, par):
    return np.ascontiguousarray(np.concatenate([q, h, par], axis=1))


def rts(forward, reference: bool = False) -> Smoothed:
    """Smooth a :class:`recon.mekf.ForwardPass` (thesis 7.3.1).  ``reference=True`` runs the
    interpreted kernel (same code, not compiled) for the compiled-vs-reference test."""
    lay: Layout = forward.layout
    xf = _pack(forward.q_filt, forward.h_filt, forward.par_filt)
    xp = _pack(forward.q_pred, forward.h_pred, forward.par_pred)
    kern = _rts_kernel.py_func if reference else _rts_kernel
    xs, Ps, nbad = kern(xf, forward.P_filt, xp, forward.P_pred, forward.phi, True, lay.as_array())
    if nbad:
        # a bad sample becomes a flag, not a crash: those steps keep their filtered values
        log.warning("RTS smoother: %d predicted covariances not positive definite; filtered values kept there "
                    "(increase [estimator] att_noise_rad_rtHz or torque_noise_Nm_rtHz)", nbad)
    q = quat_positive(xs[:, 0:4])
    h = xs[:, 4:7]
    par = xs[:, 7:14]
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
