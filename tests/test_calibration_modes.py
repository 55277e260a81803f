"""The calibration's joint uncertainty as body-field error patterns (``recon.calibrate.body_field_error_modes``).

The consider terms of the estimate (``recon.mekf.estimate(field_bias_modes_body_nT=...)``) use these
patterns.  Checked here against an independent computation: finite differences of
``apply_calibration`` itself, with the parameters perturbed one at a time.
"""

from __future__ import annotations

import numpy as np
import pytest

from recon.calibrate import _TRI, Calibration, _lq_positive, apply_calibration, body_field_error_modes

NAMES = ("offset_x", "offset_y", "offset_z", "L_xx", "L_yx", "L_yy", "L_zx", "L_zy", "L_zz",
         "tempco_x", "tempco_y", "tempco_z")


def _calibration(cov: np.ndarray, gain: np.ndarray, offset=(3.0, -2.0, 5.0), tempco=(0.05, -0.02, 0.1),
                 t_ref=20.0, names=NAMES) -> Calibration:
    z3 = np.zeros(3)
    return Calibration(gain=gain, offset=np.array(offset, float), offset_sigma=np.sqrt(np.diag(cov)[:3]),
                       gain_sigma=np.zeros((3, 3)), scale_nT_per_unit=np.ones(3), scale_sigma=z3,
                       nonorth_deg=z3, nonorth_sigma_deg=z3, residual_rms_before_nT=1.0, residual_rms_after_nT=1.0,
                       n_used=100, n_effective=100.0, temp_coeff=np.array(tempco, float),
                       temp_coeff_sigma=np.sqrt(np.diag(cov)[9:12]), temp_ref_C=t_ref, covariance=cov,
                       param_names=names)


def _spinning_raw(n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Raw readings of a body spinning about z in a ~30,000 nT field (gain ~2 nT/unit) and a
    temperature ramp from -5 to +10 degC."""
    t = np.arange(n) * 0.125
    ph = 1.05 * t
    b = np.column_stack([12000 * np.cos(ph), 12000 * np.sin(ph), 27000 + 2000 * np.sin(t / 300)])
    raw = b / 2.0 + rng.normal(0, 0.5, (n, 3))
    return raw, np.linspace(-5.0, 10.0, n)


def _param_jacobian(cal: Calibration, raw, temp, R) -> np.ndarray:
    """(N, 3, 12) d b_body / d p by central differences of apply_calibration (independent of the
    analytic Jacobian in body_field_error_modes)."""
    lm, q0 = _lq_positive(cal.gain)

    def field(dp):
        lmat = lm.copy()
        for v, (i, j) in zip(dp[3:9], _TRI):
            lmat[i, j] += v
        c = Calibration(**{**cal.__dict__, "gain": lmat @ q0, "offset": cal.offset + dp[:3],
                           "temp_coeff": None if cal.temp_coeff is None else cal.temp_coeff + dp[9:12]})
        return apply_calibration(c, raw, temp) @ R.T

    steps = np.array([1e-3] * 3 + [1e-6] * 6 + [1e-4] * 3)
    cols = []
    for k, h in enumerate(steps):
        dp = np.zeros(12)
        dp[k] = h
        cols.append((field(dp) - field(-dp)) / (2 * h))
    return np.stack(cols, axis=2)


@pytest.mark.parametrize("with_temperature", [True, False])
def test_modes_reproduce_the_linear_field_covariance(with_temperature):
    """With every mode kept and no rotation excluded, sum_m mode_m mode_m^T = J_n C J_n^T at every
    sample, J_n from finite differences of apply_calibration (1e-6 relative); without a
    temperature model (no sensor temperature) over the 9 offset and gain terms."""
    rng = np.random.default_rng(11)
    raw, temp = _spinning_raw(600, rng)
    a = rng.normal(size=(12, 12)) * np.array([2.0] * 3 + [1e-3] * 6 + [0.05] * 3)
    cov = a @ a.T
    gain = np.array([[2.0, 0.0, 0.0], [-0.01, 2.01, 0.0], [0.005, 0.015, 1.99]])
    cal = _calibration(cov, gain)
    p = 12
    if not with_temperature:
        p, cov = 9, cov[:9, :9]
        cal = Calibration(**{**cal.__dict__, "covariance": cov, "param_names": NAMES[:9], "temp_coeff": None,
                             "temp_coeff_sigma": None, "temp_ref_C": None})
        temp = None
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])   # sensor x -> body y
    modes, rms = body_field_error_modes(cal, raw, temp, R, np.ones(600, bool), max_modes=12,
                                        exclude_rotation=False)
    assert modes.shape == (p, 600, 3)
    got = np.einsum("mni,mnj->nij", modes, modes)
    J = _param_jacobian(cal, raw, temp, R)[:, :, :p]
    want = np.einsum("nia,ab,njb->nij", J, cov, J)
    scale = np.max(np.abs(want))
    np.testing.assert_allclose(got, want, atol=1e-6 * scale)
    # the RMS reported per mode is the RMS of its pattern over the samples (nT), largest first
    np.testing.assert_allclose(rms, np.sqrt(np.mean(np.sum(modes ** 2, axis=2), axis=1)), rtol=1e-9,
                               atol=1e-9 * rms[0])
    assert np.all(np.diff(rms) <= 1e-9 * rms[0])


def test_offset_known_at_the_pass_temperature_is_not_a_large_error():
    """The offset at T_ref can be 100x less certain than the offset over the pass when the
    temperature coefficient is uncertain and T_ref lies outside the pass's temperatures (freja
    600 s seed 6: 143 nT at T_ref against ~2 nT actual).  Offsets and temperature coefficients
    anticorrelated so that o + k (T - T_ref) is known to 1 unit at T = 2.5 degC (the ramp's
    middle): the modes' field error is a few nT, the offset block alone says ~200 nT."""
    rng = np.random.default_rng(3)
    raw, temp = _spinning_raw(4000, rng)
    t_ref, t_mid = 20.0, 2.5
    cov = np.diag([1e-12] * 3 + [1e-14] * 6 + [1e-12] * 3)
    for i in range(3):   # o_i = 17.5 k_i + e_i: sigma(k) 5 units/degC -> sigma(o at T_ref) 87.5 units
        s_k, s_e = 5.0, 1.0
        cov[9 + i, 9 + i] = s_k ** 2
        cov[i, i] = (t_ref - t_mid) ** 2 * s_k ** 2 + s_e ** 2
        cov[i, 9 + i] = cov[9 + i, i] = (t_ref - t_mid) * s_k ** 2
    gain = np.eye(3) * 2.0
    cal = _calibration(cov, gain, t_ref=t_ref)
    assert np.all(2.0 * np.sqrt(np.diag(cov)[:3]) > 150.0)             # nT at T_ref
    # tempco sigma x a +-7.5 degC ramp: the error over the pass is dominated by the slope, not o(T_ref)
    _, rms = body_field_error_modes(cal, raw, temp, np.eye(3), np.ones(4000, bool), exclude_rotation=False)
    slope_rms = 2.0 * 5.0 * np.std(temp)                               # nT: 2 nT/unit x k sigma x RMS dT
    assert rms[0] < 1.2 * np.hypot(slope_rms, 2.0 * 1.0)
    assert rms[0] < 0.5 * 2.0 * np.sqrt(cov[0, 0])


