"""One pass through recon: the stages in order, with provenance.

    ingest -> orbit (SGP4, TEME -> GCRS/ITRS) -> field (IGRF-14) and Sun/eclipse
           -> scalar calibration (attitude-independent, thesis 7.2.1)
           -> estimation (initialisation, forward MEKF with CUSUM detection, RTS smoother)
           -> attitude-dependent calibration refinement and a second estimation
           -> products (attitude.parquet, calibration.json, events.parquet [, AEM, report])

The stage functions are exposed separately (:func:`prepare`, :func:`calibrate_stage`,
:func:`estimate_stage`, :func:`refine_stage`, :func:`write_products`) so that the CLI can re-run
one stage from the previous stage's outputs. Only this module, ``products``, ``batch`` and the
CLI touch files.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from . import __version__
from .calibrate import (
    Calibration,
    CalibrationOptions,
    apply_calibration,
    body_field_error_modes,
    calibrate_scalar,
    calibrate_vector,
    internal_error_regressors,
    magnetic_latitude_weights,
    spin_axis_correction,
    spin_axis_offset_fit,
)
from .config import Mission, load_mission, options_from_mapping
from .detect import DetectorOptions, residual_integrity
from .errors import ConvergenceError, InputError
from .field import field_model_id, igrf_itrs
from .frames import apply, itrs_to_gcrs_matrix
from .ingest import Flag, IngestOptions, RawTelemetry
from .init import PriorOptions
from .io.atomic import staged_dir, write_json_atomic, write_parquet_atomic
from .io.telemetry import read_telemetry
from .io.tle import ElementSet, read_elements
from .mekf import (LOST_DETAIL, Estimate, Event, EstimatorOptions, adapt_field_error_sigma, choose_layout, estimate,
                   quiet_mask, quiet_stretch_start, resolve_options, whole_pass_scores)
from .orbit import Ephemeris, orbit_gcrs
from . import blocks as _blocks
from .rotations import quat_conj, quat_multiply, quat_rotate, quat_to_dcm, quat_to_rotvec
from .rotations import rotvec_to_quat as _rotvec_to_quat
from .sun import shadow, sun_gcrs_km
from .time import EOP, load_eop

log = logging.getLogger("recon.pipeline")

ProgressFn = Callable[[int, int, str], None]


@dataclass(frozen=True)
class PassInputs:
    """Everything the numeric stages need for one pass, on the telemetry time grid."""

    mission: Mission
    telemetry: RawTelemetry
    elements: tuple[ElementSet, ...]
    ephemeris: Ephemeris
    b_ref_gcrs_nT: np.ndarray          # (N, 3) IGRF-14 at the SGP4 position, GCRS (+ the fitted ring
                                       # current once with_external_field has run)
    b_ref_itrs_nT: np.ndarray          # (N, 3) the same in ITRS
    sun_gcrs_km: np.ndarray            # (N, 3)
    eclipse: np.ndarray                # (N,) bool, conical shadow (umbra or penumbra)
    quality: np.ndarray                # (N,) uint32 ingest flags + orbit/eclipse flags
    eop: EOP | None
    paths: Mapping[str, str]           # role -> path (telemetry, tle, mission, eop)
    recipe: Any = None                 # recon.recipe.Recipe or None
    log: tuple[str, ...] = ()
    gcrs_from_itrs: np.ndarray | None = field(default=None, repr=False)  # (N, 3, 3): v_gcrs = m @ v_itrs at each
    # sample (prepare's; see itrs_to_gcrs)
    eclipse_before_ns: int | None = None  # the last eclipse transition within [estimator] inertia_window_s
    # before the first sample (UTC ns, from the orbit; eclipse_transition_before), or None
    inertia_fit: Any = None  # recon.inertia_fit.TransverseInertiaFit adopted for this pass (transverse_inertia_stage)
    inertia_recentre: Any = None  # InertiaRecentre adopted for this pass (recentred_inputs)

    @property
    def inertia_kgm2(self) -> np.ndarray:
        """(3,) principal moments the estimator uses, kg m^2: the re-centred ones
        (:func:`recentred_inputs`), else the adopted fit's, else the mission's."""
        if self.inertia_recentre is not None:
            return np.asarray(self.inertia_recentre.inertia_kgm2, float)
        return self.mission.inertia if self.inertia_fit is None else np.asarray(self.inertia_fit.inertia_kgm2, float)

    @property
    def t_ns(self) -> np.ndarray:
        return self.telemetry.t_ns

    def itrs_to_gcrs(self) -> np.ndarray:
        """(N, 3, 3) ITRS-to-GCRS rotation at every sample (:func:`recon.frames.itrs_to_gcrs_matrix`
        with this pass's EOP): the one :func:`prepare` computed, else computed now."""
        m = self.gcrs_from_itrs
        if m is not None and m.shape == (self.t_ns.size, 3, 3):
            return m
        return itrs_to_gcrs_matrix(self.t_ns, eop=self.eop)

    @property
    def usable(self) -> np.ndarray:
        """Samples the calibration and the estimator may use (no unusable flag, finite orbit)."""
        from .ingest import usable

        return usable(self.quality) & np.all(np.isfinite(self.b_ref_gcrs_nT), axis=1)


@dataclass(frozen=True)
class PassResult:
    """What :func:`run_pass` wrote and the numbers a flight-dynamics engineer checks first."""

    out_dir: Path
    attitude_path: Path
    calibration_path: Path
    events_path: Path | None
    summary: dict[str, Any] = field(default_factory=dict)


def _options(cls, mission: Mission, section: str):
    return options_from_mapping(cls, mission.section(section), section)


def _estimator_options(mission: Mission) -> EstimatorOptions:
    """The mission's ``[estimator]`` section with its auto values resolved for its kind."""
    return resolve_options(_options(EstimatorOptions, mission, "estimator"), mission.kind)


def eclipse_transition_before(elements, t0_ns: int, eclipse0: bool, window_s: float, eop=None,
                              max_age_days: float = 3.0, step_s: float = 10.0) -> int | None:
    """The last eclipse entry or exit in the ``window_s`` before ``t0_ns`` (UTC ns): the orbit
    (SGP4) and the conical shadow on a ``step_s`` grid, ending with ``eclipse0`` (the shadow at
    ``t0_ns``); the transition is put midway between the two grid times around it.  None if there
    is none, or no orbit there.  A pass that starts a few minutes after a transition starts inside
    its thermal lag: freja seed 7 cut to start 60 s after an eclipse exit was 101 deg off (2.8 %
    within 3 sigma) with the inertia held constant from the start."""
    n = int(window_s // step_s)
    if n <= 0:
        return None
    t = np.append(int(t0_ns) - np.arange(n, 0, -1, dtype=np.int64) * int(round(step_s * 1e9)), np.int64(t0_ns))
    import warnings as _w

    with _w.catch_warnings():
        _w.simplefilter("ignore")  # a stale-TLE warning belongs to the data's own times (prepare)
        eph = orbit_gcrs(list(elements), t[:-1], eop=eop, max_age_days=max_age_days)
    ok = np.append(eph.sgp4_error == 0, True)
    ecl = np.append(np.asarray(shadow(eph.r_gcrs_km, sun_gcrs_km(t[:-1])).eclipse, bool), bool(eclipse0))
    ch = np.flatnonzero((ecl[:-1] != ecl[1:]) & ok[:-1] & ok[1:])
    if ch.size == 0:
        return None
    i = int(ch[-1])
    return int(t[i] + (t[i + 1] - t[i]) // 2)


def prepare(telemetry_path: str | Path, tle_path: str | Path, mission_path: str | Path | Mission, *,
            eop_path: str | Path | None = None, recipe=None) -> PassInputs:
    """Ingest, orbit, reference field and eclipse for one pass (stages 1-2)."""
    mission = mission_path if isinstance(mission_path, Mission) else load_mission(mission_path)
    if recipe is not None:
        from .recipe import apply_recipe, load_recipe

        if isinstance(recipe, (str, Path)):
            recipe = load_recipe(recipe)
        mission = apply_recipe(mission, recipe)
    # validate every stage section before any stage runs
    ingest_opt = _options(IngestOptions, mission, "ingest")
    for cls, sec in ((CalibrationOptions, "calibration"), (DetectorOptions, "detector"),
                     (EstimatorOptions, "estimator"), (PriorOptions, "prior")):
        _options(cls, mission, sec)
    _gyro_options(mission)
    orbit_opt = dict(mission.section("orbit"))
    max_age = float(orbit_opt.pop("max_age_days", 3.0))
    if orbit_opt:
        from .errors import ConfigError

        raise ConfigError(f"{mission.source}: unknown key(s) {', '.join(orbit_opt)} in [orbit]; allowed: max_age_days")
    eop = load_eop(eop_path) if eop_path is not None else None

    t0 = time.perf_counter()
    tm = read_telemetry(telemetry_path, ingest_opt)
    elements = tuple(read_elements(tle_path))
    msgs = list(tm.log)
    import warnings as _w

    with _w.catch_warnings(record=True) as caught:
        _w.simplefilter("always")
        eph = orbit_gcrs(list(elements), tm.t_ns, eop=eop, max_age_days=max_age)
    for w in caught:
        msgs.append(f"orbit: {w.message}")
        log.warning("%s", w.message)
    quality = tm.quality.copy()
    quality[eph.sgp4_error != 0] |= np.uint32(Flag.SGP4_ERROR)
    quality[np.abs(eph.age_days) > max_age] |= np.uint32(Flag.STALE_TLE)
    ok = eph.sgp4_error == 0
    b_itrs = np.full((tm.t_ns.size, 3), np.nan)
    if ok.any():
        b_itrs[ok] = igrf_itrs(tm.t_ns[ok], eph.r_itrs_km[ok])
    m = itrs_to_gcrs_matrix(tm.t_ns, eop=eop)
    b_gcrs = apply(m, b_itrs)
    sun = sun_gcrs_km(tm.t_ns)
    sh = shadow(eph.r_gcrs_km, sun)
    ecl = np.asarray(sh.eclipse, bool) & ok
    quality[ecl] |= np.uint32(Flag.ECLIPSE)
    before = None
    if ok[0]:
        est_opt = _estimator_options(mission)
        if est_opt.eclipse_resets and est_opt.inertia_window_s > 0:
            before = eclipse_transition_before(elements, int(tm.t_ns[0]), bool(ecl[0]), est_opt.inertia_window_s,
                                               eop=eop, max_age_days=max_age)
    if before is not None:
        msg = (f"the pass starts {(tm.t_ns[0] - before) * 1e-9:.0f} s after an eclipse "
               f"{'entry' if ecl[0] else 'exit'} (from the orbit): inside its thermal-lag window")
        msgs.append(msg)
        log.info("%s", msg)
    log.info("prepared %d samples (%.1f s of data) in %.2f s: %d element set(s), %d SGP4 errors, %d in eclipse",
             tm.t_ns.size, (tm.t_ns[-1] - tm.t_ns[0]) * 1e-9, time.perf_counter() - t0, len(elements),
             int((~ok).sum()), int(ecl.sum()))
    paths = {"telemetry": str(telemetry_path), "tle": str(tle_path)}
    if not isinstance(mission_path, Mission):
        paths["mission"] = str(mission_path)
    if eop_path is not None:
        paths["eop"] = str(eop_path)
    return PassInputs(mission=mission, telemetry=tm, elements=elements, ephemeris=eph, b_ref_gcrs_nT=b_gcrs,
                      b_ref_itrs_nT=b_itrs, sun_gcrs_km=sun, eclipse=ecl, quality=quality, eop=eop,
                      paths=paths, recipe=recipe, log=tuple(msgs), gcrs_from_itrs=m, eclipse_before_ns=before)


def _ring_current_basis(t_ns: np.ndarray, t_first_ns: int, t_last_ns: int) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """The ring-current model shared by the calibration's regressors and the reference correction:
    a uniform field ``D(t) m_hat`` along the IGRF dipole axis ``m_hat (3,)`` (ITRS, at the middle
    of ``t_first_ns..t_last_ns``) with ``D(t) = sum_k c_k f_k(t)``; returns ``(m_hat, f (N, k),
    names)``: ``f_0 = 1`` (nT), and over a span longer than two hours ``f_1`` a linear drift, -1 at
    ``t_first_ns`` to +1 at ``t_last_ns``."""
    from .field import coefficients_at, dipole_axis_itrs
    from .time import decimal_year

    mid = np.array([t_first_ns + (t_last_ns - t_first_ns) // 2], np.int64)
    g, h = coefficients_at(float(decimal_year(mid)[0]), nmax=1)
    m_hat = dipole_axis_itrs(g[1, 0], g[1, 1], h[1, 1])
    span_s = (t_last_ns - t_first_ns) * 1e-9
    cols, names = [np.ones(t_ns.size)], ["ring_current_nT"]
    if span_s > 7200.0:
        cols.append(((t_ns - t_first_ns) * 1e-9 - 0.5 * span_s) / (0.5 * span_s))
        names.append("ring_current_drift_nT")
    return m_hat, np.column_stack(cols), tuple(names)


TIME_SHIFT = "reference_time_shift_s"  # the calibration's name of the reference's time shift (s)


def external_field_regressors(t_ns: np.ndarray, b_ref_nT: np.ndarray,
                              dbdt_nT_s: np.ndarray | None = None) -> tuple[np.ndarray, tuple[str, ...]]:
    """Regressors of the reference-field error for the scalar calibration, ``(N, k)`` and names.

    A uniform external field along the IGRF dipole axis (the ring current, tens of nT, slowly
    varying) changes |B| by ``B_hat . m_hat`` per nT (to first order); a pass longer than two
    hours also gets a linear drift of it (:func:`_ring_current_basis`). Frame-independent (the
    dipole axis and ``b_ref`` are both ITRS). ``t_ns`` sorted.  With ``dbdt_nT_s (N,)``, the rate
    of change of ``|b_ref|`` along the orbit, a last column for a time shift ``dt`` of the reference
    (``|B(t + dt)| = |B| + dt d|B|/dt``; coefficient in s): an element set's along-track error
    moves the spacecraft along its track, 1 s per ~7.5 km.
    """
    if t_ns.size == 0:
        return np.zeros((0, 1)), ("ring_current_nT",)
    m_hat, f, names = _ring_current_basis(t_ns, int(t_ns[0]), int(t_ns[-1]))
    with np.errstate(invalid="ignore", divide="ignore"):
        proj = (b_ref_nT @ m_hat) / np.linalg.norm(b_ref_nT, axis=1)
    cols = proj[:, None] * f
    if dbdt_nT_s is not None:
        return np.column_stack([cols, np.asarray(dbdt_nT_s, float)]), names + (TIME_SHIFT,)
    return cols, names


def _orbits_spanned(inp: PassInputs, t_ns: np.ndarray) -> float:
    """How many orbits (the element set's mean motion) the samples ``t_ns`` span."""
    k = int(inp.ephemeris.set_index[0]) if inp.ephemeris.set_index[0] >= 0 else 0
    n_rev_day = float(inp.elements[k].mean_motion_rev_per_day)
    return (int(t_ns[-1]) - int(t_ns[0])) * 1e-9 * n_rev_day / 86400.0 if t_ns.size else 0.0


def _rate_along_orbit(t_ns: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``d x / dt`` per second of ``x (N, ...)`` at the samples ``t_ns (N,)`` (central differences on the
    actual times, one-sided at the ends; repeated time tags get the rate of their neighbours)."""
    t_s = (np.asarray(t_ns, np.int64) - int(t_ns[0])) * 1e-9
    keep = np.concatenate([[True], np.diff(t_s) > 0])
    if keep.sum() < 2:
        return np.zeros_like(np.asarray(x, float))
    d = np.gradient(np.asarray(x, float)[keep], t_s[keep], axis=0)
    return d[np.cumsum(keep) - 1]


def _added_external_terms(inp: PassInputs, cal: Calibration) -> dict | None:
    """The external-field terms (name -> value) :func:`with_external_field` adds to the reference,
    the time shift included; None when it adds none."""
    opt = _options(CalibrationOptions, inp.mission, "calibration")
    ex = cal.extra or {}
    seen = ex.get("external_field_observable") or {}
    # only the terms the field magnitude determined: a 10-minute pass leaves the ring current at
    # nearly its prior sigma, and its estimate then takes up other reference errors
    coef = {k: v for k, v in (ex.get("external_field_nT") or {}).items() if seen.get(k, False)}
    if not (opt.external_field_reference and coef and inp.usable.any()):
        return None
    return coef


def with_external_field(inp: PassInputs, cal: Calibration) -> PassInputs:
    """``inp`` with the external field the scalar calibration fitted (``cal.extra
    ["external_field_nT"]``, the ring current of :func:`external_field_regressors`) added to the
    reference field, ITRS and GCRS, (N, 3) nT: ``B_ref = IGRF + D(t) m_hat``.  The estimator, the
    attitude-dependent refinement and the products' model field then all use it (the ring current is
    the largest part of the reference error outside the auroral zone: 20-40 nT, nearly constant over
    a pass, which a 300 s Gauss-Markov field-error state cannot hold at the ends of a pass).  ``inp``
    unchanged when the calibration has no such term or ``[calibration] external_field_reference`` is
    off."""
    coef = _added_external_terms(inp, cal)
    if coef is None:
        return inp
    t = inp.t_ns
    t_ok = t[inp.usable]
    m_hat, f, names = _ring_current_basis(t, int(t_ok[0]), int(t_ok[-1]))
    shift_s = float(coef.pop(TIME_SHIFT, 0.0))
    if not set(coef) <= set(names):
        raise InputError(f"calibration external-field terms {sorted(coef)} do not match this pass's ring-current "
                         f"model {list(names)} (a calibration.json from a pass of another length?)")
    d_nT = f @ np.array([float(coef.get(n, 0.0)) for n in names])
    b_ext_itrs = d_nT[:, None] * m_hat[None, :]
    if shift_s:
        # the field where the spacecraft is dt later along the same track (first order)
        b_ext_itrs = b_ext_itrs + shift_s * _rate_along_orbit(t, inp.b_ref_itrs_nT)
    b_ext_gcrs = apply(inp.itrs_to_gcrs(), b_ext_itrs)
    log.info("reference field: %s (from the scalar calibration)", "; ".join(
        ([f"+ ring current {', '.join(f'{n} {coef[n]:+.1f}' for n in names if n in coef)} nT along the dipole axis"]
         if coef else []) + ([f"shifted {shift_s:+.3f} s along the orbit"] if shift_s else [])))
    return dataclasses.replace(inp, b_ref_itrs_nT=inp.b_ref_itrs_nT + b_ext_itrs,
                               b_ref_gcrs_nT=inp.b_ref_gcrs_nT + b_ext_gcrs)


def external_field_modes_gcrs(inp: PassInputs, cal: Calibration) -> np.ndarray | None:
    """(K, N, 3) nT, GCRS: 1-sigma patterns of the error of the reference's fitted parts, for the
    estimate's covariance: one per external-field term :func:`with_external_field` added
    (``sigma_k f_k(t) m_hat``, the calibration's marginal sigma of each term); the time shift's
    when one was kept (``sigma_dt dB_ref/dt``: kept at a 0.3-0.5 s sigma it leaves 3-20 nT of
    reference error along the track); and one measured but left out
    (``extra["time_shift_left_out_s"]``: ``hypot(estimate, sigma) dB_ref/dt``; freja 90 min with
    the element set 10 km off, +1.83 +- 0.65 s: 80.8 -> 100 % within 3 sigma).  None when there
    is none of these."""
    coef = _added_external_terms(inp, cal)
    t = inp.t_ns
    modes = []
    if coef is not None:
        sig = (cal.extra or {}).get("external_field_sigma_nT") or {}
        t_ok = t[inp.usable]
        m_hat, f, names = _ring_current_basis(t, int(t_ok[0]), int(t_ok[-1]))
        rot = inp.itrs_to_gcrs()
        modes = [float(sig[n]) * f[:, i][:, None] * apply(rot, np.broadcast_to(m_hat, (t.size, 3)))
                 for i, n in enumerate(names) if n in coef and np.isfinite(float(sig.get(n, np.nan)))]
    shift = time_shift_modes_gcrs(inp, cal)
    if shift is not None:
        modes.extend(shift)
    return np.stack(modes) if modes else None


def time_shift_modes_gcrs(inp: PassInputs, cal: Calibration) -> np.ndarray | None:
    """(K, N, 3) nT, GCRS, K <= 1: the time-shift part of :func:`external_field_modes_gcrs` (an
    element set's along-track error): ``sigma_dt dB_ref/dt`` for a shift applied to the reference;
    ``hypot(estimate, sigma) dB_ref/dt`` for one the fit kept but the reference did not get
    (``[calibration] external_field_reference = false``) or one measured and left out; None when
    there is none."""
    coef = _added_external_terms(inp, cal) or {}
    ex = cal.extra or {}
    sig = ex.get("external_field_sigma_nT") or {}
    fit = ex.get("external_field_nT") or {}
    if TIME_SHIFT in coef and np.isfinite(float(sig.get(TIME_SHIFT, np.nan))):
        # the shift's own error: the field where the spacecraft is sigma_dt further along the track
        amp = float(sig[TIME_SHIFT])
    elif TIME_SHIFT in fit and (ex.get("external_field_observable") or {}).get(TIME_SHIFT, False):
        # kept by the fit, not applied to the reference: the reference is off by all of it
        amp = math.hypot(float(fit[TIME_SHIFT]), float(sig.get(TIME_SHIFT, 0.0)))
    elif ex.get("time_shift_left_out_s") is not None:
        # a shift the fit found but did not determine well enough to apply: the reference is off
        # by about it along the track (its estimate and sigma in quadrature)
        amp = math.hypot(*map(float, ex["time_shift_left_out_s"]))
    else:
        return None
    return (amp * apply(inp.itrs_to_gcrs(), _rate_along_orbit(inp.t_ns, inp.b_ref_itrs_nT)))[None]


def _time_shift_determined(cal: Calibration, opt: CalibrationOptions) -> bool:
    """Whether the scalar fit's time shift of the reference (s) is kept: observable, and either
    determined to ``time_shift_max_sigma_s`` or ``time_shift_significance`` sigmas from zero with a
    sigma under ``time_shift_max_sigma_significant_s``.  A significant shift left out costs more
    than its sigma does applied: an element set 10 km off along track on orsted's 2 orbits fits
    +2.04 +- 0.29 s; without it 1.49 deg RMS at 75.6 % within 3 sigma, with it 0.95 deg at 100 %.
    The applied shift's sigma enters the covariance (:func:`external_field_modes_gcrs`)."""
    if not cal.extra["external_field_observable"][TIME_SHIFT]:
        return False
    dt, sig = float(cal.extra["external_field_nT"][TIME_SHIFT]), float(cal.extra["external_field_sigma_nT"][TIME_SHIFT])
    return bool(sig <= opt.time_shift_max_sigma_s
                or (sig <= opt.time_shift_max_sigma_significant_s and abs(dt) >= opt.time_shift_significance * sig))


def calibrate_stage(inp: PassInputs) -> Calibration:
    """Attitude-independent scalar calibration against |IGRF| along the orbit (thesis 7.2.1).

    Usable samples are decimated uniformly to ``[calibration] max_samples``; the auroral zone is
    down-weighted by magnetic latitude; a ring-current regressor absorbs the largest part of the
    reference error (:func:`external_field_regressors`), and IGRF's own coefficient error enters
    the covariance as a consider term (``[calibration] internal_error_*``,
    :func:`recon.calibrate.internal_error_regressors`). For spinners the spin-plane alignment of
    thesis 7.2.1 is added to ``extra["spin_plane_alignment"]``.
    """
    from .calibrate import spin_plane_alignment

    opt = _options(CalibrationOptions, inp.mission, "calibration")
    tm = inp.telemetry
    idx = np.flatnonzero(inp.usable)
    if idx.size > opt.max_samples:
        idx = idx[np.unique(np.linspace(0, idx.size - 1, opt.max_samples).round().astype(np.int64))]
    if idx.size == 0:
        raise InputError(f"{inp.paths.get('telemetry')}: no usable samples to calibrate with; "
                         "see the ingest log for why samples were flagged")
    t = tm.t_ns[idx]
    b = inp.b_ref_itrs_nT[idx]
    w, _ = magnetic_latitude_weights(b, inp.ephemeris.r_itrs_km[idx], opt.high_mlat_deg, opt.high_mlat_weight)
    temp = tm.mag_temp_C[idx] if tm.mag_temp_C is not None else None
    ext = {}
    if opt.external_field:
        dbdt = None
        if opt.reference_time_shift and _orbits_spanned(inp, t) >= opt.time_shift_min_orbits:
            dbdt = _rate_along_orbit(tm.t_ns, np.linalg.norm(inp.b_ref_itrs_nT, axis=1))[idx]
        nuis, names = external_field_regressors(t, b, dbdt)
        sig = np.full(len(names), opt.prior_external_sigma_nT)
        if dbdt is not None:
            sig[-1] = opt.prior_time_shift_s
        ext = dict(nuisance=nuis, nuisance_names=names, nuisance_prior_sigma=sig)
    if opt.internal_error_nmax > 0:
        cols, sig_i = internal_error_regressors(inp.ephemeris.r_itrs_km[idx], b, opt.internal_error_nmax,
                                                   opt.internal_error_rms_nT, opt.internal_error_decay)
        ext.update(internal=cols, internal_prior_sigma=sig_i)
    cal = calibrate_scalar(tm.mag_raw[idx], np.linalg.norm(b, axis=1), w, inp.mission.magnetometer, opt,
                           t_ns=t, temperature_C=temp, **ext)
    if TIME_SHIFT in ext.get("nuisance_names", ()) and not _time_shift_determined(cal, opt):
        # a short arc does not determine the shift: fit without it rather than hold it (held, its
        # 2 s prior would widen the gain and offset sigmas by tens of nT-equivalent; applied at a
        # 0.8 s sigma it took up the ring current: freja 1800 s seed 2, +1.3 s for a 1.7 km
        # element-set error, spin axis 0.023 -> 0.18 deg)
        log.info("calibration: the reference's time shift is not determined on this pass (%+.2f +- %.2f s: its "
                 "sigma above [calibration] time_shift_max_sigma_s = %g s, and not %g sigma from zero with a sigma "
                 "under time_shift_max_sigma_significant_s = %g s); fitted without it",
                 cal.extra["external_field_nT"][TIME_SHIFT], cal.extra["external_field_sigma_nT"][TIME_SHIFT],
                 opt.time_shift_max_sigma_s, opt.time_shift_significance, opt.time_shift_max_sigma_significant_s)
        ext = dict(ext, nuisance=ext["nuisance"][:, :-1], nuisance_names=ext["nuisance_names"][:-1],
                   nuisance_prior_sigma=ext["nuisance_prior_sigma"][:-1])
        # a shift the pass measured (observable) but not well enough to apply: its estimate and sigma
        # go into the covariance (one held near its prior says nothing about this element set)
        left_out = ([float(cal.extra["external_field_nT"][TIME_SHIFT]), float(cal.extra["external_field_sigma_nT"][TIME_SHIFT])]
                    if cal.extra["external_field_observable"][TIME_SHIFT] else [math.nan, math.nan])
        cal = calibrate_scalar(tm.mag_raw[idx], np.linalg.norm(b, axis=1), w, inp.mission.magnetometer, opt,
                               t_ns=t, temperature_C=temp, **ext)
        if np.all(np.isfinite(left_out)):
            cal.extra["time_shift_left_out_s"] = left_out  # (estimate, sigma) s, for the covariance
    if inp.mission.kind == "spinner":
        try:
            b_s = apply_calibration(cal, tm.mag_raw[idx], temp)
            sa = spin_plane_alignment(t, b_s, usable=w > 0)
            cal.extra["spin_plane_alignment"] = sa.to_dict()
            if opt.spin_axis_alignment:
                sc = spin_axis_correction(t, quat_rotate(inp.mission.magnetometer.sensor_to_body, b_s),
                                          int(np.argmax(inp.mission.inertia)), usable=w > 0)
                # only a tilt the data show (> 3 sigma): the nominal passes' 0.002-0.004 deg are noise
                sig = sc.alignment.axis_sigma_deg
                applied = bool(np.isfinite(sig) and sc.tilt_deg > 3.0 * sig)
                cal.extra["spin_axis_correction"] = {**sc.to_dict(), "applied": applied}
                log.info("calibration: the measured spin axis lies %.3f +- %.3f deg from the principal axis in the "
                         "nominal sensor-to-body mounting; %s (thesis 7.2.1)", sc.tilt_deg, sig,
                         "the mounting is tilted by that much" if applied else "not significant, mounting kept")
        except InputError as e:
            cal = dataclasses.replace(cal, warnings=cal.warnings + (f"spin-plane alignment not possible: {e}",))
    for m in cal.warnings:
        log.warning("calibration: %s", m)
    log.info("scalar calibration: |b| residual RMS %.2f nT -> %.2f nT over %d samples",
             cal.residual_rms_before_nT, cal.residual_rms_after_nT, cal.n_used)
    return cal


def calibration_document(inp: PassInputs, cal: Calibration, hashes: Mapping[str, str] | None = None) -> dict[str, Any]:
    """The ``calibration.json`` mapping: contract keys, diagnostics, data used, provenance.

    ``hashes`` (role -> SHA-256) when the caller has already hashed the inputs.
    """
    from .ingest import describe_flags
    from .products import file_sha256

    out = {k: v for k, v in cal.to_dict().items() if k != "covariance"}
    m = inp.mission
    out["prior"] = {"gain_nT_per_unit": m.magnetometer.gain.tolist(), "offset_units": m.magnetometer.offset.tolist()}
    tm = inp.telemetry
    out["data"] = {
        "n_samples": len(tm), "n_usable": int(inp.usable.sum()), "start": _iso(tm.t_ns[0]),
        "stop": _iso(tm.t_ns[-1]), "flags": describe_flags(inp.quality), "ingest_log": list(inp.log),
    }
    out["provenance"] = {
        "recon_version": __version__, "field_model": field_model_id(),
        "eop": inp.eop.source if inp.eop is not None else "none (UT1 = UTC, no polar motion)",
        "inputs": {role: {"path": p, "sha256": (hashes or {}).get(role) or file_sha256(p)}
                   for role, p in inp.paths.items()},
        "options": dataclasses.asdict(_options(CalibrationOptions, m, "calibration")),
    }
    return out


def sensor_to_body(inp: PassInputs, cal: Calibration) -> np.ndarray:
    """(4,) xyzw mounting the later stages use: the mission's ``sensor_to_body``, tilted by the
    calibration's spin-axis correction when it applied one (``extra["spin_axis_correction"]``, a
    spinner whose measured spin axis is > 3 sigma off the principal axis;
    :func:`recon.calibrate.spin_axis_correction`)."""
    q = np.asarray(inp.mission.magnetometer.sensor_to_body, float)
    corr = cal.extra.get("spin_axis_correction")
    if corr and corr.get("applied"):
        q = quat_multiply(np.asarray(corr["q_xyzw"], float), q)
    return q


def body_field(inp: PassInputs, cal: Calibration) -> np.ndarray:
    """Calibrated field in the body frame, (N, 3) nT: ``R(q_sensor_to_body) @ G @ (raw - o)`` with
    the mounting of :func:`sensor_to_body`."""
    b_sensor = apply_calibration(cal, inp.telemetry.mag_raw, inp.telemetry.mag_temp_C)
    return quat_rotate(sensor_to_body(inp, cal), b_sensor)


def calibration_error_modes(inp: PassInputs, cal: Calibration, use: np.ndarray) -> np.ndarray:
    """(K, N, 3) nT: 1-sigma body-field error patterns of the calibration's joint uncertainty
    (offsets, gains, temperature coefficients; :func:`recon.calibrate.body_field_error_modes`),
    the consider terms of the estimate."""
    modes, _ = body_field_error_modes(cal, inp.telemetry.mag_raw, inp.telemetry.mag_temp_C,
                                      quat_to_dcm(sensor_to_body(inp, cal)), use)
    return modes


def _dipole_axis_itrs(inp: PassInputs) -> np.ndarray:
    """(3,) unit vector, ITRS: the IGRF dipole axis (g10, g11, h11) at the pass's median epoch."""
    from .field import coefficients_at, dipole_axis_itrs
    from .time import decimal_year

    g, h = coefficients_at(float(np.median(decimal_year(inp.telemetry.t_ns))), nmax=1)
    return dipole_axis_itrs(g[1, 0], g[1, 1], h[1, 1])


def geomagnetic_latitude_deg(inp: PassInputs) -> np.ndarray:
    """(N,) geomagnetic (centred-dipole) latitude of the satellite, deg: ``asin(r_hat . m_hat)``
    with ``m_hat`` the IGRF dipole axis (g10, g11, h11) at the pass's median epoch, both ITRS."""
    from .field import dipole_latitude_deg

    return dipole_latitude_deg(inp.ephemeris.r_itrs_km, _dipole_axis_itrs(inp))


def magnetic_east_gcrs(inp: PassInputs) -> np.ndarray:
    """(N, 3) unit vectors, GCRS: geomagnetic (centred-dipole) east at the satellite, ``m_hat x
    r_hat`` (ITRS, ``m_hat`` as in :func:`geomagnetic_latitude_deg`) rotated to GCRS; NaN where
    the orbit is NaN.  An auroral current sheet runs along the oval, i.e. along geomagnetic east, and
    its perturbation lies along it (Iijima & Potemra 1976; the filter's H1 updates take it
    perpendicular to B, ``[detector] deweight_sheet``)."""
    e = np.cross(_dipole_axis_itrs(inp), inp.ephemeris.r_itrs_km)
    with np.errstate(invalid="ignore", divide="ignore"):
        e = e / np.linalg.norm(e, axis=1, keepdims=True)
    return apply(inp.itrs_to_gcrs(), e)


def _sheet_axis(inp: PassInputs, det_opt, kind: str, sel=slice(None), plan=None):
    """:func:`magnetic_east_gcrs` for the estimator (on ``sel``, or as block means on ``plan``),
    None where its forward passes do not use it (``recon.mekf.sheet_frame_on``)."""
    from .mekf import sheet_frame_on

    if not sheet_frame_on(det_opt, kind):
        return None
    e = magnetic_east_gcrs(inp)
    return _blocks.block_mean(e, plan) if plan is not None else e[sel]


@dataclass(frozen=True)
class _OwnTimeRows:
    """Samples that repeat an earlier time tag (ingest flag DUPLICATE, kept in the pass so the
    product has a row for each): ``sel`` the indices of the samples with a time of their own (what
    the estimators run on: they need strictly increasing time), ``back (N,)`` the position in
    ``sel`` of each sample's time, ``dup (N,)`` the repeats."""

    sel: np.ndarray
    back: np.ndarray
    dup: np.ndarray


def _own_time_rows(inp: PassInputs) -> _OwnTimeRows | None:
    """:class:`_OwnTimeRows` of the pass, None when every time tag is unique."""
    dup = (np.asarray(inp.quality, np.uint32) & np.uint32(int(Flag.DUPLICATE))) != 0
    if not dup.any():
        return None
    return _OwnTimeRows(np.flatnonzero(~dup), np.cumsum(~dup) - 1, dup)


def _expand_rows(obj, rows: _OwnTimeRows, t_full: np.ndarray):
    """A per-sample result dataclass on the own-time rows, expanded to every row: a repeated time
    tag gets the attitude of its first sample, is not ``used``/``disturbed`` (it is flagged
    DUPLICATE) and has no residual."""
    kw = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if f.name == "t_ns":
            kw[f.name] = t_full
        elif isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == rows.sel.size:
            v = v[rows.back]
            if f.name in ("used", "disturbed", "released", "quiet_flagged", "reported"):
                v = v & ~rows.dup
            elif f.name == "residual_body_nT":
                v = np.where(rows.dup[:, None], np.nan, v)
            kw[f.name] = v
    if isinstance(obj, Estimate):
        kw["start_index"] = int(rows.sel[obj.start_index])
        if obj.finish is not None:
            fin = obj.finish
            kw["finish"] = lambda: _expand_rows(fin(), rows, t_full)
    return dataclasses.replace(obj, **kw)


def estimate_stage(inp: PassInputs, cal: Calibration, *, detect: bool = True, q0=None,
                   w0_body_rad_s=None, exclude=None, covariance_terms: bool = True, q0_index: int = 0,
                   buffers=None, field_error_sigma_nT: float | None = None,
                   reference_consider_nT: float | None = None, release=None, quiet_flagged=None,
                   start_at: int | None = None, reported=None, alternatives=None) -> Estimate:
    """Initialise, forward MEKF with CUSUM detection, RTS smoother (thesis ch. 4, 7.3).
    ``exclude (N,)``: samples an earlier estimate flagged disturbed (skips the second pass);
    ``release (N,)`` with it: the samples that estimate's second pass released
    (:attr:`recon.mekf.Estimate.released`), and ``quiet_flagged (N,)`` those it kept flagged but
    found quiet (:attr:`recon.mekf.Estimate.quiet_flagged`), ``reported (N,)`` those it reported
    disturbed only (:attr:`recon.mekf.Estimate.reported`; not in ``exclude``);
    ``covariance_terms=False`` defers the consider/mixture covariance terms
    (:meth:`recon.mekf.Estimate.with_covariance_terms`); ``buffers`` see :func:`recon.mekf.estimate`;
    ``field_error_sigma_nT`` replaces the mission's (see :func:`field_error_check`), as does
    ``reference_consider_nT`` (:func:`reference_error_check`); ``start_at`` a sample to initialise
    at (:func:`restart_after_divergence`; not with block means); ``alternatives`` an earlier estimate's
    :meth:`recon.mekf.Estimate.alternatives` (a re-estimate from its state; not with block means)."""
    m = inp.mission
    est_opt = _options(EstimatorOptions, m, "estimator")
    if field_error_sigma_nT is not None:
        est_opt = dataclasses.replace(est_opt, field_error_sigma_nT=float(field_error_sigma_nT))
    if reference_consider_nT is not None:
        est_opt = dataclasses.replace(est_opt, reference_consider_nT=float(reference_consider_nT))
    det_opt = _options(DetectorOptions, m, "detector")
    if not detect:
        det_opt = dataclasses.replace(det_opt, enabled=False)
    prior = _options(PriorOptions, m, "prior")
    tm = inp.telemetry
    z = body_field(inp, cal)
    use = inp.usable & np.all(np.isfinite(z), axis=1)
    if use.sum() < 10:
        raise InputError(f"{inp.paths.get('telemetry')}: only {int(use.sum())} usable samples; "
                         "see the ingest log for why samples were flagged")
    noise = math.hypot(m.magnetometer.noise_nT, 0.0)
    plan = block_plan(inp, est_opt, use)

    def modes():  # evaluated only for the estimate whose covariance terms are computed
        return calibration_error_modes(inp, cal, use)

    if plan is not None:
        return _estimate_on_blocks(inp, plan, z, use, est_opt, det_opt, prior, noise,
                                   bias_modes=modes, q0=q0, w0_body_rad_s=w0_body_rad_s,
                                   exclude=exclude, covariance_terms=covariance_terms, q0_index=q0_index,
                                   buffers=buffers, reference_modes=lambda: external_field_modes_gcrs(inp, cal))
    rows = _own_time_rows(inp)
    sel = slice(None) if rows is None else rows.sel

    def pick(a):
        return None if a is None else np.asarray(a)[sel]

    def pick_modes(a):
        return None if a is None else np.asarray(a)[:, sel]

    k0 = q0_index if rows is None else int(rows.back[q0_index])
    k_start = None if start_at is None else (int(start_at) if rows is None else int(rows.back[start_at]))
    est = estimate(tm.t_ns[sel], np.where(use[:, None], z, np.nan)[sel], inp.b_ref_gcrs_nT[sel],
                   inp.ephemeris.r_gcrs_km[sel], pick(inp.eclipse), use[sel], inp.inertia_kgm2, m.kind, noise,
                   options=est_opt, detector=det_opt, dipole_Am2=pick(tm.dipole_Am2), q0=q0,
                   w0_body_rad_s=w0_body_rad_s, prior=prior, field_bias_modes_body_nT=lambda: modes()[:, sel],
                   mag_lat_deg=geomagnetic_latitude_deg(inp)[sel], sheet_axis_gcrs=_sheet_axis(inp, det_opt, m.kind, sel),
                   exclude=pick(exclude), release=pick(release),
                   quiet_flagged=pick(quiet_flagged), start_at=k_start, reported=pick(reported),
                   alternatives=None if alternatives is None else (*alternatives[:2], pick(alternatives[2])),
                   reference_modes_gcrs_nT=lambda: pick_modes(external_field_modes_gcrs(inp, cal)),
                   covariance_terms=covariance_terms, q0_index=k0, buffers=buffers if rows is None else None,
                   transition_before_ns=inp.eclipse_before_ns)
    if rows is not None:
        est = _expand_rows(est, rows, tm.t_ns)
    return est


def reestimate_exclude(est: Estimate) -> np.ndarray:
    """(N,) bool: the samples a re-estimate of the same pass processes as flagged, as ``est`` did:
    its disturbed samples, without those it reported disturbed only (:attr:`recon.mekf.Estimate.reported`),
    and those it held flagged but found quiet (:attr:`recon.mekf.Estimate.quiet_flagged`)."""
    out = np.asarray(est.disturbed, bool).copy()
    if est.reported is not None:
        out &= ~np.asarray(est.reported, bool)
    if est.quiet_flagged is not None:
        out |= np.asarray(est.quiet_flagged, bool)
    return out


def restart_after_divergence(inp: PassInputs, cal: Calibration, est: Estimate, *, detect: bool = True,
                             field_error_sigma_nT: float | None = None,
                             reference_consider_nT: float | None = None) -> Estimate:
    """``est``, or a restart that fits the pass better.  When ``est`` reports a divergence (a
    forced resume of updates, or persistent innovation inconsistency), the filter may have lost
    the attitude and then converged on a wrong one with a small covariance, which the smoother
    carries over the whole pass (orsted seed 58: the yaw lost in a crossing 1000 s after the start).
    Then the pass is estimated again with the filter started afresh (initialisation as at a pass
    start) at the first quiet stretch of at least ``[estimator] restart_quiet_s`` after the first
    such event, forward to the end and backward in time to the start; the run with the lower
    whole-pass robust innovation NLL (:func:`recon.mekf.whole_pass_scores`) is kept and the choice
    logged.  Not with a ``[prior]`` attitude, block means, or ``restart_quiet_s = 0``.  ``est``'s
    covariance buffers are reused (its products stay valid).  Covariance terms deferred."""
    m = inp.mission
    opt = _estimator_options(m)
    events = [e for e in est.events if e.kind in ("divergence", "resume")]
    # a smoother that failed leaves no finite attitude from its failure back to the pass start (the
    # recursion runs backward): that stretch says where the smoother broke, not where the filter
    # lost the attitude, so the other events, if any, set the restart (orsted seed 9 librating 10
    # deg: lost in a crossing at t0+1500 s, the first forced resume at t0+4775 s, the smoother's
    # stretch from t0: restarted at t0+0 s 106 deg, at t0+5270 s 0.42 deg)
    found = [e for e in events if not e.detail.startswith(LOST_DETAIL)]
    bad = sorted(e.start_ns for e in (found or events))
    if (not bad or opt.restart_quiet_s <= 0 or _options(PriorOptions, m, "prior").has_attitude
            or block_plan(inp, opt, inp.usable) is not None):
        return est
    t = inp.t_ns
    k_bad = int(np.searchsorted(t, bad[0]))
    k = quiet_stretch_start(t, inp.b_ref_gcrs_nT, inp.ephemeris.r_gcrs_km, inp.usable, opt,
                            geomagnetic_latitude_deg(inp), after_index=k_bad, min_s=opt.restart_quiet_s,
                            min_field_from_vertical_deg=opt.pointer_start_field_deg if m.kind == "gravity_gradient"
                            else 0.0)
    at = f"t0+{(bad[0] - int(t[0])) * 1e-9:.0f} s"
    if k is None:
        log.warning("divergence reported from %s; no quiet stretch of >= %.0f s after it to restart the filter from",
                    at, opt.restart_quiet_s)
        return est
    est, bufs = est.release_covariances()
    where = f"t0+{(int(t[k]) - int(t[0])) * 1e-9:.0f} s"
    try:
        alt = estimate_stage(inp, cal, detect=detect, covariance_terms=False, buffers=bufs, start_at=k,
                             field_error_sigma_nT=field_error_sigma_nT, reference_consider_nT=reference_consider_nT)
    except ConvergenceError as e:  # no hypothesis survives there: the first estimate is the answer
        log.warning("divergence reported from %s: the filter could not be restarted at %s (%s); the first estimate "
                    "kept", at, where, str(e).splitlines()[0])
        return est
    s0, s1 = whole_pass_scores([est.forward, alt.forward])
    if s1 < s0:
        log.warning("divergence reported from %s: the filter restarted at %s (a quiet stretch) fits the whole pass "
                    "better (robust NLL %.3f vs %.3f per innovation); kept", at, where, s1, s0)
        return alt
    log.info("divergence reported from %s: a restart of the filter at %s fits the pass no better (robust NLL %.3f vs "
             "%.3f per innovation); the first estimate kept", at, where, s1, s0)
    return est


# the least share of the usable samples an estimate must have used, converged, for its smoothed
# state and its own quiet stretches to be where the transverse moments are fitted; a fit made from
# a poorer estimate is followed by another, up to FIT_ROUNDS fits in all
FIT_MIN_USED = 0.5
FIT_ROUNDS = 3


def _fit_masks(inp: PassInputs, z_body_nT: np.ndarray, est: Estimate, sel) -> tuple[np.ndarray, np.ndarray]:
    """``(used, usable)`` (N,) bool over ``sel``: the samples ``est`` used, and the usable ones,
    both with a finite calibrated field ``z_body_nT (N,3)``."""
    ok = np.all(np.isfinite(z_body_nT), axis=1)
    return (np.asarray(est.used, bool) & ok)[sel], (np.asarray(inp.usable, bool) & ok)[sel]


def _poor_estimate(inp: PassInputs, cal: Calibration, est: Estimate) -> bool:
    """True if ``est`` did not converge or used fewer than :data:`FIT_MIN_USED` of the usable samples."""
    if est.converged_ns is None:
        return True
    used, usable = _fit_masks(inp, body_field(inp, cal), est, slice(None))
    return bool(used.sum() < FIT_MIN_USED * usable.sum())


def transverse_inertia_stage(inp: PassInputs, cal: Calibration, est: Estimate, rounds: int = 1):
    """A spinner's transverse principal moments fitted to the nutation in the samples ``est`` used
    (:func:`recon.inertia_fit.fit_transverse_inertia`, each quiet stretch started from ``est``'s
    smoothed state; from ``inp``'s moments, the prior centred on the mission's), or None: not a
    spinner, ``[estimator] transverse_inertia_fit = "off"``, block means, or data that do not
    determine the moments.  ``rounds``: the how-many-th fit of the pass this is.

    With moments far off the model's own nutation error trips the detector everywhere (freja seed
    3 with the transverse moments 10 % off: 94 % of the samples flagged, 0.82 deg; seed 9, 12 % off:
    lost, 87 deg), and the flags are no guide.  When ``est`` used fewer than :data:`FIT_MIN_USED`
    of the usable samples the fit runs on those outside the auroral zone instead; when it did not
    converge either, its stretches start from an estimate made without detection (which follows
    the data, currents and all) with wider start sigmas (2 deg, 1e-3 rad/s)."""
    from .inertia_fit import fit_transverse_inertia

    m = inp.mission
    opt = _estimator_options(m)
    if (m.kind != "spinner" or opt.transverse_inertia_fit == "off" or not isinstance(est, Estimate)
            or block_plan(inp, opt, inp.usable) is not None):
        return None
    det = _options(DetectorOptions, m, "detector")
    z = body_field(inp, cal)
    rows = _own_time_rows(inp)
    sel = slice(None) if rows is None else rows.sel
    used, usable = _fit_masks(inp, z, est, sel)
    mag_lat = geomagnetic_latitude_deg(inp)[sel]
    start, sig = est, {}
    if est.converged_ns is None or used.sum() < FIT_MIN_USED * usable.sum():
        calm = usable & quiet_mask(inp.b_ref_gcrs_nT[sel], inp.ephemeris.r_gcrs_km[sel], resolve_options(opt, m.kind),
                                   mag_lat)
        how = "its smoothed state"
        if est.converged_ns is None:
            start, _ = estimate_stage(inp, cal, detect=False, covariance_terms=False).release_covariances()
            sig = {"start_att_sigma_deg": 2.0, "start_rate_sigma_rad_s": 1e-3}
            how = "an estimate without detection (the estimate did not converge)"
        log.info("transverse inertia: the estimate used %d of %d usable samples; fitted on the %d outside the "
                 "auroral zone instead, from %s", int(used.sum()), int(usable.sum()), int(calm.sum()), how)
        used = calm
    dip = inp.telemetry.dipole_Am2
    return fit_transverse_inertia(
        inp.t_ns[sel], z[sel], inp.b_ref_gcrs_nT[sel], inp.ephemeris.r_gcrs_km[sel], inp.eclipse[sel], used,
        inp.inertia_kgm2, prior_kgm2=m.inertia, rounds=rounds, q_start=start.q_gcrs_from_body[sel],
        w_start_body_rad_s=start.w_body_rad_s[sel], spin_inertia_start_kgm2=start.spin_inertia_kgm2[sel],
        field_error_start_gcrs_nT=np.nan_to_num(np.asarray(start.field_error_gcrs_nT, float))[sel],
        noise_nT=m.magnetometer.noise_nT, options=opt, detector=det,
        mag_lat_deg=mag_lat, sheet_axis_gcrs=_sheet_axis(inp, det, m.kind, sel),
        dipole_Am2=None if dip is None else np.asarray(dip)[sel], transition_before_ns=inp.eclipse_before_ns, **sig)


def with_transverse_inertia(inp: PassInputs, est: Estimate, cal: Calibration, rounds: int = 1) -> PassInputs:
    """``inp`` with the transverse moments :func:`transverse_inertia_stage` fits to ``est``'s
    samples when the fit is significant (``|shift| / sigma >= [estimator]
    transverse_inertia_significance``), else ``inp`` (the decision logged)."""
    t0 = time.perf_counter()
    fit = transverse_inertia_stage(inp, cal, est, rounds)
    took = time.perf_counter() - t0
    if fit is None:
        if inp.mission.kind == "spinner" and _estimator_options(inp.mission).transverse_inertia_fit != "off":
            log.info("transverse inertia: not fitted (no quiet stretch of 120 s, data that do not determine it, a "
                     "minimum at or beyond the spin axis' moment, or block means); the moments kept")
        return inp
    opt = _estimator_options(inp.mission)
    what = (f"transverse inertia fitted to the nutation{f' (fit {rounds})' if rounds > 1 else ''}: "
            f"{np.array2string(fit.start_kgm2, precision=2)} -> "
            f"{np.array2string(fit.inertia_kgm2, precision=2)} kg m^2 (shift {fit.shift_kgm2:+.2f} +- "
            f"{fit.sigma_kgm2:.2f} kg m^2 formal along {np.array2string(fit.direction_kgm2, precision=2)}, NLL "
            f"-{fit.nll_gain:.1f}, {len(fit.segments)} quiet stretch(es), {fit.runs} filter runs in {took:.1f} s)")
    if fit.significance < opt.transverse_inertia_significance:
        log.info("%s: below %.1f sigma, the moments kept", what, opt.transverse_inertia_significance)
        return inp
    log.info("%s: the pass is estimated again with them", what)
    return dataclasses.replace(inp, inertia_fit=fit)


def estimate_with_transverse_inertia(inp: PassInputs, est: Estimate, cal: Calibration, reestimate) -> tuple:
    """``(inp, est)`` after fitting a spinner's transverse moments (:func:`with_transverse_inertia`)
    and, when the fit is adopted, estimating the pass again with them (``reestimate(inp, est) ->
    Estimate``); unchanged when it is not.  A fit made from a poor estimate (not converged, or
    using fewer than :data:`FIT_MIN_USED` of the usable samples) is followed by another from the
    re-estimate, up to :data:`FIT_ROUNDS` fits: with the moments 12-15 % off the first fit can land
    short or in another minimum (freja seed 3, 12 % off: I_y - I_x 9.9 against 13 kg m^2, 0.45 deg,
    94.7 % within 3 sigma; a second fit: 0.053 deg, 100 %.  Seed 6: 1.0 kg m^2, 0.16 deg, 60 % of the
    quiet samples flagged; its second fit, from a re-estimate still poor, 0.079 deg and 1.8 %;
    docs/validation.md, thirtieth session)."""
    for rnd in range(1, FIT_ROUNDS + 1):
        fitted = with_transverse_inertia(inp, est, cal, rnd)
        if fitted is inp:
            break
        poor = _poor_estimate(inp, cal, est)  # the estimate this fit started from
        inp, est = fitted, reestimate(fitted, est)
        if not poor:
            break
    return inp, est


@dataclass(frozen=True)
class InertiaRecentre:
    """A random-constant inertia state's estimate made the estimator's moment (a pointer's larger
    transverse moment, which carries the error of ``I_yy - I_xx``, the gravity-gradient torque
    about the boom).  ``start_kgm2 (3,)`` the moments the estimate ran with, ``inertia_kgm2 (3,)``
    with ``axis`` replaced by the smoothed estimate, ``shift_kgm2`` their difference,
    ``sigma_kgm2`` the smoothed 1-sigma, ``prior_sigma_kgm2`` the state's prior sigma
    (``[estimator] inertia_sigma_kgm2``), ``rounds`` how many re-centrings led here."""

    start_kgm2: np.ndarray
    inertia_kgm2: np.ndarray
    axis: int
    shift_kgm2: float
    sigma_kgm2: float
    prior_sigma_kgm2: float
    rounds: int = 1

    @property
    def significance(self) -> float:
        """``|shift| / prior sigma``."""
        return abs(self.shift_kgm2) / self.prior_sigma_kgm2

    def to_dict(self) -> dict[str, Any]:
        return {"start_inertia_kgm2": np.asarray(self.start_kgm2, float).tolist(),
                "inertia_kgm2": np.asarray(self.inertia_kgm2, float).tolist(), "axis": int(self.axis),
                "shift_kgm2": float(self.shift_kgm2), "sigma_kgm2": float(self.sigma_kgm2),
                "prior_sigma_kgm2": float(self.prior_sigma_kgm2), "rounds": int(self.rounds)}


# at most this many re-centrings of a random-constant inertia state per pass
RECENTRE_ROUNDS = 3


def inertia_recentre_stage(inp: PassInputs, est: Estimate, rounds: int = 1) -> InertiaRecentre | None:
    """The moment ``est``'s random-constant inertia state found (:class:`InertiaRecentre`, the
    ``rounds``-th re-centring of the pass), or None:
    ``[estimator] inertia_recentre = "off"``, no such state (spinners' states reset at eclipse
    transitions: their moment is a time series, not a constant), or no finite estimate.

    The state starts at the mission's moment with ``inertia_sigma_kgm2`` (5 kg m^2); a mission file
    whose transverse moments are a few percent off puts ``I_yy - I_xx`` several prior sigmas away
    (orsted, 4 % under and over: 15 kg m^2 against the true 0.53).  The state then finds the moment
    (seed 15: 189.05 -> 175.03 kg m^2, the other 174.0), but the forward pass ran on the wrong
    gravity-gradient torque about the boom until it had: yaw 3.7 deg, 89 % within 3 sigma.  Run
    again from the estimate, the same data give 0.34 deg (docs/validation.md, thirty-first
    session)."""
    m = inp.mission
    opt = resolve_options(_estimator_options(m), m.kind)
    if opt.inertia_recentre == "off" or not isinstance(est, Estimate):
        return None
    lay = choose_layout(m.kind, inp.inertia_kgm2, opt)
    if lay.i_j < 0 or opt.eclipse_resets or opt.inertia_sigma_kgm2 <= 0:
        return None
    j = np.asarray(est.spin_inertia_kgm2, float)
    sj = np.asarray(est.spin_inertia_sigma_kgm2, float)
    ok = np.isfinite(j) & np.isfinite(sj)
    if not ok.any():
        return None
    start = inp.inertia_kgm2.copy()
    new = start.copy()
    new[lay.spin_axis] = float(np.median(j[ok]))
    if not new[lay.spin_axis] > 0:
        return None
    return InertiaRecentre(start_kgm2=start, inertia_kgm2=new, axis=lay.spin_axis,
                           shift_kgm2=float(new[lay.spin_axis] - start[lay.spin_axis]),
                           sigma_kgm2=float(np.median(sj[ok])), prior_sigma_kgm2=float(opt.inertia_sigma_kgm2),
                           rounds=rounds)


def recentred_inputs(inp: PassInputs, est: Estimate, min_sigma: float | None = None) -> PassInputs:
    """``inp`` with its random-constant inertia state re-centred on ``est``'s estimate of it
    (:func:`inertia_recentre_stage`; ``est`` made with ``inp``) when that moved by at least
    ``min_sigma`` prior sigmas (default ``[estimator] inertia_recentre_sigma``, 0.5), else ``inp``
    itself (the decision logged)."""
    rounds = 1 if inp.inertia_recentre is None else inp.inertia_recentre.rounds + 1
    rc = inertia_recentre_stage(inp, est, rounds)
    if rc is None:
        return inp
    least = _estimator_options(inp.mission).inertia_recentre_sigma if min_sigma is None else float(min_sigma)
    axis = "xyz"[rc.axis]
    what = (f"inertia state: I_{axis}{axis} {rc.start_kgm2[rc.axis]:.2f} -> {rc.inertia_kgm2[rc.axis]:.2f} kg m^2 "
            f"(shift {rc.shift_kgm2:+.2f} +- {rc.sigma_kgm2:.2f}, {rc.significance:.1f} prior sigma of "
            f"{rc.prior_sigma_kgm2:g})")
    if rc.significance < least:
        log.info("%s: below %.1f prior sigma, the moment kept", what, least)
        return inp
    log.info("%s: the pass is estimated again with the moment centred there%s", what,
             f" (re-centring {rounds})" if rounds > 1 else "")
    return dataclasses.replace(inp, inertia_recentre=rc)


def estimate_with_inertia_recentred(inp: PassInputs, est: Estimate, reestimate, min_sigma: float | None = None) -> tuple:
    """``(inp, est)`` after re-centring a random-constant inertia state on its own estimate
    (:func:`recentred_inputs`, ``min_sigma`` prior sigmas at least) and estimating the pass again
    (``reestimate(inp, est) -> Estimate``), while the estimate moves it that far, up to
    :data:`RECENTRE_ROUNDS` times.  A re-estimate that does not converge is not kept (the previous
    ``(inp, est)`` is returned).

    ``recon estimate`` does this from ``[estimator] inertia_recentre_sigma`` (0.5) prior sigmas on,
    ``recon run`` from ``inertia_recentre_full_sigma`` (2);
    a smaller shift (from ``inertia_recentre_sigma``, 0.5) is made part of the re-estimate that
    follows the calibration refinement instead, which costs nothing extra: a whole re-estimate
    costs the one-day orsted run 2.6 s (docs/validation.md, thirty-first session)."""
    for _ in range(RECENTRE_ROUNDS):
        inp2 = recentred_inputs(inp, est, min_sigma)
        if inp2 is inp:
            break
        est2 = reestimate(inp2, est)
        if est2.converged_ns is None:
            log.warning("inertia state: the re-estimate with the re-centred moment did not converge; kept the "
                        "previous estimate")
            break
        inp, est = inp2, est2
    return inp, est


# the best-determined sample for a restart lies at least this long before the pass end, so that the
# forward run from it has data to settle on
BEST_STATE_TAIL_S = 600.0
# ... and at least this long after the first estimate's filter start: a pointer's bank start collapses
# its covariance on its first updates however far off it is (orsted seed 1 librating 6 deg: 27 deg off
# at a 0.5 deg yaw sigma 1 s after the start)
BEST_STATE_HEAD_S = 600.0


def best_determined_index(t_ns: np.ndarray, sigma_deg: np.ndarray, used: np.ndarray, start_index: int = 0,
                          tail_s: float = BEST_STATE_TAIL_S, head_s: float = BEST_STATE_HEAD_S) -> int | None:
    """Index of the sample whose attitude sigma ``sigma_deg (N,3)`` (deg, about the body axes) has
    the smallest norm among the ``used (N,)`` samples at least ``head_s`` after the filter's start
    sample ``start_index`` and ``tail_s`` before the last of ``t_ns (N,)`` (UTC ns); None if there
    is none.

    For a restart, the forward filter's sigma first (:func:`restart_from_best_state`), not only the
    smoothed one: the smoother's is smallest right where a poor start
    left the attitude wrong (orsted seed 4 librating 6 deg: 0.33 deg at t0+157 s, 4.7 deg off),
    while the forward filter's is smallest once it has settled (t0+6357 s, 0.2 deg off).  Samples
    before ``start_index`` (a run backward in time, started from the smoothed state) are not
    candidates."""
    t = np.asarray(t_ns, np.int64)
    t_s = (t - int(t[0])) * 1e-9
    since = (t - int(t[int(start_index)])) * 1e-9
    nrm = np.sqrt(np.sum(np.asarray(sigma_deg, float) ** 2, axis=1))
    ok = np.asarray(used, bool) & np.isfinite(nrm) & (t_s <= t_s[-1] - tail_s) & (since >= head_s)
    if not ok.any():
        return None
    return int(np.argmin(np.where(ok, nrm, np.inf)))


def _best_state_on(inp: PassInputs) -> bool:
    """Whether ``[estimator] best_state_restart`` is on for this pass's kind."""
    opt = _estimator_options(inp.mission)
    # auto: pointers.  On a spinner a lower residual is no guide: restarts outside the reported
    # disturbances fit freja seed 1 (1800 s at 16 Hz) 7.28 -> 5.38 nT but are 0.052 -> 0.062 deg
    # (docs/validation.md, thirty-first session); a free tumbler is not measured
    return opt.best_state_restart == "on" or (opt.best_state_restart == "auto" and inp.mission.kind == "gravity_gradient")


def restart_from_best_state(inp: PassInputs, scalar: Calibration, first: Estimate, again: Estimate, again_from,
                            what: str) -> Estimate:
    """``again`` (the re-estimate after the calibration refinement, from ``first``'s start state), or
    the pass estimated from one of ``first``'s best-determined samples (``again_from(k) -> Estimate``,
    the same re-estimate started from ``first``'s smoothed state at sample ``k``, forward to the end
    and backward in time to the start) when that fits better.

    Tried only with ``[estimator] best_state_restart`` on (auto: pointers) and when ``again`` fits
    the body field no better than ``best_state_residual_ratio`` (0.95) times the scalar
    calibration's residual RMS: where ``first`` took long to settle (a pointer's yaw), its start
    state is poor and ``again`` repeats that (orsted seed 56: 12.53 nT against the scalar 10.17,
    5.72 deg; from t0+17169 s 7.10 nT, 0.26 deg).  Two starts, among the samples ``first`` used and
    did not report disturbed (a start inside a current re-runs the detection there): where the
    forward filter's sigma is smallest 600 s or more after its start (:func:`best_determined_index`;
    orsted seed 4 librating 6 deg: t0+6357 s, 12.19 -> 7.10 nT, 5.71 -> 0.24 deg), and where the
    smoothed sigma is smallest (the thirty-first session's start: that one lay at t0+157 s, in the
    stretch the bank's start left wrong, and fitted 12.62 nT; on orsted seed 30 librating 6 deg over
    two orbits the filtered one fitted 62.9 nT against 12.05, the smoothed one 0.22 deg against the
    second iteration's 3.48).  Each is kept when it converged, used at least
    :data:`REESTIMATE_MIN_USED` as many samples and fits the common samples ``best_state_gain`` (0.95)
    times better; of two kept, the one with the smaller ratio.  ``what`` names the
    re-estimate in the log."""
    opt = _estimator_options(inp.mission)
    if not _best_state_on(inp) or scalar.residual_rms_after_nT is None:
        return again
    both = first.used & again.used
    r2 = _rms(again.residual_body_nT[both])
    if r2 < opt.best_state_residual_ratio * scalar.residual_rms_after_nT:
        return again
    cand = first.used & ~np.asarray(first.disturbed, bool)
    starts = []
    for k in (best_determined_index(inp.t_ns, first.sigma_filt_deg, cand, first.start_index),
              best_determined_index(inp.t_ns, first.sigma_body_deg, cand, head_s=0.0)):
        if k is not None and k != first.start_index and k not in starts:
            starts.append(k)
    tried = []  # (t0 offset s, r2c, r3c, common samples, converged, the estimate if it passes the test)
    for kb in starts:
        alt = again_from(kb)
        common = again.used & alt.used
        r2c, r3c = _rms(again.residual_body_nT[common]), _rms(alt.residual_body_nT[common])
        ok = (alt.converged_ns is not None and int(alt.used.sum()) >= REESTIMATE_MIN_USED * int(again.used.sum())
              and r3c < opt.best_state_gain * r2c)
        # one that fails is released before the next start's estimate (whole-pass covariances)
        tried.append(((int(inp.t_ns[kb]) - int(inp.t_ns[0])) * 1e-9, r2c, r3c, int(common.sum()),
                      alt.converged_ns is not None, alt if ok else None))
        alt = None
    passed = [x for x in tried if x[5] is not None]
    best = min(passed, key=lambda x: x[2] / x[1]) if passed else None
    for x in tried:
        t_b, r2c, r3c, n_c, conv, alt = x
        if x is best:
            log.info("%s: residual RMS %.2f nT against the scalar calibration's %.2f; estimated again from the first "
                     "estimate's best-determined state (t0+%.0f s, forward and backward in time): %.2f -> %.2f nT on "
                     "%d common samples, kept", what, r2, scalar.residual_rms_after_nT, t_b, r2c, r3c, n_c)
        else:
            log.info("%s: residual RMS %.2f nT against the scalar calibration's %.2f; the estimate from the first "
                     "estimate's best-determined state (t0+%.0f s) fits %.2f against %.2f nT%s: not kept", what, r2,
                     scalar.residual_rms_after_nT, t_b, r3c, r2c,
                     " and did not converge" if not conv else " (the other start fits better)" if alt is not None else "")
    return again if best is None else best[5]


def reference_error_check(inp: PassInputs, scalar: Calibration) -> float | None:
    """The reference-field error amplitude (nT per GCRS axis) whose effect on the attitude is added
    to the reported covariance (``[estimator] reference_consider_nT``, a consider term: the estimate
    itself does not change), or None.  Set from the mission file when given there; otherwise, where
    ``reference_consider_factor`` is on (auto: spinners), ``factor * c`` when the scalar
    calibration's residual RMS ``c`` (``|b| - |B_ref|``, which no attitude error enters, unlike a
    spinner's vector residuals that carry its spin-phase error) exceeds
    ``reference_consider_trigger_nT``: the reference is then worse than the field-error states
    model, and a spinner's axis, fitted to it, is off by more than its filter sigma says."""
    opt = _estimator_options(inp.mission)
    if opt.reference_consider_nT > 0:
        return float(opt.reference_consider_nT)
    c = float(scalar.residual_rms_after_nT)
    if opt.reference_consider_factor <= 0 or not c > opt.reference_consider_trigger_nT:
        return None
    amp = min(opt.reference_consider_factor * c, opt.field_error_sigma_max_nT)
    log.warning("the scalar calibration's residual is %.1f nT RMS (above %g nT): the reference field is worse than "
                "the filter's field-error model; a %.0f nT reference error is considered in the reported uncertainty "
                "([estimator] reference_consider_factor = %g; 0 turns this off)", c, opt.reference_consider_trigger_nT,
                amp, opt.reference_consider_factor)
    return amp


def field_error_check(inp: PassInputs, est: Estimate) -> float | None:
    """The field-error sigma (nT) to re-estimate the pass with when its residuals outside the
    auroral zone are larger than the configured ``[estimator] field_error_sigma_nT`` covers
    (:func:`recon.mekf.adapt_field_error_sigma`; logged), else None.  "Outside": geomagnetic
    latitude 5 deg below the zone's lower edge, so field-aligned currents the detector missed do
    not count as reference-field error."""
    opt = _estimator_options(inp.mission)
    quiet = est.used & ~est.disturbed & (np.abs(geomagnetic_latitude_deg(inp)) < opt.auroral_maglat_deg[0] - 5.0)
    sigma, r = adapt_field_error_sigma(est.residual_body_nT, quiet, opt)
    if sigma is not None:
        log.warning("the residuals outside the auroral zone are %.1f nT RMS per axis over %d samples: the reference "
                    "field is worse than [estimator] field_error_sigma_nT = %g nT covers; re-estimating with %.0f nT "
                    "(field_error_adapt = %g; 0 turns this off)", r, int(quiet.sum()), opt.field_error_sigma_nT, sigma,
                    opt.field_error_adapt)
    return sigma


def _integrity(inp: PassInputs, est: Estimate, field_error_sigma_nT: float | None,
               reference_consider_nT: float | None):
    """:func:`recon.detect.residual_integrity` of ``est`` on the usable samples 5 deg of geomagnetic
    latitude below the auroral zone, against the reference-field error the filter modelled (the
    field-error sigma it ran with, or the reference error considered, whichever is larger)."""
    det = _options(DetectorOptions, inp.mission, "detector")
    opt = _estimator_options(inp.mission)
    calm = inp.usable & (np.abs(geomagnetic_latitude_deg(inp)) < opt.auroral_maglat_deg[0] - 5.0)
    expected = max(field_error_sigma_nT or opt.field_error_sigma_nT, reference_consider_nT or 0.0)
    return residual_integrity(est.residual_body_nT, calm, est.used, expected, det.integrity_ratio)


def recover_lost_estimate(inp: PassInputs, cal: Calibration, est: Estimate, *, detect: bool = True,
                          field_error_sigma_nT: float | None = None,
                          reference_consider_nT: float | None = None) -> Estimate:
    """``est``, or an estimate that explains the calm data when ``est`` does not (the integrity
    test of :func:`integrity_check` fails).  A filter that lost the attitude flags what it cannot
    explain as disturbed and goes on on the dynamics; the flags then keep it lost (freja 1800 s, 15 %
    transverse-moment error, the old alarm variance: 99.3 % flagged, 11.7 deg).  Estimated again
    without detection, the filter follows the data, currents and all; when that fits the calm data
    better, the detection is run again from its smoothed state at the start of the first quiet
    stretch of ``[estimator] restart_quiet_s`` (at the first quiet sample if none is that long;
    that pass: 4749 -> 950 -> 89 nT, and 0.154 deg after the transverse-moment fit that follows).
    The detection re-run is kept if it passes the test, else the estimate without detection if
    that one does; when neither does, the one of the three with the smallest calm residual.
    Covariance terms deferred; ``est``'s covariance buffers are reused (its products stay valid)."""
    det = _options(DetectorOptions, inp.mission, "detector")
    if det.integrity_ratio <= 0 or not detect or not isinstance(est, Estimate):
        return est
    chk = _integrity(inp, est, field_error_sigma_nT, reference_consider_nT)
    if chk.consistent:
        return est
    kw = dict(covariance_terms=False, field_error_sigma_nT=field_error_sigma_nT,
              reference_consider_nT=reference_consider_nT)
    log.warning("integrity: the estimate's residual outside the auroral zone is %.0f nT RMS per axis, %.1f times the "
                "modelled %.0f nT (%.0f %% of those samples not used): estimating the pass again without detection",
                chk.residual_nT, chk.ratio, chk.expected_nT, 100 * chk.unused_fraction)
    est, bufs = est.release_covariances()
    try:
        free = estimate_stage(inp, cal, detect=False, buffers=bufs, **kw)
    except ConvergenceError as e:
        log.warning("integrity: the estimate without detection failed (%s); the first estimate kept",
                    str(e).splitlines()[0])
        return est
    chk_free = _integrity(inp, free, field_error_sigma_nT, reference_consider_nT)
    tried = [(chk, est, "the first estimate"), (chk_free, free, "the estimate without detection")]
    opt = _estimator_options(inp.mission)
    t = inp.t_ns
    mag_lat = geomagnetic_latitude_deg(inp)
    k = quiet_stretch_start(t, inp.b_ref_gcrs_nT, inp.ephemeris.r_gcrs_km, inp.usable, opt, mag_lat,
                            min_s=opt.restart_quiet_s)
    if k is None:  # no stretch that long: the first quiet sample
        k = quiet_stretch_start(t, inp.b_ref_gcrs_nT, inp.ephemeris.r_gcrs_km, inp.usable, opt, mag_lat)
    if chk_free.residual_nT < chk.residual_nT and k is not None:
        free, bufs = free.release_covariances()
        try:
            again = estimate_stage(inp, cal, detect=True, q0=free.q_gcrs_from_body[k],
                                   w0_body_rad_s=free.w_body_rad_s[k], q0_index=k, buffers=bufs, **kw)
            tried.append((_integrity(inp, again, field_error_sigma_nT, reference_consider_nT), again,
                          f"detection again from it at t0+{(int(t[k]) - int(t[0])) * 1e-9:.0f} s"))
        except ConvergenceError as e:
            log.warning("integrity: the detection run from the estimate without detection failed (%s)",
                        str(e).splitlines()[0])
    for c, e, what in tried:
        log.info("integrity: %s: residual outside the auroral zone %.1f nT RMS per axis (%.2f of the modelled), "
                 "%.1f %% of the samples used", what, c.residual_nT, c.ratio, 100 * float(np.mean(e.used)))
    ok = [x for x in tried[1:] if x[0].consistent]
    pick = ok[-1] if ok else min(tried, key=lambda x: x[0].residual_nT)
    log.warning("integrity: %s kept", pick[2])
    return pick[1]


def integrity_check(inp: PassInputs, est: Estimate, field_error_sigma_nT: float | None = None,
                    reference_consider_nT: float | None = None) -> tuple[Estimate, dict | None]:
    """``(estimate, integrity)``: the whole-pass integrity test (:func:`_integrity`,
    ``[detector] integrity_ratio``) of the estimate that is written.  An inconsistent one does not
    explain the calm data, so its attitude is not determined: it is reported as not converged, with
    a divergence event over the pass and a 180 deg sigma on every axis (the covariance pi^2 I rad^2;
    a lost freja pass, 90 deg off, had sigmas of a few degrees: 0 % within 3 sigma).  A consistent
    one is returned unchanged.  ``integrity`` is the test's summary (None when off)."""
    det = _options(DetectorOptions, inp.mission, "detector")
    if det.integrity_ratio <= 0:
        return est, None
    chk = _integrity(inp, est, field_error_sigma_nT, reference_consider_nT)
    if chk.consistent:
        return est, chk.to_dict()
    msg = (f"integrity: the smoothed residual outside the auroral zone is {chk.residual_nT:.0f} nT RMS per axis "
           f"over {chk.samples} samples ({100 * chk.unused_fraction:.0f} % of them not used), {chk.ratio:.1f} times "
           f"the {chk.expected_nT:.0f} nT reference-field error the filter models ([detector] integrity_ratio = "
           f"{det.integrity_ratio:g}): the attitude does not explain the data and is reported as not determined "
           "(not converged, 180 deg sigma)")
    log.warning(msg)
    t = inp.t_ns
    ev = Event("divergence", int(t[0]), int(t[-1]), f"integrity: residual outside the auroral zone {chk.ratio:.1f} x "
               "the modelled reference error; attitude not determined (180 deg sigma)")
    n = t.size
    return dataclasses.replace(est, sigma_body_deg=np.full((n, 3), 180.0), attitude_cov_rad2=np.broadcast_to(
        np.eye(3) * math.pi ** 2, (n, 3, 3)).copy(), converged_ns=None, events=est.events + (ev,),
        log=est.log + ("WARNING: " + msg,)), chk.to_dict()


def block_plan(inp: PassInputs, opt: EstimatorOptions, use: np.ndarray) -> _blocks.BlockPlan | None:
    """The block means the filter runs on (:mod:`recon.blocks`) when ``[estimator] block_max_s > 0``
    (a quick-look option, off by default: see docs/validation.md), None when every sample is a step.
    The block length comes from calibration-independent data (the raw readings' turn rate, the
    reference field's magnitude), so a re-estimate after the calibration refinement gets the same
    plan; samples that repeat a time tag are in no block."""
    if opt.block_max_s <= 0 or inp.mission.kind == "spinner":
        return None
    t = inp.t_ns
    dup = (np.asarray(inp.quality, np.uint32) & np.uint32(int(Flag.DUPLICATE))) != 0
    own = use & ~dup
    k = _blocks.block_length(t, inp.telemetry.mag_raw, own, opt.block_max_s, opt.block_tol_nT,
                             b_mag_nT=np.linalg.norm(inp.b_ref_gcrs_nT, axis=1))
    if k < 2:
        return None
    return _blocks.plan_blocks(t, own, k)


def _estimate_on_blocks(inp: PassInputs, plan, z, use, est_opt, det_opt, prior, noise, *, bias_modes, q0, w0_body_rad_s,
                        exclude, covariance_terms, q0_index, buffers, reference_modes=None) -> Estimate:
    """:func:`recon.mekf.estimate` on the block means of ``plan``, expanded to every sample
    (``bias_modes`` / ``reference_modes``: callables returning the per-sample calibration error
    modes / reference-field error modes, or None)."""
    m = inp.mission
    tm = inp.telemetry
    B = _blocks
    zz = np.where(use[:, None], z, 0.0)
    dip = None if tm.dipole_Am2 is None else B.block_mean(tm.dipole_Am2, plan)
    ecl = None if inp.eclipse is None else B.block_mean(inp.eclipse.astype(float), plan) >= 0.5
    k0 = 0
    if q0 is not None and q0_index:
        bi = plan.block[q0_index:]
        bi = bi[bi >= 0]
        k0 = int(bi[0]) if bi.size else plan.size - 1
        # the given state belongs to sample q0_index: carry it to its block's time on the given rate
        if w0_body_rad_s is not None:
            dt = (plan.t_ns[k0] - inp.t_ns[q0_index]) * 1e-9
            q0 = quat_multiply(np.asarray(q0, float), _rotvec_to_quat(np.asarray(w0_body_rad_s, float) * dt))
    msg = (f"the filter runs on means of {plan.k} samples ({plan.size} steps for {int((plan.block >= 0).sum())} "
           "samples; [estimator] block_max_s, recon.blocks)")
    log.info(msg)
    est = estimate(plan.t_ns, B.block_mean(zz, plan), B.block_mean(inp.b_ref_gcrs_nT, plan),
                   B.block_mean(inp.ephemeris.r_gcrs_km, plan), ecl, np.ones(plan.size, bool), inp.inertia_kgm2, m.kind, noise,
                   options=est_opt, detector=det_opt, dipole_Am2=dip, q0=q0, w0_body_rad_s=w0_body_rad_s, prior=prior,
                   field_bias_modes_body_nT=lambda: _block_modes(bias_modes(), plan),
                   reference_modes_gcrs_nT=None if reference_modes is None else lambda: _block_modes(reference_modes(), plan),
                   mag_lat_deg=B.block_mean(geomagnetic_latitude_deg(inp), plan),
                   sheet_axis_gcrs=_sheet_axis(inp, det_opt, m.kind, plan=plan),
                   exclude=None if exclude is None else B.block_any(exclude, plan),
                   covariance_terms=covariance_terms, q0_index=k0, buffers=buffers,
                   averaged=(plan.count, plan.rate_hz), transition_before_ns=inp.eclipse_before_ns)
    return expand_blocks(est, plan, inp.t_ns, z, inp.b_ref_gcrs_nT, use, note=msg)


def _block_modes(modes, plan):
    """(K, N, 3) per-sample patterns -> (K, blocks, 3) block means over each block's samples (all
    usable: the plan leaves the others out); None stays None."""
    return None if modes is None else _blocks.block_mean(modes.transpose(1, 0, 2), plan).transpose(1, 0, 2)


def expand_blocks(est: Estimate, plan, t_ns: np.ndarray, z: np.ndarray, b_ref_gcrs_nT: np.ndarray,
                  use: np.ndarray, note: str | None = None) -> Estimate:
    """An :class:`Estimate` on block means at every sample: attitude spherical-linear between block
    times, rates / covariances / field error / dipole / inertia linearly, flags and innovations of
    a block on its samples (samples in no block: not used, not disturbed, no innovation), residuals
    recomputed per sample with the interpolated attitude; ``note`` goes first in the log."""
    B = _blocks
    tb = plan.t_ns
    t = np.asarray(t_ns, np.int64)
    member = plan.block >= 0
    q = B.interp_attitude(tb, est.q_gcrs_from_body, est.w_body_rad_s, t)
    kw: dict[str, Any] = dict(t_ns=t, q_gcrs_from_body=q, w_body_rad_s=B.interp_linear(tb, est.w_body_rad_s, t))
    if est.attitude_cov_rad2 is not None:
        cov = B.interp_linear(tb, est.attitude_cov_rad2, t)
        kw["attitude_cov_rad2"] = cov
        kw["sigma_body_deg"] = np.degrees(np.sqrt(np.maximum(np.stack([cov[:, i, i] for i in range(3)], 1), 0.0)))
    else:
        kw["sigma_body_deg"] = B.interp_linear(tb, est.sigma_body_deg, t)
    for name in ("spin_inertia_kgm2", "spin_inertia_sigma_kgm2", "field_error_gcrs_nT", "dipole_body_Am2",
                 "w_filt", "sigma_filt_deg"):
        v = getattr(est, name)
        kw[name] = None if v is None else B.interp_linear(tb, v, t)
    kw["q_filt"] = B.interp_attitude(tb, est.q_filt, est.w_filt, t)
    res = np.asarray(z, float) - quat_rotate(quat_conj(q), b_ref_gcrs_nT)
    res[~member | ~np.all(np.isfinite(z), axis=1)] = np.nan
    kw["residual_body_nT"] = res
    kw["disturbed"] = B.members_value(est.disturbed, plan, False).astype(bool)
    kw["released"] = None if est.released is None else B.members_value(est.released, plan, False).astype(bool)
    kw["quiet_flagged"] = (None if est.quiet_flagged is None
                           else B.members_value(est.quiet_flagged, plan, False).astype(bool))
    kw["reported"] = None if est.reported is None else B.members_value(est.reported, plan, False).astype(bool)
    kw["used"] = B.members_value(est.used, plan, False).astype(bool) & use
    kw["innov_nT"] = B.members_value(est.innov_nT, plan)
    kw["nu"] = B.members_value(est.nu, plan)
    last = np.clip(np.searchsorted(tb, t, side="right") - 1, 0, tb.size - 1)  # the latest step at or before
    kw["cusum"] = np.asarray(est.cusum)[last]
    kw["start_index"] = int(plan.first[est.start_index])
    kw["alternatives_q"], kw["alternatives_weight"], kw["alternatives_label"] = None, (), ()  # on blocks: not carried
    if est.finish is not None:
        fin = est.finish
        kw["finish"] = lambda: expand_blocks(fin(), plan, t, z, b_ref_gcrs_nT, use, note)
    if note is not None:
        kw["log"] = (note,) + tuple(est.log)
    return dataclasses.replace(est, **kw)


@dataclass(frozen=True)
class GyroPathOptions:
    """``[gyro]`` section: when ``recon run`` uses the gyro-aided estimator (telemetry with
    ``gyro_*`` and ``sun_*`` columns) instead of the magnetometer-only MEKF, and which one.
    The remaining keys go to :class:`recon.gyro.estimate.SpacecraftOptions`."""

    use: str = "auto"        # "auto": when gyro and Sun-sensor columns exist | "never"
    method: str = "akf"      # "akf" (adaptive KF with bias) | "csmo" (sliding-mode observer)

    def __post_init__(self) -> None:
        if self.use not in ("auto", "never"):
            raise ValueError(f"use = {self.use!r}; allowed: auto, never")
        if self.method not in ("akf", "csmo"):
            raise ValueError(f"method = {self.method!r}; allowed: akf, csmo")


def _gyro_options(mission: Mission):
    from .gyro.estimate import SpacecraftOptions

    sec = dict(mission.section("gyro"))
    path = {k: sec.pop(k) for k in ("use", "method") if k in sec}
    return options_from_mapping(GyroPathOptions, path, "gyro"), options_from_mapping(SpacecraftOptions, sec, "gyro")


def wants_gyro_path(inp: PassInputs) -> bool:
    """True when the telemetry carries body rates and a Sun sensor and ``[gyro] use`` allows it."""
    tm = inp.telemetry
    path, _ = _gyro_options(inp.mission)
    return path.use == "auto" and tm.gyro_rad_s is not None and tm.sun_body is not None and bool(
        np.any(np.all(np.isfinite(tm.sun_body), axis=1)))


@dataclass(frozen=True)
class GyroEstimate:
    """The gyro-aided estimate in the fields :func:`write_products` reads (like ``mekf.Estimate``)."""

    q_gcrs_from_body: np.ndarray
    w_body_rad_s: np.ndarray
    sigma_body_deg: np.ndarray
    spin_inertia_kgm2: np.ndarray
    residual_body_nT: np.ndarray
    disturbed: np.ndarray
    used: np.ndarray
    bias_rad_s: np.ndarray
    events: tuple = ()
    log: tuple = ()
    converged_ns: int | None = None


def gyro_estimate_stage(inp: PassInputs, cal: Calibration) -> GyroEstimate:
    """Gyro + magnetometer + Sun sensor (seeds: Fourati 2010 CSMO / adaptive KF with bias):
    the two vectors against IGRF and the Sun ephemeris, the gyro propagating through eclipse."""
    from .gyro.estimate import estimate_spacecraft

    path, sc = _gyro_options(inp.mission)
    tm = inp.telemetry
    z = body_field(inp, cal)
    use = inp.usable & np.all(np.isfinite(z), axis=1)
    bref = np.where(use[:, None], inp.b_ref_gcrs_nT, np.nan)
    sun_ref = inp.sun_gcrs_km / np.linalg.norm(inp.sun_gcrs_km, axis=1, keepdims=True)
    rows = _own_time_rows(inp)
    sel = slice(None) if rows is None else rows.sel
    z_use = np.where(use[:, None], z, np.nan)[sel]

    def run(b_ref_gcrs_nT):
        return estimate_spacecraft(tm.t_ns[sel], tm.gyro_rad_s[sel], z_use, b_ref_gcrs_nT[sel], tm.sun_body[sel],
                                   sun_ref[sel], method=path.method, options=sc)

    q, sig, bias = run(bref)
    msgs = [f"gyro-aided estimator '{path.method}' (gyro + magnetometer + Sun sensor); "
            f"mean gyro bias {np.degrees(np.nanmean(bias, axis=0)).round(4).tolist()} deg/s",
            "field-disturbance detection is not applied on the gyro-aided path (the gyro carries the attitude)"]
    shift = time_shift_modes_gcrs(inp, cal)
    if shift is not None:
        # an element set's along-track error the scalar fit measured: a slow reference error the
        # estimator's fixed magnetometer sigma does not carry (cubesat 1 h, 10 km off along track,
        # the shift -1.22 +- 0.72 s left out: 87.5 % within 3 sigma without this term); consider
        # runs by central differences, added per axis
        qp, qn = (run(bref + sgn * shift[0])[0] for sgn in (1.0, -1.0))
        d = np.degrees(0.5 * quat_to_rotvec(quat_multiply(quat_conj(qn), qp)))
        sig = np.sqrt(sig ** 2 + d ** 2)
        msgs.append(f"the reference's time shift along the orbit ({_rms(np.linalg.norm(shift[0][use], axis=1)):.1f} "
                    f"nT RMS, 1-sigma) moves the attitude by {_rms(np.linalg.norm(d, axis=1)):.3f} deg RMS: "
                    "added to the reported sigma")
    if rows is not None:  # a repeated time tag gets the attitude of its first sample
        q, sig, bias = q[rows.back], sig[rows.back], bias[rows.back]
    res = z - quat_rotate(quat_conj(q), inp.b_ref_gcrs_nT)
    n = tm.t_ns.size
    msgs = tuple(msgs)
    for m in msgs:
        log.info(m)
    return GyroEstimate(q_gcrs_from_body=q, w_body_rad_s=tm.gyro_rad_s - bias, sigma_body_deg=sig,
                        spin_inertia_kgm2=np.full(n, inp.mission.inertia.max()), residual_body_nT=res,
                        disturbed=np.zeros(n, bool), used=use, bias_rad_s=bias, log=msgs,
                        converged_ns=int(tm.t_ns[0]))


def refine_stage(inp: PassInputs, est: Estimate, scalar: Calibration) -> Calibration | None:
    """Attitude-dependent calibration: the modelled field rotated into the body frame by the
    smoothed attitude, fitted to the raw readings over the undisturbed samples. Completes the
    terms the magnitude cannot see (e.g. the offset along a spinner's spin axis). None (logged)
    when the estimate used too few samples to serve as a reference."""
    opt = _options(CalibrationOptions, inp.mission, "calibration")
    b_ref_body = quat_rotate(quat_conj(est.q_gcrs_from_body), inp.b_ref_gcrs_nT)
    use = inp.usable & est.used & ~est.disturbed & np.all(np.isfinite(b_ref_body), axis=1)
    if use.sum() < opt.min_samples:
        log.warning("calibration refinement skipped: the estimate used only %d undisturbed samples (need >= %d)",
                    int(use.sum()), opt.min_samples)
        return None
    w = np.where(use, 1.0, 0.0)
    prior = dataclasses.replace(
        inp.mission.magnetometer,
        sensor_to_body_quat_xyzw=tuple(float(x) for x in sensor_to_body(inp, scalar)),
        gain_nT_per_unit=tuple(tuple(float(x) for x in r) for r in scalar.gain),
        offset_units=tuple(float(x) for x in scalar.offset),
    )
    cal = calibrate_vector(inp.telemetry.mag_raw, b_ref_body, weights=w, prior=prior, options=opt, t_ns=inp.t_ns)
    for msg in cal.warnings:
        log.warning("calibration (attitude-dependent): %s", msg)
    log.info("attitude-dependent calibration: vector residual RMS %.2f nT -> %.2f nT over %d samples",
             cal.residual_rms_before_nT, cal.residual_rms_after_nT, cal.n_used)
    if inp.mission.kind == "spinner":
        cal = with_spin_axis_offset(inp, est, scalar, cal, opt)
    return cal


def with_spin_axis_offset(inp: PassInputs, est: Estimate, scalar: Calibration, vec: Calibration,
                          opt: CalibrationOptions) -> Calibration:
    """``vec`` with its offset along a spinner's spin axis replaced by the one
    :func:`recon.calibrate.spin_axis_offset_fit` finds (the spin-axis component against the
    reference, with the estimate's axis and a free constant tilt) when that one has the smaller
    sigma.  The whole-attitude fit takes the estimate's tilt as given, and the estimate tilted its
    axis to absorb part of the scalar fit's spin-axis offset error: freja 1800 s from
    2024-12-21T06Z seed 12, offset 186 nT off (1.2 sigma of the magnitude fit), the vector fit
    found the same offset, this fit 3 nT from the truth (docs/validation.md, twenty-seventh
    session).  All usable samples, Huber-weighted (a current's spin-axis part is an outlier on the
    pass' scale).  Only where the sensor axis is the body spin axis (the offset change is then on
    one raw axis)."""
    s_ax = int(np.argmax(inp.mission.inertia))
    e_s = np.eye(3)[s_ax]
    q_sb = sensor_to_body(inp, scalar)
    b_spin = body_field(inp, scalar)[:, s_ax]
    axis = quat_rotate(est.q_gcrs_from_body, np.broadcast_to(e_s, inp.b_ref_gcrs_nT.shape))
    eo = _estimator_options(inp.mission)
    fit = spin_axis_offset_fit(inp.t_ns, b_spin, axis, inp.b_ref_gcrs_nT, inp.usable.astype(float),
                               eo.field_error_sigma_nT, eo.field_error_tau_s)
    if fit is None or not np.isfinite(fit.sigma_nT):
        return vec
    # b_body = R G (raw - o): removing an error d along the body spin axis is o -> o + G^-1 R^T e_s d
    d_raw = np.linalg.solve(scalar.gain, quat_rotate(quat_conj(q_sb), e_s))
    i = int(np.argmax(np.abs(d_raw)))
    if abs(d_raw[i]) < 0.99 * np.linalg.norm(d_raw):
        return vec
    off_i = float(scalar.offset[i] + d_raw[i] * fit.error_nT)
    sig_i = float(abs(d_raw[i]) * fit.sigma_nT)
    log.info("spin-axis offset fit: calibrated spin-axis field %+.1f +- %.1f nT off (tilt %.3f/%.3f deg, residual "
             "%.1f nT over %d samples): offset_%s %.2f +- %.2f units (attitude-dependent fit %.2f +- %.2f)",
             fit.error_nT, fit.sigma_nT, *np.degrees(fit.tilt_rad), fit.rms_nT, fit.n_used, "xyz"[i], off_i, sig_i,
             vec.offset[i], vec.offset_sigma[i])
    if not sig_i < vec.offset_sigma[i]:
        return vec
    off, sig = np.array(vec.offset, float), np.array(vec.offset_sigma, float)
    off[i], sig[i] = off_i, sig_i
    return dataclasses.replace(vec, offset=off, offset_sigma=sig)


def merge_refinement(scalar: Calibration, vec: Calibration) -> Calibration:
    """Complete the scalar calibration with what the attitude-dependent fit determines better.

    Per axis, the offset with the smaller 1-sigma is kept (typically the spin-axis offset of a
    spinner, which the field magnitude cannot see) if it moves by more than half the scalar sigma. The gain stays the scalar one: the
    attitude-dependent fit's gain includes the sensor rotation, which the attitude estimated from
    the same magnetometer absorbs, and its residual fit also absorbs the slowly varying reference
    error. Returns ``scalar`` itself when nothing is taken from ``vec``.
    """
    # an axis is taken when the attitude-dependent fit determines it better AND moves it by a
    # meaningful amount (> half the scalar sigma); a negligible change is not worth a second estimation
    # compared with the scalar sigmas under the same residual-based error model as the vector fit's
    # (the scalar fit's reported sigmas also assume a floor of slow reference error)
    s_sig = np.asarray(scalar.extra.get("offset_sigma_residual_model_units", scalar.offset_sigma), float)
    take = (np.isfinite(vec.offset_sigma) & (vec.offset_sigma < s_sig)
            & (np.abs(vec.offset - scalar.offset) > 0.5 * s_sig))
    if not take.any():
        return scalar
    off = np.where(take, vec.offset, scalar.offset)
    sig = np.where(take, vec.offset_sigma, scalar.offset_sigma)
    axes = ", ".join("xyz"[i] for i in np.flatnonzero(take))
    extra = dict(scalar.extra)
    extra["refinement"] = {"offset_axes_from_attitude_dependent_fit": [bool(x) for x in take],
                           "attitude_dependent_offset_units": vec.offset.tolist(),
                           "attitude_dependent_offset_sigma_units": vec.offset_sigma.tolist(),
                           "attitude_dependent_residual_rms_nT": vec.residual_rms_after_nT}
    return dataclasses.replace(
        scalar, offset=off, offset_sigma=sig, kind="scalar+attitude-dependent offsets",
        warnings=scalar.warnings + (f"offset {axes} taken from the attitude-dependent fit (smaller sigma)",),
        extra=extra)


def _stages(recipe) -> tuple[str, ...]:
    from .recipe import DEFAULT_STAGES

    return tuple(recipe.stages) if recipe is not None else DEFAULT_STAGES


# a re-estimate (refined calibration, second iteration) is kept only if it uses at least this
# fraction of the first estimate's samples: its residual test compares the samples both used, and
# one that tripped on most of the pass fits those few well (freja 600 s seed 22: 96 % flagged;
# 0.9 until the twenty-fourth session, when the same seed's re-estimate used 89 % of the samples
# and fitted them to 17 nT against the first's 79 nT: 5.76 -> 0.18 deg with 0.75)
REESTIMATE_MIN_USED = 0.75


def run_pass(telemetry_path: str | Path, tle_path: str | Path, mission_path: str | Path, out_dir: str | Path, *,
             eop_path: str | Path | None = None, recipe=None, progress: ProgressFn | None = None,
             aem: bool = False, report: bool = False) -> PassResult:
    """Run the whole pipeline on one pass and write its products into ``out_dir``.

    Products are written atomically (temporary file + rename); a failure leaves no partial
    product. ``aem``/``report`` add those outputs on top of what the recipe asks for. Returns a
    :class:`PassResult` with the paths and a summary.
    """
    t_start = time.perf_counter()
    steps = 5

    def tick(k: int, label: str) -> None:
        if progress is not None:
            progress(k, steps, label)

    tick(0, "ingest, orbit, field")
    inp = prepare(telemetry_path, tle_path, mission_path, eop_path=eop_path, recipe=recipe)
    stages = _stages(inp.recipe)
    tick(1, "calibration")
    scalar = calibrate_stage(inp)
    inp = with_external_field(inp, scalar)
    tick(2, "estimation")
    ref_c = None  # a reference error to consider (reference_error_check; magnetometer-only path)
    cal = scalar
    sigma_e = None  # a field-error sigma the residuals called for (field_error_check)
    first_conv = None  # (converged_ns, log line) of the first estimate when a re-estimate is kept
    if wants_gyro_path(inp):
        est = gyro_estimate_stage(inp, scalar)
        stages = tuple(s for s in stages if s != "refine_calibration")
    else:
        # covariance terms once, on the estimate that is kept (a refinement may re-estimate)
        ref_c = reference_error_check(inp, scalar)
        detect = "detect" in stages

        def first_estimate(inp_: PassInputs, prev: Estimate | None = None) -> Estimate:
            # estimate (in the buffers of the estimate it replaces), then restart after a divergence
            bufs = None
            if prev is not None:
                _, bufs = prev.release_covariances()
            e = estimate_stage(inp_, scalar, detect=detect, covariance_terms=False, buffers=bufs,
                               field_error_sigma_nT=sigma_e, reference_consider_nT=ref_c)
            return restart_after_divergence(inp_, scalar, e, detect=detect, field_error_sigma_nT=sigma_e,
                                            reference_consider_nT=ref_c)

        est = estimate_stage(inp, scalar, detect=detect, covariance_terms=False, reference_consider_nT=ref_c)
        sigma_e = field_error_check(inp, est)
        est = (first_estimate(inp, est) if sigma_e is not None  # again with the sigma the residuals call for
               else restart_after_divergence(inp, scalar, est, detect=detect, reference_consider_nT=ref_c))
        est = recover_lost_estimate(inp, scalar, est, detect=detect, field_error_sigma_nT=sigma_e,
                                    reference_consider_nT=ref_c)
        # the pass estimated again with fitted transverse moments, or with a pointer's inertia state
        # re-centred where the estimate moved it far
        inp, est = estimate_with_transverse_inertia(inp, est, scalar, first_estimate)
        inp, est = estimate_with_inertia_recentred(inp, est, first_estimate,
                                                   _estimator_options(inp.mission).inertia_recentre_full_sigma)
    iterate = isinstance(est, Estimate) and _estimator_options(inp.mission).second_iteration == "on"
    merged = scalar
    if "refine_calibration" in stages:
        tick(3, "calibration refinement")
        if est.converged_ns is None:
            log.warning("calibration refinement skipped: the first estimation did not converge, so its "
                        "attitude cannot serve as a reference")
        else:
            vec = refine_stage(inp, est, scalar)
            merged = scalar if vec is None else merge_refinement(scalar, vec)
            if merged is scalar:
                log.info("calibration refinement: no offset is better determined by the attitude-dependent fit "
                         "than by the scalar one; keeping the scalar calibration")
    if (merged is not scalar or iterate) and est.converged_ns is not None:
        # re-estimate with the refined calibration (or, with [estimator] second_iteration, the same
        # one), starting from the converged state (the disturbance flags of the first estimate are
        # kept: a calibration change of a fraction of a sigma does not move field-aligned currents;
        # one the test would see, well above its H0 sigma, re-runs the detection), and with a
        # pointer's inertia state re-centred on what the estimate found (a smaller shift than
        # estimate_with_inertia_recentred's)
        inp_rc = recentred_inputs(inp, est)
        what = "refined calibration" if merged is not scalar else "second iteration (same calibration)"
        k0 = est.start_index  # where the first estimate started (a quiet start inside the pass)
        change = 0.0 if merged is scalar else \
            _rms(np.linalg.norm(body_field(inp, merged) - body_field(inp, scalar), axis=1)[inp.usable])
        redetect = change > _options(CalibrationOptions, inp.mission, "calibration").redetect_change_nT
        if redetect:
            log.info("the refined calibration moves the body field by %.1f nT RMS: re-estimating with its own "
                     "detection", change)
        # the re-estimate overwrites the first one's covariance buffers (its products stay)
        est, bufs = est.release_covariances()

        def again_from(k: int, buffers=None) -> Estimate:
            # from the first estimate's smoothed state at sample k, with its flags
            return estimate_stage(inp_rc, merged, detect="detect" in stages, q0=est.q_gcrs_from_body[k],
                                  w0_body_rad_s=est.w_body_rad_s[k],
                                  exclude=None if redetect else reestimate_exclude(est),
                                  release=None if redetect else est.released,
                                  quiet_flagged=None if redetect else est.quiet_flagged,
                                  reported=None if redetect else est.reported,
                                  covariance_terms=False, q0_index=k, buffers=buffers,
                                  field_error_sigma_nT=sigma_e, reference_consider_nT=ref_c,
                                  alternatives=est.alternatives())

        est2 = restart_from_best_state(inp, scalar, est, again_from(k0, bufs), again_from, what)
        both = est.used & est2.used
        r1, r2 = _rms(est.residual_body_nT[both]), _rms(est2.residual_body_nT[both])
        ratio = _options(CalibrationOptions, inp.mission, "calibration").refine_reject_ratio
        n1, n2 = int(est.used.sum()), int(est2.used.sum())
        if est2.converged_ns is not None and r2 <= ratio * r1 and n2 >= REESTIMATE_MIN_USED * n1:
            log.info(f"{what} adopted: residual RMS %.2f -> %.2f nT on %d common samples%s",
                     r1, r2, int(both.sum()),
                     "" if r2 <= r1 else f" (higher, but within [calibration] refine_reject_ratio = {ratio:g}: "
                     "the residual does not rank the two runs' attitudes this finely)")
            # the re-estimate restarts from the first one's converged state with a wide
            # covariance; when the attitude converged is the first estimate's answer
            conv = min(est.converged_ns, est2.converged_ns)
            note = (f"convergence reported from the first estimate: {(conv - int(inp.t_ns[0])) * 1e-9:.0f} s "
                    f"after the pass start (the re-estimate{' with the refined calibration' if merged is not scalar else ''} "
                    "starts from its converged state)")
            log.info(note)
            est, cal, first_conv, inp = est2, merged, (conv, note), inp_rc
        else:
            why = (" (the re-estimate did not converge)" if est2.converged_ns is None
                   else f" (the re-estimate used {n2} samples, the first {n1})" if n2 < REESTIMATE_MIN_USED * n1 else "")
            log.warning(f"{what} rejected: residual RMS %.2f nT (re-estimate) vs %.2f nT (first estimate) "
                        "on %d common samples%s; keeping the first estimate%s", r2, r1, int(both.sum()), why,
                        (" and the scalar calibration" if merged is not scalar else "")
                        + (" and the mission's inertia" if inp_rc is not inp else ""))
    if isinstance(est, Estimate):  # the gyro path's GyroEstimate has no deferred terms
        est = est.with_covariance_terms()
    if first_conv is not None:  # (after the deferred terms: they rebuild the estimate)
        est = dataclasses.replace(est, converged_ns=first_conv[0], log=est.log + (first_conv[1],))
    integrity = None
    if isinstance(est, Estimate):
        est, integrity = integrity_check(inp, est, sigma_e, ref_c)
    tick(4, "products")
    result = write_products(inp, scalar, cal, est, out_dir, elapsed_s=time.perf_counter() - t_start,
                            aem=aem, report=report, integrity=integrity)
    tick(5, "done")
    return result


def write_products(inp: PassInputs, scalar: Calibration, cal: Calibration, est: Estimate, out_dir: str | Path,
                   *, elapsed_s: float | None = None, aem: bool = False, report: bool = False,
                   integrity: dict | None = None) -> PassResult:
    """attitude.parquet, calibration.json, events.parquet (+ AEM and report if the recipe asks);
    ``integrity`` (:func:`integrity_check`) goes into the summary."""
    from . import products as P

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = inp.t_ns
    m = inp.mission
    recipe = inp.recipe
    outputs = recipe.outputs if recipe is not None else None
    hashes = {role: P.file_sha256(p) for role, p in inp.paths.items()}
    tle_lines = [ln for s in inp.elements for ln in (s.line1, s.line2)]
    used_sets = sorted(set(int(i) for i in np.unique(inp.ephemeris.set_index) if i >= 0))
    cal_dict = cal.to_dict()
    cal_dict.pop("covariance", None)
    # residual detail beyond the contract's res_* columns: measured and modelled body field, as
    # extra attitude columns ("columns", the default), a residuals.parquet table ("table") or not at all
    residuals_mode = outputs.residuals if outputs is not None else "columns"
    z = body_field(inp, cal)
    b_model = quat_rotate(quat_conj(est.q_gcrs_from_body), inp.b_ref_gcrs_nT)
    detail = {f"b_{kind}_body_{a}_nT": v[:, i] for kind, v in (("meas", z), ("model", b_model))
              for i, a in enumerate("xyz")}
    extra_cols = {"quality": inp.quality.astype(np.uint32), "used": est.used}
    if residuals_mode == "columns":
        extra_cols.update(detail)
    cusum = getattr(est, "cusum", None)
    if cusum is not None:
        extra_cols["cusum"] = np.nanmax(np.asarray(cusum, float), axis=1)  # CUSUM statistic g, max over axes
    table = P.attitude_table(t, est.q_gcrs_from_body, est.w_body_rad_s, est.sigma_body_deg, est.disturbed,
                             inp.eclipse, est.residual_body_nT, est.spin_inertia_kgm2, extra=extra_cols)
    rms = _rms(est.residual_body_nT[est.used & np.all(np.isfinite(est.residual_body_nT), axis=1)])
    summary = {
        "satellite": m.name,
        "norad_id": m.norad_id,
        "samples": int(t.size),
        "first_sample": _iso(t[0]),
        "last_sample": _iso(t[-1]),
        "fraction_used": float(est.used.mean()),
        "fraction_disturbed": float(est.disturbed.mean()),
        "residual_rms_nT": rms,
        "converged": est.converged_ns is not None,
        "converged_after_s": None if est.converged_ns is None else (est.converged_ns - int(t[0])) * 1e-9,
        "integrity": integrity,
        "sigma_median_deg": np.nanmedian(est.sigma_body_deg, axis=0).tolist(),
        "calibration_residual_rms_nT": cal.residual_rms_after_nT,
        "scalar_calibration_residual_rms_nT": scalar.residual_rms_after_nT,
        "eclipse_fraction": float(inp.eclipse.mean()),
        "inertia_kgm2": inp.inertia_kgm2.tolist(),
        "transverse_inertia_fit": None if inp.inertia_fit is None else inp.inertia_fit.to_dict(),
        "inertia_recentre": None if inp.inertia_recentre is None else inp.inertia_recentre.to_dict(),
        "elapsed_s": elapsed_s,
        "estimator_log": list(est.log),
        "ingest_log": list(inp.log),
    }
    try:
        from .orbit import orbit_number

        s = inp.elements[int(inp.ephemeris.set_index[0])] if inp.ephemeris.set_index[0] >= 0 else inp.elements[0]
        summary["orbit"] = int(orbit_number(s, t[:1])[0])
    except InputError as e:  # an element set far from the pass: the orbit number is unknown
        summary["orbit"] = None
        log.warning("orbit number unknown: %s", e)
    meta = P.provenance(
        inputs=None, input_hashes=hashes,
        recipe=recipe.to_dict() if recipe is not None else None,
        recipe_hash=recipe.hash if recipe is not None else None,
        configuration=m.to_toml_dict(),
        tle=[ln for i in used_sets for ln in (inp.elements[i].line1, inp.elements[i].line2)] or tle_lines,
        field_model=field_model_id(),
        eop_source=None if inp.eop is None else inp.eop.source,
        calibration=cal_dict,
        summary={k: v for k, v in summary.items() if k not in ("estimator_log", "ingest_log")},
    )
    meta["inputs"] = dict(inp.paths)
    with staged_dir(out) as stage:
        P.write_attitude(stage / "attitude.parquet", table, meta)
        cal_out = calibration_document(inp, cal, hashes)
        if cal is not scalar:
            cal_out["scalar_calibration"] = {k: v for k, v in scalar.to_dict().items() if k != "covariance"}
        write_json_atomic(stage / "calibration.json", cal_out)
        P.write_events(stage / "events.parquet", P.events_table(_events(inp, est, cal)), meta)
        if aem or (outputs is not None and outputs.aem):
            from .io.aem import aem_from_attitude, international_designator

            aem_from_attitude(stage / "attitude.parquet", stage / "attitude.aem", object_name=m.name,
                              object_id=international_designator("\n".join(tle_lines)) or "UNKNOWN",
                              ref_frame=outputs.aem_frame if outputs is not None else "ICRF", split_gap_s=60.0)
        if residuals_mode == "table":
            import pyarrow as pa

            cols = {"time": pa.array(t, pa.int64()).cast(P.TIME_TYPE)}
            cols.update({f"res_{a}_nT": pa.array(est.residual_body_nT[:, i]) for i, a in enumerate("xyz")})
            cols.update({k: pa.array(v) for k, v in detail.items()})
            cols["used"] = pa.array(est.used)
            write_parquet_atomic(stage / "residuals.parquet", pa.table(cols), meta)
        write_json_atomic(stage / "summary.json", summary)
        if report or (outputs is not None and outputs.report):
            from .report import make_report

            make_report(stage, summary=summary, fmt=outputs.report_format if outputs is not None else "markdown",
                        r_gcrs_km=inp.ephemeris.r_gcrs_km, v_gcrs_km_s=inp.ephemeris.v_gcrs_km_s)
    att_path, cal_path, ev_path = out / "attitude.parquet", out / "calibration.json", out / "events.parquet"
    log.info("products in %s: residual RMS %.2f nT, %.1f %% used, %.1f %% disturbed", out, rms,
             100 * summary["fraction_used"], 100 * summary["fraction_disturbed"])
    return PassResult(out_dir=out, attitude_path=att_path, calibration_path=cal_path, events_path=ev_path,
                      summary=summary)


def _events(inp: PassInputs, est: Estimate, cal: Calibration) -> list:
    from . import products as P
    from .sun import eclipse_transitions

    t = inp.t_ns
    ev = []
    kinds = {"disturbance": "disturbance", "divergence": "divergence", "resume": "divergence"}
    for e in est.events:
        if e.kind in kinds:
            ev.append(P.Event(int(e.start_ns), int(e.stop_ns), kinds[e.kind], e.detail))
    for tr in eclipse_transitions(t, inp.eclipse):
        ev.append(P.Event(int(tr.t_ns), int(tr.t_ns), f"eclipse_{tr.kind}", "conical shadow"))
    ev += P.gap_events(t)
    q = inp.quality
    ev += P.intervals_from_flags(t, (q & np.uint32(Flag.SGP4_ERROR)) != 0, "sgp4_error")
    ev += P.intervals_from_flags(t, (q & np.uint32(Flag.STALE_TLE)) != 0, "stale_elements")
    for w in cal.warnings:
        ev.append(P.Event(int(t[0]), int(t[-1]), "calibration", w))
    return ev


def _iso(t_ns: int) -> str:
    return np.datetime64(int(t_ns), "ns").astype(str) + "Z"


def load_calibration(path: str | Path) -> Calibration:
    """Read a ``calibration.json`` (from ``recon calibrate`` or ``recon run``) back into a
    :class:`~recon.calibrate.Calibration`, so that later stages can be re-run from it."""
    import json

    from .errors import ConfigError

    p = Path(path)
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise ConfigError(f"cannot read calibration file {p}: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"{p}:{e.lineno}:{e.colno}: not valid JSON ({e.msg})") from None

    def arr(key, shape, default=None):
        if key not in d or d[key] is None:
            if default is None:
                raise ConfigError(f"{p}: missing '{key}'; a calibration.json needs gain_nT_per_unit (3x3) "
                                  "and offset_units (3)")
            return np.asarray(default, float)
        a = np.asarray(d[key], float)
        if a.shape != shape:
            raise ConfigError(f"{p}: '{key}' must have shape {shape}, got {a.shape}")
        return a

    def nonorth(key):
        v = d.get(key) or {}
        return np.array([v.get(k, np.nan) for k in ("xy", "xz", "yz")], float)

    nan3 = np.full(3, np.nan)
    left_out = {}
    if d.get("time_shift_left_out_s") is not None:
        v = np.asarray(d["time_shift_left_out_s"], float)
        if v.shape != (2,):
            raise ConfigError(f"{p}: 'time_shift_left_out_s' must be [estimate, sigma] in s, got {d['time_shift_left_out_s']!r}")
        left_out["time_shift_left_out_s"] = v.tolist()
    return Calibration(
        gain=arr("gain_nT_per_unit", (3, 3)), offset=arr("offset_units", (3,)),
        offset_sigma=arr("offset_sigma_units", (3,), nan3),
        gain_sigma=arr("gain_sigma_nT_per_unit", (3, 3), np.full((3, 3), np.nan)),
        scale_nT_per_unit=arr("scale_nT_per_unit", (3,), nan3), scale_sigma=arr("scale_sigma_nT_per_unit", (3,), nan3),
        nonorth_deg=nonorth("nonorthogonality_deg"), nonorth_sigma_deg=nonorth("nonorthogonality_sigma_deg"),
        residual_rms_before_nT=float(d.get("residual_rms_before_nT") or np.nan),
        residual_rms_after_nT=float(d.get("residual_rms_nT") or np.nan),
        n_used=int(d.get("n_used") or 0), n_effective=float(d.get("n_effective") or 0.0),
        kind=str(d.get("kind", "scalar")), warnings=tuple(d.get("warnings") or ()),
        temp_coeff=None if d.get("offset_temp_coeff_units_per_C") is None
        else np.asarray(d["offset_temp_coeff_units_per_C"], float),
        temp_coeff_sigma=None if d.get("offset_temp_coeff_sigma_units_per_C") is None
        else np.asarray(d["offset_temp_coeff_sigma_units_per_C"], float),
        temp_ref_C=d.get("temp_ref_C"),
        extra={"loaded_from": str(p),
               **{k: dict(d[k]) for k in ("external_field_nT", "external_field_sigma_nT", "external_field_observable",
                                          "spin_axis_correction")
                  if d.get(k)}, **left_out},
    )


def estimate_pass(telemetry_path: str | Path, tle_path: str | Path, mission_path: str | Path, out_dir: str | Path,
                  *, calibration_path: str | Path, eop_path: str | Path | None = None, recipe=None,
                  detect: bool = True, refine: bool = False, aem: bool = False, report: bool = False) -> PassResult:
    """Re-run estimation (and products) from a previous stage's ``calibration.json``."""
    t_start = time.perf_counter()
    inp = prepare(telemetry_path, tle_path, mission_path, eop_path=eop_path, recipe=recipe)
    cal0 = load_calibration(calibration_path)
    inp = dataclasses.replace(with_external_field(inp, cal0), paths={**inp.paths, "calibration": str(calibration_path)})
    # covariance terms once, on the estimate that is written (a refinement re-estimates)
    ref_c = reference_error_check(inp, cal0)  # (a calibration file without its residual: None)
    est = estimate_stage(inp, cal0, detect=detect, covariance_terms=not refine, reference_consider_nT=ref_c)
    est = recover_lost_estimate(inp, cal0, est, detect=detect, reference_consider_nT=ref_c)

    def again(inp_: PassInputs, prev: Estimate) -> Estimate:
        _, bufs = prev.release_covariances()
        return estimate_stage(inp_, cal0, detect=detect, covariance_terms=not refine, buffers=bufs,
                              reference_consider_nT=ref_c)

    # as recon run: the pass estimated again with fitted transverse moments or a re-centred inertia state
    inp, est = estimate_with_transverse_inertia(inp, est, cal0, again)
    inp, est = estimate_with_inertia_recentred(inp, est, again)
    cal = cal0
    if refine:
        vec = refine_stage(inp, est, cal0)
        if vec is not None:
            cal, k0 = vec, est.start_index
            est, bufs = est.release_covariances()  # the first estimate is replaced: reuse its memory
            est = estimate_stage(inp, cal, detect=detect, q0=est.q_gcrs_from_body[k0],
                                 w0_body_rad_s=est.w_body_rad_s[k0], q0_index=k0, covariance_terms=False,
                                 buffers=bufs, reference_consider_nT=ref_c)
    est, integrity = integrity_check(inp, est.with_covariance_terms(), None, ref_c)
    return write_products(inp, cal0, cal, est, out_dir, elapsed_s=time.perf_counter() - t_start, aem=aem,
                          report=report, integrity=integrity)


def detect_pass(telemetry_path: str | Path, tle_path: str | Path, mission_path: str | Path, *,
                calibration_path: str | Path, eop_path: str | Path | None = None, recipe=None):
    """Disturbance detection alone: the forward/backward estimation with CUSUM, returning
    ``(inputs, estimate, events)`` for the caller to write (``recon detect``)."""
    inp = prepare(telemetry_path, tle_path, mission_path, eop_path=eop_path, recipe=recipe)
    cal = load_calibration(calibration_path)
    inp = with_external_field(inp, cal)
    est = estimate_stage(inp, cal, detect=True)
    return inp, est, _events(inp, est, cal)


def _rms(x: np.ndarray) -> float:
    """RMS over the finite entries; NaN when there are none."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x ** 2))) if x.size else float("nan")
