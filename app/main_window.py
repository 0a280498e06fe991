"""The comparison viewer's main window: it wires the model, the workers and the widgets.

Flow: open a mesh (worker) -> make the noisy case (worker) -> run every enabled slot
(one worker each) -> each result updates its view, its table row and the shared
colour range.  Editing a slot's parameters cancels its stale run and starts a new
one after a short pause; editing the noise restarts everything.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from PySide6.QtCore import QSettings, Qt, QTimer, Signal
from PySide6.QtGui import QAction, QActionGroup, QKeySequence
from PySide6.QtWidgets import (
    QDockWidget,
    QFileDialog,
    QInputDialog,
    QLabel,
    QMainWindow,
    QMessageBox,
    QProgressBar,
    QPushButton,
    QScrollArea,
    QVBoxLayout,
    QWidget,
)

from denoise.io import READ_FORMATS, WRITE_FORMATS, default_mesh_path
from denoise.mesh import MeshError

from . import export
from .panels import ColorPanel, MethodPanel, NoisePanel, ReportPanel
from .state import COLOR_MODES, NoiseSettings, SlotResult, ViewerState, parse_method_spec
from .table import MetricTable, MetricTableModel
from .views import STANDARD_VIEWS, ComparisonGrid
from .workers import JobRunner, load_job, noise_job, slot_args, slot_job

__all__ = ["MainWindow", "ViewerOptions"]

#: Pause after the last slider movement before a run starts (coalesces drags).
DEBOUNCE_MS = 25
#: Least interval between progress-bar updates.
PROGRESS_MS = 100
RECENT_MAX = 8
SCALES = (1, 2, 3, 4)


@dataclass
class ViewerOptions:
    """What ``carpal-denoise view`` was asked to do (see :mod:`app.__main__`)."""

    mesh: Path | None = None
    noise: NoiseSettings = field(default_factory=NoiseSettings)
    methods: str | None = None
    color: str = "angle"
    screenshot: Path | None = None
    metrics_csv: Path | None = None
    exit_after_export: bool = False
    scale: int = 1
    transparent: bool = False
    size: tuple[int, int] = (1600, 1000)
    quit_after_first_frame: bool = False


class MainWindow(QMainWindow):
    """The viewer window.

    Parameters
    ----------
    options : ViewerOptions, optional
    settings : QSettings, optional
        Where recent files and export options are kept (the user's settings by default).
    start : bool
        Load the mesh of ``options`` at the first event-loop turn.

    Signals
    -------
    first_frame
        The first frame with a mesh was drawn.
    slot_drawn(key)
        A slot's new result is drawn (its metrics are still being computed).
    slot_finished(key)
        A slot's result is drawn and in the table.
    all_finished
        Every enabled slot has a result for the current input.
    error_shown(message)
    """

    first_frame = Signal()
    mesh_loaded = Signal()
    slot_drawn = Signal(str)
    slot_finished = Signal(str)
    all_finished = Signal()
    error_shown = Signal(str)

    def __init__(self, options: ViewerOptions | None = None, *, settings: QSettings | None = None,
                 start: bool = True):
        super().__init__()
        self.options = options or ViewerOptions()
        self.settings = settings or QSettings("carpal-denoise", "viewer")
        self.state = ViewerState(noise=self.options.noise)
        self.exit_code = 0
        self.last_error: str | None = None
        self._error_box: QMessageBox | None = None
        self._closing = False
        self._exported = False
        self._first_frame_done = False
        self._fractions: dict[str, float] = {}
        self._pending: set[str] = set()
        self._tuning: set[str] = set()  # slots rerun for a parameter edit
        self._drawn: set[str] = set()  # slots whose preview is on screen
        self._auto_clim: tuple[float, float] | None = None
        self._clim_shown: tuple[float, float] | None = None
        self._noise_pending = False
        self._t_start = time.perf_counter()

        if self.options.methods:
            keys = parse_method_spec(self.options.methods, self.state.slots)
            for k in sorted(keys):
                if ":" in k:
                    self.state.ensure_slot(k)
            for s in self.state.slots:
                s.enabled = s.key in keys

        self.setWindowTitle("carpal-denoise viewer")
        self.setAcceptDrops(True)
        self.resize(*self.options.size)
        self.runner = JobRunner(self)
        self.runner.returned.connect(self._job_returned)
        self.runner.failed.connect(self._job_failed)
        self.runner.progressed.connect(self._job_progressed)
        self.runner.idle.connect(self._update_progress)

        self.grid = ComparisonGrid(self)
        self.setCentralWidget(self.grid)
        self._build_docks()
        self._build_actions()
        self._build_status()
        self.color_panel.set_mode(self.options.color)
        if self.options.exit_after_export:  # figure making: the grid takes the window
            for dock in (self.controls_dock, self.table_dock, self.report_dock):
                dock.hide()
            self.view_toolbar.hide()
        self._debounce = QTimer(self)
        self._debounce.setSingleShot(True)
        self._debounce.setInterval(DEBOUNCE_MS)
        self._debounce.timeout.connect(self._run_pending)
        self._render_timer = QTimer(self)
        self._render_timer.setSingleShot(True)
        self._render_timer.setInterval(0)
        self._render_timer.timeout.connect(self.grid.render)
        self._progress_timer = QTimer(self)
        self._progress_timer.setSingleShot(True)
        self._progress_timer.setInterval(PROGRESS_MS)
        self._progress_timer.timeout.connect(self._refresh_progress_bar)
        if start:
            QTimer.singleShot(0, lambda: self.open_mesh(self.options.mesh))

    # ================================================================== building
    def _build_docks(self) -> None:
        controls = QWidget()
        lay = QVBoxLayout(controls)
        self.noise_panel = NoisePanel(self.state.noise)
        self.noise_panel.changed.connect(self._noise_edited)
        lay.addWidget(self.noise_panel)
        self.color_panel = ColorPanel()
        self.color_panel.changed.connect(self._recolor)
        lay.addWidget(self.color_panel)
        self.method_panels: dict[str, MethodPanel] = {}
        for slot in self.state.slots:
            panel = MethodPanel(slot)
            panel.edited.connect(self._slot_edited)
            panel.toggled_slot.connect(self._slot_toggled)
            self.method_panels[slot.key] = panel
            lay.addWidget(panel)
        lay.addStretch(1)
        scroll = QScrollArea()
        scroll.setWidgetResizable(True)
        scroll.setWidget(controls)
        scroll.setMinimumWidth(340)
        dock = QDockWidget("Controls", self)
        dock.setObjectName("controls")
        dock.setWidget(scroll)
        self.addDockWidget(Qt.DockWidgetArea.LeftDockWidgetArea, dock)
        self.controls_dock = dock

        self.table_model = MetricTableModel(self)
        self.table = MetricTable(self.table_model)
        dock = QDockWidget("Metrics", self)
        dock.setObjectName("metrics")
        dock.setWidget(self.table)
        self.addDockWidget(Qt.DockWidgetArea.BottomDockWidgetArea, dock)
        self.table_dock = dock

        self.report_panel = ReportPanel()
        dock = QDockWidget("Mesh report", self)
        dock.setObjectName("report")
        dock.setWidget(self.report_panel)
        self.addDockWidget(Qt.DockWidgetArea.LeftDockWidgetArea, dock)
        self.report_dock = dock
        self.tabifyDockWidget(self.controls_dock, self.report_dock)
        self.controls_dock.raise_()
        self.resizeDocks([self.table_dock], [230], Qt.Orientation.Vertical)

    def _action(self, menu, text: str, slot, shortcut=None, *, checkable=False, tip=""):
        act = QAction(text, self)
        if shortcut is not None:
            act.setShortcut(QKeySequence(shortcut))
        act.setCheckable(checkable)
        if tip:
            act.setStatusTip(tip)
        act.triggered.connect(slot)
        menu.addAction(act)
        self.addAction(act)  # shortcuts work wherever the focus is in the window
        return act

    def _build_actions(self) -> None:
        bar = self.menuBar()
        m = bar.addMenu("&File")
        self._action(m, "&Open…", self.open_dialog, QKeySequence.StandardKey.Open)
        self._action(m, "Open the default bone", lambda: self.open_mesh(None))
        self.recent_menu = m.addMenu("Open &recent")
        self._refresh_recent()
        m.addSeparator()
        self._action(m, "Export &screenshot of the grid…", self.export_grid_dialog, "Ctrl+E")
        self._action(m, "Export screenshot of one &view…", self.export_view_dialog, "Ctrl+Shift+E")
        self._action(m, "Export metrics &CSV…", self.export_csv_dialog, "Ctrl+Shift+S")
        self._action(m, "Export &denoised meshes…", self.export_meshes_dialog, "Ctrl+Shift+M")
        sm = m.addMenu("Screenshot scale")
        group = QActionGroup(self)
        saved_scale = int(self.settings.value("export/scale", self.options.scale))
        for s in SCALES:
            act = QAction(f"{s}×", self, checkable=True)
            act.setData(s)
            act.setChecked(s == saved_scale)
            group.addAction(act)
            sm.addAction(act)
        self.scale_group = group
        self.transparent_action = QAction("Transparent background", self, checkable=True)
        self.transparent_action.setChecked(
            self.options.transparent or self.settings.value("export/transparent", False, bool))
        m.addAction(self.transparent_action)
        m.addSeparator()
        self._action(m, "&Quit", self.close, QKeySequence.StandardKey.Quit)

        v = bar.addMenu("&View")
        tb = self.addToolBar("View")
        tb.setObjectName("view-toolbar")
        self.view_toolbar = tb
        keys = {"+X": "X", "-X": "Shift+X", "+Y": "Y", "-Y": "Shift+Y", "+Z": "Z", "-Z": "Shift+Z"}
        for name in STANDARD_VIEWS:
            act = self._action(v, f"View from {name}", lambda _=False, n=name: self.grid.standard_view(n),
                               keys[name])
            act.setIconText(name)
            tb.addAction(act)
        act = self._action(v, "&Reset camera", self.grid.reset_camera, "R")
        act.setIconText("Reset")
        tb.addAction(act)
        self.wire_action = self._action(v, "&Wireframe", self.grid.set_wireframe, "W", checkable=True)
        tb.addAction(self.wire_action)
        self.parallel_action = self._action(v, "&Parallel projection", self.grid.set_parallel, "P",
                                            checkable=True)
        tb.addAction(self.parallel_action)
        self._action(v, "Next &colouring", self._cycle_color, "C")
        v.addSeparator()
        for dock in (self.controls_dock, self.table_dock, self.report_dock):
            v.addAction(dock.toggleViewAction())

        r = bar.addMenu("&Run")
        self._action(r, "&Run all again", self.run_all, "F5")
        self.cancel_action = self._action(r, "&Cancel", self.cancel, "Esc")

    def _build_status(self) -> None:
        sb = self.statusBar()
        self.status_label = QLabel("")
        self.progress = QProgressBar()
        self.progress.setRange(0, 100)
        self.progress.setMaximumWidth(260)
        self.progress.setTextVisible(True)
        self.progress.setFormat("idle")
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.clicked.connect(self.cancel)
        self.cancel_button.setEnabled(False)
        sb.addWidget(self.status_label, 1)
        sb.addPermanentWidget(self.progress)
        sb.addPermanentWidget(self.cancel_button)

    # ================================================================== files
    def open_dialog(self) -> None:
        pattern = " ".join(f"*{e}" for e in READ_FORMATS)
        start = str(self.state.mesh.path.parent) if self.state.mesh and self.state.mesh.path else ""
        path, _ = QFileDialog.getOpenFileName(self, "Open mesh", start,
                                              f"Meshes ({pattern});;All files (*)")
        if path:
            self.open_mesh(path)

    def open_mesh(self, path=None) -> None:
        """Load ``path`` (the default bone when ``None``) in the background."""
        if self._closing:
            return
        self.status_label.setText(f"reading {path or default_mesh_path().name}…")
        self.runner.cancel_all()
        self.runner.start("load", load_job, path, priority=100)
        self._update_progress()

    def _refresh_recent(self) -> None:
        self.recent_menu.clear()
        for p in self.recent_files():
            act = self.recent_menu.addAction(p)
            act.triggered.connect(lambda _=False, p=p: self.open_mesh(p))
        self.recent_menu.setEnabled(bool(self.recent_files()))

    def recent_files(self) -> list[str]:
        value = self.settings.value("recent", [])
        if isinstance(value, str):
            value = [value]
        return [str(v) for v in (value or [])]

    def _remember(self, path: Path) -> None:
        p = str(Path(path).resolve())
        items = [p] + [q for q in self.recent_files() if q != p]
        self.settings.setValue("recent", items[:RECENT_MAX])
        self._refresh_recent()

    def dragEnterEvent(self, event):  # noqa: N802 - Qt API
        if self._dropped_mesh(event) is not None:
            event.acceptProposedAction()

    def dropEvent(self, event):  # noqa: N802 - Qt API
        path = self._dropped_mesh(event)
        if path is not None:
            event.acceptProposedAction()
            self.open_mesh(path)

    @staticmethod
    def _dropped_mesh(event) -> str | None:
        for url in event.mimeData().urls():
            p = url.toLocalFile()
            if p and Path(p).suffix.lower() in READ_FORMATS:
                return p
        return None

    # ================================================================== runs
    def _job_returned(self, key: str, value) -> None:
        if self._closing:
            return
        if key == "load":
            self._mesh_loaded(value)
        elif key == "noise":
            self._case_ready(value)
        elif key.startswith("slot:"):
            self._slot_done(key[5:], value)
        self._update_progress()

    def _job_failed(self, key: str, message: str) -> None:
        if self._closing:
            return
        if key.startswith("slot:"):
            k = key[5:]
            self.grid.update_view(k, title=f"{self.state.slot(k).title()} · failed")
            self._schedule_render()
            message = f"{self.state.slot(k).title()} failed: {message}"
        self.status_label.setText(message.splitlines()[0])
        self._update_progress()
        self.show_error(message)

    def _job_progressed(self, key: str, progress) -> None:
        if isinstance(progress, SlotResult):  # the method is done, metrics follow
            self._slot_drawn(key[5:], progress)
            return
        self._fractions[key] = float(progress.fraction)
        if not self._progress_timer.isActive():
            # QProgressBar repaints synchronously on setValue: at most 10 updates a second
            self._progress_timer.start()

    def _mesh_loaded(self, mesh) -> None:
        self.state.set_mesh(mesh)
        if mesh.path is not None:
            self._remember(mesh.path)
            self.setWindowTitle(f"carpal-denoise viewer — {mesh.path.name}")
        rep = mesh.report
        self.report_panel.show_report(mesh.model, rep.lines())
        self.status_label.setText(f"{mesh.model}: {rep.vertices} vertices, {rep.faces} faces")
        self._rebuild_views()
        self.grid.render()
        if not self._first_frame_done:
            self._first_frame_done = True
            self.first_frame.emit()
            if self.options.quit_after_first_frame:
                print(f"first-frame {time.perf_counter() - self._t_start:.3f}", flush=True)
                QTimer.singleShot(0, self.close)
        self.mesh_loaded.emit()
        self._start_noise()

    def _rebuild_views(self) -> None:
        """Lay out one view per enabled slot (after a load or an enable/disable)."""
        st = self.state
        if st.mesh is None:
            return
        keys = st.view_keys()
        self.grid.set_views(keys, st.mesh.V, st.mesh.F, {k: st.view_title(k) for k in keys})
        for k in keys[1:]:
            res = st.results.get(k)
            if res is not None:
                self.grid.update_view(k, U=res.result.U, angle=res.angle, distance=res.distance)
            elif st.case is not None:
                self.grid.update_view(k, U=st.case.noisy)
        self.table_model.set_slots([(s.key, s.method, s.preset) for s in st.enabled_slots()])
        for s in st.enabled_slots():
            if s.key in st.results:
                self.table_model.set_result(s.key, st.results[s.key].row)
        self._recolor(render=False)

    def _noise_edited(self, noise: NoiseSettings) -> None:
        self._noise_pending = True
        self.runner.cancel_all("slot:")
        self._debounce.start()

    def _start_noise(self) -> None:
        st = self.state
        if st.mesh is None:
            return
        st.set_noise(self.noise_panel.noise())
        self._exported = False
        self.runner.cancel_all("slot:")
        self.table_model.clear_result()
        for k in st.view_keys()[1:]:
            self.grid.update_view(k, title=st.view_title(k))
        self.runner.start("noise", noise_job, st.mesh, st.noise, priority=100)

    def _case_ready(self, case) -> None:
        self.state.set_case(case)
        for s in self.state.enabled_slots():
            self.grid.update_view(s.key, U=case.noisy)
        self._schedule_render()
        self.run_all()

    def run_all(self) -> None:
        """(Re)start every enabled slot on the current case."""
        if self.state.case is None:
            self._start_noise()
            return
        for i, s in enumerate(self.state.enabled_slots()):
            self._start_slot(s.key, priority=-i)

    def _start_slot(self, key: str, priority: int = 0, *, tuning: bool = False) -> None:
        st = self.state
        slot = st.slot(key)
        if tuning:  # keep the colour range while the user tunes
            self._tuning.add(key)
        else:
            self._tuning.discard(key)
        self._drawn.discard(key)
        st.invalidate(key)
        self._exported = False
        self.table_model.clear_result(key)
        self.grid.update_view(key, title=st.view_title(key))
        self._fractions[f"slot:{key}"] = 0.0
        self.runner.start(f"slot:{key}", slot_job, *slot_args(slot, st.case), priority=priority)
        self._update_progress()

    def _slot_drawn(self, key: str, res) -> None:
        """Show a finished run's surface before its metrics arrive."""
        st = self.state
        if not st.slot(key).enabled or st.case is None:
            return
        st.results[key] = res
        self.grid.update_view(key, U=res.result.U, angle=res.angle, distance=res.distance,
                              title=st.view_title(key))
        tuning = key in self._tuning
        changed = self._recolor(render=False, rescale=not tuning)
        self.grid.render([key] if tuning and not changed else None)
        self._drawn.add(key)
        self.slot_drawn.emit(key)

    def _slot_done(self, key: str, res) -> None:
        st = self.state
        if not st.slot(key).enabled or st.case is None:
            return
        if key not in self._drawn:
            self._slot_drawn(key, res)
        self._drawn.discard(key)
        st.results[key] = res
        self.table_model.set_result(key, res.row)
        self.slot_finished.emit(key)
        if st.finished():
            self._update_progress()
            self.status_label.setText("all methods finished")
            self.all_finished.emit()
            self._script_exports()

    def _slot_edited(self, key: str) -> None:
        self.table_model.set_label(key, self.state.slot(key).method, self.state.slot(key).preset)
        if self._debounce.isActive() or self._noise_pending or self.state.case is None:
            # within a drag: the run starts when the slider rests for DEBOUNCE_MS
            self.runner.cancel(f"slot:{key}")
            self._pending.add(key)
        else:  # first change after a rest: start at once (superseding any stale run)
            self._start_slot(key, priority=50, tuning=True)
        self._debounce.start()

    def _run_pending(self) -> None:
        if self._closing:
            return
        if self._noise_pending:
            self._noise_pending = False
            self._pending.clear()
            self._start_noise()
            return
        if self.state.case is None:
            self._pending.clear()
            return
        for key in sorted(self._pending):
            if self.state.slot(key).enabled:
                self._start_slot(key, priority=50, tuning=True)
        self._pending.clear()

    def _slot_toggled(self, key: str, on: bool) -> None:
        self.state.slot(key).enabled = on
        if not on:
            self.runner.cancel(f"slot:{key}")
            self.state.invalidate(key)
        self._rebuild_views()
        self.grid.render()
        if on and self.state.case is not None:
            self._start_slot(key, priority=50)
        elif self.state.finished() and self.state.case is not None:
            self.all_finished.emit()

    def cancel(self) -> None:
        """Stop every running job; unfinished views keep the noisy mesh."""
        live = self.runner.live_keys()
        self.runner.cancel_all()
        for key in live:
            if key.startswith("slot:"):
                k = key[5:]
                self.grid.update_view(k, title=f"{self.state.slot(k).title()} · cancelled")
        self._schedule_render()
        self.status_label.setText("cancelled")
        self._update_progress()

    def _update_progress(self) -> None:
        """Enable Cancel now; redraw the progress bar within PROGRESS_MS."""
        self.cancel_button.setEnabled(bool(self.runner.live_keys()))
        if not self._progress_timer.isActive():
            self._progress_timer.start()

    def _refresh_progress_bar(self) -> None:
        live = self.runner.live_keys()
        self.cancel_button.setEnabled(bool(live))
        if not live:
            self._fractions.clear()
            value, text = (100 if self.state.finished() else 0), "idle"
        else:
            slots = [k for k in live if k.startswith("slot:")]
            if slots:
                frac = sum(self._fractions.get(k, 0.0) for k in slots) / len(slots)
                value, text = int(round(100 * min(max(frac, 0.0), 1.0))), f"{len(slots)} running · %p%"
            else:
                value, text = 0, ("loading…" if "load" in live else "adding noise…")
        # QProgressBar.setValue repaints synchronously, with the GIL held (tens of ms
        # on a software-rendered X server, stalling the workers); with updates off it
        # schedules an ordinary paint instead.
        bar = self.progress
        bar.setUpdatesEnabled(False)
        bar.setFormat(text)
        bar.setValue(value)
        bar.setUpdatesEnabled(True)
        bar.update()

    # ================================================================== colouring
    def _recolor(self, *_, render: bool = True, rescale: bool = True) -> bool:
        """Apply the colouring; return whether the colour range changed.

        With ``rescale=False`` an automatic range keeps its last value (while tuning,
        so colours stay comparable and only the edited view needs a redraw).
        """
        st = self.state
        st.color_mode = self.color_panel.mode_key()
        st.cmap = self.color_panel.cmap.currentText()
        st.clim = self.color_panel.user_clim()
        if st.mesh is None:
            return False
        if st.clim is not None:
            clim = st.clim
        else:
            if rescale or self._auto_clim is None:
                self._auto_clim = st.auto_clim()
            clim = self._auto_clim
        changed = clim != self._clim_shown
        self._clim_shown = clim
        self.color_panel.show_clim(clim)
        self.grid.apply_coloring(st.color_mode, clim, st.cmap, COLOR_MODES[st.color_mode] or "")
        if render:
            self._schedule_render()
        return changed

    def _cycle_color(self) -> None:
        modes = list(COLOR_MODES)
        i = modes.index(self.color_panel.mode_key())
        self.color_panel.set_mode(modes[(i + 1) % len(modes)])

    def _schedule_render(self) -> None:
        self._render_timer.start()

    # ================================================================== exports
    def _protect(self) -> list:
        m = self.state.mesh
        return [m.path] if m is not None and m.path is not None else []

    def export_screenshot(self, path, key: str | None = None, *, scale: int | None = None,
                          transparent: bool | None = None) -> Path:
        """Write the grid (or the view ``key``) as PNG."""
        if self.grid.plotter is None:
            raise MeshError("nothing to capture yet: no mesh is shown")
        scale = self.screenshot_scale() if scale is None else int(scale)
        transparent = self.transparent_action.isChecked() if transparent is None else transparent
        self.grid.render()
        img = self.grid.screenshot(key, scale=scale, transparent=transparent)
        return export.write_png(path, img, protect=self._protect())

    def export_csv(self, path) -> Path:
        """Write the finished rows with the CLI's columns."""
        return export.write_metrics_csv(path, self.state.rows(), protect=self._protect())

    def export_meshes(self, folder, ext: str = ".ply") -> list[Path]:
        st = self.state
        items = [(r.result.method, r.result.preset, r.result.U)
                 for s in st.enabled_slots() if (r := st.results.get(s.key)) is not None]
        if not items:
            raise MeshError("no finished result to export yet")
        return export.write_meshes(folder, st.mesh.model, items, st.mesh.F, ext=ext,
                                   protect=self._protect())

    def screenshot_scale(self) -> int:
        act = self.scale_group.checkedAction()
        return int(act.data()) if act is not None else 1

    def _guarded(self, fn, *args):
        try:
            out = fn(*args)
        except (MeshError, OSError) as exc:
            self.show_error(str(exc))
            return None
        self.status_label.setText(f"wrote {out}")
        return out

    def export_grid_dialog(self) -> None:
        path, _ = QFileDialog.getSaveFileName(self, "Export screenshot", "grid.png", "PNG (*.png)")
        if path:
            self._save_export_settings()
            self._guarded(self.export_screenshot, path)

    def export_view_dialog(self) -> None:
        keys = self.grid.keys
        if not keys:
            return
        titles = [f"{i + 1}: {self.state.view_title(k)}" for i, k in enumerate(keys)]
        item, ok = QInputDialog.getItem(self, "Export one view", "view", titles, 0, False)
        if not ok:
            return
        key = keys[titles.index(item)]
        path, _ = QFileDialog.getSaveFileName(self, "Export view screenshot",
                                              f"{key.replace(':', '_')}.png", "PNG (*.png)")
        if path:
            self._save_export_settings()
            self._guarded(self.export_screenshot, path, key)

    def export_csv_dialog(self) -> None:
        path, _ = QFileDialog.getSaveFileName(self, "Export metrics", "metrics.csv", "CSV (*.csv)")
        if path:
            self._guarded(self.export_csv, path)

    def export_meshes_dialog(self) -> None:
        folder = QFileDialog.getExistingDirectory(self, "Export denoised meshes into")
        if not folder:
            return
        ext, ok = QInputDialog.getItem(self, "Mesh format", "format", list(WRITE_FORMATS), 0, False)
        if ok:
            self._guarded(self.export_meshes, folder, ext)

    def _save_export_settings(self) -> None:
        self.settings.setValue("export/scale", self.screenshot_scale())
        self.settings.setValue("export/transparent", self.transparent_action.isChecked())

    def _script_exports(self) -> None:
        """The exports asked on the command line, once all slots finished."""
        o = self.options
        if self._exported or not (o.screenshot or o.metrics_csv or o.exit_after_export):
            return
        self._exported = True
        try:
            if o.screenshot:
                p = self.export_screenshot(o.screenshot, scale=o.scale, transparent=o.transparent)
                print(f"wrote {p}", flush=True)
            if o.metrics_csv:
                p = self.export_csv(o.metrics_csv)
                print(f"wrote {p}", flush=True)
        except (MeshError, OSError) as exc:
            self.exit_code = 2
            if o.exit_after_export:
                print(f"error: {exc}", file=sys.stderr, flush=True)
            else:
                self.show_error(str(exc))
        if o.exit_after_export:
            QTimer.singleShot(0, self.close)

    # ================================================================== errors, closing
    def show_error(self, message: str) -> None:
        """Show ``message`` in a window-modal dialog; the window stays usable after it."""
        self.last_error = message
        self.error_shown.emit(message)
        if self.options.exit_after_export:
            print(f"error: {message}", file=sys.stderr, flush=True)
            self.exit_code = 2
            QTimer.singleShot(0, self.close)
            return
        if self._error_box is not None:
            self._error_box.close()
        box = QMessageBox(QMessageBox.Icon.Critical, "carpal-denoise", message.splitlines()[0],
                          QMessageBox.StandardButton.Ok, self)
        if "\n" in message:
            box.setDetailedText(message)
        box.setAttribute(Qt.WidgetAttribute.WA_DeleteOnClose)
        box.finished.connect(lambda *_: setattr(self, "_error_box", None))
        self._error_box = box
        box.open()

    def error_box(self) -> QMessageBox | None:
        """The error dialog on screen, if any."""
        return self._error_box

    def closeEvent(self, event):  # noqa: N802 - Qt API
        """Stop the workers (each at its next step), wait for them, free the GL context."""
        self._closing = True
        self._debounce.stop()
        self._render_timer.stop()
        self._progress_timer.stop()
        try:
            self.runner.cancel_all()
            if not self.runner.wait(10000):
                print("warning: a method did not stop within 10 s", file=sys.stderr)
        finally:
            self.grid.close_plotter()
            super().closeEvent(event)
