"""G-FOLD: lossless-convexified minimum-fuel powered descent as one parametrised SOCP.

This is problem 2 of Acikmese & Ploen (2007), "Convex programming approach to powered
descent guidance for Mars landing", JGCD 30(5), in their log-mass variables

    z = ln m,   u = T_c / m,   sigma = Gamma / m,

with the exp(-z) thrust bounds replaced by that paper's Taylor expansions about
z0(t) = ln(m_wet - alpha rho2 t):

    mu1 [1 - (z - z0) + (z - z0)^2 / 2] <= sigma <= mu2 [1 - (z - z0)],
    mu1 = rho1 exp(-z0), mu2 = rho2 exp(-z0),   z0(t) <= z <= ln(m_wet - alpha rho1 t).

Both expansions are conservative (e^-w <= 1 - w + w^2/2 for w >= 0 and e^-w >= 1 - w),
so the true thrust T = u exp(z) obeys rho1 <= |T| <= rho2 at every control node.
If the target cannot be reached, the prioritised two-step problem of Blackmore,
Acikmese & Scharf (2010), JGCD 33(4), is used instead: (1) minimise the landing error
|r(tf)| with r_z(tf) = 0, v(tf) = 0 and the glide-slope apex at the landed point;
(2) minimum fuel subject to |r(tf)| <= d*.

Frame x east, y north, z up, origin at the target.  Mass-flow convention: alpha is
per newton of thrust along the engine axis; with engines canted by phi and thrust
bounds given as effective (axial) thrust the problem uses alpha / cos(phi) (see
:mod:`gnc_client.flight.guidance.problem`).  Blackmore 2010 prints alpha = 4.53e-4 s/m; their
results only reproduce with alpha / cos(27 deg).

Discretisation: N intervals, dt = tf / N.
  "zoh": u and sigma held constant over each interval; the linear dynamics
         x' = A x + B (u + g) (A holds the planet-rotation Coriolis and centrifugal
         terms) are discretised exactly with the matrix exponential of the augmented
         system, gravity entering as a constant input, and z_{k+1} = z_k - alpha dt sigma_k.
  "foh": u and sigma linear between nodes (N + 1 control nodes), also exact.

Every tf-dependent quantity (the discrete A and B matrices, the z0 profile, mu1, mu2)
is a cvxpy Parameter, so each problem is compiled once per (N, discretisation,
constraint set) and re-solves skip canonicalisation (DPP).  The log-mass is carried
as its offset w = z - z0(t) >= 0 from the max-thrust profile (z0 enters the mass
dynamics as the parameter z0_k - z0_k+1); the mu1 bound is then written as
w^2 <= 2 (sigma / mu1 + w - 1) and the mu2 bound as sigma <= mu2 - mu2 w, with 1/mu1
precomputed, so that every parameter multiplies only a variable (parameter * parameter
would not be DPP) and no bound is a difference of large numbers.

Measured (bench/bench_gfold.py, 2-core shared machine): a DPP re-solve at N = 100 takes
about 16 ms, all but ~2 ms of it inside clarabel (about 24 interior-point iterations).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import cvxpy as cp
import numpy as np

import scipy.linalg

from scenes.rotations import skew

from .problem import GfoldProblem
from .result import GuidanceResult, _frozen, failed_result

# clarabel settings (measured in bench/bench_gfold.py, tests in tests/gnc_client):
# - tol_feas 1e-10 instead of 1e-8: at 1e-8 the true thrust overshot rho2 by up to
#   3e-6 relative on the Blackmore case (|u| > sigma by 4e-7); at 1e-10 both are
#   ~1e-8, for about two more iterations;
# - no iterative refinement of the KKT solves: it was ~40 % of clarabel's time here
#   and, with the tighter tolerance, every constraint still holds to 1e-6 relative.
SOLVER = cp.CLARABEL
SOLVER_OPTS = {"tol_feas": 1e-10, "iterative_refinement_enable": False}

_OK = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
_INFEASIBLE = (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE)


@dataclass(frozen=True)
class ModelKey:
    """What changes the structure of the SOCP (everything else is a Parameter value)."""

    intervals: int
    discretization: str
    glide_slope: bool
    speed_limit: bool
    pointing: bool

    @staticmethod
    def of(problem: GfoldProblem) -> "ModelKey":
        return ModelKey(problem.intervals, problem.discretization,
                        problem.glide_slope_deg is not None, problem.speed_max_m_per_s is not None,
                        problem.pointing_max_deg is not None)


def continuous_matrices(planet_rate_rad_per_s) -> tuple[np.ndarray, np.ndarray]:
    """A, B of x' = A x + B (u + g), x = [r, v], in a frame rotating at omega."""
    A = np.zeros((6, 6))
    A[:3, 3:] = np.eye(3)
    if planet_rate_rad_per_s is not None:
        S = skew(np.asarray(planet_rate_rad_per_s, dtype=float))
        A[3:, :3] = -S @ S
        A[3:, 3:] = -2.0 * S
    B = np.vstack([np.zeros((3, 3)), np.eye(3)])
    return A, B


