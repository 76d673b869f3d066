"""Confidence bounds for campaign figures: exact binomial bounds for rates, bootstrap bounds for percentiles.

- A rate (k of n runs) gets the Clopper-Pearson interval, the exact binomial interval that never covers
  less than its level: 20 of 20 successes give a two-sided 95 % lower bound of 0.8316.
- A percentile of an error figure gets a percentile-bootstrap interval: the figure recomputed on resamples
  of the runs drawn with replacement, from a fixed seed, so the same records always give the same bounds.
  With few runs the tails (p90, p99) are bounded by the largest values seen, so their intervals are weak.
"""
from __future__ import annotations

import numpy as np
from scipy.stats import beta

from scenes.seeding import subsystem_rng

CONFIDENCE = 0.95
BOOTSTRAP_RESAMPLES = 2000
# The bootstrap's own stream: the bounds depend on the records only, never on a run or scene seed.
BOOTSTRAP_SEED = 0
METHODS = {
    "confidence": CONFIDENCE,
    "rates": "Clopper-Pearson exact binomial interval, two-sided",
    "percentiles": f"percentile bootstrap over runs, {BOOTSTRAP_RESAMPLES} resamples, seeded",
}


def clopper_pearson(k: int, n: int, confidence: float = CONFIDENCE) -> list[float] | None:
    """Two-sided exact interval [lower, upper] for a binomial proportion; None without trials."""
    k, n = int(k), int(n)
    if n < 0 or not 0 <= k <= n:
        raise ValueError(f"clopper_pearson needs 0 <= k <= n, got k={k}, n={n}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if n == 0:
        return None
    a = 1.0 - confidence
    lower = 0.0 if k == 0 else float(beta.ppf(a / 2.0, k, n - k + 1))
    upper = 1.0 if k == n else float(beta.ppf(1.0 - a / 2.0, k + 1, n - k))
    return [lower, upper]


def bootstrap_percentile_ci(values, q: float, figure: str = "", confidence: float = CONFIDENCE,
                            resamples: int = BOOTSTRAP_RESAMPLES) -> list[float] | None:
    """Percentile-bootstrap interval [lower, upper] for the ``q``-th percentile of ``values``; None below 2 values.

    ``figure`` names the figure (e.g. "distance_to_nominal_m"), so that two figures never share resamples.
    """
    x = np.asarray(values, dtype=float)
    if x.ndim != 1:
        raise ValueError(f"bootstrap needs a 1-D sample, got shape {x.shape}")
    if not 0.0 <= q <= 100.0:
        raise ValueError(f"percentile must be in [0, 100], got {q}")
    if int(resamples) < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    if x.size < 2:
        return None
    rng = subsystem_rng(BOOTSTRAP_SEED, f"campaign.bootstrap.{figure}", int(round(q * 1000)), x.size)
    # Resamples in chunks of at most ~4 M values, so memory stays bounded for any campaign size;
    # successive draws from one generator give the same numbers as a single draw.
    rows = max(1, _CHUNK_VALUES // x.size)
    stats = np.empty(int(resamples))
    for start in range(0, int(resamples), rows):
        stop = min(int(resamples), start + rows)
        idx = rng.integers(0, x.size, size=(stop - start, x.size))
        stats[start:stop] = np.percentile(x[idx], q, axis=1)
    a = 1.0 - confidence
    lo, hi = np.percentile(stats, [100.0 * a / 2.0, 100.0 * (1.0 - a / 2.0)])
    return [float(lo), float(hi)]


_CHUNK_VALUES = 4_000_000
