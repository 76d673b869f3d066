"""Lidar-to-DEM registration: recovers a known offset, its attitude Jacobian, bilinear gradients."""
from pathlib import Path

import numpy as np
import pytest

from gnc_client.flight.navigation import dem_update as DU
from gnc_client.flight.navigation.dem_match import DemGrid, match_cloud, translation_attitude_jacobian
from gnc_client.flight.navigation.geometry import so3_exp


def _terrain(x, y):
    # a canyon-like trough plus bumps: unique in both horizontal directions
    return (-60.0 * np.exp(-((x * 0.5 + y * 0.87) / 150.0) ** 2) + 6.0 * np.sin(x / 37.0) * np.cos(y / 53.0)
            + 3.0 * np.sin((x - 2 * y) / 23.0))


@pytest.fixture(scope="module")
def dem():
    cell = 4.0
    xs = -1000.0 + cell * np.arange(501)
    ys = -1000.0 + cell * np.arange(501)
    X, Y = np.meshgrid(xs, ys)          # rows: y increasing (south to north)
    return DemGrid(_terrain(X, Y), xs[0], ys[0], cell, sigma_m=0.5, correlation_m=16.0)


def _cloud(rng, n=4000, centre=(120.0, -80.0), half=200.0, noise_m=0.3):
    x = centre[0] + rng.uniform(-half, half, n)
    y = centre[1] + rng.uniform(-half, half, n)
    return np.stack([x, y, _terrain(x, y) + rng.normal(0, noise_m, n)], axis=1)


def test_bilinear_gradient_matches_central_differences(dem):
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-900, 900, 50), rng.uniform(-900, 900, 50)
    z, gx, gy = dem.sample(x, y)
    h = 1e-4
    # inside a cell the bilinear surface is smooth: central differences agree with its gradient
    np.testing.assert_allclose(gx, (dem.sample(x + h, y)[0] - dem.sample(x - h, y)[0]) / (2 * h), atol=1e-5)
    np.testing.assert_allclose(gy, (dem.sample(x, y + h)[0] - dem.sample(x, y - h)[0]) / (2 * h), atol=1e-5)
    # and the nodes reproduce the heights
    np.testing.assert_allclose(dem.sample(dem.x0_m + 4.0 * 7, dem.y0_m + 4.0 * 9)[0], dem.heights_m[9, 7])
    assert np.isnan(dem.sample(5000.0, 0.0)[0])


def test_recovers_a_horizontal_and_vertical_offset(dem):
    rng = np.random.default_rng(1)
    true = _cloud(rng)
    err = np.array([23.0, -31.0, 7.5])          # the estimate's cloud is off by -err
    fix = match_cloud(true - err, np.array([0.0, 0.0, 1500.0]), dem, sigma_xy_m=20.0)
    assert fix.ok, fix.reason
    np.testing.assert_allclose(fix.offset_m, err, atol=0.5)
    sig = np.sqrt(np.diag(fix.covariance))
    assert np.all(sig < 2.0) and np.all(np.abs(fix.offset_m - err) < 4 * sig + 0.1)


def test_refuses_a_cloud_off_the_dem(dem):
    rng = np.random.default_rng(2)
    fix = match_cloud(_cloud(rng, centre=(3000.0, 0.0)), np.zeros(3), dem, sigma_xy_m=5.0)
    assert not fix.ok and "leaves the DEM" in fix.reason


