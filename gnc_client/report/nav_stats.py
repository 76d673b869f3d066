"""Navigation accuracy over runs: touchdown errors, NEES consistency, error/sigma by altitude band.

    python -m gnc_client.report.nav_stats RUN_DIR [RUN_DIR ...] [--json]

For each run (``trajectory.csv``, ``summary.json``) it gives the navigation position and velocity
error at touchdown (the last row), the largest horizontal error in flight, the share of ticks whose
NEES lies inside its two-sided 95 % chi-square band (and the share above it: over-confidence), and
per altitude band the root-mean-square of error / sigma for each axis of position, velocity and
attitude (1 for a consistent filter; the diagonal sigmas only, so cross-correlations are ignored
there, unlike the NEES). The pooled line gives the worst and median touchdown errors and how many
runs keep the NEES in band for at least ``--min-in-band`` (default 0.8) of the flight.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from .data import load_run
from .plots import nees_band, nees_dof

DEFAULT_BANDS_M = (0.0, 30.0, 100.0, 300.0, 700.0, 1e9)
_AXES = {
    "position": (("est_x_m", "x_m"), ("est_y_m", "y_m"), ("est_z_m", "z_m"), ("sigma_x_m", "sigma_y_m", "sigma_z_m")),
    "velocity": (("est_vx_m_per_s", "vx_m_per_s"), ("est_vy_m_per_s", "vy_m_per_s"), ("est_vz_m_per_s", "vz_m_per_s"),
                 ("sigma_vx_m_per_s", "sigma_vy_m_per_s", "sigma_vz_m_per_s")),
}


class NavStatsError(ValueError):
    """A run directory lacks what the statistics need (names the run and the column)."""


def _errors(traj: dict, run: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    def col(name):
        if name not in traj:
            raise NavStatsError(f"{run}: trajectory.csv has no column {name!r}")
        return np.asarray(traj[name], float)

    out = {}
    for kind, (ax, ay, az, sig) in _AXES.items():
        e = np.column_stack([col(a) - col(b) for a, b in (ax, ay, az)])
        out[kind] = (e, np.column_stack([col(s) for s in sig]))
    if "att_err_x_rad" in traj:
        out["attitude"] = (np.column_stack([col(f"att_err_{a}_rad") for a in "xyz"]),
                           np.column_stack([col(f"sigma_att_{a}_rad") for a in "xyz"]))
    return out


def run_statistics(run_dir, bands_m=DEFAULT_BANDS_M) -> dict:
    """The figures of one run (module docstring)."""
    run_dir = Path(run_dir)
    data = load_run(run_dir)
    traj = data.trajectory
    if traj is None or data.n_rows == 0:
        raise NavStatsError(f"{run_dir}: no readable trajectory.csv ({'; '.join(data.notes) or 'empty'})")
    errs = _errors(traj, str(run_dir))
    nees = np.asarray(traj.get("nees", np.full(data.n_rows, np.nan)), float)
    dof, _ = nees_dof(data)
    lo, hi = nees_band(dof)
    ok = np.isfinite(nees) & (nees > 0)
    e_p, _ = errs["position"]
    e_v, _ = errs["velocity"]
    out = {
        "run": run_dir.name,
        "seed": (data.summary or {}).get("seed"),
        "landed": (data.summary or {}).get("landed"),
        "position_error_at_touchdown_m": float(np.linalg.norm(e_p[-1])),
        "velocity_error_at_touchdown_m_per_s": float(np.linalg.norm(e_v[-1])),
        "max_horizontal_error_in_flight_m": float(np.nanmax(np.hypot(e_p[:, 0], e_p[:, 1]))),
        "nees_dof": dof,
        "nees_in_band": float(np.mean((nees[ok] >= lo) & (nees[ok] <= hi))) if ok.any() else None,
        "nees_over_band": float(np.mean(nees[ok] > hi)) if ok.any() else None,
        "longest_above_999_s": _longest_above(np.asarray(traj["t_s"], float), nees, _bound_999(dof)),
        "nav_updates": (data.summary or {}).get("nav_updates"),
        "by_altitude_m": {},
    }
    alt = np.asarray(traj.get("altitude_m", np.full(data.n_rows, np.nan)), float)
    for a0, a1 in zip(bands_m[:-1], bands_m[1:]):
        m = (alt >= a0) & (alt < a1)
        if m.sum() < 2:
            continue
        band = {"ticks": int(m.sum())}
        mk = m & ok
        if mk.any():
            band["nees_in_band"] = float(np.mean((nees[mk] >= lo) & (nees[mk] <= hi)))
            band["nees_over_band"] = float(np.mean(nees[mk] > hi))
        for kind, (e, s) in errs.items():
            with np.errstate(divide="ignore", invalid="ignore"):
                z = e[m] / s[m]
            band[f"rms_z_{kind}"] = [float(np.sqrt(np.nanmean(z[:, k] ** 2))) for k in range(3)]
        out["by_altitude_m"][f"{a0:g}-{a1:g}"] = band
    return out


def _bound_999(dof: int) -> float:
    """The NEES's one-sided 99.9 % bound (chi-square with ``dof`` degrees of freedom)."""
    from scipy.special import gammaincinv

    return float(2.0 * gammaincinv(dof / 2.0, 0.999))


