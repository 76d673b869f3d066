"""Fly Tigerstripe/Landing-v0 with the project's reference guidance and control as the policy.

    python examples/gym_reference_guidance.py [--scene test_small_gate_200m] [--seed 4]

The policy sees only the environment's observations: the IMU increments, the star tracker and the
Lidar's range image (``frames=True``), plus the handover and the nominal models from ``reset``.
Navigation here is a strapdown integration of the IMU from the handover, with the star tracker's
attitude when it answers and the Lidar as an altimeter over the target's ground; it has no
terrain-relative horizontal fixes, so the touchdown lies about the handover's horizontal error
from the target. Guidance is the reference flight software's: G-FOLD from the estimate to the
terminal gate above the nominal target (``gnc_client.flight.guidance.to_gate``), re-planned every
``[guidance] replan_period_s``, and ``gnc_client.flight.control.Controller`` following the plan and
flying the terminal descent. Prints the episode's return and the plant's verdict.
"""
from __future__ import annotations

import argparse
import json
import math
import sys

import gymnasium as gym
import numpy as np

import tigerstripe.gym as tg
from gnc_client.attitude import quat_from_rotvec, quat_multiply, quat_rotate
from gnc_client.flight.control import Controller, ControllerParams, ReferenceTrajectory, terminal_gate_point_m
from gnc_client.dynamics import GravityModel, VehicleParams, non_thrust_acceleration_m_per_s2
from gnc_client.flight.guidance import GfoldPlanner
from gnc_client.flight.guidance.to_gate import problem_to_gate


class StrapdownNavigator:
    """Position, velocity and attitude from the IMU increments; star-tracker attitude; Lidar height."""

    def __init__(self, handover: dict, gravity: GravityModel, ground_z_m: float):
        self.p = np.array(handover["position_m"], dtype=float)
        self.v = np.array(handover["velocity_m_per_s"], dtype=float)
        self.q = np.array(handover["attitude_wxyz"], dtype=float)
        self.gravity = gravity
        self.ground_z_m = ground_z_m
        self.omega_scene = np.asarray(gravity.rotation_rate_scene_rad_per_s, dtype=float)

    def imu(self, obs: dict, period_s: float) -> None:
        for dv, dth in zip(obs["imu_delta_v_body_m_per_s"][: int(obs["imu_count"][0])],
                           obs["imu_delta_angle_body_rad"][: int(obs["imu_count"][0])]):
            spin_body = quat_rotate(self.q * np.array([1, -1, -1, -1]), self.omega_scene)   # the gyro adds it
            self.q = quat_multiply(self.q, quat_from_rotvec(dth - spin_body * period_s))
            self.q /= np.linalg.norm(self.q)
            a = quat_rotate(self.q, dv / period_s) + non_thrust_acceleration_m_per_s2(self.p, self.v, self.gravity)
            self.p = self.p + self.v * period_s + 0.5 * a * period_s**2
            self.v = self.v + a * period_s

    def star_tracker(self, obs: dict) -> None:
        if obs["star_tracker_valid"][0] > 0.5:
            self.q = np.asarray(obs["star_tracker_attitude_wxyz"], dtype=float)

    def lidar(self, obs: dict, target_m) -> None:
        """Over the target's ground (within 30 m of it) the Lidar's height fixes the vertical."""
        ranges = obs.get("lidar_range_m")
        if ranges is None or not np.any(ranges > 0) or np.hypot(*(self.p[:2] - target_m[:2])) > 30.0:
            return
        up_body = quat_rotate(self.q * np.array([1, -1, -1, -1]), np.array([0.0, 0.0, 1.0]))
        height_m = float(np.median(ranges[ranges > 0])) * max(float(up_body[2]), 0.1)   # nadir boresight
        self.p[2] += 0.5 * (self.ground_z_m + height_m - self.p[2])


