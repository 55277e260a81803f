"""``recon batch PASSES --out DIR``: many passes into one Parquet dataset (see recon.batch)."""

from __future__ import annotations

import logging
import sys

import click

from ..batch import DEFAULT_RUNNER, run_batch, summary_json
from ..logsetup import logging_options, make_progress, setup_logging
from ..recipe import load_recipe
from . import main


@main.command("batch")
@click.argument("passes", type=click.Path(exists=True))
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Output dataset folder.")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Local worker processes (default: one per CPU; 1 = in this process).")
@click.option("--scheduler", default=None, metavar="ADDRESS",
              help="Run on a Dask distributed scheduler, e.g. tcp://127.0.0.1:8786.")
@click.option("--recipe", default=None, metavar="NAME|FILE", help="Pipeline recipe (pipelines/NAME.toml or a file).")
@click.option("--eop", type=click.Path(exists=True, dir_okay=False), default=None, help="IERS EOP file (finals2000A).")
@click.option("--max-attempts", type=click.IntRange(min=1), default=3, show_default=True,
              help="Retries of a pass that failed for a reason other than bad input.")
@click.option("--runner", default=DEFAULT_RUNNER, hidden=True, help="Pipeline entry point module:function.")
@logging_options
def batch_cmd(passes, out, workers, scheduler, recipe, eop, max_attempts, runner, quiet, log_json):
    """Process every pass folder in PASSES (or listed in a manifest) into the dataset at --out.

    A pass folder holds telemetry.parquet (or telemetry.csv), tle.txt and mission.toml.
    Passes already processed with the same inputs and recipe are skipped and nothing is
    rewritten; a failing pass is named on stderr and the others go on. Exit status 1 if any
    pass failed.
    """
    log = setup_logging(quiet=quiet, log_json=log_json)
    rec = load_recipe(recipe) if recipe else None
    rep = run_batch(passes, out, workers=workers, scheduler=scheduler, recipe=rec, eop=eop, runner=runner,
                    max_attempts=max_attempts, progress=make_progress(quiet=quiet, log_json=log_json))
    msg = (f"batch: {len(rep.processed)} processed, {len(rep.skipped)} up to date, {len(rep.failed)} failed "
           f"in {rep.elapsed_s:.1f} s")
    if log_json:
        log.info(msg, extra={"batch": {k: v for k, v in summary_json(rep).items() if k != "outcomes"}})
    else:
        log.log(logging.WARNING if rep.failed else logging.INFO, msg)  # failures were logged as they came
    sys.exit(1 if rep.failed else 0)


__all__ = ["batch_cmd"]
