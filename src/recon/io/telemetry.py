"""Telemetry readers: Parquet, CSV (optionally gzipped) and CDF into one :class:`RawTelemetry`.

Columns are those of ``../shared/contract.md``: ``time``, ``mag_x/y/z`` (raw units) and the
optional ``gyro_x/y/z`` (rad/s), ``sun_x/y/z``, ``dipole_x/y/z`` (A m^2), ``mag_temp_C``.
Times become int64 UTC nanoseconds without Python loops (Arrow casts): Parquet timestamps of any
unit (tz-aware = UTC-normalised by Arrow, naive taken as UTC); CSV ISO 8601 (``Z`` or an offset;
strings without a zone are taken as UTC and that is logged); CDF ``CDF_EPOCH``, ``EPOCH16`` or
``TT2000`` through cdflib (leap seconds handled by cdflib).

Memory is bounded by reading in batches (Parquet ``iter_batches``, CSV ``pyarrow.csv.open_csv``
streaming) into preallocated / concatenated numpy arrays; only the needed columns are decoded.
The checks themselves are :func:`recon.ingest.ingest_arrays`.

A file that cannot be read as a table raises :class:`~recon.errors.TelemetryError` naming the
file and, for CSV, the line and column; wrong column names list the expected and found columns
with a "did you mean" suggestion.
"""

from __future__ import annotations

import csv
import difflib
import gzip
import io
import re
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from ..errors import TelemetryError, where
from .arrow_np import to_numpy
from ..ingest import IngestOptions, RawTelemetry, ingest_arrays

__all__ = ["RawTelemetry", "read_telemetry", "iter_batches", "REQUIRED", "OPTIONAL_GROUPS"]

REQUIRED = ("time", "mag_x", "mag_y", "mag_z")
#: RawTelemetry field -> its columns (all or none must be present)
OPTIONAL_GROUPS = {
    "gyro_rad_s": ("gyro_x", "gyro_y", "gyro_z"),
    "sun_body": ("sun_x", "sun_y", "sun_z"),
    "dipole_Am2": ("dipole_x", "dipole_y", "dipole_z"),
    "mag_temp_C": ("mag_temp_C",),
}
_NAT = np.iinfo(np.int64).min
_UNIT_HINTS = [
    (re.compile(r"^(mag|b)_?([xyz])_?(nt|nanotesla|ut|t)$", re.I),
     "mag_{1} must hold the raw magnetometer readings in engineering units (counts); the prior gain in "
     "mission.toml converts them to nT. If this file holds calibrated nT, write it as mag_{1} with "
     "gain_nT_per_unit = identity"),
    (re.compile(r"^gyro_?([xyz])_?(deg|dps|deg_s|degps)$", re.I),
     "gyro_{0} must be in rad/s (convert degrees per second with * pi / 180)"),
    (re.compile(r"^(mag_)?temp(erature)?(_k|_f)?$", re.I),
     "the sensor temperature column is mag_temp_C, in degrees Celsius"),
    (re.compile(r"^(epoch|timestamp|utc|datetime|date_time|t)$", re.I),
     "the time column is named 'time' (UTC; ISO 8601 with Z in CSV, a timestamp in Parquet)"),
]

BATCH_ROWS = 1 << 20


def _suggest(missing: str, found: list[str]) -> str:
    low = {f.lower(): f for f in found}
    if missing.lower() in low:
        return f"'{low[missing.lower()]}' (names are case-sensitive)"
    m = difflib.get_close_matches(missing, found, n=1, cutoff=0.6) or difflib.get_close_matches(
        missing.lower(), list(low), n=1, cutoff=0.6)
    return f"'{low.get(m[0], m[0])}'" if m else ""


