"""Thermal camera rendered through EGL: Planck radiance, vents, sub-pixel radiance mixing, NETD noise."""
import dataclasses

import numpy as np
import pytest

from scenes.frames import matrix_to_quat
from scenes.schema import SCENES_DIR, load_scene
from sensor_server.render import radiometry
from sensor_server.render.camera import CameraIntrinsics
from sensor_server.render.synthetic import synthetic_terrain
from sensor_server.render.thermal import ThermalBackend, ThermalRenderer

NADIR = np.diag([1.0, -1.0, -1.0])
LEVELS = [("coarse", 512.0, 2.0, (0.0, 0.0)), ("fine", 128.0, 0.25, (0.0, 0.0))]
VENT = (10.0, -20.0)


def scene(**thermal):
    sc = load_scene(SCENES_DIR / "test_small.toml")
    th = dataclasses.replace(sc.sensors.thermal, **thermal)
    return dataclasses.replace(sc, sensors=dataclasses.replace(sc.sensors, thermal=th))


@pytest.fixture(scope="module")
def vent_terrain():
    def temperature(X, Y):
        r2 = (X - VENT[0]) ** 2 + (Y - VENT[1]) ** 2
        return 75.0 + 122.0 * np.exp(-r2 / (2 * 6.0**2))
    return synthetic_terrain(LEVELS, lambda X, Y: 0.0 * X, temperature_fn=temperature,
                             plume_sources_m=[[VENT[0], VENT[1], 0.0]])


def test_thermal_image_is_hotter_near_the_vent_and_matches_planck(vent_terrain):
    th = ThermalBackend(scene(width_px=64, height_px=48, fov_deg=60.0), vent_terrain)
    frame = th.capture(0.0, [VENT[0], VENT[1], 60.0], matrix_to_quat(NADIR), 3)
    img = frame["data"]
    assert frame["dtype"] == "float32" and frame["unit"] == "W m-2 sr-1" and img.dtype == np.float32
    centre = img[22:26, 30:34].mean()
    corner = img[:6, :6].mean()
    assert centre > 50 * corner
    # Far from the vent the ground is 75 K: eps * L_band(75 K). (The noise is not small there:
    # NETD 50 mK at 300 K is ~4.7 K at 75 K in 14-28 um; so compare the noise-free frame.)
    clean = th.capture(0.0, [VENT[0], VENT[1], 60.0], matrix_to_quat(NADIR), 3, noiseless=True)["data"]
    expected = 0.95 * radiometry.planck_band_radiance(75.0, 14.0, 28.0)
    assert abs(clean[:6, :6].mean() / expected - 1) < 0.01
    bt = th.table.brightness_temperature_K(clean / 0.95)
    assert abs(bt[:6, :6].mean() - 75.0) < 0.1 and bt.max() > 150.0
    th.close()


def test_sub_pixel_hot_stripe_mixes_radiance_not_temperature():
    # A 1 m wide 200 K stripe in 75 K ground, seen with 4 m pixels: the pixel holds the mean radiance.
    def temperature(X, Y):
        return np.where(np.abs(X - 0.125) < 0.5, 200.0, 75.0)
    terr = synthetic_terrain(LEVELS, lambda X, Y: 0.0 * X, temperature_fn=temperature)
    intr = CameraIntrinsics(9, 9, 25.0, 25.0, 4.0, 4.0)      # 100 m up: 4 m pixels; pixel 4 centred on x = 0
    table = radiometry.BandRadianceTable(14.0, 28.0)
    T = np.eye(4)
    T[:3, :3] = NADIR
    T[:3, 3] = [0.0, 0.0, 100.0]
    # Full-resolution geometry (lod_pixels tiny), then the default level of detail (coarse tiles).
    sharp = ThermalRenderer(terr, intr, table, 1.0, supersample=16, lod_pixels=0.05)
    img, st_sharp = sharp.render_radiance(T, 100.0)
    sharp.release()
    lod = ThermalRenderer(terr, intr, table, 1.0, supersample=16)
    img_lod, st_lod = lod.render_radiance(T, 100.0)
    lod.release()
    assert st_lod.triangles < st_sharp.triangles / 10
    # Fine-grid vertices every 0.25 m: 200 K on x = -0.25 .. 0.5, 75 K from x = -0.5 and 0.75 out;
    # the renderer interpolates vertex radiance linearly in between.
    L75, L200 = radiometry.planck_band_radiance(np.array([75.0, 200.0]), 14.0, 28.0)
    x = np.linspace(-2.0, 2.0, 4001)
    knots, temps = [-2.0, -0.5, -0.25, 0.5, 0.75, 2.0], [75.0, 75.0, 200.0, 200.0, 75.0, 75.0]
    mixed = np.interp(x, knots, [L75, L75, L200, L200, L75, L75]).mean()
    wrong = radiometry.planck_band_radiance(np.interp(x, knots, temps).mean(), 14.0, 28.0)
    got = img[4, 4]
    assert abs(got / mixed - 1) < 0.03
    assert wrong < 0.5 * mixed
    # Coarse tiles spread the stripe over neighbouring pixels but keep its radiance (box prefilter):
    # the row integral equals the truth's integral over the 36 m the row spans.
    xs = np.linspace(-18.0, 18.0, 36001)
    truth_row = np.interp(xs, [-18.0, -0.5, -0.25, 0.5, 0.75, 18.0], [L75, L75, L200, L200, L75, L75]).mean() * 9
    assert abs(img_lod[4].sum() / truth_row - 1) < 0.03


