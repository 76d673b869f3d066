"""Benchmark of one HDA cycle on a 256 x 256 map (budget: 150 ms median), and of the robust fit.

    .venv/bin/python bench/bench_hazard.py            # cycle, stages, LMedS, LS-vs-LMedS accuracy
    .venv/bin/python bench/bench_hazard.py --gfold    # + G-FOLD agreement of the reach ellipse (7x7 sites, ~1 min)

Prints medians over repeats and ratios against baselines measured in the same
run: the 150 ms budget, a per-cell Python loop of np.linalg.lstsq (the naive
way to fit footprint planes), and the fast LS fit against LMedS.
The scene is synthetic (numpy only): a gently undulating plain with a 20 deg
ramp, hemispherical blocks, lidar returns with noise, dropouts and spikes, a
shaded 512 x 512 camera image with cast shadows and a 320 x 256 thermal image.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gnc_client.flight.hazard import (GridSpec, HdaParams, ImageObservation, LanderParams, ReachParams,  # noqa: E402
                               assess, default_rules, evaluate, fit_planes_lmeds, fit_planes_ls, fuse_safety,
                               grid_points, reachability_map, science_map, select_target)
from gnc_client.flight.hazard.camera import camera_variance_map, detect_blocks_shadow  # noqa: E402
from gnc_client.flight.hazard.thermal import detect_blocks_thermal, thermal_variance_map  # noqa: E402

CELL = 0.5
N_CELLS = 256
LANDER = LanderParams(footprint_radius_m=2.0, tip_over_slope_rad=np.radians(12.0), clearance_m=0.4)


def terrain(x, y, blocks):
    z = 0.4 * np.sin(x / 9.0) * np.cos(y / 13.0) + 0.02 * x
    ramp = x < -30.0
    z = np.where(ramp, z + np.tan(np.radians(20.0)) * (-30.0 - x), z)
    for bx, by, r in blocks:
        z = np.maximum(z, np.sqrt(np.maximum(r * r - (x - bx) ** 2 - (y - by) ** 2, 0.0)))
    return z


def nadir(n_px_x, n_px_y, gsd, alt):
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.0, 0.0, alt]
    return T, alt / gsd, (n_px_x - 1) / 2.0, (n_px_y - 1) / 2.0


def make_scene(rng):
    blocks = [(rng.uniform(-60, 60), rng.uniform(-60, 60), rng.uniform(0.5, 1.8)) for _ in range(40)]
    # lidar: one return per cell on average, 3 cm noise, 1 % dropouts, 0.5 % spikes
    n = N_CELLS * N_CELLS
    half = 0.5 * N_CELLS * CELL
    xy = rng.uniform(-half, half, (n, 2))
    z = terrain(xy[:, 0], xy[:, 1], blocks) + rng.normal(0, 0.03, n)
    spikes = rng.random(n) < 0.005
    z[spikes] += rng.uniform(-3, 3, spikes.sum())
    cloud = np.column_stack([xy, z])
    cloud[rng.random(n) < 0.01] = np.nan
    # camera: 512 px at 0.25 m, Lambertian shading plus cast shadows (heightfield march)
    sun_az, sun_el = np.radians(135.0), np.radians(20.0)
    sun = np.array([np.cos(sun_el) * np.cos(sun_az), np.cos(sun_el) * np.sin(sun_az), np.sin(sun_el)])
    T, f, cx, cy = nadir(512, 512, 0.25, 300.0)
    u = np.arange(512)
    X, Y = np.meshgrid((u - cx) * 0.25, -(u - cy) * 0.25)
    H = terrain(X, Y, blocks)
    gy, gx = np.gradient(H, -0.25, 0.25)
    nrm = np.stack([-gx, -gy, np.ones_like(H)]) / np.sqrt(gx ** 2 + gy ** 2 + 1)
    lam = np.maximum(np.tensordot(sun, nrm, axes=(0, 0)), 0.0)
    lit = np.ones_like(H, dtype=bool)
    for k in range(1, 40):
        t = 0.25 * k
        lit &= ~(terrain(X + t * np.cos(sun_az), Y + t * np.sin(sun_az), blocks) > H + t * np.tan(sun_el) + 1e-6)
    img = 0.8 * lam * lit + 0.01 + rng.normal(0, 0.003, H.shape)
    camera = ImageObservation(img, f, f, cx, cy, T)
    # thermal: 320 x 256 at 0.5 m, 75 K plain, blocks 3 K colder, 50 mK noise
    T2, f2, cx2, cy2 = nadir(320, 256, 0.5, 300.0)
    X2, Y2 = np.meshgrid((np.arange(320) - cx2) * 0.5, -(np.arange(256) - cy2) * 0.5)
    th = 75.0 + rng.normal(0, 0.05, X2.shape)
    for bx, by, r in blocks:
        th[np.hypot(X2 - bx, Y2 - by) < r] -= 3.0
    thermal = ImageObservation(th, f2, f2, cx2, cy2, T2)
    return cloud, camera, thermal, sun, blocks


CPU_MS: dict[int, float] = {}


def median_ms(fn, repeats):
    """Median wall time in ms (and the median process CPU time, kept in CPU_MS[id(fn)])."""
    ts, cs = [], []
    out = None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        ts.append(1e3 * (time.perf_counter() - t0))
        cs.append(1e3 * (time.process_time() - c0))
    CPU_MS[id(fn)] = statistics.median(cs)
    return statistics.median(ts), out


def load_note() -> str:
    try:
        import os

        one, _, _ = os.getloadavg()
        return f"load average {one:.1f} on {os.cpu_count()} CPUs"
    except OSError:
        return "load unknown"


def naive_ls_per_cell(elev, n_cells=1024):
    """Baseline: a Python loop with np.linalg.lstsq per cell (timed on n_cells, per cell)."""
    r = int(LANDER.footprint_radius_m / CELL)
    di, dj = np.mgrid[-r:r + 1, -r:r + 1]
    keep = di ** 2 + dj ** 2 <= r * r
    di, dj = di[keep], dj[keep]
    A = np.column_stack([dj * CELL, di * CELL, np.ones(di.size)])
    t0 = time.perf_counter()
    k = 0
    for i in range(r, elev.shape[0] - r):
        for j in range(r, elev.shape[1] - r):
            zz = elev[i + di, j + dj]
            ok = np.isfinite(zz)
            np.linalg.lstsq(A[ok], zz[ok], rcond=None)
            k += 1
            if k >= n_cells:
                return (time.perf_counter() - t0) / k
    return (time.perf_counter() - t0) / max(k, 1)


def naive_lmeds_per_cell(elev, n_cells=128, trials=35):
    """Baseline: LMedS written per cell in Python (same trials, median, no refit), per cell."""
    r = int(LANDER.footprint_radius_m / CELL)
    di, dj = np.mgrid[-r:r + 1, -r:r + 1]
    keep = di ** 2 + dj ** 2 <= r * r
    di, dj = di[keep], dj[keep]
    A = np.column_stack([dj * CELL, di * CELL, np.ones(di.size)])
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    k = 0
    for i in range(r, elev.shape[0] - r):
        for j in range(r, elev.shape[1] - r):
            zz = elev[i + di, j + dj]
            best = np.inf
            for _ in range(trials):
                idx = rng.choice(di.size, 3, replace=False)
                try:
                    coef = np.linalg.solve(A[idx], zz[idx])
                except np.linalg.LinAlgError:
                    continue
                med = np.nanmedian((zz - A @ coef) ** 2)
                best = min(best, med)
            k += 1
            if k >= n_cells:
                return (time.perf_counter() - t0) / k
    return (time.perf_counter() - t0) / max(k, 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--gfold", action="store_true", help="also run the 7x7 G-FOLD agreement check")
    args = ap.parse_args()
    rng = np.random.default_rng(20261214)
    cloud, camera, thermal, sun, blocks = make_scene(rng)
    grid = GridSpec.centred((0.0, 0.0), CELL, (N_CELLS, N_CELLS))
    reach = ReachParams(a_max_along_m_per_s2=0.6, a_max_cross_m_per_s2=0.6)
    params = HdaParams(reach=reach)
    kw = dict(grid=grid, lander=LANDER, position_m=[0.0, 0.0, 300.0], velocity_m_per_s=[1.0, 0.5, -5.0],
              current_target_m=[5.0, 5.0, 0.0], point_clouds_scene_m=cloud, camera=camera, thermal=thermal,
              sun_dir_scene=sun, plume_sources_m=[[40.0, -30.0]], exclusion_radius_m=15.0, params=params)
    assess(**kw)  # warm-up (imports, caches)
    print(f"({load_note()}; wall times are medians, CPU = process time of the same calls)")
    cycle = lambda: assess(**kw)  # noqa: E731
    cyc, (maps, dec) = median_ms(cycle, args.repeats)
    print(f"HDA cycle 256x256 (grid + LS fit + camera var/blocks + thermal var/blocks + fuzzy x3 + fusion + "
          f"reach + science + goodness + retarget): median {cyc:.1f} ms wall ({CPU_MS[id(cycle)]:.1f} ms CPU) "
          f"over {args.repeats}; budget 150 ms -> ratio {cyc / 150.0:.2f}")
    print(f"  blocks found {len(maps.blocks)} (planted {len(blocks)}), decision: {dec.reason}")

    # Stage breakdown (medians)
    rules = default_rules()
    stages = [
        ("gridding", lambda: grid_points(cloud, grid)),
        ("LS plane fit", lambda: fit_planes_ls(elev, CELL, LANDER.footprint_radius_m)),
        ("camera variance", lambda: camera_variance_map(camera, grid, LANDER.footprint_radius_m, elevation_m=elev)),
        ("shadow blocks", lambda: detect_blocks_shadow(camera, sun)),
        ("thermal var+blocks", lambda: (thermal_variance_map(thermal, grid, LANDER.footprint_radius_m),
                                        detect_blocks_thermal(thermal))),
        ("lidar fuzzy (16 rules)", lambda: evaluate(rules.rulebases["lidar"], ls.slope_rad / LANDER.tip_over_slope_rad,
                                                    ls.roughness_m / LANDER.clearance_m)),
        ("goodness fuzzy (48 rules)", lambda: evaluate(rules.rulebases["goodness"], maps.safety,
                                                       maps.reach_distance, maps.science)),
        ("fusion", lambda: fuse_safety([maps.safety_lidar, maps.safety_camera, maps.safety_thermal],
                                       [maps.lidar_valid, maps.camera_valid, maps.thermal_valid])),
        ("reach+science", lambda: (reachability_map(grid, [0, 0, 300.0], [1, 0.5, -5.0], 0.0, reach),
                                   science_map(grid, [[40.0, -30.0]], exclusion_radius_m=15.0))),
        ("retarget", lambda: select_target(maps, [5.0, 5.0, 0.0])),
    ]
    elev, _ = grid_points(cloud, grid)
    ls = fit_planes_ls(elev, CELL, LANDER.footprint_radius_m)
    parts = []
    for name, fn in stages:
        w, _ = median_ms(fn, args.repeats)
        parts.append(f"{name} {w:.1f}/{CPU_MS[id(fn)]:.1f}")
        if name == "LS plane fit":
            ls_ms = w
    print(f"  ({load_note()})")
    print("  stages, median ms wall/CPU: " + ", ".join(parts))

    # Robust fit on the same map, and the baselines
    lm_rep = max(3, args.repeats // 5)
    lmf = lambda: fit_planes_lmeds(elev, CELL, LANDER.footprint_radius_m, np.random.default_rng(1))  # noqa: E731
    lm_ms, lm = median_ms(lmf, lm_rep)
    naive_s = naive_ls_per_cell(elev)
    naive_ms = naive_s * N_CELLS * N_CELLS * 1e3
    naive_lm_ms = naive_lmeds_per_cell(elev) * N_CELLS * N_CELLS * 1e3
    print(f"LMedS robust fit 256x256 (35 trials, LS refit): median {lm_ms:.0f} ms wall "
          f"({CPU_MS[id(lmf)]:.0f} ms CPU) over {lm_rep}; "
          f"LMedS / LS = {lm_ms / ls_ms:.0f}x")
    print(f"baselines, per-cell Python loops timed on a few hundred cells and scaled to 256x256: "
          f"np.linalg.lstsq {naive_ms:.0f} ms (vectorised LS {naive_ms / ls_ms:.0f}x faster); "
          f"LMedS {naive_lm_ms / 1e3:.0f} s (vectorised LMedS {naive_lm_ms / lm_ms:.0f}x faster)")

    # Accuracy on terrain with outliers: a 7 deg plane, 30 % spikes
    i, j = np.mgrid[0:N_CELLS, 0:N_CELLS]
    g = np.tan(np.radians(7.0))
    plane = g * (0.6 * j + 0.8 * i) * CELL
    r2 = np.random.default_rng(5)
    out = r2.random(plane.shape) < 0.3
    noisy = plane + r2.normal(0, 0.01, plane.shape)
    noisy[out] += r2.choice([-1, 1], out.sum()) * r2.uniform(0.3, 2.0, out.sum())
    e_ls = np.abs(np.degrees(fit_planes_ls(noisy, CELL, 2.0).slope_rad) - 7.0)[8:-8, 8:-8]
    e_lm = np.abs(np.degrees(fit_planes_lmeds(noisy, CELL, 2.0, np.random.default_rng(2)).slope_rad) - 7.0)[8:-8, 8:-8]
    print(f"slope error with 30 % outliers (deg): LS median {np.median(e_ls):.2f} / p95 {np.percentile(e_ls, 95):.2f}; "
          f"LMedS median {np.median(e_lm):.3f} / p95 {np.percentile(e_lm, 95):.3f}; "
          f"LS/LMedS median error ratio {np.median(e_ls) / max(np.median(e_lm), 1e-9):.0f}x")
    agree = np.abs(np.degrees(ls.slope_rad - lm.slope_rad))[8:-8, 8:-8]
    print(f"LS vs LMedS slope on the benchmark terrain (0.5 % spikes): median |diff| {np.nanmedian(agree):.3f} deg, "
          f"p99 {np.nanpercentile(agree, 99):.2f} deg")

    if args.gfold:
        from dataclasses import replace

        from gnc_client.flight.guidance import load_problem
        from gnc_client.flight.hazard import gfold_agreement
        from gnc_client.flight.hazard.reachability import classify, reach_distance, reach_ellipse

        prob = load_problem(ROOT / "scenes" / "guidance" / "enceladus_terminal_descent.toml")
        prob = replace(prob, intervals=30)
        for pos, vel, mass in (([0.0, 0.0, 300.0], [4.0, 2.0, -6.0], 1150.0),
                               ([0.0, 0.0, 60.0], [15.0, 0.0, -5.0], 1100.0)):
            # One 7x7 grid of sites spanning +-1.2 semi-axes of the unshrunk ellipse; G-FOLD once per
            # site, then every shrink factor is scored against the same feasibility.
            prm1 = ReachParams.from_lander(prob.thrust_max_N, mass, np.radians(prob.pointing_max_deg), shrink=1.0)
            ell = reach_ellipse(np.array(pos), np.array(vel), 0.0, prm1)
            cross = np.array([-ell.along_hat[1], ell.along_hat[0]])
            s = np.linspace(-1.2, 1.2, 7)
            sites = np.array([ell.centre_m + a * ell.semi_along_m * ell.along_hat + c * ell.semi_cross_m * cross
                              for a in s for c in s])
            t0 = time.perf_counter()
            rep = gfold_agreement(prob, pos, vel, mass, sites, prm1)
            print(f"G-FOLD on 7x7 sites around p={pos} v={vel} (N=30): feasible {rep.feasible.sum()}/49 "
                  f"({time.perf_counter() - t0:.0f} s)")
            for shrink in (1.0, 0.5, 0.25):
                prm = replace(prm1, shrink=shrink)
                cls = classify(reach_distance(sites, reach_ellipse(np.array(pos), np.array(vel), 0.0, prm)),
                               prm.r_limit)
                isr = cls == 2
                rate = rep.feasible[isr].mean() if isr.any() else float("nan")
                overall = np.mean((cls != 0) == rep.feasible)
                print(f"  shrink {shrink}: {isr.sum()} R sites, fraction of R that G-FOLD reaches {rate:.2f}, "
                      f"overall agreement (R or M vs feasible) {overall:.2f}")

if __name__ == "__main__":
    main()