def resolve_columns(found: list[str], source: str) -> tuple[dict[str, tuple[str, ...]], list[str]]:
    """Check a header against the contract.

    Returns ``{field: columns}`` for the fields present (``"time"``, ``"mag_raw"`` and the
    optional groups) and log lines (ignored columns). Raises :class:`TelemetryError` listing the
    expected columns, the ones found and a "did you mean" for each missing one.
    """
    fs = list(found)
    missing = [c for c in REQUIRED if c not in fs]
    partial = {k: [c for c in cols if c not in fs] for k, cols in OPTIONAL_GROUPS.items()
               if any(c in fs for c in cols) and not all(c in fs for c in cols)}
    if missing or partial:
        head = ("not a telemetry table: none of the expected columns was found" if len(missing) == len(REQUIRED)
                else "the telemetry table does not have the expected columns")
        lines = [f"{source}: {head}."]
        if missing:
            lines.append(f"  missing required column(s): {', '.join(missing)}")
        for k, cols in partial.items():
            lines.append(f"  incomplete optional group {'/'.join(OPTIONAL_GROUPS[k])}: missing {', '.join(cols)}")
        for c in missing + [c for cols in partial.values() for c in cols]:
            s = _suggest(c, fs)
            if s:
                lines.append(f"  '{c}': did you mean {s}?")
        for f in fs:
            for rx, hint in _UNIT_HINTS:
                mm = rx.match(f)
                if mm and f not in REQUIRED:
                    lines.append(f"  column '{f}': " + hint.format(*(g.lower() if g else g for g in mm.groups())))
        lines.append(f"  expected: {', '.join(REQUIRED)} and optionally "
                     + ", ".join("/".join(c) for c in OPTIONAL_GROUPS.values()))
        lines.append(f"  found: {', '.join(fs) if fs else '(no columns)'}")
        raise TelemetryError("\n".join(lines))
    out = {"time": ("time",), "mag_raw": REQUIRED[1:]}
    for k, cols in OPTIONAL_GROUPS.items():
        if all(c in fs for c in cols):
            out[k] = cols
    used = {c for cols in out.values() for c in cols}
    extra = [f for f in fs if f not in used]
    log = [f"ignored column(s) not in the contract: {', '.join(extra)}"] if extra else []
    return out, log


# ------------------------------------------------------------------------------- conversion


def _time_to_ns(arr: pa.Array | pa.ChunkedArray, source: str) -> np.ndarray:
    """Arrow timestamp (any unit, any tz) or ISO strings -> int64 UTC ns, NaT for nulls."""
    typ = arr.type
    if pa.types.is_timestamp(typ):
        a = pc.cast(arr, pa.timestamp("ns", tz=typ.tz)) if typ.unit != "ns" else arr
    elif pa.types.is_string(typ) or pa.types.is_large_string(typ):
        try:
            a = pc.cast(arr, pa.timestamp("ns", tz="UTC"))
        except pa.ArrowInvalid as e:
            raise TelemetryError(f"{source}: column 'time' has text that is not ISO 8601 UTC ({e}); write e.g. "
                                 "1994-04-10T05:10:06.062500Z") from None
    else:
        raise TelemetryError(
            f"{source}: column 'time' has type {typ}; expected a timestamp (UTC). If it holds POSIX seconds "
            "or nanoseconds, store it as a timestamp, e.g. pandas.to_datetime(df.time, unit='s', utc=True)"
        )
    a = a.cast(pa.int64()) if isinstance(a, pa.Array) else pc.cast(a, pa.int64())
    return to_numpy(a, null=_NAT)


def _float(arr, name: str, source: str) -> np.ndarray:
    if not (pa.types.is_floating(arr.type) or pa.types.is_integer(arr.type) or pa.types.is_null(arr.type)):
        raise TelemetryError(f"{source}: column '{name}' has type {arr.type}; expected numbers")
    return to_numpy(pc.cast(arr, pa.float64()))


def _batch_to_numpy(batch: pa.RecordBatch, spec: dict[str, tuple[str, ...]], source: str) -> dict[str, np.ndarray]:
    out = {"time": _time_to_ns(batch.column("time"), source)}
    for k, cols in spec.items():
        if k == "time":
            continue
        vals = [_float(batch.column(c), c, source) for c in cols]
        out[k] = vals[0] if len(vals) == 1 else np.column_stack(vals)
    return out


# ----------------------------------------------------------------------------------- Parquet


