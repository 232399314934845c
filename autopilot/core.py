"""The autopilot's step: sensors in, actuator command out, from the estimate only.

``AutopilotCore.step(sample, dt_s)`` runs the localizer (predict from the IMU, weight by the
sonar against the map, resample when due), then guidance and control on the *estimated* pose.
It is the same step whether the vehicle is in this process (the paper reproduction) or behind a
MAVLink link (SITL); it never sees ground truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from autopilot.guidance import GuidanceOutput, GuidanceParams, WaypointFollower
from autopilot.localizer import NavEstimate, ParticleFilter, ParticleFilterParams
from mission.bathymetry import BathymetryMap
from mission.vehicle_interface import ActuatorCommand, SensorSample


@dataclass(frozen=True, kw_only=True)
class AutopilotConfig:
    filter: ParticleFilterParams = field(default_factory=ParticleFilterParams)
    guidance: GuidanceParams = field(default_factory=GuidanceParams)
    vehicle_depth_m: float = 20.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.vehicle_depth_m) and self.vehicle_depth_m >= 0):
            raise ValueError(f"vehicle_depth_m must be a non-negative number, got {self.vehicle_depth_m}")


class AutopilotCore:
    """Localizer + waypoint guidance for one vehicle. Create, ``initialise``, ``set_route``, ``step``."""

    def __init__(self, config: AutopilotConfig, bathymetry: BathymetryMap, rng: np.random.Generator) -> None:
        self._config = config
        self._map = bathymetry
        self._rng = rng
        self._filter: ParticleFilter | None = None
        self._follower: WaypointFollower | None = None
        self._last_guidance: GuidanceOutput | None = None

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

    def set_route(self, waypoints_en_m) -> None:
        self._follower = WaypointFollower(waypoints_en_m, self._config.guidance)

    def estimate(self) -> NavEstimate:
        return self.filter.estimate()

    def step(self, sample: SensorSample, dt_s: float) -> ActuatorCommand:
        """Fuse one sensor sample (covering the last ``dt_s``) and return the next command."""
        self.filter.step(sample, dt_s)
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
