"""Rigid-body attitude dynamics, error-state Jacobians and process noise (Bak 1999, ch. 4-5).

State conventions used by :mod:`recon.mekf` and :mod:`recon.smoother`:

* ``q`` — ``q_gcrs_from_body`` (scalar-last, ``R(q) @ v_body = v_gcrs``); kinematics
  ``dq/dt = 1/2 q ⊗ [w, 0]`` with ``w`` the body rate relative to inertial space (thesis 4.2).
* ``h_body_Nms`` — angular momentum in the body frame, ``h = I w``.  Carrying ``h`` instead of
  ``w`` makes the spin-axis inertia state of thesis 7.3.2 conserve angular momentum by
  construction: when the inertia estimate changes, ``w = h / I`` changes and ``H`` stays.
* Euler's equation in momentum form ``dh/dt = h x w + tau`` (thesis eq. 3.x / 4.7.2) with the
  gravity-gradient torque ``tau_gg = 3 mu / |r|^3 u x (I u)`` (``u`` the nadir-opposite unit
  vector in the body frame) and the magnetic torque ``(m_tlm + m_res) x B_body``.
* Error state (body frame attitude error ``dtheta`` with ``q_true = q ⊗ exp(dtheta/2)``,
  Lefferts, Markley & Shuster 1982; Markley & Crassidis 2014 ch. 6), in this order, the
  optional blocks only when the layout enables them::

      dtheta (3, rad) | dh (3, N m s) | dJ (1, kg m^2, spin-axis inertia) |
      dr (1, kg m^2/s, its rate: a Gauss-Markov thermal lag) | dm (3, A m^2, residual dipole) |
      de (3, nT, field-model error in GCRS, first-order Gauss-Markov)

The functions prefixed ``nb_`` are numba-compiled per-sample kernels on 1-D arrays (their
``.py_func`` is the same code interpreted, which the reference filter uses); the others are
vectorised numpy forms over ``(N, 3)`` epochs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .rotations_nb import (nb_cross, nb_dcm, nb_dcm_elems, nb_quat_mul, nb_quat_rotvec,  # noqa: F401
                           nb_quat_times_exp, nb_rotvec_quat, nb_to_body)

MU_EARTH_M3_S2 = 3.986004418e14  # WGS84 / EGM96 GM, m^3 s^-2

__all__ = [
    "MU_EARTH_M3_S2",
    "Layout",
    "make_layout",
    "gravity_gradient_torque_Nm",
    "magnetic_torque_Nm",
    "euler_hdot_Nm",
    "nb_propagate_state",
    "nb_propagate_state_into",
    "nb_error_jacobian",
    "nb_error_jacobian_into",
    "nb_discretise",
    "nb_process_noise_diag",
]


# --------------------------------------------------------------------------------------------
# error-state layout
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Layout:
    """Index map of the error state; ``-1`` marks a disabled block.  ``spin_axis`` is the body axis
    (0, 1, 2) of the inertia state (the largest principal moment for a spinner); ``i_r`` the
    inertia's rate (``dJ/dt = r``, ``dr/dt = -r / tau_r``; only with the inertia state)."""

    n: int
    i_j: int
    i_e: int
    i_m: int
    spin_axis: int
    i_r: int = -1

    def as_array(self) -> np.ndarray:
        """``int64 [n, i_j, i_e, i_m, spin_axis, i_r]`` for the compiled kernels."""
        return np.array([self.n, self.i_j, self.i_e, self.i_m, self.spin_axis, self.i_r], dtype=np.int64)


def make_layout(inertia_state: bool, field_error_states: bool, dipole_states: bool,
                spin_axis: int, inertia_rate_state: bool = False) -> Layout:
    """Error-state layout with the optional blocks switched on or off, in the order
    ``[dtheta, dh, dJ, dr, dm, de]``: the compiled filter's internal order (dynamic states, constants,
    then the Gauss-Markov field error; ``recon.mekf._kernel_order``), so that it stores its
    per-sample covariances without a permutation (the gravity-gradient day run: 5.05 -> 3.40
    us per forward step at n = 13).  ``inertia_rate_state`` (with ``inertia_state``): the
    inertia's rate ``dr`` as a state, which makes ``dJ`` dynamic too."""
    n = 6
    i_j = i_e = i_m = i_r = -1
    if inertia_state:
        i_j, n = n, n + 1
        if inertia_rate_state:
            i_r, n = n, n + 1
    if dipole_states:
        i_m, n = n, n + 3
    if field_error_states:
        i_e, n = n, n + 3
    return Layout(n=n, i_j=i_j, i_e=i_e, i_m=i_m, spin_axis=int(spin_axis), i_r=i_r)


