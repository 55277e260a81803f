"""Truth rigid-body attitude model of the simulator (thesis section 5.3.1, chapter 2).

This is deliberately *not* the estimator's ``recon.dynamics``: a bug shared by the truth and
the filter would cancel in every test, so the truth model is written separately here.

State and equations (body frame, principal axes, inertia ``I(t) = diag(Ixx, Iyy, Izz)`` kg m^2)

    q      = q_gcrs_from_body, scalar-last, ``R(q).apply(v_body) = v_gcrs``
    H_body = I(t) w_body                       angular momentum, N m s, body frame
    dq/dt      = 1/2 q (x) [w_body, 0]          kinematics (Hamilton product, scalar-last)
    dH_body/dt = tau_body - w_body x H_body     Euler's equation with time-varying inertia,
                                                i.e. d(I w)/dt = tau - w x I w

Integrating ``H_body`` instead of ``w`` makes the inertial angular momentum ``R(q) H_body``
change only through the torque, so a spin-axis inertia change at an eclipse transition changes
the spin rate (``w = I^-1 H``) while conserving momentum, as on Freja (thesis section 7.2.3).

Torques (body frame, N m):
    gravity gradient   3 mu / r^3  n x (I n),         n = R^T r_hat       (Wertz 1978, eq. 17-43)
    magnetic           (m_res + m_cmd) x B,           B in tesla
    aerodynamic        r_cp x F,  F = -1/2 rho Cd A |v_rel| v_rel          (v_rel body, m/s)

The environment (position, field, density, relative velocity, inertia) is given on a uniform
time grid and interpolated linearly inside the integrator; the commanded dipole is held
(zero-order hold) from the grid. Integration is classical fixed-step RK4 with the quaternion
renormalised after every step; ``tests/test_sim.py`` states the error (energy and |H| drift
against the scenario length and a DOP853 reference). The hot loop is compiled with numba;
:func:`integrate_reference` is a plain-Python path of the same equations for tests.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from ..errors import InputError

MU_EARTH_M3_S2 = 3.986004418e14  # WGS84 / EGM96 GM, m^3 s^-2


@dataclass(frozen=True)
class TorqueParams:
    """Constant spacecraft properties that produce disturbance torques (body frame, SI)."""

    residual_dipole_Am2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    cp_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # centre of pressure - centre of mass
    drag_area_m2: float = 0.0
    drag_cd: float = 2.2
    gravity_gradient: bool = True

    def as_array(self) -> np.ndarray:
        """(9,) packed parameters for the compiled loop."""
        return np.array(
            [*self.residual_dipole_Am2, *self.cp_offset_m, self.drag_area_m2, self.drag_cd,
             1.0 if self.gravity_gradient else 0.0],
            dtype=float,
        )


@dataclass(frozen=True)
class EnvironmentGrid:
    """Inputs of the torque model on a uniform grid ``t0_s + k * dt_s`` (seconds from start).

    All arrays are time-first, GCRS unless named body:
    ``r_gcrs_km (M,3)``, ``v_rel_gcrs_m_s (M,3)`` velocity relative to the co-rotating
    atmosphere, ``b_gcrs_nT (M,3)``, ``rho_kg_m3 (M,)``, ``inertia_kgm2 (M,3)`` principal
    moments, ``dipole_cmd_body_Am2 (M,3)`` commanded magnetorquer dipole (held from each node).
    """

    t0_s: float
    dt_s: float
    r_gcrs_km: np.ndarray
    v_rel_gcrs_m_s: np.ndarray
    b_gcrs_nT: np.ndarray
    rho_kg_m3: np.ndarray
    inertia_kgm2: np.ndarray
    dipole_cmd_body_Am2: np.ndarray

    def packed(self) -> np.ndarray:
        """(M, 16) array: r(3), v_rel(3), b(3), rho(1), inertia(3), dipole(3)."""
        return np.ascontiguousarray(
            np.column_stack([
                self.r_gcrs_km, self.v_rel_gcrs_m_s, self.b_gcrs_nT, self.rho_kg_m3,
                self.inertia_kgm2, self.dipole_cmd_body_Am2,
            ]).astype(float)
        )


@dataclass(frozen=True)
class TruthAttitude:
    """Integrated truth at the output times: ``q_gcrs_from_body (N,4)`` (w >= 0),
    ``w_body_rad_s (N,3)``, ``h_body_Nms (N,3)``, ``inertia_kgm2 (N,3)``, ``torque_body_Nm (N,3)``."""

    q_gcrs_from_body: np.ndarray
    w_body_rad_s: np.ndarray
    h_body_Nms: np.ndarray
    inertia_kgm2: np.ndarray
    torque_body_Nm: np.ndarray


# ------------------------------------------------------------------------------------------
# compiled path
# ------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _env_at(env, t0, dt, t):
    """Linearly interpolated environment row at time t (s); dipole (cols 13:16) held."""
    m = env.shape[0]
    x = (t - t0) / dt
    if x <= 0.0:
        k = 0
        f = 0.0
    elif x >= m - 1:
        k = m - 2 if m > 1 else 0
        f = 1.0 if m > 1 else 0.0
    else:
        k = int(np.floor(x))
        f = x - k
    out = np.empty(16)
    k1 = k + 1 if m > 1 else k
    for j in range(13):
        out[j] = (1.0 - f) * env[k, j] + f * env[k1, j]
    kh = k if f < 1.0 else k1
    for j in range(13, 16):
        out[j] = env[kh, j]
    return out


@numba.njit(cache=True)
def _rot_T(q, v):
    """R(q)^T v (GCRS -> body) for scalar-last q."""
    x, y, z, w = q[0], q[1], q[2], q[3]
    # R^T v = rotation by the conjugate
    cx, cy, cz = -x, -y, -z
    tx = 2.0 * (cy * v[2] - cz * v[1])
    ty = 2.0 * (cz * v[0] - cx * v[2])
    tz = 2.0 * (cx * v[1] - cy * v[0])
    out = np.empty(3)
    out[0] = v[0] + w * tx + (cy * tz - cz * ty)
    out[1] = v[1] + w * ty + (cz * tx - cx * tz)
    out[2] = v[2] + w * tz + (cx * ty - cy * tx)
    return out


@numba.njit(cache=True)
def _cross(a, b):
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@numba.njit(cache=True)
def _torque(q, w, e, par):
    """Total external torque (body, N m) for attitude q, rate w, environment row e."""
    tau = np.zeros(3)
    inertia = e[10:13]
    if par[8] > 0.5:
        r = e[0:3] * 1000.0
        rn = np.sqrt(r[0] ** 2 + r[1] ** 2 + r[2] ** 2)
        n = _rot_T(q, r / rn)
        k = 3.0 * MU_EARTH_M3_S2 / rn ** 3
        i_n = inertia * n
        tau += k * _cross(n, i_n)
    b_body_T = _rot_T(q, e[6:9]) * 1e-9
    m = par[0:3] + e[13:16]
    tau += _cross(m, b_body_T)
    if par[6] > 0.0 and e[9] > 0.0:
        v = _rot_T(q, e[3:6])
        vn = np.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)
        f = -0.5 * e[9] * par[7] * par[6] * vn * v
        tau += _cross(par[3:6], f)
    return tau


@numba.njit(cache=True)
def _deriv(t, y, env, t0, dt, par):
    e = _env_at(env, t0, dt, t)
    q = y[0:4]
    h = y[4:7]
    w = h / e[10:13]
    tau = _torque(q, w, e, par)
    dy = np.empty(7)
    # dq/dt = 1/2 q (x) [w, 0]
    x, yq, z, s = q[0], q[1], q[2], q[3]
    dy[0] = 0.5 * (s * w[0] + yq * w[2] - z * w[1])
    dy[1] = 0.5 * (s * w[1] + z * w[0] - x * w[2])
    dy[2] = 0.5 * (s * w[2] + x * w[1] - yq * w[0])
    dy[3] = -0.5 * (x * w[0] + yq * w[1] + z * w[2])
    wxh = _cross(w, h)
    for j in range(3):
        dy[4 + j] = tau[j] - wxh[j]
    return dy


@numba.njit(cache=True)
def _integrate_nb(t_out_s, y0, env, t0, dt, par, n_sub):
    n = t_out_s.shape[0]
    out = np.empty((n, 7))
    y = y0.copy()
    out[0] = y
    for i in range(n - 1):
        h = (t_out_s[i + 1] - t_out_s[i]) / n_sub
        t = t_out_s[i]
        for _ in range(n_sub):
            k1 = _deriv(t, y, env, t0, dt, par)
            k2 = _deriv(t + 0.5 * h, y + 0.5 * h * k1, env, t0, dt, par)
            k3 = _deriv(t + 0.5 * h, y + 0.5 * h * k2, env, t0, dt, par)
            k4 = _deriv(t + h, y + h * k3, env, t0, dt, par)
            y = y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            qn = np.sqrt(y[0] ** 2 + y[1] ** 2 + y[2] ** 2 + y[3] ** 2)
            y[0:4] = y[0:4] / qn
            t += h
        out[i + 1] = y
    return out


@numba.njit(cache=True)
def _torques_at_nb(t_out_s, ys, env, t0, dt, par):
    n = t_out_s.shape[0]
    out = np.empty((n, 3))
    for i in range(n):
        e = _env_at(env, t0, dt, t_out_s[i])
        out[i] = _torque(ys[i, 0:4], ys[i, 4:7] / e[10:13], e, par)
    return out


# ------------------------------------------------------------------------------------------
# plain-Python reference path (same equations, numpy, no numba) for tests
# ------------------------------------------------------------------------------------------


def _env_at_py(env: np.ndarray, t0: float, dt: float, t: float) -> np.ndarray:
    m = env.shape[0]
    x = min(max((t - t0) / dt, 0.0), m - 1.0)
    k = min(int(np.floor(x)), max(m - 2, 0))
    f = x - k
    k1 = min(k + 1, m - 1)
    row = (1 - f) * env[k] + f * env[k1]
    row[13:16] = env[k1 if f >= 1.0 else k, 13:16]
    return row


def _torque_py(q: np.ndarray, e: np.ndarray, par: np.ndarray) -> np.ndarray:
    from ..rotations import quat_conj, quat_rotate

    qc = quat_conj(q)
    inertia = e[10:13]
    tau = np.zeros(3)
    if par[8] > 0.5:
        r_m = e[0:3] * 1e3
        rn = np.linalg.norm(r_m)
        n = quat_rotate(qc, r_m / rn)
        tau += 3 * MU_EARTH_M3_S2 / rn**3 * np.cross(n, inertia * n)
    tau += np.cross(par[0:3] + e[13:16], quat_rotate(qc, e[6:9]) * 1e-9)
    if par[6] > 0 and e[9] > 0:
        v = quat_rotate(qc, e[3:6])
        tau += np.cross(par[3:6], -0.5 * e[9] * par[7] * par[6] * np.linalg.norm(v) * v)
    return tau


def _deriv_py(t, y, env, t0, dt, par):
    from ..rotations import quat_multiply

    e = _env_at_py(env, t0, dt, t)
    q, h = y[:4], y[4:]
    w = h / e[10:13]
    dq = 0.5 * quat_multiply(q, np.array([w[0], w[1], w[2], 0.0]))
    dh = _torque_py(q, e, par) - np.cross(w, h)
    return np.concatenate([dq, dh])


# ------------------------------------------------------------------------------------------
# public API
# ------------------------------------------------------------------------------------------


def _check(t_out_s, q0, w0, env: EnvironmentGrid, n_sub):
    t = np.asarray(t_out_s, dtype=float)
    if t.ndim != 1 or t.size < 1 or np.any(np.diff(t) <= 0):
        raise InputError("t_out_s must be a 1-D strictly increasing array of seconds")
    q0 = np.asarray(q0, dtype=float)
    if q0.shape != (4,) or abs(np.linalg.norm(q0) - 1) > 1e-9:
        raise InputError(f"q0 must be a unit quaternion (x, y, z, w), got {q0}")
    w0 = np.asarray(w0, dtype=float)
    if w0.shape != (3,):
        raise InputError(f"w0_body_rad_s must have shape (3,), got {w0.shape}")
    if int(n_sub) < 1:
        raise InputError(f"n_sub must be >= 1, got {n_sub}")
    pk = env.packed()
    if pk.shape[1] != 16 or np.any(pk[:, 10:13] <= 0):
        raise InputError("environment inertia must be positive principal moments (M, 3)")
    # H0 = I(t0) w0 with the inertia at the first output time
    y0 = np.concatenate([q0, _env_at_py(pk, env.t0_s, env.dt_s, float(t[0]))[10:13] * w0])
    return t, y0, pk


def _finish(t, ys, pk, env, par) -> TruthAttitude:
    q = ys[:, :4] / np.linalg.norm(ys[:, :4], axis=1, keepdims=True)
    q = np.where(q[:, 3:4] < 0, -q, q)
    inertia = _interp_inertia(t, pk, env)
    h = ys[:, 4:]
    tau = _torques_at_nb(t, ys, pk, env.t0_s, env.dt_s, par)
    return TruthAttitude(q, h / inertia, h, inertia, tau)


def _interp_inertia(t, pk, env):
    tg = env.t0_s + env.dt_s * np.arange(pk.shape[0])
    return np.column_stack([np.interp(t, tg, pk[:, 10 + j]) for j in range(3)])


def integrate(t_out_s, q0_gcrs_from_body, w0_body_rad_s, env: EnvironmentGrid,
              torques: TorqueParams, n_sub: int = 1) -> TruthAttitude:
    """Integrate the truth attitude (compiled RK4).

    ``t_out_s (N,)`` output times (s, same origin as ``env``), strictly increasing; each output
    interval is split into ``n_sub`` RK4 steps. ``q0`` (4,) scalar-last GCRS-from-body,
    ``w0_body_rad_s`` (3,). Returns :class:`TruthAttitude` at ``t_out_s``.
    """
    t, y0, pk = _check(t_out_s, q0_gcrs_from_body, w0_body_rad_s, env, n_sub)
    par = torques.as_array()
    ys = _integrate_nb(t, y0, pk, float(env.t0_s), float(env.dt_s), par, int(n_sub))
    return _finish(t, ys, pk, env, par)


def integrate_reference(t_out_s, q0_gcrs_from_body, w0_body_rad_s, env: EnvironmentGrid,
                        torques: TorqueParams, n_sub: int = 1) -> TruthAttitude:
    """Plain-Python RK4 of the same equations (slow; for comparing with :func:`integrate`)."""
    t, y, pk = _check(t_out_s, q0_gcrs_from_body, w0_body_rad_s, env, n_sub)
    par = torques.as_array()
    ys = np.empty((t.size, 7))
    ys[0] = y
    for i in range(t.size - 1):
        h = (t[i + 1] - t[i]) / n_sub
        ti = t[i]
        for _ in range(int(n_sub)):
            k1 = _deriv_py(ti, y, pk, env.t0_s, env.dt_s, par)
            k2 = _deriv_py(ti + h / 2, y + h / 2 * k1, pk, env.t0_s, env.dt_s, par)
            k3 = _deriv_py(ti + h / 2, y + h / 2 * k2, pk, env.t0_s, env.dt_s, par)
            k4 = _deriv_py(ti + h, y + h * k3, pk, env.t0_s, env.dt_s, par)
            y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            y[:4] /= np.linalg.norm(y[:4])
            ti += h
        ys[i + 1] = y
    return _finish(t, ys, pk, env, par)


def deriv_reference(t_s: float, y: np.ndarray, env: EnvironmentGrid, torques: TorqueParams) -> np.ndarray:
    """d/dt of the state ``[q (4), H_body (3)]`` (plain Python), e.g. for a scipy DOP853 check."""
    return _deriv_py(float(t_s), np.asarray(y, float), env.packed(), env.t0_s, env.dt_s, torques.as_array())


def constant_environment(inertia_kgm2, t_end_s: float, r_gcrs_km=(7000.0, 0.0, 0.0),
                         b_gcrs_nT=(0.0, 0.0, 0.0), dt_s: float | None = None) -> EnvironmentGrid:
    """A two-node (or ``dt_s``-spaced) grid with fixed environment, e.g. for torque-free tests."""
    n = 2 if dt_s is None else int(np.ceil(t_end_s / dt_s)) + 1
    dt = t_end_s if dt_s is None else dt_s
    one = np.ones((n, 1))
    return EnvironmentGrid(
        t0_s=0.0, dt_s=float(dt), r_gcrs_km=one * np.asarray(r_gcrs_km, float),
        v_rel_gcrs_m_s=np.zeros((n, 3)), b_gcrs_nT=one * np.asarray(b_gcrs_nT, float),
        rho_kg_m3=np.zeros(n), inertia_kgm2=one * np.asarray(inertia_kgm2, float),
        dipole_cmd_body_Am2=np.zeros((n, 3)),
    )


def energy_J(w_body_rad_s: np.ndarray, inertia_kgm2: np.ndarray) -> np.ndarray:
    """Rotational kinetic energy ``1/2 w . I w`` (N,), J."""
    return 0.5 * np.sum(np.asarray(inertia_kgm2) * np.asarray(w_body_rad_s) ** 2, axis=-1)
