"""The velocity aid's ICP against open3d's registration_icp: time and repeatability.

    .venv/bin/python bench/bench_icp.py [--repeats 6]

Two clouds of an analytic undulating surface (14,400 points, 5 cm noise, a known small motion).
Prints the median time of each over the repeats, their ratio, the error of each transform, and
how many distinct transforms (by their bytes) the repeats gave: a run must give the same bytes
for the same seed, so an ICP whose transform changes from call to call cannot serve the filter.
"""
from __future__ import annotations

import argparse
import hashlib
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gnc_client.flight.navigation.icp import point_to_plane_icp  # noqa: E402
from scenes.rotations import so3_exp  # noqa: E402


def clouds():
    rng = np.random.default_rng(1)
    x, y = np.meshgrid(np.linspace(-50, 50, 120), np.linspace(-50, 50, 120))
    z = 3 * np.sin(x / 7) + 2 * np.cos(y / 5) + rng.normal(size=x.shape) * 0.05
    target = np.column_stack([x.ravel(), y.ravel(), z.ravel() + 300])
    R, t = so3_exp(np.array([0.01, -0.02, 0.005])), np.array([0.8, -0.5, 0.3])
    source = (target - t) @ R + rng.normal(size=target.shape) * 0.05    # R source + t = target
    return source, target, R, t


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeats", type=int, default=6)
    a = p.parse_args()
    if a.repeats < 2:
        p.error(f"--repeats must be >= 2, got {a.repeats}")
    src, tgt, R, t = clouds()
    results = {}

    def ours():
        r = point_to_plane_icp(src, tgt, iterations=30)
        return r.R, r.t

    runners = {"project (scipy cKDTree)": ours}
    try:
        import open3d as o3d

        reg = o3d.pipelines.registration

        def theirs():
            ps = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
            pt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
            pt.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=10))
            r = reg.registration_icp(ps, pt, 2.0, np.eye(4), reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=0.3)),
                                     reg.ICPConvergenceCriteria(1e-9, 1e-9, 30))
            T = np.asarray(r.transformation)
            return T[:3, :3].copy(), T[:3, 3].copy()

        runners[f"open3d {o3d.__version__} registration_icp"] = theirs
    except ImportError as exc:
        print(f"open3d not importable: {exc}")
    for name, fn in runners.items():
        times, digests, errs = [], set(), []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            Rr, tr = fn()
            times.append(time.perf_counter() - t0)
            digests.add(hashlib.sha256(Rr.tobytes() + tr.tobytes()).hexdigest())
            errs.append(float(np.linalg.norm(tr - t)))
        results[name] = statistics.median(times)
        print(f"{name:38s} median {results[name] * 1e3:7.1f} ms, translation error {max(errs) * 100:.2f} cm, "
              f"{len(digests)} distinct transform(s) in {a.repeats} runs")
    names = list(results)
    if len(names) == 2:
        print(f"time ratio (open3d / project): {results[names[1]] / results[names[0]]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
