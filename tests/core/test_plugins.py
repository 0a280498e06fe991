"""A method from a separately installed package, built and installed with pip here.

The plug-in project (tests/plugin_project.py) offers ``theirs`` and a ``broken`` entry
point whose module raises ImportError.  With its install folder on PYTHONPATH the real
command line must list, run and benchmark ``theirs``, name ``broken`` in one
``warning:`` line, and keep every other method working.
"""

from __future__ import annotations

import csv
import json

import pytest
from plugin_project import BROKEN, BROKEN_MODULE, PLUGIN, cli, install_plugin

from carpal_denoise.mesh.io import default_mesh_path

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    return install_plugin(tmp_path_factory.mktemp("plugin"))


def warning_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("warning:")]


def assert_broken_reported_once(stderr: str) -> None:
    lines = warning_lines(stderr)
    assert len(lines) == 1, stderr
    assert f"{BROKEN!r}" in lines[0] and BROKEN_MODULE in lines[0] and "ImportError" in lines[0]
    assert "Traceback" not in stderr and "PluginWarning" not in stderr, stderr


def test_the_plugin_is_installed_as_a_distribution(site):
    dist = next(site.glob("carpal_denoise_theirs-*.dist-info"))
    entry_points = (dist / "entry_points.txt").read_text()
    assert "[carpal_denoise.methods]" in entry_points and "theirs = carpal_theirs:THEIRS" in entry_points


def test_methods_lists_the_plugin_and_names_the_broken_one(site, tmp_path):
    done = cli("methods", site=site, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert_broken_reported_once(done.stderr)
    out = done.stdout
    assert f"{PLUGIN} — Theirs (umbrella plug-in)" in out
    assert "--set steps (int) [1, 50] default=4" in out and "--set step (float) [0.05, 1] default=0.5" in out
    assert "preset strong: steps=12" in out
    for name in ("none", "ours", "laplacian", "bnf", "gnf"):  # the others are all there
        assert f"\n{name} — " in "\n" + out
    assert f"\n{BROKEN} — " not in "\n" + out
    # without the plug-in folder: no warning, no theirs
    plain = cli("methods", site=tmp_path, cwd=tmp_path)
    assert plain.returncode == 0 and not warning_lines(plain.stderr)
    assert f"{PLUGIN} — " not in plain.stdout


def test_run_uses_the_plugin_and_its_parameters(site, tmp_path):
    bone = default_mesh_path()
    rows = {}
    for method, extra in [(PLUGIN, ["--set", "steps=3", "--set", "step=0.6"]), ("none", []),
                          ("ours", ["--preset", "default"])]:
        table = tmp_path / f"{method}.csv"
        done = cli("run", bone, "--noise", "0.5", "--seed", "2", "--method", method, *extra,
                   "--csv", table, "--quiet", site=site, cwd=tmp_path)
        assert done.returncode == 0, done.stderr
        assert_broken_reported_once(done.stderr)
        rows[method] = next(csv.DictReader(table.open()))
    row = rows[PLUGIN]
    assert row["method"] == PLUGIN and row["iterations"] == "3"
    assert json.loads(row["params"]) == {"steps": 3, "step": 0.6}
    # it denoises: the face-normal error drops well below the noisy input's
    assert float(row["Eo_deg"]) < 0.5 * float(rows["none"]["Eo_deg"])
    assert float(rows["ours"]["Eo_deg"]) < 0.5 * float(rows["none"]["Eo_deg"])
    # a preset of the plug-in, and a bad value of its parameter (exit 2, one line)
    done = cli("run", bone, "--noise", "0.5", "--method", PLUGIN, "--preset", "strong",
               "--csv", tmp_path / "strong.csv", "--quiet", site=site, cwd=tmp_path)
    assert done.returncode == 0
    assert next(csv.DictReader((tmp_path / "strong.csv").open()))["iterations"] == "12"
    done = cli("run", bone, "--noise", "0.5", "--method", PLUGIN, "--set", "steps=99",
               site=site, cwd=tmp_path)
    assert done.returncode == 2
    assert done.stderr.splitlines()[-1].startswith("error: parameter steps=99 is outside its range")


def test_running_the_broken_plugin_is_a_usage_error_that_names_it(site, tmp_path):
    done = cli("run", default_mesh_path(), "--method", BROKEN, site=site, cwd=tmp_path)
    assert done.returncode == 2
    last = done.stderr.splitlines()[-1]
    assert last.startswith(f"error: method {BROKEN!r} failed to load") and "ImportError" in last
    assert "Traceback" not in done.stderr


def test_bench_runs_the_plugin_in_worker_processes(site, tmp_path):
    table = tmp_path / "bench.csv"
    done = cli("bench", default_mesh_path(), "--noise", "0.5", "--seeds", "2",
               "--methods", f"{PLUGIN},{PLUGIN}:strong,laplacian", "--jobs", "2", "--csv", table,
               site=site, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert_broken_reported_once(done.stderr)  # the workers do not repeat it
    rows = list(csv.DictReader(table.open()))
    got = sorted((r["method"], r["preset"], r["seed"]) for r in rows)
    assert got == sorted((m, p, s) for m, p in [(PLUGIN, "default"), (PLUGIN, "strong"),
                                                ("laplacian", "default")] for s in "01")
    assert all(r["Eo_deg"] and float(r["Eo_deg"]) < 20 for r in rows)
    assert "| theirs | default |" in done.stdout and "| theirs | strong |" in done.stdout
