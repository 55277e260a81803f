"""``recon imu`` end to end, and the IMU CSV reader's errors (recon.io.imu, recon.cli.imu)."""

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from recon.cli import main
from recon.errors import TelemetryError
from recon.gyro.common import heading_invariant_error_deg, ned_to_enu
from recon.io.atomic import read_provenance
from recon.io.imu import IMU_COLUMNS, parse_imu_csv

DATA = Path(__file__).parent / "data" / "imu"
EXCERPT = DATA / "broad02_excerpt.csv"  # BROAD trial 02, CC BY 4.0 (see data/imu/README.md)
G = 9.80665
DIP_DEG = 67.0


def _static_csv(path, iso=False, n=200, rate_hz=50.0, euler_zyx_deg=(0, 0, 0)):
    """A resting IMU; the truth orientation is scipy 'ZYX' yaw-pitch-roll in NED."""
    r = Rotation.from_euler("ZYX", euler_zyx_deg, degrees=True)
    dip = math.radians(DIP_DEG)
    acc = r.inv().apply([0.0, 0.0, -G])
    mag = r.inv().apply(48.0 * np.array([math.cos(dip), 0.0, math.sin(dip)]))
    t = np.arange(n) / rate_hz
    if iso:
        times = (pd.Timestamp("2024-03-01T10:00:00Z") + pd.to_timedelta(t, unit="s")).strftime(
            "%Y-%m-%dT%H:%M:%S.%fZ")
    else:
        times = [f"{x:.4f}" for x in t + 1000.0]
    rows = ["time,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z"]
    for tt in times:
        rows.append(f"{tt},0,0,0," + ",".join(f"{v:.9f}" for v in acc) + "," + ",".join(f"{v:.9f}" for v in mag))
    path.write_text("\n".join(rows) + "\n")
    return r


@pytest.mark.parametrize("method", ["csmo", "akf", "triad", "quest"])
def test_static_level_north_gives_identity_with_float_time(tmp_path, method):
    log = tmp_path / "log.csv"
    _static_csv(log)
    out = tmp_path / "out.parquet"
    res = CliRunner().invoke(main, ["imu", str(log), "-o", str(out), "--method", method])
    assert res.exit_code == 0, res.output
    tab = pq.read_table(out)
    assert tab.column_names == ["time", "qx", "qy", "qz", "qw"]
    assert tab.schema.field("time").type == pa.float64()
    df = tab.to_pandas()
    assert df["time"].iloc[0] == pytest.approx(1000.0)
    q = df[["qx", "qy", "qz", "qw"]].to_numpy()
    assert np.max(Rotation.from_quat(q).magnitude()) < 1e-6
    meta = read_provenance(out)
    assert meta["recon:method"] == method
    assert meta["recon:mag_dip_deg"] == pytest.approx(DIP_DEG, abs=1e-6)


def test_iso_time_is_written_as_utc_timestamp_and_orientation_is_ned(tmp_path):
    log = tmp_path / "log.csv"
    truth = _static_csv(log, iso=True, euler_zyx_deg=(-120, 10, -30))
    out = tmp_path / "out.parquet"
    res = CliRunner().invoke(main, ["imu", str(log), "-o", str(out), "--method", "akf"])
    assert res.exit_code == 0, res.output
    tab = pq.read_table(out)
    assert tab.schema.field("time").type == pa.timestamp("ns", tz="UTC")
    df = tab.to_pandas()
    assert df["time"].iloc[1] - df["time"].iloc[0] == pd.Timedelta(milliseconds=20)
    q = df[["qx", "qy", "qz", "qw"]].to_numpy()
    # R.apply(v_body) = v_ned
    err = (Rotation.from_quat(q) * truth.inv()).magnitude()
    assert np.degrees(np.max(err)) < 1e-4


