"""Truth environment of the simulator: the field the magnetometer really sees, and the air.

The truth field is deliberately *not* the estimator's reference (thesis section 5.3.2.1: what
matters is the error of the reference model relative to the truth). Along the truth orbit

    B_truth = B_IGRF13(t, r)                      recon.field, degree 13 (the reference)
            + dB_internal(r)                      random Gauss coefficients, see below
            + B_ring(t)                           uniform ring-current field along the dipole axis
            + dB_colored(t)                       second-order Gauss-Markov model error (eq. 5.2)
            + dB_FAC(t)                           field-aligned-current sheets in the auroral oval

``dB_internal`` has perturbed core coefficients n <= 13 (IGRF's own error and secular-variation
misfit, a few nT) and a random crustal part n = 14..25 whose Lowes-Mauersberger spectrum
``R_n = (n+1) sum_m (g_nm^2 + h_nm^2)`` at ``a = 6371.2 km`` is flat at 30 nT^2 per degree,
the order of the crustal part of the observed spectrum beyond n ~ 14 (Langel & Estes 1982,
JGR 87, 6487); at 600 km this gives ~4 nT RMS, the size of lithospheric anomalies that
satellites see at that height. The synthesis here
(:func:`sh_field_itrs`) is a separate implementation from ``recon.field``'s, checked against
it in the tests with the IGRF coefficients.

The FAC sheets follow Freja orbit 7281 (thesis figs. 7.4-7.7, Luehr 1997): a perturbation
perpendicular to the main field, east-west (magnetic east made perpendicular to B), hundreds of
nT, structured on scales of tens of seconds, only at magnetic latitudes ~ 63-77 deg. Each pass
through an oval gets its own random profile: a sum of smoothed steps (tanh, width 0.05-0.4 deg)
between the oval's equatorward and poleward edges, zero outside (net current closes), plus
small-scale structure (12 random sinusoids in latitude, wavelengths 0.08-0.6 deg, rms 10 % of
the peak) inside the oval.

Atmosphere: exponential model with the piecewise scale heights of Vallado (2013, *Fundamentals
of Astrodynamics and Applications*, 4th ed., table 8-4).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.signal import lfilter

from ..errors import InputError
from ..field import dipole_axis_itrs, dipole_latitude_deg as magnetic_latitude_deg  # noqa: F401 (re-exported)

REFERENCE_RADIUS_KM = 6371.2  # IGRF reference radius

# Vallado (2013) table 8-4: base altitude km, nominal density kg/m^3, scale height km
_ATMOS = np.array([
    [100, 5.297e-7, 5.877], [110, 9.661e-8, 7.263], [120, 2.438e-8, 9.473],
    [130, 8.484e-9, 12.636], [140, 3.845e-9, 16.149], [150, 2.070e-9, 22.523],
    [180, 5.464e-10, 29.740], [200, 2.789e-10, 37.105], [250, 7.248e-11, 45.546],
    [300, 2.418e-11, 53.628], [350, 9.518e-12, 53.298], [400, 3.725e-12, 58.515],
    [450, 1.585e-12, 60.828], [500, 6.967e-13, 63.822], [600, 1.454e-13, 71.835],
    [700, 3.614e-14, 88.667], [800, 1.170e-14, 124.64], [900, 5.245e-15, 181.05],
    [1000, 3.019e-15, 268.00],
])


def exponential_density_kg_m3(alt_km) -> np.ndarray:
    """Air density ``rho = rho0 exp(-(h - h0) / H)`` (N,), kg/m^3; Vallado (2013) table 8-4.

    Above 1000 km the 1000 km band continues (a vanishing drag torque there).
    """
    h = np.atleast_1d(np.asarray(alt_km, dtype=float))
    k = np.clip(np.searchsorted(_ATMOS[:, 0], h, side="right") - 1, 0, len(_ATMOS) - 1)
    h0, rho0, sh = _ATMOS[k, 0], _ATMOS[k, 1], _ATMOS[k, 2]
    return rho0 * np.exp(-(h - h0) / sh)


# ------------------------------------------------------------------------------------------
# spherical-harmonic synthesis for arbitrary coefficients
# ------------------------------------------------------------------------------------------


def sh_field_itrs(g_nT: np.ndarray, h_nT: np.ndarray, r_itrs_km: np.ndarray,
                  a_km: float = REFERENCE_RADIUS_KM) -> np.ndarray:
    """Internal potential field ``B = -grad V`` in ITRS Cartesian components (N, 3), nT.

    ``g_nT, h_nT (nmax+1, nmax+1)`` Schmidt quasi-normalised Gauss coefficients indexed
    ``[n, m]``; ``r_itrs_km (N, 3)``. Standard recursion for ``P_n^m(cos theta)`` and
    ``dP_n^m/dtheta`` (Langel 1987, eqs. 75-78 with Schmidt normalisation); ``B_phi`` divides by
    ``sin theta`` (clamped at 1e-12: the truth orbit never sits exactly on the pole).
    """
    g = np.asarray(g_nT, dtype=float)
    h = np.asarray(h_nT, dtype=float)
    if g.ndim != 2 or g.shape[0] != g.shape[1] or h.shape != g.shape:
        raise InputError(f"g_nT and h_nT must be square (nmax+1, nmax+1); got {g.shape}, {h.shape}")
    r = np.atleast_2d(np.asarray(r_itrs_km, dtype=float))
    nmax = g.shape[0] - 1
    rr = np.linalg.norm(r, axis=1)
    ct = r[:, 2] / rr
    st = np.sqrt(np.maximum(1.0 - ct * ct, 0.0))
    phi = np.arctan2(r[:, 1], r[:, 0])
    ratio = a_km / rr
    br = np.zeros_like(rr)
    bt = np.zeros_like(rr)
    bp = np.zeros_like(rr)
    # Unnormalised-style recursion on Schmidt functions, following the classic geomag routine:
    # P[n][m] Schmidt, dP[n][m] = dP/dtheta.
    p = {(0, 0): np.ones_like(rr)}
    dp = {(0, 0): np.zeros_like(rr)}
    for n in range(1, nmax + 1):
        for m in range(0, n + 1):
            if n == m:
                f = 1.0 if n == 1 else np.sqrt((2.0 * n - 1.0) / (2.0 * n))
                p[n, m] = f * st * p[n - 1, m - 1]
                dp[n, m] = f * (st * dp[n - 1, m - 1] + ct * p[n - 1, m - 1])
            else:
                k1 = (2.0 * n - 1.0) / np.sqrt(n * n - m * m)
                k2 = np.sqrt(((n - 1.0) ** 2 - m * m) / (n * n - m * m))
                pm2 = p.get((n - 2, m), 0.0)
                dpm2 = dp.get((n - 2, m), 0.0)
                p[n, m] = k1 * ct * p[n - 1, m] - k2 * pm2
                dp[n, m] = k1 * (ct * dp[n - 1, m] - st * p[n - 1, m]) - k2 * dpm2
    sin_safe = np.maximum(st, 1e-12)
    for m in range(0, nmax + 1):
        cm, sm = np.cos(m * phi), np.sin(m * phi)
        for n in range(max(m, 1), nmax + 1):
            if g[n, m] == 0.0 and h[n, m] == 0.0:
                continue
            rho = ratio ** (n + 2)
            acs = g[n, m] * cm + h[n, m] * sm
            br += (n + 1) * rho * acs * p[n, m]
            bt -= rho * acs * dp[n, m]
            if m > 0:
                bp += m * rho * (g[n, m] * sm - h[n, m] * cm) * p[n, m] / sin_safe
    cp, sp = np.cos(phi), np.sin(phi)
    out = np.empty((rr.size, 3))
    out[:, 0] = br * st * cp + bt * ct * cp - bp * sp
    out[:, 1] = br * st * sp + bt * ct * sp + bp * cp
    out[:, 2] = br * ct - bt * st
    return out


def lowes_spectrum_nT2(g_nT: np.ndarray, h_nT: np.ndarray, r_km: float = REFERENCE_RADIUS_KM,
                       a_km: float = REFERENCE_RADIUS_KM) -> np.ndarray:
    """Lowes-Mauersberger spectrum ``R_n = (n+1) (a/r)^(2n+4) sum_m (g^2 + h^2)`` (nmax+1,), nT^2."""
    g = np.asarray(g_nT, float)
    h = np.asarray(h_nT, float)
    n = np.arange(g.shape[0])
    return (n + 1) * (a_km / r_km) ** (2 * n + 4) * np.sum(g**2 + h**2, axis=1)


@dataclass(frozen=True)
class InternalPerturbation:
    """Random internal-field perturbation of the truth (nT), degrees 1..nmax.

    ``core_sigma_nT`` is the 1-sigma of every perturbed core coefficient of degree n <= 13,
    scaled by ``core_decay ** (n - 1)``; ``crustal_Rn_nT2`` the expected Lowes-Mauersberger power per
    degree at ``a`` for n = 14..nmax (Langel & Estes 1982).
    """

    nmax: int = 25
    core_nmax: int = 13
    core_sigma_nT: float = 3.0
    core_decay: float = 0.8
    crustal_Rn_nT2: float = 30.0

    def draw(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Random ``(dg_nT, dh_nT)`` of shape (nmax+1, nmax+1)."""
        dg = np.zeros((self.nmax + 1, self.nmax + 1))
        dh = np.zeros_like(dg)
        for n in range(1, self.nmax + 1):
            if n <= self.core_nmax:
                s = self.core_sigma_nT * self.core_decay ** (n - 1)
            else:
                s = np.sqrt(self.crustal_Rn_nT2 / ((n + 1) * (2 * n + 1)))
            dg[n, : n + 1] = rng.normal(0.0, s, n + 1)
            dh[n, 1: n + 1] = rng.normal(0.0, s, n)
        return dg, dh


