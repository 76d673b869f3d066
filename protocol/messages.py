"""The messages of the tigerstripe wire protocol as frozen, self-validating dataclasses.

Each class mirrors one row of SPEC.md section 5. Constructing a message checks
every field (types, finiteness, lengths, the unit quaternion) and normalises it
(ints where floats are expected become floats, vectors become tuples, arrays
become little-endian bytes), so an invalid message cannot exist on either side.

Validation failures raise RequestError(code="bad_field") naming the op, the
field, the rule and the value. On the server that error goes back to the
client and the connection stays usable; on a client it means the server would
have refused the request.

to_pairs() gives the (key, value) pairs in the canonical order that
framing.encode_frame writes; from_wire(d) builds the message from a decoded map
(keys it does not know are ignored, except where a message carries extras).
"""
from __future__ import annotations

import math
import numbers
from dataclasses import MISSING, dataclass, field, fields
from typing import Any, ClassVar

import numpy as np

from .errors import BAD_FIELD, RequestError
from .framing import U64

PROTOCOL_VERSION = 1
SENSORS = ("camera", "thermal", "lidar", "truth")
#: What a hello reply may say the socket is: a sensor, or the plant's vehicle socket (SPEC.md 10).
SOCKET_KINDS = SENSORS + ("vehicle",)
IMAGE_SENSORS = ("camera", "thermal")
#: Wire dtype name -> numpy little-endian dtype of image data.
FRAME_DTYPES = {"uint8": np.dtype("<u1"), "uint16": np.dtype("<u2"), "float32": np.dtype("<f4")}
#: Tolerance on | |q| - 1 | for attitude quaternions.
QUATERNION_NORM_TOL = 1e-6
#: Tolerance on | |d| - 1 | for unit direction vectors the server sends.
DIRECTION_NORM_TOL = 1e-6
ID_MAX = 2**63 - 1
MAX_STR_LEN = 4096
MAX_NESTING = 32
#: Largest prior_map grid side, cells (SPEC.md 5.13).
PRIOR_MAP_MAX_CELLS = 4096
#: Largest hazard_patch grid side the protocol lets through to a server, cells (the server MAY refuse less).
HAZARD_PATCH_MAX_CELLS = 2**20
#: Largest hazard_patch side, m: far beyond any map, small enough that no cell count overflows.
HAZARD_PATCH_MAX_SIZE_M = 1.0e6
#: Most points one heights request may carry (2 MiB of xy_m): a larger query is split by the client.
HEIGHTS_MAX_POINTS = 2**18
#: run_seed range in a hello (SPEC.md 5.1, 9).
RUN_SEED_MAX = 2**63 - 1
#: Model keys every camera/thermal hello reply carries (OpenCV pinhole, pixels).
PINHOLE_KEYS = ("width", "height", "fx_px", "fy_px", "cx_px", "cy_px")
_FRAME_COMMON = ("op", "id", "t_s", "frame_index", "sensor")


# ---------------------------------------------------------------- field checks
def _bad(op: str, name: str, rule: str, value: Any) -> RequestError:
    text = repr(value)
    if len(text) > 120:
        text = text[:117] + "..."
    return RequestError(BAD_FIELD, f"{op}.{name}: {rule}, got {text}")


def _is_real(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))


def check_float(op: str, name: str, v: Any, *, positive: bool = False) -> float:
    if not _is_real(v):
        raise _bad(op, name, "must be a number", v)
    try:
        x = float(v)
    except OverflowError:
        raise _bad(op, name, "must be a finite number", v) from None
    if not math.isfinite(x):
        raise _bad(op, name, "must be finite (no NaN or inf)", v)
    if positive and not x > 0.0:
        raise _bad(op, name, "must be > 0", v)
    return x


def check_int(op: str, name: str, v: Any, lo: int = 0, hi: int = ID_MAX) -> int:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise _bad(op, name, "must be an integer", v)
    i = int(v)
    if not lo <= i <= hi:
        raise _bad(op, name, f"must be in [{lo}, {hi}]", v)
    return i