def discrete_matrices(A: np.ndarray, B: np.ndarray, dt: float, discretization: str):
    """Exact discretisation by the matrix exponential of the augmented system.

    zoh: x+ = Ad x + Bd (u_k + g).
    foh: x+ = Ad x + Bm u_k + Bp u_{k+1} + Bd g   (u linear over the interval).
    Returns (Ad, Bd, Bm, Bp); Bm = Bd, Bp = 0 for zoh.
    """
    n, m = B.shape
    if discretization == "zoh":
        M = np.zeros((n + m, n + m))
        M[:n, :n] = A
        M[:n, n:] = B
        E = scipy.linalg.expm(M * dt)
        Ad, Bd = E[:n, :n], E[:n, n:]
        return Ad, Bd, Bd, np.zeros_like(Bd)
    # foh: augment with u and its constant rate w = (u_{k+1} - u_k) / dt.
    M = np.zeros((n + 2 * m, n + 2 * m))
    M[:n, :n] = A
    M[:n, n:n + m] = B
    M[n:n + m, n + m:] = np.eye(m)
    E = scipy.linalg.expm(M * dt)
    Ad, G1, G2 = E[:n, :n], E[:n, n:n + m], E[:n, n + m:]
    return Ad, G1, G1 - G2 / dt, G2 / dt


