"""The paper's method, Algorithm 1 of Salim & Ben Hamza.

:mod:`.kernel` (Eqs. 10-11, 17), :mod:`.balancing` (Eq. 12), :mod:`.solve` (the CG of
Eq. 16) and :mod:`.algorithm` (the outer loop, the ``ours`` method and its presets) are
the fast path; :mod:`.reference` is the same algorithm written plainly, to be read beside
the paper, and the fast path is tested against it.  ``docs/method.md`` maps every
equation to its function.
"""

from carpal_denoise.method.algorithm import OURS, PARAMS, PRESETS, OursSolver, denoise

__all__ = ["OURS", "PARAMS", "PRESETS", "OursSolver", "denoise"]
