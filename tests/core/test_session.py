"""Sessions: JSON round trip, integrity checks, and loading reproduces the numbers."""

import csv
import json
import shutil
import subprocess
import sys
import warnings

import pytest
from conftest import icosphere

from carpal_denoise.cli.main import main
from carpal_denoise.evaluation.pipeline import evaluate
from carpal_denoise.experiments.session import (
    MethodSpec,
    Session,
    SessionWarning,
    compare_results,
    file_sha256,
    load_session,
    parse_methods,
    save_session,
)
from carpal_denoise.mesh.io import write_mesh
from carpal_denoise.mesh.validate import MeshError


@pytest.fixture
def sphere_file(tmp_path):
    return write_mesh(tmp_path / "sphere.ply", *icosphere(2))


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "carpal_denoise", *map(str, args)],
                          capture_output=True, text=True)


def test_round_trip_keeps_everything(tmp_path, sphere_file):
    s = Session.for_run(sphere_file, noise_level=0.4, noise_model="hadamard", seed=7,
                        methods=[MethodSpec("ours", "paper", {"outer_iterations": 2})])
    path = save_session(tmp_path / "s.json", s)
    obj = json.loads(path.read_text())  # strict JSON
    assert obj["format"] == "carpal-denoise-session" and obj["version"] == 1
    assert obj["meshes"][0]["sha256"] == file_sha256(sphere_file)
    assert obj["meshes"][0]["relative"] == "sphere.ply"
    assert obj["noise"] == {"model": "hadamard", "levels": [0.4], "seeds": [7]}
    assert {"numpy", "scipy", "python", "carpal-denoise"} <= set(obj["packages"])
    # every parameter is stored, not only the overrides
    assert obj["methods"][0]["params"]["outer_iterations"] == 2
    assert obj["methods"][0]["params"]["cg_tol"] == 1e-10
    t = load_session(path)
    assert t.mesh.path == str(sphere_file.resolve())
    assert (t.noise_model, t.noise_level, t.seed) == ("hadamard", 0.4, 7)
    assert t.methods[0].resolve() == s.methods[0].resolve()


def test_loaded_session_gives_identical_numbers(tmp_path, sphere_file):
    spec = MethodSpec("ours", "default", {"outer_iterations": 3, "rhs": "previous"})
    s = Session.for_run(sphere_file, noise_level=0.5, seed=3, methods=[spec])
    row, _ = evaluate(s.case(), spec.name, preset=spec.preset, overrides=spec.params)
    s.results = [row]
    save_session(tmp_path / "s.json", s)
    t = load_session(tmp_path / "s.json")
    m = t.methods[0]
    row2, _ = evaluate(t.case(), m.name, preset=m.preset, overrides=m.params)
    for key in ("Eo_deg", "Ef", "Q", "mean_dist", "hausdorff", "params"):
        assert row2[key] == row[key]
    matched, diffs = compare_results(t.results, [row2])
    assert matched == 1 and diffs == []
    # and a different seed is detected as a difference
    other, _ = evaluate(Session.for_run(sphere_file, noise_level=0.5, seed=4, methods=[spec]).case(),
                        spec.name, overrides=spec.params)
    other["seed"] = 3
    assert compare_results(t.results, [other])[1]


def test_cli_run_save_then_load_reproduces_csv(tmp_path, sphere_file):
    a, b, sess = tmp_path / "a.csv", tmp_path / "b.csv", tmp_path / "run.json"
    assert main(["run", str(sphere_file), "--noise", "0.6", "--seed", "2", "--method", "ours",
                 "--set", "outer_iterations=2", "--csv", str(a), "--save-session", str(sess),
                 "--quiet"]) == 0
    r = run_cli("run", "--session", sess, "--csv", b)
    assert r.returncode == 0, r.stderr
    assert "reproduced the stored result" in r.stderr
    ra, rb = (list(csv.DictReader(p.open())) for p in (a, b))
    for row in ra + rb:
        del row["seconds"]  # wall time, the only column allowed to differ
    assert ra == rb
    assert json.loads(rb[0]["params"])["outer_iterations"] == 2 and rb[0]["seed"] == "2"


