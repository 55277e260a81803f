"""Rotations between TEME, ITRS and GCRS as functions of UTC epochs, vectorised.

Frames (``docs/conventions.md``):

* ``teme``: True Equator, Mean Equinox of date, the output frame of SGP4.
* ``itrs``: International Terrestrial Reference System (Earth-fixed, "ITRF").
* ``gcrs``: Geocentric Celestial Reference System (the inertial frame of the products).

Models
* TEME -> ITRS: Vallado, Crawford, Hujsak & Kelso (2006), "Revisiting Spacetrack Report #3",
  AIAA 2006-6753, sec. "Coordinate frames" / Appendix C: ``r_pef = R3(GMST82(UT1)) r_teme``
  (no equation of the equinoxes), ``r_itrs = W r_pef`` with ``W = erfa.pom00(xp, yp, 0)``;
  ``v_pef = R3(GMST82) v_teme - omega x r_pef`` (omega = 7.292115146706979e-5 rad/s, LOD ignored).
* ITRS -> GCRS: IAU 2006/2000A, CIO based (IERS Conventions 2010 ch. 5, eq. 5.1):
  ``r_gcrs = Q(t)^T R3(-ERA) W(t)^T r_itrs`` with ``Q = erfa.c2ixys(X, Y, s)``, ``ERA =
  erfa.era00(UT1)``, ``W = erfa.pom00(xp, yp, s')``. The CIP coordinates X, Y and the CIO locator
  s (from ``erfa.xys06a`` at TT) are computed on a coarse grid (every 10 minutes of TT) and
  linearly interpolated; the test ``test_cip_grid_interpolation_error`` shows the error is
  < 1 micro-arcsecond (requirement < 1 mas). ERA, s' and the rotations are exact per epoch.
  IERS dX, dY (from the EOP file) are added to X, Y when an EOP is given.
* TEME -> GCRS: the product of the two, which simplifies exactly to
  ``Q^T R3(GMST82 - ERA - s')`` because the polar-motion matrices cancel.

Matrices are ``(N, 3, 3)`` and map column vectors: ``v_to = M @ v_from``. Apply them with
:func:`apply`. ``eop=None`` means UT1 = UTC and no polar motion (see the conventions page for
the error that costs).
"""

from __future__ import annotations

import erfa
import numpy as np

from recon.errors import InputError
from recon.time import (
    NS_PER_DAY,
    NS_PER_S,
    TT_MINUS_TAI_S,
    check_t_ns,
    jd_tt,
    jd_ut1,
    tai_minus_utc_s,
)

__all__ = [
    "OMEGA_EARTH_RAD_S",
    "CIP_GRID_STEP_S",
    "apply",
    "rot_z",
    "polar_motion_matrix",
    "cip_xys",
    "teme_to_itrs_matrix",
    "itrs_to_gcrs_matrix",
    "gcrs_to_itrs_matrix",
    "teme_to_gcrs_matrix",
    "teme_to_itrs",
    "teme_to_gcrs",
    "itrs_to_gcrs",
    "gcrs_to_itrs",
]

#: Earth's nominal rotation rate (rad/s) used for ITRS velocities (Vallado 2006; LOD-free).
OMEGA_EARTH_RAD_S = 7.292115146706979e-5
#: Spacing (s of TT) of the grid on which the CIP X, Y and the CIO locator s are evaluated.
CIP_GRID_STEP_S = 600


