"""The AUTO sequencer (autopilot.mission_executor) on its own: items in, targets and events out.

A fake leg planner (a straight line, or a refusal) keeps these tests about the sequencing; the
vehicle is a point the test moves. One test uses the real planner on the toy map.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.mission_executor import (
    CurrentChanged,
    ExecutorSettings,
    ItemReached,
    MissionExecutor,
    MissionState,
    Notice,
    StateChanged,
    TargetKind,
)
from autopilot.planner import PlannedRoute, PlanningError, PlannerParams, plan_route
from mission.maps import load_map
from mission.mission_items import (
    ChangeSpeed,
    GeoPosition,
    LocalNedPosition,
    LoiterTime,
    MissionPlan,
    ReturnToLaunch,
    Surface,
    Waypoint,
)

TOY = load_map("toy")
HOME = (15.0, 15.0)


def geo(east: float, north: float, depth: float = 20.0) -> GeoPosition:
    lat, lon = TOY.to_geodetic(east, north)
    return GeoPosition(lat_deg=float(lat), lon_deg=float(lon), depth_m=depth)


def local(east: float, north: float, depth: float = 20.0) -> LocalNedPosition:
    return LocalNedPosition(north_m=north, east_m=east, depth_m=depth)


class Planner:
    """Straight-line legs; records what it was asked; refuses goals in ``refuse``."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.refuse: set[tuple[int, int]] = set()

    def __call__(self, start, goal, depth_m):
        self.calls.append((tuple(start), tuple(goal), depth_m))
        if (round(goal[0]), round(goal[1])) in self.refuse:
            raise PlanningError(f"goal ({goal[0]:.0f}, {goal[1]:.0f}) is not traversable")
        wps = np.array([start, goal], dtype=float)
        return PlannedRoute(cells_rc=np.zeros((2, 2), int), waypoints_en_m=wps, length_m=float(math.dist(start, goal)),
                            planner="shortest", values=None)


class Run:
    def __init__(self, plan: MissionPlan, *, radius: float = 1.0) -> None:
        self.planner = Planner()
        self.settings = ExecutorSettings(acceptance_radius_m=radius, plan_leg=self.planner)
        self.ex = MissionExecutor(TOY)
        self.ex.load(plan)
        self.pos = HOME
        self.depth = 0.0
        self.t = 0.0
        self.finished: int | None = None
        self.events: list = []

    def update(self, **kw):
        target = self.ex.update(now_s=self.t, position_en_m=self.pos, depth_m=self.depth,
                                finished_route_id=self.finished, home_en_m=HOME, settings=self.settings, **kw)
        self.events += self.ex.drain_events()
        return target

    def reached(self) -> list[int]:
        return [e.seq for e in self.events if isinstance(e, ItemReached)]

    def texts(self) -> list[str]:
        return [e.text for e in self.events if isinstance(e, Notice)]

    def fly_to_target(self, target):
        """Teleport onto the leg's goal (as if the follower had flown it) and update again."""
        assert target.kind is TargetKind.FOLLOW
        self.pos = target.leg.target_en_m
        self.depth = target.leg.depth_m
        self.t += 10.0
        return self.update()


def test_states_and_a_full_mission():
    plan = MissionPlan(items=(
        Waypoint(position=geo(35, 12), acceptance_radius_m=2.0),
        ChangeSpeed(speed_m_s=1.3),
        Waypoint(position=local(55, 22, 15.0)),
        Surface(),
    ))
    run = Run(plan)
    assert run.ex.state is MissionState.NOT_STARTED and run.ex.total == 4 and run.ex.current_seq == 0
    run.events += run.ex.drain_events()
    t = run.update()
    assert run.ex.state is MissionState.ACTIVE
    assert t.kind is TargetKind.FOLLOW and t.leg.seq == 0 and t.leg.depth_m == pytest.approx(20.0)
    assert t.leg.cruise_speed_m_s is None  # the default until DO_CHANGE_SPEED
    assert math.dist(t.leg.target_en_m, (35, 12)) < 0.01
    assert run.planner.calls[0][0] == HOME  # planned from the position it was given (the estimate)
    assert "Leg 1/2: item 0, 2 waypoints, 20 m" in run.texts()
    # Not there yet: the same leg (no re-plan).
    run.pos = (30.0, 13.0)
    again = run.update()
    assert again.leg is t.leg and len(run.planner.calls) == 1
    # Within the item's own acceptance radius (2 m): reached, DO_CHANGE_SPEED at once, next leg.
    run.pos = (33.5, 12.5)
    t2 = run.update()
    assert run.reached() == [0, 1]
    assert t2.kind is TargetKind.FOLLOW and t2.leg.seq == 2 and t2.leg.cruise_speed_m_s == 1.3
    assert t2.leg.depth_m == 15.0 and t2.leg.acceptance_radius_m == 1.0  # param2 0 = the default
    assert run.planner.calls[-1][0] == (33.5, 12.5)
    assert [e.seq for e in run.events if isinstance(e, CurrentChanged)] == [0, 1, 2]
    # The follower finishing the route outside the item's radius (it gave up after its
    # go-arounds) no longer counts silently: a WARNING says it was missed and by how much, and the
    # mission moves on (the item completes, as ArduPilot's "Passed waypoint").
    run.pos = (53.0, 22.0)
    run.finished = t2.leg.route_id
    t3 = run.update()
    assert run.reached() == [0, 1, 2] and t3.kind is TargetKind.SURFACE and t3.depth_m == 0.0
    [miss] = [e for e in run.events if isinstance(e, Notice) and "missed" in e.text]
    assert miss.severity == 4 and miss.text == "Item 2: missed, estimate 2.0 m from it (radius 1 m); moving on"
    # Surfacing completes on the depth sensor.
    run.depth = 3.0
    assert run.update().kind is TargetKind.SURFACE
    run.depth = 0.4
    final = run.update()
    assert run.reached() == [0, 1, 2, 3] and run.ex.state is MissionState.COMPLETE
    assert final.kind is TargetKind.SURFACE  # it ended at the surface: stays there
    assert "Mission complete (4 items)" in run.texts()
    states = [e.state for e in run.events if isinstance(e, StateChanged)]
    assert states == [MissionState.NOT_STARTED, MissionState.ACTIVE, MissionState.COMPLETE]
    assert run.update() is final  # COMPLETE holds


