"""Element sets: two-/three-line element sets (TLE) and CCSDS OMM, read and written.

Formats
- TLE as Space-Track and CelesTrak publish it (Space-Track "Basic Description of the Two Line
  Element Set Format"; Vallado, Crawford, Hujsak & Kelso, "Revisiting Spacetrack Report #3",
  AIAA 2006-6753): two 69-column lines, optionally preceded by a name line (``NAME`` or
  ``0 NAME``). Every column of both lines is checked against the fixed layout, the mod-10
  checksum in column 69 is verified (digits count their value, ``-`` counts 1, everything else
  0), the satellite numbers of the two lines must agree, and the epoch must be a real date.
  Alpha-5 catalogue numbers (``A0001`` = 100001; letters I and O unused) are accepted.
- CCSDS OMM (CCSDS 502.0-B-3) in XML, KVN and JSON -- the three forms CelesTrak serves -- and
  CelesTrak's OMM CSV. Only ``MEAN_ELEMENT_THEORY = SGP4`` elements are accepted.

Every problem raises :class:`recon.errors.TLEFormatError` whose message names the file and line,
shows the offending line with a caret under the bad column, and says how to fix it.

The SGP4 state (``satrec``) of a TLE comes from sgp4's own ``Satrec.twoline2rv`` (WGS-72,
improved mode) once the lines have passed the checks; for an OMM it comes from
``Satrec.sgp4init`` with the full-precision OMM values (as ``sgp4.omm.initialize`` does), and
``line1``/``line2`` are synthesised with :func:`format_tle` for display and provenance.
"""

from __future__ import annotations

import csv
import datetime as _dt
import io
import json
import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from sgp4.api import WGS72, Satrec

from ..errors import InputError, TLEFormatError, where

__all__ = [
    "ElementSet",
    "read_elements",
    "parse_tle_text",
    "select_satellite",
    "format_tle",
    "format_3le",
    "tle_checksum",
    "from_alpha5",
    "to_alpha5",
]

NS_PER_S = 1_000_000_000
NS_PER_DAY = 86_400 * NS_PER_S
_EPOCH_1949_NS = (_dt.date(1949, 12, 31).toordinal() - _dt.date(1970, 1, 1).toordinal()) * NS_PER_DAY
_XPDOTP = 1440.0 / (2.0 * math.pi)  # rev/day -> rad/min, as in SGP4's twoline2rv
_DEG = math.pi / 180.0


@dataclass(frozen=True, eq=False)
class ElementSet:
    """One SGP4 mean element set of one satellite at one epoch.

    Angles in degrees, mean motion in rev/day, ``mean_motion_dot`` is the TLE field ndot/2 in
    rev/day^2 and ``mean_motion_ddot`` the field nddot/6 in rev/day^3 (the OMM quantities of the
    same names), ``bstar`` in 1/earth radii. ``epoch_ns`` is UTC int64 ns since 1970 (TLE epochs
    have 1e-8 day = 0.864 ms resolution). ``satrec`` is the initialised ``sgp4.api.Satrec``.
    ``source`` says where it was read (``file:line``) for messages and provenance.
    """

    name: str
    norad_id: int
    epoch_ns: int
    line1: str
    line2: str
    rev_number: int
    mean_motion_rev_per_day: float
    satrec: Satrec = field(repr=False)
    inclination_deg: float = 0.0
    raan_deg: float = 0.0
    eccentricity: float = 0.0
    argp_deg: float = 0.0
    mean_anomaly_deg: float = 0.0
    bstar: float = 0.0
    mean_motion_dot: float = 0.0
    mean_motion_ddot: float = 0.0
    classification: str = "U"
    intl_designator: str = ""
    element_number: int = 0
    ephemeris_type: int = 0
    source: str = ""

    @property
    def epoch_iso(self) -> str:
        """The epoch as ISO 8601 UTC with microseconds and ``Z``."""
        return _ns_to_iso(self.epoch_ns)

    @property
    def period_min(self) -> float:
        """Mean (Kozai) orbital period in minutes."""
        return 1440.0 / self.mean_motion_rev_per_day


# --------------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------------


def tle_checksum(line: str) -> int:
    """The TLE mod-10 checksum of columns 1-68: digits count their value, '-' counts 1."""
    return sum(int(c) if c.isdigit() else (1 if c == "-" else 0) for c in line[:68]) % 10


_ALPHA5_LETTERS = "ABCDEFGHJKLMNPQRSTUVWXYZ"  # I and O are not used (Space-Track alpha-5)


def from_alpha5(s: str) -> int:
    """Catalogue number of a 5-character (possibly alpha-5) field: ``'A0001'`` -> 100001."""
    s = s.strip()
    if s and s[0].isalpha():
        return (10 + _ALPHA5_LETTERS.index(s[0])) * 10000 + int(s[1:])
    return int(s)


def to_alpha5(n: int) -> str:
    """5-character catalogue field for ``0 <= n <= 339999`` (alpha-5 above 99999)."""
    if not 0 <= n <= 339999:
        raise InputError(
            f"NORAD catalogue number {n} cannot be written in a TLE: the 5-column field holds "
            "0-99999, or up to 339999 in alpha-5 form"
        )
    if n < 100000:
        return f"{n:05d}"
    hi, lo = divmod(n, 10000)
    return f"{_ALPHA5_LETTERS[hi - 10]}{lo:04d}"


def _ns_to_iso(t_ns: int) -> str:
    s, ns = divmod(int(t_ns), NS_PER_S)
    d = _dt.datetime(1970, 1, 1) + _dt.timedelta(seconds=s)
    return d.strftime("%Y-%m-%dT%H:%M:%S") + f".{ns:09d}Z"


def _year_start_ns(year: int) -> int:
    return (_dt.date(year, 1, 1).toordinal() - _dt.date(1970, 1, 1).toordinal()) * NS_PER_DAY


