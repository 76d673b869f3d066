"""Fuzzy rule engine for safety, science and goodness; the rules are data (rules.toml).

Semantics (after Howard & Seraji 2004; Serrano & Seraji 2007): fuzzification
by trapezoid membership functions, a fuzzy AND over each rule's antecedents,
aggregation of the rules that share a consequent, and defuzzification by the
weighted average of the output singleton centres.  The AND and the
aggregation are chosen in rules.toml (``[engine]``):

* ``and = "product"``, ``aggregation = "sum"`` (default): the crisp output is
  then the multilinear interpolation of the rule table's singleton centres in
  the normalised membership grades, so a monotone table gives a monotone
  output, always.
* ``and = "min"``, ``aggregation = "max"`` (the domain-facts proposal): kept
  for comparison.  It is *not* monotone: on random pairs a worse slope raises
  lidar safety by up to ~0.05 (see RULES.md and the tests), because max
  aggregation discards the extra weight of several rules agreeing.

Every map is evaluated at once: memberships are (labels, *map) arrays and the
rule strengths one broadcast over (labels_1, ..., labels_k, *map).
"""
from __future__ import annotations

import functools
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

DEFAULT_RULES_PATH = Path(__file__).with_name("rules.toml")


@dataclass(frozen=True)
class FuzzyInput:
    name: str
    labels: tuple[str, ...]
    mf: np.ndarray            # (n_labels, 4) trapezoids [a, b, c, d]
    normalised: bool


@dataclass(frozen=True)
class FuzzyOutput:
    name: str
    labels: tuple[str, ...]
    centres: np.ndarray       # (n_labels,)


@dataclass(frozen=True)
class RuleBase:
    name: str
    inputs: tuple[FuzzyInput, ...]
    output: FuzzyOutput
    table: np.ndarray         # int, shape (n_labels of each input), index into output labels
    and_op: str = "product"   # "product" or "min"
    aggregation: str = "sum"  # "sum" or "max"

    @property
    def n_rules(self) -> int:
        return int(self.table.size)


@dataclass(frozen=True)
class RuleSet:
    inputs: Mapping[str, FuzzyInput]
    outputs: Mapping[str, FuzzyOutput]
    rulebases: Mapping[str, RuleBase]
    source: str


def trapezoid(x: np.ndarray, abcd) -> np.ndarray:
    """Trapezoid membership; shoulders where a == b or c == d; ``inf`` is an open right end.

    One ``np.interp`` pass through the corner points (the function is piecewise
    linear).  At a vertical edge the plateau side wins (``x == a == b`` and
    ``x == c == d`` are 1).  NaN in gives NaN out.
    """
    a, b, c, d = (float(t) for t in abcd)
    x = np.asarray(x, dtype=np.float64)
    xp = [b] if a == b else [a, b]
    fp = [1.0] if a == b else [0.0, 1.0]
    right = 0.0
    if math.isinf(c):
        right = 1.0
    else:
        if c > b:
            xp.append(c)
            fp.append(1.0)
        if d > c:
            xp.append(d)
            fp.append(0.0)
    return np.interp(x, xp, fp, left=0.0, right=right)


def memberships(inp: FuzzyInput, x: np.ndarray) -> np.ndarray:
    """(n_labels, *x.shape) membership grades; inputs below 0 are clipped to 0."""
    x = np.maximum(np.asarray(x, dtype=np.float64), 0.0)
    return np.stack([trapezoid(x, p) for p in inp.mf])


