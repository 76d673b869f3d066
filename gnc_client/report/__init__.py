"""The run report: ``RUN_DIR/report.html`` with its figures in ``RUN_DIR/plots/``.

:func:`write_report` reads a run directory (see :mod:`gnc_client.recorder`),
draws each figure to its own PNG (:mod:`.plots`), turns the descent video
into a GIF every browser shows (:mod:`.video`) and writes one static page
(:mod:`.html`) that links them relatively, so the run directory can be moved
or served as a whole.

A run directory may be incomplete (a crash after a few ticks, no Lidar, no
HDA cycle): each absent part is named on the page instead of failing. With
``strict=False`` (the default, what the loop uses) even an unexpected error
in one figure only replaces that figure by a message; ``strict=True``
re-raises it (tests).

Figures (``plots/``): ``trajectory_3d.png``, ``trajectory_ground.png``,
``profiles.png``, ``nav_error.png``, ``nav_nees.png``,
``hda_maps_first.png``/``hda_maps_last.png``,
``hda_truth_first.png``/``hda_truth_last.png``, ``hda_history.png``,
``frames.png``, ``descent_poster.png``; ``frames/descent.gif``.
"""
from __future__ import annotations

import math
import os
import traceback
import warnings
from pathlib import Path
from typing import Callable

from . import plots
from .data import RunData, load_run
from .html import Criterion, FigureEntry, render
from .plots import MissingData

__all__ = ["write_report", "success_criteria", "load_requirements", "load_run", "RunData"]


def write_report(run_dir: str | Path, strict: bool = False) -> Path:
    """Write ``report.html`` (and ``plots/``) into ``run_dir``; returns the page's path."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    data = load_run(run_dir)
    plot_dir = run_dir / "plots"
    plot_dir.mkdir(exist_ok=True)
    figures: list[FigureEntry] = []

    def attempt(key: str, title: str, draw: Callable[[Path], str]) -> None:
        path = plot_dir / f"{key}.png"
        path.unlink(missing_ok=True)  # no stale figure from an earlier report of this directory
        try:
            caption = draw(path)
        except MissingData as exc:
            figures.append(FigureEntry(key, title, None, "", str(exc)))
            return
        except Exception as exc:  # noqa: BLE001 - one broken figure must not lose the whole report
            if strict:
                raise
            figures.append(FigureEntry(key, title, None, "", f"drawing failed: {type(exc).__name__}: {exc}"))
            data.notes.append(f"figure {key}: {traceback.format_exception_only(type(exc), exc)[-1].strip()}")
            return
        figures.append(FigureEntry(key, title, f"plots/{path.name}", caption))

    attempt("trajectory_3d", "Trajectory in 3-D", lambda p: plots.plot_trajectory_3d(data, p))
    attempt("trajectory_ground", "Ground track", lambda p: plots.plot_ground_track(data, p))
    attempt("profiles", "Altitude, velocity and thrust", lambda p: plots.plot_profiles(data, p))
    attempt("nav_error", "Navigation error and 3σ bounds", lambda p: plots.plot_nav_error(data, p))
    attempt("nav_nees", "NEES", lambda p: plots.plot_nees(data, p))
    if data.hda_paths:
        picks = [("first", 0), ("last", len(data.hda_paths) - 1)] if len(data.hda_paths) > 1 else [("last", 0)]
        for label, i in picks:
            path_i = data.hda_paths[i]
            index = _cycle_index(path_i)
            try:
                cycle = plots.load_cycle(path_i)
            except MissingData as exc:
                figures.append(FigureEntry(f"hda_maps_{label}", f"HDA maps, {label} cycle", None, "", str(exc)))
                continue
            attempt(f"hda_maps_{label}", f"HDA maps, {label} cycle ({path_i.name})",
                    lambda p, c=cycle, k=index: plots.plot_hda_maps(c, k, p))
            attempt(f"hda_truth_{label}", f"Detected vs true hazards, {label} cycle ({path_i.name})",
                    lambda p, c=cycle, k=index: plots.plot_hda_truth(c, k, p)[0])
        attempt("hda_history", "HDA scores over the cycles", lambda p: plots.plot_hda_history(data, p))
    else:
        figures.append(FigureEntry("hda_maps", "HDA maps", None, "", "no HDA cycle was recorded (hazard/ is empty)"))
    attempt("frames", "Sample sensor frames", lambda p: plots.plot_frames(data, p))
    media = _media(run_dir, data, strict)

    summary = data.summary
    requirements, req_source = load_requirements(summary, run_dir)
    criteria = success_criteria(summary, requirements) if summary else []
    outcome, outcome_text = _outcome(summary, data)
    page = render(title=_title(summary, run_dir), outcome=outcome, outcome_text=outcome_text, notes=data.notes,
                  criteria=criteria, summary=summary, scene_rows=_scene_rows(summary, data, requirements, req_source),
                  figures=figures, media=media, events=data.events)
    out = run_dir / "report.html"
    tmp = out.with_suffix(".html.tmp")
    tmp.write_text(page, encoding="utf-8")
    os.replace(tmp, out)
    return out


def _cycle_index(path: Path) -> int:
    try:
        return int(path.stem.split("_")[-1])
    except ValueError:
        return -1


def _media(run_dir: Path, data: RunData, strict: bool) -> dict:
    from .video import make_descent_media

    try:
        m = make_descent_media(run_dir)
    except Exception as exc:  # noqa: BLE001 - as for figures: say so on the page
        if strict:
            raise
        data.notes.append(f"descent video: {type(exc).__name__}: {exc}")
        return {"note": f"building the GIF failed ({type(exc).__name__}: {exc})"}
    rel = lambda p: p.relative_to(run_dir).as_posix() if p is not None else None  # noqa: E731
    if m.gif is None:
        data.notes.append(f"descent video: {m.note}")
    mcap = run_dir / "run.mcap"
    return {"gif": rel(m.gif), "mp4": rel(m.mp4), "poster": rel(m.poster), "note": m.note,
            "mcap": mcap.name if mcap.is_file() else None}


# ------------------------------------------------------------------------------------------
# requirements and verdict

def load_requirements(summary: dict | None, run_dir: Path) -> tuple[dict, str]:
    """The scene's ``[requirements]`` (from the scene file the summary names), else the schema defaults."""
    import dataclasses

    from scenes.schema import Requirements, load_scene

    candidates = [run_dir / "scene.toml"]
    if summary and isinstance(summary.get("scene"), str) and summary["scene"]:
        candidates.append(Path(summary["scene"]))
    candidates += sorted(run_dir.glob("scene_seed_*.toml"))
    for p in candidates:
        if not p.is_file():
            continue
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                scene = load_scene(p)
        except (ValueError, OSError):
            continue
        return dataclasses.asdict(scene.requirements), f"[requirements] of {p}"
    return dataclasses.asdict(Requirements()), "schema defaults (no readable scene file)"


