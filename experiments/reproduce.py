"""``lauv-reproduce``: the paper's experiments (toy and real map, with and without
localization-aware planning), over many seeds, with figures, a table and ``results.json``.

Scenarios: ``toy-*`` (paper Figs. 3-4), ``harbour-*`` (the paper's real-map experiment on the
Leixoes harbour survey ``apdl-large.npz``, given with ``--harbour-map``: the shortest route,
the localization-aware route and the same autopilot without its sonar, i.e. dead reckoning on
the IMU and compass) and ``salish-sea-*`` (open sea, the built-in coarse grid).

Settings follow the paper's section 5.2 where it gives them (M = 200 particles on the toy,
importance resampling every 130 samples, alpha = 0.3, lambda_G = 100, lambda_c = 1 read as a
cost); the rest (sample time, speed, calibration, noise scaling, the filter) comes from the
map's flight profile (:mod:`mission.flight_profile`), the same one ``lauv-sitl`` flies. The
simulated seafloor is the map plus the profile's survey error (``sim_vehicle.world``: 0.3 m on
the harbour, none on the toy), seeded like ``lauv-sim``'s, and never shown to the autopilot.
Each row carries ``consistency`` (the fraction of estimates whose true error lies inside the
reported 95 % ellipse) and ``crlb_rmse_m`` (the posterior Cramer-Rao bound along the flown
track: the physical limit next to ``rmse_m``). Each run is a pure function of (scenario, seed).

The runs go through the campaign machinery (:mod:`campaign`): the scenarios are the built-in
spec ``campaign/specs/paper.toml`` (``lauv-campaign paper`` runs the same runs), this program's
options become its ``[fixed]`` settings, the runs execute on an embedded Dask cluster of
``--workers`` processes (1: in this process) and land in ``OUT/runs.jsonl``, so an interrupted
reproduction resumes, and the table is made from the stored runs.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from experiments.closed_loop import LoopResult, LoopSettings, run_closed_loop
from autopilot.core import AutopilotConfig, filter_params_for, planner_params_for, terrain_nav_filter_params
from autopilot.crlb import CrlbParams, posterior_crlb
from autopilot.guidance import GuidanceParams
from autopilot.localizer import ParticleFilterParams
from autopilot.planner import PAYOFFS, PlannedRoute, PlannerParams, plan_route, plan_shortest_route
from mission import builtin_maps
from mission.bathymetry import MapError
from mission.cli_types import non_negative, plain_help, positive
from mission.flight_profile import PROFILES, profile_for
from mission.maps import load_map
from sim_vehicle.lockstep import seed_streams
from sim_vehicle.sensors import CompassParams, ImuNoise, SonarParams, table1_imu
from sim_vehicle.world import WorldParams, compass_deviation_rad, load_world, make_world

log = logging.getLogger(__name__)

PLANNERS = ("shortest", "localization-aware", "dead-reckoning")
# Where the harbour survey is looked for by default (the maps are not the project's to ship).
DEFAULT_HARBOUR_MAP = Path("..") / "shared" / "maps" / "apdl-large.npz"
# The paper's real-map pair on apdl-large: cells (90, 110) -> (250, 25) of its east/north axes.
HARBOUR_START_EN_M = (-1646.0, 1081.0)
HARBOUR_GOAL_EN_M = (-46.0, 231.0)
# Through the harbour entrance on apdl-large, past the breakwater's tip into the inner basin:
# the route where a planner that knows hazards only by depth skims the shore (5 m from it).
CHANNEL_START_EN_M = (-1000.0, 1100.0)
CHANNEL_GOAL_EN_M = (-600.0, 2400.0)
# A run's flight-time limit is at least this (short routes still get time to turn and settle).
MIN_TIME_BUDGET_S = 60.0
# Particle snapshots kept for the run figures, as fractions of the planned route's flight time.
SNAPSHOT_FRACTIONS = (0.02, 0.33, 0.66, 0.97)


@dataclass(frozen=True, kw_only=True)
class Scenario:
    name: str
    map_name: str
    planner: str
    start_en_m: tuple[float, float]
    goal_en_m: tuple[float, float]
    start_theta_rad: float = 0.0
    vehicle_depth_m: float = 20.0
    dt_s: float = 0.1
    cruise_speed_m_s: float = 1.0
    lookahead_m: float = 6.0
    acceptance_radius_m: float = 2.0
    goal_radius_m: float = 3.0  # the truth must come this close to the goal to count as reached
    sonar_max_range_m: float = 200.0
    calibration_s: float = 20.0  # IMU bias alignment at rest before the run (both planners)
    time_budget_factor: float = 3.0  # max flight time = factor * planned length / speed
    # The simulated seafloor: the map plus a smooth error field (sim_vehicle.world); 0 = the map.
    world_error_m: float = 0.0
    world_error_length_m: float | None = None  # None: two map cells
    world_file: str | None = None  # another grid as the truth (sim_vehicle.world.load_world)
    compass: bool = False  # the autopilot fuses a compass (filter.compass_sigma_rad > 0)
    compass_bias_sigma_deg: float = 0.0  # the simulated compass's deviation: N(0, this) per seed
    filter: ParticleFilterParams = field(default_factory=terrain_nav_filter_params)
    imu: ImuNoise = field(default_factory=ImuNoise)
    planner_params: PlannerParams = field(default_factory=PlannerParams)
    description: str = ""

    def __post_init__(self) -> None:
        if self.planner not in PLANNERS:
            raise ValueError(f"planner must be one of {PLANNERS}, got {self.planner!r}")



def _paper_pair(base: Scenario) -> list[Scenario]:
    return [replace(base, name=f"{base.name}-{p}", planner=p) for p in PLANNERS[:2]]


def profile_scenario(map_spec: str, *, name: str, planner: str, start_en_m: tuple[float, float],
                     goal_en_m: tuple[float, float], start_theta_rad: float | None = None,
                     vehicle_depth_m: float = Scenario.__dataclass_fields__["vehicle_depth_m"].default,
                     description: str = "") -> Scenario:
    """A run on any map from its flight profile (:mod:`mission.flight_profile`), as ``lauv-sitl``
    flies it: sample time, speed, guidance, calibration, the world's error, Table 1's IMU at that
    sample time, the profile's filter and planner. ``start_theta_rad`` None: towards the goal."""
    bathy = load_map(map_spec)
    profile = profile_for(bathy)
    filt = filter_params_for(profile, bathy)
    if start_theta_rad is None:
        start_theta_rad = math.atan2(goal_en_m[1] - start_en_m[1], goal_en_m[0] - start_en_m[0])
    return Scenario(
        name=name,
        map_name=str(map_spec),
        planner=planner,
        start_en_m=(float(start_en_m[0]), float(start_en_m[1])),
        goal_en_m=(float(goal_en_m[0]), float(goal_en_m[1])),
        start_theta_rad=start_theta_rad,
        vehicle_depth_m=vehicle_depth_m,
        dt_s=profile.dt_s,
        cruise_speed_m_s=profile.cruise_speed_m_s,
        lookahead_m=profile.lookahead_m,
        acceptance_radius_m=profile.acceptance_radius_m,
        goal_radius_m=profile.goal_radius_m,
        sonar_max_range_m=profile.sonar_max_range_m,
        calibration_s=profile.calibration_s,
        time_budget_factor=profile.time_budget_factor,
        world_error_m=profile.world_error_m,
        world_error_length_m=profile.world_error_length_m(bathy),
        compass=profile.compass_sigma_deg > 0,
        compass_bias_sigma_deg=profile.world_compass_bias_deg,
        imu=table1_imu(profile.dt_s),
        filter=filt,
        planner_params=planner_params_for(profile, filt),
        description=description,
    )


