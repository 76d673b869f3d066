"""EKF-SLAM and the multi-sensor front end on synthetic descents with known truth (no rendering)."""
import warnings

import numpy as np
import pytest
from scipy.stats import chi2

from gnc_client.flight.navigation import ekf_slam as E
from gnc_client.flight.navigation import models as M
from gnc_client.flight.navigation.geometry import matrix_to_quat, so3_exp

from . import synthetic as S

LO3, HI3 = chi2.ppf([0.025, 0.975], 3)
LO9, HI9 = chi2.ppf([0.025, 0.975], 9)


def in_band(x, lo, hi):
    return float(np.mean((x > lo) & (x < hi)))


def test_camera_and_lidar_consistent_and_accurate():
    """Camera tracks + whole Lidar frames (elevation features, altimeter, ICP velocity, depth for
    camera features): pose NEES (9 dof) inside the two-sided 95 % band >= 80 % of the frames.
    Lidar landmarks are off by default (wrong tracks on coarse Lidar grids): switched on here."""
    r = S.run(seed=1, duration_s=16.0, imu_dt=0.04, lidar_mode="frame", lidar_landmarks=True)
    assert in_band(r["nees_pose"], LO9, HI9) >= 0.8, r["nees_pose"].round(1)
    # position alone: the absolute position is unobservable, so its NEES stays near the value the
    # sampled initial error gives (a single run can sit under the lower bound): check it is never
    # over-confident instead
    assert np.mean(r["nees_pos"] < HI3) >= 0.8, r["nees_pos"].round(1)
    # absolute position is unobservable in SLAM: the initial error (sigma 5 m) stays; drift is small
    drift = np.linalg.norm(r["pos_err"] - r["pos_err"][0], axis=1)
    assert drift.max() < 3.0, drift.round(2)
    assert np.linalg.norm(r["pos_err"][-1]) < 3 * np.sqrt(np.sum(r["sigma_pos"][-1] ** 2))
    assert np.abs(r["vel_err"][-1]).max() < 0.3
    nav = r["nav"]
    kinds = {rp.kind for rp in nav.reports if rp.n_accepted}
    assert {"pinhole", "lidar_point", "velocity"} <= kinds
    assert 20 <= nav.state.n_landmarks <= 80
    assert np.all(np.isfinite(nav.state.covariance))


def test_camera_only_delayed_start():
    """No Lidar: camera landmarks enter by multi-view triangulation; position stays consistent."""
    r = S.run(seed=2, duration_s=14.0, imu_dt=0.04, lidar=False)
    nav = r["nav"]
    assert nav.state.n_landmarks >= 15
    assert np.mean(r["nees_pos"] < HI3) >= 0.8, r["nees_pos"].round(1)
    # weaker than with Lidar: velocity is only seen once triangulated landmarks exist (~3 s)
    drift = np.linalg.norm(r["pos_err"] - r["pos_err"][0], axis=1)
    assert drift.max() < 12.0, drift.round(2)
    assert np.linalg.norm(r["pos_err"][-1]) < 3 * np.sqrt(np.sum(r["sigma_pos"][-1] ** 2))


def _count_triangulations(monkeypatch):
    from gnc_client.flight.navigation import camera_front as CF
    calls = []
    real = CF.triangulate

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(CF, "triangulate", counting)
    return calls


def test_no_camera_only_landmarks_beside_working_lidar_depth(monkeypatch):
    """Triangulated landmarks come only while the Lidar gives no depth (the closed loop found them
    9 % too close beside Lidar-ranged ones); the switch brings them back."""
    from gnc_client.flight.navigation import fusion as FU
    calls = _count_triangulations(monkeypatch)
    real_depth = FU.TerrainRelativeNavigator._lidar_depth

    def narrow_lidar(self, cam, t_s, uv):     # as on the default scene: Lidar FOV half the camera's
        out = real_depth(self, cam, t_s, uv)
        out[np.asarray(uv)[:, 0] > cam.intrinsics.cx_px] = np.nan
        return out

    monkeypatch.setattr(FU.TerrainRelativeNavigator, "_lidar_depth", narrow_lidar)
    S.run(seed=1, duration_s=6.0, imu_dt=0.04, lidar_mode="frame")
    assert len(calls) == 0
    S.run(seed=1, duration_s=6.0, imu_dt=0.04, lidar_mode="frame", triangulate_beside_lidar=True)
    assert len(calls) > 0


