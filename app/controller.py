"""The viewer's run flow without Qt: scheduling, debounce, supersede, cancel, tuning, sessions, undo.

:class:`Controller` owns a :class:`~carpal_denoise.app.state.ViewerState` and decides
what runs when.  What is shown changes only through the state's edit methods, whose
psygnal signals (``mesh_changed``, ``case_changed``, ``result_changed``,
``slots_changed``) the views, the table and the panels subscribe to; the controller's
own signals say what the state cannot (progress, failures, tuning, the undo stack, the
set of bones).  It starts jobs through an
:class:`Executor` and waits through :class:`Timer` objects, both given to it: the
window passes its Qt thread pool (:class:`carpal_denoise.app.workers.JobRunner`) and
``QTimer`` s; tests and the soak benchmark pass :class:`InlineExecutor` and
:class:`ManualTimer`, which need no display and run the same code paths.

The job results come back through :meth:`Controller.job_returned`,
:meth:`Controller.job_failed` and :meth:`Controller.job_progressed` (the executor
calls them, on the thread the controller lives on).
"""

from __future__ import annotations

import inspect
import json
import threading
import time
import warnings
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from psygnal import Signal

from carpal_denoise.mesh.validate import MeshError

from .jobs import load_job, noise_job, report_job, slot_args, slot_job, tune_job
from .state import (
    MAX_DRAWS,
    DrawRow,
    NoiseSettings,
    SlotResult,
    ViewerState,
    make_scan_case,
)

__all__ = ["Controller", "Executor", "InlineExecutor", "ManualTimer", "Settings", "Timer",
           "DEBOUNCE_MS", "MERGE_S"]

#: Pause after the last slider movement before a run starts (coalesces drags).
DEBOUNCE_MS = 25
#: Edits of one control closer together than this are one undo step (a slider drag).
MERGE_S = 0.8
#: Results and noisy cases kept for undo and redo, per bone; all bones' kept arrays
#: together stay under ``CACHE_BYTES`` (the oldest go first, other bones' before the
#: shown one's), so a long session's memory levels off well below the soak's 50 MB.
CACHE_RESULTS = 64
CACHE_CASES = 4
CACHE_BYTES = 32_000_000


class Executor(Protocol):
    """Runs keyed jobs; starting a key again supersedes (cancels) the older job."""

    def start(self, key: str, func: Callable, *args, priority: int = 0) -> None: ...
    def cancel(self, key: str) -> None: ...
    def cancel_all(self, prefix: str = "") -> None: ...
    def is_live(self, key: str) -> bool: ...
    def live_keys(self) -> list[str]: ...


class Timer(Protocol):
    """A restartable single-shot timer."""

    def start(self) -> None: ...
    def stop(self) -> None: ...
    def is_active(self) -> bool: ...


class ManualTimer:
    """A :class:`Timer` that fires when told (:meth:`fire`): deterministic tests, no event loop."""

    def __init__(self, msecs: int, callback: Callable[[], None]):
        self.msecs, self.callback, self.active = msecs, callback, False

    def start(self) -> None:
        self.active = True

    def stop(self) -> None:
        self.active = False

    def is_active(self) -> bool:
        return self.active

    def fire(self) -> bool:
        """Run the callback if the timer is running; whether it ran."""
        if not self.active:
            return False
        self.active = False
        self.callback()
        return True


