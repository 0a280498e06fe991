"""Viewer features of issues 7 and 8: Tune, sessions, figures, real scans, bad files,
cancel latency and threads after close (pytest-qt on a real window, real VTK)."""

from __future__ import annotations

import math
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from PySide6.QtCore import QSettings

from carpal_denoise.app.main_window import MainWindow, ViewerOptions
from carpal_denoise.app.state import SCAN_MODES, NoiseSettings

SLOW = "gui-test-slow"


def window(qtbot, tmp_path, mesh, *, methods, scan=False, wait=True):
    settings = QSettings(str(tmp_path / "settings.ini"), QSettings.Format.IniFormat)
    opts = ViewerOptions(mesh=mesh, noise=NoiseSettings(0.5, "normal", 3), methods=methods,
                         size=(1000, 640))
    win = MainWindow(opts, settings=settings, start=False)
    qtbot.addWidget(win)
    win.show()
    if wait:
        with qtbot.waitSignal(win.all_finished, timeout=90000):
            win.open_mesh(mesh, scan=scan)
    return win


def pooled_threads() -> int:
    """OS threads of this process named by QThreadPool ("Thread (pooled)")."""
    n = 0
    for comm in Path("/proc/self/task").glob("*/comm"):
        try:
            n += comm.read_text().startswith("Thread (pooled)")
        except OSError:
            continue
    return n


# ------------------------------------------------------------------------ tune
def test_tune_applies_the_values_found(qtbot, tmp_path, sphere_path):
    win = window(qtbot, tmp_path, sphere_path, methods="laplacian")
    key = "laplacian:default"
    win.tune_budget = 6
    panel = win.method_panels[key]
    with qtbot.waitSignal(win.tuned, timeout=60000) as got:
        panel.tune_button.click()
        assert panel.tune_button.text() == "Stop tuning"
    res = got.args[1]
    assert res.method == "laplacian" and res.evaluations <= 6
    assert res.distinct_seed and res.seed != win.state.noise.seed
    # the sliders show the tuned values, and the line under the panel says what changed
    for name, ed in panel.editors.items():
        assert ed.value() == pytest.approx(res.params[name]), name
    assert panel.tune_label.isVisible() and "Ef" in panel.tune_label.text()
    assert panel.tune_button.text() == "Tune"
    # the view reruns with them
    with qtbot.waitSignal(win.slot_finished, timeout=30000, check_params_cb=lambda k: k == key):
        pass
    import json

    assert json.loads(win.state.results[key].row["params"]) == pytest.approx(res.params)


def test_tune_stops_at_once(qtbot, tmp_path, sphere_path, slow_method):
    win = window(qtbot, tmp_path, sphere_path, methods=SLOW)
    key = f"{SLOW}:default"
    panel = win.method_panels[key]
    panel.editors["pause"].slider.setValue(0.05)
    qtbot.waitSignal(win.slot_finished, timeout=30000).wait()
    finished = []
    win.runner.worker_finished.connect(lambda k, t: finished.append((k, t)))
    panel.tune_button.click()
    qtbot.waitUntil(lambda: win.runner.is_live(f"tune:{key}"), timeout=5000)
    qtbot.wait(400)
    t0 = time.perf_counter()
    panel.tune_button.click()  # "Stop tuning"
    qtbot.waitUntil(lambda: any(k == f"tune:{key}" for k, _ in finished), timeout=5000)
    t = next(t for k, t in finished if k == f"tune:{key}")
    assert t - t0 < 0.5
    assert panel.tune_button.text() == "Tune" and "stopped" in panel.tune_label.text()


