"""Undo / redo on the real window: the Edit menu, the shortcuts, cached results."""

from __future__ import annotations

import pytest
from PySide6.QtGui import QKeySequence

from carpal_denoise.app.state import NoiseSettings

pytestmark = pytest.mark.gui


def test_edit_menu_undo_redo_reuses_results(qtbot, tmp_path, sphere_path, open_window):
    win = open_window(mesh=sphere_path, noise=NoiseSettings(0.5, "normal", 3),
                      methods="laplacian,taubin", size=(1000, 640))
    st = win.state
    first = st.results["taubin:default"]
    assert not win.undo_action.isEnabled()
    editor = win.method_panels["taubin:default"].editors["number_of_iterations"]
    with qtbot.waitSignal(win.all_finished, timeout=60000):
        editor.set_value(5)
        editor.changed.emit(5)
    assert st.results["taubin:default"] is not first
    assert win.undo_action.isEnabled()
    assert win.undo_action.text() == "&Undo taubin:default number_of_iterations 5"
    # the Edit menu as the user sees it
    win.edit_menu.popup(win.mapToGlobal(win.menuBar().geometry().bottomLeft()))
    qtbot.waitUntil(win.edit_menu.isVisible, timeout=3000)
    qtbot.wait(200)
    win.grab().save(str(tmp_path / "edit_menu.png"))
    win.edit_menu.grab().save(str(tmp_path / "edit_menu_only.png"))
    win.edit_menu.hide()
    finished = []
    win.slot_finished.connect(finished.append)
    assert win.undo_action.shortcut() == QKeySequence("Ctrl+Z")
    assert win.redo_action.shortcut() == QKeySequence("Ctrl+Shift+Z")
    win.undo_action.trigger()  # Edit > Undo (Ctrl+Z)
    assert st.results["taubin:default"] is first  # the kept result, at once
    assert not win.runner.is_live("slot:taubin:default") and finished == ["taubin:default"]
    assert win.method_panels["taubin:default"].editors["number_of_iterations"].value() == 25
    assert st.view_title("taubin:default") in win.grid.titles["taubin:default"].GetInput()
    assert win.redo_action.text() == "&Redo taubin:default number_of_iterations 5"
    win.redo_action.trigger()  # Edit > Redo (Ctrl+Shift+Z)
    assert st.slot("taubin:default").overrides == {"number_of_iterations": 5}
    assert editor.value() == 5 and st.finished()
    # colouring is a step too
    win.color_panel.set_mode("distance")
    assert win.undo_action.text() == "&Undo colouring distance"
    win.undo()
    assert win.color_panel.mode_key() == "angle" and st.color_mode == "angle"
    import shutil
    for name in ("edit_menu.png", "edit_menu_only.png"):
        shutil.copy(tmp_path / name, f"/tmp/{name}")


def test_ctrl_z_and_ctrl_shift_z_as_key_presses(qtbot, tmp_path, sphere_path, open_window):
    """Real key events (not the actions): the shortcuts fire wherever the focus is.

    A window-context shortcut only fires in the active window; Xvfb has no window
    manager, but ``activateWindow`` still makes ours active once the server maps it.
    """
    from PySide6.QtCore import Qt
    from PySide6.QtTest import QTest
    from PySide6.QtWidgets import QApplication

    win = open_window(mesh=sphere_path, noise=NoiseSettings(0.5, "normal", 3),
                      methods="taubin", size=(1000, 640))
    qtbot.waitExposed(win)
    win.activateWindow()
    qtbot.waitUntil(win.isActiveWindow, timeout=5000)
    st = win.state
    first = st.results["taubin:default"]
    editor = win.method_panels["taubin:default"].editors["number_of_iterations"]
    with qtbot.waitSignal(win.all_finished, timeout=60000):
        editor.set_value(4)
        editor.changed.emit(4)
    second = st.results["taubin:default"]
    fired = []
    win.undo_action.triggered.connect(lambda: fired.append("undo"))
    win.redo_action.triggered.connect(lambda: fired.append("redo"))
    # focus in the controls, then on the 3D views (the VTK widget must not eat the keys)
    for target in (editor, win.grid.plotter):
        target.setFocus()
        qtbot.waitUntil(lambda t=target: QApplication.focusWidget() is t, timeout=3000)
        QTest.keyClick(QApplication.focusWidget(), Qt.Key.Key_Z, Qt.KeyboardModifier.ControlModifier)
        assert fired[-1] == "undo" and st.slot("taubin:default").overrides == {}
        assert st.results["taubin:default"] is first and editor.value() == 25
        QTest.keyClick(QApplication.focusWidget(), Qt.Key.Key_Z,
                       Qt.KeyboardModifier.ControlModifier | Qt.KeyboardModifier.ShiftModifier)
        assert fired[-1] == "redo" and st.slot("taubin:default").overrides == {"number_of_iterations": 4}
        assert st.results["taubin:default"] is second and editor.value() == 4
    assert fired == ["undo", "redo"] * 2
