"""``lauv-sitl``: fly the autopilot against the simulator, both as real processes, and report.

With no arguments it flies the toy map from the simulator's start (15, 15) to the paper's goal
(60, 25) and writes ``out/sitl/results.json`` (the ``lauv-reproduce`` fields plus the real-time
factor, the filter's consistency and the CRLB) and ``out/sitl/run_sitl-toy.png``. ``--mission
FILE`` (a QGroundControl .plan or QGC WPL file, e.g. ``examples/toy-mission.plan``) uploads that
mission and flies it in AUTO instead. Any map flies (``--map FILE``, a start and a goal on it):
sample time, calibration, cruise speed, sonar range, the simulated world's error, the goal radius
and the time budget come from the map's flight profile (:mod:`mission.flight_profile`).

Exit status: 0 the goal was reached (the truth came within the profile's goal radius without
grounding, and the autopilot did not report it missed; a mission must also be complete); 3 it was
not (the time limit, grounding, "Goal missed", a mission paused or not complete), or the
autopilot refused the goal or the mission (one line on stderr says why); 2 bad arguments, found
before anything starts (a start, goal or mission item off the map or too shallow: missions are
checked with the autopilot's own validator, :func:`mission.mission_items.validate_items`); 1 a
process or link failure (a child that died says so); 130 interrupted (Ctrl-C), 143 SIGTERM. The
temporary folder of the logs is removed whatever the outcome, unless ``--keep-logs`` (then the
last line says where they are).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import shutil
import signal
import sys
import time
from collections.abc import Sequence

import numpy as np
from dataclasses import dataclass
from pathlib import Path

from autopilot.service.tuning import param_specs
from mission.bathymetry import BathymetryMap, MapError
from mission.cli_types import finite as _finite, int_in as _int_in, non_negative as _non_negative, positive as _positive
from mission.cli_types import plain_help
from mission.flight_profile import FlightProfile, profile_for
from mission.maps import load_map
from mission.mission_files import MissionFileError, read_mission_file
from mission.mission_items import VehicleLimits, validate_items
from mission.signing import PASSPHRASE_PREFIX, SigningKeyError, load_key_file
from sim_vehicle.__main__ import _dt_usec as _sim_dt_usec  # lauv-sim's own rule for --dt
from sim_vehicle.dynamics import LauvParams
from sim_vehicle.world import world_difference_m
from sitl.evaluation import consistency, crlb_rmse_m, evaluate, read_trajectories, write_results
from sitl.mission import (
    PLANNERS,
    FlightConfig,
    FlightLog,
    GoalRefusedError,
    flight_goal_en_m,
    flight_start_en_m,
    fly,
    route_array,
    signing_key_for,
    simulated_world,
    simulator_args,
    temporary_work_dir,
)
from telemetry.options import DEFAULT_ENDPOINT, TelemetryConfigError, add_zenoh_arguments, child_arguments, options_from_args

log = logging.getLogger("sitl")

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_NOT_REACHED = 3


class UsageError(ValueError):
    """A bad argument found before anything starts (exit status 2)."""


@dataclass(frozen=True)
class _Route:
    """What experiments.report.plot_run reads of a PlannedRoute."""

    waypoints_en_m: object
    planner: str


def _count(text: str) -> int:
    try:
        value = int(text, 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return value


def _sample_time(text: str) -> float:
    """--dt in seconds, by lauv-sim's rule (> 0, at most its maximum, whole microseconds)."""
    return _sim_dt_usec(text) / 1e6


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lauv-sitl", description=plain_help(__doc__))
    p.add_argument("--map", default="toy", metavar="NAME|FILE", help="bathymetry map for both processes (default toy)")
    p.add_argument("--seed", type=_int_in(0, 2**63 - 1), default=0, metavar="N",
                   help="seed of the simulator (noise, world) and of the autopilot's filter (default 0)")
    # The range is the autopilot's PF_PARTICLES (checked in config_from_args, its table is the truth).
    p.add_argument("--particles", type=_count, default=None, metavar="N",
                   help="particles M (parameter PF_PARTICLES; default: the autopilot's, from the map's profile)")
    g = p.add_argument_group("start and goal")
    g.add_argument("--start-east", type=_finite, metavar="M",
                   help="start east in the map frame (default: lauv-sim's, toy (15, 15), a file map's centre)")
    g.add_argument("--start-north", type=_finite, metavar="M", help="start north in the map frame")
    g.add_argument("--start-lat", type=_finite, metavar="DEG", help="start latitude (instead of east/north)")
    g.add_argument("--start-lon", type=_finite, metavar="DEG", help="start longitude")
    g.add_argument("--start-heading-deg", type=_finite, metavar="DEG",
                   help="start heading from north, clockwise (default: towards the goal; with --mission lauv-sim's)")
    g.add_argument("--goal-east", type=_finite, metavar="M", help="goal east in the map frame (default: the map's goal)")
    g.add_argument("--goal-north", type=_finite, metavar="M", help="goal north in the map frame")
    g.add_argument("--goal-lat", type=_finite, metavar="DEG", help="goal latitude (instead of east/north)")
    g.add_argument("--goal-lon", type=_finite, metavar="DEG", help="goal longitude")
    g.add_argument("--depth", type=_non_negative, default=None, metavar="M",
                   help="depth the goal is flown at, positive down (default: the autopilot's NAV_DEPTH, 20)")
    g.add_argument("--planner", choices=list(PLANNERS), default=None,
                   help="route planner (parameter PLN_AWARE; default: the autopilot's, localization-aware)")
    p.add_argument("--mission", type=Path, metavar="FILE",
                   help="fly this mission (.plan or QGC WPL, e.g. examples/toy-mission.plan) in AUTO instead of a goal")
    g = p.add_argument_group("simulation (defaults: the map's flight profile, mission/flight_profile.py)")
    g.add_argument("--dt", type=_sample_time, default=None, metavar="S",
                   help="sample time of the simulator and the filter (default: the profile's, toy 0.02, survey "
                        "maps 0.1, regional 1); lauv-sim scales the IMU's per-sample noise with it")
    g.add_argument("--speedup", type=_non_negative, default=0.0, metavar="X",
                   help="cap the simulation at X times real time (default 0 = as fast as possible)")
    g.add_argument("--time-limit", type=_positive, default=None, metavar="S",
                   help="simulation seconds of flight before giving up (default: the profile's budget factor "
                        "x planned route / cruise speed + 120)")
    g.add_argument("--world-error-m", type=_non_negative, default=None, metavar="SIGMA",
                   help="std of the smooth error the simulated seafloor has against the map (lauv-sim only; "
                        "default: the profile's, 0.3 on survey maps, 0 on the toy)")
    g.add_argument("--world-error-length-m", type=_positive, default=None, metavar="L",
                   help="correlation length of that error (default: the profile's, 2 map cells)")
    g.add_argument("--world", default=None, metavar="NAME|FILE",
                   help="another grid as the simulated seafloor instead (lauv-sim only; the autopilot has --map)")
    g.add_argument("--compass-deviation-deg", type=_finite, default=None, metavar="DEG",
                   help="the simulated compass's constant deviation (lauv-sim only; default: drawn per seed from "
                        "the profile's N(0, 1.5 deg) on survey maps, 0 on the toy)")
    p.add_argument("--out", type=Path, default=Path("out/sitl"), help="output directory (default out/sitl)")
    p.add_argument("--keep-logs", action="store_true",
                   help="keep the tlog and both processes' logs in OUT/logs (default: a temporary directory, removed)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figure")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--interactive", action="store_true",
                   help="do not fly: start both processes with the PX4-style GCS links (udpout 14550 + an udpin "
                        "port) and wait for a ground station until Ctrl-C")
    p.add_argument("--log-level", default="WARNING", type=str.upper,
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="log level of the launcher (default WARNING)")
    p.add_argument("--allow-remote", action="store_true", help="allow non-loopback Zenoh endpoints")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                   help="MAVLink 2 signing key for the autopilot and the launcher's ground station (32 raw bytes, "
                        "64 hex digits or 'passphrase:WORD'; default: a new random passphrase in the logs folder)")
    g.add_argument("--no-signing", action="store_true", help="no MAVLink signing (the autopilot accepts unsigned frames)")
    # Where the autopilot listens for Zenoh telemetry; the simulator connects there (lauv-monitor too).
    add_zenoh_arguments(p, default_listen=(DEFAULT_ENDPOINT,))
    return p


