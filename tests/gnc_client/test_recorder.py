"""RunRecorder writes on a background thread: the same bytes as direct writes, in call order."""
import csv
import io
import json

import numpy as np
import pytest

from gnc_client import recorder as R
from gnc_client.recorder import TRAJECTORY_COLUMNS, RunRecorder, to_jsonable


def rows_and_events(n=300):
    rng = np.random.default_rng(3)
    rows, events = [], []
    for i in range(n):
        rows.append({c: (float(rng.normal()) if c != "phase" else "approach") for c in TRAJECTORY_COLUMNS}
                    | {"t_s": 0.1 * i, "nees": float("nan") if i % 7 == 0 else 1.5, "landmarks": i})
        if i % 10 == 0:
            events.append({"t_s": 0.1 * i, "kind": "plan", "target_m": np.array([1.0, 2.0, i]), "ok": True})
    return rows, events


def direct_bytes(rows, events):
    """The files as a synchronous writer makes them (csv.writer rows, one sorted JSON object a line)."""
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(TRAJECTORY_COLUMNS)
    for r in rows:
        w.writerow([R._fmt(r.get(c)) for c in TRAJECTORY_COLUMNS])
    ev = "".join(json.dumps(to_jsonable(e), sort_keys=True) + "\n" for e in events)
    return buf.getvalue().encode("utf-8"), ev.encode("utf-8")


def test_threaded_writes_are_byte_identical_and_in_order(tmp_path):
    rows, events = rows_and_events()
    rec = RunRecorder(tmp_path / "run", keep_frames=False)
    k = 0
    for i, r in enumerate(rows):
        rec.row(r)
        if i % 10 == 0:
            ev = events[k]
            rec.event(ev)
            ev["target_m"][2] = -1.0          # the caller reuses its buffer: the record keeps its copy
            k += 1
    maps = {"slope_rad": np.arange(12.0).reshape(3, 4)}
    rec.hazard_maps(maps)
    maps["slope_rad"][:] = 0.0
    rec.flush()
    assert (tmp_path / "run" / "trajectory.csv").read_bytes() == direct_bytes(rows, rows_and_events()[1])[0]
    rec.summary({"landed": True, "sim_time_s": 1.0})
    rec.close()
    csv_bytes, ev_bytes = direct_bytes(rows, rows_and_events()[1])
    assert (tmp_path / "run" / "trajectory.csv").read_bytes() == csv_bytes
    assert (tmp_path / "run" / "events.jsonl").read_bytes() == ev_bytes
    with np.load(tmp_path / "run" / "hazard" / "hda_000.npz") as z:
        np.testing.assert_array_equal(z["slope_rad"], np.arange(12.0).reshape(3, 4))
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["landed"] is True
    assert rec.hda_count == 1


def test_a_write_error_is_raised_to_the_caller(tmp_path):
    rec = RunRecorder(tmp_path / "run", keep_frames=False)
    (tmp_path / "run" / "hazard").rmdir()               # the next hazard file cannot be written
    rec.hazard_maps({"a": np.zeros(3)})
    with pytest.raises(RuntimeError, match="writing .* failed"):
        rec.flush()
    rec.close()


def test_a_full_queue_waits_then_fails_by_name(tmp_path, monkeypatch):
    monkeypatch.setattr(R, "PUT_TIMEOUT_S", 0.2)
    monkeypatch.setattr(R, "QUEUE_MAX", 2)
    rec = RunRecorder(tmp_path / "run", keep_frames=False)
    import threading
    gate = threading.Event()
    rec._submit(gate.wait)                              # the writer is stuck on this one
    with pytest.raises(RuntimeError, match="fell 2 calls behind"):
        for _ in range(5):
            rec.row({"t_s": 0.0})
    gate.set()
    rec.close()


def test_nothing_is_written_without_a_directory():
    rec = RunRecorder(None)
    rec.row({"t_s": 0.0})
    rec.event({"t_s": 0.0, "kind": "x"})
    rec.hazard_maps({"a": np.zeros(2)})
    rec.flush()
    rec.close()