def _parquet_batches(path: Path, batch_rows: int) -> Iterator[tuple[dict, list[str]]]:
    try:
        pf = pq.ParquetFile(path)
        names = pf.schema_arrow.names
    except (pa.ArrowException, OSError) as e:
        raise TelemetryError(
            f"{path}: not a readable Parquet file ({e}). If it was copied or downloaded, the copy may be "
            "truncated: fetch it again; if it is CSV, name it .csv"
        ) from None
    spec, log = resolve_columns(names, str(path))
    cols = [c for cs in spec.values() for c in cs]
    yield_first = True
    try:
        for batch in pf.iter_batches(batch_size=batch_rows, columns=cols):
            yield _batch_to_numpy(batch, spec, str(path)), (log if yield_first else [])
            yield_first = False
    except (pa.ArrowException, OSError) as e:
        raise TelemetryError(f"{path}: the Parquet file is damaged or truncated ({e}); fetch it again") from None
    if yield_first:  # no rows
        yield {"time": np.zeros(0, np.int64), "mag_raw": np.zeros((0, 3))}, log


# --------------------------------------------------------------------------------------- CSV


def _open_text(path: Path):
    if path.suffix == ".gz":
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8", errors="replace", newline="")
    return open(path, encoding="utf-8", errors="replace", newline="")


def _csv_header(path: Path) -> tuple[list[str], str | None]:
    try:
        raw = (gzip.open(path, "rb") if path.suffix == ".gz" else open(path, "rb")).read(1 << 16)
    except (OSError, EOFError) as e:
        raise TelemetryError(f"{path}: cannot read the file ({e})") from None
    if not raw.strip():
        raise TelemetryError(f"{where(path, 1)}: the file is empty; expected a CSV header line "
                             f"'{','.join(REQUIRED)},...'")
    if b"\x00" in raw or raw.startswith(b"PAR1"):
        raise TelemetryError(f"{where(path, 1)}: not a CSV table (binary content"
                             + ("; this is a Parquet file, name it .parquet" if raw.startswith(b"PAR1") else "") + ")")
    text = raw.decode("utf-8", errors="replace")
    lines = text.splitlines()
    header = next(csv.reader([lines[0]]))
    header = [h.strip().lstrip("\ufeff") for h in header]
    if len(header) == 1:
        sep = next((s for s in (";", "\t", "|") if s in lines[0]), None)
        hint = f" (it looks separated by {sep!r}; recon reads comma-separated values)" if sep else ""
        raise TelemetryError(
            f"{where(path, 1)}: not a comma-separated table{hint}; the first line should be a header like "
            f"'{','.join(REQUIRED)}'; found {lines[0][:80]!r}")
    first = next(csv.reader([lines[1]]), None) if len(lines) > 1 else None
    tval = first[header.index("time")] if first and "time" in header and len(first) > header.index("time") else None
    return header, tval


def _csv_diagnose(path: Path, header: list[str], err: Exception) -> TelemetryError:
    """Find the first offending line/column with the (slow) csv module; only on the error path."""
    n = len(header)
    numeric = {c for cols in list(OPTIONAL_GROUPS.values()) + [REQUIRED[1:]] for c in cols}
    iso = re.compile(r"^\d{4}-\d\d-\d\d[T ]\d\d:\d\d(:\d\d(\.\d+)?)?(Z|[+-]\d\d:?\d\d)?$")
    nulls = {"", "nan", "NaN", "NAN", "NA", "null", "NULL", "inf", "-inf", "Inf", "-Inf"}
    with _open_text(path) as fh:
        data = fh.read()
    truncated = not data.endswith("\n")
    rd = csv.reader(io.StringIO(data))
    next(rd, None)
    last = 1
    for fields in rd:
        line = rd.line_num
        last = line
        if len(fields) != n:
            tail = " — the file ends here without a newline: it looks truncated, fetch it again" if truncated and \
                rd.line_num == data.count("\n") + 1 else ""
            col = min(len(fields), n) + (1 if len(fields) < n else 0)
            return TelemetryError(
                f"{where(path, line, col)}: expected {n} comma-separated fields ({', '.join(header)}), found "
                f"{len(fields)}{tail}")
        for j, (name, v) in enumerate(zip(header, fields)):
            v = v.strip()
            if name == "time":
                if v and not iso.match(v):
                    return TelemetryError(f"{where(path, line, j + 1)}: time {v!r} is not ISO 8601 UTC; write e.g. "
                                          "1994-04-10T05:10:06.062500Z")
            elif name in numeric and v not in nulls:
                try:
                    float(v)
                except ValueError:
                    return TelemetryError(f"{where(path, line, j + 1)}: column '{name}' value {v!r} is not a number "
                                          "(leave the field empty or write NaN for a missing value)")
    return TelemetryError(f"{where(path, last)}: cannot read the CSV table ({err})")


