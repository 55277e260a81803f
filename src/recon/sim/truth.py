"""Run a scenario: truth orbit, environment, attitude, sensors -> a :class:`Simulation` of arrays.

Order of operations (every random draw from its own child of ``SeedSequence([seed, crc32(name)])``
so one component's draws never shift another's):

1. Orbit: mean elements (perigee/apogee/inclination from the scenario; RAAN and mean anomaly
   from the seed, or for ``freja`` searched so that the pass holds an eclipse transition and an
   auroral-oval crossing). The truth orbit is SGP4 of the truth element set; the user's
   ``tle.txt`` holds the same epoch with perturbed elements (an orbit-determination error of
   about a kilometre to a few along track); their RMS difference is reported.
2. Environment on a 1 s grid: IGRF-14 degree 13 (``recon.field``) + random internal
   perturbation + ring current + coloured model error, Sun and shadow, air density, inertia
   (spin-axis moment follows the lit fraction through two 90 s thermal lags).
3. Attitude: RK4 of :mod:`recon.sim.dynamics` with all torques, at the output times.
4. FAC sheets at the output times, the total true field, sensors.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.interpolate import CubicSpline

from .. import __version__
from ..config import Magnetometer, Mission
from ..errors import InputError
from ..frames import gcrs_to_itrs_matrix, teme_to_gcrs, teme_to_itrs_matrix
from ..rotations import dcm_to_quat, quat_conj, quat_multiply, quat_positive, quat_rotate, rotvec_to_quat
from . import dynamics, environment, sensors
from .scenarios import Scenario, get

NS = 1_000_000_000
EARTH_RADIUS_KM = 6378.137
MU_KM3_S2 = 398600.4418
OMEGA_EARTH_RAD_S = 7.292115146706979e-5
ENV_STEP_S = 1.0

_STREAMS = ("orbit", "tle", "attitude", "internal", "ring", "colored", "fac", "mag", "gyro", "sun",
            "thermal", "torquer", "mission", "dipole")


@dataclass(frozen=True, eq=False)
class Simulation:
    """One simulated pass. Telemetry arrays are what a user receives; the rest is truth.

    Shapes are ``(N,)`` / ``(N, 3)`` / ``(N, 4)`` at ``t_ns``; frames and units in the names.
    """

    scenario: Scenario
    seed: int
    t_ns: np.ndarray
    mag_raw: np.ndarray
    gyro_rad_s: np.ndarray | None
    sun_body: np.ndarray | None
    dipole_Am2: np.ndarray | None
    mag_temp_C: np.ndarray | None
    q_gcrs_from_body: np.ndarray
    w_body_rad_s: np.ndarray
    inertia_kgm2: np.ndarray
    h_gcrs_Nms: np.ndarray
    b_body_nT: np.ndarray
    b_gcrs_nT: np.ndarray
    b_igrf_gcrs_nT: np.ndarray
    fac_gcrs_nT: np.ndarray
    fac_nT: np.ndarray
    disturbed: np.ndarray
    eclipse: np.ndarray
    fraction_lit: np.ndarray
    r_gcrs_km: np.ndarray
    v_gcrs_km_s: np.ndarray
    mag_lat_deg: np.ndarray
    dst_nT: np.ndarray
    sensor_temp_C: np.ndarray
    gyro_bias_rad_s: np.ndarray | None
    mag_truth: sensors.MagnetometerTruth
    mission: Mission
    tle_text: str
    truth_tle_text: str
    info: dict[str, Any] = field(default_factory=dict)


def _iso(t_ns: int) -> str:
    return str(np.datetime64(int(t_ns), "ns")) + "Z"


def parse_start(start: str | int | None, scenario: Scenario) -> int:
    """UTC ns of an ISO start (``2024-03-20T04:00:00Z``) or the scenario default."""
    if start is None:
        start = scenario.default_start
    if isinstance(start, (int, np.integer)):
        return int(start)
    s = str(start).strip()
    if s.endswith("Z"):
        s = s[:-1]
    try:
        return int(np.datetime64(s, "ns").astype(np.int64))
    except ValueError:
        raise InputError(f"start {start!r} is not an ISO 8601 UTC time; write e.g. 2024-03-20T04:00:00Z") from None


def _jd(t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t_ns, dtype=np.int64)
    day = np.floor_divide(t, 86400 * NS)
    return 2440587.5 + day.astype(float), (t - day * 86400 * NS) / (86400.0 * NS)


def _sgp4(satrec, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    jd, fr = _jd(t_ns)
    err, r, v = satrec.sgp4_array(jd, fr)
    if np.any(err != 0):
        raise InputError(f"SGP4 failed (error code {int(err[err != 0][0])}) for the simulated orbit; "
                         "choose another start or seed")
    return r, v


def _mean_motion_rev_day(a_km: float) -> float:
    return math.sqrt(MU_KM3_S2 / a_km**3) * 86400.0 / (2 * math.pi)


def _satrec(epoch_ns: int, n_rev_day: float, e: float, inc: float, raan: float, argp: float, m: float, bstar: float):
    from sgp4.api import WGS72, Satrec

    sat = Satrec()
    epoch_days = (epoch_ns / NS) / 86400.0 + 2440587.5 - 2433281.5
    sat.sgp4init(WGS72, "i", 1, epoch_days, bstar, 0.0, 0.0, e, math.radians(argp), math.radians(inc),
                 math.radians(m), n_rev_day * 2 * math.pi / 1440.0, math.radians(raan))
    return sat


def _dipole_axis_itrs(t_ns: int) -> np.ndarray:
    from ..field import coefficients_at, decimal_year

    g, h = coefficients_at(float(decimal_year(np.array([t_ns]))[0]), nmax=1)
    return environment.dipole_axis_itrs(g[1, 0], g[1, 1], h[1, 1])


def _freja_geometry(rng, t0_ns, dur_s, epoch_ns, n_rev_day, e, inc, argp0, bstar):
    """Argument of perigee, RAAN and epoch mean anomaly so that [t0, t0+dur] holds an eclipse
    transition and an auroral-oval crossing (|mlat| through 66 deg, peak >= 70 deg, 10-40 % of
    the pass within 65-75 deg), both inside 15-85 % of the pass, and |mlat| < 62 deg in the
    first and last 15 % (quiet ends, as Freja orbit 7281, thesis fig. 7.4). Candidates whose
    transition falls in quiet field (|mlat| < 62 deg) are preferred when there are any.

    SGP4 on a grid of 8 perigee arguments (from ``argp0`` in 45 deg steps) x 36 RAAN x 36 mean
    anomalies at 61 epochs; one valid candidate is drawn with ``rng``. Without one the best
    partial candidate is returned with ``ok = False`` (``info["geometry_ok"]``).
    """
    from sgp4.api import SatrecArray

    from ..sun import shadow, sun_gcrs_km

    cand = [((argp0 + 45.0 * k) % 360.0, ra, mm) for k in range(8)
            for ra in np.arange(0.0, 360.0, 10.0) for mm in np.arange(0.0, 360.0, 10.0)]
    sats = [_satrec(epoch_ns, n_rev_day, e, inc, ra, ap, mm, bstar) for ap, ra, mm in cand]
    nt = 61
    t = t0_ns + (np.linspace(0.0, dur_s, nt) * NS).astype(np.int64)
    jd, fr = _jd(t)
    err, r, _ = SatrecArray(sats).sgp4(jd, fr)  # (K, nt, 3) TEME
    m_ti = teme_to_itrs_matrix(t)
    r_itrs = np.einsum("tij,ktj->kti", m_ti, r)
    z = _dipole_axis_itrs(t0_ns)
    am = np.abs(np.degrees(np.arcsin(np.clip(r_itrs @ z / np.linalg.norm(r_itrs, axis=2), -1, 1))))
    sun = np.broadcast_to(sun_gcrs_km(t)[None], r.shape).reshape(-1, 3)
    ecl = shadow(r.reshape(-1, 3), np.ascontiguousarray(sun)).fraction_lit.reshape(len(cand), nt) < 1.0
    lo, hi = int(0.15 * nt), int(0.85 * nt)
    trans = np.any(ecl[:, lo:hi] != ecl[:, lo + 1:hi + 1], axis=1)
    in_oval = np.mean((am >= 65.0) & (am <= 75.0), axis=1)
    cross = (am.max(axis=1) >= 70.0) & (in_oval >= 0.1) & (in_oval <= 0.4)
    quiet_ends = (am[:, : lo + 1].max(axis=1) < 62.0) & (am[:, hi:].max(axis=1) < 62.0)
    good = np.all(err == 0, axis=1)
    ok = trans & cross & quiet_ends & good
    # prefer the transition in quiet field (|mlat| < 62 deg at both sides of the switch), so
    # the inertia change is observed and not hidden in the FAC data gap
    switch = ecl[:, lo:hi] != ecl[:, lo + 1:hi + 1]
    quiet_switch = np.any(switch & (am[:, lo:hi] < 62.0) & (am[:, lo + 1:hi + 1] < 62.0), axis=1)
    if np.any(ok & quiet_switch):
        ok &= quiet_switch
    idx = np.flatnonzero(ok)
    if idx.size:
        k = int(idx[rng.integers(idx.size)])
        return (*cand[k], True)
    score = (2 * trans.astype(int) + 2 * cross.astype(int) + quiet_ends.astype(int)) * good
    k = int(np.argmax(score))
    return (*cand[k], False)


def _interp_rows(t_src: np.ndarray, y: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(t_dst, t_src, y[:, j]) for j in range(y.shape[1])])


def _basis_from_zx(z: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
    z = z / np.linalg.norm(z)
    x = x_hint - np.dot(x_hint, z) * z
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


@dataclass(frozen=True, eq=False)
class _Orbit:
    truth_set: Any
    truth_tle: str
    user_tle: str
    r_gcrs_km: np.ndarray
    v_gcrs_km_s: np.ndarray


@dataclass(frozen=True, eq=False)
class _EnvGrid:
    """The 1 s environment grid (``te_s`` from the start) and the dynamics' view of it."""

    te_s: np.ndarray
    z_gcrs: np.ndarray          # dipole axis in GCRS
    b_smooth_gcrs_nT: np.ndarray  # IGRF + internal perturbation + ring current + model error
    b_igrf_gcrs_nT: np.ndarray
    dst_nT: np.ndarray
    sun_gcrs_km: np.ndarray
    r_gcrs_km: np.ndarray
    v_gcrs_km_s: np.ndarray
    grid: dynamics.EnvironmentGrid


