"""The one registry of denoising methods and their parameters.

Each method is declared once, as a :class:`Method` with a tuple of :class:`Param`.
The CLI flags (``--set KEY=VALUE``), ``carpal-denoise methods``, the GUI sliders, the
CSV ``params`` column and the tuner's search space are all generated from it.

A method's work is a generator function::

    def iterate(V, F, *, topology, **params):
        ...
        yield Progress(fraction, "message")      # between steps: a place to stop
        ...
        return U, {"iterations": k, "records": [...]}

so that long runs report progress and can be abandoned at the next ``yield``
(``generator.close()``).  :meth:`Method.run` drains it; :meth:`Method.steps` hands the
generator to a caller (the GUI worker) that wants the progress.

Methods are found through the entry-point group ``carpal_denoise.methods``: each entry
point names a :class:`Method` object (``module:attribute``).  This package's own methods
(``none``, ``ours`` and the baselines) are declared there too, so a separately installed
package adds a method the same way (see ``docs/plugins.md``).  Entry points are loaded on
first use; one that fails to load is reported by :func:`load_errors` and a
:class:`PluginWarning`, and the others keep working.
"""

from __future__ import annotations

import contextvars
import json
import math
import multiprocessing
import time
import warnings
from collections.abc import Callable, Generator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from carpal_denoise.mesh.topology import Topology
from carpal_denoise.mesh.validate import MeshError, as_mesh

__all__ = [
    "Param",
    "Method",
    "Progress",
    "Result",
    "register",
    "unregister",
    "get_method",
    "all_methods",
    "method_names",
    "load_errors",
    "PluginWarning",
    "ENTRY_POINT_GROUP",
    "drain",
    "estimates_wanted",
]

_KINDS = ("float", "int", "bool", "choice")


@dataclass(frozen=True)
class Param:
    """One tunable parameter.

    Parameters
    ----------
    name : str
        Keyword of the method's function, the ``--set`` key and the CSV key.
    default : float, int, bool, str or None
        Value used when neither a preset nor the user sets it.  ``None`` means "derived
        automatically" and is allowed only with ``optional=True``.
    low, high : float, optional
        Closed range for numeric parameters (sliders span it; values outside raise).
    kind : {'float', 'int', 'bool', 'choice'}
    scale : {'linear', 'log'}
        How a slider maps its travel onto the range.
    choices : tuple of str
        Allowed values of a ``choice`` parameter.
    optional : bool
        ``None`` is a valid value ("auto").
    help : str
        One line for ``methods``, ``--help`` and tooltips.
    """

    name: str
    default: Any
    low: float | None = None
    high: float | None = None
    kind: str = "float"
    scale: str = "linear"
    choices: tuple[str, ...] = ()
    optional: bool = False
    help: str = ""

    def __post_init__(self):
        if self.kind not in _KINDS:
            raise ValueError(f"parameter {self.name}: kind must be one of {_KINDS}")
        if self.scale not in ("linear", "log"):
            raise ValueError(f"parameter {self.name}: scale must be 'linear' or 'log'")
        if self.kind in ("float", "int") and (self.low is None or self.high is None):
            raise ValueError(f"parameter {self.name}: numeric parameters need low and high")
        if self.scale == "log" and not (self.low and self.low > 0):
            raise ValueError(f"parameter {self.name}: a log scale needs low > 0")
        if self.kind == "choice" and not self.choices:
            raise ValueError(f"parameter {self.name}: a choice parameter needs choices")
        self.validate(self.default)

    def validate(self, value: Any) -> Any:
        """Return ``value`` converted to this parameter's type; raise MeshError if invalid."""
        if value is None:
            if self.optional:
                return None
            raise MeshError(f"parameter {self.name} needs a value")
        if self.kind == "bool":
            if isinstance(value, (bool, np.bool_)):
                return bool(value)
            if isinstance(value, (int, np.integer)) and value in (0, 1):
                return bool(value)
            raise MeshError(f"parameter {self.name} must be true or false, got {value!r}")
        if self.kind == "choice":
            if value not in self.choices:
                raise MeshError(
                    f"parameter {self.name} must be one of {', '.join(self.choices)}, got {value!r}"
                )
            return str(value)
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise MeshError(f"parameter {self.name} must be a number, got {value!r}") from None
        if not math.isfinite(number):
            raise MeshError(f"parameter {self.name} must be finite, got {value!r}")
        if self.kind == "int":
            if number != int(number):
                raise MeshError(f"parameter {self.name} must be a whole number, got {value!r}")
            number = int(number)
        if not (self.low <= number <= self.high):
            raise MeshError(
                f"parameter {self.name}={value} is outside its range [{self.low:g}, {self.high:g}]"
            )
        return number

    def parse(self, text: str) -> Any:
        """Convert command-line text (``--set name=text``) to a valid value."""
        t = text.strip()
        if self.optional and t.lower() in ("none", "auto", ""):
            return None
        if self.kind == "bool":
            low = t.lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise MeshError(f"parameter {self.name} must be true or false, got {text!r}")
        if self.kind == "choice":
            return self.validate(t)
        return self.validate(t)

    def describe(self) -> str:
        """One-line summary: type, range or choices, default, scale."""
        if self.kind == "choice":
            rng = "{" + ", ".join(self.choices) + "}"
        elif self.kind == "bool":
            rng = "{true, false}"
        else:
            rng = f"[{self.low:g}, {self.high:g}]" + (" log" if self.scale == "log" else "")
        default = "auto" if self.default is None else self.default
        return f"{self.name} ({self.kind}) {rng} default={default}"


