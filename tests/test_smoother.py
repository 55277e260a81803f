"""recon.smoother: the RTS recursion against filterpy's rts_smoother on a linear system (an
independent implementation), the compiled MEKF smoother against its interpreted kernel, and
the smoothed covariance bound."""

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter, rts_smoother

from recon import mekf, smoother
from test_mekf import INERTIA, axis_err_deg, synth_spinner


def _linear_problem(seed=0, n_steps=300):
    """Constant-acceleration tracking (4 states, position measured), a textbook linear case."""
    rng = np.random.default_rng(seed)
    dt = 0.5
    F = np.array([[1, dt, 0.5 * dt * dt, 0], [0, 1, dt, 0], [0, 0, 1, 0], [0, 0, 0, 0.95]])
    Q = np.diag([1e-4, 1e-3, 1e-2, 0.1])
    H = np.array([[1.0, 0, 0, 1.0]])
    R = np.array([[4.0]])
    x = np.zeros(4)
    zs = []
    for _ in range(n_steps):
        x = F @ x + rng.multivariate_normal(np.zeros(4), Q)
        zs.append(H @ x + rng.normal(0, 2.0, 1))
    kf = KalmanFilter(dim_x=4, dim_z=1)
    kf.F, kf.Q, kf.H, kf.R = F, Q, H, R
    kf.x = np.zeros((4, 1))
    kf.P = np.eye(4) * 10.0
    return kf, np.array(zs), F, Q


