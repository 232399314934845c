"""Exact fast solver of the planner's MDP (eqs. 5-9) for any discount 0 < gamma <= 1 (numba).

The problem is deterministic: from a traversable non-goal cell ``s`` each legal move ``k`` leads
to ``s + delta_k`` with reward ``R(s) - ||delta_k||`` (< 0 off the goal), the goal is absorbing
with ``V = lambda_G``, and cells that cannot reach the goal are ``-inf``. The paper's synchronous
value iteration needs ~log(tol) / log(gamma) sweeps (1,520 at gamma = 0.99) whatever the grid,
because far from the goal the optimal behaviour is to circle over informative cells forever and
Jacobi sweeps approach that value only geometrically. This solver removes that tail:

1. **Reachability** by a breadth-first search from the goal (moves are symmetric).
2. **Start from below with the exact circling values**: for gamma < 1 every reachable cell
   starts at the value of bouncing forever with its best neighbour,
   ``-gamma (c1 + gamma c2) / (1 - gamma^2)`` with ``c = ||delta|| - R``, the value of a feasible
   trajectory and hence a lower bound of V* (gamma = 1: -inf, circling is worthless). Since
   ``V0 <= T V0``, Bellman updates from V0 increase monotonically to V*.
3. **Gauss-Seidel sweeps in the four alternating row/column orders** (fast sweeping): each sweep
   carries values along every path that is monotone in the sweep's direction, so a handful of
   sweeps cover the optimal paths to the goal or to a circling pair, exactly, not geometrically.
   Values only ever increase (``max`` with the old value), so rounding cannot make them
   oscillate; sweeps stop when one changes nothing by more than ``sweep_tolerance``.
4. **Policy iteration as the certificate**: the greedy policy of the swept values is evaluated
   exactly (each cell's successor chain ends at the goal or in a cycle, whose discounted value
   has a closed form), and improved until no cell gains more than ``1e-12`` relative; the
   returned values are that policy's exact values. So the result is the fixed point even where
   the optimal cycle is longer than two cells (which sweeping alone reaches only
   geometrically): any remaining improvement is found by the exact evaluation.

Each sweep and each evaluation is O(cells); typical terrain needs 5-20 sweeps and one or two
policy iterations. The equivalence to :func:`autopilot.planner.reference_value_iteration` is
tested in tests/test_fast_planner.py (random small grids, gamma in (0, 1], circling-optimal
cases included).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["legal_move_masks", "solve", "greedy_route_cells"]

PARALLEL_MIN_CELLS = 250_000  # grids from this size sweep two row blocks on two threads
_pool = None


def _executor():
    global _pool
    if _pool is None:
        from concurrent.futures import ThreadPoolExecutor

        _pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lauv-mdp")
    return _pool

# MOVES_DRDC of autopilot.planner, repeated here so that this module has no import cycle.
_DR = np.array([1, -1, 0, 0, 1, 1, -1, -1], dtype=np.int64)
_DC = np.array([0, 0, -1, 1, -1, 1, 1, -1], dtype=np.int64)
_LEN = np.hypot(_DR, _DC).astype(np.float64)


@njit(cache=True, nogil=True)
def legal_move_masks(trav, goal_r, goal_c, allow_corner_cutting):
    """uint8 [rows, cols]: bit k set when move k is legal from the cell (none from the goal)."""
    rows, cols = trav.shape
    mask = np.zeros((rows, cols), np.uint8)
    for r in range(rows):
        for c in range(cols):
            if not trav[r, c] or (r == goal_r and c == goal_c):
                continue
            bits = 0
            for k in range(8):
                rr = r + _DR[k]
                cc = c + _DC[k]
                if rr < 0 or rr >= rows or cc < 0 or cc >= cols or not trav[rr, cc]:
                    continue
                if _DR[k] != 0 and _DC[k] != 0 and not allow_corner_cutting:
                    if not (trav[rr, c] and trav[r, cc]):
                        continue
                bits |= 1 << k
            mask[r, c] = bits
    return mask


@njit(cache=True, nogil=True)
def _reachable(trav, mask, goal_r, goal_c):
    """Cells from which the goal can be reached (BFS from the goal over reversed moves)."""
    rows, cols = trav.shape
    reach = np.zeros((rows, cols), np.bool_)
    queue = np.empty(rows * cols, np.int64)
    reach[goal_r, goal_c] = True
    queue[0] = goal_r * cols + goal_c
    head, tail = 0, 1
    while head < tail:
        q = queue[head]
        head += 1
        r2 = q // cols
        c2 = q - r2 * cols
        for k in range(8):  # predecessors p = s2 - delta_k with move k legal from p
            r = r2 - _DR[k]
            c = c2 - _DC[k]
            if r < 0 or r >= rows or c < 0 or c >= cols or reach[r, c]:
                continue
            if (mask[r, c] >> k) & 1:
                reach[r, c] = True
                queue[tail] = r * cols + c
                tail += 1
    return reach


@njit(cache=True, nogil=True)
def _initial_values(payoff, mask, reach, goal_r, goal_c, gamma, lambda_goal):
    """Padded [rows + 2, cols + 2] values: goal, best 2-cycle for gamma < 1, -inf elsewhere."""
    rows, cols = payoff.shape
    v = np.full((rows + 2, cols + 2), -np.inf)
    v[goal_r + 1, goal_c + 1] = lambda_goal
    if gamma < 1.0:
        scale = -gamma / (1.0 - gamma * gamma)
        for r in range(rows):
            for c in range(cols):
                m = mask[r, c]
                if m == 0 or not reach[r, c]:
                    continue
                best = -np.inf
                for k in range(8):
                    if (m >> k) & 1:
                        rr = r + _DR[k]
                        cc = c + _DC[k]
                        if rr == goal_r and cc == goal_c:
                            continue  # no bouncing off the absorbing goal
                        c1 = _LEN[k] - payoff[r, c]
                        c2 = _LEN[k] - payoff[rr, cc]
                        val = scale * (c1 + gamma * c2)
                        best = val if val > best else best
                v[r + 1, c + 1] = best
    return v


@njit(inline="always")
def _cand(flat, p, m, bit, length):
    v = flat[p] - length
    return v if (m >> bit) & 1 else -np.inf


@njit(cache=True, nogil=True)
def _sweep(v, payoff, mask, gamma, order, r_lo, r_hi, write):
    """One Gauss-Seidel sweep of rows [r_lo, r_hi) in one of 4 orders; returns the largest increase.

    With write=False nothing changes and the result is the Bellman residual max(TV - V) there.

    ``mask`` is zero on inactive cells (goal, unreachable, obstacles); the 8 candidates are
    unrolled and branch-free (an illegal move gives -inf).
    """
    rows, cols = payoff.shape
    st = cols + 2
    flat = v.reshape(-1)
    pay = payoff.reshape(-1)
    msk = mask.reshape(-1)
    d = 1.4142135623730951
    r_fwd = (order & 1) == 0
    c_fwd = (order & 2) == 0
    biggest = 0.0
    for ri in range(r_hi - r_lo):
        r = r_lo + ri if r_fwd else r_hi - 1 - ri
        base = r * cols
        for ci in range(cols):
            c = ci if c_fwd else cols - 1 - ci
            m = msk[base + c]
            if m == 0:
                continue
            p = (r + 1) * st + c + 1
            # bits in MOVES_DRDC order: N, S, W, E, NW, NE, SE, SW; row + 1 is north.
            b0 = _cand(flat, p + st, m, 0, 1.0)
            b1 = _cand(flat, p - st, m, 1, 1.0)
            b2 = _cand(flat, p - 1, m, 2, 1.0)
            b3 = _cand(flat, p + 1, m, 3, 1.0)
            b4 = _cand(flat, p + st - 1, m, 4, d)
            b5 = _cand(flat, p + st + 1, m, 5, d)
            b6 = _cand(flat, p - st + 1, m, 6, d)
            b7 = _cand(flat, p - st - 1, m, 7, d)
            best = max(max(max(b0, b1), max(b2, b3)), max(max(b4, b5), max(b6, b7)))
            new = gamma * (pay[base + c] + best)
            old = flat[p]
            if new > old:
                if write:
                    flat[p] = new
                gain = new - old
                if gain > biggest:  # -inf -> finite counts as an infinite gain
                    biggest = gain
    return biggest


@njit(cache=True, nogil=True)
def _greedy_policy(v, payoff, mask, reach, policy):
    """policy[r, c] = first k maximising V(s + delta_k) - ||delta_k||; -1 off the active set."""
    rows, cols = payoff.shape
    for r in range(rows):
        for c in range(cols):
            m = mask[r, c]
            if m == 0 or not reach[r, c]:
                policy[r, c] = -1
                continue
            best = -np.inf
            arg = -1
            for k in range(8):
                if (m >> k) & 1:
                    cand = v[r + 1 + _DR[k], c + 1 + _DC[k]] - _LEN[k]
                    if cand > best:
                        best = cand
                        arg = k
            policy[r, c] = arg


@njit(cache=True, nogil=True)
def _evaluate(policy, payoff, goal_r, goal_c, gamma, lambda_goal, v):
    """Exact values of a deterministic policy into padded v (chains to the goal or a cycle)."""
    rows, cols = payoff.shape
    n = rows * cols
    pol = policy.reshape(-1)
    pay = payoff.reshape(-1)
    state = np.zeros(n, np.int8)  # 0 new, 1 on the current chain, 2 done
    pos = np.empty(n, np.int64)
    stack = np.empty(n, np.int64)
    val = np.full(n, -np.inf)
    g = goal_r * cols + goal_c
    state[g] = 2
    val[g] = lambda_goal
    for s0 in range(n):
        if state[s0] != 0 or pol[s0] < 0:
            continue
        sp = 0
        s = s0
        while state[s] == 0:
            k = pol[s]
            if k < 0:  # cannot happen for reachable cells; treat as a dead end
                break
            state[s] = 1
            pos[s] = sp
            stack[sp] = s
            sp += 1
            r = s // cols
            s = (r + _DR[k]) * cols + (s - r * cols) + _DC[k]
        if state[s] == 1:  # a cycle from stack[pos[s]] back to s
            p0 = pos[s]
            length = sp - p0
            if gamma < 1.0:
                acc = 0.0
                disc = 1.0
                for i in range(p0, sp):
                    z = stack[i]
                    k = pol[z]
                    disc *= gamma
                    acc += disc * (pay[z] - _LEN[k])
                cycle_val = acc / (1.0 - disc)
            else:
                cycle_val = -np.inf
            val[s] = cycle_val
            state[s] = 2
            for i in range(sp - 1, p0, -1):
                z = stack[i]
                k = pol[z]
                r = z // cols
                nxt = (r + _DR[k]) * cols + (z - r * cols) + _DC[k]
                val[z] = gamma * (pay[z] - _LEN[k] + val[nxt])
                state[z] = 2
            sp = p0
        elif state[s] == 0:  # dead end (defensive)
            val[s] = -np.inf
            state[s] = 2
        for i in range(sp - 1, -1, -1):
            z = stack[i]
            k = pol[z]
            r = z // cols
            nxt = (r + _DR[k]) * cols + (z - r * cols) + _DC[k]
            val[z] = gamma * (pay[z] - _LEN[k] + val[nxt])
            state[z] = 2
    for r in range(rows):
        for c in range(cols):
            v[r + 1, c + 1] = val[r * cols + c]


@njit(cache=True, nogil=True)
def _improve(v, payoff, mask, reach, gamma, policy, rel_tol):
    """Switch every cell whose best move beats its policy's by more than rel_tol; count them."""
    rows, cols = payoff.shape
    switched = 0
    for r in range(rows):
        for c in range(cols):
            k0 = policy[r, c]
            if k0 < 0:
                continue
            m = mask[r, c]
            cur = v[r + 1 + _DR[k0], c + 1 + _DC[k0]] - _LEN[k0]
            best = cur
            arg = k0
            for k in range(8):
                if (m >> k) & 1:
                    cand = v[r + 1 + _DR[k], c + 1 + _DC[k]] - _LEN[k]
                    if cand > best:
                        best = cand
                        arg = k
            if arg != k0 and gamma * (best - cur) > rel_tol * max(1.0, abs(v[r + 1, c + 1])):
                policy[r, c] = arg
                switched += 1
    return switched


