"""Sensor benchmarks: each sensor through the socket vs the raw in-process call, and an endurance run.

    .venv/bin/python bench/bench_sensors.py [--scene scenes/baghdad_sulcus.toml] [--frames 7]
    .venv/bin/python bench/bench_sensors.py --endurance [--endurance-frames 10000] [--clients 8]

Main run (the scene's camera set to 1024 x 1024 and its flash Lidar to 256 x 256,
the sizes the socket-overhead target is set for; thermal as in the scene):
  * the real daemon starts as a subprocess (`python -m sensor_server.daemon`),
    the bench reads its `ready ...` line: server start-up time (terrain, BVH);
  * the same backends are built in this process (sensor_server.app.build_backends)
    for the baseline: the raw capture() call, no socket, no serialisation;
  * per sensor, the same poses and request ids both ways, interleaved frame by
    frame (--frames for the camera, 3x that for thermal and Lidar):
    medians of latency, frames per second (1 / median), and the ratio
    socket / raw (target <= 1.15 for the camera and the Lidar);
  * Lidar rays per second (beams x sub-rays / raw median) and the BVH figures;
  * the server's resident memory (VmRSS, VmHWM from /proc) after the frames.
--endurance: a second daemon on --endurance-scene (default scenes/test_small.toml,
so that 10,000 frames take minutes on two cores; pass the default scene for the
full-size terrain) with small frames (camera 128 x 128, thermal 64 x 48, Lidar
64 x 64), --clients threads, each with its own connection to every sensor,
send --endurance-frames mixed captures in total; every 8th request repeats
an earlier one (same id, t_s and pose) and must give
bit-identical bytes; every reply's id, sensor and array sizes are checked. The
server's RSS is sampled through the run and must stay within 5 % of its value
at the end of the warm-up (the first 10 % of the frames).
--throughput: the throughput of --tp-clients (default 1, 4 and 16) clients on one daemon
with --workers 1 and on one with --workers 2 (or the daemons --tp-configs names, e.g.
"1 2 2:lp=2 1:lp=1": workers and LP_NUM_THREADS), all running (on --tp-scene, default
scenes/test_small.toml, camera --tp-camera-px square; each client is its own process with
its own connection, capturing poses 300 m above the ground for --tp-seconds after a common
start); the two are measured in turn, --tp-rounds times per client count, so that the shared
machine's load hits both alike: frames per second for each (workers, clients), the ratios to
1 client on 1 worker and of 2 workers to 1 (target: 4 clients on 2 workers >= 1.6 x 1 worker).
--stall: on a --tp-scene daemon started with --max-frame-mib raised above --stall-mib, a
thermal client's capture latency (median, p99 and max of each phase) alone and while another
client sends --stall-mib MiB frames (a capture with a large unknown bin field, decoded and
validated and answered) back to back on the camera socket.
Medians are printed; this is a benchmark, not a test (exit status 1 only when
an endurance check fails).
"""
from __future__ import annotations

import argparse
import hashlib
import math
import os
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gnc_client.client import SensorClient, TruthClient, parse_ready_line  # noqa: E402
from scenes.frames import axis_angle_to_quat, quat_multiply  # noqa: E402
from scenes.schema import parse_scene  # noqa: E402

DEFAULT_SCENE = ROOT / "scenes" / "baghdad_sulcus.toml"
SENSORS = ("camera", "thermal", "lidar")


# ---------------------------------------------------------------- helpers
def patch_toml(text: str, section: str, key: str, value) -> str:
    """Set key = value inside [section] of a TOML text (adds the key or the section when absent)."""
    lit = repr(value) if not isinstance(value, str) else f'"{value}"'
    lines = text.splitlines()
    header = f"[{section}]"
    try:
        start = next(i for i, ln in enumerate(lines) if ln.strip() == header)
    except StopIteration:
        return text.rstrip("\n") + f"\n\n{header}\n{key} = {lit}\n"
    end = next((i for i in range(start + 1, len(lines)) if lines[i].lstrip().startswith("[")), len(lines))
    pat = re.compile(rf"^\s*{re.escape(key)}\s*=")
    for i in range(start + 1, end):
        if pat.match(lines[i]):
            lines[i] = f"{key} = {lit}"
            return "\n".join(lines) + "\n"
    lines.insert(start + 1, f"{key} = {lit}")
    return "\n".join(lines) + "\n"


