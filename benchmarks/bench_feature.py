"""Feature preservation and speed of the feature-preserving baselines (gnf, rmd, msal).

What ``benchmarks/quality.py`` (the generic registry benchmark) does not measure:

* **Sharp edges.**  ``Eo_edge`` is the mean face-normal angle error over the faces that
  touch a sharp edge of the clean mesh (dihedral angle >= ``--sharp`` degrees, 30 by
  default), next to the mean over all faces.  A method "keeps sharp edges" when its
  ``Eo_edge`` is lower than Laplacian smoothing's; since Laplacian smoothing blurs edges
  more the longer it runs, we compare with its best iteration count (``lap*``: the
  minimum ``Eo_edge`` over 1, 2, 5, 10 and 20 iterations of uniform Laplacian smoothing,
  lambda = 0.5, computed here, not the registry's Open3D filter).
* **Where gnf's error sits** (``--gnf-study``): the share of Eo from faces more than 45
  deg off (on CAD parts: faces next to a sharp edge that took the other side's normal),
  the flipped faces and how many of those had a correct target normal (flips made by
  the vertex update), for the registry presets and for the other iteration structure
  (normals filtered N times on the fixed noisy geometry, vertices updated once).
* **Time per iteration** of ``rmd`` (the paper of Salim & Ben Hamza quotes 2.2-2.6 s per
  iteration for RMD on 14k-vertex bones) and cold/warm ``gnf`` times on the bones.

Every number is measured on this machine at run time; timings are medians over the
seeds (the machine is shared; single runs are noisy).

Usage::

    python benchmarks/bench_feature.py                      # CAD models, 0.5 and 0.7, 3 seeds
    python benchmarks/bench_feature.py --meshes ../shared/data/cad/fandisk.obj --seeds 1
    python benchmarks/bench_feature.py --timing             # rmd / gnf timing on the bones
    python benchmarks/bench_feature.py --gnf-study --seed-list 0,1,2   # gnf error breakdown
"""

from __future__ import annotations

import argparse
import glob
import os
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from carpal_denoise.baselines._guided import (  # noqa: E402
    VertexUpdate,
    face_geometry,
    mean_edge_centroid_distance,
    patch_structure,
    radius_neighbourhood,
)
from carpal_denoise.baselines.gnf import guidance_normals, joint_bilateral  # noqa: E402
from carpal_denoise.evaluation.metrics import compute_metrics, face_angle_error  # noqa: E402
from carpal_denoise.evaluation.noise import add_noise  # noqa: E402
from carpal_denoise.mesh.io import read_mesh  # noqa: E402
from carpal_denoise.mesh.topology import Topology, face_normals  # noqa: E402
from carpal_denoise.registry import get_method, method_names  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
CAD = [str(DATA / "cad" / "*.obj"), str(DATA / "cad" / "*.off")]
BONES = str(DATA / "bones" / "ControlSample1_R_*.ply")
LAPLACIAN_ITERATIONS = (1, 2, 5, 10, 20)


def sharp_faces(V: np.ndarray, F: np.ndarray, topology: Topology, degrees: float) -> np.ndarray:
    """Indices of the faces touching an edge whose clean dihedral angle is >= ``degrees``."""
    p = topology.face_adjacency_edge
    if len(p) == 0:
        return np.zeros(0, np.int64)
    n = face_normals(V, F)
    cos = np.einsum("ij,ij->i", n[p[:, 0]], n[p[:, 1]])
    return np.unique(p[cos <= np.cos(np.radians(degrees))].ravel())


def uniform_laplacian_runs(Vn, topology, iterations=LAPLACIAN_ITERATIONS, lam=0.5):
    """``{k: U}`` after ``k`` steps of uniform Laplacian smoothing (isolated vertices kept)."""
    A = topology.adjacency.copy()
    A.data[:] = 1.0
    deg = np.asarray(A.sum(axis=1)).ravel()
    free = deg > 0
    out, U = {}, Vn.copy()
    for k in range(1, max(iterations) + 1):
        avg = (A @ U) / np.where(free, deg, 1.0)[:, None]
        U = np.where(free[:, None], U + lam * (avg - U), U)
        if k in iterations:
            out[k] = U.copy()
    return out


