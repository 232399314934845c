"""lauv-reproduce's real-map options: the harbour scenarios, the world, and what happens without
the (unshipped) harbour map. No test needs the Leixoes files."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from autopilot import reproduce
from mission.bathymetry import BathymetryMap
from mission.geodesy import Georeference
from mission.map_io import save_npz


@pytest.fixture
def survey_file(tmp_path):
    """A synthetic 'survey' grid (10 m cells, a file: the survey flight profile) covering the
    harbour pair's coordinates."""
    east = np.arange(-2000.0, 400.0, 10.0)
    north = np.arange(0.0, 1400.0, 10.0)
    depth = 12.0 + 4.0 * np.sin(east[None, :] / 90.0) * np.cos(north[:, None] / 70.0)
    bmap = BathymetryMap(depth_m=depth, cell_m=10.0, georef=Georeference.local_tangent(41.18, -8.70),
                         east0_m=float(east[0]), north0_m=float(north[0]), name="synthetic-survey")
    return save_npz(bmap, tmp_path / "survey.npz")


def test_harbour_scenarios_come_from_the_survey_profile(survey_file):
    scenarios = {s.name: s for s in reproduce.harbour_scenarios(survey_file)}
    assert set(scenarios) == {"harbour-shortest", "harbour-localization-aware", "harbour-dead-reckoning",
                              "harbour-dead-reckoning-imu-only", "harbour-channel-shortest",
                              "harbour-channel-localization-aware"}
    s = scenarios["harbour-shortest"]
    assert s.world_error_m == 0.3 and s.world_error_length_m == 20.0 and s.dt_s == 0.1 and s.vehicle_depth_m == 2.0
    assert s.filter.map_sigma_m > 0 and s.filter.compass_sigma_rad > 0 and s.filter.n_particles >= 5000
    assert s.filter.resample_period is None and s.filter.ess_threshold_fraction == 0.5
    assert (s.start_en_m, s.goal_en_m) == (reproduce.HARBOUR_START_EN_M, reproduce.HARBOUR_GOAL_EN_M)
    imu_only = scenarios["harbour-dead-reckoning-imu-only"]
    assert imu_only.filter.compass_sigma_rad == 0.0 and not imu_only.compass
    # Both planners plan with the survey profile's payoff and hazard margin.
    for name in ("harbour-localization-aware", "harbour-channel-shortest"):
        p = scenarios[name].planner_params
        assert p.payoff == "information" and p.hazard_margin_m == 10.0 and p.map_sigma_m == s.filter.map_sigma_m
    # Table 1 at 0.1 s: the same noise density as the toy's 50 Hz.
    assert s.imu.gyro_sigma_rad_s == pytest.approx(0.1 * math.sqrt(0.02 / 0.1))


def test_without_the_harbour_map_the_rows_are_skipped_with_one_line(tmp_path, capsys):
    assert reproduce.cli(["--harbour-map", str(tmp_path / "absent.npz"), "--scenario", "harbour-shortest",
                          "--out", str(tmp_path / "out")]) == 0
    err = capsys.readouterr().err
    assert "harbour scenarios skipped: no map at" in err and "Traceback" not in err
    assert not (tmp_path / "out" / "results.json").exists()


@pytest.mark.parametrize("argv, message", [
    (["--world-error-m", "-1"], "--world-error-m"),
    (["--world-error-m", "0.3", "--world", "x.npz"], "not allowed with"),
    (["--world-error-length-m", "0"], "--world-error-length-m"),
    (["--world", "missing.npz", "--scenario", "toy-shortest"], "--world"),
    (["--terrain-quantile", "2", "--scenario", "toy-shortest"], "terrain_quantile must be in (0, 1]"),
    (["--payoff", "fisher"], "--payoff"),
    (["--hazard-margin-m", "-1"], "--hazard-margin-m"),
])
def test_bad_world_options_exit_2_with_a_message(argv, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as info:
        reproduce.cli(argv + ["--out", str(tmp_path)])
    assert info.value.code == 2
    assert message in capsys.readouterr().err


def test_world_error_option_reaches_the_run(tmp_path):
    """One toy seed over a 0.5 m world: the row says so and its error differs from the perfect
    map's (the same seed, so only the seafloor changed)."""
    rows = {}
    for sigma in ("0", "0.5"):
        out = tmp_path / sigma
        assert reproduce.cli(["--scenario", "toy-shortest", "--seeds", "1", "--workers", "1", "--no-figures",
                              "--no-progress", "--world-error-m", sigma, "--out", str(out)]) == 0
        rows[sigma] = json.loads((out / "results.json").read_text())[0]
    assert rows["0"]["world_error_m"] == 0.0 and rows["0.5"]["world_error_m"] == 0.5
    assert rows["0"]["rmse_m"] != rows["0.5"]["rmse_m"]
    for row in rows.values():
        assert 0.0 <= row["consistency"] <= 1.0 and math.isfinite(row["crlb_rmse_m"]) and row["crlb_rmse_m"] > 0
