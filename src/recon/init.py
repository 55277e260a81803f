"""Attitude initialisation without a prior attitude (issue 5 item 5).

The filter needs a starting attitude within its linear range (tens of degrees).  This module
proposes *hypotheses*; :func:`recon.mekf.estimate` runs each through the forward filter over
the first minutes and keeps the one with the highest innovation likelihood (a bank of
hypotheses, Magill 1965 / Bar-Shalom et al. 2001 sec. 11.6).

* Spinners (``kind = "spinner"``, or any body whose field rotates steadily): the body field
  turns in the spin plane at minus the spin rate, so the spin-plane field ``b_j + i b_k`` is a
  complex sinusoid whose signed frequency is the rate: periodogram peak below the Nyquist
  frequency, sub-bin refinement at the real time stamps, robust least-squares sinusoid fit
  (works down to ~3 samples per spin, with gaps and disturbed samples; the window widens when
  the first one is disturbed; coherence is judged on the fitted model).  The largest-inertia
  axis is used unless the field does not rotate about it.  The component along the spin
  axis, ``c = b_body . e_s / |b|``, equals ``s_gcrs . B_ref / |B_ref|`` for the inertial spin
  axis ``s``, which is found by least squares on the unit sphere over the window (a 100,000-point
  global grid on the quadratic form of the cost, Gauss-Newton with step halving from every
  separate low basin, then robust refits without samples beyond 8 MAD).  The attitude follows
  by TRIAD with the spin axis as the primary vector (Shuster & Oh 1981) and the field as the
  secondary.  More hypotheses are offered: the other direction-cosine minimum in the opposite
  hemisphere (the mirror of ``s`` about the plane the field directions sweep) when it fits about
  as well, else ``-s`` (a field nearly perpendicular to the spin axis leaves the sign ambiguous,
  thesis 7.4 orbit 7281), and every other local minimum fitting within 3x the best rms (the
  field of a short pass sweeps a narrow arc, so the cost has a long valley with several minima).
  A nutating spinner's axis cones about its angular momentum, which leaves a sinusoid at the
  coning rate ``H / I_perp`` in the axis fit's residual; where it is clear (half-cone above
  0.3 deg, :func:`fit_nutation`), each candidate axis also gets a start on the cone with the
  transverse rate of torque-free motion (:func:`nutating_state`).  No rotation at all raises
  ``ConvergenceError``.
* Gravity-gradient pointers: the minimum-inertia (boom) axis along +-zenith, field as the
  secondary vector (TRIAD), orbit-rate body rates.
* Anything else: the attitude that maps the measured field direction onto the reference field,
  with the unknown rotation about the field line sampled every 30 degrees, at rest.

A mission ``[prior]`` section (:class:`PriorOptions`) replaces all of this when it gives an
attitude.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .errors import ConvergenceError, InputError
from .rotations import dcm_to_quat, quat_conj, quat_multiply, quat_normalize, quat_to_rotvec, rotvec_to_quat

__all__ = ["PriorOptions", "Hypothesis", "SpinFit", "NutationFit", "fit_spin", "fit_nutation", "hypotheses",
           "nutating_state", "triad_dcm"]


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
    att_cov_extra_rad2: np.ndarray | None = None  # (3,3) body-frame attitude covariance added to the
    # isotropic att_sigma_rad^2 (e.g. a spin-axis fit's uncertainty along its weak direction)
    log_prior: float = 0.0  # prior log-probability relative to the bank's others (0: all equal)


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
    minima: tuple = ()  # ((s_gcrs (3,), rms), ...) local minima of the axis fit, best first
    field_moment: np.ndarray | None = None  # (3,3) A^T A / N of the unit reference directions the axis fit used
    n_independent: float = 1.0  # independent direction-cosine errors in the fit window (see axis_covariance)

    def axis_covariance(self, s_gcrs: np.ndarray | None = None) -> np.ndarray | None:
        """(3,3) covariance of the fitted spin axis (GCRS, rank 2: in the plane perpendicular to
        it), at ``s_gcrs`` (default the best axis): ``rms^2 / N_ind U (U^T M U)^-1 U^T`` with ``U``
        a basis of that plane and ``M`` :attr:`field_moment`: the Gauss-Newton covariance of
        ``c = A s`` with the residual rms as the error, counted as :attr:`n_independent`
        independent errors (the reference-field error that dominates it is correlated over
        minutes).  Along the weak direction of a narrow field sweep this is degrees."""
        if self.field_moment is None:
            return None
        s = _unit(self.s_gcrs if s_gcrs is None else s_gcrs)
        u1 = np.cross(s, [1.0, 0.0, 0.0] if abs(s[0]) < 0.9 else [0.0, 1.0, 0.0])
        u1 = _unit(u1)
        U = np.stack([u1, np.cross(s, u1)], axis=1)
        H = U.T @ self.field_moment @ U
        if not np.all(np.isfinite(H)) or np.linalg.det(H) <= 0:
            return None
        return (self.rms ** 2 / max(self.n_independent, 1.0)) * (U @ np.linalg.inv(H) @ U.T)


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


@functools.lru_cache(maxsize=2)
def _fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) near-uniform unit vectors (Fibonacci lattice); cached and read-only (the axis
    search uses the same 100,000-point grid on every call)."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = math.pi * (1 + 5**0.5) * i
    rr = np.sqrt(1 - z * z)
    grid = np.stack([rr * np.cos(phi), rr * np.sin(phi), z], axis=1)
    grid.flags.writeable = False
    return grid


def _refine_axis(s, A, c, iters=200):
    """Gauss-Newton on the unit sphere for min |A s - c|^2, with step halving: a step is taken
    only if it lowers the cost, so the result is never worse than the start (plain Gauss-Newton
    oscillates when the field sweeps close to the axis)."""
    cost = float(np.mean((A @ s - c) ** 2))
    for _ in range(iters):
        e1 = _unit(np.cross(s, [1.0, 0, 0] if abs(s[0]) < 0.9 else [0, 1.0, 0]))
        e2 = np.cross(s, e1)
        res = A @ s - c
        Jm = np.stack([A @ e1, A @ e2], axis=1)
        step, *_ = np.linalg.lstsq(Jm, -res, rcond=None)
        lam = 1.0
        for _ in range(12):
            s_new = _unit(s + lam * (step[0] * e1 + step[1] * e2))
            c_new = float(np.mean((A @ s_new - c) ** 2))
            if c_new < cost:
                break
            lam *= 0.5
        else:
            break  # no descent along the Gauss-Newton direction: at a minimum
        moved = lam * float(np.hypot(step[0], step[1]))
        s, cost = s_new, c_new
        if moved < 1e-12:
            break
    return s, float(np.sqrt(cost))


# largest rms of the direction-cosine fit (a fixed inertial spin axis) for a coherent spin:
# 0.1 ~ 6 deg; Freja passes give 0.002-0.01, a 1-3 deg/s tumble 0.44
SPIN_AXIS_RMS_MAX = 0.1
# direction-cosine residuals beyond this many median absolute residuals are disturbances (a
# Gaussian's 8 MAD is ~12 sigma: clean passes keep every sample)
AXIS_OUTLIER_MAD = 8.0


def _grid_spectrum(t_s, u, f_max_hz):
    """Coarse periodogram of the complex series ``u (N,)`` at times ``t_s (N,)`` [s]: the
    samples are placed on the median-step grid (gaps stay empty) and zero-padded 8x, so one FFT
    gives ``|sum u_n exp(-2 pi i f t_n)|^2`` on a grid finer than ``1/T``.  Returns signed
    frequencies [Hz] (``|f| <= f_max_hz``) and powers."""
    dt = float(np.median(np.diff(t_s)))
    m = np.rint((t_s - t_s[0]) / dt).astype(np.int64)
    nfft = 1 << int(math.ceil(math.log2(8 * (int(m[-1]) + 1))))
    x = np.zeros(nfft, complex)
    np.add.at(x, m, u)
    f = np.fft.fftfreq(nfft, dt)
    p = np.abs(np.fft.fft(x)) ** 2
    keep = np.abs(f) <= f_max_hz
    return f[keep], p[keep]


def _power(t_s, u, f_hz):
    """Exact periodogram ``|sum u_n exp(-2 pi i f t_n)|^2 / N`` at the real time stamps."""
    return float(np.abs(np.exp(-2j * math.pi * f_hz * t_s) @ u) ** 2) / u.size


def _explained(t_s, u, f_hz):
    """Variance of ``u`` explained by the least-squares fit ``a exp(2 pi i f t) + c``: the
    periodogram with the constant fitted jointly (a plain mean removal biases the peak when the
    window holds a non-integer number of turns)."""
    e = np.exp(2j * math.pi * f_hz * t_s)
    e = e - e.mean()
    return float(np.abs(np.vdot(e, u - u.mean())) ** 2) / max(float(np.vdot(e, e).real), 1e-300)


def _refine_peak(t_s, u, f0_hz, half_width_hz, iters=40):
    """Golden-section search of the maximum of :func:`_explained` in ``f0 +- half_width`` (sub-bin)."""
    g = (math.sqrt(5) - 1) / 2
    a, b = f0_hz - half_width_hz, f0_hz + half_width_hz
    c, d = b - g * (b - a), a + g * (b - a)
    pc, pd = _explained(t_s, u, c), _explained(t_s, u, d)
    for _ in range(iters):
        if pc > pd:
            b, d, pd = d, c, pc
            c = b - g * (b - a)
            pc = _explained(t_s, u, c)
        else:
            a, c, pc = c, d, pd
            d = a + g * (b - a)
            pd = _explained(t_s, u, d)
    return 0.5 * (a + b)


def _sinusoid_fit(t_s, u, f_hz, x=None):
    """Least squares ``u(t) = (a0 + a1 x) exp(2 pi i f t) + c0 + c1 x`` (complex coefficients,
    ``x`` the centred time scaled to +-1: the slow drift of the field over the window is absorbed
    so that the residual is sensor noise plus disturbances).  Returns the mean rotating amplitude
    ``|a0|`` [nT], the residual ``(N,)`` and the fraction of the variance the model explains."""
    if x is None:
        x = (t_s - 0.5 * (t_s[0] + t_s[-1])) / max(0.5 * (t_s[-1] - t_s[0]), 1e-9)
    e = np.exp(2j * math.pi * f_hz * t_s)
    X = np.stack([e, x * e, np.ones_like(e), x + 0j], axis=1)
    coef, *_ = np.linalg.lstsq(X, u, rcond=None)
    res = u - X @ coef
    tss = float(np.sum(np.abs(u - u.mean()) ** 2))
    r2 = 1.0 - float(np.sum(np.abs(res) ** 2)) / max(tss, 1e-300)
    return abs(coef[0]), coef, res, r2


@dataclass(frozen=True)
class _RateFit:
    rate_rad_s: float
    r2: float
    mirror: float
    inlier_frac: float
    turns: float
    span_s: float
    coherent: bool


def _fit_rate(t_s, u, b_norm_nT, min_turns=2.0):
    """Spin rate from the spin-plane field ``u = b_j + i b_k`` (complex, nT) at times ``t_s``.

    The body field turns at ``-w`` in the spin plane (it is fixed inertially while the body
    spins), so ``u`` is a complex sinusoid whose *signed* frequency gives rate and sign.  Coarse
    peak from the gridded FFT over ``|f| <`` Nyquist of the median step, sub-bin refinement of
    the sinusoid-plus-constant fit at the real time stamps (:func:`_explained`), then a
    least-squares sinusoid fit with slow drift (:func:`_sinusoid_fit`) and robust passes
    (samples beyond 5 median absolute residuals are dropped: spikes, field-aligned currents).  Coherence is judged on the fitted model: variance explained, a mirror peak
    ``-f`` much weaker than ``f`` (a planar, not a one-dimensional, oscillation), a spin-plane
    component that is not negligible, and at least ``min_turns`` turns in the window."""
    n = u.size
    span = float(t_s[-1] - t_s[0])
    dt = float(np.median(np.diff(t_s)))
    f_nyq = 0.5 / dt
    uc = u - u.mean()
    f, p = _grid_spectrum(t_s, uc, f_nyq)
    # a rotation slower than min_turns per window cannot be told from the orbital field drift
    p = np.where(np.abs(f) * span < min_turns, 0.0, p)
    if not np.any(p > 0):
        return _RateFit(0.0, 0.0, 1.0, 0.0, 0.0, span, False)
    f0 = float(f[int(np.argmax(p))])
    inl = np.ones(n, bool)
    fr = f0
    x = (t_s - 0.5 * (t_s[0] + t_s[-1])) / max(0.5 * span, 1e-9)
    for _ in range(6):
        fr = _refine_peak(t_s[inl], u[inl], fr, 0.5 / max(span, dt))
        amp, coef, _, r2 = _sinusoid_fit(t_s[inl], u[inl], fr, x[inl])
        e = np.exp(2j * math.pi * fr * t_s)
        full = u - ((coef[0] + coef[1] * x) * e + coef[2] + coef[3] * x)
        mad = float(np.median(np.abs(full[inl])))
        new = np.abs(full) <= max(5.0 * mad, 1e-9 * float(np.median(b_norm_nT)))
        if new.sum() < max(10, n // 3) or np.array_equal(new, inl):
            break
        inl = new
    pm = _power(t_s[inl], uc[inl], -fr)
    pp = _power(t_s[inl], uc[inl], fr)
    mirror = pm / max(pp, 1e-300)
    turns = abs(fr) * span
    perp = amp / float(np.median(b_norm_nT))
    coherent = bool(r2 > 0.7 and mirror < 0.3 and perp > 0.05 and turns >= min_turns
                    and inl.mean() >= 0.5 and abs(fr) < 0.95 * f_nyq)
    return _RateFit(-2 * math.pi * fr, r2, mirror, float(inl.mean()), turns, span, coherent)


# correlation time of the direction-cosine errors of the axis fit: the reference-field error
# (ring current, crust, orbit error; the estimator's field_error_tau_s) that dominates them.  A
# first-order Gauss-Markov error averages down as the mean over T >> tau: N_ind = 1 + T / (2 tau)
AXIS_ERROR_CORR_S = 300.0

# grid for the global spin-axis search: 100,000 directions (~0.65 deg apart).  The cost is the
# quadratic form s^T M s - 2 b.s + <c^2>, so the grid costs O(grid), not O(grid x samples).
AXIS_GRID = 100_000
# local minima of the direction-cosine cost kept as spin-axis candidates: the field directions of
# a short pass sweep a narrow arc, so the cost has a long valley with several minima that fit
# within a few 1e-3 (freja 600 s seed 6: the true axis 21 deg from the Gauss-Newton minimum of a
# coarse grid, rms 0.0018 vs 0.0028); the filter's innovation likelihood tells them apart
AXIS_MINIMA_MAX = 6
AXIS_MINIMA_SEP_DEG = 4.0
AXIS_MINIMA_RMS_RATIO = 3.0


def _axis_cost_grid(A, c, grid):
    M = A.T @ A / len(c)
    bv = A.T @ c / len(c)
    return np.einsum("ij,jk,ik->i", grid, M, grid) - 2.0 * grid @ bv + float(np.mean(c * c))


def _axis_minima(A, c, grid=None, cost=None):
    """Local minima of ``|A s - c|^2`` on the unit sphere, best first: ``[(s, rms), ...]``.

    Grid seeds (the lowest grid directions at least :data:`AXIS_MINIMA_SEP_DEG` apart, cost
    within :data:`AXIS_MINIMA_RMS_RATIO`^2 of the best), each refined by Gauss-Newton and
    de-duplicated (refined solutions within 1 deg are one minimum).  ``cost``: the grid's
    :func:`_axis_cost_grid` when the caller has it."""
    grid = _fibonacci_sphere(AXIS_GRID) if grid is None else grid
    cost = np.maximum(_axis_cost_grid(A, c, grid) if cost is None else cost, 0.0)
    order = np.argsort(cost)
    # on near-exact data the grid cost next to a minimum is set by the grid spacing h, not by the
    # fit: allow lambda_max(A^T A / N) h^2 on top, then judge the minima by their refined rms
    h = math.sqrt(4.0 * math.pi / grid.shape[0])
    lam_max = float(np.linalg.eigvalsh(A.T @ A / len(c))[-1])
    lim = cost[order[0]] * AXIS_MINIMA_RMS_RATIO**2 + lam_max * h * h + 1e-12
    cs = math.cos(math.radians(AXIS_MINIMA_SEP_DEG))
    seeds: list[np.ndarray] = []
    for i in order[:5000]:
        if cost[i] > lim or len(seeds) >= 4 * AXIS_MINIMA_MAX:
            break
        g = grid[i]
        if all(float(g @ x) < cs for x in seeds):
            seeds.append(g)
    out: list[tuple[np.ndarray, float]] = []
    for g in seeds:
        s, rms = _refine_axis(g, A, c)
        if all(float(s @ x) < math.cos(math.radians(1.0)) for x, _ in out):
            out.append((s, rms))
    out.sort(key=lambda x: x[1])
    best = out[0][1]
    out = [m for m in out if m[1] <= AXIS_MINIMA_RMS_RATIO * best + 1e-9]
    return out[:AXIS_MINIMA_MAX]


def _axis_search(A, c):
    """Inertial spin axis ``s`` minimising ``|A s - c|^2`` on the unit sphere (``A (N,3)`` unit
    reference field, ``c (N,)`` body direction cosines): global grid, Gauss-Newton, and the best
    solution in the opposite hemisphere.  Returns ``s, rms, s_alt, rms_alt, minima`` with
    ``minima`` the list of :func:`_axis_minima`."""
    grid = _fibonacci_sphere(AXIS_GRID)
    cost = _axis_cost_grid(A, c, grid)
    minima = _axis_minima(A, c, grid, cost)
    s_best, rms = minima[0]
    opp = grid @ s_best < 0
    s1 = grid[opp][int(np.argmin(cost[opp]))]
    s_alt, rms_alt = _refine_axis(s1, A, c)
    if s_alt @ s_best > 0.9:  # converged back to the same minimum
        s_alt, rms_alt = -s_best, float(np.sqrt(np.mean((A @ -s_best - c) ** 2)))
    return s_best, rms, s_alt, rms_alt, minima


def fit_spin(t_ns, b_body_nT, b_ref_gcrs_nT, usable, axis: int, window_s: float,
             rate_window_s: float = 120.0) -> SpinFit:
    """Spin rate about body ``axis`` from the spin-plane body field and the inertial spin axis
    from the direction cosines over the first ``window_s`` seconds (see module doc).

    ``t_ns (N,)`` UTC ns; ``b_body_nT (N,3)`` calibrated field, body; ``b_ref_gcrs_nT (N,3)``
    reference field, GCRS; ``usable (N,)``.  The rate is fitted (:func:`_fit_rate`) over the
    first ``rate_window_s`` (the spin rate may change later, e.g. an inertia change); when that
    window is too short or disturbed the window is doubled up to ``window_s``.  Works at any
    sample rate down to ~3 samples per spin and with gaps (actual time stamps are used)."""
    t = (np.asarray(t_ns, np.int64) - int(t_ns[0])) * 1e-9
    bb_all = np.asarray(b_body_nT, float)
    fin = np.all(np.isfinite(bb_all), axis=1) & np.all(np.isfinite(np.asarray(b_ref_gcrs_nT, float)), axis=1)
    sel = np.asarray(usable, bool) & fin & (t <= t[0] + window_s)
    if sel.sum() < 20:
        raise InputError(f"initialisation needs >= 20 usable samples in the first {window_s:.0f} s, got "
                         f"{int(sel.sum())}; lengthen [estimator] init_window_s or give a [prior]")
    tt, bb, br = t[sel], bb_all[sel], np.asarray(b_ref_gcrs_nT, float)[sel]
    j, k = (axis + 1) % 3, (axis + 2) % 3
    bn = np.linalg.norm(bb, axis=1)
    u = bb[:, j] + 1j * bb[:, k]
    rw_s = min(rate_window_s, window_s)
    tries = []
    while True:
        rw = tt - tt[0] <= rw_s
        if rw.sum() >= 10:
            tries.append(_fit_rate(tt[rw], u[rw], bn[rw]))
            if tries[-1].coherent and tries[-1].inlier_frac >= 0.8:
                break
        if rw_s >= window_s or rw.all():
            break
        rw_s = min(2 * rw_s, window_s)  # short window disturbed or too few turns: widen it
    if not tries:
        tries.append(_fit_rate(tt, u, bn))
    good = [x for x in tries if x.coherent]
    if good and good[-1].inlier_frac >= 0.8:
        rf = good[-1]  # the shortest clean window (the loop stopped there)
    elif good:
        rf = max(good, key=lambda x: x.r2 * x.inlier_frac)
    else:  # no spin: report the best-explained attempt
        rf = max(tries, key=lambda x: x.r2)
    rate, coherent, turns = rf.rate_rad_s, rf.coherent, rf.turns
    c = bb[:, axis] / bn
    A = _unit(br)
    s_best, rms, s_alt, rms_alt, minima = _axis_search(A, c)
    # robust passes: disturbed samples (field-aligned currents, spikes) bias the direction
    # cosines; drop those beyond AXIS_OUTLIER_MAD of the fit (floor 1e-3, ~0.06 deg) and refit
    ok = np.ones(c.size, bool)
    for _ in range(4):
        r = np.abs(A @ s_best - c)
        new = r <= max(AXIS_OUTLIER_MAD * float(np.median(r[ok])), 1e-3)
        if new.sum() < max(20, c.size // 3) or np.array_equal(new, ok):
            break
        ok = new
        s_best, rms, s_alt, rms_alt, minima = _axis_search(A[ok], c[ok])
    if rms_alt < rms:  # after refinement the other minimum fits better: it is the solution
        s_best, rms, s_alt, rms_alt = s_alt, rms_alt, s_best, rms
        minima = [(s_best, rms)] + [m for m in minima if float(m[0] @ s_best) < 0.9998]
    # a spin keeps the axis fixed inertially: a tumble's spin-plane field may look periodic for
    # a few turns, but no fixed axis then explains the direction cosines
    coherent = coherent and rms < SPIN_AXIS_RMS_MAX
    msg = (f"spin fit: rate {rate:+.5f} rad/s ({rate * 60 / (2 * math.pi):+.3f} rpm) about body axis {axis}, "
           f"{turns:.1f} turns in {rf.span_s:.0f} s, sinusoid explains {100 * rf.r2:.1f}% of the spin-plane "
           f"variance (mirror/peak {rf.mirror:.3f}, {100 * rf.inlier_frac:.0f}% inliers), coherent={coherent}; "
           f"spin axis GCRS {np.array2string(s_best, precision=4)} (rms {rms:.4f}), alternative rms {rms_alt:.4f}")
    if len(minima) > 1:
        msg += "; other minima " + ", ".join(
            f"{math.degrees(math.acos(min(1.0, float(m @ s_best)))):.1f} deg away (rms {r:.4f})" for m, r in minima[1:])
    span = float(tt[ok][-1] - tt[ok][0]) if ok.any() else 0.0
    return SpinFit(rate_rad_s=float(rate), axis=axis, s_gcrs=s_best, s_alt_gcrs=s_alt, rms=rms, rms_alt=rms_alt,
                   coherent=coherent, message=msg, minima=tuple((np.asarray(m), float(r)) for m, r in minima),
                   field_moment=A[ok].T @ A[ok] / max(int(ok.sum()), 1),
                   n_independent=1.0 + span / (2.0 * AXIS_ERROR_CORR_S))


def _fit_spin_any_axis(t_ns, b_body_nT, b_ref_gcrs_nT, usable, inertia_kgm2, window_s) -> SpinFit:
    """Spin fit about the largest-inertia axis (the stable spin axis, and the choice whenever
    the signal is ambiguous); only when the field does not rotate about it are the other
    principal axes tried, in order of decreasing inertia, and the first coherent one kept."""
    order = np.argsort(-np.asarray(inertia_kgm2, float), kind="stable")
    first = fit_spin(t_ns, b_body_nT, b_ref_gcrs_nT, usable, int(order[0]), window_s)
    if first.coherent:
        return first
    for ax in order[1:]:
        sf = fit_spin(t_ns, b_body_nT, b_ref_gcrs_nT, usable, int(ax), window_s)
        if sf.coherent:
            return sf
    return first


# a second spin-axis minimum whose direction-cosine rms is within this factor of the best one
# is kept as a hypothesis (freja passes: wrong mirror minima fit 2.1-3.7x worse, see tests)
ALT_RMS_RATIO = 1.5
# Initial attitude 1-sigma of a spin-fit hypothesis: 5x the direction-cosine rms of the axis fit,
# at least this.  Measured on 20 freja 600 s passes (2026-12-14): the fit's axis is within
# 0.05-0.4 deg of the truth and its TRIAD phase within 0.02-1.8 deg; a 5 deg start let the
# filter walk 3-6 deg about the field line (the direction one epoch cannot see) before the
# field's turn pinned it, and the smoother kept a 0.2-0.9 deg bias at 3-6 sigma.
SPIN_ATT_SIGMA_FLOOR_DEG = 0.5
SPIN_ATT_SIGMA_RMS_FACTOR = 5.0
# a "(wide start)" twin is offered when the spin-axis fit's covariance, through TRIAD, has a sigma
# above this multiple of the isotropic one (a wide start alone walks off on good geometries)
WIDE_START_RATIO = 2.0


# a nutation is modelled in the initial state when the fitted half-cone exceeds this and the coning
# sinusoid explains at least NUTATION_MIN_R2 of the axis fit's residual (nominal freja: 0.2 deg,
# R^2 0.85; the pure-spin start then does as well, so the variant is not offered)
NUTATION_MIN_DEG = 0.3
NUTATION_MIN_R2 = 0.5
NUTATION_WINDOW_S = 200.0


@dataclass(frozen=True)
class NutationFit:
    """Torque-free coning of the spin axis seen in the direction cosines (see :func:`fit_nutation`):
    half-cone ``theta_rad``, signed coning rate ``rate_rad_s`` about the mean axis, the body axis's
    inertial direction ``axis_gcrs_at (3,)`` at the reference epoch, ``r2`` the fraction of the
    axis fit's residual variance the coning explains."""

    theta_rad: float
    rate_rad_s: float
    axis_gcrs_at: np.ndarray
    r2: float


