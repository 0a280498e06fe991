"""The viewer's model: loaded mesh, noise, method slots, results. No Qt, no VTK.

Everything the window shows is derived from a :class:`ViewerState`.  The state is
evented: its edit methods emit psygnal signals (``mesh_changed``, ``case_changed``,
``result_changed``, ...) that the views, the table and the panels subscribe to; the
controller edits the state and never tells the window what to redraw.  Numbers come
from :mod:`carpal_denoise.evaluation.pipeline`, the path the CLI uses, so the viewer's
table equals ``carpal-denoise run`` for the same mesh, noise model, level and seed.
"""

from __future__ import annotations

import hashlib
import math
import threading
import weakref
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from psygnal import Signal

from carpal_denoise.evaluation.metrics import face_angle_error, vertex_distance
from carpal_denoise.evaluation.noise import NOISE_MODELS, add_noise
from carpal_denoise.evaluation.pipeline import CSV_COLUMNS, Case, row_for
from carpal_denoise.evaluation.stats import Verdict, mean_sd, paired_best
from carpal_denoise.mesh.topology import Topology, face_normals
from carpal_denoise.mesh.validate import MeshError, MeshReport, as_mesh, mesh_report
from carpal_denoise.registry import Method, Result, all_methods, get_method

__all__ = [
    "COLOR_MODES",
    "COLORMAPS",
    "NOISE_MAX",
    "MAX_DRAWS",
    "DrawRow",
    "MeshData",
    "NoiseDraws",
    "NoiseSettings",
    "Slot",
    "SlotResult",
    "ViewerState",
    "default_slots",
    "column_stats",
    "grid_shape",
    "load_mesh_data",
    "make_case",
    "make_scan_case",
    "measure",
    "parse_method_spec",
    "preview",
    "shared_topology",
    "summary_rows",
]

#: Colouring of the surfaces: label and unit of the scalar bar (``None``: plain shading).
COLOR_MODES = {
    "shaded": None,
    "angle": "angle error (deg)",
    "distance": "distance to clean",
    "displacement": "displacement from the input (no ground truth)",
    "difference": "distance between two methods' outputs",
}
#: Colourings available with a clean mesh, and for a real scan (no ground truth).
TRUTH_MODES = ("shaded", "angle", "distance", "difference")
SCAN_MODES = ("shaded", "displacement", "difference")
#: Largest automatic range of the angle colouring: beyond 90 degrees a face is flipped.
ANGLE_CAP = 90.0
#: Perceptually uniform colormaps offered for the error colouring.
COLORMAPS = ("viridis", "cividis", "magma", "inferno", "plasma")
#: Noise levels are multiples of the mean edge length in ``[0, NOISE_MAX]``.
NOISE_MAX = 1.5
#: Presets that get a view of their own besides ``default`` (the paper's settings).
EXTRA_PRESETS = ("paper",)
#: Meshes with more faces are shown before their report (:func:`mesh_report`) is ready.
REPORT_LATER_FACES = 300_000
#: Decimals kept of a noise level, so the GUI and the CLI pass the same float.
NOISE_DECIMALS = 3
#: Most noise draws (seeds) one view may be run on.
MAX_DRAWS = 50


@dataclass(frozen=True)
class MeshData:
    """A loaded clean mesh and what is computed once per mesh.

    Attributes
    ----------
    path : pathlib.Path or None
        Source file (``None`` for arrays).
    model : str
        Name used in tables and the CSV ``model`` column (the file stem).
    V, F : numpy.ndarray
        Clean vertices ``(n, 3)`` and faces ``(m, 3)``.
    topology : Topology
        Shared by every noise draw and method run on this mesh.
    report : MeshReport or None
        ``None`` while it is still being computed (big meshes, see
        :data:`REPORT_LATER_FACES`); :meth:`with_report` adds it.
    """

    path: Path | None
    model: str
    V: np.ndarray
    F: np.ndarray
    topology: Topology
    report: MeshReport | None

    def with_report(self, report: MeshReport) -> MeshData:
        """The same mesh with its report."""
        from dataclasses import replace

        return replace(self, report=report)


