"""The plant's record of the truth, one row per tick, for the run's records and scoring only.

The flight software never reads it. A plant in another process (``tigerstripe plant
--truth-log FILE``) writes the rows to a file as little-endian float64 records of
``len(TRUTH_COLUMNS)`` values; a plant in this process keeps them in memory. Both hold the same
float64 values, so a run's ``trajectory.csv`` is the same bytes whichever way the plant ran.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

#: One row: the true state at the end of a tick and the true height above the ground.
TRUTH_COLUMNS = ("t_s", "x_m", "y_m", "z_m", "vx_m_per_s", "vy_m_per_s", "vz_m_per_s", "qw", "qx", "qy", "qz",
                 "wx_rad_per_s", "wy_rad_per_s", "wz_rad_per_s", "mass_kg", "thrust_N", "altitude_m")
_WIDTH = len(TRUTH_COLUMNS)


def truth_row(state, altitude_m: float) -> np.ndarray:
    """(len(TRUTH_COLUMNS),) float64 of a :class:`gnc_client.dynamics.TruthState` and its altitude."""
    return np.concatenate([[state.t_s], state.position_m, state.velocity_m_per_s, state.attitude_wxyz,
                           state.angular_velocity_rad_per_s, [state.mass_kg, state.thrust_N, altitude_m]]).astype("<f8")


def events_path(path: str | Path) -> Path:
    """Where a truth log at ``path`` keeps the plant's truth-side events (JSON lines)."""
    p = Path(path)
    return p.with_name(p.stem + "_events.jsonl")


class TruthLog:
    """Rows in memory, and in ``path`` when given (flushed each row, so a reader sees whole rows);
    the plant's truth-side events (injected faults) likewise, in :func:`events_path`."""

    def __init__(self, path: str | Path | None = None):
        self.path = Path(path) if path is not None else None
        self._rows: list[np.ndarray] = []
        self.events: list[dict] = []
        self._file = None
        self._events_file = None

    def start(self) -> None:
        """A new run: forget the rows of the last one (and truncate the file)."""
        self._rows = []
        self.events = []
        if self.path is not None:
            self.close()
            self._file = open(self.path, "wb")
            self._events_file = open(events_path(self.path), "w", encoding="utf-8")

    def event(self, record: dict) -> None:
        import json

        self.events.append(dict(record))
        if self._events_file is not None:
            self._events_file.write(json.dumps(record, default=float) + "\n")
            self._events_file.flush()

    def append(self, row: np.ndarray) -> None:
        row = np.ascontiguousarray(row, "<f8").reshape(_WIDTH)
        self._rows.append(row)
        if self._file is not None:
            self._file.write(row.tobytes())
            self._file.flush()

    def rows_list(self) -> list[np.ndarray]:
        """The rows so far (the log's own list: read it, do not change it)."""
        return self._rows

    def rows(self) -> np.ndarray:
        return np.array(self._rows, dtype="<f8").reshape(-1, _WIDTH)

    def close(self) -> None:
        for name in ("_file", "_events_file"):
            f = getattr(self, name)
            if f is not None:
                f.close()
                setattr(self, name, None)


def read_truth_log(path: str | Path) -> np.ndarray:
    """(N, len(TRUTH_COLUMNS)) rows of a file a plant wrote; a torn last row is dropped."""
    data = np.fromfile(Path(path), dtype="<f8")
    n = data.size // _WIDTH
    return data[: n * _WIDTH].reshape(n, _WIDTH)
