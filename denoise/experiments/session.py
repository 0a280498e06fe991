"""Sessions: everything needed to reproduce a run or a benchmark, as one JSON file.

A session names the input meshes (path and sha256 of the file), the noise (model, levels,
seeds), the methods with their presets and every parameter value, optionally the tuning
settings and tuned values, the versions of the packages that affect the numbers, and
optionally the result rows it produced.  Loading it and evaluating again gives the same
numbers on the same machine and package versions (:func:`compare_results` checks that).

Qt-free: the CLI (``run``/``bench`` ``--session`` and ``--save-session``) and the viewer
use the same functions::

    >>> s = Session.for_run("bone.ply", noise_level=0.5, seed=0,
    ...                     methods=[MethodSpec("ours", "paper")])   # doctest: +SKIP
    >>> save_session("s.json", s)                                     # doctest: +SKIP
    >>> s = load_session("s.json")                                    # doctest: +SKIP
    >>> row, result = evaluate(s.case(), s.methods[0].name, preset=s.methods[0].preset,
    ...                        overrides=s.methods[0].params)         # doctest: +SKIP

File layout (``version`` 1)::

    {"format": "carpal-denoise-session", "version": 1, "created": "...",
     "meshes": [{"path": "/abs/bone.ply", "relative": "bone.ply", "sha256": "...",
                 "clean": null | {"path": ..., "relative": ..., "sha256": ...}}],
     "noise": {"model": "normal", "levels": [0.5], "seeds": [0]},
     "methods": [{"name": "ours", "preset": "paper", "params": {...}, "label": null}],
     "tune": null | {"budget": 60, "seed": 1000000},
     "tuned": [{"model", "sha256", "noise_level", "method", "preset", "params"}, ...],
     "packages": {"carpal-denoise": "0.1.0", "numpy": "...", ...},
     "results": [CSV rows as JSON objects], "note": ""}

``noise.levels`` empty means no noise is injected: the mesh is used as it is (a real scan,
or a noisy mesh with its ``clean`` reference).  ``relative`` is the path relative to the
session file, tried when the absolute path no longer exists (a moved folder).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import platform
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from carpal_denoise.mesh.io import atomic_write
from carpal_denoise.mesh.validate import MeshError
from carpal_denoise.registry import get_method, method_names

__all__ = [
    "FORMAT",
    "VERSION",
    "SessionWarning",
    "MethodSpec",
    "MeshRef",
    "Session",
    "parse_methods",
    "file_sha256",
    "package_versions",
    "source_commit",
    "save_session",
    "load_session",
    "compare_results",
]

FORMAT = "carpal-denoise-session"
VERSION = 1

#: Packages whose version can change the numbers; a mismatch on load is a warning.
NUMERIC_PACKAGES = ("carpal-denoise", "carpal-denoise-commit", "numpy", "scipy", "open3d")
_REPORTED_PACKAGES = ("carpal-denoise", "numpy", "scipy", "open3d", "open3d-cpu", "pyvista",
                      "vtk", "matplotlib", "tqdm")
#: Result columns compared by :func:`compare_results`.
COMPARED = ("Eo_deg", "Ef", "Q", "mean_dist", "hausdorff", "volume_change", "flipped")


class SessionWarning(UserWarning):
    """A loaded session may not reproduce its numbers exactly (e.g. other package versions)."""


@dataclass(frozen=True)
class MethodSpec:
    """One method to run: registry name, preset, parameter overrides and a row label.

    Parameters
    ----------
    name : str
        Registered method name.
    preset : str
        Registry preset the overrides apply on top of.
    params : mapping
        Parameter overrides (validated by :meth:`resolve`).  Sessions store every
        parameter, so a later change of a default does not change a reproduced run.
    label : str, optional
        What the CSV ``preset`` column shows (e.g. ``'tuned'``); default: ``preset``.
    """

    name: str
    preset: str = "default"
    params: Mapping[str, Any] = field(default_factory=dict)
    label: str | None = None

    @property
    def row_preset(self) -> str:
        """The ``preset`` cell of this spec's CSV rows."""
        return self.label or self.preset

    @property
    def key(self) -> str:
        """``name`` or ``name:preset-label``, unique within a benchmark."""
        return self.name if self.row_preset == "default" else f"{self.name}:{self.row_preset}"

    def resolve(self) -> dict:
        """Every parameter value (validated); MeshError for unknown names or bad values."""
        return get_method(self.name).resolve(self.preset, dict(self.params))

    def to_json(self, *, full: bool = True) -> dict:
        """JSON object; ``full`` stores every resolved parameter instead of the overrides."""
        params = self.resolve() if full else dict(self.params)
        return {"name": self.name, "preset": self.preset, "params": params, "label": self.label}

    @classmethod
    def from_json(cls, obj: Mapping) -> MethodSpec:
        if not isinstance(obj, Mapping) or "name" not in obj:
            raise MeshError(f"session: a method entry needs a name, got {obj!r}")
        spec = cls(str(obj["name"]), str(obj.get("preset") or "default"),
                   dict(obj.get("params") or {}), obj.get("label"))
        spec.resolve()  # validates name, preset and parameters now
        return spec


