"""Tests of recon.orbit (SGP4 over epoch arrays, orbit numbers, GCRS ephemeris) and `recon orbit`.

References from outside the project
- Vallado et al. (2006, AIAA 2006-6753) verification set ``SGP4-VER.TLE`` with the expected
  output ``tcppver.out`` of the reference C++ code, both shipped inside the ``sgp4`` wheel. Every
  case runs through our parser (``parse_tle_text``) and ``propagate`` on the case's own time grid
  (start/stop/step after column 69, generated the way testcpp.cpp does). tcppver.out prints
  positions to 1e-8 km and velocities to 1e-9 km/s; we require 1e-6 km and 2e-9 km/s (the
  worst case, 20413 at 1 844 000 min = 3.5 years from epoch, differs by 1.2e-7 km through the
  float time argument). Seven cases stop early on an SGP4 error; the expected codes, in file
  order, are those asserted by sgp4's own tests.py: ``[1, 1, 6, 6, 4, 3, 6]``.
- The GCRS check is an independent route computed inside the test: sgp4's ``Satrec`` fed with
  ``sgp4.api.jday`` dates, TEME -> PEF by ``erfa.gmst82`` and PEF -> GCRS by the transpose of
  ERFA's IAU 2006/2000A celestial-to-terrestrial matrix ``erfa.c2t06a`` (UT1 = UTC, no polar
  motion, TT from ``erfa.utctai``/``erfa.taitt``), geodetic coordinates from ``erfa.gc2gd``.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import erfa
import numpy as np
import pyarrow.parquet as pq
import pytest
import sgp4
from click.testing import CliRunner
from sgp4.api import Satrec, jday

from recon.cli import main
from recon.errors import InputError
from recon.io.atomic import read_provenance
from recon.io.tle import NS_PER_DAY, parse_tle_text, read_elements
from recon.orbit import (
    StaleElementsWarning,
    nearest_set_index,
    orbit_gcrs,
    orbit_number,
    propagate,
)

SGP4_DIR = Path(sgp4.__file__).parent
GOOD = Path(__file__).parent / "data" / "tle"

POS_TOL_KM = 1e-6
VEL_TOL_KM_S = 2e-9
EXPECTED_ERRORS = [1, 1, 6, 6, 4, 3, 6]  # sgp4 tests.py, test_satrec_against_tcppver_*


def _vallado_cases():
    lines = (SGP4_DIR / "SGP4-VER.TLE").read_text().splitlines()
    cases, it = [], iter(lines)
    for line in it:
        if line.startswith("1 "):
            l2 = next(it)
            t0, t1, dt = (float(x) for x in l2[69:].split())
            cases.append((line[:69], l2[:69], t0, t1, dt))
    expected, cur = [], None
    for line in (SGP4_DIR / "tcppver.out").read_text().replace("\r", "").splitlines():
        if line.endswith("xx"):
            cur = []
            expected.append((int(line.split()[0]), cur))
        elif line.strip():
            cur.append([float(x) for x in line.split()[:7]])
    assert len(cases) == len(expected) == 33
    return [(c, e[0], np.array(e[1])) for c, e in zip(cases, expected)]


def _tsince_grid(t0, t1, dt):
    """Minutes since epoch exactly as testcpp.cpp / sgp4 tests.py step through them."""
    ts = [0.0]
    t = t0
    while t <= t1:
        if not (t == t0 == 0.0):
            ts.append(t)
        t += dt
    if t - t1 < dt - 1e-6:
        ts.append(t1)
    return np.array(ts)


def test_vallado_verification_set_through_our_parser_and_propagate():
    errors_seen = []
    worst_r = worst_v = 0.0
    for (l1, l2, t0, t1, dt), satnum, rows in _vallado_cases():
        s = parse_tle_text(f"{l1}\n{l2}\n", verify_checksum=False)[0]
        assert s.norad_id == satnum
        ts = _tsince_grid(t0, t1, dt)
        t_ns = s.epoch_ns + np.round(ts * 60e9).astype(np.int64)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", StaleElementsWarning)
            st = propagate([s], t_ns)
        if st.sgp4_error[0] != 0:
            # 33334: fails at t = 0 (tcppver.out repeats the previous case's line there)
            errors_seen.append(int(st.sgp4_error[0]))
            assert np.all(np.isnan(st.r_teme_km[0])) and np.all(np.isnan(st.v_teme_km_s[0]))
            continue
        m = len(rows)
        np.testing.assert_allclose(rows[:, 0], ts[:m])
        dr = np.abs(st.r_teme_km[:m] - rows[:, 1:4]).max()
        dv = np.abs(st.v_teme_km_s[:m] - rows[:, 4:7]).max()
        assert dr < POS_TOL_KM, (satnum, dr)
        assert dv < VEL_TOL_KM_S, (satnum, dv)
        worst_r, worst_v = max(worst_r, dr), max(worst_v, dv)
        assert np.all(st.sgp4_error[:m] == 0)
        if m < len(ts):  # the reference stopped here: our flag must say why
            code = int(st.sgp4_error[m])
            errors_seen.append(code)
            assert code != 0
            assert np.all(np.isnan(st.r_teme_km[m])) and np.all(np.isnan(st.v_teme_km_s[m]))
    assert errors_seen == EXPECTED_ERRORS
    assert worst_r > 0.0  # the comparison really compared numbers


def _iss():
    return read_elements(GOOD / "iss_two_epochs.3le")


def test_nearest_epoch_selection_and_tie_goes_to_earlier():
    sets = _iss()
    e0, e1 = sets[0].epoch_ns, sets[1].epoch_ns
    assert (e1 - e0) % 2 == 0  # TLE epochs are multiples of 864000 ns: the midpoint is exact
    mid = e0 + (e1 - e0) // 2
    t = np.array([e0 - NS_PER_DAY, e0, mid - 1, mid, mid + 1, e1, e1 + 2 * NS_PER_DAY], dtype=np.int64)
    want = np.array([0, 0, 0, 0, 1, 1, 1])  # the exact tie (mid) goes to the earlier set
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StaleElementsWarning)
        st = propagate(sets[::-1], t)  # set_index refers to the order given
    np.testing.assert_array_equal(st.set_index, 1 - want)
    for k in range(t.size):
        days = t[k] / NS_PER_DAY
        e, r, _ = sets[want[k]].satrec.sgp4(2440587.5 + math.floor(days), days - math.floor(days))
        assert e == 0
        np.testing.assert_allclose(st.r_teme_km[k], r, atol=1e-5)  # 1 cm: float day split here
    np.testing.assert_allclose(st.age_days[[0, -1]], [-1.0, 2.0])


def test_nearest_set_index_against_brute_force():
    rng = np.random.default_rng(7)
    epochs = rng.integers(0, 10**15, size=9)
    epochs[3] = epochs[5]  # equal epochs: the first listed wins
    t = rng.integers(-10**14, 11 * 10**14, size=2000)
    got = nearest_set_index(epochs, t)
    d = np.abs(t[:, None] - epochs[None, :])
    # brute force: smallest distance, ties to the earlier epoch, then to the first listed
    best = np.empty(t.size, dtype=int)
    for i in range(t.size):
        cand = np.flatnonzero(d[i] == d[i].min())
        cand = cand[np.lexsort((cand, epochs[cand]))]
        best[i] = cand[0]
    np.testing.assert_array_equal(got, best)


def test_stale_warning_counts_and_worst_age():
    sets = _iss()
    e1 = sets[1].epoch_ns
    t = e1 + np.array([0, 1, 4, 5, -2], dtype=np.int64) * NS_PER_DAY
    with pytest.warns(StaleElementsWarning, match=r"2 of 5 samples are more than 3 days .*worst \+5\.00 days"):
        propagate(sets, t)
    with warnings.catch_warnings():
        warnings.simplefilter("error", StaleElementsWarning)
        propagate(sets, t[:2])  # within 3 days: no warning
        propagate(sets, t, max_age_days=6.0)


def test_sgp4_failure_is_a_flag_not_a_crash():
    # Vallado 28872 (MINOTAUR R/B) decays within an hour: error 6 after ~50 min
    l1 = "1 28872U 05037B   05333.02012661  .25992681  00000-0  24476-3 0  1534"
    l2 = "2 28872  96.4736 157.9986 0303955 244.0492 110.6523 16.46015938 10708"
    (s,) = read_elements(f"{l1}\n{l2}\n")
    t = s.epoch_ns + np.arange(0, 120, 10, dtype=np.int64) * 60 * 10**9
    st = propagate(s, t)
    # SGP4 itself reports 6 only at 55-65 min and "recovers" afterwards; we keep the flag
    np.testing.assert_array_equal(st.sgp4_error, [0] * 6 + [6] * 6)
    assert np.isnan(st.r_teme_km[st.sgp4_error != 0]).all()
    assert np.isfinite(st.r_teme_km[st.sgp4_error == 0]).all()
    assert st.sgp4_error.dtype == np.int8


def test_bad_inputs_raise_typed_errors():
    sets = _iss()
    with pytest.raises(InputError, match="int64 UTC nanoseconds"):
        propagate(sets, np.array([1.5]))
    with pytest.raises(InputError, match="no element sets"):
        propagate([], np.array([0]))
    mario = read_elements(GOOD / "mario.3le")
    with pytest.raises(InputError, match="several satellites"):
        propagate(sets + mario, np.array([0]))
    st = propagate(sets, np.zeros(0, dtype=np.int64))
    assert st.r_teme_km.shape == (0, 3)


# --------------------------------------------------------------------------------------------
# orbit numbers
# --------------------------------------------------------------------------------------------


def _crossings_brute_force(s, t_from, t_to, step_s=5.0):
    """Ascending-node crossings (TEME z from < 0 to >= 0) between two epochs, by brute force."""
    lo, hi = min(t_from, t_to), max(t_from, t_to)
    t = np.arange(lo, hi + 1, int(step_s * 1e9), dtype=np.int64)
    t = np.append(t, hi)
    days = t / NS_PER_DAY
    e, r, _ = s.satrec.sgp4_array(np.full(t.size, 2440587.5) + np.floor(days), days - np.floor(days))
    z = r[:, 2]
    return int(np.sum((z[:-1] < 0) & (z[1:] >= 0)))


@pytest.mark.parametrize("fname,idx", [("iss_two_epochs.3le", 0), ("vanguard.3le", 0)])
def test_orbit_number_counts_ascending_nodes(fname, idx):
    s = read_elements(GOOD / fname)[idx]
    rng = np.random.default_rng(3)
    t = s.epoch_ns + rng.integers(-NS_PER_DAY, NS_PER_DAY, size=12)
    got = orbit_number(s, t)
    for k in range(t.size):
        n = _crossings_brute_force(s, s.epoch_ns, int(t[k]))
        want = s.rev_number + n if t[k] >= s.epoch_ns else s.rev_number - n
        assert got[k] == want
    assert orbit_number(s, np.array([s.epoch_ns]))[0] == s.rev_number


def test_orbit_number_steps_at_the_node_of_an_eccentric_orbit():
    # Vallado 08195 MOLNIYA 2-14, e = 0.688: steps by exactly one at each ascending node
    l1 = "1 08195U 75081A   06176.33215444  .00000099  00000-0  11873-3 0   813"
    l2 = "2 08195  64.1586 279.0717 6877146 264.7651  20.2257  2.00491383225656"
    (s,) = read_elements(f"{l1}\n{l2}\n")
    t = s.epoch_ns + np.arange(0, 2 * NS_PER_DAY, 60 * 10**9, dtype=np.int64)
    n = orbit_number(s, t)
    days = t / NS_PER_DAY
    _, r, _ = s.satrec.sgp4_array(2440587.5 + np.floor(days), days - np.floor(days))
    up = np.flatnonzero((r[:-1, 2] < 0) & (r[1:, 2] >= 0)) + 1
    assert len(up) == 4  # two days of a 12-hour orbit
    steps = np.flatnonzero(np.diff(n)) + 1
    np.testing.assert_array_equal(steps, up)
    assert np.all(np.diff(n)[steps - 1] == 1)
    assert n[0] == s.rev_number == 22565


def test_orbit_number_agrees_with_norad_count_three_weeks_later():
    # NORAD's own revolution count: set 2 (21.2 days later) says 20577 at its epoch
    a, b = _iss()
    assert orbit_number(a, np.array([b.epoch_ns]))[0] == b.rev_number


# --------------------------------------------------------------------------------------------
# GCRS / ITRS ephemeris against an independent sgp4 + ERFA route
# --------------------------------------------------------------------------------------------


def _independent_gcrs(line1, line2, t_ns):
    sat = Satrec.twoline2rv(line1, line2)
    r_g, v_g, r_i = [], [], []
    for t in t_ns:
        assert t % 1000 == 0  # whole microseconds: exact as a datetime
        d = np.datetime64(int(t) // 1000, "us").astype(object)
        sec = d.second + d.microsecond * 1e-6
        jd, fr = jday(d.year, d.month, d.day, d.hour, d.minute, sec)
        e, r, v = sat.sgp4(jd, fr)
        assert e == 0
        u1, u2 = erfa.dtf2d("UTC", d.year, d.month, d.day, d.hour, d.minute, sec)
        tt1, tt2 = erfa.taitt(*erfa.utctai(u1, u2))
        gmst = erfa.gmst82(u1, u2)  # UT1 = UTC
        c, s_ = math.cos(gmst), math.sin(gmst)
        r3 = np.array([[c, s_, 0.0], [-s_, c, 0.0], [0.0, 0.0, 1.0]])
        r_pef = r3 @ np.array(r)
        v_pef = r3 @ np.array(v)
        c2t = erfa.c2t06a(tt1, tt2, u1, u2, 0.0, 0.0)  # GCRS -> ITRS (polar motion zero)
        r_g.append(c2t.T @ r_pef)
        # inertial velocity: v_pef is TEME velocity rotated (no omega x r removed), so the
        # GCRS velocity is the same rotation of it
        v_g.append(c2t.T @ v_pef)
        r_i.append(r_pef)
    return np.array(r_g), np.array(v_g), np.array(r_i)


def test_orbit_gcrs_against_sgp4_and_erfa():
    (s,) = read_elements(GOOD / "mario.3le")
    t = s.epoch_ns + np.arange(-6, 7, dtype=np.int64) * 3600 * 10**9
    eph = orbit_gcrs([s], t)
    r_g, v_g, r_i = _independent_gcrs(s.line1, s.line2, t)
    assert np.max(np.linalg.norm(eph.r_gcrs_km - r_g, axis=1)) < 0.005  # 5 m
    assert np.max(np.linalg.norm(eph.v_gcrs_km_s - v_g, axis=1)) < 1e-5  # 1 cm/s
    assert np.max(np.linalg.norm(eph.r_itrs_km - r_i, axis=1)) < 0.005
    lon, lat, h = erfa.gc2gd(1, r_i * 1000.0)  # WGS84, metres
    np.testing.assert_allclose(eph.lat_deg, np.degrees(lat), atol=1e-7)
    np.testing.assert_allclose(eph.lon_deg, np.degrees(lon), atol=1e-7)
    np.testing.assert_allclose(eph.alt_km, h / 1000.0, atol=1e-3)
    # ITRS velocity removes the Earth's rotation: |v_itrs| differs from |v_gcrs| by ~0.4 km/s
    assert np.all(np.abs(np.linalg.norm(eph.v_itrs_km_s, axis=1) - np.linalg.norm(eph.v_gcrs_km_s, axis=1)) > 0.1)


# --------------------------------------------------------------------------------------------
# the `recon orbit` command
# --------------------------------------------------------------------------------------------

COLUMNS = (["time"] + [f"r_gcrs_{a}_km" for a in "xyz"] + [f"v_gcrs_{a}_km_s" for a in "xyz"]
           + [f"r_itrs_{a}_km" for a in "xyz"] + ["lat_deg", "lon_deg", "alt_km"]
           + [f"sun_gcrs_{a}" for a in "xyz"] + ["eclipse"])


def test_cli_orbit_parquet(tmp_path):
    out = tmp_path / "ephem.parquet"
    res = CliRunner().invoke(main, [
        "orbit", str(GOOD / "iss_two_epochs.3le"), "--start", "2019-12-20T00:00:00Z",
        "--stop", "2019-12-20T03:00:00Z", "--step-s", "30", "-o", str(out)])
    assert res.exit_code == 0, res.output
    tab = pq.read_table(out)
    assert tab.column_names[: len(COLUMNS)] == COLUMNS
    df = tab.to_pandas()
    assert len(df) == 3 * 120 + 1  # both ends included
    assert str(df.time.iloc[0]) == "2019-12-20 00:00:00+00:00"
    assert str(df.time.iloc[-1]) == "2019-12-20 03:00:00+00:00"
    assert df.eclipse.dtype == bool
    t_ns = df.time.astype("int64").to_numpy()
    # 2019-12-20 is 10.3 days after the first set's epoch and 10.9 before the second's
    sets = read_elements(GOOD / "iss_two_epochs.3le")
    used = sets[0] if abs(t_ns[0] - sets[0].epoch_ns) <= abs(t_ns[0] - sets[1].epoch_ns) else sets[1]
    sub = slice(0, None, 40)
    r_g, _, _ = _independent_gcrs(used.line1, used.line2, t_ns[sub])
    r = df[[f"r_gcrs_{a}_km" for a in "xyz"]].to_numpy()[sub]
    assert np.max(np.linalg.norm(r - r_g, axis=1)) < 0.005  # 5 m
    sun = df[[f"sun_gcrs_{a}" for a in "xyz"]].to_numpy()
    np.testing.assert_allclose(np.linalg.norm(sun, axis=1), 1.0, atol=1e-12)
    # eclipse against a cylindrical shadow (differs from the conical one only near the edges)
    rr = df[[f"r_gcrs_{a}_km" for a in "xyz"]].to_numpy()
    along = np.einsum("ij,ij->i", rr, sun)
    cyl = (along < 0) & (np.linalg.norm(rr - along[:, None] * sun, axis=1) < 6378.137)
    assert cyl.mean() > 0.05  # high beta angle in late December 2019: short eclipses
    assert np.mean(cyl == df.eclipse.to_numpy()) > 0.97
    meta = read_provenance(out)
    assert meta["recon:eop"] == "none: UT1=UTC, no polar motion"
    assert meta["recon:tle_lines"][0]["line1"] == used.line1
    assert meta["recon:version"]
    assert used is sets[0]
    assert "361 of 361 samples are more than 3 days" in res.output  # 10.3 days: stale


def test_cli_warns_on_stale_elements_and_writes_csv(tmp_path):
    out = tmp_path / "ephem.csv"
    res = CliRunner().invoke(main, [
        "orbit", str(GOOD / "vanguard.3le"), "--start", "2020-10-20T00:00:00Z",
        "--stop", "2020-10-20T00:10:00Z", "--step-s", "240", "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert "more than 3 days" in res.output
    lines = out.read_text().splitlines()
    assert lines[0].split(",")[: len(COLUMNS)] == COLUMNS
    assert len(lines) == 1 + 3  # 0, 4, 8 min; the stop (10 min) is not on the grid
    assert lines[1].startswith("2020-10-20T00:00:00.000000Z,")


def test_cli_bad_arguments_exit_2(tmp_path):
    base = ["orbit", str(GOOD / "vanguard.3le"), "-o", str(tmp_path / "x.parquet")]
    r = CliRunner().invoke(main, base + ["--start", "2020-10-13T01:00:00Z", "--stop", "2020-10-13T00:00:00Z", "--step-s", "60"])
    assert r.exit_code == 2 and "--stop is before --start" in r.output
    r = CliRunner().invoke(main, base + ["--start", "2020-10-13T00:00:00Z", "--stop", "2020-10-13T01:00:00Z", "--step-s", "0"])
    assert r.exit_code == 2 and "--step-s must be a positive" in r.output
    bad = Path(__file__).parent / "data" / "bad" / "tle" / "checksum.tle"
    r = CliRunner().invoke(main, ["orbit", str(bad), "-o", str(tmp_path / "y.parquet"), "--start",
                                  "2020-10-13T00:00:00Z", "--stop", "2020-10-13T01:00:00Z", "--step-s", "60"])
    assert r.exit_code == 2 and "checksum of line 2" in r.output
    assert not (tmp_path / "x.parquet").exists() and not (tmp_path / "y.parquet").exists()


def test_cli_orbit_with_eop_file(tmp_path):
    # finals2000A.all shipped by astropy-iers-data (IERS); UT1-UTC, xp, yp interpolated by
    # recon.time are inputs here; the rotations are recomputed independently with ERFA
    from recon.time import default_eop_path, load_eop

    eop_path = default_eop_path()
    out_eop, out_none = tmp_path / "eop.parquet", tmp_path / "none.parquet"
    args = ["orbit", str(GOOD / "iss_two_epochs.3le"), "--start", "2019-12-10T00:00:00Z",
            "--stop", "2019-12-10T01:00:00Z", "--step-s", "600"]
    res = CliRunner().invoke(main, args + ["-o", str(out_eop), "--eop", str(eop_path)])
    assert res.exit_code == 0, res.output
    assert CliRunner().invoke(main, args + ["-o", str(out_none)]).exit_code == 0
    assert read_provenance(out_eop)["recon:eop"] == str(eop_path)
    a, b = pq.read_table(out_eop).to_pandas(), pq.read_table(out_none).to_pandas()
    t_ns = a.time.astype("int64").to_numpy()
    eop = load_eop(eop_path)
    dut1 = eop.ut1_minus_utc_s(t_ns)
    xp, yp = eop.polar_motion_rad(t_ns)
    sat = read_elements(GOOD / "iss_two_epochs.3le")[0].satrec
    r_itrs_ref, r_gcrs_ref = [], []
    for k, t in enumerate(t_ns):
        d = np.datetime64(int(t) // 1000, "us").astype(object)
        sec = d.second + d.microsecond * 1e-6
        jd, fr = jday(d.year, d.month, d.day, d.hour, d.minute, sec)
        _, r, _ = sat.sgp4(jd, fr)
        u1, u2 = erfa.dtf2d("UTC", d.year, d.month, d.day, d.hour, d.minute, sec)
        b1, b2 = erfa.utcut1(u1, u2, dut1[k])
        tt1, tt2 = erfa.taitt(*erfa.utctai(u1, u2))
        g = erfa.gmst82(b1, b2)
        r3 = np.array([[math.cos(g), math.sin(g), 0.0], [-math.sin(g), math.cos(g), 0.0], [0, 0, 1.0]])
        r_itrs = erfa.pom00(xp[k], yp[k], 0.0) @ r3 @ np.array(r)  # Vallado et al. 2006, TEME->ITRF
        r_itrs_ref.append(r_itrs)
        r_gcrs_ref.append(erfa.c2t06a(tt1, tt2, b1, b2, xp[k], yp[k]).T @ r_itrs)
    cols_i = [f"r_itrs_{x}_km" for x in "xyz"]
    cols_g = [f"r_gcrs_{x}_km" for x in "xyz"]
    assert np.max(np.linalg.norm(a[cols_i].to_numpy() - np.array(r_itrs_ref), axis=1)) < 0.005
    assert np.max(np.linalg.norm(a[cols_g].to_numpy() - np.array(r_gcrs_ref), axis=1)) < 0.005
    # UT1-UTC of about -0.17 s turns the Earth by ~80 m at the orbit: the option really acts
    assert np.min(np.linalg.norm(a[cols_i].to_numpy() - b[cols_i].to_numpy(), axis=1)) > 0.02
