"""Resampling schemes for the particle filter: pure functions ``indices = scheme(weights, rng, n)``.

Every scheme takes normalised, non-negative weights of shape [M] and returns ``n`` (default M)
ancestor indices into them, sorted ascending (which keeps copies of one particle adjacent and
the gather that follows cache-friendly). All four are unbiased: E[count_i] = n * w_i. They
differ in the variance of the counts (smallest for systematic, largest for multinomial); see
Douc, Cappe and Moulines (2005), "Comparison of resampling schemes for particle filtering".

A particle of weight zero is never selected: the cumulative sum is divided by its last element,
so that it ends at exactly 1.0 and rounding cannot push a uniform past a flat stretch of it.

Randomness comes only from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

ResamplingScheme = Callable[..., np.ndarray]

__all__ = [
    "RESAMPLING_SCHEMES",
    "ResamplingScheme",
    "effective_sample_size",
    "get_scheme",
    "multinomial",
    "residual",
    "stratified",
    "systematic",
]


def _checked_cumsum(weights: np.ndarray, n: int | None) -> tuple[np.ndarray, int]:
    """Validate weights, return (cumulative sum ending at exactly 1.0, number of draws)."""
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 1 or w.size == 0:
        raise ValueError(f"weights must be a non-empty 1-D array, got shape {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError("weights must be finite and non-negative")
    cumsum = np.cumsum(w)
    total = cumsum[-1]
    if not total > 0:
        raise ValueError("weights must not all be zero")
    # Dividing by the total (rather than trusting the caller's normalisation) makes the last
    # element exactly 1.0, so every uniform in [0, 1) lands inside the array.
    cumsum /= total
    if n is None:
        n = w.size
    elif int(n) != n or n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n!r}")
    return cumsum, int(n)


def _search(cumsum: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Index of the first cumulative weight strictly above each point in [0, 1)."""
    # side="right" skips zero-weight particles (their cumsum equals their predecessor's).
    idx = np.searchsorted(cumsum, points, side="right")
    # Points are < 1.0 == cumsum[-1], so idx <= M - 1 already; the clip only guards against
    # a caller passing weights whose normalisation produced a last element below a point.
    return np.minimum(idx, cumsum.size - 1)


def systematic(weights: np.ndarray, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Systematic (low-variance) resampling: points (U + k) / n with one U ~ U[0, 1).

    Counted directly in O(M + n): the number of points in particle i's slice of [0, 1) is
    ceil(n C_i - U) - ceil(n C_{i-1} - U), which is always floor(n w_i) or ceil(n w_i).
    """
    cumsum, n = _checked_cumsum(weights, n)
    u = rng.random()
    upper = np.ceil(n * cumsum - u)
    # Exactly n for the last particle (cumsum[-1] == 1.0, 0 <= u < 1); clip guards rounding of
    # n * cumsum just above an integer in the middle, which can never exceed n.
    upper = np.clip(upper, 0, n).astype(np.int64)
    upper[-1] = n
    counts = np.diff(upper, prepend=0)
    return np.repeat(np.arange(cumsum.size), counts)


def stratified(weights: np.ndarray, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Stratified resampling: one uniform in each stratum [k/n, (k+1)/n).

    A particle's count differs from n w_i by less than 2 (one partial stratum at each end).
    """
    cumsum, n = _checked_cumsum(weights, n)
    points = (np.arange(n) + rng.random(n)) / n
    return _search(cumsum, points)


def multinomial(weights: np.ndarray, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Multinomial resampling: n independent draws (sorted), O(n log M)."""
    cumsum, n = _checked_cumsum(weights, n)
    points = np.sort(rng.random(n))
    return _search(cumsum, points)


def residual(weights: np.ndarray, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Residual resampling: floor(n w_i) copies of each, the remainder drawn multinomially."""
    cumsum, n = _checked_cumsum(weights, n)
    w = np.asarray(weights, dtype=np.float64)
    expected = n * (w / w.sum())
    # The tolerance keeps n * w = 2.9999999999999996 (an exact 3 up to rounding) from losing
    # its deterministic copy; the bias it could introduce is below 1e-9 per particle.
    counts = np.floor(expected + 1e-9).astype(np.int64)
    if counts.sum() > n:  # only conceivable for M > 1e9 particles
        counts = np.floor(expected).astype(np.int64)
    remainder = n - int(counts.sum())
    if remainder > 0:
        fraction = np.clip(expected - counts, 0.0, None)
        if not fraction.sum() > 0:  # all of expected were integers up to rounding
            fraction = w
        counts += np.bincount(
            _search(np.cumsum(fraction) / fraction.sum(), rng.random(remainder)),
            minlength=w.size,
        )
    return np.repeat(np.arange(w.size), counts)


RESAMPLING_SCHEMES: dict[str, ResamplingScheme] = {
    "systematic": systematic,
    "stratified": stratified,
    "multinomial": multinomial,
    "residual": residual,
}


def get_scheme(name: str) -> ResamplingScheme:
    """The scheme registered under ``name``; ValueError naming the known ones otherwise."""
    try:
        return RESAMPLING_SCHEMES[name]
    except (KeyError, TypeError):
        known = ", ".join(sorted(RESAMPLING_SCHEMES))
        raise ValueError(f"unknown resampling scheme {name!r} (known: {known})") from None


def effective_sample_size(log_weights: np.ndarray) -> float:
    """Kish's ESS = (sum w)^2 / sum w^2 from unnormalised log-weights, in [1, M].

    Computed after subtracting the maximum, so it neither overflows nor underflows to 0/0.
    """
    lw = np.asarray(log_weights, dtype=np.float64)
    if lw.ndim != 1 or lw.size == 0:
        raise ValueError(f"log_weights must be a non-empty 1-D array, got shape {lw.shape}")
    peak = lw.max()
    if not np.isfinite(peak):
        raise ValueError("log_weights must have a finite maximum")
    w = np.exp(lw - peak)
    total = w.sum()
    return float(total * total / np.dot(w, w))
