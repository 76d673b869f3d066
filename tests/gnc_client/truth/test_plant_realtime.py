"""Real time (SPEC.md 11.8): the plant advances on the wall clock, applies commands as they arrive,
pushes each tick's measurements, and counts late commands."""
from __future__ import annotations

import time
import warnings

import numpy as np
import pytest

from gnc_client.embedded_server import ServerAddress, free_port_block
from gnc_client.truth.plant_server import PlantServer, PlantSession
from gnc_client.truth.sensor_link import SensorLink
from gnc_client.vehicle_client import InProcessVehicle, VehicleClient
from protocol.errors import RemoteError
from scenes.schema import SCENES_DIR, load_scene
from sensor_server.app import build_backends
from sensor_server.daemon import start_in_thread


def small():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_scene(SCENES_DIR / "test_small.toml")


@pytest.fixture(scope="module")
def vehicle_socket():
    base = free_port_block()
    daemon = start_in_thread(build_backends(small()), base_port=base)
    address = ServerAddress.from_base(f"127.0.0.1:{base}")
    server = PlantServer(lambda: PlantSession(small(), lambda seed: SensorLink(address, run_seed=seed))).start()
    try:
        yield server.address, address
    finally:
        server.stop()
        daemon.stop()


def test_a_real_time_run_is_paced_by_the_wall_clock_and_takes_commands_as_they_come(vehicle_socket):
    (host, port), _ = vehicle_socket
    v = VehicleClient.connect(host, port, "realtime-test", timeout_s=30)
    try:
        r = v.reset(3, realtime=True)
        dt = v.model["dt_s"]
        with pytest.raises(RemoteError, match="wall clock"):
            v.step(100.0, dt)
        first = v.measurements(timeout_s=10)
        t0_wall = time.monotonic()
        ticks = [first]
        for _ in range(10):
            ticks.append(v.measurements(timeout_s=10))
        wall = time.monotonic() - t0_wall
        times = np.array([m.t_s for m in ticks])
        np.testing.assert_allclose(np.diff(times), dt, atol=1e-9)
        assert wall >= 0.9 * 10 * dt                       # never faster than real time
        assert all(m.imu_t_s.size == round(dt * v.model["imu"]["rate_hz"]) for m in ticks)
        # a command meant for now is on time; one meant for the start of the run is late, and logged
        now = ticks[-1].t_s
        assert v.command(200.0, attitude_wxyz=r["handover"]["attitude_wxyz"], t_s=now + dt)["late"] is False
        late = v.command(200.0, attitude_wxyz=r["handover"]["attitude_wxyz"], t_s=0.0)
        assert late["late"] is True and late["t_s"] >= now
        events = []
        for _ in range(20):
            events += v.measurements(timeout_s=10).events
            if any(e["kind"] == "late_command" for e in events):
                break
        logged = [e for e in events if e["kind"] == "late_command"]
        assert logged and logged[0]["command_t_s"] == 0.0 and logged[0]["late_by_s"] > 0
        with pytest.raises(RemoteError, match="thrust_N"):
            v.command(1e7)
    finally:
        v.close()


def test_lockstep_refuses_real_time_commands_and_the_in_process_twin_has_no_real_time(vehicle_socket):
    (host, port), address = vehicle_socket
    v = VehicleClient.connect(host, port, "lockstep-test", timeout_s=30)
    try:
        v.reset(3)
        with pytest.raises(RemoteError, match="only in a real-time run"):
            v.command(100.0)
    finally:
        v.close()
    twin = InProcessVehicle(PlantSession(small(), lambda seed: SensorLink(address, run_seed=seed)))
    try:
        with pytest.raises(RemoteError, match="needs the socket"):
            twin.reset(3, realtime=True)
    finally:
        twin.close()
