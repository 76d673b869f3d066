"""Writing a built terrain to disk: GeoTIFF or npz levels, ground truth, blocks,
a PLY mesh, PNG previews and a JSON manifest.

Byte-identical output for identical input is a requirement (runs are compared
by hash): GeoTIFFs carry no date/time tag (GDAL writes none unless asked),
PNGs are written by OpenCV (no timestamp chunks), npz archives are written with
a fixed zip date, PLY through trimesh's binary writer (no time in the header),
JSON with sorted keys. The build and write timings go to ``timings.json``, the one
file documented as differing between runs; every other file, the manifest included, is
byte-identical.

Georeferencing: each GeoTIFF's affine transform maps pixel (col, row) to scene
metres (x east, y north), north up (row 0 is the north edge), with vertex [iy, ix]
at the centre of pixel (ix, n-1-iy). The CRS is a local orthographic projection
on the body's mean sphere centred on the site's latitude/longitude, which is the
scene's ENU tangent plane to first order; the tag FRAME says so in words.
"""
from __future__ import annotations

import io
import json
import math
import zipfile
from pathlib import Path

import numpy as np

from .layers import slope_rad
from .levels import NestedTerrain, terrain_digest

__all__ = ["export_terrain", "write_level_geotiff", "write_level_npz", "FORMATS"]

FORMATS = ("geotiff", "npz")
LEVEL_BANDS = ("height_m", "albedo", "temperature_K", "material")
GT_BANDS = ("slope_deg", "roughness_m", "hazard")


def _frame_text(scene) -> str:
    return (f"scene ENU at lat {scene.site.latitude_deg:.6f} deg, lon {scene.site.longitude_deg:.6f} deg "
            f"on {scene.body.name} (x east, y north, z up, metres)")


def _crs(scene):
    from rasterio.crs import CRS
    R = scene.body_constants.mean_radius_m
    proj = (f"+proj=ortho +lat_0={scene.site.latitude_deg} +lon_0={scene.site.longitude_deg} "
            f"+x_0=0 +y_0=0 +R={R} +units=m +no_defs")
    try:
        return CRS.from_proj4(proj)
    except Exception:   # a PROJ build without ortho: keep the tags, drop the CRS
        return None


def _transform(L):
    from rasterio.transform import Affine
    x0, x1, y0, y1 = L.bounds_m
    s = L.spacing_m
    return Affine(s, 0.0, x0 - s / 2, 0.0, -s, y1 + s / 2)


def _tags(scene, L, seed: int) -> dict:
    return {"LEVEL": L.name, "SPACING_M": repr(L.spacing_m), "SCENE": scene.scene.name, "SEED": str(seed),
            "FRAME": _frame_text(scene), "ORIGIN_M": f"{L.origin_m[0]!r} {L.origin_m[1]!r}",
            "VERTEX_CONVENTION": "vertex [iy, ix] at pixel centre (col ix, row n-1-iy)"}


def write_level_geotiff(path: Path, scene, L, seed: int, bands: dict) -> None:
    import rasterio
    names = list(bands)
    data = np.stack([np.asarray(bands[k], dtype=np.float32)[::-1] for k in names])
    profile = dict(driver="GTiff", width=L.n, height=L.n, count=len(names), dtype="float32",
                   transform=_transform(L), crs=_crs(scene), tiled=True, blockxsize=256, blockysize=256,
                   compress="deflate", zlevel=1, predictor=3, interleave="band")   # level 1: half the time, same size here
    with rasterio.open(path, "w", **profile) as ds:
        ds.write(data)
        ds.update_tags(**_tags(scene, L, seed))
        for i, k in enumerate(names, start=1):
            ds.set_band_description(i, k)


def _write_npz(path: Path, arrays: dict) -> None:
    # np.savez stamps the zip entries with the current time; fix it.
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for k in sorted(arrays):
            buf = io.BytesIO()
            np.save(buf, np.asarray(arrays[k]), allow_pickle=False)
            info = zipfile.ZipInfo(k + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())


def write_level_npz(path: Path, scene, L, seed: int, bands: dict) -> None:
    meta = _tags(scene, L, seed)
    arrays = {k: v for k, v in bands.items()}
    arrays.update(origin_m=np.asarray(L.origin_m, dtype=np.float64), spacing_m=np.float64(L.spacing_m),
                  metadata_json=np.frombuffer(json.dumps(meta, sort_keys=True).encode(), dtype=np.uint8))
    _write_npz(path, arrays)


def _downsample(a: np.ndarray, max_px: int) -> np.ndarray:
    step = max(1, int(math.ceil(a.shape[0] / max_px)))
    return a[::step, ::step]


