"""bench on Dask (issue 15): throughput with 1 worker against 2, and the memory of a worker.

1. Throughput: the same sweep (real bones, several methods, seeds) run in this process
   (``--jobs 1``) and on local Dask clusters of 1 and 2 single-threaded workers, started
   beforehand and warmed up (every method once per worker), interleaved over rounds.
   Reported: wall seconds of the sweep, runs per second, the load average around each.
2. Memory: one worker runs each method once on a large mesh (618k vertices); its
   resident memory is sampled every 0.1 s (psutil): after the mesh arrived, and the peak
   during the run.

Usage::

    python benchmarks/bench_cluster.py [--rounds 3] [--methods none,ours,...] [--skip-memory]
                                       [--large PATH] [--memory-methods none,ours]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def sweep(meshes, methods, seeds, **where) -> tuple[float, int, float]:
    from carpal_denoise.experiments.bench import BenchConfig, run_bench
    from carpal_denoise.experiments.session import parse_methods
    from carpal_denoise.runtime import limit_blas_threads

    limit_blas_threads()  # as the CLI does
    cfg = BenchConfig([str(m) for m in meshes], levels=[0.5], seeds=seeds, methods=parse_methods(methods))
    t0 = time.perf_counter()
    res = run_bench(cfg, progress=False, **where)
    wall = time.perf_counter() - t0
    assert not res.failures, res.failures[0].error
    return wall, len(res.rows), sum(r["seconds"] for r in res.rows)


def throughput(args) -> None:
    from distributed import LocalCluster

    meshes = [DATA / "bones" / n for n in args.bones.split(",")]
    clusters = {}
    for n in (1, 2):
        clusters[n] = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                   dashboard_address="127.0.0.1:0", silence_logs=50)
    modes = {"in-process (--jobs 1)": {"jobs": 1},
             "Dask, 1 worker": {"scheduler": clusters[1].scheduler_address},
             "Dask, 2 workers": {"scheduler": clusters[2].scheduler_address}}
    try:
        for where in modes.values():  # warm-up: imports and first runs of every method
            sweep(meshes[:1], args.methods, 1, **where)
        times = {m: [] for m in modes}
        method_s = {m: [] for m in modes}
        loads = {m: [] for m in modes}
        names = list(modes)
        for r in range(args.rounds):
            order = names[r % 3:] + names[:r % 3]
            for m in order:
                before = load()
                wall, n, busy = sweep(meshes, args.methods, args.seeds, **modes[m])
                times[m].append(wall)
                method_s[m].append(busy / n)
                loads[m].append(f"{before} -> {load()}")
                print(f"round {r} {m}: {n} runs in {wall:.1f} s (load {loads[m][-1]})", flush=True)
    finally:
        for c in clusters.values():
            c.close()
    base = statistics.median(times["Dask, 1 worker"])
    print(f"\nsweep: {len(meshes)} bones x 1 level x {args.seeds} seeds x {args.methods} = {n} runs\n")
    print("| where | runs | wall s (median) | min–max | runs / s | vs 1 worker | method s per run "
          "(median) |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for m in names:
        med = statistics.median(times[m])
        print(f"| {m} | {n} | {med:.1f} | {min(times[m]):.1f}–{max(times[m]):.1f} | {n / med:.2f} | "
              f"{base / med:.2f}x | {statistics.median(method_s[m]):.2f} |")


def _sample(proc, peak: list, stop: threading.Event) -> None:
    while not stop.is_set():
        peak[0] = max(peak[0], proc.memory_info().rss)
        time.sleep(0.1)


def memory(args) -> None:
    import psutil
    from distributed import Client, LocalCluster

    from carpal_denoise.experiments.bench import BenchConfig, run_bench
    from carpal_denoise.experiments.session import parse_methods

    cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address="127.0.0.1:0", silence_logs=50, memory_limit=0)
    client = Client(cluster)
    try:
        (pid,) = client.run(os.getpid).values()
        proc = psutil.Process(pid)
        idle = proc.memory_info().rss
        print(f"\nworker at rest: {idle / 2**20:.0f} MiB; client: "
              f"{psutil.Process().memory_info().rss / 2**20:.0f} MiB; load {load()}")
        print("\n| method | worker RSS before (MiB) | worker peak RSS (MiB) | run s | load |")
        print("|---|---:|---:|---:|---|")
        for method in args.memory_methods.split(","):
            peak, stop = [0], threading.Event()

            before = proc.memory_info().rss
            t = threading.Thread(target=_sample, args=(proc, peak, stop), daemon=True)
            t.start()
            cfg = BenchConfig([str(args.large)], levels=[0.5], seeds=1, methods=parse_methods(method))
            res = run_bench(cfg, scheduler=cluster.scheduler_address, progress=False)
            stop.set()
            t.join()
            row = res.rows[0]
            print(f"| {method} ({row['vertices']:,} V) | {before / 2**20:.0f} | {peak[0] / 2**20:.0f} | "
                  f"{row['seconds']:.1f} | {load()} |", flush=True)
    finally:
        client.close()
        cluster.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--bones", default="ControlSample1_R_Lunate.ply")
    p.add_argument("--methods", default="ours")
    p.add_argument("--seeds", type=int, default=6)
    p.add_argument("--skip-throughput", action="store_true")
    p.add_argument("--skip-memory", action="store_true")
    p.add_argument("--large", default=str(DATA / "large" / "MC3_loop2_618k.ply"))
    p.add_argument("--memory-methods", default="none,ours")
    args = p.parse_args()
    print(f"cores {os.cpu_count()}, load {load()}")
    if not args.skip_throughput:
        throughput(args)
    if not args.skip_memory:
        memory(args)


if __name__ == "__main__":
    sys.exit(main())
