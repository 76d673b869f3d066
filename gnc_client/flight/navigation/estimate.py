"""What the navigator gives out: the estimate guidance reads, and the count of updates by source."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import ekf_slam as E


@dataclass(frozen=True)
class NavEstimate:
    t_s: float
    position_m: np.ndarray
    velocity_m_per_s: np.ndarray
    attitude_wxyz: np.ndarray
    accel_bias_m_per_s2: np.ndarray
    gyro_bias_rad_per_s: np.ndarray
    covariance: np.ndarray            # robot error-state covariance 15x15 (p, v, dtheta, ba, bg)
    landmarks_m: np.ndarray
    landmark_ids: np.ndarray

    @property
    def position_covariance(self) -> np.ndarray:
        return self.covariance[0:3, 0:3]

    @property
    def velocity_covariance(self) -> np.ndarray:
        return self.covariance[3:6, 3:6]

    @property
    def attitude_covariance(self) -> np.ndarray:
        return self.covariance[6:9, 6:9]


def estimate_of(state: E.NavState) -> NavEstimate:
    real = ~state.pseudo_landmark_mask
    return NavEstimate(state.t_s, state.position_m.copy(), state.velocity_m_per_s.copy(), state.attitude_wxyz.copy(),
                       state.accel_bias_m_per_s2.copy(), state.gyro_bias_rad_per_s.copy(), state.robot_covariance,
                       state.landmarks_m[real].copy(), state.landmark_ids[real].copy())


def points_from_ranges(ranges_m: np.ndarray, directions_sensor: np.ndarray) -> np.ndarray:
    """Lidar points in the sensor frame from ranges (H, W) or (N,) and unit beam directions (..., 3)."""
    r = np.asarray(ranges_m, float)
    d = np.asarray(directions_sensor, float)
    if d.shape != r.shape + (3,):
        raise ValueError(f"points_from_ranges: directions shape {d.shape} must be ranges shape {r.shape} + (3,)")
    return r[..., None] * d


def count_updates(reports, id_bases: dict[str, int]) -> dict[str, dict[str, int]]:
    """Accepted and gate-rejected observations in ``reports``, by source.

    Landmark observations are counted by the sensor whose track made the landmark (``id_bases``:
    each sensor's ledger id range starts at its base), so a Lidar range to a camera landmark
    counts for that camera; the others by kind (altimeter, dem_fix, velocity, position_fix,
    attitude).
    """
    bases = sorted((base, name) for name, base in id_bases.items())
    out: dict[str, dict[str, int]] = {}

    def add(source: str, key: str, n: int) -> None:
        if n:
            d = out.setdefault(source, {"accepted": 0, "rejected": 0})
            d[key] += int(n)

    starts = np.array([b for b, _ in bases], dtype=np.int64)
    for rep in reports:
        if rep.kind in ("pinhole", "lidar_point"):
            for key, ids in (("accepted", rep.accepted_ids), ("rejected", rep.rejected_ids)):
                ids = np.asarray(ids, dtype=np.int64)
                if ids.size == 0 or starts.size == 0:
                    continue
                which = np.searchsorted(starts, ids, side="right") - 1
                for k in np.unique(which[which >= 0]):
                    add(bases[int(k)][1], key, int(np.sum(which == k)))
        else:
            add(rep.kind, "accepted", rep.n_accepted)
            add(rep.kind, "rejected", len(rep.rejected_ids))
    return out
