"""Sensor health, as the flight software can judge it from what arrives.

A sensor fails in flight in a few ways, and each leaves its own trace in the data:

- ``failed``: no frame for ``missed_periods`` expected periods (a rangefinder that never came on,
  a dead camera, a star tracker that no longer answers; dropouts are no frames);
- ``stuck``: the same bytes again and again, where a live sensor's noise makes every frame differ;
- ``blind`` (imagers): a frame that shows nothing: most pixels at full scale (into the sun),
  a near-black mean (a shadow the camera sees nothing in), or no contrast at all;
- ``no_returns`` (Lidar): almost no valid returns where returns are expected;
- ``inconsistent`` (Lidar, star tracker): an output that disagrees with the prediction the
  navigation passes in (a range bias, an attitude bias), beyond a tolerance.

:class:`SensorHealthMonitor` is fed each sensor's arrivals (a frame's image or ranges, an
attitude, or a dropout) with their times and returns the events of that call: ``{"kind": "sensor_fault",
"sensor", "mode", "t_s", "reason"}`` once at each onset and ``{"kind": "sensor_recovered", ...}``
when the condition clears. A condition is declared after ``onset_frames`` bad frames in a row and
cleared after ``recover_frames`` good ones in a row (a failure clears with the first frame), so a
single odd frame raises nothing. The statistics are whole-array numpy operations.

The module is standalone: it knows sensors only by the arrays they deliver.
"""
from __future__ import annotations

import hashlib
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

SENSOR_KINDS = ("imager", "lidar", "attitude")


@dataclass(frozen=True)
class SensorExpectation:
    """What one sensor should deliver.

    ``period_s``: the expected interval between its frames (1 / rate). ``kind``: imager, lidar or
    attitude. ``full_scale``: an integer imager's top value (2^bits - 1); None for a float image
    (thermal radiance), whose black level is judged against its own recent good frames.
    ``range_max_m``: a Lidar's farthest return; no returns are expected beyond it.
    """

    period_s: float
    kind: str
    full_scale: float | None = None
    range_max_m: float | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.period_s, (int, float)) and math.isfinite(self.period_s) and self.period_s > 0):
            raise ValueError(f"SensorExpectation.period_s must be a finite number > 0, got {self.period_s!r}")
        if self.kind not in SENSOR_KINDS:
            raise ValueError(f"SensorExpectation.kind must be one of {list(SENSOR_KINDS)}, got {self.kind!r}")
        for name in ("full_scale", "range_max_m"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"SensorExpectation.{name} must be None or a finite number > 0, got {v!r}")


@dataclass(frozen=True)
class HealthConfig:
    # no frame for this many expected periods: failed
    missed_periods: float = 3.0
    # this many frames identical to the one before, in a row: stuck
    stuck_repeats: int = 2
    # bad frames in a row before a condition is declared, good ones before it clears
    onset_frames: int = 2
    recover_frames: int = 2
    # imagers: share of pixels at full scale that is a saturated frame
    saturated_fraction: float = 0.9
    # imagers: a mean below this share of full scale (float images: of the recent good mean) is black
    black_fraction: float = 0.02
    # imagers: std / |mean| below this is a flat frame
    min_contrast: float = 1e-3
    # Lidar: valid returns below this share of the beams, where returns are expected: no returns
    min_valid_fraction: float = 0.05
    # Lidar: |measured - predicted| range beyond max(range_tolerance_m, range_tolerance_fraction * predicted)
    range_tolerance_m: float = 10.0
    range_tolerance_fraction: float = 0.05
    # star tracker: the angle to the predicted attitude beyond which an answer disagrees
    attitude_tolerance_rad: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("missed_periods", "saturated_fraction", "black_fraction", "min_contrast", "min_valid_fraction",
                     "range_tolerance_m", "range_tolerance_fraction", "attitude_tolerance_rad"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"HealthConfig.{name} must be a finite number >= 0, got {v!r}")
        for name in ("stuck_repeats", "onset_frames", "recover_frames"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"HealthConfig.{name} must be an integer >= 1, got {v!r}")