def feature_rows(meshes, levels, seeds, methods, sharp, log=sys.stderr):
    """One dict per (mesh, level, seed, method), ``lap*`` included."""
    rows = []
    for path in meshes:
        V, F = read_mesh(path)
        topo = Topology(F, len(V))
        faces = sharp_faces(V, F, topo, sharp)
        for level in levels:
            for seed in seeds:
                Vn = add_noise(V, F, level, model="normal", seed=seed, topology=topo)
                runs = uniform_laplacian_runs(Vn, topo)
                errs = {k: face_angle_error(V, U, F) for k, U in runs.items()}
                best = min(errs, key=lambda k: errs[k][faces].mean() if len(faces) else 0.0)
                rows.append(dict(mesh=path.stem, level=level, seed=seed,
                                 method=f"lap*({best})", Eo=float(errs[best].mean()),
                                 Eo_edge=float(errs[best][faces].mean()) if len(faces) else np.nan,
                                 Ef=np.nan, Q=np.nan, seconds=np.nan, sharp_faces=len(faces)))
                for name in methods:
                    res = get_method(name).run(Vn, F, topology=Topology(F, len(V)))
                    err = face_angle_error(V, res.U, F)
                    met = compute_metrics(V, res.U, F, topology=topo)
                    rows.append(dict(mesh=path.stem, level=level, seed=seed, method=name,
                                     Eo=float(err.mean()),
                                     Eo_edge=float(err[faces].mean()) if len(faces) else np.nan,
                                     Ef=met.Ef, Q=met.Q, seconds=res.seconds,
                                     sharp_faces=len(faces)))
                    print(f"{path.stem} {level} s{seed} {name}: Eo {err.mean():.2f} "
                          f"edge {rows[-1]['Eo_edge']:.2f} ({res.seconds:.2f} s)",
                          file=log, flush=True)
    return rows


def _fmean(xs):
    xs = [x for x in xs if np.isfinite(x)]
    return statistics.fmean(xs) if xs else float("nan")


def _fmedian(xs):
    xs = [x for x in xs if np.isfinite(x)]
    return statistics.median(xs) if xs else float("nan")


def feature_table(rows) -> str:
    groups = defaultdict(list)
    order = []
    for r in rows:
        method = "lap*" if r["method"].startswith("lap*") else r["method"]
        key = (r["mesh"], r["level"], method)
        if key not in groups:
            order.append(key)
        groups[key].append(r)
    lines = ["| mesh | noise | method | Eo (deg) | Eo sharp-edge faces (deg) | Ef | Q "
             "| seconds (median) | runs |", "|---|---|---|---|---|---|---|---|---|"]
    for key in order:
        g = groups[key]
        lines.append(
            f"| {key[0]} | {key[1]} | {key[2]} | {_fmean([r['Eo'] for r in g]):.2f} "
            f"| {_fmean([r['Eo_edge'] for r in g]):.2f} | {_fmean([r['Ef'] for r in g]):.4f} "
            f"| {_fmean([r['Q'] for r in g]):.3f} | {_fmedian([r['seconds'] for r in g]):.3f} "
            f"| {len(g)} |"
        )
    return "\n".join(lines)


