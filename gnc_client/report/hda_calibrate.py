"""Calibrate the camera or thermal variance scale of the HDA on recorded runs.

    python -m gnc_client.report.hda_calibrate RUN_DIR [RUN_DIR ...] [--sensor camera|thermal]
                                              [--radius-m 50] [--false-alarm-max 0.2]

The image-roughness input of the camera and thermal rule bases is the local intensity
variance divided by ``camera_variance_max`` / ``thermal_variance_max`` (HdaParams). Their
right values depend on the renderer's radiometry, the exposure control and the noise, so
they are measured, not guessed: every HDA cycle saved in ``RUN_DIR/hazard/hda_NNN.npz``
holds that sensor's variance map, its block density and the ground-truth hazard mask of
the same grid. For each candidate scale on a log grid this tool re-evaluates the sensor's
fuzzy safety from the saved maps (the same rule base as in flight) and scores it as
:mod:`.hda_stats` does (cells the sensor saw within ``radius_m`` of the chosen site). It
prints the sweep and the scale with the highest detection rate whose false-alarm rate is at
most ``--false-alarm-max``; set that value in HdaParams (or the scene's [hda] section).

The variance says nothing about slope, so on slope-dominated hazards a camera's detection
stays low whatever the scale; the Lidar covers those (see hda_stats' per-sensor rates).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from ..hazard import HdaParams, LanderParams
from ..hazard.fuzzy import default_rules, evaluate
from .hda_stats import cycle_scores, runs_have_hazard_dirs

#: sensor -> (variance map, valid mask, rock density map, rule base, HdaParams field)
SENSORS = {
    "camera": ("camera_variance", "camera_valid", "rock_density_camera", "camera", "camera_variance_max"),
    "thermal": ("thermal_variance", "thermal_valid", "rock_density_thermal", "thermal", "thermal_variance_max"),
}


def load_cycles(run_dirs, sensor: str) -> list[dict]:
    """The saved cycles that hold this sensor's maps and the truth."""
    var_key, valid_key, rock_key, _, _ = SENSORS[sensor]
    out = []
    for run in map(Path, run_dirs):
        for path in sorted((run / "hazard").glob("hda_*.npz")):
            with np.load(path) as f:
                npz = {k: f[k] for k in f.files}
            if var_key in npz and valid_key in npz and "truth_hazard" in npz and npz[valid_key].any():
                out.append(npz)
    return out


def sweep(cycles: list[dict], sensor: str, scales, radius_m: float = 50.0, max_rock_area_frac: float | None = None):
    """Detection and false-alarm rate of the sensor's safety for each variance scale."""
    if sensor not in SENSORS:
        raise ValueError(f"hda_calibrate: sensor must be one of {sorted(SENSORS)}, got {sensor!r}")
    var_key, valid_key, rock_key, rb_name, _ = SENSORS[sensor]
    rb = default_rules().rulebases[rb_name]
    if max_rock_area_frac is None:   # the in-flight default of the rock-density scale
        max_rock_area_frac = next(f.default for f in dataclasses.fields(LanderParams) if f.name == "max_rock_area_frac")
    rock_frac = float(max_rock_area_frac)
    rows = []
    for scale in scales:
        if not scale > 0:
            raise ValueError(f"hda_calibrate: scales must be > 0, got {scale!r}")
        tp = fn = fp = tn = 0
        for npz in cycles:
            valid = np.asarray(npz[valid_key], bool)
            rock = np.nan_to_num(np.asarray(npz.get(rock_key, np.zeros(valid.shape)), float))
            safety = np.where(valid, evaluate(rb, np.asarray(npz[var_key], float) / scale, rock / rock_frac), np.nan)
            sc = cycle_scores({**npz, "safety_" + sensor: safety}, radius_m, sensor=sensor)
            if sc is None:
                continue
            tp, fn, fp, tn = tp + sc["tp"], fn + sc["fn"], fp + sc["fp"], tn + sc["tn"]
        rows.append({"scale": float(scale), "detection_rate": tp / (tp + fn) if tp + fn else None,
                     "false_alarm_rate": fp / (fp + tn) if fp + tn else None, "unsafe_cells": tp + fn,
                     "safe_cells": fp + tn})
    return rows


def best_scale(rows: list[dict], false_alarm_max: float) -> dict | None:
    """The row with the highest detection among those within the false-alarm limit."""
    ok = [r for r in rows if r["detection_rate"] is not None and r["false_alarm_rate"] is not None
          and r["false_alarm_rate"] <= false_alarm_max]
    return max(ok, key=lambda r: (r["detection_rate"], -r["false_alarm_rate"])) if ok else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m gnc_client.report.hda_calibrate",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="run directories (with hazard/)")
    ap.add_argument("--sensor", choices=sorted(SENSORS), default="camera")
    ap.add_argument("--radius-m", type=float, default=50.0)
    ap.add_argument("--false-alarm-max", type=float, default=0.2)
    a = ap.parse_args(argv)
    if not runs_have_hazard_dirs("hda_calibrate", a.runs):
        return 2
    if not (a.radius_m > 0 and 0 <= a.false_alarm_max <= 1):
        print(f"hda_calibrate: error: --radius-m must be > 0 (got {a.radius_m}) and --false-alarm-max in [0, 1] "
              f"(got {a.false_alarm_max})", file=sys.stderr)
        return 2
    cycles = load_cycles(a.runs, a.sensor)
    if not cycles:
        print(f"hda_calibrate: error: no saved cycle holds {a.sensor} maps", file=sys.stderr)
        return 2
    field = SENSORS[a.sensor][4]
    current = getattr(HdaParams(), field)
    scales = sorted({*np.geomspace(current / 1000.0, current * 10.0, 25).tolist(), current})
    rows = sweep(cycles, a.sensor, scales, a.radius_m)
    best = best_scale(rows, a.false_alarm_max)
    print(json.dumps({"sensor": a.sensor, "field": field, "current": current, "cycles": len(cycles),
                      "best": best, "sweep": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
