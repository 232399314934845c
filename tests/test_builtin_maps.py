"""The built-in maps pin the properties the experiments rely on."""

from __future__ import annotations

import numpy as np
import pytest

from mission import builtin_maps as bm
from mission.bathymetry import MapError
from mission.maps import load_map


def segment_distance_m(east, north, start, goal) -> np.ndarray:
    """Distance from points to the segment start-goal."""
    p = np.stack([np.asarray(east, float), np.asarray(north, float)], axis=-1)
    s, g = np.asarray(start, float), np.asarray(goal, float)
    d = g - s
    t = np.clip(((p - s) @ d) / (d @ d), 0.0, 1.0)
    return np.linalg.norm(p - (s + t[..., None] * d), axis=-1)


def side_of_line(east, north, start, goal) -> np.ndarray:
    """+1 left of (north of, for an eastward line) start->goal, -1 right."""
    (se, sn), (ge, gn) = start, goal
    return np.sign((ge - se) * (np.asarray(north) - sn) - (gn - sn) * (np.asarray(east) - se))


def segment_points(start, goal, n: int = 2001):
    t = np.linspace(0.0, 1.0, n)[:, None]
    p = np.asarray(start, float) + t * (np.asarray(goal, float) - np.asarray(start, float))
    return p[:, 0], p[:, 1]


# --- toy ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def toy():
    return load_map("toy")


def test_toy_layout(toy):
    assert toy.shape == (70, 81) and toy.cell_m == 1.0
    assert toy.extent_m == (0.0, 80.0, -15.0, 54.0)
    assert toy.cell_center(30, 15) == (15.0, 15.0)  # the paper's cell (15, 15)
    assert toy.nearest_cell(60.0, 25.0) == (40, 60)
    assert toy.depth_m[69, 80] == 30.0  # flat floor far from the bumps
    assert toy.depth_at(15.0, 15.0) == 30.0 and toy.depth_at(60.0, 25.0) == 30.0
    east, north = toy.to_local(bm.TOY_ORIGIN_LAT_DEG, bm.TOY_ORIGIN_LON_DEG)
    assert float(east) == pytest.approx(0.0, abs=1e-9) and float(north) == pytest.approx(0.0, abs=1e-9)
    assert bm.TOY_START_EN_M == (15.0, 15.0) and bm.TOY_GOAL_EN_M == (60.0, 25.0)


def test_toy_bumps_are_where_documented(toy):
    for ce, cn in bm.TOY_BUMP_CENTRES_EN_M:
        assert toy.depth_at(ce, cn) == pytest.approx(bm.TOY_FLOOR_DEPTH_M - bm.TOY_BUMP_HEIGHT_M, abs=1e-6)


def test_toy_a_straight_line_crosses_flat_floor_only(toy):
    # Every corner node of every cell the segment touches: M_I < 0.05.
    east, north = segment_points(bm.TOY_START_EN_M, bm.TOY_GOAL_EN_M)
    col0, row0 = np.floor(east).astype(int), np.floor(north - bm.TOY_NORTH0_M).astype(int)
    mi = toy.terrain_variation
    corners = [mi[np.minimum(row0 + dr, 69), np.minimum(col0 + dc, 80)] for dr in (0, 1) for dc in (0, 1)]
    assert np.max(corners) < 0.05


def test_toy_bumps_are_central_one_each_side_and_worth_a_detour(toy):
    start, goal = bm.TOY_START_EN_M, bm.TOY_GOAL_EN_M
    e_min, e_max, _, _ = toy.extent_m
    centres = np.array(bm.TOY_BUMP_CENTRES_EN_M)
    quarter = 0.25 * (e_max - e_min)
    assert ((centres[:, 0] >= e_min + quarter) & (centres[:, 0] <= e_max - quarter)).all()
    assert sorted(side_of_line(centres[:, 0], centres[:, 1], start, goal)) == [-1.0, 1.0]

    rows, cols = np.nonzero(toy.terrain_variation > 0.3)
    east, north = toy.cell_center(rows, cols)
    dist = segment_distance_m(east, north, start, goal)
    side = side_of_line(east, north, start, goal)
    for s in (-1.0, 1.0):
        nearest = dist[side == s].min()
        assert 1.5 <= nearest <= 6.0, f"informative region on side {s} is {nearest:.1f} m away"


def test_toy_bumps_leave_clearance(toy):
    assert np.nanmin(toy.depth_m) >= 23.0  # 20 m vehicle depth + 2 m clearance + margin
    assert toy.traversable(22.0).all()


def test_toy_is_cached_and_immutable(toy):
    assert bm.toy_map() is toy and load_map("toy") is toy
    assert not toy.depth_m.flags.writeable
    with pytest.raises(AttributeError):
        toy.cell_m = 2.0


# --- salish-sea -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def salish():
    return load_map("salish-sea")


def test_salish_depths_are_plausible(salish):
    assert salish.cell_m == bm.SALISH_CELL_M
    assert np.nanmax(salish.depth_m) > 200.0
    assert np.nanmin(salish.depth_m) > 0.0
    assert np.isnan(salish.depth_at(*salish.to_local(49.28, -123.12)))  # Vancouver: land
    assert 250.0 < salish.depth_at(*salish.to_local(49.2, -123.6)) < 450.0  # Strait of Georgia
    lat, lon = salish.to_geodetic(0.0, 0.0)  # frame centred on the grid
    assert float(lat) == pytest.approx(49.0, abs=0.01) and float(lon) == pytest.approx(-124.0, abs=0.01)


def test_salish_route_is_traversable_and_flat(salish):
    start, goal = bm.SALISH_START_EN_M, bm.SALISH_GOAL_EN_M
    length_m = float(np.hypot(goal[0] - start[0], goal[1] - start[1]))
    assert 15_000.0 <= length_m <= 60_000.0
    assert salish.depth_at(*start) >= 60.0 and salish.depth_at(*goal) >= 60.0
    east, north = segment_points(start, goal)
    assert np.nanmin(salish.depth_at(east, north)) > 30.0
    assert not np.isnan(salish.depth_at(east, north)).any()
    row, col = salish.nearest_cell(east, north)
    assert np.mean(salish.terrain_variation[row, col] < 0.05) >= 0.8


def test_salish_informative_slopes_within_a_detour(salish):
    start, goal = bm.SALISH_START_EN_M, bm.SALISH_GOAL_EN_M
    rows, cols = np.nonzero(salish.terrain_variation > 0.3)
    dist = segment_distance_m(*salish.cell_center(rows, cols), start, goal)
    assert dist.min() <= 10_000.0


def test_salish_is_cached(salish):
    assert bm.salish_sea_map() is salish


def test_unknown_builtin():
    with pytest.raises(MapError, match="not a built-in map"):
        bm.builtin_map("atlantis")
