"""The fast particle-filter backend (autopilot.pf_kernels) against the numpy reference.

- Same random numbers -> same result: a step of the fast backend is replayed through the numpy
  reference with the fast backend's own noise (read back with normals_for_step), from the same
  particles; states and log-weights must agree to float tolerance.
- Same weights and uniform -> the same resampling ancestors as resampling.systematic.
- Same particles and weights -> the same estimate.
- Different random streams: the noise is standard normal (Kolmogorov-Smirnov and moment tests)
  and the two backends track equally well on the same data.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy import stats

pytest.importorskip("numba")

from autopilot import pf_kernels  # noqa: E402
from autopilot.localizer import AUTO_FAST_MIN_PARTICLES, ParticleFilter, ParticleFilterParams  # noqa: E402
from autopilot.resampling import systematic  # noqa: E402
try:  # pytest puts tests/ on sys.path (rootdir-less layout); python -m pytest also the root
    from test_localizer import DT_S, START, TRACKING_PARAMS, position_errors, rugged_map, run, simulate_truth
except ImportError:  # pragma: no cover
    from tests.test_localizer import DT_S, START, TRACKING_PARAMS, position_errors, rugged_map, run, simulate_truth


class ReplayRng:
    """Stands in for the reference filter's Generator: hands out given normals in its order."""

    def __init__(self, rows):
        self._rows = list(rows)

    def standard_normal(self, shape):
        n = shape[0] if isinstance(shape, tuple) and len(shape) == 2 else 1
        out = np.array(self._rows[:n], dtype=np.float64)
        del self._rows[:n]
        return out if n > 1 else out[0]


def pair(params, bathymetry, seed=0):
    fast = ParticleFilter(dataclasses.replace(params, backend="fast"), bathymetry, initial_east_m=START[0],
                          initial_north_m=START[1], initial_theta_rad=START[2], initial_u_m_s=1.0,
                          rng=np.random.default_rng(seed))
    ref = ParticleFilter(dataclasses.replace(params, backend="numpy"), bathymetry, initial_east_m=START[0],
                         initial_north_m=START[1], initial_theta_rad=START[2], initial_u_m_s=1.0,
                         rng=np.random.default_rng(seed))
    assert fast.backend == "fast" and ref.backend == "numpy"
    np.testing.assert_array_equal(fast.particles, ref.particles)  # reset draws the same stream
    return fast, ref


def next_key(pf):
    clone = np.random.Generator(type(pf._rng.bit_generator)())
    clone.bit_generator.state = pf._rng.bit_generator.state
    return int(clone.integers(0, 2**64, dtype=np.uint64))


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("bias", [False, True])
@pytest.mark.parametrize("updated", [False, True])
def test_a_fast_step_replays_through_the_reference(dtype, bias, updated):
    bathymetry = rugged_map(0)
    params = dataclasses.replace(TRACKING_PARAMS, n_particles=3000, dtype=dtype, estimate_imu_bias=bias,
                                 use_updated_velocity=updated, resample_period=None, ess_threshold_fraction=None)
    fast, ref = pair(params, bathymetry)
    _, samples = simulate_truth(bathymetry, 0, duration_s=1.0)
    tol = dict(rtol=2e-6, atol=2e-5) if dtype == "float32" else dict(rtol=1e-12, atol=1e-9)
    for sample in samples:
        noise = pf_kernels.normals_for_step(next_key(fast), fast.n_particles, 4 if bias else 3)
        k = pf_kernels
        order = ([noise[k.N_BAU], noise[k.N_BAV], noise[k.N_BG]] if bias else []) + [
            noise[k.N_AU], noise[k.N_AV], noise[k.N_G], noise[k.N_PE], noise[k.N_PN]]
        ref._rng = ReplayRng(order)
        fast.step(sample, DT_S)
        ref.step(sample, DT_S)
        np.testing.assert_allclose(fast.particles, ref.particles, **tol)
        lw_tol = dict(rtol=2e-5, atol=1e-3) if dtype == "float32" else dict(rtol=1e-9, atol=1e-8)
        np.testing.assert_allclose(fast.log_weights, ref.log_weights, **lw_tol)


