"""`tigerstripe terrain` (main_terrain), export determinism, and DEM input."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from scenes.schema import SceneWarning, load_scene
from sensor_server.terrain import build_terrain
from sensor_server.terrain.cli import main_terrain
from sensor_server.terrain.dem import load_dem

ROOT = Path(__file__).resolve().parents[2]
SMALL = ROOT / "scenes" / "test_small.toml"


@pytest.fixture(scope="module")
def small():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)
        return load_scene(SMALL)


def _hashes(d: Path) -> dict:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob("*")) if p.is_file()}


def test_cli_writes_byte_identical_files_twice(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main_terrain([str(SMALL), "--out", str(a), "--quiet"]) == 0
    assert main_terrain([str(SMALL), "--out", str(b), "--quiet"]) == 0
    ha, hb = _hashes(a), _hashes(b)
    assert set(ha) == set(hb)
    kinds = {Path(k).suffix for k in ha}
    assert {".tif", ".png", ".ply", ".csv", ".json"} <= kinds
    # Only the documented timing file may differ; the manifest is byte-identical.
    assert {k for k in ha if ha[k] != hb[k]} <= {"timings.json"}
    assert ha["manifest.json"] == hb["manifest.json"]
    ma = json.loads((a / "manifest.json").read_text())
    assert "timings_s" not in ma and ma["timings_file"] == "timings.json"
    assert len(ma["levels"]) == 3 and ma["block_count"] > 0
    timings = json.loads((a / "timings.json").read_text())
    assert timings["total"] > 0 and all(v >= 0 for v in timings.values())


def test_geotiff_levels_are_georeferenced_and_round_trip(tmp_path, small):
    import rasterio
    out = tmp_path / "o"
    assert main_terrain([str(SMALL), "--out", str(out), "--quiet", "--no-previews", "--no-mesh"]) == 0
    t = build_terrain(small)
    m = json.loads((out / "manifest.json").read_text())
    for info, L in zip(m["levels"], t.levels):
        with rasterio.open(out / info["file"]) as ds:
            assert ds.count == 4 and ds.descriptions[0] == "height_m"
            tags = ds.tags()
            assert tags["LEVEL"] == L.name and float(tags["SPACING_M"]) == L.spacing_m
            assert tags["SEED"] == str(small.seed) and "scene ENU at lat" in tags["FRAME"]
            h = ds.read(1)[::-1]
            np.testing.assert_array_equal(h, L.height_m)
            # pixel centre of vertex [0, 0] (bottom-left) sits at the level origin
            x, y = ds.xy(ds.height - 1, 0)
            assert (x, y) == pytest.approx(L.origin_m)
            assert ds.crs is not None and "ortho" in ds.crs.to_proj4()
    assert m["digest"] and "ground_truth_file" in m["levels"][-1]


def test_cli_npz_format_and_mesh(tmp_path, small):
    import trimesh
    out = tmp_path / "n"
    assert main_terrain([str(SMALL), "--out", str(out), "--quiet", "--format", "npz", "--no-previews"]) == 0
    t = build_terrain(small)
    with np.load(out / "levels" / "2_site.npz") as z:
        np.testing.assert_array_equal(z["height_m"], t.levels[-1].height_m)
        assert json.loads(bytes(z["metadata_json"]).decode())["LEVEL"] == "site"
        assert tuple(z["origin_m"]) == t.levels[-1].origin_m
    mesh = trimesh.load(out / "site.ply", process=False)
    assert len(mesh.vertices) >= t.levels[-1].n ** 2
    assert mesh.face_normals[: 2 * 256 * 256, 2].min() > 0      # surface triangles face up


def test_cli_seed_override_changes_the_digest(tmp_path):
    assert main_terrain([str(SMALL), "--out", str(tmp_path / "s1"), "--quiet", "--no-previews", "--no-mesh"]) == 0
    assert main_terrain([str(SMALL), "--out", str(tmp_path / "s2"), "--quiet", "--no-previews", "--no-mesh",
                         "--seed", "99"]) == 0
    d1, d2 = (json.loads((tmp_path / s / "manifest.json").read_text())["digest"] for s in ("s1", "s2"))
    assert d1 != d2


@pytest.mark.parametrize("argv, needle", [
    (["/nonexistent/scene.toml", "--out", "OUT"], "scene file not found"),
    ([str(SMALL)], "--out"),
    ([str(SMALL), "--out", "OUT", "--format", "jpeg"], "--format"),
    ([str(SMALL), "--out", "OUT", "--seed", "-3"], "seed"),
    ([str(SMALL), "--out", "OUT", "--bogus"], "--bogus"),
    ([str(SMALL), "--out", "OUT", "--mesh-stride", "3"], "--mesh-stride"),
])
def test_cli_bad_input_one_line_exit_2(tmp_path, capsys, argv, needle):
    argv = [a.replace("OUT", str(tmp_path / "o")) for a in argv]
    assert main_terrain(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err and "Traceback" not in err


def test_cli_out_is_a_file_or_unwritable(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main_terrain([str(SMALL), "--out", str(f), "--quiet"]) == 2
    assert "not a directory" in capsys.readouterr().err
    assert main_terrain([str(SMALL), "--out", str(f / "sub"), "--quiet", "--no-previews", "--no-mesh"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--out" in err and len(err.splitlines()) == 1


def test_cli_bad_scene_value_names_key(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(SMALL.read_text().replace("hurst = 0.75", "hurst = 1.5"))
    assert main_terrain([str(bad), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "terrain.hurst" in err and len(err.strip().splitlines()) == 1


def test_module_entry_point_runs(tmp_path):
    r = subprocess.run([sys.executable, "-m", "sensor_server.terrain.cli", str(SMALL), "--out", str(tmp_path / "m"),
                        "--quiet", "--no-previews", "--no-mesh"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([sys.executable, "-m", "sensor_server.terrain.cli", "nope.toml", "--out", str(tmp_path / "m")],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr


# ---------------------------------------------------------------------------
# DEM input


def _dem_scene(small, path, **dem):
    t = small.terrain
    return dataclasses.replace(small, terrain=dataclasses.replace(
        t, base="dem", dem=dataclasses.replace(t.dem, path=str(path), **dem)))


def _ramp_dem(n=65, spacing=16.0):
    y, x = np.mgrid[0:n, 0:n] * spacing
    return (30.0 * np.sin(x / 300.0) + 0.05 * y).astype(np.float32)   # row 0 = south here


def test_dem_npz_base_keeps_its_shape(tmp_path, small):
    dem = _ramp_dem()
    p = tmp_path / "d.npz"
    np.savez(p, height_m=dem[::-1], spacing_m=16.0)     # files are north-first
    scene = _dem_scene(with_sigma(small, 0.0), p)
    t = build_terrain(scene)
    L = t.levels[0]
    got = L.height_m - L.height_m.mean()
    # the regional level (1024 m) lies inside the 1024 m DEM: same relief, same shape
    ref = 30.0 * np.sin((L.x_m[None, :] + 512.0) / 300.0) + 0.05 * (L.y_m[:, None] + 512.0)
    ref = ref - ref.mean()
    assert np.abs(got - ref)[8:-8, 8:-8].max() < 1.0


def with_sigma(scene, s):
    return dataclasses.replace(scene, terrain=dataclasses.replace(scene.terrain, fractal_sigma_m=s))


def test_dem_plus_fractal_adds_only_fine_octaves(tmp_path, small):
    p = tmp_path / "d.npz"
    np.savez(p, elevation=_ramp_dem()[::-1], spacing_m=16.0)
    smooth = build_terrain(_dem_scene(with_sigma(small, 0.0), p)).levels[0].height_m
    rough = build_terrain(_dem_scene(small, p)).levels[0].height_m
    diff = rough - smooth
    # the DEM's 16 m cells fix the coarse shape: the fractal may only add detail finer than that
    assert np.all(diff[::4, ::4] == pytest.approx(0.0, abs=0.05))
    assert np.std(diff) > 0.05


def test_dem_geotiff_round_trip_and_build(tmp_path, small):
    import rasterio
    from rasterio.transform import Affine
    dem = _ramp_dem()
    p = tmp_path / "d.tif"
    with rasterio.open(p, "w", driver="GTiff", width=65, height=65, count=1, dtype="float32",
                       transform=Affine(16.0, 0.0, 1000.0, 0.0, -16.0, 5000.0)) as ds:
        ds.write(dem[::-1], 1)
    r = load_dem(str(p))
    assert r.spacing_x_m == 16.0 and r.spacing_y_m == 16.0
    np.testing.assert_array_equal(r.height_m, dem)
    t = build_terrain(_dem_scene(small, p, relief_m=50.0))
    assert np.ptp(t.levels[0].height_m) == pytest.approx(50.0, abs=6.0)


def test_matplotlib_sample_dem(small):
    r = load_dem("mpl:jacksboro_fault_dem.npz")
    assert r.height_m.shape == (344, 403)
    assert 60 < r.spacing_x_m < 85 and 85 < r.spacing_y_m < 100      # ~74 m x 93 m
    assert r.height_m.min() == pytest.approx(236, abs=2) and r.height_m.max() == pytest.approx(1076, abs=2)
    scene = _dem_scene(small, "mpl:jacksboro_fault_dem.npz", relief_m=90.0, extent_m=1200.0)
    t = build_terrain(scene)
    assert 70 < np.ptp(t.levels[0].height_m) < 120


@pytest.mark.parametrize("make, needle", [
    (lambda d: d / "missing.npz", "not found"),
    (lambda d: _save(d / "b.npy", np.zeros((8, 8), bool)), "integer or floating"),
    (lambda d: _save(d / "c.npy", np.zeros((8, 8), np.complex64)), "integer or floating"),
    (lambda d: _save(d / "n.npy", np.where(np.eye(8) > 0, np.nan, 1.0)), "NaN"),
    (lambda d: _save(d / "s.npy", np.zeros((8, 8))), "spacing_m"),
    (lambda d: _savez(d / "s.npz", height_m=np.zeros((8, 8))), "cell size"),
    (lambda d: _savez(d / "z.npz", height_m=np.zeros((8, 8)), spacing_m=-1.0), "positive"),
    (lambda d: _save(d / "v.npy", np.zeros(8)), "2-D"),
    (lambda d: _text(d / "x.txt"), "file type"),
    (lambda d: _text(d / "x.tif"), "GeoTIFF"),
])
def test_bad_dem_files_are_rejected_with_clear_errors(tmp_path, make, needle):
    p = make(tmp_path)
    with pytest.raises(ValueError, match=needle) as exc:
        load_dem(str(p))
    assert p.name in str(exc.value)


def _save(p, a):
    np.save(p, a)
    return p


def _savez(p, **kw):
    np.savez(p, **kw)
    return p


def _text(p):
    p.write_text("not a dem")
    return p


def test_bad_dem_in_scene_gives_exit_2(tmp_path, capsys):
    scene = tmp_path / "dem.toml"
    text = SMALL.read_text().replace('base = "canyon"', 'base = "dem"\ndem = { path = "nothere.npz" }')
    scene.write_text(text)
    assert main_terrain([str(scene), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "nothere.npz" in err and "not found" in err and len(err.strip().splitlines()) == 1
