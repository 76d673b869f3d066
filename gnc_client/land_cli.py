"""``tigerstripe land``: fly one closed-loop landing and write its run directory."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from scenes.schema import DEFAULT_SCENE


def _target(text: str):
    parts = text.split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"--target must be X,Y in metres, got {text!r}")
    try:
        xy = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--target must be X,Y in metres, got {text!r}") from None
    if not all(abs(v) < 1e7 for v in xy):
        raise argparse.ArgumentTypeError(f"--target must be finite, got {text!r}")
    return xy


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seed must be a non-negative integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"--seed must be a non-negative integer, got {text!r}")
    return v


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--live must be a port number in [0, 65535], got {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"--live must be a port number in [0, 65535], got {text!r}")
    return v


def _terminate_cleanly() -> None:
    """SIGTERM unwinds like Ctrl-C, so the embedded server is stopped and files are closed."""
    import signal

    def handler(signum, frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, handler)


def main_land(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="tigerstripe land", description="Fly one closed-loop landing (Algorithm 1).")
    p.add_argument("scene", nargs="?", default=str(DEFAULT_SCENE),
                   help="scene TOML file, or a shipped scene by name (e.g. test_small; default: baghdad_sulcus)")
    p.add_argument("--server", help="use a running sensor server HOST:BASEPORT instead of an embedded one")
    p.add_argument("--token-file", help="file holding the server's token")
    p.add_argument("--seed", type=_seed, help="run seed (default: the scene's)")
    p.add_argument("--out", help="run directory (default: runs/<scene>-<seed>-<time>)")
    p.add_argument("--target", type=_target, help="nominal target X,Y in the scene frame [m]")
    p.add_argument("--realtime", action="store_true", help="pace the loop to the wall clock (HIL)")
    p.add_argument("--no-report", action="store_true", help="skip plots, video and report.html")
    p.add_argument("--no-mcap", action="store_true", help="do not write run.mcap (the Foxglove log)")
    p.add_argument("--live", type=_port, metavar="PORT",
                   help="serve the Foxglove channels on ws://127.0.0.1:PORT while the landing flies (0: a free port)")
    p.add_argument("--plant-process", action="store_true",
                   help="run the plant as a child 'tigerstripe plant' and fly it over its vehicle socket "
                        "(the same trajectory.csv as the default in-process plant)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    from scenes.schema import load_scene

    scene = load_scene(a.scene)
    seed = a.seed if a.seed is not None else scene.seed
    out = Path(a.out) if a.out else Path("runs") / f"{scene.scene.name}-{seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    token = None
    if a.token_file:
        try:
            token = Path(a.token_file).read_text(encoding="utf-8").strip()
        except OSError as exc:
            raise ValueError(f"--token-file {a.token_file}: cannot read: {exc}") from None
    from .run.wiring import run_landing

    _terminate_cleanly()
    summary = run_landing(scene.source_path, seed=seed, out_dir=out, server=a.server, target_xy_m=a.target,
                          realtime=a.realtime, progress=not a.quiet, report=not a.no_report, token=token,
                          mcap=not a.no_mcap, live_port=a.live, plant_process=a.plant_process,
                          token_file=a.token_file)
    keys = ("landed", "success", "landing_error_m", "touchdown_on_hazard", "fuel_used_kg",
            "nav_position_error_at_touchdown_m", "retargets", "sim_time_s", "wall_time_s", "failure_reason")
    print(json.dumps({k: summary.get(k) for k in keys}, default=str))
    print(f"run directory: {out}", file=sys.stderr)
    return 0 if summary.get("success") else 1
