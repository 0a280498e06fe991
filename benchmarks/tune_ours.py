"""Search the settings of method ``ours`` on the CT bones; evaluate the winner.

Usage::

    python benchmarks/tune_ours.py search [--out benchmarks/out/tune_search.csv]
    python benchmarks/tune_ours.py stage2 [--followups] [--extra "{...}" ...]
    python benchmarks/tune_ours.py eval   [--out benchmarks/out/tune_eval.csv] [--bones-only]
    python benchmarks/tune_ours.py diagnose

``search`` runs a grid of settings on the CT bones (scaphoid, lunate, capitate,
pisiform of ``ControlSample1_R``) at noise 0.5 and 0.7 (``model='normal'``) with the
**tuning seed 100** only, and prints the settings ranked by the mean face-normal error
``Eo`` over the 8 (bone, level) cases.  ``stage2`` runs, on the same seed, the
variations around the stage-1 winner listed in :func:`stage2_space` (and, with
``--followups``, the settings in :data:`FOLLOWUPS` that were run after it).  ``eval``
runs a few named settings (the ``paper`` and ``default`` presets and the runners-up) on
the **evaluation seeds 0, 1, 2**, on the bones and on the CAD models, and prints
per-bone tables.  The results behind ``docs/ours-default.md`` come from these commands.  ``diagnose`` asks how
far this family of settings can go at all: for each (bone, level) on the tuning seed it
picks the best of 45 strengths with the clean mesh in hand (an oracle no method has), and
it runs ``default`` on the clean bones (the error that is pure smoothing bias).
"""

from __future__ import annotations

import argparse
import csv
import itertools
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data"
BONES = ["Scaphoid", "Lunate", "Capitate", "Pisiform"]
CAD = ["fandisk.obj", "block.obj", "sharp_sphere.off", "bumpy.off", "rocker-arm.obj",
       "partLp.obj"]
LEVELS = (0.5, 0.7)
TUNE_SEED = 100
EVAL_SEEDS = (0, 1, 2)


def load(path):
    from carpal_denoise import Topology
    from carpal_denoise.mesh.io import read_mesh
    from carpal_denoise.method.algorithm import OursSolver

    V, F = read_mesh(path)
    topo = Topology(F, len(V))
    return V, F, topo, OursSolver(topology=topo)


def score(case, params) -> tuple[float, float]:
    from carpal_denoise import compute_metrics
    from carpal_denoise.method.algorithm import OURS

    V, F, topo, solver, N = case
    values = OURS.resolve("paper", params)
    t = time.perf_counter()
    U, _ = solver.run(N, **values)
    return compute_metrics(V, U, F, topology=topo).Eo_deg, time.perf_counter() - t


def cases(paths, seeds):
    from carpal_denoise import add_noise

    out = {}
    for path in paths:
        V, F, topo, solver = load(path)
        for level in LEVELS:
            for seed in seeds:
                N = add_noise(V, F, level, model="normal", seed=seed)
                out[(Path(path).stem, level, seed)] = (V, F, topo, solver, N)
    return out


def search_space():
    """Stage 1: rounds x beta x steps on the near-uniform kernel; stage 2 varies the
    kernel (bandwidth, normal term) and alpha around the stage-1 optimum."""
    grid = []
    for rounds, beta, steps in itertools.product((0, 1, 2), (1, 2, 3, 4, 6, 8), (2, 3, 4, 6, 8)):
        grid.append({"rhs": "previous", "alpha": 0.0, "beta": float(beta),
                     "outer_iterations": steps, "feedback_rounds": rounds})
    return grid