def harbour_scenarios(map_path: Path) -> list[Scenario]:
    """The paper's real-map experiment on the harbour survey, from its flight profile."""
    profile = profile_for(load_map(map_path))
    base = profile_scenario(
        str(map_path), name="harbour", planner="shortest", start_en_m=HARBOUR_START_EN_M, goal_en_m=HARBOUR_GOAL_EN_M,
        vehicle_depth_m=2.0,
        description=f"paper Figs. 6-7 on the Leixoes harbour survey {map_path.name}: depth 2 m, world error {profile.world_error_m} m",
    )
    scenarios = [replace(base, name=f"harbour-{p}", planner=p) for p in PLANNERS]
    # The paper's sensors only: dead reckoning on the IMU alone (no compass, no sonar), the
    # baseline the paper's filter is measured against.
    imu_only = replace(base.filter, compass_sigma_rad=0.0, compass_bias_sigma_rad=0.0)
    scenarios.append(replace(base, name="harbour-dead-reckoning-imu-only", planner="dead-reckoning",
                             compass=False, filter=imu_only))
    channel = replace(
        base, start_en_m=CHANNEL_START_EN_M, goal_en_m=CHANNEL_GOAL_EN_M,
        start_theta_rad=math.pi / 2,  # north, up the outer harbour towards the entrance
        description=f"through the harbour entrance of {map_path.name} into the inner basin: depth 2 m, "
                    f"world error {profile.world_error_m} m",
    )
    scenarios += [replace(channel, name=f"harbour-channel-{p}", planner=p) for p in PLANNERS[:2]]
    return scenarios


