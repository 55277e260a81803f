"""recon.sysmem: faulting in fresh arrays on another thread faults them and never changes what is
written; the memory cgroup's headroom."""

import sys

import numpy as np
import pytest

from recon import sysmem


def test_populate_while_writing_keeps_every_value():
    # Two 48 MB arrays: the writer fills them while the populating thread faults the same pages
    # (MADV_POPULATE_WRITE must never zero or otherwise disturb a page already written).
    rng = np.random.default_rng(7)
    a = np.empty((6 << 20,), float)
    b = np.empty((3 << 20, 2), float)
    th = sysmem.populate_async([a, b])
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
    th = sysmem.populate_async([x])
    if th is not None:
        th.join(timeout=60.0)
    np.testing.assert_array_equal(x, np.arange(3 << 20, dtype=float))

def _resident_bytes() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * 4096


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="MADV_POPULATE_WRITE is Linux-only")
def test_populate_makes_fresh_memory_resident():
    # the point of the module: a fresh 64 MB array becomes resident without being written.  Fresh
    # from mmap: np.empty may be served from heap memory an earlier test freed, already resident.
    import mmap

    mm = mmap.mmap(-1, 64 << 20)
    a = np.frombuffer(mm, dtype=np.uint8)
    before = _resident_bytes()
    th = sysmem.populate_async([a])
    if th is None:
        pytest.skip("this kernel has no MADV_POPULATE_WRITE")
    th.join(timeout=60.0)
    assert not th.is_alive()
    assert _resident_bytes() - before > 0.9 * a.nbytes
    del a
    mm.close()



@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="MADV_POPULATE_WRITE is Linux-only")
def test_small_and_unaligned_arrays_are_handled():
    # an array smaller than a page has no whole page to fault: nothing happens, nothing breaks
    tiny = np.ones(10)
    th = sysmem.populate_async([tiny, np.ones((1000, 3))[:, 0].copy()])
    if th is not None:
        th.join(timeout=10.0)
    np.testing.assert_array_equal(tiny, 1.0)


def test_non_contiguous_input_is_refused_with_a_reason():
    a = np.zeros((100, 100))[:, ::2]
    with pytest.raises(ValueError, match="C-contiguous"):
        sysmem.populate_async([a])


def test_cgroup_headroom_counts_the_limit_and_reclaimable_cache(tmp_path):
    # cgroup v2 (the process's own directory): 2 GB limit, 1.5 GB charged of which 0.4 GB inactive page cache
    d2 = tmp_path / "v2" / "job.slice"
    d2.mkdir(parents=True)
    (d2 / "memory.max").write_text("2000000000\n")
    (d2 / "memory.current").write_text("1500000000\n")
    (d2 / "memory.stat").write_text("anon 1100000000\nfile 400000000\ninactive_file 400000000\n")
    assert sysmem.cgroup_headroom_bytes(str(tmp_path / "v2"), "0::/job.slice\n") == 900_000_000
    (d2 / "memory.max").write_text("max\n")  # v2 without a limit
    assert sysmem.cgroup_headroom_bytes(str(tmp_path / "v2"), "0::/job.slice\n") is None
    # cgroup v1, namespaced (files at the mount's root), as this host reports for unlimited groups
    d1 = tmp_path / "v1" / "memory"
    d1.mkdir(parents=True)
    (d1 / "memory.limit_in_bytes").write_text("9223372036854771712\n")
    (d1 / "memory.usage_in_bytes").write_text("1389940736\n")
    text = "4:memory:/process_api/abc\n1:cpu:/\n0::/\n"
    assert sysmem.cgroup_headroom_bytes(str(tmp_path / "v1"), text) is None
    (d1 / "memory.limit_in_bytes").write_text("4000000000\n")
    (d1 / "memory.stat").write_text("cache 5\ninactive_file 1\ntotal_inactive_file 500000000\n")
    assert sysmem.cgroup_headroom_bytes(str(tmp_path / "v1"), text) == 4_000_000_000 - 1_389_940_736 + 500_000_000
    # nothing readable: no limit known
    assert sysmem.cgroup_headroom_bytes(str(tmp_path / "none"), "") is None
