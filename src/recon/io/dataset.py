"""Multi-pass products as one Hive-partitioned Parquet dataset.

Layout under the output root ``DIR``::

    DIR/satellite=FREJA/date=1994-04-10/orbit=07421/pass=<pass id>/attitude.parquet
                                                                  /events.parquet
                                                                  /calibration.json
                                                                  /pass.json      (what was made from what)
    DIR/.recon/ledger.sqlite                                      (see recon.ledger)

``satellite`` is the mission's satellite name, ``date`` the UTC date of the first sample,
``orbit`` the revolution number at the first sample (element set's revolution number at epoch
plus the ascending nodes crossed since, five digits), ``pass`` the pass folder's name (so two
downlinks of the same orbit never overwrite each other). The ``attitude`` files read back as one
table with the partition keys as columns::

    pyarrow: recon.io.dataset.attitude_dataset(DIR).to_table()
    DuckDB:  SELECT * FROM read_parquet('DIR/**/attitude.parquet', hive_partitioning = true)
    polars:  pl.scan_parquet('DIR/**/attitude.parquet', hive_partitioning=True)

A pass is published by moving its finished files from a staging folder into its partition
(``os.replace`` per file, same file system), so a reader never sees a half-written file.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import re
import shutil
from pathlib import Path
from typing import Any, Mapping

import pyarrow as pa
import pyarrow.dataset as pads

from ..errors import InputError
from .atomic import write_json_atomic

PRODUCT_FILES = ("attitude.parquet", "events.parquet", "calibration.json", "attitude.aem", "report")
STATE_DIR = ".recon"

_SAFE = re.compile(r"[^A-Za-z0-9._+-]")


def safe_value(s: str) -> str:
    """A partition value that is a valid single path component (no ``/``, ``=``, spaces)."""
    v = _SAFE.sub("_", str(s).strip()) or "UNKNOWN"
    return v.lstrip(".") or "UNKNOWN"


def partition_dir(root: str | Path, satellite: str, first_ns: int, orbit: int | None, pass_id: str) -> Path:
    """``root/satellite=S/date=YYYY-MM-DD/orbit=NNNNN/pass=P`` for a pass."""
    date = (_dt.datetime(1970, 1, 1) + _dt.timedelta(microseconds=int(first_ns) // 1000)).strftime("%Y-%m-%d")
    orb = "unknown" if orbit is None else f"{int(orbit):05d}"
    return (Path(root) / f"satellite={safe_value(satellite)}" / f"date={date}" / f"orbit={orb}"
            / f"pass={safe_value(pass_id)}")


def publish(staging: str | Path, dest: str | Path, manifest: Mapping[str, Any]) -> dict[str, str]:
    """Move the product files of ``staging`` into ``dest`` and write ``dest/pass.json`` last.

    Returns ``{relative path under dest: sha256}`` of what was published. Files already in
    ``dest`` from an earlier run of the same pass are replaced; ``pass.json`` is written last so
    its presence means the partition is complete.
    """
    from ..products import file_sha256

    src, dst = Path(staging), Path(dest)
    dst.mkdir(parents=True, exist_ok=True)
    published: dict[str, str] = {}
    old = dst / "pass.json"
    if old.exists():
        old.unlink()  # the partition is incomplete until the new manifest lands
    for p in sorted(src.rglob("*")):
        if p.is_dir() or p.name.startswith(".tmp-"):
            continue
        rel = p.relative_to(src)
        target = dst / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        published[rel.as_posix()] = file_sha256(p)
        os.replace(p, target)
    for p in sorted(dst.rglob("*"), reverse=True):  # files of an earlier product set, not remade
        rel = p.relative_to(dst).as_posix()
        if p.is_file() and rel not in published and rel != "pass.json":
            p.unlink()
        elif p.is_dir() and not any(p.iterdir()):
            p.rmdir()
    write_json_atomic(dst / "pass.json", {**dict(manifest), "products": published})
    return published


def attitude_files(root: str | Path) -> list[Path]:
    """All published ``attitude.parquet`` files under ``root`` (state and staging folders excluded)."""
    r = Path(root)
    return sorted(p for p in r.rglob("attitude.parquet")
                  if not any(part.startswith(".") for part in p.relative_to(r).parts))


def attitude_dataset(root: str | Path) -> pads.Dataset:
    """A ``pyarrow.dataset`` over every pass's attitude file, Hive partition keys as columns."""
    files = attitude_files(root)
    if not files:
        raise InputError(f"no attitude.parquet under {root}; run `recon batch` into it first")
    part = pads.partitioning(
        pa.schema([("satellite", pa.string()), ("date", pa.string()), ("orbit", pa.string()), ("pass", pa.string())]),
        flavor="hive")
    return pads.dataset([str(f) for f in files], format="parquet", partitioning=part, partition_base_dir=str(root))


