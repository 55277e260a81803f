"""Regenerate the named bad-telemetry fixtures (one defect per file) used by tests/test_ingest.py.

Run: ``.venv/bin/python tests/data/bad/telemetry/make_fixtures.py``. Deterministic (seed 4).
A clean base pass: 200 samples at 8 Hz of a spinning-sensor signal (period 6.1 s, raw counts
~ +-12000 with 1.5-count noise); each file changes only what its name says.
"""

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

HERE = Path(__file__).parent
N = 200
T0 = np.datetime64("1994-04-10T05:10:06.062500", "ns")


def base():
    rng = np.random.default_rng(4)
    t = T0 + (np.arange(N) * 125_000_000).astype("timedelta64[ns]")
    ph = 2 * np.pi * np.arange(N) * 0.125 / 6.1
    mag = np.column_stack([12000 * np.cos(ph), 12000 * np.sin(ph), np.full(N, -8000.0)])
    mag += rng.normal(size=(N, 3)) * 1.5
    return t, np.round(mag, 1)


def iso(t):
    return [str(x) + "Z" for x in t]


def write_csv(name, t, mag, header="time,mag_x,mag_y,mag_z", times=None, extra_lines=(), tail_newline=True):
    ts = times if times is not None else iso(t)
    lines = [header] + [f"{a},{float(m[0])!r},{float(m[1])!r},{float(m[2])!r}".replace("nan", "NaN") for a, m in zip(ts, mag)]
    lines += list(extra_lines)
    (HERE / name).write_text("\n".join(lines) + ("\n" if tail_newline else ""))


def main():
    t, mag = base()
    # row k of the data (0-based) is line k + 2 of the file
    tt = t.copy(); tt[[50, 51]] = tt[[51, 50]]
    write_csv("unsorted_times.csv", tt, mag)
    tt = t.copy(); tt[80] = tt[79]
    write_csv("duplicate_times.csv", tt, mag)
    tt = t.copy(); tt[120:] -= np.timedelta64(60, "s")          # clock reset: 60 s back
    write_csv("time_backwards.csv", tt, mag)
    keep = np.r_[0:100, 140:N]                                     # 5 s without data
    write_csv("gap.csv", t[keep], mag[keep])
    m = mag.copy(); m[30, 0] = np.nan; m[31, 1] = np.inf; m[32, 2] = -np.inf
    write_csv("nan_inf.csv", t, m)
    m = mag.copy(); m[70, 1] += 900.0
    write_csv("spike.csv", t, m)
    m = mag.copy(); m[:, 0] = np.minimum(m[:, 0], 9000.0)         # clipped at the ADC range
    write_csv("saturated.csv", t, m)
    m = mag.copy(); m[100:140, 2] = m[100, 2]                     # z stuck for 5 s
    write_csv("stuck.csv", t, m)
    tm = iso(t); tm[10] = ""
    write_csv("missing_time_tag.csv", t, mag, times=tm)
    write_csv("wrong_columns.csv", t, mag, header="Time,magx,mag_y,mag_z")
    write_csv("columns_in_nT.csv", t, mag, header="time,mag_x_nT,mag_y_nT,mag_z_nT")
    lines = ["time,mag_x,mag_y,mag_z,gyro_x"] + [f"{a},{float(m[0])},{float(m[1])},{float(m[2])},0.1" for a, m in zip(iso(t), mag)]
    (HERE / "partial_gyro.csv").write_text("\n".join(lines) + "\n")
    text = (HERE / "spike.csv").read_text()
    cut = text.splitlines()[:150]
    (HERE / "truncated.csv").write_text("\n".join(cut) + "\n" + cut[-1][:30])   # last row cut mid-field
    bad = iso(t); bad[60] = "yesterday noon"
    write_csv("bad_time.csv", t, mag, times=bad)
    ls = (HERE / "spike.csv").read_text().splitlines()
    f = ls[41].split(","); f[2] = "12O34.5"                       # letter O for zero
    ls[41] = ",".join(f)
    (HERE / "bad_number.csv").write_text("\n".join(ls) + "\n")
    (HERE / "semicolon.csv").write_text((HERE / "spike.csv").read_text().replace(",", ";"))
    (HERE / "not_a_table.csv").write_text(
        "Dear operator,\nthe telemetry dump of pass 1234 failed; please resend.\nRegards\n")
    tab = pa.table({"time": pa.array(t, pa.timestamp("ns", tz="UTC")),
                    "mag_x": mag[:, 0], "mag_y": mag[:, 1], "mag_z": mag[:, 2]})
    pq.write_table(tab, HERE / "_good.parquet")
    raw = (HERE / "_good.parquet").read_bytes()
    (HERE / "truncated.parquet").write_bytes(raw[: len(raw) // 2])
    (HERE / "_good.parquet").unlink()
    (HERE / "not_parquet.parquet").write_text("time,mag_x,mag_y,mag_z\n")
    secs = (t - np.datetime64("1970-01-01T00:00:00", "ns")).astype(np.int64) / 1e9
    pq.write_table(tab.set_column(0, "time", pa.array(secs)), HERE / "time_as_float.parquet")


if __name__ == "__main__":
    main()
