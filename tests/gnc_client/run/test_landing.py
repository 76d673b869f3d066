"""One landing as a Gymnasium-style simulation: the reference flight software on the plant,
seeded reset/step, a determinism check, the HDA's gimballed sensing, the star tracker.

The real sensor server (terrain, EGL rendering, open3d Lidar) serves the plant over loopback
sockets; only the number of ticks is cut to keep this fast.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gnc_client.flight import hazard as hda
from gnc_client.client import TruthClient
from gnc_client.embedded_server import ServerAddress
from gnc_client.flight.hda_cycle import hda_dither_offsets_rad
from gnc_client.flight.software import plan_overran
from gnc_client.recorder import RunRecorder
from gnc_client.run.landing import LandingRun
from gnc_client.run.wiring import in_process_plant
from gnc_client.truth.score import touchdown_truth
from scenes.schema import SCENES_DIR, load_scene
from sensor_server.app import build_backends
from sensor_server.daemon import start_in_thread

SCENE = SCENES_DIR / "test_small.toml"
TICKS = 40


@pytest.fixture(scope="module")
def server():
    daemon = start_in_thread(build_backends(load_scene(SCENE)))
    try:
        yield ServerAddress({name: tuple(addr) for name, addr in daemon.addresses.items()})
    finally:
        daemon.stop()


class Landing:
    """A LandingRun on an in-process plant; closes its links on exit. ``rows``: the
    trajectory rows (truth and estimate) as recorded."""

    def __init__(self, address, scene=None, realtime=False, vehicle_model=None):
        self.address = address
        self.scene = scene or load_scene(SCENE)
        self.realtime = realtime
        self.vehicle_model = vehicle_model

    def __enter__(self) -> LandingRun:
        vehicle, feed, blocks = in_process_plant(self.scene, self.address)
        if self.vehicle_model is not None:
            vehicle.model = self.vehicle_model(vehicle.model)
        host, port = self.address.endpoints["truth"]
        self.truth = TruthClient.connect(host, port, "test")
        recorder = RunRecorder(None)
        recorder.rows = []
        recorder.row = recorder.rows.append
        self.vehicle = vehicle
        return LandingRun(self.scene, vehicle, feed, self.truth, recorder, realtime=self.realtime, plant_blocks=blocks)

    def __exit__(self, *exc):
        self.vehicle.close()
        self.truth.close()


def fly(address, seed, ticks=TICKS):
    with Landing(address) as run:
        obs = [run.reset(seed)]
        for _ in range(ticks):
            obs.append(run.step())
        return obs, run


def stack(obs, key):
    return np.array([o[key] for o in obs])


def rows(run, key):
    return np.array([r[key] for r in run.recorder.rows])


def test_same_seed_gives_identical_runs_and_another_seed_does_not(server):
    a, run_a = fly(server, seed=11)
    b, run_b = fly(server, seed=11)
    c, run_c = fly(server, seed=12)
    for key in ("estimate_position_m", "estimate_velocity_m_per_s", "mass_estimate_kg", "t_s"):
        np.testing.assert_array_equal(stack(a, key), stack(b, key), err_msg=key)
    for key in ("x_m", "y_m", "z_m", "vz_m_per_s", "mass_kg", "est_x_m", "nees"):
        np.testing.assert_array_equal(rows(run_a, key), rows(run_b, key), err_msg=key)
    assert not np.array_equal(rows(run_a, "x_m"), rows(run_c, "x_m"))
    # The run moved: the plan exists and the lander descends under control.
    assert run_a.fsw.state.replans >= 1
    assert rows(run_a, "z_m")[-1] < rows(run_a, "z_m")[0]
    assert a[-1]["t_s"] == pytest.approx(TICKS * run_a.dt_s)
    assert len(run_a.recorder.rows) == TICKS


def test_step_after_done_is_refused_and_touchdown_truth_reads_the_ground(server):
    landing = Landing(server)
    with landing as run:
        run.reset(3)
        run.done = True
        with pytest.raises(RuntimeError, match="reset"):
            run.step()
        td = touchdown_truth(landing.truth, np.array([5.0, 10.0, 0.0]), 2.0)
        assert td is not None and 0.0 <= td["slope_rad"] < 1.0


def test_realtime_paces_the_loop_to_the_wall_clock(server):
    import time

    with Landing(server, realtime=True) as run:
        run.reset(5)
        t0 = time.perf_counter()
        for _ in range(15):
            run.step()
        wall = time.perf_counter() - t0
        sim_s = 15 * run.dt_s
        # Never faster than real time.
        assert wall >= 0.95 * sim_s
        # A tick that overruns its dt is counted as a deadline miss and logged: one tick is made slow.
        misses_before = run.deadline_misses
        events = []
        run.fsw.event = lambda kind, **fields: events.append((kind, fields))
        follow = run.fsw._follow_site

        def slow_follow():
            follow()
            time.sleep(1.5 * run.dt_s)

        run.fsw._follow_site = slow_follow
        run.step()
        run.fsw._follow_site = follow
        assert run.deadline_misses == misses_before + 1
        misses = [f for k, f in events if k == "deadline_miss"]
        assert len(misses) == 1 and misses[0]["tick_wall_s"] > misses[0]["dt_s"] == pytest.approx(run.dt_s)
        assert run.summary()["deadline_misses"] == run.deadline_misses


def test_plan_overran_flags_only_far_longer_plans():
    assert plan_overran(399.6, 11.0)          # default scene, campaign run 3: 44 m up, behind the plan
    assert not plan_overran(25.0, 11.0)       # a re-plan a little longer than what was left
    assert not plan_overran(30.0, 5.0)        # under 30 s more
    assert not plan_overran(100.0, 40.0)      # under 3x


def test_hda_dither_offsets_tile_one_beam():
    beam = np.radians(20.0) / 128
    for range_m, k in [(100.0, 1), (300.0, 2), (500.0, 2), (800.0, 3), (2000.0, 3)]:
        off = hda_dither_offsets_rad(range_m, np.radians(20.0), 128, 0.5, 3)
        assert len(off) == k * k, range_m
        # centred, 1/k of a beam apart on both axes, so k x k scans tile one beam's cell
        np.testing.assert_allclose(off.mean(axis=0), 0.0, atol=1e-15)
        steps = np.unique(np.round(off[:, 0] / beam * k, 9))
        if k > 1:
            np.testing.assert_allclose(np.diff(steps), 1.0)
        if k < 3:   # below the cap the mosaic's spacing is under the 0.5 m cell's diagonal
            assert range_m * beam / k <= np.sqrt(2) * 0.5
    assert len(hda_dither_offsets_rad(800.0, np.radians(20.0), 128, 0.5, 1)) == 1


def test_hda_mosaic_fills_the_footprint_cells_a_single_scan_misses(server):
    # test_small: a 32 x 32 Lidar 300 m up spaces its beams 3.3 m apart on a 0.5 m map
    scene = load_scene(SCENE)
    filled = {}
    for k_max in (1, 3):
        sc = dataclasses.replace(scene, hda=dataclasses.replace(scene.hda, scan_dither_max=k_max))
        with Landing(server, scene=sc) as run:
            run.reset(5)
            fsw = run.fsw
            fsw.hda.scans.clear()
            fsw.hda.scan(fsw.nav.estimate(), fsw.state.target_m)
            cloud = fsw.hda.scans[-1]
            grid = hda.GridSpec.centred(fsw.state.target_m[:2], 0.5, (64, 64))
            elev, count = hda.grid_points(cloud, grid)
            filled[k_max] = (int(np.sum(count > 0)), elev)
    n1, e1 = filled[1]
    n3, e3 = filled[3]
    assert n3 >= 5 * max(n1, 1), (n1, n3)
    both = np.isfinite(e1) & np.isfinite(e3)
    if both.any():   # the extra scans see the same ground
        assert np.median(np.abs(e1[both] - e3[both])) < 0.3


def _attitude_error_rad(run) -> float:
    r = run.recorder.rows[-1]
    return float(np.linalg.norm([r["att_err_x_rad"], r["att_err_y_rad"], r["att_err_z_rad"]]))


def test_star_tracker_feeds_the_filter_and_its_failure_is_logged_once(server):
    """[sensors.star_tracker] in the loop: 2 Hz attitude fixes take the 0.2 deg initial attitude
    error to arcseconds; a tracker that fails mid-flight gives one dropout event with the reason."""
    base = load_scene(SCENE)
    results = {}
    for name, tracker in (("off", dataclasses.replace(base.sensors.star_tracker, enabled=False)),
                          ("on", dataclasses.replace(base.sensors.star_tracker, enabled=True, fail_after_s=3.0))):
        scene = dataclasses.replace(base, sensors=dataclasses.replace(base.sensors, star_tracker=tracker))
        with Landing(server, scene=scene) as run:
            events = []
            run.recorder.event = events.append
            run.reset(21)
            err_at_fail = None
            for _ in range(60):     # past the monitor's three silent periods after the failure
                run.step()
                if err_at_fail is None and run.t_s >= 3.0:
                    err_at_fail = _attitude_error_rad(run)
            results[name] = (err_at_fail, run.fsw.nav.update_counts(), events)
    arcsec = np.pi / 180 / 3600
    err_on, counts_on, events_on = results["on"]
    err_off, counts_off, _ = results["off"]
    assert counts_on["attitude"]["accepted"] >= 5 and "attitude" not in counts_off
    assert err_on < 60 * arcsec < err_off
    outages = [e for e in events_on if e.get("sensor") == "star_tracker" and e["kind"] == "dropout"]
    assert len(outages) == 1 and "failed" in outages[0]["reason"] and outages[0]["t_s"] >= 3.0
    # the health monitor names the silence once, a few periods after the last answer
    faults = [e for e in events_on if e["kind"] == "sensor_fault"]
    assert [(e["sensor"], e["mode"]) for e in faults] == [("star_tracker", "failed")]
    assert 3.0 <= faults[0]["t_s"] <= 3.0 + 4.0 / base.sensors.star_tracker.rate_hz


def test_hda_images_look_at_the_target_and_the_camera_keeps_to_sunlit_ground(server):
    """The HDA's camera frame is gimballed onto the target (as the Lidar scan), so it covers the
    map; where the orbital DEM puts the map in a wall's shadow the camera
    looks for no cast-shadow block (test_small's canyon wall stands 16-17 deg high towards the sun)."""
    results = {}
    def lower_sun(elevation_deg):
        def change(model):     # the flight software's view of the sun only: the renderer keeps 20 deg
            sun = np.asarray(model["sun_direction_scene"], float)
            az, e = np.arctan2(sun[1], sun[0]), np.radians(elevation_deg)
            return {**model, "sun_direction_scene": [np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.sin(e)]}
        return change

    for name, elevation_deg in (("sun_20", None), ("sun_10", 10.0)):
        with Landing(server, vehicle_model=None if elevation_deg is None else lower_sun(elevation_deg)) as run:
            events = []
            run.recorder.event = events.append
            run.reset(5)
            results[name] = (run.fsw.hda.last_maps, [e for e in events if e["kind"] == "hda_illumination"], run)
    lit_maps, lit_events, _ = results["sun_20"]
    dark_maps, dark_events, _ = results["sun_10"]
    assert len(lit_events) == 1 and lit_events[0]["sunlit_fraction"] > 0.5, lit_events
    assert len(dark_events) == 1 and dark_events[0]["sunlit_fraction"] == 0.0, dark_events
    assert dark_events[0]["horizon_median_deg"] == pytest.approx(16.5, abs=1.5)
    # The gimballed camera frame covers most of the map from the approach gate (the body-fixed
    # one looks ahead of the lander, past it).
    assert lit_maps.camera_valid.mean() > 0.5
    # In the wall's shadow the camera still measures its variance roughness, but it cannot see
    # cast-shadow blocks: its block density is unknown there.
    assert dark_maps.camera_valid.mean() > 0.5
    assert dark_maps.info["camera_cells_seen"] > 0 and dark_maps.info["camera_cells_sunlit"] == 0
    assert np.isnan(dark_maps.rock_density_camera).all()
    assert not any(b.sensor == "camera" for b in dark_maps.blocks)
    assert 0 < lit_maps.info["camera_cells_sunlit"] <= lit_maps.info["camera_cells_seen"]
    assert np.isfinite(lit_maps.rock_density_camera[lit_maps.camera_valid]).mean() > 0.5


def test_the_flight_software_detects_a_lidar_that_never_came_on_and_flies_on(server):
    """The IM-1 case: the plant fails the Lidar from the start. The flight software is not told;
    its health monitor finds it from the measurements and says so once; the filter flies on
    without a Lidar update and says how much less it knows; the plant's own record of the fault
    stays beside it."""
    from scenes.schema import LidarFault

    base = load_scene(SCENE)
    lidar = dataclasses.replace(base.sensors.lidar, fault=LidarFault(mode="fail"))
    scene = dataclasses.replace(base, sensors=dataclasses.replace(base.sensors, lidar=lidar))
    with Landing(server, scene=scene) as run:
        events = []
        run.recorder.event = events.append
        run.reset(9)
        for _ in range(TICKS):
            run.step()
        counts = run.fsw.nav.update_counts()
        health = run.fsw.health.modes("lidar")
    faults = [e for e in events if e["kind"] == "sensor_fault"]
    assert [(e["sensor"], e["mode"]) for e in faults] == [("lidar", "failed")]
    assert faults[0]["t_s"] <= 4.0 / base.sensors.lidar.rate_hz      # three silent periods, and one more
    assert "failed" in health
    assert not counts.get("dem_fix", {}).get("accepted") and not counts.get("velocity", {}).get("accepted")
    sigma_z = rows(run, "sigma_z_m")
    assert sigma_z[-1] > sigma_z[0]                     # no altimetry: the vertical sigma grows, honestly
    plant_record = [e for e in events if e["kind"] == "fault"]
    assert plant_record == [{"t_s": 0.0, "kind": "fault", "sensor": "lidar", "mode": "fail", "start_s": 0.0,
                             "end_s": plant_record[0]["end_s"]}]
    assert not run.done