def test_rotation_like_errors_are_excluded():
    """After ``exclude_rotation`` no mode contains a rigid rotation of the field (w x b, w constant
    in body): the rotation fitted to each mode is below 1e-9 of the mode's RMS angle."""
    rng = np.random.default_rng(5)
    raw, temp = _spinning_raw(800, rng)
    a = rng.normal(size=(12, 12)) * np.array([2.0] * 3 + [1e-3] * 6 + [0.05] * 3)
    cal = _calibration(a @ a.T, np.array([[2.0, 0, 0], [0.01, 2.0, 0], [0.0, -0.02, 2.0]]))
    modes, rms = body_field_error_modes(cal, raw, temp, np.eye(3), np.ones(800, bool), max_modes=12)
    b = apply_calibration(cal, raw, temp)
    bx = np.zeros((800, 3, 3))
    bx[:, 0, 1], bx[:, 0, 2], bx[:, 1, 2] = -b[:, 2], b[:, 1], -b[:, 0]
    bx[:, 1, 0], bx[:, 2, 0], bx[:, 2, 1] = b[:, 2], -b[:, 1], b[:, 0]
    A = bx.reshape(-1, 3)                                   # field change -[b]x w, stacked
    for m, r in zip(modes, rms):
        if r < 1e-6 * rms[0]:
            continue
        w, *_ = np.linalg.lstsq(A, -m.reshape(-1), rcond=None)
        assert np.linalg.norm(w) * np.median(np.linalg.norm(b, axis=1)) < 1e-9 * r + 1e-12
    # exactly the three rotations go: the rank of the field error drops by 3
    _, rms_all = body_field_error_modes(cal, raw, temp, np.eye(3), np.ones(800, bool), max_modes=12,
                                        exclude_rotation=False)
    assert np.sum(rms_all > 1e-9 * rms_all[0]) - np.sum(rms > 1e-9 * rms_all[0]) == 3


