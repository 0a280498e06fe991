"""Viewer responsiveness benchmark (a script, not a timed test).

1. Launch to first frame: wall time from starting ``python -m carpal_denoise.app`` (default bone)
   to the first drawn frame with the mesh, over several launches.
2. Slider change -> redrawn ``ours`` view: time from moving one of ``ours``'s sliders
   (``REDRAW_PARAM``: one that changes the preset's result) to the end of the render
   that shows the new result, and to the moment that frame is on screen (Qt composed
   the window and swapped its buffers: ``frameSwapped``), on a mesh of about 15k
   vertices (the default bone), with only ``ours`` enabled.  The method's own seconds
   are reported beside it, and the time of each stage (``STAGES``: queue, method,
   preview errors, hand-off to the GUI thread, mesh update, colouring, render,
   present; the CSV metrics after the preview), so GUI overhead and solver time can
   be told apart.

3. Cancel latency (``--cancel``): for every registered method on the default bone, the
   time from *Cancel* to the worker's ``finished`` signal, cancelling at a quarter, a
   half and three quarters of the method's run; beside it the longest gap between two
   yields of the method's generator (a thread can only stop at a yield).  Target 0.5 s.
4. Large mesh (``--large``): load time of ``MC3_loop2_618k.ply`` (618k vertices, 1.24M
   faces) in the viewer with only the clean and noisy views, and frame times (median of
   N camera moves + render).  Skipped when the file is absent.

Needs an X display (run under ``xvfb-run`` or set ``DISPLAY``).  Timings on a shared
machine are noisy: the medians are the numbers to quote.

Usage::

    python benchmarks/bench_gui.py [--launches 5] [--changes 10] [--mesh PATH]
    python benchmarks/bench_gui.py --only cancel,large [--frames 20]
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

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
LAUNCH_TARGET_S = 3.0
REDRAW_TARGET_MS = 150.0
CANCEL_TARGET_S = 0.5
LARGE_MESH = Path("/work/shared/data/large/MC3_loop2_618k.ply")


def bench_launch(n: int, mesh: str | None) -> tuple[list[float], list[float]]:
    """Wall seconds from process start to the first frame, and the process's CPU seconds.

    The CPU time (user + system of the whole launch, all threads, until it quits right
    after the first frame) is less sensitive to other work on the machine.
    """
    wall, cpu = [], []
    cmd = [sys.executable, "-m", "carpal_denoise.app", "--quit-after-first-frame"] + ([mesh] if mesh else [])
    for _ in range(n):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True)
        for line in proc.stdout:
            if line.startswith("first-frame"):
                wall.append(time.perf_counter() - t0)
                break
        proc.wait(60)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
    return wall, cpu


def _app():
    from PySide6.QtWidgets import QApplication

    return QApplication.instance() or QApplication([])


def _wait(signal, timeout_ms=120000, check=None):
    """Run the event loop until ``signal`` fires (with ``check(*args)`` true)."""
    from PySide6.QtCore import QEventLoop, QTimer

    loop = QEventLoop()
    got = []

    def on(*args):
        if check is None or check(*args):
            got.append(args)
            loop.quit()

    signal.connect(on)
    QTimer.singleShot(timeout_ms, loop.quit)
    loop.exec()
    signal.disconnect(on)
    if not got:
        raise TimeoutError(f"no {signal} within {timeout_ms} ms")
    return got[0]


def _sleep_events(seconds: float) -> None:
    from PySide6.QtCore import QEventLoop, QTimer

    loop = QEventLoop()
    QTimer.singleShot(max(0, int(1000 * seconds)), loop.quit)
    loop.exec()


def max_yield_gap(name: str, case) -> tuple[float, float]:
    """Seconds of the longest gap between two yields of ``name``'s generator, and the run."""
    from carpal_denoise.registry import get_method

    gen = get_method(name).steps(case.noisy, case.F, topology=case.topology)
    t0 = last = time.perf_counter()
    gap = 0.0
    try:
        while True:
            next(gen)
            now = time.perf_counter()
            gap, last = max(gap, now - last), now
    except StopIteration:
        now = time.perf_counter()
        gap = max(gap, now - last)
    return gap, now - t0


