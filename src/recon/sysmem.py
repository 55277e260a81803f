"""The machine's memory, as the estimator needs to know it (the OS-facing part, kept out of the
numeric modules).

- :func:`available_memory_bytes`: what can be allocated without swapping or the memory cgroup's
  out-of-memory killer (``recon.mekf.check_memory`` refuses a pass that would not fit).
- :func:`populate_async`: fault in large fresh arrays on a spare core before the filter writes
  them.  A day of 1 Hz pointer data needs four ``(N, n, n)`` whole-pass arrays (``N = 86401``,
  ``n = 13``: 470 MB).  The first write to each page of fresh memory is a page fault the
  hypervisor backs with host memory: measured here at 1.8-2.1 ms per MB, on the filter's critical
  path.  ``madvise(MADV_POPULATE_WRITE)`` (Linux 5.14+) write-faults a range without changing its
  contents, so it can run on another thread while the filter is already writing the same arrays:
  whichever comes first to a page faults it, and no value is disturbed.  Measured 2026-12-23 (day
  run, 3 alternating pairs): the first whole-pass forward run 0.72 -> 0.59 s; the whole run within
  its noise.  Elsewhere (other systems, older kernels) this does nothing.
"""

from __future__ import annotations

import ctypes
import logging
import os
import sys
import threading

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["available_memory_bytes", "cgroup_headroom_bytes", "populate_async"]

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


def _read_int(path) -> int | None:
    try:
        with open(path, "rb") as fh:
            return int(fh.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def _stat_value(path, key: bytes) -> int:
    try:
        with open(path, "rb") as fh:
            for line in fh:
                k, _, v = line.partition(b" ")
                if k == key:
                    return int(v)
    except (OSError, ValueError):
        pass
    return 0


def cgroup_headroom_bytes(root: str = "/sys/fs/cgroup", self_cgroup: str | None = None) -> int | None:
    """What the process's memory cgroup still allows, in bytes: cgroup v2 ``memory.max -
    memory.current + inactive_file`` (``memory.stat``), v1 ``memory.limit_in_bytes -
    memory.usage_in_bytes + total_inactive_file`` (the page cache it could reclaim counts as free).
    None without a limit (a container without one, or the host) or where it cannot be read.
    ``self_cgroup``: the text of ``/proc/self/cgroup`` (read when None)."""
    if self_cgroup is None:
        try:
            with open("/proc/self/cgroup") as fh:
                self_cgroup = fh.read()
        except OSError:
            self_cgroup = ""
    v2, v1 = None, None
    for line in self_cgroup.splitlines():
        parts = line.split(":", 2)
        if len(parts) == 3 and parts[0] == "0" and parts[1] == "":
            v2 = parts[2].lstrip("/")
        elif len(parts) == 3 and "memory" in parts[1].split(","):
            v1 = parts[2].lstrip("/")
    tries = []
    if v2 is not None:  # the own cgroup's directory, else a namespaced mount at the root
        tries += [(os.path.join(root, d), "memory.max", "memory.current", b"inactive_file")
                  for d in dict.fromkeys((v2, ""))]
    if v1 is not None:
        tries += [(os.path.join(root, "memory", d), "memory.limit_in_bytes", "memory.usage_in_bytes",
                   b"total_inactive_file") for d in dict.fromkeys((v1, ""))]
    for d, f_max, f_cur, key in tries:
        lim, cur = _read_int(os.path.join(d, f_max)), _read_int(os.path.join(d, f_cur))
        if lim is None or cur is None:
            continue  # "max" (v2 unlimited) does not parse: no limit here
        if lim >= 1 << 60:
            return None  # v1 unlimited
        return max(0, lim - cur + _stat_value(os.path.join(d, "memory.stat"), key))
    return None


def available_memory_bytes() -> int | None:
    """Bytes that can be allocated without swapping or the cgroup's out-of-memory killer: the
    smaller of ``MemAvailable`` (``/proc/meminfo``) and :func:`cgroup_headroom_bytes`; None where
    neither can be read (not Linux)."""
    avail = None
    try:
        with open("/proc/meminfo", "rb") as fh:
            for line in fh:
                if line.startswith(b"MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        avail = None
    cg = cgroup_headroom_bytes()
    if cg is None:
        return avail
    return cg if avail is None else min(avail, cg)
