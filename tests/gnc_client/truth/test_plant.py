"""The plant: its in-process twin and the socket give the flight software the same measurements;
the real vehicle is drawn away from the nominal one by [lander.dispersion]; the truth side and
the flight software do not import each other."""
from __future__ import annotations

import ast
import dataclasses
import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from gnc_client.dynamics import VehicleParams
from gnc_client.truth.plant import ActuatorCommand, Plant, PlantError
from gnc_client.truth.plant_server import PlantSession
from gnc_client.truth.sensor_link import SensorLink
from gnc_client.truth.vehicle import draw_vehicle, is_dispersed, nominal_vehicle
from gnc_client.vehicle_client import InProcessVehicle, VehicleClient
from scenes.schema import SCENES_DIR, parse_scene

ROOT = Path(__file__).resolve().parents[3]
from .conftest import small_scene  # noqa: E402

SCENE = SCENES_DIR / "test_small.toml"


def small():
    return small_scene()


def session(address, scene=None):
    return PlantSession(scene or small(), lambda run_seed: SensorLink(address, run_seed=run_seed))


def fly(vehicle, seed: int):
    """A reset and three steps of one hovering command sequence; everything the software reads."""
    r = vehicle.reset(seed)
    q = r["handover"]["attitude_wxyz"]
    out = [r["handover"], [(f.sensor, f.t_s, bytes(f.fields.get("data", b"")) or bytes(f.fields.get("points_m", b"")))
                           for f in r["frames"]]]
    for thrust in (150.0, 300.0, 120.0):
        m = vehicle.step(thrust, 0.5, attitude_wxyz=q)
        out.append((m.t_s, m.imu_t_s.copy(), m.imu_delta_v_body_m_per_s.copy(), m.imu_delta_angle_body_rad.copy(),
                    [(f.sensor, f.t_s, bytes(f.fields.get("data", b"")) or bytes(f.fields.get("points_m", b"")))
                     for f in m.frames], m.contact))
    return out


def assert_same(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b)
    else:
        assert a == b


def test_the_in_process_twin_gives_the_sockets_measurements(sensor_server):
    from gnc_client.truth.plant_server import PlantServer

    server = PlantServer(lambda: session(sensor_server)).start()
    try:
        host, port = server.address
        over_socket = VehicleClient.connect(host, port, "twin-test", timeout_s=120)
        try:
            a = fly(over_socket, 9)
        finally:
            over_socket.close()
    finally:
        server.stop()
    twin = InProcessVehicle(session(sensor_server))
    try:
        b = fly(twin, 9)
    finally:
        twin.close()
    assert_same(a, b)


def test_a_refused_command_leaves_the_plant_as_it_was(sensor_server):
    link = SensorLink(sensor_server, run_seed=1)
    try:
        plant = Plant(small(), link)
        with pytest.raises(PlantError, match="before reset"):
            plant.step(ActuatorCommand(100.0), 0.1)
        plant.reset(1)
        before = plant.truth
        for cmd, duration, what in ((ActuatorCommand(-5.0), 0.1, "thrust_N"), (ActuatorCommand(1e6), 0.1, "thrust_N"),
                                    (ActuatorCommand(100.0, (1.0, 1.0, 0.0, 0.0)), 0.1, "attitude_wxyz"),
                                    (ActuatorCommand(100.0), 0.25, "whole number"),
                                    (ActuatorCommand(100.0), 11.0, "duration_s")):
            with pytest.raises(PlantError, match=what):
                plant.step(cmd, duration)
            assert plant.truth is before
        with pytest.raises(PlantError, match="sensor"):
            plant.capture("radar")
    finally:
        link.close()


def dispersed_scene(**sigmas):
    text = SCENE.read_text() + "\n[lander.dispersion]\n" + "".join(f"{k} = {v}\n" for k, v in sigmas.items())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return parse_scene(text, "test_small_dispersed.toml")


