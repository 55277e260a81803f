"""WGS84 geodesy: geodetic <-> ITRS, geocentric coordinates, local north-east-down frames.

All functions are vectorised over points (time-first arrays: positions ``(N, 3)``, matrices
``(N, 3, 3)``), take degrees and kilometres, and are exact or iterated to far below 1 mm.

Conventions
- ITRS position ``r_itrs_km``: Earth-centred, Earth-fixed Cartesian, km.
- Geodetic latitude/longitude/altitude: WGS84 ellipsoid (NIMA TR8350.2), ``alt_km`` above it.
- Geocentric latitude: angle between the equatorial plane and the position vector.
- NED: x = north, y = east, z = down. "Geodetic NED" uses the ellipsoid normal (geodetic
  latitude), "geocentric NED" the radial direction (geocentric latitude).
"""

from __future__ import annotations

import numpy as np

from .errors import OutOfRangeError

#: WGS84 semi-major axis, km (NIMA TR8350.2, table 3.1).
WGS84_A_KM = 6378.137
#: WGS84 flattening (defining constant).
WGS84_F = 1.0 / 298.257223563
#: WGS84 semi-minor axis, km.
WGS84_B_KM = WGS84_A_KM * (1.0 - WGS84_F)
#: First eccentricity squared.
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
#: Second eccentricity squared.
WGS84_EP2 = WGS84_E2 / (1.0 - WGS84_E2)

# Fixed-point iterations of Bowring's formula in itrs_to_geodetic.  Each one gains ~3 orders
# of magnitude in latitude for r > 1000 km; 4 reach double precision from LEO to GEO.
_BOWRING_ITERATIONS = 4


def _check_lat(lat_deg: np.ndarray, name: str = "lat_deg") -> None:
    bad = np.abs(lat_deg) > 90.0
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise OutOfRangeError(
            f"{name}[{i}] = {float(lat_deg[i])!r} deg is outside [-90, 90]; latitudes must be in degrees "
            "north of the equator"
        )


def geodetic_to_itrs(lat_deg, lon_deg, alt_km) -> np.ndarray:
    """WGS84 geodetic coordinates to an ITRS position.

    Parameters: ``lat_deg``, ``lon_deg`` (deg), ``alt_km`` (km above the ellipsoid), shape
    ``(N,)`` or broadcastable.  Returns ``r_itrs_km`` ``(N, 3)``, km.

    Exact closed form: ``N = a / sqrt(1 - e^2 sin^2 phi)``,
    ``x = (N + h) cos phi cos lam``, ``y = (N + h) cos phi sin lam``,
    ``z = (N (1 - e^2) + h) sin phi`` (e.g. Hofmann-Wellenhof et al., GNSS, eq. 2.15).
    """
    lat, lon, alt = np.broadcast_arrays(
        np.atleast_1d(np.asarray(lat_deg, dtype=float)),
        np.atleast_1d(np.asarray(lon_deg, dtype=float)),
        np.atleast_1d(np.asarray(alt_km, dtype=float)),
    )
    _check_lat(lat)
    phi = np.radians(lat)
    lam = np.radians(lon)
    sphi, cphi = np.sin(phi), np.cos(phi)
    n_km = WGS84_A_KM / np.sqrt(1.0 - WGS84_E2 * sphi * sphi)
    out = np.empty(lat.shape + (3,))
    out[..., 0] = (n_km + alt) * cphi * np.cos(lam)
    out[..., 1] = (n_km + alt) * cphi * np.sin(lam)
    out[..., 2] = (n_km * (1.0 - WGS84_E2) + alt) * sphi
    return out


def itrs_to_geodetic(r_itrs_km) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ITRS position to WGS84 geodetic latitude, longitude and altitude.

    ``r_itrs_km`` ``(N, 3)`` km -> ``(lat_deg, lon_deg, alt_km)``, each ``(N,)``; longitude
    in (-180, 180].

    Bowring's (1976) parametric-latitude formula iterated to convergence (< 1 um for any
    point farther than ~100 km from the Earth's centre), then the altitude from
    ``h = p cos phi + z sin phi - a sqrt(1 - e^2 sin^2 phi)``, which has no singularity at
    the poles or the equator.
    """
    r = np.atleast_2d(np.asarray(r_itrs_km, dtype=float))
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    p = np.hypot(x, y)
    a, b = WGS84_A_KM, WGS84_B_KM
    # Parametric (reduced) latitude first guess; exact on the ellipsoid surface for a sphere.
    u = np.arctan2(a * z, b * p)
    for _ in range(_BOWRING_ITERATIONS):
        su, cu = np.sin(u), np.cos(u)
        phi = np.arctan2(z + WGS84_EP2 * b * su**3, p - WGS84_E2 * a * cu**3)
        u = np.arctan2((1.0 - WGS84_F) * np.sin(phi), np.cos(phi))
    sphi, cphi = np.sin(phi), np.cos(phi)
    alt = p * cphi + z * sphi - a * np.sqrt(1.0 - WGS84_E2 * sphi * sphi)
    lon = np.degrees(np.arctan2(y, x))
    return np.degrees(phi), lon, alt


def itrs_to_geocentric(r_itrs_km) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ITRS position to geocentric latitude, longitude (deg) and radius (km), each ``(N,)``."""
    r = np.atleast_2d(np.asarray(r_itrs_km, dtype=float))
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    p = np.hypot(x, y)
    return np.degrees(np.arctan2(z, p)), np.degrees(np.arctan2(y, x)), np.hypot(p, z)


def geodetic_to_geocentric(lat_deg, alt_km) -> tuple[np.ndarray, np.ndarray]:
    """Geodetic latitude (deg) and altitude (km) to geocentric latitude (deg) and radius (km).

    Longitude does not enter (the ellipsoid is axially symmetric).  Shapes ``(N,)``.
    """
    r = geodetic_to_itrs(lat_deg, 0.0, alt_km)
    lat_gc, _, r_km = itrs_to_geocentric(r)
    return lat_gc, r_km


def ned_to_itrs_matrix(lat_deg, lon_deg) -> np.ndarray:
    """Rotation matrices from local NED to ITRS, ``(N, 3, 3)``.

    Columns are the north, east and down unit vectors expressed in ITRS, so
    ``v_itrs = M @ v_ned``.  Pass geodetic latitude for the geodetic NED frame and geocentric
    latitude for the geocentric one.  At a pole the frame is the limit along the meridian
    ``lon_deg`` (north points along -lon meridian direction), defined and continuous.
    """
    lat, lon = np.broadcast_arrays(
        np.atleast_1d(np.asarray(lat_deg, dtype=float)), np.atleast_1d(np.asarray(lon_deg, dtype=float))
    )
    _check_lat(lat)
    phi, lam = np.radians(lat), np.radians(lon)
    sp, cp, sl, cl = np.sin(phi), np.cos(phi), np.sin(lam), np.cos(lam)
    m = np.empty(lat.shape + (3, 3))
    m[..., 0, 0], m[..., 1, 0], m[..., 2, 0] = -sp * cl, -sp * sl, cp  # north
    m[..., 0, 1], m[..., 1, 1], m[..., 2, 1] = -sl, cl, 0.0  # east
    m[..., 0, 2], m[..., 1, 2], m[..., 2, 2] = -cp * cl, -cp * sl, -sp  # down
    return m
