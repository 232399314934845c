"""The simulator's own seafloor (sim_vehicle/world.py) and how lauv-sim uses it.

Statistical tests are seeded; each tolerance is stated against the spread of its estimate, which
was measured over 200 seeds of the same 200 x 200 map (L = 2 m on 0.5 m world cells):
sample std of the field 0.0037 m for sigma = 0.3 m (1.2 %), correlation at lag L 0.0067, at 4 L
0.012.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mission.bathymetry import BathymetryMap, MapError
from mission.builtin_maps import TOY_ORIGIN_LAT_DEG, TOY_ORIGIN_LON_DEG, TOY_START_EN_M
from mission.geodesy import Georeference
from mission.map_io import save_npz
from mission.maps import load_map
from mission.vehicle_interface import ActuatorCommand
from mission import hil_codec
from sim_vehicle.__main__ import build_world, parse_config
from sim_vehicle.dynamics import LauvState
from sim_vehicle.lockstep import FrameSimulator, SimConfig, seed_streams
from sim_vehicle.world import WorldParams, coverage_fraction, load_world, make_world, world_difference_m

PROJECT_ROOT = Path(__file__).resolve().parents[1]
TOY_GEOREF = Georeference.local_tangent(TOY_ORIGIN_LAT_DEG, TOY_ORIGIN_LON_DEG)
SIGMA_M = 0.3
LENGTH_M = 2.0  # 2 cells of the synthetic map: automatic refine 2, so L = 4 world cells


def synthetic_map(size: int = 200) -> BathymetryMap:
    """size x size cells of 1 m: a gentle slope (a flat map would hide interpolation errors)."""
    east = np.arange(size, dtype=float)
    depth = 40.0 + 0.05 * east[None, :] + 0.02 * east[:, None]
    return BathymetryMap(depth_m=depth, cell_m=1.0, georef=TOY_GEOREF, name="synthetic")


@pytest.fixture(scope="module")
def big_map() -> BathymetryMap:
    return synthetic_map()


@pytest.fixture(scope="module")
def fields(big_map) -> list[np.ndarray]:
    """world - map on the world's lattice for three seeds."""
    params = WorldParams(error_sigma_m=SIGMA_M, error_length_m=LENGTH_M)
    base = make_world(big_map, WorldParams(refine=params.refine_for(big_map.cell_m)), np.random.default_rng(0))
    return [make_world(big_map, params, np.random.default_rng(seed)).depth_m - base.depth_m for seed in (0, 1, 2)]


def correlation(field: np.ndarray, lag_cells: int) -> float:
    """Empirical correlation at ``lag_cells`` along both axes (mean of the two)."""
    f = field - field.mean()
    var = np.mean(f * f)
    along_east = np.mean(f[:, :-lag_cells] * f[:, lag_cells:])
    along_north = np.mean(f[:-lag_cells, :] * f[lag_cells:, :])
    return float(0.5 * (along_east + along_north) / var)


# --- the error field -------------------------------------------------------------------------------
def test_world_differs_from_the_map_by_the_asked_sigma(big_map):
    params = WorldParams(error_sigma_m=SIGMA_M, error_length_m=LENGTH_M)
    for seed in (0, 1, 2):
        diff = world_difference_m(make_world(big_map, params, np.random.default_rng(seed)), big_map)
        # 10 % of sigma is about 8 sd of the sample std (1.2 %): a wrong normalisation fails it.
        assert diff["std_m"] == pytest.approx(SIGMA_M, rel=0.10)
        assert diff["rms_m"] == pytest.approx(SIGMA_M, rel=0.10)
        assert diff["nodes"] == 399 * 399
        assert SIGMA_M * 2.5 < diff["max_m"] < SIGMA_M * 7  # a Gaussian's extreme over ~1500 correlation areas


