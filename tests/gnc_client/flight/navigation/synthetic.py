"""Synthetic truth for the navigation tests (no rendering stack): trajectories, IMU, terrain images."""
from __future__ import annotations

import cv2
import numpy as np

from gnc_client.flight.navigation.geometry import matrix_to_quat, so3_exp, so3_log, transform

G_ENCELADUS = 0.1136


def gravity(p):
    return np.array([0.0, 0.0, -G_ENCELADUS])


def nadir_attitude(yaw_rad: float = 0.0) -> np.ndarray:
    """Body z (= camera boresight with an identity mount) pointing down, x along yaw."""
    R_down = np.diag([1.0, -1.0, -1.0])          # rotation by pi about x: z_body -> -z_scene
    return so3_exp(np.array([0.0, 0.0, yaw_rad])) @ R_down


class Trajectory:
    """Smooth descent: p(t) = p0 + v0 t + 0.5 a t^2 plus lateral sinusoids; slow attitude wobble."""

    def __init__(self, p0=(0.0, 0.0, 600.0), v0=(4.0, -2.0, -12.0), a=(0.0, 0.0, 0.06), wobble_rad=0.03):
        self.p0, self.v0, self.a = np.array(p0), np.array(v0), np.array(a)
        self.wob = wobble_rad

    def position(self, t):
        return self.p0 + self.v0 * t + 0.5 * self.a * t**2 + np.array([3.0 * np.sin(0.3 * t), 2.0 * np.sin(0.2 * t), 0.0])

    def velocity(self, t):
        return self.v0 + self.a * t + np.array([0.9 * np.cos(0.3 * t), 0.4 * np.cos(0.2 * t), 0.0])

    def acceleration(self, t):
        return self.a + np.array([-0.27 * np.sin(0.3 * t), -0.08 * np.sin(0.2 * t), 0.0])

    def _phi(self, t):
        return self.wob * np.array([np.sin(0.5 * t), np.sin(0.7 * t + 1.0), 0.5 * np.sin(0.3 * t)])

    def R(self, t):
        return so3_exp(self._phi(t)) @ nadir_attitude(0.2)

    def omega_body(self, t, h=1e-4):
        dR = self.R(t + h) @ self.R(t - h).T
        w_scene = so3_log(dR) / (2 * h)
        return self.R(t).T @ w_scene

    def imu(self, t, rng, sigma_a=0.0, sigma_g=0.0, bias_a=np.zeros(3), bias_g=np.zeros(3), dt=0.01):
        """Specific force and rate for the step [t, t + dt] (midpoint values, matched to the filter's hold)."""
        tm = t + 0.5 * dt
        f = self.R(t).T @ (self.acceleration(tm) - gravity(None))
        w = self.omega_body(tm)
        return (f + bias_a + sigma_a * rng.normal(size=3), w + bias_g + sigma_g * rng.normal(size=3))


class AnalyticTerrain:
    """z(x, y) as a sum of random plane waves (30-300 m wavelengths), so rays can be cast exactly."""

    def __init__(self, rng, n_waves=14):
        lam = np.exp(rng.uniform(np.log(30.0), np.log(300.0), n_waves))
        ang = rng.uniform(0, 2 * np.pi, n_waves)
        self.k = np.column_stack([np.cos(ang), np.sin(ang)]) * (2 * np.pi / lam)[:, None]
        self.a = 0.03 * lam
        self.phi = rng.uniform(0, 2 * np.pi, n_waves)

    def height(self, x, y):
        arg = np.multiply.outer(x, self.k[:, 0]) + np.multiply.outer(y, self.k[:, 1]) + self.phi
        return np.sin(arg) @ self.a

    def gradient(self, x, y):
        arg = np.multiply.outer(x, self.k[:, 0]) + np.multiply.outer(y, self.k[:, 1]) + self.phi
        c = np.cos(arg) * self.a
        return c @ self.k[:, 0], c @ self.k[:, 1]

    def cast(self, c, d, iterations=6):
        """Ranges along unit rays d (N,3) from c (3,) to the surface (Newton on the ray parameter)."""
        s = (c[2] - self.height(np.array(c[0]), np.array(c[1]))) / -d[:, 2]
        for _ in range(iterations):
            p = c + s[:, None] * d
            gx, gy = self.gradient(p[:, 0], p[:, 1])
            f = p[:, 2] - self.height(p[:, 0], p[:, 1])
            df = d[:, 2] - gx * d[:, 0] - gy * d[:, 1]
            s = s - f / df
        return s


def terrain_landmarks(rng, n=4000, half_m=700.0, terrain=None):
    terrain = terrain if terrain is not None else AnalyticTerrain(rng)
    xy = rng.uniform(-half_m, half_m, size=(n, 2))
    return np.column_stack([xy, terrain.height(xy[:, 0], xy[:, 1])])


