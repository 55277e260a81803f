"""Telemetry quality control on arrays (thesis 5.2.1, "sensor pre-processing": outlier removal
and fault detection before anything reaches the estimator).

Pure numpy: the readers in :mod:`recon.io.telemetry` turn files into arrays and call
:func:`ingest_arrays`, which sorts by time, marks every defect in a per-sample bitmask
(:class:`Flag`) and writes one human-readable decision per kind of defect into ``log`` (and to
``logging.getLogger("recon.ingest")``).  Nothing is dropped silently: the only samples removed
are those without a usable time tag, and that removal is logged with their row numbers.

Decisions (all thresholds in :class:`IngestOptions`):

- unsorted / backwards time tags: a stable sort by time; samples that were earlier than a
  preceding sample in file order get ``UNSORTED``;
- duplicated time tags: the first in file order is kept, later ones get ``DUPLICATE``;
- gaps: ``GAP_BEFORE`` on the first sample after ``dt > gap_factor * median(dt)``;
- NaN/inf in ``mag_raw``: ``NONFINITE``;
- spikes: the residual from a cubic interpolation of the neighbouring samples beyond
  ``spike_threshold_mad`` robust noise sigmas (floored at ``spike_floor_units``), per axis
  (see :func:`spikes`);
- saturation: a reading equal to the axis' extreme value that occurs at least
  ``saturation_repeats`` times and piles up there (3 x as often as the next value inwards),
  or outside the configured ``saturation_units`` range;
- stuck readings: frames repeated on all three axes for ``stuck_samples`` samples, or runs of at
  least ``stuck_samples`` identical values on one axis (for quantised counts: ending in a step
  larger than ``stuck_jump_units``, since a slow axis may rest on one count).
"""

from __future__ import annotations

import enum
import logging
import warnings
from dataclasses import dataclass, field

import numpy as np

from .errors import ConfigError, TelemetryError

logger = logging.getLogger("recon.ingest")


class Flag(enum.IntFlag):
    """Per-sample quality bits (``RawTelemetry.quality``, uint32)."""

    DUPLICATE = 1 << 0    # same time tag as an earlier sample (the first one is kept)
    UNSORTED = 1 << 1     # sample was out of time order in the file (it has been sorted)
    GAP_BEFORE = 1 << 2   # a data gap precedes this sample
    NONFINITE = 1 << 3    # NaN or inf in mag_raw
    SPIKE = 1 << 4        # robust (median/MAD) outlier in mag_raw
    SATURATED = 1 << 5    # reading at the sensor's range limit
    STUCK = 1 << 6        # part of a run of identical readings
    SGP4_ERROR = 1 << 7   # orbit propagation failed at this epoch (set by the orbit stage)
    STALE_TLE = 1 << 8    # nearest element set too old (set by the orbit stage)
    DISTURBED = 1 << 9    # field-aligned-current disturbance (set by the detector)
    ECLIPSE = 1 << 10     # spacecraft in Earth's shadow (set by the Sun stage)


#: Samples with any of these bits are not used by the calibration or the estimator.
UNUSABLE = Flag.DUPLICATE | Flag.NONFINITE | Flag.SPIKE | Flag.SATURATED | Flag.STUCK | Flag.SGP4_ERROR


def usable(quality: np.ndarray) -> np.ndarray:
    """(N,) bool: samples with none of the :data:`UNUSABLE` bits."""
    return (np.asarray(quality, dtype=np.uint32) & np.uint32(int(UNUSABLE))) == 0


def describe_flags(quality: np.ndarray) -> dict[str, int]:
    """Number of samples carrying each flag, e.g. ``{"SPIKE": 3, ...}`` (only non-zero counts)."""
    q = np.asarray(quality, dtype=np.uint32)
    out = {}
    for f in Flag:
        n = int(np.count_nonzero(q & np.uint32(int(f))))
        if n:
            out[f.name] = n
    return out


