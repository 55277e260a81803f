"""``recon run``: the whole pipeline on one pass (thin: parse, call :func:`recon.pipeline.run_pass`, print)."""

from __future__ import annotations

from pathlib import Path

import click

from . import main

_HELP = """Reconstruct the attitude of one pass from raw magnetometer telemetry and TLEs.

Stages: ingest and quality flags; SGP4 orbit (TEME -> GCRS/ITRS); IGRF-14 and eclipse;
attitude-independent calibration; initialisation without a prior; forward multiplicative EKF
with CUSUM disturbance detection; RTS smoother; attitude-dependent calibration refinement and a
second estimation; products.

\b
Writes into OUT:
  attitude.parquet   one row per telemetry sample: time (UTC), qx,qy,qz,qw (body orientation in
                     GCRS, scalar-last, R.apply(v_body) = v_gcrs, qw >= 0), wx,wy,wz (body rates
                     w.r.t. inertial space, body frame, rad/s), sigma_{x,y,z}_deg (1-sigma about
                     the body axes, smoothed covariance), disturbed, eclipse, res_{x,y,z}_nT
                     (measured - modelled field, body frame), spin_inertia_kgm2; recon:* metadata
  calibration.json   gain_nT_per_unit, offset_units, offset_sigma_units, residual_rms_nT, ...
  events.parquet     disturbance intervals, eclipse transitions, gaps, divergence warnings
  summary.json       the numbers to check first (residual RMS, fraction used, convergence)

Without --eop, UT1 = UTC and polar motion is zero (the metadata says which was used).
Exit status 0 on success; 2 with a one-line reason on stderr when the input cannot be processed.
"""


@main.command("run", help=_HELP)
@click.argument("telemetry", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--tle", required=True, type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="TLE (2-/3-line) or OMM file")
@click.option("--mission", required=True, type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="mission.toml (see ../shared/contract.md)")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="output folder")
@click.option("--eop", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="IERS finals2000A file for UT1-UTC and polar motion")
@click.option("--recipe", default=None, help="pipeline recipe: a name in pipelines/ or a TOML path")
@click.option("--aem", is_flag=True, help="also write attitude.aem (CCSDS ADM AEM, KVN)")
@click.option("--report", is_flag=True, help="also write the quick-look report (PNG + summary)")
@click.option("--quiet", "-q", is_flag=True, help="only warnings and errors; no progress bar")
@click.option("--log-json", is_flag=True, help="log JSON lines on stderr (for machines)")
def run_command(telemetry: Path, tle: Path, mission: Path, out_dir: Path, eop: Path | None, recipe: str | None,
                aem: bool, report: bool, quiet: bool, log_json: bool) -> None:
    from ..logsetup import make_progress, setup_logging
    from ..pipeline import run_pass

    setup_logging(quiet=quiet, log_json=log_json)
    res = run_pass(telemetry, tle, mission, out_dir, eop_path=eop, recipe=recipe,
                   progress=make_progress(quiet=quiet, log_json=log_json), aem=aem, report=report)
    s = res.summary
    if not quiet:
        conv = "converged" if s["converged"] else "NOT converged"
        click.echo(f"{s['samples']} samples {s['first_sample']} .. {s['last_sample']}: {conv}, "
                   f"residual RMS {s['residual_rms_nT']:.2f} nT, {100 * s['fraction_used']:.1f} % used, "
                   f"{100 * s['fraction_disturbed']:.1f} % disturbed")
        click.echo(f"products: {res.attitude_path}, {res.calibration_path}, {res.events_path}")
