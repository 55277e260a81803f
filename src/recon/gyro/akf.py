"""Adaptive-noise quaternion Kalman filter with a gyro-bias state (MEMS AHRS seed, sections 2.2-3.2).

The seed's filter (eqs. 24-42) has the quaternion itself as state, propagated by eqs. 20-23,
and the normalised specific force and horizontal magnetic field (eqs. 26-33) as measurement,
with the accelerometer noise adapted to the maneuver: ``R_a = R_a0 + K_R alpha`` (eq. 41),
``alpha`` the angle between the predicted gravity and the measured specific force (eq. 42).

recon implements the same measurement model and adaptation as a *multiplicative* (error-state)
Kalman filter, which keeps the quaternion unit-norm by construction and adds the gyro bias
the paper lacks:

* nominal state ``q_nav_from_body`` and bias ``b`` (rad/s, body); error state
  ``x = [dtheta (body, rad), db (rad/s)]`` with ``q_true = q (x) exp(dtheta/2)``.
* propagation: ``q <- q (x) exp((w - b) dt / 2)`` (eqs. 20-23),
  ``Phi = [[I - [w x] dt, -I dt], [0, I]]``, ``Q = diag(s_g^2 dt I, s_b^2 dt I)``.
* measurement ``z = R^T r`` of a unit reference ``r`` has ``H = [[R^T r x], 0]`` - the
  linearisation of the seed's eq. 35-36 ``H_k`` in error coordinates.
* vector 1 (gravity, or any first vector): ``R_1 = R_10 + K_R alpha`` (eq. 41-42, ``alpha``
  in rad). An optional extra term ``K_N | |f|/g - 1 |`` (not in the paper) also reacts to
  specific-force magnitude changes (``K_N = 0`` gives the paper exactly).
* vector 2 in **horizontal** mode (IMU logs): the seed's eqs. 28-30 build the measured
  horizontal north ``m_bn = t2 x t1`` from the predicted up ``t1`` and the measured field;
  its predicted value is ``R^T [1, 0, 0]`` (eq. 33, 38). recon additionally restricts ``H`` to
  the rotation about the predicted vertical (``H = [R^T x_n x] t1 t1^T``), so the magnetometer
  corrects heading only and a magnetic disturbance cannot tilt the estimate. Magnetic
  disturbances are gated: ``R_m`` grows with the deviation of ``|m|`` from its reference and of
  the dip (from the predicted vertical) from the reference dip, the update is skipped beyond
  ``mag_gate`` times the tolerances, and a heading innovation beyond ``heading_gate`` predicted
  sigmas is rejected (for at most ``max_reject_s`` in a row) - this catches disturbances that
  keep norm and dip plausible, e.g. a magnet attached to the sensor.
* vector 2 in **full** mode (spacecraft: magnetometer vs IGRF, Sun sensor vs ephemeris): a
  plain 3-D unit-vector update with constant variance.

Updates are sequential (vector 1 then vector 2), Joseph form, then reset
``q <- q (x) exp(dtheta/2)``, ``b <- b + db``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .. import rotations as rot
from ..errors import InputError
from .common import _qdcm, _qexp, _qmul, _qnorm

__all__ = ["AkfOptions", "AkfResult", "akf_filter", "akf_filter_reference"]


@dataclass(frozen=True)
class AkfOptions:
    """Noise and adaptation settings (units in the names).

    ``gyro_noise_rad_s_sqrt_hz`` angle random walk; ``bias_rw_rad_s2_sqrt_hz`` bias random
    walk; ``sigma1_0`` base 1-sigma of vector 1 (unit-vector components, ~rad) so that
    ``R_a0 = sigma1_0^2``; ``k_r_per_rad`` the seed's ``K_R`` (eq. 41) in variance per rad of
    ``alpha``; ``k_norm`` variance per unit relative magnitude error of vector 1 (0 = paper);
    ``sigma2`` 1-sigma of vector 2; ``horizontal2`` use eqs. 28-30 heading-only update;
    ``mag_norm_ref`` / ``mag_dip_ref_rad`` reference field norm (input unit) and dip;
    ``mag_norm_tol`` relative and ``mag_dip_tol_rad`` tolerances; ``mag_gate`` skip factor;
    ``heading_gate`` innovation gate (horizontal mode): a heading innovation beyond this many
    sigmas of ``sqrt(P_heading + heading_gate_sigma_rad^2)`` is rejected (0 = off; the gate uses
    the magnetometer's real direction error, not the deliberately large ``sigma2`` that sets the
    heading bandwidth); after ``max_reject_s`` of continuous rejection the field is trusted
    again (heading variance re-opened by the innovation squared) until the innovation is back
    inside the gate, so a diverged heading recovers; ``p0_att_rad`` and ``p0_bias_rad_s`` initial 1-sigma.
    """

    gyro_noise_rad_s_sqrt_hz: float = 0.005
    bias_rw_rad_s2_sqrt_hz: float = 2e-5
    sigma1_0: float = 0.05
    k_r_per_rad: float = 0.25
    k_norm: float = 0.0
    sigma2: float = 1.0
    horizontal2: bool = True
    mag_norm_ref: float = float("nan")
    mag_dip_ref_rad: float = float("nan")
    mag_norm_tol: float = 0.05
    mag_dip_tol_rad: float = math.radians(3.0)
    mag_gate: float = 3.0
    heading_gate: float = 3.0
    heading_gate_sigma_rad: float = math.radians(2.0)
    max_reject_s: float = 20.0
    p0_att_rad: float = math.radians(5.0)
    p0_bias_rad_s: float = math.radians(0.5)

    def validate(self) -> None:
        for name in ("gyro_noise_rad_s_sqrt_hz", "bias_rw_rad_s2_sqrt_hz", "sigma1_0", "sigma2",
                     "mag_norm_tol", "mag_dip_tol_rad", "mag_gate", "p0_att_rad", "p0_bias_rad_s",
                     "heading_gate_sigma_rad"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise InputError(f"AKF option {name} must be a positive finite number, got {v!r}")
        if self.k_r_per_rad < 0 or self.k_norm < 0 or self.heading_gate < 0 or self.max_reject_s < 0:
            raise InputError("AKF options k_r_per_rad, k_norm, heading_gate and max_reject_s must be >= 0")


@dataclass(frozen=True)
class AkfResult:
    """``q_nav_from_body (N, 4)`` (``w >= 0``), ``bias_body_rad_s (N, 3)``,
    ``sigma_body_rad (N, 3)`` filtered 1-sigma attitude error about body axes,
    ``r1_var (N,)`` the adapted vector-1 variance (seed eq. 41), ``used2 (N,) bool``."""

    q_nav_from_body: np.ndarray
    bias_body_rad_s: np.ndarray
    sigma_body_rad: np.ndarray
    r1_var: np.ndarray
    used2: np.ndarray


def _prep(dt_s, w, z1, r1, z2, r2, q0, b0, opt):
    opt.validate()
    dt = np.ascontiguousarray(dt_s, dtype=float)
    n = dt.shape[0]
    arrs = []
    for name, a in (("w_body_rad_s", w), ("z1_body", z1), ("r1_nav", r1), ("z2_body", z2), ("r2_nav", r2)):
        a = np.ascontiguousarray(np.broadcast_to(np.asarray(a, float), (n, 3)))
        arrs.append(a)
    q0 = np.asarray(q0, float)
    if q0.shape != (4,) or not np.isfinite(q0).all() or np.linalg.norm(q0) == 0:
        raise InputError("AKF needs a finite initial quaternion q0 (4,), e.g. from recon.gyro.wahba.triad")
    b0 = np.zeros(3) if b0 is None else np.asarray(b0, float).reshape(3)
    params = np.array([opt.gyro_noise_rad_s_sqrt_hz ** 2, opt.bias_rw_rad_s2_sqrt_hz ** 2,
                       opt.sigma1_0 ** 2, opt.k_r_per_rad, opt.k_norm, opt.sigma2 ** 2,
                       1.0 if opt.horizontal2 else 0.0, opt.mag_norm_ref, opt.mag_dip_ref_rad,
                       opt.mag_norm_tol, opt.mag_dip_tol_rad, opt.mag_gate,
                       opt.p0_att_rad ** 2, opt.p0_bias_rad_s ** 2, opt.heading_gate, opt.max_reject_s,
                       opt.heading_gate_sigma_rad ** 2])
    return dt, arrs, q0 / np.linalg.norm(q0), b0.copy(), params


@numba.njit(cache=True)
def _finite3(v):
    return np.isfinite(v[0]) and np.isfinite(v[1]) and np.isfinite(v[2])


@numba.njit(cache=True)
def _update(P, dx, hrow, innov, var):
    # sequential scalar updates of a 3-row measurement with diagonal noise (Joseph-equivalent
    # for scalar rows: P <- (I - K h) P (I - K h)^T + K var K^T)
    for r in range(3):
        h = hrow[r]
        ph = P @ h
        s = h @ ph + var
        if not s > 0:
            continue
        kg = ph / s
        res = innov[r] - h @ dx
        dx += kg * res
        ikh = np.eye(6) - np.outer(kg, h)
        P[:, :] = ikh @ P @ ikh.T + var * np.outer(kg, kg)


@numba.njit(cache=True)
def _skew(v):
    m = np.zeros((3, 3))
    m[0, 1] = -v[2]
    m[0, 2] = v[1]
    m[1, 0] = v[2]
    m[1, 2] = -v[0]
    m[2, 0] = -v[1]
    m[2, 1] = v[0]
    return m


@numba.njit(cache=True)
def _akf_loop(dt, w, z1, r1, z2, r2, q0, b0, prm):
    n = dt.shape[0]
    qg, qb, ra0, kr, kn, rm0 = prm[0], prm[1], prm[2], prm[3], prm[4], prm[5]
    horiz = prm[6] > 0.5
    mnorm, mdip, ntol, diptol, gate = prm[7], prm[8], prm[9], prm[10], prm[11]
    q_out = np.empty((n, 4))
    b_out = np.empty((n, 3))
    s_out = np.empty((n, 3))
    r1v = np.full(n, np.nan)
    used2 = np.zeros(n, dtype=np.bool_)
    q = q0.copy()
    b = b0.copy()
    P = np.zeros((6, 6))
    for i in range(3):
        P[i, i] = prm[12]
        P[i + 3, i + 3] = prm[13]
    hgate, max_rej, hg_var = prm[14], prm[15], prm[16]
    rejected_s = 0.0
    recovering = False
    phi = np.empty(3)
    for k in range(n):
        # --- propagation (eqs. 20-23) and covariance ---
        wk = w[k] - b
        for i in range(3):
            phi[i] = wk[i] * dt[k]
        q = _qnorm(_qmul(q, _qexp(phi)))
        F = np.eye(6)
        F[0:3, 0:3] -= _skew(wk) * dt[k]
        for i in range(3):
            F[i, i + 3] = -dt[k]
        P = F @ P @ F.T
        for i in range(3):
            P[i, i] += qg * dt[k]
            P[i + 3, i + 3] += qb * dt[k]
        rt = _qdcm(q).T  # C_n^b (seed eq. 34)
        dx = np.zeros(6)
        # --- vector 1: adaptive noise R_a = R_a0 + K_R alpha (+ K_N |norm error|) ---
        have1 = _finite3(z1[k]) and _finite3(r1[k])
        zn = 0.0
        if have1:
            zn = math.sqrt(z1[k, 0] ** 2 + z1[k, 1] ** 2 + z1[k, 2] ** 2)
            rn = math.sqrt(r1[k, 0] ** 2 + r1[k, 1] ** 2 + r1[k, 2] ** 2)
            have1 = zn > 0 and rn > 0
        t1 = rt @ np.array([0.0, 0.0, -1.0])
        if have1:
            h1 = rt @ (r1[k] / rn)
            zu = z1[k] / zn
            c = h1[0] * zu[0] + h1[1] * zu[1] + h1[2] * zu[2]
            c = min(1.0, max(-1.0, c))
            alpha = math.acos(c)
            var = ra0 + kr * alpha + kn * abs(zn / rn - 1.0)
            r1v[k] = var
            H = np.zeros((3, 6))
            H[:, 0:3] = _skew(h1)
            _update(P, dx, H, zu - h1, var)
            t1 = h1
        # --- vector 2 ---
        if _finite3(z2[k]) and _finite3(r2[k]):
            m = z2[k]
            mn = math.sqrt(m[0] ** 2 + m[1] ** 2 + m[2] ** 2)
            r2n = math.sqrt(r2[k, 0] ** 2 + r2[k, 1] ** 2 + r2[k, 2] ** 2)
            if mn > 0 and r2n > 0:
                if horiz:
                    # seed eqs. 28-30 with the predicted up t1 (unit, body)
                    mu = m / mn
                    sdip = -(t1[0] * mu[0] + t1[1] * mu[1] + t1[2] * mu[2])
                    dev = 0.0
                    if np.isfinite(mnorm) and mnorm > 0:
                        dev += ((mn / mnorm - 1.0) / ntol) ** 2
                    if np.isfinite(mdip):
                        dev += ((math.asin(min(1.0, max(-1.0, sdip))) - mdip) / diptol) ** 2
                    c2 = np.array([t1[1] * mu[2] - t1[2] * mu[1], t1[2] * mu[0] - t1[0] * mu[2],
                                   t1[0] * mu[1] - t1[1] * mu[0]])
                    c2n = math.sqrt(c2[0] ** 2 + c2[1] ** 2 + c2[2] ** 2)
                    if math.sqrt(dev) < gate and c2n > 1e-3:
                        t2 = c2 / c2n
                        zb = np.array([t2[1] * t1[2] - t2[2] * t1[1], t2[2] * t1[0] - t2[0] * t1[2],
                                       t2[0] * t1[1] - t2[1] * t1[0]])
                        h2 = rt @ (r2[k] / r2n)
                        var2 = rm0 * (1.0 + dev)
                        # heading innovation about the predicted vertical and its variance
                        cz = np.array([h2[1] * zb[2] - h2[2] * zb[1], h2[2] * zb[0] - h2[0] * zb[2],
                                       h2[0] * zb[1] - h2[1] * zb[0]])
                        dpsi = math.atan2(cz[0] * t1[0] + cz[1] * t1[1] + cz[2] * t1[2],
                                          h2[0] * zb[0] + h2[1] * zb[1] + h2[2] * zb[2])
                        pt = np.ascontiguousarray(P[0:3, 0:3]) @ t1
                        s_psi = t1[0] * pt[0] + t1[1] * pt[1] + t1[2] * pt[2] + hg_var
                        big = hgate > 0 and dpsi * dpsi > hgate * hgate * s_psi
                        if big and not recovering and rejected_s >= max_rej:
                            # rejected too long: trust the field again and re-open the heading
                            recovering = True
                            P[0:3, 0:3] += dpsi * dpsi * np.outer(t1, t1)
                        if big and not recovering:
                            rejected_s += dt[k]
                        else:
                            if not big:
                                recovering = False
                            rejected_s = 0.0
                            H = np.zeros((3, 6))
                            H[:, 0:3] = _skew(h2) @ np.outer(t1, t1)
                            _update(P, dx, H, zb - h2, var2)
                            used2[k] = True
                else:
                    h2 = rt @ (r2[k] / r2n)
                    H = np.zeros((3, 6))
                    H[:, 0:3] = _skew(h2)
                    _update(P, dx, H, m / mn - h2, rm0)
                    used2[k] = True
        # --- reset ---
        q = _qnorm(_qmul(q, _qexp(dx[0:3])))
        for i in range(3):
            b[i] += dx[i + 3]
        if q[3] < 0:
            q = -q
        q_out[k] = q
        b_out[k] = b
        for i in range(3):
            s_out[k, i] = math.sqrt(max(P[i, i], 0.0))
    return q_out, b_out, s_out, r1v, used2


def akf_filter(dt_s: np.ndarray, w_body_rad_s: np.ndarray, z1_body: np.ndarray, r1_nav: np.ndarray,
               z2_body: np.ndarray, r2_nav: np.ndarray, q0: np.ndarray, b0_rad_s: np.ndarray | None = None,
               options: AkfOptions = AkfOptions()) -> AkfResult:
    """Run the adaptive MEKF (numba loop).

    ``dt_s (N,)`` step from the previous sample (s); ``w_body_rad_s (N, 3)``; vector 1:
    measured ``z1_body (N, 3)`` (any norm; NaN = not available) and reference ``r1_nav (N, 3)``
    or ``(3,)`` (IMU: the accelerometer and :data:`~recon.gyro.common.F_UP_NED`); vector 2:
    ``z2_body`` / ``r2_nav`` (IMU: magnetometer and ``[1, 0, 0]`` with ``horizontal2``;
    spacecraft: Sun sensor or field). ``q0 (4,)`` initial ``q_nav_from_body``.
    """
    dt, (w, z1, r1, z2, r2), q0, b0, prm = _prep(dt_s, w_body_rad_s, z1_body, r1_nav, z2_body, r2_nav,
                                                 q0, b0_rad_s, options)
    return AkfResult(*_akf_loop(dt, w, z1, r1, z2, r2, q0, b0, prm))


def akf_filter_reference(dt_s, w_body_rad_s, z1_body, r1_nav, z2_body, r2_nav, q0, b0_rad_s=None,
                         options: AkfOptions = AkfOptions()) -> AkfResult:
    """Plain numpy reference of :func:`akf_filter` (same equations, for tests)."""
    dt, (w, z1, r1, z2, r2), q, b, prm = _prep(dt_s, w_body_rad_s, z1_body, r1_nav, z2_body, r2_nav,
                                               q0, b0_rad_s, options)
    o = options
    n = dt.shape[0]
    q_out, b_out, s_out = np.empty((n, 4)), np.empty((n, 3)), np.empty((n, 3))
    r1v = np.full(n, np.nan)
    used2 = np.zeros(n, bool)
    P = np.diag([o.p0_att_rad ** 2] * 3 + [o.p0_bias_rad_s ** 2] * 3)
    rejected_s = 0.0
    recovering = False

    def upd(P, dx, H, innov, var):
        for r in range(3):
            h = H[r]
            ph = P @ h
            s = h @ ph + var
            if not s > 0:
                continue
            kg = ph / s
            dx = dx + kg * (innov[r] - h @ dx)
            ikh = np.eye(6) - np.outer(kg, h)
            P = ikh @ P @ ikh.T + var * np.outer(kg, kg)
        return P, dx

    for k in range(n):
        wk = w[k] - b
        q = rot.quat_normalize(rot.quat_multiply(q, rot.rotvec_to_quat(wk * dt[k])))
        F = np.eye(6)
        F[:3, :3] -= rot.skew(wk) * dt[k]
        F[:3, 3:] = -np.eye(3) * dt[k]
        P = F @ P @ F.T + np.diag([o.gyro_noise_rad_s_sqrt_hz ** 2 * dt[k]] * 3
                                  + [o.bias_rw_rad_s2_sqrt_hz ** 2 * dt[k]] * 3)
        rt = rot.quat_to_dcm(q).T
        dx = np.zeros(6)
        t1 = rt @ np.array([0.0, 0.0, -1.0])
        zn, rn = np.linalg.norm(z1[k]), np.linalg.norm(r1[k])
        if np.isfinite(z1[k]).all() and np.isfinite(r1[k]).all() and zn > 0 and rn > 0:
            h1 = rt @ (r1[k] / rn)
            zu = z1[k] / zn
            alpha = math.acos(min(1.0, max(-1.0, float(h1 @ zu))))
            var = o.sigma1_0 ** 2 + o.k_r_per_rad * alpha + o.k_norm * abs(zn / rn - 1.0)
            r1v[k] = var
            H = np.zeros((3, 6))
            H[:, :3] = rot.skew(h1)
            P, dx = upd(P, dx, H, zu - h1, var)
            t1 = h1
        if np.isfinite(z2[k]).all() and np.isfinite(r2[k]).all():
            mn, r2n = np.linalg.norm(z2[k]), np.linalg.norm(r2[k])
            if mn > 0 and r2n > 0:
                h2 = rt @ (r2[k] / r2n)
                H = np.zeros((3, 6))
                if o.horizontal2:
                    mu = z2[k] / mn
                    sdip = -float(t1 @ mu)
                    dev = 0.0
                    if np.isfinite(o.mag_norm_ref) and o.mag_norm_ref > 0:
                        dev += ((mn / o.mag_norm_ref - 1.0) / o.mag_norm_tol) ** 2
                    if np.isfinite(o.mag_dip_ref_rad):
                        dev += ((math.asin(min(1.0, max(-1.0, sdip))) - o.mag_dip_ref_rad) / o.mag_dip_tol_rad) ** 2
                    c2 = np.cross(t1, mu)
                    if math.sqrt(dev) < o.mag_gate and np.linalg.norm(c2) > 1e-3:
                        t2 = c2 / np.linalg.norm(c2)
                        zb = np.cross(t2, t1)
                        var2 = o.sigma2 ** 2 * (1.0 + dev)
                        dpsi = math.atan2(float(np.cross(h2, zb) @ t1), float(h2 @ zb))
                        s_psi = float(t1 @ P[:3, :3] @ t1) + o.heading_gate_sigma_rad ** 2
                        big = o.heading_gate > 0 and dpsi ** 2 > o.heading_gate ** 2 * s_psi
                        if big and not recovering and rejected_s >= o.max_reject_s:
                            recovering = True
                            P = P.copy()
                            P[:3, :3] += dpsi ** 2 * np.outer(t1, t1)
                        if big and not recovering:
                            rejected_s += dt[k]
                        else:
                            if not big:
                                recovering = False
                            rejected_s = 0.0
                            H[:, :3] = rot.skew(h2) @ np.outer(t1, t1)
                            P, dx = upd(P, dx, H, zb - h2, var2)
                            used2[k] = True
                else:
                    H[:, :3] = rot.skew(h2)
                    P, dx = upd(P, dx, H, z2[k] / mn - h2, o.sigma2 ** 2)
                    used2[k] = True
        q = rot.quat_normalize(rot.quat_multiply(q, rot.rotvec_to_quat(dx[:3])))
        b = b + dx[3:]
        q_out[k] = rot.quat_positive(q)
        b_out[k] = b
        s_out[k] = np.sqrt(np.maximum(np.diag(P)[:3], 0.0))
    return AkfResult(q_out, b_out, s_out, r1v, used2)
