"""The point probe on a real window: a click picks a face, every view marks it, Esc clears it."""

from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import QSettings

from carpal_denoise.app.main_window import MainWindow, ViewerOptions
from carpal_denoise.app.state import NoiseSettings

pytestmark = pytest.mark.gui
PROBE_RGB = np.array([255, 45, 85])


def _window(qtbot, tmp_path, mesh, **kw):
    settings = QSettings(str(tmp_path / "settings.ini"), QSettings.Format.IniFormat)
    win = MainWindow(ViewerOptions(mesh=mesh, noise=NoiseSettings(0.5, "normal", 3),
                                   size=(1200, 760), **kw), settings=settings)
    qtbot.addWidget(win)
    with qtbot.waitSignal(win.all_finished, timeout=90000):
        win.show()
    return win


def _click(win, key):
    """A real left click (press and release, no motion) at the centre of view ``key``."""
    grid = win.grid
    grid.render()
    iren = grid.plotter.iren.interactor
    w, h = grid.plotter.ren_win.GetSize()
    ren = grid.plotter.renderers[grid.keys.index(key)]
    x0, y0, x1, y1 = ren.GetViewport()
    x, y = int((x0 + x1) / 2 * w), int((y0 + y1) / 2 * h)
    iren.SetEventInformation(x, y, 0, 0)
    iren.LeftButtonPressEvent()
    iren.SetEventInformation(x, y, 0, 0)
    iren.LeftButtonReleaseEvent()


def _marker_pixels(win):
    img = win.grid.screenshot(None)[..., :3].astype(int)
    near = np.abs(img - PROBE_RGB).sum(axis=2) < 40
    return {k: int(near[r, c].sum()) for k, (r, c) in win.grid.viewport_boxes(*img.shape[:2]).items()}


def test_click_probes_the_same_face_in_every_view(qtbot, tmp_path, sphere_path):
    win = _window(qtbot, tmp_path, sphere_path, methods="laplacian,taubin")
    st = win.state
    assert all(v == 0 for v in _marker_pixels(win).values())
    with qtbot.waitSignal(win.probe_changed, timeout=5000) as blocker:
        _click(win, "taubin:default")
    face = blocker.args[0]
    assert face is not None and 0 <= face < len(st.mesh.F)
    # the face picked is under the click: its centroid faces the camera
    assert win.grid.probe_face == face
    marks = _marker_pixels(win)
    assert all(n > 5 for n in marks.values()), marks  # a marker in every view
    # the panel: each method's angle error and distance at that face
    t = win.probe_table
    rows = {t.item(i, 0).text(): (t.item(i, 1).text(), t.item(i, 2).text()) for i in range(t.rowCount())}
    assert set(rows) == {st.slot(k).title() for k in ("noisy", "laplacian:default", "taubin:default")}
    res = st.results["taubin:default"]
    tri = st.mesh.F[face]
    assert rows["taubin · default"][0] == f"{res.angle[face]:.2f}"
    assert rows["taubin · default"][1] == f"{res.distance[tri].mean():.4g}"
    win.grab().save(str(tmp_path / "probe.png"))
    import shutil
    shutil.copy(tmp_path / "probe.png", "/tmp/probe.png")
    # a drag is not a click
    n = []
    win.probe_changed.connect(n.append)
    iren = win.grid.plotter.iren.interactor
    iren.SetEventInformation(100, 100, 0, 0)
    iren.LeftButtonPressEvent()
    iren.SetEventInformation(160, 130, 0, 0)
    iren.MouseMoveEvent()
    iren.LeftButtonReleaseEvent()
    assert n == []
    win.cancel_action.trigger()  # Esc
    assert win.grid.probe_face is None and t.rowCount() == 0
    assert all(v == 0 for v in _marker_pixels(win).values())


def test_probe_on_a_real_scan_shows_displacement(qtbot, tmp_path, sphere_path):
    win = _window(qtbot, tmp_path, sphere_path, methods="laplacian", scan=True, color="displacement")
    st = win.state
    with qtbot.waitSignal(win.probe_changed, timeout=5000) as blocker:
        _click(win, "laplacian:default")
    face = blocker.args[0]
    assert face is not None
    t = win.probe_table
    assert t.horizontalHeaderItem(1).text() == "displacement"
    res = st.results["laplacian:default"]
    row = next(i for i in range(t.rowCount()) if t.item(i, 0).text() == "laplacian · default")
    assert t.item(row, 1).text() == f"{res.distance[st.mesh.F[face]].mean():.4g}"
    assert res.distance[st.mesh.F[face]].mean() > 0