def parse_methods(text: str | Sequence[str] | None) -> list[MethodSpec]:
    """Parse ``--methods``: a comma list of ``name``, ``name:preset`` and ``all``.

    ``all`` stands for every registered method at its ``default`` preset, so
    ``all,ours:paper`` adds the paper preset of ``ours`` to them.

    Examples
    --------
    >>> [s.key for s in parse_methods("none,ours:paper")]   # doctest: +SKIP
    ['none', 'ours:paper']
    """
    if text is None:
        text = "all"
    items = text.split(",") if isinstance(text, str) else list(text)
    items = [t.strip() for t in items if t.strip()]
    if not items:
        raise MeshError("--methods is empty")
    out: list[MethodSpec] = []
    for item in items:
        if item == "all":  # every registered method at its default preset
            out += [MethodSpec(n) for n in method_names() if not any(s.key == n for s in out)]
            continue
        name, _, preset = item.partition(":")
        spec = MethodSpec(name.strip(), preset.strip() or "default")
        spec.resolve()
        if any(s.key == spec.key for s in out):
            raise MeshError(f"method {spec.key} is listed twice")
        out.append(spec)
    return out


def file_sha256(path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    except OSError as exc:
        raise MeshError(f"{path}: cannot read ({exc.strerror or exc})") from None
    return h.hexdigest()


def source_commit() -> str | None:
    """The git commit of the source tree this package runs from, if it is a checkout.

    Read from ``.git`` directly (no subprocess).  Uncommitted changes are not seen.
    """
    git = Path(__file__).resolve().parent.parent / ".git"
    try:
        head = (git / "HEAD").read_text().strip()
        if not head.startswith("ref:"):
            return head or None
        ref = head[4:].strip()
        if (git / ref).is_file():
            return (git / ref).read_text().strip() or None
        for line in (git / "packed-refs").read_text().splitlines():
            if line.endswith(" " + ref):
                return line.split()[0]
    except OSError:
        return None
    return None


def package_versions() -> dict:
    """Versions of Python, the platform and the installed packages that matter here.

    Read from the installed distributions' metadata: nothing is imported.
    """
    from importlib import metadata

    from carpal_denoise import __version__

    out = {"python": platform.python_version(), "platform": platform.platform()}
    for name in _REPORTED_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    out["carpal-denoise"] = __version__
    commit = source_commit()
    if commit:
        out["carpal-denoise-commit"] = commit
    if "open3d" not in out and "open3d-cpu" in out:
        out["open3d"] = out["open3d-cpu"]
    out.pop("open3d-cpu", None)
    return out


@dataclass
class MeshRef:
    """An input mesh file (and its clean reference, for an already noisy input)."""

    path: str
    sha256: str
    clean_path: str | None = None
    clean_sha256: str | None = None

    @classmethod
    def of(cls, path, clean_path=None) -> MeshRef:
        """Reference ``path`` (and ``clean_path``) with their current sha256."""
        p = Path(path)
        if not p.is_file():
            raise MeshError(f"{p}: no such file")
        c = None if clean_path is None else Path(clean_path)
        if c is not None and not c.is_file():
            raise MeshError(f"{c}: no such file")
        return cls(str(p.resolve()), file_sha256(p),
                   None if c is None else str(c.resolve()), None if c is None else file_sha256(c))

    @property
    def model(self) -> str:
        return Path(self.path).stem


def _ref_json(path: str, sha: str, base: Path | None) -> dict:
    rel = None
    if base is not None:
        try:
            rel = os.path.relpath(path, base)
        except ValueError:  # another drive
            rel = None
    return {"path": path, "relative": rel, "sha256": sha}


def _find(obj: Mapping, base: Path, what: str, verify: bool) -> tuple[str, str]:
    if not isinstance(obj, Mapping) or "path" not in obj or "sha256" not in obj:
        raise MeshError(f"session: {what} needs 'path' and 'sha256'")
    candidates = [Path(obj["path"])]
    if obj.get("relative"):
        candidates.append(base / obj["relative"])
    for c in candidates:
        if c.is_file():
            sha = str(obj["sha256"])
            if verify:
                now = file_sha256(c)
                if now != sha:
                    raise MeshError(
                        f"{c}: the file changed since the session was saved "
                        f"(sha256 {now[:12]}..., session has {sha[:12]}...)"
                    )
            return str(c.resolve()), sha
    raise MeshError(f"session: {what} {obj['path']} not found (also tried "
                    f"{obj.get('relative') or 'no relative path'} next to the session file)")


@dataclass
class Session:
    """A reproducible run or benchmark (see the module docstring for the file layout).

    Attributes
    ----------
    meshes : list of MeshRef
    noise_model : str
    noise_levels : list of float
        Empty: no noise is injected (scan, or noisy input with a clean reference).
    seeds : list of int
        Noise seeds (evaluation seeds of a benchmark).
    methods : list of MethodSpec
    tune : dict or None
        ``{"budget": int, "seed": int}`` when the benchmark tunes.
    tuned : list of dict
        Tuned parameters found by a benchmark, reused on load instead of re-tuning.
    packages : dict
        :func:`package_versions` at save time.
    results : list of dict
        Result rows (CSV columns) the session produced, for :func:`compare_results`.
    note : str
    """

    meshes: list[MeshRef]
    noise_model: str = "normal"
    noise_levels: list[float] = field(default_factory=list)
    seeds: list[int] = field(default_factory=lambda: [0])
    methods: list[MethodSpec] = field(default_factory=list)
    tune: dict | None = None
    tuned: list[dict] = field(default_factory=list)
    packages: dict = field(default_factory=package_versions)
    results: list[dict] = field(default_factory=list)
    note: str = ""
    created: str = ""
    source: Path | None = None

    # ------------------------------------------------------------ building
    @classmethod
    def for_run(
        cls,
        mesh,
        *,
        methods: Iterable[MethodSpec],
        noise_level: float | None = None,
        noise_model: str = "normal",
        seed: int = 0,
        clean=None,
    ) -> Session:
        """Session of one input: ``mesh`` clean with ``noise_level`` injected, ``mesh``
        noisy with its ``clean`` reference, or (neither) a real scan."""
        if noise_level is not None and clean is not None:
            raise MeshError("give either a noise level (clean input) or a clean mesh, not both")
        specs = list(methods)
        for s in specs:
            s.resolve()
        return cls(
            meshes=[MeshRef.of(mesh, clean)],
            noise_model=noise_model,
            noise_levels=[] if noise_level is None else [float(noise_level)],
            seeds=[int(seed)],
            methods=specs,
        )

    # ------------------------------------------------------------- reading
    @property
    def mesh(self) -> MeshRef:
        """The first (for a run: the only) mesh."""
        return self.meshes[0]

    @property
    def noise_level(self) -> float | None:
        """The first noise level, or ``None`` when no noise is injected."""
        return self.noise_levels[0] if self.noise_levels else None

    @property
    def seed(self) -> int:
        return int(self.seeds[0]) if self.seeds else 0

    def case(self, mesh: int = 0, level: int = 0, seed: int = 0):
        """The :class:`~carpal_denoise.evaluation.pipeline.Case` of mesh, noise level and seed indices."""
        from carpal_denoise.evaluation.pipeline import load_case

        ref = self.meshes[mesh]
        lvl = self.noise_levels[level] if self.noise_levels else None
        return load_case(ref.path, noise=lvl, noise_model=self.noise_model,
                         seed=int(self.seeds[seed]) if self.seeds else 0,
                         clean_path=ref.clean_path)

    # ------------------------------------------------------------ JSON
    def to_json(self, base: Path | None = None) -> dict:
        """The JSON object; paths also stored relative to ``base`` (the session's folder)."""
        meshes = []
        for m in self.meshes:
            entry = _ref_json(m.path, m.sha256, base)
            entry["clean"] = (None if m.clean_path is None
                              else _ref_json(m.clean_path, m.clean_sha256 or "", base))
            meshes.append(entry)
        return {
            "format": FORMAT,
            "version": VERSION,
            "created": self.created or _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "meshes": meshes,
            "noise": {"model": self.noise_model, "levels": [float(x) for x in self.noise_levels],
                      "seeds": [int(s) for s in self.seeds]},
            "methods": [s.to_json() for s in self.methods],
            "tune": self.tune,
            "tuned": [_clean_json(t) for t in self.tuned],
            "packages": dict(self.packages),
            "results": [_clean_json(r) for r in self.results],
            "note": self.note,
        }

    @classmethod
    def from_json(cls, obj: Mapping, *, base: Path = Path("."), verify: bool = True) -> Session:
        """Parse and validate a session object; MeshError naming what is wrong."""
        if not isinstance(obj, Mapping) or obj.get("format") != FORMAT:
            raise MeshError(f"not a carpal-denoise session (no \"format\": \"{FORMAT}\")")
        if int(obj.get("version", 0)) > VERSION:
            raise MeshError(f"session version {obj.get('version')} is newer than this program "
                            f"reads ({VERSION})")
        raw_meshes = obj.get("meshes")
        if not isinstance(raw_meshes, list) or not raw_meshes:
            raise MeshError("session: no meshes")
        meshes = []
        for k, m in enumerate(raw_meshes):
            path, sha = _find(m, base, f"mesh {k + 1}", verify)
            clean = m.get("clean") if isinstance(m, Mapping) else None
            cp = cs = None
            if clean:
                cp, cs = _find(clean, base, f"clean mesh {k + 1}", verify)
            meshes.append(MeshRef(path, sha, cp, cs))
        noise = obj.get("noise") or {}
        from carpal_denoise.evaluation.noise import NOISE_MODELS

        model = str(noise.get("model", "normal"))
        if model not in NOISE_MODELS:
            raise MeshError(f"session: unknown noise model {model!r}")
        try:
            levels = [float(x) for x in noise.get("levels", [])]
            seeds = [int(s) for s in noise.get("seeds", [0])]
        except (TypeError, ValueError):
            raise MeshError("session: noise levels must be numbers and seeds integers") from None
        methods = [MethodSpec.from_json(m) for m in obj.get("methods", [])]
        if not methods:
            raise MeshError("session: no methods")
        s = cls(meshes=meshes, noise_model=model, noise_levels=levels, seeds=seeds,
                methods=methods, tune=obj.get("tune"), tuned=list(obj.get("tuned") or []),
                packages=dict(obj.get("packages") or {}), results=list(obj.get("results") or []),
                note=str(obj.get("note") or ""), created=str(obj.get("created") or ""))
        return s

    def version_mismatches(self) -> list[str]:
        """Packages (of :data:`NUMERIC_PACKAGES`) whose version differs from the saved one."""
        now = package_versions()
        out = []
        for name in NUMERIC_PACKAGES:
            saved = self.packages.get(name)
            if saved is not None and now.get(name) != saved:
                out.append(f"{name} {saved} (session) vs {now.get(name, 'absent')} (installed)")
        return out


def _clean_json(obj):
    """Replace NaN/inf by None so the file is strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): _clean_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean_json(v) for v in obj]
    if hasattr(obj, "item") and callable(obj.item):  # numpy scalar
        return _clean_json(obj.item())
    return obj


def save_session(path, session: Session, *, protect: Iterable = ()) -> Path:
    """Write ``session`` as JSON, atomically; never onto a file in ``protect``."""
    dest = Path(path)
    obj = session.to_json(base=dest.resolve().parent)
    text = json.dumps(obj, indent=2, allow_nan=False) + "\n"
    with atomic_write(dest, protect=protect, mode="w") as fh:
        fh.write(text)
    return dest


def load_session(path, *, verify: bool = True) -> Session:
    """Read a session file.

    Parameters
    ----------
    path : str or os.PathLike
    verify : bool
        Check each mesh file's sha256 against the session (a changed file raises).

    Raises
    ------
    MeshError
        Missing or malformed file, unknown method, preset or parameter, a mesh that is
        missing or changed.

    Warns
    -----
    SessionWarning
        A package that affects the numbers has another version than at save time.
    """
    p = Path(path)
    if not p.is_file():
        raise MeshError(f"{p}: no such file")
    try:
        obj = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise MeshError(f"{p}: cannot read ({exc})") from None
    except json.JSONDecodeError as exc:
        raise MeshError(f"{p}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    try:
        s = Session.from_json(obj, base=p.resolve().parent, verify=verify)
    except MeshError as exc:
        msg = str(exc)
        raise MeshError(msg if msg.startswith(str(p)) else f"{p}: {msg}") from None
    s.source = p
    for m in s.version_mismatches():
        warnings.warn(f"{p.name}: results may differ: {m}", SessionWarning, stacklevel=2)
    return s


def _row_key(row: Mapping) -> tuple:
    lvl = row.get("noise_level")
    lvl = "" if lvl in ("", None) else float(lvl)
    seed = row.get("seed")
    seed = "" if seed in ("", None) else int(seed)
    return (row.get("model"), lvl, seed, row.get("method"), row.get("preset"))


def _num(v) -> float:
    if v in ("", None):
        return float("nan")
    return float(v)


def compare_results(stored: Iterable[Mapping], rows: Iterable[Mapping], *,
                    rtol: float = 1e-9) -> tuple[int, list[str]]:
    """Compare new result rows with a session's stored ones.

    Rows are matched on model, noise level, seed, method and preset; the metric
    columns of :data:`COMPARED` must agree to ``rtol`` (both NaN counts as equal).

    Returns
    -------
    matched : int
        Stored rows that found a new row.
    differences : list of str
        One line per differing value (empty: reproduced).
    """
    new = {_row_key(r): r for r in rows}
    matched, diffs = 0, []
    for old in stored:
        k = _row_key(old)
        if k not in new:
            continue
        matched += 1
        for col in COMPARED:
            a, b = _num(old.get(col)), _num(new[k].get(col))
            if math.isnan(a) and math.isnan(b):
                continue
            if not math.isclose(a, b, rel_tol=rtol, abs_tol=1e-300):
                diffs.append(f"{k[0]} noise={k[1]} seed={k[2]} {k[3]}/{k[4]} {col}: "
                             f"session {a!r}, now {b!r}")
    return matched, diffs
