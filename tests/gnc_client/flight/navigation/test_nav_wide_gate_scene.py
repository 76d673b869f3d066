"""The wide-gate scene family: the default scene with a wider gate and a poorer initial estimate."""
import dataclasses
import warnings
from pathlib import Path

import numpy as np

from scenes.schema import SceneWarning, load_scene

SCENES = Path(__file__).resolve().parents[4] / "scenes"


def _load(name):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)
        return load_scene(SCENES / name)


def test_wide_gate_is_the_default_scene_but_for_its_dispersions():
    default, wide = _load("baghdad_sulcus.toml"), _load("baghdad_sulcus_wide_gate.toml")
    d, w = default.initial_state, wide.initial_state
    # several times the default's gate dispersion, and a poorer initial estimate
    assert np.all(np.asarray(w.position_sigma_m) >= 3.0 * np.asarray(d.position_sigma_m))
    assert np.all(np.asarray(w.velocity_sigma_m_per_s) >= 3.0 * np.asarray(d.velocity_sigma_m_per_s))
    assert w.navigation_position_sigma_m >= 2.5 * d.navigation_position_sigma_m
    assert w.navigation_velocity_sigma_m_per_s >= 3.0 * d.navigation_velocity_sigma_m_per_s
    # the nominal gate, the site, terrain, sensors and maps are the default's
    assert w.position_m == d.position_m and w.velocity_m_per_s == d.velocity_m_per_s
    for section in ("body", "site", "terrain", "illumination", "lander", "sensors", "target", "requirements",
                    "guidance", "navigation", "hda", "simulation"):
        assert getattr(wide, section) == getattr(default, section), section
    assert dataclasses.replace(wide.initial_state, position_sigma_m=d.position_sigma_m,
                               velocity_sigma_m_per_s=d.velocity_sigma_m_per_s,
                               navigation_position_sigma_m=d.navigation_position_sigma_m,
                               navigation_velocity_sigma_m_per_s=d.navigation_velocity_sigma_m_per_s) == d
    assert wide.seed != default.seed            # its own campaign seeds
