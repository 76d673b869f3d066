"""ORB feature tracking on the rendered default scene, 1000 m down to 100 m (not a test).

    .venv/bin/python bench/bench_orb_tracking.py [--scene scenes/baghdad_sulcus.toml] [--step-m 100]

The scene's camera (512 x 512, 40 deg, 2x2 supersampling, 20 deg forward
mount) on a level lander descending along the approach at 20 m/s; at every
--step-m of altitude a pair of frames 0.5 s apart is rendered with noise,
ORB (fastThreshold=5) keypoints are matched with cross-checked Hamming
distance, and a match counts as correct when the terrain point seen by frame A
(ray through the height field) projects into frame B within 2 px. The figure
that counts is the worst count over the descent (the requirement is >= 50).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scenes.frames import T_body_sensor, matrix_to_quat  # noqa: E402
from scenes.schema import load_scene  # noqa: E402
from sensor_server.render.camera import CameraBackend  # noqa: E402
from sensor_server.render.trackcheck import correct_matches, orb_matches  # noqa: E402
from sensor_server.terrain import build_terrain  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="scenes/baghdad_sulcus.toml")
    ap.add_argument("--top-m", type=float, default=1000.0)
    ap.add_argument("--bottom-m", type=float, default=100.0)
    ap.add_argument("--step-m", type=float, default=100.0)
    ap.add_argument("--speed-m-per-s", type=float, default=20.0)
    ap.add_argument("--dt-s", type=float, default=0.5)
    a = ap.parse_args(argv)
    sc = load_scene(a.scene)
    t0 = time.perf_counter()
    terrain = build_terrain(sc)
    print(f"terrain built in {time.perf_counter() - t0:.1f} s")
    cam = CameraBackend(sc, terrain)
    c = sc.sensors.camera
    T_bs = T_body_sensor(c.mount.position_m, c.mount.boresight_tilt_deg, c.mount.roll_deg)
    tx, ty = sc.target.position_m
    tz = float(terrain.height_m(np.array([tx]), np.array([ty]))[0])
    # Approach line: up-range by (0.3, 0.5) x altitude, flown at speed along it.
    direction = np.array([0.3, 0.5, 1.0])
    velocity = -direction / np.linalg.norm(direction) * a.speed_m_per_s
    print(f"camera {c.width_px}x{c.height_px}, fov {c.fov_deg} deg, supersample {c.supersample}, "
          f"tilt {c.mount.boresight_tilt_deg} deg, sun elevation {sc.illumination.sun_elevation_deg} deg")
    print(f"{'alt_m':>6} {'matches':>8} {'correct':>8} {'frac':>6} {'render_s':>9}")
    worst = None
    alt = a.top_m
    rid = 0
    while alt >= a.bottom_m - 1e-6:
        frames = []
        for k in range(2):
            T = np.eye(4)
            T[:3, 3] = np.array([tx, ty, tz]) + direction * alt + velocity * a.dt_s * k
            T_ss = T @ T_bs
            t1 = time.perf_counter()
            f = cam.capture(a.dt_s * k, T_ss[:3, 3], matrix_to_quat(T_ss[:3, :3]), rid)
            frames.append((f["data"], T_ss, time.perf_counter() - t1))
            rid += 1
        pa, pb = orb_matches(frames[0][0], frames[1][0], fast_threshold=5)
        good = int(correct_matches(pa, pb, frames[0][1], frames[1][1], cam.intrinsics, terrain).sum())
        worst = good if worst is None else min(worst, good)
        print(f"{alt:6.0f} {len(pa):8d} {good:8d} {good / max(len(pa), 1):6.2f} {frames[1][2]:9.3f}", flush=True)
        alt -= a.step_m
    print(f"worst correct ORB matches {a.top_m:.0f}-{a.bottom_m:.0f} m: {worst} (>= 50 wanted)")


if __name__ == "__main__":
    main()
