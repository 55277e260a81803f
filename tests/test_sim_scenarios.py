"""Scenario-level checks of ``recon simulate``: conventions, noise level, FACs, orbit, files.

The conventions are checked with code that does not go through recon's own rotation helpers:
scipy ``Rotation`` for the quaternion, ERFA's ``c2t06a`` for GCRS <-> ITRS and ``ppigrf``
(IGRF-14, from its own wheel) for the reference field along the truth orbit.
"""

from __future__ import annotations

import hashlib
import json
import math

import erfa
import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from recon.sim import simulate
from recon.sim.writer import write_simulation

RATE_HZ = 8.0


@pytest.fixture(scope="module")
def freja():
    return simulate("freja", seed=1, rate_hz=RATE_HZ)


@pytest.fixture(scope="module")
def freja_dir(freja, tmp_path_factory):
    d = tmp_path_factory.mktemp("freja")
    write_simulation(freja, d)
    return d


def _np(frame):
    """A writable float copy (arrow-backed pandas columns are read-only, scipy wants writable)."""
    return np.array(frame.to_numpy(), dtype=float, copy=True)


def _noise_nT(sim):
    m = sim.mag_truth
    g = np.abs(np.diag(m.gain)).mean()
    return math.sqrt(m.noise_nT**2 + (g * m.quantum_units) ** 2 / 12)