def apply(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Batched matrix-vector product ``m @ v``: ``(N,3,3) x (N,3) -> (N,3)``.

    ``m`` may also be a single ``(3,3)`` matrix and ``v`` a single ``(3,)`` vector (broadcast).
    """
    m = np.asarray(m, dtype=float)
    v = np.asarray(v, dtype=float)
    if m.shape[-2:] != (3, 3) or v.shape[-1:] != (3,):
        raise InputError(f"apply needs matrices (...,3,3) and vectors (...,3); got {m.shape} and {v.shape}")
    return np.matmul(m, v[..., None])[..., 0]


def _t(a: np.ndarray) -> np.ndarray:
    return np.swapaxes(a, -1, -2)


def rot_z(angle_rad: np.ndarray) -> np.ndarray:
    """Frame rotation about z (ERFA ``rz``): ``[[c, s, 0], [-s, c, 0], [0, 0, 1]]`` -> (N,3,3)."""
    a = np.asarray(angle_rad, dtype=float)
    c, s = np.cos(a), np.sin(a)
    m = np.zeros(a.shape + (3, 3))
    m[..., 0, 0] = c
    m[..., 0, 1] = s
    m[..., 1, 0] = -s
    m[..., 1, 1] = c
    m[..., 2, 2] = 1.0
    return m


def _check_vec(name: str, v, n: int) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.shape != (n, 3):
        raise InputError(f"{name} must have shape ({n}, 3) to match t_ns; got {a.shape}")
    return a


def polar_motion_matrix(t_ns, eop=None, include_s_prime: bool = True) -> np.ndarray:
    """``W = erfa.pom00(xp, yp, s')`` (TIRS -> ITRS), ``(N,3,3)``; identity-like without EOP.

    ``include_s_prime=False`` gives Vallado's TEME/PEF form (s' = 0).
    """
    t = check_t_ns(t_ns)
    if include_s_prime:
        sp = erfa.sp00(*jd_tt(t))
    else:
        sp = np.zeros(t.shape)
    if eop is None:
        xp = yp = np.zeros(t.shape)
    else:
        xp, yp = eop.polar_motion_rad(t)
    return erfa.pom00(xp, yp, sp)


def cip_xys(t_ns, grid_step_s: float | None = CIP_GRID_STEP_S) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CIP X, Y and CIO locator s (rad), IAU 2006/2000A (``erfa.xys06a`` at TT) -> 3 x (N,).

    With ``grid_step_s`` set, the series is evaluated only on the TT grid points bracketing the
    epochs (multiples of the step) and interpolated linearly; ``None`` evaluates every epoch.
    """
    t = check_t_ns(t_ns)
    dat_ns = np.round((tai_minus_utc_s(t) + TT_MINUS_TAI_S) * NS_PER_S).astype(np.int64)
    tt_ns = t + dat_ns  # TT as ns past 1970-01-01T00:00 TT
    if grid_step_s is None or t.size < 4:
        return erfa.xys06a(*_jd_from_ns(tt_ns))
    step = int(round(grid_step_s * NS_PER_S))
    k = np.floor_divide(tt_ns, step)
    nodes = np.unique(np.concatenate([k, k + 1]))
    if nodes.size >= t.size:  # sparse epochs: direct evaluation is cheaper
        return erfa.xys06a(*_jd_from_ns(tt_ns))
    x_n, y_n, s_n = erfa.xys06a(*_jd_from_ns(nodes * step))
    j = np.searchsorted(nodes, k)
    w = (tt_ns - k * step) / step
    return (x_n[j] + w * (x_n[j + 1] - x_n[j]),
            y_n[j] + w * (y_n[j + 1] - y_n[j]),
            s_n[j] + w * (s_n[j + 1] - s_n[j]))


def _jd_from_ns(ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    day = np.floor_divide(ns, NS_PER_DAY)
    return 2440587.5 + day.astype(float), (ns - day * NS_PER_DAY) / NS_PER_DAY


def _celestial_to_intermediate(t: np.ndarray, eop, grid_step_s) -> np.ndarray:
    x, y, s = cip_xys(t, grid_step_s)
    if eop is not None:
        dx, dy = eop.cip_offsets_rad(t)
        x = x + dx
        y = y + dy
    return erfa.c2ixys(x, y, s)


def teme_to_itrs_matrix(t_ns, eop=None) -> np.ndarray:
    """TEME -> ITRS rotation ``(N,3,3)``: ``W(xp, yp) R3(GMST82(UT1))`` (Vallado et al. 2006)."""
    t = check_t_ns(t_ns)
    gmst = erfa.gmst82(*jd_ut1(t, eop))
    r = rot_z(gmst)
    if eop is None:
        return r
    return np.matmul(polar_motion_matrix(t, eop, include_s_prime=False), r)


def itrs_to_gcrs_matrix(t_ns, eop=None, grid_step_s: float | None = CIP_GRID_STEP_S) -> np.ndarray:
    """ITRS -> GCRS rotation ``(N,3,3)``, IAU 2006/2000A CIO based: ``Q^T R3(-ERA) W^T``.

    Equivalent to ``erfa.c2t06a(tt, ut1, xp, yp).T`` (+ dX, dY from the EOP); X, Y, s
    interpolated on a ``grid_step_s`` TT grid (< 1 micro-arcsecond error; ``None`` = exact).
    """
    t = check_t_ns(t_ns)
    return _t(gcrs_to_itrs_matrix(t, eop, grid_step_s))


def gcrs_to_itrs_matrix(t_ns, eop=None, grid_step_s: float | None = CIP_GRID_STEP_S) -> np.ndarray:
    """GCRS -> ITRS rotation ``(N,3,3)``: ``W R3(ERA) Q`` (IERS Conventions 2010 eq. 5.1)."""
    t = check_t_ns(t_ns)
    q = _celestial_to_intermediate(t, eop, grid_step_s)
    era = erfa.era00(*jd_ut1(t, eop))
    return np.matmul(polar_motion_matrix(t, eop), np.matmul(rot_z(era), q))


def teme_to_gcrs_matrix(t_ns, eop=None, grid_step_s: float | None = CIP_GRID_STEP_S) -> np.ndarray:
    """TEME -> GCRS rotation ``(N,3,3)`` = ``itrs_to_gcrs @ teme_to_itrs``.

    The polar-motion matrices cancel except for s', so this is computed as
    ``Q^T R3(GMST82 - ERA - s')`` (identical to the product to rounding; see the tests).
    """
    t = check_t_ns(t_ns)
    ut1 = jd_ut1(t, eop)
    angle = erfa.gmst82(*ut1) - erfa.era00(*ut1) - erfa.sp00(*jd_tt(t))
    a = _t(_celestial_to_intermediate(t, eop, grid_step_s))
    # a @ rot_z(angle), written out: R3 only mixes the first two columns
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    out = np.empty_like(a)
    out[:, :, 0] = a[:, :, 0] * c - a[:, :, 1] * s
    out[:, :, 1] = a[:, :, 0] * s + a[:, :, 1] * c
    out[:, :, 2] = a[:, :, 2]
    return out


def teme_to_itrs(t_ns, r_teme_km, v_teme_km_s=None, eop=None):
    """TEME state -> ITRS state ``(r_itrs_km (N,3), v_itrs_km_s (N,3) or None)``.

    ``v_itrs = W (R3(GMST82) v_teme - omega x r_pef)`` (Vallado et al. 2006, Appendix C).
    """
    t = check_t_ns(t_ns)
    r = _check_vec("r_teme_km", r_teme_km, t.size)
    gmst = erfa.gmst82(*jd_ut1(t, eop))
    r3 = rot_z(gmst)
    r_pef = apply(r3, r)
    w = None if eop is None else polar_motion_matrix(t, eop, include_s_prime=False)
    r_itrs = r_pef if w is None else apply(w, r_pef)
    if v_teme_km_s is None:
        return r_itrs, None
    v = _check_vec("v_teme_km_s", v_teme_km_s, t.size)
    v_pef = apply(r3, v)
    v_pef[:, 0] += OMEGA_EARTH_RAD_S * r_pef[:, 1]  # - omega z x r = (+w y, -w x, 0)
    v_pef[:, 1] -= OMEGA_EARTH_RAD_S * r_pef[:, 0]
    v_itrs = v_pef if w is None else apply(w, v_pef)
    return r_itrs, v_itrs


def teme_to_gcrs(t_ns, r_teme_km, v_teme_km_s=None, eop=None):
    """TEME state -> GCRS state ``(r_gcrs_km (N,3), v_gcrs_km_s (N,3) or None)``.

    Both frames are quasi-inertial: the velocity is rotated by the same matrix (the neglected
    rate of the matrix, precession in right ascension, is < 1e-11 rad/s -> < 0.1 mm/s).
    """
    t = check_t_ns(t_ns)
    r = _check_vec("r_teme_km", r_teme_km, t.size)
    m = teme_to_gcrs_matrix(t, eop)
    v = None if v_teme_km_s is None else apply(m, _check_vec("v_teme_km_s", v_teme_km_s, t.size))
    return apply(m, r), v


def itrs_to_gcrs(t_ns, r_itrs_km, v_itrs_km_s=None, eop=None):
    """ITRS state -> GCRS state; velocity adds the Earth rotation ``omega x r`` in TIRS."""
    t = check_t_ns(t_ns)
    r = _check_vec("r_itrs_km", r_itrs_km, t.size)
    q = _celestial_to_intermediate(t, eop, CIP_GRID_STEP_S)
    ut1 = jd_ut1(t, eop)
    r3t = _t(np.matmul(rot_z(erfa.era00(*ut1)), q))  # TIRS -> GCRS
    wt = _t(polar_motion_matrix(t, eop))  # ITRS -> TIRS
    r_tirs = apply(wt, r)
    r_gcrs = apply(r3t, r_tirs)
    if v_itrs_km_s is None:
        return r_gcrs, None
    v_tirs = apply(wt, _check_vec("v_itrs_km_s", v_itrs_km_s, t.size))
    v_tirs[:, 0] -= OMEGA_EARTH_RAD_S * r_tirs[:, 1]  # + omega z x r = (-w y, +w x, 0)
    v_tirs[:, 1] += OMEGA_EARTH_RAD_S * r_tirs[:, 0]
    return r_gcrs, apply(r3t, v_tirs)


def gcrs_to_itrs(t_ns, r_gcrs_km, v_gcrs_km_s=None, eop=None):
    """GCRS state -> ITRS state; velocity subtracts the Earth rotation ``omega x r`` in TIRS."""
    t = check_t_ns(t_ns)
    r = _check_vec("r_gcrs_km", r_gcrs_km, t.size)
    q = _celestial_to_intermediate(t, eop, CIP_GRID_STEP_S)
    ut1 = jd_ut1(t, eop)
    r3 = np.matmul(rot_z(erfa.era00(*ut1)), q)  # GCRS -> TIRS
    w = polar_motion_matrix(t, eop)
    r_tirs = apply(r3, r)
    r_itrs = apply(w, r_tirs)
    if v_gcrs_km_s is None:
        return r_itrs, None
    v_tirs = apply(r3, _check_vec("v_gcrs_km_s", v_gcrs_km_s, t.size))
    v_tirs[:, 0] += OMEGA_EARTH_RAD_S * r_tirs[:, 1]
    v_tirs[:, 1] -= OMEGA_EARTH_RAD_S * r_tirs[:, 0]
    return r_itrs, apply(w, v_tirs)
