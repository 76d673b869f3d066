"""Every reference frame in tigerstripe, and the few transforms between them.

Naming: ``T_a_b`` is a 4x4 homogeneous transform that maps coordinates in
frame *b* into frame *a*, so ``p_a = T_a_b @ p_b``; ``R_a_b`` is its 3x3
rotation. Quaternions are scalar-first ``wxyz`` and rotate *b* vectors into
*a* (``q_scene_body`` rotates body vectors into the scene frame).

Frames
------
body-fixed (``bf``)
    Planetocentric, rotating with the body. Origin at the centre of mass,
    z along the spin axis (north), x through longitude 0. Metres.
scene
    Local East-North-Up at the site: origin on the mean sphere at the
    scene's planetocentric latitude/longitude, x east, y north, z up along
    the local radial. Metres. It rotates with the body, so dynamics in it
    carry Coriolis and centrifugal terms. All terrain, poses and targets live
    here.
lander body (``body``)
    Origin at the lander's centre of mass. +z is the thrust axis (pointing up
    when the lander hovers), +x is "forward" (the heading reference), +y
    completes a right-handed triad.
sensor optical (``optical`` / ``sensor``)
    The OpenCV pinhole convention: x right in the image, y down, z along the
    boresight. Pixel (u, v) = (fx x/z + cx, fy y/z + cy). The wire protocol
    always carries sensor poses in this convention.
OpenGL camera (``gl``)
    What a GL view matrix expects: x right, y up, z *backwards* (the camera
    looks down -z). It differs from the optical frame by a 180 deg turn about
    x: see :func:`R_gl_optical`, the only place this flip is written.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .bodies import Body

# Quaternions and SO(3): written once, in scenes/rotations.py (re-exported here with the frames)
from .rotations import (  # noqa: E402,F401
    axis_angle_to_quat,
    matrix_to_quat,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
)


# ---------------------------------------------------------------------------
# Homogeneous transforms


def make_transform(R_a_b, t_a_m) -> np.ndarray:
    """T_a_b from the rotation R_a_b and the origin of b expressed in a."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R_a_b, dtype=float)
    T[:3, 3] = np.asarray(t_a_m, dtype=float)
    return T


def pose_to_transform(position_m, attitude_wxyz) -> np.ndarray:
    """T_scene_x from a pose (position of x in the scene, q_scene_x)."""
    return make_transform(quat_to_matrix(attitude_wxyz), position_m)


def transform_to_pose(T_a_b) -> tuple[np.ndarray, np.ndarray]:
    T = np.asarray(T_a_b, dtype=float)
    return T[:3, 3].copy(), matrix_to_quat(T[:3, :3])


def invert_transform(T_a_b) -> np.ndarray:
    """T_b_a, using the orthonormality of the rotation."""
    T = np.asarray(T_a_b, dtype=float)
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def transform_points(T_a_b, points_b) -> np.ndarray:
    """Apply T_a_b to an (N, 3) array of points in frame b."""
    T = np.asarray(T_a_b, dtype=float)
    p = np.asarray(points_b, dtype=float)
    return p @ T[:3, :3].T + T[:3, 3]


# ---------------------------------------------------------------------------
# The OpenGL / OpenCV flip: written once, here.


def R_gl_optical() -> np.ndarray:
    """Rotation taking optical-frame (OpenCV) vectors into the GL camera frame.

    OpenCV: x right, y down, z forward. OpenGL: x right, y up, z backward.
    The two differ by a half-turn about x, so the matrix is diag(1, -1, -1)
    (its own inverse).
    """
    return np.diag([1.0, -1.0, -1.0])


def gl_view_matrix(T_scene_optical) -> np.ndarray:
    """The GL view matrix (scene -> GL camera) for a sensor pose in OpenCV form."""
    T_gl_optical = make_transform(R_gl_optical(), np.zeros(3))
    return T_gl_optical @ invert_transform(T_scene_optical)


# ---------------------------------------------------------------------------
# Sensor mounts


def R_body_optical(boresight_tilt_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """Rotation from a sensor's optical frame into the lander body frame.

    With zero tilt the sensor looks along body -z (straight down when the
    lander hovers), image x along body +x and image y along body -y, so the
    top of the image is body +y. ``boresight_tilt_deg`` turns the boresight
    from nadir toward body +x (forward-looking); ``roll_deg`` turns the image
    about its own boresight.
    """
    nadir = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    tilt = math.radians(boresight_tilt_deg)
    # A turn about body -y carries the nadir boresight (-z) toward +x.
    c, s = math.cos(tilt), math.sin(tilt)
    R_tilt = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])
    roll = math.radians(roll_deg)
    cr, sr = math.cos(roll), math.sin(roll)
    R_roll = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    return R_tilt @ nadir @ R_roll


def T_body_sensor(mount_position_m, boresight_tilt_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    return make_transform(R_body_optical(boresight_tilt_deg, roll_deg), mount_position_m)


# ---------------------------------------------------------------------------
# The site on the body


def enu_axes_in_body_fixed(latitude_rad: float, longitude_rad: float) -> np.ndarray:
    """R_bf_scene: columns are east, north, up expressed in the body-fixed frame."""
    sl, cl = math.sin(latitude_rad), math.cos(latitude_rad)
    so, co = math.sin(longitude_rad), math.cos(longitude_rad)
    east = [-so, co, 0.0]
    north = [-sl * co, -sl * so, cl]
    up = [cl * co, cl * so, sl]
    return np.array([east, north, up]).T


@dataclass(frozen=True)
class SiteFrame:
    """The scene frame pinned to a point of a body.

    ``latitude_deg``/``longitude_deg`` are planetocentric (east-positive
    longitude) and locate the scene origin on the mean sphere.
    """

    body: Body
    latitude_deg: float
    longitude_deg: float

    @property
    def R_bf_scene(self) -> np.ndarray:
        return enu_axes_in_body_fixed(math.radians(self.latitude_deg), math.radians(self.longitude_deg))

    @property
    def origin_bf_m(self) -> np.ndarray:
        return self.R_bf_scene[:, 2] * self.body.mean_radius_m

    @property
    def T_bf_scene(self) -> np.ndarray:
        return make_transform(self.R_bf_scene, self.origin_bf_m)

    @property
    def centre_of_body_scene_m(self) -> np.ndarray:
        """The body's centre of mass in the scene frame: straight down by R."""
        return np.array([0.0, 0.0, -self.body.mean_radius_m])

    @property
    def rotation_rate_scene_rad_per_s(self) -> np.ndarray:
        """The body's spin vector in scene axes: omega (0, cos lat, sin lat)."""
        lat = math.radians(self.latitude_deg)
        return self.body.rotation_rate_rad_per_s * np.array([0.0, math.cos(lat), math.sin(lat)])

    def scene_to_body_fixed_m(self, position_scene_m) -> np.ndarray:
        return transform_points(self.T_bf_scene, np.atleast_2d(position_scene_m))

    def gravity_scene_m_per_s2(self, position_scene_m) -> np.ndarray:
        """Inverse-square gravitational acceleration (no centrifugal term)."""
        r = np.atleast_2d(np.asarray(position_scene_m, dtype=float)) - self.centre_of_body_scene_m
        d = np.linalg.norm(r, axis=-1, keepdims=True)
        return -self.body.gm_m3_per_s2 * r / d**3


def sun_direction_scene(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector toward the sun in the scene (ENU) frame.

    Azimuth is measured from north, clockwise toward east; elevation above
    the local horizon (negative when the sun is below it).
    """
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])
