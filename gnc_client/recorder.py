"""What a landing run leaves on disk: the run directory.

Layout (every file is written by :class:`RunRecorder` as the run goes, so a
crash still leaves what happened up to it):

``summary.json``
    the outcome (see :data:`SUMMARY_KEYS`).
``trajectory.csv``
    one row per loop tick: truth and estimate, 1-sigma bounds, thrust, phase
    (columns in :data:`TRAJECTORY_COLUMNS`).
``events.jsonl``
    one JSON object per line: ``{"t_s", "kind", ...}`` for phases, plans,
    re-plans, retargets (with reasons), site anchors, HDA cycles, sensor
    dropouts, deadline misses, failures.
``hazard/hda_NNN.npz``
    each HDA cycle's maps (``slope_rad``, ``roughness_m``, ``rock_density``,
    ``safety``, ``reachability``, ``science``, ``goodness``, ``elevation_m``)
    with ``origin_m``, ``cell_m``, ``nominal_target_m``, ``current_target_m``,
    ``chosen_target_m``, ``t_s``; plus ``truth_hazard`` (the ground truth of
    the same grid, from the truth socket, for scoring only).
``frames/``
    sample sensor frames: ``camera_NNN.png``, ``thermal_NNN.npy`` and
    ``.png``, ``lidar_NNN.npz`` (``points_m`` in the sensor frame,
    ``ranges_m``), and ``descent.mp4`` (or ``descent.gif``), the camera's view
    as the lander comes down.
``terrain_context.npz``
    truth heights on a grid around the trajectory, for the 3-D plot.

The files are written by one background thread, in the order the calls came, so the loop
does not wait for formatting, compression or video encoding; the bytes are those a direct
write gives. Each call hands the thread its own copies of the arrays (a caller may reuse its
buffers). The queue holds at most :data:`QUEUE_MAX` calls; a full queue makes the caller
wait up to :data:`PUT_TIMEOUT_S`, then fail. A write error is raised on the next call.
:meth:`RunRecorder.flush` waits until everything asked so far is on disk;
:meth:`RunRecorder.close` does too, then closes the files.
"""
from __future__ import annotations

import copy
import csv
import json
import math
import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

QUEUE_MAX = 512          # calls waiting for the writer thread (a few seconds of a landing's records)
PUT_TIMEOUT_S = 60.0     # the longest a caller waits for room in the queue
CLOSE_TIMEOUT_S = 300.0  # the longest close() and flush() wait for the writer to catch up

SUMMARY_KEYS = (
    "landed", "success", "landing_error_m", "distance_to_nominal_m", "touchdown_from_chosen_ground_m",
    "touchdown_position_m",
    "touchdown_velocity_m_per_s", "touchdown_slope_deg", "touchdown_on_hazard", "fuel_used_kg",
    "nav_position_error_at_touchdown_m", "nav_velocity_error_at_touchdown_m_per_s", "retargets",
    "sim_time_s", "wall_time_s", "seed", "scene", "versions", "failure_reason", "target_m",
    "nominal_target_m",
)

TRAJECTORY_COLUMNS = (
    "t_s", "phase",
    "x_m", "y_m", "z_m", "vx_m_per_s", "vy_m_per_s", "vz_m_per_s",
    "qw", "qx", "qy", "qz", "mass_kg", "thrust_N",
    "cmd_thrust_x_N", "cmd_thrust_y_N", "cmd_thrust_z_N",
    "est_x_m", "est_y_m", "est_z_m", "est_vx_m_per_s", "est_vy_m_per_s", "est_vz_m_per_s",
    "sigma_x_m", "sigma_y_m", "sigma_z_m", "sigma_vx_m_per_s", "sigma_vy_m_per_s", "sigma_vz_m_per_s",
    "altitude_m", "target_x_m", "target_y_m", "target_z_m", "nees", "landmarks",
    "att_err_x_rad", "att_err_y_rad", "att_err_z_rad", "sigma_att_x_rad", "sigma_att_y_rad", "sigma_att_z_rad",
    "site_shift_x_m", "site_shift_y_m",
)