class InlineExecutor:
    """An :class:`Executor` that runs jobs on the calling thread, one step at a time.

    :meth:`run` works the queue (highest priority first) until it is empty; a job's
    generator is advanced one ``yield`` per :meth:`step`, so a test can edit between
    steps and see a stale job superseded.  Reports go to ``controller``'s handlers.
    """

    def __init__(self):
        self.controller: Controller | None = None
        self._jobs: dict[str, tuple[int, int, object]] = {}  # key -> (priority, order, generator)
        self._order = 0
        self.started: list[str] = []  # every key started, in order (for tests)

    def start(self, key: str, func: Callable, *args, priority: int = 0) -> None:
        self.cancel(key)
        self._order += 1
        self.started.append(key)
        self._jobs[key] = (priority, self._order, _as_generator(func, args))

    def cancel(self, key: str) -> None:
        job = self._jobs.pop(key, None)
        if job is not None:
            job[2].close()

    def cancel_all(self, prefix: str = "") -> None:
        for key in [k for k in self._jobs if k.startswith(prefix)]:
            self.cancel(key)

    def is_live(self, key: str) -> bool:
        return key in self._jobs

    def live_keys(self) -> list[str]:
        return list(self._jobs)

    def step(self) -> bool:
        """Advance the first job by one yield; False when there is none."""
        if not self._jobs:
            return False
        key = max(self._jobs, key=lambda k: (self._jobs[k][0], -self._jobs[k][1]))
        gen = self._jobs[key][2]
        ctl = self.controller
        try:
            value = next(gen)
        except StopIteration as stop:
            self._jobs.pop(key, None)
            ctl.job_returned(key, stop.value)
        except Exception as exc:  # noqa: BLE001 - reported like the Qt runner does
            self._jobs.pop(key, None)
            ctl.job_failed(key, str(exc) if isinstance(exc, MeshError) else f"{type(exc).__name__}: {exc}")
        else:
            if self._jobs.get(key, (0, 0, None))[2] is gen:
                ctl.job_progressed(key, value)
        return True

    def run(self, limit: int = 1_000_000) -> int:
        """Step until no job is left (or ``limit`` steps); the number of steps."""
        n = 0
        while n < limit and self.step():
            n += 1
        return n


def _as_generator(func, args):
    """A generator of ``func(*args)``: run when first advanced, like a worker thread would."""
    if inspect.isgeneratorfunction(func):
        return func(*args)

    def call():
        return func(*args)
        yield  # noqa: B901 - makes this a generator that returns at once

    return call()


@dataclass(frozen=True)
class Settings:
    """Everything undo and redo bring back: noise, each slot, the colouring."""

    noise: NoiseSettings
    slots: tuple  # ((key, enabled, preset, overrides as sorted JSON), ...)
    color: tuple  # (mode, cmap, clim, diff_pair)

    def slot_map(self) -> dict:
        return {k: (on, preset, ov) for k, on, preset, ov in self.slots}


def describe_change(old: Settings, new: Settings) -> tuple[str, str]:
    """``(what, target)`` of the step from ``old`` to ``new``: text for the Edit menu and the
    control it concerns (steps on one target in a row are merged)."""
    if old.noise != new.noise:
        parts = [f"{f} {getattr(new.noise, f)}" for f in ("level", "model", "seed", "draws")
                 if getattr(old.noise, f) != getattr(new.noise, f)]
        return "noise " + ", ".join(parts), "noise:" + ",".join(p.split()[0] for p in parts)
    a, b = old.slot_map(), new.slot_map()
    for key, (on, preset, ov) in b.items():
        if key not in a:
            return f"add {key}", f"add:{key}"
        on0, preset0, ov0 = a[key]
        if on != on0:
            return f"{'enable' if on else 'disable'} {key}", f"enable:{key}"
        if preset != preset0:
            return f"{key} preset {preset}", f"preset:{key}"
        if ov != ov0:
            d0, d1 = json.loads(ov0), json.loads(ov)
            names = sorted(n for n in set(d0) | set(d1) if d0.get(n) != d1.get(n))
            vals = ", ".join(f"{n} {_short(d1[n]) if n in d1 else 'default'}" for n in names)
            return f"{key} {vals}", f"param:{key}:{','.join(names)}"
    if old.color != new.color:
        names = ("colouring", "colormap", "range", "compared methods")
        what = [n for n, x, y in zip(names, old.color, new.color, strict=True) if x != y]
        label = {"colouring": f"colouring {new.color[0]}"}.get(what[0], what[0])
        return label, f"color:{what[0]}"
    return "change", "change"


