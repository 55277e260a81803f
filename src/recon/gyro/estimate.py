"""Array-level entry points: IMU logs (local NED) and spacecraft telemetry (GCRS).

* :func:`estimate_imu` - gyro + accelerometer + magnetometer log to ``q_ned_from_body``
  (magnetic north; the declination is unknown offline) with one of ``triad``, ``quest``,
  ``csmo``, ``akf``.
* :func:`estimate_spacecraft` - gyro + magnetometer + Sun sensor against IGRF and the Sun
  ephemeris to ``q_gcrs_from_body``, with ``akf`` or ``csmo``; gyro-propagated through
  eclipse.

Defaults (documented in :class:`ImuOptions` / :class:`SpacecraftOptions`) are one fixed set
chosen for MEMS IMUs at 50-1000 Hz and for small-satellite rate gyros; they are not tuned per
recording.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from .. import rotations as rot
from ..errors import ConvergenceError, InputError
from .akf import AkfOptions, akf_filter
from .common import (F_UP_NED, G_STD_M_S2, estimate_dip_rad, estimate_gyro_bias_rad_s, integrate_quat, interval_rates,
                     mag_ref_ned, unit)
from .csmo import CsmoGains, csmo_filter, csmo_sigma_deg
from .wahba import quest, triad, wahba_svd

__all__ = ["IMU_METHODS", "ImuOptions", "ImuAttitude", "estimate_imu", "SpacecraftOptions",
           "estimate_spacecraft"]

IMU_METHODS = ("csmo", "akf", "triad", "quest")


@dataclass(frozen=True)
class ImuOptions:
    """Settings of :func:`estimate_imu` (one fixed default set, not tuned per log).

    CSMO: ``csmo_incl_bw_rad_s`` / ``csmo_head_bw_rad_s`` linear bandwidths ``K`` (Fourati
    eqs. 20-23; time constants 1/K = 3.3 s and 12.5 s), ``csmo_switch_fraction`` of K from the
    switching term, ``csmo_rho`` boundary layer, ``csmo_bias_damping`` (None: no bias state;
    ``Kb = (K / (2 zeta))^2``), ``csmo_heading_bias`` (bias also from the heading error),
    ``csmo_warmup_bw_rad_s`` extra bandwidth at the start decaying with ``csmo_warmup_s``
    (fast initial convergence; the bias gains use the base bandwidth), ``csmo_heading_gate_deg``
    / ``csmo_max_reject_s`` heading-error gate against magnetic disturbances that keep norm
    and dip plausible (0 = off; see :class:`~recon.gyro.csmo.CsmoGains`).
    Gating (CSMO and AKF): ``acc_tol_m_s2`` scale of | |f| - g | down-weighting,
    ``mag_norm_tol`` (relative), ``mag_dip_tol_deg``, ``mag_gate`` (skip beyond this many
    tolerances). QUEST/TRIAD: ``sigma_acc_rad``, ``sigma_mag_rad`` weights. ``akf``: the
    :class:`~recon.gyro.akf.AkfOptions` (its mag references are filled in from the data); its
    measurement noises are stated at ``akf_ref_rate_hz`` and scaled to the log's rate
    (variance ~ rate). Defaults at 100 Hz: ``sigma1_0 = 0.03``, ``K_R = 0.09`` per rad,
    ``sigma2 = 0.6``, gyro ARW 0.005 rad/s/sqrt(Hz): tilt and heading time constants of about
    2 s and 12 s (VQF's defaults are 3 s and 9 s).
    ``smooth``: offline forward-backward (csmo/akf): a second pass runs backwards in time from
    the forward pass's final state and the two are combined (equal weights for csmo,
    covariance-weighted for akf); lag errors of the two passes have opposite signs and cancel.
    ``False`` gives the causal filter.
    ``init_s``: length of the leading window averaged for the initial attitude and bias.
    ``dip_first_s``: estimate dip and field norm from the first seconds only (None = whole log,
    robust median over quasi-static samples). ``dip_deg``: use this dip instead (deg, down).
    """

    csmo_incl_bw_rad_s: float = 0.3
    csmo_head_bw_rad_s: float = 0.08
    csmo_switch_fraction: float = 0.5
    csmo_rho: float = 0.01
    csmo_bias_damping: float | None = 2.0
    csmo_heading_bias: bool = True
    csmo_warmup_bw_rad_s: float = 1.0
    csmo_warmup_s: float = 5.0
    csmo_heading_gate_deg: float = 25.0
    csmo_max_reject_s: float = 20.0
    acc_tol_m_s2: float = 1.0
    mag_norm_tol: float = 0.05
    mag_dip_tol_deg: float = 3.0
    mag_gate: float = 3.0
    sigma_acc_rad: float = 0.02
    sigma_mag_rad: float = 0.05
    init_s: float = 1.0
    smooth: bool = True
    dip_first_s: float | None = None
    dip_deg: float | None = None
    akf: AkfOptions = field(default_factory=lambda: AkfOptions(sigma1_0=0.03, k_r_per_rad=0.09, sigma2=0.6))
    akf_ref_rate_hz: float = 100.0


@dataclass(frozen=True)
class ImuAttitude:
    """``q_ned_from_body (N, 4)`` scalar-last, ``w >= 0`` (NaN where unobservable for
    triad/quest); ``bias_body_rad_s (N, 3)`` (zeros for triad/quest); ``dip_rad`` and
    ``mag_norm`` (input unit) used for the reference field; ``mag_used (N,) bool``."""

    q_ned_from_body: np.ndarray
    bias_body_rad_s: np.ndarray
    dip_rad: float
    mag_norm: float
    mag_used: np.ndarray
    method: str


def _check_imu(t_s, gyr, acc, mag):
    t = np.asarray(t_s, float)
    n = t.shape[0]
    out = []
    for name, a in (("gyr_rad_s", gyr), ("acc_m_s2", acc), ("mag", mag)):
        a = np.asarray(a, float)
        if a.shape != (n, 3):
            raise InputError(f"{name} must have shape ({n}, 3) to match time; got {a.shape}")
        out.append(a)
    if n < 2:
        raise InputError("an IMU log needs at least 2 samples")
    dt = np.diff(t)
    if not np.all(np.isfinite(t)) or np.any(dt <= 0):
        i = int(np.argmax(~(dt > 0))) + 1 if np.any(~(dt > 0)) else int(np.argmax(~np.isfinite(t)))
        raise InputError(f"time must be finite and strictly increasing; sample {i} breaks it - "
                         "sort the log and drop duplicate time stamps")
    return t, np.concatenate([[0.0], dt]), out[0], out[1], out[2]


def _hold_gyro(g: np.ndarray) -> np.ndarray:
    """Non-finite gyro rows take the previous finite row (zero before the first)."""
    g = g.copy()
    bad = ~np.isfinite(g).all(axis=1)
    if np.any(bad):
        idx = np.where(~bad, np.arange(len(g)), 0)
        np.maximum.accumulate(idx, out=idx)
        g = g[idx]
        g[~np.isfinite(g).all(axis=1)] = 0.0
    return g


def _initial_attitude(acc, mag, gyr, mag_ref, n_init, rest_rad_s=0.05):
    """TRIAD of the leading samples, averaged only over the initial rest (if any)."""
    wn = np.linalg.norm(gyr[:n_init], axis=1)
    moving = np.flatnonzero(~(wn < rest_rad_s))
    n_rest = int(moving[0]) if moving.size else n_init
    k = max(1, n_rest)
    f = np.nanmean(acc[:k], axis=0)
    m = np.nanmean(mag[:k], axis=0)
    q0 = triad(f, m, F_UP_NED, mag_ref)[0]
    if not np.isfinite(q0).all():
        qs = triad(acc, mag, F_UP_NED, mag_ref)
        ok = np.isfinite(qs).all(axis=1)
        if not np.any(ok):
            raise ConvergenceError("no sample has non-parallel accelerometer and magnetometer vectors; "
                                   "cannot initialise the attitude - check the acc_*/mag_* columns")
        q0 = qs[np.argmax(ok)]
    return q0


def _mag_deviation(acc, mag, dip, mnorm, opt: ImuOptions):
    """Normalised magnetic-disturbance deviation (dimensionless; 1 = one tolerance)."""
    mn = np.linalg.norm(mag, axis=1)
    sdip = -np.sum(unit(acc) * unit(mag), axis=1)
    ddip = np.arcsin(np.clip(sdip, -1, 1)) - dip
    dev2 = ((mn / mnorm - 1.0) / opt.mag_norm_tol) ** 2 + (ddip / math.radians(opt.mag_dip_tol_deg)) ** 2
    return np.sqrt(dev2)


def estimate_imu(t_s: np.ndarray, gyr_rad_s: np.ndarray, acc_m_s2: np.ndarray, mag: np.ndarray,
                 method: str = "csmo", options: ImuOptions = ImuOptions()) -> ImuAttitude:
    """Body orientation in local magnetic-north NED from an IMU log.

    ``t_s (N,)`` seconds (strictly increasing, any origin); ``gyr_rad_s (N, 3)`` body rates;
    ``acc_m_s2 (N, 3)`` specific force (at rest ~ +9.81 along body "up"); ``mag (N, 3)`` field in
    any consistent unit. ``method`` one of :data:`IMU_METHODS`. The reference field is
    ``[cos dip, 0, sin dip]`` with dip and norm estimated from the data
    (:func:`~recon.gyro.common.estimate_dip_rad`). Non-finite samples are skipped by the
    corrections (gyro rows are held).
    """
    if method not in IMU_METHODS:
        raise InputError(f"unknown IMU method {method!r}; choose one of {', '.join(IMU_METHODS)}")
    t, dt, gyr, acc, mag = _check_imu(t_s, gyr_rad_s, acc_m_s2, mag)
    n = t.shape[0]
    rate_hz = 1.0 / float(np.median(dt[1:]))
    n_init = max(1, int(round(options.init_s * rate_hz)))
    n_dip = None if options.dip_first_s is None else max(10, int(options.dip_first_s * rate_hz))
    dip, mnorm = estimate_dip_rad(acc, mag, gyr, n_first=n_dip)
    if options.dip_deg is not None:
        dip = math.radians(options.dip_deg)
    mref = mag_ref_ned(dip)
    dev = _mag_deviation(acc, mag, dip, mnorm, options)
    mag_ok = np.isfinite(dev) & (dev < options.mag_gate)
    zeros = np.zeros((n, 3))

    if method == "triad":
        q = triad(acc, mag, F_UP_NED, mref)
        return ImuAttitude(rot.quat_positive(q), zeros, dip, mnorm, np.isfinite(q).all(1), method)
    if method == "quest":
        sol = quest(acc, mag, F_UP_NED, mref, options.sigma_acc_rad, options.sigma_mag_rad)
        return ImuAttitude(rot.quat_positive(sol.q_ref_from_body), zeros, dip, mnorm,
                           np.isfinite(sol.q_ref_from_body).all(1), method)

    gyr = _hold_gyro(gyr)
    q0 = _initial_attitude(acc, mag, gyr, mref, n_init)
    b0 = estimate_gyro_bias_rad_s(gyr, acc, n_init)

    q_m = triad(acc, mag, F_UP_NED, mref) if method == "csmo" else None
    if method == "csmo":
        w_acc = 1.0 / (1.0 + ((np.linalg.norm(acc, axis=1) - G_STD_M_S2) / options.acc_tol_m_s2) ** 2)
        w_acc = np.where(np.isfinite(w_acc), w_acc, 0.0)
        w_mag = np.where(mag_ok, 1.0 / (1.0 + dev ** 2), 0.0)
        # warm-up: extra bandwidth decaying over csmo_warmup_s pulls a poor start in quickly
        boost = options.csmo_warmup_bw_rad_s * np.exp(-(t - t[0]) / options.csmo_warmup_s)
        k_incl = (options.csmo_incl_bw_rad_s + boost) * w_acc
        k_head = (options.csmo_head_bw_rad_s + boost) * w_acc * w_mag
        k = np.stack([k_incl, k_incl, k_head], axis=1)
        k_base = np.stack([options.csmo_incl_bw_rad_s * w_acc] * 2
                          + [options.csmo_head_bw_rad_s * w_acc * w_mag], axis=1)
        sf, rho = options.csmo_switch_fraction, options.csmo_rho
        if options.csmo_bias_damping is None:
            kb = np.zeros_like(k)
        else:
            kb = (k_base / (2.0 * options.csmo_bias_damping)) ** 2
            if not options.csmo_heading_bias:
                kb[:, 2] = 0.0
        gains = CsmoGains(sf * k * rho, (1.0 - sf) * k, kb, rho,
                          math.radians(options.csmo_heading_gate_deg), options.csmo_max_reject_s)
        used = mag_ok & (k_head > 0)

        def one_pass(sel, dts, w, qi, bi):
            g = CsmoGains(gains.k_switch[sel], gains.k_linear[sel], gains.k_bias[sel], rho,
                          gains.heading_gate_rad, gains.max_reject_s)
            # samples without a usable field still get the tilt correction (single-vector fallback)
            q, b = csmo_filter(dts, w, q_m[sel], g, qi, bi, z1_body=acc[sel], r1_nav=F_UP_NED)
            return q, b, None
    else:
        # akf: vector 1 = specific force vs up, vector 2 = horizontal magnetic north
        # noise given at akf_ref_rate_hz: per-sample variances scale with the rate so that the
        # filter's bandwidths (~ sigma_gyro / (sigma_meas sqrt(dt))) do not depend on it
        sc = rate_hz / options.akf_ref_rate_hz
        a0 = options.akf
        ao = replace(a0, sigma1_0=a0.sigma1_0 * math.sqrt(sc), sigma2=a0.sigma2 * math.sqrt(sc),
                     k_r_per_rad=a0.k_r_per_rad * sc, k_norm=a0.k_norm * sc)
        ao = replace(ao, horizontal2=True, mag_norm_ref=mnorm, mag_dip_ref_rad=dip,
                     mag_norm_tol=options.mag_norm_tol, mag_dip_tol_rad=math.radians(options.mag_dip_tol_deg),
                     mag_gate=options.mag_gate)
        used = None

        def one_pass(sel, dts, w, qi, bi):
            r = akf_filter(dts, w, acc[sel], F_UP_NED, mag[sel], np.array([1.0, 0.0, 0.0]), qi, bi, ao)
            return r.q_nav_from_body, r.bias_body_rad_s, r

    fwd = slice(None)
    qf, bf, rf = one_pass(fwd, dt, gyr, q0, b0)
    if used is None:
        used = rf.used2
    if not options.smooth:
        return ImuAttitude(qf, bf, dip, mnorm, used, method)
    rdt, rw = _reversed_rates(dt, gyr)
    bwd = slice(None, None, -1)
    qb, bb, rb = one_pass(bwd, rdt, rw, qf[-1], -bf[-1])
    qb, bb = qb[::-1], -bb[::-1]
    if rf is not None:
        q, _ = _combine(qf, rf.sigma_body_rad, qb, rb.sigma_body_rad[::-1])
    else:
        q, _ = _combine(qf, np.ones((n, 3)), qb, np.ones((n, 3)))
    return ImuAttitude(q, 0.5 * (bf + bb), dip, mnorm, used, method)


def _reversed_rates(dt: np.ndarray, gyr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inputs of a time-reversed pass: step sizes and negated rates, reversed order.

    Forward sample ``k`` propagates over ``(t_k-1, t_k]`` with ``w_k``; going backwards the
    step into reversed sample ``j`` (original ``k``) spans ``(t_k, t_k+1]``, so it uses
    ``-w_k+1`` and ``dt_k+1``.
    """
    rdt = np.r_[0.0, dt[1:][::-1]]
    rw = -np.concatenate([gyr[-1:], gyr[::-1][:-1]])
    return rdt, rw


