"""Star tracker: the attitude from the stars, simulated from the truth attitude like the IMU.

Why the lander needs one
------------------------
Terrain sensors fix the attitude only weakly: a landmark map that turns with the lander fits the
images as well as one that does not, and the orbital DEM constrains a tilt only to tenths of a
degree. The Lidar puts every HDA point into the scene through the estimated attitude, so at a
slant range r an attitude error ``dtheta`` moves the hazard map by ``r * dtheta``: 0.1 deg at
1 km is 1.7 m, more than three 0.5 m map cells, beyond the navigation *position* error. Every
flown lander carries a star tracker
for this (Apollo's AOT, Phoenix, Chang'e, Mars 2020 through cruise hand-over).

What is measured
----------------
The tracker's inertial attitude, turned into the scene frame with the body's rotation (known
exactly from the ephemeris), so the output is ``R_scene_body`` with a small rotation error in the
tracker frame: ``R_meas = Exp(R_scene_tracker n) R_true`` with ``n ~ N(0, diag(sc^2, sc^2, sr^2))``
(``sc`` across the boresight, ``sr`` about it, white from sample to sample).

The boresight is the body +z axis (up in hover) tilted by ``boresight_tilt_deg`` toward body -x,
away from the plume-lit horizon. No solution comes while the sun is within ``sun_exclusion_deg``
of the boresight, with probability ``dropout_probability`` per sample, or after ``fail_after_s``
(fault injection); each is reported with its reason.

Not modelled: low-frequency errors (thermo-elastic misalignment between the tracker and the
Lidar or camera mounts, field-of-view errors), which do not average down; ``sigma_*`` should be
chosen large enough to cover them (the defaults, 10 and 60 arcsec, are several times a modern
tracker's white noise).

All randomness comes from the ``numpy.random.Generator`` passed in.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from scenes.frames import matrix_to_quat, quat_to_matrix

from .flight.navigation.geometry import so3_exp

ARCSEC_RAD = math.pi / (180.0 * 3600.0)


def R_body_tracker(boresight_tilt_deg: float) -> np.ndarray:
    """Columns: the tracker's x, y and boresight z axes in the body frame."""
    t = math.radians(boresight_tilt_deg)
    z = np.array([-math.sin(t), 0.0, math.cos(t)])
    x = np.array([math.cos(t), 0.0, math.sin(t)])
    return np.column_stack([x, np.cross(z, x), z])


@dataclass(frozen=True)
class StarTrackerParams:
    """The tracker's parameters, by the names of ``[sensors.star_tracker]``."""

    rate_hz: float = 2.0
    # white noise (1 sigma) about the two axes across the boresight, and about the boresight
    sigma_cross_boresight_arcsec: float = 10.0
    sigma_roll_arcsec: float = 60.0
    # the boresight: body +z (up in hover) tilted toward body -x, away from the plume-lit horizon
    boresight_tilt_deg: float = 30.0
    sun_exclusion_deg: float = 30.0
    # outages: a random one per sample, and a permanent one from fail_after_s (fault injection)
    dropout_probability: float = 0.0
    fail_after_s: float = 1e9

    def __post_init__(self) -> None:
        o = "StarTrackerParams"
        for f in dataclasses.fields(self):      # every field is a number
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"{o}.{f.name} must be a finite number, got {v!r}")
        if self.rate_hz <= 0:
            raise ValueError(f"{o}.rate_hz must be > 0, got {self.rate_hz!r}")
        for name in ("sigma_cross_boresight_arcsec", "sigma_roll_arcsec", "sun_exclusion_deg", "fail_after_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"{o}.{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.dropout_probability <= 1.0:
            raise ValueError(f"{o}.dropout_probability must be in [0, 1], got {self.dropout_probability!r}")

    @classmethod
    def from_scene(cls, section: Any) -> "StarTrackerParams":
        """From a scene's ``[sensors.star_tracker]`` (:class:`scenes.schema.StarTracker`), by field name."""
        return cls(**{f.name: getattr(section, f.name) for f in dataclasses.fields(cls) if hasattr(section, f.name)})

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def noise_sigma_tracker_rad(self) -> np.ndarray:
        """Per-axis 1-sigma of the rotation error in the tracker frame (x, y across, z about the boresight)."""
        c = self.sigma_cross_boresight_arcsec * ARCSEC_RAD
        return np.array([c, c, self.sigma_roll_arcsec * ARCSEC_RAD])

    def covariance_scene(self, R_scene_body: np.ndarray) -> np.ndarray:
        """3x3 covariance of the rotation error in the scene frame, for a body attitude ``R_scene_body``."""
        R_st = np.asarray(R_scene_body, float) @ R_body_tracker(self.boresight_tilt_deg)
        return R_st @ np.diag(self.noise_sigma_tracker_rad ** 2) @ R_st.T


@dataclass(frozen=True)
class StarTrackerSample:
    """One tracker answer: ``attitude_wxyz`` (scene <- body) or None with ``reason``."""

    t_s: float
    attitude_wxyz: np.ndarray | None
    reason: str = ""


class StarTracker:
    """Samples at ``rate_hz`` on its own time grid (like :class:`gnc_client.imu.Imu`)."""

    def __init__(self, params: StarTrackerParams, rng: np.random.Generator):
        self.params = params
        self._rng = rng
        self._next_t_s: float | None = None

    def due(self, t_s: float) -> bool:
        return self._next_t_s is None or t_s >= self._next_t_s - 1e-9 * self.params.period_s

    def sample(self, t_s: float, attitude_wxyz, sun_direction_scene=None) -> StarTrackerSample:
        """The tracker's answer at ``t_s`` for the true attitude (scene <- body)."""
        p = self.params
        nxt = (t_s if self._next_t_s is None else self._next_t_s) + p.period_s
        self._next_t_s = nxt if nxt > t_s else t_s + p.period_s
        # draw the noise first, so a dropout does not shift every later sample's noise
        n_tracker = self._rng.normal(size=3) * p.noise_sigma_tracker_rad
        dropped = self._rng.random() < p.dropout_probability
        R_true = quat_to_matrix(np.asarray(attitude_wxyz, float))
        R_st = R_true @ R_body_tracker(p.boresight_tilt_deg)
        if t_s >= p.fail_after_s:
            return StarTrackerSample(t_s, None, f"failed (fail_after_s = {p.fail_after_s:g} s)")
        if sun_direction_scene is not None:
            sun = np.asarray(sun_direction_scene, float)
            norm = float(np.linalg.norm(sun))
            if norm > 0:
                angle = math.degrees(math.acos(float(np.clip(R_st[:, 2] @ sun / norm, -1.0, 1.0))))
                if angle < p.sun_exclusion_deg:
                    return StarTrackerSample(t_s, None, f"sun {angle:.1f} deg from the boresight "
                                                        f"(exclusion {p.sun_exclusion_deg:g} deg)")
        if dropped:
            return StarTrackerSample(t_s, None, "no solution (random dropout)")
        R_meas = so3_exp(R_st @ n_tracker) @ R_true
        return StarTrackerSample(t_s, matrix_to_quat(R_meas))