@dataclass(frozen=True)
class ImageStats:
    mean: float
    std: float
    saturated_fraction: float     # NaN without a full scale
    digest: bytes


def image_stats(image, full_scale: float | None = None) -> ImageStats:
    """Mean, standard deviation, share of pixels at ``full_scale`` and a digest of the bytes."""
    a = np.asarray(image)
    finite = a[np.isfinite(a)] if np.issubdtype(a.dtype, np.floating) else a.reshape(-1)
    if finite.size == 0:
        return ImageStats(math.nan, math.nan, math.nan, _digest(a))
    v = finite.astype(np.float64)
    sat = float(np.mean(v >= float(full_scale))) if full_scale is not None else math.nan
    return ImageStats(float(v.mean()), float(v.std()), sat, _digest(a))


@dataclass(frozen=True)
class LidarStats:
    valid_fraction: float
    median_range_m: float          # NaN without returns
    digest: bytes


def lidar_stats(ranges_m) -> LidarStats:
    r = np.asarray(ranges_m, dtype=np.float64).reshape(-1)
    valid = np.isfinite(r)
    med = float(np.median(r[valid])) if valid.any() else math.nan
    return LidarStats(float(valid.mean()) if r.size else 0.0, med, _digest(np.asarray(ranges_m)))


def _digest(a: np.ndarray) -> bytes:
    return hashlib.blake2b(np.ascontiguousarray(a).tobytes(), digest_size=16).digest()


class _Condition:
    """One fault condition of one sensor: declared after ``onset`` bad frames in a row, cleared
    after ``recover`` good ones."""

    def __init__(self, onset: int, recover: int):
        self.onset, self.recover = onset, recover
        self.active = False
        self.bad = self.good = 0

    def update(self, bad: bool) -> str | None:
        """'onset', 'recovered' or None."""
        if bad:
            self.bad, self.good = self.bad + 1, 0
            if not self.active and self.bad >= self.onset:
                self.active = True
                return "onset"
        else:
            self.good, self.bad = self.good + 1, 0
            if self.active and self.good >= self.recover:
                self.active = False
                return "recovered"
        return None


class _Sensor:
    def __init__(self, name: str, expect: SensorExpectation, cfg: HealthConfig):
        self.name, self.expect = name, expect
        self.conditions = {m: _Condition(cfg.onset_frames, cfg.recover_frames)
                           for m in ("blind", "no_returns", "inconsistent")}
        self.failed = False
        self.last_frame_t_s: float | None = None
        self.last_dropout_reason: str | None = None
        self.last_digest: bytes | None = None
        self.repeats = 0
        self.stuck = False
        self.good_means: deque = deque(maxlen=8)


