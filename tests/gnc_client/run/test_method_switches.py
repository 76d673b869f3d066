"""Each scene switch of the GN&C's method reaches the component it switches, in the flight
software as it is built at the gate: the LMedS plane fit in the HDA, the shrunk reachability
ellipse, the Lidar-to-DEM fixes, the map-relative fixes, the star tracker and the engine cut-off.

The real sensor server (terrain, EGL rendering, open3d Lidar) serves an in-process plant over
loopback; each case is a reset (the pre-loop HDA and the first plan) and a few ticks.
"""
from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from gnc_client.client import TruthClient
from gnc_client.embedded_server import ServerAddress
from gnc_client.flight import hazard as hda
from gnc_client.recorder import RunRecorder
from gnc_client.run.landing import LandingRun
from gnc_client.run.wiring import in_process_plant
from scenes.schema import SCENES_DIR, load_scene
from sensor_server.app import build_backends
from sensor_server.daemon import start_in_thread

SCENE = SCENES_DIR / "test_small.toml"


def small():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_scene(SCENE)


def switched(scene=None, **sections):
    """``scene`` with keys replaced per section: ``switched(hda={"plane_fit": "lmeds"})``."""
    s = scene or small()
    for name, keys in sections.items():
        s = dataclasses.replace(s, **{name: dataclasses.replace(getattr(s, name), **keys)})
    return s


@pytest.fixture(scope="module")
def server():
    daemon = start_in_thread(build_backends(small()))
    try:
        yield ServerAddress({name: tuple(addr) for name, addr in daemon.addresses.items()})
    finally:
        daemon.stop()


class Flight:
    """A LandingRun of ``scene`` reset with ``seed`` and flown ``ticks`` ticks; ``events`` are
    the run's recorded events."""

    def __init__(self, address, scene, seed=5, ticks=0):
        self.address, self.scene, self.seed, self.ticks = address, scene, seed, ticks

    def __enter__(self) -> LandingRun:
        self.vehicle, feed, blocks = in_process_plant(self.scene, self.address)
        host, port = self.address.endpoints["truth"]
        self.truth = TruthClient.connect(host, port, "test")
        recorder = RunRecorder(None)
        recorder.rows = []
        recorder.row = recorder.rows.append
        recorder.events = []
        recorder.event = recorder.events.append
        run = LandingRun(self.scene, self.vehicle, feed, self.truth, recorder, plant_blocks=blocks)
        run.reset(self.seed)
        for _ in range(self.ticks):
            run.step()
        return run

    def __exit__(self, *exc):
        self.vehicle.close()
        self.truth.close()


@pytest.fixture
def plane_fit_calls(monkeypatch):
    """Counts of the hazard block's least-squares and LMedS plane fits (the real ones run)."""
    calls = {"ls": 0, "lmeds": 0}

    def counted(name, fn):
        def wrapper(*a, **k):
            calls[name] += 1
            return fn(*a, **k)
        return wrapper

    monkeypatch.setattr(hda, "fit_planes_ls", counted("ls", hda.fit_planes_ls))
    monkeypatch.setattr(hda, "fit_planes_lmeds", counted("lmeds", hda.fit_planes_lmeds))
    return calls


def hda_events(run):
    return [e for e in run.recorder.events if e.get("kind") == "hda"]


def test_the_hda_fits_planes_by_least_squares_unless_the_scene_says_lmeds(server, plane_fit_calls):
    with Flight(server, small()) as run:
        assert run.fsw.hda.params.plane_fit == "ls"
        assert plane_fit_calls == {"ls": 1, "lmeds": 0}       # the pre-loop cycle
    for name in ("ls", "lmeds"):
        plane_fit_calls[name] = 0
    with Flight(server, switched(hda={"plane_fit": "lmeds"})) as run:
        fsw = run.fsw
        assert fsw.hda.params.plane_fit == "lmeds"
        assert plane_fit_calls == {"ls": 0, "lmeds": 1}
        cycles = hda_events(run)
        assert len(cycles) == 1 and "error" not in cycles[0], cycles
        # a second cycle on the same sensing draws on: LMedS is seeded once per run
        out = fsw.hda.assess(fsw.nav.estimate(), fsw.state.target_m, pre_loop=False)
        assert out is not None and plane_fit_calls["lmeds"] == 2
        maps_a = out[0]
    with Flight(server, switched(hda={"plane_fit": "lmeds"})) as run:
        fsw = run.fsw
        maps_b = fsw.hda.assess(fsw.nav.estimate(), fsw.state.target_m, pre_loop=False)[0]
    # the same seed, the same LMedS maps (300 m up the 32 x 32 test Lidar's beams are too sparse
    # for a footprint's plane: the fit runs on the points there are and finds none valid)
    assert np.isfinite(maps_a.elevation_m).sum() >= 3
    for name in ("elevation_m", "slope_rad", "roughness_m", "safety"):
        np.testing.assert_array_equal(getattr(maps_a, name), getattr(maps_b, name), err_msg=name)


