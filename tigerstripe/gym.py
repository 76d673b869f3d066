"""A Gymnasium environment on the plant: ``Tigerstripe/Landing-v0``.

    import gymnasium as gym
    import tigerstripe.gym  # registers the environment
    env = gym.make("Tigerstripe/Landing-v0", scene="test_small")
    obs, info = env.reset(seed=3)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

It runs the vehicle socket's in-process twin (:class:`gnc_client.vehicle_client.InProcessVehicle`)
on a sensor server it starts on loopback, so an agent sees what flight software sees and never
the truth:

- **action** (``Box``, 4): ``[thrust_N, ax, ay, az]``: the effective thrust along the thrust axis,
  in [0, thrust_max_N], and the direction the thrust axis should point, in the scene frame (the
  plant's attitude control slews to it with body +x toward the approach heading; a zero direction
  holds the attitude).
- **observation** (``Dict``): ``t_s``; ``imu_delta_v_body_m_per_s`` and ``imu_delta_angle_body_rad``
  (the IMU increments of the step, zero-padded to a fixed count, ``imu_count`` of them valid);
  ``star_tracker_attitude_wxyz`` and ``star_tracker_valid`` (the step's last star-tracker answer);
  ``lidar_range_m`` (the last flash-Lidar range image, 0 where no return) when ``frames=True``.
- **info** of ``reset``: the handover (the navigation state at the gate with its sigmas), the
  nominal target and the vehicle's nominal model (``model``); of the last step: the truth ``score``.
- **reward**: 0 on every step but the last. When the run ends on the ground: 100 minus the
  distance to the nominal target in metres if the plant's verdict is success, else minus 10 minus
  how far each broken requirement was exceeded (metres beyond the landing radius, m/s beyond a
  speed limit, 50 for a hazard); a run that ends off the ground gets -100.
- **terminated** when the run ends (touchdown or off the map); **truncated** at ``max_time_s``.
"""
from __future__ import annotations

import copy
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

__all__ = ["LandingEnv", "ENV_ID"]

ENV_ID = "Tigerstripe/Landing-v0"


class LandingEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, scene: str = "test_small", step_s: float = 0.5, max_time_s: float | None = None,
                 frames: bool = False, server: str | None = None):
        from gnc_client.embedded_server import EmbeddedServer, ServerAddress
        from gnc_client.truth.plant_server import PlantSession
        from gnc_client.truth.sensor_link import SensorLink
        from gnc_client.vehicle_client import InProcessVehicle
        from scenes.schema import load_scene

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.scene = load_scene(scene)
        self._embedded = None
        if server is None:
            self._embedded = EmbeddedServer(self.scene.source_path, seed=self.scene.seed)
            address = self._embedded.start()
            run_seed_in_hello = False        # a server of our own: its terrain and noise are this env's
        else:
            address = ServerAddress.from_base(server)
            run_seed_in_hello = True         # a shared server keys each run's noise by its seed
        try:
            session = PlantSession(self.scene, lambda seed: SensorLink(
                address, client_name="tigerstripe-gym", run_seed=seed if run_seed_in_hello else None))
            self.vehicle = InProcessVehicle(session)
        except BaseException:
            self.close()
            raise
        model = self.vehicle.model
        self.model = model
        dt = float(model["dt_s"])
        ticks = step_s / dt
        if not (step_s > 0 and abs(ticks - round(ticks)) < 1e-6 and step_s <= model["max_step_s"]):
            raise ValueError(f"step_s must be a whole number of {dt:g} s ticks up to {model['max_step_s']:g} s, "
                             f"got {step_s!r}")
        self.step_s = float(step_s)
        self.max_time_s = float(self.scene.simulation.max_time_s if max_time_s is None else max_time_s)
        if not self.max_time_s > 0:
            raise ValueError(f"max_time_s must be > 0, got {max_time_s!r}")
        self.frames = bool(frames)
        self.imu_per_step = int(round(self.step_s * model["imu"]["rate_hz"]))
        thrust_max = float(model["vehicle"]["thrust_max_N"])
        self.action_space = spaces.Box(low=np.array([0.0, -1.0, -1.0, -1.0]),
                                       high=np.array([thrust_max, 1.0, 1.0, 1.0]), dtype=np.float64)
        obs = {
            "t_s": spaces.Box(0.0, np.inf, (1,), np.float64),
            "imu_count": spaces.Box(0.0, float(self.imu_per_step), (1,), np.float64),
            "imu_delta_v_body_m_per_s": spaces.Box(-np.inf, np.inf, (self.imu_per_step, 3), np.float64),
            "imu_delta_angle_body_rad": spaces.Box(-np.inf, np.inf, (self.imu_per_step, 3), np.float64),
            "star_tracker_attitude_wxyz": spaces.Box(-1.0, 1.0, (4,), np.float64),
            "star_tracker_valid": spaces.Box(0.0, 1.0, (1,), np.float64),
        }
        lid = model["sensors"]["lidar"].get("model", {})
        self._lidar_shape = (int(lid.get("height", 1)), int(lid.get("width", 1)))
        if self.frames:
            obs["lidar_range_m"] = spaces.Box(0.0, np.inf, self._lidar_shape, np.float64)
        self.observation_space = spaces.Dict(obs)
        self._heading = np.asarray(model["vehicle"]["heading_scene"], dtype=float)
        self._attitude = np.array([1.0, 0.0, 0.0, 0.0])
        self._done = True

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        run_seed = int(seed) if seed is not None else int(self.np_random.integers(0, 2**31 - 1))
        r = self.vehicle.reset(run_seed)
        self._attitude = np.asarray(r["handover"]["attitude_wxyz"], dtype=float)
        self._star = (np.asarray(r["handover"]["attitude_wxyz"], dtype=float), 0.0)
        self._lidar = np.zeros(self._lidar_shape)
        self._take_frames(r["frames"])
        self._t_s = float(r["t_s"])
        self._done = False
        obs = self._observation(self._t_s, np.zeros((0, 3)), np.zeros((0, 3)))
        info = {"seed": run_seed, "handover": r["handover"], "nominal_target_m": r["nominal_target_m"],
                "model": copy.deepcopy(self.model)}      # new data on every call: users keep what they get
        return obs, info

    def step(self, action):
        if self._done:
            raise RuntimeError("step() after the episode ended: call reset()")
        a = np.asarray(action, dtype=float).reshape(4)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 4 finite numbers, got {action!r}")
        a = np.clip(a, self.action_space.low, self.action_space.high)
        axis = a[1:]
        if np.linalg.norm(axis) > 1e-9:
            self._attitude = _attitude_for(axis, self._heading)
        m = self.vehicle.step(float(a[0]), self.step_s, attitude_wxyz=self._attitude)
        self._t_s = float(m.t_s)
        for s in m.star_tracker:
            self._star = ((s["attitude_wxyz"], 1.0) if s["attitude_wxyz"] is not None else (self._star[0], 0.0))
        self._take_frames(m.frames)
        obs = self._observation(m.t_s, m.imu_delta_v_body_m_per_s, m.imu_delta_angle_body_rad)
        terminated = bool(m.done)
        truncated = (not terminated) and self._t_s - float(self.scene.initial_state.t_s) >= self.max_time_s - 1e-9
        reward, info = 0.0, {"events": m.events}
        if terminated or truncated:
            score = self.vehicle.score()
            info["score"] = score
            if terminated:
                reward = landing_reward(score, self.scene.requirements)
            self._done = True
        return obs, float(reward), terminated, bool(truncated), info

    def close(self):
        vehicle = getattr(self, "vehicle", None)
        if vehicle is not None:
            vehicle.close()
            self.vehicle = None
        if self._embedded is not None:
            self._embedded.stop()
            self._embedded = None

    # ------------------------------------------------------------------ helpers
    def _take_frames(self, frames) -> None:
        for f in frames:
            if f.sensor == "lidar" and f.ranges_m is not None:
                r = np.asarray(f.ranges_m, dtype=float)
                self._lidar = np.where(np.isfinite(r), r, 0.0)

    def _observation(self, t_s, dv, dth) -> dict[str, Any]:
        n = min(len(dv), self.imu_per_step)
        pad_v = np.zeros((self.imu_per_step, 3))
        pad_a = np.zeros((self.imu_per_step, 3))
        pad_v[:n] = np.asarray(dv, dtype=float)[:n]
        pad_a[:n] = np.asarray(dth, dtype=float)[:n]
        q, valid = self._star
        obs = {"t_s": np.array([float(t_s)]), "imu_count": np.array([float(n)]),
               "imu_delta_v_body_m_per_s": pad_v, "imu_delta_angle_body_rad": pad_a,
               "star_tracker_attitude_wxyz": np.clip(np.asarray(q, dtype=float), -1.0, 1.0),
               "star_tracker_valid": np.array([float(valid)])}
        if self.frames:
            obs["lidar_range_m"] = self._lidar.copy()
        return obs


def landing_reward(score: dict, requirements) -> float:
    """The documented reward of a finished run (module docstring)."""
    if not score.get("landed"):
        return -100.0
    if score.get("success"):
        return 100.0 - float(score["distance_to_nominal_m"])
    R = requirements
    penalty = 10.0
    penalty += max(0.0, float(score["distance_to_nominal_m"]) - R.landing_radius_m)
    penalty += max(0.0, float(score["touchdown_vertical_speed_m_per_s"]) - R.touchdown_vertical_speed_max_m_per_s)
    penalty += max(0.0, float(score["touchdown_horizontal_speed_m_per_s"]) - R.touchdown_horizontal_speed_max_m_per_s)
    if score.get("touchdown_on_hazard") is not False:
        penalty += 50.0
    return -penalty


def _attitude_for(axis_scene, heading_scene) -> np.ndarray:
    """q_scene_body with body +z along ``axis_scene`` and body +x toward the heading."""
    from gnc_client.attitude import attitude_from_axis_and_heading

    return np.asarray(attitude_from_axis_and_heading(np.asarray(axis_scene, float) / np.linalg.norm(axis_scene),
                                                     heading_scene), dtype=float)


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="tigerstripe.gym:LandingEnv")

