"""Statistics over noise draws in the viewer (issue 17): mean ± sd, the honest best,
CSV rows equal to ``bench``'s, sessions and Tune with several seeds, the script-mode
progress bar on a pseudo-terminal (pytest-qt on a real window, real VTK)."""

from __future__ import annotations

import csv
import math
import re
import subprocess
import sys

import numpy as np
import pytest
from conftest import run_cli_on_pty
from PySide6.QtCore import QSettings, Qt

from carpal_denoise.app.main_window import MainWindow, ViewerOptions
from carpal_denoise.app.state import DrawRow, NoiseSettings
from carpal_denoise.app.table import COLUMNS, SINGLE_MARK, SINGLE_TIP
from carpal_denoise.evaluation.pipeline import CSV_COLUMNS
from carpal_denoise.experiments.bench import BenchConfig, run_bench
from carpal_denoise.experiments.session import MethodSpec

METHODS = "laplacian,ours:default"


def green(px) -> bool:
    """The best brush (#2e7d32), also under a selection tint: green well above red and blue."""
    r, g, b = (int(v) for v in px)
    return g > r + 30 and g > b + 30


def window(qtbot, tmp_path, mesh, *, draws, methods=METHODS, seed=1, wait=True):
    settings = QSettings(str(tmp_path / "settings.ini"), QSettings.Format.IniFormat)
    opts = ViewerOptions(mesh=mesh, noise=NoiseSettings(0.5, "normal", seed, draws), methods=methods,
                         size=(1200, 800))
    win = MainWindow(opts, settings=settings, start=False)
    qtbot.addWidget(win)
    win.show()
    if wait:
        with qtbot.waitSignal(win.all_finished, timeout=120000):
            win.open_mesh(mesh)
    return win


def col(name: str) -> int:
    return [c for c, spec in enumerate(COLUMNS) if spec[0] == name][0]


def cell_pixel(win, row: int, column: int) -> np.ndarray:
    """RGB of the table cell's background (its left edge; numbers are right-aligned)."""
    table = win.table
    idx = table.model().mapFromSource(win.table_model.index(row, column))
    table.scrollTo(idx)
    rect = table.visualRect(idx)
    img = table.viewport().grab().toImage()
    c = img.pixelColor(rect.left() + 3, rect.center().y())
    return np.array([c.red(), c.green(), c.blue()])


def paired(draws: dict, name: str, absolute=False):
    """The rule written out independently: (best, decided) from per-seed rows."""
    vals = {k: {r["seed"]: (abs(r[name]) if absolute else r[name]) for r in rows}
            for k, rows in draws.items() if rows[0]["method"] != "none"}
    order = sorted(vals, key=lambda k: np.mean(list(vals[k].values())))
    best, runner = order[0], order[1]
    d = np.array([vals[runner][s] - vals[best][s] for s in vals[best]])
    return best, bool(d.mean() > d.std(ddof=1))


def test_three_seeds_mean_sd_best_and_csv_equal_to_bench(qtbot, tmp_path, sphere_path):
    arrivals: list[tuple[str, int, str]] = []
    win = window(qtbot, tmp_path, sphere_path, draws=3, wait=False)
    model = win.table_model

    def seen(key, value):
        if isinstance(value, DrawRow):  # the table already has it (the window's handler ran first)
            r = model._keys.index(value.key)
            arrivals.append((value.key, value.index, model.text(r, 0)))

    win.runner.progressed.connect(seen)
    with qtbot.waitSignal(win.all_finished, timeout=120000):
        win.open_mesh(sphere_path)
    st = win.state
    keys = [s.key for s in st.enabled_slots()]
    assert len(keys) == 3 and st.draws.seeds == [1, 2, 3]
    # results arrive one draw at a time, and the row's title counts them
    for k in keys:
        got = [(i, t) for kk, i, t in arrivals if kk == k]
        assert [i for i, _ in got] == [0, 1, 2], (k, got)
        assert [t.split("(")[1] for _, t in got] == ["1/3 draws)", "2/3 draws)", "3/3 draws)"]
    # the views show the first draw
    for k in keys[1:]:
        res = st.results[k]
        assert res.row["seed"] == 1 and res.row is res.rows[0]
        assert "(seed 1)" in st.view_title(k)
    # every cell: mean ± sd over the three draws
    draws = st.draw_rows()
    for r, k in enumerate(keys):
        rows = draws[k]
        assert [x["seed"] for x in rows] == [1, 2, 3]
        vals = [x["Eo_deg"] for x in rows]
        assert model.text(r, col("Eo_deg")).startswith(
            f"{np.mean(vals):.3f} ± {np.std(vals, ddof=1):.3f}")
        assert model.raw(r, col("Ef")) == pytest.approx(np.mean([x["Ef"] for x in rows]))
        assert model.text(r, 0) == f"{rows[0]['method']} (3/3 draws)"
    # the best highlight follows the paired rule, in the model and on screen
    checked = 0
    for name, absolute in (("Eo_deg", False), ("Ef", False), ("Q", False),
                           ("mean_dist", False), ("volume_change", True)):
        best, decided = paired(draws, name, absolute)
        c = col(name)
        for r, k in enumerate(keys):
            on = model.is_best(r, c)
            assert on == (decided and k == best), (name, k)
            assert not model.is_single(r, c)
            px = cell_pixel(win, r, c)
            assert green(px) == on, (name, k, px)
            checked += on
    assert checked >= 1  # laplacian and ours are far apart on some column
    # the CSV: one row per seed, equal to bench's rows for the same mesh, seeds and methods
    out = win.export_csv(tmp_path / "metrics.csv")
    with open(out, newline="") as fh:
        table = list(csv.DictReader(fh))
    specs = [MethodSpec(s.method, s.preset) for s in st.enabled_slots()]
    bench = run_bench(BenchConfig([sphere_path], levels=[0.5], seeds=[1, 2, 3], methods=specs), jobs=1)
    assert len(table) == len(bench.rows) == 9
    for got, ref in zip(table, bench.rows, strict=True):
        for c in CSV_COLUMNS:
            if c == "seconds":
                continue
            want = ref[c]
            if isinstance(want, float):
                assert float(got[c]) == want, (c, got[c], want)
            else:
                assert got[c] == str(want), (c, got[c], want)
    # and the summary beside it
    with open(tmp_path / "metrics.summary.csv", newline="") as fh:
        summary = list(csv.DictReader(fh))
    assert [s["draws"] for s in summary] == ["3", "3", "3"]
    assert [s["seeds"] for s in summary] == ["1 2 3"] * 3
    eo = [float(s["Eo_deg_mean"]) for s in summary]
    assert eo == pytest.approx([np.mean([x["Eo_deg"] for x in draws[k]]) for k in keys])
    marks = {s["method"] + ":" + s["preset"]: s["Eo_deg_best"] for s in summary}
    best, decided = paired(draws, "Eo_deg")
    assert marks[best.replace("noisy", "none:default")] == ("best" if decided else "")


