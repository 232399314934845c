"""``lauv-sitl``: fly the autopilot against the simulator, both as real processes, and report.

With no arguments it flies the toy map from the simulator's start (15, 15) to the paper's goal
(60, 25) and writes ``out/sitl/results.json`` (the ``lauv-reproduce`` fields plus the real-time
factor) and ``out/sitl/run_sitl-toy.png``. ``--mission FILE`` (a QGroundControl .plan or QGC WPL
file, e.g. ``examples/toy-mission.plan``) uploads that mission and flies it in AUTO instead.
"""

from __future__ import annotations

import argparse
import logging
import math
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from mission.cli_types import finite as _finite, non_negative as _non_negative
from mission.bathymetry import MapError
from mission.maps import load_map
from sitl.evaluation import evaluate, read_trajectories, write_results
from sitl.mission import DEFAULT_DT_S, DEFAULT_GOAL_RADIUS_M, FlightConfig, FlightLog, fly, route_array, temporary_work_dir
from telemetry.options import DEFAULT_ENDPOINT, TelemetryConfigError, add_zenoh_arguments, child_arguments, options_from_args

log = logging.getLogger("sitl")


@dataclass(frozen=True)
class _Route:
    """What autopilot.report.plot_run reads of a PlannedRoute."""

    waypoints_en_m: object
    planner: str


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lauv-sitl", description=__doc__.split("\n\n")[0])
    p.add_argument("--map", default="toy", metavar="NAME|FILE", help="bathymetry map for both processes (default toy)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulator and of the autopilot's filter (default 0)")
    p.add_argument("--particles", type=int, default=200, help="particles M (default 200)")
    p.add_argument("--goal-east", type=_finite, metavar="M", help="goal east in the map frame (default: the map's goal)")
    p.add_argument("--goal-north", type=_finite, metavar="M", help="goal north in the map frame")
    p.add_argument("--goal-lat", type=_finite, metavar="DEG", help="goal latitude (instead of east/north)")
    p.add_argument("--goal-lon", type=_finite, metavar="DEG", help="goal longitude")
    p.add_argument("--mission", type=Path, metavar="FILE",
                   help="fly this mission (.plan or QGC WPL, e.g. examples/toy-mission.plan) in AUTO instead of a goal")
    p.add_argument("--dt", type=_finite, default=None, metavar="S",
                   help=f"simulator sample time (default per map: {DEFAULT_DT_S}, else 0.1)")
    p.add_argument("--speedup", type=_non_negative, default=0.0, metavar="X",
                   help="cap the simulation at X times real time (default 0 = as fast as possible)")
    p.add_argument("--time-limit", type=_finite, default=None, metavar="S",
                   help="simulation seconds of flight before giving up (default 3 x distance / speed + 120)")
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
    # Where the autopilot listens for Zenoh telemetry; the simulator connects there (lauv-monitor too).
    add_zenoh_arguments(p, default_listen=(DEFAULT_ENDPOINT,))
    return p


def zenoh_child_args(args: argparse.Namespace) -> tuple[list[str], list[str]]:
    """(autopilot args, simulator args) for the Zenoh options; TelemetryConfigError if invalid."""
    return child_arguments(options_from_args(args))


