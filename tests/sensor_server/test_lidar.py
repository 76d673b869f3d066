"""Lidar backend against analytic surfaces: a tilted plane, a step edge, and the test scene.

Outside truth here is the closed-form ray/plane intersection, the known plane
height, and the statistics of the configured noise (Gaussian sigma along the
ray, Bernoulli dropout).
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from protocol.errors import POSE_INVALID, RequestError
from scenes.frames import axis_angle_to_quat, quat_multiply, quat_to_matrix
from scenes.schema import load_scene
from sensor_server.lidar import (
    rotate_by_rotvec,
    LidarBackend,
    LidarModel,
    TerrainRayCaster,
    beam_directions,
    beam_time_offsets_s,
    subray_directions,
)

ROOT = Path(__file__).resolve().parents[2]
SCENE = load_scene(ROOT / "scenes" / "test_small.toml")

# Tilted plane z = A x + B y + C (slope ~ 17 deg), over a 400 m square.
A, B, C = 0.25, -0.15, 10.0


def grid_mesh(x_m: np.ndarray, y_m: np.ndarray, z_m: np.ndarray):
    """Vertex grid (ny, nx) -> vertices (V, 3), triangles counter-clockwise from above."""
    X, Y = np.meshgrid(x_m, y_m)
    v = np.stack([X.ravel(), Y.ravel(), z_m.ravel()], 1).astype(np.float32)
    nx, ny = len(x_m), len(y_m)
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1))
    a = (j * nx + i).ravel()
    b, c, d = a + 1, a + nx, a + nx + 1
    t = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]).astype(np.int32)
    return v, t


@dataclasses.dataclass(frozen=True)
class AnalyticTerrain:
    """NestedTerrain-shaped: one level, analytic height, custom mesh."""

    height_fn: object
    mesh: tuple
    bounds_m: tuple = (-200.0, 200.0, -200.0, 200.0)

    @property
    def levels(self):
        return (None,)

    def height_m(self, x_m, y_m):
        x = np.asarray(x_m, dtype=float)
        y = np.asarray(y_m, dtype=float)
        xmin, xmax, ymin, ymax = self.bounds_m
        inside = (x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax)
        return np.where(inside, self.height_fn(x, y), np.nan)

    def level_mesh(self, i, hole=True, stride=1):
        return self.mesh


def plane_terrain() -> AnalyticTerrain:
    x = np.linspace(-200.0, 200.0, 41)
    X, Y = np.meshgrid(x, x)
    return AnalyticTerrain(lambda x, y: A * x + B * y + C, grid_mesh(x, x, A * X + B * Y + C))


def step_terrain() -> AnalyticTerrain:
    """z = 0 for x < 0, z = -5 for x >= 0: a vertical wall along x = 0."""
    x_left = np.array([-200.0, 0.0])
    x_right = np.array([0.0, 200.0])
    y = np.array([-200.0, 200.0])
    v1, t1 = grid_mesh(x_left, y, np.zeros((2, 2)))
    v2, t2 = grid_mesh(x_right, y, np.full((2, 2), -5.0))
    # The wall: a quad from (0, y, 0) down to (0, y, -5).
    v3 = np.array([[0, -200, 0], [0, 200, 0], [0, 200, -5], [0, -200, -5]], dtype=np.float32)
    t3 = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
    v = np.concatenate([v1, v2, v3])
    t = np.concatenate([t1, t2 + len(v1), t3 + len(v1) + len(v2)])
    return AnalyticTerrain(lambda x, y: np.where(x < 0, 0.0, -5.0), (v, t))


def model(**kw) -> LidarModel:
    base = dict(mode="flash", width=32, height=24, fov_rad=math.radians(30.0), range_sigma_m=0.0,
                range_min_m=1.0, range_max_m=2000.0, beam_divergence_rad=0.0, subrays=1,
                dropout_probability=0.0, return_mode="nearest", scan_period_s=0.5, rate_hz=1.0)
    base.update(kw)
    return LidarModel(**base)


def nadir_quat(tilt_rad: float = 0.0, yaw_rad: float = 0.0) -> np.ndarray:
    """Sensor z straight down (optical x east, y south), tilted about scene y, then yawed."""
    q_down = axis_angle_to_quat([1.0, 0.0, 0.0], math.pi)  # optical z -> scene -z
    q = quat_multiply(axis_angle_to_quat([0.0, 1.0, 0.0], tilt_rad), q_down)
    return quat_multiply(axis_angle_to_quat([0.0, 0.0, 1.0], yaw_rad), q)


def make_backend(terrain, **kw) -> LidarBackend:
    return LidarBackend(SCENE, terrain, model=model(**kw), caster=TerrainRayCaster([terrain.level_mesh(0)]))


def to_scene(points_sensor, position_m, q):
    return np.asarray(points_sensor, float) @ quat_to_matrix(q).T + position_m


# ---------------------------------------------------------------- geometry, no noise
def test_flash_ranges_match_analytic_plane_intersection():
    terr = plane_terrain()
    lidar = make_backend(terr)
    pos = np.array([12.0, -7.0, 150.0])
    q = nadir_quat(0.3, 0.4)
    frame = lidar.capture(0.0, pos, q, request_id=1)
    assert frame["ranges_m"].shape == (24, 32) and frame["ranges_m"].dtype == np.float32
    r = frame["ranges_m"].astype(float)
    # Closed form: p + t d on z = A x + B y + C.
    d_scene = beam_directions(lidar.lidar).reshape(-1, 3) @ quat_to_matrix(q).T
    n = np.array([A, B, -1.0])
    t = -(pos @ n + C) / (d_scene @ n)
    assert np.all(np.isfinite(r))
    np.testing.assert_allclose(r.reshape(-1), t, atol=1e-3, rtol=0)
    assert frame["count"] == 24 * 32 and frame["points_m"].shape == (24 * 32, 3)


def test_flash_beam_directions_follow_the_documented_pinhole():
    m = model(width=5, height=3, fov_rad=math.radians(40.0))
    d = beam_directions(m)
    f = 2.5 / math.tan(math.radians(20.0))
    u, v = 4, 0
    expect = np.array([(u - 2.0) / f, (v - 1.0) / f, 1.0])
    np.testing.assert_allclose(d[v, u], expect / np.linalg.norm(expect), atol=1e-15)
    wire = LidarBackend(SCENE, plane_terrain(), model=m, caster=TerrainRayCaster([plane_terrain().mesh])).model()
    assert wire["f_px"] == pytest.approx(f) and wire["cx_px"] == 2.0 and wire["cy_px"] == 1.0
    for key in ("fov_rad", "range_sigma_m", "range_min_m", "range_max_m", "beam_divergence_rad", "subrays",
                "dropout_probability", "return_mode", "mode", "width", "height", "directions"):
        assert key in wire


def test_points_in_sensor_frame_lie_on_the_plane_with_configured_sigma():
    sigma = 0.05
    terr = plane_terrain()
    lidar = make_backend(terr, width=128, height=128, range_sigma_m=sigma)
    pos = np.array([0.0, 0.0, 120.0])
    q = nadir_quat(-0.2, 1.0)
    frame = lidar.capture(0.0, pos, q, request_id=42)
    p = to_scene(frame["points_m"], pos, q)
    dz = p[:, 2] - terr.height_m(p[:, 0], p[:, 1])
    # The range error e along d moves the point by e * d; its vertical distance
    # to the plane is |e d.n| / |n_z| with n = (A, B, -1): scale to range units.
    d_unit = (p - pos) / np.linalg.norm(p - pos, axis=1, keepdims=True)
    n = np.array([A, B, -1.0])
    e = dz * -n[2] / (d_unit @ n)  # signed range error, metres along the ray
    assert abs(np.mean(np.abs(e)) / sigma - math.sqrt(2 / math.pi)) < 0.03  # E|e| = 0.798 sigma
    assert np.mean(np.abs(e) < 4 * sigma) > 0.999
    assert abs(np.std(e) / sigma - 1.0) < 0.03
    assert abs(np.mean(e)) < 4 * sigma / math.sqrt(len(e))


def test_dropout_fraction_matches_probability():
    p = 0.2
    lidar = make_backend(plane_terrain(), width=100, height=100, dropout_probability=p)
    frame = lidar.capture(0.0, np.array([0.0, 0.0, 100.0]), nadir_quat(), request_id=3)
    n = 100 * 100
    lost = np.isnan(frame["ranges_m"]).sum()
    assert abs(lost / n - p) < 3 * math.sqrt(p * (1 - p) / n)
    assert frame["count"] == n - lost


def test_range_gates_cut_returns():
    lidar = make_backend(plane_terrain(), range_min_m=1.0, range_max_m=100.0)
    frame = lidar.capture(0.0, np.array([0.0, 0.0, 100.0]), nadir_quat(0.4), request_id=4)
    r = frame["ranges_m"]
    assert np.isnan(r).any() and np.isfinite(r).any()
    assert np.nanmax(r) <= 100.0


def test_divergence_on_a_step_edge_nearest_vs_mean():
    terr = step_terrain()
    pos = np.array([0.0, 0.0, 50.0])
    q = nadir_quat()
    # One beam straight down on the edge x = 0; 20 mrad at 50 m is a 1 m footprint.
    kw = dict(width=1, height=1, fov_rad=0.01, beam_divergence_rad=0.02, subrays=8)
    near = make_backend(terr, return_mode="nearest", **kw).capture(0.0, pos, q, 1)["ranges_m"][0, 0]
    mean = make_backend(terr, return_mode="mean", **kw).capture(0.0, pos, q, 1)["ranges_m"][0, 0]
    slant = 50.0 / math.cos(math.atan(math.tan(0.01) / math.sqrt(2)))  # sub-rays sit off the axis
    assert near == pytest.approx(slant, abs=1e-3)
    assert 51.0 < mean < 54.0  # some sub-rays reach the lower floor at 55 m
    # Off the edge both modes see one floor (the ring is symmetric about the axis on a plane).
    pos2 = np.array([-3.0, 0.0, 50.0])
    mean2 = make_backend(terr, return_mode="mean", **kw).capture(0.0, pos2, q, 1)["ranges_m"][0, 0]
    assert mean2 == pytest.approx(slant, abs=1e-3)


def test_subray_ring_lies_inside_the_divergence_cone():
    axes = beam_directions(model(width=7, height=5)).reshape(-1, 3)
    sub = subray_directions(axes, 6, 0.01)
    cos = np.einsum("nk,nsk->ns", axes, sub)
    ang = np.arccos(np.clip(cos, -1, 1))
    np.testing.assert_allclose(ang, math.atan(math.tan(0.005) / math.sqrt(2)), rtol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(sub, axis=-1), 1.0, atol=1e-12)


# ---------------------------------------------------------------- scan mode
def test_scan_mode_returns_the_raster_pattern_and_times():
    m = dict(mode="scan", width=16, height=6, fov_rad=math.radians(20.0), scan_period_s=0.48)
    lidar = make_backend(plane_terrain(), **m)
    pos = np.array([5.0, 5.0, 80.0])
    frame = lidar.capture(2.0, pos, nadir_quat(), request_id=9)
    t = frame["time_offset_s"]
    assert t.shape == (6, 16) and t.dtype == np.float32
    dt = 0.48 / 96
    np.testing.assert_allclose(t[0], np.arange(16) * dt, atol=1e-7)
    np.testing.assert_allclose(t[1], (16 + np.arange(16)[::-1]) * dt, atol=1e-7)  # boustrophedon
    assert sorted(t.ravel().tolist()) == pytest.approx((np.arange(96) * dt).tolist(), abs=1e-7)
    # Beam directions: equal angular steps, angle of column i = (i - 7.5) * step.
    d = beam_directions(lidar.lidar)
    step = math.radians(20.0) / 16
    np.testing.assert_allclose(np.arctan2(d[..., 0], d[..., 2])[0], (np.arange(16) - 7.5) * step, atol=1e-12)
    np.testing.assert_allclose(np.arctan2(d[..., 1], d[..., 2])[:, 0], (np.arange(6) - 2.5) * step, atol=1e-12)
    # Points land on the plane (no noise).
    p = to_scene(frame["points_m"], pos, nadir_quat())
    np.testing.assert_allclose(p[:, 2], A * p[:, 0] + B * p[:, 1] + C, atol=2e-3)
    assert frame["count"] == 96 and lidar.model()["beam_dt_s"] == pytest.approx(dt)


def _skew_points_on_the_plane(lidar, frame, pos, q, v, w):
    """Scene points of a scan, each placed with the pose of its own firing time."""
    t = frame["time_offset_s"].reshape(-1).astype(float)
    ok = np.isfinite(frame["ranges_m"].reshape(-1))
    R = quat_to_matrix(q)
    x = rotate_by_rotvec(np.asarray(frame["points_m"], float), t[ok, None] * np.asarray(w)[None, :])
    return x @ R.T + pos + t[ok, None] * np.asarray(v)[None, :]


def test_a_moving_scan_fires_each_beam_from_the_pose_of_its_time():
    # Descending at 20 m/s and rolling at 0.5 rad/s over a 0.5 s scan: placed with the request's
    # pose the points miss the plane by metres; placed with each beam's own pose they lie on it.
    lidar = make_backend(plane_terrain(), mode="scan", width=24, height=12, scan_period_s=0.5)
    pos, q = np.array([5.0, -3.0, 90.0]), nadir_quat(0.1)
    v, w = np.array([2.0, -1.0, -20.0]), np.array([0.5, 0.0, 0.1])
    frame = lidar.capture(1.0, pos, q, 7, velocity_m_per_s=v, angular_rate_rad_per_s=w)
    p = _skew_points_on_the_plane(lidar, frame, pos, q, v, w)
    np.testing.assert_allclose(p[:, 2], A * p[:, 0] + B * p[:, 1] + C, atol=5e-3)
    naive = to_scene(frame["points_m"], pos, q)
    assert np.max(np.abs(naive[:, 2] - (A * naive[:, 0] + B * naive[:, 1] + C))) > 2.0
    # Without motion the frame is the static one, bit for bit; a flash frame ignores motion.
    static = lidar.capture(1.0, pos, q, 7)
    zero = lidar.capture(1.0, pos, q, 7, velocity_m_per_s=np.zeros(3), angular_rate_rad_per_s=np.zeros(3))
    assert zero["ranges_m"].tobytes() == static["ranges_m"].tobytes()
    flash = make_backend(plane_terrain())
    assert (flash.capture(1.0, pos, q, 7, velocity_m_per_s=v, angular_rate_rad_per_s=w)["ranges_m"].tobytes()
            == flash.capture(1.0, pos, q, 7)["ranges_m"].tobytes())


def test_rotate_by_rotvec_matches_scipy():
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(3)
    vec, rv = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    rv[0] = 0.0
    np.testing.assert_allclose(rotate_by_rotvec(vec, rv), Rotation.from_rotvec(rv).apply(vec), atol=1e-12)


def test_scan_motion_over_the_socket():
    from gnc_client.client import SensorClient
    from sensor_server.daemon import start_in_thread

    lidar = make_backend(plane_terrain(), mode="scan", width=12, height=6, scan_period_s=0.4)
    pos, q = np.array([0.0, 0.0, 70.0]), nadir_quat()
    v, w = [0.0, 0.0, -15.0], [0.0, 0.3, 0.0]
    with start_in_thread({"lidar": lidar}) as d, SensorClient.connect("127.0.0.1", d.ports["lidar"], "t") as c:
        fr = c.capture(1, 2.0, pos.tolist(), q.tolist(), velocity_m_per_s=v, angular_rate_rad_per_s=w)
        assert fr.ranges_m.tobytes() == lidar.capture(2.0, pos, q, 1, velocity_m_per_s=v,
                                                      angular_rate_rad_per_s=w)["ranges_m"].astype("<f4").tobytes()
        assert c.capture(3, 2.0, pos.tolist(), q.tolist()).fields["count"] == 72


# ---------------------------------------------------------------- determinism and bad poses
def test_identical_requests_give_identical_bytes_and_ids_differ():
    lidar = make_backend(plane_terrain(), width=64, height=64, range_sigma_m=0.1, dropout_probability=0.05,
                         beam_divergence_rad=0.002, subrays=4, return_mode="mean")
    pos, q = np.array([1.0, 2.0, 90.0]), nadir_quat(0.1)
    a = lidar.capture(0.0, pos, q, request_id=77)
    b = lidar.capture(5.0, pos, q, request_id=77)
    c = lidar.capture(0.0, pos, q, request_id=78)
    assert a["ranges_m"].tobytes() == b["ranges_m"].tobytes()
    assert a["points_m"].tobytes() == b["points_m"].tobytes()
    assert a["ranges_m"].tobytes() != c["ranges_m"].tobytes()


@pytest.mark.parametrize("pos", [[0.0, 0.0, 5.0], [0.0, 0.0, -100.0], [500.0, 0.0, 100.0], [0.0, -250.0, 50.0]])
def test_pose_under_terrain_or_off_map_is_pose_invalid(pos):
    lidar = make_backend(plane_terrain())
    with pytest.raises(RequestError) as exc:
        lidar.capture(0.0, np.array(pos), nadir_quat(), request_id=1)
    assert exc.value.code == POSE_INVALID
    # The backend stays usable.
    assert lidar.capture(0.0, np.array([0.0, 0.0, 100.0]), nadir_quat(), 2)["count"] > 0


def test_bad_model_values_are_rejected_with_the_field_name():
    with pytest.raises(ValueError, match="return_mode"):
        model(return_mode="strongest")
    with pytest.raises(ValueError, match="range_min_m"):
        model(range_min_m=10.0, range_max_m=5.0)


# ---------------------------------------------------------------- over the real daemon, loopback
def test_lidar_over_the_socket_bad_pose_then_identical_bytes():
    from gnc_client.client import SensorClient
    from protocol.errors import RemoteError
    from sensor_server.daemon import start_in_thread

    lidar = make_backend(plane_terrain(), width=48, height=40, range_sigma_m=0.05, dropout_probability=0.02)
    pos, q = np.array([3.0, 4.0, 110.0]), nadir_quat(0.2)
    raw = lidar.capture(0.0, pos, q, request_id=5)
    with start_in_thread({"lidar": lidar}) as d:
        with SensorClient.connect("127.0.0.1", d.ports["lidar"], "test_lidar") as c:
            assert c.model["mode"] == "flash" and c.model["width"] == 48
            with pytest.raises(RemoteError) as exc:
                c.capture(1, 0.0, [0.0, 0.0, -50.0], q)  # under the plane
            assert exc.value.code == POSE_INVALID and exc.value.recoverable
            f1 = c.capture(5, 0.0, pos, q)
            f2 = c.capture(5, 0.0, pos, q)
            assert f1.id == 5 and f1.fields["count"] == raw["count"]
            assert f1.fields["points_m"] == f2.fields["points_m"] == raw["points_m"].tobytes()
            assert f1.fields["ranges_m"] == raw["ranges_m"].tobytes()
            np.testing.assert_array_equal(f1.points_m, raw["points_m"])


def test_scan_mode_over_the_socket_carries_the_time_offsets():
    from gnc_client.client import SensorClient
    from sensor_server.daemon import start_in_thread

    lidar = make_backend(plane_terrain(), mode="scan", width=12, height=5, scan_period_s=0.3)
    with start_in_thread({"lidar": lidar}) as d, SensorClient.connect("127.0.0.1", d.ports["lidar"], "t") as c:
        assert c.model["mode"] == "scan" and c.model["beam_dt_s"] == pytest.approx(0.3 / 60)
        fr = c.capture(1, 4.0, [0.0, 0.0, 60.0], nadir_quat())
        t = np.frombuffer(fr.fields["time_offset_s"], "<f4").reshape(5, 12)
        np.testing.assert_array_equal(t, beam_time_offsets_s(lidar.lidar).astype(np.float32))
        assert fr.ranges_m.shape == (5, 12) and fr.fields["count"] == 60
