"""Background work of the viewer: mesh loading, noise, method runs.

Each job is a plain generator or function (testable without Qt) wrapped in a superqt
worker.  :class:`JobRunner` keeps at most one live job per key; starting a key again
cancels the stale job, whose late signals are then ignored (a token per start).
Workers never touch VTK: results travel to the GUI thread as signal arguments.

PySide6's ``QThreadPool.start`` hands a runnable to C++; one that does not delete
itself (``autoDelete`` off, needed for a safe ``tryTake``) is then kept, with its
arguments (meshes, noisy cases), for the life of the pool.  The runner deletes each
worker itself once it is done (:func:`shiboken6.delete`), so memory stays flat over
thousands of runs.
"""

from __future__ import annotations

import contextlib
import inspect
import time
import traceback
from collections.abc import Callable

import shiboken6
from PySide6.QtCore import QObject, QThread, QThreadPool, Signal
from PySide6.QtCore import Slot as QtSlot
from superqt.utils import GeneratorWorker, WorkerBase, create_worker

from carpal_denoise.mesh.validate import MeshError

from .jobs import load_job, noise_job, report_job, slot_args, slot_job, tune_job

#: A finished worker is deleted this long after its ``finished`` signal (its thread is then
#: long out of ``run``), or at once when no pool thread is busy.
RELEASE_AFTER_S = 2.0

__all__ = ["JobRunner", "load_job", "noise_job", "report_job", "slot_args", "slot_job", "tune_job"]


def _message(exc: BaseException) -> str:
    """One line for the error dialog; a traceback only for unexpected errors."""
    if isinstance(exc, MeshError):
        return str(exc)
    tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__, limit=-3))
    return f"{type(exc).__name__}: {exc}\n\n{tb}"


class _ClosingGeneratorWorker(GeneratorWorker):
    """A generator worker that closes its generator on its own thread when it stops.

    superqt's worker only stops iterating on ``quit()``; closing here runs the method's
    ``finally`` blocks at once, off the GUI thread, instead of whenever the
    generator is garbage-collected.  The generator is the one :func:`_owning` made
    and kept (superqt's own attributes are not read).
    """

    def __init__(self, func, *args, **kwargs):
        self.owned: list = []
        super().__init__(_owning(func, self.owned), *args, **kwargs)

    def work(self):
        try:
            return super().work()
        finally:
            for gen in self.owned:
                gen.close()


def _owning(func: Callable, owned: list) -> Callable:
    """A generator function delegating to ``func``'s generator, which it appends to ``owned``."""

    def make(*args, **kwargs):
        gen = func(*args, **kwargs)
        owned.append(gen)
        return (yield from gen)

    return make