def check_str(op: str, name: str, v: Any, *, allow_empty: bool = False) -> str:
    if not isinstance(v, str):
        raise _bad(op, name, "must be a string", v)
    if not allow_empty and not v:
        raise _bad(op, name, "must not be empty", v)
    if len(v) > MAX_STR_LEN:
        raise _bad(op, name, f"must be at most {MAX_STR_LEN} characters", f"<{len(v)} characters>")
    return v


def check_vec(op: str, name: str, v: Any, n: int) -> tuple[float, ...]:
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise _bad(op, name, f"must be an array of {n} numbers", v)
    return tuple(check_float(op, f"{name}[{i}]", x) for i, x in enumerate(v))


def check_quaternion(op: str, name: str, v: Any) -> tuple[float, float, float, float]:
    q = check_vec(op, name, v, 4)
    norm = math.sqrt(sum(x * x for x in q))
    if abs(norm - 1.0) > QUATERNION_NORM_TOL:
        raise _bad(op, name, f"must be a unit quaternion (| |q| - 1 | <= {QUATERNION_NORM_TOL:g}; |q| = {norm:.9g})", v)
    return q  # type: ignore[return-value]


def check_bin(op: str, name: str, v: Any, dtype: np.dtype | str) -> bytes:
    """bytes-like (taken as is) or an array (cast to the little-endian dtype) -> bytes."""
    dtype = np.dtype(dtype)
    if isinstance(v, np.ndarray):
        return array_to_bin(v, dtype)
    if not isinstance(v, (bytes, bytearray, memoryview)):
        raise _bad(op, name, f"must be msgpack bin ({dtype.name} little-endian)", type(v).__name__)
    n = memoryview(v).nbytes
    if n % dtype.itemsize:
        raise _bad(op, name, f"length must be a multiple of {dtype.itemsize} ({dtype.name})", f"<{n} bytes>")
    return bytes(v)


def check_wire_value(op: str, name: str, v: Any, depth: int = 0) -> Any:
    """Plain msgpack data only (None, bool, int, float, str, bin, array, str-keyed map)."""
    if depth > MAX_NESTING:
        raise _bad(op, name, f"nests deeper than {MAX_NESTING} levels", "...")
    if v is None or isinstance(v, (bool, str, bytes)):
        return v
    if isinstance(v, int):
        if not -(2**63) <= v < 2**64:
            raise _bad(op, name, "integer out of the msgpack range", v)
        return v
    if isinstance(v, float):
        return v
    if isinstance(v, (list, tuple)):
        return [check_wire_value(op, f"{name}[{i}]", x, depth + 1) for i, x in enumerate(v)]
    if isinstance(v, dict):
        out = {}
        for k, x in v.items():
            if not isinstance(k, str):
                raise _bad(op, name, "map keys must be strings", k)
            out[k] = check_wire_value(op, f"{name}.{k}", x, depth + 1)
        return out
    raise _bad(op, name, "must be plain msgpack data (nil, bool, int, float, str, bin, array, map)", type(v).__name__)


def array_to_bin(arr: Any, dtype: np.dtype | str) -> bytes:
    """Array -> little-endian row-major bytes of dtype (what every bin field holds)."""
    return np.ascontiguousarray(arr, dtype=np.dtype(dtype).newbyteorder("<")).tobytes()


def bin_to_array(buf: bytes, dtype: np.dtype | str, shape: tuple[int, ...]) -> np.ndarray:
    """bin bytes -> read-only numpy array of shape (no copy)."""
    return np.frombuffer(buf, dtype=np.dtype(dtype).newbyteorder("<")).reshape(shape)


def _need(op: str, d: dict, name: str) -> Any:
    if name not in d:
        raise _bad(op, name, "is required", "<missing>")
    return d[name]


