"""PNG plot of a G-FOLD result: trajectory, thrust magnitude and angle, mass.

Uses matplotlib's object API with the Agg canvas, so it never touches pyplot's global
backend state (safe inside tests and headless runs).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .problem import GfoldProblem
from .result import GuidanceResult


def plot_result(result: GuidanceResult, problem: GfoldProblem, path: str | Path) -> Path:
    """Write a 2x2 summary figure to ``path`` (PNG) and return the path."""
    path = Path(path)
    fig = Figure(figsize=(11, 8), dpi=100)
    FigureCanvasAgg(fig)
    axs = fig.subplots(2, 2)
    title = (f"G-FOLD {result.status}: tf {result.tf_s:.2f} s, fuel {result.fuel_kg:.2f} kg, "
             f"landing error {result.landing_error_m:.2f} m, N={result.intervals} "
             f"{result.discretization}")
    fig.suptitle(title if result.ok else f"G-FOLD {result.status}: {result.message}", fontsize=10)
    if not result.ok:
        for ax in axs.flat:
            ax.set_axis_off()
        fig.savefig(path)
        return path

    r, t = result.position_m, result.t_s
    horiz = np.hypot(r[:, 0], r[:, 1])
    ax = axs[0, 0]
    ax.plot(r[:, 0], r[:, 2], label="east-up")
    ax.plot(r[:, 1], r[:, 2], label="north-up")
    if problem.glide_slope_deg is not None:
        apex = r[-1]
        span = np.linspace(0.0, max(horiz.max(), 1.0), 2)
        rise = span * math.tan(math.radians(problem.glide_slope_deg))
        for sgn in (-1, 1):
            ax.plot(apex[0] + sgn * span, apex[2] + rise, "k:", lw=0.8)
        ax.plot([], [], "k:", lw=0.8, label=f"glide slope {problem.glide_slope_deg:g} deg")
    ax.plot(0, 0, "r*", ms=10, label="target")
    ax.set_xlabel("horizontal (m)")
    ax.set_ylabel("up (m)")
    ax.set_title("trajectory (side views)")
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)

    ax = axs[0, 1]
    ax.plot(r[:, 0], r[:, 1])
    ax.plot(r[0, 0], r[0, 1], "go", label="start")
    ax.plot(0, 0, "r*", ms=10, label="target")
    ax.plot(r[-1, 0], r[-1, 1], "kx", label="landed")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title("ground track")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)

    ax = axs[1, 0]
    T = result.thrust_N
    tc = t[: T.shape[0]]
    mag = np.linalg.norm(T, axis=1)
    ax.step(tc, mag, where="post", label="|T|")
    ax.axhline(problem.thrust_min_N, color="k", ls="--", lw=0.8)
    ax.axhline(problem.thrust_max_N, color="k", ls="--", lw=0.8, label="bounds")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("thrust (N)")
    ax.set_title("thrust magnitude and angle from vertical")
    ax2 = ax.twinx()
    ang = np.degrees(np.arccos(np.clip(T[:, 2] / np.maximum(mag, 1e-12), -1.0, 1.0)))
    ax2.step(tc, ang, where="post", color="tab:orange", label="angle")
    if problem.pointing_max_deg is not None:
        ax2.axhline(problem.pointing_max_deg, color="tab:orange", ls=":", lw=0.8)
    ax2.set_ylabel("angle from +z (deg)", color="tab:orange")
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(True, alpha=0.3)

    ax = axs[1, 1]
    ax.plot(t, result.mass_kg, label="mass")
    ax.axhline(problem.dry_mass_kg, color="k", ls="--", lw=0.8, label="dry mass")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("mass (kg)")
    ax.set_title("mass")
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)

    fig.tight_layout(rect=(0, 0, 1, 0.96))
    fig.savefig(path)
    return path
