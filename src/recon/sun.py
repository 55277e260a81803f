"""Sun position in GCRS and the Earth's shadow (conical model, umbra/penumbra, transitions).

Sun
    ``erfa.epv00`` (Earth heliocentric and barycentric position/velocity, BCRS axes, accuracy
    of the order of 5 km in the Earth's heliocentric position, i.e. ~0.01 arcsec in direction)
    evaluated at TT (TDB - TT < 1.7 ms is ignored), corrected for light time (the Sun's
    barycentric motion during ~499 s, ~6 km) and annual aberration (``erfa.ab``, ~20.5 arcsec),
    so ``sun_gcrs_unit`` is the apparent direction a geocentric sensor sees. GCRS and BCRS axes
    are aligned. The test compares with Meeus' worked example 25.b (VSOP87) and, over 1972-2050,
    with the Astronomical Almanac low-precision formula (stated 0.01 deg).

Shadow
    Conical model with the Earth a sphere (Montenbruck & Gill, *Satellite Orbits*, 2000,
    sec. 3.4.2, eqs. 3.85-3.94): from the satellite, the Sun's disc (apparent radius ``a``) and
    the Earth's disc (``b``) whose centres are ``c`` apart. ``c >= a + b``: lit;
    ``c <= b - a``: umbra; otherwise the lit fraction is ``1 - A / (pi a^2)`` with ``A`` the
    area of the overlapping discs. The Moon is ignored, no atmosphere margin unless asked.
"""

from __future__ import annotations

from dataclasses import dataclass

import erfa
import numpy as np

from recon.errors import InputError
from recon.time import check_t_ns, jd_tt

__all__ = [
    "AU_KM",
    "SUN_RADIUS_KM",
    "SUN_GRID_STEP_S",
    "EARTH_RADIUS_KM",
    "sun_gcrs_km",
    "sun_gcrs_unit",
    "ShadowState",
    "shadow",
    "Transition",
    "eclipse_transitions",
    "eclipse_intervals",
]

AU_KM = erfa.DAU / 1000.0  # IAU 2012 astronomical unit, km
SUN_RADIUS_KM = 695_700.0  # IAU 2015 Resolution B3 nominal solar radius
EARTH_RADIUS_KM = 6378.137  # WGS84 equatorial radius
_C_AU_PER_DAY = erfa.DC  # speed of light, au/day


#: Spacing (s of TT) of the grid on which ``erfa.epv00`` is evaluated and interpolated.
SUN_GRID_STEP_S = 600


def _sun_exact_km(tt1: np.ndarray, tt2: np.ndarray, apparent: bool) -> np.ndarray:
    pvh, pvb = erfa.epv00(tt1, tt2)
    p_geo_au = -pvh["p"]  # Earth -> Sun, au
    if not apparent:
        return p_geo_au * AU_KM
    dist_au = np.linalg.norm(p_geo_au, axis=-1)
    v_sun_bary = pvb["v"] - pvh["v"]  # au/day
    p_lt = p_geo_au - (dist_au / _C_AU_PER_DAY)[:, None] * v_sun_bary  # Sun at t - tau
    d_lt = np.linalg.norm(p_lt, axis=-1)
    v_earth_c = pvb["v"] / _C_AU_PER_DAY
    bm1 = np.sqrt(1.0 - np.sum(v_earth_c**2, axis=-1))
    u_app = erfa.ab(p_lt / d_lt[:, None], v_earth_c, d_lt, bm1)
    return u_app * (d_lt * AU_KM)[:, None]