def fit_nutation(t_s: np.ndarray, c: np.ndarray, a_gcrs: np.ndarray, s_gcrs: np.ndarray, spin_rate_rad_s: float,
                 inertia_kgm2: np.ndarray, axis: int, t_ref_s: float) -> NutationFit | None:
    """Nutation of a spinner from the direction cosines of its spin axis.

    Torque-free, the body spin axis cones about the angular momentum (the mean axis ``s``) at
    the rate ``H / I_perp`` (Euler angle precession): ``e(t) = cos(th) s + sin(th) (cos(b) p +
    sin(b) q)``, ``b = w t + b0``, ``(p, q, s)`` right-handed.  Then ``c - A s`` (``c (N,)`` the
    measured direction cosine, ``A (N,3)`` the unit reference field, GCRS, ``t_s (N,)`` s) is
    linear in ``(sin th cos b0, sin th sin b0)`` for a given ``w``; ``w`` is scanned over
    0.6-1.6x ``I_s |spin| / sqrt(I_j I_k)`` in the sense of the spin and the best fit kept.  Returns None
    when the window holds fewer than 20 samples, 20 s or two coning periods (a spin too slow).
    ``axis_gcrs_at``: ``e`` at ``t_ref_s``."""
    t_s = np.asarray(t_s, float)
    if t_s.size < 20 or t_s[-1] - t_s[0] < 20.0:
        return None
    s = _unit(np.asarray(s_gcrs, float))
    p = np.cross(s, [1.0, 0.0, 0.0] if abs(s[0]) < 0.9 else [0.0, 1.0, 0.0])
    p = _unit(p)
    q = np.cross(s, p)
    r = np.asarray(c, float) - a_gcrs @ s
    r = r - r.mean()
    var = float(r @ r)
    if var <= 0:
        return None
    inr = np.asarray(inertia_kgm2, float)
    j, k = (axis + 1) % 3, (axis + 2) % 3
    w0 = inr[axis] * abs(spin_rate_rad_s) / math.sqrt(inr[j] * inr[k])
    span = t_s[-1] - t_s[0]
    if not (w0 * span >= 4.0 * math.pi):                 # fewer than two coning periods in the window
        return None
    dw = 2.0 * math.pi / span / 8.0                      # an eighth of the window's frequency resolution
    ap, aq = a_gcrs @ p, a_gcrs @ q
    best = None
    tt = t_s - t_ref_s
    # the body axis precesses about the angular momentum in the positive sense (Euler's
    # psi-dot = H / I_perp > 0), and s = sign(spin) H-hat: a nearly fixed field cannot tell the
    # sense itself (one real sinusoid), so it comes from the physics
    sense = math.copysign(1.0, spin_rate_rad_s)
    for w in sense * np.arange(0.6 * w0, 1.6 * w0, dw):
        cw, sw = np.cos(w * tt), np.sin(w * tt)
        X = np.column_stack([ap * cw + aq * sw, -ap * sw + aq * cw, np.ones_like(tt)])
        coef, *_ = np.linalg.lstsq(X, r, rcond=None)
        res = r - X @ coef
        r2 = 1.0 - float(res @ res) / var
        if best is None or r2 > best[0]:
            best = (r2, w, coef)
    r2, w, coef = best
    sin_th = math.hypot(coef[0], coef[1])
    if sin_th >= 1.0:
        return None
    b0 = math.atan2(coef[1], coef[0])
    th = math.asin(sin_th)
    e = math.cos(th) * s + sin_th * (math.cos(b0) * p + math.sin(b0) * q)
    return NutationFit(theta_rad=th, rate_rad_s=float(w), axis_gcrs_at=e, r2=float(r2))


