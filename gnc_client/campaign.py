"""Monte-Carlo campaigns of closed-loop landings on Dask distributed.

``tigerstripe campaign SCENE --runs N [--workers K | --scheduler tcp://HOST:PORT]
[--server HOST:BASEPORT] --out DIR``

- Each run draws its own seed from the scene seed, the run index and the seed
  set, and that seed disperses the initial state, the sensor noise and (with
  an embedded server per run) the terrain. On a shared server (``--server``)
  the terrain is the server's, and the run seed travels in every hello: the
  daemon keys the run's sensor noise, orbital DEM error and orbital image
  noise by it, so each run still flies its own realisation of them
  (protocol/SPEC.md section 9). Two disjoint seed sets: ``tune`` (the
  default, the seeds campaigns have always used, for choosing settings) and
  ``eval`` (held out, for the figures a claim rests on; never tune on it).
- Runs execute on a Dask LocalCluster (``--workers K``, one thread per
  worker process, because each run is already CPU-bound) or on an existing
  cluster (``--scheduler``). Dask was chosen over a process pool because the
  same code then scales from a laptop to a cluster, and its futures stream
  results back as they finish.
- Every finished run appends one JSON line to ``DIR/results.jsonl`` at once
  (flushed and fsynced), so a kill loses nothing finished; running the same
  command again skips the runs already recorded. A run that fails or crashes
  is recorded with ``failure_reason`` and never stops the campaign.
- At the end ``DIR/summary.json`` and plots give the success rate, landing
  error percentiles and CEP, fuel, navigation error and the touchdown
  dispersion, each rate with its Clopper-Pearson bound and each percentile
  with its bootstrap bound (``*_ci95``, see :mod:`gnc_client.campaign_stats`).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable

import numpy as np

from protocol.tokens import read_token_file
from scenes.schema import SCENES_DIR, load_scene, scene_identity
from scenes.seeding import seed_sequence

from .campaign_stats import METHODS, bootstrap_percentile_ci, clopper_pearson

RESULTS_FILE = "results.jsonl"
SEED_SETS = ("tune", "eval")
DEFAULT_SEED_SET = "tune"
# Evaluation seeds lie in [2**32, 2**63): tuning seeds are 32-bit, so the two sets can never share a seed,
# and every seed stays inside the scene schema's range (and a signed 64-bit integer).
_EVAL_SEED_BASE = 2**32
_EVAL_SEED_SPAN = 2**63 - 2**32


def run_seed(scene_seed: int, run_index: int, seed_set: str = DEFAULT_SEED_SET) -> int:
    """The seed of run ``run_index`` in ``seed_set``: stable, independent of the worker and order.

    ``tune`` gives the 32-bit seeds campaigns have always used; ``eval`` a disjoint, held-out stream.
    """
    if seed_set == "tune":
        return int(seed_sequence(scene_seed, "campaign.run", run_index).generate_state(1, dtype=np.uint32)[0])
    if seed_set == "eval":
        draw = int(seed_sequence(scene_seed, "campaign.run.eval", run_index).generate_state(1, dtype=np.uint64)[0])
        return _EVAL_SEED_BASE + draw % _EVAL_SEED_SPAN
    raise ValueError(f"seed set must be one of {', '.join(SEED_SETS)}, got {seed_set!r}")


def read_results(out_dir: Path) -> list[dict]:
    """Records already written; a torn last line (killed mid-write) is ignored."""
    path = Path(out_dir) / RESULTS_FILE
    if not path.exists():
        return []
    records = []
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict) and "run" in rec:
            records.append(rec)
    return records


def append_result(out_dir: Path, record: dict) -> None:
    path = Path(out_dir) / RESULTS_FILE
    data = json.dumps(record, sort_keys=True, default=_json_default)
    with open(path, "a", encoding="utf-8") as f:
        # A torn line from an earlier kill would glue onto ours: start on a fresh line.
        if f.tell() > 0:
            with open(path, "rb") as r:
                r.seek(-1, os.SEEK_END)
                if r.read(1) != b"\n":
                    f.write("\n")
        f.write(data + "\n")
        f.flush()
        os.fsync(f.fileno())


def _json_default(o: Any):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def execute_run(scene_path: str, run_index: int, seed: int, out_dir: str, server: str | None,
                scene_label: str | None = None, scene_sha256: str | None = None,
                token_file: str | None = None) -> dict:
    """Fly one landing; never raises: a failure becomes a record with its reason.

    ``scene_path`` is the file the worker loads; ``scene_label`` and ``scene_sha256`` are how the record
    names it (the path the user gave and the content digest, never an absolute machine path).
    ``token_file`` is read on the worker, so the shared server's token never travels through Dask.
    """
    from .run.wiring import run_landing  # imported in the worker

    t0 = time.perf_counter()
    run_dir = Path(out_dir) / "runs" / f"run_{run_index:04d}"
    try:
        # On a cluster the worker reads its own copy of the scene: it must be the campaign's.
        found = load_scene(scene_path).source_sha256
        if scene_sha256 is not None and found != scene_sha256:
            raise ValueError(f"the scene {scene_path} on this worker has SHA-256 {found}, the campaign's is "
                             f"{scene_sha256}")
        token = read_token_file(token_file) if token_file else None
        # no run.mcap per campaign run: a default-scene landing's camera alone makes a large log
        summary = run_landing(scene_path, seed=seed, out_dir=run_dir, server=server, progress=False, report=False,
                              scene_label=scene_label, token=token, mcap=False)
        record = dict(summary)
    except BaseException as exc:  # a crashed run is data, not the end of the campaign
        record = {
            "landed": False,
            "success": False,
            "failure_reason": f"crashed: {type(exc).__name__}: {exc}",
            "traceback": traceback.format_exc(limit=5),
            "wall_time_s": time.perf_counter() - t0,
        }
    record["run"] = run_index
    record["seed"] = seed
    record["scene"] = scene_label if scene_label is not None else Path(scene_path).name
    if scene_sha256 is not None:
        record["scene_sha256"] = scene_sha256
    return record


def campaign_statistics(records: list[dict], landing_radius_m: float) -> dict:
    """Success rate, landing-error percentiles and CEP, fuel and nav error, each with its 95 % bound.

    Beside every rate ``X_rate`` is ``X_rate_ci95`` (Clopper-Pearson) and beside every percentile ``pNN``
    is ``pNN_ci95`` (percentile bootstrap), both ``[lower, upper]`` or None where there are too few runs.
    """
    n = len(records)
    ok = [r for r in records if r.get("success")]
    landed = sum(1 for r in records if r.get("landed"))
    # on a hazard: of the touchdowns whose safety the truth could judge
    judged = [r for r in records if r.get("touchdown_on_hazard") is not None]
    on_hazard = sum(1 for r in judged if r["touchdown_on_hazard"])
    errs = np.array([r["distance_to_nominal_m"] for r in records if r.get("distance_to_nominal_m") is not None],
                    float)
    precision = np.array([r["landing_error_m"] for r in records if r.get("landing_error_m") is not None], float)
    fuel = np.array([r["fuel_used_kg"] for r in records if r.get("fuel_used_kg") is not None], float)
    nav = np.array([r["nav_position_error_at_touchdown_m"] for r in records
                    if r.get("nav_position_error_at_touchdown_m") is not None], float)
    ground = np.array([r["touchdown_from_chosen_ground_m"] for r in records
                       if r.get("touchdown_from_chosen_ground_m") is not None], float)

    def pct(a, q):
        return float(np.percentile(a, q)) if a.size else None

    def percentiles(a, figure, qs, **extra):
        """{pNN, pNN_ci95} for each q, then max or other figures."""
        out: dict[str, Any] = {}
        for q in qs:
            out[f"p{q}"] = pct(a, q)
            out[f"p{q}_ci95"] = bootstrap_percentile_ci(a, q, figure)
        out.update(extra)
        return out

    def rate(k, total):
        return k / total if total else None

    reasons: dict[str, int] = {}
    for r in records:
        if not r.get("success"):
            key = str(r.get("failure_reason") or "missed requirements").split(":")[0]
            reasons[key] = reasons.get(key, 0) + 1
    dist = percentiles(errs, "distance_to_nominal_m", (50, 90, 99), max=float(errs.max()) if errs.size else None)
    return {
        "runs": n,
        "successes": len(ok),
        "success_rate": rate(len(ok), n),
        "success_rate_ci95": clopper_pearson(len(ok), n),
        "landed": landed,
        "landed_rate": rate(landed, n),
        "landed_rate_ci95": clopper_pearson(landed, n),
        "touchdown_on_hazard": {"runs": len(judged), "count": on_hazard, "rate": rate(on_hazard, len(judged)),
                                "rate_ci95": clopper_pearson(on_hazard, len(judged))},
        "landing_radius_m": landing_radius_m,
        # The requirement's figure: the touchdown's distance to the nominal (science) target.
        "distance_to_nominal_m": dist,
        # CEP about the nominal target: the radius holding half the touchdowns.
        "cep_m": dist["p50"],
        "cep_m_ci95": dist["p50_ci95"],
        # Precision: the distance to the final (possibly retargeted) target the lander flew to.
        "landing_error_m": percentiles(precision, "landing_error_m", (50, 90, 99),
                                       max=float(precision.max()) if precision.size else None),
        "fuel_used_kg": {"mean": float(fuel.mean()) if fuel.size else None,
                         **percentiles(fuel, "fuel_used_kg", (90,))},
        "nav_position_error_at_touchdown_m": percentiles(nav, "nav_position_error_at_touchdown_m", (50,),
                                                         max=float(nav.max()) if nav.size else None),
        # the true touchdown against the true ground the last HDA map chose (runs with a choice)
        "touchdown_from_chosen_ground_m": {"runs": int(ground.size),
                                           **percentiles(ground, "touchdown_from_chosen_ground_m", (50, 90),
                                                         max=float(ground.max()) if ground.size else None)},
        "failures": reasons,
        "bounds": METHODS,
    }


def plot_campaign(records: list[dict], stats: dict, out_dir: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    pts = [(r["touchdown_position_m"][0], r["touchdown_position_m"][1], bool(r.get("success")), r.get("target_m"),
            r.get("nominal_target_m")) for r in records if r.get("touchdown_position_m")]
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    ax = axes[0]
    if pts:
        xs = np.array([p[0] for p in pts])
        ys = np.array([p[1] for p in pts])
        good = np.array([p[2] for p in pts])
        ax.scatter(xs[good], ys[good], c="tab:green", s=18, label="success")
        ax.scatter(xs[~good], ys[~good], c="tab:red", s=18, marker="x", label="failure")
        tgts = [p[3] for p in pts if p[3] is not None]
        if tgts:
            t = np.array(tgts)[:, :2]
            ax.scatter(t[:, 0], t[:, 1], c="k", marker="+", s=60, label="final targets")
        nominal = [p[4] for p in pts if p[4] is not None]
        if nominal:
            c = np.array(nominal[0])[:2]
            ax.scatter([c[0]], [c[1]], c="tab:blue", marker="*", s=90, label="nominal target")
            ax.add_patch(plt.Circle(c, stats["landing_radius_m"], fill=False, ls="--", color="tab:blue"))
    ax.set_aspect("equal")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_title("Touchdown dispersion")
    if pts:
        ax.legend(loc="lower left", fontsize=7, framealpha=0.6)
    ax = axes[1]
    errs = [r["distance_to_nominal_m"] for r in records if r.get("distance_to_nominal_m") is not None]
    if errs:
        ax.hist(errs, bins=max(5, int(math.sqrt(len(errs)) * 2)), color="tab:blue")
        ax.axvline(stats["landing_radius_m"], color="tab:red", ls="--", label="requirement")
        ax.legend()
    ax.set_xlabel("distance to the nominal target [m]")
    ax.set_ylabel("runs")
    ax.set_title(f"success {stats['successes']}/{stats['runs']}")
    fig.tight_layout()
    path = out_dir / "campaign.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path.name)   # relative to the campaign directory: no machine path in the record
    return written


def run_campaign(scene_path: str, runs: int, out_dir: str | Path, workers: int = 1, scheduler: str | None = None,
                 server: str | None = None, progress: bool = True,
                 submit: Callable | None = None, seed_set: str = DEFAULT_SEED_SET,
                 token_file: str | None = None) -> dict:
    """Run (or resume) a campaign; returns the statistics written to summary.json.

    Each run index is recorded once, by this process: a run that Dask reschedules after losing its
    worker is written when it finishes, and a resumed campaign skips the indices already recorded.
    """
    if seed_set not in SEED_SETS:
        raise ValueError(f"--seed-set must be one of {', '.join(SEED_SETS)}, got {seed_set!r}")
    if runs < 1:
        raise ValueError(f"--runs must be >= 1, got {runs}")
    if token_file is not None:
        if not server:
            raise ValueError("--token-file is for a shared server: give --server HOST:BASEPORT with it")
        if not scheduler:
            read_token_file(token_file)  # the local workers read this file: refuse a bad one before any run
    if workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    scene = load_scene(scene_path)
    scene_path = str(Path(scene.source_path))
    if Path(scene_path).parent == SCENES_DIR.resolve():
        # A shipped scene goes by name, so that each worker reads the copy of its own installation.
        scene_path = Path(scene_path).name
    identity = scene_identity(scene)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    existing = read_results(out)
    # Records from before seed sets were named are all of the tuning set.
    other = sorted({str(r.get("seed_set", "tune")) for r in existing} - {seed_set})
    if other:
        raise ValueError(f"{out / RESULTS_FILE}: holds runs of seed set {', '.join(other)}; resuming it with "
                         f"--seed-set {seed_set} would mix the sets (use another --out)")
    done = {int(r["run"]) for r in existing}
    todo = [i for i in range(runs) if i not in done]
    if progress:
        print(f"campaign: {runs} runs, {len(done)} already done, {len(todo)} to go", file=sys.stderr)
    if todo:
        from dask.distributed import Client, LocalCluster, as_completed

        cluster = None
        if scheduler:
            client = Client(scheduler, timeout="30s")
        else:
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                   dashboard_address=None, silence_logs=40)
            client = Client(cluster)
        try:
            seeds = {i: run_seed(scene.seed, i, seed_set) for i in todo}
            futures = [client.submit(execute_run, scene_path, i, seeds[i], str(out), server,
                                     identity["path"], identity["sha256"], token_file,
                                     key=f"landing-{seed_set}-{i}-{seeds[i]}", pure=False) for i in todo]
            bar = None
            if progress:
                from tqdm import tqdm

                bar = tqdm(total=len(futures), desc="campaign", unit="run", file=sys.stderr)
            index_of = {fut.key: i for fut, i in zip(futures, todo)}
            for fut in as_completed(futures):
                i = index_of[fut.key]
                try:
                    record = fut.result()
                except BaseException as exc:  # Dask gave up on the run (its workers kept dying)
                    record = {"run": i, "seed": seeds[i], "landed": False, "success": False,
                              "failure_reason": f"worker lost: {type(exc).__name__}: {exc}"}
                if i in done:
                    continue
                done.add(i)
                record["seed_set"] = seed_set
                append_result(out, record)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(success=record.get("success"))
            if bar is not None:
                bar.close()
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    first: dict[int, dict] = {}
    for r in read_results(out):  # the first record of each index counts, should a file hold two
        first.setdefault(int(r["run"]), r)
    records = [first[i] for i in sorted(first) if i < runs]
    stats = campaign_statistics(records, scene.requirements.landing_radius_m)
    stats["seed_set"] = seed_set
    stats["scene"] = identity["path"]
    stats["scene_name"] = identity["name"]
    stats["scene_sha256"] = identity["sha256"]
    stats["plots"] = plot_campaign(records, stats, out)
    (out / "summary.json").write_text(json.dumps(stats, indent=2, sort_keys=True, default=_json_default))
    return stats


def main_campaign(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="tigerstripe campaign", description=__doc__.split("\n\n")[0])
    p.add_argument("scene", help="scene TOML file, or a shipped scene by name (e.g. test_small)")
    p.add_argument("--runs", type=int, required=True, help="number of landings")
    p.add_argument("--seed-set", choices=SEED_SETS, default=DEFAULT_SEED_SET,
                   help="run seeds: 'tune' (default; the seeds earlier campaigns used, so their figures "
                        "reproduce) for choosing settings, or 'eval', a disjoint held-out stream for the "
                        "figures a claim rests on")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, default=1, help="LocalCluster worker processes (default 1)")
    g.add_argument("--scheduler", help="address of an existing Dask scheduler, tcp://HOST:PORT")
    p.add_argument("--server", help="share one running sensor server HOST:BASEPORT (terrain then fixed)")
    p.add_argument("--token-file", help="file holding the shared server's token (mode 0600), read by each worker "
                                        "at this path")
    p.add_argument("--out", required=True, help="campaign directory (results.jsonl, summary.json, plots)")
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    if a.scheduler and not a.scheduler.startswith(("tcp://", "tls://", "inproc://", "ws://")):
        raise ValueError(f"--scheduler must look like tcp://HOST:PORT, got {a.scheduler!r}")
    from .land_cli import _terminate_cleanly

    _terminate_cleanly()
    stats = run_campaign(a.scene, a.runs, a.out, workers=a.workers, scheduler=a.scheduler, server=a.server,
                         progress=not a.quiet, seed_set=a.seed_set, token_file=a.token_file)
    print(json.dumps({k: stats[k] for k in ("runs", "successes", "success_rate", "success_rate_ci95", "cep_m",
                                            "seed_set")}, default=_json_default))
    return 0
