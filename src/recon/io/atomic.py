"""Atomic output: a product is either absent or complete, never half-written.

Every writer goes through :func:`atomic_path`: write to a temporary file in the destination
folder, ``fsync`` it, then ``os.replace`` it onto the final name (atomic on POSIX within one
file system). A crash leaves at most a ``.tmp-*`` file behind, never a truncated product.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator, Mapping

import pyarrow as pa
import pyarrow.parquet as pq

METADATA_PREFIX = "recon:"


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success move it onto ``path`` atomically."""
    dest = Path(path)
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".tmp-{dest.name}.", dir=dest.parent)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; products are ordinary files
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp_path, dest)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write a UTF-8 text file atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json_atomic(path: str | Path, obj: Any) -> None:
    """Write JSON (indented, sorted keys, NaN as null) atomically."""
    write_text_atomic(path, json.dumps(_jsonable(obj), indent=2, sort_keys=True, allow_nan=False) + "\n")


def _jsonable(o: Any) -> Any:
    import math

    import numpy as np

    if isinstance(o, Mapping):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, (np.floating, float)):
        f = float(o)
        return f if math.isfinite(f) else None
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    return o


def provenance_metadata(meta: Mapping[str, Any]) -> dict[bytes, bytes]:
    """Parquet schema metadata: each key prefixed ``recon:``; non-string values JSON-encoded."""
    out = {}
    for k, v in meta.items():
        key = k if k.startswith(METADATA_PREFIX) else METADATA_PREFIX + k
        val = v if isinstance(v, str) else json.dumps(_jsonable(v), sort_keys=True)
        out[key.encode()] = val.encode()
    return out


def write_parquet_atomic(path: str | Path, table: pa.Table, metadata: Mapping[str, Any] | None = None) -> None:
    """Write a Parquet file atomically, merging ``recon:`` provenance into the schema metadata."""
    if metadata:
        merged = dict(table.schema.metadata or {})
        merged.update(provenance_metadata(metadata))
        table = table.replace_schema_metadata(merged)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd", use_dictionary=_dictionary_columns(table.schema))


def _dictionary_columns(schema: pa.Schema) -> list[str]:
    """Columns worth Parquet dictionary encoding: all but floating-point and timestamp ones.

    Those hold (almost) unique values per row; the writer would build a dictionary for each
    and then fall back to plain encoding. Skipping them writes one day's attitude.parquet in
    0.04 s instead of 0.20 s, 20 % smaller, with the same values read back.
    """
    return [f.name for f in schema
            if not (pa.types.is_floating(f.type) or pa.types.is_timestamp(f.type))]


def read_provenance(path: str | Path) -> dict[str, Any]:
    """The ``recon:`` metadata of a Parquet file, JSON values decoded."""
    md = pq.read_schema(path).metadata or {}
    out = {}
    for k, v in md.items():
        ks = k.decode()
        if ks.startswith(METADATA_PREFIX):
            s = v.decode()
            try:
                out[ks] = json.loads(s)
            except json.JSONDecodeError:
                out[ks] = s
        # pandas' own metadata is left alone
    return out


@contextlib.contextmanager
def staged_dir(dest: str | Path) -> Iterator[Path]:
    """Yield a staging folder beside ``dest``; on success move its entries into ``dest``.

    The products of one run are written into the staging folder and published together at the
    end (each entry by an atomic ``os.replace``), so a failure part-way through a run leaves
    ``dest`` as it was: no mix of new and old products, no half-written file.
    """
    import shutil

    out = Path(dest)
    out.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=".staging-", dir=out))
    try:
        yield stage
        for entry in sorted(stage.iterdir()):
            target = out / entry.name
            if entry.is_dir() and target.is_dir():
                shutil.rmtree(target)
            os.replace(entry, target)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
