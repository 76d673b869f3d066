"""A campaign on a real Dask cluster: `dask scheduler` and two `dask worker` processes started from their
command line on loopback, one shared `tigerstripe serve` daemon, and `tigerstripe campaign --scheduler`.
One worker is killed in the middle of a landing; Dask reruns its task on the other, and every run is
recorded exactly once."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from gnc_client.campaign import read_results, run_seed
from gnc_client.embedded_server import free_port_block
from scenes.schema import SCENES_DIR, load_scene

ROOT = Path(__file__).resolve().parents[2]
SCENE = SCENES_DIR / "test_small.toml"
RUNS = 4


class Processes:
    """The processes a test started, each in its own session, killed by their own group id at the end."""

    def __init__(self):
        self.procs: list[subprocess.Popen] = []

    def start(self, cmd, log: Path, env, **kw) -> subprocess.Popen:
        f = open(log, "w", encoding="utf-8")
        try:
            p = subprocess.Popen(cmd, stdout=kw.pop("stdout", f), stderr=f, env=env, cwd=ROOT,
                                 start_new_session=True, text=True, **kw)
        finally:
            f.close()
        self.procs.append(p)
        return p

    def stop_all(self):
        for p in reversed(self.procs):
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            p.wait(timeout=30)
            if p.stdout is not None:
                p.stdout.close()


def wait_for(predicate, timeout_s: float, what: str, poll_s: float = 0.5):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


@pytest.mark.slow
@pytest.mark.timeout(420)  # about 2 minutes on an idle 2-core machine; room for a loaded one
def test_campaign_on_a_dask_cluster_survives_a_killed_worker_and_records_each_run_once(tmp_path):
    from dask.distributed import Client

    env = dict(os.environ, PYTHONPATH=str(ROOT), OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1",
               PYTHONUNBUFFERED="1")
    procs = Processes()
    client = None
    try:
        # One sensor daemon shared by every run (terrain fixed, each run's seed still disperses state and noise).
        # With a token, as a daemon on a non-loopback address must have; each worker reads the file itself.
        token = tmp_path / "token"
        token.write_text("cluster-test-token\n")
        token.chmod(0o600)
        base = free_port_block()
        server = procs.start([sys.executable, "-m", "tigerstripe.cli", "serve", str(SCENE), "--host", "127.0.0.1",
                              "--base-port", str(base), "--token-file", str(token)], tmp_path / "serve.log", env,
                             stdout=subprocess.PIPE)
        ready = threading.Event()

        def pump(stream, sink: Path):  # the daemon's output to a file, noting its ready line
            with open(sink, "a", encoding="utf-8") as f:
                for line in stream:
                    f.write(line)
                    if line.startswith("ready"):
                        ready.set()

        threading.Thread(target=pump, args=(server.stdout, tmp_path / "serve.out"), daemon=True).start()

        def server_ready():
            assert server.poll() is None, f"tigerstripe serve exited with {server.returncode}"
            return ready.is_set()

        sched_file = tmp_path / "scheduler.json"
        procs.start([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
                     "--no-dashboard", "--scheduler-file", str(sched_file), "--idle-timeout", "600"],
                    tmp_path / "scheduler.log", env)
        address = wait_for(lambda: sched_file.exists() and json.loads(sched_file.read_text() or "{}").get("address"),
                           60, "the scheduler's address")
        assert address.startswith("tcp://127.0.0.1:"), address
        workers = {}
        for name in ("w0", "w1"):
            workers[name] = procs.start(
                [sys.executable, "-m", "dask", "worker", address, "--host", "127.0.0.1", "--nthreads", "1",
                 "--no-nanny", "--no-dashboard", "--name", name, "--death-timeout", "60",
                 "--local-directory", str(tmp_path / name)], tmp_path / f"{name}.log", env)
        client = Client(address, timeout="30s")
        client.wait_for_workers(2, timeout=60)
        wait_for(server_ready, 120, "the sensor daemon's ready line")

        out = tmp_path / "campaign"
        campaign = procs.start([sys.executable, "-m", "tigerstripe.cli", "campaign", str(SCENE), "--scheduler", address,
                                "--server", f"127.0.0.1:{base}", "--token-file", str(token), "--runs", str(RUNS),
                                "--out", str(out), "--quiet"],
                               tmp_path / "campaign.log", env)

        def processing_on(name):
            info = client.scheduler_info(n_workers=-1)["workers"]
            addr = [a for a, w in info.items() if w.get("name") == name]
            return [k for k in client.processing().get(addr[0], ()) if str(k).startswith("landing-")] if addr else []

        # Kill w1 in the middle of its second landing: after the first results are in, so that the lost
        # work is a run already under way and the survivor's rerun is what finishes it.
        wait_for(lambda: len(read_results(out)) >= 1, 200, "the first finished run")

        def unfinished_on_w1():
            done = {r["run"] for r in read_results(out)}
            return sorted(int(str(k).split("-")[2]) for k in processing_on("w1") if int(str(k).split("-")[2]) not in done)

        # A run w1 holds that is still unfinished 3 s later (well into its landing; on a fast machine
        # the run seen first may already be done by then, so look again).
        lost = []
        for _ in range(20):
            wait_for(unfinished_on_w1, 120, "w1's next landing")
            time.sleep(3.0)
            lost = unfinished_on_w1()
            if lost:
                break
        assert lost, "w1 never held an unfinished landing to lose"
        assert not {r["run"] for r in read_results(out)} & set(lost), "the run finished before the kill"
        os.killpg(workers["w1"].pid, signal.SIGKILL)
        workers["w1"].wait(timeout=30)

        assert campaign.wait(timeout=330) == 0, (tmp_path / "campaign.log").read_text()[-3000:]
        records = [json.loads(ln) for ln in (out / "results.jsonl").read_text().splitlines() if ln.strip()]
        assert sorted(r["run"] for r in records) == list(range(RUNS)), [r["run"] for r in records]
        seed = load_scene(SCENE).seed
        for r in records:
            assert r["seed"] == run_seed(seed, r["run"], "tune") and r["seed_set"] == "tune"
            # every run flew to the end (a lost worker's run was rerun, not recorded as lost)
            assert not str(r.get("failure_reason") or "").startswith(("crashed", "worker lost")), r
            assert "landed" in r and r.get("touchdown_position_m") is not None
        summary = json.loads((out / "summary.json").read_text())
        assert summary["runs"] == RUNS and summary["seed_set"] == "tune"
        # The rerun of the lost run wrote its run directory in full.
        for i in lost:
            assert (out / "runs" / f"run_{i:04d}" / "trajectory.csv").stat().st_size > 0
        # The daemon kept serving through the dropped connection.
        assert server.poll() is None
    finally:
        if client is not None:
            client.close()
        procs.stop_all()