@dataclass(frozen=True)
class Progress:
    """What a method's generator yields between steps.

    ``estimate`` (optional, ``None`` by default) is the method's current vertices,
    shape ``(n, 3)`` in mesh order: a new array the consumer may keep and draw while
    the run goes on (a method need not give one, nor give one at every yield).
    """

    fraction: float
    message: str = ""
    iteration: int | None = None
    estimate: np.ndarray | None = field(default=None, compare=False, repr=False)


_ESTIMATES = contextvars.ContextVar("carpal_denoise_estimates", default=True)


def drain(gen: Generator, callback: Callable[[Any], Any] | None = None):
    """Run the generator ``gen`` to its end, ``callback(item)`` on every item it yields;
    return its return value."""
    while True:
        try:
            item = next(gen)
        except StopIteration as stop:
            return stop.value
        if callback is not None:
            callback(item)


def estimates_wanted() -> bool:
    """Whether the consumer of the running generator can see ``Progress.estimate``.

    ``False`` while :meth:`Method.run` drains a run without a callback (no one sees the
    progress), so a method may skip copying its current vertices; ``True`` otherwise.
    """
    return _ESTIMATES.get()


@dataclass
class Result:
    """A finished run: the new vertices and how they were made."""

    method: str
    preset: str
    params: dict
    U: np.ndarray
    info: dict
    seconds: float

    @property
    def iterations(self) -> int:
        return int(self.info.get("iterations", 0))

    def params_json(self) -> str:
        """The ``params`` CSV cell: every parameter as used, as a JSON object."""
        return json.dumps(self.params, sort_keys=True)


IterateFn = Callable[..., Generator[Progress, None, tuple[np.ndarray, dict]]]

# A regular octahedron: the smallest closed mesh every method accepts (default warm-up).
_OCTA_V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
_OCTA_F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4],
                    [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]], np.int64)
# Methods warmed up in this process, by id (a strong reference keeps the id unique).
_WARMED: dict[int, Method] = {}


