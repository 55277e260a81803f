"""Command-line interface: thin click commands that parse, call a stage or the pipeline, print.

Each sub-command lives in its own module and is registered here; no science happens in the CLI.
"""

from __future__ import annotations

import importlib
import os
import sys

import click

from .. import __version__
from ..errors import ReconError

# Before a sub-command imports numpy (read once, at numpy's import; nothing above loads it): no
# transparent-huge-page advice on numpy's large arrays.  With the usual Linux THP setting
# (enabled=madvise, defrag=madvise) the first touch of each advised 2 MB region may compact memory
# synchronously; `recon run` on a day allocates a few GB of short-lived (N, n, n) covariance
# arrays, and on the 2-core bench machine that cost 1.5-2.5 s of system time
# (benchmarks/bench_run_day.py, process 8.5 s -> 6.4 s).  Results are bit-identical.  A value the
# user set is kept; the library (import recon...) does not touch it.
os.environ.setdefault("NUMPY_MADVISE_HUGEPAGE", "0")


class _Group(click.Group):
    """Turns :class:`ReconError` into a one-line message on stderr and exit status 2, and loads
    each sub-command's module on first use (:data:`recon.cli._commands.COMMAND_MODULES`)."""

    def list_commands(self, ctx):
        from ._commands import COMMAND_MODULES

        return sorted(set(super().list_commands(ctx)) | set(COMMAND_MODULES))

    def get_command(self, ctx, name):
        from ._commands import COMMAND_MODULES

        if name not in self.commands and name in COMMAND_MODULES:
            importlib.import_module(f"{__name__}.{COMMAND_MODULES[name]}")
        return super().get_command(ctx, name)

    def format_commands(self, ctx, formatter):
        """The command list of ``recon --help`` from :data:`recon.cli._commands.COMMAND_SUMMARY`,
        without importing the sub-command modules."""
        from ._commands import COMMAND_SUMMARY

        names = self.list_commands(ctx)
        if not names:
            return
        limit = formatter.width - 6 - max(len(n) for n in names)
        rows = []
        for name in names:
            cmd = self.commands.get(name)
            if cmd is not None:
                if cmd.hidden:
                    continue
                text = cmd.get_short_help_str(limit)
            else:
                text = click.utils.make_default_short_help(COMMAND_SUMMARY.get(name, ""), limit)
            rows.append((name, text))
        with formatter.section("Commands"):
            formatter.write_dl(rows)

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



def entry() -> None:
    """The ``recon`` console script: :func:`main`, then the process ends without the interpreter's
    teardown once the exit handlers have run and the output streams are flushed.

    Finalising the imported modules (numpy, scipy, numba, pyarrow, pandas) took 0.35-0.55 s after
    a day's ``recon run`` on the 2-core bench machine (strace: about 0.25 s of object deallocation,
    then the joins of library threads), against 0.02 s for a bare interpreter.  Every product is
    written, closed and renamed into place before the command returns, and the ``atexit``
    handlers (the log's shutdown among them) still run.  An uncaught exception ends the process
    the usual way, with its traceback."""
    import atexit

    try:
        main()
        code = 0
    except SystemExit as e:
        code = e.code
    if code is None:
        code = 0
    elif not isinstance(code, int):
        print(code, file=sys.stderr)
        code = 1
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (recon ... | head): nothing left to write to
            pass
    os._exit(code)
