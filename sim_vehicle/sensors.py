"""Simulated LAUV sensors: IMU (paper eq. 12), downward sonar (eq. 13), depth sensor and surface GPS.

Noise follows the paper's Table 1, N(mean, sigma) in SI units; the non-zero means are biases and
are kept (they are what makes dead reckoning drift):

- IMU (eq. 12): ``a_u = du/dt + eps_acc``, ``a_v = dv/dt + eps_acc``, ``g = r + eps_gy``, with
  eps_acc ~ N(0.01, 0.001) m/s^2 drawn independently per axis and eps_gy ~ N(0.01, 0.1) rad/s.
  This is the paper's simplified model: the body-frame derivative of the body velocities
  (relative to the water). A real accelerometer would also sense the centripetal terms
  (a_u = u' - v r, a_v = v' + u r), gravity leaking through pitch/roll, and it cannot tell the
  vehicle's water-relative velocity from the current; none of that is simulated.
- Sonar (eq. 13): ``z = m(x, y) - d + eps_z``, eps_z ~ N(0.01, 0.2) m, looking straight down
  (3-DOF: no pitch or roll). NaN (no return) where the map has no data, where the true range
  ``m - d`` is outside [min_range_m, max_range_m] (this includes a vehicle under the seafloor),
  or on a random dropout. The noisy value is not clipped, exactly as eq. 13.
- Depth sensor: ``d + bias + N(0, sigma)`` (pressure depth, positive down; may read slightly
  negative at the surface, as real ones do).
- GPS: a fix only while the vehicle is shallower than ``surface_depth_m``: the true position plus
  N(0, sigma) per horizontal axis, converted to WGS84 with the map's georeference.

All randomness comes from the ``numpy.random.Generator`` passed in. Every function consumes a
fixed number of draws whatever the geometry (a sonar sample also draws its noise when there is no
return), so changing a map or a range limit does not shift the random stream of later samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from mission.bathymetry import BathymetryMap
from mission.flight_profile import imu_noise_scale
from mission.vehicle_interface import GpsFix


def _check_finite(obj: object) -> None:
    cls = type(obj).__name__
    for f in fields(obj):  # type: ignore[arg-type]
        value = getattr(obj, f.name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{cls}.{f.name} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"{cls}.{f.name} must be finite, got {value!r}")


def _check_non_negative(obj: object, *names: str) -> None:
    for name in names:
        if getattr(obj, name) < 0:
            raise ValueError(f"{type(obj).__name__}.{name} must be >= 0, got {getattr(obj, name)!r}")


@dataclass(frozen=True, kw_only=True)
class ImuNoise:
    """Table 1 accelerometer and gyroscope noise; the ``extra_*`` biases inject faults."""

    accel_bias_m_s2: float = 0.01
    accel_sigma_m_s2: float = 0.001
    gyro_bias_rad_s: float = 0.01
    gyro_sigma_rad_s: float = 0.1
    extra_accel_bias_m_s2: float = 0.0  # added to both axes
    extra_gyro_bias_rad_s: float = 0.0

    def __post_init__(self) -> None:
        _check_finite(self)
        _check_non_negative(self, "accel_sigma_m_s2", "gyro_sigma_rad_s")


@dataclass(frozen=True, kw_only=True)
class SonarParams:
    """Table 1 sonar noise and the return limits (MBARI TRN uses 5..220 m)."""

    bias_m: float = 0.01
    sigma_m: float = 0.2
    max_range_m: float = 200.0
    min_range_m: float = 0.3
    dropout_probability: float = 0.0

    def __post_init__(self) -> None:
        _check_finite(self)
        _check_non_negative(self, "sigma_m", "min_range_m")
        if not 0.0 <= self.dropout_probability <= 1.0:
            raise ValueError(
                f"SonarParams.dropout_probability must be in [0, 1], got {self.dropout_probability!r}"
            )
        if not self.max_range_m > self.min_range_m:
            raise ValueError(
                f"SonarParams.max_range_m ({self.max_range_m!r}) must exceed min_range_m ({self.min_range_m!r})"
            )


@dataclass(frozen=True, kw_only=True)
class DepthSensorParams:
    bias_m: float = 0.0
    sigma_m: float = 0.02

    def __post_init__(self) -> None:
        _check_finite(self)
        _check_non_negative(self, "sigma_m")


@dataclass(frozen=True, kw_only=True)
class GpsParams:
    sigma_m: float = 1.5  # per horizontal axis; also reported as GpsFix.horiz_accuracy_m
    surface_depth_m: float = 0.5  # the antenna is out of the water only above this depth

    def __post_init__(self) -> None:
        _check_finite(self)
        _check_non_negative(self, "sigma_m")
        if not self.surface_depth_m > 0:
            raise ValueError(f"GpsParams.surface_depth_m must be > 0, got {self.surface_depth_m!r}")


@dataclass(frozen=True, kw_only=True)
class CompassParams:
    """Magnetic heading of the vehicle's AHRS: the true heading plus a bias and white noise.

    1.1 deg of noise is what ``lauv-sim``'s magnetometer gives (0.005 G on a 0.25 G field).
    """

    sigma_rad: float = math.radians(1.1)
    bias_rad: float = 0.0

    def __post_init__(self) -> None:
        _check_finite(self)
        _check_non_negative(self, "sigma_rad")


def compass_theta_rad(theta_rad: float, params: CompassParams, rng: np.random.Generator) -> float:
    """Heading from east, counter-clockwise, wrapped to [-pi, pi). One draw."""
    value = theta_rad + params.bias_rad + params.sigma_rad * float(rng.standard_normal())
    return math.remainder(value, 2.0 * math.pi)


def table1_imu(dt_s: float, **extra_biases: float) -> ImuNoise:
    """Table 1's IMU sampled every ``dt_s``: per-sample sigmas x imu_noise_scale(dt_s).

    Table 1 is read as per-sample sigmas at 50 Hz (mission.flight_profile); an IMU sampled more
    slowly averages more internal samples into each reading, so its per-sample noise is smaller
    and its noise density (what the autopilot's filter models) stays the same. Biases do not
    average out. ``extra_biases``: ImuNoise's extra_* fault biases.
    """
    table1 = ImuNoise()
    scale = imu_noise_scale(dt_s)
    return ImuNoise(
        accel_bias_m_s2=table1.accel_bias_m_s2,
        accel_sigma_m_s2=table1.accel_sigma_m_s2 * scale,
        gyro_bias_rad_s=table1.gyro_bias_rad_s,
        gyro_sigma_rad_s=table1.gyro_sigma_rad_s * scale,
        **extra_biases,
    )


def imu_reading(
    accel_u_m_s2: float, accel_v_m_s2: float, r_rad_s: float, noise: ImuNoise, rng: np.random.Generator
) -> tuple[float, float, float]:
    """Eq. 12: (a_u, a_v, g) from the true body accelerations and yaw rate. Three draws."""
    z = rng.standard_normal(3)
    acc_bias = noise.accel_bias_m_s2 + noise.extra_accel_bias_m_s2
    return (
        accel_u_m_s2 + acc_bias + noise.accel_sigma_m_s2 * float(z[0]),
        accel_v_m_s2 + acc_bias + noise.accel_sigma_m_s2 * float(z[1]),
        r_rad_s + noise.gyro_bias_rad_s + noise.extra_gyro_bias_rad_s + noise.gyro_sigma_rad_s * float(z[2]),
    )


def seafloor_depth_m(bathymetry: BathymetryMap, east_m: float, north_m: float) -> float:
    """Scalar ``bathymetry.depth_at``: the same bilinear lookup without numpy's per-call overhead.

    ``BathymetryMap.depth_at`` is vectorised and costs about 20 us for one point; the simulator asks
    for one point per step, so this re-implements its conventions (node lattice, NaN outside or
    where a corner is missing, the last node belongs to the cell on its left/below) for a scalar.
    ``tests/test_sensors.py`` checks that both agree.
    """
    cell = bathymetry.cell_m
    fx = (east_m - bathymetry.east0_m) / cell
    fy = (north_m - bathymetry.north0_m) / cell
    grid = bathymetry.depth_m
    rows, cols = grid.shape
    if not (0.0 <= fx <= cols - 1 and 0.0 <= fy <= rows - 1):
        return math.nan
    ix = min(int(fx), cols - 2)
    iy = min(int(fy), rows - 2)
    tx = fx - ix
    ty = fy - iy
    d00 = float(grid[iy, ix])
    d01 = float(grid[iy, ix + 1])
    d10 = float(grid[iy + 1, ix])
    d11 = float(grid[iy + 1, ix + 1])
    return (d00 * (1 - tx) + d01 * tx) * (1 - ty) + (d10 * (1 - tx) + d11 * tx) * ty


def sonar_range_m(
    bathymetry: BathymetryMap,
    east_m: float,
    north_m: float,
    depth_m: float,
    params: SonarParams,
    rng: np.random.Generator,
) -> float:
    """Eq. 13: downward range to the seafloor, or NaN for no return. Two draws (noise, dropout)."""
    eps = params.bias_m + params.sigma_m * float(rng.standard_normal())
    dropped = float(rng.random()) < params.dropout_probability
    true_range = seafloor_depth_m(bathymetry, east_m, north_m) - depth_m
    # NaN compares False, so a missing map cell also fails this test.
    if dropped or not (params.min_range_m <= true_range <= params.max_range_m):
        return math.nan
    return true_range + eps


def depth_reading_m(depth_m: float, params: DepthSensorParams, rng: np.random.Generator) -> float:
    """Pressure depth, positive down. One draw."""
    return depth_m + params.bias_m + params.sigma_m * float(rng.standard_normal())


def gps_fix(
    bathymetry: BathymetryMap,
    east_m: float,
    north_m: float,
    depth_m: float,
    params: GpsParams,
    rng: np.random.Generator,
) -> GpsFix | None:
    """A WGS84 fix while at the surface (depth < surface_depth_m), else None. Two draws always."""
    z = rng.standard_normal(2)
    if not depth_m < params.surface_depth_m:
        return None
    lat, lon = bathymetry.to_geodetic(east_m + params.sigma_m * float(z[0]), north_m + params.sigma_m * float(z[1]))
    return GpsFix(lat_deg=float(lat), lon_deg=float(lon), horiz_accuracy_m=params.sigma_m)