@dataclass(frozen=True)
class Method:
    """A registered denoiser.

    ``iterate(V, F, *, topology, **params)`` is a generator function (see the module
    docstring).  ``presets`` maps a preset name to the parameter values it sets; the
    ``default`` preset must exist (it may be empty: the parameters' own defaults).

    ``warmup`` is called once per process, before the first run's clock starts, to pay
    one-time costs (imports, first-call set-up) outside ``seconds``; without one, the
    method runs once, untimed, on an octahedron (see :meth:`warm_up`).
    """

    name: str
    label: str
    summary: str
    iterate: IterateFn
    params: tuple[Param, ...] = ()
    presets: Mapping[str, Mapping[str, Any]] = field(default_factory=lambda: {"default": {}})
    reference: str = ""
    warmup: Callable[[], Any] | None = None

    def __post_init__(self):
        if "default" not in self.presets:
            raise ValueError(f"method {self.name} has no 'default' preset")
        names = [p.name for p in self.params]
        if len(set(names)) != len(names):
            raise ValueError(f"method {self.name} declares a parameter twice")
        for preset, values in self.presets.items():
            for key, value in values.items():
                self.param(key, context=f"preset {preset!r}").validate(value)

    def param(self, name: str, *, context: str = "") -> Param:
        for p in self.params:
            if p.name == name:
                return p
        where = f" ({context})" if context else ""
        known = ", ".join(p.name for p in self.params) or "none"
        raise MeshError(f"method {self.name} has no parameter {name!r}{where}; it has: {known}")

    def resolve(self, preset: str = "default", overrides: Mapping[str, Any] | None = None) -> dict:
        """All parameter values: defaults, then the preset, then ``overrides`` (validated)."""
        if preset not in self.presets:
            raise MeshError(
                f"method {self.name} has no preset {preset!r}; it has: {', '.join(self.presets)}"
            )
        values = {p.name: p.default for p in self.params}
        values.update(self.presets[preset])
        for key, value in (overrides or {}).items():
            values[key] = self.param(key).validate(value)
        return values

    def warm_up(self) -> None:
        """Pay this method's one-time costs, once per process, outside any timing.

        Calls ``warmup`` if the method has one, otherwise runs the method on an
        octahedron with its default preset.  A warm-up that fails is ignored (the real
        run reports the error); its warnings are not shown.
        """
        if id(self) in _WARMED:
            return
        _WARMED[id(self)] = self  # first, so the octahedron run below does not recurse
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                if self.warmup is not None:
                    self.warmup()
                else:
                    self.run(_OCTA_V, _OCTA_F)
        except Exception:  # a warm-up failure is not a result
            pass

    def steps(
        self,
        V,
        F,
        *,
        preset: str = "default",
        topology: Topology | None = None,
        **overrides,
    ) -> Generator[Progress, None, Result]:
        """Generator over the method's progress; returns the :class:`Result`.

        ``seconds`` in the result counts the method's own work (including building the
        topology when none was given), not the time the consumer spent between steps,
        nor the one-time :meth:`warm_up`, done before the clock starts.
        """
        V, F = as_mesh(V, F)
        params = self.resolve(preset, overrides)
        self.warm_up()
        spent = 0.0
        t0 = time.perf_counter()
        if topology is None:
            topology = Topology(F, len(V))
        elif topology.n_vertices != len(V) or topology.n_faces != len(F):
            raise MeshError("the topology was built for another mesh")
        gen = self.iterate(V, F, topology=topology, **params)
        try:
            while True:
                try:
                    progress = next(gen)
                except StopIteration as stop:
                    U, info = stop.value
                    spent += time.perf_counter() - t0
                    break
                spent += time.perf_counter() - t0
                yield progress
                t0 = time.perf_counter()
        finally:
            gen.close()
        U = np.asarray(U, dtype=np.float64)
        if U.shape != V.shape:
            raise RuntimeError(f"method {self.name} returned shape {U.shape} for {V.shape}")
        if not np.isfinite(U).all():
            raise RuntimeError(f"method {self.name} produced non-finite coordinates")
        info = dict(info)
        info.setdefault("iterations", 0)
        return Result(self.name, preset, params, U, info, spent)

    def run(
        self,
        V,
        F,
        *,
        preset: str = "default",
        topology: Topology | None = None,
        callback: Callable[[Progress], Any] | None = None,
        **overrides,
    ) -> Result:
        """Run to completion; ``callback(progress)`` is called at every step.

        Without a callback no one sees the progress: :func:`estimates_wanted` is then
        ``False`` inside the run.
        """
        gen = self.steps(V, F, preset=preset, topology=topology, **overrides)
        token = _ESTIMATES.set(callback is not None)
        try:
            return drain(gen, callback)
        finally:
            _ESTIMATES.reset(token)
            gen.close()


