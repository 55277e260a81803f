"""Orbit from element sets: SGP4 over arrays of UTC epochs, and the GCRS/ITRS ephemeris.

SGP4 is the Vallado et al. (2006, AIAA 2006-6753, "Revisiting Spacetrack Report #3") C++
implementation shipped in the ``sgp4`` package, called vectorised through
``Satrec.sgp4_array``. Its output is position and velocity in TEME (True Equator, Mean Equinox
of date), km and km/s. SGP4's time argument is minutes since the element-set epoch, and the
epoch of a TLE is UTC, so the two-part Julian dates handed to SGP4 are UTC Julian dates of the
samples (``recon.time.jd_utc``) -- no TT or UT1 here; UT1 enters only in the TEME->ITRS
rotation (GMST) in ``recon.frames``.

Each sample is propagated from the element set whose epoch is nearest to it; a sample further
than ``max_age_days`` from that epoch raises one :class:`StaleElementsWarning` for the call.
SGP4 failures (error codes 1-6 of ``sgp4.api.SGP4_ERRORS``: eccentricity out of range, decay,
...) are per-sample flags in ``sgp4_error`` with NaN position and velocity, never exceptions.

This module is numeric: arrays in, frozen dataclasses of arrays out; it reads no files.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .errors import InputError
from .frames import teme_to_gcrs, teme_to_itrs
from .geodesy import itrs_to_geodetic
from .io.tle import NS_PER_DAY, ElementSet
from .time import jd_utc

__all__ = [
    "StaleElementsWarning",
    "OrbitState",
    "Ephemeris",
    "propagate",
    "orbit_gcrs",
    "orbit_number",
    "nearest_set_index",
    "SGP4_ERROR_MEANING",
]

SGP4_ERROR_MEANING = {
    0: "ok",
    1: "mean eccentricity outside [0, 1)",
    2: "mean motion below zero",
    3: "perturbed eccentricity outside [0, 1]",
    4: "semi-latus rectum below zero",
    5: "(unused) satellite underground",
    6: "orbit decayed (mean radius below 1 Earth radius)",
}


class StaleElementsWarning(UserWarning):
    """Some samples are further than ``max_age_days`` from the epoch of their element set."""


@dataclass(frozen=True)
class OrbitState:
    """SGP4 output in TEME for ``N`` samples.

    ``t_ns (N,)`` int64 UTC ns; ``r_teme_km (N,3)``; ``v_teme_km_s (N,3)`` (NaN where
    ``sgp4_error != 0``); ``sgp4_error (N,)`` int8, 0 = ok, else an SGP4 error code;
    ``set_index (N,)`` int64 index into the ``elements`` sequence given; ``age_days (N,)``
    signed ``(t - epoch)`` of the set used, days.
    """

    t_ns: np.ndarray
    r_teme_km: np.ndarray
    v_teme_km_s: np.ndarray
    sgp4_error: np.ndarray
    set_index: np.ndarray
    age_days: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        """``(N,)`` bool: SGP4 succeeded for the sample."""
        return self.sgp4_error == 0


@dataclass(frozen=True)
class Ephemeris:
    """Orbit in GCRS and ITRS for ``N`` samples (NaN where ``sgp4_error != 0``).

    ``r_gcrs_km, v_gcrs_km_s, r_itrs_km, v_itrs_km_s (N,3)`` km, km/s (the ITRS velocity is
    relative to the rotating Earth); ``lat_deg, lon_deg, alt_km (N,)`` geodetic WGS84;
    ``sgp4_error (N,)`` int8; ``set_index (N,)``; ``age_days (N,)``; ``t_ns (N,)``.
    """

    t_ns: np.ndarray
    r_gcrs_km: np.ndarray
    v_gcrs_km_s: np.ndarray
    r_itrs_km: np.ndarray
    v_itrs_km_s: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    alt_km: np.ndarray
    sgp4_error: np.ndarray
    set_index: np.ndarray
    age_days: np.ndarray


def _as_sets(elements: ElementSet | Sequence[ElementSet]) -> list[ElementSet]:
    if isinstance(elements, ElementSet):
        return [elements]
    sets = list(elements)
    if not sets:
        raise InputError("no element sets given: read at least one TLE/OMM set with "
                         "recon.io.tle.read_elements")
    ids = {s.norad_id for s in sets}
    if len(ids) > 1:
        raise InputError(f"element sets of several satellites ({sorted(ids)}) given to one "
                         "propagation; select one satellite's sets first")
    return sets


def _as_t(t_ns) -> np.ndarray:
    t = np.asarray(t_ns)
    if t.dtype.kind not in "iu":
        raise InputError(f"t_ns must be int64 UTC nanoseconds (got dtype {t.dtype}); "
                         "convert with recon.time.to_ns")
    if t.ndim != 1:
        raise InputError(f"t_ns must be 1-D (got shape {t.shape})")
    return t.astype(np.int64, copy=False)


def nearest_set_index(epochs_ns: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
    """Index into ``epochs_ns (M,)`` of the epoch nearest to each ``t_ns (N,)`` -> int64 (N,).

    Ties (a sample exactly half-way) go to the earlier epoch; equal epochs to the first listed.
    """
    epochs = np.asarray(epochs_ns, dtype=np.int64)
    t = np.asarray(t_ns, dtype=np.int64)
    order = np.argsort(epochs, kind="stable")
    se = epochs[order]
    pos = np.searchsorted(se, t, side="left")
    lo = np.clip(pos - 1, 0, se.size - 1)
    hi = np.clip(pos, 0, se.size - 1)
    # compare distances in int64; |difference| < 2^63 for any dates within +-292 years
    take_hi = (se[hi] - t) < (t - se[lo])
    idx_sorted = np.where(take_hi | (pos == 0), hi, lo)
    # among equal epochs the left-most (first in stable order) wins
    first_of_equal = np.searchsorted(se, se[idx_sorted], side="left")
    return order[first_of_equal]


def propagate(elements: ElementSet | Sequence[ElementSet], t_ns, max_age_days: float = 3.0) -> OrbitState:
    """SGP4 position and velocity in TEME at UTC epochs ``t_ns`` -> :class:`OrbitState`.

    Each sample uses the element set whose epoch is nearest (:func:`nearest_set_index`);
    samples are grouped by set and each group goes through sgp4's compiled
    ``Satrec.sgp4_array(jd, fr)`` with the UTC two-part Julian date of the samples (SGP4's
    time is minutes since the UTC epoch of the set). SGP4 error codes become ``sgp4_error``
    with NaN ``r``/``v``; after a decay (code 6) every sample further from the epoch is flagged 6. One :class:`StaleElementsWarning` names how many samples lie more
    than ``max_age_days`` from their set's epoch and the worst age.
    """
    sets = _as_sets(elements)
    t = _as_t(t_ns)
    n = t.size
    r = np.full((n, 3), np.nan)
    v = np.full((n, 3), np.nan)
    err = np.zeros(n, dtype=np.int8)
    epochs = np.array([s.epoch_ns for s in sets], dtype=np.int64)
    if n == 0:
        return OrbitState(t, r, v, err, np.zeros(0, dtype=np.int64), np.zeros(0))
    idx = nearest_set_index(epochs, t)
    age_days = (t - epochs[idx]) / NS_PER_DAY
    jd, fr = jd_utc(t)
    by_set = np.argsort(idx, kind="stable")
    keys, starts = np.unique(idx[by_set], return_index=True)
    for k, sel in zip(keys, np.split(by_set, starts[1:])):
        e, rk, vk = sets[k].satrec.sgp4_array(
            np.ascontiguousarray(jd[sel]), np.ascontiguousarray(fr[sel])
        )
        r[sel] = rk
        v[sel] = vk
        err[sel] = e
        _flag_after_decay(err, t, sel, int(epochs[k]))
    bad = err != 0
    r[bad] = np.nan
    v[bad] = np.nan
    if max_age_days is not None:
        stale = np.abs(age_days) > max_age_days
        if stale.any():
            worst = int(np.argmax(np.abs(age_days)))
            s = sets[idx[worst]]
            warnings.warn(
                f"{int(stale.sum())} of {n} samples are more than {max_age_days:g} days from "
                f"the epoch of their element set (worst {age_days[worst]:+.2f} days, set of "
                f"{s.epoch_iso} from {s.source or 'input'}); SGP4 errors grow by roughly 1-3 km "
                "per day of age: use element sets with epochs closer to the samples",
                StaleElementsWarning,
                stacklevel=2,
            )
    return OrbitState(t, r, v, err, idx.astype(np.int64), age_days)


def _flag_after_decay(err: np.ndarray, t: np.ndarray, sel: np.ndarray, epoch_ns: int) -> None:
    """Once SGP4 reports decay (code 6), flag every sample further from the epoch on that side.

    SGP4 can "recover" after a decay (Vallado case 28872 is ok again 70 min after decaying at
    55 min): those states are meaningless, so they get code 6 too. A decay between two samples
    that both look fine cannot be seen here.
    """
    for side in (t[sel] >= epoch_ns, t[sel] < epoch_ns):
        s = sel[side]
        if s.size == 0:
            continue
        dist = np.abs(t[s] - epoch_ns)
        order = s[np.argsort(dist, kind="stable")]
        hit = np.flatnonzero(err[order] == 6)
        if hit.size:
            later = order[hit[0]:]
            err[later[err[later] == 0]] = 6


def orbit_gcrs(elements: ElementSet | Sequence[ElementSet], t_ns, eop=None,
               max_age_days: float = 3.0) -> Ephemeris:
    """Orbit in GCRS and ITRS, with geodetic WGS84 coordinates -> :class:`Ephemeris`.

    SGP4 (:func:`propagate`) gives TEME; ``recon.frames.teme_to_gcrs`` (TEME -> GCRS through
    ITRS: GMST82, polar motion, IAU 2006/2000A CIO-based) and ``recon.frames.teme_to_itrs``
    (velocity includes the Earth-rotation term) rotate it; ``recon.geodesy.itrs_to_geodetic``
    gives latitude, longitude and height on WGS84. ``eop=None`` means UT1 = UTC, no polar
    motion. Rows with ``sgp4_error != 0`` are NaN throughout.
    """
    st = propagate(elements, t_ns, max_age_days=max_age_days)
    r_gcrs, v_gcrs = teme_to_gcrs(st.t_ns, st.r_teme_km, st.v_teme_km_s, eop=eop)
    r_itrs, v_itrs = teme_to_itrs(st.t_ns, st.r_teme_km, st.v_teme_km_s, eop=eop)
    lat, lon, alt = itrs_to_geodetic(r_itrs)
    return Ephemeris(
        t_ns=st.t_ns, r_gcrs_km=np.asarray(r_gcrs), v_gcrs_km_s=np.asarray(v_gcrs),
        r_itrs_km=np.asarray(r_itrs), v_itrs_km_s=np.asarray(v_itrs),
        lat_deg=np.asarray(lat), lon_deg=np.asarray(lon), alt_km=np.asarray(alt),
        sgp4_error=st.sgp4_error, set_index=st.set_index, age_days=st.age_days,
    )


# --------------------------------------------------------------------------------------------
# orbit numbers
# --------------------------------------------------------------------------------------------

_MAX_GRID = 5_000_000


def _argument_of_latitude_rad(r: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Osculating argument of latitude ``u`` (N,) in [-pi, pi] from TEME ``r, v`` (N,3).

    ``u`` is the angle in the orbit plane from the ascending node (node vector z x h) to r; it
    increases monotonically with time along the orbit and ``u = 0`` exactly where ``z = 0``
    with ``vz > 0`` (since ``z = |r| sin i sin u``).
    """
    h = np.cross(r, v)
    node = np.stack([-h[:, 1], h[:, 0], np.zeros(len(h))], axis=1)  # z_hat x h
    node /= np.linalg.norm(node, axis=1, keepdims=True)
    h_hat = h / np.linalg.norm(h, axis=1, keepdims=True)
    in_plane_90 = np.cross(h_hat, node)
    return np.arctan2(np.einsum("ij,ij->i", r, in_plane_90), np.einsum("ij,ij->i", r, node))


