"""Localization-aware route planning on a bathymetry grid (França et al. 2015, section 4).

Pure numerical core: arrays in, arrays out, no I/O.

The problem (deterministic MDP on the map's nodes, 8 moves of eq. 8 in :data:`MOVES_DRDC`):

- Payoff (Algorithm 1): ``R = λ_G`` at the goal, ``M_I − λ_c`` where ``M_I > α``, ``−λ_c``
  elsewhere, with ``M_I`` the normalised terrain variation of eq. 4
  (:attr:`mission.bathymetry.BathymetryMap.terrain_variation`).
- Bellman equation (eq. 7): for a non-goal traversable cell ``s``,
  ``V(s) = γ · max_δ [R(s) + V(s + δ) − ||δ||₂]`` over the moves to a traversable neighbour.
  The goal is absorbing with ``V(goal) = λ_G`` (the paper initialises ``V(goal) = 100``).
  Cells shallower than vehicle depth + clearance (or without data) are never entered; a
  diagonal move may not cut the corner of such a cell unless ``allow_corner_cutting``. Cells
  that cannot reach the goal get ``V = −inf``.
- Policy (eq. 9) by hill climbing: ``δ(s) = argmax_δ [R(s) + V(s + δ) − ||δ||]``; eq. 9 prints
  ``argmax V``, which ignores the move cost that the Bellman maximum includes.

Interpretation notes:

- **λ_c is a positive cost.** Algorithm 1 and section 4 define ``0 < λ_c <= 1`` and subtract it;
  section 5.2 prints ``λ_c = −1``. With Algorithm 1's subtraction that would make every flat
  cell a +1 reward, exactly cancelling a straight move's cost: wandering would be free on flat
  ground and profitable over informative cells (with ``γ = 1`` the values would be unbounded,
  with ``γ < 1`` the best policy circles over a ridge), contradicting the purposeful routes of
  Figs. 3-4. We read it as ``λ_c = 1``.
- **γ = 1 by default.** Every move then has a strictly positive cost
  ``c(s → s') = ||δ|| − R(s) >= 1 − (1 − λ_c) = λ_c > 0`` (off the goal ``R(s) <= 1 − λ_c``;
  with ``λ_c = 1``, ``c >= 1``), so the undiscounted problem is a well-posed shortest-path
  problem, ``V(s) = λ_G − dist(s → goal)``, solved exactly by Dijkstra. The paper's "γ < 1 is
  necessary for convergence" is not needed here, and discounting is harmful: the goal's
  reward reaches ``s`` as ``γⁿ λ_G`` after ``n`` moves, while a cycle over informative cells
  (``R ≈ 0``, one unit per move instead of two on flat ground) is worth ``−γ/(1 − γ)``. With
  ``γ = 0.99`` on flat ground, arriving is worth ``−198 + 298 γⁿ``, less than circling
  (``−99``) once ``n > ~110``: beyond ~110 cells the goal is invisible and the discounted
  optimal policy circles over the nearest ridge forever (hill climbing then raises
  :class:`PlanningError`). On a map with no such cheaper cycle the discounted policy still
  reaches the goal, because wandering costs 2 per move for ever.
- **Value iteration starts from ``V = −inf`` off the goal** instead of the paper's 0. The
  fixed point is the same; the iterates are then the best values of paths that reach the goal
  within ``k`` moves, increasing monotonically, so unreachable cells stay ``−inf`` and with
  ``γ = 1`` the sweeps stop exactly once the longest optimal path is covered.
- **Route collapse.** The cell route is reduced to its corners (runs of identical moves merged,
  exact), then Douglas–Peucker with ``simplify_tolerance_cells`` (1 cell by default, which keeps
  the detours over informative terrain), a segment being accepted only if its straight line
  stays over traversable cells. The shortest-route baseline uses an infinite tolerance, i.e.
  line of sight: on open water it collapses to (start, goal). ``PlannedRoute.length_m`` is the
  length of the cell route, not of the collapsed polyline.
"""

from __future__ import annotations

import importlib.util
import logging
import math
from collections import deque
from dataclasses import replace
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.sparse import csr_matrix
from scipy import ndimage
from scipy.sparse.csgraph import dijkstra

from autopilot import route_costs
from mission.bathymetry import BathymetryMap

logger = logging.getLogger(__name__)

# solver="auto" uses the numba sweep solver (autopilot.mdp_solvers) for gamma < 1 on any grid, and
# for gamma = 1 from this many cells on (below it scipy's Dijkstra is as fast and a process that
# plans only on small maps never imports numba). Without numba: Dijkstra for gamma = 1, value
# iteration otherwise.
AUTO_SWEEP_MIN_CELLS = 200_000
_SOLVERS = ("auto", "sweep", "dijkstra", "value_iteration")
PAYOFFS = ("threshold", "information")

# The 8 moves of eq. 8 as (d_row, d_col) = (d_north, d_east), in the paper's order
# N, S, W, E, NW, NE, SE, SW; ties in the policy are broken in this order.
MOVES_DRDC: np.ndarray = np.array(
    [(1, 0), (-1, 0), (0, -1), (0, 1), (1, -1), (1, 1), (-1, 1), (-1, -1)], dtype=np.int64
)
MOVES_DRDC.setflags(write=False)
MOVE_NAMES: tuple[str, ...] = ("N", "S", "W", "E", "NW", "NE", "SE", "SW")
# Direction cost λ_M(δ) = ||δ||₂, in cells.
MOVE_LENGTHS_CELLS: np.ndarray = np.hypot(MOVES_DRDC[:, 0], MOVES_DRDC[:, 1]).astype(np.float64)
MOVE_LENGTHS_CELLS.setflags(write=False)

# Relative tolerance under which two move values count as tied (float rounding of equal sums).
_TIE_REL = 1e-9


class PlanningError(ValueError):
    """No route could be planned; the message says which input and why."""


