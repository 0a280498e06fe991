"""The grid of linked 3D views: one ``QtInteractor`` with one subplot per view.

All views share one camera (``link_views``) and one lookup table, so one colour range
and one scalar bar hold for every view.  Only the GUI thread calls into this module.
"""

from __future__ import annotations

import math

import numpy as np
import pyvista as pv
from PySide6.QtCore import Qt, QTimer, Signal
from PySide6.QtWidgets import QLabel, QVBoxLayout, QWidget
from pyvistaqt import QtInteractor
from vtkmodules.vtkRenderingCore import vtkTextActor

from .state import COLOR_MODES, grid_shape

__all__ = ["ComparisonGrid", "STANDARD_VIEWS"]

BONE = "#e8dfcc"
#: Colour of the point probe's markers.
PROBE_COLOR = "#ff2d55"
BACKGROUND = "#2b2b2e"
#: Standard views: direction from the focal point to the camera, and the view-up.
STANDARD_VIEWS = {
    "+X": ((1, 0, 0), (0, 0, 1)),
    "-X": ((-1, 0, 0), (0, 0, 1)),
    "+Y": ((0, 1, 0), (0, 0, 1)),
    "-Y": ((0, -1, 0), (0, 0, 1)),
    "+Z": ((0, 0, 1), (0, 1, 0)),
    "-Z": ((0, 0, -1), (0, 1, 0)),
}
TITLE_PT = 13
#: Pixels at the top of a view kept free of the mesh when fitting, for its title.
TITLE_BAND_PX = 2 * TITLE_PT + 4
#: Height of the strip under the views that holds the shared scalar bar (fraction of
#: the window), so the bar never covers a mesh.
BAR_STRIP = 0.075
BAR_PT = 12
#: Redraw only the changed views after a parameter change (about 1/n of a full frame).
PARTIAL_RENDER = True
#: Empty border around a fitted mesh, as a fraction of the view's half height or width.
FIT_MARGIN = 0.10
#: Points used to measure the mesh's extent on screen when fitting the camera.
FIT_POINTS = 20_000
# Array names on every view's PolyData.
ANGLE, DISTANCE, DIFFERENCE = "angle_deg", "distance", "difference"
#: Views of a mesh with more faces are drawn from a coarse proxy while the camera moves
#: (software rendering draws about 3M triangles a second); the full mesh is drawn again
#: SETTLE_MS after the last movement.
LOD_FACES = 250_000
LOD_VERTICES = 20_000  # about this many vertices in the proxy
SETTLE_MS = 250


