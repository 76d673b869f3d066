"""Camera and thermal frame times on the default scene, against a trivial-shader baseline (not a test).

    python bench/bench_render.py [--scene scenes/baghdad_sulcus.toml] [--repeat 7] [--altitudes 1000,300,100]
                                 [--no-socket] [--lp-threads 1,2,4]

The scene's camera (512 x 512, 2 x 2 supersampled, cast shadows) above the approach path at
several altitudes, its mount (20 deg forward tilt) on a level lander. Per altitude, interleaved
repeat times (so that load from other processes falls on all alike):

* frame_s: the renderer's noise-free radiance frame (cull, draw, read back, downsample);
* base_s: the baseline, the same renderer and mesh with a trivial fragment shader (one
  interpolated value) and the plain vertex fetch (shaders/trivial.frag, terrain.vert);
  ratio: the median over repeats of frame_s / base_s, each pair run back to back (target <= 1.3);
* capture_s: the backend's capture (frame, exposure, noise, quantisation);
* socket_s: a capture request through the daemon's camera socket on loopback, reply decoded
  (target <= 0.1 s);
* frame_cpu_s, base_cpu_s: CPU seconds of all the process's threads (llvmpipe's included) per
  frame, a cost that other processes' load does not inflate.

Medians over --repeat, after one warm-up each. Then the thermal capture (backend and socket).
--lp-threads re-runs the frame and baseline columns in child processes with LP_NUM_THREADS set
(llvmpipe's rasteriser threads; read when the GL context is made). The start-up (terrain, the
camera's shading bake and upload) is printed too. Device-agnostic: on a GPU the same EGL call
gives the NVIDIA driver.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from scenes.frames import T_body_sensor, matrix_to_quat  # noqa: E402
from scenes.schema import load_scene  # noqa: E402
from sensor_server.render.camera import CameraBackend, CameraRenderer, validate_pose  # noqa: E402
from sensor_server.render.thermal import ThermalBackend  # noqa: E402
from sensor_server.terrain import build_terrain  # noqa: E402


def approach_pose(terrain, sc, mount, alt):
    """Sensor pose up-range of the target along the approach, at alt above it, lander level."""
    tx, ty = sc.target.position_m
    tz = float(terrain.height_m(np.array([tx]), np.array([ty]))[0])
    T_sb = np.eye(4)
    T_sb[:3, 3] = [tx - 0.3 * alt, ty - 0.5 * alt, tz + alt]
    T = T_sb @ T_body_sensor(mount.position_m, mount.boresight_tilt_deg, mount.roll_deg)
    return T[:3, 3].copy(), matrix_to_quat(T[:3, :3])


def interleaved_medians(fns: dict, repeat: int) -> dict:
    """Median wall time of each function, run in turn repeat times after one warm-up each."""
    for fn in fns.values():
        fn()
    ts = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            ts[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    out = {k: statistics.median(v) for k, v in ts.items()}
    out.update({k.replace("_s", "_cpu_s"): statistics.median(v) for k, v in cpu.items()})
    if "frame_s" in ts and "base_s" in ts:      # paired: a load spike hits one repeat's pair alike
        out["ratio"] = statistics.median(f / b for f, b in zip(ts["frame_s"], ts["base_s"]))
    return out


def start_socket(sc, terrain, lod_pixels=0.0):
    """A daemon on loopback serving camera and thermal backends of their own, and a client to each."""
    from gnc_client.client import SensorClient
    from sensor_server.daemon import start_in_thread

    kw = {"lod_pixels": lod_pixels} if lod_pixels else {}
    daemon = start_in_thread({"camera": CameraBackend(sc, terrain, **kw), "thermal": ThermalBackend(sc, terrain)})
    clients = {s: SensorClient.connect(*daemon.addresses[s], "bench-render", timeout_s=120.0)
               for s in ("camera", "thermal")}
    return daemon, clients


def frame_columns(a, sc, terrain):
    """{altitude: {frame_s, base_s, ...}} for the frame and the baseline (the child-process mode)."""
    backend = CameraBackend(sc, terrain, **({"lod_pixels": a.lod_pixels} if a.lod_pixels else {}))
    prepared = backend._prepared          # the baked levels, shared with the baseline
    r = backend.renderer
    base = CameraRenderer(terrain, backend.intrinsics, backend.shading, supersample=sc.sensors.camera.supersample,
                          shadows=sc.sensors.camera.shadows, lod_pixels=r.lod_pixels, gl=r.gl,
                          fragment="trivial.frag", prepared=prepared)
    out = {}
    for alt in a.alts:
        p, q = approach_pose(terrain, sc, sc.sensors.camera.mount, alt)
        T, clearance = validate_pose(terrain, p, q)
        med = interleaved_medians({"frame_s": lambda: r.render_radiance(T, clearance),
                                   "base_s": lambda: base.render_radiance(T, clearance)}, a.repeat)
        med["triangles"] = r.render_radiance(T, clearance)[1].triangles
        out[alt] = med
    return out, backend, base


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "baghdad_sulcus.toml"))
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--size", type=int, default=0, help="camera width = height in px (default: the scene's)")
    ap.add_argument("--supersample", type=int, default=0, help="default: the scene's")
    ap.add_argument("--altitudes", default="1000,300,100")
    ap.add_argument("--lod-pixels", type=float, default=0.0, help="camera triangle legs in output px "
                    "(default: the camera's)")
    ap.add_argument("--thermal-supersample", type=int, default=0, help="default: the thermal camera's")
    ap.add_argument("--no-socket", action="store_true", help="skip the captures through the daemon's sockets")
    ap.add_argument("--lp-threads", default="", help="comma list of LP_NUM_THREADS values to compare")
    ap.add_argument("--json-frames", action="store_true", help=argparse.SUPPRESS)   # child-process mode
    a = ap.parse_args(argv)
    if a.repeat < 1:
        ap.error(f"--repeat must be >= 1, got {a.repeat}")
    try:
        a.alts = [float(x) for x in a.altitudes.split(",")]
    except ValueError:
        ap.error(f"--altitudes must be a comma list of metres, got {a.altitudes!r}")
    sc = load_scene(a.scene)
    cam = sc.sensors.camera
    cam = dataclasses.replace(cam, width_px=a.size or cam.width_px, height_px=a.size or cam.height_px,
                              supersample=a.supersample or cam.supersample)
    sc = dataclasses.replace(sc, sensors=dataclasses.replace(sc.sensors, camera=cam))
    t0 = time.perf_counter()
    terrain = build_terrain(sc)
    t_terrain = time.perf_counter() - t0
    if a.json_frames:
        out, _, _ = frame_columns(a, sc, terrain)
        print(json.dumps({str(k): v for k, v in out.items()}))
        return 0
    print(f"terrain built in {t_terrain:.1f} s ({len(terrain.levels)} levels)")
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at start; "
          f"LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', '(default)')}")
    t0 = time.perf_counter()
    cols, backend, base = frame_columns(a, sc, terrain)
    r = backend.renderer
    print(f"camera (EGL: {r.gl.renderer_name}): shading bake {backend.bake_s:.2f} s, upload {r.bake_s:.2f} s; "
          f"{cam.width_px}x{cam.height_px}, supersample {cam.supersample}, lod {r.lod_pixels} px, shadows {cam.shadows}, "
          f"sun elevation {sc.illumination.sun_elevation_deg} deg, repeat {a.repeat}")
    daemon, clients = (None, None) if a.no_socket else start_socket(sc, terrain, a.lod_pixels)
    th = ThermalBackend(sc, terrain, **({"supersample": a.thermal_supersample} if a.thermal_supersample else {}))
    try:
        print(f"{'alt_m':>6} {'frame_s':>8} {'base_s':>8} {'ratio':>6} {'capture_s':>9} {'socket_s':>8} "
              f"{'triangles':>9} {'frame_cpu_s':>11} {'base_cpu_s':>10}")
        rid = [0]

        def sock(sensor, p, q):
            rid[0] += 1
            return clients[sensor].capture(rid[0], 0.0, p, q)

        ratios, socks = [], []
        for alt in a.alts:
            p, q = approach_pose(terrain, sc, cam.mount, alt)
            fns = {"capture_s": lambda: backend.capture(0.0, p, q, 1)}
            if clients:
                fns["socket_s"] = lambda: sock("camera", p, q)
            med = interleaved_medians(fns, a.repeat)
            c = cols[alt]
            ratios.append(c["ratio"])
            socks.append(med.get("socket_s", float("nan")))
            print(f"{alt:6.0f} {c['frame_s']:8.3f} {c['base_s']:8.3f} {ratios[-1]:6.2f} {med['capture_s']:9.3f} "
                  f"{socks[-1]:8.3f} {c['triangles']:9d} {c['frame_cpu_s']:11.3f} {c['base_cpu_s']:10.3f}")
        print(f"camera: ratio to the trivial-shader baseline, worst altitude {max(ratios):.2f} (target <= 1.3); "
              f"socket capture, worst altitude median {max(socks):.3f} s (target <= 0.1 s)")
        m = sc.sensors.thermal.mount
        print(f"thermal {th.intrinsics.width_px}x{th.intrinsics.height_px}, supersample {th.supersample}")
        for alt in a.alts:
            p, q = approach_pose(terrain, sc, m, alt)
            fns = {"capture_s": lambda: th.capture(0.0, p, q, 1)}
            if clients:
                fns["socket_s"] = lambda: sock("thermal", p, q)
            med = interleaved_medians(fns, a.repeat)
            print(f"thermal capture at {alt:4.0f} m: {med['capture_s']:.3f} s, through the socket "
                  f"{med.get('socket_s', float('nan')):.3f} s")
    finally:
        if clients:
            for c in clients.values():
                c.close()
        if daemon is not None:
            daemon.stop()
        th.close()
        base.release()
        backend.close()
    for n in [x for x in a.lp_threads.split(",") if x.strip()]:
        env = dict(os.environ, LP_NUM_THREADS=str(int(n)))
        cmd = [sys.executable, __file__, "--json-frames", "--scene", a.scene, "--repeat", str(a.repeat),
               "--altitudes", a.altitudes, "--size", str(cam.width_px), "--supersample", str(cam.supersample),
               "--lod-pixels", str(a.lod_pixels)]
        res = json.loads(subprocess.run(cmd, env=env, capture_output=True, text=True, check=True,
                                        timeout=1800).stdout.strip().splitlines()[-1])
        row = "  ".join(f"{float(k):.0f} m {v['frame_s']:.3f} s (base {v['base_s']:.3f} s, ratio {v['ratio']:.2f})"
                        for k, v in res.items())
        print(f"LP_NUM_THREADS={n}: {row}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
