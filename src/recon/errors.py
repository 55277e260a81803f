"""One exception hierarchy for recon.

Every message says what is wrong *and* how to fix it; where the problem sits in a file the
message names the file, line and column.  Input validation never uses ``assert``.

    ReconError
    ├── InputError            bad user input (files, values)
    │   ├── TLEFormatError    a TLE/OMM that does not parse or fails its checksum
    │   ├── TelemetryError    telemetry that cannot be read as a table of samples
    │   ├── EOPError          an Earth-orientation file that does not parse or does not cover
    │   └── OutOfRangeError   a date or value outside a model's validity (e.g. IGRF-14)
    ├── ConfigError           mission file / pipeline recipe keys or values
    └── ConvergenceError      an estimator that cannot produce an honest answer
"""

from __future__ import annotations


class ReconError(Exception):
    """Base class of every error recon raises on purpose."""


class InputError(ReconError, ValueError):
    """User input that cannot be processed."""


class TLEFormatError(InputError):
    """A two-/three-line element set or OMM record that is malformed."""


class TelemetryError(InputError):
    """Telemetry that cannot be read as a table of timed samples."""


class EOPError(InputError):
    """An IERS Earth-orientation file that does not parse or does not cover the epochs."""


class OutOfRangeError(InputError):
    """A value (typically a date) outside the validity of a model."""


class ConfigError(ReconError, ValueError):
    """A mission file or pipeline recipe with unknown keys or bad values."""


class ConvergenceError(ReconError, RuntimeError):
    """An estimator that did not converge to an answer it can vouch for."""


class MemoryBudgetError(ReconError, MemoryError):
    """A pass whose estimator working set would not fit in the memory available (raised before
    anything large is allocated, instead of the system's out-of-memory killer mid-run)."""


def where(path: object, line: int | None = None, column: int | None = None) -> str:
    """Format a location ``path:line:column`` (1-based) for messages."""
    s = str(path)
    if line is not None:
        s += f":{line}"
        if column is not None:
            s += f":{column}"
    return s