def sized_scene_text(path: Path, camera_px: int, thermal_px: tuple[int, int] | None, lidar_px: int) -> str:
    text = path.read_text(encoding="utf-8")
    for k, v in (("width_px", camera_px), ("height_px", camera_px)):
        text = patch_toml(text, "sensors.camera", k, v)
    if thermal_px is not None:
        text = patch_toml(text, "sensors.thermal", "width_px", thermal_px[0])
        text = patch_toml(text, "sensors.thermal", "height_px", thermal_px[1])
    for k, v in (("width_px", lidar_px), ("height_px", lidar_px), ("mode", "flash")):
        text = patch_toml(text, "sensors.lidar", k, v)
    return text


class Server:
    """The real daemon as a subprocess on ephemeral loopback ports."""

    def __init__(self, scene_path: Path, timeout_s: float = 1800.0, extra_args: tuple[str, ...] = (),
                 env: dict[str, str] | None = None):
        t0 = time.perf_counter()
        self.proc = subprocess.Popen([sys.executable, "-m", "sensor_server.daemon", str(scene_path), "--base-port", "0",
                                      *extra_args],
                                     cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                                     env=None if env is None else {**os.environ, **env})
        self._ready = threading.Event()
        self.line = ""
        threading.Thread(target=self._read, daemon=True).start()
        if not self._ready.wait(timeout_s) or not self.line.startswith("ready"):
            self.stop()
            raise RuntimeError(f"server did not print its ready line within {timeout_s} s (got {self.line!r})")
        self.start_s = time.perf_counter() - t0
        self.addresses = parse_ready_line(self.line)

    def _read(self) -> None:
        for ln in self.proc.stdout:
            if ln.startswith("ready"):
                self.line = ln.strip()
                self._ready.set()
        self._ready.set()

    def rss_mib(self) -> tuple[float, float]:
        """(VmRSS, VmHWM) of the server process, MiB."""
        status = Path(f"/proc/{self.proc.pid}/status").read_text()
        get = lambda k: int(re.search(rf"^{k}:\s+(\d+) kB", status, re.M).group(1)) / 1024.0  # noqa: E731
        return get("VmRSS"), get("VmHWM")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


def nadir_attitude(tilt_rad: float, yaw_rad: float) -> np.ndarray:
    """Optical z down, tilted by tilt_rad about scene y, then yawed: sensor -> scene."""
    q = quat_multiply(axis_angle_to_quat([0.0, 1.0, 0.0], tilt_rad), axis_angle_to_quat([1.0, 0.0, 0.0], math.pi))
    return quat_multiply(axis_angle_to_quat([0.0, 0.0, 1.0], yaw_rad), q)


def poses(scene, truth, n: int, seed: int, alt_m=(150.0, 600.0), spread_m: float = 150.0):
    """n sensor poses above the target, heights from the truth backend."""
    rng = np.random.default_rng(seed)
    tx, ty = scene.target.position_m
    xy = np.array([tx, ty]) + rng.uniform(-spread_m, spread_m, (n, 2))
    z = truth(xy) + rng.uniform(*alt_m, n)
    return [(np.array([xy[i, 0], xy[i, 1], z[i]]), nadir_attitude(rng.uniform(-0.3, 0.3), rng.uniform(-3.1, 3.1)))
            for i in range(n)]


def med(xs) -> float:
    return statistics.median(xs)