# ------------------------------------------------------------------------ sessions
def test_session_round_trip_reproduces_the_numbers(qtbot, tmp_path, sphere_path):
    win = window(qtbot, tmp_path, sphere_path, methods="laplacian,taubin")
    key = "laplacian:default"
    ed = win.method_panels[key].editors["number_of_iterations"]
    with qtbot.waitSignal(win.slot_finished, timeout=30000, check_params_cb=lambda k: k == key):
        ed.slider.setValue(ed.value() + 3)
    saved_rows = [dict(r) for r in win.state.rows()]
    path = win.save_session_to(tmp_path / "s.json")
    # move everything away: other noise seed, the parameter back, a method off
    with qtbot.waitSignal(win.all_finished, timeout=60000):
        win.noise_panel.seed.setValue(11)
    win.method_panels[key].reset_button.click()
    win.method_panels["taubin:default"].setChecked(False)
    qtbot.wait(100)
    with qtbot.waitSignal(win.session_checked, timeout=90000) as got:
        win.load_session_from(path)
    matched, diffs = got.args
    assert diffs == [] and matched == len(saved_rows)
    assert win.state.noise.seed == 3
    rows = win.state.rows()
    assert [(r["method"], r["preset"]) for r in rows] == [(r["method"], r["preset"]) for r in saved_rows]
    for a, b in zip(rows, saved_rows, strict=True):
        for col in ("Eo_deg", "Ef", "Q", "mean_dist", "hausdorff", "flipped", "params"):
            assert a[col] == b[col], col


def test_bad_session_gives_a_message(qtbot, tmp_path, sphere_path):
    from carpal_denoise.mesh.validate import MeshError

    win = window(qtbot, tmp_path, sphere_path, methods="none")
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "something else"}')
    with pytest.raises(MeshError, match="not a carpal-denoise session"):
        win.load_session_from(bad)


# ------------------------------------------------------------------------ real scans
def test_real_scan_shows_displacement_and_q_only(qtbot, tmp_path, sphere_path):
    from carpal_denoise.app.table import COLUMNS

    win = window(qtbot, tmp_path, sphere_path, methods="laplacian", scan=True)
    st = win.state
    assert st.scan and st.case.clean is None and st.case.noise_level is None
    assert np.array_equal(st.case.noisy, st.mesh.V)  # no noise injected
    assert win.grid.keys == ["clean", "laplacian:default"]  # the input and the method
    assert "no ground truth" in win.grid.titles["clean"].GetInput()
    assert "Q " in win.grid.titles["laplacian:default"].GetInput()
    assert win.color_panel.modes() == list(SCAN_MODES)
    assert win.color_panel.mode_key() == "displacement"
    assert "displacement from the input" in win.grid.bar_title.GetInput()
    res = st.results["laplacian:default"]
    assert np.allclose(res.distance, np.linalg.norm(res.result.U - st.mesh.V, axis=1))
    assert res.distance.max() > 0
    row = res.row
    assert math.isfinite(row["Q"]) and math.isnan(row["Eo_deg"]) and math.isnan(row["Ef"])
    shown = [COLUMNS[c][0] for c in range(len(COLUMNS)) if not win.table.isColumnHidden(c)]
    assert shown == ["method", "preset", "Q", "seconds", "iterations"]
    assert "no ground truth" in win.table_dock.windowTitle()
    assert not win.noise_panel.isEnabled()
    assert not win.method_panels["laplacian:default"].tune_button.isEnabled()
    # back to a clean mesh: the error colourings return
    with qtbot.waitSignal(win.all_finished, timeout=60000):
        win.open_mesh(sphere_path)
    assert not win.state.scan and win.state.case.clean is not None
    assert "angle" in win.color_panel.modes() and win.noise_panel.isEnabled()


# ------------------------------------------------------------------------ figures
def test_figures_menu_writes_the_figures(qtbot, tmp_path, sphere_path):
    from PIL import Image

    win = window(qtbot, tmp_path, sphere_path, methods="laplacian,taubin")
    out = tmp_path / "figs"
    out.mkdir()
    with qtbot.waitSignal(win.figures_written, timeout=120000) as got:
        win.make_figures(out)
    written = got.args[0]
    assert {"fig1", "fig3", "fig6-8", "fig9-13"} <= set(written)
    for p in written.values():
        assert Path(p).parent == out
        with Image.open(p) as im:
            assert im.size[0] > 100 and im.size[1] > 100
    assert win.last_error is None
    assert win.figure_process is None and not list(Path("/tmp").glob("carpal-figures-*.npz"))