def test_quaternion_convention_with_scipy(freja_dir):
    t = pq.read_table(freja_dir / "truth.parquet").to_pandas()
    q = _np(t[["qx", "qy", "qz", "qw"]])
    assert np.all(q[:, 3] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    b_body = _np(t[[f"b_body_{a}_nT" for a in "xyz"]])
    b_gcrs = _np(t[[f"b_gcrs_{a}_nT" for a in "xyz"]])
    np.testing.assert_allclose(Rotation.from_quat(q).apply(b_body), b_gcrs, atol=1e-6)  # nT
    # rates are body rates: q(t+dt) ~ q(t) * exp(w dt) (finite difference, 8 Hz, 10 rpm)
    r = Rotation.from_quat(q)
    dt = 1 / RATE_HZ
    w_fd = (r[:-1].inv() * r[1:]).as_rotvec() / dt
    w_mid = 0.5 * (_np(t[["wx", "wy", "wz"]])[:-1] + _np(t[["wx", "wy", "wz"]])[1:])
    assert np.max(np.abs(w_fd - w_mid)) < 2e-4  # rad/s, second-order difference error


def test_calibrated_telemetry_matches_truth_to_noise(freja_dir, freja):
    tm = pq.read_table(freja_dir / "telemetry.parquet").to_pandas()
    tr = pq.read_table(freja_dir / "truth.parquet").to_pandas()
    cal = json.loads((freja_dir / "truth.json").read_text())
    raw = _np(tm[["mag_x", "mag_y", "mag_z"]])
    temp = _np(tr["sensor_temp_C"])  # the true sensor temperature drives the offset drift
    off = np.array(cal["offset_units"])[None] + (temp[:, None] - cal["offset_reference_temp_C"]) * np.array(cal["offset_temp_units_per_C"])[None]
    b_sensor = (raw - off) @ np.array(cal["gain_nT_per_unit"]).T
    b_body = Rotation.from_quat(cal["sensor_to_body_quat_xyzw"]).apply(b_sensor)
    q = _np(tr[["qx", "qy", "qz", "qw"]])
    b_gcrs = Rotation.from_quat(q).apply(b_body)
    res = b_gcrs - _np(tr[[f"b_gcrs_{a}_nT" for a in "xyz"]])
    rms = np.sqrt(np.mean(res**2))
    assert rms == pytest.approx(_noise_nT(freja), rel=0.1)
    # the prior calibration in mission.toml is deliberately off
    from recon.config import load_mission

    m = load_mission(freja_dir / "mission.toml")
    assert not np.allclose(m.magnetometer.gain, cal["gain_nT_per_unit"], atol=1e-3)
    rel = np.abs(m.inertia / np.array(cal["principal_inertia_sunlit_kgm2"]) - 1)
    assert np.all((rel > 0.004) & (rel < 0.025))


def test_freja_default_pass_has_eclipse_transition_and_oval(freja):
    assert freja.info["geometry_ok"]
    assert 0 < freja.eclipse.sum() < freja.eclipse.size
    assert freja.disturbed.any() and not freja.disturbed.all()
    assert 100.0 < freja.fac_nT.max() < 500.0  # nT, thesis figs. 7.4-7.7: ~300 nT
    # Sun-oriented: spin axis (body z) within 30 deg of the Sun at the start
    from recon.sun import sun_gcrs_unit

    z = Rotation.from_quat(freja.q_gcrs_from_body[0]).apply([0, 0, 1.0])
    assert math.degrees(math.acos(z @ sun_gcrs_unit(freja.t_ns[:1])[0])) < 30
    # spin and inertia: 9.94 rpm at I_z 159.679 in sunlight; angular momentum conserved
    spin_rpm = freja.w_body_rad_s[:, 2] * 60 / (2 * math.pi)
    np.testing.assert_allclose(spin_rpm * freja.inertia_kgm2[:, 2], 9.94 * 159.679, rtol=2e-3)


def test_fac_perpendicular_to_main_field_and_only_in_oval(freja):
    main = freja.b_gcrs_nT - freja.fac_gcrs_nT
    u = main / np.linalg.norm(main, axis=1, keepdims=True)
    par = np.abs(np.sum(freja.fac_gcrs_nT * u, axis=1))
    assert np.max(par) < 1e-9 * max(1.0, freja.fac_nT.max())
    assert np.all(freja.fac_nT[np.abs(freja.mag_lat_deg) < 60.0] < 1e-3)  # nT (tanh tails)
    # east-west: perpendicular to the magnetic meridian plane too (no radial component)
    r_hat = freja.r_gcrs_km / np.linalg.norm(freja.r_gcrs_km, axis=1, keepdims=True)
    big = freja.fac_nT > 50
    radial = np.abs(np.sum(freja.fac_gcrs_nT[big] * r_hat[big], axis=1)) / freja.fac_nT[big]
    assert np.median(radial) < 0.3
    # the truth mask is the documented threshold on the FAC magnitude
    np.testing.assert_array_equal(freja.disturbed, freja.fac_nT > 5.0)


def _gcrs_to_itrs_erfa(t_ns):
    """GCRS -> ITRS matrices from ERFA directly (UT1 = UTC, no polar motion, TT = UTC + 69.184 s)."""
    days = t_ns / 86400e9
    utb = days - np.floor(days)
    uta = 2440587.5 + np.floor(days)
    return erfa.c2t06a(uta, utb + 69.184 / 86400, uta, utb, 0.0, 0.0)


def test_truth_field_is_igrf_like_along_truth_orbit(freja):
    """What an outside check does: its own IGRF (ppigrf) at the truth orbit vs truth b_gcrs."""
    import ppigrf

    k = np.arange(0, freja.t_ns.size, 80)
    t = freja.t_ns[k]
    m = _gcrs_to_itrs_erfa(t)
    r_itrs = np.einsum("nij,nj->ni", m, freja.r_gcrs_km[k])
    rr = np.linalg.norm(r_itrs, axis=1)
    th = np.degrees(np.arccos(r_itrs[:, 2] / rr))
    ph = np.degrees(np.arctan2(r_itrs[:, 1], r_itrs[:, 0]))
    date = np.datetime64(int(freja.t_ns[0]), "ns").astype("datetime64[s]").astype(object)
    br, bt, bp = (np.asarray(a)[0] for a in ppigrf.igrf_gc(rr, th, ph, date))
    tr, pr = np.radians(th), np.radians(ph)
    b_itrs = np.column_stack([
        br * np.sin(tr) * np.cos(pr) + bt * np.cos(tr) * np.cos(pr) - bp * np.sin(pr),
        br * np.sin(tr) * np.sin(pr) + bt * np.cos(tr) * np.sin(pr) + bp * np.cos(pr),
        br * np.cos(tr) - bt * np.sin(tr)])
    b_ref = np.einsum("nji,nj->ni", m, b_itrs)  # back to GCRS
    quiet = ~freja.disturbed[k]
    # the degree-13 reference column agrees with ppigrf (one date for the pass: < 1 nT)
    assert np.max(np.abs(freja.b_igrf_gcrs_nT[k] - b_ref)) < 1.0
    diff = freja.b_gcrs_nT[k][quiet] - b_ref[quiet]
    rms = np.sqrt(np.mean(np.sum(diff**2, axis=1)))
    assert 10.0 < rms < 80.0  # ring current 20-40 nT + internal perturbation + model error
    # but along the user's TLE orbit the field is off by the km-level orbit error (~ 10 nT/km)
    assert 0.3 < freja.info["tle_rms_position_error_km"] < 10.0


def test_files_follow_contract(freja_dir):
    from recon.io.tle import read_elements

    tm = pq.read_table(freja_dir / "telemetry.parquet")
    assert str(tm.schema.field("time").type) == "timestamp[ns, tz=UTC]"
    for c in ("mag_x", "mag_y", "mag_z", "mag_temp_C"):
        assert tm.schema.field(c).type == "double"
    tr = pq.read_table(freja_dir / "truth.parquet")
    for c in ("time", "qx", "qy", "qz", "qw", "wx", "wy", "wz", "disturbed", "eclipse", "spin_inertia_kgm2",
              "r_gcrs_x_km", "b_gcrs_x_nT", "b_body_x_nT", "fac_nT"):
        assert c in tr.column_names
    assert str(tr.schema.field("disturbed").type) == "bool"
    sets = read_elements(freja_dir / "tle.txt")  # checksums verified
    assert len(sets) == 1 and sets[0].norad_id == 22161
    t0 = tm.column("time")[0].value
    assert abs(sets[0].epoch_ns - t0) < 3 * 86400e9


def test_bit_for_bit_reproducible(tmp_path):
    a = simulate("cubesat", seed=4, duration_s=120.0)
    b = simulate("cubesat", seed=4, duration_s=120.0)
    c = simulate("cubesat", seed=5, duration_s=120.0)
    for name in ("mag_raw", "gyro_rad_s", "sun_body", "q_gcrs_from_body", "b_gcrs_nT", "fac_nT", "r_gcrs_km"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
    assert not np.array_equal(a.mag_raw, c.mag_raw)
    write_simulation(a, tmp_path / "a")
    write_simulation(b, tmp_path / "b")
    for f in ("telemetry.parquet", "truth.parquet", "tle.txt", "mission.toml", "truth.json"):
        assert hashlib.sha256((tmp_path / "a" / f).read_bytes()).digest() == \
            hashlib.sha256((tmp_path / "b" / f).read_bytes()).digest(), f


def test_fac_amplitude_scale_changes_the_currents_only(freja):
    """``fac_amplitude_scale`` (the oracle runs of benchmarks/bench_oracle.py): 0 removes the
    currents, 0.5 halves them, and every other stream of the pass is the same draw, to the bit."""
    import dataclasses

    from recon.errors import InputError
    from recon.sim.scenarios import get

    assert freja.disturbed.any()
    sc = get("freja")
    none = simulate(dataclasses.replace(sc, fac_amplitude_scale=0.0), seed=1, rate_hz=RATE_HZ)
    half = simulate(dataclasses.replace(sc, fac_amplitude_scale=0.5), seed=1, rate_hz=RATE_HZ)
    assert not none.disturbed.any() and np.all(none.fac_nT == 0.0)
    np.testing.assert_allclose(half.fac_gcrs_nT, 0.5 * freja.fac_gcrs_nT, rtol=1e-12, atol=1e-9)  # nT
    for name in ("q_gcrs_from_body", "r_gcrs_km", "b_igrf_gcrs_nT", "eclipse"):
        assert np.array_equal(getattr(none, name), getattr(freja, name)), name
    # the true field differs from the nominal pass's by the currents alone
    np.testing.assert_allclose(none.b_gcrs_nT + freja.fac_gcrs_nT, freja.b_gcrs_nT, rtol=0, atol=1e-6)  # nT
    with pytest.raises(InputError, match="fac_amplitude_scale"):
        simulate(dataclasses.replace(sc, fac_amplitude_scale=-1.0), seed=1, duration_s=60.0)


@pytest.mark.slow
def test_orsted_librates_a_few_degrees():
    s = simulate("orsted", seed=2, duration_s=6000.0)
    z = Rotation.from_quat(s.q_gcrs_from_body).apply([0, 0, 1.0])
    zen = s.r_gcrs_km / np.linalg.norm(s.r_gcrs_km, axis=1, keepdims=True)
    off = np.degrees(np.arccos(np.clip(np.sum(z * zen, axis=1), -1, 1)))
    assert 0.5 < off.max() < 12.0  # boom stays near zenith: a libration of a few degrees
    assert s.disturbed.any()  # a polar orbit crosses the ovals every orbit


def test_cubesat_sensors():
    s = simulate("cubesat", seed=3, duration_s=3000.0)
    # gyro: mean error = bias (0.005-0.015 deg/s per axis), noise around it
    err = s.gyro_rad_s - s.w_body_rad_s
    np.testing.assert_allclose(err.mean(axis=0), s.gyro_bias_rad_s.mean(axis=0), atol=math.radians(5e-4))
    assert np.all((np.abs(np.degrees(s.gyro_bias_rad_s[0])) > 0.004) & (np.abs(np.degrees(s.gyro_bias_rad_s[0])) < 0.016))
    # Sun sensor: NaN in eclipse, a unit vector within ~2 deg of the truth otherwise
    assert np.all(np.isnan(s.sun_body[s.eclipse]))
    ok = ~np.isnan(s.sun_body[:, 0])
    assert ok.mean() > 0.3
    from recon.sun import sun_gcrs_km

    sun = sun_gcrs_km(s.t_ns[ok]) - s.r_gcrs_km[ok]
    sun_body = Rotation.from_quat(s.q_gcrs_from_body[ok]).inv().apply(sun / np.linalg.norm(sun, axis=1, keepdims=True))
    ang = np.degrees(np.arccos(np.clip(np.sum(sun_body * s.sun_body[ok], axis=1), -1, 1)))
    assert np.percentile(ang, 99) < 2.5
    assert s.dipole_Am2 is not None and np.abs(s.dipole_Am2).max() == pytest.approx(0.1)


def test_cli_simulate(tmp_path):
    import recon.cli.simulate  # noqa: F401  registers the command if _commands has not yet
    from recon.cli import main

    r = CliRunner().invoke(main, ["simulate", "--help"])
    assert r.exit_code == 0
    for name in ("freja", "orsted", "tumble", "cubesat"):
        assert name in r.output
    r = CliRunner().invoke(main, ["simulate", "tumble", "--out", str(tmp_path / "t"), "--seed", "3",
                                  "--duration-s", "60", "--rate-hz", "1"])
    assert r.exit_code == 0, r.output
    assert pq.read_table(tmp_path / "t" / "telemetry.parquet").num_rows == 61
    r = CliRunner().invoke(main, ["simulate", "freja", "--out", str(tmp_path / "f"), "--start", "yesterday"])
    assert r.exit_code != 0 and "ISO 8601" in r.output


DEMO = __import__("pathlib").Path(__file__).resolve().parents[1] / "data" / "demo"


def test_demo_data_consistent_with_its_truth():
    """The shipped demo: calibrated with truth.json and rotated with the true attitude, the raw
    telemetry gives the true GCRS field to the noise level (1.5 nT white + 2 nT counts), and the
    pass holds what its README says: the oval crossing, then an eclipse entry in quiet field."""
    tm = pq.read_table(DEMO / "telemetry.parquet").to_pandas()
    tr = pq.read_table(DEMO / "truth.parquet").to_pandas()
    cal = json.loads((DEMO / "truth.json").read_text())
    assert len(tm) == len(tr) == 7201 and (tm["time"] == tr["time"]).all()
    off = np.array(cal["offset_units"])[None] + (_np(tr["sensor_temp_C"])[:, None] - 20.0) * np.array(cal["offset_temp_units_per_C"])[None]
    b_body = Rotation.from_quat(cal["sensor_to_body_quat_xyzw"]).apply((_np(tm[["mag_x", "mag_y", "mag_z"]]) - off) @ np.array(cal["gain_nT_per_unit"]).T)
    res = Rotation.from_quat(_np(tr[["qx", "qy", "qz", "qw"]])).apply(b_body) - _np(tr[[f"b_gcrs_{a}_nT" for a in "xyz"]])
    assert np.sqrt(np.mean(res**2)) == pytest.approx(math.sqrt(1.5**2 + 2.0**2 / 12), rel=0.1)
    ecl = tr["eclipse"].to_numpy()
    dist = tr["disturbed"].to_numpy()
    assert ecl.any() and not ecl.all() and dist.any() and not dist.all()
    k = int(np.argmax(ecl))  # eclipse entry
    assert not dist[k - 240:].any()  # quiet from a minute before the entry to the end
    assert tr["spin_inertia_kgm2"].iloc[-1] < 154.0
    assert sum(p.stat().st_size for p in DEMO.iterdir()) < 5e6  # bytes: "a few MB at most"


@pytest.mark.slow
def test_demo_data_regenerates_from_its_command():
    """`recon simulate freja --out data/demo --duration-s 1800 --rate-hz 4 --seed 1` (README);
    if this fails after a change to the simulator or the stages it uses, rerun that command."""
    s = simulate("freja", seed=1, duration_s=1800.0, rate_hz=4.0)
    tm = pq.read_table(DEMO / "telemetry.parquet")
    tr = pq.read_table(DEMO / "truth.parquet").to_pandas()
    raw = np.column_stack([tm.column(c).to_numpy() for c in ("mag_x", "mag_y", "mag_z")])
    assert np.max(np.abs(raw - s.mag_raw)) <= 1.0  # counts (rounding ties on another CPU)
    q = _np(tr[["qx", "qy", "qz", "qw"]])
    assert np.max(np.abs(q - s.q_gcrs_from_body)) < 1e-9
    assert (DEMO / "tle.txt").read_text() == s.tle_text