def timing_table(meshes, seeds, log=sys.stderr) -> str:
    """Cold and warm medians (wall and CPU) of gnf, rmd and msal at noise 0.5.

    Cold: a fresh topology (every cached structure is built inside the timed run).  Warm:
    a second run on the same topology.  CPU is this process's CPU time over the run; on
    a shared, loaded machine it is closer to what the run would take alone than wall.
    """
    lines = ["| mesh | V | method | cold wall s | cold CPU s | warm wall s | warm CPU s "
             "| warm wall s per iteration |", "|---|---|---|---|---|---|---|---|"]
    for path in meshes:
        V, F = read_mesh(path)
        for name in ("gnf", "rmd", "msal"):
            m = get_method(name)
            cold, cold_cpu, warm, warm_cpu, its = [], [], [], [], 1
            for seed in seeds:
                Vn = add_noise(V, F, 0.5, model="normal", seed=seed)
                topo = Topology(F, len(V))
                c0 = time.process_time()
                a = m.run(Vn, F, topology=topo)
                c1 = time.process_time()
                b = m.run(Vn, F, topology=topo)
                c2 = time.process_time()
                cold.append(a.seconds)
                warm.append(b.seconds)
                cold_cpu.append(c1 - c0)
                warm_cpu.append(c2 - c1)
                its = max(1, b.iterations)
                print(f"{path.stem} {name} s{seed}: {a.seconds:.2f} / {b.seconds:.2f} s "
                      f"(load {os.getloadavg()[0]:.1f})", file=log, flush=True)
            med = statistics.median
            lines.append(
                f"| {path.stem} | {len(V)} | {name} | {med(cold):.2f} | {med(cold_cpu):.2f} "
                f"| {med(warm):.2f} | {med(warm_cpu):.2f} | {med(warm) / its:.3f} ({its} it.) |"
            )
    return "\n".join(lines)


# ------------------------------------------------------------------ gnf study
# Settings of the study: (label, registry preset, scheme, extra vertex steps at the end)
GNF_SETTINGS = (
    ("default", "default", "interleaved", 0),
    ("sharp", "sharp", "interleaved", 0),
    ("normals-first", "default", "normals-first", 0),
    ("normals-first, 50 steps", "default", "normals-first", 50),
)


def gnf_rounds(Vn, F, topo, values, scheme="interleaved", final_steps=0):
    """gnf with the registry parameters ``values``; returns ``(U, last target normals)``.

    ``interleaved`` is the registry's (and the reference implementation's) structure:
    every round filters the normals with guidance from the current mesh and moves the
    vertices ``vertex_iterations`` times.  ``normals-first`` filters the normals
    ``normal_iterations`` times on the fixed noisy geometry (centroids, areas, spatial
    width of the input; guidance from the current filtered normals), then moves the
    vertices once, ``final_steps or vertex_iterations`` steps.  Geometric neighbourhood
    only.
    """
    U = np.array(Vn, dtype=np.float64, copy=True)
    ps = patch_structure(topo)
    N, A, C = face_geometry(U, F)
    base = mean_edge_centroid_distance(C, ps.pairs, 1.0)
    nb = radius_neighbourhood(C, topo, values["radius"] * base)
    rounds, steps = int(values["normal_iterations"]), int(values["vertex_iterations"])
    if scheme == "interleaved":
        for _ in range(rounds):
            N, A, C = face_geometry(U, F)
            s_abs = values["sigma_s"] * mean_edge_centroid_distance(C, ps.pairs, 1.0)
            N = joint_bilateral(N, A, C, guidance_normals(N, A, topo), nb, s_abs, values["sigma_r"])
            U = VertexUpdate(F, N, topology=topo).run(U, steps)
    elif scheme == "normals-first":
        s_abs = values["sigma_s"] * base
        for _ in range(rounds):
            N = joint_bilateral(N, A, C, guidance_normals(N, A, topo), nb, s_abs, values["sigma_r"])
        U = VertexUpdate(F, N, topology=topo).run(U, final_steps or steps)
    else:
        raise ValueError(scheme)
    return U, N


