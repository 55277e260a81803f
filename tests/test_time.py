"""Tests of recon.time: epochs, leap seconds, TT/UT1 Julian dates, finals2000A EOP.

References (outside the project):
* IERS Bulletin C / ``Leap_Second.dat``: TAI-UTC = 36 s through 2016-12-31, 37 s from
  2017-01-01; 10 s on 1972-01-01. TT-UTC = 37 + 32.184 = 69.184 s in 2020.
* ERFA's own built-in leap-second table (``erfa.dat``) and UTC->TAI->TT chain
  (``erfa.utctai``/``erfa.taitt``), an independent implementation, for every step up to 2017.
* The IERS ``finals2000A.all`` shipped by ``astropy-iers-data``, read back line by line here
  with plain ``float()`` of the documented columns (IERS ReadMe.finals2000A).
"""

from __future__ import annotations

import datetime as dt
import warnings

import erfa
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from recon import time as T
from recon.errors import EOPError, InputError, OutOfRangeError

US = 1e-6  # s


def ns(s: str) -> int:
    return int(np.datetime64(s, "ns").astype(np.int64))


# ---------------------------------------------------------------------------------------------
# to_ns
# ---------------------------------------------------------------------------------------------


def test_to_ns_accepts_the_documented_kinds():
    pd = pytest.importorskip("pandas")
    ref = ns("1994-04-10T05:10:06.062500")
    assert T.to_ns("1994-04-10T05:10:06.062500Z")[0] == ref
    assert T.to_ns(["1994-04-10T05:10:06.0625Z"])[0] == ref
    assert T.to_ns(["1994-04-10T07:10:06.0625+02:00"])[0] == ref
    assert T.to_ns(np.array(["1994-04-10T05:10:06.0625"], dtype="datetime64[us]"))[0] == ref
    assert T.to_ns(dt.datetime(1994, 4, 10, 5, 10, 6, 62500))[0] == ref
    aware = dt.datetime(1994, 4, 10, 0, 10, 6, 62500, tzinfo=dt.timezone(dt.timedelta(hours=-5)))
    assert T.to_ns([aware])[0] == ref
    assert T.to_ns(pd.Timestamp("1994-04-10T05:10:06.0625Z"))[0] == ref
    assert T.to_ns(pd.DatetimeIndex(["1994-04-10T05:10:06.0625"]))[0] == ref
    assert T.to_ns(pd.Series(pd.to_datetime(["1994-04-10T07:10:06.0625+02:00"])))[0] == ref
    assert T.to_ns(pd.DatetimeIndex(["1994-04-10T05:10:06.0625"]).as_unit("us"))[0] == ref
    assert T.to_ns(np.array([ref / 1e9]))[0] == ref  # POSIX seconds (float)
    assert T.to_ns(np.array([ref]))[0] == ref  # ints are already ns
    assert T.to_ns(["1994-04-10T05:10:06.0625Z"]).dtype == np.int64


def test_to_ns_rejects_bad_input_with_a_helpful_message():
    with pytest.raises(InputError, match="cannot parse time 'yesterday'"):
        T.to_ns(["2020-01-01T00:00:00Z", "yesterday"])
    with pytest.raises(InputError, match="leap second"):
        T.to_ns(["2016-12-31T23:59:60Z"])
    with pytest.raises(InputError, match="non-finite"):
        T.to_ns(np.array([1.0, np.nan]))


# ---------------------------------------------------------------------------------------------
# leap seconds and TT
# ---------------------------------------------------------------------------------------------


def test_leap_second_edge_2016_2017():
    t = np.array([ns("2016-12-31T23:59:59"), ns("2016-12-31T23:59:59.999999999"),
                  ns("2017-01-01T00:00:00")])
    np.testing.assert_array_equal(T.tai_minus_utc_s(t), [36.0, 36.0, 37.0])


def test_first_and_before_1972():
    assert T.tai_minus_utc_s(np.array([ns("1972-01-01T00:00:00")]))[0] == 10.0
    with pytest.raises(OutOfRangeError, match="before 1972-01-01"):
        T.tai_minus_utc_s(np.array([ns("1971-12-31T23:59:59")]))


def test_tt_minus_utc_2020_is_69_184_s():
    t = np.array([ns("2020-06-15T12:00:00")])
    assert T.tt_minus_utc_s(t)[0] == pytest.approx(69.184, abs=1e-12)
    jd1, jd2 = T.jd_tt(t)
    u1, u2 = T.jd_utc(t)
    assert ((jd1 - u1) + (jd2 - u2))[0] * 86400.0 == pytest.approx(69.184, abs=1 * US)


