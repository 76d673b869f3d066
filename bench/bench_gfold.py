"""G-FOLD solve times: first solve (cvxpy compile) vs DPP re-solve, and the full tf search.

Run:  .venv/bin/python bench/bench_gfold.py [--repeats 15] [--intervals 50 100 200]

Case: Acikmese & Ploen (2007) Mars, scenes/guidance/acikmese_ploen_2007_mars.toml.
Per N it prints
  first     one solve on a fresh planner: build + DPP compile + clarabel (the baseline),
  resolve   median of R re-solves with new tf (new Parameter values, no re-canonicalisation),
  cpu       median process CPU time of those re-solves (robust when other jobs share the
            cores: clarabel is single-threaded here, so on an idle machine cpu ~ resolve),
  clarabel  median time inside clarabel for those re-solves (the rest is cvxpy glue),
  ratio     first / resolve,
  defaults  median re-solve with clarabel's default settings (baseline for SOLVER_OPTS),
  search    full tf search (grid + Brent) on a fresh planner and on a warm one.
Targets on the lead's machine: resolve at N = 100 <= 30 ms median; full search <= 10 s.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import gnc_client.flight.guidance.gfold as gfold  # noqa: E402
from gnc_client.flight.guidance import GfoldPlanner, ModelKey, load_problem  # noqa: E402


def bench(n: int, repeats: int) -> dict[str, float]:
    problem = replace(load_problem(REPO / "scenes/guidance/acikmese_ploen_2007_mars.toml"),
                      intervals=n)
    planner = GfoldPlanner()
    t0 = time.perf_counter()
    sol = planner.solve_fixed(problem, 78.0)
    first = time.perf_counter() - t0
    assert sol.status == "ok", sol.message
    model = planner.model(ModelKey.of(problem))
    resolve, cpu, inside, iters = [], [], [], []
    for i in range(repeats):
        tf = 77.0 + 2.0 * i / max(repeats - 1, 1)  # stays inside the feasible window
        t0, c0 = time.perf_counter(), time.process_time()
        s = planner.solve_fixed(problem, tf)
        resolve.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        assert s.status == "ok", s.message
        inside.append(model.fuel.solver_stats.solve_time)
        iters.append(model.fuel.solver_stats.num_iters)

    # Same re-solves with clarabel's default settings (iterative refinement on, tol_feas
    # 1e-8), as a baseline for the settings in gfold.SOLVER_OPTS.
    tuned = gfold.SOLVER_OPTS
    gfold.SOLVER_OPTS = {}
    try:
        defaults = []
        for i in range(repeats):
            t0 = time.perf_counter()
            planner.solve_fixed(problem, 77.0 + 2.0 * i / max(repeats - 1, 1))
            defaults.append(time.perf_counter() - t0)
    finally:
        gfold.SOLVER_OPTS = tuned

    t0 = time.perf_counter()
    cold = GfoldPlanner().solve(problem)
    search_cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    warm = planner.solve(problem)
    search_warm = time.perf_counter() - t0
    assert cold.status == warm.status == "optimal"
    return {
        "first": first, "resolve": statistics.median(resolve), "cpu": statistics.median(cpu), "clarabel": statistics.median(inside),
        "iters": statistics.median(iters), "defaults": statistics.median(defaults),
        "search_cold": search_cold, "search_warm": search_warm,
        "socps": warm.socp_solves, "fuel": warm.fuel_kg, "tf": warm.tf_s,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--intervals", type=int, nargs="+", default=[50, 100, 200])
    args = ap.parse_args()
    print(f"{'N':>4} {'first ms':>9} {'resolve ms':>11} {'cpu ms':>7} {'clarabel ms':>12} {'iters':>6} "
          f"{'ratio':>6} {'defaults ms':>12} {'search cold s':>14} {'search warm s':>14} {'SOCPs':>6} "
          f"{'fuel kg':>8} {'tf s':>6}")
    for n in args.intervals:
        r = bench(n, args.repeats)
        print(f"{n:4d} {r['first'] * 1e3:9.1f} {r['resolve'] * 1e3:11.1f} {r['cpu'] * 1e3:7.1f} "
              f"{r['clarabel'] * 1e3:12.1f} "
              f"{r['iters']:6.0f} {r['first'] / r['resolve']:6.1f} {r['defaults'] * 1e3:12.1f} "
              f"{r['search_cold']:14.2f} "
              f"{r['search_warm']:14.2f} {r['socps']:6d} {r['fuel']:8.2f} {r['tf']:6.2f}")
    print(f"(load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; resolve = median of {args.repeats} with gfold.SOLVER_OPTS = {gfold.SOLVER_OPTS}; "
          f"ratio = first / resolve; defaults = the same re-solves with clarabel's defaults)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
