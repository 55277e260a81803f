"""Tests of recon.frames: TEME/ITRS/GCRS rotations.

References (outside the project):
* Vallado, Crawford, Hujsak & Kelso (2006), AIAA 2006-6753, Appendix C, and Vallado's
  *Fundamentals* Table 3-6: ``tests/reference/vallado_2006_teme_example.json`` (provenance inside).
* ERFA (pyerfa) evaluated per sample with ``erfa.c2t06a`` / ``erfa.c2ixys``: the reference route
  for the gridded CIP interpolation.
* SGP4 (the ``sgp4`` package) trajectory differentiated numerically: an independent check of
  the velocity transformation (the Earth-rotation term).
"""

from __future__ import annotations

import json
from pathlib import Path

import erfa
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from recon import frames as F
from recon import time as T
from recon.errors import InputError

REF = json.loads((Path(__file__).parent / "reference" / "vallado_2006_teme_example.json").read_text())
MAS = np.pi / (180 * 3600 * 1000)

# Tolerances (physical units). Vallado prints 0.1 mm; our residuals are ~9 mm in ITRF (his
# GMST/UT1 rounding), < 1 mm in GCRF (IAU 2006). FK5 vs IAU 2006 GCRF differ by mm-cm here.
ITRF_TOL_M = 0.05
ITRF_VEL_TOL_M_S = 1e-3
GCRF_2006_TOL_M = 0.01
GCRF_FK5_TOL_M = 0.10
GCRF_VEL_TOL_M_S = 1e-3


@pytest.fixture(scope="module")
def vallado():
    e = REF["eop"]
    eop = T.EOP.constant(e["ut1_minus_utc_s"], e["xp_arcsec"], e["yp_arcsec"],
                         dx_mas=1e3 * e["dx_arcsec_iau2006"], dy_mas=1e3 * e["dy_arcsec_iau2006"],
                         source="Vallado et al. 2006 worked example")
    t = T.to_ns([REF["epoch_utc"]])
    r = np.array([REF["r_teme_km"]])
    v = np.array([REF["v_teme_km_s"]])
    return t, r, v, eop


@pytest.fixture(scope="module")
def file_eop():
    return T.load_eop(T.default_eop_path())


def test_vallado_teme_to_pef(vallado):
    t, r, v, eop = vallado
    e = REF["eop"]
    no_pm = T.EOP.constant(e["ut1_minus_utc_s"], 0.0, 0.0)
    r_pef, v_pef = F.teme_to_itrs(t, r, v, no_pm)
    assert np.linalg.norm(r_pef[0] - REF["r_pef_km"]) * 1e3 < ITRF_TOL_M
    assert np.linalg.norm(v_pef[0] - REF["v_pef_km_s"]) * 1e3 < ITRF_VEL_TOL_M_S


def test_vallado_teme_to_itrf(vallado):
    t, r, v, eop = vallado
    r_itrs, v_itrs = F.teme_to_itrs(t, r, v, eop)
    assert np.linalg.norm(r_itrs[0] - REF["r_itrf_km"]) * 1e3 < ITRF_TOL_M
    assert np.linalg.norm(v_itrs[0] - REF["v_itrf_km_s"]) * 1e3 < ITRF_VEL_TOL_M_S
    # the matrix form agrees with the state function
    m = F.teme_to_itrs_matrix(t, eop)
    np.testing.assert_allclose(F.apply(m, r), r_itrs, rtol=0, atol=1e-9)


def test_vallado_teme_to_gcrf(vallado):
    t, r, v, eop = vallado
    r_g, v_g = F.teme_to_gcrs(t, r, v, eop)
    assert np.linalg.norm(r_g[0] - REF["r_gcrf_iau2006_km"]) * 1e3 < GCRF_2006_TOL_M
    assert np.linalg.norm(v_g[0] - REF["v_gcrf_iau2006_km_s"]) * 1e3 < GCRF_VEL_TOL_M_S
    assert np.linalg.norm(r_g[0] - REF["r_gcrf_fk5_km"]) * 1e3 < GCRF_FK5_TOL_M
    assert np.linalg.norm(v_g[0] - REF["v_gcrf_fk5_km_s"]) * 1e3 < GCRF_VEL_TOL_M_S


def test_vallado_itrf_to_gcrf(vallado):
    t, _, _, eop = vallado
    r_g, v_g = F.itrs_to_gcrs(t, np.array([REF["r_itrf_km"]]), np.array([REF["v_itrf_km_s"]]), eop)
    assert np.linalg.norm(r_g[0] - REF["r_gcrf_iau2006_km"]) * 1e3 < GCRF_2006_TOL_M
    assert np.linalg.norm(v_g[0] - REF["v_gcrf_iau2006_km_s"]) * 1e3 < GCRF_VEL_TOL_M_S


def _random_epochs(rng, n, start="2019-01-01", days=3.0):
    t0 = np.datetime64(start, "ns").astype(np.int64)
    return np.sort(t0 + rng.integers(0, int(days * T.NS_PER_DAY), n))


