"""The flight software's configuration is assembled from a scene once; after that no part of the
flight software sees the scene."""
from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import pytest

from gnc_client.flight.config import FlightConfig
from scenes.schema import SCENES_DIR, load_scene

ROOT = Path(__file__).resolve().parents[3]


def test_assemble_takes_the_sections_the_flight_software_flies_with():
    scene = load_scene(SCENES_DIR / "baghdad_sulcus.toml")
    cfg = FlightConfig.assemble(scene)
    assert cfg.dt_s == scene.simulation.dt_s
    assert cfg.lander is scene.lander and cfg.hda is scene.hda and cfg.navigation is scene.navigation
    assert cfg.approach_gate_m == tuple(scene.initial_state.position_m)
    assert cfg.controller.terminal_gate_altitude_m == scene.guidance.terminal_gate_altitude_m
    assert cfg.imu.rate_hz == scene.sensors.imu.rate_hz
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.dt_s = 1.0
    # nothing of the truth: the terrain, the dispersions, the initial-state draw
    names = {f.name for f in dataclasses.fields(FlightConfig)}
    assert not names & {"terrain", "initial_state", "seed", "requirements", "simulation"}


def test_the_per_tick_flight_software_does_not_read_the_scene():
    for name in ("software.py", "hda_cycle.py"):
        tree = ast.parse((ROOT / "gnc_client" / "flight" / name).read_text())
        imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        assert "scenes.schema" not in imported, name
        attrs = {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)}
        assert not attrs & {"scene", "initial_state", "simulation"}, (name, attrs & {"scene", "initial_state"})
