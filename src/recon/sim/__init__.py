"""The truth simulator (thesis section 5.3): scenarios, truth dynamics and environment, sensors.

``simulate(name, seed, start, duration_s, rate_hz) -> Simulation`` runs a scenario;
``write_simulation(sim, out_dir)`` writes the contract files. The stages never import ``sim``.
"""

from .scenarios import SCENARIOS, Scenario, get
from .truth import Simulation, simulate, truth_calibration

__all__ = ["SCENARIOS", "Scenario", "Simulation", "get", "simulate", "truth_calibration", "write_simulation"]


def write_simulation(sim, out_dir):
    """Write the contract files of ``sim`` into ``out_dir`` (see :mod:`recon.sim.writer`)."""
    from .writer import write_simulation as _w  # pyarrow only when writing

    return _w(sim, out_dir)
