"""Block means (recon.blocks): the plan, the second-order error bound, the interpolation back to
every sample, and the whole pipeline on block means against the same pipeline on every sample."""

from __future__ import annotations


import numpy as np
import pytest

from recon import blocks
from recon.rotations import quat_angle_rad, quat_multiply, rotvec_to_quat

T0 = 1_710_892_800_000_000_000  # 2024-03-20T00:00:00Z in ns


def _turning_field(n: int, dt_s: float, w_rad_s: float, b_nT: float = 40_000.0):
    """A field of constant magnitude turning about z at ``w`` (the exact signal, no noise)."""
    t = T0 + np.round(np.arange(n) * dt_s * 1e9).astype(np.int64)
    ang = w_rad_s * (t - T0) * 1e-9
    b = b_nT * np.stack([np.cos(ang), np.sin(ang), np.zeros(n)], 1)
    return t, b


def test_block_length_follows_the_second_order_bound():
    # pointer-like: 0.002 rad/s, 40,000 nT, 1 Hz: (k^2 - 1) <= 24 * 0.5 / (4e-6 * 4e4) = 75 -> k = 8,
    # capped by 4 s
    t, b = _turning_field(2000, 1.0, 0.002)
    use = np.ones(t.size, bool)
    assert blocks.block_length(t, b, use, max_block_s=4.0, tol_nT=0.5) == 4
    assert blocks.block_length(t, b, use, max_block_s=60.0, tol_nT=0.5) == 8
    # a spinner at 1 rad/s and 32 Hz: a mean of two samples would be 40 nT off -> every sample
    t, b = _turning_field(4000, 1 / 32, 1.0)
    assert blocks.block_length(t, b, np.ones(t.size, bool), max_block_s=4.0, tol_nT=0.5) == 1


def test_block_mean_error_is_within_the_bound():
    t, b = _turning_field(400, 1.0, 0.002)
    k = 8
    plan = blocks.plan_blocks(t, np.ones(t.size, bool), k)
    bm = blocks.block_mean(b, plan)
    ang = 0.002 * (plan.t_ns - T0) * 1e-9
    exact = 40_000.0 * np.stack([np.cos(ang), np.sin(ang), np.zeros(ang.size)], 1)
    err = np.linalg.norm(bm - exact, axis=1)
    bound = 0.002**2 * 40_000.0 * (k * k - 1) / 24.0  # module docstring, dt = 1 s
    assert err.max() <= bound * 1.01
    assert err.max() >= 0.5 * bound  # the bound is the size of the effect, not a loose ceiling


def test_plan_skips_unusable_samples_and_ends_blocks_at_gaps():
    t = T0 + np.arange(20, dtype=np.int64) * 1_000_000_000
    t[12:] += 30_000_000_000  # a 30 s gap after sample 11
    use = np.ones(20, bool)
    use[5] = False
    plan = blocks.plan_blocks(t, use, 4)
    assert plan.block[5] == -1
    # usable samples 0-4, 6-11 (a run of 11) then 12-19 (8): blocks of 4, 4, 3 then 4, 4
    np.testing.assert_array_equal(plan.count, [4, 4, 3, 4, 4])
    np.testing.assert_array_equal(plan.first, [0, 4, 9, 12, 16])
    np.testing.assert_array_equal(plan.block[[0, 3, 4, 6, 8, 9, 11, 12, 19]], [0, 0, 1, 1, 1, 2, 2, 3, 4])
    # a block's time is the mean time of its usable samples (block 1: samples 4, 6, 7, 8)
    assert plan.t_ns[1] == T0 + 6_250_000_000
    assert np.all(np.diff(plan.t_ns) > 0)
    np.testing.assert_allclose(blocks.block_mean(np.arange(20.0), plan)[:3], [1.5, 6.25, 10.0])


def test_interpolated_attitude_follows_a_constant_rate_rotation():
    # body turning at constant body rate w: q(t) = q0 ⊗ exp(w t); blocks every 4 s, samples every 1 s
    w = np.array([0.001, -0.002, 0.0011])
    q0 = rotvec_to_quat(np.array([0.3, -1.2, 0.7]))
    t = T0 + np.arange(41, dtype=np.int64) * 1_000_000_000
    tb = t[2:-2:4] + 500_000_000
    q_at = lambda tt: quat_multiply(np.broadcast_to(q0, (tt.size, 4)), rotvec_to_quat(np.outer((tt - T0) * 1e-9, w)))
    q = blocks.interp_attitude(tb, q_at(tb), np.tile(w, (tb.size, 1)), t)
    # inside: slerp of a constant-rate rotation is exact; outside: propagated with the rate (exact)
    assert np.degrees(quat_angle_rad(q, q_at(t))).max() < 1e-9


@pytest.fixture(scope="module")
def pointer_pass(tmp_path_factory):
    """One orbit of the orsted scenario at 1 Hz, its mission with the true state at the first sample
    as a 2 deg prior (so what differs between runs is the filter, not which initial hypothesis a
    one-orbit pass happens to converge from), and the same mission with 4 s block means."""
    import pyarrow.parquet as pq

    from recon.sim import simulate, write_simulation

    d = tmp_path_factory.mktemp("blocks") / "orsted"
    write_simulation(simulate("orsted", seed=3, duration_s=5950.0), d)
    truth = pq.read_table(d / "truth.parquet").to_pandas()
    q0 = truth[["qx", "qy", "qz", "qw"]].to_numpy()[0]
    w0 = truth[["wx", "wy", "wz"]].to_numpy()[0]
    prior = (f"\n[prior]\nq_gcrs_from_body_xyzw = [{', '.join(repr(float(x)) for x in q0)}]\n"
             f"w_body_rad_s = [{', '.join(repr(float(x)) for x in w0)}]\natt_sigma_deg = 2.0\n")
    base = (d / "mission.toml").read_text() + prior
    (d / "mission_every.toml").write_text(base)
    (d / "mission_blocks.toml").write_text(base + "\n[estimator]\nblock_max_s = 4.0\n")
    return d, truth


