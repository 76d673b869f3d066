"""The daemon as a process: ready line, JSON log lines, SIGTERM; the `serve` arguments; the
dependency-free example client."""
from __future__ import annotations

import ast
import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gnc_client.client import SensorClient, connect_all, parse_ready_line
from sensor_server.daemon import main_serve, start_in_thread
from test_daemon_fakes import DOWN_WXYZ, make_backends

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent

CHILD = f"""
import sys
sys.path.insert(0, {str(HERE)!r})
from test_daemon_fakes import make_backends
from sensor_server.daemon import serve
serve(make_backends(seed=2), base_port=0)
"""


def test_process_ready_line_logs_and_sigterm():
    proc = subprocess.Popen([sys.executable, "-c", CHILD], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=ROOT)
    try:
        line = proc.stdout.readline()
        addrs = parse_ready_line(line)
        assert list(addrs) == ["camera", "thermal", "lidar", "truth"]
        assert all(h == "127.0.0.1" and p > 0 for h, p in addrs.values())
        cs = connect_all(None, addrs, "proc-test")
        f = cs["camera"].capture(1, 0.0, [0, 0, 10], DOWN_WXYZ)
        want = make_backends(seed=2)["camera"].capture(0.0, np.array([0, 0, 10.0]), np.array(DOWN_WXYZ), 1)["data"]
        np.testing.assert_array_equal(f.image, want)
        for c in cs.values():
            c.close()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc == 0
    assert proc.stdout.read() == ""  # exactly one line on stdout
    events = [json.loads(x) for x in proc.stderr.read().splitlines()]
    for ev in events:
        assert set(ev) == {"ts", "event", "sensor", "peer", "detail"}
    kinds = [ev["event"] for ev in events]
    assert kinds.count("listening") == 4 and "ready" in kinds and kinds[-1] == "shutdown"
    assert kinds.count("connect") == 4 and kinds.count("hello") == 4


def test_sigint_also_stops_cleanly():
    proc = subprocess.Popen([sys.executable, "-c", CHILD], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True, cwd=ROOT)
    try:
        parse_ready_line(proc.stdout.readline())
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("argv, words", [
    (["scene.toml", "--host", "0.0.0.0"], "requires a token"),
    (["no/such/scene.toml"], "scene file not found"),
    (["scene.toml", "--base-port", "70000"], "base_port"),
    (["scene.toml", "--max-frame-mib", "0"], "--max-frame-mib"),
    (["scene.toml", "--token-file", "EMPTY"], "non-empty token"),
    (["scene.toml", "--token-file", "no/such/token"], "cannot read"),
    (["scene.toml", "--token-file", "OPEN"], "mode 0644 lets group or others read"),
    (["scene.toml", "--token-file", "GROUP"], "mode 0640 lets group or others read"),
    (["scene.toml", "--workers", "0"], "--workers"),
    (["scene.toml", "--hello-timeout-s", "0"], "--hello-timeout-s"),
    (["scene.toml", "--max-connections", "0"], "--max-connections"),
    (["scene.toml", "--reply-budget-mib", "-1"], "--reply-budget-mib"),
])
def test_serve_arguments_are_checked_before_anything_starts(tmp_path, monkeypatch, capsys, argv, words):
    empty = tmp_path / "empty.token"
    empty.write_text("  \n")
    empty.chmod(0o600)
    files = {"EMPTY": empty}
    for name, mode in (("OPEN", 0o644), ("GROUP", 0o640)):
        files[name] = tmp_path / f"{name}.token"
        files[name].write_text("secret-token\n")
        files[name].chmod(mode)
    argv = [str(files[a]) if a in files else a for a in argv]
    monkeypatch.chdir(tmp_path)
    assert main_serve(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("tigerstripe serve: error:") and words in err


def test_minimal_example_client_needs_only_socket_struct_msgpack():
    src = (ROOT / "examples" / "minimal_client.py").read_text()
    imported = set()
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.Import):
            imported |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            imported.add(node.module.split(".")[0])
    assert imported <= {"socket", "struct", "sys", "msgpack"}, imported
    with start_in_thread(make_backends(seed=6)) as d:
        for sensor in ("camera", "thermal", "lidar"):
            out = subprocess.run([sys.executable, "-I", str(ROOT / "examples" / "minimal_client.py"), "127.0.0.1",
                                  str(d.ports[sensor])], capture_output=True, text=True, timeout=30, cwd="/")
            assert out.returncode == 0, out.stderr
            assert f"sensor={sensor}" in out.stdout
            if sensor == "camera":
                with SensorClient.connect("127.0.0.1", d.ports["camera"], "t") as cam:
                    f = cam.capture(1, 0.0, [0.0, 0.0, 50.0], DOWN_WXYZ)
                assert f"32x24 uint8 mean={f.image.mean():.3f}" in out.stdout
            if sensor == "lidar":
                assert "count=256 mean_z_m=150.000" in out.stdout
