"""Truth dynamics of the lander: 3-DoF translation with mass depletion, attitude kinematics.

Frame
-----
Everything is in the *rotating* scene frame (local ENU at the site, z up,
origin on the mean sphere at the site; see :mod:`scenes.frames`). A point
mass in it feels

    a = -GM (r - c) / |r - c|^3          inverse-square gravity from the centre c
        - 2 w x v                        Coriolis
        - w x (w x (r - c))              centrifugal, about the spin axis through c
        + T / m                          thrust

with ``w`` the body's spin vector in scene axes. ``GravityModel.flat`` swaps
the first line for a constant vector (the G-FOLD world) and then drops the
centrifugal term, since a measured "flat g" already contains it.

Engine
------
The command is a thrust vector in the scene frame. Its direction is where
the attitude control system points the thrust axis; its magnitude, clamped
to ``[thrust_min_N, thrust_max_N]``, is the throttle target. The thrust that
is produced has the *lagged* magnitude (first order, ``throttle_time_constant_s``)
and acts along the *true* thrust axis (body +z, optionally tilted by a fixed
misalignment), so attitude lag shows up as a thrust pointing error.
A zero command (or ``engine_on=False``) shuts the engine at once; the engine
relights at ``thrust_min_N`` (a throttleable engine lights at its lowest
setting) and then follows the lag. An empty tank (mass <= dry mass) also
shuts it; the last step may overshoot the dry mass by one step's flow.

Mass flow and cant
------------------
``m_dot = -|T| / (Isp g0 cos(cant))``, g0 = 9.80665 m/s^2. Thrust and its
bounds are the *effective* (axial, net) thrust of the vehicle: engines canted
by ``cant`` from the thrust axis must produce ``|T| / cos(cant)`` along their
own axes, and Isp refers to that engine-axis thrust. With ``cant_deg = 0``
this is the usual ``1/(Isp g0)``. The same convention is used by
:mod:`gnc_client.flight.guidance.problem` (``alpha / cos(cant)``).

Attitude
--------
Rigid-body *kinematics*, not torque dynamics: the attitude control system
(ACS) is modelled as a rate- and acceleration-limited loop. At the start of
each step it computes a body rate toward the attitude that puts body +z on
the commanded thrust direction and body +x toward the heading reference
(scene +x by default), so cameras keep a stable "forward". The rate is held
over the step (a digital ACS), which lets the quaternion be integrated
exactly. ``angular_velocity_rad_per_s`` is the body rate *relative to the
scene frame*, in body axes; the inertial rate a gyro sees adds the planet's
spin (see :mod:`gnc_client.imu`).

Integration
-----------
``rk4_step`` integrates (r, v, m) with classic fixed-step RK4. The thrust
history inside the step is known in closed form (exponential throttle lag,
constant body rate), so RK4 evaluates it exactly at its stage times.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scenes.frames import SiteFrame, pose_to_transform

from .attitude import (
    attitude_from_axis_and_heading,
    cross3,
    quat_conjugate,
    quat_integrate,
    quat_multiply,
    quat_rotate,
    quat_to_rotvec,
)

G0_M_PER_S2 = 9.80665  # standard gravity: defines Isp in seconds

__all__ = [
    "G0_M_PER_S2",
    "DynamicsParams",
    "GravityModel",
    "ThrustCommand",
    "TruthDynamics",
    "TruthState",
    "VehicleParams",
    "T_scene_body",
    "T_scene_sensor",
    "sensor_motion",
    "attitude_rate_step_rad_per_s",
    "attitude_rate_toward_rad_per_s",
    "body_rate_command_limited_rad_per_s",
    "engine_target_N",
    "gravitational_acceleration_m_per_s2",
    "gravity_gradient_per_s2",
    "jacobi_constant_m2_per_s2",
    "mean_thrust_over_step_N",
    "non_thrust_acceleration_m_per_s2",
    "rk4_step",
    "throttle_response_N",
    "translational_derivative",
    "translational_jacobian",
]


def _vec(name: str, value: Any, n: int, owner: str) -> np.ndarray:
    a = np.array(value, dtype=float).reshape(-1)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{owner}.{name} must be {n} finite floats, got {value!r}")
    a.setflags(write=False)
    return a


def _finite(owner: str, name: str, value: Any) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}.{name} must be a number, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{owner}.{name} must be finite, got {value!r}")
    return x


# ---------------------------------------------------------------------------
# Gravity and the rotating frame


@dataclass(frozen=True, eq=False)
class GravityModel:
    """Gravity and frame rotation in the scene frame.

    ``flat_gravity_m_per_s2`` set: constant gravity (no centrifugal term; it is
    part of a measured flat g). Otherwise inverse-square from
    ``centre_of_body_scene_m`` with ``gm_m3_per_s2``, plus the centrifugal term.
    Coriolis uses ``rotation_rate_scene_rad_per_s`` in both cases.
    """

    gm_m3_per_s2: float = 0.0
    centre_of_body_scene_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation_rate_scene_rad_per_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    flat_gravity_m_per_s2: np.ndarray | None = None

    def __post_init__(self) -> None:
        gm = _finite("GravityModel", "gm_m3_per_s2", self.gm_m3_per_s2)
        if gm < 0:
            raise ValueError(f"GravityModel.gm_m3_per_s2 must be >= 0, got {gm}")
        object.__setattr__(self, "gm_m3_per_s2", gm)
        for name in ("centre_of_body_scene_m", "rotation_rate_scene_rad_per_s"):
            object.__setattr__(self, name, _vec(name, getattr(self, name), 3, "GravityModel"))
        if self.flat_gravity_m_per_s2 is not None:
            object.__setattr__(
                self, "flat_gravity_m_per_s2",
                _vec("flat_gravity_m_per_s2", self.flat_gravity_m_per_s2, 3, "GravityModel"),
            )
        # Frame terms as matrices (row vectors times their transposes): the hot
        # path then costs two small matmuls instead of three cross products.
        w = self.rotation_rate_scene_rad_per_s
        wx = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
        wx.setflags(write=False)
        centrifugal = np.zeros((3, 3)) if self.is_flat else -(wx @ wx)
        object.__setattr__(self, "_coriolis_T", (-2.0 * wx).T.copy())
        object.__setattr__(self, "_centrifugal_T", centrifugal.T.copy())
        object.__setattr__(self, "skew_rotation_rate_per_s", wx)

    @property
    def is_flat(self) -> bool:
        return self.flat_gravity_m_per_s2 is not None

    @classmethod
    def from_site(cls, site_frame: SiteFrame, include_rotation: bool = True) -> "GravityModel":
        """Inverse-square gravity of the site's body, rotating with it (optionally not)."""
        w = site_frame.rotation_rate_scene_rad_per_s if include_rotation else np.zeros(3)
        return cls(
            gm_m3_per_s2=site_frame.body.gm_m3_per_s2,
            centre_of_body_scene_m=site_frame.centre_of_body_scene_m,
            rotation_rate_scene_rad_per_s=w,
        )

    @classmethod
    def flat(cls, gravity_m_per_s2, rotation_rate_scene_rad_per_s=(0.0, 0.0, 0.0)) -> "GravityModel":
        """Constant gravity. A scalar g means (0, 0, -g); a 3-vector is used as is."""
        g = np.asarray(gravity_m_per_s2, dtype=float)
        if g.ndim == 0:
            g = np.array([0.0, 0.0, -float(g)])
        return cls(rotation_rate_scene_rad_per_s=rotation_rate_scene_rad_per_s, flat_gravity_m_per_s2=g)

    @classmethod
    def free_space(cls) -> "GravityModel":
        return cls.flat(np.zeros(3))


