"""The autopilot's step: sensors in, actuator command out, from the estimate only.

``AutopilotCore.step(sample, dt_s)`` runs the localizer (predict from the IMU, weight by the
sonar against the map, resample when due), then guidance and control on the *estimated* pose.
It is the same step whether the vehicle is in this process (the paper reproduction) or behind a
MAVLink link (SITL); it never sees ground truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from autopilot.guidance import GuidanceOutput, GuidanceParams, WaypointFollower
from autopilot.localizer import NavEstimate, ParticleFilter, ParticleFilterParams
from autopilot.planner import PlannerParams
from mission.bathymetry import BathymetryMap
from mission.flight_profile import TABLE1_SAMPLE_TIME_S, FlightProfile
from mission.vehicle_interface import ActuatorCommand, SensorSample


def terrain_nav_filter_params(**overrides) -> ParticleFilterParams:
    """The filter configuration the autopilot flies with (validated by ``lauv-reproduce``).

    The paper's particle count and resampling period, plus per-particle IMU bias states whose
    prior comes from the rest calibration (:meth:`AutopilotCore.apply_calibration`); with the
    biases modelled, the process noise can stay at the sensors' own noise (Table 1 gyro sigma,
    a little above the accelerometer's) instead of being inflated to swallow the biases.
    """
    settings = dict(
        n_particles=200,
        resample_period=130,
        estimate_imu_bias=True,
        # Table 1 gyro sigma, a little above the accelerometer's, per sample at 50 Hz.
        accel_noise_density_m_s2_rthz=0.02 * math.sqrt(TABLE1_SAMPLE_TIME_S),
        gyro_noise_density_rad_s_rthz=0.1 * math.sqrt(TABLE1_SAMPLE_TIME_S),
    )
    settings.update(overrides)
    return ParticleFilterParams(**settings)


def filter_params_for(profile: FlightProfile, bathymetry: BathymetryMap, **overrides) -> ParticleFilterParams:
    """The filter the autopilot flies with on a map of this profile's kind.

    ``toy`` and ``regional``: :func:`terrain_nav_filter_params` (what lauv-reproduce validated on
    the paper's maps). ``survey`` (harbour grids, see mission.flight_profile): beyond the paper,
    because on real seafloor its filter loses the vehicle --

    - the map's survey error as a Rao-Blackwellised state of every particle (map_sigma_m, its
      correlation length), so the reported spread covers the true error;
    - the compass fused underwater (the gyro of Table 1 alone random-walks the heading by
      0.8 deg/sqrt(s): hundreds of metres of cross-track error on a harbour crossing);
    - process noise at the sensors' densities (twice Table 1's accelerometer), and bias walks
      of a MEMS-class bias instability (1e-6 per sqrt(s)) instead of the toy's fast ones, which
      over a 20-minute flight spread the cloud by ~100 m along the track in trials;
    - ESS-triggered resampling (ESS < M/2, MBARI TRN uses 0.75 M) instead of the paper's fixed
      130-sample period, and more particles (profile.particles).
    """
    if profile.kind != "survey":
        return terrain_nav_filter_params(**overrides)
    settings = dict(
        n_particles=profile.particles,
        resample_period=None,
        ess_threshold_fraction=0.5,
        accel_noise_density_m_s2_rthz=0.002 * math.sqrt(TABLE1_SAMPLE_TIME_S),
        accel_bias_walk_m_s2_rts=1e-6,
        gyro_bias_walk_rad_s_rts=1e-6,
        sonar_sigma_m=profile.sonar_sigma_m,
        map_sigma_m=profile.map_sigma_m,
        map_error_length_m=profile.map_error_length_m(bathymetry),
        compass_sigma_rad=math.radians(profile.compass_sigma_deg),
        compass_bias_sigma_rad=math.radians(profile.compass_bias_sigma_deg),
        # The vehicle is aligned at rest (the calibration): its speed is known to be 0 then.
        init_sigma_u_m_s=0.005,
        init_sigma_v_m_s=0.005,
        not_localised_spread_m=max(5.0, 3.0 * bathymetry.cell_m),
    )
    settings.update(overrides)
    return terrain_nav_filter_params(**settings)


def planner_params_for(profile: FlightProfile, filter_params: ParticleFilterParams, **overrides) -> PlannerParams:
    """The planner the autopilot plans with on a map of this profile's kind: the paper's MDP
    weights, the profile's payoff and hazard margins, and the filter's own noise figures (so the
    information payoff is in the units of the filter's accuracy)."""
    settings = dict(
        payoff=profile.planner_payoff,
        terrain_quantile=profile.terrain_quantile,
        information_sigma_m=profile.information_sigma_m,
        sonar_sigma_m=filter_params.sonar_sigma_m,
        map_sigma_m=filter_params.map_sigma_m,
        map_error_length_m=filter_params.map_error_length_m,
        ping_spacing_m=profile.cruise_speed_m_s * profile.dt_s,
        hazard_margin_m=profile.hazard_margin_m,
        hazard_soft_m=profile.hazard_soft_m,
    )
    settings.update(overrides)
    return PlannerParams(**settings)


@dataclass(frozen=True, kw_only=True)
class AutopilotConfig:
    filter: ParticleFilterParams = field(default_factory=terrain_nav_filter_params)
    guidance: GuidanceParams = field(default_factory=GuidanceParams)
    vehicle_depth_m: float = 20.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.vehicle_depth_m) and self.vehicle_depth_m >= 0):
            raise ValueError(f"vehicle_depth_m must be a non-negative number, got {self.vehicle_depth_m}")


