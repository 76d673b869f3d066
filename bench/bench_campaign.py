"""Campaign scaling: the same N landings on 1 worker and on K workers (Dask LocalCluster).

    python bench/bench_campaign.py [--scene scenes/test_small.toml] [--runs 8] [--workers 2] [--embedded]

All runs share one sensor server started here (as `tigerstripe campaign --server` does), so the
figure is the GN&C side's scaling; with --embedded each run starts its own server child process
instead (the campaign's default), so rendering scales with the workers too. Prints the wall time of each configuration and the speed-up
(target: 8 runs on 2 workers at least 1.6x faster than on 1 worker).
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gnc_client.campaign import run_campaign  # noqa: E402
from gnc_client.embedded_server import free_port_block  # noqa: E402
from scenes.schema import load_scene  # noqa: E402
from sensor_server.app import build_backends  # noqa: E402
from sensor_server.daemon import start_in_thread  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "test_small.toml"))
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--embedded", action="store_true", help="one embedded server per run, not one shared server")
    a = ap.parse_args()
    if a.runs < 1 or a.workers < 2:
        ap.error(f"--runs must be >= 1 and --workers >= 2 (got {a.runs}, {a.workers})")
    daemon, server = None, None
    if not a.embedded:
        base = free_port_block()
        daemon = start_in_thread(build_backends(load_scene(a.scene)), base_port=base)
        server = f"127.0.0.1:{base}"
    print(f"scene {a.scene}, {a.runs} runs, {'an embedded server per run' if a.embedded else 'one shared server'}, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    try:
        times = {}
        for k in (1, a.workers):
            out = Path(tempfile.mkdtemp(prefix=f"bench-campaign-{k}-"))
            t0 = time.perf_counter()
            stats = run_campaign(a.scene, a.runs, out, workers=k, server=server, progress=False)
            times[k] = time.perf_counter() - t0
            print(f"workers={k}: {a.runs} runs in {times[k]:.1f} s ({times[k] / a.runs:.1f} s per run), "
                  f"success {stats['successes']}/{stats['runs']}")
        print(f"speed-up {a.workers} workers vs 1: {times[1] / times[a.workers]:.2f}x (target >= 1.6x)")
    finally:
        if daemon is not None:
            daemon.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
