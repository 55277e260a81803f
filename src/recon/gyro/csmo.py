"""Complementary sliding-mode observer (CSMO), Fourati et al., IEEE CDC 2010, eqs. 12-18.

Per sample ``k`` (scalar-last quaternions, ``q = q_nav_from_body``):

1. Gyro propagation (eq. 12 without correction; MEMS AHRS eqs. 20-23 for the exact step):
   ``q- = q_{k-1} (x) exp((w_k - b) dt / 2)``.
2. Error quaternion against the vector-pair ("measured") attitude ``q_m`` (eq. 16), here
   expressed in the navigation frame, ``q_e = q_m (x) q-^*`` with ``q_e,w >= 0``. ``q_m`` comes
   from TRIAD/Wahba (:mod:`recon.gyro.wahba`) instead of the paper's Levenberg-Marquardt
   step: both solve the same two-vector problem, the closed form needs no iteration.
3. Switching term with boundary-layer saturation (eqs. 13, 17) and linear term (eq. 14):
   ``u = K1 sat(q_e,v / rho) + K2 q_e,v`` (rad/s, per nav axis), where ``sat`` clips each
   component to [-1, 1].
4. Multiplicative correction (eqs. 11-12): ``q_k = exp(u dt) (x) q-`` - the incremental
   quaternion has vector part ``u dt`` and a scalar part near one, then normalised (eq. 18).
5. Optional gyro-bias integrator (not in the paper, which treats the bias as a disturbance
   ``w(t)``; every real gyro needs it): ``b <- b - Kb dt R^T (2 q_e,v)``.

Gains and bandwidth (eqs. 20-23). Inside the boundary layer (``|q_e,v| < rho``) the observer is
linear; with the small-angle error ``theta_e = 2 q_e,v`` the correction rate is
``d theta/dt = (K1/rho + K2) theta_e``, so per axis the vector-pair attitude is low-pass
filtered and the gyro attitude high-pass filtered with

    F1(s) = K / (s + K),   F2(s) = s / (s + K),   F1 + F2 = 1,   K = K1/rho + K2  [rad/s],

a first-order complementary pair with corner frequency ``K / (2 pi)`` Hz. Outside the
boundary layer the switching term saturates: a large, brief disagreement (linear
acceleration, a magnetic transient) pulls the estimate at most ``2 K1`` rad/s (plus the linear
term) - the robustness of the sliding mode. With the bias integrator the linear loop becomes
``s^2 + K s + Kb`` (natural frequency ``sqrt(Kb)``, damping ``K / (2 sqrt(Kb))``).

The paper's gains ``K1 = diag(k1, k2, k3)``, ``K2 = diag(k4, k5, k6)`` act on the body-frame
error; recon applies them to the navigation-frame error so that heading (the vertical nav axis)
and inclination can have different bandwidths - with equal per-axis gains the two forms are
identical (the body- and nav-frame error vectors differ only by the rotation ``R``).
Gains are given per sample ``(N, 3)`` so callers can gate or adapt them (a zero gain on a
sample is pure gyro propagation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .. import rotations as rot
from ..errors import InputError
from .common import _qdcm, _qexp, _qmul, _qnorm

__all__ = ["CsmoGains", "csmo_filter", "csmo_filter_reference", "gains_for_bandwidth"]


@dataclass(frozen=True)
class CsmoGains:
    """Per-sample CSMO gains, all ``(N, 3)`` per navigation axis.

    ``k_switch`` (K1, rad/s), ``k_linear`` (K2, rad/s), ``k_bias`` (Kb, rad/s^2); ``rho`` is the
    boundary-layer half-width in error-quaternion units (``rho = 0.01`` ~ 1.15 deg).
    ``heading_gate_rad`` (> 0 enables; an extension for magnetic disturbances): a vertical
    (nav z) error beyond it is ignored for the sample, for at most ``max_reject_s`` in a row;
    after that the error is used again (recovery, heading gains multiplied by
    ``recovery_boost``) until it is below a fifth of the gate.
    """

    k_switch: np.ndarray
    k_linear: np.ndarray
    k_bias: np.ndarray
    rho: float
    heading_gate_rad: float = 0.0
    max_reject_s: float = 20.0
    recovery_boost: float = 10.0


def gains_for_bandwidth(n: int, bandwidth_rad_s, switch_fraction: float = 0.5, rho: float = 0.01,
                        bias_damping: float | None = 1.0) -> CsmoGains:
    """Gains giving the linear bandwidth ``K = K1/rho + K2`` per nav axis (eqs. 20-23).

    ``bandwidth_rad_s`` scalar or ``(3,)`` (or ``(N, 3)``); ``switch_fraction`` of ``K`` comes
    from the switching term; ``bias_damping`` sets ``Kb = (K / (2 zeta))^2`` (``None`` = no bias
    estimation).
    """
    k = np.broadcast_to(np.asarray(bandwidth_rad_s, float), (n, 3)).copy()
    if np.any(k < 0) or not (0 <= switch_fraction <= 1) or not rho > 0:
        raise InputError("CSMO bandwidth must be >= 0 rad/s, switch_fraction in [0, 1], rho > 0")
    k1 = switch_fraction * k * rho
    k2 = (1.0 - switch_fraction) * k
    kb = np.zeros_like(k) if bias_damping is None else (k / (2.0 * bias_damping)) ** 2
    return CsmoGains(k1, k2, kb, rho)


def _check(dt_s, w, q_m, gains, q0, b0):
    dt = np.ascontiguousarray(dt_s, dtype=float)
    w = np.ascontiguousarray(w, dtype=float)
    q_m = np.ascontiguousarray(q_m, dtype=float)
    n = dt.shape[0]
    if w.shape != (n, 3) or q_m.shape != (n, 4):
        raise InputError(f"CSMO inputs must be dt (N,), w (N,3), q_meas (N,4); got {dt.shape}, {w.shape}, {q_m.shape}")
    arrs = [np.ascontiguousarray(np.broadcast_to(g, (n, 3)), dtype=float)
            for g in (gains.k_switch, gains.k_linear, gains.k_bias)]
    q0 = np.asarray(q0, float)
    if q0.shape != (4,) or not np.isfinite(q0).all() or np.linalg.norm(q0) == 0:
        raise InputError("CSMO needs a finite initial quaternion q0 (4,), e.g. from recon.gyro.wahba.triad")
    return dt, w, q_m, arrs, q0 / np.linalg.norm(q0), np.asarray(b0, float).reshape(3).copy()


@numba.njit(cache=True)
def _shortest_arc(v, r):
    # error quaternion (nav frame) of the smallest rotation taking unit v onto unit r
    c = np.array([v[1] * r[2] - v[2] * r[1], v[2] * r[0] - v[0] * r[2], v[0] * r[1] - v[1] * r[0]])
    s = math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
    a = math.atan2(s, v[0] * r[0] + v[1] * r[1] + v[2] * r[2])
    if s < 1e-15:
        return np.array([0.0, 0.0, 0.0, 1.0])
    k = math.sin(0.5 * a) / s
    return np.array([k * c[0], k * c[1], k * c[2], math.cos(0.5 * a)])


@numba.njit(cache=True)
def _csmo_loop(dt, w, q_m, k1, k2, kb, rho, q0, b0, z1, r1, gate, max_rej, boost):
    n = dt.shape[0]
    q_out = np.empty((n, 4))
    b_out = np.empty((n, 3))
    q = q0.copy()
    b = b0.copy()
    phi = np.empty(3)
    u = np.empty(3)
    rejected = 0.0
    recovering = False
    for k in range(n):
        for i in range(3):
            phi[i] = (w[k, i] - b[i]) * dt[k]
        q = _qnorm(_qmul(q, _qexp(phi)))
        qm = q_m[k]
        have = False
        qe = np.zeros(4)
        if np.isfinite(qm[0]) and np.isfinite(qm[1]) and np.isfinite(qm[2]) and np.isfinite(qm[3]):
            qc = np.array([-q[0], -q[1], -q[2], q[3]])
            qe = _qmul(qm, qc)
            have = True
        elif (np.isfinite(z1[k, 0]) and np.isfinite(z1[k, 1]) and np.isfinite(z1[k, 2])
              and np.isfinite(r1[k, 0]) and np.isfinite(r1[k, 1]) and np.isfinite(r1[k, 2])):
            zn = math.sqrt(z1[k, 0] ** 2 + z1[k, 1] ** 2 + z1[k, 2] ** 2)
            rn = math.sqrt(r1[k, 0] ** 2 + r1[k, 1] ** 2 + r1[k, 2] ** 2)
            if zn > 0 and rn > 0:
                v = _qdcm(q) @ (z1[k] / zn)
                qe = _shortest_arc(v, r1[k] / rn)
                have = True
        if have:
            if qe[3] < 0:
                qe = -qe
            if gate > 0:
                big = 2.0 * abs(qe[2]) > gate
                if big and not recovering and rejected >= max_rej:
                    recovering = True
                if big and not recovering:
                    rejected += dt[k]
                    qe[2] = 0.0
                else:
                    if 2.0 * abs(qe[2]) < 0.2 * gate:
                        recovering = False
                    rejected = 0.0
            for i in range(3):
                s = qe[i] / rho
                if s > 1.0:
                    s = 1.0
                elif s < -1.0:
                    s = -1.0
                u[i] = k1[k, i] * s + k2[k, i] * qe[i]
            if recovering:
                u[2] *= boost
            # incremental quaternion [u dt, ~1], forced normalisation (eq. 18)
            dq = np.array([u[0] * dt[k], u[1] * dt[k], u[2] * dt[k], 1.0])
            q = _qnorm(_qmul(_qnorm(dq), q))
            r = _qdcm(q)
            for i in range(3):
                acc = 0.0
                for j in range(3):
                    acc += r[j, i] * kb[k, j] * 2.0 * qe[j]
                b[i] -= dt[k] * acc
        if q[3] < 0:
            q = -q
        q_out[k] = q
        b_out[k] = b
    return q_out, b_out


def _fallback(n, z1_body, r1_nav):
    if z1_body is None or r1_nav is None:
        return np.full((n, 3), np.nan), np.full((n, 3), np.nan)
    z = np.ascontiguousarray(np.broadcast_to(np.asarray(z1_body, float), (n, 3)))
    r = np.ascontiguousarray(np.broadcast_to(np.asarray(r1_nav, float), (n, 3)))
    return z, r


def csmo_filter(dt_s: np.ndarray, w_body_rad_s: np.ndarray, q_meas_nav_from_body: np.ndarray,
                gains: CsmoGains, q0: np.ndarray, b0_rad_s: np.ndarray | None = None,
                z1_body: np.ndarray | None = None, r1_nav: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Run the CSMO (numba loop).

    ``dt_s (N,)``: time since the previous sample (s; ``dt[0]`` is the step from the initial
    state, usually 0); ``w_body_rad_s (N, 3)`` gyro; ``q_meas_nav_from_body (N, 4)`` vector-pair
    attitude, NaN rows = no correction (pure propagation, e.g. eclipse); ``gains`` per sample;
    ``q0 (4,)`` initial attitude; ``b0_rad_s (3,)`` initial gyro bias.
    Single-vector fallback (an extension for eclipses): where ``q_meas`` is NaN but a vector
    pair ``z1_body (N, 3)`` / ``r1_nav (N, 3)`` is given (e.g. the field alone), the error
    quaternion is the shortest rotation taking the predicted ``R z1`` onto ``r1`` - it
    corrects the two axes the vector observes and leaves the rotation about it to the gyro.
    Returns ``(q_nav_from_body (N, 4) with w >= 0, bias_body_rad_s (N, 3))``.
    """
    b0 = np.zeros(3) if b0_rad_s is None else b0_rad_s
    dt, w, q_m, (k1, k2, kb), q0, b0 = _check(dt_s, w_body_rad_s, q_meas_nav_from_body, gains, q0, b0)
    z1, r1 = _fallback(dt.shape[0], z1_body, r1_nav)
    return _csmo_loop(dt, w, q_m, k1, k2, kb, float(gains.rho), q0, b0, z1, r1,
                      float(gains.heading_gate_rad), float(gains.max_reject_s), float(gains.recovery_boost))


