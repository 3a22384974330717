"""Test-session set-up: single-threaded BLAS before numpy loads (the estimator's dense
systems are small; threaded BLAS on a 2-core CI machine is many times slower)."""
import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
os.environ.setdefault("MPLBACKEND", "Agg")
