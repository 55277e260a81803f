"""Analytic synthetic passes for benchmarks and tests (no environment model, no sensor model).

:func:`dipole_spinner_pass` is a torque-free major-axis spinner at a constant rate in a centred
axial dipole field along a circular 7000 km, 63 deg orbit, the body field plus white noise.
"""

from __future__ import annotations

import math

import numpy as np

from ..rotations import quat_conj, quat_multiply, quat_rotate, rotvec_to_quat

T0_NS = 765_000_000_000_000_000  # 1994-03-29, an arbitrary epoch


def dipole_spinner_pass(n_steps: int, rate_hz: float, spin_rad_s: float, noise_nT: float = 1.5, seed: int = 0,
                        t0_ns: int = T0_NS):
    """``n_steps`` samples at ``rate_hz`` of a spin at ``spin_rad_s`` about body z (seeded noise).

    Returns ``t_ns (N,)`` int64 UTC ns, ``z_body_nT (N,3)`` measured field (body),
    ``b_gcrs_nT (N,3)`` model field, ``r_gcrs_km (N,3)``, ``q_true (N,4)`` q_gcrs_from_body
    (scalar-last), ``w_body_rad_s (3,)``.  Dipole ``B = B0 (R_E/R)^3 (3 (u.m) u - m)``,
    ``B0 = 30000 nT``, ``m = -z`` (Wertz 1978 H)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_steps) / rate_hz
    R, mu, inc = 7000.0, 398600.4418, math.radians(63.0)
    ang = math.sqrt(mu / R**3) * t
    r = R * np.stack([np.cos(ang), np.sin(ang) * np.cos(inc), np.sin(ang) * np.sin(inc)], 1)
    u = r / R
    m = np.array([0.0, 0.0, -1.0])
    b = 30000.0 * (6371.2 / R) ** 3 * (3 * (u @ m)[:, None] * u - m)
    w = np.array([0.0, 0.0, spin_rad_s])
    q = quat_multiply(rotvec_to_quat(np.array([0.3, -0.5, 0.2])), rotvec_to_quat(w[None, :] * t[:, None]))
    z = quat_rotate(quat_conj(q), b) + noise_nT * rng.standard_normal((n_steps, 3))
    t_ns = np.round(t * 1e9).astype(np.int64) + int(t0_ns)
    return t_ns, z, b, r, q, w
