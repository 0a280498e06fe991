"""A method plug-in installed with pip appears in the viewer (a real window under X11).

The plug-in project of tests/plugin_project.py is built and installed into a folder
that is put on ``sys.path``; the registry then loads the entry-point group again, as a
fresh process would.  ``theirs`` must get a view, a panel with sliders from its
parameters and a table row; the broken entry point is one line in the controls.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from plugin_project import BROKEN, BROKEN_MODULE, PLUGIN, cli, install_plugin
from PySide6.QtCore import QSettings

from carpal_denoise import registry
from carpal_denoise.app.main_window import MainWindow, ViewerOptions
from carpal_denoise.app.state import NoiseSettings
from carpal_denoise.evaluation.pipeline import evaluate, load_case

BACKGROUND = np.array([43, 43, 46])
KEY = f"{PLUGIN}:default"


@pytest.fixture
def plugin_installed(tmp_path, monkeypatch):
    """The plug-in installed and the registry reloaded from the entry points."""
    site = install_plugin(tmp_path / "plugin")
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setattr(registry, "_REGISTRY", {})
    monkeypatch.setattr(registry, "_LOAD_ERRORS", {})
    monkeypatch.setattr(registry, "_LOADED", False)
    with pytest.warns(registry.PluginWarning, match=f"{BROKEN!r} failed to load"):
        names = registry.method_names()
    assert PLUGIN in names and "ours" in names and BROKEN not in names
    yield site
    # monkeypatch puts the original registry back


def test_plugin_gets_a_view_a_panel_and_a_row(qtbot, tmp_path, sphere_path, plugin_installed):
    settings = QSettings(str(tmp_path / "settings.ini"), QSettings.Format.IniFormat)
    noise = NoiseSettings(0.5, "normal", 3)
    opts = ViewerOptions(mesh=sphere_path, noise=noise, methods=f"{PLUGIN},laplacian",
                         size=(1100, 700))
    win = MainWindow(opts, settings=settings)
    qtbot.addWidget(win)
    with qtbot.waitSignal(win.all_finished, timeout=90000):
        win.show()

    # the failed plug-in: one visible line that names it and the reason
    assert win.plugin_errors.isVisible()
    lines = win.plugin_errors.text().splitlines()
    assert len(lines) == 1 and f"{BROKEN!r}" in lines[0] and BROKEN_MODULE in lines[0]
    assert "ImportError" in lines[0]

    # a view of its own, titled with the method
    assert KEY in win.grid.keys
    assert PLUGIN in win.grid.titles[KEY].GetInput()
    # a panel with one slider per parameter, spanning the Param's range
    panel = win.method_panels[KEY]
    assert list(panel.editors) == ["steps", "step"]
    steps, step = panel.editors["steps"], panel.editors["step"]
    assert (steps.slider.minimum(), steps.slider.maximum()) == (1, 50)
    assert (step.slider.minimum(), step.slider.maximum()) == pytest.approx((0.05, 1.0))
    assert [panel.preset.itemText(i) for i in range(panel.preset.count())] == ["default", "strong"]
    # a table row with the numbers the pipeline gives
    rows = {r["method"]: r for r in win.table_model.rows()}
    assert PLUGIN in rows
    case = load_case(sphere_path, noise=noise.level, noise_model=noise.model, seed=noise.seed)
    ref, _ = evaluate(case, PLUGIN, preset="default")
    for col in ("Eo_deg", "Ef", "Q", "iterations", "params"):
        assert rows[PLUGIN][col] == ref[col], col
    assert rows[PLUGIN]["Eo_deg"] < 0.6 * rows["none"]["Eo_deg"]  # it denoises

    # its view is drawn, and differs from the noisy one
    img = win.grid.screenshot(None)
    boxes = win.grid.viewport_boxes(*img.shape[:2])
    crop = img[boxes[KEY]][..., :3].astype(int)
    noisy = img[boxes["noisy"]][..., :3].astype(int)
    assert (np.abs(crop - BACKGROUND).sum(axis=2) > 40).mean() > 0.03
    h, w = min(crop.shape[0], noisy.shape[0]), min(crop.shape[1], noisy.shape[1])
    assert np.abs(crop[:h, :w] - noisy[:h, :w]).mean() > 0.5
    win.grab().save(str(tmp_path / "window.png"))

    # its slider reruns it with the new value
    with qtbot.waitSignal(win.slot_finished, timeout=30000, check_params_cb=lambda k: k == KEY):
        steps.slider.setValue(9)
    row = win.state.results[KEY].row
    assert json.loads(row["params"])["steps"] == 9 == row["iterations"]


def test_view_command_shows_the_plugin_and_warns_once(tmp_path):
    """``carpal-denoise view`` in a fresh process with the plug-in installed."""
    site = install_plugin(tmp_path / "plugin")
    png, table = tmp_path / "grid.png", tmp_path / "grid.csv"
    done = cli("view", "--methods", PLUGIN, "--noise", "0.5", "--screenshot", png, "--metrics-csv", table,
               "--size", "900x600", "--exit-after-export", site=site, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    warnings = [line for line in done.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and f"{BROKEN!r}" in warnings[0], done.stderr
    assert "PluginWarning" not in done.stderr and "Traceback" not in done.stderr
    rows = {r["method"]: r for r in csv.DictReader(table.open())}
    assert set(rows) == {"none", PLUGIN}
    assert float(rows[PLUGIN]["Eo_deg"]) < 0.5 * float(rows["none"]["Eo_deg"])
    from PIL import Image

    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    assert (np.abs(img - BACKGROUND).sum(axis=2) > 40).mean() > 0.05  # views drawn