def gravitational_acceleration_m_per_s2(position_m, gravity: GravityModel) -> np.ndarray:
    """Gravity alone (no frame terms) at scene positions (..., 3)."""
    r = np.asarray(position_m, dtype=float)
    if gravity.is_flat:
        return np.broadcast_to(gravity.flat_gravity_m_per_s2, r.shape).copy()
    d = r - gravity.centre_of_body_scene_m
    n2 = np.sum(d * d, axis=-1, keepdims=True)
    return (-gravity.gm_m3_per_s2 / (n2 * np.sqrt(n2))) * d


def non_thrust_acceleration_m_per_s2(position_m, velocity_m_per_s, gravity: GravityModel) -> np.ndarray:
    """Gravity + Coriolis + centrifugal: the acceleration of a coasting body in the scene frame."""
    r = np.asarray(position_m, dtype=float)
    v = np.asarray(velocity_m_per_s, dtype=float)
    a = gravitational_acceleration_m_per_s2(r, gravity) + v @ gravity._coriolis_T
    if not gravity.is_flat:
        a = a + (r - gravity.centre_of_body_scene_m) @ gravity._centrifugal_T
    return a


def gravity_gradient_per_s2(position_m, gravity: GravityModel) -> np.ndarray:
    """d(gravity)/d(position), (..., 3, 3). Zero for flat gravity."""
    r = np.asarray(position_m, dtype=float)
    if gravity.is_flat:
        return np.zeros(r.shape + (3,))
    d = r - gravity.centre_of_body_scene_m
    n = np.linalg.norm(d, axis=-1)[..., None, None]
    outer = d[..., :, None] * d[..., None, :]
    return gravity.gm_m3_per_s2 * (3.0 * outer / n**5 - np.eye(3) / n**3)


