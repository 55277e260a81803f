"""Truth simulator: dynamics accuracy, environment, sensors, scenario files and conventions.

Stated integration error (RK4, fixed step, the scenario steps): torque-free rotational energy
and |H| drift below 1e-11 relative over the scenario length, the inertial momentum vector
below 1e-10 relative, and the attitude within 1e-7 rad of scipy's DOP853 (rtol 1e-13) after
200 s of a 10 rpm spin.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from recon.sim import dynamics as dyn
from recon.sim import environment as env_mod
from recon.sim import sensors

FREJA_I = (118.0, 131.0, 159.679)


def _inertial_h(att):
    return Rotation.from_quat(att.q_gcrs_from_body).apply(att.h_body_Nms)


# ------------------------------------------------------------------------------------------
# dynamics
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "inertia, w0, t_end_s, step_s",
    [
        (FREJA_I, (0.05, 0.03, 1.04), 1800.0, 1 / 64),            # freja: 10 rpm, 3 deg nutation
        ((1.2, 1.6, 2.1), np.radians([2.0, -1.5, 1.0]), 5400.0, 0.25),  # tumble: intermediate axis involved
        ((181.25, 181.78, 1.28), (1e-3, 2e-3, 3e-3), 23800.0, 1.0),      # orsted inertia
    ],
)
def test_torque_free_energy_and_momentum_conserved(inertia, w0, t_end_s, step_s):
    env = dyn.constant_environment(inertia, t_end_s)
    t = np.arange(0.0, t_end_s + 1e-9, step_s)
    att = dyn.integrate(t, [0, 0, 0, 1.0], w0, env, dyn.TorqueParams(gravity_gradient=False))
    e = dyn.energy_J(att.w_body_rad_s, att.inertia_kgm2)
    h = _inertial_h(att)
    assert np.max(np.abs(e / e[0] - 1)) < 1e-11
    assert np.max(np.abs(np.linalg.norm(h, axis=1) / np.linalg.norm(h[0]) - 1)) < 1e-11
    assert np.max(np.linalg.norm(h - h[0], axis=1)) / np.linalg.norm(h[0]) < 1e-10


@settings(max_examples=15, deadline=None)
@given(w=st.tuples(*[st.floats(-0.3, 0.3) for _ in range(3)]).filter(lambda v: np.linalg.norm(v) > 1e-3),
       q=st.tuples(*[st.floats(-1, 1) for _ in range(4)]).filter(lambda v: np.linalg.norm(v) > 0.1))
def test_torque_free_conservation_property(w, q):
    q = np.array(q) / np.linalg.norm(q)
    env = dyn.constant_environment((1.2, 1.6, 2.1), 300.0)
    # |w| up to 0.5 rad/s with 0.05 s steps: RK4 global error ~ (|w| h)^4 per unit time; measured up to
    # 1e-11 (energy) and 1.1e-9 (momentum direction, near the intermediate axis); a wrong torque-free
    # term would drift by > 1e-4
    t = np.arange(0.0, 300.0 + 1e-9, 0.05)
    att = dyn.integrate(t, q, w, env, dyn.TorqueParams(gravity_gradient=False))
    e = dyn.energy_J(att.w_body_rad_s, att.inertia_kgm2)
    h = _inertial_h(att)
    assert np.max(np.abs(e / e[0] - 1)) < 1e-10
    assert np.max(np.linalg.norm(h - h[0], axis=1)) / np.linalg.norm(h[0]) < 5e-9
    assert abs(np.linalg.norm(att.q_gcrs_from_body[-1]) - 1) < 1e-12


def test_rk4_matches_dop853_reference():
    inertia, w0 = FREJA_I, np.array([0.05, 0.03, 1.04])
    env = dyn.constant_environment(inertia, 200.0)
    t = np.arange(0.0, 200.0 + 1e-9, 1 / 64)
    att = dyn.integrate(t, [0, 0, 0, 1.0], w0, env, dyn.TorqueParams(gravity_gradient=False))
    par = dyn.TorqueParams(gravity_gradient=False)
    sol = solve_ivp(lambda tt, y: dyn.deriv_reference(tt, y, env, par), (0, 200.0),
                    np.r_[0, 0, 0, 1.0, np.array(inertia) * w0], method="DOP853", rtol=1e-13, atol=1e-13,
                    t_eval=t[::64])
    q = sol.y[:4].T / np.linalg.norm(sol.y[:4].T, axis=1, keepdims=True)
    ang = (Rotation.from_quat(q).inv() * Rotation.from_quat(att.q_gcrs_from_body[::64])).magnitude()
    assert ang.max() < 1e-7  # rad


def test_momentum_conserved_through_inertia_change():
    """Freja: I_z 159.679 -> 153.43 kg m^2 (thesis table 7.3) with no torque: H constant in
    inertial space, spin rate up by the inertia ratio (9.94 -> 10.345 rpm), energy up."""
    t_end = 1200.0
    n = int(t_end) + 1
    grid_t = np.arange(n, dtype=float)
    cold = sensors.first_order_lag(sensors.first_order_lag((grid_t > 300).astype(float), 1.0, 90.0), 1.0, 90.0)
    inertia = np.tile(FREJA_I, (n, 1))
    inertia[:, 2] = 159.679 + (153.43 - 159.679) * cold
    env = dyn.constant_environment(FREJA_I, t_end, dt_s=1.0)
    env = dyn.EnvironmentGrid(0.0, 1.0, env.r_gcrs_km, env.v_rel_gcrs_m_s, env.b_gcrs_nT, env.rho_kg_m3,
                              inertia, env.dipole_cmd_body_Am2)
    w_spin = 9.94 * 2 * math.pi / 60
    t = np.arange(0.0, t_end + 1e-9, 1 / 32)
    att = dyn.integrate(t, [0, 0, 0, 1.0], (0.002, -0.001, w_spin), env, dyn.TorqueParams(gravity_gradient=False), n_sub=2)
    h = _inertial_h(att)
    assert np.max(np.linalg.norm(h - h[0], axis=1)) / np.linalg.norm(h[0]) < 1e-10
    assert att.inertia_kgm2[-1, 2] == pytest.approx(153.43, abs=0.01)
    spin_rpm = att.w_body_rad_s[:, 2] * 60 / (2 * math.pi)
    assert spin_rpm[-1] == pytest.approx(9.94 * 159.679 / att.inertia_kgm2[-1, 2], rel=1e-5)
    e = dyn.energy_J(att.w_body_rad_s, att.inertia_kgm2)
    assert e[-1] / e[0] == pytest.approx(159.679 / att.inertia_kgm2[-1, 2], rel=1e-4)


def _random_env(rng, n=50):
    t = np.arange(n, dtype=float)
    ang = 1.1e-3 * t
    r = 7000.0 * np.column_stack([np.cos(ang), np.sin(ang) * 0.5, np.sin(ang) * 0.866])
    v = np.gradient(r, axis=0) * 1e3
    b = rng.normal(0, 30000, (n, 3))
    inertia = np.tile((118.0, 131.0, 159.7), (n, 1)) + rng.uniform(0, 1, (n, 1)) * [0, 0, -5]
    dip = np.repeat(rng.normal(0, 50, (n // 10 + 1, 3)), 10, axis=0)[:n]
    return dyn.EnvironmentGrid(0.0, 1.0, r, v, b, np.full(n, 1e-12), inertia, dip)


def test_compiled_matches_reference_with_all_torques():
    rng = np.random.default_rng(5)
    env = _random_env(rng)
    par = dyn.TorqueParams((0.3, -0.2, 0.5), (0.05, 0.02, 0.1), 1.5, 2.2, True)
    t = np.arange(0.0, 40.0, 0.25)
    q0 = Rotation.random(random_state=3).as_quat()
    a = dyn.integrate(t, q0, (0.02, -0.01, 1.0), env, par, n_sub=3)
    b = dyn.integrate_reference(t, q0, (0.02, -0.01, 1.0), env, par, n_sub=3)
    assert np.max(np.abs(a.q_gcrs_from_body - b.q_gcrs_from_body)) < 1e-12
    assert np.max(np.abs(a.w_body_rad_s - b.w_body_rad_s)) < 1e-12
    assert np.max(np.abs(a.torque_body_Nm)) > 1e-4  # torques are really acting


def test_torque_values_independent():
    """Each torque against a hand computation (Wertz 1978 eq. 17-43 for gravity gradient)."""
    r_km = 7000.0
    inertia = np.array([100.0, 200.0, 300.0])
    theta = math.radians(30.0)
    # body rotated about x by theta: the nadir direction in body is (0, -sin, cos)-like
    q = Rotation.from_rotvec([theta, 0, 0]).as_quat()
    env = dyn.constant_environment(inertia, 10.0, r_gcrs_km=(0, 0, r_km), b_gcrs_nT=(0, 0, 0))
    att = dyn.integrate(np.array([0.0, 1e-6]), q, (0, 0, 0), env, dyn.TorqueParams())
    n_body = Rotation.from_quat(q).inv().apply([0, 0, 1.0])
    k = 3 * 3.986004418e14 / (r_km * 1e3) ** 3
    expect_x = k * (inertia[2] - inertia[1]) * n_body[1] * n_body[2]
    assert att.torque_body_Nm[0, 0] == pytest.approx(expect_x, rel=1e-12)
    assert abs(expect_x) == pytest.approx(k * 100.0 * math.sin(theta) * math.cos(theta), rel=1e-12)
    # magnetic: m = 2 A m^2 along x, B = 30000 nT along y -> tau = 6e-5 N m along z
    env = dyn.constant_environment(inertia, 10.0, b_gcrs_nT=(0, 30000.0, 0))
    att = dyn.integrate(np.array([0.0, 1e-6]), [0, 0, 0, 1.0], (0, 0, 0), env,
                        dyn.TorqueParams(residual_dipole_Am2=(2.0, 0, 0), gravity_gradient=False))
    np.testing.assert_allclose(att.torque_body_Nm[0], [0, 0, 6e-5], atol=1e-18)
    # drag: rho 1e-12, v = 7500 m/s along x, Cd 2, A 1 -> F = -56.25e-6 N x; cp (0, 0, 0.1) -> tau_y = -5.625e-6
    e0 = dyn.constant_environment(inertia, 10.0)
    e1 = dyn.EnvironmentGrid(0.0, 10.0, e0.r_gcrs_km, np.tile([7500.0, 0, 0], (2, 1)), e0.b_gcrs_nT,
                             np.full(2, 1e-12), e0.inertia_kgm2, e0.dipole_cmd_body_Am2)
    att = dyn.integrate(np.array([0.0, 1e-6]), [0, 0, 0, 1.0], (0, 0, 0), e1,
                        dyn.TorqueParams(cp_offset_m=(0, 0, 0.1), drag_area_m2=1.0, drag_cd=2.0, gravity_gradient=False))
    np.testing.assert_allclose(att.torque_body_Nm[0], [0, -5.625e-6, 0], rtol=1e-12, atol=1e-20)


# ------------------------------------------------------------------------------------------
# environment
# ------------------------------------------------------------------------------------------


def test_own_synthesis_matches_recon_field_with_igrf_coefficients():
    from recon.field import coefficients_at, decimal_year, igrf_itrs

    rng = np.random.default_rng(2)
    r = rng.normal(size=(400, 3))
    r *= (6371.2 + rng.uniform(300, 2000, (400, 1))) / np.linalg.norm(r, axis=1, keepdims=True)
    t = np.full(400, np.datetime64("2024-03-20T00:00:00", "ns").astype(np.int64))
    g, h = coefficients_at(float(decimal_year(t[:1])[0]))
    np.testing.assert_allclose(env_mod.sh_field_itrs(g, h, r), igrf_itrs(t, r), atol=1e-6)  # nT


def test_internal_perturbation_spectrum():
    """Crustal part: mean Lowes-Mauersberger power ~ 30 nT^2 per degree (Langel & Estes 1982)."""
    rng = np.random.default_rng(7)
    model = env_mod.InternalPerturbation()
    rn = np.array([env_mod.lowes_spectrum_nT2(*model.draw(rng)) for _ in range(40)])
    assert np.mean(rn[:, 14:26]) == pytest.approx(30.0, rel=0.1)
    assert np.all(rn[:, 0] == 0)
    # core perturbation of degree 1: 3 coefficients of 3 nT -> R_1 = 2 * 27 = 54 nT^2 expected
    assert np.mean(rn[:, 1]) == pytest.approx(54.0, rel=0.35)


def test_density_table_values():
    # Vallado (2013) table 8-4 base values
    assert env_mod.exponential_density_kg_m3(500.0)[0] == pytest.approx(6.967e-13)
    assert env_mod.exponential_density_kg_m3(650.0)[0] == pytest.approx(1.454e-13 * math.exp(-50 / 71.835))


def test_gauss_markov_std():
    rng = np.random.default_rng(3)
    y = env_mod.gauss_markov2(rng, 400_000, 1.0, 3.0, 50.0, 300.0)
    assert np.std(y) == pytest.approx(3.0, rel=0.05)


# ------------------------------------------------------------------------------------------
# sensors
# ------------------------------------------------------------------------------------------


def test_gain_matrix_and_inverse_model():
    g = sensors.gain_matrix(np.array([2.0, 2.1, 1.9]), np.zeros(3))
    np.testing.assert_allclose(g, np.diag([2.0, 2.1, 1.9]), atol=1e-15)
    g = sensors.gain_matrix(np.array([2.0, 2.0, 2.0]), np.radians([0.3, -0.2, 0.4]))
    assert np.allclose(np.triu(g, 1), 0)  # coil x defines sensor x, coil y in the xy plane
    rng = np.random.default_rng(1)
    b = rng.normal(0, 30000, (20000, 3))
    q_sb = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_quat()
    mag = sensors.MagnetometerTruth(g, np.array([10.0, -5.0, 3.0]), np.zeros(3), q_sb, 1.5, 1.0)
    raw = sensors.magnetometer_raw(b, mag, rng)
    assert np.all(raw == np.round(raw))  # whole counts
    res = sensors.calibrate_raw(raw, g, mag.offset_units, q_sb) - b
    expect = math.sqrt(1.5**2 + 2.0**2 / 12)  # white noise + quantisation of 2 nT counts
    assert np.sqrt(np.mean(res**2)) == pytest.approx(expect, rel=0.05)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_fac_perpendicular_property(seed):
    """For any main field and position the FAC perturbation has no component along B."""
    rng = np.random.default_rng(seed)
    n = 400
    lat = np.linspace(55.0, 80.0, n) * rng.choice([-1, 1])
    r_hat = rng.normal(size=(n, 3))
    r_hat /= np.linalg.norm(r_hat, axis=1, keepdims=True)
    b = rng.normal(0, 30000, (n, 3))
    z = rng.normal(size=3)
    z /= np.linalg.norm(z)
    cross = env_mod.draw_fac_crossings(rng, lat, env_mod.FacModel())
    fac = env_mod.fac_perturbation(lat, r_hat, b, z, cross)
    u = b / np.linalg.norm(b, axis=1, keepdims=True)
    assert np.max(np.abs(np.sum(fac * u, axis=1))) < 1e-9
    assert len(cross) == 1 and np.max(np.linalg.norm(fac, axis=1)) > 30.0  # nT (min 78 over 5000 seeds)


def test_bad_inputs_raise_typed_errors():
    from recon.errors import InputError
    from recon.sim import simulate

    with pytest.raises(InputError, match="unknown scenario 'fraja'; choose one of: freja"):
        simulate("fraja")
    with pytest.raises(InputError, match="rate_hz"):
        simulate("orsted", rate_hz=500.0)
    with pytest.raises(InputError, match="ISO 8601"):
        simulate("tumble", start="2024-13-45")
    with pytest.raises(InputError, match="seed"):
        simulate("tumble", seed=-1)
    with pytest.raises(InputError, match="strictly increasing"):
        dyn.integrate(np.array([0.0, 0.0]), [0, 0, 0, 1.0], (0, 0, 0), dyn.constant_environment((1, 1, 1), 1.0), dyn.TorqueParams())
    with pytest.raises(InputError, match="unit quaternion"):
        dyn.integrate(np.array([0.0, 1.0]), [0, 0, 0, 2.0], (0, 0, 0), dyn.constant_environment((1, 1, 1), 1.0), dyn.TorqueParams())
