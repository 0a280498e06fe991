"""The benchmark behind ``carpal-denoise bench``: the paper's Tables 1 and 2, with statistics.

Every mesh x noise level x evaluation seed x method runs through
:func:`carpal_denoise.evaluation.pipeline.evaluate` (so a bench row equals the ``run`` row of the same
input), in this process (``jobs=1``) or on Dask distributed: a local cluster of worker
processes or an existing cluster (:mod:`carpal_denoise.experiments.executor`).  With a CSV,
every row is appended as soon as its run finishes, and ``resume=True`` runs only the rows
that are not in it yet.  Evaluation seeds are ``0 .. N-1``; tuning
(``tune=True``) draws its noise with :data:`carpal_denoise.experiments.tune.TUNE_SEED` instead, and every
method is then reported twice: at its preset and tuned (CSV ``preset`` column
``tuned``; the ``params`` cell shows the values).

A run that raises is kept as a row whose metric cells are empty and whose ``params``
object carries the message under the key ``"_error"``; the summary prints it as failed.

With ``scan=True`` the meshes are real noisy scans: no noise is injected and there is no
ground truth, so only ``Q``, timing and the per-vertex displacement from the input are
reported (labelled as such), one run per method.

Example
-------
>>> cfg = BenchConfig(["bone.ply"], levels=[0.5], seeds=3,
...                   methods=parse_methods("none,ours,laplacian"))    # doctest: +SKIP
>>> result = run_bench(cfg, jobs=2)                                     # doctest: +SKIP
>>> print(summary_markdown(result))                                     # doctest: +SKIP
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from carpal_denoise.evaluation.pipeline import Case, evaluate, make_case
from carpal_denoise.evaluation.stats import mean_sd, paired_best
from carpal_denoise.experiments.executor import ClusterError, RowLog, open_runner, row_key, run_key
from carpal_denoise.experiments.session import MeshRef, MethodSpec, Session
from carpal_denoise.experiments.tune import DEFAULT_BUDGET, TUNE_SEED, TuneResult, search_space, tune
from carpal_denoise.mesh.validate import MeshError
from carpal_denoise.registry import get_method

__all__ = [
    "BenchConfig",
    "BenchResult",
    "Record",
    "run_bench",
    "input_displacement",
    "summary_markdown",
    "summary_latex",
    "config_from_session",
    "session_from_bench",
]


@dataclass
class BenchConfig:
    """What to run.

    Parameters
    ----------
    meshes : sequence of path
        Clean meshes (noisy scans with ``scan=True``).
    levels : sequence of float
        Noise levels (x mean edge length); ignored with ``scan``.
    seeds : int or sequence of int
        Evaluation seeds; an int ``N`` means ``0 .. N-1``.
    methods : sequence of MethodSpec
    noise_model : str
    tune : bool
        Also tune every method with parameters (see :mod:`carpal_denoise.experiments.tune`).
    tune_budget : int
        Evaluations per method, mesh and level.
    tune_seed : int
    scan : bool
        Inputs are real noisy scans without ground truth.
    tuned : sequence of dict
        Tuned values to reuse instead of tuning (from a session): entries with
        ``model``, ``sha256``, ``noise_level``, ``method``, ``preset`` and ``params``.
    """

    meshes: Sequence
    levels: Sequence[float] = (0.5, 0.7)
    seeds: int | Sequence[int] = 3
    methods: Sequence[MethodSpec] = ()
    noise_model: str = "normal"
    tune: bool = False
    tune_budget: int = DEFAULT_BUDGET
    tune_seed: int = TUNE_SEED
    scan: bool = False
    tuned: Sequence[dict] = ()

    @property
    def seed_list(self) -> list[int]:
        if isinstance(self.seeds, int):
            return list(range(self.seeds))
        return [int(s) for s in self.seeds]

    @property
    def level_list(self) -> list[float | None]:
        return [None] if self.scan else [float(x) for x in self.levels]

    def validate(self) -> list[MeshRef]:
        """Check everything cheap before any work starts; return the mesh references."""
        return self._read()[0]

    def _check(self) -> None:
        from carpal_denoise.evaluation.noise import NOISE_MODELS

        if not self.meshes:
            raise MeshError("no mesh given")
        if not self.methods:
            raise MeshError("no method given")
        if self.noise_model not in NOISE_MODELS:
            raise MeshError(f"unknown noise model {self.noise_model!r}")
        for s in self.methods:
            s.resolve()
        if self.scan:
            if self.tune:
                raise MeshError("--tune needs ground truth: it cannot be used on real scans (--scan)")
        else:
            if not self.levels:
                raise MeshError("no noise level given")
            for lvl in self.levels:
                if not (math.isfinite(lvl) and lvl >= 0):
                    raise MeshError(f"noise level must be a finite number >= 0, got {lvl}")
            seeds = self.seed_list
            if not seeds:
                raise MeshError("at least one seed is needed")
            if self.tune and self.tune_seed in seeds:
                raise MeshError(f"the tuning seed {self.tune_seed} is one of the evaluation seeds")
        if self.tune and self.tune_budget < 1:
            raise MeshError("the tuning budget must be at least 1 evaluation")

    def _read(self) -> tuple[list[MeshRef], list[tuple[np.ndarray, np.ndarray]]]:
        """:meth:`validate`, keeping the meshes read: the only read of each file."""
        from carpal_denoise.mesh.io import read_mesh

        self._check()
        refs, arrays = [], []
        for path in self.meshes:
            arrays.append(read_mesh(path))  # a bad file fails here, before any worker starts
            refs.append(MeshRef.of(path))
        names = [r.model for r in refs]
        for name in names:
            if names.count(name) > 1:
                raise MeshError(f"two meshes are named {name!r}: rows are told apart by the file "
                                "name, so rename one")
        return refs, arrays


@dataclass
class Record:
    """One finished run: its CSV row and what the CSV has no column for."""

    row: dict
    error: str | None = None
    displacement: dict | None = None  # scans: mean/max displacement from the input


@dataclass
class BenchResult:
    """Rows in a fixed order (mesh, level, seed, method), tuning results, failures."""

    config: BenchConfig
    records: list[Record]
    tuned: list[dict] = field(default_factory=list)  # {"model","sha256","noise_level",...}
    seconds: float = 0.0
    resumed: int = 0  # rows taken from the CSV of an earlier, interrupted run

    @property
    def rows(self) -> list[dict]:
        return [r.row for r in self.records]

    @property
    def failures(self) -> list[Record]:
        return [r for r in self.records if r.error is not None]


# ---------------------------------------------------------------- workers
@dataclass(frozen=True)
class MeshData:
    """A clean mesh (or scan) as the workers receive it: read once by the client and sent
    to the workers once, so no worker needs the file or a shared filesystem."""

    model: str
    sha256: str
    V: np.ndarray
    F: np.ndarray


_CASES: dict[tuple, Case] = {}  # per process: the last two cases built (runs come seed-major)


def _case(mesh: MeshData, level: float | None, noise_model: str, seed: int | None) -> Case:
    key = (mesh.sha256, mesh.model, level, noise_model, seed)
    case = _CASES.get(key)
    if case is None:
        while len(_CASES) >= 2:
            _CASES.pop(next(iter(_CASES)))
        case = make_case(mesh.V, mesh.F, model=mesh.model, noise=level, noise_model=noise_model,
                         seed=0 if seed is None else seed)
        _CASES[key] = case
    return case


def input_displacement(case: Case, U: np.ndarray) -> dict:
    """Per-vertex displacement of a result from its *input* (no ground truth needed).

    Returns
    -------
    dict
        ``mean`` and ``max`` of ``|u_i - v_i|`` divided by the input's bounding-box
        diagonal, and ``per_vertex`` (absolute, ``(n,)``).
    """
    d = np.linalg.norm(np.asarray(U) - case.noisy, axis=1)
    diag = float(np.linalg.norm(case.noisy.max(axis=0) - case.noisy.min(axis=0))) or 1.0
    return {"mean": float(d.mean() / diag), "max": float(d.max() / diag), "per_vertex": d}


def _failure_row(case: Case, spec: MethodSpec, message: str, seconds: float) -> dict:
    try:
        params = spec.resolve()
    except MeshError:
        params = dict(spec.params)
    params["_error"] = message
    nan = float("nan")
    return {
        "model": case.model, "vertices": len(case.noisy), "faces": len(case.F),
        "noise_model": case.noise_model or "",
        "noise_level": "" if case.noise_level is None else case.noise_level,
        "seed": "" if case.seed is None else case.seed,
        "method": spec.name, "preset": spec.row_preset,
        "params": json.dumps(params, sort_keys=True, default=str),
        "Eo_deg": nan, "Ef": nan, "Q": nan, "mean_dist": nan, "hausdorff": nan,
        "volume_change": nan, "flipped": "", "seconds": seconds, "iterations": 0,
    }


_WARM: set[str] = set()
# a regular octahedron: the smallest closed mesh every method accepts
_OCTA_V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
_OCTA_F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4],
                    [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]], np.int64)


def _warm_up(name: str) -> None:
    """Run a method once per process on an octahedron, untimed.

    Methods import heavy modules (open3d) on first use; without this the first timed
    run in each worker would include that import in its seconds (Table 2).
    """
    if name in _WARM:
        return
    _WARM.add(name)
    try:
        get_method(name).warm_up()
    except Exception:  # a warm-up failure is not a result; the real run reports it
        pass


def _job_case(job: dict, mesh: MeshData) -> Case:
    if job["scan"]:
        case = _case(mesh, None, job["noise_model"], None)
        return Case(case.model, case.F, case.noisy, None, None, None, None, case.topology)
    return _case(mesh, job["level"], job["noise_model"], job["seed"])


def _eval_job(job: dict, mesh: MeshData) -> Record:
    """Worker: one method on one case; exceptions of the method become a failure row."""
    _warm_up(job["name"])
    case = _job_case(job, mesh)
    spec = MethodSpec(job["name"], job["preset"], job["params"], job["label"])
    if job.get("error"):
        return Record(_failure_row(case, spec, job["error"], 0.0), job["error"])
    t0 = time.perf_counter()
    try:
        row, result = evaluate(case, spec.name, preset=spec.preset, overrides=spec.params)
    except Exception as exc:  # a failing method is reported, not fatal
        msg = f"{type(exc).__name__}: {exc}"
        return Record(_failure_row(case, spec, msg, time.perf_counter() - t0), msg)
    row["preset"] = spec.row_preset
    disp = None
    if job["scan"]:
        d = input_displacement(case, result.U)
        disp = {"mean": d["mean"], "max": d["max"]}
    return Record(row, None, disp)


def _tune_job(job: dict, mesh: MeshData) -> dict:
    """Worker: tune one method on one (mesh, level); the result as JSON or an error."""
    case = _case(mesh, job["level"], job["noise_model"], 0)
    try:
        res = tune(job["name"], case, preset=job["preset"], budget=job["budget"],
                   seed=job["tune_seed"])
    except Exception as exc:
        return {"error": f"tuning failed: {type(exc).__name__}: {exc}"}
    return {"result": res.to_json()}


# ------------------------------------------------------------------- run
def _tuned_key(model: str, sha: str, level: float | None, spec: MethodSpec) -> tuple:
    return (model, sha, None if level is None else float(level), spec.name, spec.preset)


def _tuned_label(spec: MethodSpec) -> str:
    return "tuned" if spec.preset == "default" else f"{spec.preset}+tuned"


def _row_error(row: dict) -> str | None:
    try:
        params = json.loads(row["params"])
    except (TypeError, ValueError):
        return None
    return params.get("_error") if isinstance(params, dict) else None


class _Order:
    """The fixed row order (mesh, level, method, tuned, seed); rows of other benchmarks
    (from a resumed CSV) follow in file order."""

    def __init__(self, refs, levels, seeds, methods):
        self.mesh = {r.model: i for i, r in enumerate(refs)}
        self.level = {lvl: i for i, lvl in enumerate(levels)}
        self.seed = {s: i for i, s in enumerate(seeds)}
        self.spec = {}
        for i, s in enumerate(methods):
            self.spec.setdefault((s.name, s.row_preset), (i, 0))
            self.spec.setdefault((s.name, _tuned_label(s)), (i, 1))

    def __call__(self, rec: Record) -> tuple:
        r, far = rec.row, 1 << 30
        level = None if r["noise_level"] == "" else float(r["noise_level"])
        si, tuned = self.spec.get((r["method"], r["preset"]), (far, 0))
        return (self.mesh.get(r["model"], far), self.level.get(level, far), si, tuned,
                self.seed.get(None if r["seed"] == "" else r["seed"], far))


def run_bench(
    config: BenchConfig,
    *,
    jobs: int | None = 1,
    scheduler: str | None = None,
    scheduler_file: str | None = None,
    csv: str | os.PathLike | None = None,
    resume: bool = False,
    protect: Sequence = (),
    progress: bool | None = None,
    log: Callable[[str], None] | None = None,
) -> BenchResult:
    """Run a benchmark.

    Parameters
    ----------
    config : BenchConfig
    jobs : int, optional
        ``1`` runs everything in this process; more starts a Dask ``LocalCluster`` of
        ``jobs`` single-threaded worker processes (``None``: one per CPU).
    scheduler, scheduler_file : str, optional
        Run on an existing Dask cluster instead: the scheduler's address
        (``tcp://HOST:PORT``) or the file ``dask scheduler --scheduler-file`` wrote.
    csv : path, optional
        Append every row to this CSV as soon as its run finishes (see
        :class:`carpal_denoise.experiments.executor.RowLog`); at the end it is rewritten
        in the fixed row order.
    resume : bool
        Keep the rows already in ``csv`` and run only the missing ones.
    protect : sequence of path
        Files the CSV must not overwrite (the inputs).
    progress : bool, optional
        tqdm bar on stderr; ``None``: only when stderr is a terminal.
    log : callable, optional
        Receives one-line notes (cluster, tuning results, failures).

    Returns
    -------
    BenchResult
        Every row of the CSV (resumed ones included), in the fixed order.

    Raises
    ------
    ClusterError
        The Dask scheduler cannot be reached or was lost; the rows finished so far are
        in ``csv``.
    """
    t_start = time.perf_counter()
    refs, arrays = config._read()
    if resume and csv is None:
        raise MeshError("--resume needs --csv (the rows to resume from)")
    if resume and config.scan:
        raise MeshError("--resume does not work with --scan: the displacement from the input "
                        "is not in the CSV")
    levels, seeds = config.level_list, ([None] if config.scan else config.seed_list)
    jobs = (os.cpu_count() or 1) if jobs is None else max(1, int(jobs))
    say = log or (lambda _msg: None)
    nmodel = "" if config.scan else config.noise_model
    meshes = [MeshData(ref.model, ref.sha256, V, F) for ref, (V, F) in zip(refs, arrays, strict=True)]
    reuse = {}
    for t in config.tuned:
        key = (t["model"], t["sha256"], None if t.get("noise_level") is None
               else float(t["noise_level"]), t["method"], t.get("preset", "default"))
        reuse[key] = t

    rowlog = None
    previous: list[Record] = []
    done: set[tuple] = set()
    done_tuned: dict[tuple, list[dict]] = {}  # (sha, noise, level, method, label) -> rows
    if csv is not None:
        rowlog = RowLog(csv, {r.model: {"sha256": r.sha256, "path": r.path} for r in refs},
                        resume=resume, protect=protect)
        if rowlog.dropped_partial:
            say(f"{csv}: dropped a partial last line (cut by an interruption)")
        for row in rowlog.previous:
            sha = rowlog.sha256_of(row["model"])
            previous.append(Record(row, _row_error(row)))
            done.add(row_key(row, sha))
            lvl = None if row["noise_level"] == "" else float(row["noise_level"])
            done_tuned.setdefault((sha, row["noise_model"], lvl, row["method"], row["preset"]),
                                  []).append(row)
        if previous:
            say(f"{csv}: {len(previous)} rows already there; their runs are skipped")
    base = {"noise_model": config.noise_model, "scan": config.scan}

    def eval_job(level, seed, spec, error=None):
        return {**base, "level": level, "seed": seed, "name": spec.name, "preset": spec.preset,
                "params": dict(spec.params), "label": spec.label, "error": error}

    def todo(mi, level, spec, params=None) -> list:
        """Seeds of (mesh, level, spec) whose run is not in the CSV yet."""
        if params is None:  # tuned rows: their values are found by tuning, not given
            rows = done_tuned.get((refs[mi].sha256, nmodel, level, spec.name, spec.row_preset), [])
            have = {None if r["seed"] == "" else r["seed"] for r in rows}
            return [s for s in seeds if s not in have]
        return [s for s in seeds if run_key(refs[mi].sha256, nmodel, level, s, spec.name,
                                            spec.row_preset, params) not in done]

    tune_jobs, eval_jobs = [], []  # (context, job)
    tuned_out: list[dict] = []
    for mi, ref in enumerate(refs):
        for level in levels:
            for spec in config.methods:
                for seed in todo(mi, level, spec, spec.resolve()):
                    eval_jobs.append((mi, eval_job(level, seed, spec)))
                if not config.tune or not search_space(get_method(spec.name)):
                    continue
                key = _tuned_key(ref.model, ref.sha256, level, spec)
                label = _tuned_label(spec)
                missing = todo(mi, level, MethodSpec(spec.name, spec.preset, {}, label))
                from_csv = [r for r in done_tuned.get((ref.sha256, nmodel, level, spec.name, label), [])
                            if _row_error(r) is None]
                if key in reuse or from_csv:
                    if key in reuse:
                        t = dict(reuse[key], reused=True)
                        say(f"{ref.model} noise {level}: {spec.name} uses the session's tuned values")
                    else:
                        params = {k: v for k, v in json.loads(from_csv[0]["params"]).items()}
                        t = {"model": ref.model, "sha256": ref.sha256, "noise_level": level,
                             "method": spec.name, "preset": spec.preset, "params": params,
                             "reused": True, "source": str(csv)}
                        say(f"{ref.model} noise {level}: {spec.name} uses the tuned values in {csv}")
                    tuned_out.append(t)
                    tspec = MethodSpec(spec.name, spec.preset, dict(t["params"]), label)
                    for seed in missing:
                        eval_jobs.append((mi, eval_job(level, seed, tspec)))
                elif missing:
                    tune_jobs.append(((mi, level, spec, missing),
                                      {**base, "level": level, "name": spec.name, "preset": spec.preset,
                                       "budget": config.tune_budget, "tune_seed": config.tune_seed}))
    # submitted case by case (every method on one noisy mesh, then the next seed), so a
    # worker builds each case once and holds few of them
    level_ix, seed_ix = {lvl: i for i, lvl in enumerate(levels)}, {s: i for i, s in enumerate(seeds)}
    eval_jobs.sort(key=lambda e: (e[0], level_ix[e[1]["level"]], seed_ix[e[1]["seed"]]))
    total = sum(1 + len(ctx[3]) for ctx, _ in tune_jobs) + len(eval_jobs)
    bar = None
    records: list[Record] = []
    failed = 0

    def finished(rec: Record) -> None:
        nonlocal failed
        records.append(rec)
        if rowlog is not None:
            rowlog.append(rec.row)
        if rec.error:
            failed += 1
            r = rec.row
            say(f"failed: {r['model']} noise {r['noise_level']} seed {r['seed']} "
                f"{r['method']}/{r['preset']}: {rec.error}")

    def tuned(mi, level, spec, out: dict) -> tuple[MethodSpec, str | None]:
        ref = refs[mi]
        if "error" in out:
            err = out["error"]
            say(f"{ref.model} noise {level}: {spec.name}: {err}")
            tuned_out.append({"model": ref.model, "sha256": ref.sha256, "noise_level": level,
                              "method": spec.name, "preset": spec.preset, "params": {}, "error": err})
            return MethodSpec(spec.name, spec.preset, {}, _tuned_label(spec)), err
        res = TuneResult.from_json(out["result"])
        say(f"{ref.model} noise {level}: {res.describe()}")
        tuned_out.append({"model": ref.model, "sha256": ref.sha256, "noise_level": level,
                          "method": spec.name, "preset": spec.preset, "params": res.params,
                          "changed": res.changed, "tuning_Ef": [res.baseline, res.best],
                          "evaluations": res.evaluations, "budget": res.budget,
                          "stopped": res.stopped, "seed": res.seed, "seconds": res.seconds})
        return res.spec(), None

    runner = None
    try:
        if total:
            runner = open_runner(jobs=jobs, scheduler=scheduler, scheduler_file=scheduler_file)
            if runner.address is not None:
                say(f"Dask scheduler {runner.address} with {runner.workers} workers")
            if runner.dashboard:
                say(f"Dask dashboard: {runner.dashboard}")
        if total and (progress or (progress is None and sys.stderr.isatty())):
            from tqdm import tqdm

            bar = tqdm(total=total, desc="bench", unit="run", file=sys.stderr, leave=False)
            bar.set_postfix_str("0 failed", refresh=False)
        handles: dict[int, object] = {}
        futures: dict = {}

        def submit(fn, job, mi, what) -> None:
            if mi not in handles:
                handles[mi] = runner.put(meshes[mi])  # once per mesh
            fut = runner.submit(fn, job, handles[mi])
            futures[fut] = what
            runner.add(fut)

        for ctx, job in tune_jobs:
            submit(_tune_job, job, ctx[0], ("tune", ctx, job))
        for mi, job in eval_jobs:
            submit(_eval_job, job, mi, ("eval", mi, job))
        for fut in runner.completed() if futures else ():
            kind, ctx, job = futures.pop(fut)
            try:
                out = fut.result()
            except Exception as exc:
                if runner.lost(exc):
                    where = "" if rowlog is None else f"; {rowlog.written} new rows are in {csv}"
                    raise ClusterError(f"lost the Dask scheduler at {runner.address}{where}") from None
                msg = runner.failure(exc)
                if kind == "eval":
                    m = meshes[ctx]
                    stub = Case(m.model, m.F, m.V, None, None if config.scan else config.noise_model,
                                job["level"], job["seed"], None)
                    spec = MethodSpec(job["name"], job["preset"], job["params"], job["label"])
                    out = Record(_failure_row(stub, spec, msg, 0.0), msg)
                else:
                    out = {"error": f"tuning failed: {msg}"}
            if bar is not None:
                bar.update(1)
            if kind == "eval":
                finished(out)
            else:
                mi, level, spec, missing = ctx
                tspec, err = tuned(mi, level, spec, out)
                for seed in missing:
                    submit(_eval_job, eval_job(level, seed, tspec, error=err), mi,
                           ("eval", mi, eval_job(level, seed, tspec, error=err)))
            if bar is not None:
                bar.set_postfix_str(f"{failed} failed", refresh=False)
            if not futures:
                break
    except BaseException:
        if runner is not None:
            runner.cancel()
        raise
    finally:
        if bar is not None:
            bar.close()
        if runner is not None:
            runner.close()
        if rowlog is not None:
            rowlog.close()
    ordered = sorted(previous + records, key=_Order(refs, levels, seeds, config.methods))
    if rowlog is not None:
        rowlog.finish([r.row for r in ordered])
    tuned_out.sort(key=lambda t: (t["model"], t["noise_level"] or 0.0, t["method"], t["preset"]))
    return BenchResult(config, ordered, tuned_out, time.perf_counter() - t_start, resumed=len(previous))


# ------------------------------------------------------------- sessions
def config_from_session(session: Session) -> BenchConfig:
    """The benchmark a session describes (meshes must be clean unless no levels are given)."""
    if any(m.clean_path for m in session.meshes):
        raise MeshError("bench sessions take clean meshes; this one has a noisy input with a "
                        "clean reference (use run --session)")
    tune_cfg = session.tune or {}
    return BenchConfig(
        meshes=[m.path for m in session.meshes],
        levels=list(session.noise_levels),
        seeds=list(session.seeds),
        methods=[s for s in session.methods if s.label is None],
        noise_model=session.noise_model,
        tune=bool(session.tune),
        tune_budget=int(tune_cfg.get("budget", DEFAULT_BUDGET)),
        tune_seed=int(tune_cfg.get("seed", TUNE_SEED)),
        scan=not session.noise_levels,
        tuned=list(session.tuned),
    )


def session_from_bench(result: BenchResult) -> Session:
    """A session that reproduces ``result`` (tuned values included, so no re-tuning)."""
    cfg = result.config
    return Session(
        meshes=[MeshRef.of(p) for p in cfg.meshes],
        noise_model=cfg.noise_model,
        noise_levels=[] if cfg.scan else [float(x) for x in cfg.levels],
        seeds=[] if cfg.scan else cfg.seed_list,
        methods=list(cfg.methods),
        tune={"budget": cfg.tune_budget, "seed": cfg.tune_seed} if cfg.tune else None,
        tuned=[{k: t[k] for k in ("model", "sha256", "noise_level", "method", "preset", "params")}
               for t in result.tuned if not t.get("error")],
        results=result.rows,
    )


# -------------------------------------------------------------- summary
def _stats(values: Iterable) -> tuple[float, float, int]:
    return mean_sd(values)


def _groups(records: Sequence[Record]) -> list[tuple[tuple, list[tuple[tuple, list[Record]]]]]:
    """[(model, vertices, faces, noise_model, level), [((method, preset), records)]] in order."""
    out: dict[tuple, dict[tuple, list[Record]]] = {}
    for rec in records:
        r = rec.row
        g = (r["model"], r["vertices"], r["faces"], r["noise_model"], r["noise_level"])
        out.setdefault(g, {}).setdefault((r["method"], r["preset"]), []).append(rec)
    return [(g, list(ms.items())) for g, ms in out.items()]


_FMT = {"Eo_deg": "{:.2f}", "Ef": "{:.4f}", "Q": "{:.4f}", "disp_mean": "{:.3e}",
        "disp_max": "{:.3e}", "sec_iter": "{:.3g}", "seconds": "{:.3g}"}


@dataclass
class _Cell:
    mean: float
    sd: float
    n: int
    total: int
    best: bool = False

    def text(self, fmt: str, pm: str) -> str:
        if self.n == 0:
            return "failed"
        s = fmt.format(self.mean)
        if math.isfinite(self.sd):
            s += f" {pm} " + fmt.format(self.sd)
        if self.n < self.total:
            s += f" ({self.n}/{self.total} ok)"
        return s


def _table1(records: Sequence[Record], scan: bool) -> list[dict]:
    """Per group: columns, header, rows of cells, failure notes."""
    tables = []
    for (model, nv, nf, nmodel, level), methods in _groups(records):
        cols = ("Q", "disp_mean", "disp_max") if scan else ("Eo_deg", "Ef", "Q")
        rows, notes = [], []
        for (method, preset), recs in methods:
            cells = {}
            for c in cols:
                if c.startswith("disp_"):
                    vals = [r.displacement[c[5:]] for r in recs if r.displacement]
                else:
                    vals = [r.row[c] for r in recs]
                mean, sd, n = _stats(vals)
                cells[c] = _Cell(mean, sd, n, len(recs))
            rows.append({"method": method, "preset": preset, "cells": cells, "n": len(recs)})
            errors = sorted({r.error for r in recs if r.error})
            for e in errors:
                k = sum(1 for r in recs if r.error == e)
                notes.append(f"{method}/{preset} failed on {k}/{len(recs)} runs: {e}")
        verdicts = {}
        for c in cols:
            if c.startswith("disp_"):
                continue  # moving the input less is not better or worse: not ranked
            # per contender, its value on each noise draw (a scan has one run, no draws)
            per = {i: {("scan" if r.row["seed"] == "" else r.row["seed"]): r.row[c]
                       for r in methods[i][1]}
                   for i, row in enumerate(rows) if row["method"] != "none" and row["cells"][c].n}
            v = paired_best(per)
            verdicts[c] = v
            # a scan's Q is exact (no noise draw to be lucky with); with noise, only a
            # lead larger than the paired spread over seeds is marked
            if v.decided or (scan and v.single):
                rows[v.best]["cells"][c].best = True
        seeds = sorted({r.row["seed"] for _, rs in methods for r in rs if r.row["seed"] != ""})
        tables.append({"model": model, "vertices": nv, "faces": nf, "noise_model": nmodel,
                       "level": level, "scan": scan, "cols": cols, "rows": rows, "notes": notes,
                       "seeds": seeds, "verdicts": verdicts})
    return tables


_HEAD = {"Eo_deg": "Eo (deg)", "Ef": "Ef", "Q": "Q",
         "disp_mean": "mean displacement from input / diag",
         "disp_max": "max displacement from input / diag"}


def _caption(t: dict) -> str:
    head = f"{t['model']} ({t['vertices']:,} V / {t['faces']:,} F)"
    if t["scan"]:
        return head + " — real scan, no ground truth: Q and displacement from the input only"
    seeds = t["seeds"]
    srange = f"seeds {seeds[0]}–{seeds[-1]}" if len(seeds) > 1 else f"seed {seeds[0]}" if seeds else ""
    if len(seeds) > 1:
        rule = ("bold: best mean only where its lead over the runner-up exceeds the paired "
                "spread (sd over seeds of their per-seed difference)")
    else:
        rule = "one seed: no spread to judge a lead by, so no best is marked"
    return (f"{head} — {t['noise_model']} noise {t['level']} — mean ± sd over {len(seeds)} "
            f"{srange}; {rule}")


def _verdict_notes(t: dict) -> list[str]:
    """One line per ranked column: who leads whom, by how much, against which spread."""
    out = []
    for c, v in t["verdicts"].items():
        if v.best is None or v.runner_up is None:
            continue
        best, runner = t["rows"][v.best], t["rows"][v.runner_up]
        who = f"{best['method']}/{best['preset']} over {runner['method']}/{runner['preset']}"
        if t["scan"]:
            out.append(f"{_HEAD[c]}: {who} by {v.lead:.3g} (one run each, no noise draws)")
        elif v.n < 2:
            out.append(f"{_HEAD[c]}: {who} by {v.lead:.3g} on a single draw — not marked")
        else:
            mark = "marked" if v.decided else "not marked"
            rel = ">" if v.decided else "≤"
            out.append(f"{_HEAD[c]}: {who}, lead {v.lead:.3g} {rel} paired spread {v.spread:.3g} "
                       f"over {v.n} seeds — {mark}")
    return out


def _table2(records: Sequence[Record]) -> list[dict]:
    per: dict[tuple, dict[tuple, list[dict]]] = {}
    for rec in records:
        r = rec.row
        if rec.error:
            continue
        per.setdefault((r["model"], r["vertices"], r["faces"]), {}).setdefault(
            (r["method"], r["preset"]), []).append(r)
    out = []
    for (model, nv, nf), methods in per.items():
        rows = []
        for (method, preset), rs in methods.items():
            its = [int(r["iterations"]) for r in rs]
            spi = [r["seconds"] / r["iterations"] for r in rs if int(r["iterations"]) > 0]
            secs = [r["seconds"] for r in rs]
            rows.append({"method": method, "preset": preset, "sec_iter": _stats(spi),
                         "sec_iter_median": float(np.median(spi)) if spi else math.nan,
                         "iterations": (min(its), max(its)), "seconds": _stats(secs),
                         "seconds_median": float(np.median(secs)), "n": len(rs)})
        out.append({"model": model, "vertices": nv, "faces": nf, "rows": rows})
    return out


def _pm_text(stats: tuple, fmt: str, pm: str) -> str:
    mean, sd, n = stats
    if n == 0:
        return "–"
    s = fmt.format(mean)
    return s + (f" {pm} " + fmt.format(sd) if math.isfinite(sd) else "")


def _params_text(params: dict) -> str:
    def f(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return "auto" if v is None else str(v)

    return ", ".join(f"{k}={f(v)}" for k, v in sorted(params.items())) or "(preset kept)"


def summary_markdown(result: BenchResult) -> str:
    """Tables 1 and 2 (and the tuned values) as Markdown.

    A best mean is bold only when its lead beats the paired spread over seeds
    (:func:`carpal_denoise.evaluation.stats.paired_best`).
    """
    lines = ["## Table 1 — denoising quality", ""]
    if result.config.scan:
        lines.append("Real scans: there is no clean mesh, so no error against ground truth is "
                     "reported. Q: Eq. 22 (ideal 0.577, lower is better); displacement: how far "
                     "each method moved the input's vertices, divided by the input's "
                     "bounding-box diagonal (a measure of change, not of error, so not ranked). "
                     "**Bold**: lowest mean Q (the `none` row is not ranked).")
    else:
        lines.append("Lower is better in every column. **Bold** marks the best mean of a column "
                     "only when it is not luck: its lead over the runner-up (mean over seeds of "
                     "the per-seed difference, same noise draw for both) must exceed the paired "
                     "spread (the sd over seeds of that difference); otherwise no cell of the "
                     "column is bold (see the line under each table). The `none` row, the input "
                     "itself, is not ranked. Eo: mean face-normal angle to the clean mesh in "
                     "degrees; Ef: Eq. 21; Q: Eq. 22 (ideal 0.577).")
    lines.append("")
    for t in _table1(result.records, result.config.scan):
        lines.append(f"**{_caption(t)}**")
        lines.append("")
        lines.append("| method | preset | " + " | ".join(_HEAD[c] for c in t["cols"]) + " |")
        lines.append("|---|---|" + "---:|" * len(t["cols"]))
        for r in t["rows"]:
            cells = []
            for c in t["cols"]:
                cell = r["cells"][c]
                txt = cell.text(_FMT[c], "±")
                cells.append(f"**{txt}**" if cell.best else txt)
            lines.append(f"| {r['method']} | {r['preset']} | " + " | ".join(cells) + " |")
        for n in t["notes"]:
            lines.append(f"\n- {n}")
        verdicts = _verdict_notes(t)
        if verdicts:
            lines.append("")
            lines.append("Best: " + "; ".join(verdicts) + ".")
        lines.append("")
    lines += ["## Table 2 — run time", ""]
    lines.append("Seconds of the method alone per iteration (its own notion: outer iterations "
                 "for `ours`, passes or rounds for the baselines): median and mean ± sd over all "
                 "runs of the model (levels x seeds). Wall times, measured while other runs "
                 "shared the CPU: use `--jobs 1` on an idle machine for timing.")
    lines.append("")
    for t in _table2(result.records):
        lines.append(f"**{t['model']} ({t['vertices']:,} V / {t['faces']:,} F)**")
        lines.append("")
        lines.append("| method | preset | s / iteration (median) | s / iteration (mean ± sd) | "
                     "iterations | s / run (median) | runs |")
        lines.append("|---|---|---:|---:|---:|---:|---:|")
        for r in t["rows"]:
            lo, hi = r["iterations"]
            its = f"{lo}" if lo == hi else f"{lo}–{hi}"
            med = "–" if math.isnan(r["sec_iter_median"]) else _FMT["sec_iter"].format(r["sec_iter_median"])
            lines.append(f"| {r['method']} | {r['preset']} | {med} | "
                         f"{_pm_text(r['sec_iter'], _FMT['sec_iter'], '±')} | {its} | "
                         f"{_FMT['seconds'].format(r['seconds_median'])} | {r['n']} |")
        lines.append("")
    if result.tuned:
        cfg = result.config
        lines += ["## Tuned parameters", ""]
        lines.append(f"Searched on noise seed {cfg.tune_seed} (evaluation seeds "
                     f"{', '.join(map(str, cfg.seed_list))}), objective Ef, at most "
                     f"{cfg.tune_budget} evaluations per method, mesh and level.")
        lines.append("")
        lines.append("| model | noise | method | from preset | changed values | Ef on tuning seed | "
                     "evaluations |")
        lines.append("|---|---:|---|---|---|---|---|")
        for t in result.tuned:
            if t.get("error"):
                lines.append(f"| {t['model']} | {t['noise_level']} | {t['method']} | {t['preset']} | "
                             f"{t['error']} | – | – |")
                continue
            if t.get("reused"):
                changed = _params_text(t["params"])
                lines.append(f"| {t['model']} | {t['noise_level']} | {t['method']} | {t['preset']} | "
                             f"{changed} (from session) | – | – |")
                continue
            b, a = t["tuning_Ef"]
            lines.append(f"| {t['model']} | {t['noise_level']} | {t['method']} | {t['preset']} | "
                         f"{_params_text(t['changed'])} | {b:.4f} → {a:.4f} | "
                         f"{t['evaluations']}/{t['budget']} ({t['stopped']}) |")
        lines.append("")
    return "\n".join(lines)


def _tex(s: str) -> str:
    s = s.replace("\\", "\0")
    for a, b in (("_", r"\_"), ("%", r"\%"), ("&", r"\&"), ("#", r"\#"), ("{", r"\{"),
                 ("}", r"\}"), ("–", "--"), ("—", "---"), ("±", r"$\pm$")):
        s = s.replace(a, b)
    return s.replace("\0", r"\textbackslash{}")


def summary_latex(result: BenchResult) -> str:
    """Tables 1 and 2 as LaTeX (booktabs); bold as in :func:`summary_markdown`, caption says so."""
    out = ["% carpal-denoise bench: Table 1 (quality) and Table 2 (run time); needs booktabs", ""]
    for t in _table1(result.records, result.config.scan):
        cols = t["cols"]
        out.append(r"\begin{table}[ht]\centering")
        out.append(r"\caption{" + _tex(_caption(t)) + "}")
        out.append(r"\begin{tabular}{ll" + "r" * len(cols) + "}")
        out.append(r"\toprule")
        heads = {"Eo_deg": r"$E_o$ (deg)", "Ef": r"$E_f$", "Q": r"$Q$",
                 "disp_mean": "mean disp./diag", "disp_max": "max disp./diag"}
        out.append("Method & Preset & " + " & ".join(heads[c] for c in cols) + r" \\")
        out.append(r"\midrule")
        for r in t["rows"]:
            cells = []
            for c in cols:
                cell = r["cells"][c]
                txt = cell.text(_FMT[c], r"$\pm$")
                cells.append(r"\textbf{" + txt + "}" if cell.best else txt)
            out.append(f"{_tex(r['method'])} & {_tex(r['preset'])} & " + " & ".join(cells) + r" \\")
        out.append(r"\bottomrule")
        out.append(r"\end{tabular}")
        for n in t["notes"]:
            out.append("% " + n.replace("\n", " "))
        for n in _verdict_notes(t):
            out.append("% best: " + n)
        out.append(r"\end{table}")
        out.append("")
    out.append(r"\begin{table}[ht]\centering")
    out.append(r"\caption{Seconds per iteration (median; mean $\pm$ sd over runs) and iteration counts.}")
    out.append(r"\begin{tabular}{lrrllrrr}")
    out.append(r"\toprule")
    out.append(r"Model & $|V|$ & $|F|$ & Method & Preset & s/it. (median) & s/it. (mean $\pm$ sd) & "
               r"iterations \\")
    out.append(r"\midrule")
    for t in _table2(result.records):
        for r in t["rows"]:
            lo, hi = r["iterations"]
            its = f"{lo}" if lo == hi else f"{lo}--{hi}"
            spi = _pm_text(r["sec_iter"], _FMT["sec_iter"], r"$\pm$")
            med = "--" if math.isnan(r["sec_iter_median"]) else _FMT["sec_iter"].format(r["sec_iter_median"])
            out.append(f"{_tex(t['model'])} & {t['vertices']} & {t['faces']} & {_tex(r['method'])} & "
                       f"{_tex(r['preset'])} & {med} & {spi} & {its} " + r"\\")
    out.append(r"\bottomrule")
    out.append(r"\end{tabular}")
    out.append(r"\end{table}")
    return "\n".join(out) + "\n"

