"""Typed outcome of a G-FOLD solve.  Failures are values, never exceptions."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

STATUSES = ("optimal", "min_error", "infeasible", "solver_error")


def _frozen(a: Any, shape: tuple[int, ...]) -> np.ndarray:
    out = np.array(a, dtype=float).reshape(shape)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class GuidanceResult:
    """A planned powered descent in the problem frame (x east, y north, z up, origin at target).

    status:
        "optimal": minimum-fuel trajectory to the target.
        "min_error": target unreachable; Blackmore et al. (2010) two-step solution, landing
            ``landing_error_m`` from the target with minimum fuel for that error.
        "infeasible": no soft landing found at all (arrays are empty).
        "solver_error": the solver failed (arrays are empty); see ``message``.
    thrust_N holds the true (effective) thrust u_k * m_k at each control node: (N, 3) for
    "zoh" (interval starts), (N + 1, 3) for "foh".  Under "zoh" u = T/m is held over an
    interval, so |T| decays with m inside it (by up to 0.7 % per interval at N = 50 on the
    Mars case); the bounds rho1 <= |T| <= rho2 are enforced at the nodes.
    accel_command_m_per_s2 is u itself, which is what a follower should hold.
    lossless_gap is max over control nodes of (Gamma - |T_c|) / Gamma.
    """

    status: str
    tf_s: float
    t_s: np.ndarray
    position_m: np.ndarray
    velocity_m_per_s: np.ndarray
    thrust_N: np.ndarray
    mass_kg: np.ndarray
    fuel_kg: float
    landing_error_m: float
    lossless_gap: float
    solve_time_s: float
    intervals: int
    discretization: str
    message: str = ""
    socp_solves: int = 0
    # u = T/m per control node, what a controller following the plan should hold.
    accel_command_m_per_s2: np.ndarray = field(default_factory=lambda: _frozen([], (0, 3)))

    @property
    def ok(self) -> bool:
        """True when there is a trajectory to fly (optimal or min_error)."""
        return self.status in ("optimal", "min_error")

    def to_json_dict(self) -> dict[str, Any]:
        def num(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        has = self.ok and self.position_m.shape[0] > 0
        return {
            "status": self.status,
            "tf_s": num(self.tf_s),
            "fuel_kg": num(self.fuel_kg),
            "landing_error_m": num(self.landing_error_m),
            "final_position_m": self.position_m[-1].tolist() if has else None,
            "final_velocity_m_per_s": self.velocity_m_per_s[-1].tolist() if has else None,
            "lossless_gap": num(self.lossless_gap),
            "intervals": int(self.intervals),
            "discretization": self.discretization,
            "solve_time_s": float(self.solve_time_s),
            "socp_solves": int(self.socp_solves),
            "message": self.message,
        }


def failed_result(status: str, intervals: int, discretization: str, solve_time_s: float,
                  message: str, socp_solves: int = 0, tf_s: float = math.nan) -> GuidanceResult:
    """A result with no trajectory (status "infeasible" or "solver_error")."""
    nan = math.nan
    return GuidanceResult(
        status=status, tf_s=tf_s, t_s=_frozen([], (0,)), position_m=_frozen([], (0, 3)),
        velocity_m_per_s=_frozen([], (0, 3)), thrust_N=_frozen([], (0, 3)), mass_kg=_frozen([], (0,)),
        fuel_kg=nan, landing_error_m=nan, lossless_gap=nan, solve_time_s=solve_time_s,
        intervals=intervals, discretization=discretization, message=message, socp_solves=socp_solves)
