"""Magnetometer calibration: offsets, gains and non-orthogonality (thesis 7.2.1, eq. 7.1).

Sensor model (contract): ``b_sensor_nT = G @ (raw - o)``, ``G`` (3, 3) nT/unit, ``o`` (3,) raw
units, optionally ``o(T) = o + k (T - T_ref)`` (temperature model, ``k`` units/degC).

Attitude-independent ("scalar") calibration, :func:`calibrate_scalar`
    Only ``|b|`` is compared with the reference magnitude, and ``|R G y| = |G y|`` for any
    rotation ``R``: of the 9 entries of ``G`` only ``G^T G`` (6 numbers) is observable.  We
    parametrise ``G = L @ Q0`` with ``L`` lower-triangular (3 scales + 3 non-orthogonality
    terms) and ``Q0`` the fixed rotation of the LQ decomposition of the prior gain
    (``G0 = L0 @ Q0``).  For a diagonal prior (``Q0 = I``) a lower-triangular ``G`` is the usual
    physical convention: ``G^-1`` has the coil sensing directions as rows, coil x defines the
    sensor x axis and coil y lies in the sensor xy plane (as in :mod:`recon.sim.sensors`).
    The remaining 3 rotation parameters (the sensor's alignment) are not observable from the
    magnitude; they are kept at the prior's and are the attitude-dependent step's job
    (:func:`calibrate_vector`, or the estimator).  The 9-parameter physical form (3 gains,
    3 non-orthogonality angles, 3 misalignment angles) therefore splits as 6 observable here +
    3 left for the attitude-dependent step; :func:`physical_parameters` gives the gains and
    angles, which depend only on ``G^T G``.

    Solution: a linear ellipsoid fit (the centred TWOSTEP idea of Alonso & Shuster 2002,
    J. Astronaut. Sci. 50(4): ``|b|^2`` is linear in ``G^T G``, ``G^T G o`` and a constant)
    seeds a Gauss-Newton fit of ``r = |G (raw - o)| - B_ref`` by iteratively reweighted least
    squares (Huber, then Tukey's biweight so auroral disturbances get zero weight), regularised
    by the mission prior (``[calibration]`` prior sigmas) so that a term the geometry does not
    determine stays at its prior with the prior's uncertainty instead of a confident wrong value.

Uncertainties (and the balance between data and prior)
    The reference field is wrong by tens of nT with a correlation time of minutes (external
    fields, unmodelled crust, orbit error), so the N residuals are far from N independent
    samples.  The residuals are modelled as white (level from their first differences) plus an
    exponentially correlated part with ``tau = max(ref_error_corr_time_s, correlation time of
    the residuals)``; the long-run covariance of the weighted scores under that model,
    ``S = sum_kl a_k C_kl a_l^T`` (:func:`correlated_score_covariance`), gives the effective data
    information ``I = H S^-1 H`` (``H = J^T W J``).  Terms whose Jacobian varies fast (a spinner's
    spin-plane offsets) keep white-noise accuracy; terms that vary like the reference error
    (the spin-axis offset, an Earth-pointer's scale factors) are inflated by up to the number of
    samples per correlation time.  The Gauss-Newton steps use ``I`` against the prior.  The
    reported covariance ``C = (I' + P0^-1)^-1`` uses the same model with the correlated level at
    least ``ref_error_sigma_nT`` (correlation time at least ``ref_error_tau_s``): the fit absorbs a
    slow |B| error into the terms whose regressors vary as slowly, so the residuals alone show
    almost none of it (on 600 s spinner passes the spin-axis offset was then 6 sigma off at the
    median).  The reference model's own error (IGRF's coefficients, degrees 1-9 at
    ``internal_error_rms_nT`` RMS at the surface) enters that covariance as a consider term: over
    part of an orbit its degrees 4-6 look like a ring current and a common scale, which the
    exponential model does not hold (freja 1800 s seed 16: ring current 3.6 sigma off, gains
    0.17 % low at a 0.055 % sigma without it).  ``extra["offset_sigma_residual_model_units"]``
    keeps the residual-model sigmas.  A parameter whose posterior sigma
    exceeds ``unobservable_ratio`` of its prior sigma is "not observable" (a warning, it stays
    near the prior), as is every weak eigen-direction of the prior-scaled ``I``; an offset whose
    sigma is ``poor_ratio`` times the best axis' is "poorly observable" (a spinner's spin axis).
    Optional regressors (``nuisance``, e.g. a uniform ring-current field along the dipole axis)
    are fitted jointly with a prior, so that a systematic external field is not absorbed into
    the scale factors.

Attitude-dependent ("vector") calibration, :func:`calibrate_vector`
    Given reference vectors in the body frame (after a first smoothing pass), the model is
    linear: ``b_ref_sensor = G raw + h``, ``o = -G^-1 h``; all 12 parameters are solved by
    robust (IRLS) linear least squares, misalignment included.

Spin-plane alignment (thesis 7.2.1), :func:`spin_plane_alignment`
    Sinusoid fits of the x/y components (baseline + linearly varying envelope) over windows of a
    few spins give the spin period, the x-y phase lag (the angle between the x and y axes) and,
    from the spin-averaged field, the inclination of the sensor z axis from the spin axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .config import Magnetometer
from .errors import ConfigError, ConvergenceError, InputError
from .field import IGRF_NMAX, dip_latitude_deg, internal_basis_itrs, internal_basis_names

PARAM_NAMES = ("offset_x", "offset_y", "offset_z", "L_xx", "L_yx", "L_yy", "L_zx", "L_zy", "L_zz")
_TRI = ((0, 0), (1, 0), (1, 1), (2, 0), (2, 1), (2, 2))


@dataclass(frozen=True)
class CalibrationOptions:
    """Tuning of the calibration (mission section ``[calibration]``)."""

    loss: str = "tukey"                 # "l2" | "huber" | "tukey" (Huber warm start, then biweight)
    huber_k: float = 1.5                # Huber threshold, robust sigmas
    tukey_c: float = 4.685              # biweight cut-off, robust sigmas
    max_iter: int = 40
    tol: float = 1e-9                   # step size, prior-sigma units
    ref_error_corr_time_s: float = 120.0  # correlation time of the reference-field error (floor)
    ref_error_sigma_nT: float = 10.0    # slow |B| reference error assumed, at least, in the reported
    ref_error_tau_s: float = 300.0      # covariance (and its correlation time): see _gn_irls
    prior_offset_sigma_nT: float = 200.0  # prior 1-sigma of each offset, field equivalent
    prior_gain_sigma_rel: float = 0.02    # prior 1-sigma of each scale factor, relative
    prior_nonorth_sigma_deg: float = 1.0  # prior 1-sigma of non-orthogonality terms
    prior_temp_coeff_sigma_nT_per_C: float = 0.3  # prior 1-sigma of offset temperature coefficients
    temperature_model: str = "auto"     # o(T) = o + k (T - T_ref): "on", "off", or "auto" (when the
    temperature_min_range_C: float = 2.0  # temperatures given span at least this many degC)
    unobservable_ratio: float = 0.5     # posterior/prior sigma above which a term is not observable
    poor_ratio: float = 5.0             # an offset sigma this many times the best axis' is "poorly observable"
    poor_offset_sigma_nT: float = 3.0   # ... and above this field-equivalent 1-sigma
    prior_external_sigma_nT: float = 50.0  # prior 1-sigma of each external-field (nuisance) coefficient
    reference_time_shift: bool = True   # also fit a time shift of the reference along the orbit (an element
                                        # set's along-track error, a time-tag offset): |B| changes 10-40 nT/s
    prior_time_shift_s: float = 2.0     # its prior 1-sigma (s; 2 s ~ 15 km along track)
    time_shift_min_orbits: float = 0.5  # ... fitted on passes spanning at least this many orbits (freja 30 min
                                        # never determines it: 0.6-0.8 s; cubesat 1 h and tumble 1.5 h with an
                                        # element set 10 km off do, to 4 sigma: within 3 sigma 26 -> 96 %,
                                        # 40 -> 100 %, 94 -> 100 %; the extra fit costs freja 90 min 0.8 s)
    time_shift_max_sigma_s: float = 0.25  # ... kept only where the pass determines it this well (~2 km), its sigma
                                        # with the reference model's error in it (internal_error_*): orsted's 4
                                        # orbits 0.19-0.21 s (0.10-0.13 s without), cubesat 1 h 0.35 s (0.20 s;
                                        # 0.098 -> 0.104 deg with the shift applied)
    time_shift_significance: float = 4.0  # ... or where it is this many sigmas from zero, its sigma under
    time_shift_max_sigma_significant_s: float = 0.5  # this (an element set 10 km off along track on orsted's
                                        # 2 orbits: +2.04 +- 0.29 s; ignored, 1.49 deg at 75.6 % within 3
                                        # sigma; applied, 0.95 deg at 100 %)
    external_field: bool = True         # fit a uniform field along the dipole axis (ring current), CLI
    hold_unobservable_external: bool = True  # refit with an unobservable external-field term held at 0 nT
    internal_error_nmax: int = 9        # the reference model's own error (IGRF's Gauss coefficients of degrees
                                        # 1..this; 0: off) as a consider term of the reported covariance. Over part
                                        # of an orbit degrees 4-6 look like a ring current and a common scale
                                        # (docs/validation.md)
    internal_error_rms_nT: float = 30.0  # its prior: RMS vector error at the Earth's surface over degrees 1-13
                                        # (IGRF's main field ~5-10 nT at its epoch, Lowes 2000, Maus et al. 2005;
                                        # the forecast secular variation adds 10-20 nT/yr after it)
    internal_error_decay: float = 0.8   # ratio of the coefficient sigmas of degrees n+1 and n (the secular-variation
                                        # spectrum at the surface peaks near degree 4)
    external_field_reference: bool = True  # add that fitted field, where the fit determines it (posterior
                                        # sigma < unobservable_ratio x prior), to the reference the estimator,
                                        # the refinement and the products use (docs/validation.md)
    spin_axis_alignment: bool = True    # spinners: tilt the sensor-to-body mounting so that the measured
                                        # spin axis is the principal axis (thesis 7.2.1; spin_axis_correction)
    high_mlat_deg: float = 60.0         # |magnetic latitude| above which samples are down-weighted
    high_mlat_weight: float = 0.1       # their prior weight (auroral zone)
    refine_reject_ratio: float = 1.25   # recon run: a refined calibration is kept unless its re-estimate's residual
                                        # RMS exceeds the scalar calibration's estimate's by this factor (1: any
                                        # increase rejects it; orsted, docs/validation.md: that comparison does not
                                        # rank the two runs' attitudes below ~12 %)
    redetect_change_nT: float = 30.0    # recon run: a refined calibration that moves the calibrated body field by
                                        # more than this (RMS over the pass) is re-estimated with its own detection,
                                        # not the first estimate's flags (a spin-axis offset 186 nT off had tripped
                                        # the test on every quiet sample after a crossing; docs/validation.md)
    max_samples: int = 8000             # uniform decimation above this: the reference error is correlated over
                                        # minutes, so more samples add cost (FFT covariance per iteration), not information
    min_samples: int = 30

    def __post_init__(self) -> None:
        if self.temperature_model not in ("auto", "on", "off"):
            raise ConfigError(f"[calibration] temperature_model = {self.temperature_model!r}; allowed: auto, on, off")
        if self.loss not in ("l2", "huber", "tukey"):
            raise ConfigError(f"[calibration] loss = {self.loss!r}; allowed: l2, huber, tukey")
        if not (self.ref_error_sigma_nT >= 0 and self.ref_error_tau_s > 0):
            raise ConfigError(f"[calibration] ref_error_sigma_nT = {self.ref_error_sigma_nT} must be >= 0 and "
                              f"ref_error_tau_s = {self.ref_error_tau_s} > 0")
        for k in ("huber_k", "tukey_c", "ref_error_corr_time_s", "prior_offset_sigma_nT", "prior_gain_sigma_rel",
                  "prior_nonorth_sigma_deg", "prior_temp_coeff_sigma_nT_per_C", "unobservable_ratio",
                  "refine_reject_ratio", "redetect_change_nT"):
            if not getattr(self, k) > 0:
                raise ConfigError(f"[calibration] {k} = {getattr(self, k)}: must be > 0")
        if not 0 <= self.high_mlat_weight <= 1:
            raise ConfigError(f"[calibration] high_mlat_weight = {self.high_mlat_weight}: must be in [0, 1]")
        if not (int(self.internal_error_nmax) == self.internal_error_nmax and 0 <= self.internal_error_nmax <= 13):
            raise ConfigError(f"[calibration] internal_error_nmax = {self.internal_error_nmax}: an integer degree "
                              "0-13 (0 turns the reference model's error term off)")
        if not (self.internal_error_rms_nT > 0 and 0 < self.internal_error_decay <= 1.5):
            raise ConfigError(f"[calibration] internal_error_rms_nT = {self.internal_error_rms_nT} must be > 0 and "
                              f"internal_error_decay = {self.internal_error_decay} in (0, 1.5]")
        if self.max_samples < 100 or self.min_samples < 10 or self.max_iter < 1:
            raise ConfigError("[calibration] max_samples >= 100, min_samples >= 10 and max_iter >= 1 are required")


@dataclass(frozen=True)
class Calibration:
    """Result of a calibration; ``b_sensor_nT = gain @ (raw - offset(T))``.

    ``gain`` (3,3) nT/unit; ``offset`` (3,) units; ``offset_sigma`` (3,) 1-sigma units (large
    where not observable); ``gain_sigma`` (3,3) 1-sigma of each element (the rotation part that
    the magnitude cannot see is excluded: sigmas refer to the reported representative);
    ``scale_nT_per_unit`` (3,) the gain along each sensing axis and ``nonorth_deg`` (3,) the
    deviations from 90 deg of the angles between the sensing axes (xy, xz, yz), with sigmas;
    ``covariance`` of the fitted parameters ``param_names``; residual RMS of ``|b| - B_ref``
    (scalar) or of ``b - b_ref`` (vector) before (prior) and after, over the samples used.
    """

    gain: np.ndarray
    offset: np.ndarray
    offset_sigma: np.ndarray
    gain_sigma: np.ndarray
    scale_nT_per_unit: np.ndarray
    scale_sigma: np.ndarray
    nonorth_deg: np.ndarray
    nonorth_sigma_deg: np.ndarray
    residual_rms_before_nT: float
    residual_rms_after_nT: float
    n_used: int
    n_effective: float
    kind: str = "scalar"
    warnings: tuple[str, ...] = ()
    temp_coeff: np.ndarray | None = None          # (3,) units/degC
    temp_coeff_sigma: np.ndarray | None = None
    temp_ref_C: float | None = None
    covariance: np.ndarray | None = None
    param_names: tuple[str, ...] = ()
    observable: tuple[bool, ...] = ()
    robust_sigma_nT: float = float("nan")
    inflation: float = 1.0
    iterations: int = 0
    weights_used: np.ndarray | None = field(default=None, repr=False)
    extra: dict[str, Any] = field(default_factory=dict)

    def offset_at(self, temperature_C: np.ndarray | None = None) -> np.ndarray:
        """(3,) or (N, 3) offsets in raw units at the given temperatures."""
        if self.temp_coeff is None or temperature_C is None:
            return self.offset
        t = np.asarray(temperature_C, float)
        return self.offset + np.multiply.outer(t - self.temp_ref_C, self.temp_coeff)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready mapping with the contract keys and the diagnostics."""
        d: dict[str, Any] = {
            "gain_nT_per_unit": self.gain.tolist(),
            "offset_units": self.offset.tolist(),
            "offset_sigma_units": self.offset_sigma.tolist(),
            "gain_sigma_nT_per_unit": self.gain_sigma.tolist(),
            "scale_nT_per_unit": self.scale_nT_per_unit.tolist(),
            "scale_sigma_nT_per_unit": self.scale_sigma.tolist(),
            "nonorthogonality_deg": dict(zip(("xy", "xz", "yz"), self.nonorth_deg.tolist())),
            "nonorthogonality_sigma_deg": dict(zip(("xy", "xz", "yz"), self.nonorth_sigma_deg.tolist())),
            "residual_rms_nT": self.residual_rms_after_nT,
            "residual_rms_before_nT": self.residual_rms_before_nT,
            "robust_sigma_nT": self.robust_sigma_nT,
            "n_used": int(self.n_used),
            "n_effective": float(self.n_effective),
            "variance_inflation": float(self.inflation),
            "iterations": int(self.iterations),
            "kind": self.kind,
            "warnings": list(self.warnings),
            "parameters": list(self.param_names),
            "observable": dict(zip(self.param_names, self.observable)),
        }
        if self.covariance is not None:
            d["covariance"] = self.covariance.tolist()
        if self.temp_coeff is not None:
            d["offset_temp_coeff_units_per_C"] = self.temp_coeff.tolist()
            d["offset_temp_coeff_sigma_units_per_C"] = self.temp_coeff_sigma.tolist()
            d["temp_ref_C"] = self.temp_ref_C
        d.update(self.extra)
        return d


