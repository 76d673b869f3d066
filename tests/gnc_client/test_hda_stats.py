"""HDA scoring over run directories, against hand-counted cells."""
from __future__ import annotations

import json

import numpy as np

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
