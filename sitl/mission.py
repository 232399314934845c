"""One SITL flight: simulator + autopilot processes, flown to a goal (or a mission) from a ground station.

Sequence (every wait bounded in wall time, readiness by handshake only):

1. ``lauv-sim`` on an OS-chosen loopback port (its READY line gives the URL), with the map's
   flight profile (:func:`mission.flight_profile.profile_for`: sample time, sonar range, the
   world's error field) and the start pose;
2. ``lauv-autopilot --sim <url> --gcs udpin://127.0.0.1:0`` (its READY line gives the GCS port);
3. connect as a ground station; ask for GLOBAL_POSITION_INT, POSITION_TARGET_GLOBAL_INT and
   LOCAL_POSITION_NED_COV at 100 Hz wall (streams are wall-clock paced, and a lockstep simulation
   runs tens of times faster than real time, so the default 4 Hz would give a sample every few
   simulated seconds); set GUID_SPEED to the profile's cruise speed and PLN_AWARE if a planner
   was asked for;
4. arm, retrying while the autopilot answers TEMPORARILY_REJECTED (it refuses until the surface
   fix has settled and the filter is localised: the retries cover the profile's calibration
   time); GUIDED; send the goal (SET_POSITION_TARGET_LOCAL_NED, with the goal's depth if one
   was given, else NAV_DEPTH);
5. follow the estimate (GLOBAL_POSITION_INT) until it is within the acceptance radius of the
   goal (GUID_ACC_RAD, read from the autopilot), the autopilot reports the goal reached or missed
   (it gave up after its go-arounds), or the simulation-time limit passes (the profile's
   time_budget_factor x the planned route's length / cruise speed + 120 s);
6. stop both processes (SIGTERM to each process group; SIGKILL if needed) and evaluate from the
   autopilot's tlog: the truth (HIL_STATE_QUATERNION as received) against the estimate it sent.

With a mission file (``lauv-sitl --mission FILE``), steps 4-5 are instead: upload the plan with
the mission protocol's own ground-station machine (what ``lauv-mission upload`` uses), arm
(retried while TEMPORARILY_REJECTED), MAV_CMD_MISSION_START, then a progress bar on the items
(MISSION_ITEM_REACHED) until MISSION_CURRENT says COMPLETE, the mission pauses (a leg that
cannot be planned), or the simulation-time limit (time_budget_factor x the mission's path /
speed + 120 s, plus its hold / loiter times and 120 s per surfacing). The "goal" of the report
is the mission's last position.

:func:`simulator_args` is the one place the simulator's command line is made: the flight uses
it, and so does :func:`simulated_world`, which rebuilds the seafloor the simulator flew (with
lauv-sim's own parser and world builder, so the same seed gives the same world) for the report.
"""

from __future__ import annotations

import logging
import math
import re
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from autopilot.service.commander import PREARM_PREFIX
from mission import builtin_maps
from mission.bathymetry import BathymetryMap
from mission.flight_profile import FlightProfile
from mission.mission_files import read_mission_file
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
from mission.signing import load_key_file, new_passphrase, write_key_file
from sim_vehicle import __main__ as sim_cli  # lauv-sim's own defaults, parser and world builder
from sim_vehicle.world import compass_deviation_rad
from sitl.gcs_client import GcsClient, GcsTimeout
from sitl.processes import ChildError, ChildProcess, start_autopilot, start_sim

log = logging.getLogger(__name__)

GUIDED = 4
DEFAULT_GOALS_EN_M = {"toy": builtin_maps.TOY_GOAL_EN_M, "salish-sea": builtin_maps.SALISH_GOAL_EN_M}
PLANNERS = {"shortest": 0, "localization-aware": 1}  # PLN_AWARE
FAST_STREAM_US = 10_000
PREARM_STREAM_US = 100_000  # SYS_STATUS, for its PREARM_CHECK bit (arm_when_ready)
# Wall seconds allowed for arming beyond the calibration itself (process start-up, the first
# fixes, localising); and simulation seconds added to every flight-time budget (the dive, turns).
ARM_MARGIN_S = 60.0
TIME_LIMIT_MARGIN_S = 120.0
ARM_RETRY_S = 1.0  # wall, between arming attempts while the pre-arm check does not pass
_ACCEPTED_RE = re.compile(r"^Goal accepted: (?P<length>[0-9.]+) m ")


class GoalRefusedError(RuntimeError):
    """The autopilot refused the goal (its STATUSTEXT, whole, is the message)."""


class MissionRefusedError(GoalRefusedError):
    """The autopilot refused the mission upload (its "Mission refused" STATUSTEXT, whole)."""


REFUSAL_TEXT_WAIT_S = 1.0  # wall: the STATUSTEXT that says why trails the MISSION_ACK


