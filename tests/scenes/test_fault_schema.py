"""[sensors.<name>.fault]: absent, a scene loads as before; present, every key is checked at the
edge, and a key the mode ignores is refused, with the file, the key, the rule and the value."""
from __future__ import annotations

import warnings

import pytest

from scenes.schema import SCENES_DIR, FAULT_SENSORS, SceneError, SceneWarning, load_scene, parse_scene

SMALL = SCENES_DIR / "test_small.toml"


def with_fault(sensor: str, body: str) -> str:
    return SMALL.read_text() + f"\n[sensors.{sensor}.fault]\n{body}\n"


def parse(text: str):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)
        return parse_scene(text, "faults.toml")


#: shipped scenes that inject faults on purpose
FAULT_SCENES = ("baghdad_sulcus_faults",)


def test_shipped_scenes_have_no_fault_and_the_default_is_none():
    for path in sorted(SCENES_DIR.glob("*.toml")):
        if path.stem in FAULT_SCENES:
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SceneWarning)
            scene = load_scene(path)
        for name in FAULT_SENSORS:
            fault = getattr(scene.sensors, name).fault
            assert fault.mode == "none" and fault.end_s == 1e9, (path.name, name)
            assert fault.start_altitude_m is None and fault.end_altitude_m is None, (path.name, name)


def test_a_fault_table_is_read_into_the_sensor():
    s = parse(with_fault("lidar", 'mode = "bias"\nbias_m = -3.5\nstart_s = 12.0\nend_s = 40.0'))
    f = s.sensors.lidar.fault
    assert (f.mode, f.bias_m, f.start_s, f.end_s) == ("bias", -3.5, 12.0, 40.0)
    s = parse(with_fault("camera", 'mode = "BLIND"\nblind_level = "black"'))
    assert s.sensors.camera.fault.mode == "blind" and s.sensors.camera.fault.blind_level == "black"


BAD = [
    ("lidar", 'mode = "broken"', "sensors.lidar.fault.mode", "must be one of"),
    ("lidar", 'mode = "blind"', "sensors.lidar.fault.mode", "must be one of"),          # blind: imagers only
    ("camera", 'mode = "bias"', "sensors.camera.fault.mode", "must be one of"),
    ("camera", 'mode = "blind"\nblind_level = "grey"', "sensors.camera.fault.blind_level", "must be one of"),
    ("thermal", 'mode = "fail"\nbias_m = 2.0', "sensors.thermal.fault.bias_m", "is not a known key"),
    ("lidar", 'mode = "fail"\nstart_s = 10.0\nend_s = 5.0', "sensors.lidar.fault.end_s", "must be after"),
    ("lidar", 'mode = "dropout"', "sensors.lidar.fault.dropout_probability", "must be > 0 when mode = 'dropout'"),
    ("lidar", 'mode = "dropout"\ndropout_probability = 1.5', "sensors.lidar.fault.dropout_probability", "<= 1.0"),
    ("camera", 'mode = "fail"\ndropout_probability = 0.2', "sensors.camera.fault.dropout_probability",
     "applies only to mode 'dropout'"),
    ("lidar", 'mode = "bias"', "sensors.lidar.fault.bias_m", "must be nonzero when mode = 'bias'"),
    ("lidar", 'mode = "stuck"\nbias_m = 1.0', "sensors.lidar.fault.bias_m", "applies only to mode 'bias'"),
    ("lidar", 'mode = "bias"\nbias_m = 5000.0', "sensors.lidar.fault.bias_m", "<= 1000.0"),
    ("star_tracker", 'mode = "bias"\nbias_arcsec = nan', "sensors.star_tracker.fault.bias_arcsec", "must be finite"),
    ("star_tracker", 'mode = "fail"\nstart_s = "soon"', "sensors.star_tracker.fault.start_s", "must be a number"),
    ("camera", 'mode = "fail"\nstrat_s = 3.0', "sensors.camera.fault.strat_s", "did you mean 'start_s'"),
    ("lidar", 'mode = "fail"\nstart_s = 5.0\nstart_altitude_m = 1000.0', "sensors.lidar.fault.start_altitude_m",
     "exactly one of start_s and start_altitude_m may be given"),
    ("lidar", 'mode = "fail"\nstart_s = 0.0\nstart_altitude_m = 1000.0', "sensors.lidar.fault.start_altitude_m",
     "exactly one of start_s and start_altitude_m may be given"),
    ("camera", 'mode = "fail"\nend_s = 50.0\nend_altitude_m = 100.0', "sensors.camera.fault.end_altitude_m",
     "at most one of end_s and end_altitude_m may be given"),
    ("camera", 'mode = "fail"\nstart_altitude_m = 300.0\nend_altitude_m = 300.0', "sensors.camera.fault.end_altitude_m",
     "must be below sensors.camera.fault.start_altitude_m (300.0)"),
    ("lidar", 'mode = "fail"\nstart_altitude_m = -5.0', "sensors.lidar.fault.start_altitude_m", "must be >= 0.0"),
    ("star_tracker", 'mode = "fail"\nstart_altitude_m = "low"', "sensors.star_tracker.fault.start_altitude_m",
     "must be a number"),
    ("thermal", 'mode = "fail"\nstart_altitude_m = nan', "sensors.thermal.fault.start_altitude_m", "must be finite"),
]