def test_field_correlation_is_gaussian_with_length_l(fields):
    lag = 4  # L = 2 m on 0.5 m world cells
    for field in fields:
        # exp(-0.5) = 0.607; 0.04 is about 6 sd (0.0067). A kernel of the wrong width (e.g. the
        # correlation function itself as the filter: exp(-0.25) = 0.78 at L) is far outside.
        assert correlation(field, lag) == pytest.approx(math.exp(-0.5), abs=0.04)
        # exp(-8) = 3e-4 at 4 L; 0.06 is 5 sd (0.012) of the estimate.
        assert abs(correlation(field, 4 * lag)) < 0.06
        # And no wrap-around: the first and last columns are ~400 L apart on the map.
        assert abs(np.corrcoef(field[:, 0], field[:, -1])[0, 1]) < 0.25  # 399 samples, ~50 independent


def test_sigma_holds_in_expectation_not_by_rescaling_each_sample():
    # On the small toy map with L = 8 m (~14 correlation areas) one sample's std scatters by 12 %
    # (measured over 400 seeds); the field must keep that scatter (no rescaling by the sample's
    # std) while its mean square, averaged over 40 seeds, is sigma^2 (sd of that mean: 0.04 sigma^2).
    toy = load_map("toy")
    params = WorldParams(error_sigma_m=SIGMA_M, error_length_m=8.0)
    fields_ = [make_world(toy, params, np.random.default_rng(seed)).depth_m - toy.depth_m for seed in range(40)]
    mean_square = np.array([np.mean(f**2) for f in fields_]) / SIGMA_M**2
    assert mean_square.mean() == pytest.approx(1.0, abs=0.15)  # 3.7 sd
    assert np.std([f.std() for f in fields_]) / SIGMA_M > 0.05  # a rescaled field would give 0


def test_same_seed_same_world_other_seed_other_world():
    toy = load_map("toy")
    params = WorldParams(error_sigma_m=0.5, error_length_m=5.0)
    a = make_world(toy, params, np.random.default_rng(7))
    b = make_world(toy, params, np.random.default_rng(7))
    c = make_world(toy, params, np.random.default_rng(8))
    assert np.array_equal(a.depth_m, b.depth_m, equal_nan=True)
    assert not np.array_equal(a.depth_m, c.depth_m, equal_nan=True)
    assert a.name == "toy+world(0.5 m, 5 m)"
    assert a.georef == toy.georef and a.extent_m == pytest.approx(toy.extent_m, abs=1e-9)


def test_sigma_zero_gives_the_map_depths_exactly():
    toy = load_map("toy")
    rng = np.random.default_rng(3)
    state = rng.bit_generator.state
    world = make_world(toy, WorldParams(), rng)
    assert world.cell_m == toy.cell_m and world.shape == toy.shape
    assert np.array_equal(world.depth_m, toy.depth_m, equal_nan=True)
    assert rng.bit_generator.state == state  # nothing drawn
    assert world_difference_m(world, toy)["max_m"] == 0.0


def test_no_data_cells_stay_no_data():
    toy = load_map("toy")
    depth = toy.depth_m.copy()
    depth[20:30, 40:55] = np.nan  # a hole (land / no data)
    depth[0, :] = np.nan
    holed = BathymetryMap(depth_m=depth, cell_m=toy.cell_m, georef=toy.georef, east0_m=toy.east0_m,
                          north0_m=toy.north0_m, name="holed")
    params = WorldParams(error_sigma_m=0.3)
    world = make_world(holed, params, np.random.default_rng(1))
    k = params.refine_for(holed.cell_m)
    assert k == 2
    at_nodes = world.depth_m[::k, ::k]
    assert np.array_equal(np.isnan(at_nodes), np.isnan(depth))
    # Between a hole and data: the map's bilinear rule (a no-data corner of non-zero weight).
    assert np.isnan(world.depth_m[2 * 20 - 1, 2 * 45]) and np.isfinite(world.depth_m[2 * 19, 2 * 45])