def cluster_proxy(V: np.ndarray, F: np.ndarray, target: int = LOD_VERTICES):
    """A coarse stand-in of a mesh by vertex clustering on a uniform grid.

    Parameters
    ----------
    V : numpy.ndarray, shape (n, 3)
    F : numpy.ndarray, shape (m, 3)
    target : int
        About how many clusters (proxy vertices) to make.

    Returns
    -------
    cluster : numpy.ndarray of int, shape (n,)
        Proxy vertex of each mesh vertex (positions are cluster means, see
        :func:`proxy_points`).
    faces : numpy.ndarray of int, shape (k, 3)
        Proxy triangles (degenerate and duplicate ones dropped).
    source : numpy.ndarray of int, shape (k,)
        A mesh face of each proxy triangle (its per-face colour).
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    e1, e2 = V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]
    area = 0.5 * float(np.linalg.norm(np.cross(e1, e2), axis=1).sum())
    cell = math.sqrt(max(area, 1e-300) / max(int(target), 1))
    lo = V.min(axis=0)
    ijk = np.floor((V - lo) / cell).astype(np.int64)
    dims = ijk.max(axis=0) + 1
    _, cluster = np.unique(ijk[:, 0] + dims[0] * (ijk[:, 1] + dims[1] * ijk[:, 2]),
                           return_inverse=True)
    cluster = cluster.ravel()
    c = cluster[F]
    keep = np.flatnonzero((c[:, 0] != c[:, 1]) & (c[:, 1] != c[:, 2]) & (c[:, 0] != c[:, 2]))
    _, first = np.unique(np.sort(c[keep], axis=1), axis=0, return_index=True)
    source = keep[np.sort(first)]
    return cluster, c[source], source


def proxy_points(values: np.ndarray, cluster: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Mean of per-vertex ``values`` (n,) or (n, d) over each cluster."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim == 1:
        return np.bincount(cluster, weights=values, minlength=len(counts)) / counts
    return np.stack([np.bincount(cluster, weights=values[:, j], minlength=len(counts))
                     for j in range(values.shape[1])], axis=1) / counts[:, None]


def _polydata(V: np.ndarray, F: np.ndarray) -> pv.PolyData:
    mesh = pv.PolyData.from_regular_faces(np.array(V, dtype=np.float64), F)
    mesh.cell_data[ANGLE] = np.zeros(len(F))
    mesh.point_data[DISTANCE] = np.zeros(len(V))
    return mesh


def _title_actor(text: str) -> vtkTextActor:
    """Top-left title of a view: a fixed pixel font size (corner annotations rescale)."""
    actor = vtkTextActor()
    actor.SetInput(text)
    actor.SetTextScaleModeToNone()
    coord = actor.GetPositionCoordinate()
    coord.SetCoordinateSystemToNormalizedViewport()
    coord.SetValue(0.02, 0.975)
    prop = actor.GetTextProperty()
    prop.SetFontSize(TITLE_PT)
    prop.SetColor(1.0, 1.0, 1.0)
    prop.SetVerticalJustificationToTop()
    prop.SetJustificationToLeft()
    prop.ShadowOn()  # readable on a light or transparent background too
    return actor


class ComparisonGrid(QWidget):
    """Linked views of one mesh in several states (clean, noisy, each method).

    Parameters
    ----------
    parent : QWidget, optional
    multi_samples : int
        MSAA samples; 1 keeps software rendering (Mesa llvmpipe) fast.

    Notes
    -----
    The interactor is rebuilt when the set of views changes (a pyvista plotter's
    shape is fixed at construction); the camera is carried over.
    """

    rendered = Signal()
    presented = Signal()  # Qt composed the window with the last frame and swapped its buffers
    probed = Signal(str, int)  # a click (no drag) on a view's surface: view key, face id

    def __init__(self, parent: QWidget | None = None, *, multi_samples: int = 1):
        super().__init__(parent)
        self._layout = QVBoxLayout(self)
        self._layout.setContentsMargins(0, 0, 0, 0)
        self._multi_samples = multi_samples
        self.plotter: QtInteractor | None = None
        self.keys: list[str] = []
        self.meshes: dict[str, pv.PolyData] = {}
        self.actors: dict[str, pv.Actor] = {}
        self.titles: dict[str, object] = {}
        self._cmap = "viridis"
        self.lut = pv.LookupTable(cmap=self._cmap)
        self.lut.scalar_range = (0.0, 1.0)
        self.scalar_bar = None
        self.bar_renderer = None
        self.bar_title: vtkTextActor | None = None
        self._bar_fonts: list = []
        self.mode = "shaded"
        self._plain: tuple = ("clean",)  # views drawn shaded in every colouring
        self.wireframe = False
        self.parallel = False
        self._faces: np.ndarray | None = None
        self._saved_camera = None
        self._auto_fit = False  # refit on resize until the camera is moved
        self._fit_points = np.zeros((1, 3))
        # Level of detail for big meshes: proxy meshes and actors per view.
        self.proxies: dict[str, pv.PolyData] = {}
        self.proxy_actors: dict[str, pv.Actor] = {}
        self._lod = None  # (cluster, faces, source, counts) of the current mesh
        self.lod_active = False
        #: Views that show a running method's estimate on their proxy (``show_estimate``),
        #: with the estimate's vertices, applied to the full mesh by ``settle_estimate``.
        self.estimates: dict[str, np.ndarray] = {}
        self._settle = QTimer(self)
        self._settle.setSingleShot(True)
        self._settle.setInterval(SETTLE_MS)
        self._settle.timeout.connect(self.end_interaction)
        self.last_drawn: list[str] = []  # views drawn by the last render()
        self._down_at: tuple[int, int] | None = None
        self._probe_actors: dict[str, object] = {}  # view key -> marker actor
        self.probe_face: int | None = None
        # The interactor (and its GL context) is made by the first set_views.
        self._placeholder = QLabel("loading…", self)
        self._placeholder.setAlignment(Qt.AlignmentFlag.AlignCenter)
        self._layout.addWidget(self._placeholder)

    def set_placeholder_text(self, text: str) -> None:
        """The text shown before the first mesh is drawn (no effect afterwards)."""
        if self._placeholder is not None:
            self._placeholder.setText(text)

    # ---------------------------------------------------------------- layout
    def _new_plotter(self, shape: tuple[int, int]) -> None:
        camera = None
        if self._placeholder is not None:
            self._layout.removeWidget(self._placeholder)
            self._placeholder.deleteLater()
            self._placeholder = None
        if self.plotter is not None:
            camera = self.plotter.renderers[0].camera.copy()
            if self.bar_renderer is not None:
                self.plotter.ren_win.RemoveRenderer(self.bar_renderer)
                self.bar_renderer = None
            self._layout.removeWidget(self.plotter)
            self.plotter.close()
            self.plotter.setParent(None)
            self.plotter.deleteLater()
        # auto_update=False: no periodic re-render (5 per second by default, each a
        # full-grid software render); this widget renders when something changed.
        p = QtInteractor(self, shape=shape, multi_samples=self._multi_samples, border=True,
                         border_color="#555555", border_width=1, auto_update=False)
        p.setAcceptDrops(False)  # the main window takes dropped files
        p.frameSwapped.connect(self.presented)
        p.iren.clear_key_event_callbacks()  # the window's shortcuts replace pyvista's keys
        p.set_background(BACKGROUND)
        style = p.iren.interactor.GetInteractorStyle()
        if style is not None:  # camera drags and wheel steps draw the proxies
            style.AddObserver("StartInteractionEvent", lambda *_: self.begin_interaction())
            style.AddObserver("EndInteractionEvent", lambda *_: self._settle.start())
            # the style consumes the button release: a click ends as an interaction
            style.AddObserver("EndInteractionEvent", lambda *_: self._button_up(p.iren.interactor, ""))
        iren = p.iren.interactor
        iren.AddObserver("LeftButtonPressEvent", self._button_down, 100.0)
        iren.AddObserver("LeftButtonReleaseEvent", self._button_up, 100.0)  # when not consumed
        self._layout.addWidget(p)
        self.plotter = p
        self._probe_actors = {}
        self._saved_camera = camera

    def set_views(self, keys: list[str], V: np.ndarray, F: np.ndarray,
                  titles: dict[str, str]) -> None:
        """Show ``keys`` (grid order), each starting from vertices ``V``.

        Parameters
        ----------
        keys : list of str
            View ids.
        V, F : numpy.ndarray
            Vertices and faces every view starts from.
        titles : dict
            Title text per key.
        """
        same_mesh = self._faces is not None and self._faces is F
        if not same_mesh:
            self.probe_face = None  # face ids of another mesh
        self._settle.stop()
        self.lod_active = False
        self.proxies.clear()
        self.proxy_actors.clear()
        self.estimates.clear()
        if len(F) <= LOD_FACES:
            self._lod = None
        elif not same_mesh or self._lod is None:
            cluster, pf, source = cluster_proxy(V, F, LOD_VERTICES)
            self._lod = (cluster, pf, source, np.bincount(cluster).astype(np.float64))
        shape = grid_shape(len(keys), self._aspect())
        self._new_plotter(shape)
        p = self.plotter
        self.keys = list(keys)
        self.meshes.clear()
        self.actors.clear()
        self.titles.clear()
        self._faces = F
        step = max(1, len(V) // FIT_POINTS)
        self._fit_points = np.asarray(V[::step], dtype=np.float64)
        for i, key in enumerate(keys):
            p.subplot(i // shape[1], i % shape[1])
            mesh = _polydata(V, F)
            actor = p.add_mesh(mesh, color=BONE, show_scalar_bar=False, reset_camera=False,
                               pbr=False, smooth_shading=False)
            mapper = actor.mapper
            mapper.SetLookupTable(self.lut)
            mapper.SetUseLookupTableScalarRange(True)
            self.meshes[key] = mesh
            self.actors[key] = actor
            if self._lod is not None:
                cluster, pf, source, counts = self._lod
                proxy = _polydata(proxy_points(V, cluster, counts), pf)
                pa = p.add_mesh(proxy, color=BONE, show_scalar_bar=False, reset_camera=False,
                                pbr=False, smooth_shading=False)
                pa.mapper.SetLookupTable(self.lut)
                pa.mapper.SetUseLookupTableScalarRange(True)
                pa.SetVisibility(False)
                self.proxies[key] = proxy
                self.proxy_actors[key] = pa
            self.titles[key] = _title_actor(titles.get(key, key))
            p.renderer.AddViewProp(self.titles[key])
        p.subplot(0, 0)
        self._add_bar_strip(self.actors[keys[0]].mapper)
        p.link_views()
        if same_mesh and self._saved_camera is not None:
            p.renderers[0].camera = self._saved_camera
            p.link_views()
        else:
            self._principal_view()
        self._saved_camera = None
        self._apply_style()
        self.apply_coloring(self.mode, self.lut.scalar_range, None, "", plain=self._plain)

    def _add_bar_strip(self, mapper) -> None:
        """Shrink the views to make room for a strip along the bottom with the scalar bar.

        The strip is a renderer of its own (not interactive), so the bar never covers a
        mesh and screenshots include it.
        """
        from vtkmodules.vtkRenderingAnnotation import vtkScalarBarActor
        from vtkmodules.vtkRenderingCore import vtkRenderer

        p = self.plotter
        for r in p.renderers:
            x0, y0, x1, y1 = r.GetViewport()
            r.SetViewport(x0, BAR_STRIP + y0 * (1 - BAR_STRIP), x1, BAR_STRIP + y1 * (1 - BAR_STRIP))
        strip = vtkRenderer()
        strip.SetViewport(0.0, 0.0, 1.0, BAR_STRIP)
        strip.SetBackground(*pv.Color(BACKGROUND).float_rgb)
        strip.InteractiveOff()  # mouse events go to the views
        bar = vtkScalarBarActor()
        bar.SetLookupTable(mapper.GetLookupTable())
        bar.SetOrientationToHorizontal()
        bar.SetNumberOfLabels(5)
        bar.SetLabelFormat("%.3g")
        bar.UnconstrainedFontSizeOn()
        bar.SetTextPositionToPrecedeScalarBar()  # labels under the bar
        bar.SetTitle(" ")  # the title is a text actor of its own, left of the bar
        pos = bar.GetPositionCoordinate()
        pos.SetCoordinateSystemToNormalizedViewport()
        pos.SetValue(0.36, 0.04)
        bar.SetWidth(0.6)
        bar.SetHeight(0.92)
        bar.SetBarRatio(0.45)
        title = vtkTextActor()
        title.SetTextScaleModeToNone()
        tpos = title.GetPositionCoordinate()
        tpos.SetCoordinateSystemToNormalizedViewport()
        tpos.SetValue(0.34, 0.5)
        tp = title.GetTextProperty()
        tp.SetJustificationToRight()
        tp.SetVerticalJustificationToCentered()
        # Scaled with a screenshot's resolution (the bar's own labels scale with the bar).
        self._bar_fonts = [(tp, BAR_PT + 1)]
        for prop, size in self._bar_fonts + [(bar.GetTitleTextProperty(), BAR_PT),
                                             (bar.GetLabelTextProperty(), BAR_PT)]:
            prop.SetColor(1.0, 1.0, 1.0)
            prop.SetFontSize(size)
            prop.ShadowOn()
            prop.BoldOff()
            prop.ItalicOff()
        strip.AddViewProp(bar)
        strip.AddViewProp(title)
        self.bar_title = title
        p.ren_win.AddRenderer(strip)
        self.bar_renderer = strip
        self.scalar_bar = bar

    def bar_box(self, height: int, width: int) -> tuple[slice, slice]:
        """Pixel rows and columns of the scalar-bar strip in an image of the given size."""
        return slice(int(round(height * (1 - BAR_STRIP))), height), slice(0, width)

    def _aspect(self) -> float:
        w, h = max(self.width(), 1), max(self.height(), 1) * (1 - BAR_STRIP)
        return w / h if w > 10 and h > 10 else 16 / 9

    # ---------------------------------------------------------------- content
    def update_view(self, key: str, *, U=None, angle=None, distance=None, title=None,
                    difference=None) -> None:
        """Replace a view's vertices, error arrays, difference array or title (no render)."""
        if key not in self.meshes:
            return
        mesh = self.meshes[key]
        if U is not None:
            mesh.points = np.asarray(U, dtype=np.float64)
            if self.estimates.pop(key, None) is not None:  # the full mesh is shown again
                self._show_proxy(key, self.lod_active)
        if angle is not None:
            mesh.cell_data[ANGLE] = np.asarray(angle, dtype=np.float64)
        if distance is not None:
            mesh.point_data[DISTANCE] = np.asarray(distance, dtype=np.float64)
        if difference is not None:
            mesh.point_data[DIFFERENCE] = np.asarray(difference, dtype=np.float64)
        if title is not None:
            self.titles[key].SetInput(title)
        proxy = self.proxies.get(key)
        if proxy is not None:
            cluster, _, source, counts = self._lod
            if U is not None:
                proxy.points = proxy_points(U, cluster, counts)
            if angle is not None:
                proxy.cell_data[ANGLE] = np.asarray(angle, dtype=np.float64)[source]
            if distance is not None:
                proxy.point_data[DISTANCE] = proxy_points(distance, cluster, counts)
            if difference is not None:
                proxy.point_data[DIFFERENCE] = proxy_points(difference, cluster, counts)

    def show_estimate(self, key: str, U) -> None:
        """Show a running method's intermediate vertices ``U`` in view ``key`` (no render).

        A big mesh's view draws them on its coarse proxy (:data:`LOD_FACES`): software
        rendering draws the full 618k-vertex mesh in about half a second, the proxy in
        a few milliseconds, so estimates can follow each other every ~0.1 s.  The full
        mesh is shown again by the next :meth:`update_view` with ``U`` (the result), or
        with the last estimate by :meth:`settle_estimate`.
        """
        if key not in self.meshes:
            return
        if key not in self.proxies:
            self.update_view(key, U=U)
            return
        cluster, _, _, counts = self._lod
        self.proxies[key].points = proxy_points(U, cluster, counts)
        self.estimates[key] = np.asarray(U)
        self._show_proxy(key, True)

    def settle_estimate(self, key: str) -> None:
        """Put the last estimate shown on ``key``'s proxy on its full mesh (a stopped run)."""
        U = self.estimates.get(key)
        if U is not None:
            self.update_view(key, U=U)

    def _show_proxy(self, key: str, proxy: bool) -> None:
        actor, pa = self.actors.get(key), self.proxy_actors.get(key)
        if actor is not None and pa is not None:
            actor.SetVisibility(not proxy)
            pa.SetVisibility(proxy)

    # ---------------------------------------------------------------- point probe
    def _button_down(self, iren, _event) -> None:
        self._down_at = iren.GetEventPosition()

    def _button_up(self, iren, _event) -> None:
        down, self._down_at = self._down_at, None
        x, y = iren.GetEventPosition()
        if down is None or abs(x - down[0]) + abs(y - down[1]) > 3:
            return  # a camera drag, not a click
        key, face = self.pick(x, y)
        if face >= 0:
            self.probed.emit(key, face)

    def pick(self, x: int, y: int) -> tuple[str | None, int]:
        """The view and face under display point ``(x, y)`` (VTK pixels, origin bottom left).

        ``(None, -1)`` when no surface is there.
        """
        from vtkmodules.vtkRenderingCore import vtkCellPicker

        p = self.plotter
        if p is None or not self.keys:
            return None, -1
        ren = p.iren.interactor.FindPokedRenderer(x, y)
        index = next((i for i, r in enumerate(p.renderers) if r is ren), None)
        if index is None or index >= len(self.keys):
            return None, -1
        key = self.keys[index]
        picker = vtkCellPicker()
        picker.SetTolerance(0.0005)
        if not picker.Pick(x, y, 0, ren):
            return key, -1
        actor, cell = picker.GetActor(), picker.GetCellId()
        if actor is self.actors.get(key):
            return key, int(cell)
        if actor is self.proxy_actors.get(key) and self._lod is not None:
            return key, int(self._lod[2][cell])  # the proxy triangle's source face
        return key, -1

    def show_probe(self, face: int | None) -> None:
        """Mark face ``face`` (the same face of every view) with a small sphere; ``None`` clears."""
        p = self.plotter
        for key, actor in self._probe_actors.items():
            if p is not None and key in self.keys:
                p.renderers[self.keys.index(key)].RemoveActor(actor)
        self._probe_actors = {}
        self.probe_face = face
        if face is None or p is None or self._faces is None or not (0 <= face < len(self._faces)):
            return
        tri = self._faces[face]
        size = np.ptp(self._fit_points, axis=0).max() if len(self._fit_points) > 1 else 1.0
        for i, key in enumerate(self.keys):
            center = np.asarray(self.meshes[key].points)[tri].mean(axis=0)
            marker = pv.Sphere(radius=0.02 * float(size), center=center, theta_resolution=16,
                               phi_resolution=16)
            actor = pv.Actor(mapper=pv.DataSetMapper(marker))
            actor.prop.color = PROBE_COLOR
            actor.prop.lighting = False
            actor.SetPickable(False)
            p.renderers[i].AddActor(actor)
            self._probe_actors[key] = actor

    # ---------------------------------------------------------------- level of detail
    def begin_interaction(self) -> None:
        """Draw the coarse proxies (big meshes only) until :meth:`end_interaction`."""
        self._auto_fit = False  # the user has the camera now
        self._settle.stop()
        if not self.proxies or self.lod_active:
            return
        self.lod_active = True
        for key in self.actors:
            self._show_proxy(key, True)

    def end_interaction(self) -> None:
        """Back to the full meshes, drawn at once."""
        self._settle.stop()
        if not self.lod_active:
            return
        self.lod_active = False
        for key in self.actors:
            self._show_proxy(key, key in self.estimates)  # a running estimate stays coarse
        self.render()

    def apply_coloring(self, mode: str, clim, cmap: str | None, bar_title: str, *,
                       plain=("clean",)) -> None:
        """Colour every view by ``mode`` with one range ``clim`` and colormap ``cmap``.

        The views in ``plain`` are drawn shaded whatever the mode: the clean reference
        (its error is 0 everywhere, a flat silhouette in one colour) and, in the
        *difference* colouring, every view but the two compared.
        """
        self._plain = tuple(plain)
        self.mode = mode
        if cmap is not None and cmap != self._cmap:
            self.lut.apply_cmap(cmap, n_values=256)
            self._cmap = cmap
        lo, hi = float(clim[0]), float(clim[1])
        self.lut.scalar_range = (lo, hi if hi > lo else lo + 1e-12)
        colored = COLOR_MODES.get(mode) is not None
        pairs = list(self.actors.items()) + list(self.proxy_actors.items())
        for key, actor in pairs:
            m = actor.mapper
            m.SetScalarVisibility(colored and key not in self._plain)
            if mode == "angle":
                m.SetScalarModeToUseCellFieldData()
                m.SelectColorArray(ANGLE)
            elif mode in ("distance", "displacement"):
                m.SetScalarModeToUsePointFieldData()
                m.SelectColorArray(DISTANCE)
            elif mode == "difference":
                m.SetScalarModeToUsePointFieldData()
                m.SelectColorArray(DIFFERENCE)
        if self.scalar_bar is not None:
            self.scalar_bar.SetVisibility(colored)
            self.bar_title.SetVisibility(colored)
            self.bar_title.SetInput(bar_title or " ")

    def render(self, keys: list[str] | None = None) -> None:
        """Draw the views now, then emit :attr:`rendered`.

        Parameters
        ----------
        keys : list of str, optional
            Draw only these views; the others keep the pixels of the last frame (VTK
            renders into its own framebuffer, and a renderer that is not drawn leaves
            its viewport as it was).  Only valid when nothing else changed since the
            last full frame: camera, colour range and the other views.
        """
        p = self.plotter
        # pyvista's render_window is None once the plotter is closed.  It is rendered
        # here directly: QtInteractor.render() may defer to the event loop (macOS),
        # which a partial frame (the SetDraw flags below) cannot wait for.
        win = p.render_window if p is not None else None
        if win is None:
            return
        self.last_drawn = list(self.keys) if keys is None or not PARTIAL_RENDER else list(keys)
        if keys is not None and PARTIAL_RENDER:
            draw = {self.keys.index(k) for k in keys if k in self.keys}
            strips = [self.bar_renderer] if self.bar_renderer is not None else []
            for i, r in enumerate(p.renderers):
                r.SetDraw(i in draw)
            for r in strips:  # the colour range is unchanged: so is the bar (~2 ms of text)
                r.SetDraw(False)
            try:
                win.Render()
            finally:
                for r in list(p.renderers) + strips:
                    r.SetDraw(True)  # interaction and expose events draw everything
        else:
            win.Render()
        self.rendered.emit()

    # ---------------------------------------------------------------- camera
    def standard_view(self, name: str) -> None:
        """Look along one of :data:`STANDARD_VIEWS` (``'+X'`` ... ``'-Z'``)."""
        vector, up = STANDARD_VIEWS[name]
        p = self.plotter
        if p is None:
            return
        p.subplot(0, 0)
        p.view_vector(vector, viewup=up, render=False)
        self._fit()
        self._auto_fit = False
        self.render()

    def reset_camera(self) -> None:
        """Back to the first view of the mesh: along its principal axes, fitted."""
        if self.plotter is not None:
            self._principal_view()
            self.render()

    def resizeEvent(self, event) -> None:  # noqa: N802 - Qt's name
        super().resizeEvent(event)
        if self._auto_fit and self.plotter is not None and self.keys:
            self._principal_view()

    def _cell_size(self) -> tuple[float, float, float]:
        """Width and height of one view and the height of its title band, in pixels
        (from the widget's size and view 0's viewport; 16:9 and no band before layout)."""
        x0, y0, x1, y1 = self.plotter.renderers[0].GetViewport()
        w, h = self.width(), self.height()
        if w <= 10 or h <= 10:
            return 16.0 * (x1 - x0), 9.0 * (y1 - y0), 0.0
        w, h = w * (x1 - x0), h * (y1 - y0)
        return w, h, min(TITLE_BAND_PX, h / 4)

    def _cell_aspect(self) -> float:
        """Width over height of one view below its title."""
        w, h, band = self._cell_size()
        return w / max(h - band, 1e-9)

    def _principal_view(self) -> None:
        """Look along the mesh's thinnest principal axis, its longest one along the
        view's longer side (bones are long: an isometric view leaves most of a cell
        empty).  Kept on resize until the camera is moved."""
        p = self.plotter
        X = self._fit_points - self._fit_points.mean(axis=0)
        _, axes = np.linalg.eigh(X.T @ X)  # columns by increasing variance
        # eigh's signs are arbitrary: make each axis's largest component positive
        largest = axes[np.abs(axes).argmax(axis=0), range(3)]
        axes = axes * np.sign(largest)
        up = axes[:, 1] if self._cell_aspect() >= 1 else axes[:, 2]
        p.subplot(0, 0)
        p.view_vector(axes[:, 0], viewup=up, render=False)
        self._fit()
        self._auto_fit = True

    def _fit(self) -> None:
        """Fit the mesh tightly in view 0 (and so in all cameras, which are one),
        keeping the viewing direction: its on-screen extent, not its bounding sphere,
        fills the view's height or width."""
        p = self.plotter
        p.subplot(0, 0)
        p.reset_camera(render=False)
        cam = p.renderers[0].camera
        pos, focal = np.array(cam.position), np.array(cam.focal_point)  # set by VTK's fit
        back = (pos - focal) / np.linalg.norm(pos - focal)
        up = np.array(cam.up)
        up = up - (up @ back) * back
        up /= np.linalg.norm(up)
        right = np.cross(up, back)
        P = self._fit_points
        xs, ys, zs = P @ right, P @ up, P @ back
        # (right, up, back) is orthonormal: the extents' midpoints give the box centre
        centre = (right * (xs.max() + xs.min()) + up * (ys.max() + ys.min())
                  + back * (zs.max() + zs.min())) / 2
        w, h, band = self._cell_size()
        below = max(h - band, 1e-9)  # the mesh goes below the title
        half = max((ys.max() - ys.min()) / 2, (xs.max() - xs.min()) / 2 / (w / below))
        half = max(half, 1e-12) * (1 + FIT_MARGIN) * h / below  # half height of the cell
        centre = centre + up * band * half / h  # centred in the part below the title
        depth = (zs.max() - zs.min()) / 2
        distance = half / np.tan(np.radians(cam.view_angle) / 2) + depth
        cam.focal_point = tuple(centre)
        cam.position = tuple(centre + back * distance)
        cam.up = tuple(up)
        cam.parallel_scale = half
        p.renderers[0].ResetCameraClippingRange()

    def set_wireframe(self, on: bool) -> None:
        self.wireframe = bool(on)
        self._apply_style()
        self.render()

    def set_parallel(self, on: bool) -> None:
        self.parallel = bool(on)
        self._apply_style()
        self.render()

    def _apply_style(self) -> None:
        for actor in list(self.actors.values()) + list(self.proxy_actors.values()):
            actor.prop.style = "wireframe" if self.wireframe else "surface"
        if self.plotter is not None:
            self.plotter.renderers[0].camera.parallel_projection = self.parallel

    # ---------------------------------------------------------------- capture
    def screenshot(self, key: str | None = None, *, scale: int = 1,
                   transparent: bool = False) -> np.ndarray:
        """RGB(A) image of the whole grid, or of the view ``key``.

        Parameters
        ----------
        key : str, optional
            One view; the whole grid when ``None``.
        scale : int
            Resolution multiplier (1 = window size).
        transparent : bool
            Transparent background (RGBA).

        Returns
        -------
        numpy.ndarray, shape (h, w, 3 or 4), uint8
        """
        p = self.plotter
        if p is None:
            raise RuntimeError("nothing is shown yet")
        scale = int(scale)
        self.end_interaction()  # never a proxy in a screenshot
        for k in list(self.estimates):
            self.settle_estimate(k)
        fonts = [(t.GetTextProperty(), TITLE_PT) for t in self.titles.values()] + self._bar_fonts
        for prop, size in fonts:  # text has a pixel size: scale it with the image
            prop.SetFontSize(size * scale)
        try:
            self.render()  # pyvista's screenshot reads the last frame
            img = p.screenshot(None, transparent_background=transparent, scale=scale,
                               return_img=True)
        finally:
            for prop, size in fonts:
                prop.SetFontSize(size)
            if scale != 1:
                self.render()
        if key is None:
            return np.ascontiguousarray(img)
        h, w = img.shape[:2]
        x0, y0, x1, y1 = p.renderers[self.keys.index(key)].GetViewport()
        rows = slice(int(round(h * (1 - y1))), int(round(h * (1 - y0))))
        cols = slice(int(round(w * x0)), int(round(w * x1)))
        return np.ascontiguousarray(img[rows, cols])

    def last_frame(self) -> np.ndarray:
        """The pixels on screen now, without rendering again (RGB, top row first)."""
        from vtkmodules.util.numpy_support import vtk_to_numpy
        from vtkmodules.vtkRenderingCore import vtkWindowToImageFilter

        grab = vtkWindowToImageFilter()
        grab.SetInput(self.plotter.ren_win)
        grab.ShouldRerenderOff()
        grab.ReadFrontBufferOff()
        grab.SetInputBufferTypeToRGB()
        grab.Update()
        img = grab.GetOutput()
        w, h, _ = img.GetDimensions()
        arr = vtk_to_numpy(img.GetPointData().GetScalars()).reshape(h, w, -1)
        return np.ascontiguousarray(arr[::-1])

    def viewport_boxes(self, height: int, width: int) -> dict[str, tuple[slice, slice]]:
        """Pixel rows and columns of each view in an image of the given size."""
        out = {}
        for i, key in enumerate(self.keys):
            x0, y0, x1, y1 = self.plotter.renderers[i].GetViewport()
            out[key] = (slice(int(round(height * (1 - y1))), int(round(height * (1 - y0)))),
                        slice(int(round(width * x0)), int(round(width * x1))))
        return out

    def close_plotter(self) -> None:
        """Release the render window (before the widget goes away).

        The interactor is hidden first: a visible one would still be painted, after
        its render window is finalized, while the window closes (a crash).
        """
        self._settle.stop()
        self.proxies.clear()
        self.proxy_actors.clear()
        if self.plotter is not None:
            self.plotter.hide()
            if self.bar_renderer is not None:
                self.plotter.ren_win.RemoveRenderer(self.bar_renderer)
                self.bar_renderer = None
            self.plotter.close()
        self.meshes.clear()
        self.actors.clear()
        self.titles.clear()
        self.scalar_bar = None
