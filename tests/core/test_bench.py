"""The benchmark: rows equal `run` rows, failures are rows, tuning, scans, summary, CLI."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import icosphere

import carpal_denoise.experiments.bench as bench
from carpal_denoise.evaluation.pipeline import CSV_COLUMNS, evaluate, load_case
from carpal_denoise.experiments.bench import BenchConfig, Record, run_bench, summary_latex, summary_markdown
from carpal_denoise.experiments.session import parse_methods
from carpal_denoise.experiments.tune import TUNE_SEED
from carpal_denoise.mesh.io import write_mesh
from carpal_denoise.mesh.validate import MeshError

CHEAP = "none,ours"


@pytest.fixture
def meshes(tmp_path):
    a = write_mesh(tmp_path / "ball.ply", *icosphere(2))
    b = write_mesh(tmp_path / "small.ply", *icosphere(1, radius=2.0))
    return a, b


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "carpal_denoise", *map(str, args)],
                          capture_output=True, text=True)


def _same(a, b, keys=("Eo_deg", "Ef", "Q", "mean_dist", "hausdorff", "volume_change", "flipped",
                      "params", "iterations")):
    return all(a[k] == b[k] for k in keys)


def test_every_combination_once_and_equal_to_run(meshes):
    cfg = BenchConfig(meshes, levels=[0.3, 0.6], seeds=2, methods=parse_methods(CHEAP))
    res = run_bench(cfg, jobs=1, progress=False)
    assert len(res.rows) == 2 * 2 * 2 * 2 and not res.failures
    assert all(tuple(r) == CSV_COLUMNS for r in res.rows)
    combos = {(r["model"], r["noise_level"], r["seed"], r["method"]) for r in res.rows}
    assert len(combos) == 16
    row = next(r for r in res.rows if r["model"] == "small" and r["noise_level"] == 0.6
               and r["seed"] == 1 and r["method"] == "ours")
    ref, _ = evaluate(load_case(meshes[1], noise=0.6, seed=1), "ours")
    assert _same(row, ref)


def test_a_failing_method_is_a_row_not_a_crash(meshes, monkeypatch):
    real = bench.evaluate

    def flaky(case, method, **kw):
        if method == "ours" and case.seed == 1:
            raise RuntimeError("solver exploded")
        return real(case, method, **kw)

    monkeypatch.setattr(bench, "evaluate", flaky)
    notes = []
    cfg = BenchConfig(meshes[:1], levels=[0.5], seeds=2, methods=parse_methods(CHEAP))
    res = run_bench(cfg, jobs=1, progress=False, log=notes.append)
    assert len(res.rows) == 4 and len(res.failures) == 1
    bad = res.failures[0].row
    assert tuple(bad) == CSV_COLUMNS and np.isnan(bad["Ef"]) and bad["seed"] == 1
    assert "solver exploded" in json.loads(bad["params"])["_error"]
    assert any("solver exploded" in n for n in notes)
    md = summary_markdown(res)
    assert "(1/2 ok)" in md and "ours/default failed on 1/2 runs: RuntimeError: solver exploded" in md


def test_tuning_adds_tuned_rows_scored_on_other_seeds(meshes):
    cfg = BenchConfig(meshes[:1], levels=[0.5], seeds=2, methods=parse_methods(CHEAP),
                      tune=True, tune_budget=6)
    res = run_bench(cfg, jobs=1, progress=False)
    presets = [(r["method"], r["preset"]) for r in res.rows]
    assert presets.count(("ours", "tuned")) == 2 and ("none", "tuned") not in presets
    (t,) = res.tuned  # none has no parameters: not tuned
    assert t["method"] == "ours" and t["evaluations"] <= 6 and t["seed"] == TUNE_SEED
    assert TUNE_SEED not in {r["seed"] for r in res.rows}
    tuned_row = next(r for r in res.rows if r["preset"] == "tuned")
    assert json.loads(tuned_row["params"]) == json.loads(json.dumps(t["params"]))
    md = summary_markdown(res)
    assert "## Tuned parameters" in md and f"noise seed {TUNE_SEED}" in md


def test_tuning_seed_must_differ_from_evaluation_seeds(meshes):
    cfg = BenchConfig(meshes[:1], levels=[0.5], seeds=[0, TUNE_SEED], methods=parse_methods("ours"),
                      tune=True)
    with pytest.raises(MeshError, match="tuning seed"):
        run_bench(cfg)


def test_scan_reports_quality_and_displacement_only(meshes):
    cfg = BenchConfig(meshes[:1], seeds=3, methods=parse_methods(CHEAP), scan=True)
    res = run_bench(cfg, jobs=1, progress=False)
    assert len(res.rows) == 2  # one run per method: no seeds without injected noise
    for rec in res.records:
        assert np.isnan(rec.row["Ef"]) and np.isnan(rec.row["Eo_deg"]) and rec.row["Q"] > 0.5
        assert rec.row["noise_level"] == "" and rec.displacement is not None
    none, ours = res.records
    assert none.displacement["max"] == 0.0 and ours.displacement["mean"] > 0
    md = summary_markdown(res)
    assert "no ground truth" in md and "displacement from input" in md and "Ef" not in md.split(
        "## Table 2")[0].split("|---")[0]
    with pytest.raises(MeshError, match="needs ground truth"):
        run_bench(BenchConfig(meshes[:1], methods=parse_methods("ours"), scan=True, tune=True))


def _rec(method, seed, eo, ef, q, preset="default"):
    row = dict.fromkeys(CSV_COLUMNS, "")
    row.update(model="m", vertices=10, faces=16, noise_model="normal", noise_level=0.5, seed=seed,
               method=method, preset=preset, Eo_deg=eo, Ef=ef, Q=q, seconds=0.1, iterations=5)
    return Record(row)


def test_summary_marks_the_best_mean_and_not_the_input():
    recs = [_rec("none", 0, 1.0, 0.01, 0.60), _rec("none", 1, 1.0, 0.01, 0.60),
            _rec("a", 0, 10.0, 0.20, 0.70), _rec("a", 1, 12.0, 0.30, 0.72),
            _rec("b", 0, 20.0, 0.10, 0.90), _rec("b", 1, 22.0, 0.12, 0.80)]
    res = bench.BenchResult(BenchConfig(["x"], seeds=2), recs)
    md = summary_markdown(res)
    table1 = md.split("## Table 2")[0]
    lines = {ln.split("|")[1].strip(): ln for ln in table1.splitlines() if ln.startswith("| ")}
    assert "**11.00 ± 1.41**" in lines["a"] and "**0.7100 ± 0.0141**" in lines["a"]
    assert "**0.1100 ± 0.0141**" in lines["b"] and "**" not in lines["none"]
    assert "over 2 seeds 0–1" in md
    tex = summary_latex(res)
    assert r"\textbf{11.00 $\pm$ 1.41}" in tex and r"\begin{tabular}" in tex
    # Table 2: seconds per iteration 0.1 / 5
    assert "| a | default | 0.02 | 0.02 ± 0 | 5 | 0.1 | 2 |" in md
    assert "lead 10 > paired spread 0 over 2 seeds — marked" in md
    assert "paired spread (sd over seeds of their per-seed difference)" in tex


def test_summary_does_not_mark_a_lead_within_the_paired_spread():
    # Eo: a leads b by 0.23 on average but loses on seed 1 (paired sd 1.1): no bold.
    # Ef: b leads a by 0.1 on every seed: bold.
    recs = [_rec("a", 0, 10.0, 0.20, 0.7), _rec("a", 1, 12.0, 0.21, 0.7), _rec("a", 2, 11.0, 0.22, 0.7),
            _rec("b", 0, 10.5, 0.10, 0.7), _rec("b", 1, 11.0, 0.11, 0.7), _rec("b", 2, 12.2, 0.12, 0.7)]
    md = summary_markdown(bench.BenchResult(BenchConfig(["x"], seeds=3), recs))
    table1 = md.split("## Table 2")[0]
    lines = {ln.split("|")[1].strip(): ln for ln in table1.splitlines() if ln.startswith("| ")}
    eo = [ln.split("|")[3] for ln in (lines["a"], lines["b"])]
    assert not any("**" in c for c in eo), eo
    assert "**0.1100 ± 0.0100**" in lines["b"]
    assert "Q" in md and "**0.7000" not in table1  # equal Q: a tie is never marked
    assert "Eo (deg): a/default over b/default, lead 0.233 ≤ paired spread" in md
    # one seed: nothing can be judged, so nothing is bold, and the caption says why
    one = summary_markdown(bench.BenchResult(BenchConfig(["x"], seeds=1), recs[::3]))
    assert "**" not in "".join(ln for ln in one.split("## Table 2")[0].splitlines()
                               if ln.startswith("| "))
    assert "one seed: no spread to judge a lead by" in one


def test_cli_bench_writes_csv_and_summaries(tmp_path, meshes):
    out, md, tex = tmp_path / "b.csv", tmp_path / "t.md", tmp_path / "t.tex"
    r = run_cli("bench", meshes[0], "--noise", "0.4", "--seeds", "2", "--methods", CHEAP,
                "--jobs", "1", "--csv", out, "--summary", md)
    assert r.returncode == 0, r.stderr
    rows = list(csv.reader(out.open()))
    assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == 1 + 4
    assert "Table 1" in r.stdout and "ball (162 V / 320 F)" in r.stdout
    assert md.read_text().startswith("## Table 1")
    r = run_cli("bench", meshes[0], "--noise", "0.4", "--seeds", "1", "--methods", "none",
                "--jobs", "1", "--summary", tex, "--quiet")
    assert r.returncode == 0 and r.stdout == "" and r"\toprule" in tex.read_text()


def test_cli_bench_session_reproduces(tmp_path, meshes):
    sess = tmp_path / "bench.json"
    r = run_cli("bench", *meshes, "--noise", "0.5", "--seeds", "2", "--methods", "ours",
                "--tune", "--tune-budget", "4", "--jobs", "1", "--save-session", sess, "--quiet")
    assert r.returncode == 0, r.stderr
    obj = json.loads(sess.read_text())
    assert len(obj["meshes"]) == 2 and obj["tune"]["budget"] == 4 and len(obj["tuned"]) == 2
    assert len(obj["results"]) == 2 * 2 * 2
    r = run_cli("bench", "--session", sess, "--jobs", "1")
    assert r.returncode == 0, r.stderr
    assert "reproduced 8/8 stored results" in r.stderr
    assert "uses the session's tuned values" in r.stderr


@pytest.mark.parametrize("args, needle", [
    (["bench"], "required: MESH"),
    (["bench", "{mesh}", "--seeds", "0"], "at least 1"),
    (["bench", "{mesh}", "--methods", "nope"], "unknown method"),
    (["bench", "{mesh}", "--methods", "ours:fast"], "no preset"),
    (["bench", "{mesh}", "--scan", "--tune"], "needs ground truth"),
    (["bench", "{mesh}", "--scan", "--noise", "0.5"], "not allowed with --scan"),
    (["bench", "{mesh}", "--summary", "{tmp}/x.pdf"], "unsupported output"),
    (["bench", "{tmp}/missing.ply"], "no such file"),
    (["bench", "{mesh}", "--noise", "-1"], "noise level"),
    (["bench", "{mesh}", "--resume"], "--resume needs --csv"),
    (["bench", "{mesh}", "--scheduler-file", "{tmp}/none.json"], "no such scheduler file"),
    (["bench", "{mesh}", "--jobs", "2", "--scheduler", "tcp://127.0.0.1:1"], "not allowed with"),
    (["bench", "{mesh}", "{tmp}/ball.ply"], "two meshes are named 'ball'"),
])
def test_cli_bench_bad_input_exits_2(tmp_path, meshes, args, needle):
    r = run_cli(*[a.format(mesh=meshes[0], tmp=tmp_path) for a in args])
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], r.stderr
