"""`tigerstripe land` at the edge: bad arguments, and SIGTERM stops the embedded server."""
from __future__ import annotations

import hashlib
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCENE = ROOT / "scenes" / "test_small.toml"


@pytest.mark.parametrize("args, fragment", [
    (["--target", "1,2,3"], "--target must be X,Y"),
    (["--target", "east,north"], "--target must be X,Y"),
    (["--seed", "-4"], "--seed must be a non-negative integer"),
    (["--server", "localhost"], "--server must be HOST:BASEPORT"),
    (["--token-file", "/nonexistent/token"], "--token-file"),
])
def test_bad_arguments_are_one_clear_line(args, fragment, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "tigerstripe.cli", "land", str(SCENE), "--out", str(tmp_path / "o"),
                           "--quiet", *args], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 2
    assert fragment in proc.stderr
    assert "Traceback" not in proc.stderr


def servers_of(parent_pid: int) -> list[str]:
    """PIDs of `tigerstripe serve` processes whose parent is ``parent_pid`` (from /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmdline = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if int(fields[1]) == parent_pid and " serve " in cmdline:
            found.append(stat.parent.name)
    return found


def start_landing_with_embedded_server(tmp_path):
    """A `land` process, once its embedded server has served it; returns it and the server pids."""
    out = tmp_path / "run"
    land = subprocess.Popen([sys.executable, "-m", "tigerstripe.cli", "land", str(SCENE), "--out", str(out),
                             "--quiet", "--no-report"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
    log = out / "server.log"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (log.exists() and '"hello"' in log.read_text()):
        time.sleep(0.5)
    assert log.exists() and '"hello"' in log.read_text(), "the embedded server never served the landing"
    server_pids = servers_of(land.pid)
    assert server_pids
    return land, server_pids


def test_sigterm_stops_the_embedded_server(tmp_path):
    land, server_pids = start_landing_with_embedded_server(tmp_path)
    land.send_signal(signal.SIGTERM)
    assert land.wait(timeout=60) == 128 + signal.SIGTERM
    time.sleep(1.0)
    alive = [p for p in server_pids if Path(f"/proc/{p}").exists()]
    assert not alive, f"embedded server still running: {alive}"


def test_embedded_server_does_not_outlive_a_killed_landing(tmp_path):
    land, server_pids = start_landing_with_embedded_server(tmp_path)
    land.kill()  # SIGKILL: no clean-up runs in the landing process
    land.wait(timeout=30)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and any(Path(f"/proc/{p}").exists() for p in server_pids):
        time.sleep(0.5)
    assert not any(Path(f"/proc/{p}").exists() for p in server_pids), "orphaned embedded server"


@pytest.mark.slow
def test_a_landing_on_the_small_scene_ends_with_its_summary_and_no_resource_warning(tmp_path):
    """What a user's first run prints: the summary line on stdout, and no unclosed file or pipe."""
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-W", "always::ResourceWarning", "-m", "tigerstripe.cli", "land",
                           str(SCENE), "--out", str(out), "--quiet", "--no-report"],
                          capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "ResourceWarning" not in proc.stderr and "unclosed" not in proc.stderr, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["success"] is True and summary["landed"] is True
    # the run directory names the scene as given, with its digest, and keeps the scene's text
    recorded = json.loads((out / "summary.json").read_text())
    assert not Path(recorded["scene"]).is_absolute()
    assert recorded["scene_sha256"] == hashlib.sha256(SCENE.read_bytes()).hexdigest()
    assert (out / "scene.toml").read_bytes() == SCENE.read_bytes()