_TOPOLOGIES: weakref.WeakValueDictionary = weakref.WeakValueDictionary()
_TOPOLOGIES_LOCK = threading.Lock()


def shared_topology(F: np.ndarray, n_vertices: int) -> Topology:
    """The :class:`Topology` of faces ``F`` on ``n_vertices``, one per connectivity.

    Opening a mesh again (or another with the same faces) gets the topology it had,
    so the methods' per-topology caches (graphs, solvers, neighbourhoods; all of them
    connectivity only) are found again instead of being built and kept once more.
    Topologies nobody uses any more are forgotten (weak references).
    """
    F = np.ascontiguousarray(F, dtype=np.int64)
    key = (int(n_vertices), F.shape, hashlib.sha1(F.data).hexdigest())
    with _TOPOLOGIES_LOCK:
        topo = _TOPOLOGIES.get(key)
        if topo is None:
            topo = _TOPOLOGIES[key] = Topology(F.copy(), n_vertices)
    return topo


def load_mesh_data(path=None, *, V=None, F=None, model: str | None = None) -> MeshData:
    """Read a mesh file (or take arrays) and prepare it for the viewer.

    Parameters
    ----------
    path : str or os.PathLike, optional
        File to read with :func:`carpal_denoise.mesh.io.read_mesh`; the default bone when neither
        ``path`` nor arrays are given.
    V, F : array_like, optional
        Arrays used instead of a file.
    model : str, optional
        Table name; the file stem by default.

    Returns
    -------
    MeshData

    Raises
    ------
    MeshError
        The file cannot be read or does not hold a usable triangle mesh.
    """
    from carpal_denoise.mesh.io import default_mesh_path, read_mesh

    if V is None:
        path = Path(path) if path is not None else default_mesh_path()
        V, F = read_mesh(path)
    V, F = as_mesh(V, F)
    topo = shared_topology(F, len(V))
    # The report takes seconds on a million faces: a big mesh is shown first.
    report = mesh_report(V, F) if len(F) <= REPORT_LATER_FACES else None
    # Fill the topology's caches here (off the GUI thread) rather than in the first run.
    topo.mean_edge_length(V)
    _ = topo.adjacency, topo.edge_face_count
    name = model or (Path(path).stem if path is not None else "mesh")
    return MeshData(Path(path) if path is not None else None, name, V, F, topo, report)


@dataclass(frozen=True)
class NoiseSettings:
    """How the noisy inputs are made from the clean mesh (see :func:`carpal_denoise.add_noise`).

    ``draws`` noise draws are made, with seeds ``seed .. seed + draws - 1``; the views
    show the first, the table their mean ± sd.
    """

    level: float = 0.5
    model: str = "normal"
    seed: int = 0
    draws: int = 1

    def __post_init__(self):
        level = round(float(self.level), NOISE_DECIMALS)
        if not (0.0 <= level <= NOISE_MAX):
            raise MeshError(f"noise level must lie in [0, {NOISE_MAX}], got {self.level}")
        if not (isinstance(self.draws, (int, np.integer)) and 1 <= self.draws <= MAX_DRAWS):
            raise MeshError(f"the number of seeds must be a whole number in [1, {MAX_DRAWS}], "
                            f"got {self.draws!r}")
        object.__setattr__(self, "draws", int(self.draws))
        if self.model not in NOISE_MODELS:
            raise MeshError(
                f"unknown noise model {self.model!r}; choose from {', '.join(NOISE_MODELS)}"
            )
        object.__setattr__(self, "level", level)
        object.__setattr__(self, "seed", int(self.seed))

    @property
    def seeds(self) -> list[int]:
        """The seeds of the draws, ``seed .. seed + draws - 1``."""
        return list(range(self.seed, self.seed + self.draws))


def make_case(mesh: MeshData, noise: NoiseSettings) -> Case:
    """The pipeline case of ``mesh`` with ``noise``, reusing the mesh's topology.

    Same noise call as :func:`carpal_denoise.evaluation.pipeline.make_case`, so the same noisy vertices.
    """
    noisy = add_noise(mesh.V, mesh.F, noise.level, model=noise.model, seed=noise.seed,
                      topology=mesh.topology)
    return Case(mesh.model, mesh.F, noisy, mesh.V, noise.model, float(noise.level),
                int(noise.seed), mesh.topology)


