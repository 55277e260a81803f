"""Reader for IMU log CSV files (``recon imu``; contract v1).

Columns (any order, extra columns ignored): ``time`` - seconds (a plain number, any origin) or
ISO 8601 UTC (``2021-05-01T12:00:00.125Z``; naive strings are UTC); ``gyr_x, gyr_y, gyr_z``
(rad/s, body); ``acc_x, acc_y, acc_z`` (m/s^2, specific force); ``mag_x, mag_y, mag_z`` (any
consistent unit). Empty/``nan`` cells are missing samples (NaN, skipped by the estimators);
any other non-number is an error naming the line and column. Time must be strictly
increasing (a structural problem the estimators cannot flag around).
"""

from __future__ import annotations

import difflib
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import TelemetryError, where

__all__ = ["IMU_COLUMNS", "ImuLog", "read_imu_csv", "parse_imu_csv"]

IMU_COLUMNS = ("time", "gyr_x", "gyr_y", "gyr_z", "acc_x", "acc_y", "acc_z", "mag_x", "mag_y", "mag_z")


@dataclass(frozen=True)
class ImuLog:
    """An IMU log as arrays.

    ``t_s (N,)`` float seconds for the estimators (ISO times: seconds since the first sample);
    ``time_kind`` ``"seconds"`` or ``"iso"``; ``time_seconds (N,)`` the input seconds (float
    logs) or ``time_ns (N,)`` int64 UTC ns (ISO logs), to write the output ``time`` "as given";
    ``gyr_rad_s``, ``acc_m_s2``, ``mag`` ``(N, 3)``; ``source`` the path (or ``"<text>"``).
    """

    t_s: np.ndarray
    time_kind: str
    time_seconds: np.ndarray | None
    time_ns: np.ndarray | None
    gyr_rad_s: np.ndarray
    acc_m_s2: np.ndarray
    mag: np.ndarray
    source: str


def _line(i: int) -> int:
    return i + 2  # 1-based file line of data row i (line 1 is the header)


def _numbers(df: pd.DataFrame, col: str, path: str) -> np.ndarray:
    raw = df[col].str.strip()
    vals = pd.to_numeric(raw, errors="coerce").to_numpy(dtype=float)
    blank = (raw == "").to_numpy() | raw.str.lower().isin(["nan", "na", "null"]).to_numpy()
    bad = np.isnan(vals) & ~blank
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise TelemetryError(
            f"{where(path, _line(i), df.columns.get_loc(col) + 1)}: column {col!r} has {df[col].iloc[i]!r}, "
            "which is not a number; write a plain decimal number (or leave the cell empty for a missing sample)")
    return vals


def _times(df: pd.DataFrame, path: str):
    raw = df["time"].str.strip()
    col = df.columns.get_loc("time") + 1
    empty = (raw == "").to_numpy()
    if empty.any():
        i = int(np.flatnonzero(empty)[0])
        raise TelemetryError(f"{where(path, _line(i), col)}: empty time; every sample needs a time "
                             "(seconds or ISO 8601 UTC)")
    as_num = pd.to_numeric(raw, errors="coerce")
    if as_num.notna().all():
        secs = as_num.to_numpy(dtype=float)
        if not np.isfinite(secs).all():
            i = int(np.flatnonzero(~np.isfinite(secs))[0])
            raise TelemetryError(f"{where(path, _line(i), col)}: time {raw.iloc[i]!r} is not finite")
        return "seconds", secs, None, secs
    if as_num.notna().any() and as_num.isna().any():
        i = int(np.flatnonzero(as_num.notna().to_numpy() != as_num.notna().iloc[0])[0])
        raise TelemetryError(f"{where(path, _line(i), col)}: time {raw.iloc[i]!r} mixes numeric seconds and "
                             "ISO 8601 strings in one column; use one form for the whole file")
    ts = pd.to_datetime(raw, utc=True, errors="coerce", format="ISO8601")
    if ts.isna().any():
        i = int(np.flatnonzero(ts.isna().to_numpy())[0])
        raise TelemetryError(f"{where(path, _line(i), col)}: time {raw.iloc[i]!r} is neither seconds nor "
                             "ISO 8601 UTC; write e.g. 12.345 or 2021-05-01T12:00:00.125Z")
    ns = ts.to_numpy(dtype="datetime64[ns]").astype(np.int64)
    return "iso", None, ns, (ns - ns[0]) * 1e-9


def parse_imu_csv(text: str, path: str = "<text>") -> ImuLog:
    """Parse IMU CSV ``text`` (``path`` names it in messages); see the module docstring."""
    try:
        df = pd.read_csv(io.StringIO(text), dtype=str, keep_default_na=False, skipinitialspace=True)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise TelemetryError(f"{path}: not a readable CSV table ({exc}); the first line must be the header "
                             f"{','.join(IMU_COLUMNS)}") from None
    df.columns = [str(c).strip() for c in df.columns]
    missing = [c for c in IMU_COLUMNS if c not in df.columns]
    if missing:
        hints = []
        for m in missing:
            close = difflib.get_close_matches(m, list(df.columns), n=1)
            if close:
                hints.append(f"{close[0]!r} -> {m!r}?")
        hint = f" (did you mean {', '.join(hints)})" if hints else ""
        raise TelemetryError(
            f"{path}: missing column(s) {', '.join(missing)}; an IMU log needs {', '.join(IMU_COLUMNS)} "
            f"(time in seconds or ISO 8601 UTC, gyr_* rad/s, acc_* m/s^2, mag_* any unit); found: "
            f"{', '.join(df.columns) or 'none'}{hint}")
    if len(df) < 2:
        raise TelemetryError(f"{path}: {len(df)} data row(s); an IMU log needs at least 2 samples")
    kind, secs, ns, t_s = _times(df, path)
    d = np.diff(t_s)
    if np.any(d <= 0):
        i = int(np.flatnonzero(d <= 0)[0]) + 1
        what = "repeats" if d[i - 1] == 0 else "goes back from"
        raise TelemetryError(f"{where(path, _line(i), df.columns.get_loc('time') + 1)}: time {df['time'].iloc[i]!r} "
                             f"{what} the previous sample's {df['time'].iloc[i - 1]!r}; sort the log by time and "
                             "drop duplicate samples")
    vec = {g: np.stack([_numbers(df, f"{g}_{a}", path) for a in "xyz"], axis=1) for g in ("gyr", "acc", "mag")}
    return ImuLog(t_s, kind, secs, ns, vec["gyr"], vec["acc"], vec["mag"], path)


def read_imu_csv(path: str | Path) -> ImuLog:
    """Read an IMU log CSV file (optionally ``.gz``)."""
    p = Path(path)
    try:
        if p.suffix == ".gz":
            import gzip

            with gzip.open(p, "rt", encoding="utf-8") as fh:
                text = fh.read()
        else:
            text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise TelemetryError(f"{p}: no such file; give the path of an IMU log CSV") from None
    except (UnicodeDecodeError, OSError) as exc:
        raise TelemetryError(f"{p}: cannot read as UTF-8 text ({exc}); an IMU log is a CSV file") from None
    return parse_imu_csv(text, str(p))