def _angle_between_matrices_rad(a, b):
    """Small rotation angle of ``a^T b`` from its antisymmetric part (arccos of the trace
    loses precision below ~1e-8 rad)."""
    d = np.matmul(np.swapaxes(a, -1, -2), b)
    w = np.stack([d[..., 2, 1] - d[..., 1, 2], d[..., 0, 2] - d[..., 2, 0], d[..., 1, 0] - d[..., 0, 1]], -1)
    return np.arcsin(np.clip(np.linalg.norm(w, axis=-1) / 2, 0, 1))


def test_cip_grid_interpolation_error_below_1_uas():
    """Requirement: < 1 mas. Measured: linear interpolation on a 10-min grid is < 1 micro-as."""
    rng = np.random.default_rng(11)
    t = _random_epochs(rng, 20000, "2021-03-01", days=30.0)
    x, y, s = F.cip_xys(t)
    xe, ye, se = F.cip_xys(t, grid_step_s=None)
    err_uas = np.max(np.abs(np.concatenate([x - xe, y - ye, s - se]))) / MAS * 1e3
    assert err_uas < 1.0


def test_itrs_to_gcrs_matches_per_sample_erfa_c2t06a(file_eop):
    rng = np.random.default_rng(3)
    t = _random_epochs(rng, 400, "2018-06-01", days=2.0)
    no_dxdy = T.EOP(file_eop.node_mjd_utc, file_eop.node_ut1_minus_utc_s, file_eop.node_xp_arcsec,
                    file_eop.node_yp_arcsec, source="finals2000A without dX/dY")
    m = F.gcrs_to_itrs_matrix(t, no_dxdy)
    tt1, tt2 = T.jd_tt(t)
    u1, u2 = T.jd_ut1(t, no_dxdy)
    xp, yp = no_dxdy.polar_motion_rad(t)
    ref = np.array([erfa.c2t06a(tt1[i], tt2[i], u1[i], u2[i], xp[i], yp[i]) for i in range(t.size)])
    err_mas = _angle_between_matrices_rad(m, ref) / MAS
    assert err_mas.max() < 1e-3  # < 1 micro-arcsecond
    np.testing.assert_allclose(F.itrs_to_gcrs_matrix(t, no_dxdy), np.swapaxes(ref, 1, 2), rtol=0, atol=1e-12)


def test_itrs_to_gcrs_with_cip_offsets_matches_erfa(file_eop):
    rng = np.random.default_rng(4)
    t = _random_epochs(rng, 50, "2012-01-01", days=1.0)
    m = F.gcrs_to_itrs_matrix(t, file_eop, grid_step_s=None)
    tt1, tt2 = T.jd_tt(t)
    u1, u2 = T.jd_ut1(t, file_eop)
    xp, yp = file_eop.polar_motion_rad(t)
    dx, dy = file_eop.cip_offsets_rad(t)
    ref = []
    for i in range(t.size):
        x, y, s = erfa.xys06a(tt1[i], tt2[i])
        rc2i = erfa.c2ixys(x + dx[i], y + dy[i], s)
        rpom = erfa.pom00(xp[i], yp[i], erfa.sp00(tt1[i], tt2[i]))
        ref.append(erfa.c2tcio(rc2i, erfa.era00(u1[i], u2[i]), rpom))
    err_mas = _angle_between_matrices_rad(m, np.array(ref)) / MAS
    assert err_mas.max() < 1e-6
    assert np.all(np.abs(dx) > 0)  # the file's offsets were actually used


def test_teme_to_gcrs_equals_product_of_chain(file_eop):
    rng = np.random.default_rng(5)
    t = _random_epochs(rng, 300, "2023-02-01", days=5.0)
    for eop in (None, file_eop):
        direct = F.teme_to_gcrs_matrix(t, eop)
        chain = np.matmul(F.itrs_to_gcrs_matrix(t, eop), F.teme_to_itrs_matrix(t, eop))
        assert np.abs(direct - chain).max() < 1e-14


@settings(max_examples=40, deadline=None)
@given(
    dt_s=st.floats(min_value=0.0, max_value=50 * 365.25 * 86400.0),
    r=st.tuples(*[st.floats(-4.2e4, 4.2e4) for _ in range(3)]),
    v=st.tuples(*[st.floats(-10.0, 10.0) for _ in range(3)]),
)
def test_round_trips_and_orthonormality(dt_s, r, v):
    t = np.array([np.datetime64("1975-01-01", "ns").astype(np.int64) + int(dt_s * 1e9)])
    r = np.array([r], float)
    v = np.array([v], float)
    for m in (F.teme_to_itrs_matrix(t), F.itrs_to_gcrs_matrix(t), F.teme_to_gcrs_matrix(t)):
        np.testing.assert_allclose(m[0] @ m[0].T, np.eye(3), atol=1e-14)
        assert abs(np.linalg.det(m[0]) - 1.0) < 1e-14
    r_i, v_i = F.gcrs_to_itrs(t, r, v)
    r_g, v_g = F.itrs_to_gcrs(t, r_i, v_i)
    np.testing.assert_allclose(r_g, r, rtol=0, atol=1e-9)  # km -> 1 micron
    np.testing.assert_allclose(v_g, v, rtol=0, atol=1e-12)
    # TEME -> ITRS -> GCRS equals TEME -> GCRS, velocities included
    r_ti, v_ti = F.teme_to_itrs(t, r, v)
    r_tg, v_tg = F.teme_to_gcrs(t, r, v)
    r_g2, v_g2 = F.itrs_to_gcrs(t, r_ti, v_ti)
    np.testing.assert_allclose(r_g2, r_tg, rtol=0, atol=1e-9)
    # the frames' rates differ by precession in RA (~1e-11 rad/s): < 1e-6 km/s at GEO
    np.testing.assert_allclose(v_g2, v_tg, rtol=0, atol=1e-6)


