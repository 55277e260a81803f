"""Shared fixtures: tiny simulated passes for the batch / watch / dataset / Dask tests.

``mechanism_runner`` stands in for ``recon.pipeline.run_pass`` where a test exercises the batch
machinery (ledger, idempotency, failure isolation, publication, kill/restart) rather than the
estimator: it reads the real telemetry, raises the same typed error on unreadable input, and
writes contract products (calibrated field as residual-free body field, identity attitude).
Tests that need the real pipeline use it when ``recon.pipeline`` exists and skip otherwise.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

# Property tests are derandomised: the same examples every run, so a failure reproduces and CI
# cannot go red on a new random draw (the examples still cover the input space; see each test).
settings.register_profile("recon", derandomize=True, deadline=None, print_blob=True)
settings.load_profile("recon")


def make_pass(folder: Path, seed: int, scenario: str = "freja", duration_s: float = 60.0,
              rate_hz: float = 4.0) -> Path:
    """Write a simulated pass (telemetry.parquet, tle.txt, mission.toml; truth removed)."""
    from recon.sim.truth import simulate
    from recon.sim.writer import write_simulation

    sim = simulate(scenario, seed=seed, duration_s=duration_s, rate_hz=rate_hz)
    write_simulation(sim, folder)
    for extra in ("truth.parquet", "truth.json"):
        (folder / extra).unlink(missing_ok=True)
    return folder


def score_product(out_dir: Path, truth_dir: Path) -> tuple[float, float]:
    """``(3-axis RMS error deg, fraction of samples within 3 sigma on every axis)`` of the
    ``attitude.parquet`` in ``out_dir`` against the simulator's ``truth.parquet`` in ``truth_dir``
    (rows matched by time: a product may lack samples, or repeat them)."""
    import pyarrow.parquet as pq

    from recon.validation import attitude_error_body_deg

    a = pq.read_table(Path(out_dir) / "attitude.parquet").to_pandas()
    tr = pq.read_table(Path(truth_dir) / "truth.parquet").to_pandas()
    idx = np.searchsorted(tr["time"].astype("int64").to_numpy(), a["time"].astype("int64").to_numpy())
    e = attitude_error_body_deg(a[["qx", "qy", "qz", "qw"]].to_numpy(), tr[["qx", "qy", "qz", "qw"]].to_numpy()[idx])
    sig = a[["sigma_x_deg", "sigma_y_deg", "sigma_z_deg"]].to_numpy()
    return float(np.sqrt(np.sum(np.mean(e ** 2, axis=0)))), float(np.mean(np.all(np.abs(e) < 3 * sig, axis=1)))


def simulate_run_score(folder: Path, scenario: str, seed: int, duration_s: float, rate_hz: float):
    """Simulate a pass into ``folder``, run ``recon.pipeline.run_pass`` on it and score it
    (:func:`score_product`)."""
    from recon import pipeline
    from recon.sim import simulate, write_simulation

    write_simulation(simulate(scenario, seed=seed, duration_s=duration_s, rate_hz=rate_hz), folder)
    pipeline.run_pass(folder / "telemetry.parquet", folder / "tle.txt", folder / "mission.toml", folder / "out")
    return score_product(folder / "out", folder)


def corrupt_pass(folder: Path, template: Path) -> Path:
    """A pass whose telemetry.parquet is truncated garbage (a failed downlink)."""
    folder.mkdir(parents=True, exist_ok=True)
    for n in ("tle.txt", "mission.toml"):
        shutil.copy(template / n, folder / n)
    good = (template / "telemetry.parquet").read_bytes()
    (folder / "telemetry.parquet").write_bytes(good[: len(good) // 3])
    return folder


@pytest.fixture(scope="session")
def pass_templates(tmp_path_factory) -> dict[str, Path]:
    """Three good 60 s / 4 Hz Freja passes (seeds 1-3), generated once per session."""
    root = tmp_path_factory.mktemp("pass_templates")
    return {f"p{i}": make_pass(root / f"p{i}", seed=i) for i in (1, 2, 3)}


@pytest.fixture
def passes_dir(tmp_path, pass_templates) -> Path:
    """A fresh PASSES folder: p1, p2, p3 good and ``bad`` corrupt."""
    d = tmp_path / "passes"
    for name, src in pass_templates.items():
        shutil.copytree(src, d / name)
    corrupt_pass(d / "bad", pass_templates["p1"])
    return d


@dataclass(frozen=True)
class MechanismResult:
    """Same shape as ``recon.pipeline.PassResult``."""

    out_dir: Path
    attitude_path: Path
    calibration_path: Path
    events_path: Path
    summary: dict


def mechanism_runner(telemetry_path, tle_path, mission_path, out_dir, *, eop_path=None, recipe=None,
                     progress=None) -> MechanismResult:
    """Stand-in for ``run_pass`` (see module docstring).

    Sleeps ``RECON_TEST_RUNNER_SLEEP_S`` seconds (to be killed mid-pass) and raises a
    non-input error for the pass folder named by ``RECON_TEST_FAIL_PASS`` (a transient fault).
    """
    import pyarrow.parquet as pq

    from recon.config import load_mission
    from recon.errors import TelemetryError
    from recon.io.atomic import write_json_atomic
    from recon.products import attitude_table, events_table, gap_events, provenance, write_attitude, write_events

    delay = float(os.environ.get("RECON_TEST_RUNNER_SLEEP_S", "0"))
    if os.environ.get("RECON_TEST_FAIL_PASS") == Path(telemetry_path).parent.name:
        raise RuntimeError("injected transient failure")
    mission = load_mission(mission_path)
    try:
        t = pq.read_table(telemetry_path)
    except Exception as e:  # noqa: BLE001 - pyarrow raises several types for a broken file
        raise TelemetryError(f"{telemetry_path}: not a readable Parquet file ({e})") from None
    t_ns = t.column("time").cast("int64").to_numpy()
    raw = np.stack([t.column(f"mag_{c}").to_numpy() for c in "xyz"], 1)
    b = (raw - mission.magnetometer.offset) @ mission.magnetometer.gain.T
    n = len(t_ns)
    if delay:
        time.sleep(delay)
    out = Path(out_dir)
    tab = attitude_table(t_ns, np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)), np.zeros((n, 3)), np.full((n, 3), 1.0),
                         np.zeros(n, bool), np.zeros(n, bool), b - b.mean(axis=0), mission.inertia.max())
    md = provenance(inputs={"telemetry": telemetry_path, "tle": tle_path, "mission": mission_path},
                    recipe=None if recipe is None else recipe.to_dict(), satellite=mission.name)
    write_attitude(out / "attitude.parquet", tab, md)
    write_events(out / "events.parquet", events_table(gap_events(t_ns)), md)
    write_json_atomic(out / "calibration.json", {"gain_nT_per_unit": mission.magnetometer.gain,
                                                 "offset_units": mission.magnetometer.offset,
                                                 "residual_rms_nT": float(np.std(b))})
    return MechanismResult(out, out / "attitude.parquet", out / "calibration.json", out / "events.parquet",
                           {"satellite": mission.name, "first_sample_ns": int(t_ns[0]), "residual_rms_nT": 0.0,
                            "fraction_used": 1.0, "converged": True})


def have_pipeline() -> bool:
    """True when the real ``recon.pipeline.run_pass`` is importable."""
    try:
        from recon.pipeline import run_pass  # noqa: F401
    except ImportError:
        return False
    return True


def snapshot(root: Path) -> dict[str, tuple[int, int, str]]:
    """Every file under ``root`` (hidden ones too): relative path -> (size, mtime_ns, sha256)."""
    import hashlib

    out = {}
    for p in sorted(Path(root).rglob("*")):
        if p.is_file():
            st = p.stat()
            out[p.relative_to(root).as_posix()] = (st.st_size, st.st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest())
    return out


RUNNER = "conftest:mechanism_runner"


def cli_env(**extra: str) -> dict[str, str]:
    """Environment for a ``recon`` subprocess that can import this conftest as the runner."""
    env = dict(os.environ)
    here = str(Path(__file__).parent)
    env["PYTHONPATH"] = here + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.update(extra)
    return env
