"""``recon field``: IGRF-14 at the points of a CSV table (contract v1)."""

from __future__ import annotations

import io

import click
import numpy as np
import pandas as pd

from ..errors import InputError, OutOfRangeError, where
from ..field import IGRF_VALID_RANGE, field_model_id, igrf_ned_decimal_year
from ..io.atomic import write_text_atomic
from ..time import decimal_year, to_ns
from . import main

OUT_COLUMNS = ("b_north_nT", "b_east_nT", "b_down_nT")


def _line(i: int) -> int:
    """1-based file line of data row ``i`` (line 1 is the header)."""
    return i + 2


def _numbers(df: pd.DataFrame, col: str, path: str) -> np.ndarray:
    """A column as floats; empty cells become NaN, anything else unparsable is an error."""
    raw = df[col].str.strip()
    vals = pd.to_numeric(raw, errors="coerce").to_numpy(dtype=float)
    bad = np.isnan(vals) & (raw != "").to_numpy() & ~raw.str.lower().isin(["nan", "na"]).to_numpy()
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(
            f"{where(path, _line(i), df.columns.get_loc(col) + 1)}: column {col!r} has {df[col].iloc[i]!r}, "
            "which is not a number; give a plain decimal number (or leave the cell empty for a "
            "missing sample)"
        )
    return vals


def _years(df: pd.DataFrame, path: str) -> tuple[np.ndarray, bool]:
    """The ``time`` column as decimal years, and whether it was numeric.

    ISO 8601 UTC strings (``Z``, offsets or naive = UTC) go through :func:`recon.time.to_ns`;
    a column whose every non-empty cell is a number is read as decimal years.
    """
    raw = df["time"].str.strip()
    col = df.columns.get_loc("time") + 1
    present = (raw != "").to_numpy()
    as_num = pd.to_numeric(raw[present], errors="coerce")
    years = np.full(len(df), np.nan)
    if present.any() and as_num.notna().all():
        years[present] = as_num.to_numpy(dtype=float)  # numeric time column = decimal years
        return years, True
    strings = raw[present].to_numpy(dtype=str)
    try:
        t_ns = to_ns(strings)
    except InputError:
        rows = np.flatnonzero(present)
        for j, s in enumerate(strings):
            try:
                to_ns(np.array([s]))
            except InputError as exc:
                raise InputError(
                    f"{where(path, _line(int(rows[j])), col)}: time {str(s)!r} is not ISO 8601 UTC ({exc}); "
                    "write e.g. 2016-01-01T00:28:00Z (naive times are UTC) or a decimal year like 2016.0"
                ) from None
        raise
    years[present] = decimal_year(t_ns)
    return years, False