def bench_cancel(fractions=(0.25, 0.5, 0.75)) -> list[dict]:
    """Cancel -> worker finished, per registered method on the default bone."""
    from PySide6.QtCore import QSettings

    from carpal_denoise.app.main_window import MainWindow, ViewerOptions
    from carpal_denoise.app.state import make_case
    from carpal_denoise.registry import all_methods

    _app()
    names = [m.name for m in all_methods() if m.name != "none"]
    settings = QSettings(str(Path("/tmp") / "carpal-bench-gui.ini"), QSettings.Format.IniFormat)
    win = MainWindow(ViewerOptions(methods=",".join(f"{n}:default" for n in names),
                                   size=(1400, 900)), settings=settings)
    win.show()
    _wait(win.all_finished, 600000)
    case = make_case(win.state.mesh, win.state.noise)
    out = []
    for name in names:
        key = f"{name}:default"
        job = f"slot:{key}"
        gap, run = max_yield_gap(name, case)
        lat, notes = [], []
        for frac in fractions:
            win._start_slot(key)
            _sleep_events(max(0.03, frac * run))
            if not win.runner.is_live(job):
                notes.append(f"finished before the cancel at {frac:.0%}")
                continue
            t0 = time.perf_counter()
            win.cancel()
            try:
                _, t = _wait(win.runner.worker_finished, 60000,
                             check=lambda k, _t, j=job: k == j)
            except TimeoutError:
                notes.append(f"no finished signal within 60 s of the cancel at {frac:.0%}")
                continue
            lat.append(t - t0)
        out.append({"method": name, "run_s": run, "max_gap_s": gap, "latencies_s": lat,
                    "notes": notes})
        print(f"  {name:20s} run {run:6.2f} s  max yield gap {gap:6.3f} s  cancel->finished "
              + (", ".join(f"{x:.3f}" for x in lat) or "-") + " s"
              + (f"  ({'; '.join(notes)})" if notes else ""), flush=True)
    win.close()
    return out


def bench_large(frames: int, path: Path = LARGE_MESH) -> dict | None:
    """Load time and frame times of the 618k-vertex mesh, clean and noisy views only."""
    from PySide6.QtCore import QSettings

    from carpal_denoise.app.main_window import MainWindow, ViewerOptions

    if not path.is_file():
        print(f"large mesh: {path} absent, skipped")
        return None
    _app()
    settings = QSettings(str(Path("/tmp") / "carpal-bench-gui.ini"), QSettings.Format.IniFormat)
    win = MainWindow(ViewerOptions(methods="none", size=(1400, 900)), settings=settings, start=False)
    win.show()
    _sleep_events(0.2)
    marks = {}
    win.first_frame.connect(lambda: marks.setdefault("frame", time.perf_counter()))
    t0 = time.perf_counter()
    win.open_mesh(path)
    _wait(win.mesh_loaded, 600000)
    t_loaded = time.perf_counter()
    _wait(win.all_finished, 600000)
    t_done = time.perf_counter()
    cam = win.grid.plotter.renderers[0].camera
    times = []
    for _ in range(frames):
        t = time.perf_counter()
        cam.Azimuth(5.0)
        win.grid.render()
        times.append(1000 * (time.perf_counter() - t))
    # while the camera moves (a mouse drag), the views are drawn from their proxies
    moving = []
    win.grid.begin_interaction()
    for _ in range(frames):
        t = time.perf_counter()
        cam.Azimuth(5.0)
        win.grid.render()
        moving.append(1000 * (time.perf_counter() - t))
    t = time.perf_counter()
    win.grid.end_interaction()  # the full meshes again
    settle = 1000 * (time.perf_counter() - t)
    nv, nf = len(win.state.mesh.V), len(win.state.mesh.F)
    proxy_faces = next(iter(win.grid.proxies.values())).n_cells if win.grid.proxies else 0
    win.close()
    return {"vertices": nv, "faces": nf, "load_s": t_loaded - t0,
            "first_frame_s": marks.get("frame", t_loaded) - t0,
            "noisy_shown_s": t_done - t0, "frame_ms": times, "moving_frame_ms": moving,
            "settle_ms": settle, "proxy_faces": proxy_faces}


