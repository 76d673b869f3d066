"""Every numeric key of the small scene at the boundary values 0, -1, 1e12 and NaN: the scene is either
refused with a SceneError that names the key, or accepted and its terrain builds. Nothing crashes."""
from __future__ import annotations

import re
import warnings

import numpy as np
import pytest

from scenes.schema import SCENES_DIR, SceneError, SceneWarning, parse_scene
from sensor_server.terrain.levels import build_terrain

SMALL = SCENES_DIR / "test_small.toml"
BOUNDARY_VALUES = ("0", "-1", "1e12", "nan")
# `name = value` lines whose value is a plain number (arrays and strings are left alone).
NUMERIC_LINE = re.compile(r"^(?P<key>[A-Za-z_][A-Za-z0-9_]*)\s*=\s*(?P<value>[-+]?[0-9][0-9_.eE+-]*)\s*(#.*)?$")
SECTION_LINE = re.compile(r"^\[\[?(?P<name>[^\]]+)\]\]?\s*$")


def numeric_keys() -> list[tuple[int, str]]:
    """(line number, dotted key) for every numeric key of the small scene."""
    out, section = [], ""
    for n, line in enumerate(SMALL.read_text().splitlines()):
        m = SECTION_LINE.match(line.strip())
        if m:
            section = m["name"].strip()
            continue
        m = NUMERIC_LINE.match(line.strip())
        if m:
            out.append((n, f"{section}.{m['key']}" if section else m["key"]))
    return out


KEYS = numeric_keys()


def with_value(line_no: int, value: str) -> str:
    lines = SMALL.read_text().splitlines()
    key = lines[line_no].split("=", 1)[0]
    lines[line_no] = f"{key}= {value}"
    return "\n".join(lines) + "\n"


def test_the_small_scene_has_many_numeric_keys():
    assert len(KEYS) >= 50, KEYS
    assert any(k == "terrain.blocks.rock_area_fraction" for _, k in KEYS)


@pytest.mark.parametrize("value", BOUNDARY_VALUES)
def test_every_numeric_key_at_a_boundary_value_is_refused_by_name_or_works(value):
    accepted_terrain_keys = []
    for line_no, key in KEYS:
        text = with_value(line_no, value)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", SceneWarning)
                scene = parse_scene(text, "test_small.toml")
        except SceneError as exc:
            leaf = key.rsplit(".", 1)[-1]
            assert "test_small.toml" in str(exc) and leaf in str(exc), (key, value, str(exc))
            continue
        if key.startswith(("terrain", "plumes")):
            accepted_terrain_keys.append(key)
            # An accepted terrain recipe builds: any exception here is a crash a user would meet.
            try:
                terrain = build_terrain(scene)
            except SceneError as exc:  # a cross-level rule found only while building is still a clear refusal
                assert "test_small.toml" in str(exc), (key, value, str(exc))
                continue
            assert all(np.isfinite(level.height_m).all() for level in terrain.levels), (key, value)
    if value == "0":
        assert "terrain.blocks.rock_area_fraction" in accepted_terrain_keys


def test_zero_rock_fraction_gives_a_terrain_without_random_blocks():
    line_no = next(n for n, k in KEYS if k == "terrain.blocks.rock_area_fraction")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)
        scene = parse_scene(with_value(line_no, "0"), "test_small.toml")
    terrain = build_terrain(scene)
    assert len(terrain.blocks) == 0