def default_scenarios(harbour_map: Path | None = DEFAULT_HARBOUR_MAP) -> list[Scenario]:
    """Toy and Salish Sea always; the harbour rows when ``harbour_map`` exists."""
    toy = Scenario(
        name="toy",
        map_name="toy",
        planner="shortest",
        start_en_m=builtin_maps.TOY_START_EN_M,
        goal_en_m=builtin_maps.TOY_GOAL_EN_M,
        start_theta_rad=0.0,
        dt_s=0.02,
        cruise_speed_m_s=1.5,
        lookahead_m=5.0,
        acceptance_radius_m=1.0,
        goal_radius_m=3.0,
        planner_params=planner_params_for(PROFILES["toy"], terrain_nav_filter_params()),
        description="paper Figs. 3-4: toy map, (15, 15) -> (60, 25), 1 m cells",
    )
    salish = Scenario(
        name="salish-sea",
        map_name="salish-sea",
        planner="shortest",
        start_en_m=builtin_maps.SALISH_START_EN_M,
        goal_en_m=builtin_maps.SALISH_GOAL_EN_M,
        start_theta_rad=math.pi,  # pointing west, towards the goal
        # 1 Hz over a ~4 h route keeps the run short. Table 1's sigmas are read as per-sample
        # values at the toy runs' 50 Hz; the same noise density sampled at 1 Hz has sigmas
        # smaller by sqrt(0.02 / 1) = 0.14 (an IMU averages its internal samples), for the
        # sensors and for the filter's process noise alike. Biases do not scale.
        dt_s=1.0,
        imu=table1_imu(1.0),
        filter=terrain_nav_filter_params(),  # densities: the same figures at any sample time
        time_budget_factor=2.0,
        calibration_s=60.0,
        cruise_speed_m_s=1.5,
        lookahead_m=400.0,
        acceptance_radius_m=300.0,
        goal_radius_m=1000.0,
        # Eq. 13 has no range limit; an idealised echo-sounder that reaches the floor of the strait.
        sonar_max_range_m=2000.0,
        planner_params=planner_params_for(PROFILES["regional"], terrain_nav_filter_params()),
        description="paper Figs. 6-7 on a real map: matplotlib's Salish Sea topobathy, 2 km cells",
    )
    harbour: list[Scenario] = []
    if harbour_map is not None and Path(harbour_map).is_file():
        harbour = harbour_scenarios(Path(harbour_map))
    return _paper_pair(toy) + harbour + _paper_pair(salish)


def scenario_by_name(harbour_map: Path | None = DEFAULT_HARBOUR_MAP) -> dict[str, Scenario]:
    return {s.name: s for s in default_scenarios(harbour_map)}