def orbit_number(elements_set: ElementSet, t_ns) -> np.ndarray:
    """Revolution (orbit) number at each UTC epoch ``t_ns (N,)`` -> int64 (N,).

    Definition (NORAD convention, as in the TLE's "revolution number at epoch"): a revolution
    starts at an ascending-node crossing (TEME z going from negative to positive), so

        orbit_number(t) = rev_number(epoch) + (ascending-node crossings in (epoch, t])

    and, for ``t`` before the epoch, minus the crossings in ``(t, epoch]``. Crossings are counted
    from the unwrapped osculating argument of latitude ``u`` of the SGP4 orbit of this one set:
    ``orbit_number = rev_number + floor(U(t) / 2 pi)`` with ``U(epoch) = u(epoch)`` in
    ``[0, 2 pi)``, sampled on a grid fine enough that ``u`` advances by less than 90 degrees
    per step even at perigee. The TLE field has 5 digits, so ``rev_number`` (and this number)
    follows the published count, which wraps at 100000. ``-1`` where SGP4 fails anywhere
    between the epoch and ``t`` (the count is then unknown).
    """
    t = _as_t(t_ns)
    out = np.full(t.size, -1, dtype=np.int64)
    if t.size == 0:
        return out
    s = elements_set
    ep = int(s.epoch_ns)
    period_ns = 86400e9 / s.mean_motion_rev_per_day
    e = min(max(s.eccentricity, 0.0), 0.999)
    # peak angular rate at perigee is n (1+e)^2 / (1-e^2)^1.5; keep du < pi/2 per step
    step_ns = max(1e9, min(period_ns / 64.0, period_ns * (1 - e * e) ** 1.5 / (4.0 * (1 + e) ** 2)))
    lo, hi = min(int(t.min()), ep), max(int(t.max()), ep)
    n_grid = int(math.ceil((hi - lo) / step_ns)) + 1
    if n_grid > _MAX_GRID:
        raise InputError(
            f"orbit_number over {(hi - lo) / NS_PER_DAY:.0f} days from the element-set epoch "
            f"needs {n_grid} SGP4 samples; use element sets with epochs near the samples"
        )
    grid = lo + np.round(np.arange(n_grid) * step_ns).astype(np.int64)
    grid[-1] = hi
    all_t = np.unique(np.concatenate([grid, t, [ep]]))
    jd, fr = jd_utc(all_t)
    err, r, v = s.satrec.sgp4_array(jd, fr)
    u = np.full(all_t.size, np.nan)
    ok = err == 0
    if ok.any():
        u[ok] = _argument_of_latitude_rad(r[ok], v[ok])
    k0 = int(np.searchsorted(all_t, ep))
    if not ok[k0]:
        return out
    U = np.full(all_t.size, np.nan)
    u0 = u[k0] % (2 * np.pi)
    # forward from the epoch, stopping at the first failure
    fwd = u[k0:]
    nbad = np.flatnonzero(~np.isfinite(fwd))
    m = fwd.size if nbad.size == 0 else nbad[0]
    U[k0: k0 + m] = u0 + (np.unwrap(fwd[:m]) - fwd[0])
    # backward from the epoch
    bwd = u[k0::-1]
    nbad = np.flatnonzero(~np.isfinite(bwd))
    m = bwd.size if nbad.size == 0 else nbad[0]
    U[k0 - m + 1: k0 + 1] = (u0 + (np.unwrap(bwd[:m]) - bwd[0]))[::-1]
    Ut = U[np.searchsorted(all_t, t)]
    good = np.isfinite(Ut)
    out[good] = s.rev_number + np.floor(Ut[good] / (2 * np.pi)).astype(np.int64)
    return out