class NoiseDraws:
    """The noise draws of one input: ``case`` (seed ``s``) and seeds ``s + 1 .. s + n - 1``.

    The further draws are made on first use, on the asking worker's thread, once for
    every slot (a lock per draw); each equals :func:`make_case` with that seed, so
    ``carpal-denoise run`` / ``bench`` with the same seed give the same rows.  A case
    without noise (a real scan) has exactly one draw.

    Parameters
    ----------
    case : Case
        The first draw.
    n : int
        Number of draws.
    """

    def __init__(self, case: Case, n: int = 1):
        self.first = case
        self.n = 1 if case.noise_level is None or not case.has_truth else max(1, int(n))
        self._cases: dict[int, Case] = {0: case}
        self._locks = [threading.Lock() for _ in range(self.n)]

    def __len__(self) -> int:
        return self.n

    @property
    def seeds(self) -> list:
        if self.first.seed is None:
            return [None]
        return [self.first.seed + i for i in range(self.n)]

    def case(self, i: int) -> Case:
        """Draw ``i`` (``0 <= i < n``)."""
        if not 0 <= i < self.n:
            raise IndexError(i)
        with self._locks[i]:
            if i not in self._cases:
                c = self.first
                noisy = add_noise(c.clean, c.F, c.noise_level, model=c.noise_model, seed=c.seed + i,
                                  topology=c.topology)
                self._cases[i] = Case(c.model, c.F, noisy, c.clean, c.noise_model, c.noise_level,
                                      c.seed + i, c.topology)
            return self._cases[i]


def make_scan_case(mesh: MeshData) -> Case:
    """A real scan: the mesh is the methods' input and there is no ground truth.

    Same case as :func:`carpal_denoise.evaluation.pipeline.make_case` without ``noise`` and ``clean``.
    """
    return Case(mesh.model, mesh.F, mesh.V, None, None, None, None, mesh.topology)


@dataclass
class Slot:
    """One view and table row: a method with a preset and the user's parameter values.

    Attributes
    ----------
    key : str
        Stable identity (``"ours:paper"``), also the view's and the row's id.
    method : str
        Registered method name.
    preset : str
        Preset the values start from.
    overrides : dict
        Values the user changed away from the preset.
    enabled : bool
        Whether the slot is run and shown.
    """

    key: str
    method: str
    preset: str = "default"
    overrides: dict = field(default_factory=dict)
    enabled: bool = True

    @property
    def spec(self) -> Method:
        return get_method(self.method)

    def values(self) -> dict:
        """Every parameter value as the run will use it."""
        return self.spec.resolve(self.preset, self.overrides)

    def set_value(self, name: str, value: Any) -> None:
        """Set one parameter; a value equal to the preset's drops the override."""
        spec = self.spec
        value = spec.param(name).validate(value)
        if spec.resolve(self.preset).get(name) == value:
            self.overrides.pop(name, None)
        else:
            self.overrides[name] = value

    def set_preset(self, preset: str) -> None:
        """Switch preset and forget the user's values."""
        self.spec.resolve(preset)
        self.preset = preset
        self.overrides = {}

    def reset(self) -> None:
        """Back to the preset's values."""
        self.overrides = {}

    def title(self) -> str:
        """``method · preset`` as shown above the view."""
        if self.method == "none":
            return "noisy"
        return f"{self.method} · {self.preset}"


def default_slots(methods: Iterable[Method] | None = None) -> list[Slot]:
    """The noisy input, then every registered method: its paper preset, then its default.

    Generated from the registry, so a newly registered method gets a view unasked.
    """
    methods = list(all_methods() if methods is None else methods)
    slots = []
    for m in methods:
        if m.name == "none":
            slots.insert(0, Slot("noisy", "none"))
            continue
        for preset in EXTRA_PRESETS:
            if preset in m.presets:
                slots.append(Slot(f"{m.name}:{preset}", m.name, preset))
        slots.append(Slot(f"{m.name}:default", m.name, "default"))
    return slots


