"""The terminal progress bar: seen through a real pseudo-terminal, absent from pipes."""

import re
import subprocess
import sys

import pytest
from conftest import icosphere, run_cli_on_pty

from carpal_denoise.mesh.io import write_mesh


@pytest.fixture(scope="module")
def ball(tmp_path_factory):
    return write_mesh(tmp_path_factory.mktemp("progress") / "ball.ply", *icosphere(5))


def frames(tty: str) -> list[str]:
    """The successive states of the bar line (carriage returns separate redraws)."""
    return [f.strip() for f in re.split(r"[\r\n]+", tty) if f.strip()]


def test_run_shows_the_methods_own_progress_on_a_terminal(ball, tmp_path):
    rc, out, tty = run_cli_on_pty("run", ball, "--noise", "0.5", "--method", "gnf",
                              "--out", tmp_path / "o.ply")
    assert rc == 0, tty
    shown = frames(tty)
    assert any(f.startswith("gnf:") and "reading ball.ply, adding noise 0.5" in f for f in shown)
    # the method's own fraction and label, elapsed time and an estimate of what is left
    step = re.compile(r"guided filtering \d+/20 \[\d\d:\d\d elapsed, \d\d:\d\d left\]")
    steps = [f for f in shown if step.search(f)]
    assert steps, shown
    pct = [int(re.search(r"(\d+)%\|", f).group(1)) for f in steps]
    assert pct == sorted(pct) and 0 < pct[-1] <= 100
    assert any("measuring" in f for f in shown) and any("writing o.ply" in f for f in shown)
    # the bar is cleared at the end: the last thing on the line is blank
    assert tty.rstrip(" ").endswith("\r")
    assert "Eo_deg" in out and "%|" not in out  # the table on stdout, no bar there


def test_no_bar_on_a_pipe_nor_with_quiet(ball):
    r = subprocess.run([sys.executable, "-m", "carpal_denoise", "run", str(ball), "--noise", "0.5",
                        "--method", "laplacian"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stderr == "" and "Eo_deg" in r.stdout
    rc, out, tty = run_cli_on_pty("run", ball, "--noise", "0.5", "--method", "laplacian", "--quiet")
    assert rc == 0 and tty == "" and out == ""
    rc, out, tty = run_cli_on_pty("info", ball, "--quiet")
    assert rc == 0 and tty == "" and "vertices" in out


def test_info_shows_its_steps(ball):
    rc, out, tty = run_cli_on_pty("info", ball)
    assert rc == 0 and "faces" in out
    assert any(f.startswith("info:") and "checking 10,242 vertices" in f for f in frames(tty))


def test_figures_bar(ball, tmp_path):
    rc, out, tty = run_cli_on_pty("figures", ball, "--out", tmp_path / "figs", "--noise", "0.5",
                              "--methods", "laplacian")
    assert rc == 0, tty
    shown = frames(tty)
    assert any(f.startswith("figures:") and "Figure 3: eigenvectors" in f for f in shown)
    assert any("Figures 9-13" in f for f in shown)


def test_the_bar_is_cleared_before_the_error_line(tmp_path):
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    rc, out, tty = run_cli_on_pty("run", bad, "--noise", "0.5")
    assert rc == 2 and out == ""
    assert "reading bad.ply" in tty  # the bar was up while the file was read
    before, _, after = tty.rpartition("error: ")
    # the error starts its line on a cleared line: a carriage return after blanks
    assert re.search(r"\r *\r$", before), repr(before[-200:])
    line = after.splitlines()[0]
    assert "bad.ply" in line and "%|" not in line
    assert after.strip().count("\n") == 0  # one line


class _Tty:
    """A terminal-like stream that keeps what it gets."""

    def __init__(self):
        self.parts = []

    def write(self, s):
        self.parts.append(s)

    def flush(self):
        pass

    def isatty(self):
        return True


def test_the_estimate_ignores_set_up_reported_at_the_start(monkeypatch):
    from carpal_denoise.cli import progress

    now = [100.0]
    monkeypatch.setattr(progress.time, "perf_counter", lambda: now[0])
    monkeypatch.setattr(progress, "TICK_S", 3600.0)  # no redraws from the tick here
    stream = _Tty()
    bar = progress.Bar("m", stream=stream)
    assert bar.enabled
    bar.step("starting", 0.0)
    assert bar.remaining() is None
    now[0] += 30.0  # set-up, reported at fraction 0
    bar.update(0.0, "patches ready")
    now[0] += 10.0
    bar.update(0.25, "1/4")
    assert bar.remaining() == pytest.approx(30.0)  # 10 s per quarter, not 40
    assert "1/4 [00:40 elapsed, 00:30 left]" in bar.text()
    bar.close()
    assert "".join(stream.parts).endswith("\r")
    # not a terminal: no bar at all
    plain = _Tty()
    plain.isatty = lambda: False
    with progress.Bar("m", stream=plain) as quiet:
        quiet.update(0.5, "x")
    assert plain.parts == []
