"""Fuzzy safety / goodness engine: against scikit-fuzzy, monotonicity, rule-file validation, fusion."""
from __future__ import annotations

import numpy as np
import pytest
import skfuzzy as fuzz
from skfuzzy import control as ctrl

from gnc_client.flight.hazard.fuzzy import (DEFAULT_RULES_PATH, default_rules, evaluate, fuse_safety, load_rules,
                                     memberships)


def _universe(rb, hi=1.5):
    pts = [np.linspace(0.0, hi, 151)]
    for inp in rb.inputs:
        fin = inp.mf[np.isfinite(inp.mf)]
        pts.append(fin[fin <= hi])
    return np.unique(np.concatenate(pts))


def _sk_mf(universe, abcd, hi):
    a, b, c, d = (min(float(t), hi) for t in abcd)
    return fuzz.trapmf(universe, [a, b, c, d])


def _skfuzzy_system(rb, and_op, aggregation, hi=1.5):
    """The rule base rebuilt as a scikit-fuzzy control system with singleton outputs."""
    names = [f"in{i}" for i in range(len(rb.inputs))]
    ants = []
    for name, inp in zip(names, rb.inputs):
        u = _universe(rb, hi)
        a = ctrl.Antecedent(u, name)
        for lab, p in zip(inp.labels, inp.mf):
            a[lab] = _sk_mf(u, p, hi)
        ants.append(a)
    cen = rb.output.centres
    # Singletons as very narrow boxes (steep trapezoids): scikit-fuzzy clips the
    # piecewise-linear shape continuously, so a clipped box keeps an area
    # proportional to the rule weight and its centroid is the singleton's
    # weighted average (edge error ~ eps / delta = 1e-7).
    delta, eps = 1e-3, 1e-10
    ou = np.unique(np.concatenate([cen - delta - eps, cen - delta, cen + delta, cen + delta + eps,
                                   [cen.min() - 1, cen.max() + 1]]))
    out = ctrl.Consequent(ou, "out", defuzzify_method="centroid")
    for lab, c in zip(rb.output.labels, cen):
        out[lab] = (np.abs(ou - c) <= delta + 1e-12).astype(float)
    if aggregation == "sum":
        out.accumulation_method = np.add
    and_func = np.multiply if and_op == "product" else np.fmin
    rules = []
    for idx, o in np.ndenumerate(rb.table):
        ante = ants[0][rb.inputs[0].labels[idx[0]]]
        for k in range(1, len(idx)):
            ante = ante & ants[k][rb.inputs[k].labels[idx[k]]]
        rules.append(ctrl.Rule(ante, out[rb.output.labels[o]], and_func=and_func))
    return ctrl.ControlSystemSimulation(ctrl.ControlSystem(rules)), names


@pytest.mark.parametrize("engine", [{"and": "product", "aggregation": "sum"}, {"and": "min", "aggregation": "max"}])
@pytest.mark.parametrize("name,n", [("lidar", 60), ("camera", 40), ("goodness", 40)])
def test_crisp_outputs_match_scikit_fuzzy(engine, name, n):
    rs = load_rules(engine=engine)
    rb = rs.rulebases[name]
    sim, names = _skfuzzy_system(rb, engine["and"], engine["aggregation"])
    rng = np.random.default_rng(7)
    hi = {"lidar": 1.2, "camera": 1.2, "goodness": 1.0}[name]
    xs = rng.uniform(0.0, hi, size=(n, len(rb.inputs)))
    ours = evaluate(rb, *xs.T)
    theirs = []
    for row in xs:
        for nm, v in zip(names, row):
            sim.input[nm] = v
        sim.compute()
        theirs.append(sim.output["out"])
    np.testing.assert_allclose(ours, np.array(theirs), atol=1e-6, rtol=0)


def test_memberships_match_skfuzzy_interp_membership():
    rs = default_rules()
    rng = np.random.default_rng(3)
    x = rng.uniform(0, 1.4, 500)
    for inp in rs.inputs.values():
        u = np.unique(np.concatenate([np.linspace(0, 1.5, 301), inp.mf[np.isfinite(inp.mf) & (inp.mf <= 1.5)]]))
        ours = memberships(inp, x)
        for k, p in enumerate(inp.mf):
            ref = fuzz.interp_membership(u, _sk_mf(u, p, 1.5), x)
            np.testing.assert_allclose(ours[k], ref, atol=1e-9, err_msg=f"{inp.name}.{inp.labels[k]}")