# --------------------------------------------------------------------------------------------
# vectorised physics (readable forms, used by tests, init and the simulator if it wishes)
# --------------------------------------------------------------------------------------------
def gravity_gradient_torque_Nm(r_body_km: np.ndarray, inertia_kgm2: np.ndarray) -> np.ndarray:
    """Gravity-gradient torque ``3 mu/|r|^3 u x (I u)`` (N m, body), ``r_body_km (N,3)`` the
    spacecraft position expressed in body axes, ``inertia_kgm2 (3,)`` or ``(N,3)`` principal
    moments (Wertz 1978 eq. 17-38; thesis eq. 3.20)."""
    r = np.asarray(r_body_km, float) * 1e3
    rn = np.linalg.norm(r, axis=-1, keepdims=True)
    u = r / rn
    return 3.0 * MU_EARTH_M3_S2 / rn**3 * np.cross(u, np.asarray(inertia_kgm2, float) * u)


def magnetic_torque_Nm(dipole_body_Am2: np.ndarray, b_body_nT: np.ndarray) -> np.ndarray:
    """Magnetic torque ``m x B`` (N m), dipole in A m^2, field in nT, both body frame ``(N,3)``."""
    return np.cross(np.asarray(dipole_body_Am2, float), np.asarray(b_body_nT, float) * 1e-9)


def euler_hdot_Nm(h_body_Nms: np.ndarray, inertia_kgm2: np.ndarray, torque_Nm: np.ndarray) -> np.ndarray:
    """Euler's equations in momentum form ``dh/dt = h x (h / I) + tau`` (body frame, N m)."""
    h = np.asarray(h_body_Nms, float)
    return np.cross(h, h / np.asarray(inertia_kgm2, float)) + np.asarray(torque_Nm, float)


