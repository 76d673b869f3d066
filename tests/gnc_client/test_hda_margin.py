"""Margin sweep of recorded HDA cycles: counts against a dilation done here, bands, CLI."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.ndimage import binary_dilation

from gnc_client.report.hda_margin import main, margin_sweep, smallest_meeting

CELL = 0.5


def block_cycle(path, chosen=(1.0, 1.0)):
    """A 4 x 4-cell unsafe block whose Lidar map flags only its inner 2 x 2 cells."""
    truth = np.zeros((20, 20), np.uint8)
    truth[8:12, 8:12] = 1
    lidar = np.full((20, 20), 0.9)
    lidar[9:11, 9:11] = 0.1
    slope = np.radians(np.random.default_rng(0).uniform(0.0, 20.0, (20, 20)))   # measured = truth: shift (0, 0)
    np.savez(path, safety_lidar=lidar, lidar_valid=np.ones((20, 20), bool), truth_hazard=truth,
             slope_rad=slope, truth_slope_rad=slope,
             cell_m=np.asarray(CELL), origin_m=np.array([0.0, 0.0]), chosen_target_m=np.array([*chosen, 0.0]),
             t_s=np.asarray(1.0), safety=lidar, safety_valid=np.ones((20, 20), bool))
    return truth.astype(bool), lidar < 0.55


def expected_counts(truth, flag0, margin_m):
    r = margin_m / CELL
    k = int(np.floor(r))
    dy, dx = np.mgrid[-k:k + 1, -k:k + 1]
    flag = binary_dilation(flag0, structure=np.hypot(dx, dy) <= r + 1e-9) if k > 0 else flag0
    return (int(np.sum(flag & truth)), int(np.sum(~flag & truth)), int(np.sum(flag & ~truth)),
            int(np.sum(~flag & ~truth)))


@pytest.fixture()
def runs(tmp_path):
    run = tmp_path / "run_0000"
    (run / "hazard").mkdir(parents=True)
    truth, flag0 = block_cycle(run / "hazard" / "hda_000.npz")
    block_cycle(run / "hazard" / "hda_001.npz")
    (run / "events.jsonl").write_text("\n".join(json.dumps({"kind": "hda", "cycle_time_s": 0.01, "altitude_m": a})
                                                for a in (450.0, 120.0)) + "\n")
    return [run], truth, flag0


def test_sweep_counts_match_a_dilation_of_the_flags(runs):
    run_dirs, truth, flag0 = runs
    res = margin_sweep(run_dirs, [0.0, 0.5, 1.0], radius_m=50.0, bands_m=(0, 300, 600))
    assert res["0-300"]["cycles"] == 1 and res["300-600"]["cycles"] == 1
    for band in ("0-300", "300-600"):
        for m in (0.0, 0.5, 1.0):
            tp, fn, fp, tn = expected_counts(truth, flag0, m)
            row = res[band]["margins_m"][f"{m:g}"]
            assert row["unsafe_cells"] == tp + fn == 16
            assert row["detection_rate"] == pytest.approx(tp / (tp + fn))
            assert row["false_alarm_rate"] == pytest.approx(fp / (fp + tn))
    rows = res["0-300"]["margins_m"]
    assert rows["0"]["detection_rate"] == pytest.approx(4 / 16)
    assert rows["0.5"]["detection_rate"] > rows["0"]["detection_rate"]       # the margin catches the rim
    assert rows["1"]["false_alarm_rate"] > rows["0.5"]["false_alarm_rate"] >= 0.0
    assert smallest_meeting(rows, false_alarm_max=0.2) == "1"                # first with the whole block
    assert smallest_meeting(rows, false_alarm_max=0.0) is None


def test_bad_arguments_are_refused(runs, tmp_path, capsys):
    run_dirs, _, _ = runs
    with pytest.raises(ValueError, match="margins_m"):
        margin_sweep(run_dirs, [-1.0])
    with pytest.raises(ValueError, match="bands_m must be increasing"):
        margin_sweep(run_dirs, [1.0], bands_m=(300, 0))
    with pytest.raises(SystemExit) as e:
        main([str(run_dirs[0]), "--margins-m", "one,two"])
    assert e.value.code == 2 and "--margins-m must be comma-separated numbers" in capsys.readouterr().err
    assert main([str(tmp_path / "nowhere")]) == 2
    assert main([str(run_dirs[0]), "--margins-m", "0,1", "--bands-m", "0,300,600"]) == 0
    out = capsys.readouterr().out
    assert "0-300 m (1 cycles)" in out and "margin 1 m" in out


def test_registered_placement_takes_out_a_map_shift(tmp_path):
    """The same block cycle with the measured maps moved 3 rows and -2 columns against the truth
    (a misplaced map): as placed, part of the block falls outside the flags; registered, the shift
    is found from the slope maps and the scores are those of the unshifted cycle."""
    from scipy.ndimage import shift as nd_shift

    from gnc_client.report.hda_stats import registration_shift_cells

    run = tmp_path / "run_0000"
    (run / "hazard").mkdir(parents=True)
    block_cycle(run / "hazard" / "hda_000.npz")
    with np.load(run / "hazard" / "hda_000.npz") as f:
        npz = {k: f[k] for k in f.files}
    rng = np.random.default_rng(2)
    truth_slope = np.radians(rng.uniform(0, 20, (40, 40)))
    npz["truth_slope_rad"] = truth_slope
    npz["slope_rad"] = nd_shift(truth_slope, (3, -2), order=0, mode="nearest")
    for key in ("truth_hazard",):
        npz[key] = np.pad(npz[key], 10)
    for key in ("safety_lidar", "safety"):
        npz[key] = nd_shift(np.pad(npz[key], 10, constant_values=0.9), (3, -2), order=0, mode="nearest")
    for key in ("lidar_valid", "safety_valid"):
        npz[key] = np.ones((40, 40), bool)
    npz["chosen_target_m"] = np.array([1.0, 1.0, 0.0])
    np.savez(run / "hazard" / "hda_000.npz", **npz)
    (run / "events.jsonl").write_text(json.dumps({"kind": "hda", "cycle_time_s": 0.01, "altitude_m": 450.0}) + "\n")
    assert registration_shift_cells(npz) == (3, -2)
    reg = margin_sweep([run], [1.0], bands_m=(0, 600))["0-600"]["margins_m"]["1"]
    placed = margin_sweep([run], [1.0], bands_m=(0, 600), placement="as-placed")["0-600"]["margins_m"]["1"]
    assert reg["detection_rate"] == pytest.approx(1.0) and reg["unsafe_cells"] == 16
    assert placed["detection_rate"] < 0.8
    with pytest.raises(ValueError, match="placement"):
        margin_sweep([run], [1.0], placement="guess")