# --------------------------------------------------------------------------------------------
# spacecraft
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SpacecraftOptions:
    """Settings of :func:`estimate_spacecraft` (units in the names).

    ``sigma_mag_deg``: direction error of the calibrated field against IGRF (model error and
    residual calibration dominate: ~100 nT of 20-50 uT), per sample at ``sigma_ref_rate_hz``
    (scaled by ``sqrt(rate / sigma_ref_rate_hz)`` at higher rates, as are both sigmas: the error
    is slow, so more samples per second carry no more information); ``sigma_sun_deg``: Sun-sensor error
    (0.7 deg by default: the 3-sigma bound then holds on the cubesat scenario, whose coarse photodiode heads err by ~0.7 deg; a fine Sun sensor is ~0.05 deg);
    ``gyro_noise_rad_s_sqrt_hz`` / ``bias_rw_rad_s2_sqrt_hz``: gyro ARW and bias walk;
    ``p0_bias_deg_s``: initial bias 1-sigma; ``csmo_bw_rad_s``: CSMO bandwidth (time constant
    1/K), ``csmo_bias_damping``. ``smooth``: run the filter forward and backward in time and
    combine the two passes (information-weighted for ``akf``, averaged for ``csmo``) - an
    offline product does not need causality.  ``gyro_samples``: "instantaneous" (the contract's
    body rate at the sample time; propagated with the two-sample trapezoid + coning rule of
    :func:`~recon.gyro.common.interval_rates`) or "interval_mean" (an integrating gyro whose
    sample is the mean rate since the previous one; used as is).  ``gap_s``: a gap in the data
    longer than this splits the record; each part is initialised on its own (a part without any
    epoch with both vectors keeps the gyro attitude from before the gap with a 180 deg sigma).
    """

    sigma_mag_deg: float = 0.5
    sigma_sun_deg: float = 0.7
    gyro_noise_rad_s_sqrt_hz: float = 1e-4
    bias_rw_rad_s2_sqrt_hz: float = 1e-7
    p0_att_deg: float = 5.0
    p0_bias_deg_s: float = 0.05
    csmo_bw_rad_s: float = 0.05
    csmo_switch_fraction: float = 0.3
    csmo_rho: float = 0.01
    csmo_bias_damping: float = 1.0
    smooth: bool = True
    gyro_samples: str = "instantaneous"
    sigma_ref_rate_hz: float = 1.0
    gap_s: float = 10.0

    def __post_init__(self) -> None:
        if self.gyro_samples not in ("instantaneous", "interval_mean"):
            raise InputError(f"[gyro] gyro_samples = {self.gyro_samples!r}; allowed: instantaneous (rate at the "
                             "sample time), interval_mean (integrating gyro: mean rate since the previous sample)")
        if not self.gap_s > 0:
            raise InputError(f"[gyro] gap_s = {self.gap_s}: must be > 0 s")
        if not self.sigma_ref_rate_hz > 0:
            raise InputError(f"[gyro] sigma_ref_rate_hz = {self.sigma_ref_rate_hz}: must be > 0 Hz")


