"""Independent noise per run on one daemon: the hello's run_seed keys the sensor noise, the orbital
DEM error and the orbital image noise (SPEC.md 9). Real backends on scenes/test_small.toml, loopback."""
from __future__ import annotations

import math

import numpy as np
import pytest

from gnc_client.client import SensorClient, connect_all
from scenes.frames import axis_angle_to_quat
from scenes.schema import SCENES_DIR, load_scene
from sensor_server.app import build_backends
from sensor_server.daemon import start_in_thread
from sensor_server.orbital import orbital_products
from sensor_server.service import noise_key

SCENE = load_scene(SCENES_DIR / "test_small.toml")
DOWN = axis_angle_to_quat([1.0, 0.0, 0.0], math.pi).tolist()
PRIOR = ([0.0, 0.0], 256.0, 4.0, 45.0, 30.0)


@pytest.fixture(scope="module")
def served():
    backends = build_backends(SCENE)
    with start_in_thread(backends) as d:
        yield backends, d


def _prior(d, run_seed, id=0):
    with SensorClient.connect("127.0.0.1", d.ports["camera"], "run-seed-test", run_seed=run_seed) as cam:
        return cam.prior_map(id, *PRIOR)


def test_two_run_seeds_give_different_dem_errors_and_one_seed_the_same_bytes(served):
    backends, d = served
    a1, a2, b = _prior(d, 11), _prior(d, 11), _prior(d, 12)
    assert a1.dem_m.tobytes() == a2.dem_m.tobytes() and a1.image.tobytes() == a2.image.tobytes()
    assert a1.dem_m.tobytes() != b.dem_m.tobytes() and a1.image.tobytes() != b.image.tobytes()
    # the error fields (DEM minus the noiseless DEM) are independent draws: nearly uncorrelated
    clean = orbital_products(backends["camera"].terrain, SCENE, PRIOR[0], *PRIOR[1:], 0, noise=False)["dem_m"]
    ea, eb = (a1.dem_m - clean).ravel(), (b.dem_m - clean).ravel()
    assert np.std(ea) == pytest.approx(a1.dem_sigma_m, rel=0.25) and np.std(eb) == pytest.approx(b.dem_sigma_m, rel=0.25)
    assert abs(np.corrcoef(ea, eb)[0, 1]) < 0.2
    # one id with different run seeds is different, one run seed with different ids too
    assert _prior(d, 11, id=1).dem_m.tobytes() != a1.dem_m.tobytes()


def test_no_run_seed_is_the_request_id_alone_bit_for_bit(served):
    backends, d = served
    plain = _prior(d, None, id=7)
    direct = orbital_products(backends["camera"].terrain, SCENE, PRIOR[0], *PRIOR[1:], 7)
    assert plain.dem_m.tobytes() == direct["dem_m"].tobytes() and plain.image.tobytes() == direct["image"].tobytes()
    keyed = orbital_products(backends["camera"].terrain, SCENE, PRIOR[0], *PRIOR[1:], noise_key(5, 7))
    assert _prior(d, 5, id=7).dem_m.tobytes() == keyed["dem_m"].tobytes()
    assert noise_key(None, 7) == 7 and noise_key(5, 7) != noise_key(6, 7) and 0 <= noise_key(5, 7) < 2**63


def test_capture_noise_follows_the_run_seed(served):
    backends, d = served
    pose = (0.5, [0.0, 0.0, 300.0], DOWN)

    def shot(seed):
        clients = connect_all("127.0.0.1", {s: d.ports[s] for s in ("camera", "thermal", "lidar")}, "rs",
                              run_seed=seed)
        try:
            return {s: c.capture(3, *pose) for s, c in clients.items()}
        finally:
            for c in clients.values():
                c.close()

    a, a2, b, none, none2 = shot(21), shot(21), shot(22), shot(None), shot(None)
    for s in ("camera", "thermal"):
        assert a[s].image.tobytes() == a2[s].image.tobytes(), s
        assert a[s].image.tobytes() != b[s].image.tobytes(), s
        assert none[s].image.tobytes() == none2[s].image.tobytes() != a[s].image.tobytes(), s
    assert a["lidar"].ranges_m.tobytes() == a2["lidar"].ranges_m.tobytes()
    assert a["lidar"].ranges_m.tobytes() != b["lidar"].ranges_m.tobytes()
    # without a run seed the noise is the request id's, as before run seeds (the Lidar has no GL
    # context, so its backend can be called here directly)
    raw = backends["lidar"].capture(pose[0], np.array(pose[1]), np.array(pose[2]), 3)["ranges_m"]
    assert none["lidar"].ranges_m.tobytes() == np.asarray(raw, np.float32).tobytes()


def test_a_landing_link_sends_its_run_seed_in_every_hello():
    from gnc_client.embedded_server import ServerAddress
    from gnc_client.truth.sensor_link import SensorLink
    from test_daemon_fakes import LockedIO, make_backends

    log = LockedIO()
    with start_in_thread(make_backends(), log_stream=log) as d:
        for seed in (101, 202):
            SensorLink(ServerAddress(dict(d.addresses)), run_seed=seed).close()
        SensorLink(ServerAddress(dict(d.addresses))).close()
    hellos = [e["detail"]["run_seed"] for e in log.events() if e["event"] == "hello"]
    assert hellos == [101] * 4 + [202] * 4 + [None] * 4