def fly(scene: str, seed: int) -> dict:
    env = gym.make(tg.ENV_ID, scene=scene, step_s=0.1, frames=True)
    try:
        obs, info = env.reset(seed=seed)
        s = env.unwrapped.scene
        model = info["model"]
        mv = model["vehicle"]
        vehicle = VehicleParams(dry_mass_kg=mv["dry_mass_kg"], wet_mass_kg=mv["wet_mass_kg"], isp_s=mv["isp_s"],
                                thrust_min_N=mv["thrust_min_N"], thrust_max_N=mv["thrust_max_N"],
                                cant_deg=mv["cant_deg"], throttle_time_constant_s=mv["throttle_time_constant_s"],
                                attitude_rate_max_deg_per_s=math.degrees(mv["attitude_rate_max_rad_per_s"]),
                                heading_scene=tuple(mv["heading_scene"]))
        gravity = GravityModel.from_site(s.site_frame)
        target = np.asarray(info["nominal_target_m"], dtype=float)
        nav = StrapdownNavigator(info["handover"], gravity, ground_z_m=float(target[2]))
        params = ControllerParams.from_scene(s)
        controller = Controller(params, vehicle, gravity)
        planner = GfoldPlanner()
        mass = vehicle.wet_mass_kg
        t, last_plan, total, plan_end = float(obs["t_s"][0]), -math.inf, 0.0, None
        period = 1.0 / model["imu"]["rate_hz"]
        while True:
            if t - last_plan >= s.guidance.replan_period_s and controller.phase == "track":
                gate = terminal_gate_point_m(target, params)
                g = non_thrust_acceleration_m_per_s2(gate, np.zeros(3), gravity)
                problem = problem_to_gate(nav.p, nav.v, mass, gate, g, vehicle, s.guidance, s.lander.pointing_max_deg,
                                          gravity.rotation_rate_scene_rad_per_s)
                if problem is not None:
                    # the time left of the present plan seeds the final-time search, as the closed loop does
                    warm = None if plan_end is None else max(plan_end - t, 5.0)
                    result = planner.solve(problem, warm=warm)
                    if result.status in ("optimal", "min_error"):
                        controller.set_reference(ReferenceTrajectory.from_guidance(result, t, target_scene_m=gate),
                                                 target_m=target)
                        plan_end = t + result.tf_s
                last_plan = t
            engine_on = True
            if controller.reference is None:
                thrust_scene = -non_thrust_acceleration_m_per_s2(nav.p, np.zeros(3), gravity) * mass
            else:
                cmd = controller.command(t, nav.p, nav.v, mass, thrust_axis_scene=quat_rotate(nav.q, [0, 0, 1]))
                thrust_scene = np.asarray(cmd.thrust_scene_N, dtype=float)
                engine_on = bool(cmd.engine_on)      # a min-fuel plan coasts: the engine is then off
            magnitude = (float(np.clip(np.linalg.norm(thrust_scene), vehicle.thrust_min_N, vehicle.thrust_max_N))
                         if engine_on else 0.0)
            action = np.concatenate([[magnitude], thrust_scene / max(np.linalg.norm(thrust_scene), 1e-9)])
            obs, reward, terminated, truncated, step_info = env.step(action)
            total += reward
            mass -= magnitude * vehicle.mass_flow_per_thrust_kg_per_N_s * 0.1
            nav.imu(obs, period)
            nav.star_tracker(obs)
            nav.lidar(obs, target)
            t = float(obs["t_s"][0])
            if terminated or truncated:
                return {"return": total, "terminated": terminated, "truncated": truncated, **step_info["score"],
                        "estimate_position_m": nav.p.tolist()}
    finally:
        env.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="test_small_gate_200m")
    ap.add_argument("--seed", type=int, default=4)
    a = ap.parse_args(argv)
    out = fly(a.scene, a.seed)
    print(json.dumps(out, default=float))
    return 0 if out["landed"] else 1


if __name__ == "__main__":
    sys.exit(main())
