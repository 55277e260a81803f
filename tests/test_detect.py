"""recon.detect: CUSUM of thesis eq. 7.11-7.12 on synthetic innovations with known change
points, compiled vs literal reference, intervals/change points, and the anomaly test."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from recon import detect
from recon.config import options_from_mapping
from recon.detect import DetectorOptions
from recon.errors import ConfigError, InputError


def test_llr_increment_by_hand():
    # eq. 7.11 with s0 = 10 nT, s1 = 100 nT and r = 10 nT:
    # ln(10/100) + 100/200 - 100/20000 = -2.302585 + 0.5 - 0.005 = -1.807585
    assert detect.nb_llr(10.0, 100.0, 10000.0) == pytest.approx(math.log(0.1) + 0.5 - 0.005, abs=1e-12)


def test_known_change_points_detected_promptly():
    rng = np.random.default_rng(11)
    n = 3000
    r = rng.normal(0, 10.0, (n, 3))            # H0: 10 nT
    r[1000:1100, 0] = rng.normal(0, 100.0, 100)  # H1 on x: 100 nT, samples 1000-1099
    r[2000:2050, 1] = rng.normal(0, 100.0, 50)   # H1 on y, samples 2000-2049
    res = detect.cusum(r)                         # thesis defaults: 10 / 100 nT, h = 20
    alarm = res.any_alarm
    assert not alarm[:1000].any() and not alarm[1130:2000].any() and not alarm[2080:].any()
    # with E[s | H1] = ln(0.1) + 0.5 (100 - 1) = 47.2 per sample the alarm comes within a few samples
    first = np.flatnonzero(alarm[1000:1100])[0]
    assert first <= 5
    assert alarm[1000 + first:1100].mean() > 0.95
    assert np.flatnonzero(alarm[2000:2050])[0] <= 5
    # the alarm clears soon after: g_max = 40 and the H0 drift is -1.8 per sample
    assert not alarm[1100 + 30:1200].any()
    cps = detect.change_points(res.g, res.alarm)
    assert np.all(np.abs(cps - np.array([1000, 2000])) <= 3)


def test_quiet_false_alarm_rate_is_small():
    rng = np.random.default_rng(12)
    r = rng.normal(0, 10.0, (200_000, 3))
    assert detect.cusum(r).any_alarm.mean() == 0.0


def test_normalisation_by_predicted_variance():
    """With innovations 30 nT and a predicted sigma of 30 nT nothing trips; with the fixed
    10 nT H0 sigma (white-noise statistic) the same data trips permanently (issue 5 'hard')."""
    rng = np.random.default_rng(13)
    r = rng.normal(0, 30.0, (5000, 3))
    assert detect.cusum(r, np.full((5000, 3), 900.0)).any_alarm.mean() < 0.001
    assert detect.cusum(r).any_alarm.mean() > 0.9


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(5.0, 50.0), st.floats(1.5, 20.0))
def test_compiled_matches_reference(seed, s0, ratio):
    rng = np.random.default_rng(seed)
    r = rng.normal(0, s0 * rng.uniform(0.5, 3.0), (400, 3))
    r[rng.random((400, 3)) < 0.05] = np.nan
    o = DetectorOptions(sigma0_nT=s0, sigma1_nT=s0 * ratio)
    s = rng.uniform(1, 4, (400, 3)) * s0 * s0
    a = detect.cusum(r, s, o)
    b = detect.cusum_reference(r, s, o)
    np.testing.assert_allclose(a.g, b.g, atol=1e-9)
    np.testing.assert_array_equal(a.alarm, b.alarm)


def test_intervals_and_dilate():
    t = np.arange(10, dtype=np.int64) * 1_000_000_000
    f = np.array([0, 1, 1, 0, 0, 0, 1, 0, 0, 1], bool)
    assert detect.intervals(t, f) == [(t[1], t[2]), (t[6], t[6]), (t[9], t[9])]
    d = detect.dilate(t, f, 1.0)
    assert d.tolist() == [1, 1, 1, 1, 0, 1, 1, 1, 1, 1]


def test_run_tails_releases_what_follows_the_last_hit_of_each_run():
    runs = np.array([0, 1, 1, 1, 1, 1, 0, 1, 1, 1, 0, 1, 1], bool)
    hits = np.array([0, 0, 1, 0, 1, 0, 0, 0, 0, 0, 1, 1, 0], bool)  # index 10 lies outside every run
    # run [1, 6): last hit at 4 -> 5 released; run [7, 10): no hit -> kept (or all with whole_if_clean);
    # run [11, 13): hit at 11 -> 12
    assert np.flatnonzero(detect.run_tails(runs, hits)).tolist() == [5, 12]
    assert np.flatnonzero(detect.run_tails(runs, hits, whole_if_clean=True)).tolist() == [5, 7, 8, 9, 12]
    assert not detect.run_tails(np.zeros(5, bool), np.ones(5, bool)).any()
    with pytest.raises(InputError, match="same 1-d shape"):
        detect.run_tails(runs, hits[:-1])


def test_perpendicular_anomaly():
    n = 600
    t = np.arange(n, dtype=np.int64) * 1_000_000_000
    b = np.tile([0.0, 0.0, 40000.0], (n, 1))
    res = np.zeros((n, 3))
    res[:, 2] = 80.0                 # along B: a field-magnitude error, not an FAC signature
    res[300:310, 0] = 100.0          # perpendicular, short: the FAC signature
    a = detect.perpendicular_anomaly_nT(t, res, b, window_s=120.0)
    assert a[:235].max() < 1e-9  # outside the +-60 s high-pass window of the spike
    assert a[300:310].min() > 90.0


def test_nis_divergence_flags_inconsistent_stretch():
    rng = np.random.default_rng(3)
    n = 2000
    t = np.arange(n, dtype=np.int64) * 1_000_000_000
    nu = rng.normal(0, 1, (n, 3))
    nu[1000:1300] *= 4.0
    div = detect.nis_divergence(t, nu, np.ones(n, bool))
    assert div[1100:1200].all() and not div[:900].any() and not div[1400:].any()


def test_residual_integrity_against_the_modelled_reference_error():
    """Calm residuals of 10 nT per axis against a modelled 30 nT are consistent; 1000 nT (a lost
    attitude) are not; 75 nT (2.5 x) is consistent while the filter used the calm samples and
    inconsistent when it flagged most of them; samples outside ``calm`` (the auroral zone) do not
    count; too few calm samples give no verdict."""
    rng = np.random.default_rng(11)
    n = 4000
    res = rng.normal(0.0, 10.0, (n, 3))
    calm = np.zeros(n, bool)
    calm[:2000] = True
    res[2000:] *= 50.0  # currents inside the zone: 500 nT, not part of the test
    used = np.ones(n, bool)
    ok = detect.residual_integrity(res, calm, used, 30.0, 5.0)
    assert ok.consistent and ok.samples == 2000 and ok.unused_fraction == 0.0
    assert ok.residual_nT == pytest.approx(10.0, rel=0.05) and ok.ratio == pytest.approx(1 / 3, rel=0.05)
    lost = res.copy()
    lost[:2000] *= 100.0
    bad = detect.residual_integrity(lost, calm, used, 30.0, 5.0)
    assert not bad.consistent and bad.ratio == pytest.approx(1000.0 / 30.0, rel=0.05)
    assert detect.residual_integrity(lost, calm, used, 30.0, 0.0).consistent  # 0: off
    loose = res.copy()
    loose[:2000] *= 7.5  # 75 nT: 2.5 x the modelled error
    assert detect.residual_integrity(loose, calm, used, 30.0, 5.0).consistent
    used[:1900] = False  # ... with 95 % of the calm samples flagged
    flagged = detect.residual_integrity(loose, calm, used, 30.0, 5.0)
    assert not flagged.consistent and flagged.unused_fraction == pytest.approx(0.95)
    assert flagged.ratio == pytest.approx(2.5, rel=0.05) and detect.INTEGRITY_FLAGGED_RATIO < 2.5
    few = detect.residual_integrity(lost, calm & (np.arange(n) < 50), used, 30.0, 5.0)
    assert few.consistent and math.isnan(few.ratio) and few.samples == 50


def test_options():
    o = options_from_mapping(DetectorOptions, {"threshold": 30, "sigma1_nT": 200.0}, "detector")
    assert o.threshold == 30.0 and o.sigma1_nT == 200.0 and o.sigma0_nT == 10.0
    with pytest.raises(ConfigError, match="sigma1_nT"):
        options_from_mapping(DetectorOptions, {"sigma1_nT": 5.0}, "detector")
    with pytest.raises(ConfigError, match="release_quiet"):
        options_from_mapping(DetectorOptions, {"release_quiet": True}, "detector")
    with pytest.raises(ConfigError, match="integrity_ratio"):
        options_from_mapping(DetectorOptions, {"integrity_ratio": 0.5}, "detector")


def _sheet_crossing(seed=4, width_s=3.0):
    """1 Hz, 3000 s: a perpendicular residual with a slow ramp (a drifting attitude or reference
    error, 0.5 nT/s) and white noise 2 nT, plus one current crossing 1000-1600 s made of four tanh
    edges (``width_s`` wide; 0: ideal steps) of +120, +80, -150, -50 nT along body x, and a zone
    800-1800 s."""
    rng = np.random.default_rng(seed)
    t_s = np.arange(3000.0)
    x = np.zeros((t_s.size, 3))
    x[:, 1] = 0.5 * t_s
    for t0, a in ((1000.0, 120.0), (1200.0, 80.0), (1400.0, -150.0), (1600.0, -50.0)):
        edge = np.sign(t_s - t0) if width_s == 0 else np.tanh((t_s - t0) / width_s)
        x[:, 0] += 0.5 * a * (1.0 + edge)
    x += rng.normal(0.0, 2.0, x.shape)
    t_ns = (t_s * 1e9).astype(np.int64)
    zone = (t_s >= 800) & (t_s <= 1800)
    return t_ns, t_s, x, zone


def test_step_statistic_reads_a_step_and_ignores_a_ramp():
    t_ns, t_s, x, _ = _sheet_crossing(width_s=0.0)
    s = detect.step_statistic_nT(t_ns, x, np.ones(t_s.size, bool), 10.0)
    # at each ideal edge its size (nT) within the noise (2 nT white: ~2 nT on the statistic); on
    # the 0.5 nT/s ramp alone (no edge within 25 s) below 8 nT
    for t0, a in ((1000, 120.0), (1200, 80.0), (1400, 150.0), (1600, 50.0)):
        assert s[t0] == pytest.approx(a, abs=8.0)
    # a 3 s tanh edge reads ~0.7 of its size (part of it falls inside the inner windows)
    t_ns, t_s, x, _ = _sheet_crossing(width_s=3.0)
    s3 = detect.step_statistic_nT(t_ns, x, np.ones(t_s.size, bool), 10.0)
    assert 0.6 * 120.0 < s3[1000] < 0.85 * 120.0
    far = np.ones(t_s.size, bool)
    for t0 in (1000, 1200, 1400, 1600):
        far &= np.abs(t_s - t0) > 25
    assert np.nanmax(s[far]) < 8.0
    assert np.isnan(s[0]) and np.isnan(s[-1])  # no window before / after


def test_step_crossings_flag_the_crossing_between_its_edges():
    t_ns, t_s, x, zone = _sheet_crossing()
    s = detect.step_statistic_nT(t_ns, x, np.ones(t_s.size, bool), 10.0)
    f = detect.step_crossings(t_ns, s, zone, 25.0, 250.0)
    on = (t_s >= 1005) & (t_s <= 1595)
    assert f[on].all()                                   # the plateaus between the edges
    assert not f[(t_s < 980) | (t_s > 1620)].any()       # nothing outside the crossing
    # edges further apart than the group gap (200 s > 150 s): each edge its own group, the
    # plateaus between them not flagged
    g = detect.step_crossings(t_ns, s, zone, 25.0, 150.0)
    assert g[1000] and g[1400] and not g[(t_s >= 1030) & (t_s <= 1170)].any() and not g[1300]
    # outside the zone nothing is flagged
    assert not detect.step_crossings(t_ns, s, np.zeros(t_s.size, bool), 25.0, 250.0).any()


@pytest.mark.parametrize("width_s", [0.0, 3.0])
def test_step_crossings_from_edge_peak_to_edge_peak(width_s):
    """With ``peak_margin_s`` a crossing runs from its first edge's peak less the margin to its
    last edge's peak plus it (edges at 1000 and 1600 s, margin 5 s: 995-1605 s, one sample of
    slack).  Without it, from the first sample above the threshold: the side lobe of the 120 nT
    edge's statistic (half its size a window, 10 s, before it) starts it at 984 s, 16 s early; the
    side lobe is no edge because a larger statistic lies within ``peak_radius_s``."""
    t_ns, t_s, x, zone = _sheet_crossing(width_s=width_s)
    s = detect.step_statistic_nT(t_ns, x, np.ones(t_s.size, bool), 10.0)
    wide = detect.step_crossings(t_ns, s, zone, 25.0, 250.0)
    assert t_s[wide][0] < 990.0
    f = detect.step_crossings(t_ns, s, zone, 25.0, 250.0, peak_margin_s=5.0, peak_radius_s=12.5)
    assert 994.0 <= t_s[f][0] <= 996.0 and 1604.0 <= t_s[f][-1] <= 1606.0
    assert f[(t_s >= 996) & (t_s <= 1604)].all()
