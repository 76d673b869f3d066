"""Navigation benchmarks: EKF update time vs map size, feature extraction + matching per frame.

Prints medians.  Navigation has to keep up with a camera at 2 Hz or faster, so each row also
prints the share of a 500 ms frame budget.  BLAS threads are pinned to one (set before numpy is
imported) because on a shared 2-core machine OpenBLAS' thread pool oversubscribes and turns a
1 ms solve into 100+ ms; run with BENCH_BLAS_THREADS=n to measure otherwise.

    .venv/bin/python bench/bench_navigation.py [--repeats 7] [--quick]
"""
from __future__ import annotations

import os

_threads = os.environ.get("BENCH_BLAS_THREADS", "1")
for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, _threads)

import argparse  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from gnc_client.flight.navigation import ekf_slam as E  # noqa: E402
from gnc_client.flight.navigation import features as F  # noqa: E402
from gnc_client.flight.navigation import models as M  # noqa: E402
from gnc_client.flight.navigation.geometry import matrix_to_quat, transform  # noqa: E402

FRAME_BUDGET_S = 0.5   # 2 Hz camera


def median_time(fn, repeats):
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def filter_state(n_landmarks, rng):
    R = np.diag([1.0, -1.0, -1.0])
    st = E.initial_state(0.0, [0.0, 0.0, 500.0], [2.0, 0.0, -10.0], matrix_to_quat(R))
    intr = M.CameraIntrinsics.from_fov(1024, 1024, np.radians(40))
    T = transform(np.eye(3), np.zeros(3))
    uv = rng.uniform(50, 974, size=(n_landmarks, 2))
    rng_m = rng.uniform(480, 520, size=n_landmarks)
    P_, GR, GW, RW = [], [], [], []
    for (u, v), r in zip(uv, rng_m):
        p, g_r, g_w = M.landmark_from_pixel_range(st.position_m, R, T, intr, (u, v), r)
        P_.append(p)
        GR.append(g_r)
        GW.append(g_w)
        RW.append(np.diag([1.0, 1.0, 4.0]))
    st = E.add_landmarks(st, np.arange(n_landmarks), np.array(P_), np.array(GR), np.array(GW), np.array(RW))
    return st, intr, T


def bench_filter(repeats):
    rng = np.random.default_rng(0)
    print("EKF-SLAM (state 15 + 3N)                         median ms   share of 500 ms")
    base = None
    for n in (50, 100, 200):
        st, intr, T = filter_state(n, rng)
        uv, _, _, _ = M.pinhole_model_batch(st.position_m, st.R_scene_body, st.landmarks_m, T, intr)
        y = uv + rng.normal(size=uv.shape)
        f, w = np.array([0.0, 0.0, 0.1]), np.zeros(3)
        g = lambda p: np.array([0.0, 0.0, -0.1136])
        def chained():                     # 0.5 s of a 100 Hz IMU, sample by sample
            s = st
            for _ in range(50):
                s = E.predict(s, f, w, 0.01, g)

        batch = [(f, w, 0.01)] * 50        # the same 0.5 s, one covariance update
        t_pred = median_time(chained, repeats) / 50
        t_batch = median_time(lambda: E.predict_many(st, batch, g), repeats)
        t_all = median_time(lambda: E.observe_pinhole(st, st.landmark_ids, y, intr, T, 1.0), repeats)
        k = min(n, 60)
        t_60 = median_time(lambda: E.observe_pinhole(st, st.landmark_ids[:k], y[:k], intr, T, 1.0), repeats)
        base = base or t_all
        print(f"  N={n:3d}  IMU predict, per sample                {t_pred * 1e3:8.3f}   {t_pred / FRAME_BUDGET_S:6.1%}")
        print(f"  N={n:3d}  IMU predict_many, 50 samples (0.5 s)   {t_batch * 1e3:8.3f}   {t_batch / FRAME_BUDGET_S:6.1%}"
              f"   (50 x predict) / predict_many = {50 * t_pred / t_batch:.2f}")
        print(f"  N={n:3d}  pinhole update, all {n:3d} observed      {t_all * 1e3:8.2f}   {t_all / FRAME_BUDGET_S:6.1%}"
              f"   x{t_all / base:.1f} vs N=50")
        print(f"  N={n:3d}  pinhole update, {k:3d} observed          {t_60 * 1e3:8.2f}   {t_60 / FRAME_BUDGET_S:6.1%}")


def bench_features(repeats, sizes):
    rng = np.random.default_rng(1)
    print("features: detect new frame + ratio test + RANSAC (previous kept)  median ms  share of 500 ms  ratio vs ORB")
    for size in sizes:
        img = np.zeros((size, size), np.float32)
        for s, wgt in ((1, 1.0), (3, 1.5), (9, 2.0)):
            img += wgt * cv2.GaussianBlur(rng.normal(size=(size, size)).astype(np.float32), (0, 0), s)
        a = F.to_uint8(img)
        H = np.array([[1.01, 0.01, 3.0], [-0.01, 1.0, -2.0], [0.0, 0.0, 1.0]])
        b = cv2.warpPerspective(a, H, (size, size))
        orb_t = None
        for name in F.DETECTORS:
            cfg = F.FeatureConfig(detector=name)
            det = F.make_detector(cfg)
            fa = F.detect(a, cfg, det)

            def step():
                fb = F.detect(b, cfg, det)          # one new frame per step, the previous is kept
                return F.match_frames(fa, fb, cfg)

            t = median_time(step, repeats)
            n = len(step())
            orb_t = orb_t or t
            print(f"  {size:4d}^2  {name:5s}  {n:5d} inliers                    {t * 1e3:8.1f}   {t / FRAME_BUDGET_S:6.1%}"
                  f"          x{t / orb_t:.2f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--quick", action="store_true", help="512^2 only, 3 repeats")
    args = ap.parse_args()
    reps = 3 if args.quick else args.repeats
    print(f"BLAS threads: {os.environ['OPENBLAS_NUM_THREADS']}  OpenCV threads: {cv2.getNumThreads()}")
    bench_filter(reps)
    bench_features(reps, (512,) if args.quick else (512, 1024))


if __name__ == "__main__":
    main()
