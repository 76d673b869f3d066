"""HDA scoring over run directories, against hand-counted cells."""
from __future__ import annotations

import json

import numpy as np
import pytest

from gnc_client.report.hda_stats import cycle_scores, hda_statistics, main


def synthetic_cycle(path, chosen=(5.0, 5.0)):
    safety = np.full((10, 10), 0.9)
    truth = np.zeros((10, 10), np.uint8)
    truth[0, :4] = 1           # 4 unsafe cells, 3 flagged
    safety[0, :3] = 0.2
    safety[5, 5:7] = 0.3       # 2 false alarms
    safety[9, 9] = np.nan      # unseen
    # The Lidar alone saw the top half and flagged all 4 unsafe cells there, plus 1 false alarm.
    lidar = np.full((10, 10), 0.9)
    lidar[0, :4] = 0.1
    lidar[2, 2] = 0.3
    lidar_valid = np.zeros((10, 10), bool)
    lidar_valid[:5] = True
    np.savez(path, safety=safety, safety_valid=np.isfinite(safety), truth_hazard=truth, cell_m=np.asarray(1.0),
             origin_m=np.array([0.0, 0.0]), chosen_target_m=np.array([*chosen, 0.0]), t_s=np.asarray(3.0),
             safety_lidar=lidar, lidar_valid=lidar_valid)


def misplaced_cycle(path):
    """A cycle at t = 10 s whose map was made 2 m east of the truth (navigation error +2 m in x):
    the map's flags on row 0, columns 2..5 sit on truth cells 0..3."""
    safety = np.full((10, 10), 0.9)
    safety[0, 2:6] = 0.2
    truth = np.zeros((10, 10), np.uint8)
    truth[0, :4] = 1
    np.savez(path, safety=safety, safety_valid=np.ones((10, 10), bool), truth_hazard=truth,
             cell_m=np.asarray(1.0), origin_m=np.array([0.0, 0.0]), chosen_target_m=np.array([5.0, 5.0, 0.0]),
             t_s=np.asarray(10.0), lidar_valid=np.ones((10, 10), bool), safety_lidar=safety)


def test_counts_and_rates(tmp_path):
    run = tmp_path / "run"
    (run / "hazard").mkdir(parents=True)
    synthetic_cycle(run / "hazard" / "hda_000.npz")
    synthetic_cycle(run / "hazard" / "hda_001.npz", chosen=(1.5, 0.5))  # chosen on an unsafe cell
    (run / "events.jsonl").write_text("\n".join(json.dumps({"kind": "hda", "cycle_time_s": 0.01, "altitude_m": a})
                                                for a in (450.0, 50.0)) + "\n")
    with np.load(run / "hazard" / "hda_000.npz") as f:
        sc = cycle_scores({k: f[k] for k in f.files}, radius_m=50.0)
    assert (sc["tp"], sc["fn"], sc["fp"], sc["tn"]) == (3, 1, 2, 93)
    assert sc["chosen_unsafe"] is False
    st = hda_statistics([run], radius_m=50.0)
    assert st["detection_rate"] == 0.75 and abs(st["false_alarm_rate"] - 4 / 190) < 1e-12
    assert st["cycles_with_unsafe_chosen_site"] == 1
    assert st["by_altitude_m"]["300-600"]["cycles"] == 1 and st["by_altitude_m"]["0-100"]["cycles"] == 1
    # Per sensor, over the cells that sensor saw: the Lidar found all 4, with 1 false alarm in 46.
    lid = st["by_sensor"]["lidar"]
    assert lid["detection_rate"] == 1.0 and lid["unsafe_cells"] == 8 and lid["safe_cells"] == 92
    assert abs(lid["false_alarm_rate"] - 2 / 92) < 1e-12
    assert lid["by_altitude_m"]["0-100"]["cycles"] == 1
    assert st["by_sensor"]["camera"]["cycles"] == 0          # no camera map saved in these cycles
    # A small radius keeps only the cells near the chosen site.
    with np.load(run / "hazard" / "hda_000.npz") as f:
        near = cycle_scores({k: f[k] for k in f.files}, radius_m=1.0)
    assert near["tp"] + near["fn"] == 0 and near["fp"] == 1  # only the cell centred 0.7 m away
    assert main([str(tmp_path / "nothing-here")]) == 2