def _check_sc(t_ns, gyro, b_body, b_ref, sun_body, sun_ref):
    t = np.asarray(t_ns)
    if t.ndim != 1 or t.shape[0] < 2:
        raise InputError("t_ns must be a 1-D array of at least 2 UTC nanosecond time stamps")
    t = t.astype(np.int64)
    n = t.shape[0]
    dt = np.diff(t)
    if np.any(dt <= 0):
        i = int(np.argmax(dt <= 0)) + 1
        raise InputError(f"t_ns must be strictly increasing; sample {i} breaks it - sort and de-duplicate")
    arrs = []
    for name, a in (("gyro_rad_s", gyro), ("b_body_nT", b_body), ("b_ref_gcrs_nT", b_ref),
                    ("sun_body", sun_body), ("sun_ref_gcrs", sun_ref)):
        a = np.asarray(a, float)
        if a.shape != (n, 3):
            raise InputError(f"{name} must have shape ({n}, 3); got {a.shape}")
        arrs.append(a)
    return t, np.concatenate([[0.0], dt * 1e-9]), arrs


def _sc_pass(dt, gyr, b_body, b_ref, sun_body, sun_ref, method, o: SpacecraftOptions, q0, b0):
    """One forward pass; returns q (N,4), bias (N,3), sigma_rad (N,3)."""
    n = dt.shape[0]
    if method == "akf":
        ao = AkfOptions(gyro_noise_rad_s_sqrt_hz=o.gyro_noise_rad_s_sqrt_hz,
                        bias_rw_rad_s2_sqrt_hz=o.bias_rw_rad_s2_sqrt_hz,
                        sigma1_0=math.radians(o.sigma_mag_deg), k_r_per_rad=0.0, k_norm=0.0,
                        sigma2=math.radians(o.sigma_sun_deg), horizontal2=False,
                        p0_att_rad=math.radians(o.p0_att_deg), p0_bias_rad_s=math.radians(o.p0_bias_deg_s))
        r = akf_filter(dt, gyr, b_body, b_ref, sun_body, sun_ref, q0, b0, ao)
        return r.q_nav_from_body, r.bias_body_rad_s, r.sigma_body_rad
    sol = wahba_svd(np.stack([b_body, sun_body], 1), np.stack([b_ref, sun_ref], 1),
                    np.radians([o.sigma_mag_deg, o.sigma_sun_deg]))
    k = np.full((n, 3), o.csmo_bw_rad_s)
    have = np.isfinite(sol.q_ref_from_body).all(axis=1)
    sf, rho = o.csmo_switch_fraction, o.csmo_rho
    gains = CsmoGains(sf * k * rho, (1 - sf) * k, (k / (2 * o.csmo_bias_damping)) ** 2, rho)
    # eclipse: the field alone still corrects two axes (single-vector fallback)
    q, b = csmo_filter(dt, gyr, sol.q_ref_from_body, gains, q0, b0, z1_body=b_body, r1_nav=b_ref)
    sig_m = np.sqrt(np.abs(np.diagonal(sol.cov_body_rad2, axis1=1, axis2=2)))
    sig = np.radians(csmo_sigma_deg(dt, k, sig_m, o.gyro_noise_rad_s_sqrt_hz, have))
    return q, b, sig


