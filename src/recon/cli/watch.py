"""``recon watch INBOX --out DIR``: process passes as they are downlinked (see recon.watch)."""

from __future__ import annotations

import json
import sys

import click

from ..batch import DEFAULT_RUNNER
from ..logsetup import logging_options, make_progress, setup_logging
from ..recipe import load_recipe
from ..watch import DEFAULT_MARKER, ledger_summary, watch
from . import main


@main.command("watch")
@click.argument("inbox", type=click.Path(exists=True, file_okay=False))
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Output dataset folder.")
@click.option("--once", is_flag=True, help="Process what is complete now and exit.")
@click.option("--interval", "interval_s", type=click.FloatRange(min=0.05), default=10.0, show_default=True,
              help="Seconds between scans of the inbox.")
@click.option("--settle", "settle_s", type=click.FloatRange(min=0.0), default=30.0, show_default=True,
              help="Seconds a pass folder must stay unchanged to count as complete (without a marker).")
@click.option("--marker", default=DEFAULT_MARKER, show_default=True,
              help="File whose presence marks a pass folder complete.")
@click.option("--require-marker", is_flag=True, help="Only the marker counts; never decide by stable size.")
@click.option("--recipe", default=None, metavar="NAME|FILE", help="Pipeline recipe (pipelines/NAME.toml or a file).")
@click.option("--eop", type=click.Path(exists=True, dir_okay=False), default=None, help="IERS EOP file (finals2000A).")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True, help="Local worker processes.")
@click.option("--max-attempts", type=click.IntRange(min=1), default=3, show_default=True)
@click.option("--retry-delay", "retry_delay_s", type=click.FloatRange(min=0.0), default=60.0, show_default=True,
              help="Back-off before retrying a failed pass (doubles with each attempt).")
@click.option("--status", is_flag=True, help="Print the ledger's counts and failed passes as JSON and exit.")
@click.option("--runner", default=DEFAULT_RUNNER, hidden=True, help="Pipeline entry point module:function.")
@logging_options
def watch_cmd(inbox, out, once, interval_s, settle_s, marker, require_marker, recipe, eop, workers, max_attempts,
              retry_delay_s, status, runner, quiet, log_json):
    """Process pass folders appearing in INBOX into the dataset at --out, with a durable ledger.

    Safe to kill at any moment and restart. With --once, exit status 1 if any pass failed.
    """
    if status:
        click.echo(json.dumps(ledger_summary(out), indent=2, sort_keys=True))
        return
    setup_logging(quiet=quiet, log_json=log_json)
    rec = load_recipe(recipe) if recipe else None
    rep = watch(inbox, out, once=once, interval_s=interval_s, settle_s=settle_s, marker=marker,
                require_marker=require_marker, recipe=rec, eop=eop, runner=runner, workers=workers,
                max_attempts=max_attempts, retry_delay_s=retry_delay_s,
                progress=make_progress(quiet=quiet, log_json=log_json))
    if once and rep.failed:
        for pid, err in rep.failed.items():
            click.echo(f"recon: failed: {pid}: {err}", err=True)
        sys.exit(1)