#: The slider ``bench_redraw`` moves, per preset: one that changes that preset's result
#: (``default`` uses the normal kernel, h = inf, so ``bandwidth_scale`` changes nothing there;
#: for ``paper`` it moves vertices by only ~6e-8 on the default bone, but the run is redone
#: in full; ``moved`` in the output says how much each change moved the result).
REDRAW_PARAM = {"default": "normal_sigma", "paper": "bandwidth_scale"}
#: Pause before each slider change of ``bench_redraw``, so that each starts from a window at
#: rest (the previous run's row and progress bar drawn, not composed during the next run).
REST_S = 0.3
#: Stages of a redraw, in order: name and the mark that ends it (see ``_install_marks``).
STAGES = (("queue", "job_start"), ("method", "method_done"), ("preview", "draft_out"),
          ("hand-off", "gui_in"), ("update", "updated"), ("recolour", "recoloured"),
          ("render", "drawn"), ("present", "swapped"))


def _install_marks(win, key: str, marks: dict) -> None:
    """Record ``time.perf_counter()`` at each stage of a run of slot ``key`` into ``marks``.

    Wraps the controller's job function (worker side: job start, method done, the
    drawable preview yielded, the metrics done) and the window's drawing of a
    finished run (GUI side: hand-off, vertex/array update, colouring, render).
    """
    from carpal_denoise.app import controller as ctl
    from carpal_denoise.app import jobs
    from carpal_denoise.app.state import SlotResult

    job, preview, measure = jobs.slot_job, jobs.preview, jobs.measure

    def marked_job(k, *args):
        gen = job(k, *args)
        if k != key:
            return (yield from gen)
        marks["job_start"] = time.perf_counter()
        value = None
        try:
            while True:
                item = gen.send(value)
                if isinstance(item, SlotResult):
                    marks["draft_out"] = time.perf_counter()
                value = yield item
        except StopIteration as stop:
            marks["metrics_done"] = time.perf_counter()
            return stop.value

    def marked_preview(*args):
        marks.setdefault("method_done", time.perf_counter())
        return preview(*args)

    def marked_measure(*args):
        marks["metrics_start"] = time.perf_counter()
        return measure(*args)

    ctl.slot_job, jobs.preview, jobs.measure = marked_job, marked_preview, marked_measure
    drawn, update, recolor, render = win._slot_drawn, win.grid.update_view, win._recolor, win.grid.render
    state = {"in": False}

    def slot_drawn(k, res):
        if k == key:
            marks["gui_in"] = time.perf_counter()
            state["in"] = True
        try:
            return drawn(k, res)
        finally:
            state["in"] = False

    def marked_update(k, **kw):
        out = update(k, **kw)
        if state["in"] and k == key:
            marks["updated"] = time.perf_counter()
        return out

    def marked_recolor(*a, **kw):
        out = recolor(*a, **kw)
        if state["in"]:
            marks["recoloured"] = time.perf_counter()
        return out

    def marked_render(keys=None):
        if state["in"]:
            marks["render_views"] = len(keys) if keys is not None else len(win.grid.keys)
        return render(keys)

    win._slot_drawn, win.grid.update_view, win._recolor = slot_drawn, marked_update, marked_recolor
    win.grid.render = marked_render


