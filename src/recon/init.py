"""Attitude initialisation without a prior attitude (issue 5 item 5).

The filter needs a starting attitude within its linear range (tens of degrees).  This module
proposes *hypotheses*; :func:`recon.mekf.estimate` runs each through the forward filter over
the first minutes and keeps the one with the highest innovation likelihood (a bank of
hypotheses, Magill 1965 / Bar-Shalom et al. 2001 sec. 11.6).

* Spinners (``kind = "spinner"``, or any body whose field rotates steadily): the body field
  turns in the spin plane at the spin rate, so the unwrapped azimuth of the field about the
  spin axis gives the rate; the component along the spin axis, ``c = b_body . e_s / |b|``,
  equals ``s_gcrs . B_ref / |B_ref|`` for the inertial spin axis ``s``, which is found by
  least squares on the unit sphere over the window (global grid, then Gauss-Newton).  The
  attitude follows by TRIAD with the spin axis as the primary vector (Shuster & Oh 1981) and
  the field as the secondary.  Both signs of ``s`` are offered (a field nearly perpendicular to
  the spin axis leaves the sign ambiguous, thesis 7.4 orbit 7281).
* Gravity-gradient pointers: the minimum-inertia (boom) axis along +-zenith, field as the
  secondary vector (TRIAD), orbit-rate body rates.
* Anything else: the attitude that maps the measured field direction onto the reference field,
  with the unknown rotation about the field line sampled every 30 degrees, at rest.

A mission ``[prior]`` section (:class:`PriorOptions`) replaces all of this when it gives an
attitude.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import ConfigError, InputError
from .rotations import dcm_to_quat, quat_normalize, quat_rotate, quat_conj, rotvec_to_quat, quat_multiply

__all__ = ["PriorOptions", "Hypothesis", "SpinFit", "fit_spin", "hypotheses", "triad_dcm"]


@dataclass(frozen=True)
class PriorOptions:
    """``[prior]`` section: an a-priori state at the first telemetry sample (all optional)."""

    q_gcrs_from_body_xyzw: tuple[float, ...] = ()
    w_body_rad_s: tuple[float, ...] = ()
    att_sigma_deg: float = 5.0
    rate_sigma_rad_s: float = 1e-3

    def __post_init__(self) -> None:
        if len(self.q_gcrs_from_body_xyzw) not in (0, 4):
            raise ValueError("q_gcrs_from_body_xyzw must have 4 numbers (x, y, z, w)")
        if len(self.q_gcrs_from_body_xyzw) == 4 and abs(np.linalg.norm(self.q_gcrs_from_body_xyzw) - 1) > 1e-6:
            raise ValueError("q_gcrs_from_body_xyzw must be a unit quaternion")
        if len(self.w_body_rad_s) not in (0, 3):
            raise ValueError("w_body_rad_s must have 3 numbers (rad/s, body frame)")
        if self.att_sigma_deg <= 0 or self.rate_sigma_rad_s <= 0:
            raise ValueError("att_sigma_deg and rate_sigma_rad_s must be > 0")

    @property
    def has_attitude(self) -> bool:
        return len(self.q_gcrs_from_body_xyzw) == 4


@dataclass(frozen=True)
class Hypothesis:
    """A candidate initial state at ``t_ns[0]``: ``q_gcrs_from_body (4,)``, ``w_body_rad_s (3,)``
    and the 1-sigma the filter should start with."""

    q_gcrs_from_body: np.ndarray
    w_body_rad_s: np.ndarray
    att_sigma_rad: float
    rate_sigma_rad_s: float
    label: str


@dataclass(frozen=True)
class SpinFit:
    """Spin-rate and spin-axis fit: ``rate_rad_s`` (signed, about body axis ``axis``),
    ``s_gcrs (3,)`` (best inertial spin axis), ``s_alt_gcrs (3,)`` (best opposite-hemisphere
    solution), their rms residuals ``rms`` and ``rms_alt`` (of the direction cosine), and
    ``coherent`` (the field really rotates steadily in the spin plane)."""

    rate_rad_s: float
    axis: int
    s_gcrs: np.ndarray
    s_alt_gcrs: np.ndarray
    rms: float
    rms_alt: float
    coherent: bool
    message: str


def _unit(v):
    v = np.asarray(v, float)
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-300)


def triad_dcm(v1_body, v1_ref, v2_body, v2_ref) -> np.ndarray:
    """TRIAD (Shuster & Oh 1981): rotation ``R`` (body -> reference) with ``R v1_body = v1_ref``
    exactly and ``v2`` as close as possible.  Vectors ``(3,)`` or ``(N,3)``."""
    def frame(a, b):
        t1 = _unit(a)
        t2 = _unit(np.cross(t1, b))
        return np.stack([t1, t2, np.cross(t1, t2)], axis=-1)
    return frame(v1_ref, v2_ref) @ np.swapaxes(frame(v1_body, v2_body), -1, -2)


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = math.pi * (1 + 5**0.5) * i
    rr = np.sqrt(1 - z * z)
    return np.stack([rr * np.cos(phi), rr * np.sin(phi), z], axis=1)


def _refine_axis(s, A, c, iters=20):
    """Gauss-Newton on the unit sphere for min |A s - c|^2."""
    for _ in range(iters):
        e1 = _unit(np.cross(s, [1.0, 0, 0] if abs(s[0]) < 0.9 else [0, 1.0, 0]))
        e2 = np.cross(s, e1)
        res = A @ s - c
        Jm = np.stack([A @ e1, A @ e2], axis=1)
        step, *_ = np.linalg.lstsq(Jm, -res, rcond=None)
        s = _unit(s + step[0] * e1 + step[1] * e2)
        if np.linalg.norm(step) < 1e-12:
            break
    return s, float(np.sqrt(np.mean((A @ s - c) ** 2)))


def fit_spin(t_ns, b_body_nT, b_ref_gcrs_nT, usable, axis: int, window_s: float,
             rate_window_s: float = 120.0) -> SpinFit:
    """Spin rate from the body-field azimuth about body ``axis`` and the inertial spin axis from
    the direction cosines over the first ``window_s`` seconds (see module doc)."""
    t = (np.asarray(t_ns, np.int64) - int(t_ns[0])) * 1e-9
    sel = np.asarray(usable, bool) & (t <= t[0] + window_s)
    if sel.sum() < 20:
        raise InputError(f"initialisation needs >= 20 usable samples in the first {window_s:.0f} s, got "
                         f"{int(sel.sum())}; lengthen [estimator] init_window_s or give a [prior]")
    tt, bb, br = t[sel], np.asarray(b_body_nT, float)[sel], np.asarray(b_ref_gcrs_nT, float)[sel]
    j, k = (axis + 1) % 3, (axis + 2) % 3
    perp = np.hypot(bb[:, j], bb[:, k])
    psi = np.unwrap(np.arctan2(bb[:, k], bb[:, j]))
    dpsi = np.diff(psi)
    # aliasing guard: needs several samples per spin
    coherent = bool(np.median(perp / np.linalg.norm(bb, axis=1)) > 0.1 and np.median(np.abs(dpsi)) < 1.0)
    # rate from the first rate_window_s only: the spin rate may change later (inertia change)
    rw = tt - tt[0] <= rate_window_s
    if rw.sum() < 10:
        rw[:] = True
    slope, icpt = np.polyfit(tt[rw] - tt[0], psi[rw], 1)
    resid = psi[rw] - (icpt + slope * (tt[rw] - tt[0]))
    turns = abs(slope) * (tt[rw][-1] - tt[0]) / (2 * math.pi)
    coherent = coherent and turns >= 2.0 and float(np.std(resid)) < 0.5
    rate = -slope  # the body field turns against the body's spin
    c = bb[:, axis] / np.linalg.norm(bb, axis=1)
    A = _unit(br)
    # decimate the sphere search to <= 2000 samples (the direction cosines vary slowly)
    step = max(1, len(c) // 2000)
    Ad, cd = A[::step], c[::step]
    grid = _fibonacci_sphere(4000)
    cost = np.mean((Ad @ grid.T - cd[:, None]) ** 2, axis=0)
    s0 = grid[int(np.argmin(cost))]
    s_best, rms = _refine_axis(s0, A, c)
    opp = grid @ s_best < 0
    s1 = grid[opp][int(np.argmin(cost[opp]))]
    s_alt, rms_alt = _refine_axis(s1, A, c)
    if s_alt @ s_best > 0.9:  # converged back to the same minimum
        s_alt, rms_alt = -s_best, float(np.sqrt(np.mean((A @ -s_best - c) ** 2)))
    msg = (f"spin fit: rate {rate:+.5f} rad/s ({rate * 60 / (2 * math.pi):+.3f} rpm) about body axis {axis}, "
           f"{turns:.1f} turns in {tt[rw][-1] - tt[0]:.0f} s, coherent={coherent}; spin axis GCRS "
           f"{np.array2string(s_best, precision=4)} (rms {rms:.4f}), alternative rms {rms_alt:.4f}")
    return SpinFit(rate_rad_s=float(rate), axis=axis, s_gcrs=s_best, s_alt_gcrs=s_alt, rms=rms, rms_alt=rms_alt,
                   coherent=coherent, message=msg)


def _first_usable(usable):
    idx = np.flatnonzero(usable)
    if idx.size == 0:
        raise InputError("no usable magnetometer sample; check the telemetry quality flags")
    return int(idx[0])


def _propagate_back(q, w, dt_s):
    """Attitude ``dt_s`` seconds earlier under a constant body rate."""
    return quat_multiply(q, rotvec_to_quat(-np.asarray(w) * dt_s))


def hypotheses(t_ns, b_body_nT, b_ref_gcrs_nT, r_gcrs_km, usable, inertia_kgm2, kind: str,
               window_s: float = 600.0, prior: PriorOptions | None = None) -> tuple[list[Hypothesis], list[str]]:
    """Candidate initial states at ``t_ns[0]`` and log messages (see module doc).

    ``b_body_nT (N,3)`` calibrated field, body; ``b_ref_gcrs_nT, r_gcrs_km (N,3)`` GCRS;
    ``usable (N,)``; ``inertia_kgm2 (3,)``; ``kind`` the mission's spacecraft kind."""
    msgs: list[str] = []
    t = np.asarray(t_ns, np.int64)
    b = np.asarray(b_body_nT, float)
    br = np.asarray(b_ref_gcrs_nT, float)
    r = np.asarray(r_gcrs_km, float)
    use = np.asarray(usable, bool)
    inr = np.asarray(inertia_kgm2, float)
    k0 = _first_usable(use)
    dt0 = (t[k0] - t[0]) * 1e-9
    if prior is not None and prior.has_attitude:
        q = quat_normalize(np.array(prior.q_gcrs_from_body_xyzw, float))
        w = np.array(prior.w_body_rad_s, float) if len(prior.w_body_rad_s) == 3 else None
        if w is None:
            w = np.zeros(3)
            if kind == "spinner":
                sf = fit_spin(t, b, br, use, int(np.argmax(inr)), window_s)
                msgs.append(sf.message)
                w[sf.axis] = sf.rate_rad_s
        msgs.append("initial attitude from the mission [prior] section")
        return [Hypothesis(q, w, math.radians(prior.att_sigma_deg), prior.rate_sigma_rad_s, "prior")], msgs

    out: list[Hypothesis] = []
    if kind in ("spinner", "free"):
        axis = int(np.argmax(inr))
        sf = fit_spin(t, b, br, use, axis, window_s)
        msgs.append(sf.message)
        if sf.coherent:
            w = np.zeros(3)
            w[axis] = sf.rate_rad_s
            e = np.zeros(3)
            e[axis] = 1.0
            att_sig = max(math.radians(5.0), min(math.radians(30.0), 3.0 * sf.rms))
            for lab, s in (("spin axis", sf.s_gcrs), ("opposite spin axis", sf.s_alt_gcrs)):
                R = triad_dcm(e, s, b[k0], br[k0])
                q = _propagate_back(dcm_to_quat(R), w, dt0)
                out.append(Hypothesis(q, w, att_sig, 0.02 * abs(sf.rate_rad_s) + 1e-3, lab))
    if kind == "gravity_gradient" or (kind == "free" and not out):
        a = int(np.argmin(inr))
        e = np.zeros(3)
        e[a] = 1.0
        v = np.gradient(r, t * 1e-9, axis=0)
        worb = np.cross(r[k0], v[k0]) / np.dot(r[k0], r[k0])
        for lab, sign in (("boom up", 1.0), ("boom down", -1.0)):
            R = triad_dcm(e, sign * _unit(r[k0]), b[k0], br[k0])
            q = dcm_to_quat(R)
            w = R.T @ worb
            out.append(Hypothesis(_propagate_back(q, w, dt0), w, math.radians(20.0), 2e-3, lab))
    if kind == "free":
        # field-aligned bank: rotate about the measured field line every 30 degrees
        R0 = triad_dcm(b[k0], br[k0], np.array([1.0, 0, 0]) if abs(_unit(b[k0])[0]) < 0.9 else np.array([0, 1.0, 0]),
                       np.array([1.0, 0, 0]))
        for psi in np.radians(np.arange(0, 360, 30)):
            Rz = _rotation_about(_unit(br[k0]), psi)
            out.append(Hypothesis(dcm_to_quat(Rz @ R0), np.zeros(3), math.radians(25.0), 5e-3,
                                  f"field-aligned {np.degrees(psi):.0f} deg"))
    if not out:
        raise InputError(
            "cannot initialise the attitude: the body field does not rotate steadily (no spin found, "
            f"{sf.message}); set [spacecraft] kind, or give [prior] q_gcrs_from_body_xyzw")
    msgs.append(f"{len(out)} initial hypotheses: " + ", ".join(h.label for h in out))
    return out, msgs


def _rotation_about(u, ang):
    K = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    return np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K
