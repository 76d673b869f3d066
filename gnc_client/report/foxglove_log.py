"""A landing as Foxglove sees it: ``run.mcap`` with Foxglove's well-known schemas, and optionally
the same channels live over Foxglove's WebSocket protocol on loopback.

Written through the Foxglove SDK (``foxglove-sdk``), which encodes the schemas and writes MCAP,
so the file opens in the Foxglove app with no plug-in and plays back in sync. Every message is
stamped with the simulation time (log time and message timestamp alike).

Channels:

==================================  ==========================  ==========================================
topic                               schema                      what
==================================  ==========================  ==========================================
``/camera/image``, ``/thermal/image`` ``foxglove.RawImage``      every navigation frame (mono8 / 32FC1)
``/camera/calibration``, ...        ``foxglove.CameraCalibration`` the pinhole model, with each frame
``/lidar/points``                   ``foxglove.PointCloud``     every Lidar frame, in its sensor frame
``/tf``                             ``foxglove.FrameTransforms`` ``scene`` -> ``body_truth``,
                                                                 ``scene`` -> ``body_estimate``, and
                                                                 ``body_estimate`` -> each sensor, per tick
``/guidance/plan``                  ``foxglove.SceneUpdate``    the G-FOLD trajectory of each plan (a line)
``/trajectory/flown``               ``foxglove.SceneUpdate``    the true path so far, once a simulated second
``/hda/safety``                     ``foxglove.Grid``           each HDA cycle's fused safety map
``/navigation/sigma``               JSON                        1-sigma position, velocity, attitude; NEES
``/events``                         ``foxglove.Log``            every line of ``events.jsonl``
==================================  ==========================  ==========================================
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

SENSOR_FRAMES = ("camera", "thermal", "lidar")
MCAP_NAME = "run.mcap"


def _ns(t_s: float) -> int:
    return int(round(float(t_s) * 1e9))


class FoxgloveLog:
    """The Foxglove channels of one landing; ``path`` an MCAP file, ``live_port`` a WebSocket
    server on 127.0.0.1 (0: a free port, see ``live_port`` after start); either may be None."""

    def __init__(self, path: str | Path | None = None, live_port: int | None = None):
        import foxglove
        from foxglove import channels as C

        if path is None and live_port is None:
            raise ValueError("FoxgloveLog needs an MCAP path, a live port, or both")
        self._fx = foxglove
        self.context = foxglove.Context()
        self.path = Path(path) if path is not None else None
        self._mcap = (foxglove.open_mcap(str(self.path), allow_overwrite=True, context=self.context)
                      if self.path is not None else None)
        self._server = None
        if live_port is not None:
            self._server = foxglove.start_server(name="tigerstripe", host="127.0.0.1", port=int(live_port),
                                                 context=self.context)
        self.live_port = None if self._server is None else self._server.port
        ctx = self.context
        self._image = {n: C.RawImageChannel(f"/{n}/image", context=ctx) for n in ("camera", "thermal")}
        self._calib = {n: C.CameraCalibrationChannel(f"/{n}/calibration", context=ctx) for n in ("camera", "thermal")}
        self._points = C.PointCloudChannel("/lidar/points", context=ctx)
        self._tf = C.FrameTransformsChannel("/tf", context=ctx)
        self._plan = C.SceneUpdateChannel("/guidance/plan", context=ctx)
        self._flown = C.SceneUpdateChannel("/trajectory/flown", context=ctx)
        self._grid = C.GridChannel("/hda/safety", context=ctx)
        self._log = C.LogChannel("/events", context=ctx)
        self._sigma = foxglove.Channel("/navigation/sigma", message_encoding="json", context=ctx)
        self._path_m: list[tuple[float, float, float]] = []
        self._last_path_t_s = -math.inf
        self.counts: dict[str, int] = {}

    def _count(self, topic: str) -> None:
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def _stamp(self, t_s: float):
        ns = _ns(t_s)
        return self._fx.messages.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)

    # ------------------------------------------------------------------ sensors
    def image(self, sensor: str, t_s: float, image: np.ndarray, model: dict) -> None:
        M = self._fx.messages
        img = np.ascontiguousarray(image)
        if img.ndim == 3:
            img = np.ascontiguousarray(img.mean(axis=2).astype(img.dtype))
        encoding = {np.dtype("uint8"): "mono8", np.dtype("uint16"): "mono16"}.get(img.dtype, "32FC1")
        if encoding == "32FC1":
            img = img.astype("<f4")
        h, w = img.shape
        stamp = self._stamp(t_s)
        self._image[sensor].log(M.RawImage(timestamp=stamp, frame_id=sensor, width=w, height=h, encoding=encoding,
                                           step=w * img.itemsize, data=img.tobytes()), log_time=_ns(t_s))
        fx, fy, cx, cy = (float(model[k]) for k in ("fx_px", "fy_px", "cx_px", "cy_px"))
        self._calib[sensor].log(M.CameraCalibration(
            timestamp=stamp, frame_id=sensor, width=w, height=h, distortion_model="plumb_bob", D=[0.0] * 5,
            K=[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0], R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
            P=[fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]), log_time=_ns(t_s))
        self._count(f"/{sensor}/image")

    def points(self, t_s: float, points_sensor_m: np.ndarray) -> None:
        M = self._fx.messages
        pts = np.ascontiguousarray(np.asarray(points_sensor_m, dtype="<f4").reshape(-1, 3))
        f32 = M.PackedElementFieldNumericType.Float32
        fields = [M.PackedElementField(name=n, offset=4 * i, type=f32) for i, n in enumerate("xyz")]
        self._points.log(M.PointCloud(timestamp=self._stamp(t_s), frame_id="lidar", point_stride=12, fields=fields,
                                      data=pts.tobytes()), log_time=_ns(t_s))
        self._count("/lidar/points")

    # ------------------------------------------------------------------ poses and navigation
    def poses(self, t_s: float, truth_position_m, truth_wxyz, estimate_position_m, estimate_wxyz,
              T_body_sensor: dict) -> None:
        M = self._fx.messages
        stamp = self._stamp(t_s)

        def tf(parent, child, p, q):
            return M.FrameTransform(timestamp=stamp, parent_frame_id=parent, child_frame_id=child,
                                    translation=M.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                                    rotation=M.Quaternion(w=float(q[0]), x=float(q[1]), y=float(q[2]), z=float(q[3])))

        from scenes.frames import matrix_to_quat

        out = [tf("scene", "body_truth", truth_position_m, truth_wxyz),
               tf("scene", "body_estimate", estimate_position_m, estimate_wxyz)]
        for name, T in T_body_sensor.items():
            T = np.asarray(T, dtype=float)
            out.append(tf("body_estimate", name, T[:3, 3], matrix_to_quat(T[:3, :3])))
        self._tf.log(M.FrameTransforms(transforms=out), log_time=_ns(t_s))
        self._count("/tf")
        if t_s - self._last_path_t_s >= 1.0:
            self._path_m.append(tuple(float(x) for x in truth_position_m))
            self._last_path_t_s = t_s
            self._flown.log(self._line_update("flown", t_s, self._path_m, (0.2, 0.8, 0.2)), log_time=_ns(t_s))
            self._count("/trajectory/flown")

    def navigation(self, t_s: float, values: dict) -> None:
        keys = ("sigma_x_m", "sigma_y_m", "sigma_z_m", "sigma_vx_m_per_s", "sigma_vy_m_per_s", "sigma_vz_m_per_s",
                "sigma_att_x_rad", "sigma_att_y_rad", "sigma_att_z_rad", "nees")
        msg = {"t_s": float(t_s), **{k: _finite(values.get(k)) for k in keys}}
        self._sigma.log(json.dumps(msg).encode(), log_time=_ns(t_s))
        self._count("/navigation/sigma")

    def plan(self, t_s: float, positions_scene_m) -> None:
        pts = [tuple(float(x) for x in p) for p in np.asarray(positions_scene_m, dtype=float).reshape(-1, 3)]
        self._plan.log(self._line_update("plan", t_s, pts, (0.2, 0.5, 1.0)), log_time=_ns(t_s))
        self._count("/guidance/plan")

    def _line_update(self, entity: str, t_s: float, points, rgb):
        M = self._fx.messages
        line = M.LinePrimitive(type=M.LinePrimitiveLineType.LineStrip, thickness=2.0, scale_invariant=True,
                               points=[M.Point3(x=p[0], y=p[1], z=p[2]) for p in points],
                               color=M.Color(r=rgb[0], g=rgb[1], b=rgb[2], a=1.0))
        return M.SceneUpdate(entities=[M.SceneEntity(timestamp=self._stamp(t_s), frame_id="scene", id=entity,
                                                     lines=[line])])

    # ------------------------------------------------------------------ hazard maps and events
    def hazard(self, t_s: float, safety: np.ndarray, origin_m, cell_m: float) -> None:
        M = self._fx.messages
        s = np.ascontiguousarray(np.nan_to_num(np.asarray(safety, dtype="<f4"), nan=-1.0))
        ny, nx = s.shape
        field = M.PackedElementField(name="safety", offset=0, type=M.PackedElementFieldNumericType.Float32)
        pose = M.Pose(position=M.Vector3(x=float(origin_m[0]), y=float(origin_m[1]), z=0.0),
                      orientation=M.Quaternion(w=1.0))
        self._grid.log(M.Grid(timestamp=self._stamp(t_s), frame_id="scene", pose=pose, column_count=nx,
                              cell_size=M.Vector2(x=float(cell_m), y=float(cell_m)), row_stride=4 * nx, cell_stride=4,
                              fields=[field], data=s.tobytes()), log_time=_ns(t_s))
        self._count("/hda/safety")

    def event(self, record: dict) -> None:
        M = self._fx.messages
        kind = str(record.get("kind", "event"))
        level = M.LogLevel.Error if kind == "failure" else (M.LogLevel.Warning if kind in ("dropout", "warning")
                                                            else M.LogLevel.Info)
        t_s = float(record.get("t_s", 0.0) or 0.0)
        self._log.log(M.Log(timestamp=self._stamp(t_s), level=level, name=kind,
                            message=json.dumps(record, sort_keys=True, default=str)), log_time=_ns(t_s))
        self._count("/events")

    def close(self) -> None:
        if self._mcap is not None:
            self._mcap.close()
            self._mcap = None
        if self._server is not None:
            self._server.stop()
            self._server = None


def _finite(v):
    return float(v) if isinstance(v, (int, float)) and math.isfinite(float(v)) else None
