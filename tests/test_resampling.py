"""Resampling schemes: unbiasedness, count bounds, zero weights, ESS."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.resampling import (
    RESAMPLING_SCHEMES,
    effective_sample_size,
    get_scheme,
    multinomial,
    residual,
    stratified,
    systematic,
)

# Fixed weights for M = 10: one zero, one dominant, some with M * w an integer, most not.
WEIGHTS = np.array([0.0, 0.31, 0.05, 0.1, 0.02, 0.17, 0.033, 0.2, 0.067, 0.05])
WEIGHTS = WEIGHTS / WEIGHTS.sum()
M = WEIGHTS.size
REPETITIONS = 2000


def _counts(scheme, weights, rng, n=None):
    idx = scheme(weights, rng, n)
    return np.bincount(idx, minlength=weights.size)


@pytest.mark.parametrize("name", sorted(RESAMPLING_SCHEMES))
def test_expected_counts_are_unbiased(name):
    scheme = RESAMPLING_SCHEMES[name]
    rng = np.random.default_rng(12345)
    counts = np.array([_counts(scheme, WEIGHTS, rng) for _ in range(REPETITIONS)])
    mean = counts.mean(axis=0)
    standard_error = counts.std(axis=0, ddof=1) / math.sqrt(REPETITIONS)
    # 4 standard errors; the 1e-9 covers indices whose count is deterministic (SE = 0).
    assert np.all(np.abs(mean - M * WEIGHTS) <= 4 * standard_error + 1e-9), (mean, M * WEIGHTS)


@pytest.mark.parametrize("name", sorted(RESAMPLING_SCHEMES))
def test_returns_n_sorted_indices_and_never_picks_zero_weight(name):
    scheme = RESAMPLING_SCHEMES[name]
    rng = np.random.default_rng(7)
    for n in (None, 1, 3, 10, 37):
        idx = scheme(WEIGHTS, rng, n)
        assert idx.shape == ((M if n is None else n),)
        assert np.issubdtype(idx.dtype, np.integer)
        assert np.all(np.diff(idx) >= 0)
        assert idx.min() >= 0 and idx.max() < M
        assert not np.any(idx == 0)  # WEIGHTS[0] == 0


@pytest.mark.parametrize("name", sorted(RESAMPLING_SCHEMES))
def test_trailing_zero_weights_are_never_picked(name):
    # The last particles' cumulative sum equals 1 up to rounding: a uniform near 1 must not
    # land on them.
    weights = np.array([0.1] * 7 + [0.3, 0.0, 0.0])
    rng = np.random.default_rng(3)
    for _ in range(200):
        assert RESAMPLING_SCHEMES[name](weights, rng).max() <= 7


def test_systematic_counts_within_floor_and_ceil():
    rng = np.random.default_rng(1)
    expected = M * WEIGHTS
    for _ in range(REPETITIONS):
        counts = _counts(systematic, WEIGHTS, rng)
        assert counts.sum() == M
        assert np.all(counts >= np.floor(expected - 1e-9))
        assert np.all(counts <= np.ceil(expected + 1e-9))


def test_stratified_counts_within_two_of_expected():
    # One partial stratum at each end of a particle's slice: |count - M w| < 2 (not the
    # floor/ceil bound of systematic, e.g. M w = 1.5 can give 0 or 3).
    rng = np.random.default_rng(2)
    expected = M * WEIGHTS
    for _ in range(REPETITIONS):
        counts = _counts(stratified, WEIGHTS, rng)
        assert counts.sum() == M
        assert np.all(np.abs(counts - expected) < 2)


def test_residual_keeps_the_deterministic_part():
    rng = np.random.default_rng(4)
    for _ in range(200):
        counts = _counts(residual, WEIGHTS, rng)
        assert counts.sum() == M
        assert np.all(counts >= np.floor(M * WEIGHTS + 1e-9))


def test_multinomial_counts_sum_to_n():
    rng = np.random.default_rng(5)
    assert _counts(multinomial, WEIGHTS, rng).sum() == M


@pytest.mark.parametrize("name", sorted(RESAMPLING_SCHEMES))
def test_same_seed_same_indices(name):
    scheme = RESAMPLING_SCHEMES[name]
    a = scheme(WEIGHTS, np.random.default_rng(99))
    b = scheme(WEIGHTS, np.random.default_rng(99))
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("name", sorted(RESAMPLING_SCHEMES))
def test_uniform_weights_keep_every_particle(name):
    # With uniform weights every scheme still returns M valid indices; systematic and
    # residual return each particle exactly once.
    weights = np.full(50, 1 / 50)
    idx = RESAMPLING_SCHEMES[name](weights, np.random.default_rng(0))
    assert idx.size == 50
    if name in ("systematic", "residual"):
        np.testing.assert_array_equal(idx, np.arange(50))


@pytest.mark.parametrize(
    "weights",
    [
        np.array([0.5, -0.1, 0.6]),
        np.array([0.5, np.nan, 0.5]),
        np.array([0.0, 0.0]),
        np.ones((2, 2)) / 4,
        np.array([]),
    ],
)
def test_invalid_weights_rejected(weights):
    for scheme in RESAMPLING_SCHEMES.values():
        with pytest.raises(ValueError, match="weights"):
            scheme(weights, np.random.default_rng(0))


def test_invalid_n_rejected():
    with pytest.raises(ValueError, match="n must"):
        systematic(WEIGHTS, np.random.default_rng(0), -1)


def test_scheme_lookup_by_name():
    assert get_scheme("systematic") is systematic
    assert set(RESAMPLING_SCHEMES) == {"systematic", "stratified", "multinomial", "residual"}
    with pytest.raises(ValueError, match="unknown resampling scheme 'bogus'"):
        get_scheme("bogus")


def test_effective_sample_size():
    assert effective_sample_size(np.zeros(200)) == pytest.approx(200.0, rel=1e-12)
    # Shift invariance: log-weights are unnormalised.
    assert effective_sample_size(np.full(200, -1234.5)) == pytest.approx(200.0, rel=1e-12)
    one_hot = np.full(200, -np.inf)
    one_hot[17] = 0.0
    assert effective_sample_size(one_hot) == pytest.approx(1.0, rel=1e-12)
    # Two equal particles and the rest negligible: ESS = 2.
    two = np.full(100, -800.0)
    two[[3, 4]] = 5.0
    assert effective_sample_size(two) == pytest.approx(2.0, rel=1e-12)
    with pytest.raises(ValueError):
        effective_sample_size(np.full(3, -np.inf))