ENTRY_POINT_GROUP = "carpal_denoise.methods"

_REGISTRY: dict[str, Method] = {}
_LOADED = False
_LOAD_ERRORS: dict[str, str] = {}


class PluginWarning(UserWarning):
    """A method's entry point could not be loaded; the other methods still work."""


def register(method: Method) -> Method:
    """Add a method; its name must be new.

    Installed packages offer methods through the entry-point group
    ``carpal_denoise.methods``; ``register`` adds one at run time (tests, notebooks).
    """
    if not isinstance(method, Method):
        raise TypeError(f"register() takes a carpal_denoise.Method, got {type(method).__name__}")
    if method.name in _REGISTRY and _REGISTRY[method.name] is not method:
        raise ValueError(f"a method named {method.name!r} is registered already")
    _REGISTRY[method.name] = method
    return method


def unregister(name: str) -> Method:
    """Remove and return a registered method (for tests and plug-ins that come and go)."""
    _load_providers()
    if name not in _REGISTRY:
        raise MeshError(f"unknown method {name!r}")
    return _REGISTRY.pop(name)


def load_errors() -> dict[str, str]:
    """Entry points that failed to load: ``{entry point name: one-line reason}``."""
    _load_providers()
    return dict(_LOAD_ERRORS)


def _load_entry_point(ep) -> None:
    where = f"{ep.name} = {ep.value}"
    try:
        method = ep.load()
    except Exception as exc:  # a broken plug-in must not take the others down
        reason = f"{type(exc).__name__}: {exc}".splitlines()[0]
        _LOAD_ERRORS[ep.name] = f"{where}: {reason}"
        return
    if not isinstance(method, Method):
        _LOAD_ERRORS[ep.name] = f"{where}: names a {type(method).__name__}, not a carpal_denoise.Method"
        return
    if method.name in _REGISTRY and _REGISTRY[method.name] is not method:
        _LOAD_ERRORS[ep.name] = f"{where}: a method named {method.name!r} is registered already"
        return
    _REGISTRY[method.name] = method


def _load_providers() -> None:
    """Load every method of the entry-point group once, in entry-point order.

    Failures are warned about once, by the main process (not again by bench workers).
    """
    global _LOADED
    if _LOADED:
        return
    _LOADED = True
    from importlib.metadata import entry_points

    for ep in sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name):
        _load_entry_point(ep)
    if multiprocessing.parent_process() is not None:
        return  # a worker process (bench's): its parent has reported the failures once
    for name, reason in _LOAD_ERRORS.items():
        warnings.warn(f"method plug-in {name!r} failed to load ({reason})", PluginWarning, stacklevel=3)


def all_methods() -> list[Method]:
    """Every registered method: ``none``, ``ours``, then the baselines by name."""
    _load_providers()
    first = [n for n in ("none", "ours") if n in _REGISTRY]
    rest = sorted(n for n in _REGISTRY if n not in first)
    return [_REGISTRY[n] for n in first + rest]


def method_names() -> list[str]:
    return [m.name for m in all_methods()]


def get_method(name: str) -> Method:
    """The method registered under ``name``; MeshError naming the choices otherwise."""
    _load_providers()
    if name not in _REGISTRY and name in _LOAD_ERRORS:
        raise MeshError(f"method {name!r} failed to load ({_LOAD_ERRORS[name]})")
    if name not in _REGISTRY:
        raise MeshError(f"unknown method {name!r}; choose from {', '.join(method_names())}")
    return _REGISTRY[name]


def _identity(V, F, *, topology):
    yield Progress(1.0, "copy")
    return V.copy(), {"iterations": 0}


NONE = Method(
    name="none",
    label="None (input)",
    summary="Returns its input unchanged; use it to export or measure the noisy mesh.",
    iterate=_identity,
)