def jacobi_constant_m2_per_s2(position_m, velocity_m_per_s, gravity: GravityModel) -> np.ndarray:
    """Energy in the rotating frame, 1/2 v^2 + U_grav - 1/2 |w x (r - c)|^2.

    Conserved for coasting flight (Coriolis does no work, the frame spins
    uniformly), so it checks the integrator and the frame terms together.
    """
    r = np.asarray(position_m, dtype=float)
    v = np.asarray(velocity_m_per_s, dtype=float)
    kinetic = 0.5 * np.sum(v * v, axis=-1)
    if gravity.is_flat:
        return kinetic - np.sum(gravity.flat_gravity_m_per_s2 * r, axis=-1)
    d = r - gravity.centre_of_body_scene_m
    wxd = cross3(gravity.rotation_rate_scene_rad_per_s, d)
    return kinetic - gravity.gm_m3_per_s2 / np.linalg.norm(d, axis=-1) - 0.5 * np.sum(wxd * wxd, axis=-1)


# ---------------------------------------------------------------------------
# Vehicle


@dataclass(frozen=True)
class VehicleParams:
    """Lander mass, engine and attitude-control limits (SI; degrees only in names that say so).

    ``cant_deg``: engine cant; thrust figures are effective (axial) thrust, so
    the mass flow per newton is 1/(Isp g0 cos(cant)).
    ``misalignment_deg``: fixed tilt of the thrust line from body +z, toward
    ``misalignment_azimuth_deg`` (measured in the body xy plane from +x).
    ``attitude_accel_max_deg_per_s2``: ``math.inf`` means no acceleration limit.
    ``attitude_gain_per_s``: proportional gain of the rate command on the
    attitude error (keep ``gain * dt < 1``).
    ``heading_scene``: body +x is turned toward this scene direction (projected).
    """

    dry_mass_kg: float
    wet_mass_kg: float
    isp_s: float
    thrust_min_N: float
    thrust_max_N: float
    cant_deg: float = 0.0
    throttle_time_constant_s: float = 0.0
    misalignment_deg: float = 0.0
    misalignment_azimuth_deg: float = 0.0
    attitude_rate_max_deg_per_s: float = 10.0
    attitude_accel_max_deg_per_s2: float = math.inf
    attitude_gain_per_s: float = 2.0
    heading_scene: tuple[float, float, float] = (1.0, 0.0, 0.0)
    # engine gain: the engine produces thrust_scale times its throttle target (1: as commanded)
    thrust_scale: float = 1.0

    def __post_init__(self) -> None:
        o = "VehicleParams"
        if not 0.5 <= _finite(o, "thrust_scale", self.thrust_scale) <= 1.5:
            raise ValueError(f"{o}.thrust_scale must be in [0.5, 1.5], got {self.thrust_scale!r}")
        for name in ("dry_mass_kg", "wet_mass_kg", "isp_s", "thrust_max_N",
                     "attitude_rate_max_deg_per_s", "attitude_gain_per_s"):
            if not _finite(o, name, getattr(self, name)) > 0:
                raise ValueError(f"{o}.{name} must be > 0, got {getattr(self, name)!r}")
        if self.wet_mass_kg < self.dry_mass_kg:
            raise ValueError(f"{o}.wet_mass_kg ({self.wet_mass_kg}) must be >= dry_mass_kg ({self.dry_mass_kg})")
        if not 0.0 <= _finite(o, "thrust_min_N", self.thrust_min_N) <= self.thrust_max_N:
            raise ValueError(f"{o}.thrust_min_N must be in [0, thrust_max_N={self.thrust_max_N}], got {self.thrust_min_N!r}")
        if not 0.0 <= _finite(o, "cant_deg", self.cant_deg) < 90.0:
            raise ValueError(f"{o}.cant_deg must be in [0, 90), got {self.cant_deg!r}")
        if not _finite(o, "throttle_time_constant_s", self.throttle_time_constant_s) >= 0.0:
            raise ValueError(f"{o}.throttle_time_constant_s must be >= 0, got {self.throttle_time_constant_s!r}")
        if not 0.0 <= _finite(o, "misalignment_deg", self.misalignment_deg) < 90.0:
            raise ValueError(f"{o}.misalignment_deg must be in [0, 90), got {self.misalignment_deg!r}")
        _finite(o, "misalignment_azimuth_deg", self.misalignment_azimuth_deg)
        a = float(self.attitude_accel_max_deg_per_s2)
        if math.isnan(a) or a <= 0:
            raise ValueError(f"{o}.attitude_accel_max_deg_per_s2 must be > 0 (or inf), got {a!r}")
        h = _vec("heading_scene", self.heading_scene, 3, o)
        if np.linalg.norm(h) == 0:
            raise ValueError(f"{o}.heading_scene must be non-zero, got {self.heading_scene!r}")
        object.__setattr__(self, "heading_scene", tuple(float(x) for x in h))

    @classmethod
    def from_lander(cls, lander: Any, **overrides: Any) -> "VehicleParams":
        """From a scene's ``[lander]`` section (:class:`scenes.schema.Lander`): every
        field of this class the section has, by name, then ``overrides``."""
        names = [f.name for f in dataclasses.fields(cls)]
        kw = {n: getattr(lander, n) for n in names if hasattr(lander, n)}
        kw.update(overrides)
        return cls(**kw)

    @property
    def mass_flow_per_thrust_kg_per_N_s(self) -> float:
        """|m_dot| per newton of effective thrust: 1/(Isp g0 cos(cant))."""
        return 1.0 / (self.isp_s * G0_M_PER_S2 * math.cos(math.radians(self.cant_deg)))

    @property
    def thrust_axis_body(self) -> np.ndarray:
        """Unit thrust direction in body axes (body +z tilted by the misalignment)."""
        m = math.radians(self.misalignment_deg)
        az = math.radians(self.misalignment_azimuth_deg)
        return np.array([math.sin(m) * math.cos(az), math.sin(m) * math.sin(az), math.cos(m)])

    @property
    def attitude_rate_max_rad_per_s(self) -> float:
        return math.radians(self.attitude_rate_max_deg_per_s)

    @property
    def attitude_accel_max_rad_per_s2(self) -> float:
        return math.radians(self.attitude_accel_max_deg_per_s2)


