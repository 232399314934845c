"""Waypoint guidance and the speed / heading controllers that produce the paper's tau = [F, 0, tau_theta].

Everything here acts on the *estimated* pose handed in by the caller; nothing reads ground truth.

- Guidance: line-of-sight (LOS) path following along the segments of a waypoint list (Fossen's
  lookahead-based LOS): the desired heading points at a point ``lookahead_m`` ahead of the
  vehicle's projection on the active segment, which drives the cross-track error to zero without
  the overshoot of pure waypoint homing. An intermediate waypoint (a planner's corner) is
  accepted when the vehicle is inside the acceptance radius of it or has passed it along the
  track (close to the track): turning back for every corner would only make it loop.
- Arrival: the LAST waypoint of a route is accepted only when the estimate is inside the
  acceptance radius of it, never by passing (a route that "arrived" 66 m from its goal once
  counted as reached). The LAUV is fin-steered and cannot hover: its tightest circle at full yaw
  command has a radius of 3.2 m at 1.5 m/s and 4.2 m at 1.0 m/s (the simulator's 3-DOF LAUV model,
  measured in tests/test_arrival.py), so pursuing a point with a radius smaller than that can orbit
  it for ever. A missed final approach therefore goes around: when the waypoint lies inside the
  vehicle's turning circle (it cannot be hit by turning towards it) or the vehicle has turned a
  full circle on the final approach (an orbit, whatever the turning model says), the follower
  holds its heading straight out until the waypoint is ``GO_AROUND_TURN_RADII`` turning radii
  away, then pursues it again, which brings it back head-on with a straight run-in of about that
  length. After ``max_go_arounds`` go-arounds the next miss finishes the route anyway with
  ``arrival_missed`` set, so callers report a miss instead of an arrival; the estimate's distance
  at the finish is ``arrival_distance_m`` either way.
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
from dataclasses import dataclass, replace

import numpy as np


# A go-around holds the heading until the waypoint is this many turning radii away: coming back
# from there the turn-in (one radius) leaves a straight run-in of about the same length, enough
# for the heading loop (1/s) to settle on the waypoint before it arrives.
GO_AROUND_TURN_RADII = 2.0
# Net heading change on one final approach that counts as an orbit: LOS on a straight final leg
# turns at most half a circle (onto the track), so a full one means it is circling the point.
ORBIT_TURN_RAD = 2.0 * math.pi


def wrap_angle_rad(angle_rad: float) -> float:
    """Wrap to [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True, kw_only=True)
class GuidanceParams:
    cruise_speed_m_s: float = 1.0
    lookahead_m: float = 6.0
    acceptance_radius_m: float = 2.0
    # Final approach (module docstring). The tightest circle the vehicle flies at cruise speed
    # under this heading cascade, measured on the simulator's 3-DOF LAUV model: 3.05 m at 1.6 m/s, 3.17 m at
    # 1.5, 3.67 m at 1.2, 4.21 m at 1.0, 7.86 m at 0.5 (fin moment ~ u^2: the fins, not
    # max_yaw_rate_rad_s, limit the turn: 25 deg/s at 1.5 m/s). 4.5 m covers cruise speeds of
    # 1.0-1.6 m/s; a larger value only costs a go-around that was not strictly needed, a smaller
    # one is caught by the orbit test after a full circle.
    turn_radius_m: float = 4.5
    # Missed final approaches flown around before the follower gives up (0 = give up at the
    # first miss). A go-around and the approach after it took 20 s at 1.5 m/s with the default
    # turn radius (tests/test_arrival.py); 3 bound a hopeless arrival to about a minute more.
    max_go_arounds: int = 3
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
            "turn_radius_m",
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
        if isinstance(self.max_go_arounds, bool) or not isinstance(self.max_go_arounds, int) or self.max_go_arounds < 0:
            raise ValueError(f"max_go_arounds must be a non-negative integer, got {self.max_go_arounds!r}")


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
    # Final approach (module docstring): go-arounds flown so far on this route, whether one is
    # being flown now, and once ``finished``: the estimate's distance to the last waypoint when
    # the follower finished (NaN before) and whether it gave up (outside the radius) instead.
    go_arounds: int = 0
    going_around: bool = False
    arrival_distance_m: float = math.nan
    arrival_missed: bool = False


