"""Shared pieces of the gyro-aided estimators: frames, propagation, reference vectors, scoring.

Frames and conventions
----------------------
* Quaternions are scalar-last (scipy) and map body vectors into the navigation frame:
  ``v_nav = quat_rotate(q_nav_from_body, v_body)``.
* For IMU logs the navigation frame is local **NED** with *magnetic* north (declination is not
  known offline): ``x`` = horizontal magnetic north, ``y`` = east, ``z`` = down.
* An accelerometer at rest measures the specific force ``f = a - g``, i.e. the reaction to
  gravity, pointing **up**: ``f_ned = [0, 0, -9.81] m/s^2``. So the accelerometer's reference
  direction in NED is :data:`F_UP_NED` ``= [0, 0, -1]`` (MEMS AHRS seed eq. 37, "g_n/|g_n|").
* The magnetic reference in NED is ``[cos(dip), 0, sin(dip)]`` with ``dip`` (inclination)
  positive downwards (Fourati 2010 eq. 9), estimated from the data by :func:`estimate_dip_rad`.
"""

from __future__ import annotations

import math

import numpy as np

from .. import rotations as rot
from ..errors import InputError
from ..rotations_nb import nb_dcm, nb_quat_mul, nb_quat_normalize, nb_rotvec_quat

__all__ = [
    "F_UP_NED",
    "G_STD_M_S2",
    "Q_ENU_FROM_NED",
    "mag_ref_ned",
    "estimate_dip_rad",
    "estimate_gyro_bias_rad_s",
    "propagate_quat",
    "interval_rates",
    "integrate_quat",
    "ned_to_enu",
    "heading_offset_rad",
    "heading_invariant_error_deg",
    "unit",
]

#: Direction of the at-rest specific force in NED (up): the accelerometer reference vector.
F_UP_NED = np.array([0.0, 0.0, -1.0])
#: Standard gravity, m/s^2 (used only to judge quasi-static samples).
G_STD_M_S2 = 9.80665
#: Rotation taking NED vectors into ENU (x_e = y_n, y_e = x_n, z_e = -z_n): 180 deg about (1,1,0)/sqrt2.
Q_ENU_FROM_NED = np.array([1.0 / math.sqrt(2.0), 1.0 / math.sqrt(2.0), 0.0, 0.0])


def unit(v: np.ndarray) -> np.ndarray:
    """Unit vectors ``(..., 3)``; zero or non-finite rows become NaN (a flag, not a crash)."""
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = v / n
    out[~np.isfinite(out).all(axis=-1) | (n[..., 0] == 0)] = np.nan
    return out


def mag_ref_ned(dip_rad: float) -> np.ndarray:
    """Unit magnetic reference vector in magnetic-north NED, ``[cos dip, 0, sin dip]`` (Fourati eq. 9)."""
    return np.array([math.cos(dip_rad), 0.0, math.sin(dip_rad)])


def quasi_static_mask(acc_m_s2: np.ndarray, gyr_rad_s: np.ndarray | None = None,
                      acc_tol_m_s2: float = 0.5, gyr_tol_rad_s: float = 0.5) -> np.ndarray:
    """Samples where ``| |f| - g | < acc_tol`` (and ``|w| < gyr_tol`` when a gyro is given): ``(N,) bool``."""
    fn = np.linalg.norm(acc_m_s2, axis=-1)
    ok = np.abs(fn - G_STD_M_S2) < acc_tol_m_s2
    if gyr_rad_s is not None:
        ok &= np.linalg.norm(gyr_rad_s, axis=-1) < gyr_tol_rad_s
    return ok & np.isfinite(fn)


