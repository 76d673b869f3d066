"""The installable package: `python -m build` makes an sdist and a wheel holding every file of the packages
(code, shaders, scenes, rule tables, the protocol spec), and the installed wheel flies `test_small` by name
from outside the checkout, with the tigerstripe code and data taken from the wheel alone."""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import tarfile
import tomllib
import zipfile
from pathlib import Path, PurePosixPath

import pytest

import tigerstripe

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
VERSION = PYPROJECT["project"]["version"]
# The top-level packages the build ships, from pyproject's own find rules ("scenes", "scenes.*" -> scenes).
PACKAGES = sorted({pat.split(".")[0] for pat in PYPROJECT["tool"]["setuptools"]["packages"]["find"]["include"]})


def project_files() -> list[str]:
    """Files of a checkout (tracked, and new ones not ignored), as POSIX paths relative to the root."""
    try:
        out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                             capture_output=True, check=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError) as exc:
        pytest.fail(f"the packaging test lists the source tree with git, which failed: {exc}")
    return sorted(p for p in out.decode().split("\0") if p and (ROOT / p).is_file())


def runtime_files() -> list[str]:
    """Every file under the package directories: what the code may load at run time, all of which must ship."""
    files = [p for p in project_files() if PurePosixPath(p).parts[0] in PACKAGES
             and "__pycache__" not in PurePosixPath(p).parts and not p.endswith(".pyc")]
    assert any(p.endswith(".vert") for p in files) and "protocol/SPEC.md" in files, "package tree not found"
    return files


def run(cmd, **kw) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, capture_output=True, text=True, **kw)
    assert proc.returncode == 0, f"{cmd} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """`python -m build` (sdist, then the wheel from the sdist) on a copy of the checkout, offline."""
    base = tmp_path_factory.mktemp("build")
    src = base / "src"
    for rel in project_files():
        dest = src / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, dest)
    dist = base / "dist"
    # No build isolation: the build back end comes from the test extras, so the test needs no network.
    proc = run([sys.executable, "-m", "build", "--no-isolation", "--outdir", str(dist), str(src)], timeout=300)
    sdists, wheels = sorted(dist.glob("*.tar.gz")), sorted(dist.glob("*.whl"))
    assert len(sdists) == 1 and len(wheels) == 1, sorted(dist.iterdir())
    return {"sdist": sdists[0], "wheel": wheels[0], "log": proc.stdout + proc.stderr}


def test_build_makes_an_sdist_and_a_wheel_of_this_version_without_deprecation_warnings(built):
    assert built["wheel"].name == f"tigerstripe-{VERSION}-py3-none-any.whl"
    assert built["sdist"].name == f"tigerstripe-{VERSION}.tar.gz"
    # The SPDX license string needs no License classifier and no deprecated table form.
    bad = [line for line in built["log"].splitlines() if re.search(r"deprecat|licen[cs]e", line, re.I)
           and not line.startswith(("adding ", "copying "))]
    assert not bad, "\n".join(bad)
    with zipfile.ZipFile(built["wheel"]) as z:
        metadata = z.read(f"tigerstripe-{VERSION}.dist-info/METADATA").decode()
    assert "License-Expression: Apache-2.0" in metadata


def test_the_wheel_and_the_sdist_hold_every_file_of_the_packages_and_nothing_else(built):
    expected = set(runtime_files())
    with zipfile.ZipFile(built["wheel"]) as z:
        in_wheel = {n for n in z.namelist() if not n.startswith(f"tigerstripe-{VERSION}.dist-info/")}
    missing = sorted(expected - in_wheel)
    assert not missing, f"runtime files missing from the wheel (add them to [tool.setuptools.package-data]): {missing}"
    extra = sorted(in_wheel - expected)
    assert not extra, f"files in the wheel that are not in the source tree's packages: {extra}"
    prefix = f"tigerstripe-{VERSION}/"
    with tarfile.open(built["sdist"]) as t:
        in_sdist = {m.name[len(prefix):] for m in t.getmembers() if m.isfile() and m.name.startswith(prefix)}
    missing = sorted(expected - in_sdist)
    assert not missing, f"runtime files missing from the sdist: {missing}"
    assert "pyproject.toml" in in_sdist and "README.md" in in_sdist


def _site_packages(python: Path) -> Path:
    out = run([str(python), "-I", "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], timeout=60)
    return Path(out.stdout.strip())


@pytest.mark.slow
def test_the_installed_wheel_flies_a_shipped_scene_by_name_from_outside_the_checkout(built, tmp_path):
    venv = tmp_path / "venv"
    assert not venv.resolve().is_relative_to(ROOT)
    # Nothing of the checkout on the path: PYTHONPATH (as the suite may run with) would show pip and Python its code.
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env.update(OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    run([sys.executable, "-m", "venv", "--without-pip", str(venv)], timeout=120, env=env)
    python = venv / "bin" / "python"
    # tigerstripe from the wheel alone; no index, no dependencies fetched.
    run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-index", "-q",
         str(built["wheel"])], timeout=300, env=env, cwd=tmp_path)
    # The third-party dependencies come from this interpreter's site-packages, appended after the fresh
    # venv's own (a plain path line: the .pth files there, such as an editable finder, stay inactive).
    paths = sysconfig.get_paths()
    (_site_packages(python) / "_tigerstripe_test_deps.pth").write_text(
        "\n".join(sorted({paths["purelib"], paths["platlib"]})) + "\n", encoding="utf-8")

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    assert not elsewhere.resolve().is_relative_to(ROOT)
    where = run([str(python), "-c", "import json, os, importlib.metadata as m, tigerstripe, scenes, protocol, "
                 "sensor_server, gnc_client; print(json.dumps({'cwd': os.getcwd(), 'version': m.version('tigerstripe'), "
                 "'files': [p.__file__ for p in (tigerstripe, scenes, protocol, sensor_server, gnc_client)]}))"],
                cwd=elsewhere, env=env, timeout=120)
    info = json.loads(where.stdout)
    assert info["version"] == VERSION
    assert not Path(info["cwd"]).resolve().is_relative_to(ROOT)
    for f in info["files"]:
        assert Path(f).resolve().is_relative_to(venv.resolve()), f"{f} does not come from the installed wheel"

    script = venv / "bin" / "tigerstripe"
    version = run([str(script), "--version"], cwd=elsewhere, env=env, timeout=60)
    assert version.stdout.strip() == f"tigerstripe {tigerstripe.__version__}"

    out = tmp_path / "run"
    proc = subprocess.run([str(script), "land", "test_small", "--out", str(out), "--quiet", "--no-report"],
                          cwd=elsewhere, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode in (0, 1), f"land failed ({proc.returncode}):\n{proc.stderr[-3000:]}"
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["landed"] is True, result
    assert proc.returncode == (0 if result["success"] else 1)
    # The scene flown is the one shipped in the wheel, copied beside the records.
    shipped = _site_packages(python) / "scenes" / "test_small.toml"
    assert (out / "scene.toml").read_bytes() == shipped.read_bytes()
    assert (out / "trajectory.csv").is_file()
