"""``run --timings``: wall and CPU seconds and resident memory of each phase, on stderr."""

from __future__ import annotations

import os
import sys
import time
from typing import TextIO

__all__ = ["Phases", "process_age"]


def process_age() -> float | None:
    """Seconds since this process started (Linux ``/proc``; ``None`` elsewhere)."""
    try:
        with open("/proc/self/stat") as fh:
            stat = fh.read()
        # the fields after the command name, which may hold spaces: starttime is field 22
        start_ticks = int(stat.rpartition(")")[2].split()[19])
        return time.clock_gettime(time.CLOCK_BOOTTIME) - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return None


def _memory_mb() -> tuple[float, float] | None:
    """Resident and peak resident memory in MB (``VmRSS``, ``VmHWM``), or None."""
    try:
        with open("/proc/self/status") as fh:
            lines = fh.read().splitlines()
    except OSError:
        return None
    kb = {}
    for line in lines:
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            kb[key] = int(value.split()[0])
    if len(kb) < 2:
        return None
    return kb["VmRSS"] / 1024, kb["VmHWM"] / 1024


class Phases:
    """Consecutive named phases of one command; :meth:`stop` prints their table.

    The first row, ``start-up``, runs from the process start (interpreter and imports)
    to the first :meth:`start`.  CPU is user + system time of every thread; ``rss`` is
    the resident memory at the phase's end and ``peak`` the largest so far (``VmHWM``).
    Does nothing unless ``enabled``.
    """

    def __init__(self, *, enabled: bool = True, stream: TextIO | None = None):
        self.enabled = bool(enabled)
        self.stream = stream
        self.rows: list[tuple[str, float, float, tuple[float, float] | None]] = []
        self._name: str | None = None
        if self.enabled:
            age = process_age()
            self._t0 = time.perf_counter() - (age if age is not None else 0.0)
            self._c0 = 0.0  # process_time() counts from the process start
            self._name = "start-up" if age is not None else "start-up (since main)"

    def _close(self) -> None:
        t, c = time.perf_counter(), time.process_time()
        if self._name is not None:
            self.rows.append((self._name, t - self._t0, c - self._c0, _memory_mb()))
        self._t0, self._c0 = t, c

    def start(self, name: str) -> None:
        """End the current phase and begin ``name``."""
        if self.enabled:
            self._close()
            self._name = name

    def stop(self) -> None:
        """End the current phase and print the table (once)."""
        if not self.enabled or self._name is None:
            return
        self._close()
        self._name = None
        stream = self.stream if self.stream is not None else sys.stderr
        print(f"{'phase':<24} {'wall s':>7} {'cpu s':>7} {'rss MB':>7} {'peak MB':>8}", file=stream)
        for name, wall, cpu, mem in self.rows:
            rss, peak = (f"{mem[0]:7.0f}", f"{mem[1]:8.0f}") if mem else (f"{'-':>7}", f"{'-':>8}")
            print(f"{name:<24} {wall:7.2f} {cpu:7.2f} {rss} {peak}", file=stream)
        wall = sum(r[1] for r in self.rows)
        cpu = sum(r[2] for r in self.rows)
        print(f"{'total':<24} {wall:7.2f} {cpu:7.2f}", file=stream, flush=True)