def solve(payoff, traversable, goal_rc, *, gamma, lambda_goal, allow_corner_cutting,
          max_sweeps=10_000, stall_sweeps=200, max_policy_iterations=1_000,
          force_policy_iteration=False):
    """Fixed point of eq. 7 on the grid; returns (values [rows, cols], sweeps, policy iterations).

    Sweeps until a sweep raises no value by more than the target, then checks the Bellman
    residual: if max(TV - V) <= 1e-7 (1 - gamma) the values are within 1e-7 of V* and are
    returned; otherwise (sweeps stalled after ``stall_sweeps`` on a slow geometric tail, e.g.
    an optimal cycle longer than two cells) policy iteration finishes the job exactly.

    Inputs as autopilot.planner's solvers (validated there): float64 payoff, bool traversable,
    a traversable goal. Raises RuntimeError if the sweeps or the policy iterations run out.
    """
    payoff = np.ascontiguousarray(payoff, dtype=np.float64)
    trav = np.ascontiguousarray(traversable, dtype=np.bool_)
    gr, gc = int(goal_rc[0]), int(goal_rc[1])
    mask = legal_move_masks(trav, gr, gc, bool(allow_corner_cutting))
    reach = _reachable(trav, mask, gr, gc)
    mask[~reach] = 0  # inactive: the sweeps skip them, their value stays -inf
    v = _initial_values(payoff, mask, reach, gr, gc, float(gamma), float(lambda_goal))
    rows = payoff.shape[0]
    halves = [(0, rows // 2), (rows // 2, rows)] if rows * payoff.shape[1] >= PARALLEL_MIN_CELLS else [(0, rows)]

    def sweep(order: int, write: bool) -> float:
        # Row blocks in parallel: a block reads its neighbour's boundary row while that is being
        # written, which is benign here: any value read is a valid lower bound (values only rise).
        if len(halves) == 1:
            return _sweep(v, payoff, mask, gamma, order, 0, rows, write)
        future = _executor().submit(_sweep, v, payoff, mask, gamma, order, *halves[0], write)
        gain = _sweep(v, payoff, mask, gamma, order, *halves[1], write)
        return max(gain, future.result())

    gamma = float(gamma)
    # Sweep to a tiny change, then certify: V <= V* and V* - V <= residual / (1 - gamma).
    target = 1e-7 * (1.0 - gamma) if gamma < 1.0 else 1e-12 * max(1.0, abs(float(lambda_goal)))
    sweeps = 0
    while True:
        gain = sweep(sweeps % 4, True)
        sweeps += 1
        if gain <= target and sweeps >= 4:
            break
        if sweeps >= min(max_sweeps, stall_sweeps):
            break
    if not force_policy_iteration and sweep(0, False) <= target:
        return v[1:-1, 1:-1].copy(), sweeps, 0
    if sweeps >= max_sweeps:
        raise RuntimeError(f"fast sweeping did not converge in {max_sweeps} sweeps")
    policy = np.empty(payoff.shape, np.int8)
    _greedy_policy(v, payoff, mask, reach, policy)
    iterations = 0
    while True:
        _evaluate(policy, payoff, gr, gc, float(gamma), float(lambda_goal), v)
        iterations += 1
        if _improve(v, payoff, mask, reach, float(gamma), policy, 1e-12) == 0:
            break
        if iterations >= max_policy_iterations:
            raise RuntimeError(f"policy iteration did not converge in {max_policy_iterations} iterations")
    return v[1:-1, 1:-1].copy(), sweeps, iterations


@njit(cache=True, nogil=True)
def greedy_route_cells(values, payoff, mask, start_r, start_c, goal_r, goal_c, tie_rel):
    """Hill climbing of eq. 9 as autopilot.planner.greedy_route (same tie rule).

    Returns (cells [K, 2], status): status 0 reached the goal, 1 stuck, 2 revisited a cell.
    """
    rows, cols = values.shape
    visited = np.zeros((rows, cols), np.bool_)
    out = np.empty((rows * cols, 2), np.int64)
    r, c = start_r, start_c
    out[0, 0] = r
    out[0, 1] = c
    n = 1
    visited[r, c] = True
    q = np.empty(8)
    while not (r == goal_r and c == goal_c):
        m = mask[r, c]
        best = -np.inf
        for k in range(8):
            if (m >> k) & 1:
                q[k] = payoff[r, c] + values[r + _DR[k], c + _DC[k]] - _LEN[k]
            else:
                q[k] = -np.inf
            if q[k] > best:
                best = q[k]
        if not np.isfinite(best):
            return out[:n].copy(), 1
        thresh = best - tie_rel * max(1.0, abs(best))
        pick = 0
        for k in range(8):
            if q[k] >= thresh:
                pick = k
                break
        r += _DR[pick]
        c += _DC[pick]
        out[n, 0] = r
        out[n, 1] = c
        n += 1
        if visited[r, c]:
            return out[:n].copy(), 2
        visited[r, c] = True
    return out[:n].copy(), 0
