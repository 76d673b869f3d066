"""The filter watching its own consistency: a windowed chi-square test per sensor.

A consistent filter's normalised innovation squared (NIS) of an ``m``-dimensional measurement
is chi-square with ``m`` degrees of freedom, and the sum over ``k`` independent measurements is
chi-square with the summed degrees of freedom. :class:`ConsistencyMonitor` keeps, per sensor,
the NIS of its recent measurements (those the gate rejected too: a filter that is confidently
wrong rejects exactly the measurements that would show it) and tests their sum against the
``probability`` quantile. A sum above it means the filter's covariance is too small for what
that sensor sees: the monitor then returns a :class:`Detection` with the covariance to add,
the window's mean excess of the innovations' second moment over their stated covariance
(``mean(nu nu^T - S)``, its positive part) on the state block the sensor observes: the inflation
lies along the offending direction only and is as large as the disagreement beyond what the
filter already allowed. Then the sensor's window starts afresh. The navigator applies it at once, in flight, and logs an event.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2


@dataclass(frozen=True)
class ConsistencyConfig:
    # innovations older than this leave a sensor's window: the test is about the filter now
    window_s: float = 30.0
    # the fewest measurements a test is made on (one outlier alone is the gate's business)
    min_count: int = 4
    # the most a window holds; the oldest leave first
    max_count: int = 12
    # a consistent filter's windowed sum stays under this quantile (false alarms: 1 - this per test)
    probability: float = 0.999

    def __post_init__(self) -> None:
        if not (math.isfinite(self.window_s) and self.window_s > 0):
            raise ValueError(f"ConsistencyConfig.window_s must be finite and > 0, got {self.window_s!r}")
        if not (isinstance(self.min_count, int) and self.min_count >= 1):
            raise ValueError(f"ConsistencyConfig.min_count must be an integer >= 1, got {self.min_count!r}")
        if not (isinstance(self.max_count, int) and self.max_count >= self.min_count):
            raise ValueError(f"ConsistencyConfig.max_count must be an integer >= min_count ({self.min_count}), "
                             f"got {self.max_count!r}")
        if not (0.5 < self.probability < 1.0):
            raise ValueError(f"ConsistencyConfig.probability must be in (0.5, 1), got {self.probability!r}")


@dataclass(frozen=True)
class Detection:
    sensor: str
    t_s: float
    nis_sum: float
    bound: float              # the chi-square quantile the sum exceeded
    count: int
    dof: int
    block: str                # the state block the inflation is for ("position", "velocity", "attitude")
    inflation: np.ndarray     # 3x3 covariance to add to that block (its frame: the scene's)

    def describe(self) -> str:
        w, V = np.linalg.eigh(self.inflation)
        u = V[:, -1]
        return (f"windowed NIS {self.nis_sum:.1f} over {self.count} measurements ({self.dof} dof) above its "
                f"{self.bound:.1f} bound: {self.block} covariance inflated by {math.sqrt(max(w[-1], 0.0)):.2g} "
                f"along ({u[0]:.2f}, {u[1]:.2f}, {u[2]:.2f})")


class ConsistencyMonitor:
    """Per-sensor windows of NIS and innovations (module docstring)."""

    def __init__(self, config: ConsistencyConfig = ConsistencyConfig()):
        self.config = config
        self._windows: dict[str, deque] = {}
        self.detections: list[Detection] = []

    def reset(self, sensor: str | None = None) -> None:
        """Forget the window of ``sensor`` (all sensors when None)."""
        if sensor is None:
            self._windows.clear()
        else:
            self._windows.pop(sensor, None)

    def add(self, sensor: str, t_s: float, nis: float, dof: int, block: str, offset,
            covariance=None) -> Detection | None:
        """One measurement's NIS (``dof`` dimensions), its innovation as an offset of ``block``
        (3-vector in the scene frame) and that offset's stated covariance (3x3, same frame; None:
        zero). Returns the detection when the window fails its test."""
        nis = float(nis)
        if not (math.isfinite(nis) and nis >= 0.0 and dof >= 1):
            return None
        off = np.asarray(offset, float).reshape(3)
        S = np.zeros((3, 3)) if covariance is None else np.asarray(covariance, float).reshape(3, 3)
        if not (np.all(np.isfinite(off)) and np.all(np.isfinite(S))):
            return None
        cfg = self.config
        win = self._windows.setdefault(sensor, deque(maxlen=cfg.max_count))
        if win and win[0][3] != block:
            win.clear()
        win.append((float(t_s), nis, int(dof), block, off, S))
        while win and win[0][0] < t_s - cfg.window_s:
            win.popleft()
        if len(win) < cfg.min_count:
            return None
        total = sum(e[1] for e in win)
        dof_sum = sum(e[2] for e in win)
        bound = float(chi2.ppf(cfg.probability, dof_sum))
        if total <= bound:
            return None
        det = Detection(sensor, float(t_s), total, bound, len(win), dof_sum, block,
                        _excess([e[4] for e in win], [e[5] for e in win], cfg.probability))
        win.clear()
        self.detections.append(det)
        return det


def _excess(offsets, covariances, probability: float) -> np.ndarray:
    """The excess of the window's mean square innovation over the mean stated covariance ``S``,
    along each principal axis of ``S`` where it is significant: there the mean square over ``S``'s
    variance exceeds the ``probability`` quantile of chi^2_n / n (n measurements). Per axis, so the
    chance scatter of a few samples along an axis the sensor knows poorly (or its chance
    correlation with a real bias on another axis) inflates nothing."""
    nu = np.asarray(offsets, float)
    n = len(nu)
    S = np.mean(np.asarray(covariances, float), axis=0)
    lam, U = np.linalg.eigh(0.5 * (S + S.T))
    proj = nu @ U
    ms = np.mean(proj**2, axis=0)
    threshold = float(chi2.ppf(probability, n)) / n
    lam = np.maximum(lam, 0.0)
    keep = np.where(ms > threshold * np.maximum(lam, 1e-300), ms - lam, 0.0)
    out = (U * keep) @ U.T
    return 0.5 * (out + out.T)
