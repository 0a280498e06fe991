"""``seconds`` counts a method's work, never its one-time imports or warm-up (issue 12, item 8).

The checks compare clock readings, not durations against thresholds: when the warm-up
runs before the clock starts, ``seconds`` cannot exceed the time from the warm-up's end
to the run's end, however loaded the machine is.
"""

from __future__ import annotations

import subprocess
import sys
import time

from conftest import icosphere

from carpal_denoise.registry import Method, Progress

PAUSE = 0.2  # a stand-in for a slow first import


def _copy(V, F, *, topology):
    yield Progress(1.0, "copy")
    return V.copy(), {"iterations": 1}


def test_warmup_hook_runs_once_before_the_clock_starts():
    calls = []

    def warmup():
        time.sleep(PAUSE)
        calls.append(time.perf_counter())

    method = Method("timing-hook", "Hook", "copies its input", _copy, warmup=warmup)
    V, F = icosphere(1)
    result = method.run(V, F)
    end = time.perf_counter()
    assert len(calls) == 1
    assert result.seconds <= end - calls[0]  # nothing before the hook's end was counted
    method.run(V, F)
    assert len(calls) == 1  # once per process


def test_default_warm_up_is_an_untimed_first_run():
    """Without a hook, the first call of ``iterate`` (with its lazy import) is not timed."""
    done = []

    def lazy(V, F, *, topology):
        if not done:
            time.sleep(PAUSE)  # the first call of the process pays for an import
        yield Progress(1.0, "copy")
        done.append(time.perf_counter())
        return V.copy(), {"iterations": 1}

    method = Method("timing-lazy", "Lazy", "copies its input", lazy)
    V, F = icosphere(1)
    result = method.run(V, F)
    end = time.perf_counter()
    assert len(done) == 2  # the octahedron, then the real run
    assert result.seconds <= end - done[0]


def test_laplacian_pays_the_open3d_import_in_its_warm_up():
    """In a fresh process, open3d is imported by the warm-up, before any timed run."""
    code = (
        "import sys\n"
        "from carpal_denoise.registry import get_method\n"
        "m = get_method('laplacian')\n"
        "before = 'open3d' in sys.modules\n"
        "m.warm_up()\n"
        "print(before, 'open3d' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "True"], out.stdout + out.stderr


def test_keep_freed_memory_is_accepted_by_glibc():
    import platform

    from carpal_denoise.runtime import keep_freed_memory

    ok = keep_freed_memory()
    assert ok is (platform.system() == "Linux" and platform.libc_ver()[0] == "glibc")