def events_dataset(root: str | Path) -> pads.Dataset:
    """A ``pyarrow.dataset`` over every pass's events file."""
    r = Path(root)
    files = sorted(p for p in r.rglob("events.parquet") if not any(x.startswith(".") for x in p.relative_to(r).parts))
    part = pads.partitioning(
        pa.schema([("satellite", pa.string()), ("date", pa.string()), ("orbit", pa.string()), ("pass", pa.string())]),
        flavor="hive")
    return pads.dataset([str(f) for f in files], format="parquet", partitioning=part, partition_base_dir=str(r))


def read_manifest(dest: str | Path) -> dict[str, Any] | None:
    """The ``pass.json`` of a partition, or None when absent/unreadable (= incomplete)."""
    try:
        return json.loads((Path(dest) / "pass.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None


def verify_partition(dest: str | Path, products: Mapping[str, str]) -> bool:
    """True when every file in ``products`` exists in ``dest`` with that SHA-256."""
    from ..products import file_sha256

    d = Path(dest)
    for rel, h in products.items():
        p = d / rel
        if not p.is_file() or file_sha256(p) != h:
            return False
    return True


def remove_partition(dest: str | Path) -> None:
    """Delete a pass partition (used when a pass's inputs changed and its partition moved)."""
    shutil.rmtree(dest, ignore_errors=True)


def orbit_number_from_tle(tle_text: str, t_ns: int) -> int | None:
    """Revolution number at ``t_ns`` from the element set nearest in epoch.

    NORAD's revolution number at epoch (line 2, columns 64-68) counts ascending nodes; the
    nodes crossed between the epoch and ``t_ns`` are counted with the mean argument of latitude
    ``u = omega + M`` advanced at the mean motion (the J2 drift of omega is ignored: < 0.05 rev
    over the 3 days an element set is used, so only samples within that of a node can be off).
    Used only when ``recon.orbit.orbit_number`` is not available.
    """
    try:
        from sgp4.api import Satrec
    except ImportError:  # pragma: no cover - sgp4 is a dependency
        return None
    lines = [ln.rstrip() for ln in str(tle_text).splitlines() if ln.strip()]
    best = None
    for i in range(len(lines) - 1):
        if lines[i].startswith("1 ") and lines[i + 1].startswith("2 "):
            try:
                sat = Satrec.twoline2rv(lines[i], lines[i + 1])
                rev = int(lines[i + 1][63:68])
            except (ValueError, IndexError):
                continue
            epoch_ns = round((sat.jdsatepoch - 2440587.5 + sat.jdsatepochF) * 86400e9)
            age = abs(int(t_ns) - epoch_ns)
            if best is None or age < best[0]:
                best = (age, sat, rev, epoch_ns)
    if best is None:
        return None
    _, sat, rev, epoch_ns = best
    n_rad_min = sat.no_kozai  # rad/min
    u0 = (sat.argpo + sat.mo) % (2 * math.pi)
    du = n_rad_min * (int(t_ns) - epoch_ns) / 60e9
    return int(rev + math.floor((u0 + du) / (2 * math.pi)))
