"""The comparison viewer on a real window (pytest-qt, X11/Xvfb, real VTK)."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PySide6.QtCore import QMimeData, QPointF, QSettings, Qt, QUrl
from PySide6.QtGui import QDropEvent

from carpal_denoise.app.main_window import MainWindow, ViewerOptions
from carpal_denoise.app.state import NoiseSettings
from carpal_denoise.evaluation.pipeline import CSV_COLUMNS, evaluate, load_case
from carpal_denoise.registry import all_methods

SLOW = "gui-test-slow"
ROOT = Path(__file__).resolve().parents[2]
MEASURED = ("Eo_deg", "Ef", "Q", "mean_dist", "hausdorff", "volume_change", "flipped",
            "iterations", "params", "method", "preset", "model", "vertices", "faces",
            "noise_model", "noise_level", "seed")
BACKGROUND = np.array([43, 43, 46])


def fast_methods() -> str:
    """``ours`` and two baselines when registered (every method is fast on 642 vertices)."""
    names = [m.name for m in all_methods() if m.name != "none"]
    pick = [n for n in names if n == "ours"] + [n for n in names if n != "ours"][:2]
    return ",".join(pick)


def make_window(qtbot, tmp_path, mesh, *, methods=None, noise=None, color="angle", wait=True):
    settings = QSettings(str(tmp_path / "settings.ini"), QSettings.Format.IniFormat)
    opts = ViewerOptions(mesh=mesh, noise=noise or NoiseSettings(0.5, "normal", 3),
                         methods=methods, color=color, size=(1000, 640))
    win = MainWindow(opts, settings=settings)
    qtbot.addWidget(win)
    if wait:
        with qtbot.waitSignal(win.all_finished, timeout=90000):
            win.show()
    else:
        win.show()
    return win


def cli_row(path: Path, noise: NoiseSettings, row: dict) -> dict:
    """The same run through the CLI's pipeline path."""
    case = load_case(path, noise=noise.level, noise_model=noise.model, seed=noise.seed)
    out, _ = evaluate(case, row["method"], preset=row["preset"], overrides=json.loads(row["params"]))
    return out


def same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


# --------------------------------------------------------------------------- tests
def test_launch_runs_every_slot_and_matches_cli(qtbot, tmp_path, sphere_path):
    methods = fast_methods()
    win = make_window(qtbot, tmp_path, sphere_path, methods=methods)
    st = win.state
    assert st.mesh.report.vertices == 642
    assert win.report_panel.text.toPlainText().startswith("sphere")
    enabled = [s.key for s in st.enabled_slots()]
    assert enabled[0] == "noisy" and len(enabled) >= 2
    assert win.grid.keys == ["clean"] + enabled
    rows = win.table_model.rows()
    assert [r["method"] for r in rows] == [st.slot(k).method for k in enabled]
    for row in rows:
        ref = cli_row(sphere_path, st.noise, row)
        for col in MEASURED:
            assert same(row[col], ref[col]), (row["method"], col, row[col], ref[col])
    # every view is titled with its method, preset and Eo
    title = win.grid.titles[enabled[1]].GetInput()
    assert st.slot(enabled[1]).method in title and "Eo" in title


def test_panels_are_generated_from_the_registry(qtbot, tmp_path, sphere_path):
    win = make_window(qtbot, tmp_path, sphere_path, methods="none", wait=False)
    for slot in win.state.slots:
        panel = win.method_panels[slot.key]
        spec = slot.spec
        assert list(panel.editors) == [p.name for p in spec.params]
        assert [panel.preset.itemText(i) for i in range(panel.preset.count())] == list(spec.presets)
        for p in spec.params:
            ed = panel.editors[p.name]
            if p.kind in ("float", "int"):
                lo, hi = ed.slider.minimum(), ed.slider.maximum()
                if p.scale == "log":
                    assert (lo, hi) == pytest.approx((math.log10(p.low), math.log10(p.high)))
                else:
                    assert (lo, hi) == pytest.approx((p.low, p.high))
            assert (ed.auto is not None) == p.optional
            assert ed.value() == slot.values()[p.name]


