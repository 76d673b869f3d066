"""Science interest of landing sites from the distance to the plume sources.

Interest classes {N, L, M, H} (paper 2.3.3) come from the fuzzy rule base
``science`` in rules.toml on ``q = (r - r_excl) / r_sci`` with ``r`` the
horizontal distance to the *nearest* plume source: close to a vent (just
outside its exclusion radius) is H, far is N.  Inside a vent's
planetary-protection exclusion radius the site is N and *excluded* (never a
landing candidate, goodness 8), whatever its safety.
"""
from __future__ import annotations

import numpy as np

from .fuzzy import RuleSet, default_rules, evaluate
from .maps import GridSpec


def science_map(grid: GridSpec, plume_sources_m, *, exclusion_radius_m, science_radius_m: float = 300.0,
                rules: RuleSet | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(interest in [0, 1], excluded mask, distance to the nearest source in m) on the grid.

    ``plume_sources_m``: (M, 2) or (M, 3) scene positions (only x, y are used).
    ``exclusion_radius_m``: a float or one per source.  With no sources the
    interest is 0 (N) everywhere and nothing is excluded.
    """
    rules = rules or default_rules()
    if not (np.isfinite(science_radius_m) and science_radius_m > 0):
        raise ValueError(f"science_radius_m must be finite and > 0, got {science_radius_m!r}")
    src = np.asarray(plume_sources_m, dtype=float)
    xs, ys = grid.cell_centres_m()
    X, Y = np.meshgrid(xs, ys)
    if src.size == 0:
        z = np.zeros(grid.shape)
        return z, np.zeros(grid.shape, dtype=bool), np.full(grid.shape, np.inf)
    src = src.reshape(-1, src.shape[-1])
    if src.shape[1] not in (2, 3) or not np.all(np.isfinite(src)):
        raise ValueError(f"plume_sources_m must be finite (M, 2) or (M, 3), got shape {src.shape}")
    excl = np.broadcast_to(np.asarray(exclusion_radius_m, dtype=float), (src.shape[0],))
    if np.any(~np.isfinite(excl)) or np.any(excl < 0):
        raise ValueError(f"exclusion_radius_m must be finite and >= 0, got {exclusion_radius_m!r}")
    # (M, ny, nx) distances: M is a handful of vents.
    r = np.hypot(X[None] - src[:, 0, None, None], Y[None] - src[:, 1, None, None])
    excluded = np.any(r < excl[:, None, None], axis=0)
    # Distance outside each vent's own exclusion ring; nearest vent wins.
    q = np.min(np.maximum(r - excl[:, None, None], 0.0), axis=0) / science_radius_m
    interest = evaluate(rules.rulebases["science"], q)
    interest = np.where(excluded, 0.0, interest)
    return interest, excluded, np.min(r, axis=0)