def _time_grid(sc: Scenario, start, duration_s, rate_hz) -> tuple[int, np.ndarray, float, float]:
    dur = float(sc.default_duration_s if duration_s is None else duration_s)
    rate = float(sc.default_rate_hz if rate_hz is None else rate_hz)
    if not (math.isfinite(dur) and 10.0 <= dur <= 7 * 86400.0):
        raise InputError(f"duration_s = {duration_s}; give between 10 s and 7 days")
    lo_r, hi_r = sc.rate_range_hz
    if not (math.isfinite(rate) and lo_r <= rate <= hi_r):
        raise InputError(f"rate_hz = {rate_hz} outside {lo_r}-{hi_r} Hz for scenario {sc.name!r}")
    t0_ns = parse_start(start, sc)
    n_out = int(math.floor(dur * rate + 1e-9)) + 1
    t_ns = t0_ns + np.arange(n_out, dtype=np.int64) * int(round(NS / rate))
    return t0_ns, t_ns, dur, rate


def _orbit(sc: Scenario, rng: dict, t0_ns: int, dur: float, t_ns: np.ndarray, info: dict) -> _Orbit:
    """Truth and user element sets; the truth orbit at ``t_ns`` (GCRS)."""
    from ..io.tle import format_3le, read_elements

    ob = sc.orbit
    a_km = EARTH_RADIUS_KM + 0.5 * (ob.perigee_km + ob.apogee_km)
    ecc = (ob.apogee_km - ob.perigee_km) / (2 * a_km)
    n_rev = _mean_motion_rev_day(a_km)
    epoch_ns = t0_ns - int(round(ob.element_age_days * 86400 * NS))
    epoch_ns -= epoch_ns % 864_000  # on the TLE's 1e-8 day grid so text and truth agree
    ro = rng["orbit"]
    argp = float(ro.uniform(0, 360))
    if ob.geometry == "freja":
        argp, raan, m0, geom_ok = _freja_geometry(ro, t0_ns, dur, epoch_ns, n_rev, ecc, ob.inclination_deg, argp, ob.bstar)
    else:
        raan, m0, geom_ok = float(ro.uniform(0, 360)), float(ro.uniform(0, 360)), True
    info["geometry_ok"] = bool(geom_ok)
    rev = int(ro.integers(1000, 60000))
    truth_tle = format_3le(sc.satellite_name, sc.norad_id, epoch_ns, ob.inclination_deg, raan, ecc, argp, m0,
                           n_rev, ob.bstar, rev, element_number=1)
    rt = rng["tle"]
    # error sizes between 1x and 2x the scenario's scale, random signs: always km-level
    sgn = rt.choice([-1.0, 1.0], 3) * rt.uniform(1.0, 2.0, 3)
    d_m = math.degrees(sgn[0] * ob.tle_along_track_km / a_km)
    d_i = math.degrees(sgn[1] * ob.tle_cross_track_km / a_km / math.sqrt(2))
    d_raan = (math.degrees(sgn[2] * ob.tle_cross_track_km / a_km / math.sqrt(2))
              / max(math.sin(math.radians(ob.inclination_deg)), 0.1))
    d_n = rt.normal(0, ob.tle_mean_motion_sigma)
    user_tle = format_3le(sc.satellite_name, sc.norad_id, epoch_ns, ob.inclination_deg + d_i, raan + d_raan, ecc,
                          argp, m0 + d_m, n_rev + d_n, ob.bstar * (1 + rt.normal(0, 0.1)), rev, element_number=2)
    truth_set = read_elements(truth_tle)[0]
    user_set = read_elements(user_tle)[0]
    r_teme, v_teme = _sgp4(truth_set.satrec, t_ns)
    r_gcrs, v_gcrs = teme_to_gcrs(t_ns, r_teme, v_teme)
    sub = np.unique(np.linspace(0, t_ns.size - 1, min(t_ns.size, 2000)).astype(int))
    ru, vu = _sgp4(user_set.satrec, t_ns[sub])
    ru_g, _ = teme_to_gcrs(t_ns[sub], ru, vu)
    info["tle_rms_position_error_km"] = float(np.sqrt(np.mean(np.sum((ru_g - r_gcrs[sub]) ** 2, axis=1))))
    info["orbit"] = {"a_km": a_km, "eccentricity": ecc, "inclination_deg": ob.inclination_deg, "raan_deg": raan,
                     "argp_deg": argp, "mean_anomaly_deg": m0, "epoch": _iso(epoch_ns)}
    return _Orbit(truth_set, truth_tle, user_tle, r_gcrs, v_gcrs)


