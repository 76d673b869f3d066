"""``tigerstripe land``: the sensor server, the plant and the reference flight software wired up.

The plant runs in this process by default (:class:`gnc_client.vehicle_client.InProcessVehicle`), or,
with ``plant_process=True``, as ``tigerstripe plant`` in a child process reached over its vehicle
socket, exactly as any other flight software reaches it. A test shows both give the same
``trajectory.csv`` bytes.
"""
from __future__ import annotations

import csv
import dataclasses
import sys
from pathlib import Path

import numpy as np

from scenes.frames import T_body_sensor
from scenes.schema import load_scene, replace_seed

from ..client import TruthClient
from ..embedded_server import EmbeddedPlant, EmbeddedServer, ServerAddress, free_port_block
from ..recorder import RunRecorder
from ..truth.plant_server import PlantSession
from ..truth.sensor_link import CAPTURE_SENSORS, SensorLink
from ..truth.truth_log import TruthLog
from ..vehicle_client import InProcessVehicle, VehicleClient
from .landing import LandingRun, run_until_done
from .truth_feed import FileTruthFeed, MemoryTruthFeed

TRUTH_LOG_NAME = "truth.f64"


def scene_mounts(scene) -> dict:
    """T_body_sensor of each sensor, from the scene."""
    return {n: T_body_sensor(getattr(scene.sensors, n).mount.position_m, getattr(scene.sensors, n).mount.boresight_tilt_deg,
                             getattr(scene.sensors, n).mount.roll_deg) for n in CAPTURE_SENSORS}


def run_landing(scene_path: str | Path | None = None, seed: int | None = None, out_dir: str | Path | None = None,
                server: str | None = None, target_xy_m=None, realtime: bool = False, progress: bool = True,
                report: bool = True, token: str | None = None, scene_label: str | None = None,
                mcap: bool = True, live_port: int | None = None, plant_process: bool = False,
                token_file: str | None = None) -> dict:
    """Fly one landing end to end and write its run directory; returns the summary.

    ``scene_label`` names the scene in the records when the path loaded is not the one the user gave
    (a campaign hands its workers a resolved path). ``mcap``: write ``run.mcap``; ``live_port``: serve
    the same channels over Foxglove's WebSocket on 127.0.0.1 (0: a free port). ``plant_process``: run
    the plant as a child ``tigerstripe plant`` over its socket (``token_file``: for a --server that
    wants one; the child reads it).
    """
    scene = load_scene(scene_path)
    if scene_label is not None:
        scene = dataclasses.replace(scene, source_label=scene_label)
    if seed is not None:
        scene = replace_seed(scene, seed)
    out = Path(out_dir) if out_dir is not None else None
    fox = None
    if (mcap and out is not None) or live_port is not None:
        from ..report.foxglove_log import MCAP_NAME, FoxgloveLog

        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
        fox = FoxgloveLog(out / MCAP_NAME if (mcap and out is not None) else None, live_port=live_port)
        if fox.live_port is not None:
            print(f"foxglove live: ws://127.0.0.1:{fox.live_port}", file=sys.stderr, flush=True)
    recorder = RunRecorder(out, keep_frames=report, foxglove=fox, T_body_sensor=scene_mounts(scene))
    if out is not None:
        # The exact scene text beside the records, so the run directory is read on its own.
        (out / "scene.toml").write_bytes(Path(scene.source_path).read_bytes())
    children = []
    vehicle = truth_link = feed = None
    try:
        if server:
            address = ServerAddress.from_base(server)
        else:
            # The embedded server builds the terrain of this run's seed; a child plant is handed
            # its sockets as HOST:BASEPORT, so they are consecutive ports then.
            embedded = EmbeddedServer(scene.source_path, log_path=(out / "server.log") if out else None,
                                      seed=scene.seed, base_port=free_port_block(4) if plant_process else 0)
            children.append(embedded)
            address = embedded.start()
        host, port = address.endpoints["truth"]
        truth_link = TruthClient.connect(host, port, "tigerstripe-land", token=token, timeout_s=60.0)
        if plant_process:
            vehicle, feed = _plant_child(scene, address, out, target_xy_m, token_file, token, children)
            plant_blocks = None
        else:
            vehicle, feed, plant_blocks = in_process_plant(scene, address, token=token, target_xy_m=target_xy_m,
                                                           truth_log_path=(out / TRUTH_LOG_NAME) if out else None)
        run = LandingRun(scene, vehicle, feed, truth_link, recorder, realtime=realtime, plant_blocks=plant_blocks)
        run.reset(scene.seed)
        run_until_done(run, progress)
        summary = run.summary()
        if out is not None:
            _terrain_context(truth_link, recorder, run.fsw.state.target_m)
        recorder.summary(summary)
    finally:
        for thing in (vehicle, truth_link, feed):
            if thing is not None:
                thing.close()
        recorder.close()
        for child in reversed(children):
            child.stop()
    if report and out is not None:
        from ..report import write_report

        write_report(out)
    return summary