def _days_in_year(year: int) -> int:
    return 366 if (year % 4 == 0 and year % 100 != 0) or year % 400 == 0 else 365


def _decimal_to_ns(digits: str, unit_ns: int) -> int:
    """Round ``0.<digits> * unit_ns`` to an integer, exactly (no float)."""
    if not digits:
        return 0
    den = 10 ** len(digits)
    return (2 * int(digits) * unit_ns + den) // (2 * den)


def _caret_message(src: str, lineno: int | None, col: int | None, line: str | None,
                   what: str, fix: str) -> str:
    """``file:line:col: what`` / the line / a caret under ``col`` / how to fix it."""
    head = f"{where(src, lineno, col)}: {what}"
    if line is None:
        return f"{head}\n  {fix}"
    shown = line.replace("\t", " ")  # keep the caret under the right column
    caret = " " * (max(col or 1, 1) - 1) + "^"
    return f"{head}\n    {shown}\n    {caret}\n  {fix}"


# --------------------------------------------------------------------------------------------
# TLE layout
# --------------------------------------------------------------------------------------------

_D = "0123456789"
_SD = " " + _D
_SIGN = " +-"
_ALPHA = "ABCDEFGHIJKLMNOPQRSTUVWXYZ"


class _Field:
    __slots__ = ("name", "start", "stop", "layout", "allowed")

    def __init__(self, name: str, start: int, stop: int, layout: str, allowed: Sequence[str]):
        self.name, self.start, self.stop, self.layout = name, start, stop, layout
        self.allowed = list(allowed)  # one string of allowed characters per column
        if len(self.allowed) != stop - start + 1:  # pragma: no cover - table consistency
            raise RuntimeError(f"bad TLE field table for {name}")


def _f(name: str, start: int, stop: int, layout: str, *allowed: str) -> _Field:
    return _Field(name, start, stop, layout, allowed)


def _exp_field(name: str, start: int) -> _Field:
    # e.g. " 28098-4" = +0.28098e-4: sign, five mantissa digits, exponent sign and digit
    return _f(name, start, start + 7, "SNNNNNSN", _SIGN, _D, _D, _D, _D, _D, _SIGN, _D)


_SATNUM_FIRST = _SD + _ALPHA5_LETTERS

_LINE1_FIELDS = [
    _f("line number", 1, 1, "1", "1"),
    _f("blank", 2, 2, " ", " "),
    _f("satellite catalogue number", 3, 7, "NNNNN", _SATNUM_FIRST, _SD, _SD, _SD, _D),
    _f("classification", 8, 8, "U, C or S", "UCS"),
    _f("blank", 9, 9, " ", " "),
    _f("international designator", 10, 17, "YYNNNPPP", *([_SD + _ALPHA] * 8)),
    _f("blank", 18, 18, " ", " "),
    _f("epoch year", 19, 20, "YY", _D, _D),
    _f("epoch day of year", 21, 32, "DDD.DDDDDDDD", _SD, _SD, _D, ".", *([_D] * 8)),
    _f("blank", 33, 33, " ", " "),
    _f("first derivative of mean motion / 2", 34, 43, "S.NNNNNNNN", _SIGN, ".", *([_D] * 8)),
    _f("blank", 44, 44, " ", " "),
    _exp_field("second derivative of mean motion / 6", 45),
    _f("blank", 53, 53, " ", " "),
    _exp_field("BSTAR drag term", 54),
    _f("blank", 62, 62, " ", " "),
    _f("ephemeris type", 63, 63, "N", _SD),
    _f("blank", 64, 64, " ", " "),
    _f("element set number", 65, 68, "NNNN", _SD, _SD, _SD, _D),
    _f("checksum", 69, 69, "N", _D),
]

_ANGLE = (_SD, _SD, _D, ".", _D, _D, _D, _D)
_LINE2_FIELDS = [
    _f("line number", 1, 1, "2", "2"),
    _f("blank", 2, 2, " ", " "),
    _f("satellite catalogue number", 3, 7, "NNNNN", _SATNUM_FIRST, _SD, _SD, _SD, _D),
    _f("blank", 8, 8, " ", " "),
    _f("inclination (deg)", 9, 16, "NNN.NNNN", *_ANGLE),
    _f("blank", 17, 17, " ", " "),
    _f("right ascension of the ascending node (deg)", 18, 25, "NNN.NNNN", *_ANGLE),
    _f("blank", 26, 26, " ", " "),
    _f("eccentricity (decimal point assumed)", 27, 33, "NNNNNNN", *([_D] * 7)),
    _f("blank", 34, 34, " ", " "),
    _f("argument of perigee (deg)", 35, 42, "NNN.NNNN", *_ANGLE),
    _f("blank", 43, 43, " ", " "),
    _f("mean anomaly (deg)", 44, 51, "NNN.NNNN", *_ANGLE),
    _f("blank", 52, 52, " ", " "),
    _f("mean motion (rev/day)", 53, 63, "NN.NNNNNNNN", _SD, _D, ".", *([_D] * 8)),
    _f("revolution number at epoch", 64, 68, "NNNNN", _SD, _SD, _SD, _SD, _D),
    _f("checksum", 69, 69, "N", _D),
]

_TEMPLATE = {
    1: "1 NNNNNC NNNNNAAA NNNNN.NNNNNNNN +.NNNNNNNN +NNNNN-N +NNNNN-N N NNNNN",
    2: "2 NNNNN NNN.NNNN NNN.NNNN NNNNNNN NNN.NNNN NNN.NNNN NN.NNNNNNNNNNNNNN",
}


class _LineError(Exception):
    def __init__(self, col: int, what: str, fix: str):
        super().__init__(what)
        self.col, self.what, self.fix = col, what, fix


def _describe(c: str) -> str:
    return "a space" if c == " " else ("a tab" if c == "\t" else repr(c))


