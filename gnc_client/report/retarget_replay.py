"""The retargeting rule replayed on a run's recorded HDA maps, scored on the truth of each map.

``python -m gnc_client.report.retarget_replay RUN_DIR... [--preference room|nominal]
[--closer-by-m 2] [--min-clearance-m 3] [--max-divert-m 40] [--json]``

Each run's cycles (``hazard/hda_*.npz``) are taken in order with the target starting at the
nominal one; each cycle's decision becomes the next cycle's current target, so the last one is
where the rule would have brought the lander. The maps are the ones the run recorded (its
sensors were pointed at its own targets), so this compares rules on the same evidence, not
whole landings. A site counts as truly unsafe when the truth footprint-hazard mask of that
cycle's grid flags its cell.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from ..flight.hazard import GridSpec, HazardMaps
from ..flight.hazard.retarget import PREFERENCES, RetargetParams, select_target

_FIELDS = {f.name for f in dataclasses.fields(HazardMaps)}


def load_cycle(path: Path) -> tuple[HazardMaps, dict]:
    """One recorded cycle: its maps and the record's other arrays."""
    with np.load(path) as d:
        arrays = {k: d[k] for k in d.files}
    shape = arrays["safety"].shape
    kw = {k: v for k, v in arrays.items() if k in _FIELDS}
    kw.update(cell_m=float(arrays["cell_m"]), origin_m=tuple(float(v) for v in arrays["origin_m"]), shape=shape)
    return HazardMaps(**kw), arrays


def replay_run(run_dir: Path, params: RetargetParams) -> dict | None:
    """The rule's chain of decisions over one run's cycles (None: the run recorded no map)."""
    cycles = sorted((run_dir / "hazard").glob("hda_*.npz"))
    if not cycles:
        return None
    current = None
    moves = 0
    truly_unsafe = 0
    for path in cycles:
        maps, rec = load_cycle(path)
        nominal = np.asarray(rec["nominal_target_m"], float)
        if current is None:
            current = nominal.copy()
        p = dataclasses.replace(params, nominal_target_xy_m=(float(nominal[0]), float(nominal[1])))
        decision = select_target(maps, current, p)
        if decision.changed:
            moves += 1
            current = np.asarray(decision.target_m, float)
        if "truth_hazard" in rec:
            i, j, inside = GridSpec(maps.origin_m, maps.cell_m, maps.shape).cell_of(current[:2])
            truly_unsafe += int(bool(inside) and bool(rec["truth_hazard"][int(i), int(j)]))
    return {"run": run_dir.name, "cycles": len(cycles), "moves": moves,
            "final_distance_to_nominal_m": float(np.hypot(*(current[:2] - nominal[:2]))),
            "cycles_on_a_truly_unsafe_site": truly_unsafe}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m gnc_client.report.retarget_replay", description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", help="run directories (each with hazard/hda_*.npz)")
    p.add_argument("--preference", choices=PREFERENCES, default="room")
    p.add_argument("--closer-by-m", type=float, default=RetargetParams.closer_by_m)
    p.add_argument("--min-clearance-m", type=float, default=3.0, help="the room the lander needs (scene default)")
    p.add_argument("--max-divert-m", type=float, default=40.0)
    p.add_argument("--margin", type=float, default=0.25, help="the 'room' rule's hysteresis")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    try:
        # each run's own nominal target replaces the placeholder (replay_run)
        params = RetargetParams(margin=a.margin, min_clearance_m=a.min_clearance_m, max_divert_m=a.max_divert_m,
                                preference=a.preference, closer_by_m=a.closer_by_m, nominal_target_xy_m=(0.0, 0.0))
    except ValueError as exc:
        print(f"retarget_replay: {exc}", file=sys.stderr)
        return 2
    rows = []
    for run in a.runs:
        d = Path(run)
        if not (d / "hazard").is_dir():
            print(f"retarget_replay: {run}: no hazard/ directory (a run directory written with maps)", file=sys.stderr)
            return 2
        row = replay_run(d, params)
        if row is not None:
            rows.append(row)
    dist = np.array([r["final_distance_to_nominal_m"] for r in rows])
    out = {"preference": a.preference, "closer_by_m": a.closer_by_m, "runs": rows,
           "final_distance_to_nominal_m": {"median": float(np.median(dist)) if len(dist) else None,
                                           "max": float(np.max(dist)) if len(dist) else None},
           "cycles_on_a_truly_unsafe_site": int(sum(r["cycles_on_a_truly_unsafe_site"] for r in rows)),
           "moves": int(sum(r["moves"] for r in rows))}
    if a.json:
        print(json.dumps(out, indent=1))
    else:
        for r in rows:
            print(f"{r['run']}: {r['cycles']} cycles, {r['moves']} moves, ends {r['final_distance_to_nominal_m']:.1f} m "
                  f"from the nominal target, {r['cycles_on_a_truly_unsafe_site']} cycles on a truly unsafe site")
        m = out["final_distance_to_nominal_m"]
        print(f"{a.preference}: {len(rows)} runs, median {m['median']:.1f} m, worst {m['max']:.1f} m from the nominal "
              f"target; {out['moves']} moves; {out['cycles_on_a_truly_unsafe_site']} cycles on a truly unsafe site")
    return 0


if __name__ == "__main__":
    sys.exit(main())
