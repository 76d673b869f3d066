"""Conformance of the vehicle socket, from protocol/SPEC.md section 11 alone.

This test imports nothing of the project: it starts `tigerstripe plant` as a command and speaks
to it with a socket, struct and msgpack, as a client in another language would. It checks
reset, step, capture, score, the bad commands (refused by name, the vehicle unchanged), two
clients at once, and determinism (the same seed and commands give the same bytes).
"""
from __future__ import annotations

import math
import socket
import struct
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest

ROOT = Path(__file__).resolve().parents[3]
SCENE = ROOT / "scenes" / "test_small.toml"


class Client:
    def __init__(self, host: str, port: int):
        self.sock = socket.create_connection((host, port), timeout=120)
        self.next_id = 0

    def send(self, msg: dict) -> None:
        payload = msgpack.packb(msg, use_bin_type=True)
        self.sock.sendall(struct.pack(">I", len(payload)) + payload)

    def read_exact(self, n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("plant closed the connection")
            buf += chunk
        return buf

    def receive_raw(self) -> bytes:
        (n,) = struct.unpack(">I", self.read_exact(4))
        return self.read_exact(n)

    def request(self, op: str, **fields) -> dict:
        self.next_id += 1
        self.send({"op": op, "id": self.next_id, **fields})
        return msgpack.unpackb(self.receive_raw(), raw=False)

    def hello(self) -> dict:
        self.send({"op": "hello", "protocol": 1, "client": "conformance"})
        return msgpack.unpackb(self.receive_raw(), raw=False)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture(scope="module")
def plant():
    proc = subprocess.Popen([sys.executable, "-m", "tigerstripe.cli", "plant", str(SCENE), "--max-clients", "3"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=ROOT)
    try:
        line = proc.stdout.readline()
        assert line.startswith("ready vehicle="), line
        host, port = line.strip().split("=", 1)[1].rsplit(":", 1)
        yield host, int(port)
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def connect(plant) -> tuple[Client, dict]:
    """A session, once the plant has a free one (a closed session frees its slot within moments)."""
    import time

    for _ in range(50):
        c = Client(*plant)
        hello = c.hello()
        if hello.get("code") != "overloaded":
            return c, hello
        c.close()
        time.sleep(0.1)
    raise AssertionError("the plant never freed a session")


def upright(model: dict) -> list[float]:
    """The attitude that points the thrust axis up with body +x along the heading."""
    hx, hy, _ = model["vehicle"]["heading_scene"]
    yaw = math.atan2(hy, hx)
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def without_frame_index(reply: dict) -> dict:
    """A reply less what section 9 lets differ (frame_index) and the request's own id."""
    out = {k: v for k, v in reply.items() if k != "id"}
    out["frames"] = [{k: v for k, v in f.items() if k != "frame_index"} for f in reply.get("frames", [])]
    return out


def test_hello_describes_the_nominal_vehicle_and_sensors(plant):
    c, hello = connect(plant)
    try:
        assert hello["op"] == "hello" and hello["sensor"] == "vehicle" and hello["protocol"] == 1
        m = hello["model"]
        assert m["dt_s"] > 0 and m["max_step_s"] >= 1.0
        assert 0 < m["vehicle"]["thrust_min_N"] < m["vehicle"]["thrust_max_N"]
        assert len(m["nominal_target_m"]) == 3 and m["requirements"]["landing_radius_m"] > 0
        assert m["imu"]["rate_hz"] > 0
        for name in ("camera", "thermal", "lidar"):
            assert len(m["sensors"][name]["T_body_sensor"]) == 16
        assert m["sensors"]["camera"]["model"]["fx_px"] > 0
    finally:
        c.close()


def test_a_wrong_protocol_version_is_unsupported(plant):
    c = Client(*plant)
    try:
        c.send({"op": "hello", "protocol": 2, "client": "conformance"})
        reply = msgpack.unpackb(c.receive_raw(), raw=False)
        assert reply["op"] == "error" and reply["code"] == "unsupported_version"
    finally:
        c.close()


def test_reset_step_capture_score(plant):
    c, hello = connect(plant)
    try:
        model = hello["model"]
        r = c.request("step", thrust_N=100.0, duration_s=0.1)
        assert r["op"] == "error" and r["code"] == "bad_state", r
        r = c.request("reset", seed=11)
        assert r["op"] == "reset" and r["seed"] == 11 and r["t_s"] == 0.0
        assert len(r["handover"]["position_m"]) == 3 and r["handover"]["position_sigma_m"] > 0
        assert {f["sensor"] for f in r["frames"]} == {"camera", "thermal", "lidar"}
        dt = model["dt_s"]
        g = abs(model["gravity_at_target_m_per_s2"][2])
        hover_N = model["vehicle"]["wet_mass_kg"] * g
        s = c.request("step", thrust_N=hover_N, duration_s=10 * dt, attitude_wxyz=upright(model))
        assert s["op"] == "step", s
        assert s["t_s"] == pytest.approx(10 * dt)
        n = s["imu_count"]
        assert n == round(10 * dt * model["imu"]["rate_hz"])
        dv = struct.unpack(f"<{3 * n}d", s["imu_delta_v_body_m_per_s"])
        t_imu = struct.unpack(f"<{n}d", s["imu_t_s"])
        assert list(t_imu) == sorted(t_imu) and t_imu[-1] == pytest.approx(s["t_s"])
        # hovering: the accelerometer reads about the thrust over the mass along body +z
        assert sum(dv[2::3]) / (10 * dt) == pytest.approx(g, rel=0.2)
        cams = [f for f in s["frames"] if f["sensor"] == "camera"]
        assert len(cams) == round(10 * dt * model["sensors"]["camera"]["rate_hz"])
        assert all(len(f["data"]) == f["width"] * f["height"] for f in cams)
        assert s["contact"] is False and s["done"] is False
        f = c.request("capture", sensor="lidar", gimbal_wxyz=[0.0, 1.0, 0.0, 0.0])   # boresight straight down
        assert f["op"] == "frame" and f["sensor"] == "lidar" and f["count"] > 0
        sc = c.request("score", estimate_position_m=r["handover"]["position_m"])
        assert sc["op"] == "score" and sc["success"] is False and sc["landed"] is False
        assert sc["reasons"] and sc["distance_to_nominal_m"] > 0 and sc["nav_position_error_m"] >= 0
    finally:
        c.close()


@pytest.mark.parametrize("fields, fragment", [
    ({"thrust_N": -1.0, "duration_s": 0.1}, "thrust_N"),
    ({"thrust_N": 1e9, "duration_s": 0.1}, "thrust_N"),
    ({"thrust_N": float("nan"), "duration_s": 0.1}, "thrust_N"),
    ({"thrust_N": 100.0, "duration_s": 0.05}, "duration_s"),
    ({"thrust_N": 100.0, "duration_s": 1e6}, "duration_s"),
    ({"thrust_N": 100.0, "duration_s": 0.1, "attitude_wxyz": [1.0, 1.0, 0.0, 0.0]}, "attitude_wxyz"),
    ({"thrust_N": 100.0, "duration_s": 0.1, "attitude_wxyz": [1.0, 0.0, 0.0, 0.0],
      "body_rate_rad_per_s": [0.0, 0.0, 0.0]}, "not both"),
    ({"thrust_N": "full", "duration_s": 0.1}, "thrust_N"),
])
def test_bad_commands_are_refused_by_name_and_change_nothing(plant, fields, fragment):
    a, hello = connect(plant)
    b, _ = connect(plant)
    try:
        model = hello["model"]
        for c in (a, b):
            assert c.request("reset", seed=5)["op"] == "reset"
        bad = a.request("step", **fields)
        assert bad["op"] == "error" and bad["code"] == "bad_field" and fragment in bad["message"], bad
        good = {"thrust_N": 300.0, "duration_s": 0.5, "attitude_wxyz": upright(model)}
        after_bad = a.request("step", **good)
        clean = b.request("step", **good)
        assert without_frame_index(after_bad) == without_frame_index(clean)
    finally:
        a.close()
        b.close()


def test_two_clients_same_seed_and_commands_same_bytes(plant):
    a, hello = connect(plant)
    b, _ = connect(plant)
    try:
        model = hello["model"]
        ra, rb = a.request("reset", seed=42), b.request("reset", seed=42)
        assert without_frame_index(ra) == without_frame_index(rb)
        for thrust in (200.0, 400.0, 150.0):
            cmd = {"thrust_N": thrust, "duration_s": 1.0, "attitude_wxyz": upright(model)}
            sa, sb = a.request("step", **cmd), b.request("step", **cmd)
            assert without_frame_index(sa) == without_frame_index(sb)
        # another seed flies another vehicle and noise
        other = b.request("reset", seed=43)
        assert other["handover"]["position_m"] != ra["handover"]["position_m"]
    finally:
        a.close()
        b.close()


def test_sessions_past_the_limit_are_refused(plant):
    held = [connect(plant)[0] for _ in range(3)]
    try:
        extra = Client(*plant)
        try:
            reply = msgpack.unpackb(extra.receive_raw(), raw=False)
            assert reply["op"] == "error" and reply["code"] == "overloaded"
        finally:
            extra.close()
    finally:
        for c in held:
            c.close()