def _expect(allowed: str) -> str:
    if allowed == " ":
        return "a space"
    if allowed == _D:
        return "a digit"
    if allowed == _SD:
        return "a digit or a space"
    if allowed == _SIGN:
        return "a sign (' ', '+' or '-')"
    if len(allowed) == 1:
        return repr(allowed)
    if allowed == _SATNUM_FIRST:
        return "a digit, a space or an alpha-5 letter"
    return "one of " + repr(allowed)


def _check_layout(line: str, number: int) -> None:
    """Raise :class:`_LineError` at the first column that breaks the fixed TLE layout."""
    n = len(line)
    if n < 69:
        raise _LineError(
            n + 1,
            f"line {number} is truncated: {n} characters, a TLE line has 69",
            "restore the missing columns (a copy/paste may have cut the line, or the checksum "
            "digit in column 69 is missing)",
        )
    if n > 69:
        raise _LineError(
            70,
            f"line {number} has {n} characters, a TLE line has exactly 69",
            "remove the extra text after the checksum in column 69",
        )
    for f in _LINE1_FIELDS if number == 1 else _LINE2_FIELDS:
        for k, allowed in enumerate(f.allowed):
            col = f.start + k
            c = line[col - 1]
            if c not in allowed:
                shifted = ""
                if f.name != "line number":
                    shifted = (
                        "; if the values look right but sit one column off, a character was "
                        f"inserted or deleted before column {col}"
                    )
                raise _LineError(
                    col,
                    f"column {col} of line {number} is {_describe(c)}, expected {_expect(allowed)} "
                    f"({f.name}, columns {f.start}-{f.stop}, layout {f.layout!r})",
                    f"line {number} must follow the fixed layout {_TEMPLATE[number]!r}" + shifted,
                )


def _field(line: str, start: int, stop: int) -> str:
    return line[start - 1: stop]


def _int_field(line: str, start: int, stop: int, name: str) -> int:
    s = _field(line, start, stop).strip()
    if not s:
        return 0
    if not s.isdigit():
        raise _LineError(start, f"{name} {_field(line, start, stop)!r} is not a number",
                         f"write the {name} right-aligned in columns {start}-{stop}")
    return int(s)


def _exp_value(s: str) -> float:
    """Value of an 8-column ``SNNNNNSN`` field: mantissa 0.NNNNN times 10**(SN)."""
    sign = -1.0 if s[0] == "-" else 1.0
    return sign * float("0." + s[1:6]) * 10.0 ** int(s[6:8].replace(" ", "+"))


def _parse_pair(l1: str, l2: str) -> dict[str, Any]:
    """Check layout, checksums and pairing of two TLE lines; return their fields.

    Raises ``_LineError`` (with ``which`` set to 1 or 2) on the first problem.
    """
    for number, line in ((1, l1), (2, l2)):
        try:
            _check_layout(line, number)
            cs = tle_checksum(line)
            given = int(line[68])
            if cs != given:
                raise _LineError(
                    69,
                    f"checksum of line {number} is {given} but the line's digits sum to {cs} "
                    "mod 10 (each '-' counts 1)",
                    "a character in columns 1-68 was changed or the line was edited by hand: "
                    f"re-fetch the element set, or if you know the data are right set column 69 "
                    f"to {cs}",
                )
        except _LineError as e:
            e.which = number  # type: ignore[attr-defined]
            raise
    out: dict[str, Any] = {}
    try:
        s1, s2 = _field(l1, 3, 7), _field(l2, 3, 7)
        line_no = 1
        try:
            out["norad_id"] = from_alpha5(s1)
        except ValueError:
            raise _LineError(3, f"satellite number {s1!r} is not a number",
                             "write the catalogue number as 5 digits (alpha-5: letter + 4 digits)")
        line_no = 2
        try:
            n2 = from_alpha5(s2)
        except ValueError:
            raise _LineError(3, f"satellite number {s2!r} is not a number",
                             "write the catalogue number as 5 digits (alpha-5: letter + 4 digits)")
        if n2 != out["norad_id"]:
            raise _LineError(
                3,
                f"satellite number {s2.strip()!r} in line 2 does not match {s1.strip()!r} in line 1",
                "the two lines come from different element sets: keep each line 1 directly "
                "followed by the line 2 of the same satellite",
            )
        line_no = 1
        out["classification"] = l1[7]
        out["intl_designator"] = _field(l1, 10, 17).strip()
        yy = int(_field(l1, 19, 20))
        year = yy + (2000 if yy < 57 else 1900)  # Space-Track: 57-99 -> 19xx, 00-56 -> 20xx
        day_s = _field(l1, 21, 32)
        day_int_s, frac_s = day_s.split(".")
        if not day_int_s.strip().isdigit():
            raise _LineError(21, f"epoch day {day_s!r} is not a number",
                             "write the epoch as YYDDD.DDDDDDDD (day of year 001-366)")
        day_int = int(day_int_s)
        # day 366 of a common year (or 367 of a leap year) does occur in published sets: it
        # is 1 January of the next year, and sgp4 accepts it; anything else is not a date
        if not 1 <= day_int <= _days_in_year(year) + 1:
            raise _LineError(
                21,
                f"epoch day of year {day_s.strip()} is not a day of {year} "
                f"(valid: 001 to {_days_in_year(year)})",
                "write the epoch as YYDDD.DDDDDDDD with day 001 = 1 January (a day 000 or "
                "above 366 is not a date)",
            )
        out["epoch_ns"] = (
            _year_start_ns(year) + (day_int - 1) * NS_PER_DAY + _decimal_to_ns(frac_s, NS_PER_DAY)
        )
        out["epoch_year"] = year
        out["mean_motion_dot"] = float(_field(l1, 34, 43).replace(" ", ""))
        out["mean_motion_ddot"] = _exp_value(_field(l1, 45, 52))
        out["bstar"] = _exp_value(_field(l1, 54, 61))
        et = _field(l1, 63, 63)
        out["ephemeris_type"] = int(et) if et.strip() else 0
        out["element_number"] = _int_field(l1, 65, 68, "element set number")
        line_no = 2
        for key, start, stop, hi in (
            ("inclination_deg", 9, 16, 180.0),
            ("raan_deg", 18, 25, 360.0),
            ("argp_deg", 35, 42, 360.0),
            ("mean_anomaly_deg", 44, 51, 360.0),
        ):
            s = _field(l2, start, stop)
            try:
                v = float(s)
            except ValueError:
                raise _LineError(start, f"{key[:-4].replace('_', ' ')} {s!r} is not a number",
                                 f"write it as NNN.NNNN right-aligned in columns {start}-{stop}")
            if not 0.0 <= v <= hi:
                raise _LineError(start, f"{key[:-4].replace('_', ' ')} {v} deg is outside 0-{hi:g}",
                                 "angles in a TLE are in degrees, inclination 0-180, others 0-360")
            out[key] = v
        out["eccentricity"] = float("0." + _field(l2, 27, 33))
        mm_s = _field(l2, 53, 63)
        out["mean_motion_rev_per_day"] = float(mm_s)
        if out["mean_motion_rev_per_day"] <= 0.0:
            raise _LineError(53, f"mean motion {mm_s.strip()} rev/day is not positive",
                             "an orbit needs a positive mean motion in rev/day (columns 53-63)")
        out["rev_number"] = _int_field(l2, 64, 68, "revolution number")
    except _LineError as e:
        if not hasattr(e, "which"):
            e.which = line_no  # type: ignore[attr-defined]
        raise
    return out


