"""One SITL flight: simulator + autopilot processes, flown to a goal (or a mission) from a ground station.

Sequence (every wait bounded in wall time, readiness by handshake only):

1. ``lauv-sim`` on an OS-chosen loopback port (its READY line gives the URL);
2. ``lauv-autopilot --sim <url> --gcs udpin://127.0.0.1:0`` (its READY line gives the GCS port);
3. connect as a ground station; ask for GLOBAL_POSITION_INT and POSITION_TARGET_GLOBAL_INT at
   100 Hz wall (streams are wall-clock paced, and a lockstep simulation runs tens of times faster
   than real time, so the default 4 Hz would give a sample every few simulated seconds);
4. arm, retrying while the autopilot answers TEMPORARILY_REJECTED (it refuses until the surface
   fix has settled and the filter is localised); GUIDED; send the goal;
5. follow the estimate (GLOBAL_POSITION_INT) until it is within the acceptance radius of the
   goal (GUID_ACC_RAD, read from the autopilot), the autopilot reports the goal reached, or the
   simulation-time limit passes;
6. stop both processes (SIGTERM to each process group; SIGKILL if needed) and evaluate from the
   autopilot's tlog: the truth (HIL_STATE_QUATERNION as received) against the estimate it sent.

With a mission file (``lauv-sitl --mission FILE``), steps 4-5 are instead: upload the plan with
the mission protocol's own ground-station machine (what ``lauv-mission upload`` uses), arm
(retried while TEMPORARILY_REJECTED), MAV_CMD_MISSION_START, then a progress bar on the items
(MISSION_ITEM_REACHED) until MISSION_CURRENT says COMPLETE, the mission pauses (a leg that
cannot be planned), or the simulation-time limit (3 x the mission's path / speed + 120 s, plus
its hold / loiter times and 120 s per surfacing). The "goal" of the report is the mission's last
position.
"""

from __future__ import annotations

import logging
import math
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from mission import builtin_maps
from mission.bathymetry import BathymetryMap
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
from sitl.gcs_client import GcsClient, GcsTimeout
from sitl.processes import ChildProcess, start_autopilot, start_sim

log = logging.getLogger(__name__)

GUIDED = 4
# Sample time per built-in map: what lauv-reproduce validated the filter with.
DEFAULT_DT_S = {"toy": 0.02, "salish-sea": 1.0}
DEFAULT_GOALS_EN_M = {"toy": builtin_maps.TOY_GOAL_EN_M, "salish-sea": builtin_maps.SALISH_GOAL_EN_M}
# The truth must come this close to the goal for the run to count as reached (as lauv-reproduce).
DEFAULT_GOAL_RADIUS_M = {"toy": 3.0, "salish-sea": 1000.0}
# Per-map settings sent as parameters / simulator options (lauv-reproduce's scenario values).
MAP_PARAMS = {"salish-sea": {"GUID_SPEED": 1.5}}
MAP_SIM_ARGS = {"salish-sea": ["--sonar-max-range", "2000"]}
FAST_STREAM_US = 10_000


@dataclass(frozen=True, kw_only=True)
class FlightConfig:
    map_spec: str = "toy"
    seed: int = 0
    particles: int = 200
    goal_en_m: tuple[float, float] | None = None  # None: the map's default goal
    goal_latlon_deg: tuple[float, float] | None = None
    dt_s: float | None = None  # None: the map's default
    speedup: float = 0.0  # simulator pace cap (0 = as fast as possible)
    time_limit_s: float | None = None  # simulation seconds of flight; None: from the distance
    goal_radius_m: float | None = None
    work_dir: Path
    ready_timeout_s: float = 60.0
    arm_timeout_s: float = 120.0  # wall
    extra_sim_args: tuple[str, ...] = ()
    extra_autopilot_args: tuple[str, ...] = ()
    progress: bool = True
    mission_file: Path | None = None  # fly this mission (.plan / QGC WPL) instead of a goal

    def __post_init__(self) -> None:
        if self.goal_en_m is not None and self.goal_latlon_deg is not None:
            raise ValueError("give the goal as east/north or as lat/lon, not both")
        if self.mission_file is not None and (self.goal_en_m is not None or self.goal_latlon_deg is not None):
            raise ValueError("give a mission or a goal, not both")
        if self.dt_s is not None and not (math.isfinite(self.dt_s) and self.dt_s > 0):
            raise ValueError(f"dt_s must be > 0, got {self.dt_s}")
        if not (math.isfinite(self.speedup) and self.speedup >= 0):
            raise ValueError(f"speedup must be >= 0, got {self.speedup}")