SCENARIO_NAMES = (
    "toy-shortest", "toy-localization-aware",
    "harbour-shortest", "harbour-localization-aware", "harbour-dead-reckoning", "harbour-dead-reckoning-imu-only",
    "harbour-channel-shortest", "harbour-channel-localization-aware",
    "salish-sea-shortest", "salish-sea-localization-aware",
)


def plan_for(scenario: Scenario) -> PlannedRoute:
    bathy = load_map(scenario.map_name)
    fn = plan_route if scenario.planner == "localization-aware" else plan_shortest_route  # DR: shortest
    return fn(
        bathy,
        scenario.start_en_m,
        scenario.goal_en_m,
        vehicle_depth_m=scenario.vehicle_depth_m,
        params=scenario.planner_params,
    )


def _run_seed(args: tuple[Scenario, np.ndarray, float, int]) -> tuple[str, int, LoopResult]:
    scenario, waypoints, route_length_m, seed = args
    bathy = load_map(scenario.map_name)
    expected_s = route_length_m / scenario.cruise_speed_m_s
    decimate = max(1, int(round(1.0 / scenario.dt_s)))  # ~1 Hz kept for the figures
    # Dead reckoning: the same autopilot whose sonar never returns (it predicts only).
    sonar = SonarParams(max_range_m=scenario.sonar_max_range_m,
                        dropout_probability=1.0 if scenario.planner == "dead-reckoning" else 0.0)
    settings = LoopSettings(
        dt_s=scenario.dt_s,
        max_time_s=max(MIN_TIME_BUDGET_S, scenario.time_budget_factor * expected_s),
        snapshot_times_s=tuple(expected_s * f for f in SNAPSHOT_FRACTIONS),
        record_every=1,  # every sample for the bound; decimated below
        sonar=sonar,
        imu=scenario.imu,
        calibration_s=scenario.calibration_s,
        # The simulated compass's deviation for this seed, drawn as lauv-sitl draws it.
        compass=CompassParams(bias_rad=compass_deviation_rad(scenario.compass_bias_sigma_deg, seed)),
    )
    world = None
    if scenario.world_file is not None:
        world = load_world(scenario.world_file, bathy)
    elif scenario.world_error_m > 0:
        # Seeded as lauv-sim seeds its world (sim_vehicle.lockstep.seed_streams), so that the
        # same seed flies over the same seafloor in-process and in SITL.
        world = make_world(
            bathy,
            WorldParams(error_sigma_m=scenario.world_error_m, error_length_m=scenario.world_error_length_m),
            np.random.default_rng(seed_streams(seed).world),
        )
    config = AutopilotConfig(
        filter=scenario.filter,
        guidance=GuidanceParams(
            cruise_speed_m_s=scenario.cruise_speed_m_s,
            lookahead_m=scenario.lookahead_m,
            acceptance_radius_m=scenario.acceptance_radius_m,
        ),
        vehicle_depth_m=scenario.vehicle_depth_m,
    )
    result = run_closed_loop(
        bathy,
        waypoints,
        start_theta_rad=scenario.start_theta_rad,
        config=config,
        settings=settings,
        seed=seed,
        world=world,
    )
    crlb = posterior_crlb(
        result.time_s, result.truth_en_m[:, 0], result.truth_en_m[:, 1], result.heading_truth_rad,
        result.speed_truth_uv_m_s[:, 0], result.speed_truth_uv_m_s[:, 1], bathy,
        crlb_params(scenario), sonar_valid=result.sonar_valid,
    )
    keep = np.zeros(len(result.time_s), bool)
    keep[::decimate] = True
    keep[-1] = True
    result = replace(
        result,
        time_s=result.time_s[keep], truth_en_m=result.truth_en_m[keep], estimate_en_m=result.estimate_en_m[keep],
        spread_m=result.spread_m[keep], covariance_en_m2=result.covariance_en_m2[keep], localised=result.localised[keep],
        heading_truth_rad=result.heading_truth_rad[keep], speed_truth_uv_m_s=result.speed_truth_uv_m_s[keep],
        sonar_valid=result.sonar_valid[keep], crlb_sigma_m=crlb.position_sigma_m[keep], crlb_rmse_m=crlb.rmse_m,
    )
    return scenario.name, seed, result