def zenoh_child_args(args: argparse.Namespace) -> tuple[list[str], list[str]]:
    """(autopilot args, simulator args) for the Zenoh options; TelemetryConfigError if invalid."""
    return child_arguments(options_from_args(args))


# --- validation: everything checked before a process starts ---------------------------------------
def _pair(args: argparse.Namespace, a: str, b: str) -> tuple[float, float] | None:
    x, y = getattr(args, a), getattr(args, b)
    if x is None and y is None:
        return None
    if x is None or y is None:
        raise UsageError(f"give both --{a.replace('_', '-')} and --{b.replace('_', '-')}")
    return (float(x), float(y))


def _position(args: argparse.Namespace, what: str) -> tuple[tuple[float, float] | None, tuple[float, float] | None]:
    """(east/north, lat/lon) of --WHAT-east/--WHAT-north or --WHAT-lat/--WHAT-lon; at most one."""
    en = _pair(args, f"{what}_east", f"{what}_north")
    ll = _pair(args, f"{what}_lat", f"{what}_lon")
    if en is not None and ll is not None:
        raise UsageError(f"give the {what} as --{what}-east/--{what}-north or as --{what}-lat/--{what}-lon, not both")
    if ll is not None and not (-90.0 <= ll[0] <= 90.0 and -180.0 <= ll[1] <= 180.0):
        raise UsageError(f"--{what}-lat/--{what}-lon: {ll[0]:g}, {ll[1]:g} is not a latitude/longitude")
    return en, ll


