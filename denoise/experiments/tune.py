"""Fair parameter tuning: every method gets the same search over its registry ranges.

The objective is ``Ef`` (Eq. 21) against the clean mesh, measured on a *tuning case*:
the same clean mesh, noise model and level as the case being evaluated, but noise drawn
with :data:`TUNE_SEED`, which is distinct from the evaluation seeds ``0 .. N-1`` of a
benchmark.  Parameters are therefore never chosen on the noise they are scored on.

Search (deterministic for deterministic methods):

1. **Grid, one coordinate at a time** from the preset's values, in registry order: each
   numeric parameter at :data:`GRID_POINTS` points spread over its ``[low, high]`` range
   (log-spaced for ``scale='log'``, rounded for ``int``), plus ``auto`` for optional
   ones; each ``bool`` both ways; each ``choice`` every choice.  The best value of a
   line is kept before the next parameter is searched.
2. **Local refinement**: every numeric parameter is stepped up and down by the grid
   spacing (in the log or linear coordinate); an improvement is kept, and after a pass
   without one all steps are halved, until they fall below 1/64 of the grid spacing.

Bounded time: at most ``budget`` evaluations per method (default
:data:`DEFAULT_BUDGET`, the preset's own run included), and an evaluation running longer
than ``max_eval_seconds`` (default: 20 times the preset's run, at least 5 s) is abandoned
at the method's next progress step and scored as failed, so no method can win by running
for an hour.  Solver stopping controls (parameters named ``*_tol`` or ``*maxiter``) set
accuracy, not the model, and are left at the preset's values unless named in ``params``.
A tie keeps the earlier (preset-closer) value.

The viewer's Tune button calls :func:`tune_steps` in a worker (a generator: progress
between evaluations, ``close()`` to cancel) or :func:`tune` with a callback.
"""

from __future__ import annotations

import json
import math
import time
import warnings
from collections.abc import Callable, Generator, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from carpal_denoise.evaluation.metrics import face_normal_error
from carpal_denoise.evaluation.noise import add_noise
from carpal_denoise.mesh.validate import MeshError
from carpal_denoise.registry import Method, Param, Progress, drain, get_method

__all__ = [
    "TUNE_SEED",
    "DEFAULT_BUDGET",
    "GRID_POINTS",
    "Trial",
    "TuneResult",
    "search_space",
    "tuning_case",
    "tune_steps",
    "tune",
]

#: Noise seed of tuning cases; benchmarks evaluate on seeds 0 .. N-1 with N < TUNE_SEED.
TUNE_SEED = 1_000_000
#: Evaluations per method and case, the preset's own run included.
DEFAULT_BUDGET = 60
#: Points of the first, coarse grid over each numeric range.
GRID_POINTS = 5
_SOLVER_SUFFIXES = ("_tol", "maxiter")
#: Solver controls by name: they change how a result is computed, not what it is.
_SOLVER_NAMES = ("warm_start", "center")
_REFINE_LEVELS = 6  # halvings of the grid spacing before the search stops


@dataclass
class Trial:
    """One evaluation of the search: the values that differ from the preset, and Ef."""

    changed: dict
    Ef: float
    seconds: float
    note: str = ""