def crlb_params(scenario: Scenario) -> CrlbParams:
    """The bound's noise: the SIMULATOR's (the truth's), as densities, from an exactly known
    start (the reproduction initialises the filter at the true start pose, so the initial error
    is 0 whatever spread the filter assumes; a 1 m prior here put the toy's bound above the
    filter's error).

    Map error enters as white (sonar^2 + world^2 per ping): an optimistic bound when the real
    error is correlated along the track, which it is -- a lower bound still.
    """
    dt = scenario.dt_s
    return CrlbParams(
        accel_density_m_s2_rthz=scenario.imu.accel_sigma_m_s2 * math.sqrt(dt),
        gyro_density_rad_s_rthz=scenario.imu.gyro_sigma_rad_s * math.sqrt(dt),
        sonar_sigma_m=SonarParams().sigma_m,
        map_sigma_m=scenario.world_error_m,
        compass_sigma_rad=CompassParams().sigma_rad if scenario.compass else 0.0,
        init_sigma_east_m=0.0,
        init_sigma_north_m=0.0,
        init_sigma_theta_rad=0.0,
        init_sigma_u_m_s=0.0,
        init_sigma_v_m_s=0.0,
    )


def run_metrics(scenario: Scenario, result: LoopResult) -> dict:
    """One run's figures of merit (what a campaign stores per run and :func:`summarise` pools)."""
    # Reached: the true vehicle came within goal_radius_m of the goal (the autopilot stops on
    # its *estimate*, so the true final position also carries the estimate's error).
    reached = (not result.grounded) and result.closest_to_goal_m <= scenario.goal_radius_m
    return {
        "rmse_m": float(result.rmse_m),
        "final_error_m": float(result.final_error_m),
        "max_error_m": float(result.max_error_m),
        "path_length_m": float(result.path_length_m),
        "reached_goal": bool(reached),
        "grounded": bool(result.grounded),
        "duration_s": float(result.duration_s),
        "closest_to_goal_m": float(result.closest_to_goal_m),
        "localised_fraction": float(np.mean(result.localised)),
        "consistency": float(result.consistency),
        "crlb_rmse_m": float(result.crlb_rmse_m),
        "go_arounds": int(result.go_arounds),
        "arrival_missed": bool(result.arrival_missed),
    }


def summarise(scenario: Scenario, route: dict, runs: list[dict]) -> dict:
    """One results.json row from the runs' :func:`run_metrics` and the planned route's
    ``planned_length_m`` and ``min_hazard_distance_m``."""
    rmse = np.array([r["rmse_m"] for r in runs])

    def mean(key: str) -> float:
        return float(np.mean([r[key] for r in runs]))

    return {
        "scenario": scenario.name,
        "map": scenario.map_name,
        "planner": scenario.planner,
        "seeds": len(runs),
        "rmse_m": float(rmse.mean()),
        "rmse_std_m": float(rmse.std(ddof=1)) if len(rmse) > 1 else 0.0,
        "rmse_median_m": float(np.median(rmse)),
        "final_error_m": mean("final_error_m"),
        "max_error_m": mean("max_error_m"),
        "path_length_m": mean("path_length_m"),
        "planned_length_m": float(route["planned_length_m"]),
        "reached_goal": mean("reached_goal"),
        "grounded": mean("grounded"),
        "duration_s": mean("duration_s"),
        "localised_fraction": mean("localised_fraction"),
        "consistency": mean("consistency"),
        "consistency_min": float(np.min([r["consistency"] for r in runs])),
        "crlb_rmse_m": mean("crlb_rmse_m"),
        "crlb_rmse_median_m": float(np.median([r["crlb_rmse_m"] for r in runs])),
        "final_error_median_m": float(np.median([r["final_error_m"] for r in runs])),
        "world_error_m": scenario.world_error_m,
        "settings": {
            "n_particles": scenario.filter.n_particles,
            "resample_period": scenario.filter.resample_period,
            "vehicle_depth_m": scenario.vehicle_depth_m,
            "dt_s": scenario.dt_s,
            "cruise_speed_m_s": scenario.cruise_speed_m_s,
            "alpha": scenario.planner_params.alpha,
            "lambda_goal": scenario.planner_params.lambda_goal,
            "lambda_cost": scenario.planner_params.lambda_cost,
            "gamma": scenario.planner_params.gamma,
            "payoff": scenario.planner_params.payoff,
            "terrain_quantile": scenario.planner_params.terrain_quantile,
            "information_sigma_m": scenario.planner_params.information_sigma_m,
            "hazard_margin_m": scenario.planner_params.hazard_margin_m,
            "min_hazard_distance_m": route["min_hazard_distance_m"],
            "goal_radius_m": scenario.goal_radius_m,
            "sonar_max_range_m": scenario.sonar_max_range_m,
            "start_en_m": list(scenario.start_en_m),
            "goal_en_m": list(scenario.goal_en_m),
        },
    }


