"""Dask distributed: a LocalCluster on loopback produces the same products as the serial run."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from conftest import RUNNER, cli_env

from recon.batch import run_batch
from recon.io.dataset import attitude_files

distributed = pytest.importorskip("distributed")

RECON = [str(Path(sys.executable).parent / "recon")]


@pytest.fixture(scope="module")
def cluster():
    # threads in this process (the runner is importable here), real TCP on loopback only
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp",
                                  host="127.0.0.1", dashboard_address=None) as c:
        yield c


def _products(out: Path) -> dict[str, object]:
    return {f.relative_to(out).as_posix(): pq.read_table(f).replace_schema_metadata(None) for f in attitude_files(out)}


def test_dask_client_same_products_as_serial(passes_dir, tmp_path, cluster):
    serial = run_batch(passes_dir, tmp_path / "serial", workers=1, runner=RUNNER)
    with distributed.Client(cluster) as client:
        dask = run_batch(passes_dir, tmp_path / "dask", client=client, runner=RUNNER)
    assert sorted(dask.processed) == sorted(serial.processed) == ["p1", "p2", "p3"]
    assert list(dask.failed) == list(serial.failed) == ["bad"]
    a, b = _products(tmp_path / "serial"), _products(tmp_path / "dask")
    assert list(a) == list(b) and len(a) == 3
    for k in a:
        assert a[k].equals(b[k]), k
    # a second run through Dask is idempotent too
    with distributed.Client(cluster) as client:
        again = run_batch(passes_dir, tmp_path / "dask", client=client, runner=RUNNER)
    assert again.processed == [] and sorted(again.skipped) == ["p1", "p2", "p3"]


def test_cli_scheduler_address(passes_dir, tmp_path, cluster):
    addr = cluster.scheduler_address
    assert addr.startswith("tcp://127.0.0.1:")
    out = tmp_path / "out"
    r = subprocess.run(RECON + ["batch", str(passes_dir), "--out", str(out), "--scheduler", addr, "--runner", RUNNER],
                       capture_output=True, text=True, env=cli_env(), timeout=180)
    assert r.returncode == 1 and "bad" in r.stderr, r.stderr
    assert len(attitude_files(out)) == 3
