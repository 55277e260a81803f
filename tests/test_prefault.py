"""recon.prefault: faulting in fresh arrays on another thread never changes what is written."""

import sys

import numpy as np
import pytest

from recon import prefault


def test_populate_while_writing_keeps_every_value():
    # Two 48 MB arrays: the writer fills them while the populating thread faults the same pages
    # (MADV_POPULATE_WRITE must never zero or otherwise disturb a page already written).
    rng = np.random.default_rng(7)
    a = np.empty((6 << 20,), float)
    b = np.empty((3 << 20, 2), float)
    th = prefault.populate_async([a, b])
    src_a = rng.standard_normal(a.shape)
    src_b = rng.standard_normal(b.shape)
    for k in range(0, a.size, 1 << 16):  # sequential writes in 512 kB pieces, as the filter does
        a[k:k + (1 << 16)] = src_a[k:k + (1 << 16)]
    b[...] = src_b
    if th is not None:
        th.join(timeout=60.0)
        assert not th.is_alive()
    np.testing.assert_array_equal(a, src_a)
    np.testing.assert_array_equal(b, src_b)


def test_populate_after_writing_keeps_values():
    x = np.arange(3 << 20, dtype=float)
    th = prefault.populate_async([x])
    if th is not None:
        th.join(timeout=60.0)
    np.testing.assert_array_equal(x, np.arange(3 << 20, dtype=float))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="MADV_POPULATE_WRITE is Linux-only")
def test_small_and_unaligned_arrays_are_handled():
    # an array smaller than a page has no whole page to fault: nothing happens, nothing breaks
    tiny = np.ones(10)
    th = prefault.populate_async([tiny, np.ones((1000, 3))[:, 0].copy()])
    if th is not None:
        th.join(timeout=10.0)
    np.testing.assert_array_equal(tiny, 1.0)


def test_non_contiguous_input_is_refused_with_a_reason():
    a = np.zeros((100, 100))[:, ::2]
    with pytest.raises(ValueError, match="C-contiguous"):
        prefault.populate_async([a])