@dataclass(frozen=True, kw_only=True)
class PlannerParams:
    """Planner settings; defaults are the paper's section 5.2 (with λ_c read as +1) and γ = 1."""

    alpha: float = 0.3  # terrain-importance threshold α on M_I, 0 < α < 1
    lambda_goal: float = 100.0  # goal payoff λ_G = V(goal)
    lambda_cost: float = 1.0  # per-cell cost λ_c, 0 < λ_c <= 1
    gamma: float = 1.0  # discount γ, 0 < γ <= 1 (see module docstring for why 1)
    # Value iteration stops when max |V_k − V_{k−1}| < tolerance; V is then within
    # γ/(1 − γ)·tolerance of the fixed point (exact for γ = 1, see solve_values).
    tolerance: float = 1e-6
    max_sweeps: int = 100_000
    clearance_m: float = 2.0  # seafloor must be at least vehicle depth + clearance
    allow_corner_cutting: bool = False
    simplify_tolerance_cells: float = 1.0  # Douglas–Peucker tolerance of the aware route
    # How eq. 7 is solved; every choice gives the same fixed point (to the tolerance):
    # "sweep": exact fast sweeping + policy iteration (autopilot.mdp_solvers, numba), any gamma;
    # "dijkstra": exact, gamma = 1 only; "value_iteration": the paper's synchronous sweeps;
    # "auto": see AUTO_SWEEP_MIN_CELLS.
    solver: Literal["auto", "sweep", "dijkstra", "value_iteration"] = "auto"
    # The terrain payoff (autopilot.route_costs): "threshold" is Algorithm 1 (M_I > alpha) with
    # M_I normalised by terrain_quantile of the traversable cells' slopes (1.0 = the paper's
    # peak); "information" is the Fisher information of a cell's crossing over the sonar and map
    # variances, counted one half at information_sigma_m (alpha and terrain_quantile unused).
    payoff: Literal["threshold", "information"] = "threshold"
    terrain_quantile: float = 1.0
    information_sigma_m: float = 1.0
    sonar_sigma_m: float = 0.5  # the filter's figures, so the payoff is in its units
    map_sigma_m: float = 0.0
    map_error_length_m: float = 0.0
    ping_spacing_m: float = 0.03  # cruise speed x sonar period (1.5 m/s at 50 Hz)
    # Hazard margins (both planners): no cell nearer than hazard_margin_m to a non-traversable
    # cell is entered (a start or goal inside it is left the steepest way out); a soft cost per
    # move, hazard_soft_cost at the margin falling to 0 over hazard_soft_m, keeps routes off
    # walls where that is cheap.
    hazard_margin_m: float = 0.0
    hazard_soft_m: float = 0.0
    hazard_soft_cost: float = 0.5

    def __post_init__(self) -> None:
        def bad(name: str, rule: str) -> ValueError:
            return ValueError(f"{name} must be {rule}, got {getattr(self, name)!r}")

        def real(name: str) -> float:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise ValueError(f"{name} must be a number, got {value!r}")
            return float(value)

        if not 0.0 < real("alpha") < 1.0:
            raise bad("alpha", "in (0, 1)")
        if not (math.isfinite(real("lambda_goal")) and self.lambda_goal > 0.0):
            raise bad("lambda_goal", "a finite number > 0")
        if not 0.0 < real("lambda_cost") <= 1.0:
            raise bad("lambda_cost", "in (0, 1]")
        if not 0.0 < real("gamma") <= 1.0:
            raise bad("gamma", "in (0, 1]")
        if not (math.isfinite(real("tolerance")) and self.tolerance > 0.0):
            raise bad("tolerance", "a finite number > 0")
        if isinstance(self.max_sweeps, bool) or not isinstance(self.max_sweeps, (int, np.integer)):
            raise bad("max_sweeps", "an integer >= 1")
        if self.max_sweeps < 1:
            raise bad("max_sweeps", "an integer >= 1")
        if not (math.isfinite(real("clearance_m")) and self.clearance_m >= 0.0):
            raise bad("clearance_m", "a finite number >= 0")
        if not isinstance(self.allow_corner_cutting, (bool, np.bool_)):
            raise bad("allow_corner_cutting", "a bool")
        if not real("simplify_tolerance_cells") >= 0.0:  # also rejects NaN; inf = line of sight
            raise bad("simplify_tolerance_cells", ">= 0")
        if self.payoff not in PAYOFFS:
            raise bad("payoff", f"one of {list(PAYOFFS)}")
        if not 0.0 < real("terrain_quantile") <= 1.0:
            raise bad("terrain_quantile", "in (0, 1]")
        for name in ("information_sigma_m", "sonar_sigma_m", "ping_spacing_m"):
            if not (math.isfinite(real(name)) and getattr(self, name) > 0.0):
                raise bad(name, "a finite number > 0")
        for name in ("map_sigma_m", "map_error_length_m", "hazard_margin_m", "hazard_soft_m", "hazard_soft_cost"):
            if not (math.isfinite(real(name)) and getattr(self, name) >= 0.0):
                raise bad(name, "a finite number >= 0")
        if self.solver not in _SOLVERS:
            raise bad("solver", f"one of {list(_SOLVERS)}")
        if self.solver == "dijkstra" and self.gamma != 1.0:
            raise bad("solver", "'dijkstra' only with gamma = 1 (or another solver)")


@dataclass(frozen=True, eq=False)  # eq on arrays would be ambiguous
class PlannedRoute:
    """A planned route: the cell route, its collapsed waypoints and the values it climbed."""

    cells_rc: np.ndarray  # [K, 2] int (row, col), start cell first, goal cell last
    waypoints_en_m: np.ndarray  # [W, 2] (east_m, north_m), actual start first, actual goal last
    length_m: float  # along the cell route
    planner: Literal["localization-aware", "shortest"]
    values: np.ndarray | None  # V over the grid, or None
    # The nearest the cell route comes to a hazard (m, route_costs.hazard_distance_m: shallow
    # water, land, no data, the map's edge).
    min_hazard_distance_m: float = math.inf
    # A recovery route's detour point (plan_recovery_route): the informative terrain it goes over
    # before the goal; None for a direct route.
    via_en_m: tuple[float, float] | None = None


@dataclass(frozen=True)
class ValueIterationResult:
    values: np.ndarray
    sweeps: int


# --- problem set-up -----------------------------------------------------------------------------
def terrain_measure(bathymetry: BathymetryMap, traversable: np.ndarray, params: PlannerParams) -> np.ndarray:
    """The terrain's worth M in [0, 1] per cell for ``params.payoff`` (:mod:`autopilot.route_costs`)."""
    if params.payoff == "threshold":
        if params.terrain_quantile == 1.0:
            return bathymetry.terrain_variation  # the paper's eq. 4 exactly (the map's peak)
        return route_costs.threshold_terrain_measure(bathymetry.terrain_slope, traversable, params.terrain_quantile)
    return route_costs.information_payoff(cell_information_per_m2(bathymetry, params), params.information_sigma_m)


