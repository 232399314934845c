"""What a cell of the map is worth to a route: terrain payoffs and hazard margins.

Pure numerical core (grids in, grids out) used by :mod:`autopilot.planner`.

Terrain payoffs (the ``M_I`` in [0, 1] of the paper's Algorithm 1, before ``λ_c`` is
subtracted):

- ``threshold`` (the paper's eq. 4): the steepest gradient component of each cell, normalised.
  The paper divides by the map's single steepest cell. On a real harbour map that cell is a
  quay wall or a cliff (0.45-0.75 m/m) while the seafloor's median gradient is 0.01-0.03 m/m,
  so only 2-4 % of the cells pass α = 0.3 and the payoff only breaks ties between equally
  short routes. ``terrain_quantile`` < 1 divides by that quantile of the traversable cells'
  gradients instead (clipped at 1); 1.0 is the paper's peak.
- ``information``: the Fisher information about the horizontal position that one crossing of
  the cell gives the filter, ``I = |∇d|² / (σ_s² / n_pings + σ_map² / n_map)`` (1/m²), with
  ``n_pings = cell / ping spacing`` sonar pings and ``n_map = max(1, cell / map error length)``
  independent map errors per cell (a correlated map error does not average out within its
  correlation length). It is mapped to [0, 1) by ``M = I σ_ref² / (1 + I σ_ref²)``: a cell
  whose crossing alone would bring the position to ``σ_ref`` (``information_sigma_m``) is worth
  one half, flat floor nothing, a cliff nearly one. Its units are the filter's accuracy, so
  the same σ_ref means the same thing on a 1 m toy grid and a 10 m survey. (It is the trace of
  the gradient outer product ``g gᵀ / σ²``; a scalar payoff cannot say that two crossings in the
  same direction are worth less than two in different directions.)

Hazard margins. Every non-traversable cell (too shallow at the vehicle's depth plus clearance,
land, no data) and everything off the grid is a hazard. :func:`hazard_distance_m` is the
Euclidean distance transform of the traversable cells: the distance from a cell's centre to the
nearest hazard cell's centre, less half a cell (so a cell next to a hazard is half a cell from
its edge). Cells closer than the hard margin are not entered (:func:`margin_traversable`); a
soft cost falls linearly from ``soft_cost`` at the hard margin to 0 at ``hard + soft width``,
so routes keep away from walls where it is cheap to do so.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = [
    "cells_information_per_m2",
    "escape_cells",
    "hazard_distance_m",
    "hazard_soft_cost",
    "information_payoff",
    "margin_traversable",
    "threshold_terrain_measure",
]


def threshold_terrain_measure(slope: np.ndarray, traversable: np.ndarray, quantile: float) -> np.ndarray:
    """The paper's M_I in [0, 1]: ``slope`` (m/m, >= 0) over its ``quantile`` on the traversable
    cells, clipped at 1 (quantile 1 = the steepest traversable cell)."""
    slope = np.asarray(slope, dtype=np.float64)
    if not 0.0 < quantile <= 1.0:
        raise ValueError(f"quantile must be in (0, 1], got {quantile!r}")
    values = slope[np.asarray(traversable, dtype=bool)]
    scale = float(np.quantile(values, quantile)) if values.size else 0.0
    if not scale > 0.0:
        return np.zeros_like(slope)
    return np.clip(slope / scale, 0.0, 1.0)


def cells_information_per_m2(
    gradient_sq: np.ndarray,
    *,
    cell_m: float,
    sonar_sigma_m: float,
    map_sigma_m: float,
    map_error_length_m: float,
    ping_spacing_m: float,
) -> np.ndarray:
    """Fisher information (1/m², trace) about the position from one crossing of each cell."""
    n_pings = max(1.0, cell_m / ping_spacing_m)
    # A white map error (no correlation length) averages like the sonar's noise.
    n_map = max(1.0, cell_m / map_error_length_m) if map_error_length_m > 0 else n_pings
    variance_m2 = sonar_sigma_m**2 / n_pings + map_sigma_m**2 / n_map
    return np.asarray(gradient_sq, dtype=np.float64) / variance_m2


def information_payoff(information_per_m2: np.ndarray, information_sigma_m: float) -> np.ndarray:
    """``I σ_ref² / (1 + I σ_ref²)`` in [0, 1): one half where a crossing gives σ_ref."""
    x = np.asarray(information_per_m2, dtype=np.float64) * information_sigma_m**2
    return x / (1.0 + x)


def hazard_distance_m(traversable: np.ndarray, cell_m: float) -> np.ndarray:
    """Distance (m) from each traversable cell to the nearest hazard cell's edge; 0 on hazards.

    Off the grid counts as hazard: the vehicle knows nothing there.
    """
    trav = np.asarray(traversable, dtype=bool)
    padded = np.zeros((trav.shape[0] + 2, trav.shape[1] + 2), dtype=bool)
    padded[1:-1, 1:-1] = trav
    centres_cells = ndimage.distance_transform_edt(padded)[1:-1, 1:-1]
    return np.where(trav, np.maximum(centres_cells - 0.5, 0.0) * cell_m, 0.0)


def margin_traversable(traversable: np.ndarray, distance_m: np.ndarray, margin_m: float) -> np.ndarray:
    """Traversable cells at least ``margin_m`` from every hazard."""
    return np.asarray(traversable, dtype=bool) & (np.asarray(distance_m) >= margin_m)


def hazard_soft_cost(distance_m: np.ndarray, *, margin_m: float, soft_width_m: float, soft_cost: float) -> np.ndarray:
    """Extra cost per move out of each cell: ``soft_cost`` at the hard margin, 0 beyond
    ``margin_m + soft_width_m``, linear between (0 everywhere if the width is 0)."""
    distance_m = np.asarray(distance_m, dtype=np.float64)
    if soft_width_m <= 0.0 or soft_cost <= 0.0:
        return np.zeros_like(distance_m)
    return soft_cost * np.clip(1.0 - (distance_m - margin_m) / soft_width_m, 0.0, 1.0)


def escape_cells(
    traversable: np.ndarray, distance_m: np.ndarray, start_rc: tuple[int, int], margin_m: float
) -> list[tuple[int, int]] | None:
    """The cells from ``start_rc`` (inside the margin) out to the first cell outside it, each
    step to the traversable 4-neighbour farthest from the hazards; None if no such climb exists
    (the start sits in water narrower than twice the margin).

    Used for a start or a goal inside the hard margin: the route leaves (or reaches) it the
    steepest way away from the hazard instead of being refused.
    """
    trav = np.asarray(traversable, dtype=bool)
    rows, cols = trav.shape
    cell = (int(start_rc[0]), int(start_rc[1]))
    path = [cell]
    # Orthogonal steps only, so that no step cuts the corner of a hazard cell.
    while distance_m[cell] < margin_m:
        best, best_d = None, distance_m[cell]
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            r, c = cell[0] + dr, cell[1] + dc
            if 0 <= r < rows and 0 <= c < cols and trav[r, c] and distance_m[r, c] > best_d:
                best, best_d = (r, c), distance_m[r, c]
        if best is None:
            return None
        cell = best  # the distance strictly increases, so the climb ends
        path.append(cell)
    return path