def test_triangulation_counts_the_baseline_error(monkeypatch):
    """With the pose error between views counted (sigma_b / baseline), a camera-only landmark waits
    for a longer baseline: fewer are mapped early than with ray noise alone."""
    def mapped(**cfg):
        r = S.run(seed=2, duration_s=4.0, imu_dt=0.04, lidar=False, **cfg)
        return r["nav"].state.n_landmarks
    n_exact = mapped(triangulation_baseline_sigma_m=0.0)
    n_counted = mapped()
    assert n_counted < n_exact, (n_counted, n_exact)


def test_position_fixes_bound_absolute_error():
    """Absolute horizontal fixes (as map-relative localisation gives) remove the initial offset."""
    rng = np.random.default_rng(7)

    def fix(t, nav, traj):
        if round(t / 0.5) % 4 == 0:          # every 2 s
            xy = traj.position(t)[:2] + rng.normal(scale=2.0, size=2)
            nav.position_fix(t, xy, np.eye(2) * 4.0)

    r = S.run(seed=3, duration_s=10.0, imu_dt=0.04, lidar_mode="tracks", hooks={"frame_end": fix},
              p0_sigma={"sigma_position_m": 15.0})
    assert np.linalg.norm(r["pos_err"][0][:2]) > 5.0          # started well off
    assert np.linalg.norm(r["pos_err"][-1][:2]) < 3.0
    assert in_band(r["nees_pos"], LO3, HI3) >= 0.8


def test_degenerate_inputs_grow_covariance_and_warn():
    """All-outlier frames, dark frames, a NaN IMU sample, an empty Lidar frame, NaN pixels: the state
    stays finite, the covariance grows while blind, and the run log gets dropout events."""
    rng = np.random.default_rng(11)
    blind = (6.0, 9.0)

    def camera(t, idx, uv):
        if 4.0 < t <= 6.0:                       # every observation an outlier
            return idx, rng.uniform(0, 512, size=uv.shape)
        if blind[0] < t <= blind[1]:             # darkness: no features at all
            return idx[:0], uv[:0]
        if abs(t - 9.5) < 1e-6:
            uv = uv.copy()
            uv[:3] = np.nan
        return idx, uv

    def imu(t, f, w):
        return (np.full(3, np.nan), w) if abs(t - 7.0) < 1e-6 else (f, w)

    def lidar_frame(t, grid):
        return np.full_like(grid, np.nan) if blind[0] < t <= blind[1] else grid

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = S.run(seed=4, duration_s=11.0, imu_dt=0.04, lidar_mode="frame",
                  hooks={"camera": camera, "imu": imu, "lidar_frame": lidar_frame})
    nav = r["nav"]
    st = nav.state
    assert np.all(np.isfinite(st.covariance)) and np.all(np.isfinite(st.position_m))
    assert np.all(np.isfinite(st.velocity_m_per_s)) and np.all(np.isfinite(st.attitude_wxyz))
    reasons = [(e["sensor"], e["reason"]) for e in nav.events if e["kind"] == "dropout"]
    assert any(s == "nav_cam" and "gate" in why for s, why in reasons), reasons
    assert any(s == "nav_cam" and "features" in why for s, why in reasons), reasons
    assert any(s == "imu" and "non-finite" in why for s, why in reasons), reasons
    assert any(s == "lidar" and "returns" in why for s, why in reasons), reasons
    assert all({"t_s", "kind", "sensor", "reason"} <= set(e) for e in nav.events)
    assert any(issubclass(w.category, E.NavigationWarning) for w in caught)
    t = r["t"]
    i0, i1 = np.searchsorted(t, blind[0] - 1e-9), np.searchsorted(t, blind[1] - 1e-9)
    # blind: the position covariance grows monotonically and faster than while tracking (2.4-4 s);
    # and the velocity covariance shrinks again once frames come back
    tp, tv = r["trace_p"], r["trace_v"]
    assert np.all(np.diff(tp[i0:i1 + 1]) > 0)
    j0, j1 = np.searchsorted(t, 2.4 - 1e-9), np.searchsorted(t, 4.0 - 1e-9)
    assert (tp[i1] - tp[i0]) / (t[i1] - t[i0]) > 2.0 * (tp[j1] - tp[j0]) / (t[j1] - t[j0])
    assert tv[-1] < 0.9 * tv[i1]
    # the all-outlier frames did not drag the estimate away
    assert np.linalg.norm(r["pos_err"][np.searchsorted(t, 6.0)] - r["pos_err"][np.searchsorted(t, 4.0)]) < 2.0