def bench_redraw(n: int, mesh: str | None, preset: str = "default", param: str | None = None):
    """Slider -> redrawn ``ours`` view, by stage; the method's own time; slider -> table row.

    Returns a dict of lists of milliseconds (``total``, ``method_row`` (the result's
    ``seconds``), ``row``, one list per stage of :data:`STAGES`, ``metrics`` (worker
    time of the CSV row, after the preview)), the name of the parameter moved, the
    vertex count, and ``moved`` (the largest vertex change between consecutive results:
    the slider must change the result).
    """
    from PySide6.QtCore import QSettings
    from PySide6.QtWidgets import QApplication

    from carpal_denoise.app.main_window import MainWindow, ViewerOptions

    _app = QApplication.instance() or QApplication([])  # noqa: F841 - kept alive
    settings = QSettings(str(Path("/tmp") / "carpal-bench-gui.ini"), QSettings.Format.IniFormat)
    key = f"ours:{preset}"
    win = MainWindow(ViewerOptions(mesh=Path(mesh) if mesh else None, methods=key,
                                   size=(1400, 900)), settings=settings)
    win.show()

    _wait(win.all_finished)
    panel = win.method_panels[key]
    spec = panel.slot.spec
    names = [p.name for p in spec.params if p.kind == "float" and not p.optional]
    name = param or REDRAW_PARAM.get(preset) or names[0]
    editor = panel.editors[name]
    base = panel.slot.values()[name]
    out: dict = {k: [] for k in ("total", "screen", "method_row", "row", "metrics", "views",
                                         "composed")}
    out.update({stage: [] for stage, _ in STAGES})
    marks: dict = {}
    _install_marks(win, key, marks)
    moved = []
    last_U = win.state.results[key].result.U
    for i in range(n):
        value = base * (1.1 if i % 2 == 0 else 1.0)
        # from rest: the last run's table row, progress bar and status are drawn
        _sleep_events(REST_S)
        marks.clear()
        drawn = win.slot_drawn.connect(
            lambda k, m=marks: m.setdefault("drawn", time.perf_counter()) if k == key else None)
        # on screen: Qt composed the window with the new frame and swapped its buffers
        swapped = win.grid.plotter.frameSwapped.connect(
            lambda m=marks: m.setdefault("swapped", time.perf_counter()) if "drawn" in m
            else m.__setitem__("composed", m.get("composed", 0) + 1))
        marks["t0"] = time.perf_counter()
        if editor.spin is not None:
            editor.spin.setValue(value)  # the log editor's box; moves the slider too
        else:
            editor.slider.setValue(value)
        _wait(win.slot_finished, check=lambda k: k == key)
        t_row = time.perf_counter()
        if "swapped" not in marks:
            _wait(win.grid.plotter.frameSwapped, 5000)
        win.slot_drawn.disconnect(drawn)
        win.grid.plotter.frameSwapped.disconnect(swapped)
        res = win.state.results[key]
        moved.append(float(np.abs(res.result.U - last_U).max()))
        last_U = res.result.U
        out["total"].append(1000 * (marks["drawn"] - marks["t0"]))
        out["screen"].append(1000 * (marks["swapped"] - marks["t0"]))
        out["row"].append(1000 * (t_row - marks["t0"]))
        out["method_row"].append(1000 * res.row["seconds"])
        prev = "t0"
        for stage, mark in STAGES:
            out[stage].append(1000 * (marks[mark] - marks[prev]))
            prev = mark
        out["metrics"].append(1000 * (marks["metrics_done"] - marks["metrics_start"]))
        out["views"].append(marks.get("render_views", 0))
        out["composed"].append(marks.get("composed", 0))
    vertices = win.state.mesh.report.vertices
    win.close()
    return out, name, vertices, moved


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--launches", type=int, default=5)
    ap.add_argument("--changes", type=int, default=10)
    ap.add_argument("--mesh", help="mesh for both parts (default: the embedded bone)")
    ap.add_argument("--json", help="also write the numbers as JSON here")
    ap.add_argument("--only", default="launch,redraw,cancel,large",
                    help="comma list of parts: launch, redraw, cancel, large (default: all)")
    ap.add_argument("--frames", type=int, default=20, help="camera moves on the large mesh")
    ap.add_argument("--preset", default="default", help="preset of ours for the redraw part")
    ap.add_argument("--param", help="slider moved in the redraw part (default: per preset, "
                    "REDRAW_PARAM)")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from carpal_denoise.runtime import limit_blas_threads

    # as `python -m carpal_denoise.app` does: one BLAS thread (threaded BLAS updates of
    # small vectors spin on a loaded machine, up to 10x the method's time here)
    limit_blas_threads()
    parts = {p.strip() for p in args.only.split(",")}
    numbers: dict = {}

    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    if "cancel" in parts:
        print(f"cancel latency (target <= {CANCEL_TARGET_S} s):")
        numbers["cancel"] = rows = bench_cancel()
        slow = [r for r in rows if r["latencies_s"] and max(r["latencies_s"]) > CANCEL_TARGET_S]
        print("  over the target: " + (", ".join(
            f"{r['method']} ({max(r['latencies_s']):.2f} s)" for r in slow) or "none"))
    if "large" in parts:
        big = bench_large(args.frames)
        if big is not None:
            numbers["large"] = big
            ft = big["frame_ms"]
            print(f"large mesh ({big['vertices']} vertices, {big['faces']} faces): loaded in "
                  f"{big['load_s']:.2f} s, noisy view and its row after {big['noisy_shown_s']:.2f} s; "
                  f"full frame (camera move + render of 2 views) median {statistics.median(ft):.0f} ms "
                  f"over {len(ft)} (min {min(ft):.0f}, max {max(ft):.0f}); while moving "
                  f"({big['proxy_faces']}-face proxies) median "
                  f"{statistics.median(big['moving_frame_ms']):.0f} ms (max "
                  f"{max(big['moving_frame_ms']):.0f}); full redraw when the camera rests "
                  f"{big['settle_ms']:.0f} ms")
    if "launch" in parts:
        launch, cpu = bench_launch(args.launches, args.mesh)
        numbers["launch_s"], numbers["launch_cpu_s"] = launch, cpu
        print(f"launch to first frame: median {statistics.median(launch):.2f} s wall over "
              f"{len(launch)} (min {min(launch):.2f}, max {max(launch):.2f}), median "
              f"{statistics.median(cpu):.2f} s CPU; target <= {LAUNCH_TARGET_S} s")
    if "redraw" in parts:
        red, name, nv, moved = bench_redraw(args.changes, args.mesh, args.preset, args.param)
        total = red["total"]
        med_total, med_method = statistics.median(total), statistics.median(red["method_row"])
        print(f"slider {name} -> redrawn ours:{args.preset} view ({nv} vertices): median "
              f"{med_total:.0f} ms over {len(total)} (min {min(total):.0f}, max {max(total):.0f}); "
              f"ours itself (result seconds) median {med_method:.0f} ms, the rest "
              f"~{med_total - med_method:.0f} ms; table row after {statistics.median(red['row']):.0f} ms; "
              f"target <= {REDRAW_TARGET_MS:.0f} ms")
        scr = red["screen"]
        print(f"  slider -> on screen (the window composed and swapped with the new frame): median "
              f"{statistics.median(scr):.0f} ms (min {min(scr):.0f}, max {max(scr):.0f})")
        print("  by stage, median (min-max) ms: " + "; ".join(
            f"{stage} {statistics.median(red[stage]):.1f} ({min(red[stage]):.1f}-{max(red[stage]):.1f})"
            for stage, _ in STAGES + (("metrics", None),)))
        print(f"  window compositions between the slider change and the draw (each costs the method "
              f"CPU): {sorted(set(red['composed']))}")
        print(f"  views drawn per redraw: {sorted(set(red['views']))}; largest vertex change between "
              f"consecutive results: min {min(moved):.3g} (the slider changes the result when > 0)")
        numbers.update({"redraw": red, "param": name, "vertices": nv, "moved": moved})
    if args.json:
        Path(args.json).write_text(json.dumps(numbers, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