class ImuCalibration:
    """Bias estimate from samples taken at rest (the alignment every INS does before a mission).

    At rest the true body accelerations and yaw rate are zero, so the mean readings are the
    biases; their standard errors say how well they are known.
    """

    def __init__(self) -> None:
        self._n = 0
        self._sum = np.zeros(3)
        self._sum_sq = np.zeros(3)

    def add(self, sample: SensorSample) -> None:
        x = np.array([sample.accel_u_m_s2, sample.accel_v_m_s2, sample.gyro_r_rad_s])
        if np.isfinite(x).all():
            self._n += 1
            self._sum += x
            self._sum_sq += x * x

    @property
    def n_samples(self) -> int:
        return self._n

    def biases(self) -> tuple[float, float, float]:
        """(accel_u_m_s2, accel_v_m_s2, gyro_rad_s) mean readings; zeros before any sample."""
        if self._n == 0:
            return (0.0, 0.0, 0.0)
        m = self._sum / self._n
        return (float(m[0]), float(m[1]), float(m[2]))

    def standard_errors(self) -> tuple[float, float, float]:
        if self._n < 2:
            return (math.inf, math.inf, math.inf)
        m = self._sum / self._n
        var = np.maximum(self._sum_sq / self._n - m * m, 0.0) * self._n / (self._n - 1)
        se = np.sqrt(var / self._n)
        return (float(se[0]), float(se[1]), float(se[2]))


