"""The comparison viewer's main window: it wires the model, the workers and the widgets.

Flow: open a mesh (worker) -> make the noisy case (worker) -> run every enabled slot
(one worker each) -> each result updates its view, its table row and the shared
colour range.  Editing a slot's parameters cancels its stale run and starts a new
one after a short pause; editing the noise restarts everything.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from PySide6.QtCore import QProcess, QSettings, Qt, QTimer, Signal
from PySide6.QtGui import QAction, QActionGroup, QKeySequence
from PySide6.QtWidgets import (
    QDockWidget,
    QFileDialog,
    QInputDialog,
    QLabel,
    QListWidget,
    QMainWindow,
    QMessageBox,
    QProgressBar,
    QPushButton,
    QScrollArea,
    QTableWidget,
    QTableWidgetItem,
    QVBoxLayout,
    QWidget,
)

from carpal_denoise.mesh.io import READ_FORMATS, WRITE_FORMATS, default_mesh_path
from carpal_denoise.mesh.validate import MeshError

from . import export
from .controller import DEBOUNCE_MS, Controller
from .panels import ColorPanel, MethodPanel, NoisePanel, PluginErrors, ReportPanel
from .state import (
    COLOR_MODES,
    SCAN_MODES,
    TRUTH_MODES,
    NoiseSettings,
    ViewerState,
    parse_method_spec,
)
from .table import COLUMNS, MetricTable, MetricTableModel
from .views import STANDARD_VIEWS, ComparisonGrid
from .workers import JobRunner

__all__ = ["DEBOUNCE_MS", "MainWindow", "ViewerOptions"]

#: Least interval between progress-bar updates.
PROGRESS_MS = 100
#: The progress bar is left as it is while every running job is a method run younger than
#: this: any repaint makes Qt compose the whole window again (about 20 ms of software GL
#: on 2 cores, taken from the method: a repaint every 100 ms made a run of ``ours`` 1.7x
#: slower at load 2.6); a short run just ends.
PROGRESS_AFTER_MS = 250
#: Least interval between two drawings of a running method's intermediate estimate
#: (``Progress.estimate``); the newest one waits at most this long.
ESTIMATE_MS = 100
#: A run's estimates are drawn only once it has run this long: a short run is not slowed
#: by renders (the GUI thread's VTK render holds the GIL) and shows its result at once.
ESTIMATE_AFTER_MS = 250
RECENT_MAX = 8
SCALES = (1, 2, 3, 4)
#: Table columns shown for a real scan (no ground truth: the others would be n/a).
SCAN_COLUMNS = ("method", "preset", "Q", "seconds", "iterations")


@dataclass
class ViewerOptions:
    """What ``carpal-denoise view`` was asked to do (see :mod:`app.__main__`)."""

    mesh: Path | None = None
    meshes: list = field(default_factory=list)  # a set of bones (two or more paths)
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
    scan: bool = False  # MESH is a real noisy scan (no ground truth)


class _QtTimer:
    """A single-shot ``QTimer`` as the controller's :class:`~carpal_denoise.app.controller.Timer`."""

    def __init__(self, parent, msecs: int, callback):
        self.timer = QTimer(parent)
        self.timer.setSingleShot(True)
        self.timer.setInterval(msecs)
        self.timer.timeout.connect(callback)

    def start(self) -> None:
        self.timer.start()

    def stop(self) -> None:
        self.timer.stop()

    def is_active(self) -> bool:
        return self.timer.isActive()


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
    tuned(key, result)
        A Tune search finished and its values are applied (``result`` a TuneResult).
    figures_written(paths)
        The Figures menu wrote its files (a dict, figure name to path).
    bones_exported(paths)
        *Export a grid of every bone* wrote one PNG per bone.
    session_checked(matched, differences)
        After a loaded session ran: stored rows matched and the differing values.
    """

    first_frame = Signal()
    tuned = Signal(str, object)
    figures_written = Signal(object)
    session_checked = Signal(int, list)
    mesh_loaded = Signal()
    slot_drawn = Signal(str)
    estimate_drawn = Signal(str)  # a running slot's intermediate surface was drawn
    slot_finished = Signal(str)
    all_finished = Signal()
    error_shown = Signal(str)
    probe_changed = Signal(object)  # face id of the point probe, or None (cleared)
    bones_exported = Signal(list)  # the grid PNGs of every bone, in bone order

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
        self._bone_export: dict | None = None  # the grids of every bone being written
        self._first_frame_done = False
        self._fractions: dict[str, float] = {}
        self._shown: dict[str, object] = {}  # slot key -> the Result its view shows
        self._auto_clim: tuple[float, float] | None = None
        self._clim_shown: tuple[float, float] | None = None
        self._t_start = time.perf_counter()
        self.figure_process = None  # QProcess of the Figures menu
        from carpal_denoise.experiments.tune import DEFAULT_BUDGET

        self.tune_budget = DEFAULT_BUDGET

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
        # The run flow (scheduling, debounce, supersede, tuning, sessions, undo) has no Qt:
        # the window forwards the jobs' reports to it and draws what its events say.
        self.controller = Controller(self.state, self.runner,
                                     make_timer=lambda ms, cb: _QtTimer(self, ms, cb),
                                     wait_for_view=True)
        for sig, handler in ((self.runner.returned, self.controller.job_returned),
                             (self.runner.failed, self.controller.job_failed),
                             (self.runner.progressed, self.controller.job_progressed)):
            sig.connect(handler)
            sig.connect(lambda *_: self._update_progress())
        self.runner.idle.connect(self._update_progress)

        self.grid = ComparisonGrid(self)
        self.setCentralWidget(self.grid)
        self._presenting: set[str] = set()  # slots drawn whose frame is not on screen yet
        self.grid.presented.connect(self._presented)
        self._build_docks()
        self._build_actions()
        self._build_status()
        self.color_panel.set_mode(self.options.color)
        if self.options.exit_after_export:  # figure making: the grid takes the window
            for dock in (self.controls_dock, self.table_dock, self.report_dock, self.probe_dock):
                dock.hide()
            self.view_toolbar.hide()
        self._connect_controller()
        self._render_timer = QTimer(self)
        self._render_timer.setSingleShot(True)
        self._render_timer.setInterval(0)
        self._render_timer.timeout.connect(self._render_pending)
        self._render_keys: set[str] | None = None  # views of the pending render (None: all)
        self._progress_timer = QTimer(self)
        self._progress_timer.setSingleShot(True)
        self._progress_timer.setInterval(PROGRESS_MS)
        self._progress_timer.timeout.connect(self._refresh_progress_bar)
        self._estimates: dict[str, object] = {}  # slot key -> newest undrawn estimate
        self._estimate_shown = 0.0  # time.perf_counter() of the last estimate drawn
        self._run_started: dict[str, float] = {}  # slot key -> start of its run
        self._estimate_timer = QTimer(self)
        self._estimate_timer.setSingleShot(True)
        self._estimate_timer.timeout.connect(self._draw_estimates)
        if start:
            QTimer.singleShot(0, self._open_start)

    def _open_start(self) -> None:
        o = self.options
        if len(o.meshes) > 1:
            self.open_bones(o.meshes, scan=o.scan)
        else:
            self.open_mesh(o.meshes[0] if o.meshes else o.mesh, scan=o.scan)

    def open_bones(self, paths, *, scan: bool = False) -> None:
        """Open a set of bones: a list dock switches between them; each keeps its settings."""
        if not self._closing:
            self.controller.open_bones(paths, scan=scan)
            self._update_progress()

    def _bones_changed(self, paths: list) -> None:
        lst = self.bone_list
        lst.blockSignals(True)
        lst.clear()
        for p in paths:
            lst.addItem(Path(p).stem)
        lst.blockSignals(False)
        self.bones_dock.setVisible(len(paths) > 1 and not self.options.exit_after_export)

    def _bone_switched(self, index: int) -> None:
        lst = self.bone_list
        lst.blockSignals(True)
        lst.setCurrentRow(index)
        lst.blockSignals(False)

    # ================================================================== building
    def _build_docks(self) -> None:
        controls = QWidget()
        lay = QVBoxLayout(controls)
        self.plugin_errors = PluginErrors()  # failed method plug-ins, by name
        lay.addWidget(self.plugin_errors)
        self.noise_panel = NoisePanel(self.state.noise)
        self.noise_panel.changed.connect(self._noise_edited)
        lay.addWidget(self.noise_panel)
        self.color_panel = ColorPanel()
        self.color_panel.changed.connect(self._recolor)
        lay.addWidget(self.color_panel)
        self.method_panels: dict[str, MethodPanel] = {}
        self._panel_layout = lay
        for slot in self.state.slots:
            self._add_panel(slot)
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

        self.probe_table = QTableWidget(0, 3)
        self.probe_table.setEditTriggers(QTableWidget.EditTrigger.NoEditTriggers)
        self.probe_table.verticalHeader().hide()
        self.probe_table.horizontalHeader().setStretchLastSection(True)
        self.probe_label = QLabel("click a point on any view; Esc clears it")
        self.probe_label.setWordWrap(True)
        box = QWidget()
        blay = QVBoxLayout(box)
        blay.setContentsMargins(4, 4, 4, 4)
        blay.addWidget(self.probe_label)
        blay.addWidget(self.probe_table)
        dock = QDockWidget("Probe", self)
        dock.setObjectName("probe")
        dock.setWidget(box)
        self.probe_dock = dock
        self.grid.probed.connect(lambda _key, face: self.set_probe(face))

        self.bone_list = QListWidget()
        self.bone_list.setMaximumWidth(180)  # names only: the grid keeps its room
        self.bone_list.currentRowChanged.connect(lambda i: self.controller.switch_bone(i))
        dock = QDockWidget("Bones", self)
        dock.setObjectName("bones")
        dock.setWidget(self.bone_list)
        self.addDockWidget(Qt.DockWidgetArea.RightDockWidgetArea, dock)
        dock.hide()
        self.bones_dock = dock

        self.report_panel = ReportPanel()
        dock = QDockWidget("Mesh report", self)
        dock.setObjectName("report")
        dock.setWidget(self.report_panel)
        self.addDockWidget(Qt.DockWidgetArea.LeftDockWidgetArea, dock)
        self.report_dock = dock
        self.tabifyDockWidget(self.controls_dock, self.report_dock)
        # a tab beside the controls: the grid keeps its room
        self.addDockWidget(Qt.DockWidgetArea.LeftDockWidgetArea, self.probe_dock)
        self.tabifyDockWidget(self.report_dock, self.probe_dock)
        self.controls_dock.raise_()
        self.resizeDocks([self.table_dock], [230], Qt.Orientation.Vertical)

    def _add_panel(self, slot) -> MethodPanel:
        panel = MethodPanel(slot)
        panel.edited.connect(self._slot_edited)
        panel.toggled_slot.connect(self._slot_toggled)
        panel.tune_requested.connect(self.tune_slot)
        self.method_panels[slot.key] = panel
        n = self._panel_layout.count()
        if n and self._panel_layout.itemAt(n - 1).spacerItem() is not None:
            self._panel_layout.insertWidget(n - 1, panel)  # above the stretch
        else:
            self._panel_layout.addWidget(panel)
        return panel

    def _ensure_panel(self, key: str):
        """The slot ``key`` with its panel (made when missing, e.g. by a session)."""
        slot = self.state.ensure_slot(key)
        if key not in self.method_panels:
            self._add_panel(slot)
        return slot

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
        self._action(m, "Open noisy &scan (no ground truth)…", self.open_scan_dialog,
                     tip="a real scan: the methods run on it as it is; no clean mesh, "
                         "so only Q and the displacement from the input are shown")
        self.recent_menu = m.addMenu("Open &recent")
        self._refresh_recent()
        m.addSeparator()
        self._action(m, "Save session…", self.save_session_dialog,
                     tip="mesh (path and sha256), noise, methods and every parameter, as JSON")
        self._action(m, "&Load session…", self.load_session_dialog)
        m.addSeparator()
        self._action(m, "Export &screenshot of the grid…", self.export_grid_dialog, "Ctrl+E")
        self._action(m, "Export screenshot of one &view…", self.export_view_dialog, "Ctrl+Shift+E")
        self.export_bones_action = self._action(
            m, "Export a grid of every &bone…", self.export_bones_dialog,
            tip="one grid PNG per bone of the set, <model>.png in a folder; bones not run yet "
                "are run first")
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

        e = bar.addMenu("&Edit")
        self.undo_action = self._action(e, "&Undo", self.undo, QKeySequence.StandardKey.Undo)
        self.redo_action = self._action(e, "&Redo", self.redo, "Ctrl+Shift+Z")
        self.undo_action.setEnabled(False)
        self.redo_action.setEnabled(False)
        self.edit_menu = e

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
        for dock in (self.controls_dock, self.table_dock, self.report_dock, self.probe_dock):
            v.addAction(dock.toggleViewAction())

        fm = bar.addMenu("F&igures")
        self._action(fm, "Paper's &figures into a folder…", lambda: self.figures_dialog(True),
                     tip="Fig. 1 and 3 (Laplacian of ours/paper), 6-8 (comparison with inset), "
                         "9-13 (normal errors) of the results shown (carpal_denoise.experiments.figures)")
        self._action(fm, "Comparison and error plots only…", lambda: self.figures_dialog(False))

        r = bar.addMenu("&Run")
        self._action(r, "&Run all again", self.run_all, "F5")
        self.cancel_action = self._action(r, "&Cancel (Esc clears the probe first)", self._escape,
                                          "Esc")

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
        paths, _ = QFileDialog.getOpenFileNames(self, "Open mesh (several: a set of bones)", start,
                                                f"Meshes ({pattern});;All files (*)")
        if len(paths) > 1:
            self.open_bones(paths)
        elif paths:
            self.open_mesh(paths[0])

    def open_scan_dialog(self) -> None:
        pattern = " ".join(f"*{e}" for e in READ_FORMATS)
        path, _ = QFileDialog.getOpenFileName(self, "Open a noisy scan (no ground truth)", "",
                                              f"Meshes ({pattern});;All files (*)")
        if path:
            self.open_mesh(path, scan=True)

    def open_mesh(self, path=None, *, scan: bool = False) -> None:
        """Load ``path`` (the default bone when ``None``) in the background.

        Parameters
        ----------
        path : str or os.PathLike, optional
        scan : bool
            The file is a real noisy scan: the methods run on it as it is, there is no
            clean mesh, and only Q and the displacement from the input are shown.
        """
        if self._closing:
            return
        self.controller.open_mesh(path, scan=scan)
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
    def _connect_controller(self) -> None:
        """Draw what the state's events say changed, and what the controller reports
        besides (progress, failures, tuning, undo, bones); psygnal signals both."""
        st = self.state
        st.mesh_changed.connect(self._mesh_loaded)
        st.report_changed.connect(lambda m: self.report_panel.show_report(m.model, m.report.lines()))
        st.case_changed.connect(self._case_changed)
        st.result_changed.connect(self._result_changed)
        st.slots_changed.connect(self._slots_changed)
        c = self.controller
        c.loading.connect(self._on_loading)
        c.draw_measured.connect(lambda d: self.table_model.add_draw(d.key, d.row))
        c.progress.connect(self._progressed)
        c.estimate.connect(self._estimate_arrived)
        c.all_finished.connect(self._all_finished)
        c.failed.connect(self._job_failed)
        c.cancelled.connect(self._cancelled)
        c.tune_started.connect(self._tune_started)
        c.tuned.connect(self._tune_done)
        c.tune_stopped.connect(lambda k, text: self.method_panels[k].show_tuned(text))
        c.settings_restored.connect(self._settings_restored)
        c.session_checked.connect(self._session_checked)
        c.history_changed.connect(self._update_edit_menu)
        c.bones_changed.connect(self._bones_changed)
        c.bone_switched.connect(self._bone_switched)

    def _on_loading(self, path) -> None:
        self.status_label.setText(f"reading {path or default_mesh_path().name}…")

    @property
    def tuned_results(self) -> dict:
        """Slot key -> the TuneResult applied to it."""
        return self.controller.tuned_results

    def _start_slot(self, key: str, priority: int = 0, *, tuning: bool = False) -> None:
        self.controller.start_slot(key, priority, tuning=tuning)

    def _job_failed(self, key: str, message: str) -> None:
        if self._closing:
            return
        if key.startswith("tune:"):
            k = key[5:]
            message = f"tuning {self.state.slot(k).title()} failed: {message}"
        elif key.startswith("slot:"):
            k = key[5:]
            self.grid.update_view(k, title=f"{self.state.slot(k).title()} · failed")
            self._schedule_render()
            message = f"{self.state.slot(k).title()} failed: {message}"
        elif key == "load":
            self.grid.set_placeholder_text("no mesh loaded: File ▸ Open… (Ctrl+O) or drop a file here")
        if self._bone_export is not None and not key.startswith(("tune:", "report")):
            self._stop_bone_export(f"export of every bone stopped: {message.splitlines()[0]}")
        self.status_label.setText(message.splitlines()[0])
        self._update_progress()
        self.show_error(message)

    def _progressed(self, key: str, fraction: float) -> None:
        self._fractions[key] = fraction
        if not self._progress_timer.isActive():
            # QProgressBar repaints synchronously on setValue: at most 10 updates a second
            self._progress_timer.start(PROGRESS_MS)

    def _estimate_arrived(self, key: str, U) -> None:
        """Keep the newest intermediate surface of a running slot; draw it at most every
        ESTIMATE_MS, only once the run has lasted ESTIMATE_AFTER_MS, and not when the run's
        progress says it ends within ESTIMATE_MS (a render then would only delay the result)."""
        elapsed = time.perf_counter() - self._run_started.get(key, 0.0)
        if 1000 * elapsed < ESTIMATE_AFTER_MS:
            return
        done = self._fractions.get(f"slot:{key}", 0.0)
        if done > 0 and 1000 * elapsed * (1 - done) / done < ESTIMATE_MS:
            return
        self._estimates[key] = U
        if not self._estimate_timer.isActive():
            wait = ESTIMATE_MS - 1000 * (time.perf_counter() - self._estimate_shown)
            self._estimate_timer.start(max(0, int(wait)))

    def _mesh_loaded(self, mesh) -> None:
        self._shown.clear()
        scan = self.state.scan
        self._apply_scan_mode(scan)
        if mesh.path is not None:
            self._remember(mesh.path)
            self.setWindowTitle(f"carpal-denoise viewer — {mesh.path.name}")
        if mesh.report is not None:
            self.report_panel.show_report(mesh.model, mesh.report.lines())
        else:  # a big mesh: shown first, its report follows from a worker
            self.report_panel.show_report(mesh.model, ["computing the report…"])
        self.status_label.setText(f"{mesh.model}: {len(mesh.V)} vertices, {len(mesh.F)} faces")
        self._rebuild_views()
        self._fill_probe()
        self.grid.render()
        if not self._first_frame_done:
            self._first_frame_done = True
            self.first_frame.emit()
            if self.options.quit_after_first_frame:
                print(f"first-frame {time.perf_counter() - self._t_start:.3f}", flush=True)
                QTimer.singleShot(0, self.close)
        self.mesh_loaded.emit()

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
            if s.key in st.results and st.results[s.key].measured:
                self.table_model.set_draws(s.key, st.results[s.key].rows)
        shown = [s for s in st.enabled_slots() if s.key in keys]
        self.color_panel.set_methods([(s.key, s.title()) for s in shown if s.key != "noisy"]
                                     + [(s.key, s.title()) for s in shown if s.key == "noisy"])
        self._recolor(render=False, record=False)
        self._refresh_probe()

    def _noise_edited(self, noise: NoiseSettings) -> None:
        self.controller.edit_noise(noise)

    def _case_changed(self, case) -> None:
        """A new noisy input (``None`` while it is made): every view starts from it."""
        st = self.state
        self._exported = False
        self._shown.clear()
        self.table_model.clear_result()
        if case is None:
            for k in st.view_keys()[1:]:
                self.grid.update_view(k, title=st.view_title(k))
            return
        self.table_model.set_expected(len(st.draws))
        for s in st.enabled_slots():
            self.grid.update_view(s.key, U=case.noisy, title=st.view_title(s.key))
        self._refresh_probe()
        self._schedule_render()

    def _result_changed(self, key: str, res) -> None:
        """A slot reruns (``res`` None), has a surface to draw, or has its metrics too."""
        if not self.state.slot(key).enabled:
            return
        if res is None:
            self._shown.pop(key, None)
            self._slot_started(key)
            return
        if self._shown.get(key) is not res.result:
            self._shown[key] = res.result
            self._slot_drawn(key, res)
        if res.measured:
            self._slot_done(key, res)

    def _apply_scan_mode(self, scan: bool) -> None:
        """Switch the controls between a clean mesh with noise and a real scan."""
        self.noise_panel.setEnabled(not scan)
        self.noise_panel.setToolTip("a real scan is used as it is: no noise is injected"
                                    if scan else "")
        self.color_panel.set_modes(SCAN_MODES if scan else TRUTH_MODES)
        for c, (name, *_rest) in enumerate(COLUMNS):
            self.table.setColumnHidden(c, scan and name not in SCAN_COLUMNS)
        self.table_dock.setWindowTitle(
            "Metrics — real scan, no ground truth: Q only" if scan else "Metrics")
        for panel in self.method_panels.values():
            panel.tune_button.setEnabled(not scan)
            panel.tune_button.setToolTip(
                "tuning needs a clean mesh to measure Ef against; a real scan has none"
                if scan else panel.tune_button.toolTip())

    def run_all(self) -> None:
        """(Re)start every enabled slot on the current case."""
        self.controller.run_all()

    def _slot_started(self, key: str) -> None:
        self._exported = False
        self.table_model.clear_result(key)
        self.grid.update_view(key, title=self.state.view_title(key))
        self._fractions[f"slot:{key}"] = 0.0
        self._run_started[key] = time.perf_counter()
        self._update_progress()

    def _draw_estimates(self) -> None:
        """Draw the newest intermediate surface of every running slot (its views only)."""
        pending, self._estimates = self._estimates, {}
        if self.state.case is None or self._closing:
            return
        keys = [k for k, U in pending.items()
                if self.runner.is_live(f"slot:{k}") and not self.controller.is_drawn(k)
                and self.state.slot(k).enabled and len(U) == len(self.state.case.noisy)]
        for k in keys:
            self.grid.show_estimate(k, pending[k])
        if keys:
            self.grid.render(keys)
            self._estimate_shown = time.perf_counter()
            for k in keys:
                self.estimate_drawn.emit(k)

    def _slot_drawn(self, key: str, res) -> None:
        """Show a finished run's surface before its metrics arrive."""
        st = self.state
        self.grid.update_view(key, U=res.result.U, angle=res.angle, distance=res.distance,
                              title=st.view_title(key))
        tuning = self.controller.is_tuning(key)
        self._refresh_probe()
        changed = self._recolor(render=False, rescale=not tuning, record=False)
        self.grid.render([key] if tuning and not changed else None)
        self.slot_drawn.emit(key)
        # the job's metrics wait until this frame is on screen (a hidden view is never
        # composed: at once)
        if self.grid.plotter is not None and self.grid.plotter.isVisible():
            self._presenting.add(key)
        else:
            self.controller.view_shown(key)

    def _presented(self) -> None:
        """The window shows the last frame: the drawn slots' metrics may start."""
        keys, self._presenting = self._presenting, set()
        for key in keys:
            self.controller.view_shown(key)

    def _slot_done(self, key: str, res) -> None:
        st = self.state
        self.table_model.set_draws(key, res.rows)
        if st.scan:  # the title shows Q, known only now
            self.grid.update_view(key, title=st.view_title(key))
            self._schedule_render()
        self.slot_finished.emit(key)

    def _all_finished(self) -> None:
        self._update_progress()
        self.status_label.setText("all methods finished")
        self.all_finished.emit()
        self._script_exports()
        if self._bone_export is not None:
            QTimer.singleShot(0, self._export_next_bone)

    def _slot_edited(self, key: str) -> None:
        self.table_model.set_label(key, self.state.slot(key).method, self.state.slot(key).preset)
        self.controller.edit_slot(key)
        self._update_progress()

    def _slot_toggled(self, key: str, on: bool) -> None:
        self.controller.set_enabled(key, on)
        if not on and self.state.finished() and self.state.case is not None:
            self.all_finished.emit()

    def _slots_changed(self) -> None:
        for slot in self.state.slots:
            if slot.key not in self.method_panels:
                self._add_panel(slot)
        self._rebuild_views()
        self.grid.render()

    def _settings_restored(self) -> None:
        """Show the settings undo, redo or a session put back (without new edits)."""
        st, c = self.state, self.controller
        self.noise_panel.set_noise(c.noise)
        for slot in st.slots:
            panel = self.method_panels.get(slot.key) or self._add_panel(slot)
            panel.blockSignals(True)
            panel.setChecked(slot.enabled)
            panel.blockSignals(False)
            panel.refresh()
            self.table_model.set_label(slot.key, slot.method, slot.preset)
        self.color_panel.set_state(st.color_mode, st.cmap, st.clim, st.diff_pair)
        self._recolor(record=False)

    def undo(self) -> None:
        """Take back the last change of noise, methods, parameters or colouring."""
        self.controller.undo()

    def redo(self) -> None:
        self.controller.redo()

    def _update_edit_menu(self) -> None:
        u, r = self.controller.undo_text(), self.controller.redo_text()
        self.undo_action.setText(f"&Undo {u}" if u else "&Undo")
        self.undo_action.setEnabled(u is not None)
        self.redo_action.setText(f"&Redo {r}" if r else "&Redo")
        self.redo_action.setEnabled(r is not None)

    # ================================================================== point probe
    def set_probe(self, face: int | None) -> None:
        """Probe face ``face``: a marker on it in every view and each method's values there."""
        st = self.state
        if face is not None and (st.mesh is None or not 0 <= face < len(st.mesh.F)):
            face = None
        self.grid.show_probe(face)
        self._fill_probe()
        (self.probe_dock if face is not None else self.controls_dock).raise_()
        self._schedule_render()
        self.probe_changed.emit(face)

    def clear_probe(self) -> None:
        self.set_probe(None)

    def _fill_probe(self) -> None:
        face = self.grid.probe_face
        t = self.probe_table
        scan = self.state.scan
        t.setHorizontalHeaderLabels(
            ["view", "displacement" if scan else "angle error (°)",
             "" if scan else "distance to clean"])
        if face is None:
            t.setRowCount(0)
            self.probe_label.setText("click a point on any view; Esc clears it")
            return
        rows = self.state.probe(face)
        self.probe_label.setText(f"face {face} (mean of its 3 vertices for distances)")
        t.setRowCount(len(rows))
        for i, r in enumerate(rows):
            cells = ([r["title"], f"{r['distance']:.4g}", ""] if scan else
                     [r["title"], f"{r['angle']:.2f}", f"{r['distance']:.4g}"])
            for j, text in enumerate(cells):
                t.setItem(i, j, QTableWidgetItem(text))
        t.resizeColumnsToContents()

    def _refresh_probe(self) -> None:
        if self.grid.probe_face is not None:
            self.grid.show_probe(self.grid.probe_face)  # the views' vertices moved
            self._fill_probe()

    def _escape(self) -> None:
        """Esc: clear the probe when one is shown, else cancel the running jobs."""
        if self.grid.probe_face is not None:
            self.clear_probe()
        else:
            self.cancel()

    def cancel(self) -> None:
        """Stop every running job; unfinished views keep the noisy mesh."""
        self._stop_bone_export("export of every bone cancelled")
        self.controller.cancel()
        self.stop_figures()

    def _cancelled(self, live: list) -> None:
        views = []  # only the cancelled views changed
        for key in live:
            if key.startswith("tune:"):
                self.method_panels[key[5:]].show_tuned("tuning stopped")
            if key == "report":
                self.report_panel.show_report(self.state.mesh.model, ["report cancelled"])
            if key.startswith("slot:"):
                k = key[5:]
                self.grid.settle_estimate(k)  # the last estimate drawn, on the full mesh
                self.grid.update_view(k, title=f"{self.state.slot(k).title()} · cancelled")
                views.append(k)
        self._schedule_render(views)
        self.status_label.setText("cancelled")
        self._update_progress()

    def _update_progress(self) -> None:
        """Enable Cancel now; redraw the progress bar within PROGRESS_MS."""
        self.cancel_button.setEnabled(bool(self.runner.live_keys())
                                      or self.figure_process is not None)
        for key, panel in self.method_panels.items():
            running = self.runner.is_live(f"tune:{key}")
            if running == (panel.tune_button.text() != "Tune"):
                continue
            if not running and panel.tune_label.text() == "tuning…":
                panel.show_tuned("tuning stopped")
            panel.set_tuning(running)
        # idle: within PROGRESS_MS even if a young run had put the refresh off
        if not self._progress_timer.isActive() or not self.runner.live_keys():
            self._progress_timer.start(PROGRESS_MS)

    def _refresh_progress_bar(self) -> None:
        live = self.runner.live_keys()
        self.cancel_button.setEnabled(bool(live) or self.figure_process is not None)
        if live and all(k.startswith("slot:") for k in live):
            now = time.perf_counter()
            young = [PROGRESS_AFTER_MS - 1000 * (now - self._run_started.get(k[5:], 0.0)) for k in live]
            if min(young) > 0:  # every run is young: look again when the oldest is not
                self._progress_timer.start(int(min(young)) + 1)
                return
        if not live:
            self._fractions.clear()
            value, text = (100 if self.state.finished() else 0), "idle"
        else:
            slots = [k for k in live if k.startswith(("slot:", "tune:"))]
            if slots:
                frac = sum(self._fractions.get(k, 0.0) for k in slots) / len(slots)
                value, text = int(round(100 * min(max(frac, 0.0), 1.0))), f"{len(slots)} running · %p%"
            else:
                value, text = 0, ("loading…" if "load" in live else "adding noise…"
                                  if "noise" in live else "mesh report…")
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
    def _recolor(self, *_, render: bool = True, rescale: bool = True, record: bool = True) -> bool:
        """Apply the colouring; return whether the colour range changed.

        With ``rescale=False`` an automatic range keeps its last value (while tuning,
        so colours stay comparable and only the edited view needs a redraw).  With
        ``record`` a change of the colouring is an undo step.
        """
        st = self.state
        panel = self.color_panel
        coloring = (panel.mode_key(), panel.cmap.currentText(), panel.user_clim(), panel.pair())
        if record:
            self.controller.set_coloring(*coloring)
        else:
            st.color_mode, st.cmap, st.clim, st.diff_pair = coloring
        if st.mesh is None:
            return False
        plain = ["clean"]
        if st.color_mode == "difference":
            diff = st.difference()
            pair = st.diff_pair if diff is not None else ()
            for k in pair:
                self.grid.update_view(k, difference=diff)
            plain = [k for k in self.grid.keys if k not in pair]
        if st.clim is not None:
            clim = st.clim
        else:
            if rescale or self._auto_clim is None:
                self._auto_clim = st.auto_clim()
            clim = self._auto_clim
        changed = clim != self._clim_shown
        self._clim_shown = clim
        self.color_panel.show_clim(clim)
        self.grid.apply_coloring(st.color_mode, clim, st.cmap, COLOR_MODES[st.color_mode] or "",
                                 plain=plain)
        if render:
            self._schedule_render()
        return changed

    def _cycle_color(self) -> None:
        modes = self.color_panel.modes()
        i = modes.index(self.color_panel.mode_key())
        self.color_panel.set_mode(modes[(i + 1) % len(modes)])

    def _schedule_render(self, keys: list[str] | None = None) -> None:
        """Render soon: only the views ``keys`` when nothing else is pending, else all."""
        if self._render_timer.isActive():
            pending = self._render_keys
            self._render_keys = None if pending is None or keys is None else pending | set(keys)
        else:
            self._render_keys = None if keys is None else set(keys)
        self._render_timer.start()

    def _render_pending(self) -> None:
        keys, self._render_keys = self._render_keys, None
        self.grid.render(None if keys is None else sorted(keys))

    # ================================================================== tuning
    def tune_slot(self, key: str) -> None:
        """Tune a slot's parameters in the background (press again to stop).

        Runs :func:`carpal_denoise.experiments.tune.tune_steps` from the slot's preset on the tuning case
        (the same clean mesh and noise, another seed), then sets the values found on
        the sliders, shows them under the panel and reruns the slot.
        """
        try:
            self.controller.tune(key, int(self.tune_budget))
        except MeshError as exc:
            self.show_error(str(exc))
        self._update_progress()

    def _tune_started(self, key: str) -> None:
        self._fractions[f"tune:{key}"] = 0.0
        self.method_panels[key].set_tuning(True)
        self.status_label.setText(
            f"tuning {self.state.slot(key).title()} (at most {self.tune_budget} runs)…")

    def _tune_done(self, key: str, result) -> None:
        panel = self.method_panels[key]
        panel.set_tuning(False)
        panel.refresh()
        panel.show_tuned("tuned: " + result.describe())
        self.status_label.setText(result.describe())
        self.table_model.set_label(key, self.state.slot(key).method, self.state.slot(key).preset)
        self.tuned.emit(key, result)

    # ================================================================== sessions
    def current_session(self):
        """A :class:`carpal_denoise.experiments.session.Session` of what is shown (every parameter value)."""
        return self.controller.current_session()

    def save_session_to(self, path) -> Path:
        """Write the current session as JSON (atomically; never onto the input mesh)."""
        from carpal_denoise.experiments.session import save_session

        return save_session(path, self.current_session(), protect=self._protect())

    def load_session_from(self, path) -> None:
        """Apply a session: noise, methods and parameters, then open its mesh and run.

        Once every method has finished, the numbers are compared with the session's
        stored rows (:func:`carpal_denoise.experiments.session.compare_results`); a difference is shown.
        """
        notes = self.controller.load_session(path)
        for panel in self.method_panels.values():
            panel.show_tuned("")
        if notes:
            self.status_label.setText("; ".join(notes))

    def _session_checked(self, matched: int, diffs: list) -> None:
        self.session_checked.emit(matched, diffs)
        if diffs:
            self.show_error(f"the session did not reproduce {len(diffs)} value(s)\n"
                            + "\n".join(diffs[:40]))
        else:
            self.status_label.setText(f"session reproduced: {matched} stored rows give the "
                                      "same numbers")

    def save_session_dialog(self) -> None:
        path, _ = QFileDialog.getSaveFileName(self, "Save session", "session.json", "JSON (*.json)")
        if path:
            self._guarded(self.save_session_to, path)

    def load_session_dialog(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Load session", "", "JSON (*.json)")
        if path:
            try:
                self.load_session_from(path)
            except (MeshError, OSError) as exc:
                self.show_error(str(exc))

    # ================================================================== figures
    def figure_results(self) -> dict:
        """Finished method results shown now, by view title (the figures' labels)."""
        st = self.state
        return {st.slot(s.key).title(): r.result.U for s in st.enabled_slots()
                if s.method != "none" and (r := st.results.get(s.key)) is not None}

    def make_figures(self, folder, *, laplacian: bool = True) -> None:
        """Write the paper's figures of the results shown into ``folder``.

        :func:`carpal_denoise.experiments.figures.make_figures` runs in a child process
        (:mod:`app.figure_proc`): it draws with matplotlib and an off-screen VTK window,
        which may neither block the GUI thread for seconds nor run on a worker thread
        (only the GUI thread touches VTK here).  Its progress lines go to the status bar;
        *Cancel* or closing the window stops it.  :attr:`figures_written` reports the
        files.
        """
        from .figure_proc import write_input

        st = self.state
        folder = Path(folder)
        if not folder.is_dir():
            raise MeshError(f"{folder}: not a folder")
        if st.case is None:
            raise MeshError("nothing to draw yet: no mesh is loaded")
        results = self.figure_results()
        if not results:
            raise MeshError("no finished method result to draw yet")
        self.stop_figures()
        fd, tmp = tempfile.mkstemp(prefix="carpal-figures-", suffix=".npz")
        os.close(fd)
        write_input(tmp, st.case, results, folder.resolve(), laplacian=laplacian)
        proc = QProcess(self)
        proc.setProgram(sys.executable)
        proc.setArguments(["-m", "carpal_denoise.app.figure_proc", tmp])
        proc.setWorkingDirectory(str(Path(__file__).resolve().parents[1]))
        proc.setProperty("input", tmp)
        self._figure_out: list[str] = []
        proc.readyReadStandardOutput.connect(lambda: self._figure_output(proc))
        proc.finished.connect(lambda code, _status: self._figures_done(proc, code))
        self.figure_process = proc
        self.status_label.setText("figures: starting…")
        proc.start()
        self.cancel_button.setEnabled(True)

    def _figure_output(self, proc) -> None:
        text = bytes(proc.readAllStandardOutput()).decode(errors="replace")
        for line in text.splitlines():
            if line.strip():
                self._figure_out.append(line)
                if not line.startswith("written "):
                    self.status_label.setText(f"figures: {line}")

    def _figures_done(self, proc, code: int) -> None:
        self._figure_output(proc)
        err = bytes(proc.readAllStandardError()).decode(errors="replace").strip()
        tmp = proc.property("input")
        if tmp:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        if proc is self.figure_process:
            self.figure_process = None
        proc.deleteLater()
        if self._closing or proc.property("stopped"):
            return
        done = [ln for ln in self._figure_out if ln.startswith("written ")]
        if code != 0 or not done:
            lines = [ln for ln in err.splitlines() if ln.startswith("error:")] or err.splitlines()[-1:]
            self.show_error("figures failed: " + (lines[-1] if lines else f"exit status {code}")
                            + (f"\n{err}" if err else ""))
            return
        written = {k: Path(v) for k, v in json.loads(done[-1][len("written "):]).items()}
        folder = next(iter(written.values())).parent
        self.status_label.setText(f"wrote {len(written)} figures into {folder}")
        self.figures_written.emit(written)
        self._update_progress()

    def stop_figures(self) -> None:
        """Stop a running Figures process (its partial files are never renamed into place)."""
        proc = getattr(self, "figure_process", None)
        if proc is not None:
            proc.setProperty("stopped", True)
            proc.kill()
            proc.waitForFinished(3000)

    def figures_dialog(self, laplacian: bool = True) -> None:
        folder = QFileDialog.getExistingDirectory(self, "Write the figures into")
        if folder:
            try:
                self.make_figures(folder, laplacian=laplacian)
            except (MeshError, OSError) as exc:
                self.show_error(str(exc))

    # ================================================================== exports
    def _protect(self) -> list:
        m = self.state.mesh
        paths = [m.path] if m is not None and m.path is not None else []
        return paths + list(self.controller.bones)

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

    def export_bones(self, folder, *, scale: int | None = None,
                     transparent: bool | None = None) -> None:
        """Write the grid of every bone of the set as ``<folder>/<model>.png``.

        Bones are shown one after the other; a bone not run yet (or with runs pending)
        is run first, and its grid is written once every method has finished.  The
        files are written atomically; :attr:`bones_exported` lists them at the end and
        the bone shown before comes back.  Without a set, the grid of the mesh shown.

        Raises
        ------
        MeshError
            ``folder`` is not a folder, or nothing is shown.
        """
        folder = Path(folder)
        if not folder.is_dir():
            raise MeshError(f"{folder}: not a folder")
        c = self.controller
        if self.state.mesh is None:
            raise MeshError("nothing to export yet: no mesh is shown")
        n = len(c.bones) if c.bones else 1
        names, seen = [], set()
        models = [Path(b).stem for b in c.bones] if c.bones else [self.state.mesh.model]
        for m in models:  # two bones of one name get a number
            name, k = m, 2
            while name in seen:
                name, k = f"{m}_{k}", k + 1
            seen.add(name)
            names.append(folder / f"{name}.png")
        self._bone_export = {"paths": names, "next": 0, "n": n, "back": c.bone, "written": [],
                             "scale": self.screenshot_scale() if scale is None else int(scale),
                             "transparent": self.transparent_action.isChecked()
                             if transparent is None else bool(transparent)}
        self._export_next_bone()

    def _export_next_bone(self) -> None:
        job = self._bone_export
        if job is None or self._closing:
            return
        c, st = self.controller, self.state
        i = job["next"]
        if i >= job["n"]:
            self._bone_export = None
            if c.bones and job["back"] >= 0 and c.bone != job["back"]:
                c.switch_bone(job["back"])
            self.status_label.setText(f"wrote {len(job['written'])} grids into "
                                      f"{job['paths'][0].parent}")
            self.bones_exported.emit(list(job["written"]))
            return
        if c.bones and c.bone != i:
            self.status_label.setText(f"export of every bone: running bone {i + 1}/{job['n']} "
                                      f"({Path(c.bones[i]).stem})…")
            c.switch_bone(i)  # its all_finished brings us back here
            return
        if st.case is None or not st.finished():
            self.status_label.setText(f"export of every bone: waiting for bone {i + 1}/{job['n']}…")
            return
        try:
            path = self.export_screenshot(job["paths"][i], scale=job["scale"],
                                          transparent=job["transparent"])
        except (MeshError, OSError) as exc:
            self._stop_bone_export(f"export of every bone stopped: {exc}")
            self.show_error(str(exc))
            return
        job["written"].append(path)
        job["next"] = i + 1
        self.status_label.setText(f"export of every bone: wrote {path.name} ({i + 1}/{job['n']})")
        QTimer.singleShot(0, self._export_next_bone)

    def _stop_bone_export(self, text: str) -> None:
        if self._bone_export is not None:
            self._bone_export = None
            self.status_label.setText(text)

    def export_bones_dialog(self) -> None:
        folder = QFileDialog.getExistingDirectory(self, "Write one grid PNG per bone into")
        if folder:
            self._save_export_settings()
            try:
                self.export_bones(folder)
            except (MeshError, OSError) as exc:
                self.show_error(str(exc))

    def export_csv(self, path) -> Path:
        """Write the finished rows with the CLI's columns, one per noise draw.

        With several draws the statistics go beside it, in ``<stem>.summary.csv``
        (:func:`app.export.write_summary_csv`).
        """
        out = export.write_metrics_csv(path, self.controller.all_rows(), protect=self._protect())
        if self.state.draws is not None and len(self.state.draws) > 1:
            export.write_summary_csv(
                export.summary_path(path), self.state.draw_rows(), protect=self._protect())
        return out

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
        c = self.controller
        more = bool(c.bones) and c.bone < len(c.bones) - 1
        try:
            if o.screenshot:
                shot = str(o.screenshot).replace("{model}", self.state.mesh.model)
                p = self.export_screenshot(shot, scale=o.scale, transparent=o.transparent)
                print(f"wrote {p}", flush=True)
            if more:  # the next bone; the CSV follows the last one
                QTimer.singleShot(0, lambda: c.switch_bone(c.bone + 1))
                return
            if o.metrics_csv:
                p = self.export_csv(o.metrics_csv)
                print(f"wrote {p}", flush=True)
                if self.state.draws is not None and len(self.state.draws) > 1:
                    print(f"wrote {export.summary_path(p)}", flush=True)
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
        self.controller.close()
        self._render_timer.stop()
        self._progress_timer.stop()
        self._estimate_timer.stop()
        try:
            self.runner.cancel_all()
            self.stop_figures()
            if not self.runner.wait(10000):
                print("warning: a method did not stop within 10 s", file=sys.stderr)
        finally:
            self.grid.close_plotter()
            super().closeEvent(event)