def _csv_batches(path: Path, batch_rows: int) -> Iterator[tuple[dict, list[str]]]:
    header, tval = _csv_header(path)
    spec, log = resolve_columns(header, str(path))
    log = list(log)
    naive = tval is not None and not re.search(r"(Z|[+-]\d\d:?\d\d)$", tval.strip())
    if naive:
        log.append("CSV time strings carry no zone designator ('Z'); they are taken as UTC")
    cols = [c for cs in spec.values() for c in cs]
    types = {c: pa.float64() for c in cols}
    types["time"] = pa.timestamp("ns") if naive else pa.timestamp("ns", tz="UTC")
    conv = pacsv.ConvertOptions(
        column_types=types, include_columns=cols, timestamp_parsers=[pacsv.ISO8601],
        null_values=["", "nan", "NaN", "NAN", "NA", "null", "NULL"], strings_can_be_null=False,
    )
    ropt = pacsv.ReadOptions(block_size=max(batch_rows * 48, 1 << 14), use_threads=True)  # ~48 bytes a row
    first = True
    try:
        reader = pacsv.open_csv(path, read_options=ropt, convert_options=conv)
        for batch in reader:
            yield _batch_to_numpy(batch, spec, str(path)), (log if first else [])
            first = False
    except pa.ArrowInvalid as e:
        raise _csv_diagnose(path, header, e) from None
    if first:
        yield {"time": np.zeros(0, np.int64), "mag_raw": np.zeros((0, 3))}, log


# --------------------------------------------------------------------------------------- CDF


def _cdf_arrays(path: Path) -> tuple[dict[str, np.ndarray], list[str]]:
    try:
        import cdflib
    except ImportError:  # pragma: no cover - optional dependency
        raise TelemetryError(f"{path}: reading CDF needs the optional package cdflib (pip install cdflib)") from None
    try:
        cdf = cdflib.CDF(str(path))
        info = cdf.cdf_info()
        names = list(info.zVariables) + list(info.rVariables)
    except Exception as e:  # cdflib raises plain exceptions on damaged files
        raise TelemetryError(f"{path}: not a readable CDF file ({e}); fetch it again") from None
    found = list(names)
    lower = {n.lower(): n for n in names}
    log = []
    # A CDF usually names its time variable Epoch and may hold mag as one (N, 3) variable.
    if "time" not in names and "epoch" in lower:
        found = ["time" if n == lower["epoch"] else n for n in found]
        log.append(f"CDF variable '{lower['epoch']}' used as the time column")
    vec = None
    if not all(c in names for c in REQUIRED[1:]) and "mag" in names:
        vec = "mag"
        found = [n for n in found if n != "mag"] + list(REQUIRED[1:])
    spec, extra = resolve_columns(found, str(path))
    log += extra
    tname = "time" if "time" in names else lower["epoch"]
    try:
        ep = cdf.varget(tname)
        t = np.asarray(cdflib.cdfepoch.to_datetime(ep)).astype("datetime64[ns]").astype(np.int64)
        out = {"time": t}
        if vec:
            m = np.asarray(cdf.varget(vec), dtype=float)
            if m.ndim != 2 or m.shape[1] != 3:
                raise TelemetryError(f"{path}: CDF variable 'mag' has shape {m.shape}; expected (N, 3)")
            out["mag_raw"] = m
        else:
            out["mag_raw"] = np.column_stack([np.asarray(cdf.varget(c), float) for c in REQUIRED[1:]])
        for k, cols in spec.items():
            if k in ("time", "mag_raw"):
                continue
            vals = [np.asarray(cdf.varget(c), float) for c in cols]
            out[k] = vals[0] if len(vals) == 1 else np.column_stack(vals)
    except TelemetryError:
        raise
    except Exception as e:
        raise TelemetryError(f"{path}: cannot read CDF variables ({e})") from None
    return out, log


