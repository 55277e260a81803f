"""Scoring an attitude product against truth (simulator or reference), as the targets are stated.

Pure arrays. Used by the scenario tests and benchmarks; outside checks score the same way with
the contract's conventions (``q`` maps body -> GCRS, scalar-last).

Metrics (all over samples where both estimate and truth are finite):
* ``err_body_deg (N,3)``: the attitude error as a rotation vector in the body frame,
  ``log(q_true^-1 ⊗ q_est)`` in degrees — the components about the body axes, comparable with
  ``sigma_{x,y,z}_deg``;
* ``total_rms_deg``: RMS of the total rotation angle ("full 3-axis error");
* ``spin_axis_rms_deg``: RMS angle between the estimated and true inertial direction of a body
  axis (the spin axis for spinners);
* ``within_3sigma``: fraction of samples with ``|err_i| <= 3 sigma_i`` on every axis;
* ``nees``: normalised estimation error squared of the attitude (3 dof), per sample.
"""

from __future__ import annotations

import numpy as np

from .rotations import quat_conj, quat_multiply, quat_rotate, quat_to_rotvec


def attitude_error_body_deg(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """(N,3) deg: rotation vector of ``q_true^-1 ⊗ q_est`` (both body -> GCRS), body axes."""
    dq = quat_multiply(quat_conj(np.asarray(q_true, float)), np.asarray(q_est, float))
    return np.degrees(quat_to_rotvec(dq))


def axis_error_deg(q_est: np.ndarray, q_true: np.ndarray, axis: int) -> np.ndarray:
    """(N,) deg: angle between the GCRS directions of body axis ``axis`` in the two attitudes."""
    e = np.zeros(3)
    e[axis] = 1.0
    a = quat_rotate(np.asarray(q_est, float), e)
    b = quat_rotate(np.asarray(q_true, float), e)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1)))


def score(q_est: np.ndarray, q_true: np.ndarray, sigma_deg: np.ndarray | None = None,
          spin_axis: int | None = None, mask: np.ndarray | None = None) -> dict[str, float]:
    """Summary metrics (see module docstring); ``mask (N,)`` selects the samples scored."""
    err = attitude_error_body_deg(q_est, q_true)
    ok = np.all(np.isfinite(err), axis=1)
    if mask is not None:
        ok &= np.asarray(mask, bool)
    e = err[ok]
    tot = np.linalg.norm(e, axis=1)
    out = {
        "n": int(ok.sum()),
        "total_rms_deg": float(np.sqrt(np.mean(tot ** 2))),
        "total_max_deg": float(tot.max()),
        "axis_rms_deg": np.sqrt(np.mean(e ** 2, axis=0)).tolist(),
    }
    if spin_axis is not None:
        sa = axis_error_deg(q_est, q_true, spin_axis)[ok]
        out["spin_axis_rms_deg"] = float(np.sqrt(np.mean(sa ** 2)))
    if sigma_deg is not None:
        s = np.asarray(sigma_deg, float)[ok]
        out["within_3sigma"] = float(np.mean(np.all(np.abs(e) <= 3 * s, axis=1)))
        nees = np.sum((e / s) ** 2, axis=1)
        out["nees_mean"] = float(np.mean(nees))
    return out


def detection_rates(flagged: np.ndarray, fac_nT: np.ndarray, threshold_nT: float = 50.0,
                    quiet_nT: float = 5.0) -> dict[str, float]:
    """Fraction of samples with FAC perturbation > ``threshold_nT`` that were flagged, and the
    fraction of quiet samples (< ``quiet_nT``) that were flagged (false alarms)."""
    f = np.asarray(flagged, bool)
    fac = np.asarray(fac_nT, float)
    big = fac > threshold_nT
    quiet = fac < quiet_nT
    return {
        "n_disturbed": int(big.sum()),
        "detected": float(f[big].mean()) if big.any() else float("nan"),
        "false_alarm": float(f[quiet].mean()) if quiet.any() else float("nan"),
    }