def nutating_state(s_gcrs, nut: NutationFit, spin_rate_rad_s: float, axis: int, inertia_kgm2, b_body_nT,
                   b_ref_gcrs_nT) -> tuple[np.ndarray, np.ndarray]:
    """``(q_gcrs_from_body (4,), w_body_rad_s (3,))`` of a torque-free nutating spinner: TRIAD with
    the body ``axis`` along ``nut.axis_gcrs_at`` and the field; the angular momentum along
    ``sign(spin) s`` with the measured spin rate as its body-axis component, ``w = I^-1 R^T H``."""
    e = np.zeros(3)
    e[axis] = 1.0
    R = triad_dcm(e, nut.axis_gcrs_at, b_body_nT, b_ref_gcrs_nT)
    inr = np.asarray(inertia_kgm2, float)
    h_hat = math.copysign(1.0, spin_rate_rad_s) * _unit(np.asarray(s_gcrs, float))
    h_body_dir = R.T @ h_hat
    h = inr[axis] * spin_rate_rad_s / h_body_dir[axis]          # |H| from the spin-axis rate
    return dcm_to_quat(R), (h * h_body_dir) / inr


def _first_usable(usable):
    idx = np.flatnonzero(usable)
    if idx.size == 0:
        raise InputError("no usable magnetometer sample; check the telemetry quality flags")
    return int(idx[0])