def test_slider_change_reruns_that_view_only(qtbot, tmp_path, sphere_path, slow_method):
    win = make_window(qtbot, tmp_path, sphere_path, methods=f"{SLOW}")
    key = f"{SLOW}:default"
    before = win.state.results[key].row
    noisy_result = win.state.results["noisy"]
    editor = win.method_panels[key].editors["steps"]
    drawn = []
    win.slot_drawn.connect(lambda k: drawn.append(list(win.grid.last_drawn)))
    with qtbot.waitSignal(win.slot_finished, timeout=30000,
                          check_params_cb=lambda k: k == key):
        editor.slider.setValue(math.log10(20))  # the log slider moves the exponent
    assert drawn == [[key]]  # one redraw, of that view only
    after = win.state.results[key].row
    assert json.loads(after["params"])["steps"] == 20 == after["iterations"]
    # only the edited view was redrawn, and the frame equals a full redraw
    partial = win.grid.last_frame()
    win.grid.render()
    full = win.grid.last_frame()
    assert np.abs(partial.astype(int) - full.astype(int)).max() <= 1
    assert after["Eo_deg"] != before["Eo_deg"]
    assert win.state.results["noisy"] is noisy_result  # not rerun
    ref = cli_row(sphere_path, win.state.noise, after)
    assert all(same(after[c], ref[c]) for c in MEASURED)
    # reset to the preset's values
    with qtbot.waitSignal(win.slot_finished, timeout=30000, check_params_cb=lambda k: k == key):
        win.method_panels[key].reset_button.click()
    assert json.loads(win.state.results[key].row["params"])["steps"] == 5


def test_parameter_change_supersedes_a_stale_run(qtbot, tmp_path, sphere_path, slow_method):
    win = make_window(qtbot, tmp_path, sphere_path, methods=SLOW)
    key = f"{SLOW}:default"
    panel = win.method_panels[key]
    panel.editors["pause"].slider.setValue(0.05)
    panel.editors["steps"].spin.setValue(2000)  # about 100 s if it were not superseded
    qtbot.waitUntil(lambda: win.runner.is_live(f"slot:{key}"), timeout=5000)
    time.sleep(0.2)
    seen = []
    win.slot_finished.connect(seen.append)
    t0 = time.monotonic()
    with qtbot.waitSignal(win.slot_finished, timeout=20000, check_params_cb=lambda k: k == key):
        panel.editors["pause"].slider.setValue(0.0)
        panel.editors["steps"].spin.setValue(3)
    assert time.monotonic() - t0 < 10
    params = json.loads(win.state.results[key].row["params"])
    assert params["steps"] == 3 and params["pause"] == 0.0
    qtbot.wait(300)
    assert seen == [key]  # the stale run never reported


def test_noise_change_reruns_everything(qtbot, tmp_path, sphere_path):
    win = make_window(qtbot, tmp_path, sphere_path, methods=fast_methods())
    with qtbot.waitSignal(win.all_finished, timeout=60000):
        win.noise_panel.quick_buttons[1].click()  # 0.7
    rows = win.table_model.rows()
    assert rows and all(r["noise_level"] == 0.7 for r in rows)
    assert len(rows) == len(win.state.enabled_slots())


def test_csv_export_has_cli_columns_and_values(qtbot, tmp_path, sphere_path):
    win = make_window(qtbot, tmp_path, sphere_path, methods=fast_methods())
    out = win.export_csv(tmp_path / "metrics.csv")
    with open(out, newline="") as fh:
        table = list(csv.reader(fh))
    assert tuple(table[0]) == CSV_COLUMNS
    rows = win.table_model.rows()
    assert len(table) == 1 + len(rows)
    for cells, row in zip(table[1:], rows, strict=True):
        rec = dict(zip(CSV_COLUMNS, cells, strict=True))
        assert rec["method"] == row["method"] and rec["preset"] == row["preset"]
        for col in ("Eo_deg", "Ef", "Q", "mean_dist", "hausdorff", "seconds"):
            assert float(rec[col]) == row[col]
        assert int(rec["flipped"]) == row["flipped"]
    assert not list(tmp_path.glob(".*part*"))  # no temporary file left


def _bright(img):
    return np.abs(img[..., :3].astype(int) - BACKGROUND).sum(axis=2) > 40