class _Model:
    """The three SOCPs (min fuel, min landing error, min fuel at bounded error) for one key.

    They share variables and Parameters; each cp.Problem is compiled on its first solve
    and re-solved from its DPP cache afterwards.
    """

    def __init__(self, key: ModelKey):
        self.key = key
        N = key.intervals
        zoh = key.discretization == "zoh"
        nc = N if zoh else N + 1  # control nodes
        self.nc = nc

        # The log-mass is carried as w = z - z0(t) >= 0, its offset from the max-thrust
        # profile: w is O(0.1) where z is O(10), so the mu2 bound sigma <= mu2 (1 - w)
        # has no cancellation (written in z it is the difference of two O(60) numbers,
        # and the true thrust overshot rho2 by ~1e-6 relative).
        x = cp.Variable((6, N + 1), name="x")
        w = cp.Variable(N + 1, name="w")
        u = cp.Variable((3, nc), name="u")
        s = cp.Variable(nc, name="sigma")
        self.x, self.w, self.u, self.s = x, w, u, s

        p = {
            "x0": cp.Parameter(6, name="x0"),
            "w_init": cp.Parameter(name="w_init"),  # ln m_wet - z0(0) = 0 unless clipped
            "Ad": cp.Parameter((6, 6), name="Ad"),
            "Bm": cp.Parameter((6, 3), name="Bm"),
            "cg": cp.Parameter((6, 1), name="cg"),  # Bd @ g, the gravity step
            "alpha_dt": cp.Parameter(nonneg=True, name="alpha_dt"),
            "dz0": cp.Parameter(N, name="dz0"),  # z0(t_k) - z0(t_k+1) >= 0
            "wmax": cp.Parameter(N + 1, name="wmax"),  # ln(m_wet - alpha rho1 t) - z0
            "inv_mu1": cp.Parameter(nc, nonneg=True, name="inv_mu1"),
            "mu2": cp.Parameter(nc, nonneg=True, name="mu2"),
            "w_dry": cp.Parameter(name="w_dry"),  # ln m_dry - z0(tf)
        }
        if not zoh:
            p["Bp"] = cp.Parameter((6, 3), name="Bp")
        if key.pointing:
            p["cos_point"] = cp.Parameter(name="cos_point")
        if key.glide_slope:
            p["tan_glide"] = cp.Parameter(nonneg=True, name="tan_glide")
        if key.speed_limit:
            p["vmax"] = cp.Parameter(nonneg=True, name="vmax")
        self.p = p

        r, v = x[:3, :], x[3:, :]
        ones_row = np.ones((1, N))
        if zoh:
            dyn = [x[:, 1:] == p["Ad"] @ x[:, :-1] + p["Bm"] @ u + p["cg"] @ ones_row,
                   w[1:] == w[:-1] + p["dz0"] - p["alpha_dt"] * s]
        else:
            dyn = [x[:, 1:] == p["Ad"] @ x[:, :-1] + p["Bm"] @ u[:, :-1] + p["Bp"] @ u[:, 1:]
                   + p["cg"] @ ones_row,
                   w[1:] == w[:-1] + p["dz0"] - 0.5 * p["alpha_dt"] * (s[:-1] + s[1:])]
        wc = w[:nc]
        common = [
            x[:, 0] == p["x0"],
            w[0] == p["w_init"],
            *dyn,
            w >= 0,  # z >= z0
            w <= p["wmax"],
            w[N] >= p["w_dry"],
            cp.SOC(s, u, axis=0),
            # mu1 [1 - w + w^2/2] <= sigma, divided through by mu1 > 0.
            cp.square(wc) <= 2.0 * (cp.multiply(p["inv_mu1"], s) + wc - 1.0),
            s <= p["mu2"] - cp.multiply(p["mu2"], wc),
            v[:, N] == 0,
        ]
        if key.pointing:
            common.append(u[2, :] >= p["cos_point"] * s)
        if key.speed_limit:
            # The first node is the given state, not a decision: constrain k >= 1.
            common.append(cp.SOC(p["vmax"] * np.ones(N), v[:, 1:], axis=0))

        def glide(apex_xy, apex_z):
            # Nodes 1..N-1: node 0 is given, node N is the apex itself (a cone tip is a
            # degenerate point for an interior-point method).
            if not key.glide_slope or N < 2:
                return []
            rel_xy = r[:2, 1:N] - apex_xy
            rel_z = r[2, 1:N] - apex_z
            return [cp.SOC(rel_z, p["tan_glide"] * rel_xy, axis=0)]

        # Minimum fuel == maximum z_N == minimum sum of sigma (z_N = z_0 - alpha dt sum).
        # Minimising sum(sigma) rather than -z_N matters numerically: it gives the thrust
        # cone a multiplier of order 1 instead of alpha dt ~ 1e-3, so the interior-point
        # complementarity leaves a lossless gap (sigma - |u|)/sigma of ~1e-8, not ~5e-5.
        weights = np.ones(nc)
        if not zoh:
            weights[[0, -1]] = 0.5  # trapezoid, as in the foh mass dynamics
        fuel_obj = cp.Minimize(weights @ s)
        self.fuel = cp.Problem(fuel_obj, common + [r[:, N] == 0] + glide(np.zeros((2, 1)), 0.0))
        landed_xy = cp.reshape(r[:2, N], (2, 1), order="F")
        err_cons = common + [r[2, N] == 0] + glide(landed_xy @ np.ones((1, N - 1)), 0.0)
        self.err = cp.Problem(cp.Minimize(cp.norm(r[:2, N])), err_cons)
        self.dmax = cp.Parameter(nonneg=True, name="dmax")
        self.fuel_err = cp.Problem(fuel_obj, err_cons + [cp.SOC(self.dmax, r[:2, N])])

    def problems(self) -> dict[str, cp.Problem]:
        return {"fuel": self.fuel, "err": self.err, "fuel_err": self.fuel_err}

    def set_parameters(self, problem: GfoldProblem, tf: float) -> bool:
        """Load the Parameters for this problem and tf.  False if tf is trivially infeasible."""
        key, p = self.key, self.p
        N = key.intervals
        dt = tf / N
        alpha = problem.alpha_effective_s_per_m
        rho1, rho2 = problem.thrust_min_N, problem.thrust_max_N
        m_wet, m_dry = problem.wet_mass_kg, problem.dry_mass_kg
        t = dt * np.arange(N + 1)
        m_hi = m_wet - alpha * rho1 * t
        if m_hi[-1] < m_dry:
            # Even minimum thrust all the way burns more than the fuel: no solution.
            return False
        # z0 = ln(m_wet - alpha rho2 t), floored at the dry mass: z >= ln m_dry holds
        # anyway (mass decreases and z_N >= ln m_dry), and the Taylor bounds stay valid
        # for any expansion point below z.
        z0 = np.log(np.maximum(m_wet - alpha * rho2 * t, m_dry))
        A, B = continuous_matrices(problem.planet_rate_rad_per_s)
        Ad, Bd, Bm, Bp = discrete_matrices(A, B, dt, key.discretization)
        g = np.asarray(problem.gravity_m_per_s2, dtype=float)
        p["x0"].value = np.concatenate([problem.position_m, problem.velocity_m_per_s])
        p["w_init"].value = math.log(m_wet) - z0[0]
        p["Ad"].value = Ad
        p["Bm"].value = Bm
        if "Bp" in p:
            p["Bp"].value = Bp
        p["cg"].value = (Bd @ g).reshape(6, 1)
        p["alpha_dt"].value = alpha * dt
        p["dz0"].value = z0[:-1] - z0[1:]
        p["wmax"].value = np.log(m_hi) - z0
        z0c = z0[: self.nc]
        p["inv_mu1"].value = np.exp(z0c) / rho1
        p["mu2"].value = rho2 * np.exp(-z0c)
        p["w_dry"].value = math.log(m_dry) - z0[-1]
        self.z0 = z0
        if "cos_point" in p:
            p["cos_point"].value = math.cos(math.radians(problem.pointing_max_deg))
        if "tan_glide" in p:
            p["tan_glide"].value = math.tan(math.radians(problem.glide_slope_deg))
        if "vmax" in p:
            p["vmax"].value = problem.speed_max_m_per_s
        return True


