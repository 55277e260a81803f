"""Time scales: UTC int64 nanoseconds -> TAI, TT, UT1 as two-part Julian dates for ERFA.

Conventions (``docs/conventions.md``):

* An epoch is a UTC instant stored as ``int64`` nanoseconds since 1970-01-01T00:00:00 UTC,
  POSIX style (leap seconds not counted, exactly ``pandas.Timestamp.value``).
* ``TAI = UTC + (TAI-UTC)``, with TAI-UTC from the IERS ``Leap_Second.dat`` shipped by the
  ``astropy-iers-data`` package (looked up here with ``np.searchsorted``, not ERFA's built-in
  table, whose expiry cannot be checked). Epochs before 1972-01-01 raise ``OutOfRangeError``
  (the rubber-second era is not supported); epochs past the file's expiry warn with
  ``LeapSecondTableExpiredWarning``.
* ``TT = TAI + 32.184 s`` (IAU 1991 resolution A4); TDB - TT (< 1.7 ms) is ignored.
* ``UT1 = UTC + (UT1-UTC)`` from an IERS EOP file (:func:`load_eop`, finals2000A format); with
  ``eop=None`` UT1 = UTC and polar motion is zero (see the conventions page for what that costs).

Julian dates are returned as ``(jd1, jd2)`` with ``jd1`` the Julian date of the preceding UTC
midnight (a half-integer) and ``jd2`` the fraction of a day (which may exceed 1 for TT), the
split ERFA recommends for full precision.
"""

from __future__ import annotations

import datetime as _dt
import re
import warnings
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from recon.errors import EOPError, InputError, OutOfRangeError, where

__all__ = [
    "NS_PER_S",
    "NS_PER_DAY",
    "MJD_UNIX_EPOCH",
    "TT_MINUS_TAI_S",
    "LeapSecondTableExpiredWarning",
    "LeapSecondTable",
    "leap_second_table",
    "load_leap_seconds",
    "to_ns",
    "check_t_ns",
    "mjd_utc",
    "tai_minus_utc_s",
    "tt_minus_utc_s",
    "jd_utc",
    "jd_tai",
    "jd_tt",
    "jd_ut1",
    "decimal_year",
    "EOP",
    "load_eop",
    "default_eop_path",
]

NS_PER_S = 1_000_000_000
NS_PER_DAY = 86_400 * NS_PER_S
MJD_UNIX_EPOCH = 40587.0  # MJD of 1970-01-01T00:00 UTC
JD_UNIX_EPOCH = 2440587.5
TT_MINUS_TAI_S = 32.184
_ARCSEC_TO_RAD = np.pi / (180.0 * 3600.0)
_MJD_1972 = 41317.0


class LeapSecondTableExpiredWarning(UserWarning):
    """Epochs lie past the expiry date of the leap-second table: TAI-UTC may be wrong."""


# --------------------------------------------------------------------------------------------
# leap seconds
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LeapSecondTable:
    """TAI-UTC steps: ``start_ns[i]`` (UTC ns) begins ``tai_minus_utc_s[i]``; ``expires_ns``."""

    start_ns: np.ndarray
    tai_minus_utc_s: np.ndarray
    expires_ns: int
    source: str


_MONTHS = {
    m: i + 1
    for i, m in enumerate(
        "january february march april may june july august september october november december".split()
    )
}


