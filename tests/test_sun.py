"""Tests of recon.sun: Sun position and the Earth's shadow.

References (outside the project):
* J. Meeus, *Astronomical Algorithms*, 2nd ed. (1998), Example 25.b (full VSOP87 theory):
  1992 October 13.0 TD, apparent RA = 13h13m30.749s, apparent Dec = -7d47'01.74",
  R = 0.99760853 au (true equator and equinox of date). Independent theory (VSOP87) from
  ``erfa.epv00``; their agreement is expected at the ~0.1 arcsec level.
* Astronomical Almanac low-precision solar coordinates (section C, "Low precision formulas for
  the Sun", stated precision 0.01 deg over 1950-2050; mean equator and equinox of date),
  implemented here from the published formula: a second, cruder but fully independent route.
* Montenbruck & Gill, *Satellite Orbits* (2000), sec. 3.4.2 conical shadow: checked here against
  a Monte-Carlo area integration of the two discs and against the cylindrical-shadow eclipse
  duration of a circular orbit (which must fall between umbra and penumbra durations).
"""

from __future__ import annotations

import warnings

import erfa
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from recon import sun as S
from recon import time as T
from recon.errors import InputError

ARCSEC = np.pi / 648000


def _radec_deg(v):
    ra = np.degrees(np.arctan2(v[..., 1], v[..., 0])) % 360
    dec = np.degrees(np.arcsin(v[..., 2] / np.linalg.norm(v, axis=-1)))
    return ra, dec


def test_meeus_example_25b_vsop87():
    # 1992-10-13 00:00 TT; TT - UTC = 27 + 32.184 s in October 1992
    t = np.array([np.datetime64("1992-10-13T00:00:00", "ns").astype(np.int64) - 59_184_000_000])
    s = S.sun_gcrs_km(t)
    true_of_date = erfa.pnm06a(*T.jd_tt(t))  # GCRS -> true equator and equinox of date
    ra, dec = _radec_deg(true_of_date[0] @ s[0])
    ra_ref = (13 + 13 / 60 + 30.749 / 3600) * 15
    dec_ref = -(7 + 47 / 60 + 1.74 / 3600)
    tol_arcsec = 0.5  # measured 0.05" in RA cos(dec), 0.02" in Dec
    assert abs(ra - ra_ref) * 3600 * np.cos(np.radians(dec)) < tol_arcsec
    assert abs(dec - dec_ref) * 3600 < tol_arcsec
    assert np.linalg.norm(s[0]) / S.AU_KM == pytest.approx(0.99760853, abs=2e-7)  # 30 km


def test_low_precision_almanac_formula_over_1972_2050():
    rng = np.random.default_rng(2)
    t0 = np.datetime64("1972-01-02", "ns").astype(np.int64)
    t = np.sort(t0 + rng.integers(0, int(78 * 365.25 * T.NS_PER_DAY), 1000))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", T.LeapSecondTableExpiredWarning)  # epochs up to 2050
        u = S.sun_gcrs_unit(t)
        jd1, jd2 = T.jd_tt(t)
    n = (jd1 - 2451545.0) + jd2
    L = np.radians(280.460 + 0.9856474 * n)
    g = np.radians(357.528 + 0.9856003 * n)
    lam = L + np.radians(1.915 * np.sin(g) + 0.020 * np.sin(2 * g))
    eps = np.radians(23.439 - 4e-7 * n)
    u_aa = np.stack([np.cos(lam), np.cos(eps) * np.sin(lam), np.sin(eps) * np.sin(lam)], 1)
    u_mean_of_date = np.einsum("nij,nj->ni", erfa.pmat06(jd1, jd2), u)
    ang_deg = np.degrees(np.arccos(np.clip(np.sum(u_mean_of_date * u_aa, 1), -1, 1)))
    # AA states 0.01 deg; measured max 0.0103 deg over these epochs (formula error, not ours)
    assert ang_deg.max() < 0.012
    r_aa = 1.00014 - 0.01671 * np.cos(g) - 0.00014 * np.cos(2 * g)
    d = np.linalg.norm(S.sun_gcrs_km(t[:50]), axis=1) / S.AU_KM
    np.testing.assert_allclose(d, r_aa[:50], atol=2e-4)


