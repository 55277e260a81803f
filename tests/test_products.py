"""Products: contract schema, round trips through Parquet, provenance, events, atomic writes."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from recon.errors import InputError
from recon.io.atomic import read_provenance
from recon.products import (
    ATTITUDE_COLUMNS, ATTITUDE_SCHEMA, EVENTS_SCHEMA, Event, attitude_table, events_table, file_sha256,
    gap_events, intervals_from_flags, provenance, read_attitude, read_events, write_attitude, write_events,
)


def _arrays(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    t = np.int64(765954606_062_500_000) + np.arange(n, dtype=np.int64) * 250_000_000
    q = Rotation.random(n, random_state=seed).as_quat()
    return dict(
        t_ns=t, q_gcrs_from_body=q, w_body_rad_s=rng.normal(0, 0.1, (n, 3)),
        sigma_body_deg=rng.uniform(0.1, 2, (n, 3)), disturbed=rng.random(n) < 0.2, eclipse=rng.random(n) < 0.5,
        res_body_nT=rng.normal(0, 5, (n, 3)), spin_inertia_kgm2=rng.uniform(150, 160, n),
    )


def test_attitude_schema_is_the_contract():
    # ../shared/contract.md, table "attitude.parquet": names, order, types
    assert tuple(ATTITUDE_SCHEMA.names) == ATTITUDE_COLUMNS
    assert ATTITUDE_SCHEMA.field("time").type == pa.timestamp("ns", tz="UTC")
    assert ATTITUDE_SCHEMA.field("disturbed").type == pa.bool_()
    assert ATTITUDE_SCHEMA.field("eclipse").type == pa.bool_()
    assert all(ATTITUDE_SCHEMA.field(c).type == pa.float64() for c in ATTITUDE_COLUMNS[1:11] + ATTITUDE_COLUMNS[13:])
    assert EVENTS_SCHEMA.names == ["start", "stop", "kind", "detail"]


def test_attitude_round_trip_exact(tmp_path):
    a = _arrays(257)
    tab = attitude_table(**a)
    md = provenance(input_hashes={"telemetry": "ab" * 32}, recipe={"recipe": {"name": "freja"}},
                    field_model="IGRF-14", tle=["1 x", "2 y"], calibration={"offset_units": [1.0, 2.0, 3.0]})
    p = tmp_path / "attitude.parquet"
    write_attitude(p, tab, md)
    back, prov = read_attitude(p)
    np.testing.assert_array_equal(back.t_ns, a["t_ns"])
    # qw >= 0 is the product sign convention; the rotation itself is unchanged
    q = np.where(a["q_gcrs_from_body"][:, 3:] < 0, -a["q_gcrs_from_body"], a["q_gcrs_from_body"])
    np.testing.assert_allclose(back.q_gcrs_from_body, q, rtol=0, atol=1e-15)
    assert np.all(back.q_gcrs_from_body[:, 3] >= 0)
    for k in ("w_body_rad_s", "sigma_body_deg", "res_body_nT", "spin_inertia_kgm2"):
        np.testing.assert_array_equal(getattr(back, k), a[k])
    np.testing.assert_array_equal(back.disturbed, a["disturbed"])
    np.testing.assert_array_equal(back.eclipse, a["eclipse"])
    assert prov["recon:field_model"] == "IGRF-14"
    assert prov["recon:input_hashes"] == {"telemetry": "ab" * 32}
    assert prov["recon:tle"] == "1 x\n2 y"
    assert prov["recon:version"]
    assert "UT1 = UTC" in prov["recon:eop_source"]
    # pandas reads it with a tz-aware UTC time index
    df = pq.read_table(p).to_pandas()
    assert str(df["time"].dtype) == "datetime64[ns, UTC]"
    assert df["time"].iloc[0].value == a["t_ns"][0]


def test_attitude_nan_rows_survive(tmp_path):
    a = _arrays(5)
    a["q_gcrs_from_body"][2] = np.nan
    a["w_body_rad_s"][3] = np.nan
    p = tmp_path / "a.parquet"
    write_attitude(p, attitude_table(**a))
    back, _ = read_attitude(p)
    assert np.all(np.isnan(back.q_gcrs_from_body[2]))
    assert np.all(np.isnan(back.w_body_rad_s[3]))


@settings(max_examples=30, deadline=None)
@given(st.integers(min_value=1, max_value=40), st.integers(min_value=0, max_value=10_000))
def test_quaternion_sign_and_norm_property(n, seed):
    a = _arrays(n, seed)
    a["q_gcrs_from_body"] = a["q_gcrs_from_body"] * np.random.default_rng(seed).uniform(0.5, 2.0, (n, 1))
    tab = attitude_table(**a)
    q = np.stack([tab.column(c).to_numpy() for c in ("qx", "qy", "qz", "qw")], 1)
    assert np.all(q[:, 3] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-14)
    # same rotation as the input: angle between them below 1e-7 rad
    r_in = Rotation.from_quat(a["q_gcrs_from_body"])
    assert np.all((Rotation.from_quat(q) * r_in.inv()).magnitude() < 1e-7)


def test_bad_shapes_and_types_are_named():
    a = _arrays(4)
    a["w_body_rad_s"] = np.zeros((4, 2))
    with pytest.raises(InputError, match="w_body_rad_s"):
        attitude_table(**a)
    a = _arrays(4)
    a["t_ns"] = a["t_ns"].astype(float)
    with pytest.raises(InputError, match="t_ns"):
        attitude_table(**a)
    tab = attitude_table(**_arrays(4)).drop(["eclipse"])
    with pytest.raises(InputError, match="'eclipse' missing"):
        write_attitude("/nonexistent/never.parquet", tab)


def test_events_round_trip_and_kinds(tmp_path):
    ev = [Event(30, 40, "disturbance", "CUSUM g > 20"), Event(10, 10, "eclipse_entry", "umbra"),
          Event(12, 20, "gap", "8 s")]
    p = tmp_path / "events.parquet"
    write_events(p, events_table(ev), {"recipe_hash": "none"})
    back = read_events(p)
    assert back == sorted(ev, key=lambda e: (e.start_ns, e.stop_ns, e.kind))
    assert read_provenance(p)["recon:recipe_hash"] == "none"
    with pytest.raises(InputError, match="allowed"):
        events_table([Event(0, 1, "explosion")])
    with pytest.raises(InputError, match="stops before"):
        events_table([Event(5, 1, "gap")])
    assert events_table([]).num_rows == 0


def test_intervals_from_flags_and_gaps():
    t = np.arange(10, dtype=np.int64) * 1_000_000_000
    f = np.array([0, 1, 1, 0, 0, 1, 0, 1, 1, 1], bool)
    ev = intervals_from_flags(t, f, "disturbance")
    assert [(e.start_ns, e.stop_ns) for e in ev] == [(1e9, 2e9), (5e9, 5e9), (7e9, 9e9)]
    tg = np.array([0, 1, 2, 3, 10, 11, 12], dtype=np.int64) * 1_000_000_000
    g = gap_events(tg)
    assert [(e.start_ns, e.stop_ns) for e in g] == [(3e9, 10e9)]
    assert "7.000 s" in g[0].detail


def test_provenance_hashes_inputs(tmp_path):
    f = tmp_path / "tle.txt"
    f.write_bytes(b"abc")
    md = provenance(inputs={"tle": f})
    # SHA-256("abc") from FIPS 180-2, appendix B.1
    assert md["input_hashes"]["tle"] == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    assert file_sha256(f) == md["input_hashes"]["tle"]
    json.dumps(md)


def test_write_is_atomic_on_failure(tmp_path):
    p = tmp_path / "attitude.parquet"
    write_attitude(p, attitude_table(**_arrays(3)))
    before = p.read_bytes()
    bad = attitude_table(**_arrays(3)).set_column(4, "qw", pa.array([-1.0, 0.5, 0.5]))
    with pytest.raises(InputError, match="qw < 0"):
        write_attitude(p, bad)
    assert p.read_bytes() == before
    assert not list(tmp_path.glob(".tmp-*"))
