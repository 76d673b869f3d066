"""Quaternion kinematics for the lander (wxyz, Hamilton, q_scene_body).

The rotation maths (the algebra, rotation vectors, the kinematic equation
``q_dot = 1/2 q (x) [0, omega_body]`` with its Jacobians and its exact integration for a
constant body rate) lives once, in :mod:`scenes.rotations`, and is re-exported here so GN&C
code has one import. This module adds the "thrust axis + heading" attitude the controller
aims for.

``q`` rotates body vectors into the scene frame: ``v_scene = R(q) v_body``.
``omega_body`` is the body's angular velocity relative to the scene frame,
in body axes. Everything broadcasts over leading dimensions.
"""
from __future__ import annotations

import numpy as np

from scenes.rotations import (  # noqa: F401  (re-exported: the rotation maths' one home)
    cross3,
    matrix_to_quat,
    quat_conjugate,
    quat_derivative,
    quat_derivative_jacobians,
    quat_from_rotvec,
    quat_integrate,
    quat_multiply,
    quat_normalize,
    quat_rotate,
    quat_to_matrix,
    quat_to_rotvec,
)

__all__ = [
    "attitude_from_axis_and_heading",
    "cross3",
    "matrix_to_quat",
    "quat_conjugate",
    "quat_derivative",
    "quat_derivative_jacobians",
    "quat_from_rotvec",
    "quat_integrate",
    "quat_multiply",
    "quat_normalize",
    "quat_rotate",
    "quat_to_matrix",
    "quat_to_rotvec",
]


def attitude_from_axis_and_heading(
    thrust_axis_scene, heading_scene=(1.0, 0.0, 0.0), fallback_heading_scene=(0.0, 1.0, 0.0)
) -> np.ndarray:
    """q_scene_body with body +z along ``thrust_axis_scene`` and body +x toward the heading.

    The heading (default scene +x, east) is projected onto the plane normal to
    the thrust axis, so that the cameras keep a fixed sense of "forward"
    while the lander tilts. When the axis is (nearly) parallel to the heading
    the fallback heading is used instead.
    """
    z = np.asarray(thrust_axis_scene, dtype=float)
    nz = np.linalg.norm(z)
    if not np.isfinite(nz) or nz == 0.0:
        raise ValueError(f"thrust_axis_scene must be a finite non-zero vector, got {z!r}")
    z = z / nz
    x = None
    for h in (heading_scene, fallback_heading_scene):
        h = np.asarray(h, dtype=float)
        xp = h - np.dot(h, z) * z
        n = np.linalg.norm(xp)
        if n > 1e-6 * max(np.linalg.norm(h), 1e-300):
            x = xp / n
            break
    if x is None:
        raise ValueError(
            f"heading_scene {heading_scene!r} and fallback_heading_scene {fallback_heading_scene!r} "
            f"are both parallel to the thrust axis {z!r}"
        )
    y = cross3(z, x)
    return matrix_to_quat(np.column_stack([x, y, z]))
