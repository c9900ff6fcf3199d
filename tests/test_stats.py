"""The paired tests on scipy.stats give the p-values of the hand-written sign-flip tests they replaced."""

import numpy as np
import pytest
from scipy import stats

from confsm.evaluation.stats import sign_flip_test

# p-values of the hand-written exact sign-flip test (all 2^n patterns, on the differences and on
# their signed ranks), computed before it was replaced: (p two-sided, p greater, n) per case.
PINNED = {
    "five": (
        [0.8, 1.3, -0.2, 2.1, 0.5],
        (0.125, 0.0625, 5),
        (0.125, 0.0625, 5),
    ),
    "eight": (
        [3.2, -1.1, 0.4, 2.7, 1.9, -0.6, 1.5, 0.9],
        (0.0859375, 0.04296875, 8),
        (0.109375, 0.0546875, 8),
    ),
    "ties_and_zero": (
        [1.0, 1.0, -1.0, 2.0, 0.0, 3.0, -0.5],
        (0.25, 0.125, 7),
        (0.25, 0.125, 6),  # the zero dropped, the ties ranked 2.5
    ),
    "twelve": (
        [0.301, 0.599, 0.026, -0.591, -0.155, -0.692, 0.36, 1.64, -0.192, -0.32, 0.79, 0.657],
        (0.32470703125, 0.162353515625, 12),
        (0.38037109375, 0.190185546875, 12),
    ),
    "outlier": (
        [1.0, 1.0, 1.0, 1.0, -100.0],
        (1.0, 0.53125, 5),
        (0.75, 0.375, 5),
    ),
    "fifteen_ties": (  # beyond scipy's own exact limits for tied ranks: the patterns are still all taken
        [3.0, -1.0, -2.0, 0.0, 0.0, 3.0, 1.0, -2.0, 0.0, 2.0, 3.0, 3.0, 4.0, -1.0, 4.0],
        (0.078125, 0.0390625, 15),
        (0.04931640625, 0.024658203125, 12),
    ),
}


@pytest.mark.parametrize("case", sorted(PINNED))
def test_p_values_equal_the_hand_written_tests(case):
    d, means, ranked = PINNED[case]
    for ranks, (p_two, p_greater, n) in ((False, means), (True, ranked)):
        t = sign_flip_test(d, ranks=ranks)
        assert t["exact"] and t["n"] == n and t["p_min"] == 2 / 2**n
        assert t["p_two_sided"] == pytest.approx(p_two, rel=1e-12)
        assert t["p_greater"] == pytest.approx(p_greater, rel=1e-12)
        assert t["mean"] == pytest.approx(np.mean(d))


def test_one_pair_has_two_sign_patterns():
    # scipy's tests want two observations: one pair is answered as the hand-written test did
    assert sign_flip_test([2.0], ranks=True) == sign_flip_test([2.0])
    t = sign_flip_test([2.0])
    assert (t["n"], t["p_two_sided"], t["p_greater"], t["p_min"]) == (1, 1.0, 0.5, 1.0)
    assert sign_flip_test([-2.0], ranks=True)["p_greater"] == 1.0


def test_random_patterns_beyond_max_exact_are_seeded():
    d = np.random.default_rng(5).normal(0.2, 1.0, 9)
    a = sign_flip_test(d, max_exact=4, draws=2000, seed=1)
    assert not a["exact"] and a["p_min"] is None
    assert sign_flip_test(d, max_exact=4, draws=2000, seed=1) == a
    exact = sign_flip_test(d)["p_two_sided"]
    assert abs(a["p_two_sided"] - exact) < 0.05  # 2000 draws: within a few standard errors


def test_the_exact_tests_give_scipys_p_values():
    """The exact tests enumerate the sign patterns themselves (scipy's exact enumeration costs seconds per
    p-value at 20 pairs): every p-value equals scipy.stats.permutation_test's on the mean and
    scipy.stats.wilcoxon's (by permutation) on the signed ranks, ties, zeros and whole numbers included."""
    rng = np.random.default_rng(11)
    for k in range(60):
        n = 2 + k % 9
        d = rng.normal(0.3, 1.0, n)
        d = np.round(d) if k % 3 == 0 else np.round(d, 1) if k % 3 == 1 else d
        for ranks in (False, True):
            got = sign_flip_test(d, ranks=ranks)
            dd = d[d != 0] if ranks else d
            if len(dd) < 2:
                continue
            for alt, key in (("two-sided", "p_two_sided"), ("greater", "p_greater")):
                if ranks:
                    method = stats.PermutationMethod(n_resamples=2 ** len(dd), random_state=0)
                    want = stats.wilcoxon(dd, alternative=alt, method=method).pvalue
                else:
                    want = stats.permutation_test(
                        (dd,), np.mean, permutation_type="samples", n_resamples=2 ** len(dd), alternative=alt
                    ).pvalue
                assert got[key] == want, (d.tolist(), ranks, alt)


def test_twenty_pairs_are_tested_exactly_on_all_their_sign_patterns():
    d = np.random.default_rng(20).normal(0.25, 1.0, 20)
    signs = 1.0 - 2 * ((np.arange(2**20)[:, None] >> np.arange(20)) & 1)  # all 2^20 patterns, brute force
    means = signs @ d / 20
    t = sign_flip_test(d)
    assert t["exact"] and t["p_min"] == 2 / 2**20
    tol = abs(d.mean()) * 100 * np.finfo(float).eps
    assert t["p_greater"] == np.mean(means >= d.mean() - tol)
    assert t["p_two_sided"] == min(1.0, 2 * min(np.mean(means <= d.mean() + tol), t["p_greater"]))