def evaluate(rb: RuleBase, *xs: np.ndarray, return_weights: bool = False):
    """Crisp output of ``rb`` for inputs ``xs`` (broadcast together); NaN in, NaN out."""
    if len(xs) != len(rb.inputs):
        raise ValueError(f"rule base {rb.name!r} takes {len(rb.inputs)} inputs, got {len(xs)}")
    xs = np.broadcast_arrays(*[np.asarray(x, dtype=np.float64) for x in xs])
    if xs[0].shape == ():  # scalars: evaluate as one-element maps
        out = evaluate(rb, *[x.reshape(1) for x in xs], return_weights=return_weights)
        return (out[0][0], out[1][:, 0]) if return_weights else out[0]
    shape = xs[0].shape
    k = len(xs)
    if rb.and_op == "product" and rb.aggregation == "sum" and not return_weights:
        # Separable form: sum_r prod_i mu_i c_r / sum_r prod_i mu_i is the table of
        # centres contracted with each input's normalised grades in turn.
        mus = [memberships(inp, x) for inp, x in zip(rb.inputs, xs)]
        # Loops run over labels (<= a handful), never over cells; no BLAS call
        # (a threaded BLAS on (labels x cells) shapes is slow on a busy machine).
        # Contract the table of centres with one input's grades at a time, last
        # input first, into preallocated buffers (in-place: fresh map-sized
        # temporaries page-fault).  Loops run over labels, never over cells; no
        # BLAS call (threaded BLAS on (labels x cells) shapes stalls on a busy box).
        C = rb.output.centres[rb.table].reshape(-1, rb.table.shape[-1])   # (rest, n_k)
        mu = mus[-1]
        T = np.empty((C.shape[0],) + shape)
        tmp = np.empty(shape)
        for r in range(C.shape[0]):
            np.multiply(mu[0], C[r, 0], out=T[r])
            for l in range(1, C.shape[1]):
                np.multiply(mu[l], C[r, l], out=tmp)
                T[r] += tmp
        T = T.reshape(rb.table.shape[:-1] + shape)
        for i in range(k - 2, -1, -1):                                    # then the others
            mu = mus[i]
            lead = T.shape[:i]
            acc = np.multiply(T[(slice(None),) * i + (0,)], mu[0])
            buf = np.empty_like(acc)
            for l in range(1, mu.shape[0]):
                np.multiply(T[(slice(None),) * i + (l,)], mu[l], out=buf)
                acc += buf
            T = acc.reshape(lead + shape)
        den = None
        for mu in mus:
            sm = mu[0].copy()
            for l in range(1, mu.shape[0]):
                sm += mu[l]
            den = sm if den is None else np.multiply(den, sm, out=den)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(den > 0, T / np.where(den > 0, den, 1.0), np.nan)
    strength = None
    for i, (inp, x) in enumerate(zip(rb.inputs, xs)):
        mu = memberships(inp, x)
        mu = mu.reshape((1,) * i + (mu.shape[0],) + (1,) * (k - i - 1) + shape)
        if strength is None:
            strength = mu
        elif rb.and_op == "min":
            strength = np.minimum(strength, mu)
        else:
            strength = strength * mu
    strength = strength.reshape((rb.n_rules,) + shape)
    flat_table = rb.table.reshape(-1)
    n_out = rb.output.centres.size
    W = np.zeros((n_out,) + shape)
    for o in range(n_out):  # loop over output labels (<= 9), vectorised over rules and cells
        sel = flat_table == o
        if sel.any():
            W[o] = strength[sel].max(axis=0) if rb.aggregation == "max" else strength[sel].sum(axis=0)
    wsum = W.sum(axis=0)
    num = np.tensordot(rb.output.centres, W, axes=(0, 0))
    with np.errstate(invalid="ignore", divide="ignore"):
        crisp = np.where(wsum > 0, num / np.where(wsum > 0, wsum, 1.0), np.nan)
    nan_in = np.zeros(shape, dtype=bool)
    for x in xs:
        nan_in |= np.isnan(x)
    crisp = np.where(nan_in, np.nan, crisp)
    return (crisp, W) if return_weights else crisp


