"""Wilson intervals and the exact paired tests of the study tables, against hand-computed values."""

import math

import pytest

from duetwm.eval.stats import mcnemar_exact, paired_comparison, sign_test, wilson_interval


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
