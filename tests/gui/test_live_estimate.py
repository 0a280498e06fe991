"""A running ``ours`` slot draws its intermediate surface, and Cancel still stops it."""

from __future__ import annotations

import math

import numpy as np
from PySide6.QtCore import QSettings

from carpal_denoise.app.main_window import MainWindow, ViewerOptions
from carpal_denoise.app.state import NoiseSettings

KEY = "ours:default"


def make_window(qtbot, tmp_path, mesh):
    settings = QSettings(str(tmp_path / "settings.ini"), QSettings.Format.IniFormat)
    opts = ViewerOptions(mesh=mesh, noise=NoiseSettings(0.5, "normal", 3), methods="ours",
                         color="angle", size=(900, 600))
    win = MainWindow(opts, settings=settings)
    qtbot.addWidget(win)
    with qtbot.waitSignal(win.all_finished, timeout=90000):
        win.show()
    return win


def test_running_slot_draws_its_estimate_and_cancel_stops_it(qtbot, tmp_path, sphere_path):
    win = make_window(qtbot, tmp_path, sphere_path)
    noisy = win.state.case.noisy
    finished = win.state.results[KEY].result.U
    drawn = []
    win.estimate_drawn.connect(lambda k: drawn.append(
        (k, np.array(win.grid.meshes[k].points), win.grid.last_frame())))
    panel = win.method_panels[KEY]
    # a long run: 21 rounds of 200 steps (thousands of solves on 642 vertices)
    panel.editors["feedback_rounds"].slider.setValue(20)
    panel.editors["outer_iterations"].slider.setValue(math.log10(200))
    qtbot.waitUntil(lambda: len(drawn) >= 3, timeout=60000)
    assert win.runner.is_live(f"slot:{KEY}")  # drawn while the run goes on
    assert {k for k, _, _ in drawn} == {KEY}
    first, last = drawn[0], drawn[-1]
    # the view holds the estimates: they are neither the noisy input nor the last result,
    # and the surface keeps moving between two drawings
    for _, points, _ in (first, last):
        assert points.shape == noisy.shape
        assert np.abs(points - noisy).max() > 1e-3
        assert np.abs(points - finished).max() > 1e-6
    assert np.abs(last[1] - first[1]).max() > 1e-6
    # the frames on screen changed with them
    assert np.abs(first[2].astype(int) - last[2].astype(int)).max() > 0
    # Cancel stops the run; no estimate is drawn afterwards
    n = len(drawn)
    win.cancel_button.click()
    assert not win.runner.live_keys()
    assert win.runner.wait(3000)  # the worker stopped at its next step
    qtbot.wait(300)  # a pending estimate timer would fire within ESTIMATE_MS
    assert len(drawn) == n
    assert KEY not in win.state.results
    assert "cancelled" in win.grid.titles[KEY].GetInput()
