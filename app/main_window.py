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
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from PySide6.QtCore import QProcess, QSettings, Qt, QTimer, Signal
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

from carpal_denoise.mesh.io import READ_FORMATS, WRITE_FORMATS, default_mesh_path
from carpal_denoise.mesh.validate import MeshError

from . import export
from .panels import ColorPanel, MethodPanel, NoisePanel, ReportPanel
from .state import (
    COLOR_MODES,
    MAX_DRAWS,
    SCAN_MODES,
    TRUTH_MODES,
    DrawRow,
    NoiseSettings,
    SlotResult,
    ViewerState,
    make_scan_case,
    parse_method_spec,
)
from .table import COLUMNS, MetricTable, MetricTableModel
from .views import STANDARD_VIEWS, ComparisonGrid
from .workers import (
    JobRunner,
    load_job,
    noise_job,
    report_job,
    slot_args,
    slot_job,
    tune_job,
)

__all__ = ["MainWindow", "ViewerOptions"]

#: Pause after the last slider movement before a run starts (coalesces drags).
DEBOUNCE_MS = 25
#: Least interval between progress-bar updates.
PROGRESS_MS = 100
RECENT_MAX = 8
SCALES = (1, 2, 3, 4)
#: Table columns shown for a real scan (no ground truth: the others would be n/a).
SCAN_COLUMNS = ("method", "preset", "Q", "seconds", "iterations")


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
    scan: bool = False  # MESH is a real noisy scan (no ground truth)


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
    session_checked(matched, differences)
        After a loaded session ran: stored rows matched and the differing values.
    """

    first_frame = Signal()
    tuned = Signal(str, object)
    figures_written = Signal(object)
    session_checked = Signal(int, list)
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
        self._load_as_scan = False
        self._session_check: list[dict] | None = None
        self.figure_process = None  # QProcess of the Figures menu
        self.tuned_results: dict = {}  # slot key -> TuneResult applied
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
            QTimer.singleShot(0, lambda: self.open_mesh(self.options.mesh, scan=self.options.scan))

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

        self.report_panel = ReportPanel()
        dock = QDockWidget("Mesh report", self)
        dock.setObjectName("report")
        dock.setWidget(self.report_panel)
        self.addDockWidget(Qt.DockWidgetArea.LeftDockWidgetArea, dock)
        self.report_dock = dock
        self.tabifyDockWidget(self.controls_dock, self.report_dock)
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

        fm = bar.addMenu("F&igures")
        self._action(fm, "Paper's &figures into a folder…", lambda: self.figures_dialog(True),
                     tip="Fig. 1 and 3 (Laplacian of ours/paper), 6-8 (comparison with inset), "
                         "9-13 (normal errors) of the results shown (carpal_denoise.experiments.figures)")
        self._action(fm, "Comparison and error plots only…", lambda: self.figures_dialog(False))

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
        self._load_as_scan = bool(scan)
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
        elif key.startswith("tune:"):
            self._tune_done(key[5:], value)
        elif key == "report":
            mesh, report = value
            if self.state.mesh is not None and self.state.mesh.F is mesh.F:
                self.state.mesh = self.state.mesh.with_report(report)
                self.report_panel.show_report(mesh.model, report.lines())
        self._update_progress()

    def _job_failed(self, key: str, message: str) -> None:
        if self._closing:
            return
        if key.startswith("tune:"):
            k = key[5:]
            self.method_panels[k].show_tuned("tuning failed")
            message = f"tuning {self.state.slot(k).title()} failed: {message}"
        elif key.startswith("slot:"):
            k = key[5:]
            self.grid.update_view(k, title=f"{self.state.slot(k).title()} · failed")
            self._schedule_render()
            message = f"{self.state.slot(k).title()} failed: {message}"
        elif key == "load":
            self.grid.set_placeholder_text("no mesh loaded: File ▸ Open… (Ctrl+O) or drop a file here")
        self.status_label.setText(message.splitlines()[0])
        self._update_progress()
        self.show_error(message)

    def _job_progressed(self, key: str, progress) -> None:
        if isinstance(progress, SlotResult):  # the method is done, metrics follow
            self._slot_drawn(key[5:], progress)
            return
        if isinstance(progress, DrawRow):  # one more noise draw measured
            if self.state.slot(progress.key).enabled:
                self.table_model.add_draw(progress.key, progress.row)
            return
        self._fractions[key] = float(progress.fraction)
        if not self._progress_timer.isActive():
            # QProgressBar repaints synchronously on setValue: at most 10 updates a second
            self._progress_timer.start()

    def _mesh_loaded(self, mesh) -> None:
        scan = self._load_as_scan
        self.state.set_mesh(mesh, scan=scan)
        self._apply_scan_mode(scan)
        if mesh.path is not None:
            self._remember(mesh.path)
            self.setWindowTitle(f"carpal-denoise viewer — {mesh.path.name}")
        if mesh.report is not None:
            self.report_panel.show_report(mesh.model, mesh.report.lines())
        else:  # a big mesh: shown first, its report follows from a worker
            self.report_panel.show_report(mesh.model, ["computing the report…"])
            self.runner.start("report", report_job, mesh, priority=-100)
        self.status_label.setText(f"{mesh.model}: {len(mesh.V)} vertices, {len(mesh.F)} faces")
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
            if s.key in st.results and st.results[s.key].measured:
                self.table_model.set_draws(s.key, st.results[s.key].rows)
        shown = [s for s in st.enabled_slots() if s.key in keys]
        self.color_panel.set_methods([(s.key, s.title()) for s in shown if s.key != "noisy"]
                                     + [(s.key, s.title()) for s in shown if s.key == "noisy"])
        self._recolor(render=False)

    def _noise_edited(self, noise: NoiseSettings) -> None:
        self._noise_pending = True
        self.runner.cancel_all("slot:")
        self._debounce.start()

    def _start_noise(self) -> None:
        st = self.state
        if st.mesh is None:
            return
        self._exported = False
        self.runner.cancel_all("slot:")
        self.table_model.clear_result()
        self.runner.cancel_all("tune:")  # a search on the old input would be stale
        if st.scan:  # the scan is the input: nothing to compute
            self._case_ready(make_scan_case(st.mesh))
            return
        st.set_noise(self.noise_panel.noise())
        for k in st.view_keys()[1:]:
            self.grid.update_view(k, title=st.view_title(k))
        self.runner.start("noise", noise_job, st.mesh, st.noise, priority=100)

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

    def _case_ready(self, case) -> None:
        self.state.set_case(case)
        self.table_model.set_expected(len(self.state.draws))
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
        self.runner.start(f"slot:{key}", slot_job, *slot_args(slot, st.case, st.draws),
                          priority=priority)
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
        self.table_model.set_draws(key, res.rows)
        if st.scan:  # the title shows Q, known only now
            self.grid.update_view(key, title=st.view_title(key))
            self._schedule_render()
        self.slot_finished.emit(key)
        if st.finished():
            self._update_progress()
            self.status_label.setText("all methods finished")
            self._check_session()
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
        self.stop_figures()
        for key in live:
            if key.startswith("tune:"):
                self.method_panels[key[5:]].show_tuned("tuning stopped")
            if key == "report":
                self.report_panel.show_report(self.state.mesh.model, ["report cancelled"])
            if key.startswith("slot:"):
                k = key[5:]
                self.grid.update_view(k, title=f"{self.state.slot(k).title()} · cancelled")
        self._schedule_render()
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
        if not self._progress_timer.isActive():
            self._progress_timer.start()

    def _refresh_progress_bar(self) -> None:
        live = self.runner.live_keys()
        self.cancel_button.setEnabled(bool(live) or self.figure_process is not None)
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
    def _recolor(self, *_, render: bool = True, rescale: bool = True) -> bool:
        """Apply the colouring; return whether the colour range changed.

        With ``rescale=False`` an automatic range keeps its last value (while tuning,
        so colours stay comparable and only the edited view needs a redraw).
        """
        st = self.state
        st.color_mode = self.color_panel.mode_key()
        st.cmap = self.color_panel.cmap.currentText()
        st.clim = self.color_panel.user_clim()
        st.diff_pair = self.color_panel.pair()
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

    def _schedule_render(self) -> None:
        self._render_timer.start()

    # ================================================================== tuning
    def tune_slot(self, key: str) -> None:
        """Tune a slot's parameters in the background (press again to stop).

        Runs :func:`carpal_denoise.experiments.tune.tune_steps` from the slot's preset on the tuning case
        (the same clean mesh and noise, another seed), then sets the values found on
        the sliders, shows them under the panel and reruns the slot.
        """
        job = f"tune:{key}"
        if self.runner.is_live(job):
            self.runner.cancel(job)
            self.method_panels[key].show_tuned("tuning stopped")
            self._update_progress()
            return
        st = self.state
        if st.case is None or not st.case.has_truth:
            self.show_error("tuning needs a clean mesh to measure Ef against"
                            + ("; a real scan has none" if st.scan else "; nothing is loaded yet"))
            return
        slot = st.slot(key)
        self._fractions[job] = 0.0
        self.runner.start(job, tune_job, slot.method, slot.preset, st.case, int(self.tune_budget),
                          priority=10)
        self.method_panels[key].set_tuning(True)
        self.status_label.setText(f"tuning {slot.title()} (at most {self.tune_budget} runs)…")
        self._update_progress()

    def _tune_done(self, key: str, result) -> None:
        panel = self.method_panels[key]
        panel.set_tuning(False)
        panel.apply_values(result.params)
        self.tuned_results[key] = result
        panel.show_tuned("tuned: " + result.describe())
        self.status_label.setText(result.describe())
        self.table_model.set_label(key, self.state.slot(key).method, self.state.slot(key).preset)
        if self.state.slot(key).enabled and self.state.case is not None:
            self._start_slot(key, priority=50)
        self.tuned.emit(key, result)

    # ================================================================== sessions
    def current_session(self):
        """A :class:`carpal_denoise.experiments.session.Session` of what is shown (every parameter value)."""
        from carpal_denoise.experiments.session import MethodSpec, Session

        st = self.state
        if st.mesh is None or st.mesh.path is None:
            raise MeshError("no mesh file is open: nothing to save")
        specs = [MethodSpec(s.method, s.preset, s.values()) for s in st.enabled_slots()]
        session = Session.for_run(st.mesh.path, methods=specs,
                                  noise_level=None if st.scan else st.noise.level,
                                  noise_model=st.noise.model, seed=st.noise.seed)
        if not st.scan:
            session.seeds = st.noise.seeds
        session.results = [dict(r) for r in st.rows()] if st.finished() else []
        return session

    def save_session_to(self, path) -> Path:
        """Write the current session as JSON (atomically; never onto the input mesh)."""
        from carpal_denoise.experiments.session import save_session

        return save_session(path, self.current_session(), protect=self._protect())

    def load_session_from(self, path) -> None:
        """Apply a session: noise, methods and parameters, then open its mesh and run.

        Once every method has finished, the numbers are compared with the session's
        stored rows (:func:`carpal_denoise.experiments.session.compare_results`); a difference is shown.
        """
        from carpal_denoise.experiments.session import load_session

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            s = load_session(path)
        notes = [str(w.message) for w in caught]
        ref = s.mesh
        if ref.clean_path is not None:
            raise MeshError(f"{path}: the viewer does not open a noisy mesh with a separate "
                            "clean reference; use carpal-denoise run --session")
        seeds = [int(x) for x in s.seeds] or [0]
        consecutive = seeds == list(range(seeds[0], seeds[0] + len(seeds)))
        if len(s.meshes) > 1 or len(s.noise_levels) > 1:
            notes.append("a benchmark session: its first mesh and level are shown")
        if not consecutive:
            notes.append(f"seeds {', '.join(map(str, seeds))} are not consecutive: "
                         f"seed {seeds[0]} only is shown")
        keys = []
        for spec in s.methods:
            key = "noisy" if spec.name == "none" else f"{spec.name}:{spec.preset}"
            slot = self._ensure_panel(key)
            slot.overrides = {}
            for name, value in spec.params.items():
                slot.set_value(name, value)
            keys.append(key)
        for slot in self.state.slots:
            slot.enabled = slot.key in keys or slot.key == "noisy"
            panel = self.method_panels[slot.key]
            panel.blockSignals(True)
            panel.setChecked(slot.enabled)
            panel.blockSignals(False)
            panel.refresh()
            panel.show_tuned("")
        scan = s.noise_level is None
        if not scan:
            draws = min(len(seeds), MAX_DRAWS) if consecutive else 1
            self.noise_panel.set_noise(NoiseSettings(s.noise_level, s.noise_model, s.seed, draws))
        self._session_check = list(s.results) or None
        self.open_mesh(ref.path, scan=scan)
        if notes:
            self.status_label.setText("; ".join(notes))

    def _check_session(self) -> None:
        if self._session_check is None:
            return
        from carpal_denoise.experiments.session import compare_results

        stored, self._session_check = self._session_check, None
        matched, diffs = compare_results(stored, self.state.rows())
        self.session_checked.emit(matched, diffs)
        if diffs:
            self.show_error(f"the session did not reproduce {len(diffs)} value(s)\n"
                            + "\n".join(diffs[:40]))
        else:
            self.status_label.setText(f"session reproduced: {matched} of {len(stored)} stored "
                                      "rows give the same numbers")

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
        """Write the finished rows with the CLI's columns, one per noise draw.

        With several draws the statistics go beside it, in ``<stem>.summary.csv``
        (:func:`app.export.write_summary_csv`).
        """
        out = export.write_metrics_csv(path, self.state.rows(), protect=self._protect())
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
        try:
            if o.screenshot:
                p = self.export_screenshot(o.screenshot, scale=o.scale, transparent=o.transparent)
                print(f"wrote {p}", flush=True)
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
        self._debounce.stop()
        self._render_timer.stop()
        self._progress_timer.stop()
        try:
            self.runner.cancel_all()
            self.stop_figures()
            if not self.runner.wait(10000):
                print("warning: a method did not stop within 10 s", file=sys.stderr)
        finally:
            self.grid.close_plotter()
            super().closeEvent(event)
