"""Self-validating messages: every rule names the op, the field and the value; round trips are exact."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import (
    BAD_FIELD,
    Capture,
    ErrorReply,
    Frame,
    HazardPatchReply,
    HazardPatchRequest,
    HeightsRequest,
    Hello,
    HelloReply,
    RequestError,
    SceneReply,
    decode_payload,
    encode_frame,
)
from protocol.messages import REPLIES, REQUESTS

POSE = dict(id=1, t_s=0.0, position_m=(0, 0, 1), attitude_wxyz=(1, 0, 0, 0))
MODEL = {"width": 4, "height": 3, "fx_px": 3.0, "fy_px": 3.0, "cx_px": 1.5, "cy_px": 1.0}


def bad(fn, *words):
    with pytest.raises(RequestError) as e:
        fn()
    assert e.value.code == BAD_FIELD
    for w in words:
        assert w in e.value.message, e.value.message
    assert isinstance(e.value, ValueError)


def test_capture_normalises_ints_and_arrays():
    c = Capture(id=np.int64(3), t_s=2, position_m=np.array([1, 2, 3]), attitude_wxyz=[0, 0, 0, 1])
    assert c.t_s == 2.0 and isinstance(c.t_s, float) and c.position_m == (1.0, 2.0, 3.0) and type(c.id) is int


@pytest.mark.parametrize("field, value, words", [
    ("id", -1, ["capture.id", "[0, 9223372036854775807]"]),
    ("id", 2**63, ["capture.id"]),
    ("id", 1.0, ["capture.id", "integer"]),
    ("id", True, ["capture.id", "integer"]),
    ("t_s", math.nan, ["capture.t_s", "finite", "nan"]),
    ("t_s", -math.inf, ["capture.t_s", "finite"]),
    ("t_s", 10**400, ["capture.t_s", "finite"]),
    ("t_s", "1", ["capture.t_s", "number"]),
    ("t_s", False, ["capture.t_s", "number"]),
    ("position_m", (0, 0), ["capture.position_m", "3 numbers"]),
    ("position_m", "abc", ["capture.position_m", "3 numbers"]),
    ("position_m", (0, 0, math.inf), ["capture.position_m[2]", "finite"]),
    ("attitude_wxyz", (1, 0, 0), ["capture.attitude_wxyz", "4 numbers"]),
    ("attitude_wxyz", (0.5, 0.5, 0.5, 0.6), ["unit quaternion", "1e-06"]),
    ("attitude_wxyz", (0, 0, 0, 0), ["unit quaternion"]),
])
def test_capture_rules(field, value, words):
    bad(lambda: Capture(**{**POSE, field: value}), *words)


def test_quaternion_tolerance_edges():
    for eps, ok in ((0.99e-6, True), (-0.99e-6, True), (1.01e-6, False), (-1.01e-6, False)):
        q = (1.0 + eps, 0.0, 0.0, 0.0)
        if ok:
            Capture(**{**POSE, "attitude_wxyz": q})
        else:
            bad(lambda: Capture(**{**POSE, "attitude_wxyz": q}), "unit quaternion")


def test_hello_rules():
    bad(lambda: Hello(protocol="1", client="x"), "hello.protocol")
    bad(lambda: Hello(protocol=1, client=""), "hello.client", "empty")
    bad(lambda: Hello(protocol=1, client="x" * 5000), "hello.client", "4096")
    bad(lambda: Hello(protocol=1, client="x", token=5), "hello.token")
    bad(lambda: HelloReply(protocol=1, sensor="sonar", server="s", model={}), "hello.sensor")
    bad(lambda: HelloReply(protocol=1, sensor="camera", server="s", model={**MODEL, "fx_px": 0.0}), "model.fx_px", "> 0")
    m = dict(MODEL)
    del m["cy_px"]
    bad(lambda: HelloReply(protocol=1, sensor="thermal", server="s", model=m), "model.cy_px", "required")
    bad(lambda: HelloReply(protocol=1, sensor="lidar", server="s", model={"x": object()}), "model.x", "plain msgpack")
    HelloReply(protocol=1, sensor="lidar", server="s", model={"mode": "flash"})  # no pinhole keys needed


def frame(**fields):
    return Frame(id=1, t_s=0.0, frame_index=0, sensor=fields.pop("sensor", "camera"), fields=fields)


def test_frame_rules():
    img = np.zeros((3, 4), np.uint8)
    frame(width=4, height=3, dtype="uint8", data=img)
    bad(lambda: frame(width=4, height=3, dtype="uint8", data=img[:2]), "frame.data", "12 bytes")
    bad(lambda: frame(width=4, height=3, dtype="int8", data=img), "frame.dtype")
    bad(lambda: frame(width=4, height=3, data=img), "frame.dtype", "required")
    bad(lambda: frame(sensor="thermal", width=4, height=3, dtype="float32", data=img.astype(np.float32)), "frame.unit")
    frame(sensor="thermal", width=4, height=3, dtype="float32", data=img.astype(np.float32), unit="K", scale=1)
    frame(width=4, height=3, channels=3, dtype="uint16", data=np.zeros((3, 4, 3), np.uint16))
    bad(lambda: frame(width=4, height=3, dtype="uint8", data=img, id=2), "common field")
    pts = np.zeros((5, 3), np.float32)
    frame(sensor="lidar", count=5, points_m=pts)
    bad(lambda: frame(sensor="lidar", count=4, points_m=pts), "frame.points_m", "4 x 3")
    bad(lambda: frame(sensor="lidar", count=5, points_m=pts, ranges_m=np.zeros((2, 2), np.float32)), "frame.width")
    bad(lambda: frame(sensor="lidar", count=5, points_m=pts, width=3, height=2,
                      ranges_m=np.zeros((2, 2), np.float32)), "frame.ranges_m")
    bad(lambda: frame(sensor="truth"), "frame.sensor")


def test_truth_message_rules():
    bad(lambda: HeightsRequest(id=1, xy_m=b"\0" * 4), "heights.xy_m", "multiple of 8")
    bad(lambda: HeightsRequest(id=1, xy_m=np.array([[0.0, np.inf]])), "heights.xy_m", "finite")
    bad(lambda: HazardPatchRequest(id=1, centre_m=(0, 0), size_m=-1), "hazard_patch.size_m", "> 0")
    bad(lambda: HazardPatchRequest(id=1, centre_m=(0, 0), size_m=1, cell_m=0), "hazard_patch.cell_m")
    kw = dict(id=1, target_m=(0, 0, 0), plume_sources_m=[], extent_m=(0, 0, 1, 1), sun_direction_scene=(0, 0, 1),
              levels=[], lander_footprint={})
    SceneReply(**kw)
    bad(lambda: SceneReply(**{**kw, "sun_direction_scene": (0, 0, 2)}), "scene.sun_direction_scene", "unit")
    bad(lambda: SceneReply(**{**kw, "extent_m": (1, 0, 0, 1)}), "scene.extent_m", "min < max")
    bad(lambda: SceneReply(**{**kw, "plume_sources_m": [(0, 0)]}), "scene.plume_sources_m[0]")
    bad(lambda: SceneReply(**{**kw, "levels": [1]}), "scene.levels")
    bad(lambda: HazardPatchReply(id=1, origin_m=(0, 0), cell_m=1, width=2, height=2, mask=b"\0" * 3,
                                 slope_rad=b"\0" * 16), "hazard_patch.mask")


def test_error_reply_never_fails_for_a_long_message():
    e = ErrorReply(id=None, code="internal", message="x" * 10000)
    assert len(e.message) == 4096 and e.message.endswith("...")


def test_from_wire_reports_missing_fields_with_the_request_id():
    with pytest.raises(RequestError) as e:
        Capture.from_wire({"op": "capture", "id": 5, "t_s": 0.0, "position_m": [0, 0, 0]})
    assert e.value.request_id == 5 and "capture.attitude_wxyz: is required" in e.value.message


def test_unknown_keys_are_ignored_in_requests_and_kept_in_frames():
    d = {"op": "capture", **{k: list(v) if isinstance(v, tuple) else v for k, v in POSE.items()}, "future": 1}
    assert Capture.from_wire(d) == Capture(**POSE)
    f = Frame.from_wire({"op": "frame", "id": 1, "t_s": 0.0, "frame_index": 3, "sensor": "lidar", "count": 0,
                         "points_m": b"", "exposure_s": 0.01})
    assert f.fields["exposure_s"] == 0.01


finite = st.floats(-1e9, 1e9, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(id=st.integers(0, 2**63 - 1), t_s=finite, pos=st.tuples(finite, finite, finite),
       q=st.tuples(finite, finite, finite, finite).filter(lambda q: 1e-3 < math.sqrt(sum(x * x for x in q)) < 1e9))
def test_capture_round_trip_is_exact(id, t_s, pos, q):
    n = math.sqrt(sum(x * x for x in q))
    q = tuple(x / n for x in q)
    try:
        msg = Capture(id=id, t_s=t_s, position_m=pos, attitude_wxyz=q)
    except RequestError:
        return  # normalisation can land a hair outside 1e-6 for extreme inputs; refusing is right then
    data = encode_frame(msg.to_pairs())
    back = REQUESTS["capture"].from_wire(decode_payload(data[4:]))
    assert back == msg and encode_frame(back.to_pairs()) == data


@settings(max_examples=100, deadline=None)
@given(h=st.integers(1, 16), w=st.integers(1, 16), dtype=st.sampled_from(["uint8", "uint16", "float32"]),
       index=st.integers(0, 2**64 - 1), seed=st.integers(0, 2**32 - 1))
def test_frame_round_trip_is_exact(h, w, dtype, index, seed):
    rng = np.random.default_rng(seed)
    data = (rng.random((h, w)) * 200).astype(dtype)
    msg = Frame(id=9, t_s=1.5, frame_index=index, sensor="camera",
                fields={"width": w, "height": h, "dtype": dtype, "data": data})
    enc = encode_frame(msg.to_pairs())
    back = REPLIES["frame"].from_wire(decode_payload(enc[4:]))
    assert back == msg and back.frame_index == index
    np.testing.assert_array_equal(np.frombuffer(back.fields["data"], dtype=np.dtype(dtype).newbyteorder("<")).reshape(h, w), data)


@pytest.mark.parametrize("size_m, cell_m", [(10.0, 5e-324), (1e300, 1e-300), (1e6, 1e-3)])
def test_hazard_patch_cell_counts_that_overflow_are_bad_fields(size_m, cell_m):
    from protocol.messages import HazardPatchRequest

    with pytest.raises(RequestError) as e:
        HazardPatchRequest(id=1, centre_m=(0.0, 0.0), size_m=size_m, cell_m=cell_m)
    assert e.value.code == "bad_field"
    assert ("hazard_patch.cell_m" if size_m < 1e6 + 1 else "hazard_patch.size_m") in e.value.message


def test_hazard_patch_size_is_bounded():
    from protocol.messages import HazardPatchRequest

    with pytest.raises(RequestError) as e:
        HazardPatchRequest(id=1, centre_m=(0.0, 0.0), size_m=1e300)
    assert e.value.code == "bad_field" and "hazard_patch.size_m" in e.value.message
    assert HazardPatchRequest(id=1, centre_m=(0.0, 0.0), size_m=100.0, cell_m=0.5).cell_m == 0.5


def test_heights_point_count_is_bounded():
    from protocol.messages import HEIGHTS_MAX_POINTS, HeightsRequest

    HeightsRequest(id=1, xy_m=bytes(8 * HEIGHTS_MAX_POINTS))
    with pytest.raises(RequestError) as e:
        HeightsRequest(id=1, xy_m=bytes(8 * HEIGHTS_MAX_POINTS + 8))
    assert "at most" in e.value.message and "heights.xy_m" in e.value.message


@pytest.mark.parametrize("seed", [-1, 2**63, 1.5, True, "3"])
def test_hello_run_seed_must_be_a_non_negative_int63(seed):
    from protocol.messages import Hello

    with pytest.raises(RequestError) as e:
        Hello(protocol=1, client="c", run_seed=seed)
    assert "hello.run_seed" in e.value.message