@pytest.mark.parametrize("name", ["lidar", "camera", "thermal"])
def test_safety_is_monotone_random_pairs(name):
    """A worse feature (larger slope / roughness / rock density) never raises safety."""
    rb = default_rules().rulebases[name]
    rng = np.random.default_rng(11)
    x = rng.uniform(0, 1.3, (2, 100_000))
    base = evaluate(rb, *x)
    for i in range(2):
        y = x.copy()
        y[i] += rng.uniform(0, 0.4, x.shape[1])
        assert np.all(evaluate(rb, *y) <= base + 1e-12), f"{name}: input {i} raised safety"


def test_goodness_is_monotone_random_pairs():
    """Less safe, less reachable or less interesting never makes a site better (lower goodness)."""
    rb = default_rules().rulebases["goodness"]
    rng = np.random.default_rng(12)
    x = np.stack([rng.uniform(0, 1, 100_000), rng.uniform(0, 1.2, 100_000), rng.uniform(0, 1, 100_000)])
    base = evaluate(rb, *x)
    for i, sign in ((0, -1), (1, +1), (2, -1)):
        y = x.copy()
        y[i] = np.clip(y[i] + sign * rng.uniform(0, 0.4, x.shape[1]), 0, None)
        assert np.all(evaluate(rb, *y) >= base - 1e-12), f"goodness input {i} made sites better"


def test_min_max_engine_is_not_monotone():
    """Why the default is product/sum: min/max with the same tables breaks monotonicity (RULES.md)."""
    rb = load_rules(engine={"and": "min", "aggregation": "max"}).rulebases["lidar"]
    # Found by random search and kept: slope 0.62 -> 0.72 (worse), roughness 0.93.
    s_good = evaluate(rb, 0.62, 0.93)
    s_worse = evaluate(rb, 0.72, 0.93)
    assert s_worse > s_good + 0.05
    rb_default = default_rules().rulebases["lidar"]
    assert evaluate(rb_default, 0.72, 0.93) <= evaluate(rb_default, 0.62, 0.93)


def test_safety_extremes_and_output_range():
    rs = default_rules()
    lid = rs.rulebases["lidar"]
    assert evaluate(lid, 0.0, 0.0) == pytest.approx(0.95)
    assert evaluate(lid, 1.0, 0.0) == pytest.approx(0.1)   # at the tip-over slope: poor
    assert evaluate(lid, 0.0, 1.0) == pytest.approx(0.1)   # roughness = clearance: poor
    g = rs.rulebases["goodness"]
    assert evaluate(g, 1.0, 0.0, 1.0) == pytest.approx(0.0)
    assert evaluate(g, 0.0, 0.0, 1.0) == pytest.approx(8.0)
    assert evaluate(g, 1.0, 1.2, 1.0) == pytest.approx(8.0)
    assert np.isnan(evaluate(lid, np.nan, 0.1))


def test_rules_file_errors_name_the_field(tmp_path):
    text = DEFAULT_RULES_PATH.read_text()
    bad = tmp_path / "bad.toml"
    f_row = '["H", "H", "L", "P"],  # F '
    assert f_row in text, "the test edits the lidar table's F row"
    bad.write_text(text.replace(f_row, '["H", "H", "Q", "P"],  # F '))
    with pytest.raises(ValueError, match=r"rulebases\.lidar\.table\[1, 2\] = 'Q'"):
        load_rules(bad)
    bad.write_text(text.replace("[0.25, 0.45, 0.5, 0.78], [0.67", "[0.45, 0.25, 0.5, 0.78], [0.67", 1))
    with pytest.raises(ValueError, match=r"inputs\.slope\.mf\[1\].*a <= b <= c <= d"):
        load_rules(bad)
    bad.write_text(text.replace('and = "product"', 'and = "lukasiewicz"'))
    with pytest.raises(ValueError, match=r"engine\.and"):
        load_rules(bad)


def test_fusion_is_conservative_and_skips_invalid_sensors():
    s_l = np.array([0.9, 0.9, 0.2, np.nan])
    s_c = np.array([0.5, np.nan, 0.9, np.nan])
    v_l = np.array([True, True, True, False])
    v_c = np.array([True, False, True, False])
    fused, valid = fuse_safety([s_l, s_c], [v_l, v_c])
    np.testing.assert_allclose(fused[:3], [0.5, 0.9, 0.2])
    assert valid.tolist() == [True, True, True, False] and np.isnan(fused[3])
    # Half confidence in the camera: its 0.5 counts as 1 - 0.5 * 0.5 = 0.75.
    fused, _ = fuse_safety([s_l, s_c], [v_l, v_c], [1.0, 0.5])
    assert fused[0] == pytest.approx(0.75)
