"""Process-wide settings shared by every entry point (CLI, viewer, bench workers)."""

from __future__ import annotations

import functools
import os

__all__ = ["keep_freed_memory", "limit_blas_threads", "no_huge_pages", "one_malloc_arena",
           "product_threads", "release_freed_memory"]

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


# glibc mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD, _M_ARENA_MAX = -1, -2, -3, -8


@functools.cache
def _libc():
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        return ctypes.CDLL(name)
    except OSError:
        return None


def keep_freed_memory() -> bool:
    """Let glibc keep freed large blocks for reuse instead of unmapping them; True if set.

    A run on a large mesh allocates and frees arrays of tens of MB over and over; by
    default glibc maps each from the kernel and unmaps it when freed, so every new
    array is page-faulted again (at 618k vertices about 2.8 s of system time per CLI
    run, docs/ours-speed.md).  This raises the mmap threshold to its 32 MB maximum and
    the trim threshold to 1 GB: freed memory stays in the heap and is reused.  Peak
    RSS rose by 33 MB (3 %) at 618k in that measurement; :func:`release_freed_memory`
    hands the kept blocks back between phases.  A no-op returning False where glibc's
    ``mallopt`` is not available.
    """
    libc = _libc()
    mallopt = getattr(libc, "mallopt", None)
    if mallopt is None:
        return False
    ok = mallopt(_M_MMAP_THRESHOLD, 32 * 1024 * 1024)
    ok &= mallopt(_M_TRIM_THRESHOLD, 1024 * 1024 * 1024)
    ok &= mallopt(_M_TOP_PAD, 64 * 1024 * 1024)
    return bool(ok)


def one_malloc_arena() -> bool:
    """Let every thread allocate from glibc's main heap; True if set.

    By default each new thread that allocates gets a heap (arena) of its own, and what it
    frees there can only be reused by threads of that arena: the row blocks of the
    metrics and the mesh helpers (:func:`~carpal_denoise.mesh.topology.for_blocks`) left
    memory behind that the method could not reuse, and raised the peak of a 618k run by
    25 MB.  For a command whose threads only split array work (the CLI); no-op returning
    False without glibc.
    """
    mallopt = getattr(_libc(), "mallopt", None)
    return bool(mallopt(_M_ARENA_MAX, 1)) if mallopt is not None else False


def release_freed_memory() -> bool:
    """Return the free memory that glibc keeps (:func:`keep_freed_memory`) to the system.

    For the end of a phase whose temporaries the next phase will not reuse: what it
    keeps would otherwise add to the peak resident size.  True if glibc released any;
    False where ``malloc_trim`` is not available.
    """
    trim = getattr(_libc(), "malloc_trim", None)
    return bool(trim(0)) if trim is not None else False


def no_huge_pages() -> bool:
    """Stop numpy from asking the kernel for transparent huge pages; True if it did before.

    numpy marks every array of 4 MB or more ``MADV_HUGEPAGE``.  Where free memory is
    fragmented or the kernel (or, in a virtual machine, the host) must first back it, the
    first touch of each 2 MB page stalls: on the 2-core test VM a fresh 1 GB array took
    0.2-11.8 s to fill with huge pages and 0.4 s without, and a 618k ``ours`` run spent
    1-7 s of system time in faults, against 0.3 s without (its user time changed by
    less than the noise between runs).
    """
    try:
        from numpy._core import multiarray
    except ImportError:  # numpy < 2
        from numpy.core import multiarray
    setter = getattr(multiarray, "_set_madvise_hugepage", None)
    return bool(setter(False)) if setter is not None else False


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