def test_attitude_jacobian_predicts_the_fit_of_a_rotated_cloud(dem):
    rng = np.random.default_rng(3)
    body = np.array([100.0, -50.0, 900.0])
    true = _cloud(rng, noise_m=0.0)
    dth = np.array([2e-3, -1.5e-3, 1e-3])
    # estimate's attitude is off: R_true = Exp(dth) R_est, so est points = body + Exp(-dth)(true - body)
    est = body + (true - body) @ so3_exp(-dth).T
    fix = match_cloud(est, body, dem, sigma_xy_m=3.0)
    assert fix.ok, fix.reason
    predicted = fix.J_attitude @ dth
    # the translation-only fit absorbs the rotation as predicted (to the model's linear order)
    np.testing.assert_allclose(fix.offset_m, predicted, atol=0.05 * np.linalg.norm(predicted) + 0.05)
    assert np.linalg.norm(predicted) > 1.0
    # and M is the weighted least-squares translation that best explains point shifts dth x a_i
    J = rng.normal(size=(40, 3))
    a = rng.normal(size=(40, 3)) * 100.0
    w = rng.uniform(0.5, 1.0, 40)
    shift_resid = np.einsum("ni,ni->n", J, np.cross(dth, a))
    t_ls = np.linalg.lstsq(J * np.sqrt(w)[:, None], shift_resid * np.sqrt(w), rcond=None)[0]
    np.testing.assert_allclose(translation_attitude_jacobian(J, w, a) @ dth, t_ls, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("half_m, horizontal", [(200.0, True), (25.0, False)])
def test_a_small_cloud_fixes_only_the_height(dem, half_m, horizontal):
    """Through the navigator: a cloud spanning under dem_fix_min_extent_cells DEM cells (low in
    the descent) updates the height only; a wide one the full position."""
    from gnc_client.flight.navigation import ekf_slam as E
    from gnc_client.flight.navigation import fusion as FU
    from gnc_client.flight.navigation.geometry import matrix_to_quat

    from . import synthetic as S

    rng = np.random.default_rng(4)
    R = S.nadir_attitude(0.0)
    c_true = np.array([120.0, -80.0, 600.0])
    err = np.array([9.0, -7.0, 3.0])
    scene_pts = _cloud(rng, centre=c_true[:2], half=half_m, noise_m=0.05)
    sensor_pts = (scene_pts - c_true) @ R                     # what the Lidar reports (its frame = body)
    st = E.initial_state(0.0, c_true + err, [0, 0, 0], matrix_to_quat(R), sigma_position_m=15.0,
                         sigma_attitude_rad=1e-4)
    cfg = FU.NavigatorConfig(dem_fix_bias=False)
    nav = FU.TerrainRelativeNavigator(st, S.gravity, [], lidar=FU.LidarMount("lidar", np.eye(4), np.radians(20)),
                                      config=cfg)
    nav.dem = dem
    rep = nav.dem_fix(0.0, sensor_pts)
    assert rep is not None and rep.n_accepted == 1
    moved = nav.state.position_m - (c_true + err)
    assert abs(nav.state.position_m[2] - c_true[2]) < 1.0            # the height is fixed either way
    if horizontal:
        assert np.linalg.norm(nav.state.position_m[:2] - c_true[:2]) < 0.5 * np.linalg.norm(err[:2])
    else:
        assert np.all(np.abs(moved[:2]) < 0.05)                      # the horizontal is left alone


def _recorded_fix():
    """The first DEM fix of default-scene seed 4150813551, as flown: 3000 points of a 1690 m range
    Lidar cloud over the canyon, placed with the estimated pose (position 15 m and attitude 0.47 deg
    off), and the prior DEM around it."""
    d = np.load(Path(__file__).parent / "data" / "dem_fix_tilted_cloud.npz")
    dem = DemGrid(d["dem_heights_m"].astype(float), float(d["dem_x0_m"]), float(d["dem_y0_m"]), float(d["dem_cell_m"]),
                  float(d["dem_sigma_m"]), float(d["dem_correlation_m"]))
    return d, dem


def test_tilt_aware_fit_finds_the_right_dip_of_a_canyon_from_high_gate():
    d, dem = _recorded_fix()
    pts, body = d["points_scene_m"].astype(float), d["body_position_m"]
    dp, dth = d["true_position_error_m"], d["true_attitude_error_rad"]
    # translation only: the attitude error tilts the cloud by a ramp of +-1.4 m, which a shift
    # along the canyon axis fits better than the true one (50 m off: the fix that broke the run)
    plain = match_cloud(pts, body, dem, float(d["sigma_xy_m"]))
    assert plain.ok
    assert np.linalg.norm(plain.offset_m[:2] - (dp + plain.J_attitude @ dth)[:2]) > 30.0
    # with the tilt fitted under the filter's attitude prior (0.2 deg per axis)
    fix = match_cloud(pts, body, dem, float(d["sigma_xy_m"]), tilt_sigma_rad=np.radians(0.2))
    assert fix.ok, fix.reason
    predicted = dp + fix.J_attitude @ dth
    assert np.linalg.norm(fix.offset_m[:2] - predicted[:2]) < 6.0      # inside the filter's 6 m DEM-fix bias sigma
    assert abs(fix.offset_m[2] - predicted[2]) < 0.5
    # the tilt takes the roll and pitch out of the translation: its height is the position error's
    assert abs(fix.offset_m[2] - dp[2]) < 0.5


def test_tilt_aware_fit_agrees_with_its_attitude_jacobian(dem):
    rng = np.random.default_rng(4)
    body = np.array([-700.0, -900.0, 1500.0])
    true = _cloud(rng, centre=(100.0, 0.0), half=350.0)
    dth = np.radians([-0.1, 0.43, 0.14])
    dp = np.array([1.4, -15.0, -25.0])
    est = body - dp + (true - body) @ so3_exp(-dth).T
    fix = match_cloud(est, body - dp, dem, sigma_xy_m=17.0, tilt_sigma_rad=np.radians(0.25))
    assert fix.ok, fix.reason
    np.testing.assert_allclose(fix.offset_m, dp + fix.J_attitude @ dth, atol=0.3)
    assert abs(fix.offset_m[2] - dp[2]) < 0.3
    with pytest.raises(ValueError, match="tilt_sigma_rad"):
        match_cloud(est, body - dp, dem, sigma_xy_m=17.0, tilt_sigma_rad=-1.0)


@pytest.mark.parametrize("floor_rad, expected_rad", [(np.radians(0.2), np.radians(0.2)), (0.0, 3e-5)])
def test_the_dem_fix_tilt_prior_never_falls_under_its_floor(dem, monkeypatch, floor_rad, expected_rad):
    """With a star tracker's arcsecond attitude sigma (1e-5 rad) the tilt prior would be 3e-5 rad
    and pin the fitted tilt, which also carries the DEM's own error; the floor keeps it free."""
    from gnc_client.flight.navigation import ekf_slam as E
    from gnc_client.flight.navigation import fusion as FU
    from gnc_client.flight.navigation.geometry import matrix_to_quat

    from . import synthetic as S

    from gnc_client.flight.navigation import dem_match as DM

    seen = {}
    real = DM.match_cloud

    def spy(*args, **kwargs):
        seen["tilt_sigma_rad"] = kwargs["tilt_sigma_rad"]
        return real(*args, **kwargs)

    monkeypatch.setattr(DM, "match_cloud", spy)
    rng = np.random.default_rng(4)
    R = S.nadir_attitude(0.0)
    c_true = np.array([120.0, -80.0, 600.0])
    sensor_pts = (_cloud(rng, centre=c_true[:2], half=200.0, noise_m=0.05) - c_true) @ R
    st = E.initial_state(0.0, c_true, [0, 0, 0], matrix_to_quat(R), sigma_position_m=5.0, sigma_attitude_rad=1e-5)
    nav = FU.TerrainRelativeNavigator(st, S.gravity, [], lidar=FU.LidarMount("lidar", np.eye(4), np.radians(20)),
                                      config=FU.NavigatorConfig(dem_fix_bias=False, dem_fix_tilt_floor_rad=floor_rad))
    nav.dem = dem
    nav.dem_fix(0.0, sensor_pts)
    assert seen["tilt_sigma_rad"] == pytest.approx(expected_rad, rel=1e-6)


def _weak_axis_canyon(x, y):
    # a trough along (0.5, 0.87) whose relief along the axis is a few decimetres: the fit is sure
    # across the axis and unsure along it, as on the tiger-stripe canyons
    across = x * 0.87 - y * 0.5
    along = x * 0.5 + y * 0.87
    return (-40.0 * np.exp(-(across / 120.0) ** 2) + 4.0 * np.sin(across / 19.0)
            + 0.4 * np.sin(along / 41.0) + 0.3 * np.cos(along / 27.0 + across / 90.0))


def _weak_axis_dem(seed: int = 100, cell: float = 4.0, sigma_m: float = 1.0):
    """The weak-axis canyon as an orbital DEM: truth plus one draw of the stereo error model."""
    from scenes.dem_error import correlated_error

    xs = -600.0 + cell * np.arange(int(1200 / cell) + 1)
    X, Y = np.meshgrid(xs, xs)
    truth = _weak_axis_canyon(X, Y)
    rng = np.random.default_rng(seed)
    return DemGrid(truth + correlated_error(rng, truth.shape, sigma_m, 2.0), xs[0], xs[0], cell, sigma_m, 16.0 * cell / 4.0)


def test_the_fits_own_covariance_is_honest_on_a_weak_axis():
    """Against the truth, over independent draws of a 1 m DEM error: on a canyon with almost no
    relief along its axis the plain fit (no bootstrap) must not read the error's slopes or dips
    as relief. Along the axis its sigma holds the error (the terrain leaves that direction open);
    across it the fix stays sharp and its sigma is the error's."""
    shift = np.array([3.0, -2.0, 1.0])
    axis = np.array([0.5, 0.87]) / np.linalg.norm([0.5, 0.87])
    across = np.array([axis[1], -axis[0]])
    d2, e_al, s_al, e_ac, s_ac = [], [], [], [], []
    for k in range(14):
        dem = _weak_axis_dem(100 + k)
        rng = np.random.default_rng(200 + k)
        x, y = rng.uniform(-180, 180, 3000), rng.uniform(-180, 180, 3000)
        cloud = np.stack([x, y, _weak_axis_canyon(x, y) + rng.normal(0, 0.05, 3000)], axis=1) - shift
        fix = match_cloud(cloud, np.array([0.0, 0.0, 900.0]), dem, sigma_xy_m=4.0, tilt_sigma_rad=np.radians(0.2))
        assert fix.ok, fix.reason
        r = fix.offset_m[:2] - shift[:2]
        C = fix.covariance[:2, :2]
        d2.append(r @ np.linalg.solve(C, r))
        e_al.append(float(r @ axis))
        s_al.append(float(np.sqrt(axis @ C @ axis)))
        e_ac.append(float(r @ across))
        s_ac.append(float(np.sqrt(across @ C @ across)))
    e_al, s_al, e_ac, s_ac = map(np.array, (e_al, s_al, e_ac, s_ac))
    assert np.sum(np.array(d2) > 13.8) <= 1               # chi^2_2 99.9 %: 0.014 of 14 expected
    assert np.all(np.abs(e_al) < 3.0 * s_al)
    assert np.median(s_al) > 2.0 * np.median(np.abs(e_al))
    assert np.median(s_ac) < 1.5                           # across the axis the fix is still sharp
    assert 0.3 < np.sqrt(np.mean((e_ac / s_ac) ** 2)) < 2.0


def test_fixes_on_a_weak_axis_canyon_never_collapse_the_along_axis_covariance():
    """Through the navigator: a lander hovering 600 m over the weak-axis canyon takes 30 DEM fixes
    in 60 s, every one over the same orbital DEM (one draw of its error, as in flight). The fixes
    pin the position across the axis; along it the terrain says almost nothing, so the filter's
    sigma there must stay wide enough to hold its error (and must not shrink to a few metres)."""
    from gnc_client.flight.navigation import ekf_slam as E
    from gnc_client.flight.navigation import fusion as FU
    from gnc_client.flight.navigation.geometry import matrix_to_quat

    from . import synthetic as S

    dem = _weak_axis_dem(107, cell=2.0, sigma_m=0.5)
    axis = np.array([0.5, 0.87, 0.0]) / np.linalg.norm([0.5, 0.87])
    across = np.array([0.87, -0.5, 0.0]) / np.linalg.norm([0.87, -0.5])
    R = S.nadir_attitude(0.0)
    c_true = np.array([20.0, -30.0, 600.0])
    err0 = 12.0 * axis + 6.0 * across + np.array([0.0, 0.0, 2.0])
    st = E.initial_state(0.0, c_true + err0, [0, 0, 0], matrix_to_quat(R), sigma_position_m=15.0,
                         sigma_velocity_m_per_s=0.05, sigma_attitude_rad=1e-4)
    nav = FU.TerrainRelativeNavigator(st, S.gravity, [], lidar=FU.LidarMount("lidar", np.eye(4), np.radians(20)),
                                      config=FU.dem_fix_config_for(FU.NavigatorConfig(), dem.sigma_m))
    nav.dem = dem
    rng = np.random.default_rng(11)
    hover = R.T @ np.array([0.0, 0.0, S.G_ENCELADUS])       # specific force of a hover, body frame
    worst = []
    for k in range(30):
        t = 2.0 * (k + 1)
        for j in range(20):
            nav.imu(t - 2.0 + 0.1 * (j + 1), hover, np.zeros(3))
        x = c_true[0] + rng.uniform(-105, 105, 3000)
        y = c_true[1] + rng.uniform(-105, 105, 3000)
        scene = np.stack([x, y, _weak_axis_canyon(x, y) + rng.normal(0, 0.05, 3000)], axis=1)
        nav.dem_fix(t, (scene - c_true) @ R)
        P = nav.state.position_covariance
        e = nav.state.position_m - c_true
        worst.append((float(e @ axis), float(np.sqrt(axis @ P @ axis)), float(e @ across),
                      float(np.sqrt(across @ P @ across))))
    e_al, s_al, e_ac, s_ac = np.array(worst).T
    assert np.all(np.abs(e_al) < 3.0 * s_al), list(zip(e_al.round(1), s_al.round(1)))
    assert s_al[-1] > 4.0
    # across the axis the fixes work: the error goes, and the sigma is the DEM-fix bias's floor
    assert abs(e_ac[-1]) < 1.0 and s_ac[-1] < 4.0


def test_the_bootstrap_never_makes_a_weak_axis_fix_over_confident():
    """Against the truth: fix errors over independent draws of a 1 m DEM error (the stereo model).
    The bootstrap's spread adds to a fit covariance that already leaves the weak axis open, so
    the errors' d^2 lie at or under chi^2_2's, and the large sigma lies along the axis."""
    from scenes.dem_error import correlated_error

    cell = 4.0
    xs = -600.0 + cell * np.arange(301)
    X, Y = np.meshgrid(xs, xs)
    truth = _weak_axis_canyon(X, Y)
    shift = np.array([3.0, -2.0, 1.0])
    d2_boot, majors = [], []
    for k in range(14):
        rng = np.random.default_rng(100 + k)
        dem = DemGrid(truth + correlated_error(rng, truth.shape, 1.0, 2.0), xs[0], xs[0], cell, 1.0, 16.0)
        x, y = rng.uniform(-180, 180, 3000), rng.uniform(-180, 180, 3000)
        cloud = np.stack([x, y, _weak_axis_canyon(x, y) + rng.normal(0, 0.05, 3000)], axis=1) - shift
        fix = match_cloud(cloud, np.array([0.0, 0.0, 900.0]), dem, sigma_xy_m=4.0, tilt_sigma_rad=np.radians(0.2),
                          bootstrap_draws=8, rng=rng)
        assert fix.ok, fix.reason
        assert fix.bootstrap_draws == 8
        r = fix.offset_m[:2] - shift[:2]
        d2_boot.append(r @ np.linalg.solve(fix.covariance[:2, :2], r))
        w, V = np.linalg.eigh(fix.covariance[:2, :2])
        majors.append(abs(V[:, 1] @ np.array([0.5, 0.87])))
    assert np.median(d2_boot) < 4.0 and np.max(d2_boot) < 13.8     # chi^2_2 median 1.39, 99.9 % 13.8
    assert np.median(majors) > np.cos(np.radians(20.0))  # the large sigma lies along the canyon axis


def test_bootstrap_is_deterministic_and_checks_its_arguments(dem):
    cloud = _cloud(np.random.default_rng(3)) - np.array([2.0, 1.0, 0.5])
    body = np.array([0.0, 0.0, 1500.0])
    a = match_cloud(cloud, body, dem, 5.0, bootstrap_draws=4, rng=np.random.default_rng(7))
    b = match_cloud(cloud, body, dem, 5.0, bootstrap_draws=4, rng=np.random.default_rng(7))
    assert a.ok and np.array_equal(a.covariance, b.covariance) and np.array_equal(a.offset_m, b.offset_m)
    plain = match_cloud(cloud, body, dem, 5.0)
    np.testing.assert_array_equal(plain.offset_m, a.offset_m)        # the bootstrap only widens the covariance
    assert np.all(np.diag(a.covariance) >= np.diag(plain.covariance))
    with pytest.raises(ValueError, match="needs rng"):
        match_cloud(cloud, body, dem, 5.0, bootstrap_draws=4)
    with pytest.raises(ValueError, match="bootstrap_draws"):
        match_cloud(cloud, body, dem, 5.0, bootstrap_draws=-1, rng=np.random.default_rng(0))


def test_the_fix_bias_covariance_takes_the_bootstrap_with_its_floors():
    from gnc_client.flight.navigation import fusion as FU
    from gnc_client.flight.navigation.dem_match import DemFix

    nav_cfg = FU.NavigatorConfig(dem_fix_bootstrap_floor_xy_m=0.5, dem_fix_floor_z_m=0.8)
    nav = FU.TerrainRelativeNavigator.__new__(FU.TerrainRelativeNavigator)
    nav.config = nav_cfg
    u = np.array([0.5, 0.87]) / np.linalg.norm([0.5, 0.87])
    boot = np.zeros((3, 3))
    boot[:2, :2] = 25.0 * np.outer(u, u)               # 5 m along the axis, nothing across it
    boot[2, 2] = 0.01
    fix = DemFix(True, np.zeros(3), boot + 0.01 * np.eye(3), np.zeros((3, 3)), 100, 1.0, bootstrap_covariance=boot,
                 bootstrap_draws=8)
    C = DU.bias_covariance(fix, nav.config)
    w, V = np.linalg.eigh(C[:2, :2])
    np.testing.assert_allclose(w, [0.25, 25.0], rtol=1e-9)            # the across-axis floor, 0.5 m
    assert abs(V[:, 1] @ u) > 0.999
    assert C[2, 2] == pytest.approx(0.64)
    plain = DemFix(True, np.zeros(3), np.eye(3), np.zeros((3, 3)), 100, 1.0)
    np.testing.assert_allclose(np.diag(DU.bias_covariance(plain, nav.config)), [16.0, 16.0, 0.64])


def test_a_fix_is_used_only_along_the_directions_it_knows_better_than_the_filter():
    from gnc_client.flight.navigation import fusion as FU
    from gnc_client.flight.navigation.dem_match import DemFix

    nav = FU.TerrainRelativeNavigator.__new__(FU.TerrainRelativeNavigator)
    nav.config = FU.NavigatorConfig(dem_fix_max_bias_to_position_sigma=2.0, dem_fix_min_extent_cells=16.0)
    axis = np.array([0.0, 1.0])                          # a canyon along y: 30 m sigma along it, 1 m across
    boot = np.diag([1.0, 900.0, 0.04])
    fix = DemFix(True, np.zeros(3), boot + 0.01 * np.eye(3), np.zeros((3, 3)), 100, 1.0, bootstrap_covariance=boot,
                 bootstrap_draws=6)
    narrow = np.diag([100.0, 100.0, 4.0])               # 10 m position sigma: 30 m > 2 x 10 m, the axis is dropped
    Q = DU.fix_directions(DU.bias_covariance(fix, nav.config), True, narrow, 40.0, nav.config)
    assert Q.shape == (2, 3)
    assert abs(Q[0, :2] @ axis) < 1e-9 and abs(abs(Q[0, 0]) - 1.0) < 1e-9
    np.testing.assert_array_equal(Q[-1], [0.0, 0.0, 1.0])
    wide = np.diag([400.0, 400.0, 4.0])                 # 20 m: 30 m <= 40 m, both kept
    assert DU.fix_directions(DU.bias_covariance(fix, nav.config), True, wide, 40.0, nav.config).shape == (3, 3)
    np.testing.assert_array_equal(DU.fix_directions(DU.bias_covariance(fix, nav.config), True, wide, 10.0, nav.config),
                                  [[0.0, 0.0, 1.0]])
    plain = DemFix(True, np.zeros(3), np.eye(3), np.zeros((3, 3)), 100, 1.0)   # no bootstrap: the old rule
    assert DU.fix_directions(DU.bias_covariance(plain, nav.config), False, narrow, 40.0, nav.config).shape == (3, 3)


def test_the_bias_slot_never_takes_a_sigma_the_fix_would_not_be_used_with():
    from gnc_client.flight.navigation import fusion as FU

    nav = FU.TerrainRelativeNavigator.__new__(FU.TerrainRelativeNavigator)
    nav.config = FU.NavigatorConfig(dem_fix_max_bias_to_position_sigma=2.0)
    C = DU.cap_to_position(np.diag([1.0, 900.0, 0.5]), np.diag([100.0, 100.0, 4.0]), nav.config)
    np.testing.assert_allclose(C, np.diag([1.0, 400.0, 0.5]), atol=1e-9)      # 30 m along y capped at 2 x 10 m


def test_the_bootstrap_scale_scales_only_the_bootstrap_share():
    from gnc_client.flight.navigation.dem_match import DemFix

    boot = np.diag([4.0, 9.0, 0.25])
    fix = DemFix(True, np.ones(3), boot + 0.5 * np.eye(3), np.zeros((3, 3)), 100, 1.0, bootstrap_covariance=boot,
                 bootstrap_draws=6)
    half = DU.scale_bootstrap(fix, 0.5)
    np.testing.assert_allclose(half.bootstrap_covariance, 0.5 * boot)
    np.testing.assert_allclose(half.covariance, 0.5 * boot + 0.5 * np.eye(3))
    np.testing.assert_array_equal(half.offset_m, fix.offset_m)
    assert DU.scale_bootstrap(fix, 1.0) is fix
    plain = DemFix(True, np.ones(3), np.eye(3), np.zeros((3, 3)), 100, 1.0)
    assert DU.scale_bootstrap(plain, 0.5) is plain
    with pytest.raises(ValueError, match="dem_fix_bootstrap_variance_scale"):
        DU.scale_bootstrap(fix, 0.0)


#: the NavigatorConfig fields a prior DEM's sigma scales (all in metres)
_DEM_SIGMA_SCALED_FIELDS = ("dem_fix_floor_xy_m", "dem_fix_floor_z_m", "dem_fix_white_xy_m", "dem_fix_white_z_m",
                            "dem_fix_bootstrap_floor_xy_m")


def test_dem_fix_floors_follow_the_prior_dems_sigma():
    """The floors were measured on the 1 m-sigma DEM: that DEM keeps them, a finer one scales them,
    and the fix-bias covariance the filter then uses is the scaled one."""
    from gnc_client.flight.navigation import fusion as FU
    from gnc_client.flight.navigation.dem_match import DemFix

    base = FU.NavigatorConfig()
    assert FU.dem_fix_config_for(base, FU.DEM_FIX_FLOORS_REFERENCE_SIGMA_M) is base
    half = FU.dem_fix_config_for(base, 0.5)
    for name in _DEM_SIGMA_SCALED_FIELDS:
        assert getattr(half, name) == pytest.approx(0.5 * getattr(base, name)), name
    assert half.dem_fix_tilt_floor_rad == base.dem_fix_tilt_floor_rad
    nav = FU.TerrainRelativeNavigator.__new__(FU.TerrainRelativeNavigator)
    nav.config = half
    plain = DemFix(True, np.zeros(3), np.eye(3), np.zeros((3, 3)), 100, 1.0)
    np.testing.assert_allclose(np.diag(DU.bias_covariance(plain, nav.config)), [4.0, 4.0, 0.16])   # 2 m, 2 m, 0.4 m
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="dem_sigma_m"):
            FU.dem_fix_config_for(base, bad)


