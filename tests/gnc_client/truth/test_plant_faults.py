"""Sensor faults in the plant, against a real sensor server on loopback: a failed Lidar gives
dropouts only, a blinded camera gives saturated or black frames, a stuck sensor repeats its last
good output, a Lidar bias moves every range by the bias, each onset is one plant event, and a run
with faults is as deterministic as one without."""
from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import pytest

from gnc_client.truth.faults import DROPOUT_REASON, FAILED_REASON
from gnc_client.truth.plant import ActuatorCommand, Plant, PlantError
from gnc_client.truth.sensor_link import SensorLink
from scenes.schema import SCENES_DIR, ImagerFault, LidarFault, StarTrackerFault, load_scene

from .conftest import small_scene  # noqa: E402

SCENE = SCENES_DIR / "test_small.toml"
FAULT_TYPES = {"camera": ImagerFault, "thermal": ImagerFault, "lidar": LidarFault, "star_tracker": StarTrackerFault}


def small():
    return small_scene()


def faulted(scene=None, star_tracker_on=False, **faults):
    """``scene`` with ``faults`` ({sensor: {key: value}}) set as its sensors' fault tables."""
    s = scene or small()
    sensors = s.sensors
    if star_tracker_on:
        sensors = dataclasses.replace(sensors, star_tracker=dataclasses.replace(sensors.star_tracker, enabled=True))
    for name, keys in faults.items():
        section = getattr(sensors, name)
        sensors = dataclasses.replace(sensors, **{name: dataclasses.replace(section, fault=FAULT_TYPES[name](**keys))})
    return dataclasses.replace(s, sensors=sensors)


def fly(address, scene, seed=5, seconds=4):
    """A reset and ``seconds`` one-second hover steps; (all frame entries, star answers, events)."""
    link = SensorLink(address, run_seed=seed)
    try:
        plant = Plant(scene, link)
        r = plant.reset(seed)
        q = tuple(r["handover"]["attitude_wxyz"])
        frames, stars, events = list(r["frames"]), [], []
        for _ in range(seconds):
            m = plant.step(ActuatorCommand(150.0, q), 1.0)
            frames += m.frames
            stars += m.star_tracker
            events += m.events
        return frames, stars, events
    finally:
        link.close()


def of(frames, sensor):
    return [(f, why, t) for name, f, why, t in frames if name == sensor]


def payload(frame) -> bytes:
    return b"".join(v for k, v in sorted(frame.fields.items()) if isinstance(v, bytes))


def digest(run) -> str:
    frames, stars, events = run
    h = hashlib.sha256()
    for name, f, why, t in frames:
        h.update(repr((name, why, t)).encode())
        if f is not None:
            # (frame_index is the server's own count of the frames it has served, across runs)
            h.update(repr((f.id, f.t_s)).encode() + payload(f))
    for t, q, why in stars:
        h.update(repr((t, why)).encode() + (b"" if q is None else np.asarray(q, "<f8").tobytes()))
    h.update(repr(events).encode())
    return h.hexdigest()


def fault_events(events):
    return [e for e in events if e["kind"] in ("fault", "fault_end")]


def test_a_lidar_that_never_came_on_gives_dropouts_only_and_moves_no_other_sensor(sensor_server):
    clean = fly(sensor_server, small())
    frames, _, events = fly(sensor_server, faulted(lidar={"mode": "fail"}))
    lidar = of(frames, "lidar")
    assert len(lidar) == 5 and all(f is None and why == FAILED_REASON for f, why, _ in lidar)
    # the other sensors' frames are those of the run without the fault, byte for byte
    for sensor in ("camera", "thermal"):
        a, b = of(clean[0], sensor), of(frames, sensor)
        assert [payload(f) for f, _, _ in a] == [payload(f) for f, _, _ in b] and len(a) >= 5
    assert fault_events(events) == [{"t_s": 0.0, "kind": "fault", "sensor": "lidar", "mode": "fail", "start_s": 0.0,
                                     "end_s": 1e9}]
    assert not fault_events(clean[2])


