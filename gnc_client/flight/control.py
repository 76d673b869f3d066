"""Translational controller: guidance feed-forward, PD feedback, terminal descent, re-planning.

Control law
-----------
The reference gives position, velocity and the *total* kinematic
acceleration (gravity and frame terms included) as functions of time. The
controller asks for

    a_des = a_ref + Kp (r_ref - r) + Kd (v_ref - v)     (saturated, see below)
    T     = m (a_des - a_env(r, v))

where ``a_env`` is the controller's own model of gravity + Coriolis +
centrifugal (:func:`gnc_client.dynamics.non_thrust_acceleration_m_per_s2`).
Feeding the total acceleration forward and inverting the environment
model means a plan made with flat gravity is still flown correctly in the
inverse-square, rotating truth: the difference is compensated, not left
to the feedback. Gains come from a natural frequency and damping ratio,
``Kp = wn^2``, ``Kd = 2 zeta wn``. The feedback is a saturated cascade
(position error -> velocity correction <= ``feedback_speed_max_m_per_s`` ->
acceleration <= ``feedback_accel_max_m_per_s2``): it equals the PD law for
small errors and keeps the thrust direction near the plan's for large ones.

The thrust is then limited to the pointing cone (the closest vector in the
cone ``angle(T, +z) <= pointing_cone_deg``) and its magnitude to the
engine's ``[thrust_min_N, thrust_max_N]``.

Terminal phase (the paper's Terminal Gate)
------------------------------------------
Below ``terminal_gate_altitude_m`` above the target, or once the plan has
ended (a plan should end at rest at the gate, :func:`terminal_gate_point_m`),
the vertical channel drops the plan and tracks a vertical speed of
``-terminal_descent_speed_m_per_s`` (gain ``terminal_velocity_gain_per_s``)
down to touchdown; the horizontal channel holds over the target at rest
(where a good plan ends anyway; a bad late plan is not followed).

The descent speed is scaled by :func:`terminal_descent_fraction`: the full
speed while the lander is within ``terminal_hold_radius_m`` of the target
and slower than ``terminal_horizontal_speed_max_m_per_s``, falling to a
hover at twice either. Near the target the position loop's speed is capped
at ``terminal_horizontal_speed_max_m_per_s`` (a navigation fix that moves
the estimate by a few metres late in the descent must not make the lander
touch down sliding sideways: the scene's touchdown limit is 0.5 m/s and
the default terminal limit is half of it), and the thrust at
``terminal_tilt_max_deg`` from the vertical, keeping the vertical part
whole. (In a weak field such as Enceladus' 0.11 m/s^2 a horizontal
correction of a few cm/s^2 is already a large tilt.)

A lander that reaches the gate far off or sliding (a late retarget whose
plan it could not follow: campaign runs that reached the gate at 1.7 m/s
slid 40-55 m away with the near-target limits, 0.04 m/s^2 of authority)
hovers and *diverts*: while it hovers the position loop's speed cap grows
with the distance to ``terminal_divert_speed_max_m_per_s``, and the
horizontal authority to ``terminal_divert_accel_max_m_per_s2`` within
``terminal_divert_tilt_max_deg``. Hovering costs ~0.05 kg/s on Enceladus, so
a minute of divert is cheap next to landing off the safe site.

Below ``cutoff_altitude_m`` (default 0: powered all the way down) the engine is
shut and the lander falls freely, as in the paper's TG-to-TD phase. The
terminal phase latches in :class:`Controller` so noise on the altitude
cannot flip it back.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..dynamics import GravityModel, VehicleParams, _finite, non_thrust_acceleration_m_per_s2

__all__ = [
    "PHASES",
    "ControlCommand",
    "Controller",
    "ControllerParams",
    "ReferenceTrajectory",
    "ReplanPolicy",
    "control_command",
    "limit_thrust_N",
    "feedback_acceleration_m_per_s2",
    "limit_tilt_N",
    "replan_due",
    "terminal_descent_fraction",
    "terminal_divert_limits",
    "terminal_gate_point_m",
]

PHASES = ("track", "terminal", "cutoff")


def _array(owner: str, name: str, value: Any, shape_tail: tuple[int, ...]) -> np.ndarray:
    a = np.array(value, dtype=float)
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail or not np.all(np.isfinite(a)):
        raise ValueError(f"{owner}.{name} must be a finite array of shape (n, {', '.join(map(str, shape_tail))})"
                         if shape_tail else f"{owner}.{name} must be a finite 1-D array, got shape {a.shape}")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class ReferenceTrajectory:
    """A trajectory to track, in the scene frame and absolute time.

    ``acceleration_m_per_s2[k]`` is the total kinematic acceleration, held
    constant over ``[t_s[k], t_s[k+1])``; inside an interval the reference is
    the constant-acceleration arc from node k. ``mass_kg`` is the planned mass
    (N+1). After the last node the reference holds the final position and velocity.
    """

    t_s: np.ndarray
    position_m: np.ndarray
    velocity_m_per_s: np.ndarray
    acceleration_m_per_s2: np.ndarray
    mass_kg: np.ndarray

    def __post_init__(self) -> None:
        o = "ReferenceTrajectory"
        t = _array(o, "t_s", self.t_s, ())
        n = t.size - 1
        if n < 1 or not np.all(np.diff(t) > 0):
            raise ValueError(f"{o}.t_s must hold >= 2 strictly increasing times, got {t.tolist()[:5]}...")
        p = _array(o, "position_m", self.position_m, (3,))
        v = _array(o, "velocity_m_per_s", self.velocity_m_per_s, (3,))
        a = _array(o, "acceleration_m_per_s2", self.acceleration_m_per_s2, (3,))
        m = _array(o, "mass_kg", self.mass_kg, ())
        for name, arr, want in (("position_m", p, n + 1), ("velocity_m_per_s", v, n + 1),
                                ("acceleration_m_per_s2", a, n), ("mass_kg", m, n + 1)):
            if arr.shape[0] != want:
                raise ValueError(f"{o}.{name} has {arr.shape[0]} rows, expected {want} for {n + 1} times")
        if np.any(m <= 0):
            raise ValueError(f"{o}.mass_kg must be > 0, got min {m.min()}")
        for name, arr in (("t_s", t), ("position_m", p), ("velocity_m_per_s", v),
                          ("acceleration_m_per_s2", a), ("mass_kg", m)):
            object.__setattr__(self, name, arr)

    @property
    def start_t_s(self) -> float:
        return float(self.t_s[0])

    @property
    def end_t_s(self) -> float:
        return float(self.t_s[-1])

    @property
    def final_position_m(self) -> np.ndarray:
        return self.position_m[-1]

    @classmethod
    def from_guidance(cls, result: Any, t0_s: float, target_scene_m=(0.0, 0.0, 0.0)) -> "ReferenceTrajectory":
        """Adapt a G-FOLD result (``t_s``, ``position_m``, ``velocity_m_per_s``, ``mass_kg``).

        The plan's times start at its own zero and its positions are relative
        to the target: ``t0_s`` is the scene time of its first node and
        ``target_scene_m`` the target in the scene frame. The acceleration per
        interval is taken as (v[k+1] - v[k]) / dt, which is exact for the
        zero-order-hold plan and keeps the reference kinematically consistent.
        """
        if hasattr(result, "ok") and not result.ok:
            raise ValueError(f"guidance result has status {getattr(result, 'status', '?')!r}: nothing to track")
        t = np.asarray(result.t_s, dtype=float)
        v = np.asarray(result.velocity_m_per_s, dtype=float)
        if t.ndim != 1 or t.size < 2 or v.shape != (t.size, 3):
            raise ValueError(f"guidance result must have t_s (N+1,) and velocity_m_per_s (N+1, 3), "
                             f"got {t.shape} and {v.shape}")
        acc = np.diff(v, axis=0) / np.diff(t)[:, None]
        return cls(t - t[0] + float(t0_s), np.asarray(result.position_m, dtype=float) + np.asarray(target_scene_m, float),
                   v, acc, np.asarray(result.mass_kg, dtype=float))

    @classmethod
    def from_accelerations(cls, t_s, position0_m, velocity0_m_per_s, acceleration_m_per_s2,
                           mass_kg) -> "ReferenceTrajectory":
        """Build the nodes by integrating piecewise-constant accelerations exactly."""
        t = np.asarray(t_s, dtype=float)
        a = np.asarray(acceleration_m_per_s2, dtype=float)
        dt = np.diff(t)[:, None]
        v = np.concatenate([np.asarray(velocity0_m_per_s, float)[None], a * dt]).cumsum(axis=0)
        dp = v[:-1] * dt + 0.5 * a * dt**2
        p = np.concatenate([np.asarray(position0_m, float)[None], dp]).cumsum(axis=0)
        m = np.broadcast_to(np.asarray(mass_kg, dtype=float), t.shape)
        return cls(t, p, v, a, m)

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """(position_m, velocity_m_per_s, acceleration_m_per_s2, mass_kg) at scene time t_s."""
        t = self.t_s
        if t_s >= t[-1]:
            return self.position_m[-1].copy(), self.velocity_m_per_s[-1].copy(), np.zeros(3), float(self.mass_kg[-1])
        k = int(np.clip(np.searchsorted(t, t_s, side="right") - 1, 0, t.size - 2))
        tau = max(t_s - t[k], 0.0) if t_s >= t[0] else 0.0
        a = self.acceleration_m_per_s2[k]
        p = self.position_m[k] + self.velocity_m_per_s[k] * tau + 0.5 * a * tau**2
        v = self.velocity_m_per_s[k] + a * tau
        frac = tau / (t[k + 1] - t[k])
        m = (1.0 - frac) * self.mass_kg[k] + frac * self.mass_kg[k + 1]
        return p, v, a.copy(), float(m)


@dataclass(frozen=True)
class ControllerParams:
    natural_frequency_rad_per_s: float = 0.3
    damping_ratio: float = 1.0
    feedback_speed_max_m_per_s: float = 2.0
    feedback_accel_max_m_per_s2: float = 0.05
    feedback_vertical_accel_max_m_per_s2: float = 0.3
    pointing_cone_deg: float = 90.0
    terminal_gate_altitude_m: float = 15.0
    terminal_descent_speed_m_per_s: float = 0.75
    terminal_velocity_gain_per_s: float = 1.0
    terminal_tilt_max_deg: float = 20.0
    terminal_horizontal_speed_max_m_per_s: float = 0.25
    terminal_hold_radius_m: float = 2.0
    terminal_divert_speed_max_m_per_s: float = 1.0
    terminal_divert_accel_max_m_per_s2: float = 0.08
    terminal_divert_tilt_max_deg: float = 40.0
    cutoff_altitude_m: float = 0.0

    def __post_init__(self) -> None:
        o = "ControllerParams"
        for name in ("natural_frequency_rad_per_s", "damping_ratio", "feedback_speed_max_m_per_s",
                     "feedback_accel_max_m_per_s2", "feedback_vertical_accel_max_m_per_s2",
                     "terminal_descent_speed_m_per_s",
                     "terminal_velocity_gain_per_s", "terminal_horizontal_speed_max_m_per_s",
                     "terminal_hold_radius_m", "terminal_divert_speed_max_m_per_s",
                     "terminal_divert_accel_max_m_per_s2"):
            if not _finite(o, name, getattr(self, name)) > 0:
                raise ValueError(f"{o}.{name} must be > 0, got {getattr(self, name)!r}")
        if not 0.0 <= _finite(o, "terminal_tilt_max_deg", self.terminal_tilt_max_deg) < 90.0:
            raise ValueError(f"{o}.terminal_tilt_max_deg must be in [0, 90), got {self.terminal_tilt_max_deg!r}")
        if not self.terminal_tilt_max_deg <= _finite(o, "terminal_divert_tilt_max_deg",
                                                     self.terminal_divert_tilt_max_deg) < 90.0:
            raise ValueError(f"{o}.terminal_divert_tilt_max_deg must be in [terminal_tilt_max_deg "
                             f"({self.terminal_tilt_max_deg}), 90), got {self.terminal_divert_tilt_max_deg!r}")
        if not 0.0 < _finite(o, "pointing_cone_deg", self.pointing_cone_deg) <= 180.0:
            raise ValueError(f"{o}.pointing_cone_deg must be in (0, 180], got {self.pointing_cone_deg!r}")
        if not _finite(o, "terminal_gate_altitude_m", self.terminal_gate_altitude_m) >= 0:
            raise ValueError(f"{o}.terminal_gate_altitude_m must be >= 0, got {self.terminal_gate_altitude_m!r}")
        if not _finite(o, "cutoff_altitude_m", self.cutoff_altitude_m) >= 0:
            raise ValueError(f"{o}.cutoff_altitude_m must be >= 0, got {self.cutoff_altitude_m!r}")
        if self.cutoff_altitude_m > self.terminal_gate_altitude_m:
            raise ValueError(f"{o}.cutoff_altitude_m ({self.cutoff_altitude_m}) must not exceed "
                             f"terminal_gate_altitude_m ({self.terminal_gate_altitude_m})")

    @classmethod
    def from_scene(cls, scene: Any, **overrides: Any) -> "ControllerParams":
        """Terminal gate, descent speed and engine cut-off from ``[guidance]``, the pointing cone
        from ``[lander] pointing_max_deg``; everything else from the defaults or ``overrides``."""
        kw: dict[str, Any] = {}
        g = getattr(scene, "guidance", None)
        for name in ("terminal_gate_altitude_m", "terminal_descent_speed_m_per_s", "cutoff_altitude_m"):
            if g is not None and hasattr(g, name):
                kw[name] = getattr(g, name)
        req = getattr(scene, "requirements", None)
        if req is not None and hasattr(req, "touchdown_horizontal_speed_max_m_per_s"):
            # Half the touchdown limit: room for the navigation velocity error and transients.
            kw["terminal_horizontal_speed_max_m_per_s"] = 0.5 * req.touchdown_horizontal_speed_max_m_per_s
        lander = getattr(scene, "lander", None)
        if lander is not None and hasattr(lander, "pointing_max_deg"):
            kw["pointing_cone_deg"] = lander.pointing_max_deg
        kw.update(overrides)
        return cls(**kw)

    @property
    def position_gain_per_s2(self) -> float:
        return self.natural_frequency_rad_per_s**2

    @property
    def velocity_gain_per_s(self) -> float:
        return 2.0 * self.damping_ratio * self.natural_frequency_rad_per_s


@dataclass(frozen=True, eq=False)
class ControlCommand:
    """What the controller asks of the engine; :meth:`TruthDynamics.step` takes it as is."""

    thrust_scene_N: np.ndarray
    engine_on: bool
    phase: str


def limit_thrust_N(thrust_scene_N, vehicle: VehicleParams, pointing_cone_deg: float = 90.0) -> np.ndarray:
    """The closest thrust inside the pointing cone about +z, then magnitude-clamped to the engine bounds.

    A request that projects to zero (e.g. straight down with a 90 deg cone)
    becomes the minimum thrust straight up: the engine is on, so it must push somewhere.
    """
    T = np.asarray(thrust_scene_N, dtype=float).reshape(3)
    mag = float(np.linalg.norm(T))
    cone = math.radians(pointing_cone_deg)
    if mag > 0.0 and T[2] < mag * math.cos(cone):
        h = T[:2]
        hn = float(np.linalg.norm(h))
        side = h / hn if hn > 0 else np.array([1.0, 0.0])
        edge = np.array([math.sin(cone) * side[0], math.sin(cone) * side[1], math.cos(cone)])
        T = max(float(T @ edge), 0.0) * edge
        mag = float(np.linalg.norm(T))
    if mag == 0.0:
        return np.array([0.0, 0.0, vehicle.thrust_min_N])
    return T * (min(max(mag, vehicle.thrust_min_N), vehicle.thrust_max_N) / mag)


def _saturate(x: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(x))
    return x * (limit / n) if n > limit else x


def feedback_acceleration_m_per_s2(position_error_m, velocity_error_m_per_s, params: ControllerParams,
                                   speed_max_m_per_s: float | None = None,
                                   accel_max_m_per_s2: float | None = None) -> np.ndarray:
    """PD feedback as a saturated cascade: Kd (v_err + sat(Kp/Kd p_err, v_max)), then the
    horizontal part saturated at ``feedback_accel_max_m_per_s2`` and the vertical part clipped
    at ``feedback_vertical_accel_max_m_per_s2``.

    Inside the limits this is exactly Kp p_err + Kd v_err. The horizontal limit keeps a
    large error (a bad start, a navigation jump) from asking for a thrust direction far
    from the plan's, which a rate-limited attitude cannot follow. The vertical channel lies
    along the thrust axis and needs no slew, so it gets a larger limit: a lander that falls
    behind a braking plan must be able to use the engine's reserve to catch up (with the
    horizontal limit alone it could add only 0.05 m/s^2, and a late brake then became an
    infeasible re-plan). ``speed_max_m_per_s`` overrides ``feedback_speed_max_m_per_s``
    and ``accel_max_m_per_s2`` the horizontal ``feedback_accel_max_m_per_s2`` (the
    terminal phase's limits).
    """
    kp, kd = params.position_gain_per_s2, params.velocity_gain_per_s
    v_max = params.feedback_speed_max_m_per_s if speed_max_m_per_s is None else speed_max_m_per_s
    v_corr = _saturate((kp / kd) * np.asarray(position_error_m, dtype=float), v_max)
    a = kd * (np.asarray(velocity_error_m_per_s, dtype=float) + v_corr)
    lim_z = params.feedback_vertical_accel_max_m_per_s2
    a_max = params.feedback_accel_max_m_per_s2 if accel_max_m_per_s2 is None else accel_max_m_per_s2
    return np.concatenate([_saturate(a[:2], a_max), np.clip(a[2:], -lim_z, lim_z)])


def terminal_gate_point_m(target_m, params: ControllerParams) -> np.ndarray:
    """Where a plan should end: at rest ``terminal_gate_altitude_m`` above the target.

    Planning to the ground itself leaves the plan's last seconds at full
    braking thrust, with no authority left for the terminal descent.
    """
    return np.asarray(target_m, dtype=float) + np.array([0.0, 0.0, params.terminal_gate_altitude_m])


def limit_tilt_N(thrust_scene_N, tilt_max_deg: float, vertical_floor_N: float = 0.0) -> np.ndarray:
    """Scale the horizontal part down so the tilt from +z is at most ``tilt_max_deg``,
    keeping the vertical part (what holds the descent rate), first raised to
    ``vertical_floor_N``. Give the floor as ``thrust_min_N cos(tilt_max)``: the
    engine cannot go below its minimum anyway, and with a floor a request to
    sink faster still keeps its horizontal correction. A request with no
    upward part and no floor becomes zero (which :func:`limit_thrust_N` turns
    into the minimum thrust straight up)."""
    T = np.asarray(thrust_scene_N, dtype=float).reshape(3).copy()
    T[2] = max(T[2], vertical_floor_N)
    if T[2] <= 0.0:
        return np.zeros(3)
    hn = float(np.hypot(T[0], T[1]))
    h_max = T[2] * math.tan(math.radians(tilt_max_deg))
    if hn > h_max:
        T[:2] *= h_max / hn
    return T


def terminal_descent_fraction(velocity_m_per_s, params: ControllerParams, offset_m=None) -> float:
    """Share of the terminal descent speed to fly: 1 while the horizontal speed is at most
    ``terminal_horizontal_speed_max_m_per_s`` and the horizontal distance to the target
    (``offset_m``, target minus position; none given: 0) at most ``terminal_hold_radius_m``,
    falling linearly to 0 (hover) at twice either.

    A lander that reaches the gate still sliding or off the target (a late re-plan, a
    retarget low down) hovers, kills the slide and diverts back before it goes down.
    """
    v = np.asarray(velocity_m_per_s, dtype=float)
    lo = params.terminal_horizontal_speed_max_m_per_s
    f_speed = (2.0 * lo - math.hypot(v[0], v[1])) / lo
    f_place = 1.0
    if offset_m is not None:
        d = np.asarray(offset_m, dtype=float)
        r = params.terminal_hold_radius_m
        f_place = (2.0 * r - math.hypot(d[0], d[1])) / r
    return float(np.clip(min(f_speed, f_place), 0.0, 1.0))


def terminal_divert_limits(descent_fraction: float, params: ControllerParams,
                           offset_m) -> tuple[float, float, float]:
    """(speed cap [m/s], horizontal acceleration limit [m/s^2], tilt limit [deg]) of the terminal
    horizontal loop: the near-target limits while descending at full speed, the divert
    limits while hovering, linear in between. The speed cap also falls with the distance
    (the position loop's own approach speed) so a divert arrives slow enough to descend."""
    h = 1.0 - float(np.clip(descent_fraction, 0.0, 1.0))
    d = float(np.hypot(*np.asarray(offset_m, dtype=float)[:2]))
    lo = params.terminal_horizontal_speed_max_m_per_s
    far = min(params.terminal_divert_speed_max_m_per_s,
              max(lo, params.position_gain_per_s2 / params.velocity_gain_per_s * (d - params.terminal_hold_radius_m)))
    speed = lo + h * max(far - lo, 0.0)
    accel = params.feedback_accel_max_m_per_s2 + h * max(
        params.terminal_divert_accel_max_m_per_s2 - params.feedback_accel_max_m_per_s2, 0.0)
    tilt = params.terminal_tilt_max_deg + h * (params.terminal_divert_tilt_max_deg - params.terminal_tilt_max_deg)
    return speed, accel, tilt


def control_command(t_s: float, position_m, velocity_m_per_s, mass_kg: float, reference: ReferenceTrajectory,
                    params: ControllerParams, vehicle: VehicleParams, gravity: GravityModel,
                    target_m=None, terminal: bool = False, thrust_axis_scene=None) -> ControlCommand:
    """Thrust command for the (estimated) state at ``t_s``; see the module doc.

    ``target_m`` (the altitude datum) defaults to the reference's final position.
    ``terminal=True`` forces the terminal phase (the latch of :class:`Controller`).
    ``thrust_axis_scene``: the (estimated) present thrust axis; when given, the
    magnitude is cut to the request's component along it (the direction still
    asks for the full vector, so the attitude keeps turning toward it).
    """
    r = np.asarray(position_m, dtype=float)
    v = np.asarray(velocity_m_per_s, dtype=float)
    target = reference.final_position_m if target_m is None else np.asarray(target_m, dtype=float)
    altitude = float(r[2] - target[2])
    if altitude <= params.cutoff_altitude_m and params.cutoff_altitude_m > 0.0:
        return ControlCommand(np.zeros(3), False, "cutoff")
    p_ref, v_ref, a_ref, _ = reference.sample(t_s)
    if not (terminal or altitude < params.terminal_gate_altitude_m or t_s >= reference.end_t_s):
        a_des = a_ref + feedback_acceleration_m_per_s2(p_ref - r, v_ref - v, params)
        thrust = float(mass_kg) * (a_des - non_thrust_acceleration_m_per_s2(r, v, gravity))
        phase = "track"
    else:
        phase = "terminal"
        # Horizontal: hold over the target, at rest. A good plan ends there anyway; a bad one
        # (a late re-plan that found only a long, drifting solution) must not be followed
        # down-range at metres per second.
        offset_m = target - r
        fraction = terminal_descent_fraction(v, params, offset_m)
        speed_max_m_per_s, accel_max_m_per_s2, tilt_max_deg = terminal_divert_limits(fraction, params, offset_m)
        # No vertical error in the cascade: its speed cap is a 3-D norm, and the plan's height
        # (a stale long plan can be 100 m off) would starve the horizontal hold and divert, and
        # the lander would hover metres off the target until the time limit.
        p_ref = np.array([target[0], target[1], r[2]])
        v_ref = np.array([0.0, 0.0, v[2]])
        a_des = feedback_acceleration_m_per_s2(p_ref - r, v_ref - v, params, speed_max_m_per_s, accel_max_m_per_s2)
        # Vertical: a constant, slow descent.
        a_des[2] = params.terminal_velocity_gain_per_s * (
            -params.terminal_descent_speed_m_per_s * fraction - v[2])
        thrust = float(mass_kg) * (a_des - non_thrust_acceleration_m_per_s2(r, v, gravity))
        floor_N = vehicle.thrust_min_N * math.cos(math.radians(tilt_max_deg))
        thrust = limit_tilt_N(thrust, tilt_max_deg, floor_N)
    if thrust_axis_scene is not None:
        # Push only as hard as the present thrust axis serves the request, so a
        # slewing lander does not fire at full throttle in the wrong direction.
        axis = np.asarray(thrust_axis_scene, dtype=float)
        along = float(thrust @ axis) / float(np.linalg.norm(axis))
        thrust = thrust * (max(along, 0.0) / max(float(np.linalg.norm(thrust)), 1e-300))
    return ControlCommand(limit_thrust_N(thrust, vehicle, params.pointing_cone_deg), True, phase)


class Controller:
    """Stateful wrapper: holds the current reference and target and latches the terminal phase
    and the engine cut-off."""

    def __init__(self, params: ControllerParams, vehicle: VehicleParams, gravity: GravityModel,
                 reference: ReferenceTrajectory | None = None, target_m=None) -> None:
        self.params = params
        self.vehicle = vehicle
        self.gravity = gravity
        self.reference = reference
        self.target_m = None if target_m is None else np.asarray(target_m, dtype=float)
        self.phase = "track"

    def set_reference(self, reference: ReferenceTrajectory, target_m=None) -> None:
        self.reference = reference
        if target_m is not None:
            self.target_m = np.asarray(target_m, dtype=float)

    def command(self, t_s: float, position_m, velocity_m_per_s, mass_kg: float,
                thrust_axis_scene=None) -> ControlCommand:
        if self.reference is None:
            raise RuntimeError("Controller has no reference trajectory: call set_reference first")
        if self.phase == "cutoff":
            # an engine shut for the free fall stays shut: noise on the altitude must not restart it
            return ControlCommand(np.zeros(3), False, "cutoff")
        out = control_command(t_s, position_m, velocity_m_per_s, mass_kg, self.reference, self.params,
                              self.vehicle, self.gravity, self.target_m, terminal=self.phase != "track",
                              thrust_axis_scene=thrust_axis_scene)
        self.phase = out.phase
        return out


def replan_due(t_s: float, last_plan_t_s: float | None, period_s: float, target_changed: bool) -> bool:
    """True when a new plan is needed: none yet, the target moved, or a period has passed."""
    if last_plan_t_s is None or target_changed:
        return True
    # A relative tolerance so a period of 10.0 s ticked in 0.1 s steps still fires at 10 s.
    return t_s - last_plan_t_s >= period_s * (1.0 - 1e-9)


@dataclass(frozen=True)
class ReplanPolicy:
    """Re-plan every ``period_s`` and on every target change, but not below ``min_altitude_m``
    (the terminal phase flies without a plan)."""

    period_s: float = 10.0
    min_altitude_m: float = 15.0

    def __post_init__(self) -> None:
        if not _finite("ReplanPolicy", "period_s", self.period_s) > 0:
            raise ValueError(f"ReplanPolicy.period_s must be > 0, got {self.period_s!r}")
        _finite("ReplanPolicy", "min_altitude_m", self.min_altitude_m)

    def due(self, t_s: float, last_plan_t_s: float | None, target_changed: bool = False,
            altitude_m: float | None = None) -> bool:
        if altitude_m is not None and altitude_m < self.min_altitude_m:
            return False
        return replan_due(t_s, last_plan_t_s, self.period_s, target_changed)
