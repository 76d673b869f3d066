"""Rotation helpers of the navigation modules (the maths itself is in :mod:`scenes.rotations`).

Conventions (used everywhere in :mod:`gnc_client.flight.navigation`):

* Quaternions are Hamilton, scalar first (``w, x, y, z``), unit norm.
* ``attitude_wxyz`` is the body attitude in the scene frame: ``v_scene = R(q) @ v_body``.
* Attitude errors are *global* (scene-frame) rotation vectors: ``R_true = Exp(dtheta) @ R_est``.
  Global errors keep the landmark and position Jacobians free of the attitude itself
  (``d(R^T d)/d dtheta = R^T [d]x``) and match the scene frame in which landmarks live.
"""
from __future__ import annotations

import numpy as np

# the rotation maths' one home; re-exported for the navigation modules
from scenes.rotations import (  # noqa: F401
    matrix_to_quat,
    quat_to_matrix,
    skew,
    so3_exp,
    so3_log,
    so3_right_jacobian,
)


def transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from a rotation and a translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T