@pytest.mark.parametrize("sensor,body,key,rule", BAD, ids=[f"{b[0]}:{b[1]}" for b in BAD])
def test_a_bad_fault_key_names_file_key_rule_and_value(sensor, body, key, rule):
    with pytest.raises(SceneError) as err:
        parse(with_fault(sensor, body))
    msg = str(err.value)
    assert msg.startswith("faults.toml: ") and f"key '{key}'" in msg and rule in msg and "got " in msg, msg


def test_a_fault_on_a_disabled_sensor_is_warned_about():
    with pytest.warns(SceneWarning, match="sensors.star_tracker.fault.mode.*disabled"):
        parse_scene(with_fault("star_tracker", 'mode = "fail"'), "faults.toml")


def test_a_fault_by_height_is_read_and_takes_no_time_window():
    s = parse(with_fault("lidar", 'mode = "fail"\nstart_altitude_m = 250.0'))
    f = s.sensors.lidar.fault
    assert (f.mode, f.start_altitude_m, f.end_altitude_m) == ("fail", 250.0, None)
    s = parse(with_fault("camera", 'mode = "blind"\nblind_level = "black"\nstart_altitude_m = 280\nend_altitude_m = 50'))
    f = s.sensors.camera.fault
    assert (f.start_altitude_m, f.end_altitude_m) == (280.0, 50.0)
    # a time start with a height end is legal: the Lidar off from 10 s until 100 m up
    s = parse(with_fault("lidar", 'mode = "fail"\nstart_s = 10.0\nend_altitude_m = 100.0'))
    assert (s.sensors.lidar.fault.start_s, s.sensors.lidar.fault.end_altitude_m) == (10.0, 100.0)


def test_the_fault_campaign_scene_loads_with_its_three_faults():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)
        s = load_scene("baghdad_sulcus_faults")
        default = load_scene("baghdad_sulcus")
    lidar, tracker, camera = s.sensors.lidar.fault, s.sensors.star_tracker.fault, s.sensors.camera.fault
    assert (lidar.mode, lidar.start_altitude_m, lidar.end_altitude_m) == ("fail", 1000.0, None)
    assert (tracker.mode, tracker.start_altitude_m) == ("fail", 500.0)
    assert s.sensors.star_tracker.enabled      # a tracker to lose
    assert (camera.mode, camera.blind_level, camera.start_altitude_m, camera.end_altitude_m) == (
        "blind", "black", 300.0, None)
    assert s.sensors.thermal.fault.mode == "none"
    # otherwise the default scene
    import dataclasses

    def no_faults(sensors):
        return dataclasses.replace(sensors, **{n: dataclasses.replace(getattr(sensors, n), fault=getattr(
            default.sensors, n).fault) for n in FAULT_SENSORS})

    assert no_faults(s.sensors) == default.sensors
    for section in ("site", "terrain", "illumination", "lander", "initial_state", "target", "guidance",
                    "navigation", "hda", "simulation"):
        assert getattr(s, section) == getattr(default, section), section
