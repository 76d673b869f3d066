"""The absolute navigation updates as pure functions: ``(state, measurement, config) -> (state, report)``.

In the style of filterpy's procedural ``predict`` / ``update`` beside its ``KalmanFilter`` class:
each function reads a frozen :class:`~gnc_client.flight.navigation.ekf_slam.NavState`, a frozen
measurement and a frozen config, and returns a new state and an :class:`UpdateReport`. Nothing
is mutated and nothing is kept between calls; the caller brings the state to the measurement's
time first (``ekf_slam.predict``). :class:`~gnc_client.flight.navigation.fusion.TerrainRelativeNavigator`
is a thin class around them that adds the bookkeeping (dropout events, reject counters, the
consistency monitor, the silent-sensor check).

* :func:`attitude_fix_update`: absolute attitude (star tracker, model
  :func:`~gnc_client.flight.navigation.models.attitude_model`): the residual
  ``Log(R_meas R_est^T)`` with the tracker's covariance in the scene frame. The terrain sensors
  alone leave the attitude at a few tenths of a degree (a landmark map that turns with the lander
  fits the images as well), and that error times the slant range misplaces every Lidar point.
* :func:`altimeter_update`: range along the Lidar boresight to the ground. The local ground
  height is ``terrain_height_fn(x, y)`` when one is given (an orbital DEM), else the mean height
  of the mapped landmarks within ``altimeter_radius_m`` of the boresight footprint; those
  landmarks get their columns in H so the map and the altitude stay consistent, and the spread
  of their heights is added to the noise (terrain roughness).
* :func:`position_fix_update`: absolute horizontal position from
  :mod:`~gnc_client.flight.navigation.map_relative`, with the fix's attitude Jacobian in H.
* :func:`velocity_update`: a velocity in the scene frame, or the velocity of a sensor in its own
  frame (the Lidar ICP aid, model :func:`~gnc_client.flight.navigation.models.sensor_velocity_model`,
  which keeps the attitude in H).
* :func:`anchor_site_update` / :func:`release_site`: the landing site as a pseudo-landmark.
* the Lidar-to-DEM fix: :mod:`~gnc_client.flight.navigation.dem_update`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Callable

import numpy as np

from . import ekf_slam as E
from . import models as M
from .config import NavigatorConfig
from .geometry import quat_to_matrix
from .keys import PseudoLandmark


@dataclass(frozen=True)
class UpdateReport(E.UpdateReport):
    """What one absolute update did: the filter's report, and what the navigator's bookkeeping reads."""

    # the innovation the update used (m,), None where no update was tried
    innovation: np.ndarray | None = None
    # (3, m): maps the innovation onto the scene axes of the block it corrects (the consistency
    # monitor's frame); None where the navigator knows it from the sensor
    innovation_to_scene: np.ndarray | None = None
    # why the measurement gave no update (no ground reference, ...); "" when it reached the gate
    reason: str = ""

    @property
    def declined(self) -> bool:
        """Whether the measurement could not be used at all (see :attr:`reason`)."""
        return bool(self.reason)


def report_of(rep: E.UpdateReport, **extra) -> UpdateReport:
    """``rep`` as an :class:`UpdateReport` with the ``extra`` fields."""
    return UpdateReport(**{f.name: getattr(rep, f.name) for f in fields(E.UpdateReport)}, **extra)


def declined(kind: str, reason: str) -> UpdateReport:
    """The report of a measurement that gave no update, with the reason."""
    empty = np.zeros(0, np.int64)
    return UpdateReport(kind, empty, empty, empty, np.zeros(0), reason=reason)


def _gated(state: E.NavState, kind: str, z, H, R, gate_probability: float, H_landmarks=None,
           **extra) -> tuple[E.NavState, UpdateReport]:
    st, rep = E.observe_robot(state, kind, z, H, R, gate_probability, H_landmarks)
    return st, report_of(rep, innovation=np.asarray(z, float).reshape(-1), **extra)


# -- attitude -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AttitudeFix:
    """An absolute attitude (scene <- body, ``wxyz``) and the 3x3 covariance of its rotation error."""

    t_s: float
    attitude_wxyz: np.ndarray
    covariance: np.ndarray


def attitude_fix_update(state: E.NavState, fix: AttitudeFix,
                        config: NavigatorConfig) -> tuple[E.NavState, UpdateReport]:
    """Correct with a star-tracker attitude (the state at ``fix.t_s``)."""
    q = np.asarray(fix.attitude_wxyz, float).reshape(4)
    R = np.asarray(fix.covariance, float).reshape(3, 3)
    h, H = M.attitude_model(state.R_scene_body)
    z = M.attitude_residual(quat_to_matrix(q / np.linalg.norm(q)), h)
    return _gated(state, "attitude", z, H, R, config.filter.gate_probability, innovation_to_scene=np.eye(3))


# -- altimeter ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AltimeterRange:
    """A range (m) along the boresight of a Lidar mounted at ``T_body_sensor``, with its sigma."""

    t_s: float
    range_m: float
    T_body_sensor: np.ndarray
    sigma_m: float


@dataclass(frozen=True)
class AltimeterConfig:
    """Where the ground is for the altimeter."""

    # the chi-square gate's probability (FilterConfig.gate_probability)
    gate_probability: float = 0.99
    # without a height function, the landmarks within this radius (m) of the footprint (or a
    # tenth of the range, if wider) give the ground height
    radius_m: float = 30.0
    # the ground height (m) at a scene (x, y), e.g. the orbital DEM; None: from the landmarks
    terrain_height_fn: Callable[[float, float], float] | None = None
    # that height's sigma (m), added to the range noise through the boresight's incidence
    terrain_height_sigma_m: float = 2.0

    @classmethod
    def of(cls, config: NavigatorConfig, terrain_height_fn=None, terrain_height_sigma_m: float = 2.0):
        return cls(config.filter.gate_probability, config.altimeter_radius_m, terrain_height_fn,
                   float(terrain_height_sigma_m))


def altimeter_update(state: E.NavState, meas: AltimeterRange,
                     config: AltimeterConfig) -> tuple[E.NavState, UpdateReport]:
    """Correct with the Lidar boresight range (the state at ``meas.t_s``; ``range_m`` finite and > 0).

    Declined (``report.reason``) where there is no ground reference or the boresight misses it.
    """
    st = state
    range_m = meas.range_m
    Rsb = st.R_scene_body
    T = meas.T_body_sensor
    c = st.position_m + Rsb @ T[:3, 3]
    d = Rsb @ T[:3, 2]
    foot = c + range_m * d
    Hl: dict[int, np.ndarray] = {}
    if config.terrain_height_fn is not None:
        zg = float(config.terrain_height_fn(float(foot[0]), float(foot[1])))
        var_g = config.terrain_height_sigma_m**2
    else:
        if st.n_landmarks == 0:
            return st, declined("altimeter", "no ground reference (empty map)")
        dist = np.linalg.norm(st.landmarks_m[:, :2] - foot[:2], axis=1)
        dist[st.pseudo_landmark_mask] = np.inf
        near = np.flatnonzero(dist < max(config.radius_m, 0.1 * range_m))
        if len(near) < 3:
            return st, declined("altimeter", f"{len(near)} landmarks near the footprint")
        zs = st.landmarks_m[near, 2]
        zg = float(zs.mean())
        var_g = float(zs.var())
    r_hat, H_r, dr_dz = M.altimeter_model(st.position_m, Rsb, T, zg)
    if not np.isfinite(r_hat):
        return st, declined("altimeter", "boresight does not point at the ground")
    if config.terrain_height_fn is None:
        Hl = {int(s): np.array([[0.0, 0.0, dr_dz / len(near)]]) for s in near}
    R = np.array([[meas.sigma_m**2 + dr_dz**2 * var_g]])
    return _gated(st, "altimeter", np.array([range_m - r_hat]), H_r, R, config.gate_probability, Hl)


# -- horizontal position --------------------------------------------------------------------------
@dataclass(frozen=True)
class PositionFix:
    """An absolute horizontal position (scene x, y; m) with its 2x2 covariance.

    ``J_attitude`` (2x3, optional): how the fix answers an attitude error (``MapFix.J_attitude``).
    """

    t_s: float
    position_xy_m: np.ndarray
    covariance_xy: np.ndarray
    J_attitude: np.ndarray | None = None


def position_fix_update(state: E.NavState, fix: PositionFix,
                        config: NavigatorConfig) -> tuple[E.NavState, UpdateReport]:
    """Correct with a map-relative position fix (the state at ``fix.t_s``)."""
    xy = np.asarray(fix.position_xy_m, float).reshape(2)
    R = np.asarray(fix.covariance_xy, float).reshape(2, 2)
    h, H = M.horizontal_position_model(state.position_m)
    if fix.J_attitude is not None:
        H[:, 6:9] = np.asarray(fix.J_attitude, float).reshape(2, 3)
    return _gated(state, "position_fix", xy - h, H, R, config.filter.gate_probability,
                  innovation_to_scene=np.eye(3)[:, :2])


# -- velocity -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class VelocityAid:
    """A velocity (m/s) with its 3x3 covariance.

    ``T_body_sensor`` None: the lander's velocity in the scene frame. Else the velocity of the
    sensor at that mount, in the sensor's own frame (the Lidar ICP aid); lever-arm rotation terms
    are neglected.
    """

    t_s: float
    velocity_m_per_s: np.ndarray
    covariance: np.ndarray
    T_body_sensor: np.ndarray | None = None


def velocity_update(state: E.NavState, aid: VelocityAid,
                    config: NavigatorConfig) -> tuple[E.NavState, UpdateReport]:
    """Correct with a velocity aid (the state at ``aid.t_s``)."""
    v = np.asarray(aid.velocity_m_per_s, float).reshape(3)
    R = np.asarray(aid.covariance, float).reshape(3, 3)
    if aid.T_body_sensor is None:
        h, H = M.velocity_model(state.velocity_m_per_s)
        to_scene = np.eye(3)
    else:
        T = aid.T_body_sensor
        h, H = M.sensor_velocity_model(state.velocity_m_per_s, state.R_scene_body, T)
        to_scene = state.R_scene_body @ T[:3, :3]
    return _gated(state, "velocity", v - h, H, R, config.filter.gate_probability, innovation_to_scene=to_scene)


# -- the landing site -----------------------------------------------------------------------------
@dataclass(frozen=True)
class SiteAnchor:
    """The scene point the hazard map chose at ``t_s``, with its placement sigma on the map (m)."""

    t_s: float
    site_m: np.ndarray
    placement_sigma_m: float = 0.0

    def __post_init__(self) -> None:
        site = np.asarray(self.site_m, dtype=float).reshape(-1)
        if site.shape != (3,) or not np.all(np.isfinite(site)):
            raise ValueError(f"anchor_site: site_m must be a finite (x, y, z) scene point, got {self.site_m!r}")
        sig = float(self.placement_sigma_m)
        if not (math.isfinite(sig) and sig >= 0.0):
            raise ValueError(f"anchor_site: placement_sigma_m must be finite and >= 0, got {self.placement_sigma_m!r}")
        if not math.isfinite(float(self.t_s)):
            raise ValueError(f"anchor_site: t_s must be finite, got {self.t_s!r}")


def anchor_site_update(state: E.NavState, anchor: SiteAnchor) -> tuple[E.NavState, UpdateReport]:
    """Hold ``anchor.site_m`` as the terrain point the hazard map put there (the state at ``anchor.t_s``).

    The hazard map grids the Lidar cloud with the navigation pose, so a site chosen on it lies
    truly at ``site_m`` less the navigation error of that moment: the site's error *is* the pose
    error at ``t_s``. It enters the map as the pseudo-landmark :attr:`PseudoLandmark.SITE`,
    ``s = p + R (R^T (site - p))`` with the Jacobians of :func:`models.landmark_from_sensor_point`,
    fully correlated with the pose. A later update that corrects the position with absolute
    information then moves the site by the same amount. Replaces the previous site. No
    measurement is gated: the report lists the site as accepted.
    """
    site = np.asarray(anchor.site_m, dtype=float).reshape(-1)
    sig = float(anchor.placement_sigma_m)
    st = release_site(state)
    Rsb = st.R_scene_body
    p, G_R, G_w = M.landmark_from_sensor_point(st.position_m, Rsb, np.eye(4), Rsb.T @ (site - st.position_m))
    st = E.add_landmarks(st, [PseudoLandmark.SITE], p[None], G_R[None], G_w[None],
                         (sig * sig * np.eye(3))[None], float(anchor.t_s))
    empty = np.zeros(0, np.int64)
    return st, UpdateReport("site_anchor", np.array([int(PseudoLandmark.SITE)]), empty, empty, np.zeros(0))


def release_site(state: E.NavState) -> E.NavState:
    """``state`` without the anchored site (itself when none is anchored)."""
    return E.remove_landmarks(state, [PseudoLandmark.SITE]) if state.has(PseudoLandmark.SITE) else state


def site_of(state: E.NavState) -> np.ndarray | None:
    """The anchored site's estimate (scene frame, a copy), or None."""
    slot = state.slot_of(PseudoLandmark.SITE)
    return None if slot < 0 else state.landmarks_m[slot].copy()


def site_relative_covariance(state: E.NavState) -> np.ndarray | None:
    """3x3 covariance of (site - position), or None when no site is anchored."""
    slot = state.slot_of(PseudoLandmark.SITE)
    if slot < 0:
        return None
    i = np.r_[M.P_SL.start:M.P_SL.stop, E.ROBOT_DIM + 3 * slot + np.arange(3)]
    J = np.hstack([-np.eye(3), np.eye(3)])
    return J @ state.covariance[np.ix_(i, i)] @ J.T
