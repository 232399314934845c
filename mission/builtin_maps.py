"""The built-in maps: the paper's toy seafloor and a real Salish Sea grid.

``toy`` (França et al. 2015, Fig. 2): a flat floor at 30 m with two bumps, 1 m cells, 81 x 70
nodes (east 0..80 m, north -15..54 m; node (row, col) at east = col m, north = row - 15 m, so the
paper's cell (x, y) is the point east = x m, north = y m). Each bump is a raised cosine
``depth = 30 - 6 * (1 + cos(pi r / 14)) / 2`` for r < 14 m (flat beyond), centred at
(east, north) = (25, 33) m and (50, 7) m: 15.4 m either side of the straight line from
start (15, 15) to goal (60, 25), at 30 % and 70 % of its length. A raised cosine rather than a
Gaussian because its slope ends exactly at r = 14 m, so:

- the straight segment from start to goal crosses only flat floor (M_I < 0.025 on every corner
  of every cell it touches; the central differences of its outermost cells just reach the rim),
  as the paper's Fig. 3 requires;
- one bump lies north and one south of that line, both in the middle half in east, and their
  informative rings (M_I > 0.3, 1.4 m < r < 12.6 m) come within 3 m of it: an S-shaped detour over
  both bumps costs about 15 % more length, which the planner takes (paper Fig. 4);
- the shallowest point is 24 m deep: a vehicle at 20 m depth with 2 m clearance passes over.

``salish-sea``: matplotlib's sample ``topobathy.npz`` (topography and bathymetry of the Salish
Sea, 48.0..50.0 N, 126.0..122.0 W, 91 x 120 nodes, latitudes evenly spaced in Mercator
so about 2.4 km north-south and 2.4 km east-west). Sea cells only (elevation < 0), regridded with
:func:`mission.map_io.regrid_geographic` onto 2000 m cells (slightly finer than the source, so no
sounding is averaged away) in a local tangent frame centred on the grid centre (49.0003 N,
123.99995 W). The experiment route (chosen by planning 1,500 random start/goal pairs 16-40 km
apart and keeping the pair whose localization-aware route gains the most informative cells over
the shortest route, with the shortest route at least 70 % flat) runs west along the Strait of
Juan de Fuca: start (-40000, -60000) m (48.4595 N, 124.5408 W), goal (-60000, -58000) m
(48.4758 N, 124.8115 W), 20.1 km; along the straight segment the depth stays above 235 m and
80 % of it has M_I < 0.05, while the localization-aware route (24.1 km) dips south onto the
strait's flank.

Maps are built once per process (``functools.lru_cache``) and are immutable, so every caller
shares the same object.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np

from mission.bathymetry import BathymetryMap, MapError
from mission.geodesy import Georeference
from mission.map_io import regrid_geographic

# --- toy ---------------------------------------------------------------------------------------
TOY_ORIGIN_LAT_DEG = 41.15  # at sea off Leixões (Porto), the LAUV's home waters
TOY_ORIGIN_LON_DEG = -8.75
TOY_COLS = 81  # east 0..80 m
TOY_ROWS = 70  # north -15..54 m
TOY_NORTH0_M = -15.0
TOY_CELL_M = 1.0
TOY_FLOOR_DEPTH_M = 30.0
TOY_BUMP_HEIGHT_M = 6.0
TOY_BUMP_RADIUS_M = 14.0
TOY_BUMP_CENTRES_EN_M: tuple[tuple[float, float], ...] = ((25.0, 33.0), (50.0, 7.0))
TOY_START_EN_M = (15.0, 15.0)
TOY_GOAL_EN_M = (60.0, 25.0)

# --- salish-sea ---------------------------------------------------------------------------------
SALISH_CELL_M = 2000.0
SALISH_START_EN_M = (-40000.0, -60000.0)
SALISH_GOAL_EN_M = (-60000.0, -58000.0)
SALISH_SAMPLE_DATA = "topobathy.npz"


@functools.lru_cache(maxsize=None)
def toy_map() -> BathymetryMap:
    """The paper's Fig. 2 seafloor (see the module docstring for the exact design)."""
    east_m, north_m = np.meshgrid(
        np.arange(TOY_COLS) * TOY_CELL_M, TOY_NORTH0_M + np.arange(TOY_ROWS) * TOY_CELL_M
    )
    depth_m = np.full(east_m.shape, TOY_FLOOR_DEPTH_M)
    for ce, cn in TOY_BUMP_CENTRES_EN_M:
        r = np.hypot(east_m - ce, north_m - cn)
        bump = 0.5 * TOY_BUMP_HEIGHT_M * (1.0 + np.cos(np.pi * np.minimum(r, TOY_BUMP_RADIUS_M) / TOY_BUMP_RADIUS_M))
        depth_m -= bump
    return BathymetryMap(
        depth_m=depth_m,
        cell_m=TOY_CELL_M,
        georef=Georeference.local_tangent(TOY_ORIGIN_LAT_DEG, TOY_ORIGIN_LON_DEG),
        east0_m=0.0,
        north0_m=TOY_NORTH0_M,
        name="toy",
        source="built-in: França et al. 2015 Fig. 2 (flat floor, two raised-cosine bumps)",
    )


@functools.lru_cache(maxsize=None)
def salish_sea_map() -> BathymetryMap:
    """Salish Sea bathymetry from matplotlib's sample data, on 2000 m metric cells."""
    import matplotlib.cbook as cbook

    try:
        with cbook.get_sample_data(SALISH_SAMPLE_DATA) as dem:
            elevation_m = np.asarray(dem["topo"], dtype=np.float64)
            lon_deg = np.asarray(dem["longitude"], dtype=np.float64)
            lat_deg = np.asarray(dem["latitude"], dtype=np.float64)
    except (OSError, KeyError, ValueError) as exc:
        raise MapError(f"salish-sea: matplotlib sample data {SALISH_SAMPLE_DATA} unavailable ({exc})") from None
    with np.errstate(invalid="ignore"):
        depth_m = np.where(elevation_m < 0, -elevation_m, np.nan)
    return regrid_geographic(
        lat_deg,
        lon_deg,
        depth_m,
        cell_m=SALISH_CELL_M,
        name="salish-sea",
        source=f"built-in: matplotlib sample data {SALISH_SAMPLE_DATA} (Salish Sea), sea cells",
        rectilinear=True,  # the sample's latitudes are evenly spaced in Mercator, not in degrees
    )


BUILDERS: dict[str, Callable[[], BathymetryMap]] = {
    "toy": toy_map,
    "salish-sea": salish_sea_map,
}


def builtin_map(name: str) -> BathymetryMap:
    """The built-in map called ``name`` (one of ``BUILDERS``)."""
    try:
        builder = BUILDERS[name]
    except KeyError:
        raise MapError(f"{name}: not a built-in map (built-in maps: {', '.join(BUILDERS)})") from None
    return builder()
