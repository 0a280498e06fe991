"""The terminal progress bar of the long commands (``run``, ``figures``, ``info``, ``view``).

One tqdm line on stderr, shown only when stderr is a terminal and ``--quiet`` was not
given: nothing reaches a pipe or a file.  It shows the fraction and label of the work
under way (a method's own :class:`~carpal_denoise.registry.Progress`, e.g. ``gnf:
guided filtering 7/20``), the time since the command started and an estimate of what is
left of the current step (its remaining fraction at the rate since its last report at
the starting fraction; ``?`` until it reports more).  A background tick redraws the
line twice a second, so the clock moves while a step computes without reporting.

Lines printed while a bar is up go through :func:`write_line`, which clears the bar
first; an error line is printed only after :meth:`Bar.close`, which clears the line.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Any, TextIO

__all__ = ["Bar", "write_line", "clear_all"]

_ACTIVE: list[Bar] = []
TICK_S = 0.5
#: Least interval between redraws for a method's progress (a step always redraws).
MIN_INTERVAL_S = 0.1


def _clock(seconds: float) -> str:
    s = int(max(seconds, 0.0) + 0.5)
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class Bar:
    """A progress line on ``stream`` (stderr), or nothing.

    Parameters
    ----------
    desc : str
        What runs (the method or command name), left of the bar.
    enabled : bool, optional
        ``None`` (default): only when ``stream`` is a terminal.  ``False``: never
        (``--quiet``).
    stream : file, optional
        ``sys.stderr`` by default.

    Use it as a context manager; call it with a ``Progress`` (a method callback),
    or use :meth:`step` and :meth:`update`.
    """

    def __init__(self, desc: str, *, enabled: bool | None = None, stream: TextIO | None = None):
        self.stream = stream if stream is not None else sys.stderr
        if enabled is None:
            isatty = getattr(self.stream, "isatty", None)
            enabled = bool(isatty and isatty())
        self.enabled = bool(enabled)
        self.desc = desc
        self.label = ""
        self.fraction = 0.0
        self._t0 = time.perf_counter()
        self._step_t0 = self._t0
        self._step_f0 = 0.0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._bar = None
        self._thread = None
        self._drawn_at = 0.0
        if self.enabled:
            from tqdm import tqdm

            self._bar = tqdm(total=1000, desc=desc, file=self.stream, leave=False,
                             ncols=self._columns(), nrows=24, bar_format=self._format())
            _ACTIVE.append(self)
            self._thread = threading.Thread(target=self._tick, name="progress-tick", daemon=True)
            self._thread.start()
            self._draw()

    # ----------------------------------------------------------------- updates
    def step(self, label: str, fraction: float | None = None, *, desc: str | None = None) -> None:
        """Begin a new step: its label, optionally where the bar stands, a new ``desc``.

        The estimate of what is left restarts with the step.
        """
        with self._lock:
            if desc is not None:
                self.desc = desc
            self.label = label
            if fraction is not None:
                self.fraction = min(max(float(fraction), 0.0), 1.0)
            self._step_t0 = time.perf_counter()
            self._step_f0 = self.fraction
        self._draw()

    def update(self, fraction: float, label: str | None = None) -> None:
        """Move the bar to ``fraction`` (0..1) within the current step.

        Redrawn at most every :data:`MIN_INTERVAL_S` (methods may report thousands of
        steps); the tick shows the latest value in between.
        """
        with self._lock:
            self.fraction = min(max(float(fraction), 0.0), 1.0)
            if label is not None:
                self.label = label
            if self.fraction <= self._step_f0:
                # still at the step's start (set-up work): the rate is measured from here
                self._step_t0 = time.perf_counter()
        if time.perf_counter() - self._drawn_at >= MIN_INTERVAL_S:
            self._draw()

    def __call__(self, progress: Any) -> None:
        """A method callback: takes a :class:`~carpal_denoise.registry.Progress`."""
        self.update(progress.fraction, progress.message)

    def remaining(self) -> float | None:
        """Seconds the current step still needs at its rate so far (``None``: unknown).

        The rate is measured from the step's last report at its starting fraction, so
        set-up work reported at 0 (e.g. gnf's patches) does not count as progress.
        """
        done = self.fraction - self._step_f0
        if done <= 0:
            return None
        spent = time.perf_counter() - self._step_t0
        return spent * (1.0 - self.fraction) / done

    def text(self) -> str:
        """What follows the bar: label, elapsed and remaining time."""
        left = self.remaining()
        eta = "?" if left is None else _clock(left)
        return f"{self.label} [{_clock(time.perf_counter() - self._t0)} elapsed, {eta} left]".lstrip()

    # ----------------------------------------------------------------- drawing
    def _format(self) -> str:
        text = self.text().replace("{", "{{").replace("}", "}}")
        return "{desc}: {percentage:3.0f}%|{bar}| " + text

    def _columns(self) -> int:
        """Width of the terminal (followed on every redraw); 100 when it reports none.

        (tqdm draws nothing at all on a terminal reporting 0 rows, hence ``nrows=24``.)
        """
        import os

        try:
            cols = os.get_terminal_size(self.stream.fileno()).columns
        except (AttributeError, OSError, ValueError):
            cols = 0
        return cols if cols > 20 else 100

    def _draw(self) -> None:
        with self._lock:
            bar = self._bar
            if bar is None:
                return
            bar.desc = self.desc
            bar.ncols = self._columns()
            bar.n = round(1000 * self.fraction)
            bar.bar_format = self._format()
            bar.refresh()
            self._drawn_at = time.perf_counter()

    def _tick(self) -> None:
        while not self._stop.wait(TICK_S):
            try:
                self._draw()
            except Exception:  # the stream went away: stop ticking
                return

    def close(self) -> None:
        """Clear the line (idempotent)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(2)
        with self._lock:
            if self._bar is not None:
                self._bar.close()
                self._bar = None
        if self in _ACTIVE:
            _ACTIVE.remove(self)

    def __enter__(self) -> Bar:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_line(text: str, stream: TextIO | None = None) -> None:
    """Print one line; a progress bar on screen is cleared first and redrawn after."""
    stream = stream if stream is not None else sys.stderr
    if _ACTIVE:
        from tqdm import tqdm

        tqdm.write(text, file=stream)
    else:
        print(text, file=stream, flush=True)


def clear_all() -> None:
    """Close every bar still up (before an ``error:`` line)."""
    for bar in list(_ACTIVE):
        bar.close()