def test_one_seed_says_the_best_is_a_single_draw(qtbot, tmp_path, sphere_path):
    win = window(qtbot, tmp_path, sphere_path, draws=1)
    model = win.table_model
    c = col("Eo_deg")
    rows = [r for r in range(model.rowCount()) if model.is_best(r, c)]
    assert len(rows) == 1
    r = rows[0]
    assert model.is_single(r, c) and model.text(r, c).endswith(SINGLE_MARK)
    assert model.data(model.index(r, c), Qt.ItemDataRole.ToolTipRole) == SINGLE_TIP
    assert green(cell_pixel(win, r, c))
    assert "draws" not in model.text(r, 0)  # one seed: the title is unchanged
    # the seeds box reruns everything on two draws
    with qtbot.waitSignal(win.all_finished, timeout=120000):
        win.noise_panel.draws.setValue(2)
    assert model.text(1, 0).endswith("(2/2 draws)") and len(win.state.rows()) == 3 * 2
    assert not any(model.is_single(r, c) for r in range(model.rowCount()))


def test_session_and_tune_keep_working_with_seeds(qtbot, tmp_path, sphere_path):
    win = window(qtbot, tmp_path, sphere_path, draws=2, methods="laplacian")
    path = win.save_session_to(tmp_path / "s.json")
    import json

    saved = json.loads(path.read_text())
    assert saved["noise"]["seeds"] == [1, 2] and len(saved["results"]) == 2 * 2
    win2 = window(qtbot, tmp_path, sphere_path, draws=1, methods="laplacian")
    with qtbot.waitSignal(win2.session_checked, timeout=120000) as got:
        win2.load_session_from(path)
    matched, diffs = got.args
    assert matched == 4 and diffs == []
    assert win2.noise_panel.draws.value() == 2 and win2.state.draws.seeds == [1, 2]
    # Tune searches on its own seed, then the slot reruns on both draws
    key = "laplacian:default"
    win2.tune_budget = 4
    with qtbot.waitSignal(win2.tuned, timeout=60000):
        win2.method_panels[key].tune_button.click()
    with qtbot.waitSignal(win2.slot_finished, timeout=60000, check_params_cb=lambda k: k == key):
        pass
    res = win2.state.results[key]
    assert [r["seed"] for r in res.rows] == [1, 2]
    assert json.loads(res.rows[1]["params"]) == pytest.approx(win2.tuned_results[key].params)
    r = win2.table_model._keys.index(key)
    assert win2.table_model.text(r, 0) == "laplacian (2/2 draws)"


def test_script_mode_bar_on_a_terminal_and_none_on_a_pipe(tmp_path):
    from conftest import icosphere

    from carpal_denoise.mesh.io import write_mesh

    # a sphere large enough that each seed's runs last several bar redraws (0.1 s apart):
    # on a small one they end between two redraws and no frame names a seed
    sphere_path = write_mesh(tmp_path / "sphere.ply", *icosphere(6))
    out = tmp_path / "m.csv"
    args = ["view", sphere_path, "--methods", "laplacian,ours:default", "--seeds", "2",
            "--metrics-csv", out, "--exit-after-export"]
    rc, stdout, tty = run_cli_on_pty(*args, cols=140, timeout=180)
    assert rc == 0, tty
    frames = [f.strip() for f in re.split(r"[\r\n]+", tty) if f.strip()]
    assert any(f.startswith("view:") and "reading the mesh" in f for f in frames), frames
    assert any(re.search(r"view: +\d+%\|.*seed [12]: .*elapsed", f) for f in frames), frames
    assert tty.rstrip(" ").endswith("\r")  # cleared before the process ends
    assert f"wrote {out}" in stdout
    with open(out, newline="") as fh:
        assert len(list(csv.DictReader(fh))) == 3 * 2
    r = subprocess.run([sys.executable, "-m", "carpal_denoise", *map(str, args), "--quiet"],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0 and "%|" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "carpal_denoise", *map(str, args[:-3]), "--seeds", "0",
                        "--exit-after-export"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "seeds" in r.stderr and math.isfinite(1.0)
