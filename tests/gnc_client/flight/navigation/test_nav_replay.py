"""Replay of recorded closed-loop sensor data through the navigation block (regression).

The fixture holds the first 30 s of a closed-loop landing on ``scenes/test_small.toml`` (terrain
of the scene's own seed 7, run seed 2 for the dispersions and the navigator's initial error):
the IMU samples (10 Hz), camera frames (2 Hz), Lidar clouds (1 Hz), the orbital prior map and
the truth, recorded from the loop.  On this run the navigator used to hold a confident
velocity error of ~1.3 m/s: the 1 Hz Lidar never gave camera features a depth (the camera frame
at the Lidar time is processed first, so the latest cloud was always 0.5-1 s old and the
sync window was 0.3 s), the 128 px camera's delayed-start triangulation never reached the depth
threshold, and the camera made no updates at all.  The truth here is outside truth: the
simulator's state, never seen by the filter.
"""
from __future__ import annotations

import json
import warnings
from pathlib import Path
from types import SimpleNamespace

import dataclasses
import numpy as np
import pytest

from gnc_client.dynamics import GravityModel, TruthState
from gnc_client.flight.nav_block import NavigationBlock
from gnc_client.flight.navigation.geometry import so3_log
from scenes.frames import quat_to_matrix
from scenes.schema import load_scene, replace_seed
from scenes.seeding import subsystem_rng

ROOT = Path(__file__).resolve().parents[4]
FIXTURE = ROOT / "tests" / "fixtures" / "navigation" / "test_small_seed2_30s.npz"


def _replay(t_end_s: float):
    d = np.load(FIXTURE)
    meta = json.loads(str(d["meta"]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene = replace_seed(load_scene(ROOT / meta["scene"]), int(meta["seed"]))
    gravity = GravityModel.from_site(scene.site_frame)
    truth0 = TruthState.upright(float(d["init_t_s"]), d["init_position_m"], d["init_velocity_m_per_s"],
                                scene.lander.wet_mass_kg, thrust_N=0.0)
    truth0 = dataclasses.replace(truth0, attitude_wxyz=np.asarray(d["init_attitude_wxyz"]))
    T = {"camera": d["T_body_camera"], "thermal": d["T_body_thermal"], "lidar": d["T_body_lidar"]}
    nav = NavigationBlock.create(scene, truth0, gravity, T, meta["models"],
                                 subsystem_rng(scene.seed, "navigation.init"))
    nav.attach_prior_map(SimpleNamespace(image=d["prior_image"], dem_m=d["prior_dem_m"],
                                         spacing_m=meta["prior_spacing_m"], origin_m=d["prior_origin_m"],
                                         dem_sigma_m=meta["prior_dem_sigma_m"]))
    # the loop's order at equal times: IMU, then camera, then Lidar
    events = ([(t, 0, i) for i, t in enumerate(d["imu_t_s"])] + [(t, 1, i) for i, t in enumerate(d["camera_t_s"])]
              + [(t, 2, i) for i, t in enumerate(d["lidar_t_s"])])
    events.sort()
    for t, kind, i in events:
        if t > t_end_s:
            break
        if kind == 0:
            nav.imu(t, d["imu_specific_force_m_per_s2"][i], d["imu_angular_rate_rad_per_s"][i])
        elif kind == 1:
            nav.frame("camera", t, SimpleNamespace(image=d["camera_images"][i]))
        else:
            nav.frame("lidar", t, SimpleNamespace(points_m=d["lidar_points_m"][i, :d["lidar_counts"][i]]))
    est = nav.estimate()
    k = int(np.argmin(np.abs(d["truth_t_s"] - est.t_s)))
    assert abs(d["truth_t_s"][k] - est.t_s) < 1e-6
    return nav, est, d["truth_position_m"][k], d["truth_velocity_m_per_s"][k], d["truth_attitude_wxyz"][k]


@pytest.fixture(scope="module")
def replay_25s():
    return _replay(25.0)


def test_camera_features_get_lidar_depth_and_update(replay_25s):
    nav, *_ = replay_25s
    reports = [r for r in nav.navigator.reports if r.kind == "pinhole"]
    accepted = sum(r.n_accepted for r in reports)
    # 182 with the fix, 0 before it
    assert accepted > 100, f"only {accepted} camera landmark observations accepted"


def test_replay_velocity_and_position_error(replay_25s):
    nav, est, p, v, q = replay_25s
    dv = np.linalg.norm(est.velocity_m_per_s - v)
    dp = np.linalg.norm(est.position_m - p)
    # before the fix: |dv| = 1.45 m/s and |dp| = 25 m at this time
    assert dv < 0.3, f"velocity error {dv:.3f} m/s"
    assert dp < 8.0, f"position error {dp:.2f} m"
    # and consistent: 9-dof pose NEES below the 99.9 % chi-square bound (27.9)
    nees = nav.nees(p, v, q)
    assert nees < 27.9, f"pose NEES {nees:.1f}"