# ---------------------------------------------------------------- base class
class Message:
    """Base of every message. Subclasses are frozen dataclasses with a class-level op."""

    op: ClassVar[str]
    #: Names of dataclass fields that collect unknown wire keys (None: ignore them).
    _extras_field: ClassVar[str | None] = None

    def to_pairs(self) -> list[tuple[str, Any]]:
        pairs: list[tuple[str, Any]] = [("op", self.op)]
        for f in fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if f.name == self._extras_field:
                continue
            if value is None and f.default is None:
                continue  # optional field left out
            pairs.append((f.name, value))
        if self._extras_field:
            extras = getattr(self, self._extras_field)
            pairs.extend((k, extras[k]) for k in sorted(extras))
        return pairs

    @classmethod
    def from_wire(cls, d: dict[str, Any]):
        rid = peek_id(d)
        names = [f.name for f in fields(cls)]  # type: ignore[arg-type]
        kwargs: dict[str, Any] = {}
        try:
            for f in fields(cls):  # type: ignore[arg-type]
                if f.name == cls._extras_field:
                    continue
                if f.name in d:
                    kwargs[f.name] = d[f.name]
                elif f.default is MISSING and f.default_factory is MISSING:
                    raise _bad(cls.op, f.name, "is required", "<missing>")
            if cls._extras_field:
                kwargs[cls._extras_field] = {k: v for k, v in d.items() if k != "op" and k not in names}
            return cls(**kwargs)
        except RequestError as exc:
            exc.request_id = rid
            raise


def peek_id(d: dict[str, Any]) -> int | None:
    """The request id of a decoded map when it is a valid id, else None (for error replies)."""
    v = d.get("id")
    if isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= ID_MAX:
        return v
    return None


