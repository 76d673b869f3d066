"""HDA scores over runs: detection and false-alarm rates, and whether a chosen site was unsafe.

    python -m gnc_client.report.hda_stats RUN_DIR [RUN_DIR ...] [--radius-m 50]

Each HDA cycle saved in ``RUN_DIR/hazard/hda_NNN.npz`` holds the fused safety map and the
ground-truth hazard mask of the same grid (from the truth socket, for scoring only). A cell
counts as flagged when its safety is below the retarget threshold; only cells the sensors saw
are scored, and only those within ``radius_m`` of the site chosen in that cycle (the truly
unsafe cells within 50 m of the chosen site). Rates are pooled over cells, and also
reported per altitude band when the run's events give the cycle's altitude, and per sensor
(each sensor's own safety map over the cells it saw, before fusion), by altitude band too.

Three more views of the fused map separate what limits it:

* ``final_cycle``: each run's last HDA cycle only, the map of the last site decision;
* ``lidar_assessed``: only cells with Lidar returns, the one sensor that measures slope (camera
  and thermal cells elsewhere can flag blocks and roughness but never see a slope);
* ``placement_corrected``: the truth mask moved by the navigation error at the cycle's time
  (``trajectory.csv``): the map is placed with the navigation pose, so a 4 m navigation error
  moves every hazard edge by 4 m against the truth, which is navigation's error, not detection's.
* ``lidar_assessed_registered``: the Lidar-assessed cells with the truth mask moved by the
  whole-cell shift that best lays the measured slope map on the truth slope map
  (:func:`registration_shift_cells`). The Lidar cloud is put into the scene with the estimated
  position *and attitude*, so from 700 m up a 0.1 mrad attitude error moves the map as much as
  the position error does, and the position-only correction above leaves that part. The
  registration takes out all of the misplacement, whatever its source, and measures the
  detection alone.

* ``lidar_assessed_as_flown``: the Lidar cells with the truth moved by the navigation error at
  *touchdown* (the last row of ``trajectory.csv``). The lander flies to a map cell p until its
  estimate reads p, and then truly stands at p minus that error; so this view asks whether the
  map, used as it is flown, flags the cells whose true landing point is unsafe. It equals the
  navigation-frame view when the navigation error changes little between the map and the
  touchdown, and the as-placed view when the touchdown error is zero. With a terrain-anchored
  site (``[hda] anchor_site``) the lander flies to p plus the site's move since the map
  (``site_shift_x_m``/``_y_m``), so the truth is moved by the touchdown error less that move.

With a star tracker (``[sensors.star_tracker]``, on in the default scenes) the
attitude error is arcseconds and ``lidar_assessed_placement_corrected`` (the Lidar cells with
the truth moved by the navigation position error, no fit to anything) scores the same as the
registered view: it is the detection in the navigation frame, the frame in which the chosen site
is flown to. ``lidar_assessed`` (as placed) adds the navigation's absolute position error.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from .plots import DEFAULT_SAFETY_MIN


#: which safety map and valid mask of a cycle each score reads ("fused": what the HDA decided on)
SENSOR_MAPS = {"fused": ("safety", "safety_valid"), "lidar": ("safety_lidar", "lidar_valid"),
               "camera": ("safety_camera", "camera_valid"), "thermal": ("safety_thermal", "thermal_valid")}


def registration_shift_cells(npz: dict, max_shift_cells: int = 10) -> tuple[int, int] | None:
    """The whole-cell shift ``(rows, cols)`` that moves the truth onto the measured map.

    It minimises the mean absolute difference between the measured slope (``slope_rad`` where
    ``lidar_valid``) and the truth slope (``truth_slope_rad``) moved by the shift, over every
    shift up to ``max_shift_cells`` each way. A hazard truly in cell (i, j) then sits in map cell
    (i + rows, j + cols). None when the cycle has no slope, no truth slope or too few measured
    cells (200) to register.
    """
    if max_shift_cells < 0:
        raise ValueError(f"registration_shift_cells: max_shift_cells must be >= 0, got {max_shift_cells!r}")
    if not all(k in npz for k in ("slope_rad", "truth_slope_rad", "lidar_valid")):
        return None
    meas = np.asarray(npz["slope_rad"], float)
    truth = np.asarray(npz["truth_slope_rad"], float)
    valid = np.asarray(npz["lidar_valid"], bool) & np.isfinite(meas)
    if meas.shape != truth.shape or valid.sum() < 200:
        return None
    meas = np.where(valid, meas, 0.0)
    truth = np.nan_to_num(truth, nan=0.0)
    ny, nx = meas.shape
    best, best_shift = math.inf, (0, 0)
    # one vectorised difference per candidate shift (441 for 10 cells), not per cell
    for di in range(-max_shift_cells, max_shift_cells + 1):
        for dj in range(-max_shift_cells, max_shift_cells + 1):
            m_sl = (slice(max(di, 0), ny + min(di, 0)), slice(max(dj, 0), nx + min(dj, 0)))
            t_sl = (slice(max(-di, 0), ny + min(-di, 0)), slice(max(-dj, 0), nx + min(-dj, 0)))
            w = valid[m_sl]
            n = int(np.count_nonzero(w))
            if n < 200:
                continue
            err = float(np.abs(meas[m_sl] - truth[t_sl])[w].mean())
            if err < best:
                best, best_shift = err, (di, dj)
    return best_shift if math.isfinite(best) else None


def cycle_scores(npz: dict, radius_m: float, safety_min: float = DEFAULT_SAFETY_MIN,
                 sensor: str = "fused", lidar_assessed: bool = False,
                 nav_error_xy_m=None, truth_shift_cells=None) -> dict | None:
    """Counts for one cycle, or None when it has no such safety map or no truth.

    ``lidar_assessed``: score only cells with Lidar data. ``nav_error_xy_m``: the navigation
    error (estimate - truth) when the map was made; the truth mask is moved by it first.
    ``truth_shift_cells``: (rows, cols) to move the truth mask by instead (a registration,
    :func:`registration_shift_cells`).
    """
    if nav_error_xy_m is not None and truth_shift_cells is not None:
        raise ValueError("cycle_scores: give nav_error_xy_m or truth_shift_cells, not both")
    if sensor not in SENSOR_MAPS:
        raise ValueError(f"cycle_scores: sensor must be one of {sorted(SENSOR_MAPS)}, got {sensor!r}")
    key, valid_key = SENSOR_MAPS[sensor]
    if key not in npz or "truth_hazard" not in npz:
        return None
    safety = np.asarray(npz[key], float)
    truth = np.asarray(npz["truth_hazard"]).astype(bool)
    if truth.shape != safety.shape:
        return None
    valid = np.isfinite(safety)
    if valid_key in npz:
        valid &= np.asarray(npz[valid_key], bool)
    if lidar_assessed:
        if "lidar_valid" not in npz:
            return None
        valid &= np.asarray(npz["lidar_valid"], bool)
    ny, nx = safety.shape
    cell = float(npz["cell_m"])
    shift_cells = None   # (rows, cols) that a hazard truly in a cell appears moved by in the map
    if nav_error_xy_m is not None:
        e = np.asarray(nav_error_xy_m, float).reshape(2)
        shift_cells = (e[1] / cell, e[0] / cell)     # a hazard truly at x appears at x + e; rows run north
    elif truth_shift_cells is not None:
        shift_cells = tuple(int(v) for v in truth_shift_cells)
    if shift_cells is not None:
        from scipy.ndimage import shift

        truth = shift(truth.astype(np.uint8), shift_cells, order=0, mode="constant", cval=0).astype(bool)
    x0, y0 = (float(v) for v in np.asarray(npz["origin_m"])[:2])
    xs = x0 + (np.arange(nx) + 0.5) * cell
    ys = y0 + (np.arange(ny) + 0.5) * cell
    chosen = np.asarray(npz["chosen_target_m"], float)[:2]
    near = np.hypot(xs[None, :] - chosen[0], ys[:, None] - chosen[1]) <= radius_m
    with np.errstate(invalid="ignore"):
        flagged = valid & (safety < safety_min)
    scored = valid & near
    j = int(np.clip((chosen[0] - x0) // cell, 0, nx - 1))
    i = int(np.clip((chosen[1] - y0) // cell, 0, ny - 1))
    return {
        "tp": int(np.count_nonzero(flagged & truth & scored)),
        "fn": int(np.count_nonzero(~flagged & truth & scored)),
        "fp": int(np.count_nonzero(flagged & ~truth & scored)),
        "tn": int(np.count_nonzero(~flagged & ~truth & scored)),
        "seen_fraction": float(valid.mean()),
        "chosen_unsafe": bool(truth[i, j]),
        "t_s": float(np.asarray(npz.get("t_s", math.nan))),
    }


def _altitudes(run_dir: Path) -> list[float]:
    out = []
    path = run_dir / "events.jsonl"
    if path.exists():
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                ev = json.loads(line)
            except json.JSONDecodeError:
                continue
            if ev.get("kind") == "hda" and "cycle_time_s" in ev:
                out.append(float(ev.get("altitude_m", math.nan)))
    return out


def _xy_series(run_dir: Path, x_of, y_of):
    """t_s -> (x_of(row), y_of(row)) interpolated over trajectory.csv, or None when the file or a
    column is missing or empty."""
    path = run_dir / "trajectory.csv"
    if not path.exists():
        return None
    import csv

    with path.open(newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    try:
        t = np.array([float(r["t_s"]) for r in rows])
        xy = np.array([[x_of(r), y_of(r)] for r in rows])
    except (KeyError, ValueError):
        return None
    if len(t) == 0:
        return None
    return lambda ts: np.array([np.interp(ts, t, xy[:, 0]), np.interp(ts, t, xy[:, 1])])


def nav_error_fn(run_dir: Path):
    """t_s -> horizontal navigation error (estimate - truth) from trajectory.csv, or None."""
    return _xy_series(run_dir, lambda r: float(r["est_x_m"]) - float(r["x_m"]),
                      lambda r: float(r["est_y_m"]) - float(r["y_m"]))


def site_shift_fn(run_dir: Path):
    """t_s -> how far the terrain-anchored site had moved with the navigation's corrections by then
    (``site_shift_x_m``/``_y_m`` of trajectory.csv; zeros for runs without them, whose target
    was a fixed scene point)."""
    fn = _xy_series(run_dir, lambda r: float(r["site_shift_x_m"]), lambda r: float(r["site_shift_y_m"]))
    return fn if fn is not None else (lambda ts: np.zeros(2))


def hda_statistics(run_dirs, radius_m: float = 50.0, bands_m=(0, 100, 300, 600, 1e9)) -> dict:
    rows: dict[str, list[dict]] = {name: [] for name in SENSOR_MAPS}
    views: dict[str, list[dict]] = {"final_cycle": [], "lidar_assessed": [], "placement_corrected": [],
                                    "lidar_assessed_placement_corrected": [], "lidar_assessed_as_flown": [],
                                    "lidar_assessed_registered": []}
    for run in map(Path, run_dirs):
        alts = _altitudes(run)
        nav_error = nav_error_fn(run)
        site_shift = site_shift_fn(run)
        paths = sorted((run / "hazard").glob("hda_*.npz"))
        for k, path in enumerate(paths):
            with np.load(path) as f:
                npz = {key: f[key] for key in f.files}
            alt = alts[k] if k < len(alts) else math.nan
            for name in SENSOR_MAPS:
                sc = cycle_scores(npz, radius_m, sensor=name)
                if sc is None:
                    continue
                sc["altitude_m"] = alt
                sc["run"] = run.name
                rows[name].append(sc)
                if name == "fused" and k == len(paths) - 1:
                    views["final_cycle"].append(sc)
            t_map = float(np.asarray(npz.get("t_s", math.nan)))
            err = nav_error(t_map) if nav_error else None
            # the touchdown error less how far the anchored site moved since this map: a lander
            # flying to a terrain-anchored site carries the map's cells along with that move
            err_td = nav_error(math.inf) - (site_shift(math.inf) - site_shift(t_map)) if nav_error else None
            reg = registration_shift_cells(npz)
            for view, kw in (("lidar_assessed", {"lidar_assessed": True}),
                             ("placement_corrected", {"nav_error_xy_m": err}),
                             ("lidar_assessed_placement_corrected", {"lidar_assessed": True, "nav_error_xy_m": err}),
                             ("lidar_assessed_as_flown", {"lidar_assessed": True, "nav_error_xy_m": err_td}),
                             ("lidar_assessed_registered", {"lidar_assessed": True, "truth_shift_cells": reg})):
                if (("nav_error_xy_m" in kw and kw["nav_error_xy_m"] is None)
                        or ("truth_shift_cells" in kw and reg is None)):
                    continue
                sc = cycle_scores(npz, radius_m, **kw)
                if sc is not None:
                    sc["altitude_m"] = alt
                    sc["run"] = run.name
                    views[view].append(sc)

    def pooled(rs):
        tp, fn = sum(r["tp"] for r in rs), sum(r["fn"] for r in rs)
        fp, tn = sum(r["fp"] for r in rs), sum(r["tn"] for r in rs)
        return {"cycles": len(rs), "detection_rate": tp / (tp + fn) if tp + fn else None,
                "false_alarm_rate": fp / (fp + tn) if fp + tn else None, "unsafe_cells": tp + fn,
                "safe_cells": fp + tn}

    def by_altitude(rs):
        return {f"{lo:g}-{hi:g}": pooled([r for r in rs if lo <= r["altitude_m"] < hi])
                for lo, hi in zip(bands_m[:-1], bands_m[1:])}

    fused = rows["fused"]
    out = pooled(fused)
    out["runs"] = len({r["run"] for r in fused})
    out["cycles_with_unsafe_chosen_site"] = sum(r["chosen_unsafe"] for r in fused)
    out["by_altitude_m"] = by_altitude(fused)
    out["by_sensor"] = {name: {**pooled(rs), "by_altitude_m": by_altitude(rs)}
                        for name, rs in rows.items() if name != "fused"}
    out["views"] = {name: {**pooled(rs), "by_altitude_m": by_altitude(rs)} for name, rs in views.items()}
    return out


def runs_have_hazard_dirs(tool: str, runs) -> bool:
    """False, after one error line on stderr naming them, when some run has no hazard/ folder."""
    missing = [r for r in runs if not (Path(r) / "hazard").is_dir()]
    if missing:
        print(f"{tool}: error: no hazard/ folder in {missing}", file=sys.stderr)
    return not missing


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m gnc_client.report.hda_stats", description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="run directories (with hazard/ and events.jsonl)")
    ap.add_argument("--radius-m", type=float, default=50.0)
    a = ap.parse_args(argv)
    if not runs_have_hazard_dirs("hda_stats", a.runs):
        return 2
    print(json.dumps(hda_statistics(a.runs, a.radius_m), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