def payoff_grid(
    terrain_variation: np.ndarray,
    goal_rc: tuple[int, int],
    params: PlannerParams,
    *,
    extra_cost: np.ndarray | None = None,
) -> np.ndarray:
    """Algorithm 1: λ_G at the goal, M_I − λ_c where M_I > α, −λ_c elsewhere.

    With ``params.payoff == "information"`` there is no threshold: ``M − λ_c`` everywhere.
    ``extra_cost`` (e.g. the hazard soft cost, >= 0) is subtracted off the goal.
    """
    mi = np.asarray(terrain_variation, dtype=np.float64)
    if mi.ndim != 2:
        raise ValueError(f"terrain_variation must be 2-D, got shape {mi.shape}")
    if not (np.isfinite(mi).all() and mi.min() >= 0.0 and mi.max() <= 1.0):
        raise ValueError("terrain_variation must be finite and within [0, 1] (eq. 4, normalised)")
    goal = _check_cell(goal_rc, mi.shape, "goal_rc")
    if params.payoff == "information":
        payoff = mi - params.lambda_cost
    else:
        payoff = np.where(mi > params.alpha, mi - params.lambda_cost, -params.lambda_cost)
    if extra_cost is not None:
        payoff = payoff - np.asarray(extra_cost, dtype=np.float64)
    payoff[goal] = params.lambda_goal
    return payoff


def allowed_moves(traversable: np.ndarray, *, allow_corner_cutting: bool) -> np.ndarray:
    """[8, rows, cols] bool: move k from (r, c) is legal (both cells traversable, no corner cut)."""
    trav = np.asarray(traversable, dtype=bool)
    rows, cols = trav.shape
    padded = np.zeros((rows + 2, cols + 2), dtype=bool)  # off-grid counts as non-traversable
    padded[1:-1, 1:-1] = trav

    def shifted(dr: int, dc: int) -> np.ndarray:
        return padded[1 + dr : 1 + dr + rows, 1 + dc : 1 + dc + cols]

    out = np.empty((len(MOVES_DRDC), rows, cols), dtype=bool)
    for k, (dr, dc) in enumerate(MOVES_DRDC):
        legal = trav & shifted(dr, dc)
        if dr and dc and not allow_corner_cutting:
            legal &= shifted(dr, 0) & shifted(0, dc)
        out[k] = legal
    return out


def _check_cell(cell_rc, shape: tuple[int, int], what: str) -> tuple[int, int]:
    r, c = (int(v) for v in cell_rc)
    if not (0 <= r < shape[0] and 0 <= c < shape[1]):
        raise ValueError(f"{what} {(r, c)} is outside the {shape[0]}x{shape[1]} grid")
    return r, c


def _check_problem(payoff, traversable, goal_rc) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    payoff = np.asarray(payoff, dtype=np.float64)
    trav = np.asarray(traversable, dtype=bool)
    if payoff.ndim != 2 or payoff.shape != trav.shape:
        raise ValueError(f"payoff {payoff.shape} and traversable {trav.shape} must be equal 2-D shapes")
    goal = _check_cell(goal_rc, trav.shape, "goal_rc")
    if not trav[goal]:
        raise ValueError(f"goal_rc {goal} is not traversable")
    if not np.isfinite(payoff[trav]).all():
        raise ValueError("payoff must be finite on traversable cells")
    return payoff, trav, goal


def _legal_moves_without_goal(trav: np.ndarray, goal: tuple[int, int], params: PlannerParams) -> np.ndarray:
    allowed = allowed_moves(trav, allow_corner_cutting=params.allow_corner_cutting)
    allowed[:, goal[0], goal[1]] = False  # the goal is absorbing: no move out of it
    return allowed


# --- solvers ------------------------------------------------------------------------------------
def value_iteration(
    payoff: np.ndarray, traversable: np.ndarray, goal_rc: tuple[int, int], params: PlannerParams
) -> ValueIterationResult:
    """The paper's method: synchronous (Jacobi) sweeps of eq. 7, vectorised over the grid.

    Stops when max |V_k − V_{k−1}| < params.tolerance; raises PlanningError after max_sweeps.
    """
    payoff, trav, goal = _check_problem(payoff, traversable, goal_rc)
    rows, cols = trav.shape
    allowed = _legal_moves_without_goal(trav, goal, params)
    # −inf penalty makes illegal moves lose every max without a per-move where().
    penalties = np.where(allowed, -MOVE_LENGTHS_CELLS[:, None, None], -np.inf)
    updated = allowed.any(axis=0)
    reward = np.where(updated, payoff, 0.0)

    values = np.full((rows, cols), -np.inf)
    values[goal] = params.lambda_goal
    padded = np.full((rows + 2, cols + 2), -np.inf)
    best = np.empty((rows, cols))
    candidate = np.empty((rows, cols))
    delta = math.inf
    for sweep in range(1, params.max_sweeps + 1):
        padded[1:-1, 1:-1] = values
        best.fill(-np.inf)
        for k, (dr, dc) in enumerate(MOVES_DRDC):
            np.add(padded[1 + dr : 1 + dr + rows, 1 + dc : 1 + dc + cols], penalties[k], out=candidate)
            np.maximum(best, candidate, out=best)
        new = np.where(updated, params.gamma * (reward + best), values)
        changed = new != values  # −inf == −inf counts as unchanged
        delta = float(np.abs(new[changed] - values[changed]).max()) if changed.any() else 0.0
        values = new
        if delta < params.tolerance:
            logger.debug("value iteration converged in %d sweeps (max |dV| = %.3g)", sweep, delta)
            return ValueIterationResult(values=values, sweeps=sweep)
    raise PlanningError(
        f"value iteration did not converge in {params.max_sweeps} sweeps "
        f"(last max |dV| = {delta:.3g}, tolerance {params.tolerance:g}, gamma {params.gamma:g})"
    )


