"""``recon estimate`` and ``recon detect``: re-run one stage from the previous stage's outputs.

``recon calibrate`` writes ``calibration.json``; these commands take it (``--calibration``)
instead of calibrating again. Thin: parse, call :mod:`recon.pipeline`, print.
"""

from __future__ import annotations

from pathlib import Path

import click

from . import main

_file = click.Path(exists=True, dir_okay=False, path_type=Path)


def _common(f):
    f = click.option("--log-json", is_flag=True, help="log JSON lines on stderr (for machines)")(f)
    f = click.option("--quiet", "-q", is_flag=True, help="only warnings and errors")(f)
    f = click.option("--recipe", default=None, help="pipeline recipe: a name in pipelines/ or a TOML path")(f)
    f = click.option("--eop", type=_file, default=None, help="IERS finals2000A file (UT1-UTC, polar motion)")(f)
    f = click.option("--calibration", "calibration", type=_file, required=True,
                     help="calibration.json from `recon calibrate` (or a previous `recon run`)")(f)
    f = click.option("--mission", required=True, type=_file, help="mission.toml")(f)
    f = click.option("--tle", required=True, type=_file, help="TLE or OMM file")(f)
    f = click.argument("telemetry", type=_file)(f)
    return f


@main.command("estimate")
@_common
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path), help="output folder")
@click.option("--no-detect", is_flag=True, help="use every usable sample (no CUSUM / second pass)")
@click.option("--refine/--no-refine", default=False, show_default=True,
              help="refine the calibration with the smoothed attitude and estimate again")
def estimate_command(telemetry, tle, mission, calibration, eop, recipe, quiet, log_json, out_dir, no_detect, refine):
    """Estimation stage alone: MEKF + RTS smoother from a given calibration.json.

    Writes the same products as `recon run` (attitude.parquet with body->GCRS quaternions,
    scalar-last; calibration.json; events.parquet) into OUT.
    """
    from ..logsetup import setup_logging
    from ..pipeline import estimate_pass

    setup_logging(quiet=quiet, log_json=log_json)
    res = estimate_pass(telemetry, tle, mission, out_dir, calibration_path=calibration, eop_path=eop,
                        recipe=recipe, detect=not no_detect, refine=refine)
    if not quiet:
        s = res.summary
        click.echo(f"residual RMS {s['residual_rms_nT']:.2f} nT, {100 * s['fraction_used']:.1f} % used; "
                   f"products in {res.out_dir}")


@main.command("detect")
@_common
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="events.parquet (disturbance intervals, eclipse transitions, gaps, divergence)")
@click.option("--flags", "flags_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="also write per-sample flags (time, disturbed, used, cusum_{x,y,z}) to this Parquet file")
def detect_command(telemetry, tle, mission, calibration, eop, recipe, quiet, log_json, output, flags_path):
    """Disturbance detection alone (CUSUM log-likelihood test on the filter innovations,
    thesis eq. 7.11-7.12, plus the smoothed-attitude anomaly test) from a calibration.json."""
    import numpy as np
    import pyarrow as pa

    from .. import products as P
    from ..io.atomic import write_parquet_atomic
    from ..logsetup import setup_logging
    from ..pipeline import detect_pass

    setup_logging(quiet=quiet, log_json=log_json)
    inp, est, events = detect_pass(telemetry, tle, mission, calibration_path=calibration, eop_path=eop,
                                   recipe=recipe)
    meta = P.provenance(inputs=dict(inp.paths), stage="detect")
    P.write_events(output, P.events_table(events), meta)
    if flags_path is not None:
        cols = {"time": pa.array(inp.t_ns, pa.int64()).cast(P.TIME_TYPE), "disturbed": pa.array(est.disturbed),
                "used": pa.array(est.used)}
        for i, a in enumerate("xyz"):
            cols[f"cusum_{a}"] = pa.array(np.asarray(est.cusum[:, i], float))
        write_parquet_atomic(flags_path, pa.table(cols), meta)
    if not quiet:
        n = sum(e.kind == "disturbance" for e in events)
        click.echo(f"{n} disturbance interval(s), {100 * est.disturbed.mean():.1f} % of samples flagged; "
                   f"events in {output}")
