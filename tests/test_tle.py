"""Tests of recon.io.tle: TLE/OMM parsing, checks and writing.

References from outside the project
- Vallado, Crawford, Hujsak & Kelso (2006), AIAA 2006-6753: the SGP4 verification element sets
  ``SGP4-VER.TLE`` as shipped inside the ``sgp4`` wheel (python-sgp4 2.x). Its lines carry
  start/stop/step columns after column 69, which are cut off here as sgp4's own
  ``test_tle_export`` does. sgp4's tests.py documents that 33333, 33334 and 33335 fail their
  checksums on purpose, and which exported lines differ from the originals.
- sgp4's own parser ``Satrec.twoline2rv`` and writer ``sgp4.exporter.export_tle`` (independent
  implementations of the same format) are the oracles for field values and formatting.
- CelesTrak element sets copied from sgp4's tests.py: MARIO (55123) as TLE, OMM XML and OMM CSV
  from ``celestrak.org/NORAD/elements/gp.php?CATNR=55123&FORMAT=...`` (same snapshot) and
  VANGUARD 1 (00005) from ``celestrak.com/satcat/tle.php?CATNR=5``. ``mario.json`` carries the
  same values in CelesTrak's JSON layout (FORMAT=JSON: the CSV keys, numbers as JSON numbers).
- ``goes9.kvn``: the OMM KVN example of CCSDS 502.0-B-3 (ODM Blue Book), as shipped in Orekit's
  test resources (``src/test/resources/ccsds/odm/omm/OMMExample1.txt``).
- ``iss_two_epochs.3le``: two published ISS (ZARYA) sets of December 2019 (their checksums
  verify, which shows they were copied intact).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import sgp4
from hypothesis import given, settings
from hypothesis import strategies as st
from sgp4 import alpha5 as sgp4_alpha5
from sgp4.api import Satrec
from sgp4.exporter import export_tle

from recon.errors import InputError, TLEFormatError
from recon.io.tle import (
    NS_PER_DAY,
    format_3le,
    format_tle,
    from_alpha5,
    parse_tle_text,
    read_elements,
    tle_checksum,
    to_alpha5,
)

DATA = Path(__file__).parent / "data"
GOOD = DATA / "tle"
BAD = DATA / "bad" / "tle"
SGP4_DIR = Path(sgp4.__file__).parent
XPDOTP = 1440.0 / (2.0 * math.pi)

# sgp4 tests.py, test_tle_export: "33333: Checksum error as expected on both lines; 33334 ...
# on line 1; 33335 ... on line 1" (33333's line 1 is checked first, so line 1 is reported)
VALLADO_BAD_CHECKSUM = {33333, 33334, 33335}


def vallado_pairs() -> list[tuple[str, str]]:
    lines = (SGP4_DIR / "SGP4-VER.TLE").read_text().splitlines()
    out, it = [], iter(lines)
    for line in it:
        if line.startswith("1 "):
            out.append((line[:69], next(it)[:69]))
    return out


VALLADO = vallado_pairs()


def _satnum(pair):
    return from_alpha5(pair[0][2:7])


def test_vallado_file_has_all_33_cases():
    assert len(VALLADO) == 33


@pytest.mark.parametrize("l1,l2", VALLADO, ids=[f"{_satnum(p)}" for p in VALLADO])
def test_parser_agrees_with_sgp4_on_vallado_sets(l1, l2):
    n = _satnum((l1, l2))
    if n in VALLADO_BAD_CHECKSUM:
        with pytest.raises(TLEFormatError, match=r"checksum of line 1 is \d but the line's digits sum to \d"):
            parse_tle_text(f"{l1}\n{l2}\n")
        s = parse_tle_text(f"{l1}\n{l2}\n", verify_checksum=False)[0]
    else:
        s = parse_tle_text(f"{l1}\n{l2}\n")[0]
    ref = Satrec.twoline2rv(l1, l2)
    assert s.norad_id == ref.satnum
    # epoch: sgp4's two-part JD (UTC) vs our exact ns; 1 us = far below the 864 us field step
    ref_ns = ((ref.jdsatepoch - 2440587.5) + ref.jdsatepochF) * NS_PER_DAY
    assert abs(s.epoch_ns - ref_ns) < 1e3
    assert s.inclination_deg == pytest.approx(math.degrees(ref.inclo), abs=1e-12)
    assert s.raan_deg == pytest.approx(math.degrees(ref.nodeo), abs=1e-12)
    assert s.argp_deg == pytest.approx(math.degrees(ref.argpo), abs=1e-12)
    assert s.mean_anomaly_deg == pytest.approx(math.degrees(ref.mo), abs=1e-12)
    assert s.eccentricity == pytest.approx(ref.ecco, abs=1e-15)
    assert s.mean_motion_rev_per_day == pytest.approx(ref.no_kozai * XPDOTP, rel=1e-14)
    assert s.bstar == pytest.approx(ref.bstar, rel=1e-12, abs=1e-20)
    assert s.mean_motion_dot == pytest.approx(ref.ndot * XPDOTP * 1440.0, rel=1e-12, abs=1e-20)
    assert s.mean_motion_ddot == pytest.approx(ref.nddot * XPDOTP * 1440.0**2, rel=1e-12, abs=1e-20)
    assert s.rev_number == ref.revnum
    assert s.element_number == ref.elnum
    assert s.classification == ref.classification
    assert s.intl_designator == ref.intldesg.strip()
    # 11801 leaves the ephemeris type blank (sgp4 tests.py: "Non-standard"), read as 0
    assert s.ephemeris_type == (0 if n == 11801 else int(ref.ephtype))


@pytest.mark.parametrize("l1,l2", VALLADO, ids=[f"{_satnum(p)}" for p in VALLADO])
def test_format_tle_matches_sgp4_exporter_and_round_trips(l1, l2):
    s = parse_tle_text(f"{l1}\n{l2}\n", verify_checksum=False)[0]
    a, b = format_tle(
        s.name, s.norad_id, s.epoch_ns, s.inclination_deg, s.raan_deg, s.eccentricity, s.argp_deg,
        s.mean_anomaly_deg, s.mean_motion_rev_per_day, s.bstar, s.rev_number,
        mean_motion_dot=s.mean_motion_dot, mean_motion_ddot=s.mean_motion_ddot,
        classification=s.classification, intl_designator=s.intl_designator,
        element_number=s.element_number, ephemeris_type=s.ephemeris_type,
    )
    e1, e2 = export_tle(Satrec.twoline2rv(l1, l2))
    assert (a, b) == (e1, e2)  # digit for digit with sgp4's independent writer
    # sgp4 tests.py lists the sets whose exported line differs from the original: zero-exponent
    # sign (25954, 29141), deliberate checksum errors (3333x), blank ephemeris type (11801)
    n = s.norad_id
    if n not in {25954, 29141, 33333, 33334, 33335, 11801}:
        assert a == l1
    if n not in {33333, 33335}:
        assert b == l2
    assert tle_checksum(a) == int(a[68]) and tle_checksum(b) == int(b[68])
    back = parse_tle_text(f"{a}\n{b}\n")[0]
    ref = Satrec.twoline2rv(l1, l2)
    new = Satrec.twoline2rv(a, b)
    for attr in ("satnum", "jdsatepoch", "jdsatepochF", "inclo", "nodeo", "ecco", "argpo", "mo",
                 "no_kozai", "bstar", "ndot", "nddot", "revnum"):
        assert getattr(new, attr) == pytest.approx(getattr(ref, attr), rel=1e-12, abs=1e-18), attr
    assert back.epoch_ns == s.epoch_ns


@settings(max_examples=150, deadline=None)
@given(
    norad=st.integers(0, 339999),
    epoch_s=st.integers(int(-12 * 365.25 * 86400), int(86 * 365.25 * 86400)),  # 1958..2055
    sub_ns=st.integers(0, 10**9 - 1),
    inc=st.floats(0.0, 180.0),
    raan=st.floats(-720.0, 720.0),
    ecc=st.floats(0.0, 0.99),
    argp=st.floats(0.0, 359.9999),
    ma=st.floats(0.0, 359.9999),
    n=st.floats(0.05, 17.0),
    bstar=st.floats(-0.5, 0.5),
    ndot=st.floats(-0.01, 0.01),
    rev=st.integers(0, 10**6),
)
def test_format_then_parse_property(norad, epoch_s, sub_ns, inc, raan, ecc, argp, ma, n, bstar, ndot, rev):
    t_ns = epoch_s * 10**9 + sub_ns
    l1, l2 = format_tle("SAT", norad, t_ns, inc, raan, ecc, argp, ma, n, bstar, rev, mean_motion_dot=ndot)
    s = parse_tle_text(f"{l1}\n{l2}\n")[0]  # checksums and layout verified by our own parser
    Satrec.twoline2rv(l1, l2)  # and accepted by sgp4's
    assert len(l1) == len(l2) == 69
    assert s.norad_id == norad
    assert abs(s.epoch_ns - t_ns) <= 432_000  # half of the 1e-8 day field step (0.864 ms)
    assert s.inclination_deg == pytest.approx(inc, abs=5.1e-5)
    d_raan = (s.raan_deg - raan + 180.0) % 360.0 - 180.0
    assert abs(d_raan) <= 5.1e-5
    assert s.eccentricity == pytest.approx(ecc, abs=5.1e-8)
    assert s.mean_motion_rev_per_day == pytest.approx(n, abs=5.1e-9)
    assert s.bstar == pytest.approx(bstar, rel=5.1e-5, abs=1e-10)
    assert s.mean_motion_dot == pytest.approx(ndot, abs=5.1e-9)
    assert s.rev_number == rev % 100000


@given(st.integers(0, 339999))
def test_alpha5_matches_sgp4(n):
    assert to_alpha5(n) == sgp4_alpha5.to_alpha5(n)
    assert from_alpha5(to_alpha5(n)) == n


def test_alpha5_catalogue_number_parsed_like_sgp4():
    l1, l2 = VALLADO[0]
    a1 = l1[:2] + "T0005" + l1[7:]
    a2 = l2[:2] + "T0005" + l2[7:]
    a1, a2 = a1[:68] + str(tle_checksum(a1)), a2[:68] + str(tle_checksum(a2))
    s = parse_tle_text(f"{a1}\n{a2}\n")[0]
    assert s.norad_id == 270005 == Satrec.twoline2rv(a1, a2).satnum
    assert format_tle("", 270005, s.epoch_ns, s.inclination_deg, s.raan_deg, s.eccentricity,
                      s.argp_deg, s.mean_anomaly_deg, s.mean_motion_rev_per_day, s.bstar,
                      s.rev_number, mean_motion_dot=s.mean_motion_dot, classification="U",
                      intl_designator=s.intl_designator, element_number=s.element_number)[1] == a2


def test_epoch_is_exact():
    # Vallado case 00005: "00179.78495062" = 2000 + 178.78495062 days = 2000-06-27T18:50:19.733568
    s = parse_tle_text("\n".join(VALLADO[0]))[0]
    assert s.epoch_iso == "2000-06-27T18:50:19.733568000Z"


def test_three_line_sets_blank_lines_trailing_whitespace_and_zero_name_form():
    sets = read_elements(GOOD / "iss_two_epochs.3le")
    assert [s.name for s in sets] == ["ISS (ZARYA)", "ISS (ZARYA)"]
    assert [s.norad_id for s in sets] == [25544, 25544]
    assert [s.epoch_iso[:19] for s in sets] == ["2019-12-09T16:38:29", "2019-12-30T21:43:58"]
    assert sets[0].source.endswith("iss_two_epochs.3le:1")
    assert sets[1].line1.endswith("9992")  # trailing blanks stripped


def test_sets_sorted_by_epoch_and_duplicates_dropped():
    text = (GOOD / "iss_two_epochs.3le").read_text()
    blocks = text.strip().split("\n\n")
    sets = read_elements(blocks[1] + "\n" + blocks[0] + "\n" + blocks[1] + "\n")
    assert len(sets) == 2
    assert sets[0].epoch_ns < sets[1].epoch_ns


def test_two_line_text_without_names():
    text = "\n".join(VALLADO[2]) + "\n"
    (s,) = read_elements(text)
    assert s.name == "" and s.norad_id == 6251


# --------------------------------------------------------------------------------------------
# broken inputs: each names the file, line and column, shows the line and a caret, says a fix
# --------------------------------------------------------------------------------------------

BROKEN = [
    ("checksum.tle", 3, 69, "checksum of line 2 is 9 but the line's digits sum to 0 mod 10", "set column 69 to 0"),
    ("column_shift.tle", 3, 11, "column 11 of line 2 is '.', expected a digit (inclination", "inserted or deleted before column 11"),
    ("satnum_mismatch.tle", 3, 3, "satellite number '00006' in line 2 does not match '00005' in line 1", "same satellite"),
    ("truncated.tle", 2, 61, "line 1 is truncated: 60 characters, a TLE line has 69", "restore the missing columns"),
    ("bad_epoch.tle", 2, 21, "epoch day of year 400.20333880 is not a day of 2020", "YYDDD.DDDDDDDD"),
    ("not_a_tle.txt", 1, 1, "does not look like a TLE file", "CCSDS OMM"),
    ("missing_line2.tle", 2, 1, "is not followed by its line 2; found end of file", "followed directly"),
    ("letter_o.tle", 3, 54, "column 54 of line 2 is 'O', expected a digit (mean motion", "fixed layout"),
]


@pytest.mark.parametrize("name,line,col,what,fix", BROKEN, ids=[b[0] for b in BROKEN])
def test_broken_fixture_message(name, line, col, what, fix):
    path = BAD / name
    with pytest.raises(TLEFormatError) as ei:
        read_elements(path)
    msg = str(ei.value)
    head, shown, caret = msg.splitlines()[:3]
    assert head.startswith(f"{path}:{line}:{col}: ")
    assert what in head
    assert fix in msg
    file_line = path.read_text().splitlines()[line - 1].rstrip()
    assert shown.strip() == file_line.strip()
    # the caret sits under the named column of the shown line
    assert caret.index("^") - shown.index(file_line[:1]) == col - 1


def test_two_satellites_need_a_norad_id():
    path = BAD / "two_satellites.tle"
    with pytest.raises(TLEFormatError, match=r"element sets of 2 satellites: 5 \(1 sets\), 55123 \(1 sets\)"):
        read_elements(path)
    (s,) = read_elements(path, norad_id=55123)
    assert s.name == "MARIO"
    with pytest.raises(TLEFormatError, match=r"no element set for NORAD 999"):
        read_elements(path, norad_id=999)


def test_omm_missing_field_named():
    with pytest.raises(TLEFormatError, match=r"omm_missing_mean_motion.json: OMM record 1: missing MEAN_MOTION"):
        read_elements(BAD / "omm_missing_mean_motion.json")


def test_missing_binary_and_empty_files(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        read_elements(tmp_path / "nope.tle")
    b = tmp_path / "x.parquet"
    b.write_bytes(b"PAR1\x00\xff\xfe\x15")
    with pytest.raises(TLEFormatError, match="not a text file"):
        read_elements(b)
    e = tmp_path / "empty.tle"
    e.write_text("\n  \n")
    with pytest.raises(TLEFormatError, match="empty"):
        read_elements(e)


def test_line2_before_line1_and_name_without_set():
    l1, l2 = VALLADO[0]
    with pytest.raises(TLEFormatError, match=r"<text>:1:1: line 2 without a preceding line 1"):
        read_elements(f"{l2}\n{l1}\n")
    with pytest.raises(TLEFormatError, match=r"<text>:2:1: expected line 1 of an element set after the name line 'A'"):
        read_elements(f"A\nB\n{l1}\n{l2}\n")


def test_angle_out_of_range_is_rejected():
    l1, l2 = VALLADO[0]
    bad = l2[:8] + "181.0000" + l2[16:]
    bad = bad[:68] + str(tle_checksum(bad))
    with pytest.raises(TLEFormatError, match=r":2:9: inclination 181.0 deg is outside 0-180"):
        read_elements(f"{l1}\n{bad}\n")


# --------------------------------------------------------------------------------------------
# OMM
# --------------------------------------------------------------------------------------------

SATREC_ATTRS = ("satnum", "epochyr", "epochdays", "jdsatepoch", "jdsatepochF", "inclo", "nodeo",
                "ecco", "argpo", "mo", "no_kozai", "bstar", "ndot", "nddot", "revnum", "elnum",
                "classification", "intldesg", "ephtype")


@pytest.mark.parametrize("fname", ["mario.xml", "mario.csv", "mario.json"])
def test_celestrak_omm_equals_its_tle(fname):
    (tle,) = read_elements(GOOD / "mario.3le")
    (omm,) = read_elements(GOOD / fname)
    assert (omm.name, omm.norad_id, omm.rev_number, omm.element_number) == ("MARIO", 55123, 1839, 999)
    assert omm.epoch_ns == tle.epoch_ns
    # the lines synthesised from the OMM are CelesTrak's published TLE, character for character
    assert (omm.line1, omm.line2) == (tle.line1, tle.line2)
    for attr in SATREC_ATTRS:  # as sgp4's own assert_satellites_match (tests.py)
        a, b = getattr(omm.satrec, attr), getattr(tle.satrec, attr)
        if isinstance(a, float):
            assert a == pytest.approx(b, rel=1e-13, abs=1e-16), attr
        else:
            assert a == b, attr
    jd = np.array([tle.satrec.jdsatepoch + k / 4.0 for k in range(9)])
    fr = np.full(9, tle.satrec.jdsatepochF)
    _, r1, _ = omm.satrec.sgp4_array(jd, fr)
    _, r2, _ = tle.satrec.sgp4_array(jd, fr)
    assert np.max(np.abs(r1 - r2)) < 1e-6  # km


def test_ccsds_kvn_example_goes9():
    (s,) = read_elements(GOOD / "goes9.kvn")
    assert (s.name, s.norad_id, s.rev_number, s.element_number) == ("GOES 9", 23581, 4316, 925)
    assert s.epoch_iso == "2007-03-05T10:34:41.426400000Z"  # 2007-064 = 5 March
    assert s.intl_designator == "1995-025A"
    assert s.line1 == "1 23581U 95025A   07064.44075725 -.00000113  00000-0  10000-3 0  9250"
    assert s.line2 == "2 23581   3.0539  81.7939 0005013 249.2363 150.1602  1.00273272 43169"
    # OMM (full-precision epoch) and its TLE (epoch rounded to 1e-8 day) agree to metres
    tle = Satrec.twoline2rv(s.line1, s.line2)
    jd = np.array([tle.jdsatepoch + k / 8.0 for k in range(9)])
    fr = np.full(9, tle.jdsatepochF)
    _, r1, _ = s.satrec.sgp4_array(jd, fr)
    _, r2, _ = tle.sgp4_array(jd, fr)
    # 0.43 ms epoch rounding x 3.07 km/s (GEO) = 1.3 m
    assert np.max(np.linalg.norm(r1 - r2, axis=1)) < 2e-3


def test_omm_other_theory_rejected(tmp_path):
    text = (GOOD / "goes9.kvn").read_text().replace("SGP/SGP4", "SGP4-XP")
    with pytest.raises(TLEFormatError, match=r"MEAN_ELEMENT_THEORY is 'SGP4-XP'"):
        read_elements(text)


def test_omm_bad_number_and_bad_epoch():
    text = (GOOD / "goes9.kvn").read_text()
    with pytest.raises(TLEFormatError, match=r"MEAN_MOTION = 'x1.0' is not a number"):
        read_elements(text.replace("1.00273272", "x1.0"))
    with pytest.raises(TLEFormatError, match=r"EPOCH '2007-400T10:34:41.4264' is not an ISO 8601"):
        read_elements(text.replace("2007-064T", "2007-400T"))


def test_format_3le_and_format_errors():
    l1, l2 = VALLADO[0]
    s = parse_tle_text(f"{l1}\n{l2}\n")[0]
    args = ("VANGUARD 1", 5, s.epoch_ns, s.inclination_deg, s.raan_deg, s.eccentricity, s.argp_deg,
            s.mean_anomaly_deg, s.mean_motion_rev_per_day, s.bstar, s.rev_number)
    text = format_3le(*args, mean_motion_dot=s.mean_motion_dot, intl_designator="58002B", element_number=475)
    (back,) = read_elements(text)
    assert back.name == "VANGUARD 1" and back.line1 == l1 and back.line2 == l2
    with pytest.raises(InputError, match="eccentricity"):
        format_tle("X", 5, s.epoch_ns, 10.0, 0.0, 1.2, 0.0, 0.0, 15.0, 0.0, 1)
    with pytest.raises(InputError, match="inclination"):
        format_tle("X", 5, s.epoch_ns, 190.0, 0.0, 0.1, 0.0, 0.0, 15.0, 0.0, 1)
    with pytest.raises(InputError, match="two-digit year covers 1957-2056"):
        format_tle("X", 5, 3_000_000_000 * 10**9, 10.0, 0.0, 0.1, 0.0, 0.0, 15.0, 0.0, 1)
    with pytest.raises(InputError, match="339999"):
        format_tle("X", 340000, s.epoch_ns, 10.0, 0.0, 0.1, 0.0, 0.0, 15.0, 0.0, 1)
    with pytest.raises(InputError, match="24 characters"):
        format_tle("X" * 30, 5, s.epoch_ns, 10.0, 0.0, 0.1, 0.0, 0.0, 15.0, 0.0, 1)


def test_epoch_rounding_carries_into_next_year():
    # 2019-12-31T23:59:59.9999 rounds to day 366.00000000 of 2019 -> 20001.00000000
    t = (np.datetime64("2020-01-01T00:00:00", "ns").astype(np.int64)) - 100_000
    l1, _ = format_tle("", 1, int(t), 10.0, 0.0, 0.1, 0.0, 0.0, 15.0, 0.0, 1)
    assert l1[18:32] == "20001.00000000"
