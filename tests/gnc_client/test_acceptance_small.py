"""Acceptance on the small scenes: a hazard planted on the nominal target makes the HDA
retarget, and the lander lands safely elsewhere (real server, real loop, real solvers)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from gnc_client.loop import run_landing
from scenes.schema import SCENES_DIR, load_scene

SCENE = SCENES_DIR / "hazard_at_target.toml"


@pytest.mark.slow
def test_hazard_at_target_retargets_and_lands_safely(tmp_path):
    summary = run_landing(SCENE, out_dir=tmp_path, progress=False, report=False)
    assert summary["landed"] is True
    assert summary["retargets"] >= 1
    # the run summary tells which sources corrected the filter, and how often the gate refused them
    upd = summary["nav_updates"]
    assert upd["camera"]["accepted"] > 0 and upd["velocity"]["accepted"] > 0
    assert all(set(c) == {"accepted", "rejected"} for c in upd.values())
    assert summary["touchdown_on_hazard"] is False
    # The planted block (5 m across) sits on the nominal site: the lander must be off it.
    planted = load_scene(SCENE).terrain.blocks.planted[0]
    td = np.asarray(summary["touchdown_position_m"][:2])
    assert np.hypot(*(td - np.asarray(planted.position_m))) > planted.diameter_m / 2 + 2.0
    assert summary["success"] is True, summary["failure_reason"]
    events = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    retargets = [e for e in events if e["kind"] == "retarget"]
    assert retargets and all(e["reason"] for e in retargets)