def test_silent_sensor_reported_and_recovered():
    def camera(t, idx, uv):
        return (None, None) if 3.0 < t <= 6.0 else (idx, uv)

    r = S.run(seed=5, duration_s=7.0, imu_dt=0.04, lidar_mode="tracks", hooks={"camera": camera})
    ev = [(e["kind"], e["sensor"]) for e in r["nav"].events]
    assert ("dropout", "nav_cam") in ev and ("recovered", "nav_cam") in ev


# ---------------------------------------------------------------------------------------------
# small deterministic checks of the functions

def _small_state(rng, n_lm=6):
    st = E.initial_state(0.0, [0.0, 0.0, 300.0], [1.0, 0.0, -5.0], matrix_to_quat(S.nadir_attitude(0.1)))
    lms = np.column_stack([rng.uniform(-60, 60, (n_lm, 2)), rng.uniform(-3, 3, n_lm)])
    G_R, G_w, R_w = [], [], []
    for l in lms:
        y = S.T_BODY_CAM[:3, :3].T @ (st.R_scene_body.T @ (l - st.position_m) - S.T_BODY_CAM[:3, 3])
        p, gr, gw = M.landmark_from_sensor_point(st.position_m, st.R_scene_body, S.T_BODY_CAM, y)
        G_R.append(gr)
        G_w.append(gw)
        R_w.append(np.eye(3) * 0.5**2)
    return E.add_landmarks(st, np.arange(n_lm) + 100, lms, np.array(G_R), np.array(G_w), np.array(R_w)), lms


def test_sparse_gated_update_equals_dense_joseph():
    rng = np.random.default_rng(0)
    st, lms = _small_state(rng)
    uv, Hr, Hl, _ = M.pinhole_model_batch(st.position_m, st.R_scene_body, lms, S.T_BODY_CAM, S.INTR)
    y = uv + rng.normal(scale=1.0, size=uv.shape)
    out, rep = E.observe_pinhole(st, st.landmark_ids, y, S.INTR, S.T_BODY_CAM, 1.0)
    assert rep.n_accepted == len(lms)
    Hd = E._expand_H(Hr, Hl, np.arange(len(lms)), st.covariance.shape[0])
    ref = E.kalman_update(st, (y - uv).reshape(-1), Hd, np.eye(2 * len(lms)))
    np.testing.assert_allclose(out.covariance, ref.covariance, atol=1e-10)
    np.testing.assert_allclose(out.position_m, ref.position_m, atol=1e-9)
    # Joseph form keeps P symmetric positive definite
    assert np.allclose(out.covariance, out.covariance.T)
    assert np.linalg.eigvalsh(out.covariance).min() > 0


