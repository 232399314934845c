"""BathymetryMap lookup and terrain variation, and Georeference geodesy."""

from __future__ import annotations

import numpy as np
import pyproj
import pytest

from mission.bathymetry import BathymetryMap, MapError
from mission.geodesy import Georeference

GEOREF = Georeference.local_tangent(41.15, -8.75)


def make_map(depth_m: np.ndarray, *, cell_m: float = 1.0, east0_m: float = 0.0, north0_m: float = 0.0) -> BathymetryMap:
    return BathymetryMap(depth_m=depth_m, cell_m=cell_m, georef=GEOREF, east0_m=east0_m, north0_m=north0_m)


def plane_map(a: float = 20.0, b: float = 0.3, c: float = -0.2, *, rows: int = 30, cols: int = 40):
    """Nodes of z = a + b*east + c*north on an offset, non-unit grid."""
    cell, e0, n0 = 2.5, -40.0, 100.0
    east, north = np.meshgrid(e0 + np.arange(cols) * cell, n0 + np.arange(rows) * cell)
    return make_map(a + b * east + c * north, cell_m=cell, east0_m=e0, north0_m=n0), (a, b, c)


# --- lookup ---------------------------------------------------------------------------------------
def test_lookup_is_exact_on_nodes():
    rng = np.random.default_rng(1)
    depth = rng.uniform(5.0, 50.0, size=(12, 17))
    m = make_map(depth, cell_m=3.0, east0_m=10.0, north0_m=-5.0)
    rows, cols = np.meshgrid(np.arange(12), np.arange(17), indexing="ij")
    east, north = m.cell_center(rows, cols)
    np.testing.assert_array_equal(m.depth_at(east, north), depth)


def test_bilinear_reproduces_a_plane_between_nodes():
    m, (a, b, c) = plane_map()
    rng = np.random.default_rng(2)
    e_min, e_max, n_min, n_max = m.extent_m
    east = rng.uniform(e_min, e_max, 5000)
    north = rng.uniform(n_min, n_max, 5000)
    np.testing.assert_allclose(m.depth_at(east, north), a + b * east + c * north, rtol=0, atol=1e-9)


def test_lookup_on_far_edges_is_inside():
    m, (a, b, c) = plane_map()
    e_min, e_max, n_min, n_max = m.extent_m
    got = m.depth_at([e_max, e_min, e_max], [n_max, n_max, n_min])
    np.testing.assert_allclose(got, a + b * np.array([e_max, e_min, e_max]) + c * np.array([n_max, n_max, n_min]))


def test_lookup_outside_the_map_is_nan():
    m, _ = plane_map()
    e_min, e_max, n_min, n_max = m.extent_m
    east = np.array([e_min - 0.01, e_max + 0.01, 0.5 * (e_min + e_max), 0.5 * (e_min + e_max)])
    north = np.array([n_min + 1, n_min + 1, n_min - 0.01, n_max + 0.01])
    assert np.isnan(m.depth_at(east, north)).all()


def test_lookup_is_nan_where_one_corner_is_nan():
    depth = np.full((6, 6), 20.0)
    depth[2, 3] = np.nan
    m = make_map(depth)
    # The four cells around node (row 2, col 3) = (east 3, north 2) need it as a corner.
    east = np.array([2.5, 3.5, 2.5, 3.5])
    north = np.array([1.5, 1.5, 2.5, 2.5])
    assert np.isnan(m.depth_at(east, north)).all()
    # Cells not touching it still have data.
    np.testing.assert_array_equal(m.depth_at([0.5, 4.5, 0.5], [0.5, 4.5, 4.5]), 20.0)


def test_a_million_points_in_one_call():
    m, (a, b, c) = plane_map()
    rng = np.random.default_rng(3)
    e_min, e_max, n_min, n_max = m.extent_m
    east = rng.uniform(e_min, e_max, 1_000_000)
    north = rng.uniform(n_min, n_max, 1_000_000)
    got = m.depth_at(east, north)
    assert got.shape == (1_000_000,)
    np.testing.assert_allclose(got, a + b * east + c * north, atol=1e-9)


def test_lookup_broadcasts_and_keeps_shape():
    m, _ = plane_map()
    assert m.depth_at(np.zeros((3, 4)), 110.0).shape == (3, 4)


def test_nearest_cell_and_contains_cell():
    m, _ = plane_map()
    row, col = m.nearest_cell([-40.0, -38.6, -1000.0], [100.0, 101.3, 100.0])
    np.testing.assert_array_equal(row, [0, 1, 0])
    np.testing.assert_array_equal(col, [0, 1, -384])
    np.testing.assert_array_equal(m.contains_cell(row, col), [True, True, False])


# --- terrain variation -------------------------------------------------------------------------------
def grid_en(rows: int, cols: int, cell_m: float):
    return np.meshgrid(np.arange(cols) * cell_m, np.arange(rows) * cell_m)


def test_terrain_variation_of_a_uniform_slope_is_one():
    east, _ = grid_en(20, 30, 2.0)
    mi = make_map(30.0 + 0.5 * east, cell_m=2.0).terrain_variation
    np.testing.assert_allclose(mi[1:-1, 1:-1], 1.0, atol=1e-12)