def test_the_real_vehicle_is_drawn_per_run_and_the_nominal_is_kept_without_dispersion():
    s = small()
    nominal = nominal_vehicle(s.lander, (1.0, 0.0, 0.0))
    assert not is_dispersed(s.lander.dispersion)
    same = draw_vehicle(nominal, s.lander.dispersion, np.random.default_rng(1))
    assert same.vehicle == nominal and all(np.array_equal(R, np.eye(3)) for R in same.mount_rotation.values())
    d = dispersed_scene(wet_mass_sigma_kg=20.0, thrust_scale_sigma=0.02, isp_sigma_s=5.0, misalignment_sigma_deg=0.5,
                        mount_tilt_sigma_deg=0.2).lander.dispersion
    a = draw_vehicle(nominal, d, np.random.default_rng(7))
    b = draw_vehicle(nominal, d, np.random.default_rng(7))
    c = draw_vehicle(nominal, d, np.random.default_rng(8))
    assert a.vehicle == b.vehicle and a.vehicle != c.vehicle
    for field in ("wet_mass_kg", "isp_s", "thrust_scale", "misalignment_deg"):
        assert getattr(a.vehicle, field) != getattr(nominal, field), field
    angle = math.degrees(math.acos((np.trace(a.mount_rotation["lidar"]) - 1) / 2))
    assert 0 < angle < 2.0
    # over many runs the draws have the spreads asked for
    draws = [draw_vehicle(nominal, d, np.random.default_rng(i)).vehicle for i in range(400)]
    assert np.std([v.wet_mass_kg for v in draws]) == pytest.approx(20.0, rel=0.15)
    assert np.std([v.thrust_scale for v in draws]) == pytest.approx(0.02, rel=0.15)
    assert np.std([v.isp_s for v in draws]) == pytest.approx(5.0, rel=0.15)


def test_the_engine_gain_scales_the_thrust_the_vehicle_produces():
    from gnc_client.dynamics import engine_target_N

    v = VehicleParams(dry_mass_kg=1000.0, wet_mass_kg=1200.0, isp_s=300.0, thrust_min_N=100.0, thrust_max_N=1000.0)
    assert engine_target_N(500.0, True, dataclasses.replace(v, thrust_scale=1.03)) == pytest.approx(515.0)
    with pytest.raises(ValueError, match="thrust_scale"):
        dataclasses.replace(v, thrust_scale=2.0)


def test_the_flight_software_flies_a_vehicle_it_does_not_know(sensor_server):
    from gnc_client.client import TruthClient
    from gnc_client.recorder import RunRecorder
    from gnc_client.run.landing import LandingRun
    from gnc_client.run.wiring import in_process_plant

    scene = dispersed_scene(wet_mass_sigma_kg=20.0, thrust_scale_sigma=0.02, isp_sigma_s=5.0)
    vehicle, feed, blocks = in_process_plant(scene, sensor_server)
    truth = TruthClient.connect(*sensor_server.endpoints["truth"], "test")
    try:
        run = LandingRun(scene, vehicle, feed, truth, RunRecorder(None), plant_blocks=blocks)
        run.reset(3)
        plant, fsw = vehicle._session.plant, run.fsw
        assert plant.vehicle != fsw.nominal
        assert fsw.nominal.wet_mass_kg == scene.lander.wet_mass_kg           # the software's model
        assert plant.truth.mass_kg == plant.vehicle.wet_mass_kg               # the real vehicle
        assert fsw.state.mass_estimate_kg == fsw.nominal.wet_mass_kg
        assert fsw.controller.vehicle is fsw.nominal and plant.params.vehicle is plant.vehicle
        run.step()
        assert feed.all_rows()[-1][14] == plant.truth.mass_kg != fsw.state.mass_estimate_kg
    finally:
        vehicle.close()
        truth.close()


# ---------------------------------------------------------------------- import rules
TRUTH = ROOT / "gnc_client" / "truth"
FLIGHT_MODULES = ("gnc_client.flight", "gnc_client.vehicle_client")
FLIGHT_FILES = [ROOT / "gnc_client" / "flight", ROOT / "gnc_client" / "vehicle_client.py"]


def imported_modules(path: Path, package: str) -> set[str]:
    """Every module a file imports, relative imports resolved against ``package``."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out |= {f"{mod}.{a.name}" for a in node.names}
    return out


def python_files(p: Path) -> list[Path]:
    return sorted(p.rglob("*.py")) if p.is_dir() else [p]


def package_of(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    return ".".join(parts[:-1] if parts[-1] != "__init__" else parts[:-1])


def test_the_truth_side_never_imports_the_flight_software():
    offenders = [(f.name, m) for f in python_files(TRUTH) for m in imported_modules(f, package_of(f))
                 if m.startswith(FLIGHT_MODULES)]
    assert not offenders, offenders


def test_the_flight_software_never_imports_the_truth_side():
    offenders = [(str(f.relative_to(ROOT)), m) for p in FLIGHT_FILES for f in python_files(p)
                 for m in imported_modules(f, package_of(f)) if m.startswith("gnc_client.truth")]
    assert not offenders, offenders


def test_the_import_check_sees_a_forbidden_import(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("from ..flight.navigation import fusion\nimport gnc_client.flight.hazard.maps\n")
    mods = imported_modules(bad, "gnc_client.truth")
    assert "gnc_client.flight.navigation.fusion" in mods and "gnc_client.flight.hazard.maps" in mods
