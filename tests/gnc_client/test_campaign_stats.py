"""Confidence bounds of campaign figures against outside authorities: Clopper-Pearson against the
known closed forms and scipy's exact binomial test, the percentile bootstrap against scipy's bootstrap
and against its coverage of a known distribution's percentile."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from gnc_client import campaign_stats
from gnc_client.campaign import campaign_statistics
from gnc_client.campaign_stats import bootstrap_percentile_ci, clopper_pearson


def test_clopper_pearson_known_values():
    # k = n: the lower bound is (alpha/2) ** (1/n) in closed form.
    assert clopper_pearson(20, 20)[0] == pytest.approx(0.8316, abs=5e-5)
    assert clopper_pearson(100, 100)[0] == pytest.approx(0.9638, abs=5e-5)
    assert clopper_pearson(20, 20) == pytest.approx([0.025 ** (1 / 20), 1.0], abs=1e-12)
    assert clopper_pearson(0, 20) == pytest.approx([0.0, 1 - 0.025 ** (1 / 20)], abs=1e-12)
    assert clopper_pearson(0, 0) is None


@pytest.mark.parametrize("k, n", [(0, 1), (1, 1), (3, 10), (17, 20), (50, 100), (99, 100), (412, 1000)])
def test_clopper_pearson_matches_scipy_exact_binomial_test(k, n):
    ci = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
    assert clopper_pearson(k, n) == pytest.approx([ci.low, ci.high], abs=1e-9)


@pytest.mark.parametrize("k, n", [(-1, 5), (6, 5), (1, -1)])
def test_clopper_pearson_refuses_impossible_counts(k, n):
    with pytest.raises(ValueError, match="0 <= k <= n"):
        clopper_pearson(k, n)


def test_bootstrap_is_deterministic_bounded_and_chunk_independent(monkeypatch):
    x = np.random.default_rng(3).exponential(10.0, size=400)
    a = bootstrap_percentile_ci(x, 50, "distance_to_nominal_m")
    assert a == bootstrap_percentile_ci(x.copy(), 50, "distance_to_nominal_m")
    assert a[0] < np.percentile(x, 50) < a[1]
    # Another figure draws other resamples.
    assert a != bootstrap_percentile_ci(x, 50, "landing_error_m")
    monkeypatch.setattr(campaign_stats, "_CHUNK_VALUES", 1000)   # 2 resamples per chunk
    assert bootstrap_percentile_ci(x, 50, "distance_to_nominal_m") == a
    assert bootstrap_percentile_ci([1.0], 50) is None
    assert bootstrap_percentile_ci([2.0, 2.0, 2.0], 90) == [2.0, 2.0]
    with pytest.raises(ValueError, match="percentile must be in"):
        bootstrap_percentile_ci(x, 120)


@pytest.mark.parametrize("q", [50, 90])
def test_bootstrap_agrees_with_scipy_bootstrap(q):
    x = np.random.default_rng(11).lognormal(2.0, 0.5, size=300)
    ours = bootstrap_percentile_ci(x, q, "x")
    ref = stats.bootstrap((x,), lambda s, axis: np.percentile(s, q, axis=axis), confidence_level=0.95,
                          n_resamples=4000, method="percentile", rng=np.random.default_rng(5)).confidence_interval
    # Two Monte-Carlo estimates of the same interval: within a few per cent of the percentile's value.
    scale = np.percentile(x, q)
    assert ours[0] == pytest.approx(ref.low, abs=0.04 * scale)
    assert ours[1] == pytest.approx(ref.high, abs=0.04 * scale)


def test_bootstrap_covers_the_true_median_about_95_percent_of_the_time():
    # Exponential(1): the true median is ln 2. 200 campaigns of 40 runs.
    rng = np.random.default_rng(2026)
    hits = 0
    for _ in range(200):
        lo, hi = bootstrap_percentile_ci(rng.exponential(1.0, size=40), 50, "x", resamples=500)
        hits += lo <= np.log(2.0) <= hi
    # Binomial(200, 0.95) lies in [180, 198] with probability above 0.999; the percentile bootstrap of a
    # median at n = 40 covers close to its level.
    assert 180 <= hits <= 198, hits


def test_campaign_statistics_put_a_bound_beside_every_rate_and_percentile():
    recs = [{"run": i, "success": i < 18, "landed": i < 19, "touchdown_on_hazard": (i == 18) if i < 19 else None,
             "distance_to_nominal_m": 5.0 + i, "landing_error_m": 1.0 + 0.1 * i, "fuel_used_kg": 10.0 + i,
             "nav_position_error_at_touchdown_m": 0.5 + 0.01 * i,
             "touchdown_from_chosen_ground_m": 0.2 * i} for i in range(20)]
    st = campaign_statistics(recs, 50.0)
    assert st["success_rate"] == pytest.approx(0.9)
    assert st["success_rate_ci95"] == pytest.approx(clopper_pearson(18, 20))
    assert st["landed"] == 19 and st["landed_rate_ci95"] == pytest.approx(clopper_pearson(19, 20))
    hz = st["touchdown_on_hazard"]
    assert hz["runs"] == 19 and hz["count"] == 1 and hz["rate_ci95"] == pytest.approx(clopper_pearson(1, 19))
    d = np.array([r["distance_to_nominal_m"] for r in recs])
    for q in (50, 90, 99):
        assert st["distance_to_nominal_m"][f"p{q}"] == pytest.approx(np.percentile(d, q))
        lo, hi = st["distance_to_nominal_m"][f"p{q}_ci95"]
        assert d.min() <= lo <= np.percentile(d, q) <= hi <= d.max()
    assert st["cep_m_ci95"] == st["distance_to_nominal_m"]["p50_ci95"]
    for figure, qs in (("landing_error_m", (50, 90, 99)), ("fuel_used_kg", (90,)),
                       ("nav_position_error_at_touchdown_m", (50,)), ("touchdown_from_chosen_ground_m", (50, 90))):
        for q in qs:
            assert len(st[figure][f"p{q}_ci95"]) == 2, (figure, q)
    assert st["bounds"]["confidence"] == 0.95
    # The same records give the same bounds, bit for bit.
    assert campaign_statistics(recs, 50.0) == st
