"""Calibrate the camera or thermal variance scale of the HDA on recorded runs.

    python -m gnc_client.report.hda_calibrate RUN_DIR [RUN_DIR ...] [--sensor camera|thermal]
                                              [--radius-m 50] [--false-alarm-max 0.2] [--absolute]
                                              [--fused nav|as-placed] [--margin-m 1.25] [--without thermal]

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

The camera's default scale is relative: ``camera_variance_max_x_median`` times the median
variance of each frame (a constant-false-alarm scale, RULES.md). For the camera this tool sweeps
that multiple, with each cycle's frame median from its saved scalars or recomputed from its
saved frame; ``--absolute`` sweeps ``camera_variance_max`` as before.

``--fused`` scores what matters in flight: the fused map the cycle would have had (the other
sensors' stored maps and this sensor's re-evaluated one, fused by the fuzzy AND, the keep-out
margin grown, the Lidar-assessed cells as in hda_stats), so that the scale is chosen by the
false alarms it adds to the decision map and the unsafe cells it adds to the Lidar's.

The variance says nothing about slope, so on slope-dominated hazards a camera's detection
stays low whatever the scale; the Lidar covers those (see hda_stats' per-sensor rates).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np

from ..flight.hazard import HdaParams, LanderParams
from ..flight.hazard.fuzzy import default_rules, evaluate, fuse_safety
from ..flight.hazard.maps import hazard_margin_safety
from .hda_stats import nav_error_fn, cycle_scores, runs_have_hazard_dirs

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
                npz["_run_dir"] = str(run)
                out.append(npz)
    return out


def fused_cycle_scores(npz: dict, sensor: str, safety: np.ndarray, radius_m: float, margin_m: float,
                       nav_error_xy_m=None, without=()) -> dict | None:
    """Score the fused map the cycle would have had with this sensor safety: the other sensors'
    stored maps (less those named in ``without``), the fuzzy AND of :func:`fuse_safety`, the
    keep-out margin, and the Lidar-assessed cells (placed as ``nav_error_xy_m`` says, as
    :func:`cycle_scores`)."""
    maps, valids = [], []
    for name in ("lidar", "camera", "thermal"):
        if name in without and name != sensor:
            continue
        key, valid_key = f"safety_{name}", f"{name}_valid"
        s = safety if name == sensor else npz.get(key)
        v = npz.get(valid_key)
        if s is None or v is None:
            continue
        maps.append(np.asarray(s, float))
        valids.append(np.asarray(v, bool))
    if not maps or "lidar_valid" not in npz:
        return None
    fused, valid = fuse_safety(maps, valids)
    fused = hazard_margin_safety(fused, valid, margin_m / float(npz["cell_m"]))
    return cycle_scores({**npz, "safety": fused, "safety_valid": valid}, radius_m, lidar_assessed=True,
                        nav_error_xy_m=nav_error_xy_m)


def camera_frame_median(npz: dict, footprint_radius_m: float = 2.0) -> float | None:
    """The median of the camera frame's variance image that the cycle's relative scale multiplied.

    Read from the cycle's scalars when it saved them; else recomputed from the saved frame
    (``camera_image`` with its pose and intrinsics), with the ground at the map's median
    elevation. None when the cycle holds neither.
    """
    if "info_camera_variance_frame_median" in npz:
        return float(npz["info_camera_variance_frame_median"])
    if not all(k in npz for k in ("camera_image", "camera_T_scene_sensor", "camera_intrinsics_px")):
        return None
    from ..flight.hazard.camera import ImageObservation, camera_variance_image, robust_median

    fx, fy, cx, cy = (float(v) for v in npz["camera_intrinsics_px"])
    obs = ImageObservation(np.asarray(npz["camera_image"], float), fx, fy, cx, cy, npz["camera_T_scene_sensor"])
    elev = np.asarray(npz.get("elevation_m", np.zeros(1)), float)
    ground_z = float(np.nanmedian(elev)) if np.isfinite(elev).any() else 0.0
    var = camera_variance_image(obs, footprint_radius_m, ground_z)
    return robust_median(var) if var is not None else None


def sweep(cycles: list[dict], sensor: str, scales, radius_m: float = 50.0, max_rock_area_frac: float | None = None,
          relative: bool = False, fused: str | None = None, margin_m: float | None = None, without=()):
    """Detection and false-alarm rate of the sensor's safety for each variance scale.

    ``relative`` (camera only): each scale multiplies the cycle's frame median variance
    (:func:`camera_frame_median`, HdaParams.camera_variance_max_x_median); cycles without one
    are left out. ``fused`` ("nav" or "as-placed"): score the fused map instead
    (:func:`fused_cycle_scores`, margin ``margin_m``, default HdaParams'), with the truth moved
    by the navigation error at the cycle's time (``nav``, from the run's trajectory.csv) or not;
    ``without`` names other sensors to leave out of that fusion.
    """
    if sensor not in SENSORS:
        raise ValueError(f"hda_calibrate: sensor must be one of {sorted(SENSORS)}, got {sensor!r}")
    if fused not in (None, "nav", "as-placed"):
        raise ValueError(f"hda_calibrate: fused must be None, 'nav' or 'as-placed', got {fused!r}")
    if margin_m is None:
        margin_m = HdaParams().hazard_margin_m
    nav_errors = [None] * len(cycles)
    if fused == "nav":
        fns = {}
        for i, npz in enumerate(cycles):
            run = npz.get("_run_dir")
            if run is not None and run not in fns:
                fns[run] = nav_error_fn(Path(run))
            fn = fns.get(run)
            nav_errors[i] = fn(float(np.asarray(npz.get("t_s", np.nan)))) if fn else None
    var_key, valid_key, rock_key, rb_name, _ = SENSORS[sensor]
    rb = default_rules().rulebases[rb_name]
    if max_rock_area_frac is None:   # the in-flight default of the rock-density scale
        max_rock_area_frac = next(f.default for f in dataclasses.fields(LanderParams) if f.name == "max_rock_area_frac")
    rock_frac = float(max_rock_area_frac)
    if relative and sensor != "camera":
        raise ValueError("hda_calibrate: the relative (frame-median) scale is the camera's only")
    refs = [camera_frame_median(npz) if relative else 1.0 for npz in cycles]
    rows = []
    for scale in scales:
        if not scale > 0:
            raise ValueError(f"hda_calibrate: scales must be > 0, got {scale!r}")
        tp = fn = fp = tn = 0
        for npz, ref, err in zip(cycles, refs, nav_errors):
            if ref is None or not ref > 0 or (fused == "nav" and err is None):
                continue
            valid = np.asarray(npz[valid_key], bool)
            rock = np.nan_to_num(np.asarray(npz.get(rock_key, np.zeros(valid.shape)), float))
            safety = np.where(valid, evaluate(rb, np.asarray(npz[var_key], float) / (scale * ref), rock / rock_frac),
                              np.nan)
            if fused:
                sc = fused_cycle_scores(npz, sensor, safety, radius_m, margin_m, nav_error_xy_m=err, without=without)
            else:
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
    ap.add_argument("--fused", choices=("nav", "as-placed"),
                    help="score the fused map (the other sensors' stored maps, the keep-out margin, the "
                         "Lidar-assessed cells) with the truth in the navigation frame or as placed, instead of "
                         "the sensor's own map: every false alarm of one sensor is one of the fused map")
    ap.add_argument("--margin-m", type=float, default=None, help="keep-out margin for --fused (default HdaParams')")
    ap.add_argument("--without", choices=("camera", "thermal"), action="append", default=[],
                    help="--fused: leave this other sensor's map out of the fusion (repeatable)")
    ap.add_argument("--absolute", action="store_true",
                    help="camera: sweep the absolute camera_variance_max instead of the multiple of each "
                         "frame's median variance (camera_variance_max_x_median, the default scale)")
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
    relative = a.sensor == "camera" and not a.absolute
    field = "camera_variance_max_x_median" if relative else SENSORS[a.sensor][4]
    current = getattr(HdaParams(), field)
    if relative:
        scales = sorted({*np.geomspace(current / 10.0, current * 10.0, 21).tolist(), current})
    else:
        scales = sorted({*np.geomspace(current / 1000.0, current * 10.0, 25).tolist(), current})
    if a.margin_m is not None and not (a.margin_m >= 0 and math.isfinite(a.margin_m)):
        print(f"hda_calibrate: error: --margin-m must be finite and >= 0, got {a.margin_m}", file=sys.stderr)
        return 2
    rows = sweep(cycles, a.sensor, scales, a.radius_m, relative=relative, fused=a.fused, margin_m=a.margin_m,
                 without=tuple(a.without))
    best = best_scale(rows, a.false_alarm_max)
    print(json.dumps({"sensor": a.sensor, "field": field, "current": current, "cycles": len(cycles),
                      "scored": "fused, " + a.fused if a.fused else "own map", "best": best, "sweep": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
