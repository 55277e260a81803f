"""Gyro-aided and deterministic attitude estimators from the seed papers.

* :mod:`.wahba` - TRIAD (MEMS AHRS seed eqs. 4-14) and the optimal Wahba solution with its
  covariance (Markley's SVD, the optimum of QUEST).
* :mod:`.csmo` - Fourati et al. (2010) complementary sliding-mode observer.
* :mod:`.akf` - the MEMS AHRS seed's adaptive-noise quaternion Kalman filter, as a
  multiplicative filter with a gyro-bias state.
* :mod:`.estimate` - IMU logs (local NED) and spacecraft (GCRS) entry points.
* :mod:`.common` - frames, propagation, dip estimation and BROAD-style scoring.
"""

from .akf import AkfOptions, AkfResult, akf_filter, akf_filter_reference
from .csmo import CsmoGains, csmo_filter, csmo_filter_reference, gains_for_bandwidth
from .estimate import (IMU_METHODS, ImuAttitude, ImuOptions, SpacecraftOptions, estimate_imu,
                       estimate_spacecraft)
from .wahba import WahbaSolution, quest, triad, wahba_svd

__all__ = [
    "AkfOptions", "AkfResult", "akf_filter", "akf_filter_reference",
    "CsmoGains", "csmo_filter", "csmo_filter_reference", "gains_for_bandwidth",
    "IMU_METHODS", "ImuAttitude", "ImuOptions", "SpacecraftOptions", "estimate_imu",
    "estimate_spacecraft",
    "WahbaSolution", "quest", "triad", "wahba_svd",
]
