"""``recon imu``: body orientation in local NED from an IMU log (contract v1)."""

from __future__ import annotations

import math
from dataclasses import asdict, replace
from pathlib import Path

import click
import numpy as np
import pyarrow as pa

from .. import __version__
from ..products import file_sha256
from ..gyro import IMU_METHODS, ImuOptions, estimate_imu
from ..io.atomic import write_parquet_atomic
from ..io.imu import read_imu_csv
from . import main

_AKF0 = ImuOptions().akf  # the IMU defaults (noise stated at 100 Hz)


@main.command("imu")
@click.argument("log", type=click.Path(dir_okay=False, path_type=Path))
@click.option("-o", "--output", "out", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Output Parquet file: time, qx, qy, qz, qw (body -> local NED, magnetic north).")
@click.option("--method", type=click.Choice(IMU_METHODS), default="csmo", show_default=True,
              help="csmo: Fourati 2010 sliding-mode observer; akf: adaptive-noise Kalman filter with gyro "
                   "bias; triad / quest: per-sample two-vector attitude (no gyro).")
@click.option("--causal", is_flag=True, help="Forward filter only (default: offline forward-backward).")
@click.option("--incl-bw-rad-s", type=float, default=ImuOptions.csmo_incl_bw_rad_s, show_default=True,
              help="csmo: inclination (accelerometer) bandwidth K, rad/s (time constant 1/K).")
@click.option("--head-bw-rad-s", type=float, default=ImuOptions.csmo_head_bw_rad_s, show_default=True,
              help="csmo: heading (magnetometer) bandwidth K, rad/s.")
@click.option("--acc-sigma", type=float, default=_AKF0.sigma1_0, show_default=True,
              help="akf: base accelerometer direction noise (unit-vector 1-sigma at 100 Hz), R_a0 = sigma^2.")
@click.option("--acc-kr", type=float, default=_AKF0.k_r_per_rad, show_default=True,
              help="akf: K_R of R_a = R_a0 + K_R * alpha (variance per rad of alpha, at 100 Hz).")
@click.option("--mag-sigma", type=float, default=_AKF0.sigma2, show_default=True,
              help="akf: horizontal magnetic direction noise (1-sigma at 100 Hz).")
@click.option("--gyro-noise", type=float, default=_AKF0.gyro_noise_rad_s_sqrt_hz, show_default=True,
              help="akf: gyro angle random walk, rad/s/sqrt(Hz).")
@click.option("--mag-norm-tol", type=float, default=ImuOptions.mag_norm_tol, show_default=True,
              help="Magnetic disturbance tolerance on |m| relative to its median.")
@click.option("--mag-dip-tol-deg", type=float, default=ImuOptions.mag_dip_tol_deg, show_default=True,
              help="Magnetic disturbance tolerance on the dip angle, deg.")
@click.option("--dip-deg", type=float, default=None,
              help="Magnetic dip (inclination, deg, positive down); default: estimated from the log.")
def imu_command(log, out, method, causal, incl_bw_rad_s, head_bw_rad_s, acc_sigma, acc_kr, mag_sigma,
                gyro_noise, mag_norm_tol, mag_dip_tol_deg, dip_deg):
    """Estimate the body orientation of an IMU LOG.csv in local NED.

    LOG.csv columns: time (seconds or ISO 8601 UTC), gyr_x/y/z (rad/s), acc_x/y/z (m/s^2),
    mag_x/y/z (any unit). The reference field is horizontal magnetic north plus the dip,
    estimated from the data (declination unknown: north is magnetic north). Output quaternions
    are scalar-last, R.apply(v_body) = v_ned; time is written as given.
    """
    data = read_imu_csv(log)
    akf = replace(_AKF0, sigma1_0=acc_sigma, k_r_per_rad=acc_kr, sigma2=mag_sigma,
                  gyro_noise_rad_s_sqrt_hz=gyro_noise)
    opts = ImuOptions(csmo_incl_bw_rad_s=incl_bw_rad_s, csmo_head_bw_rad_s=head_bw_rad_s,
                      mag_norm_tol=mag_norm_tol, mag_dip_tol_deg=mag_dip_tol_deg, smooth=not causal,
                      dip_deg=dip_deg, akf=akf)
    res = estimate_imu(data.t_s, data.gyr_rad_s, data.acc_m_s2, data.mag, method, opts)
    q = res.q_ned_from_body
    if data.time_kind == "iso":
        tcol = pa.array(data.time_ns, type=pa.timestamp("ns", tz="UTC"))
    else:
        tcol = pa.array(data.time_seconds, type=pa.float64())
    table = pa.table({"time": tcol, "qx": q[:, 0], "qy": q[:, 1], "qz": q[:, 2], "qw": q[:, 3]})
    meta = {
        "version": __version__,
        "command": "imu",
        "method": method,
        "frame": "body -> local NED (magnetic north); scalar-last; R.apply(v_body) = v_ned",
        "smoothed": bool(opts.smooth and method in ("csmo", "akf")),
        "options": asdict(opts),
        "mag_dip_deg": math.degrees(res.dip_rad),
        "mag_norm_input_unit": res.mag_norm,
        "mag_used_fraction": float(np.mean(res.mag_used)),
        "input_sha256": file_sha256(log),
        "input": str(log),
    }
    write_parquet_atomic(out, table, meta)
    n_bad = int(np.sum(~np.isfinite(q).all(axis=1)))
    click.echo(f"recon imu: {len(q)} samples, method {method}, dip {math.degrees(res.dip_rad):.1f} deg, "
               f"magnetometer used on {100 * np.mean(res.mag_used):.0f}% -> {out}"
               + (f" ({n_bad} samples without attitude)" if n_bad else ""))
