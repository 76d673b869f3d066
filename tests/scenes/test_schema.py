"""Scene validation: good scenes load, every kind of bad input names file, key, rule, value."""
from __future__ import annotations

import re
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from scenes.schema import DEFAULT_SCENE, SCENES_DIR, SceneError, SceneWarning, describe_keys, load_scene, parse_scene

SMALL = SCENES_DIR / "test_small.toml"


def small_text() -> str:
    return SMALL.read_text()


def test_shipped_scenes_load():
    for path in sorted(SCENES_DIR.glob("*.toml")):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SceneWarning)
            scene = load_scene(path)
        assert scene.scene.name == path.stem
        # the seed is the file's own value (the schema would accept a missing one as a default)
        assert f"seed = {scene.seed}" in path.read_text()
        assert len(scene.terrain.levels) >= 1


def test_default_scene_meets_the_brief():
    s = load_scene(DEFAULT_SCENE)
    coarse, fine = s.terrain.levels[0], s.terrain.levels[-1]
    assert coarse.extent_m >= 8000.0
    assert fine.spacing_m <= 0.25
    assert s.requirements.landing_radius_m == 50.0
    assert s.body.name == "enceladus"
    assert abs(s.body_constants.surface_gravity_m_per_s2 - 0.1136) < 1e-4


def _replace(text: str, old: str, new: str) -> str:
    assert old in text, f"fixture text {old!r} missing from test_small.toml"
    return text.replace(old, new, 1)


BAD_CASES = [
    # (id, edit, expected key, expected rule fragment)
    ("unknown key typo", lambda t: _replace(t, "hurst = 0.75", "hurts = 0.75"), "terrain.hurts", "did you mean 'hurst'"),
    ("wrong type", lambda t: _replace(t, "hurst = 0.75", 'hurst = "rough"'), "terrain.hurst", "must be a number"),
    ("out of range", lambda t: _replace(t, "hurst = 0.75", "hurst = 1.5"), "terrain.hurst", "must be <= 1.0"),
    ("missing required", lambda t: _replace(t, "isp_s = 300.0\n", ""), "lander.isp_s", "is required"),
    ("bad choice", lambda t: _replace(t, 'base = "canyon"', 'base = "volcano"'), "terrain.base", "must be one of"),
    ("wrong vector length", lambda t: _replace(t, "position_m = [5.0, 10.0]", "position_m = [5.0, 10.0, 1.0]"), "target.position_m", "exactly 2 elements"),
    ("dry above wet", lambda t: _replace(t, "dry_mass_kg = 1100.0", "dry_mass_kg = 1400.0"), "lander.dry_mass_kg", "must be below lander.wet_mass_kg"),
    ("thrust min above max", lambda t: _replace(t, "thrust_min_N = 110.0", "thrust_min_N = 1300.0"), "lander.thrust_min_N", "must be below lander.thrust_max_N"),
    ("nan value", lambda t: _replace(t, "sun_elevation_deg = 20.0", "sun_elevation_deg = nan"), "illumination.sun_elevation_deg", "must be finite"),
    ("integer expected", lambda t: _replace(t, "erosion_iterations = 10", "erosion_iterations = 10.5"), "terrain.erosion_iterations", "must be an integer"),
    ("bool is not a number", lambda t: _replace(t, "seed = 7", "seed = true"), "scene.seed", "must be an integer"),
    ("level not power of two", lambda t: _replace(t, "extent_m = 256.0\nspacing_m = 1.0", "extent_m = 250.0\nspacing_m = 1.0"), "terrain.levels[1].extent_m", "power of two"),
    ("level outside coarser", lambda t: _replace(t, "extent_m = 64.0\nspacing_m = 0.25\ncentre_m = [0.0, 0.0]", "extent_m = 64.0\nspacing_m = 0.25\ncentre_m = [120.0, 0.0]"), "terrain.levels[2].extent_m", "inside"),
    ("target off the fine level", lambda t: _replace(t, "position_m = [5.0, 10.0]", "position_m = [500.0, 10.0]"), "target.position_m", "finest level"),
    ("section not a table", lambda t: "guidance = 3\n" + t, "guidance", "must be a table"),
    ("band inverted", lambda t: t + "\n", None, None),  # placeholder replaced below
]
BAD_CASES[-1] = (
    "thermal band inverted",
    lambda t: _replace(t, "[sensors.thermal]\n", "[sensors.thermal]\nband_min_um = 30.0\n"),
    "sensors.thermal.band_min_um",
    "must be below band_max_um",
)


