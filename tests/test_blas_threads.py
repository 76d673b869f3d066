"""The `tigerstripe` package pins BLAS to one thread unless the user chose: a standalone landing
and the same seed's campaign run (Dask workers are single-threaded) then agree bit for bit."""
import os
import subprocess
import sys

PROBE = ("import tigerstripe, os, numpy; "
         "print(os.environ['OPENBLAS_NUM_THREADS'], os.environ['OMP_NUM_THREADS'], os.environ['MKL_NUM_THREADS'])")


def _run(env):
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    return out.stdout.split()


def test_blas_threads_default_to_one():
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    assert _run(env) == ["1", "1", "1"]


def test_a_users_blas_threads_are_kept():
    env = dict(os.environ, OPENBLAS_NUM_THREADS="2", OMP_NUM_THREADS="3", MKL_NUM_THREADS="4")
    assert _run(env) == ["2", "3", "4"]
