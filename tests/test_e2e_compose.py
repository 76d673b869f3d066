"""What docker/docker-compose.yml describes, run without Docker (CI has no engine).

The server and the landing run are separate processes started with the same
commands as the compose services (a token, a fixed base port), talking TCP
only; the compose healthcheck script must see the server healthy first. The
flow runs twice: over loopback, and with the server and the GN&C in two
separate Linux network namespaces joined by a veth pair (as two containers on
a compose network are), the server bound to its namespace's address.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gnc_client.embedded_server import free_port_block

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "scenes" / "test_small.toml"


class NetnsPair:
    """Two network namespaces joined by a veth pair: the server's and the GN&C's."""

    def __init__(self, tag: str):
        self.srv, self.gnc = f"ts-srv-{tag}", f"ts-gnc-{tag}"
        octet = 16 + os.getpid() % 200
        self.srv_ip, self.gnc_ip = f"10.77.{octet}.1", f"10.77.{octet}.2"
        cmds = [["ip", "netns", "add", self.srv], ["ip", "netns", "add", self.gnc],
                ["ip", "link", "add", f"v{tag}s", "type", "veth", "peer", "name", f"v{tag}g"],
                ["ip", "link", "set", f"v{tag}s", "netns", self.srv], ["ip", "link", "set", f"v{tag}g", "netns", self.gnc]]
        for ns, dev, ip in ((self.srv, f"v{tag}s", self.srv_ip), (self.gnc, f"v{tag}g", self.gnc_ip)):
            cmds += [["ip", "-n", ns, "link", "set", "lo", "up"], ["ip", "-n", ns, "addr", "add", f"{ip}/30", "dev", dev],
                     ["ip", "-n", ns, "link", "set", dev, "up"]]
        try:
            for c in cmds:
                subprocess.run(c, check=True, capture_output=True, text=True, timeout=30)
        except (subprocess.CalledProcessError, OSError) as exc:
            self.close()
            raise OSError(f"cannot set up network namespaces: {getattr(exc, 'stderr', '') or exc}") from None

    def run_in(self, ns: str) -> list[str]:
        return ["ip", "netns", "exec", ns]

    def close(self) -> None:
        for ns in (self.srv, self.gnc):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)


def _netns_or_skip(tag: str) -> NetnsPair:
    if shutil.which("ip") is None or os.geteuid() != 0:
        pytest.skip("network namespaces need root and iproute2's ip (the Makefile installs iproute2)")
    try:
        return NetnsPair(tag)
    except OSError as exc:
        pytest.skip(str(exc))


@pytest.mark.slow
@pytest.mark.parametrize("network", ["loopback", "netns"])
def test_server_and_landing_as_separate_processes(tmp_path, network):
    token = tmp_path / "token.txt"
    token.write_text("e2e-secret-token\n")
    token.chmod(0o600)  # the server refuses a token file others can read
    base = free_port_block()
    if network == "netns":
        pair = _netns_or_skip(str(os.getpid() % 100000))
        host, srv_wrap, gnc_wrap = pair.srv_ip, pair.run_in(pair.srv), pair.run_in(pair.gnc)
    else:
        pair, host, srv_wrap, gnc_wrap = None, "127.0.0.1", [], []
    try:
        _compose_flow(tmp_path, token, base, host, srv_wrap, gnc_wrap)
    finally:
        if pair is not None:
            pair.close()


def _compose_flow(tmp_path, token, base, host, srv_wrap, gnc_wrap):
    server = subprocess.Popen(
        srv_wrap + [sys.executable, "-m", "tigerstripe.cli", "serve", str(SCENE), "--host", host,
                    "--base-port", str(base), "--token-file", str(token)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        deadline = time.monotonic() + 180
        healthy = False
        while time.monotonic() < deadline and server.poll() is None:
            hc = subprocess.run(gnc_wrap + [sys.executable, str(ROOT / "docker" / "healthcheck.py"), host,
                                            str(base + 3), str(token)], capture_output=True, text=True, timeout=30)
            if hc.returncode == 0:
                healthy = True
                break
            time.sleep(1.0)
        assert healthy, f"server never became healthy: {server.poll()} {server.stderr.read() if server.poll() is not None else ''}"
        # Without the token the server refuses the hello.
        hc = subprocess.run(gnc_wrap + [sys.executable, str(ROOT / "docker" / "healthcheck.py"), host, str(base + 3)],
                            capture_output=True, text=True, timeout=30)
        assert hc.returncode == 1
        if gnc_wrap:   # separate network stacks: the server is not on the GN&C side's loopback
            hc = subprocess.run(gnc_wrap + [sys.executable, str(ROOT / "docker" / "healthcheck.py"), "127.0.0.1",
                                            str(base + 3), str(token)], capture_output=True, text=True, timeout=30)
            assert hc.returncode != 0
        out = tmp_path / "landing"
        land = subprocess.run(
            gnc_wrap + [sys.executable, "-m", "tigerstripe.cli", "land", str(SCENE), "--server", f"{host}:{base}",
                        "--token-file", str(token), "--out", str(out), "--quiet"],
            capture_output=True, text=True, timeout=600, cwd=ROOT)
        # The small scene's end-to-end landing must succeed, not merely finish.
        assert land.returncode == 0, land.stderr[-3000:]
        assert "Traceback" not in land.stderr
        summary = json.loads((out / "summary.json").read_text())
        for key in ("landed", "landing_error_m", "distance_to_nominal_m", "touchdown_position_m",
                    "touchdown_velocity_m_per_s", "touchdown_slope_deg", "touchdown_on_hazard", "fuel_used_kg",
                    "nav_position_error_at_touchdown_m", "retargets", "sim_time_s", "wall_time_s", "seed", "scene",
                    "versions", "failure_reason"):
            assert key in summary, key
        assert summary["landed"] is True
        assert summary["touchdown_slope_deg"] is not None
        assert 0 < summary["fuel_used_kg"] < 250
        assert summary["success"] is True, summary.get("failure_reason")
        assert summary["distance_to_nominal_m"] <= 50.0
        assert (out / "trajectory.csv").stat().st_size > 1000
        assert (out / "events.jsonl").read_text().count('"kind": "plan"') >= 1
        assert (out / "report.html").exists()
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            rc = server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
            rc = None
    assert rc == 0