@dataclass
class TuneResult:
    """What :func:`tune` found.

    Attributes
    ----------
    method, preset : str
        The method and the preset the search started from.
    params : dict
        Every parameter value of the best trial.
    changed : dict
        The values of ``params`` that differ from the preset.
    baseline, best : float
        ``Ef`` on the tuning case at the preset and at ``params``.
    evaluations, budget : int
    seconds : float
        Wall time of the whole search.
    seed : int or None
        Noise seed of the tuning case; ``None`` when the case had no known noise seed
        and the search ran on the case itself (``distinct_seed`` False then).
    distinct_seed : bool
    stopped : str
        ``'converged'`` (steps below the finest level), ``'budget'`` or ``'time'``.
    space : list of str
        Parameters searched.
    history : list of Trial
    """

    method: str
    preset: str
    params: dict
    changed: dict
    baseline: float
    best: float
    evaluations: int
    budget: int
    seconds: float
    seed: int | None
    distinct_seed: bool
    stopped: str
    space: list[str] = field(default_factory=list)
    history: list[Trial] = field(default_factory=list)
    objective: str = "Ef"

    def spec(self):
        """A :class:`~carpal_denoise.experiments.session.MethodSpec` of the tuned values (``tuned``)."""
        from carpal_denoise.experiments.session import MethodSpec

        label = "tuned" if self.preset == "default" else f"{self.preset}+tuned"
        return MethodSpec(self.method, self.preset, dict(self.params), label)

    def to_json(self) -> dict:
        out = asdict(self)
        for key in ("baseline", "best"):
            if not math.isfinite(out[key]):
                out[key] = None
        for t in out["history"]:
            if not math.isfinite(t["Ef"]):
                t["Ef"] = None
        return out

    @classmethod
    def from_json(cls, obj: Mapping) -> TuneResult:
        d = dict(obj)
        d["history"] = [Trial(**{**t, "Ef": math.inf if t["Ef"] is None else t["Ef"]})
                        for t in d.get("history", [])]
        for key in ("baseline", "best"):
            if d.get(key) is None:
                d[key] = math.inf
        return cls(**d)

    def describe(self) -> str:
        """One line: what changed and by how much Ef fell on the tuning case."""
        shown = ", ".join(f"{k}={_fmt(v)}" for k, v in sorted(self.changed.items())) or "preset kept"
        return (f"{self.method} from {self.preset}: {shown}; Ef {self.baseline:.4g} -> {self.best:.4g} "
                f"on seed {self.seed} ({self.evaluations}/{self.budget} evaluations, {self.stopped})")


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "auto" if v is None else str(v)


def _is_solver_control(p: Param) -> bool:
    return p.name in _SOLVER_NAMES or any(p.name.endswith(s) for s in _SOLVER_SUFFIXES)


def search_space(method: Method | str, params: Iterable[str] | None = None) -> list[Param]:
    """The parameters the tuner searches.

    Parameters
    ----------
    method : Method or str
    params : iterable of str, optional
        Names to search (any parameter of the method).  Default: every parameter except
        solver controls (names ending in ``_tol`` or ``maxiter``,
        and ``warm_start`` and ``center``).
    """
    m = get_method(method) if isinstance(method, str) else method
    if params is None:
        return [p for p in m.params if not _is_solver_control(p)]
    names = list(params)
    return [m.param(n) for n in names]


def tuning_case(case, seed: int = TUNE_SEED):
    """The case the tuner scores on: ``case``'s clean mesh and noise, re-drawn with ``seed``.

    Reuses ``case.topology``.  A case without a known noise level (a noisy mesh given
    with its clean reference) cannot be re-drawn and is returned as is.

    Raises
    ------
    MeshError
        ``case`` has no clean mesh (a real scan): there is nothing to tune against.
    """
    from carpal_denoise.evaluation.pipeline import Case

    if not case.has_truth:
        raise MeshError("tuning needs a clean mesh to measure Ef against; this input has none")
    if case.noise_level is None:
        return case
    noisy = add_noise(case.clean, case.F, case.noise_level, model=case.noise_model or "normal",
                      seed=seed, topology=case.topology)
    return Case(case.model, case.F, noisy, case.clean, case.noise_model, case.noise_level,
                int(seed), case.topology)


def _coord(p: Param, v: float) -> float:
    return math.log(v) if p.scale == "log" else float(v)


def _value(p: Param, t: float):
    lo, hi = _coord(p, p.low), _coord(p, p.high)
    t = min(max(t, lo), hi)
    v = math.exp(t) if p.scale == "log" else t
    v = min(max(v, p.low), p.high)
    if p.kind == "int":
        v = int(round(v))
        v = min(max(v, math.ceil(p.low)), math.floor(p.high))
    return v


