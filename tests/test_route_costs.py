"""Payoffs that see real terrain and hazard margins (autopilot.route_costs, autopilot.planner).

Synthetic survey-like maps (10 m cells, a harbour's scale): gentle seafloor relief whose slopes
(a few hundredths of a metre per metre) are what the filter localises on, next to a quay wall or
shoal whose slope is tens of times steeper. Numbers are exact for the unit tests and geometric
(cells, metres) for the routes.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot import route_costs
from autopilot.core import filter_params_for, planner_params_for
from autopilot.planner import (
    PlannerParams,
    PlanningError,
    cell_information_per_m2,
    nearest_informative_en_m,
    plan_recovery_route,
    plan_route,
    plan_shortest_route,
)
from mission.bathymetry import BathymetryMap
from mission.flight_profile import profile_for, profile_kind
from mission.geodesy import Georeference

GEOREF = Georeference.local_tangent(41.15, -8.75)
CELL_M = 10.0
DEPTH_M = 2.0  # the harbour runs' vehicle depth


def survey_map(depth_m: np.ndarray) -> BathymetryMap:
    return BathymetryMap(depth_m=depth_m, cell_m=CELL_M, georef=GEOREF, name="survey", source="")


def profile_planner(bathymetry: BathymetryMap, **overrides) -> PlannerParams:
    profile = profile_for(bathymetry)
    return planner_params_for(profile, filter_params_for(profile, bathymetry), **overrides)


def ridge_and_wall_map() -> BathymetryMap:
    """20 m deep, 60 x 100 cells; a gentle ridge (2.5 m high, slopes up to 0.076 m/m) 13 cells
    north of the straight line along row 25; a quay (land, NaN) with a 10 m cliff at its foot
    along the southern edge, 21 cells south of the line, slope ~0.5 m/m: the map's steepest."""
    rows, cols = 60, 100
    north = np.arange(rows)[:, None] * np.ones((1, cols))
    depth = 20.0 - 2.5 * np.exp(-((north - 38.0) ** 2) / (2 * 2.0**2))
    depth[:3, :] = np.nan  # the quay
    depth[3, :] = 10.0  # the cliff at its foot
    return survey_map(depth)


# --- terrain measures -----------------------------------------------------------------------------
def test_quantile_normalisation_sees_what_the_peak_hides():
    bathy = ridge_and_wall_map()
    trav = bathy.traversable(DEPTH_M + 2.0)
    ridge = (slice(33, 44), slice(10, 90))
    # The paper's peak normalisation: the cliff makes the ridge look flat (< alpha = 0.3).
    assert bathy.terrain_variation[ridge].max() < PlannerParams().alpha
    q95 = route_costs.threshold_terrain_measure(bathy.terrain_slope, trav, 0.95)
    assert q95[ridge].max() == 1.0 and q95.max() == 1.0 and q95.min() == 0.0
    assert np.mean(q95[ridge] > 0.3) > 0.5
    assert np.array_equal(route_costs.threshold_terrain_measure(bathy.terrain_slope, trav, 1.0),
                          np.clip(bathy.terrain_slope / bathy.terrain_slope[trav].max(), 0, 1))
    with pytest.raises(ValueError, match="quantile"):
        route_costs.threshold_terrain_measure(bathy.terrain_slope, trav, 0.0)


