"""The terrain-navigation particle filter (paper section 3) on synthetic maps.

The truth trajectories are simulated inline (a few lines of kinematics, explicit Euler as in
eqs. 10-11) with the IMU and sonar errors of the paper's Table 1, from seeded generators.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from autopilot.localizer import (
    EAST,
    NORTH,
    THETA,
    U,
    V,
    NavEstimate,
    ParticleFilter,
    ParticleFilterParams,
)
from mission.bathymetry import BathymetryMap
from mission.geodesy import Georeference
from mission.vehicle_interface import SensorSample

GEOREF = Georeference.local_tangent(41.15, -8.75)
DT_S = 0.1
VEHICLE_DEPTH_M = 20.0
# Table 1, N(mean, sigma): the means are biases.
ACCEL_BIAS_M_S2, ACCEL_SIGMA_M_S2 = 0.01, 0.001
GYRO_BIAS_RAD_S, GYRO_SIGMA_RAD_S = 0.01, 0.1
SONAR_BIAS_M, SONAR_SIGMA_M = 0.01, 0.2
START = (20.0, 40.0, 0.0)  # east_m, north_m, theta_rad


def rugged_map(seed: int) -> BathymetryMap:
    """100 x 100 cells of 1 m: smoothed noise (correlation ~2.5 m), 4 m standard deviation."""
    rng = np.random.default_rng(seed)
    bumps = gaussian_filter(rng.standard_normal((100, 100)), 2.5, mode="reflect")
    return BathymetryMap(depth_m=40.0 + 4.0 * bumps / bumps.std(), cell_m=1.0, georef=GEOREF)


def flat_map(depth_m: float = 40.0) -> BathymetryMap:
    return BathymetryMap(depth_m=np.full((100, 100), depth_m), cell_m=1.0, georef=GEOREF)


def simulate_truth(bathymetry: BathymetryMap, seed: int, duration_s: float):
    """1 m/s with gentle turns; returns true poses [n, 3] and the SensorSamples.

    Explicit Euler (eq. 10 with the velocity and heading at the start of the step, then the
    rates): the sample stamped at the end of a step carries that step's IMU readings and the
    sonar range at the step's end, the convention of ParticleFilter.predict.
    """
    rng = np.random.default_rng(10_000 + seed)
    east, north, theta = START
    u, v = 1.0, 0.0
    poses, samples = [], []
    for k in range(int(round(duration_s / DT_S))):
        t = k * DT_S
        r = 0.3 * 2 * math.pi / 40 * math.cos(2 * math.pi * t / 40)  # heading +-0.3 rad, 40 s
        du = dv = 0.0  # body-frame velocity derivatives (eq. 12's eta-dot)
        east += DT_S * (u * math.cos(theta) - v * math.sin(theta))
        north += DT_S * (u * math.sin(theta) + v * math.cos(theta))
        theta += DT_S * r
        u += DT_S * du
        v += DT_S * dv
        sonar = float(bathymetry.depth_at(east, north)) - VEHICLE_DEPTH_M
        sonar += rng.normal(SONAR_BIAS_M, SONAR_SIGMA_M)
        samples.append(
            SensorSample(
                time_s=(k + 1) * DT_S,
                accel_u_m_s2=du + rng.normal(ACCEL_BIAS_M_S2, ACCEL_SIGMA_M_S2),
                accel_v_m_s2=dv + rng.normal(ACCEL_BIAS_M_S2, ACCEL_SIGMA_M_S2),
                gyro_r_rad_s=r + rng.normal(GYRO_BIAS_RAD_S, GYRO_SIGMA_RAD_S),
                depth_m=VEHICLE_DEPTH_M,
                sonar_range_m=sonar,
            )
        )
        poses.append((east, north, theta))
    return np.array(poses), samples


def make_filter(params: ParticleFilterParams, bathymetry: BathymetryMap, seed: int, **initial):
    kw = dict(
        initial_east_m=START[0],
        initial_north_m=START[1],
        initial_theta_rad=START[2],
        initial_u_m_s=1.0,
    )
    kw.update(initial)
    return ParticleFilter(params, bathymetry, rng=np.random.default_rng(seed), **kw)


def run(pf: ParticleFilter, samples) -> list[NavEstimate]:
    estimates = []
    for sample in samples:
        pf.step(sample, DT_S)
        estimates.append(pf.estimate())
    return estimates


def position_errors(estimates, poses) -> np.ndarray:
    est = np.array([(e.east_m, e.north_m) for e in estimates])
    return np.hypot(*(est - poses[:, :2]).T)


# --- tracking --------------------------------------------------------------------------------

# ESS-triggered resampling (beyond the paper): with the Table 1 IMU and 200 particles the
# paper's fixed 130-sample period alone lets the weights collapse and the filter drift.
# Process noise as densities: the per-sample figures these tests were tuned with at 10 Hz (0.1
# m/s^2, 0.2 rad/s, 0.02 m, 2e-5 per sample), times sqrt(DT_S) (rates) or over it (walks).
RT_DT = math.sqrt(DT_S)
AT_10_HZ = dict(
    accel_noise_density_m_s2_rthz=0.1 * RT_DT,
    gyro_noise_density_rad_s_rthz=0.2 * RT_DT,
    position_noise_density_m_rthz=0.02 / RT_DT,
    accel_bias_walk_m_s2_rts=2e-5 / RT_DT,
    gyro_bias_walk_rad_s_rts=2e-5 / RT_DT,
)
TRACKING_PARAMS = ParticleFilterParams(
    init_sigma_east_m=2.0, init_sigma_north_m=2.0, ess_threshold_fraction=0.5, **AT_10_HZ
)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_tracks_truth_on_rugged_map(seed):
    bathymetry = rugged_map(seed)
    poses, samples = simulate_truth(bathymetry, seed, duration_s=60.0)
    # Dead reckoning with the same IMU readings ends 26..57 m off for seeds 0..7.
    errors = position_errors(run(make_filter(TRACKING_PARAMS, bathymetry, seed), samples), poses)
    assert errors[-1] < 2.0, f"final error {errors[-1]:.2f} m (tolerance: 2 cells)"
    second_half = errors[errors.size // 2 :]
    assert second_half.mean() < 1.5, f"mean error over the second half {second_half.mean():.2f} m"


# --- flat map: dead reckoning ----------------------------------------------------------------


def test_flat_map_spread_grows_as_dead_reckoning_predicts():
    """No terrain information: the cloud diffuses exactly as the velocity random walk says.

    Straight motion along east, heading noise 0, position noise 0, no initial spread: each
    velocity gets sigma_a dt per sample, so after n samples (explicit Euler)
    var(east) = var(north) = sigma_a^2 dt^4 (n - 1) n (2n - 1) / 6  (~ sigma_a^2 dt^4 n^3 / 3).
    """
    sigma_a = 0.1
    params = ParticleFilterParams(
        n_particles=4000,
        init_sigma_east_m=0.0,
        init_sigma_north_m=0.0,
        init_sigma_theta_rad=0.0,
        init_sigma_u_m_s=0.0,
        init_sigma_v_m_s=0.0,
        accel_noise_density_m_s2_rthz=sigma_a * math.sqrt(DT_S),  # sigma_a per sample
        gyro_noise_density_rad_s_rthz=0.0,
        position_noise_density_m_rthz=0.0,
    )
    pf = make_filter(params, flat_map(), seed=0, initial_north_m=50.0)
    rng = np.random.default_rng(1)
    checked = 0
    went_unlocalised = False
    for n in range(1, 301):
        sonar = 20.0 + rng.normal(SONAR_BIAS_M, SONAR_SIGMA_M)
        sample = SensorSample(
            time_s=n * DT_S,
            accel_u_m_s2=0.0,
            accel_v_m_s2=0.0,
            gyro_r_rad_s=0.0,
            depth_m=VEHICLE_DEPTH_M,
            sonar_range_m=sonar,
        )
        pf.step(sample, DT_S)
        est = pf.estimate()
        # Every particle sees the same depth: the weights stay uniform.
        assert est.ess == pytest.approx(params.n_particles, rel=1e-9)
        went_unlocalised |= not est.localised
        if n in (50, 100, 200, 300):
            predicted_var = sigma_a**2 * DT_S**4 * (n - 1) * n * (2 * n - 1) / 6
            cov = est.covariance_en_m2
            assert cov[0, 0] == pytest.approx(predicted_var, rel=0.2)
            assert cov[1, 1] == pytest.approx(predicted_var, rel=0.2)
            assert est.spread_m == pytest.approx(2 * math.sqrt(predicted_var), rel=0.2)
            assert est.east_m == pytest.approx(START[0] + n * DT_S * 1.0, abs=0.2)
            checked += 1
    assert checked == 4
    # Two fixed-period resamplings happened (130, 260) and did not disturb the diffusion.
    assert pf.n_resamples == 2
    # 2-sigma spread reaches 2 * 3 m = 6 m > 5 m by 30 s: the filter says it is lost.
    assert went_unlocalised and not est.localised


# --- update, weights, estimate ---------------------------------------------------------------


def test_nan_sonar_leaves_weights_unchanged():
    bathymetry = rugged_map(0)
    pf = make_filter(TRACKING_PARAMS, bathymetry, seed=0)
    assert pf.update(20.0, VEHICLE_DEPTH_M)  # make the weights non-uniform
    before = pf.log_weights.copy()
    assert not pf.update(math.nan, VEHICLE_DEPTH_M)
    assert not pf.update(20.0, math.nan)
    np.testing.assert_array_equal(pf.log_weights, before)
    # Through step() as well: the particles move, the weights do not.
    sample = SensorSample(
        time_s=0.1, accel_u_m_s2=0.0, accel_v_m_s2=0.0, gyro_r_rad_s=0.0, depth_m=20.0
    )
    assert math.isnan(sample.sonar_range_m)
    params = dataclasses.replace(TRACKING_PARAMS, ess_threshold_fraction=None)
    pf = make_filter(params, bathymetry, seed=0)
    pf.update(20.0, VEHICLE_DEPTH_M)
    before = pf.log_weights.copy()
    pf.step(sample, DT_S)
    np.testing.assert_array_equal(pf.log_weights, before)


def test_update_is_eq3_in_log_domain():
    # A plane of slope 1 m/m in east: the expected range of particle i is 40 + east_i - d.
    east = np.arange(100.0)
    plane = BathymetryMap(depth_m=np.tile(40.0 + east, (100, 1)), cell_m=1.0, georef=GEOREF)
    pf = make_filter(
        ParticleFilterParams(), plane, seed=3, initial_east_m=50.0, initial_north_m=50.0
    )
    x = pf.particles
    sigma = pf.params.sonar_sigma_m
    z = 40.0 + 50.3 - VEHICLE_DEPTH_M
    pf.update(z, VEHICLE_DEPTH_M)
    zbar = 40.0 + x[EAST] - VEHICLE_DEPTH_M
    expected = -((zbar - z) ** 2) / (2 * sigma**2)
    expected = np.maximum(expected, pf.params.log_likelihood_floor)
    np.testing.assert_allclose(pf.log_weights, expected - expected.max(), atol=1e-9)
    assert pf.log_weights.max() == 0.0


def test_off_map_particles_get_the_floor_and_die_at_resampling():
    bathymetry = flat_map()
    params = ParticleFilterParams(n_particles=2000, init_sigma_east_m=8.0, init_sigma_north_m=8.0)
    for scheme in ("systematic", "stratified", "multinomial", "residual"):
        # Centred 3 m inside the map's west edge: about a third of the particles are off it.
        pf = make_filter(
            dataclasses.replace(params, scheme=scheme),
            bathymetry,
            seed=5,
            initial_east_m=3.0,
            initial_north_m=50.0,
        )
        off_map = pf.particles[EAST] < 0
        assert off_map.sum() > 100
        pf.update(40.0 - VEHICLE_DEPTH_M, VEHICLE_DEPTH_M)  # exact for every on-map particle
        lw = pf.log_weights
        assert np.all(np.isfinite(lw))
        np.testing.assert_allclose(lw[off_map], params.log_likelihood_floor, atol=1e-9)
        np.testing.assert_allclose(lw[~off_map], 0.0, atol=1e-9)
        pf.resample()
        after = bathymetry.depth_at(pf.particles[EAST], pf.particles[NORTH])
        assert np.all(np.isfinite(after)), scheme
        np.testing.assert_array_equal(pf.log_weights, 0.0)


def test_no_data_hole_inside_the_map_gets_the_floor():
    depth = np.full((100, 100), 40.0)
    depth[40:60, 40:60] = np.nan
    bathymetry = BathymetryMap(depth_m=depth, cell_m=1.0, georef=GEOREF)
    params = ParticleFilterParams(n_particles=1000, init_sigma_east_m=10.0, init_sigma_north_m=10.0)
    pf = make_filter(params, bathymetry, seed=6, initial_east_m=40.0, initial_north_m=50.0)
    x = pf.particles
    in_hole = np.isnan(bathymetry.depth_at(x[EAST], x[NORTH]))
    assert in_hole.sum() > 100
    pf.update(20.0, VEHICLE_DEPTH_M)
    np.testing.assert_allclose(pf.log_weights[in_hole], params.log_likelihood_floor, atol=1e-9)
    np.testing.assert_allclose(pf.log_weights[~in_hole], 0.0, atol=1e-9)
    pf.resample()
    assert np.all(np.isfinite(bathymetry.depth_at(pf.particles[EAST], pf.particles[NORTH])))


def test_weighted_mean_equals_eq2_plain_mean_when_uniform():
    pf = make_filter(ParticleFilterParams(), rugged_map(1), seed=2)
    est = pf.estimate()
    x = pf.particles
    assert est.east_m == pytest.approx(x[EAST].mean(), abs=1e-12)
    assert est.north_m == pytest.approx(x[NORTH].mean(), abs=1e-12)
    assert est.u_m_s == pytest.approx(x[U].mean(), abs=1e-12)
    assert est.v_m_s == pytest.approx(x[V].mean(), abs=1e-12)
    assert est.theta_rad == pytest.approx(
        math.atan2(np.sin(x[THETA]).mean(), np.cos(x[THETA]).mean()), abs=1e-12
    )
    assert est.ess == pytest.approx(pf.n_particles)
    np.testing.assert_allclose(
        est.covariance_en_m2, np.cov(x[EAST], x[NORTH], bias=True), atol=1e-12
    )
    # With non-uniform weights it is the weighted mean.
    pf.update(20.0, VEHICLE_DEPTH_M)
    w = np.exp(pf.log_weights)
    est = pf.estimate()
    assert est.east_m == pytest.approx(np.average(x[EAST], weights=w), abs=1e-12)
    assert est.ess < pf.n_particles


def test_heading_mean_is_circular():
    params = ParticleFilterParams(init_sigma_theta_rad=0.1)
    pf = make_filter(params, rugged_map(0), seed=1, initial_theta_rad=math.pi)
    est = pf.estimate()
    # Particles straddle +-pi: an arithmetic mean would give ~0.
    assert abs(abs(est.theta_rad) - math.pi) < 0.02
    assert est.theta_sigma_rad == pytest.approx(0.1, rel=0.15)


# --- prediction ------------------------------------------------------------------------------


@pytest.mark.parametrize("use_updated_velocity", [False, True])
def test_predict_is_eq10_without_noise(use_updated_velocity):
    params = ParticleFilterParams(
        n_particles=3,
        init_sigma_east_m=0.0,
        init_sigma_north_m=0.0,
        init_sigma_theta_rad=0.0,
        init_sigma_u_m_s=0.0,
        init_sigma_v_m_s=0.0,
        accel_noise_density_m_s2_rthz=0.0,
        gyro_noise_density_rad_s_rthz=0.0,
        position_noise_density_m_rthz=0.0,
        use_updated_velocity=use_updated_velocity,
    )
    pf = make_filter(
        params, flat_map(), seed=0, initial_theta_rad=0.5, initial_u_m_s=1.0, initial_v_m_s=0.2
    )
    pf.predict(0.3, -0.1, 0.2, 0.5)
    if use_updated_velocity:
        th, u, v = 0.5 + 0.5 * 0.2, 1.0 + 0.5 * 0.3, 0.2 - 0.5 * 0.1
    else:
        th, u, v = 0.5, 1.0, 0.2
    east = START[0] + 0.5 * (u * math.cos(th) - v * math.sin(th))
    north = START[1] + 0.5 * (u * math.sin(th) + v * math.cos(th))
    x = pf.particles
    np.testing.assert_allclose(x[EAST], east, atol=1e-12)
    np.testing.assert_allclose(x[NORTH], north, atol=1e-12)
    np.testing.assert_allclose(x[THETA], 0.6, atol=1e-12)
    np.testing.assert_allclose(x[U], 1.15, atol=1e-12)
    np.testing.assert_allclose(x[V], 0.15, atol=1e-12)


def test_predict_rejects_bad_inputs():
    pf = make_filter(ParticleFilterParams(), flat_map(), seed=0)
    with pytest.raises(ValueError, match="dt_s"):
        pf.predict(0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="gyro_r_rad_s"):
        pf.predict(0.0, 0.0, math.nan, 0.1)


# --- resampling inside the filter ------------------------------------------------------------


def test_fixed_period_resampling_counts_samples():
    bathymetry = rugged_map(2)
    _, samples = simulate_truth(bathymetry, seed=0, duration_s=30.0)
    pf = make_filter(ParticleFilterParams(), bathymetry, seed=0)
    for k, sample in enumerate(samples, start=1):
        resampled = pf.step(sample, DT_S)
        assert resampled == (k % 130 == 0)
        assert pf.estimate().samples_since_resample == k % 130
        if resampled:
            np.testing.assert_array_equal(pf.log_weights, 0.0)
    assert pf.n_resamples == 2


def test_ess_triggered_resampling_keeps_ess_above_threshold():
    bathymetry = rugged_map(2)
    _, samples = simulate_truth(bathymetry, seed=0, duration_s=20.0)
    params = ParticleFilterParams(resample_period=None, ess_threshold_fraction=0.5)
    pf = make_filter(params, bathymetry, seed=0)
    for sample in samples:
        resampled = pf.step(sample, DT_S)
        assert resampled or pf.effective_sample_size() >= 0.5 * params.n_particles
    assert pf.n_resamples > 5


def test_ess_collapse_at_resampling_raises_not_localised():
    east = np.arange(100.0)
    plane = BathymetryMap(depth_m=np.tile(40.0 + east, (100, 1)), cell_m=1.0, georef=GEOREF)
    params = ParticleFilterParams(sonar_sigma_m=0.001, init_sigma_east_m=1.0)
    pf = make_filter(params, plane, seed=0, initial_east_m=50.0, initial_north_m=50.0)
    best = pf.particles[EAST][17]
    pf.update(40.0 + best - VEHICLE_DEPTH_M, VEHICLE_DEPTH_M)  # only particle 17 fits
    assert pf.effective_sample_size() < 2.0
    pf.resample()
    est = pf.estimate()
    assert not est.localised
    assert est.spread_m < params.not_localised_spread_m  # the spread alone would say fine
    pf.resample()  # uniform weights now: ESS = M at this resampling clears the flag
    assert pf.estimate().localised


def test_roughening_jitters_the_clones():
    east = np.arange(100.0)
    plane = BathymetryMap(depth_m=np.tile(40.0 + east, (100, 1)), cell_m=1.0, georef=GEOREF)
    for k, expect_unique in ((0.0, False), (0.2, True)):
        params = ParticleFilterParams(sonar_sigma_m=0.05, roughening_k=k)
        pf = make_filter(params, plane, seed=0, initial_east_m=50.0, initial_north_m=50.0)
        pf.update(40.0 + 50.0 - VEHICLE_DEPTH_M, VEHICLE_DEPTH_M)
        pf.resample()
        n_unique = np.unique(pf.particles[EAST]).size
        assert (n_unique == params.n_particles) == expect_unique


# --- reset, accessors ------------------------------------------------------------------------


def test_reset_reinitialises_around_a_new_fix():
    bathymetry = rugged_map(0)
    _, samples = simulate_truth(bathymetry, seed=0, duration_s=5.0)
    pf = make_filter(TRACKING_PARAMS, bathymetry, seed=0)
    run(pf, samples)
    pf.reset(70.0, 30.0, 1.0, u_m_s=0.5, sigma_east_m=3.0, sigma_north_m=3.0)
    est = pf.estimate()
    assert est.ess == pytest.approx(pf.n_particles)
    assert est.samples_since_resample == 0 and pf.n_resamples == 0
    assert est.east_m == pytest.approx(70.0, abs=0.7)
    assert est.north_m == pytest.approx(30.0, abs=0.7)
    assert est.theta_rad == pytest.approx(1.0, abs=0.01)
    assert math.sqrt(est.covariance_en_m2[0, 0]) == pytest.approx(3.0, rel=0.15)


def test_accessors_are_read_only():
    pf = make_filter(ParticleFilterParams(), flat_map(), seed=0)
    assert pf.particles.shape == (5, 200)
    with pytest.raises(ValueError):
        pf.particles[EAST, 0] = 1.0
    with pytest.raises(ValueError):
        pf.log_weights[0] = 1.0
    with pytest.raises(ValueError):
        pf.estimate().covariance_en_m2[0, 0] = 1.0


def test_rejects_wrong_types():
    with pytest.raises(TypeError, match="rng"):
        ParticleFilter(
            ParticleFilterParams(),
            flat_map(),
            initial_east_m=0.0,
            initial_north_m=0.0,
            initial_theta_rad=0.0,
            rng=np.random.RandomState(0),
        )


# --- parameters ------------------------------------------------------------------------------


def test_defaults_are_the_papers_settings():
    p = ParticleFilterParams()
    assert p.n_particles == 200  # section 5.2
    assert p.resample_period == 130  # "importance resampling ... every 130 samples"
    assert p.ess_threshold_fraction is None
    assert p.scheme == "systematic"
    assert p.roughening_k == 0.0
    assert p.dtype == "float64"


@pytest.mark.parametrize(
    "field, value",
    [
        ("n_particles", 0),
        ("n_particles", -5),
        ("n_particles", 2.5),
        ("n_particles", True),
        ("init_sigma_east_m", -1.0),
        ("init_sigma_theta_rad", math.nan),
        ("accel_noise_density_m_s2_rthz", -0.1),
        ("gyro_noise_density_rad_s_rthz", math.inf),
        ("position_noise_density_m_rthz", -0.01),
        ("map_sigma_m", -0.3),
        ("map_error_length_m", math.nan),
        ("nis_quantile", 1.0),
        ("nis_min_pings", 0),
        ("sonar_sigma_m", 0.0),
        ("sonar_sigma_m", -0.5),
        ("log_likelihood_floor", 0.0),
        ("log_likelihood_floor", -math.inf),
        ("resample_period", 0),
        ("resample_period", 1.5),
        ("ess_threshold_fraction", 0.0),
        ("ess_threshold_fraction", 1.5),
        ("ess_threshold_fraction", -0.1),
        ("scheme", "bogus"),
        ("roughening_k", -0.2),
        ("not_localised_spread_m", 0.0),
        ("min_ess_fraction", 1.5),
        ("dtype", "float16"),
    ],
)
def test_invalid_parameters_rejected_naming_the_parameter(field, value):
    with pytest.raises(ValueError, match=field):
        ParticleFilterParams(**{field: value})


def test_parameters_are_frozen_and_keyword_only():
    p = ParticleFilterParams()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.n_particles = 10  # type: ignore[misc]
    with pytest.raises(TypeError):
        ParticleFilterParams(200)  # type: ignore[misc]
    assert ParticleFilterParams(ess_threshold_fraction=1.0).ess_threshold_fraction == 1.0
    assert ParticleFilterParams(resample_period=None).resample_period is None


# --- float32 ---------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_float32_matches_float64_without_resampling(seed):
    """Same seed, same random stream: only arithmetic differs (30 s, rugged map).

    Without resampling no discrete decision can diverge, so the estimates must agree closely:
    5 cm in position, 2 mrad in heading.
    """
    bathymetry = rugged_map(seed)
    _, samples = simulate_truth(bathymetry, seed, duration_s=30.0)
    results = {}
    for dtype in ("float64", "float32"):
        params = dataclasses.replace(
            TRACKING_PARAMS, ess_threshold_fraction=None, resample_period=None, dtype=dtype
        )
        pf = make_filter(params, bathymetry, seed)
        assert pf.particles.dtype == np.dtype(dtype)
        results[dtype] = np.array([(e.east_m, e.north_m, e.theta_rad) for e in run(pf, samples)])
    diff = results["float64"] - results["float32"]
    assert np.hypot(diff[:, 0], diff[:, 1]).max() < 0.05
    assert np.abs(diff[:, 2]).max() < 2e-3


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_float32_tracks_like_float64_with_resampling(seed):
    """With resampling, a resampling decision eventually differs and the two runs become two
    Monte Carlo realisations: both must track, and stay within 0.5 m RMS of each other."""
    bathymetry = rugged_map(seed)
    poses, samples = simulate_truth(bathymetry, seed, duration_s=30.0)
    results = {}
    for dtype in ("float64", "float32"):
        pf = make_filter(dataclasses.replace(TRACKING_PARAMS, dtype=dtype), bathymetry, seed)
        estimates = run(pf, samples)
        assert position_errors(estimates, poses)[-1] < 2.0
        results[dtype] = np.array([(e.east_m, e.north_m) for e in estimates])
    diff = np.hypot(*(results["float64"] - results["float32"]).T)
    assert math.sqrt(np.mean(diff**2)) < 0.5
