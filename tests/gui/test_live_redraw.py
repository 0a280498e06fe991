"""A slider change on ``ours`` redraws without extra work: metrics after the frame is on
screen, no progress-bar repaint during a short run, big meshes' estimates on the proxy,
Cancel redraws only the cancelled view."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from carpal_denoise.app import jobs, main_window, views

KEY = "ours:default"
SLOW = "gui-test-slow"  # tests/gui/conftest.py


def test_metrics_start_once_the_drawn_result_is_on_screen(qtbot, open_window, sphere_path,
                                                           monkeypatch):
    # a long bound: the order below must come from the window, not from the bound
    monkeypatch.setattr(jobs, "SHOWN_WAIT_S", 60.0)
    win = open_window(mesh=sphere_path, methods="ours", color="angle", size=(900, 600))
    before = win.grid.last_frame()
    events = []
    win.slot_drawn.connect(lambda k: events.append(("drawn", k)))
    win.grid.presented.connect(lambda: events.append(("presented", None)) if events else None)
    win.slot_finished.connect(lambda k: events.append(("finished", k)))
    panel = win.method_panels[KEY]
    with qtbot.waitSignal(win.slot_finished, timeout=60000, check_params_cb=lambda k: k == KEY):
        panel.editors["normal_sigma"].spin.setValue(0.5)
    names = [e[0] for e in events]
    assert names[0] == "drawn" and "presented" in names
    assert names.index("presented") < names.index("finished")  # the row waited for the frame
    res = win.state.results[KEY]
    assert res.measured and res.row["params"].count('"normal_sigma": 0.5') == 1
    assert np.abs(win.grid.last_frame().astype(int) - before.astype(int)).max() > 0


def test_progress_bar_is_left_alone_while_a_run_is_young(qtbot, open_window, sphere_path,
                                                         slow_method, monkeypatch):
    win = open_window(mesh=sphere_path, methods=SLOW, size=(900, 600))
    key = f"{SLOW}:default"
    editor = win.method_panels[key].editors["pause"]
    seen = []
    win.runner.progressed.connect(lambda k, p: seen.append(win.progress.format()))

    def run(pause: float) -> list[str]:
        seen.clear()
        with qtbot.waitSignal(win.slot_finished, timeout=60000, check_params_cb=lambda k: k == key):
            editor.slider.setValue(pause)
        return list(seen)

    # every run counts as young: the bar never shows it
    monkeypatch.setattr(main_window, "PROGRESS_AFTER_MS", 10**7)
    assert not any("running" in f for f in run(0.04))
    # none is young: the same kind of run shows on the bar
    monkeypatch.setattr(main_window, "PROGRESS_AFTER_MS", 0)
    assert any("running" in f for f in run(0.05))
    qtbot.waitUntil(lambda: win.progress.format() == "idle", timeout=5000)


def test_estimate_near_the_end_of_a_run_is_not_drawn(open_window, sphere_path):
    win = open_window(mesh=sphere_path, methods="ours", size=(900, 600))
    U = win.state.case.noisy
    win._run_started[KEY] = time.perf_counter() - 1.0  # a run of 1 s so far
    win._fractions[f"slot:{KEY}"] = 0.995  # ends within ~5 ms
    win._estimate_arrived(KEY, U)
    assert KEY not in win._estimates
    win._fractions[f"slot:{KEY}"] = 0.5  # another second to go
    win._estimate_arrived(KEY, U)
    assert KEY in win._estimates


@pytest.fixture
def small_lod(monkeypatch):
    """Views of the 1280-face sphere get a coarse proxy, like a 618k-vertex mesh's."""
    monkeypatch.setattr(views, "LOD_FACES", 100)
    monkeypatch.setattr(views, "LOD_VERTICES", 120)


def test_big_mesh_draws_estimates_on_its_proxy(qtbot, open_window, sphere_path, small_lod):
    win = open_window(mesh=sphere_path, methods="ours", color="angle", size=(900, 600))
    g = win.grid
    assert KEY in g.proxies
    noisy = win.state.case.noisy
    drawn = []
    win.estimate_drawn.connect(lambda k: drawn.append(
        (np.array(g.proxies[k].points), g.actors[k].GetVisibility(),
         g.proxy_actors[k].GetVisibility(), g.last_frame(), list(g.last_drawn))))
    panel = win.method_panels[KEY]
    panel.editors["feedback_rounds"].slider.setValue(20)  # a long run
    panel.editors["outer_iterations"].slider.setValue(math.log10(200))
    qtbot.waitUntil(lambda: len(drawn) >= 3, timeout=60000)
    assert win.runner.is_live(f"slot:{KEY}")
    first, last = drawn[0], drawn[-1]
    for _, full_on, proxy_on, _, partial in (first, last):
        assert not full_on and proxy_on  # the proxy stands in for the running view
        assert partial == [KEY]
    assert np.abs(last[0] - first[0]).max() > 1e-6  # the coarse surface settles
    assert np.abs(first[3].astype(int) - last[3].astype(int)).max() > 0  # on screen too
    # a camera drag and its end keep the running view on its proxy
    g.begin_interaction()
    g.end_interaction()
    assert g.proxy_actors[KEY].GetVisibility() and not g.actors[KEY].GetVisibility()
    # Cancel: the last estimate goes onto the full mesh, and only that view is redrawn
    win.cancel_button.click()
    assert win.runner.wait(3000)
    qtbot.waitUntil(lambda: "cancelled" in g.titles[KEY].GetInput(), timeout=5000)
    qtbot.waitUntil(lambda: g.last_drawn == [KEY], timeout=5000)
    assert KEY not in g.estimates
    assert g.actors[KEY].GetVisibility() and not g.proxy_actors[KEY].GetVisibility()
    full = np.asarray(g.meshes[KEY].points)
    assert np.abs(full - noisy).max() > 1e-3
    # a finished run is drawn on the full mesh
    with qtbot.waitSignal(win.slot_finished, timeout=60000, check_params_cb=lambda k: k == KEY):
        panel.editors["feedback_rounds"].slider.setValue(0)
        panel.editors["outer_iterations"].slider.setValue(math.log10(5))
    assert g.actors[KEY].GetVisibility() and not g.proxy_actors[KEY].GetVisibility()
    assert np.array_equal(np.asarray(g.meshes[KEY].points), win.state.results[KEY].result.U)
