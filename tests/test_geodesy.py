"""Tests of recon.geodesy (WGS84).

Independent reference: ERFA (pyerfa) ``gd2gc`` / ``gc2gd`` with ellipsoid 1 = WGS84 (the IAU
SOFA implementation; gc2gd uses Fukushima's 2006 method), in metres.  Plus exact closed-form
facts: the poles are at z = +-b, the equator at r = a.
"""

from __future__ import annotations

import erfa
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from recon import geodesy as G
from recon.errors import OutOfRangeError

MM_KM = 1e-6  # 1 mm in km
UM_KM = 1e-9  # 1 micrometre in km
KM_PER_DEG = 111.32  # arc length of 1 deg of latitude at the surface (upper bound), km
RNG = np.random.default_rng(12345)


def _random_points(n: int, alt_lo: float = -1.0, alt_hi: float = 2000.0):
    lat = np.degrees(np.arcsin(RNG.uniform(-1.0, 1.0, n)))
    lat[:6] = [90.0, -90.0, 0.0, 89.9999999, -89.9999999, 1e-12]
    lon = RNG.uniform(-180.0, 180.0, n)
    alt = RNG.uniform(alt_lo, alt_hi, n)
    return lat, lon, alt


def test_wgs84_constants_match_erfa():
    a_m, f = erfa.eform(1)  # WGS84
    assert G.WGS84_A_KM * 1e3 == a_m
    assert G.WGS84_F == pytest.approx(f, rel=1e-15)
    assert G.WGS84_B_KM == pytest.approx(6356.752314245, abs=1e-9)  # NIMA TR8350.2 table 3.3


def test_geodetic_to_itrs_matches_erfa():
    lat, lon, alt = _random_points(2000)
    r = G.geodetic_to_itrs(lat, lon, alt)
    ref_m = erfa.gd2gc(1, np.radians(lon), np.radians(lat), alt * 1e3)
    assert np.abs(r - ref_m / 1e3).max() < UM_KM


def test_itrs_to_geodetic_matches_erfa_below_1mm():
    lat, lon, alt = _random_points(3000, alt_lo=-10.0, alt_hi=36000.0)
    r_km = G.geodetic_to_itrs(lat, lon, alt)
    elong, phi, h_m = erfa.gc2gd(1, r_km * 1e3)
    la, lo, al = G.itrs_to_geodetic(r_km)
    assert np.abs(la - np.degrees(phi)).max() * KM_PER_DEG < MM_KM
    assert np.abs(al - h_m / 1e3).max() < MM_KM
    dlon = (lo - np.degrees(elong) + 180.0) % 360.0 - 180.0
    assert np.abs(dlon).max() * KM_PER_DEG < MM_KM


def test_poles_and_equator_exact():
    b, a = G.WGS84_B_KM, G.WGS84_A_KM
    r = np.array([[0.0, 0.0, b + 500.0], [0.0, 0.0, -(b + 7.0)], [a + 400.0, 0.0, 0.0], [0.0, -(a + 1), 0.0]])
    lat, lon, alt = G.itrs_to_geodetic(r)
    assert np.all(np.isfinite(lat)) and np.all(np.isfinite(alt))
    np.testing.assert_allclose(lat, [90.0, -90.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(alt, [500.0, 7.0, 400.0, 1.0], atol=MM_KM)
    assert lon[3] == pytest.approx(-90.0)
    lat_gc, r_km = G.geodetic_to_geocentric(np.array([90.0, 0.0, -90.0]), np.array([0.0, 0.0, 0.0]))
    np.testing.assert_allclose(lat_gc, [90.0, 0.0, -90.0], atol=1e-12)
    np.testing.assert_allclose(r_km, [b, a, b], atol=UM_KM)


def test_geodetic_to_geocentric_known_value():
    # Geocentric latitude on the ellipsoid: tan(psi) = (1 - e^2) tan(phi) (exact for h = 0).
    phi = np.array([10.0, 45.0, 60.0, -33.0])
    psi, _ = G.geodetic_to_geocentric(phi, np.zeros(4))
    expected = np.degrees(np.arctan((1.0 - G.WGS84_E2) * np.tan(np.radians(phi))))
    np.testing.assert_allclose(psi, expected, atol=1e-12)
    assert psi[1] == pytest.approx(44.80757678, abs=1e-7)  # classic textbook value for 45 deg


def test_itrs_to_geocentric():
    r = np.array([[1.0, 1.0, np.sqrt(2.0)], [0.0, 0.0, -5.0]])
    lat, lon, rr = G.itrs_to_geocentric(r)
    np.testing.assert_allclose(lat, [45.0, -90.0], atol=1e-12)
    np.testing.assert_allclose(lon[0], 45.0, atol=1e-12)
    np.testing.assert_allclose(rr, [2.0, 5.0], atol=1e-15)


@settings(max_examples=300, deadline=None)
@given(
    lat=st.floats(-90.0, 90.0),
    lon=st.floats(-180.0, 180.0),
    alt=st.floats(-5.0, 40000.0),
)
def test_round_trip_below_1mm(lat, lon, alt):
    r = G.geodetic_to_itrs(lat, lon, alt)
    la, lo, al = G.itrs_to_geodetic(r)
    r2 = G.geodetic_to_itrs(la, lo, al)
    assert np.linalg.norm(r2 - r) < MM_KM
    assert abs(al[0] - alt) < MM_KM


def test_ned_matrix_is_rotation_with_down_along_normal():
    lat, lon, alt = _random_points(500, 0.0, 1000.0)
    m = G.ned_to_itrs_matrix(lat, lon)
    mtm = np.einsum("nji,njk->nik", m, m)
    np.testing.assert_allclose(mtm, np.broadcast_to(np.eye(3), m.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-14)
    # Down = -(direction of increasing height); north = direction of increasing latitude.
    dh = 1e-3
    up = G.geodetic_to_itrs(lat, lon, alt + dh) - G.geodetic_to_itrs(lat, lon, alt)
    np.testing.assert_allclose(-up / dh, m[:, :, 2], atol=1e-8)
    inner = np.abs(lat) < 89.0
    dl = 1e-6
    la, lo, al = lat[inner], lon[inner], alt[inner]
    north = G.geodetic_to_itrs(la + dl, lo, al) - G.geodetic_to_itrs(la - dl, lo, al)
    north /= np.linalg.norm(north, axis=1)[:, None]
    np.testing.assert_allclose(north, m[inner, :, 0], atol=1e-7)


def test_out_of_range_latitude_is_refused():
    with pytest.raises(OutOfRangeError, match=r"lat_deg\[1\] = 91.0"):
        G.geodetic_to_itrs([10.0, 91.0], [0.0, 0.0], [0.0, 0.0])
    with pytest.raises(OutOfRangeError, match=r"\[-90, 90\]"):
        G.ned_to_itrs_matrix([-90.5], [0.0])
