"""Sweep the HDA keep-out margin on recorded runs, per altitude band.

    python -m gnc_client.report.hda_margin RUN_DIR [RUN_DIR ...] [--margins-m 0.75,1,1.25,1.5,2]
                                           [--radius-m 50] [--false-alarm-max 0.2]
                                           [--bands-m 0,300,600,1e9]
                                           [--placement registered|nav|as-placed]

Every HDA cycle saved in ``RUN_DIR/hazard/hda_NNN.npz`` holds the Lidar's own safety map
before the margin (``safety_lidar``), its valid mask and the ground-truth hazard mask of the
same grid. For each margin this tool grows the flags of that map by the margin (the same grey
erosion as in flight, ``maps.hazard_margin_safety``) and scores it as :mod:`.hda_stats` scores
its Lidar-assessed views: cells with Lidar data within ``radius_m`` of the site chosen in that
cycle, with the truth mask placed by ``--placement``: ``registered`` (default) moves it by the
shift that lays the measured slope map on the truth slope map (the "lidar_assessed_registered"
view: every misplacement taken out, position and attitude alike), ``nav`` by the navigation
position error at the cycle's time ("lidar_assessed_placement_corrected"), ``as-placed`` not at
all ("lidar_assessed"). It prints, per altitude band, detection and false-alarm rates for every
margin and the smallest margin whose detection is at least 99 % with false alarms at most
``--false-alarm-max`` (or "none"). The margin is ``[hda] hazard_margin_m``.

Only the Lidar map is re-scored: camera and thermal maps do not see slope, and the margin is
there for the Lidar's block rims (RULES.md "Hazard margin").
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from ..flight.hazard.maps import hazard_margin_safety
from .hda_stats import _altitudes, nav_error_fn, cycle_scores, registration_shift_cells, runs_have_hazard_dirs

DETECTION_MIN = 0.99
PLACEMENTS = ("registered", "nav", "as-placed")


def _float_list(text: str, name: str) -> list[float]:
    try:
        out = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name} must be comma-separated numbers, got {text!r}") from None
    if not out or not all(math.isfinite(v) for v in out):
        raise argparse.ArgumentTypeError(f"{name} must be comma-separated finite numbers, got {text!r}")
    return out


def margin_sweep(run_dirs, margins_m, radius_m: float = 50.0, bands_m=(0.0, 300.0, 600.0, 1e9),
                 placement: str = "registered") -> dict:
    """{band: {margin: counts and rates}} over the cycles of ``run_dirs``; ``placement`` is one of
    :data:`PLACEMENTS` (module docstring)."""
    if placement not in PLACEMENTS:
        raise ValueError(f"margin_sweep: placement must be one of {PLACEMENTS}, got {placement!r}")
    margins = [float(m) for m in margins_m]
    if not margins or any(not (m >= 0 and math.isfinite(m)) for m in margins):
        raise ValueError(f"margin_sweep: margins_m must be finite and >= 0, got {margins_m!r}")
    bands = [float(b) for b in bands_m]
    if len(bands) < 2 or any(b1 <= b0 for b0, b1 in zip(bands[:-1], bands[1:])):
        raise ValueError(f"margin_sweep: bands_m must be increasing, got {bands_m!r}")
    names = [f"{lo:g}-{hi:g}" for lo, hi in zip(bands[:-1], bands[1:])]
    counts = {n: {m: np.zeros(4, dtype=np.int64) for m in margins} for n in names}
    cycles = {n: 0 for n in names}
    for run in map(Path, run_dirs):
        alts = _altitudes(run)
        nav_error = nav_error_fn(run) if placement == "nav" else None
        for k, path in enumerate(sorted((run / "hazard").glob("hda_*.npz"))):
            with np.load(path) as f:
                npz = {key: f[key] for key in f.files}
            if "safety_lidar" not in npz or "lidar_valid" not in npz:
                continue
            alt = alts[k] if k < len(alts) else math.nan
            band = next((n for n, lo, hi in zip(names, bands[:-1], bands[1:]) if lo <= alt < hi), None)
            if band is None:
                continue
            err = nav_error(float(np.asarray(npz.get("t_s", math.nan)))) if nav_error else None
            reg = registration_shift_cells(npz) if placement == "registered" else None
            if placement == "registered" and reg is None:
                continue
            valid = np.asarray(npz["lidar_valid"], bool)
            raw = np.where(valid, np.asarray(npz["safety_lidar"], float), np.nan)
            cell = float(npz["cell_m"])
            scored_any = False
            for m in margins:
                grown = dict(npz, safety=hazard_margin_safety(raw, valid, m / cell), safety_valid=valid)
                sc = cycle_scores(grown, radius_m, lidar_assessed=True, nav_error_xy_m=err, truth_shift_cells=reg)
                if sc is None:
                    continue
                counts[band][m] += [sc["tp"], sc["fn"], sc["fp"], sc["tn"]]
                scored_any = True
            cycles[band] += int(scored_any)
    out = {}
    for n in names:
        rows = {}
        for m in margins:
            tp, fn, fp, tn = (int(v) for v in counts[n][m])
            rows[f"{m:g}"] = {"detection_rate": tp / (tp + fn) if tp + fn else None,
                              "false_alarm_rate": fp / (fp + tn) if fp + tn else None,
                              "unsafe_cells": tp + fn, "safe_cells": fp + tn}
        out[n] = {"cycles": cycles[n], "margins_m": rows}
    return out


def smallest_meeting(rows: dict, false_alarm_max: float, detection_min: float = DETECTION_MIN) -> str | None:
    """The smallest margin (key) with detection >= detection_min and false alarms <= false_alarm_max."""
    ok = [k for k, r in rows.items() if r["detection_rate"] is not None and r["false_alarm_rate"] is not None
          and r["detection_rate"] >= detection_min and r["false_alarm_rate"] <= false_alarm_max]
    return min(ok, key=float) if ok else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m gnc_client.report.hda_margin", description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="run directories (with hazard/, events.jsonl, trajectory.csv)")
    ap.add_argument("--margins-m", type=lambda s: _float_list(s, "--margins-m"), default=[0.75, 1.0, 1.25, 1.5, 2.0])
    ap.add_argument("--radius-m", type=float, default=50.0)
    ap.add_argument("--false-alarm-max", type=float, default=0.2)
    ap.add_argument("--bands-m", type=lambda s: _float_list(s, "--bands-m"), default=[0.0, 300.0, 600.0, 1e9])
    ap.add_argument("--placement", choices=PLACEMENTS, default="registered",
                    help="how the truth mask is laid on the map before scoring (module docstring)")
    ap.add_argument("--json", action="store_true", help="print the whole sweep as JSON")
    a = ap.parse_args(argv)
    if not runs_have_hazard_dirs("hda_margin", a.runs):
        return 2
    try:
        res = margin_sweep(a.runs, a.margins_m, a.radius_m, a.bands_m, placement=a.placement)
    except ValueError as exc:
        print(f"hda_margin: error: {exc}", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps(res, indent=2))
        return 0
    for band, b in res.items():
        cells = "  ".join(f"{m} m: " + ("-" if r["detection_rate"] is None else
                                        f"{100 * r['detection_rate']:.2f} % / {100 * r['false_alarm_rate']:.1f} %")
                          for m, r in b["margins_m"].items())
        best = smallest_meeting(b["margins_m"], a.false_alarm_max)
        print(f"{band} m ({b['cycles']} cycles): {cells}  -> "
              f"{'margin ' + best + ' m' if best else 'no margin meets'} {100 * DETECTION_MIN:.0f} % / "
              f"{100 * a.false_alarm_max:.0f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