def _satrec_from_lines(l1: str, l2: str) -> Satrec:
    return Satrec.twoline2rv(l1, l2, WGS72)


def parse_tle_text(text: str, source: str = "<text>", *, verify_checksum: bool = True) -> list[ElementSet]:
    """Parse TLE text (2-line and 3-line sets, any number) -> element sets in file order.

    Blank lines and trailing whitespace are ignored. A line that is neither a line 1 (``'1 '``)
    nor a line 2 (``'2 '``) is a name line (``'0 '`` prefix removed) and must be followed by a
    line 1. ``verify_checksum=False`` skips only the checksum check (for known-bad archives
    such as the Vallado verification file); everything else is still checked.
    """
    raw = text.splitlines()
    rows = [(i + 1, s.rstrip()) for i, s in enumerate(raw)]
    rows = [(n, s) for n, s in rows if s.strip()]
    if not any(s.startswith("1 ") for _, s in rows):
        first = rows[0] if rows else (1, "")
        raise TLEFormatError(
            _caret_message(
                source, first[0], 1, first[1][:100],
                "no two-line element set found: this does not look like a TLE file (no line "
                "starts with '1 ')",
                "give a TLE file (lines '1 ...' and '2 ...', optionally each pair preceded by a "
                "name line) or a CCSDS OMM in XML, KVN or JSON",
            )
        )
    sets: list[ElementSet] = []
    i = 0
    while i < len(rows):
        n, s = rows[i]
        name = ""
        name_line = None
        if not s.startswith(("1 ", "2 ")):
            name = s[2:].strip() if s.startswith("0 ") else s.strip()
            name_line = n
            i += 1
            if i >= len(rows) or not rows[i][1].startswith("1 "):
                nn, ss = rows[i] if i < len(rows) else (n, s)
                raise TLEFormatError(
                    _caret_message(
                        source, nn, 1, ss,
                        f"expected line 1 of an element set after the name line {name!r} "
                        f"(file line {name_line})" + ("" if i < len(rows) else ", found end of file"),
                        "a three-line set is a name line, then '1 ...', then '2 ...'; remove stray "
                        "lines or add the missing line 1",
                    )
                )
            n, s = rows[i]
        if s.startswith("2 "):
            raise TLEFormatError(
                _caret_message(
                    source, n, 1, s,
                    "line 2 without a preceding line 1",
                    "each '2 ...' line must directly follow the '1 ...' line of the same set",
                )
            )
        l1n, l1 = n, s
        if i + 1 >= len(rows) or not rows[i + 1][1].startswith("2 "):
            nn, ss = rows[i + 1] if i + 1 < len(rows) else (l1n, l1)
            found = "end of file" if i + 1 >= len(rows) else f"{ss[:40]!r}"
            raise TLEFormatError(
                _caret_message(
                    source, nn if i + 1 < len(rows) else l1n, 1, ss,
                    f"line 1 of an element set (file line {l1n}) is not followed by its line 2; "
                    f"found {found}",
                    "each '1 ...' line must be followed directly by the '2 ...' line of the same set",
                )
            )
        l2n, l2 = rows[i + 1]
        try:
            if verify_checksum:
                fields = _parse_pair(l1, l2)
            else:
                fields = _parse_pair(_with_checksum(l1), _with_checksum(l2))
        except _LineError as e:
            which = getattr(e, "which", 1)
            ln, line = (l1n, l1) if which == 1 else (l2n, l2)
            raise TLEFormatError(_caret_message(source, ln, e.col, line, e.what, e.fix)) from None
        try:
            sat = _satrec_from_lines(l1, l2)
        except (ValueError, RuntimeError) as e:  # sgp4's own parser disagreeing is a bug to report
            raise TLEFormatError(
                _caret_message(source, l1n, 1, l1, f"sgp4 rejected the element set: {e}",
                               "check the element set against the TLE format")
            ) from None
        sets.append(
            ElementSet(
                name=name,
                norad_id=fields["norad_id"],
                epoch_ns=fields["epoch_ns"],
                line1=l1,
                line2=l2,
                rev_number=fields["rev_number"],
                mean_motion_rev_per_day=fields["mean_motion_rev_per_day"],
                satrec=sat,
                inclination_deg=fields["inclination_deg"],
                raan_deg=fields["raan_deg"],
                eccentricity=fields["eccentricity"],
                argp_deg=fields["argp_deg"],
                mean_anomaly_deg=fields["mean_anomaly_deg"],
                bstar=fields["bstar"],
                mean_motion_dot=fields["mean_motion_dot"],
                mean_motion_ddot=fields["mean_motion_ddot"],
                classification=fields["classification"],
                intl_designator=fields["intl_designator"],
                element_number=fields["element_number"],
                ephemeris_type=fields["ephemeris_type"],
                source=where(source, name_line or l1n),
            )
        )
        i += 2
    return sets


