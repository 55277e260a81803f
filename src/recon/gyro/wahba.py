"""Deterministic attitude from vector pairs: TRIAD and the optimal Wahba solution with covariance.

Both are vectorised over epochs and return ``q_ref_from_body`` (scalar-last,
``quat_rotate(q, v_body) = v_ref``); a sample whose vectors are missing, zero or parallel gets
a NaN quaternion (a flag, not a crash).

* :func:`triad` follows the MEMS AHRS seed eqs. 4-14 (Black's TRIAD): the first vector is
  trusted fully, the second only fixes the rotation about it. The seed's DCM-to-quaternion
  step (eqs. 16-19) divides by ``q0`` (singular at 180 deg) and, as printed, repeats
  ``C13 + C31`` for ``q3`` (a typo: with ``C = C_b^n`` the correct forms are
  ``q1 = (C32 - C23)/4q0``, ``q2 = (C13 - C31)/4q0``, ``q3 = (C21 - C12)/4q0``; the printed
  sums are sign typos too). recon uses Shepperd's robust conversion
  :func:`recon.rotations.dcm_to_quat` instead, well conditioned at every angle.
* :func:`wahba_svd` is Markley's SVD solution of Wahba's problem (J. Astronaut. Sci. 36(3),
  1988), the same optimum QUEST (Shuster & Oh 1981) reaches iteratively, with the attitude
  covariance from the Fisher information of unit-vector measurements with isotropic errors
  ``sigma_i`` (Shuster 1989, "Maximum likelihood estimation of spacecraft attitude"):
  ``P = (sum_i sigma_i^-2 (I - b_i b_i^T))^-1`` (rad^2), about the **body** axes, for the error
  ``q_true = q_est (x) exp(dtheta / 2)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import rotations as rot
from ..errors import InputError
from .common import unit

__all__ = ["triad", "WahbaSolution", "wahba_svd", "quest"]

_PARALLEL_SIN = 1e-6  # |v1 x v2| below this (unit vectors) means the pair fixes no attitude


def _as_vectors(name: str, v: np.ndarray, n: int | None = None) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"{name} must have shape (N, 3) or (3,), got {a.shape}")
    if n is not None and a.shape[0] not in (1, n):
        raise InputError(f"{name} has {a.shape[0]} rows but {n} were expected")
    return a


def _triad_frame(v1: np.ndarray, v2: np.ndarray) -> np.ndarray:
    """Orthonormal columns ``[r1, r2, r3]`` of seed eqs. 4-6 / 7-9; NaN where undefined."""
    r1 = unit(v1)
    c = np.cross(r1, unit(v2))
    s = np.linalg.norm(c, axis=-1)
    r2 = unit(c)
    r2[~(s > _PARALLEL_SIN)] = np.nan
    r3 = np.cross(r1, r2)
    return np.stack([r1, r2, r3], axis=-1)


def triad(v1_body: np.ndarray, v2_body: np.ndarray, v1_ref: np.ndarray, v2_ref: np.ndarray) -> np.ndarray:
    """TRIAD attitude ``q_ref_from_body (N, 4)`` from two vector pairs (MEMS AHRS seed eqs. 4-14).

    ``v1`` (e.g. the specific force) is matched exactly, ``v2`` (e.g. the magnetic field) fixes
    only the rotation about ``v1``. Vectors ``(N, 3)`` or ``(3,)``, any units (normalised here).
    ``C_b^n = M_ref M_mea^T`` (eq. 14), converted with Shepperd's method (see module docstring
    for why not eqs. 16-19). Rows with missing/parallel vectors give NaN.
    """
    b1 = _as_vectors("v1_body", v1_body)
    n = b1.shape[0]
    b2 = _as_vectors("v2_body", v2_body, n)
    r1 = _as_vectors("v1_ref", v1_ref, n)
    r2 = _as_vectors("v2_ref", v2_ref, n)
    n = max(b1.shape[0], b2.shape[0], r1.shape[0], r2.shape[0])
    b1, b2, r1, r2 = (np.broadcast_to(x, (n, 3)) for x in (b1, b2, r1, r2))
    m_mea = _triad_frame(b1, b2)
    m_ref = _triad_frame(r1, r2)
    c = m_ref @ np.swapaxes(m_mea, -1, -2)
    return _dcm_to_quat_nan(c)


def _dcm_to_quat_nan(c: np.ndarray) -> np.ndarray:
    ok = np.isfinite(c).all(axis=(-1, -2))
    q = np.full(c.shape[:-2] + (4,), np.nan)
    if np.any(ok):
        q[ok] = rot.dcm_to_quat(c[ok])
    return q


@dataclass(frozen=True)
class WahbaSolution:
    """Optimal attitude from K >= 2 vector pairs per epoch.

    ``q_ref_from_body (N, 4)`` scalar-last (NaN where unobservable); ``cov_body_rad2 (N, 3, 3)``
    attitude-error covariance about the body axes (rad^2); ``loss (N,)`` Wahba loss
    ``1/2 sum w_i |r_i - A b_i|^2`` with ``w_i = sigma_i^-2``; ``n_used (N,)`` vectors used.
    """

    q_ref_from_body: np.ndarray
    cov_body_rad2: np.ndarray
    loss: np.ndarray
    n_used: np.ndarray

    @property
    def sigma_body_deg(self) -> np.ndarray:
        """1-sigma attitude error about the body axes, deg ``(N, 3)``."""
        return np.degrees(np.sqrt(np.abs(np.diagonal(self.cov_body_rad2, axis1=-2, axis2=-1))))


def wahba_svd(b_body: np.ndarray, r_ref: np.ndarray, sigma_rad: np.ndarray | float = 0.01) -> WahbaSolution:
    """Optimal Wahba attitude (Markley 1988 SVD) with the Fisher-information covariance.

    ``b_body (N, K, 3)`` measured directions and ``r_ref (N, K, 3)`` reference directions (any
    norm; NaN rows are skipped per epoch); ``sigma_rad`` per-vector 1-sigma direction error,
    scalar, ``(K,)`` or ``(N, K)``. Weighting ``w_i = sigma_i^-2`` makes the solution the
    maximum-likelihood attitude and ``P = (sum w_i (I - b_i b_i^T))^-1`` its covariance
    (body axes). Epochs with fewer than two non-parallel valid vectors give NaN.
    """
    b = np.asarray(b_body, float)
    r = np.asarray(r_ref, float)
    if b.ndim == 2:
        b, r = b[None], r[None]
    if b.shape != r.shape or b.ndim != 3 or b.shape[-1] != 3:
        raise InputError(f"b_body and r_ref must both be (N, K, 3); got {b.shape} and {r.shape}")
    n, k, _ = b.shape
    sig = np.broadcast_to(np.asarray(sigma_rad, float), (n, k))
    if np.any(~(sig > 0)):
        raise InputError("sigma_rad must be positive (rad); give each vector's 1-sigma direction error")
    bu, ru = unit(b), unit(r)
    valid = np.isfinite(bu).all(-1) & np.isfinite(ru).all(-1)
    w = np.where(valid, sig ** -2.0, 0.0)
    bu0 = np.where(valid[..., None], bu, 0.0)
    ru0 = np.where(valid[..., None], ru, 0.0)
    # attitude profile matrix B = sum w r b^T; A = U diag(1, 1, det U det V) V^T
    bmat = np.einsum("nk,nki,nkj->nij", w, ru0, bu0)
    u, s, vt = np.linalg.svd(bmat)
    d = np.linalg.det(u) * np.linalg.det(vt)
    dd = np.ones((n, 3))
    dd[:, 2] = d
    a = u @ (dd[..., None] * vt)
    wsum = w.sum(axis=1)
    # Fisher information about body axes at the solution: sum w (I - b b^T)
    info = wsum[:, None, None] * np.eye(3) - np.einsum("nk,nki,nkj->nij", w, bu0, bu0)
    # observability: two valid, non-parallel directions make the information full rank
    ev = np.linalg.eigvalsh(info)
    obs = (valid.sum(axis=1) >= 2) & (ev[:, 0] > _PARALLEL_SIN ** 2 * np.maximum(ev[:, 2], 1e-300))
    cov = np.full((n, 3, 3), np.nan)
    if np.any(obs):
        cov[obs] = np.linalg.inv(info[obs])
    q = np.full((n, 4), np.nan)
    if np.any(obs):
        q[obs] = rot.dcm_to_quat(a[obs])
    # loss = 1/2 sum w |r - A b|^2 = sum w - tr(A^T B)
    loss = np.where(obs, wsum - np.einsum("nij,nij->n", a, bmat), np.nan)
    return WahbaSolution(q, cov, np.maximum(loss, 0.0), valid.sum(axis=1))


def quest(v1_body: np.ndarray, v2_body: np.ndarray, v1_ref: np.ndarray, v2_ref: np.ndarray,
          sigma1_rad: float = 0.01, sigma2_rad: float = 0.01) -> WahbaSolution:
    """Two-vector optimal attitude (the ``quest`` method): :func:`wahba_svd` on ``(N, 3)`` pairs.

    Unlike :func:`triad`, both vectors are weighted by their errors ``sigma1_rad``,
    ``sigma2_rad`` (rad); the optimum is the one QUEST computes (Shuster & Oh 1981), here via
    Markley's SVD, which needs no Newton iteration and is exact for every geometry.
    """
    b1 = _as_vectors("v1_body", v1_body)
    n = b1.shape[0]
    b2 = _as_vectors("v2_body", v2_body, n)
    r1 = _as_vectors("v1_ref", v1_ref, n)
    r2 = _as_vectors("v2_ref", v2_ref, n)
    n = max(b1.shape[0], b2.shape[0], r1.shape[0], r2.shape[0])
    b = np.stack([np.broadcast_to(b1, (n, 3)), np.broadcast_to(b2, (n, 3))], axis=1)
    r = np.stack([np.broadcast_to(r1, (n, 3)), np.broadcast_to(r2, (n, 3))], axis=1)
    return wahba_svd(b, r, np.array([sigma1_rad, sigma2_rad]))
