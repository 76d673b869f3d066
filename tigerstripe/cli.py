"""The ``tigerstripe`` command: one dispatcher, one subcommand per job.

Each subcommand lives with the package that does the work and exposes
``main_<name>(argv) -> int``; this module only routes to it, importing lazily
so that ``tigerstripe gfold`` never pays for OpenGL and ``tigerstripe serve``
never imports the GN&C side.
"""
from __future__ import annotations

import importlib
import os
import sys
import warnings

from . import __version__

# name -> (module, function, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str, str]] = {
    "terrain": ("sensor_server.terrain.cli", "main_terrain", "build the nested terrain of a scene and write levels, mesh and previews"),
    "serve": ("sensor_server.daemon", "main_serve", "run the sensor server daemon (camera, thermal, Lidar, truth sockets)"),
    "gfold": ("gnc_client.gfold_cli", "main_gfold", "solve one G-FOLD powered-descent problem file"),
    "land": ("gnc_client.land_cli", "main_land", "fly one closed-loop landing and write a run report"),
    "campaign": ("gnc_client.campaign", "main_campaign", "run a Monte-Carlo campaign of landings on Dask"),
    "plant": ("gnc_client.truth.plant_server", "main_plant",
              "serve the vehicle socket: the truth side of a landing, for any flight software"),
    "replay": ("gnc_client.report.replay", "main_replay",
               "serve a finished run's run.mcap over Foxglove WebSocket on 127.0.0.1, paced by simulation time"),
}


def _usage() -> str:
    width = max(map(len, SUBCOMMANDS))
    lines = [f"usage: tigerstripe <command> [options]   (tigerstripe {__version__})", "", "commands:"]
    for name, (_, _, text) in SUBCOMMANDS.items():
        lines.append(f"  {name:<{width}}  {text}")
    lines += ["", "Run 'tigerstripe <command> --help' for the options of a command, 'tigerstripe --version' for the version.",
              "A scene is a TOML file or the name of a shipped scene (e.g. 'tigerstripe land test_small')."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if args[0] in ("--version", "-V"):
        print(f"tigerstripe {__version__}")
        return 0
    name, rest = args[0], args[1:]
    # One BLAS thread per process: the filter's small solves lose 100x to thread
    # hand-offs on a loaded machine, and campaigns parallelise over processes anyway.
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    # Scene warnings are for people: one line each, no source excerpt.
    warnings.formatwarning = lambda message, category, *a, **k: f"warning: {message}\n"
    warnings.simplefilter("once")
    if name not in SUBCOMMANDS:
        print(f"tigerstripe: error: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name, func_name, _ = SUBCOMMANDS[name]
    try:
        func = getattr(importlib.import_module(module_name), func_name)
    except (ImportError, AttributeError) as exc:
        print(f"tigerstripe: error: command {name!r} is not available in this build ({exc})", file=sys.stderr)
        return 2
    try:
        return int(func(rest) or 0)
    except KeyboardInterrupt:
        print("tigerstripe: interrupted", file=sys.stderr)
        return 130
    except ValueError as exc:
        # Validation errors (scene files, problem files, arguments) are for the user, not a traceback.
        print(f"tigerstripe {name}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