def _with_checksum(line: str) -> str:
    if len(line) < 69:
        return line
    return line[:68] + str(tle_checksum(line)) + line[69:]


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------


def _exp_format(x: float, zero: str, what: str) -> str:
    """8-column ``SNNNNNSN`` field for ``x`` (``' 28098-4'`` = 0.28098e-4)."""
    if not math.isfinite(x):
        raise InputError(f"{what} must be finite to be written in a TLE (got {x})")
    if x == 0.0 or abs(x) < 1e-10:  # below the field's resolution (0.00001e-9)
        return " 00000" + zero
    mant, exp = f"{abs(x) * 10.0:.4e}".split("e")  # same rounding as sgp4's exporter
    e = int(exp)
    if e > 9:
        raise InputError(f"{what} = {x} is too large for a TLE field (|x| < 1e9)")
    if e < -9:
        return " 00000" + zero
    digits = mant.replace(".", "")
    return ("-" if x < 0 else " ") + digits + (f"-{-e}" if e < 0 else f"+{e}")


def _angle_field(x: float, what: str, hi: float = 360.0) -> str:
    if not math.isfinite(x):
        raise InputError(f"{what} must be finite (got {x})")
    if hi == 360.0:
        x = x % 360.0
        s = f"{x:8.4f}"
        if s == "360.0000":
            s = "  0.0000"
    else:
        if not 0.0 <= x <= 180.0:
            raise InputError(f"{what} {x} deg is outside 0-180 deg; a TLE cannot hold it")
        s = f"{x:8.4f}"
    return s


