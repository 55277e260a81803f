"""BROAD benchmark: recon's gyro estimators next to ahrs' Madgwick/Mahony and VQF, one process.

Trial: ``../shared/data/broad/02_undisturbed_slow_rotation_B.hdf5`` (Laidig, Caruso, Cereatti,
Seel, "BROAD - A Benchmark for Robust Inertial Orientation Estimation", Data 6(7) 2021,
CC BY 4.0). Scoring as the BROAD paper: remove the constant heading offset between estimate and
optical frame (circular mean of the vertical twist of ``q_est q_ref^-1``), then RMS of the total
rotation error over ``movement`` samples with a valid (non-NaN) reference. All estimates are
brought to a z-up frame first: recon's NED output via ``ned_to_enu``; ahrs' Madgwick/Mahony and
VQF already use a z-up earth frame (x = magnetic north), which differs from ENU by a heading
rotation only, removed with the offset.

Usage: ``.venv/bin/python benchmarks/bench_broad.py [TRIAL.hdf5 ...]``
Prints a table of total / heading / inclination RMSE (deg), run time and the ratios to online VQF,
offline VQF and Madgwick; then the same trial with an added magnetic disturbance (attached and
earth-fixed magnet) for recon and VQF.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import h5py
import numpy as np

from recon.gyro import ImuOptions, estimate_imu
from recon.gyro.common import heading_invariant_error_deg, ned_to_enu

DEFAULT = Path(__file__).resolve().parents[2] / "shared" / "data" / "broad" / "02_undisturbed_slow_rotation_B.hdf5"


def load(path):
    with h5py.File(path, "r") as f:
        d = {k: f[k][()] for k in ("imu_gyr", "imu_acc", "imu_mag", "opt_quat", "movement")}
        d["rate_hz"] = float(f.attrs["sampling_rate"])
    d["q_ref"] = d["opt_quat"][:, [1, 2, 3, 0]]  # w-first -> scalar-last, body -> ENU
    d["movement"] = d["movement"].astype(bool)
    return d


def wfirst_to_xyzw(q):
    return np.asarray(q)[:, [1, 2, 3, 0]]


def _q0_nwu(acc, mag, gyr):
    """TRIAD start for ahrs' filters, in their z-up, x-north frame (w first)."""
    from recon.gyro.common import F_UP_NED, estimate_dip_rad, mag_ref_ned
    from recon.gyro.wahba import triad
    from recon.rotations import quat_multiply

    dip, _ = estimate_dip_rad(acc, mag, gyr)
    q_ned = triad(acc[:1], mag[:1], F_UP_NED, mag_ref_ned(dip))[0]
    q_nwu = quat_multiply(np.array([1.0, 0.0, 0.0, 0.0]), q_ned)  # NED -> NWU: 180 deg about x
    return q_nwu[[3, 0, 1, 2]]


def run_all(d):
    gyr, acc, mag, fs = d["imu_gyr"], d["imu_acc"], d["imu_mag"], d["rate_hz"]
    gyr, acc, mag = (np.ascontiguousarray(x) for x in (gyr, acc, mag))
    t = np.arange(len(gyr)) / fs
    # compile the numba loops outside the timing
    for m in ("csmo", "akf"):
        estimate_imu(t[:50], gyr[:50], acc[:50], mag[:50], m)
    out = {}

    def timed(name, fn):
        t0 = time.perf_counter()
        q = fn()
        out[name] = (q, time.perf_counter() - t0)

    for m in ("triad", "quest"):
        timed(f"recon {m}", lambda m=m: ned_to_enu(estimate_imu(t, gyr, acc, mag, m).q_ned_from_body))
    for m in ("csmo", "akf"):
        timed(f"recon {m} causal", lambda m=m: ned_to_enu(
            estimate_imu(t, gyr, acc, mag, m, ImuOptions(smooth=False)).q_ned_from_body))
        timed(f"recon {m} fw-bw", lambda m=m: ned_to_enu(estimate_imu(t, gyr, acc, mag, m).q_ned_from_body))

    from ahrs.filters import Madgwick, Mahony
    import vqf

    q0 = _q0_nwu(acc, mag, gyr)
    # ahrs defaults (Madgwick gain 0.041 MARG; Mahony k_P 1, k_I 0.3); its magnetometer in nT
    timed("ahrs Madgwick", lambda: wfirst_to_xyzw(Madgwick(gyr=gyr, acc=acc, mag=mag * 1000.0, frequency=fs, q0=q0).Q))
    timed("ahrs Mahony", lambda: wfirst_to_xyzw(Mahony(gyr=gyr, acc=acc, mag=mag * 1000.0, frequency=fs, q0=q0).Q))
    timed("vqf VQF (online)", lambda: wfirst_to_xyzw(vqf.VQF(1.0 / fs).updateBatch(gyr, acc, mag)["quat9D"]))
    timed("vqf offlineVQF", lambda: wfirst_to_xyzw(vqf.offlineVQF(gyr, acc, mag, 1.0 / fs)["quat9D"]))
    return out


