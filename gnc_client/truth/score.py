"""Judging a touchdown against the truth: the simulator's verdict, never the flight software's."""
from __future__ import annotations

import math

import numpy as np

from ..client import RemoteError, TruthClient


def touchdown_truth(truth: TruthClient, position_m, footprint_radius_m: float) -> dict | None:
    """Ground truth at the touchdown point, from the truth socket (scoring only).

    The ground-truth hazard mask already folds the footprint in (slope of the plane over the
    footprint, rocks or steps over the clearance), so the cell under the lander's centre decides.
    """
    size = 4.0 * footprint_radius_m
    try:
        patch = truth.hazard_patch([float(position_m[0]), float(position_m[1])], size)
    except (RemoteError, ValueError):
        return None
    mask = np.asarray(patch.mask)
    slope = np.asarray(patch.slope_rad)
    ny, nx = mask.shape
    j = int(np.clip((position_m[0] - patch.origin_m[0]) / patch.cell_m, 0, nx - 1))
    i = int(np.clip((position_m[1] - patch.origin_m[1]) / patch.cell_m, 0, ny - 1))
    return {"slope_rad": float(slope[i, j]), "on_hazard": bool(mask[i, j]), "cell_m": float(patch.cell_m)}


def verdict(landed: bool, failure_reason: str | None, distance_to_nominal_m: float, vertical_speed_m_per_s: float,
            horizontal_speed_m_per_s: float, on_hazard: bool | None, requirements) -> list[str]:
    """The reasons a run failed the mission's requirements (empty: success).

    The requirement is about the science site: the touchdown within ``landing_radius_m`` of the
    nominal target, not of the self-chosen final one; speeds within their limits; not on a
    ground-truth hazard (unknown safety fails).
    """
    R = requirements
    if not landed:
        return [failure_reason or "did not land"]
    reasons = []
    if not math.isfinite(distance_to_nominal_m) or distance_to_nominal_m > R.landing_radius_m:
        reasons.append(f"landed {distance_to_nominal_m:.1f} m from the nominal target, over {R.landing_radius_m} m")
    if vertical_speed_m_per_s > R.touchdown_vertical_speed_max_m_per_s:
        reasons.append(f"vertical speed {vertical_speed_m_per_s:.2f} m/s over {R.touchdown_vertical_speed_max_m_per_s}")
    if horizontal_speed_m_per_s > R.touchdown_horizontal_speed_max_m_per_s:
        reasons.append(f"horizontal speed {horizontal_speed_m_per_s:.2f} m/s over "
                       f"{R.touchdown_horizontal_speed_max_m_per_s}")
    if on_hazard:
        reasons.append("touched down on a hazard")
    if on_hazard is None:
        reasons.append("touchdown safety unknown")
    return reasons