@dataclass(frozen=True)
class IngestOptions:
    """Thresholds of the telemetry checks (mission section ``[ingest]``)."""

    gap_factor: float = 3.0            # gap when dt > gap_factor * median dt
    spike_threshold_mad: float = 10.0  # robust noise sigmas (1.4826 MAD) for a spike
    spike_floor_units: float = 1.0     # lower bound on the robust sigma, raw units (quantisation)
    saturation_repeats: int = 4        # an axis extreme repeated this often is a range limit
    saturation_units: tuple[float, ...] = ()  # optional (low, high) sensor range, raw units
    stuck_samples: int = 16            # identical consecutive readings that make a stuck run
    stuck_jump_units: float = 3.0      # quantised counts: a stuck run must end in a step > this

    def __post_init__(self) -> None:
        if self.gap_factor <= 1:
            raise ConfigError(f"[ingest] gap_factor = {self.gap_factor}: must be > 1")
        if self.spike_threshold_mad <= 0 or self.spike_floor_units < 0:
            raise ConfigError("[ingest] spike_threshold_mad must be > 0 and spike_floor_units >= 0")
        if self.saturation_repeats < 2 or self.stuck_samples < 2:
            raise ConfigError("[ingest] saturation_repeats and stuck_samples must be >= 2")
        if len(self.saturation_units) not in (0, 2) or (
            len(self.saturation_units) == 2 and not self.saturation_units[0] < self.saturation_units[1]
        ):
            raise ConfigError(f"[ingest] saturation_units = {list(self.saturation_units)}: give [low, high] with low < high, or omit")


@dataclass(frozen=True)
class RawTelemetry:
    """Validated telemetry, sorted by time (stable), one row per kept sample.

    ``t_ns`` (N,) int64 UTC ns; ``mag_raw`` (N, 3) float64 raw units, sensor frame;
    ``gyro_rad_s``/``sun_body``/``dipole_Am2`` (N, 3) body frame or None; ``mag_temp_C`` (N,) or
    None; ``quality`` (N,) uint32 :class:`Flag` bits; ``log`` the decisions taken, in order;
    ``row`` (N,) int64 the 0-based data row of each sample in the source; ``source`` its path.
    """

    t_ns: np.ndarray
    mag_raw: np.ndarray
    quality: np.ndarray
    gyro_rad_s: np.ndarray | None = None
    sun_body: np.ndarray | None = None
    dipole_Am2: np.ndarray | None = None
    mag_temp_C: np.ndarray | None = None
    log: tuple[str, ...] = ()
    row: np.ndarray | None = None
    source: str = "<memory>"
    columns: tuple[str, ...] = field(default=())

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def usable(self) -> np.ndarray:
        """(N,) bool: no :data:`UNUSABLE` bit set."""
        return usable(self.quality)


class _Log:
    def __init__(self, source: str):
        self.lines: list[str] = []
        self.source = source

    def __call__(self, msg: str, level: int = logging.WARNING) -> None:
        self.lines.append(msg)
        logger.log(level, "%s: %s", self.source, msg)


def _rows(idx: np.ndarray, k: int = 5) -> str:
    """'rows 3, 17, 20 and 4 more' (1-based data rows, as a user counts them)."""
    idx = np.asarray(idx)
    s = ", ".join(str(int(i) + 1) for i in idx[:k])
    return s + (f" and {idx.size - k} more" if idx.size > k else "")


def _fmt_ns(t: int) -> str:
    return str(np.datetime64(int(t), "ns")) + "Z"


# ---------------------------------------------------------------------------- array checks