def _environment(sc: Scenario, rng: dict, t0_ns: int, t_end_s: float, dur: float, orbit: _Orbit, info: dict) -> _EnvGrid:
    """Field, Sun, shadow, air, inertia and torquer commands on the 1 s grid."""
    from ..field import igrf_itrs
    from ..geodesy import itrs_to_geodetic
    from ..sun import shadow, sun_gcrs_km

    n_env = int(math.ceil(t_end_s / ENV_STEP_S)) + 2
    te_s = np.arange(n_env) * ENV_STEP_S
    te_ns = t0_ns + (te_s * NS).astype(np.int64)
    r_teme, v_teme = _sgp4(orbit.truth_set.satrec, te_ns)
    r_gcrs, v_gcrs = teme_to_gcrs(te_ns, r_teme, v_teme)
    m_gi = gcrs_to_itrs_matrix(te_ns)  # v_itrs = m @ v_gcrs

    def to_gcrs(b_itrs: np.ndarray) -> np.ndarray:
        return np.einsum("nji,nj->ni", m_gi, b_itrs)

    r_itrs = np.einsum("nij,nj->ni", m_gi, r_gcrs)
    z_gcrs = to_gcrs(np.broadcast_to(_dipole_axis_itrs(t0_ns), (n_env, 3)))
    b_igrf = to_gcrs(igrf_itrs(te_ns, r_itrs))
    dg, dh = environment.InternalPerturbation(core_sigma_nT=sc.internal_core_sigma_nT,
                                              crustal_Rn_nT2=sc.internal_crustal_Rn_nT2).draw(rng["internal"])
    b_int = to_gcrs(environment.sh_field_itrs(dg, dh, r_itrs))
    rr = rng["ring"]
    ring = environment.RingCurrent(mean_nT=float(rr.uniform(*sc.ring_current_nT)), amplitude_nT=float(rr.uniform(2.0, 8.0)),
                                   phase_rad=float(rr.uniform(0, 2 * np.pi)))
    info["ring_current"] = {"mean_nT": ring.mean_nT, "amplitude_nT": ring.amplitude_nT, "period_s": ring.period_s}
    dst = ring.dst_nT(te_s)
    b_col = environment.colored_field_error(rng["colored"], te_s, b_igrf, sc.model_error_sigma_nT,
                                            sc.model_error_tau_s, sc.model_error_period_s)
    b_smooth = b_igrf + b_int + dst[:, None] * z_gcrs + b_col

    sun = sun_gcrs_km(te_ns)
    lit = shadow(r_gcrs, sun).fraction_lit
    rho = environment.exponential_density_kg_m3(itrs_to_geodetic(r_itrs)[2])
    v_rel_m_s = (v_gcrs - np.cross([0.0, 0.0, OMEGA_EARTH_RAD_S], r_gcrs)) * 1e3  # air co-rotates

    inertia = np.tile(np.asarray(sc.inertia_kgm2, float), (n_env, 1))
    if sc.eclipse_spin_inertia_kgm2 is not None:
        tau = sc.thermal.boom_tau_s
        cold = sensors.first_order_lag(sensors.first_order_lag(1.0 - lit, ENV_STEP_S, tau), ENV_STEP_S, tau)
        inertia[:, 2] = sc.inertia_kgm2[2] + (sc.eclipse_spin_inertia_kgm2 - sc.inertia_kgm2[2]) * cold

    dipole = np.zeros((n_env, 3))
    pulses = []
    rq = rng["torquer"]
    for _ in range(sc.torquer_pulses if sc.torquer_max_Am2 > 0 else 0):
        ts = float(rq.uniform(0, max(dur - sc.torquer_pulse_s, 1.0)))
        d = rq.normal(size=3)
        d *= sc.torquer_max_Am2 / np.max(np.abs(d))
        dipole[(te_s >= ts) & (te_s < ts + sc.torquer_pulse_s)] = d
        pulses.append({"start_s": ts, "duration_s": sc.torquer_pulse_s, "dipole_Am2": d.tolist()})
    info["torquer_pulses"] = pulses
    grid = dynamics.EnvironmentGrid(0.0, ENV_STEP_S, r_gcrs, v_rel_m_s, b_smooth, rho, inertia, dipole)
    return _EnvGrid(te_s, z_gcrs, b_smooth, b_igrf, dst, sun, r_gcrs, v_gcrs, grid)


