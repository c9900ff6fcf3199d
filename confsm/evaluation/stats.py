"""Statistics over the seeds of a comparison: learning curves, samples to a threshold, paired tests.

A learning curve is read from a run's metrics lines (`curve`: samples and value per epoch where a
metric was measured) and aggregated over seeds (`aggregate`). `samples_to_threshold` interpolates
where a curve comes down to a threshold. The paired test (`sign_flip_test`) takes the per-seed
differences between two arms: an exact sign-flip permutation test on the differences
(`scipy.stats.permutation_test`, paired samples), or on their signed ranks (the Wilcoxon
signed-rank test, `scipy.stats.wilcoxon`, as a permutation test so that ties are exact too). The exact
tests enumerate the sign patterns here, with scipy's rule and its p-values (tests/test_stats.py): scipy's
own enumeration takes seconds per p-value at 20 seeds, and a comparison makes hundreds.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np
from scipy import stats


def sign_flip_test(
    d: Iterable[float | None], ranks: bool = False, max_exact: int = 20, draws: int = 200_000, seed: int = 0
) -> dict[str, Any]:
    """Paired permutation test of mean(d) = 0 by flipping the signs of the differences `d` (None and
    NaN left out).

    With `ranks`, the Wilcoxon signed-rank test instead (zeros dropped, ties averaged): less swayed by
    one outlying seed. Exact (all 2^n sign patterns) for n <= `max_exact`, else `draws` random
    patterns. Returns the mean difference, the two-sided p, the one-sided p for mean(d) > 0 and the
    smallest two-sided p n pairs allow (2 / 2^n: 0.0625 for 5 seeds).
    """
    d = np.asarray([x for x in d if x is not None and not math.isnan(x)], float)
    mean = float(d.mean()) if len(d) else None
    if ranks:
        d = d[d != 0]  # as wilcoxon's zero_method="wilcox" does: n counts what is left
    n = len(d)
    if n == 0:
        return {"n": 0, "mean": mean, "p_two_sided": 1.0 if ranks and mean is not None else None,
                "p_greater": None, "p_min": None, "exact": True}  # fmt: skip
    exact = n <= max_exact
    resamples = 2**n if exact else draws  # scipy runs the exact test when it covers every pattern
    p = {alt: _p_value(d, ranks, alt, resamples, seed) for alt in ("two-sided", "greater")}
    return {
        "n": n,
        "mean": mean,
        "p_two_sided": p["two-sided"],
        "p_greater": p["greater"],
        "p_min": float(2.0 / 2**n) if exact else None,
        "exact": exact,
    }


def _p_value(d: np.ndarray, ranks: bool, alternative: str, resamples: int, seed: int) -> float:
    """The sign-flip (or, with `ranks`, Wilcoxon signed-rank) p-value of the nonzero-length `d`."""
    if len(d) == 1:  # scipy wants two observations; one pair has two sign patterns, d and -d
        return 0.5 if alternative == "greater" and d[0] > 0 else 1.0
    # A sign flip leaves |d|, and so its ranks, as they are: each pair adds one of two values to the statistic.
    # The mean adds -d_i or d_i to the sum (divided by n at the end, as np.mean does: whole numbers stay
    # exact); the signed-rank statistic scipy.stats.wilcoxon tests by permutation, the sum of the ranks of
    # |d| where d > 0, adds 0 or rank_i.
    statistic: Callable[..., Any] = np.mean
    if ranks:
        r = stats.rankdata(np.abs(d))
        observed, lo, hi, scale = float(np.sum((d > 0) * r)), np.zeros(len(d)), r, 1.0

        def statistic(x: np.ndarray, axis: int = -1) -> np.ndarray:
            return np.sum((np.moveaxis(x, axis, -1) > 0) * r, axis=-1)
    else:
        observed, lo, hi, scale = float(np.mean(d)), -d, d, float(len(d))
    if resamples < 2 ** len(d):  # too many patterns: scipy draws `resamples` of them
        res = stats.permutation_test(
            (d,), statistic, permutation_type="samples", vectorized=True, n_resamples=resamples,
            alternative=alternative, random_state=seed,
        )  # fmt: skip
        return float(res.pvalue)
    # Exact: the statistic under all 2^n sign patterns, as the sums of a pattern of each half (2^(n/2) each,
    # added pairwise), and scipy.stats.permutation_test's rule on them (its tolerance for equal values
    # included). scipy itself enumerates the patterns in Python: seconds per p-value at 20 pairs.
    half = len(d) // 2
    null = np.add.outer(_pattern_sums(lo[:half], hi[:half]), _pattern_sums(lo[half:], hi[half:])).ravel() / scale
    gamma = abs(observed) * np.finfo(float).eps * 100
    less, greater = int(np.count_nonzero(null <= observed + gamma)), int(np.count_nonzero(null >= observed - gamma))
    count = {"less": less, "greater": greater, "two-sided": 2 * min(less, greater)}[alternative]
    return min(1.0, count / len(null))


def _pattern_sums(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The sum of one of (lo_i, hi_i) for each i, over all 2^len choices."""
    sums = np.zeros(1)
    for a, b in zip(lo, hi, strict=True):
        sums = np.concatenate([sums + a, sums + b])
    return sums


