"""The viewer's controller without a display: scheduling, supersede, debounce, undo (no Qt)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from conftest import icosphere

from carpal_denoise.app.controller import MERGE_S, Controller, InlineExecutor, ManualTimer
from carpal_denoise.app.state import NoiseSettings, ViewerState, load_mesh_data


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


@pytest.fixture
def ctl():
    state = ViewerState(noise=NoiseSettings(0.5, "normal", 3))
    for s in state.slots:
        s.enabled = s.key in ("noisy", "laplacian:default", "taubin:default")
    ex = InlineExecutor()
    clock = Clock()
    c = Controller(state, ex, make_timer=ManualTimer, clock=clock)
    c.clock_ = clock
    events = []
    for name in ("all_finished", "failed", "history_changed", "settings_restored"):
        getattr(c, name).connect(lambda *a, n=name: events.append((n, a[:1])))
    for name in ("mesh_changed", "case_changed", "result_changed", "slots_changed"):
        getattr(state, name).connect(lambda *a, n=name: events.append((n, a[:2])))
    c.events = events
    from carpal_denoise.mesh.io import default_mesh_path

    c.open_mesh(default_mesh_path())
    ex.run()
    assert state.finished()
    return c


def test_importing_the_controller_and_the_state_loads_no_qt():
    code = ("import sys, carpal_denoise.app.state, carpal_denoise.app.controller; "
            "bad = [m for m in ('PySide6', 'superqt', 'pyvistaqt', 'vtkmodules', 'pyvista') "
            "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr


def test_the_state_announces_each_edit():
    from carpal_denoise.app.state import make_case, preview
    from carpal_denoise.registry import get_method

    st = ViewerState(noise=NoiseSettings(0.5, "normal", 1))
    seen = []
    for name in ("mesh_changed", "report_changed", "case_changed", "result_changed", "slots_changed"):
        getattr(st, name).connect(lambda *a, n=name: seen.append((n, a)))
    V, F = icosphere(2)
    mesh = load_mesh_data(V=V, F=F, model="sphere")
    st.set_mesh(mesh)
    assert seen == [("mesh_changed", (mesh,))]
    st.set_noise(NoiseSettings(0.7, "normal", 1))
    assert seen[-1] == ("case_changed", (None,)) and st.case is None
    case = make_case(mesh, st.noise)
    st.set_case(case)
    assert seen[-1] == ("case_changed", (case,)) and len(st.draws) == 1
    res = preview("taubin:default", case, get_method("taubin").run(case.noisy, case.F))
    st.set_result("taubin:default", res)
    assert seen[-1] == ("result_changed", ("taubin:default", res)) and not res.measured
    st.invalidate("taubin:default")
    assert seen[-1] == ("result_changed", ("taubin:default", None)) and not st.results
    n = len(seen)
    st.set_enabled("taubin:default", st.slot("taubin:default").enabled)  # no change, no event
    assert len(seen) == n
    st.set_enabled("taubin:default", False)
    assert seen[-1] == ("slots_changed", ()) and "taubin:default" not in st.view_keys()
    st.ensure_slot("taubin:default")  # there already
    assert len(seen) == n + 1
    st.set_report(mesh)  # a report of another mesh is ignored; this one has its report
    assert seen[-1][0] == "report_changed" and st.mesh.report is not None


def test_a_run_is_seen_through_the_state_events(ctl):
    st, ex = ctl.state, ctl.executor
    slot = st.slot("taubin:default")
    first = st.results[slot.key]
    ctl.events.clear()
    slot.set_value("number_of_iterations", 3)
    ctl.edit_slot(slot.key)
    ex.run()
    mine = [a for n, a in ctl.events if n == "result_changed" and a[0] == slot.key]
    assert mine[0] == (slot.key, None)  # it reruns: its view says so
    assert [a[1].measured for a in mine[1:]] == [False, True]  # drawn first, then measured
    assert mine[1][1].result is mine[2][1].result
    assert ("all_finished", ()) in ctl.events
    ctl.events.clear()
    ctl.undo()  # the kept result: no run, one measured result at once
    mine = [a for n, a in ctl.events if n == "result_changed" and a[0] == slot.key]
    assert mine == [(slot.key, None), (slot.key, first)]
    assert not ex.live_keys()


def test_runs_every_enabled_slot_and_equals_the_pipeline(ctl):
    from carpal_denoise.evaluation.pipeline import evaluate, make_case

    st = ctl.state
    assert sorted(st.results) == ["laplacian:default", "noisy", "taubin:default"]
    case = make_case(st.mesh.V, st.mesh.F, noise=0.5, noise_model="normal", seed=3, model=st.mesh.model)
    row, _ = evaluate(case, "laplacian", preset="default")
    got = st.results["laplacian:default"].row
    for col in ("Eo_deg", "Ef", "Q", "mean_dist", "params"):
        assert got[col] == row[col], col


def test_an_edit_supersedes_the_stale_run_and_a_drag_is_debounced(ctl):
    st, ex = ctl.state, ctl.executor
    slot = st.slot("laplacian:default")
    n0 = len(ex.started)
    slot.set_value("number_of_iterations", 3)
    ctl.edit_slot(slot.key)  # first change after a rest: starts at once
    assert ex.is_live("slot:laplacian:default") and len(ex.started) == n0 + 1
    ex.step()  # the run is under way
    for it in (4, 5, 6):  # the drag goes on within the debounce: the stale run is cancelled
        slot.set_value("number_of_iterations", it)
        ctl.edit_slot(slot.key)
        assert not ex.is_live("slot:laplacian:default")
    assert len(ex.started) == n0 + 1  # nothing new started during the drag
    assert ctl.debounce.fire()  # the slider rests
    assert len(ex.started) == n0 + 2
    ex.run()
    res = st.results["laplacian:default"]
    assert '"number_of_iterations": 6' in res.row["params"]
    assert ctl.undo_text() == "laplacian:default number_of_iterations 6"  # one step for the whole drag


def test_noise_edit_reruns_everything(ctl):
    ctl.edit_noise(NoiseSettings(0.7, "normal", 3))
    assert not any(k.startswith("slot:") for k in ctl.executor.live_keys())
    ctl.debounce.fire()
    ctl.executor.run()
    st = ctl.state
    assert st.finished() and all(r["noise_level"] == 0.7 for r in st.rows())


def test_undo_and_redo_bring_back_cached_results(ctl):
    st, ex = ctl.state, ctl.executor
    before = {k: r.row for k, r in st.results.items()}
    slot = st.slot("taubin:default")
    slot.set_value("number_of_iterations", 2)
    ctl.edit_slot(slot.key)
    ctl.debounce.fire()
    ex.run()
    after = st.results["taubin:default"]
    assert after.row != before["taubin:default"]
    ctl.clock_.t += 2 * MERGE_S
    ctl.edit_noise(NoiseSettings(0.7, "normal", 3))
    ctl.debounce.fire()
    ex.run()
    assert ctl.undo_text() == "noise level 0.7"
    n = len(ex.started)
    assert ctl.undo()  # back to 0.5: the case and every result are kept
    assert len(ex.started) == n and st.finished()
    assert st.results["taubin:default"] is after
    assert ctl.undo()  # the parameter: the first result again, not recomputed
    assert len(ex.started) == n and slot.overrides == {}
    assert st.results["taubin:default"].row == before["taubin:default"]
    assert ctl.undo_text() is None and ctl.redo_text() == "taubin:default number_of_iterations 2"
    assert ctl.redo() and ctl.redo()
    assert len(ex.started) == n
    assert st.noise.level == 0.7 and slot.overrides == {"number_of_iterations": 2}
    assert st.finished()


def test_undo_covers_enable_preset_and_colouring(ctl):
    st = ctl.state
    ctl.set_enabled("taubin:default", False)
    assert ctl.undo_text() == "disable taubin:default"
    ctl.clock_.t += 2 * MERGE_S
    slot = st.slot("laplacian:default")
    slot.set_preset("paper") if "paper" in slot.spec.presets else slot.set_value("number_of_iterations", 9)
    ctl.edit_slot(slot.key)
    ctl.debounce.fire()
    ctl.executor.run()
    ctl.clock_.t += 2 * MERGE_S
    ctl.set_coloring("distance", "magma", None, None)
    assert ctl.undo_text() == "colouring distance"
    ctl.undo()
    assert st.color_mode == "angle" and st.cmap == "viridis"
    ctl.undo()
    assert st.slot("laplacian:default").overrides == {} and st.slot("laplacian:default").preset == "default"
    ctl.undo()
    assert st.slot("taubin:default").enabled
    ctl.executor.run()
    assert st.finished() and "taubin:default" in st.results


def test_cancel_stops_every_job(ctl):
    ctl.run_all()
    assert ctl.executor.live_keys()
    live = ctl.cancel()
    assert live and not ctl.executor.live_keys()


def test_bad_file_reports_and_keeps_the_mesh(ctl, tmp_path):
    bad = tmp_path / "broken.ply"
    bad.write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    mesh = ctl.state.mesh
    slot = ctl.state.slot("taubin:default")
    slot.set_value("number_of_iterations", 4)
    ctl.edit_slot(slot.key)  # a run in progress when the bad file is opened
    ctl.open_mesh(bad)
    assert not ctl.executor.is_live("slot:taubin:default")  # the load cancelled it
    ctl.executor.run()
    assert ("failed", ("load",)) in ctl.events
    assert ctl.state.mesh is mesh
    # the mesh shown finished what the load had cancelled
    assert ctl.state.finished() and '"number_of_iterations": 4' in ctl.state.results[slot.key].row["params"]


def test_difference_is_zero_for_one_method_twice(ctl):
    st = ctl.state
    st.color_mode, st.diff_pair = "difference", ("laplacian:default", "laplacian:default")
    assert not st.difference().any()
    st.diff_pair = ("laplacian:default", "taubin:default")
    d = st.difference()
    U1, U2 = (st.results[k].result.U for k in st.diff_pair)
    np.testing.assert_allclose(d, np.linalg.norm(U1 - U2, axis=1))
    assert st.scalars("noisy") is None


def test_load_mesh_data_smoke():
    from carpal_denoise.mesh.io import default_mesh_path

    assert len(load_mesh_data(default_mesh_path()).F) > 0


def test_a_mesh_with_the_same_faces_gets_the_same_topology():
    import gc
    import weakref

    from carpal_denoise.app.state import shared_topology

    V, F = icosphere(2)
    a = load_mesh_data(V=V, F=F.copy(), model="a")
    b = load_mesh_data(V=V * 1.5, F=F.copy(), model="b")  # other vertices, same connectivity
    assert a.topology is b.topology and a.F is not b.F
    V2, F2 = icosphere(1)
    c = load_mesh_data(V=V2, F=F2, model="c")
    assert c.topology is not a.topology and c.topology.n_faces == len(F2)
    ref = weakref.ref(c.topology)
    del c
    gc.collect()
    assert ref() is None  # nobody uses it: forgotten
    assert shared_topology(F, len(V)) is a.topology


def test_slot_job_measures_once_the_view_is_shown_or_the_wait_is_over(monkeypatch):
    """With an event, the metrics wait for it (yielding, so the job stays cancellable)
    and at most ``SHOWN_WAIT_S``; without one they follow the preview at once."""
    import threading

    from carpal_denoise.app import jobs
    from carpal_denoise.app.state import NoiseSettings, SlotResult, load_mesh_data, make_case
    from carpal_denoise.mesh.io import default_mesh_path

    case = make_case(load_mesh_data(default_mesh_path()), NoiseSettings(0.5, "normal", 0))

    def items(shown):
        gen = jobs.slot_job("laplacian:default", "laplacian", "default", {}, case, None, shown)
        out = []
        try:
            while True:
                out.append(next(gen))
        except StopIteration as stop:
            return out, stop.value

    def waits(out):
        i = next(i for i, x in enumerate(out) if isinstance(x, SlotResult))
        return [x for x in out[i + 1:] if getattr(x, "message", "") == "drawing the result"]

    monkeypatch.setattr(jobs, "SHOWN_WAIT_S", 0.2)
    out, res = items(threading.Event())  # never set: the bound ends the wait
    assert len(waits(out)) >= 2 and res.measured
    shown = threading.Event()
    shown.set()  # already on screen
    out, res2 = items(shown)
    assert waits(out) == [] and res2.measured
    out, res3 = items(None)  # no window
    assert waits(out) == []
    for r in (res, res2):  # the same metrics whatever the wait
        assert {k: v for k, v in r.row.items() if k != "seconds"} == {
            k: v for k, v in res3.row.items() if k != "seconds"}
