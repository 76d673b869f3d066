"""report.html: one static page with relative links to plots/ and frames/ (move the run directory whole)."""
from __future__ import annotations

import html
import json
import math
from dataclasses import dataclass
from typing import Any

from ..recorder import SUMMARY_KEYS

#: Event kinds always listed in full; others (HDA cycles, navigation chatter) are capped.
KEY_EVENTS = ("phase", "plan", "retarget", "site_anchor", "dropout", "recovered", "failure", "warning", "deadline_miss",
              "fault", "fault_end", "sensor_fault", "sensor_recovered")
#: Kinds of the sensor-fault section: what the plant injected, what the flight software found.
FAULT_EVENTS = {"fault": "injected (truth)", "fault_end": "injection ended (truth)",
                "sensor_fault": "detected by the flight software", "sensor_recovered": "recovered (flight software)"}
MAX_OTHER_EVENTS = 300
MAX_KEY_EVENTS = 2000      # a sensor flapping for a whole run should not make a 10 MB page
_KIND_CLASS = {"phase": "ev-phase", "plan": "ev-plan", "retarget": "ev-retarget", "site_anchor": "ev-retarget",
               "dropout": "ev-dropout", "fault": "ev-failure", "sensor_fault": "ev-dropout",
               "recovered": "ev-plan", "failure": "ev-failure", "warning": "ev-dropout", "deadline_miss": "ev-dropout",
               "hda": "ev-hda"}


@dataclass(frozen=True)
class FigureEntry:
    key: str
    title: str
    file: str | None          # relative to the run directory, posix
    caption: str
    missing: str | None = None


@dataclass(frozen=True)
class Criterion:
    name: str
    value: str
    limit: str
    status: str               # "pass", "fail", "unknown", or "info" (a figure reported beside the requirements)