def test_itrs_velocity_matches_numerical_derivative_of_sgp4():
    """The Earth-rotation term: d(r_itrs)/dt of an SGP4 trajectory equals the transformed
    velocity. SGP4's own velocity is not exactly the derivative of its position (~2 cm/s), so
    the TEME velocity fed in is the same central difference of the TEME positions."""
    from sgp4.api import Satrec

    # ISS element set printed in the sgp4 package's documentation
    sat = Satrec.twoline2rv(
        "1 25544U 98067A   19343.69339541  .00001764  00000-0  38792-4 0  9991",
        "2 25544  51.6439 211.2001 0007417  17.6667  85.6398 15.50103472202482",
    )
    t0 = np.datetime64("2019-12-09T17:00:00", "ns").astype(np.int64)
    h_s = 0.5
    t = np.array([t0 - int(h_s * 1e9), t0, t0 + int(h_s * 1e9)], dtype=np.int64)
    err, r, _ = sat.sgp4_array(*T.jd_utc(t))
    assert np.all(err == 0)
    v_teme = np.tile((r[2] - r[0]) / (2 * h_s), (3, 1))
    eop = T.load_eop(T.default_eop_path())
    r_i, v_i = F.teme_to_itrs(t, r, v_teme, eop)
    # central-difference truncation ~ n^3 r h^2 / 6 ~ 0.4 mm/s; without omega x r: ~0.5 km/s
    assert np.linalg.norm((r_i[2] - r_i[0]) / (2 * h_s) - v_i[1]) * 1e3 < 2e-3
    r_g, v_g = F.teme_to_gcrs(t, r, v_teme, eop)
    assert np.linalg.norm((r_g[2] - r_g[0]) / (2 * h_s) - v_g[1]) * 1e3 < 2e-3


def test_running_without_eop_costs_less_than_the_documented_bound(file_eop):
    """docs/conventions.md: |UT1-UTC| <= 0.9 s -> <= ~0.42 km at 7.8 km/s-ish LEO; pole ~10 m."""
    rng = np.random.default_rng(8)
    t = _random_epochs(rng, 200, "2008-01-01", days=3000.0)
    r_teme = np.tile([6878.0, 0.0, 0.0], (t.size, 1))
    r_with, _ = F.teme_to_itrs(t, r_teme, None, file_eop)
    r_without, _ = F.teme_to_itrs(t, r_teme, None, None)
    d_km = np.linalg.norm(r_with - r_without, axis=1)
    bound_km = 0.9 * F.OMEGA_EARTH_RAD_S * 6878.0 + 0.012  # Earth rotation + pole ~0.3"
    assert d_km.max() < bound_km
    assert d_km.max() > 0.05  # EOP matter: they are not silently ignored


def test_teme_to_gcrs_hardly_depends_on_eop(file_eop):
    """docs/conventions.md: only dX, dY (~0.3 mas) remain, < 3 cm at LEO."""
    rng = np.random.default_rng(8)
    t = _random_epochs(rng, 200, "2008-01-01", days=3000.0)
    r = np.tile([6878.0, 0.0, 3000.0], (t.size, 1))
    a, _ = F.teme_to_gcrs(t, r, None, file_eop)
    b, _ = F.teme_to_gcrs(t, r, None, None)
    assert np.linalg.norm(a - b, axis=1).max() * 1e3 < 0.03


def test_apply_broadcasts_and_rejects_bad_shapes():
    rng = np.random.default_rng(1)
    m = rng.normal(size=(5, 3, 3))
    v = rng.normal(size=(5, 3))
    np.testing.assert_allclose(F.apply(m, v), np.einsum("nij,nj->ni", m, v), atol=1e-14)
    np.testing.assert_allclose(F.apply(m[0], v), v @ m[0].T, atol=1e-14)
    with pytest.raises(InputError, match="apply needs"):
        F.apply(m, rng.normal(size=(5, 2)))


def test_bad_epochs_and_vectors_raise_typed_errors():
    t = np.array([0, 1], dtype=np.int64) + np.datetime64("2010-01-01", "ns").astype(np.int64)
    with pytest.raises(InputError, match="int64 array of UTC nanoseconds"):
        F.teme_to_gcrs_matrix(t.astype(float))
    with pytest.raises(InputError, match=r"shape \(2, 3\)"):
        F.teme_to_itrs(t, np.zeros((3, 3)))
