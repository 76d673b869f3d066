"""The reference flight software flies the plant in this process and over the vehicle socket to a
child ``tigerstripe plant``: the two runs' records are the same bytes."""
from __future__ import annotations

import json
import re

import numpy as np

from gnc_client.run.wiring import TRUTH_LOG_NAME, run_landing
from gnc_client.truth.truth_log import TRUTH_COLUMNS, read_truth_log
from scenes.schema import SCENES_DIR

SCENE = SCENES_DIR / "test_small.toml"


def test_the_child_plant_over_its_socket_gives_the_same_trajectory_bytes(tmp_path):
    # The first 12 s of a test_small landing: the prior map, the pre-loop HDA, plans, every
    # sensor's frames, HDA cycles with gimballed captures; the run ends on its time limit.
    text = re.sub(r"(?m)^max_time_s\s*=.*$", "max_time_s = 12.0", SCENE.read_text())
    assert "max_time_s = 12.0" in text
    scene = tmp_path / "small_12s.toml"
    scene.write_text(text)
    runs = {}
    for name, child in (("in_process", False), ("socket", True)):
        out = tmp_path / name
        summary = run_landing(scene, seed=7, out_dir=out, progress=False, report=False, mcap=False,
                              plant_process=child)
        runs[name] = (summary, out)
    (s_in, out_in), (s_sock, out_sock) = runs["in_process"], runs["socket"]
    csv_in = (out_in / "trajectory.csv").read_bytes()
    assert csv_in == (out_sock / "trajectory.csv").read_bytes()
    ticks = csv_in.count(b"\n") - 1                     # one row per 0.1 s tick after the header
    assert 120 <= ticks <= 121
    # the truth at full precision: the reset's row, then one per tick
    truth_in = read_truth_log(out_in / TRUTH_LOG_NAME)
    assert (out_in / TRUTH_LOG_NAME).read_bytes() == (out_sock / TRUTH_LOG_NAME).read_bytes()
    assert truth_in.shape == (ticks + 1, len(TRUTH_COLUMNS)) and truth_in[0, 0] == 0.0
    assert truth_in[-1, 0] == s_in["sim_time_s"] and np.all(np.diff(truth_in[:, 3]) < 0)   # descending
    for key in ("touchdown_position_m", "nav_position_error_at_touchdown_m", "replans", "retargets",
                "nav_updates", "map_fixes", "failure_reason", "distance_to_nominal_m"):
        assert s_in[key] == s_sock[key], key
    assert s_in["failure_reason"].startswith("timeout")
    # the child plant served every sensor, HDA capture and the prior map over its socket
    events = [json.loads(line) for line in (out_sock / "events.jsonl").read_text().splitlines()]
    kinds = {e["kind"] for e in events}
    assert {"prior_map", "hda", "plan"} <= kinds
    assert s_sock["nav_updates"]["camera"]["accepted"] > 0
    assert "plant (socket)" in s_sock["block_wall_s"] and "sensor.camera" in s_in["block_wall_s"]