def apply_calibration(cal: Calibration | Magnetometer, mag_raw: np.ndarray,
                      temperature_C: np.ndarray | None = None) -> np.ndarray:
    """``b_sensor_nT = G @ (raw - o(T))``: (N, 3) raw units -> (N, 3) nT, sensor frame."""
    raw = np.asarray(mag_raw, float)
    if isinstance(cal, Magnetometer):
        return (raw - cal.offset) @ cal.gain.T
    return (raw - cal.offset_at(temperature_C)) @ cal.gain.T


def body_field_error_modes(cal: Calibration, mag_raw: np.ndarray, temperature_C: np.ndarray | None,
                           sensor_to_body_dcm: np.ndarray, use: np.ndarray,
                           max_modes: int = 6, max_rows: int = 5000,
                           exclude_rotation: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Principal patterns of the body-field error the calibration's uncertainty makes, 1-sigma each.

    Model of :class:`_ScalarModel` rotated to body: ``b_body = R L Q0 (raw - o - k (T - T_ref))``,
    ``R`` = ``sensor_to_body_dcm (3,3)``, ``G = L Q0`` (``L`` lower-triangular). A parameter error
    ``dp = [do (3), dL (6), dk (3)]`` moves the body field at sample ``n`` by ``J_n dp`` with
    ``J_n = R [-G, e_i u_j (i >= j), -G dT_n]``, ``u = Q0 (raw - o(T))``. Offsets, gain and
    temperature coefficients are taken JOINTLY from ``cal.covariance`` (their correlations
    matter: with the temperature drifting along the pass, the offset at ``T_ref`` can be 100x
    less certain than the offset the pass actually had, which is what moves the attitude).

    With ``C = S S^T`` (``S`` from the eigendecomposition), the SVD of the stacked ``J_n S`` over
    the ``use`` samples (at most ``max_rows`` of them, evenly spaced) ranks parameter-space
    directions by the RMS field error they make; the first ``max_modes`` are returned as
    ``(K, N, 3)`` nT body-frame patterns (each a 1-sigma perturbation, every sample), with their
    RMS over the ``use`` samples ``(K,)`` nT, largest first. The sum over all modes of the
    patterns' outer products is the full linear error covariance of the body field (Bierman 1977
    ch. VIII consider analysis then maps each to the attitude).

    Offsets a merged attitude-dependent fit replaced (``cal.extra["refinement"]``) use that fit's
    sigma, uncorrelated. Without a joint covariance: constant patterns from ``cal.offset_sigma``.
    """
    raw = np.asarray(mag_raw, float)
    n = raw.shape[0]
    R = np.asarray(sensor_to_body_dcm, float)
    use = np.asarray(use, bool) & np.all(np.isfinite(raw), axis=1)
    names = tuple(cal.param_names)
    o_keys = ("offset_x", "offset_y", "offset_z")
    if cal.covariance is None or not all(k in names for k in o_keys):
        m = R @ np.asarray(cal.gain, float)
        c_b = m @ np.diag(np.asarray(cal.offset_sigma, float) ** 2) @ m.T
        lam, vec = np.linalg.eigh(0.5 * (c_b + c_b.T))
        order = np.argsort(-lam)[:max_modes]
        sd = np.sqrt(np.maximum(lam[order], 0.0))
        return np.broadcast_to((vec[:, order] * sd).T[:, None, :], (order.size, n, 3)).copy(), sd
    l_keys = tuple(f"L_{'xyz'[i]}{'xyz'[j]}" for i, j in _TRI)
    k_keys = ("tempco_x", "tempco_y", "tempco_z")
    has_l = all(k in names for k in l_keys)
    has_k = cal.temp_coeff is not None and temperature_C is not None and all(k in names for k in k_keys)
    keys = o_keys + (l_keys if has_l else ()) + (k_keys if has_k else ())
    ix = [names.index(k) for k in keys]
    C = np.array(np.asarray(cal.covariance, float)[np.ix_(ix, ix)])
    ref = cal.extra.get("refinement") if isinstance(cal.extra, dict) else None
    if ref is not None:
        for i, taken in enumerate(ref.get("offset_axes_from_attitude_dependent_fit", ())):
            if taken:
                C[i, :] = 0.0
                C[:, i] = 0.0
                C[i, i] = float(cal.offset_sigma[i]) ** 2
    lam, vec = np.linalg.eigh(0.5 * (C + C.T))
    S = vec * np.sqrt(np.maximum(lam, 0.0))                 # C = S S^T
    G = np.asarray(cal.gain, float)
    lmat, q0 = _lq_positive(G)
    dT = None
    if has_k:
        dT = np.asarray(temperature_C, float) - float(cal.temp_ref_C)
        dT = np.where(np.isfinite(dT), dT, 0.0)
    off = cal.offset_at(None if dT is None else np.asarray(temperature_C, float))
    u = np.where(np.isfinite(raw - off), raw - off, 0.0) @ q0.T    # (N,3) Q0 (raw - o(T))

    nk = len(keys)

    def patterns(d, uu, dt):
        """(m, len(uu), 3) body-field errors of the parameter errors ``d (p, m)``: per mode
        ``R (dL u - G do - dT G dk)``, all modes in one product ``[u, 1, dT] M^T``."""
        m = d.shape[1]
        M = np.zeros((m, 3, 5))                   # columns: u (3), 1, dT
        for c in range(m):
            if has_l:
                for v, (i, j) in zip(d[3:9, c], _TRI):
                    M[c, i, j] = v
            M[c, :, 3] = -(G @ d[:3, c])
            if dt is not None:
                M[c, :, 4] = -(G @ d[nk - 3:, c])
        M = R @ M                                 # (m, 3, 5), body frame
        x = np.column_stack([uu, np.ones(uu.shape[0]), np.zeros(uu.shape[0]) if dt is None else dt])
        return (x @ M.reshape(m * 3, 5).T).reshape(uu.shape[0], m, 3).transpose(1, 0, 2)

    rows = np.flatnonzero(use)
    if rows.size == 0:
        return np.zeros((0, n, 3)), np.zeros(0)
    rows = rows[_decimate(rows.size, max_rows)]
    a = patterns(S, u[rows], None if dT is None else dT[rows])      # (p, rows, 3)
    if exclude_rotation:
        # condition on "no rigid rotation": the rotation-like part of an error (w x b, w constant
        # in body) is the sensor mounting, which the magnitude cannot see and the mission file
        # defines ([estimator] mounting_sigma_deg adds its uncertainty; a spinner's tilt is measured
        # by the spin-axis alignment); in whitened coordinates xi (dp = S xi) the rotation fitted
        # to each column is H xi, and xi is projected onto H's null space
        b = (u[rows] @ lmat.T) @ R.T                                  # calibrated body field
        # least squares w x b_k ~ e_k: normal matrix sum(|b|^2 I - b b^T), right side sum(b x e)
        nrm = np.eye(3) * float(np.sum(b * b)) - b.T @ b
        H = np.linalg.solve(nrm, np.cross(b[None, :, :], a).sum(axis=1).T)   # (3, p): w of each column
        P = np.eye(S.shape[1]) - np.linalg.pinv(H) @ H
        S = S @ P
        a = np.einsum("ckj,cm->mkj", a, P)
    _, sv, wt = np.linalg.svd(a.transpose(1, 2, 0).reshape(-1, S.shape[1]), full_matrices=False)
    k = min(max_modes, sv.size)
    return patterns(S @ wt[:k].T, u, dT), sv[:k] / math.sqrt(rows.size)


# ------------------------------------------------------------------------------- helpers


def _lq_positive(g0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``G0 = L0 @ Q0``, ``L0`` lower-triangular with positive diagonal, ``Q0`` orthogonal."""
    q, r = np.linalg.qr(g0.T)
    s = np.sign(np.diag(r))
    s[s == 0] = 1.0
    return (r * s[:, None]).T, (q * s[None, :]).T


