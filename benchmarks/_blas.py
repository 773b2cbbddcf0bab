"""One BLAS thread per process, for the benchmarks: the systems solved are small, and
threaded BLAS on a shared machine slows everything down.  Import before numpy."""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