def nominal_vehicle(lander, heading_scene) -> VehicleParams:
    """The vehicle as specified by a scene's ``[lander]``: the flight software's model."""
    return VehicleParams(
        dry_mass_kg=lander.dry_mass_kg, wet_mass_kg=lander.wet_mass_kg, isp_s=lander.isp_s,
        thrust_min_N=lander.thrust_min_N, thrust_max_N=lander.thrust_max_N, cant_deg=lander.cant_deg,
        throttle_time_constant_s=lander.throttle_time_constant_s, misalignment_deg=lander.misalignment_deg,
        attitude_rate_max_deg_per_s=lander.attitude_rate_max_deg_per_s, heading_scene=heading_scene)


#: The handover estimate's attitude sigma (the approach gate's attitude knowledge).
HANDOVER_ATTITUDE_SIGMA_RAD = math.radians(0.2)


def handover_estimate(truth: "TruthState", initial_state, rng: np.random.Generator) -> dict:
    """The navigation state handed over at the approach gate: the truth plus errors of the scene's
    ``[initial_state] navigation_*_sigma`` (orbit determination before the descent), drawn in a
    fixed order (position, velocity, attitude)."""
    from .attitude import quat_multiply

    sp, sv = initial_state.navigation_position_sigma_m, initial_state.navigation_velocity_sigma_m_per_s
    sa = HANDOVER_ATTITUDE_SIGMA_RAD
    p0 = truth.position_m + rng.normal(size=3) * sp
    v0 = truth.velocity_m_per_s + rng.normal(size=3) * sv
    dtheta = rng.normal(size=3) * sa
    angle = float(np.linalg.norm(dtheta))
    dq = (np.concatenate([[math.cos(angle / 2)], (math.sin(angle / 2) / angle) * dtheta]) if angle > 0
          else np.array([1.0, 0.0, 0.0, 0.0]))
    return {"position_m": p0, "velocity_m_per_s": v0, "attitude_wxyz": quat_multiply(truth.attitude_wxyz, dq),
            "position_sigma_m": float(sp), "velocity_sigma_m_per_s": float(sv), "attitude_sigma_rad": float(sa)}