# ----------------------------------------------------------------------------------- public


def _kind(path: Path) -> str:
    suf = "".join(path.suffixes[-2:]).lower()
    if suf.endswith((".parquet", ".pq")):
        return "parquet"
    if suf.endswith((".csv", ".csv.gz", ".txt")):
        return "csv"
    if suf.endswith(".cdf"):
        return "cdf"
    try:
        head = path.read_bytes()[:8] if path.stat().st_size < 8 else open(path, "rb").read(8)
    except OSError as e:
        raise TelemetryError(f"{path}: cannot read the file ({e.strerror})") from None
    if head.startswith(b"PAR1"):
        return "parquet"
    if head[:4] in (b"\xcd\xf3\x00\x01", b"\xcd\xf2\x60\x02", b"\x00\x00\xff\xff"):
        return "cdf"
    return "csv"


def iter_batches(path: str | Path, batch_rows: int = BATCH_ROWS) -> Iterator[tuple[dict[str, np.ndarray], list[str]]]:
    """Stream a telemetry file as ``({"time": int64 ns, "mag_raw": (n,3), ...}, log_lines)`` batches.

    Raw, unchecked and in file order; :func:`read_telemetry` concatenates and checks them. CDF
    files are read whole (cdflib reads variables at once).
    """
    p = Path(path)
    if not p.exists():
        raise TelemetryError(f"{p}: no such telemetry file")
    kind = _kind(p)
    if kind == "parquet":
        yield from _parquet_batches(p, batch_rows)
    elif kind == "csv":
        yield from _csv_batches(p, batch_rows)
    else:
        yield _cdf_arrays(p)


def read_telemetry(path: str | Path, options: IngestOptions | None = None,
                   batch_rows: int = BATCH_ROWS) -> RawTelemetry:
    """Read and check one telemetry file (Parquet, CSV/CSV.gz or CDF) -> :class:`RawTelemetry`.

    The file type comes from the suffix (else from the first bytes). Every defect found is a
    flag plus a line in ``RawTelemetry.log`` (see :mod:`recon.ingest`).
    """
    p = Path(path)
    total = None
    if _kind(p) == "parquet" and p.exists():
        try:
            total = pq.ParquetFile(p).metadata.num_rows
        except (pa.ArrowException, OSError):
            total = None  # the reader raises the helpful error
    parts: dict[str, list[np.ndarray]] = {}
    cols: dict[str, np.ndarray] = {}
    filled = 0
    log: list[str] = []
    for arrays, lines in iter_batches(p, batch_rows):
        log += lines
        n = arrays["time"].shape[0]
        if total is not None:  # preallocate: no concatenation copy (memory bound for a day at 128 Hz)
            if not cols:
                cols = {k: np.empty((total, *v.shape[1:]), v.dtype) for k, v in arrays.items()}
            for k, v in arrays.items():
                cols[k][filled:filled + n] = v
            filled += n
        else:
            for k, v in arrays.items():
                parts.setdefault(k, []).append(v)
    if total is not None:
        cols = {k: v[:filled] for k, v in cols.items()} if cols else {"time": np.zeros(0, np.int64)}
    else:
        cols = {k: (v[0] if len(v) == 1 else np.concatenate(v)) for k, v in parts.items()}
        del parts
    if cols["time"].size == 0:
        raise TelemetryError(f"{p}: the telemetry table has a header but no rows")
    t = cols.pop("time")
    mag = cols.pop("mag_raw")
    return ingest_arrays(t, mag, options=options, source=str(p), log=log,
                         columns=tuple(["time", "mag_raw", *cols]), **cols)