def test_terrain_variation_normalises_by_the_steepest_component():
    # East slope 0.1 everywhere; north slope 0.4 only in the northern half.
    rows, cols, cell = 40, 30, 1.0
    east, north = grid_en(rows, cols, cell)
    n_mid = 20.0
    depth = 30.0 + 0.1 * east + 0.4 * np.maximum(north - n_mid, 0.0)
    mi = make_map(depth, cell_m=cell).terrain_variation
    assert mi.max() == pytest.approx(1.0)
    np.testing.assert_allclose(mi[22:-1, 1:-1], 1.0, atol=1e-12)  # |d/dnorth| = 0.4 dominates
    np.testing.assert_allclose(mi[1:19, 1:-1], 0.1 / 0.4, atol=1e-12)  # only |d/deast| = 0.1


def test_terrain_variation_of_a_flat_map_is_zero():
    mi = make_map(np.full((5, 7), 12.0)).terrain_variation
    np.testing.assert_array_equal(mi, 0.0)


def test_terrain_variation_is_read_only_and_finite_next_to_missing_data():
    east, _ = grid_en(8, 8, 1.0)
    depth = 30.0 + 0.5 * east
    depth[4, 4] = np.nan
    mi = make_map(depth).terrain_variation
    assert np.isfinite(mi).all()
    assert mi[1, 1] == pytest.approx(1.0)
    assert not mi.flags.writeable


def test_terrain_variation_is_zero_wherever_the_gradient_involves_missing_data():
    east, north = grid_en(8, 8, 1.0)
    depth = 30.0 + 0.5 * east + 0.3 * north
    depth[4, 4] = np.nan
    mi = make_map(depth).terrain_variation
    assert mi[4, 4] == 0.0  # the no-data cell itself
    assert mi[4, 3] == 0.0 and mi[4, 5] == 0.0  # east differences involve the NaN
    assert mi[3, 4] == 0.0 and mi[5, 4] == 0.0  # north differences involve the NaN


def test_traversable():
    depth = np.array([[10.0, 25.0], [np.nan, 30.0]])
    np.testing.assert_array_equal(make_map(depth).traversable(20.0), [[False, True], [False, True]])


# --- validation -----------------------------------------------------------------------------------------
def test_depth_grid_is_read_only():
    m = make_map(np.full((3, 3), 10.0))
    with pytest.raises(ValueError):
        m.depth_m[0, 0] = 1.0


@pytest.mark.parametrize(
    ("depth", "kwargs", "match"),
    [
        (np.zeros(5), {}, "2-D"),
        (np.zeros((1, 5)), {}, "at least 2x2"),
        (np.full((3, 3), np.nan), {}, "no valid"),
        (np.zeros((3, 3)), {"cell_m": 0.0}, "cell_m"),
    ],
)
def test_invalid_grids_raise_maperror(depth, kwargs, match):
    with pytest.raises(MapError, match=match):
        BathymetryMap(depth_m=depth, georef=GEOREF, **({"cell_m": 1.0} | kwargs))


# --- geodesy ------------------------------------------------------------------------------------------
def test_geodesy_round_trip():
    rng = np.random.default_rng(4)
    lat = 41.15 + rng.uniform(-0.5, 0.5, 1000)
    lon = -8.75 + rng.uniform(-0.5, 0.5, 1000)
    east, north = GEOREF.to_local(lat, lon)
    lat2, lon2 = GEOREF.to_geodetic(east, north)
    np.testing.assert_allclose(lat2, lat, rtol=0, atol=1e-9)
    np.testing.assert_allclose(lon2, lon, rtol=0, atol=1e-9)


def test_one_km_north_matches_the_ellipsoid():
    lat, lon = GEOREF.to_geodetic(0.0, 1000.0)
    ref_lon, ref_lat, _ = pyproj.Geod(ellps="WGS84").fwd(-8.75, 41.15, 0.0, 1000.0)
    assert float(lat) == pytest.approx(ref_lat, abs=1e-9)
    assert float(lon) == pytest.approx(ref_lon, abs=1e-9)
    # On the WGS84 ellipsoid the meridian radius at 41 N is ~6363 km, so 1 km is 0.0090044 deg
    # (a sphere of 6371 km would give 0.008993 deg).
    assert float(lat) - 41.15 == pytest.approx(0.0090044, abs=1e-7)
    east, north = GEOREF.to_local(ref_lat, ref_lon)
    assert float(east) == pytest.approx(0.0, abs=1e-6)
    assert float(north) == pytest.approx(1000.0, abs=1e-6)


def test_origin_is_local_zero():
    east, north = GEOREF.to_local(41.15, -8.75)
    assert float(east) == pytest.approx(0.0, abs=1e-9) and float(north) == pytest.approx(0.0, abs=1e-9)


def test_georeference_rejects_a_geographic_crs():
    with pytest.raises(ValueError, match="projected"):
        Georeference(crs="EPSG:4326")
