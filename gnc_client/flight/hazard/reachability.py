"""Reachability of landing sites: a shrunk ballistic-plus-divert ellipse, classes {U, M, R}.

Model (paper 2.3.3 after Serrano & Seraji; domain-facts [D/P]):

* fall time to the ground ``t_b = (-w + sqrt(w^2 + 2 g h)) / g`` with ``w``
  the *downward* speed and ``h`` the height above the ground reference;
* ellipse centre: the ballistic impact point ``p0 + v_h t_b`` (optionally
  pulled back towards the lander by ``centre_frac``: a powered lander that
  brakes its horizontal speed uniformly stops at ``p0 + v_h T / 2``);
* semi-axes ``shrink * 0.5 * a_max * T^2`` along-track (horizontal velocity
  direction) and cross-track, ``T = t_b * time_frac``;
* normalised distance ``d`` = ellipse radius through the site; classes
  R for ``d < r_limit`` (0.6), M for ``r_limit <= d < 1``, U for ``d >= 1``.

The paper found the published ellipse too large against its guidance and
shrank it; here ``shrink`` is a parameter (default 0.5, the paper's
"significantly smaller") and :func:`gfold_agreement` measures the agreement
with G-FOLD on a grid of candidate sites (figures in RULES.md: for the
Enceladus terminal-descent vehicle the unshrunk ellipse is already
conservative).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .maps import GridSpec

U, M, R = 0, 1, 2
CLASS_NAMES = ("U", "M", "R")


@dataclass(frozen=True)
class ReachParams:
    gravity_m_per_s2: float = 0.1136            # Enceladus surface gravity (GM / R^2)
    a_max_along_m_per_s2: float = 0.3           # horizontal divert acceleration along track
    a_max_cross_m_per_s2: float = 0.3           # ... and across it
    shrink: float = 0.5                         # the paper's "significantly smaller" ellipse
    centre_frac: float = 1.0                    # 1: ballistic impact; 0.5: uniform braking
    time_frac: float = 1.0                      # T = time_frac * t_b
    r_limit: float = 0.6                        # R below, M up to 1

    def __post_init__(self) -> None:
        for name in ("gravity_m_per_s2", "a_max_along_m_per_s2", "a_max_cross_m_per_s2", "shrink", "time_frac"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"ReachParams.{name} must be finite and > 0, got {v!r}")
        if not (0.0 <= self.centre_frac <= 1.0):
            raise ValueError(f"ReachParams.centre_frac must be in [0, 1], got {self.centre_frac!r}")
        if not (0.0 < self.r_limit < 1.0):
            raise ValueError(f"ReachParams.r_limit must be in (0, 1), got {self.r_limit!r}")

    @staticmethod
    def from_lander(thrust_max_N: float, mass_kg: float, pointing_max_rad: float, *,
                    gravity_m_per_s2: float = 0.1136, **kw) -> "ReachParams":
        """Divert acceleration from the engine: the horizontal part of full thrust that the
        pointing limit allows while still holding the weight."""
        if not (thrust_max_N > 0 and mass_kg > 0 and 0 < pointing_max_rad <= np.pi):
            raise ValueError(f"from_lander: need thrust_max_N > 0, mass_kg > 0, pointing in (0, pi]; got "
                             f"{thrust_max_N!r}, {mass_kg!r}, {pointing_max_rad!r}")
        a = thrust_max_N / mass_kg
        a_h = min(np.sqrt(max(a * a - gravity_m_per_s2 ** 2, 0.0)), a * np.sin(min(pointing_max_rad, np.pi / 2)))
        return ReachParams(gravity_m_per_s2=gravity_m_per_s2, a_max_along_m_per_s2=float(a_h),
                           a_max_cross_m_per_s2=float(a_h), **kw)


@dataclass(frozen=True)
class ReachEllipse:
    centre_m: np.ndarray          # (2,) scene xy
    along_hat: np.ndarray         # (2,) unit, along-track
    semi_along_m: float
    semi_cross_m: float
    fall_time_s: float


def fall_time_s(height_m: float, down_speed_m_per_s: float, g: float) -> float:
    """Ballistic fall time from ``height_m`` with downward speed ``w`` (negative: rising)."""
    h = max(float(height_m), 0.0)
    w = float(down_speed_m_per_s)
    return float((-w + np.sqrt(w * w + 2.0 * g * h)) / g)


def reach_ellipse(position_m, velocity_m_per_s, ground_z_m: float, params: ReachParams) -> ReachEllipse:
    p = np.asarray(position_m, dtype=float)
    v = np.asarray(velocity_m_per_s, dtype=float)
    if p.shape != (3,) or v.shape != (3,) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
        raise ValueError(f"position_m and velocity_m_per_s must be finite 3-vectors, got {p!r}, {v!r}")
    tb = fall_time_s(p[2] - ground_z_m, -v[2], params.gravity_m_per_s2)
    vh = v[:2]
    speed = float(np.linalg.norm(vh))
    along = vh / speed if speed > 1e-6 else np.array([1.0, 0.0])
    centre = p[:2] + params.centre_frac * vh * tb
    T = params.time_frac * tb
    a = params.shrink * 0.5 * params.a_max_along_m_per_s2 * T * T
    b = params.shrink * 0.5 * params.a_max_cross_m_per_s2 * T * T
    return ReachEllipse(centre, along, max(a, 1e-9), max(b, 1e-9), tb)


def reach_distance(xy_m: np.ndarray, ell: ReachEllipse) -> np.ndarray:
    """Normalised ellipse distance of scene points ``xy_m[..., :2]`` (1 = on the edge)."""
    xy = np.asarray(xy_m, dtype=float)
    dlt = xy[..., :2] - ell.centre_m
    cross_hat = np.array([-ell.along_hat[1], ell.along_hat[0]])
    da = dlt @ ell.along_hat
    dc = dlt @ cross_hat
    return np.sqrt((da / ell.semi_along_m) ** 2 + (dc / ell.semi_cross_m) ** 2)


def classify(d: np.ndarray, r_limit: float = 0.6) -> np.ndarray:
    """int8 classes: 2 R (d < r_limit), 1 M (r_limit <= d < 1), 0 U (d >= 1 or NaN)."""
    d = np.asarray(d, dtype=float)
    out = np.zeros(d.shape, dtype=np.int8)
    out[d < 1.0] = M
    out[d < r_limit] = R
    return out


def reachability_map(grid: GridSpec, position_m, velocity_m_per_s, ground_z_m: float,
                     params: ReachParams) -> tuple[np.ndarray, np.ndarray, ReachEllipse]:
    """(normalised distance d, class map, the ellipse) on the grid's cell centres."""
    ell = reach_ellipse(position_m, velocity_m_per_s, ground_z_m, params)
    xs, ys = grid.cell_centres_m()
    X, Y = np.meshgrid(xs, ys)
    d = reach_distance(np.stack([X, Y], axis=-1), ell)
    return d, classify(d, params.r_limit), ell