def main(argv):
    paths = [Path(p) for p in argv] or [DEFAULT]
    for p in paths:
        d = load(p)
        res = run_all(d)
        scores = {k: heading_invariant_error_deg(q, d["q_ref"], d["movement"]) for k, (q, _) in res.items()}
        on = scores["vqf VQF (online)"]["total_rmse_deg"]
        off = scores["vqf offlineVQF"]["total_rmse_deg"]
        mad = scores["ahrs Madgwick"]["total_rmse_deg"]
        print(f"\n{p.name}: {len(d['imu_gyr'])} samples at {d['rate_hz']:.3f} Hz; heading-offset-invariant "
              "RMSE over movement samples (deg)")
        print(f"{'method':20s} {'total':>7s} {'head':>7s} {'incl':>7s} {'offset':>8s} {'/VQF':>6s} {'/offVQF':>8s} "
              f"{'/Madg':>6s} {'time s':>7s}")
        for k, (q, dt) in res.items():
            s = scores[k]
            tot = s["total_rmse_deg"]
            print(f"{k:20s} {tot:7.2f} {s['heading_rmse_deg']:7.2f} {s['inclination_rmse_deg']:7.2f} "
                  f"{s['heading_offset_deg']:8.1f} {tot / on:6.2f} {tot / off:8.2f} {tot / mad:6.2f} {dt:7.2f}")
        disturbance_check(d)


def disturbance_check(d):
    """Robustness on the same real trial with a magnetic disturbance added for 40 s of movement:
    a body-fixed 19 uT offset (magnet on the sensor) and an earth-fixed 14 uT one (a magnet in
    the room; rotated into the body with the optical reference). Not BROAD's own disturbed
    trials - those are not stored here - but the same two kinds of disturbance."""
    from recon import rotations as rot
    import vqf

    gyr, acc, mag = (np.ascontiguousarray(d[k]) for k in ("imu_gyr", "imu_acc", "imu_mag"))
    fs = d["rate_hz"]
    t = np.arange(len(gyr)) / fs
    seg = (t > 60) & (t < 100)
    qr = d["q_ref"]
    m1 = mag.copy()
    m1[seg] += np.array([15.0, -10.0, 5.0])
    m2 = mag.copy()
    idx = np.flatnonzero(seg & np.isfinite(qr).all(axis=1))
    m2[idx] += rot.quat_rotate(rot.quat_conj(qr[idx]), np.broadcast_to([10.0, 10.0, 0.0], (len(idx), 3)))
    print("\nsame trial with an added magnetic disturbance (total RMSE, deg):")
    print(f"{'case':28s} {'csmo c':>7s} {'csmo fb':>7s} {'akf c':>7s} {'akf fb':>7s} {'VQF':>7s} {'offVQF':>7s}")
    for name, mm in (("attached magnet 19 uT", m1), ("earth-fixed magnet 14 uT", m2)):
        row = []
        for m in ("csmo", "akf"):
            for sm in (False, True):
                q = ned_to_enu(estimate_imu(t, gyr, acc, mm, m, ImuOptions(smooth=sm)).q_ned_from_body)
                row.append(heading_invariant_error_deg(q, qr, d["movement"])["total_rmse_deg"])
        for q in (wfirst_to_xyzw(vqf.VQF(1.0 / fs).updateBatch(gyr, acc, mm)["quat9D"]),
                  wfirst_to_xyzw(vqf.offlineVQF(gyr, acc, mm, 1.0 / fs)["quat9D"])):
            row.append(heading_invariant_error_deg(q, qr, d["movement"])["total_rmse_deg"])
        print(f"{name:28s} " + " ".join(f"{v:7.2f}" for v in row))


if __name__ == "__main__":
    main(sys.argv[1:])
