"""Test-wide settings: one BLAS thread per process.

The suite runs with ``pytest -n 2`` on two cores; multi-threaded BLAS in each
worker would oversubscribe them many times over.  Set before numpy is imported.
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