def estimate_dip_rad(acc_m_s2: np.ndarray, mag_any: np.ndarray, gyr_rad_s: np.ndarray | None = None,
                     n_first: int | None = None) -> tuple[float, float]:
    """Magnetic dip (rad, positive down) and field norm (input unit) from an IMU log.

    The angle between the measured up direction ``f/|f|`` and the field ``m`` is
    ``90 deg + dip`` (``f_hat . m_hat = -sin(dip)``). Both are taken as medians over the
    quasi-static samples (``| |f| - g | < 0.5 m/s^2``, ``|w| < 0.5 rad/s``) among the first
    ``n_first`` samples (all samples when ``None``); the median is robust to a minority of
    magnetically disturbed or accelerated samples. Raises :class:`InputError` when no sample
    qualifies.
    """
    acc = np.asarray(acc_m_s2, float)
    mag = np.asarray(mag_any, float)
    sl = slice(None) if n_first is None else slice(0, int(n_first))
    ok = quasi_static_mask(acc[sl], None if gyr_rad_s is None else np.asarray(gyr_rad_s)[sl])
    ok &= np.isfinite(mag[sl]).all(axis=-1) & (np.linalg.norm(mag[sl], axis=-1) > 0)
    if not np.any(ok):
        ok = np.isfinite(acc[sl]).all(-1) & np.isfinite(mag[sl]).all(-1) & (np.linalg.norm(mag[sl], axis=-1) > 0) \
            & (np.linalg.norm(acc[sl], axis=-1) > 0)
        if not np.any(ok):
            raise InputError("no sample with finite, non-zero accelerometer and magnetometer readings; "
                             "cannot estimate the magnetic dip - check the acc_* and mag_* columns")
    f = unit(acc[sl][ok])
    m = unit(mag[sl][ok])
    s = -np.sum(f * m, axis=-1)
    dip = float(np.arcsin(np.clip(np.median(s), -1.0, 1.0)))
    norm = float(np.median(np.linalg.norm(mag[sl][ok], axis=-1)))
    return dip, norm


def estimate_gyro_bias_rad_s(gyr_rad_s: np.ndarray, acc_m_s2: np.ndarray, n_first: int,
                             rest_tol_rad_s: float = 0.02) -> np.ndarray:
    """Initial gyro bias (rad/s, body, ``(3,)``): median gyro over the leading rest samples.

    Rest means ``|w| < rest_tol_rad_s`` and quasi-static accelerometer among the first
    ``n_first`` samples; zero when fewer than 10 such samples exist.
    """
    g = np.asarray(gyr_rad_s, float)[:n_first]
    a = np.asarray(acc_m_s2, float)[:n_first]
    ok = quasi_static_mask(a, g, acc_tol_m_s2=0.3, gyr_tol_rad_s=rest_tol_rad_s)
    if ok.sum() < 10:
        return np.zeros(3)
    return np.median(g[ok], axis=0)


def propagate_quat(q_nav_from_body: np.ndarray, w_body_rad_s: np.ndarray, dt_s: np.ndarray) -> np.ndarray:
    """One strapdown step ``q_k = q_{k-1} (x) exp(w dt / 2)`` (MEMS AHRS seed eqs. 20-23).

    Seed eq. 21, ``F = cos(s/2) I + sin(s/2)/s * Sigma`` with ``s = |w| dt`` and Sigma the
    4x4 rate matrix of eq. 23, is exactly right-multiplication by the rotation quaternion of
    ``w dt``; written here scalar-last and vectorised: ``q (..., 4)``, ``w (..., 3)`` rad/s
    (body), ``dt (...)`` s.
    """
    dt = np.asarray(dt_s, float)[..., None]
    return rot.quat_multiply(q_nav_from_body, rot.rotvec_to_quat(np.asarray(w_body_rad_s, float) * dt))


def integrate_quat(q0_nav_from_body: np.ndarray, w_body_rad_s: np.ndarray, dt_s: np.ndarray) -> np.ndarray:
    """Strapdown attitude at every sample, ``(N, 4)``: ``q_k = q0 (x) exp(w_1 dt_1/2) (x) ... (x)
    exp(w_k dt_k/2)`` (``dt_s[0]`` is ignored: ``q_0 = q0``).  The running product is a parallel
    prefix scan (``log2 N`` vectorised quaternion products) instead of a loop over samples."""
    w = np.asarray(w_body_rad_s, float)
    dt = np.asarray(dt_s, float).copy()
    dt[0] = 0.0
    p = rot.rotvec_to_quat(w * dt[:, None])
    s = 1
    while s < p.shape[0]:
        p[s:] = rot.quat_multiply(p[:-s], p[s:])
        s *= 2
    return rot.quat_normalize(rot.quat_multiply(np.broadcast_to(np.asarray(q0_nav_from_body, float), p.shape), p))


# --- compiled scalar helpers shared by the numba loops (scalar-last, nav_from_body) ---

# compiled quaternion algebra shared with the estimator kernels
_qmul, _qexp, _qnorm, _qdcm = nb_quat_mul, nb_rotvec_quat, nb_quat_normalize, nb_dcm


def ned_to_enu(q_ned_from_body: np.ndarray) -> np.ndarray:
    """Re-express ``q_ned_from_body (..., 4)`` as ``q_enu_from_body`` (same body frame)."""
    return rot.quat_multiply(np.broadcast_to(Q_ENU_FROM_NED, np.shape(q_ned_from_body)), q_ned_from_body)