def _lower_cholesky_t(a: np.ndarray) -> np.ndarray:
    """Lower-triangular ``L`` with positive diagonal and ``L^T L = a`` (a symmetric positive definite)."""
    jj = np.eye(3)[::-1]
    c = np.linalg.cholesky(jj @ a @ jj)
    return jj @ c.T @ jj


def physical_parameters(gain: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scale factors (3,) nT/unit along each sensing axis and non-orthogonality (3,) deg.

    Rows of ``G^-1`` are the sensing axes scaled by sensitivity (units/nT):
    ``raw_i - o_i = n_i . b``; ``scale_i = 1/|n_i|``; ``nonorth_ij = 90 deg - angle(n_i, n_j)``
    for (xy, xz, yz).  Both depend only on ``G^T G`` (rotation invariant).
    """
    n = np.linalg.inv(gain)
    norms = np.linalg.norm(n, axis=1)
    u = n / norms[:, None]
    ang = [90.0 - math.degrees(math.acos(np.clip(u[i] @ u[j], -1, 1))) for i, j in ((0, 1), (0, 2), (1, 2))]
    return 1.0 / norms, np.array(ang)


def internal_error_sigmas_nT(nmax: int, rms_nT: float, decay: float) -> np.ndarray:
    """(nmax + 1,) prior 1-sigma (nT) of every Gauss coefficient of degree n (index n; 0 unused):
    ``s_n = s_1 decay^(n-1)``, scaled so that the expected RMS vector error over the reference sphere
    from degrees 1-13, ``sqrt(sum_n (n+1)(2n+1) s_n^2)`` (the Lowes-Mauersberger spectrum of
    independent coefficients), is ``rms_nT``."""
    n = np.arange(1, IGRF_NMAX + 1)
    s1 = float(rms_nT) / math.sqrt(float(np.sum((n + 1) * (2 * n + 1) * float(decay) ** (2 * (n - 1)))))
    out = np.zeros(int(nmax) + 1)
    out[1:] = s1 * float(decay) ** np.arange(int(nmax))
    return out


def internal_error_regressors(r_itrs_km: np.ndarray, b_ref_itrs_nT: np.ndarray, nmax: int, rms_nT: float,
                              decay: float) -> tuple[np.ndarray, np.ndarray]:
    """Regressors of the reference model's own error in the field magnitude: ``(N, K)`` columns
    ``B_hat . dB/dg`` for each Gauss coefficient ``g`` of degrees ``1..nmax`` (nT per nT, first
    order in the error; in the order of :func:`recon.field.internal_basis_names`) and their prior
    1-sigmas ``(K,)`` nT (:func:`internal_error_sigmas_nT`).  ``r_itrs_km, b_ref_itrs_nT (N, 3)``: position
    and reference field, both ITRS."""
    names = internal_basis_names(nmax)
    basis = internal_basis_itrs(r_itrs_km, nmax)                      # (K, N, 3)
    b = np.asarray(b_ref_itrs_nT, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        b_hat = b / np.linalg.norm(b, axis=1, keepdims=True)
    cols = np.einsum("knj,nj->nk", basis, b_hat)
    sig_n = internal_error_sigmas_nT(nmax, rms_nT, decay)
    sig = np.array([sig_n[int(k[1:].split("_")[0])] for k in names])
    return cols, sig


def magnetic_latitude_weights(b_ref_itrs_nT: np.ndarray, r_itrs_km: np.ndarray,
                              high_mlat_deg: float, low_weight: float) -> tuple[np.ndarray, np.ndarray]:
    """Prior weights that down-weight the auroral zone, from the reference field's inclination.

    Dipole magnetic latitude from the inclination ``I`` of the field, ``tan I = 2 tan(mlat)``
    (no coefficients needed).  Weight 1 below ``high_mlat_deg``, ``low_weight`` above, with a
    5-deg cosine taper.  Returns ``(weights (N,), mlat_deg (N,))``.
    """
    mlat = dip_latitude_deg(b_ref_itrs_nT, r_itrs_km)
    x = np.clip((np.abs(mlat) - (high_mlat_deg - 5.0)) / 5.0, 0.0, 1.0)
    w = 1.0 - (1.0 - low_weight) * 0.5 * (1.0 - np.cos(np.pi * x))
    return w, mlat


def _robust_weights(u: np.ndarray, loss: str, k: float) -> np.ndarray:
    a = np.abs(u)
    if loss == "huber":
        return np.where(a <= k, 1.0, k / np.maximum(a, 1e-300))
    if loss == "tukey":
        return np.where(a < k, (1.0 - (u / k) ** 2) ** 2, 0.0)
    return np.ones_like(u)


def _spd_solve(h: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``h^-1 rhs`` for symmetric positive definite ``h`` by Cholesky (numpy.linalg.LinAlgError
    if it is not); numpy only (the module needs no scipy; numba still loads scipy.linalg for its
    BLAS on the first compiled call, so ``recon run`` as a whole gains nothing from this)."""
    L = np.linalg.cholesky(h)
    return np.linalg.solve(L.T, np.linalg.solve(L, rhs))


def _mad_sigma(r: np.ndarray, w: np.ndarray) -> float:
    rr = r[w > 0]
    if rr.size == 0:
        return float("nan")
    return float(1.4826 * np.median(np.abs(rr - np.median(rr))))


def correlation_inflation(res: np.ndarray, t_s: np.ndarray, tau_floor_s: float) -> tuple[float, float]:
    """Variance inflation ``f`` of a least-squares estimate under correlated errors, and ``dt``.

    ``f = 1 + 2 sum_{k>=1} rho_k`` of the residuals (resampled on their median interval, summed
    up to the first non-positive lag), at least ``1 + 2 tau_floor / dt``; at most ``N``.
    """
    n = res.size
    if n < 3:
        return 1.0, float("nan")
    dt = float(np.median(np.diff(t_s)))
    if not dt > 0:
        return float(n), dt
    grid = np.arange(t_s[0], t_s[-1] + 0.5 * dt, dt)
    x = np.interp(grid, t_s, res - res.mean())
    m = x.size
    nfft = 1 << int(math.ceil(math.log2(2 * m)))
    f = np.fft.rfft(x, nfft)
    ac = np.fft.irfft(f * np.conj(f), nfft)[:m]
    if ac[0] <= 0:
        return 1.0, dt
    rho = ac / ac[0] * (m / (m - np.arange(m)))  # unbiased
    stop = np.flatnonzero(rho[1:] <= 0)
    kmax = int(stop[0]) + 1 if stop.size else m
    f_est = 1.0 + 2.0 * float(np.sum(rho[1:kmax]))
    f_floor = 1.0 + 2.0 * tau_floor_s / dt
    return float(min(max(f_est, f_floor, 1.0), n)), dt


def correlated_score_covariance(a: np.ndarray, dt_s: float, sigma_white: float, sigma_corr: float,
                                tau_s: float) -> np.ndarray:
    """``S = sum_kl a_k C_kl a_l^T`` for errors ``C(lag) = sw^2 delta + sc^2 exp(-|lag| dt / tau)``.

    ``a`` (N, p) the weighted Jacobian rows ``w_k J_k`` on a (near-)uniform grid of interval
    ``dt_s``.  The covariance of the least-squares estimate is then ``H^-1 S H^-1``
    (``H = J^T W J``): score components that vary fast compared with ``tau`` (e.g. spin-modulated
    terms) keep their white-noise accuracy, those that vary like the reference-field error
    (orbit time scale) are inflated by up to the number of samples per correlation time.  The
    error model is parametric (not the post-fit residuals, which miss what the fit absorbed).
    Lags to ``6 tau``, by one FFT convolution of each column with the kernel.
    """
    n, m = a.shape
    s = sigma_white ** 2 * (a.T @ a)
    if sigma_corr <= 0 or n < 2:
        return s
    lag = int(min(max(math.ceil(6.0 * tau_s / dt_s), 1), n - 1))
    # S_c = A^T (K A), K the (banded) Toeplitz matrix of the kernel: one FFT convolution per
    # column (2m transforms, not m(m+1)/2 cross-correlations)
    nfft = 1 << int(math.ceil(math.log2(n + lag + 1)))
    kern = np.exp(-np.arange(lag + 1) * dt_s / tau_s)
    h = np.zeros(nfft)
    h[: lag + 1] = kern
    h[nfft - lag:] = kern[1:][::-1]                                     # two-sided, circular
    ka = np.fft.irfft(np.fft.rfft(a, nfft, axis=0) * np.fft.rfft(h)[:, None], nfft, axis=0)[:n]
    sc = a.T @ ka
    sc = 0.5 * (sc + sc.T)
    ev, vec = np.linalg.eigh(sc)
    sc = (vec * np.clip(ev, 0, None)) @ vec.T                           # truncation can leave tiny negatives
    return s + sigma_corr ** 2 * sc


def _decimate(n: int, max_samples: int) -> np.ndarray:
    if n <= max_samples:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_samples).round().astype(np.int64))