def test_reach_shrink_scales_the_hdas_reachability_ellipse(server):
    semi = {}
    for shrink in (1.0, 0.5):
        with Flight(server, switched(hda={"reach_shrink": shrink})) as run:
            assert run.fsw.hda.params.reach.shrink == shrink
            info = run.fsw.hda.last_maps.info            # the pre-loop cycle's ellipse
            semi[shrink] = (info["reach_semi_along_m"], info["reach_semi_cross_m"])
    assert semi[1.0][0] > 1.0
    np.testing.assert_allclose(semi[0.5], 0.5 * np.asarray(semi[1.0]), rtol=1e-9)


def test_dem_fix_false_refuses_the_lidar_to_dem_fixes_but_keeps_the_map(server):
    ticks = 25      # three Lidar frames
    with Flight(server, small(), ticks=ticks) as run:
        nav = run.fsw.nav
        assert nav.use_dem_fix and nav.navigator.dem is not None       # the default: DEM fixes on
        on = nav.update_counts()
    with Flight(server, switched(navigation={"dem_fix": False}), ticks=ticks) as run:
        nav = run.fsw.nav
        assert nav.use_dem_fix is False and nav.navigator.dem is None
        # the orbital map still serves the camera fixes and the altimeter's ground height
        assert nav.orbital_map is not None and nav.navigator.terrain_height_fn is not None
        off = nav.update_counts()
    assert sum(on.get("dem_fix", {}).values()) >= 1, on
    assert "dem_fix" not in off and sum(off.get("altimeter", {}).values()) >= 1, off


def test_map_relative_false_flies_without_the_orbital_map(server):
    with Flight(server, switched(navigation={"map_relative": False}), ticks=10) as run:
        nav = run.fsw.nav
        assert nav.orbital_map is None and nav.prior_dem is None
        assert nav.navigator.dem is None and nav.navigator.terrain_height_fn is None
        assert nav.map_fixes == 0
        kinds = {e.get("kind") for e in run.recorder.events}
        assert "prior_map" not in kinds
        # and the HDA knows no orbital horizon either
        assert run.fsw.hda.camera_sunlit is None
    with Flight(server, small()) as run:
        assert run.fsw.nav.orbital_map is not None
        assert "prior_map" in {e.get("kind") for e in run.recorder.events}


def test_star_tracker_off_leaves_no_tracker_anywhere(server):
    base = small()
    off = switched(base, sensors={"star_tracker": dataclasses.replace(base.sensors.star_tracker, enabled=False)})
    on = switched(base, sensors={"star_tracker": dataclasses.replace(base.sensors.star_tracker, enabled=True)})
    counts = {}
    for name, scene in (("off", off), ("on", on)):
        with Flight(server, scene, ticks=12) as run:
            counts[name] = run.fsw.nav.update_counts()
            assert ("star_tracker" in run.fsw.health.sensors) == (name == "on")
    assert "attitude" in str(counts["on"]) or "star" in str(counts["on"]), counts["on"]
    assert "attitude" not in str(counts["off"]) and "star" not in str(counts["off"]), counts["off"]


def test_the_flight_softwares_controller_takes_the_scene_cutoff(server):
    scene = switched(guidance={"terminal_gate_altitude_m": 10.0, "cutoff_altitude_m": 10.0})
    with Flight(server, scene) as run:
        assert run.fsw.controller.params.cutoff_altitude_m == 10.0
        assert run.fsw.controller.params.terminal_gate_altitude_m == 10.0
    with Flight(server, small()) as run:
        assert run.fsw.controller.params.cutoff_altitude_m == 0.0
