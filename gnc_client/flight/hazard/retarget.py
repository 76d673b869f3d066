"""Retargeting: the centre of the largest good area inside the reachable set, with hysteresis.

Candidates are the cells that are seen (by the lidar, by default), safe
(fused safety >= ``safety_min``), reachable (class R), outside every
planetary-protection zone, and good (goodness <= ``goodness_max``).  The
current target is judged the same way except for the reach class (by
default): guidance already holds a G-FOLD plan to it, which is better
evidence of reachability than the ellipse.  The
Euclidean distance transform of the candidate mask gives each candidate the
radius of the largest candidate disk centred on it (the map edge counts as
unknown, hence as a border); the score is

    score = min(clearance_m, clearance_cap_m) * (8 - goodness) / 8

so the centres of the largest good areas win (the "centre of largest area"
rule of the paper's planned method [46], in place of its "highest goodness"),
and goodness breaks ties between areas of equal size.  The cap stops a huge
open plain far away from outbidding a roomy-enough site near the target;
remaining ties go to the site nearest the current target.  With ``max_divert_m`` set, only
cells within that distance of ``nominal_target_xy_m`` are candidates.  Hysteresis: the current
target is kept while it is still a candidate, unless the best site beats it
by ``margin`` (relative) and lies more than ``min_move_m`` away.  Every
decision carries a reason string for the event log; with no candidate at all
the decision is "no safe site known" and the current target is kept.

``preference = "nominal"`` puts the mission first: the landing is meant for the science target
(``nominal_target_xy_m``), so every candidate with the room the lander needs
(``min_clearance_m``) is good enough, and the best site is the candidate nearest the nominal
target (ties to the larger score). The current target is kept while it is a candidate, unless a
candidate lies ``closer_by_m`` nearer the nominal target; an unsafe current target moves to the
candidate nearest the nominal target. ``preference = "room"`` is the score above.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .fuzzy import RuleSet, default_rules, evaluate
from .maps import HazardMaps
from .reachability import CLASS_NAMES, R


PREFERENCES = ("room", "nominal")


@dataclass(frozen=True)
class RetargetParams:
    safety_min: float = 0.55          # between the L (0.4) and M (0.7) singletons
    goodness_max: float = 5.0         # 0 very good .. 8 unsafe
    min_clearance_m: float = 0.0      # candidate disk radius needed (footprint is already in the features)
    clearance_cap_m: float = 10.0     # room beyond this is not worth more (5 footprint radii of the default lander)
    margin: float = 0.25              # a new site must score 25 % better to replace a safe target
    min_move_m: float = 1.0           # ... and be farther than this from it
    require_lidar: bool = True        # slope is only known where the lidar saw
    # The current target already has a G-FOLD plan: its reachability is known
    # from guidance, so only safety (not the ellipse class) can make HDA leave it.
    current_reach_from_guidance: bool = True
    # Candidates lie within max_divert_m of nominal_target_xy_m (the mission's target): the
    # landing requirement is a circle about it, and with maps from 800 m up a chain of
    # retargets, each to the best site of a map centred on the last, walked 109 m away.
    nominal_target_xy_m: tuple[float, float] | None = None
    max_divert_m: float = float("inf")
    # "room": the centre of the largest good area (the score); "nominal": the candidate nearest
    # the nominal target (needs nominal_target_xy_m), with min_clearance_m as the room needed
    preference: str = "room"
    # "nominal": a safe target gives way only to a candidate this much nearer the nominal target
    # (less is within the navigation error, and each move costs a re-plan)
    closer_by_m: float = 2.0

    def __post_init__(self) -> None:
        if self.preference not in PREFERENCES:
            raise ValueError(f"RetargetParams.preference must be one of {list(PREFERENCES)}, got {self.preference!r}")
        if self.preference == "nominal" and self.nominal_target_xy_m is None:
            raise ValueError("RetargetParams.preference 'nominal' needs nominal_target_xy_m")
        if not (self.closer_by_m >= 0 and np.isfinite(self.closer_by_m)):
            raise ValueError(f"RetargetParams.closer_by_m must be finite and >= 0, got {self.closer_by_m!r}")
        if not (self.max_divert_m >= 0):
            raise ValueError(f"RetargetParams.max_divert_m must be >= 0, got {self.max_divert_m!r}")
        if self.nominal_target_xy_m is not None and not (
                len(self.nominal_target_xy_m) == 2 and np.all(np.isfinite(self.nominal_target_xy_m))):
            raise ValueError(f"RetargetParams.nominal_target_xy_m must be a finite (x, y), "
                             f"got {self.nominal_target_xy_m!r}")


@dataclass(frozen=True)
class RetargetDecision:
    target_m: np.ndarray              # (3,) scene frame; the current target when nothing changed
    reason: str
    changed: bool
    safe_site_known: bool
    score: float                      # score of the chosen target (NaN if unknown)
    current_score: float              # score of the previous target (0 if unsafe, NaN if unseen)
    clearance_m: float                # candidate-disk radius at the chosen target
    goodness: float                   # goodness at the chosen target


def candidate_mask(maps: HazardMaps, params: RetargetParams, use_reach: bool = True) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        ok = maps.safety_valid & np.isfinite(maps.safety) & (maps.safety >= params.safety_min)
        ok &= ~maps.science_excluded
        if use_reach:  # goodness carries the reach hard limit, so it goes with it
            ok &= maps.reach_class == R
            ok &= np.isfinite(maps.goodness) & (maps.goodness <= params.goodness_max)
    if params.require_lidar:
        ok &= maps.lidar_valid
    ok &= within_divert(maps, params)
    return ok


def _divert_limited(params: RetargetParams) -> bool:
    return params.nominal_target_xy_m is not None and bool(np.isfinite(params.max_divert_m))


def _distance_to_nominal_m(params: RetargetParams, x_m, y_m):
    """Horizontal distance (scene frame) from points to the nominal target (set when limited)."""
    nx, ny = params.nominal_target_xy_m
    return np.hypot(np.asarray(x_m) - nx, np.asarray(y_m) - ny)


def within_divert(maps: HazardMaps, params: RetargetParams) -> np.ndarray:
    """Cells whose centre lies within max_divert_m of the nominal target (all when unset)."""
    if not _divert_limited(params):
        return np.ones(maps.grid.shape, dtype=bool)
    xs, ys = maps.grid.cell_centres_m()
    return _distance_to_nominal_m(params, xs[None, :], ys[:, None]) <= params.max_divert_m


def score_map(maps: HazardMaps, params: RetargetParams,
              use_reach: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(score, clearance_m, candidate mask); score is 0 outside the candidates."""
    cand = candidate_mask(maps, params, use_reach)
    padded = np.pad(cand, 1, constant_values=False).astype(np.uint8)
    edt = cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
    # Distance to the nearest non-candidate cell centre, minus half a cell:
    # the radius of the candidate disk around this cell centre.
    clearance = np.where(cand, (edt - 0.5) * maps.cell_m, 0.0)
    cand = cand & (clearance >= params.min_clearance_m)
    g = np.where(np.isfinite(maps.goodness), maps.goodness, 8.0)
    score = np.where(cand, np.minimum(clearance, params.clearance_cap_m) * np.clip(8.0 - g, 0.0, 8.0) / 8.0, 0.0)
    return score, clearance, cand


