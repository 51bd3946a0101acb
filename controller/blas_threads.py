"""One BLAS thread in every process of the control path (the one home of this rule).

numpy and scipy call OpenBLAS, whose thread pool (one thread per core by default) takes over
matrix-vector products above its size threshold. On a 5 ms cycle that is a loss: waking the
pool's threads costs more than the product, and the preview MPC's per-cycle products (up to
1600 x 300) are above the threshold (docs/control.md, "Headroom": the bench's maxima with and
without the pool). The daemon's loop and solver processes and the controller benchmark call
:func:`single_threaded_blas` once at start.
"""

from __future__ import annotations

from threadpoolctl import threadpool_info, threadpool_limits


def single_threaded_blas() -> int:
    """Limit every BLAS/OpenMP thread pool loaded in this process to one thread.

    Process wide, until the process ends.

    Returns:
        The number of thread pools that were limited.
    """
    threadpool_limits(limits=1)
    return len(threadpool_info())


def blas_threads() -> int:
    """The largest thread count of the pools loaded in this process (1 once limited)."""
    return max((int(i["num_threads"]) for i in threadpool_info()), default=1)