def in_process_plant(scene, address: ServerAddress, token: str | None = None, target_xy_m=None,
                     truth_log_path=None):
    """The plant in this process on the sensor server at ``address``: ``(vehicle, truth feed,
    plant block timings)`` for :class:`gnc_client.run.landing.LandingRun` (``truth_log_path``:
    the truth rows also to this file, as a child plant writes them)."""
    log = TruthLog(truth_log_path)
    session = PlantSession(scene, lambda run_seed: SensorLink(address, token=token, client_name="tigerstripe-plant",
                                                              run_seed=run_seed),
                           target_xy_m=target_xy_m, truth_log=log)
    vehicle = InProcessVehicle(session)
    vehicle.close = lambda: (session.close(), log.close())
    return vehicle, MemoryTruthFeed(log), lambda: dict(session.plant.block_wall_s)


def _plant_child(scene, address, out, target_xy_m, token_file, token, children):
    """``tigerstripe plant`` as a child process, its vehicle socket and its truth log."""
    import tempfile

    if out is not None:
        log_path = out / TRUTH_LOG_NAME
    else:
        tmp = tempfile.TemporaryDirectory(prefix="tigerstripe-truth-")
        children.append(_Cleanup(tmp))
        log_path = Path(tmp.name) / TRUTH_LOG_NAME
    args = ["--truth-log", str(log_path)]
    if target_xy_m is not None:
        args += ["--target", ",".join(repr(float(x)) for x in np.asarray(target_xy_m, float).reshape(2))]
    if token_file:
        args += ["--server-token-file", token_file]
    host = address.endpoints["camera"][0]
    base = address.endpoints["camera"][1]
    plant = EmbeddedPlant(scene.source_path, ServerAddress.from_base(f"{host}:{base}"), extra_args=args,
                          log_path=(out / "plant.log") if out else None)
    children.append(plant)
    phost, pport = plant.start()
    client = VehicleClient.connect(phost, pport, "tigerstripe-land", timeout_s=300.0)
    return client, FileTruthFeed(log_path)


class _Cleanup:
    def __init__(self, tmp):
        self.tmp = tmp

    def stop(self) -> None:
        self.tmp.cleanup()


def _terrain_context(truth_link, recorder: RunRecorder, target_m) -> None:
    """Truth heights under the flight path, for the 3-D trajectory plot only."""
    path = recorder.out_dir / "trajectory.csv"
    recorder.flush()
    xs, ys = [], []
    with open(path, newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            if row["x_m"]:
                xs.append(float(row["x_m"]))
                ys.append(float(row["y_m"]))
    if not xs:
        return
    pad = 150.0
    x0, x1 = min(xs + [target_m[0]]) - pad, max(xs + [target_m[0]]) + pad
    y0, y1 = min(ys + [target_m[1]]) - pad, max(ys + [target_m[1]]) + pad
    n = 160
    gx, gy = np.meshgrid(np.linspace(x0, x1, n), np.linspace(y0, y1, n))
    z = truth_link.heights(np.column_stack([gx.ravel(), gy.ravel()])).reshape(n, n)
    recorder.terrain_context({"x_m": gx, "y_m": gy, "z_m": z})