# --------------------------------------------------------------------------- G-FOLD check
@dataclass(frozen=True)
class AgreementReport:
    sites_m: np.ndarray           # (n, 3) candidate sites (scene)
    reach_class: np.ndarray       # (n,) int8
    feasible: np.ndarray          # (n,) bool: G-FOLD status "optimal" to that site
    statuses: tuple[str, ...]
    reachable_feasible_rate: float   # fraction of R sites that G-FOLD can reach (NaN if none is R)
    overall_agreement: float         # fraction where (class != U) == feasible, M counted as reachable
    n_reachable: int


def gfold_agreement(problem, position_m, velocity_m_per_s, mass_kg: float, sites_m: np.ndarray,
                    params: ReachParams, *, ground_z_m: float = 0.0, intervals: int | None = None,
                    planner=None) -> AgreementReport:
    """Solve G-FOLD from the lander state to every candidate site and compare with the ellipse.

    ``problem`` is a :class:`gnc_client.flight.guidance.GfoldProblem` (the vehicle and
    constraints); it is re-posed per site in the site-centred frame the solver
    expects (position relative to the site, z up).  A site is G-FOLD feasible
    when the status is "optimal" (the "min_error" fallback lands elsewhere).
    """
    from dataclasses import replace

    from gnc_client.flight.guidance import GfoldPlanner

    sites = np.asarray(sites_m, dtype=float)
    if sites.ndim != 2 or sites.shape[1] not in (2, 3):
        raise ValueError(f"sites_m must have shape (n, 2) or (n, 3), got {sites.shape}")
    if sites.shape[1] == 2:
        sites = np.column_stack([sites, np.full(len(sites), ground_z_m)])
    p = np.asarray(position_m, dtype=float)
    v = np.asarray(velocity_m_per_s, dtype=float)
    ell = reach_ellipse(p, v, ground_z_m, params)
    cls = classify(reach_distance(sites[:, :2], ell), params.r_limit)
    base = problem if intervals is None else replace(problem, intervals=int(intervals))
    planner = planner if planner is not None else GfoldPlanner()
    statuses = []
    for s in sites:  # one SOCP search per candidate site (a check, not a hot path)
        res = planner.solve(base.with_state(p - s, v, mass_kg))
        statuses.append(res.status)
    feasible = np.array([st == "optimal" for st in statuses])
    isR = cls == R
    rate = float(feasible[isR].mean()) if isR.any() else float("nan")
    overall = float(np.mean((cls != U) == feasible))
    return AgreementReport(sites, cls, feasible, tuple(statuses), rate, overall, int(isR.sum()))