def _grid(p: Param, current) -> list:
    if p.kind == "bool":
        return [not current] if current is not None else [True, False]
    if p.kind == "choice":
        return [c for c in p.choices if c != current]
    lo, hi = _coord(p, p.low), _coord(p, p.high)
    values = []
    for t in np.linspace(lo, hi, GRID_POINTS):
        v = _value(p, float(t))
        if v not in values and v != current:
            values.append(v)
    if p.optional and current is not None:
        values.append(None)
    return values


def _spacing(p: Param) -> float:
    return (_coord(p, p.high) - _coord(p, p.low)) / (GRID_POINTS - 1)


def _key(params: Mapping) -> str:
    return json.dumps(params, sort_keys=True, default=str)


class _Timeout(Exception):
    pass


def tune_steps(
    method: str,
    case,
    *,
    preset: str = "default",
    params: Sequence[str] | None = None,
    budget: int = DEFAULT_BUDGET,
    seed: int = TUNE_SEED,
    max_eval_seconds: float | None = None,
    time_budget: float | None = None,
) -> Generator[Progress, None, TuneResult]:
    """Generator form of :func:`tune`: yields :class:`Progress`, returns :class:`TuneResult`.

    Closing the generator stops the search at the next step of the running method.
    """
    m = get_method(method)
    base = m.resolve(preset)
    space = search_space(m, params)
    budget = int(budget)
    if budget < 1:
        raise MeshError(f"tuning budget must be at least 1 evaluation, got {budget}")
    tcase = tuning_case(case, seed)
    distinct = tcase is not case and (case.seed is None or int(case.seed) != int(seed))
    t_start = time.perf_counter()
    seen: dict[str, float] = {}
    history: list[Trial] = []
    cap = [math.inf if max_eval_seconds is None else float(max_eval_seconds)]

    def evaluate(values: dict) -> Generator[Progress, None, float]:
        k = _key(values)
        if k in seen:
            return seen[k]
        overrides = {p: v for p, v in values.items() if v != base[p]}
        t0 = time.perf_counter()
        note = ""
        done = len(history)
        gen = m.steps(tcase.noisy, tcase.F, preset=preset, topology=tcase.topology, **overrides)
        try:
            while True:
                try:
                    with warnings.catch_warnings(), np.errstate(all="ignore"):
                        warnings.simplefilter("ignore", RuntimeWarning)
                        prog = next(gen)
                except StopIteration as stop:
                    result = stop.value
                    break
                if time.perf_counter() - t0 > cap[0]:
                    raise _Timeout
                yield Progress(min(1.0, (done + prog.fraction) / budget),
                               f"tuning {m.name}: {done}/{budget} evaluations", done)
            value = face_normal_error(tcase.clean, result.U, tcase.F)
            if not math.isfinite(value):
                value, note = math.inf, "non-finite Ef"
        except _Timeout:
            value, note = math.inf, f"abandoned after {cap[0]:.3g} s"
        except Exception as exc:  # a trial at extreme values may break a method: score it
            value, note = math.inf, f"failed: {type(exc).__name__}: {exc}"
        finally:
            gen.close()
        seconds = time.perf_counter() - t0
        seen[k] = value
        history.append(Trial(overrides, value, seconds, note))
        return value

    def out_of_time() -> bool:
        return time_budget is not None and time.perf_counter() - t_start > time_budget

    current = dict(base)
    best = yield from evaluate(current)
    baseline = best
    if max_eval_seconds is None:
        cap[0] = max(20.0 * history[0].seconds, 5.0)
    stopped = "converged"

    def exhausted() -> str | None:
        if len(history) >= budget:
            return "budget"
        if out_of_time():
            return "time"
        return None

    # 1. coarse grid, one coordinate at a time
    for p in space:
        line_best, line_value = best, current[p.name]
        for v in _grid(p, current[p.name]):
            if (why := exhausted()) is not None:
                stopped = why
                break
            f = yield from evaluate({**current, p.name: v})
            if f < line_best:
                line_best, line_value = f, v
        current[p.name], best = line_value, line_best
        if stopped != "converged":
            break

    # 2. local refinement of the numeric parameters
    numeric = [p for p in space if p.kind in ("float", "int")]
    step = {p.name: _spacing(p) / 2 for p in numeric}
    level = 0
    while stopped == "converged" and numeric and level < _REFINE_LEVELS:
        improved = False
        for p in numeric:
            v0 = current[p.name]
            if v0 is None:
                continue
            for sign in (1.0, -1.0):
                if (why := exhausted()) is not None:
                    stopped = why
                    break
                v = _value(p, _coord(p, v0) + sign * step[p.name])
                trial = {**current, p.name: v}
                if v == v0 or _key(trial) in seen:
                    continue
                f = yield from evaluate(trial)
                if f < best:
                    best, current[p.name], improved = f, v, True
                    break
            if stopped != "converged":
                break
        if not improved:
            level += 1
            for name in step:
                step[name] /= 2
    changed = {k: v for k, v in current.items() if v != base.get(k)}
    yield Progress(1.0, f"tuned {m.name}: Ef {baseline:.4g} -> {best:.4g}", len(history))
    return TuneResult(
        method=m.name, preset=preset, params=current, changed=changed, baseline=baseline,
        best=best, evaluations=len(history), budget=budget,
        seconds=time.perf_counter() - t_start, seed=tcase.seed,
        distinct_seed=distinct, stopped=stopped, space=[p.name for p in space], history=history,
    )