def test_refine_factor_keeps_the_map_at_its_nodes():
    toy = load_map("toy")
    world = make_world(toy, WorldParams(refine=3), np.random.default_rng(0))
    assert world.cell_m == pytest.approx(toy.cell_m / 3)
    assert world.shape == ((toy.shape[0] - 1) * 3 + 1, (toy.shape[1] - 1) * 3 + 1)
    assert (world.east0_m, world.north0_m) == (toy.east0_m, toy.north0_m)
    assert np.array_equal(world.depth_m[::3, ::3], toy.depth_m, equal_nan=True)  # exact at the map's nodes
    rows, cols = world.shape
    east, north = world.cell_center(np.arange(rows)[:, None], np.arange(cols)[None, :])
    np.testing.assert_allclose(world.depth_m, toy.depth_at(east, north), rtol=0, atol=1e-9)  # bilinear between
    # With a field on the refined lattice, the map's nodes carry it too.
    noisy = make_world(toy, WorldParams(error_sigma_m=0.2, error_length_m=3.0, refine=3), np.random.default_rng(0))
    assert np.nanstd(noisy.depth_m[::3, ::3] - toy.depth_m) == pytest.approx(0.2, rel=0.35)  # ~5600 nodes, L = 3


def test_automatic_refine_and_length():
    assert WorldParams().refine_for(1.0) == 1  # no field: the map's own lattice
    assert WorldParams(error_sigma_m=0.1).refine_for(1.0) == 2  # L = 2 cells -> 4 world cells per L
    assert WorldParams(error_sigma_m=0.1).length_m(2000.0) == 4000.0
    assert WorldParams(error_sigma_m=0.1, error_length_m=1.0).refine_for(1.0) == 4
    assert WorldParams(error_sigma_m=0.1, error_length_m=0.1).refine_for(1.0) == 4  # capped
    assert WorldParams(error_sigma_m=0.1, error_length_m=10.0).refine_for(1.0) == 1
    assert WorldParams(error_sigma_m=0.1, refine=5).refine_for(1.0) == 5


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"error_sigma_m": -0.1}, "error_sigma_m"),
        ({"error_sigma_m": math.nan}, "error_sigma_m"),
        ({"error_sigma_m": math.inf}, "error_sigma_m"),
        ({"error_length_m": 0.0}, "error_length_m"),
        ({"error_length_m": -1.0}, "error_length_m"),
        ({"error_length_m": math.nan}, "error_length_m"),
        ({"refine": 0}, "refine"),
        ({"refine": 1.5}, "refine"),
        ({"refine": True}, "refine"),
    ],
)
def test_world_params_are_validated(kw, field):
    with pytest.raises(ValueError, match=field):
        WorldParams(**kw)


def test_a_correlation_length_far_beyond_the_map_is_refused_not_allocated():
    with pytest.raises(ValueError, match="error_length_m"):
        make_world(load_map("toy"), WorldParams(error_sigma_m=0.1, error_length_m=1e6), np.random.default_rng(0))


# --- a grid as the world ---------------------------------------------------------------------------
def test_load_world_from_a_file_in_the_maps_frame(tmp_path):
    toy = load_map("toy")
    truth = make_world(toy, WorldParams(error_sigma_m=0.3), np.random.default_rng(5))
    path = save_npz(truth, tmp_path / "survey.npz")
    world = load_world(str(path), toy)
    assert world.georef == toy.georef
    assert world.cell_m == truth.cell_m and np.array_equal(world.depth_m, truth.depth_m, equal_nan=True)
    assert world_difference_m(world, toy)["std_m"] == pytest.approx(0.3, rel=0.35)  # small map, L = 2 m