# ------------------------------------------------------------------------------------------
# external field, model error
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RingCurrent:
    """Uniform ring-current field ``B = dst(t) z_m`` (nT), ``dst = mean + amp sin(2 pi t / period + phase)``.

    Negative ``dst`` (Dst-like, storm-time depression) points southward along the dipole axis.
    """

    mean_nT: float = -30.0
    amplitude_nT: float = 5.0
    period_s: float = 6 * 3600.0
    phase_rad: float = 0.0

    def dst_nT(self, t_s: np.ndarray) -> np.ndarray:
        """(N,) nT at ``t_s`` seconds from the scenario start."""
        t = np.asarray(t_s, float)
        return self.mean_nT + self.amplitude_nT * np.sin(2 * np.pi * t / self.period_s + self.phase_rad)

    def field_itrs_nT(self, t_s: np.ndarray, z_dipole_itrs: np.ndarray) -> np.ndarray:
        """(N, 3) nT in ITRS (uniform, so the frame only enters through ``z_m``)."""
        return self.dst_nT(t_s)[:, None] * np.asarray(z_dipole_itrs, float)[None, :]


def gauss_markov2(rng: np.random.Generator, n: int, dt_s: float, sigma: float, tau_s: float,
                  period_s: float, burn_in: int | None = None) -> np.ndarray:
    """Stationary second-order Gauss-Markov sequence (N,) with std ``sigma`` (thesis eq. 5.2).

    Discrete AR(2) with complex poles ``exp((-1/tau +- i 2 pi / period) dt)``; driven by unit
    white noise and scaled by the exact AR(2) stationary std; ``burn_in`` samples (default
    5 tau) are discarded so the sequence starts stationary.
    """
    if n <= 0:
        return np.zeros(0)
    if not (dt_s > 0 and tau_s > 0 and period_s > 0):
        raise InputError("gauss_markov2 needs dt_s, tau_s, period_s > 0")
    pole_r = np.exp(-dt_s / tau_s)
    a1 = 2 * pole_r * np.cos(2 * np.pi * dt_s / period_s)
    a2 = -pole_r**2
    var = (1 - a2) / ((1 + a2) * ((1 - a2) ** 2 - a1**2))
    nb = int(5 * tau_s / dt_s) if burn_in is None else int(burn_in)
    e = rng.standard_normal(n + nb)
    y = lfilter([1.0], [1.0, -a1, -a2], e)[nb:]
    return y * sigma / np.sqrt(var)


