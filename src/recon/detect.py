"""Disturbance detection: CUSUM log-likelihood-ratio test (Bak 1999 eq. 7.11-7.12), gating,
event intervals, divergence monitoring and the smoothed-residual anomaly test.

CUSUM (Basseville & Nikiforov 1993; thesis 7.7).  Per axis, with innovations ``r`` that are
``N(0, s0^2)`` when the field is quiet (H0) and ``N(0, s1^2)`` when disturbed (H1), the
log-likelihood-ratio increment is (eq. 7.11)::

    s(k) = ln(s0/s1) + r(k)^2 / (2 s0^2) - r(k)^2 / (2 s1^2)

and the decision function (eq. 7.12) ``g(k) = max(0, g(k-1) + s(k))`` alarms while
``g(k) > h``.  The thesis used fixed ``s0 = 10 nT``, ``s1 = 100 nT``, ``h = 20``.  Here ``s0``
is what the filter predicts for that innovation (the diagonal of ``H P- H^T + R``, thesis p. 144),
floored at ``sigma0_nT``, and ``s1 = s0 * sigma1_nT / sigma0_nT``: a CUSUM fed with a fixed
white-noise sigma trips permanently on the slow reference-field error.  ``g`` is capped at
``g_max`` so the alarm clears within a few samples of the disturbance ending.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .errors import InputError

__all__ = [
    "DetectorOptions",
    "CusumResult",
    "cusum",
    "cusum_reference",
    "nb_llr",
    "intervals",
    "change_points",
    "extend_to_change_points",
    "run_tails",
    "nis_divergence",
    "ResidualIntegrity",
    "residual_integrity",
    "perpendicular_anomaly_nT",
]


@dataclass(frozen=True)
class DetectorOptions:
    """``[detector]`` section of the mission file (defaults from thesis 7.7)."""

    enabled: bool = True
    sigma0_nT: float = 10.0        # H0 innovation sigma floor (thesis: 10 nT)
    sigma1_nT: float = 100.0       # H1 sigma; s1/s0 ratio = sigma1/sigma0 (thesis: 100 nT)
    threshold: float = 20.0        # h of eq. 7.12 (thesis: 20)
    g_max_factor: float = 2.0      # cap g at g_max_factor * threshold
    gate_sigma: float = 3.0        # innovation gate on |r| / sqrt(S), per axis
    start_after_s: float = 5.0    # no detection during the first seconds (filter transient)
    gap_reset_s: float = 10.0      # a data gap longer than this restarts detection (CUSUM 0, start_after_s)
    max_outage_s: float = 300.0    # rejected longer than this: declare divergence, resume updates
    deweight: str = "auto"         # during an alarm, update with the H1 variance instead of not at all:
                                   # "on" | "off" | "auto" (spinners only: measured on the simulator, a
                                   # pointer's yaw absorbs the FAC, a spinner loses its phase without it)
    deweight_after_s: float = 0.0  # ... once no full-weight update for this long
    deweight_factor: float = 4.0   # ... with variance R + factor * max(s1^2, innovation^2)
    deweight_rate_hz: float = 4.0  # ... per sample up to this rate, growing with the rate above it
                                   # (x rate / this, a fixed power spectral density: a current is a bias
                                   # over tens of seconds, and 8 Hz does not carry twice 4 Hz's
                                   # information about it).  Measured on nine freja sets at 8 Hz: 85
                                   # passes better, 26 worse, 12 x 1800 s median 0.079 -> 0.059, pooled
                                   # 0.090 -> 0.079 deg; at 2 Hz one pass's alarm lasted to its end
                                   # (docs/validation.md, thirty-sixth session)
    deweight_hold_axis: bool = True  # ... and, for a spinner, only on phase and spin rate: minutes of
                                     # FAC pulled the spin axis 0.1-0.2 deg otherwise, and the smoother
                                     # spread that over the whole pass (freja 600 s seed 15)
    deweight_sheet: str = "on"     # ... in the frame (magnetic east perpendicular to B, north perpendicular
                                   # to B, along B): the H1 variance along east, where an oval-aligned
                                   # current sheet puts its perturbation (Iijima & Potemra 1976); north
                                   # and along B keep R + cross_factor * innovation^2 + (cross_east *
                                   # east innovation)^2, and north gets the H1 variance too while its own
                                   # running normalised innovation^2 exceeds north_limit (a sheet not
                                   # along east); "on" | "off" (the H1 variance on every body axis).
                                   # Measured: freja 12 x 1800 s from 2025-06-21 median 0.293 -> 0.114,
                                   # worst 2.73 -> 0.57 deg (docs/validation.md, twenty-fourth session)
    deweight_cross_factor: float = 1.0  # ... those terms
    deweight_cross_east: float = 0.3
    deweight_north_tau_s: float = 10.0  # ... the running mean's time constant
    deweight_north_limit: float = 4.0
    deweight_hold_zone: bool = True     # with deweight_sheet, a spinner's H1 updates hold the spin axis inside
                                        # the auroral zone only: outside it, an alarm that outlasts the current
                                        # (a held axis left off) is corrected through north (freja 12 x 1800 s
                                        # false alarms, held everywhere -> in the zone: December 8.7 -> 4.3 %,
                                        # June 3.6 -> 1.3 %)
    rewind: bool = True            # on an alarm, restart from the state at the change point
    rewind_max_s: float = 120.0    # ... if it is at most this far back
    nis_window_s: float = 120.0    # window of the innovation-consistency (divergence) monitor
    nis_limit: float = 4.0         # mean NIS per axis above this over a window: inconsistent
    integrity_ratio: float = 5.0   # whole-pass integrity: the smoothed residual outside the auroral zone
                                   # above this many times the reference-field error the filter models
                                   # declares the estimate inconsistent: estimated again, and if still
                                   # so, reported not converged with a 180 deg sigma (0: off).  Measured
                                   # 2026-12-25 on 108 nominal freja / orsted passes: ratio <= 1.49
                                   # (tumblers <= 0.64); a lost freja pass (99 % flagged, 11.7 deg off,
                                   # 46 % within 3 sigma): 38
    second_pass: bool = True       # flag anomalies against the smoothed attitude and re-run
    anomaly_sigma: float = 3.0     # second pass: |perpendicular anomaly| > this * its expected sigma
    anomaly_floor_nT: float = 30.0 # second pass: and above this many nT
    anomaly_window_s: float = 300.0  # second pass: high-pass window of the anomaly
    dilate_s: float = 5.0          # widen flagged stretches by this much on each side
    release_quiet: str = "auto"    # second pass: the tails of the first run's alarms that its smoothed
                                   # state explains are used at full weight in the re-run, untested (and
                                   # again in a re-estimate with that estimate's flags): "on" | "off" |
                                   # "auto" (with H1 updates, i.e. spinners: a held spin axis a long
                                   # crossing left off tripped the test for minutes after it; freja 1800 s
                                   # 12 seeds 6.7 -> 4.3 % false alarms; orsted 30 seeds, an earlier form:
                                   # no false alarm fewer, seed 7 1.2 -> 3.1 deg)
    release_floor_nT: float = 25.0 # ... where the perpendicular residual against the smoothed attitude and
                                   # field error stays below this (freja 1800 s: 20 nT left seed 6's
                                   # false alarms, 30 nT pulled seed 2's spin axis 0.023 -> 0.072 deg)
    release_min_s: float = 3.0     # ... for at least this long (a few samples between loud ones are no
                                   # tail: freja 600 s seed 14 released one, 0.12 -> 0.18 deg; 30 s
                                   # released none of the 1800 s set's tails)
    release_min_samples: int = 16  # ... and at least this many samples (freja seed 2, 6000 s at 1 Hz: 6
                                   # released samples of a 45 nT current, 2.0 -> 4.6 deg; at 8 Hz 3 s
                                   # hold 24)
    backward_test_s: float = 300.0 # second pass, where it releases (release_quiet): an alarm's samples that a
                                   # detection run backward in time from the quiet data after the alarm
                                   # (reaching this far back, and at least to the alarm's start; 0: off)
                                   # finds quiet are not reported disturbed
                                   # (still processed as flagged): a spinner's test stays tripped for 1-2 min
                                   # after a current while the pulled phase recovers (freja 1800 s, 12 seeds:
                                   # false alarms 4.3 -> 1.4 %, the attitude unchanged)
    step_edges: str = "auto"       # second pass: find whole current crossings by their sheet edges:
                                   # "on" (flagged for the re-run) | "report" (reported disturbed only,
                                   # processed as without the flag) | "off" | "auto" (gravity-gradient
                                   # pointers "on", spinners "report"). A spinner's are looked for in GCRS
                                   # (its body-frame residual turns at the spin rate: freja 600 s false
                                   # alarms 1.4 -> 11.5 % there); "on" meets 90 % detection on freja but
                                   # whole crossings without data cost spin phase (12 x 1800 s median
                                   # 0.120 -> 0.172 deg); "report" meets it with the attitude as "off"
                                   # (docs/validation.md, twenty-third session)
    step_window_s: float = 10.0    # ... edges as steps of the perpendicular residual between the
                                   # means of this many seconds before and after a sample, inside the
                                   # auroral zone
    step_threshold_nT: float = 25.0  # ... a step larger than this (and than 8 sigma of the step's noise)
    step_group_gap_s: float = 120.0  # ... steps closer than this form one crossing, flagged from its
                                     # first to its last step
    step_report_group_gap_s: float = 180.0  # ... the same where the crossings are reported only
                                     # ("report"): a plateau of current the filter absorbed can last
                                     # longer between its edges, and reporting costs no attitude (freja
                                     # 1800 s Monte Carlo, twenty-seventh session: 120 -> 180 s, seeds
                                     # with a 150-165 s plateau 45-58 -> 99.5-100 % detected, false
                                     # alarms +0.1-0.3 points on 2 passes; for the pointers' "on" mode
                                     # 180 s cost orsted seed 17 0.79 -> 1.73 deg)

    def __post_init__(self) -> None:
        for name in ("sigma0_nT", "sigma1_nT", "threshold", "gate_sigma", "g_max_factor", "nis_limit",
                     "deweight_factor", "gap_reset_s", "step_threshold_nT", "release_floor_nT",
                     "release_min_s", "deweight_rate_hz"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not (isinstance(self.release_min_samples, int) and self.release_min_samples >= 1):
            raise ValueError(f"release_min_samples must be an integer >= 1, got {self.release_min_samples!r}")
        if self.backward_test_s < 0:
            raise ValueError(f"backward_test_s must be >= 0 (0: off), got {self.backward_test_s}")
        for name in ("step_window_s", "step_group_gap_s", "step_report_group_gap_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.sigma1_nT <= self.sigma0_nT:
            raise ValueError(f"sigma1_nT ({self.sigma1_nT}) must exceed sigma0_nT ({self.sigma0_nT})")
        if self.deweight not in ("auto", "on", "off"):
            raise ValueError(f"deweight must be 'auto', 'on' or 'off', got {self.deweight!r}")
        if self.deweight_sheet not in ("on", "off"):
            raise ValueError(f"deweight_sheet must be 'on' or 'off', got {self.deweight_sheet!r}")
        for name in ("deweight_cross_factor", "deweight_cross_east"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("deweight_north_tau_s", "deweight_north_limit"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.release_quiet not in ("auto", "on", "off"):
            raise ValueError(f"release_quiet must be 'auto', 'on' or 'off', got {self.release_quiet!r}")
        if self.step_edges not in ("auto", "on", "off", "report"):
            raise ValueError(f"step_edges must be 'auto', 'on', 'off' or 'report', got {self.step_edges!r}")
        if self.g_max_factor < 1.0:
            raise ValueError(f"g_max_factor must be >= 1, got {self.g_max_factor}")
        if not (self.integrity_ratio == 0 or self.integrity_ratio >= 1):
            raise ValueError(f"integrity_ratio must be 0 (off) or >= 1 (a residual that many times the modelled "
                             f"reference-field error), got {self.integrity_ratio}")


@numba.njit(cache=True)
def nb_llr(r, s0sq, s1sq):
    """Log-likelihood-ratio increment of thesis eq. 7.11 for one innovation ``r``."""
    return 0.5 * np.log(s0sq / s1sq) + 0.5 * r * r * (1.0 / s0sq - 1.0 / s1sq)


@dataclass(frozen=True)
class CusumResult:
    """``g (N,3)`` decision function, ``alarm (N,3)`` per axis, ``any_alarm (N,)``."""

    g: np.ndarray
    alarm: np.ndarray
    any_alarm: np.ndarray


@numba.njit(cache=True)
def _cusum_kernel(r, s0sq, s1sq, h, gmax):
    n, m = r.shape
    g = np.zeros((n, m))
    alarm = np.zeros((n, m), dtype=np.bool_)
    gk = np.zeros(m)
    for k in range(n):
        for i in range(m):
            if np.isfinite(r[k, i]):
                gk[i] = min(max(0.0, gk[i] + nb_llr(r[k, i], s0sq[k, i], s1sq[k, i])), gmax)
            g[k, i] = gk[i]
            alarm[k, i] = gk[i] > h
    return g, alarm


def _cusum_args(innov_nT, s_pred_nT2, options):
    r = np.asarray(innov_nT, float)
    if r.ndim == 1:
        r = r[:, None]
    if s_pred_nT2 is None:
        s = np.zeros_like(r)
    else:
        s = np.broadcast_to(np.asarray(s_pred_nT2, float).reshape(r.shape[0], -1), r.shape)
    s0sq = np.maximum(s, options.sigma0_nT**2)
    s1sq = s0sq * (options.sigma1_nT / options.sigma0_nT) ** 2
    return r, np.ascontiguousarray(s0sq), np.ascontiguousarray(s1sq)


def cusum(innov_nT: np.ndarray, s_pred_nT2: np.ndarray | None = None,
          options: DetectorOptions = DetectorOptions()) -> CusumResult:
    """CUSUM of eq. 7.11-7.12 over innovations ``innov_nT (N,3)`` (NaN = no sample, ``g`` held).

    ``s_pred_nT2 (N,3)``: the filter's predicted innovation variance (nT^2); ``None`` uses the
    fixed thesis sigmas.  Compiled; :func:`cusum_reference` is the plain-Python form."""
    r, s0sq, s1sq = _cusum_args(innov_nT, s_pred_nT2, options)
    g, alarm = _cusum_kernel(np.ascontiguousarray(r), s0sq, s1sq, options.threshold,
                             options.threshold * options.g_max_factor)
    return CusumResult(g=g, alarm=alarm, any_alarm=alarm.any(axis=1))


def cusum_reference(innov_nT, s_pred_nT2=None, options: DetectorOptions = DetectorOptions()) -> CusumResult:
    """Plain-Python CUSUM, literally eq. 7.11-7.12 (reference for the compiled path)."""
    r, s0sq, s1sq = _cusum_args(innov_nT, s_pred_nT2, options)
    n, m = r.shape
    g = np.zeros((n, m))
    gk = [0.0] * m
    gmax = options.threshold * options.g_max_factor
    for k in range(n):
        for i in range(m):
            if np.isfinite(r[k, i]):
                s = np.log(np.sqrt(s0sq[k, i]) / np.sqrt(s1sq[k, i])) \
                    + r[k, i] ** 2 / (2 * s0sq[k, i]) - r[k, i] ** 2 / (2 * s1sq[k, i])
                gk[i] = min(max(0.0, gk[i] + s), gmax)
            g[k, i] = gk[i]
    alarm = g > options.threshold
    return CusumResult(g=g, alarm=alarm, any_alarm=alarm.any(axis=1))


def change_points(g: np.ndarray, alarm: np.ndarray) -> np.ndarray:
    """For each alarm onset, the index of the last sample where ``g`` was 0 before it (the
    CUSUM's maximum-likelihood change time, Basseville & Nikiforov 1993 sec. 2.2)."""
    g = np.asarray(g, float)
    a = np.asarray(alarm, bool)
    if g.ndim == 2:
        g = g.max(axis=1)
    if a.ndim == 2:
        a = a.any(axis=1)
    onsets = np.flatnonzero(a & ~np.concatenate([[False], a[:-1]]))
    zero = np.flatnonzero(g <= 0.0)
    out = np.empty(onsets.size, dtype=np.int64)
    for j, k in enumerate(onsets):
        p = np.searchsorted(zero, k) - 1
        out[j] = zero[p] + 1 if p >= 0 else 0
    return out


def extend_to_change_points(g: np.ndarray, alarm: np.ndarray) -> np.ndarray:
    """Alarm flags ``(N,)`` widened backwards from each onset to its change point."""
    a = np.asarray(alarm, bool)
    if a.ndim == 2:
        a = a.any(axis=1)
    out = a.copy()
    onsets = np.flatnonzero(a & ~np.concatenate([[False], a[:-1]]))
    for c, k in zip(change_points(g, a), onsets):
        out[c:k] = True
    return out


def dilate(t_ns: np.ndarray, flags: np.ndarray, half_width_s: float) -> np.ndarray:
    """Flags widened by ``half_width_s`` on each side (time based, so gaps are respected)."""
    f = np.asarray(flags, bool)
    if half_width_s <= 0 or not f.any():
        return f.copy()
    t = np.asarray(t_ns, np.int64)
    w = int(half_width_s * 1e9)
    idx = np.flatnonzero(f)
    lo = np.searchsorted(t, t[idx] - w, side="left")
    hi = np.searchsorted(t, t[idx] + w, side="right")
    diff = np.zeros(t.size + 1, np.int64)
    np.add.at(diff, lo, 1)
    np.add.at(diff, hi, -1)
    return np.cumsum(diff[:-1]) > 0


def intervals(t_ns: np.ndarray, flags: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous runs of ``flags`` as ``(first_ns, last_ns)`` sample times."""
    t = np.asarray(t_ns, np.int64)
    f = np.asarray(flags, bool)
    if t.shape != f.shape:
        raise InputError(f"intervals: t_ns {t.shape} and flags {f.shape} must have the same shape")
    if not f.any():
        return []
    d = np.diff(np.concatenate([[0], f.astype(np.int8), [0]]))
    starts = np.flatnonzero(d == 1)
    stops = np.flatnonzero(d == -1) - 1
    return [(int(t[a]), int(t[b])) for a, b in zip(starts, stops)]


def run_tails(runs: np.ndarray, hits: np.ndarray, whole_if_clean: bool = False) -> np.ndarray:
    """(N,) bool: in each contiguous run of ``runs (N,)`` the samples after its last ``hits (N,)``
    sample (the whole run if it holds none and ``whole_if_clean``).  The second pass releases these
    tails of the first run's alarms: the field there is quiet by the smoothed attitude, while the
    gaps between the hits of one crossing stay flagged."""
    r = np.asarray(runs, bool)
    h = np.asarray(hits, bool)
    if r.shape != h.shape or r.ndim != 1:
        raise InputError(f"run_tails: runs {r.shape} and hits {h.shape} must be the same 1-d shape")
    h = h & r
    out = np.zeros(r.size, bool)
    d = np.diff(np.concatenate([[0], r.astype(np.int8), [0]]))
    idx = np.flatnonzero(h)
    for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)):  # run = [a, b)
        j = np.searchsorted(idx, b) - 1  # the last hit before b
        if j >= 0 and idx[j] >= a:
            out[idx[j] + 1:b] = True
        elif whole_if_clean:
            out[a:b] = True
    return out


def _window_mean(t_s: np.ndarray, x: np.ndarray, used: np.ndarray, window_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Centred moving mean of ``x`` over used samples within +-window/2 (time based)."""
    xx = np.where(used, x, 0.0)
    c = np.concatenate([[0.0], np.cumsum(xx)])
    cn = np.concatenate([[0], np.cumsum(used.astype(np.int64))])
    lo = np.searchsorted(t_s, t_s - 0.5 * window_s, side="left")
    hi = np.searchsorted(t_s, t_s + 0.5 * window_s, side="right")
    cnt = cn[hi] - cn[lo]
    return (c[hi] - c[lo]) / np.maximum(cnt, 1), cnt


def nis_divergence(t_ns: np.ndarray, nu: np.ndarray, used: np.ndarray,
                   options: DetectorOptions = DetectorOptions()) -> np.ndarray:
    """Integrity monitor: ``(N,) bool`` where the windowed mean normalised innovation squared
    (per axis, over samples the filter used) exceeds ``nis_limit`` — the filter's predicted
    covariance does not explain its innovations (Bar-Shalom et al. 2001 sec. 5.4)."""
    t_s = (np.asarray(t_ns, np.int64) - int(t_ns[0])) * 1e-9
    nu2 = np.asarray(nu, float) ** 2
    ok = np.asarray(used, bool) & np.all(np.isfinite(nu2), axis=1)
    nis = np.where(ok[:, None], nu2, 0.0).mean(axis=1)
    m, cnt = _window_mean(t_s, np.where(ok, nis, 0.0), ok, options.nis_window_s)
    return (m > options.nis_limit) & (cnt >= 10)


# the integrity test's second limit: a pass whose calm samples are mostly not used is inconsistent
# from this ratio on (freja 1800 s, transverse moments 25 % off: a lost estimate 90 deg off with 94 %
# of its calm samples not used had a ratio of 4.98; 128 nominal passes leave at most 10.1 % unused)
INTEGRITY_FLAGGED_FRACTION = 0.5
INTEGRITY_FLAGGED_RATIO = 2.0


@dataclass(frozen=True)
class ResidualIntegrity:
    """Result of :func:`residual_integrity`: ``residual_nT`` the RMS per axis of the residual over
    the ``samples`` calm samples, ``expected_nT`` what the filter's reference-field error model
    allows there, ``ratio`` their quotient, ``unused_fraction`` the share of the calm samples the
    filter did not use, ``consistent`` (False: the estimate does not explain the calm data)."""

    residual_nT: float
    expected_nT: float
    ratio: float
    samples: int
    unused_fraction: float
    consistent: bool

    def to_dict(self) -> dict:
        return {"calm_residual_rms_nT": self.residual_nT, "expected_nT": self.expected_nT, "ratio": self.ratio,
                "calm_samples": self.samples, "calm_unused_fraction": self.unused_fraction,
                "consistent": self.consistent}


def residual_integrity(residual_body_nT: np.ndarray, calm: np.ndarray, used: np.ndarray, expected_nT: float,
                       limit: float, min_samples: int = 100) -> ResidualIntegrity:
    """Whole-pass integrity of an estimate from its smoothed residual where no current is expected.

    ``residual_body_nT (N,3)`` nT (measured minus reference rotated with the smoothed attitude),
    ``calm (N,)`` bool: usable samples away from the auroral zone, where field-aligned currents do
    not reach, so what is left is reference-field error (``expected_nT`` per axis, the filter's
    model of it) and attitude error; ``used (N,)`` the samples the filter used.  The residual RMS
    per axis over every calm sample, flagged or not, is compared with ``expected_nT``: a filter that
    lost the attitude flags the data it cannot explain as disturbed, so its used samples fit and only
    the whole calm stretch shows it (freja 1800 s, 15 % transverse-moment error with the old alarm
    variance: 1141 nT against 30 nT, 100 % of the calm samples flagged).  Inconsistent when the
    ratio exceeds ``limit`` (0: never), or :data:`INTEGRITY_FLAGGED_RATIO` while more than
    :data:`INTEGRITY_FLAGGED_FRACTION` of the calm samples were not used; fewer than
    ``min_samples`` calm samples give no verdict (consistent, NaN ratio)."""
    r = np.asarray(residual_body_nT, float)
    c = np.asarray(calm, bool) & np.all(np.isfinite(r), axis=1)
    n = int(c.sum())
    if n < min_samples or not expected_nT > 0:
        return ResidualIntegrity(math.nan, float(expected_nT), math.nan, n, math.nan, True)
    rms = float(np.sqrt(np.mean(np.sum(r[c] ** 2, axis=1)) / 3.0))
    ratio = rms / float(expected_nT)
    unused = float(1.0 - np.mean(np.asarray(used, bool)[c]))
    bad = limit > 0 and (ratio > limit or (unused > INTEGRITY_FLAGGED_FRACTION and ratio > INTEGRITY_FLAGGED_RATIO))
    return ResidualIntegrity(rms, float(expected_nT), ratio, n, unused, not bad)


def perpendicular_part_nT(res_body_nT: np.ndarray, b_model_body_nT: np.ndarray) -> np.ndarray:
    """(N,3) nT: the residual ``res_body_nT (N,3)`` minus its component along the model field
    ``b_model_body_nT (N,3)`` (both body frame): what a field-aligned current changes."""
    res = np.asarray(res_body_nT, float)
    b = np.asarray(b_model_body_nT, float)
    bh = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-9)
    return res - np.sum(res * bh, axis=1, keepdims=True) * bh


def perpendicular_anomaly_nT(t_ns: np.ndarray, res_body_nT: np.ndarray, b_model_body_nT: np.ndarray,
                             window_s: float) -> np.ndarray:
    """Magnitude (nT) of the high-passed field anomaly perpendicular to the model field.

    Field-aligned currents perturb the field perpendicular to B (thesis 7.4, Luehr 1997): the
    residual against the smoothed attitude minus its along-B part, minus its centred moving mean
    over ``window_s`` (which removes the slow reference-field error)."""
    perp = perpendicular_part_nT(res_body_nT, b_model_body_nT)
    t_s = (np.asarray(t_ns, np.int64) - int(t_ns[0])) * 1e-9
    ok = np.all(np.isfinite(perp), axis=1)
    hp = np.empty_like(perp)
    for i in range(3):
        m, _ = _window_mean(t_s, np.where(ok, perp[:, i], 0.0), ok, window_s)
        hp[:, i] = perp[:, i] - m
    return np.linalg.norm(hp, axis=1)


def step_statistic_nT(t_ns: np.ndarray, x_nT: np.ndarray, ok: np.ndarray, window_s: float,
                      min_side: int = 3) -> np.ndarray:
    """(N,) nT: the size of a step of ``x_nT (N,3)`` (e.g. the perpendicular residual) at each
    sample, insensitive to a linear trend: ``|1.5 (m1 - m-1) - 0.5 (m2 - m-2)|`` with ``m+-j`` the
    means over the used samples (``ok``) in the ``j``-th window of ``window_s`` seconds after /
    before the sample (time based; the sample itself in none).  A step of size A reads A, a ramp
    0.  NaN where a window has fewer than ``min_side`` samples.  A current sheet's edge (a tanh
    in latitude 0.05-0.4 deg wide, 1-6 s at 7.5 km/s) is a step here; the attitude cannot move
    the field that fast, and a slow reference or attitude error is a trend, not a step."""
    x = np.asarray(x_nT, float)
    ok = np.asarray(ok, bool) & np.all(np.isfinite(x), axis=1)
    t_s = (np.asarray(t_ns, np.int64) - int(t_ns[0])) * 1e-9
    k = np.arange(t_s.size)
    # window edges: [e0, e1) [e1, k) (k, e3] (e3, e4] as index ranges into the cumulative sums
    e0 = np.searchsorted(t_s, t_s - 2.0 * window_s, side="left")
    e1 = np.searchsorted(t_s, t_s - window_s, side="left")
    e3 = np.searchsorted(t_s, t_s + window_s, side="right")
    e4 = np.searchsorted(t_s, t_s + 2.0 * window_s, side="right")
    cn = np.concatenate([[0], np.cumsum(ok)])
    n = (cn[e1] - cn[e0], cn[k] - cn[e1], cn[e3] - cn[k + 1], cn[e4] - cn[e3])
    d2 = np.zeros(t_s.size)
    for i in range(x.shape[1]):
        c = np.concatenate([[0.0], np.cumsum(np.where(ok, x[:, i], 0.0))])
        s = (c[e1] - c[e0], c[k] - c[e1], c[e3] - c[k + 1], c[e4] - c[e3])
        m = [si / np.maximum(ni, 1) for si, ni in zip(s, n)]
        d = 1.5 * (m[2] - m[1]) - 0.5 * (m[3] - m[0])
        d2 += d * d
    good = np.all(np.stack(n) >= min_side, axis=0)
    return np.where(good, np.sqrt(d2), np.nan)


def step_crossings(t_ns: np.ndarray, step_nT: np.ndarray, zone: np.ndarray, threshold_nT: float,
                   group_gap_s: float, peak_margin_s: float | None = None,
                   peak_radius_s: float = 12.5) -> np.ndarray:
    """(N,) bool: inside each contiguous stretch of ``zone`` (e.g. the auroral zone), the samples
    whose step statistic exceeds ``threshold_nT`` are grouped (consecutive ones less than
    ``group_gap_s`` apart) and each group is flagged from its first to its last step: a
    field-aligned-current crossing is a run of sheet edges with the perturbation on between them
    (Luehr 1997; thesis figs. 7.4-7.7), which the attitude absorbs slowly but cannot follow at an
    edge.  ``peak_margin_s``: each group is flagged instead from its first edge's peak less this
    margin to its last edge's peak plus it, an edge's peak being a sample above the threshold whose
    statistic is the largest within ``peak_radius_s``: the statistic of an edge exceeds the
    threshold up to a window before and after the edge, and its side lobes there (half its size)
    are no edges."""
    t_s = (np.asarray(t_ns, np.int64) - int(t_ns[0])) * 1e-9
    z = np.asarray(zone, bool)
    st = np.nan_to_num(np.asarray(step_nT, float))
    hit = z & (st > threshold_nT)
    out = np.zeros(t_s.size, bool)
    if not hit.any():
        return out
    zid = np.cumsum(np.concatenate([[1], (z[1:] != z[:-1]).astype(np.int64)]))  # stretch id per sample
    ev = np.flatnonzero(hit)
    new_group = np.concatenate([[True], (np.diff(t_s[ev]) > group_gap_s) | (zid[ev][1:] != zid[ev][:-1])])
    starts = ev[new_group]
    ends = ev[np.concatenate([new_group[1:], [True]])]
    if peak_margin_s is not None:
        # edges: steps that are the largest statistic within peak_radius_s (an edge's statistic has
        # side lobes of half its size a window before and after it)
        lo = np.searchsorted(t_s, t_s[ev] - peak_radius_s, side="left")
        hi = np.searchsorted(t_s, t_s[ev] + peak_radius_s, side="right")
        peak = np.zeros(t_s.size, bool)
        for j, k in enumerate(ev):
            peak[k] = st[k] >= np.max(st[lo[j]:hi[j]])
    for a, b in zip(starts, ends):
        if peak_margin_s is not None:
            pk = a + np.flatnonzero(peak[a:b + 1])
            if pk.size:
                a = int(np.searchsorted(t_s, t_s[pk[0]] - peak_margin_s, side="left"))
                b = int(np.searchsorted(t_s, t_s[pk[-1]] + peak_margin_s, side="right")) - 1
        out[a:b + 1] = True
    return out