def sun_gcrs_km(t_ns, apparent: bool = True, grid_step_s: float | None = SUN_GRID_STEP_S) -> np.ndarray:
    """Geocentric Sun position in GCRS, km, ``(N, 3)``.

    ``apparent=True`` (default): light-time corrected and aberrated direction, scaled to the
    geometric distance (what a Sun sensor near the Earth points at). ``apparent=False``: the
    geometric position at the same instant (``-`` Earth's heliocentric position).
    ``epv00`` costs ~30 us a call, so it is evaluated on the TT grid points (multiples of
    ``grid_step_s``) that bracket the epochs and interpolated linearly: error < 0.001 arcsec and
    < 0.5 km (tested); ``grid_step_s=None`` evaluates every epoch.
    """
    t = check_t_ns(t_ns)
    tt1, tt2 = jd_tt(t)
    if grid_step_s is None or t.size < 4:
        return _sun_exact_km(tt1, tt2, apparent)
    step_ns = int(round(grid_step_s * 1e9))
    day_ns = 86_400 * 10**9
    # TT as ns since 1970-01-01 TT (jd1 is a whole UTC day, jd2 the TT fraction)
    tt_ns = np.round((tt1 - 2440587.5)).astype(np.int64) * day_ns + np.round(tt2 * day_ns).astype(np.int64)
    k = np.floor_divide(tt_ns, step_ns)
    nodes = np.unique(np.concatenate([k, k + 1]))
    if nodes.size >= t.size:
        return _sun_exact_km(tt1, tt2, apparent)
    node_ns = nodes * step_ns
    nday = np.floor_divide(node_ns, day_ns)
    p = _sun_exact_km(2440587.5 + nday.astype(float), (node_ns - nday * day_ns) / day_ns, apparent)
    j = np.searchsorted(nodes, k)
    w = ((tt_ns - k * step_ns) / step_ns)[:, None]
    return p[j] + w * (p[j + 1] - p[j])


def sun_gcrs_unit(t_ns, apparent: bool = True, grid_step_s: float | None = SUN_GRID_STEP_S) -> np.ndarray:
    """Unit vector Earth -> Sun in GCRS ``(N, 3)`` (see :func:`sun_gcrs_km`)."""
    s = sun_gcrs_km(t_ns, apparent, grid_step_s)
    return s / np.linalg.norm(s, axis=-1, keepdims=True)


@dataclass(frozen=True, eq=False)
class ShadowState:
    """Shadow of the Earth at each sample.

    ``fraction_lit (N,)`` in [0, 1] (fraction of the solar disc visible), ``umbra (N,)`` and
    ``penumbra (N,)`` bool, ``margin_rad (N,)`` = ``c - (a + b)`` (positive in sunlight, zero at
    penumbra entry: the smooth shadow function used to time transitions), ``umbra_margin_rad``
    = ``c - (b - a)`` (zero at umbra entry).
    """

    fraction_lit: np.ndarray
    umbra: np.ndarray
    penumbra: np.ndarray
    margin_rad: np.ndarray
    umbra_margin_rad: np.ndarray

    @property
    def eclipse(self) -> np.ndarray:
        """``fraction_lit < 1`` (umbra or penumbra)."""
        return self.fraction_lit < 1.0


def shadow(r_gcrs_km, sun_gcrs_km, earth_radius_km: float = EARTH_RADIUS_KM,
           atmosphere_km: float = 0.0) -> ShadowState:
    """Conical Earth shadow for satellite positions ``r_gcrs_km (N,3)`` and Sun ``(N,3)`` km.

    Montenbruck & Gill (2000) eqs. 3.85-3.94; ``atmosphere_km`` enlarges the Earth's radius.
    """
    r = np.asarray(r_gcrs_km, dtype=float)
    s = np.asarray(sun_gcrs_km, dtype=float)
    if r.ndim != 2 or r.shape[1] != 3 or s.shape != r.shape:
        raise InputError(f"shadow needs r_gcrs_km and sun_gcrs_km of equal shape (N, 3); got {r.shape}, {s.shape}")
    d_sun = s - r
    rn = np.linalg.norm(r, axis=1)
    dn = np.linalg.norm(d_sun, axis=1)
    re = earth_radius_km + atmosphere_km
    if np.any(rn <= re):
        bad = int(np.argmax(rn <= re))
        raise InputError(
            f"satellite position {bad} is inside the Earth (|r| = {rn[bad]:.1f} km <= {re:.1f} km); "
            "positions must be geocentric GCRS in km"
        )
    a = np.arcsin(SUN_RADIUS_KM / dn)
    b = np.arcsin(re / rn)
    cosc = np.clip(-np.sum(r * d_sun, axis=1) / (rn * dn), -1.0, 1.0)
    c = np.arccos(cosc)
    frac = np.ones_like(c)
    umbra = c <= b - a
    partial = (c < a + b) & ~umbra
    frac[umbra] = 0.0
    annular = partial & (c <= a - b)  # Earth disc inside Sun disc (not reachable near Earth)
    frac[annular] = 1.0 - (b[annular] / a[annular]) ** 2
    ov = partial & ~annular
    if ov.any():
        aa, bb, cc = a[ov], b[ov], c[ov]
        x = (cc**2 + aa**2 - bb**2) / (2.0 * cc)
        y = np.sqrt(np.maximum(aa**2 - x**2, 0.0))
        area = (aa**2 * np.arccos(np.clip(x / aa, -1, 1))
                + bb**2 * np.arccos(np.clip((cc - x) / bb, -1, 1)) - cc * y)
        frac[ov] = np.clip(1.0 - area / (np.pi * aa**2), 0.0, 1.0)
    return ShadowState(frac, umbra, partial, c - (a + b), c - (b - a))