def test_a_camera_blinded_at_a_time_sees_full_scale_or_black(sensor_server):
    saturated, _, events = fly(sensor_server, faulted(camera={"mode": "blind", "start_s": 1.5,
                                                              "blind_level": "saturated"}))
    before = [f.image for f, _, t in of(saturated, "camera") if t < 1.5 - 1e-9]
    after = [f.image for f, _, t in of(saturated, "camera") if t >= 1.5 - 1e-9]
    assert len(before) == 3 and len(after) == 6
    assert all(img.mean() < 200 and img.std() > 5 for img in before)       # a lit, textured scene
    assert all(np.all(img == 255) for img in after)                         # 8-bit full scale
    onsets = [e for e in events if e["kind"] == "fault"]
    assert len(onsets) == 1 and onsets[0]["t_s"] == pytest.approx(1.5) and onsets[0]["mode"] == "blind"
    black, _, _ = fly(sensor_server, faulted(camera={"mode": "blind", "start_s": 1.5, "blind_level": "black"},
                                             thermal={"mode": "blind", "blind_level": "saturated"}))
    after = [f.image for f, _, t in of(black, "camera") if t >= 1.5 - 1e-9]
    # read noise only: 10 e- at the frame's gain (~78 e-/DN) rounds to zero almost everywhere
    assert all(img.mean() < 1.0 and img.max() <= 2 for img in after)
    thermal = [f.image for f, _, _ in of(black, "thermal")]
    assert all(np.all(img == img.max()) and img.max() > 0 for img in thermal)    # flat: no contrast left


def test_a_star_tracker_that_fails_answers_no_more(sensor_server):
    _, stars, events = fly(sensor_server, faulted(star_tracker_on=True, star_tracker={"mode": "fail", "start_s": 2.0}))
    good = [(t, q) for t, q, _ in stars if t < 2.0 - 1e-9]
    bad = [(t, q, why) for t, q, why in stars if t >= 2.0 - 1e-9]
    assert len(good) >= 3 and all(q is not None for _, q in good)
    assert len(bad) >= 4 and all(q is None and why == FAILED_REASON for _, q, why in bad)
    assert [e["sensor"] for e in fault_events(events)] == ["star_tracker"]


def test_a_stuck_lidar_repeats_its_last_good_frame_silently(sensor_server):
    frames, _, events = fly(sensor_server, faulted(lidar={"mode": "stuck", "start_s": 0.5, "end_s": 2.5}))
    lidar = of(frames, "lidar")                                  # at 0, 1, 2, 3, 4 s
    assert all(f is not None for f, _, _ in lidar)
    held = payload(lidar[0][0])
    assert payload(lidar[1][0]) == held and payload(lidar[2][0]) == held
    assert payload(lidar[3][0]) != held and payload(lidar[4][0]) != held     # the window ended at 2.5 s
    assert [f.t_s for f, _, _ in lidar] == pytest.approx([0.0, 1.0, 2.0, 3.0, 4.0])   # new time tags
    assert [(e["kind"], round(e["t_s"], 6)) for e in fault_events(events)] == [("fault", 1.0), ("fault_end", 3.0)]


def test_a_lidar_bias_moves_every_range_along_its_beam(sensor_server):
    clean = of(fly(sensor_server, small())[0], "lidar")
    biased = of(fly(sensor_server, faulted(lidar={"mode": "bias", "bias_m": 5.0, "start_s": 1.0}))[0], "lidar")
    assert payload(clean[0][0]) == payload(biased[0][0])                    # before the onset
    for (a, _, _), (b, _, _) in zip(clean[1:], biased[1:]):
        valid = np.isfinite(a.ranges_m)
        assert np.array_equal(valid, np.isfinite(b.ranges_m)) and valid.sum() > 900
        np.testing.assert_allclose(b.ranges_m[valid] - a.ranges_m[valid], 5.0, atol=1e-3)
        np.testing.assert_allclose(np.linalg.norm(b.points_m, axis=1) - np.linalg.norm(a.points_m, axis=1), 5.0,
                                   atol=1e-3)
        unit_a = a.points_m / np.linalg.norm(a.points_m, axis=1)[:, None]
        unit_b = b.points_m / np.linalg.norm(b.points_m, axis=1)[:, None]
        np.testing.assert_allclose(unit_a, unit_b, atol=1e-5)                # along the same beams
        assert b.fields["count"] == a.fields["count"]