@dataclass(frozen=True)
class DynamicsParams:
    vehicle: VehicleParams
    gravity: GravityModel


@dataclass(frozen=True, eq=False)
class TruthState:
    """True lander state in the scene frame.

    ``attitude_wxyz`` is q_scene_body; ``angular_velocity_rad_per_s`` is the
    body rate relative to the scene frame in body axes; ``thrust_N`` is the
    magnitude the engine is actually producing (the throttle-lag state).
    """

    t_s: float
    position_m: np.ndarray
    velocity_m_per_s: np.ndarray
    attitude_wxyz: np.ndarray
    angular_velocity_rad_per_s: np.ndarray
    mass_kg: float
    thrust_N: float = 0.0

    def __post_init__(self) -> None:
        o = "TruthState"
        object.__setattr__(self, "t_s", _finite(o, "t_s", self.t_s))
        object.__setattr__(self, "mass_kg", _finite(o, "mass_kg", self.mass_kg))
        object.__setattr__(self, "thrust_N", _finite(o, "thrust_N", self.thrust_N))
        if self.mass_kg <= 0:
            raise ValueError(f"{o}.mass_kg must be > 0, got {self.mass_kg}")
        if self.thrust_N < 0:
            raise ValueError(f"{o}.thrust_N must be >= 0, got {self.thrust_N}")
        for name, n in (("position_m", 3), ("velocity_m_per_s", 3), ("attitude_wxyz", 4),
                        ("angular_velocity_rad_per_s", 3)):
            object.__setattr__(self, name, _vec(name, getattr(self, name), n, o))
        qn = math.sqrt(float(self.attitude_wxyz @ self.attitude_wxyz))
        if abs(qn - 1.0) > 1e-6:
            raise ValueError(f"{o}.attitude_wxyz must be a unit quaternion, got norm {qn}")

    @classmethod
    def upright(cls, t_s: float, position_m, velocity_m_per_s, mass_kg: float, thrust_N: float = 0.0,
                heading_scene=(1.0, 0.0, 0.0)) -> "TruthState":
        """A state with the thrust axis vertical and body +x toward the heading, not rotating."""
        q = attitude_from_axis_and_heading((0.0, 0.0, 1.0), heading_scene)
        return cls(t_s, position_m, velocity_m_per_s, q, np.zeros(3), mass_kg, thrust_N)


@dataclass(frozen=True, eq=False)
class ThrustCommand:
    """A thrust vector command in the scene frame.

    ``engine_on=None``: on iff the vector is non-zero. ``engine_on=False``
    with a non-zero vector points the thrust axis without firing.
    """

    thrust_scene_N: np.ndarray
    engine_on: bool | None = None


def T_scene_body(state: TruthState) -> np.ndarray:
    return pose_to_transform(state.position_m, state.attitude_wxyz)


def T_scene_sensor(state: TruthState, T_body_sensor) -> np.ndarray:
    """Pose of a sensor mounted at ``T_body_sensor`` on the true lander."""
    return T_scene_body(state) @ np.asarray(T_body_sensor, dtype=float)


def sensor_motion(state: TruthState, T_body_sensor) -> dict[str, np.ndarray]:
    """A mounted sensor's scene-frame velocity (v + R (w x r_mount)) and its angular rate in
    the sensor frame (R_body_sensor^T w), as a capture request carries them."""
    T_bs = np.asarray(T_body_sensor, dtype=float)
    w_body = np.asarray(state.angular_velocity_rad_per_s, dtype=float)
    R_sb = T_scene_body(state)[:3, :3]
    v = np.asarray(state.velocity_m_per_s, dtype=float) + R_sb @ np.cross(w_body, T_bs[:3, 3])
    return {"velocity_m_per_s": v, "angular_rate_rad_per_s": T_bs[:3, :3].T @ w_body}