def time_order(t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stable sort by time.

    Returns ``order`` (N,) indices into the input, ``unsorted`` (N,) bool in *sorted* order (the
    sample was earlier than some preceding sample in input order), ``duplicate`` (N,) bool in
    sorted order (same time as the previous sorted sample; the first in input order stays clean).
    """
    t = np.asarray(t_ns, dtype=np.int64)
    back = np.zeros(t.shape, bool)
    if t.size > 1:
        back[1:] = t[1:] < np.maximum.accumulate(t)[:-1]
    if back.any():
        order = np.argsort(t, kind="stable")
    else:
        order = np.arange(t.size)
    ts = t[order]
    dup = np.zeros(t.shape, bool)
    if t.size > 1:
        dup[1:] = ts[1:] == ts[:-1]
    return order, back[order], dup


def gaps(t_ns: np.ndarray, valid: np.ndarray, gap_factor: float) -> tuple[np.ndarray, float]:
    """``GAP_BEFORE`` mask (N,) bool and the median sample interval in seconds.

    ``t_ns`` sorted; only ``valid`` samples (not duplicates) define intervals; the flag goes on the
    first valid sample after an interval ``> gap_factor * median``.
    """
    out = np.zeros(t_ns.shape, bool)
    if valid.all():  # common case: no copies
        if t_ns.size < 3:
            return out, float("nan")
        dt = np.diff(t_ns)
        med = float(np.median(dt))
        if med > 0:
            out[1:] = dt > gap_factor * med
        return out, (med * 1e-9 if med > 0 else float("nan"))
    idx = np.flatnonzero(valid)
    if idx.size < 3:
        return out, float("nan")
    dt = np.diff(t_ns[idx])
    med = float(np.median(dt))
    if med <= 0:
        return out, float("nan")
    out[idx[1:][dt > gap_factor * med]] = True
    return out, med * 1e-9


def _cubic_residual(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``y_k`` minus the cubic (Lagrange) interpolation through samples k-2, k-1, k+1, k+2 at
    their actual times; NaN for the first/last two samples."""
    e = np.full(y.shape, np.nan)
    if y.size < 5:
        return e
    tk = t[2:-2]
    nodes = [t[:-4], t[1:-3], t[3:-1], t[4:]]
    vals = [y[:-4], y[1:-3], y[3:-1], y[4:]]
    pred = np.zeros(tk.shape)
    for i in range(4):
        w = np.ones(tk.shape)
        for j in range(4):
            if j != i:
                w *= (tk - nodes[j]) / (nodes[i] - nodes[j])
        pred += w * vals[i]
    e[2:-2] = y[2:-2] - pred
    return e


def _running_median(x: np.ndarray, size: int) -> np.ndarray:
    """(N,) running median of ``x (N,)`` over ``size`` samples centred on each one (for an even
    ``size`` the window is ``[k - size//2, k + size - 1 - size//2]`` and the upper median is
    taken), the ends extended with the edge values: element for element what
    ``scipy.ndimage.median_filter(x, size=size, mode="nearest")`` returns, without importing
    scipy.ndimage (0.1 s of ``recon run``'s start-up). ``x`` finite; a ``(N, size)`` temporary."""
    lo = size // 2
    xp = np.pad(np.asarray(x, float), (lo, size - 1 - lo), mode="edge")
    return np.partition(np.lib.stride_tricks.sliding_window_view(xp, size), lo, axis=1)[:, lo]


def _spikes_core(t_ns: np.ndarray, x: np.ndarray, ok: np.ndarray, threshold: float, floor: float,
                 max_span: float = 6.0, window: int = 31, passes: int = 3) -> np.ndarray:
    """Robust spike test on one axis: (N,) bool, True where ``x`` is an outlier.

    ``t_ns`` (N,) sorted; ``x`` (N,) raw units; ``ok`` (N,) bool samples to consider (finite, not
    duplicated, not saturated/stuck: the others neither hide nor cause a spike).  Each sample is
    compared with the cubic interpolation through its two neighbours on either side (exact for
    a cubic, so a spinning sensor's sinusoid sampled at >= ~10 samples per spin leaves residuals
    at the noise level, unlike a running median, which is biased at every extremum).  The
    residual ``e`` of a lone spike of size ``A`` is ``A`` at the spike and ``-2A/3`` beside it, so
    a sample is a spike when ``|e| > threshold * max(sigma, floor)`` *and* ``|e|`` is a local
    maximum; ``sigma`` is 1.4826 median(|e|) / 1.394 (1.394: the white-noise gain of the
    stencil) over a running window of ``window`` samples (at least 0.7 x the chunk's median
    level), so a disturbed, fast-varying field (auroral currents) raises the bar while an
    isolated instrument spike stands out.  Flagged samples are removed and the test repeated (``passes``) for
    multi-sample spikes.  Samples whose stencil spans more than ``max_span`` median intervals
    (next to a gap or a removed sample) are not tested.  Vectorised, no Python loop over samples.
    """
    out = np.zeros(x.shape, bool)
    idx = np.flatnonzero(ok)
    for _ in range(passes):
        if idx.size < 8:
            break
        tt = (t_ns[idx] - t_ns[idx[0]]).astype(np.float64) * 1e-9
        y = x[idx]
        e = _cubic_residual(tt, y)
        dt = np.median(np.diff(tt))
        span = np.full(y.shape, np.inf)
        span[2:-2] = tt[4:] - tt[:-4]
        e[~(span <= max_span * dt)] = np.nan
        ae = np.abs(e)
        with warnings.catch_warnings():  # no testable sample at all
            warnings.simplefilter("ignore", RuntimeWarning)
            glob = float(np.nanmedian(ae)) if np.isfinite(ae).any() else 0.0
        # local robust scale: running median of |e| (a disturbed, fast-varying field raises it;
        # a lone instrument spike does not)
        sig = 1.4826 * _running_median(np.where(np.isfinite(ae), ae, glob), window) / 1.394
        sig = np.maximum(sig, 0.7 * 1.4826 * glob / 1.394)  # a short window can under-estimate the noise
        a = np.nan_to_num(ae, nan=0.0)
        left = np.r_[0.0, a[:-1]]
        right = np.r_[a[1:], 0.0]
        hit = (a > threshold * np.maximum(sig, floor)) & (a >= left) & (a >= right)
        if not hit.any():
            break
        out[idx[hit]] = True
        idx = idx[~hit]
    return out


def spikes(t_ns: np.ndarray, x: np.ndarray, ok: np.ndarray, threshold: float, floor: float,
           max_span: float = 6.0, window: int = 31, passes: int = 3, chunk: int = 1 << 18) -> np.ndarray:
    """Robust spike test on one axis (see :func:`_spikes_core`), in chunks of ``chunk`` samples
    (overlapping by the stencil) so that the temporaries stay bounded for a day of 128 Hz data."""
    n = x.size
    if n <= chunk + 16:
        return _spikes_core(t_ns, x, ok, threshold, floor, max_span, window, passes)
    out = np.zeros(n, bool)
    pad = window + 8
    for s0 in range(0, n, chunk):
        lo, hi = max(s0 - pad, 0), min(s0 + chunk + pad, n)
        part = _spikes_core(t_ns[lo:hi], x[lo:hi], ok[lo:hi], threshold, floor, max_span, window, passes)
        out[s0:min(s0 + chunk, n)] = part[s0 - lo: s0 - lo + min(chunk, n - s0)]
    return out


def looks_quantised(x: np.ndarray) -> bool:
    """True when (almost) all finite values are whole numbers (ADC counts stored as float)."""
    y = x[:: max(1, x.size // 100_000)]  # a sample of the values is enough
    y = y[np.isfinite(y)]
    if y.size == 0:
        return False
    return bool(np.mean(y == np.round(y)) > 0.99)


def _true_stretches(same: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) of the stretches of True in a bool array (few, even for N = 1e7)."""
    d = np.diff(same.view(np.int8), prepend=np.int8(0), append=np.int8(0))
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)


def _mark(n: int, starts: np.ndarray, stops: np.ndarray) -> np.ndarray:
    out = np.zeros(n, bool)
    for a, b in zip(starts.tolist(), stops.tolist()):  # one per stuck run: few
        out[a:b] = True
    return out


def runs_of_identical(x: np.ndarray, ok: np.ndarray, min_run: int, jump_units: float | None = None) -> np.ndarray:
    """(N,) bool: sample belongs to a stuck run of >= ``min_run`` identical consecutive ``ok`` values.

    With ``jump_units`` (for quantised counts, where a slowly varying axis legitimately stays
    on one count for a while), a run only counts as stuck when the reading jumps by more than
    ``jump_units`` at one of its ends (the signal moved on while the sensor did not).
    """
    idx = np.flatnonzero(ok)
    out = np.zeros(x.shape, bool)
    if idx.size < min_run:
        return out
    y = x if idx.size == x.size else x[idx]
    same = y[1:] == y[:-1]                 # same[i]: y[i+1] repeats y[i]
    st, en = _true_stretches(same)         # run of values y[st] .. y[en]
    keep = (en - st + 1) >= min_run
    st, en = st[keep], en[keep]
    if jump_units is not None and st.size:
        before = np.where(st > 0, np.abs(y[np.maximum(st - 1, 0)] - y[st]), 0.0)
        after = np.where(en < y.size - 1, np.abs(y[np.minimum(en + 1, y.size - 1)] - y[en]), 0.0)
        keep = np.maximum(before, after) > jump_units
        st, en = st[keep], en[keep]
    if st.size:
        m = _mark(y.size, st, en + 1)
        out[idx[m]] = True
    return out


def frozen_frames(mag: np.ndarray, ok: np.ndarray, min_run: int) -> np.ndarray:
    """(N,) bool: all three axes repeat the same reading for >= ``min_run`` samples (a frozen frame).

    Samples that are not ``ok`` break a run.  Works on the axis columns in place (no copy of mag).
    """
    n = mag.shape[0]
    if n < min_run:
        return np.zeros(n, bool)
    same = ok[1:] & ok[:-1]
    for a in range(3):
        same &= mag[1:, a] == mag[:-1, a]
    st, en = _true_stretches(same)
    keep = (en - st + 1) >= min_run
    return _mark(n, st[keep], en[keep] + 1)


def saturation(x: np.ndarray, ok: np.ndarray, repeats: int, limits: tuple[float, ...],
               pile_up: float = 3.0) -> np.ndarray:
    """(N,) bool: reading at a range limit.

    With configured ``limits`` (low, high): readings at or beyond them.  Otherwise an axis'
    extreme value that occurs at least ``repeats`` times *and* piles up: at least ``pile_up``
    times as often as the next value inwards (a clipped signal spends all its excursion beyond
    the limit at the limit; a smooth or noisy signal thins out towards its extremes, and a slow
    quantised one rests on its extreme count only about as long as on the next).
    """
    out = np.zeros(x.shape, bool)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return out
    y = x if idx.size == x.size else x[idx]
    if len(limits) == 2:
        lo, hi = limits
        out[idx] = (y <= lo) | (y >= hi)
        return out
    for v, inner in ((y.max(), lambda: np.max(y, where=y < y.max(), initial=-np.inf)),
                     (y.min(), lambda: np.min(y, where=y > y.min(), initial=np.inf))):
        hit = y == v
        n = np.count_nonzero(hit)
        if n < repeats:
            continue
        w = inner()
        n_next = np.count_nonzero(y == w) if np.isfinite(w) else 0
        if n >= pile_up * max(n_next, 1):
            out[idx[hit]] = True
    return out


def ingest_arrays(
    t_ns: np.ndarray,
    mag_raw: np.ndarray,
    *,
    gyro_rad_s: np.ndarray | None = None,
    sun_body: np.ndarray | None = None,
    dipole_Am2: np.ndarray | None = None,
    mag_temp_C: np.ndarray | None = None,
    row: np.ndarray | None = None,
    options: IngestOptions | None = None,
    source: str = "<memory>",
    log: list[str] | None = None,
    columns: tuple[str, ...] = (),
) -> RawTelemetry:
    """Sort, check and flag one pass of telemetry (see the module docstring for the decisions).

    ``t_ns`` (N,) int64 UTC ns, ``np.iinfo(int64).min`` (NaT) for a missing time tag;
    ``mag_raw`` (N, 3) raw units.  Optional columns are reordered with the samples.  ``log``
    holds decisions already taken by a reader (e.g. ignored columns); they come first.
    Raises :class:`TelemetryError` only when nothing usable is left (no sample with a time).
    """
    opt = options or IngestOptions()
    lg = _Log(source)
    for m in log or ():
        lg.lines.append(m)
    t = np.asarray(t_ns, dtype=np.int64)
    mag = np.asarray(mag_raw, dtype=np.float64)
    if mag.ndim != 2 or mag.shape[1] != 3 or mag.shape[0] != t.shape[0]:
        raise TelemetryError(f"{source}: mag_raw must be (N, 3) with N = len(t_ns) = {t.shape[0]}, got {mag.shape}")
    n_in = t.size
    rows = np.arange(n_in, dtype=np.int64) if row is None else np.asarray(row, dtype=np.int64)
    opt_cols = {"gyro_rad_s": gyro_rad_s, "sun_body": sun_body, "dipole_Am2": dipole_Am2, "mag_temp_C": mag_temp_C}
    opt_cols = {k: (None if v is None else np.asarray(v, dtype=np.float64)) for k, v in opt_cols.items()}

    nat = t == np.iinfo(np.int64).min
    if nat.any():
        bad = np.flatnonzero(nat)
        lg(f"{bad.size} sample(s) without a time tag cannot be placed in time and were removed (data {_rows(rows[bad])})")
        keep = ~nat
        t, mag, rows = t[keep], mag[keep], rows[keep]
        opt_cols = {k: (None if v is None else v[keep]) for k, v in opt_cols.items()}
    if t.size == 0:
        raise TelemetryError(f"{source}: no sample with a valid time tag (read {n_in} rows); check the 'time' column")

    order, back, dup = time_order(t)
    if back.any():
        t_file = t
        steps = np.flatnonzero(t_file[1:] < t_file[:-1]) + 1
        jump = t_file[steps - 1] - t_file[steps]
        k = int(np.argmax(jump))
        lg(
            f"time goes backwards at {steps.size} place(s) (largest step back {jump[k] * 1e-9:.6g} s at data row "
            f"{rows[steps[k]] + 1}); {int(back.sum())} sample(s) out of order flagged UNSORTED and the "
            "samples sorted stably by time"
        )
    if back.any():  # reorder only when needed (a day of 128 Hz data is ~0.5 GB)
        t, mag, rows = t[order], mag[order], rows[order]
        opt_cols = {k: (None if v is None else v[order]) for k, v in opt_cols.items()}
    q = np.zeros(t.size, np.uint32)
    q[back] |= np.uint32(Flag.UNSORTED)
    if dup.any():
        di = np.flatnonzero(dup)
        differ = np.any(mag[di] != mag[di - 1], axis=1) & np.all(np.isfinite(mag[di]), axis=1)
        lg(
            f"{di.size} duplicated time tag(s) (first at {_fmt_ns(t[di[0]])}, data {_rows(rows[di])}); the first "
            f"sample of each time is kept, the others flagged DUPLICATE"
            + (f" ({int(differ.sum())} of them with different readings)" if differ.any() else "")
        )
        q[dup] |= np.uint32(Flag.DUPLICATE)

    finite = np.all(np.isfinite(mag), axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        lg(f"{bad.size} sample(s) with NaN/inf in mag_x/y/z flagged NONFINITE (data {_rows(rows[bad])})")
        q[~finite] |= np.uint32(Flag.NONFINITE)
    for name, v in opt_cols.items():
        if v is not None and name != "sun_body":  # NaN Sun vector means "not valid" by contract
            nf = ~np.isfinite(v).all(axis=-1) if v.ndim == 2 else ~np.isfinite(v)
            if nf.any():
                lg(f"{int(nf.sum())} sample(s) with NaN/inf in {name} (data {_rows(rows[np.flatnonzero(nf)])}); "
                   "left as NaN for the stages that use it", logging.INFO)

    valid_t = ~dup
    gap, dt_med_s = gaps(t, valid_t, opt.gap_factor)
    if gap.any():
        gi = np.flatnonzero(gap)
        vi = np.flatnonzero(valid_t)
        prev = vi[np.searchsorted(vi, gi) - 1]
        lens = (t[gi] - t[prev]) * 1e-9
        lg(
            f"{gi.size} gap(s) longer than {opt.gap_factor:g} x the median interval {dt_med_s:.6g} s "
            f"(longest {lens.max():.6g} s before {_fmt_ns(t[gi[int(np.argmax(lens))]])}); next sample flagged GAP_BEFORE",
            logging.INFO,
        )
        q[gap] |= np.uint32(Flag.GAP_BEFORE)

    ok = valid_t & finite
    sat = np.zeros(t.size, bool)
    spk = np.zeros(t.size, bool)
    stk = np.zeros(t.size, bool)
    axes = "xyz"
    frozen = frozen_frames(mag, ok, opt.stuck_samples)
    if frozen.any():
        lg(f"{int(frozen.sum())} sample(s) in frames repeated unchanged on all three axes for >= {opt.stuck_samples} "
           f"samples (frozen telemetry; first at {_fmt_ns(t[np.argmax(frozen)])}) flagged STUCK")
    stk |= frozen
    for a in range(3):
        x = mag[:, a]
        quant = looks_quantised(x[ok])
        s = saturation(x, ok & ~frozen, opt.saturation_repeats, opt.saturation_units)
        if s.any():
            vals = np.unique(x[s])
            lg(f"{int(s.sum())} mag_{axes[a]} reading(s) at the range limit {', '.join(f'{v:g}' for v in vals[:4])} "
               "flagged SATURATED")
        sat |= s
        st = runs_of_identical(x, ok & ~s & ~frozen, opt.stuck_samples, opt.stuck_jump_units if quant else None)
        if st.any():
            lg(f"{int(st.sum())} mag_{axes[a]} reading(s) in runs of >= {opt.stuck_samples} identical values "
               f"(stuck sensor; first at {_fmt_ns(t[np.argmax(st)])}) flagged STUCK")
        stk |= st
        sp = spikes(t, x, ok & ~s & ~st & ~frozen, opt.spike_threshold_mad, opt.spike_floor_units)
        if sp.any():
            si = np.flatnonzero(sp)
            lg(f"{si.size} mag_{axes[a]} spike(s) beyond {opt.spike_threshold_mad:g} robust noise sigmas of the "
               f"cubic interpolation from the neighbouring samples flagged SPIKE (data {_rows(rows[si])})")
        spk |= sp
    q[sat] |= np.uint32(Flag.SATURATED)
    q[stk] |= np.uint32(Flag.STUCK)
    q[spk] |= np.uint32(Flag.SPIKE)

    n_use = int(usable(q).sum())
    lg(f"{t.size} samples from {_fmt_ns(t[0])} to {_fmt_ns(t[-1])}, median interval {dt_med_s:.6g} s; "
       f"{n_use} usable ({t.size - n_use} flagged unusable)", logging.INFO)
    return RawTelemetry(
        t_ns=t, mag_raw=mag, quality=q, log=tuple(lg.lines), row=rows, source=source, columns=tuple(columns),
        **opt_cols,
    )