def csmo_filter_reference(dt_s, w_body_rad_s, q_meas_nav_from_body, gains: CsmoGains, q0,
                          b0_rad_s=None, z1_body=None, r1_nav=None) -> tuple[np.ndarray, np.ndarray]:
    """Plain-Python/numpy reference of :func:`csmo_filter` (same equations, for tests)."""
    b0 = np.zeros(3) if b0_rad_s is None else b0_rad_s
    dt, w, q_m, (k1, k2, kb), q, b = _check(dt_s, w_body_rad_s, q_meas_nav_from_body, gains, q0, b0)
    n = dt.shape[0]
    z1, r1 = _fallback(n, z1_body, r1_nav)
    rejected, recovering = 0.0, False
    q_out = np.empty((n, 4))
    b_out = np.empty((n, 3))
    for k in range(n):
        q = rot.quat_normalize(rot.quat_multiply(q, rot.rotvec_to_quat((w[k] - b) * dt[k])))
        qe = None
        if np.isfinite(q_m[k]).all():
            qe = rot.quat_multiply(q_m[k], rot.quat_conj(q))
        elif np.isfinite(z1[k]).all() and np.isfinite(r1[k]).all() and np.linalg.norm(z1[k]) > 0 \
                and np.linalg.norm(r1[k]) > 0:
            v = rot.quat_rotate(q, z1[k] / np.linalg.norm(z1[k]))
            r = r1[k] / np.linalg.norm(r1[k])
            c = np.cross(v, r)
            sn = np.linalg.norm(c)
            ang = math.atan2(sn, v @ r)
            qe = np.array([0, 0, 0, 1.0]) if sn < 1e-15 else np.append(math.sin(0.5 * ang) / sn * c,
                                                                       math.cos(0.5 * ang))
        if qe is not None:
            qe = qe if qe[3] >= 0 else -qe
            if gains.heading_gate_rad > 0:
                big = 2.0 * abs(qe[2]) > gains.heading_gate_rad
                if big and not recovering and rejected >= gains.max_reject_s:
                    recovering = True
                if big and not recovering:
                    rejected += dt[k]
                    qe = qe.copy()
                    qe[2] = 0.0
                else:
                    if 2.0 * abs(qe[2]) < 0.2 * gains.heading_gate_rad:
                        recovering = False
                    rejected = 0.0
            u = k1[k] * np.clip(qe[:3] / gains.rho, -1.0, 1.0) + k2[k] * qe[:3]
            if recovering:
                u = u.copy()
                u[2] *= gains.recovery_boost
            dq = rot.quat_normalize(np.append(u * dt[k], 1.0))
            q = rot.quat_normalize(rot.quat_multiply(dq, q))
            b = b - dt[k] * (rot.quat_to_dcm(q).T @ (kb[k] * 2.0 * qe[:3]))
        q_out[k] = rot.quat_positive(q)
        b_out[k] = b
    return q_out, b_out


