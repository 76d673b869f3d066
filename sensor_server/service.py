"""What the sensor daemon computes: one request in, one reply message out (no sockets here).

    Service(sensor, backend)      one sensor's backend; reply(msg, noise_key, next_index) -> Message
    noise_key(run_seed, id)       the key the backends seed their noise with (SPEC.md 9)
    lane_of(msg)                  which worker lane runs a request: the sensor's, or "prior_map"
    estimate_reply_bytes(msg, m)  upper estimate of a reply's size before it is computed

A Service is driven by one thread per lane (sensor_server/daemon.py in-process,
sensor_server/pool.py in worker processes); the backend contract is
sensor_server/backends.py.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from protocol import errors as E
from protocol.errors import RequestError
from protocol.framing import U64
from protocol.messages import (
    PROTOCOL_VERSION,
    Capture,
    Frame,
    HazardPatchReply,
    HazardPatchRequest,
    HeightsReply,
    HeightsRequest,
    HelloReply,
    Message,
    PriorMapReply,
    PriorMapRequest,
    SceneReply,
    SceneRequest,
    array_to_bin,
)
from scenes.seeding import seed_sequence

__all__ = ["Service", "BackendOutputError", "noise_key", "set_frame_index", "lane_of", "estimate_reply_bytes", "plain", "SERVER_NAME"]

SERVER_NAME = "tigerstripe-sensor-server/0.1"
_BIN_DTYPES = (np.dtype("float32"), np.dtype("uint8"), np.dtype("uint16"))
_IMAGE_DTYPE_NAMES = {np.dtype("uint8"): "uint8", np.dtype("uint16"): "uint16", np.dtype("float32"): "float32"}
_KEY_MASK = 2**63 - 1


def noise_key(run_seed: int | None, request_id: int) -> int:
    """The id the backends seed a request's noise with.

    Without a run seed it is the request id itself (the noise of protocol 1 before run seeds,
    bit for bit). With one it is 63 bits of SeedSequence([run_seed, crc32("run_seed"), id]),
    so two runs on one daemon draw independent noise, and one (scene seed, run seed, id)
    always the same.
    """
    if run_seed is None:
        return int(request_id)
    words = seed_sequence(int(run_seed), "run_seed", int(request_id)).generate_state(2, dtype=np.uint32)
    return ((int(words[0]) << 32) | int(words[1])) & _KEY_MASK


def set_frame_index(frame: Frame, index: int) -> Frame:
    """frame, numbered index (a frame's number is given when it is done, so that it counts frames made)."""
    object.__setattr__(frame, "frame_index", U64(index))  # the one field a finished frame still takes
    return frame


def lane_of(sensor: str, msg: Message) -> str:
    """The worker lane of a request: prior_map has its own, so that it never queues captures behind it."""
    return "prior_map" if isinstance(msg, PriorMapRequest) else sensor


def estimate_reply_bytes(msg: Message, model: Mapping[str, Any]) -> int:
    """An upper estimate of the encoded reply (for the pending-reply budget), from the request and the model."""
    if isinstance(msg, HeightsRequest):
        # the reply is 4 bytes a point; interpolating takes float64 copies and masks, ~64 bytes a point
        return 8 * len(msg.xy_m) + 256
    if isinstance(msg, PriorMapRequest):
        return 8 * msg.cells**2 + 4096
    if isinstance(msg, HazardPatchRequest):
        # mask (1) + slope (4) + roughness (4) bytes per cell; the native spacing is at least 0.1 m
        n = msg.size_m / (msg.cell_m if msg.cell_m is not None else 0.1)
        n = min(int(n) + 2, 4096)
        return 9 * n * n + 4096
    if isinstance(msg, Capture):
        w, h = int(model.get("width", 1) or 1), int(model.get("height", 1) or 1)
        # image: up to 4 channels of float32; Lidar: points, ranges and time offsets
        return 16 * w * h + 4096
    return 64 * 1024

# ---------------------------------------------------------------- conversions
def plain(value: Any, where: str) -> Any:
    """Backend metadata -> plain msgpack data (arrays become nested lists)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): plain(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    return value


def _wire_fields(fields: Mapping[str, Any], where: str) -> dict[str, Any]:
    """Backend frame fields -> wire values: float32/uint8/uint16 arrays become little-endian bin."""
    out: dict[str, Any] = {}
    for key, value in fields.items():
        if isinstance(value, np.ndarray):
            if value.dtype.newbyteorder("=") not in _BIN_DTYPES:
                raise TypeError(f"{where}[{key!r}] is a {value.dtype} array; only float32, uint8 and uint16 arrays travel as bin")
            out[key] = array_to_bin(value, value.dtype.newbyteorder("<"))
        else:
            out[key] = plain(value, f"{where}[{key!r}]")
    return out


def _frame_fields(sensor: str, raw: Mapping[str, Any]) -> dict[str, Any]:
    """Fill in the shape fields a backend may leave out (width, height, dtype, channels, count)."""
    if not isinstance(raw, Mapping):
        raise TypeError(f"{sensor} backend capture() returned {type(raw).__name__}, expected a dict of frame fields")
    f = dict(raw)
    if sensor in ("camera", "thermal"):
        data = f.get("data")
        if isinstance(data, np.ndarray):
            if data.ndim not in (2, 3):
                raise TypeError(f"{sensor} data must be (H, W) or (H, W, C), got shape {data.shape}")
            f.setdefault("height", int(data.shape[0]))
            f.setdefault("width", int(data.shape[1]))
            if data.ndim == 3 and data.shape[2] != 1:
                f.setdefault("channels", int(data.shape[2]))
            if data.dtype.newbyteorder("=") in _IMAGE_DTYPE_NAMES:
                f.setdefault("dtype", _IMAGE_DTYPE_NAMES[data.dtype.newbyteorder("=")])
    elif sensor == "lidar":
        pts = f.get("points_m")
        if isinstance(pts, np.ndarray):
            if pts.ndim != 2 or pts.shape[1] != 3:
                raise TypeError(f"lidar points_m must be (N, 3), got shape {pts.shape}")
            f.setdefault("count", int(pts.shape[0]))
        ranges = f.get("ranges_m")
        if isinstance(ranges, np.ndarray):
            if ranges.ndim != 2:
                raise TypeError(f"lidar ranges_m must be (H, W), got shape {ranges.shape}")
            f.setdefault("height", int(ranges.shape[0]))
            f.setdefault("width", int(ranges.shape[1]))
    return _wire_fields(f, f"{sensor} frame")


# ---------------------------------------------------------------- per-sensor service
class Service:
    """One sensor's backend and what it answers. Not thread-safe: one thread per lane drives it."""

    def __init__(self, sensor: str, backend: Any):
        self.sensor = sensor
        self.backend = backend

    def build_hello(self) -> HelloReply:
        try:
            model = plain(self.backend.model(), f"{self.sensor}.model")
            return HelloReply(protocol=PROTOCOL_VERSION, sensor=self.sensor, server=SERVER_NAME, model=model)
        except RequestError as exc:
            raise ValueError(f"{self.sensor} backend model() is invalid: {exc.message}") from None

    def reply(self, msg: Any, key: int, next_index: Callable[[], int]) -> Message:
        """The reply message to msg. key: the noise key (noise_key()); next_index() numbers a frame."""
        b = self.backend
        rid = msg.id
        if isinstance(msg, Capture):
            motion = {name: np.array(v, dtype=np.float64) for name in ("velocity_m_per_s", "angular_rate_rad_per_s")
                      if (v := getattr(msg, name)) is not None}
            # Only a backend that models motion over its frame takes the fields (the scanning
            # Lidar); camera frames are instantaneous and ignore them (SPEC 5.3).
            if not getattr(b, "models_motion", False):
                motion = {}
            raw = b.capture(msg.t_s, np.array(msg.position_m, dtype=np.float64),
                            np.array(msg.attitude_wxyz, dtype=np.float64), key, **motion)
            stage = "frame"
            try:
                fields = _frame_fields(self.sensor, raw)
                reply = Frame(id=rid, t_s=msg.t_s, frame_index=0, sensor=self.sensor, fields=fields)
            except (RequestError, TypeError) as exc:
                raise BackendOutputError(f"{self.sensor} backend returned an invalid {stage}: {exc}") from None
            return set_frame_index(reply, next_index())
        if isinstance(msg, HeightsRequest):
            xy = msg.xy_array().astype(np.float64)
            z = np.asarray(b.heights(xy))
            if z.shape != (xy.shape[0],):
                raise BackendOutputError(f"truth backend heights() returned shape {z.shape}, expected ({xy.shape[0]},)")
            return HeightsReply(id=rid, z_m=array_to_bin(z, "<f4"))
        if isinstance(msg, SceneRequest):
            md = plain(b.scene_metadata(), "scene_metadata")
            known = ("target_m", "plume_sources_m", "extent_m", "sun_direction_scene", "levels", "lander_footprint")
            try:
                missing = [k for k in known if k not in md]
                if missing:
                    raise TypeError(f"missing keys {missing}")
                return SceneReply(id=rid, **{k: md[k] for k in known},
                                  extras={k: v for k, v in md.items() if k not in known and k not in ("op", "id")})
            except (RequestError, TypeError) as exc:
                raise BackendOutputError(f"truth backend scene_metadata() is invalid: {exc}") from None
        if isinstance(msg, HazardPatchRequest):
            d = b.hazard_patch(np.array(msg.centre_m, dtype=np.float64), msg.size_m, msg.cell_m)
            try:
                d = dict(d)
                mask = np.asarray(d.pop("mask"))
                slope = np.asarray(d.pop("slope_rad"), dtype=np.float32)
                if mask.ndim != 2 or slope.shape != mask.shape:
                    raise TypeError(f"mask {mask.shape} and slope_rad {slope.shape} must be the same (H, W)")
                origin = d.pop("origin_m")
                cell = d.pop("cell_m")
                d.pop("width", None)
                d.pop("height", None)
                return HazardPatchReply(id=rid, origin_m=plain(origin, "origin_m"), cell_m=plain(cell, "cell_m"),
                                        width=mask.shape[1], height=mask.shape[0],
                                        mask=array_to_bin(mask, "<u1"), slope_rad=array_to_bin(slope, "<f4"),
                                        extras=_wire_fields(d, "hazard_patch"))
            except (RequestError, TypeError, KeyError) as exc:
                raise BackendOutputError(f"truth backend hazard_patch() returned an invalid patch: {exc!r}") from None
        if isinstance(msg, PriorMapRequest):
            return self._prior_map(msg, key)
        raise RequestError(E.UNKNOWN_OP, f"op {msg.op!r} is not served by the {self.sensor} socket", rid)

    def _prior_map(self, msg: PriorMapRequest, key: int) -> PriorMapReply:
        fn = getattr(self.backend, "prior_map", None)
        if not callable(fn):
            raise RequestError(E.UNKNOWN_OP, f"op 'prior_map': this {self.sensor} backend "
                               f"({type(self.backend).__name__}) carries no orbital products", msg.id)
        d = fn(np.array(msg.centre_m, dtype=np.float64), msg.extent_m, msg.spacing_m,
               msg.sun_azimuth_deg, msg.sun_elevation_deg, key)
        try:
            d = dict(d)
            image = np.asarray(d.pop("image"), dtype=np.float32)
            dem = np.asarray(d.pop("dem_m"), dtype=np.float32)
            if image.ndim != 2 or dem.shape != image.shape:
                raise TypeError(f"image {image.shape} and dem_m {dem.shape} must be the same (H, W)")
            origin, spacing = d.pop("origin_m"), d.pop("spacing_m")
            sigma, sun = d.pop("dem_sigma_m"), d.pop("sun_direction_scene")
            d.pop("width", None)
            d.pop("height", None)
            return PriorMapReply(id=msg.id, origin_m=plain(origin, "origin_m"), spacing_m=plain(spacing, "spacing_m"),
                                 width=image.shape[1], height=image.shape[0], image=array_to_bin(image, "<f4"),
                                 dem_m=array_to_bin(dem, "<f4"), dem_sigma_m=plain(sigma, "dem_sigma_m"),
                                 sun_direction_scene=plain(sun, "sun_direction_scene"),
                                 extras=_wire_fields(d, "prior_map"))
        except (RequestError, TypeError, KeyError) as exc:
            raise BackendOutputError(f"{self.sensor} backend prior_map() returned invalid products: {exc!r}") from None

    def close_backend(self) -> None:
        close = getattr(self.backend, "close", None)
        if callable(close):
            close()


class BackendOutputError(Exception):
    """The backend answered, but with something the protocol cannot carry."""