class AutopilotCore:
    """Localizer + waypoint guidance for one vehicle. Create, ``initialise``, ``set_route``, ``step``."""

    def __init__(self, config: AutopilotConfig, bathymetry: BathymetryMap, rng: np.random.Generator) -> None:
        self._config = config
        self._map = bathymetry
        self._rng = rng
        self._filter: ParticleFilter | None = None
        self._follower: WaypointFollower | None = None
        self._last_guidance: GuidanceOutput | None = None
        self._imu_bias = (0.0, 0.0, 0.0)  # subtracted from every IMU reading

    @property
    def config(self) -> AutopilotConfig:
        return self._config

    @property
    def filter(self) -> ParticleFilter:
        if self._filter is None:
            raise RuntimeError("AutopilotCore.initialise() has not been called")
        return self._filter

    @property
    def last_guidance(self) -> GuidanceOutput | None:
        return self._last_guidance

    @property
    def route_finished(self) -> bool:
        return self._follower is not None and self._follower.finished

    def initialise(self, *, east_m: float, north_m: float, theta_rad: float, u_m_s: float = 0.0) -> None:
        """Start the filter around a known pose (the GPS fix taken before the dive)."""
        self._filter = ParticleFilter(
            self._config.filter,
            self._map,
            initial_east_m=east_m,
            initial_north_m=north_m,
            initial_theta_rad=theta_rad,
            initial_u_m_s=u_m_s,
            rng=self._rng,
        )

    @property
    def imu_bias(self) -> tuple[float, float, float]:
        return self._imu_bias

    def set_imu_bias(self, accel_u_m_s2: float, accel_v_m_s2: float, gyro_rad_s: float) -> None:
        """Correct every later IMU reading by these biases (from an :class:`ImuCalibration`)."""
        bias = (float(accel_u_m_s2), float(accel_v_m_s2), float(gyro_rad_s))
        if not all(math.isfinite(b) for b in bias):
            raise ValueError(f"IMU biases must be finite, got {bias}")
        self._imu_bias = bias

    def apply_calibration(self, calibration: ImuCalibration, *, east_m: float, north_m: float, theta_rad: float) -> None:
        """Correct the IMU by a rest calibration and restart the filter at the (unchanged) pose.

        The readings are corrected by the measured biases from now on; when the filter carries
        bias states they then model the *residual* bias, whose prior spread is the calibration's
        standard error (inflated by 1.5 for the bias's slow wander).
        """
        if calibration.n_samples < 2:
            raise ValueError("IMU calibration needs at least two samples at rest")
        self.set_imu_bias(*calibration.biases())
        se_u, se_v, se_g = calibration.standard_errors()
        self.filter.reset(
            east_m,
            north_m,
            theta_rad,
            sigma_accel_bias_m_s2=1.5 * max(se_u, se_v),
            sigma_gyro_bias_rad_s=1.5 * se_g,
        )

    def set_route(self, waypoints_en_m) -> None:
        self._follower = WaypointFollower(waypoints_en_m, self._config.guidance)
        self._last_guidance = None  # of the previous route

    def clear_route(self) -> None:
        """Drop the route: commands become zero thrust at the configured depth."""
        self._follower = None
        self._last_guidance = None

    def estimate(self) -> NavEstimate:
        return self.filter.estimate()

    def step(self, sample: SensorSample, dt_s: float, *, compass_theta_rad: float = math.nan) -> ActuatorCommand:
        """Fuse one sensor sample (covering the last ``dt_s``) and a compass heading (NaN: none;
        used when the filter's compass_sigma_rad > 0) and return the next command."""
        bu, bv, bg = self._imu_bias
        if bu or bv or bg:
            sample = replace(
                sample,
                accel_u_m_s2=sample.accel_u_m_s2 - bu,
                accel_v_m_s2=sample.accel_v_m_s2 - bv,
                gyro_r_rad_s=sample.gyro_r_rad_s - bg,
            )
        self.filter.step(sample, dt_s, compass_theta_rad=compass_theta_rad)
        return self.command(sample.gyro_r_rad_s)

    def command(self, yaw_rate_rad_s: float = 0.0) -> ActuatorCommand:
        """Guidance and control from the current estimate (also used before the first sample)."""
        depth_cmd = self._config.vehicle_depth_m
        if self._follower is None:
            self._last_guidance = None
            return ActuatorCommand(thrust_n=0.0, yaw_torque_n_m=0.0, depth_cmd_m=depth_cmd)
        est = self.filter.estimate()
        g = self._follower.update(est.east_m, est.north_m, est.theta_rad, yaw_rate_rad_s, est.u_m_s)
        self._last_guidance = g
        return ActuatorCommand(thrust_n=g.thrust_n, yaw_torque_n_m=g.yaw_torque_n_m, depth_cmd_m=depth_cmd)