def shortest_path_values(
    payoff: np.ndarray, traversable: np.ndarray, goal_rc: tuple[int, int], params: PlannerParams
) -> np.ndarray:
    """Exact solution of eq. 7 for γ = 1: V(s) = λ_G − dist(s → goal) by Dijkstra.

    Edge cost c(s → s') = ||δ|| − R(s) must be > 0 (true for Algorithm 1's payoff, see the
    module docstring); params.gamma is not used.
    """
    payoff, trav, goal = _check_problem(payoff, traversable, goal_rc)
    rows, cols = trav.shape
    n_cells = rows * cols
    allowed = _legal_moves_without_goal(trav, goal, params)
    index = np.arange(n_cells).reshape(rows, cols)
    flat_payoff = payoff.ravel()
    sources, targets, costs = [], [], []
    for k, (dr, dc) in enumerate(MOVES_DRDC):
        src = index[allowed[k]]
        sources.append(src)
        targets.append(src + dr * cols + dc)
        costs.append(MOVE_LENGTHS_CELLS[k] - flat_payoff[src])
    src = np.concatenate(sources)
    tgt = np.concatenate(targets)
    cost = np.concatenate(costs)
    if cost.size and not cost.min() > 0.0:
        # csgraph drops zero weights and Dijkstra is wrong with negative ones.
        raise ValueError(
            f"the exact solver needs every move to cost ||delta|| - R(s) > 0; the payoff reaches "
            f"{flat_payoff[src[np.argmin(cost)]]:g} (must stay < 1 off the goal)"
        )
    # Reversed graph: distances from the goal along reversed edges = costs-to-go to the goal.
    graph = csr_matrix((cost, (tgt, src)), shape=(n_cells, n_cells))
    dist = dijkstra(graph, directed=True, indices=goal[0] * cols + goal[1])
    values = (params.lambda_goal - dist).reshape(rows, cols)
    values[goal] = params.lambda_goal
    return values


def _numba_available() -> bool:
    return importlib.util.find_spec("numba") is not None


def resolve_solver(params: PlannerParams, shape: tuple[int, int]) -> str:
    """The solver that solve_values uses for these parameters on a grid of this shape."""
    if params.solver != "auto":
        return params.solver
    if _numba_available() and (params.gamma < 1.0 or shape[0] * shape[1] >= AUTO_SWEEP_MIN_CELLS):
        return "sweep"
    return "dijkstra" if params.gamma == 1.0 else "value_iteration"


def sweep_values(
    payoff: np.ndarray, traversable: np.ndarray, goal_rc: tuple[int, int], params: PlannerParams
) -> np.ndarray:
    """Exact V of eq. 7 for any γ by fast sweeping + policy iteration (:mod:`autopilot.mdp_solvers`).

    With γ = 1 the moves must cost ||δ|| − R(s) > 0, as for :func:`shortest_path_values`.
    """
    payoff, trav, goal = _check_problem(payoff, traversable, goal_rc)
    if params.gamma == 1.0:
        off_goal = trav.copy()
        off_goal[goal] = False
        if off_goal.any() and not payoff[off_goal].max() < 1.0:
            return shortest_path_values(payoff, traversable, goal_rc, params)  # raises its error
    from autopilot import mdp_solvers

    try:
        values, sweeps, iterations = mdp_solvers.solve(
            payoff, trav, goal, gamma=params.gamma, lambda_goal=params.lambda_goal,
            allow_corner_cutting=params.allow_corner_cutting, max_sweeps=params.max_sweeps,
        )
    except RuntimeError as exc:
        raise PlanningError(f"{exc} (gamma {params.gamma:g})") from None
    logger.debug("sweep solver: %d sweeps, %d policy iterations", sweeps, iterations)
    return values


def solve_values(
    payoff: np.ndarray, traversable: np.ndarray, goal_rc: tuple[int, int], params: PlannerParams
) -> np.ndarray:
    """V of eq. 7 by ``params.solver`` (see :func:`resolve_solver`); all are exact to the tolerance."""
    solver = resolve_solver(params, np.shape(traversable))
    if solver == "sweep":
        return sweep_values(payoff, traversable, goal_rc, params)
    if solver == "dijkstra":
        return shortest_path_values(payoff, traversable, goal_rc, params)
    return value_iteration(payoff, traversable, goal_rc, params).values


def reference_value_iteration(
    payoff: np.ndarray, traversable: np.ndarray, goal_rc: tuple[int, int], params: PlannerParams
) -> np.ndarray:
    """Plain-loop value iteration from the paper's V = 0 start, for tests on small grids only.

    Unreachable cells are found by a breadth-first search from the goal and set to −inf.
    """
    payoff, trav, goal = _check_problem(payoff, traversable, goal_rc)
    rows, cols = trav.shape
    moves = [(int(dr), int(dc)) for dr, dc in MOVES_DRDC]

    def legal(r: int, c: int, dr: int, dc: int) -> bool:
        def ok(rr: int, cc: int) -> bool:
            return 0 <= rr < rows and 0 <= cc < cols and bool(trav[rr][cc])

        if not (ok(r, c) and ok(r + dr, c + dc)):
            return False
        if dr and dc and not params.allow_corner_cutting:
            return ok(r + dr, c) and ok(r, c + dc)
        return True

    reachable = [[False] * cols for _ in range(rows)]
    reachable[goal[0]][goal[1]] = True
    queue = deque([goal])
    while queue:
        r2, c2 = queue.popleft()
        for dr, dc in moves:  # predecessors s of s2 with s + δ = s2
            r, c = r2 - dr, c2 - dc
            if 0 <= r < rows and 0 <= c < cols and not reachable[r][c] and (r, c) != goal and legal(r, c, dr, dc):
                reachable[r][c] = True
                queue.append((r, c))

    values = [[0.0 if reachable[r][c] else -math.inf for c in range(cols)] for r in range(rows)]
    values[goal[0]][goal[1]] = params.lambda_goal
    for _ in range(params.max_sweeps):
        new = [row[:] for row in values]
        delta = 0.0
        for r in range(rows):
            for c in range(cols):
                if not reachable[r][c] or (r, c) == goal:
                    continue
                best = -math.inf
                for k, (dr, dc) in enumerate(moves):
                    if legal(r, c, dr, dc) and reachable[r + dr][c + dc]:
                        q = float(payoff[r, c]) + values[r + dr][c + dc] - float(MOVE_LENGTHS_CELLS[k])
                        best = max(best, q)
                new[r][c] = params.gamma * best
                delta = max(delta, abs(new[r][c] - values[r][c]))
        values = new
        if delta < params.tolerance:
            return np.array(values, dtype=np.float64)
    raise PlanningError(f"reference value iteration did not converge in {params.max_sweeps} sweeps")


