"""One whole landing: the real-time factor and where the wall time goes, block by block.

    python bench/bench_landing.py [SCENE] [--seed N] [--out DIR]

Runs `tigerstripe land` in-process with an embedded sensor server (the default scene unless
given) and prints the landing's real-time factor (simulated time / wall time of the loop, and
with the server's start-up), then one row per loop block (truth, IMU, navigation per sensor,
sensor capture per socket, HDA, guidance, recording): its wall time, its share of the loop's
wall time and its sim/wall ratio. Targets: real-time factor >= 1.5; the thermal capture and
each navigation block < 5 % of the wall time, recording < 2 %. The outcome (landed, landing
and navigation errors) is printed too, so that a speed-up can be checked for fidelity.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gnc_client.run.wiring import run_landing  # noqa: E402

TARGETS_PCT = {"sensor.thermal": 5.0, "record": 2.0}
NAV_TARGET_PCT = 5.0


def block_table(summary: dict) -> list[str]:
    """The per-block rows (largest first) and the time no block accounts for."""
    sim, loop = summary["sim_time_s"], summary["wall_time_s"]
    blocks = summary["block_wall_s"]
    lines = [f"  {'block':24s} {'wall_s':>8} {'share':>7} {'sim/wall':>9}  target"]
    for block, wall in sorted(blocks.items(), key=lambda kv: -kv[1]):
        pct = 100.0 * wall / loop if loop > 0 else float("nan")
        target = TARGETS_PCT.get(block, NAV_TARGET_PCT if block.startswith("navigation.") else None)
        mark = "" if target is None else f"< {target:.0f} % {'ok' if pct < target else 'MISSED'}"
        ratio = sim / wall if wall > 0 else float("inf")
        lines.append(f"  {block:24s} {wall:8.2f} {pct:6.1f}% {ratio:9.1f}  {mark}")
    rest = loop - sum(blocks.values())
    lines.append(f"  {'(outside the blocks)':24s} {rest:8.2f} {100.0 * rest / loop:6.1f}%")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", nargs="?", default=str(ROOT / "scenes" / "baghdad_sulcus.toml"))
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--out", default=None, help="run directory (default: a new temporary one)")
    a = ap.parse_args(argv)
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="bench-landing-"))
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at start", flush=True)
    t0 = time.perf_counter()
    summary = run_landing(a.scene, seed=a.seed, out_dir=out, progress=False, report=False)
    total = time.perf_counter() - t0
    sim, loop = summary["sim_time_s"], summary["wall_time_s"]
    print(f"scene {Path(a.scene).name}, seed {summary['seed']}: landed={summary['landed']} "
          f"success={summary['success']} landing_error_m={summary.get('landing_error_m')} "
          f"nav_position_error_at_touchdown_m={summary.get('nav_position_error_at_touchdown_m')}")
    print(f"sim {sim:.1f} s; loop wall {loop:.1f} s; total wall with the server's start {total:.1f} s")
    print(f"real-time factor (sim / loop wall): {sim / loop:.2f} (target >= 1.5); "
          f"with the server's start: {sim / total:.2f}")
    print("\n".join(block_table(summary)))
    print(f"machine load average at the end {os.getloadavg()[0]:.1f}; run directory: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
