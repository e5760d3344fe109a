"""Wilson intervals and the exact paired tests of the study tables, against hand-computed values."""

import math

import numpy as np
import pytest

from duetwm.eval.stats import crossed_bootstrap, mcnemar_exact, paired_comparison, sign_test, wilson_interval


def test_wilson_interval_matches_hand_computation():
    # 7 of 10: p = 0.7, z = 1.96 -> centre 0.6406, half-width 0.2480 (closed form)
    lo, hi = wilson_interval(7, 10)
    assert lo == pytest.approx(39.68, abs=0.02) and hi == pytest.approx(89.22, abs=0.02)
    lo, hi = wilson_interval(0, 20)  # no success: the interval still has width, starting at 0
    assert lo == 0.0 and hi == pytest.approx(16.11, abs=0.02)
    lo, hi = wilson_interval(20, 20)
    assert hi == 100.0 and lo == pytest.approx(83.89, abs=0.02)
    assert all(math.isnan(x) for x in wilson_interval(0, 0))
    with pytest.raises(ValueError):
        wilson_interval(5, 3)


def test_wilson_interval_narrows_with_more_runs():
    w10 = wilson_interval(7, 10)
    w100 = wilson_interval(70, 100)
    assert (w100[1] - w100[0]) < 0.5 * (w10[1] - w10[0])


def test_sign_test_exact_binomial():
    assert sign_test(0, 0) == 1.0
    assert sign_test(5, 0) == pytest.approx(2 / 32)  # one-sided 1/32, two-sided 1/16
    assert sign_test(0, 5) == sign_test(5, 0)
    # 8 vs 2: P(X <= 2 | n=10) = (1 + 10 + 45) / 1024, doubled
    assert sign_test(8, 2) == pytest.approx(2 * 56 / 1024)
    assert sign_test(5, 5) == 1.0  # balanced: capped at 1
    assert mcnemar_exact(8, 2) == sign_test(8, 2)


def test_paired_comparison_counts_only_shared_runs():
    def rec(ok, fpe_cm):
        return {"success": ok, "final_position_error": fpe_cm / 100.0}

    a = {
        ("t", 0): rec(True, 2.0),
        ("t", 1): rec(True, 3.0),
        ("t", 2): rec(False, 20.0),
        ("t", 3): rec(True, 4.0),
        ("u", 0): rec(True, 1.0),
    }  # ("u", 0) has no partner
    b = {("t", 0): rec(False, 12.0), ("t", 1): rec(True, 3.2), ("t", 2): rec(False, 10.0), ("t", 3): rec(False, 9.0)}
    c = paired_comparison(a, b)
    assert c["pairs"] == 4
    assert (c["both"], c["only_a"], c["only_b"], c["neither"]) == (1, 2, 0, 1)
    assert (c["fpe_wins"], c["fpe_losses"], c["fpe_ties"]) == (2, 1, 1)  # 0.2 cm apart is a tie
    assert c["mcnemar_p"] == pytest.approx(sign_test(2, 0))
    assert c["fpe_sign_p"] == pytest.approx(sign_test(2, 1))


def test_crossed_bootstrap_widens_with_the_spread_between_training_runs():
    # 3 training runs x 20 scenes, 60% pooled either way: identical runs against runs that disagree
    scenes = np.array([1.0] * 12 + [0.0] * 8)
    same = np.stack([scenes] * 3)
    apart = np.stack([np.ones(20), np.r_[np.ones(12), np.zeros(8)], np.r_[np.zeros(16), np.ones(4)]])
    assert same.mean() == apart.mean() == 0.6
    lo_s, hi_s = crossed_bootstrap(same)
    lo_a, hi_a = crossed_bootstrap(apart)
    # identical runs: only the scenes vary, close to the Wilson interval of 12 of 20 (39-78)
    assert 35 <= lo_s <= 45 and 75 <= hi_s <= 82
    # runs at 100 / 60 / 20%: drawing the training runs moves the mean by tens of points
    assert hi_a - lo_a > 1.5 * (hi_s - lo_s) and lo_a < 30 and hi_a > 90
    # one row is the plain bootstrap over scenes; the same seed gives the same interval
    assert crossed_bootstrap(scenes[None]) == crossed_bootstrap(scenes[None]) == (lo_s, hi_s)


def test_crossed_bootstrap_of_a_difference_excludes_zero_only_when_one_entry_leads():
    rng = np.random.default_rng(1)
    a = (rng.random((3, 20)) < 0.9).astype(float)
    b = (rng.random((3, 20)) < 0.2).astype(float)
    lo, hi = crossed_bootstrap(a - b)
    assert lo > 0 and hi <= 100
    lo, hi = crossed_bootstrap(a - a)
    assert lo == hi == 0.0
    lo, hi = crossed_bootstrap(a - a[::-1])  # the same rate, other training runs: around zero
    assert lo < 0 < hi or lo == hi == 0.0


@pytest.mark.parametrize(
    "values, match",
    [(np.ones(5), "shape"), (np.zeros((0, 3)), "shape"), (np.array([[1.0, np.nan]]), "every scene")],
)
def test_crossed_bootstrap_rejects_tables_it_cannot_resample(values, match):
    with pytest.raises(ValueError, match=match):
        crossed_bootstrap(values)
