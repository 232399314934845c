"""Tests of the localization-aware planner (autopilot/planner.py)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from autopilot.planner import (
    MOVES_DRDC,
    PlannerParams,
    PlanningError,
    greedy_route,
    merge_straight_runs,
    payoff_grid,
    plan_route,
    plan_shortest_route,
    reference_value_iteration,
    shortest_path_values,
    simplify_route,
    solve_values,
    value_iteration,
)
from mission.bathymetry import BathymetryMap
from mission.geodesy import Georeference

GEOREF = Georeference.local_tangent(41.15, -8.75)
VEHICLE_DEPTH_M = 20.0  # the paper's d; with the default 2 m clearance cells need >= 22 m
SQRT2 = math.sqrt(2.0)


def make_map(depth_m: np.ndarray, *, cell_m: float = 1.0, east0_m: float = 0.0, north0_m: float = 0.0) -> BathymetryMap:
    return BathymetryMap(depth_m=depth_m, cell_m=cell_m, georef=GEOREF, east0_m=east0_m, north0_m=north0_m)


def random_problem(rng: np.random.Generator, shape: tuple[int, int], obstacle_fraction: float):
    """Random M_I payoff, random obstacles, a random traversable goal."""
    traversable = rng.random(shape) >= obstacle_fraction
    free = np.argwhere(traversable)
    goal = tuple(int(v) for v in free[rng.integers(len(free))])
    return rng.random(shape), traversable, goal


def assert_values_equal(actual: np.ndarray, expected: np.ndarray, atol: float) -> None:
    np.testing.assert_array_equal(np.isfinite(actual), np.isfinite(expected))
    finite = np.isfinite(expected)
    np.testing.assert_allclose(actual[finite], expected[finite], rtol=0.0, atol=atol)


def segment_over_traversable(traversable: np.ndarray, a_rc, b_rc) -> bool:
    """Independent check: 0.01-cell samples, each in the closed square of every nearest cell."""
    rows, cols = traversable.shape
    a, b = np.asarray(a_rc, float), np.asarray(b_rc, float)
    n = max(2, int(np.hypot(*(b - a)) / 0.01) + 1)
    points = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    row_sets = (np.floor(points[:, 0] + 0.5), np.ceil(points[:, 0] - 0.5))  # both cells on a boundary
    col_sets = (np.floor(points[:, 1] + 0.5), np.ceil(points[:, 1] - 0.5))
    for r in row_sets:
        for c in col_sets:
            r_i, c_i = r.astype(int), c.astype(int)
            inside = (r_i >= 0) & (r_i < rows) & (c_i >= 0) & (c_i < cols)
            if not inside.all() or not traversable[r_i, c_i].all():
                return False
    return True


def route_rc_from_en(bathymetry: BathymetryMap, waypoints_en_m: np.ndarray) -> np.ndarray:
    return np.column_stack(
        [
            (waypoints_en_m[:, 1] - bathymetry.north0_m) / bathymetry.cell_m,
            (waypoints_en_m[:, 0] - bathymetry.east0_m) / bathymetry.cell_m,
        ]
    )


def assert_legal_cell_route(cells: np.ndarray, traversable: np.ndarray, *, corner_cutting: bool = False) -> None:
    assert traversable[cells[:, 0], cells[:, 1]].all(), "route enters a non-traversable cell"
    moves = {tuple(m) for m in MOVES_DRDC.tolist()}
    for (r, c), (r2, c2) in zip(cells[:-1], cells[1:]):
        dr, dc = r2 - r, c2 - c
        assert (dr, dc) in moves
        if dr and dc and not corner_cutting:
            assert traversable[r + dr, c] and traversable[r, c + dc], f"corner cut at {(r, c)} -> {(r2, c2)}"


def obstacle_map(rng: np.random.Generator, shape: tuple[int, int], fraction: float) -> BathymetryMap:
    """Flat 50 m seafloor with random shoals (5 m deep) and missing data."""
    depth = np.full(shape, 50.0)
    draw = rng.random(shape)
    depth[draw < fraction] = 5.0
    depth[draw < fraction / 4] = np.nan
    depth[:3, :3] = depth[-3:, -3:] = 50.0  # open water around the corners used as start/goal
    return make_map(depth)


# --- solvers ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("gamma", "seeds", "shape"),
    [(1.0, range(5), (8, 9)), (0.9, range(4), (7, 8)), (0.99, range(2), (6, 7))],
)
def test_solvers_match_reference_value_iteration(gamma: float, seeds: range, shape: tuple[int, int]) -> None:
    for seed in seeds:
        rng = np.random.default_rng(seed)
        terrain, traversable, goal = random_problem(rng, shape, obstacle_fraction=0.2)
        # A tight tolerance bounds the distance to the fixed point, γ/(1−γ)·tol, well below 1e-6.
        params = PlannerParams(
            gamma=gamma,
            tolerance=1e-9,
            lambda_cost=(1.0, 0.5)[seed % 2],
            allow_corner_cutting=seed == 1,
        )
        payoff = payoff_grid(terrain, goal, params)
        expected = reference_value_iteration(payoff, traversable, goal, params)
        assert_values_equal(solve_values(payoff, traversable, goal, params), expected, atol=1e-6)
        assert_values_equal(value_iteration(payoff, traversable, goal, params).values, expected, atol=1e-6)
        assert expected[goal] == params.lambda_goal
        assert np.all(expected[~traversable] == -np.inf)


@pytest.mark.parametrize("gamma", [0.5, 0.7])
def test_solvers_match_reference_when_circling_beats_the_goal(gamma: float) -> None:
    # A weak, heavily discounted goal: far cells prefer circling over informative cells, so
    # the values are reached only in the limit (contraction), not after finitely many sweeps.
    for seed in range(3):
        rng = np.random.default_rng(50 + seed)
        terrain, traversable, goal = random_problem(rng, (10, 12), obstacle_fraction=0.05)
        params = PlannerParams(gamma=gamma, lambda_goal=1.0, tolerance=1e-10)
        payoff = payoff_grid(terrain, goal, params)
        expected = reference_value_iteration(payoff, traversable, goal, params)
        iterated = value_iteration(payoff, traversable, goal, params)
        assert iterated.sweeps > 30
        assert_values_equal(iterated.values, expected, atol=1e-6)


def test_exact_solver_equals_value_iteration_on_a_larger_grid() -> None:
    rng = np.random.default_rng(7)
    terrain, traversable, goal = random_problem(rng, (60, 70), obstacle_fraction=0.25)
    params = PlannerParams()
    payoff = payoff_grid(terrain, goal, params)
    exact = shortest_path_values(payoff, traversable, goal, params)
    iterated = value_iteration(payoff, traversable, goal, params)
    assert_values_equal(iterated.values, exact, atol=1e-9)
    assert (~np.isfinite(exact) & traversable).any(), "the test should include unreachable pockets"


def test_payoff_follows_algorithm_1() -> None:
    terrain = np.array([[0.0, 0.3, 0.5], [1.0, 0.31, 0.9]])
    payoff = payoff_grid(terrain, (1, 2), PlannerParams(alpha=0.3, lambda_cost=1.0, lambda_goal=100.0))
    np.testing.assert_allclose(payoff, [[-1.0, -1.0, -0.5], [0.0, 0.31 - 1.0, 100.0]])


def test_exact_solver_rejects_payoff_that_makes_moves_free() -> None:
    traversable = np.ones((3, 3), dtype=bool)
    payoff = np.full((3, 3), 1.0)  # ||δ|| − R = 0 for a straight move
    with pytest.raises(ValueError, match="cost"):
        shortest_path_values(payoff, traversable, (0, 0), PlannerParams())


def test_value_iteration_raises_when_sweeps_run_out() -> None:
    traversable = np.ones((5, 30), dtype=bool)
    payoff = payoff_grid(np.zeros((5, 30)), (0, 0), PlannerParams())
    with pytest.raises(PlanningError, match="did not converge in 10 sweeps"):
        value_iteration(payoff, traversable, (0, 0), PlannerParams(max_sweeps=10))


# --- routes on simple maps ----------------------------------------------------------------------
@pytest.mark.parametrize("gamma", [1.0, 0.99])
def test_flat_map_route_is_a_shortest_route(gamma: float) -> None:
    flat = make_map(np.full((20, 30), 50.0))
    params = PlannerParams(gamma=gamma)
    aware = plan_route(flat, (0.0, 0.0), (10.0, 4.0), vehicle_depth_m=VEHICLE_DEPTH_M, params=params)
    shortest = plan_shortest_route(flat, (0.0, 0.0), (10.0, 4.0), vehicle_depth_m=VEHICLE_DEPTH_M, params=params)
    assert aware.planner == "localization-aware" and shortest.planner == "shortest"
    assert aware.length_m == pytest.approx(shortest.length_m, abs=1e-9)
    assert shortest.length_m == pytest.approx(6.0 + 4.0 * SQRT2, abs=1e-9)  # octile distance
    # Line of sight over open water: the baseline is the straight segment.
    np.testing.assert_allclose(shortest.waypoints_en_m, [[0.0, 0.0], [10.0, 4.0]])
    # Ties between equally good moves go to the first in eq. 8's order (E before NE).
    expected_cells = [[0, c] for c in range(7)] + [[r, 6 + r] for r in range(1, 5)]
    np.testing.assert_array_equal(aware.cells_rc, expected_cells)
    np.testing.assert_array_equal(shortest.cells_rc, expected_cells)


def test_waypoints_are_local_metres_with_actual_endpoints() -> None:
    bathymetry = make_map(np.full((30, 40), 50.0), cell_m=5.0, east0_m=100.0, north0_m=-50.0)
    start_en_m, goal_en_m = (101.7, -48.2), (290.9, 60.4)  # off the node lattice
    route = plan_route(bathymetry, start_en_m, goal_en_m, vehicle_depth_m=VEHICLE_DEPTH_M)
    np.testing.assert_allclose(route.waypoints_en_m[0], start_en_m)
    np.testing.assert_allclose(route.waypoints_en_m[-1], goal_en_m)
    np.testing.assert_array_equal(route.cells_rc[0], [0, 0])
    np.testing.assert_array_equal(route.cells_rc[-1], [22, 38])
    # 22 diagonal and 16 straight moves of 5 m.
    assert route.length_m == pytest.approx(5.0 * (16 + 22 * SQRT2), abs=1e-9)
    assert route.values is not None and route.values[22, 38] == PlannerParams().lambda_goal


def test_start_and_goal_in_the_same_cell() -> None:
    flat = make_map(np.full((10, 10), 50.0))
    route = plan_route(flat, (3.1, 3.2), (2.9, 2.8), vehicle_depth_m=VEHICLE_DEPTH_M)
    np.testing.assert_array_equal(route.cells_rc, [[3, 3]])
    np.testing.assert_allclose(route.waypoints_en_m, [[3.1, 3.2], [2.9, 2.8]])
    assert route.length_m == 0.0


@pytest.mark.parametrize("seed", range(6))
def test_routes_stay_over_traversable_cells_without_cutting_corners(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    bathymetry = obstacle_map(rng, (40, 50), fraction=0.2)
    traversable = bathymetry.traversable(VEHICLE_DEPTH_M + 2.0)
    start_en, goal_en = (0.0, 0.0), (49.0, 39.0)
    corner_cutting = seed % 3 == 2
    params = PlannerParams(allow_corner_cutting=corner_cutting)
    for plan in (plan_route, plan_shortest_route):
        route = plan(bathymetry, start_en, goal_en, vehicle_depth_m=VEHICLE_DEPTH_M, params=params)
        assert_legal_cell_route(route.cells_rc, traversable, corner_cutting=corner_cutting)
        steps = np.diff(route.cells_rc, axis=0)
        assert route.length_m == pytest.approx(np.hypot(steps[:, 0], steps[:, 1]).sum())
        if not corner_cutting:
            points = route_rc_from_en(bathymetry, route.waypoints_en_m)
            for a, b in zip(points[:-1], points[1:]):
                assert segment_over_traversable(traversable, a, b), f"{plan.__name__}: {a} -> {b} not clear"


def test_shortest_route_is_optimal_among_obstacles() -> None:
    rng = np.random.default_rng(5)
    bathymetry = obstacle_map(rng, (30, 30), fraction=0.2)
    traversable = bathymetry.traversable(VEHICLE_DEPTH_M + 2.0)
    free = np.argwhere(traversable)
    start_rc, goal_rc = tuple(free[0]), tuple(free[-1])
    route = plan_shortest_route(
        bathymetry, (start_rc[1], start_rc[0]), (goal_rc[1], goal_rc[0]), vehicle_depth_m=VEHICLE_DEPTH_M
    )
    # Cost ||δ|| per move: reference VI with zero payoff gives λ_G − (shortest length).
    params = PlannerParams()
    payoff = np.zeros(traversable.shape)
    values = reference_value_iteration(payoff, traversable, goal_rc, params)
    assert route.length_m == pytest.approx(params.lambda_goal - values[start_rc], abs=1e-9)


def test_informative_ridge_attracts_the_route() -> None:
    rows, cols = 40, 80
    north = np.arange(rows)[:, None] * np.ones((1, cols))
    depth = 50.0 - 20.0 * np.exp(-((north - 30.0) ** 2) / (2 * 3.0**2))  # ridge 15 m north of the line
    bathymetry = make_map(depth)
    start_en, goal_en = (5.0, 15.0), (75.0, 15.0)
    aware = plan_route(bathymetry, start_en, goal_en, vehicle_depth_m=VEHICLE_DEPTH_M)
    shortest = plan_shortest_route(bathymetry, start_en, goal_en, vehicle_depth_m=VEHICLE_DEPTH_M)
    informative = bathymetry.terrain_variation > PlannerParams().alpha

    def informative_cells(route) -> int:
        return int(informative[route.cells_rc[:, 0], route.cells_rc[:, 1]].sum())

    assert shortest.length_m == pytest.approx(70.0)
    assert aware.length_m > shortest.length_m
    assert informative_cells(aware) > informative_cells(shortest) + 20
    assert len(aware.waypoints_en_m) > len(shortest.waypoints_en_m) == 2


# --- errors -------------------------------------------------------------------------------------
def paper_like_map() -> BathymetryMap:
    depth = np.full((40, 80), 50.0)
    depth[22:29, 57:64] = 5.0  # a shoal ring around the goal (60, 25)
    depth[24:27, 59:62] = 50.0
    return make_map(depth)


def test_walled_off_goal_raises_planning_error() -> None:
    bathymetry = paper_like_map()
    expected = "no route from (15, 15) to (60, 25): goal unreachable at vehicle depth 20.0 m + clearance 2.0 m"
    for plan in (plan_route, plan_shortest_route):
        with pytest.raises(PlanningError) as info:
            plan(bathymetry, (15.0, 15.0), (60.0, 25.0), vehicle_depth_m=VEHICLE_DEPTH_M)
        assert str(info.value) == expected
        assert isinstance(info.value, ValueError)


def test_start_on_land_or_too_shallow_raises() -> None:
    depth = np.full((20, 20), 50.0)
    depth[2, 3] = np.nan
    depth[5, 5] = 21.0
    bathymetry = make_map(depth)
    with pytest.raises(PlanningError, match=r"start \(3, 2\).*not traversable: no depth data"):
        plan_route(bathymetry, (3.0, 2.0), (15.0, 15.0), vehicle_depth_m=VEHICLE_DEPTH_M)
    with pytest.raises(PlanningError, match=r"start .*seafloor 21\.0 m deep, need >= 22\.0 m"):
        plan_route(bathymetry, (5.0, 5.0), (15.0, 15.0), vehicle_depth_m=VEHICLE_DEPTH_M)
    with pytest.raises(PlanningError, match=r"goal .*not traversable"):
        plan_shortest_route(bathymetry, (15.0, 15.0), (5.2, 4.9), vehicle_depth_m=VEHICLE_DEPTH_M)


def test_goal_off_map_raises() -> None:
    bathymetry = make_map(np.full((20, 20), 50.0))
    with pytest.raises(PlanningError, match=r"goal \(25, 5\) is off the map"):
        plan_route(bathymetry, (1.0, 1.0), (25.0, 5.0), vehicle_depth_m=VEHICLE_DEPTH_M)
    with pytest.raises(PlanningError, match="start must be a finite"):
        plan_route(bathymetry, (math.nan, 1.0), (5.0, 5.0), vehicle_depth_m=VEHICLE_DEPTH_M)


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("alpha", 0.0),
        ("alpha", 1.0),
        ("alpha", 1.5),
        ("gamma", 0.0),
        ("gamma", 1.01),
        ("lambda_cost", 0.0),
        ("lambda_cost", -1.0),  # section 5.2's printed value
        ("lambda_cost", 1.5),
        ("lambda_goal", 0.0),
        ("clearance_m", -0.5),
        ("tolerance", 0.0),
        ("max_sweeps", 0),
        ("simplify_tolerance_cells", math.nan),
    ],
)
def test_invalid_params_are_rejected_by_name(name: str, value: float) -> None:
    with pytest.raises(ValueError, match=rf"^{name} must be .*got {value!r}"):
        PlannerParams(**{name: value})


def test_params_are_keyword_only_and_frozen() -> None:
    with pytest.raises(TypeError):
        PlannerParams(0.3)  # type: ignore[misc]
    with pytest.raises(AttributeError):
        PlannerParams().gamma = 0.5  # type: ignore[misc]


# --- the discount pathology ---------------------------------------------------------------------
def long_map_with_bump_near_start() -> BathymetryMap:
    rows, cols = 30, 400
    north, east = np.mgrid[0:rows, 0:cols]
    depth = 50.0 - 15.0 * np.exp(-((east - 380.0) ** 2 + (north - 15.0) ** 2) / (2 * 3.0**2))
    return make_map(depth)


def test_discount_makes_a_far_goal_invisible() -> None:
    # 385 moves from the goal, γⁿ λ_G is ~2: circling over the bump (1 per move instead of 2)
    # is worth more to the discounted problem than arriving, so the policy never leaves it.
    bathymetry = long_map_with_bump_near_start()
    start_en, goal_en = (390.0, 15.0), (5.0, 15.0)
    with pytest.raises(PlanningError, match=r"invisible beyond 110 cells \(110 m\).*at least 385 cells"):
        plan_route(bathymetry, start_en, goal_en, vehicle_depth_m=VEHICLE_DEPTH_M, params=PlannerParams(gamma=0.99))
    route = plan_route(bathymetry, start_en, goal_en, vehicle_depth_m=VEHICLE_DEPTH_M, params=PlannerParams(gamma=1.0))
    np.testing.assert_array_equal(route.cells_rc[-1], [15, 5])


def test_discount_horizon_matches_the_solved_policy() -> None:
    """The refusal's horizon is the discounted problem's own: from just inside it the value
    iteration's policy reaches the goal, from a few cells beyond it the policy circles (the
    solver is run directly, without the up-front check)."""
    from autopilot.planner import discount_horizon_moves

    params = PlannerParams(gamma=0.99)
    horizon = discount_horizon_moves(params, best_payoff=0.0)  # M_I = 1 cells: R = 1 - lambda_c
    assert horizon == pytest.approx(math.log(0.99 / 2.98) / math.log(0.99))  # 109.6 moves
    assert discount_horizon_moves(PlannerParams(gamma=1.0), 0.0) == math.inf
    assert discount_horizon_moves(params, best_payoff=-1.0) == math.inf  # flat: no cheaper cycle
    bathymetry = long_map_with_bump_near_start()
    trav = bathymetry.traversable(VEHICLE_DEPTH_M + params.clearance_m)
    for goal_col, circles in ((380 - 100, False), (380 - 125, True)):
        goal = (15, goal_col)
        payoff = payoff_grid(bathymetry.terrain_variation, goal, params)
        values = solve_values(payoff, trav, goal, params)
        if circles:
            with pytest.raises(PlanningError, match="cycles"):
                greedy_route(values, payoff, trav, (15, 380), goal, allow_corner_cutting=False)
        else:
            cells = greedy_route(values, payoff, trav, (15, 380), goal, allow_corner_cutting=False)
            assert tuple(cells[-1]) == goal


def test_discount_without_a_cheaper_cycle_still_reaches_a_far_goal() -> None:
    # On perfectly flat ground every cycle costs as much per move as the way home, so the
    # discounted policy is still right; the pathology needs informative terrain (above).
    flat = make_map(np.full((30, 400), 50.0))
    route = plan_route(flat, (390.0, 15.0), (5.0, 15.0), vehicle_depth_m=VEHICLE_DEPTH_M, params=PlannerParams(gamma=0.99))
    assert route.length_m == pytest.approx(385.0)


# --- route collapse -----------------------------------------------------------------------------
def test_merge_straight_runs_keeps_exactly_the_corners() -> None:
    cells = np.array([[0, 0], [0, 1], [0, 2], [1, 3], [2, 4], [3, 4], [4, 4]])
    np.testing.assert_array_equal(merge_straight_runs(cells), [0, 2, 4, 6])
    np.testing.assert_array_equal(merge_straight_runs(cells[:2]), [0, 1])


def test_simplification_never_crosses_an_obstacle() -> None:
    traversable = np.ones((10, 10), dtype=bool)
    traversable[0:8, 5] = False  # a wall with a gap at the top
    cells = np.array([[r, 2] for r in range(0, 9)] + [[8, c] for c in range(3, 8)] + [[r, 8] for r in range(7, -1, -1)])
    assert_legal_cell_route(cells, traversable)
    for tolerance in (0.0, 1.0, math.inf):
        kept = simplify_route(cells, traversable, tolerance_cells=tolerance)
        assert kept[0] == 0 and kept[-1] == len(cells) - 1
        for a, b in zip(cells[kept[:-1]], cells[kept[1:]]):
            assert segment_over_traversable(traversable, a, b)
    np.testing.assert_array_equal(simplify_route(cells, traversable, tolerance_cells=0.0), merge_straight_runs(cells))


@pytest.mark.parametrize("seed", range(4))
def test_collapsed_route_keeps_endpoints_and_information(seed: int) -> None:
    rng = np.random.default_rng(200 + seed)
    rows, cols = 50, 60
    north, east = np.mgrid[0:rows, 0:cols]
    depth = 50.0 + np.zeros((rows, cols))
    for _ in range(4):  # random hills, some too shallow to cross
        r0, c0, height = rng.uniform(0, rows), rng.uniform(0, cols), rng.uniform(10, 40)
        depth -= height * np.exp(-((north - r0) ** 2 + (east - c0) ** 2) / (2 * rng.uniform(2, 6) ** 2))
    bathymetry = make_map(depth)
    traversable = bathymetry.traversable(VEHICLE_DEPTH_M + 2.0)
    free = np.argwhere(traversable)
    start_rc, goal_rc = free[rng.integers(len(free))], free[rng.integers(len(free))]
    start_en = (start_rc[1] + rng.uniform(-0.4, 0.4), start_rc[0] + rng.uniform(-0.4, 0.4))
    goal_en = (goal_rc[1] + rng.uniform(-0.4, 0.4), goal_rc[0] + rng.uniform(-0.4, 0.4))
    route = plan_route(bathymetry, start_en, goal_en, vehicle_depth_m=VEHICLE_DEPTH_M)
    np.testing.assert_allclose(route.waypoints_en_m[0], start_en)
    np.testing.assert_allclose(route.waypoints_en_m[-1], goal_en)
    points = route_rc_from_en(bathymetry, route.waypoints_en_m)
    for a, b in zip(points[:-1], points[1:]):
        assert segment_over_traversable(traversable, a, b)
    # Douglas–Peucker at 1 cell: every route cell stays within 1 cell of the polyline (plus the
    # up-to-half-diagonal shift of the actual endpoints from their cells).
    for cell in route.cells_rc:
        distances = [_point_segment_distance(cell, a, b) for a, b in zip(points[:-1], points[1:])]
        assert min(distances) <= 1.0 + 0.75


def test_collapsed_segments_are_clear_on_random_small_maps() -> None:
    # Dense obstacles and endpoints anywhere in their cells: the hop from the actual start or
    # goal to the next waypoint is where a careless collapse would cross a shoal corner.
    rng = np.random.default_rng(11)
    planned = 0
    for _ in range(200):
        depth = np.full((6, 8), 50.0)
        depth[rng.random((6, 8)) < 0.3] = 5.0
        bathymetry = make_map(depth)
        traversable = bathymetry.traversable(VEHICLE_DEPTH_M + 2.0)
        free = np.argwhere(traversable)
        start_rc, goal_rc = free[rng.integers(len(free))], free[rng.integers(len(free))]
        start_en = (start_rc[1] + rng.uniform(-0.49, 0.49), start_rc[0] + rng.uniform(-0.49, 0.49))
        goal_en = (goal_rc[1] + rng.uniform(-0.49, 0.49), goal_rc[0] + rng.uniform(-0.49, 0.49))
        for plan in (plan_route, plan_shortest_route):
            try:
                route = plan(bathymetry, start_en, goal_en, vehicle_depth_m=VEHICLE_DEPTH_M)
            except PlanningError as exc:
                assert str(exc).startswith("no route")
                continue
            planned += 1
            np.testing.assert_allclose(route.waypoints_en_m[[0, -1]], [start_en, goal_en])
            assert_legal_cell_route(route.cells_rc, traversable)
            points = route_rc_from_en(bathymetry, route.waypoints_en_m)
            for a, b in zip(points[:-1], points[1:]):
                assert segment_over_traversable(traversable, a, b), f"{plan.__name__}: {a} -> {b}"
    assert planned > 200


def _point_segment_distance(p, a, b) -> float:
    p, a, b = (np.asarray(v, float) for v in (p, a, b))
    ab = b - a
    t = 0.0 if not ab.any() else float(np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0))
    return float(np.hypot(*(p - a - t * ab)))


# --- performance --------------------------------------------------------------------------------
def test_large_grid_is_fast() -> None:
    rng = np.random.default_rng(3)
    n = 250
    north, east = np.mgrid[0:n, 0:n]
    depth = 50.0 + np.zeros((n, n))
    for _ in range(30):
        r0, c0 = rng.uniform(0, n, size=2)
        depth -= rng.uniform(5, 35) * np.exp(-((north - r0) ** 2 + (east - c0) ** 2) / (2 * rng.uniform(3, 15) ** 2))
    bathymetry = make_map(depth)
    _ = bathymetry.terrain_variation  # a map property, computed once per map
    traversable = bathymetry.traversable(VEHICLE_DEPTH_M + 2.0)
    free = np.argwhere(traversable)
    start_rc, goal_rc = free[0], free[-1]
    t0 = time.perf_counter()
    route = plan_route(bathymetry, (start_rc[1], start_rc[0]), (goal_rc[1], goal_rc[0]), vehicle_depth_m=VEHICLE_DEPTH_M)
    elapsed_s = time.perf_counter() - t0
    assert_legal_cell_route(route.cells_rc, traversable)
    assert elapsed_s < 1.0, f"250x250 plan took {elapsed_s:.2f} s"
