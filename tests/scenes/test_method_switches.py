"""The switches that change the GN&C's method are scene keys: [hda] plane_fit and reach_shrink,
[guidance] cutoff_altitude_m, [navigation] dem_fix. Absent, a scene reads the defaults that fly as
before; a bad value is refused with the file, the key, the rule and the value."""
from __future__ import annotations

import warnings

import pytest

from scenes.schema import SCENES_DIR, SceneError, SceneWarning, load_scene, parse_scene

SMALL = SCENES_DIR / "test_small.toml"
# scenes written for the new keys; every other shipped scene predates them
NEW_SCENES = ("paper_baseline", "baghdad_sulcus_faults")


def parse(text: str):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)
        return parse_scene(text, "switches.toml")


def with_keys(section: str, body: str) -> str:
    """test_small with ``body`` added to its ``[section]`` table (the table added when it has none)."""
    lines = SMALL.read_text().splitlines()
    header = f"[{section}]"
    if header not in (line.strip() for line in lines):
        return "\n".join(lines + [header, body]) + "\n"
    at = [line.strip() for line in lines].index(header) + 1
    return "\n".join(lines[:at] + [body] + lines[at:]) + "\n"


def load(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)
        return load_scene(path)


def test_scenes_without_the_keys_read_todays_methods():
    for path in sorted(SCENES_DIR.glob("*.toml")):
        if path.stem in NEW_SCENES:
            continue
        s = load(path)
        assert s.hda.plane_fit == "lstsq", path.name
        assert s.hda.reach_shrink == 1.0, path.name
        assert s.guidance.cutoff_altitude_m == 0.0, path.name
        assert s.navigation.dem_fix is True, path.name


def test_the_keys_are_read():
    s = parse(with_keys("hda", 'plane_fit = "LMedS"\nreach_shrink = 0.5'))
    assert (s.hda.plane_fit, s.hda.reach_shrink) == ("lmeds", 0.5)
    s = parse(with_keys("guidance", "cutoff_altitude_m = 10.0"))
    assert s.guidance.cutoff_altitude_m == 10.0
    s = parse(with_keys("navigation", "dem_fix = false"))
    assert s.navigation.dem_fix is False


BAD = [
    ("hda", 'plane_fit = "ransac"', "hda.plane_fit", "must be one of ['lstsq', 'lmeds']"),
    ("hda", "plane_fit = 1", "hda.plane_fit", "must be a string"),
    ("hda", "reach_shrink = 0.0", "hda.reach_shrink", "must be > 0.0"),
    ("hda", "reach_shrink = 1.5", "hda.reach_shrink", "must be <= 1.0"),
    ("hda", "reach_shrink = nan", "hda.reach_shrink", "must be finite"),
    ("guidance", "cutoff_altitude_m = -1.0", "guidance.cutoff_altitude_m", "must be >= 0.0"),
    ("guidance", "cutoff_altitude_m = 20.0", "guidance.cutoff_altitude_m",
     "must not exceed guidance.terminal_gate_altitude_m"),
    ("navigation", 'dem_fix = "off"', "navigation.dem_fix", "must be true or false"),
    ("navigation", "dem_fixes = false", "navigation.dem_fixes", "did you mean 'dem_fix'"),
]


@pytest.mark.parametrize("section,body,key,rule", BAD, ids=[b[1] for b in BAD])
def test_a_bad_switch_names_file_key_rule_and_value(section, body, key, rule):
    with pytest.raises(SceneError) as err:
        parse(with_keys(section, body))
    msg = str(err.value)
    assert msg.startswith("switches.toml: ") and f"key '{key}'" in msg and rule in msg and "got " in msg, msg


def test_paper_baseline_flies_the_papers_configuration():
    s = load("paper_baseline")
    default = load("baghdad_sulcus")
    assert s.scene.name == "paper_baseline"
    # relative EKF-SLAM on the cameras, the Lidar and the IMU
    nav = s.navigation
    assert nav.mode == "slam" and nav.use_camera and nav.use_thermal and nav.use_lidar
    assert s.sensors.camera.enabled and s.sensors.thermal.enabled and s.sensors.lidar.enabled
    # no orbital map (so no map-relative and no Lidar-to-DEM fixes), no star tracker
    assert nav.map_relative is False and nav.dem_fix is False
    assert s.sensors.star_tracker.enabled is False
    # LMedS, the engine cut at the terminal gate
    assert s.hda.plane_fit == "lmeds"
    assert s.guidance.cutoff_altitude_m == s.guidance.terminal_gate_altitude_m > 0.0
    # the default site otherwise: same terrain, sun, vehicle, gate and seed
    for section in ("site", "terrain", "illumination", "lander", "initial_state", "target", "requirements",
                    "plumes", "simulation"):
        assert getattr(s, section) == getattr(default, section), section
    assert s.seed == default.seed