def _propagate_back(q, w, dt_s):
    """Attitude ``dt_s`` seconds earlier under a constant body rate."""
    return quat_multiply(q, rotvec_to_quat(-np.asarray(w) * dt_s))


def hypotheses(t_ns, b_body_nT, b_ref_gcrs_nT, r_gcrs_km, usable, inertia_kgm2, kind: str,
               window_s: float = 600.0, prior: PriorOptions | None = None, pointer_yaws: int = 1,
               pointer_tilt_sigma_deg: float = 10.0) -> tuple[list[Hypothesis], list[str]]:
    """Candidate initial states at ``t_ns[0]`` and log messages (see module doc).

    ``b_body_nT (N,3)`` calibrated field, body; ``b_ref_gcrs_nT, r_gcrs_km (N,3)`` GCRS;
    ``usable (N,)``; ``inertia_kgm2 (3,)``; ``kind`` the mission's spacecraft kind.
    ``pointer_yaws``: a gravity-gradient pointer's boom-up and boom-down TRIAD states are each
    turned about the boom to this many equally spaced yaws.  The TRIAD yaw assumes the boom
    along the zenith; a boom tilted by ``delta`` turns it by about ``delta / sin(theta)``, with
    ``theta`` the field's angle from the vertical, which is small near the poles.  So each yaw
    offset ``psi`` gets the prior ``log p = -psi^2 / (2 sigma_psi^2)``, ``sigma_psi =
    atan(tan(pointer_tilt_sigma_deg) / sin(theta))``: the data choose where they can, the TRIAD
    yaw where they cannot."""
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
                sf = _fit_spin_any_axis(t, b, br, use, inr, window_s)
                msgs.append(sf.message)
                w[sf.axis] = sf.rate_rad_s
        msgs.append("initial attitude from the mission [prior] section")
        return [Hypothesis(q, w, math.radians(prior.att_sigma_deg), prior.rate_sigma_rad_s, "prior")], msgs

    out: list[Hypothesis] = []
    if kind in ("spinner", "free"):
        sf = _fit_spin_any_axis(t, b, br, use, inr, window_s)
        axis = sf.axis
        msgs.append(sf.message)
        if sf.coherent:
            w = np.zeros(3)
            w[axis] = sf.rate_rad_s
            e = np.zeros(3)
            e[axis] = 1.0
            att_sig = max(math.radians(SPIN_ATT_SIGMA_FLOOR_DEG), min(math.radians(30.0), SPIN_ATT_SIGMA_RMS_FACTOR * sf.rms))
            # The field directions of a short pass lie near a great circle, so the direction
            # cosines admit a second (mirror) minimum.  The filter's innovation likelihood over
            # the init window hardly tells the two apart (both keep the field residual small
            # for minutes), the direction-cosine fit does: offer the other minimum only when it
            # fits about as well (rms within 1.5x), else the exact opposite axis (the sign
            # ambiguity of a field nearly perpendicular to the spin axis, thesis 7.4).
            s_other = sf.s_alt_gcrs if sf.rms_alt <= ALT_RMS_RATIO * sf.rms else -sf.s_gcrs
            cands = [("spin axis", sf.s_gcrs), ("opposite spin axis", s_other)]
            # the other local minima along the valley of a narrow field sweep (see _axis_minima)
            for i, (s_m, r_m) in enumerate(sf.minima[1:]):
                if r_m <= AXIS_MINIMA_RMS_RATIO * sf.rms and all(float(s_m @ x) < 0.9998 for _, x in cands):
                    ang = math.degrees(math.acos(min(1.0, float(s_m @ sf.s_gcrs))))
                    cands.append((f"spin axis minimum {i + 2} ({ang:.0f} deg away)", s_m))
            # the direction cosines of the first minutes, for a nutation fit per candidate axis
            ts = (t - t[k0]) * 1e-9
            nsel = use & np.all(np.isfinite(b), axis=1) & np.all(np.isfinite(br), axis=1) & (ts <= NUTATION_WINDOW_S)
            c_n = b[nsel, axis] / np.linalg.norm(b[nsel], axis=1)
            a_n = br[nsel] / np.linalg.norm(br[nsel], axis=1, keepdims=True)
            for lab, s in cands:
                R = triad_dcm(e, s, b[k0], br[k0])
                q = _propagate_back(dcm_to_quat(R), w, dt0)
                out.append(Hypothesis(q, w, att_sig, 0.02 * abs(sf.rate_rad_s) + 1e-3, lab))
                extra = triad_attitude_covariance(e, s, b[k0], br[k0], w, dt0, sf.axis_covariance(s))
                if extra is not None and np.sqrt(max(np.linalg.eigvalsh(extra)[-1], 0.0)) > WIDE_START_RATIO * att_sig:
                    out.append(Hypothesis(q, w, att_sig, 0.02 * abs(sf.rate_rad_s) + 1e-3, lab + " (wide start)", extra))
                # a nutating spinner: its axis cones about the angular momentum, and a pure-spin
                # start (no transverse rate) is a degree off in attitude and ~0.02 rad/s in rate
                nut = fit_nutation(ts[nsel], c_n, a_n, s, sf.rate_rad_s, inr, axis, 0.0)
                if nut is not None and nut.theta_rad >= math.radians(NUTATION_MIN_DEG) and nut.r2 >= NUTATION_MIN_R2:
                    qn, wn = nutating_state(s, nut, sf.rate_rad_s, axis, inr, b[k0], br[k0])
                    # the rates now come from the coning fit (measured: within 10-15 % of the
                    # transverse rate), not from a pure-spin guess 0.02 rad/s off
                    w_perp = float(np.hypot(*np.delete(wn, axis)))
                    # and the attitude sigma from what the coning leaves of the axis fit's residual
                    # (the coning inflates the pure-spin rms: 1 deg nutation, 0.0099 -> 2.8 deg; a
                    # 2.8 deg start walked 2.5-4 deg off, 0.5 deg kept it at 0.56)
                    att_n = max(math.radians(SPIN_ATT_SIGMA_FLOOR_DEG),
                                min(math.radians(30.0), SPIN_ATT_SIGMA_RMS_FACTOR * sf.rms * math.sqrt(max(1.0 - nut.r2, 0.0))))
                    out.append(Hypothesis(_propagate_back(qn, wn, dt0), wn, att_n, 0.25 * w_perp + 1e-3,
                                          f"{lab} (nutating {math.degrees(nut.theta_rad):.2f} deg)"))
                    msgs.append(f"nutation about '{lab}': half-cone {math.degrees(nut.theta_rad):.2f} deg, coning "
                                f"{nut.rate_rad_s:+.4f} rad/s, explains {100 * nut.r2:.0f} % of the axis fit's residual")
    if kind == "gravity_gradient" or (kind == "free" and not out):
        a = int(np.argmin(inr))
        e = np.zeros(3)
        e[a] = 1.0
        v = np.gradient(r, t * 1e-9, axis=0)
        worb = np.cross(r[k0], v[k0]) / np.dot(r[k0], r[k0])
        n_yaw = max(1, int(pointer_yaws))
        sin_th = float(np.linalg.norm(np.cross(_unit(br[k0]), _unit(r[k0]))))
        sig_psi = math.atan2(math.tan(math.radians(pointer_tilt_sigma_deg)), max(sin_th, 1e-6))
        for lab, sign in (("boom up", 1.0), ("boom down", -1.0)):
            R = triad_dcm(e, sign * _unit(r[k0]), b[k0], br[k0])
            for j in range(n_yaw):
                psi = 2.0 * math.pi * j / n_yaw
                psi_w = math.remainder(psi, 2.0 * math.pi)
                Rj = R @ _rotation_about(e, psi)
                w = Rj.T @ worb
                out.append(Hypothesis(_propagate_back(dcm_to_quat(Rj), w, dt0), w, math.radians(20.0), 2e-3,
                                      lab if n_yaw == 1 else f"{lab} yaw {math.degrees(psi):+.0f}",
                                      log_prior=-0.5 * (psi_w / sig_psi) ** 2))
        if n_yaw > 1:
            msgs.append(f"pointer yaw bank: {n_yaw} yaws per boom sign, TRIAD yaw prior sigma "
                        f"{math.degrees(sig_psi):.0f} deg (field {math.degrees(math.asin(min(1.0, sin_th))):.0f} deg "
                        f"from the vertical, boom tilt sigma {pointer_tilt_sigma_deg:g} deg)")
    if kind == "free":
        # field-aligned bank: rotate about the measured field line every 30 degrees
        R0 = triad_dcm(b[k0], br[k0], np.array([1.0, 0, 0]) if abs(_unit(b[k0])[0]) < 0.9 else np.array([0, 1.0, 0]),
                       np.array([1.0, 0, 0]))
        for psi in np.radians(np.arange(0, 360, 30)):
            Rz = _rotation_about(_unit(br[k0]), psi)
            out.append(Hypothesis(dcm_to_quat(Rz @ R0), np.zeros(3), math.radians(25.0), 5e-3,
                                  f"field-aligned {np.degrees(psi):.0f} deg"))
    if not out:
        raise ConvergenceError(
            "cannot initialise the attitude: the body field does not rotate steadily about any body axis (no spin "
            f"found, {sf.message}); check [spacecraft] kind and inertia_kgm2, or give [prior] q_gcrs_from_body_xyzw")
    msgs.append(f"{len(out)} initial hypotheses: " + ", ".join(h.label for h in out))
    return out, msgs