def _initial_state(sc: Scenario, ra: np.random.Generator, env: _EnvGrid) -> tuple[np.ndarray, np.ndarray]:
    """Initial ``q_gcrs_from_body`` (4,) and ``w_body_rad_s`` (3,) for the scenario's attitude mode."""
    inertia0 = env.grid.inertia_kgm2[0]
    if sc.attitude == "sun_spinner":
        s_hat = env.sun_gcrs_km[0] / np.linalg.norm(env.sun_gcrs_km[0])
        perp = np.cross(s_hat, ra.normal(size=3))
        perp /= np.linalg.norm(perp)
        ang = math.radians(ra.uniform(*sc.sun_angle_deg))
        spin_axis = math.cos(ang) * s_hat + math.sin(ang) * perp
        q0 = dcm_to_quat(_basis_from_zx(spin_axis, ra.normal(size=3)))
        # spin_rpm is the sunlit rate: the momentum is I_sun w, a cold start spins faster
        w_spin = sc.spin_rpm * 2 * math.pi / 60.0 * sc.inertia_kgm2[2] / inertia0[2]
        phi = ra.uniform(0, 2 * math.pi)
        tan_n = math.tan(math.radians(sc.nutation_deg))  # angle between H and body z
        w0 = np.array([tan_n * inertia0[2] * w_spin / inertia0[0] * math.cos(phi),
                       tan_n * inertia0[2] * w_spin / inertia0[1] * math.sin(phi), w_spin])
    elif sc.attitude == "nadir":
        r0, v0 = env.r_gcrs_km[0], env.v_gcrs_km_s[0]
        hvec = np.cross(r0, v0)
        q_lvlh = dcm_to_quat(_basis_from_zx(r0, np.cross(hvec, r0)))  # z zenith, x along track, y orbit normal
        q0 = quat_positive(quat_multiply(q_lvlh, rotvec_to_quat(np.radians(ra.normal(0, sc.libration_deg, 3)))))
        n_orb = np.linalg.norm(hvec) / np.dot(r0, r0)
        w0 = (quat_rotate(quat_conj(q0), n_orb * hvec / np.linalg.norm(hvec))
              + ra.normal(0, math.radians(sc.libration_deg) * n_orb, 3))
    elif sc.attitude == "tumble":
        q0 = ra.normal(size=4)
        q0 = quat_positive(q0 / np.linalg.norm(q0))
        d = ra.normal(size=3)
        w0 = d / np.linalg.norm(d) * math.radians(ra.uniform(*sc.tumble_rate_deg_s))
    else:
        raise InputError(f"scenario {sc.name!r}: unknown attitude mode {sc.attitude!r}")
    return q0, w0


