"""autopilot.envelope: the uncertainty rules, prediction along a route, hysteresis, actions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.envelope import (
    EnvelopeAction,
    EnvelopeInput,
    EnvelopeMonitor,
    EnvelopeParams,
    EventKind,
    FENCE_TYPE_ALT_MIN,
    FENCE_TYPE_CIRCLE,
    FENCE_TYPE_POLYGON,
    Limit,
    ellipse_points_en_m,
    planning_margin_m,
    project_along_route,
)
from mission.fence_geometry import LocalGeofence
from mission.maps import load_map

# Exclusion zone: everything east of x = 50 (a big square).
WALL = LocalGeofence(exclusion_polygons_en_m=(np.array([[50.0, -100.0], [150.0, -100.0], [150.0, 100.0],
                                                        [50.0, 100.0]]),))
ON = EnvelopeParams(fence_enabled=True, fence_types=FENCE_TYPE_POLYGON | FENCE_TYPE_ALT_MIN, max_depth_m=30.0,
                    clear_after_s=2.0, clear_margin_m=1.0)


def cloud(mean, sigma, n=4000, seed=0):
    rng = np.random.default_rng(seed)
    pts = np.asarray(mean) + rng.normal(0.0, sigma, size=(n, 2))
    return pts, np.full(n, 1.0 / n)


def look(t, mean, sigma=2.0, *, particles=True, cov=None, **kw):
    pts, w = cloud(mean, sigma)
    cov = np.eye(2) * sigma**2 if cov is None else cov
    base = dict(time_s=t, armed=True, depth_m=10.0, mean_en_m=tuple(mean), covariance_en_m2=cov,
                particles_en_m=pts if particles else None, weights=w if particles else None)
    base.update(kw)
    return EnvelopeInput(**base)


def monitor(params=ON, fence=WALL, **kw):
    m = EnvelopeMonitor(params, **kw)
    m.set_fence(fence)
    return m


def kinds(step):
    return [(e.kind, e.limit) for e in step.events]


def test_ellipse_points_and_route_projection():
    pts = ellipse_points_en_m((1.0, 2.0), np.diag([4.0, 1.0]), 2.0, n=4)
    # The 2-sigma ellipse's ends: 4 m east/west, 2 m north/south of the mean (in some order).
    assert sorted(map(tuple, np.round(pts, 9))) == [(-3.0, 2.0), (1.0, 0.0), (1.0, 4.0), (5.0, 2.0)]
    route = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    ahead = project_along_route(route, (2.0, 1.0), np.array([0.0, 5.0, 13.0, 100.0]))
    assert ahead == pytest.approx(np.array([[2.0, 0.0], [7.0, 0.0], [10.0, 5.0], [10.0, 10.0]]))


def test_k_sigma_rule_breaches_before_the_mean_crosses():
    m = monitor(EnvelopeParams(**{**ON.__dict__, "particle_fraction": 1.0}))  # the weight rule off
    # sigma 2 m, k = 2: the 2-sigma ellipse reaches 4 m from the mean.
    assert kinds(m.update(look(0.0, (45.5, 0.0)))) == []
    step = m.update(look(0.2, (46.5, 0.0)))
    assert kinds(step) == [(EventKind.BREACH, Limit.FENCE)]
    assert "exclusion polygon 1" in step.events[0].text and "2-sigma ellipse reaches 0.5 m" in step.events[0].text
    assert step.events[0].action is EnvelopeAction.RTL
    assert m.status().fence_breached and m.status().breach_type == 3 and m.status().breach_count == 1


def test_k_is_a_parameter():
    m = monitor(EnvelopeParams(**{**ON.__dict__, "sigma_k": 3.0, "particle_fraction": 1.0}))
    assert kinds(m.update(look(0.0, (43.5, 0.0)))) == []  # 6 m reach: 0.5 m short
    assert kinds(m.update(look(0.2, (44.5, 0.0)))) == [(EventKind.BREACH, Limit.FENCE)]


def test_particle_fraction_rule_catches_a_split_cloud_the_covariance_hides():
    # Two modes: 90 % well inside, 10 % across the boundary; the reported covariance (as if the
    # filter only knew the main mode) keeps the ellipse inside.
    n = 1000
    pts = np.vstack([np.tile([[30.0, 0.0]], (900, 1)), np.tile([[55.0, 0.0]], (100, 1))])
    w = np.full(n, 1.0 / n)
    x = EnvelopeInput(time_s=0.0, armed=True, depth_m=10.0, mean_en_m=(30.0, 0.0), covariance_en_m2=np.eye(2),
                      particles_en_m=pts, weights=w)
    m = monitor()
    step = m.update(x)
    assert kinds(step) == [(EventKind.BREACH, Limit.FENCE)]
    assert "10.0 % of the particle weight" in step.events[0].text
    assert m.status().weight_outside == pytest.approx(0.1)
    # The same cloud with a fraction threshold above 10 %: the ellipse rule alone does not fire.
    m2 = monitor(EnvelopeParams(**{**ON.__dict__, "particle_fraction": 0.2}))
    assert kinds(m2.update(x)) == []


def test_cloud_straddling_the_boundary_is_a_breach_even_with_the_mean_inside():
    m = monitor()
    step = m.update(look(0.0, (49.0, 0.0), sigma=3.0))
    assert kinds(step) == [(EventKind.BREACH, Limit.FENCE)]
    assert 0.2 < m.status().weight_outside < 0.5
    assert m.status().fence_clearance_m < 0


def test_hysteresis_clears_only_after_being_back_inside_for_a_while():
    m = monitor()
    m.update(look(0.0, (48.0, 0.0)))
    assert m.breached(Limit.FENCE)
    # Back just inside: ellipse clearance 0.5 m < the 1 m clear margin: stays breached.
    for i in range(20):
        assert m.update(look(0.2 * (i + 1), (45.5, 0.0))).events == ()
    assert m.breached(Limit.FENCE)
    # Well inside, but not for 2 s yet.
    t = 5.0
    for _ in range(9):
        assert m.update(look(t, (40.0, 0.0))).events == ()
        t += 0.2
    step = m.update(look(t + 0.2, (40.0, 0.0)))
    assert kinds(step) == [(EventKind.CLEARED, Limit.FENCE)]
    # A new breach is a new episode.
    assert kinds(m.update(look(t + 1.0, (49.0, 0.0)))) == [(EventKind.BREACH, Limit.FENCE)]
    assert m.status().breach_count == 2


def test_one_action_per_episode_while_breached():
    m = monitor()
    n = sum(len(m.update(look(0.2 * i, (49.0, 0.0))).events) for i in range(50))
    assert n == 1


def test_rules_run_at_the_fence_rate_depth_every_call():
    m = monitor()
    m.update(look(0.0, (0.0, 0.0)))
    # 0.1 s later the cloud is not looked at (fence_period_s 0.2) ...
    assert m.update(look(0.1, (49.0, 0.0))).events == ()
    # ... but the depth is, on every call.
    step = m.update(look(0.15, (49.0, 0.0), depth_m=30.2))
    assert kinds(step) == [(EventKind.BREACH, Limit.DEPTH)]
    assert "FENCE_ALT_MIN -30" in step.events[0].text
    assert m.status().breach_type == 1
    assert kinds(m.update(look(0.2, (49.0, 0.0), depth_m=30.2))) == [(EventKind.BREACH, Limit.FENCE)]


def test_depth_hysteresis():
    m = monitor(fence=None)
    assert kinds(m.update(look(0.0, (0, 0), depth_m=30.1))) == [(EventKind.BREACH, Limit.DEPTH)]
    assert m.update(look(5.0, (0, 0), depth_m=29.5)).events == ()  # within the 1 m clear margin
    m.update(look(6.0, (0, 0), depth_m=28.5))
    assert kinds(m.update(look(8.1, (0, 0), depth_m=28.5))) == [(EventKind.CLEARED, Limit.DEPTH)]


def test_prediction_along_the_route():
    m = monitor()
    route = np.array([[0.0, 0.0], [100.0, 0.0]])
    # 1 m/s towards the wall from 20 m: the 2-sigma ellipse (4 m) touches x = 50 after 26 s.
    step = m.update(look(0.0, (20.0, 0.0), route_en_m=route, speed_m_s=1.0))
    assert kinds(step) == [(EventKind.PREDICTED, Limit.FENCE)]
    assert step.events[0].predicted_in_s == pytest.approx(27.0)  # the first whole step past 26 s
    assert "breach predicted in 27 s (exclusion polygon 1" in step.events[0].text
    assert "current" in step.events[0].text  # says what it cannot know
    assert m.status().predicted == ("fence",)
    # Announced once while it stays predicted.
    assert m.update(look(1.0, (21.0, 0.0), route_en_m=route, speed_m_s=1.0)).events == ()
    # A route along the wall at a safe distance predicts nothing.
    m2 = monitor()
    along = np.array([[20.0, -50.0], [20.0, 50.0]])
    assert m2.update(look(0.0, (20.0, -50.0), route_en_m=along, speed_m_s=1.5)).events == ()


def test_no_prediction_without_speed_or_route_or_beyond_the_horizon():
    route = np.array([[0.0, 0.0], [100.0, 0.0]])
    assert monitor().update(look(0.0, (20.0, 0.0), route_en_m=route, speed_m_s=0.0)).events == ()
    assert monitor().update(look(0.0, (20.0, 0.0), speed_m_s=1.0)).events == ()
    assert monitor().update(look(0.0, (-20.0, 0.0), route_en_m=route, speed_m_s=1.0)).events == ()  # 66 s away


def test_minimum_altitude_from_the_sonar_and_from_the_map_under_the_cloud():
    p = EnvelopeParams(min_altitude_m=3.0, altitude_action=int(EnvelopeAction.SURFACE))
    m = EnvelopeMonitor(p)
    step = m.update(look(0.0, (15.0, 15.0), sonar_range_m=2.5))
    assert kinds(step) == [(EventKind.BREACH, Limit.ALTITUDE)]
    assert step.events[0].action is EnvelopeAction.SURFACE and "sonar" in step.events[0].text
    # No sonar return: the toy map is 24-30 m deep; at 25 m depth most of the cloud is < 3 m above it.
    bathy = load_map("toy")
    m2 = EnvelopeMonitor(p, bathymetry=bathy)
    floor = float(bathy.depth_at(15.0, 15.0))
    assert kinds(m2.update(look(0.0, (15.0, 15.0), depth_m=floor - 6.0))) == []
    step = m2.update(look(0.2, (15.0, 15.0), depth_m=floor - 1.0))
    assert kinds(step) == [(EventKind.BREACH, Limit.ALTITUDE)] and "no sonar return" in step.events[0].text


def test_mission_time_limit_predicted_then_breached():
    p = EnvelopeParams(max_time_s=100.0, time_action=int(EnvelopeAction.HOLD), predict_s=30.0)
    m = EnvelopeMonitor(p)
    assert m.update(look(50.0, (0, 0), armed_since_s=0.0)).events == ()
    step = m.update(look(75.0, (0, 0), armed_since_s=0.0))
    assert kinds(step) == [(EventKind.PREDICTED, Limit.TIME)] and "25 s" in step.events[0].text
    step = m.update(look(100.5, (0, 0), armed_since_s=0.0))
    assert kinds(step) == [(EventKind.BREACH, Limit.TIME)] and step.events[0].action is EnvelopeAction.HOLD
    assert not m.status().fence_breached  # the time limit is not a fence (SYS_STATUS GEOFENCE stays healthy)


@pytest.mark.parametrize("code", [0, 1, 2, 4])
def test_each_action_code_is_carried(code):
    m = monitor(EnvelopeParams(**{**ON.__dict__, "fence_action": code}))
    assert m.update(look(0.0, (49.0, 0.0))).events[0].action is EnvelopeAction(code)


@pytest.mark.parametrize("code", [3, 5, -1])
def test_action_codes_without_a_meaning_here_are_refused(code):
    with pytest.raises(ValueError, match="fence_action"):
        EnvelopeParams(fence_action=code)


def test_fence_radius_circle_around_home():
    p = EnvelopeParams(fence_enabled=True, fence_types=FENCE_TYPE_CIRCLE, radius_m=30.0)
    m = EnvelopeMonitor(p)
    assert m.update(look(0.0, (20.0, 0.0), home_en_m=(0.0, 0.0))).events == ()
    step = m.update(look(0.2, (27.0, 0.0), home_en_m=(0.0, 0.0)))
    assert kinds(step) == [(EventKind.BREACH, Limit.FENCE)] and "FENCE_RADIUS 30 m around home" in step.events[0].text


def test_disabled_fence_and_disarmed_vehicle_do_nothing():
    off = monitor(EnvelopeParams(**{**ON.__dict__, "fence_enabled": False}))
    assert off.update(look(0.0, (60.0, 0.0), depth_m=50.0)).events == ()
    assert not off.status().fence_enabled
    m = monitor()
    m.update(look(0.0, (60.0, 0.0)))
    assert m.breached(Limit.FENCE)
    assert m.update(look(1.0, (60.0, 0.0), armed=False)).events == ()
    assert not m.breached(Limit.FENCE) and m.status().breach_count == 1


def test_mean_and_covariance_only():
    m = monitor()
    step = m.update(look(0.0, (47.0, 0.0), particles=False))
    assert kinds(step) == [(EventKind.BREACH, Limit.FENCE)]
    assert m.status().weight_outside == 0.0


def test_planning_margin():
    p = EnvelopeParams(margin_m=2.0, sigma_k=2.0)
    assert planning_margin_m(p, hazard_margin_m=10.0, position_sigma_m=2.0) == 10.0
    assert planning_margin_m(p, hazard_margin_m=1.0, position_sigma_m=7.5) == 15.0
    assert planning_margin_m(p, hazard_margin_m=0.0, position_sigma_m=math.nan) == 2.0


# --- planning with fences (autopilot.planner.FenceClearance) -------------------------------------
def test_planner_keeps_the_fence_margin_and_refuses_goals_beyond_it():
    from autopilot.planner import FenceClearance, PlanningError, plan_route, plan_shortest_route

    bathy = load_map("toy")
    fence = LocalGeofence(exclusion_circles_en_m=((40.0, 15.0, 6.0),))
    clearance = FenceClearance(distance_m=fence.signed_distance_grid_m(bathy), margin_m=4.0)
    for planner in (plan_route, plan_shortest_route):
        route = planner(bathy, (15.0, 15.0), (65.0, 15.0), vehicle_depth_m=20.0, fence=clearance)
        # Every cell of the route and the straight legs between its waypoints keep the margin.
        east, north = bathy.cell_center(route.cells_rc[:, 0], route.cells_rc[:, 1])
        assert fence.signed_distance_m(np.column_stack([east, north])).min() >= 4.0 - 1e-9
        wp = route.waypoints_en_m
        legs = np.vstack([wp[i] + np.linspace(0, 1, 200)[:, None] * (wp[i + 1] - wp[i]) for i in range(len(wp) - 1)])
        assert fence.signed_distance_m(legs).min() > 4.0 - bathy.cell_m  # within a cell of the centres' margin
        straight = planner(bathy, (15.0, 15.0), (65.0, 15.0), vehicle_depth_m=20.0)
        assert route.length_m > straight.length_m
    with pytest.raises(PlanningError, match="beyond the geofence, inside the fence margin of 4 m"):
        plan_route(bathy, (15.0, 15.0), (40.0, 15.0), vehicle_depth_m=20.0, fence=clearance)
    with pytest.raises(PlanningError, match="inside the geofence, inside the fence margin"):
        plan_route(bathy, (15.0, 15.0), (40.0, 23.0), vehicle_depth_m=20.0, fence=clearance)


def test_planner_leaves_a_start_beyond_the_fence_the_shortest_way_in():
    from autopilot.planner import FenceClearance, plan_shortest_route

    bathy = load_map("toy")
    box = LocalGeofence(inclusion_polygons_en_m=(np.array([[5.0, 5.0], [50.0, 5.0], [50.0, 40.0], [5.0, 40.0]]),))
    clearance = FenceClearance(distance_m=box.signed_distance_grid_m(bathy), margin_m=3.0)
    route = plan_shortest_route(bathy, (55.0, 20.0), (20.0, 20.0), vehicle_depth_m=20.0, fence=clearance)
    assert route.waypoints_en_m[0] == pytest.approx([55.0, 20.0])
    assert box.contains(route.waypoints_en_m[-1:]).all()


# --- telemetry of the envelope -------------------------------------------------------------------
def test_fence_and_health_messages_round_trip():
    from autopilot.envelope import EnvelopeStatus
    from telemetry import adapters
    from telemetry.schemas import FenceV1, HealthV1, message_from_json

    fence = LocalGeofence(inclusion_polygons_en_m=(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]),),
                          exclusion_circles_en_m=((5.0, 2.0, 1.0),)).with_circle((1.0, 1.0, 30.0))
    msg = adapters.fence_message(fence, time_s=1.5, enabled=True, max_depth_m=25.0, margin_m=4.0, radius_circle=0)
    back = message_from_json(msg.to_json_bytes(), FenceV1.SCHEMA)
    assert back == msg
    assert back.inclusion_polygons_en_m == (((0.0, 0.0), (10.0, 0.0), (10.0, 10.0)),)
    assert back.inclusion_circles_en_m == ((1.0, 1.0, 30.0),) and back.exclusion_circles_en_m == ((5.0, 2.0, 1.0),)
    none = adapters.fence_message(None, time_s=0.0, enabled=False, max_depth_m=None, margin_m=math.nan)
    assert message_from_json(none.to_json_bytes(), FenceV1.SCHEMA).inclusion_polygons_en_m == ()

    class Health:
        imu = compass = pressure = gps = sonar = localised = prearm_ok = motors = True

    status = EnvelopeStatus(fence_enabled=True, breached=("fence",), breach_count=2, breach_type=3,
                            breach_time_s=12.0, predicted=("depth",), predicted_in_s=7.0, fence_clearance_m=-1.5,
                            weight_outside=0.2)
    h = adapters.health_message(Health(), time_s=2.0, sim_lost=False, gcs_lost=False, prearm_problem=None,
                                envelope=status)
    assert h.failsafes == ("envelope_fence",) and h.envelope_predicted == ("depth",) and h.fence_breach_count == 2
    assert message_from_json(h.to_json_bytes(), HealthV1.SCHEMA) == h
    old = adapters.health_message(Health(), time_s=2.0, sim_lost=False, gcs_lost=False, prearm_problem=None)
    assert old.envelope_breached == () and not old.fence_enabled


def test_sys_status_geofence_bits_and_fence_status():
    from pymavlink.dialects.v20 import common as mavlink

    from autopilot.envelope import EnvelopeStatus
    from autopilot.service import telemetry
    from autopilot.service.vehicle_state import VehicleState

    bathy = load_map("toy")
    bit = mavlink.MAV_SYS_STATUS_GEOFENCE
    st = VehicleState(sysid=1)
    present, enabled, healthy = telemetry.sensor_bits(st)
    assert (present & bit, enabled & bit, healthy & bit) == (0, 0, bit)  # no fence: healthy only (MAVProxy)
    assert telemetry.fence_status(st, bathy) is None
    st.envelope = EnvelopeStatus(fence_enabled=True)
    present, enabled, healthy = telemetry.sensor_bits(st)
    assert (present & bit, enabled & bit, healthy & bit) == (bit, bit, bit)
    st.envelope = EnvelopeStatus(fence_enabled=True, breached=("depth",), breach_count=1, breach_type=1,
                                 breach_time_s=3.25)
    assert telemetry.sensor_bits(st)[2] & bit == 0
    msg = telemetry.fence_status(st, bathy)
    assert (msg.breach_status, msg.breach_count, msg.breach_type, msg.breach_time) == (1, 1, 1, 3250)
    st.envelope = EnvelopeStatus(fence_enabled=True, breached=("time",))  # the time limit is no fence
    assert telemetry.sensor_bits(st)[2] & bit == bit
    assert telemetry.fence_status(st, bathy).breach_status == 0
    assert mavlink.MAVLINK_MSG_ID_FENCE_STATUS in telemetry.BUILDERS