def test_screenshot_pixels(qtbot, tmp_path, sphere_path):
    from PIL import Image

    win = make_window(qtbot, tmp_path, sphere_path, methods=fast_methods())
    path = win.export_screenshot(tmp_path / "grid.png", scale=1, transparent=False)
    img = np.asarray(Image.open(path).convert("RGB"))
    boxes = win.grid.viewport_boxes(*img.shape[:2])
    crops = {}
    for key, (rows, cols) in boxes.items():
        crop = img[rows, cols]
        # every view is drawn: a good share of its pixels are not background
        assert _bright(crop).mean() > 0.03, key
        crops[key] = crop[: min(c.shape[0] for c in [crop]), :]
    h = min(c.shape[0] for c in crops.values())
    w = min(c.shape[1] for c in crops.values())
    keys = list(crops)
    for i, a in enumerate(keys):
        for b in keys[i + 1:]:
            diff = np.abs(crops[a][:h, :w].astype(int) - crops[b][:h, :w].astype(int)).mean()
            assert diff > 0.5, (a, b)  # views differ
    # the colour bar has a strip of its own under the views and shows viridis' yellow
    # top; the clean mesh itself has zero error and is all dark purple
    def yellow(im):
        return (im[..., 0] > 200) & (im[..., 1] > 190) & (im[..., 2] < 110)

    bar_rows, bar_cols = win.grid.bar_box(*img.shape[:2])
    assert yellow(img[bar_rows, bar_cols]).sum() > 30
    assert yellow(crops["clean"]).sum() < 5  # the bar does not cover the clean view
    assert all(r.stop <= bar_rows.start + 1 for r, _ in boxes.values())
    # shaded: no scalar bar
    win.color_panel.set_mode("shaded")
    img2 = win.grid.screenshot(None)
    rows2, cols2 = win.grid.bar_box(*img2.shape[:2])
    assert yellow(img2[rows2, cols2]).sum() < 5
    rows, cols = win.grid.viewport_boxes(*img2.shape[:2])["clean"]
    # one view at twice the resolution, transparent background
    one = win.export_screenshot(tmp_path / "one.png", keys[1], scale=2, transparent=True)
    im1 = np.asarray(Image.open(one))
    assert im1.shape[2] == 4 and (im1[..., 3] == 0).any() and (im1[..., 3] == 255).any()
    assert im1.shape[1] == pytest.approx(2 * (cols.stop - cols.start), abs=4)


def test_bad_file_shows_error_and_window_stays_usable(qtbot, tmp_path, sphere_path, bad_path):
    win = make_window(qtbot, tmp_path, sphere_path, methods="none")
    with qtbot.waitSignal(win.error_shown, timeout=10000) as blocker:
        win.open_mesh(bad_path)
    assert "broken.ply" in blocker.args[0]
    box = win.error_box()
    assert box is not None and box.isVisible()
    box.accept()
    qtbot.waitUntil(lambda: win.error_box() is None, timeout=3000)
    assert win.state.mesh.path == sphere_path  # the previous mesh is still shown
    with qtbot.waitSignal(win.all_finished, timeout=30000):
        win.open_mesh(sphere_path)
    assert str(sphere_path.resolve()) == win.recent_files()[0]


def test_bad_file_at_start_leaves_an_open_hint_and_a_usable_window(qtbot, tmp_path, sphere_path,
                                                                    bad_path):
    settings = QSettings(str(tmp_path / "settings.ini"), QSettings.Format.IniFormat)
    win = MainWindow(ViewerOptions(mesh=bad_path, methods="none", size=(1000, 640)),
                     settings=settings)
    qtbot.addWidget(win)
    with qtbot.waitSignal(win.error_shown, timeout=10000) as blocker:
        win.show()
    assert "broken.ply" in blocker.args[0]
    win.error_box().accept()
    label = win.grid._placeholder
    assert label is not None and "no mesh loaded" in label.text()  # not "loading…" forever
    with qtbot.waitSignal(win.all_finished, timeout=30000):
        win.open_mesh(sphere_path)
    assert win.grid._placeholder is None and win.state.mesh.path == sphere_path


