"""The consistency monitor: a windowed chi-square test of each sensor's normalised innovations."""
import numpy as np
import pytest

from gnc_client.flight.navigation import ekf_slam as E
from gnc_client.flight.navigation import fusion as FU
from gnc_client.flight.navigation.consistency import ConsistencyConfig, ConsistencyMonitor
from gnc_client.flight.navigation.geometry import matrix_to_quat

from . import synthetic as S


def test_a_consistent_stream_rarely_fires_and_a_biased_one_does():
    rng = np.random.default_rng(3)
    mon = ConsistencyMonitor(ConsistencyConfig(window_s=30.0, min_count=4, max_count=12, probability=0.999))
    # 3-dof innovations drawn from the covariance the filter states: chi^2_3 NIS
    fired = 0
    for k in range(3000):
        nu = rng.standard_normal(3)
        fired += mon.add("dem", 2.0 * k, float(nu @ nu), 3, "position", nu) is not None
    assert fired <= 12                          # ~1e-3 per test (overlapping windows) plus slack
    mon.reset()
    bias = np.array([4.0, 0.0, 0.0])            # a 4-sigma bias along x
    hits = []
    for k in range(8):
        nu = bias + 0.3 * rng.standard_normal(3)
        det = mon.add("dem", 2.0 * k, float(nu @ nu), 3, "position", nu)
        if det is not None:
            hits.append(det)
    assert hits and hits[0].count == 4          # the first full window already fails
    w, V = np.linalg.eigh(hits[0].inflation)
    assert abs(V[0, -1]) > 0.99 and np.sqrt(w[-1]) == pytest.approx(4.0, rel=0.2)


def test_window_ages_out_and_config_is_checked():
    mon = ConsistencyMonitor(ConsistencyConfig(window_s=10.0, min_count=3))
    for t in (0.0, 20.0, 40.0, 60.0):            # each alone in its window: never a test
        assert mon.add("s", t, 100.0, 2, "position", [1.0, 0.0, 0.0]) is None
    with pytest.raises(ValueError, match="window_s"):
        ConsistencyConfig(window_s=0.0)
    with pytest.raises(ValueError, match="max_count"):
        ConsistencyConfig(min_count=5, max_count=4)
    with pytest.raises(ValueError, match="probability"):
        ConsistencyConfig(probability=1.0)


def test_the_navigator_detects_an_injected_fix_bias_in_flight_and_widens_along_it():
    """A filter sure of its position to 1 m gets map fixes with an injected 10 m bias along y (a
    wrong peak, a misregistered map). The gate rejects them one by one; the monitor must see the
    window fail within a few fixes (not at touchdown), inflate the position covariance along y,
    log it as an event, and then the fixes are taken again."""
    R = S.nadir_attitude(0.0)
    truth = np.array([0.0, 0.0, 800.0])
    st = E.initial_state(0.0, truth, [0, 0, 0], matrix_to_quat(R), sigma_position_m=1.0,
                         sigma_velocity_m_per_s=0.01, sigma_attitude_rad=1e-4)
    nav = FU.TerrainRelativeNavigator(st, S.gravity, [])
    hover = R.T @ np.array([0.0, 0.0, S.G_ENCELADUS])
    rng = np.random.default_rng(1)
    bias = np.array([0.0, 10.0])
    accepted = []
    for k in range(12):
        t = 6.0 * (k + 1)
        for j in range(60):
            nav.imu(t - 6.0 + 0.1 * (j + 1), hover, np.zeros(3))
        rep = nav.position_fix(t, truth[:2] + bias + rng.normal(0, 0.5, 2), 0.25 * np.eye(2))
        accepted.append(rep.n_accepted)
    events = [e for e in nav.drain_events() if e["kind"] == "consistency"]
    assert events, "no consistency event"
    first = events[0]
    assert first["sensor"] == "map_relative" and first["t_s"] <= 6.0 * 6
    assert first["block"] == "position" and abs(first["direction"][1]) > 0.99
    assert first["inflation_sigma"] == pytest.approx(10.0, rel=0.2)
    assert accepted[0] == 0 and accepted[-1] == 1           # rejected at first, taken after the inflation
    assert abs(nav.state.position_m[1] - (truth[1] + bias[1])) < 2.0


def test_the_monitor_can_be_switched_off():
    R = S.nadir_attitude(0.0)
    st = E.initial_state(0.0, [0, 0, 800.0], [0, 0, 0], matrix_to_quat(R), sigma_position_m=1.0)
    nav = FU.TerrainRelativeNavigator(st, S.gravity, [], config=FU.NavigatorConfig(consistency_monitor=False))
    for k in range(8):
        nav.position_fix(float(k), np.array([0.0, 10.0]), 0.25 * np.eye(2))
    assert not [e for e in nav.drain_events() if e["kind"] == "consistency"]


def test_the_inflation_is_only_the_excess_over_the_stated_covariance():
    """Innovations consistent with a wide stated sigma along y (a fix that knows y poorly) and
    biased along x: the inflation lies along x alone, as large as the bias beyond its sigma."""
    rng = np.random.default_rng(5)
    mon = ConsistencyMonitor(ConsistencyConfig(min_count=4, max_count=12))
    S = np.diag([0.25, 400.0, 0.25])
    det = None
    for k in range(12):
        nu = np.array([3.0, 20.0 * rng.standard_normal(), 0.5 * rng.standard_normal()])
        det = det or mon.add("dem", 2.0 * k, float(nu @ np.linalg.solve(S, nu)), 3, "position", nu, S)
    assert det is not None
    w, V = np.linalg.eigh(det.inflation)
    assert abs(V[0, -1]) > 0.98 and np.sqrt(w[-1]) == pytest.approx(np.sqrt(9.0 - 0.25), rel=0.1)
    assert w[-2] < 0.2 * w[-1]
