"""The data that crosses between the vehicle (real or simulated) and the autopilot.

These frozen records are the in-process form of what a later transport carries (MAVLink
HIL_SENSOR / DISTANCE_SENSOR / HIL_GPS one way, HIL_ACTUATOR_CONTROLS the other), so the
autopilot's step function is the same in one process and across processes.

Angles follow the paper: ``theta_rad`` is the heading measured from east, counter-clockwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, kw_only=True)
class GpsFix:
    """A surface position fix (WGS84) with its horizontal accuracy."""

    lat_deg: float
    lon_deg: float
    horiz_accuracy_m: float


@dataclass(frozen=True, kw_only=True)
class SensorSample:
    """One sample of every vehicle sensor, taken at ``time_s`` (simulation or vehicle time)."""

    time_s: float
    accel_u_m_s2: float  # body surge acceleration (paper eq. 12)
    accel_v_m_s2: float  # body sway acceleration
    gyro_r_rad_s: float  # yaw rate
    depth_m: float  # pressure depth of the vehicle, positive down
    sonar_range_m: float = math.nan  # downward range to the seafloor; NaN = no return
    gps: GpsFix | None = None  # only while at the surface


@dataclass(frozen=True, kw_only=True)
class ActuatorCommand:
    """The paper's tau = [F, 0, tau_theta] plus a commanded depth for the depth channel."""

    thrust_n: float
    yaw_torque_n_m: float
    depth_cmd_m: float
