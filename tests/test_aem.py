"""CCSDS AEM (ADM 504.0-B-2) export: read back by an independent parser, direction checked
against the standard's own worked examples.

Independent parser: ``ccsds-ndm-py`` 0.0.9 (PyPI; J. Maene, Rust implementation of the NDM
family, module ``ccsds_ndm``) — it parses and validates AEM 2.0 KVN on its own code path.
Reference values: CCSDS 504.0-B-2 annex F2.2 (90 deg about Z) and annex F5.4 (spinner example:
SPIN_ALPHA 0, SPIN_DELTA 80, SPIN_ANGLE 45 deg -> Q = 0.0805, 0.0334, 0.9204, 0.3812, spin axis
0.1736, 0, 0.9848 in frame A), as transcribed in the ccsds-ndm repository's docs/ccsds-books/adm.rst.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from recon.errors import InputError
from recon.io.aem import format_aem, frame_bias_quat, iso_utc, parse_epoch, read_aem, to_q_gcrs_from_body, write_aem
from recon.products import attitude_table, write_attitude

ccsds_ndm = pytest.importorskip("ccsds_ndm", reason="independent AEM parser ccsds-ndm-py not installed")

T0 = np.int64(1710907200_000_000_000)  # 2024-03-20T04:00:00Z


def _pass(n=40, seed=3):
    rng = np.random.default_rng(seed)
    t = T0 + np.arange(n, dtype=np.int64) * 250_000_000
    q = Rotation.random(n, random_state=seed).as_quat()
    q = np.where(q[:, 3:] < 0, -q, q)
    w = rng.normal(0, 0.3, (n, 3))
    return t, q, w


def _independent(text: str):
    aem = ccsds_ndm.Aem.from_str(text)
    aem.validate()
    return aem


def _m_ba(q1, q2, q3, qc):
    """M_BA of ADM annex F2.1 (X_B = M_BA X_A), typed from the standard."""
    return np.array([
        [q1**2 - q2**2 - q3**2 + qc**2, 2 * (q1 * q2 + q3 * qc), 2 * (q1 * q3 - q2 * qc)],
        [2 * (q1 * q2 - q3 * qc), -q1**2 + q2**2 - q3**2 + qc**2, 2 * (q2 * q3 + q1 * qc)],
        [2 * (q1 * q3 + q2 * qc), 2 * (q2 * q3 - q1 * qc), -q1**2 - q2**2 + q3**2 + qc**2],
    ])


def test_independent_parser_reads_same_quaternions_and_rates():
    t, q, w = _pass()
    text = format_aem(t, q, w, object_name="FREJA", object_id="1992-064A", creation_ns=int(T0))
    aem = _independent(text)
    assert aem.version == "2.0"
    (seg,) = aem.segments
    md = seg.metadata
    assert (md.ref_frame_a, md.ref_frame_b, md.attitude_type, md.angvel_frame) == \
        ("ICRF", "SC_BODY_1", "QUATERNION/ANGVEL", "SC_BODY_1")
    assert md.object_name == "FREJA" and md.object_id == "1992-064A" and md.time_system == "UTC"
    vals = np.asarray(seg.data.attitude_states_numpy)
    np.testing.assert_allclose(vals[:, :4], q, rtol=0, atol=2e-15)           # same Q1 Q2 Q3 QC as qx qy qz qw
    np.testing.assert_allclose(vals[:, 4:], np.degrees(w), rtol=1e-15, atol=1e-14)  # deg/s (ADM 4.2.4.6)
    ep = np.array([np.datetime64(e.rstrip("Z"), "ns").astype(np.int64) for e in seg.data.attitude_states_epochs])
    np.testing.assert_array_equal(ep, t)


def test_direction_matches_adm_annex_f2_example():
    # F2.2: frame B = frame A rotated +90 deg about Z; the X axis of B is (0, 1, 0) in A; the
    # quaternion "from A to B" is (0, 0, 0.7071, 0.7071) and X_A = (1, 0, 0) is X_B = (0, -1, 0).
    q_body = Rotation.from_euler("z", 90, degrees=True).as_quat()   # recon: R.apply(v_body) = v_gcrs
    assert np.allclose(Rotation.from_quat(q_body).apply([1, 0, 0]), [0, 1, 0])
    text = format_aem(T0 + np.arange(2) * 10**9, np.tile(q_body, (2, 1)), None, object_name="X", creation_ns=int(T0))
    vals = np.asarray(_independent(text).segments[0].data.attitude_states_numpy)[0]
    np.testing.assert_allclose(vals, [0, 0, 0.70710678, 0.70710678], atol=1e-8)
    m = _m_ba(*vals)
    np.testing.assert_allclose(m, [[0, 1, 0], [-1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(m @ [1, 0, 0], [0, -1, 0], atol=1e-12)
    # and M_BA is the transpose of recon's R(q): no inversion between the two conventions
    np.testing.assert_allclose(m, Rotation.from_quat(q_body).as_matrix().T, atol=1e-12)


def test_direction_matches_adm_annex_f5_spinner_example():
    # F5.2: B = A rotated about Z by alpha + 90, about X by 90 - delta, about Z by sigma (intrinsic)
    q = Rotation.from_euler("ZXZ", [0 + 90, 90 - 80, 45], degrees=True).as_quat()
    np.testing.assert_allclose(q, [0.0805, 0.0334, 0.9204, 0.3812], atol=6e-5)  # F5.4 printed to 4 digits
    # the spin axis (Z of B) in frame A, F5.4: (0.1736, 0, 0.9848); recon: R(q) e_z = body z in GCRS
    np.testing.assert_allclose(Rotation.from_quat(q).apply([0, 0, 1]), [0.1736, 0, 0.9848], atol=6e-5)
    text = format_aem(T0 + np.arange(2) * 10**9, np.tile(q, (2, 1)), None, object_name="X", creation_ns=int(T0))
    vals = np.asarray(_independent(text).segments[0].data.attitude_states_numpy)[0]
    np.testing.assert_allclose(vals, [0.0805, 0.0334, 0.9204, 0.3812], atol=6e-5)


def test_eme2000_applies_the_frame_bias():
    t, q, w = _pass(8)
    text = format_aem(t, q, w, object_name="X", ref_frame="EME2000", creation_ns=int(T0))
    seg = _independent(text).segments[0]
    assert seg.metadata.ref_frame_a == "EME2000"
    q_eme = np.asarray(seg.data.attitude_states_numpy)[:, :4]
    ang_mas = np.degrees((Rotation.from_quat(q_eme) * Rotation.from_quat(q).inv()).magnitude()) * 3.6e6
    # IERS Conventions 2010 sec. 5.5.1: d_alpha0 = -14.6, xi0 = -16.617, eta0 = -6.819 mas -> 23.1 mas
    np.testing.assert_allclose(ang_mas, 23.1, atol=0.2)
    np.testing.assert_allclose(Rotation.from_quat(frame_bias_quat()).magnitude() * 206264806.2, 23.1, atol=0.2)
    # angular velocity in the body frame is unchanged by a constant frame rotation
    np.testing.assert_allclose(np.asarray(seg.data.attitude_states_numpy)[:, 4:], np.degrees(w), rtol=1e-14)


def test_gaps_start_new_segments_and_nan_rows_are_dropped(tmp_path):
    t, q, w = _pass(20)
    t[10:] += 120 * 10**9
    q[3] = np.nan
    text = format_aem(t, q, w, object_name="X", split_gap_s=60.0, creation_ns=int(T0))
    segs = _independent(text).segments
    assert [len(s.data.attitude_states_epochs) for s in segs] == [9, 10]
    assert segs[1].metadata.start_time.startswith(iso_utc(int(t[10]))[:23])


def test_own_reader_round_trip_and_issue1_files(tmp_path):
    t, q, w = _pass(12)
    p = tmp_path / "a.aem"
    write_aem(p, t, q, w, object_name="FREJA", ref_frame="EME2000")
    (seg,) = read_aem(p).segments
    np.testing.assert_array_equal(seg.t_ns, t)
    np.testing.assert_allclose(to_q_gcrs_from_body(seg), q, atol=2e-15)
    np.testing.assert_allclose(np.radians(seg.angvel_deg_s), w, rtol=1e-14)
    # an ADM issue-1 file: scalar first and B2A direction (the inverse rotation)
    qi = Rotation.from_quat(q[0]).inv().as_quat()
    v1 = tmp_path / "v1.aem"
    v1.write_text("CCSDS_AEM_VERS = 1.0\nCREATION_DATE = 2024-01-01T00:00:00\nORIGINATOR = X\n"
                  "META_START\nOBJECT_NAME = X\nOBJECT_ID = X\nREF_FRAME_A = ICRF\nREF_FRAME_B = SC_BODY_1\n"
                  "ATTITUDE_DIR = B2A\nTIME_SYSTEM = UTC\nSTART_TIME = 2024-03-20T04:00:00\n"
                  "STOP_TIME = 2024-03-20T04:00:00\nATTITUDE_TYPE = QUATERNION\nQUATERNION_TYPE = FIRST\n"
                  f"META_STOP\nDATA_START\n2024-080T04:00:00.000 {qi[3]:.17g} {qi[0]:.17g} {qi[1]:.17g} {qi[2]:.17g}\nDATA_STOP\n")
    (s1,) = read_aem(v1).segments
    assert s1.t_ns[0] == T0
    r = Rotation.from_quat(to_q_gcrs_from_body(s1)[0]) * Rotation.from_quat(q[0]).inv()
    assert r.magnitude() < 1e-12


def test_from_attitude_product(tmp_path):
    from recon.io.aem import aem_from_attitude

    t, q, w = _pass(6)
    n = len(t)
    ap = tmp_path / "attitude.parquet"
    write_attitude(ap, attitude_table(t, q, w, np.ones((n, 3)), np.zeros(n, bool), np.zeros(n, bool),
                                      np.zeros((n, 3)), 150.0),
                   {"satellite": "FREJA", "tle": "FREJA\n1 22161U 92064A   24079.76666666  .00000000  00000-0  22942-4 0    21\n"})
    aem_from_attitude(ap, tmp_path / "attitude.aem")
    seg = _independent((tmp_path / "attitude.aem").read_text()).segments[0]
    assert seg.metadata.object_name == "FREJA" and seg.metadata.object_id == "1992-064A"
    np.testing.assert_allclose(np.asarray(seg.data.attitude_states_numpy)[:, :4], q, atol=2e-15)


def test_bad_input_is_refused(tmp_path):
    t, q, w = _pass(4)
    with pytest.raises(InputError, match="strictly increasing"):
        format_aem(t[::-1], q, w, object_name="X")
    with pytest.raises(InputError, match="allowed: ICRF, EME2000"):
        format_aem(t, q, w, object_name="X", ref_frame="TOD")
    with pytest.raises(InputError, match="leap second"):
        parse_epoch("2016-12-31T23:59:60.5")
    bad = tmp_path / "bad.aem"
    bad.write_text("CCSDS_AEM_VERS = 2.0\nMETA_START\nATTITUDE_TYPE = QUATERNION\nMETA_STOP\nDATA_START\n"
                   "2024-03-20T04:00:00 0 0 x 1\nDATA_STOP\n")
    with pytest.raises(InputError, match=r"bad.aem:6"):
        read_aem(bad)
