"""Guidance and control on the LAUV model: waypoints are reached, the controllers behave."""

import math

import numpy as np
import pytest

from autopilot.guidance import GuidanceParams, WaypointFollower, wrap_angle_rad
from sim_vehicle import dynamics
from sim_vehicle.dynamics import LauvParams, LauvState


def fly(waypoints, *, theta0=0.0, dt=0.1, t_max=400.0, params=GuidanceParams(), current=(0.0, 0.0)):
    """Close the loop on the true state (guidance is tested here, not the estimator)."""
    vp = LauvParams()
    wp = np.asarray(waypoints, float)
    st = LauvState(east_m=wp[0, 0], north_m=wp[0, 1], theta_rad=theta0, u_m_s=0.0, v_m_s=0.0, r_rad_s=0.0, depth_m=20.0)
    follower = WaypointFollower(wp, params)
    track = [(st.east_m, st.north_m)]
    reached = []
    t = 0.0
    while t < t_max and not follower.finished:
        idx = follower.active_index
        g = follower.update(st.east_m, st.north_m, st.theta_rad, st.r_rad_s)
        if follower.active_index != idx or follower.finished:
            reached.append(idx)
        st, _ = dynamics.step(st, g.thrust_n, g.yaw_torque_n_m, 20.0, dt, vp, *current)
        t += dt
        track.append((st.east_m, st.north_m))
    return follower, np.asarray(track), t, reached


def min_dist_to(track, point):
    return float(np.min(np.hypot(*(track - np.asarray(point)).T)))


def test_reaches_every_waypoint_of_a_zigzag_within_the_acceptance_radius():
    wps = [(0, 0), (30, 0), (30, 25), (60, 25), (60, -10)]
    params = GuidanceParams(acceptance_radius_m=2.0, lookahead_m=4.0)
    follower, track, t, reached = fly(wps, params=params)
    assert follower.finished, f"not finished after {t:.0f} s"
    assert reached == [1, 2, 3, 4]
    for p in wps[1:]:
        assert min_dist_to(track, p) <= params.acceptance_radius_m + 0.5
    # The path length is not much more than the polyline's (no orbiting): 30+25+30+35 = 120 m.
    length = float(np.sum(np.hypot(*np.diff(track, axis=0).T)))
    assert 118.0 <= length <= 135.0


def test_cross_track_error_is_small_on_a_straight_leg_after_the_turn_in():
    wps = [(0, 0), (100, 40)]
    follower, track, t, _ = fly(wps, theta0=math.pi / 2)
    assert follower.finished
    d = np.array([100.0, 40.0]) / math.hypot(100, 40)
    cross = np.abs(track[:, 0] * d[1] - track[:, 1] * d[0])
    along = track @ d
    assert cross[along > 30].max() < 0.5  # metres, once settled


def test_cruise_speed_is_held_by_the_thrust_map():
    vp = LauvParams()
    follower = WaypointFollower([(0, 0), (500, 0)], GuidanceParams(cruise_speed_m_s=1.2))
    st = LauvState(east_m=0, north_m=0, theta_rad=0, u_m_s=0, v_m_s=0, r_rad_s=0, depth_m=20)
    for _ in range(1500):
        g = follower.update(st.east_m, st.north_m, st.theta_rad, st.r_rad_s)
        st, _ = dynamics.step(st, g.thrust_n, g.yaw_torque_n_m, 20.0, 0.1, vp)
    assert st.u_m_s == pytest.approx(1.2, abs=0.03)


def test_heading_command_turns_the_short_way():
    follower = WaypointFollower([(0, 0), (-10, -1)], GuidanceParams())
    g = follower.update(0.0, 0.0, 0.0, 0.0)  # target almost behind, slightly to the right
    assert g.yaw_torque_n_m < 0  # clockwise (negative theta rate) is the short way


def test_wrap_angle():
    assert wrap_angle_rad(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_angle_rad(-3 * math.pi / 2) == pytest.approx(math.pi / 2)


@pytest.mark.parametrize("field,value", [("cruise_speed_m_s", -1.0), ("lookahead_m", 0.0), ("acceptance_radius_m", float("nan"))])
def test_invalid_guidance_parameters_are_rejected(field, value):
    with pytest.raises(ValueError, match=field):
        GuidanceParams(**{field: value})


def test_no_waypoints_rejected():
    with pytest.raises(ValueError, match="waypoints"):
        WaypointFollower(np.zeros((0, 2)))