@dataclass(frozen=True, kw_only=True)
class FlightConfig:
    """One flight; ``None`` fields take the map's flight profile or the programs' defaults."""

    profile: FlightProfile  # mission.flight_profile.profile_for(the map)
    map_spec: str = "toy"
    seed: int = 0
    particles: int | None = None  # None: the autopilot's PF_PARTICLES default
    goal_en_m: tuple[float, float] | None = None  # None: the map's default goal
    goal_latlon_deg: tuple[float, float] | None = None
    goal_depth_m: float | None = None  # None: the autopilot's NAV_DEPTH
    planner: str | None = None  # a PLANNERS key; None: the autopilot's PLN_AWARE
    start_en_m: tuple[float, float] | None = None  # None: lauv-sim's default start
    start_heading_deg: float | None = None  # None: towards the goal (goal flights), else lauv-sim's
    dt_s: float | None = None  # None: profile.dt_s
    world_error_m: float | None = None  # None: profile.world_error_m
    world_error_length_m: float | None = None  # None: profile.world_error_length_cells map cells
    world_spec: str | None = None  # lauv-sim --world: a grid that is the seafloor instead
    # The simulated compass's deviation; None: drawn per seed from N(0, profile.world_compass_bias_deg)
    # (sim_vehicle.world.compass_deviation_rad, as lauv-reproduce draws it).
    compass_deviation_deg: float | None = None
    speedup: float = 0.0  # simulator pace cap (0 = as fast as possible)
    time_limit_s: float | None = None  # simulation seconds of flight; None: from the planned route
    work_dir: Path
    ready_timeout_s: float = 60.0
    arm_margin_s: float = ARM_MARGIN_S  # wall, on top of the calibration (see arm_timeout_s)
    extra_sim_args: tuple[str, ...] = ()
    extra_autopilot_args: tuple[str, ...] = ()
    progress: bool = True
    mission_file: Path | None = None  # fly this mission (.plan / QGC WPL) instead of a goal
    # MAVLink signing between the autopilot and this launcher's ground station: on by default,
    # with a random passphrase key made in work_dir (signing_key_for), or the key in this file.
    signing: bool = True
    signing_key_file: Path | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.profile, FlightProfile):
            raise ValueError(f"profile must be a FlightProfile, got {type(self.profile).__name__}")
        if self.goal_en_m is not None and self.goal_latlon_deg is not None:
            raise ValueError("give the goal as east/north or as lat/lon, not both")
        if self.mission_file is not None and (self.goal_en_m is not None or self.goal_latlon_deg is not None):
            raise ValueError("give a mission or a goal, not both")
        for name in ("dt_s", "time_limit_s", "world_error_length_m"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be > 0, got {value}")
        for name in ("speedup", "world_error_m", "goal_depth_m"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be >= 0, got {value}")
        if self.planner is not None and self.planner not in PLANNERS:
            raise ValueError(f"planner must be one of {', '.join(PLANNERS)}, got {self.planner!r}")
        if self.particles is not None and self.particles < 1:
            raise ValueError(f"particles must be >= 1, got {self.particles}")
        if self.world_spec is not None and (self.world_error_m or self.world_error_length_m is not None):
            raise ValueError("world_spec is the world: no world_error_m / world_error_length_m with it")

    def compass_deviation(self) -> float:
        """The simulated compass's deviation in degrees for this flight."""
        if self.compass_deviation_deg is not None:
            return self.compass_deviation_deg
        return math.degrees(compass_deviation_rad(self.profile.world_compass_bias_deg, self.seed))

    @property
    def sample_time_s(self) -> float:
        return self.dt_s if self.dt_s is not None else self.profile.dt_s

    def world_error_sigma_m(self) -> float:
        """The simulated seafloor's error field sigma (0 with a --world grid)."""
        if self.world_spec is not None:
            return 0.0
        return self.profile.world_error_m if self.world_error_m is None else float(self.world_error_m)

    def world_error_correlation_m(self, bathy: BathymetryMap) -> float:
        if self.world_error_length_m is not None:
            return float(self.world_error_length_m)
        return self.profile.world_error_length_m(bathy)

    def wall_bound_s(self, sim_s: float) -> float:
        """Wall seconds that ``sim_s`` of simulation may take at most: at no less than real time
        (lockstep runs are faster, unless --speedup caps them below 1)."""
        pace = self.speedup if 0 < self.speedup < 1 else 1.0
        return sim_s / pace

    def arm_timeout_s(self) -> float:
        """Wall seconds the arming retries may take: the profile's calibration (simulation time
        at rest before the autopilot's surface fix counts as complete) plus a margin."""
        return self.wall_bound_s(self.profile.calibration_s) + self.arm_margin_s


@dataclass
class FlightLog:
    """What the ground station saw (the tlog has the rest)."""

    goal_en_m: tuple[float, float]
    start_en_m: tuple[float, float] | None = None
    goal_time_s: float | None = None  # simulation time the goal was accepted
    arrival_time_s: float | None = None  # first estimate inside the acceptance radius
    # "estimate", "autopilot" (Goal reached), "autopilot gave up" (Goal missed) or "" (time limit)
    arrived_by: str = ""
    acceptance_radius_m: float = math.nan
    planner: str = ""
    planned_length_m: float = math.nan  # of the route the autopilot planned (goal flights)
    cruise_speed_m_s: float = math.nan  # GUID_SPEED as the autopilot holds it
    particles: int = 0  # PF_PARTICLES as the autopilot holds it
    time_limit_s: float = math.nan  # the simulation-time budget of the flight
    sim_args: tuple[str, ...] = ()
    route_waypoints_en_m: list[tuple[float, float]] = field(default_factory=list)
    flight_sim_s: float = 0.0
    flight_wall_s: float = 0.0
    texts: list[tuple[int, str]] = field(default_factory=list)
    tlog_path: Path | None = None
    sim_log: Path | None = None
    autopilot_log: Path | None = None
    # Missions (lauv-sitl --mission): what was flown and what the autopilot reported.
    mission_file: Path | None = None
    mission_items: int = 0
    mission_id: int = 0
    items_reached: list[int] = field(default_factory=list)
    mission_complete: bool = False
    # (item seq, east_m, north_m) of the plan's items with a position, for the figure.
    mission_waypoints_en_m: list[tuple[int, float, float]] = field(default_factory=list)

    @property
    def real_time_factor(self) -> float:
        return self.flight_sim_s / self.flight_wall_s if self.flight_wall_s > 0 else math.nan


def _en(bathy: BathymetryMap, lat_deg: float, lon_deg: float) -> tuple[float, float]:
    east, north = bathy.to_local(lat_deg, lon_deg)
    return float(east), float(north)


def default_goal_en_m(map_spec: str) -> tuple[float, float]:
    key = map_spec.strip().lower()
    if key not in DEFAULT_GOALS_EN_M:
        raise ValueError(f"map {map_spec!r} has no default goal: give --goal-east/--goal-north or --goal-lat/--goal-lon")
    return DEFAULT_GOALS_EN_M[key]


def _point_en(bathy: BathymetryMap, position) -> tuple[float, float]:
    if isinstance(position, LocalNedPosition):
        return (float(position.east_m), float(position.north_m))
    assert isinstance(position, GeoPosition)
    return _en(bathy, position.lat_deg, position.lon_deg)


def mission_outline(plan: MissionPlan, bathy: BathymetryMap, start_en_m: tuple[float, float]):
    """(last position, path length through the points in metres, extra seconds for holds and
    surfacing) of a plan flown from ``start_en_m`` (home = the start)."""
    here = start_en_m
    length, extra = 0.0, 0.0
    for item in plan.items:
        point = None
        if isinstance(item, (Waypoint, LoiterTime)):
            point = _point_en(bathy, item.position)
            extra += float(item.hold_s if isinstance(item, Waypoint) else item.time_s)
        elif isinstance(item, ReturnToLaunch):
            point = start_en_m
        elif isinstance(item, Surface):
            extra += 120.0
            if not item.here:
                point = _point_en(bathy, item.position)
        if point is not None:
            length += math.dist(here, point)
            here = point
    return here, length, extra


def mission_waypoints_en_m(plan: MissionPlan, bathy: BathymetryMap) -> list[tuple[int, float, float]]:
    """(seq, east_m, north_m) of every item of ``plan`` with a position of its own (waypoints,
    loiters, surfacing at a point), numbered by seq as MISSION_CURRENT and MISSION_ITEM_REACHED
    count them (``items_reached`` in results.json)."""
    points = []
    for seq, item in enumerate(plan.items):
        position = getattr(item, "position", None) if isinstance(item, (Waypoint, LoiterTime, Surface)) else None
        if position is not None:
            east, north = _point_en(bathy, position)
            points.append((seq, east, north))
    return points


def _mission_speed(plan: MissionPlan, default: float) -> float:
    """The slowest cruise speed the plan asks for (for the time limit)."""
    speeds = [default] + [float(i.speed_m_s) for i in plan.items if isinstance(i, ChangeSpeed) and i.speed_m_s > 0]
    return min(speeds)


def flight_goal_en_m(config: FlightConfig, bathy: BathymetryMap) -> tuple[float, float] | None:
    """The goal of a goal flight in map metres (the map's default if none was given); None for
    a mission. ValueError for a map without a default goal."""
    if config.mission_file is not None:
        return None
    if config.goal_latlon_deg is not None:
        return _en(bathy, *config.goal_latlon_deg)
    if config.goal_en_m is not None:
        return (float(config.goal_en_m[0]), float(config.goal_en_m[1]))
    return default_goal_en_m(config.map_spec)


def flight_start_en_m(config: FlightConfig, bathy: BathymetryMap) -> tuple[float, float]:
    """Where the simulator starts the vehicle: the given start, else lauv-sim's own default."""
    if config.start_en_m is not None:
        return (float(config.start_en_m[0]), float(config.start_en_m[1]))
    return sim_cli.default_start_en_m(bathy, config.map_spec)


def flight_heading_deg(config: FlightConfig, bathy: BathymetryMap) -> float | None:
    """The start heading (from north, clockwise): the given one; on a goal flight, towards the
    goal (the vehicle then dives straight into its route instead of turning on the spot first);
    else None (lauv-sim's default)."""
    if config.start_heading_deg is not None:
        return float(config.start_heading_deg)
    try:
        goal = flight_goal_en_m(config, bathy)
    except ValueError:  # no goal to face (lauv-sitl --interactive on a map without a default one)
        return None
    if goal is None:
        return None
    start = flight_start_en_m(config, bathy)
    d_east, d_north = goal[0] - start[0], goal[1] - start[1]
    if math.hypot(d_east, d_north) < 1e-9:
        return None
    return math.degrees(math.atan2(d_east, d_north)) % 360.0


def simulator_args(config: FlightConfig, bathy: BathymetryMap) -> list[str]:
    """lauv-sim's command line for this flight (the one implementation: the flight and
    :func:`simulated_world` both use it)."""
    profile = config.profile
    args = ["--map", config.map_spec, "--seed", str(config.seed), "--dt", repr(config.sample_time_s),
            "--speedup", repr(float(config.speedup)), "--sonar-max-range", repr(float(profile.sonar_max_range_m))]
    if config.start_en_m is not None:
        args += ["--start-east", repr(float(config.start_en_m[0])), "--start-north", repr(float(config.start_en_m[1]))]
    heading = flight_heading_deg(config, bathy)
    if heading is not None:
        args += ["--start-heading-deg", repr(heading)]
    deviation = config.compass_deviation()
    if deviation != 0.0:
        args += ["--compass-deviation-deg", repr(deviation)]
    if config.world_spec is not None:
        args += ["--world", config.world_spec]
    elif config.world_error_sigma_m() > 0:
        args += ["--world-error-m", repr(config.world_error_sigma_m()),
                 "--world-error-length-m", repr(config.world_error_correlation_m(bathy))]
    return [*args, *config.extra_sim_args]


def autopilot_args(config: FlightConfig, sim_url: str, *, tlog_path: Path,
                   signing_key_path: Path | None = None) -> list[str]:
    """lauv-autopilot's command line: the map, never the world; PF_PARTICLES only when asked
    for (the autopilot's default is its map's profile's)."""
    return [
        "--sim", sim_url, "--gcs", "udpin://127.0.0.1:0", "--map", config.map_spec,
        "--seed", str(config.seed), "--state-dir", str(config.work_dir / "state"), "--tlog", str(tlog_path),
        *(["--particles", str(config.particles)] if config.particles is not None else []),
        *(["--signing-key", str(signing_key_path)] if signing_key_path is not None else []),
        *config.extra_autopilot_args,
    ]


SIGNING_KEY_FILE = "signing.key"  # in work_dir, when the launcher makes the key


def signing_key_for(config: FlightConfig) -> tuple[Path, bytes] | None:
    """(key file, key) the autopilot and the launcher's ground station share; None: signing off.

    Without ``signing_key_file`` a new random passphrase is written to ``work_dir`` (mode 0600),
    so an operator's MAVProxy can join with ``signing key <passphrase>`` (``--interactive``)."""
    if not config.signing:
        return None
    if config.signing_key_file is not None:
        return config.signing_key_file, load_key_file(config.signing_key_file)
    path = config.work_dir / SIGNING_KEY_FILE
    config.work_dir.mkdir(parents=True, exist_ok=True)
    return path, write_key_file(path, passphrase=new_passphrase())


def simulated_world(sim_args: list[str] | tuple[str, ...], bathy: BathymetryMap) -> BathymetryMap | None:
    """The seafloor lauv-sim flies with these arguments (None: the map itself).

    The simulator logs nothing about its world, so it is rebuilt here by lauv-sim's own parser
    and :func:`sim_vehicle.__main__.build_world` (the seed's world stream included): the same
    arguments give the same world. Raises MapError for a ``--world`` grid that cannot be used,
    ValueError for an error field that cannot be made on this map.
    """
    return sim_cli.build_world(sim_cli.parse_config(list(sim_args)), bathy)


def fly(config: FlightConfig, bathy: BathymetryMap) -> FlightLog:
    """Run the flight of the module docstring; the processes are always torn down."""
    plan = None
    if config.mission_file is not None:
        plan = read_mission_file(config.mission_file).plan  # MissionFileError (a ValueError) names the line
        if len(plan) == 0:
            raise ValueError(f"{config.mission_file}: the mission has no items")
        goal = mission_outline(plan, bathy, flight_start_en_m(config, bathy))[0]
    else:
        goal = flight_goal_en_m(config, bathy)
    work = config.work_dir
    work.mkdir(parents=True, exist_ok=True)
    flight = FlightLog(goal_en_m=(float(goal[0]), float(goal[1])))
    flight.tlog_path = work / "autopilot.tlog"
    flight.sim_log = work / "lauv-sim.log"
    flight.autopilot_log = work / "lauv-autopilot.log"
    flight.sim_args = tuple(simulator_args(config, bathy))
    children: list[ChildProcess] = []
    try:
        sim, sim_ready = start_sim(flight.sim_args, log_path=flight.sim_log, ready_timeout_s=config.ready_timeout_s)
        children.append(sim)
        log.info("simulator ready at %s", sim_ready.url)
        signing = signing_key_for(config)
        ap, ap_ready = start_autopilot(autopilot_args(config, sim_ready.url, tlog_path=flight.tlog_path,
                                                      signing_key_path=signing[0] if signing else None),
                                       log_path=flight.autopilot_log, ready_timeout_s=config.ready_timeout_s)
        children.append(ap)
        log.info("autopilot ready: %s", ", ".join(ap_ready.gcs_urls))
        try:
            with GcsClient(ap_ready.udpin_port(), target_system=ap_ready.sysid,
                           signing_key=signing[1] if signing else None) as gcs:
                try:
                    if plan is not None:
                        flight.mission_file = config.mission_file
                        _fly_mission(gcs, config, bathy, flight, plan)
                    else:
                        _fly_goal(gcs, config, bathy, flight)
                finally:
                    flight.texts = list(gcs.texts)
        except (RuntimeError, TimeoutError, OSError, ValueError) as exc:
            # A child that died is the reason, not the timeout or refusal it caused here.
            if (dead := _dead_child(children)) is not None:
                raise ChildError(dead) from exc
            raise
        # A crash mid-flight ends the flight as a silence would (no position for 5 s).
        if (dead := _dead_child(children)) is not None:
            raise ChildError(dead)
    finally:
        for child in reversed(children):
            child.stop()
    return flight


def _dead_child(children: list[ChildProcess]) -> str | None:
    """One line on the first child that exited by itself (None if all still run)."""
    for child in children:
        code = child.proc.poll()
        if code is not None:
            how = f"was killed by signal {-code}" if code < 0 else f"exited with status {code}"
            tail = [line.strip() for line in child.stderr_tail(2000).splitlines() if line.strip()]
            return f"{child.name} {how} during the flight" + (f"; its log ends: {tail[-1][:300]}" if tail else "")
    return None


def _set_param(gcs: GcsClient, name: str, value: float) -> float:
    """PARAM_SET and its echo; RuntimeError (with the autopilot's reason) if it kept another value."""
    n_texts = len(gcs.texts)
    echo = gcs.param_set(name, value)
    if not math.isclose(echo.param_value, value, rel_tol=1e-6, abs_tol=1e-6):
        reason = [t for _, t in gcs.texts[n_texts:]]
        raise RuntimeError(f"the autopilot refused {name} = {value:g} (kept {echo.param_value:g})"
                           + (f": {reason[-1]}" if reason else ""))
    log.info("parameter %s = %g", name, echo.param_value)
    return float(echo.param_value)


def _prepare(gcs: GcsClient, config: FlightConfig, flight: FlightLog) -> None:
    gcs.wait_heartbeat(10.0)
    streams = {mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: FAST_STREAM_US,
               mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT: FAST_STREAM_US,
               mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED_COV: FAST_STREAM_US,
               mavlink.MAVLINK_MSG_ID_SYS_STATUS: PREARM_STREAM_US}
    for msg_id, interval_us in streams.items():
        # An autopilot without the stream answers with a refusal: the report then has no
        # consistency (sitl.evaluation says so), the flight goes on.
        ack = gcs.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)
        if ack.result != mavlink.MAV_RESULT_ACCEPTED:
            log.warning("the autopilot refused stream %s (result %d)", mavlink.mavlink_map[msg_id].msgname, ack.result)
    flight.cruise_speed_m_s = _set_param(gcs, "GUID_SPEED", config.profile.cruise_speed_m_s)
    if config.planner is not None:
        _set_param(gcs, "PLN_AWARE", PLANNERS[config.planner])
    flight.acceptance_radius_m = float(gcs.param_read("GUID_ACC_RAD").param_value)
    flight.particles = int(gcs.param_read("PF_PARTICLES").param_value)


def _prearm_ok(msg) -> bool:
    return (msg.get_type() == "SYS_STATUS"
            and bool(msg.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK))


def arm_when_ready(gcs: GcsClient, timeout_s: float, *, retry_s: float = ARM_RETRY_S) -> None:
    """Arm once the autopilot's pre-arm check passes (surface fix settled, IMU calibrated at
    rest, filter localised: SYS_STATUS's PREARM_CHECK bit, streamed fast by _prepare), retrying
    while it answers TEMPORARILY_REJECTED; ``timeout_s`` of wall time.

    Every refusal costs a STATUSTEXT from the autopilot's rate-limited budget (5/s, burst 20), so
    the attempts are paced by the pre-arm bit and ``retry_s``: a tight loop through a 2-minute
    calibration would use it up and the autopilot would drop the "Goal accepted" that follows.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        tried_s = time.monotonic()
        ack = gcs.arm()
        if ack.result == mavlink.MAV_RESULT_ACCEPTED:
            return
        if ack.result != mavlink.MAV_RESULT_TEMPORARILY_REJECTED or time.monotonic() > deadline:
            gcs.poll(0.3)  # the STATUSTEXT that says why may trail the ACK
            why = [t for _, t in gcs.texts if t.startswith(PREARM_PREFIX)][-1:]
            raise RuntimeError(f"arming refused (result {ack.result}"
                               + (f", still after {timeout_s:.0f} s" if ack.result
                                  == mavlink.MAV_RESULT_TEMPORARILY_REJECTED else "")
                               + (f"): {why[0]}" if why else ")"))
        try:
            gcs.wait_for(_prearm_ok, max(min(retry_s, deadline - time.monotonic()), 0.05))
        except GcsTimeout:
            pass
        # Never faster than 4 attempts a second, even if the bit flickers.
        if (spare := tried_s + 0.25 - time.monotonic()) > 0:
            gcs.poll(spare)


def _send_goal(gcs: GcsClient, config: FlightConfig, flight: FlightLog) -> str:
    """The goal, resent until the autopilot answers; its whole answer ("Goal accepted: ...")."""
    n_texts = len(gcs.texts)
    for _ in range(5):  # a setpoint has no ACK: resend until the autopilot says something
        gcs.goal_local_ned(flight.goal_en_m[1], flight.goal_en_m[0], config.goal_depth_m)
        try:
            # Whole texts: a refusal's reason can be longer than one 50-character chunk.
            return gcs.wait_text(lambda t: t.startswith("Goal "), 2.0, since=n_texts)
        except GcsTimeout:
            continue
    raise RuntimeError(f"goal ({flight.goal_en_m[0]:.1f}, {flight.goal_en_m[1]:.1f}): no answer from the autopilot")


def _fly_goal(gcs: GcsClient, config: FlightConfig, bathy: BathymetryMap, flight: FlightLog) -> None:
    _prepare(gcs, config, flight)
    arm_when_ready(gcs, config.arm_timeout_s())
    ack = gcs.set_mode(GUIDED)
    if ack.result != mavlink.MAV_RESULT_ACCEPTED:
        raise RuntimeError(f"GUIDED refused (result {ack.result})")
    start = gcs.wait_for("GLOBAL_POSITION_INT", 5.0)
    flight.start_en_m = _en(bathy, start.lat / 1e7, start.lon / 1e7)
    answer = _send_goal(gcs, config, flight)
    if not answer.startswith("Goal accepted"):
        raise GoalRefusedError(
            f"goal ({flight.goal_en_m[0]:.1f}, {flight.goal_en_m[1]:.1f}) refused by the autopilot: {answer}")
    flight.planner = "localization-aware" if "localization-aware" in answer else "shortest"
    first = gcs.wait_for("GLOBAL_POSITION_INT", 5.0)
    flight.goal_time_s = first.time_boot_ms / 1e3
    distance0 = math.dist(_en(bathy, first.lat / 1e7, first.lon / 1e7), flight.goal_en_m)
    m = _ACCEPTED_RE.match(answer)
    flight.planned_length_m = float(m["length"]) if m else distance0
    speed = flight.cruise_speed_m_s if flight.cruise_speed_m_s > 0 else config.profile.cruise_speed_m_s
    flight.time_limit_s = config.time_limit_s or (
        config.profile.time_budget_factor * max(flight.planned_length_m, distance0) / speed + TIME_LIMIT_MARGIN_S)
    _follow(gcs, config, bathy, flight, distance0, flight.time_limit_s, wall_start_s=time.monotonic())


def _follow(
    gcs: GcsClient, config: FlightConfig, bathy: BathymetryMap, flight: FlightLog,
    distance0: float, limit_s: float, wall_start_s: float,
) -> None:
    from tqdm import tqdm

    assert flight.goal_time_s is not None
    route: list[tuple[float, float]] = []

    def on_message(msg) -> None:
        if msg.get_type() == "POSITION_TARGET_GLOBAL_INT":
            wp = _en(bathy, msg.lat_int / 1e7, msg.lon_int / 1e7)
            if not route or math.dist(route[-1], wp) > 1e-3 * bathy.cell_m:
                route.append(wp)

    gcs.on_message = on_message
    # Wall-clock guard: the limit in simulation time, at no less than real time, plus margin.
    wall_limit_s = config.wall_bound_s(limit_s) + 60.0
    n_texts = len(gcs.texts)
    bar = tqdm(total=round(distance0, 1), desc="distance to goal", unit="m", disable=not config.progress,
               mininterval=0.25, bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} m [{elapsed}{postfix}]")
    sim_s = flight.goal_time_s
    try:
        while True:
            if time.monotonic() - wall_start_s > wall_limit_s:
                log.warning("wall-clock guard reached (%.0f s)", wall_limit_s)
                break
            try:
                msg = gcs.wait_for("GLOBAL_POSITION_INT", 5.0)
            except GcsTimeout:
                log.warning("no position from the autopilot for 5 s")
                break
            sim_s = msg.time_boot_ms / 1e3
            dist = math.dist(_en(bathy, msg.lat / 1e7, msg.lon / 1e7), flight.goal_en_m)
            bar.set_postfix_str(f"sim {sim_s - flight.goal_time_s:.0f} s", refresh=False)
            bar.update(round(max(0.0, distance0 - dist), 1) - bar.n)  # throttled by mininterval
            if dist <= flight.acceptance_radius_m:
                flight.arrived_by = "estimate"
                break
            if any(t.startswith("Goal reached") for _, t in gcs.texts[n_texts:]):
                flight.arrived_by = "autopilot"
                break
            # The autopilot gave up after its go-arounds: it holds at zero thrust from here on,
            # so waiting for the time limit would only add idle time to the flight.
            if any(t.startswith("Goal missed") for _, t in gcs.texts[n_texts:]):
                flight.arrived_by = "autopilot gave up"
                break
            if sim_s - flight.goal_time_s > limit_s:
                log.warning("simulation-time limit (%.0f s) reached", limit_s)
                break
    finally:
        bar.close()
        gcs.on_message = None
    flight.flight_sim_s = sim_s - flight.goal_time_s
    flight.flight_wall_s = time.monotonic() - wall_start_s
    flight.arrival_time_s = sim_s if flight.arrived_by else None
    flight.route_waypoints_en_m = [flight.start_en_m, *route] if flight.start_en_m else route
    if not route or math.dist(route[-1], flight.goal_en_m) > 1e-3 * bathy.cell_m:
        flight.route_waypoints_en_m.append(flight.goal_en_m)


def upload_plan(gcs: GcsClient, plan: MissionPlan):
    """Upload ``plan``; its OperationResult if accepted. MissionRefusedError with the vehicle's
    own reason (its "Mission refused: MAV_MISSION_... (item N: ...)" STATUSTEXT, waited for a
    moment: it trails the MISSION_ACK) if refused; RuntimeError if there was no answer."""
    n_texts = len(gcs.texts)
    result = gcs.upload_mission(plan, timeout_s=30.0 + 0.5 * len(plan))
    if result.ok:
        return result
    if result.timed_out:
        raise RuntimeError(f"mission upload: no answer from the autopilot ({result.detail or 'timed out'})")
    prefix = "Mission refused: "
    try:
        why = gcs.wait_text(lambda t: t.startswith(prefix), REFUSAL_TEXT_WAIT_S, since=n_texts)[len(prefix):]
    except GcsTimeout:
        why = ""
    # The vehicle's text names the code already ("MAV_MISSION_INVALID_PARAM5_X (item 1: ...)").
    reason = (why if why and result.name in why else f"{result.name}: {why}" if why
              else f"{result.name} (no reason given)")
    raise MissionRefusedError(f"mission upload refused by the autopilot: {reason}")


def _fly_mission(gcs: GcsClient, config: FlightConfig, bathy: BathymetryMap, flight: FlightLog,
                 plan: MissionPlan) -> None:
    from tqdm import tqdm

    _prepare(gcs, config, flight)
    result = upload_plan(gcs, plan)
    flight.mission_items = len(plan)
    flight.mission_id = result.opaque_id
    flight.mission_waypoints_en_m = mission_waypoints_en_m(plan, bathy)
    flight.planner = "localization-aware" if gcs.param_read("PLN_AWARE").param_value else "shortest"
    arm_when_ready(gcs, config.arm_timeout_s())
    start = gcs.wait_for("GLOBAL_POSITION_INT", 5.0)
    flight.start_en_m = _en(bathy, start.lat / 1e7, start.lon / 1e7)
    flight.goal_en_m, length_m, extra_s = mission_outline(plan, bathy, flight.start_en_m)
    flight.goal_time_s = start.time_boot_ms / 1e3
    flight.planned_length_m = length_m
    speed = _mission_speed(plan, flight.cruise_speed_m_s if flight.cruise_speed_m_s > 0
                           else config.profile.cruise_speed_m_s)
    limit_s = config.time_limit_s or (
        config.profile.time_budget_factor * length_m / speed + TIME_LIMIT_MARGIN_S + extra_s)
    flight.time_limit_s = limit_s
    wall_limit_s = config.wall_bound_s(limit_s) + 60.0
    route: list[tuple[float, float]] = []
    reached: list[int] = []

    def on_message(msg) -> None:
        kind = msg.get_type()
        if kind == "POSITION_TARGET_GLOBAL_INT":
            wp = _en(bathy, msg.lat_int / 1e7, msg.lon_int / 1e7)
            if not route or math.dist(route[-1], wp) > 1e-3 * bathy.cell_m:
                route.append(wp)
        elif kind == "MISSION_ITEM_REACHED" and msg.seq not in reached:
            reached.append(int(msg.seq))

    gcs.on_message = on_message
    wall_start = time.monotonic()
    ack = gcs.command_long(mavlink.MAV_CMD_MISSION_START, 0, 0)
    if ack.result != mavlink.MAV_RESULT_ACCEPTED:
        gcs.on_message = None
        raise RuntimeError(f"MISSION_START refused (result {ack.result}): {gcs.texts[-1:] or ''}")
    n_texts = len(gcs.texts)
    bar = tqdm(total=len(plan), desc="mission items", unit="item", disable=not config.progress, mininterval=0.25)
    sim_s = flight.goal_time_s
    try:
        while True:
            if time.monotonic() - wall_start > wall_limit_s:
                log.warning("wall-clock guard reached (%.0f s)", wall_limit_s)
                break
            try:
                msg = gcs.wait_for(lambda m: m.get_type() in ("MISSION_CURRENT", "GLOBAL_POSITION_INT"), 5.0)
            except GcsTimeout:
                log.warning("no telemetry from the autopilot for 5 s")
                break
            if msg.get_type() == "GLOBAL_POSITION_INT":
                sim_s = msg.time_boot_ms / 1e3
            bar.set_postfix_str(f"sim {sim_s - flight.goal_time_s:.0f} s", refresh=False)
            bar.update(len(reached) - bar.n)
            if msg.get_type() == "MISSION_CURRENT" and getattr(msg, "mission_state", 0) == 5:  # COMPLETE
                flight.mission_complete = True
                flight.arrived_by = "mission complete"
                break
            if any(t.startswith("Mission paused") for _, t in gcs.texts[n_texts:]):
                flight.arrived_by = "mission paused"
                log.warning("the autopilot paused the mission: %s",
                            [t for _, t in gcs.texts[n_texts:] if t.startswith("Mission paused")][-1])
                break
            if sim_s - flight.goal_time_s > limit_s:
                log.warning("simulation-time limit (%.0f s) reached", limit_s)
                break
        bar.update(len(reached) - bar.n)
    finally:
        bar.close()
        gcs.on_message = None
    flight.items_reached = sorted(reached)
    flight.flight_sim_s = sim_s - flight.goal_time_s
    flight.flight_wall_s = time.monotonic() - wall_start
    flight.arrival_time_s = sim_s if flight.mission_complete else None
    flight.route_waypoints_en_m = [flight.start_en_m, *route]


def temporary_work_dir(out_dir: Path, keep_logs: bool) -> Path:
    if keep_logs:
        path = out_dir / "logs"
        if path.exists():
            shutil.rmtree(path)
        return path
    return Path(tempfile.mkdtemp(prefix="lauv-sitl-"))


def route_array(flight: FlightLog) -> np.ndarray:
    return np.asarray(flight.route_waypoints_en_m, dtype=float).reshape(-1, 2)