# --------------------------------------------------------------------------- loading
def _float(v, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{where}: expected a number, got {v!r}")
    return float(v)


def parse_rules(doc: dict, source: str = "<dict>") -> RuleSet:
    """Validate a rules document (as from tomllib) into a :class:`RuleSet`."""
    def need(d, key, where):
        if key not in d:
            raise ValueError(f"{source}: {where}: missing key {key!r}")
        return d[key]

    inputs: dict[str, FuzzyInput] = {}
    for name, spec in need(doc, "inputs", "top level").items():
        where = f"inputs.{name}"
        labels = tuple(need(spec, "labels", where))
        mf = need(spec, "mf", where)
        if len(mf) != len(labels):
            raise ValueError(f"{source}: {where}.mf has {len(mf)} functions for {len(labels)} labels")
        arr = np.array([[_float(v, f"{source}: {where}.mf[{i}]") for v in row] for i, row in enumerate(mf)])
        if arr.shape[1:] != (4,):
            raise ValueError(f"{source}: {where}.mf: each function needs 4 breakpoints [a, b, c, d], got {mf!r}")
        for i, (a, b, c, d) in enumerate(arr):
            if not (a <= b <= c <= d):
                raise ValueError(f"{source}: {where}.mf[{i}] = {list(arr[i])}: breakpoints must satisfy a <= b <= c <= d")
        inputs[name] = FuzzyInput(name, labels, arr, bool(spec.get("normalised", False)))

    outputs: dict[str, FuzzyOutput] = {}
    for name, spec in need(doc, "outputs", "top level").items():
        where = f"outputs.{name}"
        labels = tuple(need(spec, "labels", where))
        centres = np.array([_float(v, f"{source}: {where}.centres") for v in need(spec, "centres", where)])
        if centres.size != len(labels):
            raise ValueError(f"{source}: {where}: {centres.size} centres for {len(labels)} labels")
        outputs[name] = FuzzyOutput(name, labels, centres)

    engine = doc.get("engine", {})
    and_op = engine.get("and", "product")
    aggregation = engine.get("aggregation", "sum")
    if and_op not in ("product", "min"):
        raise ValueError(f"{source}: engine.and must be 'product' or 'min', got {and_op!r}")
    if aggregation not in ("sum", "max"):
        raise ValueError(f"{source}: engine.aggregation must be 'sum' or 'max', got {aggregation!r}")

    rulebases: dict[str, RuleBase] = {}
    for name, spec in need(doc, "rulebases", "top level").items():
        where = f"rulebases.{name}"
        in_names = need(spec, "inputs", where)
        ins = []
        for n in in_names:
            if n not in inputs:
                raise ValueError(f"{source}: {where}.inputs names unknown input {n!r}")
            ins.append(inputs[n])
        out_name = need(spec, "output", where)
        if out_name not in outputs:
            raise ValueError(f"{source}: {where}.output names unknown output {out_name!r}")
        out = outputs[out_name]
        raw = np.array(need(spec, "table", where), dtype=object)
        want = tuple(len(i.labels) for i in ins)
        if raw.shape != want:
            raise ValueError(f"{source}: {where}.table has shape {raw.shape}, inputs {list(in_names)} need {want}")
        lookup = {lab: k for k, lab in enumerate(out.labels)}
        table = np.empty(want, dtype=np.int64)
        for idx, lab in np.ndenumerate(raw):
            if lab not in lookup:
                raise ValueError(f"{source}: {where}.table{list(idx)} = {lab!r} is not a label of output {out_name!r} {list(out.labels)}")
            table[idx] = lookup[lab]
        rulebases[name] = RuleBase(name, tuple(ins), out, table, and_op, aggregation)
    return RuleSet(inputs, outputs, rulebases, source)


def load_rules(path: str | Path | None = None, *, engine: Mapping[str, str] | None = None) -> RuleSet:
    """Load and validate a rules file (default: the packaged rules.toml).

    ``engine`` overrides the file's ``[engine]`` table, e.g.
    ``{"and": "min", "aggregation": "max"}``.
    """
    p = Path(path) if path is not None else DEFAULT_RULES_PATH
    try:
        with open(p, "rb") as fh:
            doc = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{p}: not valid TOML: {exc}") from exc
    if engine is not None:
        doc["engine"] = {**doc.get("engine", {}), **dict(engine)}
    rs = parse_rules(doc, str(p))
    for req in ("lidar", "camera", "thermal", "science", "goodness"):
        if req not in rs.rulebases:
            raise ValueError(f"{p}: rulebases.{req} is required by gnc_client.flight.hazard")
    return rs


@functools.lru_cache(maxsize=1)
def default_rules() -> RuleSet:
    return load_rules(None)


# --------------------------------------------------------------------------- fusion
def fuse_safety(safeties: list[np.ndarray], valids: list[np.ndarray],
                confidences: list[float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Conservative fusion of per-sensor safety maps: a confidence-weighted fuzzy AND.

    ``s = min over sensors valid at the cell of (1 - w_k (1 - s_k))`` with
    ``w_k`` in [0, 1] the confidence of sensor k (1 = full say, 0 = ignored).
    A sensor that did not see a cell is skipped there, so one failed sensor
    does not blank the map (the paper's reason for several sensors); a cell
    seen by none is NaN / invalid.
    """
    if len(safeties) != len(valids):
        raise ValueError("fuse_safety: one valid mask per safety map is required")
    if confidences is None:
        confidences = [1.0] * len(safeties)
    if not safeties:
        raise ValueError("fuse_safety: no sensor maps given")
    shape = np.shape(safeties[0])
    fused = np.full(shape, np.inf)
    any_valid = np.zeros(shape, dtype=bool)
    for s, v, w in zip(safeties, valids, confidences):
        if not (0.0 <= w <= 1.0):
            raise ValueError(f"fuse_safety: confidence must be in [0, 1], got {w!r}")
        v = np.asarray(v, dtype=bool) & np.isfinite(s)
        term = 1.0 - w * (1.0 - np.where(v, s, 1.0))
        fused = np.where(v, np.minimum(fused, term), fused)
        any_valid |= v
    return np.where(any_valid, fused, np.nan), any_valid