# --- policy -------------------------------------------------------------------------------------
def greedy_route(
    values: np.ndarray,
    payoff: np.ndarray,
    traversable: np.ndarray,
    start_rc: tuple[int, int],
    goal_rc: tuple[int, int],
    *,
    allow_corner_cutting: bool = False,
) -> np.ndarray:
    """Hill climbing of eq. 9 from start to goal: [K, 2] int cells, start first, goal last.

    Each step takes argmax_δ [R(s) + V(s + δ) − ||δ||] over legal moves, near-ties (float
    rounding) going to the first move in MOVES_DRDC order. Raises PlanningError if the goal is
    unreachable, the climb is stuck, or it revisits a cell (possible only with γ < 1).
    """
    values = np.asarray(values, dtype=np.float64)
    payoff = np.asarray(payoff, dtype=np.float64)
    trav = np.asarray(traversable, dtype=bool)
    rows, cols = trav.shape
    start = _check_cell(start_rc, trav.shape, "start_rc")
    goal = _check_cell(goal_rc, trav.shape, "goal_rc")
    if not np.isfinite(values[start]):
        raise PlanningError(f"no route from cell {start} to cell {goal}: goal unreachable")

    def legal(r: int, c: int) -> bool:
        return 0 <= r < rows and 0 <= c < cols and bool(trav[r, c])

    route = [start]
    visited = {start}
    cell = start
    while cell != goal:
        r, c = cell
        q = np.full(len(MOVES_DRDC), -np.inf)
        for k, (dr, dc) in enumerate(MOVES_DRDC):
            rr, cc = r + int(dr), c + int(dc)
            if not legal(rr, cc):
                continue
            if dr and dc and not allow_corner_cutting and not (legal(rr, c) and legal(r, cc)):
                continue
            q[k] = payoff[r, c] + values[rr, cc] - MOVE_LENGTHS_CELLS[k]
        best = q.max()
        if not np.isfinite(best):
            raise PlanningError(f"hill climbing stuck at cell {cell}: no move leads towards the goal {goal}")
        k = int(np.argmax(q >= best - _TIE_REL * max(1.0, abs(best))))
        cell = (r + int(MOVES_DRDC[k, 0]), c + int(MOVES_DRDC[k, 1]))
        if cell in visited:
            raise PlanningError(
                f"hill climbing from cell {start} cycles at cell {cell} after {len(route)} moves without "
                f"reaching the goal {goal}: with gamma < 1 a far goal is worth less than circling "
                f"(use gamma = 1)"
            )
        visited.add(cell)
        route.append(cell)
    return np.array(route, dtype=np.int64).reshape(-1, 2)


def _greedy_route_numba(values, payoff, traversable, start, goal, allow_corner_cutting) -> np.ndarray:
    """greedy_route compiled (same moves, same tie rule, same errors); for large grids."""
    from autopilot import mdp_solvers

    mask = mdp_solvers.legal_move_masks(np.ascontiguousarray(traversable), goal[0], goal[1], bool(allow_corner_cutting))
    cells, status = mdp_solvers.greedy_route_cells(
        np.ascontiguousarray(values, dtype=np.float64), np.ascontiguousarray(payoff, dtype=np.float64),
        mask, start[0], start[1], goal[0], goal[1], _TIE_REL,
    )
    if status == 1:
        raise PlanningError(f"hill climbing stuck at cell {tuple(int(v) for v in cells[-1])}: no move leads towards the goal {goal}")
    if status == 2:
        raise PlanningError(
            f"hill climbing from cell {start} cycles at cell {tuple(int(v) for v in cells[-1])} after {len(cells) - 1} moves "
            f"without reaching the goal {goal}: with gamma < 1 a far goal is worth less than circling (use gamma = 1)"
        )
    return cells