@pytest.mark.parametrize("method,bound_deg", [("csmo", 0.7), ("akf", 0.7), ("quest", 8.0)])
def test_broad_excerpt_accuracy(tmp_path, method, bound_deg):
    """30 s of real BROAD data decimated to 57 Hz; heading-invariant error vs the optical reference.

    Measured (recon 0.1.0, forward-backward default): csmo 0.50, akf 0.47, quest 6.0 deg
    (TRIAD 6.1 deg; causal csmo 0.63, akf 0.75) - the gyro-aided bounds are far below the
    per-sample two-vector error, so a broken gyro path fails.
    """
    out = tmp_path / "o.parquet"
    res = CliRunner().invoke(main, ["imu", str(EXCERPT), "-o", str(out), "--method", method])
    assert res.exit_code == 0, res.output
    q = pq.read_table(out).to_pandas()[["qx", "qy", "qz", "qw"]].to_numpy()
    ref = pd.read_csv(EXCERPT)
    q_ref = ref[["ref_qx_enu", "ref_qy_enu", "ref_qz_enu", "ref_qw_enu"]].to_numpy()
    s = heading_invariant_error_deg(ned_to_enu(q), q_ref, ref["movement"].to_numpy() == 1)
    assert s["total_rmse_deg"] < bound_deg


def test_causal_option_changes_the_product(tmp_path):
    a, b = tmp_path / "a.parquet", tmp_path / "b.parquet"
    r1 = CliRunner().invoke(main, ["imu", str(EXCERPT), "-o", str(a)])
    r2 = CliRunner().invoke(main, ["imu", str(EXCERPT), "-o", str(b), "--causal"])
    assert r1.exit_code == 0 and r2.exit_code == 0
    qa = pq.read_table(a).to_pandas()[["qx", "qy", "qz", "qw"]].to_numpy()
    qb = pq.read_table(b).to_pandas()[["qx", "qy", "qz", "qw"]].to_numpy()
    assert np.max((Rotation.from_quat(qa) * Rotation.from_quat(qb).inv()).magnitude()) > math.radians(0.05)
    assert read_provenance(b)["recon:smoothed"] is False


# ------------------------------------------------------------------ bad input


def test_missing_columns_are_listed_with_a_suggestion(tmp_path):
    log = tmp_path / "bad.csv"
    log.write_text("time,gyro_x,gyr_y,gyr_z,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z\n0,0,0,0,0,0,9.8,1,0,1\n")
    res = CliRunner().invoke(main, ["imu", str(log), "-o", str(tmp_path / "o.parquet")])
    assert res.exit_code == 2
    assert "missing column(s) gyr_x" in res.output
    assert "'gyro_x' -> 'gyr_x'" in res.output
    assert ", ".join(IMU_COLUMNS) in res.output
    assert not (tmp_path / "o.parquet").exists()


def test_non_numeric_cell_names_line_and_column():
    text = "time,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z\n0,0,0,0,0,0,9.8,1,0,1\n0.1,0,0,0,0,abc,9.8,1,0,1\n"
    with pytest.raises(TelemetryError, match=r"log\.csv:3:6: column 'acc_y' has 'abc'"):
        parse_imu_csv(text, "log.csv")


def test_time_going_backwards_names_the_line():
    text = ("time,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z\n"
            "0,0,0,0,0,0,9.8,1,0,1\n0.2,0,0,0,0,0,9.8,1,0,1\n0.1,0,0,0,0,0,9.8,1,0,1\n")
    with pytest.raises(TelemetryError, match=r"log\.csv:4:1: time '0\.1' goes back"):
        parse_imu_csv(text, "log.csv")


def test_bad_iso_time_and_missing_values():
    bad = "time,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z\n2024-01-01T00:00:00Z,0,0,0,0,0,9.8,1,0,1\n" \
          "yesterday,0,0,0,0,0,9.8,1,0,1\n"
    with pytest.raises(TelemetryError, match=r":3:1: time 'yesterday' is neither seconds nor ISO 8601"):
        parse_imu_csv(bad, "x.csv")
    ok = "time,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z\n0,0,0,0,,0,9.8,1,0,1\n1,0,0,0,0,0,9.8,nan,0,1\n"
    log = parse_imu_csv(ok, "x.csv")
    assert np.isnan(log.acc_m_s2[0, 0]) and np.isnan(log.mag[1, 0])
    assert log.time_kind == "seconds"
