"""Write a :class:`~recon.sim.truth.Simulation` as the files of ``../shared/contract.md``.

``DIR/telemetry.parquet``  time (timestamp[ns, UTC]), mag_x/y/z (raw counts, float), and where
                           the scenario has them gyro_x/y/z (rad/s body), sun_x/y/z (body unit
                           vector, NaN when not valid), dipole_x/y/z (A m^2 body), mag_temp_C
``DIR/tle.txt``            the user's 3-line element set (not the truth orbit)
``DIR/mission.toml``       contract keys, nominal inertia and prior calibration (imperfect)
``DIR/truth.parquet``      true attitude q (GCRS from body, qw >= 0), rates, disturbed, eclipse,
                           inertia, true field (body and GCRS), truth orbit, FAC magnitude, ...
``DIR/truth.json``         true calibration (gain, offset, sensor_to_body) and pass facts

All through ``recon.io.atomic``: each file is either complete or absent.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from ..config import write_mission
from ..io.atomic import atomic_path, write_json_atomic, write_parquet_atomic, write_text_atomic
from .truth import Simulation, truth_calibration

FILES = ("telemetry.parquet", "tle.txt", "mission.toml", "truth.parquet", "truth.json")


def _time(t_ns: np.ndarray) -> pa.Array:
    return pa.array(np.asarray(t_ns, dtype=np.int64), type=pa.int64()).cast(pa.timestamp("ns", tz="UTC"))


def _xyz(cols: dict, prefix: str, a: np.ndarray, suffix: str = "") -> None:
    for j, ax in enumerate("xyz"):
        cols[f"{prefix}{ax}{suffix}"] = pa.array(np.ascontiguousarray(a[:, j], dtype=np.float64))


def telemetry_table(sim: Simulation) -> pa.Table:
    """What the user receives: raw magnetometer counts and the optional sensors."""
    cols: dict[str, pa.Array] = {"time": _time(sim.t_ns)}
    _xyz(cols, "mag_", sim.mag_raw)
    if sim.gyro_rad_s is not None:
        _xyz(cols, "gyro_", sim.gyro_rad_s)
    if sim.sun_body is not None:
        _xyz(cols, "sun_", sim.sun_body)
    if sim.dipole_Am2 is not None:
        _xyz(cols, "dipole_", sim.dipole_Am2)
    if sim.mag_temp_C is not None:
        cols["mag_temp_C"] = pa.array(np.asarray(sim.mag_temp_C, np.float64))
    return pa.table(cols)


def truth_table(sim: Simulation) -> pa.Table:
    """The truth, one row per telemetry sample."""
    cols: dict[str, pa.Array] = {"time": _time(sim.t_ns)}
    for j, c in enumerate(("qx", "qy", "qz", "qw")):
        cols[c] = pa.array(sim.q_gcrs_from_body[:, j].astype(np.float64))
    for j, c in enumerate(("wx", "wy", "wz")):
        cols[c] = pa.array(sim.w_body_rad_s[:, j].astype(np.float64))
    cols["disturbed"] = pa.array(np.asarray(sim.disturbed, bool))
    cols["eclipse"] = pa.array(np.asarray(sim.eclipse, bool))
    cols["fraction_lit"] = pa.array(sim.fraction_lit.astype(np.float64))
    cols["spin_inertia_kgm2"] = pa.array(sim.inertia_kgm2[:, 2].astype(np.float64))
    for j, c in enumerate(("ixx_kgm2", "iyy_kgm2", "izz_kgm2")):
        cols[c] = pa.array(sim.inertia_kgm2[:, j].astype(np.float64))
    _xyz(cols, "b_body_", sim.b_body_nT, "_nT")
    _xyz(cols, "b_gcrs_", sim.b_gcrs_nT, "_nT")
    _xyz(cols, "b_igrf_gcrs_", sim.b_igrf_gcrs_nT, "_nT")
    _xyz(cols, "fac_gcrs_", sim.fac_gcrs_nT, "_nT")
    cols["fac_nT"] = pa.array(sim.fac_nT.astype(np.float64))
    _xyz(cols, "r_gcrs_", sim.r_gcrs_km, "_km")
    _xyz(cols, "v_gcrs_", sim.v_gcrs_km_s, "_km_s")
    _xyz(cols, "h_gcrs_", sim.h_gcrs_Nms, "_Nms")
    cols["mag_lat_deg"] = pa.array(sim.mag_lat_deg.astype(np.float64))
    cols["dst_nT"] = pa.array(sim.dst_nT.astype(np.float64))
    cols["sensor_temp_C"] = pa.array(sim.sensor_temp_C.astype(np.float64))
    if sim.gyro_bias_rad_s is not None:
        _xyz(cols, "gyro_bias_", sim.gyro_bias_rad_s, "_rad_s")
    return pa.table(cols)


def write_simulation(sim: Simulation, out_dir: str | Path) -> dict[str, Path]:
    """Write the five files into ``out_dir`` (created if needed); returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"producer": "recon simulate", "scenario": sim.scenario.name, "seed": sim.seed,
            "version": sim.info.get("recon_version", ""), "start": sim.info["start"],
            "rate_hz": sim.info["rate_hz"], "duration_s": sim.info["duration_s"]}
    paths = {name: out / name for name in FILES}
    write_parquet_atomic(paths["telemetry.parquet"], telemetry_table(sim), meta)
    write_text_atomic(paths["tle.txt"], sim.tle_text)
    with atomic_path(paths["mission.toml"]) as tmp:
        write_mission(sim.mission, tmp)
    write_parquet_atomic(paths["truth.parquet"], truth_table(sim),
                         {**meta, "frames": "q: R(q).apply(v_body) = v_gcrs, qw >= 0; w: body rates wrt inertial, rad/s"})
    write_json_atomic(paths["truth.json"], truth_calibration(sim))
    return paths
