"""GUI test setup: a real X display (Xvfb when none is set), small meshes, a slow method.

``QtInteractor`` needs an OpenGL context, which Qt's ``offscreen`` platform cannot
give, so these tests run on X11: on ``$DISPLAY`` when it is set (pytest-xvfb, when
installed, sets one), else on an Xvfb server started here for the session.
"""

from __future__ import annotations

import atexit
import os
import shutil
import subprocess
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest


def _root_fixtures():
    """The top-level tests/conftest.py (its procedural meshes), loaded by path."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "conftest.py"
    spec = importlib.util.spec_from_file_location("_carpal_root_conftest", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod

_XVFB: subprocess.Popen | None = None


def _start_xvfb() -> None:
    """Start Xvfb on a free display number and point ``DISPLAY`` at it."""
    global _XVFB
    if os.environ.get("DISPLAY") or shutil.which("Xvfb") is None:
        return
    for n in range(90, 140):
        if not Path(f"/tmp/.X{n}-lock").exists() and not Path(f"/tmp/.X11-unix/X{n}").exists():
            break
    else:
        return
    _XVFB = subprocess.Popen(["Xvfb", f":{n}", "-screen", "0", "1920x1080x24", "-nolisten", "tcp"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not Path(f"/tmp/.X11-unix/X{n}").exists():
        time.sleep(0.05)
    os.environ["DISPLAY"] = f":{n}"
    atexit.register(_stop_xvfb)


def _stop_xvfb() -> None:
    global _XVFB
    if _XVFB is not None:
        _XVFB.terminate()
        _XVFB.wait(5)
        _XVFB = None


_start_xvfb()
if os.environ.get("DISPLAY"):
    os.environ["QT_QPA_PLATFORM"] = "xcb"  # offscreen cannot host a QtInteractor


def pytest_unconfigure(config):
    _stop_xvfb()


def pytest_collection_modifyitems(config, items):
    here = Path(__file__).parent
    for item in items:
        if here in Path(str(item.fspath)).parents:
            item.add_marker(pytest.mark.gui)
            if not os.environ.get("DISPLAY"):
                item.add_marker(pytest.mark.skip(reason="no X display (Xvfb not found)"))


# ----------------------------------------------------------------- meshes
@pytest.fixture
def sphere_path(tmp_path) -> Path:
    """A 642-vertex icosphere written as PLY."""
    from carpal_denoise.mesh.io import write_mesh

    V, F = _root_fixtures().icosphere(3)
    return write_mesh(tmp_path / "sphere.ply", V, F)


@pytest.fixture
def bad_path(tmp_path) -> Path:
    """A file that claims to be PLY and is not."""
    p = tmp_path / "broken.ply"
    p.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    return p


# ----------------------------------------------------------------- a slow method
SLOW = "gui-test-slow"
SLOW_CLOSED: list[bool] = []  # one entry per finished or closed run: on the GUI thread?


def _slow_iterate(V, F, *, topology, steps, pause):
    """Laplacian smoothing with a pause per step: long enough to cancel."""
    from carpal_denoise.registry import Progress

    A = topology.adjacency.astype(bool).astype(float)
    deg = np.maximum(np.asarray(A.sum(axis=1)).ravel(), 1.0)
    U = V.copy()
    try:
        for i in range(steps):
            time.sleep(pause)
            U = U + 0.3 * ((A @ U) / deg[:, None] - U)
            yield Progress((i + 1) / steps, f"step {i + 1}", iteration=i + 1)
    finally:
        # Where the generator was closed or finished (thread name).
        SLOW_CLOSED.append(threading.current_thread() is threading.main_thread())
    return U, {"iterations": steps}


@pytest.fixture
def slow_method():
    """Register a slow test method for one test, then remove it again.

    Yields a namespace: ``method`` and ``closed`` (one bool per finished or closed
    run: whether that happened on the main thread).
    """
    from carpal_denoise import registry
    from carpal_denoise.registry import Method, Param

    m = Method(
        name=SLOW, label="Slow (test)", summary="test-only smoothing with pauses",
        iterate=_slow_iterate,
        params=(Param("steps", 5, 1, 100000, kind="int", scale="log"),
                Param("pause", 0.0, 0.0, 0.5)),
    )
    registry.all_methods()  # load the real providers first
    registry.register(m)
    SLOW_CLOSED.clear()
    yield SimpleNamespace(method=m, closed=SLOW_CLOSED)
    registry.unregister(SLOW)


@pytest.fixture
def open_window(qtbot, tmp_path):
    """``open_window(**viewer_options)``: a shown MainWindow with its own settings file,
    returned once every run it started has finished."""
    from PySide6.QtCore import QSettings

    from carpal_denoise.app.main_window import MainWindow, ViewerOptions

    def open_(**options):
        settings = QSettings(str(tmp_path / "settings.ini"), QSettings.Format.IniFormat)
        win = MainWindow(ViewerOptions(**options), settings=settings)
        qtbot.addWidget(win)
        with qtbot.waitSignal(win.all_finished, timeout=90000):
            win.show()
        return win

    return open_