def _colour(a: np.ndarray, cmap: str, lo: float, hi: float) -> np.ndarray:
    from matplotlib import colormaps
    t = np.clip((np.asarray(a, dtype=np.float64) - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    rgba = colormaps[cmap](t, bytes=True)
    return np.ascontiguousarray(rgba[::-1, :, 2::-1])   # north up, RGB -> BGR for OpenCV


def _hillshade(z: np.ndarray, spacing_m: float, azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    gy, gx = np.gradient(z.astype(np.float64), spacing_m)
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    sun = np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])
    nrm = np.stack([-gx, -gy, np.ones_like(gx)])
    nrm /= np.linalg.norm(nrm, axis=0)
    return np.clip(np.tensordot(sun, nrm, axes=1), 0.0, 1.0)


def write_previews(out: Path, scene, t: NestedTerrain, max_px: int = 1024) -> list[str]:
    import cv2
    written = []
    gts = {g.level_name: g for g in t.ground_truth}
    for L in t.levels:
        step = max(1, int(math.ceil(L.n / max_px)))
        z = L.height_m[::step, ::step]
        sp = L.spacing_m * step
        # cartographic convention (light from the north-west, 45 deg up), not the scene's
        # sun: at a 12 deg sun a whole canyon flank is black and shows nothing
        hs = _hillshade(z, sp, 315.0, 45.0)
        imgs = {
            "hillshade": _colour(hs, "gray", 0.0, 1.0),
            "slope": _colour(np.degrees(slope_rad(z, sp)), "viridis", 0.0, 45.0),
            "temperature": _colour(L.temperature_K[::step, ::step], "inferno",
                                   scene.terrain.temperature.background_K, scene.terrain.temperature.vent_K),
        }
        if L.name in gts:
            imgs["hazard"] = _colour(gts[L.name].hazard_mask[::step, ::step].astype(np.float32), "RdYlGn_r", 0.0, 1.0)
        for kind, img in imgs.items():
            p = out / f"{L.name}_{kind}.png"
            if not cv2.imwrite(str(p), img):
                raise OSError(f"{p}: cannot write PNG")
            written.append(str(p))
    return written


def write_mesh_ply(path: Path, t: NestedTerrain, level: int, stride: int = 1) -> None:
    import trimesh
    V, F = t.level_mesh(level, hole=False, stride=stride)
    mesh = trimesh.Trimesh(vertices=V.astype(np.float64), faces=F, process=False)
    data = trimesh.exchange.ply.export_ply(mesh, encoding="binary", include_attributes=False)
    path.write_bytes(data)


def export_terrain(t: NestedTerrain, scene, out_dir, fmt: str = "geotiff", mesh: bool = True,
                   previews: bool = True, timings_s: dict | None = None, mesh_stride: int = 1) -> dict:
    """Write everything under out_dir; returns the manifest (also written as manifest.json)."""
    if fmt not in FORMATS:
        raise ValueError(f"--format: must be one of {list(FORMATS)}, got {fmt!r}")
    out = Path(out_dir)
    (out / "levels").mkdir(parents=True, exist_ok=True)
    files: list[str] = []
    ext = ".tif" if fmt == "geotiff" else ".npz"
    writer = write_level_geotiff if fmt == "geotiff" else write_level_npz
    gts = {g.level_name: g for g in t.ground_truth}
    level_info = []
    for i, L in enumerate(t.levels):
        p = out / "levels" / f"{i}_{L.name}{ext}"
        writer(p, scene, L, t.seed, {"height_m": L.height_m, "albedo": L.albedo,
                                     "temperature_K": L.temperature_K, "material": L.material.astype(np.float32)})
        files.append(str(p.relative_to(out)))
        info = {"index": i, "name": L.name, "spacing_m": L.spacing_m, "n": L.n, "extent_m": L.extent_m,
                "bounds_m": list(L.bounds_m), "file": str(p.relative_to(out)),
                "height_range_m": [float(L.height_m.min()), float(L.height_m.max())],
                "material_fraction": {k: float(np.mean(L.material == v)) for k, v in
                                      (("snow", 0), ("ice", 1), ("block", 2))}}
        if L.name in gts:
            g = gts[L.name]
            gp = out / "levels" / f"{i}_{L.name}_groundtruth{ext}"
            writer(gp, scene, L, t.seed, {"slope_deg": np.degrees(g.slope_rad), "roughness_m": g.roughness_m,
                                          "hazard": g.hazard_mask.astype(np.float32)})
            files.append(str(gp.relative_to(out)))
            info["ground_truth_file"] = str(gp.relative_to(out))
            info["hazard_fraction"] = float(np.mean(g.hazard_mask))
        level_info.append(info)
    bp = out / "blocks.csv"
    with open(bp, "w", encoding="utf-8", newline="\n") as f:
        f.write("x_m,y_m,z_base_m,diameter_m,height_m\n")
        for b in t.blocks_array:
            f.write(",".join(f"{v:.4f}" for v in b) + "\n")
    files.append("blocks.csv")
    if mesh:
        mp = out / f"{t.levels[-1].name}.ply"
        write_mesh_ply(mp, t, len(t.levels) - 1, mesh_stride)
        files.append(mp.name)
    if previews:
        (out / "previews").mkdir(exist_ok=True)
        files += [str(Path(p).relative_to(out)) for p in write_previews(out / "previews", scene, t)]
    manifest = {
        "scene": scene.scene.name, "scene_file": Path(scene.source_path).name if scene.source_path else "",
        "seed": t.seed, "digest": terrain_digest(t), "format": fmt, "frame": _frame_text(scene),
        "levels": level_info, "block_count": len(t.blocks),
        "plume_sources_m": {n: [float(v) for v in p] for n, p in zip(t.plume_names, t.plume_sources_m)},
        "files": sorted(files),
        # wall-clock figures vary from run to run, so they live apart from the deterministic manifest
        "timings_file": TIMINGS_FILE,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    write_timings(out, timings_s or {})
    return manifest


TIMINGS_FILE = "timings.json"


def write_timings(out: Path, timings_s: dict) -> None:
    """Build and write times in seconds: the one output that is not deterministic."""
    (Path(out) / TIMINGS_FILE).write_text(
        json.dumps({k: round(float(v), 3) for k, v in timings_s.items()}, indent=2, sort_keys=True) + "\n",
        encoding="utf-8")
