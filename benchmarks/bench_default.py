"""Time and quality of ``ours``'s ``default`` preset against ``paper``, measured in one process.

Usage::

    python benchmarks/bench_default.py [--repeats 7] [--mesh PATH ...]   # time table
    python benchmarks/bench_default.py --quality                          # Eo table

**Time.**  For each mesh (default: the CT scaphoid, 15.6k vertices, the capitate,
19.9k, the radius, 35.8k, and the 618k-vertex metacarpal) a child process loads it,
adds normal noise 0.5 (seed 0) and runs, through the registry (``get_method("ours")``,
the path of the CLI and the viewer, with its solver pool), three settings by turns:
``paper``, ``before`` (the ``default`` preset as it was before the stopping rules:
``BEFORE`` below, bit-identical to that code) and ``default``.  The order rotates
every repeat, so the three see the same machine.  It reports medians and the range
over the repeats of wall and CPU seconds (``time.process_time``), the ratio to
``paper`` of every repeat, the iteration counts, ``Eo`` of the run, and the child's
peak RSS (all three settings together; the CLI's peak for one run is measured with
``/usr/bin/time -v``, see docs/ours-speed.md).

**Quality** (``--quality``): mean ``Eo`` over the four CT bones (scaphoid, lunate,
capitate, pisiform), normal noise 0.5 and 0.7, seeds 0-2, for ``before`` and
``default`` (the protocol of docs/ours-default.md).

Timings on a shared 2-core machine are noisy; the load average is printed with the
table.  Not a test: nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
DEFAULT_MESHES = [
    DATA / "bones" / "ControlSample1_R_Scaphoid.ply",
    DATA / "bones" / "ControlSample1_R_Capitate.ply",
    DATA / "bones" / "ControlSample1_R_Radius.ply",
    DATA / "large" / "MC3_loop2_618k.ply",
]
BONES = ("Scaphoid", "Lunate", "Capitate", "Pisiform")

#: The ``default`` preset before the stopping rules (commit 3fa1c37): the new code with
#: these values gives bit-identical results to the old code.
BEFORE_OVERRIDES = {"motion_tol": None, "kernel_tol": None, "sinkhorn_tol": 1e-10,
                    "warm_start": False, "center": False}


#: ``default`` as the previous session left it (commit 8eb83fb): the stopping rules, but
#: the position-normal kernel rebuilt in every round and a balancing to 1e-4 without
#: exact row sums (the new code with these values: the same up to rounding in CG).
PREVIOUS_OVERRIDES = {"motion_tol": 0.01, "kernel_tol": 0.3, "sinkhorn_tol": 1e-4,
                      "kernel": "position-normal", "kernel_rounds": None, "exact_rows": False,
                      "balancing": "knight-ruiz"}


#: ``default`` as the second round left it (commit 2785265): Knight--Ruiz balancing.
SECOND_OVERRIDES = {"balancing": "knight-ruiz"}


def _settings():
    return [("paper", "paper", {}), ("before", "default", {**PREVIOUS_OVERRIDES, **BEFORE_OVERRIDES}),
            ("round 1", "default", PREVIOUS_OVERRIDES), ("round 2", "default", SECOND_OVERRIDES),
            ("default", "default", {})]


def child(path: str, repeats: int, level: float) -> dict:
    from carpal_denoise import Topology, add_noise, compute_metrics, get_method
    from carpal_denoise.mesh.io import read_mesh
    from carpal_denoise.runtime import keep_freed_memory, limit_blas_threads, no_huge_pages

    limit_blas_threads()
    keep_freed_memory()  # as the CLI and the viewer do
    no_huge_pages()
    V, F = read_mesh(path)
    N = add_noise(V, F, level, model="normal", seed=0)
    topo = Topology(F, len(V))
    m = get_method("ours")
    settings = _settings()
    for _, preset, over in settings:  # builds the graph, the pool's solver and its buffers
        m.run(N, F, preset=preset, topology=topo, **over)
    wall = {name: [] for name, _, _ in settings}
    cpu = {name: [] for name, _, _ in settings}
    out = {}
    for r in range(repeats):
        order = settings[r % len(settings):] + settings[:r % len(settings)]
        for name, preset, over in order:
            c0, t0 = time.process_time(), time.perf_counter()
            res = m.run(N, F, preset=preset, topology=topo, **over)
            wall[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
            out[name] = res
    rows = {}
    for name, _, _ in settings:
        recs = out[name].info["records"]
        rows[name] = {
            "wall": wall[name], "cpu": cpu[name],
            "ratio": [w / p for w, p in zip(wall[name], wall["paper"], strict=True)],
            "cpu_ratio": [w / p for w, p in zip(cpu[name], cpu["paper"], strict=True)],
            "Eo": compute_metrics(V, out[name].U, F, topology=topo).Eo_deg,
            "cg": sum(r["cg_iterations"] for r in recs),
            "kr_matvecs": sum(r["sinkhorn_matvecs"] for r in recs),
            "kernels": sum(r.get("kernel_built", True) for r in recs),
        }
    return {"mesh": Path(path).stem, "vertices": len(V), "level": level, "rows": rows,
            "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def quality() -> None:
    from carpal_denoise import Topology, add_noise, compute_metrics, get_method
    from carpal_denoise.mesh.io import read_mesh
    from carpal_denoise.runtime import limit_blas_threads

    limit_blas_threads()
    m = get_method("ours")
    eo = {}
    cpu = {}
    for bone in BONES:
        V, F = read_mesh(DATA / "bones" / f"ControlSample1_R_{bone}.ply")
        topo = Topology(F, len(V))
        for level in (0.5, 0.7):
            for seed in (0, 1, 2):
                N = add_noise(V, F, level, model="normal", seed=seed, topology=topo)
                for name, preset, over in _settings()[1:]:
                    c0 = time.process_time()
                    U = m.run(N, F, preset=preset, topology=topo, **over).U
                    cpu.setdefault(name, []).append(time.process_time() - c0)
                    e = compute_metrics(V, U, F, topology=topo).Eo_deg
                    eo.setdefault((name, level), []).append(e)
                    eo.setdefault((name, level, bone), []).append(e)
    print("| setting | Eo@0.5 | Eo@0.7 | " + " | ".join(f"{b} 0.5 / 0.7" for b in BONES)
          + " | CPU s, 24 runs |")
    print("|---" * (4 + len(BONES)) + "|")
    for name, _, _ in _settings()[1:]:
        per_bone = " | ".join(f"{statistics.fmean(eo[(name, 0.5, b)]):.3f} / "
                              f"{statistics.fmean(eo[(name, 0.7, b)]):.3f}" for b in BONES)
        print(f"| {name} | {statistics.fmean(eo[(name, 0.5)]):.4f} | "
              f"{statistics.fmean(eo[(name, 0.7)]):.4f} | {per_bone} | {sum(cpu[name]):.2f} |")


def _fmt(xs, scale=1.0, digits=3):
    xs = [scale * x for x in xs]
    return f"{statistics.median(xs):.{digits}f} ({min(xs):.{digits}f}–{max(xs):.{digits}f})"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", nargs="*", default=[str(p) for p in DEFAULT_MESHES])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--level", type=float, default=0.5)
    ap.add_argument("--quality", action="store_true", help="the Eo table over the CT bones")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--json", help="also write the rows to this file")
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child, args.repeats, args.level)))
        return 0
    print(f"load average before: {os.getloadavg()}", file=sys.stderr)
    if args.quality:
        quality()
        print(f"load average after: {os.getloadavg()}", file=sys.stderr)
        return 0
    results = []
    for mesh in args.mesh:
        if not Path(mesh).is_file():
            print(f"skip (absent): {mesh}", file=sys.stderr)
            continue
        out = subprocess.run([sys.executable, __file__, "--child", mesh, "--repeats",
                              str(args.repeats), "--level", str(args.level)],
                             check=True, capture_output=True, text=True)
        results.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(f"{mesh}: done, load {os.getloadavg()}", file=sys.stderr)
    print("| mesh | V | setting | wall s, median (range) | CPU s | ratio to paper, wall | "
          "ratio, CPU | Eo° | CG its | KR products | kernels | child max RSS MB |")
    print("|---" * 12 + "|")
    for res in results:
        for name, row in res["rows"].items():
            ratio = "1" if name == "paper" else _fmt(row["ratio"], digits=2)
            cratio = "1" if name == "paper" else _fmt(row["cpu_ratio"], digits=2)
            print(f"| {res['mesh']} | {res['vertices']} | {name} | {_fmt(row['wall'])} | "
                  f"{_fmt(row['cpu'])} | {ratio} | {cratio} | {row['Eo']:.3f} | {row['cg']} | "
                  f"{row['kr_matvecs']} | {row['kernels']} | {res['maxrss_mb']:.0f} |")
    print(f"load average after: {os.getloadavg()}", file=sys.stderr)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