def _metres(value: float) -> str:
    return f"{value:.1f}" if abs(value) < 1e9 else f"{value:.3g}"  # 1e308 in one short word


def _check_on_map(bathy: BathymetryMap, what: str, en: tuple[float, float], given_as: str) -> None:
    e0, e1, n0, n1 = bathy.extent_m
    where = f"({_metres(en[0])}, {_metres(en[1])}) m"
    if not (math.isfinite(en[0]) and math.isfinite(en[1]) and e0 <= en[0] <= e1 and n0 <= en[1] <= n1):
        raise UsageError(f"the {what} {where} ({given_as}) is off map {bathy.name} "
                         f"(east {e0:g}..{e1:g} m, north {n0:g}..{n1:g} m)")
    if not math.isfinite(float(bathy.depth_at(*en))):
        raise UsageError(f"the {what} {where} ({given_as}) is over land or no data on map {bathy.name}")


def mission_limits(bathy: BathymetryMap) -> VehicleLimits:
    """The limits the autopilot validates an upload with on this map (its _mission_validator)
    at its default PLN_CLEARANCE (every lauv-sitl flight starts from a fresh state directory)."""
    from autopilot.service.service import MISSION_MAX_DEPTH_M, MISSION_MAX_ITEMS, MISSION_MAX_SPEED_M_S

    clearance = next(s for s in param_specs(bathy) if s.name == "PLN_CLEARANCE").default
    return VehicleLimits(max_depth_m=MISSION_MAX_DEPTH_M, clearance_m=float(clearance),
                         max_items=MISSION_MAX_ITEMS, max_speed_m_s=MISSION_MAX_SPEED_M_S)


def _check_mission(path: Path, bathy: BathymetryMap) -> None:
    """The mission file reads, has items, and the autopilot would accept it (its own
    validator, so the verdict and its reason are the vehicle's); UsageError if not."""
    try:
        plan = read_mission_file(path).plan
    except MissionFileError as exc:  # unreadable, a directory, binary, malformed: names the line
        raise UsageError(f"--mission: {exc}") from None
    if len(plan) == 0:
        raise UsageError(f"--mission: {path}: the mission has no items")
    verdict = validate_items(plan.wire_items, bathy, mission_limits(bathy))
    if not verdict.accepted:
        raise UsageError(f"--mission: {path}: the autopilot would refuse it on map {bathy.name}: {verdict}")