# ---------------------------------------------------------------------------
# Pure pieces of the step


def engine_target_N(command_magnitude_N: float, engine_on: bool, vehicle: VehicleParams) -> float:
    """Throttle target: the command clamped to [min, max] (times the engine gain) when on, 0 when off."""
    if not engine_on:
        return 0.0
    return float(min(max(command_magnitude_N, vehicle.thrust_min_N), vehicle.thrust_max_N)) * vehicle.thrust_scale


def throttle_response_N(thrust0_N: float, target_N: float, time_constant_s: float, t_s) -> np.ndarray | float:
    """First-order lag: target + (T0 - target) exp(-t / tau); a step when tau = 0."""
    if time_constant_s <= 0.0:
        return target_N + 0.0 * np.asarray(t_s, dtype=float)
    return target_N + (thrust0_N - target_N) * np.exp(-np.asarray(t_s, dtype=float) / time_constant_s)


def attitude_rate_step_rad_per_s(
    attitude_wxyz, angular_velocity_rad_per_s, thrust_direction_scene, vehicle: VehicleParams, dt_s: float
) -> np.ndarray:
    """Body rate the ACS holds over the next step of ``dt_s``.

    The rate command is proportional to the attitude error (rotation vector,
    body axes) and limited by ``attitude_rate_max``, by the discrete
    braking curve (~ sqrt(2 a_max |e|)) when an acceleration limit is set, and by |e|/dt so a
    single step never overshoots. The change from the present rate is then
    limited to a_max dt. ``thrust_direction_scene=None`` holds the attitude.
    """
    if thrust_direction_scene is None:
        return attitude_rate_toward_rad_per_s(attitude_wxyz, angular_velocity_rad_per_s, None, vehicle, dt_s)
    q_des = attitude_from_axis_and_heading(thrust_direction_scene, vehicle.heading_scene)
    return attitude_rate_toward_rad_per_s(attitude_wxyz, angular_velocity_rad_per_s, q_des, vehicle, dt_s)


def attitude_rate_toward_rad_per_s(attitude_wxyz, angular_velocity_rad_per_s, attitude_target_wxyz,
                                   vehicle: VehicleParams, dt_s: float) -> np.ndarray:
    """Body rate the ACS holds over the next step toward the attitude ``attitude_target_wxyz``
    (q_scene_body; None holds the attitude), limited as :func:`attitude_rate_step_rad_per_s` says."""
    omega = np.asarray(angular_velocity_rad_per_s, dtype=float)
    q = np.asarray(attitude_wxyz, dtype=float)
    if attitude_target_wxyz is None:
        err = np.zeros(3)
    else:
        err = quat_to_rotvec(quat_multiply(quat_conjugate(q), np.asarray(attitude_target_wxyz, dtype=float)))
    angle = math.sqrt(float(err @ err))
    a_max = vehicle.attitude_accel_max_rad_per_s2
    rate = min(vehicle.attitude_rate_max_rad_per_s, vehicle.attitude_gain_per_s * angle, angle / dt_s)
    if math.isfinite(a_max):
        # Discrete braking curve: holding w for dt then shedding a_max dt per step
        # covers w^2 / (2 a) + w dt / 2, which must not exceed the error.
        half = 0.5 * a_max * dt_s
        rate = min(rate, math.sqrt(half * half + 2.0 * a_max * angle) - half)
    cmd = err * (rate / angle) if angle > 0.0 else np.zeros(3)
    return _rate_change_limited(omega, cmd, a_max, dt_s)


def body_rate_command_limited_rad_per_s(angular_velocity_rad_per_s, rate_command_body_rad_per_s,
                                        vehicle: VehicleParams, dt_s: float) -> np.ndarray:
    """Body rate the ACS holds over the next step for a commanded body rate (relative to the
    scene frame, body axes): the command capped at ``attitude_rate_max`` and reached within the
    acceleration limit."""
    omega = np.asarray(angular_velocity_rad_per_s, dtype=float)
    cmd = np.asarray(rate_command_body_rad_per_s, dtype=float).reshape(3)
    n = math.sqrt(float(cmd @ cmd))
    if n > vehicle.attitude_rate_max_rad_per_s:
        cmd = cmd * (vehicle.attitude_rate_max_rad_per_s / n)
    return _rate_change_limited(omega, cmd, vehicle.attitude_accel_max_rad_per_s2, dt_s)


