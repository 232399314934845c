"""lauv-reproduce's real-map options: the harbour scenarios, the world, and what happens without
the (unshipped) harbour map; its results table and what its figures tell a reader (legend,
colorbar, axis labels, title). No test needs the Leixoes files."""

from __future__ import annotations

import json
import math

import matplotlib
import numpy as np
import pytest

from experiments import reproduce
from mission.bathymetry import BathymetryMap
from mission.geodesy import Georeference
from mission.map_io import save_npz
from mission.maps import load_map

matplotlib.use("Agg")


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
    # One seed: the values alone, no "± 0.00" spread of a single run.
    table = (tmp_path / "0" / "results.md").read_text()
    assert "±" not in table and "| rmse_m |" in table and "| consistency |" in table


def _row(seeds: int, **kw) -> dict:
    row = dict(scenario="toy-shortest", planner="shortest", seeds=seeds, rmse_m=0.8, rmse_std_m=0.1,
               rmse_median_m=0.8, crlb_rmse_m=0.5, consistency=0.9, consistency_min=0.7, final_error_m=0.4,
               final_error_median_m=0.4, path_length_m=45.0, reached_goal=1.0, grounded=0.0)
    row.update(kw)
    return row


def test_results_table_prints_a_spread_only_over_several_seeds():
    one = reproduce.markdown_table([_row(1, rmse_std_m=0.0)])
    assert "±" not in one and "0.80 ± 0.00" not in one and "| 0.80 |" in one and "0.90 / " not in one
    several = reproduce.markdown_table([_row(20)])
    assert "rmse_m (mean ± sd)" in several and "0.80 ± 0.10" in several and "0.90 / 0.70" in several
    mixed = reproduce.markdown_table([_row(1), _row(20, scenario="toy-localization-aware")])
    assert mixed.count("±") == 2  # the header, and the row with 20 seeds only
    assert "| toy-shortest | shortest | 1 | 0.80 |" in mixed


# --- figures: what a reader needs is on them (labels, legend, colorbar), not their pixels ------
def _legend(ax) -> list[str]:
    legend = ax.get_legend()
    assert legend is not None, "no legend"
    return [text.get_text() for text in legend.get_texts()]


def _colorbar_label(image) -> str:
    assert image.colorbar is not None, "no colorbar"
    return image.colorbar.ax.get_ylabel()


@pytest.fixture
def toy_run():
    """A toy route and a LoopResult-shaped run along it (two particle snapshots)."""
    from types import SimpleNamespace as NS

    wp = np.array([[15.0, 15.0], [35.0, 22.0], [60.0, 25.0]])
    truth = np.column_stack([np.linspace(15, 60, 50), np.linspace(15, 25, 50)])
    rng = np.random.default_rng(0)
    snaps = [(t, truth[k] + rng.normal(0, 0.5, (100, 2))) for t, k in ((1.0, 1), (20.0, 25))]
    result = NS(truth_en_m=truth, estimate_en_m=truth + 0.3, snapshots=snaps, rmse_m=0.3, final_error_m=0.42,
                time_s=np.arange(50.0), crlb_sigma_m=np.full(50, 0.2))
    return load_map("toy"), NS(waypoints_en_m=wp, planner="localization-aware"), result


def test_run_figure_has_a_depth_colorbar_labelled_axes_a_legend_and_a_title(toy_run):
    import matplotlib.pyplot as plt

    from experiments import report

    bathy, route, result = toy_run
    fig = report.run_figure(bathy, route, result, "toy-localization-aware, seed 3")
    try:
        ax = fig.axes[0]
        assert _colorbar_label(ax.images[0]) == "seafloor depth (m)"
        assert (ax.get_xlabel(), ax.get_ylabel()) == ("east (m)", "north (m)")
        labels = _legend(ax)
        for wanted in ("start", "goal", "planned route (localization-aware planner)", "true trajectory", "estimate",
                       "particles t=1 s", "particles t=20 s"):
            assert wanted in labels
        assert not any("waypoint" in label for label in labels)  # no mission: none marked
        # Every line and marker drawn is in the legend.
        drawn = [line.get_label() for line in ax.lines] + [c.get_label() for c in ax.collections]
        assert all(not label.startswith("_") for label in drawn), drawn
        title = ax.get_title()
        assert "map toy" in title and "localization-aware planner" in title and "seed 3" in title
    finally:
        plt.close(fig)


def test_run_figure_marks_and_numbers_the_mission_waypoints(toy_run):
    import matplotlib.pyplot as plt

    from experiments import report

    bathy, route, result = toy_run
    fig = report.run_figure(bathy, route, result, "sitl-toy-mission (SITL, seed 0)",
                            mission_waypoints=[(0, 20.0, 16.0), (2, 40.0, 20.0), (3, 55.0, 24.0)])
    try:
        ax = fig.axes[0]
        labels = _legend(ax)
        assert "mission waypoint (item seq)" in labels and "start" in labels
        assert any(label.startswith("goal") for label in labels)
        assert [a.get_text() for a in ax.texts] == ["0", "2", "3"]
        marks = next(line for line in ax.lines if line.get_label() == "mission waypoint (item seq)")
        np.testing.assert_allclose(np.column_stack(marks.get_data()), [[20, 16], [40, 20], [55, 24]])
    finally:
        plt.close(fig)


def test_map_and_error_figures_say_what_they_show(toy_run):
    import matplotlib.pyplot as plt

    from experiments import report

    bathy, _, result = toy_run
    fig = report.map_figure(bathy, (15.0, 15.0), (60.0, 25.0))
    try:
        depth_ax, mi_ax = fig.axes[:2]
        assert _colorbar_label(depth_ax.images[0]) == "seafloor depth (m)"
        assert "M_I" in _colorbar_label(mi_ax.images[0])
        for ax in (depth_ax, mi_ax):
            assert {"start", "goal"} <= set(_legend(ax))
            assert (ax.get_xlabel(), ax.get_ylabel()) == ("east (m)", "north (m)")
        assert "toy" in fig.get_suptitle()
    finally:
        plt.close(fig)
    fig = report.errors_figure({"toy-shortest": [result]}, "Map toy: position error, 1 seed per scenario")
    try:
        ax = fig.axes[0]
        assert ax.get_xlabel() == "time (s)" and ax.get_ylabel().endswith("(m)")
        assert _legend(ax) == ["toy-shortest", "toy-shortest: CRLB (1 sigma)"]
    finally:
        plt.close(fig)
