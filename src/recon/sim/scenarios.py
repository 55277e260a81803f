"""Scenario definitions: every number a simulated pass is made from, documented in
``docs/scenarios.md``. A scenario is a frozen :class:`Scenario`; :func:`get` returns it by name.

Random parts (attitude phase, field perturbations, FAC sheets, sensor errors, element-set
errors, the orbit phase) are drawn in :mod:`recon.sim.truth` from the seed, so a scenario plus
a seed reproduces a pass bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from ..errors import InputError


@dataclass(frozen=True)
class OrbitSpec:
    """Mean orbit: perigee/apogee altitude (km above 6378.137 km), inclination (deg).

    ``geometry``: "freja" searches RAAN and mean anomaly so that the pass crosses an eclipse
    transition and the auroral oval; "random" draws them from the seed.
    """

    perigee_km: float
    apogee_km: float
    inclination_deg: float
    bstar: float = 2.0e-5
    geometry: str = "random"
    element_age_days: float = 0.4          # epoch of both element sets before the pass start
    tle_along_track_km: float = 1.0        # user's set error scale, along track (1-2x, random sign)
    tle_cross_track_km: float = 0.5        # ... cross track (inclination and RAAN)
    tle_mean_motion_sigma: float = 2.0e-6  # rev/day error of the user's mean motion


@dataclass(frozen=True)
class MagSpec:
    """Magnetometer truth statistics and the nominal (prior) model written to mission.toml."""

    nominal_gain_nT_per_unit: float
    noise_nT: float
    scale_error_sigma: float = 0.015          # 1-sigma relative scale error per axis
    nonorth_sigma_deg: float = 0.3            # 1-sigma non-orthogonality angles
    offset_sigma_nT: float = 30.0             # true offsets, nT equivalent
    prior_offset_error_nT: float = 8.0        # prior offset minus truth, 1-sigma, nT equivalent
    offset_temp_nT_per_C: float = 0.0         # temperature drift of the offsets
    sensor_to_body_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    misalignment_deg: float = 0.0             # truth mounting minus nominal (unobservable alone)
    quantum_units: float = 1.0


@dataclass(frozen=True)
class GyroSpec:
    bias_deg_s: float = 0.01
    arw_deg_s_rt_hz: float = 0.005
    bias_rw_deg_s2_rt_hz: float = 1.0e-5


@dataclass(frozen=True)
class SunSensorSpec:
    boresights_body: tuple[tuple[float, float, float], ...] = (
        (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))
    half_fov_deg: float = 60.0
    noise_deg: float = 0.5


@dataclass(frozen=True)
class ThermalSpec:
    """First-order thermal responses to the lit fraction. Boom inertia: two cascaded lags."""

    boom_tau_s: float = 90.0
    sensor_tau_s: float = 400.0
    sensor_sun_C: float = 20.0
    sensor_eclipse_C: float = -5.0
    sensor_noise_C: float = 0.05


@dataclass(frozen=True)
class Scenario:
    """Everything that defines a simulated pass except the seed and the time span."""

    name: str
    summary: str
    satellite_name: str
    norad_id: int
    kind: str                                       # mission.toml spacecraft.kind
    orbit: OrbitSpec
    inertia_kgm2: tuple[float, float, float]        # principal moments (sunlit)
    eclipse_spin_inertia_kgm2: float | None         # body-z moment when cold (None: constant)
    attitude: str                                   # "sun_spinner" | "nadir" | "tumble"
    spin_rpm: float = 0.0
    sun_angle_deg: tuple[float, float] = (5.0, 25.0)  # spin axis from the Sun, uniform range
    nutation_deg: float = 0.2
    libration_deg: float = 3.0
    tumble_rate_deg_s: tuple[float, float] = (1.0, 3.0)
    residual_dipole_Am2: float = 0.5                # magnitude of a random-direction dipole
    cp_offset_m: tuple[float, float, float] = (0.02, -0.01, 0.08)
    drag_area_m2: float = 1.0
    torquer_max_Am2: float = 0.0                    # >0: open-loop pulses, written as dipole_x/y/z
    torquer_pulses: int = 0
    torquer_pulse_s: float = 120.0
    mag: MagSpec = field(default_factory=lambda: MagSpec(2.0, 1.5))
    gyro: GyroSpec | None = None
    sun_sensor: SunSensorSpec | None = None
    thermal: ThermalSpec = field(default_factory=ThermalSpec)
    write_temperature: bool = True
    inertia_error_sigma: float = 0.013              # mission.toml inertia error scale (x0.5-1.5)
    default_duration_s: float = 1200.0
    default_rate_hz: float = 32.0
    rate_range_hz: tuple[float, float] = (0.1, 256.0)
    max_step_s: float = 0.05                        # RK4 step bound
    default_start: str = "2024-03-20T04:00:00Z"
    fac_threshold_nT: float = 5.0                   # truth 'disturbed' = |dB_FAC| above this
    fac_amplitude_scale: float = 1.0                # scale of the drawn FAC sheets (0: no currents; the
                                                    # draws, and so every other stream, stay the same)
    ring_current_nT: tuple[float, float] = (-40.0, -20.0)
    model_error_sigma_nT: float = 3.0
    model_error_tau_s: float = 300.0
    model_error_period_s: float = 1200.0
    internal_core_sigma_nT: float = 3.0             # environment.InternalPerturbation: IGRF's own error ...
    internal_crustal_Rn_nT2: float = 30.0           # ... and the crustal field beyond degree 13


FREJA = Scenario(
    name="freja",
    summary="Freja-like 10 rpm Sun-oriented spinner, 596 x 1764 km 63 deg, auroral oval + eclipse, 16-128 Hz",
    satellite_name="FREJA",
    norad_id=22161,
    kind="spinner",
    orbit=OrbitSpec(596.0, 1764.0, 63.0, geometry="freja"),
    inertia_kgm2=(118.0, 131.0, 159.679),
    eclipse_spin_inertia_kgm2=153.43,
    attitude="sun_spinner",
    spin_rpm=9.94,
    residual_dipole_Am2=0.5,
    drag_area_m2=1.5,
    mag=MagSpec(nominal_gain_nT_per_unit=2.0, noise_nT=1.5, offset_temp_nT_per_C=0.1),
    default_duration_s=1800.0,
    default_rate_hz=32.0,
    rate_range_hz=(1.0, 256.0),
    max_step_s=0.02,
    default_start="2024-03-20T00:00:00Z",
)

ORSTED = Scenario(
    name="orsted",
    summary="Orsted-like gravity-gradient nadir pointer, 8 m boom along body z, libration, 1 Hz, 4 orbits",
    satellite_name="ORSTED",
    norad_id=25635,
    kind="gravity_gradient",
    orbit=OrbitSpec(650.0, 850.0, 96.5),
    inertia_kgm2=(181.25, 181.78, 1.28),
    eclipse_spin_inertia_kgm2=None,
    attitude="nadir",
    libration_deg=3.0,
    residual_dipole_Am2=0.3,
    cp_offset_m=(0.0, 0.0, 1.5),
    drag_area_m2=0.6,
    mag=MagSpec(nominal_gain_nT_per_unit=1.0, noise_nT=1.0, offset_temp_nT_per_C=0.05),
    default_duration_s=4 * 5950.0,
    default_rate_hz=1.0,
    rate_range_hz=(0.05, 16.0),
    max_step_s=1.0,
    default_start="2024-03-20T00:00:00Z",
)

TUMBLE = Scenario(
    name="tumble",
    summary="slowly tumbling 30 kg microsatellite (1-3 deg/s), magnetometer only, no prior attitude, 2 Hz",
    satellite_name="TUMBLESAT",
    norad_id=99001,
    kind="free",
    orbit=OrbitSpec(500.0, 520.0, 97.4),
    inertia_kgm2=(1.2, 1.6, 2.1),
    eclipse_spin_inertia_kgm2=None,
    attitude="tumble",
    tumble_rate_deg_s=(1.0, 3.0),
    residual_dipole_Am2=0.05,
    cp_offset_m=(0.03, 0.02, -0.02),
    drag_area_m2=0.3,
    mag=MagSpec(nominal_gain_nT_per_unit=5.0, noise_nT=5.0, sensor_to_body_xyzw=(0.0, 0.3826834323650898, 0.0, 0.9238795325112867)),
    default_duration_s=5400.0,
    default_rate_hz=2.0,
    rate_range_hz=(0.1, 64.0),
    max_step_s=0.25,
    default_start="2024-03-20T06:00:00Z",
)

CUBESAT = Scenario(
    name="cubesat",
    summary="3U CubeSat with gyro (bias 0.01 deg/s), six Sun-sensor heads, magnetometer, torquer pulses, 10 Hz",
    satellite_name="CUBESAT",
    norad_id=99002,
    kind="free",
    orbit=OrbitSpec(415.0, 425.0, 51.6),
    inertia_kgm2=(0.033, 0.034, 0.008),
    eclipse_spin_inertia_kgm2=None,
    attitude="tumble",
    tumble_rate_deg_s=(1.0, 4.0),
    residual_dipole_Am2=0.003,
    cp_offset_m=(0.002, 0.001, 0.02),
    drag_area_m2=0.03,
    torquer_max_Am2=0.1,
    torquer_pulses=4,
    torquer_pulse_s=120.0,
    mag=MagSpec(nominal_gain_nT_per_unit=7.5, noise_nT=15.0, offset_sigma_nT=60.0,
                sensor_to_body_xyzw=(0.0, 0.0, 0.7071067811865476, 0.7071067811865476)),
    gyro=GyroSpec(),
    sun_sensor=SunSensorSpec(),
    default_duration_s=3600.0,
    default_rate_hz=10.0,
    rate_range_hz=(0.5, 200.0),
    max_step_s=0.1,
    default_start="2024-03-20T08:00:00Z",
)

SCENARIOS: dict[str, Scenario] = {s.name: s for s in (FREJA, ORSTED, TUMBLE, CUBESAT)}


def get(name: str) -> Scenario:
    """The scenario called ``name``; :class:`InputError` listing the known ones otherwise."""
    try:
        return SCENARIOS[name]
    except KeyError:
        raise InputError(f"unknown scenario {name!r}; choose one of: {', '.join(SCENARIOS)}") from None


def with_overrides(s: Scenario, **kw) -> Scenario:
    """A copy with fields replaced (e.g. for tests: ``residual_dipole_Am2=0``)."""
    return replace(s, **kw)
