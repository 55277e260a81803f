"""Quaternion and rotation-matrix algebra: the one place recon's conventions live.

Conventions (see ``docs/conventions.md``):

* Quaternions are **scalar-last** ``[x, y, z, w]``, exactly as ``scipy.spatial.transform.Rotation``.
* ``quat_to_dcm(q) @ v`` equals ``Rotation.from_quat(q).apply(v)``; a product attitude quaternion
  maps body vectors into GCRS: ``v_gcrs = quat_rotate(q_gcrs_from_body, v_body)``.
* ``quat_multiply(p, q)`` is the composition "first ``q``, then ``p``":
  ``quat_rotate(quat_multiply(p, q), v) == quat_rotate(p, quat_rotate(q, v))``
  (scipy: ``Rotation(p) * Rotation(q)``).
* A rotation vector ``phi`` (rad) is axis * angle; ``rotvec_to_quat`` is the exponential map.

All functions are vectorised over leading axes: quaternions ``(..., 4)``, vectors ``(..., 3)``,
matrices ``(..., 3, 3)``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "skew",
    "quat_normalize",
    "quat_conj",
    "quat_multiply",
    "quat_rotate",
    "quat_to_dcm",
    "dcm_to_quat",
    "rotvec_to_quat",
    "quat_to_rotvec",
    "quat_positive",
    "quat_angle_rad",
    "quat_slerp",
    "orthonormalize",
]


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix ``[v x]`` with ``skew(a) @ b == cross(a, b)``; ``(..., 3) -> (..., 3, 3)``."""
    v = np.asarray(v, dtype=float)
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(
        [np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2
    )


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) ``(..., 4)``; raises ``ValueError`` on a zero quaternion."""
    q = np.asarray(q, dtype=float)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n == 0) or not np.all(np.isfinite(n)):
        raise ValueError("cannot normalise a zero or non-finite quaternion; check the input values")
    return q / n


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion) ``(..., 4)``."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def quat_multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p ⊗ q`` in scalar-last order; rotation "first q, then p"."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    pv, pw = p[..., :3], p[..., 3:]
    qv, qw = q[..., :3], q[..., 3:]
    v = pw * qv + qw * pv + np.cross(pv, qv)
    w = pw * qw - np.sum(pv * qv, axis=-1, keepdims=True)
    return np.concatenate([v, w], axis=-1)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors: ``R(q) @ v`` for ``q (..., 4)``, ``v (..., 3)`` (scipy ``apply``)."""
    q = np.asarray(q, dtype=float)
    v = np.asarray(v, dtype=float)
    qv, qw = q[..., :3], q[..., 3:]
    t = 2.0 * np.cross(qv, v)
    return v + qw * t + np.cross(qv, t)


def quat_to_dcm(q: np.ndarray) -> np.ndarray:
    """Rotation matrix ``(..., 3, 3)`` of unit quaternion(s) ``(..., 4)`` (scipy ``as_matrix``)."""
    q = np.asarray(q, dtype=float)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return np.stack(
        [
            np.stack([1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)], -1),
            np.stack([2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)], -1),
            np.stack([2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)], -1),
        ],
        -2,
    )


def dcm_to_quat(m: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(..., 4)`` of rotation matrix ``(..., 3, 3)``, with ``w >= 0``.

    Shepperd's method (J. Guidance Control 1(3), 1978): choose the largest of
    ``w, x, y, z`` to divide by, so the conversion is well conditioned for every rotation
    (unlike the textbook form that divides by ``w`` and fails near 180 degrees).
    """
    m = np.asarray(m, dtype=float)
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    diag = np.stack([m[..., 0, 0], m[..., 1, 1], m[..., 2, 2], tr], -1)
    k = np.argmax(diag, axis=-1)
    q = np.empty(m.shape[:-2] + (4,))
    # case k == 3 (trace largest): w dominant
    c = k == 3
    if np.any(c):
        mm = m[c]
        w4 = 2.0 * np.sqrt(1.0 + mm[:, 0, 0] + mm[:, 1, 1] + mm[:, 2, 2])
        q[c] = np.stack(
            [(mm[:, 2, 1] - mm[:, 1, 2]) / w4, (mm[:, 0, 2] - mm[:, 2, 0]) / w4,
             (mm[:, 1, 0] - mm[:, 0, 1]) / w4, 0.25 * w4], -1)
    for i in range(3):
        c = k == i
        if not np.any(c):
            continue
        j, l = (i + 1) % 3, (i + 2) % 3
        mm = m[c]
        s = 2.0 * np.sqrt(1.0 + mm[:, i, i] - mm[:, j, j] - mm[:, l, l])
        out = np.empty((mm.shape[0], 4))
        out[:, i] = 0.25 * s
        out[:, j] = (mm[:, j, i] + mm[:, i, j]) / s
        out[:, l] = (mm[:, l, i] + mm[:, i, l]) / s
        out[:, 3] = (mm[:, l, j] - mm[:, j, l]) / s
        q[c] = out
    return quat_positive(quat_normalize(q))


def rotvec_to_quat(phi: np.ndarray) -> np.ndarray:
    """Exponential map: rotation vector ``phi`` (rad, ``(..., 3)``) to unit quaternion ``(..., 4)``.

    Uses the series of ``sin(|phi|/2)/|phi|`` below 1e-6 rad so it is exact at zero.
    """
    phi = np.asarray(phi, dtype=float)
    a = np.linalg.norm(phi, axis=-1, keepdims=True)
    small = a < 1e-6
    safe = np.where(small, 1.0, a)
    k = np.where(small, 0.5 - a * a / 48.0, np.sin(0.5 * safe) / safe)
    return np.concatenate([k * phi, np.cos(0.5 * a)], axis=-1)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Logarithmic map: unit quaternion ``(..., 4)`` to rotation vector (rad), angle in [0, pi]."""
    q = quat_positive(np.asarray(q, dtype=float))
    v = q[..., :3]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    ang = 2.0 * np.arctan2(s, q[..., 3:])
    small = s < 1e-9
    k = np.where(small, 2.0 / np.maximum(q[..., 3:], 1e-300), ang / np.where(small, 1.0, s))
    return k * v


def quat_positive(q: np.ndarray) -> np.ndarray:
    """The same rotation with ``w >= 0`` (the sign convention of recon's products)."""
    q = np.asarray(q, dtype=float)
    return np.where(q[..., 3:] < 0, -q, q)


def quat_angle_rad(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Angle (rad) of the rotation between attitudes ``p`` and ``q``, in [0, pi]."""
    dq = quat_multiply(quat_conj(p), q)
    # atan2 form: arccos of the dot product loses half the digits near zero angle
    return 2.0 * np.arctan2(np.linalg.norm(dq[..., :3], axis=-1), np.abs(dq[..., 3]))


def quat_slerp(p: np.ndarray, q: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Spherical interpolation from ``p`` (f=0) to ``q`` (f=1) along the shorter arc."""
    p = np.asarray(p, float)
    q = np.asarray(q, float)
    f = np.asarray(f, float)[..., None]
    d = np.sum(p * q, axis=-1, keepdims=True)
    q = np.where(d < 0, -q, q)
    dq = quat_multiply(q, quat_conj(p))
    return quat_normalize(quat_multiply(rotvec_to_quat(f * quat_to_rotvec(dq)), p))


def orthonormalize(m: np.ndarray) -> np.ndarray:
    """Nearest proper rotation matrix (SVD) to ``m`` ``(..., 3, 3)``."""
    u, _, vt = np.linalg.svd(np.asarray(m, float))
    d = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt
