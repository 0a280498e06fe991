"""bench on Dask distributed: same rows as in-process, streaming CSV, resume, and faults on
a real `dask scheduler` with `dask worker` processes on 127.0.0.1 (no mocks)."""

import csv
import json
import os
import signal
import subprocess
import sys
import time

import pytest
from conftest import icosphere

import carpal_denoise.experiments.bench as bench
from carpal_denoise.evaluation.pipeline import CSV_COLUMNS
from carpal_denoise.experiments.bench import BenchConfig, run_bench
from carpal_denoise.experiments.session import parse_methods
from carpal_denoise.mesh.io import write_mesh
from carpal_denoise.mesh.validate import MeshError

CHEAP = "none,ours"
BUT_SECONDS = [c for c in CSV_COLUMNS if c != "seconds"]


@pytest.fixture
def mesh(tmp_path):
    return write_mesh(tmp_path / "ball.ply", *icosphere(3))


def read_rows(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert all(len(r) == len(CSV_COLUMNS) for r in rows[1:])
    return [dict(zip(CSV_COLUMNS, r, strict=True)) for r in rows[1:]]


def ident(row):
    return (row["model"], row["noise_level"], row["seed"], row["method"], row["preset"])


def without_seconds(rows):
    return sorted(tuple(r[c] for c in BUT_SECONDS) for r in rows)


def cli(*args):
    return [sys.executable, "-m", "carpal_denoise", *map(str, args)]


# ------------------------------------------------------------ in-process and LocalCluster
def test_local_cluster_rows_equal_in_process_rows_but_seconds(tmp_path, mesh):
    cfg = BenchConfig([mesh], levels=[0.5], seeds=2, methods=parse_methods(CHEAP),
                      tune=True, tune_budget=3)
    a = run_bench(cfg, jobs=1, csv=tmp_path / "a.csv", progress=False)
    b = run_bench(cfg, jobs=2, csv=tmp_path / "b.csv", progress=False)
    assert len(a.rows) == len(b.rows) == 6 and not a.failures and not b.failures
    ra, rb = read_rows(tmp_path / "a.csv"), read_rows(tmp_path / "b.csv")
    assert [ident(r) for r in ra] == [ident(r) for r in rb]  # the same fixed order
    assert without_seconds(ra) == without_seconds(rb)
    assert [r["seconds"] for r in ra] != [r["seconds"] for r in rb]  # really two runs


def test_rows_are_on_disk_as_they_finish_and_resume_runs_only_the_missing(tmp_path, mesh, monkeypatch):
    out = tmp_path / "runs.csv"
    cfg = BenchConfig([mesh], levels=[0.5], seeds=3, methods=parse_methods(CHEAP))
    full = _as_read(run_bench(cfg, jobs=1, progress=False).rows)
    real, calls = bench.evaluate, []

    def interrupted_after_4(case, method, **kw):
        if len(calls) == 4:
            raise KeyboardInterrupt
        calls.append((case.seed, method))
        return real(case, method, **kw)

    monkeypatch.setattr(bench, "evaluate", interrupted_after_4)
    with pytest.raises(KeyboardInterrupt):
        run_bench(cfg, jobs=1, csv=out, progress=False)
    assert len(read_rows(out)) == 4  # every finished row, whole, before the interruption
    with out.open("a") as fh:  # as if the writer had died inside a line
        fh.write("ball,642,1280,normal,0.5,2,ou")
    calls.clear()
    monkeypatch.setattr(bench, "evaluate", lambda case, method, **kw: (calls.append((case.seed, method)),
                                                                      real(case, method, **kw))[1])
    notes = []
    res = run_bench(cfg, jobs=1, csv=out, resume=True, progress=False, log=notes.append)
    assert len(calls) == 2 and res.resumed == 4  # only the missing runs
    assert any("partial last line" in n for n in notes)
    rows = read_rows(out)
    assert [ident(r) for r in rows] == [ident(r) for r in full]  # rewritten in the fixed order
    assert without_seconds(rows) == without_seconds(full)
    calls.clear()
    again = run_bench(cfg, jobs=1, csv=out, resume=True, progress=False)
    assert calls == [] and len(again.rows) == 6  # the summary still sees every row


def _as_read(rows):
    """Rows as their CSV cells."""
    from carpal_denoise.evaluation.pipeline import format_row

    return [dict(zip(CSV_COLUMNS, format_row(r), strict=True)) for r in rows]


def test_resume_refuses_a_csv_of_another_file_with_the_same_name(tmp_path, mesh):
    out = tmp_path / "runs.csv"
    cfg = BenchConfig([mesh], levels=[0.5], seeds=1, methods=parse_methods("none"))
    run_bench(cfg, jobs=1, csv=out, progress=False)
    write_mesh(mesh, *icosphere(2))  # same name, other bytes
    with pytest.raises(MeshError, match="made from another file"):
        run_bench(cfg, jobs=1, csv=out, resume=True, progress=False)


def test_resume_with_tuning_reuses_the_tuned_values_in_the_csv(tmp_path, mesh):
    out = tmp_path / "runs.csv"
    cfg = BenchConfig([mesh], levels=[0.5], seeds=2, methods=parse_methods("ours"), tune=True,
                      tune_budget=3)
    run_bench(cfg, jobs=1, csv=out, progress=False)
    rows = read_rows(out)
    kept = [r for r in rows if not (r["preset"] == "tuned" and r["seed"] == "1")]
    with out.open("w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(CSV_COLUMNS)
        w.writerows([r[c] for c in CSV_COLUMNS] for r in kept)
    notes = []
    res = run_bench(cfg, jobs=1, csv=out, resume=True, progress=False, log=notes.append)
    assert any("uses the tuned values in" in n for n in notes)  # no second search
    assert without_seconds(read_rows(out)) == without_seconds(rows) and len(res.rows) == 4


def test_a_run_that_raises_on_a_dask_worker_is_an_error_row(tmp_path, mesh, monkeypatch):
    from distributed import LocalCluster

    real = bench.evaluate

    def flaky(case, method, **kw):
        if method == "ours" and case.seed == 1:
            raise RuntimeError("solver exploded")
        return real(case, method, **kw)

    monkeypatch.setattr(bench, "evaluate", flaky)  # the workers are threads of this process
    cfg = BenchConfig([mesh], levels=[0.5], seeds=2, methods=parse_methods(CHEAP))
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, protocol="tcp", host="127.0.0.1",
                      dashboard_address="127.0.0.1:0") as c:
        res = run_bench(cfg, scheduler=c.scheduler_address, csv=tmp_path / "r.csv", progress=False)
    assert len(res.rows) == 4 and len(res.failures) == 1
    (bad,) = [r for r in read_rows(tmp_path / "r.csv") if r["Ef"] == ""]
    assert bad["seed"] == "1" and "solver exploded" in json.loads(bad["params"])["_error"]


# ------------------------------------------------------------ a real cluster
def _wait(pred, timeout, what):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


class Cluster:
    """A `dask scheduler` and `dask worker` processes on 127.0.0.1; each stopped by its PID."""

    def __init__(self, tmp_path, workers):
        self.tmp = tmp_path
        self.file = tmp_path / "scheduler.json"
        self.procs = []
        self.scheduler = self._start("scheduler", ["distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                                                   "--port", "0", "--no-dashboard",
                                                   "--scheduler-file", self.file])
        _wait(self.file.is_file, 60, "the scheduler file")
        self.workers = [self._start(f"worker{i}", ["distributed.cli.dask_worker", "--scheduler-file",
                                                   self.file, "--nthreads", "1", "--no-nanny",
                                                   "--host", "127.0.0.1", "--no-dashboard"])
                        for i in range(workers)]
        from distributed import Client

        with Client(scheduler_file=str(self.file), timeout="30s") as c:
            c.wait_for_workers(workers, timeout=60)

    def _start(self, name, args):
        log = (self.tmp / f"{name}.log").open("w")
        p = subprocess.Popen([sys.executable, "-m", *map(str, args)], stdout=log, stderr=log)
        self.procs.append(p)
        return p

    def stop(self):
        for p in self.procs:
            if p.poll() is None:
                os.kill(p.pid, signal.SIGKILL)
            p.wait(timeout=30)


@pytest.fixture
def cluster(tmp_path, request):
    c = Cluster(tmp_path, request.param)
    try:
        yield c
    finally:
        c.stop()


def _bench_until(args, out, rows, tmp_path):
    """Start `bench` in a child process; return it once ``out`` has ``rows`` rows."""
    err = (tmp_path / "bench.err").open("w")
    p = subprocess.Popen(cli(*args), stdout=subprocess.DEVNULL, stderr=err)
    try:
        _wait(lambda: out.is_file() and len(out.read_text().splitlines()) > rows or p.poll() is not None,
              120, f"{rows} rows in {out}")
    except BaseException:
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        raise
    return p


SEEDS = 8
SWEEP = ["--noise", "0.5", "--seeds", str(SEEDS), "--methods", CHEAP]  # 8 quick runs, 8 of ~0.5 s


@pytest.fixture
def big(tmp_path):
    return write_mesh(tmp_path / "big.ply", *icosphere(4))


@pytest.mark.slow
@pytest.mark.parametrize("cluster", [2], indirect=True)
def test_a_killed_worker_s_runs_are_redone_and_every_row_appears_once(tmp_path, big, cluster):
    out = tmp_path / "runs.csv"
    p = _bench_until(["bench", big, *SWEEP, "--scheduler-file", cluster.file, "--csv", out, "--quiet"],
                     out, 3, tmp_path)
    try:
        assert p.poll() is None, (tmp_path / "bench.err").read_text()
        before = len(read_rows(out))
        os.kill(cluster.workers[0].pid, signal.SIGKILL)  # mid-run: the sweep is not done
        assert p.wait(timeout=120) == 0, (tmp_path / "bench.err").read_text()
    finally:
        if p.poll() is None:
            os.kill(p.pid, signal.SIGKILL)
            p.wait()
    assert cluster.workers[0].wait(timeout=10) == -signal.SIGKILL and before < 2 * SEEDS
    rows = read_rows(out)
    assert len(rows) == len({ident(r) for r in rows}) == 2 * SEEDS
    assert not [r for r in rows if "_error" in json.loads(r["params"])]
    inline = run_bench(BenchConfig([big], levels=[0.5], seeds=SEEDS, methods=parse_methods(CHEAP)),
                       jobs=1, progress=False)
    assert without_seconds(rows) == without_seconds(_as_read(inline.rows))


@pytest.mark.slow
@pytest.mark.parametrize("cluster", [1], indirect=True)
def test_losing_the_scheduler_is_one_error_line_and_the_rows_stay_for_resume(tmp_path, big, cluster):
    out = tmp_path / "runs.csv"
    p = _bench_until(["bench", big, *SWEEP, "--scheduler-file", cluster.file, "--csv", out, "--quiet"],
                     out, 3, tmp_path)
    try:
        assert p.poll() is None, (tmp_path / "bench.err").read_text()
        os.kill(cluster.scheduler.pid, signal.SIGKILL)
        assert p.wait(timeout=60) == 2
    finally:
        if p.poll() is None:
            os.kill(p.pid, signal.SIGKILL)
            p.wait()
    lines = (tmp_path / "bench.err").read_text().strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: lost the Dask scheduler"), lines
    kept = read_rows(out)  # a valid CSV of whole rows
    assert 3 <= len(kept) < 2 * SEEDS
    r = subprocess.run(cli("bench", big, *SWEEP, "--jobs", "1", "--csv", out, "--resume"),
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert f"{len(kept)} rows already there" in r.stderr
    rows = read_rows(out)
    assert len(rows) == len({ident(r) for r in rows}) == 2 * SEEDS
    assert "| ours | default |" in r.stdout  # the summary covers the whole CSV
