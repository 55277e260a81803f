"""``recon calibrate``: attitude-independent magnetometer calibration of one pass.

Thin: :func:`recon.pipeline.prepare` (ingest, orbit, IGRF-14), then
:func:`recon.pipeline.calibrate_stage` (the same scalar calibration ``recon run`` starts with);
write ``calibration.json`` atomically.
"""

from __future__ import annotations

import logging
from pathlib import Path

import click

from . import main

_HELP = """Attitude-independent magnetometer calibration (offsets, gains, non-orthogonality).

Fits b_sensor_nT = G (raw - o) so that |b| matches the IGRF-14 magnitude along the orbit
(SGP4 from the element sets), robustly (Huber then Tukey IRLS; auroral-zone samples
down-weighted), regularised by the prior of mission.toml [magnetometer]. Only G^T G is seen by
the magnitude: the sensor rotation stays at the prior's. Uncertainties allow for a reference
field that is wrong by tens of nT with a correlation time of minutes; terms the geometry does
not determine (e.g. the offset along a spinner's spin axis) keep a large sigma and a warning.

\b
calibration.json: gain_nT_per_unit (3x3), offset_units (3), offset_sigma_units (3, 1-sigma),
residual_rms_nT, residual_rms_before_nT, gain_sigma_nT_per_unit, scale_nT_per_unit,
nonorthogonality_deg, n_used, warnings, covariance, ingest log, provenance (sha256 of inputs,
recon version, field model, EOP).
"""


@main.command("calibrate", help=_HELP)
@click.argument("telemetry", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--tle", required=True, type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="element sets (TLE or OMM) of the satellite")
@click.option("--mission", "mission_path", required=True, type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="mission.toml (prior calibration in [magnetometer], tuning in [calibration])")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="calibration.json")
@click.option("--eop", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="IERS finals2000A EOP file (else UT1 = UTC, no polar motion)")
def calibrate_command(telemetry: Path, tle: Path, mission_path: Path, output: Path, eop: Path | None) -> None:
    from ..io.atomic import write_json_atomic
    from ..pipeline import calibrate_stage, calibration_document, prepare

    logging.getLogger("recon.ingest").setLevel(logging.ERROR)  # decisions go into the JSON
    inp = prepare(telemetry, tle, mission_path, eop_path=eop)
    out = calibration_document(inp, calibrate_stage(inp))
    write_json_atomic(output, out)
    off = ", ".join(f"{o:.3f}±{s:.3f}" for o, s in zip(out["offset_units"], out["offset_sigma_units"]))
    click.echo(f"calibration: offsets [{off}] units; residual RMS {out['residual_rms_before_nT']:.2f} -> "
               f"{out['residual_rms_nT']:.2f} nT over {out['n_used']} samples -> {output}")
    for w in out["warnings"]:
        click.echo(f"warning: {w}", err=True)