def test_load_world_resamples_another_georeference_into_the_maps_frame(tmp_path):
    toy = load_map("toy")
    # The same seafloor on a frame centred 20 m east and 10 m north of the toy's origin.
    lat, lon = (float(v) for v in toy.to_geodetic(20.0, 10.0))
    shifted = BathymetryMap(depth_m=toy.depth_m, cell_m=toy.cell_m, georef=Georeference.local_tangent(lat, lon),
                            east0_m=toy.east0_m - 20.0, north0_m=toy.north0_m - 10.0, name="shifted")
    world = load_world(str(save_npz(shifted, tmp_path / "shifted.npz")), toy)
    assert world.georef == toy.georef and world.cell_m == toy.cell_m
    assert coverage_fraction(world, toy) > 0.95
    rows, cols = np.nonzero(np.isfinite(world.depth_m))
    east, north = world.cell_center(rows, cols)
    # The two tangent frames agree to well under a millimetre over 100 m; the toy's slopes are
    # below 1 m/m, so the resampled depths match the map's to 1 mm.
    np.testing.assert_allclose(world.depth_m[rows, cols], toy.depth_at(east, north), atol=1e-3)


def test_load_world_refuses_a_grid_that_does_not_cover_the_map(tmp_path):
    toy = load_map("toy")
    far = BathymetryMap(depth_m=toy.depth_m, cell_m=toy.cell_m, georef=Georeference.local_tangent(42.15, -8.75),
                        name="far")
    path = save_npz(far, tmp_path / "far.npz")
    with pytest.raises(MapError, match=r"far\.npz: the world covers only 0\.0% of the valid cells of map 'toy'"):
        load_world(str(path), toy)
    # Same frame, but a strip of 20 of the 81 columns: a quarter of the map.
    strip = BathymetryMap(depth_m=toy.depth_m[:, :20], cell_m=toy.cell_m, georef=toy.georef,
                          east0_m=toy.east0_m, north0_m=toy.north0_m, name="strip")
    path = save_npz(strip, tmp_path / "strip.npz")
    with pytest.raises(MapError, match=r"strip\.npz: the world covers only 24\.7% .*at least 50% needed"):
        load_world(str(path), toy)


def test_world_difference_refuses_another_frame():
    toy = load_map("toy")
    other = BathymetryMap(depth_m=toy.depth_m, cell_m=1.0, georef=Georeference.local_tangent(41.0, -8.0))
    with pytest.raises(ValueError, match="different frames"):
        world_difference_m(other, toy)
    with pytest.raises(ValueError, match="frame"):
        SimConfig(bathymetry=toy, world=other, initial_state=start_state())


# --- the simulator measures the world --------------------------------------------------------------
def start_state() -> LauvState:
    return LauvState(east_m=TOY_START_EN_M[0], north_m=TOY_START_EN_M[1], theta_rad=0.0,
                     u_m_s=0.0, v_m_s=0.0, r_rad_s=0.0, depth_m=5.0)


def decode(datagram: bytes) -> hil_codec.SensorFrame:
    parsed = hil_codec.parse_datagram(hil_codec.new_parser(), datagram)
    assert parsed.errors == []
    return hil_codec.decode_sensor_frame(parsed.messages, georef=load_map("toy"))


def test_frame_simulator_sonar_measures_the_world_with_the_same_noise():
    toy = load_map("toy")
    world = make_world(toy, WorldParams(error_sigma_m=0.5), np.random.default_rng(seed_streams(4).world))
    runs = {}
    for name, w in (("map", None), ("world", world)):
        sim = FrameSimulator(SimConfig(bathymetry=toy, world=w, initial_state=start_state(), seed=4))
        cmd = ActuatorCommand(thrust_n=8.0, yaw_torque_n_m=0.3, depth_cmd_m=5.0)
        runs[name] = [decode(sim.step(cmd)) for _ in range(60)]
    diffs = []
    for a, b in zip(runs["map"], runs["world"]):
        # The seafloor changes nothing else: same trajectory, same IMU and depth noise.
        assert (a.sample.accel_u_m_s2, a.sample.gyro_r_rad_s, a.sample.depth_m) == (
            b.sample.accel_u_m_s2, b.sample.gyro_r_rad_s, b.sample.depth_m)
        assert a.truth.lat_deg == b.truth.lat_deg and a.truth.lon_deg == b.truth.lon_deg
        e, n = b.truth.east_m, b.truth.north_m
        seafloor_diff = float(world.depth_at(e, n)) - float(toy.depth_at(e, n))
        # Same sonar noise, so the ranges differ by the seafloors' difference (1 cm quantisation each).
        assert b.sample.sonar_range_m - a.sample.sonar_range_m == pytest.approx(seafloor_diff, abs=0.011)
        diffs.append(seafloor_diff)
    assert np.std(diffs) > 0.1  # the world really is another seafloor along the track


