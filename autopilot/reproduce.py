"""``lauv-reproduce``: the paper's four experiments (toy and real map, with and without
localization-aware planning), over many seeds, with figures, a table and ``results.json``.

Settings follow the paper's section 5.2 where it gives them (M = 200 particles, vehicle depth
20 m, importance resampling every 130 samples, alpha = 0.3, lambda_G = 100, lambda_c = 1 read as
a cost); the rest (sample time, speed, route, sonar range) is chosen per map and printed in the
report. Seeds run in parallel worker processes; each run is a pure function of (scenario, seed).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from autopilot.closed_loop import LoopResult, LoopSettings, run_closed_loop
from autopilot.core import AutopilotConfig, terrain_nav_filter_params
from autopilot.guidance import GuidanceParams
from autopilot.localizer import ParticleFilterParams
from autopilot.planner import PlannedRoute, PlannerParams, plan_route, plan_shortest_route
from mission import builtin_maps
from mission.maps import load_map
from sim_vehicle.sensors import ImuNoise, SonarParams

log = logging.getLogger(__name__)

PLANNERS = ("shortest", "localization-aware")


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
    filter: ParticleFilterParams = field(default_factory=terrain_nav_filter_params)
    imu: ImuNoise = field(default_factory=ImuNoise)
    planner_params: PlannerParams = field(default_factory=PlannerParams)
    description: str = ""

    def __post_init__(self) -> None:
        if self.planner not in PLANNERS:
            raise ValueError(f"planner must be one of {PLANNERS}, got {self.planner!r}")


_DENSITY_SCALE_1HZ = math.sqrt(0.02 / 1.0)


def _paper_pair(base: Scenario) -> list[Scenario]:
    return [replace(base, name=f"{base.name}-{p}", planner=p) for p in PLANNERS]


def default_scenarios() -> list[Scenario]:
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
        imu=ImuNoise(accel_sigma_m_s2=0.001 * _DENSITY_SCALE_1HZ, gyro_sigma_rad_s=0.1 * _DENSITY_SCALE_1HZ),
        filter=terrain_nav_filter_params(),  # densities: the same figures at any sample time
        time_budget_factor=2.0,
        calibration_s=60.0,
        cruise_speed_m_s=1.5,
        lookahead_m=400.0,
        acceptance_radius_m=300.0,
        goal_radius_m=1000.0,
        # Eq. 13 has no range limit; an idealised echo-sounder that reaches the floor of the strait.
        sonar_max_range_m=2000.0,
        description="paper Figs. 6-7 on a real map: matplotlib's Salish Sea topobathy, 2 km cells",
    )
    return _paper_pair(toy) + _paper_pair(salish)


def scenario_by_name() -> dict[str, Scenario]:
    return {s.name: s for s in default_scenarios()}


def plan_for(scenario: Scenario) -> PlannedRoute:
    bathy = load_map(scenario.map_name)
    fn = plan_route if scenario.planner == "localization-aware" else plan_shortest_route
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
    settings = LoopSettings(
        dt_s=scenario.dt_s,
        max_time_s=max(60.0, scenario.time_budget_factor * expected_s),
        snapshot_times_s=tuple(expected_s * f for f in (0.02, 0.33, 0.66, 0.97)),
        record_every=max(1, int(round(1.0 / scenario.dt_s))) if scenario.dt_s < 1.0 else 1,
        sonar=SonarParams(max_range_m=scenario.sonar_max_range_m),
        imu=scenario.imu,
        calibration_s=scenario.calibration_s,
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
    )
    return scenario.name, seed, result


def summarise(scenario: Scenario, route: PlannedRoute, results: list[LoopResult]) -> dict:
    # Reached: the true vehicle came within goal_radius_m of the goal (the autopilot stops on
    # its *estimate*, so the true final position also carries the estimate's error).
    reached = [(not r.grounded) and r.closest_to_goal_m <= scenario.goal_radius_m for r in results]
    rmse = np.array([r.rmse_m for r in results])
    return {
        "scenario": scenario.name,
        "map": scenario.map_name,
        "planner": scenario.planner,
        "seeds": len(results),
        "rmse_m": float(rmse.mean()),
        "rmse_std_m": float(rmse.std(ddof=1)) if len(rmse) > 1 else 0.0,
        "rmse_median_m": float(np.median(rmse)),
        "final_error_m": float(np.mean([r.final_error_m for r in results])),
        "max_error_m": float(np.mean([r.max_error_m for r in results])),
        "path_length_m": float(np.mean([r.path_length_m for r in results])),
        "planned_length_m": float(route.length_m),
        "reached_goal": float(np.mean(reached)),
        "grounded": float(np.mean([r.grounded for r in results])),
        "duration_s": float(np.mean([r.duration_s for r in results])),
        "localised_fraction": float(np.mean([r.localised.mean() for r in results])),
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
            "goal_radius_m": scenario.goal_radius_m,
            "sonar_max_range_m": scenario.sonar_max_range_m,
            "start_en_m": list(scenario.start_en_m),
            "goal_en_m": list(scenario.goal_en_m),
        },
    }


def run(
    scenarios: list[Scenario], seeds: int, out_dir: Path, *, workers: int, figures: bool, progress: bool
) -> list[dict]:
    from tqdm import tqdm

    out_dir.mkdir(parents=True, exist_ok=True)
    routes = {s.name: plan_for(s) for s in scenarios}
    jobs = [(s, routes[s.name].waypoints_en_m, routes[s.name].length_m, seed) for s in scenarios for seed in range(seeds)]
    by_scenario: dict[str, dict[int, LoopResult]] = {s.name: {} for s in scenarios}
    t0 = time.perf_counter()
    bar = tqdm(total=len(jobs), desc="runs", unit="run", disable=not progress, file=sys.stderr)
    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for name, seed, res in pool.map(_run_seed, jobs, chunksize=1):
                by_scenario[name][seed] = res
                bar.update()
    else:
        for job in jobs:
            name, seed, res = _run_seed(job)
            by_scenario[name][seed] = res
            bar.update()
    bar.close()
    wall_s = time.perf_counter() - t0
    rows = []
    for s in scenarios:
        results = [by_scenario[s.name][k] for k in sorted(by_scenario[s.name])]
        rows.append(summarise(s, routes[s.name], results))
    (out_dir / "results.json").write_text(json.dumps(rows, indent=2) + "\n")
    table = markdown_table(rows)
    (out_dir / "results.md").write_text(
        "# Paper reproduction\n\n" + table + f"\n\n{len(jobs)} runs in {wall_s:.1f} s wall time with {workers} worker(s).\n"
    )
    if figures:
        from autopilot import report

        report.write_figures(out_dir, scenarios, routes, by_scenario)
    print(table)
    print(f"\n{len(jobs)} runs in {wall_s:.1f} s wall time; results in {out_dir}")
    return rows


def markdown_table(rows: list[dict]) -> str:
    head = (
        "| scenario | planner | seeds | rmse_m (mean ± sd) | rmse_m median | final_error_m | max_error_m | path_length_m | reached_goal | grounded |\n"
        "|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        lines.append(
            f"| {r['scenario']} | {r['planner']} | {r['seeds']} | {r['rmse_m']:.2f} ± {r['rmse_std_m']:.2f} | {r['rmse_median_m']:.2f} | "
            f"{r['final_error_m']:.2f} | {r['max_error_m']:.2f} | {r['path_length_m']:.1f} | "
            f"{r['reached_goal']:.2f} | {r['grounded']:.2f} |"
        )
    return "\n".join(lines)


def cli(argv: list[str] | None = None) -> int:
    names = list(scenario_by_name())
    ap = argparse.ArgumentParser(prog="lauv-reproduce", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out/reproduce"), help="output directory (default out/reproduce)")
    ap.add_argument("--seeds", type=int, default=20, help="seeds per scenario (default 20)")
    ap.add_argument("--scenario", action="append", choices=names, help="scenario to run (repeatable; default all)")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="worker processes")
    ap.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error("--seeds must be >= 1")
    if args.workers < 1:
        ap.error("--workers must be >= 1")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    table = scenario_by_name()
    scenarios = [table[n] for n in (args.scenario or names)]
    run(scenarios, args.seeds, args.out, workers=args.workers, figures=not args.no_figures, progress=not args.no_progress)
    return 0


if __name__ == "__main__":
    raise SystemExit(cli())
