"""A bathymetry grid in metres: depth lookup and the terrain-variation measure of the paper.

Conventions (shared by the simulator, the autopilot and the loaders):
- ``depth_m[row, col]``, positive down, NaN where there is no data or land;
- row 0 is the southernmost row, column 0 the westernmost;
- node (row, col) sits at ``east_m = east0_m + col * cell_m``, ``north_m = north0_m + row * cell_m``
  in the map's local frame (see :class:`mission.geodesy.Georeference`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from mission.geodesy import Georeference


class MapError(ValueError):
    """A map could not be built or loaded; the message names the source and the problem."""


@dataclass(frozen=True, kw_only=True, eq=False)
class BathymetryMap:
    depth_m: np.ndarray
    cell_m: float
    georef: Georeference
    east0_m: float = 0.0
    north0_m: float = 0.0
    name: str = "map"
    source: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        where = self.source or self.name
        depth = np.asarray(self.depth_m)
        if depth.ndim != 2:
            raise MapError(f"{where}: depth grid must be 2-D, got shape {depth.shape}")
        if depth.shape[0] < 2 or depth.shape[1] < 2:
            raise MapError(f"{where}: depth grid must be at least 2x2, got {depth.shape}")
        if not np.issubdtype(depth.dtype, np.floating):
            try:
                depth = depth.astype(np.float64)
            except (TypeError, ValueError):
                raise MapError(f"{where}: depth grid is not numeric (dtype {depth.dtype})") from None
        if not np.isfinite(depth).any():
            raise MapError(f"{where}: depth grid has no valid (finite) cell")
        if not (np.isfinite(self.cell_m) and self.cell_m > 0):
            raise MapError(f"{where}: cell_m must be a positive number, got {self.cell_m}")
        if not (np.isfinite(self.east0_m) and np.isfinite(self.north0_m)):
            raise MapError(f"{where}: east0_m/north0_m must be finite")
        depth = np.where(np.isfinite(depth), depth, np.nan)
        depth.setflags(write=False)
        object.__setattr__(self, "depth_m", depth)

    # --- geometry ---------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        return self.depth_m.shape

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        """(east_min, east_max, north_min, north_max) of the node lattice."""
        rows, cols = self.shape
        return (
            self.east0_m,
            self.east0_m + (cols - 1) * self.cell_m,
            self.north0_m,
            self.north0_m + (rows - 1) * self.cell_m,
        )

    def cell_center(self, row, col):
        """(east_m, north_m) of node (row, col); arrays broadcast."""
        return (
            self.east0_m + np.asarray(col) * self.cell_m,
            self.north0_m + np.asarray(row) * self.cell_m,
        )

    def nearest_cell(self, east_m, north_m):
        """(row, col) of the nearest node, as integer arrays (may lie outside the grid)."""
        col = np.rint((np.asarray(east_m, float) - self.east0_m) / self.cell_m).astype(np.int64)
        row = np.rint((np.asarray(north_m, float) - self.north0_m) / self.cell_m).astype(np.int64)
        return row, col

    def contains_cell(self, row, col) -> np.ndarray:
        rows, cols = self.shape
        row, col = np.asarray(row), np.asarray(col)
        return (row >= 0) & (row < rows) & (col >= 0) & (col < cols)

    # --- lookup -----------------------------------------------------------------------------
    def _bilinear_cells(self, east_m, north_m):
        """(inside, ix, iy, tx, ty): the cell of each point and its fractions inside it."""
        e = np.asarray(east_m, dtype=np.float64)
        n = np.asarray(north_m, dtype=np.float64)
        e, n = np.broadcast_arrays(e, n)
        rows, cols = self.shape
        fx = (e - self.east0_m) / self.cell_m
        fy = (n - self.north0_m) / self.cell_m
        with np.errstate(invalid="ignore"):
            inside = (fx >= 0) & (fx <= cols - 1) & (fy >= 0) & (fy <= rows - 1)
        fx = np.where(inside, fx, 0.0)
        fy = np.where(inside, fy, 0.0)
        # The last node belongs to the cell on its left/below so that x = cols-1 stays in range.
        ix = np.minimum(fx.astype(np.int64), cols - 2)
        iy = np.minimum(fy.astype(np.int64), rows - 2)
        return inside, ix, iy, fx - ix, fy - iy

    def depth_at(self, east_m, north_m) -> np.ndarray:
        """Bilinear depth at N points; NaN outside the lattice or where a corner has no data.

        Exact at nodes. Vectorised: one gather of four corners, no Python loop.
        """
        inside, ix, iy, tx, ty = self._bilinear_cells(east_m, north_m)
        cols = self.shape[1]
        flat = self._depth_flat
        nan_flat = self._nan_flat
        k = iy * cols + ix
        w00 = (1 - tx) * (1 - ty)
        w01 = tx * (1 - ty)
        w10 = (1 - tx) * ty
        w11 = tx * ty
        out = w00 * flat[k] + w01 * flat[k + 1] + w10 * flat[k + cols] + w11 * flat[k + cols + 1]
        # A corner without data poisons the value only if it carries weight, so a node next to a
        # hole is still exact.
        bad = (
            (w00 > 0) & nan_flat[k]
            | (w01 > 0) & nan_flat[k + 1]
            | (w10 > 0) & nan_flat[k + cols]
            | (w11 > 0) & nan_flat[k + cols + 1]
        )
        inside &= ~bad
        return np.where(inside, out, np.nan)

    def depth_gradient_at(self, east_m, north_m) -> tuple[np.ndarray, np.ndarray]:
        """(dd/de, dd/dn) in m/m of the bilinear surface :meth:`depth_at` interpolates.

        Taken on the same cell as ``depth_at``, so it is exact for a planar map and is the
        derivative of the lookup the filter and the simulator use. NaN off the lattice or where
        any of the cell's four corners has no data (the gradient needs all four, even where
        ``depth_at`` is still defined). Vectorised over points; arrays broadcast.
        """
        inside, ix, iy, tx, ty = self._bilinear_cells(east_m, north_m)
        depth = self.depth_m
        cell = self.cell_m
        d00 = depth[iy, ix]
        d01 = depth[iy, ix + 1]
        d10 = depth[iy + 1, ix]
        d11 = depth[iy + 1, ix + 1]
        # d = (1-tx)(1-ty) d00 + tx(1-ty) d01 + (1-tx) ty d10 + tx ty d11, differentiated; a NaN
        # corner makes the result NaN by itself.
        d_east = ((1 - ty) * (d01 - d00) + ty * (d11 - d10)) / cell
        d_north = ((1 - tx) * (d10 - d00) + tx * (d11 - d01)) / cell
        return np.where(inside, d_east, np.nan), np.where(inside, d_north, np.nan)

    @cached_property
    def _depth_flat(self) -> np.ndarray:
        # NaN stored as 0 so that zero-weight corners contribute nothing; see _nan_flat.
        return np.nan_to_num(np.ascontiguousarray(self.depth_m, dtype=np.float64).ravel(), nan=0.0)

    @cached_property
    def _nan_flat(self) -> np.ndarray:
        return ~np.isfinite(self.depth_m).ravel()

    # --- terrain measures -------------------------------------------------------------------
    @cached_property
    def gradient_grid_m_per_m(self) -> tuple[np.ndarray, np.ndarray]:
        """(d depth/d east, d depth/d north) at every node, central differences in m/m.

        0 where the difference involves missing data, or at a node without data (no information
        there). Read-only.
        """
        d_north, d_east = np.gradient(self.depth_m, self.cell_m)
        # A hole's own central difference skips it, so mask the hole itself as well.
        valid = np.isfinite(d_north) & np.isfinite(d_east) & np.isfinite(self.depth_m)
        d_east = np.where(valid, d_east, 0.0)
        d_north = np.where(valid, d_north, 0.0)
        for grid in (d_east, d_north):
            grid.setflags(write=False)
        return d_east, d_north

    @cached_property
    def terrain_slope(self) -> np.ndarray:
        """max(|d depth/d east|, |d depth/d north|) in m/m: eq. 4's measure before normalising."""
        d_east, d_north = self.gradient_grid_m_per_m
        slope = np.maximum(np.abs(d_east), np.abs(d_north))
        slope.setflags(write=False)
        return slope

    @cached_property
    def terrain_variation(self) -> np.ndarray:
        """M_I of the paper's eq. 4: :attr:`terrain_slope` scaled to [0, 1] by its peak.

        Cells whose gradient involves missing data get 0 (no information there). A perfectly
        flat map gives all zeros. (The planner can normalise by a quantile instead:
        :mod:`autopilot.route_costs`.)
        """
        mi = self.terrain_slope
        peak = mi.max()
        mi = mi / peak if peak > 0 else mi.copy()
        mi.setflags(write=False)
        return mi

    def traversable(self, min_depth_m: float) -> np.ndarray:
        """Boolean grid: data present and seafloor at least ``min_depth_m`` deep."""
        with np.errstate(invalid="ignore"):
            return np.isfinite(self.depth_m) & (self.depth_m >= min_depth_m)

    # --- geodesy ----------------------------------------------------------------------------
    def to_local(self, lat_deg, lon_deg):
        return self.georef.to_local(lat_deg, lon_deg)

    def to_geodetic(self, east_m, north_m):
        return self.georef.to_geodetic(east_m, north_m)
