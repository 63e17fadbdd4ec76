"""One thread policy for the solvers: BLAS on one thread, numba on every core.

The per-pixel solvers are long runs of small matrix products (K x 3 and 3 x 3
per pixel, or (3, K) @ (K, P) in blocks that fit in cache), on which OpenBLAS's
threads cost more in start-up and contention than they gain, while the numba
kernels parallelise over pixels with ``prange`` and use the cores themselves.
Measured on the 2-core test machine (7 developers' processes beside it, load
8-11; ``estimate_normals`` on the DiLiGenT cat crop, 96 lights x 45,200 pixels,
best of 4, interleaved):

=====================  ==============  =============  ================
model                  BLAS default    BLAS 1 thread  BLAS 1, numba 1
=====================  ==============  =============  ================
lambertian             1070 ms         250 ms         211 ms
lambertian-robust      2317 ms         1445 ms        1222 ms
oren-nayar (scene)     10236 ms        9598 ms        11699 ms
=====================  ==============  =============  ================

So :func:`solver_threads` puts BLAS on one thread and leaves numba at its
default (one thread a core), which the Oren-Nayar kernels need; the Lambertian
paths use none of numba's threads (the official baseline's compiled pass runs on one).
The previous limits are restored on exit.

Since the noise model and the robust Lambertian fit were compiled too, an Oren-Nayar
estimate of the cat crop runs some 30 short parallel loops, and on the loaded machine
(other developers' processes, load 4 on its 2 cores) one numba thread beat two:
967 against 1184 ms, the best of 7 interleaved. On an idle machine two should win;
the default is left as it is.
"""

from __future__ import annotations

import contextlib
import sys
import threading

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["BLAS_THREADS", "solver_threads"]

_ACTIVE = threading.local()
"""The limits :func:`solver_threads` has set in this thread, if any."""

BLAS_THREADS = 1
"""BLAS threads during the per-pixel solves."""

_CONTROLLER: tuple = (None, None)
"""(``len(sys.modules)`` when it was made, threadpoolctl's ``ThreadpoolController``)."""


def _controller():
    """threadpoolctl's controller of the loaded thread pools, made again only after an import.

    Making one inspects every loaded shared library (0.9 ms, as long as the whole
    limit); a BLAS library only loads with a module, so while no module is
    imported the one made before still sees every pool.
    """
    global _CONTROLLER
    from threadpoolctl import ThreadpoolController

    modules, controller = _CONTROLLER
    if controller is None or modules != len(sys.modules):
        controller = ThreadpoolController()
        _CONTROLLER = (len(sys.modules), controller)
    return controller


@contextlib.contextmanager
def solver_threads(blas: int = BLAS_THREADS, numba_threads: int | None = None):
    """Run the enclosed solves with ``blas`` BLAS threads (and ``numba_threads`` numba threads).

    Parameters
    ----------
    blas : int
        BLAS threads (OpenBLAS, MKL, BLIS) while inside; restored on exit.
    numba_threads : int, optional
        numba threads while inside, when numba is loaded (it is not imported
        for this); restored on exit. Default: numba's own setting.

    References
    ----------
    .. [1] threadpoolctl (joblib developers): ``threadpool_limits``, which sets the
           BLAS libraries' thread counts at run time; https://github.com/joblib/threadpoolctl.
    .. [2] The measurements of this module's docstring (the thread policy they chose).

    Examples
    --------
    >>> import numpy as np
    >>> from threadpoolctl import threadpool_info
    >>> from photostereo.threads import solver_threads
    >>> def blas_threads():
    ...     return sorted({pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"})
    >>> before = blas_threads()
    >>> with solver_threads():
    ...     inside = blas_threads()
    >>> inside, blas_threads() == before
    ([1], True)
    """
    if getattr(_ACTIVE, "limits", None) == (blas, numba_threads):
        # Already inside the same limits (estimate_in_tiles around each band's solve_tile):
        # setting them again would inspect every loaded library once more per band.
        yield
        return
    numba = sys.modules.get("numba") if numba_threads is not None else None
    previous = numba.get_num_threads() if numba is not None else None
    outer = getattr(_ACTIVE, "limits", None)
    with _controller().limit(limits=blas, user_api="blas"):
        if numba is not None:
            numba.set_num_threads(numba_threads)
        _ACTIVE.limits = (blas, numba_threads)
        try:
            yield
        finally:
            _ACTIVE.limits = outer
            if numba is not None:
                numba.set_num_threads(previous)