def config_from_args(args: argparse.Namespace, bathy: BathymetryMap, *, work_dir: Path,
                     zenoh: tuple[list[str], list[str]] = ([], [])) -> FlightConfig:
    """The flight the arguments ask for, on ``bathy``; UsageError (one line) if they cannot fly."""
    profile: FlightProfile = profile_for(bathy)
    start_en, start_ll = _position(args, "start")
    goal_en, goal_ll = _position(args, "goal")
    if args.mission is not None:
        if goal_en is not None or goal_ll is not None:
            raise UsageError("give --mission or a goal, not both")
        if args.depth is not None:
            raise UsageError("--depth is the goal's depth: a mission's items carry their own")
        if not args.mission.exists():
            raise UsageError(f"--mission: {args.mission}: no such file")
    if args.particles is not None:
        spec = next(s for s in param_specs(bathy) if s.name == "PF_PARTICLES")
        if not spec.min_value <= args.particles <= spec.max_value:
            raise UsageError(f"--particles: must be in {spec.min_value:g}..{spec.max_value:g} (the autopilot's "
                             f"PF_PARTICLES), got {args.particles}")
    if args.depth is not None and args.depth > LauvParams().max_depth_m:
        raise UsageError(f"--depth: must be <= {LauvParams().max_depth_m:g} m (the LAUV rating), got {args.depth:g}")
    if args.world is not None and (args.world_error_m or args.world_error_length_m is not None):
        raise UsageError("--world is the simulated seafloor: no --world-error-m / --world-error-length-m with it")
    if start_ll is not None:
        start_en = tuple(float(v) for v in bathy.to_local(*start_ll))
    ap_zenoh, sim_zenoh = zenoh
    if args.signing_key is not None:
        try:
            load_key_file(args.signing_key)
        except SigningKeyError as exc:
            raise UsageError(f"--signing-key: {exc}") from None
    config = FlightConfig(
        profile=profile, map_spec=args.map, seed=args.seed, particles=args.particles,
        goal_en_m=goal_en, goal_latlon_deg=goal_ll, goal_depth_m=args.depth, planner=args.planner,
        start_en_m=start_en, start_heading_deg=args.start_heading_deg, dt_s=args.dt,
        world_error_m=args.world_error_m, world_error_length_m=args.world_error_length_m, world_spec=args.world,
        compass_deviation_deg=args.compass_deviation_deg, speedup=args.speedup, time_limit_s=args.time_limit, work_dir=work_dir, progress=not args.no_progress,
        mission_file=args.mission, extra_sim_args=tuple(sim_zenoh), extra_autopilot_args=tuple(ap_zenoh),
        signing=not args.no_signing, signing_key_file=args.signing_key,
    )
    start_how = ("--start-lat/--start-lon" if start_ll is not None else "--start-east/--start-north"
                 if start_en is not None else "lauv-sim's default: give --start-east/--start-north")
    _check_on_map(bathy, "start", flight_start_en_m(config, bathy), start_how)
    if args.mission is not None:
        _check_mission(args.mission, bathy)
    if args.mission is None and not args.interactive:
        try:
            goal = flight_goal_en_m(config, bathy)
        except ValueError as exc:  # a map without a default goal
            raise UsageError(str(exc)) from None
        goal_how = ("--goal-lat/--goal-lon" if goal_ll is not None else "--goal-east/--goal-north"
                    if goal_en is not None else "the map's default goal")
        _check_on_map(bathy, "goal", goal, goal_how)
    return config


def _world(config: FlightConfig, bathy: BathymetryMap) -> BathymetryMap | None:
    """The simulated seafloor (as lauv-sim builds it from the same arguments); UsageError if not."""
    try:
        with np.errstate(over="ignore", invalid="ignore"):  # a huge --world-error-m: said below, once
            world = simulated_world(simulator_args(config, bathy), bathy)
    except MapError as exc:  # before ValueError: a MapError is one
        raise UsageError(f"--world: {exc}") from None
    except ValueError as exc:
        raise UsageError(f"--world-error-m/--world-error-length-m: {exc}") from None
    if world is not None and config.world_spec is None:
        if np.isinf(world.depth_m).any():
            raise UsageError(f"--world-error-m: {config.world_error_sigma_m():g} m overflows the simulated seafloor")
    return world


def _map_sigma_m(config: FlightConfig, bathy: BathymetryMap, world: BathymetryMap | None) -> float:
    """How far the simulated seafloor is from the map (the CRLB's map error)."""
    if world is None:
        return 0.0
    if config.world_spec is None:
        return config.world_error_sigma_m()
    rms = world_difference_m(world, bathy)["rms_m"]
    return float(rms) if math.isfinite(rms) else 0.0


