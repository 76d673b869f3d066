"""`tigerstripe gfold PROBLEM.toml [--json] [--plot FILE]`: solve one G-FOLD problem.

Exit codes: 0 a trajectory was found (status optimal or min_error), 1 none was
(infeasible or solver_error), 2 bad command line or bad problem file (one line on
stderr naming the file and key, no traceback).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gnc_client.flight.guidance.problem import KEY_DOCS, GfoldProblemError, load_problem


def build_parser(prog: str = "tigerstripe gfold") -> argparse.ArgumentParser:
    keys = "\n".join(f"  {k}: {v}" for k, v in KEY_DOCS.items())
    ap = argparse.ArgumentParser(
        prog=prog, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Solve a G-FOLD minimum-fuel powered-descent problem (falls back to "
                    "minimum landing error when the target is unreachable).",
        epilog="Problem file keys (SI; frame x east, y north, z up, origin at the target):\n" + keys)
    ap.add_argument("problem", type=Path, help="problem TOML file")
    ap.add_argument("--json", action="store_true",
                    help="print one JSON object with the result instead of a summary")
    ap.add_argument("--plot", type=Path, metavar="FILE",
                    help="write the PNG plot here (default without --json: next to the problem "
                         "file, same name with .png)")
    return ap


def _summary(res, problem) -> str:
    lines = [f"G-FOLD {problem.source}", f"  status          {res.status}"]
    if res.ok:
        rf, vf = res.position_m[-1], res.velocity_m_per_s[-1]
        lines += [
            f"  time of flight  {res.tf_s:.3f} s",
            f"  fuel            {res.fuel_kg:.3f} kg of {problem.fuel_kg:.3f} kg",
            f"  landing error   {res.landing_error_m:.3f} m",
            f"  final position  [{rf[0]:.3f}, {rf[1]:.3f}, {rf[2]:.3f}] m",
            f"  final velocity  [{vf[0]:.4f}, {vf[1]:.4f}, {vf[2]:.4f}] m/s",
            f"  lossless gap    {res.lossless_gap:.2e}",
        ]
    lines += [f"  intervals       {res.intervals} ({res.discretization})",
              f"  solve time      {res.solve_time_s:.3f} s ({res.socp_solves} SOCPs)",
              f"  note            {res.message}"]
    return "\n".join(lines)


def main_gfold(argv: list[str] | None = None, prog: str = "tigerstripe gfold") -> int:
    ap = build_parser(prog)
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:  # argparse already printed usage; hand back its code
        return int(exc.code or 0)
    try:
        problem = load_problem(args.problem)
    except GfoldProblemError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2

    from gnc_client.flight.guidance.gfold import solve_gfold  # heavy import after validation

    res = solve_gfold(problem)
    plot_path = args.plot
    if plot_path is None and not args.json:
        plot_path = args.problem.with_suffix(".png")
    if plot_path is not None:
        from gnc_client.flight.guidance.plot import plot_result

        try:
            plot_result(res, problem, plot_path)
        except OSError as exc:
            print(f"{prog}: error: cannot write plot {plot_path}: {exc.strerror or exc}",
                  file=sys.stderr)
            return 2
    if args.json:
        print(json.dumps(res.to_json_dict()))
    else:
        print(_summary(res, problem))
        if plot_path is not None:
            print(f"  plot            {plot_path}")
    return 0 if res.ok else 1


if __name__ == "__main__":
    sys.exit(main_gfold(sys.argv[1:], prog="python -m gnc_client.gfold_cli"))