def test_information_is_the_gradient_over_the_sonar_and_map_variances():
    # 0.1 m/m, sonar 0.2 m every 0.15 m (66.7 pings a 10 m cell), map 0.45 m correlated over 20 m
    # (one independent error a cell): I = 0.01 / (0.04 / 66.7 + 0.2025 / 1).
    info = route_costs.cells_information_per_m2(np.array([0.01]), cell_m=10.0, sonar_sigma_m=0.2, map_sigma_m=0.45,
                                                map_error_length_m=20.0, ping_spacing_m=0.15)
    assert info[0] == pytest.approx(0.01 / (0.04 / (10 / 0.15) + 0.2025))
    # A map error correlated over 2.5 m averages over 4 per cell; a white one like the sonar.
    short = route_costs.cells_information_per_m2(np.array([0.01]), cell_m=10.0, sonar_sigma_m=0.2, map_sigma_m=0.45,
                                                 map_error_length_m=2.5, ping_spacing_m=0.15)
    assert short[0] == pytest.approx(0.01 / (0.04 / (10 / 0.15) + 0.2025 / 4))
    white = route_costs.cells_information_per_m2(np.array([0.01]), cell_m=10.0, sonar_sigma_m=0.2, map_sigma_m=0.45,
                                                 map_error_length_m=0.0, ping_spacing_m=0.15)
    assert white[0] == pytest.approx(0.01 / ((0.04 + 0.2025) / (10 / 0.15)))
    # One half where a crossing alone gives sigma_ref, 0 on flat floor, below 1 always.
    payoff = route_costs.information_payoff(np.array([0.0, 1 / 25.0, 1e9]), 5.0)
    assert payoff[0] == 0.0 and payoff[1] == pytest.approx(0.5) and 0.999 < payoff[2] < 1.0


# --- a payoff that pays off on survey maps ----------------------------------------------------------
def test_survey_profile_route_visits_a_gentle_ridge_beside_a_flat_line():
    """The issue's test: one informative ridge beside a flat straight line. The paper's payoff
    (peak-normalised slope > alpha) does not see it on a map with a quay wall; the survey
    profile's information payoff and the quantile-normalised threshold do."""
    bathy = ridge_and_wall_map()
    assert profile_kind(bathy) == "survey"
    start_en, goal_en = (50.0, 250.0), (950.0, 250.0)  # row 25, 900 m apart
    shortest = plan_shortest_route(bathy, start_en, goal_en, vehicle_depth_m=DEPTH_M, params=profile_planner(bathy))
    assert shortest.length_m == pytest.approx(900.0) and len(shortest.waypoints_en_m) == 2
    ridge_rows = np.arange(34, 43)  # within 4.5 cells of the ridge's crest (row 38)

    def ridge_cells(route) -> int:
        return int(np.isin(route.cells_rc[:, 0], ridge_rows).sum())

    paper = plan_route(bathy, start_en, goal_en, vehicle_depth_m=DEPTH_M,
                       params=profile_planner(bathy, payoff="threshold", terrain_quantile=1.0))
    assert ridge_cells(paper) == 0
    for params in (profile_planner(bathy), profile_planner(bathy, payoff="threshold")):
        aware = plan_route(bathy, start_en, goal_en, vehicle_depth_m=DEPTH_M, params=params)
        assert ridge_cells(aware) >= 50, params.payoff  # along the ridge, not just across it
        assert aware.cells_rc[:, 0].min() >= 20  # and not to the wall
        assert 900.0 < aware.length_m <= 1.5 * 900.0


# --- hazard margins ---------------------------------------------------------------------------------
def test_hazard_distance_is_to_the_nearest_hazard_cells_edge():
    trav = np.ones((7, 9), dtype=bool)
    trav[3, 4] = False
    d = route_costs.hazard_distance_m(trav, 10.0)
    assert d[3, 4] == 0.0
    assert d[3, 5] == pytest.approx(5.0) and d[3, 6] == pytest.approx(15.0)  # half a cell, then 1.5
    assert d[2, 5] == pytest.approx((math.sqrt(2) - 0.5) * 10.0)
    assert d[3, 0] == pytest.approx(5.0)  # the grid's edge is a hazard too
    soft = route_costs.hazard_soft_cost(np.array([10.0, 20.0, 30.0, 40.0]), margin_m=10.0, soft_width_m=20.0,
                                        soft_cost=0.5)
    assert soft.tolist() == pytest.approx([0.5, 0.25, 0.0, 0.0])