def test_cli_world_is_seeded_from_its_own_stream_of_the_seed():
    toy = load_map("toy")
    cli = parse_config(["--world-error-m", "0.3", "--world-error-length-m", "4", "--seed", "9", "--no-zenoh"])
    assert cli.world == WorldParams(error_sigma_m=0.3, error_length_m=4.0) and cli.world_spec is None
    world = build_world(cli, toy)
    expected = make_world(toy, cli.world, np.random.default_rng(seed_streams(9).world))
    assert np.array_equal(world.depth_m, expected.depth_m, equal_nan=True)
    assert build_world(parse_config(["--no-zenoh"]), toy) is None  # default: the map itself


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["--world-error-m", "-1"], ("--world-error-m", ">= 0")),
        (["--world-error-m", "nan"], ("--world-error-m",)),
        (["--world-error-length-m", "0"], ("--world-error-length-m",)),
        (["--world", "toy", "--world-error-m", "0.2"], ("--world", "--world-error-m")),
        (["--world", "toy", "--world-error-length-m", "3"], ("--world", "--world-error-length-m")),
    ],
)
def test_cli_refuses_bad_world_options(args, needles, capsys):
    with pytest.raises(SystemExit) as exc:
        parse_config(args)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert all(n in err for n in needles), err


def test_lauv_sim_process_rejects_a_negative_world_error_with_status_2():
    proc = subprocess.run(
        [sys.executable, "-m", "sim_vehicle", "--world-error-m", "-1", "--no-zenoh"],
        cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL,
    )
    assert proc.returncode == 2
    assert proc.stdout == ""  # no READY line
    assert "argument --world-error-m: must be >= 0" in proc.stderr and "Traceback" not in proc.stderr


def test_lauv_sim_process_refuses_a_world_that_misses_the_map(tmp_path):
    far = BathymetryMap(depth_m=np.full((5, 5), 30.0), cell_m=1.0, georef=Georeference.local_tangent(0.0, 0.0),
                        name="far")
    path = save_npz(far, tmp_path / "far.npz")
    proc = subprocess.run(
        [sys.executable, "-m", "sim_vehicle", "--world", str(path), "--no-zenoh"],
        cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL,
    )
    assert proc.returncode == 2 and proc.stdout == ""
    assert "argument --world:" in proc.stderr and "covers only 0.0%" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_compass_deviation_is_seeded_and_shared():
    """lauv-sitl and lauv-reproduce draw the simulated compass's deviation from one function:
    the same seed gives the same deviation, sigma 0 gives none, and over many seeds the draws
    have the asked sigma (sd of 400 draws: relative error ~3.5 %; tolerance 15 %)."""
    from sim_vehicle.world import compass_deviation_rad

    assert compass_deviation_rad(1.5, 7) == compass_deviation_rad(1.5, 7)
    assert compass_deviation_rad(1.5, 7) != compass_deviation_rad(1.5, 8)
    assert compass_deviation_rad(0.0, 7) == 0.0
    draws = np.array([compass_deviation_rad(1.5, s) for s in range(400)])
    assert np.degrees(draws).std() == pytest.approx(1.5, rel=0.15)
    with pytest.raises(ValueError, match="compass deviation"):
        compass_deviation_rad(-1.0, 0)
