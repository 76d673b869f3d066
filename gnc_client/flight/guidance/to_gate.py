"""The powered-descent problem the reference flight software solves: from the navigation estimate
to rest at the terminal gate above the target, with the nominal vehicle and the scene's guidance
settings. One place, for the closed loop and for any other driver of the same guidance."""
from __future__ import annotations

import numpy as np

from .problem import G0_M_PER_S2, GfoldProblem


def problem_to_gate(position_m, velocity_m_per_s, mass_kg: float, gate_m, gravity_at_gate_m_per_s2, vehicle,
                    guidance, pointing_max_deg: float, planet_rate_rad_per_s) -> GfoldProblem | None:
    """The G-FOLD problem from an estimated state to the gate; None when the lander is not above it.

    ``vehicle``: the nominal vehicle (dry mass, Isp, thrust bounds, cant); ``guidance``: a scene's
    ``[guidance]``. The plan stays inside the engine's range on both ends: min-fuel plans ride the
    bounds (a coast, then a brake at full thrust just in time), and the controller needs room on
    either side to correct, so the plan's thrust is 1.1 x the minimum to ``plan_thrust_max_fraction``
    of the maximum.
    """
    rel = np.asarray(position_m, dtype=float) - np.asarray(gate_m, dtype=float)
    if rel[2] <= 1.0:
        return None
    G = guidance
    return GfoldProblem(
        gravity_m_per_s2=tuple(gravity_at_gate_m_per_s2), wet_mass_kg=max(mass_kg, vehicle.dry_mass_kg + 1e-3),
        dry_mass_kg=vehicle.dry_mass_kg, alpha_s_per_m=1.0 / (vehicle.isp_s * G0_M_PER_S2),
        thrust_min_N=vehicle.thrust_min_N * 1.1, thrust_max_N=vehicle.thrust_max_N * G.plan_thrust_max_fraction,
        position_m=tuple(rel), velocity_m_per_s=tuple(velocity_m_per_s), cant_deg=vehicle.cant_deg,
        glide_slope_deg=G.glide_slope_deg if G.glide_slope_deg > 0 else None,
        pointing_max_deg=min(pointing_max_deg, 89.0), speed_max_m_per_s=G.speed_max_m_per_s,
        planet_rate_rad_per_s=tuple(planet_rate_rad_per_s), intervals=G.intervals, discretization=G.discretization)