def colored_field_error(rng: np.random.Generator, t_s: np.ndarray, b_main: np.ndarray, sigma_nT: float,
                        tau_s: float, period_s: float) -> np.ndarray:
    """Model error (N, 3) nT: three Gauss-Markov sequences along B and two perpendicular
    directions (thesis section 5.3.2.1, after eq. 5.3). ``t_s`` must be uniform."""
    t = np.asarray(t_s, float)
    if t.size < 2:
        return np.zeros((t.size, 3))
    dt = float(t[1] - t[0])
    seq = np.column_stack([gauss_markov2(rng, t.size, dt, sigma_nT, tau_s, period_s) for _ in range(3)])
    u = b_main / np.linalg.norm(b_main, axis=1, keepdims=True)
    ref = np.where(np.abs(u[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    p1 = np.cross(u, ref)
    p1 /= np.linalg.norm(p1, axis=1, keepdims=True)
    p2 = np.cross(u, p1)
    return seq[:, :1] * u + seq[:, 1:2] * p1 + seq[:, 2:3] * p2


# ------------------------------------------------------------------------------------------
# field-aligned currents
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FacModel:
    """Statistics of the auroral-oval FAC sheets (magnetic latitudes in deg, nT)."""

    equatorward_deg: tuple[float, float] = (63.0, 67.0)   # uniform range of the equatorward edge
    poleward_deg: tuple[float, float] = (72.0, 77.0)      # ... of the poleward edge
    amplitude_nT: tuple[float, float] = (150.0, 450.0)    # peak |dB| of one crossing
    n_sheets: tuple[int, int] = (5, 10)                   # step edges per crossing
    width_deg: tuple[float, float] = (0.05, 0.4)          # tanh half-width of one edge
    detect_from_deg: float = 58.0                         # a crossing = a run above this |lat|
    fine_fraction: float = 0.1                            # rms of the small-scale structure / peak


@dataclass(frozen=True)
class FacCrossing:
    """One pass through an oval: edges ``lat_deg (K,)``, ``level_nT (K+1,)`` (first/last 0),
    ``width_deg (K,)``; small-scale structure: sinusoids in latitude with wavenumbers
    ``fine_k_per_deg``, phases ``fine_phase_rad`` and amplitudes ``fine_amp_nT``, inside the oval."""

    start_index: int
    stop_index: int
    lat_deg: np.ndarray
    level_nT: np.ndarray
    width_deg: np.ndarray
    fine_k_per_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    fine_phase_rad: np.ndarray = field(default_factory=lambda: np.zeros(0))
    fine_amp_nT: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def profile_nT(self, abs_lat_deg: np.ndarray) -> np.ndarray:
        """Signed east-west perturbation (N,) nT at |magnetic latitude|."""
        x = np.asarray(abs_lat_deg, float)
        out = np.zeros_like(x)
        steps = np.diff(self.level_nT)
        for lat, w, d in zip(self.lat_deg, self.width_deg, steps):
            out += d * 0.5 * (1.0 + np.tanh((x - lat) / w))
        if self.fine_amp_nT.size:
            w0 = float(self.width_deg[0])
            env = 0.25 * (1 + np.tanh((x - self.lat_deg[0]) / w0)) * (1 - np.tanh((x - self.lat_deg[-1]) / w0))
            fine = np.zeros_like(x)
            for k, ph, a in zip(self.fine_k_per_deg, self.fine_phase_rad, self.fine_amp_nT):
                fine += a * np.sin(2 * np.pi * k * x + ph)
            out += env * fine
        return out


def draw_fac_crossings(rng: np.random.Generator, mlat_deg: np.ndarray, model: FacModel) -> list[FacCrossing]:
    """One random :class:`FacCrossing` per contiguous run with |mlat| >= ``detect_from_deg``."""
    hi = np.abs(np.asarray(mlat_deg, float)) >= model.detect_from_deg
    out = []
    if not hi.any():
        return out
    edges = np.flatnonzero(np.diff(np.concatenate([[0], hi.astype(np.int8), [0]])))
    for a, b in zip(edges[::2], edges[1::2]):
        lo = rng.uniform(*model.equatorward_deg)
        up = rng.uniform(*model.poleward_deg)
        k = int(rng.integers(model.n_sheets[0], model.n_sheets[1] + 1))
        lats = np.sort(rng.uniform(lo, up, k))
        lats[0], lats[-1] = lo, up
        lev = rng.uniform(-1.0, 1.0, k - 1)
        # a Region-1/Region-2-like pair: the interior is dominated by one sign
        lev += np.sign(rng.uniform(-1, 1)) * 0.8
        lev *= rng.uniform(*model.amplitude_nT) / np.max(np.abs(lev))
        level = np.concatenate([[0.0], lev, [0.0]])
        widths = rng.uniform(*model.width_deg, k)
        # small-scale (Alfvenic) structure: 12 sinusoids, wavelengths 0.08-0.6 deg, rms ~ fine_fraction of the peak
        nk = 12
        kk = 1.0 / rng.uniform(0.08, 0.6, nk)
        ph = rng.uniform(0, 2 * np.pi, nk)
        amp = rng.rayleigh(1.0, nk)
        amp *= model.fine_fraction * np.max(np.abs(level)) * np.sqrt(2.0 / np.sum(amp**2))
        out.append(FacCrossing(int(a), int(b), lats, level, widths, kk, ph, amp))
    return out


def fac_perturbation(mlat_deg: np.ndarray, r_hat: np.ndarray, b_main: np.ndarray, z_dipole: np.ndarray,
                     crossings: list[FacCrossing]) -> np.ndarray:
    """FAC field (N, 3) in the frame of ``r_hat``/``b_main``/``z_dipole`` (all the same frame).

    Direction: magnetic east ``z_m x r_hat`` with its component along B removed, so the
    perturbation is exactly perpendicular to the main field ``b_main``.
    """
    mlat = np.asarray(mlat_deg, float)
    amp = np.zeros(mlat.size)
    for c in crossings:
        sl = slice(c.start_index, c.stop_index)
        amp[sl] = c.profile_nT(np.abs(mlat[sl]))
    east = np.cross(np.broadcast_to(z_dipole, r_hat.shape), r_hat)
    u = b_main / np.linalg.norm(b_main, axis=1, keepdims=True)
    east -= np.sum(east * u, axis=1, keepdims=True) * u
    norm = np.linalg.norm(east, axis=1, keepdims=True)
    east = np.divide(east, norm, out=np.zeros_like(east), where=norm > 1e-12)
    return amp[:, None] * east
