"""The exact fast MDP solver (autopilot.mdp_solvers, solver="sweep") against the reference.

Random small grids, every discount from heavy (circling beats the goal almost everywhere) to
gamma = 1, corner cutting on and off, obstacles and unreachable pockets: values to 1e-6 and the
same policy (hill-climbing route) as reference_value_iteration.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("numba")

from autopilot import mdp_solvers  # noqa: E402
from autopilot.planner import (  # noqa: E402
    PlannerParams,
    PlanningError,
    greedy_route,
    payoff_grid,
    reference_value_iteration,
    resolve_solver,
    solve_values,
)


def random_problem(rng, shape, obstacle_fraction):
    traversable = rng.random(shape) >= obstacle_fraction
    free = np.argwhere(traversable)
    goal = tuple(int(v) for v in free[rng.integers(len(free))])
    return rng.random(shape), traversable, goal


def assert_values_equal(actual, expected, atol):
    np.testing.assert_array_equal(np.isfinite(actual), np.isfinite(expected))
    finite = np.isfinite(expected)
    np.testing.assert_allclose(actual[finite], expected[finite], rtol=0.0, atol=atol)


def route_or_error(values, payoff, traversable, start, goal, corner):
    try:
        return greedy_route(values, payoff, traversable, start, goal, allow_corner_cutting=corner).tolist()
    except PlanningError as exc:
        return str(exc).split(" after")[0]


CASES = [(gamma, seed) for gamma in (0.3, 0.5, 0.7, 0.9, 0.95, 0.99, 1.0) for seed in range(12)]


@pytest.mark.parametrize(("gamma", "seed"), CASES)
def test_sweep_solver_equals_reference_value_iteration(gamma, seed):
    rng = np.random.default_rng(1000 * seed + int(gamma * 100))
    shape = (int(rng.integers(3, 11)), int(rng.integers(3, 11)))
    terrain, traversable, goal = random_problem(rng, shape, float(rng.uniform(0.0, 0.35)))
    params = PlannerParams(
        gamma=gamma,
        lambda_goal=float(rng.choice([1.0, 10.0, 100.0])),  # a weak goal: circling wins far away
        lambda_cost=float(rng.choice([1.0, 0.5, 0.2])),
        allow_corner_cutting=bool(seed % 2),
        tolerance=1e-11,
        solver="sweep",
    )
    payoff = payoff_grid(terrain, goal, params)
    expected = reference_value_iteration(payoff, traversable, goal, params)
    actual = solve_values(payoff, traversable, goal, params)
    assert_values_equal(actual, expected, atol=1e-6)
    # The exact policy-iteration path gives the same fixed point.
    forced, _, _ = mdp_solvers.solve(
        payoff, traversable, goal, gamma=gamma, lambda_goal=params.lambda_goal,
        allow_corner_cutting=params.allow_corner_cutting, force_policy_iteration=True,
    )
    assert_values_equal(forced, expected, atol=1e-6)
    # Same policy: hill climbing from every reachable cell takes the same moves (or fails the
    # same way, e.g. by circling) on the reference values and on ours.
    for start in map(tuple, np.argwhere(np.isfinite(expected))):
        assert route_or_error(actual, payoff, traversable, start, goal, params.allow_corner_cutting) == route_or_error(
            expected, payoff, traversable, start, goal, params.allow_corner_cutting
        )


def test_circling_optimal_cells_get_the_circling_value():
    # A strong ridge far from a weak goal: the optimal policy bounces over the ridge forever.
    rows, cols = 5, 40
    terrain = np.zeros((rows, cols))
    terrain[:, 30:32] = 1.0
    traversable = np.ones((rows, cols), bool)
    goal = (2, 0)
    params = PlannerParams(gamma=0.9, lambda_goal=1.0, tolerance=1e-12, solver="sweep")
    payoff = payoff_grid(terrain, goal, params)
    values = solve_values(payoff, traversable, goal, params)
    expected = reference_value_iteration(payoff, traversable, goal, params)
    assert_values_equal(values, expected, atol=1e-6)
    # On the ridge, R = 1 - 1 = 0 and each bounce costs 1: V = -gamma / (1 - gamma).
    assert values[2, 30] == pytest.approx(-0.9 / 0.1, abs=1e-9)


def test_larger_grid_matches_value_iteration_and_dijkstra():
    rng = np.random.default_rng(5)
    terrain, traversable, goal = random_problem(rng, (60, 70), 0.25)
    for gamma in (0.95, 1.0):
        params = PlannerParams(gamma=gamma, tolerance=1e-10)
        payoff = payoff_grid(terrain, goal, params)
        reference = solve_values(payoff, traversable, goal, PlannerParams(gamma=gamma, tolerance=1e-10, solver="value_iteration"))
        fast = solve_values(payoff, traversable, goal, PlannerParams(gamma=gamma, solver="sweep"))
        assert_values_equal(fast, reference, atol=1e-6)
    dijkstra = solve_values(payoff, traversable, goal, PlannerParams(solver="dijkstra"))
    assert_values_equal(fast, dijkstra, atol=1e-9)


def test_auto_solver_choice():
    assert resolve_solver(PlannerParams(gamma=0.99), (10, 10)) == "sweep"
    assert resolve_solver(PlannerParams(), (100, 100)) == "dijkstra"
    assert resolve_solver(PlannerParams(), (1000, 1000)) == "sweep"
    with pytest.raises(ValueError, match="solver"):
        PlannerParams(solver="dijkstra", gamma=0.9)
    with pytest.raises(ValueError, match="solver"):
        PlannerParams(solver="bogus")


def test_numba_route_equals_python_hill_climbing():
    rng = np.random.default_rng(11)
    terrain, traversable, goal = random_problem(rng, (40, 50), 0.2)
    params = PlannerParams(solver="sweep")
    payoff = payoff_grid(terrain, goal, params)
    values = solve_values(payoff, traversable, goal, params)
    mask = mdp_solvers.legal_move_masks(traversable, goal[0], goal[1], False)
    for start in map(tuple, np.argwhere(np.isfinite(values))[::37]):
        cells, status = mdp_solvers.greedy_route_cells(values, payoff, mask, start[0], start[1], goal[0], goal[1], 1e-9)
        assert status == 0
        np.testing.assert_array_equal(cells, greedy_route(values, payoff, traversable, start, goal))