def test_linear_rts_matches_filterpy():
    kf, zs, F, Q = _linear_problem()
    xf, Pf, xp, Pp = kf.batch_filter(zs)
    xs_ref, Ps_ref, _, _ = rts_smoother(xf, Pf, [F] * len(zs), [Q] * len(zs))
    phi = np.repeat(F[None], len(zs), axis=0)
    xs, Ps = smoother.rts_linear(xf[:, :, 0], Pf, xp[:, :, 0], Pp, phi)
    np.testing.assert_allclose(xs, xs_ref[:, :, 0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(Ps, Ps_ref, rtol=0, atol=1e-9)
    xs2, Ps2 = smoother.rts_linear_reference(xf[:, :, 0], Pf, xp[:, :, 0], Pp, phi)
    np.testing.assert_allclose(xs, xs2, atol=1e-9)
    np.testing.assert_allclose(Ps, Ps2, atol=1e-9)


@pytest.fixture(scope="module")
def forward():
    d = synth_spinner(duration_s=120.0, rate_hz=4.0, seed=5)
    fw = mekf.run_forward(d["t_ns"], d["z"], d["b"], d["r"], None, None, INERTIA, q0=d["q"][0],
                          w0_body_rad_s=d["w"][0] + [0, 0, 2e-3], kind="spinner", noise_nT=1.5)
    return d, fw


def test_mekf_smoother_compiled_matches_interpreted(forward):
    d, fw = forward
    a = smoother.rts(fw)
    b = smoother.rts(fw, reference=True)
    np.testing.assert_allclose(a.q_gcrs_from_body, b.q_gcrs_from_body, atol=1e-9)
    np.testing.assert_allclose(a.h_body_Nms, b.h_body_Nms, atol=1e-9 * np.abs(b.h_body_Nms).max())
    np.testing.assert_allclose(a.P / np.abs(b.P).max(), b.P / np.abs(b.P).max(), atol=1e-9)


def test_smoothed_covariance_bounded_by_filtered(forward):
    _, fw = forward
    s = smoother.rts(fw)
    # P_filt - P_smooth is positive semi-definite at every sample (up to rounding); a component
    # with no variance (the inertia's rate before any eclipse transition) stays exactly known
    for k in range(0, len(fw.t_ns), 7):
        D = fw.P_filt[k] - s.P[k]
        v = np.diag(fw.P_filt[k])
        assert not D[v == 0.0].any()
        v = np.where(v == 0.0, 1.0, v)
        scale = np.sqrt(np.outer(v, v))
        assert np.linalg.eigvalsh(D / scale).min() > -1e-9
    np.testing.assert_allclose(s.P[-1], fw.P_filt[-1])


def test_smoothing_improves_and_corrections_are_multiplicative(forward):
    d, fw = forward
    s = smoother.rts(fw)
    ef = np.linalg.norm(axis_err_deg(fw.q_filt, d["q"]), axis=1)
    es = np.linalg.norm(axis_err_deg(s.q_gcrs_from_body, d["q"]), axis=1)
    n = len(ef) // 4
    # the first quarter is where the forward filter is still converging
    assert np.sqrt(np.mean(es[:n] ** 2)) < 0.5 * np.sqrt(np.mean(ef[:n] ** 2))
    np.testing.assert_allclose(np.linalg.norm(s.q_gcrs_from_body, axis=1), 1.0, atol=1e-12)


def test_indefinite_prediction_keeps_filtered_values_like_reference(forward):
    """A predicted covariance that is not positive definite (here one made indefinite on
    purpose) is counted, and the smoother keeps the filtered state there, in both paths."""
    from dataclasses import replace

    _, fw = forward
    Pp = fw.P_pred.copy()
    k = len(Pp) // 2
    Pp[k] = -np.eye(fw.layout.n)  # no jitter can make this positive definite
    bad = replace(fw, P_pred=Pp)
    a = smoother.rts(bad)
    b = smoother.rts(bad, reference=True)
    np.testing.assert_allclose(a.q_gcrs_from_body[k - 1], fw.q_filt[k - 1] * np.sign(fw.q_filt[k - 1, 3]), atol=1e-12)
    np.testing.assert_array_equal(a.P[k - 1], fw.P_filt[k - 1])
    np.testing.assert_allclose(a.q_gcrs_from_body, b.q_gcrs_from_body, atol=1e-9)
    np.testing.assert_allclose(a.P / np.abs(b.P).max(), b.P / np.abs(b.P).max(), atol=1e-9)


def test_forward_and_smoother_into_whole_pass_buffers_are_bit_identical(forward):
    """``run_forward(out=)`` / ``rts(out=)`` into the tail of whole-pass buffers give the same
    bits as their own allocations, and the joins then write only the backward part in front."""
    from dataclasses import fields

    d, fw = forward
    kw = dict(q0=d["q"][0], w0_body_rad_s=d["w"][0] + [0, 0, 2e-3], kind="spinner", noise_nT=1.5)
    N, n, nb = fw.t_ns.size, fw.layout.n, 5
    whole = mekf._pass_buffers(nb + N, n)
    tail = tuple(a[nb:] for a in whole)
    fo = mekf.run_forward(d["t_ns"], d["z"], d["b"], d["r"], None, None, INERTIA, out=tail[:3], **kw)
    for name in ("P_pred", "P_filt", "phi", "q_filt", "h_filt", "innov_nT"):
        np.testing.assert_array_equal(getattr(fo, name), getattr(fw, name), err_msg=name)
    assert fo.P_pred.ctypes.data == whole[0][nb:].ctypes.data
    s, so = smoother.rts(fw), smoother.rts(fo, out=tail[3])
    np.testing.assert_array_equal(so.P, s.P)
    np.testing.assert_array_equal(so.q_gcrs_from_body, s.q_gcrs_from_body)
    assert so.P.ctypes.data == whole[3][nb:].ctypes.data
    with pytest.raises(ValueError):
        smoother.rts(fo, out=fo.P_filt)  # the output may not overwrite its input
    # joins: a short "backward" segment in front, in place vs concatenated
    fb = mekf.run_forward(d["t_ns"][: nb + 1], d["z"][: nb + 1], d["b"][: nb + 1], d["r"][: nb + 1], None, None,
                          INERTIA, **kw)
    sb = smoother.rts(fb)
    T = np.ones(n)
    T[3:6] = -1.0
    t_all = np.arange(nb + N, dtype=np.int64)
    ja, jb = mekf._join_forward(fb, fo, T, t_all, whole), mekf._join_forward(fb, fw, T, t_all)
    for f in fields(mekf.ForwardPass):
        a = getattr(ja, f.name)
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, getattr(jb, f.name), err_msg=f.name)
    assert ja.P_pred is whole[0] and ja.P_filt is whole[1] and ja.phi is whole[2]
    ka, kb = mekf._join_smoothed(sb, so, T, whole), mekf._join_smoothed(sb, s, T)
    for f in fields(smoother.Smoothed):
        np.testing.assert_array_equal(getattr(ka, f.name), getattr(kb, f.name), err_msg=f.name)
    assert ka.P is whole[3]


def test_linear_cut_conditions_on_the_kept_components_only():
    """At a cut step the recursion is the RTS step conditioned on the kept components of x_k+1
    (the marginal regression, written out here in numpy), in both paths; dropping everything
    keeps the filtered values; the smoothed covariance stays below the filtered one."""
    kf, zs, F, Q = _linear_problem(seed=3)
    xf, Pf, xp, Pp = kf.batch_filter(zs)
    xf, xp = xf[:, :, 0], xp[:, :, 0]
    phi = np.repeat(F[None], len(zs), axis=0)
    lay = np.array([0, -1, -1, -1, 0], np.int64)
    N, k = len(zs), 150
    cut = np.zeros(N, np.int8)
    cut[[40, k]] = smoother.CUT_H1  # a cut of kind 1: the components drop[1] keeps
    drop = np.zeros((4, 4), bool)
    drop[smoother.CUT_H1] = [False, True, False, True]  # condition on position and acceleration only
    xs, Ps, nbad = smoother._run_rts(xf, Pf, xp, Pp, phi, False, lay, cut=cut, drop=drop)
    xr, Pr, _ = smoother._rts_reference(xf, Pf, xp, Pp, phi, False, lay, cut=cut, drop=drop)
    assert nbad == 0
    np.testing.assert_allclose(xs, xr, atol=1e-9)
    np.testing.assert_allclose(Ps, Pr, atol=1e-9)
    keep = ~drop[smoother.CUT_H1]
    C = (Pf[k] @ F.T)[:, keep] @ np.linalg.inv(Pp[k + 1][np.ix_(keep, keep)])
    np.testing.assert_allclose(xs[k], xf[k] + C @ (xs[k + 1] - xp[k + 1])[keep], atol=1e-9)
    np.testing.assert_allclose(Ps[k], Pf[k] + C @ (Ps[k + 1] - Pp[k + 1])[np.ix_(keep, keep)] @ C.T, atol=1e-9)
    for j in range(N):
        assert np.linalg.eigvalsh(Pf[j] - Ps[j]).min() > -1e-9 * np.abs(Pf[j]).max()
    # a full cut: the filtered values at k (filterpy's P is symmetric to rounding; the kernel's
    # is mirrored), and the steps after k are those of the plain RTS
    everything = np.zeros((4, 4), bool)
    everything[smoother.CUT_H1] = True
    xa, Pa, _ = smoother._run_rts(xf, Pf, xp, Pp, phi, False, lay, cut=cut, drop=everything)
    np.testing.assert_array_equal(xa[k], xf[k])
    np.testing.assert_allclose(Pa[k], Pf[k], rtol=1e-14, atol=0)  # mirrored upper triangle
    x0, P0 = smoother.rts_linear(xf, Pf, xp, Pp, phi)
    np.testing.assert_allclose(xa[k + 1:], x0[k + 1:], atol=1e-12)


def test_h1_held_stretch_cut_in_both_paths(forward):
    """A forward pass with an H1-held stretch: the cut sits at the sample before it and conditions
    on the two tilt components; compiled and interpreted smoothers agree."""
    from dataclasses import replace

    _, fw = forward
    held = np.zeros(fw.t_ns.size, bool)
    held[200:260] = True
    f2 = replace(fw, h1_held=held)
    cut, drop = smoother.cut_masks(f2)
    assert np.flatnonzero(cut).tolist() == [199] and cut[199] == smoother.CUT_H1
    assert drop[smoother.CUT_H1].tolist() == [False, False] + [True] * (fw.layout.n - 2)  # spin axis z: keep x, y tilt
    a = smoother.rts(f2)
    b = smoother.rts(f2, reference=True)
    np.testing.assert_allclose(a.q_gcrs_from_body, b.q_gcrs_from_body, atol=1e-9)
    np.testing.assert_allclose(a.P / np.abs(b.P).max(), b.P / np.abs(b.P).max(), atol=1e-9)
    plain = smoother.rts(f2, cuts=False)
    assert not np.allclose(a.q_gcrs_from_body[:200], plain.q_gcrs_from_body[:200], atol=1e-12)
    np.testing.assert_array_equal(a.q_gcrs_from_body[200:], plain.q_gcrs_from_body[200:])


def test_eclipse_transition_cut_in_both_paths():
    """A spinner pass with an eclipse exit (the inertia covariance reset there): the cut sits at
    the step into the transition and leaves out the momentum and the inertia; compiled and
    interpreted smoothers agree; it changes the smoothed state only before the transition; both
    H1-held and transition steps at one sample drop the union; without resets there is no cut."""
    from dataclasses import replace

    d = synth_spinner(duration_s=120.0, rate_hz=4.0, seed=5)
    N = d["t_ns"].size
    ecl = np.arange(N) < N // 2  # leaves eclipse at sample N // 2
    fw = mekf.run_forward(d["t_ns"], d["z"], d["b"], d["r"], ecl, None, INERTIA, q0=d["q"][0],
                          w0_body_rad_s=d["w"][0] + [0, 0, 2e-3], kind="spinner", noise_nT=1.5)
    assert np.flatnonzero(fw.transition).tolist() == [N // 2]
    cut, drop = smoother.cut_masks(fw)
    lay = fw.layout
    assert np.flatnonzero(cut).tolist() == [N // 2 - 1] and cut[N // 2 - 1] == smoother.CUT_TRANSITION
    expect = np.zeros(lay.n, bool)
    expect[3:6] = True
    expect[lay.i_j] = True
    expect[lay.i_r] = True  # the inertia's rate too
    np.testing.assert_array_equal(drop[smoother.CUT_TRANSITION], expect)
    a = smoother.rts(fw)
    b = smoother.rts(fw, reference=True)
    np.testing.assert_allclose(a.q_gcrs_from_body, b.q_gcrs_from_body, atol=1e-9)
    np.testing.assert_allclose(a.P / np.abs(b.P).max(), b.P / np.abs(b.P).max(), atol=1e-9)
    plain = smoother.rts(fw, cuts=False)
    assert not np.allclose(a.h_body_Nms[:N // 2], plain.h_body_Nms[:N // 2], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(a.q_gcrs_from_body[N // 2:], plain.q_gcrs_from_body[N // 2:])
    held = np.zeros(N, bool)
    held[N // 2:N // 2 + 20] = True
    cut2, drop2 = smoother.cut_masks(replace(fw, h1_held=held))
    assert cut2[N // 2 - 1] == smoother.CUT_H1 | smoother.CUT_TRANSITION
    np.testing.assert_array_equal(drop2[3], drop2[smoother.CUT_H1] | drop2[smoother.CUT_TRANSITION])
    off = mekf.run_forward(d["t_ns"], d["z"], d["b"], d["r"], ecl, None, INERTIA, q0=d["q"][0],
                           w0_body_rad_s=d["w"][0] + [0, 0, 2e-3], kind="spinner", noise_nT=1.5,
                           options=mekf.EstimatorOptions(smoother_transition_cut=False))
    assert off.transition is None and smoother.cut_masks(off) == (None, None)


def test_chunked_and_two_thread_backward_pass_are_bit_identical(forward):
    """The gains of the next chunk computed on the helper thread while this one runs the
    recursion (:func:`recon.smoother._rts_backward`) give the same bits as one chunk, serially,
    with a cut step and an indefinite prediction inside chunks, and count the bad step once."""
    _, fw = forward
    xf = smoother._pack(fw.q_filt, fw.h_filt, fw.par_filt)
    xp = smoother._pack(fw.q_pred, fw.h_pred, fw.par_pred)
    N, n = fw.P_filt.shape[0], fw.layout.n
    Pp = fw.P_pred.copy()
    Pp[N // 3] = -np.eye(n)
    cut = np.zeros(N, np.int8)
    cut[17] = smoother.CUT_H1
    cut[N // 2 + 3] = smoother.CUT_TRANSITION
    drop = np.zeros((4, n), bool)
    drop[smoother.CUT_H1, 2:] = True
    drop[smoother.CUT_TRANSITION, 3:7] = True
    lay = fw.layout.as_array()
    runs = []
    for chunk, parallel in ((N, False), (37, False), (37, True), (50, True)):
        xs, Ps = xf.copy(), np.empty_like(fw.P_filt)
        Ps[-1] = fw.P_filt[-1]
        nbad = smoother._rts_backward(xf, fw.P_filt, xp, Pp, fw.phi, True, lay, xs, Ps, cut, drop,
                                      chunk=chunk, parallel=parallel)
        runs.append((xs, Ps, nbad))
    assert N > 3 * 50  # several chunks, so the two-thread path runs
    for xs, Ps, nbad in runs[1:]:
        np.testing.assert_array_equal(xs, runs[0][0])
        np.testing.assert_array_equal(Ps, runs[0][1])
        assert nbad == runs[0][2] == 1
    xr, Pr, nr = smoother._rts_reference(xf, fw.P_filt, xp, Pp, fw.phi, True, lay, cut=cut, drop=drop)
    assert nr == 1
    np.testing.assert_allclose(runs[2][1] / np.abs(Pr).max(), Pr / np.abs(Pr).max(), atol=1e-9)


def test_covariance_not_above_takes_only_the_excess_down():
    """``covariance_not_above``: ``bound - P'`` and ``P - P'`` positive semi-definite, ``P`` kept
    where it is already not above; a covariance 30 % above its bound along one rotated direction
    comes down to the bound there and stays along the others."""
    rng = np.random.default_rng(3)
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    bound = Q @ np.diag([4.0, 2.0, 1.0]) @ Q.T  # rad^2 (any unit: the test is scale-free)
    over = Q @ np.diag([4.0, 2.6, 0.5]) @ Q.T   # 30 % above along the second axis, below along the third
    under = 0.5 * bound
    P = np.stack([over, under, np.full((3, 3), np.nan)])
    B = np.stack([bound, bound, bound])
    out, n = smoother.covariance_not_above(P, B)
    assert n == 1
    np.testing.assert_allclose(out[0], Q @ np.diag([4.0, 2.0, 0.5]) @ Q.T, atol=1e-12)
    np.testing.assert_array_equal(out[1], under)
    assert np.all(np.isnan(out[2]))
    assert np.linalg.eigvalsh(bound - out[0]).min() > -1e-12
    assert np.linalg.eigvalsh(over - out[0]).min() > -1e-12
    # a bound narrow along one axis and a covariance narrow along a diagonal (jun seed 9's shape):
    # clipping the eigenvalues of bound - P leaves [[0.40, 0.25], [0.25, -0.09]], indefinite; the
    # result must stay a covariance, below both
    b2 = np.diag([1.0, 0.01])
    p2 = np.array([[0.5, 0.49], [0.49, 0.5]])
    o2, n2 = smoother.covariance_not_above(p2[None], b2[None])
    assert n2 == 1
    assert np.linalg.eigvalsh(o2[0]).min() >= -1e-15
    assert np.linalg.eigvalsh(b2 - o2[0]).min() > -1e-12
    assert np.linalg.eigvalsh(p2 - o2[0]).min() > -1e-12
    # nothing above: the same array back
    same, n0 = smoother.covariance_not_above(P[1:2], B[1:2])
    assert n0 == 0 and same is not None and np.array_equal(same, P[1:2])
    # a lost filter's covariance near the float range (freja 1800 s, transverse moments 20 % off:
    # 3.9e307 rad^2, W overflowed and the eigen-decomposition raised): brought down to the bound
    huge = Q @ np.diag([3e307, 1e300, 0.5]) @ Q.T
    o3, n3 = smoother.covariance_not_above(huge[None], bound[None])
    assert n3 == 1 and np.all(np.isfinite(o3))
    assert np.linalg.eigvalsh(bound - o3[0]).min() > -1e-9


def test_estimate_reports_a_smoothed_attitude_covariance_not_above_the_filtered(monkeypatch):
    """A smoother whose attitude covariance comes out above the filtered one (a spinner's Schmidt
    H1 updates do that on freja passes, by up to 28 % in variance; here forced by scaling the smoother's own
    output by 1.3) is reported no higher than the filtered covariance, and the attitude is the
    smoother's, unchanged."""
    d = synth_spinner(duration_s=300.0)
    real = smoother.rts

    def inflated(fw, *a, **k):
        s = real(fw, *a, **k)
        s.P[:, 0:3, 0:3] *= 1.3
        return s

    args = (d["t_ns"], d["z"], d["b"], d["r"], d["eclipse"], None, INERTIA, "spinner", 1.5)
    ref = mekf.estimate(*args, covariance_terms=False)
    monkeypatch.setattr(smoother, "rts", inflated)
    est = mekf.estimate(*args, covariance_terms=False)
    np.testing.assert_array_equal(est.q_gcrs_from_body, ref.q_gcrs_from_body)
    Pf = est.forward.P_filt[:, 0:3, 0:3]
    lam = np.linalg.eigvalsh(Pf - est.attitude_cov_rad2)
    assert np.all(lam.min(axis=1) > -1e-9 * np.max(np.diagonal(Pf, axis1=1, axis2=2), axis=1))
    assert np.all(est.sigma_body_deg <= est.sigma_filt_deg * (1 + 1e-9))
    assert any("taken down to it" in m for m in est.log)


def test_psd_takes_every_principal_minor():
    """``smoother._psd``, the pre-test of ``covariance_not_above``: diag(1, 0, -1) has leading
    minors 1, 0, 0 (all >= 0) and is not positive semi-definite; a rank-2 covariance is; on 2000
    random symmetric 3x3 matrices it agrees with numpy's smallest eigenvalue (independent path)
    wherever that eigenvalue is not within 1e-12 of zero."""
    assert not smoother._psd(3, np.diag([1.0, 0.0, -1.0])[None], np.array([True]))[0]
    v = np.array([[1.0, 2.0, 0.5]])
    rank2 = v.T @ v + np.outer([0.0, 1.0, -1.0], [0.0, 1.0, -1.0])
    assert smoother._psd(3, rank2[None], np.array([True]))[0]
    rng = np.random.default_rng(5)
    A = rng.standard_normal((2000, 3, 3))
    D = A @ np.swapaxes(A, 1, 2) - rng.uniform(0.0, 1.0, (2000, 1, 1)) * np.eye(3)
    lam = np.linalg.eigvalsh(D)[:, 0]
    clear = np.abs(lam) > 1e-12
    got = smoother._psd(3, D, np.ones(2000, bool))
    np.testing.assert_array_equal(got[clear], lam[clear] >= 0.0)
    assert 100 < int((lam < 0).sum()) < 1900  # both kinds drawn
    assert not smoother._psd(3, D, np.zeros(2000, bool)).any()  # samples not ok are not passed
    # a lost filter's scale (1e200 rad^2; the freja 12 %-off scenario reaches it): the same answers,
    # without overflow
    with np.errstate(over="raise", invalid="raise"):
        np.testing.assert_array_equal(smoother._psd(3, D * 1e200, np.ones(2000, bool))[clear], lam[clear] >= 0.0)
