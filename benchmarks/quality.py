"""Quality and speed of registered methods: meshes x noise levels x seeds x methods.

Every run injects ``add_noise(V, F, level, model=..., seed=s)`` into a clean mesh, runs
one registered method (its ``default`` preset unless ``--set`` overrides a parameter) and
measures it against the clean mesh with :func:`carpal_denoise.evaluation.metrics.compute_metrics`.  Nothing
here knows about any particular method: the list comes from the registry.

Timing.  ``seconds`` (cold) is the method's own time (:attr:`Result.seconds`) on a fresh
:class:`Topology`, so it includes building every connectivity structure the method needs;
``warm`` is a second run on the same topology, the situation of a GUI slider change;
``cpu`` is the process CPU time of the cold run (less sensitive to other processes on a
shared machine than wall time, but it counts all threads of multi-threaded libraries).
The table quotes **medians**: the machine is shared and single runs are noisy.  Runs are
sequential (one process), so methods do not compete with each other.

Usage::

    python benchmarks/quality.py                          # all methods, CT bones, 0.5 and 0.7
    python benchmarks/quality.py --methods none,laplacian,bnf --levels 0.5 --seeds 3
    python benchmarks/quality.py --meshes ../shared/data/cad/fandisk.obj --levels 0.3
    python benchmarks/quality.py --set bnf.sigma_s=0.5 --per-mesh
    python benchmarks/quality.py --methods bnf --levels 0.5 --repeat 5   # timing focus

``--seeds N`` means seeds ``0 .. N-1``; ``--seeds 4,7`` lists them.  The Markdown table
goes to stdout, progress to stderr, every run to the CSV (``--csv``; the project's CSV
columns plus ``seconds_warm`` and ``cpu_seconds``).
"""

from __future__ import annotations

import argparse
import csv
import glob
import math
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from carpal_denoise.evaluation.pipeline import CSV_COLUMNS, format_row, make_case, row_for  # noqa: E402
from carpal_denoise.mesh.io import read_mesh  # noqa: E402
from carpal_denoise.mesh.topology import Topology  # noqa: E402
from carpal_denoise.mesh.validate import MeshError  # noqa: E402
from carpal_denoise.registry import get_method, method_names  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
DEFAULT_MESHES = str(DATA / "bones" / "ControlSample1_R_*.ply")
DEFAULT_CSV = ROOT / "benchmarks" / "out" / "quality.csv"


def parse_seeds(text: str) -> list[int]:
    """``"3"`` -> ``[0, 1, 2]``; ``"4,7"`` -> ``[4, 7]``."""
    parts = [p for p in text.split(",") if p.strip()]
    if len(parts) == 1:
        n = int(parts[0])
        if n < 1:
            raise ValueError("--seeds needs a count >= 1 or a list")
        return list(range(n))
    return [int(p) for p in parts]


def parse_sets(items: list[str]) -> dict[str, dict]:
    """``["bnf.sigma_s=0.5"]`` -> ``{"bnf": {"sigma_s": 0.5}}`` (validated by the registry)."""
    out: dict[str, dict] = defaultdict(dict)
    for item in items:
        key, sep, value = item.partition("=")
        method, dot, name = key.partition(".")
        if not sep or not dot:
            raise MeshError(f"--set wants METHOD.PARAM=VALUE, got {item!r}")
        out[method][name] = get_method(method).param(name).parse(value)
    return dict(out)


def expand_meshes(patterns: list[str]) -> list[Path]:
    paths: list[Path] = []
    for pat in patterns:
        hits = sorted(glob.glob(pat)) if any(c in pat for c in "*?[") else [pat]
        paths += [Path(h) for h in hits]
    return paths


def warm_up(methods, sets) -> None:
    """Run every method once on a small sphere, untimed.

    Methods may import heavy libraries lazily (``laplacian`` and ``taubin`` import open3d
    on first use, ~1 s); that one-off cost per process is kept out of the table.
    """
    import numpy as np

    from carpal_denoise.evaluation.noise import add_noise

    t = (1.0 + 5**0.5) / 2.0
    V = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
                 float)
    F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9],
                  [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2],
                  [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
                  [8, 6, 7], [9, 8, 1]])
    Vn = add_noise(V, F, 0.1, seed=0)
    for name in methods:
        get_method(name).run(Vn, F, **sets.get(name, {}))