def _check_inputs(mag_raw, b_ref, weights, t_ns, name_ref, shape_ref):
    raw = np.asarray(mag_raw, float)
    if raw.ndim != 2 or raw.shape[1] != 3:
        raise InputError(f"mag_raw must have shape (N, 3), got {raw.shape}")
    ref = np.asarray(b_ref, float)
    if ref.shape != (raw.shape[0], *shape_ref):
        raise InputError(f"{name_ref} must have shape {(raw.shape[0], *shape_ref)}, got {ref.shape}")
    w = np.ones(raw.shape[0]) if weights is None else np.asarray(weights, float)
    if w.shape != (raw.shape[0],):
        raise InputError(f"weights must have shape ({raw.shape[0]},), got {w.shape}")
    if t_ns is None:
        t_s = np.arange(raw.shape[0], dtype=float)
    else:
        t_ns = np.asarray(t_ns, np.int64)
        if t_ns.shape != (raw.shape[0],):
            raise InputError(f"t_ns must have shape ({raw.shape[0]},), got {t_ns.shape}")
        t_s = (t_ns - t_ns[0]) * 1e-9
    ok = np.all(np.isfinite(raw), axis=1) & np.all(np.isfinite(ref.reshape(raw.shape[0], -1)), axis=1) \
        & np.isfinite(w) & (w > 0)
    return raw, ref, np.where(ok, w, 0.0), t_s, ok


# ---------------------------------------------------------------------- scalar calibration


class _ScalarModel:
    """Residual ``|L Q0 (raw - o - k dT)| - B`` and its Jacobian for parameters
    ``p = [o (3), L lower (6), k (3, optional)]``."""

    def __init__(self, raw, bref, q0, dtemp, nuis=None):
        self.raw, self.bref, self.q0, self.dtemp = raw, bref, q0, dtemp
        self.nuis = nuis                                   # (N, k) or None
        self.k0 = 9 + (3 if dtemp is not None else 0)      # first nuisance parameter

    @staticmethod
    def lmat(p):
        lm = np.zeros((3, 3))
        for v, (i, j) in zip(p[3:9], _TRI):
            lm[i, j] = v
        return lm

    def offsets(self, p):
        o = p[:3]
        if self.dtemp is not None:
            return o + np.multiply.outer(self.dtemp, p[9:12])
        return o

    def reference(self, p):
        if self.nuis is None:
            return self.bref
        return self.bref + self.nuis @ p[self.k0:]

    def residual(self, p):
        g = self.lmat(p) @ self.q0
        b = (self.raw - self.offsets(p)) @ g.T
        return np.linalg.norm(b, axis=1) - self.reference(p)

    def residual_jac(self, p):
        lm = self.lmat(p)
        g = lm @ self.q0
        u = (self.raw - self.offsets(p)) @ self.q0.T       # (N,3) rotated, de-offset raw
        b = u @ lm.T
        nb = np.linalg.norm(b, axis=1)
        bh = b / np.maximum(nb, 1e-300)[:, None]
        jo = -(bh @ g)                                        # d|b|/do
        cols = [jo]
        cols.append(np.column_stack([bh[:, i] * u[:, j] for i, j in _TRI]))
        if self.dtemp is not None:
            cols.append(jo * self.dtemp[:, None])
        if self.nuis is not None:
            cols.append(-self.nuis)
        return nb - self.reference(p), np.hstack(cols)


def _linear_seed(raw, bref, w, q0, o0, l0):
    """Ellipsoid fit: ``|b|^2 = z^T M z - 2 z^T c + e`` linear in (M, c, e), ``z = raw - zbar``.

    Returns (o, L) or None when the geometry does not determine an ellipsoid (M not positive
    definite / rank deficient), in which case the prior seeds the nonlinear fit.
    """
    zbar = np.average(raw, axis=0, weights=w)
    z = raw - zbar
    s = np.sqrt(np.average(np.sum(z * z, axis=1), weights=w)) or 1.0
    zs = z / s
    a = np.column_stack([zs[:, 0] ** 2, 2 * zs[:, 0] * zs[:, 1], 2 * zs[:, 0] * zs[:, 2], zs[:, 1] ** 2,
                         2 * zs[:, 1] * zs[:, 2], zs[:, 2] ** 2, -2 * zs, np.ones(len(zs))])
    y = bref ** 2
    sw = np.sqrt(w)
    aw = a * sw[:, None]
    yw = y * sw
    sv = np.linalg.svd(aw, compute_uv=False)
    if sv[-1] < 1e-7 * sv[0]:
        return None
    x, *_ = np.linalg.lstsq(aw, yw, rcond=None)
    ms = np.array([[x[0], x[1], x[2]], [x[1], x[3], x[4]], [x[2], x[4], x[5]]])
    try:
        np.linalg.cholesky(ms)
    except np.linalg.LinAlgError:
        return None
    c = x[6:9]
    o = zbar + s * np.linalg.solve(ms, c)
    m = ms / s ** 2                                              # G^T G in raw units
    a_ = q0 @ m @ q0.T
    try:
        lm = _lower_cholesky_t(a_)                               # lower, L^T L = Q0 M Q0^T
    except np.linalg.LinAlgError:
        return None
    return o, lm


def _error_model(r: np.ndarray, t_s: np.ndarray, wt: np.ndarray, opt: CalibrationOptions) -> dict[str, float]:
    """White + exponentially correlated model of the residuals of the samples in use.

    White level from the first differences (a slowly varying error cancels in them), the rest
    of the weighted residual variance correlated with ``tau = max(ref_error_corr_time_s,
    residual correlation time)`` (the fit absorbs part of a slow error, so the residuals alone
    under-state it).
    """
    used = wt > 0
    ru, tu = r[used], t_s[used]
    s_w = float(np.sqrt(np.sum(wt * r ** 2) / max(np.sum(wt), 1e-300)))
    f_infl, dt = correlation_inflation(ru, tu, opt.ref_error_corr_time_s)
    s_white = float(min(np.sqrt(0.5 * np.mean(np.diff(ru) ** 2)), s_w)) if ru.size > 2 else s_w
    s_corr = float(np.sqrt(max(s_w ** 2 - s_white ** 2, 0.0)))
    ok_dt = np.isfinite(dt) and dt > 0
    tau = max(0.5 * (f_infl - 1.0) * dt, opt.ref_error_corr_time_s) if ok_dt else opt.ref_error_corr_time_s
    return dict(s_w=s_w, s_white=max(s_white, 1e-6), s_corr=s_corr, tau=tau, dt=dt if ok_dt else 1.0, f=f_infl)


def _effective_information(j, wt, r, em, consider=None) -> tuple[np.ndarray, np.ndarray]:
    """``I = H S^+ H`` and the matching gradient ``H S^+ g`` (``H = J^T W J``, ``g = J^T W r``).

    ``consider = (X (N, K), sigma (K,))``: errors ``X c`` of the reference with independent
    ``c_k ~ N(0, sigma_k^2)`` that the fit does not estimate (the reference model's own
    coefficients): ``S`` gains their score covariance ``(A^T X) diag(sigma^2) (A^T X)^T`` (``A = W
    J``), so ``(I + P0^-1)^-1`` is the covariance of the estimate with that error in it.

    Computed with the parameters scaled to unit Jacobian columns (offsets in units, gain terms
    multiply raw readings of ~1e4 units: unscaled, ``S`` spans 1e8 in its eigenvalues from units
    alone), and ``S``'s pseudo-inverse cut at 1e-12 of its largest eigenvalue: a direction the data
    do not inform then gets no information rather than whatever rounding left there (with the
    default 1e-15 cut, an equal ``S`` to 2e-15 moved freja offset sigmas by 10 %)."""
    a_rows = j * wt[:, None]
    hd = np.sum(a_rows * j, axis=0)
    d = 1.0 / np.sqrt(np.where(hd > 0, hd, 1.0))                         # column scales of H
    a_s = a_rows * d
    h = a_s.T @ (j * d)
    g = a_s.T @ r
    s_cov = correlated_score_covariance(a_s, em["dt"], em["s_white"], em["s_corr"], em["tau"])
    if consider is not None:
        ax = a_s.T @ consider[0]                                         # (p, K) score per unit coefficient
        s_cov = s_cov + (ax * np.asarray(consider[1], float) ** 2) @ ax.T
    sp = np.linalg.pinv(s_cov, rcond=1e-12, hermitian=True)
    info = (h @ sp @ h) / d[:, None] / d[None, :]                        # back to the parameters' units
    return 0.5 * (info + info.T), (h @ sp @ g) / d


