"""One BLAS thread: the project's matrices are small (3 to 8 states).

On them OpenBLAS's worker threads cost far more than they bring, and on a loaded machine they
spin for cores others hold: the start-up stability check (a few dozen 6x6 ``expm``) took 1-2 s
on the shared 2-core development machine instead of 20 ms, and each process of a parallel run
would multiply its threads. numpy and scipy each bundle an OpenBLAS: one that is not loaded yet
reads ``OPENBLAS_NUM_THREADS`` when it is; one already loaded (numpy imported before eha_hil)
is limited through threadpoolctl (the joblib/scikit-learn project's). ``EHA_HIL_BLAS_THREADS``
sets another count.
"""

from __future__ import annotations

import os
import sys

BLAS_THREADS = os.environ.get("EHA_HIL_BLAS_THREADS", "1")
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, BLAS_THREADS)

if "numpy" in sys.modules or "scipy" in sys.modules:
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:     # a speed-up, never a reason not to run
        pass
    else:
        threadpool_limits(limits=int(BLAS_THREADS), user_api="blas")