def test_session_follows_a_moved_folder(tmp_path, sphere_file):
    src = tmp_path / "a"
    src.mkdir()
    shutil.move(sphere_file, src / "sphere.ply")
    save_session(src / "s.json", Session.for_run(src / "sphere.ply", noise_level=0.5,
                                                 methods=[MethodSpec("none")]))
    shutil.move(src, tmp_path / "b")
    t = load_session(tmp_path / "b" / "s.json")
    assert t.mesh.path == str((tmp_path / "b" / "sphere.ply").resolve())


def test_changed_mesh_is_refused(tmp_path, sphere_file):
    save_session(tmp_path / "s.json", Session.for_run(sphere_file, noise_level=0.5,
                                                      methods=[MethodSpec("none")]))
    write_mesh(sphere_file, *icosphere(1))
    with pytest.raises(MeshError, match="changed since the session was saved"):
        load_session(tmp_path / "s.json")
    assert load_session(tmp_path / "s.json", verify=False).mesh.path
    r = run_cli("run", "--session", tmp_path / "s.json")
    assert r.returncode == 2 and r.stderr.startswith("error: ") and "Traceback" not in r.stderr


def test_other_package_versions_warn(tmp_path, sphere_file):
    s = Session.for_run(sphere_file, noise_level=0.5, methods=[MethodSpec("none")])
    s.packages = {**s.packages, "numpy": "0.0.1", "carpal-denoise-commit": "abc"}
    save_session(tmp_path / "s.json", s)
    with pytest.warns(SessionWarning) as caught:
        load_session(tmp_path / "s.json")
    text = " ".join(str(w.message) for w in caught)
    assert "numpy 0.0.1" in text and "carpal-denoise-commit abc" in text


@pytest.mark.parametrize("edit, needle", [
    (lambda o: o.update(format="x"), "not a carpal-denoise session"),
    (lambda o: o["methods"][0].update(name="nope"), "unknown method"),
    (lambda o: o["methods"][0]["params"].update(outer_iterations=0), "outside its range"),
    (lambda o: o["methods"][0].update(preset="fast"), "no preset"),
    (lambda o: o.update(meshes=[]), "no meshes"),
    (lambda o: o["noise"].update(model="pink"), "unknown noise model"),
])
def test_bad_sessions_name_the_problem(tmp_path, sphere_file, edit, needle):
    save_session(tmp_path / "s.json", Session.for_run(sphere_file, noise_level=0.5,
                                                      methods=[MethodSpec("ours")]))
    obj = json.loads((tmp_path / "s.json").read_text())
    edit(obj)
    (tmp_path / "s.json").write_text(json.dumps(obj))
    with pytest.raises(MeshError, match=needle):
        load_session(tmp_path / "s.json")


def test_cli_session_errors(tmp_path, sphere_file):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    r = run_cli("run", "--session", bad)
    assert r.returncode == 2 and "not valid JSON" in r.stderr
    s = Session.for_run(sphere_file, noise_level=0.5, methods=[MethodSpec("none")])
    s.packages.pop("carpal-denoise-commit", None)  # others may commit meanwhile: no warning line
    save_session(tmp_path / "s.json", s)
    r = run_cli("run", sphere_file, "--session", tmp_path / "s.json")
    assert r.returncode == 2 and "remove INPUT" in r.stderr
    r = run_cli("run", "--session", tmp_path / "s.json", "--method", "ours")
    assert r.returncode == 2 and "no method 'ours'" in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")


def test_scan_session_has_no_noise(tmp_path, sphere_file):
    s = Session.for_run(sphere_file, methods=[MethodSpec("none")])
    save_session(tmp_path / "s.json", s)
    t = load_session(tmp_path / "s.json")
    assert t.noise_level is None and not t.case().has_truth


def test_parse_methods():
    assert [s.key for s in parse_methods("none, ours:paper")] == ["none", "ours:paper"]
    assert parse_methods("all")[0].name == "none"
    every = parse_methods("all,ours:paper")
    assert every[-1].key == "ours:paper" and len(every) == len(parse_methods("all")) + 1
    with pytest.raises(MeshError, match="listed twice"):
        parse_methods("all,ours")
    with pytest.raises(MeshError, match="listed twice"):
        parse_methods("ours,ours")
    with pytest.raises(MeshError, match="no preset"):
        parse_methods("ours:fast")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert MethodSpec("ours", "paper", label="tuned").row_preset == "tuned"