@pytest.mark.parametrize("case", BAD_CASES, ids=[c[0] for c in BAD_CASES])
def test_bad_scene_errors_name_file_key_rule_value(case, tmp_path):
    _, edit, key, rule = case
    path = tmp_path / "bad.toml"
    path.write_text(edit(small_text()))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)
        with pytest.raises(SceneError) as info:
            load_scene(path)
    msg = str(info.value)
    assert str(path.resolve()) in msg
    assert f"'{key}'" in msg
    assert rule in msg
    assert "got" in msg
    assert isinstance(info.value, ValueError)


def test_not_toml_and_missing_file(tmp_path):
    bad = tmp_path / "broken.toml"
    bad.write_text("[scene\nname = 1")
    with pytest.raises(SceneError, match=r"broken\.toml: not valid TOML"):
        load_scene(bad)
    with pytest.raises(SceneError, match="not found"):
        load_scene(tmp_path / "absent.toml")


def test_a_bare_name_picks_the_shipped_scene_from_any_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for given in ("test_small", "test_small.toml"):
        scene = load_scene(given)
        assert Path(scene.source_path) == SMALL.resolve()
        assert scene.source_label == "test_small.toml"
    # A file here wins over the shipped scene of the same name.
    (tmp_path / "test_small.toml").write_text(_replace(small_text(), 'name = "test_small"', 'name = "mine"'))
    assert load_scene("test_small.toml").scene.name == "mine"
    assert load_scene("test_small").scene.name == "test_small"   # no file named exactly that here
    # No match: the error names what was given and lists every shipped scene.
    with pytest.raises(SceneError, match="no_such_site: scene file not found") as info:
        load_scene("no_such_site")
    for f in SCENES_DIR.glob("*.toml"):
        assert f.stem in str(info.value)
    # A path with a directory part never falls back to the shipped scenes.
    with pytest.raises(SceneError, match="not found"):
        load_scene(Path("elsewhere") / "test_small.toml")


def test_recommended_range_warns_but_loads():
    text = _replace(small_text(), "hurst = 0.75", "hurst = 0.3")
    with pytest.warns(SceneWarning, match=r"'terrain.hurst'.*recommended range"):
        scene = parse_scene(text, "x.toml")
    assert scene.terrain.hurst == 0.3


def test_integers_accepted_for_floats():
    scene = parse_scene(_replace(small_text(), "sun_elevation_deg = 20.0", "sun_elevation_deg = 20"), "x.toml")
    assert isinstance(scene.illumination.sun_elevation_deg, float)


def test_scene_is_frozen():
    scene = load_scene(SMALL)
    with pytest.raises(AttributeError):
        scene.lander.dry_mass_kg = 1.0  # type: ignore[misc]


def test_every_key_carries_a_unit_or_is_dimensionless():
    unit = re.compile(r"_(m|s|deg|K|kg|N|per_km2|hz|px|um|W|e|e_per_s|m_per_s|W_per_m2|m_per_s2|rad_per_s|mrad|arcsec|ppm)$|_per_sqrt_hz$")
    dimensionless = {
        "name", "seed", "description", "base", "hurst", "erosion_iterations", "erosion_rate", "path", "law",
        "rock_area_fraction", "thrust_scale_sigma", "dispersion", "power_exponent", "height_ratio", "planted", "snow_albedo", "ice_albedo",
        "block_albedo", "albedo_noise", "upper_flank_fraction", "floor_ridge_count", "dome_count", "levels",
        "enabled", "auto_exposure", "quantum_efficiency", "bits", "supersample", "shadows", "emissivity",
        "mode", "subrays", "return_mode", "dropout_probability", "intervals", "discretization", "detector",
        "max_landmarks", "use_camera", "use_thermal", "use_lidar", "lidar_landmarks", "map_relative", "map_cells",
        "dem_fix_bootstrap_draws", "anchor_site", "dem_fix", "plane_fit", "reach_shrink",
        "retarget_margin", "fissure_contrast", "solar_heating", "scan_dither_max", "camera_variance_max",
        "camera_variance_max_x_median",
        "thermal_variance_max", "plan_thrust_max_fraction", "fill_light_fraction", "mount", "shadow_map_px",
        "fault", "blind_level", "site_preference",
    }
    for line in describe_keys():
        key = line.split(":")[0].split(".")[-1].replace("[]", "")
        assert key in dimensionless or unit.search(key), f"key {key!r} has no unit suffix"


def test_cli_error_has_no_traceback(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(_replace(small_text(), "hurst = 0.75", "hurts = 0.75"))
    proc = subprocess.run([sys.executable, "-m", "tigerstripe.cli", "terrain", str(path), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert "terrain.hurts" in proc.stderr


def test_hda_variance_scales_default_to_the_hazard_block_defaults():
    from gnc_client.flight.hazard import HdaParams
    from scenes.schema import Hda
    assert Hda().camera_variance_max == HdaParams().camera_variance_max
    assert Hda().thermal_variance_max == HdaParams().thermal_variance_max