def test_dropouts_are_drawn_from_the_run_seed_and_repeat_bit_for_bit(sensor_server):
    scene = faulted(star_tracker_on=True, lidar={"mode": "dropout", "dropout_probability": 0.5},
                    camera={"mode": "blind", "blind_level": "black", "start_s": 2.0},
                    star_tracker={"mode": "bias", "bias_arcsec": 600.0})
    a, b = fly(sensor_server, scene, seed=11), fly(sensor_server, scene, seed=11)
    assert digest(a) == digest(b)
    lost = [why for f, why, _ in of(a[0], "lidar") if f is None]
    assert lost and all(why == DROPOUT_REASON for why in lost)
    c = fly(sensor_server, scene, seed=12, seconds=8)
    assert digest(c) != digest(a)


def test_a_scene_file_with_a_fault_table_flies_it_and_a_capture_of_a_failed_sensor_is_refused(sensor_server, tmp_path):
    path = tmp_path / "lidar_off.toml"
    path.write_text(SCENE.read_text().replace("[sensors.lidar]\n", "[sensors.lidar.fault]\nmode = \"fail\"\n\n"
                                                                  "[sensors.lidar]\n", 1))
    scene = load_scene(path)
    assert scene.sensors.lidar.fault.mode == "fail" and scene.sensors.camera.fault.mode == "none"
    link = SensorLink(sensor_server, run_seed=3)
    try:
        plant = Plant(scene, link)
        plant.reset(3)
        with pytest.raises(PlantError, match="no lidar frame: sensor failed"):
            plant.capture("lidar")
        assert plant.capture("camera").image.shape == (128, 128)
    finally:
        link.close()


def test_the_health_monitor_finds_each_plant_fault_in_what_the_plant_delivers(sensor_server):
    """The truth side's faults, seen only through the measurements: the flight software's monitor
    names each one, and nothing on the healthy sensors."""
    from gnc_client.flight.navigation.sensor_health import SensorExpectation, SensorHealthMonitor

    s = small()
    scene = faulted(star_tracker_on=True, lidar={"mode": "fail"},
                    camera={"mode": "blind", "start_s": 1.5, "blind_level": "black"},
                    star_tracker={"mode": "stuck", "start_s": 2.0})
    frames, stars, plant_events = fly(sensor_server, scene, seconds=6)
    mon = SensorHealthMonitor({
        "camera": SensorExpectation(1.0 / s.sensors.camera.rate_hz, "imager", full_scale=2 ** s.sensors.camera.bits - 1),
        "thermal": SensorExpectation(1.0 / s.sensors.thermal.rate_hz, "imager"),
        "lidar": SensorExpectation(1.0 / s.sensors.lidar.rate_hz, "lidar", range_max_m=s.sensors.lidar.range_max_m),
        "star_tracker": SensorExpectation(1.0 / s.sensors.star_tracker.rate_hz, "attitude"),
    }, start_t_s=0.0)
    arrivals = sorted([(t, 0, name, f, why) for name, f, why, t in frames] + [(t, 1, "star_tracker", q, why)
                                                                              for t, q, why in stars],
                      key=lambda a: (a[0], a[1]))
    events = []
    for t, _, name, data, why in arrivals:
        if name == "star_tracker":
            events += mon.attitude(t, data, why)
        elif data is None:
            events += mon.dropout(name, t, why)
        elif name == "lidar":
            events += mon.lidar(t, data.ranges_m)
        else:
            events += mon.image(name, t, data.image)
    found = {(e["sensor"], e["mode"]) for e in events if e["kind"] == "sensor_fault"}
    assert found == {("lidar", "failed"), ("camera", "blind"), ("star_tracker", "stuck")}, events
    assert len([e for e in events if e["kind"] == "sensor_fault"]) == 3
    assert {e["sensor"] for e in plant_events if e["kind"] == "fault"} == {"lidar", "camera", "star_tracker"}


