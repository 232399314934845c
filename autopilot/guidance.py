"""Waypoint guidance and the speed / heading controllers that produce the paper's tau = [F, 0, tau_theta].

Everything here acts on the *estimated* pose handed in by the caller; nothing reads ground truth.

- Guidance: line-of-sight (LOS) path following along the segments of a waypoint list (Fossen's
  lookahead-based LOS): the desired heading points at a point ``lookahead_m`` ahead of the
  vehicle's projection on the active segment, which drives the cross-track error to zero without
  the overshoot of pure waypoint homing. A segment is finished when the vehicle is inside the
  acceptance radius of its end or has passed the end along the track.
- Heading: a cascade. The heading error sets a yaw-rate command (saturated at the LAUV's 30 deg/s);
  the yaw torque is the model's steady-state torque for that rate (the LAUV's yaw damping) plus a
  proportional correction on the gyro-measured rate.
- Speed: propeller thrust from the steady-state surge balance F = -X_u u - X_u|u| u|u| for the
  desired speed, the way DUNE maps speed to propeller RPM. Without a DVL the estimated speed is the
  weakest state of a terrain-aided INS, so feeding it back would let its drift drive the vehicle;
  an optional feedback gain exists and is off by default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def wrap_angle_rad(angle_rad: float) -> float:
    """Wrap to [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True, kw_only=True)
