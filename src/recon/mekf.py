"""Forward multiplicative quaternion EKF (Bak 1999 ch. 4.6-4.7, 7.3; Lefferts, Markley &
Shuster 1982) and the array-level estimator entry point :func:`estimate`.

Full state: ``q_gcrs_from_body``, body angular momentum ``h`` (``w = h / I``), spin-axis inertia
``J`` and its rate ``r``, field-model error ``e`` (GCRS, nT, first-order Gauss-Markov) and a residual dipole ``m``
(body, A m^2).  Error state and dynamics: :mod:`recon.dynamics`.

Measurement (thesis eq. 4.88): ``z = R(q)^T (b_ref + e) + v``, ``v`` white with variance
``noise_nT^2 + ref_white_nT^2``; linearised ``H = [[zhat x], 0, 0, R^T, 0]``; the three
components are processed as sequential scalars (valid because ``R`` is isotropic) with the
Joseph-form covariance update evaluated in ``O(n^2)`` per scalar as ``P - K v^T - v K^T + s K K^T``
(``v = P h``, ``s = h^T P h + R``; algebraically ``(I - K h^T) P (I - K h^T)^T + R K K^T`` for
any gain).
After each sample the error state is folded into the full state multiplicatively
(``q <- q ⊗ exp(dtheta/2)``) and reset to zero.

Disturbance handling (thesis 7.7): the CUSUM of :mod:`recon.detect` on the innovations
normalised by the filter's predicted innovation variance plus a per-axis gate; while either
fires, the sample is not used (flagged disturbed).  With ``DetectorOptions.deweight`` ("auto": spinners)
a sample inside a CUSUM alarm still updates the state with the H1 variance
``R + max(s1^2, r^2)`` instead of none, so a spinner whose inertia was just reset at an eclipse
transition, or a pointer's yaw, stays locked through a minutes-long auroral crossing (measured:
without it the freja seed-1 pass lost the spin phase for good); gated single samples, and
everything with ``deweight="off"`` (thesis 7.7), propagate on the dynamics alone.  With
``DetectorOptions.deweight_sheet`` (default "on") that update is made in the frame of the current
sheet: a field-aligned current sheet elongated along the auroral oval perturbs the field along
geomagnetic east perpendicular to B (Iijima & Potemra 1976; thesis figs. 7.4-7.7), so the H1
variance goes on that component, and the north component keeps ``R`` plus robust terms (its
own innovation squared, a fraction of the east one) until its own running normalised innovation
says the perturbation is not along east, when it gets the H1 variance too.

Eclipse-synchronised inertia model (thesis 7.3.1): at each eclipse entry/exit the spin-axis
inertia variance is increased by ``inertia_reset_sigma_kgm2^2`` (a new random constant), so the
filter, and the smoother through ``P-``, estimate a new constant after each transition.  The
temperature change behind it is a thermal lag, so a spinner's inertia also keeps moving for a
while (``inertia_window_s``): that drift is carried by the inertia's rate ``r`` (``dJ/dt = r``,
``r`` first-order Gauss-Markov with ``inertia_rate_tau_s``, reset at the transition and driven
through the window), so that ``J`` moves smoothly.  A random walk of ``J`` itself (the model until
the twenty-sixth session) lets a spinner's phase follow a field-aligned current that rises within
tens of seconds through the inertia, and the CUSUM never sees it (docs/validation.md).

:func:`run_forward` is compiled with numba; :func:`run_forward_reference` is the same algorithm in
readable numpy (the tests compare them to 1e-9).

:func:`estimate` around the filter: a bank of initial hypotheses (:mod:`recon.init`) scored by
innovation likelihood tempered for correlated errors (:func:`hypothesis_weights`); a pass that
starts inside the auroral zone is started where it leaves the zone, filtered and smoothed forward
to the end, then backward in time from the smoothed state there to the start (rigid-body
dynamics are time-reversible: the same filter on reversed samples with the rates negated); a
second pass excludes anomalies found against the smoothed attitude; and the reported attitude
covariance adds what the filter does not carry -- the spread of hypotheses the data cannot tell
apart (a Gaussian-mixture second moment about the chosen one) and the calibration offset
directions the field magnitude left poorly determined (consider analysis by central
differences, Bierman 1977 ch. VIII).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace

import numba
import numpy as np

from . import detect as _detect
from .detect import DetectorOptions
from .dynamics import (
    Layout,
    make_layout,
    nb_dcm,
    nb_discretise,
    nb_error_jacobian,
    nb_error_jacobian_into,
    nb_inertia_torque_psd,
    nb_n_substeps,
    nb_process_noise_diag,
    nb_propagate_state,
    nb_propagate_state_into,
    nb_quat_mul,
    nb_quat_times_exp,
    nb_rotvec_quat,
    _inertia_torque_psd3,
)
from .errors import ConvergenceError, InputError, MemoryBudgetError
from .field import dip_latitude_deg
from .sysmem import available_memory_bytes, populate_async
from .rotations_nb import nb_dcm_elems
from .rotations import quat_conj, quat_multiply, quat_positive, quat_rotate, quat_to_rotvec, rotvec_to_quat

log = logging.getLogger(__name__)

__all__ = ["EstimatorOptions", "ForwardPass", "Estimate", "run_forward", "run_forward_reference", "estimate"]


@dataclass(frozen=True)
class EstimatorOptions:
    """``[estimator]`` section of the mission file.  Defaults follow thesis tables 5.x / 7.2 where
    they exist and are otherwise physical orders of magnitude for a LEO micro/small satellite."""

    # process noise (continuous PSDs, thesis 5.4.2)
    att_noise_rad_rtHz: float = 1e-6          # small stabilising noise on attitude
    torque_noise_Nm_rtHz: float = -1.0        # unmodelled input torques; < 0: auto (spinner 1e-4,
                                              # gravity_gradient 7e-5, else 1e-5)
    boom_torque_noise_Nm_rtHz: float = -1.0   # the same about the smallest-moment (boom) axis; < 0: auto
                                              # (gravity_gradient 2e-5: drag on a centre of pressure along the
                                              # boom has no arm about it; others = torque_noise_Nm_rtHz)
    boom_torque_after_s: float = -1.0         # ... used from this long after the filter's start (before it
                                              # torque_noise_Nm_rtHz, while the start converges); < 0: auto
                                              # (gravity_gradient 3000 s, others 0)
    inertia_noise_kgm2_rtHz: float = 0.0      # random-constant inertia (thesis eq. 7.7)
    inertia_rel_sigma: float = 0.02           # 1-sigma relative error of the nominal principal moments,
                                              # mapped to torque noise (thesis 5.4.2)
    inertia_noise_corr_s: float = 300.0       # correlation time of that torque error (~ libration 1/2n)
    aero_torque_sigma_Nm: float = -1.0        # slow unmodelled torque perpendicular to the boom (drag on a
                                              # centre-of-pressure offset along it, thesis 5.4.1); < 0: auto
                                              # = 0 (3e-6 on the orsted passes: honesty +0.05, yaw 30 % worse)
    aero_torque_corr_s: float = 1500.0        # its correlation time (a quarter orbit: day/night density)
    auroral_field_sigma_nT: float = -1.0      # extra field-error sigma inside the auroral zone; < 0: auto
                                              # (gravity_gradient 100: its yaw cannot tell FAC from attitude
                                              # there; spinners 0: keeps the CUSUM sharp for detection)
    auroral_maglat_deg: tuple[float, float] = (60.0, 80.0)  # |magnetic latitude| range of that zone
    initial_auroral_sigma_nT: float = 200.0   # extra field-error sigma while a pass that starts in the auroral
                                              # zone is still in it (see initial_auroral_variance_nT2)
    outage_att_noise_rad_rtHz: float = -1.0   # extra attitude noise while data are rejected; < 0: auto
                                              # (spinner 0: momentum carries it; else 5e-3)
    # measurement
    ref_white_nT: float = 3.0                 # white part of the reference-field error (added to noise_nT)
    ref_white_rate_hz: float = 1.0            # ... independent from sample to sample up to this rate; above
                                              # it R carries ref_white^2 * rate / ref_white_rate_hz (a fixed
                                              # PSD: more samples per second add no information about it)
    linearisation_variance: float = 1.0       # scale of the second-order term added to R while the attitude is
                                              # uncertain (Gaussian second-order filter, see
                                              # :func:`linearisation_variance_nT2`); 0: plain EKF
    linearisation_cap_deg: float = 2.0        # the term is capped at its isotropic value for this sigma: the
                                              # expansion is no guide for a start tens of degrees off, and an
                                              # uncapped term there (orsted's 20 deg hypotheses) slows the first
                                              # updates so much that the bank picks a wrong yaw (orsted seed 9:
                                              # 21 deg off uncapped or capped at 5 deg, 1.6 deg capped at 2)
    # states
    inertia_state: str = "auto"               # "auto" (spinners; pointers without resets) | "on" | "off"
    field_error_states: bool = True           # first-order Gauss-Markov field-model error (GCRS)
    field_error_sigma_nT: float = 30.0        # its steady-state sigma
    field_error_tau_s: float = 300.0          # its correlation time
    dipole_states: str = "auto"               # "auto" (gravity_gradient) | "on" | "off"
    dipole_sigma_Am2: float = 0.7             # prior sigma of the residual dipole (0.5 lost orsted seed 26's yaw
                                              # to the dipole's spin-up of the boom axis after the start: 44 deg;
                                              # 0.7: 0.86 deg, seeds 21-30 all <= 1.3 deg, 20-seed pooled
                                              # 1.41 -> 1.38 deg, seed 1 yaw 1.90 -> 2.14)
    dipole_noise_Am2_rtHz: float = 0.0
    gravity_gradient: bool = True
    # initial uncertainty / eclipse resets
    inertia_sigma_kgm2: float = 5.0           # prior sigma of the spin-axis inertia
    inertia_reset_sigma_kgm2: float = 5.0     # added at each eclipse transition (thesis 7.3.1)
    eclipse_resets: bool = True
    inertia_window_s: float = 1800.0          # after a transition J also random-walks this long (thermal lag), its
                                              # variance over the window the reset's. 900 s until the twenty-fifth
                                              # session: with the simulated boom's thermal lag 200-800 s instead of
                                              # 90 s (freja 12 x 1800 s) the inertia kept changing after the walk
                                              # ended and 5 of 12 passes were 1-38 deg off (76-96 % within 3 sigma);
                                              # 1800 s: median 0.065-0.097 deg, all 100 % (validation.md)
    inertia_rate_state: bool = True           # the spin-axis inertia's rate as a state (dJ/dt = r, r a first-order
                                              # Gauss-Markov process: a thermal lag), so that J moves smoothly and
                                              # cannot follow a field-aligned current within seconds. Off until the
                                              # twenty-sixth session (J itself random-walked): freja December 12Z
                                              # 12 x 1800 s detected 86.5 -> 95.7 %, June 91.1 -> 99.8 % (validation.md)
    inertia_rate_tau_s: float = 150.0         # its correlation time (the lag's time constant; the simulated boom
                                              # has two cascaded 90 s lags)
    inertia_rate_reset_sigma_kgm2: float = 5.0  # the rate's reset at a transition, as the J change it makes
                                              # over tau_r (r sigma = this / tau_r)
    inertia_rate_prior_sigma_kgm2: float = 0.0  # ... its prior at a start outside such a window (0.1 over 300 s: freja
                                              # 1800 s seed 7 0.13 -> 0.24 deg, the phase drifting through a 500 s current)
    inertia_gap_walk_s: float = 300.0         # with the rate state: for this long after a data gap (detector
                                              # gap_reset_s) the walk drives J itself, as without it (freja seed 5,
                                              # 600 s, a 60 s hole 80 s after an eclipse exit: 0.97 deg with the
                                              # rate alone, the phase 13 deg off after the hole)
    smoother_transition_cut: bool = True      # the smoother does not carry momentum and inertia back across
                                              # an eclipse transition (recon.smoother.cut_masks): freja 1800 s
                                              # seed 10 without currents 0.178 -> 0.099 deg, 92 -> 100 % within
                                              # 3 sigma
    att_sigma0_deg: float = 0.0               # 0: take it from the initialiser / prior
    rate_sigma0_rad_s: float = 0.0            # 0: take it from the initialiser / prior
    # integration
    max_rot_per_substep_rad: float = 0.1
    max_substep_s: float = 10.0
    # initialisation
    init_window_s: float = 600.0              # data window the initialiser and the hypothesis bank use
    init_hypotheses: bool = True              # score initial hypotheses by innovation likelihood
    quiet_start: bool = True                  # a pass that starts in the auroral zone: start the filter where it
                                              # leaves the zone and run backward in time from there to the start
    restart_quiet_s: float = -1.0             # recon run, after a reported divergence (a forced resume, or persistent
                                              # innovation inconsistency): also start the filter afresh where the first
                                              # quiet stretch this long after it begins, and keep the run that fits
                                              # the whole pass better (auto: gravity_gradient 1200 s, others 600 s;
                                              # 0: off; recon.pipeline.restart_after_divergence)
    transverse_inertia_fit: str = "auto"      # recon run: fit a spinner's two transverse moments to its nutation
                                              # after the first estimate (recon.inertia_fit) and estimate the pass
                                              # again with them when the shift is significant; "auto"/"on":
                                              # spinners, "off". The mission's moments 0.65-1.95 % off cost freja
                                              # 1800 s seeds 3/7/9 0.32/0.14/0.19 deg (0.06/0.09/0.15 fitted)
    transverse_inertia_significance: float = 3.0  # ... the least |shift| / formal sigma to re-estimate with it
    inertia_recentre: str = "auto"            # recon run: when a random-constant inertia state (a pointer's, no
                                              # eclipse resets) moved its moment by at least inertia_recentre_full_sigma
                                              # prior sigmas, estimate the pass again with the mission's moment
                                              # replaced by the estimate (recon.pipeline.estimate_with_inertia_recentred;
                                              # from inertia_recentre_sigma, in the second iteration);
                                              # "auto"/"on": such states, "off". orsted seed 15 with the transverse
                                              # moments 4 % off: 3.89 -> 0.34 deg (nominal 0.34)
    inertia_recentre_sigma: float = 0.5       # ... the least |shift| / inertia_sigma_kgm2 to re-centre it in the
                                              # re-estimate after the calibration refinement
    inertia_recentre_full_sigma: float = 2.0  # ... and to estimate the pass again with it at once (a whole
                                              # re-estimate: 2.6 s of the one-day orsted run)
    best_state_restart: str = "auto"          # recon run: when the re-estimate after the calibration refinement fits
                                              # the body field no better than best_state_residual_ratio times the
                                              # scalar calibration's residual, estimate the pass again also from the
                                              # first estimate's best-determined sample (forward to the end, backward
                                              # to the start) and keep it if it fits best_state_gain times better;
                                              # "auto": gravity_gradient, "on", "off" (orsted seed 56: 5.72 -> 0.26 deg;
                                              # recon.pipeline.best_determined_index)
    best_state_residual_ratio: float = 0.95
    best_state_gain: float = 0.95
    second_iteration: str = "auto"            # recon run: "on" re-estimates the pass once from the first estimate's
                                              # smoothed state at its start also when the calibration refinement
                                              # changes nothing (it always does when it adopts new offsets) and
                                              # keeps it on the same residual test; "off"; "auto" (gravity_gradient
                                              # and spinner on: the start of a pass converges again from the
                                              # smoothed state, orsted seed 37 4.1 -> 0.6 deg; "free" off)
    pointer_start_field_deg: float = 20.0     # gravity_gradient: ... and also where the field is at least this far
                                              # from the vertical (the boom-up/down TRIAD yaw is ill-conditioned
                                              # near the pole; orsted seed 25 started 60 deg off in yaw)
    pointer_yaw_hypotheses: int = 8           # gravity_gradient: yaws per boom sign in the initial bank
                                              # (recon.init.hypotheses), 1 = the TRIAD yaw only
    pointer_tilt_sigma_deg: float = 10.0      # ... the boom tilt (libration) that sets their prior about the
                                              # TRIAD yaw
    hypothesis_corr_s: float = 60.0           # correlation time of the innovation errors (field-model error,
                                              # unflagged disturbances) that tempers the hypothesis likelihood:
                                              # the bank's weights count one independent innovation per axis
                                              # per this many seconds, not one per sample
    consider_h1: bool = True                  # consider runs process what the estimate did not take at full
                                              # weight as it did (H1 updates) instead of leaving it out
    field_error_mixture: bool = True          # the mixture term's weights also score each alternative's smoothed
                                              # field error against its prior (field_error_excess; spinners: runs
                                              # of every hypothesis in full; not a pointer's decimated yaw bank)
    hypothesis_min_weight: float = 0.01       # alternatives above this posterior weight are run to the end and
                                              # their spread added to the reported covariance (mixture)
    auroral_consider_nT: float = -1.0         # undetected field-aligned current amplitude in the auroral zone
                                              # propagated into the reported covariance; < 0: auto
                                              # (gravity_gradient and spinner 300, else 0)
    consider_bias_min_nT: float = 3.0         # calibration offset directions with a 1-sigma above this (field
                                              # equivalent) are propagated into the attitude covariance
                                              # (consider analysis by central differences)
    mounting_sigma_deg: float = 0.0           # 1-sigma per axis of the magnetometer mounting (the mission's
                                              # sensor_to_body) the user knows: a constant rotation of the body
                                              # frame no magnetometer-only estimate sees, added to the reported
                                              # covariance (a spinner: about the spin axis only, its tilt is
                                              # measured by the calibration's spin-axis correction)
    field_error_adapt: float = -1.0           # > 0: a pass whose residuals outside the auroral zone have an RMS
                                              # per axis r with this * r > field_error_adapt_margin *
                                              # field_error_sigma_nT is re-estimated with field_error_sigma_nT =
                                              # this * r (adapt_field_error_sigma); < 0 auto: spinners 0 (off),
                                              # others 2
    field_error_adapt_margin: float = 1.5     # ... a safety net for a reference far worse than configured
    field_error_sigma_max_nT: float = 300.0   # ... at most this
    block_max_s: float = 0.0                  # > 0, a quick look: a slowly turning body's filter runs on means of
                                              # consecutive samples up to this long (recon.blocks). Off by default:
                                              # orsted, 30 seeds at 1 Hz, 4 s means: a day 1.8x faster, median
                                              # 0.85 -> 0.89 deg, one seed lost (honest sigma); the field-error
                                              # states' ~1 s time constant is shorter than a mean
    block_tol_nT: float = 0.5                 # ... as long as a mean's second-order error stays below this
    reference_consider_nT: float = 0.0        # > 0: a reference-field error of this many nT RMS along each GCRS
                                              # axis, constant and drifting linearly over the pass, is
                                              # considered: its effect on the attitude (consider runs)
                                              # is added to the reported covariance; the pipeline sets it for a
                                              # spinner whose scalar calibration residual is large
                                              # (recon.pipeline.reference_error_check)
    reference_consider_factor: float = -1.0   # ... that check: when the scalar calibration's residual RMS c exceeds
                                              # reference_consider_trigger_nT, reference_consider_nT = this * c
                                              # (capped at field_error_sigma_max_nT); < 0 auto: spinners 3, others 0
                                              # (a pointer's vector residuals are checked instead: field_error_adapt)
    reference_consider_trigger_nT: float = 12.0  # ... nominal freja passes: c = 1.6-9.3 nT (32 seeds)
    memory_limit_gb: float = 0.0              # a pass whose estimator working set (check_memory: ~64 n^2 bytes per
                                              # filter step, 10.8 kB at n = 13) exceeds this is refused before
                                              # anything large is allocated; 0: the memory available when the
                                              # estimate starts (Linux MemAvailable and the cgroup's limit;
                                              # elsewhere no check); < 0: none

    def __post_init__(self) -> None:
        if self.inertia_state not in ("auto", "on", "off"):
            raise ValueError(f"inertia_state must be 'auto', 'on' or 'off', got {self.inertia_state!r}")
        if self.second_iteration not in ("auto", "on", "off"):
            raise ValueError(f"second_iteration must be 'auto', 'on' or 'off', got {self.second_iteration!r}")
        if self.transverse_inertia_fit not in ("auto", "on", "off"):
            raise ValueError(f"transverse_inertia_fit must be 'auto', 'on' or 'off', got {self.transverse_inertia_fit!r}")
        if not self.transverse_inertia_significance >= 0:
            raise ValueError(f"transverse_inertia_significance must be >= 0, got {self.transverse_inertia_significance}")
        if self.inertia_recentre not in ("auto", "on", "off"):
            raise ValueError(f"inertia_recentre must be 'auto', 'on' or 'off', got {self.inertia_recentre!r}")
        if not self.inertia_recentre_sigma > 0:
            raise ValueError(f"inertia_recentre_sigma must be > 0, got {self.inertia_recentre_sigma}")
        if not self.inertia_recentre_full_sigma > 0:
            raise ValueError(f"inertia_recentre_full_sigma must be > 0, got {self.inertia_recentre_full_sigma}")
        if self.best_state_restart not in ("auto", "on", "off"):
            raise ValueError(f"best_state_restart must be 'auto', 'on' or 'off', got {self.best_state_restart!r}")
        if not (self.best_state_residual_ratio > 0 and 0 < self.best_state_gain <= 1):
            raise ValueError("best_state_residual_ratio must be > 0 and best_state_gain in (0, 1], got "
                             f"{self.best_state_residual_ratio}, {self.best_state_gain}")
        if self.dipole_states not in ("auto", "on", "off"):
            raise ValueError(f"dipole_states must be 'auto', 'on' or 'off', got {self.dipole_states!r}")
        for name in ("field_error_tau_s", "max_rot_per_substep_rad", "max_substep_s", "field_error_sigma_nT"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("aero_torque_corr_s", "hypothesis_corr_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not (float(self.pointer_yaw_hypotheses) == int(self.pointer_yaw_hypotheses) >= 1):
            raise ValueError(f"pointer_yaw_hypotheses must be a whole number >= 1, got {self.pointer_yaw_hypotheses!r}")
        if not 0.0 <= self.pointer_tilt_sigma_deg < 90.0:
            raise ValueError(f"pointer_tilt_sigma_deg must be in [0, 90) deg, got {self.pointer_tilt_sigma_deg}")
        if not self.ref_white_rate_hz > 0:
            raise ValueError(f"ref_white_rate_hz must be > 0 Hz, got {self.ref_white_rate_hz}")
        for name in ("att_noise_rad_rtHz", "inertia_noise_kgm2_rtHz", "ref_white_nT", "initial_auroral_sigma_nT",
                     "dipole_sigma_Am2", "dipole_noise_Am2_rtHz", "inertia_sigma_kgm2",
                     "inertia_reset_sigma_kgm2", "inertia_window_s", "inertia_rel_sigma", "inertia_noise_corr_s", "att_sigma0_deg",
                     "rate_sigma0_rad_s", "init_window_s",
                     "linearisation_variance", "linearisation_cap_deg", "pointer_start_field_deg",
                     "mounting_sigma_deg", "block_max_s", "block_tol_nT", "field_error_sigma_max_nT",
                     "field_error_adapt_margin", "inertia_rate_reset_sigma_kgm2",
                     "inertia_rate_prior_sigma_kgm2", "inertia_gap_walk_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.inertia_rate_tau_s > 0:
            raise ValueError(f"inertia_rate_tau_s must be > 0 s, got {self.inertia_rate_tau_s}")


def resolve_options(options: EstimatorOptions, kind: str) -> EstimatorOptions:
    """Replace the 'auto' (negative) defaults by their per-kind values (measured on the
    simulator's freja/orsted passes: a spinner's momentum carries its attitude through
    outages, a gravity-gradient pointer's yaw does not)."""
    kw = {}
    if options.torque_noise_Nm_rtHz < 0:
        # gravity_gradient 7e-5 (2026-12-24, orsted 4 orbits at 1 Hz, seeds 1-30 / 31-60 against
        # 1e-4: pooled 1.16 -> 0.93 / 2.04 -> 1.89 deg, yaw over 2 deg on 3 -> 0 / 9 -> 4 seeds,
        # seeds under 95 % within 3 sigma 0 -> 0 / 2 -> 0; 5e-5 and 3e-5 made seeds 58 and 41 worse:
        # 3.3-12.2 and 3.6-3.9 deg at 87-93 %).  1e-4 had been kept since 5e-5 was worse at 4 Hz
        # over one orbit, which it no longer is (seeds 1-3, 6000 s at 4 Hz: 1.13 / 2.41 / 1.24 ->
        # 0.81 / 1.61 / 0.90 deg).
        # Spinners 1e-4: their momentum carries the attitude, 1e-5 changed no freja seed
        kw["torque_noise_Nm_rtHz"] = {"spinner": 1e-4, "gravity_gradient": 7e-5}.get(kind, 1e-5)
    if options.boom_torque_noise_Nm_rtHz < 0 and kind == "gravity_gradient":
        # 2e-5 from 3000 s after the start, with the second iteration (2026-12-24, orsted 4 orbits
        # at 1 Hz, seeds 1-30 / 31-60, against 7e-5 on every axis: pooled 0.93 -> 0.78 / 1.89 ->
        # 1.45 deg, yaw over 2 deg on 0 -> 0 / 4 -> 1 seeds).  4e-5: 0.83 / 1.47; 1e-5 lost seed 58
        # (10.8 deg, 92 % within 3 sigma); from the start, 2e-5 lost seed 42's first run.
        kw["boom_torque_noise_Nm_rtHz"] = 2e-5
    if options.boom_torque_after_s < 0:
        kw["boom_torque_after_s"] = 3000.0 if kind == "gravity_gradient" else 0.0
    if options.second_iteration == "auto":
        # 2026-12-24, against off: orsted seeds 31-60 pooled 1.89 -> 1.58 deg (37: 4.1 -> 0.6);
        # freja 1800 s seeds 13-24 pooled 0.68 -> 0.28 deg, worst seed within 3 sigma 1 -> 98 %;
        # freja 600 s unchanged.  A tumbling body ("free") is not measured
        kw["second_iteration"] = "on" if kind in ("gravity_gradient", "spinner") else "off"
    if options.outage_att_noise_rad_rtHz < 0:
        # pointers 1e-3 since the second pass finds whole current crossings by their sheet edges
        # (5e-3 before: with 600-800 s crossings excluded, 7 deg of attitude sigma at the resume let
        # orsted seed 9 lose lock; 0 lost seed 1; 1e-3: 20 seeds, median yaw 1.41 -> 1.25 deg)
        kw["outage_att_noise_rad_rtHz"] = {"spinner": 0.0, "gravity_gradient": 1e-3}.get(kind, 5e-3)
    if options.auroral_field_sigma_nT < 0:
        kw["auroral_field_sigma_nT"] = 100.0 if kind == "gravity_gradient" else 0.0
    if options.restart_quiet_s < 0:
        # a pointer's TRIAD-bank start converges its yaw over ~600 s (orsted seed 58, restarted at
        # the quiet stretch after the crossing where its first run lost the yaw: 16.7 -> 4.2 deg);
        # a spinner's axis and phase come from the signal in minutes
        kw["restart_quiet_s"] = 1200.0 if kind == "gravity_gradient" else 600.0
    if options.aero_torque_sigma_Nm < 0:
        kw["aero_torque_sigma_Nm"] = 0.0
    if options.auroral_consider_nT < 0:
        # spinners 300 nT (100 nT until 2026-12-24, twenty-third session): freja 1800 s passes
        # starting at other seasons have longer crossings, whose currents pull the axis more (12
        # seeds from 2025-06-21: worst within 3 sigma 60.8 % at 100 nT, 94.7 % at 200, 98.4 % at
        # 300; from 2024-12-21: 88.2 -> 100 %); on the equinox sets the attitude is the same and
        # the NEES 1.06-1.19 -> 0.65-0.78 (100 nT had taken freja 600 s from 84 to 97 % within 3
        # sigma: the missed currents pull the axis, seeds 2, 13, 14, 20)
        kw["auroral_consider_nT"] = {"gravity_gradient": 300.0, "spinner": 300.0}.get(kind, 0.0)
    if options.reference_consider_factor < 0:
        # spinners 3: freja 1800 s with a reference 10x worse than the scenario's (58-180 nT RMS),
        # 9 seeds: 10-97 % within 3 sigma -> 100 % on 8 (the ninth starts inside a current sheet);
        # others 0: their nominal scalar residuals reach the trigger (tumble up to 21.6 nT)
        kw["reference_consider_factor"] = 3.0 if kind == "spinner" else 0.0
    if options.field_error_adapt < 0:
        # spinners off: their residuals carry the spin phase's error, not the reference's (freja
        # 600 s seed 6: 36 nT outside the zone; 72 nT made it 0.155 -> 0.29 deg, detection 59 -> 8 %)
        kw["field_error_adapt"] = 0.0 if kind == "spinner" else 2.0
    if options.inertia_state == "auto" and kind == "gravity_gradient":
        # a random-constant moment about the larger transverse axis (no eclipse resets: nothing
        # on a pointer changes its inertia at a transition): it carries the error of I_yy - I_xx,
        # which sets the gravity-gradient torque about the boom.  orsted seed 1 with a 6 kg m^2
        # error in that difference (the mission file's 184.5/178.87 vs the truth's 181.25/181.78):
        # yaw 2.95 -> 2.27 deg, within 3 sigma 94.5 -> 95.3 % (with the true difference 2.25 deg)
        kw["inertia_state"] = "on"
        kw["eclipse_resets"] = False
    return replace(options, **kw) if kw else options


def auroral_weight(b_ref_gcrs_nT: np.ndarray, r_gcrs_km: np.ndarray, opts: EstimatorOptions,
                   mag_lat_deg=None) -> np.ndarray:
    """(N,) weight in [0, 1] of the auroral zone ``opts.auroral_maglat_deg`` with a smooth 5-degree
    taper at the zone edges.  ``mag_lat_deg (N,)`` the geomagnetic (dipole) latitude when the
    caller has it (the pipeline does); else the dip latitude of the model field (``tan I = 2 tan
    lat``, Wertz 1978 H), which at auroral latitudes reads 5-8 deg lower than the dipole latitude
    the oval is ordered by."""
    lo, hi = opts.auroral_maglat_deg
    lat = np.abs(np.asarray(mag_lat_deg, float) if mag_lat_deg is not None else dip_latitude_deg(b_ref_gcrs_nT, r_gcrs_km))
    return np.clip((lat - lo) / 5.0 + 0.5, 0, 1) * np.clip((hi - lat) / 5.0 + 0.5, 0, 1)


def adapt_field_error_sigma(residual_body_nT: np.ndarray, quiet: np.ndarray, opts: EstimatorOptions,
                            min_samples: int = 100) -> tuple[float | None, float]:
    """``(sigma, r)``: the field-error sigma (nT) a pass's residuals call for, or None when the
    configured ``field_error_sigma_nT`` covers them.  ``r`` is the RMS per axis of the residuals
    ``(N,3)`` nT (measured minus reference, smoothed attitude) over the ``quiet (N,)`` samples (used,
    not disturbed, outside the auroral zone: what is left there is reference-field error and the
    attitude error it caused); ``sigma = field_error_adapt * r`` when that exceeds
    ``field_error_adapt_margin`` times the configured value, capped at ``field_error_sigma_max_nT``.
    ``opts`` resolved (:func:`resolve_options`).  The factor covers the part of the reference
    error the attitude absorbs.  Measured 2026-12-21 on the simulator: nominal passes r = 5-13 nT
    (orsted, 20 seeds); orsted seed 1 with a 60 nT model error r = 39 nT, re-estimated with 77 nT:
    85.9 -> 97.4 % within 3 sigma, 4.8 -> 2.5 deg; with a 30 nT model error r = 20 nT, where 41 nT
    made seeds 1 and 2 0.3 deg worse (hence the margin)."""
    q = np.asarray(quiet, bool) & np.all(np.isfinite(residual_body_nT), axis=1)
    if opts.field_error_adapt <= 0 or q.sum() < min_samples:
        return None, float("nan")
    r = float(np.sqrt(np.mean(np.sum(np.asarray(residual_body_nT, float)[q] ** 2, axis=1)) / 3.0))
    want = min(opts.field_error_adapt * r, opts.field_error_sigma_max_nT)
    return (want if want > opts.field_error_adapt_margin * opts.field_error_sigma_nT else None), r


def field_error_variance_nT2(b_ref_gcrs_nT: np.ndarray, r_gcrs_km: np.ndarray, opts: EstimatorOptions,
                             mag_lat_deg=None) -> np.ndarray:
    """(N,) steady-state variance (nT^2) of the Gauss-Markov reference-field error per GCRS axis:
    ``field_error_sigma_nT^2`` plus, inside the auroral zone (:func:`auroral_weight`),
    ``auroral_field_sigma_nT^2`` (the auroral-latitude prior: field-aligned currents, hundreds of
    nT perpendicular to B, live there)."""
    base = np.full(np.asarray(b_ref_gcrs_nT).shape[0], opts.field_error_sigma_nT**2)
    if opts.auroral_field_sigma_nT <= 0:
        return base
    return base + auroral_weight(b_ref_gcrs_nT, r_gcrs_km, opts, mag_lat_deg) * opts.auroral_field_sigma_nT**2


def initial_auroral_variance_nT2(t_ns, b_ref_gcrs_nT, r_gcrs_km, opts: EstimatorOptions, mag_lat_deg=None) -> np.ndarray:
    """(N,) extra field-error variance (nT^2) while a pass that starts inside the auroral zone is
    still in it: ``initial_auroral_sigma_nT^2`` times the zone weight, up to the first sample
    outside the zone (and at most ``init_window_s``).  A filter that starts with a wide attitude
    covariance cannot tell field-aligned currents from attitude (its predicted innovations are
    large, the CUSUM stays quiet) and would lock onto the disturbed field; measured on freja
    600 s passes that start at 71 deg magnetic latitude: 1.1 deg spin-axis error with a 0.05 deg
    sigma (seed 12) without this."""
    w = auroral_weight(b_ref_gcrs_nT, r_gcrs_km, opts, mag_lat_deg)
    out = np.zeros(w.size)
    if opts.initial_auroral_sigma_nT <= 0 or w.size == 0 or w[0] < 0.5:
        return out
    t_s = (np.asarray(t_ns, np.int64) - int(t_ns[0])) * 1e-9
    outside = np.flatnonzero((w < 0.5) | (t_s > opts.init_window_s))
    end = int(outside[0]) if outside.size else w.size
    out[:end] = w[:end] * opts.initial_auroral_sigma_nT**2
    return out


def _torque_psd(opts: EstimatorOptions, inertia: np.ndarray) -> np.ndarray:
    """Per-axis PSD (N^2 m^2 s) of the white unmodelled torque: ``torque_noise_Nm_rtHz^2`` on
    every body axis, ``boom_torque_noise_Nm_rtHz^2`` instead about the smallest-moment axis when
    that is set (>= 0)."""
    out = np.full(3, opts.torque_noise_Nm_rtHz ** 2)
    if opts.boom_torque_noise_Nm_rtHz >= 0:
        out[int(np.argmin(inertia))] = opts.boom_torque_noise_Nm_rtHz ** 2
    return out


def _aero_psd(opts: EstimatorOptions, inertia: np.ndarray) -> np.ndarray:
    """Per-axis PSD (N^2 m^2 s) of a slow torque ``sigma`` of correlation time ``T`` seen as white,
    ``2 sigma^2 T``, on the two axes perpendicular to the smallest-moment (boom) axis: drag on a
    centre-of-pressure offset along the boom has no component about it."""
    out = np.full(3, 2.0 * max(opts.aero_torque_sigma_Nm, 0.0) ** 2 * opts.aero_torque_corr_s)
    out[int(np.argmin(inertia))] = 0.0
    return out


def _step_edges_on(det: DetectorOptions, kind: str) -> bool:
    """Whether the second pass looks for current crossings by their sheet edges."""
    return det.step_edges in ("on", "report") or (det.step_edges == "auto" and kind in ("gravity_gradient", "spinner"))


def _step_edges_report_only(det: DetectorOptions, kind: str) -> bool:
    """Whether the sheet-edge crossings are reported disturbed only, not flagged for the re-run: a
    spinner's (auto) keep the samples the filter's own test passes, because a whole crossing
    without full-weight updates loses spin phase (docs/validation.md)."""
    return det.step_edges == "report" or (det.step_edges == "auto" and kind == "spinner")


def _release_on(det: DetectorOptions, kind: str) -> bool:
    """Whether a re-run uses the quiet tails of the first run's alarms untested (``release_quiet``)."""
    return det.release_quiet == "on" or (det.release_quiet == "auto" and _deweight_on(det, kind))


def sheet_frame_on(det: DetectorOptions, kind: str) -> bool:
    """Whether a forward pass of this kind makes H1 updates in the current-sheet frame (and so
    needs ``sheet_axis_gcrs``): ``deweight_sheet`` on, and H1 updates on at all (detection on; the
    initial hypotheses' runs have it off)."""
    return det.enabled and det.deweight_sheet == "on" and _deweight_on(det, kind)


def _deweight_on(det: DetectorOptions, kind: str) -> bool:
    """Whether samples inside a CUSUM alarm update the state with the H1 variance."""
    return det.deweight == "on" or (det.deweight == "auto" and kind == "spinner")


# index of the parameter vector ``par`` carried next to q and h (always _NPAR long: J, e(3), m(3),
# the inertia's rate r)
_PJ, _PE, _PM, _PR = 0, 1, 4, 7
_NPAR = 8


@dataclass(frozen=True)
class ForwardPass:
    """Everything the RTS smoother needs, and the filtered products.

    ``q_pred/q_filt (N,4)`` q_gcrs_from_body; ``h_pred/h_filt (N,3)`` N m s; ``par_pred/par_filt
    (N,8)`` = [J kg m^2, e_gcrs nT (3), m_body A m^2 (3), r kg m^2/s]; ``P_pred/P_filt (N,n,n)``;
    ``phi (N,n,n)`` with ``phi[k]`` the transition k -> k+1 (last one unused); ``innov_nT,
    s_pred_nT2, cusum_g (N,3)``; ``used, tripped, gated, forced (N,)``; ``h1_held (N,)`` the samples
    whose H1-variance update held a spinner's spin axis and field error (a Schmidt update; see
    :func:`recon.smoother.cut_masks`), or None; ``released (N,)`` the samples
    :func:`run_forward` was given as released; ``transition (N,)`` the samples whose prediction
    reset the inertia covariance (eclipse transitions; the smoother cuts there), or None.
    """

    t_ns: np.ndarray
    layout: Layout
    inertia_kgm2: np.ndarray
    q_pred: np.ndarray
    h_pred: np.ndarray
    par_pred: np.ndarray
    q_filt: np.ndarray
    h_filt: np.ndarray
    par_filt: np.ndarray
    P_pred: np.ndarray
    P_filt: np.ndarray
    phi: np.ndarray
    innov_nT: np.ndarray
    s_pred_nT2: np.ndarray
    cusum_g: np.ndarray
    used: np.ndarray
    tripped: np.ndarray
    gated: np.ndarray
    forced: np.ndarray
    h1_held: np.ndarray | None = None
    released: np.ndarray | None = None  # (N,) bool: usable samples given as released (used untested)
    transition: np.ndarray | None = None  # (N,) bool: inertia reset in the prediction to this sample

    def inertia_series(self, which: str = "filt") -> np.ndarray:
        """(N,3) inertia with the spin-axis moment replaced by the estimate."""
        par = self.par_filt if which == "filt" else self.par_pred
        inr = np.broadcast_to(self.inertia_kgm2, (par.shape[0], 3)).copy()
        if self.layout.i_j >= 0:
            inr[:, self.layout.spin_axis] = par[:, _PJ]
        return inr

    @property
    def nu(self) -> np.ndarray:
        """(N,3) innovations normalised by the predicted innovation sigma."""
        return self.innov_nT / np.sqrt(self.s_pred_nT2)


# --------------------------------------------------------------------------------------------
# kernel parameters
# --------------------------------------------------------------------------------------------
def white_reference_variance_nT2(opts: EstimatorOptions, rate_hz: float) -> float:
    """Per-sample variance (nT^2) the filter's R carries for the white part of the reference error:
    ``ref_white_nT^2`` up to ``ref_white_rate_hz``, growing with the rate above it (a fixed power
    spectral density).  Measured 2026-12-20 with the per-sample level at any rate: orsted seed 3,
    6000 s, 3-axis RMS 1.76 / 1.99 / 5.17 / 2.85 deg at 1 / 2 / 4 / 8 Hz, the field error's power
    at periods of seconds to minutes (which its Gauss-Markov states leave out) taken as 4x more
    information at 4 Hz."""
    return opts.ref_white_nT ** 2 * max(1.0, rate_hz / opts.ref_white_rate_hz)


def deweight_rate_scale(det: DetectorOptions, rate_hz: float) -> float:
    """Factor (>= 1) on a spinner's alarm-time H1 update variance (``deweight_factor * max(s1^2,
    innovation^2)``, kernel parameter 27): ``max(1, rate_hz / deweight_rate_hz)`` (default 4 Hz).
    Inside a current the innovation along the current's direction is its perturbation, a bias over
    tens of seconds; as independent samples it would carry information in proportion to the rate,
    so above ``deweight_rate_hz`` the per-sample variance grows with the rate (a fixed power
    spectral density, as for the white reference part, :func:`white_reference_variance_nT2`).  The
    sheet frame's cross terms (north and along B) are not scaled: scaling them too cost the spin
    axis (freja 12 x 1800 s seeds 13-24, spin-axis median 0.060 -> 0.080 deg).  Measured
    (docs/validation.md, thirty-sixth session): the same 8 Hz freja passes (12 x 1800 s) at every
    sample with the per-sample variance, median / pooled 0.079 / 0.090 deg; every fourth sample
    alone 0.057 / 0.073; this scaling at every sample 0.059 / 0.079, and 85 of 116 passes of nine
    sets better, 26 worse.  With 2 Hz instead one pass's alarm after a crossing lasted to its end
    (0 -> 35 % of its quiet samples flagged)."""
    return max(1.0, float(rate_hz) / det.deweight_rate_hz)


def _params(opts: EstimatorOptions, det: DetectorOptions, noise_nT: float, use_gg: bool, inertia: np.ndarray,
            spin_axis: int, kind: str = "free", rate_hz: float = 1.0) -> np.ndarray:
    """Flat float64 parameter vector of the compiled kernel (documented by the names below)."""
    tau = opts.field_error_tau_s
    p = np.array([
        opts.att_noise_rad_rtHz**2,                       # 0 q_att
        opts.torque_noise_Nm_rtHz**2,                     # 1 q_torque
        opts.inertia_noise_kgm2_rtHz**2,                  # 2 q_inertia
        2.0 * opts.field_error_sigma_nT**2 / tau,         # 3 q_field (GM drive)
        opts.dipole_noise_Am2_rtHz**2,                    # 4 q_dipole
        tau,                                              # 5 tau_e
        noise_nT**2 + white_reference_variance_nT2(opts, rate_hz),  # 6 R
        opts.inertia_reset_sigma_kgm2**2 if opts.eclipse_resets else 0.0,  # 7 reset variance
        opts.max_rot_per_substep_rad,                     # 8
        opts.max_substep_s,                               # 9
        1.0 if use_gg else 0.0,                           # 10
        1.0 if det.enabled else 0.0,                      # 11
        det.start_after_s,                                # 12
        det.gate_sigma,                                   # 13
        det.sigma0_nT**2,                                 # 14
        (det.sigma1_nT / det.sigma0_nT) ** 2,             # 15 variance ratio
        det.threshold,                                    # 16
        det.threshold * det.g_max_factor,                 # 17
        det.max_outage_s,                                 # 18
        math.radians(10.0) ** 2,                          # 19 attitude variance added on a forced resume
        det.rewind_max_s if det.rewind else -1.0,         # 20 longest rewind to the change point
        (1e-3) ** 2,                                      # 21 rate variance added on a forced resume
        opts.inertia_rel_sigma,                           # 22 relative principal-moment uncertainty
        opts.inertia_noise_corr_s,                        # 23 its torque's correlation time
        opts.outage_att_noise_rad_rtHz**2,                # 24 extra attitude noise while data are rejected
        det.deweight_after_s if _deweight_on(det, kind) else -1.0,  # 25 tripped longer than this: H1-variance update
        0.0 if kind == "spinner" else 1.0,                # 26 weight of the gyroscopic inertia-error torque
        det.deweight_factor * deweight_rate_scale(det, rate_hz),  # 27 H1-update variance multiplier
        *_aero_psd(opts, inertia),                        # 28-30 slow torque PSD per body axis
        1.0 if kind == "spinner" and det.deweight_hold_axis else 0.0,  # 31 H1 updates hold the spin axis
        opts.linearisation_variance,                      # 32 scale of the second-order measurement variance
        math.radians(opts.linearisation_cap_deg) ** 4,    # 33 its cap: the isotropic value at this sigma
        (white_reference_variance_nT2(opts, rate_hz) - opts.ref_white_nT ** 2) if kind == "spinner" else 0.0,  # 34 R above the per-sample
        # scatter (the rate-scaled white level): left out of the CUSUM's and the gate's innovation variance
        *_torque_psd(opts, inertia),                      # 35-37 white torque PSD per body axis once converged
        max(opts.boom_torque_after_s, 0.0),               # 38 ... from this long after the start
        ATT_VAR_CAP_RAD2,                                 # 39 attitude variance cap (nb_bound_state)
        RATE_CAP_MIN_RAD_S,                               # 40 body-rate cap (run_forward: from the initial rate)
        1.0 if det.deweight_sheet == "on" else 0.0,       # 41 H1 updates in the sheet frame (H1 variance along east)
        det.deweight_cross_factor,                        # 42 ... north, along B: R + this * innovation^2
        det.deweight_cross_east ** 2,                     # 43 ... + this^2 * the east innovation^2
        det.deweight_north_tau_s,                         # 44 running mean of north's normalised innovation^2
        det.deweight_north_limit,                         # 45 ... above this: the H1 variance along north too
        1.0 if det.deweight_hold_zone else 0.0,           # 46 ... the spin axis held inside the auroral zone only
        opts.inertia_rate_tau_s,                          # 47 inertia rate's correlation time
        ((opts.inertia_rate_reset_sigma_kgm2 / opts.inertia_rate_tau_s) ** 2
         if opts.eclipse_resets else 0.0),                # 48 rate variance added at a transition
        opts.inertia_gap_walk_s,                          # 49 J walks (not its rate) this long after a data gap
    ], dtype=np.float64)
    return p


@numba.njit(cache=True, error_model="numpy")
def linearisation_variance_nT2(zhat, P, out):
    """Variance (nT^2) of the second-order term of the field measurement under attitude
    uncertainty, per body axis, written into ``out (3,)``.

    ``zhat (3,)`` nT: predicted body-frame field; ``P``: error covariance whose leading 3x3 block
    is the attitude error (rad^2).  With ``z = exp(-[dtheta x]) zhat``, the second-order term of
    axis ``i`` is ``1/2 dtheta^T M_i dtheta``, ``M_i = (e_i zhat^T + zhat e_i^T)/2 - zhat_i I``,
    whose variance for ``dtheta ~ N(0, P_a)`` is ``1/2 tr(M_i P_a M_i P_a)`` (the Gaussian
    second-order filter, Gelb 1974 sec. 6.1; for ``P_a = sigma^2 I`` it is
    ``sigma^4 (|zhat|^2 + 3 zhat_i^2) / 4``).  Negligible once the attitude is known to a
    fraction of a degree (0.5 nT at 0.3 deg in a 40000 nT field), it keeps a filter that starts
    degrees off from collapsing its covariance on linearised updates that are wrong by more
    than the noise (150 nT at 5 deg)."""
    # M_i P = 0.5 (e_i u^T + zhat P[i, :]) - zhat_i P with u = P zhat (P symmetric): element by
    # element, without a work array (this runs at every sample)
    u0 = zhat[0] * P[0, 0] + zhat[1] * P[1, 0] + zhat[2] * P[2, 0]
    u1 = zhat[0] * P[0, 1] + zhat[1] * P[1, 1] + zhat[2] * P[2, 1]
    u2 = zhat[0] * P[0, 2] + zhat[1] * P[1, 2] + zhat[2] * P[2, 2]
    for i in range(3):
        zi = zhat[i]
        tr = 0.0
        for a in range(3):
            for b in range(3):
                ub = u0 if b == 0 else (u1 if b == 1 else u2)
                ua = u0 if a == 0 else (u1 if a == 1 else u2)
                mab = 0.5 * ((ub if a == i else 0.0) + zhat[a] * P[i, b]) - zi * P[a, b]
                mba = 0.5 * ((ua if b == i else 0.0) + zhat[b] * P[i, a]) - zi * P[b, a]
                tr += mab * mba
        out[i] = 0.5 * tr


# a lost filter kept finite (orsted seed 58 on numpy 2.4 / numba 0.68: its yaw lost, the boom-axis rate
# ran to 2.3 rad/s through the linearised gravity-gradient torque, the covariance to 1e21 and NaN,
# and the whole pass with it): no body rate beyond RATE_CAP_FACTOR times the initial rate (at least
# RATE_CAP_MIN_RAD_S; a spinner's 1 rad/s, a tumbler's 3 deg/s, a pointer's orbit rate never come
# near it) and no attitude variance beyond ATT_VAR_CAP_RAD2 (a 180 deg sigma: nothing is known)
RATE_CAP_FACTOR = 5.0
RATE_CAP_MIN_RAD_S = 0.2
ATT_VAR_CAP_RAD2 = math.pi ** 2
# the detail of the divergence event over samples where the smoother gave no finite attitude
LOST_DETAIL = "no finite smoothed attitude"


@numba.njit(cache=True, error_model="numpy", nogil=True)
def nb_bound_state(h, P, inertia, att_var_cap, rate_cap):
    """Clamp the momentum ``h (3,)`` N m s to ``+-rate_cap * inertia`` per body axis and bound the
    error covariance ``P (n, n)`` (attitude in rows 0-2, momentum 3-5): a diagonal element above
    its cap (``att_var_cap`` rad^2; ``(rate_cap * inertia)^2``) has its row and column scaled so
    that it equals the cap, which keeps ``P`` symmetric and positive semi-definite (``D P D``).
    In place; returns whether anything was bounded.  Never binds on a filter that tracks."""
    n = P.shape[0]
    hit = False
    for i in range(3):
        hmax = rate_cap * inertia[i]
        if h[i] > hmax:
            h[i] = hmax
            hit = True
        elif h[i] < -hmax:
            h[i] = -hmax
            hit = True
    for a in range(6):
        cap = att_var_cap if a < 3 else (rate_cap * inertia[a - 3]) ** 2
        d = P[a, a]
        if d > cap:
            f = np.sqrt(cap / d)
            for b in range(n):
                P[a, b] *= f
            for b in range(n):
                P[b, a] *= f
            hit = True
    return hit


@numba.njit(cache=True, error_model="numpy")
def _quad_h(H, i, P, hc, nh):
    """``h^T P h`` (nT^2) for row ``i`` of ``H``, over its non-zero columns ``hc[:nh]``."""
    acc = 0.0
    for aa in range(nh):
        a = hc[aa]
        ha = H[i, a]
        if ha != 0.0:
            for bb in range(nh):
                b = hc[bb]
                acc += ha * P[a, b] * H[i, b]
    return acc


@numba.njit(cache=True, error_model="numpy")
def _kernel_order(layout):
    """Internal error-state order of the compiled kernel, ``[dtheta, dh (, dJ, dr) | dJ, dm | de]``:
    the ``nd`` dynamic states (six, or eight with the inertia-rate state, which makes ``dJ``
    dynamic), then the constants (zero rows of ``F``, identity rows of ``Phi``), then the
    Gauss-Markov field error (diagonal block, coupled to nothing in ``F``).  ``Phi`` and ``Qd``
    are then block diagonal ``[m x m | diag]`` with identity rows ``nd..m-1``, which the kernel
    exploits.  Returns ``(layout2, perm, nd, m)``: the layout in that order (for
    :func:`recon.dynamics.nb_error_jacobian_into`), ``perm[internal] = original index``."""
    n = layout[0]
    i_r = layout[5] if layout.shape[0] > 5 else -1
    perm = np.empty(n, np.int64)
    for i in range(6):
        perm[i] = i
    c = 6
    ij2 = -1
    ir2 = -1
    if layout[1] >= 0:
        ij2 = c
        perm[c] = layout[1]
        c += 1
        if i_r >= 0:
            ir2 = c
            perm[c] = i_r
            c += 1
    nd = c if ir2 >= 0 else 6
    im2 = -1
    if layout[3] >= 0:
        im2 = c
        for i in range(3):
            perm[c + i] = layout[3] + i
        c += 3
    m = c
    ie2 = -1
    if layout[2] >= 0:
        ie2 = c
        for i in range(3):
            perm[c + i] = layout[2] + i
        c += 3
    lay2 = np.empty(6, np.int64)
    lay2[0] = n
    lay2[1] = ij2
    lay2[2] = ie2
    lay2[3] = im2
    lay2[4] = layout[4]
    lay2[5] = ir2
    return lay2, perm, nd, m


@numba.njit(cache=True, error_model="numpy")
def _converged_torque_weight(t_rel_s, after_s):
    """Weight (0 or 1) of the converged per-axis torque PSD (``prm[35:38]``, e.g. a pointer's
    boom axis) against ``torque_noise_Nm_rtHz^2``: 0 for the first ``after_s`` of filter time
    ``t_rel_s``.  A filter still converging from a start tens of degrees off keeps the wider
    torque noise its linearisation errors need (orsted seed 42: with the boom-axis value from the
    start the first run lost the attitude)."""
    return 0.0 if t_rel_s < after_s else 1.0


@numba.njit(cache=True, error_model="numpy")
def _sandwich_blocks(Phi, P, Qadd, nd, m, T, U, acc):
    """``P <- Phi P Phi^T + Qadd`` in place for the kernel's structure (internal order):
    ``Phi`` rows ``0..nd-1`` dense over columns ``0..m-1``, rows ``nd..m-1`` identity, rows ``m..n-1``
    diagonal; ``Qadd`` zero between the two blocks and diagonal in the second.  ``P`` symmetric
    on entry; the upper triangle is formed and mirrored (exactly symmetric).  Work: ``T (nd, n)``,
    ``U (n, nd)``, ``acc (n,)``.  Cost ``nd m n + nd^2 m`` multiply-adds instead of ``2 n^3``, as
    contiguous row updates (serial dot products of length 6-9 are latency bound here)."""
    n = P.shape[0]
    # T = Phi[0:nd, 0:m] P[0:m, :] (that block of Phi is dense: no zero test)
    for i in range(nd):
        for j in range(n):
            T[i, j] = 0.0
        for l in range(m):
            a = Phi[i, l]
            for j in range(n):
                T[i, j] += a * P[l, j]
    # U = Phi[0:nd, 0:m]^T, so that row i of T Phi^T is sum_l T[i, l] U[l, :]
    for l in range(m):
        for j in range(nd):
            U[l, j] = Phi[j, l]
    for i in range(nd):
        for j in range(nd):
            acc[j] = 0.0
        for l in range(m):
            a = T[i, l]
            for j in range(nd):
                acc[j] += a * U[l, j]
        for j in range(i, nd):
            P[i, j] = acc[j] + Qadd[i, j]
        for j in range(nd, m):
            P[i, j] = T[i, j] + Qadd[i, j]
        for j in range(m, n):
            P[i, j] = T[i, j] * Phi[j, j]
    for i in range(nd, m):
        for j in range(i, m):
            P[i, j] = P[i, j] + Qadd[i, j]
        for j in range(m, n):
            P[i, j] = P[i, j] * Phi[j, j]
    for i in range(m, n):
        for j in range(i, n):
            P[i, j] = Phi[i, i] * P[i, j] * Phi[j, j] + Qadd[i, j]
    for i in range(n):
        for j in range(i + 1, n):
            P[j, i] = P[i, j]


@numba.njit(cache=True, error_model="numpy")
def _phi_q(F, qc, dt, nsub, nd, m, Phi, Qd, F2, W, T, U, acc):
    """Transition ``Phi`` and discrete noise ``Qd`` over ``dt`` (internal order, see
    :func:`_kernel_order`) written into the preallocated ``Phi, Qd``: the second-order series of
    :func:`recon.dynamics.nb_discretise` on ``dt/2^k`` (``2^k >= nsub``), then doubling
    (``Q_2h = Phi_h Q_h Phi_h^T + Q_h``, ``Phi_2h = Phi_h^2``), on the non-zero blocks only.
    ``Phi, Qd, F2`` must be zero outside those blocks (allocated once with zeros); ``W (n, n)``,
    ``T (nd, n)``, ``U (n, nd)``, ``acc (n,)`` work."""
    n = F.shape[0]
    k = 0
    while (1 << k) < nsub:
        k += 1
    h = dt / (1 << k)
    c2 = 0.5 * h * h
    c3 = h ** 3 / 6.0
    c33 = h ** 3 / 3.0
    # F^2: rows 0..nd-1 only (rows nd..m-1 of F are zero), and the field-error diagonal
    for i in range(nd):
        for j in range(m):
            F2[i, j] = 0.0
        for l in range(nd):
            a = F[i, l]
            if a != 0.0:
                for j in range(m):
                    F2[i, j] += a * F[l, j]
    for i in range(m, n):
        F2[i, i] = F[i, i] * F[i, i]
    for i in range(nd):
        for j in range(m):
            Phi[i, j] = F[i, j] * h + F2[i, j] * c2
        Phi[i, i] += 1.0
    for i in range(nd, m):
        Phi[i, i] = 1.0
    for i in range(m, n):
        Phi[i, i] = F[i, i] * h + F2[i, i] * c2 + 1.0
    # Qd = Q h + (F Q + Q F^T) h^2/2 + (F^2 Q + 2 F Q F^T + Q F^2T) h^3/6 (Q diagonal);
    # 2 F Q F^T h^3/6 (rows and columns 0..nd-1) into W[0:nd, 0:nd] by row updates over U = F^T
    for l in range(m):
        for j in range(nd):
            U[l, j] = F[j, l]
    for i in range(nd):
        for j in range(nd):
            acc[j] = 0.0
        for l in range(m):
            a = F[i, l] * (qc[l] * c33)
            if a != 0.0:
                for j in range(nd):
                    acc[j] += a * U[l, j]
        for j in range(nd):
            W[i, j] = acc[j]
    for i in range(m):
        for j in range(i, m):
            v = (F[i, j] * qc[j] + F[j, i] * qc[i]) * c2 + (F2[i, j] * qc[j] + F2[j, i] * qc[i]) * c3
            if i < nd and j < nd:
                v = W[i, j] + v
            if i == j:
                v += qc[i] * h
            Qd[i, j] = v
            Qd[j, i] = v
    for i in range(m, n):
        f = F[i, i]
        Qd[i, i] = f * (qc[i] * c33) * f + ((f * qc[i] + f * qc[i]) * c2 + (F2[i, i] * qc[i] + F2[i, i] * qc[i]) * c3) \
            + qc[i] * h
    for _ in range(k):
        for i in range(n):
            for j in range(n):
                W[i, j] = Qd[i, j]
        _sandwich_blocks(Phi, Qd, W, nd, m, T, U, acc)
        # Phi <- Phi Phi (rows 0..nd-1; rows nd..m-1 stay identity)
        for i in range(nd):
            for j in range(m):
                W[i, j] = 0.0
            for l in range(m):
                a = Phi[i, l]
                if a != 0.0:
                    for j in range(m):
                        W[i, j] += a * Phi[l, j]
        for i in range(nd):
            for j in range(m):
                Phi[i, j] = W[i, j]
        for i in range(m, n):
            Phi[i, i] = Phi[i, i] * Phi[i, i]


@numba.njit(cache=True, error_model="numpy")
def _store_perm(dst, src, ip, ident):
    """``dst[i, j] = src[ip[i], ip[j]]``: an internal-order matrix stored in the original order."""
    n = dst.shape[0]
    if ident:
        for i in range(n):
            for j in range(n):
                dst[i, j] = src[i, j]
    else:
        for i in range(n):
            a = ip[i]
            for j in range(n):
                dst[i, j] = src[a, ip[j]]


def _forward_kernel(t_s, z, bref, r_km, dip, usable, gap, transition, jq, ve, rs, east, inertia0, layout, q0, h0, par0, P0,
                    prm, out=None):
    """Compiled forward pass (same algorithm as :func:`_reference_kernel`).  The per-sample
    outputs are allocated here with numpy, which backs large arrays with huge pages (half the
    page-fault cost of numba's allocator at ``N ~ 1e5``), then filled by :func:`_forward_loop`.
    ``out``: ``(P_pred, P_filt, phi)`` C-contiguous ``(N, n, n)`` arrays (e.g. views of
    whole-pass buffers) to write the covariances and transitions into instead."""
    N = t_s.shape[0]
    n = int(layout[0])
    if out is None:
        out = (np.empty((N, n, n)), np.empty((N, n, n)), np.empty((N, n, n)))
    else:
        out = tuple(out)
        for a in out:
            if a.shape != (N, n, n) or a.dtype != np.float64 or not a.flags.c_contiguous or not a.flags.writeable:
                raise ValueError(f"out arrays must be writeable C-contiguous float64 ({N}, {n}, {n})")
    outs = (np.empty((N, 4)), np.empty((N, 3)), np.empty((N, _NPAR)), np.empty((N, 4)), np.empty((N, 3)),
            np.empty((N, _NPAR)), *out, np.empty((N, 3)),
            np.empty((N, 3)), np.empty((N, 3)), np.empty(N, np.bool_), np.empty(N, np.bool_),
            np.empty(N, np.bool_), np.empty(N, np.bool_), np.empty(N, np.bool_))
    _forward_loop(t_s, z, bref, r_km, dip, usable, gap, transition, jq, ve, rs, east, inertia0, layout, q0, h0, par0, P0, prm,
                  *outs)
    return outs


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _forward_loop(t_s, z, bref, r_km, dip, usable, gap, transition, jq, ve, rs, east, inertia0, layout, q0, h0, par0, P0, prm,
                  q_pred, h_pred, par_pred, q_filt, h_filt, par_filt, P_pred, P_filt, phi, innov, s_pred, gout,
                  used, tripped, gated, forced, held):
    """The loop of :func:`_forward_kernel`, in the internal error-state order of
    :func:`_kernel_order` (covariances stored in the original order), without heap allocation
    per sample.  The sequential scalar updates use the Joseph form rewritten as
    ``P - K v^T - v K^T + s K K^T`` (``v = P h``, ``s = h^T P h + R``; exact for any gain),
    ``O(n^2)`` on the upper triangle with the sparse ``h`` (attitude and field-error columns)."""
    N = t_s.shape[0]
    lay2, perm, nd, m = _kernel_order(layout)
    n = lay2[0]
    i_j = lay2[1]
    i_e = lay2[2]
    i_m = lay2[3]
    s_ax = lay2[4]
    i_r = lay2[5]
    ip = np.empty(n, np.int64)
    ident = True
    for a in range(n):
        ip[perm[a]] = a
        if perm[a] != a:
            ident = False
    use_gg = prm[10] > 0.5
    det_on = prm[11] > 0.5
    hold_axis = prm[31] > 0.5
    Rm = prm[6]
    llr0 = 0.5 * np.log(1.0 / prm[15])
    qc = nb_process_noise_diag(lay2, prm[0], prm[1], prm[2], prm[3], prm[4])
    # work arrays, allocated once (zero patterns outside the blocks are relied upon)
    F = np.zeros((n, n))
    F2 = np.zeros((n, n))
    Phi = np.zeros((n, n))
    Qd = np.zeros((n, n))
    W = np.zeros((n, n))
    T = np.zeros((nd, n))
    U = np.zeros((n, nd))
    acc6 = np.zeros(n)
    Hm = np.zeros((3, n))
    Hr = np.zeros((3, n))
    resr = np.empty(3)
    Rr = np.empty(3)
    Sr = np.empty(3)
    Ecol = np.empty((3, 3))
    nh = 6 if i_e >= 0 else 3
    hc = np.empty(6, np.int64)  # the non-zero columns of H
    for i in range(3):
        hc[i] = i
        hc[3 + i] = i_e + i
    dx = np.empty(n)
    v = np.empty(n)
    K = np.empty(n)
    zhat = np.empty(3)
    res = np.empty(3)
    S = np.empty(3)
    Rk = np.empty(3)
    Rnl = np.zeros(3)
    bg = np.empty(3)
    dip_tot = np.empty(3)

    q = q0.copy()
    h = h0.copy()
    par = par0.copy()
    # exactly symmetric from the start (the row-wise P h below relies on it; exact if P0 is)
    P = np.empty((n, n))
    for a in range(n):
        for b in range(n):
            P[a, b] = 0.5 * (P0[perm[a], perm[b]] + P0[perm[b], perm[a]])
    g = np.zeros(3)
    last_used_t = t_s[0]
    last_full_t = t_s[0]
    inertia = inertia0.copy()
    # snapshot at the last sample where every CUSUM was 0 (k = -1: the prior); its state is the
    # stored filtered output of that sample, which a rewind never overwrites
    snap_k = -1
    snap_t = last_used_t
    block_until = -1
    prev_trip = False
    rejecting = False
    t_det0 = t_s[0]  # detection starts start_after_s after this: the pass start or the end of a gap
    t_gap = -np.inf  # the end of the last data gap
    nu_n = 0.0  # running mean of the north-perpendicular normalised innovation^2 inside an alarm
    for a in range(n):
        for b in range(n):
            phi[N - 1, a, b] = 0.0
    k = 0
    while k < N:
        if k > 0:
            dt = t_s[k] - t_s[k - 1]
            if i_j >= 0:
                inertia[s_ax] = par[_PJ]
            for i in range(3):
                dip_tot[i] = dip[k - 1, i] + par[_PM + i]
                bg[i] = bref[k - 1, i] + par[_PE + i]
            nsub = nb_n_substeps(h, inertia, dt, prm[8], prm[9])
            if gap[k]:
                t_gap = t_s[k]
            # the walk drives the rate, mapped to J through the lag (q_r tau_r^2); for prm[49] s after
            # a data gap J itself walks (a thermal lag's shape is not known well enough to carry its
            # rate across the gap, and detection restarts there anyway)
            wf = 1.0 if i_r >= 0 and t_s[k] - t_gap >= prm[49] else 0.0
            if i_j >= 0:
                qc[i_j] = prm[2] + (1.0 - wf) * jq[k]
            if i_r >= 0:
                qc[i_r] = wf * jq[k] / (prm[47] * prm[47])
            if i_e >= 0:
                for i in range(3):
                    qc[i_e + i] = 2.0 * ve[k] / prm[5]
            qi0, qi1, qi2 = _inertia_torque_psd3(q, h, inertia, r_km[k - 1], use_gg, prm[22], prm[23], prm[26])
            wq = _converged_torque_weight(t_s[k - 1] - t_s[0], prm[38])
            qc[3] = prm[1] + wq * (prm[35] - prm[1]) + qi0 + prm[28]
            qc[4] = prm[1] + wq * (prm[36] - prm[1]) + qi1 + prm[29]
            qc[5] = prm[1] + wq * (prm[37] - prm[1]) + qi2 + prm[30]
            # while the data are rejected the model alone carries the attitude: widen it
            qa = prm[0] + (prm[24] if rejecting or gap[k] else 0.0)
            if gap[k]:
                # a data gap: the model alone carried the state across it, so restart detection
                # as at the pass start (a propagated error is not a disturbance)
                t_det0 = t_s[k]
                g[:] = 0.0
            qc[0] = qa
            qc[1] = qa
            qc[2] = qa
            nb_error_jacobian_into(F, q, h, inertia, r_km[k - 1], bg, dip_tot, use_gg, lay2, prm[5], prm[47])
            _phi_q(F, qc, dt, nsub, nd, m, Phi, Qd, F2, W, T, U, acc6)
            nb_propagate_state_into(q, h, inertia, r_km[k - 1], bg, dip_tot, use_gg, dt, nsub)
            if i_e >= 0:
                de = np.exp(-dt / prm[5])
                for i in range(3):
                    par[_PE + i] *= de
            if i_r >= 0:
                # J' = r, r' = -r / tau_r over the step (exact); the inertia of this step was J at its start
                dr = np.exp(-dt / prm[47])
                par[_PJ] += par[_PR] * prm[47] * (1.0 - dr)
                par[_PR] *= dr
            _sandwich_blocks(Phi, P, Qd, nd, m, T, U, acc6)
            if i_j >= 0 and transition[k]:
                P[i_j, i_j] += prm[7]
            if i_r >= 0 and transition[k]:
                P[i_r, i_r] += prm[48]
            if i_e >= 0 and ve[k] > ve[k - 1]:
                # entering a zone of larger field error: its variance at once, not after tau
                for i in range(3):
                    P[i_e + i, i_e + i] += ve[k] - ve[k - 1]
            nb_bound_state(h, P, inertia, prm[39], prm[40])
            _store_perm(phi[k - 1], Phi, ip, ident)
        for i in range(4):
            q_pred[k, i] = q[i]
        for i in range(3):
            h_pred[k, i] = h[i]
        for i in range(_NPAR):
            par_pred[k, i] = par[i]
        _store_perm(P_pred[k], P, ip, ident)
        # a rewind revisits samples: clear what the first visit wrote
        used[k] = False
        tripped[k] = False
        gated[k] = False
        forced[k] = False
        held[k] = False
        for i in range(3):
            innov[k, i] = np.nan
            s_pred[k, i] = np.nan
        if usable[k]:
            a00, a01, a02, a10, a11, a12, a20, a21, a22 = nb_dcm_elems(q[0], q[1], q[2], q[3])
            b0 = bref[k, 0] + par[_PE]
            b1 = bref[k, 1] + par[_PE + 1]
            b2 = bref[k, 2] + par[_PE + 2]
            zhat[0] = a00 * b0 + a10 * b1 + a20 * b2
            zhat[1] = a01 * b0 + a11 * b1 + a21 * b2
            zhat[2] = a02 * b0 + a12 * b1 + a22 * b2
            # d z / d dtheta = [zhat x]; d z / d e = R^T
            Hm[0, 1] = -zhat[2]
            Hm[0, 2] = zhat[1]
            Hm[1, 0] = zhat[2]
            Hm[1, 2] = -zhat[0]
            Hm[2, 0] = -zhat[1]
            Hm[2, 1] = zhat[0]
            if i_e >= 0:
                Hm[0, i_e], Hm[0, i_e + 1], Hm[0, i_e + 2] = a00, a10, a20
                Hm[1, i_e], Hm[1, i_e + 1], Hm[1, i_e + 2] = a01, a11, a21
                Hm[2, i_e], Hm[2, i_e + 1], Hm[2, i_e + 2] = a02, a12, a22
            if prm[32] > 0.0:
                linearisation_variance_nT2(zhat, P, Rnl)
                zz = zhat[0] * zhat[0] + zhat[1] * zhat[1] + zhat[2] * zhat[2]
                for i in range(3):
                    Rnl[i] = min(Rnl[i], prm[33] * (zz + 3.0 * zhat[i] * zhat[i]) / 4.0)
            for i in range(3):
                res[i] = z[k, i] - zhat[i]
                Rk[i] = (Rm + prm[32] * Rnl[i]) * rs[k]
                S[i] = _quad_h(Hm, i, P, hc, nh) + Rk[i]
                innov[k, i] = res[i]
                s_pred[k, i] = S[i]
            dewt = False
            use = True
            if det_on and usable[k] == 3:
                # known quiet (a re-run: the earlier run's smoothed attitude fits this sample): a full
                # update without the tests, the CUSUM restarted, so a state the disturbance left
                # wrong (a held spin axis) is corrected here instead of tripping the test for minutes
                g[:] = 0.0
                prev_trip = False
            elif det_on and (k <= block_until or usable[k] == 2):
                # re-run after a rewind: the stretch from the change point to the alarm
                tripped[k] = True
                use = False
                if prm[25] >= 0.0 and t_s[k] - last_full_t > prm[25]:
                    dewt = True
                    for i in range(3):
                        Rk[i] = (Rm + prm[32] * Rnl[i]) * rs[k] + prm[27] * max(max(S[i], prm[14]) * prm[15], res[i] * res[i])
            elif det_on and t_s[k] - t_det0 >= prm[12]:
                trip = False
                gate = False
                for i in range(3):
                    # the test asks whether this one innovation is consistent: its scatter, i.e.
                    # R with the per-sample white level, not the rate-scaled one of the update
                    s0 = max(S[i] - prm[34] * rs[k], prm[14])
                    llr = llr0 + 0.5 * res[i] * res[i] * (1.0 / s0 - 1.0 / (s0 * prm[15]))
                    g[i] = min(max(0.0, g[i] + llr), prm[17])
                    if g[i] > prm[16]:
                        trip = True
                    if abs(res[i]) > prm[13] * np.sqrt(S[i] - prm[34] * rs[k]):
                        gate = True
                if trip and not prev_trip and t_s[k] - (t_s[0] if snap_k < 0 else t_s[snap_k]) <= prm[20]:
                    # alarm onset: the samples since the change point were already absorbed;
                    # go back to the state there and propagate across without them
                    prev_trip = True
                    block_until = k
                    if snap_k < 0:
                        q[:] = q0
                        h[:] = h0
                        par[:] = par0
                        for a in range(n):
                            for b in range(n):
                                P[a, b] = 0.5 * (P0[perm[a], perm[b]] + P0[perm[b], perm[a]])
                    else:
                        q[:] = q_filt[snap_k]
                        h[:] = h_filt[snap_k]
                        par[:] = par_filt[snap_k]
                        for a in range(n):
                            for b in range(n):
                                P[a, b] = P_filt[snap_k, perm[a], perm[b]]
                    last_used_t = snap_t
                    last_full_t = min(last_full_t, snap_t)
                    nu_n = 0.0
                    k = snap_k + 1
                    continue
                prev_trip = trip
                tripped[k] = trip
                gated[k] = gate
                use = not (trip or gate)
                if trip and prm[25] >= 0.0 and t_s[k] - last_full_t > prm[25]:
                    # long disturbance (H1): update with the H1 variance (or the innovation's own
                    # size if larger) so the state stays locked instead of coasting for minutes
                    dewt = True
                    last_used_t = t_s[k]
                    for i in range(3):
                        Rk[i] = (Rm + prm[32] * Rnl[i]) * rs[k] + prm[27] * max(max(S[i], prm[14]) * prm[15], res[i] * res[i])
                if not use and not dewt and t_s[k] - last_used_t > prm[18]:
                    # persistent rejection: the filter, not the field, is wrong; resume
                    use = True
                    forced[k] = True
                    g[:] = 0.0
                    for i in range(3):
                        P[i, i] += prm[19]
                        P[3 + i, 3 + i] += prm[21] * inertia[i] * inertia[i]
                    for i in range(3):
                        S[i] = _quad_h(Hm, i, P, hc, nh) + Rk[i]
            for i in range(3):
                gout[k, i] = g[i]
            rejecting = not (use or dewt)
            Hu = Hm
            resu = res
            Rku = Rk
            if dewt and prm[41] > 0.5:
                # H1 update in the sheet frame (east, north, along B; east = the sheet axis with its
                # component along B removed): an oval-aligned current sheet's perturbation lies
                # along east, so north keeps most of its information (run_forward's sheet_axis_gcrs)
                ex = east[k, 0]
                ey = east[k, 1]
                ez = east[k, 2]
                eb0 = a00 * ex + a10 * ey + a20 * ez
                eb1 = a01 * ex + a11 * ey + a21 * ez
                eb2 = a02 * ex + a12 * ey + a22 * ez
                zn = np.sqrt(zhat[0] * zhat[0] + zhat[1] * zhat[1] + zhat[2] * zhat[2])
                u0 = zhat[0] / zn
                u1 = zhat[1] / zn
                u2 = zhat[2] / zn
                eu = eb0 * u0 + eb1 * u1 + eb2 * u2
                eb0 -= eu * u0
                eb1 -= eu * u1
                eb2 -= eu * u2
                en = np.sqrt(eb0 * eb0 + eb1 * eb1 + eb2 * eb2)
                if en > 1e-3 * np.sqrt(ex * ex + ey * ey + ez * ez) and en > 0.0:
                    Ecol[0, 0], Ecol[1, 0], Ecol[2, 0] = eb0 / en, eb1 / en, eb2 / en
                    Ecol[0, 2], Ecol[1, 2], Ecol[2, 2] = u0, u1, u2
                    Ecol[0, 1] = u1 * Ecol[2, 0] - u2 * Ecol[1, 0]
                    Ecol[1, 1] = u2 * Ecol[0, 0] - u0 * Ecol[2, 0]
                    Ecol[2, 1] = u0 * Ecol[1, 0] - u1 * Ecol[0, 0]
                    for j in range(3):
                        rn = 0.0
                        resr[j] = 0.0
                        for i in range(3):
                            rn += Ecol[i, j] * Ecol[i, j] * (Rm + prm[32] * Rnl[i]) * rs[k]
                            resr[j] += Ecol[i, j] * res[i]
                        for bb in range(nh):
                            b = hc[bb]
                            Hr[j, b] = Ecol[0, j] * Hm[0, b] + Ecol[1, j] * Hm[1, b] + Ecol[2, j] * Hm[2, b]
                        Sr[j] = _quad_h(Hr, j, P, hc, nh) + rn
                        Rr[j] = rn
                    # east: the H1 variance; north and along B: R plus what a current may put there,
                    # north the H1 variance too while its own innovations are inconsistent (a sheet
                    # not along east)
                    dtk = t_s[k] - t_s[k - 1] if k > 0 else 0.0
                    nu_n += min(1.0, dtk / prm[44]) * (resr[1] * resr[1] / Sr[1] - nu_n)
                    for j in range(3):
                        if j == 0 or (j == 1 and nu_n > prm[45]):
                            Rr[j] += prm[27] * max(max(Sr[j], prm[14]) * prm[15], resr[j] * resr[j])
                        else:
                            Rr[j] += prm[42] * resr[j] * resr[j] + prm[43] * resr[0] * resr[0]
                    Hu = Hr
                    resu = resr
                    Rku = Rr
            if use or dewt:
                if use:
                    used[k] = True
                    last_used_t = t_s[k]
                    last_full_t = t_s[k]
                    nu_n = 0.0
                for a in range(n):
                    dx[a] = 0.0
                for i in range(3):
                    # v = P h (h sparse; P exactly symmetric, so by rows), s = h^T v + R
                    for a in range(n):
                        v[a] = 0.0
                    for bb in range(nh):
                        b = hc[bb]
                        hb = Hu[i, b]
                        for a in range(n):
                            v[a] += hb * P[b, a]
                    s = Rku[i]
                    e = resu[i]
                    for bb in range(nh):
                        b = hc[bb]
                        s += Hu[i, b] * v[b]
                        e -= Hu[i, b] * dx[b]
                    for a in range(n):
                        K[a] = v[a] / s
                    # (with the sheet frame and deweight_hold_zone: inside the auroral zone only,
                    # where |east| > 1)
                    if dewt and hold_axis and (prm[41] < 0.5 or prm[46] < 0.5 or east[k, 0] * east[k, 0]
                                               + east[k, 1] * east[k, 1] + east[k, 2] * east[k, 2] > 1.0 + 1e-9):
                        held[k] = True
                        # H1-variance update of a spinner: phase, spin rate and inertia only; the
                        # spin-axis direction (tilt, transverse momentum) and the field-error
                        # states are held (a Schmidt update, exact in the Joseph form below)
                        for a in range(3):
                            if a != s_ax:
                                K[a] = 0.0
                                K[3 + a] = 0.0
                            if i_e >= 0:
                                K[i_e + a] = 0.0  # a field-error state that took up the FAC would
                                # pull the axis once full updates resume
                    for a in range(n):
                        dx[a] += K[a] * e
                    # Joseph form (I - K h^T) P (I - K h^T)^T + R K K^T = P - K v^T - v K^T + s K K^T;
                    # each element is the same expression as its mirror (exactly symmetric)
                    for a in range(n):
                        ka = K[a]
                        va = v[a]
                        for b in range(n):
                            P[a, b] = P[a, b] + (-(ka * v[b]) - va * K[b]) + s * (ka * K[b])
                # multiplicative reset q <- q ⊗ exp(dtheta / 2)
                q[0], q[1], q[2], q[3] = nb_quat_times_exp(q[0], q[1], q[2], q[3], dx[0], dx[1], dx[2])
                for i in range(3):
                    h[i] += dx[3 + i]
                if i_j >= 0:
                    par[_PJ] += dx[i_j]
                if i_r >= 0:
                    par[_PR] += dx[i_r]
                if i_e >= 0:
                    for i in range(3):
                        par[_PE + i] += dx[i_e + i]
                if i_m >= 0:
                    for i in range(3):
                        par[_PM + i] += dx[i_m + i]
                nb_bound_state(h, P, inertia, prm[39], prm[40])
        else:
            for i in range(3):
                gout[k, i] = g[i]
        for i in range(4):
            q_filt[k, i] = q[i]
        for i in range(3):
            h_filt[k, i] = h[i]
        for i in range(_NPAR):
            par_filt[k, i] = par[i]
        _store_perm(P_filt[k], P, ip, ident)
        if k > block_until and g[0] == 0.0 and g[1] == 0.0 and g[2] == 0.0:
            snap_k = k
            snap_t = last_used_t
        k += 1


# --------------------------------------------------------------------------------------------
# plain-Python reference of the same algorithm (readable matrix form)
# --------------------------------------------------------------------------------------------
def _linearisation_variance_reference(zhat, Pa):
    """``1/2 tr(M_i P_a M_i P_a)`` per axis in matrix form (:func:`linearisation_variance_nT2`)."""
    out = np.empty(3)
    for i in range(3):
        e = np.eye(3)[i]
        M = 0.5 * (np.outer(e, zhat) + np.outer(zhat, e)) - zhat[i] * np.eye(3)
        out[i] = 0.5 * np.trace(M @ Pa @ M @ Pa)
    return out


def _reference_kernel(t_s, z, bref, r_km, dip, usable, gap, transition, jq, ve, rs, east, inertia0, layout, q0, h0, par0, P0, prm):
    """Readable numpy version of :func:`_forward_kernel`; physics from the dynamics kernels'
    interpreted ``py_func``."""
    jac = nb_error_jacobian.py_func
    prop = nb_propagate_state.py_func
    nsubf = nb_n_substeps.py_func
    disc = nb_discretise.py_func
    qmul = nb_quat_mul.py_func
    expq = nb_rotvec_quat.py_func
    n, i_j, i_e, i_m, s_ax, i_r = (int(x) for x in layout)
    N = len(t_s)
    Rm = prm[6]
    qc = nb_process_noise_diag.py_func(layout, prm[0], prm[1], prm[2], prm[3], prm[4])
    out = {k: [] for k in ("qp", "hp", "pp", "qf", "hf", "pf", "Pp", "Pf", "innov", "S", "g",
                           "used", "trip", "gate", "forced", "held")}
    phis = np.zeros((N, n, n))
    q, h, par, P = q0.copy(), h0.copy(), par0.copy(), P0.copy()
    g = np.zeros(3)
    last_used_t = last_full_t = t_s[0]
    inertia = inertia0.copy()
    snap = (-1, q.copy(), h.copy(), par.copy(), P.copy(), last_used_t)
    block_until = -1
    prev_trip = False
    rejecting = False
    t_det0 = t_s[0]
    t_gap = -np.inf
    nu_n = 0.0
    k = 0
    while k < N:
        for lst in out.values():  # a rewind overwrites the re-run samples
            del lst[k:]
        if k > 0:
            dt = t_s[k] - t_s[k - 1]
            if i_j >= 0:
                inertia[s_ax] = par[_PJ]
            dip_tot = dip[k - 1] + par[_PM:_PM + 3]
            bg = bref[k - 1] + par[_PE:_PE + 3]
            nsub = nsubf(h, inertia, dt, prm[8], prm[9])
            if gap[k]:
                t_gap = t_s[k]
            wf = 1.0 if i_r >= 0 and t_s[k] - t_gap >= prm[49] else 0.0
            if i_j >= 0:
                qc[i_j] = prm[2] + (1.0 - wf) * jq[k]
            if i_r >= 0:
                qc[i_r] = wf * jq[k] / prm[47] ** 2
            if i_e >= 0:
                qc[i_e:i_e + 3] = 2.0 * ve[k] / prm[5]
            wq = _converged_torque_weight.py_func(t_s[k - 1] - t_s[0], prm[38])
            qc[3:6] = (prm[1] + wq * (prm[35:38] - prm[1])
                       + nb_inertia_torque_psd.py_func(q, h, inertia, r_km[k - 1], prm[10] > 0.5, prm[22], prm[23],
                                                       prm[26]) + prm[28:31])
            qc[0:3] = prm[0] + (prm[24] if rejecting or gap[k] else 0.0)
            if gap[k]:
                t_det0 = t_s[k]
                g = np.zeros(3)
            F = jac(q, h, inertia, r_km[k - 1], bg, dip_tot, prm[10] > 0.5, layout, prm[5], prm[47])
            levels = int(math.ceil(math.log2(nsub))) if nsub > 1 else 0
            Phi, Qd = disc(F, qc, dt / 2**levels)
            for _ in range(levels):
                Qd = Phi @ Qd @ Phi.T + Qd
                Phi = Phi @ Phi
            q, h = prop(q, h, inertia, r_km[k - 1], bg, dip_tot, prm[10] > 0.5, dt, nsub)
            if i_e >= 0:
                par[_PE:_PE + 3] *= np.exp(-dt / prm[5])
            if i_r >= 0:
                par[_PJ] += par[_PR] * prm[47] * (1.0 - np.exp(-dt / prm[47]))
                par[_PR] *= np.exp(-dt / prm[47])
            P = Phi @ P @ Phi.T + Qd
            if i_j >= 0 and transition[k]:
                P[i_j, i_j] += prm[7]
            if i_r >= 0 and transition[k]:
                P[i_r, i_r] += prm[48]
            if i_e >= 0 and ve[k] > ve[k - 1]:
                P[i_e:i_e + 3, i_e:i_e + 3] += (ve[k] - ve[k - 1]) * np.eye(3)
            P = 0.5 * (P + P.T)
            nb_bound_state.py_func(h, P, inertia, prm[39], prm[40])
            phis[k - 1] = Phi
        out["qp"].append(q.copy()); out["hp"].append(h.copy()); out["pp"].append(par.copy()); out["Pp"].append(P.copy())
        res = np.full(3, np.nan)
        S = np.full(3, np.nan)
        used = trip = gate = frc = held = False
        if usable[k]:
            A = nb_dcm.py_func(q)
            zhat = A.T @ (bref[k] + par[_PE:_PE + 3])
            H = np.zeros((3, n))
            H[:, 0:3] = np.array([[0, -zhat[2], zhat[1]], [zhat[2], 0, -zhat[0]], [-zhat[1], zhat[0], 0]])
            if i_e >= 0:
                H[:, i_e:i_e + 3] = A.T
            res = z[k] - zhat
            Rk = (Rm + prm[32] * np.minimum(_linearisation_variance_reference(zhat, P[0:3, 0:3]),
                                            prm[33] * (zhat @ zhat + 3.0 * zhat**2) / 4.0)) * rs[k]
            S = np.einsum("ia,ab,ib->i", H, P, H) + Rk
            dewt = False
            use = True

            r_lin = Rk.copy()

            def h1_variance():
                return r_lin + prm[27] * np.maximum(np.maximum(S, prm[14]) * prm[15], res**2)
            long_trip = prm[25] >= 0.0 and t_s[k] - last_full_t > prm[25]
            if prm[11] > 0.5 and usable[k] == 3:
                g = np.zeros(3)
                prev_trip = False
            elif prm[11] > 0.5 and (k <= block_until or usable[k] == 2):
                trip, use = True, False
                if long_trip:
                    dewt, Rk = True, h1_variance()
            elif prm[11] > 0.5 and t_s[k] - t_det0 >= prm[12]:
                s0 = np.maximum(S - prm[34] * rs[k], prm[14])
                s1 = s0 * prm[15]
                g = np.minimum(np.maximum(0.0, g + np.log(np.sqrt(s0 / s1)) + res**2 / (2 * s0) - res**2 / (2 * s1)), prm[17])
                trip = bool(np.any(g > prm[16]))
                gate = bool(np.any(np.abs(res) > prm[13] * np.sqrt(S - prm[34] * rs[k])))
                t_snap = t_s[0] if snap[0] < 0 else t_s[snap[0]]
                if trip and not prev_trip and t_s[k] - t_snap <= prm[20]:
                    prev_trip = True
                    block_until = k
                    k, q, h, par, P, last_used_t = snap[0] + 1, snap[1].copy(), snap[2].copy(), snap[3].copy(), snap[4].copy(), snap[5]
                    last_full_t = min(last_full_t, snap[5])
                    nu_n = 0.0
                    continue
                prev_trip = trip
                use = not (trip or gate)
                if trip and long_trip:
                    dewt, Rk, last_used_t = True, h1_variance(), t_s[k]
                if not use and not dewt and t_s[k] - last_used_t > prm[18]:
                    use, frc = True, True
                    g = np.zeros(3)
                    P[0:3, 0:3] += prm[19] * np.eye(3)
                    P[3:6, 3:6] += prm[21] * np.diag(inertia**2)
            rejecting = not (use or dewt)
            Hu, resu, Rku = H, res, Rk
            if dewt and prm[41] > 0.5:  # H1 update in the sheet frame (east, north, along B)
                e_g = east[k]
                e_b = A.T @ e_g
                u = zhat / np.linalg.norm(zhat)
                e_b = e_b - (e_b @ u) * u
                if np.linalg.norm(e_b) > 1e-3 * np.linalg.norm(e_g) and np.linalg.norm(e_b) > 0.0:
                    e_b = e_b / np.linalg.norm(e_b)
                    E = np.column_stack([e_b, np.cross(u, e_b), u])
                    Hu, resu = E.T @ H, E.T @ res
                    rn = (E**2).T @ r_lin
                    Sr = np.einsum("ia,ab,ib->i", Hu, P, Hu) + rn
                    dtk = t_s[k] - t_s[k - 1] if k > 0 else 0.0
                    nu_n += min(1.0, dtk / prm[44]) * (resu[1]**2 / Sr[1] - nu_n)
                    h1 = prm[27] * np.maximum(np.maximum(Sr, prm[14]) * prm[15], resu**2)
                    cross = prm[42] * resu**2 + prm[43] * resu[0]**2
                    Rku = rn + np.where([True, nu_n > prm[45], False], h1, cross)
            if use or dewt:
                if use:
                    used = True
                    last_used_t = last_full_t = t_s[k]
                    nu_n = 0.0
                dx = np.zeros(n)
                for i in range(3):
                    hv = Hu[i]
                    s = hv @ P @ hv + Rku[i]
                    K = P @ hv / s
                    if dewt and prm[31] > 0.5 and (prm[41] < 0.5 or prm[46] < 0.5 or east[k] @ east[k] > 1.0 + 1e-9):
                        # spinner H1 update: hold the axis and the field error (with deweight_sheet,
                        # inside the auroral zone only)
                        held = True
                        for a in range(3):
                            if a != layout[4]:
                                K[a] = K[3 + a] = 0.0
                            if i_e >= 0:
                                K[i_e + a] = 0.0
                    dx = dx + K * (resu[i] - hv @ dx)
                    IKH = np.eye(n) - np.outer(K, hv)
                    P = IKH @ P @ IKH.T + Rku[i] * np.outer(K, K)
                P = 0.5 * (P + P.T)
                q = qmul(q, expq(dx[0:3]))
                q = q / np.linalg.norm(q)
                h = h + dx[3:6]
                if i_j >= 0:
                    par[_PJ] += dx[i_j]
                if i_r >= 0:
                    par[_PR] += dx[i_r]
                if i_e >= 0:
                    par[_PE:_PE + 3] += dx[i_e:i_e + 3]
                if i_m >= 0:
                    par[_PM:_PM + 3] += dx[i_m:i_m + 3]
                nb_bound_state.py_func(h, P, inertia, prm[39], prm[40])
        for key, val in (("innov", res), ("S", S), ("g", g.copy()), ("used", used), ("trip", trip),
                         ("gate", gate), ("forced", frc), ("held", held), ("qf", q.copy()), ("hf", h.copy()),
                         ("pf", par.copy()), ("Pf", P.copy())):
            out[key].append(val)
        if k > block_until and np.all(g == 0.0):
            snap = (k, q.copy(), h.copy(), par.copy(), P.copy(), last_used_t)
        k += 1
    a = {k: np.array(v) for k, v in out.items()}
    return (a["qp"], a["hp"], a["pp"], a["qf"], a["hf"], a["pf"], a["Pp"], a["Pf"], phis, a["innov"], a["S"],
            a["g"], a["used"], a["trip"], a["gate"], a["forced"], a["held"])


# --------------------------------------------------------------------------------------------
# public forward pass
# --------------------------------------------------------------------------------------------
def _check_inputs(t_ns, b_body_meas_nT, b_ref_gcrs_nT, r_gcrs_km, eclipse, usable, inertia_kgm2, dipole_Am2):
    t = np.asarray(t_ns)
    if t.ndim != 1 or t.size < 2:
        raise InputError(f"t_ns must be a 1-D array of at least 2 epochs, got shape {t.shape}")
    if not np.issubdtype(t.dtype, np.integer):
        raise InputError(f"t_ns must be int64 UTC nanoseconds, got dtype {t.dtype}; convert with recon.time.to_ns")
    t = t.astype(np.int64)
    if np.any(np.diff(t) <= 0):
        k = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise InputError(f"t_ns must be strictly increasing; sample {k + 1} is not after sample {k}; "
                         "drop duplicates and sort (recon.ingest does)")
    N = t.size
    arrs = {}
    for name, v in (("b_body_meas_nT", b_body_meas_nT), ("b_ref_gcrs_nT", b_ref_gcrs_nT), ("r_gcrs_km", r_gcrs_km)):
        a = np.asarray(v, float)
        if a.shape != (N, 3):
            raise InputError(f"{name} must have shape ({N}, 3) to match t_ns, got {a.shape}")
        arrs[name] = a
    ecl = np.zeros(N, bool) if eclipse is None else np.asarray(eclipse, bool)
    use = np.ones(N, bool) if usable is None else np.asarray(usable, bool)
    for name, a in (("eclipse", ecl), ("usable", use)):
        if a.shape != (N,):
            raise InputError(f"{name} must have shape ({N},), got {a.shape}")
    inr = np.asarray(inertia_kgm2, float)
    if inr.shape != (3,) or np.any(~np.isfinite(inr)) or np.any(inr <= 0):
        raise InputError(f"inertia_kgm2 must be 3 positive principal moments (kg m^2), got {inertia_kgm2!r}")
    if dipole_Am2 is None:
        dip = np.zeros((N, 3))
    else:
        dip = np.asarray(dipole_Am2, float)
        if dip.shape != (N, 3):
            raise InputError(f"dipole_Am2 must have shape ({N}, 3), got {dip.shape}")
        dip = np.where(np.isfinite(dip), dip, 0.0)
    # a bad sample becomes a flag, never a crash
    use = use & np.all(np.isfinite(arrs["b_body_meas_nT"]), axis=1) & np.all(np.isfinite(arrs["b_ref_gcrs_nT"]), axis=1)
    bad_r = ~np.all(np.isfinite(arrs["r_gcrs_km"]), axis=1)
    r = arrs["r_gcrs_km"].copy()
    if bad_r.any():
        if bad_r.all():
            raise InputError("r_gcrs_km has no finite sample; the orbit could not be computed")
        good = np.flatnonzero(~bad_r)
        for i in range(3):
            r[:, i] = np.interp(np.arange(N), good, r[good, i])
        use &= ~bad_r
    bref = np.where(np.isfinite(arrs["b_ref_gcrs_nT"]), arrs["b_ref_gcrs_nT"], 0.0)
    z = np.where(np.isfinite(arrs["b_body_meas_nT"]), arrs["b_body_meas_nT"], 0.0)
    return t, z, bref, r, ecl, use, inr, dip


def choose_layout(kind: str, inertia_kgm2: np.ndarray, opts: EstimatorOptions) -> Layout:
    """Error-state layout for a spacecraft kind (inertia state for spinners, with its rate when
    the inertia is reset at eclipse transitions; residual dipole for gravity-gradient pointers;
    unless the options say otherwise).  ``opts`` resolved for the kind (:func:`resolve_options`)."""
    inertia_on = opts.inertia_state == "on" or (opts.inertia_state == "auto" and kind == "spinner")
    dipole_on = opts.dipole_states == "on" or (opts.dipole_states == "auto" and kind == "gravity_gradient")
    # the inertia's rate only with eclipse resets: the thermal lag it models follows a transition (a
    # pointer's random-constant moment has neither; the inert state cost the orsted day run 1.2 s)
    return make_layout(inertia_on, opts.field_error_states, dipole_on, int(np.argmax(inertia_kgm2)),
                       inertia_rate_state=inertia_on and opts.inertia_rate_state and opts.eclipse_resets)


def initial_covariance(layout: Layout, inertia: np.ndarray, att_sigma_rad: float, rate_sigma_rad_s: float,
                       opts: EstimatorOptions, w0_body_rad_s=None, in_walk: float = 0.0) -> np.ndarray:
    """Initial error covariance: attitude and rates independent, rates mapped to momentum
    (``sigma_h = I sigma_w``).  With a spin-axis inertia state, ``h_s = J w_s`` with ``J`` and
    ``w_s`` independent, so ``var h_s = (J sigma_w)^2 + (w_s sigma_J)^2`` and
    ``cov(h_s, J) = w_s sigma_J^2``: only ``h/J`` is known from the spin rate, and a prior on
    ``h`` alone would pin ``J`` to ``sigma_w / w`` (overconfident inertia).  The inertia's rate
    (if a state) starts with ``in_walk`` (0-1) times a transition's reset variance when the start
    lies inside a thermal-lag window (after an eclipse transition, e.g. a filter that starts after
    the pass start: :func:`rate_prior_scale`), and at least ``inertia_rate_prior_sigma_kgm2``."""
    d = np.zeros(layout.n)
    d[0:3] = att_sigma_rad**2
    d[3:6] = (inertia * rate_sigma_rad_s) ** 2
    if layout.i_j >= 0:
        d[layout.i_j] = opts.inertia_sigma_kgm2**2
    if layout.i_r >= 0:
        v = max(float(in_walk) * opts.inertia_rate_reset_sigma_kgm2 ** 2, opts.inertia_rate_prior_sigma_kgm2 ** 2)
        d[layout.i_r] = v / opts.inertia_rate_tau_s ** 2
    if layout.i_e >= 0:
        d[layout.i_e:layout.i_e + 3] = opts.field_error_sigma_nT**2
    if layout.i_m >= 0:
        d[layout.i_m:layout.i_m + 3] = opts.dipole_sigma_Am2**2
    P = np.diag(d)
    if layout.i_j >= 0 and w0_body_rad_s is not None:
        s, ij = layout.spin_axis, layout.i_j
        ws = float(np.asarray(w0_body_rad_s, float)[s])
        P[3 + s, 3 + s] += (ws * opts.inertia_sigma_kgm2) ** 2
        P[3 + s, ij] = P[ij, 3 + s] = ws * opts.inertia_sigma_kgm2**2
    return P


def inertia_walk_psd(t_ns, eclipse, options: EstimatorOptions,
                     transition_before_ns: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Eclipse transitions ``(N,)`` bool (the inertia covariance is reset there, thesis 7.3.1) and
    the spin-axis inertia random-walk PSD ``(N,)`` kg^2 m^4 / s: after each transition the inertia
    may keep drifting (thermal lag), a random walk whose variance over ``inertia_window_s`` equals
    the reset variance; elsewhere a random constant.  With the inertia-rate state the filter puts
    this PSD on the rate instead (``jq / inertia_rate_tau_s^2``: the same J variance over times
    longer than the rate's correlation time), except after a data gap.  ``transition_before_ns``:
    the last eclipse transition before ``t_ns[0]`` (UTC ns; from the orbit, e.g.
    :attr:`recon.pipeline.PassInputs.eclipse_before_ns`): a pass that starts inside its window
    walks for the rest of it."""
    t = np.asarray(t_ns, np.int64)
    ecl = np.asarray(eclipse, bool)
    t_s = (t - t[0]) * 1e-9
    transition = np.zeros(t.size, bool)
    transition[1:] = ecl[1:] != ecl[:-1]
    if not options.eclipse_resets:
        transition[:] = False
    jq = np.zeros(t.size)
    if options.inertia_window_s > 0 and options.eclipse_resets and transition_before_ns is not None:
        sel = t < int(transition_before_ns) + int(options.inertia_window_s * 1e9)
        jq[sel] += options.inertia_reset_sigma_kgm2**2 / options.inertia_window_s
    if options.inertia_window_s > 0:
        for k in np.flatnonzero(transition):
            sel = (t_s >= t_s[k]) & (t_s < t_s[k] + options.inertia_window_s)
            jq[sel] += options.inertia_reset_sigma_kgm2**2 / options.inertia_window_s
    return transition, jq


def rate_prior_scale(t_ns, k: int, transition, options: EstimatorOptions, transition_before_ns=None) -> float:
    """The share of a transition's rate reset variance that a filter starting at sample ``k`` of
    ``t_ns (N,)`` gets: ``exp(-2 dt / inertia_rate_tau_s)`` for the time ``dt`` since the last eclipse
    transition at or before it (``transition (N,)`` bool, or ``transition_before_ns``, before the
    first sample), as the rate itself would have decayed since its reset; 0 outside the
    ``inertia_window_s`` (or without resets).  Against the full reset at every start inside a window
    (twenty-sixth session): freja 600 s seed 8 0.33 -> 0.23 deg, the other Monte Carlo passes within
    0.05 deg."""
    if not options.eclipse_resets or options.inertia_window_s <= 0:
        return 0.0
    t = np.asarray(t_ns, np.int64)
    before = np.flatnonzero(np.asarray(transition, bool)[:k + 1])
    t_tr = int(t[before[-1]]) if before.size else transition_before_ns
    if t_tr is None:
        return 0.0
    dt = (int(t[k]) - int(t_tr)) * 1e-9
    if dt < 0 or dt >= options.inertia_window_s:
        return 0.0
    return float(np.exp(-2.0 * dt / options.inertia_rate_tau_s))


def run_forward(t_ns, b_body_meas_nT, b_ref_gcrs_nT, r_gcrs_km, eclipse, usable, inertia_kgm2, *,
                q0, w0_body_rad_s, P0=None, att_sigma0_rad=math.radians(5.0), rate_sigma0_rad_s=1e-3,
                layout: Layout | None = None, kind: str = "free", noise_nT: float = 1.0,
                options: EstimatorOptions = EstimatorOptions(), detector: DetectorOptions = DetectorOptions(),
                dipole_Am2=None, par0=None, reference: bool = False, field_var_extra_nT2=None,
                inertia_walk=None, mag_lat_deg=None, flagged=None, released=None, out=None, r_scale=None,
                rate_hz: float | None = None, sheet_axis_gcrs=None) -> ForwardPass:
    """Forward MEKF pass over ``N`` samples.

    Inputs: ``t_ns (N,)`` int64 UTC ns; ``b_body_meas_nT (N,3)`` calibrated field, body;
    ``b_ref_gcrs_nT (N,3)`` reference (IGRF) field, GCRS; ``r_gcrs_km (N,3)``; ``eclipse, usable
    (N,)`` bool; ``inertia_kgm2 (3,)`` principal moments (body axes are principal axes);
    ``q0 (4,)`` q_gcrs_from_body and ``w0_body_rad_s (3,)`` at ``t_ns[0]``; ``dipole_Am2 (N,3)``
    magnetorquer telemetry (body) or None.  ``reference=True`` runs the plain-Python path.
    ``field_var_extra_nT2 (N,)`` is added to the field-error variance of each sample;
    ``inertia_walk`` = ``(transition, jq)`` replaces :func:`inertia_walk_psd` of these samples
    (a segment of a longer pass keeps the pass's eclipse transitions and thermal-lag windows);
    ``mag_lat_deg (N,)`` geomagnetic latitude for the auroral zone (see :func:`auroral_weight`);
    ``flagged (N,)`` usable samples already found disturbed: treated like a CUSUM alarm (not
    used; with ``deweight`` an H1-variance update, for a spinner on phase and rate only).
    ``released (N,)`` usable samples already found quiet (:func:`_second_pass_flags`): used at
    full weight without the CUSUM test and the gate, the CUSUM restarted there (``flagged`` wins
    where both are set).
    ``out``: ``(P_pred, P_filt, phi)`` preallocated ``(N, n, n)`` arrays the pass writes into
    (compiled path only; :func:`estimate` passes views of whole-pass buffers).
    ``sheet_axis_gcrs (N,3)``: the direction along which a current sheet's perturbation lies
    (geomagnetic east, :func:`recon.pipeline.magnetic_east_gcrs`; default ``B_ref x r``), for the
    H1 updates in the sheet frame (``DetectorOptions.deweight_sheet``).
    ``r_scale (N,)`` multiplies each step's measurement variance (sensor noise, white reference
    error and the linearisation term, each modelled independent from sample to sample): ``1/n``
    for a step that is the mean of ``n`` samples (:mod:`recon.blocks`);
    ``rate_hz`` the sample rate that variance belongs to (default: the rate of ``t_ns``).
    """
    t, z, bref, r, ecl, use, inr, dip = _check_inputs(t_ns, b_body_meas_nT, b_ref_gcrs_nT, r_gcrs_km,
                                                      eclipse, usable, inertia_kgm2, dipole_Am2)
    if noise_nT <= 0 or not np.isfinite(noise_nT):
        raise InputError(f"noise_nT must be a positive number of nT, got {noise_nT!r}")
    options = resolve_options(options, kind)
    lay = layout or choose_layout(kind, inr, options)
    q0 = np.asarray(q0, float)
    q0 = q0 / np.linalg.norm(q0)
    h0 = inr * np.asarray(w0_body_rad_s, float)
    if par0 is None:
        par0 = np.zeros(_NPAR)
        par0[_PJ] = inr[lay.spin_axis]
    par0 = np.asarray(par0, float).copy()
    if par0.shape != (_NPAR,):
        raise InputError(f"par0 must be ({_NPAR},) [J, e_gcrs_nT(3), m_body_Am2(3), r], got shape {par0.shape}")
    if lay.i_j >= 0:
        # the initial rate guess keeps its meaning w = h / I with the initial inertia
        h0[lay.spin_axis] = par0[_PJ] * np.asarray(w0_body_rad_s, float)[lay.spin_axis]
    t_s = (t - t[0]) * 1e-9
    if inertia_walk is None:
        transition, jq = inertia_walk_psd(t, ecl, options)
    else:
        transition, jq = (np.asarray(a) for a in inertia_walk)
    if P0 is None:
        P0 = initial_covariance(lay, inr, att_sigma0_rad, rate_sigma0_rad_s, options, w0_body_rad_s,
                                in_walk=rate_prior_scale(t, 0, transition, options))
    ve = field_error_variance_nT2(bref, r, options, mag_lat_deg)
    if field_var_extra_nT2 is not None:
        ve = ve + np.asarray(field_var_extra_nT2, float)
    if rate_hz is None:
        rate_hz = 1.0 / max(float(np.median(np.diff(t_s))), 1e-9) if t_s.size > 1 else 1.0
    if r_scale is None:
        rs = np.ones(t.size)
    else:
        rs = np.ascontiguousarray(r_scale, dtype=float)
        if rs.shape != (t.size,) or not np.all(rs > 0):
            raise InputError(f"r_scale must be ({t.size},) positive numbers (1/samples averaged per step)")
    prm = _params(options, detector, noise_nT, options.gravity_gradient, inr, lay.spin_axis, kind, rate_hz)
    prm[40] = max(RATE_CAP_FACTOR * float(np.max(np.abs(np.asarray(w0_body_rad_s, float)))), RATE_CAP_MIN_RAD_S)
    kern = _reference_kernel if reference else _forward_kernel
    use_code = use.astype(np.int8)  # 0 unusable, 1 usable, 2 usable but flagged disturbed, 3 known quiet
    if released is not None:
        use_code[np.asarray(released, bool) & use] = 3
    if flagged is not None:
        fl = np.asarray(flagged, bool) & use
        if _deweight_on(detector, kind):
            use_code[fl] = 2
        else:  # no H1 updates: the flagged samples are simply not used (bridged on the dynamics)
            use_code[fl] = 0
    east = np.zeros((t.size, 3))
    if sheet_frame_on(detector, kind):
        # unit sheet axis times 1 + the auroral-zone weight (the kernel holds a spinner's axis where
        # |east| > 1); without sheet_axis_gcrs the normal to the horizontal model field, B x r
        e = np.cross(bref, r) if sheet_axis_gcrs is None else np.asarray(sheet_axis_gcrs, dtype=float)
        if e.shape != (t.size, 3):
            raise InputError(f"sheet_axis_gcrs must be ({t.size}, 3), got {e.shape}")
        with np.errstate(invalid="ignore", divide="ignore"):
            e = e / np.linalg.norm(e, axis=1, keepdims=True)
        e *= 1.0 + auroral_weight(bref, r, options, mag_lat_deg)[:, None]
        east = np.ascontiguousarray(np.where(np.isfinite(e), e, 0.0))
    gap = np.zeros(t.size, np.int8)  # 1: the sample ends a data gap longer than detector.gap_reset_s
    gap[1:] = np.diff(t_s) > detector.gap_reset_s
    outs = kern(t_s, np.ascontiguousarray(z), np.ascontiguousarray(bref), np.ascontiguousarray(r),
                np.ascontiguousarray(dip), use_code, gap, transition, jq, ve, rs, east, inr.copy(), lay.as_array(), q0, h0, par0,
                np.ascontiguousarray(P0, dtype=float), prm, **({} if out is None or reference else {"out": out}))
    (qp, hp, pp, qf, hf, pf, Pp, Pf, phi, innov, S, g, used, trip, gate, frc, held) = outs
    return ForwardPass(t_ns=t, layout=lay, inertia_kgm2=inr, q_pred=qp, h_pred=hp, par_pred=pp, q_filt=qf,
                       h_filt=hf, par_filt=pf, P_pred=Pp, P_filt=Pf, phi=phi, innov_nT=innov, s_pred_nT2=S,
                       cusum_g=g, used=used, tripped=trip, gated=gate, forced=frc, h1_held=held,
                       released=use_code == 3,
                       transition=(np.asarray(transition, bool).copy() if lay.i_j >= 0 and options.eclipse_resets
                                   and options.smoother_transition_cut and np.any(transition) else None))


def run_forward_reference(*args, **kwargs) -> ForwardPass:
    """:func:`run_forward` on the plain-Python path."""
    kwargs["reference"] = True
    return run_forward(*args, **kwargs)


# --------------------------------------------------------------------------------------------
# the estimator entry point
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Event:
    """An interval worth reporting: ``kind`` is "disturbance", "divergence", "resume" (a forced
    restart of updates after a long rejection) or "eclipse_transition"."""

    kind: str
    start_ns: int
    stop_ns: int
    detail: str = ""


@dataclass(frozen=True)
class Estimate:
    """Result of :func:`estimate`, all time-first at every input sample.

    Smoothed: ``q_gcrs_from_body (N,4)`` (qw >= 0), ``w_body_rad_s (N,3)``, ``sigma_body_deg
    (N,3)`` (1-sigma about body axes), ``spin_inertia_kgm2 (N,)`` (+ ``_sigma``), ``residual_body_nT
    (N,3)`` = measured - R(q)^T b_ref (IGRF only), ``field_error_gcrs_nT (N,3)`` (the estimated
    reference-field error), ``dipole_body_Am2 (N,3)``.  Filtered (forward): ``q_filt, w_filt,
    sigma_filt_deg``.  Detection: ``disturbed (N,)`` (flagged and not used), ``cusum (N,3)``,
    ``innov_nT, nu (N,3)`` (innovations, normalised), ``used (N,)``.  ``events``, ``log``
    (human-readable decisions and convergence), ``converged_ns`` (first time the attitude sigma
    stays below the convergence limit; None if never), ``forward`` and ``smoothed`` raw objects."""

    t_ns: np.ndarray
    q_gcrs_from_body: np.ndarray
    w_body_rad_s: np.ndarray
    sigma_body_deg: np.ndarray
    spin_inertia_kgm2: np.ndarray
    spin_inertia_sigma_kgm2: np.ndarray
    residual_body_nT: np.ndarray
    field_error_gcrs_nT: np.ndarray
    dipole_body_Am2: np.ndarray
    q_filt: np.ndarray
    w_filt: np.ndarray
    sigma_filt_deg: np.ndarray
    disturbed: np.ndarray
    cusum: np.ndarray
    innov_nT: np.ndarray
    nu: np.ndarray
    used: np.ndarray
    events: tuple
    log: tuple
    converged_ns: int | None
    forward: ForwardPass = field(repr=False)
    smoothed: object = field(repr=False)
    attitude_cov_rad2: np.ndarray | None = field(default=None, repr=False)  # (N,3,3) body, rad^2: the
    # smoothed attitude block plus the mixture and consider terms (what sigma_body_deg reports)
    finish: object = field(default=None, repr=False, compare=False)  # pending covariance terms (see below)
    start_index: int = 0  # the sample the filter started from (> 0: a quiet start inside the pass)
    quiet_flagged: np.ndarray | None = field(default=None, repr=False)  # (N,) bool: samples the filter did
    # not use that the second pass's backward test found quiet (not in ``disturbed``); a re-estimate
    # takes them with the flags (exclude=disturbed | quiet_flagged, quiet_flagged=...)
    released: np.ndarray | None = field(default=None, repr=False)  # (N,) bool: samples of first-pass alarms
    # the second pass found quiet and used untested (DetectorOptions.release_quiet); pass to a re-estimate
    reported: np.ndarray | None = field(default=None, repr=False)  # (N,) bool: samples in ``disturbed`` for
    # the sheet edges around them only (DetectorOptions.step_edges = "report"), processed as without the
    # flag; a re-estimate takes them out of ``exclude`` and reports them again (reported=...)
    alternatives_q: np.ndarray | None = field(default=None, repr=False)  # (N,K,4) smoothed attitudes of the K
    # initial hypotheses in the reported covariance's mixture term, ``alternatives_weight (K,)`` their
    # whole-pass weights, ``alternatives_label``: a re-estimate from this estimate's state carries them
    # (estimate(..., alternatives=Estimate.alternatives()))
    alternatives_weight: tuple = field(default=(), repr=False)
    alternatives_label: tuple = field(default=(), repr=False)

    def alternatives(self) -> tuple | None:
        """``(labels, weights, q (N,K,4))`` of the mixture term's hypotheses, for :func:`estimate`'s
        ``alternatives``; None when there are none."""
        if self.alternatives_q is None or not self.alternatives_weight:
            return None
        return self.alternatives_label, self.alternatives_weight, self.alternatives_q

    def with_covariance_terms(self) -> "Estimate":
        """This estimate with the covariance terms the filter does not carry (hypothesis mixture,
        undetected-current and calibration consider runs) in ``sigma_body_deg`` and
        ``attitude_cov_rad2``; ``estimate(..., covariance_terms=False)`` defers them so a caller
        that may re-estimate (the pipeline's calibration refinement) pays for them once."""
        return self if self.finish is None else self.finish()

    def release_covariances(self) -> tuple["Estimate", tuple | None]:
        """``(estimate, buffers)``: this estimate without the per-sample covariances and transitions
        of its raw ``forward`` / ``smoothed`` passes (set to None), and those ``(N, n, n)`` arrays
        ``(P_pred, P_filt, phi, P_smoothed)`` for ``estimate(..., buffers=...)`` to overwrite.
        Every product field (``sigma_body_deg``, ``attitude_cov_rad2``, ...) is its own array and
        stays valid, as do the pending covariance terms.  ``buffers`` is None when the arrays are
        not whole-pass buffers (e.g. a re-estimate that already reused them)."""
        fw, sm = self.forward, self.smoothed
        if fw is None or fw.P_pred is None:
            return self, None
        bufs = (fw.P_pred, fw.P_filt, fw.phi, sm.P)
        try:
            bufs = _check_buffers(bufs, fw.t_ns.size, fw.layout.n)  # the filter's steps (block means: fewer)
        except ValueError:
            bufs = None
        if bufs is not None and len({a.ctypes.data for a in bufs}) < 4:
            bufs = None
        est = replace(self, forward=replace(fw, P_pred=None, P_filt=None, phi=None), smoothed=replace(sm, P=None))
        return est, bufs


def _hypothesis_P0(hy, lay: Layout, inr: np.ndarray, att_sigma_rad: float, rate_sigma_rad_s: float,
                   opts: EstimatorOptions, in_walk: float = 0.0) -> np.ndarray:
    """Initial covariance for a hypothesis (momentum prior correlated with J, see initial_covariance),
    plus the hypothesis' own attitude covariance (``att_cov_extra_rad2``, e.g. the spin-axis fit's
    weak direction) unless ``[estimator] att_sigma0_deg`` sets the start sigma."""
    P = initial_covariance(lay, inr, att_sigma_rad, rate_sigma_rad_s, opts, hy.w_body_rad_s, in_walk)
    extra = hy.att_cov_extra_rad2
    if extra is not None and not opts.att_sigma0_deg > 0:
        P[0:3, 0:3] += 0.5 * (extra + extra.T)
    return P


# chi-square(3) 99.73 % point (the 3-sigma probability of one Gaussian coordinate)
SPLIT_CHI2 = 14.16
# ... of d against P_f - P_s + SPLIT_FLOOR P_f (smoother_filter_split): a floor where P_s ~ P_f
SPLIT_FLOOR = 0.01


def _mahalanobis3(S: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``d^T S^-1 d`` for symmetric ``S (N,3,3)`` and ``d (N,3)``: the adjugate over the
    determinant where ``S`` is well conditioned (det > 1e-9 (tr S / 3)^3), a pseudo-inverse
    elsewhere (a singular covariance tests the directions it has, not none).  The closed form is
    ~20x faster than a batched SVD over a day of samples.  ``S`` is taken in units of its largest
    element first (the test is scale-free), so that a lost filter's covariance (1e100 rad^2 and
    more) does not overflow the cofactors."""
    from .smoother import largest_element

    unit = largest_element(S)
    Sn = S / unit[:, None, None]
    a, b, c = Sn[:, 0, 0], Sn[:, 0, 1], Sn[:, 0, 2]
    e, f, i = Sn[:, 1, 1], Sn[:, 1, 2], Sn[:, 2, 2]
    A, B, C = e * i - f * f, c * f - b * i, b * f - c * e  # cofactors (symmetric adjugate)
    E, F, I = a * i - c * c, b * c - a * f, a * e - b * b
    det = a * A + b * B + c * C
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    q = A * x * x + E * y * y + I * z * z + 2.0 * (B * x * y + C * x * z + F * y * z)
    tr = (a + e + i) / 3.0
    good = (det > 1e-9 * tr ** 3) & (tr > 0)
    out = np.empty(d.shape[0])
    out[good] = q[good] / det[good] / unit[good]
    if not good.all():
        Pi = np.linalg.pinv(S[~good], hermitian=True)
        out[~good] = np.einsum("ni,nij,nj->n", d[~good], Pi, d[~good])
    return out


def smoother_filter_split(q_filt: np.ndarray, P_filt_att: np.ndarray, q_smooth: np.ndarray,
                          P_smooth_att: np.ndarray) -> tuple[np.ndarray, int]:
    """Consistency of the smoothed with the filtered attitude, and the covariance that covers a
    failure.  With a right model the smoothed-minus-filtered error ``d = rotvec(q_f^-1 q_s)`` (body,
    rad) has covariance ``P_f - P_s``, so ``d^T (P_f - P_s + f P_f)^-1 d`` beyond the chi-square(3)
    99.73 % point (:data:`SPLIT_CHI2`; ``f`` = :data:`SPLIT_FLOOR` where the smoother adds almost
    nothing) says the model is wrong there (measured: freja 1800 s seed 10, a rate the smoother bent
    by 80 urad/s before an eclipse exit put the phase 0.75 deg off at a 0.10 deg sigma, while the
    filter was right to 0.03 deg).  Against ``P_f`` alone (before 2026-12-24) a smoother that moved
    far where it adds little went unnoticed: freja 1800 s seed 17, the phase 0.16-0.36 deg off at
    a 0.05-0.14 deg sigma before an eclipse entry, from a filter right to 0.05 deg: a Mahalanobis
    distance of 2.0-3.6 against ``P_f``, 4.4-10.3 against ``P_f - P_s`` (medians per 100 s; 83 %
    within 3 sigma before, 96 % with this test).  At those samples ``d d^T`` is added
    to the smoothed attitude covariance (the second moment of the two estimates about the
    smoothed one, as for the hypothesis mixture).  ``q_* (N,4)``, ``P_*_att (N,3,3)`` rad^2.
    Returns ``(covariance (N,3,3), number of samples changed)``."""
    d = quat_to_rotvec(quat_multiply(quat_conj(np.asarray(q_filt, float)), np.asarray(q_smooth, float)))
    P_f = np.ascontiguousarray(P_filt_att, float)  # once: it is usually a strided view of (N, n, n)
    P = (1.0 + SPLIT_FLOOR) * P_f - np.asarray(P_smooth_att, float)
    ok = np.all(np.isfinite(d), axis=1) & np.all(np.isfinite(P.reshape(-1, 9)), axis=1)
    if ok.all():
        m2 = _mahalanobis3(0.5 * (P + np.swapaxes(P, 1, 2)), d)
    else:
        m2 = np.full(d.shape[0], np.nan)
        if ok.any():
            m2[ok] = _mahalanobis3(0.5 * (P[ok] + np.swapaxes(P[ok], 1, 2)), d[ok])
    bad = ok & (m2 > SPLIT_CHI2)
    if not bad.any():
        return P_smooth_att, 0
    out = np.array(P_smooth_att, float, copy=True)
    out[bad] += d[bad][:, :, None] * d[bad][:, None, :]
    return out, int(bad.sum())


def _score(fw: ForwardPass) -> float:
    """Negative log-likelihood per used scalar innovation over the second half of the window."""
    N = len(fw.t_ns)
    sel = fw.used.copy()
    sel[: N // 2] = False
    if sel.sum() < 5:
        return math.inf
    S = fw.s_pred_nT2[sel]
    r = fw.innov_nT[sel]
    if not np.all(S > 0):
        return math.nan  # a diverged run (its innovation variance lost): weight 0 (hypothesis_weights)
    return float(np.mean(r * r / S + np.log(S)))


def _robust_score(fw: ForwardPass, usable: np.ndarray, cap: float = 25.0, extra_var_nT2=None) -> float:
    """Mean robust NLL per scalar innovation over every usable sample of a pass (used or not):
    ``min(r^2/S, cap) + ln S``, with ``S`` raised by ``extra_var_nT2 (N,)`` where given; inf when
    fewer than 10 finite samples (a diverged run)."""
    S, r = fw.s_pred_nT2, fw.innov_nT
    if extra_var_nT2 is not None:
        S = S + np.asarray(extra_var_nT2, float)[:, None]
    ok = np.asarray(usable, bool) & np.all(np.isfinite(S), axis=1) & np.all(np.isfinite(r), axis=1) & np.all(S > 0, axis=1)
    if ok.sum() < 10:
        return math.inf
    return float(np.mean(np.minimum(r[ok] ** 2 / S[ok], cap) + np.log(S[ok])))


# the innovation sigma (nT) the whole-pass weighing adds where every run rejected the field: far
# above a field-aligned current (tens to hundreds of nT), far below a start degrees off (1 deg of a
# 40,000 nT field is 700 nT)
SHARED_REJECTION_SIGMA_NT = 1000.0


def shared_rejections(passes, usable: np.ndarray) -> np.ndarray:
    """(N,) bool: the usable samples that every forward pass of ``passes`` (runs of the same
    samples from different initial hypotheses) left out of its full-weight updates (flagged
    disturbed, tripped or gated).  There every run treats the field as disturbed, and how closely
    its H1 updates follow a current says little about its start (freja 1800 s seed 24 with every
    > 50 nT sample flagged: two spin axes 2.6 deg apart fitted the quiet samples equally, 0.04-0.08
    in ``r^2/S``, and the crossing's 2.4 against 3.5 gave them weights 0.992 / 0.008, the wrong one
    kept at 0 % within 3 sigma), so :func:`whole_pass_weights` counts only gross misfits there.  A
    sample that only some runs reject counts in full, so a run that rejects data is not rewarded."""
    u = np.asarray(usable, bool)
    rej = u.copy()
    for fw in passes:
        rej &= ~np.asarray(fw.used, bool)
    return rej


def whole_pass_weights(passes, usable: np.ndarray, span_s: float, corr_s: float, log_prior=None) -> np.ndarray:
    """Posterior weights (:func:`hypothesis_weights`) of the initial hypotheses whose whole-pass
    forward runs are ``passes``, from :func:`whole_pass_scores` over the ``usable (N,)`` samples:
    where every run rejected the field a run's state counts only when it is off by far more than a
    current."""
    return hypothesis_weights(whole_pass_scores(passes, usable), span_s, corr_s, log_prior)


def field_error_excess(field_error_nT: np.ndarray, usable: np.ndarray, var_nT2: np.ndarray) -> float:
    """``max(0, m - 1)`` with ``m`` the mean over the ``usable (N,)`` samples and three axes of
    ``e^2 / var``: how far a run's smoothed field-error trajectory ``e (N,3)`` nT exceeds its
    stationary Gauss-Markov prior ``N(0, var (N,))``, per scalar, in the units of
    :func:`_robust_score` (twice a negative log density; :func:`hypothesis_weights` tempers it like
    the innovations, one independent value per axis per correlation time, when added to the
    :func:`whole_pass_scores` given to it).  A trajectory within its
    prior (``m <= 1``) adds nothing: there the split of the same residual between attitude and field
    error is no evidence.  The innovation likelihood alone hardly sees an excess: a filter started
    from a wrong spin axis tracks the field by carrying the difference in its field-error states, a
    few nT per step within their process noise (freja 600 s seed 29: a hypothesis 20 deg off fitted
    its innovations to 6.4 nT RMS against the right one's 4.4, scores 5.47 / 5.29, with m = 5.7
    against 0.16).  Non-finite samples are left out; 0 without any; ``inf`` for a lost run whose
    field error overflows its square (:func:`hypothesis_weights` gives it weight 0)."""
    e = np.asarray(field_error_nT, float)
    ok = np.asarray(usable, bool) & np.all(np.isfinite(e), axis=1)
    if not ok.any():
        return 0.0
    with np.errstate(over="ignore"):
        return max(0.0, float(np.mean(e[ok] ** 2 / np.asarray(var_nT2, float)[ok, None])) - 1.0)


def _scored_span_s(t_ns) -> float:
    """Length of the stretch :func:`_score` uses (the second half of the window), s."""
    return 0.5 * (int(t_ns[-1]) - int(t_ns[0])) * 1e-9


def hypothesis_weights(scores, span_s: float, corr_s: float, log_prior=None) -> np.ndarray:
    """Posterior weights of initial hypotheses from their mean NLL per innovation ``scores``
    (:func:`_score`), tempered for correlated innovations: the log-likelihood of a hypothesis is
    ``-0.5 * score * n_eff`` with ``n_eff = 3 max(1, span_s / corr_s)`` independent innovations
    (three axes, one per correlation time), not one per sample -- counting every sample would
    make a 1e-3 nT-level preference look like certainty.  NaN scores (diverged runs) get 0.
    ``log_prior``: the hypotheses' prior log-probabilities (``Hypothesis.log_prior``), added."""
    sc = np.asarray(scores, float)
    n_eff = 3.0 * max(1.0, span_s / corr_s)
    ll = np.where(np.isfinite(sc), -0.5 * sc * n_eff, -np.inf)
    if log_prior is not None:
        ll = ll + np.asarray(log_prior, float)
    if not np.any(np.isfinite(ll)):
        return np.full(sc.size, 1.0 / sc.size)
    w = np.exp(ll - np.max(ll))
    return w / w.sum()


def _rms_deg(d: np.ndarray) -> float:
    """RMS angle (deg) of the rotation vectors ``d (N,3)`` rad."""
    return math.degrees(float(np.sqrt(np.mean(np.sum(d * d, 1)))))


def perpendicular_attitude_variance_nT2(P_att_rad2: np.ndarray, b_body_nT: np.ndarray) -> np.ndarray:
    """(N,) nT^2: the variance an attitude error ``dtheta ~ N(0, P)`` (body, rad) puts into the
    field ``b (N,3)`` (body, nT), summed over the two directions perpendicular to it:
    ``tr([b x] P [b x]^T) = |b|^2 (tr P - u^T P u)``, ``u = b / |b|`` (isotropic ``P = s^2 I``:
    ``2 s^2 |b|^2``).  Non-finite covariances give NaN."""
    P = np.asarray(P_att_rad2, float)
    b = np.asarray(b_body_nT, float)
    bn2 = np.einsum("ni,ni->n", b, b)
    return np.maximum(bn2 * np.trace(P, axis1=1, axis2=2) - np.einsum("ni,nij,nj->n", b, P, b), 0.0)


def second_pass_anomaly_nT(t_ns, z_body_nT, b_ref_gcrs_nT, use, q_gcrs_from_body, field_error_gcrs_nT, kind: str,
                           window_s: float) -> tuple:
    """The second pass's anomaly: ``(an (N,), res (N,3), res_e (N,3), b_model (N,3))``, nT, body.

    ``res = z - A^T b_ref`` against the smoothed attitude ``A`` (``q_gcrs_from_body (N,4)``),
    ``res_e = z - A^T (b_ref + e)`` against the smoothed attitude and field-error states ``e
    (N,3)`` GCRS, ``b_model = A^T b_ref``; ``an`` the magnitude of the high-passed part of one of
    them perpendicular to the field (:func:`recon.detect.perpendicular_anomaly_nT`, ``window_s``)
    over the ``use (N,)`` samples.  A pointer's is of ``res``: it turns once an orbit, so a slow
    reference error is slow in its body frame too and the high-pass removes it.  A spinner's is of
    ``res_e``: a reference error slow in GCRS turns at the spin rate in the body frame and passes
    the high-pass, so the error the smoother estimated is taken out first (freja 600 s seed 22: the
    field within 5-10 deg of the spin axis at the start, phase and field error hard to tell apart,
    80-100 nT of smoothed field error against an 85 nT limit flagged the first 62 quiet seconds;
    the re-run without them ended 2.3 deg off, 32 % within 3 sigma; with ``res_e`` 0.49 deg, 100 %)."""
    q_c = quat_conj(np.asarray(q_gcrs_from_body, float))
    b_model = quat_rotate(q_c, b_ref_gcrs_nT)
    res = z_body_nT - b_model
    res_e = z_body_nT - quat_rotate(q_c, np.asarray(b_ref_gcrs_nT, float) + field_error_gcrs_nT)
    x = res_e if kind == "spinner" else res
    an = _detect.perpendicular_anomaly_nT(t_ns, np.where(np.asarray(use, bool)[:, None], x, np.nan), b_model, window_s)
    return an, res, res_e, b_model


def _second_pass_flags(t, z, bref, use, fw, sm, noise_nT, options, detector, zone=None, r_scale=None, rate_hz=None,
                       kind="free", backward=None):
    """Anomalies against the smoothed attitude (perpendicular, high-passed; a spinner's against the
    smoothed attitude and field-error states: :func:`second_pass_anomaly_nT`) and CUSUM runs
    extended to their change points; stretches longer than ``max_outage_s`` are not excluded (a
    first pass that lost lock is no basis for excluding data).  Then, inside ``zone (N,)`` (the
    auroral zone), crossings found by their current-sheet edges (:func:`recon.detect.step_crossings`
    on the perpendicular residual, a spinner's in GCRS): bounded by the edges seen, they may be longer.
    ``r_scale (N,)``/``rate_hz``: as in :func:`run_forward` (steps that are means of samples).
    Returns ``(flagged, released, quiet) (N,)`` bool: ``released`` the samples of this run's alarms
    (CUSUM runs) that the smoothed state explains: the tail of each run after its last sample with
    an anomaly, a sheet edge or a perpendicular residual against the smoothed attitude and field
    error above ``detector.release_floor_nT`` (within ``dilate_s``; tails of at least
    ``release_min_s``; ``detector.release_quiet``, for ``kind``), for the re-run to use at full
    weight without the test.  ``quiet``: the samples of alarms (CUSUM runs) that a detection run
    backward in time from the quiet data after them finds quiet (:func:`_backward_quiet`;
    ``backward(k, lo)`` gives the CUSUM alarms ``(k-lo+1,)`` bool of that run from the smoothed state
    at sample ``k`` back to sample ``lo``; None: no such samples).  They are for the report only: the
    re-run processes them as it would without them (flagged, or tripping its own test), because the
    filter's state after a crossing whose current it partly absorbed is not fit to use them at full
    weight (freja 1800 s seed 10: 0.127 -> 0.180 deg and 83 % within 3 sigma when they were
    released); where the re-run does not use them, they are not reported disturbed."""
    rs = np.ones(t.size) if r_scale is None else np.asarray(r_scale, float)
    reported = np.zeros(t.size, bool)
    an, res, res_e, bmod = second_pass_anomaly_nT(t, z, bref, use, sm.q_gcrs_from_body, sm.field_error_gcrs_nT, kind,
                                                  detector.anomaly_window_s)
    # expected scatter of the high-passed perpendicular residual: sensor + white reference error
    # (two perpendicular components) and the smoothed attitude error's part perpendicular to the
    # field, var(dtheta x b) summed over both = |b|^2 (tr P - u^T P u), u = b/|b|: a rotation about
    # the field moves nothing (a pointer's yaw sigma is degrees where the field lies along the boom)
    sig = np.sqrt(2.0 * (noise_nT**2 + options.ref_white_nT**2) * rs
                  + perpendicular_attitude_variance_nT2(sm.P[:, 0:3, 0:3], bmod))
    lim = np.maximum(detector.anomaly_floor_nT, detector.anomaly_sigma * sig)
    cus = _detect.extend_to_change_points(fw.cusum_g, fw.tripped)
    hit = np.nan_to_num(an) > lim
    flagged = _detect.dilate(t, hit | cus, detector.dilate_s) & use
    for a, b in _detect.intervals(t, flagged):
        if (b - a) * 1e-9 > detector.max_outage_s:
            flagged[(t >= a) & (t <= b)] = False
    if zone is not None and np.any(zone):
        # a spinner's in GCRS: there a slow field or phase error is slow, a sheet edge a step; in its
        # body frame both turn at the spin rate and the window means read that structure as steps
        perp = (_detect.perpendicular_part_nT(quat_rotate(sm.q_gcrs_from_body, res), bref) if kind == "spinner"
                else _detect.perpendicular_part_nT(res, bmod))
        dt = max(abs(float(np.median(np.diff(t))) * 1e-9), 1e-9) if t.size > 1 else 1.0
        # at least 3 samples a side at 1 Hz; 2 when a window holds only 2-3 steps (block means)
        step = _detect.step_statistic_nT(t, perp, use, detector.step_window_s,
                                         min_side=min(3, max(2, int(0.3 * detector.step_window_s / dt))))
        # noise of the step: 1.5^2 x 2 + 0.5^2 x 2 = 5 means of n samples, two perpendicular
        # components, each sample with the filter's white variance at this rate
        n_side = max(detector.step_window_s / dt, 1.0)
        rate = 1.0 / dt if rate_hz is None else rate_hz
        s_step = math.sqrt(10.0 * (noise_nT**2 + white_reference_variance_nT2(options, rate)) * float(np.median(rs))
                           / n_side)
        lim = max(detector.step_threshold_nT, 8.0 * s_step)
        report_only = _step_edges_report_only(detector, kind)
        steps = _detect.step_crossings(t, step, zone, lim,
                                       detector.step_report_group_gap_s if report_only else detector.step_group_gap_s,
                                       peak_margin_s=detector.dilate_s if report_only else None,
                                       peak_radius_s=1.25 * detector.step_window_s) & use
        if report_only:
            reported = steps
        else:
            flagged |= steps
            hit |= steps
    released = np.zeros(t.size, bool)
    quiet = np.zeros(t.size, bool)
    if _release_on(detector, kind):
        # the tail of an alarm after its last sample with an anomaly, or with a perpendicular
        # residual against the whole smoothed model (attitude and field-error states; not
        # high-passed: a current minutes long passes the high-pass) above release_floor_nT: there
        # the smoothed state explains the field.  A fixed floor, not the anomaly limit: where the
        # smoothed attitude is uncertain the limit is large and a current fits it (freja 600 s seed
        # 16: 124 nT at the pass start).  After a long crossing the forward state (a spinner's held
        # axis) can stay off and keep the test tripped for minutes (freja 1800 s seed 6: 250 s)
        perp = np.linalg.norm(_detect.perpendicular_part_nT(res_e, bmod), axis=1)
        loud = hit | ~(perp <= detector.release_floor_nT)
        released = _detect.run_tails(cus, _detect.dilate(t, loud, detector.dilate_s)) & use
        for a, b in _detect.intervals(t, released):
            sel = (t >= a) & (t <= b)
            if (b - a) * 1e-9 < detector.release_min_s or np.count_nonzero(sel) < detector.release_min_samples:
                # a few samples between loud ones are no tail: a CUSUM restarted inside a crossing
                # lets its next samples in (freja 600 s seed 14: one sample, 0.12 -> 0.18 deg; at
                # 1 Hz, 6 samples of a 45 nT current took a 100-minute pass from 2.0 to 4.6 deg)
                released[sel] = False
        if backward is not None and detector.backward_test_s > 0:
            quiet = _backward_quiet(t, use, flagged, cus, backward, detector) & use & ~released
        flagged &= ~released
    return flagged, released, quiet, reported


# the codes of the per-sample flags estimate's solve returns (FLAG_REPORTED: reported disturbed only)
FLAG_DISTURBED, FLAG_QUIET, FLAG_REPORTED = 1, 2, 3

# an anchor of the backward test must open this many seconds of data with no flag and no alarm (an
# anchor between the alarms of one crossing sits in a current the filter absorbed: freja 1800 s seed
# 2, alarms 24-40 s apart; seed 10, 68 s)
ANCHOR_QUIET_S = 120.0
# ... and only alarms at least this long are tested: the alarm after a crossing lasts while the
# filter's state recovers (freja 1800 s: 80-120 s); a few seconds' alarm is the test's answer to a
# sheet edge, and one inside a crossing the filter absorbed was found quiet (seed 4: 4 s of 244 nT)
MIN_QUIET_RUN_S = 30.0


def _backward_quiet(t, use, flagged, runs, backward, detector) -> np.ndarray:
    """(N,) bool: the samples of alarm runs ``runs (N,)`` that a detection run backward in time,
    from the quiet data after the run, finds quiet.

    Runs less than ``2 dilate_s + 1`` s apart count as one (only samples of ``runs`` are returned).
    A run ``[a, b)`` is tested when it lasts at least ``MIN_QUIET_RUN_S``; its anchor ``k``, the
    first usable sample after it that is neither flagged nor in a run, lies within ``2 dilate_s +
    1`` s of its end; and ``ANCHOR_QUIET_S`` of data without flag or run follow the anchor.
    ``backward(k, lo)`` runs the filter with the CUSUM test from the smoothed state at ``k``
    backward in time to ``lo``, ``detector.backward_test_s`` before it (and before ``a``), and
    returns its alarms widened to their change points, for samples ``lo..k``.  The latest of those
    alarms in time ends where the current ends, seen from after it: the run is quiet from
    ``dilate_s`` after that.  No alarm is no evidence (the backward run may have absorbed the
    current); the anchor conditions keep the backward run from starting inside a current the
    filter absorbed (freja 1800 s seed 2: an anchor 81 s before the next alarm of the same crossing
    had the backward run absorb 150-200 nT and call 94 s of it quiet).

    Why: a spinner's forward test can trip where a current *ends*, its phase pulled by the current
    through the H1 updates, and the smoothed attitude in the run after it is tied to the crossing
    too (freja 1800 s seed 10: 0.2 deg, a 150 nT residual for 100 s after the current ended), so
    the residual against it (the ``release_floor_nT`` test) does not show that the field is quiet."""
    quiet = np.zeros(t.size, bool)
    r = np.asarray(runs, bool)
    if not r.any():
        return quiet
    t_s = (t - t[0]) * 1e-9
    ok = np.asarray(use, bool) & ~np.asarray(flagged, bool) & ~r
    d = np.diff(np.concatenate([[0], r.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    if starts.size > 1:
        # runs less than 2 dilate_s + 1 s apart are one (tested from the quiet data after the last):
        # a test that re-trips for a few seconds after a long alarm left no anchor after the long one
        # (freja 1800 s seed 10: alarms 3.3 and 5.3 s after a 585 s one, 5.9 -> 1.1 % false alarms;
        # Monte Carlo, twenty-seventh session: false alarms down on 8 passes, detection 1.5-1.8
        # points lower on 4)
        gap = t_s[starts[1:]] - t_s[ends[:-1] - 1]
        keep = np.concatenate([[True], gap > 2.0 * detector.dilate_s + 1.0])
        starts, ends = starts[keep], ends[np.concatenate([keep[1:], [True]])]
    for a, b in zip(starts, ends):  # run = [a, b)
        if t_s[b - 1] - t_s[a] < MIN_QUIET_RUN_S:
            continue
        k = b + int(np.argmax(ok[b:])) if b < t.size and ok[b:].any() else -1
        if k < 0 or t_s[k] - t_s[b - 1] > 2.0 * detector.dilate_s + 1.0:
            continue
        # the anchor opens a quiet stretch: no flag and no alarm for ANCHOR_QUIET_S after it (an
        # anchor between the alarms of one crossing sits in a current the filter has absorbed)
        nxt = k + int(np.argmax(~ok[k:])) if (~ok[k:]).any() else t.size
        if nxt < t.size and t_s[nxt] - t_s[k] < ANCHOR_QUIET_S:
            continue
        # reaching back backward_test_s, and at least to dilate_s before the run's start: the current
        # ends somewhere in the run (a spinner's H1 updates keep the test tripped after a long crossing
        # for as long again: freja 5400 s seed 8 at 4 Hz, an 1860 s run of which 1100 s quiet)
        lo = int(np.searchsorted(t_s, t_s[k] - max(detector.backward_test_s, t_s[k] - t_s[a] + detector.dilate_s)))
        alarm = backward(k, lo)
        if not alarm.any():
            continue
        last = lo + int(np.flatnonzero(alarm)[-1])  # the latest alarm sample in time: the current's end
        quiet[max(a, int(np.searchsorted(t_s, t_s[last] + detector.dilate_s, side="right"))):b] = True
    return quiet & r


def quiet_mask(b_ref_gcrs_nT, r_gcrs_km, opts: EstimatorOptions, mag_lat_deg=None,
               min_field_from_vertical_deg: float = 0.0) -> np.ndarray:
    """(N,) bool: outside the auroral zone (:func:`auroral_weight` < 0.5) and, with
    ``min_field_from_vertical_deg``, the model field at least that far from the radial direction."""
    calm = auroral_weight(b_ref_gcrs_nT, r_gcrs_km, opts, mag_lat_deg) < 0.5
    if min_field_from_vertical_deg > 0:
        b = np.asarray(b_ref_gcrs_nT, float)
        r = np.asarray(r_gcrs_km, float)
        cosv = np.abs(np.sum(b * r, axis=1)) / np.maximum(np.linalg.norm(b, axis=1) * np.linalg.norm(r, axis=1), 1e-30)
        calm &= ~(cosv > math.cos(math.radians(min_field_from_vertical_deg)))
    return calm


def quiet_start_index(t_ns, b_ref_gcrs_nT, r_gcrs_km, usable, opts: EstimatorOptions, mag_lat_deg=None,
                      min_field_from_vertical_deg: float = 0.0) -> int:
    """Index where the filter should start: 0, or, when the pass starts inside the auroral zone
    (:func:`auroral_weight` >= 0.5) or with the model field within ``min_field_from_vertical_deg``
    of the radial direction, the first usable sample outside both -- if that leaves at least
    ``init_window_s`` (or a quarter of the pass) of data after it."""
    calm = quiet_mask(b_ref_gcrs_nT, r_gcrs_km, opts, mag_lat_deg, min_field_from_vertical_deg)
    if calm.size == 0 or calm[0]:
        return 0
    out = np.flatnonzero(calm & np.asarray(usable, bool))
    if out.size == 0:
        return 0
    k = int(out[0])
    t_s = (np.asarray(t_ns, np.int64) - int(t_ns[0])) * 1e-9
    rest = t_s[-1] - t_s[k]
    return k if rest >= min(opts.init_window_s, 0.25 * t_s[-1]) else 0


def quiet_stretch_start(t_ns, b_ref_gcrs_nT, r_gcrs_km, usable, opts: EstimatorOptions, mag_lat_deg=None, *,
                        after_index: int = 0, min_s: float = 0.0,
                        min_field_from_vertical_deg: float = 0.0) -> int | None:
    """First usable sample of the first quiet stretch that begins at or after ``after_index`` and
    lasts at least ``min_s`` seconds (quiet as in :func:`quiet_start_index`: outside the auroral
    zone and, with ``min_field_from_vertical_deg``, the model field that far from the radial
    direction), leaving at least ``init_window_s`` of data after it; None if there is none."""
    calm = quiet_mask(b_ref_gcrs_nT, r_gcrs_km, opts, mag_lat_deg, min_field_from_vertical_deg)
    if calm.size == 0:
        return None
    use = np.asarray(usable, bool)
    t_s = (np.asarray(t_ns, np.int64) - int(t_ns[0])) * 1e-9
    d = np.diff(np.r_[0, calm.astype(np.int8), 0])
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1
    for a, b in zip(starts, ends):
        if a < after_index or t_s[b] - t_s[a] < min_s:
            continue
        k = a + np.flatnonzero(use[a:b + 1])
        if k.size and t_s[-1] - t_s[k[0]] >= opts.init_window_s:
            return int(k[0])
    return None


def whole_pass_scores(passes, usable=None) -> list[float]:
    """Mean robust negative log-likelihood per scalar innovation of whole-pass runs ``passes`` of
    the same samples and calibration (:func:`_robust_score`), over the ``usable (N,)`` samples
    (default: every sample each run had a measurement for, used or not), with
    :data:`SHARED_REJECTION_SIGMA_NT` added to the innovation sigma where every run rejected the
    field (:func:`shared_rejections`): lower fits better."""
    if usable is None:
        u = np.ones(passes[0].innov_nT.shape[0], bool)
        for fw in passes:
            u &= np.all(np.isfinite(fw.innov_nT), axis=1)
    else:
        u = np.asarray(usable, bool)
    extra = np.where(shared_rejections(passes, u), SHARED_REJECTION_SIGMA_NT**2, 0.0)
    return [_robust_score(fw, u, extra_var_nT2=extra) for fw in passes]


def thread_map(fn, items) -> list:
    """``[fn(x) for x in items]``, on up to ``numba.config.NUMBA_NUM_THREADS`` threads (the
    compiled filter and smoother release the GIL, so independent runs overlap on the cores;
    ``recon batch`` sets NUMBA_NUM_THREADS=1 per worker, which makes this a plain loop).  The
    results keep the order of ``items``; an exception in one is raised here."""
    items = list(items)
    workers = min(len(items), max(1, int(numba.config.NUMBA_NUM_THREADS)))
    if workers <= 1:
        return [fn(x) for x in items]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="recon-run") as ex:
        return list(ex.map(fn, items))


# whole-pass arrays at least this large are faulted in ahead of the filter (a day of 1 Hz
# pointer data: 470 MB; the first whole-pass run took 0.4 s longer than the re-run into them)
PREFAULT_MIN_BYTES = 64 << 20


# peak bytes of an estimate per filter step and per n^2 (n: error-state size).  The four whole-pass
# (N, n, n) arrays are 32 n^2; with the re-runs' scratch arrays, the products and the consider runs
# the measured peak RSS of `recon run` was 10.0 kB per step at n = 13 (orsted seed 1, 4 h at 10 Hz:
# 1.44 GB for 144001 steps) and 12.4 kB per step over one day at 1 Hz (1.07 GB, 86401 steps)
WORKING_SET_BYTES_PER_STEP_N2 = 64


def check_memory(n_steps: int, n: int, limit_gb: float = 0.0, *, rate_hz: float | None = None,
                 available_bytes: int | None = None) -> int:
    """Refuse (:class:`recon.errors.MemoryBudgetError`) an estimate of ``n_steps`` filter steps at
    error-state size ``n`` whose working set, ``WORKING_SET_BYTES_PER_STEP_N2 * n_steps * n^2``
    bytes, exceeds ``limit_gb`` (> 0), or with ``limit_gb == 0`` the memory available
    (``available_bytes``, default :func:`recon.sysmem.available_memory_bytes`; unknown: no check); ``limit_gb <
    0``: no check.  ``rate_hz``: the sampling rate, for the message's advice.  Returns the
    estimated working set in bytes."""
    per_step = WORKING_SET_BYTES_PER_STEP_N2 * n * n
    need = per_step * int(n_steps)
    if limit_gb < 0:
        return need
    if limit_gb > 0:
        avail, what = int(limit_gb * 1e9), "the [estimator] memory_limit_gb"
    else:
        avail = available_memory_bytes() if available_bytes is None else int(available_bytes)
        what = "available"
    if avail is None or need <= avail:
        return need
    fit = max(1, avail // per_step)
    span = f" ({fit / rate_hz / 3600.0:.1f} h at {rate_hz:g} Hz)" if rate_hz else ""
    raise MemoryBudgetError(
        f"this pass needs about {need / 1e9:.1f} GB for the estimator ({n_steps} filter steps with a "
        f"{n}-element error state, ~{per_step / 1e3:.1f} kB per step) but {avail / 1e9:.1f} GB {'is' if limit_gb > 0 else 'are'} "
        f"{what}. Split the telemetry into passes of at most ~{fit} samples{span} and run each; "
        "for a slowly turning pointer, [estimator] block_max_s = 4 runs the filter on block means "
        "(fewer steps); [estimator] memory_limit_gb = -1 skips this check")


def _pass_buffers(N: int, n: int) -> tuple:
    """Whole-pass ``(N, n, n)`` arrays ``(P_pred, P_filt, phi, P_smoothed)``: a segment run into
    views of them (``run_forward(out=...)``, ``rts(out=...)``) is already in place for a join."""
    return tuple(np.empty((N, n, n)) for _ in range(4))


def _check_buffers(buffers, N: int, n: int):
    """``buffers`` as four writeable C-contiguous float64 ``(N, n, n)`` arrays, or None if not given."""
    if buffers is None:
        return None
    bufs = tuple(buffers)
    if len(bufs) != 4 or any(not isinstance(a, np.ndarray) or a.shape != (N, n, n) or a.dtype != np.float64
                             or not a.flags.c_contiguous or not a.flags.writeable for a in bufs):
        raise ValueError(f"buffers must be four writeable C-contiguous float64 ({N}, {n}, {n}) arrays "
                         "(Estimate.release_covariances() of an estimate of the same pass)")
    return bufs


def _head_tail(head: np.ndarray, tail: np.ndarray, whole) -> np.ndarray:
    """``head`` followed by ``tail``: written into ``whole`` when ``tail`` already is its end (a
    segment run into a view of it), so only ``head`` is copied; else concatenated."""
    nh = head.shape[0]
    if (whole is not None and whole.shape[0] == nh + tail.shape[0] and whole.shape[1:] == tail.shape[1:]
            and whole[nh:].ctypes.data == tail.ctypes.data and tail.flags.c_contiguous):
        whole[:nh] = head
        return whole
    return np.concatenate([head, tail])


# sign of each par element when time runs backward (the inertia's rate r changes sign)
PAR_REV = np.ones(_NPAR)
PAR_REV[_PR] = -1.0


def _join_forward(fb: ForwardPass, ff: ForwardPass, T: np.ndarray, t_ns: np.ndarray, whole=None) -> ForwardPass:
    """One :class:`ForwardPass` in time order from a backward-in-time pass ``fb`` (its first sample
    is ``ff``'s first) and the forward pass ``ff``: the backward samples (all but the shared one)
    reversed, momenta and their covariance terms sign-flipped (``T``); ``phi`` is zero there
    (the backward pass's transitions run the other way).  ``whole``: :func:`_pass_buffers` whose
    ends ``ff``'s ``P_pred, P_filt, phi`` are (views): the join writes the backward part in front
    instead of copying the whole pass."""
    wh = {"P_pred": None, "P_filt": None, "phi": None} if whole is None else \
        {"P_pred": whole[0], "P_filt": whole[1], "phi": whole[2]}

    def cat(a, b, kind=None):
        a = a[1:][::-1]
        if kind == "h":
            a = -a
        elif kind == "par":
            a = a * PAR_REV
        elif kind in ("P_pred", "P_filt"):
            a = a * T[None, :, None] * T[None, None, :]
        elif kind == "phi":
            a = np.zeros_like(a)
        if kind in wh:
            return _head_tail(a, b, wh[kind])
        return np.concatenate([a, b])
    return ForwardPass(t_ns=np.asarray(t_ns), layout=ff.layout, inertia_kgm2=ff.inertia_kgm2,
                       q_pred=cat(fb.q_pred, ff.q_pred), h_pred=cat(fb.h_pred, ff.h_pred, "h"),
                       par_pred=cat(fb.par_pred, ff.par_pred, "par"), q_filt=cat(fb.q_filt, ff.q_filt),
                       h_filt=cat(fb.h_filt, ff.h_filt, "h"), par_filt=cat(fb.par_filt, ff.par_filt, "par"),
                       P_pred=cat(fb.P_pred, ff.P_pred, "P_pred"), P_filt=cat(fb.P_filt, ff.P_filt, "P_filt"),
                       phi=cat(fb.phi, ff.phi, "phi"), innov_nT=cat(fb.innov_nT, ff.innov_nT),
                       s_pred_nT2=cat(fb.s_pred_nT2, ff.s_pred_nT2), cusum_g=cat(fb.cusum_g, ff.cusum_g),
                       used=cat(fb.used, ff.used), tripped=cat(fb.tripped, ff.tripped),
                       gated=cat(fb.gated, ff.gated), forced=cat(fb.forced, ff.forced),
                       h1_held=None if fb.h1_held is None or ff.h1_held is None else cat(fb.h1_held, ff.h1_held),
                       released=None if fb.released is None or ff.released is None else cat(fb.released, ff.released),
                       transition=None)  # the joined pass is not smoothed again (each segment was)


def _join_smoothed(sb, sf, T: np.ndarray, whole=None):
    """Time-ordered smoothed products from a backward-in-time segment and a forward one (see
    :func:`_join_forward`; ``whole`` the :func:`_pass_buffers` whose last array ends in ``sf.P``)."""
    from .smoother import Smoothed

    def cat(a, b, sign=1.0):
        return np.concatenate([sign * a[1:][::-1], b])
    Pb = sb.P[1:][::-1] * T[None, :, None] * T[None, None, :]
    return Smoothed(q_gcrs_from_body=cat(sb.q_gcrs_from_body, sf.q_gcrs_from_body),
                    w_body_rad_s=cat(sb.w_body_rad_s, sf.w_body_rad_s, -1.0),
                    h_body_Nms=cat(sb.h_body_Nms, sf.h_body_Nms, -1.0), par=cat(sb.par, sf.par, PAR_REV),
                    P=_head_tail(Pb, sf.P, None if whole is None else whole[3]), sigma_body_deg=cat(sb.sigma_body_deg, sf.sigma_body_deg),
                    spin_inertia_kgm2=cat(sb.spin_inertia_kgm2, sf.spin_inertia_kgm2),
                    spin_inertia_sigma_kgm2=cat(sb.spin_inertia_sigma_kgm2, sf.spin_inertia_sigma_kgm2),
                    field_error_gcrs_nT=cat(sb.field_error_gcrs_nT, sf.field_error_gcrs_nT),
                    dipole_body_Am2=cat(sb.dipole_body_Am2, sf.dipole_body_Am2))


# Converged: the forward 1-sigma is below the limits at a sample and on at least this fraction of the
# samples after it.  A pointer's yaw sigma rises above its limit wherever the field lies along the
# boom (yaw unobservable there, honestly reported): 20-30 % of each orbit on the orsted passes, so
# 0.9 reported orsted seed 1 as converged only at 20955 s of 23800 while its forward error was inside
# 2/2/4 deg from a quarter orbit on.  A filter that has not converged or diverges stays above the
# limits on most of the rest of the pass.
CONVERGED_FRACTION = 0.75


def _converged_ns(t_ns, sigma_deg, limit_deg, frac: float = CONVERGED_FRACTION):
    """First time from which the attitude 1-sigma ``sigma_deg (N,3)`` is below ``limit_deg``
    (scalar or (3,)) on every axis at that sample and on at least ``frac`` of the samples after it
    (outages inside disturbances may exceed it briefly); None if there is no such time."""
    ok = np.all(sigma_deg < np.asarray(limit_deg, float), axis=1)
    n = ok.size
    if n == 0:
        return None
    # fraction of ok samples in ok[k:], for every k
    suffix = np.cumsum(ok[::-1])[::-1] / (n - np.arange(n))
    good = np.flatnonzero(ok & (suffix >= frac))
    return None if good.size == 0 else int(t_ns[good[0]])


def estimate(t_ns, b_body_meas_nT, b_ref_gcrs_nT, r_gcrs_km, eclipse, usable, inertia_kgm2, kind: str,
             noise_nT: float, options: EstimatorOptions = EstimatorOptions(),
             detector: DetectorOptions = DetectorOptions(), dipole_Am2=None, q0=None, w0_body_rad_s=None,
             prior=None, converged_limit_deg: float = 2.0, field_bias_cov_body_nT2=None,
             mag_lat_deg=None, exclude=None, covariance_terms: bool = True, q0_index: int = 0, sheet_axis_gcrs=None,
             buffers=None, averaged=None, field_bias_modes_body_nT=None, release=None,
             quiet_flagged=None, start_at: int | None = None, reference_modes_gcrs_nT=None,
             reported=None, alternatives=None, transition_before_ns: int | None = None) -> Estimate:
    """Attitude from magnetometer data: initialise, forward MEKF with CUSUM/gating, RTS smoother,
    optional second pass excluding anomalies found against the smoothed attitude.

    Arrays as in :func:`run_forward`; ``kind`` "spinner" | "gravity_gradient" | "free";
    ``noise_nT`` the magnetometer white noise (1-sigma per axis).  ``q0 (4,)`` / ``w0_body_rad_s
    (3,)`` a known initial state at ``t_ns[0]`` (skips the initialiser); ``prior`` a
    :class:`recon.init.PriorOptions` from the mission ``[prior]`` section.
    ``field_bias_cov_body_nT2 (3,3)``: covariance of a constant error of the calibrated body field
    (the calibration's offset covariance, rotated to body); its poorly determined directions are
    propagated into ``sigma_body_deg`` by central differences (a consider analysis, Bierman 1977
    ch. VIII), as is the spread of initial hypotheses the data cannot tell apart.
    ``field_bias_modes_body_nT (K,N,3)`` instead: 1-sigma patterns of a calibration error that
    varies along the pass (:func:`recon.calibrate.body_field_error_modes`: offsets, gains and
    temperature coefficients jointly), each propagated the same way; or a callable returning
    them, called only when the covariance terms are computed.  ``mag_lat_deg
    (N,)`` geomagnetic latitude (auroral zone; see :func:`auroral_weight`); ``sheet_axis_gcrs (N,3)``
    geomagnetic east (see :func:`run_forward`).  ``exclude (N,)`` samples
    already found disturbed (by an earlier estimate of the same pass): not used, reported as
    disturbed, and the second detection pass is skipped; ``release (N,)`` with it: the samples that
    estimate's second pass released (``Estimate.released``), used untested again; ``quiet_flagged
    (N,)`` with it: that estimate's ``Estimate.quiet_flagged`` (to be flagged, i.e. in ``exclude``
    too, as that estimate processed them), reported as not disturbed; ``reported (N,)`` with it: that
    estimate's ``Estimate.reported`` (not in ``exclude``), reported disturbed again.  ``q0_index``: the sample ``q0`` /
    ``w0_body_rad_s`` refer to (default 0); a state inside the pass is filtered forward from there
    and backward in time to the start (see ``Estimate.start_index``).  ``buffers``: the
    ``(P_pred, P_filt, phi, P_smoothed)`` whole-pass arrays of an earlier estimate of the same pass
    that may be overwritten (:meth:`Estimate.release_covariances`; a re-estimate then touches no
    new memory: first touch of ~0.5 GB per day of 1 Hz pointer data is a large part of the run).
    ``averaged``: ``(n (N,), rate_hz)`` when each input sample is the mean of ``n`` samples taken at
    ``rate_hz`` (:mod:`recon.blocks`): the white measurement variance of a step is ``1/n`` of
    the per-sample one at that rate.
    ``start_at``: initialise at this sample (no ``q0``), run forward to the end and backward in
    time from the smoothed state there to the start, as a quiet start does (a restart after a
    divergence: :func:`recon.pipeline.restart_after_divergence`).
    ``reference_modes_gcrs_nT (K,N,3)``: 1-sigma patterns of an error of the reference field
    itself (GCRS; e.g. the fitted ring current added to it), or a callable returning them; each
    is propagated into the covariance like the calibration modes.
    ``alternatives``: ``(labels, weights, q (N,K,4))`` the initial hypotheses an earlier estimate of the
    same pass could not rule out (:meth:`Estimate.alternatives`), for a re-estimate from that
    estimate's state (``q0``): their spread about this estimate goes into the covariance as the
    first estimate's did (the data that could not tell them apart are the same).
    ``transition_before_ns``: the last eclipse transition before the first sample, if the pass may
    start inside its thermal-lag window (:func:`inertia_walk_psd`).
    """
    from . import init as _init
    from .smoother import covariance_not_above, rts

    t, z, bref, r, ecl, use, inr, dip = _check_inputs(t_ns, b_body_meas_nT, b_ref_gcrs_nT, r_gcrs_km, eclipse,
                                                      usable, inertia_kgm2, dipole_Am2)
    if kind not in ("spinner", "gravity_gradient", "free"):
        raise InputError(f"kind must be 'spinner', 'gravity_gradient' or 'free', got {kind!r}")
    def patterns(arg, name: str):
        """Mode patterns (K, N, 3) given as an array or a callable, evaluated (a callable) only where
        the covariance terms are computed: an estimate a re-estimate replaces never needs them."""
        def get() -> np.ndarray | None:
            mo = arg() if callable(arg) else arg
            if mo is not None and (np.ndim(mo) != 3 or np.shape(mo)[1:] != z.shape):
                raise InputError(f"{name} must have shape (K, {z.shape[0]}, 3) (one pattern per mode "
                                 f"at every sample), got {np.shape(mo)}")
            return None if mo is None else np.asarray(mo, float)

        if not callable(arg):
            get()  # an array given: its shape is checked before any work
        return get

    bias_modes = patterns(field_bias_modes_body_nT, "field_bias_modes_body_nT")
    if alternatives is not None:
        alt_lab, alt_w, alt_q = alternatives
        alt_q = np.asarray(alt_q, float)
        if alt_q.ndim != 3 or alt_q.shape[0] != z.shape[0] or alt_q.shape[2] != 4 or not (
                alt_q.shape[1] == len(alt_w) == len(alt_lab)):
            raise InputError(f"alternatives must be (labels, weights, q) with q of shape ({z.shape[0]}, K, 4) and K "
                             f"labels and weights (Estimate.alternatives() of an estimate of the same pass), got "
                             f"q {np.shape(alt_q)}, {len(alt_lab)} labels, {len(alt_w)} weights")
    reference_modes = patterns(reference_modes_gcrs_nT, "reference_modes_gcrs_nT")
    msgs: list[str] = []
    options = resolve_options(options, kind)
    lay = choose_layout(kind, inr, options)
    msgs.append(f"error state n={lay.n}: attitude, momentum"
                + (f", spin-axis inertia (axis {lay.spin_axis})" if lay.i_j >= 0 else "")
                + (", field-model error (GM)" if lay.i_e >= 0 else "")
                + (", residual dipole" if lay.i_m >= 0 else ""))
    dip_in = None if dipole_Am2 is None else dip
    mlat = None if mag_lat_deg is None else np.asarray(mag_lat_deg, float)
    sheet = None if sheet_axis_gcrs is None else np.asarray(sheet_axis_gcrs, float)
    # where the second pass looks for current-sheet edges (None: it does not)
    zone_all = auroral_weight(bref, r, options, mlat) > 0 if _step_edges_on(detector, kind) else None
    ks = 0
    if start_at is not None and (q0 is not None or (prior is not None and prior.has_attitude)):
        # both refer to a start: q0 / the prior to q0_index / the pass start, not to start_at
        raise InputError("start_at initialises the filter from the data at that sample; it cannot be combined with "
                         "q0 or a [prior] attitude (give q0 with q0_index instead)")
    if start_at is not None:
        ks = int(start_at)
        if not 0 <= ks < t.size:
            raise InputError(f"start_at must be a sample index in [0, {t.size}), got {start_at}")
        msgs.append(f"the filter starts at t0+{(t[ks] - t[0]) * 1e-9:.0f} s (start_at), runs forward to the end, and then "
                    "backward in time to the start from the smoothed state there")
    elif q0 is not None and q0_index:
        ks = int(q0_index)  # a given state inside the pass (an earlier estimate's start)
        if not 0 <= ks < t.size:
            raise InputError(f"q0_index must be a sample index in [0, {t.size}), got {q0_index}")
        if ks > 0:
            msgs.append(f"given state at t0+{(t[ks] - t[0]) * 1e-9:.0f} s: forward to the end, then backward in time")
    elif q0 is None and not (prior is not None and prior.has_attitude) and options.quiet_start:
        ks = quiet_start_index(t, bref, r, use, options, mlat, min_field_from_vertical_deg=(
            options.pointer_start_field_deg if kind == "gravity_gradient" else 0.0))
        if ks > 0:
            msgs.append(f"pass starts in the auroral zone: the filter starts where it leaves it (t0+{(t[ks] - t[0]) * 1e-9:.0f} "
                        "s), runs forward to the end, and then backward in time to the start from the smoothed state there")
    vx = np.zeros(t.size)
    if ks == 0 and q0 is None and lay.i_e >= 0:
        vx = initial_auroral_variance_nT2(t, bref, r, options, mlat)
        if vx[0] > 0:
            msgs.append(f"pass starts in the auroral zone and stays in it: field-error sigma +{options.initial_auroral_sigma_nT:.0f} nT "
                        f"for the first {(t[np.flatnonzero(vx > 0)[-1]] - t[0]) * 1e-9:.0f} s")
    rs_all = np.ones(t.size)
    rate_in = None
    if averaged is not None:
        n_avg, rate_in = averaged
        n_avg = np.asarray(n_avg, float)
        if n_avg.shape != (t.size,) or not np.all(n_avg >= 1):
            raise InputError(f"averaged: the sample counts must be ({t.size},) numbers >= 1")
        rs_all = 1.0 / n_avg
        rate_in = float(rate_in)
    common = dict(layout=lay, kind=kind, noise_nT=noise_nT, options=options, rate_hz=rate_in)
    fs = slice(ks, None)
    trans_all, jq_all = inertia_walk_psd(t, ecl, options, transition_before_ns)
    walk0 = rate_prior_scale(t, ks, trans_all, options, transition_before_ns)  # the inertia rate's start
    trans_cum = np.cumsum(trans_all)
    spare = [_check_buffers(buffers, t.size, lay.n)]  # used by the first whole-pass run only
    if spare[0] is None:
        dt_s = float(np.median(np.diff(t))) * 1e-9 if t.size > 1 else 0.0
        check_memory(t.size, lay.n, options.memory_limit_gb, rate_hz=1.0 / dt_s if dt_s > 0 else None)
    if spare[0] is None and 4 * t.size * lay.n * lay.n * 8 >= PREFAULT_MIN_BYTES and numba.config.NUMBA_NUM_THREADS > 1:
        # fresh whole-pass arrays: fault them in on the other core while the initialisation runs
        # (and, racing ahead of it, while the first run writes them; recon.sysmem)
        spare[0] = _pass_buffers(t.size, lay.n)
        populate_async(spare[0])

    if q0 is not None:
        w = np.zeros(3) if w0_body_rad_s is None else np.asarray(w0_body_rad_s, float)
        if w0_body_rad_s is None and kind == "spinner":
            sf = _init.fit_spin(t, z, bref, use, lay.spin_axis, options.init_window_s)
            w[lay.spin_axis] = sf.rate_rad_s
            msgs.append(sf.message)
        hyps = [_init.Hypothesis(np.asarray(q0, float), w, math.radians(5.0), 1e-3, "given")]
    else:
        hyps, m = _init.hypotheses(t[fs], z[fs], bref[fs], r[fs], use[fs], inr, kind, options.init_window_s, prior,
                                   pointer_yaws=options.pointer_yaw_hypotheses,
                                   pointer_tilt_sigma_deg=options.pointer_tilt_sigma_deg)
        msgs.extend(m)
    weights = np.ones(1)
    alts: list = []
    if len(hyps) > 1 and options.init_hypotheses:
        tf = t[fs]
        win = (tf - tf[0]) * 1e-9 <= options.init_window_s
        if win.sum() < 10:
            win[:] = True
        scores = []
        for hy in hyps:
            fw = run_forward(tf[win], z[fs][win], bref[fs][win], r[fs][win], ecl[fs][win], use[fs][win], inr,
                             q0=hy.q_gcrs_from_body, w0_body_rad_s=hy.w_body_rad_s,
                             P0=_hypothesis_P0(hy, lay, inr, hy.att_sigma_rad, hy.rate_sigma_rad_s, options,
                                               walk0),
                             detector=replace(detector, enabled=False), field_var_extra_nT2=vx[fs][win],
                             dipole_Am2=None if dip_in is None else dip_in[fs][win],
                             inertia_walk=(trans_all[fs][win], jq_all[fs][win]),
                             mag_lat_deg=None if mlat is None else mlat[fs][win], r_scale=rs_all[fs][win], **common)
            scores.append(_score(fw))
        if not np.any(np.isfinite(scores)):
            raise ConvergenceError("cannot initialise the attitude: every initial hypothesis ("
                                   + ", ".join(h.label for h in hyps) + ") diverged in the filter over the first "
                                   f"{options.init_window_s:.0f} s; check [spacecraft] kind and inertia_kgm2 and the "
                                   "calibration, or give [prior] q_gcrs_from_body_xyzw")
        weights = hypothesis_weights(scores, _scored_span_s(tf[win]), options.hypothesis_corr_s,
                                     [h.log_prior for h in hyps])
        best = int(np.argmax(weights))  # the posterior's mode (the best score when the priors are equal)
        msgs.append("hypothesis scores (mean NLL per innovation, lower is better): "
                    + ", ".join(f"{h.label}={s:.3f} (weight {w:.3f})" for h, s, w in zip(hyps, scores, weights))
                    + f"; chose '{hyps[best].label}'")
        alts = [(hyps[i], float(weights[i])) for i in range(len(hyps))
                if i != best and weights[i] >= options.hypothesis_min_weight]
        hy = hyps[best]
    else:
        hy = hyps[0]

    T_rev = np.ones(lay.n)
    T_rev[3:6] = -1.0  # momentum error changes sign with time
    if lay.i_r >= 0:
        T_rev[lay.i_r] = -1.0  # ... and so does the inertia's rate

    def reversed_start(s, k):
        # the smoothed state at sample k of s as the start of a run backward in time
        return s.q_gcrs_from_body[k], -s.w_body_rad_s[k], s.P[k] * T_rev[:, None] * T_rev[None, :], s.par[k] * PAR_REV

    def samples_kw(ix):
        # run_forward's per-sample inputs besides the measurements, for the samples ix
        return dict(field_var_extra_nT2=vx[ix], dipole_Am2=None if dip_in is None else dip_in[ix],
                    inertia_walk=(transitions(ix), jq_all[ix]), mag_lat_deg=None if mlat is None else mlat[ix],
                    r_scale=rs_all[ix], sheet_axis_gcrs=None if sheet is None else sheet[ix], **common)

    def transitions(ix):
        # an eclipse transition anywhere between two kept samples (ix may skip samples)
        if ix.size < 2 or ix[-1] >= ix[0]:
            return np.concatenate([[bool(trans_all[ix[0]])], trans_cum[ix[1:]] - trans_cum[ix[:-1]] > 0])
        # backward in time: the reset belongs to the sample before the change
        return np.concatenate([[False], trans_cum[ix[:-1]] - trans_cum[ix[1:]] > 0])

    def segment(idx, use_mask, zz, det, q_0, w_0, P_0, par_0=None, second=True, flags=None, out=None,
                smooth=True, released=None, retest=False):
        """Forward filter + smoother (+ detection second pass) over the samples ``idx`` (in
        increasing time, or decreasing: then time runs backward and the rates change sign).
        ``out``: ``(P_pred, P_filt, phi, P_smoothed)`` (idx.size, n, n) arrays the runs write
        into (the second pass overwrites the first's).  ``smooth=False``: the forward filter
        only (smoothed None, no second pass).  Returns ``(forward, smoothed, flags (idx.size,)
        int8)``: 0, FLAG_DISTURBED (flagged in the re-run) or FLAG_QUIET (found quiet by the
        second pass's backward test: processed as the re-run decides, not reported disturbed).
        ``retest`` (with ``flags`` and no second pass: a re-estimate on an earlier estimate's flags):
        its own alarms outside ``flags`` are tested backward the same way (FLAG_QUIET where quiet)."""
        tt = t[idx] if idx[-1] >= idx[0] else 2 * t[idx[0]] - t[idx]
        arrs = (tt, zz[idx], bref[idx], r[idx], ecl[idx])
        kw_idx = samples_kw(idx)

        def once(u, fl=None, rel=None):
            fw = run_forward(*arrs, u, inr, q0=q_0, w0_body_rad_s=w_0, P0=P_0, par0=par_0, detector=det,
                             flagged=fl, released=rel, out=None if out is None else out[:3], **kw_idx)
            return fw, (rts(fw, out=None if out is None else out[3]) if smooth else None)

        def backward(a, b):
            # the CUSUM alarms (samples b..a) of a filter run from the first run's smoothed state at
            # segment sample a backward in time to sample b < a (time reversed as in solve)
            j = np.arange(a, b - 1, -1)
            g = idx[j]
            q_a, w_a, P_a, par_a = reversed_start(sm, a)
            fc = run_forward(2 * tt[a] - tt[j], zz[g], bref[g], r[g], ecl[g], use_mask[g], inr, q0=q_a,
                             w0_body_rad_s=w_a, P0=P_a, par0=par_a, detector=det, **samples_kw(g))
            return _detect.extend_to_change_points(fc.cusum_g, fc.tripped)[::-1]

        u0 = use_mask[idx]
        rel = None if released is None else released[idx]
        fw, sm = once(u0, None if flags is None else flags[idx], rel)
        fl = np.zeros(idx.size, np.int8)
        test_back = det.enabled and _release_on(det, kind) and det.backward_test_s > 0

        def found_quiet(among, flg_):
            # the alarms of the current run ``fw`` among ``among``, tested backward from the quiet data
            # after them (``backward`` starts from the current run's smoothed state)
            runs_ = _detect.extend_to_change_points(fw.cusum_g, fw.tripped) & ~fw.used & among
            if not runs_.any():
                return runs_
            return _backward_quiet(tt, u0, flg_, runs_, backward, det) & u0 & ~fw.used

        if smooth and second and det.enabled and det.second_pass:
            flg, rel, qh, rep = _second_pass_flags(tt, zz[idx], bref[idx], u0, fw, sm, noise_nT, options, det,
                                                   zone=None if zone_all is None else zone_all[idx],
                                                   r_scale=rs_all[idx], rate_hz=rate_in, kind=kind,
                                                   backward=backward)
            if test_back:
                # the first run's alarm that lasts to the segment's end: no quiet data after it to test from
                cus1 = _detect.extend_to_change_points(fw.cusum_g, fw.tripped)
                open_end = np.zeros(idx.size, bool)
                if cus1[-1]:
                    open_end[int(np.flatnonzero(~cus1)[-1]) + 1 if (~cus1).any() else 0:] = True
            fw, sm = once(u0, flg, rel)
            fl = flg.astype(np.int8)
            fl[qh] = FLAG_QUIET  # found quiet by the backward test: processed as above, not reported disturbed
            # inside sheet edges (report only): reported disturbed however the re-run processed them
            fl[rep & (fl == 0)] = FLAG_REPORTED
            if test_back:
                # the re-run's own alarms where the first run had none and flagged nothing, tested the
                # same way: the re-run bridges the crossing on the flags, its state after it differs from
                # the first run's and can trip on the quiet data there (freja 1800 s from
                # 2024-12-21T06Z seed 9: the first run's alarm ended at the current's end, 1433 s, the
                # re-run's lasted to 1609 s across an eclipse exit; 17.3 -> 0.7 % of the quiet samples
                # flagged, the attitude unchanged; no other Monte Carlo pass changes)
                q3 = found_quiet(~cus1 & ~flg & ~open_end, flg)
                fl[q3 & ((fl == 0) | (fl == FLAG_REPORTED))] = FLAG_QUIET
                # where the first run's alarm lasted to the segment's end (no anchor for its test), the
                # re-run's alarms there (freja 1800 s seed 9 at 32 Hz: the re-run stayed tripped 280 s
                # after the current; every alarm of the re-run tested so lost 1800 s seed 4 at 8 Hz 10 %
                # of its current samples, the backward run absorbing the end)
                q2 = found_quiet(open_end, flg)
                fl[q2 & ((fl == 0) | (fl == FLAG_REPORTED))] = FLAG_QUIET
        elif retest and smooth and flags is not None and test_back:
            # a re-estimate on an earlier estimate's flags starts elsewhere and can trip on the quiet
            # data after a crossing the earlier one passed (freja 1800 s seed 8: its second iteration
            # tripped 1100-1157 s, after the current ended at 1095 s, 5.6 % of the quiet samples)
            f0 = np.asarray(flags[idx], bool)
            fl[found_quiet(~f0, f0)] = FLAG_QUIET
        return fw, sm, fl

    scratch_bufs: dict = {}  # (key, part) -> (N, n, n) arrays the consider runs reuse

    def scratch(key, part, size):
        b = scratch_bufs.get((key, part))
        if b is None or b[0].shape[0] != size:
            b = scratch_bufs[(key, part)] = _pass_buffers(size, lay.n)
        return b

    def solve(hyp, use_mask=use, zz=z, det=detector, second=True, flags=None, step=1, joined=True, reuse=None,
              score_only=False, released=None, retest=False):
        """The whole pass from hypothesis ``hyp`` (at ``t[ks]``): forward from ``ks`` to the end;
        when ``ks > 0``, then from the smoothed state at ``ks`` backward in time to the start.
        ``step > 1`` keeps every step-th sample only (consider runs); returns the kept indices too.
        ``joined=False`` (consider runs): ``(forward pass from ks, smoothed q (N,4), None, kept)`` only; their
        covariances go to scratch buffers kept under the key ``reuse`` (one per concurrent run),
        so that later consider runs touch no new memory.  ``score_only`` (with ``joined=False``):
        ``(forward pass from ks, None, None, its indices)``, the filter alone (for its score).
        The forward segment runs into the end of whole-pass buffers, so a join writes only the
        backward part in front of it (no copy of the pass's covariances)."""
        a0 = math.radians(options.att_sigma0_deg) if options.att_sigma0_deg > 0 else hyp.att_sigma_rad
        r0 = options.rate_sigma0_rad_s if options.rate_sigma0_rad_s > 0 else hyp.rate_sigma_rad_s
        i_f = np.arange(ks, t.size, step)
        i_b = np.arange(ks, -1, -step) if ks > 0 else i_f[:1]
        if ks > 0 and i_b.size < 2:
            i_b = np.array([ks, 0])  # a start within the first step: the backward run still reaches sample 0
        nb = i_b.size - 1
        whole = None
        if joined:
            whole = spare[0] if spare[0] is not None and nb + i_f.size == t.size else _pass_buffers(nb + i_f.size, lay.n)
            spare[0] = None
        fw, sm, fl = segment(i_f, use_mask, zz, det, hyp.q_gcrs_from_body, hyp.w_body_rad_s,
                             _hypothesis_P0(hyp, lay, inr, a0, r0, options, walk0), second=second, flags=flags,
                             released=released, retest=retest,
                             out=tuple(a[nb:] for a in whole) if whole is not None
                             else (None if reuse is None else scratch(reuse, "f", i_f.size)),
                             smooth=joined or not score_only)
        if score_only and not joined:
            return fw, None, None, i_f
        if ks == 0:
            return (fw, sm, fl, i_f) if joined else (fw, sm.q_gcrs_from_body, None, i_f)
        fb, sb, flb = segment(i_b, use_mask, zz, det, *reversed_start(sm, 0), second=second, flags=flags,
                              released=released, retest=retest,
                              out=_pass_buffers(i_b.size, lay.n) if joined
                              else (None if reuse is None else scratch(reuse, "b", i_b.size)))
        kept = np.concatenate([i_b[1:][::-1], i_f])
        if not joined:
            return fw, np.concatenate([sb.q_gcrs_from_body[1:][::-1], sm.q_gcrs_from_body]), None, kept
        return (_join_forward(fb, fw, T_rev, t[kept], whole), _join_smoothed(sb, sm, T_rev, whole),
                np.concatenate([flb[1:][::-1], fl]), kept)

    # consider runs (covariance sensitivities) of a slowly turning body keep one sample per 10 s
    # (auroral crossings last minutes; orsted 6 seeds, within 3 sigma: every sample 96.2 %, one
    # per 4 s 95.5 %, one per 10 s 95.8 %) and interpolate; a spinner keeps every sample (its
    # phase needs them: decimating to 8 per turn changed the sensitivity by 20 %)
    w_spin = float(np.max(np.abs(hy.w_body_rad_s)))
    dt_med = float(np.median(np.diff(t))) * 1e-9 if t.size > 1 else 1.0
    c_step = 1 if w_spin > 0.01 else max(1, int(10.0 / max(dt_med, 1e-9)))

    def sensitivity(dz):
        """Attitude change (N,3) rad, body, per unit of the constant-or-slow measurement perturbation
        ``dz (N,3)`` nT: central difference of two consider runs, interpolated to every sample.
        The runs use the samples the estimate took at full weight; with H1 updates (spinners) the
        ones it did not take are processed as flagged, with H1 updates, as the estimate did, and
        no test of their own (``consider_h1``: without them a spinner's runs bridge minutes of
        crossing on the dynamics, lose the phase and difference two wrong attitudes)."""
        if options.consider_h1 and _deweight_on(detector, kind):
            u_c, fl_c = use, use & ~fw.used
            det_c = replace(detector, enabled=True, threshold=1e300, g_max_factor=1.0, gate_sigma=1e300,
                            second_pass=False, rewind=False)
        else:
            u_c, fl_c, det_c = fw.used, None, replace(detector, enabled=False)
        (_, qp, _, kept), (_, qn, _, _) = thread_map(
            lambda sgn: solve(hy, u_c, z + sgn * dz, det_c, second=False, flags=fl_c, step=c_step, joined=False,
                              reuse=sgn),
            (1.0, -1.0))
        d = 0.5 * quat_to_rotvec(quat_multiply(quat_conj(qn), qp))
        if kept.size == t.size:
            return d
        return np.stack([np.interp(t.astype(float), t[kept].astype(float), d[:, i]) for i in range(3)], axis=1)

    excl = np.zeros(t.size, bool) if exclude is None else (np.asarray(exclude, bool) & use)

    def detect_and_rerun(hyp):
        if exclude is not None:  # flags from an earlier estimate of the same pass: no second pass
            # (the samples its second pass released are released again: untested, they would trip
            # the test after a long crossing as in the first run)
            rel = None if release is None or not _release_on(detector, kind) else (np.asarray(release, bool) & use & ~excl)
            fw, sm, fl_new, _ = solve(hyp, use, second=False, flags=excl, released=rel, retest=True)
            codes = excl.astype(np.int8)
            codes[(np.asarray(fl_new) == FLAG_QUIET) & ~excl] = FLAG_QUIET
            if quiet_flagged is not None:
                codes[np.asarray(quiet_flagged, bool) & use] = FLAG_QUIET
            if reported is not None:
                codes[np.asarray(reported, bool) & use & ~excl] = FLAG_REPORTED
            return fw, sm, codes
        fw, sm, flagged, _ = solve(hyp)
        if hyp is hy and detector.enabled and detector.second_pass:
            msgs.append(f"second pass: {int(np.count_nonzero(flagged == FLAG_DISTURBED))} samples flagged "
                        "(perpendicular anomaly or CUSUM run); re-running without them"
                        + (f"; {int(np.count_nonzero(flagged == FLAG_QUIET))} samples of alarms a detection run "
                           "backward in time found quiet (not reported disturbed)" if np.any(flagged == FLAG_QUIET)
                           else "")
                        + (f"; {int(np.count_nonzero(flagged == FLAG_REPORTED))} more samples between current-sheet "
                           "edges reported disturbed, processed as without the flag" if np.any(flagged == FLAG_REPORTED)
                           else ""))
        return fw, sm, flagged

    # the alternatives the initialisation window could not rule out are run over the whole pass
    # and weighed on all of it (a robust NLL over every usable sample: a run that rejects data is
    # not rewarded); the best one is kept, the others' spread goes into the covariance
    mix: list = []  # (label, weight, attitude difference (N,3) rad body from the chosen one)
    span = (int(t[-1]) - int(t[0])) * 1e-9
    # over a whole pass the slow reference-field error (correlation field_error_tau_s) is what
    # limits how many innovations are independent
    corr_full = max(options.hypothesis_corr_s, options.field_error_tau_s)
    # a slowly turning body (a pointer's yaw bank): the alternatives are weighed on whole-pass
    # runs at one sample per c_step without detection, as the consider runs are (the robust NLL
    # caps what a current adds), and only the one kept runs in full; a pass too short for 20
    # decimated samples runs each alternative in full instead (that is cheap there)
    scout = bool(alts) and c_step > 1 and (t.size - ks) >= 20 * c_step

    def kept_instead(h_new, w_new, w_old):
        msgs.append(f"hypothesis '{h_new.label}' fits the whole pass better than '{hy.label}' "
                    f"(weights {w_new:.3f} vs {w_old:.3f}): kept instead")

    def left_out(h, w, diverged):
        msgs.append(f"initial hypothesis '{h.label}': weight {w:.3f} over the whole pass"
                    + (" (diverged)" if diverged else "") + "; not in the covariance")

    if scout:
        nodet = replace(detector, enabled=False)
        cands = [hy] + [hyp for hyp, _ in alts]
        i_sc = np.arange(ks, t.size, c_step)
        scores_full = [_robust_score(solve(h, use, z, nodet, second=False, step=c_step, joined=False, reuse="scout",
                                           score_only=True)[0], use[i_sc]) for h in cands]
        w_full = hypothesis_weights(scores_full, span, corr_full, [h.log_prior for h in cands])
        b = int(np.argmax(w_full))
        msgs.append("whole-pass weights of the initial hypotheses (one sample per "
                    f"{c_step}): " + ", ".join(f"{h.label}={w:.3f}" for h, w in zip(cands, w_full)))
        if b > 0:
            kept_instead(cands[b], w_full[b], w_full[0])
            hy = cands[b]
        fw, sm, flagged = detect_and_rerun(hy)  # the one kept, in full
        tf_all = t.astype(float)
        for i, h in enumerate(cands):
            if i == b:
                continue
            if w_full[i] < options.hypothesis_min_weight:
                left_out(h, w_full[i], False)
                continue
            # its smoothed attitude at the same decimation, for the spread
            _, q_a, _, kept_a = solve(h, use, z, nodet, second=False, step=c_step, joined=False, reuse="scout")
            if not np.all(np.isfinite(q_a)):
                left_out(h, w_full[i], True)
                continue
            d_k = quat_to_rotvec(quat_multiply(quat_conj(sm.q_gcrs_from_body[kept_a]), q_a))
            d = np.stack([np.interp(tf_all, tf_all[kept_a], d_k[:, j]) for j in range(3)], axis=1)
            mix.append((h.label, float(w_full[i]), d))
    else:
        fw, sm, flagged = detect_and_rerun(hy)
    if alts and not scout:
        runs = [(hy, (fw, sm, flagged))] + [(hyp, detect_and_rerun(hyp)) for hyp, _ in alts]
        priors = [h_.log_prior for h_, _ in runs]
        sc_full = np.asarray(whole_pass_scores([r_[0] for _, r_ in runs], use), float)
        w_full = hypothesis_weights(sc_full, span, corr_full, priors)  # = whole_pass_weights
        b = int(np.argmax(w_full))
        if b > 0:
            kept_instead(runs[b][0], w_full[b], w_full[0])
            hy, (fw, sm, flagged) = runs[b]
        # the mixture's weights also score each run's smoothed field error against its prior
        # (field_error_excess): an alternative that fits only through an implausible field error
        # (hundreds of nT) does not widen the covariance; the choice above stays the innovations'
        # (with the term, freja 600 s seeds 6 and 22 kept a worse one: 0.22 -> 0.41, 0.18 -> 0.66 deg)
        w_mix = w_full
        if lay.i_e >= 0 and options.field_error_mixture:
            fe_var = field_error_variance_nT2(bref, r, options, mlat)
            fe_x = [field_error_excess(r_[1].field_error_gcrs_nT, use, fe_var) for _, r_ in runs]
            w_mix = hypothesis_weights(sc_full + np.asarray(fe_x), span, corr_full, priors)
            if any(x > 0 for x in fe_x):
                msgs.append("field error beyond its prior (field_error_excess), in the mixture's weights: "
                            + ", ".join(f"{h_.label}={x:.3g}" for (h_, _), x in zip(runs, fe_x)))
        for i, (hyp, (_, sm_a, _)) in enumerate(runs):
            if i == b:
                continue
            ok = bool(np.all(np.isfinite(sm_a.q_gcrs_from_body)))
            if w_mix[i] < options.hypothesis_min_weight or not ok:
                left_out(hyp, w_mix[i], not ok)
            else:
                mix.append((hyp.label, float(w_mix[i]),
                            quat_to_rotvec(quat_multiply(quat_conj(sm.q_gcrs_from_body), sm_a.q_gcrs_from_body))))
    if alternatives is not None:
        # an earlier estimate's alternatives: their spread about this estimate (a re-estimate from that
        # estimate's state runs no bank, but the data that could not rule them out are the same)
        for j in range(alt_q.shape[1]):
            d = quat_to_rotvec(quat_multiply(quat_conj(sm.q_gcrs_from_body), alt_q[:, j]))
            if np.all(np.isfinite(d)):
                mix.append((str(alt_lab[j]), float(alt_w[j]), d))

    def covariance_extra():
        """(N,3,3) rad^2 added to the smoothed attitude covariance, and log lines."""
        # covariance terms the filter does not carry: the spread of initial hypotheses the data cannot
        # tell apart, and the calibration offsets the field magnitude did not determine
        extra = np.zeros((t.size, 3, 3))
        notes: list[str] = []
        for lab, w, d in mix:
            extra += w * d[:, :, None] * d[:, None, :]
            notes.append(f"WARNING: initial attitude ambiguous: hypothesis '{lab}' (weight {w:.2f} over the "
                         f"whole pass) ends {_rms_deg(d):.1f} deg RMS "
                         "from the chosen one; that spread is added to the reported covariance")
        if options.auroral_consider_nT > 0:
            # field-aligned currents the detector missed: a perturbation perpendicular to B and
            # horizontal (magnetic east-west, along B x r) inside the auroral zone, propagated into
            # the covariance like the calibration offsets (measured on orsted: the 3-sigma violations
            # sit at 65-75 deg geomagnetic latitude, where 200-400 nT currents go undetected)
            w_aur = auroral_weight(bref, r, options, mlat)
            if np.any(w_aur[fw.used] > 0):
                east = np.cross(bref, r)
                east /= np.maximum(np.linalg.norm(east, axis=1, keepdims=True), 1e-9)
                north = np.cross(east, bref / np.maximum(np.linalg.norm(bref, axis=1, keepdims=True), 1e-9))
                moved = []
                for lab, u in (("east-west", east), ("north-south", north)):  # both directions perpendicular to B
                    dz = (options.auroral_consider_nT * w_aur)[:, None] * quat_rotate(quat_conj(sm.q_gcrs_from_body), u)
                    d = sensitivity(dz)
                    extra += d[:, :, None] * d[:, None, :]
                    moved.append(f"{lab} {_rms_deg(d):.2f}")
                notes.append(f"undetected field-aligned currents ({options.auroral_consider_nT:.0f} nT perpendicular to B "
                            f"in the auroral zone) move the attitude by {', '.join(moved)} deg RMS: added to the "
                            "reported covariance")
        if options.reference_consider_nT > 0:
            # a reference field worse than the field-error states model: along each GCRS axis a
            # constant error and one drifting linearly over the pass (the constant alone left freja
            # seed 1's growing tilt error uncovered), through consider runs like the currents above
            moved = []
            tf = (t - t[0]) * 1e-9
            ramp = (2.0 * tf / max(float(tf[-1]), 1e-9) - 1.0) * math.sqrt(3.0)  # unit RMS over the pass
            for shape, lab0 in ((np.ones(t.size), "constant"), (ramp, "drift")):
                for i, lab in enumerate("xyz"):
                    u = np.zeros((t.size, 3))
                    u[:, i] = options.reference_consider_nT * shape
                    d = sensitivity(quat_rotate(quat_conj(sm.q_gcrs_from_body), u))
                    extra += d[:, :, None] * d[:, None, :]
                    moved.append(f"{lab0} {lab} {_rms_deg(d):.3f}")
            notes.append(f"reference-field error ({options.reference_consider_nT:.0f} nT RMS along each GCRS axis, "
                         f"constant and drifting over the pass) moves the attitude by {', '.join(moved)} deg RMS: "
                         "added to the reported covariance")
        bmed = float(np.nanmedian(np.linalg.norm(bref[use], axis=1))) if use.any() else math.nan
        sig_med = float(np.nanmedian(np.radians(sm.sigma_body_deg)))

        def negligible(sd):
            # a pattern matters when its field-equivalent angle is not small against the attitude
            # sigma (a spin-axis offset on a narrow sweep moves the axis ~20x that angle; 5 nT on a
            # 40,000 nT pointer does nothing the covariance would show; orsted's 10 nT ring-current
            # sigma moved it 0.014 deg at a 0.4-1.2 deg sigma)
            return not (np.isfinite(sd) and sd > 0) or sd / bmed < 0.25 * sig_med

        ref_modes = reference_modes()
        if ref_modes is not None and ref_modes.shape[0] and use.any():
            # the reference's own fitted parts (the ring current along the dipole axis, from the scalar
            # calibration): freja 1800 s seed 16 had it 81 nT off (3.4 sigma), its tilt 0.2 deg off at a
            # 0.1 deg sigma without this term
            moved = []
            for mode in ref_modes:
                sd = float(np.sqrt(np.mean(np.sum(mode[use] ** 2, axis=1))))
                if negligible(sd):
                    continue
                d = sensitivity(quat_rotate(quat_conj(sm.q_gcrs_from_body), mode))
                extra += d[:, :, None] * d[:, None, :]
                moved.append(f"{sd:.1f} nT RMS: {_rms_deg(d):.3f}")
            if moved:
                notes.append(f"fitted external field of the reference (1-sigma patterns; {', '.join(moved)} deg RMS) "
                             "moves the attitude: added to the reported covariance")
        if options.mounting_sigma_deg > 0:
            v = math.radians(options.mounting_sigma_deg) ** 2
            m = np.eye(3) * v
            if kind == "spinner":
                m = np.zeros((3, 3))
                m[lay.spin_axis, lay.spin_axis] = v
            extra += m[None, :, :]
            notes.append(f"magnetometer mounting known to {options.mounting_sigma_deg:g} deg ("
                         + ("about the spin axis; its tilt is measured" if kind == "spinner" else "every axis")
                         + "): added to the reported covariance")
        modes = bias_modes()
        if modes is None and field_bias_cov_body_nT2 is not None:
            cb = np.asarray(field_bias_cov_body_nT2, float)
            lam, vec = np.linalg.eigh(0.5 * (cb + cb.T))
            modes = (vec * np.sqrt(np.maximum(lam, 0.0))).T[:, None, :] * np.ones((1, t.size, 1))
        if modes is not None and modes.shape[0] and use.any():
            for mode in modes:
                sd = float(np.sqrt(np.mean(np.sum(mode[use] ** 2, axis=1))))
                if negligible(sd) or sd < options.consider_bias_min_nT:
                    continue
                d = sensitivity(mode)
                extra += d[:, :, None] * d[:, None, :]
                mean_dir = np.mean(mode[use], axis=0)
                steady = float(np.linalg.norm(mean_dir)) >= 0.99 * sd
                what = (f"offset direction {np.array2string(mean_dir / max(sd, 1e-300), precision=2)} (body, 1-sigma "
                        f"{sd:.1f} nT)"
                        if steady else f"error mode (offsets, gains, temperature coefficients; {sd:.1f} nT RMS)")
                notes.append(f"calibration {what} moves the attitude by {_rms_deg(d):.3f} "
                             "deg RMS: added to the reported covariance")
        scratch_bufs.clear()  # the Estimate's deferred terms would otherwise hold them
        return extra, notes

    # not used, but found quiet by the backward test: reported as not disturbed
    quiet_held = (np.asarray(flagged) == FLAG_QUIET) & use & ~fw.used
    # reported disturbed for the sheet edges around them only, processed as without the flag
    reported_only = (np.asarray(flagged) == FLAG_REPORTED) & use
    disturbed = (((use & ~fw.used) | (np.asarray(flagged) == FLAG_DISTURBED)) & ~quiet_held) | reported_only
    q_s = sm.q_gcrs_from_body
    sig_s = sm.sigma_body_deg
    w_s = sm.w_body_rad_s
    cov_raw = sm.P[:, 0:3, 0:3].copy()
    # the smoothed attitude covariance not above the filtered one (a spinner's Schmidt H1 updates
    # break the RTS premise); the split test below still compares the smoother's own covariance
    cov_s, n_above = covariance_not_above(cov_raw, fw.P_filt[:, 0:3, 0:3])
    cov_x, n_split = smoother_filter_split(fw.q_filt, fw.P_filt[:, 0:3, 0:3], q_s, cov_raw)
    if n_split:
        with np.errstate(invalid="ignore"):  # inf - inf where a lost filter's covariance overflowed: NaN,
            cov_s = cov_s + (cov_x - cov_raw)  # reported below with a 180 deg sigma
    if n_above or n_split:
        sig_s = np.degrees(np.sqrt(np.maximum(np.stack([cov_s[:, i, i] for i in range(3)], 1), 0.0)))
    if n_above:
        msgs.append(f"smoothed attitude covariance above the filtered one at {n_above} samples (a spinner's H1 "
                    "updates are not the optimal update the RTS smoother assumes): taken down to it")
    if n_split:
        msgs.append(f"WARNING: at {n_split} samples the smoothed attitude lies further from the filtered one than "
                    "their covariances allow (3 sigma; a model mismatch, e.g. an inertia change the random walk "
                    "follows poorly): their difference is added to the reported covariance")
    lost = ~(np.all(np.isfinite(q_s), axis=1) & np.all(np.isfinite(sig_s), axis=1) & np.all(np.isfinite(w_s), axis=1))
    if lost.any():
        # a numerical failure at some samples is a flag, not NaN in the product: the filtered
        # attitude there (or the nearest finite one), reported as unknown (180 deg sigma)
        q_s, sig_s, w_s = q_s.copy(), sig_s.copy(), w_s.copy()
        q_f, w_f = quat_positive(fw.q_filt), fw.h_filt / fw.inertia_series("filt")
        ok_f = lost & np.all(np.isfinite(q_f), axis=1) & np.all(np.isfinite(w_f), axis=1)
        q_s[ok_f], w_s[ok_f] = q_f[ok_f], w_f[ok_f]
        good = np.all(np.isfinite(q_s), axis=1) & np.all(np.isfinite(w_s), axis=1)
        fin = np.flatnonzero(good)
        if fin.size == 0:
            raise ConvergenceError("the estimator produced no finite attitude on this pass; check the calibration "
                                   "and [spacecraft] kind / inertia_kgm2")
        still = np.flatnonzero(~good)
        near = fin[np.clip(np.searchsorted(fin, still), 0, fin.size - 1)]
        q_s[still], w_s[still] = q_s[near], w_s[near]
        sig_s[lost] = 180.0
        cov_s[lost] = np.eye(3) * math.pi ** 2
        msgs.append(f"WARNING: the smoother gave no finite attitude at {int(lost.sum())} samples: the filtered (or "
                    "nearest) attitude is reported there with a 180 deg sigma")
    res = z - quat_rotate(quat_conj(q_s), bref)
    res[~np.all(np.isfinite(np.asarray(b_body_meas_nT, float)), axis=1)] = np.nan
    events: list[Event] = []
    for a, b in _detect.intervals(t, disturbed):
        sel = (t >= a) & (t <= b)
        n_used = int(np.count_nonzero(fw.used[sel] & reported_only[sel]))
        events.append(Event("disturbance", a, b, "field disturbed: measurements not used" if n_used == 0 else
                            f"field disturbed (a current crossing between sheet edges): {n_used} of "
                            f"{int(np.count_nonzero(sel & use))} measurements used, those the filter's test passed"))
    for a, b in _detect.intervals(t, quiet_held):
        events.append(Event("note", a, b, "quiet field after a disturbance (a detection run backward in time "
                                          "found no current): measurements not used, as the filter was not yet "
                                          "fit to test them; not flagged disturbed"))
    div = _detect.nis_divergence(t, fw.nu, fw.used, detector)
    for a, b in _detect.intervals(t, div):
        events.append(Event("divergence", a, b, f"mean NIS per axis > {detector.nis_limit}: innovations "
                                               "inconsistent with the predicted covariance"))
        msgs.append(f"WARNING: innovation inconsistency {(b - a) * 1e-9:.0f} s from t0+{(a - t[0]) * 1e-9:.0f} s")
    for a, b in _detect.intervals(t, lost):
        events.append(Event("divergence", a, b, LOST_DETAIL + ": the filtered or nearest attitude, 180 deg sigma"))
    for k in np.flatnonzero(fw.forced):
        events.append(Event("resume", int(t[k]), int(t[k]), f"updates resumed after > {detector.max_outage_s:.0f} s "
                                                             "of rejected data (possible divergence)"))
        msgs.append(f"WARNING: forced resume of measurement updates at t0+{(t[k] - t[0]) * 1e-9:.0f} s")
    if lay.i_j >= 0 and options.eclipse_resets:
        for k in np.flatnonzero(ecl[1:] != ecl[:-1]) + 1:
            events.append(Event("eclipse_transition", int(t[k]), int(t[k]),
                                f"eclipse {'entry' if ecl[k] else 'exit'}: inertia covariance reset"))
    sig_f = np.degrees(np.sqrt(np.maximum(np.stack([fw.P_filt[:, i, i] for i in range(3)], 1), 0)))
    lim = np.full(3, converged_limit_deg)
    if kind == "gravity_gradient":
        lim[int(np.argmin(inr))] *= 2.0  # yaw about the boom: twice the roll/pitch limit (Orsted: 2/2/4 deg)
    # judged on the forward run from where the filter started (before a quiet start the product
    # comes from the backward run, which starts from the smoothed state: converged by construction)
    conv = _converged_ns(t[ks:], sig_f[ks:], lim)
    lim_s = "/".join(f"{x:g}" for x in lim)
    if conv is None:
        msgs.append(f"WARNING: forward filter did not converge (attitude 1-sigma never stays below {lim_s} deg "
                    f"on {100 * CONVERGED_FRACTION:.0f} % of the later samples)")
    else:
        msgs.append(f"forward filter converged {(conv - t[0]) * 1e-9:.0f} s after the pass start"
                    + (f" ({(conv - t[ks]) * 1e-9:.0f} s after the filter's start at t0+{(t[ks] - t[0]) * 1e-9:.0f} s)" if ks else "")
                    + f" (attitude 1-sigma < {lim_s} deg about body x/y/z, and so on >= {100 * CONVERGED_FRACTION:.0f} % "
                    "of the samples after it)")
    msgs.append(f"used {int(fw.used.sum())}/{int(use.sum())} usable samples; {int(disturbed.sum())} flagged disturbed")
    for m in msgs:
        log.info(m)
    inr_f = fw.inertia_series("filt")
    est = Estimate(t_ns=t, q_gcrs_from_body=q_s, w_body_rad_s=w_s, sigma_body_deg=sig_s,
                    spin_inertia_kgm2=sm.spin_inertia_kgm2, spin_inertia_sigma_kgm2=sm.spin_inertia_sigma_kgm2,
                    residual_body_nT=res, field_error_gcrs_nT=sm.field_error_gcrs_nT, dipole_body_Am2=sm.dipole_body_Am2,
                    q_filt=quat_positive(fw.q_filt), w_filt=fw.h_filt / inr_f, sigma_filt_deg=sig_f,
                    disturbed=disturbed, cusum=fw.cusum_g, innov_nT=fw.innov_nT, nu=fw.nu, used=fw.used,
                    events=tuple(events), log=tuple(msgs), converged_ns=conv, forward=fw, smoothed=sm,
                    attitude_cov_rad2=cov_s, start_index=int(ks), released=fw.released,
                    quiet_flagged=quiet_held, reported=reported_only,
                    alternatives_q=(np.stack([quat_multiply(sm.q_gcrs_from_body, rotvec_to_quat(d)) for _, _, d in mix],
                                             axis=1) if mix else None),
                    alternatives_weight=tuple(w for _, w, _ in mix), alternatives_label=tuple(lab for lab, _, _ in mix))

    def finish():
        extra, notes = covariance_extra()
        for m in notes:
            log.info(m)
        if not np.any(extra):
            return replace(est, log=est.log + tuple(notes), finish=None)
        Pa = est.attitude_cov_rad2 + np.where(np.isfinite(extra), extra, 0.0)
        sig = np.degrees(np.sqrt(np.maximum(np.stack([Pa[:, i, i] for i in range(3)], 1), 0.0)))
        return replace(est, sigma_body_deg=sig, attitude_cov_rad2=Pa, log=est.log + tuple(notes), finish=None)

    est = replace(est, finish=finish)
    return est.with_covariance_terms() if covariance_terms else est