# --------------------------------------------------------------------------------------------
# compiled per-sample kernels (quaternion algebra in recon.rotations_nb)
# --------------------------------------------------------------------------------------------
@numba.njit(cache=True, inline="always")
def _to_body3(q, v0, v1, v2):
    """``R(q)^T v`` on scalars, the same arithmetic as ``nb_to_body`` (no heap allocation)."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = nb_dcm_elems(q[0], q[1], q[2], q[3])
    return (m00 * v0 + m10 * v1 + m20 * v2, m01 * v0 + m11 * v1 + m21 * v2, m02 * v0 + m12 * v1 + m22 * v2)


@numba.njit(cache=True, inline="always")
def _torque3(q, inertia, r_gcrs_km, b_gcrs_nT, dipole_Am2, use_gg):
    """:func:`nb_torque` on scalars (same arithmetic order, no heap allocation)."""
    t0 = 0.0
    t1 = 0.0
    t2 = 0.0
    if use_gg:
        r0, r1, r2 = _to_body3(q, r_gcrs_km[0], r_gcrs_km[1], r_gcrs_km[2])
        rn = np.sqrt(r0 ** 2 + r1 ** 2 + r2 ** 2)
        if rn > 0:
            u0, u1, u2 = r0 / rn, r1 / rn, r2 / rn
            iu0, iu1, iu2 = inertia[0] * u0, inertia[1] * u1, inertia[2] * u2
            k = 3.0 * MU_EARTH_M3_S2 / (rn * 1e3) ** 3
            t0 += k * (u1 * iu2 - u2 * iu1)
            t1 += k * (u2 * iu0 - u0 * iu2)
            t2 += k * (u0 * iu1 - u1 * iu0)
    if dipole_Am2[0] != 0.0 or dipole_Am2[1] != 0.0 or dipole_Am2[2] != 0.0:
        b0, b1, b2 = _to_body3(q, b_gcrs_nT[0], b_gcrs_nT[1], b_gcrs_nT[2])
        b0, b1, b2 = b0 * 1e-9, b1 * 1e-9, b2 * 1e-9
        t0 += dipole_Am2[1] * b2 - dipole_Am2[2] * b1
        t1 += dipole_Am2[2] * b0 - dipole_Am2[0] * b2
        t2 += dipole_Am2[0] * b1 - dipole_Am2[1] * b0
    return t0, t1, t2


@numba.njit(cache=True)
def nb_torque(q, inertia, r_gcrs_km, b_gcrs_nT, dipole_Am2, use_gg):
    """Total modelled torque (N m, body): gravity gradient (if ``use_gg``) + ``m x B``."""
    tau = np.empty(3)
    tau[0], tau[1], tau[2] = _torque3(q, inertia, r_gcrs_km, b_gcrs_nT, dipole_Am2, use_gg)
    return tau


@numba.njit(cache=True)
def nb_hdot(q, h, inertia, r_gcrs_km, b_gcrs_nT, dipole_Am2, use_gg):
    """``dh/dt = h x (h/I) + tau`` (N m)."""
    w = h / inertia
    return nb_cross(h, w) + nb_torque(q, inertia, r_gcrs_km, b_gcrs_nT, dipole_Am2, use_gg)


MAX_SUBSTEPS = 4096


@numba.njit(cache=True)
def nb_n_substeps(h, inertia, dt_s, max_rot_rad, max_substep_s):
    """Number of integration substeps so that each turns the body by <= max_rot_rad, capped at
    :data:`MAX_SUBSTEPS` (a diverged hypothesis can reach absurd rates; NaN rates give 1)."""
    w0, w1, w2 = h[0] / inertia[0], h[1] / inertia[1], h[2] / inertia[2]
    wn = np.sqrt(w0 ** 2 + w1 ** 2 + w2 ** 2)
    x1 = wn * abs(dt_s) / max_rot_rad
    x2 = abs(dt_s) / max_substep_s
    x = max(x1, x2) if x1 == x1 else x2
    if not x < MAX_SUBSTEPS:
        return MAX_SUBSTEPS
    return max(int(np.ceil(x)), 1)


SQRT3_6 = math.sqrt(3.0) / 6.0
SQRT3_12 = math.sqrt(3.0) / 12.0


@numba.njit(cache=True, inline="always")
def _hdot3(h0, h1, h2, i0, i1, i2, t0, t1, t2):
    """``h x (h / I) + tau`` on scalars (no heap allocation in the hot loop)."""
    w0, w1, w2 = h0 / i0, h1 / i1, h2 / i2
    return h1 * w2 - h2 * w1 + t0, h2 * w0 - h0 * w2 + t1, h0 * w1 - h1 * w0 + t2


@numba.njit(cache=True)
def nb_propagate_state(q, h, inertia, r_gcrs_km, b_gcrs_nT, dipole_Am2, use_gg, dt_s, nsub):
    """Propagate attitude and momentum over ``dt_s`` in ``nsub`` substeps.

    Momentum: classical RK4, with the torques (gravity gradient, ``m x B``) evaluated once per
    substep at its starting attitude (they change by < 1e-3 relative over a substep).  Attitude:
    fourth-order Magnus (two Gauss points, rates from the cubic Hermite interpolant of h), exact
    for a constant rate and unit norm by construction, so the spin phase of a 10 rpm spinner
    does not drift as RK4 on ``q`` would.  Position and field are held at the step start.
    """
    qq = q.copy()
    hh = h.copy()
    nb_propagate_state_into(qq, hh, inertia, r_gcrs_km, b_gcrs_nT, dipole_Am2, use_gg, dt_s, nsub)
    return qq, hh


@numba.njit(cache=True)
def nb_propagate_state_into(qq, hh, inertia, r_gcrs_km, b_gcrs_nT, dipole_Am2, use_gg, dt_s, nsub):
    """:func:`nb_propagate_state` updating ``qq (4,)`` and ``hh (3,)`` in place (no allocation)."""
    hs = dt_s / nsub
    i0, i1, i2 = inertia[0], inertia[1], inertia[2]
    h0, h1, h2 = hh[0], hh[1], hh[2]
    ga = 0.5 - SQRT3_6
    gb = 0.5 + SQRT3_6
    for _ in range(nsub):
        t0, t1, t2 = _torque3(qq, inertia, r_gcrs_km, b_gcrs_nT, dipole_Am2, use_gg)
        a0, a1, a2 = _hdot3(h0, h1, h2, i0, i1, i2, t0, t1, t2)
        b0, b1, b2 = _hdot3(h0 + 0.5 * hs * a0, h1 + 0.5 * hs * a1, h2 + 0.5 * hs * a2, i0, i1, i2, t0, t1, t2)
        c0, c1, c2 = _hdot3(h0 + 0.5 * hs * b0, h1 + 0.5 * hs * b1, h2 + 0.5 * hs * b2, i0, i1, i2, t0, t1, t2)
        d0, d1, d2 = _hdot3(h0 + hs * c0, h1 + hs * c1, h2 + hs * c2, i0, i1, i2, t0, t1, t2)
        n0 = h0 + hs / 6.0 * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
        n1 = h1 + hs / 6.0 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
        n2 = h2 + hs / 6.0 * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
        f0, f1, f2 = _hdot3(n0, n1, n2, i0, i1, i2, t0, t1, t2)
        # rates at the two Gauss points (cubic Hermite of h between the substep ends)
        x = ga
        e00 = 2 * x**3 - 3 * x**2 + 1
        e10 = (x**3 - 2 * x**2 + x) * hs
        e01 = -2 * x**3 + 3 * x**2
        e11 = (x**3 - x**2) * hs
        wa0 = (e00 * h0 + e10 * a0 + e01 * n0 + e11 * f0) / i0
        wa1 = (e00 * h1 + e10 * a1 + e01 * n1 + e11 * f1) / i1
        wa2 = (e00 * h2 + e10 * a2 + e01 * n2 + e11 * f2) / i2
        x = gb
        e00 = 2 * x**3 - 3 * x**2 + 1
        e10 = (x**3 - 2 * x**2 + x) * hs
        e01 = -2 * x**3 + 3 * x**2
        e11 = (x**3 - x**2) * hs
        wb0 = (e00 * h0 + e10 * a0 + e01 * n0 + e11 * f0) / i0
        wb1 = (e00 * h1 + e10 * a1 + e01 * n1 + e11 * f1) / i1
        wb2 = (e00 * h2 + e10 * a2 + e01 * n2 + e11 * f2) / i2
        # fourth-order Magnus step for dq/dt = q ⊗ w/2 (Iserles, Munthe-Kaas et al. 2000)
        c = SQRT3_12 * hs * hs
        p0 = 0.5 * hs * (wa0 + wb0) + c * (wa1 * wb2 - wa2 * wb1)
        p1 = 0.5 * hs * (wa1 + wb1) + c * (wa2 * wb0 - wa0 * wb2)
        p2 = 0.5 * hs * (wa2 + wb2) + c * (wa0 * wb1 - wa1 * wb0)
        qq[0], qq[1], qq[2], qq[3] = nb_quat_times_exp(qq[0], qq[1], qq[2], qq[3], p0, p1, p2)
        h0, h1, h2 = n0, n1, n2
    hh[0], hh[1], hh[2] = h0, h1, h2


@numba.njit(cache=True)
def _skew_into(F, r0, c0, v, scale):
    """F[r0:r0+3, c0:c0+3] += scale * [v x]."""
    F[r0 + 0, c0 + 1] += -scale * v[2]
    F[r0 + 0, c0 + 2] += scale * v[1]
    F[r0 + 1, c0 + 0] += scale * v[2]
    F[r0 + 1, c0 + 2] += -scale * v[0]
    F[r0 + 2, c0 + 0] += -scale * v[1]
    F[r0 + 2, c0 + 1] += scale * v[0]


@numba.njit(cache=True)
def _sk(v):
    m = np.zeros((3, 3))
    _skew_into(m, 0, 0, v, 1.0)
    return m


@numba.njit(cache=True)
def nb_error_jacobian(q, h, inertia, r_gcrs_km, b_gcrs_nT, dipole_tot_Am2, use_gg, layout, tau_e_s, tau_r_s=0.0):
    """Continuous error-state Jacobian ``F`` (n x n) of thesis 4.7.2 in the momentum form.

    ``d(dtheta)/dt = -[w x] dtheta + I^-1 dh - e_s (w_s/J) dJ``
    ``d(dh)/dt = ([h x] I^-1 - [w x]) dh - (w_s/J) [h x] e_s dJ + dtau/ddtheta dtheta
    + dtau_gg/dJ dJ - [B x] dm``;  ``d(de)/dt = -de / tau_e``; with the inertia-rate state
    ``d(dJ)/dt = dr``, ``d(dr)/dt = -dr / tau_r`` (``tau_r_s <= 0``: a random walk, no decay).
    ``dipole_tot_Am2`` is telemetry + residual-dipole estimate (the torque's lever).
    """
    F = np.zeros((layout[0], layout[0]))
    nb_error_jacobian_into(F, q, h, inertia, r_gcrs_km, b_gcrs_nT, dipole_tot_Am2, use_gg, layout, tau_e_s, tau_r_s)
    return F


@numba.njit(cache=True)
def nb_error_jacobian_into(F, q, h, inertia, r_gcrs_km, b_gcrs_nT, dipole_tot_Am2, use_gg, layout, tau_e_s, tau_r_s=0.0):
    """:func:`nb_error_jacobian` written into ``F`` without heap allocation (the filter's hot
    loop).  Only rows 0-5, the inertia-rate entries and the field-error diagonal are written: the
    other rows of ``F`` (the constant states J, m) must already be zero, e.g. ``F`` allocated once
    with ``np.zeros``."""
    n = layout[0]
    i_j = layout[1]
    i_e = layout[2]
    i_m = layout[3]
    s = layout[4]
    for i in range(6):
        for j in range(n):
            F[i, j] = 0.0
    i0, i1, i2 = inertia[0], inertia[1], inertia[2]
    h0, h1, h2 = h[0], h[1], h[2]
    w0, w1, w2 = h0 / i0, h1 / i1, h2 / i2
    # attitude kinematics: -[w x] dtheta + I^-1 dh
    F[0, 1] = w2
    F[0, 2] = -w1
    F[1, 0] = -w2
    F[1, 2] = w0
    F[2, 0] = w1
    F[2, 1] = -w0
    F[0, 3] = 1.0 / i0
    F[1, 4] = 1.0 / i1
    F[2, 5] = 1.0 / i2
    # Euler: d(h x w)/dh = [h x] I^-1 - [w x]
    F[3, 4] = -h2 / i1 + w2
    F[3, 5] = h1 / i2 - w1
    F[4, 3] = h2 / i0 - w2
    F[4, 5] = -h0 / i2 + w0
    F[5, 3] = -h1 / i0 + w1
    F[5, 4] = h0 / i1 - w0
    # [h x] as a flat row-major tuple (runtime-indexable, no allocation)
    hx = (0.0, -h2, h1, h2, 0.0, -h0, -h1, h0, 0.0)
    if i_j >= 0:
        J = inertia[s]
        ws = h[s] / J
        F[s, i_j] = -ws / J
        for i in range(3):
            F[3 + i, i_j] += -(ws / J) * hx[3 * i + s]
    if use_gg:
        r0, r1, r2 = _to_body3(q, r_gcrs_km[0], r_gcrs_km[1], r_gcrs_km[2])
        rn = np.sqrt(r0 ** 2 + r1 ** 2 + r2 ** 2)
        if rn > 0:
            u0, u1, u2 = r0 / rn, r1 / rn, r2 / rn
            k = 3.0 * MU_EARTH_M3_S2 / (rn * 1e3) ** 3
            ux = (0.0, -u2, u1, u2, 0.0, -u0, -u1, u0, 0.0)
            v0, v1, v2 = i0 * u0, i1 * u1, i2 * u2
            iux = (0.0, -v2, v1, v2, 0.0, -v0, -v1, v0, 0.0)
            # dtau/du = k([u x] I - [(I u) x]); du/ddtheta = [u x]
            for i in range(3):
                a0 = k * (ux[3 * i] * i0 - iux[3 * i])
                a1 = k * (ux[3 * i + 1] * i1 - iux[3 * i + 1])
                a2 = k * (ux[3 * i + 2] * i2 - iux[3 * i + 2])
                for j in range(3):
                    acc = 0.0
                    acc += a0 * ux[j]
                    acc += a1 * ux[3 + j]
                    acc += a2 * ux[6 + j]
                    F[3 + i, j] += acc
            if i_j >= 0:
                us = u0 if s == 0 else (u1 if s == 1 else u2)
                for i in range(3):
                    F[3 + i, i_j] += k * us * ux[3 * i + s]
    b0, b1, b2 = _to_body3(q, b_gcrs_nT[0], b_gcrs_nT[1], b_gcrs_nT[2])
    b0, b1, b2 = b0 * 1e-9, b1 * 1e-9, b2 * 1e-9
    m0, m1, m2 = dipole_tot_Am2[0], dipole_tot_Am2[1], dipole_tot_Am2[2]
    if m0 != 0.0 or m1 != 0.0 or m2 != 0.0:
        mx = (0.0, -m2, m1, m2, 0.0, -m0, -m1, m0, 0.0)
        bx = (0.0, -b2, b1, b2, 0.0, -b0, -b1, b0, 0.0)
        for i in range(3):
            for j in range(3):
                acc = 0.0
                for l in range(3):
                    acc += mx[3 * i + l] * bx[3 * l + j]
                F[3 + i, j] += acc
    if i_m >= 0:
        # -[B x] dm
        F[3, i_m + 1] = b2
        F[3, i_m + 2] = -b1
        F[4, i_m] = -b2
        F[4, i_m + 2] = b0
        F[5, i_m] = b1
        F[5, i_m + 1] = -b0
    if i_e >= 0:
        for i in range(3):
            F[i_e + i, i_e + i] = -1.0 / tau_e_s
    if layout.shape[0] > 5 and layout[5] >= 0:
        F[i_j, layout[5]] = 1.0
        F[layout[5], layout[5]] = -1.0 / tau_r_s if tau_r_s > 0 else 0.0
    return F


@numba.njit(cache=True)
def nb_process_noise_diag(layout, q_att, q_torque, q_inertia, q_field, q_dipole):
    """Diagonal continuous process-noise PSD (thesis 5.4.2): attitude stabilising noise
    (rad^2/s), torque input noise (N^2 m^2 s), inertia, Gauss-Markov field-error drive
    ``2 sigma^2 / tau`` (nT^2/s) and residual-dipole random walk (A^2 m^4 / s); the inertia rate's
    drive is 0 here (the filter sets it per sample from the thermal-lag walk)."""
    n = layout[0]
    qd = np.zeros(n)
    for i in range(3):
        qd[i] = q_att
        qd[3 + i] = q_torque
    if layout[1] >= 0:
        qd[layout[1]] = q_inertia
    if layout[2] >= 0:
        for i in range(3):
            qd[layout[2] + i] = q_field
    if layout[3] >= 0:
        for i in range(3):
            qd[layout[3] + i] = q_dipole
    return qd


@numba.njit(cache=True)
def nb_mm(A, B):
    """``A @ B`` for small dense matrices, skipping zeros of ``A`` (the error-state Jacobian and
    transition matrices are block sparse; BLAS calls cost more than the arithmetic here)."""
    n, m = A.shape
    p = B.shape[1]
    C = np.zeros((n, p))
    for i in range(n):
        for l in range(m):
            a = A[i, l]
            if a != 0.0:
                for j in range(p):
                    C[i, j] += a * B[l, j]
    return C


@numba.njit(cache=True)
def nb_mmt(A, B):
    """``A @ B.T``, skipping zeros of ``B``."""
    n, m = A.shape
    p = B.shape[0]
    C = np.zeros((n, p))
    for j in range(p):
        for l in range(m):
            b = B[j, l]
            if b != 0.0:
                for i in range(n):
                    C[i, j] += A[i, l] * b
    return C


@numba.njit(cache=True)
def nb_sandwich(Phi, P, Q):
    """Symmetric ``Phi @ P @ Phi.T + Q``."""
    T = nb_mm(Phi, P)
    out = nb_mmt(T, Phi)
    n = out.shape[0]
    for i in range(n):
        for j in range(i, n):
            v = 0.5 * (out[i, j] + out[j, i]) + Q[i, j]
            out[i, j] = v
            out[j, i] = v
    return out


@numba.njit(cache=True)
def nb_inertia_torque_psd(q, h, inertia, r_gcrs_km, use_gg, rel_sigma, corr_s, gyro_weight):
    """Torque PSD (N^2 m^2 s, per body axis) from uncertain principal moments (thesis 5.4.2):
    the torque error ``w x (dI w) + 3 mu/r^3 u x (dI u)`` is, per axis ``i`` (``j, k`` the
    others), ``(w_j w_k + 3 n^2 u_j u_k)(dI_k - dI_j)``, of variance
    ``(sqrt(g) w_j w_k + 3 n^2 u_j u_k)^2 (s_j^2 + s_k^2)`` with
    ``s = rel_sigma * I``; it is slow, so as white noise its PSD is ``2 sigma^2 corr_s``.
    ``gyro_weight`` ``g`` scales the gyroscopic part: 0 for a spinner, whose transverse rates
    oscillate at the nutation frequency so that term only mis-sizes a bounded nutation instead
    of driving a random walk."""
    out = np.empty(3)
    out[0], out[1], out[2] = _inertia_torque_psd3(q, h, inertia, r_gcrs_km, use_gg, rel_sigma, corr_s, gyro_weight)
    return out


@numba.njit(cache=True, inline="always")
def _inertia_torque_psd3(q, h, inertia, r_gcrs_km, use_gg, rel_sigma, corr_s, gyro_weight):
    """:func:`nb_inertia_torque_psd` on scalars (same arithmetic, no heap allocation)."""
    if rel_sigma <= 0.0:
        return 0.0, 0.0, 0.0
    w = (h[0] / inertia[0], h[1] / inertia[1], h[2] / inertia[2])
    sg = (rel_sigma * inertia[0], rel_sigma * inertia[1], rel_sigma * inertia[2])
    u = (0.0, 0.0, 0.0)
    k3 = 0.0
    if use_gg:
        r0, r1, r2 = _to_body3(q, r_gcrs_km[0], r_gcrs_km[1], r_gcrs_km[2])
        rn = np.sqrt(r0 ** 2 + r1 ** 2 + r2 ** 2)
        if rn > 0:
            u = (r0 / rn, r1 / rn, r2 / rn)
            k3 = 3.0 * MU_EARTH_M3_S2 / (rn * 1e3) ** 3
    sgw = np.sqrt(gyro_weight)
    o0 = 2.0 * ((sgw * w[1] * w[2] + k3 * u[1] * u[2]) ** 2 * (sg[1] ** 2 + sg[2] ** 2)) * corr_s
    o1 = 2.0 * ((sgw * w[2] * w[0] + k3 * u[2] * u[0]) ** 2 * (sg[2] ** 2 + sg[0] ** 2)) * corr_s
    o2 = 2.0 * ((sgw * w[0] * w[1] + k3 * u[0] * u[1]) ** 2 * (sg[0] ** 2 + sg[1] ** 2)) * corr_s
    return o0, o1, o2


@numba.njit(cache=True)
def nb_discretise(F, qc_diag, dt_s):
    """Series discretisation over ``dt_s`` of Van Loan's (1978) integral
    ``Qd = int_0^dt e^{Fs} Q e^{F^T s} ds``: ``Phi = I + F dt + F^2 dt^2/2`` and
    ``Qd = Q dt + (F Q + Q F^T) dt^2/2 + (F^2 Q + 2 F Q F^T + Q F^2T) dt^3/6``, both with error
    ``O(|F dt|^3)``; callers keep ``|F dt|`` small by halving the step and doubling back."""
    n = F.shape[0]
    F2 = nb_mm(F, F)
    c2 = 0.5 * dt_s * dt_s
    c3 = dt_s ** 3 / 6.0
    c33 = dt_s ** 3 / 3.0
    Phi = np.empty((n, n))
    Qd = np.zeros((n, n))
    # F Q F^T over the nonzeros of F (Q diagonal)
    for l in range(n):
        ql = qc_diag[l] * c33
        if ql == 0.0:
            continue
        for i in range(n):
            a = F[i, l]
            if a != 0.0:
                for j in range(n):
                    Qd[i, j] += a * ql * F[j, l]
    for i in range(n):
        for j in range(n):
            Phi[i, j] = F[i, j] * dt_s + F2[i, j] * c2
            Qd[i, j] += (F[i, j] * qc_diag[j] + F[j, i] * qc_diag[i]) * c2 \
                + (F2[i, j] * qc_diag[j] + F2[j, i] * qc_diag[i]) * c3
        Phi[i, i] += 1.0
        Qd[i, i] += qc_diag[i] * dt_s
    return Phi, Qd
