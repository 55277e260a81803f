"""Which module defines each sub-command; :class:`recon.cli._Group` imports a module only when
its command is invoked (``recon run`` then does not pay for the simulator's scipy.signal import,
0.8 s of a 2.3 s start-up); ``recon --help`` lists them from :data:`COMMAND_SUMMARY` without
importing them (1.6 s -> 0.1 s; ``tests/test_pipeline.py`` checks each summary against the
command's own docstring)."""

# command name -> module of recon.cli that registers it on recon.cli.main
COMMAND_MODULES = {
    "batch": "batch",
    "calibrate": "calibrate",
    "detect": "stages",
    "estimate": "stages",
    "field": "field",
    "imu": "imu",
    "orbit": "orbit",
    "run": "run",
    "simulate": "simulate",
    "watch": "watch",
}

# command name -> its short help (click's first sentence of the docstring), for ``recon --help``
# (kept equal to the commands' own by a test)
COMMAND_SUMMARY = {
    "batch": "Process every pass folder in PASSES (or listed in a manifest) into the dataset at --out.",
    "calibrate": "Attitude-independent magnetometer calibration (offsets, gains, non-orthogonality).",
    "detect": "Disturbance detection alone (CUSUM log-likelihood test on the filter innovations, thesis eq.",
    "estimate": "Estimation stage alone: MEKF + RTS smoother from a given calibration.json.",
    "field": "IGRF-14 main field at the points of IN.csv.",
    "imu": "Estimate the body orientation of an IMU LOG.csv in local NED.",
    "orbit": "Orbit ephemeris from element sets (TLE or OMM) on a regular UTC time grid.",
    "run": "Reconstruct the attitude of one pass from raw magnetometer telemetry and TLEs.",
    "simulate": ("Simulate one pass of SCENARIO and write DIR/telemetry.parquet, tle.txt, mission.toml (what a "
                 "user gets) and DIR/truth.parquet, truth.json (the truth)."),
    "watch": "Process pass folders appearing in INBOX into the dataset at --out, with a durable ledger.",
}
