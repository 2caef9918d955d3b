"""Tests run on one thread per process: the suite must fit 2 cores, and OpenMP pools that
oversubscribe them spin far slower than one thread (seen here: 50x on a loaded machine)."""

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import torch  # noqa: E402

torch.set_num_threads(1)