def test_a_waypoint_counts_only_inside_its_radius_and_a_miss_is_said():
    run = Run(MissionPlan(items=(Waypoint(position=geo(30, 15), acceptance_radius_m=2.0),
                                 Waypoint(position=geo(40, 15), acceptance_radius_m=2.0))))
    leg = run.update().leg
    run.pos = (31.0, 17.5)  # 2.7 m off, the follower not finished: keep following (no passing rule here)
    assert run.update().leg is leg and run.reached() == []
    run.pos = (31.0, 16.5)  # inside the 2 m radius, finished or not: reached, nothing to warn about
    run.finished = leg.route_id
    nxt = run.update()
    assert run.reached() == [0] and nxt.leg.seq == 1
    assert not [t for t in run.texts() if "missed" in t]
    run.pos, run.finished = (36.0, 18.0), nxt.leg.route_id  # the follower gave up 5 m off
    run.update()
    assert run.reached() == [0, 1] and run.ex.state is MissionState.COMPLETE
    assert "Item 1: missed, estimate 5.0 m from it (radius 2 m); moving on" in run.texts()


def test_end_of_mission_holds_at_depth_and_auto_restarts():
    run = Run(MissionPlan(items=(Waypoint(position=geo(30, 15, 12.0)),)))
    done = run.fly_to_target(run.update())
    assert run.ex.state is MissionState.COMPLETE
    assert done.kind is TargetKind.HOLD and done.depth_m == 12.0  # zero thrust at the last leg's depth
    run.ex.auto_requested()  # AUTO asked for again: start over
    assert run.ex.state is MissionState.NOT_STARTED and run.ex.current_seq == 0
    assert run.update().kind is TargetKind.FOLLOW


def test_loiter_and_hold_times_are_simulation_time():
    plan = MissionPlan(items=(Waypoint(position=geo(25, 15), hold_s=5.0),
                              LoiterTime(position=geo(35, 15), time_s=30.0, radius_m=3.0)))
    run = Run(plan)
    hold = run.fly_to_target(run.update())
    assert hold.kind is TargetKind.HOLD and hold.depth_m == 20.0 and run.reached() == []
    run.t += 4.9
    assert run.update().kind is TargetKind.HOLD
    run.t += 0.2
    leg = run.update()
    assert run.reached() == [0] and leg.kind is TargetKind.FOLLOW and leg.leg.acceptance_radius_m == 3.0
    run.pos = (32.5, 15.0)  # inside the loiter radius
    assert run.update().kind is TargetKind.HOLD
    run.t += 29.0
    assert run.update().kind is TargetKind.HOLD and run.reached() == [0]
    run.t += 1.5
    run.update()
    assert run.reached() == [0, 1] and run.ex.state is MissionState.COMPLETE


def test_return_to_launch_and_land_at_a_point():
    plan = MissionPlan(items=(Waypoint(position=geo(40, 20, 18.0)), ReturnToLaunch(),
                              Surface(position=geo(20, 10, 0.0))))
    run = Run(plan)
    t = run.fly_to_target(run.update())
    assert t.leg.seq == 1 and math.dist(t.leg.target_en_m, HOME) < 1e-9 and t.leg.depth_m == 18.0
    t = run.fly_to_target(t)
    assert t.leg.seq == 2 and t.leg.depth_m == 18.0 and math.dist(t.leg.target_en_m, (20, 10)) < 0.01
    assert run.fly_to_target(t).kind is TargetKind.SURFACE
    run.depth = 0.2
    run.update()
    assert run.reached() == [0, 1, 2] and run.ex.state is MissionState.COMPLETE