def test_the_vehicle_socket_does_not_tell_the_flight_software_about_a_fault(sensor_server):
    from gnc_client.truth.plant_server import PlantSession
    from gnc_client.vehicle_client import InProcessVehicle

    scene = faulted(lidar={"mode": "fail", "start_s": 1.0})
    session = PlantSession(scene, lambda run_seed: SensorLink(sensor_server, run_seed=run_seed))
    vehicle = InProcessVehicle(session)
    try:
        r = vehicle.reset(4)
        q = r["handover"]["attitude_wxyz"]
        steps = [vehicle.step(150.0, 1.0, attitude_wxyz=q) for _ in range(3)]
    finally:
        vehicle.close()
    assert all(e["kind"] not in ("fault", "fault_end") for m in steps for e in m.events)
    assert [e["kind"] for e in session.truth_events] == ["fault"]
    assert any(d["sensor"] == "lidar" and d["dropout"] == FAILED_REASON for m in steps for d in m.dropouts)


def fly_ticks(address, scene, seed=5, ticks=60):
    """A reset and ``ticks`` plant ticks on a low thrust (the lander sinks about 5 m/s); (frames,
    stars, events, [(t_s, true height)] from the reset on)."""
    link = SensorLink(address, run_seed=seed)
    try:
        plant = Plant(scene, link)
        r = plant.reset(seed)
        q = tuple(r["handover"]["attitude_wxyz"])
        heights = [(r["t_s"], plant.true_altitude_m())]
        frames, stars, events = list(r["frames"]), [], []
        for _ in range(ticks):
            m = plant.step(ActuatorCommand(150.0, q), scene.simulation.dt_s)
            frames += m.frames
            stars += m.star_tracker
            events += m.events
            heights.append((m.t_s, plant.true_altitude_m()))
        return frames, stars, events, heights
    finally:
        link.close()


def test_a_fault_by_height_starts_at_the_first_tick_at_or_below_it(sensor_server):
    """test_small starts about 300 m up and sinks: the Lidar fails from the first tick at or below
    a height a few metres down, whenever that falls; frames before it are served as usual."""
    _, _, _, clean_heights = fly_ticks(sensor_server, small(), ticks=1)
    start_m = clean_heights[0][1] - 12.0           # crossed after a couple of seconds of sinking
    frames, _, events, heights = fly_ticks(sensor_server, faulted(lidar={"mode": "fail", "start_altitude_m": start_m}))
    first = next(k for k, (_, h) in enumerate(heights) if h <= start_m)
    assert first > 5, heights[:10]                  # crossed in flight, not at the reset
    t_on, h_on = heights[first]
    assert heights[first - 1][1] > start_m >= h_on
    onsets = fault_events(events)
    assert len(onsets) == 1
    ev = onsets[0]
    assert (ev["kind"], ev["sensor"], ev["mode"], ev["start_altitude_m"]) == ("fault", "lidar", "fail", start_m)
    assert ev["t_s"] == pytest.approx(t_on) and ev["altitude_m"] == pytest.approx(h_on)
    lidar = of(frames, "lidar")
    before = [(f, why) for f, why, t in lidar if t < t_on - 1e-9]
    after = [(f, why) for f, why, t in lidar if t >= t_on - 1e-9]
    assert before and all(f is not None and why is None for f, why in before)
    assert after and all(f is None and why == FAILED_REASON for f, why in after)
    # the other sensors fly on untouched
    assert all(f is not None for f, _, _ in of(frames, "camera"))


def test_a_fault_by_height_ends_by_height_and_holds_from_the_gate_when_started_below(sensor_server):
    _, _, _, clean_heights = fly_ticks(sensor_server, small(), ticks=1)
    h0 = clean_heights[0][1]
    # started above the gate's height: the camera is black from the reset on, until 10 m lower
    scene = faulted(camera={"mode": "blind", "blind_level": "black", "start_altitude_m": h0 + 100.0,
                            "end_altitude_m": h0 - 10.0})
    frames, _, events, heights = fly_ticks(sensor_server, scene)
    t_end = next(t for t, h in heights if h <= h0 - 10.0)
    cam = of(frames, "camera")
    dark = [f.image for f, _, t in cam if t < t_end - 1e-9]
    lit = [f.image for f, _, t in cam if t >= t_end - 1e-9]
    assert dark and all(img.mean() < 1.0 for img in dark)
    assert lit and all(img.mean() > 5.0 and img.std() > 5 for img in lit)
    assert [(e["kind"], e["t_s"]) for e in fault_events(events)] == [("fault", 0.0), ("fault_end", pytest.approx(t_end))]
    # and the same faults fly bit for bit again
    again = fly_ticks(sensor_server, scene)
    assert digest(again[:3]) == digest((frames, [], events))