def test_mahalanobis_gate_rejects_outlier():
    rng = np.random.default_rng(1)
    st, lms = _small_state(rng)
    uv, _, _, _ = M.pinhole_model_batch(st.position_m, st.R_scene_body, lms, S.T_BODY_CAM, S.INTR)
    y = uv + rng.normal(scale=1.0, size=uv.shape)
    y[2] += [40.0, -35.0]
    out, rep = E.observe_pinhole(st, st.landmark_ids, y, S.INTR, S.T_BODY_CAM, 1.0)
    assert st.landmark_ids[2] in rep.rejected_ids and rep.n_accepted == len(lms) - 1
    assert M.gate_threshold(2, 0.99) == pytest.approx(9.2103, abs=1e-3)


def test_map_management_cap_and_prune():
    rng = np.random.default_rng(2)
    st, _ = _small_state(rng, n_lm=6)
    assert E.free_slots(st, 8) == 2 and E.free_slots(st, 4) == 0
    seen = st.landmark_last_seen_s.copy()
    seen[:2] = -10.0
    st = E.replace(st, landmark_last_seen_s=seen)
    pruned, lost = E.prune_landmarks(st, 0.0, 1.5)
    assert sorted(lost.tolist()) == [100, 101]
    assert pruned.n_landmarks == 4 and pruned.covariance.shape == (15 + 12, 15 + 12)
    # removal keeps the matching covariance blocks
    i = st.landmark_index([104])[0]
    j = pruned.landmark_index([104])[0]
    np.testing.assert_array_equal(st.covariance[15 + 3 * i:18 + 3 * i, :15], pruned.covariance[15 + 3 * j:18 + 3 * j, :15])


def test_nees_helper():
    st = E.initial_state(0.0, [0, 0, 100], [0, 0, 0], [1, 0, 0, 0], sigma_position_m=2.0, sigma_velocity_m_per_s=0.5,
                         sigma_attitude_rad=0.01)
    assert E.nees(st, position_m=[2.0, 0, 100]) == pytest.approx(1.0)
    assert E.nees(st, velocity_m_per_s=[0, 0.5, 0.5]) == pytest.approx(2.0)
    q = matrix_to_quat(so3_exp(np.array([0.0, 0.0, 0.03])))
    assert E.nees(st, attitude_wxyz=q) == pytest.approx(9.0, rel=1e-6)


def test_thin_class_agrees_with_functions():
    rng = np.random.default_rng(3)
    st0, lms = _small_state(rng)
    fc = E.FilterConfig(imu_noise=S.IMU_NOISE)
    kf = E.EkfSlam(st0, S.gravity, fc)
    st = st0
    f, w = np.array([0.01, -0.02, 0.12]), np.array([0.001, 0.002, -0.001])
    for _ in range(5):
        st = E.predict(st, f, w, 0.05, S.gravity, fc)
        kf.predict(f, w, 0.05)
    uv, _, _, _ = M.pinhole_model_batch(st.position_m, st.R_scene_body, lms, S.T_BODY_CAM, S.INTR)
    y = uv + rng.normal(size=uv.shape)
    st, _ = E.observe_pinhole(st, st.landmark_ids, y, S.INTR, S.T_BODY_CAM, 1.0, fc.gate_probability)
    kf.observe_pinhole(st0.landmark_ids, y, S.INTR, S.T_BODY_CAM, 1.0)
    pts = np.array([M.lidar_point_model(st.position_m, st.R_scene_body, l, S.T_BODY_LIDAR)[0] for l in lms[:3]])
    st, _ = E.observe_points(st, st.landmark_ids[:3], pts, S.T_BODY_LIDAR, 0.1, 2e-3, fc.gate_probability)
    kf.observe_points(st0.landmark_ids[:3], pts, S.T_BODY_LIDAR, 0.1, 2e-3)
    h, H = M.velocity_model(st.velocity_m_per_s)
    st, _ = E.observe_robot(st, "velocity", np.array([1.0, 0.0, -5.0]) - h, H, np.eye(3) * 0.01, fc.gate_probability)
    kf.observe_robot("velocity", np.array([1.0, 0.0, -5.0]) - h, H, np.eye(3) * 0.01)
    st, lost = E.prune_landmarks(st, st.t_s + 10.0, fc.landmark_timeout_s)
    lost2 = kf.prune(kf.state.t_s + 10.0)
    np.testing.assert_array_equal(lost, lost2)
    for name in ("position_m", "velocity_m_per_s", "attitude_wxyz", "covariance", "landmarks_m", "landmark_ids"):
        np.testing.assert_allclose(getattr(kf.state, name), getattr(st, name), rtol=0, atol=1e-12)


