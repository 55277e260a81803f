"""``recon simulate SCENARIO --out DIR`` - write a simulated pass (telemetry + truth)."""

from __future__ import annotations

from pathlib import Path

import click

from . import main
from ..sim.scenarios import SCENARIOS


def _scenario_help() -> str:
    lines = "\n".join(f"  {name:8s} {s.summary} (default {s.default_duration_s:g} s at {s.default_rate_hz:g} Hz)"
                      for name, s in SCENARIOS.items())
    return ("Simulate one pass of SCENARIO and write DIR/telemetry.parquet, tle.txt, mission.toml "
            "(what a user gets) and DIR/truth.parquet, truth.json (the truth). Same arguments, same "
            "bytes. Scenarios (docs/scenarios.md):\n\n\b\n" + lines)


@main.command("simulate", help=_scenario_help())
@click.argument("scenario", type=click.Choice(list(SCENARIOS)))
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Output folder (created if missing; the five files are replaced atomically).")
@click.option("--seed", type=click.IntRange(min=0), default=1, show_default=True,
              help="Random seed: the whole pass is reproducible from it.")
@click.option("--duration-s", type=float, default=None, help="Pass length in s (default: the scenario's).")
@click.option("--rate-hz", type=float, default=None, help="Sample rate in Hz (default: the scenario's).")
@click.option("--start", default=None, help="Start time, ISO 8601 UTC, e.g. 2024-03-20T04:00:00Z (default: the scenario's).")
def simulate_cmd(scenario: str, out_dir: Path, seed: int, duration_s: float | None, rate_hz: float | None,
                 start: str | None) -> None:
    from ..sim.truth import simulate
    from ..sim.writer import write_simulation

    sim = simulate(scenario, seed=seed, start=start, duration_s=duration_s, rate_hz=rate_hz)
    write_simulation(sim, out_dir)
    i = sim.info
    ecl = ", ".join(f"{e['kind']} {e['time'][11:19]}" for e in i["eclipse_transitions"]) or "none"
    click.echo(
        f"{scenario}: {i['n_samples']} samples from {i['start'][:19]}Z at {i['rate_hz']:g} Hz -> {out_dir}\n"
        f"  eclipse transitions: {ecl}; disturbed (|FAC| > {i['fac_threshold_nT']:g} nT): "
        f"{100 * i['disturbed_fraction']:.1f} %; user TLE RMS position error {i['tle_rms_position_error_km']:.2f} km"
    )