@pytest.mark.parametrize("seed", range(6))
def test_systematic_counts_give_the_reference_indices(seed):
    rng = np.random.default_rng(seed)
    m = int(rng.integers(1, 5000))
    w = rng.random(m) ** int(rng.integers(1, 8))
    w[rng.random(m) < 0.3] = 0.0
    if not w.any():
        w[0] = 1.0
    w /= w.sum()
    u = float(np.random.default_rng(seed).random())
    upper = pf_kernels.systematic_upper(w, u, m)
    np.testing.assert_array_equal(np.repeat(np.arange(m), np.diff(upper, prepend=0)),
                                  systematic(w, np.random.default_rng(seed), m))
    idx = np.empty(m, np.int32)
    pf_kernels.run_chunks(pf_kernels._ancestors_chunk, m, upper, idx, min_chunk=64)  # several chunks
    np.testing.assert_array_equal(idx, systematic(w, np.random.default_rng(seed), m))


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_resampling_and_estimate_match_the_reference(dtype):
    bathymetry = rugged_map(1)
    params = dataclasses.replace(TRACKING_PARAMS, n_particles=4000, dtype=dtype, resample_period=None,
                                 ess_threshold_fraction=None)
    fast, ref = pair(params, bathymetry, seed=3)
    _, samples = simulate_truth(bathymetry, 1, duration_s=2.0)
    for sample in samples:
        fast.step(sample, DT_S)
    ref._x[...] = fast.particles  # same particles and weights in both
    ref._log_w[...] = fast.log_weights
    e_fast, e_ref = fast.estimate(), ref.estimate()
    rel = 1e-6 if dtype == "float32" else 1e-9
    for name in ("east_m", "north_m", "theta_rad", "u_m_s", "v_m_s", "theta_sigma_rad", "ess", "spread_m"):
        assert getattr(e_fast, name) == pytest.approx(getattr(e_ref, name), rel=rel, abs=1e-9), name
    np.testing.assert_allclose(e_fast.covariance_en_m2, e_ref.covariance_en_m2, rtol=rel * 10, atol=1e-12)
    fast._rng = np.random.default_rng(9)
    ref._rng = np.random.default_rng(9)
    fast.resample()
    ref.resample()
    np.testing.assert_allclose(fast.particles, ref.particles, rtol=1e-6 if dtype == "float32" else 1e-12, atol=1e-6)
    assert fast.particles.base is not None or fast.particles.flags.owndata is False  # still a view
    assert np.all(fast.log_weights == 0.0)


def test_noise_is_standard_normal_and_thread_independent(monkeypatch):
    noise = pf_kernels.normals_for_step(12345, 200_000, 3)
    assert noise.dtype == np.float32
    flat = noise.astype(np.float64).ravel()
    assert stats.kstest(flat[:300_000], "norm").pvalue > 1e-4
    assert abs(flat.mean()) < 5 / np.sqrt(flat.size)
    assert flat.var() == pytest.approx(1.0, abs=5 * np.sqrt(2 / flat.size))
    assert stats.kurtosis(flat) == pytest.approx(0.0, abs=0.03)
    # Rows and neighbouring particles are uncorrelated.
    assert abs(np.corrcoef(noise[0], noise[1])[0, 1]) < 0.01
    assert abs(np.corrcoef(noise[0, :-1], noise[0, 1:])[0, 1]) < 0.01
    monkeypatch.setenv("LAUV_PF_THREADS", "1")
    one = pf_kernels.normals_for_step(12345, 200_000, 3)
    monkeypatch.setenv("LAUV_PF_THREADS", "2")
    two = pf_kernels.normals_for_step(12345, 200_000, 3)
    np.testing.assert_array_equal(one, two)
    np.testing.assert_array_equal(one, noise)
    assert not np.array_equal(noise, pf_kernels.normals_for_step(12346, 200_000, 3))


@pytest.mark.parametrize("seed", [0, 1])
def test_both_backends_track_equally_well(seed):
    """Different streams, same model: both must track, with similar error along the run."""
    bathymetry = rugged_map(seed)
    poses, samples = simulate_truth(bathymetry, seed, duration_s=30.0)
    errors = {}
    for backend in ("numpy", "fast"):
        params = dataclasses.replace(TRACKING_PARAMS, n_particles=3000, backend=backend)
        pf = ParticleFilter(params, bathymetry, initial_east_m=START[0], initial_north_m=START[1],
                            initial_theta_rad=START[2], initial_u_m_s=1.0, rng=np.random.default_rng(seed))
        errors[backend] = position_errors(run(pf, samples), poses)
    for err in errors.values():
        assert err[-1] < 2.0
    assert abs(errors["fast"].mean() - errors["numpy"].mean()) < 0.3


def test_float32_fast_matches_float64_fast_without_resampling():
    """Same key stream (the noise is float32 in both): float32 storage costs < 5 cm in 30 s."""
    bathymetry = rugged_map(2)
    _, samples = simulate_truth(bathymetry, 2, duration_s=30.0)
    out = {}
    for dtype in ("float64", "float32"):
        params = dataclasses.replace(TRACKING_PARAMS, n_particles=5000, backend="fast", dtype=dtype,
                                     resample_period=None, ess_threshold_fraction=None)
        pf = ParticleFilter(params, bathymetry, initial_east_m=START[0], initial_north_m=START[1],
                            initial_theta_rad=START[2], initial_u_m_s=1.0, rng=np.random.default_rng(2))
        out[dtype] = np.array([(e.east_m, e.north_m, e.theta_rad) for e in run(pf, samples)])
    diff = out["float64"] - out["float32"]
    assert np.hypot(diff[:, 0], diff[:, 1]).max() < 0.05
    assert np.abs(diff[:, 2]).max() < 2e-3


def test_backend_selection():
    bathymetry = rugged_map(0)
    small = ParticleFilter(ParticleFilterParams(), bathymetry, initial_east_m=50.0, initial_north_m=50.0,
                           initial_theta_rad=0.0, rng=np.random.default_rng(0))
    assert small.backend == "numpy"
    big = ParticleFilter(ParticleFilterParams(n_particles=AUTO_FAST_MIN_PARTICLES), bathymetry, initial_east_m=50.0,
                         initial_north_m=50.0, initial_theta_rad=0.0, rng=np.random.default_rng(0))
    assert big.backend == "fast"
    with pytest.raises(ValueError, match="backend"):
        ParticleFilterParams(backend="cuda")
