"""Speed and memory of method ``ours`` (preset ``paper``), one outer iteration at a time.

Usage::

    python benchmarks/bench_ours.py [--repeats 7] [--level 0.5] [--mesh PATH ...]

For each mesh (default: the CT scaphoid, 15.6k vertices, and the 618k-vertex
metacarpal in ``../shared/data``) a child process loads it, adds seeded noise, builds
the precomputation once and runs the ``paper`` preset ``--repeats`` times.  It
reports, as medians over the repeats,

* ``first``: the first outer iteration (cold balancing from ``1/sqrt(K 1)``, CG from
  the noisy input),
* ``mean``: the mean over the 5 outer iterations (later ones warm-start the
  balancing from the previous scaling and CG from ``u^(k)``),

as wall-clock and, in brackets, process CPU time (``time.process_time``; less
disturbed by other processes on a shared machine),

in milliseconds and microseconds per vertex, plus the precomputation time, the
tracemalloc peak of one run (numpy buffers included) and the child's peak resident
set size (``ru_maxrss``: interpreter, mesh, topology and run together) and the size of
the solver's work buffers (allocated by ``prepare()``, part of that RSS).

Timings on a shared 2-core machine are noisy; medians are quoted for that reason.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
DEFAULT_MESHES = [
    DATA / "bones" / "ControlSample1_R_Scaphoid.ply",
    DATA / "large" / "MC3_loop2_618k.ply",
]


def child(path: str, repeats: int, level: float) -> dict:
    sys.path.insert(0, str(ROOT))
    from carpal_denoise import Topology, add_noise
    from carpal_denoise.mesh.io import read_mesh
    from carpal_denoise.method.algorithm import PAPER, OursSolver
    from carpal_denoise.runtime import limit_blas_threads

    limit_blas_threads()  # one BLAS thread unless OPENBLAS_NUM_THREADS says otherwise, as the CLI

    V, F = read_mesh(path)
    N = add_noise(V, F, level, seed=0)
    t0 = time.perf_counter()
    topo = Topology(F, len(V))
    solver = OursSolver(topology=topo).prepare()  # graph, CSR pattern, RCM order
    precompute = time.perf_counter() - t0
    first, mean, total, first_cpu, mean_cpu = [], [], [], [], []
    records = None
    for _ in range(repeats):
        t = time.perf_counter()
        _, info = solver.run(N, **PAPER)
        total.append(time.perf_counter() - t)
        recs = info["records"]
        first.append(recs[0]["seconds"])
        mean.append(statistics.fmean(r["seconds"] for r in recs))
        first_cpu.append(recs[0]["cpu_seconds"])
        mean_cpu.append(statistics.fmean(r["cpu_seconds"] for r in recs))
        records = recs
    tracemalloc.start()
    solver.run(N, **PAPER)
    _, traced_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    maxrss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    n = len(V)
    return {
        "mesh": Path(path).name,
        "vertices": n,
        "faces": len(F),
        "repeats": repeats,
        "precompute_s": precompute,
        "first_ms": 1e3 * statistics.median(first),
        "mean_ms": 1e3 * statistics.median(mean),
        "run_ms": 1e3 * statistics.median(total),
        "first_us_per_vertex": 1e6 * statistics.median(first) / n,
        "first_cpu_us_per_vertex": 1e6 * statistics.median(first_cpu) / n,
        "mean_cpu_us_per_vertex": 1e6 * statistics.median(mean_cpu) / n,
        "mean_us_per_vertex": 1e6 * statistics.median(mean) / n,
        "traced_peak_mb": traced_peak / 2**20,
        "maxrss_mb": maxrss_kb / 1024,
        "workspace_mb": solver._work.nbytes / 2**20 if solver._work is not None else 0.0,
        "iterations": [
            {k: r[k] for k in ("sinkhorn_iterations", "sinkhorn_matvecs", "cg_iterations",
                               "sinkhorn_residual", "cg_residual", "seconds")}
            for r in records
        ],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", nargs="*", default=[str(p) for p in DEFAULT_MESHES])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--level", type=float, default=0.5)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--json", help="also write the rows to this file")
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child, args.repeats, args.level)))
        return 0
    rows = []
    for mesh in args.mesh:
        if not Path(mesh).is_file():
            print(f"skip (absent): {mesh}", file=sys.stderr)
            continue
        out = subprocess.run(
            [sys.executable, __file__, "--child", mesh, "--repeats", str(args.repeats),
             "--level", str(args.level)],
            check=True, capture_output=True, text=True,
        )
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print("| mesh | V | precompute s | 1st outer ms | 1st µs/V (cpu) | mean outer ms "
          "| mean µs/V (cpu) | 5 iters ms | tracemalloc peak MB | max RSS MB | work buffers MB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['mesh']} | {r['vertices']} | {r['precompute_s']:.2f} | {r['first_ms']:.1f} "
              f"| {r['first_us_per_vertex']:.2f} ({r['first_cpu_us_per_vertex']:.2f}) "
              f"| {r['mean_ms']:.1f} | {r['mean_us_per_vertex']:.2f} "
              f"({r['mean_cpu_us_per_vertex']:.2f}) | {r['run_ms']:.0f} "
              f"| {r['traced_peak_mb']:.0f} | {r['maxrss_mb']:.0f} | {r.get('workspace_mb', 0):.0f} |")
    for r in rows:
        its = ", ".join(f"KR {i['sinkhorn_iterations']}/{i['sinkhorn_matvecs']}mv CG "
                        f"{i['cg_iterations']}" for i in r["iterations"])
        print(f"{r['mesh']}: per outer iteration (Newton steps/matvecs, CG iterations): {its}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