@dataclass(frozen=True)
class FixedTfSolution:
    """Outcome of one SOCP at a fixed tf (internal currency of the tf search)."""

    status: str  # "ok", "infeasible", "solver_error"
    tf_s: float
    value: float  # fuel_kg for fuel problems, landing error for "err"
    result: GuidanceResult | None
    message: str = ""


class GfoldPlanner:
    """Caches compiled G-FOLD SOCPs so that re-plans only re-load Parameter values.

    One planner per thread (cvxpy problems are stateful).  Typical use in a landing loop::

        planner = GfoldPlanner()
        plan = planner.solve(problem)                       # first plan, tf searched
        ...
        plan = planner.replan(problem, r_rel_target_m, v_m_per_s, mass_kg,
                              warm=plan.tf_s - elapsed_s)   # later, from the new state

    Positions are always relative to the (possibly new) target: re-targeting is a shift.
    """

    def __init__(self) -> None:
        self._models: dict[ModelKey, _Model] = {}
        self.solves = 0  # SOCPs solved by this planner (all problems)

    def model(self, key: ModelKey) -> _Model:
        m = self._models.get(key)
        if m is None:
            m = _Model(key)
            self._models[key] = m
        return m

    # -- one SOCP -----------------------------------------------------------------
    def solve_fixed(self, problem: GfoldProblem, tf_s: float, kind: str = "fuel",
                    dmax_m: float | None = None) -> FixedTfSolution:
        """Solve one SOCP ("fuel", "err" or "fuel_err") at a fixed tf."""
        t_start = time.perf_counter()
        key = ModelKey.of(problem)
        try:
            model = self.model(key)
            if not (math.isfinite(tf_s) and tf_s > 0) or not model.set_parameters(problem, tf_s):
                return FixedTfSolution("infeasible", tf_s, math.inf, None,
                                       f"tf = {tf_s:.3f} s is outside the fuel-limited range")
            prob = model.problems()[kind]
            if kind == "fuel_err":
                model.dmax.value = float(dmax_m)
            self.solves += 1
            prob.solve(solver=SOLVER, **SOLVER_OPTS)
        except (cp.error.SolverError, ValueError, ArithmeticError) as exc:
            return FixedTfSolution("solver_error", tf_s, math.inf, None,
                                   f"{type(exc).__name__}: {exc}")
        status = prob.status
        if status in _INFEASIBLE:
            return FixedTfSolution("infeasible", tf_s, math.inf, None, f"SOCP {kind}: {status}")
        if status not in _OK or model.x.value is None:
            return FixedTfSolution("solver_error", tf_s, math.inf, None, f"SOCP {kind}: {status}")
        elapsed = time.perf_counter() - t_start
        res = self._extract(problem, model, tf_s, "optimal" if kind == "fuel" else "min_error",
                            elapsed, status)
        value = res.landing_error_m if kind == "err" else res.fuel_kg
        return FixedTfSolution("ok", tf_s, value, res, res.message)

    @staticmethod
    def _extract(problem: GfoldProblem, model: _Model, tf: float, status: str, elapsed: float,
                 solver_status: str) -> GuidanceResult:
        N = model.key.intervals
        x, u, s = model.x.value, model.u.value, model.s.value
        z = model.w.value + model.z0
        mass = np.exp(z)
        nc = model.nc
        unorm = np.linalg.norm(u, axis=0)
        gap = float(np.max((s - unorm) / np.maximum(s, 1e-300)))
        thrust = (u * mass[:nc]).T
        r_f = x[:3, N]
        msg = "" if solver_status == cp.OPTIMAL else f"solver status {solver_status}"
        return GuidanceResult(
            status=status, tf_s=float(tf), t_s=_frozen(np.linspace(0.0, tf, N + 1), (N + 1,)),
            position_m=_frozen(x[:3].T, (N + 1, 3)), velocity_m_per_s=_frozen(x[3:].T, (N + 1, 3)),
            thrust_N=_frozen(thrust, (nc, 3)), mass_kg=_frozen(mass, (N + 1,)),
            fuel_kg=float(problem.wet_mass_kg - mass[-1]),
            landing_error_m=float(np.linalg.norm(r_f)), lossless_gap=gap, solve_time_s=elapsed,
            intervals=N, discretization=model.key.discretization, message=msg, socp_solves=1,
            accel_command_m_per_s2=_frozen(u.T, (nc, 3)))

    # -- public entry points ------------------------------------------------------------
    def solve(self, problem: GfoldProblem, tf_s: float | None = None,
              warm: "GuidanceResult | float | None" = None) -> GuidanceResult:
        """Plan a descent: min fuel, else min landing error; never raises on solver trouble.

        tf_s (or problem.tf_s) fixes the time of flight; otherwise it is searched over
        problem.tf_range_s or the physical default range.  ``warm`` (a previous result or
        a tf guess in seconds) makes the search start with a local bracket around it.
        """
        from .tf_search import plan  # local import: tf_search imports this module

        t0 = time.perf_counter()
        solves0 = self.solves
        try:
            res = plan(self, problem, tf_s if tf_s is not None else problem.tf_s, warm)
        except Exception as exc:  # noqa: BLE001 - the public API returns failures as values
            return failed_result("solver_error", problem.intervals, problem.discretization,
                                 time.perf_counter() - t0, f"{type(exc).__name__}: {exc}",
                                 self.solves - solves0)
        from dataclasses import replace

        return replace(res, solve_time_s=time.perf_counter() - t0,
                       socp_solves=self.solves - solves0)

    def replan(self, problem: GfoldProblem, position_m, velocity_m_per_s, mass_kg: float,
               tf_s: float | None = None, warm: "GuidanceResult | float | None" = None
               ) -> GuidanceResult:
        """Re-plan from a new state; position relative to the current target."""
        try:
            p = problem.with_state(position_m, velocity_m_per_s, mass_kg)
        except ValueError as exc:
            return failed_result("solver_error", problem.intervals, problem.discretization, 0.0,
                                 f"bad state: {exc}")
        return self.solve(p, tf_s=tf_s, warm=warm)


_DEFAULT_PLANNER: GfoldPlanner | None = None


def default_planner() -> GfoldPlanner:
    """A process-wide planner, so repeated solve_gfold calls reuse compiled problems."""
    global _DEFAULT_PLANNER
    if _DEFAULT_PLANNER is None:
        _DEFAULT_PLANNER = GfoldPlanner()
    return _DEFAULT_PLANNER


def solve_gfold(problem: GfoldProblem, tf_s: float | None = None,
                warm: "GuidanceResult | float | None" = None) -> GuidanceResult:
    """Solve a G-FOLD problem (see :meth:`GfoldPlanner.solve`); failures are typed results."""
    return default_planner().solve(problem, tf_s=tf_s, warm=warm)
