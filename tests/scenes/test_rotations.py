"""The rotation maths has one home (scenes/rotations.py), checked against scipy's Rotation."""
from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

import gnc_client.attitude as attitude
import gnc_client.flight.navigation.geometry as geometry
import scenes.frames as frames
import scenes.rotations as R

ROOT = Path(__file__).resolve().parents[2]
ROTATION_FUNCTIONS = {"quat_multiply", "quat_conjugate", "quat_normalize", "quat_to_matrix", "matrix_to_quat",
                      "quat_rotate", "quat_from_rotvec", "quat_to_rotvec", "quat_integrate", "axis_angle_to_quat",
                      "skew", "so3_exp", "so3_log", "so3_right_jacobian", "cross3"}


def test_every_module_uses_the_one_implementation():
    for module in (frames, attitude, geometry):
        for name in ROTATION_FUNCTIONS & set(dir(module)):
            assert getattr(module, name) is getattr(R, name), (module.__name__, name)


def test_no_other_module_defines_a_rotation_function():
    defined = []
    for path in list((ROOT / "gnc_client").rglob("*.py")) + list((ROOT / "scenes").rglob("*.py")) + \
            list((ROOT / "sensor_server").rglob("*.py")):
        if path.name == "rotations.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef) and node.name in ROTATION_FUNCTIONS:
                defined.append((str(path.relative_to(ROOT)), node.name))
    assert not defined, defined


def _scipy_wxyz(rot: Rotation) -> np.ndarray:
    x, y, z, w = rot.as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def test_quaternions_and_so3_agree_with_scipy():
    rng = np.random.default_rng(7)
    for rotvec in rng.normal(size=(50, 3)) * np.array([[0.1], [1.0], [3.0], [1e-6], [2.5]]).repeat(10, 0):
        rot = Rotation.from_rotvec(rotvec)
        q = _scipy_wxyz(rot)
        np.testing.assert_allclose(R.quat_to_matrix(q), rot.as_matrix(), atol=1e-14)
        np.testing.assert_allclose(R.matrix_to_quat(rot.as_matrix()), q, atol=1e-14)
        np.testing.assert_allclose(R.so3_exp(rotvec), rot.as_matrix(), atol=1e-13)
        np.testing.assert_allclose(R.quat_from_rotvec(rotvec) * np.sign(R.quat_from_rotvec(rotvec)[0] or 1.0), q,
                                   atol=1e-14)
        if np.linalg.norm(rotvec) < np.pi - 1e-3:
            np.testing.assert_allclose(R.so3_log(rot.as_matrix()), rotvec, atol=1e-9)
            np.testing.assert_allclose(R.quat_to_rotvec(q), rotvec, atol=1e-12)
        other = Rotation.from_rotvec(rng.normal(size=3))
        np.testing.assert_allclose(R.quat_to_matrix(R.quat_multiply(q, _scipy_wxyz(other))),
                                   (rot * other).as_matrix(), atol=1e-13)
        v = rng.normal(size=3)
        np.testing.assert_allclose(R.quat_rotate(q, v), rot.apply(v), atol=1e-13)
    # broadcasting: a stack of quaternions gives the stack of matrices
    rots = Rotation.from_rotvec(rng.normal(size=(5, 3)))
    qs = np.array([_scipy_wxyz(r) for r in rots])
    np.testing.assert_allclose(R.quat_to_matrix(qs), rots.as_matrix(), atol=1e-14)