def load_leap_seconds(path: str | Path) -> LeapSecondTable:
    """Parse an IERS ``Leap_Second.dat`` (columns MJD, day, month, year, TAI-UTC; '#' comments).

    The ``File expires on D Month YYYY`` comment is required: a table without a stated expiry
    cannot be trusted for recent epochs. Raises ``InputError`` naming file:line:column.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="ascii", errors="replace")
    except OSError as exc:
        raise InputError(f"cannot read leap-second table {path}: {exc}; pass a readable file") from exc
    mjd, dat, expires = [], [], None
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            m = re.search(r"expires on\s+(\d{1,2})\s+([A-Za-z]+)\s+(\d{4})", s)
            if m:
                month = _MONTHS.get(m.group(2).lower())
                if month is None:
                    raise InputError(
                        f"{where(path, lineno, line.find(m.group(2)) + 1)}: unknown month "
                        f"{m.group(2)!r} in the expiry date; expected e.g. '28 June 2027'"
                    )
                expires = _dt.date(int(m.group(3)), month, int(m.group(1)))
            continue
        fields = line.split()
        if len(fields) != 5:
            raise InputError(
                f"{where(path, lineno, 1)}: expected 5 columns 'MJD day month year TAI-UTC', "
                f"found {len(fields)}: {line.strip()!r}"
            )
        try:
            mjd.append(float(fields[0]))
            dat.append(float(fields[4]))
        except ValueError:
            col = line.find(fields[4]) + 1
            raise InputError(
                f"{where(path, lineno, col)}: MJD or TAI-UTC is not a number in {line.strip()!r}"
            ) from None
    if not mjd:
        raise InputError(f"{path}: no leap-second rows found; is this an IERS Leap_Second.dat?")
    if expires is None:
        raise InputError(
            f"{path}: no 'File expires on ...' line; use a current IERS Leap_Second.dat "
            "(e.g. the one shipped by astropy-iers-data)"
        )
    mjd_a = np.asarray(mjd)
    if np.any(np.diff(mjd_a) <= 0):
        bad = int(np.argmin(np.diff(mjd_a) > 0)) + 2
        raise InputError(f"{path}: leap-second MJDs are not increasing (row {bad}); fix the file")
    start_ns = np.round((mjd_a - MJD_UNIX_EPOCH) * 86400.0).astype(np.int64) * NS_PER_S
    exp_ns = int(np.datetime64(expires.isoformat(), "ns").astype(np.int64))
    return LeapSecondTable(start_ns, np.asarray(dat, dtype=float), exp_ns, str(path))


@lru_cache(maxsize=1)
def leap_second_table() -> LeapSecondTable:
    """The table shipped by ``astropy-iers-data`` (cached)."""
    import astropy_iers_data

    return load_leap_seconds(astropy_iers_data.IERS_LEAP_SECOND_FILE)


def _as_ns_array(t_ns) -> np.ndarray:
    a = np.asarray(t_ns)
    if a.dtype.kind == "M":
        return a.astype("datetime64[ns]").astype(np.int64)
    if a.dtype.kind not in "iu":
        raise InputError(
            f"epochs must be int64 UTC nanoseconds (got dtype {a.dtype}); convert with recon.time.to_ns"
        )
    return a.astype(np.int64, copy=False)


def check_t_ns(t_ns) -> np.ndarray:
    """Validate a 1-D array of UTC int64 nanoseconds (``datetime64`` accepted) -> int64 array.

    Raises ``InputError`` (with how to fix it) for other dtypes or shapes.
    """
    t = np.asarray(t_ns)
    if t.dtype.kind == "M":
        t = t.astype("datetime64[ns]").astype(np.int64)
    if t.ndim != 1 or t.dtype.kind not in "iu":
        raise InputError(
            f"t_ns must be a 1-D int64 array of UTC nanoseconds (got shape {t.shape}, dtype "
            f"{t.dtype}); convert with recon.time.to_ns"
        )
    return t.astype(np.int64, copy=False)


def tai_minus_utc_s(t_ns, table: LeapSecondTable | None = None) -> np.ndarray:
    """TAI-UTC in seconds for UTC epochs ``t_ns`` (int64 ns, any shape) -> float array.

    Vectorised step lookup in the IERS leap-second table. Raises ``OutOfRangeError`` before
    1972-01-01; warns ``LeapSecondTableExpiredWarning`` for epochs past the table's expiry.
    """
    t = _as_ns_array(t_ns)
    tab = table or leap_second_table()
    if t.size == 0:
        return np.zeros(t.shape)
    tmin = t.min()
    if tmin < tab.start_ns[0]:
        raise OutOfRangeError(
            f"epoch {np.datetime64(int(tmin), 'ns')} is before 1972-01-01 UTC, where TAI-UTC "
            "was not an integer number of seconds; recon supports epochs from 1972 on"
        )
    if t.max() > tab.expires_ns:
        warnings.warn(
            f"epochs up to {np.datetime64(int(t.max()), 'ns')} lie past the expiry "
            f"({np.datetime64(tab.expires_ns, 'ns')}) of the leap-second table {tab.source}; "
            "TAI-UTC is extrapolated as constant: update astropy-iers-data",
            LeapSecondTableExpiredWarning,
            stacklevel=2,
        )
    idx = np.searchsorted(tab.start_ns, t, side="right") - 1
    return tab.tai_minus_utc_s[idx]


def tt_minus_utc_s(t_ns) -> np.ndarray:
    """TT-UTC in seconds: ``TAI-UTC + 32.184``."""
    return tai_minus_utc_s(t_ns) + TT_MINUS_TAI_S


# --------------------------------------------------------------------------------------------
# parsing epochs
# --------------------------------------------------------------------------------------------

_TZ_RE = re.compile(r"(Z|[+-]\d{2}:?\d{2})$")


def _parse_iso(strings: np.ndarray) -> np.ndarray:
    s = np.char.strip(strings.astype(str))
    flat = s.ravel()
    offsets = np.zeros(flat.shape, dtype=np.int64)
    has_z = np.char.endswith(flat, "Z")
    if has_z.all():
        core = np.char.rstrip(flat, "Z")
    else:
        core = flat.copy()
        for i, v in enumerate(flat):  # rare path: explicit numeric offsets
            m = _TZ_RE.search(v)
            if m is None:
                continue
            tz = m.group(1)
            core[i] = v[: m.start()]
            if tz != "Z":
                sign = -1 if tz[0] == "-" else 1
                hh, mm = int(tz[1:3]), int(tz[-2:])
                offsets[i] = sign * (hh * 3600 + mm * 60) * NS_PER_S
    if np.any(np.char.find(core, ":60") >= 0):
        bad = flat[np.char.find(core, ":60") >= 0][0]
        raise InputError(
            f"time {bad!r} names a leap second (second 60), which POSIX nanoseconds cannot "
            "represent; give the instant as 23:59:59.999999999 or 00:00:00 of the next day"
        )
    try:
        out = core.astype("datetime64[ns]").astype(np.int64)
    except ValueError as exc:
        for v in core:
            try:
                np.datetime64(v, "ns")
            except ValueError:
                raise InputError(
                    f"cannot parse time {str(v)!r} as ISO 8601 UTC; use e.g. 1994-04-10T05:10:06.0625Z"
                ) from exc
        raise InputError(f"cannot parse times as ISO 8601 UTC: {exc}") from exc
    if np.any(out == np.iinfo(np.int64).min):
        raise InputError("missing time (NaT) among the epochs; every sample needs a UTC time")
    return (out - offsets).reshape(s.shape)


def to_ns(values) -> np.ndarray:
    """Convert epochs to UTC int64 nanoseconds since 1970 (POSIX) -> int64 array.

    Accepts ISO 8601 strings (``Z`` or ``+HH:MM`` offsets; naive means UTC), ``numpy.datetime64``,
    ``datetime.datetime`` (naive = UTC), pandas ``Timestamp``/``DatetimeIndex`` (via ``.value`` /
    ``asi8``, no pandas import), integers (already ns) and floats (POSIX seconds).
    """
    if hasattr(values, "dt") and hasattr(values, "array"):  # pandas Series of timestamps
        values = values.array
    if hasattr(values, "asi8"):  # pandas DatetimeIndex / DatetimeArray (tz-aware: UTC inside)
        unit = getattr(values, "unit", "ns")
        return np.asarray(values.asi8).astype(f"datetime64[{unit}]").astype("datetime64[ns]").astype(np.int64)
    if hasattr(values, "value") and hasattr(values, "tz_localize"):  # pandas Timestamp
        return np.asarray([values.value], dtype=np.int64)
    if isinstance(values, _dt.datetime):
        values = [values]
    if isinstance(values, (str, bytes)):
        values = [values]
    a = np.asarray(values)
    if a.dtype.kind == "O":
        items = a.ravel().tolist()
        if all(isinstance(v, _dt.datetime) for v in items):
            conv = []
            for v in items:
                if v.tzinfo is not None:
                    v = v.astimezone(_dt.timezone.utc).replace(tzinfo=None)
                conv.append(np.datetime64(v, "ns"))
            return np.asarray(conv).astype(np.int64).reshape(a.shape)
        if all(isinstance(v, str) for v in items):
            return _parse_iso(a.astype(str))
        if all(hasattr(v, "value") for v in items):
            return np.asarray([v.value for v in items], dtype=np.int64).reshape(a.shape)
        raise InputError("cannot convert a mixed list to epochs; give one kind of time value")
    if a.dtype.kind in "US":
        return _parse_iso(a)
    if a.dtype.kind == "M":
        out = a.astype("datetime64[ns]").astype(np.int64)
        if np.any(out == np.iinfo(np.int64).min):
            raise InputError("missing time (NaT) among the epochs; every sample needs a UTC time")
        return out
    if a.dtype.kind in "iu":
        return a.astype(np.int64)
    if a.dtype.kind == "f":
        if not np.all(np.isfinite(a)):
            raise InputError("non-finite POSIX seconds among the epochs; remove NaN/inf times")
        whole = np.floor(a)
        return whole.astype(np.int64) * NS_PER_S + np.round((a - whole) * 1e9).astype(np.int64)
    raise InputError(f"cannot convert values of dtype {a.dtype} to UTC nanoseconds")


# --------------------------------------------------------------------------------------------
# Julian dates
# --------------------------------------------------------------------------------------------


def _split_days(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    day = np.floor_divide(t, NS_PER_DAY)
    rem = t - day * NS_PER_DAY  # 0 <= rem < 1 day, exact integer ns
    return JD_UNIX_EPOCH + day.astype(float), rem


def mjd_utc(t_ns) -> np.ndarray:
    """UTC Modified Julian Date (float, ~1e-6 s resolution) of epochs ``t_ns``."""
    t = _as_ns_array(t_ns)
    day = np.floor_divide(t, NS_PER_DAY)
    return MJD_UNIX_EPOCH + day + (t - day * NS_PER_DAY) / NS_PER_DAY


def jd_utc(t_ns) -> tuple[np.ndarray, np.ndarray]:
    """UTC two-part Julian date ``(jd1, jd2)`` (POSIX days; not ERFA's leap-second quasi-JD)."""
    t = _as_ns_array(t_ns)
    jd1, rem = _split_days(t)
    return jd1, rem / NS_PER_DAY


def jd_tai(t_ns) -> tuple[np.ndarray, np.ndarray]:
    """TAI two-part Julian date: UTC + TAI-UTC (leap seconds from the IERS table)."""
    t = _as_ns_array(t_ns)
    jd1, rem = _split_days(t)
    return jd1, (rem + tai_minus_utc_s(t) * NS_PER_S) / NS_PER_DAY


def jd_tt(t_ns) -> tuple[np.ndarray, np.ndarray]:
    """TT two-part Julian date: ``TT = UTC + (TAI-UTC) + 32.184 s``."""
    t = _as_ns_array(t_ns)
    jd1, rem = _split_days(t)
    return jd1, (rem + (tai_minus_utc_s(t) + TT_MINUS_TAI_S) * NS_PER_S) / NS_PER_DAY


def jd_ut1(t_ns, eop: "EOP | None" = None) -> tuple[np.ndarray, np.ndarray]:
    """UT1 two-part Julian date: ``UT1 = UTC + (UT1-UTC)``; ``eop=None`` means UT1 = UTC."""
    t = _as_ns_array(t_ns)
    jd1, rem = _split_days(t)
    if eop is None:
        return jd1, rem / NS_PER_DAY
    return jd1, (rem + eop.ut1_minus_utc_s(t) * NS_PER_S) / NS_PER_DAY


def decimal_year(t_ns) -> np.ndarray:
    """Decimal year of UTC epochs (calendar year + elapsed fraction of that year), for IGRF."""
    t = _as_ns_array(t_ns)
    dt64 = t.astype("datetime64[ns]")
    y = dt64.astype("datetime64[Y]")
    start = y.astype("datetime64[ns]").astype(np.int64)
    end = (y + 1).astype("datetime64[ns]").astype(np.int64)
    return 1970.0 + y.astype(np.int64) + (t - start) / (end - start)


# --------------------------------------------------------------------------------------------
# Earth orientation parameters
# --------------------------------------------------------------------------------------------

# finals2000A fixed-width fields, 1-based inclusive byte ranges (IERS ReadMe.finals2000A)
_F2000A = {
    "mjd": (8, 15),
    "pm_flag": (17, 17),
    "xp_a": (19, 27),
    "yp_a": (38, 46),
    "ut1_flag": (58, 58),
    "dut1_a": (59, 68),
    "nut_flag": (96, 96),
    "dx_a": (98, 106),
    "dy_a": (117, 125),
    "xp_b": (135, 144),
    "yp_b": (145, 154),
    "dut1_b": (155, 165),
    "dx_b": (166, 175),
    "dy_b": (176, 185),
}
_F2000A_WIDTH = 185


def _column(buf: np.ndarray, name: str, path, first_line: np.ndarray) -> np.ndarray:
    """Float column from the (rows, width) byte matrix; blanks -> NaN; errors name line:column."""
    a, b = _F2000A[name]
    sub = np.ascontiguousarray(buf[:, a - 1 : b])
    strings = sub.view(f"S{b - a + 1}").ravel()
    blank = np.all(sub == ord(" "), axis=1)
    out = np.full(strings.shape, np.nan)
    if (~blank).any():
        try:
            out[~blank] = strings[~blank].astype(float)
        except ValueError:
            for i in np.flatnonzero(~blank):
                try:
                    float(strings[i])
                except ValueError:
                    raise EOPError(
                        f"{where(path, int(first_line[i]), a)}: field {name} (columns {a}-{b}) "
                        f"is not a number: {strings[i].decode(errors='replace')!r}; is this an "
                        "IERS finals2000A file? Download a fresh finals2000A.all"
                    ) from None
    return out


@dataclass(frozen=True, eq=False)
class EOP:
    """IERS Earth-orientation table, daily nodes at UTC MJD, linearly interpolated.

    Node arrays (one entry per row): ``node_mjd_utc``, ``node_ut1_minus_utc_s``,
    ``node_xp_arcsec``, ``node_yp_arcsec``, optional ``node_dx_mas``/``node_dy_mas`` (CIP offsets
    w.r.t. IAU 2006/2000A; NaN = unknown -> 0), ``node_predicted`` (bool: an IERS prediction),
    and ``source`` (provenance string).
    UT1-UTC is interpolated as UT1-TAI (continuous across leap seconds) and converted back.
    Epochs outside the table raise ``EOPError``.
    """

    node_mjd_utc: np.ndarray
    node_ut1_minus_utc_s: np.ndarray
    node_xp_arcsec: np.ndarray
    node_yp_arcsec: np.ndarray
    node_dx_mas: np.ndarray | None = None
    node_dy_mas: np.ndarray | None = None
    node_predicted: np.ndarray | None = None
    source: str = "user-supplied EOP"

    def __post_init__(self):
        m = np.asarray(self.node_mjd_utc, dtype=float)
        if m.ndim != 1 or m.size < 2:
            raise EOPError("an EOP table needs at least two nodes (rows) to interpolate between")
        if np.any(np.diff(m) <= 0):
            raise EOPError(f"{self.source}: EOP MJDs are not strictly increasing; fix the file")
        for name in ("node_ut1_minus_utc_s", "node_xp_arcsec", "node_yp_arcsec"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != m.shape or not np.all(np.isfinite(v)):
                raise EOPError(f"{self.source}: EOP column {name} is missing values or has the wrong length")
        object.__setattr__(self, "node_mjd_utc", m)
        node_ns = np.round((m - MJD_UNIX_EPOCH) * 86400.0).astype(np.int64) * NS_PER_S
        # UT1-TAI is continuous through leap seconds; UT1-UTC jumps by 1 s
        object.__setattr__(self, "_node_ns", node_ns)
        with warnings.catch_warnings():  # predictions may outrun the leap-second table;
            warnings.simplefilter("ignore", LeapSecondTableExpiredWarning)  # warn when queried
            dat_nodes = tai_minus_utc_s(node_ns)
        object.__setattr__(
            self, "_ut1_minus_tai_s", np.asarray(self.node_ut1_minus_utc_s, float) - dat_nodes
        )

    @classmethod
    def constant(cls, ut1_minus_utc_s: float, xp_arcsec: float, yp_arcsec: float,
                 start_mjd: float = 41317.0, stop_mjd: float = 88069.0,
                 dx_mas: float = 0.0, dy_mas: float = 0.0, source: str = "constant EOP") -> "EOP":
        """Constant values (e.g. a published worked example) over ``[start_mjd, stop_mjd]``.

        Note: constant UT1-UTC across a leap second is honoured literally (UT1-TAI is not used).
        """
        m = np.array([start_mjd, stop_mjd], float)
        e = cls(m, np.full(2, ut1_minus_utc_s), np.full(2, xp_arcsec), np.full(2, yp_arcsec),
                np.full(2, dx_mas), np.full(2, dy_mas), np.zeros(2, bool), source)
        object.__setattr__(e, "_constant_dut1", float(ut1_minus_utc_s))
        return e

    # -- interpolation -------------------------------------------------------------------------
    def _weights(self, t_ns) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = _as_ns_array(t_ns)
        nodes = self._node_ns
        if t.size and (t.min() < nodes[0] or t.max() > nodes[-1]):
            lo, hi = np.datetime64(int(nodes[0]), "ns"), np.datetime64(int(nodes[-1]), "ns")
            bad = t.min() if t.min() < nodes[0] else t.max()
            raise EOPError(
                f"epoch {np.datetime64(int(bad), 'ns')} is outside the EOP table {self.source} "
                f"({lo} .. {hi}); use a finals2000A file that covers the data, or run without EOP"
            )
        i = np.clip(np.searchsorted(nodes, t, side="right") - 1, 0, nodes.size - 2)
        w = (t - nodes[i]) / (nodes[i + 1] - nodes[i])
        return t, i, w

    @staticmethod
    def _lerp(v, i, w):
        v = np.asarray(v, float)
        return v[i] + w * (v[i + 1] - v[i])

    def ut1_minus_utc_s(self, t_ns) -> np.ndarray:
        """UT1-UTC (s) at UTC epochs ``t_ns``, linear in UT1-TAI between daily nodes."""
        t, i, w = self._weights(t_ns)
        if hasattr(self, "_constant_dut1"):
            return np.full(t.shape, self._constant_dut1)
        return self._lerp(self._ut1_minus_tai_s, i, w) + tai_minus_utc_s(t)

    def polar_motion_rad(self, t_ns) -> tuple[np.ndarray, np.ndarray]:
        """Pole coordinates ``(xp, yp)`` in radians at ``t_ns`` (linear interpolation)."""
        _, i, w = self._weights(t_ns)
        return (self._lerp(self.node_xp_arcsec, i, w) * _ARCSEC_TO_RAD,
                self._lerp(self.node_yp_arcsec, i, w) * _ARCSEC_TO_RAD)

    def cip_offsets_rad(self, t_ns) -> tuple[np.ndarray, np.ndarray]:
        """Celestial pole offsets ``(dX, dY)`` in radians (0 where the file has none)."""
        t, i, w = self._weights(t_ns)
        if self.node_dx_mas is None or self.node_dy_mas is None:
            return np.zeros(t.shape), np.zeros(t.shape)
        dx = np.nan_to_num(np.asarray(self.node_dx_mas, float))
        dy = np.nan_to_num(np.asarray(self.node_dy_mas, float))
        return self._lerp(dx, i, w) * 1e-3 * _ARCSEC_TO_RAD, self._lerp(dy, i, w) * 1e-3 * _ARCSEC_TO_RAD

    def is_predicted(self, t_ns) -> np.ndarray:
        """True where either bracketing node holds IERS predictions rather than observations."""
        _, i, w = self._weights(t_ns)
        if self.node_predicted is None:
            return np.zeros(np.shape(w), bool)
        p = np.asarray(self.node_predicted, bool)
        return p[i] | (p[i + 1] & (w > 0))


def load_eop(path: str | Path) -> EOP:
    """Read an IERS ``finals2000A`` file (``.all``, ``.data`` or ``.daily``) -> :class:`EOP`.

    Fixed-width columns per the IERS ReadMe: MJD 8-15, PM flag 17, xp 19-27, yp 38-46 (arcsec),
    UT1 flag 58, UT1-UTC 59-68 (s), nutation flag 96, dX 98-106, dY 117-125 (mas), and the
    Bulletin B values 135-185, which are preferred where present (as IERS and astropy do).
    Rows past the end of the predictions (blank values) are dropped. Parsing is vectorised;
    a malformed field raises ``EOPError`` naming file:line:column.
    """
    path = Path(path)
    if re.fullmatch(r"finals\.(all|data|daily)", path.name):
        warnings.warn(
            f"{path.name} looks like the IAU 1980 'finals' series, whose columns 98-125 hold "
            "dPsi/dEps rather than dX/dY; use finals2000A.* with recon",
            UserWarning,
            stacklevel=2,
        )
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise EOPError(f"cannot read EOP file {path}: {exc}; pass an IERS finals2000A file") from exc
    lines = raw.replace(b"\r\n", b"\n").split(b"\n")
    lineno = np.arange(1, len(lines) + 1)
    keep = np.array([len(x.strip()) > 0 for x in lines], bool)
    lines = [x for x, k in zip(lines, keep) if k]
    lineno = lineno[keep]
    if not lines:
        raise EOPError(f"{path}: the EOP file is empty; download finals2000A.all from the IERS")
    short = [k for k, x in enumerate(lines) if len(x) < 68]
    if short:
        k = short[0]
        raise EOPError(
            f"{where(path, int(lineno[k]), len(lines[k]) + 1)}: line is {len(lines[k])} characters, "
            "too short for finals2000A (needs MJD and UT1-UTC up to column 68); is this the right file?"
        )
    padded = b"".join(x[:_F2000A_WIDTH].ljust(_F2000A_WIDTH) for x in lines)
    buf = np.frombuffer(padded, dtype=np.uint8).reshape(len(lines), _F2000A_WIDTH)
    col = {k: _column(buf, k, path, lineno) for k in _F2000A if not k.endswith("flag")}
    flags = {k: buf[:, _F2000A[k][0] - 1] for k in ("pm_flag", "ut1_flag", "nut_flag")}
    mjd = col["mjd"]
    if np.any(np.isnan(mjd)):
        k = int(np.flatnonzero(np.isnan(mjd))[0])
        raise EOPError(f"{where(path, int(lineno[k]), 8)}: the MJD field (columns 8-15) is blank")
    use_b = np.isfinite(col["dut1_b"]) & np.isfinite(col["xp_b"]) & np.isfinite(col["yp_b"])
    dut1 = np.where(use_b, col["dut1_b"], col["dut1_a"])
    xp = np.where(use_b, col["xp_b"], col["xp_a"])
    yp = np.where(use_b, col["yp_b"], col["yp_a"])
    dx = np.where(np.isfinite(col["dx_b"]), col["dx_b"], col["dx_a"])
    dy = np.where(np.isfinite(col["dy_b"]), col["dy_b"], col["dy_a"])
    valid = np.isfinite(dut1) & np.isfinite(xp) & np.isfinite(yp)
    if not valid.any():
        raise EOPError(f"{path}: no row has UT1-UTC and polar motion; is this a finals2000A file?")
    first, last = np.flatnonzero(valid)[[0, -1]]
    if not valid[first : last + 1].all():
        k = first + int(np.flatnonzero(~valid[first : last + 1])[0])
        raise EOPError(
            f"{where(path, int(lineno[k]), 19)}: polar motion or UT1-UTC is blank in the middle "
            "of the table; the file is damaged, download a fresh finals2000A"
        )
    sl = slice(first, last + 1)
    pred = ((flags["pm_flag"] == ord("P")) | (flags["ut1_flag"] == ord("P")))[sl] & ~use_b[sl]
    return EOP(mjd[sl], dut1[sl], xp[sl], yp[sl], dx[sl], dy[sl], pred, source=str(path))


def default_eop_path() -> Path:
    """Path of the ``finals2000A.all`` shipped by ``astropy-iers-data`` (for tests/explicit use).

    recon never loads it implicitly: the contract says EOP only come from a file the user names.
    """
    import astropy_iers_data

    return Path(astropy_iers_data.IERS_A_FILE)
