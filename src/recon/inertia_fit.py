"""Transverse principal moments of a spinner from its nutation: a likelihood fit along the one
direction the data determine.

A spinner's filter estimates the spin-axis moment (thesis 7.3.2) and takes the two transverse
moments from the mission file, whose values are known to a percent or two.  The transverse
moments set the nutation (torque-free Euler equations: the body rates perpendicular to the spin
axis turn at ``lambda = w_s sqrt((I_s - I_a)(I_s - I_b) / (I_a I_b))`` on an ellipse of axis ratio
``sqrt((I_s - I_b) I_b / ((I_s - I_a) I_a))``), and a model that nutates at the wrong rate pulls
the spin phase and the tilt off by a tenth of a degree within minutes: on the simulator's freja
passes (nutation 0.2 deg, mission moments 0.65-1.95 % off) the clean passes are 0.03-0.31 deg with
the mission's moments and 0.004-0.02 deg with the true ones (docs/validation.md, twenty-ninth
session).

The fit runs the forward filter (:func:`recon.mekf.run_forward`, detection off) on the samples an
estimate used, over the quiet stretches of at least ``min_segment_s``, each started from that
estimate's smoothed state, at a reduced rate; its objective is the robust innovation NLL
(``0.5 sum min(r^2/S, 25) + ln S``, as :func:`recon.mekf.whole_pass_scores`) plus the Gaussian
prior of the mission's moments (``[estimator] inertia_rel_sigma``).  A quadratic through a 3 x 3
grid of the two transverse moments gives the curvature: one direction is stiff (mostly the
difference of the two moments, which the nutation sets), the other nearly flat (a common change
that the spin-axis inertia state absorbs).  Only the stiff direction is fitted, by Newton steps
along it; the flat one stays at the mission's value.  The sigma reported is the formal one of the
stiff direction (white innovations: the fit's samples are treated as independent).

Pure functions on arrays; the pipeline (:func:`recon.pipeline.transverse_inertia_stage`) decides
where to use them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from . import mekf
from .detect import DetectorOptions

# the per-innovation cap of the robust NLL (as recon.mekf._robust_score): a sample the model misses
# by more than 5 sigma costs the same whatever the candidate
ROBUST_CAP = 25.0


@dataclass(frozen=True)
class TransverseInertiaFit:
    """Result of :func:`fit_transverse_inertia`.  ``inertia_kgm2 (3,)`` the fitted principal
    moments (kg m^2; the spin-axis moment is the mission's), ``prior_kgm2 (3,)`` the mission's,
    ``direction_kgm2 (3,)`` the fitted direction (unit vector in kg m^2, zero on the spin axis),
    ``shift_kgm2`` the change along it, ``sigma_kgm2`` its formal 1-sigma, ``nll_gain`` the
    objective's decrease from the mission's moments (NLL units), ``segments`` the ``(i0, i1)``
    sample ranges used, ``runs`` the filter runs made."""

    inertia_kgm2: np.ndarray
    prior_kgm2: np.ndarray
    direction_kgm2: np.ndarray
    shift_kgm2: float
    sigma_kgm2: float
    nll_gain: float
    segments: tuple
    runs: int

    @property
    def significance(self) -> float:
        """``|shift| / sigma`` (formal)."""
        return abs(self.shift_kgm2) / self.sigma_kgm2 if self.sigma_kgm2 > 0 else math.inf

    def to_dict(self) -> dict:
        return {"mission_inertia_kgm2": self.prior_kgm2.tolist(), "fitted_inertia_kgm2": self.inertia_kgm2.tolist(),
                "direction_kgm2": self.direction_kgm2.tolist(), "shift_kgm2": self.shift_kgm2,
                "sigma_kgm2": self.sigma_kgm2, "nll_gain": self.nll_gain, "runs": self.runs,
                "segments": [list(s) for s in self.segments]}


def quiet_segments(t_ns: np.ndarray, used: np.ndarray, start: int = 0, max_gap_s: float = 10.0,
                   min_len_s: float = 120.0) -> list[tuple[int, int]]:
    """``[(i0, i1), ...]``: sample ranges ``i0 <= k < i1`` (from ``start`` on) of used samples
    (``used (N,)`` bool) without a gap of more than ``max_gap_s`` between two of them, at least
    ``min_len_s`` long.  ``t_ns (N,)`` UTC ns, increasing."""
    t_s = (np.asarray(t_ns, np.int64) - int(t_ns[0])) * 1e-9
    iu = np.flatnonzero(np.asarray(used, bool))
    iu = iu[iu >= start]
    if iu.size < 2:
        return []
    breaks = np.flatnonzero(np.diff(t_s[iu]) > max_gap_s)
    out = []
    for lo, hi in zip(np.r_[0, breaks + 1], np.r_[breaks, iu.size - 1]):
        i0, i1 = int(iu[lo]), int(iu[hi])
        if t_s[i1] - t_s[i0] >= min_len_s:
            out.append((i0, i1 + 1))
    return out


def fit_transverse_inertia(t_ns, b_body_meas_nT, b_ref_gcrs_nT, r_gcrs_km, eclipse, used, inertia_kgm2, *,
                           q_start, w_start_body_rad_s, spin_inertia_start_kgm2, field_error_start_gcrs_nT,
                           noise_nT: float, options: mekf.EstimatorOptions = mekf.EstimatorOptions(),
                           detector: DetectorOptions = DetectorOptions(), mag_lat_deg=None,
                           sheet_axis_gcrs=None, dipole_Am2=None, transition_before_ns: int | None = None,
                           rate_hz: float = 2.0, max_samples: int = 20000, step_frac: float = 0.01,
                           burn_in_s: float = 30.0, max_gap_s: float = 10.0, min_segment_s: float = 120.0,
                           min_curvature: float = 2.0, newton_steps: int = 4) -> TransverseInertiaFit | None:
    """Fit a spinner's transverse principal moments to the nutation in the data (module docstring).

    Arrays as :func:`recon.mekf.run_forward`: ``t_ns (N,)``, ``b_body_meas_nT (N,3)`` calibrated
    body field, ``b_ref_gcrs_nT (N,3)``, ``r_gcrs_km (N,3)``, ``eclipse (N,)``, ``used (N,)`` the
    samples an estimate used at full weight; ``inertia_kgm2 (3,)`` the mission's moments (the spin
    axis is the largest).  The estimate's smoothed state at every sample: ``q_start (N,4)``
    q_gcrs_from_body, ``w_start_body_rad_s (N,3)``, ``spin_inertia_start_kgm2 (N,)``,
    ``field_error_start_gcrs_nT (N,3)``.  ``step_frac`` the grid step as a fraction of each
    transverse moment; ``min_curvature`` the least curvature (NLL per grid step^2) of the stiff
    direction to fit it.  Returns None when no segment is long enough or the data do not determine
    the direction."""
    t = np.asarray(t_ns, np.int64)
    inr0 = np.asarray(inertia_kgm2, float)
    s_ax = int(np.argmax(inr0))
    tr = [i for i in range(3) if i != s_ax]
    opts = mekf.resolve_options(options, "spinner")
    det = dataclasses.replace(detector, enabled=False)
    segs = quiet_segments(t, used, max_gap_s=max_gap_s, min_len_s=min_segment_s)
    if not segs:
        return None
    dt_s = float(np.median(np.diff(t))) * 1e-9 if t.size > 1 else 1.0
    n_all = sum(i1 - i0 for i0, i1 in segs)
    dec = max(1, int(round(1.0 / (dt_s * rate_hz))), int(math.ceil(n_all / max_samples)))
    t_s = (t - t[0]) * 1e-9
    trans_all, jq_all = mekf.inertia_walk_psd(t, None if eclipse is None else np.asarray(eclipse, bool), opts,
                                              transition_before_ns)
    trans_cum = np.cumsum(trans_all)
    sig_p = opts.inertia_rel_sigma * inr0[tr]
    used = np.asarray(used, bool)
    runs = [0]

    def pick(a, ix):
        return None if a is None else np.asarray(a)[ix]

    prepared = []
    for i0, i1 in segs:
        ix = np.arange(i0, i1, dec)
        trans = np.concatenate([[bool(trans_all[ix[0]])], trans_cum[ix[1:]] - trans_cum[ix[:-1]] > 0])
        par0 = np.zeros(mekf.PAR_REV.size)
        par0[0] = float(spin_inertia_start_kgm2[i0])
        par0[1:4] = np.asarray(field_error_start_gcrs_nT[i0], float)
        score = used[ix] & (t_s[ix] - t_s[i0] >= burn_in_s)
        walk0 = mekf.rate_prior_scale(t, i0, trans_all, opts, transition_before_ns)
        prepared.append((ix, trans, par0, score, walk0))

    def nll(d: np.ndarray) -> float:
        inr = inr0.copy()
        inr[tr] += d
        total = 0.0
        for ix, trans, par0, score, walk0 in prepared:
            lay = mekf.choose_layout("spinner", inr, opts)
            w0 = np.asarray(w_start_body_rad_s[ix[0]], float)
            P0 = mekf.initial_covariance(lay, inr, math.radians(0.5), 1e-4, opts, w0, walk0)
            fw = mekf.run_forward(t[ix], np.asarray(b_body_meas_nT)[ix], np.asarray(b_ref_gcrs_nT)[ix],
                                  np.asarray(r_gcrs_km)[ix], pick(eclipse, ix), used[ix], inr,
                                  q0=np.asarray(q_start[ix[0]], float), w0_body_rad_s=w0, P0=P0, par0=par0,
                                  layout=lay, kind="spinner", noise_nT=noise_nT, options=opts, detector=det,
                                  inertia_walk=(trans, jq_all[ix]), mag_lat_deg=pick(mag_lat_deg, ix),
                                  sheet_axis_gcrs=pick(sheet_axis_gcrs, ix), dipole_Am2=pick(dipole_Am2, ix))
            runs[0] += 1
            S, v = fw.s_pred_nT2, fw.innov_nT
            ok = score & np.all(np.isfinite(v), axis=1) & np.all(np.isfinite(S), axis=1) & np.all(S > 0, axis=1)
            if ok.sum() < 10:
                return math.inf
            total += 0.5 * float(np.sum(np.minimum(v[ok] ** 2 / S[ok], ROBUST_CAP) + np.log(S[ok])))
        return total + 0.5 * float(np.sum((d / sig_p) ** 2))

    step = step_frac * inr0[tr]
    grid = np.array([(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)], float)
    f = np.array([nll(g * step) for g in grid])
    if not np.all(np.isfinite(f)):
        return None
    x, y = grid[:, 0], grid[:, 1]
    A = np.column_stack([np.ones(9), x, y, x * x, x * y, y * y])
    co = np.linalg.lstsq(A, f, rcond=None)[0]
    H = np.array([[2 * co[3], co[4]], [co[4], 2 * co[5]]])
    ev, V = np.linalg.eigh(H)
    if not ev[1] >= min_curvature:
        return None
    u = V[:, 1]  # the stiff direction, in grid steps
    f0 = float(f[4])
    al, da, curv = 0.0, 1.0, float(ev[1])
    cache = {0.0: f0}

    def fa(a: float) -> float:
        if a not in cache:
            cache[a] = nll(a * u * step)
        return cache[a]

    for _ in range(newton_steps):
        fs = np.array([fa(al - da), fa(al), fa(al + da)])
        if not np.all(np.isfinite(fs)):
            break
        c2 = (fs[0] - 2 * fs[1] + fs[2]) / (2 * da * da)
        c1 = (fs[2] - fs[0]) / (2 * da)
        new = al - c1 / (2 * c2) if c2 > 0 else al + da * (1.0 if fs[2] < fs[0] else -1.0) * 2.0
        new = float(np.clip(new, al - 2 * da, al + 2 * da))
        if c2 > 0:
            curv = float(c2)
        if abs(new - al) <= da:
            da /= 2
        al = new
    f1 = fa(al)
    if not np.isfinite(f1) or f1 > f0:
        al, f1 = 0.0, f0
    d_kg = al * u * step
    norm = float(np.linalg.norm(u * step))
    direction = np.zeros(3)
    direction[tr] = u * step / norm
    inr = inr0.copy()
    inr[tr] += d_kg
    return TransverseInertiaFit(inertia_kgm2=inr, prior_kgm2=inr0, direction_kgm2=direction,
                                shift_kgm2=float(al * norm), sigma_kgm2=float(norm / math.sqrt(curv)),
                                nll_gain=float(f0 - f1), segments=tuple(segs), runs=runs[0])