def test_without_a_joint_covariance_the_offset_sigmas_are_constant_modes():
    """A calibration without ``covariance`` (a prior): constant patterns whose outer products sum
    to R G diag(sigma_o^2) G^T R^T."""
    gain = np.diag([2.0, 2.0, 2.5])
    cal = Calibration(**{**_calibration(np.eye(12), gain).__dict__, "covariance": None,
                         "offset_sigma": np.array([1.0, 2.0, 3.0])})
    raw, temp = _spinning_raw(50, np.random.default_rng(1))
    modes, rms = body_field_error_modes(cal, raw, temp, np.eye(3), np.ones(50, bool))
    got = np.einsum("mi,mj->ij", modes[:, 7], modes[:, 7])
    np.testing.assert_allclose(got, gain @ np.diag([1.0, 4.0, 9.0]) @ gain.T, rtol=1e-12)
    np.testing.assert_allclose(np.sort(rms), [2.0, 4.0, 7.5], rtol=1e-12)


@pytest.mark.parametrize("bad", [np.zeros((2, 5, 3)), np.zeros((1, 7, 2))])
def test_estimate_rejects_modes_of_the_wrong_shape(bad):
    from recon import mekf
    from recon.errors import InputError

    n = 7 if bad.shape[1] != 7 else 5
    t = np.arange(n, dtype=np.int64) * 1_000_000_000
    with pytest.raises(InputError, match="field_bias_modes_body_nT"):
        mekf.estimate(t, np.ones((n, 3)), np.ones((n, 3)), np.ones((n, 3)) * 7000.0, None, np.ones(n, bool),
                      np.array([10.0, 11.0, 12.0]), "spinner", 1.0, field_bias_modes_body_nT=bad,
                      q0=np.array([0, 0, 0, 1.0]), w0_body_rad_s=np.zeros(3))


def test_estimate_evaluates_callable_modes_only_for_its_covariance_terms():
    """Given as a callable, the modes are computed only when the covariance terms are (an estimate
    a re-estimate replaces never pays for them), once, and their shape is checked then."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_mekf import INERTIA, synth_spinner

    from recon import mekf
    from recon.errors import InputError

    d = synth_spinner(duration_s=200.0, rate_hz=4.0, seed=3)
    n = d["t_ns"].size
    calls = []

    def modes():
        calls.append(1)
        return np.zeros((1, n, 3))

    args = (d["t_ns"], d["z"], d["b"], d["r"], d["eclipse"], None, INERTIA, "spinner", 1.5)
    est = mekf.estimate(*args, field_bias_modes_body_nT=modes, covariance_terms=False)
    assert calls == []
    est.with_covariance_terms()
    assert calls == [1]
    bad = mekf.estimate(*args, field_bias_modes_body_nT=lambda: np.zeros((1, n - 1, 3)), covariance_terms=False)
    with pytest.raises(InputError, match="field_bias_modes_body_nT"):
        bad.with_covariance_terms()


def test_reference_modes_enter_the_covariance_as_the_attitude_they_move():
    """``estimate(reference_modes_gcrs_nT=...)`` (the fitted ring current of the reference): a
    pattern of zeros changes nothing; a 200 nT GCRS pattern adds to the reported covariance what
    it moves the attitude by; a pattern of the wrong shape is refused when the terms are computed."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_mekf import INERTIA, synth_spinner

    from recon import mekf
    from recon.errors import InputError

    d = synth_spinner(duration_s=200.0, rate_hz=4.0, seed=3)
    n = d["t_ns"].size
    args = (d["t_ns"], d["z"], d["b"], d["r"], d["eclipse"], None, INERTIA, "spinner", 1.5)
    base = mekf.estimate(*args)
    zero = mekf.estimate(*args, reference_modes_gcrs_nT=np.zeros((1, n, 3)))
    np.testing.assert_array_equal(zero.sigma_body_deg, base.sigma_body_deg)
    u = np.cross(d["b"], d["r"])
    u *= 200.0 / np.linalg.norm(u, axis=1, keepdims=True)  # perpendicular to the field: it moves the attitude
    more = mekf.estimate(*args, reference_modes_gcrs_nT=lambda: u[None])
    var_add = more.sigma_body_deg ** 2 - base.sigma_body_deg ** 2  # deg^2
    assert np.all(var_add >= -1e-12)
    assert np.median(np.sqrt(np.sum(var_add, axis=1))) > 0.05  # deg; 200 nT of 40,000 nT is ~0.3 deg
    assert any("fitted external field of the reference" in m for m in more.log)
    bad = mekf.estimate(*args, reference_modes_gcrs_nT=lambda: np.zeros((1, n - 1, 3)), covariance_terms=False)
    with pytest.raises(InputError, match="reference_modes_gcrs_nT"):
        bad.with_covariance_terms()