def samples_to_threshold(x: Sequence[float | None], y: Sequence[float | None], threshold: float) -> float | None:
    """The first sample count where the curve `y(x)` comes down to `threshold`, linearly interpolated
    (points without a value, None or NaN, are skipped)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    keep = ~(np.isnan(x) | np.isnan(y))
    x, y = x[keep], y[keep]
    ok = np.flatnonzero(y <= threshold)
    if not len(ok):
        return None
    i = int(ok[0])
    if i == 0 or y[i] == y[i - 1]:
        return float(x[i])
    return float(x[i - 1] + (y[i - 1] - threshold) * (x[i] - x[i - 1]) / (y[i - 1] - y[i]))


def curve(metrics: Sequence[Mapping[str, Any]], task: str, key: str) -> dict[int, tuple[float, float]]:
    """{epoch: (samples, value)} where the run with these metrics lines measured `key` for `task`
    (`s_space_share`: S-space steps over the epoch's steps)."""
    out = {}
    for m in metrics:
        t = m["tasks"].get(task)
        if t is None:
            continue  # not the task's stage
        v = t["s_space_steps"] / t["epoch_steps"] if key == "s_space_share" and t.get("epoch_steps") else t.get(key)
        if v is not None:
            out[m["epoch"]] = (float(t["samples"]), float(v))
    return out


def aggregate(runs: Mapping[int, Sequence[Mapping[str, Any]]], task: str, key: str) -> dict[str, list] | None:
    """Mean, sd, median, min and max over the seeds (`runs`: seed -> metrics lines) that measured `key`
    at each epoch (`n` of them).

    A seed without a value at an epoch (not evaluated then, or a diverged network's NaN) is left
    out there and is None in `per_seed`.
    """
    curves = [curve(m, task, key) for m in runs.values()]
    epochs = sorted(set().union(*curves)) if curves else []
    if not epochs:
        return None
    v = np.array([[c[e][1] if e in c else np.nan for e in epochs] for c in curves])
    x = np.array([[c[e][0] if e in c else np.nan for e in epochs] for c in curves])
    n = (~np.isnan(v)).sum(0)
    with np.errstate(invalid="ignore"):
        sd = np.array([np.std(col[~np.isnan(col)], ddof=1) if k > 1 else 0.0 for col, k in zip(v.T, n, strict=True)])

    def plain(a: np.ndarray) -> list[float | None]:
        return [None if np.isnan(y) else float(y) for y in a]

    return {
        "epochs": epochs,
        "n": n.tolist(),
        "samples": plain(np.nanmean(x, 0)),
        "mean": plain(np.nanmean(v, 0)),
        "sd": plain(sd),
        "median": plain(np.nanmedian(v, 0)),
        "min": plain(np.nanmin(v, 0)),
        "max": plain(np.nanmax(v, 0)),
        "per_seed": [plain(row) for row in v],
    }