def _gn_irls(model, p0, prior_sig, w_prior, t_s, opt: CalibrationOptions, x0=None, consider=None):
    """Regularised Gauss-Newton with IRLS weights; returns (p, info dict).

    Stage 1 (robust warm start, Huber): data weighted ``1 / (s^2 f)`` with the scalar
    correlation inflation ``f``.  Stage 2 (the chosen loss): the data enter through their
    effective information ``I = H S^-1 H`` (see :func:`correlated_score_covariance`), the step
    solves ``(I + P0^-1) dp = -(H S^-1 g + P0^-1 (p - p0))`` — the prior pulls a parameter only
    as much as the data fail to determine it *given the correlated error*, and the final
    ``(I + P0^-1)^-1`` is the reported covariance, with the ``consider`` errors of
    :func:`_effective_information` in it (they do not move the steps).
    """
    x0 = p0.copy() if x0 is None else x0
    p = x0.copy()
    pinv = 1.0 / prior_sig ** 2
    r, j = model.residual_jac(p)
    sigma = _mad_sigma(r, w_prior)
    if not sigma > 0:
        sigma = max(float(np.sqrt(np.average(r ** 2, weights=w_prior))), 1e-3)
    f_infl, _ = correlation_inflation(r[w_prior > 0], t_s[w_prior > 0], opt.ref_error_corr_time_s)
    it = 0
    for _ in range(6):  # stage 1
        it += 1
        wt = w_prior * _robust_weights(r / sigma, "huber" if opt.loss != "l2" else "l2", opt.huber_k)
        s2f = sigma ** 2 * f_infl
        h = (j.T * wt) @ j / s2f + np.diag(pinv)
        g = (j.T * wt) @ r / s2f + pinv * (p - p0)
        dp = -np.linalg.lstsq(h, g, rcond=None)[0]

        def cost(pp, rr):
            return float(np.sum(wt * rr ** 2) / s2f + np.sum(pinv * (pp - p0) ** 2))

        c0 = cost(p, r)
        step = 1.0
        for _ in range(20):
            rn = model.residual(p + step * dp)
            if np.all(np.isfinite(rn)) and cost(p + step * dp, rn) <= c0 * (1 + 1e-12):
                p = p + step * dp
                break
            step *= 0.5
        r, j = model.residual_jac(p)
        s_new = _mad_sigma(r, w_prior)
        if s_new > 0:
            sigma = s_new
    loss = opt.loss
    k = opt.tukey_c if loss == "tukey" else opt.huber_k
    sigma_stage = sigma
    em = None
    for n2 in range(opt.max_iter):  # stage 2
        it += 1
        wt = w_prior * _robust_weights(r / sigma, loss, k)
        if em is None or n2 % 3 == 0:
            em = _error_model(r, t_s, wt, opt)
        info, hg = _effective_information(j, wt, r, em)
        a = info + np.diag(pinv)
        dp = -np.linalg.lstsq(a, hg + pinv * (p - p0), rcond=None)[0]
        rob0 = float(np.sum(wt * r ** 2))
        step = 1.0
        for _ in range(10):
            rn = model.residual(p + step * dp)
            if np.all(np.isfinite(rn)) and float(np.sum(wt * rn ** 2)) <= 4.0 * rob0 + 1e-300:
                break
            step *= 0.5
        p = p + step * dp
        r, j = model.residual_jac(p)
        s_new = _mad_sigma(r, w_prior)
        if s_new > 0:  # the biweight's scale may only shrink (it must not re-admit disturbances)
            sigma = max(min(s_new, sigma_stage), 1e-3) if loss == "tukey" else s_new
        if np.max(np.abs(step * dp) / prior_sig) < opt.tol ** 0.5 * 1e-2 and n2 >= 2:
            break
    wt = w_prior * _robust_weights(r / sigma, loss, k)
    em = _error_model(r, t_s, wt, opt)
    # The reported covariance assumes at least ref_error_sigma_nT of slow reference error: the fit
    # absorbs a slow |B| error into the terms whose regressors vary as slowly (a spinner's spin-axis
    # offset and gain, a common scale), so the post-fit residuals show ~0 nT of it.  Measured on 20
    # simulated 600 s freja passes with the residual-based level alone: spin-axis offset median 6x,
    # up to 24x its sigma off.  The estimates keep the residual-based model (a floor in the steps
    # moved the spin-plane offsets by tens of nT on some passes).
    info_res, _ = _effective_information(j, wt, r, em)
    em_cov = dict(em, s_corr=max(em["s_corr"], opt.ref_error_sigma_nT), tau=max(em["tau"], opt.ref_error_tau_s))
    info = (info_res if em_cov == em and consider is None
            else _effective_information(j, wt, r, em_cov, consider)[0])
    return p, dict(r=r, j=j, wt=wt, sigma=sigma, iterations=it, info=info, info_residual_model=info_res, em=em,
                   em_cov=em_cov)