def island_map() -> BathymetryMap:
    """Open water 20 m deep, 50 x 80 cells, with a shoal island (1 m deep) on the straight line."""
    depth = np.full((50, 80), 20.0)
    rows, cols = np.indices(depth.shape)
    depth[np.hypot(rows - 25, cols - 40) < 6] = 1.0
    return survey_map(depth)


def dense_points_rc(bathy: BathymetryMap, waypoints_en_m: np.ndarray, step_m: float = 1.0) -> np.ndarray:
    points = []
    for a, b in zip(waypoints_en_m[:-1], waypoints_en_m[1:]):
        n = max(2, int(math.ceil(np.hypot(*(b - a)) / step_m)) + 1)
        points.append(a + np.linspace(0, 1, n)[:, None] * (b - a))
    en = np.concatenate(points)
    return np.column_stack([(en[:, 1] - bathy.north0_m) / bathy.cell_m, (en[:, 0] - bathy.east0_m) / bathy.cell_m])


@pytest.mark.parametrize("margin_m", [0.0, 20.0, 45.0])
def test_route_never_comes_closer_to_a_hazard_than_the_hard_margin(margin_m):
    bathy = island_map()
    trav = bathy.traversable(DEPTH_M + 2.0)
    hazard = route_costs.hazard_distance_m(trav, CELL_M)
    start_en, goal_en = (100.0, 250.0), (700.0, 250.0)  # both 30 cells from the island's centre
    for plan in (plan_route, plan_shortest_route):
        params = profile_planner(bathy, hazard_margin_m=margin_m, hazard_soft_m=0.0)
        route = plan(bathy, start_en, goal_en, vehicle_depth_m=DEPTH_M, params=params)
        cells_d = hazard[route.cells_rc[:, 0], route.cells_rc[:, 1]]
        assert cells_d.min() >= margin_m and route.min_hazard_distance_m == cells_d.min()
        # The flown polyline too: every point of it lies in a cell that keeps the margin.
        rc = np.rint(dense_points_rc(bathy, route.waypoints_en_m)).astype(int)
        assert hazard[rc[:, 0], rc[:, 1]].min() >= margin_m, plan.__name__
    # With no margin the shortest route skirts the island's edge; 45 m keeps it off.
    if margin_m == 0.0:
        assert route.min_hazard_distance_m < 10.0


def test_soft_cost_keeps_routes_off_walls_where_that_is_cheap():
    bathy = island_map()
    start_en, goal_en = (100.0, 250.0), (700.0, 250.0)
    hard = plan_shortest_route(bathy, start_en, goal_en, vehicle_depth_m=DEPTH_M,
                               params=profile_planner(bathy, hazard_margin_m=10.0, hazard_soft_m=0.0))
    soft = plan_shortest_route(bathy, start_en, goal_en, vehicle_depth_m=DEPTH_M,
                               params=profile_planner(bathy, hazard_margin_m=10.0, hazard_soft_m=40.0))
    assert soft.min_hazard_distance_m > hard.min_hazard_distance_m + 10.0
    assert soft.length_m < 1.2 * hard.length_m