def _why_not(maps: HazardMaps, i: int, j: int, params: RetargetParams, clearance: float,
             use_reach: bool = True, goodness: float | None = None) -> str:
    bits = []
    if not maps.safety_valid[i, j]:
        bits.append("not seen by any sensor")
    elif not (maps.safety[i, j] >= params.safety_min):
        bits.append(f"safety {maps.safety[i, j]:.2f} < {params.safety_min:.2f}")
    if params.require_lidar and not maps.lidar_valid[i, j]:
        bits.append("no lidar slope")
    if use_reach and maps.reach_class[i, j] != R:
        bits.append(f"reach class {CLASS_NAMES[int(maps.reach_class[i, j])]} (d={maps.reach_distance[i, j]:.2f})")
    if maps.science_excluded[i, j]:
        bits.append("inside a planetary-protection zone")
    if _divert_limited(params) and not (
            _distance_to_nominal_m(params, *maps.grid.centre_of(i, j)) <= params.max_divert_m):
        bits.append(f"more than {params.max_divert_m:.0f} m from the nominal target")
    if goodness is None:
        goodness = float(maps.goodness[i, j])
    if not (np.isfinite(goodness) and goodness <= params.goodness_max):
        bits.append(f"goodness {goodness:.1f} > {params.goodness_max:.1f}")
    if not bits and clearance < params.min_clearance_m:
        bits.append(f"clearance {clearance:.1f} m < {params.min_clearance_m:.1f} m")
    return ", ".join(bits) if bits else "not a candidate"