def _num(v) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def success_criteria(summary: dict, requirements: dict) -> list[Criterion]:
    """The paper's touchdown requirements checked on the summary (pass, fail, or unknown when not recorded)."""
    out = []
    landed = summary.get("landed")
    out.append(Criterion("landed", "yes" if landed else ("no" if landed is False else "—"), "touchdown",
                         "pass" if landed else ("fail" if landed is False else "unknown")))
    v = summary.get("touchdown_velocity_m_per_s")
    vert = _num(summary.get("touchdown_vertical_speed_m_per_s"))
    horiz = _num(summary.get("touchdown_horizontal_speed_m_per_s"))
    if isinstance(v, list) and len(v) == 3 and all(_num(x) is not None for x in v):
        vert = -float(v[2]) if vert is None else vert
        horiz = math.hypot(float(v[0]), float(v[1])) if horiz is None else horiz

    def limit(name, value, lim, unit, fmt="{:.2f}"):
        if not landed:
            return Criterion(name, "—" if value is None else fmt.format(value) + f" {unit}", f"≤ {lim:g} {unit}",
                             "fail" if landed is False else "unknown")
        if value is None:
            return Criterion(name, "—", f"≤ {lim:g} {unit}", "unknown")
        return Criterion(name, fmt.format(value) + f" {unit}", f"≤ {lim:g} {unit}", "pass" if value <= lim else "fail")

    out.append(limit("distance to the nominal target", _num(summary.get("distance_to_nominal_m")),
                     requirements["landing_radius_m"], "m", "{:.1f}"))
    precision = _num(summary.get("landing_error_m"))
    out.append(Criterion("distance to the final target (precision)",
                         "—" if precision is None else f"{precision:.2f} m", "reported, not a requirement", "info"))
    out.append(limit("touchdown vertical speed", vert, requirements["touchdown_vertical_speed_max_m_per_s"], "m/s"))
    out.append(limit("touchdown horizontal speed", horiz, requirements["touchdown_horizontal_speed_max_m_per_s"],
                     "m/s"))
    haz = summary.get("touchdown_on_hazard")
    out.append(Criterion("touchdown site free of hazards", "on a hazard" if haz else ("safe" if haz is False else "—"),
                         "not on a ground-truth hazard",
                         "fail" if haz or landed is False else ("pass" if haz is False else "unknown")))
    ok = summary.get("success")
    out.append(Criterion("overall (loop's verdict)", "success" if ok else ("failure" if ok is False else "—"),
                         "all of the above", "pass" if ok else ("fail" if ok is False else "unknown")))
    return out


def _outcome(summary: dict | None, data: RunData) -> tuple[str, str]:
    if not summary:
        return "unknown", f"No summary.json: the run did not finish ({data.n_rows} trajectory rows recorded)."
    if summary.get("success"):
        return "pass", "Landed within the requirements."
    reason = summary.get("failure_reason") or "did not meet the requirements"
    return "fail", f"{'Landed, but ' if summary.get('landed') else 'Did not land: '}{reason}."


def _title(summary: dict | None, run_dir: Path) -> str:
    scene = Path(str(summary.get("scene"))).stem if summary and summary.get("scene") else run_dir.name
    seed = f", seed {summary['seed']}" if summary and summary.get("seed") is not None else ""
    return f"tigerstripe landing report: {scene}{seed}"


def _scene_rows(summary, data: RunData, requirements: dict, req_source: str) -> list[tuple[str, str]]:
    from .html import fmt_value

    s = summary or {}
    rows = [("run directory", data.run_dir.name), ("scene file", fmt_value(s.get("scene"))),
            ("scene SHA-256", fmt_value(s.get("scene_sha256"))),
            ("seed", fmt_value(s.get("seed"))),
            ("requirements", f"{fmt_value(requirements)} ({req_source})"),
            ("trajectory rows", str(data.n_rows)), ("events", str(len(data.events))),
            ("HDA cycles", str(len(data.hda_paths))),
            ("sample frames", ", ".join(f"{len(v)} {k}" for k, v in sorted(data.frames.items())) or "none")]
    versions = s.get("versions")
    if isinstance(versions, dict) and versions:
        rows += [(f"version: {k}", fmt_value(v)) for k, v in versions.items()]
    else:
        rows.append(("versions", "not recorded"))
    return rows
