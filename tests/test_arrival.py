"""Honest arrival (issue 10, item 4): the last waypoint of a route counts only inside the acceptance
radius; a missed final approach goes around, at most ``max_go_arounds`` times, then reports a miss.

Guidance is closed on the TRUE state of ``sim_vehicle.dynamics`` here (or on it plus seeded white
noise standing for the estimate), so what is tested is the follower, not the estimator.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.guidance import GO_AROUND_TURN_RADII, GuidanceParams, WaypointFollower
from sim_vehicle import dynamics
from sim_vehicle.dynamics import LauvParams, LauvState

DT_S = 0.1


def fly(waypoints, params, *, theta0=0.0, u0=0.0, max_steps=6000, noise=None):
    """Fly the follower on the LAUV model until it finishes or ``max_steps`` pass.

    ``noise`` = (rng, position sigma m, heading sigma rad): white noise added to what the follower
    is given (harsher than a particle filter's smooth error). Returns (follower, steps, true track,
    the step each go-around began).
    """
    vp = LauvParams()
    wp = np.asarray(waypoints, float)
    st = LauvState(east_m=wp[0, 0], north_m=wp[0, 1], theta_rad=theta0, u_m_s=u0, v_m_s=0.0, r_rad_s=0.0,
                   depth_m=20.0)
    follower = WaypointFollower(wp, params)
    track = [(st.east_m, st.north_m)]
    starts: list[int] = []
    steps = 0
    while steps < max_steps and not follower.finished:
        e, n, th = st.east_m, st.north_m, st.theta_rad
        if noise is not None:
            rng, sigma_m, sigma_rad = noise
            e, n = e + rng.normal(0.0, sigma_m), n + rng.normal(0.0, sigma_m)
            th = th + rng.normal(0.0, sigma_rad)
        g = follower.update(e, n, th, st.r_rad_s)
        if g.go_arounds > len(starts):
            starts.append(steps)
        st, _ = dynamics.step(st, g.thrust_n, g.yaw_torque_n_m, 20.0, DT_S, vp)
        track.append((st.east_m, st.north_m))
        steps += 1
    return follower, steps, np.asarray(track), starts


def steady_turn_radius_m(speed_m_s: float) -> float:
    """The circle the LAUV flies under the follower's own heading cascade at a saturated yaw-rate
    command (fitted to the track after the turn has settled)."""
    vp = LauvParams()
    gp = GuidanceParams(cruise_speed_m_s=speed_m_s)
    f = WaypointFollower([(0.0, 0.0), (1.0, 0.0)], gp)
    thrust = f.thrust_for_speed_n(speed_m_s)
    st = LauvState(east_m=0.0, north_m=0.0, theta_rad=0.0, u_m_s=speed_m_s, v_m_s=0.0, r_rad_s=0.0, depth_m=20.0)
    xs, ys = [], []
    for k in range(3000):
        st, _ = dynamics.step(st, thrust, f._yaw_torque(gp.max_yaw_rate_rad_s, st.r_rad_s), 20.0, 0.05, vp)
        if k >= 1500:
            xs.append(st.east_m)
            ys.append(st.north_m)
    x, y = np.asarray(xs), np.asarray(ys)
    sol, *_ = np.linalg.lstsq(np.c_[2 * x, 2 * y, np.ones_like(x)], x * x + y * y, rcond=None)
    return math.sqrt(sol[2] + sol[0] ** 2 + sol[1] ** 2)


# --- the rule, kinematically -------------------------------------------------------------------
def test_the_last_waypoint_is_not_accepted_by_passing_along_the_track():
    # Passing the end 3 m to the side, inside the old rule's cross-track allowance (lookahead 5 m):
    # that used to count as arrival; now it is a missed approach and a go-around begins.
    f = WaypointFollower([(0.0, 0.0), (20.0, 0.0)], GuidanceParams(lookahead_m=5.0, acceptance_radius_m=1.0))
    for east in np.arange(10.0, 26.0, 0.5):
        g = f.update(east, 3.0, 0.0, 0.0)
        assert not g.finished and not f.finished
    assert f.go_arounds == 1 and f.going_around and g.going_around
    assert g.desired_theta_rad == pytest.approx(0.0)  # straight out on the heading it had
    assert math.isnan(f.arrival_distance_m)


def test_an_intermediate_waypoint_is_still_accepted_by_passing():
    params = GuidanceParams(lookahead_m=5.0, acceptance_radius_m=1.0)
    f = WaypointFollower([(0.0, 0.0), (20.0, 0.0), (40.0, 0.0)], params)
    g = f.update(21.0, 3.0, 0.0, 0.0)  # past the corner, 3 m off the track, outside its radius
    assert g.active_index == 2 and not g.finished and f.go_arounds == 0


def test_the_last_waypoint_is_accepted_inside_the_radius_with_its_distance():
    f = WaypointFollower([(0.0, 0.0), (20.0, 0.0)], GuidanceParams(acceptance_radius_m=1.0))
    assert not f.update(18.8, 0.3, 0.0, 0.0).finished
    g = f.update(19.5, 0.3, 0.0, 0.0)
    assert g.finished and not g.arrival_missed and g.go_arounds == 0
    assert g.arrival_distance_m == pytest.approx(math.hypot(0.5, 0.3))
    later = f.update(25.0, 0.0, 0.0, 0.0)  # the arrival is kept, the live distance is not
    assert later.arrival_distance_m == pytest.approx(math.hypot(0.5, 0.3)) and later.distance_to_waypoint_m == 5.0


def test_max_go_arounds_zero_gives_up_at_the_first_miss():
    f = WaypointFollower([(0.0, 0.0), (0.0, 3.0)], GuidanceParams(acceptance_radius_m=1.0, max_go_arounds=0))
    g = f.update(0.0, 0.0, 0.0, 0.0)  # heading east, the point 3 m to port: inside the turning circle
    assert g.finished and g.arrival_missed and g.go_arounds == 0 and g.arrival_distance_m == pytest.approx(3.0)
    assert g.thrust_n == 0.0


@pytest.mark.parametrize("field,value", [("turn_radius_m", 0.0), ("turn_radius_m", math.inf), ("max_go_arounds", -1),
                                         ("max_go_arounds", 1.5), ("max_go_arounds", True)])
def test_invalid_arrival_parameters_are_rejected(field, value):
    with pytest.raises(ValueError, match=field):
        GuidanceParams(**{field: value})


# --- on the LAUV model -------------------------------------------------------------------------
def test_the_default_turn_radius_covers_the_measured_turning_circle():
    # Measured 3.05 m at 1.6 m/s, 3.17 m at 1.5, 4.21 m at 1.0 (fin-limited: ~25 deg/s at 1.5 m/s,
    # below the guidance's 30 deg/s max_yaw_rate). The default must not be below any of them (a
    # too-small model leaves the orbit test to catch every miss), nor far above (needless go-arounds).
    r15 = steady_turn_radius_m(1.5)
    assert r15 == pytest.approx(3.17, abs=0.1)
    assert r15 > 1.5 / GuidanceParams().max_yaw_rate_rad_s  # the fins, not the rate limit, bind
    measured = [steady_turn_radius_m(u) for u in (1.0, 1.2, 1.6)]
    assert steady_turn_radius_m(1.0) == pytest.approx(4.21, abs=0.1)
    assert max(measured + [r15]) <= GuidanceParams().turn_radius_m <= 1.5 * max(measured + [r15])


@pytest.mark.parametrize("name,waypoints,u0", [
    ("point abeam", [(0.0, 0.0), (0.0, 3.0)], 1.5),  # 3 m to port at cruise speed: inside the circle
    ("hook after a corner", [(0.0, 0.0), (30.0, 0.0), (30.0, 3.0)], 0.0),
])
def test_a_radius_below_the_turning_circle_is_reached_after_one_go_around(name, waypoints, u0):
    params = GuidanceParams(cruise_speed_m_s=1.5, lookahead_m=5.0, acceptance_radius_m=1.0)
    assert params.acceptance_radius_m < steady_turn_radius_m(1.5)
    f, steps, track, starts = fly(waypoints, params, u0=u0)
    # Measured: one go-around, 189 steps (abeam) and 415 steps (hook), arrival at 0.99 / 0.87 m,
    # at most 12.1 m (2.7 turning radii) from the point once going around.
    assert f.finished and not f.arrival_missed and f.go_arounds == 1, name
    assert f.arrival_distance_m <= params.acceptance_radius_m
    assert steps <= 600  # 60 s: one go-around is ~25 s at 1.5 m/s
    # The truth (= what the follower saw here) came inside the radius, and the go-around stayed near.
    goal = np.asarray(waypoints[-1])
    assert np.min(np.hypot(*(track - goal).T)) <= params.acceptance_radius_m
    # From the go-around on it stays within the hold-out distance plus one turning circle.
    assert np.max(np.hypot(*(track[starts[0]:] - goal).T)) <= (GO_AROUND_TURN_RADII + 2.0) * params.turn_radius_m


@pytest.mark.parametrize("seed", range(5))
def test_the_go_around_copes_with_a_noisy_estimate(seed):
    # White noise of 0.2 m and 1 deg on every step; radius 1 m. Measured on seeds 0-9: one
    # go-around, 408-415 steps, arrival 0.49-0.95 m; tolerances: 2 go-arounds, 700 steps.
    params = GuidanceParams(cruise_speed_m_s=1.5, lookahead_m=5.0, acceptance_radius_m=1.0)
    rng = np.random.default_rng(seed)
    f, steps, _, _ = fly([(0.0, 0.0), (30.0, 0.0), (30.0, 3.0)], params, noise=(rng, 0.2, math.radians(1.0)))
    assert f.finished and not f.arrival_missed
    assert f.arrival_distance_m <= 1.0 and f.go_arounds <= 2 and steps <= 700


def test_an_orbit_the_turning_model_does_not_foresee_is_given_up_after_max_go_arounds():
    # A turning model of 1 m (the real circle is 3.2 m) never flags the point as unreachable: only
    # the orbit test (a full circle on the approach) can end each attempt. The follower must give
    # up after max_go_arounds and say so. Measured: missed after 2 go-arounds, 436 steps, 3.16 m.
    params = GuidanceParams(cruise_speed_m_s=1.5, lookahead_m=5.0, acceptance_radius_m=1.0, turn_radius_m=1.0,
                            max_go_arounds=2)
    f, steps, _, _ = fly([(0.0, 0.0), (0.0, 3.0)], params, u0=1.5)
    assert f.finished and f.arrival_missed and f.go_arounds == 2
    assert f.arrival_distance_m > params.acceptance_radius_m
    assert steps <= 800  # bounded: (max_go_arounds + 1) orbits of ~15 s plus the go-arounds


def test_a_mission_items_radius_and_speed_reach_the_follower():
    """An AUTO leg is flown with its item's acceptance radius (param2) and DO_CHANGE_SPEED, not
    GUID_ACC_RAD / GUID_SPEED, so the follower and the executor judge arrival alike."""
    import numpy as np

    from autopilot.core import AutopilotConfig
    from autopilot.service.navigator import _ServiceCore
    from mission.maps import load_map

    core = _ServiceCore(AutopilotConfig(), load_map("toy"), np.random.default_rng(0))
    core.set_route([[15.0, 15.0], [40.0, 20.0]], cruise_speed_m_s=1.2, acceptance_radius_m=4.0)
    params = core._follower._params
    assert (params.acceptance_radius_m, params.cruise_speed_m_s) == (4.0, 1.2)
    core.set_route([[15.0, 15.0], [40.0, 20.0]])
    assert core._follower._params == AutopilotConfig().guidance