def refine_space(best: dict):
    grid = []
    for rule, scale in (("paper-sum", 1.0), ("mean-edge", 1.0), ("mean-edge", 2.0),
                        ("mean-edge", 4.0), ("mean", 4.0)):
        for kernel, sigma in (("position", 0.5), ("position-normal", 0.3),
                              ("position-normal", 0.6), ("position-normal", 1.0)):
            grid.append({**best, "bandwidth_rule": rule, "bandwidth_scale": scale,
                         "kernel": kernel, "normal_sigma": sigma})
    for alpha in (0.1, 0.5, 1.0):
        grid.append({**best, "alpha": alpha})
    grid.append({**best, "alpha": None})
    grid.append({**best, "self_loops": False})
    return grid


#: The stage-1 winner (the former ``default``) that stage 2 varies.
STAGE2_BASE = {"rhs": "previous", "alpha": 0.0, "beta": 3.0, "outer_iterations": 6,
               "feedback_rounds": 2}

#: The follow-up settings run after the built-in stage-2 grid (``stage2 --followups``),
#: around its best rows; the new ``default`` is the first one.
FOLLOWUPS = (
    {"beta": 4.0, "feedback_rounds": 3, "kernel": "position-normal", "normal_sigma": 0.35},
    {"beta": 4.0, "feedback_rounds": 3, "kernel": "position-normal", "normal_sigma": 0.45},
    {"outer_iterations": 8, "feedback_rounds": 3, "kernel": "position-normal",
     "normal_sigma": 0.45},
    {"beta": 4.0, "feedback_rounds": 3, "kernel": "position-normal", "normal_sigma": 0.6},
    {"beta": 4.0, "feedback_rounds": 4, "kernel": "position-normal", "normal_sigma": 0.45},
    {"beta": 3.5, "feedback_rounds": 3},
    {"feedback_rounds": 3, "self_loops": False},
    {"beta": 5.0, "feedback_rounds": 4},
    {"beta": 2.5, "self_loops": False},
    {"beta": 4.0, "feedback_rounds": 3, "self_loops": False},
    {"beta": 4.0, "outer_iterations": 7, "feedback_rounds": 3},
    {"beta": 4.0, "outer_iterations": 5, "feedback_rounds": 3},
    {"outer_iterations": 8, "feedback_rounds": 3, "self_loops": False},
    {"beta": 5.0, "feedback_rounds": 3},
)


def stage2_space():
    """Stage 2: the kernel, alpha, self-loop and round variations around the stage-1
    winner :data:`STAGE2_BASE` that the first search did not reach."""
    d = dict(STAGE2_BASE)
    grid = [dict(d)]
    for rule, scale in (("mean-edge", 2.0), ("mean-edge", 4.0), ("mean", 4.0),
                        ("mean", 16.0), ("median", 4.0)):
        grid.append({**d, "bandwidth_rule": rule, "bandwidth_scale": scale})
    for alpha in (0.1, 0.5, 1.0, None):
        grid.append({**d, "alpha": alpha})
    grid.append({**d, "self_loops": False})
    for sigma in (0.15, 0.2, 0.3, 0.45):
        grid.append({**d, "kernel": "position-normal", "normal_sigma": sigma})
    for rounds, beta, steps in ((1, 3, 6), (3, 3, 6), (3, 4, 6), (3, 6, 4), (4, 6, 4),
                                (3, 3, 8), (4, 4, 6), (5, 6, 4), (3, 8, 3)):
        grid.append({**d, "feedback_rounds": rounds, "beta": float(beta),
                     "outer_iterations": steps})
    return grid


def stage2(args) -> int:
    data = cases([DATA / "bones" / f"ControlSample1_R_{b}.ply" for b in BONES], (TUNE_SEED,))
    grid = stage2_space()
    if args.followups:
        grid += [{**STAGE2_BASE, **f} for f in FOLLOWUPS]
    for extra in args.extra or []:
        grid.append({**STAGE2_BASE, **eval(extra, {"None": None})})  # noqa: S307
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["stage", "params", "mesh", "level", "seed", "Eo_deg", "seconds"])
        ranked = run_grid(grid, data, writer, "stage2b")
    print(f"\n## stage 2b: {len(ranked)} settings (tuning seed {TUNE_SEED}, mean over 4 bones)")
    print("| mean Eo | Eo@0.5 | Eo@0.7 | s/run | settings |\n|---|---|---|---|---|")
    for mean, m05, m07, sec, params in ranked:
        print(f"| {mean:.3f} | {m05:.3f} | {m07:.3f} | {sec:.2f} | {key(params)} |")
    return 0


