"""The run report: figures, GIF, page, and the page as headless Chromium renders it.

The run directory is synthetic but written by the real RunRecorder (rows,
events, HDA maps with a ground truth whose detection scores are known by
construction, sample frames, an mp4v video, terrain context), at the size of
a typical run: 2000 rows, 30 HDA cycles, 300 video frames.
"""
from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from gnc_client.recorder import SUMMARY_KEYS, RunRecorder
from gnc_client.report import load_requirements, success_criteria, write_report
from gnc_client.report.plots import detection_scores, nees_band

CHROMIUM = Path("/usr/bin/chromium")
EXPECTED_PLOTS = ("trajectory_3d", "trajectory_ground", "profiles", "nav_error", "nav_nees", "hda_maps_first",
                  "hda_maps_last", "hda_truth_first", "hda_truth_last", "hda_history", "frames")
TARGET = np.array([0.0, 0.0, -120.0])
# HDA truth built so that 300 of 400 hazardous and 150 of 3000 safe seen cells are flagged
N_HAZ, N_HIT, N_SAFE_SEEN, N_FALSE = 400, 300, 3000, 150


# ------------------------------------------------------------------------------------------
# a synthetic run written by the recorder

def terrain_z(x, y):
    return TARGET[2] + 25.0 * np.sin(x / 140.0) * np.cos(y / 190.0) - 40.0 * np.exp(-((x - 150.0) / 90.0) ** 2)