def _magnetometer(sc: Scenario, rm: np.random.Generator) -> sensors.MagnetometerTruth:
    mg = sc.mag
    scale = mg.nominal_gain_nT_per_unit * (1 + rm.normal(0, mg.scale_error_sigma, 3))
    gain = sensors.gain_matrix(scale, np.radians(rm.normal(0, mg.nonorth_sigma_deg, 3)))
    offset = rm.normal(0, mg.offset_sigma_nT, 3) / mg.nominal_gain_nT_per_unit
    off_temp = rm.normal(0, 1, 3) * mg.offset_temp_nT_per_C / mg.nominal_gain_nT_per_unit
    mis = rm.normal(size=3)
    q_sb = quat_positive(quat_multiply(np.asarray(mg.sensor_to_body_xyzw, float),
                                       rotvec_to_quat(mis / np.linalg.norm(mis) * math.radians(mg.misalignment_deg))))
    return sensors.MagnetometerTruth(gain, offset, off_temp, q_sb, mg.noise_nT, mg.quantum_units, sc.thermal.sensor_sun_C)


def _mission(sc: Scenario, rmi: np.random.Generator, mag: sensors.MagnetometerTruth, info: dict) -> Mission:
    """The user's mission file: nominal inertia and prior calibration, deliberately imperfect."""
    mg = sc.mag
    # each moment off by 0.5-1.5x the scenario's relative error, random sign (~1-2 %)
    rel = rmi.choice([-1.0, 1.0], 3) * rmi.uniform(0.5, 1.5, 3) * sc.inertia_error_sigma
    inertia_nom = [float(f"{v:.5g}") for v in np.asarray(sc.inertia_kgm2) * (1 + rel)]
    g_nom = mg.nominal_gain_nT_per_unit
    prior_off = np.round(mag.offset_units + rmi.normal(0, mg.prior_offset_error_nT, 3) / g_nom, 2)
    noise_nom = round(math.sqrt(mg.noise_nT**2 + (g_nom * mg.quantum_units) ** 2 / 12.0), 2)
    return Mission(
        name=sc.satellite_name, norad_id=sc.norad_id, principal_inertia_kgm2=tuple(inertia_nom), kind=sc.kind,
        magnetometer=Magnetometer(
            sensor_to_body_quat_xyzw=tuple(float(x) for x in mg.sensor_to_body_xyzw),
            gain_nT_per_unit=tuple(tuple(float(g_nom if i == j else 0.0) for j in range(3)) for i in range(3)),
            offset_units=tuple(float(x) for x in prior_off), noise_nT=noise_nom),
        sections={"simulation": {"scenario": sc.name, "seed": info["seed"], "start": info["start"],
                                 "duration_s": info["duration_s"], "rate_hz": info["rate_hz"],
                                 "recon_version": __version__,
                                 "note": "nominal inertia and prior calibration deliberately differ from the truth (truth.json)"}},
    )


