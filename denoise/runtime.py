"""Process-wide settings shared by every entry point (CLI, viewer, bench workers)."""

from __future__ import annotations

import os

__all__ = ["limit_blas_threads", "product_threads"]

#: Environment variable: threads for the large sparse products of ``ours`` (default: up to 2).
THREADS_ENV = "CARPAL_DENOISE_THREADS"


def limit_blas_threads() -> int:
    """Use one BLAS thread unless ``OPENBLAS_NUM_THREADS`` says otherwise; return the count.

    The methods' hot loops are sparse products and vector updates on at most a few
    million numbers, where OpenBLAS threads gain nothing; with several methods running
    at once (viewer workers, bench processes) they oversubscribe the cores: on the 2-core
    test machine they made scipy's ``cg`` take seconds instead of 0.06 s.  One count in
    every entry point also keeps reductions in one order, so the viewer's numbers equal
    the CLI's to the last digit.  The environment variable reaches worker processes;
    threadpoolctl applies the limit to this process, where numpy is already loaded.
    """
    n = os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    try:
        count = max(1, int(n))
    except ValueError:
        count = 1
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(count, user_api="blas")
    except ImportError:
        pass
    return count


def product_threads() -> int:
    """Threads that one large sparse product may use (:func:`carpal_denoise.method.solve.add_product`).

    ``CARPAL_DENOISE_THREADS`` if set (``1`` turns the split off), else the smaller of
    2 and the number of CPUs.  Unlike OpenBLAS threads these are plain worker threads
    that wait without spinning, so a busy machine costs them the split's gain at most.
    A split product gives bit-identical results: every row is summed by one thread, in
    the same order.
    """
    value = os.environ.get(THREADS_ENV)
    if value is None:
        return min(2, os.cpu_count() or 1)
    try:
        return max(1, int(value))
    except ValueError:
        return 1