# --- route collapse -----------------------------------------------------------------------------
def segment_is_clear(traversable: np.ndarray, a_rc, b_rc, *, step_cells: float = 0.1) -> bool:
    """True if the straight segment a→b (fractional row, col) stays over traversable cells.

    Dense sampling every <= step_cells; each sample checks every cell whose square lies within
    step_cells/2 of it, so every cell the segment touches (corners included) is checked.
    """
    trav = np.asarray(traversable, dtype=bool)
    rows, cols = trav.shape
    a = np.asarray(a_rc, dtype=np.float64)
    b = np.asarray(b_rc, dtype=np.float64)
    n = max(2, int(math.ceil(float(np.hypot(*(b - a))) / step_cells)) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    points = a + t * (b - a)
    margin = step_cells / 2.0
    for dr in (-margin, margin):
        for dc in (-margin, margin):
            r = np.rint(points[:, 0] + dr).astype(np.int64)
            c = np.rint(points[:, 1] + dc).astype(np.int64)
            inside = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
            if not inside.all() or not trav[r, c].all():
                return False
    return True


def merge_straight_runs(cells_rc: np.ndarray) -> np.ndarray:
    """Indices of the route's corners: first, last, and every cell where the move changes."""
    cells = np.asarray(cells_rc, dtype=np.int64).reshape(-1, 2)
    if len(cells) <= 2:
        return np.arange(len(cells))
    steps = np.diff(cells, axis=0)
    turns = np.flatnonzero((steps[1:] != steps[:-1]).any(axis=1)) + 1
    return np.concatenate(([0], turns, [len(cells) - 1]))


def _distance_to_segment(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    length2 = float(ab @ ab)
    if length2 == 0.0:
        return np.hypot(*(points - a).T)
    t = np.clip((points - a) @ ab / length2, 0.0, 1.0)
    return np.hypot(*(points - (a + t[:, None] * ab)).T)


def simplify_route(cells_rc: np.ndarray, traversable: np.ndarray, *, tolerance_cells: float) -> np.ndarray:
    """Indices of the cells kept as waypoints: corners, then Douglas–Peucker with a clear-line check.

    A segment replaces the route between two kept corners only if every dropped corner is
    within tolerance_cells of it and the segment is clear (:func:`segment_is_clear`); a
    segment between consecutive corners is a run of legal moves and is always kept.
    tolerance_cells = 0 keeps every corner, inf gives line-of-sight simplification.
    """
    cells = np.asarray(cells_rc, dtype=np.int64).reshape(-1, 2)
    corners = merge_straight_runs(cells)
    points = cells[corners].astype(np.float64)
    keep = np.zeros(len(corners), dtype=bool)
    keep[[0, -1]] = True
    stack = [(0, len(corners) - 1)]
    while stack:
        i, j = stack.pop()
        if j <= i + 1:
            continue
        dist = _distance_to_segment(points[i + 1 : j], points[i], points[j])
        far = int(np.argmax(dist))
        if dist[far] > tolerance_cells or not segment_is_clear(traversable, points[i], points[j]):
            split = i + 1 + far
            keep[split] = True
            stack.extend([(i, split), (split, j)])
    return corners[keep]


# --- high-level API -----------------------------------------------------------------------------
def _fmt_en(en_m: np.ndarray) -> str:
    return f"({en_m[0]:g}, {en_m[1]:g})"


def check_endpoint(bathymetry: BathymetryMap, en_m, what: str, *, vehicle_depth_m: float,
                   clearance_m: float) -> None:
    """The planner's own checks of a route's end (finite, on the map, deep enough in its cell)
    without planning: one cell, microseconds, so a goal can be refused at once (the service's
    goal pacing). Raises PlanningError with the message planning would give."""
    _snap(bathymetry, None, en_m, what, vehicle_depth_m, clearance_m)


def _snap(
    bathymetry: BathymetryMap,
    traversable: np.ndarray | None,
    en_m,
    what: str,
    vehicle_depth_m: float,
    clearance_m: float,
) -> tuple[np.ndarray, tuple[int, int]]:
    en = np.asarray(en_m, dtype=np.float64).reshape(-1)
    if en.shape != (2,) or not np.isfinite(en).all():
        raise PlanningError(f"{what} must be a finite (east_m, north_m) pair, got {en_m!r}")
    row, col = bathymetry.nearest_cell(en[0], en[1])
    cell = (int(row), int(col))
    if not bathymetry.contains_cell(*cell):
        e0, e1, n0, n1 = bathymetry.extent_m
        raise PlanningError(
            f"{what} {_fmt_en(en)} is off the map {bathymetry.name!r} "
            f"(east {e0:g}..{e1:g} m, north {n0:g}..{n1:g} m)"
        )
    depth = bathymetry.depth_m[cell]
    deep_enough = traversable[cell] if traversable is not None else (
        bool(np.isfinite(depth)) and depth >= vehicle_depth_m + clearance_m)  # BathymetryMap.traversable
    if not deep_enough:
        why = "no depth data (land or missing)" if not np.isfinite(depth) else f"seafloor {depth:.1f} m deep"
        raise PlanningError(
            f"{what} {_fmt_en(en)} (cell {cell}) is not traversable: {why}, need >= "
            f"{vehicle_depth_m + clearance_m:.1f} m (vehicle depth {vehicle_depth_m:.1f} m + clearance {clearance_m:.1f} m)"
        )
    return en, cell


def discount_horizon_moves(params: PlannerParams, best_payoff: float) -> float:
    """Moves beyond which, with gamma < 1, arriving is worth less than circling (inf if never).

    Arriving from n moves away over flat ground (each move costs 1 + lambda_c) is worth
    V(n) = gamma^n lambda_G - (1 + lambda_c) gamma (1 - gamma^n) / (1 - gamma); circling between
    the two best cells (payoff ``best_payoff`` R, cost 1 - R a move) is worth
    -gamma (1 - R) / (1 - gamma). The first n with V(n) below that is the horizon: from farther
    away the optimal discounted policy circles instead of going to the goal (the module
    docstring's pathology). Orthogonal moves (cost 1) make this the farthest such horizon.
    """
    gamma = params.gamma
    if gamma >= 1.0:
        return math.inf
    flat_cost = 1.0 + params.lambda_cost
    cycle_cost = 1.0 - best_payoff
    if cycle_cost >= flat_cost:
        return math.inf  # no cycle cheaper than the way home: the goal stays visible
    # gamma^n (lambda_G + c_f g/(1-g)) < g (c_f - c_c) / (1 - g)
    ratio = gamma * (flat_cost - cycle_cost) / ((1.0 - gamma) * params.lambda_goal + flat_cost * gamma)
    if ratio >= 1.0:
        return 0.0
    return math.log(ratio) / math.log(gamma)


def _hazards(bathymetry: BathymetryMap, vehicle_depth_m: float, params: PlannerParams) -> tuple[np.ndarray, np.ndarray]:
    """(cells deep enough, their distance to the nearest hazard in m)."""
    if not (math.isfinite(vehicle_depth_m) and vehicle_depth_m >= 0.0):
        raise PlanningError(f"vehicle_depth_m must be a finite depth >= 0 (positive down), got {vehicle_depth_m!r}")
    deep_enough = bathymetry.traversable(vehicle_depth_m + params.clearance_m)
    return deep_enough, route_costs.hazard_distance_m(deep_enough, bathymetry.cell_m)


def _keep_margin(deep_enough: np.ndarray, hazard_m: np.ndarray, margin_m: float, ends) -> np.ndarray:
    """The cells a route may enter: ``margin_m`` from every hazard, plus the way out of a start
    (or into a goal) that lies inside the margin (:func:`route_costs.escape_cells`)."""
    if margin_m <= 0.0:
        return deep_enough
    allowed = route_costs.margin_traversable(deep_enough, hazard_m, margin_m)
    for en, cell, what in ends:
        if allowed[cell]:
            continue
        way = route_costs.escape_cells(deep_enough, hazard_m, cell, margin_m)
        if way is None:
            raise PlanningError(
                f"{what} {_fmt_en(en)} is {hazard_m[cell]:.1f} m from the nearest hazard, inside the hazard "
                f"margin of {margin_m:g} m, in water too narrow to get {margin_m:g} m clear (lower the margin)"
            )
        logger.info("%s %s is %.1f m from a hazard (margin %g m): %d cells to clear it",
                    what, _fmt_en(en), hazard_m[cell], margin_m, len(way) - 1)
        rows, cols = zip(*way)
        allowed[list(rows), list(cols)] = True
    return allowed


@dataclass(frozen=True, eq=False)  # eq on arrays would be ambiguous
class FenceClearance:
    """Geofences for the planner (the safety envelope's, :mod:`autopilot.envelope`): the signed
    distance (m) of every cell centre to the allowed area's boundary, positive inside
    (``mission.fence_geometry.LocalGeofence.signed_distance_grid_m``), and the margin routes keep
    from it. Applied like the hazard margin: no cell nearer the boundary than ``margin_m`` is
    entered, a start inside the margin (or beyond the fence: an RTL after a breach) leaves it the
    steepest way in (:func:`route_costs.escape_cells` on this distance); a goal inside it is
    refused."""

    distance_m: np.ndarray
    margin_m: float


def _keep_fence(deep_enough: np.ndarray, allowed: np.ndarray, fence: FenceClearance | None, start, goal) -> np.ndarray:
    if fence is None:
        return allowed
    inside = fence.distance_m >= fence.margin_m
    g_en, g_cell = goal if goal is not None else (None, None)
    if g_cell is not None and not inside[g_cell]:
        d = float(fence.distance_m[g_cell])
        where = f"{-d:.1f} m beyond the geofence" if d < 0 else f"{d:.1f} m inside the geofence"
        raise PlanningError(f"goal {_fmt_en(g_en)} is {where}, inside the fence margin of {fence.margin_m:g} m")
    allowed = allowed & inside
    s_en, s_cell = start
    if not allowed[s_cell]:
        way = route_costs.escape_cells(deep_enough, fence.distance_m, s_cell, fence.margin_m)
        if way is None:
            raise PlanningError(f"start {_fmt_en(s_en)} is {fence.distance_m[s_cell]:.1f} m from the geofence and "
                                f"no route gets {fence.margin_m:g} m inside it")
        rows, cols = zip(*way)
        allowed[list(rows), list(cols)] = True
    return allowed


def _plan(
    bathymetry: BathymetryMap,
    start_en_m,
    goal_en_m,
    vehicle_depth_m: float,
    params: PlannerParams,
    planner: Literal["localization-aware", "shortest"],
    fence: FenceClearance | None = None,
) -> PlannedRoute:
    deep_enough, hazard_m = _hazards(bathymetry, vehicle_depth_m, params)
    start_en, start = _snap(bathymetry, deep_enough, start_en_m, "start", vehicle_depth_m, params.clearance_m)
    goal_en, goal = _snap(bathymetry, deep_enough, goal_en_m, "goal", vehicle_depth_m, params.clearance_m)
    traversable = _keep_margin(deep_enough, hazard_m, params.hazard_margin_m, ((start_en, start, "start"), (goal_en, goal, "goal")))
    traversable = _keep_fence(deep_enough, traversable, fence, (start_en, start), (goal_en, goal))
    soft_cost = route_costs.hazard_soft_cost(
        hazard_m, margin_m=params.hazard_margin_m, soft_width_m=params.hazard_soft_m, soft_cost=params.hazard_soft_cost
    )

    if planner == "localization-aware":
        payoff = payoff_grid(terrain_measure(bathymetry, deep_enough, params), goal, params, extra_cost=soft_cost)
        if params.gamma < 1.0:
            # Refuse up front what the discounted problem cannot do, instead of solving it and
            # finding a policy that circles (or a cycle in hill climbing) afterwards.
            others = traversable.copy()
            others[goal] = False
            best = float(payoff[others].max()) if others.any() else -params.lambda_cost
            horizon = discount_horizon_moves(params, best)
            moves = max(abs(start[0] - goal[0]), abs(start[1] - goal[1]))  # fewest moves there can be
            if moves > horizon:
                raise PlanningError(
                    f"with gamma = {params.gamma:g} the goal is invisible beyond {horizon:.0f} cells "
                    f"({horizon * bathymetry.cell_m:.0f} m): circling over informative terrain is worth more "
                    f"than arriving, and the goal is at least {moves} cells ({moves * bathymetry.cell_m:.0f} m) "
                    f"away; use gamma = 1 (the default) or a nearer goal"
                )
        values = solve_values(payoff, traversable, goal, params)
        tolerance_cells = params.simplify_tolerance_cells
    else:
        # Terrain ignored: cost ||δ|| per move, solved exactly so the route is a shortest path.
        payoff = -soft_cost
        payoff[goal] = params.lambda_goal
        shortest = replace(params, gamma=1.0, solver="auto" if params.solver == "value_iteration" else params.solver)
        values = solve_values(payoff, traversable, goal, shortest)
        tolerance_cells = math.inf
    if not np.isfinite(values[start]):
        raise PlanningError(
            f"no route from {_fmt_en(start_en)} to {_fmt_en(goal_en)}: goal unreachable at vehicle depth "
            f"{vehicle_depth_m:.1f} m + clearance {params.clearance_m:.1f} m"
            + (f", keeping {params.hazard_margin_m:g} m from hazards (the hazard margin)" if params.hazard_margin_m > 0 else "")
            + (f" and {fence.margin_m:g} m from the geofence" if fence is not None else "")
        )
    if _numba_available() and traversable.size >= AUTO_SWEEP_MIN_CELLS:
        cells = _greedy_route_numba(values, payoff, traversable, start, goal, params.allow_corner_cutting)
    else:
        cells = greedy_route(
            values, payoff, traversable, start, goal, allow_corner_cutting=params.allow_corner_cutting
        )
    kept_rc = cells[simplify_route(cells, traversable, tolerance_cells=tolerance_cells)].astype(np.float64)

    # Actual endpoints replace the snapped cell centres when the line to the next waypoint is
    # clear; otherwise the centre is kept (the hop to it stays inside the start/goal cell).
    start_rc = np.array([(start_en[1] - bathymetry.north0_m), (start_en[0] - bathymetry.east0_m)]) / bathymetry.cell_m
    goal_rc = np.array([(goal_en[1] - bathymetry.north0_m), (goal_en[0] - bathymetry.east0_m)]) / bathymetry.cell_m
    points = list(kept_rc)
    if len(points) == 1:  # start and goal snap to the same cell
        points = [points[0], points[0].copy()]
    if segment_is_clear(traversable, start_rc, points[1]):
        points[0] = start_rc
    else:
        points.insert(0, start_rc)
    if segment_is_clear(traversable, points[-2], goal_rc):
        points[-1] = goal_rc
    else:
        points.append(goal_rc)
    points_rc = np.array(points)
    east_m, north_m = bathymetry.cell_center(points_rc[:, 0], points_rc[:, 1])
    waypoints = np.column_stack([east_m, north_m])

    steps = np.diff(cells, axis=0)
    length_m = float(np.hypot(steps[:, 0], steps[:, 1]).sum() * bathymetry.cell_m)
    for array in (cells, waypoints, values):
        array.setflags(write=False)
    logger.info(
        "%s route %s -> %s: %d cells, %.1f m, %d waypoints",
        planner, _fmt_en(start_en), _fmt_en(goal_en), len(cells), length_m, len(waypoints),
    )
    nearest_m = float(hazard_m[cells[:, 0], cells[:, 1]].min())
    return PlannedRoute(cells_rc=cells, waypoints_en_m=waypoints, length_m=length_m, planner=planner, values=values,
                        min_hazard_distance_m=nearest_m)


def plan_route(
    bathymetry: BathymetryMap,
    start_en_m,
    goal_en_m,
    *,
    vehicle_depth_m: float,
    params: PlannerParams = PlannerParams(),
    fence: FenceClearance | None = None,
) -> PlannedRoute:
    """The paper's localization-aware route from start to goal (local metres east, north),
    keeping ``fence.margin_m`` from the geofence if given."""
    return _plan(bathymetry, start_en_m, goal_en_m, vehicle_depth_m, params, "localization-aware", fence)


def plan_shortest_route(
    bathymetry: BathymetryMap,
    start_en_m,
    goal_en_m,
    *,
    vehicle_depth_m: float,
    params: PlannerParams = PlannerParams(),
    fence: FenceClearance | None = None,
) -> PlannedRoute:
    """Baseline: shortest 8-connected route (terrain ignored), same grid, moves and traversability.

    Uses params only for clearance_m, allow_corner_cutting and lambda_goal; waypoints are
    simplified by line of sight.
    """
    return _plan(bathymetry, start_en_m, goal_en_m, vehicle_depth_m, params, "shortest", fence)


def cell_information_per_m2(bathymetry: BathymetryMap, params: PlannerParams) -> np.ndarray:
    """Fisher information (1/m²) of one crossing of each cell, with the filter's figures in params."""
    d_east, d_north = bathymetry.gradient_grid_m_per_m
    return route_costs.cells_information_per_m2(
        d_east**2 + d_north**2, cell_m=bathymetry.cell_m, sonar_sigma_m=params.sonar_sigma_m,
        map_sigma_m=params.map_sigma_m, map_error_length_m=params.map_error_length_m,
        ping_spacing_m=params.ping_spacing_m,
    )


# A recovery detour goes to informative terrain at least this many cells from the start: the
# vehicle is already over what lies nearer, and that has not brought its spread back.
RECOVERY_MIN_CELLS = 3


def nearest_informative_en_m(
    bathymetry: BathymetryMap, start_en_m, *, vehicle_depth_m: float, params: PlannerParams, sigma_m: float,
    fence: FenceClearance | None = None,
) -> tuple[float, float]:
    """The nearest (along the grid, keeping the hazard margin) centre of a 3x3 patch whose mean
    crossing information is at least 1/sigma_m² (i.e. one crossing would bring the position to
    sigma_m), at least RECOVERY_MIN_CELLS cells from the start. PlanningError if there is none."""
    if not (math.isfinite(sigma_m) and sigma_m > 0):
        raise PlanningError(f"recovery sigma must be > 0, got {sigma_m!r}")
    deep_enough, hazard_m = _hazards(bathymetry, vehicle_depth_m, params)
    start_en, start = _snap(bathymetry, deep_enough, start_en_m, "start", vehicle_depth_m, params.clearance_m)
    traversable = _keep_margin(deep_enough, hazard_m, params.hazard_margin_m, ((start_en, start, "start"),))
    traversable = _keep_fence(deep_enough, traversable, fence, (start_en, start), None)
    patch = ndimage.uniform_filter(cell_information_per_m2(bathymetry, params), size=3, mode="constant")
    rows, cols = np.indices(traversable.shape)
    far_enough = np.maximum(np.abs(rows - start[0]), np.abs(cols - start[1])) >= RECOVERY_MIN_CELLS
    candidates = traversable & far_enough & (patch >= 1.0 / sigma_m**2)
    if not candidates.any():
        raise PlanningError(
            f"no informative terrain on the map {bathymetry.name!r} gives {sigma_m:g} m in one crossing "
            f"at vehicle depth {vehicle_depth_m:.1f} m"
        )
    zero = np.zeros(traversable.shape)
    zero[start] = params.lambda_goal
    # Distances from the start (moves are symmetric): the start as the "goal" of a zero payoff.
    to_start = params.lambda_goal - shortest_path_values(zero, traversable, start, replace(params, gamma=1.0))
    to_start = np.where(candidates, to_start, np.inf)
    best = np.unravel_index(int(np.argmin(to_start)), to_start.shape)
    if not np.isfinite(to_start[best]):
        raise PlanningError(f"no informative terrain is reachable from {_fmt_en(start_en)} at vehicle depth {vehicle_depth_m:.1f} m")
    east_m, north_m = bathymetry.cell_center(best[0], best[1])
    return float(east_m), float(north_m)


def plan_recovery_route(
    bathymetry: BathymetryMap,
    start_en_m,
    goal_en_m,
    *,
    vehicle_depth_m: float,
    params: PlannerParams = PlannerParams(),
    sigma_m: float,
    aware: bool = True,
    fence: FenceClearance | None = None,
) -> PlannedRoute:
    """A route that first goes over the nearest informative terrain (:func:`nearest_informative_en_m`
    with ``sigma_m``), then on to the goal: two legs of :func:`plan_route` (or of the shortest
    planner with ``aware=False``) joined at the detour point."""
    via = nearest_informative_en_m(bathymetry, start_en_m, vehicle_depth_m=vehicle_depth_m, params=params, sigma_m=sigma_m,
                                   fence=fence)
    planner = plan_route if aware else plan_shortest_route
    first = planner(bathymetry, start_en_m, via, vehicle_depth_m=vehicle_depth_m, params=params, fence=fence)
    second = planner(bathymetry, via, goal_en_m, vehicle_depth_m=vehicle_depth_m, params=params, fence=fence)
    cells = np.concatenate([first.cells_rc, second.cells_rc[1:]])
    waypoints = np.concatenate([first.waypoints_en_m, second.waypoints_en_m[1:]])
    for array in (cells, waypoints):
        array.setflags(write=False)
    return PlannedRoute(
        cells_rc=cells, waypoints_en_m=waypoints, length_m=first.length_m + second.length_m,
        planner=first.planner, values=None,
        min_hazard_distance_m=min(first.min_hazard_distance_m, second.min_hazard_distance_m), via_en_m=via,
    )