def test_predict_many_equals_sequential_predict():
    rng = np.random.default_rng(4)
    st0, _ = _small_state(rng)
    fc = E.FilterConfig(imu_noise=S.IMU_NOISE, omega_scene_rad_per_s=(0.0, 1e-3, 5e-5))
    samples = [(np.array([0.01, -0.02, 0.12]) + 0.01 * rng.normal(size=3), 0.01 * rng.normal(size=3), 0.02)
               for _ in range(25)]
    seq = st0
    for f, w, dt in samples:
        seq = E.predict(seq, f, w, dt, S.gravity, fc)
    batch = E.predict_many(st0, samples, S.gravity, fc)
    for name in ("t_s", "position_m", "velocity_m_per_s", "attitude_wxyz", "covariance"):
        np.testing.assert_allclose(getattr(batch, name), getattr(seq, name), rtol=1e-10, atol=1e-12)


def test_bad_input_raises_value_error():
    st = E.initial_state(0.0, [0, 0, 100], [0, 0, 0], [1, 0, 0, 0])
    with pytest.raises(ValueError, match="dt_s"):
        E.predict(st, np.zeros(3), np.zeros(3), -0.1, S.gravity)
    with pytest.raises(ValueError, match="position_m"):
        E.initial_state(0.0, [0, 0], [0, 0, 0], [1, 0, 0, 0])
    with pytest.raises(ValueError, match="gate_probability"):
        E.FilterConfig(gate_probability=1.5)
    with pytest.raises(ValueError, match="fx_px"):
        M.CameraIntrinsics(0.0, 1.0, 0.0, 0.0, 10, 10)


def test_nan_imu_keeps_state_finite():
    st = E.initial_state(0.0, [0, 0, 100], [0, 0, -2], [1, 0, 0, 0])
    with pytest.warns(E.NavigationWarning, match="not finite"):
        out = E.predict(st, np.array([np.nan, 0, 0]), np.zeros(3), 0.1, S.gravity)
    assert np.all(np.isfinite(out.position_m)) and np.all(np.isfinite(out.covariance))
    assert np.trace(out.covariance) > np.trace(st.covariance)