_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;margin:0 auto;max-width:1240px;
padding:16px 20px;color:#222;background:#fff;line-height:1.4}
h1{font-size:1.5em;margin:.2em 0} h2{font-size:1.2em;border-bottom:1px solid #ccc;padding-bottom:3px;margin-top:1.6em}
table{border-collapse:collapse;font-size:.88em;margin:.4em 0} td,th{border:1px solid #ddd;padding:3px 7px;
text-align:left;vertical-align:top} th{background:#f3f3f3}
.badge{display:inline-block;padding:3px 12px;border-radius:4px;font-weight:bold;color:#fff}
.pass{background:#dff0d8}.fail{background:#f2dede}.unknown{background:#fcf8e3}.info{background:#eef2f7}
.badge.pass{background:#2e7d32}.badge.fail{background:#c62828}.badge.unknown{background:#a68a00}
figure{margin:1em 0 1.6em 0} figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:.88em;color:#444;margin-top:.3em}
.missing{background:#fcf8e3;border:1px solid #e6d48a;padding:8px 12px;margin:.6em 0;font-size:.92em}
.notes li{margin:.1em 0} .media{display:flex;gap:16px;flex-wrap:wrap;align-items:flex-start}
.media>div{flex:1 1 360px} video,.media img{max-width:100%}
.ev-phase{background:#e3f2fd}.ev-plan{background:#f5f5f5}.ev-retarget{background:#ffe0b2}.ev-dropout{background:#fff9c4}
.ev-failure{background:#ffcdd2}.ev-hda{background:#f1f8e9} td.det{font-family:ui-monospace,monospace;font-size:.92em}
img.broken{outline:3px solid #c62828}
"""

# Marks images that failed to load, so a broken link is visible on the page rather than silent.
_SCRIPT = """
window.addEventListener('load', function () {
  for (const im of document.images) {
    if (!(im.complete && im.naturalWidth > 0)) { im.classList.add('broken'); im.title = 'image failed to load: ' + im.src; }
  }
});
"""


def esc(v: Any) -> str:
    return html.escape(str(v), quote=True)


def fmt_value(v: Any, digits: int = 4) -> str:
    """Short human text for a JSON value (floats to ``digits`` significant figures)."""
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        return f"{v:.{digits}g}" if abs(v) < 1e6 else f"{v:.4e}"
    if isinstance(v, (list, tuple)):
        if len(v) <= 12 and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            return "[" + ", ".join(f"{x:.2f}" if isinstance(x, float) else str(x) for x in v) + "]"
        text = json.dumps(v)
        return text if len(text) <= 200 else text[:200] + " …"
    if isinstance(v, dict):
        return ", ".join(f"{k}={fmt_value(x)}" for k, x in v.items())
    text = str(v)
    return text if len(text) <= 400 else text[:400] + " …"


def _table(rows: list[tuple[str, str]], head: tuple[str, str] | None = None, cls: list[str] | None = None) -> str:
    out = ["<table>"]
    if head:
        out.append("<tr>" + "".join(f"<th>{esc(h)}</th>" for h in head) + "</tr>")
    for i, row in enumerate(rows):
        c = f' class="{cls[i]}"' if cls and cls[i] else ""
        out.append(f"<tr{c}>" + "".join(f"<td>{esc(x)}</td>" for x in row) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def _criteria_table(criteria: list[Criterion]) -> str:
    out = ["<table><tr><th>criterion</th><th>value</th><th>requirement</th><th>result</th></tr>"]
    for c in criteria:
        out.append(f'<tr class="{c.status}"><td>{esc(c.name)}</td><td>{esc(c.value)}</td><td>{esc(c.limit)}</td>'
                   f"<td><b>{esc(c.status.upper())}</b></td></tr>")
    out.append("</table>")
    return "\n".join(out)


def _summary_table(summary: dict) -> str:
    keys = [k for k in SUMMARY_KEYS if k in summary and k != "versions"]
    keys += sorted(k for k in summary if k not in SUMMARY_KEYS and k != "versions")
    rows = [(k, fmt_value(summary[k])) for k in keys]
    absent = [k for k in SUMMARY_KEYS if k not in summary]
    text = _table(rows, ("key", "value"))
    if absent:
        text += f'<div class="missing">summary.json lacks: {esc(", ".join(absent))}</div>'
    return text


def _event_table(events: list[dict]) -> str:
    if not events:
        return '<div class="missing">No events (events.jsonl missing or empty).</div>'
    counts: dict[str, int] = {}
    for ev in events:
        counts[str(ev.get("kind", "?"))] = counts.get(str(ev.get("kind", "?")), 0) + 1
    parts = [_table([(k, str(n)) for k, n in sorted(counts.items(), key=lambda kv: -kv[1])], ("kind", "count"))]
    shown, other, key = [], 0, 0
    # time order (stable: simultaneous events keep the order the loop wrote them in)
    events = sorted(events, key=lambda e: e["t_s"] if isinstance(e.get("t_s"), (int, float)) else math.inf)
    for ev in events:
        kind = str(ev.get("kind", "?"))
        if kind not in KEY_EVENTS:
            other += 1
            if other > MAX_OTHER_EVENTS:
                continue
        else:
            key += 1
            if key > MAX_KEY_EVENTS:
                continue
        shown.append(ev)
    if other > MAX_OTHER_EVENTS or key > MAX_KEY_EVENTS:
        parts.append(f'<div class="missing">Listing the first {min(key, MAX_KEY_EVENTS)} of {key} '
                     f'{", ".join(KEY_EVENTS)} events and the first {min(other, MAX_OTHER_EVENTS)} of the {other} '
                     "others (all are in events.jsonl).</div>")
    out = ["<table><tr><th>t [s]</th><th>kind</th><th>details</th></tr>"]
    for ev in shown:
        kind = str(ev.get("kind", "?"))
        t = ev.get("t_s")
        t_txt = f"{t:.2f}" if isinstance(t, (int, float)) and not isinstance(t, bool) else esc(t)
        # the reason first: it is what the reader looks for in a re-plan, retarget or failure
        keys = sorted((k for k in ev if k not in ("t_s", "kind")), key=lambda k: (k != "reason", k != "phase", k))
        det = "; ".join(f"{k}={fmt_value(ev[k])}" for k in keys)
        out.append(f'<tr class="{_KIND_CLASS.get(kind, "")}"><td>{t_txt}</td><td>{esc(kind)}</td>'
                   f'<td class="det">{esc(det)}</td></tr>')
    out.append("</table>")
    parts.append("\n".join(out))
    return "\n".join(parts)


def _figure(f: FigureEntry) -> str:
    if f.file is None:
        return (f'<div class="missing" id="fig-{esc(f.key)}"><b>{esc(f.title)}</b>: not available: '
                f"{esc(f.missing or 'no data')}</div>")
    return (f'<figure id="fig-{esc(f.key)}"><img src="{esc(f.file)}" alt="{esc(f.title)}" loading="eager">'
            f"<figcaption><b>{esc(f.title)}.</b> {esc(f.caption)}</figcaption></figure>")


def _fault_table(events: list[dict]) -> str:
    rows = []
    for ev in events:
        kind = ev.get("kind")
        if kind not in FAULT_EVENTS:
            continue
        what = f"{ev.get('sensor', '?')}: {ev.get('mode', '')}"
        if ev.get("reason"):
            what += f" ({ev['reason']})"
        if ev.get("altitude_m") is not None:
            what += f", {fmt_value(ev['altitude_m'])} m up"
        rows.append((fmt_value(ev.get("t_s")), FAULT_EVENTS[kind], what))
    if not rows:
        return ""
    head = "<tr><th>t (s)</th><th>source</th><th>sensor and mode</th></tr>"
    cells = "".join(f"<tr><td>{esc(a)}</td><td>{esc(b)}</td><td>{esc(c)}</td></tr>" for a, b, c in rows)
    return f"<h2>Sensor faults</h2><table>{head}{cells}</table>"


def render(*, title: str, outcome: str, outcome_text: str, notes: list[str], criteria: list[Criterion],
           summary: dict | None, scene_rows: list[tuple[str, str]], figures: list[FigureEntry],
           media: dict, events: list[dict]) -> str:
    """The page as a string. ``media``: gif, mp4, poster (relative paths or None) and note."""
    body = [f"<h1>{esc(title)}</h1>",
            f'<p><span class="badge {esc(outcome)}">{esc(outcome.upper() if outcome != "unknown" else "NO RESULT")}'
            f"</span> {esc(outcome_text)}</p>"]
    if media.get("mcap"):
        body.append(f'<p>Every frame, pose, plan, hazard map and event of the run: <a href="{esc(media["mcap"])}">'
                    f"{esc(media['mcap'])}</a> (MCAP with Foxglove schemas: open it in the Foxglove app).</p>")
    if notes:
        body.append('<div class="missing"><b>Missing or damaged in this run directory:</b><ul class="notes">'
                    + "".join(f"<li>{esc(n)}</li>" for n in notes) + "</ul></div>")
    body.append("<h2>Success criteria</h2>")
    body.append(_criteria_table(criteria) if criteria else
                '<div class="missing">No summary.json: the success criteria cannot be checked.</div>')
    faults = _fault_table(events)
    if faults:
        body.append(faults)
    body.append("<h2>Summary</h2>")
    body.append(_summary_table(summary) if summary else '<div class="missing">No summary.json.</div>')
    body.append("<h2>Scene, seed and versions</h2>")
    body.append(_table(scene_rows, ("item", "value")))
    sections = {"trajectory": "Trajectory", "profiles": "Altitude, velocity and thrust", "nav": "Navigation",
                "hda": "Hazard detection and avoidance", "frames": "Sensor frames"}
    for sec, heading in sections.items():
        figs = [f for f in figures if f.key.split("_")[0] == sec]
        if figs:
            body.append(f"<h2>{esc(heading)}</h2>")
            body.extend(_figure(f) for f in figs)
    body.append("<h2>Descent video</h2>")
    if media.get("gif") or media.get("mp4"):
        cells = []
        if media.get("gif"):
            cells.append(f'<div><img id="descent-gif" src="{esc(media["gif"])}" alt="descent (animated GIF)">'
                         f"<figcaption>Animated GIF: {esc(media.get('note', ''))}.</figcaption></div>")
        if media.get("mp4"):
            poster = f' poster="{esc(media["poster"])}"' if media.get("poster") else ""
            cells.append(f'<div><video controls muted preload="metadata"{poster}><source src="{esc(media["mp4"])}" '
                         f'type="video/mp4">Your browser cannot play this video.</video><figcaption>'
                         f'<a href="{esc(media["mp4"])}">descent.mp4</a> (MPEG-4 Part 2, "mp4v": some browsers only '
                         "show the poster; the GIF shows the same descent).</figcaption></div>")
        body.append('<div class="media">' + "".join(cells) + "</div>")
    else:
        body.append(f'<div class="missing">No descent video: {esc(media.get("note", "no camera frames"))}.</div>')
    body.append("<h2>Event log</h2>")
    body.append(_event_table(events))
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{esc(title)}</title><style>{_CSS}</style><script>{_SCRIPT}</script></head>\n<body>\n"
            + "\n".join(body) + "\n</body></html>\n")
