"""The vehicle as the ground stations see it: one record the service keeps current.

Telemetry (:mod:`~autopilot.service.telemetry`) is built from this record only, so what is
reported and what is flown come from the same place. Positions are the ESTIMATE (the particle
filter); depth is the pressure sensor's; ground truth never gets here.

Clock: ``time_boot_ms`` is the autopilot's clock, which is simulation time (the sensor frames'
time_usec) under SITL; freshness of sensor data is judged on the wall clock (a stopped
simulator must make data stale even though simulation time stops with it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from autopilot.envelope import EnvelopeStatus
from autopilot.guidance import GuidanceOutput
from autopilot.localizer import NavEstimate
from autopilot.service.commander import Mode
from mission.vehicle_interface import ActuatorCommand


@dataclass(frozen=True, kw_only=True)
class SensorHealth:
    """Which inputs are fresh and valid right now (all False while the simulator is lost)."""

    imu: bool = False
    compass: bool = False
    pressure: bool = False
    gps: bool = False  # a fix in the last second (none is expected below the surface)
    sonar: bool = False  # a return in the last few seconds (none when out of range)
    localised: bool = False
    prearm_ok: bool = False
    motors: bool = False  # the simulator is consuming actuator frames


@dataclass(kw_only=True)
class VehicleState:
    sysid: int
    sim_time_us: int = 0
    armed: bool = False
    mode: Mode = Mode.MANUAL
    sim_lost: bool = False
    gcs_lost: bool = False
    initialised: bool = False  # the filter has a pose (after the first GPS fix)
    estimate: NavEstimate | None = None
    not_localised_spread_m: float = 5.0  # the filter's threshold (ESTIMATOR_STATUS ratio)
    # A divergence episode in progress (Navigator.divergence), and whether it surfaced the vehicle.
    nav_diverged: bool = False
    nav_surfacing: bool = False
    depth_m: float = math.nan
    depth_rate_m_s: float = 0.0
    depth_cmd_m: float = 0.0
    yaw_rate_rad_s: float = 0.0  # measured (gyro), paper sign (counter-clockwise)
    command: ActuatorCommand | None = None
    max_thrust_n: float = 10.0
    guidance: GuidanceOutput | None = None
    active_waypoint_en_m: tuple[float, float] | None = None
    goal_en_m: tuple[float, float] | None = None
    following: bool = False
    home_en_m: tuple[float, float] | None = None
    # The route being flown (navigator.ActiveRoute: a GUIDED goal's or the AUTO leg's), or None.
    active_route: Any = None
    sonar_range_m: float = math.nan
    sonar_min_cm: int = 0
    sonar_max_cm: int = 0
    sonar_covariance: int = 255
    pressure_hpa: float = math.nan
    temperature_c: float = math.nan
    health: SensorHealth = field(default_factory=SensorHealth)
    comm_errors: int = 0
    # Frames refused by MAVLink signing: (unsigned, bad signature, replayed), since start.
    signing_refused: tuple[int, int, int] = (0, 0, 0)
    sim_retransmissions: int = 0
    sim_frames: int = 0
    # MISSION_CURRENT: the executor's current item, the plan's size and opaque_id, MAV_MISSION_STATE,
    # mission_mode (1 = in AUTO, 2 = suspended: any other mode)
    mission_seq: int = 0
    mission_total: int = 0
    mission_state: int = 1  # MISSION_STATE_NO_MISSION
    mission_mode: int = 2
    mission_id: int = 0
    # The safety envelope (autopilot.envelope): fences enabled, what is breached, counts.
    envelope: EnvelopeStatus = field(default_factory=EnvelopeStatus)
    fence_action: int = 1  # FENCE_ACTION (FENCE_STATUS.breach_mitigation)

    @property
    def time_boot_ms(self) -> int:
        return (self.sim_time_us // 1000) & 0xFFFFFFFF