def calibrate_scalar(
    mag_raw: np.ndarray,
    b_ref_mag_nT: np.ndarray,
    weights: np.ndarray | None = None,
    prior: Magnetometer | None = None,
    options: CalibrationOptions | None = None,
    *,
    t_ns: np.ndarray | None = None,
    temperature_C: np.ndarray | None = None,
    nuisance: np.ndarray | None = None,
    nuisance_names: tuple[str, ...] = (),
    nuisance_prior_sigma: np.ndarray | None = None,
    internal: np.ndarray | None = None,
    internal_prior_sigma: np.ndarray | None = None,
) -> Calibration:
    """Attitude-independent robust calibration against the reference magnitude.

    ``mag_raw`` (N, 3) raw units, sensor frame; ``b_ref_mag_nT`` (N,) reference field magnitude
    (IGRF along the orbit) in nT; ``weights`` (N,) prior weights in [0, 1] (0 = not used, e.g.
    flagged samples; < 1 for the auroral zone, see :func:`magnetic_latitude_weights`); ``t_ns``
    (N,) UTC ns (for the correlation-time inflation; without it samples are taken 1 s apart);
    ``temperature_C`` (N,) degC for the offset temperature model (``options.temperature_model``);
    ``nuisance`` (N, k) optional regressors of the reference error, fitted jointly as
    ``B_ref + nuisance @ c`` with prior sigma ``prior_external_sigma_nT`` (e.g. the projection
    ``B_hat . m_hat`` of a uniform ring-current field along the dipole axis ``m_hat``, which an
    Earth-pointing spacecraft would otherwise absorb into its horizontal/vertical scale factors);
    ``nuisance_prior_sigma (k,)`` per-term prior sigmas in each coefficient's unit (default
    ``prior_external_sigma_nT`` for all).  ``internal (N, K)``: regressors of the reference model's
    own coefficient errors (:func:`internal_error_regressors`) with prior 1-sigmas
    ``internal_prior_sigma (K,)`` nT, a consider term of the reported covariance (not fitted: a
    partial orbit cannot tell them apart, yet together they move the ring current and the common
    scale by more than the residuals show).  See the module docstring for the model, the parametrisation and the uncertainty.  Raises :class:`InputError` when
    fewer than ``options.min_samples`` samples are usable.
    """
    opt = options or CalibrationOptions()
    prior = prior or Magnetometer()
    raw, bref, w, t_s, ok = _check_inputs(mag_raw, b_ref_mag_nT, weights, t_ns, "b_ref_mag_nT", ())
    temp = None if temperature_C is None else np.asarray(temperature_C, float)
    use_temp = False
    if temp is not None and opt.temperature_model != "off":
        if temp.shape != (raw.shape[0],):
            raise InputError(f"temperature_C must have shape ({raw.shape[0]},), got {temp.shape}")
        fin = np.isfinite(temp) & (w > 0)
        spread = float(np.ptp(temp[fin])) if fin.any() else 0.0
        use_temp = opt.temperature_model == "on" or spread >= opt.temperature_min_range_C
        if use_temp:
            w = np.where(np.isfinite(temp), w, 0.0)
    def columns(arr, name: str):
        """``(N, k)`` regressors (a sample with a non-finite one gets weight 0), or None."""
        nonlocal w
        if arr is None:
            return None
        a = np.asarray(arr, float)
        a = a[:, None] if a.ndim == 1 else a
        if a.ndim != 2 or a.shape[0] != raw.shape[0]:
            raise InputError(f"{name} must have shape ({raw.shape[0]}, k), got {a.shape}")
        w = np.where(np.all(np.isfinite(a), axis=1), w, 0.0)
        return a

    nuis_all = columns(nuisance, "nuisance")
    int_all = columns(internal, "internal")
    if int_all is not None:
        int_sig = np.asarray(internal_prior_sigma if internal_prior_sigma is not None else [], float).reshape(-1)
        if int_sig.size != int_all.shape[1] or not np.all(np.isfinite(int_sig) & (int_sig >= 0)):
            raise InputError(f"internal_prior_sigma must hold {int_all.shape[1]} finite values >= 0 (nT, one per "
                             f"column of internal), got {int_sig.size}")
    sel = np.flatnonzero(w > 0)
    if sel.size < opt.min_samples:
        raise InputError(f"only {sel.size} usable samples for the calibration (need >= {opt.min_samples}); "
                         "check the quality flags and the reference field")
    sel = sel[_decimate(sel.size, opt.max_samples)]
    raw_u, bref_u, w_u, t_u = raw[sel], bref[sel], w[sel] / np.max(w[sel]), t_s[sel]
    warnings: list[str] = []

    g0 = prior.gain
    o0 = prior.offset
    l0, q0 = _lq_positive(g0)
    scale0 = float(np.mean(np.abs(np.diag(l0))))
    col0 = np.linalg.norm(g0, axis=0)
    t_ref = float(np.median(temp[sel])) if use_temp else None
    dtemp = (temp[sel] - t_ref) if use_temp else None
    nuis = nuis_all[sel] if nuis_all is not None else None
    nk = 0 if nuis is None else nuis.shape[1]
    p0 = np.concatenate([o0, [l0[i, j] for i, j in _TRI]] + ([np.zeros(3)] if use_temp else []) + [np.zeros(nk)])
    sig_l = [opt.prior_gain_sigma_rel * l0[i, i] if i == j else scale0 * math.radians(opt.prior_nonorth_sigma_deg)
             for i, j in _TRI]
    prior_sig = np.concatenate([opt.prior_offset_sigma_nT / col0, sig_l]
                               + ([opt.prior_temp_coeff_sigma_nT_per_C / col0] if use_temp else [])
                               + [np.full(nk, opt.prior_external_sigma_nT) if nuisance_prior_sigma is None
                                  else np.asarray(nuisance_prior_sigma, float).reshape(nk)])
    nn = tuple(nuisance_names) + tuple(f"nuisance_{i}" for i in range(len(nuisance_names), nk))
    names = PARAM_NAMES + (("tempco_x", "tempco_y", "tempco_z") if use_temp else ()) + nn

    model = _ScalarModel(raw_u, bref_u, q0, dtemp, nuis)

    # linear seed (unregularised, so only where the ellipsoid is well determined)
    seed = _linear_seed(raw_u, bref_u, w_u, q0, o0, l0)
    x_start = p0.copy()
    if seed is not None:
        o_s, l_s = seed
        cand = p0.copy()
        cand[:3] = o_s
        cand[3:9] = [l_s[i, j] for i, j in _TRI]
        if np.all(np.isfinite(cand)) and np.all(np.abs(cand - p0) / prior_sig < 50):
            x_start = cand
        else:
            warnings.append("the linear ellipsoid fit is far from the prior (> 50 prior sigmas); the prior seeds the fit")
    else:
        warnings.append("the linear ellipsoid fit is degenerate (too little attitude variation); the prior seeds the fit")

    consider = None if int_all is None else (int_all[sel], int_sig)
    p, info = _gn_irls(model, p0, prior_sig, w_u, t_u, opt, x0=x_start, consider=consider)
    r, j, wt, sigma = info["r"], info["j"], info["wt"], info["sigma"]
    if not np.all(np.isfinite(p)):
        raise ConvergenceError("the scalar calibration diverged (non-finite parameters); check the reference "
                               "field and the prior gain/offset in mission.toml")
    used = wt > 0
    n_used = int(used.sum())
    info_j = info
    info_data, em = info["info"], info["em"]
    f_infl = em["f"]
    cov = np.linalg.inv(info_data + np.diag(1.0 / prior_sig ** 2))
    psig = np.sqrt(np.diag(cov))
    # the offset sigmas under the residual-based error model alone (what the attitude-dependent fit's
    # sigmas are computed with: pipeline.merge_refinement compares like with like)
    psig_res = np.sqrt(np.diag(np.linalg.inv(info["info_residual_model"] + np.diag(1.0 / prior_sig ** 2))))
    ratio = psig / prior_sig
    observable = tuple(bool(x) for x in ratio < opt.unobservable_ratio)
    # An external-field term the data leave unobservable is held at its prior mean by a refit.  The
    # steps weigh the data with the residual-based error model, under which a short pass's
    # structured reference error pulls the ring current along its near-degeneracy with the common
    # scale, far beyond its prior (freja 600 s seed 1: -158 nT and +0.82 % x/y gains at a 0.24 %
    # sigma; with the spin axis 40-60 deg from the Sun, seed 2: -410 nT, +0.68 % at 0.11 %).  The
    # joint fit's covariance is kept: it carries that term's prior uncertainty into the gains.
    held = [model.k0 + i for i in range(nk) if not observable[model.k0 + i]]
    if held and opt.hold_unobservable_external:
        sig_h = prior_sig.copy()
        sig_h[held] *= 1e-6
        x_h = p.copy()
        x_h[held] = p0[held]
        p_j = p
        p, info = _gn_irls(model, p0, sig_h, w_u, t_u, opt, x0=x_h, consider=consider)
        if not np.all(np.isfinite(p)):
            p, info = p_j, info_j
        r, wt, sigma = info["r"], info["wt"], info["sigma"]
        used = wt > 0
        n_used = int(used.sum())
        warnings.append("external field " + ", ".join(f"{names[i]} ({p_j[i]:+.3g} in the joint fit)" for i in held)
                        + f" not observable on this pass (posterior sigma {', '.join(f'{ratio[i]:.0%}' for i in held)} of "
                        "the prior): held at its prior mean, its prior sigma kept in the gain and offset uncertainty")
    for i, (nm, rr, ob) in enumerate(zip(names, ratio, observable)):
        if not ob and not (held and opt.hold_unobservable_external and i in held):  # those: the message above
            warnings.append(f"{nm} is not observable from the field magnitude with this geometry "
                            f"(posterior sigma {rr:.0%} of the prior): held near its prior value")
    dsc = prior_sig[:, None] * info_data * prior_sig[None, :]
    ev, evec = np.linalg.eigh(dsc)
    weak = ev < (1.0 / opt.unobservable_ratio ** 2 - 1.0)
    for lam, v in zip(ev[weak], evec[:, weak].T):
        top = np.argsort(-np.abs(v))[:3]
        combo = " ".join(f"{v[i]:+.2f}*{names[i]}" for i in top if abs(v[i]) > 0.2)
        if sum(abs(v[i]) > 0.2 for i in top) > 1:
            warnings.append(f"weakly determined combination ({combo}): data information {max(lam, 0.0):.2g} x the prior's "
                            "(too little attitude variation)")
    # poorly determined relative to the best axis (e.g. along a spinner's spin axis)
    off_nT = psig[:3] * col0
    for i in range(3):
        if off_nT[i] > max(opt.poor_ratio * off_nT.min(), opt.poor_offset_sigma_nT) and observable[i]:
            warnings.append(
                f"{names[i]} is poorly observable from the field magnitude: 1-sigma {off_nT[i]:.3g} nT field "
                f"equivalent against {off_nT.min():.3g} nT on the best axis (along a spin axis or too little "
                "attitude variation); the attitude-dependent step should refine it")
    rb = model.residual(p0)
    rms_before = float(np.sqrt(np.mean(rb[used] ** 2)))
    rms_after = float(np.sqrt(np.mean(r[used] ** 2)))
    rms_all_before = float(np.sqrt(np.average(rb ** 2, weights=w_u)))
    rms_all_after = float(np.sqrt(np.average(r ** 2, weights=w_u)))
    n_rej = int(np.count_nonzero((w_u > 0) & ~used))
    if n_rej:
        warnings.append(f"{n_rej} of {w_u.size} samples rejected by the robust loss (|residual| > "
                        f"{opt.tukey_c:g} x {sigma:.3g} nT; disturbances or outliers)")

    def gain_of(pp):
        return _ScalarModel.lmat(pp) @ q0

    gain = gain_of(p)
    scale, nonorth = physical_parameters(gain)
    jg = np.zeros((9, p.size))
    jp = np.zeros((6, p.size))
    for k in range(3, 9):
        h = 1e-7 * max(abs(p[k]), scale0)
        dpp = np.zeros(p.size)
        dpp[k] = h
        jg[:, k] = (gain_of(p + dpp) - gain_of(p - dpp)).ravel() / (2 * h)
        s1, n1 = physical_parameters(gain_of(p + dpp))
        s2, n2 = physical_parameters(gain_of(p - dpp))
        jp[:, k] = np.concatenate([s1 - s2, n1 - n2]) / (2 * h)
    gain_sigma = np.sqrt(np.diag(jg @ cov @ jg.T)).reshape(3, 3)
    psig_phys = np.sqrt(np.diag(jp @ cov @ jp.T))
    res = Calibration(
        gain=gain, offset=p[:3].copy(), offset_sigma=psig[:3].copy(), gain_sigma=gain_sigma,
        scale_nT_per_unit=scale, scale_sigma=psig_phys[:3], nonorth_deg=nonorth, nonorth_sigma_deg=psig_phys[3:],
        residual_rms_before_nT=rms_before, residual_rms_after_nT=rms_after, n_used=n_used,
        n_effective=float(n_used / f_infl), kind="scalar", warnings=tuple(warnings),
        temp_coeff=p[9:12].copy() if use_temp else None, temp_coeff_sigma=psig[9:12].copy() if use_temp else None,
        temp_ref_C=t_ref, covariance=cov, param_names=names, observable=observable, robust_sigma_nT=sigma,
        inflation=f_infl, iterations=info["iterations"],
        extra={"residual_rms_all_nT": rms_all_after, "residual_rms_all_before_nT": rms_all_before,
               "residual_rms_definition": "RMS of |b| - |B_ref| over the samples the robust fit used "
                                          "(residual_rms_all_*: all samples given, prior weights)",
               "error_model": {"white_nT": info["em"]["s_white"], "correlated_nT": info["em"]["s_corr"],
                               "correlation_time_s": info["em"]["tau"],
                               "covariance_correlated_nT": info["em_cov"]["s_corr"],
                               "covariance_correlation_time_s": info["em_cov"]["tau"]},
               "offset_sigma_residual_model_units": psig_res[:3].tolist(),
               "external_field_nT": {nm: float(p[model.k0 + i]) for i, nm in enumerate(nn)},
               "external_field_sigma_nT": {nm: float(psig[model.k0 + i]) for i, nm in enumerate(nn)},
               "external_field_observable": {nm: bool(observable[model.k0 + i]) for i, nm in enumerate(nn)},
               **({"reference_model_error": {
                   "terms": int(int_sig.size), "prior_sigma_nT_max": float(np.max(int_sig, initial=0.0)),
                   "definition": "the reference model's own coefficient errors (internal_error_regressors): a "
                                 "consider term of the covariance, not fitted, never added to the reference"}}
                  if int_all is not None else {}),
               "gain_representative": "G = L @ Q0, L lower-triangular, Q0 the rotation of the prior gain "
                                      "(G0 = L0 @ Q0): the sensor rotation is not observable from the field "
                                      "magnitude and is kept at the prior's"},
    )
    return res


# ---------------------------------------------------------------------- vector calibration


