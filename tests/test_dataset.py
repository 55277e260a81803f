"""The multi-pass Hive dataset reads back as one table in pyarrow, DuckDB and polars."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
from scipy.spatial.transform import Rotation

from recon.io.atomic import write_json_atomic
from recon.io.dataset import (
    attitude_dataset, attitude_files, events_dataset, orbit_number_from_tle, partition_dir, publish, read_manifest,
    safe_value, verify_partition,
)
from recon.products import Event, attitude_table, events_table, write_attitude, write_events

duckdb = pytest.importorskip("duckdb")
pl = pytest.importorskip("polars")

# Freja-like element set written by recon.sim for 2024-03-20 (epoch 24079.76666666, rev 27339)
TLE = ("FREJA\n"
       "1 22161U          24079.76666666  .00000000  00000-0  22942-4 0    21\n"
       "2 22161  63.0035   0.0035 0772677 322.7841 179.9909 13.21237096273394\n")


def _stage(d, t0_ns, n, seed):
    rng = np.random.default_rng(seed)
    t = t0_ns + np.arange(n, dtype=np.int64) * 250_000_000
    tab = attitude_table(t, Rotation.random(n, random_state=seed).as_quat(), rng.normal(0, 0.1, (n, 3)),
                         np.ones((n, 3)), rng.random(n) < 0.1, np.zeros(n, bool), rng.normal(0, 3, (n, 3)), 157.0)
    d.mkdir(parents=True)
    write_attitude(d / "attitude.parquet", tab, {"satellite": "FREJA"})
    write_events(d / "events.parquet", events_table([Event(int(t[1]), int(t[3]), "disturbance", "x")]))
    write_json_atomic(d / "calibration.json", {"offset_units": [1, 2, 3]})
    return tab


@pytest.fixture
def dataset(tmp_path):
    root = tmp_path / "out"
    tabs = {}
    specs = [("a", 1710907200_000_000_000, 27339, 40), ("b", 1710907200_000_000_000, 27339, 25),
             ("c", 1710993600_000_000_000, 27352, 33)]
    for i, (pid, t0, orbit, n) in enumerate(specs):
        st = tmp_path / "staging" / pid
        tabs[pid] = _stage(st, t0, n, i)
        dest = partition_dir(root, "FREJA", t0, orbit, pid)
        prods = publish(st, dest, {"pass_id": pid})
        assert set(prods) == {"attitude.parquet", "events.parquet", "calibration.json"}
        assert verify_partition(dest, prods)
        assert read_manifest(dest)["products"] == prods
    return root, tabs


def test_layout(dataset):
    root, _ = dataset
    rel = sorted(p.relative_to(root).as_posix() for p in attitude_files(root))
    assert rel == ["satellite=FREJA/date=2024-03-20/orbit=27339/pass=a/attitude.parquet",
                   "satellite=FREJA/date=2024-03-20/orbit=27339/pass=b/attitude.parquet",
                   "satellite=FREJA/date=2024-03-21/orbit=27352/pass=c/attitude.parquet"]
    assert safe_value("FREJA 2/x=y") == "FREJA_2_x_y"


def test_pyarrow_reads_one_table(dataset):
    root, tabs = dataset
    t = attitude_dataset(root).to_table()
    assert t.num_rows == sum(x.num_rows for x in tabs.values())
    assert set(t.column("pass").to_pylist()) == {"a", "b", "c"}
    sub = t.filter(pa.compute.equal(t.column("pass"), "c")).sort_by("time")
    np.testing.assert_array_equal(sub.column("qx").to_numpy(), tabs["c"].column("qx").to_numpy())
    assert t.schema.field("time").type == pa.timestamp("ns", tz="UTC")
    assert events_dataset(root).to_table().num_rows == 3


def test_duckdb_reads_one_table(dataset):
    root, tabs = dataset
    con = duckdb.connect()
    rows = con.execute(
        f"SELECT pass, orbit, count(*) AS n, sum(qx) AS s FROM read_parquet('{root}/**/attitude.parquet', "
        "hive_partitioning = true) GROUP BY pass, orbit ORDER BY pass").fetchall()
    assert [(r[0], int(r[1]), r[2]) for r in rows] == [("a", 27339, 40), ("b", 27339, 25), ("c", 27352, 33)]
    for r in rows:
        assert r[3] == pytest.approx(float(np.sum(tabs[r[0]].column("qx").to_numpy())), abs=1e-12)


def test_polars_reads_one_table(dataset):
    root, tabs = dataset
    df = pl.read_parquet(f"{root}/**/attitude.parquet", hive_partitioning=True)
    assert df.height == 98
    assert set(df["satellite"].unique().to_list()) == {"FREJA"}
    assert df.filter(pl.col("pass") == "b")["wz"].to_list() == tabs["b"].column("wz").to_pylist()


def test_republish_replaces_and_drops_stale_files(tmp_path, dataset):
    root, _ = dataset
    dest = partition_dir(root, "FREJA", 1710907200_000_000_000, 27339, "a")
    (dest / "attitude.aem").write_text("old")
    st = tmp_path / "staging2" / "a"
    _stage(st, 1710907200_000_000_000, 7, 9)
    prods = publish(st, dest, {"pass_id": "a"})
    assert not (dest / "attitude.aem").exists()
    assert verify_partition(dest, prods)
    assert attitude_dataset(root).to_table().num_rows == 7 + 25 + 33
    (dest / "attitude.parquet").write_bytes(b"tampered")
    assert not verify_partition(dest, prods)


def test_orbit_number_fallback_agrees_with_orbit_module():
    # two implementations: node count from the mean argument of latitude (dataset fallback) and
    # recon.orbit.orbit_number (SGP4 osculating argument of latitude, unwrapped)
    import recon.orbit as orbit
    from recon.io.tle import read_elements

    (es,) = read_elements(TLE)
    t = es.epoch_ns + np.array([0, 3, 20, 50]) * 3600 * 10**9 + 17 * 60 * 10**9
    ref = orbit.orbit_number(es, t)
    got = [orbit_number_from_tle(TLE, int(x)) for x in t]
    assert got[0] == 27339 or got[0] == 27340
    np.testing.assert_array_equal(got, ref)