def to_jsonable(o: Any):
    if isinstance(o, dict):
        return {str(k): to_jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [to_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return to_jsonable(o.tolist())
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


class RunRecorder:
    """Writes the run directory incrementally, on a writer thread. ``out_dir=None`` records nothing."""

    def __init__(self, out_dir: str | Path | None, keep_frames: bool = True, video_fps: float = 8.0,
                 foxglove=None, T_body_sensor: dict | None = None):
        # foxglove: a gnc_client.report.foxglove_log.FoxgloveLog fed the same records (run.mcap, live)
        self.foxglove = foxglove
        self.T_body_sensor = dict(T_body_sensor or {})
        self.out_dir = Path(out_dir) if out_dir else None
        self.keep_frames = keep_frames and self.out_dir is not None
        self.video_fps = video_fps
        self._csv_file = None
        self._writer = None
        self._events = None
        self._video = None
        self._video_path: Path | None = None
        self.hda_count = 0
        self.sample_counts: dict[str, int] = {}
        self._queue: queue.Queue | None = None
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        if self.out_dir is not None:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            (self.out_dir / "frames").mkdir(exist_ok=True)
            (self.out_dir / "hazard").mkdir(exist_ok=True)
            self._csv_file = open(self.out_dir / "trajectory.csv", "w", newline="", encoding="utf-8")
            self._writer = csv.writer(self._csv_file)
            self._writer.writerow(TRAJECTORY_COLUMNS)
            self._events = open(self.out_dir / "events.jsonl", "w", encoding="utf-8")
        if self.out_dir is not None or self.foxglove is not None:
            self._queue = queue.Queue(maxsize=QUEUE_MAX)
            self._thread = threading.Thread(target=self._run, name="ts-recorder", daemon=True)
            self._thread.start()

    # -- the writer thread -------------------------------------------------------------
    def _run(self) -> None:
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                fn, args = item
                if self._error is None:
                    fn(*args)
            except BaseException as exc:  # kept for the caller: the next call raises it
                self._error = exc
            finally:
                self._queue.task_done()

    def _submit(self, fn, *args) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            raise RuntimeError(f"run recorder: writing {self.out_dir} failed: {err}") from err
        try:
            self._queue.put((fn, args), timeout=PUT_TIMEOUT_S)
        except queue.Full:
            raise RuntimeError(f"run recorder: the writer thread for {self.out_dir} fell {QUEUE_MAX} calls "
                               f"behind for {PUT_TIMEOUT_S:.0f} s") from None

    def flush(self) -> None:
        """Wait until every record asked for so far is written and flushed to the files."""
        if self._queue is None:
            return
        done = threading.Event()

        def mark():
            if self._csv_file is not None:
                self._csv_file.flush()
            done.set()

        self._submit(mark)
        deadline = time.monotonic() + CLOSE_TIMEOUT_S
        while not done.wait(0.05) and self._error is None:   # a failed write skips the mark
            if time.monotonic() > deadline:
                raise RuntimeError(f"run recorder: the writer thread did not catch up within {CLOSE_TIMEOUT_S:.0f} s")
        if self._error is not None:
            err, self._error = self._error, None
            raise RuntimeError(f"run recorder: writing {self.out_dir} failed: {err}") from err

    @property
    def _csv(self):
        """The trajectory file, for callers that flush it before reading it back: flushing it
        waits for the writer thread (see :meth:`flush`)."""
        return _FlushThrough(self) if self._csv_file is not None else None

    # -- streams ---------------------------------------------------------------------
    def row(self, values: dict) -> None:
        """One trajectory row; with a Foxglove log the poses (``est_q*`` keys give the estimated
        attitude) and the navigation's sigmas too."""
        if self.foxglove is not None:
            self._submit(self._foxglove_row, dict(values))
        if self._writer is None:
            return
        self._submit(self._write_row, dict(values))

    def _foxglove_row(self, v: dict) -> None:
        t = v["t_s"]
        truth_p = (v["x_m"], v["y_m"], v["z_m"])
        est_p = (v["est_x_m"], v["est_y_m"], v["est_z_m"])
        est_q = tuple(v.get(k, 0.0) for k in ("est_qw", "est_qx", "est_qy", "est_qz"))
        self.foxglove.poses(t, truth_p, (v["qw"], v["qx"], v["qy"], v["qz"]), est_p, est_q, self.T_body_sensor)
        self.foxglove.navigation(t, v)

    def sensor_frame(self, sensor: str, t_s: float, frame, model: dict | None) -> None:
        """Every navigation frame, for the Foxglove log (the run directory keeps samples only)."""
        if self.foxglove is None:
            return
        if sensor == "lidar":
            if frame.points_m is not None:
                self._submit(self.foxglove.points, t_s, frame.points_m)
        elif frame.image is not None and model is not None:
            self._submit(self.foxglove.image, sensor, t_s, frame.image, dict(model))

    def plan(self, t_s: float, positions_scene_m) -> None:
        """A G-FOLD plan's positions in the scene frame, for the Foxglove log."""
        if self.foxglove is not None:
            self._submit(self.foxglove.plan, t_s, np.array(positions_scene_m, dtype=float, copy=True))

    def _write_row(self, values: dict) -> None:
        self._writer.writerow([_fmt(values.get(c)) for c in TRAJECTORY_COLUMNS])

    def event(self, record: dict) -> None:
        if self.foxglove is not None:
            self._submit(self.foxglove.event, to_jsonable(record))
        if self._events is None:
            return
        self._submit(self._write_event, to_jsonable(record))

    def _write_event(self, record) -> None:
        self._events.write(json.dumps(record, sort_keys=True) + "\n")
        self._events.flush()

    # -- artefacts -------------------------------------------------------------------
    def hazard_maps(self, arrays: dict) -> None:
        if self.foxglove is not None and arrays.get("safety") is not None:
            self._submit(self.foxglove.hazard, float(np.asarray(arrays["t_s"])), np.array(arrays["safety"], copy=True),
                         tuple(np.asarray(arrays["origin_m"], dtype=float)), float(np.asarray(arrays["cell_m"])))
        if self.out_dir is None:
            return
        path = self.out_dir / "hazard" / f"hda_{self.hda_count:03d}.npz"
        own = {k: np.array(v, copy=True) for k, v in arrays.items() if v is not None}
        self.hda_count += 1
        self._submit(lambda: np.savez_compressed(path, **own))

    def sample_frame(self, sensor: str, frame_fields: dict) -> None:
        """Keep a few frames per sensor (the caller decides when)."""
        if not self.keep_frames:
            return
        k = self.sample_counts.get(sensor, 0)
        self.sample_counts[sensor] = k + 1
        base = self.out_dir / "frames" / f"{sensor}_{k:03d}"
        if sensor == "lidar":
            own = {key: np.array(v, copy=True) for key, v in frame_fields.items() if isinstance(v, np.ndarray)}
            self._submit(lambda: np.savez_compressed(str(base) + ".npz", **own))
            return
        img = np.array(frame_fields["data"], copy=True)
        self._submit(self._write_image, sensor, base, img)

    @staticmethod
    def _write_image(sensor: str, base: Path, img: np.ndarray) -> None:
        import cv2

        if sensor == "thermal":
            np.save(str(base) + ".npy", img)
        cv2.imwrite(str(base) + ".png", to_uint8(img))

    def video_frame(self, image: np.ndarray) -> None:
        if not self.keep_frames:
            return
        import cv2

        img = np.array(image, copy=True)
        if self._video is None:
            # Opened here, on the caller's thread, so that keep_frames is known at once.
            h, w = img.shape[:2]
            self._video_path = self.out_dir / "frames" / "descent.mp4"
            self._video = cv2.VideoWriter(str(self._video_path), cv2.VideoWriter_fourcc(*"mp4v"), self.video_fps, (w, h))
            if not self._video.isOpened():  # no MP4 encoder in this OpenCV build
                self._video = None
                self._video_path = None
                self.keep_frames = False
                return
        self._submit(self._write_video, self._video, img)

    @staticmethod
    def _write_video(video, image: np.ndarray) -> None:
        import cv2

        img = to_uint8(image)
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        video.write(img)

    def terrain_context(self, arrays: dict) -> None:
        if self.out_dir is not None:
            own = copy.deepcopy(arrays)
            self._submit(lambda: np.savez_compressed(self.out_dir / "terrain_context.npz", **own))

    def summary(self, summary: dict) -> None:
        if self.out_dir is not None:
            text = json.dumps(to_jsonable(summary), indent=2, sort_keys=True)
            self._submit((self.out_dir / "summary.json").write_text, text)

    def close(self) -> None:
        """Write what is queued, stop the writer thread and close the files (raises a write error)."""
        err = None
        if self._thread is not None:
            self._queue.put(None, timeout=PUT_TIMEOUT_S)
            self._thread.join(CLOSE_TIMEOUT_S)
            if self._thread.is_alive():
                err = RuntimeError(f"run recorder: the writer thread did not finish within {CLOSE_TIMEOUT_S:.0f} s")
            self._thread = None
        for f in (self._csv_file, self._events):
            if f is not None:
                f.close()
        self._csv_file = self._events = self._writer = None
        if self._video is not None:
            self._video.release()
            self._video = None
        if self.foxglove is not None:
            self.foxglove.close()
            self.foxglove = None
        if self._error is not None:
            err, self._error = self._error, None
            raise RuntimeError(f"run recorder: writing {self.out_dir} failed: {err}") from err
        if err is not None:
            raise err


class _FlushThrough:
    """Stand-in for the trajectory file object whose flush() waits for the writer thread."""

    def __init__(self, recorder: RunRecorder):
        self._recorder = recorder

    def flush(self) -> None:
        self._recorder.flush()


def to_uint8(img: np.ndarray) -> np.ndarray:
    """Display scaling: uint8 as is, others stretched between the 1st and 99th percentile."""
    if img.dtype == np.uint8:
        return img
    a = img.astype(np.float64)
    finite = np.isfinite(a)
    if not finite.any():
        return np.zeros(a.shape, np.uint8)
    lo, hi = np.percentile(a[finite], [1, 99])
    if hi <= lo:
        hi = lo + 1.0
    out = np.clip((np.where(finite, a, lo) - lo) / (hi - lo), 0.0, 1.0)
    return (out * 255.0 + 0.5).astype(np.uint8)


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, (float, np.floating)):
        return "" if not math.isfinite(float(v)) else f"{float(v):.6g}"
    return str(v)