def _combine(qf, sf, qb, sb):
    """Information-weighted combination of two attitude estimates (small-angle, body axes)."""
    d = rot.quat_to_rotvec(rot.quat_multiply(rot.quat_conj(qf), qb))  # qb = qf (x) exp(d)
    wf = 1.0 / np.maximum(sf, 1e-12) ** 2
    wb = 1.0 / np.maximum(sb, 1e-12) ** 2
    frac = wb / (wf + wb)
    q = rot.quat_positive(rot.quat_multiply(qf, rot.rotvec_to_quat(frac * d)))
    s = 1.0 / np.sqrt(wf + wb)
    return q, s


def estimate_spacecraft(t_ns: np.ndarray, gyro_rad_s: np.ndarray, b_body_nT: np.ndarray,
                        b_ref_gcrs_nT: np.ndarray, sun_body: np.ndarray, sun_ref_gcrs: np.ndarray,
                        method: str = "akf", options: SpacecraftOptions = SpacecraftOptions()
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gyro-aided two-vector attitude of a spacecraft.

    Inputs (time-first): ``t_ns (N,)`` UTC ns; ``gyro_rad_s (N, 3)`` body rates relative to
    inertial space; ``b_body_nT (N, 3)`` calibrated field in body axes and ``b_ref_gcrs_nT (N, 3)``
    the IGRF field in GCRS (NaN rows = unusable sample); ``sun_body (N, 3)`` Sun unit vector in
    body axes, NaN when invalid (eclipse, out of the sensor's field of view) and
    ``sun_ref_gcrs (N, 3)`` the ephemeris Sun direction in GCRS.

    ``method="akf"``: the adaptive MEKF (:mod:`recon.gyro.akf`) with the field as vector 1 and
    the Sun as vector 2 (full 3-D updates, constant noise); ``"csmo"``: the CSMO
    (:mod:`recon.gyro.csmo`) corrected by the Wahba solution where both vectors exist. Through
    eclipse both propagate the gyro with the estimated bias. With ``options.smooth`` a
    backward pass (time-reversed rates) is combined with the forward one.

    Returns ``(q_gcrs_from_body (N, 4) with w >= 0, sigma_deg (N, 3) about body axes,
    bias_rad_s (N, 3))``. Initialised from the first epoch with both vectors (Wahba); raises
    :class:`ConvergenceError` when no epoch has both.
    """
    if method not in ("akf", "csmo"):
        raise InputError(f"unknown spacecraft gyro method {method!r}; choose 'akf' or 'csmo'")
    t, dt, (gyr, b_body, b_ref, sun_body, sun_ref) = _check_sc(t_ns, gyro_rad_s, b_body_nT, b_ref_gcrs_nT,
                                                                sun_body, sun_ref_gcrs)
    # the vector errors are mostly slow (field-model, orbit and calibration error; Sun-head
    # modelling), so their information per second does not grow with the sampling rate: the
    # per-sample sigmas are stated at sigma_ref_rate_hz and grow as sqrt(rate) above it
    rate_hz = 1.0 / float(np.median(dt[1:]))
    f = math.sqrt(max(1.0, rate_hz / options.sigma_ref_rate_hz))
    options = replace(options, sigma_mag_deg=options.sigma_mag_deg * f, sigma_sun_deg=options.sigma_sun_deg * f)
    gyr = _hold_gyro(gyr)
    if options.gyro_samples == "instantaneous":
        gyr = interval_rates(dt, gyr)  # -> the rate of each interval (the filters' propagation input)
    sol = wahba_svd(np.stack([b_body, sun_body], 1), np.stack([b_ref, sun_ref], 1),
                    np.radians([options.sigma_mag_deg, options.sigma_sun_deg]))
    have = np.isfinite(sol.q_ref_from_body).all(axis=1)
    if not np.any(have):
        raise ConvergenceError("no epoch has both a valid magnetometer and a valid Sun-sensor vector; "
                               "the gyro-aided estimator cannot be initialised - use the magnetometer-only MEKF")
    n = t.shape[0]
    # a gap longer than gap_s cannot be bridged by the gyro (the rate is unknown inside it): each
    # stretch between such gaps is estimated on its own, from its own two-vector initialisation
    cut = np.flatnonzero(dt > options.gap_s)
    bounds = np.r_[0, cut, n]
    q, s, bias = np.empty((n, 4)), np.empty((n, 3)), np.empty((n, 3))
    lost = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        sl = slice(a, b)
        if not have[sl].any():
            lost.append((a, b))
            continue
        q[sl], s[sl], bias[sl] = _one_record(dt[sl], gyr[sl], b_body[sl], b_ref[sl], sun_body[sl], sun_ref[sl],
                                             method, options, sol.q_ref_from_body[sl], have[sl])
    for a, b in lost:
        # no epoch with both vectors after the gap: the attitude is the gyro's from the nearest
        # estimated stretch, but nothing ties it to the one before the gap: reported as unknown
        if a == 0:
            q[a:b], bias[a:b] = [0.0, 0.0, 0.0, 1.0], 0.0
        else:
            q[a:b] = integrate_quat(q[a - 1], gyr[a:b] - bias[a - 1], dt[a:b])
            bias[a:b] = bias[a - 1]
        s[a:b] = math.pi
    bad = ~(np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(s), axis=1))
    if bad.any() and not bad.all():
        # a numerical failure at some samples is a flag, not NaN in the product: the nearest
        # finite attitude, reported as unknown
        fin = np.flatnonzero(~bad)
        near = fin[np.clip(np.searchsorted(fin, np.flatnonzero(bad)), 0, fin.size - 1)]
        q[bad], bias[bad], s[bad] = q[near], bias[near], math.pi
    elif bad.all():
        raise ConvergenceError("the gyro-aided estimator produced no finite attitude; check the gyro, "
                               "magnetometer and Sun-sensor columns")
    return rot.quat_positive(q), np.degrees(s), bias


def _one_record(dt, gyr, b_body, b_ref, sun_body, sun_ref, method, options, q_wahba, have):
    """Forward (from the first two-vector epoch, Wahba initialisation) and backward passes over
    one stretch without gaps; ``dt[0]`` is ignored.  Returns ``(q, sigma_rad, bias)``."""
    n = dt.shape[0]
    i0 = int(np.argmax(have))
    sl = slice(i0, None)
    qf, bf, sf = _sc_pass(dt[sl] * np.r_[0.0, np.ones(n - i0 - 1)], gyr[sl], b_body[sl], b_ref[sl],
                          sun_body[sl], sun_ref[sl], method, options, q_wahba[i0], np.zeros(3))
    # backward pass (reversed order, negated rates) from the forward pass's last state over the
    # whole record when smoothing, else only over the samples before i0 (which the forward pass
    # never saw; the field keeps correcting two axes there)
    end = n if options.smooth else i0 + 1
    q = np.empty((n, 4))
    s = np.empty((n, 3))
    bias = np.empty((n, 3))
    q[i0:], s[i0:], bias[i0:] = qf, sf, bf
    if end > 1 and (options.smooth or i0 > 0):
        bsl = slice(0, end)
        rdt, rw = _reversed_rates(np.r_[0.0, dt[1:end]], gyr[bsl] - bf[-1])
        qb, bb, sb = _sc_pass(rdt, rw, b_body[bsl][::-1], b_ref[bsl][::-1], sun_body[bsl][::-1],
                              sun_ref[bsl][::-1], method, options, qf[end - 1 - i0], np.zeros(3))
        qb, sb = qb[::-1], sb[::-1]
        bb = bf[-1] - bb[::-1]
        q[:i0], s[:i0], bias[:i0] = qb[:i0], sb[:i0], bb[:i0]
        if options.smooth:
            q[i0:], s[i0:] = _combine(qf, sf, qb[i0:], sb[i0:])
    return q, s, bias
