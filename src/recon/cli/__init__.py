"""Command-line interface: thin click commands that parse, call a stage or the pipeline, print.

Each sub-command lives in its own module and is registered here; no science happens in the CLI.
"""

from __future__ import annotations

import sys

import click

from .. import __version__
from ..errors import ReconError


class _Group(click.Group):
    """Turns :class:`ReconError` into a one-line message on stderr and exit status 2."""

    def invoke(self, ctx):  # noqa: D401
        try:
            return super().invoke(ctx)
        except ReconError as e:
            # one line (the contract): a multi-line message (file excerpt, caret) is joined with " | "
            text = " | ".join(ln.strip() for ln in str(e).splitlines() if ln.strip())
            click.echo(f"recon: error: {text}", err=True)
            sys.exit(2)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="recon")
def main() -> None:
    """recon - spacecraft attitude reconstruction from magnetometer telemetry.

    Times are UTC; frames are named teme, itrs, gcrs, body, sensor, ned; quaternions are
    scalar-last (scipy), body orientation in GCRS. See docs/conventions.md.
    """


# Sub-commands register themselves on `main` when imported.
from . import _commands  # noqa: E402,F401
