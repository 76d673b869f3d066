"""G-FOLD guidance: real clarabel solves, checked against physics and published cases.

Fixed tf (no search) is used wherever the search is not the subject, and N = 50 where
the published figures allow, to keep this file at a few seconds.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from gnc_client.flight.guidance import (GfoldPlanner, GfoldProblem, ModelKey, default_tf_range,
                                 load_problem, solve_gfold)

SCENES = Path(__file__).resolve().parents[3] / "scenes" / "guidance"
AP2007 = SCENES / "acikmese_ploen_2007_mars.toml"
BL2010 = SCENES / "blackmore_2010_case2_mars.toml"
ENCELADUS = SCENES / "enceladus_terminal_descent.toml"


@pytest.fixture(scope="module")
def planner() -> GfoldPlanner:
    return GfoldPlanner()


@pytest.fixture(scope="module")
def mars50() -> GfoldProblem:
    return replace(load_problem(AP2007), intervals=50)


@pytest.fixture(scope="module")
def mars_plan(planner, mars50):
    res = planner.solve(mars50, tf_s=78.0)
    assert res.status == "optimal", res.message
    return res


@pytest.fixture(scope="module")
def enceladus50() -> GfoldProblem:
    return replace(load_problem(ENCELADUS), intervals=50)


@pytest.fixture(scope="module")
def enceladus_plan(planner, enceladus50):
    res = planner.solve(enceladus50, tf_s=130.0)
    assert res.status == "optimal", res.message
    return res


def rk4_reflight(res, problem: GfoldProblem, substeps: int = 40, foh: bool = False):
    """Independent re-flight: RK4 on r, v, m with the planned u = T/m per interval.

    Flat gravity; optional Coriolis/centrifugal terms of the rotating frame; mass from
    mdot = -alpha_eff |T| with T = u m.  Shares no code with the solver.
    """
    g = np.array(problem.gravity_m_per_s2)
    w = np.zeros(3) if problem.planet_rate_rad_per_s is None else np.array(problem.planet_rate_rad_per_s)
    alpha = problem.alpha_s_per_m / math.cos(math.radians(problem.cant_deg))
    u = np.asarray(res.accel_command_m_per_s2)
    dt = res.tf_s / res.intervals

    def accel_cmd(k, tau):
        if not foh:
            return u[k]
        return u[k] + (u[k + 1] - u[k]) * (tau / dt)

    def deriv(y, k, tau):
        r, v, m = y[:3], y[3:6], y[6]
        a = accel_cmd(k, tau)
        dv = a + g - 2.0 * np.cross(w, v) - np.cross(w, np.cross(w, r))
        return np.concatenate([v, dv, [-alpha * np.linalg.norm(a) * m]])

    y = np.concatenate([problem.position_m, problem.velocity_m_per_s, [problem.wet_mass_kg]])
    h = dt / substeps
    for k in range(res.intervals):
        for j in range(substeps):
            tau = j * h
            k1 = deriv(y, k, tau)
            k2 = deriv(y + 0.5 * h * k1, k, tau + 0.5 * h)
            k3 = deriv(y + 0.5 * h * k2, k, tau + 0.5 * h)
            k4 = deriv(y + h * k3, k, tau + h)
            y = y + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return y


def check_constraints(res, problem: GfoldProblem, rel: float = 1e-6):
    """Every constraint at every node, on the true thrust T = u exp(z)."""
    r, v, m, T = res.position_m, res.velocity_m_per_s, res.mass_kg, res.thrust_N
    scale_r = float(np.max(np.abs(r)))
    tmag = np.linalg.norm(T, axis=1)
    assert np.all(tmag >= problem.thrust_min_N * (1 - rel)), tmag.min()
    assert np.all(tmag <= problem.thrust_max_N * (1 + rel)), tmag.max()
    assert np.all(m >= problem.dry_mass_kg * (1 - rel))
    assert np.all(np.diff(m) <= 1e-9)
    assert m[0] == pytest.approx(problem.wet_mass_kg, abs=1e-4)
    if problem.glide_slope_deg is not None:
        apex = r[-1]
        rel_r = r[1:] - apex
        margin = rel_r[:, 2] - math.tan(math.radians(problem.glide_slope_deg)) * np.hypot(
            rel_r[:, 0], rel_r[:, 1])
        assert np.all(margin >= -rel * scale_r), margin.min()
    if problem.speed_max_m_per_s is not None:
        assert np.all(np.linalg.norm(v[1:], axis=1) <= problem.speed_max_m_per_s * (1 + rel))
    if problem.pointing_max_deg is not None:
        cosang = T[:, 2] / tmag
        assert np.all(cosang >= math.cos(math.radians(problem.pointing_max_deg)) - rel)


def test_every_problem_is_dpp(planner, mars50, enceladus50):
    for p in (mars50, enceladus50, replace(mars50, discretization="foh")):
        model = planner.model(ModelKey.of(p))
        for name, prob in model.problems().items():
            assert prob.is_dcp(dpp=True), name


def test_lossless_gap_at_every_node(mars_plan, enceladus_plan):
    assert mars_plan.lossless_gap <= 1e-5
    assert enceladus_plan.lossless_gap <= 1e-5


def test_constraints_hold_at_every_node(mars_plan, mars50, enceladus_plan, enceladus50):
    check_constraints(mars_plan, mars50)
    check_constraints(enceladus_plan, enceladus50)
    assert np.linalg.norm(mars_plan.position_m[-1]) < 1e-6
    assert np.linalg.norm(mars_plan.velocity_m_per_s[-1]) < 1e-6


def test_mars_rk4_reflight_lands_on_target(mars_plan, mars50):
    """Held u = T/m per interval, RK4 with 40 substeps: lands within 0.05 m, 0.01 m/s."""
    y = rk4_reflight(mars_plan, mars50)
    assert np.linalg.norm(y[:3]) < 0.05
    assert np.linalg.norm(y[3:6]) < 0.01
    assert y[6] == pytest.approx(mars_plan.mass_kg[-1], abs=0.01)


def test_enceladus_rk4_reflight_with_planet_rotation(enceladus_plan, enceladus50):
    """The rotating-frame terms are in the exact discretisation: re-flight with Coriolis."""
    y = rk4_reflight(enceladus_plan, enceladus50)
    assert np.linalg.norm(y[:3]) < 0.05
    assert np.linalg.norm(y[3:6]) < 0.01


def test_foh_solves_and_reflies(planner, mars50):
    p = replace(mars50, discretization="foh")
    res = planner.solve(p, tf_s=78.0)
    assert res.status == "optimal", res.message
    assert res.discretization == "foh"
    assert res.thrust_N.shape == (51, 3)
    assert res.lossless_gap <= 1e-5
    check_constraints(res, p)
    y = rk4_reflight(res, p, foh=True)
    assert np.linalg.norm(y[:3]) < 0.05
    assert np.linalg.norm(y[3:6]) < 0.01


def test_acikmese_ploen_2007_published_case(planner, mars50):
    """Published: 399.5 kg of fuel at tf = 81 s (Acikmese & Ploen 2007).

    Bands: fuel within +/-1 % (395.5-403.5 kg), tf in [75, 82] s.  Fuel moves only
    about 1.3 kg across tf = 75-81 s, so the optimal tf is ill-determined and shifts
    with the discretisation: here (N = 50, zoh) the feasible window is about 76-80 s
    and the optimum about 78 s, while the paper, with its own discretisation, reports
    81 s.  Fuel itself is well determined (399.1 kg at N = 50, 398.6 kg at N = 100).
    The search (grid, then Brent) is the subject here, so tf is not fixed.
    """
    res = planner.solve(mars50)
    assert res.status == "optimal", res.message
    assert 395.5 <= res.fuel_kg <= 403.5
    assert 75.0 <= res.tf_s <= 82.0
    assert res.lossless_gap <= 1e-5
    check_constraints(res, mars50)
    # The search must not miss the narrow window: its tf beats a fine scan of fuel.
    scan = [planner.solve_fixed(mars50, t) for t in np.arange(75.0, 82.0, 0.5)]
    feasible = [s.value for s in scan if s.status == "ok"]
    assert feasible and res.fuel_kg <= min(feasible) + 1e-3


def test_blackmore_2010_case2_falls_back_to_min_error(planner):
    """Published: min-fuel infeasible, minimum landing error about 268 m, all fuel used.

    Bands: landing error in [240, 290] m (about -10 % / +8 %), fuel >= 399.9 kg of 400.
    The error depends on the discretisation (259.7 m at N = 50, 245.7 m at N = 100 with
    zoh, falling as the grid is refined), and the paper's differs from ours; "all fuel
    used" is discretisation-independent and is tested tightly.
    """
    p = replace(load_problem(BL2010), intervals=50)
    res = planner.solve(p)
    assert res.status == "min_error", res.message
    assert 240.0 <= res.landing_error_m <= 290.0
    assert res.fuel_kg >= 399.9
    assert abs(res.position_m[-1, 2]) < 1e-6
    assert np.linalg.norm(res.velocity_m_per_s[-1]) < 1e-6
    assert res.lossless_gap <= 1e-5
    check_constraints(res, p)


def test_fixed_tf_infeasible_target_gives_min_error(planner, mars50):
    """At tf = 70 s the target is out of reach (window 76-80 s): two-step fallback."""
    res = planner.solve(mars50, tf_s=70.0)
    assert res.status == "min_error", res.message
    assert res.landing_error_m > 100.0
    check_constraints(res, mars50)
    # Step 2 keeps step 1's error: it cannot land closer than the minimum error.
    step1 = planner.solve_fixed(mars50, 70.0, "err")
    assert res.landing_error_m <= step1.value * (1 + 1e-5) + 1e-5
    assert res.landing_error_m >= step1.value * (1 - 1e-4) - 1e-4


def test_no_soft_landing_is_typed_infeasible(planner, mars50):
    # tf = 25 s: not enough time to cancel 125 m/s against gravity anywhere.
    res = planner.solve(mars50, tf_s=25.0)
    assert res.status == "infeasible", res.message
    assert res.position_m.shape == (0, 3) and math.isnan(res.fuel_kg)
    # An engine that cannot lift the vehicle: typed result from the full search, no raise.
    weak = replace(mars50, thrust_min_N=1000.0, thrust_max_N=2000.0)
    res = planner.solve(weak)
    assert res.status == "infeasible", res.message
    res = solve_gfold(mars50, tf_s=-5.0)
    assert res.status == "infeasible"


def test_dpp_resolve_is_faster_than_first_solve(mars50):
    fresh = GfoldPlanner()
    p = replace(mars50, intervals=40)
    t0 = time.perf_counter()
    first = fresh.solve_fixed(p, 78.0)
    t_first = time.perf_counter() - t0
    assert first.status == "ok"
    times = []
    for tf in (77.5, 78.5, 79.0):
        t0 = time.perf_counter()
        again = fresh.solve_fixed(p, tf)
        times.append(time.perf_counter() - t0)
        assert again.status == "ok"
    assert np.median(times) < t_first
    assert len(fresh._models) == 1  # one compiled model for the key


def test_planner_replan_from_the_plan_state(planner, mars50, mars_plan):
    """Re-plan from node 10 of the plan (relative to target): the tail is still optimal."""
    k = 10
    t_k = mars_plan.t_s[k]
    n_models = len(planner._models)
    res = planner.replan(mars50, mars_plan.position_m[k], mars_plan.velocity_m_per_s[k],
                         mars_plan.mass_kg[k], warm=mars_plan.tf_s - t_k)
    assert res.status == "optimal", res.message
    remaining = mars_plan.mass_kg[k] - mars_plan.mass_kg[-1]
    # Bellman: the tail of an optimal plan is (near) optimal; the new grid differs, so
    # allow a little either way.
    assert res.fuel_kg == pytest.approx(remaining, abs=1.0)
    assert len(planner._models) == n_models  # same key: no recompilation


def test_default_tf_range_brackets_the_window(mars50):
    lo, hi = default_tf_range(mars50)
    # Physical bounds of the Mars case: velocity cancel time ~20.6 s, fuel ~158.2 s.
    assert lo == pytest.approx(20.60, abs=0.05)
    assert hi == pytest.approx(400.0 / (mars50.alpha_effective_s_per_m * mars50.thrust_min_N))
    assert lo < 76.0 and hi > 80.0


def test_alpha_is_divided_by_cos_cant(mars50):
    assert mars50.alpha_s_per_m == pytest.approx(1 / (225 * 9.80665))
    assert mars50.alpha_s_per_m == pytest.approx(4.53e-4, rel=2e-3)  # Blackmore's print
    assert mars50.alpha_effective_s_per_m == pytest.approx(
        4.532e-4 / math.cos(math.radians(27)), rel=1e-3)


def test_search_finds_a_window_the_grid_steps_over(planner, mars50, monkeypatch):
    """With 5 grid points (34 s apart) no grid tf is feasible; the landing-error search
    (continuous in tf, zero on the 76-80 s window) must still find the window."""
    import gnc_client.flight.guidance.tf_search as tf_search

    monkeypatch.setattr(tf_search, "GRID_POINTS", 5)
    res = planner.solve(mars50)
    assert res.status == "optimal", res.message
    assert "window found via landing error" in res.message
    assert 76.0 <= res.tf_s <= 80.5
    assert res.fuel_kg == pytest.approx(399.10, abs=0.3)
