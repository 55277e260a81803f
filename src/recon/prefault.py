"""Fault in large fresh arrays on a spare core before the filter writes them.

A day of 1 Hz pointer data needs four ``(N, n, n)`` whole-pass arrays (``N = 86401``, ``n = 13``:
470 MB).  The first write to each page of fresh memory is a page fault that the hypervisor backs
with host memory: measured here at 1.5-2 ms per MB, ~0.8 s for those arrays, on the filter's
critical path (its first whole-pass run took 9.8 us per step, the re-run into the same, already
touched, arrays 5.4 us).  ``madvise(MADV_POPULATE_WRITE)`` (Linux 5.14+) write-faults a range
without changing its contents, so it can run on another thread while the filter is already
writing the same arrays: whichever comes first to a page faults it, and no value is disturbed.
Elsewhere (other systems, older kernels) this does nothing.
"""

from __future__ import annotations

import ctypes
import logging
import sys
import threading

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["populate_async"]

_MADV_POPULATE_WRITE = 23  # <linux/mman.h>
_PAGE = 4096
_STEP = 8 << 20  # bytes per call, taken from each array in turn: stays ahead of a sequential writer
_madvise = None
_unsupported = False


def _libc_madvise():
    global _madvise
    if _madvise is None:
        f = ctypes.CDLL(None, use_errno=True).madvise
        f.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
        f.restype = ctypes.c_int
        _madvise = f
    return _madvise


def _ranges(a: np.ndarray) -> tuple[int, int]:
    """Page-aligned ``(start, end)`` addresses inside the data of ``a`` (partial pages left out)."""
    lo = a.ctypes.data
    return (lo + _PAGE - 1) // _PAGE * _PAGE, (lo + a.nbytes) // _PAGE * _PAGE


def _populate(arrays) -> None:
    """Write-fault ``arrays`` (C-contiguous), ``_STEP`` bytes of each in turn from the start."""
    global _unsupported
    madvise = _libc_madvise()
    spans = [list(_ranges(a)) for a in arrays]
    while any(s[0] < s[1] for s in spans):
        for s in spans:
            if s[0] >= s[1]:
                continue
            n = min(_STEP, s[1] - s[0])
            if madvise(s[0], n, _MADV_POPULATE_WRITE) != 0:
                # EINVAL: a kernel without MADV_POPULATE_WRITE; anything else: leave it to the writer
                _unsupported = ctypes.get_errno() == 22
                log.debug("madvise(MADV_POPULATE_WRITE) failed (errno %d); arrays fault in on first write",
                          ctypes.get_errno())
                return
            s[0] += n


def populate_async(arrays) -> threading.Thread | None:
    """Start faulting in ``arrays`` (C-contiguous numpy arrays that stay alive meanwhile: the
    thread holds them) on a daemon thread and return it, or None where that is not available
    (not Linux, a kernel without ``MADV_POPULATE_WRITE``).  The arrays may be written while this
    runs; their contents are never changed by it."""
    if _unsupported or not sys.platform.startswith("linux"):
        return None
    arrays = tuple(arrays)
    if not all(isinstance(a, np.ndarray) and a.flags.c_contiguous for a in arrays):
        raise ValueError("populate_async needs C-contiguous numpy arrays")
    th = threading.Thread(target=_populate, args=(arrays,), name="recon-prefault", daemon=True)
    th.start()
    return th
