"""Rendered test_small terrain carries trackable texture: ORB matches checked with the true geometry."""
import dataclasses

import numpy as np
import pytest

from scenes.frames import T_body_sensor, matrix_to_quat
from scenes.schema import SCENES_DIR, load_scene
from sensor_server.render.camera import CameraBackend
from sensor_server.render.trackcheck import correct_matches, orb_matches
from sensor_server.terrain import build_terrain


@pytest.fixture(scope="module")
def setup():
    sc = load_scene(SCENES_DIR / "test_small.toml")
    cam = dataclasses.replace(sc.sensors.camera, width_px=256, height_px=256, supersample=2)
    sc = dataclasses.replace(sc, sensors=dataclasses.replace(sc.sensors, camera=cam))
    terrain = build_terrain(sc)
    backend = CameraBackend(sc, terrain)
    yield sc, terrain, backend
    backend.close()


def test_consecutive_descent_frames_give_50_correct_orb_matches(setup):
    sc, terrain, cam = setup
    mount = sc.sensors.camera.mount
    T_bs = T_body_sensor(mount.position_m, mount.boresight_tilt_deg, mount.roll_deg)
    target = np.array([*sc.target.position_m, 0.0])
    target[2] = terrain.height_m(target[:1], target[1:2])[0]
    v = np.array([1.0, 0.5, -10.0])                 # m/s, frames 0.5 s apart
    worst = None
    for altitude in (300.0, 180.0, 100.0, 60.0):
        frames = []
        for k in range(2):
            T = np.eye(4)
            T[:3, 3] = target + [-20.0, -10.0, altitude] + v * 0.5 * k
            T_ss = T @ T_bs
            f = cam.capture(0.5 * k, T_ss[:3, 3], matrix_to_quat(T_ss[:3, :3]), request_id=int(altitude) * 10 + k)
            frames.append((f["data"], T_ss))
        pa, pb = orb_matches(frames[0][0], frames[1][0], fast_threshold=5)
        good = int(correct_matches(pa, pb, frames[0][1], frames[1][1], cam.intrinsics, terrain, tol_px=2.0).sum())
        worst = good if worst is None else min(worst, good)
        assert good >= 50, (altitude, good, len(pa))
    print("worst correct ORB matches 300-60 m:", worst)