def test_drop_a_file_opens_it(qtbot, tmp_path, sphere_path):
    from carpal_denoise.mesh.io import write_mesh

    win = make_window(qtbot, tmp_path, sphere_path, methods="none")
    other = write_mesh(tmp_path / "flat.obj", *_plane())
    mime = QMimeData()
    mime.setUrls([QUrl.fromLocalFile(str(other))])
    event = QDropEvent(QPointF(10, 10), Qt.DropAction.CopyAction, mime,
                       Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier)
    with qtbot.waitSignal(win.mesh_loaded, timeout=10000):
        win.dropEvent(event)
    assert win.state.mesh.model == "flat"


def _plane():
    n = 8
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    V = np.stack([x.ravel(), y.ravel(), 0.05 * np.sin(6 * x.ravel())], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return V, F


def test_cancel_stops_the_run(qtbot, tmp_path, sphere_path, slow_method):
    from carpal_denoise.registry import get_method

    get_method(SLOW)  # registered
    win = make_window(qtbot, tmp_path, sphere_path, methods=SLOW)
    key = f"{SLOW}:default"
    panel = win.method_panels[key]
    panel.editors["pause"].slider.setValue(0.05)
    panel.editors["steps"].spin.setValue(5000)
    qtbot.waitUntil(lambda: win.runner.is_live(f"slot:{key}"), timeout=5000)
    assert win.cancel_button.isEnabled()
    win.cancel_button.click()
    assert not win.runner.live_keys()
    assert win.runner.wait(3000)  # the worker stopped at its next step
    assert key not in win.state.results
    assert "cancelled" in win.grid.titles[key].GetInput()
    assert not win.cancel_button.isEnabled()
    # the method's generator was closed on its worker thread, not left to the GC
    assert slow_method.closed and slow_method.closed[-1] is False


def test_close_mid_run_exits_cleanly(qtbot, tmp_path, sphere_path, slow_method):
    win = make_window(qtbot, tmp_path, sphere_path, methods=SLOW)
    key = f"{SLOW}:default"
    win.method_panels[key].editors["pause"].slider.setValue(0.05)
    win.method_panels[key].editors["steps"].spin.setValue(5000)
    qtbot.waitUntil(lambda: win.runner.is_live(f"slot:{key}"), timeout=5000)
    qtbot.wait(200)
    t0 = time.monotonic()
    win.close()
    assert time.monotonic() - t0 < 3
    assert win.runner.pool.activeThreadCount() == 0


def test_enable_disable_changes_the_grid(qtbot, tmp_path, sphere_path):
    win = make_window(qtbot, tmp_path, sphere_path, methods=fast_methods())
    key = win.state.enabled_slots()[-1].key
    n = len(win.grid.keys)
    win.method_panels[key].setChecked(False)
    assert len(win.grid.keys) == n - 1 and key not in win.grid.keys
    assert key not in [r["method"] + ":" + r["preset"] for r in win.table_model.rows()]
    with qtbot.waitSignal(win.slot_finished, timeout=30000, check_params_cb=lambda k: k == key):
        win.method_panels[key].setChecked(True)
    assert win.grid.keys[-1] == key


def test_script_mode_matches_cli(tmp_path, sphere_path):
    """``carpal-denoise view … --exit-after-export`` writes what ``run`` measures."""
    from carpal_denoise.cli.main import main as cli_main

    method = fast_methods().split(",")[0]
    shot, table = tmp_path / "shot.png", tmp_path / "gui.csv"
    proc = subprocess.run(
        [sys.executable, "-m", "app", str(sphere_path), "--noise", "0.7", "--noise-model",
         "gaussian", "--seed", "5", "--methods", method, "--screenshot", str(shot),
         "--metrics-csv", str(table), "--exit-after-export", "--size", "800x560"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert shot.stat().st_size > 1000
    with open(table, newline="") as fh:
        gui = {(r["method"], r["preset"]): r for r in csv.DictReader(fh)}
    for (name, preset), row in gui.items():
        if name == "none":
            continue
        ref = tmp_path / f"cli_{name}_{preset}.csv"
        assert cli_main(["run", str(sphere_path), "--noise", "0.7", "--noise-model", "gaussian",
                         "--seed", "5", "--method", name, "--preset", preset, "--quiet",
                         "--csv", str(ref)]) == 0
        with open(ref, newline="") as fh:
            cli = next(csv.DictReader(fh))
        for col in CSV_COLUMNS:
            if col != "seconds":
                assert row[col] == cli[col], (name, preset, col)


def test_script_mode_bad_file_exits_with_status_2(tmp_path, bad_path):
    proc = subprocess.run(
        [sys.executable, "-m", "app", str(bad_path), "--metrics-csv", str(tmp_path / "m.csv"),
         "--exit-after-export"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2
    assert "error:" in proc.stderr and "broken.ply" in proc.stderr
    assert not (tmp_path / "m.csv").exists()


def test_export_meshes_writes_every_result(qtbot, tmp_path, sphere_path):
    from carpal_denoise.mesh.io import read_mesh

    win = make_window(qtbot, tmp_path, sphere_path, methods=fast_methods())
    out = tmp_path / "meshes"
    out.mkdir()
    files = win.export_meshes(out, ".obj")
    results = [win.state.results[s.key] for s in win.state.enabled_slots()]
    assert len(files) == len(results)
    for path, res in zip(files, results, strict=True):
        assert path.name == f"sphere_{res.result.method}_{res.result.preset}.obj"
        U, F = read_mesh(path)
        assert np.array_equal(F, win.state.mesh.F)
        assert np.allclose(U, res.result.U, rtol=1e-6, atol=1e-9)


def test_camera_shortcuts(qtbot, tmp_path, sphere_path):
    win = make_window(qtbot, tmp_path, sphere_path, methods="none")
    win.activateWindow()
    cams = {id(r.camera) for r in win.grid.plotter.renderers}
    assert len(cams) == 1  # one shared camera
    cam = win.grid.plotter.renderers[0].camera
    win.grid.standard_view("+Z")
    direction = np.subtract(cam.position, cam.focal_point)
    assert direction[2] > 0 and np.allclose(direction[:2], 0, atol=1e-6 * abs(direction[2]))
    win.grid.standard_view("-X")
    direction = np.subtract(cam.position, cam.focal_point)
    assert direction[0] < 0 and np.allclose(direction[1:], 0, atol=1e-6 * abs(direction[0]))
    win.parallel_action.trigger()
    assert cam.parallel_projection
    win.wire_action.trigger()
    assert all(a.prop.style.lower() == "wireframe" for a in win.grid.actors.values())
    win.wire_action.trigger()
    assert all(a.prop.style.lower() == "surface" for a in win.grid.actors.values())
    shortcuts = {a.shortcut().toString() for a in win.actions()}
    assert {"X", "Shift+X", "Y", "Shift+Y", "Z", "Shift+Z", "R", "W", "P", "Esc"} <= shortcuts


def test_first_view_frames_a_long_mesh_along_its_principal_axes(qtbot, tmp_path):
    from conftest import icosphere

    from carpal_denoise.mesh.io import write_mesh

    V, F = icosphere(3)
    V = V * [4.0, 1.0, 0.3]  # long in x, thin in z
    c, s = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    path = tmp_path / "long.ply"
    write_mesh(path, V @ R.T + [5.0, -2.0, 1.0], F)
    win = make_window(qtbot, tmp_path, path, methods="none")
    cam = win.grid.plotter.renderers[0].camera

    def check():
        back = np.subtract(cam.position, cam.focal_point)
        back /= np.linalg.norm(back)
        assert abs(back @ R[:, 2]) > 0.999  # looking along the thin axis
        img = win.grid.screenshot(None)
        rows, cols = win.grid.viewport_boxes(*img.shape[:2])["clean"]
        mask = _bright(img[rows, cols])
        mask[:30] = False  # the title
        ys, xs = np.nonzero(mask)
        h, w = mask.shape
        # the long axis lies along the cell's longer side, which the mesh fills, with a
        # border all round
        up = R[:, 1] if w >= h else R[:, 0]  # R's columns: the long, middle, thin axis
        assert abs(np.asarray(cam.up) @ up) > 0.999
        if w >= h:
            assert xs.max() - xs.min() > 0.75 * w
        else:
            assert ys.max() - ys.min() > 0.75 * (h - 30)
        assert xs.min() > 0 and xs.max() < w - 1 and ys.min() > 30 and ys.max() < h - 1

    check()
    cam.Azimuth(50)
    cam.Elevation(20)
    cam.OrthogonalizeViewUp()
    win.grid.reset_camera()
    check()