@dataclass(frozen=True)
class _StoredRoute:
    """What experiments.report draws of a planned route, from a stored run."""

    waypoints_en_m: np.ndarray
    planner: str


@dataclass(frozen=True)
class _StoredRun:
    """What experiments.report draws of a run, rebuilt from its store record (its ``track``)."""

    time_s: np.ndarray
    truth_en_m: np.ndarray
    estimate_en_m: np.ndarray
    crlb_sigma_m: np.ndarray | None
    snapshots: list
    rmse_m: float
    final_error_m: float


def _stored_run(record: dict) -> _StoredRun:
    series, track = record["series"], record["track"]

    def arr(values, cols=None):
        a = np.array([np.nan if v is None else v for v in values], float)
        return a.reshape(-1, cols) if cols else a

    return _StoredRun(
        time_s=arr(series["time_s"]), truth_en_m=arr(track["truth_en_m"], 2), estimate_en_m=arr(track["estimate_en_m"], 2),
        crlb_sigma_m=arr(series["crlb_sigma_m"]) if series.get("crlb_sigma_m") is not None else None,
        snapshots=[(t, arr(p, 2)) for t, p in track["snapshots"]],
        rmse_m=record["metrics"]["rmse_m"], final_error_m=record["metrics"]["final_error_m"],
    )


STORE_NAME = "runs.jsonl"  # in the output directory: a re-run resumes from it (campaign.store)


def run(
    scenarios: list[Scenario], seeds: int, out_dir: Path, *, workers: int, figures: bool, progress: bool
) -> list[dict]:
    """``seeds`` seeds of each scenario through the campaign machinery (campaign.runner: an
    embedded Dask cluster of ``workers`` processes, 1 = this process); the results rows."""
    from campaign.spec import scenario_runs

    runs = [r for sc in scenarios for r in scenario_runs(sc, range(seeds), keep_track=True)]
    return run_campaign_report(scenarios, runs, out_dir, workers=workers, figures=figures, progress=progress)


