"""The filter on real-terrain terms: noise densities, the map-error state, the compass and the
innovation (NIS) divergence test. Seeded; each tolerance says where it comes from."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from experiments.closed_loop import inside_ellipse
from autopilot.localizer import EAST, NORTH, THETA, ParticleFilter, ParticleFilterParams
from mission.bathymetry import BathymetryMap
from mission.geodesy import Georeference
from mission.vehicle_interface import SensorSample

GEOREF = Georeference.local_tangent(41.15, -8.75)
DEPTH_M = 5.0


def rugged(seed: int, *, cells: int = 200, cell_m: float = 2.0, relief_m: float = 3.0) -> BathymetryMap:
    rng = np.random.default_rng(seed)
    bumps = gaussian_filter(rng.standard_normal((cells, cells)), 3.0, mode="reflect")
    return BathymetryMap(depth_m=30.0 + relief_m * bumps / bumps.std(), cell_m=cell_m, georef=GEOREF)


def flat(cells: int = 200, cell_m: float = 2.0) -> BathymetryMap:
    return BathymetryMap(depth_m=np.full((cells, cells), 30.0), cell_m=cell_m, georef=GEOREF)


def straight_samples(bathymetry, world, seed: int, *, dt_s: float, duration_s: float, start=(40.0, 200.0),
                     speed_m_s: float = 1.0, sonar_sigma_m: float = 0.2):
    """Truth east at constant speed; IMU readings noise-free (the tests add noise through the
    filter's own model only), sonar measured on ``world``."""
    rng = np.random.default_rng(1000 + seed)
    east, north = start
    samples, truth = [], []
    for k in range(int(round(duration_s / dt_s))):
        east += dt_s * speed_m_s
        z = float(world.depth_at(east, north)) - DEPTH_M + sonar_sigma_m * rng.standard_normal()
        samples.append(SensorSample(time_s=(k + 1) * dt_s, accel_u_m_s2=0.0, accel_v_m_s2=0.0, gyro_r_rad_s=0.0,
                                    depth_m=DEPTH_M, sonar_range_m=z))
        truth.append((east, north))
    return samples, np.array(truth)


def make(params, bathymetry, seed, start=(40.0, 200.0), **kw):
    return ParticleFilter(params, bathymetry, initial_east_m=start[0], initial_north_m=start[1], initial_theta_rad=0.0,
                          initial_u_m_s=1.0, rng=np.random.default_rng(seed), **kw)


# --- process noise as densities --------------------------------------------------------------


@pytest.mark.parametrize("backend", ["numpy", "fast"])
def test_spread_after_60_s_does_not_depend_on_the_sample_time(backend):
    """Same densities, 0.02 s and 0.1 s: the cloud's spread after 60 s on a flat floor agrees.

    The position variance of a velocity / heading random walk grows ~t^3 and is sampled with
    M = 4000 particles: a sample standard deviation has a relative error ~1/sqrt(2M) = 1.1 %;
    the Euler discretisation differs between the rates by (1 - dt/T) terms < 0.5 % at 60 s.
    Tolerance 5 %. The old per-sample noise (velocity += dt * sigma) differs by sqrt(5) here.
    """
    params = ParticleFilterParams(
        n_particles=4000, init_sigma_east_m=0.0, init_sigma_north_m=0.0, init_sigma_theta_rad=0.0,
        init_sigma_u_m_s=0.0, init_sigma_v_m_s=0.0, accel_noise_density_m_s2_rthz=0.01,
        gyro_noise_density_rad_s_rthz=0.005, position_noise_density_m_rthz=0.05, resample_period=None,
        nis_window_s=0.0, backend=backend,
    )
    spreads = {}
    for dt in (0.02, 0.1):
        pf = make(params, flat(), seed=3)
        for _ in range(int(round(60.0 / dt))):
            pf.predict(0.0, 0.0, 0.0, dt)
        x = pf.particles
        spreads[dt] = (float(np.std(x[EAST])), float(np.std(x[NORTH])), float(np.std(x[THETA])))
    for a, b in zip(spreads[0.02], spreads[0.1]):
        assert a == pytest.approx(b, rel=0.05), spreads
    # And the heading spread is the density's: 0.005 * sqrt(60) (sampling error 1.1 %).
    assert spreads[0.1][2] == pytest.approx(0.005 * math.sqrt(60.0), rel=0.05)


# --- the map-error state ----------------------------------------------------------------------


def _world(bathymetry, sigma_m, length_m, seed):
    from sim_vehicle.world import WorldParams, make_world

    return make_world(bathymetry, WorldParams(error_sigma_m=sigma_m, error_length_m=length_m, refine=1),
                      np.random.default_rng(seed))


@pytest.mark.parametrize("backend", ["numpy", "fast"])
def test_map_error_state_keeps_the_filter_consistent_over_a_wrong_map(backend):
    """World = map + a 0.4 m error field (correlation 10 m). A filter that assumes a perfect map
    is overconfident (its 95 % ellipse holds the truth on 0.03-0.19 of the samples, mean 0.09,
    measured with the numpy backend); with the map-error state it covers the truth (measured
    1.00 on every seed; required >= 0.85 over 6 seeds, where a consistent filter scores 0.95)."""
    base = dict(n_particles=3000, init_sigma_east_m=2.0, init_sigma_north_m=2.0, init_sigma_theta_rad=0.0,
                gyro_noise_density_rad_s_rthz=0.0, accel_noise_density_m_s2_rthz=0.005,
                position_noise_density_m_rthz=0.05, resample_period=None, ess_threshold_fraction=0.5,
                sonar_sigma_m=0.2, nis_window_s=0.0, backend=backend)
    modelled = ParticleFilterParams(**base, map_sigma_m=0.6, map_error_length_m=10.0)
    naive = ParticleFilterParams(**base)
    inside = {"modelled": [], "naive": []}
    for seed in range(6):
        bathy = rugged(seed)
        world = _world(bathy, 0.4, 10.0, seed)
        samples, truth = straight_samples(bathy, world, seed, dt_s=0.1, duration_s=120.0)
        for name, params in (("modelled", modelled), ("naive", naive)):
            pf = make(params, bathy, seed)
            hits = []
            for s, t in zip(samples, truth):
                pf.step(s, 0.1)
                est = pf.estimate()
                hits.append(bool(inside_ellipse((est.east_m - t[0], est.north_m - t[1]), est.covariance_en_m2)))
            inside[name].append(np.mean(hits[100:]))  # after the first 10 s
    assert np.mean(inside["modelled"]) >= 0.85, inside
    assert np.mean(inside["naive"]) < np.mean(inside["modelled"]) - 0.2, inside


def test_map_error_backends_agree_in_distribution():
    """The numpy reference and the fused kernels carry the same map-error state. Their noise
    streams differ (equal in distribution, not draw by draw), so runs are compared over seeds:
    the cloud-mean map-error estimate at the end varies by ~0.06 m (sd) between seeds of one
    backend (measured); the two backends' means over 4 seeds agree within 0.1 m, and both
    localise (final error < 3 m, spread ~2.5 m)."""
    bathy = rugged(7)
    world = _world(bathy, 0.5, 10.0, 7)
    samples, truth = straight_samples(bathy, world, 7, dt_s=0.1, duration_s=30.0)
    means = {}
    for backend in ("numpy", "fast"):
        params = ParticleFilterParams(n_particles=4000, map_sigma_m=0.5, map_error_length_m=10.0, sonar_sigma_m=0.2,
                                      resample_period=None, ess_threshold_fraction=0.5, nis_window_s=0.0,
                                      backend=backend)
        b_means = []
        for seed in range(4):
            pf = make(params, bathy, seed=seed)
            for s in samples:
                pf.step(s, 0.1)
            x = pf.particles
            assert x.shape[0] == 7  # five navigation rows + (b, db/ds)
            est = pf.estimate()
            assert math.hypot(est.east_m - truth[-1, 0], est.north_m - truth[-1, 1]) < 3.0
            b_means.append(float(np.mean(x[5])))
        means[backend] = float(np.mean(b_means))
    assert means["numpy"] == pytest.approx(means["fast"], abs=0.1), means


# --- compass ----------------------------------------------------------------------------------


def test_compass_bounds_the_heading_spread():
    """Gyro noise alone random-walks the heading (0.02 rad/sqrt(s): 0.28 rad 2-sigma after 50 s);
    a 2 deg compass every sample keeps it near the compass' own accuracy, around the reading."""
    params = ParticleFilterParams(n_particles=2000, gyro_noise_density_rad_s_rthz=0.02, resample_period=None,
                                  ess_threshold_fraction=0.5, nis_window_s=0.0, compass_sigma_rad=math.radians(2.0))
    free = make(dataclasses.replace(params, compass_sigma_rad=0.0), flat(), seed=0)
    aided = make(params, flat(), seed=0)
    rng = np.random.default_rng(5)
    for k in range(500):
        sample = SensorSample(time_s=(k + 1) * 0.1, accel_u_m_s2=0.0, accel_v_m_s2=0.0, gyro_r_rad_s=0.0,
                              depth_m=DEPTH_M)
        compass = 0.3 + math.radians(2.0) * rng.standard_normal()  # the truth is 0.3 rad
        free.step(sample, 0.1, compass_theta_rad=compass)
        aided.step(sample, 0.1, compass_theta_rad=compass)
    assert free.estimate().theta_sigma_rad > 0.1
    est = aided.estimate()
    assert est.theta_sigma_rad < math.radians(2.0)
    assert est.theta_rad == pytest.approx(0.3, abs=math.radians(2.0))


def test_compass_reading_nan_changes_nothing():
    params = ParticleFilterParams(compass_sigma_rad=0.05)
    pf = make(params, flat(), seed=0)
    before = pf.log_weights.copy()
    assert pf.update_heading(math.nan) is False
    np.testing.assert_array_equal(pf.log_weights, before)


# --- divergence -------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(6))
def test_a_filter_started_100_m_off_is_flagged_within_10_s(seed):
    """Rugged floor (5 m relief at a ~6 m scale): the wrong place's depths stop matching the
    pings within a few metres. (With 3 m relief one seed in four starts where the depths agree
    within the map error for 6 s: no test can tell those apart, and it was flagged at 11 s.)"""
    bathy = rugged(seed, relief_m=5.0)
    # At the survey profile's cruise speed (1.5 m/s): the evidence a test can have grows with
    # the terrain flown over, not with time.
    samples, _ = straight_samples(bathy, bathy, seed, dt_s=0.1, duration_s=30.0, start=(100.0, 200.0),
                                  speed_m_s=1.5)
    params = ParticleFilterParams(n_particles=2000, resample_period=None, ess_threshold_fraction=0.5,
                                  sonar_sigma_m=0.2, map_sigma_m=0.3, map_error_length_m=10.0)
    pf = make(params, bathy, seed, start=(100.0, 100.0))  # the truth is at (100, 200)
    flagged_at = None
    for s in samples:
        pf.step(s, 0.1)
        if pf.estimate().diverged:
            flagged_at = s.time_s
            break
    assert flagged_at is not None and flagged_at <= 10.0, flagged_at
    assert not pf.estimate().localised


@pytest.mark.parametrize("seed", range(4))
def test_a_filter_started_right_is_not_flagged(seed):
    """The false-alarm side: started at the truth, the same filter never trips the test in 60 s
    (per window the quantile is 0.999)."""
    bathy = rugged(seed, relief_m=3.0)
    world = _world(bathy, 0.3, 10.0, seed)
    samples, _ = straight_samples(bathy, world, seed, dt_s=0.1, duration_s=60.0, start=(100.0, 200.0))
    params = ParticleFilterParams(n_particles=2000, resample_period=None, ess_threshold_fraction=0.5,
                                  sonar_sigma_m=0.2, map_sigma_m=0.45, map_error_length_m=10.0)
    pf = make(params, bathy, seed, start=(100.0, 200.0))
    for s in samples:
        pf.step(s, 0.1)
        assert not pf.estimate().diverged, (s.time_s, pf.nis_status())


def test_respread_widens_the_cloud_around_the_estimate():
    bathy = rugged(0)
    pf = make(ParticleFilterParams(n_particles=2000), bathy, seed=0)
    est = pf.estimate()
    pf.respread(25.0, sigma_theta_rad=0.2)
    after = pf.estimate()
    assert after.east_m == pytest.approx(est.east_m, abs=2.0)
    assert after.spread_m == pytest.approx(2 * 25.0, rel=0.1)
    assert after.theta_sigma_rad == pytest.approx(0.2, rel=0.1)
    assert pf.n_respreads == 1