def test_grid_interpolation_error_is_negligible():
    rng = np.random.default_rng(9)
    t0 = np.datetime64("2016-12-29", "ns").astype(np.int64)  # spans the 2016 leap second
    t = np.sort(t0 + rng.integers(0, 5 * T.NS_PER_DAY, 3000))
    a = S.sun_gcrs_km(t)
    b = S.sun_gcrs_km(t, grid_step_s=None)
    ua = a / np.linalg.norm(a, axis=1, keepdims=True)
    ub = b / np.linalg.norm(b, axis=1, keepdims=True)
    ang_arcsec = np.linalg.norm(np.cross(ua, ub), axis=1) / ARCSEC
    assert ang_arcsec.max() < 1e-3
    assert np.abs(np.linalg.norm(a, axis=1) - np.linalg.norm(b, axis=1)).max() < 0.5  # km


def test_apparent_differs_from_geometric_by_annual_aberration():
    t = np.array([np.datetime64("2021-03-20T12:00:00", "ns").astype(np.int64)])
    a = S.sun_gcrs_unit(t, apparent=True)[0]
    g = S.sun_gcrs_unit(t, apparent=False)[0]
    ang_arcsec = np.arccos(np.clip(a @ g, -1, 1)) / ARCSEC
    assert 19.5 < ang_arcsec < 21.5  # kappa = 20.5" (aberration, minus ~0 from light time)


# ---------------------------------------------------------------------------------------------
# shadow
# ---------------------------------------------------------------------------------------------

SUN_X_KM = np.array([S.AU_KM, 0.0, 0.0])


def _geometry_with_separation(c_rad, r_km=7000.0):
    """Satellite at |r| = r_km such that the Earth-Sun angular separation seen from it is c."""
    # place the satellite behind the Earth, rotated out of the anti-Sun line by solving for the
    # position angle numerically (1-D bisection on the actual geometry)
    lo, hi = 0.0, np.pi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        r = r_km * np.array([-np.cos(mid), np.sin(mid), 0.0])
        d = SUN_X_KM - r
        c = np.arccos(-r @ d / (np.linalg.norm(r) * np.linalg.norm(d)))
        lo, hi = (mid, hi) if c < c_rad else (lo, mid)
    return r


def test_lit_umbra_and_flags():
    r = np.array([[7000.0, 0, 0], [-7000.0, 0, 0], [0, 7000.0, 0]])
    sh = S.shadow(r, np.tile(SUN_X_KM, (3, 1)))
    np.testing.assert_array_equal(sh.fraction_lit, [1.0, 0.0, 1.0])
    np.testing.assert_array_equal(sh.umbra, [False, True, False])
    np.testing.assert_array_equal(sh.penumbra, [False, False, False])
    np.testing.assert_array_equal(sh.eclipse, [False, True, False])


def test_partial_fraction_matches_monte_carlo_disc_overlap():
    rng = np.random.default_rng(42)
    r_km = 7000.0
    b = np.arcsin(S.EARTH_RADIUS_KM / r_km)
    a = np.arcsin(S.SUN_RADIUS_KM / S.AU_KM)
    for c in np.linspace(b - 0.9 * a, b + 0.9 * a, 7):
        r = _geometry_with_separation(c, r_km)
        sh = S.shadow(r[None], SUN_X_KM[None])
        assert sh.penumbra[0] and not sh.umbra[0]
        # Monte Carlo: fraction of the Sun's disc (radius a, centre at distance c) outside the
        # Earth's disc (radius b) -- flat-disc geometry, as in the model
        n = 400_000
        rho = a * np.sqrt(rng.random(n))
        phi = 2 * np.pi * rng.random(n)
        x, y = c + rho * np.cos(phi), rho * np.sin(phi)
        lit = np.mean(x**2 + y**2 > b**2)
        assert sh.fraction_lit[0] == pytest.approx(lit, abs=4e-3)  # 3-sigma MC noise ~2e-3


