"""The navigator (surface fix, dive, goals, behaviours) in one process, through the real HIL codec
and lockstep machine but no sockets: the simulator's datagrams go straight into SimSession."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.service import tuning
from autopilot.service.commander import Mode
from autopilot.service.navigator import GoalRefused, ManualInput, Navigator
from autopilot.service.params import ParamTable
from autopilot.service.sim_link import FrameKind, SimSession
from mission.maps import load_map
from mission import hil_codec
from sim_vehicle.dynamics import LauvState
from sim_vehicle.lockstep import FrameSimulator, LockstepMachine, SimConfig

DT_USEC = 20_000


class Loop:
    """lauv-sim's lockstep machine and the autopilot's navigator, frame by frame."""

    def __init__(self, seed: int) -> None:
        self.map = load_map("toy")
        start = LauvState(east_m=15.0, north_m=15.0, theta_rad=0.0, u_m_s=0.0, v_m_s=0.0, r_rad_s=0.0, depth_m=0.0)
        self.machine = LockstepMachine(FrameSimulator(
            SimConfig(bathymetry=self.map, initial_state=start, seed=seed, dt_usec=DT_USEC)))
        self.params = ParamTable(tuning.param_specs(self.map), validate=tuning.validate)
        self.nav = Navigator(self.map, self.params, np.random.default_rng(seed + 100))
        self.session = SimSession(sysid=1, lockstep=True)
        self.parser = hil_codec.new_parser()
        self.cmd = self.nav.command
        self.t_us = 0
        self.truth = None
        self.mode, self.armed, self.manual = Mode.MANUAL, False, None
        self.commands = []

    def step(self) -> None:
        data = self.session.command(self.cmd, time_usec=self.t_us)
        msg = hil_codec.parse_datagram(self.parser, data).messages[0]
        cmd, counter, _ = hil_codec.decode_actuator_command(msg)
        reply = self.machine.on_command(cmd, counter)
        rx = self.session.receive(reply.datagram)
        assert rx.kind is FrameKind.NEW
        self.truth = hil_codec.decode_sensor_frame(rx.messages, georef=self.map).truth  # for the checks only
        self.t_us = rx.time_usec
        self.cmd = self.nav.on_frame(rx.sample, rx.compass_theta_rad, mode=self.mode, armed=self.armed,
                                     manual=self.manual, wall_time_s=self.t_us / 1e6)
        self.commands.append(self.cmd)

    def run_s(self, seconds: float) -> None:
        for _ in range(int(round(seconds * 1e6 / DT_USEC))):
            self.step()

    def redecide(self) -> None:
        self.cmd = self.nav.redecide(mode=self.mode, armed=self.armed, manual=self.manual,
                                     wall_time_s=self.t_us / 1e6)

    def error_m(self) -> float:
        est = self.nav.estimate
        return math.hypot(est.east_m - self.truth.east_m, est.north_m - self.truth.north_m)


def test_surface_fix_prearm_and_idle():
    loop = Loop(seed=2)
    assert loop.nav.prearm_problem() == "no sensor data"
    loop.run_s(1.0)
    assert "surface fix settling" in loop.nav.prearm_problem()
    assert not loop.nav.idle()
    loop.run_s(19.5)
    assert loop.nav.prearm_problem() is None and loop.nav.surface_fix_complete
    assert loop.nav.idle()  # lockstep would hold simulation time here
    est = loop.nav.estimate
    assert est.localised and loop.error_m() < 1.0  # 20 s of averaged fixes: much better than one
    assert abs(math.remainder(est.theta_rad - loop.truth.theta_rad, 2 * math.pi)) < math.radians(3)
    assert loop.nav.home_en_m is not None


def test_behaviours_by_mode():
    loop = Loop(seed=3)
    loop.run_s(20.2)
    assert loop.cmd.thrust_n == 0.0 and loop.cmd.depth_cmd_m == 0.0  # disarmed
    loop.armed, loop.mode = True, Mode.MANUAL
    loop.manual = ManualInput(thrust_fraction=0.5, yaw_fraction=1.0, depth_rate_fraction=-1.0, wall_time_s=20.2)
    loop.step()
    assert loop.cmd.thrust_n == pytest.approx(5.0)
    assert loop.cmd.yaw_torque_n_m < 0  # stick right = clockwise = negative paper torque
    assert loop.cmd.depth_cmd_m > 0  # stick down: deeper
    loop.manual = None
    loop.step()
    assert loop.cmd.thrust_n == 0.0  # sticks released
    loop.mode = Mode.SURFACE
    loop.step()
    assert loop.cmd.thrust_n == 0.0 and loop.cmd.depth_cmd_m == 0.0
    loop.mode = Mode.AUTO
    loop.step()
    assert loop.cmd.thrust_n == 0.0  # no mission: holds


def test_goals_refused_keep_the_previous_one():
    loop = Loop(seed=4)
    loop.run_s(20.2)
    goal = loop.nav.set_goal(60.0, 25.0, None)
    assert goal.depth_m == 20.0 and goal.route.planner == "localization-aware"
    assert np.allclose(goal.route.waypoints_en_m[-1], (60.0, 25.0))
    for east, north, depth, fragment in (
        (500.0, 25.0, None, "off the map"),
        (60.0, 25.0, 40.0, "not traversable"),  # the toy seafloor is ~30 m deep
        (60.0, 25.0, 150.0, "outside"),
        (math.nan, 25.0, None, "finite"),
    ):
        with pytest.raises(GoalRefused, match=fragment):
            loop.nav.set_goal(east, north, depth)
        assert loop.nav.goal is goal


def test_guided_flight_reaches_the_goal_on_the_estimate():
    loop = Loop(seed=0)
    loop.run_s(20.2)
    loop.armed, loop.mode = True, Mode.GUIDED
    loop.nav.set_goal(60.0, 25.0, None)
    loop.redecide()
    assert loop.cmd.thrust_n > 0 and loop.cmd.depth_cmd_m == 20.0
    errors = []
    for _ in range(int(120e6 / DT_USEC)):
        loop.step()
        if not loop.nav.following:
            break
        if len(loop.commands) % 50 == 0:
            errors.append(loop.error_m())
    assert not loop.nav.following, "goal not reached in 120 s"
    assert loop.error_m() < 3.0
    assert math.hypot(loop.truth.east_m - 60.0, loop.truth.north_m - 25.0) < 3.0
    assert loop.truth.depth_m > 15.0  # it dived
    assert max(errors) < 5.0
    # The notice says how close the estimate came, against the radius (GUID_ACC_RAD, 1 m on the
    # toy) and the estimate's own 2-sigma (NavEstimate.spread_m); the 2-sigma printed is the one
    # of the frame the goal was accepted on, so read it before the next step.
    est = loop.nav.estimate
    g = loop.nav._core.last_guidance
    [text] = [t for _, t in loop.nav.drain_notices() if t.startswith(("Goal reached", "Goal missed"))]
    assert text == (f"Goal reached: estimate {g.arrival_distance_m:.1f} m from it "
                    f"(radius 1 m, estimate 2-sigma {est.spread_m:.1f} m)")
    assert g.arrival_distance_m <= 1.0 and not g.arrival_missed
    loop.step()
    assert loop.cmd.thrust_n == 0.0 and loop.cmd.depth_cmd_m == 20.0  # holds at depth


def test_a_goal_given_up_on_is_reported_as_missed():
    """The follower's give-up path, forced: after the dive starts its route is swapped for one whose
    last point is 3 m abeam (inside the turning circle) with no go-arounds allowed, so the next
    frame finishes it as a miss. The navigator must say "missed", at WARNING, with the numbers."""
    from dataclasses import replace

    from autopilot.guidance import WaypointFollower

    loop = Loop(seed=1)
    loop.run_s(20.2)
    loop.armed, loop.mode = True, Mode.GUIDED
    loop.nav.set_goal(60.0, 25.0, None)
    loop.run_s(5.0)
    assert loop.nav.following
    loop.nav.drain_notices()
    est = loop.nav.estimate
    core = loop.nav._core
    port = (-math.sin(est.theta_rad), math.cos(est.theta_rad))
    abeam = (est.east_m + 3 * port[0], est.north_m + 3 * port[1])
    core._follower = WaypointFollower([(est.east_m, est.north_m), abeam], replace(core.config.guidance, max_go_arounds=0))
    loop.step()
    assert not loop.nav.following and loop.cmd.thrust_n == 0.0
    g = core.last_guidance
    assert g.arrival_missed and g.go_arounds == 0 and 2.0 < g.arrival_distance_m < 4.0
    [(severity, text)] = [(sev, t) for sev, t in loop.nav.drain_notices()
                          if t.startswith(("Goal reached", "Goal missed"))]
    assert severity == 4  # MAV_SEVERITY_WARNING
    assert text == (f"Goal missed: estimate {g.arrival_distance_m:.1f} m from it after 0 go-arounds "
                    f"(radius 1 m, estimate 2-sigma {loop.nav.estimate.spread_m:.1f} m)")


def test_same_seed_same_commands():
    a, b = Loop(seed=6), Loop(seed=6)
    for loop in (a, b):
        loop.run_s(20.2)
        loop.armed, loop.mode = True, Mode.GUIDED
        loop.nav.set_goal(60.0, 25.0, None)
        loop.redecide()
        loop.run_s(10.0)
    assert a.commands == b.commands


def _geo(toy, east: float, north: float, depth: float):
    from mission.mission_items import GeoPosition

    lat, lon = toy.to_geodetic(east, north)
    return GeoPosition(lat_deg=float(lat), lon_deg=float(lon), depth_m=depth)


def test_auto_flies_a_mission_on_the_estimate():
    from autopilot.mission_executor import ItemReached, MissionState
    from mission.mission_items import ChangeSpeed, MissionPlan, Surface, Waypoint

    loop = Loop(seed=5)
    loop.run_s(20.2)
    plan = MissionPlan(items=(Waypoint(position=_geo(loop.map, 28.0, 12.0, 10.0), acceptance_radius_m=2.0),
                              ChangeSpeed(speed_m_s=1.3),
                              Waypoint(position=_geo(loop.map, 40.0, 20.0, 10.0), acceptance_radius_m=2.0),
                              Surface()))
    loop.nav.mission_load(plan)
    loop.mode = Mode.AUTO
    loop.redecide()
    assert loop.nav.mission.state is MissionState.NOT_STARTED  # disarmed: not flying
    assert loop.cmd.thrust_n == 0.0 and loop.nav.active_route is None
    loop.armed = True
    loop.redecide()
    assert loop.nav.mission.state is MissionState.ACTIVE and loop.cmd.thrust_n > 0 and loop.cmd.depth_cmd_m == 10.0
    route = loop.nav.active_route
    assert route.source == "mission" and route.mission_seq == 0 and (route.leg_index, route.leg_count) == (1, 2)
    assert np.allclose(route.waypoints_en_m[-1], (28.0, 12.0), atol=0.01) and route.planner == "localization-aware"
    first_id = route.route_id
    reached, speeds, closest = [], set(), {0: math.inf, 2: math.inf}
    for _ in range(int(150e6 / DT_USEC)):
        loop.step()
        for event in loop.nav.drain_mission_events():
            if isinstance(event, ItemReached):
                reached.append(event.seq)
        g = loop.nav.guidance
        if g is not None and loop.nav.active_route is not None:
            speeds.add((loop.nav.active_route.mission_seq, g.desired_speed_m_s))
        for seq, wp in ((0, (28.0, 12.0)), (2, (40.0, 20.0))):
            closest[seq] = min(closest[seq], math.hypot(loop.truth.east_m - wp[0], loop.truth.north_m - wp[1]))
        if loop.nav.mission.state is MissionState.COMPLETE:
            break
    assert reached == [0, 1, 2, 3] and loop.nav.mission.state is MissionState.COMPLETE
    assert closest[0] < 3.0 and closest[2] < 3.0  # the truth passed the waypoints
    # GUID_SPEED (the toy profile's 1.5 m/s) on the first leg; DO_CHANGE_SPEED applies to the later one.
    assert (0, 1.5) in speeds and (2, 1.3) in speeds
    assert loop.truth.depth_m < 0.8 and loop.cmd.thrust_n == 0.0 and loop.cmd.depth_cmd_m == 0.0  # surfaced
    assert loop.nav.active_route is None and first_id > 0
    # Leaving AUTO after completion, then back: the mission starts over.
    loop.mode = Mode.GUIDED
    loop.step()
    loop.mode = Mode.AUTO
    loop.nav.mission_auto_requested()
    loop.step()
    assert loop.nav.mission.state is MissionState.ACTIVE and loop.nav.mission.current_seq == 0


def test_auto_pauses_when_disarmed_and_not_idle_while_active():
    from autopilot.mission_executor import MissionState
    from mission.mission_items import LoiterTime, MissionPlan

    loop = Loop(seed=7)
    loop.run_s(20.2)
    # A loiter at the surface: zero thrust at depth 0, yet the lockstep idle hold must not start.
    loop.nav.mission_load(MissionPlan(items=(LoiterTime(position=_geo(loop.map, 15.5, 15.0, 0.0), time_s=60.0),)))
    loop.armed, loop.mode = True, Mode.AUTO
    loop.run_s(2.0)
    assert loop.nav.mission.state is MissionState.ACTIVE
    loop.run_s(40.0)
    assert not loop.nav.idle() and loop.nav.mission.state is MissionState.ACTIVE
    loop.armed = False
    loop.step()
    assert loop.nav.mission.state is MissionState.PAUSED and loop.cmd.thrust_n == 0.0
