"""The plant's truth rows as the run's records read them, tick by tick.

:class:`MemoryTruthFeed` reads a :class:`gnc_client.truth.truth_log.TruthLog` of a plant in this
process; :class:`FileTruthFeed` the file a plant in another process writes (``--truth-log``),
which holds a tick's row before the plant answers the step. Both give the same float64 rows.
"""
from __future__ import annotations

import abc
from pathlib import Path

import numpy as np

from ..truth.truth_log import TRUTH_COLUMNS, events_path

_WIDTH = len(TRUTH_COLUMNS)
_ROW_BYTES = 8 * _WIDTH


class TruthFeed(abc.ABC):
    """``new_rows()``: the rows logged since the last call; ``all_rows()``: every row of the run.
    A subclass says where the rows come from (``_pull``) and where the events are (``_all_events``)."""

    def __init__(self):
        self._rows: list[np.ndarray] = []
        self._given = 0
        self._events_given = 0

    def reset(self) -> None:
        self._rows = []
        self._given = 0
        self._events_given = 0

    @abc.abstractmethod
    def _all_events(self) -> list:
        """Every truth-side event of the run so far."""

    def new_events(self) -> list:
        """The plant's truth-side events (injected faults) since the last call, for the records."""
        events = self._all_events()
        out = events[self._events_given:]
        self._events_given = len(events)
        return out

    @abc.abstractmethod
    def _pull(self) -> None:
        """Append the rows logged since the last pull to ``self._rows``."""

    def new_rows(self) -> np.ndarray:
        self._pull()
        out = self._rows[self._given:]
        self._given = len(self._rows)
        return np.array(out, dtype="<f8").reshape(-1, _WIDTH)

    def all_rows(self) -> np.ndarray:
        self._pull()
        return np.array(self._rows, dtype="<f8").reshape(-1, _WIDTH)

    def close(self) -> None:
        pass


class MemoryTruthFeed(TruthFeed):
    def __init__(self, log):
        super().__init__()
        self.log = log

    def _pull(self) -> None:
        rows = self.log.rows_list()
        self._rows.extend(rows[len(self._rows):])

    def _all_events(self) -> list:
        return self.log.events


class FileTruthFeed(TruthFeed):
    """Reads whole rows as they are appended (the plant truncates the file at each reset)."""

    def __init__(self, path: str | Path):
        super().__init__()
        self.path = Path(path)
        self._file = None
        self._partial = b""
        self._events: list = []

    def reset(self) -> None:
        super().reset()
        self.close()
        self._file = open(self.path, "rb")
        self._partial = b""
        self._events = []

    def _all_events(self) -> list:
        import json

        p = events_path(self.path)
        if p.exists():
            lines = p.read_text(encoding="utf-8").splitlines()
            self._events = [json.loads(line) for line in lines if line.strip()]
        return self._events

    def _pull(self) -> None:
        if self._file is None:
            return
        data = self._partial + self._file.read()
        n = len(data) // _ROW_BYTES
        if n:
            block = np.frombuffer(data[: n * _ROW_BYTES], dtype="<f8").reshape(n, _WIDTH)
            self._rows.extend(block.copy())
        self._partial = data[n * _ROW_BYTES:]

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
