"""The in-process closed loop and the autopilot core: calibration, determinism, the paper's effect."""

import dataclasses
import json
import math

import numpy as np
import pytest

from experiments import reproduce
from experiments.closed_loop import LoopSettings, run_closed_loop
from autopilot.core import AutopilotConfig, AutopilotCore, ImuCalibration, terrain_nav_filter_params
from mission.maps import load_map
from mission.vehicle_interface import ActuatorCommand, SensorSample
from sim_vehicle.dynamics import LauvState
from sim_vehicle.sensors import ImuNoise
from sim_vehicle.vehicle import SimulatedLauv


def test_rest_calibration_recovers_the_table1_biases_within_four_standard_errors():
    bathy = load_map("toy")
    st = LauvState(east_m=15.0, north_m=15.0, theta_rad=0.0, u_m_s=0.0, v_m_s=0.0, r_rad_s=0.0, depth_m=20.0)
    sim = SimulatedLauv(bathy, initial_state=st, rng=np.random.default_rng(3), imu=ImuNoise(extra_gyro_bias_rad_s=0.02))
    cal = ImuCalibration()
    rest = ActuatorCommand(thrust_n=0.0, yaw_torque_n_m=0.0, depth_cmd_m=20.0)
    for _ in range(2000):
        cal.add(sim.step(rest, 0.02))
    bu, bv, bg = cal.biases()
    su, sv, sg = cal.standard_errors()
    assert abs(bu - 0.01) < 4 * su and abs(bv - 0.01) < 4 * sv
    assert abs(bg - 0.03) < 4 * sg
    assert sg == pytest.approx(0.1 / math.sqrt(2000), rel=0.1)


def test_calibration_ignores_non_finite_samples_and_needs_two_samples():
    cal = ImuCalibration()
    cal.add(SensorSample(time_s=0.0, accel_u_m_s2=math.nan, accel_v_m_s2=0.0, gyro_r_rad_s=0.0, depth_m=20.0))
    assert cal.n_samples == 0
    core = AutopilotCore(AutopilotConfig(), load_map("toy"), np.random.default_rng(0))
    core.initialise(east_m=15.0, north_m=15.0, theta_rad=0.0)
    with pytest.raises(ValueError, match="at least two samples"):
        core.apply_calibration(cal, east_m=15.0, north_m=15.0, theta_rad=0.0)


def test_core_needs_initialise_before_use():
    core = AutopilotCore(AutopilotConfig(), load_map("toy"), np.random.default_rng(0))
    with pytest.raises(RuntimeError, match="initialise"):
        core.estimate()


def test_invalid_config_rejected():
    with pytest.raises(ValueError, match="vehicle_depth_m"):
        AutopilotConfig(vehicle_depth_m=-1.0)
    with pytest.raises(ValueError, match="dt_s"):
        LoopSettings(dt_s=0.0)


def _toy_run(seed, **settings):
    bathy = load_map("toy")
    sc = reproduce.scenario_by_name()["toy-localization-aware"]
    route = reproduce.plan_for(sc)
    config = AutopilotConfig(filter=terrain_nav_filter_params())
    loop = LoopSettings(dt_s=0.02, max_time_s=120.0, calibration_s=20.0, **settings)
    return route, run_closed_loop(bathy, route.waypoints_en_m, start_theta_rad=0.0, config=config, settings=loop, seed=seed)


def test_same_seed_gives_the_same_run_and_another_seed_does_not():
    _, a = _toy_run(5)
    _, b = _toy_run(5)
    _, c = _toy_run(6)
    np.testing.assert_array_equal(a.truth_en_m, b.truth_en_m)
    np.testing.assert_array_equal(a.estimate_en_m, b.estimate_en_m)
    assert not np.array_equal(a.truth_en_m, c.truth_en_m)


def test_localization_aware_route_on_toy_is_flown_to_the_goal_with_a_small_error():
    route, r = _toy_run(2, snapshot_times_s=(1.0, 20.0))
    assert r.route_finished and not r.grounded
    assert r.closest_to_goal_m < 3.0  # goal radius of the reproduction
    assert r.rmse_m < 1.5  # measured 0.3-1.0 m over seeds 0-19 (lauv-reproduce)
    assert len(r.snapshots) == 2 and r.snapshots[0][1].shape == (200, 2)
    assert r.path_length_m > 0.9 * route.length_m


def test_reproduction_shows_the_papers_effect_on_toy(tmp_path):
    """Statistical check, 8 seeds: the localization-aware route's mean RMS error is at least
    1.4x lower than the shortest route's (lauv-reproduce with 20 seeds measures ~2x; 8 seeds
    leave room for sampling error) and every localization-aware run reaches the goal."""
    scenarios = [reproduce.scenario_by_name()[n] for n in ("toy-shortest", "toy-localization-aware")]
    rows = reproduce.run(scenarios, 8, tmp_path, workers=2, figures=False, progress=False)
    by = {r["planner"]: r for r in rows}
    assert by["localization-aware"]["reached_goal"] == 1.0
    assert by["shortest"]["rmse_m"] >= 1.4 * by["localization-aware"]["rmse_m"]
    assert by["localization-aware"]["path_length_m"] > by["shortest"]["path_length_m"]
    saved = json.loads((tmp_path / "results.json").read_text())
    keys = {"scenario", "map", "planner", "seeds", "rmse_m", "final_error_m", "max_error_m", "path_length_m", "reached_goal"}
    assert all(keys <= set(row) for row in saved) and len(saved) == 2
    assert "| toy-shortest |" in (tmp_path / "results.md").read_text()


def test_cli_writes_figures_and_rejects_bad_arguments(tmp_path, capsys):
    assert reproduce.cli(["--out", str(tmp_path), "--seeds", "1", "--scenario", "toy-shortest", "--workers", "1", "--no-progress"]) == 0
    assert {p.name for p in tmp_path.glob("*.png")} >= {"map_toy.png", "run_toy-shortest.png", "errors_toy.png"}
    with pytest.raises(SystemExit) as exc:
        reproduce.cli(["--seeds", "0"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit):
        reproduce.cli(["--scenario", "atlantis"])
