"""The sensor-health monitor on synthetic arrivals: each fault is declared once at its onset,
and cleared once when the data is good again; healthy noisy sensors raise nothing."""
from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from gnc_client.flight.navigation.sensor_health import HealthConfig, SensorExpectation, SensorHealthMonitor

ROOT = Path(__file__).resolve().parents[4]


EXPECT = {
    "camera": SensorExpectation(0.5, "imager", full_scale=255),
    "thermal": SensorExpectation(1.0, "imager"),
    "lidar": SensorExpectation(1.0, "lidar", range_max_m=2000.0),
    "star_tracker": SensorExpectation(0.5, "attitude"),
}


def monitor(*names, **cfg):
    """A monitor of ``names`` (default: all four sensors)."""
    return SensorHealthMonitor({n: EXPECT[n] for n in (names or EXPECT)}, HealthConfig(**cfg), start_t_s=0.0)


def camera_image(rng, mean=90.0):
    return np.clip(rng.normal(mean, 20.0, (32, 32)), 0, 255).astype(np.uint8)


def thermal_image(rng):
    return (3.0 + 1.5 * rng.random((12, 16))).astype(np.float32)


def ranges(rng, r=300.0, valid=0.99):
    out = r + rng.normal(0.0, 0.05, (16, 16))
    out[rng.random((16, 16)) > valid] = np.nan
    return out


def kinds(events):
    return [(e["kind"], e["sensor"], e["mode"]) for e in events]


def feed_healthy(mon, rng, t_end, skip=()):
    """Every sensor at its rate until t_end, except those in ``skip``; all events."""
    out = []
    for k in range(int(round(t_end / 0.5)) + 1):
        t = 0.5 * k
        if "camera" not in skip:
            out += mon.image("camera", t, camera_image(rng))
        if "star_tracker" not in skip:
            out += mon.attitude(t, rng.normal(size=4))
        if k % 2 == 0:
            if "thermal" not in skip:
                out += mon.image("thermal", t, thermal_image(rng))
            if "lidar" not in skip:
                out += mon.lidar(t, ranges(rng), predicted_range_m=300.0)
        out += mon.tick(t)
    return out


def test_healthy_noisy_sensors_raise_nothing():
    mon = monitor()
    assert feed_healthy(mon, np.random.default_rng(1), 20.0) == []
    assert all(mon.usable(s) for s in ("camera", "thermal", "lidar", "star_tracker"))


def test_a_lidar_that_never_came_on_is_declared_failed_once_after_three_periods():
    mon = monitor("camera", "lidar")
    rng = np.random.default_rng(2)
    events = []
    for k in range(21):
        t = 0.5 * k
        events += mon.image("camera", t, camera_image(rng))
        if k % 2 == 0:
            events += mon.dropout("lidar", t, "sensor failed: no output")
    assert kinds(events) == [("sensor_fault", "lidar", "failed")]
    lidar = events
    assert 3.0 < lidar[0]["t_s"] <= 3.5 + 1e-9
    assert "no frame since the start" in lidar[0]["reason"] and "sensor failed: no output" in lidar[0]["reason"]
    assert not mon.usable("lidar") and mon.usable("camera")
    # frames come back: recovered once
    back = (mon.image("camera", 11.0, camera_image(rng)) + mon.lidar(11.0, ranges(rng))
            + mon.image("camera", 11.5, camera_image(rng)) + mon.lidar(12.0, ranges(rng)))
    assert kinds(back) == [("sensor_recovered", "lidar", "failed")]
    assert mon.usable("lidar")


def test_a_blinded_camera_is_declared_blind_saturated_or_black_and_recovers():
    mon = monitor("camera")
    rng = np.random.default_rng(3)
    events = []
    for k in range(12):
        t = 0.5 * k
        img = camera_image(rng) if k < 4 else np.full((32, 32), 255, np.uint8)
        events += mon.image("camera", t, img)
    assert kinds(events) == [("sensor_fault", "camera", "blind")]
    assert events[0]["t_s"] == pytest.approx(2.5) and "saturated" in events[0]["reason"]
    assert mon.modes("camera") == {"blind"}         # identical saturated frames are blind, not also stuck
    black = monitor("camera")
    events = []
    for k in range(12):
        img = camera_image(rng) if k < 4 else np.clip(rng.normal(0.0, 0.2, (32, 32)), 0, 255).astype(np.uint8)
        events += black.image("camera", 0.5 * k, img)
    assert kinds(events) == [("sensor_fault", "camera", "blind")] and "black" in events[0]["reason"]
    # the light comes back
    later = [e for k in range(12, 16) for e in black.image("camera", 0.5 * k, camera_image(rng))]
    assert kinds(later) == [("sensor_recovered", "camera", "blind")]