# --- the report ---------------------------------------------------------------------------------
def summarise(name: str, bathy: BathymetryMap, flight: FlightLog, result, *, seed: int, config: FlightConfig,
              consistency_fraction: float, crlb_m: float) -> dict:
    goal = flight.goal_en_m
    profile = config.profile
    closest = min((math.dist(tuple(p), goal) for p in result.truth_en_m), default=math.nan)
    world = ({"file": config.world_spec} if config.world_spec is not None else
             {"error_m": config.world_error_sigma_m(), "error_length_m": config.world_error_correlation_m(bathy)})
    row = {
        "scenario": name,
        "map": bathy.name,
        "planner": flight.planner,
        "seeds": 1,
        "seed": seed,
        "rmse_m": result.rmse_m,
        "rmse_std_m": 0.0,  # one seed
        "rmse_median_m": result.rmse_m,
        "final_error_m": result.final_error_m,
        "max_error_m": result.max_error_m,
        "path_length_m": result.path_length_m,
        "reached_goal": float(closest <= profile.goal_radius_m and not result.grounded),
        "grounded": float(result.grounded),
        "consistency": consistency_fraction,
        "crlb_rmse_m": crlb_m,
        "closest_to_goal_m": closest,
        "arrived_by": flight.arrived_by or "time limit",
        # What the autopilot said it did on the way (its STATUSTEXTs): routes planned again because
        # the filter weakened, and missed final approaches flown again.
        "replans": sum(t.startswith("Replanning") for _, t in flight.texts),
        "go_arounds": sum(t.startswith("Missed the approach") for _, t in flight.texts),
        "duration_s": flight.flight_sim_s,
        "n_estimates": int(len(result.estimate_en_m)),
        "real_time_factor": flight.real_time_factor,
        "settings": {
            "profile": profile.kind,
            "n_particles": flight.particles,
            "dt_s": config.sample_time_s,
            "calibration_s": profile.calibration_s,
            "cruise_speed_m_s": flight.cruise_speed_m_s,
            "goal_en_m": list(goal),
            "goal_depth_m": config.goal_depth_m,
            "start_en_m": list(flight.start_en_m) if flight.start_en_m else None,
            "goal_radius_m": profile.goal_radius_m,
            "acceptance_radius_m": flight.acceptance_radius_m,
            "planned_length_m": flight.planned_length_m,
            "time_limit_s": flight.time_limit_s,
            "world": world,
        },
    }
    if flight.mission_file is not None:
        row["mission"] = {
            "file": str(flight.mission_file),
            "items": flight.mission_items,
            "opaque_id": flight.mission_id,
            "items_reached": list(flight.items_reached),
            "all_items_reached": float(sorted(flight.items_reached) == list(range(flight.mission_items))),
            "complete": float(flight.mission_complete),
        }
    return row


def not_reached_reason(row: dict, flight: FlightLog) -> str | None:
    """Why the run does not count as reaching its goal (one line), or None if it does: the truth
    within the goal radius without grounding, the autopilot not having reported the goal missed,
    and a mission complete."""
    radius = row["settings"]["goal_radius_m"]
    what = "mission not complete" if flight.mission_file is not None else "goal not reached"
    if row["grounded"]:
        return (f"{what}: the vehicle grounded (its true track went into the simulated seafloor, "
                "over land or off the map)")
    missed = [t for _, t in flight.texts if t.startswith("Goal missed")]
    truth = (f"the truth came within {row['closest_to_goal_m']:.1f} m of the "
             f"{'last position' if flight.mission_file is not None else 'goal'} ({radius:g} m needed)")
    if flight.mission_file is not None:
        if flight.mission_complete and row["reached_goal"]:
            return None
        missing = sorted(set(range(flight.mission_items)) - set(flight.items_reached))
        items = (f"{len(flight.items_reached)}/{flight.mission_items} items reached"
                 + (f" (not {', '.join(map(str, missing[:10]))}{', ...' if len(missing) > 10 else ''})"
                    if missing else ""))
        if flight.mission_complete:  # complete by the autopilot, but the truth was not there
            return f"{what}: the autopilot reported it complete, but {truth}"
        paused = [t for _, t in flight.texts if t.startswith("Mission paused")]
        how = (f"the autopilot paused it: {paused[-1]}" if flight.arrived_by == "mission paused" and paused
               else f"stopped at the {flight.time_limit_s:.0f} s time limit" if not flight.arrived_by
               else f"stopped ({flight.arrived_by})")
        return f"{what}: {items}, {how}"
    if flight.arrived_by == "autopilot gave up":
        return f"{what}: the autopilot gave up: {missed[-1] if missed else 'Goal missed'}; {truth}"
    if row["reached_goal"]:
        return None
    how = {"": f"at the {flight.time_limit_s:.0f} s time limit", "estimate": "where the estimate arrived",
           "autopilot": "where the autopilot reported the goal reached"}.get(
        flight.arrived_by, f"({flight.arrived_by})")
    return f"{what}: {truth}, stopped {how}"