def _longest_above(t_s: np.ndarray, nees: np.ndarray, bound: float) -> float:
    """The longest stretch of consecutive ticks with the NEES above ``bound``, in seconds."""
    longest, start = 0.0, None
    for k in np.flatnonzero(np.diff(np.concatenate([[0], (nees > bound).astype(np.int8), [0]]))):
        if start is None:
            start = k
        else:
            longest = max(longest, float(t_s[k - 1] - t_s[start]) + (float(t_s[1] - t_s[0]) if len(t_s) > 1 else 0.0))
            start = None
    return longest


def campaign_statistics(run_dirs, min_in_band: float = 0.8, bands_m=DEFAULT_BANDS_M) -> dict:
    runs = [run_statistics(r, bands_m) for r in run_dirs]
    td = np.array([r["position_error_at_touchdown_m"] for r in runs])
    tv = np.array([r["velocity_error_at_touchdown_m_per_s"] for r in runs])
    inb = [r["nees_in_band"] for r in runs]
    return {
        "runs": runs,
        "n_runs": len(runs),
        "position_error_at_touchdown_m": {"median": float(np.median(td)), "p95": float(np.percentile(td, 95)),
                                          "max": float(td.max())},
        "longest_above_999_s": max(r["longest_above_999_s"] for r in runs),
        "velocity_error_at_touchdown_m_per_s": {"median": float(np.median(tv)), "max": float(tv.max())},
        "runs_with_nees_in_band_at_least": {"fraction": min_in_band,
                                            "count": int(sum(x is not None and x >= min_in_band for x in inb))},
        "lowest_nees_in_band": min((x for x in inb if x is not None), default=None),
    }


def format_table(stats: dict) -> str:
    lines = []
    for r in stats["runs"]:
        nb = "n/a" if r["nees_in_band"] is None else f"{100 * r['nees_in_band']:.0f} % (over {100 * r['nees_over_band']:.0f} %)"
        lines.append(f"{r['run']} seed {r['seed']}: touchdown {r['position_error_at_touchdown_m']:.2f} m "
                     f"{r['velocity_error_at_touchdown_m_per_s']:.3f} m/s, max horizontal in flight "
                     f"{r['max_horizontal_error_in_flight_m']:.1f} m, NEES{r['nees_dof']} in band {nb}, "
                     f"longest above its 99.9 % bound {r['longest_above_999_s']:.1f} s")
        for band, b in r["by_altitude_m"].items():
            z = "  ".join(f"{k.removeprefix('rms_z_')} {' '.join(f'{v:.2f}' for v in b[k])}"
                         for k in b if k.startswith("rms_z_"))
            nb = f"{100 * b['nees_in_band']:.0f} %" if "nees_in_band" in b else "n/a"
            lines.append(f"    {band:>9} m: NEES in band {nb:>5}; rms error/sigma (x y z): {z}")
    p, v = stats["position_error_at_touchdown_m"], stats["velocity_error_at_touchdown_m_per_s"]
    k = stats["runs_with_nees_in_band_at_least"]
    lines.append(f"{stats['n_runs']} runs: touchdown position error median {p['median']:.2f} m, p95 {p['p95']:.2f} m, "
                 f"worst {p['max']:.2f} m; longest NEES stretch above its 99.9 % bound {stats['longest_above_999_s']:.1f} s; "
                 f"velocity median {v['median']:.3f} m/s, worst {v['max']:.3f} m/s; NEES in band >= "
                 f"{100 * k['fraction']:.0f} % of the flight in {k['count']} of {stats['n_runs']} runs")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m gnc_client.report.nav_stats", description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="run directories (with trajectory.csv and summary.json)")
    ap.add_argument("--min-in-band", type=float, default=0.8, help="NEES in-band share a run must reach")
    ap.add_argument("--json", action="store_true", help="print JSON instead of the table")
    a = ap.parse_args(argv)
    if not 0.0 <= a.min_in_band <= 1.0:
        ap.error(f"--min-in-band must be in [0, 1], got {a.min_in_band}")
    try:
        stats = campaign_statistics(a.runs, a.min_in_band)
    except (NavStatsError, OSError) as exc:
        print(f"nav_stats: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(stats, indent=2) if a.json else format_table(stats))
    return 0


if __name__ == "__main__":
    sys.exit(main())