def gnf_study(meshes, levels, seeds, log=sys.stderr) -> str:
    """Table of where gnf's face-normal error comes from (see the module docstring)."""
    lines = ["| mesh | noise | setting | Eo (deg) | Eo of faces <= 45 deg | faces > 45 deg "
             "| their share of Eo (deg) | flipped | flipped with a correct target | seconds (median) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    gnf = get_method("gnf")
    for path in meshes:
        V, F = read_mesh(path)
        topo = Topology(F, len(V))
        clean = face_normals(V, F)
        for level in levels:
            for label, preset, scheme, final in GNF_SETTINGS:
                values = gnf.resolve(preset)
                acc = defaultdict(list)
                for seed in seeds:
                    Vn = add_noise(V, F, level, model="normal", seed=seed, topology=topo)
                    t0 = time.perf_counter()
                    U, target = gnf_rounds(Vn, F, topo, values, scheme, final)
                    acc["seconds"].append(time.perf_counter() - t0)
                    if scheme == "interleaved" and seed == seeds[0]:
                        # the study measures the shipped code: same vertices as the registry
                        ref = gnf.run(Vn, F, preset=preset, topology=topo).U
                        assert np.array_equal(ref, U), f"study and registry differ ({label})"
                    err = face_angle_error(V, U, F)
                    off = err > 45.0
                    flipped = err > 90.0
                    good = np.einsum("ij,ij->i", target, clean) > np.cos(np.radians(30.0))
                    acc["Eo"].append(err.mean())
                    acc["bulk"].append(err[~off].mean())
                    acc["off"].append(off.sum())
                    acc["share"].append(err[off].sum() / len(err))
                    acc["flipped"].append(flipped.sum())
                    acc["vflip"].append((flipped & good).sum())
                mean = {k: statistics.fmean(v) for k, v in acc.items()}
                lines.append(
                    f"| {path.stem} | {level} | {label} | {mean['Eo']:.2f} | {mean['bulk']:.2f} "
                    f"| {mean['off']:.1f} | {mean['share']:.2f} | {mean['flipped']:.1f} "
                    f"| {mean['vflip']:.1f} | {statistics.median(acc['seconds']):.2f} |"
                )
                print(lines[-1], file=log, flush=True)
    return "\n".join(lines)


def expand(patterns):
    out = []
    for pat in patterns:
        out += [Path(p) for p in sorted(glob.glob(pat))] if any(c in pat for c in "*?[") else [Path(pat)]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--meshes", nargs="+", default=CAD)
    ap.add_argument("--levels", default="0.5,0.7")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--methods", default="gnf,rmd,msal,laplacian,taubin,bilateral,bnf")
    ap.add_argument("--sharp", type=float, default=30.0, help="dihedral threshold, degrees")
    ap.add_argument("--timing", action="store_true", help="gnf/rmd/msal timing on the bones")
    ap.add_argument("--gnf-study", action="store_true",
                    help="where gnf's error sits (default meshes: block, fandisk, partLp, scaphoid)")
    ap.add_argument("--seed-list", help="explicit seeds, e.g. 0,1,2 (overrides --seeds)")
    args = ap.parse_args(argv)
    seeds = list(range(args.seeds))
    if args.seed_list:
        seeds = [int(x) for x in args.seed_list.split(",") if x.strip()]
    levels = [float(x) for x in args.levels.split(",") if x.strip()]
    if args.gnf_study:
        meshes = args.meshes if args.meshes != CAD else [
            str(DATA / "cad" / f) for f in ("block.obj", "fandisk.obj", "partLp.obj")
        ] + [str(DATA / "bones" / "ControlSample1_R_Scaphoid.ply")]
        print(f"# gnf error breakdown; means over seeds {seeds}; faces > 45 deg and their share "
              f"of Eo; flipped = error > 90 deg; correct target = last filtered normal within "
              f"30 deg of the clean one; load {os.getloadavg()[0]:.1f}")
        print()
        print(gnf_study(expand(meshes), levels, seeds))
        return 0
    if args.timing:
        load = os.getloadavg()
        print(f"# load average at start: {load[0]:.1f} (1 min), {load[1]:.1f} (5 min) on "
              f"{os.cpu_count()} cores; medians over seeds {seeds}")
        print()
        print(timing_table(expand([BONES]), seeds))
        print()
        print(f"# load average at end: {os.getloadavg()[0]:.1f}")
        return 0
    known = set(method_names())
    methods = [m for m in args.methods.split(",") if m and m in known]
    rows = feature_rows(expand(args.meshes), levels, seeds, methods, args.sharp)
    print(f"# sharp edges: clean dihedral >= {args.sharp:g} deg; mean metrics over seeds "
          f"{seeds}; median seconds; lap* = uniform Laplacian at its best iteration count")
    print()
    print(feature_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
