"""One campaign run where it executes (a Dask worker, or the client for a serial campaign).

In-process (the default): the route is planned (once per worker process and scenario: planning
does not depend on the seed) and flown by :func:`experiments.reproduce._run_seed`, the closed
loop ``lauv-reproduce`` flies. SITL (``mode = "sitl"``): a ``lauv-sim`` + ``lauv-autopilot``
process pair by :func:`sitl.mission.fly`, configured by lauv-sitl's own parser, evaluated from
the autopilot's tlog as ``lauv-sitl`` does. Each pair takes OS-chosen ports (the simulator's and
the ground-station link's ``:0``) and runs with ``--no-zenoh``, so pairs running side by side on
one machine never meet on Zenoh's 7447.

The record returned is what the store keeps (:mod:`campaign.store`): ``run_id``, ``labels``,
``seed``, ``settings`` (what was hashed), ``metrics`` (:func:`experiments.reproduce.run_metrics`
fields), ``route`` (planned length, nearest hazard), ``series`` (time, estimate error and its
posterior CRLB at ~1 Hz: the error envelopes), optionally ``track`` (true and estimated tracks,
particle snapshots thinned to :data:`TRACK_PARTICLES`, the planned waypoints: the run figures),
and where and how long it ran (``wall_s``; ``cpu_s``: this process's CPU seconds).
"""

from __future__ import annotations

import functools
import logging
import math
import os
import shutil
import socket
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from campaign.spec import CampaignRun, canonical_json, file_sha256
from experiments import reproduce
from experiments.reproduce import Scenario

log = logging.getLogger(__name__)

TRACK_PARTICLES = 500  # particles kept per snapshot in a stored track (the figures show a cloud)
ERROR_DECIMALS = 3  # mm: the series are figures, not a replay
SITL_SERIES_POINTS = 2000  # a SITL run's error series thinned to about this many estimates


class MapMismatchError(RuntimeError):
    """The map file this worker sees is not the one the campaign was expanded with."""


def _rounded(values, decimals: int = ERROR_DECIMALS) -> list:
    return [None if not math.isfinite(v) else round(float(v), decimals) for v in np.asarray(values, float).ravel()]


@functools.lru_cache(maxsize=16)
def _plan(scenario_key: str, scenario: Scenario):
    """The planned route of a scenario, once per worker process (``scenario_key``: its settings)."""
    return reproduce.plan_for(scenario)


def _check_map(run: CampaignRun) -> None:
    if run.map_sha256 is None:
        return
    path = run.scenario.map_name
    if not os.path.isfile(path):
        raise MapMismatchError(f"{socket.gethostname()}: map {path} is not there (every worker needs the map files at "
                               "the path the campaign was started with)")
    if file_sha256(path) != run.map_sha256:
        raise MapMismatchError(f"{socket.gethostname()}: map {path} differs from the campaign's (sha256)")


def execute_run(run: CampaignRun) -> dict:
    """Fly ``run``; its store record (module docstring)."""
    t0, cpu0 = time.perf_counter(), time.process_time()
    _check_map(run)
    body = _sitl_run(run) if run.mode == "sitl" else _in_process_run(run)
    return {
        "run_id": run.run_id,
        "labels": run.label_dict,
        "seed": run.seed,
        "settings": run.settings,
        **body,
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "wall_s": round(time.perf_counter() - t0, 3),
        # CPU seconds of this process (a SITL run's two child processes not included): on a
        # machine shared with other work, the run's cost without the waiting.
        "cpu_s": round(time.process_time() - cpu0, 3),
        "finished_unix_s": round(time.time(), 3),
    }


def _in_process_run(run: CampaignRun) -> dict:
    scenario = run.scenario
    route = _plan(canonical_json({k: v for k, v in run.settings.items() if k != "seed"}), scenario)
    _, _, result = reproduce._run_seed((scenario, route.waypoints_en_m, route.length_m, run.seed))
    error = np.hypot(*(result.estimate_en_m - result.truth_en_m).T)
    body = {
        "metrics": reproduce.run_metrics(scenario, result),
        "route": {"planned_length_m": float(route.length_m),
                  "min_hazard_distance_m": float(route.min_hazard_distance_m),
                  "planner": route.planner},
        "series": {"time_s": _rounded(result.time_s), "error_m": _rounded(error),
                   "crlb_sigma_m": _rounded(result.crlb_sigma_m) if result.crlb_sigma_m is not None else None},
    }
    if run.keep_track:
        rng = np.random.default_rng(0)  # which particles are kept: fixed, so records are reproducible

        def thin(p: np.ndarray) -> np.ndarray:
            return p if len(p) <= TRACK_PARTICLES else p[np.sort(rng.choice(len(p), TRACK_PARTICLES, replace=False))]

        body["track"] = {
            "truth_en_m": _rounded(result.truth_en_m),
            "estimate_en_m": _rounded(result.estimate_en_m),
            "snapshots": [(round(float(t), 3), _rounded(thin(p))) for t, p in result.snapshots],
            "waypoints_en_m": _rounded(route.waypoints_en_m),
        }
    return body


