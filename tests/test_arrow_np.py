"""recon.io.arrow_np: the same values as pyarrow's own numpy conversions (which import pandas)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest

from recon.io.arrow_np import from_numpy, string_array, to_numpy

TS = pa.timestamp("ns", tz="UTC")


def test_from_numpy_equals_pa_array():
    rng = np.random.default_rng(0)
    for x in (rng.standard_normal(50), rng.random(77) < 0.5, np.arange(9, dtype=np.uint32),
              np.arange(-3, 5, dtype=np.int64), np.zeros(0)):
        a = from_numpy(x)
        assert a.null_count == 0 and a.equals(pa.array(x))
    t = np.arange(5, dtype=np.int64) * 10**9
    assert from_numpy(t, TS).equals(pa.array(t, pa.int64()).cast(TS))
    nan = from_numpy(np.array([1.0, np.nan]))
    assert nan.null_count == 0 and np.isnan(nan.to_numpy()[1])  # NaN is a value, as in pa.array
    with pytest.raises(TypeError):
        from_numpy(np.arange(3.0), TS)


def test_to_numpy_equals_pyarrow_on_slices_chunks_and_nulls():
    rng = np.random.default_rng(1)
    x = rng.standard_normal(100)
    a = pa.array(x)
    ch = pa.chunked_array([a[5:17], a[40:41], a[:0], a[60:]])
    assert np.array_equal(to_numpy(ch), ch.to_numpy())
    b = pa.array(rng.random(100) < 0.5)
    bc = pa.chunked_array([b[1:9], b[13:77]])
    assert np.array_equal(to_numpy(bc), bc.to_numpy())
    assert np.array_equal(to_numpy(from_numpy(x[:7] > 0)), x[:7] > 0)
    t = pa.array(np.arange(4, dtype=np.int64), pa.int64()).cast(TS)
    assert np.array_equal(to_numpy(t), np.arange(4))
    f = pa.array([1.5, None, 3.0, None, 5.0])[1:]
    assert np.array_equal(to_numpy(f), f.to_numpy(zero_copy_only=False), equal_nan=True)
    i = pc.cast(pa.array([1, None, 3]), pa.int64())
    assert to_numpy(i, null=-9).tolist() == pc.fill_null(i, -9).to_pylist()
    with pytest.raises(ValueError):
        to_numpy(i)
    assert np.isnan(to_numpy(pc.cast(pa.nulls(3), pa.float64()))).all()
    assert to_numpy(pa.array(x[:3])).flags.writeable


def test_string_array():
    for v in (["a", "bé", ""], []):
        assert string_array(v).equals(pa.array(v, pa.string()))