def test_the_navigation_block_scales_the_floors_to_the_prior_map_it_is_given():
    from types import SimpleNamespace

    import dataclasses
    from gnc_client.dynamics import GravityModel, TruthState
    from gnc_client.flight.nav_block import NavigationBlock
    from scenes.schema import load_scene
    from scenes.seeding import subsystem_rng

    root = Path(__file__).resolve().parents[4]
    scene = load_scene(root / "scenes" / "test_small.toml")
    gravity = GravityModel.from_site(scene.site_frame)
    truth = TruthState.upright(0.0, np.array([0.0, 0.0, 300.0]), np.zeros(3), scene.lander.wet_mass_kg, thrust_N=0.0)
    nav = NavigationBlock.create(scene, truth, gravity, {}, {}, subsystem_rng(1, "navigation.init"))
    before = nav.navigator.config
    n = 64
    prior = SimpleNamespace(image=np.zeros((n, n), np.float32), dem_m=np.zeros((n, n), np.float32), spacing_m=2.0,
                            origin_m=np.array([-64.0, -64.0]), dem_sigma_m=0.5, extras={})
    nav.attach_prior_map(prior)
    after = nav.navigator.config
    assert after.dem_fix_floor_xy_m == pytest.approx(0.5 * before.dem_fix_floor_xy_m)
    assert nav.navigator.dem.sigma_m == pytest.approx(0.5) and nav.navigator.dem.cell_m == 2.0
    assert dataclasses.replace(after, **{f: getattr(before, f) for f in _DEM_SIGMA_SCALED_FIELDS}) == before
    nav.attach_prior_map(prior)                     # a second map scales from the config as built
    assert nav.navigator.config == after


