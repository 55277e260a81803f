"""Forward multiplicative quaternion EKF (Bak 1999 ch. 4.6-4.7, 7.3; Lefferts, Markley &
Shuster 1982) and the array-level estimator entry point :func:`estimate`.

Full state: ``q_gcrs_from_body``, body angular momentum ``h`` (``w = h / I``), spin-axis inertia
``J``, field-model error ``e`` (GCRS, nT, first-order Gauss-Markov) and a residual dipole ``m``
(body, A m^2).  Error state and dynamics: :mod:`recon.dynamics`.

Measurement (thesis eq. 4.88): ``z = R(q)^T (b_ref + e) + v``, ``v`` white with variance
``noise_nT^2 + ref_white_nT^2``; linearised ``H = [[zhat x], 0, 0, R^T, 0]``; the three
components are processed as sequential scalars (valid because ``R`` is isotropic) with the
Joseph-form covariance update evaluated in ``O(n^2)`` per scalar
(``P1 = P - K v^T``, ``P2 = P1 - (P1 h) K^T + r K K^T`` = ``(I - K h^T) P (I - K h^T)^T + r K K^T``).
After each sample the error state is folded into the full state multiplicatively
(``q <- q ⊗ exp(dtheta/2)``) and reset to zero.

Disturbance handling (thesis 7.7): the CUSUM of :mod:`recon.detect` on the innovations
normalised by the filter's predicted innovation variance plus a per-axis gate; while either
fires, the sample is not used (flagged disturbed).  With ``DetectorOptions.deweight`` ("auto": spinners)
a sample inside a CUSUM alarm still updates the state with the H1 variance
``R + max(s1^2, r^2)`` instead of none, so a spinner whose inertia was just reset at an eclipse
transition, or a pointer's yaw, stays locked through a minutes-long auroral crossing (measured:
without it the freja seed-1 pass lost the spin phase for good); gated single samples, and
everything with ``deweight="off"`` (thesis 7.7), propagate on the dynamics alone.

Eclipse-synchronised inertia model (thesis 7.3.1): at each eclipse entry/exit the spin-axis
inertia variance is increased by ``inertia_reset_sigma_kgm2^2`` (a new random constant), so the
filter, and the smoother through ``P-``, estimate a new constant after each transition.

:func:`run_forward` is compiled with numba; :func:`run_forward_reference` is the same algorithm in
readable numpy (the tests compare them to 1e-9).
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
    nb_inertia_torque_psd,
    nb_mm,
    nb_n_substeps,
    nb_sandwich,
    nb_process_noise_diag,
    nb_propagate_state,
    nb_quat_mul,
    nb_rotvec_quat,
)
from .errors import ConvergenceError, InputError
from .rotations import quat_positive, quat_rotate, quat_conj

log = logging.getLogger(__name__)

__all__ = ["EstimatorOptions", "ForwardPass", "Estimate", "run_forward", "run_forward_reference", "estimate"]


@dataclass(frozen=True)
class EstimatorOptions:
    """``[estimator]`` section of the mission file.  Defaults follow thesis tables 5.x / 7.2 where
    they exist and are otherwise physical orders of magnitude for a LEO micro/small satellite."""

    # process noise (continuous PSDs, thesis 5.4.2)
    att_noise_rad_rtHz: float = 1e-6          # small stabilising noise on attitude
    torque_noise_Nm_rtHz: float = -1.0        # unmodelled input torques; < 0: auto (spinner 1e-4, else 1e-5)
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
    outage_att_noise_rad_rtHz: float = -1.0   # extra attitude noise while data are rejected; < 0: auto
                                              # (spinner 0: momentum carries it; else 5e-3)
    # measurement
    ref_white_nT: float = 3.0                 # white part of the reference-field error (added to noise_nT)
    # states
    inertia_state: str = "auto"               # "auto" (spinners) | "on" | "off"
    field_error_states: bool = True           # first-order Gauss-Markov field-model error (GCRS)
    field_error_sigma_nT: float = 30.0        # its steady-state sigma
    field_error_tau_s: float = 300.0          # its correlation time
    dipole_states: str = "auto"               # "auto" (gravity_gradient) | "on" | "off"
    dipole_sigma_Am2: float = 0.5             # prior sigma of the residual dipole
    dipole_noise_Am2_rtHz: float = 0.0
    gravity_gradient: bool = True
    # initial uncertainty / eclipse resets
    inertia_sigma_kgm2: float = 5.0           # prior sigma of the spin-axis inertia
    inertia_reset_sigma_kgm2: float = 5.0     # added at each eclipse transition (thesis 7.3.1)
    eclipse_resets: bool = True
    inertia_window_s: float = 900.0           # after a transition J also random-walks this long (thermal lag)
    att_sigma0_deg: float = 0.0               # 0: take it from the initialiser / prior
    rate_sigma0_rad_s: float = 0.0            # 0: take it from the initialiser / prior
    # integration
    max_rot_per_substep_rad: float = 0.1
    max_substep_s: float = 10.0
    # initialisation
    init_window_s: float = 600.0              # data window the initialiser and the hypothesis bank use
    init_hypotheses: bool = True              # score initial hypotheses by innovation likelihood

    def __post_init__(self) -> None:
        if self.inertia_state not in ("auto", "on", "off"):
            raise ValueError(f"inertia_state must be 'auto', 'on' or 'off', got {self.inertia_state!r}")
        if self.dipole_states not in ("auto", "on", "off"):
            raise ValueError(f"dipole_states must be 'auto', 'on' or 'off', got {self.dipole_states!r}")
        for name in ("field_error_tau_s", "max_rot_per_substep_rad", "max_substep_s", "field_error_sigma_nT"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("aero_torque_corr_s",):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("att_noise_rad_rtHz", "inertia_noise_kgm2_rtHz", "ref_white_nT",
                     "dipole_sigma_Am2", "dipole_noise_Am2_rtHz", "inertia_sigma_kgm2",
                     "inertia_reset_sigma_kgm2", "inertia_window_s", "inertia_rel_sigma", "inertia_noise_corr_s", "att_sigma0_deg", "rate_sigma0_rad_s", "init_window_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


def resolve_options(options: EstimatorOptions, kind: str) -> EstimatorOptions:
    """Replace the 'auto' (negative) defaults by their per-kind values (measured on the
    simulator's freja/orsted passes: a spinner's momentum carries its attitude through
    outages, a gravity-gradient pointer's yaw does not)."""
    kw = {}
    if options.torque_noise_Nm_rtHz < 0:
        kw["torque_noise_Nm_rtHz"] = 1e-4 if kind == "spinner" else 1e-5
    if options.outage_att_noise_rad_rtHz < 0:
        kw["outage_att_noise_rad_rtHz"] = 0.0 if kind == "spinner" else 5e-3
    if options.auroral_field_sigma_nT < 0:
        kw["auroral_field_sigma_nT"] = 100.0 if kind == "gravity_gradient" else 0.0
    if options.aero_torque_sigma_Nm < 0:
        kw["aero_torque_sigma_Nm"] = 0.0
    return replace(options, **kw) if kw else options


def field_error_variance_nT2(b_ref_gcrs_nT: np.ndarray, r_gcrs_km: np.ndarray, opts: EstimatorOptions) -> np.ndarray:
    """(N,) steady-state variance (nT^2) of the Gauss-Markov reference-field error per GCRS axis:
    ``field_error_sigma_nT^2`` plus, inside the auroral zone, ``auroral_field_sigma_nT^2`` (the
    auroral-latitude prior: field-aligned currents, hundreds of nT perpendicular to B, live there).
    Magnetic latitude from the model field's dip ``I`` (dipole relation ``tan I = 2 tan lat``,
    Wertz 1978 H), so no geomagnetic frame is needed; a smooth 5-degree taper at the zone edges."""
    b = np.asarray(b_ref_gcrs_nT, float)
    r = np.asarray(r_gcrs_km, float)
    base = np.full(b.shape[0], opts.field_error_sigma_nT**2)
    if opts.auroral_field_sigma_nT <= 0:
        return base
    bn = np.linalg.norm(b, axis=1)
    rn = np.linalg.norm(r, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        sin_dip = np.clip(-np.sum(b * r, axis=1) / (bn * rn), -1.0, 1.0)
    dip = np.arcsin(np.nan_to_num(sin_dip))
    lat = np.degrees(np.abs(np.arctan(0.5 * np.tan(dip))))
    lo, hi = opts.auroral_maglat_deg
    w = np.clip((lat - lo) / 5.0 + 0.5, 0, 1) * np.clip((hi - lat) / 5.0 + 0.5, 0, 1)
    return base + w * opts.auroral_field_sigma_nT**2


def _aero_psd(opts: EstimatorOptions, inertia: np.ndarray) -> np.ndarray:
    """Per-axis PSD (N^2 m^2 s) of a slow torque ``sigma`` of correlation time ``T`` seen as white,
    ``2 sigma^2 T``, on the two axes perpendicular to the smallest-moment (boom) axis: drag on a
    centre-of-pressure offset along the boom has no component about it."""
    out = np.full(3, 2.0 * max(opts.aero_torque_sigma_Nm, 0.0) ** 2 * opts.aero_torque_corr_s)
    out[int(np.argmin(inertia))] = 0.0
    return out


def _deweight_on(det: DetectorOptions, kind: str) -> bool:
    """Whether samples inside a CUSUM alarm update the state with the H1 variance."""
    return det.deweight == "on" or (det.deweight == "auto" and kind == "spinner")


# index of the parameter vector ``par`` carried next to q and h (always 7 long: J, e(3), m(3))
_PJ, _PE, _PM = 0, 1, 4


@dataclass(frozen=True)
class ForwardPass:
    """Everything the RTS smoother needs, and the filtered products.

    ``q_pred/q_filt (N,4)`` q_gcrs_from_body; ``h_pred/h_filt (N,3)`` N m s; ``par_pred/par_filt
    (N,7)`` = [J kg m^2, e_gcrs nT (3), m_body A m^2 (3)]; ``P_pred/P_filt (N,n,n)``;
    ``phi (N,n,n)`` with ``phi[k]`` the transition k -> k+1 (last one unused); ``innov_nT,
    s_pred_nT2, cusum_g (N,3)``; ``used, tripped, gated, forced (N,)``.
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
def _params(opts: EstimatorOptions, det: DetectorOptions, noise_nT: float, use_gg: bool, inertia: np.ndarray,
            spin_axis: int, kind: str = "free") -> np.ndarray:
    """Flat float64 parameter vector of the compiled kernel (documented by the names below)."""
    tau = opts.field_error_tau_s
    p = np.array([
        opts.att_noise_rad_rtHz**2,                       # 0 q_att
        opts.torque_noise_Nm_rtHz**2,                     # 1 q_torque
        opts.inertia_noise_kgm2_rtHz**2,                  # 2 q_inertia
        2.0 * opts.field_error_sigma_nT**2 / tau,         # 3 q_field (GM drive)
        opts.dipole_noise_Am2_rtHz**2,                    # 4 q_dipole
        tau,                                              # 5 tau_e
        noise_nT**2 + opts.ref_white_nT**2,               # 6 R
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
        det.deweight_factor,                              # 27 H1-update variance multiplier
        *_aero_psd(opts, inertia),                        # 28-30 slow torque PSD per body axis
    ], dtype=np.float64)
    return p


@numba.njit(cache=True)
def _phi_q(F, qc, dt, nsub):
    """Transition and discrete noise over dt: second-order series on dt/2^k, then doubling
    (``Phi_2h = Phi_h^2``, ``Q_2h = Phi_h Q_h Phi_h^T + Q_h``)."""
    k = 0
    while (1 << k) < nsub:
        k += 1
    h = dt / (1 << k)
    Phi, Qd = nb_discretise(F, qc, h)
    for _ in range(k):
        Qd = nb_sandwich(Phi, Qd, Qd)
        Phi = nb_mm(Phi, Phi)
    return Phi, Qd


@numba.njit(cache=True)
def _forward_kernel(t_s, z, bref, r_km, dip, usable, transition, jq, ve, inertia0, layout, q0, h0, par0, P0, prm):
    N = t_s.shape[0]
    n = layout[0]
    i_j = layout[1]
    i_e = layout[2]
    i_m = layout[3]
    s_ax = layout[4]
    use_gg = prm[10] > 0.5
    det_on = prm[11] > 0.5
    Rm = prm[6]
    qc = nb_process_noise_diag(layout, prm[0], prm[1], prm[2], prm[3], prm[4])

    q_pred = np.empty((N, 4))
    h_pred = np.empty((N, 3))
    par_pred = np.empty((N, 7))
    q_filt = np.empty((N, 4))
    h_filt = np.empty((N, 3))
    par_filt = np.empty((N, 7))
    P_pred = np.empty((N, n, n))
    P_filt = np.empty((N, n, n))
    phi = np.zeros((N, n, n))
    innov = np.full((N, 3), np.nan)
    s_pred = np.full((N, 3), np.nan)
    gout = np.zeros((N, 3))
    used = np.zeros(N, dtype=np.bool_)
    tripped = np.zeros(N, dtype=np.bool_)
    gated = np.zeros(N, dtype=np.bool_)
    forced = np.zeros(N, dtype=np.bool_)

    q = q0.copy()
    h = h0.copy()
    par = par0.copy()
    P = P0.copy()
    g = np.zeros(3)
    last_used_t = t_s[0]
    last_full_t = t_s[0]
    inertia = inertia0.copy()
    # snapshot of the filtered state at the last sample where every CUSUM was 0 (k = -1: prior)
    snap_k = -1
    snap_q = q.copy()
    snap_h = h.copy()
    snap_par = par.copy()
    snap_P = P.copy()
    snap_t = last_used_t
    block_until = -1
    prev_trip = False
    rejecting = False
    k = 0
    while k < N:
        if k > 0:
            dt = t_s[k] - t_s[k - 1]
            if i_j >= 0:
                inertia[s_ax] = par[_PJ]
            dip_tot = dip[k - 1] + par[_PM:_PM + 3]
            bg = bref[k - 1] + par[_PE:_PE + 3]
            nsub = nb_n_substeps(h, inertia, dt, prm[8], prm[9])
            if i_j >= 0:
                qc[i_j] = prm[2] + jq[k]
            if i_e >= 0:
                for i in range(3):
                    qc[i_e + i] = 2.0 * ve[k] / prm[5]
            qi = nb_inertia_torque_psd(q, h, inertia, r_km[k - 1], use_gg, prm[22], prm[23], prm[26])
            for i in range(3):
                qc[3 + i] = prm[1] + qi[i] + prm[28 + i]
                # while the data are rejected the model alone carries the attitude: widen it
                qc[i] = prm[0] + (prm[24] if rejecting else 0.0)
            F = nb_error_jacobian(q, h, inertia, r_km[k - 1], bg, dip_tot, use_gg, layout, prm[5])
            Phi, Qd = _phi_q(F, qc, dt, nsub)
            q, h = nb_propagate_state(q, h, inertia, r_km[k - 1], bg, dip_tot, use_gg, dt, nsub)
            if i_e >= 0:
                par[_PE:_PE + 3] *= np.exp(-dt / prm[5])
            P = nb_sandwich(Phi, P, Qd)
            if i_j >= 0 and transition[k]:
                P[i_j, i_j] += prm[7]
            if i_e >= 0 and ve[k] > ve[k - 1]:
                # entering a zone of larger field error: its variance at once, not after tau
                for i in range(3):
                    P[i_e + i, i_e + i] += ve[k] - ve[k - 1]
            phi[k - 1] = Phi
        q_pred[k] = q
        h_pred[k] = h
        par_pred[k] = par
        P_pred[k] = P
        # a rewind revisits samples: clear what the first visit wrote
        used[k] = False
        tripped[k] = False
        gated[k] = False
        forced[k] = False
        innov[k] = np.nan
        s_pred[k] = np.nan
        if usable[k]:
            A = nb_dcm(q)
            bg = bref[k] + par[_PE:_PE + 3]
            zhat = np.empty(3)
            for i in range(3):
                zhat[i] = A[0, i] * bg[0] + A[1, i] * bg[1] + A[2, i] * bg[2]
            Hm = np.zeros((3, n))
            # d z / d dtheta = [zhat x]
            Hm[0, 1] = -zhat[2]
            Hm[0, 2] = zhat[1]
            Hm[1, 0] = zhat[2]
            Hm[1, 2] = -zhat[0]
            Hm[2, 0] = -zhat[1]
            Hm[2, 1] = zhat[0]
            if i_e >= 0:
                for i in range(3):
                    for j in range(3):
                        Hm[i, i_e + j] = A[j, i]
            res = z[k] - zhat
            S = np.empty(3)
            Rk = np.full(3, Rm)
            dewt = False
            for i in range(3):
                acc = 0.0
                for a in range(n):
                    if Hm[i, a] != 0.0:
                        for b in range(n):
                            acc += Hm[i, a] * P[a, b] * Hm[i, b]
                S[i] = acc + Rm
            innov[k] = res
            s_pred[k] = S
            use = True
            if det_on and k <= block_until:
                # re-run after a rewind: the stretch from the change point to the alarm
                tripped[k] = True
                use = False
                if prm[25] >= 0.0 and t_s[k] - last_full_t > prm[25]:
                    dewt = True
                    for i in range(3):
                        Rk[i] = Rm + prm[27] * max(max(S[i], prm[14]) * prm[15], res[i] * res[i])
            elif det_on and t_s[k] - t_s[0] >= prm[12]:
                trip = False
                gate = False
                for i in range(3):
                    s0 = max(S[i], prm[14])
                    llr = 0.5 * np.log(1.0 / prm[15]) + 0.5 * res[i] * res[i] * (1.0 / s0 - 1.0 / (s0 * prm[15]))
                    g[i] = min(max(0.0, g[i] + llr), prm[17])
                    if g[i] > prm[16]:
                        trip = True
                    if abs(res[i]) > prm[13] * np.sqrt(S[i]):
                        gate = True
                if trip and not prev_trip and t_s[k] - (t_s[0] if snap_k < 0 else t_s[snap_k]) <= prm[20]:
                    # alarm onset: the samples since the change point were already absorbed;
                    # go back to the state there and propagate across without them
                    prev_trip = True
                    block_until = k
                    q = snap_q.copy()
                    h = snap_h.copy()
                    par = snap_par.copy()
                    P = snap_P.copy()
                    last_used_t = snap_t
                    last_full_t = min(last_full_t, snap_t)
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
                        Rk[i] = Rm + prm[27] * max(max(S[i], prm[14]) * prm[15], res[i] * res[i])
                if not use and not dewt and t_s[k] - last_used_t > prm[18]:
                    # persistent rejection: the filter, not the field, is wrong; resume
                    use = True
                    forced[k] = True
                    g[:] = 0.0
                    for i in range(3):
                        P[i, i] += prm[19]
                        P[3 + i, 3 + i] += prm[21] * inertia[i] * inertia[i]
                    for i in range(3):
                        acc = 0.0
                        for a in range(n):
                            for b in range(n):
                                acc += Hm[i, a] * P[a, b] * Hm[i, b]
                        S[i] = acc + Rm
            gout[k] = g
            rejecting = not (use or dewt)
            if use or dewt:
                if use:
                    used[k] = True
                    last_used_t = t_s[k]
                    last_full_t = t_s[k]
                dx = np.zeros(n)
                v = np.empty(n)
                K = np.empty(n)
                w = np.empty(n)
                for i in range(3):
                    hv = Hm[i]
                    for a in range(n):
                        acc = 0.0
                        for b in range(n):
                            if hv[b] != 0.0:
                                acc += P[a, b] * hv[b]
                        v[a] = acc
                    s = Rk[i]
                    for a in range(n):
                        s += hv[a] * v[a]
                    e = res[i]
                    for a in range(n):
                        e -= hv[a] * dx[a]
                    for a in range(n):
                        K[a] = v[a] / s
                        dx[a] += K[a] * e
                    # Joseph form, factored: P1 = (I - K h^T) P; P2 = P1 (I - K h^T)^T + R K K^T
                    for a in range(n):
                        for b in range(n):
                            P[a, b] -= K[a] * v[b]
                    for a in range(n):
                        acc = 0.0
                        for b in range(n):
                            if hv[b] != 0.0:
                                acc += P[a, b] * hv[b]
                        w[a] = acc
                    for a in range(n):
                        for b in range(n):
                            P[a, b] += -w[a] * K[b] + Rk[i] * K[a] * K[b]
                for a in range(n):
                    for b in range(a + 1, n):
                        sym = 0.5 * (P[a, b] + P[b, a])
                        P[a, b] = sym
                        P[b, a] = sym
                # multiplicative reset
                q = nb_quat_mul(q, nb_rotvec_quat(dx[0:3]))
                q = q / np.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
                h = h + dx[3:6]
                if i_j >= 0:
                    par[_PJ] += dx[i_j]
                if i_e >= 0:
                    par[_PE:_PE + 3] += dx[i_e:i_e + 3]
                if i_m >= 0:
                    par[_PM:_PM + 3] += dx[i_m:i_m + 3]
        else:
            gout[k] = g
        q_filt[k] = q
        h_filt[k] = h
        par_filt[k] = par
        P_filt[k] = P
        if k > block_until and g[0] == 0.0 and g[1] == 0.0 and g[2] == 0.0:
            snap_k = k
            snap_q[:] = q
            snap_h[:] = h
            snap_par[:] = par
            snap_P[:, :] = P
            snap_t = last_used_t
        k += 1
    return (q_pred, h_pred, par_pred, q_filt, h_filt, par_filt, P_pred, P_filt, phi, innov, s_pred, gout,
            used, tripped, gated, forced)


# --------------------------------------------------------------------------------------------
# plain-Python reference of the same algorithm (readable matrix form)
# --------------------------------------------------------------------------------------------
def _reference_kernel(t_s, z, bref, r_km, dip, usable, transition, jq, ve, inertia0, layout, q0, h0, par0, P0, prm):
    """Readable numpy version of :func:`_forward_kernel`; physics from the dynamics kernels'
    interpreted ``py_func``."""
    jac = nb_error_jacobian.py_func
    prop = nb_propagate_state.py_func
    nsubf = nb_n_substeps.py_func
    disc = nb_discretise.py_func
    qmul = nb_quat_mul.py_func
    expq = nb_rotvec_quat.py_func
    n, i_j, i_e, i_m, s_ax = (int(x) for x in layout)
    N = len(t_s)
    Rm = prm[6]
    qc = nb_process_noise_diag.py_func(layout, prm[0], prm[1], prm[2], prm[3], prm[4])
    out = {k: [] for k in ("qp", "hp", "pp", "qf", "hf", "pf", "Pp", "Pf", "innov", "S", "g",
                           "used", "trip", "gate", "forced")}
    phis = np.zeros((N, n, n))
    q, h, par, P = q0.copy(), h0.copy(), par0.copy(), P0.copy()
    g = np.zeros(3)
    last_used_t = last_full_t = t_s[0]
    inertia = inertia0.copy()
    snap = (-1, q.copy(), h.copy(), par.copy(), P.copy(), last_used_t)
    block_until = -1
    prev_trip = False
    rejecting = False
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
            if i_j >= 0:
                qc[i_j] = prm[2] + jq[k]
            if i_e >= 0:
                qc[i_e:i_e + 3] = 2.0 * ve[k] / prm[5]
            qc[3:6] = prm[1] + nb_inertia_torque_psd.py_func(q, h, inertia, r_km[k - 1], prm[10] > 0.5, prm[22], prm[23],
                                                             prm[26]) + prm[28:31]
            qc[0:3] = prm[0] + (prm[24] if rejecting else 0.0)
            F = jac(q, h, inertia, r_km[k - 1], bg, dip_tot, prm[10] > 0.5, layout, prm[5])
            levels = int(math.ceil(math.log2(nsub))) if nsub > 1 else 0
            Phi, Qd = disc(F, qc, dt / 2**levels)
            for _ in range(levels):
                Qd = Phi @ Qd @ Phi.T + Qd
                Phi = Phi @ Phi
            q, h = prop(q, h, inertia, r_km[k - 1], bg, dip_tot, prm[10] > 0.5, dt, nsub)
            if i_e >= 0:
                par[_PE:_PE + 3] *= np.exp(-dt / prm[5])
            P = Phi @ P @ Phi.T + Qd
            if i_j >= 0 and transition[k]:
                P[i_j, i_j] += prm[7]
            if i_e >= 0 and ve[k] > ve[k - 1]:
                P[i_e:i_e + 3, i_e:i_e + 3] += (ve[k] - ve[k - 1]) * np.eye(3)
            P = 0.5 * (P + P.T)
            phis[k - 1] = Phi
        out["qp"].append(q.copy()); out["hp"].append(h.copy()); out["pp"].append(par.copy()); out["Pp"].append(P.copy())
        res = np.full(3, np.nan)
        S = np.full(3, np.nan)
        used = trip = gate = frc = False
        if usable[k]:
            A = nb_dcm.py_func(q)
            zhat = A.T @ (bref[k] + par[_PE:_PE + 3])
            H = np.zeros((3, n))
            H[:, 0:3] = np.array([[0, -zhat[2], zhat[1]], [zhat[2], 0, -zhat[0]], [-zhat[1], zhat[0], 0]])
            if i_e >= 0:
                H[:, i_e:i_e + 3] = A.T
            res = z[k] - zhat
            S = np.einsum("ia,ab,ib->i", H, P, H) + Rm
            Rk = np.full(3, Rm)
            dewt = False
            use = True

            def h1_variance():
                return Rm + prm[27] * np.maximum(np.maximum(S, prm[14]) * prm[15], res**2)
            long_trip = prm[25] >= 0.0 and t_s[k] - last_full_t > prm[25]
            if prm[11] > 0.5 and k <= block_until:
                trip, use = True, False
                if long_trip:
                    dewt, Rk = True, h1_variance()
            elif prm[11] > 0.5 and t_s[k] - t_s[0] >= prm[12]:
                s0 = np.maximum(S, prm[14])
                s1 = s0 * prm[15]
                g = np.minimum(np.maximum(0.0, g + np.log(np.sqrt(s0 / s1)) + res**2 / (2 * s0) - res**2 / (2 * s1)), prm[17])
                trip = bool(np.any(g > prm[16]))
                gate = bool(np.any(np.abs(res) > prm[13] * np.sqrt(S)))
                t_snap = t_s[0] if snap[0] < 0 else t_s[snap[0]]
                if trip and not prev_trip and t_s[k] - t_snap <= prm[20]:
                    prev_trip = True
                    block_until = k
                    k, q, h, par, P, last_used_t = snap[0] + 1, snap[1].copy(), snap[2].copy(), snap[3].copy(), snap[4].copy(), snap[5]
                    last_full_t = min(last_full_t, snap[5])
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
            if use or dewt:
                if use:
                    used = True
                    last_used_t = last_full_t = t_s[k]
                dx = np.zeros(n)
                for i in range(3):
                    hv = H[i]
                    s = hv @ P @ hv + Rk[i]
                    K = P @ hv / s
                    dx = dx + K * (res[i] - hv @ dx)
                    IKH = np.eye(n) - np.outer(K, hv)
                    P = IKH @ P @ IKH.T + Rk[i] * np.outer(K, K)
                P = 0.5 * (P + P.T)
                q = qmul(q, expq(dx[0:3]))
                q = q / np.linalg.norm(q)
                h = h + dx[3:6]
                if i_j >= 0:
                    par[_PJ] += dx[i_j]
                if i_e >= 0:
                    par[_PE:_PE + 3] += dx[i_e:i_e + 3]
                if i_m >= 0:
                    par[_PM:_PM + 3] += dx[i_m:i_m + 3]
        for key, val in (("innov", res), ("S", S), ("g", g.copy()), ("used", used), ("trip", trip),
                         ("gate", gate), ("forced", frc), ("qf", q.copy()), ("hf", h.copy()),
                         ("pf", par.copy()), ("Pf", P.copy())):
            out[key].append(val)
        if k > block_until and np.all(g == 0.0):
            snap = (k, q.copy(), h.copy(), par.copy(), P.copy(), last_used_t)
        k += 1
    a = {k: np.array(v) for k, v in out.items()}
    return (a["qp"], a["hp"], a["pp"], a["qf"], a["hf"], a["pf"], a["Pp"], a["Pf"], phis, a["innov"], a["S"],
            a["g"], a["used"], a["trip"], a["gate"], a["forced"])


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
    """Error-state layout for a spacecraft kind (inertia state for spinners, residual dipole for
    gravity-gradient pointers, unless the options say otherwise)."""
    inertia_on = opts.inertia_state == "on" or (opts.inertia_state == "auto" and kind == "spinner")
    dipole_on = opts.dipole_states == "on" or (opts.dipole_states == "auto" and kind == "gravity_gradient")
    return make_layout(inertia_on, opts.field_error_states, dipole_on, int(np.argmax(inertia_kgm2)))


def initial_covariance(layout: Layout, inertia: np.ndarray, att_sigma_rad: float, rate_sigma_rad_s: float,
                       opts: EstimatorOptions, w0_body_rad_s=None) -> np.ndarray:
    """Initial error covariance: attitude and rates independent, rates mapped to momentum
    (``sigma_h = I sigma_w``).  With a spin-axis inertia state, ``h_s = J w_s`` with ``J`` and
    ``w_s`` independent, so ``var h_s = (J sigma_w)^2 + (w_s sigma_J)^2`` and
    ``cov(h_s, J) = w_s sigma_J^2``: only ``h/J`` is known from the spin rate, and a prior on
    ``h`` alone would pin ``J`` to ``sigma_w / w`` (overconfident inertia)."""
    d = np.zeros(layout.n)
    d[0:3] = att_sigma_rad**2
    d[3:6] = (inertia * rate_sigma_rad_s) ** 2
    if layout.i_j >= 0:
        d[layout.i_j] = opts.inertia_sigma_kgm2**2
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


def run_forward(t_ns, b_body_meas_nT, b_ref_gcrs_nT, r_gcrs_km, eclipse, usable, inertia_kgm2, *,
                q0, w0_body_rad_s, P0=None, att_sigma0_rad=math.radians(5.0), rate_sigma0_rad_s=1e-3,
                layout: Layout | None = None, kind: str = "free", noise_nT: float = 1.0,
                options: EstimatorOptions = EstimatorOptions(), detector: DetectorOptions = DetectorOptions(),
                dipole_Am2=None, par0=None, reference: bool = False) -> ForwardPass:
    """Forward MEKF pass over ``N`` samples.

    Inputs: ``t_ns (N,)`` int64 UTC ns; ``b_body_meas_nT (N,3)`` calibrated field, body;
    ``b_ref_gcrs_nT (N,3)`` reference (IGRF) field, GCRS; ``r_gcrs_km (N,3)``; ``eclipse, usable
    (N,)`` bool; ``inertia_kgm2 (3,)`` principal moments (body axes are principal axes);
    ``q0 (4,)`` q_gcrs_from_body and ``w0_body_rad_s (3,)`` at ``t_ns[0]``; ``dipole_Am2 (N,3)``
    magnetorquer telemetry (body) or None.  ``reference=True`` runs the plain-Python path.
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
        par0 = np.zeros(7)
        par0[_PJ] = inr[lay.spin_axis]
    par0 = np.asarray(par0, float).copy()
    if lay.i_j >= 0:
        # the initial rate guess keeps its meaning w = h / I with the initial inertia
        h0[lay.spin_axis] = par0[_PJ] * np.asarray(w0_body_rad_s, float)[lay.spin_axis]
    if P0 is None:
        P0 = initial_covariance(lay, inr, att_sigma0_rad, rate_sigma0_rad_s, options, w0_body_rad_s)
    t_s = (t - t[0]) * 1e-9
    transition = np.zeros(t.size, bool)
    transition[1:] = ecl[1:] != ecl[:-1]
    if not options.eclipse_resets:
        transition[:] = False
    # after each transition the inertia may keep drifting (thermal lag): random walk whose
    # variance over the window equals the reset variance; elsewhere a random constant
    jq = np.zeros(t.size)
    if options.inertia_window_s > 0:
        for k in np.flatnonzero(transition):
            sel = (t_s >= t_s[k]) & (t_s < t_s[k] + options.inertia_window_s)
            jq[sel] += options.inertia_reset_sigma_kgm2**2 / options.inertia_window_s
    ve = field_error_variance_nT2(bref, r, options)
    prm = _params(options, detector, noise_nT, options.gravity_gradient, inr, lay.spin_axis, kind)
    kern = _reference_kernel if reference else _forward_kernel
    outs = kern(t_s, np.ascontiguousarray(z), np.ascontiguousarray(bref), np.ascontiguousarray(r),
                np.ascontiguousarray(dip), use, transition, jq, ve, inr.copy(), lay.as_array(), q0, h0, par0,
                np.ascontiguousarray(P0, dtype=float), prm)
    (qp, hp, pp, qf, hf, pf, Pp, Pf, phi, innov, S, g, used, trip, gate, frc) = outs
    return ForwardPass(t_ns=t, layout=lay, inertia_kgm2=inr, q_pred=qp, h_pred=hp, par_pred=pp, q_filt=qf,
                       h_filt=hf, par_filt=pf, P_pred=Pp, P_filt=Pf, phi=phi, innov_nT=innov, s_pred_nT2=S,
                       cusum_g=g, used=used, tripped=trip, gated=gate, forced=frc)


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


def _hypothesis_P0(hy, lay: Layout, inr: np.ndarray, att_sigma_rad: float, rate_sigma_rad_s: float,
                   opts: EstimatorOptions) -> np.ndarray:
    """Initial covariance for a hypothesis (momentum prior correlated with J, see initial_covariance)."""
    return initial_covariance(lay, inr, att_sigma_rad, rate_sigma_rad_s, opts, hy.w_body_rad_s)


def _score(fw: ForwardPass) -> float:
    """Negative log-likelihood per used scalar innovation over the second half of the window."""
    N = len(fw.t_ns)
    sel = fw.used.copy()
    sel[: N // 2] = False
    if sel.sum() < 5:
        return math.inf
    S = fw.s_pred_nT2[sel]
    r = fw.innov_nT[sel]
    return float(np.mean(r * r / S + np.log(S)))


def _converged_ns(t_ns, sigma_deg, limit_deg):
    ok = np.all(sigma_deg < limit_deg, axis=1)
    if not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    return int(t_ns[0]) if bad.size == 0 else int(t_ns[min(bad[-1] + 1, len(t_ns) - 1)])


def estimate(t_ns, b_body_meas_nT, b_ref_gcrs_nT, r_gcrs_km, eclipse, usable, inertia_kgm2, kind: str,
             noise_nT: float, options: EstimatorOptions = EstimatorOptions(),
             detector: DetectorOptions = DetectorOptions(), dipole_Am2=None, q0=None, w0_body_rad_s=None,
             prior=None, converged_limit_deg: float = 2.0) -> Estimate:
    """Attitude from magnetometer data: initialise, forward MEKF with CUSUM/gating, RTS smoother,
    optional second pass excluding anomalies found against the smoothed attitude.

    Arrays as in :func:`run_forward`; ``kind`` "spinner" | "gravity_gradient" | "free";
    ``noise_nT`` the magnetometer white noise (1-sigma per axis).  ``q0 (4,)`` / ``w0_body_rad_s
    (3,)`` a known initial state at ``t_ns[0]`` (skips the initialiser); ``prior`` a
    :class:`recon.init.PriorOptions` from the mission ``[prior]`` section.
    """
    from . import init as _init
    from .smoother import rts

    t, z, bref, r, ecl, use, inr, dip = _check_inputs(t_ns, b_body_meas_nT, b_ref_gcrs_nT, r_gcrs_km, eclipse,
                                                      usable, inertia_kgm2, dipole_Am2)
    if kind not in ("spinner", "gravity_gradient", "free"):
        raise InputError(f"kind must be 'spinner', 'gravity_gradient' or 'free', got {kind!r}")
    msgs: list[str] = []
    options = resolve_options(options, kind)
    lay = choose_layout(kind, inr, options)
    msgs.append(f"error state n={lay.n}: attitude, momentum"
                + (f", spin-axis inertia (axis {lay.spin_axis})" if lay.i_j >= 0 else "")
                + (", field-model error (GM)" if lay.i_e >= 0 else "")
                + (", residual dipole" if lay.i_m >= 0 else ""))
    dip_in = None if dipole_Am2 is None else dip
    common = dict(layout=lay, kind=kind, noise_nT=noise_nT, options=options, dipole_Am2=dip_in)

    if q0 is not None:
        w = np.zeros(3) if w0_body_rad_s is None else np.asarray(w0_body_rad_s, float)
        if w0_body_rad_s is None and kind == "spinner":
            sf = _init.fit_spin(t, z, bref, use, lay.spin_axis, options.init_window_s)
            w[lay.spin_axis] = sf.rate_rad_s
            msgs.append(sf.message)
        hyps = [_init.Hypothesis(np.asarray(q0, float), w, math.radians(5.0), 1e-3, "given")]
    else:
        hyps, m = _init.hypotheses(t, z, bref, r, use, inr, kind, options.init_window_s, prior)
        msgs.extend(m)
    if len(hyps) > 1 and options.init_hypotheses:
        win = (t - t[0]) * 1e-9 <= options.init_window_s
        if win.sum() < 10:
            win[:] = True
        scores = []
        for hy in hyps:
            fw = run_forward(t[win], z[win], bref[win], r[win], ecl[win], use[win], inr, q0=hy.q_gcrs_from_body,
                             w0_body_rad_s=hy.w_body_rad_s,
                             P0=_hypothesis_P0(hy, lay, inr, hy.att_sigma_rad, hy.rate_sigma_rad_s, options),
                             detector=replace(detector, enabled=False),
                             **{**common, "dipole_Am2": None if dip_in is None else dip_in[win]})
            scores.append(_score(fw))
        best = int(np.nanargmin(scores))
        msgs.append("hypothesis scores (mean NLL per innovation, lower is better): "
                    + ", ".join(f"{h.label}={s:.3f}" for h, s in zip(hyps, scores))
                    + f"; chose '{hyps[best].label}'")
        hy = hyps[best]
    else:
        hy = hyps[0]
    att0 = math.radians(options.att_sigma0_deg) if options.att_sigma0_deg > 0 else hy.att_sigma_rad
    rate0 = options.rate_sigma0_rad_s if options.rate_sigma0_rad_s > 0 else hy.rate_sigma_rad_s

    P0 = _hypothesis_P0(hy, lay, inr, att0, rate0, options)

    def one_pass(use_mask):
        fw = run_forward(t, z, bref, r, ecl, use_mask, inr, q0=hy.q_gcrs_from_body, w0_body_rad_s=hy.w_body_rad_s,
                         P0=P0, detector=detector, **common)
        return fw, rts(fw)

    fw, sm = one_pass(use)
    flagged = np.zeros(t.size, bool)
    if detector.enabled and detector.second_pass:
        res = z - quat_rotate(quat_conj(sm.q_gcrs_from_body), bref)
        bmod = quat_rotate(quat_conj(sm.q_gcrs_from_body), bref)
        an = _detect.perpendicular_anomaly_nT(t, np.where(use[:, None], res, np.nan), bmod, detector.anomaly_window_s)
        # expected scatter of the high-passed perpendicular residual: sensor + white reference error
        # and the smoothed attitude uncertainty times the field (two perpendicular components)
        bn = np.linalg.norm(bmod, axis=1)
        sig = np.sqrt(2.0 * (noise_nT**2 + options.ref_white_nT**2)
                      + (np.radians(sm.sigma_body_deg).mean(axis=1) * bn) ** 2 * 2.0)
        lim = np.maximum(detector.anomaly_floor_nT, detector.anomaly_sigma * sig)
        cus = _detect.extend_to_change_points(fw.cusum_g, fw.tripped)
        flagged = _detect.dilate(t, (np.nan_to_num(an) > lim) | cus, detector.dilate_s) & use
        # a first pass that lost lock is no basis for excluding data: keep only short runs
        for a, b in _detect.intervals(t, flagged):
            if (b - a) * 1e-9 > detector.max_outage_s:
                flagged[(t >= a) & (t <= b)] = False
        msgs.append(f"second pass: {int(flagged.sum())} samples flagged (perpendicular anomaly > {np.median(lim):.1f} nT "
                    f"or CUSUM run); re-running without them")
        fw, sm = one_pass(use & ~flagged)
    disturbed = (use & ~fw.used) | flagged
    q_s = sm.q_gcrs_from_body
    res = z - quat_rotate(quat_conj(q_s), bref)
    res[~np.all(np.isfinite(np.asarray(b_body_meas_nT, float)), axis=1)] = np.nan
    events: list[Event] = []
    for a, b in _detect.intervals(t, disturbed):
        events.append(Event("disturbance", a, b, "field disturbed: measurements not used"))
    div = _detect.nis_divergence(t, fw.nu, fw.used, detector)
    for a, b in _detect.intervals(t, div):
        events.append(Event("divergence", a, b, f"mean NIS per axis > {detector.nis_limit}: innovations "
                                               "inconsistent with the predicted covariance"))
        msgs.append(f"WARNING: innovation inconsistency {(b - a) * 1e-9:.0f} s from t0+{(a - t[0]) * 1e-9:.0f} s")
    for k in np.flatnonzero(fw.forced):
        events.append(Event("resume", int(t[k]), int(t[k]), f"updates resumed after > {detector.max_outage_s:.0f} s "
                                                             "of rejected data (possible divergence)"))
        msgs.append(f"WARNING: forced resume of measurement updates at t0+{(t[k] - t[0]) * 1e-9:.0f} s")
    if lay.i_j >= 0 and options.eclipse_resets:
        for k in np.flatnonzero(ecl[1:] != ecl[:-1]) + 1:
            events.append(Event("eclipse_transition", int(t[k]), int(t[k]),
                                f"eclipse {'entry' if ecl[k] else 'exit'}: inertia covariance reset"))
    sig_f = np.degrees(np.sqrt(np.maximum(np.stack([fw.P_filt[:, i, i] for i in range(3)], 1), 0)))
    conv = _converged_ns(t, sig_f, converged_limit_deg)
    if conv is None:
        msgs.append(f"WARNING: forward filter did not converge (attitude sigma stays above {converged_limit_deg} deg)")
    else:
        msgs.append(f"forward filter converged {(conv - t[0]) * 1e-9:.0f} s after start "
                    f"(attitude 1-sigma < {converged_limit_deg} deg from then on)")
    msgs.append(f"used {int(fw.used.sum())}/{int(use.sum())} usable samples; {int(disturbed.sum())} flagged disturbed")
    for m in msgs:
        log.info(m)
    inr_f = fw.inertia_series("filt")
    return Estimate(t_ns=t, q_gcrs_from_body=q_s, w_body_rad_s=sm.w_body_rad_s, sigma_body_deg=sm.sigma_body_deg,
                    spin_inertia_kgm2=sm.spin_inertia_kgm2, spin_inertia_sigma_kgm2=sm.spin_inertia_sigma_kgm2,
                    residual_body_nT=res, field_error_gcrs_nT=sm.field_error_gcrs_nT, dipole_body_Am2=sm.dipole_body_Am2,
                    q_filt=quat_positive(fw.q_filt), w_filt=fw.h_filt / inr_f, sigma_filt_deg=sig_f,
                    disturbed=disturbed, cusum=fw.cusum_g, innov_nT=fw.innov_nT, nu=fw.nu, used=fw.used,
                    events=tuple(events), log=tuple(msgs), converged_ns=conv, forward=fw, smoothed=sm)