# --- commands -----------------------------------------------------------------------------------
def interactive(args: argparse.Namespace, config: FlightConfig, bathy: BathymetryMap) -> int:
    """Both processes up, links printed, until SIGINT/SIGTERM (or a child exits)."""
    import signal

    from sitl.processes import start_autopilot, start_sim

    work = config.work_dir
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    # An operator's ground station flies by hand: pace at real time unless told otherwise.
    sim_args = simulator_args(dataclasses.replace(config, speedup=args.speedup or 1.0), bathy)
    signing = signing_key_for(config)
    sim, sim_ready = start_sim(sim_args, log_path=work / "lauv-sim.log")
    try:
        ap, ready = start_autopilot(
            ["--sim", sim_ready.url, "--map", args.map, "--seed", str(args.seed),
             *(["--particles", str(args.particles)] if args.particles is not None else []),
             *(["--vehicle-depth", repr(args.depth)] if args.depth is not None else []),
             "--state-dir", str(work / "state"), "--tlog", str(work / "autopilot.tlog"),
             "--gcs", "udpin://127.0.0.1:0", "--gcs", "udpout://127.0.0.1:14550",
             *(["--signing-key", str(signing[0])] if signing else []), *config.extra_autopilot_args],
            log_path=work / "lauv-autopilot.log",
        )
    except BaseException:
        sim.stop()
        raise
    print(f"simulator {sim_ready.url}; autopilot sysid {ready.sysid}, ground-station links {', '.join(ready.gcs_urls)}")
    print(f"e.g. mavproxy.py --master=udpout:127.0.0.1:{ready.udpin_port()}; logs in {work}; Ctrl-C to stop", flush=True)
    if signing is not None:
        text = signing[0].read_text(errors="replace").strip() if config.signing_key_file is None else ""
        how = (f"in MAVProxy: signing key {text.removeprefix(PASSPHRASE_PREFIX)}" if text.startswith(PASSPHRASE_PREFIX)
               else "ground stations need that key")
        print(f"MAVLink signing on: key in {signing[0]} ({how}); --no-signing to turn it off", flush=True)
    if "--no-zenoh" not in config.extra_autopilot_args:
        print("telemetry: lauv-monitor --zenoh-connect tcp/127.0.0.1:7447", flush=True)
    try:
        while not stop and sim.running and ap.running:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        ap.stop()
        sim.stop()
    return EXIT_OK


def _report(args: argparse.Namespace, config: FlightConfig, bathy: BathymetryMap, world: BathymetryMap | None,
            flight: FlightLog, t0: float) -> int:
    out: Path = args.out
    traj = read_trajectories(flight.tlog_path, bathy)
    start_s, until_s = flight.goal_time_s or 0.0, flight.arrival_time_s
    result = evaluate(traj, bathy, start_s=start_s, until_s=until_s, world=world)
    name = f"sitl-{bathy.name}" + ("-mission" if args.mission is not None else "")
    row = summarise(
        name, bathy, flight, result, seed=args.seed, config=config,
        consistency_fraction=consistency(traj, start_s=start_s, until_s=until_s),
        # The compass counts where the map's filter fuses it (survey maps), as in lauv-reproduce.
        crlb_m=crlb_rmse_m(traj, bathy, map_sigma_m=_map_sigma_m(config, bathy, world), start_s=start_s,
                           until_s=until_s, compass=config.profile.compass_sigma_deg > 0),
    )
    write_results(out, [row])
    from experiments.reproduce import markdown_table

    (out / "results.md").write_text(
        "# SITL run (lauv-sim + lauv-autopilot over MAVLink)\n\n" + markdown_table([row])
        + f"\n\nReal-time factor {row['real_time_factor']:.1f}x (simulated / wall seconds of flight); "
        + f"consistency {row['consistency']:.2f} (estimates inside their 95 % ellipse); "
        + f"CRLB rmse {row['crlb_rmse_m']:.2f} m.\n"
    )
    if not args.no_figures:
        from experiments import report

        report.plot_run(bathy, _Route(route_array(flight), flight.planner or "?"), result,
                        out / f"run_{name}.png", f"{name} (SITL, seed {args.seed})",
                        mission_waypoints=flight.mission_waypoints_en_m)
    print(
        f"{name}: {row['planner']} route, {row['arrived_by']}; rmse {row['rmse_m']:.2f} m "
        f"(CRLB {row['crlb_rmse_m']:.2f} m), final error {row['final_error_m']:.2f} m, max {row['max_error_m']:.2f} m, "
        f"consistency {row['consistency']:.2f}, path {row['path_length_m']:.1f} m, "
        f"reached goal: {'yes' if row['reached_goal'] else 'no'} (closest {row['closest_to_goal_m']:.2f} m)"
    )
    if flight.mission_file is not None:
        print(f"mission {flight.mission_file}: {len(flight.items_reached)}/{flight.mission_items} items reached "
              f"({', '.join(map(str, flight.items_reached)) or 'none'}), "
              f"{'COMPLETE' if flight.mission_complete else 'not complete'} (opaque_id 0x{flight.mission_id:08x})")
    print(
        f"{flight.flight_sim_s:.1f} s simulated in {flight.flight_wall_s:.2f} s wall: "
        f"real-time factor {flight.real_time_factor:.1f}x; total {time.monotonic() - t0:.1f} s; results in {out}"
    )
    reason = not_reached_reason(row, flight)
    if reason is not None:
        print(f"lauv-sitl: {reason}", file=sys.stderr)
        return EXIT_NOT_REACHED
    return EXIT_OK