def _short(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


@dataclass
class _Bone:
    """What one bone of a set keeps while another is shown."""

    mesh: object
    scan: bool
    noise: NoiseSettings
    slots: tuple
    results: OrderedDict
    cases: OrderedDict
    undo: list
    redo: list
    rows: list = field(default_factory=list)


def _once(a: tuple, _b: tuple) -> tuple:
    """Reducer of a paused signal: the edits of one block are one event."""
    return a


def _item_bytes(item) -> int:
    """Bytes of one kept result (surface and per-element errors) or noisy case."""
    if isinstance(item, SlotResult):
        return item.result.U.nbytes + item.angle.nbytes + item.distance.nbytes
    return item.noisy.nbytes  # a Case: its clean mesh and faces are the bone's own


def _kept_bytes(d) -> int:
    return sum(_item_bytes(v) for v in d.values())


class Controller:
    """The viewer's run flow over a :class:`ViewerState`; reports through its signals.

    Parameters
    ----------
    state : ViewerState
    executor : Executor
        Runs the jobs; its reports must reach :meth:`job_returned`, :meth:`job_failed`
        and :meth:`job_progressed`.
    make_timer : callable
        ``make_timer(msecs, callback) -> Timer``.
    clock : callable
        Seconds (monotonic), to merge the edits of one drag into one undo step.
    wait_for_view : bool
        Slot jobs wait for :meth:`view_shown` before their metrics (see :attr:`wait_for_view`).

    Signals
    -------
    loading(path)
    draw_measured(draw_row)
        One more noise draw of a slot was measured.
    estimate(key, vertices)
        A running slot yielded an intermediate surface (``Progress.estimate``); the
        window may draw it.  ``progress`` has given the same step's fraction just before.
    progress(job_key, fraction)
    all_finished
        Every enabled slot has a measured result for the current case.
    failed(job_key, message)
    cancelled(job_keys)
        :meth:`cancel` stopped these jobs.
    tune_started(key), tuned(key, result), tune_stopped(key, text)
    settings_restored
        Undo, redo or a session changed noise, slots or colouring: the panels show them again.
    session_checked(matched, differences)
    history_changed
        The undo or redo stack changed (:meth:`undo_text`, :meth:`redo_text`).
    bones_changed(paths)
        A set of bones was opened (:meth:`open_bones`; empty: a single mesh).
    bone_switched(index)
        Bone ``index`` of the set is shown now.
    """

    loading = Signal(object)
    draw_measured = Signal(object)
    estimate = Signal(str, object)
    progress = Signal(str, float)
    all_finished = Signal()
    failed = Signal(str, str)
    cancelled = Signal(list)
    tune_started = Signal(str)
    tuned = Signal(str, object)
    tune_stopped = Signal(str, str)
    settings_restored = Signal()
    session_checked = Signal(int, list)
    history_changed = Signal()
    bones_changed = Signal(list)
    bone_switched = Signal(int)

    def __init__(self, state: ViewerState, executor: Executor, *,
                 make_timer: Callable[[int, Callable], Timer] = ManualTimer,
                 clock: Callable[[], float] = time.monotonic, wait_for_view: bool = False):
        self.state = state
        #: A slot job computes its metrics once :meth:`view_shown` says its surface is on
        #: screen (see :func:`carpal_denoise.app.jobs.slot_job`); for a window that draws on
        #: a thread of its own, not for :class:`InlineExecutor` (it would wait out the bound).
        self.wait_for_view = wait_for_view
        self._shown_events: dict[str, threading.Event] = {}
        self.executor = executor
        if isinstance(executor, InlineExecutor):
            executor.controller = self
        self.clock = clock
        self.debounce = make_timer(DEBOUNCE_MS, self._run_pending)
        self.noise = state.noise  # the noise asked for (``state.noise`` once its case is made)
        self.closed = False
        self._pending: set[str] = set()  # slots waiting for the debounce
        self._noise_pending = False
        self._tuning: set[str] = set()  # slots rerun for a parameter edit (colour range kept)
        self._drawn: set[str] = set()  # slots whose surface is on screen, metrics pending
        self._load_as_scan = False
        self._session_check: list[dict] | None = None
        self.tuned_results: dict = {}
        # undo / redo
        self._undo: list[tuple[Settings, str, str]] = []  # (settings before, what, target)
        self._redo: list[tuple[Settings, str, str]] = []
        self._settings = self.settings()
        self._last_edit = (None, -1e9)  # (target, clock) of the last recorded step
        self._results_cache: OrderedDict = OrderedDict()
        self._cases: OrderedDict = OrderedDict()
        self.bones: list[Path] = []  # a set of bones (one wrist), or empty
        self.bone = -1  # the bone shown
        self._bones: dict[int, _Bone] = {}

    # ================================================================ queries
    def is_tuning(self, key: str) -> bool:
        """The slot reruns for a parameter edit (the colour range holds)."""
        return key in self._tuning

    def is_drawn(self, key: str) -> bool:
        """The slot's new surface is drawn and its metrics are still being computed."""
        return key in self._drawn

    def settings(self) -> Settings:
        st = self.state
        slots = tuple((s.key, bool(s.enabled), s.preset, json.dumps(s.overrides, sort_keys=True))
                      for s in st.slots)
        return Settings(self.noise, slots, (st.color_mode, st.cmap, st.clim, st.diff_pair))

    # ================================================================ files
    def open_bones(self, paths, *, scan: bool = False) -> None:
        """Open a set of bones (one wrist): each keeps its noise, parameters and results.

        The first is loaded now, the others when :meth:`switch_bone` shows them.
        """
        self.bones = [Path(p) for p in paths]
        self._bones = {}
        self.bone = -1
        self._load_as_scan = bool(scan)
        self.bones_changed.emit(list(self.bones))
        if self.bones:
            self.switch_bone(0)

    def switch_bone(self, index: int) -> None:
        """Show bone ``index`` of the set; what it had (noise, parameters, results) comes back."""
        if self.closed or not 0 <= index < len(self.bones) or index == self.bone:
            return
        self._save_bone()
        self.bone = index
        self.bone_switched.emit(index)
        kept = self._bones.get(index)
        if kept is None:
            self._load(self.bones[index], self._load_as_scan)
            return
        st = self.state
        self.executor.cancel_all()
        self.debounce.stop()
        self._pending.clear()
        self._noise_pending = False
        self.noise = kept.noise
        with st.slots_changed.paused(_once):
            for key, on, preset, ov in kept.slots:
                slot = st.ensure_slot(key)
                slot.preset, slot.overrides = preset, json.loads(ov)
                st.set_enabled(key, on)
        self._results_cache, self._cases = kept.results, kept.cases
        self._undo, self._redo = kept.undo, kept.redo
        self._settings = self.settings()
        self._last_edit = (None, -1e9)
        self._drawn.clear()
        self.settings_restored.emit()
        self.history_changed.emit()
        st.set_mesh(kept.mesh, scan=kept.scan)
        self.start_noise(cached=True)

    def _save_bone(self) -> None:
        st = self.state
        if self.bone < 0 or st.mesh is None or st.mesh.path is None:
            return
        if Path(st.mesh.path).resolve() != self.bones[self.bone].resolve():
            return  # this bone failed to load: the mesh shown is another's
        self._bones[self.bone] = _Bone(st.mesh, st.scan, self.noise, self.settings().slots,
                                       self._results_cache, self._cases, self._undo, self._redo,
                                       st.rows())
        self._results_cache, self._cases = OrderedDict(), OrderedDict()
        self._undo, self._redo = [], []

    def all_rows(self) -> list[dict]:
        """CSV rows of every bone of the set that has them (the shown one's finished rows);
        of the mesh shown when no set is open."""
        if not self.bones:
            return self.state.rows()
        out = []
        for i in range(len(self.bones)):
            if i == self.bone:
                out.extend(self.state.rows())
            elif i in self._bones:
                out.extend(self._bones[i].rows)
        return out

    def open_mesh(self, path=None, *, scan: bool = False) -> None:
        """Load ``path`` (the default bone when ``None``) in the background.

        A path of the open set of bones switches to it; another path leaves the set.
        """
        if self.closed:
            return
        if path is not None and self.bones:
            p = Path(path).resolve()
            match = [i for i, b in enumerate(self.bones) if b.resolve() == p]
            if match:
                self.switch_bone(match[0])
                return
            self.bones, self._bones, self.bone = [], {}, -1
            self.bones_changed.emit([])
        self._load(path, scan)

    def _load(self, path, scan: bool) -> None:
        self._load_as_scan = bool(scan)
        self.loading.emit(path)
        self.executor.cancel_all()
        self.executor.start("load", load_job, path, priority=100)

    # ================================================================ job reports
    def job_returned(self, key: str, value) -> None:
        if self.closed:
            return
        if key == "load":
            self._mesh_loaded(value)
        elif key == "noise":
            self._case_ready(value)
        elif key.startswith("slot:"):
            self._slot_done(key[5:], value)
        elif key.startswith("tune:"):
            self._tune_done(key[5:], value)
        elif key == "report":
            mesh, report = value
            self.state.set_report(mesh.with_report(report))

    def job_failed(self, key: str, message: str) -> None:
        if self.closed:
            return
        if key.startswith("tune:"):
            self._tuning.discard(key[5:])
            self.tune_stopped.emit(key[5:], "tuning failed")
        self.failed.emit(key, message)
        if key == "load":
            self._resume()

    def _resume(self) -> None:
        """A load failed: the mesh shown finishes what the load's start had cancelled."""
        st = self.state
        if st.mesh is None or self.closed:
            return
        if st.case is None:
            self.start_noise()
            return
        for s in st.enabled_slots():
            res = st.results.get(s.key)
            if (res is None or not res.measured) and not self.executor.is_live(f"slot:{s.key}"):
                self.start_slot(s.key, priority=50)

    def job_progressed(self, key: str, progress) -> None:
        if self.closed:
            return
        if isinstance(progress, SlotResult):  # the method is done, metrics follow
            self._slot_drawn(key[5:], progress)
            return
        if isinstance(progress, DrawRow):  # one more noise draw measured
            if self.state.slot(progress.key).enabled:
                self.draw_measured.emit(progress)
            return
        self.progress.emit(key, float(progress.fraction))
        estimate = getattr(progress, "estimate", None)
        if estimate is not None and key.startswith("slot:"):  # after its fraction
            self.estimate.emit(key[5:], estimate)

    # ================================================================ the run flow
    def _mesh_loaded(self, mesh) -> None:
        self._results_cache.clear()
        self._cases.clear()
        self._drawn.clear()
        self.state.set_mesh(mesh, scan=self._load_as_scan)
        if mesh.report is None:  # a big mesh: shown first, its report follows
            self.executor.start("report", report_job, mesh, priority=-100)
        self.start_noise()

    def edit_noise(self, noise: NoiseSettings) -> None:
        """The user changed the noise: every slot reruns after the debounce."""
        self.noise = noise
        self._record()
        self._noise_pending = True
        self.executor.cancel_all("slot:")
        self.debounce.start()

    def start_noise(self, *, cached: bool = False) -> None:
        """Make the noisy case of the current noise and run every enabled slot on it."""
        st = self.state
        if st.mesh is None:
            return
        ex = self.executor
        ex.cancel_all("slot:")
        ex.cancel_all("tune:")  # a search on the old input would be stale
        self._drawn.clear()
        if st.scan:  # the scan is the input: nothing to compute
            self._case_ready(make_scan_case(st.mesh), cached=cached)
            return
        st.set_noise(self.noise)
        case = self._cases.get(self.noise) if cached else None
        if case is not None:
            ex.cancel("noise")
            self._case_ready(case, cached=True)
            return
        ex.start("noise", noise_job, st.mesh, st.noise, priority=100)

    def _case_ready(self, case, *, cached: bool = False) -> None:
        st = self.state
        st.set_case(case)
        if not st.scan:
            self._cases[st.noise] = case
            self._cases.move_to_end(st.noise)
            while len(self._cases) > CACHE_CASES:
                self._cases.popitem(last=False)
            self._trim()
        self.run_all(cached=cached)

    def run_all(self, *, cached: bool = False) -> None:
        """(Re)start every enabled slot on the current case (``cached``: reuse kept results)."""
        if self.state.case is None:
            self.start_noise()
            return
        for i, s in enumerate(self.state.enabled_slots()):
            self.start_slot(s.key, priority=-i, cached=cached)

    def start_slot(self, key: str, priority: int = 0, *, tuning: bool = False,
                   cached: bool = False) -> None:
        """Run slot ``key`` on the current case, superseding its running job.

        With ``cached`` a result kept for the same noise, method, preset and parameters
        is shown at once instead.
        """
        st = self.state
        slot = st.slot(key)
        if tuning:
            self._tuning.add(key)
        else:
            self._tuning.discard(key)
        self._drawn.discard(key)
        hit = self._results_cache.get(self._cache_key(slot)) if cached else None
        if hit is not None:
            self.executor.cancel(f"slot:{key}")
            self._results_cache.move_to_end(self._cache_key(slot))
            st.invalidate(key)
            self._slot_done(key, hit)
            return
        shown = threading.Event() if self.wait_for_view else None
        if shown is not None:
            self._shown_events[key] = shown
        self.executor.start(f"slot:{key}", slot_job, *slot_args(slot, st.case, st.draws, shown),
                            priority=priority)
        st.invalidate(key)  # the views hear of the run once it is live

    def _cache_key(self, slot) -> tuple:
        st = self.state
        return (st.noise if not st.scan else None, slot.key, slot.method, slot.preset,
                json.dumps(slot.overrides, sort_keys=True))

    def _keep(self, slot, res: SlotResult) -> None:
        c = self._results_cache
        c[self._cache_key(slot)] = res
        c.move_to_end(self._cache_key(slot))
        while len(c) > CACHE_RESULTS:
            c.popitem(last=False)
        self._trim()

    def cache_bytes(self) -> int:
        """Bytes of the arrays kept for undo and redo, over every bone of the set."""
        return sum(_kept_bytes(d) for d in self._caches())

    def _caches(self) -> list[OrderedDict]:
        """The kept results and cases: other bones' first, the shown bone's last."""
        out = []
        for kept in self._bones.values():
            out += [kept.cases, kept.results]
        return out + [self._cases, self._results_cache]

    def _trim(self) -> None:
        """Drop the oldest kept results and cases until all fit in :data:`CACHE_BYTES`
        (the newest result of the shown bone stays)."""
        caches = self._caches()
        total = sum(_kept_bytes(d) for d in caches)
        for d in caches:
            while total > CACHE_BYTES and d and not (d is self._results_cache and len(d) == 1):
                _, old = d.popitem(last=False)
                total -= _item_bytes(old)

    def _slot_drawn(self, key: str, res) -> None:
        st = self.state
        if not st.slot(key).enabled or st.case is None:
            return
        self._drawn.add(key)
        st.set_result(key, res)

    def _slot_done(self, key: str, res) -> None:
        st = self.state
        slot = st.slot(key)
        if not slot.enabled or st.case is None:
            return
        self._drawn.discard(key)
        self._keep(slot, res)
        st.set_result(key, res)
        if st.finished():
            self._check_session()
            self.all_finished.emit()

    def view_shown(self, key: str) -> None:
        """The surface slot ``key``'s job yielded is on screen: its metrics may start."""
        event = self._shown_events.pop(key, None)
        if event is not None:
            event.set()

    def edit_slot(self, key: str) -> None:
        """A slot's parameters or preset changed (in ``state``): rerun it.

        The first change after a rest starts at once; changes within a drag wait for
        the slider to rest :data:`DEBOUNCE_MS`.
        """
        self._record()
        if self.debounce.is_active() or self._noise_pending or self.state.case is None:
            self.executor.cancel(f"slot:{key}")
            self._pending.add(key)
        else:
            self.start_slot(key, priority=50, tuning=True)
        self.debounce.start()

    def _run_pending(self) -> None:
        if self.closed:
            return
        if self._noise_pending:
            self._noise_pending = False
            self._pending.clear()
            self.start_noise()
            return
        if self.state.case is None:
            self._pending.clear()
            return
        for key in sorted(self._pending):
            if self.state.slot(key).enabled:
                self.start_slot(key, priority=50, tuning=True)
        self._pending.clear()

    def set_enabled(self, key: str, on: bool) -> None:
        """Show or hide slot ``key`` (a hidden slot's run is cancelled)."""
        st = self.state
        if not on:
            self.executor.cancel(f"slot:{key}")
        st.set_enabled(key, on)
        self._record()
        if on and st.case is not None:
            self.start_slot(key, priority=50)

    def add_slot(self, key: str):
        """The slot ``key`` (``method:preset``), made when missing."""
        n = len(self.state.slots)
        slot = self.state.ensure_slot(key)
        if len(self.state.slots) != n:
            self._settings = self.settings()
        return slot

    def set_coloring(self, mode: str, cmap: str, clim, pair) -> None:
        """The colouring the views use (one undo step when it changed)."""
        st = self.state
        st.color_mode, st.cmap, st.clim, st.diff_pair = mode, cmap, clim, pair
        self._record()

    def cancel(self) -> list[str]:
        """Stop every running job; the live job keys that were stopped."""
        live = self.executor.live_keys()
        self.executor.cancel_all()
        self._tuning.clear()
        self.cancelled.emit(live)
        return live

    def close(self) -> None:
        """Stop timers and jobs; later reports are ignored."""
        self.closed = True
        self.debounce.stop()
        self.executor.cancel_all()

    # ================================================================ tuning
    def tune(self, key: str, budget: int) -> bool:
        """Start (or, when running, stop) a parameter search of slot ``key``; whether it started.

        Raises
        ------
        MeshError
            There is no clean mesh to measure against.
        """
        job = f"tune:{key}"
        if self.executor.is_live(job):
            self.executor.cancel(job)
            self.tune_stopped.emit(key, "tuning stopped")
            return False
        st = self.state
        if st.case is None or not st.case.has_truth:
            raise MeshError("tuning needs a clean mesh to measure Ef against"
                            + ("; a real scan has none" if st.scan else "; nothing is loaded yet"))
        slot = st.slot(key)
        self.executor.start(job, tune_job, slot.method, slot.preset, st.case, int(budget),
                            priority=10)
        self.tune_started.emit(key)
        return True

    def _tune_done(self, key: str, result) -> None:
        slot = self.state.slot(key)
        for name, v in result.params.items():
            slot.set_value(name, v)
        self._record(merge=False)
        self.tuned_results[key] = result
        if slot.enabled and self.state.case is not None:
            self.start_slot(key, priority=50)
        self.tuned.emit(key, result)

    # ================================================================ undo / redo
    def _record(self, *, merge: bool = True) -> None:
        """Make the change since the last recorded settings an undo step.

        Consecutive changes of one control within :data:`MERGE_S` of each other (a
        slider drag) are one step.
        """
        new = self.settings()
        old = self._settings
        if new == old:
            return
        what, target = describe_change(old, new)
        now = self.clock()
        last_target, last_time = self._last_edit
        if merge and self._undo and target == last_target and now - last_time < MERGE_S:
            before = self._undo[-1][0]
            self._undo[-1] = (before, describe_change(before, new)[0], target)
        else:
            self._undo.append((old, what, target))
        self._last_edit = (target, now)
        self._redo.clear()
        self._settings = new
        self.history_changed.emit()

    def undo_text(self) -> str | None:
        """What :meth:`undo` takes back, or ``None``."""
        return self._undo[-1][1] if self._undo else None

    def redo_text(self) -> str | None:
        return self._redo[-1][1] if self._redo else None

    def undo(self) -> bool:
        """Take back the last step (a kept result is shown instead of a rerun)."""
        if not self._undo:
            return False
        before, what, target = self._undo.pop()
        self._redo.append((self._settings, what, target))
        self._restore(before)
        return True

    def redo(self) -> bool:
        if not self._redo:
            return False
        after, what, target = self._redo.pop()
        self._undo.append((self._settings, what, target))
        self._restore(after)
        return True

    def _restore(self, target: Settings) -> None:
        st = self.state
        current = self._settings
        self._settings = target
        self._last_edit = (None, -1e9)
        self.debounce.stop()
        self._pending.clear()
        self._noise_pending = False
        st.color_mode, st.cmap, st.clim, st.diff_pair = target.color
        old = current.slot_map()
        changed = []
        with st.slots_changed.paused(_once):  # the views are laid out again once
            for key, on, preset, ov in target.slots:
                slot = st.ensure_slot(key)
                if old.get(key) == (on, preset, ov):
                    continue
                slot.preset = preset
                slot.overrides = json.loads(ov)
                changed.append(key)
                if not on:
                    self.executor.cancel(f"slot:{key}")
                st.set_enabled(key, on)
        self.noise = target.noise
        self.settings_restored.emit()
        self.history_changed.emit()
        if st.mesh is None:
            return
        if target.noise != current.noise and not st.scan:
            self.start_noise(cached=True)
        elif st.case is not None:
            for key in changed:
                if st.slot(key).enabled:
                    self.start_slot(key, priority=50, cached=True)

    # ================================================================ sessions
    def current_session(self):
        """A :class:`carpal_denoise.experiments.session.Session` of what is shown."""
        from carpal_denoise.experiments.session import MethodSpec, Session

        st = self.state
        if st.mesh is None or st.mesh.path is None:
            raise MeshError("no mesh file is open: nothing to save")
        specs = [MethodSpec(s.method, s.preset, s.values()) for s in st.enabled_slots()]
        session = Session.for_run(st.mesh.path, methods=specs,
                                  noise_level=None if st.scan else st.noise.level,
                                  noise_model=st.noise.model, seed=st.noise.seed)
        if not st.scan:
            session.seeds = st.noise.seeds
        session.results = [dict(r) for r in st.rows()] if st.finished() else []
        return session

    def load_session(self, path) -> list[str]:
        """Apply a session (noise, methods, parameters), open its mesh and run; notes to show.

        Once every method has finished, the numbers are compared with the session's
        stored rows and :attr:`session_checked` reports the outcome.
        """
        from carpal_denoise.experiments.session import load_session

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            s = load_session(path)
        notes = [str(w.message) for w in caught]
        ref = s.mesh
        if ref.clean_path is not None:
            raise MeshError(f"{path}: the viewer does not open a noisy mesh with a separate "
                            "clean reference; use carpal-denoise run --session")
        seeds = [int(x) for x in s.seeds] or [0]
        consecutive = seeds == list(range(seeds[0], seeds[0] + len(seeds)))
        if len(s.meshes) > 1 or len(s.noise_levels) > 1:
            notes.append("a benchmark session: its first mesh and level are shown")
        if not consecutive:
            notes.append(f"seeds {', '.join(map(str, seeds))} are not consecutive: "
                         f"seed {seeds[0]} only is shown")
        keys = []
        st = self.state
        with st.slots_changed.paused(_once):
            for spec in s.methods:
                key = "noisy" if spec.name == "none" else f"{spec.name}:{spec.preset}"
                slot = st.ensure_slot(key)
                slot.overrides = {}
                for name, value in spec.params.items():
                    slot.set_value(name, value)
                keys.append(key)
            for slot in st.slots:
                st.set_enabled(slot.key, slot.key in keys or slot.key == "noisy")
        scan = s.noise_level is None
        if not scan:
            draws = min(len(seeds), MAX_DRAWS) if consecutive else 1
            self.noise = NoiseSettings(s.noise_level, s.noise_model, s.seed, draws)
        self._record(merge=False)
        self.settings_restored.emit()
        self._session_check = list(s.results) or None
        self.open_mesh(ref.path, scan=scan)
        return notes

    def _check_session(self) -> None:
        if self._session_check is None:
            return
        from carpal_denoise.experiments.session import compare_results

        stored, self._session_check = self._session_check, None
        matched, diffs = compare_results(stored, self.state.rows())
        self.session_checked.emit(matched, diffs)