class JobRunner(QObject):
    """Starts keyed jobs on its own thread pool and reports on the GUI thread.

    Signals carry the job key; results of a job superseded by a newer start of the
    same key, or cancelled, are dropped.

    Parameters
    ----------
    parent : QObject, optional
    threads : int, optional
        Pool size; the number of cores (at least 2) by default.
    """

    progressed = Signal(str, object)  # key, Progress
    returned = Signal(str, object)  # key, return value
    failed = Signal(str, str)  # key, message
    idle = Signal()  # no live job is left
    worker_finished = Signal(str, float)  # key, time.perf_counter() on the GUI thread

    def __init__(self, parent: QObject | None = None, *, threads: int | None = None):
        super().__init__(parent)
        self.pool = QThreadPool(self)
        self.pool.setMaxThreadCount(threads or max(2, QThread.idealThreadCount()))
        self._live: dict[str, tuple[int, WorkerBase, _Relay]] = {}
        self._workers: set[WorkerBase] = set()  # strong references until each finishes
        self._done: list[tuple[float, WorkerBase]] = []  # finished, to delete (see release)
        self._token = 0

    def start(self, key: str, func: Callable, *args, priority: int = 0) -> None:
        """Run ``func(*args)`` (a generator function or a function) as job ``key``.

        A higher ``priority`` runs sooner when all threads are busy.
        """
        self.cancel(key)
        self._token += 1
        worker = create_worker(func, *args, _start_thread=False, _ignore_errors=True,
                               _worker_class=_ClosingGeneratorWorker
                               if inspect.isgeneratorfunction(func) else None)
        worker.setAutoDelete(False)  # Python owns it (``_workers``), so tryTake stays safe
        relay = _Relay(self, key, self._token, worker)
        self._live[key] = (self._token, worker, relay)
        if isinstance(worker, GeneratorWorker):
            worker.yielded.connect(relay.on_yield)
        worker.returned.connect(relay.on_return)
        worker.errored.connect(relay.on_error)
        worker.finished.connect(relay.on_finished)
        self._workers.add(worker)
        self.pool.start(worker, priority)

    def cancel(self, key: str) -> None:
        """Stop job ``key``: drop it if still queued, else at its next ``yield``."""
        entry = self._live.pop(key, None)
        if entry is not None:
            _, worker, relay = entry
            worker.quit()
            taken = False
            with contextlib.suppress(RuntimeError):  # the C++ side may be gone already
                taken = self.pool.tryTake(worker)
            if taken:  # never started: no signal will come, and no thread runs it
                self._workers.discard(worker)
                relay.deleteLater()
                _delete(worker)
            self._check_idle()

    def cancel_all(self, prefix: str = "") -> None:
        """Cancel every live job whose key starts with ``prefix``."""
        for key in [k for k in self._live if k.startswith(prefix)]:
            self.cancel(key)

    def is_live(self, key: str) -> bool:
        return key in self._live

    def live_keys(self) -> list[str]:
        return list(self._live)

    def wait(self, msecs: int = 10000) -> bool:
        """Block until the pool's threads are done; True if they are."""
        done = self.pool.waitForDone(msecs)
        if done:
            self.release()
        return done

    def release(self) -> int:
        """Delete the finished workers whose threads have left ``run``; how many.

        A worker's ``finished`` signal is emitted at the end of its ``run``, so one just
        reported may still be returning on its thread: it is deleted when no pool
        thread is busy, or :data:`RELEASE_AFTER_S` after it finished.
        """
        if not self._done:
            return 0
        idle = self.pool.activeThreadCount() == 0
        now = time.perf_counter()
        keep = [(t, w) for t, w in self._done if not idle and now - t < RELEASE_AFTER_S]
        gone = [w for t, w in self._done if idle or now - t >= RELEASE_AFTER_S]
        self._done = keep
        for w in gone:
            _delete(w)
        return len(gone)

    def _finished(self, worker: WorkerBase) -> None:
        self._workers.discard(worker)
        self._done.append((time.perf_counter(), worker))
        self.release()

    # ------------------------------------------------------------ handlers
    def _current(self, key: str, token: int) -> bool:
        entry = self._live.get(key)
        return entry is not None and entry[0] == token

    def _on_yield(self, key: str, token: int, progress) -> None:
        if self._current(key, token):
            self.progressed.emit(key, progress)

    def _on_return(self, key: str, token: int, value) -> None:
        if self._current(key, token):
            self._live.pop(key)
            self.returned.emit(key, value)
            self._check_idle()

    def _on_error(self, key: str, token: int, exc: BaseException) -> None:
        if self._current(key, token):
            self._live.pop(key)
            self.failed.emit(key, _message(exc))
            self._check_idle()

    def _check_idle(self) -> None:
        if not self._live:
            self.idle.emit()


class _Relay(QObject):
    """Receives one worker's signals on the GUI thread (a QObject slot is queued there)."""

    def __init__(self, runner: JobRunner, key: str, token: int, worker: WorkerBase):
        super().__init__(runner)
        self.runner, self.key, self.token, self.worker = runner, key, token, worker

    @QtSlot(object)
    def on_yield(self, value) -> None:
        self.runner._on_yield(self.key, self.token, value)

    @QtSlot(object)
    def on_return(self, value) -> None:
        self.runner._on_return(self.key, self.token, value)

    @QtSlot(object)
    def on_error(self, exc) -> None:
        self.runner._on_error(self.key, self.token, exc)

    @QtSlot()
    def on_finished(self) -> None:
        self.runner.worker_finished.emit(self.key, time.perf_counter())
        self.runner._finished(self.worker)
        self.worker = None
        self.deleteLater()


def _delete(worker: WorkerBase) -> None:
    """Free a worker the pool no longer runs (C++ part and, with it, its arguments)."""
    with contextlib.suppress(RuntimeError):  # already gone
        shiboken6.delete(worker)