def run(args: argparse.Namespace) -> int:
    """Validate, fly, report; the exit status (module docstring)."""
    try:
        bathy = load_map(args.map)
    except (MapError, OSError) as exc:
        print(f"lauv-sitl: error: --map: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        zenoh = zenoh_child_args(args)
    except TelemetryConfigError as exc:
        print(f"lauv-sitl: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        config = config_from_args(args, bathy, work_dir=Path("."), zenoh=zenoh)
        world = None if args.interactive else _world(config, bathy)
    except UsageError as exc:
        print(f"lauv-sitl: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    out: Path = args.out
    keep = args.keep_logs or args.interactive
    try:
        if not args.interactive:
            out.mkdir(parents=True, exist_ok=True)
        work = temporary_work_dir(out, keep)
    except OSError as exc:
        where = exc.filename if exc.filename is not None else out
        why = "exists and is not a directory" if isinstance(exc, FileExistsError) else exc.strerror or exc
        print(f"lauv-sitl: error: --out: {where}: {why}", file=sys.stderr)
        return EXIT_USAGE
    config = dataclasses.replace(config, work_dir=work)
    t0 = time.monotonic()
    try:
        if args.interactive:
            return interactive(args, config, bathy)
        flight = fly(config, bathy)
        return _report(args, config, bathy, world, flight, t0)
    except GoalRefusedError as exc:
        print(f"lauv-sitl: {exc}", file=sys.stderr)
        return EXIT_NOT_REACHED
    except (RuntimeError, TimeoutError, OSError, ValueError) as exc:
        # The first line says what failed; a child's log tail (a start-up failure) may follow.
        first, newline, rest = str(exc).partition("\n")
        hint = "" if keep else " (the logs were removed: --keep-logs keeps them)"
        print(f"lauv-sitl: {first}{hint}{newline}{rest}".rstrip("\n"), file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM / SIGHUP (cli's handler): children and folder go
        signum = getattr(exc, "signum", signal.SIGINT)
        print(f"lauv-sitl: {'interrupted' if signum == signal.SIGINT else f'stopped by {signal.Signals(signum).name}'}",
              file=sys.stderr)
        return 128 + int(signum)
    finally:
        if keep:
            if not args.interactive:
                print(f"logs in {work}", file=sys.stderr)
        else:
            shutil.rmtree(work, ignore_errors=True)


class Stopped(KeyboardInterrupt):
    """SIGTERM or SIGHUP: unwound like Ctrl-C, so the children are stopped and the folder removed."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def _stop_on_signal(signum: int, _frame) -> None:
    raise Stopped(signum)


def cli(argv: Sequence[str] | None = None) -> None:
    """Console entry point ``lauv-sitl``."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(stream=sys.stderr, level=args.log_level, format="%(levelname)s %(name)s: %(message)s")
    for signum in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(signum, _stop_on_signal)
    try:
        code = run(args)
    except KeyboardInterrupt:  # a second Ctrl-C during the clean-up, or one before the flight
        code = 128 + signal.SIGINT
        print("lauv-sitl: interrupted", file=sys.stderr)
    sys.exit(code)


if __name__ == "__main__":
    cli()