def test_lidar_depth_of_camera_features_is_unbiased_on_an_oblique_plane():
    """Camera 300 m above a 25 deg slope, Lidar returns at its beam spacing: the depth given to a
    feature is within 0.1 % of the ray's analytic range (the nearest return in the window was
    0.3-0.5 % short on the default scene); at a depth step the near surface is kept."""
    rng = np.random.default_rng(5)
    traj = S.Trajectory()
    nav, *_ = S.make_navigator(traj, rng)
    cam = nav.cameras["nav_cam"]
    c, Rsc = nav._camera_pose(cam)
    n = np.array([np.sin(np.radians(25.0)), 0.0, np.cos(np.radians(25.0))])      # plane normal
    p0 = c - np.array([0.0, 0.0, 300.0])
    # Lidar returns: a dense grid of rays from the camera centre, hit on the plane
    a = np.linspace(-0.3, 0.3, 200)
    A, B = np.meshgrid(a, a)
    d = np.stack([A.ravel(), B.ravel(), np.ones(A.size)], 1) @ Rsc.T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = ((p0 - c) @ n) / (d @ n)
    pts = c + r[:, None] * d
    nav._lidar_prev = {"t_s": nav.state.t_s, "points_scene": pts}
    K = cam.intrinsics
    uv = rng.uniform([100, 100], [400, 400], size=(50, 2))
    rays = np.stack([(uv[:, 0] - K.cx_px) / K.fx_px, (uv[:, 1] - K.cy_px) / K.fy_px, np.ones(50)], 1) @ Rsc.T
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    truth = ((p0 - c) @ n) / (rays @ n)
    got = nav._lidar_depth(cam, nav.state.t_s, uv)
    assert np.all(np.isfinite(got))
    # pixel rounding of the feature costs up to half a pixel of the depth gradient: well under 0.1 %
    assert np.max(np.abs(got / truth - 1.0)) < 1e-3, np.abs(got / truth - 1.0).max()
    # a block in front of half the window: the nearest surface wins
    step = pts.copy()
    front = (pts - c) @ Rsc[:, 0] > 0.0
    step[front] = c + 0.8 * (pts[front] - c)
    nav._lidar_prev = {"t_s": nav.state.t_s, "points_scene": step}
    edge = np.array([[K.cx_px + 1.0, K.cy_px]])
    ray = np.array([1.0 / K.fx_px, 0.0, 1.0]) @ Rsc.T
    ray /= np.linalg.norm(ray)
    assert nav._lidar_depth(cam, nav.state.t_s, edge)[0] == pytest.approx(0.8 * ((p0 - c) @ n) / (ray @ n), rel=0.01)


def _attitude_run(star_tracker: bool):
    """The synthetic descent with 0.2 deg of initial attitude error, with or without a 2 Hz star tracker."""
    from gnc_client.flight.navigation.geometry import so3_log
    from gnc_client.star_tracker import StarTracker, StarTrackerParams

    params = StarTrackerParams(sigma_cross_boresight_arcsec=10.0, sigma_roll_arcsec=60.0)
    tracker = StarTracker(params, np.random.default_rng(11))
    errs, nis = [], []

    def hook(t, nav, traj):
        if star_tracker:
            sample = tracker.sample(t, matrix_to_quat(traj.R(t)))
            nav.attitude_fix(t, sample.attitude_wxyz, params.covariance_scene(nav.state.R_scene_body))
        e = so3_log(traj.R(t) @ nav.state.R_scene_body.T)
        errs.append(e)
        nis.append(float(e @ np.linalg.solve(nav.state.covariance[6:9, 6:9], e)))

    S.run(seed=4, duration_s=20.0, imu_dt=0.04, lidar_mode="tracks", hooks={"frame_end": hook},
          p0_sigma={"sigma_attitude_rad": np.radians(0.2)})
    return np.array(errs), np.array(nis)


