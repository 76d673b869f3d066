"""Tigerstripe/Landing-v0: Gymnasium's own checker passes, the same seed and actions give the same
observations, the observations carry no truth, and a run ends with the documented reward."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import tigerstripe.gym as tg


@pytest.fixture(scope="module")
def env():
    e = gym.make(tg.ENV_ID, scene="test_small", step_s=0.5, max_time_s=20.0, frames=True)
    try:
        yield e
    finally:
        e.close()


def test_gymnasium_check_env_passes(env):
    check_env(env.unwrapped, skip_render_check=True)


def rollout(env, seed: int, actions) -> list:
    obs, info = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, reward, terminated, truncated, _ = env.step(a)
        out.append((obs, reward, terminated, truncated))
        if terminated or truncated:
            break
    return out


def assert_same(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    else:
        np.testing.assert_array_equal(a, b)


def test_the_same_seed_and_actions_give_identical_observations(env):
    rng = np.random.default_rng(0)
    actions = [np.array([rng.uniform(100, 400), 0.0, 0.0, 1.0]) for _ in range(6)]
    a = rollout(env, 21, actions)
    b = rollout(env, 21, actions)
    assert_same(a, b)
    c = rollout(env, 22, actions)
    assert not np.array_equal(a[1][0]["imu_delta_v_body_m_per_s"], c[1][0]["imu_delta_v_body_m_per_s"])


def test_observations_hold_measurements_only(env):
    obs, info = env.reset(seed=5)
    assert set(obs) == {"t_s", "imu_count", "imu_delta_v_body_m_per_s", "imu_delta_angle_body_rad",
                        "star_tracker_attitude_wxyz", "star_tracker_valid", "lidar_range_m"}
    assert "truth" not in str(sorted(info)) and set(info) == {"seed", "handover", "nominal_target_m", "model"}
    obs, *_ = env.step(np.array([150.0, 0.0, 0.0, 1.0]))
    assert obs["imu_count"][0] == 50 and np.any(obs["imu_delta_v_body_m_per_s"] != 0)
    assert np.any(obs["lidar_range_m"] > 0)


def test_the_time_limit_truncates_and_the_score_comes_with_the_last_step(env):
    env.reset(seed=5)
    hover = np.array([150.0, 0.0, 0.0, 1.0])
    for _ in range(100):
        obs, reward, terminated, truncated, info = env.step(hover)
        if terminated or truncated:
            break
    assert truncated and not terminated and reward == 0.0
    assert obs["t_s"][0] == pytest.approx(20.0)
    assert info["score"]["landed"] is False and "reasons" in info["score"]
    with pytest.raises(RuntimeError, match="reset"):
        env.step(hover)


def test_the_reward_follows_the_verdict():
    from scenes.schema import Requirements

    R = Requirements()
    ok = {"landed": True, "success": True, "distance_to_nominal_m": 12.0}
    assert tg.landing_reward(ok, R) == pytest.approx(88.0)
    far = {"landed": True, "success": False, "distance_to_nominal_m": R.landing_radius_m + 5.0,
           "touchdown_vertical_speed_m_per_s": 0.5, "touchdown_horizontal_speed_m_per_s": 0.1,
           "touchdown_on_hazard": False}
    assert tg.landing_reward(far, R) == pytest.approx(-15.0)
    assert tg.landing_reward({"landed": False}, R) == -100.0
