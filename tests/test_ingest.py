"""Telemetry ingest: readers (Parquet/CSV/CDF) and the per-sample quality checks.

Named fixtures in tests/data/bad/telemetry/ (regenerate with make_fixtures.py there) hold one
defect each; every test asserts the flag or the message that defect must produce.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from recon.errors import TelemetryError
from recon.ingest import UNUSABLE, Flag, IngestOptions, describe_flags, ingest_arrays, spikes
from recon.io.telemetry import iter_batches, read_telemetry

BAD = Path(__file__).parent / "data" / "bad" / "telemetry"
N_FIXTURE = 200  # rows in each fixture (make_fixtures.py)


def flags_of(tel, flag):
    """0-based source data rows whose sample carries ``flag``."""
    return sorted(int(r) for r in tel.row[(tel.quality & np.uint32(flag)) != 0])


def log_text(tel):
    return "\n".join(tel.log)


# ------------------------------------------------------------------- named bad fixtures


def test_unsorted_time_tags_are_sorted_and_flagged():
    tel = read_telemetry(BAD / "unsorted_times.csv")
    assert len(tel) == N_FIXTURE
    assert np.all(np.diff(tel.t_ns) >= 0)
    assert flags_of(tel, Flag.UNSORTED) == [51]          # data row 51 went backwards (0-based)
    assert "time goes backwards at 1 place(s)" in log_text(tel)


def test_duplicate_time_tag_keeps_first():
    tel = read_telemetry(BAD / "duplicate_times.csv")
    assert len(tel) == N_FIXTURE
    assert flags_of(tel, Flag.DUPLICATE) == [80]          # row 79 is kept, its copy 80 flagged
    assert "duplicated time tag" in log_text(tel) and "different readings" in log_text(tel)


def test_clock_reset_time_going_backwards():
    tel = read_telemetry(BAD / "time_backwards.csv")
    assert flags_of(tel, Flag.UNSORTED) == list(range(120, N_FIXTURE))
    assert "largest step back 59.875 s at data row 121" in log_text(tel)
    assert np.all(np.diff(tel.t_ns) >= 0)


def test_gap_flagged_on_next_sample():
    tel = read_telemetry(BAD / "gap.csv")
    assert flags_of(tel, Flag.GAP_BEFORE) == [100]        # first row after the 5 s hole
    assert "longest 5.125 s" in log_text(tel)
    assert tel.usable.all()                              # a gap is information, not a bad sample


def test_nan_and_inf_flagged_not_dropped():
    tel = read_telemetry(BAD / "nan_inf.csv")
    assert len(tel) == N_FIXTURE
    assert flags_of(tel, Flag.NONFINITE) == [30, 31, 32]
    assert "NONFINITE (data 31, 32, 33)" in log_text(tel)


def test_spike_flagged():
    tel = read_telemetry(BAD / "spike.csv")
    assert flags_of(tel, Flag.SPIKE) == [70]
    assert describe_flags(tel.quality) == {"SPIKE": 1}


def test_saturated_axis_flagged():
    tel = read_telemetry(BAD / "saturated.csv")
    raw = np.loadtxt(BAD / "saturated.csv", delimiter=",", skiprows=1, usecols=1)
    assert flags_of(tel, Flag.SATURATED) == list(np.flatnonzero(raw == 9000.0))
    assert "at the range limit 9000" in log_text(tel)
    assert not (tel.quality & np.uint32(Flag.SPIKE)).any()  # the clipped edges are not "spikes"


def test_stuck_axis_flagged():
    tel = read_telemetry(BAD / "stuck.csv")
    assert flags_of(tel, Flag.STUCK) == list(range(100, 140))
    assert "stuck sensor" in log_text(tel)


def test_missing_time_tag_removed_with_message():
    tel = read_telemetry(BAD / "missing_time_tag.csv")
    assert len(tel) == N_FIXTURE - 1
    assert 10 not in tel.row
    assert "without a time tag" in log_text(tel) and "(data 11)" in log_text(tel)


@pytest.mark.parametrize(
    "name, fragments",
    [
        ("wrong_columns.csv", ["missing required column(s): time, mag_x", "did you mean 'Time'", "did you mean 'magx'",
                               "expected: time, mag_x, mag_y, mag_z", "found: Time, magx, mag_y, mag_z"]),
        ("columns_in_nT.csv", ["did you mean 'mag_x_nT'", "engineering units (counts)"]),
        ("partial_gyro.csv", ["incomplete optional group gyro_x/gyro_y/gyro_z: missing gyro_y, gyro_z"]),
        ("truncated.csv", ["truncated.csv:151:2:", "expected 4 comma-separated fields", "looks truncated"]),
        ("bad_number.csv", ["bad_number.csv:42:3:", "'mag_y' value '12O34.5' is not a number"]),
        ("bad_time.csv", ["bad_time.csv:62:1:", "'yesterday noon' is not ISO 8601"]),
        ("semicolon.csv", ["semicolon.csv:1:", "separated by ';'"]),
        ("not_a_table.csv", ["not_a_table.csv", "not a telemetry table"]),
        ("truncated.parquet", ["truncated.parquet", "not a readable Parquet file", "truncated"]),
        ("not_parquet.parquet", ["not_parquet.parquet", "not a readable Parquet file"]),
        ("time_as_float.parquet", ["column 'time' has type double", "timestamp"]),
    ],
)
def test_unreadable_files_raise_helpful_errors(name, fragments):
    with pytest.raises(TelemetryError) as ei:
        read_telemetry(BAD / name)
    msg = str(ei.value)
    for f in fragments:
        assert f in msg, f"{f!r} not in {msg!r}"


def test_missing_file():
    with pytest.raises(TelemetryError, match="no such telemetry file"):
        read_telemetry(BAD / "does_not_exist.parquet")


# ---------------------------------------------------------------------------- readers


def _good_pass(n=500, seed=1, quantised=False):
    rng = np.random.default_rng(seed)
    t = np.datetime64("2024-03-01T00:00:00", "ns") + (np.arange(n) * 62_500_000).astype("timedelta64[ns]")
    ph = 2 * np.pi * np.arange(n) / 97.0
    mag = np.column_stack([15000 * np.cos(ph), 15000 * np.sin(ph), -9000 + 5 * np.arange(n) / n])
    mag += rng.normal(size=(n, 3)) * 2.0
    if quantised:
        mag = np.round(mag)
    gyro = np.tile([0.0, 0.0, 2 * np.pi / 6.0], (n, 1))
    return t, mag, gyro


def _write(tmp_path, t, mag, gyro, time_type=pa.timestamp("ns", tz="UTC"), values=None):
    tab = pa.table({"time": pa.array(t if values is None else values, time_type),
                    "mag_x": mag[:, 0], "mag_y": mag[:, 1], "mag_z": mag[:, 2],
                    "gyro_x": gyro[:, 0], "gyro_y": gyro[:, 1], "gyro_z": gyro[:, 2],
                    "mag_temp_C": np.full(len(t), 21.5)})
    p = tmp_path / "telemetry.parquet"
    pq.write_table(tab, p, row_group_size=128)
    return p, tab


def test_parquet_csv_and_cdf_read_the_same(tmp_path):
    t, mag, gyro = _good_pass()
    p, tab = _write(tmp_path, t, mag, gyro)
    c = tmp_path / "telemetry.csv"
    strings = pa.array([str(x) + "Z" for x in t])
    pacsv.write_csv(tab.set_column(0, "time", strings), c)
    import cdflib
    from cdflib.cdfwrite import CDF as CDFWriter

    # TT2000 from calendar components (exact to the ns; cdflib handles the leap seconds)
    comps = [[int(x) for x in (str(v)[:4], str(v)[5:7], str(v)[8:10], str(v)[11:13], str(v)[14:16], str(v)[17:19])]
             + [int(str(v)[20:23]), int(str(v)[23:26]), int(str(v)[26:29])] for v in t]
    d = tmp_path / "telemetry.cdf"
    w = CDFWriter(str(d), cdf_spec={"Compressed": False})
    w.write_var({"Variable": "Epoch", "Data_Type": 33, "Num_Elements": 1, "Rec_Vary": True, "Dim_Sizes": []}, {},
                np.asarray(cdflib.cdfepoch.compute_tt2000(comps), np.int64))
    w.write_var({"Variable": "mag", "Data_Type": 45, "Num_Elements": 1, "Rec_Vary": True, "Dim_Sizes": [3]}, {}, mag)
    w.close()
    a, b, cd = read_telemetry(p), read_telemetry(c), read_telemetry(d)
    t_expected = t.astype(np.int64)
    for tel in (a, b, cd):
        np.testing.assert_array_equal(tel.t_ns, t_expected)
        np.testing.assert_array_equal(tel.mag_raw, mag)
        assert tel.usable.all(), tel.log
    np.testing.assert_array_equal(a.gyro_rad_s, gyro)
    np.testing.assert_array_equal(b.mag_temp_C, np.full(len(t), 21.5))
    assert cd.gyro_rad_s is None


@pytest.mark.parametrize("unit, tz", [("s", None), ("ms", "UTC"), ("us", "Europe/Berlin"), ("ns", None)])
def test_parquet_timestamp_units_and_zones(tmp_path, unit, tz):
    _, mag, gyro = _good_pass(n=50)
    t = np.datetime64("2024-03-01T00:00:00", unit) + (np.arange(50) * 3).astype(f"timedelta64[{unit}]")
    p, _ = _write(tmp_path, t, mag, gyro, time_type=pa.timestamp(unit, tz=tz))
    tel = read_telemetry(p)
    # Arrow stores tz-aware timestamps as UTC instants; naive = UTC by contract
    np.testing.assert_array_equal(tel.t_ns, t.astype("datetime64[ns]").astype(np.int64))


def test_csv_time_offsets_and_naive(tmp_path):
    c = tmp_path / "t.csv"
    c.write_text("time,mag_x,mag_y,mag_z\n2024-03-01T01:00:00+01:00,1,2,3\n2024-03-01T00:00:01Z,1,2,4\n")
    tel = read_telemetry(c)
    base = np.datetime64("2024-03-01T00:00:00", "ns").astype(np.int64)
    np.testing.assert_array_equal(tel.t_ns, [base, base + 10**9])
    c.write_text("time,mag_x,mag_y,mag_z\n2024-03-01T00:00:00,1,2,3\n2024-03-01T00:00:01.5,1,2,4\n")
    tel = read_telemetry(c)
    np.testing.assert_array_equal(tel.t_ns, [base, base + 1_500_000_000])
    assert "taken as UTC" in log_text(tel)


def test_streaming_batches_give_the_same_result(tmp_path):
    t, mag, gyro = _good_pass(n=3000)
    mag[1234, 2] += 700.0
    p, tab = _write(tmp_path, t, mag, gyro)
    c = tmp_path / "telemetry.csv"
    pacsv.write_csv(tab.set_column(0, "time", pa.array([str(x) + "Z" for x in t])), c)
    whole = read_telemetry(p)
    for path in (p, c):
        chunks = list(iter_batches(path, batch_rows=256))
        assert len(chunks) > 3                            # really streamed
        small = read_telemetry(path, batch_rows=256)
        np.testing.assert_array_equal(small.t_ns, whole.t_ns)
        np.testing.assert_array_equal(small.quality, whole.quality)
    assert flags_of(whole, Flag.SPIKE) == [1234]


def test_decisions_go_to_the_logger(caplog):
    t, mag, _ = _good_pass(n=100)
    mag[5] = np.nan
    with caplog.at_level(logging.INFO, logger="recon.ingest"):
        tel = ingest_arrays(t.astype(np.int64), mag, source="unit")
    assert any("NONFINITE" in r.getMessage() for r in caplog.records)
    assert len(caplog.records) == len(tel.log)


# ------------------------------------------------------------------------- array checks


def test_quantised_slow_signal_has_no_false_flags():
    # 128 Hz, field component turning slowly (orbit time scale), whole counts: an axis rests on
    # its extreme count for seconds; that is neither saturation nor a stuck sensor.
    n = 128 * 120
    t = (np.arange(n) * 7_812_500).astype(np.int64)
    s = np.arange(n) / 128.0
    rng = np.random.default_rng(3)
    mag = np.column_stack([20000 * np.cos(2 * np.pi * s / 5900 + 0.01), 20000 * np.sin(2 * np.pi * s / 5900),
                           3000 + 0.0 * s]) + rng.normal(size=(n, 3)) * 0.3
    tel = ingest_arrays(t, np.round(mag))
    assert describe_flags(tel.quality) == {}, tel.log


def test_frozen_frame_flagged():
    t, mag, _ = _good_pass(n=400, quantised=True)
    mag[200:230] = mag[200]
    tel = ingest_arrays(t.astype(np.int64), mag)
    assert flags_of(tel, Flag.STUCK) == list(range(200, 230))


def test_spike_detector_on_fast_spin_without_false_alarms():
    # 40 samples per spin, 20000-count sinusoid: a running median would be biased by ~300 counts
    # at every extremum; the cubic stencil must stay quiet and still find 60-count spikes.
    rng = np.random.default_rng(7)
    n = 20000
    t = (np.arange(n) * 100_000_000).astype(np.int64)
    x = 20000 * np.sin(2 * np.pi * np.arange(n) / 40.3) + rng.normal(size=n) * 1.0
    assert not spikes(t, x, np.ones(n, bool), 10.0, 1.0).any()
    where = rng.choice(np.arange(10, n - 10), 25, replace=False)
    x[where] += rng.choice([-1, 1], 25) * 60.0
    found = np.flatnonzero(spikes(t, x, np.ones(n, bool), 10.0, 1.0))
    assert set(found) == set(where)


def test_configured_saturation_range():
    t, mag, _ = _good_pass(n=300)
    tel = ingest_arrays(t.astype(np.int64), mag, options=IngestOptions(saturation_units=(-14000.0, 14000.0)))
    expect = np.flatnonzero(np.any(np.abs(mag) >= 14000.0, axis=1))
    assert flags_of(tel, Flag.SATURATED) == list(expect)


def test_unusable_mask_contents():
    assert UNUSABLE & Flag.SPIKE and UNUSABLE & Flag.DUPLICATE and not UNUSABLE & Flag.GAP_BEFORE
    assert not UNUSABLE & Flag.UNSORTED and not UNUSABLE & Flag.ECLIPSE


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(0, 60), min_size=5, max_size=80), st.randoms(use_true_random=False))
def test_property_sorting_keeps_every_sample(ticks, rnd):
    """Any order and duplication of time tags: nothing lost, sorted, one clean sample per time."""
    t = np.array(ticks, np.int64) * 1_000_000_000
    mag = np.column_stack([np.arange(len(t)) * 1.0, np.zeros(len(t)), np.ones(len(t))])
    tel = ingest_arrays(t, mag)
    assert len(tel) == len(t)
    assert np.all(np.diff(tel.t_ns) >= 0)
    assert sorted(tel.row.tolist()) == list(range(len(t)))
    clean = (tel.quality & np.uint32(Flag.DUPLICATE)) == 0
    assert clean.sum() == np.unique(t).size
    # the kept sample of each time is the first in file order (stable sort)
    first = {}
    for i, v in enumerate(ticks):
        first.setdefault(v, i)
    assert sorted(tel.row[clean].tolist()) == sorted(first.values())


@pytest.mark.parametrize("n", [1, 2, 5, 30, 31, 32, 1000])
@pytest.mark.parametrize("size", [1, 2, 3, 4, 30, 31])
def test_running_median_matches_scipy_median_filter(n, size):
    from scipy.ndimage import median_filter

    from recon.ingest import _running_median

    rng = np.random.default_rng(n * 100 + size)
    x = np.abs(rng.standard_normal(n)) * rng.choice([1.0, 1e3], n)
    x[rng.random(n) < 0.1] = 0.5  # ties
    assert np.array_equal(_running_median(x, size), median_filter(x, size=size, mode="nearest"))
