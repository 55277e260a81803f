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
prior of the mission's moments (``[estimator] inertia_rel_sigma``).  One direction of the two
transverse moments is stiff (mostly their difference, which the shape of the nutation sets), the
other nearly flat (a common change that the spin-axis inertia state absorbs).  The fit first finds
the minimum along the difference (a bracketing line search, :func:`_line_minimum`), then a
quadratic through a 3 x 3 grid there gives the curvature and the stiff direction, and the minimum
along that is found the same way; the flat direction is not fitted beyond the first search.  The
sigma reported is the formal one of the stiff direction (white innovations: the fit's samples
are treated as independent).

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
    ``start_kgm2 (3,)`` where the fit started (the mission's, or an earlier fit's: ``rounds``
    counts the fits made in turn), ``direction_kgm2 (3,)`` the fitted (stiff) direction (unit vector
    in kg m^2, zero on the spin axis), ``shift_kgm2`` the change's component along it from the
    start, ``sigma_kgm2`` its formal 1-sigma, ``nll_gain`` the objective's decrease from the
    start (NLL units), ``segments`` the ``(i0, i1)`` sample ranges used, ``runs`` the filter runs
    made."""

    inertia_kgm2: np.ndarray
    prior_kgm2: np.ndarray
    direction_kgm2: np.ndarray
    shift_kgm2: float
    sigma_kgm2: float
    nll_gain: float
    segments: tuple
    runs: int
    start_kgm2: np.ndarray | None = None
    rounds: int = 1

    def __post_init__(self) -> None:
        if self.start_kgm2 is None:  # a first fit starts from the mission's moments
            object.__setattr__(self, "start_kgm2", self.prior_kgm2)

    @property
    def significance(self) -> float:
        """``|shift| / sigma`` (formal)."""
        return abs(self.shift_kgm2) / self.sigma_kgm2 if self.sigma_kgm2 > 0 else math.inf

    def to_dict(self) -> dict:
        return {"mission_inertia_kgm2": self.prior_kgm2.tolist(), "fitted_inertia_kgm2": self.inertia_kgm2.tolist(),
                "start_inertia_kgm2": np.asarray(self.start_kgm2).tolist(), "rounds": self.rounds,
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


def _line_minimum(fa, max_steps: float, tol_steps: float, max_evals: int) -> float:
    """The minimum of ``fa(a)`` (a 1-D objective, ``a`` in grid steps, ``fa(0)`` the start):
    bracket it by steps doubling downhill from ``0`` (at most ``max_steps`` away), then shrink the
    bracket by parabolic interpolation (a bisection step where the parabola falls outside or
    does not shrink it) until it is narrower than ``tol_steps`` or ``max_evals`` new evaluations
    are spent.  Non-finite values count as uphill.  Returns the best ``a`` evaluated."""
    n = [0]

    def f(a: float) -> float:
        n[0] += 1
        v = fa(a)
        return v if np.isfinite(v) else math.inf

    f0, fm, fp = fa(0.0), f(-1.0), f(1.0)
    if not np.isfinite(f0):
        return 0.0
    if fm >= f0 and fp >= f0:
        lo, mid, hi = -1.0, 0.0, 1.0
    else:
        sgn = 1.0 if fp < fm else -1.0
        prev, cur, fcur, width = 0.0, sgn, min(fp, fm), 1.0
        while True:
            width *= 2.0
            nxt = cur + sgn * width
            if abs(nxt) > max_steps:
                nxt = sgn * max_steps
                if nxt == cur:  # at the edge of the search: the best there
                    return cur
            fn = f(nxt)
            if fn >= fcur:
                lo, mid, hi = sorted((prev, nxt))[0], cur, sorted((prev, nxt))[1]
                break
            prev, cur, fcur = cur, nxt, fn
            if abs(cur) >= max_steps or n[0] >= max_evals:
                return cur
    # parabolic refinement of the bracket lo < mid < hi with fa(mid) below both ends
    while hi - lo > tol_steps and n[0] < max_evals:
        fl, fmid, fh = fa(lo), fa(mid), fa(hi)
        den = (mid - lo) * (fmid - fh) - (mid - hi) * (fmid - fl)
        num = (mid - lo) ** 2 * (fmid - fh) - (mid - hi) ** 2 * (fmid - fl)
        x = mid - 0.5 * num / den if den != 0.0 else math.nan
        if not (lo < x < hi) or abs(x - mid) < 0.25 * tol_steps:
            # outside, or too close to the middle to shrink the bracket: bisect the larger side
            x = 0.5 * (mid + (hi if hi - mid > mid - lo else lo))
        fx = f(x)
        if fx < fmid:
            if x > mid:
                lo, mid = mid, x
            else:
                hi, mid = mid, x
        elif x > mid:
            hi = x
        else:
            lo = x
    return mid


def fit_transverse_inertia(t_ns, b_body_meas_nT, b_ref_gcrs_nT, r_gcrs_km, eclipse, used, inertia_kgm2, *,
                           q_start, w_start_body_rad_s, spin_inertia_start_kgm2, field_error_start_gcrs_nT,
                           noise_nT: float, options: mekf.EstimatorOptions = mekf.EstimatorOptions(),
                           detector: DetectorOptions = DetectorOptions(), mag_lat_deg=None,
                           sheet_axis_gcrs=None, dipole_Am2=None, transition_before_ns: int | None = None,
                           rate_hz: float = 2.0, max_samples: int = 20000, step_frac: float = 0.01,
                           burn_in_s: float = 30.0, start_att_sigma_deg: float = 0.5,
                           start_rate_sigma_rad_s: float = 1e-4, max_gap_s: float = 10.0, min_segment_s: float = 120.0,
                           prior_kgm2=None, rounds: int = 1, min_curvature: float = 2.0, max_steps: float = 30.0,
                           tol_steps: float = 0.2, max_evals: int = 16) -> TransverseInertiaFit | None:
    """Fit a spinner's transverse principal moments to the nutation in the data (module docstring).

    Arrays as :func:`recon.mekf.run_forward`: ``t_ns (N,)``, ``b_body_meas_nT (N,3)`` calibrated
    body field, ``b_ref_gcrs_nT (N,3)``, ``r_gcrs_km (N,3)``, ``eclipse (N,)``, ``used (N,)`` the
    samples an estimate used at full weight; ``inertia_kgm2 (3,)`` the moments to start from (the
    spin axis is the prior's largest; a minimum at or beyond its moment is no fit: None),
    ``prior_kgm2 (3,)`` the mission's, the prior's centre (None: the start); ``rounds`` is recorded
    (the how-many-th fit of the pass this is).  The estimate's smoothed state at every sample:
    ``q_start (N,4)`` q_gcrs_from_body, ``w_start_body_rad_s (N,3)``, ``spin_inertia_start_kgm2 (N,)``,
    ``field_error_start_gcrs_nT (N,3)``; each stretch's filter starts with ``start_att_sigma_deg``
    and ``start_rate_sigma_rad_s`` (1-sigma per axis).

    ``step_frac`` is the grid step as a fraction of each transverse moment.  The minimum along the
    difference of the two moments is found first; the 3 x 3 grid is centred there, and
    ``min_curvature`` is the least curvature (NLL per grid step^2) of its stiff direction to fit it.
    Each line search (:func:`_line_minimum`) brackets its minimum by doubling steps up to
    ``max_steps`` grid steps from where it starts (30 % by default) and refines it by parabolic
    interpolation to ``tol_steps``, in at most ``max_evals`` objective evaluations; the sigma comes
    from the second derivative at the minimum.  Returns None when no segment is long enough or the
    data do not determine the direction."""
    t = np.asarray(t_ns, np.int64)
    inr0 = np.asarray(inertia_kgm2, float)
    # the spin axis is the prior's (the mission's) largest moment: a fit from a lost estimate can
    # carry a transverse moment up to the spin axis', and a later round must not swap the axes
    # (freja 1800 s seed 9, transverse moments 15 % off: 96.1 / 157.4 / 157.6 kg m^2, then a
    # third fit moved the spin-axis moment 157.6 -> 141.2)
    s_ax = int(np.argmax(inr0 if prior_kgm2 is None else np.asarray(prior_kgm2, float)))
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
    prior = inr0 if prior_kgm2 is None else np.asarray(prior_kgm2, float)
    sig_p = opts.inertia_rel_sigma * prior[tr]
    d_prior = inr0[tr] - prior[tr]  # the start's offset from the prior's centre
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
            P0 = mekf.initial_covariance(lay, inr, math.radians(start_att_sigma_deg), start_rate_sigma_rad_s, opts,
                                         w0, walk0)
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
        return total + 0.5 * float(np.sum(((d + d_prior) / sig_p) ** 2))

    step = step_frac * inr0[tr]
    cache: dict = {}

    def f_at(pt) -> float:  # the objective at a point in grid steps from the start
        key = tuple(np.round(np.asarray(pt, float), 9))
        if key not in cache:
            cache[key] = nll(np.asarray(key) * step)
        return cache[key]

    def along(c, u):  # the objective along u (grid steps) through c
        return lambda a: f_at(c + a * u)

    grid = np.array([(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)], float)
    x, y = grid[:, 0], grid[:, 1]
    A = np.column_stack([np.ones(9), x, y, x * x, x * y, y * y])
    # first the minimum along the difference of the two moments (what the shape of the nutation
    # sets; near the minimum the stiff direction is within ~10 deg of it): far from the minimum the
    # robust NLL saturates and a grid there is not convex or points elsewhere (freja seed 3 with the
    # transverse moments 10 % under and over: eigenvalues -28 and 0.4 NLL per step^2; seed 7, 8 %:
    # a 34 kg m^2 step off the valley); then the grid there
    u0 = np.array([-1.0, 1.0]) / math.sqrt(2.0)
    centre = _line_minimum(along(np.zeros(2), u0), max_steps, tol_steps, max_evals) * u0
    f = np.array([f_at(centre + g) for g in grid])
    if not np.all(np.isfinite(f)):
        return None
    co = np.linalg.lstsq(A, f, rcond=None)[0]
    ev, V = np.linalg.eigh(np.array([[2 * co[3], co[4]], [co[4], 2 * co[5]]]))
    if not ev[1] >= min_curvature:
        return None
    u = V[:, 1]  # the stiff direction at the centre, in grid steps
    f0 = f_at(np.zeros(2))
    al = _line_minimum(along(centre, u), max_steps, tol_steps, max_evals)
    best = centre + al * u
    f1 = f_at(best)
    if not np.isfinite(f1) or f1 > f0:
        best, al, f1 = np.zeros(2), 0.0, f0
    # the second derivative along u at the minimum (NLL per grid step^2; sigma = 1 / sqrt of it),
    # from the neighbours one grid step away
    fs = np.array([f_at(best - u), f1, f_at(best + u)])
    c2 = fs[0] - 2.0 * fs[1] + fs[2]
    curv = float(c2) if np.all(np.isfinite(fs)) and c2 > 0 else float(ev[1])
    norm = float(np.linalg.norm(u * step))
    direction = np.zeros(3)
    direction[tr] = u * step / norm
    inr = inr0.copy()
    inr[tr] += best * step
    if not (np.all(inr[tr] < inr[s_ax]) and np.all(inr[tr] > 0.0)):
        return None  # a spinner spins about its largest moment: a fit that reaches it is not one
    # the shift reported is the whole change's component along the stiff direction (the first
    # search, along the difference, is mostly along it too)
    shift = float(np.dot(best * step, u * step) / norm)
    return TransverseInertiaFit(inertia_kgm2=inr, prior_kgm2=prior, direction_kgm2=direction,
                                shift_kgm2=shift, sigma_kgm2=float(norm / math.sqrt(curv)),
                                nll_gain=float(f0 - f1), segments=tuple(segs), runs=runs[0], start_kgm2=inr0,
                                rounds=int(rounds))