class GuidanceParams:
    cruise_speed_m_s: float = 1.0
    lookahead_m: float = 6.0
    acceptance_radius_m: float = 2.0
    # Heading cascade
    heading_gain_per_s: float = 1.0  # yaw-rate command per rad of heading error
    max_yaw_rate_rad_s: float = math.radians(30.0)  # DUNE etc/auv/control.ini
    yaw_rate_gain_n_m_s: float = 3.0  # torque per rad/s of yaw-rate error
    # LAUV yaw damping used as feed-forward (lauv-model.md: N_r, N_r|r|)
    yaw_damping_lin_n_m_s: float = 9.7
    yaw_damping_quad_n_m_s2: float = 9.1
    max_yaw_torque_n_m: float = 10.0
    # Speed: LAUV surge damping (X_u, X_u|u|) as the thrust map; thrust limit
    surge_damping_lin_kg_s: float = 2.4
    surge_damping_quad_kg_m: float = 2.4
    max_thrust_n: float = 10.0
    speed_feedback_gain_n_s_m: float = 0.0

    def __post_init__(self) -> None:
        for name in (
            "cruise_speed_m_s",
            "lookahead_m",
            "acceptance_radius_m",
            "heading_gain_per_s",
            "max_yaw_rate_rad_s",
            "max_yaw_torque_n_m",
            "max_thrust_n",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value}")
        for name in (
            "yaw_rate_gain_n_m_s",
            "yaw_damping_lin_n_m_s",
            "yaw_damping_quad_n_m_s2",
            "surge_damping_lin_kg_s",
            "surge_damping_quad_kg_m",
            "speed_feedback_gain_n_s_m",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {value}")


@dataclass(frozen=True, kw_only=True)
class GuidanceOutput:
    """What the guidance decided this step (also what a ground station is shown)."""

    thrust_n: float
    yaw_torque_n_m: float
    desired_theta_rad: float
    desired_speed_m_s: float
    cross_track_m: float
    distance_to_waypoint_m: float
    active_index: int  # index of the waypoint being steered to
    finished: bool


class WaypointFollower:
    """LOS guidance along a waypoint list plus the speed/heading controllers.

    The first waypoint is where the route starts; the follower steers along the segment
    (wp[i-1], wp[i]) towards ``wp[i]`` and reports ``finished`` once the last one is accepted.
    """

    def __init__(self, waypoints_en_m, params: GuidanceParams = GuidanceParams()) -> None:
        wps = np.asarray(waypoints_en_m, dtype=float).reshape(-1, 2)
        if len(wps) < 1 or not np.isfinite(wps).all():
            raise ValueError("waypoints_en_m must hold at least one finite (east, north) point")
        if len(wps) == 1:
            wps = np.vstack([wps, wps])
        self._wps = wps
        self._params = params
        self._index = 1
        self._finished = False

    @property
    def waypoints_en_m(self) -> np.ndarray:
        return self._wps.copy()

    @property
    def active_index(self) -> int:
        return self._index

    @property
    def finished(self) -> bool:
        return self._finished

    def thrust_for_speed_n(self, speed_m_s: float) -> float:
        p = self._params
        return p.surge_damping_lin_kg_s * speed_m_s + p.surge_damping_quad_kg_m * speed_m_s * abs(speed_m_s)

    def update(
        self,
        east_m: float,
        north_m: float,
        theta_rad: float,
        yaw_rate_rad_s: float,
        speed_estimate_m_s: float = math.nan,
    ) -> GuidanceOutput:
        """One guidance + control step from the estimated pose and the measured yaw rate."""
        p = self._params
        pos = np.array([east_m, north_m])
        self._advance(pos)
        if self._finished:
            return GuidanceOutput(
                thrust_n=0.0,
                yaw_torque_n_m=self._yaw_torque(0.0, yaw_rate_rad_s),
                desired_theta_rad=theta_rad,
                desired_speed_m_s=0.0,
                cross_track_m=0.0,
                distance_to_waypoint_m=float(np.hypot(*(self._wps[-1] - pos))),
                active_index=len(self._wps) - 1,
                finished=True,
            )
        a, b = self._wps[self._index - 1], self._wps[self._index]
        seg = b - a
        seg_len = float(np.hypot(*seg))
        if seg_len < 1e-9:
            target = b
            cross = 0.0
        else:
            t_hat = seg / seg_len
            rel = pos - a
            along = float(rel @ t_hat)
            cross = float(t_hat[0] * rel[1] - t_hat[1] * rel[0])
            # Aim a lookahead ahead of the projection, but never past the segment end.
            target = a + t_hat * min(max(along, 0.0) + p.lookahead_m, seg_len)
        dist_wp = float(np.hypot(*(b - pos)))
        to_target = target - pos
        desired_theta = math.atan2(to_target[1], to_target[0]) if np.hypot(*to_target) > 1e-9 else theta_rad
        # No slow-down on the final approach: fin authority scales with u^2, so a slow vehicle
        # cannot turn and ends up orbiting the waypoint it is trying to reach.
        speed = p.cruise_speed_m_s
        thrust = self.thrust_for_speed_n(speed)
        if p.speed_feedback_gain_n_s_m > 0 and math.isfinite(speed_estimate_m_s):
            thrust += p.speed_feedback_gain_n_s_m * (speed - speed_estimate_m_s)
        thrust = min(max(thrust, 0.0), p.max_thrust_n)
        err = wrap_angle_rad(desired_theta - theta_rad)
        r_cmd = min(max(p.heading_gain_per_s * err, -p.max_yaw_rate_rad_s), p.max_yaw_rate_rad_s)
        return GuidanceOutput(
            thrust_n=thrust,
            yaw_torque_n_m=self._yaw_torque(r_cmd, yaw_rate_rad_s),
            desired_theta_rad=desired_theta,
            desired_speed_m_s=speed,
            cross_track_m=cross,
            distance_to_waypoint_m=dist_wp,
            active_index=self._index,
            finished=False,
        )

    def _yaw_torque(self, r_cmd_rad_s: float, r_meas_rad_s: float) -> float:
        p = self._params
        ff = p.yaw_damping_lin_n_m_s * r_cmd_rad_s + p.yaw_damping_quad_n_m_s2 * r_cmd_rad_s * abs(r_cmd_rad_s)
        fb = p.yaw_rate_gain_n_m_s * (r_cmd_rad_s - r_meas_rad_s) if math.isfinite(r_meas_rad_s) else 0.0
        return min(max(ff + fb, -p.max_yaw_torque_n_m), p.max_yaw_torque_n_m)

    def _advance(self, pos: np.ndarray) -> None:
        """Accept waypoints reached (inside the radius, or passed along the track)."""
        p = self._params
        while not self._finished:
            a, b = self._wps[self._index - 1], self._wps[self._index]
            seg = b - a
            seg_len = float(np.hypot(*seg))
            reached = float(np.hypot(*(b - pos))) <= p.acceptance_radius_m
            if not reached and seg_len > 1e-9:
                # A waypoint also counts once the along-track projection is past it and the
                # vehicle is close to the track: turning back to hit a radius smaller than the
                # turning circle would only make it orbit.
                along = float((pos - a) @ seg) / seg_len
                cross = abs(float(seg[0] * (pos - a)[1] - seg[1] * (pos - a)[0])) / seg_len
                reached = along >= seg_len and cross <= max(p.lookahead_m, p.acceptance_radius_m)
            if not reached:
                return
            if self._index == len(self._wps) - 1:
                self._finished = True
            else:
                self._index += 1