def test_leap_table_agrees_with_erfa_builtin_at_every_step_until_2017():
    tab = T.leap_second_table()
    steps = tab.start_ns[tab.start_ns <= ns("2017-01-01")]
    t = np.concatenate([steps - T.NS_PER_S, steps, steps + 3600 * T.NS_PER_S])
    t = t[t >= tab.start_ns[0]]
    ours = T.tai_minus_utc_s(t)
    utc = [dt.datetime(1970, 1, 1) + dt.timedelta(microseconds=int(v) // 1000) for v in t]
    ref = np.array([erfa.dat(x.year, x.month, x.day, (x.hour * 3600 + x.minute * 60 + x.second) / 86400)
                    for x in utc])
    assert ref.size == 3 * 28 - 1  # 28 steps 1972-2017 probed 1 s before (not 1972), at, 1 h after
    np.testing.assert_array_equal(ours, ref)


def test_jd_tt_agrees_with_erfa_utc_tai_tt_chain():
    rng = np.random.default_rng(7)
    t = ns("1980-01-01") + rng.integers(0, 37 * 365 * T.NS_PER_DAY, 300)
    jd1, jd2 = T.jd_tt(t)
    err = []
    for i, v in enumerate(t):
        x = dt.datetime(1970, 1, 1) + dt.timedelta(microseconds=int(v) // 1000)
        sec = x.second + x.microsecond * 1e-6 + (int(v) % 1000) * 1e-9
        u1, u2 = erfa.dtf2d("UTC", x.year, x.month, x.day, x.hour, x.minute, sec)
        a1, a2 = erfa.utctai(u1, u2)
        t1, t2 = erfa.taitt(a1, a2)
        err.append(((jd1[i] - t1) + (jd2[i] - t2)) * 86400.0)
    assert np.max(np.abs(err)) < 1 * US


def test_expired_table_warns():
    late = T.leap_second_table().expires_ns + 30 * T.NS_PER_DAY
    with pytest.warns(T.LeapSecondTableExpiredWarning, match="expiry"):
        T.tai_minus_utc_s(np.array([late]))


def test_leap_file_errors_name_line_and_column(tmp_path):
    p = tmp_path / "Leap_Second.dat"
    p.write_text("#  File expires on 28 June 2027\n    41317.0    1  1 1972       10\n    41499.0    1  7 1972       x1\n")
    with pytest.raises(InputError, match=r"Leap_Second.dat:3:"):
        T.load_leap_seconds(p)
    p.write_text("    41317.0    1  1 1972       10\n")
    with pytest.raises(InputError, match="expires"):
        T.load_leap_seconds(p)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(min_value=ns("1972-01-01"), max_value=ns("2027-01-01")), min_size=1, max_size=50))
def test_tai_minus_utc_vectorised_equals_scalar_and_is_monotonic(ts):
    t = np.sort(np.array(ts, dtype=np.int64))
    vec = T.tai_minus_utc_s(t)
    scalar = np.array([T.tai_minus_utc_s(np.array([v]))[0] for v in t])
    np.testing.assert_array_equal(vec, scalar)
    assert np.all(np.diff(vec) >= 0)
    assert np.all(vec == np.round(vec)) and vec.min() >= 10


def test_decimal_year():
    t = np.array([ns("2020-01-01"), ns("2020-07-02T00:00:00"), ns("2021-01-01")])
    np.testing.assert_allclose(T.decimal_year(t), [2020.0, 2020 + 183 / 366, 2021.0], atol=1e-12)


def test_jd_ut1_without_eop_is_utc_and_with_eop_adds_dut1():
    t = np.array([ns("2010-05-05T05:05:05.5")])
    assert T.jd_ut1(t) == T.jd_utc(t)
    eop = T.EOP.constant(-0.4399619, -0.140682, 0.333309)
    u1, u2 = T.jd_ut1(t, eop)
    c1, c2 = T.jd_utc(t)
    assert ((u1 - c1) + (u2 - c2))[0] * 86400 == pytest.approx(-0.4399619, abs=1 * US)
    x, y = eop.polar_motion_rad(t)
    assert x[0] * 648000 / np.pi == pytest.approx(-0.140682, abs=1e-12)


# ---------------------------------------------------------------------------------------------
# EOP
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def eop():
    return T.load_eop(T.default_eop_path())


def _file_row(mjd: float):
    """Read one row of the shipped finals2000A.all with plain float() of the IERS columns."""
    for line in T.default_eop_path().read_text().splitlines():
        if line[7:15].strip() and float(line[7:15]) == mjd:
            def f(a, b):
                s = line[a - 1 : b].strip()
                return float(s) if s else None
            b = (f(135, 144), f(145, 154), f(155, 165))
            if all(v is not None for v in b):
                return b
            return f(19, 27), f(38, 46), f(59, 68)
    raise LookupError(mjd)


@pytest.mark.parametrize("mjd", [41684.0, 53101.0, 58000.0, 60500.0])
def test_eop_nodes_equal_the_file(eop, mjd):
    xp, yp, dut1 = _file_row(mjd)
    t = np.array([int(round((mjd - T.MJD_UNIX_EPOCH) * 86400)) * T.NS_PER_S])
    assert eop.ut1_minus_utc_s(t)[0] == pytest.approx(dut1, abs=1e-9)
    x, y = eop.polar_motion_rad(t)
    arcsec = np.pi / 648000
    assert x[0] / arcsec == pytest.approx(xp, abs=1e-9)
    assert y[0] / arcsec == pytest.approx(yp, abs=1e-9)


def test_eop_interpolates_linearly_between_nodes(eop):
    m0 = 58000.0
    a, b = _file_row(m0), _file_row(m0 + 1)
    t = np.array([int(round((m0 + 0.25 - T.MJD_UNIX_EPOCH) * 86400)) * T.NS_PER_S])
    assert eop.ut1_minus_utc_s(t)[0] == pytest.approx(0.75 * a[2] + 0.25 * b[2], abs=1e-9)
    x, _ = eop.polar_motion_rad(t)
    assert x[0] * 648000 / np.pi == pytest.approx(0.75 * a[0] + 0.25 * b[0], abs=1e-9)


def test_eop_interpolation_across_a_leap_second_is_continuous_in_ut1(eop):
    # UT1-UTC jumps by +1 s at 2017-01-01 in the file; UT1 itself must not jump.
    t = np.array([ns("2016-12-31T23:59:59.999"), ns("2017-01-01T00:00:00")])
    dut1 = eop.ut1_minus_utc_s(t)
    ut1_s = t / 1e9 + dut1  # POSIX seconds skip 23:59:60; UT1 = UTC + (UT1-UTC) counts it
    assert dut1[1] - dut1[0] == pytest.approx(1.0, abs=1e-3)
    assert ut1_s[1] - ut1_s[0] == pytest.approx(1.001, abs=1e-4)  # 1 ms of UTC + the leap second
    # halfway through 2016-12-31 the value is the UT1-TAI mean, not the mean of -0.41 and +0.59
    noon = np.array([ns("2016-12-31T12:00:00")])
    a, b = _file_row(57753.0)[2], _file_row(57754.0)[2]
    assert eop.ut1_minus_utc_s(noon)[0] == pytest.approx(0.5 * (a + b - 1.0), abs=1e-9)


def test_eop_outside_table_and_predictions(eop):
    with pytest.raises(EOPError, match="outside the EOP table"):
        eop.ut1_minus_utc_s(np.array([ns("1972-06-01")]))
    last = int(round((eop.node_mjd_utc[-1] - T.MJD_UNIX_EPOCH) * 86400)) * T.NS_PER_S
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", T.LeapSecondTableExpiredWarning)
        assert eop.is_predicted(np.array([last]))[0]
    assert not eop.is_predicted(np.array([ns("2010-01-01")]))[0]
    assert eop.source.endswith("finals2000A.all")


def test_broken_eop_file_names_line_and_column(tmp_path):
    lines = T.default_eop_path().read_text().splitlines()[:5]
    bad = list(lines)
    bad[2] = bad[2][:60] + "x.xxxxx" + bad[2][67:]
    p = tmp_path / "finals2000A.bad"
    p.write_text("\n".join(bad) + "\n")
    with pytest.raises(EOPError, match=r"finals2000A.bad:3:59: field dut1_a"):
        T.load_eop(p)
    p.write_text("\n".join(lines[:2] + ["73 1 4 41686.00 I  0.1"]) + "\n")
    with pytest.raises(EOPError, match=r"finals2000A.bad:3:.*too short"):
        T.load_eop(p)
    p.write_text("")
    with pytest.raises(EOPError, match="empty"):
        T.load_eop(p)