@dataclass
class FlightLog:
    """What the ground station saw (the tlog has the rest)."""

    goal_en_m: tuple[float, float]
    start_en_m: tuple[float, float] | None = None
    goal_time_s: float | None = None  # simulation time the goal was accepted
    arrival_time_s: float | None = None  # first estimate inside the acceptance radius
    arrived_by: str = ""  # "estimate", "autopilot" (Goal reached) or "" (time limit)
    acceptance_radius_m: float = math.nan
    planner: str = ""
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


def _mission_speed(plan: MissionPlan, default: float) -> float:
    """The slowest cruise speed the plan asks for (for the time limit)."""
    speeds = [default] + [float(i.speed_m_s) for i in plan.items if isinstance(i, ChangeSpeed) and i.speed_m_s > 0]
    return min(speeds)


def fly(config: FlightConfig, bathy: BathymetryMap) -> FlightLog:
    """Run the flight of the module docstring; the processes are always torn down."""
    key = config.map_spec.strip().lower()
    plan = None
    if config.mission_file is not None:
        plan = read_mission_file(config.mission_file).plan  # MissionFileError (a ValueError) names the line
        if len(plan) == 0:
            raise ValueError(f"{config.mission_file}: the mission has no items")
        start = builtin_maps.TOY_START_EN_M if key == "toy" else (0.0, 0.0)
        goal = mission_outline(plan, bathy, start)[0]
    elif config.goal_latlon_deg is not None:
        goal = _en(bathy, *config.goal_latlon_deg)
    else:
        goal = config.goal_en_m or default_goal_en_m(config.map_spec)
    dt = config.dt_s if config.dt_s is not None else DEFAULT_DT_S.get(key, 0.1)
    work = config.work_dir
    work.mkdir(parents=True, exist_ok=True)
    flight = FlightLog(goal_en_m=(float(goal[0]), float(goal[1])))
    flight.tlog_path = work / "autopilot.tlog"
    flight.sim_log = work / "lauv-sim.log"
    flight.autopilot_log = work / "lauv-autopilot.log"
    sim_args = ["--map", config.map_spec, "--seed", str(config.seed), "--dt", f"{dt:g}",
                "--speedup", f"{config.speedup:g}", *MAP_SIM_ARGS.get(key, []), *config.extra_sim_args]
    children: list[ChildProcess] = []
    try:
        sim, sim_ready = start_sim(sim_args, log_path=flight.sim_log, ready_timeout_s=config.ready_timeout_s)
        children.append(sim)
        log.info("simulator ready at %s", sim_ready.url)
        ap_args = [
            "--sim", sim_ready.url, "--gcs", "udpin://127.0.0.1:0", "--map", config.map_spec,
            "--seed", str(config.seed), "--particles", str(config.particles),
            "--state-dir", str(work / "state"), "--tlog", str(flight.tlog_path), *config.extra_autopilot_args,
        ]
        ap, ap_ready = start_autopilot(ap_args, log_path=flight.autopilot_log, ready_timeout_s=config.ready_timeout_s)
        children.append(ap)
        log.info("autopilot ready: %s", ", ".join(ap_ready.gcs_urls))
        with GcsClient(ap_ready.udpin_port(), target_system=ap_ready.sysid) as gcs:
            try:
                if plan is not None:
                    flight.mission_file = config.mission_file
                    _fly_mission(gcs, config, bathy, flight, key, plan)
                else:
                    _fly_goal(gcs, config, bathy, flight, key)
            finally:
                flight.texts = list(gcs.texts)
    finally:
        for child in reversed(children):
            child.stop()
    return flight


def _prepare(gcs: GcsClient, flight: FlightLog, key: str) -> None:
    gcs.wait_heartbeat(10.0)
    for msg_id in (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT):
        gcs.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, FAST_STREAM_US)
    for name, value in MAP_PARAMS.get(key, {}).items():
        echo = gcs.param_set(name, value)
        log.info("parameter %s = %g", name, echo.param_value)
    flight.acceptance_radius_m = float(gcs.param_read("GUID_ACC_RAD").param_value)


