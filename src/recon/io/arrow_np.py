"""numpy <-> Arrow for fixed-width columns through the Arrow buffers.

pyarrow imports pandas (0.25 s on the 2-core bench machine) the first time it converts between
numpy and Arrow -- ``pa.array(ndarray)``, ``Array.to_numpy()``, ``pa.scalar`` -- to check for
pandas objects.  ``recon run`` uses no pandas, so its telemetry reader and product writers convert
their columns here instead.  The values are the same as ``pa.array(x)`` /
``arr.to_numpy(zero_copy_only=False)`` give (NaN stays a value, not a null).

Supported: bool, (u)int8-64, float32/64 and timestamp columns (the int64 storage).  Other types
(strings, lists) go through pyarrow's own conversion (:func:`string_array` builds a string column).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import pyarrow as pa

_FIXED = {
    pa.int8(): np.int8, pa.int16(): np.int16, pa.int32(): np.int32, pa.int64(): np.int64,
    pa.uint8(): np.uint8, pa.uint16(): np.uint16, pa.uint32(): np.uint32, pa.uint64(): np.uint64,
    pa.float32(): np.float32, pa.float64(): np.float64,
}


def _storage_dtype(typ: pa.DataType) -> np.dtype:
    if pa.types.is_timestamp(typ):
        return np.dtype(np.int64)
    try:
        return np.dtype(_FIXED[typ])
    except KeyError:
        raise TypeError(f"no fixed-width numpy dtype for Arrow type {typ}") from None


def to_numpy(arr: pa.Array | pa.ChunkedArray, null=None) -> np.ndarray:
    """A new writable ``(N,)`` numpy array of an Arrow bool / integer / float / timestamp column
    (a timestamp gives its int64 storage, e.g. UTC ns).  Nulls become ``null``: by default NaN
    for a float column and an error for the others (give a sentinel, e.g. ``np.iinfo(np.int64).min``)."""
    chunks = arr.chunks if isinstance(arr, pa.ChunkedArray) else [arr]
    typ = arr.type
    is_bool = pa.types.is_boolean(typ)
    dtype = np.dtype(bool) if is_bool else _storage_dtype(typ)
    if null is None and arr.null_count and dtype.kind != "f":
        raise ValueError(f"{typ} column has {arr.null_count} null(s); give a value for them (null=...)")
    out = np.empty(len(arr), dtype)
    k = 0
    for c in chunks:
        n, off = len(c), c.offset
        validity, data = c.buffers()[:2]
        if n == 0:
            continue
        if data is None or (validity is None and c.null_count == n):  # all null
            out[k:k + n] = np.nan if null is None else null
            k += n
            continue
        if is_bool:
            bits = np.unpackbits(np.frombuffer(data, np.uint8), bitorder="little")
            out[k:k + n] = bits[off:off + n].astype(bool)
        else:
            out[k:k + n] = np.frombuffer(data, dtype, count=off + n)[off:]
        if c.null_count:
            valid = np.unpackbits(np.frombuffer(validity, np.uint8), bitorder="little")[off:off + n]
            out[k:k + n][valid == 0] = np.nan if null is None else null
        k += n
    return out


def from_numpy(x: np.ndarray, type: pa.DataType | None = None) -> pa.Array:
    """An Arrow array of a 1-D numpy bool / integer / float array without nulls (NaN stays a
    value), as ``pa.array(x)`` gives; ``type`` a timestamp type for int64 ``x`` (its storage),
    otherwise the type matching ``x.dtype``."""
    x = np.ascontiguousarray(x)
    if x.ndim != 1:
        raise ValueError(f"from_numpy needs a 1-D array, got shape {x.shape}")
    if x.dtype == bool:
        return pa.Array.from_buffers(pa.bool_(), x.size, [None, pa.py_buffer(np.packbits(x, bitorder="little"))])
    if type is None:
        matches = [t for t, d in _FIXED.items() if np.dtype(d) == x.dtype]
        if not matches:
            raise TypeError(f"no Arrow type for numpy dtype {x.dtype}")
        type = matches[0]
    if _storage_dtype(type) != x.dtype:
        raise TypeError(f"Arrow type {type} needs {_storage_dtype(type)} values, got {x.dtype}")
    return pa.Array.from_buffers(type, x.size, [None, pa.py_buffer(x)])


def string_array(values: Sequence[str]) -> pa.Array:
    """A non-null Arrow string array of Python strings (as ``pa.array(values, pa.string())``)."""
    enc = [v.encode("utf-8") for v in values]
    offsets = np.zeros(len(enc) + 1, np.int32)
    offsets[1:] = np.cumsum(np.array([len(b) for b in enc], np.int64))
    return pa.Array.from_buffers(pa.string(), len(enc), [None, pa.py_buffer(offsets), pa.py_buffer(b"".join(enc))])
