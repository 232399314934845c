"""Sensor models: Table 1 noise statistics, sonar gating and dropout, GPS, parameter validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mission.bathymetry import BathymetryMap
from mission.geodesy import Georeference
from sim_vehicle.sensors import (
    DepthSensorParams,
    GpsParams,
    ImuNoise,
    SonarParams,
    depth_reading_m,
    gps_fix,
    imu_reading,
    seafloor_depth_m,
    sonar_range_m,
)

N = 100_000
GEOREF = Georeference.local_tangent(41.15, -8.75)


def flat_map(depth_m: float = 50.0) -> BathymetryMap:
    return BathymetryMap(depth_m=np.full((21, 21), depth_m), cell_m=10.0, georef=GEOREF)


def rough_map() -> BathymetryMap:
    rng = np.random.default_rng(7)
    depth = 40.0 + 10.0 * rng.random((30, 40))
    depth[5:9, 10:14] = np.nan  # a hole with no data
    return BathymetryMap(depth_m=depth, cell_m=5.0, georef=GEOREF, east0_m=-50.0, north0_m=20.0)


def assert_gaussian(x: np.ndarray, mean: float, sigma: float) -> None:
    """Mean within 4 standard errors, standard deviation within 2 %."""
    n = x.size
    assert abs(x.mean() - mean) < 4 * sigma / math.sqrt(n), (x.mean(), mean)
    assert x.std(ddof=1) == pytest.approx(sigma, rel=0.02)


# --- IMU -----------------------------------------------------------------------------------------
def test_imu_noise_matches_table_1():
    rng = np.random.default_rng(1)
    noise = ImuNoise()
    samples = np.array([imu_reading(0.0, 0.0, 0.0, noise, rng) for _ in range(N)])
    assert_gaussian(samples[:, 0], 0.01, 0.001)
    assert_gaussian(samples[:, 1], 0.01, 0.001)
    assert_gaussian(samples[:, 2], 0.01, 0.1)
    # The two accelerometer axes draw independent noise.
    corr = np.corrcoef(samples[:, 0], samples[:, 1])[0, 1]
    assert abs(corr) < 4 / math.sqrt(N)


def test_imu_adds_noise_to_the_true_values_and_fault_biases():
    rng = np.random.default_rng(2)
    noise = ImuNoise(extra_accel_bias_m_s2=0.05, extra_gyro_bias_rad_s=-0.02)
    samples = np.array([imu_reading(0.3, -0.2, 0.4, noise, rng) for _ in range(20_000)])
    assert_gaussian(samples[:, 0], 0.3 + 0.06, 0.001)
    assert_gaussian(samples[:, 1], -0.2 + 0.06, 0.001)
    assert_gaussian(samples[:, 2], 0.4 - 0.01, 0.1)


def test_noiseless_imu_is_exact():
    quiet = ImuNoise(accel_bias_m_s2=0.0, accel_sigma_m_s2=0.0, gyro_bias_rad_s=0.0, gyro_sigma_rad_s=0.0)
    assert imu_reading(0.1, 0.2, 0.3, quiet, np.random.default_rng(0)) == (0.1, 0.2, 0.3)


# --- map lookup ----------------------------------------------------------------------------------
def test_scalar_seafloor_lookup_equals_depth_at():
    bathy = rough_map()
    e_min, e_max, n_min, n_max = bathy.extent_m
    rng = np.random.default_rng(3)
    east = rng.uniform(e_min - 20, e_max + 20, 5000)
    north = rng.uniform(n_min - 20, n_max + 20, 5000)
    # Exactly on nodes and on the far edges, where the last-cell rule matters.
    east = np.concatenate([east, [e_min, e_max, e_max, e_min, -50.0 + 5 * 12, e_max]])
    north = np.concatenate([north, [n_min, n_max, n_min, n_max, 20.0 + 5 * 7, 20.0 + 5 * 3.5]])
    expected = bathy.depth_at(east, north)
    got = np.array([seafloor_depth_m(bathy, float(e), float(n)) for e, n in zip(east, north)])
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12, equal_nan=True)
    assert np.isnan(got).any() and np.isfinite(got).any()


# --- sonar ---------------------------------------------------------------------------------------
def test_sonar_noise_matches_table_1():
    bathy = flat_map(50.0)
    rng = np.random.default_rng(4)
    params = SonarParams()
    z = np.array([sonar_range_m(bathy, 100.0, 100.0, 20.0, params, rng) for _ in range(N)])
    assert np.isfinite(z).all()
    assert_gaussian(z - (50.0 - 20.0), 0.01, 0.2)


def test_sonar_follows_the_map_under_the_vehicle():
    bathy = rough_map()
    quiet = SonarParams(bias_m=0.0, sigma_m=0.0)
    rng = np.random.default_rng(5)
    for east, north in [(0.0, 30.0), (60.0, 100.0), (123.4, 77.7)]:
        expected = float(bathy.depth_at(east, north)) - 10.0
        assert sonar_range_m(bathy, east, north, 10.0, quiet, rng) == pytest.approx(expected, abs=1e-12)


def test_sonar_no_return_cases():
    rng = np.random.default_rng(6)
    params = SonarParams()
    deep = flat_map(250.0)
    assert math.isnan(sonar_range_m(deep, 50.0, 50.0, 20.0, params, rng))  # 230 m > 200 m
    assert not math.isnan(sonar_range_m(deep, 50.0, 50.0, 60.0, params, rng))  # 190 m
    bathy = flat_map(50.0)
    assert math.isnan(sonar_range_m(bathy, -1.0, 50.0, 20.0, params, rng))  # off the map (west)
    assert math.isnan(sonar_range_m(bathy, 50.0, 200.5, 20.0, params, rng))  # off the map (north)
    assert math.isnan(sonar_range_m(bathy, 50.0, 50.0, 49.8, params, rng))  # 0.2 m < min range
    assert math.isnan(sonar_range_m(bathy, 50.0, 50.0, 55.0, params, rng))  # under the seafloor
    holed = rough_map()
    assert math.isnan(sonar_range_m(holed, -50.0 + 5 * 11.5, 20.0 + 5 * 6.5, 10.0, params, rng))  # no data
    assert math.isnan(sonar_range_m(bathy, 50.0, 50.0, 20.0, SonarParams(max_range_m=25.0), rng))


@pytest.mark.parametrize("p", [0.0, 0.1, 0.5, 1.0])
def test_sonar_dropout_rate(p: float):
    bathy = flat_map(50.0)
    rng = np.random.default_rng(8)
    params = SonarParams(dropout_probability=p)
    n = 20_000
    z = np.array([sonar_range_m(bathy, 100.0, 100.0, 20.0, params, rng) for _ in range(n)])
    rate = np.isnan(z).mean()
    # Binomial: within 4 standard deviations of the configured rate (exact at 0 and 1).
    assert abs(rate - p) <= 4 * math.sqrt(p * (1 - p) / n)


def test_sonar_consumes_the_same_draws_with_or_without_a_return():
    bathy = flat_map(50.0)
    a, b = np.random.default_rng(9), np.random.default_rng(9)
    sonar_range_m(bathy, 100.0, 100.0, 20.0, SonarParams(), a)
    sonar_range_m(bathy, -500.0, 100.0, 20.0, SonarParams(), b)  # off the map
    assert a.random() == b.random()


# --- depth sensor --------------------------------------------------------------------------------
def test_depth_sensor_noise():
    rng = np.random.default_rng(10)
    d = np.array([depth_reading_m(20.0, DepthSensorParams(), rng) for _ in range(N)])
    assert_gaussian(d, 20.0, 0.02)
    biased = np.array([depth_reading_m(20.0, DepthSensorParams(bias_m=0.1, sigma_m=0.0), rng) for _ in range(5)])
    assert np.all(biased == 20.1)


# --- GPS -----------------------------------------------------------------------------------------
def test_gps_only_at_the_surface():
    bathy = flat_map()
    rng = np.random.default_rng(11)
    assert gps_fix(bathy, 10.0, 10.0, 0.6, GpsParams(), rng) is None
    assert gps_fix(bathy, 10.0, 10.0, 0.5, GpsParams(), rng) is None
    fix = gps_fix(bathy, 10.0, 10.0, 0.4, GpsParams(), rng)
    assert fix is not None and fix.horiz_accuracy_m == 1.5


def test_gps_fix_is_georeferenced_with_the_configured_noise():
    bathy = flat_map()
    rng = np.random.default_rng(12)
    n = 4000
    fixes = [gps_fix(bathy, 120.0, -30.0, 0.0, GpsParams(), rng) for _ in range(n)]
    lat = np.array([f.lat_deg for f in fixes])
    lon = np.array([f.lon_deg for f in fixes])
    east, north = bathy.to_local(lat, lon)
    for err in (east - 120.0, north + 30.0):
        assert abs(err.mean()) < 4 * 1.5 / math.sqrt(n)
        assert err.std(ddof=1) == pytest.approx(1.5, rel=0.05)  # 4000 samples: SE of std ~1.1 %
    quiet = gps_fix(bathy, 120.0, -30.0, 0.0, GpsParams(sigma_m=0.0), rng)
    e0, n0 = bathy.to_local(quiet.lat_deg, quiet.lon_deg)
    assert float(e0) == pytest.approx(120.0, abs=1e-6) and float(n0) == pytest.approx(-30.0, abs=1e-6)
    assert 41.0 < quiet.lat_deg < 41.3 and -8.9 < quiet.lon_deg < -8.6


# --- validation ----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "cls, field, value",
    [
        (ImuNoise, "accel_sigma_m_s2", -0.001),
        (ImuNoise, "gyro_sigma_rad_s", -0.1),
        (ImuNoise, "accel_bias_m_s2", math.nan),
        (ImuNoise, "extra_gyro_bias_rad_s", math.inf),
        (SonarParams, "sigma_m", -0.2),
        (SonarParams, "dropout_probability", 1.5),
        (SonarParams, "dropout_probability", -0.1),
        (SonarParams, "max_range_m", 0.1),
        (SonarParams, "min_range_m", -1.0),
        (SonarParams, "bias_m", "0.01"),
        (DepthSensorParams, "sigma_m", -0.02),
        (GpsParams, "sigma_m", -1.0),
        (GpsParams, "surface_depth_m", 0.0),
    ],
)
def test_invalid_sensor_params_rejected_naming_the_field(cls, field: str, value):
    with pytest.raises(ValueError, match=field):
        cls(**{field: value})
