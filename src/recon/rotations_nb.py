"""Compiled (numba) counterparts of :mod:`recon.rotations` for per-sample loops.

Same conventions: scalar-last quaternions, ``nb_dcm(q) @ v == quat_rotate(q, v)``,
``nb_quat_mul(p, q)`` = "first q, then p". Used by the estimator kernels (``recon.dynamics``,
``recon.mekf``, ``recon.smoother``) and the gyro-aided filters (``recon.gyro``); the simulator's
truth model keeps its own on purpose. ``tests/test_rotations.py`` compares them with the numpy
functions.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True)
def nb_quat_mul(p, q):
    """Hamilton product ``p ⊗ q`` (scalar-last)."""
    out = np.empty(4)
    out[0] = p[3] * q[0] + q[3] * p[0] + p[1] * q[2] - p[2] * q[1]
    out[1] = p[3] * q[1] + q[3] * p[1] + p[2] * q[0] - p[0] * q[2]
    out[2] = p[3] * q[2] + q[3] * p[2] + p[0] * q[1] - p[1] * q[0]
    out[3] = p[3] * q[3] - p[0] * q[0] - p[1] * q[1] - p[2] * q[2]
    return out


@numba.njit(cache=True)
def nb_rotvec_quat(phi):
    """Exponential map of a rotation vector (rad) to a unit quaternion (scalar-last)."""
    a = np.sqrt(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2])
    out = np.empty(4)
    if a < 1e-6:
        k = 0.5 - a * a / 48.0
    else:
        k = np.sin(0.5 * a) / a
    out[0] = k * phi[0]
    out[1] = k * phi[1]
    out[2] = k * phi[2]
    out[3] = np.cos(0.5 * a)
    return out


@numba.njit(cache=True, inline="always")
def nb_quat_rotvec3(x, y, z, w):
    """Logarithmic map (rad) of a scalar-last quaternion given as scalars, shortest rotation
    (w >= 0 taken), without heap allocation.  Returns ``(rx, ry, rz)``."""
    if w < 0:
        x, y, z, w = -x, -y, -z, -w
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-9:
        k = 2.0 / max(w, 1e-300)
    else:
        k = 2.0 * math.atan2(s, w) / s
    return k * x, k * y, k * z


@numba.njit(cache=True)
def nb_quat_rotvec(q):
    """Logarithmic map (rad), shortest rotation (w >= 0 taken)."""
    out = np.empty(3)
    out[0], out[1], out[2] = nb_quat_rotvec3(q[0], q[1], q[2], q[3])
    return out


@numba.njit(cache=True, inline="always")
def nb_dcm_elems(x, y, z, w):
    """The nine elements of ``R(q)`` row by row, ``(m00, m01, m02, m10, ..., m22)``, of the
    scalar-last quaternion ``(x, y, z, w)`` given as scalars (no heap allocation)."""
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


@numba.njit(cache=True)
def nb_dcm(q):
    """Rotation matrix ``R(q)`` (body -> GCRS for ``q_gcrs_from_body``)."""
    m = np.empty((3, 3))
    (m[0, 0], m[0, 1], m[0, 2], m[1, 0], m[1, 1], m[1, 2],
     m[2, 0], m[2, 1], m[2, 2]) = nb_dcm_elems(q[0], q[1], q[2], q[3])
    return m


@numba.njit(cache=True)
def nb_to_body(q, v):
    """``R(q)^T v``: a GCRS vector in body axes."""
    m = nb_dcm(q)
    out = np.empty(3)
    for i in range(3):
        out[i] = m[0, i] * v[0] + m[1, i] * v[1] + m[2, i] * v[2]
    return out


@numba.njit(cache=True)
def nb_cross(a, b):
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@numba.njit(cache=True)
def nb_quat_normalize(q):
    """``q / |q|``."""
    n = np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return q / n


@numba.njit(cache=True, inline="always")
def nb_quat_times_exp(x, y, z, w, p0, p1, p2):
    """``normalise(q (x) exp(p / 2))`` on scalars: the multiplicative update of a scalar-last
    quaternion ``q = (x, y, z, w)`` by the small rotation vector ``p`` (rad), without heap
    allocation (the filter and integrator hot loops).  Returns ``(x, y, z, w)``."""
    ang = math.sqrt(p0 * p0 + p1 * p1 + p2 * p2)
    if ang < 1e-6:
        kk = 0.5 - ang * ang / 48.0
    else:
        kk = math.sin(0.5 * ang) / ang
    ex, ey, ez, ew = kk * p0, kk * p1, kk * p2, math.cos(0.5 * ang)
    nx = w * ex + ew * x + y * ez - z * ey
    ny = w * ey + ew * y + z * ex - x * ez
    nz = w * ez + ew * z + x * ey - y * ex
    nw = w * ew - x * ex - y * ey - z * ez
    n = math.sqrt(nx * nx + ny * ny + nz * nz + nw * nw)
    return nx / n, ny / n, nz / n, nw / n