def test_initial_acquisition_on_the_dem_searches_three_sigma_of_a_poor_estimate(dem):
    """A DEM fix from a 50 m (1 sigma) estimate that is 2.6 sigma off still finds the terrain."""
    rng = np.random.default_rng(9)
    true = _cloud(rng, half=300.0)
    err = np.array([-95.0, 88.0, 12.0])
    fix = match_cloud(true - err, np.array([0.0, 0.0, 1500.0]), dem, sigma_xy_m=50.0,
                      tilt_sigma_rad=np.radians(0.2))
    assert fix.ok, fix.reason
    r = fix.offset_m - err
    assert np.linalg.norm(r[:2]) < 3.0, r
    assert r @ np.linalg.solve(fix.covariance, r) < 16.3                 # chi^2_3 99.9 %


def test_a_cloud_partly_off_the_dem_is_still_matched_where_it_lies():
    """An oblique cloud whose far part (15 % of its points) runs off the DEM's edge: every
    candidate of the coarse search then misses more points than the trimmed tenth. The search must
    still compare the candidates on the points they have, not call them all infinite and take its
    first cell (a corner of the window) as the fix."""
    dem = _weak_axis_dem(103, cell=2.0, sigma_m=0.5)
    rng = np.random.default_rng(21)
    east_edge = dem.x0_m + dem.cell_m * (dem.heights_m.shape[1] - 1)
    x = rng.uniform(east_edge - 340.0, east_edge + 60.0, 3000)        # 15 % beyond the edge
    y = rng.uniform(-150.0, 150.0, 3000)
    shift = np.array([1.5, -1.0, 0.4])
    cloud = np.stack([x, y, _weak_axis_canyon(x, y) + rng.normal(0, 0.05, 3000)], axis=1) - shift
    fix = match_cloud(cloud, np.array([east_edge - 150.0, 0.0, 900.0]), dem, sigma_xy_m=6.0,
                      tilt_sigma_rad=np.radians(0.2))
    assert fix.ok, fix.reason
    r = fix.offset_m - shift
    assert r @ np.linalg.solve(fix.covariance, r) < 16.3            # chi^2_3 99.9 %
    axis = np.array([0.5, 0.87]) / np.linalg.norm([0.5, 0.87])
    assert abs(r[:2] @ np.array([axis[1], -axis[0]])) < 1.0           # across the axis: where it lies
