"""The viewer's background jobs as plain functions and generators (no Qt).

:class:`carpal_denoise.app.workers.JobRunner` runs them on Qt's thread pool, the
controller's :class:`~carpal_denoise.app.controller.InlineExecutor` on the calling thread.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Generator

from carpal_denoise.evaluation.pipeline import Case
from carpal_denoise.registry import Progress, get_method

from .state import (
    DrawRow,
    MeshData,
    NoiseDraws,
    NoiseSettings,
    Slot,
    SlotResult,
    load_mesh_data,
    make_case,
    measure,
    preview,
)

__all__ = ["SHOWN_WAIT_S", "load_job", "noise_job", "report_job", "slot_args", "slot_job", "tune_job"]

#: Longest wait of a slot job, after yielding its drawable result, for the window to show
#: it (``shown``) before computing the metrics; the wait yields every ``_SHOWN_POLL_S``, so
#: the job can still be cancelled at once.
SHOWN_WAIT_S = 0.3
_SHOWN_POLL_S = 0.02


def load_job(path) -> MeshData:
    """Read and prepare a mesh (see :func:`app.state.load_mesh_data`)."""
    return load_mesh_data(path)


def report_job(mesh: MeshData) -> tuple:
    """``(mesh, report)``: the mesh report of a big mesh, computed after it is shown."""
    from carpal_denoise.mesh.validate import mesh_report

    return mesh, mesh_report(mesh.V, mesh.F)


def noise_job(mesh: MeshData, noise: NoiseSettings) -> Case:
    """The noisy case of a mesh."""
    return make_case(mesh, noise)


def slot_job(
    key: str, method: str, preset: str, overrides: dict, case: Case, draws: NoiseDraws | None = None,
    shown: threading.Event | None = None,
) -> Generator[Progress | SlotResult | DrawRow, None, SlotResult]:
    """Run one method on a case and its further noise draws; return the measured result.

    Yields the method's progress (its fraction spread over the draws).  After the first
    draw's last step, a :class:`SlotResult` without CSV row is yielded (the view, which
    shows the first draw, can be drawn before the metrics are computed); with several
    draws, a :class:`DrawRow` follows each measured draw.  The result is the first
    draw's, with every draw's row in ``draws``.  Closing this generator closes the
    method's generator at its current ``yield``.

    With ``shown``, the metrics wait until the event is set (the window has the new
    surface on screen) or :data:`SHOWN_WAIT_S` have passed: computed meanwhile, they
    would hold the GIL and the cores against the render and Qt's composition of the
    window (on a software renderer the redraw took about twice as long).
    """
    from dataclasses import replace

    from carpal_denoise.evaluation.pipeline import row_for

    draws = draws if draws is not None else NoiseDraws(case, 1)
    n = len(draws)
    first, rows = None, []
    for i in range(n):
        c = case if i == 0 else draws.case(i)
        gen = get_method(method).steps(c.noisy, c.F, preset=preset, topology=c.topology,
                                       **overrides)
        try:
            while True:
                try:
                    p = next(gen)
                except StopIteration as stop:
                    result = stop.value
                    break
                if n > 1:
                    p = Progress((i + p.fraction) / n, f"seed {c.seed}: {p.message}", p.iteration)
                yield p
        finally:
            gen.close()
        if i == 0:
            draft = preview(key, c, result)
            yield draft
            if shown is not None:
                yield from _await_shown(shown, Progress(1.0 / n, "drawing the result"))
            first = measure(key, c, result, draft)
            row = first.row
        else:
            row = row_for(c, result)
        rows.append(row)
        if n > 1:
            yield DrawRow(key, i, row)
    return replace(first, draws=tuple(rows))


def _await_shown(shown: threading.Event, progress: Progress) -> Generator[Progress, None, None]:
    """Wait for ``shown`` (at most :data:`SHOWN_WAIT_S`), yielding ``progress`` between polls."""
    deadline = time.perf_counter() + SHOWN_WAIT_S
    while not shown.wait(_SHOWN_POLL_S) and time.perf_counter() < deadline:
        yield progress


def tune_job(method: str, preset: str, case: Case, budget: int) -> Generator:
    """Search a method's parameters on a tuning case (:func:`carpal_denoise.experiments.tune.tune_steps`).

    Yields the search's :class:`Progress` between evaluations and returns its
    :class:`~carpal_denoise.experiments.tune.TuneResult`.  Closing this generator closes the search,
    which closes the running method at its next step.
    """
    from carpal_denoise.experiments.tune import tune_steps

    gen = tune_steps(method, case, preset=preset, budget=budget)
    try:
        return (yield from gen)
    finally:
        gen.close()


def slot_args(slot: Slot, case: Case, draws: NoiseDraws | None = None,
              shown: threading.Event | None = None) -> tuple:
    """Arguments of :func:`slot_job` for a slot (copied, so later edits do not leak in)."""
    return (slot.key, slot.method, slot.preset, dict(slot.overrides), case, draws, shown)
