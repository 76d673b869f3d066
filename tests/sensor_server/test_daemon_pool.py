"""Fair service: the worker pool (--workers N) and the prior_map lane, with the fake backends."""
from __future__ import annotations

import functools
import os
import threading
import time

import numpy as np
import pytest

from gnc_client.client import RemoteError, SensorClient, TruthClient
from protocol import errors as E
from sensor_server.daemon import start_in_thread
from sensor_server.pool import llvmpipe_threads
from test_daemon_fakes import DOWN_WXYZ, make_backends


class SlowPriorCamera:
    """The fake camera plus a prior_map that takes prior_s (like a large orbital map), and a capture
    id that kills its worker process (a crashing backend)."""

    sensor = "camera"

    def __init__(self, inner, prior_s: float):
        self.inner, self.prior_s = inner, prior_s

    def model(self):
        return self.inner.model()

    def capture(self, t_s, position_m, attitude_wxyz, request_id):
        if request_id == 666:
            os._exit(3)
        return self.inner.capture(t_s, position_m, attitude_wxyz, request_id)

    def prior_map(self, centre_m, extent_m, spacing_m, sun_az, sun_el, request_id):
        time.sleep(self.prior_s)
        n = int(round(extent_m / spacing_m))
        rng = np.random.default_rng(request_id)
        return {"origin_m": [float(centre_m[0]) - extent_m / 2, float(centre_m[1]) - extent_m / 2],
                "spacing_m": spacing_m, "image": rng.random((n, n), np.float32),
                "dem_m": rng.normal(0.0, 1.0, (n, n)).astype(np.float32), "dem_sigma_m": 1.0,
                "sun_direction_scene": [0.0, 0.0, 1.0]}


def slow_backends(camera_delay_s: float = 0.0, prior_s: float = 0.1) -> dict:
    b = make_backends(seed=5, camera_delay_s=camera_delay_s)
    b["camera"] = SlowPriorCamera(b["camera"], prior_s)
    return b


def _capture_all(port: int, ids, **kw):
    with SensorClient.connect("127.0.0.1", port, "pool-test", **kw) as c:
        return [c.capture(i, 0.1 * i, [1.0, 2.0, 30.0], DOWN_WXYZ) for i in ids]


