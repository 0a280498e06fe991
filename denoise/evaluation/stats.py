"""Statistics over noise draws: mean ± sd, and a *best* that is not luck.

Between the best methods on a bone the differences are often a few tenths of a degree,
about the size of the seed-to-seed spread, so "lowest mean" alone can crown a method
by chance.  The rule used by the viewer's table and by ``bench``'s Table 1:

**Paired rule.**  Among the contenders of one column, rank by the mean over their
draws (lower is better; ``absolute=True`` ranks ``|value|``, e.g. volume change).  Let
*best* be the lowest mean and *runner-up* the second lowest.  On every noise draw
(seed) both have a value for, take the difference ``d_s = runner-up_s - best_s``
(same noisy input, so the draw's own difficulty cancels).  The *lead* is the mean of
``d_s`` and the *paired spread* is their sample standard deviation (``ddof=1``).  A
best is **marked only when lead > paired spread** (which needs at least two shared
draws).  With a single shared draw there is no spread: the verdict is ``single``
(the viewer still highlights it, saying it is one draw; ``bench`` does not mark it).

The threshold is the standard deviation of the differences, not their standard
error: deliberately strict (with 3 seeds it asks for a paired t of at least
``sqrt(3)``), and it does not shrink towards nothing as seeds are added, so a mark
means the winner wins on a typical draw, not only on average.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Iterable, Mapping
from dataclasses import dataclass

import numpy as np

__all__ = ["Verdict", "mean_sd", "paired_best"]


def _finite(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) \
        and math.isfinite(float(v))


def mean_sd(values: Iterable) -> tuple[float, float, int]:
    """Mean, sample standard deviation (``ddof=1``) and count of the finite values.

    Non-numbers and NaN are skipped (a failed run).  The sd is NaN with fewer than two
    values, the mean NaN with none.
    """
    xs = np.array([float(v) for v in values if _finite(v)], dtype=np.float64)
    if xs.size == 0:
        return math.nan, math.nan, 0
    sd = float(xs.std(ddof=1)) if xs.size > 1 else math.nan
    return float(xs.mean()), sd, int(xs.size)


@dataclass(frozen=True)
class Verdict:
    """Outcome of :func:`paired_best` for one column.

    Attributes
    ----------
    best, runner_up : hashable or None
        Keys with the lowest and second-lowest mean (``None`` when missing).
    lead : float
        Mean over the shared draws of ``runner_up - best`` (NaN without a runner-up).
    spread : float
        Sample sd of those paired differences (NaN with fewer than two shared draws).
    n : int
        Draws on which both have a value.
    """

    best: Hashable | None
    runner_up: Hashable | None
    lead: float
    spread: float
    n: int

    @property
    def decided(self) -> bool:
        """The best's lead beats the paired spread (at least two shared draws)."""
        return self.best is not None and self.n >= 2 and self.lead > self.spread

    @property
    def single(self) -> bool:
        """One shared draw and a positive lead: a best whose spread is unknown."""
        return self.best is not None and self.n == 1 and self.lead > 0

    def describe(self) -> str:
        """One line for a tooltip or a note."""
        if self.best is None or self.runner_up is None:
            return "no runner-up to compare with"
        if self.n == 0:
            return "no draw shared with the runner-up"
        if self.n == 1:
            return f"single draw: lead {self.lead:.3g} over the runner-up, spread unknown"
        rel = ">" if self.decided else "≤"
        return (f"lead {self.lead:.3g} {rel} paired spread {self.spread:.3g} "
                f"over {self.n} draws")


def paired_best(values: Mapping[Hashable, Mapping[Hashable, float]], *,
                absolute: bool = False) -> Verdict:
    """Apply the paired rule (module docstring) to one column.

    Parameters
    ----------
    values : mapping
        ``{contender: {draw (seed): value}}``; NaN or missing values are skipped.
    absolute : bool
        Rank ``|value|`` (closest to zero is best).

    Returns
    -------
    Verdict
        ``decided`` says whether the best may be marked.  Equal means give a lead of
        0, which never beats a spread: a tie is never marked.
    """
    scores: dict[Hashable, dict[Hashable, float]] = {}
    for key, draws in values.items():
        ok = {s: abs(float(v)) if absolute else float(v) for s, v in draws.items() if _finite(v)}
        if ok:
            scores[key] = ok
    if not scores:
        return Verdict(None, None, math.nan, math.nan, 0)
    order = sorted(scores, key=lambda k: float(np.mean(list(scores[k].values()))))
    best = order[0]
    if len(order) < 2:
        return Verdict(best, None, math.nan, math.nan, 0)
    runner = order[1]
    shared = [s for s in scores[best] if s in scores[runner]]
    d = np.array([scores[runner][s] - scores[best][s] for s in shared], dtype=np.float64)
    if d.size == 0:
        return Verdict(best, runner, math.nan, math.nan, 0)
    spread = float(d.std(ddof=1)) if d.size > 1 else math.nan
    return Verdict(best, runner, float(d.mean()), spread, int(d.size))