def _sitl_run(run: CampaignRun) -> dict:
    """One SITL process pair, with lauv-sitl's parser, flight and evaluation (sitl.__main__)."""
    from mission.maps import load_map
    from sitl import __main__ as sitl_cli
    from sitl.evaluation import consistency, crlb_rmse_m, evaluate, read_trajectories
    from sitl.mission import fly, route_array, simulated_world, simulator_args

    args = sitl_cli.build_parser().parse_args([*run.sitl_args, "--no-zenoh", "--no-progress", "--no-figures"])
    bathy = load_map(args.map)
    work = Path(tempfile.mkdtemp(prefix=f"lauv-campaign-{run.run_id[:12]}-"))
    try:
        config = sitl_cli.config_from_args(args, bathy, work_dir=work, zenoh=sitl_cli.zenoh_child_args(args))
        world = simulated_world(simulator_args(config, bathy), bathy)
        flight = fly(replace(config, progress=False), bathy)
        traj = read_trajectories(flight.tlog_path, bathy)
        start_s, until_s = flight.goal_time_s or 0.0, flight.arrival_time_s
        result = evaluate(traj, bathy, start_s=start_s, until_s=until_s, world=world)
        row = sitl_cli.summarise(
            run.scenario.name, bathy, flight, result, seed=run.seed, config=config,
            consistency_fraction=consistency(traj, start_s=start_s, until_s=until_s),
            crlb_m=crlb_rmse_m(traj, bathy, map_sigma_m=config.world_error_sigma_m() if world is not None else 0.0,
                               start_s=start_s, until_s=until_s, compass=config.profile.compass_sigma_deg > 0),
        )
        # The error of each streamed estimate against the truth of its frame (as evaluate has it).
        end = math.inf if until_s is None else until_s
        sel = (traj.estimate_time_s >= start_s) & (traj.estimate_time_s <= end)
        keep = np.flatnonzero(sel)[::max(1, int(sel.sum()) // SITL_SERIES_POINTS)]
        error = np.hypot(*(traj.estimate_en_m[keep] - traj.truth_at_estimate_en_m[keep]).T)
        reached = sitl_cli.not_reached_reason(row, flight) is None
        body = {
            "metrics": {
                "rmse_m": float(row["rmse_m"]), "final_error_m": float(row["final_error_m"]),
                "max_error_m": float(row["max_error_m"]), "path_length_m": float(row["path_length_m"]),
                "reached_goal": bool(reached), "grounded": bool(row["grounded"]),
                "duration_s": float(row["duration_s"]), "closest_to_goal_m": float(row["closest_to_goal_m"]),
                "consistency": float(row["consistency"]), "crlb_rmse_m": float(row["crlb_rmse_m"]),
                "go_arounds": int(row["go_arounds"]), "replans": int(row["replans"]),
                "real_time_factor": float(row["real_time_factor"]), "arrived_by": row["arrived_by"],
            },
            "route": {"planned_length_m": float(flight.planned_length_m), "planner": flight.planner},
            "series": {"time_s": _rounded(traj.estimate_time_s[keep] - start_s), "error_m": _rounded(error),
                       "crlb_sigma_m": None},
        }
        if run.keep_track:
            body["track"] = {"truth_en_m": _rounded(result.truth_en_m), "estimate_en_m": _rounded(result.estimate_en_m),
                             "snapshots": [], "waypoints_en_m": _rounded(route_array(flight))}
        return body
    except sitl_cli.UsageError as exc:
        raise ValueError(f"lauv-sitl {' '.join(run.sitl_args)}: {exc}") from None
    finally:
        shutil.rmtree(work, ignore_errors=True)
