"""Feature extraction and matching on synthetic textured images with a known homography."""
import cv2
import numpy as np
import pytest

from gnc_client.flight.navigation import features as F
from gnc_client.flight.navigation.icp import point_to_plane_icp
from gnc_client.flight.navigation.geometry import so3_exp

from . import synthetic as S

H_TRUE = np.array([[1.02, 0.03, 5.0], [-0.02, 0.99, -7.0], [1e-5, 2e-5, 1.0]])


@pytest.fixture(scope="module")
def pair():
    rng = np.random.default_rng(0)
    a = F.to_uint8(S.noise_texture(512, rng))
    b = cv2.warpPerspective(a, H_TRUE, (512, 512))
    return a, b


@pytest.mark.parametrize("detector", F.DETECTORS)
def test_homography_recovered(pair, detector):
    a, b = pair
    cfg = F.FeatureConfig(detector=detector)
    fa, fb = F.detect(a, cfg), F.detect(b, cfg)
    pairs = F.match_frames(fa, fb, cfg)
    pa, pb = fa.keypoints_px[pairs[:, 0]], fb.keypoints_px[pairs[:, 1]]
    err = np.linalg.norm(cv2.perspectiveTransform(pa[None], H_TRUE)[0] - pb, axis=1)
    assert int((err < 2.0).sum()) >= 50
    assert np.mean(err < 2.0) > 0.95
    _, Hm = F.ransac_inliers(pa, pb, "homography", 2.0)
    corners = np.array([[[0, 0], [511, 0], [0, 511], [511, 511]]], float)
    d = cv2.perspectiveTransform(corners, Hm) - cv2.perspectiveTransform(corners, H_TRUE)
    assert np.abs(d).max() < 1.0


def test_essential_matrix_errors_are_no_model():
    # degenerate input (all points equal) must not raise, whatever OpenCV does inside solvePoly
    pts = np.zeros((20, 2))
    mask, E = F.ransac_inliers(pts, pts, "essential", 1.0, K=np.eye(3) * 500 + np.diag([0, 0, -499]))
    assert mask.dtype == bool and mask.shape == (20,)
    assert E is None or (E.shape[-2:] == (3, 3) and np.isfinite(E).all())
    mask, E = F.ransac_inliers(pts[:3], pts[:3], "essential", 1.0, K=np.eye(3))
    assert E is None and not mask.any()
    with pytest.raises(ValueError, match="K"):
        F.ransac_inliers(pts, pts, "essential")


def test_to_uint8_thermal_robust():
    rng = np.random.default_rng(1)
    radiance = (0.37 + 0.01 * rng.normal(size=(64, 64))).astype(np.float32)   # 75 K scene, 28-80 um
    radiance[10, 10] = 50.0                       # a hot vent pixel
    radiance[20, 20] = np.nan                     # a dead pixel
    out = F.to_uint8(radiance)
    assert out.dtype == np.uint8 and out.shape == radiance.shape
    assert out[10, 10] == 255 and out[20, 20] == 0
    assert np.std(out) > 30                       # the hot pixel did not squash the contrast
    assert not F.to_uint8(np.full((8, 8), 3.0, np.float32)).any()
    assert not F.to_uint8(np.full((8, 8), np.nan, np.float32)).any()
    with pytest.raises(ValueError, match="2-D"):
        F.to_uint8(np.zeros((2, 2, 2, 2)))


def test_track_ledger_keeps_history(pair):
    a, _ = pair
    led = F.TrackLedger(F.FeatureConfig("orb"), id_base=5_000)
    frames = [np.roll(a, (2 * k, 3 * k), axis=(0, 1)) for k in range(3)]
    obs = [led.update(f, t_s=0.5 * k) for k, f in enumerate(frames)]
    assert obs[0].is_new.all() and obs[1].n_matched > 100
    persisted = set(obs[0].track_ids) & set(obs[1].track_ids) & set(obs[2].track_ids)
    assert len(persisted) > 50 and min(persisted) >= 5_000
    tid = next(iter(persisted))
    hist = led.tracks[tid].history
    assert [h[0] for h in hist] == [0, 1, 2] and [h[3] for h in hist] == [0.0, 0.5, 1.0]
    # the track moved with the image shift (3 px right, 2 px down per frame)
    np.testing.assert_allclose(np.diff([h[1] for h in hist]), 3.0, atol=1.5)
    np.testing.assert_allclose(np.diff([h[2] for h in hist]), 2.0, atol=1.5)


def test_dark_frame_gives_no_features():
    f = F.detect(np.zeros((128, 128), np.uint8), F.FeatureConfig("orb"))
    assert len(f) == 0
    assert len(F.ratio_match(f, f)) == 0


def test_bad_detector_name():
    with pytest.raises(ValueError, match="detector"):
        F.FeatureConfig(detector="surf")


