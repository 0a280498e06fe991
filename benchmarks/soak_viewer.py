"""Soak test of the viewer (a script, not a unit test): one session, thousands of edits.

One real window (Xvfb or a display) takes, in this order:

1. ``--changes`` random edits of parameters, presets and noise: half at human speed
   (``--human-ms`` between edits, the event loop running), half at machine speed (back to
   back, a few event-loop turns between them);
2. ``--opens`` file opens, every ``--bad-every``-th a broken file (the error dialog is
   closed and the session goes on);
3. undo and redo storms (``--storm`` undos, then as many redos, back to back; repeated).

After every burst the session settles (all methods finished) and is checked: each view's
title is the one its slot's result gives, and each result was computed with the slot's
parameters and the noise shown (no stale result).  The resident memory is read after a
warm-up (each file of the opens once, then 200 edits) and at the end.
Run: ``xvfb-run -a python benchmarks/soak_viewer.py``.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path

#: Ranges the random edits use where a method's full range would make runs of minutes.
SAFE = {"ours": {"outer_iterations": (1, 30), "normal_sigma": (0.05, 1.0),
                 "bandwidth_scale": (0.3, 3.0), "feedback_rounds": (0, 3)}}


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--changes", type=int, default=2000)
    ap.add_argument("--opens", type=int, default=50)
    ap.add_argument("--bad-every", type=int, default=5)
    ap.add_argument("--storm", type=int, default=100)
    ap.add_argument("--storms", type=int, default=3)
    ap.add_argument("--human-ms", type=int, default=120)
    ap.add_argument("--settle-every", type=int, default=50, help="edits between checks")
    ap.add_argument("--methods", default="ours,laplacian,taubin")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", help="write the figures here")
    ap.add_argument("--mesh", choices=("sphere", "default"), default="sphere",
                    help="the mesh of the edits (the opens use both)")
    args = ap.parse_args(argv)

    import numpy as np
    from PySide6.QtCore import QSettings
    from PySide6.QtWidgets import QApplication

    from carpal_denoise.app.main_window import MainWindow, ViewerOptions
    from carpal_denoise.mesh.io import default_mesh_path, write_mesh

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from conftest import icosphere

    rng = random.Random(args.seed)
    app = QApplication.instance() or QApplication(["soak"])
    tmp = Path("/tmp/carpal-soak")
    tmp.mkdir(exist_ok=True)
    V, F = icosphere(3)
    good = [default_mesh_path(), write_mesh(tmp / "sphere.ply", V, F),
            write_mesh(tmp / "ellipsoid.ply", V * [1.5, 1.0, 0.7], F)]
    bad = tmp / "broken.ply"
    bad.write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    settings = QSettings(str(tmp / "settings.ini"), QSettings.Format.IniFormat)
    first = {"default": default_mesh_path(), "sphere": good[1]}[args.mesh]
    win = MainWindow(ViewerOptions(mesh=first, methods=args.methods, size=(1200, 800)),
                     settings=settings)
    state = {"finished": False, "errors": 0}
    win.all_finished.connect(lambda: state.__setitem__("finished", True))

    def on_error(_msg):
        state["errors"] += 1

    win.error_shown.connect(on_error)
    win.show()
    failures: list[str] = []
    figures: dict = {}

    def turn(n=1):
        for _ in range(n):
            app.processEvents()

    def sleep(ms):
        end = time.perf_counter() + ms / 1000
        while time.perf_counter() < end:
            app.processEvents()
            time.sleep(0.002)

    def settle(timeout=300.0) -> float:
        t0 = time.perf_counter()
        while True:
            box = win.error_box()
            if box is not None:
                box.accept()
            st = win.state
            busy = any(k.startswith(("slot:", "noise", "load")) for k in win.runner.live_keys())
            if (st.case is not None and st.finished() and not busy
                    and not win.controller.debounce.is_active()):
                break
            if time.perf_counter() - t0 > timeout:
                failures.append(f"did not settle within {timeout:.0f} s: live "
                                f"{win.runner.live_keys()}, case {st.case is not None}, "
                                f"missing {[s.key for s in st.enabled_slots() if s.key not in st.results]}")
                break
            app.processEvents()
            time.sleep(0.002)
        sleep(30)
        return time.perf_counter() - t0

    def check(where: str) -> None:
        st = win.state
        for s in st.enabled_slots():
            key = s.key
            res = st.results.get(key)
            if res is None:
                failures.append(f"{where}: {key} has no result")
                continue
            title = win.grid.titles[key].GetInput() if key in win.grid.titles else None
            if title is not None and title != st.view_title(key):
                failures.append(f"{where}: {key} title {title!r} != {st.view_title(key)!r}")
            want = s.values()
            got = res.result.params if s.method != "none" else {}
            for name, v in want.items():
                g = got.get(name, v)
                if isinstance(v, float) and isinstance(g, float):
                    same = g == v or abs(g - v) <= 1e-12 * max(1.0, abs(v))
                else:
                    same = g == v
                if not same:
                    failures.append(f"{where}: {key} result has {name}={g!r}, slot {v!r}")
            if res.row is not None and st.case is not None and st.case.has_truth:
                if res.row["noise_level"] != st.noise.level or res.row["seed"] != st.noise.seed:
                    failures.append(f"{where}: {key} row noise {res.row['noise_level']}/"
                                    f"{res.row['seed']} != {st.noise.level}/{st.noise.seed}")
                if res.row["model"] != st.mesh.model:
                    failures.append(f"{where}: {key} row of {res.row['model']}, shown {st.mesh.model}")

    def random_edit() -> None:
        st = win.state
        r = rng.random()
        if r < 0.15:  # noise
            level = round(rng.uniform(0.1, 1.0), 2)
            win.noise_panel.level.setValue(level)
            return
        slots = [s for s in st.enabled_slots() if s.method != "none"]
        slot = rng.choice(slots)
        panel = win.method_panels[slot.key]
        if r < 0.25 and panel.preset.count() > 1:
            panel.preset.setCurrentIndex(rng.randrange(panel.preset.count()))
            return
        params = [p for p in slot.spec.params if p.name in SAFE.get(slot.method, {})
                  or (slot.method not in SAFE and p.kind in ("int", "float") and not p.optional)]
        if not params:
            return
        p = rng.choice(params)
        lo, hi = SAFE.get(slot.method, {}).get(p.name, (float(p.low), float(p.high)))
        if p.kind == "int":
            v = rng.randint(int(lo), int(min(hi, lo + 40)))  # keep runs short
        else:
            v = rng.uniform(lo, hi)
        ed = panel.editors[p.name]
        ed.set_value(v)
        ed.changed.emit(ed.value())

    print(f"first run settled in {settle(120):.1f} s", flush=True)
    check("first run")
    rss_first = rss_mb()
    # Warm-up: each file of the opens once (a mesh's first run builds its methods'
    # per-topology caches, kept for the next open of that mesh), back to the first.
    for path in good + [first]:
        win.open_mesh(path)
        settle()
    check("warm-up")
    t_start = time.perf_counter()
    rss = [rss_mb()]
    rss_phase = {"first run": round(rss_first, 1), "start": round(rss[0], 1)}
    half = args.changes // 2
    stats = {"human": [], "machine": []}
    done = 0
    for phase, n in (("human", half), ("machine", args.changes - half)):
        t0 = time.perf_counter()
        for i in range(n):
            random_edit()
            if phase == "human":
                sleep(args.human_ms)
            else:
                turn(2)
            done += 1
            if (i + 1) % args.settle_every == 0:
                stats[phase].append(settle())
                check(f"{phase} edit {i + 1}")
                print(f"{phase} {i + 1}/{n}: settled in {stats[phase][-1]:.2f} s, "
                      f"{len(failures)} failures, rss {rss_mb():.0f} MB", flush=True)
                if done == 200:
                    rss.append(rss_mb())  # after warm-up
        stats[phase].append(settle())
        check(f"{phase} end")
        figures[f"{phase}_edits"] = n
        figures[f"{phase}_seconds"] = round(time.perf_counter() - t0, 1)
        rss_phase[f"{phase} edits"] = round(rss_mb(), 1)
    if len(rss) == 1:
        rss.append(rss_mb())
    # file opens, bad files among them
    t0 = time.perf_counter()
    errors0 = state["errors"]
    bad_opens = 0
    for i in range(args.opens):
        if args.bad_every and (i + 1) % args.bad_every == 0:
            win.open_mesh(bad)
            bad_opens += 1
        else:
            win.open_mesh(rng.choice(good))
        sleep(rng.choice((0, 20, 200)))
        if i % 5 == 4:
            settle()
            check(f"open {i + 1}")
    settle()
    check("opens end")
    rss_phase["opens"] = round(rss_mb(), 1)
    figures["opens"] = args.opens
    figures["bad_opens"] = bad_opens
    figures["error_dialogs"] = state["errors"] - errors0
    figures["opens_seconds"] = round(time.perf_counter() - t0, 1)
    # undo / redo storms
    t0 = time.perf_counter()
    undone = redone = 0
    for k in range(args.storms):
        for _ in range(args.storm):
            random_edit()
            turn(1)
        settle()
        for _ in range(args.storm):
            undone += win.undo_action.isEnabled()
            win.undo_action.trigger()
            turn(1)
        settle()
        check(f"undo storm {k + 1}")
        for _ in range(args.storm):
            redone += win.redo_action.isEnabled()
            win.redo_action.trigger()
            turn(1)
        settle()
        check(f"redo storm {k + 1}")
        rss_phase[f"storm {k + 1}"] = round(rss_mb(), 1)
    figures["undo_steps"] = undone
    figures["redo_steps"] = redone
    figures["storm_seconds"] = round(time.perf_counter() - t0, 1)
    rss.append(rss_mb())
    figures["rss_mb_start"] = round(rss[0], 1)
    figures["rss_mb_after_warmup"] = round(rss[1], 1)
    figures["rss_mb_end"] = round(rss[-1], 1)
    figures["rss_growth_after_warmup_mb"] = round(rss[-1] - rss[1], 1)
    figures["rss_mb_by_phase"] = rss_phase
    figures["undo_cache_mb_end"] = round(win.controller.cache_bytes() / 1e6, 1)
    figures["settle_s_median"] = {k: round(float(np.median(v)), 2) for k, v in stats.items() if v}
    figures["total_seconds"] = round(time.perf_counter() - t_start, 1)
    figures["stale_or_wrong"] = len(failures)
    figures["failures"] = failures[:20]
    figures["load"] = Path("/proc/loadavg").read_text().split()[:3]
    print(json.dumps(figures, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=1))
    win.close()
    ok = not failures and figures["rss_growth_after_warmup_mb"] < 50
    print("soak: " + ("PASS" if ok else "FAIL"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