def key(params: dict) -> str:
    return " ".join(f"{k}={v}" for k, v in sorted(params.items()))


def run_grid(grid, data, writer, label):
    ranked = []
    for i, params in enumerate(grid):
        errs, secs = [], []
        for (bone, level, seed), case in data.items():
            e, s = score(case, params)
            errs.append(e)
            secs.append(s)
            writer.writerow([label, key(params), bone, level, seed, f"{e:.4f}", f"{s:.4f}"])
        m05 = statistics.fmean(e for e, (_, lv, _) in zip(errs, data, strict=True) if lv == 0.5)
        m07 = statistics.fmean(e for e, (_, lv, _) in zip(errs, data, strict=True) if lv == 0.7)
        ranked.append(((m05 + m07) / 2, m05, m07, statistics.fmean(secs), params))
        print(f"[{label} {i + 1}/{len(grid)}] {m05:.3f} {m07:.3f} {key(params)}", flush=True)
    ranked.sort(key=lambda r: r[0])
    return ranked


def search(args) -> int:
    data = cases([DATA / "bones" / f"ControlSample1_R_{b}.ply" for b in BONES], (TUNE_SEED,))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["stage", "params", "mesh", "level", "seed", "Eo_deg", "seconds"])
        ranked = run_grid(search_space(), data, writer, "stage1")
        best = dict(ranked[0][4])
        ranked2 = run_grid(refine_space(best), data, writer, "stage2")
    for title, rows in (("stage 1", ranked), ("stage 2", ranked2)):
        print(f"\n## {title}: best 12 of {len(rows)} (tuning seed {TUNE_SEED}, mean over 4 bones)")
        print("| mean Eo | Eo@0.5 | Eo@0.7 | s/run | settings |\n|---|---|---|---|---|")
        for mean, m05, m07, sec, params in rows[:12]:
            print(f"| {mean:.3f} | {m05:.3f} | {m07:.3f} | {sec:.2f} | {key(params)} |")
    return 0


def evaluate(args) -> int:
    from carpal_denoise import compute_metrics
    from carpal_denoise.method.algorithm import PRESETS

    named = {
        "paper": PRESETS["paper"],
        "default": PRESETS["default"],
        "smooth (rounds=0)": {**PRESETS["default"], "feedback_rounds": 0},
    }
    for extra in args.extra or []:
        name, _, text = extra.partition("=")
        named[name] = {**PRESETS["default"], **eval(text, {"None": None})}  # noqa: S307
    paths = [DATA / "bones" / f"ControlSample1_R_{b}.ply" for b in BONES]
    if not args.bones_only:
        paths += [DATA / "cad" / c for c in CAD]
    data = cases(paths, EVAL_SEEDS)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    table: dict = {}
    with out.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["setting", "mesh", "level", "seed", "Eo_deg", "seconds"])
        for (mesh, level, seed), case in data.items():
            V, F, topo, _, N = case
            e0 = compute_metrics(V, N, F, topology=topo).Eo_deg
            table.setdefault(("noisy", mesh, level), []).append(e0)
            for name, params in named.items():
                e, s = score(case, {**PRESETS["paper"], **params})
                table.setdefault((name, mesh, level), []).append(e)
                writer.writerow([name, mesh, level, seed, f"{e:.4f}", f"{s:.4f}"])
            print(f"done {mesh} {level} {seed}", flush=True)
    meshes = list(dict.fromkeys(m for (m, _, _) in data))
    names = ["noisy", *named]
    for level in LEVELS:
        print(f"\n## Eo (degrees), noise {level}, mean of seeds {EVAL_SEEDS}")
        print("| mesh | " + " | ".join(names) + " |")
        print("|---" * (len(names) + 1) + "|")
        for mesh in meshes:
            cells = [f"{statistics.fmean(table[(n, mesh, level)]):.2f}" for n in names]
            print(f"| {mesh} | " + " | ".join(cells) + " |")
        bones = [m for m in meshes if m.startswith("ControlSample1_R_")]
        cells = [f"{statistics.fmean(statistics.fmean(table[(n, m, level)]) for m in bones):.2f}"
                 for n in names]
        print("| **CT bones mean** | " + " | ".join(cells) + " |")
    return 0


