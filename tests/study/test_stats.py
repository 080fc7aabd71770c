"""The study's statistics on hand-made score matrices: known means, covering intervals, paired tests."""

from __future__ import annotations

import numpy as np
import pytest

from moedrive.study import stats

R = 300  # resamples: enough for these checks, fast


def test_mean_and_interval_of_a_matrix():
    rng = np.random.default_rng(0)
    matrix = rng.normal(60.0, 10.0, size=(3, 80))
    interval = stats.mean_interval(matrix, n_resamples=R)
    assert interval.mean == pytest.approx(matrix.mean())
    assert interval.lo < interval.mean < interval.hi
    assert "two-way" in interval.method
    # the route-only standard error is 10 / sqrt(240) ~ 0.65: a 95% interval a few points wide, not tens
    assert 0.5 < interval.width < 8.0


def test_seed_variation_widens_the_interval():
    """Seeds that disagree must widen the interval: resampling the routes alone would hide them."""
    rng = np.random.default_rng(1)
    base = rng.normal(50.0, 5.0, size=(1, 60)).repeat(3, axis=0)
    shifted = base + np.array([[-10.0], [0.0], [10.0]])
    narrow = stats.mean_interval(base, n_resamples=R)
    wide = stats.mean_interval(shifted, n_resamples=R)
    assert wide.mean == pytest.approx(narrow.mean)
    assert wide.width > 3 * narrow.width


def test_one_seed_resamples_routes_and_constant_is_degenerate():
    one_seed = stats.mean_interval([10.0, 20.0, 30.0, 40.0], n_resamples=R)
    assert one_seed.mean == pytest.approx(25.0)
    assert "one seed" in one_seed.method
    assert 10.0 <= one_seed.lo < 25.0 < one_seed.hi <= 40.0
    constant = stats.mean_interval(np.full((3, 5), 100.0), n_resamples=R)
    assert (constant.mean, constant.lo, constant.hi) == (100.0, 100.0, 100.0)


def test_success_matrix_interval_stays_in_range():
    success = np.array([[100.0, 0.0, 100.0, 100.0, 0.0], [100.0, 100.0, 0.0, 100.0, 0.0]])
    interval = stats.mean_interval(success, n_resamples=R)
    assert interval.mean == pytest.approx(60.0)
    assert 0.0 <= interval.lo <= 60.0 <= interval.hi <= 100.0


def test_bad_matrices_are_refused():
    with pytest.raises(ValueError, match="scores: holds NaN"):
        stats.mean_interval([[1.0, float("nan")]])
    with pytest.raises(ValueError, match="non-empty"):
        stats.mean_interval(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="equal"):
        stats.paired_comparison(np.zeros((2, 3)), np.zeros((2, 4)))


def test_constant_shift_is_significant_and_no_shift_is_not():
    rng = np.random.default_rng(2)
    b = rng.normal(60.0, 15.0, size=(3, 50))
    noise = rng.normal(0.0, 1.0, size=b.shape)
    shifted = stats.paired_comparison(b + 5.0 + noise, b, n_resamples=R)
    assert shifted.diff.mean == pytest.approx(5.0 + noise.mean())
    assert shifted.diff.lo > 0.0 and shifted.p_value < 0.01 and shifted.significant
    same = stats.paired_comparison(b + noise, b, n_resamples=R)
    assert same.diff.lo < 0.0 < same.diff.hi
    assert same.p_value > 0.05 and not same.significant
    identical = stats.paired_comparison(b, b, n_resamples=R)
    assert identical.p_value == 1.0 and identical.diff.mean == 0.0


def test_pairing_removes_the_route_variation():
    """Route difficulty varies a lot, the shift is small: only a paired comparison resolves it."""
    rng = np.random.default_rng(3)
    difficulty = rng.uniform(0.0, 100.0, size=(1, 100)).repeat(3, axis=0)
    a = difficulty + 2.0 + rng.normal(0, 0.5, size=difficulty.shape)
    paired = stats.paired_comparison(a, difficulty, n_resamples=R)
    assert paired.significant
    assert paired.diff.width < 1.0
    assert stats.mean_interval(difficulty, n_resamples=R).width > 6.0  # SE ~2.9: width ~11


def test_seed_spread_and_pair_keys():
    spread = stats.seed_spread([[10.0, 20.0], [30.0, 40.0]])
    assert spread["per_seed"] == [15.0, 35.0] and spread["min"] == 15.0 and spread["max"] == 35.0
    assert spread["std"] == pytest.approx(np.std([15.0, 35.0], ddof=1))
    assert stats.pair_keys(["single_expert", "vanilla_moe", "geminus"]) == [
        ("vanilla_moe", "single_expert"),
        ("geminus", "single_expert"),
        ("geminus", "vanilla_moe"),
    ]
