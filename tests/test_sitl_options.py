"""``lauv-sitl`` options, checked before anything starts (no processes here).

Bad input is an argparse-style error (exit status 2, one line naming the option); the flight's
settings come from the map's flight profile (mission.flight_profile), and the simulator's command
line is made in one place (sitl.mission.simulator_args), which also rebuilds its world.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mission.bathymetry import BathymetryMap
from mission.flight_profile import PROFILES
from mission.geodesy import Georeference
from mission.map_io import save_npz
from mission.maps import load_map
from sim_vehicle.lockstep import seed_streams
from sim_vehicle.world import WorldParams, make_world
from sitl import __main__ as sitl_main
from sitl.mission import autopilot_args, simulated_world, simulator_args

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "examples" / "toy-mission.plan"


@pytest.fixture(scope="module")
def survey_map(tmp_path_factory) -> Path:
    """A 5 m harbour-like grid (a survey map by cell size): 0..200 m both ways, 15 m deep, no data
    in its centre block and its north-east corner."""
    depth = np.full((41, 41), 15.0)
    depth[18:23, 18:23] = np.nan
    depth[35:, 35:] = np.nan
    bmap = BathymetryMap(depth_m=depth, cell_m=5.0, georef=Georeference.local_tangent(41.18, -8.70), name="harbour")
    return save_npz(bmap, tmp_path_factory.mktemp("maps") / "harbour.npz")


def parse(*argv: str):
    return sitl_main.build_parser().parse_args(["--no-zenoh", *argv])


def run_args(tmp_path: Path, *argv: str) -> int:
    return sitl_main.run(parse("--out", str(tmp_path / "out"), *argv))


def config(*argv: str):
    args = parse(*argv)
    bathy = load_map(args.map)
    return sitl_main.config_from_args(args, bathy, work_dir=Path("work")), bathy


@pytest.mark.parametrize(
    "argv, option",
    [
        (["--dt", "0"], "--dt"),
        (["--dt", "-0.1"], "--dt"),
        (["--dt", "1e-7"], "--dt"),  # not a whole number of microseconds
        (["--particles", "-5"], "--particles"),
        (["--particles", "many"], "--particles"),
        (["--time-limit", "-3"], "--time-limit"),
        (["--time-limit", "0"], "--time-limit"),
        (["--depth", "-1"], "--depth"),
        (["--planner", "fastest"], "--planner"),
        (["--world-error-m", "-0.1"], "--world-error-m"),
        (["--world-error-length-m", "0"], "--world-error-length-m"),
        (["--seed", "-1"], "--seed"),
        (["--start-east", "nan"], "--start-east"),
    ],
)
def test_bad_values_are_argparse_errors(argv, option, capsys):
    with pytest.raises(SystemExit) as exc:
        parse(*argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"lauv-sitl: error: argument {option}" in err


def bad_runs(survey: Path) -> list[tuple[list[str], str]]:
    s = str(survey)
    return [
        (["--start-east", "10"], "give both --start-east and --start-north"),
        (["--start-east", "10", "--start-north", "10", "--start-lat", "41.15", "--start-lon", "-8.75"],
         "give the start as --start-east/--start-north or as --start-lat/--start-lon, not both"),
        (["--goal-east", "10", "--goal-north", "10", "--goal-lat", "41.15", "--goal-lon", "-8.75"],
         "give the goal as --goal-east/--goal-north or as --goal-lat/--goal-lon, not both"),
        (["--start-east", "500", "--start-north", "10"],
         "the start (500.0, 10.0) m (--start-east/--start-north) is off map toy (east 0..80 m, north -15..54 m)"),
        (["--goal-east", "40", "--goal-north", "-30"],
         "the goal (40.0, -30.0) m (--goal-east/--goal-north) is off map toy (east 0..80 m, north -15..54 m)"),
        (["--start-lat", "41.2", "--start-lon", "-8.75"], "(--start-lat/--start-lon) is off map toy"),
        (["--start-lat", "91", "--start-lon", "0"], "--start-lat/--start-lon: 91, 0 is not a latitude/longitude"),
        (["--particles", "5"], "--particles: must be in 10.."),
        (["--depth", "150"], "--depth: must be <= 100 m"),
        (["--mission", str(MISSION), "--depth", "10"], "--depth is the goal's depth"),
        (["--mission", str(MISSION), "--goal-east", "40", "--goal-north", "20"], "give --mission or a goal, not both"),
        (["--mission", "no-such.plan"], "--mission: no-such.plan: no such file"),
        (["--world", "toy", "--world-error-m", "0.2"], "--world is the simulated seafloor"),
        (["--world", "/no/such/world.npz"], "--world: /no/such/world.npz"),
        (["--map", "/no/such/map.npz"], "--map: /no/such/map.npz"),
        (["--map", s, "--start-east", "20", "--start-north", "20"], "has no default goal: give --goal-east"),
        (["--map", s, "--goal-east", "20", "--goal-north", "20"],
         "the start (100.0, 100.0) m (lauv-sim's default: give --start-east/--start-north) is over land or no data "
         "on map harbour"),
        (["--map", s, "--start-east", "20", "--start-north", "20", "--goal-east", "190", "--goal-north", "190"],
         "the goal (190.0, 190.0) m (--goal-east/--goal-north) is over land or no data on map harbour"),
        (["--map", s, "--start-east", "20", "--start-north", "20", "--goal-east", "250", "--goal-north", "20"],
         "is off map harbour (east 0..200 m, north 0..200 m)"),
    ]


def test_bad_combinations_exit_2_with_one_line_before_anything_starts(tmp_path, capsys, survey_map):
    for argv, message in bad_runs(survey_map):
        assert run_args(tmp_path, *argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("lauv-sitl: error: ") and err.count("\n") == 1, err
        assert message in err, (argv, err)
        assert not (tmp_path / "out").exists()  # nothing was started or written


def test_toy_defaults_come_from_the_toy_profile():
    cfg, bathy = config()
    toy = PROFILES["toy"]
    assert cfg.profile == toy and cfg.sample_time_s == toy.dt_s == 0.02
    args = simulator_args(cfg, bathy)
    opts = dict(zip(args[::2], args[1::2]))
    assert opts["--dt"] == "0.02" and float(opts["--sonar-max-range"]) == toy.sonar_max_range_m
    assert "--world-error-m" not in opts and "--world" not in opts  # the toy's world is the map
    assert "--start-east" not in opts  # lauv-sim's own start (15, 15)
    # Heading towards the paper's goal (60, 25) from (15, 15), from north clockwise.
    assert float(opts["--start-heading-deg"]) == pytest.approx(math.degrees(math.atan2(45.0, 10.0)))
    assert "--particles" not in autopilot_args(cfg, "udp://127.0.0.1:1", tlog_path=Path("t.tlog"))
    assert simulated_world(args, bathy) is None
    # The arming retries cover the profile's calibration, at real time or at a slower cap.
    assert cfg.arm_timeout_s() >= toy.calibration_s
    slow, _ = config("--speedup", "0.25")
    assert slow.arm_timeout_s() >= 4 * toy.calibration_s


def test_explicit_options_reach_the_simulator_and_the_autopilot():
    cfg, bathy = config("--start-east", "20", "--start-north", "10", "--start-heading-deg", "45", "--dt", "0.05",
                        "--particles", "300", "--goal-east", "40", "--goal-north", "30", "--depth", "12",
                        "--planner", "shortest", "--world-error-m", "0.4", "--world-error-length-m", "3")
    args = simulator_args(cfg, bathy)
    opts = dict(zip(args[::2], args[1::2]))
    assert (opts["--start-east"], opts["--start-north"], opts["--start-heading-deg"]) == ("20.0", "10.0", "45.0")
    assert opts["--dt"] == "0.05" and (opts["--world-error-m"], opts["--world-error-length-m"]) == ("0.4", "3.0")
    ap = autopilot_args(cfg, "udp://127.0.0.1:1", tlog_path=Path("t.tlog"))
    assert ap[ap.index("--particles") + 1] == "300"
    assert "--world-error-m" not in ap and "--world" not in ap  # the autopilot never sees the world
    assert cfg.goal_depth_m == 12.0 and cfg.planner == "shortest"


def test_a_survey_map_flies_with_the_survey_profile(survey_map):
    cfg, bathy = config("--map", str(survey_map), "--start-east", "20", "--start-north", "20",
                        "--goal-east", "180", "--goal-north", "30")
    survey = PROFILES["survey"]
    assert cfg.profile == survey
    args = simulator_args(cfg, bathy)
    opts = dict(zip(args[::2], args[1::2]))
    assert float(opts["--dt"]) == survey.dt_s and float(opts["--sonar-max-range"]) == survey.sonar_max_range_m
    assert float(opts["--world-error-m"]) == survey.world_error_m
    assert float(opts["--world-error-length-m"]) == survey.world_error_length_cells * bathy.cell_m
    # The world is lauv-sim's: the map plus the error field drawn from the seed's world stream.
    world = simulated_world(args, bathy)
    expected = make_world(bathy, WorldParams(error_sigma_m=survey.world_error_m,
                                             error_length_m=survey.world_error_length_cells * bathy.cell_m),
                          np.random.default_rng(seed_streams(0).world))
    np.testing.assert_array_equal(world.depth_m, expected.depth_m)
    other, _ = config("--map", str(survey_map), "--start-east", "20", "--start-north", "20",
                      "--goal-east", "180", "--goal-north", "30", "--seed", "1")
    assert not np.array_equal(simulated_world(simulator_args(other, bathy), bathy).depth_m, world.depth_m)
    assert cfg.arm_timeout_s() >= survey.calibration_s
    flat, _ = config("--map", str(survey_map), "--start-east", "20", "--start-north", "20",
                     "--goal-east", "180", "--goal-north", "30", "--world-error-m", "0")
    assert "--world-error-m" not in simulator_args(flat, bathy)


def test_start_and_goal_by_latitude_and_longitude():
    bathy = load_map("toy")
    (slat, slon), (glat, glon) = (tuple(float(v) for v in bathy.to_geodetic(*p)) for p in ((20.0, 10.0), (50.0, 30.0)))
    cfg, _ = config("--start-lat", repr(slat), "--start-lon", repr(slon), "--goal-lat", repr(glat),
                    "--goal-lon", repr(glon))
    assert cfg.start_en_m == pytest.approx((20.0, 10.0), abs=1e-6)
    args = simulator_args(cfg, bathy)
    heading = float(args[args.index("--start-heading-deg") + 1])
    assert heading == pytest.approx(math.degrees(math.atan2(30.0, 20.0)), abs=1e-4)