def test_star_tracker_bounds_attitude_error_and_stays_consistent():
    arcsec = np.pi / 180 / 3600
    errs, nis = _attitude_run(star_tracker=True)
    without, _ = _attitude_run(star_tracker=False)
    late = slice(len(errs) // 2, None)
    # 10 arcsec across the boresight, 60 about it, with the gyro's noise between samples
    # (measured: median 29, worst 64 arcsec over the second half)
    assert np.max(np.linalg.norm(errs[late], axis=1)) < 90 * arcsec
    # the terrain alone leaves 0.25 deg (median 917 arcsec)
    assert np.median(np.linalg.norm(without[late], axis=1)) > 10 * np.median(np.linalg.norm(errs[late], axis=1))
    assert in_band(nis, LO3, HI3) >= 0.8


def test_lidar_two_sighting_check_drops_a_false_match_and_confirms_the_rest():
    """Two Lidar frames of the same ground from the same (estimated) pose: tracks whose sightings
    agree are kept and may start landmarks; one whose second sighting lies 60 m away on the ground
    (a false match) is dropped; a track seen for the first time is kept but may not start one."""
    rng = np.random.default_rng(5)
    traj = S.Trajectory()
    nav, _, _ = S.make_navigator(traj, rng, lidar=True)
    st = nav.state
    T = nav.lidar.T_body_sensor
    R_ss = st.R_scene_body @ T[:3, :3]
    c = st.position_m + st.R_scene_body @ T[:3, 3]
    y = np.array([[5.0, -3.0, 600.0], [-20.0, 10.0, 590.0], [12.0, 30.0, 610.0]])
    normals = np.tile([0.0, 0.0, -1.0], (3, 1))
    keep, confirmed = nav._lidar_track_check(np.array([1, 2, 3]), y, normals, R_ss, c)
    assert keep.all() and not confirmed.any()            # nothing to compare with yet
    y2 = y + rng.normal(scale=0.05, size=y.shape)
    y2[2, 0] += 60.0       # track 3 jumped to other ground (beams here are 6.7 m apart at 610 m)
    y2 = np.vstack([y2, [[0.0, 0.0, 605.0]]])
    keep, confirmed = nav._lidar_track_check(np.array([1, 2, 3, 4]), y2, np.tile([0.0, 0.0, -1.0], (4, 1)), R_ss, c)
    assert keep.tolist() == [True, True, False, True]
    assert confirmed.tolist() == [True, True, False, False]


def test_lidar_tracks_start_landmarks_only_where_allowed():
    rng = np.random.default_rng(6)
    traj = S.Trajectory()
    nav, _, _ = S.make_navigator(traj, rng, lidar=True)
    y = np.array([[5.0, -3.0, 600.0], [-20.0, 10.0, 590.0], [12.0, 30.0, 610.0]])
    nav.lidar_tracks(0.0, np.array([10, 11, 12]) + 10_000_000, y, may_initialise=np.array([False, True, False]))
    assert nav.state.n_landmarks == 1
    with pytest.raises(ValueError, match="may_initialise"):
        nav.lidar_tracks(0.0, np.array([1, 2]), y[:2], may_initialise=np.array([True]))


def test_lidar_frame_without_relief_above_the_range_noise_gives_no_tracks():
    """A flat plane under 0.1 m range noise (the mount's sigma): the relief image is noise, so no
    Lidar landmark is observed or started; the same frame over the analytic terrain gives tracks."""
    rng = np.random.default_rng(8)
    traj = S.Trajectory()
    counts = {}
    for name, terrain in (("flat", None), ("terrain", S.AnalyticTerrain(rng))):
        nav, _, _ = S.make_navigator(traj, rng, lidar=True, lidar_landmarks=True, velocity_aid=False)
        for k, t in enumerate((0.5, 1.0, 1.5)):
            nav.imu(t, np.array([0.0, 0.0, S.G_ENCELADUS]), np.zeros(3))
            if terrain is None:
                v, u = np.mgrid[0:64, 0:64]
                ang = np.radians(40) / 64
                d = np.stack([(u - 31.5) * ang, (v - 31.5) * ang, np.ones((64, 64))], axis=2)
                grid = d * 600.0 + rng.normal(scale=0.1, size=(64, 64, 1)) * d / np.linalg.norm(d, axis=2, keepdims=True)
            else:
                grid = S.lidar_grid(traj, t, terrain, S.T_BODY_LIDAR, (64, 64), np.radians(40), rng)
            nav.lidar_frame(t, grid)
        counts[name] = sum(len(r.accepted_ids) + len(r.rejected_ids) for r in nav.reports if r.kind == "lidar_point")
        counts[name + "_landmarks"] = nav.state.n_landmarks
    assert counts["flat"] == 0 and counts["flat_landmarks"] == 0
    assert counts["terrain_landmarks"] > 0