def test_lidar_elevation_image_and_binning():
    rng = np.random.default_rng(2)
    traj = S.Trajectory()
    terr = S.AnalyticTerrain(rng)
    grid = S.lidar_grid(traj, 0.0, terr, S.T_BODY_LIDAR, (48, 48), np.radians(30), rng)
    img = F.lidar_elevation_image(grid, traj.R(0.0) @ S.T_BODY_LIDAR[:3, :3])
    assert img.dtype == np.uint8 and img.std() > 20
    # an unorganised copy bins back onto the same beam grid
    back = F.organise_points(grid.reshape(-1, 3), (48, 48), np.radians(30))
    ok = np.all(np.isfinite(back), axis=2)
    assert ok.mean() > 0.95
    np.testing.assert_allclose(back[ok], grid[ok], atol=1e-9)


def test_point_to_plane_icp_recovers_motion():
    rng = np.random.default_rng(3)
    terr = S.AnalyticTerrain(rng)
    xy = rng.uniform(-100, 100, size=(3000, 2))
    cloud = np.column_stack([xy, terr.height(xy[:, 0], xy[:, 1])])
    R = so3_exp(np.array([0.01, -0.02, 0.03]))
    t = np.array([1.5, -0.8, 2.0])
    moved = (cloud - t) @ R            # source such that R @ source + t = cloud
    res = point_to_plane_icp(moved, cloud, iterations=30)
    assert res.converged
    np.testing.assert_allclose(res.R, R, atol=1e-4)
    np.testing.assert_allclose(res.t, t, atol=2e-2)
    # the same clouds give the same bytes (why the velocity aid is not open3d's registration_icp,
    # whose transform changes from run to run)
    again = point_to_plane_icp(moved, cloud, iterations=30)
    assert again.R.tobytes() == res.R.tobytes() and again.t.tobytes() == res.t.tobytes()
    assert again.covariance.tobytes() == res.covariance.tobytes()


def test_camera_frames_end_to_end_through_navigator():
    """Rendered-free image path: a textured flat site seen by the camera, a flat-ground Lidar;
    ORB tracks from the ledger feed the filter, Lidar depth places the new landmarks."""
    from gnc_client.flight.navigation import ekf_slam as E
    from gnc_client.flight.navigation import fusion as FU
    from gnc_client.flight.navigation import models as M
    from gnc_client.flight.navigation.geometry import matrix_to_quat

    rng = np.random.default_rng(9)
    tex = S.noise_texture(1200, rng, ((1, 1.0), (3, 1.5), (8, 2.0)))
    cell, x0, y0 = 0.5, -300.0, 300.0
    flat = S.AnalyticTerrain(rng)
    flat.a = np.zeros_like(flat.a)
    traj = S.Trajectory(p0=(0.0, 0.0, 300.0), v0=(3.0, -1.0, -8.0), wobble_rad=0.01)
    intr = M.CameraIntrinsics.from_fov(384, 384, np.radians(40))
    st = E.initial_state(0.0, traj.position(0.0), traj.velocity(0.0), matrix_to_quat(traj.R(0.0)),
                         sigma_position_m=1.0, sigma_velocity_m_per_s=0.05, sigma_attitude_rad=1e-3)
    cam = FU.CameraMount("nav_cam", "optical", S.T_BODY_CAM, intr, sigma_px=1.0)
    thermal = FU.CameraMount("tir", "thermal", S.T_BODY_CAM, intr, sigma_px=1.5)
    lid = FU.LidarMount("lidar", S.T_BODY_LIDAR, np.radians(40), (48, 48))
    nav = FU.TerrainRelativeNavigator(st, S.gravity, [cam, thermal], lid,
                                      FU.NavigatorConfig(filter=E.FilterConfig(imu_noise=S.IMU_NOISE)))
    dt = 0.05
    accepted = []
    for k in range(80):
        t = k * dt
        f, w = traj.imu(t, rng, dt=dt)
        nav.imu(t + dt, f, w)
        if (k + 1) % 10 == 0:
            tn = t + dt
            nav.lidar_frame(tn, S.lidar_grid(traj, tn, flat, S.T_BODY_LIDAR, (48, 48), np.radians(40), rng))
            T_sc = np.eye(4)
            T_sc[:3, :3] = traj.R(tn) @ S.T_BODY_CAM[:3, :3]
            T_sc[:3, 3] = traj.position(tn) + traj.R(tn) @ S.T_BODY_CAM[:3, 3]
            img = S.render_nadir(tex, cell, x0, y0, intr, T_sc)
            rep = nav.camera_frame("nav_cam", tn, img)
            accepted.append(rep.n_accepted)
            # the thermal imager sees float radiance (W m^-2 sr^-1) of a 75 K scene with a hot vent
            radiance = (0.37 * (1.0 + 0.02 * img / max(float(np.abs(img).max()), 1e-9))).astype(np.float32)
            radiance[100:103, 200:203] = 20.0
            trep = nav.camera_frame("tir", tn, radiance)
    assert nav.state.n_landmarks >= 30
    ids = nav.state.landmark_ids
    assert np.any((ids >= 1_000_000_000) & (ids < 2_000_000_000))       # optical tracks
    assert np.any((ids >= 2_000_000_000) & (ids < 3_000_000_000))       # thermal tracks, own ids
    assert trep.n_accepted > 0
    counts = nav.update_counts()
    assert counts["nav_cam"]["accepted"] >= 20 and counts["tir"]["accepted"] > 0
    total = sum(r.n_accepted for r in nav.reports)
    assert sum(c["accepted"] for c in counts.values()) == total
    assert sum(c["rejected"] for c in counts.values()) == sum(len(r.rejected_ids) for r in nav.reports)
    assert max(accepted[1:]) >= 20                   # tracked ORB features update the filter
    err = np.linalg.norm(nav.state.position_m - traj.position(nav.state.t_s))
    assert err < 3.0
    assert np.all(np.isfinite(nav.state.covariance))


