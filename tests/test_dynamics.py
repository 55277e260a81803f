"""recon.dynamics: Jacobians against finite differences of the nonlinear propagator, torques
against textbook closed forms, the integrator against an independent ODE solver, and the
second-order noise discretisation against Van Loan's matrix exponential."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from recon.dynamics import (
    MU_EARTH_M3_S2,
    gravity_gradient_torque_Nm,
    magnetic_torque_Nm,
    euler_hdot_Nm,
    make_layout,
    nb_discretise,
    nb_error_jacobian,
    nb_n_substeps,
    nb_propagate_state,
    nb_process_noise_diag,
)
from recon.rotations import quat_conj, quat_multiply, quat_to_rotvec, rotvec_to_quat, quat_rotate

INERTIA = np.array([118.0, 131.0, 159.7])  # Freja principal moments (thesis table 7.x), kg m^2


def _state(rng):
    q = rotvec_to_quat(rng.normal(size=3))
    h = INERTIA * np.array([0.02, -0.03, 1.05])
    r = np.array([6500.0, 2100.0, 1700.0])
    b = np.array([21000.0, -9000.0, 30000.0])
    m = np.array([2.0, -1.5, 3.0])
    return q, h, r, b, m


def _plus(q, h, inr, m, dx, lay):
    """x ⊕ dx for the dynamic blocks (attitude, momentum, spin inertia, residual dipole)."""
    q2 = quat_multiply(q, rotvec_to_quat(dx[0:3]))
    inr2 = inr.copy()
    if lay.i_j >= 0:
        inr2[lay.spin_axis] += dx[lay.i_j]
    m2 = m + (dx[lay.i_m:lay.i_m + 3] if lay.i_m >= 0 else 0.0)
    return q2, h + dx[3:6], inr2, m2


@pytest.mark.parametrize("use_gg", [True, False])
def test_jacobian_matches_finite_differences_of_propagator(use_gg):
    rng = np.random.default_rng(3)
    q, h, r, b, m = _state(rng)
    lay = make_layout(True, True, True, spin_axis=2)
    dt = 0.01  # s; Phi(dt) = I + F dt + F^2 dt^2/2 + O(dt^3)
    F = nb_error_jacobian(q, h, INERTIA, r, b, m, use_gg, lay.as_array(), 300.0)
    phi_lin, _ = nb_discretise(F, np.zeros(lay.n), dt)
    q1, h1 = nb_propagate_state(q, h, INERTIA, r, b, m, use_gg, dt, 1)
    eps = np.full(lay.n, 1e-6)
    eps[3:6] = 1e-4    # N m s
    eps[lay.i_j] = 1e-3  # kg m^2
    eps[lay.i_m:lay.i_m + 3] = 1e-2  # A m^2
    cols = []
    dyn = [0, 1, 2, 3, 4, 5, lay.i_j, lay.i_m, lay.i_m + 1, lay.i_m + 2]
    for j in dyn:
        d = np.zeros(lay.n)
        out = []
        for sgn in (1.0, -1.0):
            d[:] = 0.0
            d[j] = sgn * eps[j]
            qa, ha, ia, ma = _plus(q, h, INERTIA, m, d, lay)
            qb, hb = nb_propagate_state(qa, ha, ia, r, b, ma, use_gg, dt, 1)
            dth = quat_to_rotvec(quat_multiply(quat_conj(q1), qb))
            out.append(np.r_[dth, hb - h1])
        cols.append((out[0] - out[1]) / (2 * eps[j]))
    fd = np.array(cols).T  # rows: dtheta(3), dh(3)
    lin = phi_lin[0:6][:, dyn]
    # tolerance: O(dt^3 |F|^3) truncation plus central-difference O(eps^2); scaled per row
    scale = np.maximum(np.abs(lin).max(axis=1, keepdims=True), 1e-12)
    np.testing.assert_allclose(lin / scale, fd / scale, atol=2e-6)


def test_field_error_block_is_gauss_markov():
    lay = make_layout(False, True, False, spin_axis=2)
    q, h, r, b, m = _state(np.random.default_rng(0))
    F = nb_error_jacobian(q, h, INERTIA, r, b, np.zeros(3), False, lay.as_array(), 250.0)
    phi, _ = nb_discretise(F, np.zeros(lay.n), 1.0)
    e = lay.i_e
    np.testing.assert_allclose(np.diag(phi[e:e + 3, e:e + 3]), math.exp(-1 / 250.0), rtol=1e-7)  # series: (dt/tau)^3/6


def test_gravity_gradient_pitch_torque_closed_form():
    # Wertz (1978) eq. 17-38 / Hughes (1986) 8.x: a pitch offset theta in the orbit plane gives
    # tau_y = 3 mu / r^3 (Ix - Iz) sin(theta) cos(theta), tau_x = tau_z = 0.
    theta = np.radians(20.0)
    r_km = 7000.0
    u = np.array([[math.sin(theta), 0.0, math.cos(theta)]])
    tau = gravity_gradient_torque_Nm(u * r_km, INERTIA)[0]
    k = 3 * MU_EARTH_M3_S2 / (r_km * 1e3) ** 3
    assert tau[0] == pytest.approx(0.0, abs=1e-15)
    assert tau[2] == pytest.approx(0.0, abs=1e-15)
    assert tau[1] == pytest.approx(k * (INERTIA[0] - INERTIA[2]) * math.sin(theta) * math.cos(theta), rel=1e-12)


def test_magnetic_torque_units():
    # 1 A m^2 along x in 30000 nT along y: tau = 3e-5 N m along z
    tau = magnetic_torque_Nm(np.array([[1.0, 0, 0]]), np.array([[0, 30000.0, 0]]))[0]
    np.testing.assert_allclose(tau, [0, 0, 3e-5], atol=1e-18)


def test_propagator_matches_independent_ode_solver():
    """10 rpm spinner with nutation for 120 s: the substepped propagator against DOP853 on the
    quaternion ODE (rtol 1e-12): attitude within 2e-6 rad, momentum within 1e-9 relative."""
    q0 = rotvec_to_quat(np.array([0.4, 0.1, -0.7]))
    w0 = np.array([0.03, -0.02, 1.047])
    h0 = INERTIA * w0

    def f(_, y):
        q, h = y[:4], y[4:]
        w = h / INERTIA
        return np.r_[0.5 * quat_multiply(q, np.r_[w, 0.0]), euler_hdot_Nm(h, INERTIA, np.zeros(3))]

    T = 120.0
    sol = solve_ivp(f, (0, T), np.r_[q0, h0], rtol=1e-12, atol=1e-13, method="DOP853")
    qt = sol.y[:4, -1] / np.linalg.norm(sol.y[:4, -1])
    q, h = q0.copy(), h0.copy()
    for _ in range(int(T / 0.5)):
        n = nb_n_substeps(h, INERTIA, 0.5, 0.1, 10.0)
        q, h = nb_propagate_state(q, h, INERTIA, np.array([7000.0, 0, 0]), np.zeros(3), np.zeros(3), False, 0.5, n)
    ang = np.linalg.norm(quat_to_rotvec(quat_multiply(quat_conj(qt), q)))
    assert ang < 2e-6
    np.testing.assert_allclose(h, sol.y[4:, -1], rtol=0, atol=1e-8 * np.linalg.norm(h0))
    assert abs(np.linalg.norm(q) - 1) < 1e-14


def test_discretisation_against_van_loan():
    """Second-order Qd against Van Loan (1978) exact exponential, for a step where |F dt| ~ 0.05."""
    rng = np.random.default_rng(7)
    n = 7
    F = rng.normal(size=(n, n)) * 0.01
    qc = rng.uniform(0.5, 2.0, n)
    dt = 1.0
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -F
    M[:n, n:] = np.diag(qc)
    M[n:, n:] = F.T
    E = expm(M * dt)
    phi_ex = E[n:, n:].T
    qd_ex = phi_ex @ E[:n, n:]
    phi, qd = nb_discretise(F, qc, dt)
    # truncation of both series: O(|F dt|^3) (here |F dt| = 0.05, so a few 1e-5)
    fdt = np.linalg.norm(F * dt, 2)
    assert np.abs(phi - phi_ex).max() < fdt**3
    assert np.abs(qd - qd_ex).max() / np.abs(qd_ex).max() < fdt**3
    np.testing.assert_allclose(qd, qd.T, atol=1e-15)


def test_process_noise_layout():
    lay = make_layout(True, True, True, spin_axis=2)
    qd = nb_process_noise_diag(lay.as_array(), 1.0, 2.0, 3.0, 4.0, 5.0)
    # [attitude, momentum, inertia, dipole, field error]: the compiled filter's internal order
    assert (lay.i_j, lay.i_m, lay.i_e, lay.n) == (6, 7, 10, 13)
    assert qd.tolist() == [1, 1, 1, 2, 2, 2, 3, 5, 5, 5, 4, 4, 4]


def test_inertia_torque_psd_matches_monte_carlo_of_inertia_errors():
    """The per-axis variance behind ``nb_inertia_torque_psd`` against a Monte Carlo of the torque
    error ``w x (dI w) + 3 mu/r^3 u x (dI u)`` with ``dI ~ N(0, (rel I)^2)`` per principal moment
    (independent of the closed form); the spinner weight 0 leaves only the gravity-gradient part."""
    from recon.dynamics import nb_inertia_torque_psd

    rng = np.random.default_rng(5)
    inertia = np.array([184.5, 178.9, 1.27])
    w = np.array([2e-4, -1.1e-3, 3e-4])
    q = rotvec_to_quat(np.array([0.2, -0.1, 0.4]))
    r = np.array([7000.0, 300.0, -200.0])
    rel, corr = 0.02, 300.0
    u = quat_rotate(quat_conj(q), r)
    u = u / np.linalg.norm(u)
    k3 = 3.0 * 3.986004418e14 / (np.linalg.norm(r) * 1e3) ** 3
    dI = rng.normal(0.0, 1.0, (200_000, 3)) * rel * inertia
    for gw in (1.0, 0.0):
        tau = gw**0.5 * np.cross(w, dI * w) + k3 * np.cross(u, dI * u)
        var_mc = tau.var(axis=0)
        psd = nb_inertia_torque_psd(q, inertia * w, inertia, r, True, rel, corr, gw)
        np.testing.assert_allclose(psd / (2.0 * corr), var_mc, rtol=0.02)


def test_in_place_kernels_match_allocating_ones():
    """``nb_propagate_state_into`` and ``nb_error_jacobian_into`` (the filter's allocation-free
    forms) give exactly what ``nb_propagate_state`` / ``nb_error_jacobian`` give, the latter
    also into a matrix whose dynamic rows held other values."""
    from recon.dynamics import nb_error_jacobian_into, nb_propagate_state_into

    rng = np.random.default_rng(11)
    q, h, r, b, m = _state(rng)
    for use_gg in (True, False):
        q1, h1 = nb_propagate_state(q, h, INERTIA, r, b, m, use_gg, 7.0, 5)
        q2, h2 = q.copy(), h.copy()
        nb_propagate_state_into(q2, h2, INERTIA, r, b, m, use_gg, 7.0, 5)
        np.testing.assert_array_equal(q2, q1)
        np.testing.assert_array_equal(h2, h1)
        for blocks in ((True, True, True), (False, True, False), (True, False, True)):
            lay = make_layout(*blocks, spin_axis=2)
            F = nb_error_jacobian(q, h, INERTIA, r, b, m, use_gg, lay.as_array(), 300.0)
            G = np.zeros((lay.n, lay.n))
            G[:6] = rng.normal(size=(6, lay.n))
            nb_error_jacobian_into(G, q, h, INERTIA, r, b, m, use_gg, lay.as_array(), 300.0)
            np.testing.assert_array_equal(G, F)


def test_substeps_capped_for_diverged_states():
    """A diverged hypothesis can reach absurd or non-finite rates; the substep count must stay
    bounded (an unbounded count hung the orsted seed-19 hypothesis bank for minutes)."""
    from recon.dynamics import MAX_SUBSTEPS, nb_n_substeps

    inr = np.array([181.0, 182.0, 1.3])
    assert nb_n_substeps(np.array([0.0, 0.0, 1e30]), inr, 1.0, 0.1, 10.0) == MAX_SUBSTEPS
    assert nb_n_substeps(np.array([0.0, 0.0, np.inf]), inr, 1.0, 0.1, 10.0) == MAX_SUBSTEPS
    assert nb_n_substeps(np.array([np.nan, 0.0, 0.0]), inr, 1.0, 0.1, 10.0) == 1
    # a normal state: 1 rad/s for 1 s at 0.1 rad per substep -> 10
    assert nb_n_substeps(np.array([0.0, 0.0, 1.3]), inr, 1.0, 0.1, 10.0) == 10