def test_thermal_noise_is_netd_times_dLdT_and_deterministic(vent_terrain):
    sc = scene(width_px=48, height_px=48, fov_deg=20.0, netd_K=0.5, netd_reference_K=300.0)
    a, b = ThermalBackend(sc, vent_terrain), ThermalBackend(sc, vent_terrain)
    q = matrix_to_quat(NADIR)
    p = [-40.0, 30.0, 50.0]                       # far from the vent: uniform 75 K ground
    clean = a.capture(2.0, p, q, 1, noiseless=True)["data"]
    f1 = a.capture(2.0, p, q, 1)["data"]
    f2 = b.capture(2.0, p, q, 1)["data"]
    f3 = a.capture(2.0, p, q, 2)["data"]
    assert f1.tobytes() == f2.tobytes() and f1.tobytes() != f3.tobytes()
    nedl = 0.5 * radiometry.planck_band_radiance_derivative(300.0, 14.0, 28.0)
    assert a.model()["nedl_W_per_m2_sr"] == pytest.approx(nedl)
    assert abs(np.std(f1 - clean) / nedl - 1) < 0.10
    a.close()
    b.close()


def _orb_inliers(a: np.ndarray, b: np.ndarray) -> tuple[int, np.ndarray]:
    """ORB (fastThreshold 5) + ratio test + RANSAC homography between two radiance frames."""
    import cv2

    def u8(img):
        lo, hi = np.percentile(img, [1, 99])
        return np.clip((img - lo) / max(hi - lo, 1e-12) * 255.0, 0, 255).astype(np.uint8)

    orb = cv2.ORB_create(nfeatures=1000, fastThreshold=5)
    ka, da = orb.detectAndCompute(u8(a), None)
    kb, db = orb.detectAndCompute(u8(b), None)
    if da is None or db is None or len(ka) < 8 or len(kb) < 8:
        return 0, np.zeros((0, 2))
    pairs = [m[0] for m in cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(da, db, k=2)
             if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    if len(pairs) < 8:
        return 0, np.zeros((0, 2))
    pa = np.float32([ka[m.queryIdx].pt for m in pairs])
    pb = np.float32([kb[m.trainIdx].pt for m in pairs])
    _, inl = cv2.findHomography(pa, pb, cv2.RANSAC, 2.0)
    inl = inl.ravel().astype(bool)
    return int(inl.sum()), (pb - pa)[inl]


def test_fissure_texture_gives_the_thermal_camera_trackable_features():
    # Two nadir frames of test_small's stripe, 150 m up and 6 m apart: the fissure texture gives
    # ORB features that match with the shift the motion predicts; the smooth stripe gives none.
    from sensor_server.terrain import build_terrain

    base = scene(width_px=320, height_px=256, fov_deg=30.0)
    shift_m, alt_m = 6.0, 150.0
    found = {}
    for contrast in (0.0, 0.25):
        T = dataclasses.replace(base.terrain.temperature, fissure_contrast=contrast, solar_heating=True)
        sc = dataclasses.replace(base, terrain=dataclasses.replace(base.terrain, temperature=T))
        terrain = build_terrain(sc)
        th = ThermalBackend(sc, terrain)
        z = float(terrain.height_m(0.0, 0.0)) + alt_m
        a = th.capture(0.0, [0.0, 0.0, z], matrix_to_quat(NADIR), 1)["data"]
        b = th.capture(1.0, [shift_m, 0.0, z], matrix_to_quat(NADIR), 2)["data"]
        found[contrast] = _orb_inliers(a, b)
        fx = th.intrinsics.fx_px
        th.close()
    n_tex, flow_px = found[0.25]
    assert n_tex >= 100
    # moving east by 6 m moves the ground 6 m / 150 m * fx to the left (image u), not along v
    np.testing.assert_allclose(np.median(flow_px, axis=0), [-shift_m / alt_m * fx, 0.0], atol=1.5)
    assert found[0.0][0] < n_tex / 5
