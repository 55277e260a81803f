"""recon: offline spacecraft attitude reconstruction from magnetometer telemetry.

The method follows T. Bak, "Spacecraft Attitude Determination - a Magnetometer Approach"
(Aalborg University, 1999): attitude-independent calibration, CUSUM detection of
field-aligned-current disturbances, a multiplicative quaternion EKF with a spin-axis
inertia state and a Rauch-Tung-Striebel smoother.

Conventions (time, frames, quaternions, units) are stated once in ``docs/conventions.md``.
"""

__version__ = "0.1.0"