def _texture(rng: np.random.Generator, n: int = 512) -> np.ndarray:
    """A blurred random field, as a stand-in ground texture with structure at all scales."""
    base = rng.normal(size=(n, n)).astype(np.float32)
    out = sum(cv2.GaussianBlur(base, (0, 0), s) * s for s in (1.0, 4.0, 16.0))
    return cv2.normalize(out, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def _hda_arrays(k: int, t_s: float, rng: np.random.Generator, n: int = 64, cell: float = 2.0) -> dict:
    origin = TARGET[:2] - n * cell / 2
    idx = rng.permutation(n * n)
    truth = np.zeros(n * n, bool)
    truth[idx[:N_HAZ]] = True
    seen = np.zeros(n * n, bool)
    seen[idx[:N_HAZ + N_SAFE_SEEN]] = True
    safety = np.full(n * n, np.nan)
    safety[idx[:N_HIT]] = 0.1 + 0.3 * rng.random(N_HIT)                       # detected hazards
    safety[idx[N_HIT:N_HAZ]] = 0.6 + 0.3 * rng.random(N_HAZ - N_HIT)          # missed hazards
    safety[idx[N_HAZ:N_HAZ + N_FALSE]] = 0.2 + 0.3 * rng.random(N_FALSE)      # false alarms
    safety[idx[N_HAZ + N_FALSE:N_HAZ + N_SAFE_SEEN]] = 0.6 + 0.4 * rng.random(N_SAFE_SEEN - N_FALSE)
    sh = (n, n)
    yy, xx = np.mgrid[0:n, 0:n]
    slope = np.radians(3 + 12 * np.hypot(xx - n / 3, yy - n / 2) / n)
    goodness = np.where(seen, 8.0 * (1.0 - np.nan_to_num(safety)), 8.0).reshape(sh)
    chosen = TARGET + np.array([6.0, -4.0, 0.0]) if k >= 10 else TARGET
    return dict(slope_rad=slope, roughness_m=0.05 + 0.3 * rng.random(sh), rock_density=0.2 * rng.random(sh),
                safety=safety.reshape(sh), safety_valid=seen.reshape(sh), goodness=goodness,
                reach_class=np.where(np.hypot(xx - n / 2, yy - n / 2) < n / 3, 2, 1).astype(np.int8),
                science=rng.random(sh), elevation_m=terrain_z(origin[0] + xx * cell, origin[1] + yy * cell),
                truth_hazard=truth.reshape(sh), truth_slope_rad=slope, origin_m=origin, cell_m=np.asarray(cell),
                nominal_target_m=TARGET, current_target_m=TARGET if k <= 10 else chosen, chosen_target_m=chosen,
                t_s=np.asarray(t_s))


def make_run(run_dir: Path, rows: int = 2000, cycles: int = 30, video_frames: int = 300, seed: int = 7,
             lidar: bool = True, summary: bool = True) -> Path:
    rng = np.random.default_rng(seed)
    rec = RunRecorder(run_dir, video_fps=8.0)
    dt, g, m0 = 0.1, 0.113, 1200.0
    t = np.arange(rows) * dt
    T = max(t[-1], dt)
    s = t / T
    p0 = np.array([420.0, -260.0, 1400.0])
    shape = (1 - s) ** 2 * (1 + 2 * s)               # smooth 1 -> 0 with zero end slope
    dshape = -6 * s * (1 - s) / T
    pos = TARGET + (p0 - TARGET)[None, :] * shape[:, None]
    vel = (p0 - TARGET)[None, :] * dshape[:, None]
    acc = np.gradient(vel, dt, axis=0)
    mass = m0 - 0.4 * t
    cmd = mass[:, None] * (acc + np.array([0, 0, g]))
    sig_p = 0.5 + 15.0 * (1 - s)
    sig_v = 0.05 + 0.5 * (1 - s)
    alt = pos[:, 2] - terrain_z(pos[:, 0], pos[:, 1])
    phase = np.where(alt > 15.0, "approach", "terminal").astype("<U16")
    phase[: rows // 20] = "initialise"
    rec.event({"t_s": 0.0, "kind": "phase", "phase": "initialise", "seed": seed})
    rec.event({"t_s": 0.0, "kind": "plan", "reason": "initial plan to the nominal site", "status": "optimal",
               "tf_s": float(T), "fuel_kg": 80.0, "target_m": TARGET})
    # estimate errors as a filter makes them: correlated over ticks (AR(1)), unit variance in sigma units
    white = rng.normal(size=(rows, 6))
    unit = np.zeros((rows, 6))
    unit[0] = white[0]
    for k in range(1, rows):
        unit[k] = 0.98 * unit[k - 1] + math.sqrt(1 - 0.98 ** 2) * white[k]
    retarget_k = 10
    t_retarget = float(T * 0.1 + retarget_k * T * 0.7 / max(cycles, 1))
    target = np.where((t >= t_retarget)[:, None] & (cycles > retarget_k), TARGET + [6.0, -4.0, 0.0], TARGET)
    for k in range(rows):
        est_p = pos[k] + unit[k, :3] * sig_p[k]
        est_v = vel[k] + unit[k, 3:] * sig_v[k]
        rec.row({"t_s": t[k], "phase": phase[k], "x_m": pos[k, 0], "y_m": pos[k, 1], "z_m": pos[k, 2],
                 "vx_m_per_s": vel[k, 0], "vy_m_per_s": vel[k, 1], "vz_m_per_s": vel[k, 2], "qw": 1.0, "qx": 0.0,
                 "qy": 0.0, "qz": 0.0, "mass_kg": mass[k], "thrust_N": np.linalg.norm(cmd[k]) * (1 + 0.01 * rng.normal()),
                 "cmd_thrust_x_N": cmd[k, 0], "cmd_thrust_y_N": cmd[k, 1], "cmd_thrust_z_N": cmd[k, 2],
                 "est_x_m": est_p[0], "est_y_m": est_p[1], "est_z_m": est_p[2], "est_vx_m_per_s": est_v[0],
                 "est_vy_m_per_s": est_v[1], "est_vz_m_per_s": est_v[2], "sigma_x_m": sig_p[k], "sigma_y_m": sig_p[k],
                 "sigma_z_m": sig_p[k], "sigma_vx_m_per_s": sig_v[k], "sigma_vy_m_per_s": sig_v[k],
                 "sigma_vz_m_per_s": sig_v[k], "altitude_m": alt[k], "target_x_m": target[k, 0], "target_y_m": target[k, 1],
                 "target_z_m": target[k, 2], "nees": rng.chisquare(9), "landmarks": 20})
    for k in range(1, rows):
        if phase[k] != phase[k - 1]:
            rec.event({"t_s": float(t[k]), "kind": "phase", "phase": str(phase[k])})
    for tp in np.arange(10.0, T * 0.8, 10.0):
        rec.event({"t_s": float(tp), "kind": "plan", "reason": "periodic re-plan", "status": "optimal",
                   "tf_s": float(T - tp), "fuel_kg": 50.0, "target_m": TARGET})
    rec.event({"t_s": 31.0, "kind": "dropout", "sensor": "lidar", "reason": "server error 503: frame timed out"})
    for k in range(cycles):
        tk = float(T * 0.1 + k * T * 0.7 / max(cycles, 1))
        rec.event({"t_s": tk, "kind": "hda", "pre_loop": k == 0, "reason": "current target still safe",
                   "changed": k == 10, "goodness": 2.0})
        if k == retarget_k:
            rec.event({"t_s": tk, "kind": "retarget", "reason": "current target unsafe (rocks); retarget",
                       "old_target_m": TARGET, "new_target_m": TARGET + [6, -4, 0]})
        rec.hazard_maps(_hda_arrays(k, tk, rng))
    tex = _texture(rng)
    for k in range(video_frames):     # the camera closing in on the ground
        f = 0.15 + 0.85 * (1 - k / max(video_frames - 1, 1))
        h = int(512 * f)
        c = (512 - h) // 2
        img = cv2.resize(tex[c:c + h, c:c + h], (256, 256), interpolation=cv2.INTER_AREA)
        rec.video_frame(img)
        if k % max(1, video_frames // 5) == 0 and rec.sample_counts.get("camera", 0) < 5:
            rec.sample_frame("camera", {"data": img})
            rec.sample_frame("thermal", {"data": (60.0 + 40.0 * img / 255.0).astype(np.float32)})
            if lidar:
                rr = np.full((48, 64), np.nan, np.float32)
                rr[4:44, 4:60] = 300.0 * f + 5.0 * rng.normal(size=(40, 56))
                v, u = np.mgrid[0:48, 0:64]
                d = np.stack([(u - 32) / 80.0, (v - 24) / 80.0, np.ones_like(u, float)], axis=-1)
                d /= np.linalg.norm(d, axis=-1, keepdims=True)
                pts = (d * rr[..., None]).reshape(-1, 3)
                rec.sample_frame("lidar", {"points_m": pts[np.isfinite(pts).all(1)].astype(np.float32),
                                           "ranges_m": rr})
    gx, gy = np.meshgrid(np.linspace(-300, 600, 160), np.linspace(-450, 250, 160))
    rec.terrain_context({"x_m": gx, "y_m": gy, "z_m": terrain_z(gx, gy)})
    if summary:
        out = {k: None for k in SUMMARY_KEYS}
        out.update(landed=True, success=False, landing_error_m=1.3, distance_to_nominal_m=7.2,
                   touchdown_position_m=pos[-1], touchdown_velocity_m_per_s=[0.3, 0.4, -1.1],
                   touchdown_vertical_speed_m_per_s=1.1, touchdown_horizontal_speed_m_per_s=0.5000001,
                   touchdown_slope_deg=4.0, touchdown_on_hazard=False, fuel_used_kg=80.0,
                   nav_position_error_at_touchdown_m=0.8, nav_velocity_error_at_touchdown_m_per_s=0.05, retargets=1,
                   sim_time_s=float(T), wall_time_s=300.0, seed=seed, scene=str(Path("scenes/baghdad_sulcus.toml")
                                                                                .resolve()),
                   versions={"python": "3.11", "numpy": np.__version__}, failure_reason="horizontal speed over 0.5",
                   target_m=target[-1], nominal_target_m=TARGET)
        rec.summary(out)
    rec.event({"t_s": float(T), "kind": "phase", "phase": "touchdown"})
    rec.close()
    return run_dir


def n_colours(img: np.ndarray) -> int:
    """Distinct BGR colours (packed into one integer: np.unique over rows is 50x slower)."""
    a = img.reshape(-1, 3).astype(np.uint32)
    return len(np.unique(a[:, 0] << 16 | a[:, 1] << 8 | a[:, 2]))


# ------------------------------------------------------------------------------------------
# headless Chromium

def _chromium() -> Path:
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} not found: the report test needs headless Chromium (Debian package 'chromium'); "
                    "`make test` installs it (make apt)")
    return CHROMIUM


_CHECK = """<script>
window.addEventListener('load', function () {
  const ims = [...document.images];
  const r = ims.length ? ims[0].getBoundingClientRect() : {x: 0, y: 0, width: 0, height: 0};
  document.title = 'CHECK' + JSON.stringify({n: ims.length,
    ok: ims.every(i => i.complete && i.naturalWidth > 0),
    broken: ims.filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.getAttribute('src')),
    first: [r.x, r.y, r.width, r.height]});
});
</script>"""


def _chrome(page: Path, tmp: Path, *extra: str) -> subprocess.CompletedProcess:
    args = [str(_chromium()), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync",
            "--disable-dev-shm-usage", f"--user-data-dir={tmp / 'chrome-profile'}", "--window-size=1280,2400",
            "--hide-scrollbars", "--virtual-time-budget=5000", *extra, page.resolve().as_uri()]
    return subprocess.run(args, capture_output=True, text=True, timeout=90)


def rendered_images(page: Path, tmp: Path) -> dict:
    """Load ``page`` (plus a checker script) in Chromium; what its <img> elements loaded."""
    check = page.with_name("report_check.html")
    check.write_text(page.read_text(encoding="utf-8").replace("</head>", _CHECK + "</head>", 1), encoding="utf-8")
    out = _chrome(check, tmp, "--dump-dom")
    m = re.search(r"<title>CHECK(.*?)</title>", out.stdout, re.S)
    assert m, f"Chromium did not run the check (rc {out.returncode}): {out.stderr[-2000:]}"
    import html

    return json.loads(html.unescape(m.group(1)))


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    run = make_run(tmp_path_factory.mktemp("run") / "run")
    (run / "run.mcap").write_bytes(b"\x89MCAP0\r\n")     # the Foxglove log a land writes beside the report
    t0 = time.perf_counter()
    page = write_report(run, strict=True)
    return run, page, time.perf_counter() - t0


# ------------------------------------------------------------------------------------------

def test_report_files_and_page(report):
    run, page, elapsed = report
    assert page == run / "report.html"
    text = page.read_text(encoding="utf-8")
    for key in EXPECTED_PLOTS:
        img = cv2.imread(str(run / "plots" / f"{key}.png"))
        assert img is not None and img.shape[0] > 200 and img.shape[1] > 400, key
        # a real figure, not a blank canvas
        assert n_colours(img) > 50, key
        assert f'src="plots/{key}.png"' in text, key
    assert 'src="frames/descent.gif"' in text and "<video" in text and 'poster="plots/descent_poster.png"' in text
    assert '<a href="run.mcap">run.mcap</a>' in text
    # summary, criteria with the horizontal speed (0.5000001 > 0.5 m/s) failing and the rest passing
    assert re.search(r'<tr class="fail"><td>touchdown horizontal speed', text)
    assert re.search(r'<tr class="pass"><td>touchdown vertical speed</td><td>1.10 m/s</td><td>≤ 1.5 m/s', text)
    assert re.search(r'<tr class="pass"><td>distance to the nominal target</td><td>7.2 m</td><td>≤ 50 m', text)
    assert re.search(r'<tr class="info"><td>distance to the final target \(precision\)</td><td>1.30 m</td>', text)
    assert "[requirements] of" in text and "baghdad_sulcus.toml" in text
    # event log: the retarget with its reason, the dropout, the plans
    assert "current target unsafe (rocks); retarget" in text
    assert re.search(r'class="ev-dropout"><td>31.00</td><td>dropout</td>', text)
    assert text.count("periodic re-plan") >= 10
    # the detection scores built into the synthetic HDA cycles
    assert f"Detection rate {100 * N_HIT / N_HAZ:.1f} %" in text
    assert f"false-alarm rate {100 * N_FALSE / N_SAFE_SEEN:.1f} %" in text
    assert "Missing or damaged" not in text
    print(f"write_report: {elapsed:.2f} s for 2000 rows, 30 HDA cycles, 300 video frames")
    assert elapsed < 60.0  # ~15 s target on one free core; generous for a shared 2-core machine


def test_report_renders_in_chromium(report, tmp_path):
    run, page, _ = report
    n_img = page.read_text(encoding="utf-8").count("<img ")
    got = rendered_images(page, tmp_path)
    assert got["n"] == n_img >= len(EXPECTED_PLOTS) + 1
    assert got["ok"], f"images that did not render: {got['broken']}"
    # the screenshot of the same page: the first figure's box holds a plot, not white space
    shot = tmp_path / "shot.png"
    out = _chrome(run / "report_check.html", tmp_path, f"--screenshot={shot}")
    assert shot.exists(), f"no screenshot (rc {out.returncode}): {out.stderr[-2000:]}"
    img = cv2.imread(str(shot))
    assert img.shape[:2] == (2400, 1280)
    x, y, w, h = (int(round(v)) for v in got["first"])
    assert w > 300 and h > 200 and y + h // 2 < 2400, got["first"]
    region = img[y:min(y + h, 2400), x:x + w]
    non_white = float(np.mean(region.min(axis=2) < 235))
    colours = n_colours(region)
    assert non_white > 0.1 and colours > 300, (non_white, colours)


def test_chromium_check_sees_broken_images(report, tmp_path):
    """The rendering check can fail: the same page with one figure gone reports exactly that figure."""
    run, page, _ = report
    broken = run / "report_broken.html"
    broken.write_text(page.read_text(encoding="utf-8").replace('src="plots/nav_nees.png"',
                                                               'src="plots/no_such_plot.png"'), encoding="utf-8")
    got = rendered_images(broken, tmp_path)
    assert not got["ok"] and got["broken"] == ["plots/no_such_plot.png"]


def test_descent_gif_follows_the_video(report):
    run, _, _ = report
    from PIL import Image, ImageSequence

    gif = run / "frames" / "descent.gif"
    assert 0 < gif.stat().st_size <= 8 * 1024 * 1024
    with Image.open(gif) as im:
        frames = [np.asarray(f.convert("L"), dtype=float) for f in ImageSequence.Iterator(im)]
        duration_ms = im.info["duration"]
    assert 30 <= len(frames) <= 60
    # plays in real time: GIF frames x frame time = the video's 300 frames at 8 fps (GIF times are in 10 ms)
    assert abs(len(frames) * duration_ms / 1000.0 - 300 / 8.0) < 0.05 * 300 / 8.0
    cap = cv2.VideoCapture(str(run / "frames" / "descent.mp4"))
    ok, first = cap.read()
    last = None
    while True:
        ok2, f = cap.read()
        if not ok2:
            break
        last = f
    cap.release()
    assert ok and last is not None
    for gif_frame, video_frame in ((frames[0], first), (frames[-1], last)):
        v = cv2.cvtColor(video_frame, cv2.COLOR_BGR2GRAY).astype(float)
        v = cv2.resize(v, gif_frame.shape[::-1], interpolation=cv2.INTER_AREA)
        # the last GIF frame is within a thinning step of the video's last frame
        assert np.mean(np.abs(gif_frame - v)) < 12.0
    assert np.mean(np.abs(frames[0] - frames[-1])) > 10.0  # and the descent changes the view


def test_detection_scores_against_counts():
    truth = np.zeros((4, 5), bool)
    truth[0, :4] = True                      # 4 true hazards
    det = np.zeros_like(truth)
    det[0, :3] = True                        # 3 found
    det[3, 0] = True                         # 1 false alarm
    valid = np.ones_like(truth)
    valid[3, 4] = valid[2, 4] = False        # 14 safe cells seen
    sc = detection_scores(det, truth, valid)
    assert sc.detection_rate == pytest.approx(3 / 4)
    assert sc.false_alarm_rate == pytest.approx(1 / 14)
    assert (sc.true_hazards, sc.safe_cells) == (4, 14)
    assert sc.coverage == pytest.approx(18 / 20)
    with pytest.raises(ValueError, match="shapes differ"):
        detection_scores(det, truth[:3], valid)
    # the NEES band is the chi-square 2.5 % / 97.5 % quantiles (9 dof: 2.700, 19.023)
    lo, hi = nees_band(9)
    assert lo == pytest.approx(2.700, abs=1e-3) and hi == pytest.approx(19.023, abs=1e-3)


def test_success_criteria_use_the_scene_requirements():
    req, source = load_requirements({"scene": "scenes/baghdad_sulcus.toml"}, Path("."))
    assert req["landing_radius_m"] == 50.0 and "baghdad_sulcus" in source
    # The requirement is the distance to the nominal target; the final target's is precision only.
    crit = {c.name: c.status for c in success_criteria(
        {"landed": True, "landing_error_m": 0.8, "distance_to_nominal_m": 60.0,
         "touchdown_velocity_m_per_s": [0.1, 0.0, -1.0], "touchdown_on_hazard": None, "success": False}, req)}
    assert crit["distance to the nominal target"] == "fail"
    assert crit["distance to the final target (precision)"] == "info"
    assert crit["touchdown vertical speed"] == "pass" and crit["touchdown horizontal speed"] == "pass"
    assert crit["touchdown site free of hazards"] == "unknown" and crit["overall (loop's verdict)"] == "fail"
    near = {c.name: c.status for c in success_criteria(
        {"landed": True, "landing_error_m": 60.0, "distance_to_nominal_m": 30.0}, req)}
    assert near["distance to the nominal target"] == "pass"
    crashed = {c.name: c.status for c in success_criteria({"landed": False, "success": False}, req)}
    assert {v for k, v in crashed.items() if "precision" not in k} == {"fail"}


def test_crashed_run_without_lidar_hda_or_summary(tmp_path):
    """A run that died after a few ticks: the page says what is missing and shows what there is."""
    run = make_run(tmp_path / "crash", rows=4, cycles=0, video_frames=0, lidar=False, summary=False)
    shutil.rmtree(run / "frames")
    (run / "terrain_context.npz").unlink()
    page = write_report(run, strict=True)
    text = page.read_text(encoding="utf-8")
    for what in ("summary.json: missing", "no HDA cycle was recorded", "no lidar sample frame",
                 "no camera sample frame", "terrain_context.npz: missing", "No descent video", "NO RESULT",
                 "the success criteria cannot be checked"):
        assert what in text, what
    # the few rows still give the time histories, the ground track and the event log
    for key in ("profiles", "nav_error", "trajectory_3d"):
        assert (run / "plots" / f"{key}.png").exists() and f'src="plots/{key}.png"' in text
    assert "frames.png" not in text


def test_damaged_files_and_empty_video(tmp_path):
    run = make_run(tmp_path / "bad", rows=50, cycles=2, video_frames=10)
    (run / "summary.json").write_text("{not json", encoding="utf-8")
    (run / "hazard" / "hda_001.npz").write_bytes(b"PK\x03\x04 truncated")
    (run / "frames" / "descent.mp4").write_bytes(b"")
    with open(run / "trajectory.csv", "a", encoding="utf-8") as f:
        f.write("12.3,approach,1.0\n")            # a row cut short by a crash
    with open(run / "events.jsonl", "a", encoding="utf-8") as f:
        f.write('{"t_s": 1.0, "kind": "pha\n')
    # a scanning Lidar: points only, no range image
    with np.load(run / "frames" / "lidar_000.npz") as z:
        pts = z["points_m"]
    np.savez_compressed(run / "frames" / "lidar_000.npz", points_m=pts)
    page = write_report(run, strict=True)
    text = page.read_text(encoding="utf-8")
    for what in ("summary.json: unreadable", "1 malformed row(s) skipped", "1 malformed line(s) skipped",
                 "hda_001.npz: unreadable", "descent.mp4 is empty"):
        assert what in text, what
    assert 'src="plots/hda_maps_first.png"' in text  # the readable cycle is still drawn
    assert 'src="plots/frames.png"' in text
    from PIL import Image

    with Image.open(run / "frames" / "descent.gif") as im:
        assert im.n_frames == len(list((run / "frames").glob("camera_*.png"))) >= 2


def test_empty_directory(tmp_path):
    page = write_report(tmp_path / "nothing", strict=True)
    text = page.read_text(encoding="utf-8")
    assert "trajectory.csv: missing" in text and "events.jsonl: missing" in text
    assert "<img" not in text


def test_sensor_faults_get_their_own_section(tmp_path):
    """What the plant injected and what the flight software detected stand side by side on the page."""
    import json as _json

    run = make_run(tmp_path / "faults", rows=40, cycles=0, video_frames=0, lidar=False)
    with open(run / "events.jsonl", "a", encoding="utf-8") as f:
        for ev in ({"t_s": 0.0, "kind": "fault", "sensor": "lidar", "mode": "fail", "start_s": 0.0},
                   {"t_s": 3.1, "kind": "sensor_fault", "sensor": "lidar", "mode": "failed",
                    "reason": "no frame for 3.1 s"}):
            f.write(_json.dumps(ev) + "\n")
    text = write_report(run).read_text(encoding="utf-8")
    section = text[text.index("<h2>Sensor faults</h2>"):text.index("<h2>Summary</h2>")]
    assert "injected (truth)" in section and "lidar: fail" in section
    assert "detected by the flight software" in section and "no frame for 3.1 s" in section
    clean = make_run(tmp_path / "clean", rows=40, cycles=0, video_frames=0, lidar=False)
    assert "Sensor faults" not in write_report(clean).read_text(encoding="utf-8")
