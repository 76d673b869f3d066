"""The project's record: results on disk are organised by what they measured and hold no machine
paths; no tracked file names a round of work or an absolute machine path."""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
# An absolute path of the machine a file was made on: /tmp/..., /work/..., /home/..., /root/...
MACHINE_PATH = re.compile(r"(?:^|[^A-Za-z0-9_.~])/(?:tmp|work|home|root|farm|Users|mnt|var/folders)/[A-Za-z0-9_.]")
# the words are joined here so that this file does not name a round of work itself
ROUND_OF_WORK = re.compile(r"(?<![-\w])(?:ses" + r"sions?|round)[ -]?[0-9]+\b|\bthis ses" + r"sion\b|clos" + r"ing note", re.I)
RESULT_NAME = re.compile(r"^(?P<date>\d{4}-\d{2}-\d{2})_(?P<commit>[0-9a-f]{7,40})_(?P<what>[a-z0-9_]+)\.[a-z0-9.]+$")
TEXT_SUFFIXES = {".py", ".md", ".toml", ".txt", ".json", ".jsonl", ".csv", ".glsl", ".yml", ".yaml", ".cfg", ".sh",
                 ".c", ".h", ".js", ".html", ""}


def tracked_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, timeout=60).stdout
        return [ROOT / p for p in out.decode().split("\0") if p]
    except (OSError, subprocess.SubprocessError):   # not a git checkout (an unpacked sdist): every file
        return [p for p in ROOT.rglob("*") if p.is_file() and ".venv" not in p.parts and ".git" not in p.parts]


def text_of(path: Path) -> str | None:
    if path.suffix not in TEXT_SUFFIXES or not path.is_file():
        return None
    data = path.read_bytes()
    if b"\0" in data:
        return None
    return data.decode("utf-8", errors="replace")


def result_files() -> list[Path]:
    return sorted(p for p in RESULTS.rglob("*") if p.is_file())


def test_results_are_filed_by_scene_date_commit_and_what():
    files = result_files()
    assert files, "bench/results holds the figures docs/validation.md cites"
    scenes = {p.stem for p in (ROOT / "scenes").glob("*.toml")}
    for p in files:
        rel = p.relative_to(RESULTS)
        assert len(rel.parts) == 2 and rel.parts[0] in scenes, f"{rel}: not under bench/results/<scene>/"
        assert RESULT_NAME.match(rel.name), f"{rel}: not named <date>_<commit>_<what>.<ext>"


@pytest.mark.parametrize("path", result_files(), ids=lambda p: str(p.relative_to(RESULTS)))
def test_result_files_hold_no_machine_path(path):
    text = text_of(path)
    if text is None:        # images and other binary results carry no text
        assert path.suffix in {".png", ".npz", ".gif", ".mp4"}, path
        return
    hit = MACHINE_PATH.search(text)
    assert hit is None, f"{path.relative_to(ROOT)}: absolute machine path {text[hit.start():hit.start() + 60]!r}"


def test_no_tracked_file_names_a_round_of_work_or_a_machine_path():
    offenders = []
    for p in tracked_files():
        if "fixtures" in p.parts or p == Path(__file__).resolve():
            continue
        text = text_of(p)
        if text is None:
            continue
        for n, line in enumerate(text.splitlines(), 1):
            if MACHINE_PATH.search(line) or ROUND_OF_WORK.search(line):
                offenders.append(f"{p.relative_to(ROOT)}:{n}: {line.strip()[:120]}")
    assert not offenders, "\n".join(offenders[:20])


def test_version_is_one_number_in_the_package_the_build_and_the_changelog():
    import tomllib

    import tigerstripe

    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert tigerstripe.__version__ == version
    releases = re.findall(r"^## \[(\d+\.\d+\.\d+)\] - \d{4}-\d{2}-\d{2}$", (ROOT / "CHANGELOG.md").read_text(), re.M)
    assert releases and releases[0] == version, releases
