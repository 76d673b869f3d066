"""`tigerstripe terrain SCENE --out DIR`: build a scene's terrain and write it out.

Writes levels/ (GeoTIFF or npz per level: height_m, albedo, temperature_K,
material; and the ground truth slope_deg, roughness_m, hazard on the two finest
levels), blocks.csv, the finest level as a PLY mesh, previews/*.png (hillshade,
slope, temperature, hazard), manifest.json (digest, levels, blocks) and
timings.json. Two runs with the same scene and seed write byte-identical files,
timings.json (wall-clock build and write times) aside.

Exit codes: 0 done, 2 bad arguments or a bad scene/DEM (one line on stderr).
Also runnable as `python -m sensor_server.terrain.cli`.
"""
from __future__ import annotations

import argparse
import sys
import time
import warnings

__all__ = ["main_terrain", "build_parser"]


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):   # one line, no usage dump
        raise _UsageError(message)


def build_parser(prog: str = "tigerstripe terrain") -> argparse.ArgumentParser:
    p = _Parser(prog=prog, description="Build a scene's nested terrain and write levels, ground truth, "
                                       "mesh, previews and a manifest.")
    p.add_argument("scene", help="scene TOML file (e.g. scenes/baghdad_sulcus.toml)")
    p.add_argument("--out", required=True, help="output directory (created; files in it are overwritten)")
    p.add_argument("--format", choices=("geotiff", "npz"), default="geotiff", help="level file format")
    p.add_argument("--seed", type=int, default=None, help="override the scene seed")
    p.add_argument("--no-mesh", action="store_true", help="skip the PLY mesh of the finest level")
    p.add_argument("--mesh-stride", type=int, default=1, metavar="N",
                   help="subsample the PLY mesh by N (a power of two; 1: every vertex, about 160 MB for 2049^2)")
    p.add_argument("--no-previews", action="store_true", help="skip the PNG previews")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    return p


def main_terrain(argv=None, prog: str = "tigerstripe terrain") -> int:
    from pathlib import Path

    try:
        args = build_parser(prog).parse_args(argv)
    except _UsageError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except SystemExit as exc:   # --help
        return int(exc.code or 0)
    from scenes.schema import SceneWarning, load_scene, replace_seed

    from .export import export_terrain
    from .levels import build_terrain

    if args.mesh_stride < 1 or args.mesh_stride & (args.mesh_stride - 1):
        print(f"{prog}: error: --mesh-stride: must be a power of two >= 1, got {args.mesh_stride}", file=sys.stderr)
        return 2
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"{prog}: error: --out: {out} exists and is not a directory", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", SceneWarning)
            scene = load_scene(args.scene)
            if args.seed is not None:
                scene = replace_seed(scene, args.seed)
        if not args.quiet:
            for w in caught:
                print(f"warning: {w.message}", file=sys.stderr)
        t_load = time.perf_counter() - t0
        terrain = build_terrain(scene, progress=not args.quiet)
        t1 = time.perf_counter()
        timings = {"load_scene": t_load, **terrain.timings_s}
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            print(f"{prog}: error: --out: cannot create {out}: {exc.strerror}", file=sys.stderr)
            return 2
        manifest = export_terrain(terrain, scene, out, fmt=args.format, mesh=not args.no_mesh,
                                  previews=not args.no_previews, timings_s=timings, mesh_stride=args.mesh_stride)
        t_export = time.perf_counter() - t1
    except ValueError as exc:   # SceneError, DEM errors: one line, no traceback
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:      # unwritable --out, disk full
        print(f"{prog}: error: --out: cannot write {exc.filename or out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    if not args.quiet:
        m = manifest
        print(f"terrain {m['scene']} seed {m['seed']}: {len(m['levels'])} levels, {m['block_count']} blocks, "
              f"digest {m['digest'][:16]}, built in {terrain.timings_s.get('total', 0):.1f} s, "
              f"written in {t_export:.1f} s to {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main_terrain())