def triad_attitude_covariance(e_body, s_gcrs, b_body, b_ref, w_body_rad_s, dt0_s, cov_s) -> np.ndarray | None:
    """(3,3) rad^2, body frame: the attitude covariance a spin-axis covariance ``cov_s (3,3)``
    (GCRS, rank 2) induces in the TRIAD attitude of :func:`hypotheses` (spin axis ``e_body`` ->
    ``s_gcrs`` first, the field ``b_body`` -> ``b_ref`` second, propagated back ``dt0_s`` at
    ``w_body_rad_s``), by central differences along the two axis directions: ``J C J^T`` with
    ``J`` the change of ``rotvec(q^-1 q(s + ds))`` (the MEKF's body-frame error).  A tilt of the
    axis also turns the phase by about ``tilt / tan(angle(B, s))``: near a field along the spin
    axis the phase is the uncertain part.  None when ``cov_s`` is None."""
    if cov_s is None:
        return None
    lam, vec = np.linalg.eigh(0.5 * (cov_s + cov_s.T))

    def att(s):
        return _propagate_back(dcm_to_quat(triad_dcm(e_body, _unit(s), b_body, b_ref)), w_body_rad_s, dt0_s)

    q0 = att(s_gcrs)
    out = np.zeros((3, 3))
    h = 1e-4
    for lam_i, v in zip(lam, vec.T):
        if lam_i <= 0:
            continue
        dp = quat_to_rotvec(quat_multiply(quat_conj(q0), att(s_gcrs + h * v)))
        dn = quat_to_rotvec(quat_multiply(quat_conj(q0), att(s_gcrs - h * v)))
        col = (dp - dn) / (2 * h) * math.sqrt(lam_i)
        out += np.outer(col, col)
    return out


def _rotation_about(u, ang):
    K = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    return np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K