def tune(
    method: str,
    case,
    *,
    preset: str = "default",
    params: Sequence[str] | None = None,
    budget: int = DEFAULT_BUDGET,
    seed: int = TUNE_SEED,
    max_eval_seconds: float | None = None,
    time_budget: float | None = None,
    callback: Callable[[Progress], Any] | None = None,
) -> TuneResult:
    """Search a method's parameters for the lowest ``Ef`` on a tuning case.

    Parameters
    ----------
    method : str
        Registered method name.
    case : carpal_denoise.evaluation.pipeline.Case
        The case being studied; it needs a clean mesh.  Its noise is re-drawn with
        ``seed`` (see :func:`tuning_case`), so the result is not fitted to its noise.
    preset : str
        Where the search starts; unsearched parameters keep this preset's values.
    params : sequence of str, optional
        Parameters to search (default: :func:`search_space`).
    budget : int
        Evaluations at most, the preset's own run included.
    seed : int
        Noise seed of the tuning case (default :data:`TUNE_SEED`).
    max_eval_seconds : float, optional
        Abandon an evaluation that runs longer (default: 20 x the preset's run, >= 5 s).
    time_budget : float, optional
        Start no evaluation after this many seconds.
    callback : callable, optional
        Called with every :class:`Progress`.

    Returns
    -------
    TuneResult
        ``params`` to pass as overrides (``evaluate(case, method, preset=preset,
        overrides=result.params)``), ``changed``, ``baseline`` and ``best`` Ef.

    Examples
    --------
    >>> from carpal_denoise.evaluation.pipeline import make_case, evaluate                 # doctest: +SKIP
    >>> case = make_case(V, F, noise=0.5, seed=0)                         # doctest: +SKIP
    >>> t = tune("laplacian", case, budget=30)                           # doctest: +SKIP
    >>> row, res = evaluate(case, "laplacian", overrides=t.params)       # doctest: +SKIP
    """
    gen = tune_steps(method, case, preset=preset, params=params, budget=budget, seed=seed,
                     max_eval_seconds=max_eval_seconds, time_budget=time_budget)
    return drain(gen, callback)
