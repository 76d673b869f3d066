"""Camera and thermal frame times on the default scene (not a test).

    .venv/bin/python bench/bench_render.py [--scene scenes/baghdad_sulcus.toml] [--repeat 5] [--no-lod-baseline]

Camera overridden to 1024 x 1024 with shadows; poses above the approach path
at several altitudes, the scene's camera mount (20 deg forward tilt) on a
level lander. Prints the median render time, triangles drawn (camera pass +
shadow pass), and ratios against baselines measured in the same run: the same
frame without shadows, and the same frame without level of detail (every tile
at full resolution; frustum culling kept).
"""
from __future__ import annotations

import argparse
import os
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scenes.frames import T_body_sensor, matrix_to_quat  # noqa: E402
from scenes.schema import load_scene  # noqa: E402
from sensor_server.render.camera import CameraBackend, CameraRenderer, validate_pose  # noqa: E402
from sensor_server.render.thermal import ThermalBackend  # noqa: E402
from sensor_server.terrain import build_terrain  # noqa: E402


CPU_S = {}


def median_time(fn, repeat, key=None):
    """Median wall time; the median CPU time (all threads, llvmpipe's included) goes to CPU_S[key]."""
    fn()  # warm-up (shader compile, buffer allocation)
    ts, cs, out = [], [], None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    CPU_S[key] = statistics.median(cs)
    return statistics.median(ts), out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="scenes/baghdad_sulcus.toml")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--supersample", type=int, default=1)
    ap.add_argument("--altitudes", default="1000,300,100")
    ap.add_argument("--no-lod-baseline", action="store_true", help="skip the slow full-resolution baseline")
    a = ap.parse_args(argv)
    sc = load_scene(a.scene)
    cam = dataclasses.replace(sc.sensors.camera, width_px=a.size, height_px=a.size, shadows=True,
                              supersample=a.supersample)
    sc = dataclasses.replace(sc, sensors=dataclasses.replace(sc.sensors, camera=cam))
    t0 = time.perf_counter()
    terrain = build_terrain(sc)
    print(f"terrain built in {time.perf_counter() - t0:.1f} s ({len(terrain.levels)} levels)")
    backend = CameraBackend(sc, terrain)
    t0 = time.perf_counter()
    r = backend.renderer
    print(f"camera renderer (EGL: {r.gl.renderer_name}) + terrain upload: {time.perf_counter() - t0:.2f} s")
    gl = r.gl
    no_shadow = CameraRenderer(terrain, backend.intrinsics, backend.shading, supersample=cam.supersample,
                               shadows=False, gl=gl)
    no_lod = None if a.no_lod_baseline else CameraRenderer(
        terrain, backend.intrinsics, backend.shading, supersample=cam.supersample, shadows=True,
        shadow_map_px=cam.shadow_map_px, lod_pixels=0.0, gl=gl)
    m = cam.mount
    T_bs = T_body_sensor(m.position_m, m.boresight_tilt_deg, m.roll_deg)
    tx, ty = sc.target.position_m
    tz = float(terrain.height_m(np.array([tx]), np.array([ty]))[0])
    print(f"camera {a.size}x{a.size}, supersample {cam.supersample}, shadow map {cam.shadow_map_px}^2, "
          f"sun elevation {sc.illumination.sun_elevation_deg} deg, repeat {a.repeat}")
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at start "
          "(frame_cpu_s: CPU seconds of all threads per frame, a load-independent cost)")
    print(f"{'alt_m':>6} {'frame_s':>8} {'capture_s':>9} {'tris_cam':>9} {'tris_shadow':>11} "
          f"{'noshadow_s':>10} {'shadow_ratio':>12} {'nolod_s':>8} {'nolod_tris':>10} {'lod_speedup':>11} "
          f"{'frame_cpu_s':>11}")
    for alt in [float(x) for x in a.altitudes.split(",")]:
        T_sb = np.eye(4)
        # Up-range of the target along the approach, looking forward-down through the 20 deg mount.
        T_sb[:3, 3] = [tx - 0.3 * alt, ty - 0.5 * alt, tz + alt]
        T = T_sb @ T_bs
        q = matrix_to_quat(T[:3, :3])
        T_chk, clearance = validate_pose(terrain, T[:3, 3], q)
        t_frame, (img, st) = median_time(lambda: r.render_radiance(T_chk, clearance), a.repeat, "frame")
        t_cap, _ = median_time(lambda: backend.capture(0.0, T[:3, 3], q, 1), a.repeat)
        t_ns, _ = median_time(lambda: no_shadow.render_radiance(T_chk, clearance), a.repeat)
        if no_lod is not None:
            t_nl, (_, st_nl) = median_time(lambda: no_lod.render_radiance(T_chk, clearance), max(1, a.repeat // 2))
            nl = f"{t_nl:8.3f} {st_nl.triangles + st_nl.shadow_triangles:10d} {t_nl / t_frame:11.1f}"
        else:
            nl = f"{'-':>8} {'-':>10} {'-':>11}"
        print(f"{alt:6.0f} {t_frame:8.3f} {t_cap:9.3f} {st.triangles:9d} {st.shadow_triangles:11d} "
              f"{t_ns:10.3f} {t_frame / t_ns:12.2f} {nl} {CPU_S['frame']:11.3f}")
    th = ThermalBackend(sc, terrain)
    t0 = time.perf_counter()
    _ = th.renderer
    print(f"thermal renderer + upload: {time.perf_counter() - t0:.2f} s; "
          f"{th.intrinsics.width_px}x{th.intrinsics.height_px}, supersample {th.supersample}")
    m = sc.sensors.thermal.mount
    T_bt = T_body_sensor(m.position_m, m.boresight_tilt_deg, m.roll_deg)
    for alt in [float(x) for x in a.altitudes.split(",")]:
        T_sb = np.eye(4)
        T_sb[:3, 3] = [tx - 0.3 * alt, ty - 0.5 * alt, tz + alt]
        T = T_sb @ T_bt
        q = matrix_to_quat(T[:3, :3])
        t_th, f = median_time(lambda: th.capture(0.0, T[:3, 3], q, 1), a.repeat)
        print(f"thermal capture at {alt:.0f} m: {t_th:.3f} s (radiance {f['data'].min():.3g}..{f['data'].max():.3g} "
              f"W m-2 sr-1)")


if __name__ == "__main__":
    main()
