"""Pseudo-landmarks (the DEM-fix bias, the anchored site) are named by typed keys, never by number."""
from __future__ import annotations

import ast
from pathlib import Path

import numpy as np

from gnc_client.flight.navigation import ekf_slam as E
from gnc_client.flight.navigation import keys as K
from gnc_client.flight.navigation.keys import PseudoLandmark

ROOT = Path(__file__).resolve().parents[4]
NAV_DIR = ROOT / "gnc_client" / "flight" / "navigation"
SOURCES = sorted(NAV_DIR.glob("*.py")) + [ROOT / "gnc_client" / "flight" / "nav_block.py"]
OLD_NAMES = {"DEM_BIAS_ID", "SITE_ID"}


def _int_literals(tree: ast.AST):
    """(value, line) of every integer literal, with a unary minus folded in."""
    folded = set()
    for node in ast.walk(tree):
        if (isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd))
                and isinstance(node.operand, ast.Constant) and type(node.operand.value) is int):
            folded.add(id(node.operand))
            v = node.operand.value
            yield (-v if isinstance(node.op, ast.USub) else v), node.lineno
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and type(node.value) is int and id(node) not in folded:
            yield node.value, node.lineno


def _enum_definition_lines(tree: ast.AST) -> set[int]:
    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef) and node.name == "PseudoLandmark":
            return set(range(node.lineno, node.end_lineno + 1))
    return set()


def test_sources_are_found():
    names = {p.name for p in SOURCES}
    assert {"fusion.py", "ekf_slam.py", "keys.py", "nav_block.py"} <= names, names


def test_no_bare_pseudo_landmark_integer_in_the_navigation_code():
    values = {int(k) for k in PseudoLandmark}
    offenders = []
    for path in SOURCES:
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        allowed = _enum_definition_lines(tree) if path.name == "keys.py" else set()
        for value, line in _int_literals(tree):
            if value in values and line not in allowed:
                offenders.append(f"{path.name}:{line}: {value}")
        for node in ast.walk(tree):
            if isinstance(node, ast.Name) and node.id in OLD_NAMES:
                offenders.append(f"{path.name}:{node.lineno}: {node.id}")
    assert not offenders, offenders


def test_the_enum_is_defined_once_with_its_values_in_keys():
    tree = ast.parse((NAV_DIR / "keys.py").read_text(encoding="utf-8"))
    lines = _enum_definition_lines(tree)
    assert lines, "keys.py defines PseudoLandmark"
    inside = [v for v, line in _int_literals(tree) if line in lines]
    assert sorted(inside) == sorted(int(k) for k in PseudoLandmark)


def test_pseudo_landmark_keys_never_collide_with_track_ids():
    # every sensor ledger hands out ids from a positive base (fusion: (i + 1) * 1e9)
    assert all(int(k) < 0 for k in PseudoLandmark)
    assert len({int(k) for k in PseudoLandmark}) == len(PseudoLandmark)


def test_the_state_says_which_slots_are_pseudo_landmarks():
    st = E.initial_state(0.0, [0.0, 0.0, 100.0], np.zeros(3), [1.0, 0.0, 0.0, 0.0])
    assert st.pseudo_landmark_mask.shape == (0,)
    ids = [1_000_000_001, PseudoLandmark.SITE, 1_000_000_002, PseudoLandmark.DEM_BIAS]
    k = len(ids)
    st = E.add_landmarks(st, ids, np.arange(3 * k, dtype=float).reshape(k, 3), np.zeros((k, 3, E.ROBOT_DIM)),
                         np.broadcast_to(np.eye(3), (k, 3, 3)), np.broadcast_to(np.eye(3), (k, 3, 3)))
    np.testing.assert_array_equal(st.pseudo_landmark_mask, [False, True, False, True])
    np.testing.assert_array_equal(K.is_pseudo_landmark(st.landmark_ids), st.pseudo_landmark_mask)
    assert st.slot_of(PseudoLandmark.SITE) == 1 and st.slot_of(PseudoLandmark.DEM_BIAS) == 3
    assert st.has(PseudoLandmark.SITE) and not st.has(12345)
    assert st.slot_of(12345) == -1
    st2 = E.remove_landmarks(st, [PseudoLandmark.SITE])
    assert not st2.has(PseudoLandmark.SITE) and st2.slot_of(PseudoLandmark.DEM_BIAS) == 2