def test_views_final_cycle_lidar_cells_and_navigation_placement(tmp_path):
    """The final-cycle, Lidar-assessed and placement-corrected views count what they say."""
    run = tmp_path / "run"
    (run / "hazard").mkdir(parents=True)
    synthetic_cycle(run / "hazard" / "hda_000.npz")
    # second cycle: the map was made 2 m east of the truth (navigation error +2 m in x), so the
    # map's flags on row 0, columns 2..5 sit on truth cells 0..3
    misplaced_cycle(run / "hazard" / "hda_001.npz")
    (run / "trajectory.csv").write_text("t_s,x_m,y_m,est_x_m,est_y_m\n0.0,0,0,2.0,0\n20.0,0,0,2.0,0\n")
    st = hda_statistics([run], radius_m=50.0)
    v = st["views"]
    assert v["final_cycle"]["cycles"] == 1
    assert v["final_cycle"]["detection_rate"] == 0.5              # as placed: cells 2, 3 of 0..3
    assert v["placement_corrected"]["cycles"] == 2
    with np.load(run / "hazard" / "hda_001.npz") as f:
        moved = cycle_scores({k: f[k] for k in f.files}, 50.0, nav_error_xy_m=[2.0, 0.0])
    assert (moved["tp"], moved["fn"], moved["fp"]) == (4, 0, 0)
    # Lidar-assessed: the first cycle's Lidar saw only the top half (50 cells)
    with np.load(run / "hazard" / "hda_000.npz") as f:
        lid = cycle_scores({k: f[k] for k in f.files}, 50.0, lidar_assessed=True)
    assert lid["tp"] + lid["fn"] + lid["fp"] + lid["tn"] == 50
    assert v["lidar_assessed"]["cycles"] == 2


@pytest.mark.parametrize("anchored", [True, False])
def test_as_flown_view_carries_the_map_with_an_anchored_site(tmp_path, anchored):
    """A map made 2 m east of the truth; a fix then takes the error out before touchdown. A site
    held relative to the terrain moved 2 m west with that fix, so the lander lands on the ground
    the map judged (all 4 hazard cells flagged as flown); a site flown as a fixed scene point
    lands 2 m off it, and the as-flown view scores the map as placed (2 of 4)."""
    run = tmp_path / "run"
    (run / "hazard").mkdir(parents=True)
    misplaced_cycle(run / "hazard" / "hda_000.npz")
    shift = -2.0 if anchored else 0.0
    (run / "trajectory.csv").write_text(
        "t_s,x_m,y_m,est_x_m,est_y_m,site_shift_x_m,site_shift_y_m\n"
        f"0.0,0,0,2.0,0,0,0\n10.0,0,0,2.0,0,0,0\n20.0,0,0,0.0,0,{shift},0\n")
    v = hda_statistics([run], radius_m=50.0)["views"]
    assert v["lidar_assessed"]["detection_rate"] == 0.5
    assert v["lidar_assessed_placement_corrected"]["detection_rate"] == 1.0
    assert v["lidar_assessed_as_flown"]["detection_rate"] == (1.0 if anchored else 0.5)


def test_registration_needs_slopes_and_enough_cells():
    from gnc_client.report.hda_stats import registration_shift_cells

    rng = np.random.default_rng(1)
    s = rng.uniform(0, 0.3, (30, 30))
    npz = {"slope_rad": s, "truth_slope_rad": s, "lidar_valid": np.ones((30, 30), bool)}
    assert registration_shift_cells(npz) == (0, 0)
    assert registration_shift_cells({**npz, "lidar_valid": np.zeros((30, 30), bool)}) is None
    assert registration_shift_cells({"slope_rad": s, "lidar_valid": npz["lidar_valid"]}) is None
    with pytest.raises(ValueError, match="max_shift_cells"):
        registration_shift_cells(npz, -1)


def test_registered_view_recovers_a_misplaced_map(tmp_path):
    """A 20 x 20 cycle whose map sits 2 cells east of the truth (slope and flags alike): the
    registered view finds the shift from the slopes and counts all 4 unsafe cells as flagged,
    where as placed only 2 of them are."""
    run = tmp_path / "run"
    (run / "hazard").mkdir(parents=True)
    rng = np.random.default_rng(3)
    truth_slope = rng.uniform(0.0, 0.3, (20, 20))
    slope = np.roll(truth_slope, 2, axis=1)
    truth = np.zeros((20, 20), np.uint8)
    truth[5, 4:8] = 1
    safety = np.full((20, 20), 0.9)
    safety[5, 6:10] = 0.2
    np.savez(run / "hazard" / "hda_000.npz", safety=safety, safety_valid=np.ones((20, 20), bool), truth_hazard=truth,
             cell_m=np.asarray(1.0), origin_m=np.array([0.0, 0.0]), chosen_target_m=np.array([10.0, 10.0, 0.0]),
             t_s=np.asarray(1.0), lidar_valid=np.ones((20, 20), bool), safety_lidar=safety, slope_rad=slope,
             truth_slope_rad=truth_slope)
    v = hda_statistics([run], radius_m=50.0)["views"]
    assert v["lidar_assessed"]["detection_rate"] == 0.5
    reg = v["lidar_assessed_registered"]
    assert reg["cycles"] == 1 and reg["detection_rate"] == 1.0 and reg["false_alarm_rate"] == 0.0
    with pytest.raises(ValueError, match="not both"):
        cycle_scores({}, 50.0, nav_error_xy_m=[0.0, 0.0], truth_shift_cells=(0, 0))
