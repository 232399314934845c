"""mission.fence_geometry: signed distances, inside/outside for many points, rasterisation."""

from __future__ import annotations

import numpy as np
import pytest

from mission.fence_geometry import LocalGeofence, circle_signed_distance_m, polygon_signed_distance_m
from mission.maps import load_map

SQUARE = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])


def test_polygon_signed_distance_inside_outside_and_on_edges():
    pts = np.array([[5.0, 5.0], [1.0, 5.0], [-2.0, 5.0], [12.0, 13.0], [10.0, 5.0]])
    d = polygon_signed_distance_m(SQUARE, pts)
    assert d == pytest.approx([5.0, 1.0, -2.0, -np.hypot(2.0, 3.0), 0.0])


def test_polygon_orientation_and_closing_vertex_do_not_matter():
    pts = np.random.default_rng(1).uniform(-5, 15, size=(200, 2))
    cw = SQUARE[::-1]
    closed = np.vstack([SQUARE, SQUARE[:1]])
    a = polygon_signed_distance_m(SQUARE, pts)
    assert polygon_signed_distance_m(cw, pts) == pytest.approx(a)
    assert LocalGeofence(inclusion_polygons_en_m=(closed,)).signed_distance_m(pts) == pytest.approx(a)


def test_concave_polygon():
    # An L: the notch (7, 7) is outside.
    ell = np.array([[0, 0], [10, 0], [10, 5], [5, 5], [5, 10], [0, 10]], dtype=float)
    d = polygon_signed_distance_m(ell, [[7.0, 7.0], [2.0, 7.0], [7.0, 2.0]])
    assert d[0] == pytest.approx(-2.0)
    assert d[1] == pytest.approx(2.0)
    assert d[2] == pytest.approx(2.0)


def test_circle_signed_distance():
    assert circle_signed_distance_m((0.0, 0.0, 5.0), [[3.0, 4.0], [0.0, 1.0], [0.0, 8.0]]) == pytest.approx([0.0, 4.0, -3.0])


def test_allowed_area_is_inside_every_inclusion_and_outside_every_exclusion():
    fence = LocalGeofence(
        inclusion_polygons_en_m=(SQUARE,),
        inclusion_circles_en_m=((10.0, 5.0, 6.0),),
        exclusion_circles_en_m=((7.0, 5.0, 1.0),),
    )
    pts = np.array([[8.0, 8.0], [2.0, 5.0], [7.0, 5.0], [12.0, 5.0]])
    # (8, 8): inside both inclusions (2 from the square's edge, 6 - hypot(2, 3) from the circle).
    assert fence.contains(pts).tolist() == [True, False, False, False]
    d = fence.signed_distance_m(pts)
    assert d[0] == pytest.approx(min(2.0, 6.0 - np.hypot(2.0, 3.0)))
    assert d[2] == pytest.approx(-1.0)  # the centre of the exclusion circle
    shape, dist = fence.nearest_limit([7.0, 5.0])
    assert shape.name == "exclusion circle 1" and dist == pytest.approx(-1.0)
    assert [s.name for s in fence.shapes] == ["inclusion polygon 1", "inclusion circle 1", "exclusion circle 1"]


def test_empty_fence_allows_everything():
    fence = LocalGeofence()
    assert fence.empty
    assert np.isinf(fence.signed_distance_m([[1.0, 2.0]])).all()
    assert fence.nearest_limit([0.0, 0.0]) == (None, float("inf"))


def test_many_points_at_once_match_one_by_one():
    fence = LocalGeofence(inclusion_polygons_en_m=(SQUARE * 3,), exclusion_polygons_en_m=(SQUARE + 10,))
    pts = np.random.default_rng(2).uniform(-5, 35, size=(5000, 2))
    many = fence.signed_distance_m(pts)
    one = np.array([fence.signed_distance_m(p)[0] for p in pts[:50]])
    assert many[:50] == pytest.approx(one)


def test_rasterised_grid_is_the_signed_distance_at_cell_centres():
    bathy = load_map("toy")
    fence = LocalGeofence(exclusion_circles_en_m=((40.0, 20.0, 8.0),))
    grid = fence.signed_distance_grid_m(bathy)
    assert grid.shape == bathy.depth_m.shape
    row, col = bathy.nearest_cell(40.0, 20.0)
    assert grid[int(row), int(col)] == pytest.approx(-8.0, abs=0.8)
    row, col = bathy.nearest_cell(60.0, 20.0)
    assert grid[int(row), int(col)] == pytest.approx(12.0, abs=0.8)


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="N >= 3"):
        LocalGeofence(inclusion_polygons_en_m=(np.array([[0.0, 0.0], [1.0, 1.0]]),))
    with pytest.raises(ValueError, match="radius"):
        LocalGeofence(exclusion_circles_en_m=((0.0, 0.0, -1.0),))
    with pytest.raises(ValueError, match="non-finite"):
        LocalGeofence(inclusion_polygons_en_m=(np.array([[0.0, 0.0], [1.0, np.nan], [1.0, 1.0]]),))
