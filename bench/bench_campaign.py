"""Campaign throughput: landings per hour of N landings on K workers (Dask LocalCluster).

    python bench/bench_campaign.py [--scene scenes/baghdad_sulcus.toml] [--runs 10] [--workers 2]
                                   [--shared-server] [--speedup]

Each run starts its own embedded sensor server child process (the campaign's default), so
rendering scales with the workers; with --shared-server all runs share one server started here
(as `tigerstripe campaign --server` does). Prints the campaign's wall time, landings per hour
(target: >= 30 for 10 default-scene runs on 2 workers of this 2-core machine), the success
rate and the runs' mean real-time factor (simulated / wall time of each loop). --speedup also
runs the same campaign on 1 worker and prints the speed-up (the GN&C side's scaling).
A default-scene landing takes minutes of wall time: try the script on scenes/test_small.toml
with --runs 2 first.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gnc_client.campaign import read_results, run_campaign  # noqa: E402
from gnc_client.embedded_server import free_port_block  # noqa: E402
from scenes.schema import load_scene  # noqa: E402


def one_campaign(scene: str, runs: int, workers: int, server: str | None) -> dict:
    """Run it in a fresh directory; wall time, landings per hour and the run records."""
    out = Path(tempfile.mkdtemp(prefix=f"bench-campaign-{workers}-"))
    t0 = time.perf_counter()
    stats = run_campaign(scene, runs, out, workers=workers, server=server, progress=False)
    wall = time.perf_counter() - t0
    records = read_results(out)
    rtf = [r["sim_time_s"] / r["wall_time_s"] for r in records
           if r.get("sim_time_s") and r.get("wall_time_s")]
    return {"wall_s": wall, "per_hour": 3600.0 * runs / wall, "successes": stats["successes"],
            "runs": stats["runs"], "rtf_mean": statistics.fmean(rtf) if rtf else float("nan"), "out": out}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "baghdad_sulcus.toml"))
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--shared-server", action="store_true", help="one server for all runs, not one per run")
    ap.add_argument("--speedup", action="store_true", help="also run on 1 worker and print the speed-up")
    a = ap.parse_args(argv)
    if a.runs < 1 or a.workers < 1:
        ap.error(f"--runs and --workers must be >= 1 (got {a.runs}, {a.workers})")
    if not Path(a.scene).is_file():
        ap.error(f"--scene {a.scene!r}: no such file")
    daemon, server = None, None
    if a.shared_server:
        from sensor_server.app import build_backends
        from sensor_server.daemon import start_in_thread

        base = free_port_block()
        daemon = start_in_thread(build_backends(load_scene(a.scene)), base_port=base)
        server = f"127.0.0.1:{base}"
    print(f"scene {a.scene}, {a.runs} runs on {a.workers} workers, "
          f"{'one shared server' if a.shared_server else 'an embedded server per run'}; "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at start", flush=True)
    try:
        res = {}
        for k in ([1] if a.speedup and a.workers != 1 else []) + [a.workers]:
            res[k] = r = one_campaign(a.scene, a.runs, k, server)
            print(f"workers={k}: {a.runs} runs in {r['wall_s']:.1f} s: {r['per_hour']:.1f} landings per hour; "
                  f"success {r['successes']}/{r['runs']}; mean real-time factor of a run {r['rtf_mean']:.2f}; "
                  f"results in {r['out']}", flush=True)
        print(f"landings per hour on {a.workers} workers: {res[a.workers]['per_hour']:.1f} "
              f"(target >= 30 for 10 default runs on 2 workers); load average at the end {os.getloadavg()[0]:.1f}")
        if 1 in res and a.workers != 1:
            print(f"speed-up {a.workers} workers vs 1: {res[1]['wall_s'] / res[a.workers]['wall_s']:.2f}x")
    finally:
        if daemon is not None:
            daemon.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
