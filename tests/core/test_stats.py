"""The paired best rule shared by the viewer's table and bench's Table 1."""

import math

import numpy as np
import pytest

from carpal_denoise.evaluation.stats import mean_sd, paired_best


def test_mean_sd_skips_failures_and_uses_ddof_1():
    assert mean_sd([1.0, 3.0, float("nan"), "", None]) == (2.0, pytest.approx(math.sqrt(2)), 2)
    m, sd, n = mean_sd([4.0])
    assert (m, n) == (4.0, 1) and math.isnan(sd)
    assert mean_sd([])[2] == 0


def test_a_consistent_lead_is_marked():
    # b is worse than a by 1.0 +- 0.1 on every draw, although each varies by 5 across draws
    v = paired_best({"a": {0: 10.0, 1: 15.0, 2: 20.0}, "b": {0: 11.1, 1: 15.9, 2: 21.0}})
    assert v.best == "a" and v.runner_up == "b" and v.n == 3
    assert v.lead == pytest.approx(1.0) and v.spread == pytest.approx(np.std([1.1, 0.9, 1.0], ddof=1))
    assert v.decided and not v.single


def test_a_lead_within_the_paired_spread_is_not_marked():
    # a wins on average by 0.23, but loses on one draw: the sd of the differences is 1.1
    v = paired_best({"a": {0: 10.0, 1: 12.0, 2: 11.0}, "b": {0: 10.5, 1: 11.0, 2: 12.2}})
    assert v.best == "a" and v.lead == pytest.approx(0.7 / 3)
    assert v.spread > v.lead and not v.decided


def test_pairing_is_per_draw_not_over_the_pooled_spread():
    # the pooled sds (about 5) dwarf the lead (0.5), but per draw b is always 0.5 worse
    v = paired_best({"a": {0: 0.0, 1: 5.0, 2: 10.0}, "b": {0: 0.5, 1: 5.5, 2: 10.5},
                     "c": {0: 30.0, 1: 30.0, 2: 30.0}})
    assert v.best == "a" and v.runner_up == "b" and v.spread == pytest.approx(0.0) and v.decided


def test_ties_single_draws_and_missing_values():
    tie = paired_best({"a": {0: 1.0, 1: 2.0}, "b": {0: 1.0, 1: 2.0}})
    assert tie.lead == 0 and not tie.decided
    one = paired_best({"a": {0: 1.0}, "b": {0: 2.0}})
    assert one.single and not one.decided and math.isnan(one.spread)
    alone = paired_best({"a": {0: 1.0, 1: 1.0}, "none_ok": {0: float("nan")}})
    assert alone.best == "a" and alone.runner_up is None and not alone.decided
    # only draws both have count: b failed on draw 1
    v = paired_best({"a": {0: 1.0, 1: 1.0, 2: 1.0}, "b": {0: 2.0, 1: float("nan"), 2: 2.5}})
    assert v.n == 2 and v.lead == pytest.approx(1.25)


def test_absolute_ranks_closest_to_zero():
    v = paired_best({"a": {0: -0.2, 1: -0.21}, "b": {0: 0.1, 1: 0.11}}, absolute=True)
    assert v.best == "b" and v.decided