@settings(max_examples=50, deadline=None)
@given(st.floats(0.0, 2 * np.pi), st.floats(6600.0, 45000.0))
def test_fraction_lit_is_bounded_and_consistent_with_flags(angle, r_km):
    r = r_km * np.array([[np.cos(angle), np.sin(angle), 0.0]])
    sh = S.shadow(r, SUN_X_KM[None])
    f = sh.fraction_lit[0]
    assert 0.0 <= f <= 1.0
    assert not (sh.umbra[0] and sh.penumbra[0])
    if sh.umbra[0]:
        assert f == 0.0 and sh.umbra_margin_rad[0] <= 0
    elif sh.penumbra[0]:
        assert sh.margin_rad[0] < 0 < sh.umbra_margin_rad[0]
    else:
        assert f == 1.0 and sh.margin_rad[0] >= 0


def _circular_orbit(t_ns, r_km=6878.0):
    """Equatorial circular orbit with the Sun on +x at 1 au (beta angle 0)."""
    mu = 398600.4418
    n = np.sqrt(mu / r_km**3)
    th = n * (t_ns - t_ns[0]) / 1e9
    return r_km * np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], 1), 2 * np.pi / n


def test_eclipse_intervals_subsample_and_cylinder_bounds():
    t0 = np.datetime64("2022-01-01", "ns").astype(np.int64)
    t_fine = t0 + np.arange(0, 60000) * 100_000_000  # 0.1 s steps for 6000 s (> 1 orbit)
    r, period_s = _circular_orbit(t_fine)
    sun = np.tile(SUN_X_KM, (t_fine.size, 1))
    fine = S.shadow(r, sun)
    coarse_idx = np.arange(0, t_fine.size, 100)  # 10 s sampling
    coarse = S.shadow(r[coarse_idx], sun[coarse_idx])
    iv_fine = S.eclipse_intervals(t_fine, fine)
    iv_coarse = S.eclipse_intervals(t_fine[coarse_idx], coarse)
    assert len(iv_fine) == len(iv_coarse) == 1
    # sub-sample interpolation of the smooth shadow function: < 0.05 s error at 10 s sampling
    assert abs(iv_coarse[0][0] - iv_fine[0][0]) < 0.05e9
    assert abs(iv_coarse[0][1] - iv_fine[0][1]) < 0.05e9
    # cylindrical shadow duration lies between umbra-only and penumbra+umbra durations
    cyl_s = period_s * 2 * np.arcsin(S.EARTH_RADIUS_KM / 6878.0) / (2 * np.pi)
    pen_s = (iv_fine[0][1] - iv_fine[0][0]) / 1e9
    umbra_iv = S.eclipse_intervals(t_fine, fine.umbra, fine.umbra_margin_rad)
    umb_s = (umbra_iv[0][1] - umbra_iv[0][0]) / 1e9
    assert umb_s < cyl_s < pen_s
    assert pen_s - umb_s < 30.0  # penumbra crossing ~8 s each side at 500 km


def test_transitions_kinds_and_open_intervals():
    t = np.arange(10, dtype=np.int64) * 10**9
    ecl = np.array([1, 1, 0, 0, 0, 1, 1, 1, 0, 1], bool)
    tr = S.eclipse_transitions(t, ecl)
    assert [x.kind for x in tr] == ["exit", "entry", "exit", "entry"]
    assert [x.t_ns for x in tr] == [1.5e9, 4.5e9, 7.5e9, 8.5e9]  # midpoints without a function
    iv = S.eclipse_intervals(t, ecl)
    assert iv == [(0, 1_500_000_000), (4_500_000_000, 7_500_000_000), (8_500_000_000, 9_000_000_000)]
    # a float shadow function: zero crossing interpolated
    f = np.array([1.0, -3.0])
    tr = S.eclipse_transitions(np.array([0, 4 * 10**9]), f)
    assert tr[0].kind == "entry" and tr[0].t_ns == 10**9


def test_shadow_rejects_bad_input():
    with pytest.raises(InputError, match="inside the Earth"):
        S.shadow(np.array([[1000.0, 0, 0]]), SUN_X_KM[None])
    with pytest.raises(InputError, match="equal shape"):
        S.shadow(np.zeros((2, 3)) + 7000, SUN_X_KM[None])