def simulate(scenario: str | Scenario, seed: int = 1, start: str | int | None = None,
             duration_s: float | None = None, rate_hz: float | None = None) -> Simulation:
    """Simulate one pass of ``scenario`` (a name from :data:`recon.sim.scenarios.SCENARIOS`).

    ``start`` ISO UTC (default: the scenario's), ``duration_s`` and ``rate_hz`` (defaults: the
    scenario's). Deterministic: the same arguments give bit-identical arrays.
    """
    from ..sun import eclipse_transitions, shadow

    sc = get(scenario) if isinstance(scenario, str) else scenario
    seed = int(seed)
    if seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed}")
    if not sc.fac_amplitude_scale >= 0:
        raise InputError(f"scenario {sc.name!r}: fac_amplitude_scale must be >= 0 (0: no currents), "
                         f"got {sc.fac_amplitude_scale}")
    t0_ns, t_ns, dur, rate = _time_grid(sc, start, duration_s, rate_hz)
    t_s = (t_ns - t0_ns) / NS
    dt_out = 1.0 / rate
    ss = np.random.SeedSequence([seed, zlib.crc32(sc.name.encode())])
    rng = dict(zip(_STREAMS, (np.random.default_rng(c) for c in ss.spawn(len(_STREAMS)))))
    info: dict[str, Any] = {"scenario": sc.name, "seed": seed, "start": _iso(t0_ns), "duration_s": dur,
                            "rate_hz": rate, "n_samples": int(t_ns.size), "recon_version": __version__}

    orbit = _orbit(sc, rng, t0_ns, dur, t_ns, info)
    env = _environment(sc, rng, t0_ns, float(t_s[-1]), dur, orbit, info)

    # attitude: residual dipole direction first, then the initial state (stream order matters)
    ra = rng["attitude"]
    res_dir = ra.normal(size=3)
    torques = dynamics.TorqueParams(
        residual_dipole_Am2=tuple(sc.residual_dipole_Am2 * res_dir / np.linalg.norm(res_dir)),
        cp_offset_m=sc.cp_offset_m, drag_area_m2=sc.drag_area_m2)
    q0, w0 = _initial_state(sc, ra, env)
    n_sub = max(1, int(math.ceil(dt_out / sc.max_step_s - 1e-9)))
    att = dynamics.integrate(t_s, q0, w0, env.grid, torques, n_sub=n_sub)
    info["integration"] = {"method": "RK4 fixed step", "step_s": dt_out / n_sub, "n_sub": n_sub}

    # field at the output times: smooth part by cubic spline of the 1 s grid, FACs evaluated here
    b_smooth = CubicSpline(env.te_s, env.b_smooth_gcrs_nT, axis=0)(t_s)
    b_igrf = CubicSpline(env.te_s, env.b_igrf_gcrs_nT, axis=0)(t_s)
    z_out = _interp_rows(env.te_s, env.z_gcrs, t_s)
    z_out /= np.linalg.norm(z_out, axis=1, keepdims=True)
    r_gcrs = orbit.r_gcrs_km
    r_hat = r_gcrs / np.linalg.norm(r_gcrs, axis=1, keepdims=True)
    mlat = np.degrees(np.arcsin(np.clip(np.sum(r_hat * z_out, axis=1), -1, 1)))
    crossings = environment.draw_fac_crossings(rng["fac"], mlat, environment.FacModel())
    if sc.fac_amplitude_scale != 1.0:
        k = float(sc.fac_amplitude_scale)
        crossings = [replace(c, level_nT=c.level_nT * k, fine_amp_nT=c.fine_amp_nT * k) for c in crossings]
    fac = environment.fac_perturbation(mlat, r_hat, b_smooth, z_out, crossings)
    fac_mag = np.linalg.norm(fac, axis=1)
    disturbed = fac_mag > sc.fac_threshold_nT
    b_gcrs = b_smooth + fac
    b_body = quat_rotate(quat_conj(att.q_gcrs_from_body), b_gcrs)
    sun_out = _interp_rows(env.te_s, env.sun_gcrs_km, t_s)
    lit = shadow(r_gcrs, sun_out).fraction_lit
    eclipse = lit < 1.0

    info["fac_crossings"] = [{"start": _iso(t_ns[c.start_index]), "stop": _iso(t_ns[c.stop_index - 1]),
                              "peak_nT": float(fac_mag[c.start_index:c.stop_index].max())} for c in crossings]
    info["fac_threshold_nT"] = sc.fac_threshold_nT
    info["disturbed_fraction"] = float(disturbed.mean())
    info["eclipse_transitions"] = [{"time": _iso(tr.t_ns), "kind": tr.kind} for tr in eclipse_transitions(t_ns, eclipse)]
    spin = att.w_body_rad_s[:, 2] * 60 / (2 * math.pi)
    info["spin_rpm_first_last"] = [float(spin[0]), float(spin[-1])]
    info["spin_inertia_first_last_kgm2"] = [float(att.inertia_kgm2[0, 2]), float(att.inertia_kgm2[-1, 2])]

    # sensors
    th = sc.thermal
    temp = th.sensor_eclipse_C + (th.sensor_sun_C - th.sensor_eclipse_C) * sensors.first_order_lag(lit, dt_out, th.sensor_tau_s)
    mag = _magnetometer(sc, rng["mag"])
    mag_raw = sensors.magnetometer_raw(b_body, mag, rng["mag"], temp if sc.mag.offset_temp_nT_per_C else None)
    temp_tm = None
    if sc.write_temperature:
        temp_tm = np.round((temp + rng["thermal"].normal(0, th.sensor_noise_C, temp.shape)) * 10) / 10  # 0.1 degC
    gyro = gyro_bias = None
    if sc.gyro is not None:
        gs, rg = sc.gyro, rng["gyro"]
        b0 = rg.choice([-1.0, 1.0], 3) * math.radians(gs.bias_deg_s) * rg.uniform(0.5, 1.5, 3)
        gyro, gyro_bias = sensors.gyro_measurement(att.w_body_rad_s, dt_out, rg, b0, math.radians(gs.arw_deg_s_rt_hz),
                                                   math.radians(gs.bias_rw_deg_s2_rt_hz))
    sun_meas = None
    if sc.sun_sensor is not None:
        s_rel = sun_out - r_gcrs
        s_body = quat_rotate(quat_conj(att.q_gcrs_from_body), s_rel / np.linalg.norm(s_rel, axis=1, keepdims=True))
        ssp = sc.sun_sensor
        sun_meas = sensors.sun_sensor(s_body, lit, np.array(ssp.boresights_body, float), ssp.half_fov_deg, ssp.noise_deg, rng["sun"])
    dipole = None
    if sc.torquer_max_Am2 > 0:  # exactly what the dynamics held over each grid step
        k = np.clip(np.floor(t_s / ENV_STEP_S + 1e-9).astype(int), 0, env.te_s.size - 1)
        dipole = env.grid.dipole_cmd_body_Am2[k]

    return Simulation(
        scenario=sc, seed=seed, t_ns=t_ns, mag_raw=mag_raw, gyro_rad_s=gyro, sun_body=sun_meas, dipole_Am2=dipole,
        mag_temp_C=temp_tm, q_gcrs_from_body=att.q_gcrs_from_body, w_body_rad_s=att.w_body_rad_s,
        inertia_kgm2=att.inertia_kgm2, h_gcrs_Nms=quat_rotate(att.q_gcrs_from_body, att.h_body_Nms),
        b_body_nT=b_body, b_gcrs_nT=b_gcrs, b_igrf_gcrs_nT=b_igrf, fac_gcrs_nT=fac, fac_nT=fac_mag,
        disturbed=disturbed, eclipse=eclipse, fraction_lit=lit, r_gcrs_km=r_gcrs, v_gcrs_km_s=orbit.v_gcrs_km_s,
        mag_lat_deg=mlat, dst_nT=np.interp(t_s, env.te_s, env.dst_nT), sensor_temp_C=temp, gyro_bias_rad_s=gyro_bias,
        mag_truth=mag, mission=_mission(sc, rng["mission"], mag, info), tle_text=orbit.user_tle,
        truth_tle_text=orbit.truth_tle, info=info,
    )


def truth_calibration(sim: Simulation) -> dict[str, Any]:
    """The true calibration and spacecraft parameters as a JSON-able dict (``truth.json``)."""
    m = sim.mag_truth
    sc = sim.scenario
    return {
        "gain_nT_per_unit": m.gain.tolist(),
        "offset_units": m.offset_units.tolist(),
        "offset_temp_units_per_C": m.offset_temp_units_per_C.tolist(),
        "offset_reference_temp_C": m.t_ref_C,
        "sensor_to_body_quat_xyzw": m.sensor_to_body.tolist(),
        "noise_nT": m.noise_nT,
        "quantum_units": m.quantum_units,
        "calibration_model": "b_sensor_nT = gain @ (raw - (offset + offset_temp * (T - T_ref))); R(q_sb).apply(v_sensor) = v_body",
        "principal_inertia_sunlit_kgm2": list(sc.inertia_kgm2),
        "spin_inertia_eclipse_kgm2": sc.eclipse_spin_inertia_kgm2,
        "truth_tle": sim.truth_tle_text,
        **sim.info,
    }