def csmo_sigma_deg(dt_s: np.ndarray, bandwidth_rad_s: np.ndarray, sigma_meas_rad: np.ndarray,
                   gyro_noise_rad_s_sqrt_hz: float, have_meas: np.ndarray) -> np.ndarray:
    """Approximate 1-sigma CSMO error (deg, ``(N, 3)``) from the linearised first-order loop.

    Per axis, ``P <- (1 - K dt)^2 P + (K dt)^2 s_m^2 + s_g^2 dt`` when a vector-pair attitude
    is used, ``P <- P + s_g^2 dt`` otherwise (eclipse): the variance of a first-order
    complementary filter of white errors. ``bandwidth_rad_s (N, 3)``, ``sigma_meas_rad (N, 3)``
    (e.g. the Wahba sigma; NaN when absent). Vectorised via a compiled recursion.
    """
    kdt = np.clip(np.asarray(bandwidth_rad_s, float) * np.asarray(dt_s, float)[:, None], 0.0, 1.0)
    sm2 = np.where(np.isfinite(sigma_meas_rad), np.asarray(sigma_meas_rad, float) ** 2, 0.0)
    return np.degrees(np.sqrt(_sigma_loop(np.ascontiguousarray(kdt), np.ascontiguousarray(sm2),
                                          np.ascontiguousarray(dt_s, dtype=float),
                                          float(gyro_noise_rad_s_sqrt_hz) ** 2,
                                          np.ascontiguousarray(have_meas, dtype=np.bool_))))


@numba.njit(cache=True)
def _sigma_loop(kdt, sm2, dt, qg, have):
    n = kdt.shape[0]
    out = np.empty((n, 3))
    p = np.empty(3)
    first = True
    for k in range(n):
        for i in range(3):
            if first:
                p[i] = sm2[k, i] if have[k] else math.inf
            elif have[k] and sm2[k, i] > 0:
                p[i] = (1 - kdt[k, i]) ** 2 * p[i] + kdt[k, i] ** 2 * sm2[k, i] + qg * dt[k]
            else:
                p[i] = p[i] + qg * dt[k]
            out[k, i] = p[i]
        first = False
    return out