def test_a_float_thermal_frame_is_judged_black_against_its_recent_good_frames_and_flat_when_uniform():
    mon = monitor("thermal")
    rng = np.random.default_rng(4)
    events = [e for k in range(4) for e in mon.image("thermal", float(k), thermal_image(rng))]
    events += [e for k in range(4, 7) for e in mon.image("thermal", float(k),
                                                           rng.normal(0, 0.02, (12, 16)).astype(np.float32))]
    assert kinds(events) == [("sensor_fault", "thermal", "blind")] and "black" in events[0]["reason"]
    flat = monitor("thermal")
    events = [e for k in range(5) for e in flat.image("thermal", float(k), np.full((12, 16), 9.5, np.float32))]
    assert kinds(events) == [("sensor_fault", "thermal", "blind")] and "flat" in events[0]["reason"]


def test_a_stuck_sensor_is_declared_once_and_recovers_when_its_output_moves():
    mon = monitor("lidar")
    rng = np.random.default_rng(5)
    frame = ranges(rng)
    events = mon.lidar(0.0, frame) + mon.lidar(1.0, frame)
    assert events == []                                  # one repeat is not yet stuck
    events = mon.lidar(2.0, frame) + mon.lidar(3.0, frame)
    assert kinds(events) == [("sensor_fault", "lidar", "stuck")] and "3 times" in events[0]["reason"]
    assert kinds(mon.lidar(4.0, ranges(rng))) == [("sensor_recovered", "lidar", "stuck")]
    star_mon = monitor("star_tracker")
    q = np.array([1.0, 0.0, 0.0, 0.0])
    star = [e for k in range(5) for e in star_mon.attitude(0.5 * k, q)]
    assert kinds(star) == [("sensor_fault", "star_tracker", "stuck")]


def test_a_lidar_without_returns_and_a_biased_lidar_are_declared():
    mon = monitor("lidar")
    rng = np.random.default_rng(6)
    events = [e for k in range(4) for e in mon.lidar(float(k), ranges(rng, valid=0.01), predicted_range_m=300.0)]
    assert kinds(events) == [("sensor_fault", "lidar", "no_returns")]
    # beyond the Lidar's reach no returns are expected: nothing is declared
    far = monitor("lidar")
    assert [e for k in range(4) for e in far.lidar(float(k), np.full((16, 16), np.nan), predicted_range_m=5000.0)] == []
    biased = monitor("lidar")
    events = [e for k in range(4) for e in biased.lidar(float(k), ranges(rng, r=330.0), predicted_range_m=300.0)]
    assert kinds(events) == [("sensor_fault", "lidar", "inconsistent")] and "+30" in events[0]["reason"]
    # a per-beam prediction: 5 m everywhere is within the 15 m tolerance at 300 m
    per_beam = monitor("lidar")
    assert [e for k in range(4) for e in per_beam.lidar(float(k), ranges(rng, r=305.0),
                                                          predicted_range_m=np.full((16, 16), 300.0))] == []


def test_a_star_tracker_that_disagrees_with_the_predicted_attitude_is_declared_inconsistent():
    mon = monitor("star_tracker", attitude_tolerance_rad=np.radians(0.05))
    rng = np.random.default_rng(7)
    events = []
    for k in range(6):
        p = rng.normal(size=4)
        p /= np.linalg.norm(p)
        half = np.radians(0.1) / 2
        q = np.array([np.cos(half), np.sin(half), 0.0, 0.0])       # 0.1 deg about x
        w1, x1, y1, z1 = q
        w2, x2, y2, z2 = p
        meas = np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                         w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])
        events += mon.attitude(0.5 * k, meas, predicted_wxyz=p)
    assert kinds(events) == [("sensor_fault", "star_tracker", "inconsistent")] and "360 arcsec" in events[0]["reason"]


def test_bad_expectations_and_inputs_are_refused():
    with pytest.raises(ValueError, match="period_s"):
        SensorExpectation(0.0, "imager")
    with pytest.raises(ValueError, match="kind"):
        SensorExpectation(1.0, "radar")
    with pytest.raises(ValueError, match="onset_frames"):
        HealthConfig(onset_frames=0)
    mon = monitor()
    with pytest.raises(ValueError, match="sensor must be one of"):
        mon.dropout("radar", 0.0, "x")
    with pytest.raises(ValueError, match="fed as a lidar"):
        mon.lidar(0.0, np.ones((2, 2)), sensor="camera")
    with pytest.raises(ValueError, match="t_s"):
        mon.tick(float("nan"))


def test_the_monitor_never_imports_the_truth_side():
    tree = ast.parse((ROOT / "gnc_client" / "flight" / "navigation" / "sensor_health.py").read_text())
    mods = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    mods |= {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert not any("truth" in m or m.startswith("gnc_client") for m in mods), mods
    assert not any(isinstance(n, ast.ImportFrom) and n.level for n in ast.walk(tree))