def arm_when_ready(gcs: GcsClient, timeout_s: float) -> None:
    """Arm, retrying while the autopilot answers TEMPORARILY_REJECTED (surface fix settling)."""
    deadline = time.monotonic() + timeout_s
    while True:
        ack = gcs.arm()
        if ack.result == mavlink.MAV_RESULT_ACCEPTED:
            return
        if ack.result != mavlink.MAV_RESULT_TEMPORARILY_REJECTED or time.monotonic() > deadline:
            raise RuntimeError(f"arming refused (result {ack.result}): {gcs.texts[-1:] or ''}")
        gcs.poll(0.1)


def _fly_goal(gcs: GcsClient, config: FlightConfig, bathy: BathymetryMap, flight: FlightLog, key: str) -> None:
    _prepare(gcs, flight, key)
    arm_when_ready(gcs, config.arm_timeout_s)
    ack = gcs.set_mode(GUIDED)
    if ack.result != mavlink.MAV_RESULT_ACCEPTED:
        raise RuntimeError(f"GUIDED refused (result {ack.result})")
    start = gcs.wait_for("GLOBAL_POSITION_INT", 5.0)
    flight.start_en_m = _en(bathy, start.lat / 1e7, start.lon / 1e7)
    n_texts = len(gcs.texts)
    accepted = None
    for _ in range(5):  # a setpoint has no ACK: resend until the autopilot says something
        gcs.goal_local_ned(flight.goal_en_m[1], flight.goal_en_m[0])
        try:
            gcs.wait_for(lambda m: m.get_type() == "STATUSTEXT" and m.text.startswith("Goal "), 1.0)
        except GcsTimeout:
            continue
        news = [t for _, t in gcs.texts[n_texts:] if t.startswith("Goal ")]
        accepted = news[-1]
        break
    if accepted is None or not accepted.startswith("Goal accepted"):
        raise RuntimeError(f"goal {flight.goal_en_m} not accepted: {accepted}")
    flight.planner = "localization-aware" if "localization-aware" in accepted else "shortest"
    first = gcs.wait_for("GLOBAL_POSITION_INT", 5.0)
    flight.goal_time_s = first.time_boot_ms / 1e3
    distance0 = math.dist(_en(bathy, first.lat / 1e7, first.lon / 1e7), flight.goal_en_m)
    speed = 1.5 if key == "salish-sea" else 1.0
    limit_s = config.time_limit_s or (3.0 * distance0 / speed + 120.0)
    _follow(gcs, config, bathy, flight, distance0, limit_s, wall_start_s=time.monotonic())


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
    wall_limit_s = limit_s / max(config.speedup, 1.0) + 60.0 if config.speedup else limit_s + 60.0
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


def _fly_mission(gcs: GcsClient, config: FlightConfig, bathy: BathymetryMap, flight: FlightLog, key: str,
                 plan: MissionPlan) -> None:
    from tqdm import tqdm

    _prepare(gcs, flight, key)
    result = gcs.upload_mission(plan, timeout_s=30.0 + 0.5 * len(plan))
    if not result.ok:
        raise RuntimeError(f"mission upload refused: {result.name} {result.detail}; "
                           f"{[t for _, t in gcs.texts if t.startswith('Mission')][-1:]}")
    flight.mission_items = len(plan)
    flight.mission_id = result.opaque_id
    flight.planner = "localization-aware" if gcs.param_read("PLN_AWARE").param_value else "shortest"
    arm_when_ready(gcs, config.arm_timeout_s)
    start = gcs.wait_for("GLOBAL_POSITION_INT", 5.0)
    flight.start_en_m = _en(bathy, start.lat / 1e7, start.lon / 1e7)
    flight.goal_en_m, length_m, extra_s = mission_outline(plan, bathy, flight.start_en_m)
    flight.goal_time_s = start.time_boot_ms / 1e3
    speed = _mission_speed(plan, 1.5 if key == "salish-sea" else 1.0)
    limit_s = config.time_limit_s or (3.0 * length_m / speed + 120.0 + extra_s)
    wall_limit_s = limit_s / max(config.speedup, 1.0) + 60.0 if config.speedup else limit_s + 60.0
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
