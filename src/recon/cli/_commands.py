"""Which module defines each sub-command; :class:`recon.cli._Group` imports a module only when
its command is invoked (``recon run`` then does not pay for the simulator's scipy.signal import,
0.8 s of a 2.3 s start-up), and ``recon --help`` imports them all."""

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