def compute(text: str, path: str, geocentric: bool) -> str:
    """The output CSV text for input CSV ``text`` (``path`` names it in messages)."""
    df = pd.read_csv(io.StringIO(text), dtype=str, keep_default_na=False)
    third = "r_km" if geocentric else "alt_km"
    expected = ["time", "lat_deg", "lon_deg", third]
    missing = [c for c in expected if c not in df.columns]
    if missing:
        kind = "geocentric (--geocentric)" if geocentric else "geodetic WGS84"
        hint = " (r_km found: add --geocentric?)" if (not geocentric and "r_km" in df.columns) else ""
        hint = " (alt_km found: drop --geocentric?)" if (geocentric and "alt_km" in df.columns) else hint
        raise InputError(
            f"{path}: missing column(s) {', '.join(missing)}; a {kind} input needs the columns "
            f"{', '.join(expected)} (found: {', '.join(map(str, df.columns)) or 'none'}){hint}"
        )
    clash = [c for c in OUT_COLUMNS if c in df.columns]
    if clash:
        raise InputError(f"{path}: input already has column(s) {', '.join(clash)}; rename or drop them")
    years, numeric = _years(df, path)
    lo, hi = IGRF_VALID_RANGE
    out_of_range = np.isfinite(years) & ((years < lo) | (years > hi))
    if out_of_range.any():
        i = int(np.flatnonzero(out_of_range)[0])
        raise OutOfRangeError(
            f"{where(path, _line(i), df.columns.get_loc('time') + 1)}: time {df['time'].iloc[i]!r} "
            f"(decimal year {years[i]:.4f}) is outside the IGRF-14 validity {lo:.1f}-{hi:.1f}; "
            "give times from 1900-01-01 to 2030-01-01 UTC"
            + (" (a numeric time column is read as decimal years, not POSIX seconds)" if numeric else "")
        )
    lat = _numbers(df, "lat_deg", path)
    lon = _numbers(df, "lon_deg", path)
    h = _numbers(df, third, path)
    bad_lat = np.abs(lat) > 90.0
    if bad_lat.any():
        i = int(np.flatnonzero(bad_lat)[0])
        raise OutOfRangeError(
            f"{where(path, _line(i), df.columns.get_loc('lat_deg') + 1)}: "
            f"lat_deg = {df['lat_deg'].iloc[i]!r} is outside [-90, 90]; latitude is in degrees north"
        )
    if geocentric:
        bad_r = np.isfinite(h) & (h <= 0.0)
        if bad_r.any():
            i = int(np.flatnonzero(bad_r)[0])
            raise OutOfRangeError(
                f"{where(path, _line(i), df.columns.get_loc('r_km') + 1)}: r_km = {df['r_km'].iloc[i]!r}; "
                "the geocentric radius must be > 0 km (e.g. 6371.2 + altitude)"
            )
    if len(df):
        kw = {"r_km": h} if geocentric else {"alt_km": h}
        b = igrf_ned_decimal_year(years, lat, lon, geodetic=not geocentric, **kw)
    else:
        b = np.empty((0, 3))
    out = df.copy()
    for k, name in enumerate(OUT_COLUMNS):
        out[name] = b[:, k]
    n_bad = int(np.isnan(b).any(axis=1).sum())
    if n_bad:
        click.echo(
            f"recon field: warning: {n_bad} row(s) with a missing time or position give empty field cells",
            err=True,
        )
    return out.to_csv(index=False, float_format="%.6f", lineterminator="\n")


@main.command("field")
@click.argument("in_csv", metavar="IN.csv", type=click.Path(exists=True, dir_okay=False))
@click.option(
    "-o",
    "--output",
    "out_csv",
    metavar="OUT.csv",
    required=True,
    type=click.Path(dir_okay=False),
    help="Output CSV (written atomically).",
)
@click.option(
    "--geocentric", is_flag=True, help="Input is geocentric latitude + r_km; output in geocentric NED."
)
def field_command(in_csv: str, out_csv: str, geocentric: bool) -> None:
    """IGRF-14 main field at the points of IN.csv.

    \b
    Input columns (others are copied through):
      time      UTC, ISO 8601 (e.g. 2016-01-01T00:28:00Z; no suffix = UTC),
                or a decimal year (e.g. 2016.25) if the whole column is numeric
      lat_deg   latitude, degrees north: WGS84 geodetic (default) or
                geocentric with --geocentric
      lon_deg   longitude, degrees east
      alt_km    height above the WGS84 ellipsoid, km (default), or
      r_km      geocentric radius, km (with --geocentric)
    Output: IN's columns in the same order plus b_north_nT, b_east_nT, b_down_nT,
    the field in nT in local north-east-down axes: geodetic NED (ellipsoid normal)
    by default, geocentric NED (radial) with --geocentric.

    Model: IGRF-14 (IAGA 2024) to degree 13, valid 1900.0-2030.0 (2025-2030 uses the
    predicted secular variation); dates outside are refused. Rows with an empty time
    or position give empty field cells.
    """
    with open(in_csv, encoding="utf-8") as fh:
        text = fh.read()
    write_text_atomic(out_csv, compute(text, in_csv, geocentric))
    click.echo(f"recon field: {out_csv} ({field_model_id()})", err=True)