def test_one_sample_blocks_reproduce_the_every_sample_estimate(pointer_pass):
    # the block path's plumbing (means, times, R scale, expansion to samples) with blocks of one
    # sample is the every-sample estimator, to rounding
    from recon import pipeline

    d, _ = pointer_pass
    inp = pipeline.prepare(d / "telemetry.parquet", d / "tle.txt", d / "mission_every.toml")
    cal = pipeline.calibrate_stage(inp)
    inp = pipeline.with_external_field(inp, cal)
    every = pipeline.estimate_stage(inp, cal)
    z = pipeline.body_field(inp, cal)
    use = inp.usable & np.all(np.isfinite(z), axis=1)
    plan = blocks.plan_blocks(inp.t_ns, use, 1)
    assert plan.size == int(use.sum())
    m = inp.mission
    one = pipeline._estimate_on_blocks(
        inp, plan, z, use, pipeline._options(pipeline.EstimatorOptions, m, "estimator"),
        pipeline._options(pipeline.DetectorOptions, m, "detector"), pipeline._options(pipeline.PriorOptions, m, "prior"),
        m.magnetometer.noise_nT, bias_modes=lambda: pipeline.calibration_error_modes(inp, cal, use), q0=None, w0_body_rad_s=None,
        exclude=None, covariance_terms=True, q0_index=0, buffers=None,
        reference_modes=lambda: pipeline.external_field_modes_gcrs(inp, cal))
    np.testing.assert_allclose(np.degrees(quat_angle_rad(one.q_gcrs_from_body, every.q_gcrs_from_body)), 0.0,
                               atol=1e-7)  # deg
    np.testing.assert_allclose(one.sigma_body_deg, every.sigma_body_deg, rtol=1e-7)
    np.testing.assert_allclose(one.residual_body_nT, every.residual_body_nT, atol=1e-6)  # nT
    np.testing.assert_array_equal(one.disturbed, every.disturbed)
    np.testing.assert_array_equal(one.used, every.used)


def test_block_means_stay_honest_at_every_sample(pointer_pass):
    """4 s means on the pointer pass: a product row at every sample, the truth inside 3 sigma, the
    residuals per sample.  What it costs (measured, docs/validation.md): sigmas ~25 % larger, the
    error ~1.5x on roll/pitch of this pass -- the field-error states move faster than a mean
    (2026-12-24, pointer torque noise 7e-5: sigmas 30-50 % larger, roll/pitch 1.5-1.8x)."""
    import pyarrow.parquet as pq

    from recon import pipeline
    from recon.validation import attitude_error_body_deg

    d, tr = pointer_pass
    out = {}
    for label in ("blocks", "every"):
        res = pipeline.run_pass(d / "telemetry.parquet", d / "tle.txt", d / f"mission_{label}.toml", d / f"out_{label}")
        out[label] = pq.read_table(res.attitude_path).to_pandas()
        if label == "blocks":
            assert any("the filter runs on means of 4 samples" in ln for ln in res.summary["estimator_log"])
    a, b = out["blocks"], out["every"]
    assert len(a) == len(b) == len(tr)
    q = lambda df: df[["qx", "qy", "qz", "qw"]].to_numpy()
    sig = lambda df: df[["sigma_x_deg", "sigma_y_deg", "sigma_z_deg"]].to_numpy()
    e_a, e_b = attitude_error_body_deg(q(a), q(tr)), attitude_error_body_deg(q(b), q(tr))
    assert np.mean(np.all(np.abs(e_a) < 3 * sig(a), 1)) >= 0.95
    rms_a, rms_b = np.sqrt(np.mean(e_a**2, 0)), np.sqrt(np.mean(e_b**2, 0))
    assert np.all(rms_a[:2] <= 2.0 * rms_b[:2] + 0.05), (rms_a, rms_b)  # roll, pitch (deg)
    ratio = np.median(sig(a), 0) / np.median(sig(b), 0)
    assert np.all((ratio > 0.9) & (ratio < 1.6)), ratio
    # residuals are measured minus model at each sample's own time, not a block's: their sample-to-
    # sample scatter is the every-sample run's within 10 % (a block's residual repeated over its 4
    # samples would cut it to about half).  Not their RMS: that follows the attitude, which the blocks make
    # worse (2026-12-24, torque noise 7e-5: 4.81 vs 3.82 nT; scatter 1.539 vs 1.531 nT)
    res = lambda df: df[["res_x_nT", "res_y_nT", "res_z_nT"]].to_numpy()
    both = a["used"].to_numpy() & b["used"].to_numpy()
    pairs = both[1:] & both[:-1]
    s_a, s_b = (np.sqrt(np.nanmean(np.diff(res(df), axis=0)[pairs] ** 2)) for df in (a, b))
    assert abs(s_a / s_b - 1) < 0.10, (s_a, s_b)
