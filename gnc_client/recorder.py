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
"""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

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
    """Writes the run directory incrementally. ``out_dir=None`` records nothing."""

    def __init__(self, out_dir: str | Path | None, keep_frames: bool = True, video_fps: float = 8.0):
        self.out_dir = Path(out_dir) if out_dir else None
        self.keep_frames = keep_frames and self.out_dir is not None
        self.video_fps = video_fps
        self._csv = None
        self._writer = None
        self._events = None
        self._video = None
        self._video_path: Path | None = None
        self.hda_count = 0
        self.sample_counts: dict[str, int] = {}
        if self.out_dir is not None:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            (self.out_dir / "frames").mkdir(exist_ok=True)
            (self.out_dir / "hazard").mkdir(exist_ok=True)
            self._csv = open(self.out_dir / "trajectory.csv", "w", newline="", encoding="utf-8")
            self._writer = csv.writer(self._csv)
            self._writer.writerow(TRAJECTORY_COLUMNS)
            self._events = open(self.out_dir / "events.jsonl", "w", encoding="utf-8")

    # -- streams ---------------------------------------------------------------------
    def row(self, values: dict) -> None:
        if self._writer is None:
            return
        self._writer.writerow([_fmt(values.get(c)) for c in TRAJECTORY_COLUMNS])

    def event(self, record: dict) -> None:
        if self._events is None:
            return
        self._events.write(json.dumps(to_jsonable(record), sort_keys=True) + "\n")
        self._events.flush()

    # -- artefacts -------------------------------------------------------------------
    def hazard_maps(self, arrays: dict) -> None:
        if self.out_dir is None:
            return
        path = self.out_dir / "hazard" / f"hda_{self.hda_count:03d}.npz"
        np.savez_compressed(path, **{k: np.asarray(v) for k, v in arrays.items() if v is not None})
        self.hda_count += 1

    def sample_frame(self, sensor: str, frame_fields: dict) -> None:
        """Keep a few frames per sensor (the caller decides when)."""
        if not self.keep_frames:
            return
        import cv2

        k = self.sample_counts.get(sensor, 0)
        self.sample_counts[sensor] = k + 1
        base = self.out_dir / "frames" / f"{sensor}_{k:03d}"
        if sensor == "lidar":
            np.savez_compressed(str(base) + ".npz", **{key: np.asarray(v) for key, v in frame_fields.items()
                                                       if isinstance(v, np.ndarray)})
            return
        img = np.asarray(frame_fields["data"])
        if sensor == "thermal":
            np.save(str(base) + ".npy", img)
        cv2.imwrite(str(base) + ".png", to_uint8(img))

    def video_frame(self, image: np.ndarray) -> None:
        if not self.keep_frames:
            return
        import cv2

        img = to_uint8(np.asarray(image))
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        if self._video is None:
            h, w = img.shape[:2]
            self._video_path = self.out_dir / "frames" / "descent.mp4"
            self._video = cv2.VideoWriter(str(self._video_path), cv2.VideoWriter_fourcc(*"mp4v"), self.video_fps, (w, h))
            if not self._video.isOpened():  # no MP4 encoder in this OpenCV build
                self._video = None
                self._video_path = None
                self.keep_frames = False
                return
        self._video.write(img)

    def terrain_context(self, arrays: dict) -> None:
        if self.out_dir is not None:
            np.savez_compressed(self.out_dir / "terrain_context.npz", **arrays)

    def summary(self, summary: dict) -> None:
        if self.out_dir is not None:
            (self.out_dir / "summary.json").write_text(json.dumps(to_jsonable(summary), indent=2, sort_keys=True))

    def close(self) -> None:
        for f in (self._csv, self._events):
            if f is not None:
                f.close()
        self._csv = self._events = self._writer = None
        if self._video is not None:
            self._video.release()
            self._video = None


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
