"""Readable reference views: the clean view is shaded in every colouring; the difference colouring."""

from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import QSettings

from carpal_denoise.app.main_window import MainWindow, ViewerOptions
from carpal_denoise.app.state import NoiseSettings

pytestmark = pytest.mark.gui
BACKGROUND = np.array([43, 43, 46])


def make_window(qtbot, tmp_path, mesh, *, methods=None, color="angle"):
    settings = QSettings(str(tmp_path / "settings.ini"), QSettings.Format.IniFormat)
    opts = ViewerOptions(mesh=mesh, noise=NoiseSettings(0.5, "normal", 3), methods=methods,
                         color=color, size=(1000, 640))
    win = MainWindow(opts, settings=settings)
    qtbot.addWidget(win)
    with qtbot.waitSignal(win.all_finished, timeout=90000):
        win.show()
    return win


def _crops(win):
    img = win.grid.screenshot(None)[..., :3]
    return {k: img[r, c] for k, (r, c) in win.grid.viewport_boxes(*img.shape[:2]).items()}


def _surface(crop):
    return np.abs(crop.astype(int) - BACKGROUND).sum(axis=2) > 40


def _shading_levels(crop) -> int:
    """How many distinct grey levels the surface has (a flat silhouette has one or two)."""
    px = crop[_surface(crop)]
    return len(np.unique(px.sum(axis=1) // 8))


def _bone_like(crop) -> float:
    """Share of surface pixels in the bone colour's hue (warm, light, low saturation)."""
    px = crop[_surface(crop)].astype(int)
    r, g, b = px[:, 0], px[:, 1], px[:, 2]
    return float(((r >= g) & (g >= b) & (r - b < 60) & (r > 60)).mean())


def test_clean_view_is_shaded_in_error_colourings(qtbot, tmp_path, sphere_path):
    win = make_window(qtbot, tmp_path, sphere_path, methods="ours,laplacian")
    for mode in ("angle", "distance"):
        win.color_panel.set_mode(mode)
        crops = _crops(win)
        clean = crops["clean"]
        assert _surface(clean).mean() > 0.05
        # shaded bone, not viridis' flat dark purple (68, 1, 84) for error 0
        assert _bone_like(clean) > 0.9, mode
        assert _shading_levels(clean) > 10, mode
        # the method views are still coloured (viridis is not bone-coloured)
        assert _bone_like(crops["noisy"]) < 0.5, mode


def test_difference_colouring_between_two_methods(qtbot, tmp_path, sphere_path):
    win = make_window(qtbot, tmp_path, sphere_path, methods="ours,laplacian")
    st = win.state
    win.color_panel.set_mode("difference")
    win.color_panel.set_pair("ours:default", "laplacian:default")
    assert st.diff_pair == ("ours:default", "laplacian:default")
    want = np.linalg.norm(st.results["ours:default"].result.U
                          - st.results["laplacian:default"].result.U, axis=1)
    np.testing.assert_allclose(st.difference(), want)
    mesh = win.grid.meshes["laplacian:default"]
    np.testing.assert_allclose(mesh.point_data["difference"], want)
    lo, hi = win.color_panel.low.value(), win.color_panel.high.value()
    assert lo == 0.0 and 0 < hi <= want.max() + 1e-9
    crops = _crops(win)
    for key in ("ours:default", "laplacian:default"):
        assert _bone_like(crops[key]) < 0.5, key  # coloured by the difference
    for key in ("clean", "noisy", "ours:paper"):
        if key in crops:
            assert _bone_like(crops[key]) > 0.9, key  # not compared: shaded
    # the same method twice: zero difference everywhere
    win.color_panel.set_pair("ours:default", "ours:default")
    assert not st.difference().any()
