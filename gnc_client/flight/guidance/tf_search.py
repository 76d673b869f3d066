"""Time-of-flight search for G-FOLD and the minimum-landing-error fallback.

Why a grid first: on the Acikmese & Ploen (2007) Mars case only tf of about 76-80 s is
feasible inside the physical bounds of about 20-158 s, and the minimum-fuel SOCP is
simply infeasible elsewhere, so a bare golden-section search on fuel has nothing to
bracket.  The search therefore

1. solves the minimum-fuel SOCP on a grid over [lo, hi] (ascending, stopping three
   points after the best one: the feasible set is an interval and fuel is unimodal
   on it, as both papers observe);
2. if some grid point is feasible, refines with bounded Brent on fuel(tf) between the
   neighbours of the best grid point (infeasible tf gets a penalty above any fuel
   value, sloped towards the known feasible point);
3. otherwise minimises the landing error d*(tf) (Blackmore 2010, step 1), which is a
   continuous function of tf and zero on the feasible window, on the same grid and then
   with bounded Brent.  If d* reaches zero the window has been found and step 2 runs
   there; if not the target is unreachable, and the result is the minimum-fuel
   trajectory landing within d* (Blackmore 2010, step 2), status "min_error".

Default range from physics (:func:`default_tf_range`): the lower bound is the shortest
time in which the largest possible acceleration rho2 / m_dry can cancel the initial
velocity against gravity, |v0 + g t| <= (rho2 / m_dry) t; the upper bound is the time
that minimum thrust takes to burn all the fuel, (m_wet - m_dry) / (alpha rho1).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from scipy.optimize import minimize_scalar

from .gfold import FixedTfSolution, GfoldPlanner
from .problem import GfoldProblem
from .result import GuidanceResult, failed_result

GRID_POINTS = 32  # spacing ~4 s on the Mars case: the 4-5 s window is usually hit
TF_XATOL_S = 0.1  # fuel moves ~1.3 kg over 6 s near the optimum; 0.1 s is plenty
REACHED_M = 1e-3  # landing error below which the target counts as reachable
PATIENCE = 3  # grid points past the best one before the scan stops


def tf_grid(lo: float, hi: float, n: int | None = None) -> np.ndarray:
    """Bracketing grid: linear, or geometric when the range spans more than a decade.

    A fuel-limited upper bound can be hundreds of times the lower one in low gravity
    (Enceladus: 13 s to 9800 s); geometric spacing keeps the relative resolution where
    windows are narrow (short tf) without paying for hundreds of long-tf solves.
    """
    n = GRID_POINTS if n is None else n
    return np.geomspace(lo, hi, n) if hi / lo > 10.0 else np.linspace(lo, hi, n)


def _scan(f, grid: np.ndarray, patience: int = PATIENCE):
    """Evaluate f on the grid in ascending tf, stopping ``patience`` points after the best.

    Assumes what Acikmese & Ploen (2007) and Blackmore et al. (2010) observe: the
    feasible tf set is an interval and fuel (or landing error) is unimodal on it.
    Returns (solutions, index of the best feasible point or None).
    """
    sols: list[FixedTfSolution] = []
    best, since = None, 0
    for i, t in enumerate(grid):
        s = f(t)
        sols.append(s)
        if s.status == "ok" and (best is None or s.value < sols[best].value):
            best, since = i, 0
        elif best is not None:
            since += 1
            if since >= patience:
                break
    return sols, best


def default_tf_range(problem: GfoldProblem) -> tuple[float, float]:
    """(lo, hi) time-of-flight bounds in seconds that bracket every feasible tf."""
    g = np.asarray(problem.gravity_m_per_s2, dtype=float)
    v0 = np.asarray(problem.velocity_m_per_s, dtype=float)
    a_max = problem.thrust_max_N / problem.dry_mass_kg
    # |v0 + g t|^2 <= a_max^2 t^2  <=>  (g.g - a^2) t^2 + 2 (v0.g) t + v0.v0 <= 0.
    qa, qb, qc = g @ g - a_max**2, 2.0 * (v0 @ g), v0 @ v0
    if qa < 0.0:
        lo = (-qb - math.sqrt(max(qb * qb - 4.0 * qa * qc, 0.0))) / (2.0 * qa)
    else:  # cannot even hover: nothing is feasible; keep a sane range anyway
        lo = 1.0
    hi = problem.fuel_kg / (problem.alpha_effective_s_per_m * problem.thrust_min_N)
    lo = max(lo, 1e-3 * hi, 0.5)
    return float(lo), float(max(hi, 1.01 * lo))


class _Search:
    def __init__(self, planner: GfoldPlanner, problem: GfoldProblem):
        self.planner = planner
        self.problem = problem
        self.fuel_cache: dict[float, FixedTfSolution] = {}
        self.err_cache: dict[float, FixedTfSolution] = {}
        self.errors: list[str] = []

    def fuel(self, tf: float) -> FixedTfSolution:
        tf = float(tf)
        if tf not in self.fuel_cache:
            sol = self.planner.solve_fixed(self.problem, tf, "fuel")
            if sol.status == "solver_error":
                self.errors.append(f"tf={tf:.2f}s: {sol.message}")
            self.fuel_cache[tf] = sol
        return self.fuel_cache[tf]

    def err(self, tf: float) -> FixedTfSolution:
        tf = float(tf)
        if tf not in self.err_cache:
            sol = self.planner.solve_fixed(self.problem, tf, "err")
            if sol.status == "solver_error":
                self.errors.append(f"tf={tf:.2f}s: {sol.message}")
            self.err_cache[tf] = sol
        return self.err_cache[tf]

    def best_fuel(self) -> FixedTfSolution | None:
        ok = [s for s in self.fuel_cache.values() if s.status == "ok"]
        return min(ok, key=lambda s: s.value) if ok else None

    def refine(self, f, a: float, c: float, anchor: float, cap: float) -> None:
        """Bounded Brent on f over [a, c]; infeasible points cost more than any feasible one."""
        if c - a <= TF_XATOL_S:
            return
        span = c - a

        def objective(tf: float) -> float:
            sol = f(tf)
            if sol.status == "ok":
                return sol.value
            return cap * (1.0 + abs(tf - anchor) / span)

        minimize_scalar(objective, bounds=(a, c), method="bounded",
                        options={"xatol": TF_XATOL_S, "maxiter": 40})

    def refine_fuel_around(self, tb: float, a: float, c: float) -> None:
        self.refine(self.fuel, a, c, tb, cap=2.0 * self.problem.fuel_kg + 1.0)

    def n_solves(self) -> int:
        return len(self.fuel_cache) + len(self.err_cache)


def _finish(res: GuidanceResult, message: str) -> GuidanceResult:
    msg = message if not res.message else f"{message}; {res.message}"
    return replace(res, message=msg)


def _min_error_at(search: _Search, tf: float, d_star: float, note: str) -> GuidanceResult:
    """Blackmore 2010 step 2 at tf: minimum fuel with |r(tf)| <= d*."""
    p = search.problem
    # A hair of slack so that step 2 is not asked for an exactly-tight cone.
    dmax = d_star * (1.0 + 1e-6) + 1e-6
    sol = search.planner.solve_fixed(p, tf, "fuel_err", dmax_m=dmax)
    if sol.status != "ok":
        # Step 1's own trajectory is still a valid (if not fuel-optimal) landing.
        step1 = search.err(tf)
        if step1.status == "ok":
            return _finish(step1.result, f"{note}; step 2 failed ({sol.message}), step-1 "
                                         f"trajectory returned")
        return failed_result("solver_error", p.intervals, p.discretization, 0.0,
                             f"{note}; step 2 failed: {sol.message}", tf_s=tf)
    return _finish(sol.result, f"{note}; target unreachable, min landing error "
                               f"{sol.result.landing_error_m:.2f} m (Blackmore 2010 two-step)")


def _fixed(search: _Search, tf: float) -> GuidanceResult:
    p = search.problem
    sol = search.fuel(tf)
    if sol.status == "ok":
        return _finish(sol.result, f"tf fixed at {tf:.3f} s")
    e = search.err(tf)
    if e.status == "ok":
        if e.value <= REACHED_M and sol.status != "infeasible":
            return failed_result("solver_error", p.intervals, p.discretization, 0.0,
                                 f"tf fixed at {tf:.3f} s: min-fuel SOCP failed ({sol.message})",
                                 tf_s=tf)
        return _min_error_at(search, tf, e.value, f"tf fixed at {tf:.3f} s")
    status = "infeasible" if (sol.status, e.status) == ("infeasible", "infeasible") else "solver_error"
    return failed_result(status, p.intervals, p.discretization, 0.0,
                         f"tf fixed at {tf:.3f} s: no soft landing ({sol.message}; {e.message})",
                         tf_s=tf)


def _warm_guess(warm) -> float | None:
    if warm is None:
        return None
    if isinstance(warm, GuidanceResult):
        return warm.tf_s if warm.ok and math.isfinite(warm.tf_s) else None
    try:
        g = float(warm)
    except (TypeError, ValueError):
        return None
    return g if math.isfinite(g) and g > 0 else None


def plan(planner: GfoldPlanner, problem: GfoldProblem, tf_fixed: float | None,
         warm=None) -> GuidanceResult:
    """Fixed-tf solve, or the full search described in the module docstring."""
    search = _Search(planner, problem)
    if tf_fixed is not None:
        return _fixed(search, float(tf_fixed))

    lo, hi = problem.tf_range_s if problem.tf_range_s is not None else default_tf_range(problem)
    rng = f"tf searched in [{lo:.2f}, {hi:.2f}] s"

    guess = _warm_guess(warm)
    if guess is not None and lo <= guess <= hi:
        if search.fuel(guess).status == "ok":
            half = max(2.0, 0.1 * guess)
            search.refine_fuel_around(guess, max(lo, guess - half), min(hi, guess + half))
            best = search.best_fuel()
            return _finish(best.result, f"{rng}, warm start at {guess:.2f} s, "
                                        f"{search.n_solves()} SOCPs")

    grid = tf_grid(lo, hi)
    sols, ib = _scan(search.fuel, grid)
    if ib is not None:
        search.refine_fuel_around(grid[ib], grid[max(ib - 1, 0)], grid[min(ib + 1, len(grid) - 1)])
        best = search.best_fuel()
        return _finish(best.result, f"{rng}, {search.n_solves()} SOCPs")

    # No feasible grid point: minimise the landing error over tf (continuous, and zero
    # on any feasible window the grid stepped over).
    errs, ib = _scan(search.err, grid)
    if ib is None:
        n_err = sum(s.status == "solver_error" for s in sols + errs)
        status = "solver_error" if n_err == len(sols) + len(errs) else "infeasible"
        detail = f" (solver errors: {search.errors[0]})" if search.errors else ""
        return failed_result(status, problem.intervals, problem.discretization, 0.0,
                             f"{rng}: no soft landing at any of {len(grid)} grid points{detail}")
    a, c = grid[max(ib - 1, 0)], grid[min(ib + 1, len(grid) - 1)]
    worst = max(s.value for s in errs if s.status == "ok")
    search.refine(search.err, a, c, grid[ib], cap=2.0 * worst + 1.0)
    e_ok = [s for s in search.err_cache.values() if s.status == "ok"]
    best_e = min(e_ok, key=lambda s: s.value)
    if best_e.value <= REACHED_M:
        # The grid stepped over a narrow feasible window; it is around best_e.tf_s.
        f = search.fuel(best_e.tf_s)
        if f.status == "ok":
            step = grid[1] - grid[0]
            search.refine_fuel_around(best_e.tf_s, max(lo, best_e.tf_s - step),
                                      min(hi, best_e.tf_s + step))
            best = search.best_fuel()
            return _finish(best.result, f"{rng} (window found via landing error), "
                                        f"{search.n_solves()} SOCPs")
    res = _min_error_at(search, best_e.tf_s, best_e.value, rng)
    return replace(res, message=f"{res.message}; {search.n_solves() + 1} SOCPs")