def run(meshes, levels, seeds, methods, sets, noise_model, repeat=1, log=sys.stderr):
    """Every run's CSV row (a dict), with ``seconds_warm`` and ``cpu_seconds`` added.

    With ``repeat > 1`` each (mesh, level, seed, method) is timed ``repeat`` times and the
    three timings are the medians over the repetitions.
    """
    rows = []
    total = len(meshes) * len(levels) * len(seeds) * len(methods)
    k = 0
    for path in meshes:
        V, F = read_mesh(path)
        for level in levels:
            for seed in seeds:
                case = make_case(V, F, model=path.stem, noise=level, noise_model=noise_model,
                                 seed=seed)
                for name in methods:
                    m = get_method(name)
                    over = sets.get(name, {})
                    colds, warms, cpus = [], [], []
                    for _ in range(repeat):
                        topo = Topology(case.F, len(case.noisy))
                        c0 = time.process_time()
                        cold = m.run(case.noisy, case.F, topology=topo, **over)
                        cpus.append(time.process_time() - c0)
                        warm = m.run(case.noisy, case.F, topology=topo, **over)
                        colds.append(cold)
                        warms.append(warm.seconds)
                    row = row_for(case, colds[0])  # the methods are deterministic
                    row["seconds"] = statistics.median(r.seconds for r in colds)
                    row["seconds_warm"] = statistics.median(warms)
                    row["cpu_seconds"] = statistics.median(cpus)
                    rows.append(row)
                    k += 1
                    print(f"[{k}/{total}] {path.stem} {level} s{seed} {name}: "
                          f"Eo {row['Eo_deg']:.2f} deg, {row['seconds']:.3f} s "
                          f"(warm {row['seconds_warm']:.3f} s)", file=log, flush=True)
    return rows


def _mean(values):
    vals = [v for v in values if isinstance(v, float) and math.isfinite(v)]
    return statistics.fmean(vals) if vals else float("nan")


def summary(rows, keys=("method", "noise_level")) -> str:
    """Markdown table over ``keys``: mean Eo, Ef, Q; median cold and warm seconds.

    Rows come in the order first seen, grouped by the noise level when it is a key.
    """
    groups: dict[tuple, list] = defaultdict(list)
    order: list[tuple] = []
    for r in rows:
        key = tuple(r[k] for k in keys)
        if key not in groups:
            order.append(key)
        groups[key].append(r)
    if "noise_level" in keys:
        i = keys.index("noise_level")
        order.sort(key=lambda t: t[i])  # stable: first-seen order within a level
    head = [k.replace("noise_level", "noise").replace("model", "mesh") for k in keys]
    lines = ["| " + " | ".join(head) + " | Eo (deg) | Ef | Q | seconds (median) "
             "| warm s (median) | cpu s (median) | runs |",
             "|" + "---|" * (len(keys) + 7)]
    for key in order:
        g = groups[key]
        cells = [str(x) for x in key]
        cells += [
            f"{_mean([r['Eo_deg'] for r in g]):.2f}",
            f"{_mean([r['Ef'] for r in g]):.4f}",
            f"{_mean([r['Q'] for r in g]):.3f}",
            f"{statistics.median(r['seconds'] for r in g):.3f}",
            f"{statistics.median(r['seconds_warm'] for r in g):.3f}",
            f"{statistics.median(r['cpu_seconds'] for r in g):.3f}",
            str(len(g)),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_rows(path: Path, rows) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow([*CSV_COLUMNS, "seconds_warm", "cpu_seconds"])
        for r in rows:
            w.writerow([*format_row(r), repr(r["seconds_warm"]), repr(r["cpu_seconds"])])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--methods", default="all",
                    help="comma-separated registry names, or 'all' (default)")
    ap.add_argument("--meshes", nargs="+", default=[DEFAULT_MESHES],
                    help="mesh files or glob patterns (default: the ControlSample1 CT bones)")
    ap.add_argument("--levels", default="0.5,0.7", help="noise levels, comma-separated")
    ap.add_argument("--seeds", default="3", help="a count N (seeds 0..N-1) or a list")
    ap.add_argument("--noise-model", default="normal")
    ap.add_argument("--set", action="append", default=[], metavar="METHOD.PARAM=VALUE",
                    help="override a parameter of one method (repeatable)")
    ap.add_argument("--csv", type=Path, default=DEFAULT_CSV)
    ap.add_argument("--per-mesh", action="store_true", help="also print a per-mesh table")
    ap.add_argument("--repeat", type=int, default=1,
                    help="time every run this many times and keep the medians (noisy machines)")
    args = ap.parse_args(argv)
    try:
        methods = method_names() if args.methods == "all" else [
            m.strip() for m in args.methods.split(",") if m.strip()]
        for name in methods:
            get_method(name)
        meshes = expand_meshes(args.meshes)
        missing = [str(p) for p in meshes if not p.is_file()]
        if not meshes or missing:
            raise MeshError(f"no such mesh: {', '.join(missing) or ' '.join(args.meshes)}")
        levels = [float(x) for x in args.levels.split(",") if x.strip()]
        seeds = parse_seeds(args.seeds)
        sets = parse_sets(args.set)
    except (MeshError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    warm_up(methods, sets)
    rows = run(meshes, levels, seeds, methods, sets, args.noise_model, max(1, args.repeat))
    write_rows(args.csv, rows)
    print(f"# {len(meshes)} meshes x levels {levels} x seeds {seeds} "
          f"({args.noise_model} noise); mean metrics, median seconds "
          f"(each run timed {max(1, args.repeat)}x); "
          f"{len(rows)} runs in {time.perf_counter() - t0:.0f} s; CSV: {args.csv}")
    if sets:
        print(f"# overrides: {sets}")
    print()
    print(summary(rows))
    if args.per_mesh:
        print()
        print(summary(rows, keys=("model", "method", "noise_level")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