def run_campaign_report(scenarios: list[Scenario], runs: list, out_dir: Path, *, workers: int, figures: bool,
                        progress: bool) -> list[dict]:
    """The campaign runs (campaign.spec.CampaignRun, labelled by scenario name), the ones not in
    OUT/runs.jsonl computed; then results.json, results.md and the figures, a row per scenario."""
    from campaign.runner import run_campaign
    from campaign.store import RunStore

    out_dir.mkdir(parents=True, exist_ok=True)
    with RunStore(out_dir / STORE_NAME) as store:
        outcome = run_campaign(runs, store, workers=workers, progress=progress)
        records = dict(store.records)
    if outcome.failed:
        raise RuntimeError(f"{len(outcome.failed)} run(s) failed, the first: {outcome.failed[0][1]}")
    rows, by_scenario, routes = [], {}, {}
    for sc in scenarios:
        mine = sorted((r for r in runs if r.label_dict["route"] == sc.name), key=lambda r: r.seed)
        stored = [records[r.run_id] for r in mine]
        # The run's own scenario (with the campaign's settings), under the map name it was given.
        flown = replace(mine[0].scenario, map_name=sc.map_name)
        rows.append(summarise(flown, stored[0]["route"], [rec["metrics"] for rec in stored]))
        if all("track" in rec for rec in stored):
            by_scenario[sc.name] = {r.seed: _stored_run(rec) for r, rec in zip(mine, stored)}
            routes[sc.name] = _StoredRoute(np.array(stored[0]["track"]["waypoints_en_m"], float).reshape(-1, 2),
                                           stored[0]["route"]["planner"])
    (out_dir / "results.json").write_text(json.dumps(rows, indent=2) + "\n")
    table = markdown_table(rows)
    how = (f"{outcome.computed} runs in {outcome.wall_s:.1f} s wall time with {outcome.workers} worker(s)"
           + (f"; {outcome.already} more were in {STORE_NAME}" if outcome.already else ""))
    (out_dir / "results.md").write_text("# Paper reproduction\n\n" + table + f"\n\n{how}.\n")
    if figures:
        from experiments import report

        drawn = [sc for sc in scenarios if sc.name in by_scenario]
        if len(drawn) < len(scenarios):
            log.info("no figures for %s: stored without tracks", ", ".join(s.name for s in scenarios if s not in drawn))
        report.write_figures(out_dir, drawn, routes, by_scenario)
    print(table)
    print(f"\n{how}; results in {out_dir}")
    return rows


def _pm(mean: float, sd: float, seeds: int) -> str:
    """mean ± sd, or the mean alone for one seed (a spread of one run is not 0)."""
    return f"{mean:.2f} ± {sd:.2f}" if seeds > 1 else f"{mean:.2f}"


def _mean_min(mean: float, low: float, seeds: int) -> str:
    """mean / min, or the value alone for one seed."""
    return f"{mean:.2f} / {low:.2f}" if seeds > 1 else f"{mean:.2f}"