def _earth_error(q_est: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    # BROAD broad_utils.calculateErrorQuatEarth: q_est * inv(q_ref), expressed in the z-up frame
    return rot.quat_multiply(q_est, rot.quat_conj(q_ref))


def heading_offset_rad(q_est_zup: np.ndarray, q_ref_zup: np.ndarray, mask: np.ndarray) -> float:
    """Constant heading offset (rad, about the vertical ``z`` of a z-up frame) of estimate vs reference.

    The vertical twist angle of each earth-frame error quaternion ``q_est q_ref^-1`` is
    ``2 atan2(e_z, e_w)``; the offset is their circular mean over ``mask`` samples with a
    finite reference. Both inputs ``(N, 4)`` scalar-last, body -> z-up nav frame.
    """
    e = _earth_error(q_est_zup, q_ref_zup)
    ok = mask & np.isfinite(e).all(axis=-1)
    if not np.any(ok):
        raise InputError("no sample with a valid reference in the scoring mask")
    psi = 2.0 * np.arctan2(e[ok, 2], e[ok, 3])
    return float(np.arctan2(np.mean(np.sin(psi)), np.mean(np.cos(psi))))


def heading_invariant_error_deg(q_est_zup: np.ndarray, q_ref_zup: np.ndarray, mask: np.ndarray
                                ) -> dict[str, float]:
    """BROAD-style scores (deg) after removing the constant heading offset.

    Steps: (1) estimate the offset ``psi0`` (:func:`heading_offset_rad`), (2) rotate the
    estimate by ``-psi0`` about the vertical, (3) total rotation angle of ``q_est q_ref^-1``,
    its heading (vertical twist) and inclination parts as in BROAD's ``broad_utils``;
    RMS over ``mask`` samples with a finite reference. Both frames must be z-up (e.g. ENU).
    Returns ``total_rmse_deg, heading_rmse_deg, inclination_rmse_deg, heading_offset_deg``.
    """
    q_est_zup = np.asarray(q_est_zup, float)
    q_ref_zup = np.asarray(q_ref_zup, float)
    mask = np.asarray(mask, bool)
    psi0 = heading_offset_rad(q_est_zup, q_ref_zup, mask)
    qz = np.array([0.0, 0.0, math.sin(-psi0 / 2), math.cos(-psi0 / 2)])
    q_corr = rot.quat_multiply(np.broadcast_to(qz, q_est_zup.shape), q_est_zup)
    e = _earth_error(q_corr, q_ref_zup)
    ok = mask & np.isfinite(e).all(axis=-1)
    e = e[ok] / np.linalg.norm(e[ok], axis=-1, keepdims=True)
    total = 2.0 * np.arccos(np.clip(np.abs(e[:, 3]), 0, 1))
    heading = 2.0 * np.arctan(np.abs(e[:, 2] / e[:, 3]))
    incl = 2.0 * np.arccos(np.clip(np.sqrt(e[:, 3] ** 2 + e[:, 2] ** 2), 0, 1))

    def rms(x):
        return float(np.degrees(np.sqrt(np.mean(x ** 2))))

    return {"total_rmse_deg": rms(total), "heading_rmse_deg": rms(heading),
            "inclination_rmse_deg": rms(incl), "heading_offset_deg": float(np.degrees(psi0))}


def interval_rates(dt_s: np.ndarray, w_rad_s: np.ndarray) -> np.ndarray:
    """Effective rate of each sampling interval from instantaneous gyro samples, ``(N, 3)`` rad/s.

    ``dt_s (N,)`` with ``dt_s[k] = t_k - t_k-1`` (``dt_s[0]`` unused); ``w_rad_s (N, 3)`` body rates
    sampled at ``t_k``.  Row ``k`` is ``phi_k / dt_k`` with the two-sample rotation vector
    ``phi_k = (w_k-1 + w_k) dt / 2 + (w_k-1 x w_k) dt^2 / 12`` (trapezoid plus the coning term;
    Savage 1998, Strapdown Analytics, eq. 7.1.1.1-11; Bortz 1971), so that a filter that
    propagates sample ``k`` with ``exp(w_k dt_k)`` has a local error of third order in ``dt``.  The
    end-point rate instead is first order: a 3U CubeSat tumbling at 4 deg/s, sampled at 1 Hz,
    changes its body rate by ~1 deg/s per second, an attitude error of ~0.4 deg per step that the
    gyro noise model does not cover.  Row 0 is ``w_0``.
    """
    w = np.asarray(w_rad_s, float)
    dt = np.asarray(dt_s, float)
    out = w.copy()
    if w.shape[0] > 1:
        w0, w1 = w[:-1], w[1:]
        out[1:] = 0.5 * (w0 + w1) + np.cross(w0, w1) * (dt[1:, None] / 12.0)
    return out