def _set(obj: Any, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


# ---------------------------------------------------------------- requests
@dataclass(frozen=True)
class Hello(Message):
    """Client -> server, first message on every connection."""

    op: ClassVar[str] = "hello"
    protocol: int
    client: str
    token: str | None = None
    # Optional: keys the sensor and orbital-product noise of this connection's requests
    # (SPEC.md 9); absent, the noise is keyed by the request id alone.
    run_seed: int | None = None

    def __post_init__(self):
        _set(self, "protocol", check_int(self.op, "protocol", self.protocol, 0, 2**32 - 1))
        _set(self, "client", check_str(self.op, "client", self.client))
        if self.token is not None:
            _set(self, "token", check_str(self.op, "token", self.token))
        if self.run_seed is not None:
            _set(self, "run_seed", check_int(self.op, "run_seed", self.run_seed, 0, RUN_SEED_MAX))


@dataclass(frozen=True)
class Capture(Message):
    """Client -> camera/thermal/lidar: render the sensor at this pose and time."""

    op: ClassVar[str] = "capture"
    id: int
    t_s: float
    position_m: tuple[float, float, float]
    attitude_wxyz: tuple[float, float, float, float]
    # Optional motion of the sensor over the frame (SPEC 5.3): a scanning Lidar fires each beam
    # from the pose of its own time. Scene-frame velocity; angular rate in the sensor frame.
    velocity_m_per_s: tuple[float, float, float] | None = None
    angular_rate_rad_per_s: tuple[float, float, float] | None = None

    def __post_init__(self):
        _set(self, "id", check_int(self.op, "id", self.id))
        _set(self, "t_s", check_float(self.op, "t_s", self.t_s))
        _set(self, "position_m", check_vec(self.op, "position_m", self.position_m, 3))
        _set(self, "attitude_wxyz", check_quaternion(self.op, "attitude_wxyz", self.attitude_wxyz))
        for name in ("velocity_m_per_s", "angular_rate_rad_per_s"):
            if getattr(self, name) is not None:
                _set(self, name, check_vec(self.op, name, getattr(self, name), 3))


@dataclass(frozen=True)
class HeightsRequest(Message):
    """Client -> truth: terrain heights at scene (x, y) points; xy_m is float32 N x 2."""

    op: ClassVar[str] = "heights"
    id: int
    xy_m: bytes

    def __post_init__(self):
        _set(self, "id", check_int(self.op, "id", self.id))
        if isinstance(self.xy_m, (bytes, bytearray, memoryview)) and memoryview(self.xy_m).nbytes > 8 * HEIGHTS_MAX_POINTS:
            n = memoryview(self.xy_m).nbytes  # refused before it is copied
            raise _bad(self.op, "xy_m", f"must hold at most {HEIGHTS_MAX_POINTS} points (split larger queries)",
                       f"<{n // 8} points>")
        b = check_bin(self.op, "xy_m", self.xy_m, "<f4")
        if len(b) % 8:
            raise _bad(self.op, "xy_m", "must hold float32 N x 2 (length a multiple of 8 bytes)", f"<{len(b)} bytes>")
        if len(b) > 8 * HEIGHTS_MAX_POINTS:
            raise _bad(self.op, "xy_m", f"must hold at most {HEIGHTS_MAX_POINTS} points (split larger queries)",
                       f"<{len(b) // 8} points>")
        if not np.isfinite(np.frombuffer(b, "<f4")).all():
            raise _bad(self.op, "xy_m", "must be finite (no NaN or inf)", "<array with non-finite values>")
        _set(self, "xy_m", b)

    def xy_array(self) -> np.ndarray:
        return bin_to_array(self.xy_m, "<f4", (-1, 2))


@dataclass(frozen=True)
class SceneRequest(Message):
    """Client -> truth: the scene metadata."""

    op: ClassVar[str] = "scene"
    id: int

    def __post_init__(self):
        _set(self, "id", check_int(self.op, "id", self.id))


@dataclass(frozen=True)
class HazardPatchRequest(Message):
    """Client -> truth: ground-truth hazard mask and slope on a square patch.

    centre_m: scene (x, y) of the patch centre; size_m: side of the square;
    cell_m: grid spacing, None for the server's native spacing there.
    """

    op: ClassVar[str] = "hazard_patch"
    id: int
    centre_m: tuple[float, float]
    size_m: float
    cell_m: float | None = None

    def __post_init__(self):
        _set(self, "id", check_int(self.op, "id", self.id))
        _set(self, "centre_m", check_vec(self.op, "centre_m", self.centre_m, 2))
        _set(self, "size_m", check_float(self.op, "size_m", self.size_m, positive=True))
        if self.size_m > HAZARD_PATCH_MAX_SIZE_M:
            raise _bad(self.op, "size_m", f"must be at most {HAZARD_PATCH_MAX_SIZE_M:g} m", self.size_m)
        if self.cell_m is not None:
            cell = check_float(self.op, "cell_m", self.cell_m, positive=True)
            ratio = self.size_m / cell  # inf for a denormal cell_m or a huge size_m
            if not (math.isfinite(ratio) and ratio <= HAZARD_PATCH_MAX_CELLS):
                raise _bad(self.op, "cell_m", f"size_m / cell_m must be at most {HAZARD_PATCH_MAX_CELLS} cells per side "
                           f"(size_m {self.size_m:g} m)", self.cell_m)
            _set(self, "cell_m", cell)


@dataclass(frozen=True)
class PriorMapRequest(Message):
    """Client -> camera: the orbital reconnaissance products (ortho-image and DEM) of a square (SPEC.md 5.13).

    centre_m: scene (x, y) of the square's centre; extent_m: its side; spacing_m:
    the cell size. The grid has N x N cells, N = floor(extent_m / spacing_m + 0.5)
    in 1..PRIOR_MAP_MAX_CELLS (`cells`). sun_azimuth_deg (from north toward east)
    and sun_elevation_deg: the illumination of the orbital image, not the scene's.
    """

    op: ClassVar[str] = "prior_map"
    id: int
    centre_m: tuple[float, float]
    extent_m: float
    spacing_m: float
    sun_azimuth_deg: float
    sun_elevation_deg: float

    def __post_init__(self):
        op = self.op
        _set(self, "id", check_int(op, "id", self.id))
        _set(self, "centre_m", check_vec(op, "centre_m", self.centre_m, 2))
        _set(self, "extent_m", check_float(op, "extent_m", self.extent_m, positive=True))
        _set(self, "spacing_m", check_float(op, "spacing_m", self.spacing_m, positive=True))
        az = check_float(op, "sun_azimuth_deg", self.sun_azimuth_deg)
        if not -360.0 <= az <= 360.0:
            raise _bad(op, "sun_azimuth_deg", "must be in [-360, 360]", self.sun_azimuth_deg)
        _set(self, "sun_azimuth_deg", az)
        el = check_float(op, "sun_elevation_deg", self.sun_elevation_deg)
        if not -90.0 <= el <= 90.0:
            raise _bad(op, "sun_elevation_deg", "must be in [-90, 90]", self.sun_elevation_deg)
        _set(self, "sun_elevation_deg", el)
        n = self.cells
        if not 1 <= n <= PRIOR_MAP_MAX_CELLS:
            raise _bad(op, "extent_m", f"extent_m / spacing_m must round to 1..{PRIOR_MAP_MAX_CELLS} cells per side "
                       f"(spacing_m {self.spacing_m:g} m gives {n})", self.extent_m)

    @property
    def cells(self) -> int:
        """Cells per side, N = floor(extent_m / spacing_m + 0.5)."""
        ratio = self.extent_m / self.spacing_m
        return math.floor(ratio + 0.5) if ratio < 2.0**62 else 2**62  # (a ratio that overflows is just too many)


# ---------------------------------------------------------------- replies
@dataclass(frozen=True)
class HelloReply(Message):
    """Server -> client, answer to a good hello: which sensor this socket is and its model."""

    op: ClassVar[str] = "hello"
    protocol: int
    sensor: str
    server: str
    model: dict[str, Any]

    def __post_init__(self):
        _set(self, "protocol", check_int(self.op, "protocol", self.protocol, 0, 2**32 - 1))
        if self.sensor not in SOCKET_KINDS:
            raise _bad(self.op, "sensor", f"must be one of {', '.join(SOCKET_KINDS)}", self.sensor)
        _set(self, "server", check_str(self.op, "server", self.server))
        if not isinstance(self.model, dict):
            raise _bad(self.op, "model", "must be a map", type(self.model).__name__)
        model = check_wire_value(self.op, "model", self.model)
        if self.sensor in IMAGE_SENSORS:
            for key in PINHOLE_KEYS:
                if key not in model:
                    raise _bad(self.op, f"model.{key}", f"is required for a {self.sensor} model", "<missing>")
            check_int(self.op, "model.width", model["width"], 1, 2**20)
            check_int(self.op, "model.height", model["height"], 1, 2**20)
            for key in ("fx_px", "fy_px"):
                check_float(self.op, f"model.{key}", model[key], positive=True)
            for key in ("cx_px", "cy_px"):
                check_float(self.op, f"model.{key}", model[key])
        _set(self, "model", model)


@dataclass(frozen=True)
class Frame(Message):
    """Sensor -> client, answer to capture. Sensor-specific fields live in `fields`.

    camera/thermal: width, height, dtype, data (+ channels, default 1; thermal
    also unit, optional scale/offset); lidar: count, points_m (+ for flash mode
    width, height, ranges_m). Other keys pass through unchecked.
    """

    op: ClassVar[str] = "frame"
    _extras_field: ClassVar[str | None] = "fields"
    id: int
    t_s: float
    frame_index: int
    sensor: str
    fields: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        op = self.op
        _set(self, "id", check_int(op, "id", self.id))
        _set(self, "t_s", check_float(op, "t_s", self.t_s))
        _set(self, "frame_index", U64(check_int(op, "frame_index", self.frame_index, 0, 2**64 - 1)))
        if self.sensor not in ("camera", "thermal", "lidar"):
            raise _bad(op, "sensor", "must be camera, thermal or lidar", self.sensor)
        if not isinstance(self.fields, dict):
            raise _bad(op, "fields", "must be a map", type(self.fields).__name__)
        f = dict(self.fields)
        for key in _FRAME_COMMON:
            if key in f:
                raise _bad(op, key, "is a common field and cannot appear among the sensor fields", key)
        if self.sensor in IMAGE_SENSORS:
            w = check_int(op, "width", _need(op, f, "width"), 1, 2**20)
            h = check_int(op, "height", _need(op, f, "height"), 1, 2**20)
            c = check_int(op, "channels", f.get("channels", 1), 1, 4)
            dtype_name = _need(op, f, "dtype")
            if dtype_name not in FRAME_DTYPES:
                raise _bad(op, "dtype", f"must be one of {', '.join(FRAME_DTYPES)}", dtype_name)
            dtype = FRAME_DTYPES[dtype_name]
            f["data"] = check_bin(op, "data", _need(op, f, "data"), dtype)
            if len(f["data"]) != w * h * c * dtype.itemsize:
                raise _bad(op, "data", f"must hold height*width*channels = {h}*{w}*{c} {dtype_name} values "
                           f"({w * h * c * dtype.itemsize} bytes)", f"<{len(f['data'])} bytes>")
            if self.sensor == "thermal":
                f["unit"] = check_str(op, "unit", _need(op, f, "unit"))
            for key in ("scale", "offset"):
                if key in f:
                    f[key] = check_float(op, key, f[key])
        else:  # lidar
            n = check_int(op, "count", _need(op, f, "count"), 0, 2**32 - 1)
            f["points_m"] = check_bin(op, "points_m", _need(op, f, "points_m"), "<f4")
            if len(f["points_m"]) != 12 * n:
                raise _bad(op, "points_m", f"must hold count x 3 float32 = {n} x 3 ({12 * n} bytes)",
                           f"<{len(f['points_m'])} bytes>")
            if "ranges_m" in f:
                w = check_int(op, "width", _need(op, f, "width"), 1, 2**20)
                h = check_int(op, "height", _need(op, f, "height"), 1, 2**20)
                f["ranges_m"] = check_bin(op, "ranges_m", f["ranges_m"], "<f4")
                if len(f["ranges_m"]) != 4 * w * h:
                    raise _bad(op, "ranges_m", f"must hold height x width float32 = {h} x {w} ({4 * w * h} bytes)",
                               f"<{len(f['ranges_m'])} bytes>")
        _set(self, "fields", {k: check_wire_value(op, k, v) for k, v in f.items()})


@dataclass(frozen=True)
class HeightsReply(Message):
    """Truth -> client: z_m float32 N, NaN where (x, y) is off the map."""

    op: ClassVar[str] = "heights"
    id: int
    z_m: bytes

    def __post_init__(self):
        _set(self, "id", check_int(self.op, "id", self.id))
        _set(self, "z_m", check_bin(self.op, "z_m", self.z_m, "<f4"))

    def z_array(self) -> np.ndarray:
        return bin_to_array(self.z_m, "<f4", (-1,))


def _check_points(op: str, name: str, v: Any) -> list[tuple[float, float, float]]:
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if not isinstance(v, (list, tuple)):
        raise _bad(op, name, "must be an array of [x, y, z] points", v)
    return [check_vec(op, f"{name}[{i}]", p, 3) for i, p in enumerate(v)]


@dataclass(frozen=True)
class SceneReply(Message):
    """Truth -> client: the scene metadata (SPEC.md 5.8). Extra keys pass through in `extras`."""

    op: ClassVar[str] = "scene"
    _extras_field: ClassVar[str | None] = "extras"
    id: int
    target_m: tuple[float, float, float]
    plume_sources_m: list[tuple[float, float, float]]
    extent_m: tuple[float, float, float, float]
    sun_direction_scene: tuple[float, float, float]
    levels: list[dict[str, Any]]
    lander_footprint: dict[str, Any]
    extras: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        op = self.op
        _set(self, "id", check_int(op, "id", self.id))
        _set(self, "target_m", check_vec(op, "target_m", self.target_m, 3))
        _set(self, "plume_sources_m", _check_points(op, "plume_sources_m", self.plume_sources_m))
        ext = check_vec(op, "extent_m", self.extent_m, 4)
        if not (ext[0] < ext[2] and ext[1] < ext[3]):
            raise _bad(op, "extent_m", "must be [x_min, y_min, x_max, y_max] with min < max", ext)
        _set(self, "extent_m", ext)
        sun = check_vec(op, "sun_direction_scene", self.sun_direction_scene, 3)
        if abs(math.sqrt(sum(x * x for x in sun)) - 1.0) > DIRECTION_NORM_TOL:
            raise _bad(op, "sun_direction_scene", f"must be a unit vector (tolerance {DIRECTION_NORM_TOL:g})", sun)
        _set(self, "sun_direction_scene", sun)
        if not isinstance(self.levels, (list, tuple)) or not all(isinstance(x, dict) for x in self.levels):
            raise _bad(op, "levels", "must be an array of maps", self.levels)
        _set(self, "levels", check_wire_value(op, "levels", list(self.levels)))
        if not isinstance(self.lander_footprint, dict):
            raise _bad(op, "lander_footprint", "must be a map", self.lander_footprint)
        _set(self, "lander_footprint", check_wire_value(op, "lander_footprint", self.lander_footprint))
        if not isinstance(self.extras, dict):
            raise _bad(op, "extras", "must be a map", self.extras)
        _set(self, "extras", check_wire_value(op, "extras", self.extras))


@dataclass(frozen=True)
class HazardPatchReply(Message):
    """Truth -> client: hazard mask (uint8, 1 = hazard) and slope (float32 rad), both height x width.

    Cell (row i, column j) is centred at (origin_m[0] + (j + 0.5) cell_m,
    origin_m[1] + (i + 0.5) cell_m): origin_m is the (x_min, y_min) corner and
    rows run towards +y. Extra keys (e.g. roughness_m) pass through in `extras`.
    """

    op: ClassVar[str] = "hazard_patch"
    _extras_field: ClassVar[str | None] = "extras"
    id: int
    origin_m: tuple[float, float]
    cell_m: float
    width: int
    height: int
    mask: bytes
    slope_rad: bytes
    extras: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        op = self.op
        _set(self, "id", check_int(op, "id", self.id))
        _set(self, "origin_m", check_vec(op, "origin_m", self.origin_m, 2))
        _set(self, "cell_m", check_float(op, "cell_m", self.cell_m, positive=True))
        w = check_int(op, "width", self.width, 1, 2**20)
        h = check_int(op, "height", self.height, 1, 2**20)
        _set(self, "width", w)
        _set(self, "height", h)
        mask = check_bin(op, "mask", self.mask, "<u1")
        if len(mask) != w * h:
            raise _bad(op, "mask", f"must hold height x width uint8 = {h} x {w}", f"<{len(mask)} bytes>")
        slope = check_bin(op, "slope_rad", self.slope_rad, "<f4")
        if len(slope) != 4 * w * h:
            raise _bad(op, "slope_rad", f"must hold height x width float32 = {h} x {w}", f"<{len(slope)} bytes>")
        _set(self, "mask", mask)
        _set(self, "slope_rad", slope)
        if not isinstance(self.extras, dict):
            raise _bad(op, "extras", "must be a map", self.extras)
        _set(self, "extras", check_wire_value(op, "extras", self.extras))


@dataclass(frozen=True)
class PriorMapReply(Message):
    """Camera -> client: ortho-image (radiance, float32) and DEM (float32 m), both height x width (SPEC.md 5.14).

    Cell (row i, column j) is centred at (origin_m[0] + (j + 0.5) spacing_m,
    origin_m[1] + (i + 0.5) spacing_m); rows run north. dem_sigma_m: standard
    deviation of the DEM's height error. sun_direction_scene: unit vector toward
    the sun of the image. Extra keys (e.g. image_unit) pass through in `extras`.
    """

    op: ClassVar[str] = "prior_map"
    _extras_field: ClassVar[str | None] = "extras"
    id: int
    origin_m: tuple[float, float]
    spacing_m: float
    width: int
    height: int
    image: bytes
    dem_m: bytes
    dem_sigma_m: float
    sun_direction_scene: tuple[float, float, float]
    extras: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        op = self.op
        _set(self, "id", check_int(op, "id", self.id))
        _set(self, "origin_m", check_vec(op, "origin_m", self.origin_m, 2))
        _set(self, "spacing_m", check_float(op, "spacing_m", self.spacing_m, positive=True))
        w = check_int(op, "width", self.width, 1, 2**20)
        h = check_int(op, "height", self.height, 1, 2**20)
        _set(self, "width", w)
        _set(self, "height", h)
        for name in ("image", "dem_m"):
            b = check_bin(op, name, getattr(self, name), "<f4")
            if len(b) != 4 * w * h:
                raise _bad(op, name, f"must hold height x width float32 = {h} x {w} ({4 * w * h} bytes)",
                           f"<{len(b)} bytes>")
            _set(self, name, b)
        sigma = check_float(op, "dem_sigma_m", self.dem_sigma_m)
        if sigma < 0:
            raise _bad(op, "dem_sigma_m", "must be >= 0", self.dem_sigma_m)
        _set(self, "dem_sigma_m", sigma)
        sun = check_vec(op, "sun_direction_scene", self.sun_direction_scene, 3)
        if abs(math.sqrt(sum(x * x for x in sun)) - 1.0) > DIRECTION_NORM_TOL:
            raise _bad(op, "sun_direction_scene", f"must be a unit vector (tolerance {DIRECTION_NORM_TOL:g})", sun)
        _set(self, "sun_direction_scene", sun)
        if not isinstance(self.extras, dict):
            raise _bad(op, "extras", "must be a map", self.extras)
        for key in self.extras:
            if key in ("op", "id") or key in {f.name for f in fields(self)}:
                raise _bad(op, key, "is a prior_map field and cannot appear among the extras", key)
        _set(self, "extras", check_wire_value(op, "extras", self.extras))

    def image_array(self) -> np.ndarray:
        return bin_to_array(self.image, "<f4", (self.height, self.width))

    def dem_array(self) -> np.ndarray:
        return bin_to_array(self.dem_m, "<f4", (self.height, self.width))


@dataclass(frozen=True)
class ErrorReply(Message):
    """Server -> client: a request failed. id is nil when the request's id could not be read."""

    op: ClassVar[str] = "error"
    id: int | None
    code: str
    message: str

    def __post_init__(self):
        if self.id is not None:
            _set(self, "id", check_int(self.op, "id", self.id))
        _set(self, "code", check_str(self.op, "code", self.code))
        message = self.message
        if isinstance(message, str) and len(message) > MAX_STR_LEN:
            message = message[: MAX_STR_LEN - 3] + "..."  # never fail to report an error for its length
        _set(self, "message", check_str(self.op, "message", message, allow_empty=True))

    def to_pairs(self) -> list[tuple[str, Any]]:
        # id is always present (nil when unknown), unlike other optional fields.
        return [("op", self.op), ("id", self.id), ("code", self.code), ("message", self.message)]

    @classmethod
    def from_wire(cls, d: dict[str, Any]):
        return cls(id=_need(cls.op, d, "id"), code=_need(cls.op, d, "code"), message=_need(cls.op, d, "message"))


#: op -> class, as the server reads them.
REQUESTS: dict[str, type[Message]] = {
    c.op: c for c in (Hello, Capture, HeightsRequest, SceneRequest, HazardPatchRequest, PriorMapRequest)
}
#: op -> class, as the client reads them.
REPLIES: dict[str, type[Message]] = {
    c.op: c for c in (HelloReply, Frame, HeightsReply, SceneReply, HazardPatchReply, PriorMapReply, ErrorReply)
}
#: Which request ops each socket serves, hello everywhere (SPEC.md 5.12).
SENSOR_OPS: dict[str, frozenset[str]] = {
    "camera": frozenset({"hello", "capture", "prior_map"}),  # prior_map: the orbital products the lander carries
    "thermal": frozenset({"hello", "capture"}),
    "lidar": frozenset({"hello", "capture"}),
    "truth": frozenset({"hello", "heights", "scene", "hazard_patch"}),
}
#: Which reply op answers each request op.
REPLY_TO = {"hello": "hello", "capture": "frame", "heights": "heights", "scene": "scene", "hazard_patch": "hazard_patch",
            "prior_map": "prior_map"}
