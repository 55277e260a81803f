"""Logging and progress for the command line: humans get a progress bar, machines JSON lines.

Every long-running command takes the same three switches (see :func:`logging_options`):

* default: ``INFO`` messages as plain text on stderr; a progress bar on stderr **only when
  stderr is a TTY** (so cron mails and CI logs stay clean);
* ``--quiet``: only warnings and errors, no progress bar;
* ``--log-json``: one JSON object per line on stderr (``ts``, ``level``, ``logger``, ``msg`` and
  any ``extra=`` fields), no progress bar — for log shippers and supervisors.

Library code logs through ``logging.getLogger("recon.<module>")`` and reports progress through a
plain callable ``progress(done, total, label)``; it never prints. :func:`make_progress` builds
that callable for the CLI.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import sys
import time
from typing import Any, Callable, TextIO

ProgressFn = Callable[[int, int, str], None]

#: attributes of a LogRecord that are not user ``extra=`` fields
_STD_ATTRS = set(vars(logging.LogRecord("", 0, "", 0, "", (), None))) | {"message", "asctime", "taskName"}


class JsonLineFormatter(logging.Formatter):
    """Format a record as one JSON object: ``ts`` (ISO 8601 UTC), ``level``, ``logger``, ``msg``."""

    def format(self, record: logging.LogRecord) -> str:  # noqa: D102
        d: dict[str, Any] = {
            "ts": _dt.datetime.fromtimestamp(record.created, _dt.timezone.utc).isoformat(timespec="milliseconds"),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for k, v in vars(record).items():
            if k not in _STD_ATTRS and not k.startswith("_"):
                d[k] = v if isinstance(v, (str, int, float, bool, type(None), list, dict)) else str(v)
        if record.exc_info:
            d["exc"] = self.formatException(record.exc_info)
        return json.dumps(d, sort_keys=False, default=str)


def setup_logging(*, quiet: bool = False, log_json: bool = False, verbose: bool = False,
                  stream: TextIO | None = None) -> logging.Logger:
    """Configure the ``recon`` logger for a CLI run and return it.

    Replaces any handler installed by an earlier call, so it is safe to call once per command.
    """
    logger = logging.getLogger("recon")
    for h in list(logger.handlers):
        logger.removeHandler(h)
    h = logging.StreamHandler(stream or sys.stderr)
    if log_json:
        h.setFormatter(JsonLineFormatter())
    else:
        h.setFormatter(logging.Formatter("recon: %(message)s"))
    logger.addHandler(h)
    logger.setLevel(logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO)
    logger.propagate = False
    # warnings.warn (stale element sets, leap-second table age) go the same way, JSON included
    logging.captureWarnings(True)
    pw = logging.getLogger("py.warnings")
    for old in list(pw.handlers):
        pw.removeHandler(old)
    pw.addHandler(h)
    pw.propagate = False
    return logger


class ProgressBar:
    """A one-line text progress bar redrawn in place with ``\\r`` (TTY only)."""

    def __init__(self, stream: TextIO, width: int = 30):
        self.stream = stream
        self.width = width
        self.t0 = time.monotonic()
        self._last = 0.0

    def __call__(self, done: int, total: int, label: str = "") -> None:
        now = time.monotonic()
        if done < total and now - self._last < 0.1:  # redraw at most 10 times a second
            return
        self._last = now
        frac = 0.0 if total <= 0 else min(1.0, done / total)
        n = int(round(frac * self.width))
        el = now - self.t0
        eta = "" if done == 0 or done >= total else f" eta {el / done * (total - done):5.0f}s"
        self.stream.write(f"\r[{'#' * n}{'.' * (self.width - n)}] {done}/{total} {label[:30]:<30}{eta}")
        if done >= total:
            self.stream.write("\n")
        self.stream.flush()


def make_progress(*, quiet: bool = False, log_json: bool = False, stream: TextIO | None = None) -> ProgressFn | None:
    """A progress callable for long runs, or ``None`` when no bar should be drawn.

    A bar is drawn only on an interactive stderr and never with ``--quiet`` or ``--log-json``.
    """
    s = stream or sys.stderr
    if quiet or log_json or not getattr(s, "isatty", lambda: False)():
        return None
    return ProgressBar(s)


def logging_options(f):
    """Click decorator adding ``--quiet`` and ``--log-json`` to a command."""
    import click

    f = click.option("--log-json", is_flag=True, help="Log JSON lines on stderr (for machines); no progress bar.")(f)
    f = click.option("--quiet", "-q", is_flag=True, help="Only warnings and errors; no progress bar.")(f)
    return f
