"""Quick-look report: the plotted quantities are right, and the files are made from a pass folder."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from recon.errors import InputError
from recon.io.atomic import write_json_atomic
from recon.products import Event, attitude_table, events_table, write_attitude, write_events
from recon.report import cusum_variance, cusum_variance_reference, lvlh_euler_deg, make_report, spin_axis_radec_deg

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 300), st.integers(0, 2**31 - 1), st.floats(0.5, 20.0), st.floats(1.5, 10.0))
def test_vectorised_cusum_equals_the_recursion(n, seed, sigma0, ratio):
    r = np.random.default_rng(seed).normal(0, sigma0, (n, 3)) * np.where(np.arange(n) > n // 2, 4.0, 1.0)[:, None]
    np.testing.assert_allclose(cusum_variance(r, sigma0, ratio), cusum_variance_reference(r, sigma0, ratio),
                               rtol=1e-9, atol=1e-7)


def test_cusum_rises_after_a_variance_change():
    rng = np.random.default_rng(7)
    r = np.concatenate([rng.normal(0, 2.0, (400, 3)), rng.normal(0, 6.0, (100, 3))])
    g = cusum_variance(r, sigma0_nT=2.0, ratio=3.0)
    assert g[:400].max() < 10.0           # H0: mean increment -3 ln 3 + 1.5 (1 - 1/9) = -1.96 per sample
    assert g[-1] > 100.0                  # after: mean increment -3.30 + 54 (1/4 - 1/36) = +8.7 per sample


def test_spin_axis_radec_matches_adm_example():
    # CCSDS 504.0-B-2 annex F5.4: SPIN_ALPHA 0, SPIN_DELTA 80 -> Q = (0.0805, 0.0334, 0.9204, 0.3812)
    q = np.array([[0.0805, 0.0334, 0.9204, 0.3812]])
    ra, dec = spin_axis_radec_deg(q / np.linalg.norm(q), [0, 0, 1])
    assert min(ra[0], 360 - ra[0]) < 0.05 and dec[0] == pytest.approx(80.0, abs=0.02)


def test_lvlh_angles():
    r = np.array([[7000.0, 0, 0], [0, 7000.0, 0]])
    v = np.array([[0, 7.5, 0], [-7.5, 0, 0]])
    # body axes = LVLH axes: x along-track, y = -orbit normal, z nadir (columns in GCRS)
    c = []
    for ri, vi in zip(r, v):
        z = -ri / np.linalg.norm(ri)
        y = -np.cross(ri, vi) / np.linalg.norm(np.cross(ri, vi))
        c.append(np.stack([np.cross(y, z), y, z], 1))
    base = Rotation.from_matrix(np.array(c))
    np.testing.assert_allclose(lvlh_euler_deg(base.as_quat(), r, v), 0, atol=1e-9)
    turned = base * Rotation.from_euler("ZYX", [10, -5, 3], degrees=True)  # yaw, pitch, roll
    np.testing.assert_allclose(lvlh_euler_deg(turned.as_quat(), r, v), [[3, -5, 10]] * 2, atol=1e-9)


def _pass_folder(d, n=240, kind="spinner"):
    rng = np.random.default_rng(1)
    t = np.int64(1710907200_000_000_000) + np.arange(n, dtype=np.int64) * 250_000_000
    w = np.tile([0.0, 0.0, 1.05], (n, 1))
    q = (Rotation.from_euler("y", 10, degrees=True) * Rotation.from_rotvec(
        np.outer(np.arange(n) * 0.25, [0, 0, 1.05]))).as_quat()
    res = rng.normal(0, 2.0, (n, 3))
    dist = np.zeros(n, bool)
    dist[100:130] = True
    res[dist] *= 20
    write_attitude(d / "attitude.parquet",
                   attitude_table(t, q, w, np.full((n, 3), 0.5), dist, np.arange(n) > 200, res, 157.0),
                   {"satellite": "FREJA", "configuration": {"spacecraft": {"kind": kind,
                                                                           "principal_inertia_kgm2": [118, 131, 159]}}})
    write_events(d / "events.parquet", events_table([Event(int(t[100]), int(t[129]), "disturbance", "CUSUM")]))
    write_json_atomic(d / "calibration.json", {"gain_nT_per_unit": np.eye(3) * 2, "offset_units": [1, 2, 3],
                                               "offset_sigma_units": [0.1, 0.1, 5.0], "residual_rms_nT": 2.1})
    return t, q, res, dist


def test_spinner_report_markdown(tmp_path):
    _, q, res, dist = _pass_folder(tmp_path)
    path = make_report(tmp_path, summary={"converged": True, "orbit_number": 27339})
    rep = tmp_path / "report"
    for name in ("residuals.png", "cusum.png", "attitude_sigma.png", "spin_axis.png"):
        assert (rep / name).read_bytes()[:8] == PNG_MAGIC
    assert not (rep / "lvlh.png").exists()
    text = path.read_text()
    rms = np.sqrt(np.mean(res[~dist] ** 2))
    assert f"| residual RMS (nT per axis, undisturbed) | {rms:.4g} |" in text
    assert f"| fraction used | {1 - dist.mean():.4g} |" in text
    assert "| converged | True |" in text and "| orbit | 27339 |" in text
    assert "disturbance: 1" in text and "offset_sigma_units" in text
    assert "![Spin axis (body z)" in text
    import matplotlib.image

    img = matplotlib.image.imread(rep / "residuals.png")
    assert img.shape[0] > 200 and img.shape[1] > 600


def test_nadir_report_html_with_orbit(tmp_path):
    t, q, _, _ = _pass_folder(tmp_path, kind="gravity_gradient")
    n = len(t)
    ang = np.arange(n) * 0.25 * 2 * np.pi / 5800
    r = 7000 * np.stack([np.cos(ang), np.sin(ang), np.zeros(n)], 1)
    v = 7.5 * np.stack([-np.sin(ang), np.cos(ang), np.zeros(n)], 1)
    path = make_report(tmp_path, tmp_path / "ql", fmt="html", r_gcrs_km=r, v_gcrs_km_s=v)
    assert path.name == "summary.html" and (tmp_path / "ql" / "lvlh.png").read_bytes()[:8] == PNG_MAGIC
    assert "<table>" in path.read_text() and 'src="lvlh.png"' in path.read_text()


def test_report_needs_a_pass_folder(tmp_path):
    with pytest.raises(InputError, match="no attitude.parquet"):
        make_report(tmp_path)
    _pass_folder(tmp_path)
    with pytest.raises(InputError, match="allowed: markdown, html"):
        make_report(tmp_path, fmt="pdf")
