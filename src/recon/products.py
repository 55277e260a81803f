"""Pass products as Arrow tables with the contract schema, and their provenance.

``attitude`` (one row per telemetry sample; ``../shared/contract.md``)::

    time                      timestamp[ns, UTC]
    qx, qy, qz, qw            float64   body orientation in GCRS, R.apply(v_body) = v_gcrs, qw >= 0
    wx, wy, wz                float64   body rates w.r.t. inertial space, body frame, rad/s
    sigma_x/y/z_deg           float64   1-sigma attitude uncertainty about the body axes, deg
    disturbed                 bool      field-disturbed sample, not used in the update -- except inside a
                                        spinner's current crossing found by its sheet edges, processed as
                                        without the flag (the extra column ``used``: used at full weight)
    eclipse                   bool
    res_x/y/z_nT              float64   measured minus modelled field, body frame, nT
    spin_inertia_kgm2         float64   estimated spin-axis moment of inertia, kg m^2

``events`` (one row per interval or instant; ``start == stop`` for instants)::

    start, stop               timestamp[ns, UTC]
    kind                      string    one of EVENT_KINDS
    detail                    string    free text (numbers a human checks)

Extra columns may follow the contract columns (e.g. ``quality`` bits); readers select by name.
Writing goes through :func:`recon.io.atomic.write_parquet_atomic` (temporary file + rename) with
``recon:`` provenance metadata (:func:`provenance`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from . import __version__
from .errors import InputError
from .io.arrow_np import from_numpy, string_array, to_numpy
from .io.atomic import read_provenance, write_parquet_atomic
from .rotations import quat_positive

TIME_TYPE = pa.timestamp("ns", tz="UTC")

ATTITUDE_COLUMNS = (
    "time", "qx", "qy", "qz", "qw", "wx", "wy", "wz",
    "sigma_x_deg", "sigma_y_deg", "sigma_z_deg", "disturbed", "eclipse",
    "res_x_nT", "res_y_nT", "res_z_nT", "spin_inertia_kgm2",
)
ATTITUDE_SCHEMA = pa.schema(
    [pa.field("time", TIME_TYPE, nullable=False)]
    + [pa.field(c, pa.float64()) for c in ATTITUDE_COLUMNS[1:11]]
    + [pa.field("disturbed", pa.bool_(), nullable=False), pa.field("eclipse", pa.bool_(), nullable=False)]
    + [pa.field(c, pa.float64()) for c in ATTITUDE_COLUMNS[13:]]
)

EVENT_KINDS = (
    "disturbance",       # CUSUM-flagged field-aligned-current interval (thesis ch. 7)
    "eclipse_entry",     # instant (sub-sample interpolated)
    "eclipse_exit",
    "gap",               # telemetry gap longer than the expected sample spacing
    "divergence",        # estimator innovation/covariance check failed over the interval
    "stale_elements",    # samples propagated from an element set older than the limit
    "sgp4_error",        # samples where SGP4 reported an error
    "calibration",       # calibration warning (unobservable term, large residual)
    "note",
)
EVENTS_SCHEMA = pa.schema([
    pa.field("start", TIME_TYPE, nullable=False),
    pa.field("stop", TIME_TYPE, nullable=False),
    pa.field("kind", pa.string(), nullable=False),
    pa.field("detail", pa.string(), nullable=False),
])


@dataclass(frozen=True)
class Event:
    """One event: ``[start_ns, stop_ns]`` UTC ns (equal for an instant), a kind and a detail text."""

    start_ns: int
    stop_ns: int
    kind: str
    detail: str = ""


@dataclass(frozen=True)
class AttitudeProduct:
    """Arrays of an attitude table (time-first): ``t_ns (N,)``, ``q_gcrs_from_body (N,4)``, ..."""

    t_ns: np.ndarray
    q_gcrs_from_body: np.ndarray
    w_body_rad_s: np.ndarray
    sigma_body_deg: np.ndarray
    disturbed: np.ndarray
    eclipse: np.ndarray
    res_body_nT: np.ndarray
    spin_inertia_kgm2: np.ndarray


def _vec(a: Any, n: int, name: str, width: int) -> np.ndarray:
    x = np.asarray(a, dtype=float)
    if x.shape != (n, width):
        raise InputError(f"products: '{name}' must have shape ({n}, {width}), got {x.shape}")
    return x


def attitude_table(
    t_ns: np.ndarray,
    q_gcrs_from_body: np.ndarray,
    w_body_rad_s: np.ndarray,
    sigma_body_deg: np.ndarray,
    disturbed: np.ndarray,
    eclipse: np.ndarray,
    res_body_nT: np.ndarray,
    spin_inertia_kgm2: np.ndarray | float,
    extra: Mapping[str, np.ndarray] | None = None,
) -> pa.Table:
    """Assemble the contract ``attitude`` table from time-first arrays.

    ``t_ns (N,)`` int64 UTC ns; ``q_gcrs_from_body (N,4)`` scalar-last (normalised here and
    given ``qw >= 0``; a non-finite row stays NaN); ``w_body_rad_s (N,3)``; ``sigma_body_deg (N,3)``;
    ``disturbed, eclipse (N,)`` bool; ``res_body_nT (N,3)``; ``spin_inertia_kgm2 (N,)`` or scalar.
    ``extra`` columns are appended after the contract columns.
    """
    t = np.asarray(t_ns)
    if t.ndim != 1 or t.dtype.kind not in "iu":
        raise InputError(f"products: t_ns must be a 1-D int64 array of UTC ns, got {t.dtype} {t.shape}")
    t = t.astype(np.int64)
    n = t.size
    q = _vec(q_gcrs_from_body, n, "q_gcrs_from_body", 4)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = quat_positive(q / norm)
    w = _vec(w_body_rad_s, n, "w_body_rad_s", 3)
    s = _vec(sigma_body_deg, n, "sigma_body_deg", 3)
    r = _vec(res_body_nT, n, "res_body_nT", 3)
    inertia = np.broadcast_to(np.asarray(spin_inertia_kgm2, dtype=float), (n,))
    dist = np.asarray(disturbed, dtype=bool).reshape(-1)
    ecl = np.asarray(eclipse, dtype=bool).reshape(-1)
    if dist.size != n or ecl.size != n:
        raise InputError(f"products: disturbed/eclipse must have {n} entries, got {dist.size}/{ecl.size}")
    # through the buffers (recon.io.arrow_np): pa.array(ndarray) would import pandas
    cols = [from_numpy(t, TIME_TYPE)]
    cols += [from_numpy(q[:, i]) for i in range(4)]
    cols += [from_numpy(w[:, i]) for i in range(3)]
    cols += [from_numpy(s[:, i]) for i in range(3)]
    cols += [from_numpy(dist), from_numpy(ecl)]
    cols += [from_numpy(r[:, i]) for i in range(3)]
    cols += [from_numpy(inertia)]
    table = pa.Table.from_arrays(cols, schema=ATTITUDE_SCHEMA)
    for name, values in (extra or {}).items():
        v = np.asarray(values)
        if v.shape[0] != n:
            raise InputError(f"products: extra column '{name}' has {v.shape[0]} rows, expected {n}")
        table = table.append_column(name, from_numpy(v) if v.ndim == 1 and v.dtype.kind in "biuf" else pa.array(v))
    return table


def events_table(events: Iterable[Event]) -> pa.Table:
    """Assemble the ``events`` table, sorted by start time; raises on an unknown kind."""
    ev = sorted(events, key=lambda e: (e.start_ns, e.stop_ns, e.kind))
    for e in ev:
        if e.kind not in EVENT_KINDS:
            raise InputError(f"products: event kind {e.kind!r} unknown; allowed: {', '.join(EVENT_KINDS)}")
        if e.stop_ns < e.start_ns:
            raise InputError(f"products: event {e.kind} stops before it starts ({e.start_ns} > {e.stop_ns})")
    return pa.Table.from_arrays(
        [
            from_numpy(np.array([int(e.start_ns) for e in ev], np.int64), TIME_TYPE),
            from_numpy(np.array([int(e.stop_ns) for e in ev], np.int64), TIME_TYPE),
            string_array([e.kind for e in ev]),
            string_array([e.detail for e in ev]),
        ],
        schema=EVENTS_SCHEMA,
    )


def intervals_from_flags(t_ns: np.ndarray, flags: np.ndarray, kind: str, detail: str = "") -> list[Event]:
    """Contiguous runs of ``True`` in ``flags (N,)`` as events from the first to the last flagged sample."""
    f = np.asarray(flags, dtype=bool)
    t = np.asarray(t_ns, dtype=np.int64)
    if f.size == 0:
        return []
    d = np.diff(np.concatenate([[False], f, [False]]).astype(np.int8))
    starts = np.flatnonzero(d == 1)
    stops = np.flatnonzero(d == -1) - 1
    return [Event(int(t[a]), int(t[b]), kind, detail or f"{b - a + 1} samples") for a, b in zip(starts, stops)]


def gap_events(t_ns: np.ndarray, factor: float = 3.0) -> list[Event]:
    """Telemetry gaps: spacings longer than ``factor`` x the median spacing, as ``gap`` events."""
    t = np.asarray(t_ns, dtype=np.int64)
    if t.size < 3:
        return []
    dt = np.diff(t)
    med = float(np.median(dt))
    idx = np.flatnonzero(dt > factor * med)
    return [Event(int(t[i]), int(t[i + 1]), "gap", f"{dt[i] / 1e9:.3f} s without samples "
                  f"(median spacing {med / 1e9:.3f} s)") for i in idx]


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes (streamed)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def provenance(
    *,
    inputs: Mapping[str, str | Path] | None = None,
    input_hashes: Mapping[str, str] | None = None,
    recipe: Mapping[str, Any] | None = None,
    recipe_hash: str | None = None,
    configuration: Mapping[str, Any] | None = None,
    tle: Sequence[str] | str | None = None,
    field_model: str | None = None,
    eop_source: str | None = None,
    calibration: Mapping[str, Any] | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """The ``recon:`` metadata dict of a product (keys get the prefix when written).

    ``inputs`` maps a role (``telemetry``, ``tle``, ``mission``, ``eop``) to a path; their
    SHA-256 is computed here unless ``input_hashes`` already gives it.
    """
    hashes = dict(input_hashes or {})
    for role, p in (inputs or {}).items():
        if role not in hashes and p is not None:
            hashes[role] = file_sha256(p)
    md: dict[str, Any] = {"version": __version__, "input_hashes": hashes}
    if inputs:
        md["inputs"] = {k: str(v) for k, v in inputs.items() if v is not None}
    if recipe is not None:
        md["recipe"] = dict(recipe)
    if recipe_hash is not None:
        md["recipe_hash"] = recipe_hash
    if configuration is not None:
        md["configuration"] = dict(configuration)
    if tle is not None:
        md["tle"] = tle if isinstance(tle, str) else "\n".join(tle)
    if field_model is not None:
        md["field_model"] = field_model
    md["eop_source"] = eop_source or "none (UT1 = UTC, no polar motion)"
    if calibration is not None:
        md["calibration"] = dict(calibration)
    md.update(extra)
    return md


def write_attitude(path: str | Path, table: pa.Table, metadata: Mapping[str, Any] | None = None) -> None:
    """Validate and write an attitude table atomically with ``recon:`` metadata."""
    validate_attitude(table, source=str(path))
    write_parquet_atomic(path, table, metadata)


def write_events(path: str | Path, table: pa.Table, metadata: Mapping[str, Any] | None = None) -> None:
    """Write an events table atomically with ``recon:`` metadata."""
    if not table.schema.equals(EVENTS_SCHEMA, check_metadata=False):
        raise InputError(f"{path}: events table schema is {table.schema}, expected {EVENTS_SCHEMA}")
    write_parquet_atomic(path, table, metadata)


def validate_attitude(table: pa.Table, source: str = "attitude") -> None:
    """Raise :class:`InputError` naming the column when ``table`` breaks the contract schema."""
    for f in ATTITUDE_SCHEMA:
        if f.name not in table.column_names:
            raise InputError(f"{source}: column '{f.name}' missing; the attitude product needs "
                             f"{', '.join(ATTITUDE_COLUMNS)}")
        got = table.schema.field(f.name).type
        if not got.equals(f.type):
            raise InputError(f"{source}: column '{f.name}' has type {got}, expected {f.type}")
    qw = to_numpy(table.column("qw"))
    bad = np.flatnonzero(qw < 0)
    if bad.size:
        raise InputError(f"{source}: qw < 0 at row {bad[0]}; products carry the qw >= 0 sign")


def read_attitude(path: str | Path) -> tuple[AttitudeProduct, dict[str, Any]]:
    """Read an attitude Parquet file back to arrays and its ``recon:`` provenance."""
    table = pq.read_table(path)
    validate_attitude(table, source=str(path))
    return attitude_arrays(table), read_provenance(path)


def attitude_arrays(table: pa.Table) -> AttitudeProduct:
    """Arrays of an attitude table (see :class:`AttitudeProduct`)."""
    def c(name):
        return table.column(name).to_numpy(zero_copy_only=False)

    def stack(names):
        return np.stack([c(n).astype(float) for n in names], axis=1)

    return AttitudeProduct(
        t_ns=table.column("time").cast(pa.int64()).to_numpy(zero_copy_only=False).astype(np.int64),
        q_gcrs_from_body=stack(["qx", "qy", "qz", "qw"]),
        w_body_rad_s=stack(["wx", "wy", "wz"]),
        sigma_body_deg=stack(["sigma_x_deg", "sigma_y_deg", "sigma_z_deg"]),
        disturbed=c("disturbed").astype(bool),
        eclipse=c("eclipse").astype(bool),
        res_body_nT=stack(["res_x_nT", "res_y_nT", "res_z_nT"]),
        spin_inertia_kgm2=c("spin_inertia_kgm2").astype(float),
    )


def read_events(path: str | Path) -> list[Event]:
    """Read an events Parquet file back to :class:`Event` objects."""
    t = pq.read_table(path)
    s = t.column("start").cast(pa.int64()).to_pylist()
    e = t.column("stop").cast(pa.int64()).to_pylist()
    return [Event(a, b, k, d) for a, b, k, d in zip(s, e, t.column("kind").to_pylist(), t.column("detail").to_pylist())]