class WaypointFollower:
    """LOS guidance along a waypoint list plus the speed/heading controllers.

    The first waypoint is where the route starts; the follower steers along the segment
    (wp[i-1], wp[i]) towards ``wp[i]`` and reports ``finished`` once the last one is accepted
    (inside the radius) or given up on after ``max_go_arounds`` go-arounds (module docstring).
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
        # Final approach state (module docstring).
        self._go_arounds = 0
        self._hold_theta_rad: float | None = None  # the heading held while going around
        self._turned_rad = 0.0  # net heading change on this final approach (orbit test)
        self._last_theta_rad: float | None = None
        self._arrival_distance_m = math.nan
        self._arrival_missed = False

    def set_cruise_speed(self, cruise_speed_m_s: float) -> None:
        """Fly the rest of the route at this speed (a GCS's DO_CHANGE_SPEED): the route and the
        follower's progress along it are kept."""
        self._params = replace(self._params, cruise_speed_m_s=float(cruise_speed_m_s))

    @property
    def waypoints_en_m(self) -> np.ndarray:
        return self._wps.copy()

    @property
    def active_index(self) -> int:
        return self._index

    @property
    def finished(self) -> bool:
        return self._finished

    @property
    def go_arounds(self) -> int:
        """Go-arounds flown (or being flown) on this route."""
        return self._go_arounds

    @property
    def going_around(self) -> bool:
        return self._hold_theta_rad is not None

    @property
    def arrival_missed(self) -> bool:
        """Finished without the estimate inside the radius (gave up after ``max_go_arounds``)."""
        return self._arrival_missed

    @property
    def arrival_distance_m(self) -> float:
        """The estimate's distance to the last waypoint when the follower finished (NaN before)."""
        return self._arrival_distance_m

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
        if not self._finished and self._index == len(self._wps) - 1:
            self._final_approach(pos, theta_rad)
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
                go_arounds=self._go_arounds,
                going_around=False,
                arrival_distance_m=self._arrival_distance_m,
                arrival_missed=self._arrival_missed,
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
        if self._hold_theta_rad is not None:
            desired_theta = self._hold_theta_rad  # going around: straight out
        elif np.hypot(*to_target) > 1e-9:
            desired_theta = math.atan2(to_target[1], to_target[0])
        else:
            desired_theta = theta_rad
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
            go_arounds=self._go_arounds,
            going_around=self._hold_theta_rad is not None,
        )

    def _yaw_torque(self, r_cmd_rad_s: float, r_meas_rad_s: float) -> float:
        p = self._params
        ff = p.yaw_damping_lin_n_m_s * r_cmd_rad_s + p.yaw_damping_quad_n_m_s2 * r_cmd_rad_s * abs(r_cmd_rad_s)
        fb = p.yaw_rate_gain_n_m_s * (r_cmd_rad_s - r_meas_rad_s) if math.isfinite(r_meas_rad_s) else 0.0
        return min(max(ff + fb, -p.max_yaw_torque_n_m), p.max_yaw_torque_n_m)

    def _advance(self, pos: np.ndarray) -> None:
        """Accept waypoints reached: intermediate ones inside the radius or passed along the
        track; the last one only inside the radius."""
        p = self._params
        last = len(self._wps) - 1
        while not self._finished:
            a, b = self._wps[self._index - 1], self._wps[self._index]
            dist = float(np.hypot(*(b - pos)))
            reached = dist <= p.acceptance_radius_m
            seg = b - a
            seg_len = float(np.hypot(*seg))
            if not reached and self._index < last and seg_len > 1e-9:
                # A corner also counts once the along-track projection is past it and the
                # vehicle is close to the track: turning back to hit a radius smaller than the
                # turning circle would only make it orbit, and the next leg starts there anyway.
                # Never for the last waypoint: that one is where the vehicle is meant to be.
                along = float((pos - a) @ seg) / seg_len
                cross = abs(float(seg[0] * (pos - a)[1] - seg[1] * (pos - a)[0])) / seg_len
                reached = along >= seg_len and cross <= max(p.lookahead_m, p.acceptance_radius_m)
            if not reached:
                return
            if self._index == last:
                self._finish(dist, missed=False)
            else:
                self._index += 1

    def _finish(self, distance_m: float, *, missed: bool) -> None:
        self._finished = True
        self._hold_theta_rad = None
        self._arrival_distance_m = distance_m
        self._arrival_missed = missed

    def _final_approach(self, pos: np.ndarray, theta_rad: float) -> None:
        """Go-around logic on the last leg (module docstring); called while it is not reached."""
        p = self._params
        rel = self._wps[-1] - pos
        dist = float(np.hypot(*rel))
        if self._hold_theta_rad is not None:
            # Going around: straight out until far enough to come back head-on. (An orbit caught
            # farther out than that, e.g. a cruise speed whose circle is wider than turn_radius_m,
            # ends at once: the attempt is still counted, so max_go_arounds still bounds it.)
            if dist >= GO_AROUND_TURN_RADII * p.turn_radius_m:
                self._hold_theta_rad = None
                self._turned_rad = 0.0
                self._last_theta_rad = theta_rad
            return
        if self._last_theta_rad is not None:
            self._turned_rad += wrap_angle_rad(theta_rad - self._last_theta_rad)
        self._last_theta_rad = theta_rad
        # The waypoint in the body frame (x ahead, y to port). The tightest turn towards it is
        # the circle of turn_radius_m whose centre lies abeam on its side; a point inside that
        # circle, farther than the acceptance radius from its rim, cannot be reached by turning
        # towards it (a wider turn's circle contains this one): pursuit would circle it.
        c, s = math.cos(theta_rad), math.sin(theta_rad)
        ahead, port = c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1]
        to_centre = math.hypot(ahead, abs(port) - p.turn_radius_m)
        inside_turn = to_centre < p.turn_radius_m - p.acceptance_radius_m
        orbiting = abs(self._turned_rad) >= ORBIT_TURN_RAD
        if not (inside_turn or orbiting):
            return
        if self._go_arounds >= p.max_go_arounds:
            self._finish(dist, missed=True)
            return
        self._go_arounds += 1
        self._hold_theta_rad = float(theta_rad)