def _rate_change_limited(omega: np.ndarray, cmd: np.ndarray, a_max: float, dt_s: float) -> np.ndarray:
    delta = cmd - omega
    if math.isfinite(a_max):
        dn = math.sqrt(float(delta @ delta))
        if dn > a_max * dt_s:
            delta *= a_max * dt_s / dn
    return omega + delta


def translational_derivative(position_m, velocity_m_per_s, mass_kg, thrust_scene_N, gravity: GravityModel,
                             mass_flow_per_thrust_kg_per_N_s: float):
    """(r_dot, v_dot, m_dot) of the point-mass model. Broadcasts over leading dims."""
    T = np.asarray(thrust_scene_N, dtype=float)
    m = np.asarray(mass_kg, dtype=float)
    v_dot = non_thrust_acceleration_m_per_s2(position_m, velocity_m_per_s, gravity) + T / m[..., None]
    m_dot = -mass_flow_per_thrust_kg_per_N_s * np.linalg.norm(T, axis=-1)
    return np.asarray(velocity_m_per_s, dtype=float), v_dot, m_dot


def translational_jacobian(position_m, velocity_m_per_s, mass_kg, thrust_scene_N, gravity: GravityModel,
                           mass_flow_per_thrust_kg_per_N_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of x_dot = f(x, T), x = [r, v, m] (7): (df/dx (7, 7), df/dT (7, 3)).

    The navigation filter's F matrix is the top-left 6x6 block.
    """
    r = np.asarray(position_m, dtype=float)
    T = np.asarray(thrust_scene_N, dtype=float)
    m = float(mass_kg)
    w = gravity.rotation_rate_scene_rad_per_s
    wx = gravity.skew_rotation_rate_per_s
    F = np.zeros((7, 7))
    F[0:3, 3:6] = np.eye(3)
    dadr = gravity_gradient_per_s2(r, gravity)
    if not gravity.is_flat:
        # -w x (w x d) = |w|^2 d - w (w . d)
        dadr = dadr + np.dot(w, w) * np.eye(3) - np.outer(w, w)
    F[3:6, 0:3] = dadr
    F[3:6, 3:6] = -2.0 * wx
    F[3:6, 6] = -T / m**2
    G = np.zeros((7, 3))
    G[3:6, :] = np.eye(3) / m
    tn = float(np.linalg.norm(T))
    if tn > 0:
        G[6, :] = -mass_flow_per_thrust_kg_per_N_s * T / tn
    return F, G


# ---------------------------------------------------------------------------
# The step


def rk4_step(state: TruthState, thrust_scene_N, dt_s: float, params: DynamicsParams,
             engine_on: bool | None = None, body_rate_rad_per_s=None) -> TruthState:
    """Advance the truth by ``dt_s`` under a scene-frame thrust command (see module doc).

    ``body_rate_rad_per_s``: the body rate the ACS holds over this step, when the caller has
    chosen it (an attitude or rate command); None points the thrust axis along the command.
    """
    if not dt_s > 0.0:
        raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
    vehicle, gravity = params.vehicle, params.gravity
    cmd = np.asarray(thrust_scene_N, dtype=float).reshape(3)
    mag = math.sqrt(float(cmd @ cmd))
    on = _engine_lit(state, mag, engine_on, vehicle)
    direction = cmd / mag if mag > 0.0 else None
    if body_rate_rad_per_s is None:
        omega = attitude_rate_step_rad_per_s(state.attitude_wxyz, state.angular_velocity_rad_per_s,
                                             direction, vehicle, dt_s)
    else:
        omega = np.asarray(body_rate_rad_per_s, dtype=float).reshape(3)

    tau = np.array([0.0, 0.5 * dt_s, dt_s])
    if on:
        thrust0, target = _throttle_step_N(state, mag, vehicle)
        mags = throttle_response_N(thrust0, target, vehicle.throttle_time_constant_s, tau)
    else:
        mags = np.zeros(3)
    q_tau = quat_integrate(state.attitude_wxyz, omega, tau)  # (3 stage times, 4)
    thrust_tau = mags[:, None] * quat_rotate(q_tau, vehicle.thrust_axis_body)  # (3 stage times, 3)

    k_flow = vehicle.mass_flow_per_thrust_kg_per_N_s
    r0, v0, m0 = state.position_m, state.velocity_m_per_s, state.mass_kg

    def f(r, v, m, i):
        a = non_thrust_acceleration_m_per_s2(r, v, gravity) + thrust_tau[i] / m
        return v, a, -k_flow * mags[i]

    h = dt_s
    k1 = f(r0, v0, m0, 0)
    k2 = f(r0 + 0.5 * h * k1[0], v0 + 0.5 * h * k1[1], m0 + 0.5 * h * k1[2], 1)
    k3 = f(r0 + 0.5 * h * k2[0], v0 + 0.5 * h * k2[1], m0 + 0.5 * h * k2[2], 1)
    k4 = f(r0 + h * k3[0], v0 + h * k3[1], m0 + h * k3[2], 2)
    r1 = r0 + (h / 6.0) * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
    v1 = v0 + (h / 6.0) * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
    m1 = m0 + (h / 6.0) * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])
    return TruthState(state.t_s + dt_s, r1, v1, q_tau[2], omega, m1, float(mags[2]))


def _engine_lit(state: TruthState, command_magnitude_N: float, engine_on: bool | None,
                vehicle: VehicleParams) -> bool:
    on = (command_magnitude_N > 0.0) if engine_on is None else bool(engine_on)
    return on and state.mass_kg > vehicle.dry_mass_kg  # an empty tank cannot fire


def _throttle_step_N(state: TruthState, command_magnitude_N: float, vehicle: VehicleParams) -> tuple[float, float]:
    """(thrust at the step's start, throttle target) of one step with the engine lit."""
    return (max(state.thrust_N, vehicle.thrust_min_N),  # relight at minimum throttle
            engine_target_N(command_magnitude_N, True, vehicle))


def mean_thrust_over_step_N(state: TruthState, thrust_scene_N, dt_s: float, vehicle: VehicleParams,
                            n_parts: int, engine_on: bool | None = None) -> np.ndarray:
    """(n_parts,) mean thrust magnitude over each equal part of the step :func:`rk4_step` takes.

    An accelerometer integrates: each of its samples is the mean specific force over its period
    (the delta-v it counted over the period), not the value at the period's end. Sampling the
    lagged thrust at the end of each 0.1 s step instead put (dt / 2) x (the change in thrust
    acceleration) into the navigation's velocity at every throttle change: 0.02-0.03 m/s at the
    terminal braking, five times the filter's velocity sigma. The mean of the first-order lag
    over [a, b] is closed form: target + (T0 - target) tau (exp(-a / tau) - exp(-b / tau)) / (b - a).
    """
    if not dt_s > 0.0:
        raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
    if int(n_parts) < 1:
        raise ValueError(f"n_parts must be >= 1, got {n_parts!r}")
    cmd = np.asarray(thrust_scene_N, dtype=float).reshape(3)
    mag = math.sqrt(float(cmd @ cmd))
    on = _engine_lit(state, mag, engine_on, vehicle)
    n = int(n_parts)
    if not on:
        return np.zeros(n)
    thrust0, target = _throttle_step_N(state, mag, vehicle)
    tc = vehicle.throttle_time_constant_s
    if tc <= 0.0:
        return np.full(n, target)
    edges = np.linspace(0.0, dt_s, n + 1)
    decay = np.exp(-edges / tc)
    return target + (thrust0 - target) * tc * (decay[:-1] - decay[1:]) / np.diff(edges)


class TruthDynamics:
    """Holds the truth state and steps it; a thin shell over :func:`rk4_step`."""

    def __init__(self, params: DynamicsParams, state: TruthState | None = None) -> None:
        self.params = params
        self._state = state

    @property
    def state(self) -> TruthState:
        if self._state is None:
            raise RuntimeError("TruthDynamics has no state: call reset(state) first")
        return self._state

    def reset(self, state: TruthState) -> TruthState:
        self._state = state
        return state

    def step(self, command, dt_s: float) -> TruthState:
        """``command``: a thrust vector (scene, N) or anything with ``thrust_scene_N``
        (and optionally ``engine_on``), e.g. :class:`ThrustCommand`."""
        if hasattr(command, "thrust_scene_N"):
            thrust, on = command.thrust_scene_N, getattr(command, "engine_on", None)
        else:
            thrust, on = command, None
        self._state = rk4_step(self.state, thrust, dt_s, self.params, engine_on=on)
        return self._state
