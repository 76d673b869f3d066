"""Acceptance on the small scenes: a hazard planted on the nominal target makes the HDA
retarget, and the lander lands safely elsewhere (real server, real loop, real solvers)."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from gnc_client.run.wiring import run_landing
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
    # Every retarget anchors its site to the terrain ([hda] anchor_site): the target then moves
    # only with the navigation's corrections (site_shift_*), and the lander lands on the ground
    # the last map chose, not on the scene point it had when that map was made.
    anchors = [e for e in events if e["kind"] == "site_anchor"]
    assert {e["t_s"] for e in retargets} <= {e["t_s"] for e in anchors}
    rows = list(csv.DictReader((tmp_path / "trajectory.csv").open()))
    t = np.array([float(r["t_s"]) for r in rows])
    col = lambda *names: np.array([[float(r[n]) for n in names] for r in rows])  # noqa: E731
    frame = col("target_x_m", "target_y_m") - col("site_shift_x_m", "site_shift_y_m")
    # (trajectory.csv keeps 6 significant digits: 1 mm to 1 cm here; a retarget moves >= 0.5 m)
    moved = np.flatnonzero(np.any(np.abs(np.diff(frame, axis=0)) > 0.05, axis=1))
    assert set(np.round(t[moved + 1], 6)) <= {round(e["t_s"], 6) for e in anchors}
    err = col("est_x_m", "est_y_m") - col("x_m", "y_m")
    last = anchors[-1]
    err_then = np.array([np.interp(last["t_s"], t, err[:, k]) for k in (0, 1)])
    true_site = np.asarray(last["site_m"][:2]) - err_then
    miss_m = float(np.hypot(*(td - true_site)))
    fixed_point_miss_m = float(np.hypot(*(err[-1] - err_then)))
    assert miss_m < 2.0, (miss_m, fixed_point_miss_m)
    assert summary["touchdown_from_chosen_ground_m"] == pytest.approx(miss_m, abs=0.05)