def test_a_leg_that_cannot_be_planned_pauses_until_an_operator_acts():
    plan = MissionPlan(items=(Waypoint(position=geo(30, 15)), Waypoint(position=geo(50, 30)),
                              Waypoint(position=geo(60, 20))))
    run = Run(plan)
    run.planner.refuse.add((50, 30))
    t = run.fly_to_target(run.update())
    assert t.kind is TargetKind.HOLD and t.depth_m is None  # holds where it is
    assert run.ex.state is MissionState.PAUSED and run.ex.current_seq == 1
    assert any(text.startswith("Mission paused: item 1: goal (50, 30) is not traversable") for text in run.texts())
    for _ in range(3):  # stays paused (no re-planning loop)
        assert run.update().kind is TargetKind.HOLD
    calls = len(run.planner.calls)
    run.ex.auto_requested()  # the operator asks for AUTO again: the leg is tried again
    assert run.update().kind is TargetKind.HOLD and len(run.planner.calls) == calls + 1
    assert run.ex.set_current(2) is None  # skip the item
    t = run.update()
    assert run.ex.state is MissionState.ACTIVE and t.leg.seq == 2


def test_disengaging_pauses_and_resuming_replans_from_where_the_vehicle_is():
    run = Run(MissionPlan(items=(Waypoint(position=geo(60, 20)),)))
    first = run.update()
    run.ex.disengage()
    assert run.ex.state is MissionState.PAUSED and run.ex.leg is None
    run.pos = (40.0, 18.0)
    resumed = run.update()
    assert run.ex.state is MissionState.ACTIVE
    assert resumed.leg.route_id != first.leg.route_id and run.planner.calls[-1][0] == (40.0, 18.0)


def test_mission_start_range_and_set_current():
    plan = MissionPlan(items=tuple(Waypoint(position=geo(20 + 10 * i, 15)) for i in range(4)))
    run = Run(plan)
    assert run.ex.start(4) is not None and run.ex.start(-1) is not None
    assert run.ex.start(1, 2) is None and run.ex.current_seq == 1
    t = run.update()
    assert t.leg.seq == 1
    t = run.fly_to_target(t)
    assert t.leg.seq == 2
    run.fly_to_target(t)
    assert run.reached() == [1, 2] and run.ex.state is MissionState.COMPLETE  # stopped after item 2
    # Set current on a COMPLETE mission: PAUSED at that item (the command's spec), resumes there.
    assert run.ex.set_current(3) is None and run.ex.state is MissionState.PAUSED
    assert run.update().leg.seq == 3
    assert run.ex.set_current(9) is not None
    # An ACTIVE mission goes to the new current item at once.
    assert run.ex.set_current(0) is None
    assert run.update().leg.seq == 0


def test_change_speed_default_and_no_change():
    plan = MissionPlan(items=(ChangeSpeed(speed_m_s=0.8), Waypoint(position=geo(25, 15)), ChangeSpeed(speed_m_s=-1.0),
                              Waypoint(position=geo(35, 15)), ChangeSpeed(speed_m_s=-2.0), Waypoint(position=geo(45, 15))))
    run = Run(plan)
    t = run.update()
    assert t.leg.cruise_speed_m_s == 0.8
    t = run.fly_to_target(t)
    assert t.leg.cruise_speed_m_s == 0.8  # -1: no change
    t = run.fly_to_target(t)
    assert t.leg.cruise_speed_m_s is None  # -2: back to GUID_SPEED
    assert run.reached() == [0, 1, 2, 3, 4]


def test_no_estimate_waits_and_empty_plan_is_no_mission():
    run = Run(MissionPlan(items=(Waypoint(position=geo(25, 15)),)))
    run.pos = None
    assert run.update().kind is TargetKind.HOLD and run.planner.calls == []
    empty = Run(MissionPlan())
    assert empty.ex.state is MissionState.NO_MISSION and empty.update().kind is TargetKind.HOLD
    assert empty.ex.start(0) == "no mission loaded"


def test_real_planner_legs_on_the_toy_map():
    def plan_leg(start, goal, depth_m):
        return plan_route(TOY, start, goal, vehicle_depth_m=depth_m, params=PlannerParams())

    ex = MissionExecutor(TOY)
    ex.load(MissionPlan(items=(Waypoint(position=geo(60, 25)), Waypoint(position=geo(60, 25, 40.0)))))
    settings = ExecutorSettings(acceptance_radius_m=1.0, plan_leg=plan_leg)
    t = ex.update(now_s=0.0, position_en_m=HOME, depth_m=0.0, finished_route_id=None, home_en_m=HOME, settings=settings)
    assert t.leg.route.planner == "localization-aware"
    assert np.allclose(t.leg.route.waypoints_en_m[0], HOME) and np.allclose(t.leg.route.waypoints_en_m[-1], (60, 25), atol=0.01)
    # The second item is deeper than the 30 m seafloor allows: PlanningError -> PAUSED.
    t = ex.update(now_s=1.0, position_en_m=(60.0, 25.0), depth_m=20.0, finished_route_id=None, home_en_m=HOME,
                  settings=settings)
    assert ex.state is MissionState.PAUSED and t.kind is TargetKind.HOLD
    assert any(isinstance(e, Notice) and "not traversable" in e.text for e in ex.drain_events())
