"""``recon orbit``: ephemeris on a regular UTC grid from a TLE/OMM file (thin: parse, call, write)."""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import click
import numpy as np

from .. import __version__
from ..errors import InputError
from . import main

_MAX_ROWS = 20_000_000
_NO_EOP = "none: UT1=UTC, no polar motion"

_HELP = """Orbit ephemeris from element sets (TLE or OMM) on a regular UTC time grid.

TLE is a two-/three-line element file (checksums verified) or a CCSDS OMM (XML, KVN, JSON);
each time uses the element set whose epoch is nearest. SGP4 (Vallado 2006, WGS-72) gives TEME,
rotated to GCRS (IAU 2006/2000A, CIO based) and ITRS (GMST82 + polar motion).

\b
Columns (one row per step from --start, both ends included when --stop is on the grid):
  time                      UTC, timestamp[ns, UTC]
  r_gcrs_{x,y,z}_km         position, GCRS, km
  v_gcrs_{x,y,z}_km_s       velocity, GCRS, km/s
  r_itrs_{x,y,z}_km         position, ITRS (Earth-fixed), km
  lat_deg, lon_deg, alt_km  geodetic latitude/longitude (deg) and height (km), WGS84
  sun_gcrs_{x,y,z}          unit vector Earth->Sun, GCRS (apparent direction)
  eclipse                   bool, satellite in umbra or penumbra (conical shadow)
  sgp4_error                0 = ok, else the SGP4 error code (row values are NaN)
  tle_age_days              time minus the epoch of the element set used, days

Without --eop, UT1 = UTC and polar motion is zero (the Parquet metadata says which).
An output name ending in .csv writes CSV (ISO 8601 times with Z) instead of Parquet.
"""


def _grid(start_ns: int, stop_ns: int, step_s: float) -> np.ndarray:
    if not np.isfinite(step_s) or step_s <= 0:
        raise InputError(f"--step-s must be a positive number of seconds (got {step_s})")
    step_ns = int(round(step_s * 1e9))
    if step_ns <= 0:
        raise InputError(f"--step-s {step_s} is below 1 ns; give a step of at least 1e-9 s")
    if stop_ns < start_ns:
        raise InputError("--stop is before --start; give a stop time at or after the start")
    n = (stop_ns - start_ns) // step_ns + 1
    if n > _MAX_ROWS:
        raise InputError(f"{n} rows requested (limit {_MAX_ROWS}); use a larger --step-s or a shorter span")
    return start_ns + np.arange(n, dtype=np.int64) * step_ns


@main.command("orbit", help=_HELP)
@click.argument("tle", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--start", required=True, help="first time, ISO 8601 UTC, e.g. 2024-03-01T00:00:00Z")
@click.option("--stop", required=True, help="last time, ISO 8601 UTC (included when on the grid)")
@click.option("--step-s", "step_s", type=float, required=True, help="grid step in seconds")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="EPHEM.parquet (or .csv)")
@click.option("--eop", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="IERS finals2000A EOP file for UT1-UTC and polar motion")
@click.option("--norad-id", type=int, default=None, help="select one satellite of a multi-satellite file")
@click.option("--max-age-days", type=float, default=3.0, show_default=True,
              help="warn when a time is further than this from its element set's epoch")
def orbit_command(tle: Path, start: str, stop: str, step_s: float, output: Path, eop: Path | None,
                  norad_id: int | None, max_age_days: float) -> None:
    from ..io.atomic import write_parquet_atomic, write_text_atomic
    from ..io.tle import read_elements
    from ..orbit import StaleElementsWarning, orbit_gcrs
    from ..sun import shadow, sun_gcrs_km
    from ..time import load_eop, to_ns

    t0, t1 = (int(x) for x in to_ns([start, stop]))
    t = _grid(t0, t1, step_s)
    sets = read_elements(tle, norad_id=norad_id)
    eop_obj = load_eop(eop) if eop is not None else None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", StaleElementsWarning)
        eph = orbit_gcrs(sets, t, eop=eop_obj, max_age_days=max_age_days)
    for w in caught:
        if issubclass(w.category, StaleElementsWarning):
            click.echo(f"recon: warning: {w.message}", err=True)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    sun_km = sun_gcrs_km(t)
    sun_unit = sun_km / np.linalg.norm(sun_km, axis=1, keepdims=True)
    ok = eph.sgp4_error == 0
    eclipse = np.zeros(t.size, dtype=bool)
    if ok.any():
        eclipse[ok] = shadow(eph.r_gcrs_km[ok], sun_km[ok]).eclipse
    n_bad = int((~ok).sum())
    if n_bad:
        click.echo(f"recon: warning: SGP4 failed for {n_bad} of {t.size} rows (sgp4_error != 0, "
                   "values NaN)", err=True)

    cols: dict[str, np.ndarray] = {}
    for name, arr in (("r_gcrs", eph.r_gcrs_km), ("v_gcrs", eph.v_gcrs_km_s), ("r_itrs", eph.r_itrs_km)):
        unit = "km_s" if name.startswith("v") else "km"
        for k, ax in enumerate("xyz"):
            cols[f"{name}_{ax}_{unit}"] = arr[:, k]
    cols["lat_deg"], cols["lon_deg"], cols["alt_km"] = eph.lat_deg, eph.lon_deg, eph.alt_km
    for k, ax in enumerate("xyz"):
        cols[f"sun_gcrs_{ax}"] = sun_unit[:, k]
    cols["eclipse"] = eclipse
    cols["sgp4_error"] = eph.sgp4_error.astype(np.int8)
    cols["tle_age_days"] = eph.age_days

    used = sorted(set(int(i) for i in np.unique(eph.set_index)))
    meta = {
        "recon:version": __version__,
        "recon:command": "orbit",
        "recon:tle_file": str(tle),
        "recon:tle_sha256": hashlib.sha256(tle.read_bytes()).hexdigest(),
        "recon:tle_lines": [
            {"name": sets[i].name, "epoch": sets[i].epoch_iso, "line1": sets[i].line1, "line2": sets[i].line2}
            for i in used
        ],
        "recon:eop": eop_obj.source if eop_obj is not None else _NO_EOP,
        "recon:propagator": "SGP4 (Vallado 2006) via python-sgp4, WGS-72, improved mode; TEME",
        "recon:frames": "GCRS: IAU 2006/2000A CIO based (ERFA); ITRS: GMST82 + polar motion; geodetic WGS84",
        "recon:grid": {"start": start, "stop": stop, "step_s": step_s, "rows": int(t.size)},
    }
    if output.suffix.lower() == ".csv":
        import pandas as pd

        df = pd.DataFrame(cols)
        unit = "ns" if np.any(t % 1000) else "us"
        df.insert(0, "time", np.datetime_as_string(t.astype("datetime64[ns]"), unit=unit, timezone="UTC"))
        write_text_atomic(output, df.to_csv(index=False, float_format="%.12g"))
    else:
        import pyarrow as pa

        arrays = {"time": pa.array(t, type=pa.timestamp("ns", tz="UTC"))}
        arrays.update({k: pa.array(v) for k, v in cols.items()})
        write_parquet_atomic(output, pa.table(arrays), meta)
    click.echo(f"recon: wrote {t.size} rows to {output}", err=True)