def test_two_workers_give_the_bytes_of_one_and_count_frames_once():
    one = {}
    with start_in_thread(make_backends(seed=5)) as d:
        for i, f in zip(range(1, 9), _capture_all(d.ports["camera"], range(1, 9))):
            one[i] = f.image.tobytes()
        seeded_one = _capture_all(d.ports["thermal"], [4], run_seed=99)[0].image.tobytes()
    with start_in_thread(None, backend_factory=functools.partial(make_backends, seed=5), workers=2) as d:
        frames = []
        threads = [threading.Thread(target=lambda k=k: frames.extend(_capture_all(d.ports["camera"], range(1 + 4 * k, 5 + 4 * k))))
                   for k in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert sorted(f.frame_index for f in frames) == list(range(8))  # numbered once, across connections
        for f in frames:
            assert f.image.tobytes() == one[f.id]
        assert _capture_all(d.ports["thermal"], [4], run_seed=99)[0].image.tobytes() == seeded_one
        with TruthClient.connect("127.0.0.1", d.ports["truth"], "pool-test") as t:
            assert t.heights([[1.0, 2.0]])[0] == -100.0
            with pytest.raises(RemoteError) as e:
                t.hazard_patch([0.0, 0.0], 1e5, 1.0)
            assert e.value.code == E.BAD_FIELD  # a backend's refusal crosses the process boundary


def _parallel_wall_s(port: int, clients: int, per_client: int) -> float:
    t0 = time.perf_counter()
    threads = [threading.Thread(target=_capture_all, args=(port, range(100 * k, 100 * k + per_client)))
               for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    return time.perf_counter() - t0


def test_two_workers_serve_two_clients_of_one_sensor_at_once():
    # each capture sleeps 0.3 s in the backend: one worker serves the two clients one after the other
    with start_in_thread(None, backend_factory=functools.partial(slow_backends, 0.3), workers=1) as d:
        serial = _parallel_wall_s(d.ports["camera"], 2, 3)
    with start_in_thread(None, backend_factory=functools.partial(slow_backends, 0.3), workers=2) as d:
        parallel = _parallel_wall_s(d.ports["camera"], 2, 3)
    assert serial > 1.7 and parallel < 0.75 * serial, (serial, parallel)


@pytest.mark.parametrize("workers", [1, 2])
def test_a_slow_prior_map_does_not_sit_in_front_of_captures(workers):
    kw = {"backend_factory": functools.partial(slow_backends, 0.0, 1.5), "workers": workers}
    with start_in_thread(None, **kw) as d:
        port = d.ports["camera"]
        got = {}

        def prior():
            with SensorClient.connect("127.0.0.1", port, "prior") as c:
                t0 = time.perf_counter()
                got["prior"] = c.prior_map(1, [0.0, 0.0], 64.0, 4.0, 0.0, 45.0)
                got["prior_s"] = time.perf_counter() - t0

        t = threading.Thread(target=prior)
        t.start()
        time.sleep(0.3)  # the prior map is being computed now
        t0 = time.perf_counter()
        frames = _capture_all(port, range(1, 6))
        capture_s = time.perf_counter() - t0
        t.join(30)
    assert len(frames) == 5 and capture_s < 0.5, capture_s   # not 1.2 s behind the map
    assert got["prior_s"] >= 1.4 and got["prior"].dem_m.shape == (16, 16)


def test_a_worker_that_dies_is_reported_and_the_other_keeps_serving():
    with start_in_thread(None, backend_factory=functools.partial(slow_backends), workers=2) as d:
        with SensorClient.connect("127.0.0.1", d.ports["camera"], "crash") as c:
            with pytest.raises(RemoteError) as e:
                c.capture(666, 0.0, [1.0, 2.0, 30.0], DOWN_WXYZ)
            assert e.value.code == E.INTERNAL and "exited" in e.value.message
            for i in range(4):  # the surviving worker answers
                assert c.capture(i, 0.0, [1.0, 2.0, 30.0], DOWN_WXYZ).image.shape == (24, 32)
            assert c.prior_map(2, [0.0, 0.0], 32.0, 4.0, 0.0, 45.0).dem_m.shape == (8, 8)
        for i in range(4):  # every lane of the dead worker is retired, not just the one that saw it die
            assert _capture_all(d.ports["thermal"], [i])[0].image.shape == (16, 20)


@pytest.mark.parametrize("workers, cores, threads", [(2, 2, 0), (3, 2, 0), (2, 3, 0), (2, 4, 2), (3, 8, 2),
                                                     (2, 16, 8), (16, 16, 0)])
def test_each_worker_gets_its_share_of_the_cores_for_llvmpipe(workers, cores, threads):
    assert llvmpipe_threads(workers, cores) == threads


class EnvCamera:
    """The fake camera, its hello model saying the LP_NUM_THREADS its process sees."""

    sensor = "camera"

    def __init__(self, inner):
        self.inner = inner

    def model(self):
        return {**self.inner.model(), "lp_num_threads": os.environ.get("LP_NUM_THREADS")}

    def capture(self, *args, **kw):
        return self.inner.capture(*args, **kw)


def env_backends() -> dict:
    b = make_backends(seed=5)
    b["camera"] = EnvCamera(b["camera"])
    return b


@pytest.mark.parametrize("given", [None, "3"])
def test_workers_set_llvmpipe_threads_unless_the_environment_does(monkeypatch, given):
    if given is None:
        monkeypatch.delenv("LP_NUM_THREADS", raising=False)
    else:
        monkeypatch.setenv("LP_NUM_THREADS", given)
    with start_in_thread(None, backend_factory=env_backends, workers=2) as d:
        with SensorClient.connect("127.0.0.1", d.ports["camera"], "env") as c:
            seen = c.model["lp_num_threads"]
    assert seen == (str(llvmpipe_threads(2)) if given is None else given)


def test_serve_with_two_workers_on_a_real_scene():
    """`python -m sensor_server.daemon SCENE --workers 2`: each worker builds the scene's backends
    (terrain, GL renderers, Lidar); the same request gives the same bytes from either worker."""
    import subprocess
    import sys
    from pathlib import Path

    from gnc_client.client import parse_ready_line

    root = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen([sys.executable, "-m", "sensor_server.daemon", "scenes/test_small.toml", "--base-port",
                             "0", "--workers", "2"], cwd=root, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)
    try:
        addrs = parse_ready_line(proc.stdout.readline())
        host, port = addrs["camera"]
        pose = (0.5, [10.0, -20.0, 300.0], [0.0, 1.0, 0.0, 0.0])
        out = []

        def grab():
            with SensorClient.connect(host, port, "two-workers", timeout_s=120.0) as c:
                out.append([c.capture(5, *pose).image.tobytes() for _ in range(3)])

        threads = [threading.Thread(target=grab) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(180)
        assert len(out) == 2 and len({b for frames in out for b in frames}) == 1
        with SensorClient.connect(host, port, "two-workers", timeout_s=120.0) as c:
            assert c.prior_map(1, [0.0, 0.0], 128.0, 4.0, 45.0, 30.0).dem_m.shape == (32, 32)
        proc.terminate()
        assert proc.wait(30) == 0
        # one worker (threads in the daemon, llvmpipe on every core) renders the same bytes
        one = subprocess.Popen([sys.executable, "-m", "sensor_server.daemon", "scenes/test_small.toml",
                                "--base-port", "0"], cwd=root, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                               text=True, env={k: v for k, v in os.environ.items() if k != "LP_NUM_THREADS"})
        try:
            host, port = parse_ready_line(one.stdout.readline())["camera"]
            with SensorClient.connect(host, port, "one-worker", timeout_s=120.0) as c:
                assert c.capture(5, *pose).image.tobytes() == out[0][0]
        finally:
            one.terminate()
            one.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