def calibrate_vector(
    mag_raw: np.ndarray,
    b_ref_body_nT: np.ndarray,
    weights: np.ndarray | None = None,
    prior: Magnetometer | None = None,
    options: CalibrationOptions | None = None,
    *,
    t_ns: np.ndarray | None = None,
    frame: str = "body",
) -> Calibration:
    """Attitude-dependent calibration: robust linear least squares of all 12 parameters.

    ``b_ref_body_nT`` (N, 3): reference field in the body frame (the modelled field rotated by
    the smoothed attitude), rotated into the sensor frame with the prior's
    ``sensor_to_body`` (``frame="sensor"`` when already there).  Model
    ``b_ref_sensor = G raw + h`` (linear, thesis eq. 7.1 with ``h = -G o``), solved per axis by
    IRLS (Huber then Tukey on the vector residual norm) with the prior as regulariser;
    uncertainties as in :func:`calibrate_scalar` (correlation-time inflation).
    """
    from .rotations import quat_rotate, quat_conj  # local: keeps import order simple

    opt = options or CalibrationOptions()
    prior = prior or Magnetometer()
    raw, ref, w, t_s, ok = _check_inputs(mag_raw, b_ref_body_nT, weights, t_ns, "b_ref_body_nT", (3,))
    if frame == "body":
        q = np.broadcast_to(quat_conj(prior.sensor_to_body[None, :]), (ref.shape[0], 4))
        ref = quat_rotate(q, ref)
    elif frame != "sensor":
        raise InputError(f"frame = {frame!r}; use 'body' or 'sensor'")
    sel = np.flatnonzero(w > 0)
    if sel.size < opt.min_samples:
        raise InputError(f"only {sel.size} usable samples for the vector calibration (need >= {opt.min_samples})")
    sel = sel[_decimate(sel.size, opt.max_samples)]
    raw_u, ref_u, w_u, t_u = raw[sel], ref[sel], w[sel] / np.max(w[sel]), t_s[sel]
    g0, o0 = prior.gain, prior.offset
    col0 = np.linalg.norm(g0, axis=0)
    scale0 = float(np.mean(col0))
    # unknowns per axis i: [G_i0, G_i1, G_i2, h_i]; prior h0 = -G0 o0
    h0 = -g0 @ o0
    sig_g = scale0 * max(opt.prior_gain_sigma_rel, math.radians(opt.prior_nonorth_sigma_deg))
    sig_h = opt.prior_offset_sigma_nT + np.abs(o0) @ np.full(3, sig_g)  # nT
    a = np.column_stack([raw_u, np.ones(raw_u.shape[0])])
    x0 = np.column_stack([g0, h0])                      # (3, 4)
    psig = np.array([sig_g, sig_g, sig_g, sig_h])
    pinv = 1.0 / psig ** 2
    before = ref_u - apply_calibration(prior, raw_u)
    rms_before = float(np.sqrt(np.average(np.sum(before ** 2, axis=1), weights=w_u)))
    x = x0.copy()
    res = before
    sigma = _mad_sigma(np.linalg.norm(res, axis=1), w_u) or 1.0
    f_infl, dt = correlation_inflation(np.linalg.norm(res, axis=1), t_u, opt.ref_error_corr_time_s)
    schedule = ["huber"] * 5 + ([opt.loss] * opt.max_iter if opt.loss != "l2" else ["l2"])
    it = 0
    for it, loss in enumerate(schedule, 1):
        rn = np.linalg.norm(res, axis=1) / np.sqrt(3.0)
        wr = _robust_weights(rn / sigma, loss, opt.huber_k if loss == "huber" else opt.tukey_c)
        wt = w_u * wr
        s2f = sigma ** 2 * f_infl
        h = (a.T * wt) @ a / s2f + np.diag(pinv)
        rhs = (a.T * wt) @ ref_u / s2f + (pinv[:, None] * x0.T)
        x_new = _spd_solve(h, rhs).T
        step = np.max(np.abs(x_new - x) / psig[None, :])
        x = x_new
        res = ref_u - a @ x.T
        s_new = _mad_sigma(np.linalg.norm(res, axis=1) / np.sqrt(3.0), w_u)
        if s_new > 0:
            sigma = s_new
        if step < opt.tol and it > 5:
            break
    rn = np.linalg.norm(res, axis=1) / np.sqrt(3.0)
    wt = w_u * _robust_weights(rn / sigma, schedule[min(it, len(schedule)) - 1], opt.tukey_c)
    used = wt > 0
    s_w = float(np.sqrt(np.sum(wt[:, None] * res ** 2) / (3 * max(np.sum(wt), 1e-300))))
    f_infl, dt = correlation_inflation(rn[used], t_u[used], opt.ref_error_corr_time_s)
    info = (a.T * wt) @ a / (s_w ** 2 * f_infl)
    cov4 = np.linalg.inv(info + np.diag(pinv))         # same for each axis (same design)
    gain = x[:, :3].copy()
    hvec = x[:, 3].copy()
    ginv = np.linalg.inv(gain)
    offset = -ginv @ hvec
    # parameter vector [G (9, row-major), h (3)], block-diagonal covariance (axis-independent)
    cov = np.zeros((12, 12))
    for i in range(3):
        idx = [3 * i, 3 * i + 1, 3 * i + 2, 9 + i]
        cov[np.ix_(idx, idx)] = cov4

    def derived(v):
        gg = v[:9].reshape(3, 3)
        s, n = physical_parameters(gg)
        return np.concatenate([-np.linalg.solve(gg, v[9:]), s, n])

    v = np.concatenate([gain.ravel(), hvec])
    jd = np.zeros((9, 12))
    for k in range(12):
        hh = 1e-7 * max(abs(v[k]), 1.0)
        dv = np.zeros(12)
        dv[k] = hh
        jd[:, k] = (derived(v + dv) - derived(v - dv)) / (2 * hh)
    dsig = np.sqrt(np.diag(jd @ cov @ jd.T))
    scale, nonorth = physical_parameters(gain)
    warnings: list[str] = []
    ratio = np.sqrt(np.diag(cov4)) / psig
    observable = tuple(bool(r < opt.unobservable_ratio) for r in np.tile(ratio[:3], 3)) + tuple(
        bool(ratio[3] < opt.unobservable_ratio) for _ in range(3))
    if not all(observable):
        warnings.append("some gain/offset terms are not observable from the vector residuals with this geometry; "
                        "held near the prior")
    n_rej = int(np.count_nonzero(~used))
    if n_rej:
        warnings.append(f"{n_rej} of {w_u.size} samples rejected by the robust loss")
    return Calibration(
        gain=gain, offset=offset, offset_sigma=dsig[:3], gain_sigma=np.sqrt(np.diag(cov)[:9]).reshape(3, 3),
        scale_nT_per_unit=scale, scale_sigma=dsig[3:6], nonorth_deg=nonorth, nonorth_sigma_deg=dsig[6:9],
        residual_rms_before_nT=rms_before,
        residual_rms_after_nT=float(np.sqrt(np.average(np.sum(res ** 2, axis=1), weights=w_u))),
        n_used=int(used.sum()), n_effective=float(used.sum() / f_infl), kind="vector", warnings=tuple(warnings),
        covariance=cov, param_names=tuple(f"G_{i}{j}" for i in "xyz" for j in "xyz") + ("h_x", "h_y", "h_z"),
        observable=observable, robust_sigma_nT=sigma, inflation=f_infl, iterations=it,
    )


# ------------------------------------------------------------------ spin-plane alignment


@dataclass(frozen=True)
class SpinAlignment:
    """Spin-plane alignment of a spinner's magnetometer (thesis 7.2.1).

    ``spin_period_s``; ``spin_axis_sensor`` (3,) unit vector of the spin axis in the sensor
    frame (sign: along +z); ``z_tilt_deg`` angle of the sensor z axis from the spin axis;
    ``xy_angle_deg`` angle between the x and y axes from the x/y phase lag (90 = orthogonal);
    ``n_windows`` windows used; ``rotation`` (3, 3) sensor -> spin-aligned frame (z along the
    spin axis, x in the plane of sensor x and the spin axis).
    """

    spin_period_s: float
    spin_axis_sensor: np.ndarray
    z_tilt_deg: float
    xy_angle_deg: float
    xy_angle_sigma_deg: float
    n_windows: int
    rotation: np.ndarray
    axis_sigma_deg: float = float("nan")

    def to_dict(self) -> dict[str, Any]:
        return {"spin_period_s": self.spin_period_s, "spin_axis_sensor": self.spin_axis_sensor.tolist(),
                "z_tilt_deg": self.z_tilt_deg, "xy_angle_deg": self.xy_angle_deg,
                "xy_angle_sigma_deg": self.xy_angle_sigma_deg, "n_windows": self.n_windows,
                "axis_sigma_deg": self.axis_sigma_deg}


def spin_plane_alignment(t_ns: np.ndarray, b_sensor_nT: np.ndarray, spins_per_window: float = 4.0,
                         usable: np.ndarray | None = None) -> SpinAlignment:
    """Thesis 7.2.1 alignment from the calibrated field of a spinner.

    Spin rate from the spectrum of ``b_x + i b_y``; then, over windows of ``spins_per_window``
    spins, least-squares fits ``b = a0 + a1 t + (c0 + c1 t) cos(w t) + (d0 + d1 t) sin(w t)`` of
    x and y (shifted baseline, linearly varying envelope).  The x-y phase lag gives the angle
    between the x and y axes; the spin-averaged field (baselines of x, y over the mean z) is
    along the spin axis, giving the inclination of z from it.  Medians over windows.
    """
    t = (np.asarray(t_ns, np.int64) - np.asarray(t_ns)[0]) * 1e-9
    b = np.asarray(b_sensor_nT, float)
    ok = np.all(np.isfinite(b), axis=1) if usable is None else (np.asarray(usable, bool) & np.all(np.isfinite(b), 1))
    t, b = t[ok], b[ok]
    if t.size < 64:
        raise InputError("spin-plane alignment needs at least 64 usable samples")
    dt = float(np.median(np.diff(t)))
    grid = np.arange(t[0], t[-1], dt)
    zc = np.interp(grid, t, b[:, 0]) + 1j * np.interp(grid, t, b[:, 1])
    zc = zc - zc.mean()
    nfft = 1 << int(math.ceil(math.log2(zc.size * 4)))
    spec = np.abs(np.fft.fft(zc * np.hanning(zc.size), nfft))
    freqs = np.fft.fftfreq(nfft, dt)
    spec[0] = 0
    k = int(np.argmax(spec))
    if 0 < k < nfft - 1:  # parabolic peak interpolation
        y0, y1, y2 = spec[k - 1], spec[k], spec[(k + 1) % nfft]
        k = k + 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)
    f_spin = float(np.interp(k, np.arange(nfft), np.fft.fftfreq(nfft, dt))) if k < nfft / 2 else float(k - nfft) / (nfft * dt)
    w = 2 * np.pi * abs(f_spin)
    if w * (t[-1] - t[0]) < 4 * np.pi:
        raise InputError("fewer than two spins in the data: no spin-plane alignment possible")
    win = spins_per_window * 2 * np.pi / w
    edges = np.arange(t[0], t[-1] + 1e-9, win)
    lags, axes = [], []
    for lo in edges[:-1]:
        m = (t >= lo) & (t < lo + win)
        if m.sum() < 16:
            continue
        tt = t[m] - (lo + 0.5 * win)
        c, s = np.cos(w * t[m]), np.sin(w * t[m])
        a = np.column_stack([np.ones_like(tt), tt, c, tt * c, s, tt * s])
        cx, *_ = np.linalg.lstsq(a, b[m, 0], rcond=None)
        cy, *_ = np.linalg.lstsq(a, b[m, 1], rcond=None)
        phx = math.atan2(-cx[4], cx[2])
        phy = math.atan2(-cy[4], cy[2])
        lag = (phy - phx + np.pi) % (2 * np.pi) - np.pi
        lags.append(abs(math.degrees(lag)))
        axes.append([cx[0], cy[0], float(np.mean(b[m, 2]))])
    if not lags:
        raise InputError("no window with enough samples for the spin-plane fit")
    lags = np.array(lags)
    ax = np.array(axes)
    ax = ax * np.sign(ax[:, 2:3] + 1e-300)
    ax = ax / np.linalg.norm(ax, axis=1, keepdims=True)
    s_axis = np.median(ax, axis=0)
    s_axis /= np.linalg.norm(s_axis)
    # 1-sigma of that direction: the windows' scatter perpendicular to it (robust), per window over sqrt(n)
    dev = ax - (ax @ s_axis)[:, None] * s_axis[None, :]
    axis_sig = (math.degrees(1.2533 * 1.4826 * float(np.median(np.linalg.norm(dev, axis=1))) / math.sqrt(len(ax)))
                if len(ax) > 1 else float("nan"))
    z_tilt = math.degrees(math.acos(np.clip(s_axis[2], -1, 1)))
    ez = s_axis
    ex = np.array([1.0, 0, 0]) - ez[0] * ez
    ex /= np.linalg.norm(ex)
    ey = np.cross(ez, ex)
    xy = float(np.median(lags))
    xy_sig = float(1.2533 * 1.4826 * np.median(np.abs(lags - xy)) / math.sqrt(len(lags))) if len(lags) > 1 else float("nan")
    return SpinAlignment(spin_period_s=float(1.0 / abs(f_spin)), spin_axis_sensor=s_axis, z_tilt_deg=z_tilt,
                         xy_angle_deg=xy, xy_angle_sigma_deg=xy_sig, n_windows=len(lags),
                         rotation=np.vstack([ex, ey, ez]), axis_sigma_deg=axis_sig)