@dataclass(frozen=True)
class Transition:
    """An eclipse entry or exit: ``t_ns`` (UTC ns, interpolated), ``kind`` ("entry"/"exit"),
    ``index`` (first sample after the transition)."""

    t_ns: int
    kind: str
    index: int


def _as_function(eclipse, shadow_function):
    if isinstance(eclipse, ShadowState):
        return eclipse.eclipse, eclipse.margin_rad
    e = np.asarray(eclipse)
    if e.dtype == bool:
        return e, (None if shadow_function is None else np.asarray(shadow_function, float))
    f = e.astype(float)  # a float shadow function: negative inside the shadow
    return f < 0, f


def eclipse_transitions(t_ns, eclipse, shadow_function=None) -> list[Transition]:
    """Entries into and exits from eclipse, in time order.

    ``eclipse`` is a bool array (True in shadow), a :class:`ShadowState`, or a float shadow
    function (negative in shadow). The crossing time is the linear-interpolated zero of the
    shadow function (``ShadowState.margin_rad`` or ``shadow_function``) between the two
    bracketing samples; with a plain bool array and no function, the midpoint.
    """
    t = check_t_ns(t_ns)
    e, f = _as_function(eclipse, shadow_function)
    if e.shape != t.shape or (f is not None and f.shape != t.shape):
        raise InputError(f"eclipse flags/shadow function must have shape {t.shape} like t_ns")
    if t.size < 2:
        return []
    change = np.flatnonzero(e[1:] != e[:-1])  # between sample i and i+1
    out = []
    for i in change:
        t0, t1 = int(t[i]), int(t[i + 1])
        if f is not None and np.isfinite(f[i]) and np.isfinite(f[i + 1]) and f[i] != f[i + 1]:
            w = np.clip(f[i] / (f[i] - f[i + 1]), 0.0, 1.0)
        else:
            w = 0.5
        out.append(Transition(t0 + int(round(w * (t1 - t0))), "entry" if e[i + 1] else "exit", int(i + 1)))
    return out


def eclipse_intervals(t_ns, eclipse, shadow_function=None) -> list[tuple[int, int]]:
    """``[(entry_ns, exit_ns), ...]`` of each eclipse; one already under way at the first
    sample starts at ``t_ns[0]``, one still under way at the last sample ends at ``t_ns[-1]``."""
    t = check_t_ns(t_ns)
    e, _ = _as_function(eclipse, shadow_function)
    trans = eclipse_transitions(t, eclipse, shadow_function)
    out = []
    start = int(t[0]) if (t.size and e[0]) else None
    for tr in trans:
        if tr.kind == "entry":
            start = tr.t_ns
        elif start is not None:
            out.append((start, tr.t_ns))
            start = None
    if start is not None:
        out.append((start, int(t[-1])))
    return out