def format_tle(
    name: str,
    norad_id: int,
    epoch_ns: int,
    inclination_deg: float,
    raan_deg: float,
    eccentricity: float,
    argp_deg: float,
    mean_anomaly_deg: float,
    mean_motion_rev_per_day: float,
    bstar: float,
    rev_number: int,
    *,
    mean_motion_dot: float = 0.0,
    mean_motion_ddot: float = 0.0,
    classification: str = "U",
    intl_designator: str = "",
    element_number: int = 999,
    ephemeris_type: int = 0,
) -> tuple[str, str]:
    """Write one element set as the two 69-column TLE lines, checksums included.

    Units: degrees, rev/day, ``mean_motion_dot`` = ndot/2 in rev/day^2 and ``mean_motion_ddot``
    = nddot/6 in rev/day^3 (the TLE/OMM field values), ``bstar`` in 1/earth radii, epoch as UTC
    int64 ns (rounded to the field's 1e-8 day = 0.864 ms). ``name`` is not part of the two lines;
    it is checked (printable ASCII, at most 24 characters) so that :func:`format_3le` can write it.
    RAAN, argument of perigee and mean anomaly are wrapped into [0, 360); the revolution number
    is taken mod 100000 (the field has 5 digits). Raises ``InputError`` for values a TLE cannot
    hold. Field formats follow sgp4's ``exporter.export_tle`` so that both agree digit for digit.
    """
    _check_name(name)
    sat = to_alpha5(int(norad_id))
    if classification not in ("U", "C", "S"):
        raise InputError(f"classification {classification!r} must be 'U', 'C' or 'S'")
    intl = (intl_designator or "").strip()
    m = re.match(r"^(\d{4})-(\d{3}[A-Z]{0,3})$", intl)
    if m:  # OMM OBJECT_ID form 1958-002B -> TLE 58002B
        intl = m.group(1)[2:] + m.group(2)
    if len(intl) > 8 or not all(c in _SD + _ALPHA for c in intl):
        raise InputError(
            f"international designator {intl_designator!r} must be like '58002B' (YYNNNPPP) "
            "or '1958-002B'"
        )
    # epoch -> YYDDD.DDDDDDDD, rounded to 1e-8 day (864000 ns)
    t = int(epoch_ns)
    year = (_dt.datetime(1970, 1, 1) + _dt.timedelta(microseconds=t // 1000)).year
    q = (2 * (t - _year_start_ns(year)) + 864_000) // (2 * 864_000)
    day, frac = divmod(q, 100_000_000)
    if day >= _days_in_year(year):  # rounding carried into the next year
        year, day, frac = year + 1, 0, 0
    if not 1957 <= year <= 2056:
        raise InputError(
            f"epoch year {year} cannot be written in a TLE: its two-digit year covers 1957-2056"
        )
    epoch = f"{year % 100:02d}{day + 1:03d}.{frac:08d}"
    ndot = round(float(mean_motion_dot), 8)
    if not abs(ndot) < 1.0:
        raise InputError(f"mean_motion_dot {mean_motion_dot} rev/day^2 must be below 1 in magnitude")
    ndot_s = f"{ndot: 8.8f}".replace("0", "", 1)  # ' .00000023' / '-.00000084'
    nddot_s = _exp_format(float(mean_motion_ddot), "-0", "mean_motion_ddot")
    bstar_s = _exp_format(float(bstar), "+0", "bstar")
    if not 0 <= int(ephemeris_type) <= 9:
        raise InputError(f"ephemeris type {ephemeris_type} must be one digit")
    if not 0 <= int(element_number) <= 9999:
        raise InputError(f"element set number {element_number} must be 0-9999")
    l1 = (
        f"1 {sat}{classification} {intl:<8} {epoch} {ndot_s} {nddot_s} {bstar_s} "
        f"{int(ephemeris_type)} {int(element_number):4d}"
    )
    e = float(eccentricity)
    if not 0.0 <= e < 1.0:
        raise InputError(f"eccentricity {eccentricity} must be in [0, 1)")
    ecc_i = int(round(e * 1e7))
    if ecc_i >= 10_000_000:
        raise InputError(f"eccentricity {eccentricity} rounds to 1 in the TLE's 7 digits")
    n = float(mean_motion_rev_per_day)
    if not 0.0 < n < 100.0 or round(n, 8) >= 100.0:
        raise InputError(f"mean motion {mean_motion_rev_per_day} rev/day must be in (0, 100)")
    l2 = (
        f"2 {sat} {_angle_field(inclination_deg, 'inclination', 180.0)} "
        f"{_angle_field(raan_deg, 'RAAN')} {ecc_i:07d} {_angle_field(argp_deg, 'argument of perigee')} "
        f"{_angle_field(mean_anomaly_deg, 'mean anomaly')} {n:11.8f}{int(rev_number) % 100000:5d}"
    )
    l1 += str(tle_checksum(l1))
    l2 += str(tle_checksum(l2))
    return l1, l2


def _check_name(name: str) -> None:
    if len(name) > 24 or not all(32 <= ord(c) < 127 for c in name):
        raise InputError(
            f"satellite name {name!r} must be printable ASCII of at most 24 characters for a "
            "TLE name line"
        )


def format_3le(name: str, *args: Any, **kwargs: Any) -> str:
    """Three-line text (name line, line 1, line 2, newline-terminated); args as :func:`format_tle`."""
    l1, l2 = format_tle(name, *args, **kwargs)
    return f"{name}\n{l1}\n{l2}\n" if name else f"{l1}\n{l2}\n"


# --------------------------------------------------------------------------------------------
# OMM
# --------------------------------------------------------------------------------------------

_OMM_REQUIRED = (
    "NORAD_CAT_ID", "EPOCH", "MEAN_MOTION", "ECCENTRICITY", "INCLINATION", "RA_OF_ASC_NODE",
    "ARG_OF_PERICENTER", "MEAN_ANOMALY", "BSTAR",
)
_OMM_FLOATS = (
    "MEAN_MOTION", "ECCENTRICITY", "INCLINATION", "RA_OF_ASC_NODE", "ARG_OF_PERICENTER",
    "MEAN_ANOMALY", "BSTAR", "MEAN_MOTION_DOT", "MEAN_MOTION_DDOT",
)
_ISO_RE = re.compile(
    r"^(\d{4})-(?:(\d{2})-(\d{2})|(\d{3}))T(\d{2}):(\d{2}):(\d{2})(?:\.(\d+))?(Z|\+00:?00)?$"
)


def _parse_omm_epoch(s: str) -> int | None:
    m = _ISO_RE.match(s.strip())
    if not m:
        return None
    y, mo, d, doy, hh, mm, ss, frac, _ = m.groups()
    y = int(y)
    try:
        if doy is not None:
            if not 1 <= int(doy) <= _days_in_year(y):
                return None
            day0 = _year_start_ns(y) + (int(doy) - 1) * NS_PER_DAY
        else:
            day0 = (_dt.date(y, int(mo), int(d)).toordinal() - _dt.date(1970, 1, 1).toordinal()) * NS_PER_DAY
    except ValueError:
        return None
    if int(hh) > 23 or int(mm) > 59 or int(ss) > 59:
        return None
    return day0 + (int(hh) * 3600 + int(mm) * 60 + int(ss)) * NS_PER_S + _decimal_to_ns(frac or "", NS_PER_S)


def _omm_record_to_set(rec: Mapping[str, Any], source: str, lineno: int | None, label: str) -> ElementSet:
    def fail(what: str, fix: str) -> TLEFormatError:
        return TLEFormatError(f"{where(source, lineno)}: OMM {label}: {what}\n  {fix}")

    rec = {str(k).strip().upper(): v for k, v in rec.items()}
    missing = [k for k in _OMM_REQUIRED if rec.get(k) in (None, "")]
    if missing:
        raise fail(f"missing {', '.join(missing)}",
                   "an OMM for SGP4 needs NORAD_CAT_ID, EPOCH and the mean elements with BSTAR "
                   "(CCSDS 502.0-B-3 section 4, CelesTrak's format)")
    theory = str(rec.get("MEAN_ELEMENT_THEORY", "SGP4")).strip().upper()
    if theory not in ("SGP4", "SGP/SGP4"):
        raise fail(f"MEAN_ELEMENT_THEORY is {theory!r}",
                   "only SGP4 mean elements can be propagated here (SGP4-XP and others cannot)")
    for key, want in (("TIME_SYSTEM", "UTC"), ("REF_FRAME", "TEME"), ("CENTER_NAME", "EARTH")):
        v = rec.get(key)
        if v not in (None, "") and str(v).strip().upper() != want:
            raise fail(f"{key} is {v!r}, expected {want!r}", "SGP4 elements are TEME, Earth-centred, UTC")
    vals: dict[str, float] = {}
    for k in _OMM_FLOATS:
        v = rec.get(k, 0.0)
        if v in (None, ""):
            v = 0.0
        try:
            vals[k] = float(str(v).strip()) if not isinstance(v, (int, float)) else float(v)
        except ValueError:
            raise fail(f"{k} = {v!r} is not a number", f"write {k} as a decimal number") from None
        if not math.isfinite(vals[k]):
            raise fail(f"{k} = {v!r} is not finite", f"write {k} as a finite decimal number")
    try:
        norad = int(str(rec["NORAD_CAT_ID"]).strip())
    except ValueError:
        raise fail(f"NORAD_CAT_ID = {rec['NORAD_CAT_ID']!r} is not an integer",
                   "write the catalogue number as an integer") from None
    epoch_ns = _parse_omm_epoch(str(rec["EPOCH"]))
    if epoch_ns is None:
        raise fail(f"EPOCH {rec['EPOCH']!r} is not an ISO 8601 UTC date",
                   "write EPOCH as YYYY-MM-DDThh:mm:ss.ffffff (UTC)")

    def opt_int(k: str, default: int) -> int:
        v = rec.get(k)
        if v in (None, ""):
            return default
        try:
            return int(str(v).strip())
        except ValueError:
            raise fail(f"{k} = {v!r} is not an integer", f"write {k} as an integer") from None

    name = str(rec.get("OBJECT_NAME") or "").strip()
    classification = str(rec.get("CLASSIFICATION_TYPE") or "U").strip() or "U"
    object_id = str(rec.get("OBJECT_ID") or "").strip()
    eph = opt_int("EPHEMERIS_TYPE", 0)
    elnum = opt_int("ELEMENT_SET_NO", 999)
    revnum = opt_int("REV_AT_EPOCH", 0)
    try:
        l1, l2 = format_tle(
            name[:24].encode("ascii", "replace").decode(), norad, epoch_ns,
            vals["INCLINATION"], vals["RA_OF_ASC_NODE"], vals["ECCENTRICITY"],
            vals["ARG_OF_PERICENTER"], vals["MEAN_ANOMALY"], vals["MEAN_MOTION"], vals["BSTAR"],
            revnum, mean_motion_dot=vals["MEAN_MOTION_DOT"], mean_motion_ddot=vals["MEAN_MOTION_DDOT"],
            classification=classification if classification in ("U", "C", "S") else "U",
            intl_designator=object_id if re.match(r"^\d{4}-\d{3}[A-Z]{0,3}$", object_id) else "",
            element_number=elnum % 10000, ephemeris_type=eph % 10,
        )
    except InputError as e:
        raise fail(str(e), "fix the value so that it is a valid SGP4 mean element") from None
    sat = Satrec()
    # same unit conversions as sgp4.omm.initialize / twoline2rv
    sat.sgp4init(
        WGS72, "i", norad, (epoch_ns - _EPOCH_1949_NS) / NS_PER_DAY, vals["BSTAR"],
        vals["MEAN_MOTION_DOT"] / (_XPDOTP * 1440.0),
        vals["MEAN_MOTION_DDOT"] / (_XPDOTP * 1440.0 * 1440.0),
        vals["ECCENTRICITY"], vals["ARG_OF_PERICENTER"] * _DEG, vals["INCLINATION"] * _DEG,
        vals["MEAN_ANOMALY"] * _DEG, vals["MEAN_MOTION"] / _XPDOTP, vals["RA_OF_ASC_NODE"] * _DEG,
    )
    sat.classification = classification
    sat.intldesg = l1[9:17].strip()
    sat.ephtype = eph
    sat.elnum = elnum
    sat.revnum = revnum
    return ElementSet(
        name=name, norad_id=norad, epoch_ns=epoch_ns, line1=l1, line2=l2, rev_number=revnum,
        mean_motion_rev_per_day=vals["MEAN_MOTION"], satrec=sat,
        inclination_deg=vals["INCLINATION"], raan_deg=vals["RA_OF_ASC_NODE"],
        eccentricity=vals["ECCENTRICITY"], argp_deg=vals["ARG_OF_PERICENTER"],
        mean_anomaly_deg=vals["MEAN_ANOMALY"], bstar=vals["BSTAR"],
        mean_motion_dot=vals["MEAN_MOTION_DOT"], mean_motion_ddot=vals["MEAN_MOTION_DDOT"],
        classification=classification, intl_designator=object_id, element_number=elnum,
        ephemeris_type=eph, source=where(source, lineno),
    )


def _strip_ns(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _parse_omm_xml(text: str, source: str) -> list[ElementSet]:
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        line, col = e.position
        bad = text.splitlines()[line - 1] if 0 < line <= len(text.splitlines()) else None
        raise TLEFormatError(
            _caret_message(source, line, col + 1, bad, f"not well-formed XML: {e}",
                           "give a CCSDS OMM XML document (<ndm>/<omm>/<body>/<segment>)")
        ) from None
    segments = [el for el in root.iter() if _strip_ns(el.tag) == "segment"]
    if not segments:
        raise TLEFormatError(
            f"{source}: XML has no OMM <segment> element\n  give a CCSDS OMM XML document "
            "(<ndm><omm><body><segment><metadata>...<data><meanElements>...)"
        )
    out = []
    for k, seg in enumerate(segments, 1):
        rec: dict[str, Any] = {}
        for sub in seg.iter():
            tag = _strip_ns(sub.tag)
            if len(sub) == 0 and sub.text is not None and tag not in ("COMMENT",):
                rec.setdefault(tag, sub.text.strip())
        out.append(_omm_record_to_set(rec, source, None, f"segment {k}"))
    return out


def _parse_omm_json(text: str, source: str) -> list[ElementSet]:
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        bad = text.splitlines()[e.lineno - 1] if 0 < e.lineno <= len(text.splitlines()) else None
        raise TLEFormatError(
            _caret_message(source, e.lineno, e.colno, bad, f"not valid JSON: {e.msg}",
                           "give OMM JSON as CelesTrak serves it (a list of objects with "
                           "OBJECT_NAME, NORAD_CAT_ID, EPOCH, MEAN_MOTION, ...)")
        ) from None
    items = obj if isinstance(obj, list) else [obj]
    if not items or not all(isinstance(x, Mapping) for x in items):
        raise TLEFormatError(f"{source}: JSON is not a list of OMM objects\n  give OMM JSON as "
                             "CelesTrak serves it (GP data, FORMAT=json)")
    return [_omm_record_to_set(x, source, None, f"record {k}") for k, x in enumerate(items, 1)]


_KVN_RE = re.compile(r"^\s*([A-Za-z][A-Za-z0-9_]*)\s*=\s*(.*?)\s*$")
_KVN_BLOCK_MARKERS = {"META_START", "META_STOP", "DATA_START", "DATA_STOP"}
_KVN_UNITS = re.compile(r"\s*\[[^\]]*\]\s*$")


def _parse_omm_kvn(text: str, source: str) -> list[ElementSet]:
    records: list[tuple[int, dict[str, str]]] = []
    cur: dict[str, str] = {}
    start = 1
    for n, raw in enumerate(text.splitlines(), 1):
        s = raw.strip()
        if not s or s.startswith("COMMENT") or s in _KVN_BLOCK_MARKERS:
            continue
        m = _KVN_RE.match(s)
        if not m:
            raise TLEFormatError(
                _caret_message(source, n, 1, raw.rstrip(), "not a KVN 'KEY = value' line",
                               "each line of an OMM KVN file is 'KEY = value [unit]' or 'COMMENT ...'")
            )
        key, val = m.group(1).upper(), _KVN_UNITS.sub("", m.group(2))
        if key.startswith("USER_DEFINED"):
            continue
        if key in cur or (key == "CCSDS_OMM_VERS" and cur):
            records.append((start, cur))
            cur, start = {}, n
        if not cur:
            start = n
        cur[key] = val
    if cur:
        records.append((start, cur))
    return [_omm_record_to_set(r, source, ln, f"record {k}") for k, (ln, r) in enumerate(records, 1)]


def _parse_omm_csv(text: str, source: str) -> list[ElementSet]:
    rows = list(csv.DictReader(io.StringIO(text)))
    return [_omm_record_to_set(r, source, k + 1, f"row {k}") for k, r in enumerate(rows, 1)]


def _detect(text: str) -> str:
    s = text.lstrip("\ufeff \t\r\n")
    if s.startswith("<"):
        return "xml"
    if s.startswith(("{", "[")):
        return "json"
    first = s.splitlines()[0] if s else ""
    if first.startswith("CCSDS_OMM_VERS") or (
        _KVN_RE.match(first) and re.search(r"^\s*EPOCH\s*=", s, re.MULTILINE)
    ):
        return "kvn"
    if "NORAD_CAT_ID" in first and "EPOCH" in first and "," in first:
        return "csv"
    return "tle"


# --------------------------------------------------------------------------------------------
# entry point
# --------------------------------------------------------------------------------------------


def read_elements(path_or_text: str | Path, norad_id: int | None = None, *,
                  verify_checksum: bool = True) -> list[ElementSet]:
    """Read element sets of one satellite from a TLE or OMM file (or text) -> sorted by epoch.

    ``path_or_text``: a ``Path``, a file name, or the text itself (a ``str`` with a newline).
    The format is detected: XML (``<``), JSON (``{``/``[``), KVN (``KEY = value``), CelesTrak
    OMM CSV, else TLE. Sets of several satellites raise ``TLEFormatError`` unless ``norad_id``
    selects one. Exact duplicate sets are dropped; the result is sorted by epoch (stable).
    """
    if isinstance(path_or_text, Path) or ("\n" not in str(path_or_text) and "\r" not in str(path_or_text)):
        p = Path(path_or_text)
        source = str(p)
        try:
            data = p.read_bytes()
        except FileNotFoundError:
            raise InputError(f"element-set file {p} does not exist; give the path of a TLE or OMM file") from None
        except OSError as e:
            raise InputError(f"cannot read element-set file {p}: {e.strerror}") from None
        try:
            text = data.decode("utf-8-sig")
        except UnicodeDecodeError as e:
            raise TLEFormatError(
                f"{source}: not a text file (byte {e.start} is not UTF-8)\n  give a TLE or OMM "
                "text file; this looks like a binary file (Parquet, ZIP, ...)"
            ) from None
    else:
        source, text = "<text>", str(path_or_text)
    if not text.strip():
        raise TLEFormatError(f"{source}: the file is empty\n  give a TLE or OMM file with at least one element set")
    kind = _detect(text)
    if kind == "xml":
        sets = _parse_omm_xml(text, source)
    elif kind == "json":
        sets = _parse_omm_json(text, source)
    elif kind == "kvn":
        sets = _parse_omm_kvn(text, source)
    elif kind == "csv":
        sets = _parse_omm_csv(text, source)
    else:
        sets = parse_tle_text(text, source, verify_checksum=verify_checksum)
    return select_satellite(sets, norad_id, source)


def select_satellite(sets: Iterable[ElementSet], norad_id: int | None, source: str = "<elements>") -> list[ElementSet]:
    """Keep the sets of one satellite, drop exact duplicates, sort by epoch."""
    sets = list(sets)
    ids: dict[int, int] = {}
    for s in sets:
        ids[s.norad_id] = ids.get(s.norad_id, 0) + 1
    if norad_id is not None:
        sets = [s for s in sets if s.norad_id == int(norad_id)]
        if not sets:
            raise TLEFormatError(
                f"{source}: no element set for NORAD {norad_id}; the file holds "
                + ", ".join(f"{k} ({v} sets)" for k, v in ids.items())
                + "\n  give the element sets of the mission's satellite, or fix [satellite] norad_id"
            )
    elif len(ids) > 1:
        raise TLEFormatError(
            f"{source}: element sets of {len(ids)} satellites: "
            + ", ".join(f"{k} ({v} sets)" for k, v in ids.items())
            + "\n  keep only one satellite's sets in the file, or select one by NORAD id "
            "(mission.toml [satellite] norad_id, or --norad-id)"
        )
    seen: set[tuple[str, str]] = set()
    unique = []
    for s in sets:
        key = (s.line1, s.line2)
        if key not in seen:
            seen.add(key)
            unique.append(s)
    unique.sort(key=lambda s: s.epoch_ns)
    return unique