def test_start_inside_the_margin_is_left_the_steepest_way_and_a_narrow_channel_is_refused():
    bathy = island_map()
    params = profile_planner(bathy, hazard_margin_m=30.0, hazard_soft_m=0.0)
    trav = bathy.traversable(DEPTH_M + 2.0)
    hazard = route_costs.hazard_distance_m(trav, CELL_M)
    start_en = (330.0, 250.0)  # one cell west of the island's edge
    route = plan_route(bathy, start_en, (700.0, 250.0), vehicle_depth_m=DEPTH_M, params=params)
    d = hazard[route.cells_rc[:, 0], route.cells_rc[:, 1]]
    first_clear = int(np.argmax(d >= 30.0))
    assert np.all(np.diff(d[: first_clear + 1]) > 0)  # straight out, farther from the island each step
    assert np.all(d[first_clear:] >= 30.0)
    # A channel 5 cells wide: no cell is 30 m from both banks.
    depth = np.full((40, 60), 1.0)
    depth[18:23, :] = 20.0
    channel = survey_map(depth)
    with pytest.raises(PlanningError, match=r"start \(50, 200\) is 25\.0 m from the nearest hazard, inside the hazard "
                                            r"margin of 30 m, in water too narrow"):
        plan_route(channel, (50.0, 200.0), (550.0, 200.0), vehicle_depth_m=DEPTH_M,
                   params=profile_planner(channel, hazard_margin_m=30.0))
    # Without the margin it plans (the refusal names the margin as the reason).
    plan_route(channel, (50.0, 200.0), (550.0, 200.0), vehicle_depth_m=DEPTH_M,
               params=profile_planner(channel, hazard_margin_m=0.0))


def test_unreachable_goal_names_the_hazard_margin():
    depth = np.full((40, 60), 20.0)
    depth[:, 28:32] = 1.0
    depth[18:22, 28:32] = 20.0  # a 40 m gap in a breakwater
    bathy = survey_map(depth)
    params = profile_planner(bathy, hazard_margin_m=25.0)
    with pytest.raises(PlanningError, match=r"goal unreachable .* keeping 25 m from hazards \(the hazard margin\)"):
        plan_shortest_route(bathy, (100.0, 200.0), (500.0, 200.0), vehicle_depth_m=DEPTH_M, params=params)
    route = plan_shortest_route(bathy, (100.0, 200.0), (500.0, 200.0), vehicle_depth_m=DEPTH_M,
                                params=profile_planner(bathy, hazard_margin_m=10.0))
    assert route.min_hazard_distance_m >= 10.0


# --- recovery routes --------------------------------------------------------------------------------
def test_recovery_route_goes_over_the_nearest_informative_terrain_first():
    bathy = ridge_and_wall_map()
    params = profile_planner(bathy)
    start_en, goal_en = (50.0, 250.0), (950.0, 250.0)
    info = cell_information_per_m2(bathy, params)
    sigma_m = 10.0  # the ridge's flanks give ~7.5 m a crossing; the wall 21 cells south 1.6 m
    via = nearest_informative_en_m(bathy, start_en, vehicle_depth_m=DEPTH_M, params=params, sigma_m=sigma_m)
    row, col = (int(v) for v in bathy.nearest_cell(*via))
    assert info[row - 1 : row + 2, col - 1 : col + 2].mean() >= 1 / sigma_m**2
    assert 31 <= row <= 45  # on the ridge's flanks, not at the wall 21 cells south
    route = plan_recovery_route(bathy, start_en, goal_en, vehicle_depth_m=DEPTH_M, params=params, sigma_m=sigma_m)
    assert route.via_en_m == via
    assert np.any(np.all(np.isclose(route.waypoints_en_m, via), axis=1))
    assert tuple(route.waypoints_en_m[0]) == start_en and tuple(route.waypoints_en_m[-1]) == goal_en
    # Nothing gives 1 m in one crossing of this gentle seafloor: a clear refusal.
    with pytest.raises(PlanningError, match="no informative terrain on the map 'survey' gives 1 m in one crossing"):
        nearest_informative_en_m(bathy, start_en, vehicle_depth_m=DEPTH_M, params=params, sigma_m=1.0)


def test_planner_parameters_are_validated():
    for name, value in (("payoff", "fisher"), ("terrain_quantile", 0.0), ("terrain_quantile", 1.5),
                        ("information_sigma_m", 0.0), ("hazard_margin_m", -1.0), ("hazard_soft_m", math.nan),
                        ("sonar_sigma_m", 0.0), ("ping_spacing_m", math.inf)):
        with pytest.raises(ValueError, match=name):
            PlannerParams(**{name: value})