def markdown_table(rows: list[dict]) -> str:
    """The results table; with one seed per row, its columns hold the values alone (no ± sd)."""
    several = any(r["seeds"] > 1 for r in rows)
    rmse_head = "rmse_m (mean ± sd)" if several else "rmse_m"
    cons_head = "consistency (mean / min)" if several else "consistency"
    head = (
        f"| scenario | planner | seeds | {rmse_head} | rmse_m median | crlb_rmse_m | {cons_head} "
        "| final_error_m median | path_length_m | reached_goal | grounded |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        cons = r.get("consistency", math.nan)
        lines.append(
            f"| {r['scenario']} | {r['planner']} | {r['seeds']} | {_pm(r['rmse_m'], r['rmse_std_m'], r['seeds'])} | "
            f"{r['rmse_median_m']:.2f} | {r.get('crlb_rmse_m', math.nan):.2f} | "
            f"{_mean_min(cons, r.get('consistency_min', cons), r['seeds'])} | "
            f"{r.get('final_error_median_m', r['final_error_m']):.2f} | "
            f"{r['path_length_m']:.1f} | {r['reached_goal']:.2f} | {r['grounded']:.2f} |"
        )
    return "\n".join(lines)


def cli(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="lauv-reproduce", description=plain_help(__doc__))
    ap.add_argument("--out", type=Path, default=Path("out/reproduce"), help="output directory (default out/reproduce)")
    ap.add_argument("--seeds", type=int, default=20, help="seeds per scenario (default 20)")
    ap.add_argument("--scenario", action="append", choices=SCENARIO_NAMES, help="scenario to run (repeatable; default all)")
    ap.add_argument("--harbour-map", type=Path, default=DEFAULT_HARBOUR_MAP, metavar="FILE",
                    help=f"the Leixoes survey apdl-large.npz for the harbour-* scenarios (default {DEFAULT_HARBOUR_MAP}; "
                         "skipped when absent)")
    world = ap.add_mutually_exclusive_group()
    world.add_argument("--world-error-m", type=non_negative, metavar="SIGMA",
                       help="the simulated seafloor: the map plus a smooth error field of this sigma, for every scenario "
                            "(default: the map's flight profile: 0.3 m on the harbour, 0 on the toy and the Salish Sea)")
    world.add_argument("--world", metavar="FILE", help="another grid as the simulated seafloor (every scenario's map must overlap it)")
    ap.add_argument("--world-error-length-m", type=positive, metavar="L", help="correlation length of the error field (default two cells)")
    ap.add_argument("--payoff", choices=PAYOFFS, help="the planner's terrain payoff for every scenario (default: the "
                    "map's flight profile's: the paper's threshold on the toy, information on the harbour)")
    ap.add_argument("--terrain-quantile", type=positive, metavar="Q",
                    help="the threshold payoff's slope normalisation quantile, 0 < Q <= 1 (default: the profile's)")
    ap.add_argument("--hazard-margin-m", type=non_negative, metavar="M",
                    help="the planners' hard distance to hazards (default: the profile's, 10 m on the harbour)")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                    help="worker processes of the embedded Dask cluster (1: in this process)")
    ap.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error("--seeds must be >= 1")
    if args.workers < 1:
        ap.error("--workers must be >= 1")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from campaign.runner import quiet_dask_logs

    quiet_dask_logs()
    try:
        table = scenario_by_name(args.harbour_map)
    except (MapError, OSError) as exc:
        ap.error(f"--harbour-map: {exc}")
    if not args.harbour_map.is_file():
        print(f"lauv-reproduce: harbour scenarios skipped: no map at {args.harbour_map} (give --harbour-map FILE)",
              file=sys.stderr)
    wanted = args.scenario or [n for n in SCENARIO_NAMES if n in table]
    missing = [n for n in wanted if n not in table]
    if missing:
        print(f"lauv-reproduce: {', '.join(missing)} skipped: no harbour map at {args.harbour_map}", file=sys.stderr)
    wanted = [n for n in wanted if n in table]
    fixed: dict[str, object] = {}
    if args.world is not None:
        if args.world_error_length_m is not None:
            ap.error("--world-error-length-m applies to --world-error-m, not to --world")
        try:
            for n in wanted:
                load_world(args.world, load_map(table[n].map_name))  # refuse a non-overlapping world now
        except (MapError, OSError) as exc:
            ap.error(f"--world: {exc}")
        fixed.update(world_file=args.world, world_error_m=0.0)
    if args.world_error_m is not None:
        fixed["world_error_m"] = args.world_error_m
    if args.world_error_length_m is not None:
        fixed["world_error_length_m"] = args.world_error_length_m
    for key in ("payoff", "terrain_quantile", "hazard_margin_m"):
        if getattr(args, key) is not None:
            fixed[f"planner_params.{key}"] = getattr(args, key)
    if not wanted:
        return 0
    spec = paper_spec(wanted, args.seeds, fixed, harbour_map=args.harbour_map)
    if isinstance(spec, str):
        ap.error(spec)
    run_campaign_report([table[n] for n in wanted], list(spec.runs), args.out, workers=args.workers, figures=not args.no_figures,
                        progress=not args.no_progress)
    return 0


def paper_spec(routes: list[str], seeds: int, fixed: dict, *, harbour_map: Path):
    """The built-in campaign spec campaign/specs/paper.toml for these scenarios, seeds and
    settings (campaign.spec.CampaignSpec), or the reason it cannot be expanded (a str)."""
    import tomllib

    from campaign.spec import SpecError, builtin_spec, expand

    data = tomllib.loads(builtin_spec("paper").read_text())
    data["axes"].update(routes=routes, seeds={"start": 0, "count": seeds})
    data["fixed"] = dict(fixed)
    try:
        return expand(data, base_dir=Path.cwd(), harbour_map=harbour_map, source=builtin_spec("paper"))
    except SpecError as exc:
        return str(exc)


if __name__ == "__main__":
    raise SystemExit(cli())