def parse_method_spec(text: str, slots: Sequence[Slot]) -> set[str]:
    """Slot keys named by ``--methods a,b:preset,c``.

    ``name`` selects every slot of that method, ``name:preset`` one slot (made if the
    preset has no slot yet).  The noisy input is always kept.

    Raises
    ------
    MeshError
        An unknown method or preset.
    """
    keys = {"noisy"}
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        name, _, preset = item.partition(":")
        method = get_method(name)
        if preset:
            method.resolve(preset)
            keys.add(f"{name}:{preset}")
        else:
            keys.update(s.key for s in slots if s.method == name)
    return keys


@dataclass
class SlotResult:
    """A finished run of one slot, measured against the clean mesh.

    Attributes
    ----------
    key : str
        The slot.
    row : dict or None
        The CSV row, as :func:`carpal_denoise.evaluation.pipeline.row_for` makes it; ``None`` in the
        preview that lets the view be drawn before the full measurement.
    result : Result
        The method's result (``U``, parameters, timing).
    angle : numpy.ndarray (m,)
        Per-face normal angle error against the clean mesh, degrees (NaN for a real
        scan, which has no clean mesh).
    distance : numpy.ndarray (n,)
        Per-vertex distance to the clean position, mesh units; for a real scan the
        displacement from the input instead (not an error).
    draws : tuple of dict
        The CSV rows of every noise draw, the first (``row``, what the view shows)
        included; empty in the preview.
    """

    key: str
    row: dict | None
    result: Result
    angle: np.ndarray
    distance: np.ndarray
    draws: tuple = ()

    @property
    def rows(self) -> list[dict]:
        """Every draw's CSV row (``[row]`` when only one was run)."""
        if self.draws:
            return list(self.draws)
        return [] if self.row is None else [self.row]

    @property
    def Eo(self) -> float:
        """Mean face-normal angle error, degrees (the same mean the pipeline takes)."""
        if self.row is not None:
            return float(self.row["Eo_deg"])
        return float(self.angle.mean())

    @property
    def measured(self) -> bool:
        return self.row is not None


def preview(key: str, case: Case, result: Result) -> SlotResult:
    """The per-element errors of a result, enough to draw it (no CSV row yet).

    Without ground truth (a real scan) the angles are NaN and ``distance`` is the
    displacement of each vertex from the input.
    """
    if not case.has_truth:
        angle = np.full(len(case.F), np.nan)
        distance = vertex_distance(case.noisy, result.U)
        return SlotResult(key, None, result, angle, distance)
    angle = face_angle_error(case.clean, result.U, case.F, clean_normals=_clean_normals(case))
    distance = vertex_distance(case.clean, result.U)
    return SlotResult(key, None, result, angle, distance)


def _clean_normals(case: Case) -> np.ndarray:
    """Face normals of the case's clean mesh, kept with its topology (every run's preview
    compares with them; about half of the preview's time)."""
    kept = case.topology.derived.get("viewer_clean_normals")
    if kept is None or kept[0] is not case.clean:
        kept = (case.clean, face_normals(case.clean, case.F))
        case.topology.derived["viewer_clean_normals"] = kept
    return kept[1]


def measure(key: str, case: Case, result: Result, draft: SlotResult | None = None) -> SlotResult:
    """Measure a result on its case: the pipeline's CSV row and the per-element errors."""
    draft = draft if draft is not None else preview(key, case, result)
    return SlotResult(key, row_for(case, result), result, draft.angle, draft.distance)


@dataclass(frozen=True)
class DrawRow:
    """One noise draw of a slot measured (a worker yields it as draws come in)."""

    key: str
    index: int
    row: dict


def _seed_of(row: Mapping):
    return "scan" if row.get("seed", "") == "" else row["seed"]