def summarise(name: str, map_name: str, flight: FlightLog, result, *, seed: int, goal_radius_m: float,
              dt_s: float, particles: int) -> dict:
    goal = flight.goal_en_m
    closest = min((math.dist(tuple(p), goal) for p in result.truth_en_m), default=math.nan)
    row = {
        "scenario": name,
        "map": map_name,
        "planner": flight.planner,
        "seeds": 1,
        "seed": seed,
        "rmse_m": result.rmse_m,
        "rmse_std_m": 0.0,  # one seed
        "rmse_median_m": result.rmse_m,
        "final_error_m": result.final_error_m,
        "max_error_m": result.max_error_m,
        "path_length_m": result.path_length_m,
        "reached_goal": float(closest <= goal_radius_m and not result.grounded),
        "grounded": float(result.grounded),
        "closest_to_goal_m": closest,
        "arrived_by": flight.arrived_by or "time limit",
        "duration_s": flight.flight_sim_s,
        "n_estimates": int(len(result.estimate_en_m)),
        "real_time_factor": flight.real_time_factor,
        "settings": {
            "n_particles": particles,
            "dt_s": dt_s,
            "goal_en_m": list(goal),
            "start_en_m": list(flight.start_en_m) if flight.start_en_m else None,
            "goal_radius_m": goal_radius_m,
            "acceptance_radius_m": flight.acceptance_radius_m,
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


def interactive(args: argparse.Namespace) -> int:
    """Both processes up, links printed, until SIGINT/SIGTERM (or a child exits)."""
    import signal

    from sitl.processes import start_autopilot, start_sim

    out: Path = args.out
    work = temporary_work_dir(out, True)
    key = args.map.strip().lower()
    dt = args.dt if args.dt is not None else DEFAULT_DT_S.get(key, 0.1)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    try:
        ap_zenoh, sim_zenoh = zenoh_child_args(args)
    except TelemetryConfigError as exc:
        print(f"lauv-sitl: {exc}", file=sys.stderr)
        return 2
    sim, sim_ready = start_sim(["--map", args.map, "--seed", str(args.seed), "--dt", f"{dt:g}",
                                "--speedup", f"{args.speedup or 1.0:g}", *sim_zenoh], log_path=work / "lauv-sim.log")
    try:
        ap, ready = start_autopilot(
            ["--sim", sim_ready.url, "--map", args.map, "--seed", str(args.seed), "--particles", str(args.particles),
             "--state-dir", str(work / "state"), "--tlog", str(work / "autopilot.tlog"),
             "--gcs", "udpin://127.0.0.1:0", "--gcs", "udpout://127.0.0.1:14550", *ap_zenoh],
            log_path=work / "lauv-autopilot.log",
        )
    except BaseException:
        sim.stop()
        raise
    print(f"simulator {sim_ready.url}; autopilot sysid {ready.sysid}, ground-station links {', '.join(ready.gcs_urls)}")
    print(f"e.g. mavproxy.py --master=udpout:127.0.0.1:{ready.udpin_port()}; logs in {work}; Ctrl-C to stop", flush=True)
    if "--no-zenoh" not in ap_zenoh:
        print("telemetry: lauv-monitor --zenoh-connect tcp/127.0.0.1:7447", flush=True)
    try:
        while not stop and sim.running and ap.running:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        ap.stop()
        sim.stop()
    return 0


def run(args: argparse.Namespace) -> int:
    if args.interactive:
        return interactive(args)
    try:
        bathy = load_map(args.map)
    except (MapError, OSError) as exc:
        print(f"lauv-sitl: --map: {exc}", file=sys.stderr)
        return 2
    key = args.map.strip().lower()
    goal_en = None
    if args.goal_east is not None or args.goal_north is not None:
        if args.goal_east is None or args.goal_north is None:
            print("lauv-sitl: give both --goal-east and --goal-north", file=sys.stderr)
            return 2
        goal_en = (args.goal_east, args.goal_north)
    goal_ll = None
    if args.goal_lat is not None or args.goal_lon is not None:
        if args.goal_lat is None or args.goal_lon is None or goal_en is not None:
            print("lauv-sitl: give both --goal-lat and --goal-lon (and no east/north)", file=sys.stderr)
            return 2
        goal_ll = (args.goal_lat, args.goal_lon)
    if args.mission is not None and (goal_en is not None or goal_ll is not None):
        print("lauv-sitl: give --mission or a goal, not both", file=sys.stderr)
        return 2
    if args.mission is not None and not args.mission.is_file():
        print(f"lauv-sitl: --mission: {args.mission}: no such file", file=sys.stderr)
        return 2
    try:
        ap_zenoh, sim_zenoh = zenoh_child_args(args)
    except TelemetryConfigError as exc:
        print(f"lauv-sitl: {exc}", file=sys.stderr)
        return 2
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    work = temporary_work_dir(out, args.keep_logs)
    dt = args.dt if args.dt is not None else DEFAULT_DT_S.get(key, 0.1)
    config = FlightConfig(
        map_spec=args.map, seed=args.seed, particles=args.particles, goal_en_m=goal_en, goal_latlon_deg=goal_ll,
        dt_s=dt, speedup=args.speedup, time_limit_s=args.time_limit, work_dir=work, progress=not args.no_progress,
        mission_file=args.mission,
        extra_sim_args=tuple(sim_zenoh),
        extra_autopilot_args=tuple(ap_zenoh),
    )
    t0 = time.monotonic()
    try:
        flight = fly(config, bathy)
        traj = read_trajectories(flight.tlog_path, bathy)
    except (RuntimeError, TimeoutError, OSError, ValueError) as exc:
        print(f"lauv-sitl: {exc}", file=sys.stderr)
        if not args.keep_logs:
            print(f"lauv-sitl: logs kept in {work}", file=sys.stderr)
        return 1
    result = evaluate(traj, bathy, start_s=flight.goal_time_s or 0.0, until_s=flight.arrival_time_s)
    goal_radius = DEFAULT_GOAL_RADIUS_M.get(key, 3.0 * bathy.cell_m)
    name = f"sitl-{bathy.name}" + ("-mission" if args.mission is not None else "")
    row = summarise(name, bathy.name, flight, result, seed=args.seed, goal_radius_m=goal_radius, dt_s=dt,
                    particles=args.particles)
    write_results(out, [row])
    from autopilot.reproduce import markdown_table

    (out / "results.md").write_text(
        "# SITL run (lauv-sim + lauv-autopilot over MAVLink)\n\n" + markdown_table([row])
        + f"\n\nReal-time factor {row['real_time_factor']:.1f}x (simulated / wall seconds of flight).\n"
    )
    if not args.no_figures:
        from autopilot import report

        report.plot_run(bathy, _Route(route_array(flight), flight.planner or "?"), result,
                        out / f"run_{name}.png", f"{name} (SITL, seed {args.seed})")
    if not args.keep_logs:
        shutil.rmtree(work, ignore_errors=True)
    print(
        f"{name}: {row['planner']} route, {row['arrived_by']}; rmse {row['rmse_m']:.2f} m, "
        f"final error {row['final_error_m']:.2f} m, max {row['max_error_m']:.2f} m, "
        f"path {row['path_length_m']:.1f} m, reached goal: {'yes' if row['reached_goal'] else 'no'} "
        f"(closest {row['closest_to_goal_m']:.2f} m)"
    )
    if flight.mission_file is not None:
        print(f"mission {flight.mission_file}: {len(flight.items_reached)}/{flight.mission_items} items reached "
              f"({', '.join(map(str, flight.items_reached)) or 'none'}), "
              f"{'COMPLETE' if flight.mission_complete else 'not complete'} (opaque_id 0x{flight.mission_id:08x})")
    print(
        f"{flight.flight_sim_s:.1f} s simulated in {flight.flight_wall_s:.2f} s wall: "
        f"real-time factor {flight.real_time_factor:.1f}x; total {time.monotonic() - t0:.1f} s; results in {out}"
    )
    return 0


def cli(argv: Sequence[str] | None = None) -> None:
    """Console entry point ``lauv-sitl``."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(stream=sys.stderr, level=args.log_level, format="%(levelname)s %(name)s: %(message)s")
    sys.exit(run(args))


if __name__ == "__main__":
    cli()
