"""G-FOLD powered-descent guidance (lossless convexification, cvxpy + clarabel).

Public API::

    from gnc_client.flight.guidance import load_problem, solve_gfold, GfoldPlanner

    problem = load_problem("scenes/guidance/acikmese_ploen_2007_mars.toml")
    result = solve_gfold(problem)            # GuidanceResult; never raises on solver trouble
    planner = GfoldPlanner()                 # keeps compiled SOCPs for re-plans
    result = planner.replan(problem, r_rel_target_m, v_m_per_s, mass_kg, warm=result)

Frame x east, y north, z up, origin at the target; SI units.  The mass-flow constant
convention (alpha per newton of engine-axis thrust, divided by cos(cant) for canted
engines with effective thrust bounds) is documented in :mod:`.problem`.
"""

from .problem import G0_M_PER_S2, KEY_DOCS, GfoldProblem, GfoldProblemError, load_problem
from .result import STATUSES, GuidanceResult

# The solver side pulls in cvxpy (~1.5 s to import); load it on first use so that
# validating a problem file (e.g. `tigerstripe gfold` on a bad file) stays instant.
_LAZY = {
    "GfoldPlanner": "gfold", "ModelKey": "gfold", "default_planner": "gfold",
    "solve_gfold": "gfold", "default_tf_range": "tf_search", "plot_result": "plot",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "G0_M_PER_S2", "KEY_DOCS", "STATUSES", "GfoldPlanner", "GfoldProblem", "GfoldProblemError",
    "GuidanceResult", "ModelKey", "default_planner", "default_tf_range", "load_problem",
    "plot_result", "solve_gfold",
]
