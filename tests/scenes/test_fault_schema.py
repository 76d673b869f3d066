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


def test_shipped_scenes_have_no_fault_and_the_default_is_none():
    for path in sorted(SCENES_DIR.glob("*.toml")):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SceneWarning)
            scene = load_scene(path)
        for name in FAULT_SENSORS:
            fault = getattr(scene.sensors, name).fault
            assert fault.mode == "none" and fault.end_s == 1e9, (path.name, name)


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