def test_organised_normals_of_a_tilted_plane():
    """Beams on a pinhole grid hitting the plane n.x = d > 0: the normals at interior and border
    pixels are -n (the side facing the sensor) to 1e-9, and NaN where a neighbour beam missed."""
    H, W, f = 40, 50, 60.0
    n = np.array([0.2, -0.3, -1.0])
    n /= np.linalg.norm(n)
    d = -300.0 * n[2]
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([(u - W / 2) / f, (v - H / 2) / f, np.ones((H, W))], axis=-1)
    pts = rays * (d / (rays @ n))[..., None]
    rows, cols = np.array([0, 10, 39, 20]), np.array([0, 25, 49, 3])
    got = F.organised_normals(pts, rows, cols)
    np.testing.assert_allclose(got, np.tile(-n, (4, 1)), atol=1e-9)
    pts[10, 27] = np.nan
    assert np.all(np.isnan(F.organised_normals(pts, [10], [25])))
    with pytest.raises(ValueError, match="organised_normals"):
        F.organised_normals(pts[..., :2], rows, cols)


def test_depth_step_mask_finds_an_occlusion_edge():
    """A floor 300 m down with a 40 m step half-way across the image: pixels at the edge are
    steps, pixels on either flat side and near a sloped but smooth surface are not."""
    H, W, f = 32, 32, 90.0
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([(u - W / 2) / f, (v - H / 2) / f, np.ones((H, W))], axis=-1)
    depth = np.where(u < 16, 300.0, 260.0)
    pts = rays * depth[..., None]
    pix = 1.0 / f
    mask = F.depth_step_mask(pts, [10, 10, 10, 10], [15, 16, 5, 28], pix, 0.05)
    assert mask.tolist() == [True, True, False, False]
    tilted = rays * (300.0 / (rays @ np.array([0.3, 0.0, 1.0])))[..., None]   # a 17 deg slope
    assert not F.depth_step_mask(tilted, [5, 16, 30], [5, 16, 30], pix, 0.05).any()
    pts[10, 7] = np.nan                                                      # a missed beam next door
    assert F.depth_step_mask(pts, [10], [5], pix, 0.05).all()


def test_lidar_relief_image_is_the_local_relief_with_a_robust_scale():
    """A tilted plane with one 2 m mound: the tilt (which min-max stretching gives all the grey
    levels) is taken out, the mound stands out, flat parts sit at 128, holes are 128."""
    n = 64
    v, u = np.mgrid[0:n, 0:n].astype(float)
    x, y = (u - n / 2) * 1.0, (v - n / 2) * 1.0
    z_up = 0.3 * x + 2.0 * np.exp(-((x - 5) ** 2 + (y + 3) ** 2) / 8.0) + 0.02 * np.sin(1.7 * x) * np.cos(1.3 * y)
    # sensor looking straight down: sensor z = -up, so the "up" row of R_scene_sensor is (0, 0, -1)
    grid = np.stack([x, y, 500.0 - z_up], axis=2)
    R_ss = np.diag([1.0, -1.0, -1.0])
    grid[10, 10] = np.nan
    img = F.lidar_relief_image(grid, R_ss)
    assert img.dtype == np.uint8 and img.shape == (n, n)
    assert img[10, 10] == 128
    mound = img[int(n / 2 - 3), int(n / 2 + 5)]
    assert mound == 255                        # many robust sigmas above its surroundings
    far = img[14:22, 14:24]                    # inside, away from the mound and the edges
    assert abs(float(np.median(far)) - 128) < 10      # the tilt is gone
    ramp = F.lidar_elevation_image(grid, R_ss)
    assert np.ptp(ramp[14:22, 14:24]) > 20       # where min-max stretching shows the tilt
    with pytest.raises(ValueError, match="sigma_beams"):
        F.lidar_relief_image(grid, R_ss, sigma_beams=0.0)


def test_organised_points_at_interpolates_and_marks_holes():
    n = 8
    v, u = np.mgrid[0:n, 0:n].astype(float)
    grid = np.stack([u, 2 * v, 100 + u + v], axis=2)
    p = F.organised_points_at(grid, np.array([[2.25, 3.5], [0.0, 0.0], [7.0, 7.0]]))
    np.testing.assert_allclose(p, [[2.25, 7.0, 105.75], [0, 0, 100], [7, 14, 114]], atol=1e-12)
    grid[4, 3] = np.nan
    assert np.all(np.isnan(F.organised_points_at(grid, np.array([[2.5, 3.5]]))))