# ---------------------------------------------------------------- main run
def main_run(args) -> None:
    from sensor_server.app import build_backends

    text = sized_scene_text(Path(args.scene), 1024, None, 256)
    tmp = Path(tempfile.mkdtemp(prefix="ts_bench_"))
    scene_path = tmp / "bench_scene.toml"
    scene_path.write_text(text, encoding="utf-8")
    scene = parse_scene(text, str(scene_path))
    print(f"scene {args.scene} with camera 1024x1024, Lidar flash 256x256, thermal "
          f"{scene.sensors.thermal.width_px}x{scene.sensors.thermal.height_px}; {args.frames} frames per sensor")
    holder: dict = {}
    server_thread = threading.Thread(target=lambda: holder.setdefault("server", Server(scene_path)))
    server_thread.start()  # the daemon builds its terrain while this process builds the baseline's
    t0 = time.perf_counter()
    backends = build_backends(scene)
    build_s = time.perf_counter() - t0
    server_thread.join()
    server: Server = holder["server"]
    try:
        lidar = backends["lidar"]
        print(f"in-process build_backends: {build_s:.1f} s; Lidar BVH: {lidar.caster.triangles / 1e6:.2f} M triangles, "
              f"strides {lidar.caster.strides}, built in {lidar.caster.build_s:.1f} s")
        print(f"server start (process start to ready line, built alongside the baseline): {server.start_s:.1f} s")
        rss0, _ = server.rss_mib()
        print(f"server RSS at ready: {rss0:.0f} MiB")

        truth_raw = lambda xy: backends["truth"].heights(xy)  # noqa: E731
        # The cheap sensors get 3x the frames: their medians are then steadier on a shared machine.
        ps_all = poses(scene, truth_raw, 3 * args.frames + 1, seed=1)
        results = {}
        for sensor in SENSORS:
            ps = ps_all[:args.frames + 1] if sensor == "camera" else ps_all
            be = backends[sensor]
            host, port = server.addresses[sensor]
            with SensorClient.connect(host, port, "bench_sensors", timeout_s=600.0) as c:
                # Warm-up both ways (GL contexts, shader compile, first allocation).
                be.capture(0.0, ps[0][0], ps[0][1], 10**6)
                c.capture(10**6, 0.0, ps[0][0], ps[0][1])
                raw_t, sock_t = [], []
                for i, (p, q) in enumerate(ps[1:], start=1):
                    t = time.perf_counter()
                    out = be.capture(0.1 * i, p, q, i)
                    raw_t.append(time.perf_counter() - t)
                    t = time.perf_counter()
                    fr = c.capture(i, 0.1 * i, p, q)
                    sock_t.append(time.perf_counter() - t)
                    if sensor == "lidar":
                        same = fr.fields["ranges_m"] == np.asarray(out["ranges_m"], np.float32).tobytes()
                    else:
                        same = fr.fields["data"] == np.ascontiguousarray(out["data"]).tobytes()
                    if not same:
                        print(f"  WARNING {sensor} frame {i}: socket bytes differ from the raw call")
            results[sensor] = (med(raw_t), med(sock_t), min(raw_t), min(sock_t), len(raw_t))
        print(f"\nload average (1 min) during the frames: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
        print(f"{'sensor':8s} {'frames':>6s} {'raw ms':>9s} {'socket ms':>10s} {'raw fps':>8s} {'sock fps':>9s} "
              f"{'ratio':>6s}  (medians; ratio of the fastest frames in brackets)")
        for sensor, (r, s, rmin, smin, n) in results.items():
            print(f"{sensor:8s} {n:6d} {1e3 * r:9.2f} {1e3 * s:10.2f} {1 / r:8.2f} {1 / s:9.2f} {s / r:6.3f}  "
                  f"({smin / rmin:.3f})")
        m = lidar.lidar
        rays = m.beams * m.subrays
        print(f"\nLidar: {m.width}x{m.height} beams x {m.subrays} sub-rays = {rays} rays per frame; "
              f"{rays / results['lidar'][0] / 1e6:.2f} M rays/s (raw capture, incl. noise and points)")
        p1, q1 = ps[1]
        high = np.array([p1[0], p1[1], float(truth_raw(p1[None, :2])[0]) + 1500.0])
        dirs = lidar.subray_directions_scene(q1)
        for label, p0 in (("at the first pose", p1), ("1500 m above the ground", high)):
            ts = []
            for _ in range(5):
                t = time.perf_counter()
                lidar.caster.cast(p0[None, :], dirs)
                ts.append(time.perf_counter() - t)
            print(f"Lidar cast_rays alone, the frame's {len(dirs)} rays {label}: {len(dirs) / med(ts) / 1e6:.2f} M rays/s")
        with TruthClient.connect(*server.addresses["truth"], "bench_sensors") as tc:
            xy = np.random.default_rng(2).uniform(-500, 500, (100_000, 2))
            ts_raw, ts_sock = [], []
            for _ in range(5):
                t = time.perf_counter()
                backends["truth"].heights(xy)
                ts_raw.append(time.perf_counter() - t)
                t = time.perf_counter()
                tc.heights(xy)
                ts_sock.append(time.perf_counter() - t)
            print(f"truth heights, 100k points: raw {1e3 * med(ts_raw):.1f} ms, socket {1e3 * med(ts_sock):.1f} ms, "
                  f"ratio {med(ts_sock) / med(ts_raw):.2f}")
        rss, hwm = server.rss_mib()
        print(f"\nserver memory after the frames: VmRSS {rss:.0f} MiB, VmHWM {hwm:.0f} MiB")
    finally:
        rc = server.stop()
        print(f"server stopped with SIGTERM: exit status {rc}")


# ---------------------------------------------------------------- endurance
def _digest(fr) -> str:
    h = hashlib.sha256()
    for k in ("data", "points_m", "ranges_m"):
        if k in fr.fields:
            h.update(fr.fields[k])
    return h.hexdigest()


def endurance(args) -> bool:
    text = sized_scene_text(Path(args.endurance_scene), 128, (64, 48), 64)
    tmp = Path(tempfile.mkdtemp(prefix="ts_endurance_"))
    scene_path = tmp / "endurance_scene.toml"
    scene_path.write_text(text, encoding="utf-8")
    scene = parse_scene(text, str(scene_path))
    server = Server(scene_path)
    print(f"\nendurance on {args.endurance_scene}: {args.endurance_frames} frames from {args.clients} clients; server ready in {server.start_s:.1f} s")
    errors: list[str] = []
    done = [0]
    lock = threading.Lock()
    lat = {s: [] for s in SENSORS}
    try:
        with TruthClient.connect(*server.addresses["truth"], "endurance") as tc:
            pose_pool = poses(scene, lambda xy: tc.heights(xy).astype(np.float64), 256, seed=3)
        per_client = args.endurance_frames // args.clients

        def client(k: int) -> None:
            rng = np.random.default_rng(100 + k)
            conns = {s: SensorClient.connect(*server.addresses[s], f"endurance-{k}", timeout_s=120.0) for s in SENSORS}
            sizes = {s: conns[s].model for s in SENSORS}
            seen: list[tuple[str, int, int, float, str]] = []
            try:
                for i in range(per_client):
                    if i % 8 == 7 and seen:
                        sensor, rid, pi, t_s, dig = seen[int(rng.integers(len(seen)))]
                    else:
                        sensor, rid, pi, t_s, dig = (SENSORS[int(rng.integers(3))], k * 10**7 + i,
                                                     int(rng.integers(256)), 0.5 * i, None)
                    p, q = pose_pool[pi]
                    t = time.perf_counter()
                    fr = conns[sensor].capture(rid, t_s, p, q)
                    dt = time.perf_counter() - t
                    m = sizes[sensor]
                    if fr.id != rid or fr.sensor != sensor:
                        errors.append(f"client {k}: request {rid} on {sensor} answered id {fr.id} sensor {fr.sensor}")
                    if sensor == "lidar":
                        ok = fr.ranges_m.shape == (m["height"], m["width"]) and fr.points_m.shape[0] == fr.fields["count"]
                    else:
                        ok = fr.image.shape[:2] == (m["height"], m["width"])
                    if not ok:
                        errors.append(f"client {k}: {sensor} frame {rid} has the wrong size")
                    d = _digest(fr)
                    if dig is None:
                        seen.append((sensor, rid, pi, t_s, d))
                    elif d != dig:
                        errors.append(f"client {k}: repeated {sensor} request {rid} gave different bytes")
                    with lock:
                        done[0] += 1
                        lat[sensor].append(dt)
            except Exception as exc:  # noqa: BLE001 (reported below, fails the run)
                errors.append(f"client {k}: {type(exc).__name__}: {exc}")
            finally:
                for c in conns.values():
                    c.close()

        threads = [threading.Thread(target=client, args=(k,)) for k in range(args.clients)]
        t0 = time.perf_counter()
        for th in threads:
            th.start()
        total = per_client * args.clients
        samples: list[tuple[int, float]] = []
        while any(th.is_alive() for th in threads):
            samples.append((done[0], server.rss_mib()[0]))
            time.sleep(0.5)
        for th in threads:
            th.join()
        wall = time.perf_counter() - t0
        samples.append((done[0], server.rss_mib()[0]))
        warm = [r for n, r in samples if n >= 0.1 * total]
        ref = warm[0] if warm else samples[-1][1]
        dev = max(abs(r - ref) / ref for r in warm) if warm else 0.0
        print(f"  {done[0]} frames in {wall:.1f} s ({done[0] / wall:.1f} frames/s overall)")
        for s in SENSORS:
            if lat[s]:
                print(f"  {s:8s} {len(lat[s]):5d} frames, median latency {1e3 * med(lat[s]):.2f} ms")
        print(f"  server RSS after warm-up {ref:.0f} MiB, max {max(warm):.0f}, min {min(warm):.0f}, "
              f"final {samples[-1][1]:.0f} MiB: max deviation {100 * dev:.2f} % (limit 5 %)")
        print(f"  reply errors: {len(errors)}" + ("" if not errors else "; first: " + errors[0]))
        for s in SENSORS:
            n_bad = sum(1 for e in errors if f"repeated {s} " in e)
            if n_bad:
                print(f"  {s}: {n_bad} repeated requests (same id, t_s and pose) gave different bytes")
        return not errors and dev <= 0.05 and done[0] == total
    finally:
        rc = server.stop()
        print(f"  server stopped with SIGTERM: exit status {rc}")


# ---------------------------------------------------------------- throughput
def _tp_client(args) -> int:
    """One client process: captures until t_end, returns how many it got (and checks each)."""
    host, port, sensor, k, t_start, t_end, side = args
    rng = np.random.default_rng(1000 + k)
    n = 0
    with SensorClient.connect(host, port, f"bench-tp-{k}", timeout_s=600.0) as c:
        while time.time() < t_start:
            time.sleep(0.005)
        i = 0
        while time.time() < t_end:
            i += 1
            xy = rng.uniform(-200.0, 200.0, 2)
            fr = c.capture(k * 1_000_000 + i, 0.1 * i, [xy[0], xy[1], 300.0],
                           nadir_attitude(rng.uniform(-0.2, 0.2), rng.uniform(-3.1, 3.1)))
            if sensor in ("camera", "thermal") and fr.image.shape[:2] != (side, side):
                raise RuntimeError(f"client {k}: frame of shape {fr.image.shape}, expected {side} x {side}")
            n += 1
    return n


def _tree_cpu_s(pid: int, children: bool = True) -> float:
    """CPU seconds (user + system) of a process and (children) its children (the pool's workers)."""
    tick = os.sysconf("SC_CLK_TCK")
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick
            if not children:
                break
            for task in Path(f"/proc/{p}/task").iterdir():
                todo += [int(c) for c in (task / "children").read_text().split()]
        except (OSError, IndexError, ValueError):
            continue
    return total


def parse_tp_config(text: str) -> tuple[str, int, dict[str, str]]:
    """"W" or "W:lp=N" -> (label, workers, environment): N llvmpipe threads in each rendering process."""
    m = re.fullmatch(r"(\d+)(?::lp=(\d+))?", text.strip())
    if not m or not 1 <= int(m.group(1)) <= 64:
        raise ValueError(f"--tp-configs: {text!r} is not WORKERS or WORKERS:lp=THREADS (e.g. 2 or 2:lp=1)")
    env = {} if m.group(2) is None else {"LP_NUM_THREADS": m.group(2)}
    label = f"{m.group(1)}w" + (f" lp={m.group(2)}" if m.group(2) is not None else "")
    return label, int(m.group(1)), env


def throughput(args) -> dict:
    """One daemon per --tp-configs entry (default: 1 and 2 workers, each with the daemon's own
    LP_NUM_THREADS choice), all running; for each client count the configurations are measured
    in turn, --tp-rounds times, the order rotating, so that a change in the shared machine's load
    hits all alike; the medians of the rounds are printed, and each ratio to the first
    configuration is the median of the rounds' ratios. `cores` is the server processes' CPU time
    over the window's length: how much of the machine a configuration keeps busy (1 worker
    already keeps more than one core busy when llvmpipe rasterises on several threads, which
    bounds what a second worker can add)."""
    import multiprocessing as mp

    text = sized_scene_text(Path(args.tp_scene), args.tp_camera_px, None, 64)
    tmp = Path(tempfile.mkdtemp(prefix="ts_bench_tp_"))
    scene_path = tmp / "tp_scene.toml"
    scene_path.write_text(text, encoding="utf-8")
    sensor = args.tp_sensor
    configs = [parse_tp_config(c) for c in args.tp_configs]
    labels = [c[0] for c in configs]
    ctx = mp.get_context("spawn")
    print(f"\nthroughput: {sensor} on {args.tp_scene} (camera {args.tp_camera_px}^2), {args.tp_seconds:g} s per "
          f"window, clients {args.tp_clients}, {args.tp_rounds} rounds over {labels} in turn; one process per client; "
          f"LP_NUM_THREADS in this environment: {os.environ.get('LP_NUM_THREADS', 'unset')}")
    servers = {label: Server(scene_path, extra_args=("--workers", str(w)), env=env) for label, w, env in configs}
    rates: dict[tuple[str, int], list[float]] = {}
    cpu: dict[tuple[str, int], float] = {}     # server CPU seconds (daemon and workers) over the windows
    main_cpu: dict[tuple[str, int], float] = {}  # the daemon's own process (with workers: IO, pipes, encoding)
    frames: dict[tuple[str, int], int] = {}
    loads: list[float] = []
    try:
        for label, server in servers.items():
            print(f"  {label}: server ready in {server.start_s:.1f} s, RSS {server.rss_mib()[0]:.0f} MiB (main process)")
        with ctx.Pool(max(args.tp_clients)) as pool:
            for (label, w, _), server in zip(configs, servers.values()):  # warm-up: GL contexts, shaders, allocations
                host, port = server.addresses[sensor]
                now = time.time()
                pool.map(_tp_client, [(host, port, sensor, 900 + k, now, now + 2.0, args.tp_camera_px)
                                      for k in range(2 * w)])
            for clients in args.tp_clients:
                for r in range(args.tp_rounds):
                    for label in labels[r % len(labels):] + labels[:r % len(labels)]:
                        host, port = servers[label].addresses[sensor]
                        loads.append(os.getloadavg()[0])
                        t_start = time.time() + 1.0  # every client connected before the clock starts
                        t_end = t_start + args.tp_seconds
                        pid = servers[label].proc.pid
                        cpu0, main0 = _tree_cpu_s(pid), _tree_cpu_s(pid, children=False)
                        counts = pool.map(_tp_client, [(host, port, sensor, k, t_start, t_end, args.tp_camera_px)
                                                       for k in range(clients)])
                        cpu[(label, clients)] = cpu.get((label, clients), 0.0) + _tree_cpu_s(pid) - cpu0
                        main_cpu[(label, clients)] = (main_cpu.get((label, clients), 0.0)
                                                      + _tree_cpu_s(pid, children=False) - main0)
                        frames[(label, clients)] = frames.get((label, clients), 0) + sum(counts)
                        rates.setdefault((label, clients), []).append(sum(counts) / args.tp_seconds)
                print(f"    {clients:3d} clients: " + "; ".join(
                    f"{label} " + " ".join(f"{x:6.2f}" for x in rates[(label, clients)]) for label in labels) + " fps")
    finally:
        for server in servers.values():
            server.stop()
    m = {k: statistics.median(v) for k, v in rates.items()}
    first = labels[0]
    ratio = {(label, c): statistics.median([b / a for a, b in zip(rates[(first, c)], rates[(label, c)])])
             for label in labels for c in args.tp_clients}
    base = m[(first, args.tp_clients[0])]
    window_s = args.tp_rounds * args.tp_seconds
    print(f"\n(medians of the rounds; ratio: to {first} in the same rounds; base: {args.tp_clients[0]} client on {first}; "
          f"CPU: the server's processes, ms a frame and cores kept busy; daemon: its main process alone)")
    print(f"{'clients':>7s} {'config':>10s} {'fps':>8s} {'/ ' + first:>8s} {'/ base':>7s} {'CPU ms/frame':>13s} {'cores':>6s}"
          f" {'daemon ms/frame':>16s}")
    for c in args.tp_clients:
        for label in labels:
            k = (label, c)
            print(f"{c:7d} {label:>10s} {m[k]:8.2f} {ratio[k]:8.2f} {m[k] / base:7.2f} "
                  f"{1e3 * cpu[k] / max(1, frames[k]):13.1f} {cpu[k] / window_s:6.2f}"
                  f" {1e3 * main_cpu[k] / max(1, frames[k]):16.1f}")
    print(f"load average (1 min) during the windows: {min(loads):.1f}..{max(loads):.1f} on {os.cpu_count()} CPUs")
    if 4 in args.tp_clients and len(labels) > 1:
        r4 = ratio[(labels[1], 4)]
        print(f"target: 4 clients on {labels[1]} >= 1.6 x the throughput of {first}: {r4:.2f} "
              f"({'met' if r4 >= 1.6 else 'NOT met'})")
    return m


def _stall_sender(args) -> int:
    """Send n frames of mib MiB on the camera socket, one after the other; returns how many were answered."""
    host, port, mib, n = args
    import socket as _socket
    import struct as _struct

    import msgpack as _msgpack

    payload = _msgpack.packb({"op": "capture", "id": 1, "t_s": 0.0, "position_m": [0.0, 0.0, 300.0],
                              "attitude_wxyz": [0.0, 1.0, 0.0, 0.0], "junk": bytes(mib * 2**20)}, use_bin_type=True)
    data = _struct.pack(">I", len(payload)) + payload
    done = 0
    with SensorClient.connect(host, port, "bench-stall", timeout_s=600.0) as c:
        sock: _socket.socket = c._sock
        for _ in range(n):
            sock.sendall(data)
            if c.receive().op == "frame":
                done += 1
    return done


def stall(args) -> None:
    import multiprocessing as mp

    # the default request limit (4 MiB) refuses such frames at their header; raised as an operator would
    server = Server(Path(args.tp_scene), extra_args=("--max-frame-mib", str(args.stall_mib + 1)))
    try:
        host, port = server.addresses["thermal"]
        with SensorClient.connect(host, port, "bench-stall-probe", timeout_s=600.0) as probe:
            def lat(n):
                ts = []
                for i in range(n):
                    t = time.perf_counter()
                    probe.capture(i + 1, 0.1 * i, [0.0, 0.0, 300.0], [0.0, 1.0, 0.0, 0.0])
                    ts.append(time.perf_counter() - t)
                return ts
            lat(10)
            alone = lat(200)
            ctx = mp.get_context("spawn")
            with ctx.Pool(1) as pool:
                res = pool.map_async(_stall_sender, [(server.addresses["camera"][0], server.addresses["camera"][1],
                                                      args.stall_mib, args.stall_frames)])
                during = []
                while not res.ready():
                    during += lat(20)
                sent = res.get()[0]
            print(f"\nstall: {args.stall_frames} frames of {args.stall_mib} MiB on the camera socket ({sent} answered); "
                  f"thermal capture latency, ms (load average {os.getloadavg()[0]:.1f})")
            for name, ts in (("alone", alone), ("during", during)):
                print(f"  {name:7s} {len(ts):5d} captures: median {1e3 * med(ts):7.2f}  p99 "
                      f"{1e3 * float(np.percentile(ts, 99)):7.2f}  max {1e3 * max(ts):7.2f}")
            rss, hwm = server.rss_mib()
            print(f"  server VmRSS {rss:.0f} MiB, VmHWM {hwm:.0f} MiB")
    finally:
        server.stop()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default=str(DEFAULT_SCENE))
    ap.add_argument("--frames", type=int, default=7, help="timed frames per sensor in the main run")
    ap.add_argument("--endurance", action="store_true", help="also run the endurance test (long)")
    ap.add_argument("--endurance-only", action="store_true", help="run only the endurance test")
    ap.add_argument("--endurance-scene", default=str(ROOT / "scenes" / "test_small.toml"))
    ap.add_argument("--endurance-frames", type=int, default=10_000)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--throughput", action="store_true", help="also measure throughput with 1 and 2 workers")
    ap.add_argument("--throughput-only", action="store_true", help="run only the throughput measurement")
    ap.add_argument("--tp-scene", default=str(ROOT / "scenes" / "test_small.toml"))
    ap.add_argument("--tp-sensor", default="camera", choices=SENSORS)
    ap.add_argument("--tp-camera-px", type=int, default=256)
    ap.add_argument("--tp-seconds", type=float, default=4.0)
    ap.add_argument("--tp-rounds", type=int, default=3)
    ap.add_argument("--tp-clients", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--tp-configs", nargs="+", default=["1", "2"],
                    help="daemons to compare, WORKERS or WORKERS:lp=THREADS (LP_NUM_THREADS set for it); "
                         "ratios are to the first (default: 1 2)")
    ap.add_argument("--stall", action="store_true", help="only measure how large frames delay another socket")
    ap.add_argument("--stall-mib", type=int, default=60)
    ap.add_argument("--stall-frames", type=int, default=8)
    args = ap.parse_args(argv)
    if args.stall:
        if not 1 <= args.stall_mib <= 4000 or args.stall_frames < 1:
            ap.error("--stall-mib must be in [1, 4000] and --stall-frames >= 1")
        stall(args)
        return 0
    if args.throughput_only or args.throughput:
        if args.tp_seconds <= 0 or min(args.tp_clients) < 1 or args.tp_camera_px < 8 or args.tp_rounds < 1:
            ap.error("--tp-seconds must be > 0, --tp-clients and --tp-rounds >= 1 and --tp-camera-px >= 8")
        try:
            labels = [parse_tp_config(c)[0] for c in args.tp_configs]
        except ValueError as exc:
            ap.error(str(exc))
        if len(set(labels)) != len(labels):
            ap.error(f"--tp-configs: each configuration once, got {args.tp_configs}")
    if args.throughput_only:
        throughput(args)
        return 0
    if args.frames < 1 or args.clients < 1 or args.endurance_frames < args.clients:
        ap.error("--frames and --clients must be >= 1 and --endurance-frames >= --clients")
    if not args.endurance_only:
        main_run(args)
    if args.throughput:
        throughput(args)
    if args.endurance or args.endurance_only:
        ok = endurance(args)
        print(f"endurance: {'PASS' if ok else 'FAIL'}")
        return 0 if ok else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
