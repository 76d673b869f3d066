"""Offline calibration of the image-variance scale against hand-made cycles with known truth."""
from __future__ import annotations

import numpy as np

from gnc_client.report.hda_calibrate import best_scale, load_cycles, main, sweep


def cycle(path, rng):
    # 20 x 20 cells, the left quarter truly unsafe and rough in the image (variance ~0.02);
    # the rest smooth (variance ~0.001). A scale near 0.01 separates them.
    truth = np.zeros((20, 20), np.uint8)
    truth[:, :5] = 1
    var = np.where(truth > 0, 0.02, 0.001) * rng.uniform(0.8, 1.2, (20, 20))
    np.savez(path, camera_variance=var, camera_valid=np.ones((20, 20), bool),
             rock_density_camera=np.zeros((20, 20)), truth_hazard=truth, cell_m=np.asarray(1.0),
             origin_m=np.array([0.0, 0.0]), chosen_target_m=np.array([15.0, 10.0, 0.0]), t_s=np.asarray(1.0))


def test_sweep_finds_the_scale_that_separates_rough_from_smooth(tmp_path, capsys):
    rng = np.random.default_rng(0)
    run = tmp_path / "run"
    (run / "hazard").mkdir(parents=True)
    for k in range(3):
        cycle(run / "hazard" / f"hda_{k:03d}.npz", rng)
    cycles = load_cycles([run], "camera")
    assert len(cycles) == 3 and load_cycles([run], "thermal") == []
    rows = sweep(cycles, "camera", [1e-4, 0.01, 1.0])
    tiny, mid, huge = rows
    assert tiny["detection_rate"] == 1.0 and tiny["false_alarm_rate"] == 1.0   # everything looks rough
    assert huge["detection_rate"] == 0.0 and huge["false_alarm_rate"] == 0.0   # nothing does
    assert mid["detection_rate"] == 1.0 and mid["false_alarm_rate"] == 0.0
    assert best_scale(rows, 0.2)["scale"] == 0.01
    assert best_scale([{"scale": 1.0, "detection_rate": 0.5, "false_alarm_rate": 0.5}], 0.2) is None
    assert main([str(run)]) == 0 and '"best"' in capsys.readouterr().out
    assert main([str(run), "--sensor", "thermal"]) == 2
    assert main([str(tmp_path / "none")]) == 2


def test_relative_sweep_multiplies_each_frames_median(tmp_path, capsys):
    """The camera's default scale is a multiple of the frame's median variance: the same multiple
    separates rough from smooth in two frames whose overall contrast differs tenfold."""
    rng = np.random.default_rng(1)
    run = tmp_path / "run"
    (run / "hazard").mkdir(parents=True)
    for k, gain in enumerate((1.0, 0.1)):
        path = run / "hazard" / f"hda_{k:03d}.npz"
        cycle(path, rng)
        with np.load(path) as f:
            npz = dict(f)
        npz["camera_variance"] = npz["camera_variance"] * gain
        npz["info_camera_variance_frame_median"] = np.asarray(0.002 * gain)
        np.savez(path, **npz)
    cycles = load_cycles([run], "camera")
    (row,) = sweep(cycles, "camera", [5.0], relative=True)
    assert row["detection_rate"] == 1.0 and row["false_alarm_rate"] == 0.0
    (absolute,) = sweep(cycles, "camera", [0.01])
    assert absolute["detection_rate"] == 0.5   # the dim frame's rough cells fall under an absolute scale
    assert main([str(run)]) == 0
    out = capsys.readouterr().out
    assert '"field": "camera_variance_max_x_median"' in out
    assert main([str(run), "--absolute"]) == 0 and '"field": "camera_variance_max"' in capsys.readouterr().out


def test_fused_sweep_scores_the_decision_map(tmp_path):
    """--fused: the camera's flags join the Lidar's in the fused map. Lidar flags the left quarter;
    two more unsafe columns show only as camera roughness. The right scale adds them (and no false
    alarm), a tiny one flags everything, a huge one adds nothing."""
    run = tmp_path / "run"
    (run / "hazard").mkdir(parents=True)
    truth = np.zeros((20, 20), np.uint8)
    truth[:, :5] = 1
    truth[:, 15:17] = 1
    var = np.where(truth[:, :] & (np.arange(20) >= 15)[None, :], 0.02, 0.001)
    np.savez(run / "hazard" / "hda_000.npz", camera_variance=var, camera_valid=np.ones((20, 20), bool),
             rock_density_camera=np.zeros((20, 20)), truth_hazard=truth, cell_m=np.asarray(1.0),
             origin_m=np.array([0.0, 0.0]), chosen_target_m=np.array([10.0, 10.0, 0.0]), t_s=np.asarray(1.0),
             safety_lidar=np.where(np.arange(20)[None, :] < 5, 0.1, 0.95) * np.ones((20, 20)),
             lidar_valid=np.ones((20, 20), bool))
    cycles = load_cycles([run], "camera")
    tiny, right, huge = sweep(cycles, "camera", [1e-4, 0.01, 100.0], fused="as-placed", margin_m=0.0)
    assert right["detection_rate"] == 1.0 and right["false_alarm_rate"] == 0.0
    assert tiny["false_alarm_rate"] == 1.0
    assert huge["detection_rate"] == 5 / 7 and huge["false_alarm_rate"] == 0.0
    # A 1 m margin grows every flag by a cell either side: false alarms appear next to both regions.
    (grown,) = sweep(cycles, "camera", [0.01], fused="as-placed", margin_m=1.0)
    assert grown["detection_rate"] == 1.0 and grown["false_alarm_rate"] == 3 / 13
    # The navigation-frame placement needs the run's trajectory: without it no cycle is scored.
    (nav,) = sweep(cycles, "camera", [0.01], fused="nav")
    assert nav["detection_rate"] is None
    # A thermal map that flags the right half: left out, it no longer adds its false alarms.
    path = run / "hazard" / "hda_000.npz"
    with np.load(path) as f:
        npz = dict(f)
    npz["safety_thermal"] = np.where(np.arange(20)[None, :] >= 10, 0.1, 0.95) * np.ones((20, 20))
    npz["thermal_valid"] = np.ones((20, 20), bool)
    np.savez(path, **npz)
    cycles = load_cycles([run], "camera")
    (with_th,) = sweep(cycles, "camera", [0.01], fused="as-placed", margin_m=0.0)
    (without_th,) = sweep(cycles, "camera", [0.01], fused="as-placed", margin_m=0.0, without=("thermal",))
    assert with_th["false_alarm_rate"] == 8 / 13 and without_th["false_alarm_rate"] == 0.0