def lidar_grid(traj, t, terrain, T_body_sensor, shape, hfov_rad, rng, sigma_m=0.1):
    """Organised Lidar frame (H, W, 3) in the sensor frame, ray cast on the analytic terrain."""
    H, W = shape
    intr = M.CameraIntrinsics.from_fov(W, H, hfov_rad)
    uu, vv = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    rays = np.stack([(uu - intr.cx_px) / intr.fx_px, (vv - intr.cy_px) / intr.fy_px, np.ones_like(uu)], -1).reshape(-1, 3)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    R = traj.R(t)
    Rs = R @ T_body_sensor[:3, :3]
    c = traj.position(t) + R @ T_body_sensor[:3, 3]
    r = terrain.cast(c, rays @ Rs.T) + rng.normal(scale=sigma_m, size=len(rays))
    return (rays * r[:, None]).reshape(H, W, 3)


def noise_texture(n, rng, scales=((1, 1.0), (3, 1.5), (9, 2.0))):
    img = np.zeros((n, n), np.float32)
    for s, w in scales:
        img += w * cv2.GaussianBlur(rng.normal(size=(n, n)).astype(np.float32), (0, 0), s)
    return img


def shaded(dem, albedo, cell_m, sun_az_rad, sun_el_rad):
    gy, gx = np.gradient(dem, cell_m)
    # rows run to -y (north-up): d/dy = -d/drow
    n = np.stack([-gx, gy, np.ones_like(dem)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    s = np.array([np.cos(sun_el_rad) * np.cos(sun_az_rad), np.cos(sun_el_rad) * np.sin(sun_az_rad), np.sin(sun_el_rad)])
    return albedo * np.clip(n @ s, 0.0, None)


def render_nadir(texture, cell_m, x0_m, y0_m, intr, T_scene_camera):
    """Render a flat-ground texture (north-up grid, z = 0) through a pinhole camera by inverse mapping."""
    H, W = intr.height_px, intr.width_px
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([(uu - intr.cx_px) / intr.fx_px, (vv - intr.cy_px) / intr.fy_px, np.ones_like(uu)], -1)
    d = rays @ T_scene_camera[:3, :3].T
    c = T_scene_camera[:3, 3]
    s = -c[2] / d[..., 2]
    x = c[0] + s * d[..., 0]
    y = c[1] + s * d[..., 1]
    col = ((x - x0_m) / cell_m).astype(np.float32)
    row = ((y0_m - y) / cell_m).astype(np.float32)
    return cv2.remap(texture.astype(np.float32), col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


# ---------------------------------------------------------------------------------------------
# closed filter runs on synthetic measurements

from gnc_client.flight.navigation import ekf_slam as E  # noqa: E402
from gnc_client.flight.navigation import fusion as FU  # noqa: E402
from gnc_client.flight.navigation import models as M  # noqa: E402

IMU_NOISE = E.ImuNoise(accel_noise_m_per_s2_sqrt_hz=2e-3, gyro_noise_rad_per_s_sqrt_hz=2e-4,
                       accel_bias_rw_m_per_s3_sqrt_hz=1e-5, gyro_bias_rw_rad_per_s2_sqrt_hz=1e-6)
INTR = M.CameraIntrinsics.from_fov(512, 512, np.radians(40))
T_BODY_CAM = transform(np.eye(3), np.array([0.2, 0.0, 0.5]))
T_BODY_LIDAR = transform(so3_exp(np.array([0.0, 0.01, 0.0])), np.array([-0.2, 0.1, 0.5]))
P0_SIGMA = dict(sigma_position_m=5.0, sigma_velocity_m_per_s=0.3, sigma_attitude_rad=0.005,
                sigma_accel_bias_m_per_s2=2e-3, sigma_gyro_bias_rad_per_s=1e-4)


def make_navigator(traj, rng, lidar=True, max_landmarks=80, lidar_shape=(64, 64), p0_sigma=None, **cfg):
    t0 = 0.0
    s = dict(P0_SIGMA, **(p0_sigma or {}))
    dp = rng.normal(scale=s["sigma_position_m"], size=3)
    dv = rng.normal(scale=s["sigma_velocity_m_per_s"], size=3)
    dth = rng.normal(scale=s["sigma_attitude_rad"], size=3)
    st = E.initial_state(t0, traj.position(t0) + dp, traj.velocity(t0) + dv,
                         matrix_to_quat(so3_exp(dth) @ traj.R(t0)), **s)
    bias_a = rng.normal(scale=s["sigma_accel_bias_m_per_s2"], size=3)
    bias_g = rng.normal(scale=s["sigma_gyro_bias_rad_per_s"], size=3)
    fc = E.FilterConfig(imu_noise=IMU_NOISE, max_landmarks=max_landmarks)
    cam = FU.CameraMount("nav_cam", "optical", T_BODY_CAM, INTR, sigma_px=1.0)
    lid = FU.LidarMount("lidar", T_BODY_LIDAR, hfov_rad=np.radians(40), grid_shape=lidar_shape,
                        sigma_range_m=0.1) if lidar else None
    nav = FU.TerrainRelativeNavigator(st, gravity, [cam], lid, FU.NavigatorConfig(filter=fc, **cfg))
    return nav, bias_a, bias_g


def visible(traj, t, landmarks, T_body_sensor, intr):
    R = traj.R(t)
    p = traj.position(t)
    Rs = R @ T_body_sensor[:3, :3]
    c = p + R @ T_body_sensor[:3, 3]
    x = (landmarks - c) @ Rs
    z = x[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intr.fx_px * x[:, 0] / z + intr.cx_px
        v = intr.fy_px * x[:, 1] / z + intr.cy_px
    ok = (z > 1) & (u > 5) & (u < intr.width_px - 6) & (v > 5) & (v < intr.height_px - 6)
    return np.flatnonzero(ok), np.column_stack([u, v])[ok], x[ok]


def run(seed=0, duration_s=30.0, imu_dt=0.02, frame_dt=0.5, lidar=True, camera=True, max_per_frame=60,
        outlier_fraction=0.0, hooks=None, max_landmarks=80, lidar_mode="frame", lidar_shape=(64, 64),
        p0_sigma=None, **cfg):
    """Fly the synthetic descent through the navigator; returns per-frame records.

    ``lidar_mode="frame"`` feeds whole organised Lidar frames (elevation features, altimeter,
    ICP velocity, depth for camera features); ``"tracks"`` feeds ready-made Lidar landmark tracks.
    """
    rng = np.random.default_rng(seed)
    traj = Trajectory()
    terrain = AnalyticTerrain(rng)
    lms = terrain_landmarks(rng, terrain=terrain)
    # a fixed priority per landmark: each frame keeps the visible ones of lowest rank, so that
    # tracks persist from frame to frame like real feature tracks
    rank = rng.permutation(len(lms))
    nav, ba, bg = make_navigator(traj, rng, lidar=lidar, max_landmarks=max_landmarks, lidar_shape=lidar_shape,
                                 p0_sigma=p0_sigma, **cfg)
    lid_intr = M.CameraIntrinsics.from_fov(128, 128, np.radians(20))
    rec = {"t": [], "pos_err": [], "vel_err": [], "nees_pos": [], "nees_pose": [], "sigma_pos": [], "n_lm": [],
           "trace_p": [], "trace_v": []}
    n_steps = int(round(duration_s / imu_dt))
    frame_every = int(round(frame_dt / imu_dt))
    for k in range(n_steps):
        t = k * imu_dt
        f, w = traj.imu(t, rng, IMU_NOISE.accel_noise_m_per_s2_sqrt_hz / np.sqrt(imu_dt),
                        IMU_NOISE.gyro_noise_rad_per_s_sqrt_hz / np.sqrt(imu_dt), ba, bg, imu_dt)
        if hooks and "imu" in hooks:
            f, w = hooks["imu"](t, f, w)
        nav.imu(t + imu_dt, f, w)
        tn = t + imu_dt
        if (k + 1) % frame_every:
            continue
        if lidar and lidar_mode == "frame":
            grid = lidar_grid(traj, tn, terrain, T_BODY_LIDAR, lidar_shape, np.radians(40), rng)
            if hooks and "lidar_frame" in hooks:
                grid = hooks["lidar_frame"](tn, grid)
            nav.lidar_frame(tn, grid)
        if lidar and lidar_mode == "tracks":
            idx, _, xs = visible(traj, tn, lms, T_BODY_LIDAR, lid_intr)
            sel = np.argsort(rank[idx])[:40]
            idx, xs = idx[sel], xs[sel] + rng.normal(scale=0.1, size=(len(sel), 3))
            if hooks and "lidar" in hooks:
                idx, xs = hooks["lidar"](tn, idx, xs)
            if idx is not None:
                nav.lidar_tracks(tn, idx + 10_000_000, xs)
        if camera:
            idx, uv, _ = visible(traj, tn, lms, T_BODY_CAM, INTR)
            sel = np.argsort(rank[idx])[:max_per_frame]
            idx, uv = idx[sel], uv[sel] + rng.normal(scale=1.0, size=(len(sel), 2))
            n_out = int(round(outlier_fraction * len(idx)))
            if n_out:
                uv[:n_out] = rng.uniform(0, 512, size=(n_out, 2))
            if hooks and "camera" in hooks:
                idx, uv = hooks["camera"](tn, idx, uv)
            if idx is not None:
                nav.camera_tracks("nav_cam", tn, idx, uv)
        if hooks and "frame_end" in hooks:
            hooks["frame_end"](tn, nav, traj)
        st = nav.state
        rec["t"].append(tn)
        rec["pos_err"].append(st.position_m - traj.position(tn))
        rec["vel_err"].append(st.velocity_m_per_s - traj.velocity(tn))
        rec["nees_pos"].append(nav.nees(position_m=traj.position(tn)))
        rec["nees_pose"].append(nav.nees(position_m=traj.position(tn), velocity_m_per_s=traj.velocity(tn),
                                         attitude_wxyz=matrix_to_quat(traj.R(tn))))
        rec["sigma_pos"].append(np.sqrt(np.diag(st.position_covariance)))
        rec["n_lm"].append(st.n_landmarks)
        rec["trace_p"].append(float(np.trace(st.position_covariance)))
        rec["trace_v"].append(float(np.trace(st.velocity_covariance)))
    out = {k: np.array(v) for k, v in rec.items()}
    out["nav"] = nav
    out["traj"] = traj
    return out
