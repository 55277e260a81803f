"""Sensor models of the simulator (thesis section 5.3.2): magnetometer, gyro, Sun sensor, thermal.

Magnetometer (the calibration model of thesis eq. 7.1 and ``../shared/contract.md``)::

    b_sensor_nT = G @ (raw - o)        <=>      raw = G^-1 @ (b_sensor_nT + noise) + o(T)

``G = E^-1 S``: ``E`` has the unit sensing directions of the three coils as rows, lower
triangular (coil x defines the sensor x axis, coil y lies in the sensor xy plane), i.e. the
non-orthogonality angles; ``S = diag(scale)`` nT per count. The offset ``o(T) = o_0 +
k (T - T_ref)`` drifts with the sensor temperature. Raw values are quantised to whole counts
(stored as float). ``b_sensor = R(q_sb)^T b_body`` with ``R(q_sb).apply(v_sensor) = v_body``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from ..rotations import quat_conj, quat_rotate


@dataclass(frozen=True)
class MagnetometerTruth:
    """True magnetometer parameters: ``gain (3,3)`` nT/count, ``offset_units (3,)`` at
    ``t_ref_C``, ``offset_temp_units_per_C (3,)``, ``sensor_to_body (4,)`` xyzw, white
    ``noise_nT``, ``quantum_units`` (1 = whole counts, 0 = none)."""

    gain: np.ndarray
    offset_units: np.ndarray
    offset_temp_units_per_C: np.ndarray
    sensor_to_body: np.ndarray
    noise_nT: float
    quantum_units: float = 1.0
    t_ref_C: float = 20.0

    def offset_at(self, temp_C: np.ndarray | None, n: int) -> np.ndarray:
        """Offset (N, 3) in counts at temperatures ``temp_C (N,)`` (constant if None)."""
        if temp_C is None:
            return np.broadcast_to(self.offset_units, (n, 3)).copy()
        return self.offset_units[None, :] + (np.asarray(temp_C)[:, None] - self.t_ref_C) * self.offset_temp_units_per_C[None, :]


def gain_matrix(scale_nT_per_unit: np.ndarray, nonorth_rad: np.ndarray) -> np.ndarray:
    """``G = E^-1 diag(scale)`` from per-axis scales (3,) and the three non-orthogonality angles
    ``(a_yx, a_zx, a_zy)`` rad: coil y tilted by a_yx towards x, coil z by a_zx / a_zy."""
    a, b, c = nonorth_rad
    ex = np.array([1.0, 0.0, 0.0])
    ey = np.array([np.sin(a), np.cos(a), 0.0])
    ez = np.array([np.sin(b), np.sin(c), 0.0])
    ez[2] = np.sqrt(1.0 - ez[0] ** 2 - ez[1] ** 2)
    e = np.vstack([ex, ey, ez])
    return np.linalg.inv(e) @ np.diag(scale_nT_per_unit)


def magnetometer_raw(b_body_nT: np.ndarray, mag: MagnetometerTruth, rng: np.random.Generator,
                     temp_C: np.ndarray | None = None) -> np.ndarray:
    """Raw readings (N, 3) counts (float) of the true body field ``b_body_nT (N, 3)``."""
    b = np.asarray(b_body_nT, float)
    b_sensor = quat_rotate(quat_conj(mag.sensor_to_body), b)
    b_sensor = b_sensor + rng.normal(0.0, mag.noise_nT, b.shape)
    raw = b_sensor @ np.linalg.inv(mag.gain).T + mag.offset_at(temp_C, b.shape[0])
    if mag.quantum_units > 0:
        raw = np.round(raw / mag.quantum_units) * mag.quantum_units
    return raw


def calibrate_raw(raw: np.ndarray, gain: np.ndarray, offset_units: np.ndarray, sensor_to_body: np.ndarray) -> np.ndarray:
    """Inverse model: body-frame field (N, 3) nT from raw counts, ``R(q_sb) G (raw - o)``."""
    return quat_rotate(sensor_to_body, (np.asarray(raw, float) - offset_units) @ np.asarray(gain).T)


def first_order_lag(u: np.ndarray, dt_s: float, tau_s: float) -> np.ndarray:
    """Exact discretisation of ``tau dy/dt = u - y`` for input held over each step, starting at
    steady state ``y_0 = u_0``; (N,) -> (N,)."""
    u = np.asarray(u, float)
    if u.size == 0:
        return u.copy()
    a = np.exp(-dt_s / tau_s)
    y, _ = lfilter([1.0 - a], [1.0, -a], u, zi=[a * u[0]])
    return y


def gyro_measurement(w_body_rad_s: np.ndarray, dt_s: float, rng: np.random.Generator, bias0_rad_s: np.ndarray,
                     arw_rad_s_rt_hz: float, bias_rw_rad_s2_rt_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Gyro ``w_meas = w + b + n`` (rad/s, body): white noise of density ``arw`` (std
    ``arw / sqrt(dt)``), bias random walk of density ``bias_rw``. Returns ``(w_meas, bias)`` (N, 3)."""
    w = np.asarray(w_body_rad_s, float)
    steps = rng.normal(0.0, bias_rw_rad_s2_rt_hz * np.sqrt(dt_s), w.shape)
    steps[0] = 0.0
    bias = np.asarray(bias0_rad_s)[None, :] + np.cumsum(steps, axis=0)
    noise = rng.normal(0.0, arw_rad_s_rt_hz / np.sqrt(dt_s), w.shape)
    return w + bias + noise, bias


def sun_sensor(sun_body_unit: np.ndarray, fraction_lit: np.ndarray, boresights_body: np.ndarray,
               half_fov_deg: float, noise_deg: float, rng: np.random.Generator) -> np.ndarray:
    """Measured Sun unit vector (N, 3) body; NaN in eclipse (``fraction_lit < 1``) or when the Sun
    is outside every head's cone ``half_fov_deg`` about ``boresights_body (K, 3)``."""
    s = np.asarray(sun_body_unit, float)
    bs = np.asarray(boresights_body, float)
    bs = bs / np.linalg.norm(bs, axis=1, keepdims=True)
    visible = np.max(s @ bs.T, axis=1) >= np.cos(np.radians(half_fov_deg))
    # small-angle noise: perturb with a random rotation vector, renormalise
    err = rng.normal(0.0, np.radians(noise_deg), s.shape)
    meas = s + np.cross(err, s)
    meas /= np.linalg.norm(meas, axis=1, keepdims=True)
    ok = visible & (np.asarray(fraction_lit) >= 1.0)
    meas[~ok] = np.nan
    return meas