class SensorHealthMonitor:
    """Per-sensor health from arrivals; see the module docstring.

    ``sensors``: {name: :class:`SensorExpectation`}. ``start_t_s``: the time the sensors should
    deliver from (default: the first time the monitor is fed).
    """

    def __init__(self, sensors: dict, config: HealthConfig | None = None, start_t_s: float | None = None):
        self.config = config or HealthConfig()
        self._sensors = {n: _Sensor(n, e, self.config) for n, e in sensors.items()}
        for n, e in sensors.items():
            if not isinstance(e, SensorExpectation):
                raise ValueError(f"sensors[{n!r}] must be a SensorExpectation, got {e!r}")
        self._start_t_s = start_t_s
        self._pending: list = []       # a recovery from failed, found on arrival, reported with that call's events

    # ------------------------------------------------------------------ queries
    @property
    def sensors(self) -> tuple:
        """The names of the sensors watched."""
        return tuple(self._sensors)

    def modes(self, sensor: str) -> set:
        """The sensor's present fault modes (empty: healthy)."""
        s = self._get(sensor)
        out = {m for m, c in s.conditions.items() if c.active}
        if s.failed:
            out.add("failed")
        if s.stuck:
            out.add("stuck")
        return out

    def usable(self, sensor: str) -> bool:
        return not self.modes(sensor)

    # ------------------------------------------------------------------ arrivals
    def image(self, sensor: str, t_s: float, image) -> list:
        """An imager frame arrived at ``t_s``."""
        s = self._arrival(sensor, t_s, "imager")
        st = image_stats(image, s.expect.full_scale)
        out = []
        why = self._blind_reason(s, st)
        out += self._update(s, "blind", why is not None, t_s, why or "")
        if why is None:
            s.good_means.append(st.mean)
        out += self._stuck(s, st.digest if why is None else None, t_s)
        return self._finish(out, t_s)

    def lidar(self, t_s: float, ranges_m, predicted_range_m=None, sensor: str = "lidar") -> list:
        """A Lidar frame arrived: its ranges (NaN: no return), and optionally the range the
        navigation predicts, one number (compared with the median return) or one per beam."""
        s = self._arrival(sensor, t_s, "lidar")
        cfg = self.config
        st = lidar_stats(ranges_m)
        pred = None if predicted_range_m is None else np.asarray(predicted_range_m, dtype=np.float64)
        expected = True
        if pred is not None and s.expect.range_max_m is not None:
            expected = bool(np.nanmin(pred) <= s.expect.range_max_m) if np.any(np.isfinite(pred)) else False
        out = []
        few = expected and st.valid_fraction < cfg.min_valid_fraction
        if expected or s.conditions["no_returns"].active:
            out += self._update(s, "no_returns", few, t_s,
                                f"{st.valid_fraction:.1%} of the beams returned (at least "
                                f"{cfg.min_valid_fraction:.0%} expected)")
        if pred is not None and not few and np.isfinite(st.median_range_m):
            if pred.ndim == 0:
                off, ref = st.median_range_m - float(pred), float(pred)
            else:
                r = np.asarray(ranges_m, dtype=np.float64).reshape(-1)
                both = np.isfinite(r) & np.isfinite(pred.reshape(-1))
                off = float(np.median(r[both] - pred.reshape(-1)[both])) if both.any() else 0.0
                ref = float(np.median(pred.reshape(-1)[both])) if both.any() else 0.0
            tol = max(cfg.range_tolerance_m, cfg.range_tolerance_fraction * abs(ref))
            out += self._update(s, "inconsistent", abs(off) > tol, t_s,
                                f"ranges {off:+.2f} m off the prediction (tolerance {tol:.2f} m)")
        out += self._stuck(s, st.digest if st.valid_fraction > 0 else None, t_s)
        return self._finish(out, t_s)

    def attitude(self, t_s: float, attitude_wxyz, reason: str = "", predicted_wxyz=None,
                 sensor: str = "star_tracker") -> list:
        """A star-tracker answer (None: no solution, with ``reason``), and optionally the attitude
        the navigation predicts for it."""
        if attitude_wxyz is None:
            return self.dropout(sensor, t_s, reason or "no solution")
        s = self._arrival(sensor, t_s, "attitude")
        q = np.asarray(attitude_wxyz, dtype=np.float64).reshape(4)
        out = []
        if predicted_wxyz is not None:
            p = np.asarray(predicted_wxyz, dtype=np.float64).reshape(4)
            angle = 2.0 * math.acos(min(1.0, abs(float(q @ p)) / max(float(np.linalg.norm(q) * np.linalg.norm(p)),
                                                                     1e-300)))
            tol = self.config.attitude_tolerance_rad
            out += self._update(s, "inconsistent", angle > tol, t_s,
                                f"{math.degrees(angle) * 3600:.0f} arcsec from the predicted attitude "
                                f"(tolerance {math.degrees(tol) * 3600:.0f} arcsec)")
        out += self._stuck(s, _digest(q), t_s)
        return self._finish(out, t_s)

    def dropout(self, sensor: str, t_s: float, reason: str) -> list:
        """The sensor gave no frame at ``t_s`` (``reason`` as reported)."""
        s = self._get(sensor)
        self._begin(t_s)
        s.last_dropout_reason = str(reason)
        return self._finish([], t_s)

    def tick(self, t_s: float) -> list:
        """Time passed with nothing arriving: the silence checks only."""
        self._begin(t_s)
        return self._finish([], t_s)

    # ------------------------------------------------------------------ internals
    def _get(self, sensor: str) -> _Sensor:
        if sensor not in self._sensors:
            raise ValueError(f"sensor must be one of {sorted(self._sensors)}, got {sensor!r}")
        return self._sensors[sensor]

    def _begin(self, t_s: float) -> None:
        if not (isinstance(t_s, (int, float)) and math.isfinite(t_s)):
            raise ValueError(f"t_s must be a finite number, got {t_s!r}")
        if self._start_t_s is None:
            self._start_t_s = float(t_s)

    def _arrival(self, sensor: str, t_s: float, kind: str) -> _Sensor:
        s = self._get(sensor)
        if s.expect.kind != kind:
            raise ValueError(f"{sensor} is a {s.expect.kind} sensor, fed as a {kind}")
        self._begin(t_s)
        s.last_frame_t_s = float(t_s)
        if s.failed:
            s.failed = False
            self._pending = [self._event("sensor_recovered", s, "failed", t_s, "a frame arrived")]
        return s

    def _blind_reason(self, s: _Sensor, st: ImageStats) -> str | None:
        cfg = self.config
        fs = s.expect.full_scale
        if not math.isfinite(st.mean):
            return "no finite pixel"
        if fs is not None and st.saturated_fraction >= cfg.saturated_fraction:
            return f"saturated: {st.saturated_fraction:.0%} of the pixels at full scale"
        ref = fs if fs is not None else (float(np.median(s.good_means)) if s.good_means else None)
        if ref is not None and ref > 0 and st.mean < cfg.black_fraction * ref:
            return f"black: mean {st.mean:.3g}, {st.mean / ref:.1%} of the {'full scale' if fs else 'recent mean'}"
        if st.std <= cfg.min_contrast * abs(st.mean):
            return f"flat: no contrast (std {st.std:.3g} at mean {st.mean:.3g})"
        return None

    def _stuck(self, s: _Sensor, digest: bytes | None, t_s: float) -> list:
        """``digest`` None: a frame that says nothing about being stuck (blind, empty)."""
        if digest is not None and digest == s.last_digest:
            s.repeats += 1
        else:
            s.repeats = 0
        s.last_digest = digest
        if not s.stuck and s.repeats >= self.config.stuck_repeats:
            s.stuck = True
            return [self._event("sensor_fault", s, "stuck", t_s,
                                f"the same output {s.repeats + 1} times in a row")]
        if s.stuck and s.repeats == 0 and digest is not None:
            s.stuck = False
            return [self._event("sensor_recovered", s, "stuck", t_s, "the output changes again")]
        return []

    def _update(self, s: _Sensor, mode: str, bad: bool, t_s: float, reason: str) -> list:
        change = s.conditions[mode].update(bad)
        if change == "onset":
            return [self._event("sensor_fault", s, mode, t_s, reason)]
        if change == "recovered":
            return [self._event("sensor_recovered", s, mode, t_s, "good frames again")]
        return []

    def _silence(self, t_s: float) -> list:
        out = []
        for s in self._sensors.values():
            since = s.last_frame_t_s if s.last_frame_t_s is not None else self._start_t_s
            if s.failed or since is None:
                continue
            gap = t_s - since
            if gap > self.config.missed_periods * s.expect.period_s + 1e-9:
                s.failed = True
                what = f"no frame for {gap:.2f} s ({gap / s.expect.period_s:.1f} expected periods)"
                if s.last_frame_t_s is None:
                    what = f"no frame since the start, {gap:.2f} s ({gap / s.expect.period_s:.1f} expected periods)"
                if s.last_dropout_reason:
                    what += f"; last dropout: {s.last_dropout_reason}"
                out.append(self._event("sensor_fault", s, "failed", t_s, what))
        return out

    def _finish(self, out: list, t_s: float) -> list:
        pending, self._pending = self._pending, []
        return pending + out + self._silence(t_s)

    @staticmethod
    def _event(kind: str, s: _Sensor, mode: str, t_s: float, reason: str) -> dict:
        return {"kind": kind, "sensor": s.name, "mode": mode, "t_s": float(t_s), "reason": reason}