def column_stats(draws: Mapping[str, Sequence[Mapping]], name: str, best: str | None = None
                 ) -> tuple[dict[str, tuple[float, float, int]], Verdict | None]:
    """Mean ± sd of one column per slot over its draws, and who is best.

    Parameters
    ----------
    draws : mapping
        ``{slot key: [CSV row of each draw so far]}``.
    name : str
        CSV column.
    best : {'min', 'absmin'} or None
        How the column is ranked; ``None``: not ranked.

    Returns
    -------
    stats : dict
        ``{key: (mean, sd, n)}`` (:func:`carpal_denoise.evaluation.stats.mean_sd`).
    verdict : Verdict or None
        :func:`carpal_denoise.evaluation.stats.paired_best` over the contenders (the
        noisy input, method ``none``, is the reference, not a contender), draws paired
        by seed; ``None`` for an unranked column.
    """
    stats = {k: mean_sd(r[name] for r in rows) for k, rows in draws.items() if rows}
    if best is None:
        return stats, None
    per = {k: {_seed_of(r): r[name] for r in rows} for k, rows in draws.items()
           if rows and rows[0]["method"] != "none"}
    return stats, paired_best(per, absolute=best == "absmin")


#: Columns of the summary CSV besides the per-column statistics.
SUMMARY_HEAD = ("model", "vertices", "faces", "noise_model", "noise_level", "seeds", "draws",
                "method", "preset", "params")


def summary_rows(draws: Mapping[str, Sequence[Mapping]], columns: Sequence[tuple[str, str | None]]
                 ) -> list[dict]:
    """One summary row per slot: mean, sd and best verdict of every metric over the draws.

    ``columns`` is ``[(CSV column, 'min' | 'absmin' | None)]``.  For each column the
    row has ``<col>_mean``, ``<col>_sd`` and ``<col>_best``: ``best`` (the lead beats
    the paired spread), ``single draw`` (best on one draw, spread unknown) or empty.
    """
    out = {}
    for k, rows in draws.items():
        if not rows:
            continue
        first = rows[0]
        seeds = [r["seed"] for r in rows]
        out[k] = {c: first[c] for c in SUMMARY_HEAD if c in CSV_COLUMNS}
        out[k]["seeds"] = " ".join(str(x) for x in seeds)
        out[k]["draws"] = len(rows)
    for name, best in columns:
        stats, verdict = column_stats(draws, name, best)
        for k, (mean, sd, _n) in stats.items():
            out[k][f"{name}_mean"] = mean
            out[k][f"{name}_sd"] = sd
            mark = ""
            if verdict is not None and verdict.best == k:
                mark = "best" if verdict.decided else "single draw" if verdict.single else ""
            out[k][f"{name}_best"] = mark
    return [out[k] for k in draws if k in out]


def grid_shape(n: int, aspect: float = 16 / 9) -> tuple[int, int]:
    """Rows and columns for ``n`` views in a window of width/height ``aspect``."""
    n = max(int(n), 1)
    cols = max(1, min(n, round(math.sqrt(n * aspect))))
    rows = math.ceil(n / cols)
    cols = math.ceil(n / rows)  # drop columns a full last row leaves empty
    return rows, cols


