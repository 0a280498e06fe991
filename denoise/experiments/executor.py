"""Where benchmark runs execute, and the CSV they stream into.

Two runners share one small interface (``put``, ``submit``, ``completed``, ``cancel``,
``close``):

- :class:`InlineRunner` runs each job in this process, one at a time, when its result is
  asked for (``--jobs 1``: clean timings, no subprocess).
- :class:`DaskRunner` runs them on a Dask distributed cluster: a ``LocalCluster`` of
  single-threaded worker processes (``--jobs N``) or an existing scheduler
  (``--scheduler tcp://HOST:PORT`` or ``--scheduler-file FILE``, as written by
  ``dask scheduler --scheduler-file``).  Inputs go to the workers with ``put``
  (``Client.scatter``), so the workers need no shared filesystem; a worker that dies
  mid-run has its runs redone on another one by the scheduler.

:class:`RowLog` appends each finished row to the CSV as one whole line (flushed and
fsynced), so an interrupted benchmark leaves a valid CSV; :func:`run_key` is the
identity ``--resume`` uses to skip runs already in it.

Dask is imported only when a :class:`DaskRunner` is made.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import contextlib
import csv
import io as _io
import json
import logging
import math
import os
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

from carpal_denoise.evaluation.pipeline import CSV_COLUMNS, format_row, parse_row
from carpal_denoise.mesh.io import atomic_write, check_destination
from carpal_denoise.mesh.validate import MeshError

__all__ = [
    "ClusterError",
    "InlineRunner",
    "DaskRunner",
    "open_runner",
    "RowLog",
    "run_key",
    "row_key",
    "SIDECAR_SUFFIX",
]

#: Beside ``runs.csv``: ``runs.csv.meshes.json`` maps each model name to its file's sha256.
SIDECAR_SUFFIX = ".meshes.json"
_SIDECAR_FORMAT = "carpal-denoise-bench-meshes"


class ClusterError(MeshError):
    """The cluster cannot be reached or was lost (the CLI's ``error:`` line, exit 2)."""


# ------------------------------------------------------------------ runners
class _Completion:
    """Futures in the order they finish; more can be added while iterating."""

    def __init__(self, step: Callable[[], cf.Future | None]):
        self._step = step

    def __iter__(self) -> Iterator:
        while True:
            fut = self._step()
            if fut is None:
                return
            yield fut


class InlineRunner:
    """Runs every job in this process, in submission order, when the loop reaches it."""

    workers = 1
    dashboard = None
    address = None

    def __init__(self):
        self._queue: collections.deque = collections.deque()

    def put(self, obj):
        return obj

    def submit(self, fn, *args) -> cf.Future:
        fut: cf.Future = cf.Future()
        self._queue.append((fut, fn, args))
        return fut

    def _next(self) -> cf.Future | None:
        while self._queue:
            fut, fn, args = self._queue.popleft()
            if fut.cancelled():
                continue
            try:
                fut.set_result(fn(*args))
            except Exception as exc:  # re-raised by result()
                fut.set_exception(exc)
            return fut
        return None

    def completed(self) -> _Completion:
        return _Completion(self._next)

    def add(self, fut) -> None:
        pass  # submit() already queued it

    def cancel(self) -> None:
        for fut, _, _ in self._queue:
            fut.cancel()
        self._queue.clear()

    def lost(self, exc: BaseException) -> bool:
        return False

    def failure(self, exc: BaseException) -> str:
        return f"{type(exc).__name__}: {exc}"

    def close(self) -> None:
        self.cancel()


def _bokeh_here() -> bool:
    import importlib.util

    return importlib.util.find_spec("bokeh") is not None


def _set_worker_threads() -> None:
    """Worker set-up: the workers already fill the cores, so one thread for the split
    products of ``ours`` (unless ``CARPAL_DENOISE_THREADS`` is set on the worker)."""
    from carpal_denoise.runtime import THREADS_ENV

    os.environ.setdefault(THREADS_ENV, "1")


class DaskRunner:
    """Jobs on a Dask distributed cluster (see :func:`open_runner`)."""

    def __init__(self, client, cluster=None, *, address: str):
        self.client = client
        self.cluster = cluster
        self.address = address
        self._futures: list = []
        self._done = None  # distributed.as_completed, made with the first future
        self._closing = False
        self.dashboard = self._dashboard()
        try:
            # every current and future worker: one product thread; a worker that cannot
            # import this package fails here, not on every run
            client.register_plugin(_threads_plugin(), name="carpal-denoise-threads")
            if cluster is not None:
                # Ctrl+C reaches the local workers too: the client alone handles it
                client.register_plugin(_no_sigint_plugin(), name="carpal-denoise-no-sigint")
        except Exception as exc:
            raise ClusterError(f"the Dask workers cannot set up carpal-denoise "
                               f"({type(exc).__name__}: {exc})".splitlines()[0]) from None

    @property
    def workers(self) -> int:
        try:
            return len(self.client.scheduler_info()["workers"])
        except Exception:
            return 0

    def _dashboard(self) -> str | None:
        """The dashboard's address, when the scheduler serves one (it needs bokeh)."""
        try:
            if self.cluster is not None:
                has = _bokeh_here()
            else:
                has = bool(self.client.run_on_scheduler(
                    lambda: __import__("importlib.util").util.find_spec("bokeh") is not None))
            return self.client.dashboard_link if has else None
        except Exception:
            return None

    def put(self, obj):
        """Send ``obj`` to the workers once (to every current worker, workers copy it on)."""
        try:
            return self.client.scatter(obj, broadcast=True, hash=False)
        except Exception as exc:
            raise self._lost_error(exc) from None

    def submit(self, fn, *args):
        try:
            fut = self.client.submit(fn, *args, pure=False)
        except Exception as exc:
            raise self._lost_error(exc) from None
        self._futures.append(fut)
        return fut

    def add(self, fut) -> None:
        if self._done is None:
            from distributed import as_completed

            self._done = as_completed([fut], loop=self.client.loop, with_results=False)
        else:
            self._done.add(fut)

    def completed(self):
        return () if self._done is None else self._done

    def lost(self, exc: BaseException) -> bool:
        """True when ``exc`` means the scheduler is gone (not a failing run).

        A closed connection to the scheduler can reach a result before the client's
        status changes (a timing race): that counts as lost too.
        """
        from distributed.comm.core import CommClosedError

        if isinstance(exc, CommClosedError) and not self._closing:
            return True
        return self.client.status not in ("running", "connecting") or (
            isinstance(exc, cf.CancelledError) and not self._closing and
            "scheduler-connection-lost" in str(exc))

    def _lost_error(self, exc: BaseException) -> ClusterError:
        return ClusterError(f"lost the Dask scheduler at {self.address} "
                            f"({type(exc).__name__}: {exc})".splitlines()[0])

    def failure(self, exc: BaseException) -> str:
        """A run's message for an error from the cluster rather than from the method."""
        from distributed import KilledWorker

        if isinstance(exc, KilledWorker):
            return (f"KilledWorker: every worker that took this run died (out of memory?): "
                    f"{exc}").splitlines()[0]
        return f"{type(exc).__name__}: {exc}".splitlines()[0]

    def cancel(self) -> None:
        self._closing = True
        pending = [f for f in self._futures if not f.done()]
        with contextlib.suppress(Exception):
            if pending:
                self.client.cancel(pending, force=True)

    def close(self) -> None:
        self.cancel()
        with contextlib.suppress(Exception):
            self.client.close(timeout=5)
        if self.cluster is not None:
            with contextlib.suppress(Exception):
                self.cluster.close(timeout=10)


def _threads_plugin():
    """A worker plugin running :func:`_set_worker_threads` on every worker, now and later."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class ThreadsPlugin(WorkerPlugin):
        def setup(self, worker) -> None:
            _set_worker_threads()

    return ThreadsPlugin()


def _no_sigint_plugin():
    """A worker plugin making a local worker process ignore SIGINT (a terminal's Ctrl+C):
    the client cancels the runs and closes the cluster, without a traceback per worker."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class NoSigint(WorkerPlugin):
        def setup(self, worker) -> None:
            import signal

            with contextlib.suppress(ValueError):  # not the main thread: nothing to do
                signal.signal(signal.SIGINT, signal.SIG_IGN)

    return NoSigint()


def _quiet_dask() -> None:
    """Dask logs to stderr; keep only its errors (the CLI prints its own notes)."""
    for name in ("distributed", "distributed.nanny", "distributed.scheduler", "distributed.worker",
                 "distributed.client", "distributed.core", "tornado"):
        logging.getLogger(name).setLevel(logging.CRITICAL)


def open_runner(
    *,
    jobs: int = 1,
    scheduler: str | None = None,
    scheduler_file: str | None = None,
):
    """The runner for ``jobs`` or a given cluster.

    Parameters
    ----------
    jobs : int
        ``1``: :class:`InlineRunner`.  More: a ``LocalCluster`` of ``jobs``
        single-threaded worker processes on 127.0.0.1.  Ignored with a scheduler.
    scheduler : str, optional
        Address of a running ``dask scheduler`` (``tcp://HOST:PORT``).
    scheduler_file : str, optional
        The JSON file ``dask scheduler --scheduler-file`` wrote.

    Raises
    ------
    ClusterError
        Dask is missing, or the scheduler cannot be reached.
    """
    if scheduler is None and scheduler_file is None and jobs <= 1:
        return InlineRunner()
    try:
        import distributed
    except ImportError:
        raise ClusterError("--jobs > 1 and --scheduler need Dask distributed "
                           "(pip install distributed)") from None
    _quiet_dask()
    if scheduler is not None or scheduler_file is not None:
        where = scheduler if scheduler is not None else f"the scheduler file {scheduler_file}"
        if scheduler_file is not None and not Path(scheduler_file).is_file():
            raise ClusterError(f"{scheduler_file}: no such scheduler file")
        try:
            client = distributed.Client(address=scheduler, scheduler_file=scheduler_file,
                                        timeout="10s", set_as_default=False)
        except Exception as exc:
            raise ClusterError(f"cannot reach the Dask scheduler at {where} "
                               f"({type(exc).__name__}: {exc})".splitlines()[0]) from None
        return DaskRunner(client, address=client.scheduler.address)
    from carpal_denoise.runtime import THREADS_ENV

    cluster = distributed.LocalCluster(
        n_workers=int(jobs), threads_per_worker=1, processes=True, host="127.0.0.1",
        dashboard_address="127.0.0.1:0",  # the HTTP server runs anyway; a free port
        silence_logs=logging.CRITICAL,
        env={THREADS_ENV: os.environ.get(THREADS_ENV, "1")},
    )
    try:
        client = distributed.Client(cluster, set_as_default=False)
    except BaseException:
        cluster.close()
        raise
    return DaskRunner(client, cluster, address=cluster.scheduler_address)


# ------------------------------------------------------------------ resume keys
def _freeze(v):
    if isinstance(v, Mapping):
        return tuple(sorted((str(k), _freeze(x)) for k, x in v.items()))
    if isinstance(v, (list, tuple)):
        return tuple(_freeze(x) for x in v)
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    return v


def run_key(sha256: str, noise_model: str, level, seed, method: str, preset: str,
            params: Mapping) -> tuple:
    """The identity of one run: mesh file, noise model, level, seed, method, preset cell
    and every parameter value (``_error`` ignored)."""
    p = {k: v for k, v in dict(params).items() if k != "_error"}
    lvl = None if level in (None, "") else float(level)
    sd = None if seed in (None, "") else int(seed)
    return (sha256, noise_model or "", lvl, sd, method, preset, _freeze(p))


def row_key(row: Mapping, sha256: str) -> tuple:
    """:func:`run_key` of a CSV row whose mesh file has ``sha256``."""
    try:
        params = json.loads(row["params"]) if isinstance(row["params"], str) else row["params"]
    except ValueError:
        params = {"_unreadable": row["params"]}
    return run_key(sha256, row["noise_model"], row["noise_level"], row["seed"], row["method"],
                   row["preset"], params)


# ------------------------------------------------------------------ the CSV
def _line(row: Mapping) -> bytes:
    buf = _io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(format_row(row))
    return buf.getvalue().encode()


_HEADER = ",".join(CSV_COLUMNS) + "\n"


@dataclass
class _Loaded:
    rows: list[dict]
    meshes: dict[str, dict]
    dropped_partial: bool


class RowLog:
    """A benchmark CSV that grows by one whole row per finished run.

    Rows are appended with a single ``write`` of the complete line, then flushed to disk
    (``fsync``), so the file is a valid CSV after any interruption of this process.  It
    is not replaced atomically while it grows: :meth:`finish` rewrites it, sorted, with an
    atomic rename.  Beside it, ``<csv>.meshes.json`` records each model name's file sha256
    (the CSV has no column for it), written atomically when a mesh is first used.

    Parameters
    ----------
    path : path
        The CSV.
    meshes : mapping
        ``model -> {"sha256", "path"}`` of this benchmark's meshes.
    resume : bool
        Keep the rows already in ``path`` (and skip their runs); otherwise start anew.
    protect : iterable of path
        Inputs that must not be overwritten.
    """

    def __init__(self, path, meshes: Mapping[str, Mapping], *, resume: bool, protect: Iterable = ()):
        self.path = Path(path)
        self.protect = list(protect)
        self.sidecar = self.path.with_name(self.path.name + SIDECAR_SUFFIX)
        check_destination(self.path, protect=self.protect)
        check_destination(self.sidecar, protect=self.protect)
        self.previous: list[dict] = []
        self.dropped_partial = False
        known: dict[str, dict] = {}
        if resume and self.path.is_file() and self.path.stat().st_size > 0:
            loaded = self._load(meshes)
            self.previous, known, self.dropped_partial = loaded.rows, loaded.meshes, loaded.dropped_partial
        else:
            with atomic_write(self.path, protect=self.protect, mode="w") as fh:
                fh.write(_HEADER)
        self.meshes = {**known, **{m: {"sha256": v["sha256"], "path": str(v["path"])}
                                   for m, v in meshes.items()}}
        if self.meshes != known or not self.sidecar.is_file():
            self._write_sidecar()
        try:
            self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
        except OSError as exc:
            raise MeshError(f"{self.path}: cannot write ({exc.strerror or exc})") from None
        self.written = 0

    def sha256_of(self, model: str) -> str | None:
        entry = self.meshes.get(model)
        return None if entry is None else entry["sha256"]

    def _write_sidecar(self) -> None:
        obj = {"format": _SIDECAR_FORMAT, "csv": self.path.name, "meshes": self.meshes}
        with atomic_write(self.sidecar, protect=self.protect, mode="w") as fh:
            json.dump(obj, fh, indent=1, sort_keys=True)
            fh.write("\n")

    def _load(self, meshes: Mapping[str, Mapping]) -> _Loaded:
        raw = self.path.read_bytes()
        dropped = False
        if not raw.endswith(b"\n"):  # a line cut by a crash of the writer: never a whole row
            cut = raw.rfind(b"\n") + 1
            raw = raw[:cut]
            dropped = True
            with open(self.path, "r+b") as fh:
                fh.truncate(cut)
        text = raw.decode("utf-8", errors="replace")
        reader = csv.reader(_io.StringIO(text))
        header = next(reader, None)
        if header is None:
            with open(self.path, "w", newline="") as fh:
                fh.write(_HEADER)
            return _Loaded([], {}, dropped)
        if tuple(header) != CSV_COLUMNS:
            raise MeshError(f"{self.path}: not a bench CSV (its header is not the bench columns); "
                            "cannot --resume into it")
        rows = []
        for i, cells in enumerate(reader, start=2):
            if len(cells) != len(CSV_COLUMNS):
                raise MeshError(f"{self.path}: line {i} has {len(cells)} cells, "
                                f"expected {len(CSV_COLUMNS)}; cannot --resume")
            rows.append(parse_row(dict(zip(CSV_COLUMNS, cells, strict=True))))
        known: dict[str, dict] = {}
        if self.sidecar.is_file():
            try:
                obj = json.loads(self.sidecar.read_text())
                known = {str(k): dict(v) for k, v in obj["meshes"].items()}
            except (ValueError, KeyError, TypeError, AttributeError):
                raise MeshError(f"{self.sidecar}: unreadable; cannot --resume") from None
        models = {r["model"] for r in rows}
        missing = sorted(models - set(known))
        if missing:
            raise MeshError(f"{self.path}: no sha256 recorded for {', '.join(missing)} "
                            f"(in {self.sidecar.name}); cannot --resume")
        for model, entry in meshes.items():
            old = known.get(model)
            if old is not None and old["sha256"] != entry["sha256"]:
                raise MeshError(f"{self.path}: its rows of {model!r} were made from another file "
                                f"(sha256 {old['sha256'][:12]}..., now {entry['sha256'][:12]}...); "
                                "use another --csv")
        return _Loaded(rows, known, dropped)

    def append(self, row: Mapping) -> None:
        """Append one whole row and flush it to disk."""
        data = _line(row)
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        os.fsync(self._fd)
        self.written += 1

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def finish(self, rows: Iterable[Mapping]) -> None:
        """Close and replace the file, atomically, by ``rows`` (every row, in order)."""
        from carpal_denoise.evaluation.pipeline import write_csv

        self.close()
        write_csv(self.path, rows, protect=self.protect)
