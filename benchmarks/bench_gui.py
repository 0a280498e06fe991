"""Viewer responsiveness benchmark (a script, not a timed test).

1. Launch to first frame: wall time from starting ``python -m app`` (default bone)
   to the first drawn frame with the mesh, over several launches.
2. Slider change -> redrawn ``ours`` view: time from moving one of ``ours``'s sliders
   to the end of the render that shows the new result, on a mesh of about 15k vertices
   (the default bone), with only ``ours`` enabled.  The method's own seconds are
   reported beside it, so GUI overhead and solver time can be told apart.

Needs an X display (run under ``xvfb-run`` or set ``DISPLAY``).  Timings on a shared
machine are noisy: the medians are the numbers to quote.

Usage::

    python benchmarks/bench_gui.py [--launches 5] [--changes 10] [--mesh PATH]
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
LAUNCH_TARGET_S = 3.0
REDRAW_TARGET_MS = 150.0


def bench_launch(n: int, mesh: str | None) -> tuple[list[float], list[float]]:
    """Wall seconds from process start to the first frame, and the process's CPU seconds.

    The CPU time (user + system of the whole launch, all threads, until it quits right
    after the first frame) is less sensitive to other work on the machine.
    """
    wall, cpu = [], []
    cmd = [sys.executable, "-m", "app", "--quit-after-first-frame"] + ([mesh] if mesh else [])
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


def bench_redraw(n: int, mesh: str | None):
    """Milliseconds: slider -> redrawn ``ours`` view, the method's own time, slider -> table row."""
    from PySide6.QtCore import QEventLoop, QSettings, QTimer
    from PySide6.QtWidgets import QApplication

    from app.main_window import MainWindow, ViewerOptions

    _app = QApplication.instance() or QApplication([])  # noqa: F841 - kept alive
    settings = QSettings(str(Path("/tmp") / "carpal-bench-gui.ini"), QSettings.Format.IniFormat)
    win = MainWindow(ViewerOptions(mesh=Path(mesh) if mesh else None, methods="ours:default",
                                   size=(1400, 900)), settings=settings)
    win.show()

    def wait_for(signal, timeout_ms=120000, check=None):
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

    wait_for(win.all_finished)
    key = "ours:default"
    panel = win.method_panels[key]
    spec = panel.slot.spec
    names = [p.name for p in spec.params if p.kind == "float" and not p.optional]
    name = "bandwidth_scale" if "bandwidth_scale" in names else names[0]
    editor = panel.editors[name]
    base = panel.slot.values()[name]
    total, method, row_ms = [], [], []
    for i in range(n):
        value = base * (1.1 if i % 2 == 0 else 1.0)
        marks = {}
        drawn = win.slot_drawn.connect(
            lambda k, m=marks: m.setdefault("drawn", time.perf_counter()) if k == key else None)
        t0 = time.perf_counter()
        if editor.spin is not None:
            editor.spin.setValue(value)  # the log editor's box; moves the slider too
        else:
            editor.slider.setValue(value)
        wait_for(win.slot_finished, check=lambda k: k == key)
        win.slot_drawn.disconnect(drawn)
        total.append(1000 * (marks["drawn"] - t0))
        row_ms.append(1000 * (time.perf_counter() - t0))
        method.append(1000 * win.state.results[key].row["seconds"])
    vertices = win.state.mesh.report.vertices
    win.close()
    return total, method, row_ms, vertices


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--launches", type=int, default=5)
    ap.add_argument("--changes", type=int, default=10)
    ap.add_argument("--mesh", help="mesh for both parts (default: the embedded bone)")
    ap.add_argument("--json", help="also write the numbers as JSON here")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))

    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    launch, cpu = bench_launch(args.launches, args.mesh)
    med_launch = statistics.median(launch)
    print(f"launch to first frame: median {med_launch:.2f} s wall over {len(launch)} "
          f"(min {min(launch):.2f}, max {max(launch):.2f}), median {statistics.median(cpu):.2f} s "
          f"CPU; target <= {LAUNCH_TARGET_S} s")

    total, method, row_ms, nv = bench_redraw(args.changes, args.mesh)
    med_total, med_method = statistics.median(total), statistics.median(method)
    print(f"slider -> redrawn ours view ({nv} vertices): median {med_total:.0f} ms over "
          f"{len(total)} (min {min(total):.0f}, max {max(total):.0f}); ours itself median "
          f"{med_method:.0f} ms, the rest ~{med_total - med_method:.0f} ms; table row after "
          f"{statistics.median(row_ms):.0f} ms; target <= {REDRAW_TARGET_MS:.0f} ms")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "launch_s": launch, "launch_cpu_s": cpu, "redraw_ms": total, "row_ms": row_ms,
            "ours_ms": method, "vertices": nv,
        }, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