class ViewerState:
    """Everything the viewer shows, editable without Qt, announcing each edit.

    Parameters
    ----------
    slots : list of Slot, optional
        The method slots; :func:`default_slots` when not given.
    noise : NoiseSettings, optional

    Signals
    -------
    mesh_changed(mesh)
        Another mesh is shown (:meth:`set_mesh`): no case and no result yet.
    report_changed(mesh)
        The shown mesh's report arrived (:meth:`set_report`).
    case_changed(case)
        The noisy input changed: ``None`` while a new one is made (:meth:`set_noise`),
        then the case (:meth:`set_case`).  Either way every result is gone.
    result_changed(key, result)
        Slot ``key`` has a new result (:meth:`set_result`; a preview, ``measured``
        false, before its metrics) or none (``None``, :meth:`invalidate`: it reruns).
    slots_changed
        Slots were enabled, disabled or added (:meth:`set_enabled`, :meth:`ensure_slot`).
    """

    mesh_changed = Signal(object)
    report_changed = Signal(object)
    case_changed = Signal(object)
    result_changed = Signal(str, object)
    slots_changed = Signal()

    def __init__(self, slots: list[Slot] | None = None, noise: NoiseSettings | None = None):
        self.mesh: MeshData | None = None
        self.noise = noise or NoiseSettings()
        self.case: Case | None = None
        self.slots: list[Slot] = slots if slots is not None else default_slots()
        self.results: dict[str, SlotResult] = {}
        self.color_mode = "angle"
        self.cmap = COLORMAPS[0]
        self.clim: tuple[float, float] | None = None  # None: automatic
        self.scan = False  # a real scan: no clean mesh, no injected noise
        self.draws: NoiseDraws | None = None  # the noise draws of ``case``
        self.diff_pair: tuple[str, str] | None = None  # the two slots of the difference colouring

    # ------------------------------------------------------------- queries
    def slot(self, key: str) -> Slot:
        for s in self.slots:
            if s.key == key:
                return s
        raise KeyError(key)

    def ensure_slot(self, key: str) -> Slot:
        """The slot ``key`` (``method:preset``), added when missing."""
        try:
            return self.slot(key)
        except KeyError:
            name, _, preset = key.partition(":")
            slot = Slot(key, name, preset or "default")
            slot.values()  # validate
            self.slots.append(slot)
            self.slots_changed.emit()
            return slot

    def enabled_slots(self) -> list[Slot]:
        return [s for s in self.slots if s.enabled]

    def view_keys(self) -> list[str]:
        """Views in grid order: the clean mesh, then every enabled slot.

        For a real scan the first view (key ``"clean"``) shows the input, and the noisy
        slot (the input again) has a table row but no view.
        """
        return ["clean"] + [s.key for s in self.enabled_slots()
                            if not (self.scan and s.key == "noisy")]

    def finished(self) -> bool:
        """Every enabled slot has a measured result for the current case."""
        return all(s.key in self.results and self.results[s.key].measured
                   for s in self.enabled_slots())

    def rows(self) -> list[dict]:
        """CSV rows of the finished enabled slots, in slot order; every draw of a slot,
        by seed, in a row of its own (the order of ``bench``'s rows)."""
        return [row for s in self.enabled_slots()
                if s.key in self.results and self.results[s.key].measured
                for row in self.results[s.key].rows]

    def draw_rows(self) -> dict[str, list[dict]]:
        """``{slot key: [CSV row of each draw]}`` of the finished enabled slots."""
        return {s.key: self.results[s.key].rows for s in self.enabled_slots()
                if s.key in self.results and self.results[s.key].measured}

    def scalars(self, key: str) -> np.ndarray | None:
        """Per-face angles or per-vertex distances of a view in the current colour mode."""
        if self.color_mode == "shaded":
            return None
        if self.color_mode == "difference":
            return self.difference() if self.diff_pair and key in self.diff_pair else None
        if key == "clean":
            if self.mesh is None:
                return None
            size = len(self.mesh.F) if self.color_mode == "angle" else len(self.mesh.V)
            return np.zeros(size)
        if self.color_mode == "displacement":
            res = self.results.get(key)
            return None if res is None else res.distance
        res = self.results.get(key)
        if res is None:
            return None
        return res.angle if self.color_mode == "angle" else res.distance

    def probe(self, face: int) -> list[dict]:
        """What each shown slot has at face ``face``: one dict per slot with a result.

        Keys: ``key``, ``title``, ``angle`` (the face's normal angle error, degrees; NaN
        for a real scan) and ``distance`` (mean over the face's three vertices of the
        distance to the clean mesh, or for a real scan the displacement from the input).
        """
        out = []
        if self.mesh is None or not (0 <= face < len(self.mesh.F)):
            return out
        tri = self.mesh.F[face]
        for s in self.enabled_slots():
            res = self.results.get(s.key)
            if res is None:
                continue
            out.append({"key": s.key, "title": s.title(), "angle": float(res.angle[face]),
                        "distance": float(np.mean(res.distance[tri]))})
        return out

    def difference(self) -> np.ndarray | None:
        """Per-vertex distance between the outputs of the two slots of :attr:`diff_pair`.

        ``None`` until both have a result (or when no pair is chosen).
        """
        if not self.diff_pair:
            return None
        a, b = (self.results.get(k) for k in self.diff_pair)
        if a is None or b is None:
            return None
        return vertex_distance(a.result.U, b.result.U)

    def auto_clim(self) -> tuple[float, float]:
        """One range for all views: 0 to the median of the method views' 95th percentiles.

        The median keeps one method that barely denoises (or breaks) from stretching the
        range for all; the noisy input is left out once a method has finished, so it
        saturates.  Angle errors are capped at :data:`ANGLE_CAP` (90 degrees: a face
        beyond is flipped), so a few wild faces cannot push the range to 145 degrees.
        """
        keys = [k for k in self.view_keys() if k not in ("clean", "noisy") and k in self.results]
        if not keys:
            keys = self.view_keys()
        tops = []
        for key in keys:
            s = self.scalars(key)
            if s is not None and len(s):
                s = s[np.isfinite(s)]
                if len(s):
                    tops.append(float(np.percentile(s, 95)))
        top = float(np.median(tops)) if tops else 0.0
        if self.color_mode == "angle":
            top = min(top, ANGLE_CAP)
        if not top > 0:
            top = 1.0
        return 0.0, top

    def color_range(self) -> tuple[float, float]:
        """The range in force: the user's, else :meth:`auto_clim`."""
        return self.clim if self.clim is not None else self.auto_clim()

    def view_title(self, key: str) -> str:
        """Title of a view: method, preset and Eo when known."""
        if key == "clean":
            if self.scan:
                name = "" if self.mesh is None else f" · {self.mesh.model}"
                return f"input scan{name} (no ground truth)"
            return "clean" if self.mesh is None else f"clean · {self.mesh.model}"
        slot = self.slot(key)
        res = self.results.get(key)
        if res is None:
            return f"{slot.title()} · running"
        if self.scan:
            if res.row is not None:
                return f"{slot.title()} · Q {float(res.row['Q']):.4f}"
            return slot.title()
        if math.isnan(res.Eo):
            return slot.title()
        if self.draws is not None and len(self.draws) > 1:  # the view shows the first draw
            return f"{slot.title()} · Eo {res.Eo:.2f}° (seed {self.draws.seeds[0]})"
        return f"{slot.title()} · Eo {res.Eo:.2f}°"

    # ------------------------------------------------------------- edits
    def set_mesh(self, mesh: MeshData, *, scan: bool = False) -> None:
        """Show ``mesh``: clean (noise is injected) or, with ``scan``, a real noisy scan."""
        self.mesh = mesh
        self.scan = bool(scan)
        self.case = None
        self.draws = None
        self.results.clear()
        self.mesh_changed.emit(mesh)

    def set_report(self, mesh: MeshData) -> None:
        """``mesh`` (the shown one) with its report, computed after it was shown."""
        if self.mesh is not None and self.mesh.F is mesh.F and mesh.report is not None:
            self.mesh = self.mesh.with_report(mesh.report)
            self.report_changed.emit(self.mesh)

    def set_noise(self, noise: NoiseSettings) -> None:
        """Make inputs with ``noise`` from now on: the case and every result are gone."""
        self.noise = noise
        self.case = None
        self.draws = None
        self.results.clear()
        self.case_changed.emit(None)

    def set_case(self, case: Case) -> None:
        """Run on ``case`` and its further noise draws (``noise.draws``; one for a scan)."""
        self.case = case
        self.draws = NoiseDraws(case, 1 if self.scan else self.noise.draws)
        self.results.clear()
        self.case_changed.emit(case)

    def set_result(self, key: str, result: SlotResult) -> None:
        """The new result of slot ``key`` (a preview first, then the measured one)."""
        self.results[key] = result
        self.result_changed.emit(key, result)

    def invalidate(self, key: str) -> None:
        """Forget the result of one slot (its parameters changed, or it was hidden)."""
        self.results.pop(key, None)
        self.result_changed.emit(key, None)

    def set_enabled(self, key: str, on: bool) -> None:
        """Show or hide slot ``key``; a hidden slot's result is dropped."""
        slot = self.slot(key)
        if slot.enabled == bool(on):
            return
        slot.enabled = bool(on)
        if not on:
            self.results.pop(key, None)
        self.slots_changed.emit()