def oracle_space():
    """Strength settings (beta x steps x rounds) on the ``default`` kernel."""
    return [{"beta": float(b), "outer_iterations": s, "feedback_rounds": r}
            for b, s, r in itertools.product((2, 3, 4, 6, 8), (4, 6, 8), (2, 3, 4))]


def diagnose(args) -> int:
    """How far the ``default`` family can go: the best strength chosen per case (an
    oracle that sees the clean mesh) and the error of smoothing the clean mesh itself."""
    from carpal_denoise import compute_metrics
    from carpal_denoise.method.algorithm import PRESETS

    data = cases([DATA / "bones" / f"ControlSample1_R_{b}.ply" for b in BONES], (TUNE_SEED,))
    grid = oracle_space()
    default, best, bias = {}, {}, {}
    strengths = ("beta", "outer_iterations", "feedback_rounds")
    for (bone, level, _seed), case in data.items():
        errors = {key(g): score(case, {**PRESETS["default"], **g})[0] for g in grid}
        own = key({k: PRESETS["default"][k] for k in strengths})  # in the grid: no rerun
        default[(bone, level)] = errors[own] if own in errors else score(case, PRESETS["default"])[0]
        best[(bone, level)] = min((e, k) for k, e in errors.items())
        V, F, topo, solver, _ = case
        if bone not in bias:
            U, _ = solver.run(V, **PRESETS["default"])
            bias[bone] = compute_metrics(V, U, F, topology=topo).Eo_deg
        e, k = best[(bone, level)]
        print(f"{bone} {level}: default {default[(bone, level)]:.3f}, best {e:.3f} ({k})", flush=True)
    print(f"\n## Per-case oracle over {len(grid)} strengths (seed {TUNE_SEED}), Eo degrees")
    print("| bone | level | default | per-case best | best setting | default on the clean mesh |")
    print("|---|---|---|---|---|---|")
    for (bone, level), (e, k) in best.items():
        print(f"| {bone} | {level} | {default[(bone, level)]:.3f} | {e:.3f} | {k} | {bias[bone]:.3f} |")
    for level in LEVELS:
        d = statistics.fmean(v for (_, lv), v in default.items() if lv == level)
        b = statistics.fmean(v[0] for (_, lv), v in best.items() if lv == level)
        print(f"| **mean** | {level} | {d:.3f} | {b:.3f} | | {statistics.fmean(bias.values()):.3f} |")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stage", choices=("search", "stage2", "eval", "diagnose"))
    ap.add_argument("--out", default=None)
    ap.add_argument("--extra", nargs="*",
                    help="eval: more settings as NAME={python dict}; stage2: more {python dict}")
    ap.add_argument("--bones-only", action="store_true", help="eval: skip the CAD models")
    ap.add_argument("--followups", action="store_true",
                    help="stage2: also run the follow-up settings (FOLLOWUPS)")
    args = ap.parse_args(argv)
    if args.out is None:
        args.out = str(ROOT / "benchmarks" / "out" / f"tune_{args.stage}.csv")
    return {"search": search, "stage2": stage2, "eval": evaluate,
            "diagnose": diagnose}[args.stage](args)


if __name__ == "__main__":
    raise SystemExit(main())