@dataclass(frozen=True)
class SpinAxisCorrection:
    """Small rotation of the body-frame field that puts the measured spin axis on the body's
    principal spin axis.  ``q_xyzw (4,)`` the correction (scalar last; ``R(q) @ b_body_nominal``);
    ``spin_axis_body (3,)`` the measured spin axis in the nominal body frame; ``tilt_deg`` its angle
    from the principal axis; ``alignment`` the :class:`SpinAlignment` (in the body frame with its
    axes ordered so the spin axis is the third)."""

    q_xyzw: np.ndarray
    spin_axis_body: np.ndarray
    tilt_deg: float
    alignment: SpinAlignment

    def to_dict(self) -> dict[str, Any]:
        return {"q_xyzw": self.q_xyzw.tolist(), "spin_axis_body": self.spin_axis_body.tolist(),
                "tilt_deg": self.tilt_deg, "axis_sigma_deg": self.alignment.axis_sigma_deg,
                "n_windows": self.alignment.n_windows}


def spin_axis_correction(t_ns: np.ndarray, b_body_nT: np.ndarray, spin_axis: int,
                         usable: np.ndarray | None = None) -> SpinAxisCorrection:
    """The mounting tilt a spinner's own data show (thesis 7.2.1), as a body-frame rotation.

    ``b_body_nT (N, 3)`` calibrated field in the nominal body frame; ``spin_axis`` the index of the
    principal spin axis (the largest moment).  The field measured on a spinner rotates about the
    spin axis; its spin average lies along it (:func:`spin_plane_alignment`, run with the body axes
    reordered so that ``spin_axis`` comes last).  A magnetometer mounted 0.5 deg off its nominal
    orientation shows the spin axis 0.5 deg from the principal axis, which the rigid-body model
    cannot follow (a coning at the spin rate: 260 nT of innovation at 30,000 nT).  The correction
    is the smallest rotation taking the measured axis onto the principal one; the mounting error
    about the spin axis stays unobservable (a constant phase)."""
    if spin_axis not in (0, 1, 2):
        raise InputError(f"spin_axis must be 0, 1 or 2, got {spin_axis!r}")
    order = [(spin_axis + 1) % 3, (spin_axis + 2) % 3, spin_axis]
    sa = spin_plane_alignment(t_ns, np.asarray(b_body_nT, float)[:, order], usable=usable)
    s = np.empty(3)
    s[order] = sa.spin_axis_sensor
    e = np.zeros(3)
    e[spin_axis] = 1.0
    axis = np.cross(s, e)
    sin_a, cos_a = float(np.linalg.norm(axis)), float(np.clip(s @ e, -1.0, 1.0))
    ang = math.atan2(sin_a, cos_a)
    q = np.array([0.0, 0.0, 0.0, 1.0]) if sin_a < 1e-15 else \
        np.concatenate([axis / sin_a * math.sin(0.5 * ang), [math.cos(0.5 * ang)]])
    return SpinAxisCorrection(q_xyzw=q, spin_axis_body=s, tilt_deg=math.degrees(ang), alignment=sa)



@dataclass(frozen=True)
class SpinAxisOffset:
    """Result of :func:`spin_axis_offset_fit`: ``error_nT`` the constant error of the calibrated
    spin-axis field component (body frame, nT; subtract it to correct), ``sigma_nT`` its 1-sigma
    with the residuals' correlation, ``tilt_rad (2,)`` the constant tilt fitted with it, ``rms_nT``
    the robust residual RMS, ``n_used`` samples with a non-zero weight."""

    error_nT: float
    sigma_nT: float
    tilt_rad: np.ndarray
    rms_nT: float
    n_used: int


def spin_axis_offset_fit(t_ns: np.ndarray, b_spin_nT: np.ndarray, axis_gcrs: np.ndarray,
                         b_ref_gcrs_nT: np.ndarray, weights: np.ndarray, ref_sigma_nT: float, ref_tau_s: float,
                         huber_k: float = 1.5, n_iter: int = 10) -> SpinAxisOffset | None:
    """Constant error of a spinner's calibrated spin-axis field component, fitted jointly with a
    constant tilt of the spin axis, from that component alone.

    ``b_spin_nT (N,)`` the calibrated field along the body spin axis; ``axis_gcrs (N,3)`` unit
    spin axis in GCRS from an estimate; ``b_ref_gcrs_nT (N,3)``; ``weights (N,)`` (0: not used).
    Model: ``b_spin - B_ref . a = B_ref . (u e1 + v e2) + d`` with ``e1, e2`` perpendicular to the
    mean axis; ``d`` the error (nT), ``u, v`` (rad) a tilt the estimate's axis may carry.  The
    magnitude fit cannot see ``d`` where the field's spin-axis component varies little (thesis
    7.2.1), and an attitude-dependent fit that takes the whole estimated attitude gets back the
    offset the estimate's tilt absorbed; this one frees the tilt, so only a spin-axis field error
    constant over the pass stays degenerate with ``d``.  Huber IRLS on the MAD sigma.  The sigma of
    ``d`` is parametric (:func:`correlated_score_covariance`): the post-fit residual as white noise
    plus a reference error of ``ref_sigma_nT`` with correlation time ``ref_tau_s`` (the estimator's
    field-error states), because the fit absorbs the slow part of that error (it is what biases
    ``d``) and the residual alone would not show it.  None with fewer than 10 weighted samples or a
    singular design."""
    y_in = np.asarray(b_spin_nT, float)
    n = y_in.shape[0] if y_in.ndim == 1 else -1
    for name, arr, shape in (("b_spin_nT", y_in, (n,)), ("axis_gcrs", axis_gcrs, (n, 3)),
                             ("b_ref_gcrs_nT", b_ref_gcrs_nT, (n, 3)), ("weights", weights, (n,)),
                             ("t_ns", t_ns, (n,))):
        if n < 0 or np.shape(arr) != shape:
            raise InputError(f"spin_axis_offset_fit: {name} must have shape {shape if n >= 0 else '(N,)'}, "
                             f"got {np.shape(arr)}")
    if not (ref_sigma_nT >= 0 and ref_tau_s > 0):
        raise InputError(f"spin_axis_offset_fit: ref_sigma_nT = {ref_sigma_nT} must be >= 0 and ref_tau_s = "
                         f"{ref_tau_s} > 0")
    t_s = (np.asarray(t_ns, np.int64) - int(np.asarray(t_ns)[0])) * 1e-9
    a = np.asarray(axis_gcrs, float)
    bref = np.asarray(b_ref_gcrs_nT, float)
    y0 = y_in - np.einsum("ij,ij->i", bref, a)
    w0 = np.asarray(weights, float) * np.all(np.isfinite(bref), axis=1) * np.isfinite(y0) \
        * np.all(np.isfinite(a), axis=1)
    sel = w0 > 0
    if np.count_nonzero(sel) < 10:
        return None
    h0 = a[sel].mean(axis=0)
    h0 /= np.linalg.norm(h0)
    e1 = np.cross(h0, np.eye(3)[int(np.argmin(np.abs(h0)))])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(h0, e1)
    A = np.column_stack([bref[sel] @ e1, bref[sel] @ e2, np.ones(np.count_nonzero(sel))])
    y, wp, ts = y0[sel], w0[sel], t_s[sel]
    wr = np.ones_like(y)
    sigma = 1.0
    for _ in range(n_iter):
        ww = wp * wr
        h = (A.T * ww) @ A
        dn = np.sqrt(np.abs(np.diag(h)))
        if not np.all(np.isfinite(h)) or not np.all(dn > 0) or np.linalg.cond(h / np.outer(dn, dn)) > 1e12:
            return None  # (conditioning of the column-scaled design: the columns are nT and 1)
        x = np.linalg.solve(h, (A.T * ww) @ y)
        r = y - A @ x
        sigma = _mad_sigma(r, wp) or 1.0
        wr = _robust_weights(r / sigma, "huber", huber_k)
    ww = wp * wr
    used = ww > 0
    s_w = float(np.sqrt(np.sum(ww * r ** 2) / max(np.sum(ww), 1e-300)))
    dt = float(np.median(np.diff(ts))) if ts.size > 1 else 1.0
    hinv = np.linalg.inv((A.T * ww) @ A)
    score = correlated_score_covariance(A * ww[:, None], max(dt, 1e-9), s_w, ref_sigma_nT, ref_tau_s)
    cov = hinv @ score @ hinv
    return SpinAxisOffset(error_nT=float(x[2]), sigma_nT=float(np.sqrt(cov[2, 2])), tilt_rad=x[:2].copy(),
                          rms_nT=s_w, n_used=int(np.count_nonzero(used)))

__all__ = ["CalibrationOptions", "Calibration", "calibrate_scalar", "calibrate_vector", "apply_calibration",
           "physical_parameters", "magnetic_latitude_weights", "correlation_inflation", "spin_plane_alignment",
           "spin_axis_correction", "SpinAxisCorrection", "spin_axis_offset_fit", "SpinAxisOffset",
           "SpinAlignment", "PARAM_NAMES"]