def test_closing_stops_the_figures_process(qtbot, tmp_path, sphere_path):
    import os

    win = window(qtbot, tmp_path, sphere_path, methods="laplacian")
    out = tmp_path / "figs"
    out.mkdir()
    win.make_figures(out)
    proc = win.figure_process
    assert proc.waitForStarted(10000)
    pid = proc.processId()
    assert win.cancel_button.isEnabled()
    win.close()
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
    assert not list(out.iterdir())  # nothing half-written


# ------------------------------------------------------------------------ bad files
def _ply_binary(V, F) -> bytes:
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(V)}\n"
            "property float x\nproperty float y\nproperty float z\n"
            f"element face {len(F)}\nproperty list uchar int vertex_indices\nend_header\n")
    body = np.asarray(V, "<f4").tobytes()
    for f in F:
        body += struct.pack("<B3i", 3, *f)
    return head.encode() + body


def _stl_binary(V, F) -> bytes:
    out = b"\0" * 80 + struct.pack("<I", len(F))
    for f in F:
        out += struct.pack("<12fH", 0, 0, 1, *V[f[0]], *V[f[1]], *V[f[2]], 0)
    return out


_TET_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
_TET_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def _bad(kind: str, tmp: Path) -> Path:
    rng = np.random.default_rng(0)
    if kind == "empty":
        p = tmp / "empty.ply"
        p.write_bytes(b"")
    elif kind == "random-bytes":
        p = tmp / "noise.stl"
        p.write_bytes(rng.bytes(3000))
    elif kind == "truncated-ply":
        p = tmp / "cut.ply"
        data = _ply_binary(_TET_V, _TET_F)
        p.write_bytes(data[: len(data) - 20])
    elif kind == "truncated-stl":
        p = tmp / "cut.stl"
        data = _stl_binary(_TET_V, _TET_F)
        p.write_bytes(data[: len(data) - 30])
    elif kind == "nan-coordinates":
        p = tmp / "nan.obj"
        p.write_text("v 0 0 0\nv 1 0 nan\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    elif kind == "face-out-of-range":
        p = tmp / "range.off"
        p.write_text("OFF\n4 2 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 1 9\n")
    elif kind == "folder":
        p = tmp / "a_folder.ply"
        p.mkdir()
    elif kind == "missing":
        p = tmp / "not_there.ply"
    elif kind == "unknown-extension":
        p = tmp / "mesh.xyz"
        p.write_text("0 0 0\n1 0 0\n")
    else:  # pragma: no cover
        raise ValueError(kind)
    return p


BAD_KINDS = ("empty", "random-bytes", "truncated-ply", "truncated-stl", "nan-coordinates",
             "face-out-of-range", "folder", "missing", "unknown-extension")


@pytest.fixture(scope="module")
def shared_window(qapp, tmp_path_factory):
    """One window for every bad file (each case checks it is still usable)."""
    from carpal_denoise.mesh.io import write_mesh

    tmp = tmp_path_factory.mktemp("bad")
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "_rc", Path(__file__).resolve().parents[1] / "conftest.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mesh = write_mesh(tmp / "sphere.ply", *mod.icosphere(2))
    settings = QSettings(str(tmp / "settings.ini"), QSettings.Format.IniFormat)
    win = MainWindow(ViewerOptions(mesh=mesh, methods="laplacian", size=(900, 600)),
                     settings=settings)
    win.show()
    deadline = time.monotonic() + 60
    while not (win.state.case is not None and win.state.finished()) and time.monotonic() < deadline:
        qapp.processEvents()
        time.sleep(0.01)
    assert win.state.finished()
    yield win, mesh, tmp
    win.close()


@pytest.mark.parametrize("kind", BAD_KINDS)
def test_bad_file_gives_a_dialog_and_the_window_stays_usable(qtbot, shared_window, kind):
    win, mesh, tmp = shared_window
    path = _bad(kind, tmp / kind if (tmp / kind).mkdir() is None else tmp)
    with qtbot.waitSignal(win.error_shown, timeout=15000) as got:
        win.open_mesh(path)
    message = got.args[0]
    assert path.name in message or str(path) in message, message
    assert "Traceback" not in message  # a MeshError, not a crash report
    box = win.error_box()
    assert box is not None and box.isVisible()
    box.accept()
    qtbot.waitUntil(lambda: win.error_box() is None, timeout=3000)
    assert win.state.mesh.path == mesh  # the previous mesh stays
    # still usable: a parameter change reruns the method
    key = "laplacian:default"
    ed = win.method_panels[key].editors["number_of_iterations"]
    with qtbot.waitSignal(win.slot_finished, timeout=30000, check_params_cb=lambda k: k == key):
        ed.slider.setValue(ed.value() % 20 + 1)
    assert win.state.results[key].row is not None


# ------------------------------------------------------------------------ cancel, close
def test_cancel_reaches_finished_within_half_a_second(qtbot, tmp_path, sphere_path, slow_method):
    win = window(qtbot, tmp_path, sphere_path, methods=SLOW)
    key = f"{SLOW}:default"
    panel = win.method_panels[key]
    panel.editors["pause"].slider.setValue(0.05)
    panel.editors["steps"].spin.setValue(5000)
    qtbot.waitUntil(lambda: win.runner.is_live(f"slot:{key}"), timeout=5000)
    qtbot.wait(300)
    finished = []
    win.runner.worker_finished.connect(lambda k, t: finished.append((k, t)))
    t0 = time.perf_counter()
    win.cancel_button.click()
    qtbot.waitUntil(lambda: any(k == f"slot:{key}" for k, _ in finished), timeout=5000)
    latency = next(t for k, t in finished if k == f"slot:{key}") - t0
    assert latency < 0.5, latency


def test_close_mid_run_leaves_no_thread(qtbot, tmp_path, sphere_path, slow_method):
    before_py = {t.ident for t in threading.enumerate()}
    before_os = pooled_threads()
    win = window(qtbot, tmp_path, sphere_path, methods=f"{SLOW},laplacian")
    key = f"{SLOW}:default"
    win.tune_budget = 50
    win.method_panels[key].editors["pause"].slider.setValue(0.05)
    win.method_panels[key].editors["steps"].spin.setValue(5000)
    win.tune_slot("laplacian:default")  # a tuning search running too
    qtbot.waitUntil(lambda: win.runner.is_live(f"slot:{key}"), timeout=5000)
    qtbot.wait(300)
    assert pooled_threads() > before_os  # the check sees the pool's threads
    t0 = time.monotonic()
    win.close()
    assert time.monotonic() - t0 < 3
    assert win.runner.pool.activeThreadCount() == 0
    left = [t for t in threading.enumerate()
            if t.ident not in before_py and t.is_alive() and not isinstance(t, threading._DummyThread)]
    assert left == []
    qtbot.waitUntil(lambda: pooled_threads() == before_os, timeout=3000)


# ------------------------------------------------------------------------ big meshes
def test_big_mesh_draws_proxies_while_the_camera_moves(qtbot, tmp_path, sphere_path, monkeypatch):
    """A real mouse drag on the interactor swaps in the coarse proxies, then back."""
    import carpal_denoise.app.views as views
    from carpal_denoise.app.views import cluster_proxy

    monkeypatch.setattr(views, "LOD_FACES", 100)  # the 1280-face sphere counts as big
    monkeypatch.setattr(views, "LOD_VERTICES", 80)
    win = window(qtbot, tmp_path, sphere_path, methods="laplacian")
    g = win.grid
    assert set(g.proxies) == set(g.keys)
    cluster, faces, source = cluster_proxy(win.state.mesh.V, win.state.mesh.F, 80)
    assert 30 < cluster.max() + 1 < 300 and len(faces) < len(win.state.mesh.F)
    assert (faces[:, 0] != faces[:, 1]).all() and (source < len(win.state.mesh.F)).all()
    # the proxy follows the view: cluster means of the result, its faces' angles
    res = win.state.results["laplacian:default"]
    proxy = g.proxies["laplacian:default"]
    counts = np.bincount(cluster)
    assert np.allclose(proxy.points[cluster[0]], res.result.U[cluster == cluster[0]].mean(axis=0))
    assert np.allclose(proxy.cell_data["angle_deg"], res.angle[source])
    assert len(counts) == proxy.n_points
    iren = g.plotter.iren.interactor
    w, h = g.plotter.ren_win.GetSize()
    iren.SetEventInformation(w // 3, h // 2)
    iren.InvokeEvent("LeftButtonPressEvent")
    assert g.lod_active
    assert all(a.GetVisibility() for a in g.proxy_actors.values())
    assert not any(a.GetVisibility() for a in g.actors.values())
    iren.SetEventInformation(w // 3 + 40, h // 2 + 10)
    iren.InvokeEvent("MouseMoveEvent")
    iren.InvokeEvent("LeftButtonReleaseEvent")
    qtbot.waitUntil(lambda: not g.lod_active, timeout=3000)
    assert all(a.GetVisibility() for a in g.actors.values())
    assert not any(a.GetVisibility() for a in g.proxy_actors.values())


def test_scan_session_reloads_as_a_scan(qtbot, tmp_path, sphere_path):
    win = window(qtbot, tmp_path, sphere_path, methods="laplacian", scan=True)
    path = win.save_session_to(tmp_path / "scan.json")
    import json

    saved = json.loads(path.read_text())
    assert saved["noise"]["levels"] == []  # no noise was injected
    with qtbot.waitSignal(win.all_finished, timeout=60000):
        win.open_mesh(sphere_path)  # a clean mesh again
    assert not win.state.scan
    with qtbot.waitSignal(win.session_checked, timeout=60000) as got:
        win.load_session_from(path)
    assert got.args[1] == [] and got.args[0] == 2  # the input row and laplacian
    assert win.state.scan and win.state.case.clean is None


def test_big_mesh_report_follows_the_first_frame(qtbot, tmp_path, sphere_path, monkeypatch):
    import carpal_denoise.app.state as state

    monkeypatch.setattr(state, "REPORT_LATER_FACES", 100)  # the sphere counts as big
    win = window(qtbot, tmp_path, sphere_path, methods="none", wait=False)
    with qtbot.waitSignal(win.mesh_loaded, timeout=30000):
        win.open_mesh(sphere_path)
    assert win.state.mesh.report is None  # shown before its report
    qtbot.waitUntil(lambda: win.state.mesh.report is not None, timeout=30000)
    assert win.state.mesh.report.vertices == 642
    assert "642" in win.report_panel.text.toPlainText()


def test_script_mode_scan(tmp_path, sphere_path):
    """``view MESH --scan … --exit-after-export``: Q measured, nothing against a clean mesh."""
    import csv
    import subprocess
    import sys

    table = tmp_path / "scan.csv"
    proc = subprocess.run(
        [sys.executable, "-m", "app", str(sphere_path), "--scan", "--methods", "laplacian",
         "--color", "displacement", "--metrics-csv", str(table), "--exit-after-export",
         "--size", "700x450"],
        cwd=Path(__file__).resolve().parents[2], capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    with open(table, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["method"] for r in rows] == ["none", "laplacian"]
    for r in rows:
        assert r["noise_level"] == "" and r["seed"] == ""
        assert r["Eo_deg"] == "" and r["Ef"] == "" and r["hausdorff"] == ""
        assert float(r["Q"]) > 0