def select_target(maps: HazardMaps, current_target_m, params: RetargetParams = RetargetParams(),
                  rules: RuleSet | None = None) -> RetargetDecision:
    """Decide the landing target for this HDA cycle (pure; see the module docstring)."""
    cur = np.asarray(current_target_m, dtype=float).reshape(-1)
    if cur.size == 2:
        cur = np.array([cur[0], cur[1], np.nan])
    if cur.size != 3 or not np.all(np.isfinite(cur[:2])):
        raise ValueError(f"current_target_m must be a finite (x, y[, z]) scene point, got {current_target_m!r}")
    grid = maps.grid
    score, clearance, cand = score_map(maps, params)

    cur_reach = not params.current_reach_from_guidance
    c_clearance, c_cand = (clearance, cand) if cur_reach else score_map(maps, params, use_reach=False)[1:]
    ci, cj, inside = grid.cell_of(cur[:2])
    ci, cj, inside = int(ci), int(cj), bool(inside)
    if inside:
        cur_seen = bool(maps.safety_valid[ci, cj])
        cur_g = float(maps.goodness[ci, cj])
        if not cur_reach and maps.reach_class[ci, cj] != R and cur_seen and not maps.science_excluded[ci, cj]:
            # Goodness of the current target as if reachable (guidance says it is).
            cur_g = float(evaluate((rules or default_rules()).rulebases["goodness"],
                                   maps.safety[ci, cj], 0.0, maps.science[ci, cj]))
        cur_clear = float(c_clearance[ci, cj])
        cur_ok = bool(c_cand[ci, cj]) and np.isfinite(cur_g) and cur_g <= params.goodness_max
        cur_score = (float(min(cur_clear, params.clearance_cap_m) * np.clip(8.0 - cur_g, 0.0, 8.0) / 8.0)
                     if cur_seen and cur_ok else (0.0 if cur_seen else float("nan")))
    else:
        cur_ok, cur_seen, cur_score, cur_g, cur_clear = False, False, float("nan"), float("nan"), 0.0

    def keep(reason: str, known: bool) -> RetargetDecision:
        return RetargetDecision(cur, reason, False, known, cur_score, cur_score, cur_clear, cur_g)

    if not cand.any():
        if not maps.safety_valid.any():
            why = "no sensor data on the map (empty or all-NaN inputs)"
        elif params.require_lidar and not maps.lidar_valid.any():
            why = "no lidar slope anywhere on the map"
        else:
            n_safe = int(np.sum(maps.safety_valid & (np.nan_to_num(maps.safety) >= params.safety_min)))
            n_reach = int(np.sum(maps.reach_class == R))
            why = f"no cell is safe, reachable and good ({n_safe} safe cells, {n_reach} reachable cells"
            if _divert_limited(params):
                why += f", {int(np.sum(within_divert(maps, params)))} cells within the divert limit"
            why += ")"
        return keep(f"no safe site known: {why}; keeping current target", False)

    xs, ys = grid.cell_centres_m()
    span = float(np.hypot(*grid.shape) * grid.cell_m)
    if params.preference == "nominal":
        # Best site: the candidate nearest the nominal target; ties go to the larger score.
        to_nominal = _distance_to_nominal_m(params, xs[None, :], ys[:, None])
        flat = np.argmin(np.where(cand, to_nominal - 1e-9 * score / max(float(score.max()), 1e-12), np.inf))
    else:
        # Best site: highest score; ties go to the site nearest the current target.
        dist = np.hypot(xs[None, :] - cur[0], ys[:, None] - cur[1])
        flat = np.argmax(np.where(cand, score - 1e-9 * dist / span, -np.inf))
    bi, bj = np.unravel_index(flat, score.shape)
    best_xy = grid.centre_of(bi, bj)
    z = maps.elevation_m[bi, bj]
    best = np.array([best_xy[0], best_xy[1], z if np.isfinite(z) else cur[2]])
    b_score = float(score[bi, bj])
    b_clear = float(clearance[bi, bj])
    b_g = float(maps.goodness[bi, bj])
    move = float(np.hypot(best[0] - cur[0], best[1] - cur[1]))
    best_txt = (f"({best[0]:.1f}, {best[1]:.1f}) m, clearance {b_clear:.1f} m, goodness {b_g:.1f}, "
                f"score {b_score:.2f}")

    if not inside:
        return keep(f"current target outside the HDA map; keeping it (best site in map {best_txt})", True)
    if not cur_seen:
        return keep(f"current target not observed this cycle; keeping it (best site {best_txt})", True)
    if not cur_ok:
        why = _why_not(maps, ci, cj, params, cur_clear, use_reach=cur_reach, goodness=cur_g)
        return RetargetDecision(best, f"current target unsafe ({why}); retarget to {best_txt}", True, True,
                                b_score, 0.0, b_clear, b_g)
    if params.preference == "nominal":
        cur_d = float(_distance_to_nominal_m(params, cur[0], cur[1]))
        best_d = float(_distance_to_nominal_m(params, best[0], best[1]))
        if best_d < cur_d - params.closer_by_m and move > params.min_move_m:
            return RetargetDecision(best, f"a safe site {cur_d - best_d:.1f} m nearer the nominal target "
                                          f"({best_d:.1f} m from it); retarget {move:.1f} m to {best_txt}",
                                    True, True, b_score, cur_score, b_clear, b_g)
        return keep(f"current target still safe ({cur_d:.1f} m from the nominal target, clearance "
                    f"{cur_clear:.1f} m, goodness {cur_g:.1f}); nearest safe site to the nominal target "
                    f"{best_d:.1f} m from it", True)
    if b_score > cur_score * (1.0 + params.margin) and move > params.min_move_m:
        return RetargetDecision(best, f"better site by {100 * (b_score / max(cur_score, 1e-12) - 1):.0f} % "
                                      f"(current score {cur_score:.2f}); retarget {move:.1f} m to {best_txt}",
                                True, True, b_score, cur_score, b_clear, b_g)
    return keep(f"current target still safe (score {cur_score:.2f}, clearance {cur_clear:.1f} m, goodness "
                f"{cur_g:.1f}); best site {best_txt} is within the {100 * params.margin:.0f} % margin", True)
