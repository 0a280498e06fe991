"""The viewer's memory: finished jobs do not keep their arguments (the soak's leak)."""

from __future__ import annotations

import gc
import weakref

import pytest

from carpal_denoise.app.workers import JobRunner

pytestmark = pytest.mark.gui


class Payload:
    """Stands in for a mesh or a noisy case handed to a job."""


def _slow_steps(_payload, n=3):
    yield from range(n)
    return n


def test_runner_frees_finished_and_cancelled_workers_and_their_arguments(qtbot):
    runner = JobRunner(threads=1)
    refs, got = [], []
    runner.returned.connect(lambda key, value: got.append(key))
    for i in range(4):  # plain functions and generators, run to the end
        p = Payload()
        refs.append(weakref.ref(p))
        if i % 2:
            runner.start(f"f{i}", lambda x: 1, p)
        else:
            runner.start(f"g{i}", _slow_steps, p)
        del p
    qtbot.waitUntil(lambda: not runner.live_keys(), timeout=10000)
    for i in range(6):  # queued behind a long job on the single thread, then cancelled
        p = Payload()
        refs.append(weakref.ref(p))
        runner.start(f"c{i}", _slow_steps, p, 1000)
        del p
    runner.cancel_all("c")
    assert runner.wait(10000)
    qtbot.wait(50)  # the finished signals reach the GUI thread
    runner.release()
    gc.collect()
    assert sorted(got) == ["f1", "f3", "g0", "g2"]
    alive = [i for i, r in enumerate(refs) if r() is not None]
    assert alive == []  # before the fix PySide6's pool kept every worker and its arguments
