"""Map loaders: round trips through files written here, and every kind of bad input."""

from __future__ import annotations

import os
import re
from pathlib import Path

import netCDF4
import numpy as np
import pyproj
import pytest
import rasterio
from rasterio.transform import Affine

from mission.bathymetry import BathymetryMap, MapError
from mission.geodesy import Georeference
from mission.map_io import load_geotiff, load_netcdf, load_npz, load_xyz, regrid_geographic, save_npz
from mission.maps import BUILTIN_MAPS, load_map

ORIGIN_LAT_DEG, ORIGIN_LON_DEG = 41.18, -8.70


def sample_map(*, rows: int = 20, cols: int = 30, seed: int = 0) -> BathymetryMap:
    rng = np.random.default_rng(seed)
    depth = rng.uniform(5.0, 40.0, size=(rows, cols))
    depth[3, 4] = np.nan
    return BathymetryMap(
        depth_m=depth,
        cell_m=5.0,
        georef=Georeference.local_tangent(ORIGIN_LAT_DEG, ORIGIN_LON_DEG),
        east0_m=-100.0,
        north0_m=250.0,
        name="sample",
        source="unit test",
    )


def write_npz(path: Path, **overrides) -> Path:
    rows, cols, cell = 6, 8, 5.0
    arrays = {
        "depth_m": np.full((rows, cols), 12.0),
        "east_m": np.arange(cols) * cell,
        "north_m": np.arange(rows) * cell,
        "origin_lat_deg": np.float64(ORIGIN_LAT_DEG),
        "origin_lon_deg": np.float64(ORIGIN_LON_DEG),
        "cell_m": np.float64(cell),
    }
    arrays.update(overrides)
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})
    return path


def write_garbage(path: Path, seed: int = 7) -> Path:
    path.write_bytes(np.random.default_rng(seed).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    return path


# --- .npz -----------------------------------------------------------------------------------------
def test_npz_round_trip(tmp_path):
    m = sample_map()
    path = save_npz(m, tmp_path / "survey.npz")
    got = load_npz(path)
    np.testing.assert_array_equal(got.depth_m, m.depth_m)
    assert got.cell_m == m.cell_m
    assert (got.east0_m, got.north0_m) == (m.east0_m, m.north0_m)
    assert got.name == "survey" and got.source == "unit test"
    lat, lon = got.to_geodetic(123.0, -45.0)
    lat0, lon0 = m.to_geodetic(123.0, -45.0)
    assert float(lat) == pytest.approx(float(lat0), abs=1e-12) and float(lon) == pytest.approx(float(lon0), abs=1e-12)
    assert load_map(tmp_path / "survey.npz").shape == m.shape


def test_npz_writer_keeps_the_name_without_adding_an_extension(tmp_path):
    path = save_npz(sample_map(), tmp_path / "no_extension")
    assert path.exists() and not (tmp_path / "no_extension.npz").exists()


def test_npz_writer_refuses_a_non_tangent_frame(tmp_path):
    m = sample_map()
    utm = BathymetryMap(depth_m=m.depth_m, cell_m=5.0, georef=Georeference(crs="EPSG:32629"))
    with pytest.raises(MapError, match="local tangent"):
        save_npz(utm, tmp_path / "utm.npz")


def test_npz_reads_float32_arrays(tmp_path):
    path = write_npz(
        tmp_path / "f32.npz",
        depth_m=np.full((6, 8), 12.0, np.float32),
        east_m=(-1428.0 + 5.0 * np.arange(8)).astype(np.float32),
        north_m=(2000.0 + 5.0 * np.arange(6)).astype(np.float32),
    )
    m = load_npz(path)
    assert (m.east0_m, m.north0_m, m.cell_m) == (-1428.0, 2000.0, 5.0)


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"east_m": None}, "missing array.*east_m"),
        ({"depth_m": np.zeros(6)}, "2-D"),
        ({"east_m": np.arange(7) * 5.0}, "east_m has shape"),
        ({"north_m": np.array([0.0, 5.0, 10.0, 16.0, 20.0, 25.0])}, "north_m is not uniformly spaced"),
        ({"north_m": np.arange(6)[::-1] * 5.0}, "north_m is not strictly increasing"),
        ({"cell_m": np.float64(4.0)}, "not uniformly spaced by cell_m"),
        ({"cell_m": np.array([5.0, 5.0])}, "cell_m must be a single number"),
        ({"depth_m": np.full((6, 8), np.nan)}, "no valid data"),
        ({"depth_m": np.full((6, 8), -12.0)}, "mostly negative.*elevation"),
        ({"origin_lat_deg": np.float64(123.0)}, "bad reference point"),
    ],
)
def test_npz_bad_content(tmp_path, overrides, match):
    path = write_npz(tmp_path / "bad.npz", **overrides)
    with pytest.raises(MapError, match=match) as exc:
        load_npz(path)
    assert "bad.npz" in str(exc.value)


def test_npz_corrupt_and_npy(tmp_path):
    with pytest.raises(MapError, match=r"junk\.npz: corrupt"):
        load_npz(write_garbage(tmp_path / "junk.npz"))
    np.save(tmp_path / "single.npy", np.zeros(3))
    os.replace(tmp_path / "single.npy", tmp_path / "single.npz")
    with pytest.raises(MapError, match=r"single\.npz: not an \.npz archive"):
        load_npz(tmp_path / "single.npz")


def test_npz_refuses_pickled_objects(tmp_path):
    np.savez(tmp_path / "obj.npz", depth_m=np.array([{"a": 1}], dtype=object))
    with pytest.raises(MapError, match=r"obj\.npz"):
        load_npz(tmp_path / "obj.npz")


# --- NetCDF -----------------------------------------------------------------------------------------
LAT_NC = 41.10 + np.arange(25) / 240.0  # 15 arc-second grid like GEBCO
LON_NC = -8.85 + np.arange(31) / 240.0


def elevation_ll(lat, lon):
    """Linear in lat/lon, so bilinear interpolation in lat/lon reproduces it exactly."""
    return -(40.0 + 900.0 * (lat - 41.10) + 600.0 * (lon + 8.85))


def write_gebco(path: Path, lat=LAT_NC, lon=LON_NC, z=None, *, names=("lat", "lon", "elevation"), transpose=False, fill=None):
    z = elevation_ll(*np.meshgrid(lat, lon, indexing="ij")) if z is None else z
    with netCDF4.Dataset(path, "w") as ds:
        ds.createDimension(names[0], len(lat))
        ds.createDimension(names[1], len(lon))
        vlat = ds.createVariable(names[0], "f8", (names[0],))
        vlon = ds.createVariable(names[1], "f8", (names[1],))
        vlat.units, vlon.units = "degrees_north", "degrees_east"
        vlat[:], vlon[:] = lat, lon
        dims = (names[1], names[0]) if transpose else (names[0], names[1])
        vz = ds.createVariable(names[2], "f4", dims, fill_value=fill)
        vz.units = "m"
        vz[:] = z.T if transpose else z
    return path


def assert_matches_surface(m: BathymetryMap, surface, *, atol: float, min_valid: int = 10) -> None:
    rows, cols = np.nonzero(np.isfinite(m.depth_m))
    assert rows.size >= min_valid
    lat, lon = m.to_geodetic(*m.cell_center(rows, cols))
    np.testing.assert_allclose(m.depth_m[rows, cols], surface(lat, lon), rtol=0, atol=atol)


def test_netcdf_round_trip(tmp_path):
    m = load_netcdf(write_gebco(tmp_path / "gebco.nc"))
    # float32 storage of ~100 m values: ~1e-5 m
    assert_matches_surface(m, lambda la, lo: -elevation_ll(la, lo), atol=1e-4, min_valid=400)
    ns_m = pyproj.Geod(ellps="WGS84").inv(LON_NC.mean(), 41.15 - 1 / 480, LON_NC.mean(), 41.15 + 1 / 480)[2]
    assert m.cell_m == pytest.approx(ns_m, rel=1e-9)  # native north-south spacing, ~463 m
    east, north = m.to_local(0.5 * (LAT_NC[0] + LAT_NC[-1]), 0.5 * (LON_NC[0] + LON_NC[-1]))
    assert float(east) == pytest.approx(0.0, abs=1e-6) and float(north) == pytest.approx(0.0, abs=1e-6)
    assert m.name == "gebco" and "gebco.nc" in m.source


def test_netcdf_cell_override_and_load_map(tmp_path):
    path = write_gebco(tmp_path / "gebco.nc")
    m = load_map(path, cell_m=250.0)
    assert m.cell_m == 250.0
    assert_matches_surface(m, lambda la, lo: -elevation_ll(la, lo), atol=1e-4)


def test_netcdf_descending_lat_and_0_360_lon_give_the_same_map(tmp_path):
    ref = load_netcdf(write_gebco(tmp_path / "ref.nc"))
    z = elevation_ll(*np.meshgrid(LAT_NC, LON_NC, indexing="ij"))
    flipped = load_netcdf(write_gebco(tmp_path / "flip.nc", LAT_NC[::-1], LON_NC + 360.0, z[::-1, :]))
    np.testing.assert_allclose(flipped.depth_m, ref.depth_m, atol=1e-9, equal_nan=True)
    assert (flipped.east0_m, flipped.north0_m, flipped.cell_m) == (ref.east0_m, ref.north0_m, ref.cell_m)
    np.testing.assert_allclose(flipped.to_geodetic(100.0, 200.0), ref.to_geodetic(100.0, 200.0), atol=1e-9)


def test_netcdf_alternative_names_and_lon_lat_order(tmp_path):
    ref = load_netcdf(write_gebco(tmp_path / "ref.nc"))
    other = load_netcdf(write_gebco(tmp_path / "alt.nc", names=("latitude", "longitude", "z"), transpose=True))
    np.testing.assert_allclose(other.depth_m, ref.depth_m, atol=1e-9, equal_nan=True)


def test_netcdf_land_and_fill_values_are_nan(tmp_path):
    lat2d, lon2d = np.meshgrid(LAT_NC, LON_NC, indexing="ij")
    z = elevation_ll(lat2d, lon2d)
    z[:, -8:] = 25.0  # land in the east
    z[:6, :6] = -32767.0  # fill value block in the south-west
    m = load_netcdf(write_gebco(tmp_path / "coast.nc", z=z, fill=-32767.0))
    assert np.nanmax(m.depth_m) < 200.0  # the fill value did not become a 32 km deep hole
    lat_land, lon_land = LAT_NC[12], LON_NC[-3]
    assert np.isnan(m.depth_at(*m.to_local(lat_land, lon_land)))
    assert np.isnan(m.depth_at(*m.to_local(LAT_NC[2], LON_NC[2])))
    assert np.isfinite(m.depth_at(*m.to_local(LAT_NC[12], LON_NC[12])))


def test_netcdf_missing_elevation_variable(tmp_path):
    path = write_gebco(tmp_path / "noz.nc", names=("lat", "lon", "height"))
    with pytest.raises(MapError, match=r"noz\.nc: no elevation variable \(expected one of 'elevation', 'z', 'Band1'\)"):
        load_netcdf(path)


def test_netcdf_shape_mismatch(tmp_path):
    path = tmp_path / "shape.nc"
    with netCDF4.Dataset(path, "w") as ds:
        for name, n in (("lat", 5), ("lon", 6), ("a", 4), ("b", 3)):
            ds.createDimension(name, n)
        ds.createVariable("lat", "f8", ("lat",))[:] = 41.0 + np.arange(5) * 0.01
        ds.createVariable("lon", "f8", ("lon",))[:] = -8.8 + np.arange(6) * 0.01
        ds.createVariable("elevation", "f4", ("a", "b"))[:] = -np.ones((4, 3))
    with pytest.raises(MapError, match=r"shape\.nc: elevation shape \(4, 3\) does not match"):
        load_netcdf(path)


def test_netcdf_irregular_and_non_monotonic_coordinates(tmp_path):
    lat = LAT_NC.copy()
    lat[10] += 0.5 / 240.0
    with pytest.raises(MapError, match=r"irregular\.nc: latitude is irregularly spaced"):
        load_netcdf(write_gebco(tmp_path / "irregular.nc", lat=lat))
    lon = LON_NC.copy()
    lon[[3, 4]] = lon[[4, 3]]
    with pytest.raises(MapError, match=r"shuffled\.nc: longitude is not strictly monotonic"):
        load_netcdf(write_gebco(tmp_path / "shuffled.nc", lon=lon))


def test_netcdf_depth_instead_of_elevation_is_explained(tmp_path):
    depth = -elevation_ll(*np.meshgrid(LAT_NC, LON_NC, indexing="ij"))
    path = write_gebco(tmp_path / "depths.nc", z=depth)
    with pytest.raises(MapError, match=r"depths\.nc: no cell below sea level.*values='depth'"):
        load_netcdf(path)
    m = load_netcdf(path, values="depth")
    assert_matches_surface(m, lambda la, lo: -elevation_ll(la, lo), atol=1e-4)


def test_netcdf_all_nan(tmp_path):
    path = write_gebco(tmp_path / "empty.nc", z=np.full((LAT_NC.size, LON_NC.size), -9999.0), fill=-9999.0)
    with pytest.raises(MapError, match=r"empty\.nc: no valid data"):
        load_netcdf(path)


def test_netcdf_corrupt(tmp_path):
    with pytest.raises(MapError, match=r"junk\.nc: unreadable or corrupt NetCDF"):
        load_netcdf(write_garbage(tmp_path / "junk.nc"))


# --- regrid_geographic directly ------------------------------------------------------------------------
def test_regrid_keeps_nodes_next_to_missing_data():
    lat = 41.0 + np.arange(11) * 0.01
    lon = -8.8 + np.arange(11) * 0.01
    depth = np.full((11, 11), 50.0)
    depth[5, 6] = np.nan  # east neighbour of the centre point (lat[5], lon[5])
    m = regrid_geographic(lat, lon, depth, name="hole")
    # Node (0, 0) sits on the centre point: the NaN neighbour has no weight there, so it is kept
    # (scipy alone would return NaN); nodes in the cells around the NaN are dropped.
    row, col = m.nearest_cell(0.0, 0.0)
    assert m.depth_m[row, col] == pytest.approx(50.0, abs=1e-9)
    e_nan, n_nan = m.to_local(lat[5], lon[6])
    assert np.isnan(m.depth_at(e_nan - 0.3 * m.cell_m, n_nan))
    assert np.nanmax(np.abs(m.depth_m - 50.0)) < 1e-9


def test_regrid_across_the_antimeridian():
    lat = -17.0 + np.arange(6) * 0.05
    lon = 179.9 + np.arange(5) * 0.05  # 179.9 .. 180.1
    m = regrid_geographic(lat, lon, np.full((6, 5), 100.0), cell_m=1000.0, name="fiji")
    assert np.isfinite(m.depth_m).mean() > 0.5
    lat_c, lon_c = m.to_geodetic(0.0, 0.0)
    assert abs(float(lon_c)) == pytest.approx(180.0, abs=1e-6)
    assert float(lat_c) == pytest.approx(-16.875, abs=1e-6)


@pytest.mark.parametrize(
    ("lat", "lon", "depth", "cell_m", "match"),
    [
        (np.arange(3.0), np.arange(4.0), np.ones((4, 3)), None, "does not match"),
        (np.arange(3.0), np.arange(4.0), np.full((3, 4), np.nan), None, "no valid data"),
        (np.array([1.0]), np.arange(4.0), np.ones((1, 4)), None, "at least 2"),
        (np.arange(3.0), np.arange(4.0), np.ones((3, 4)), -5.0, "cell_m must be a positive"),
        (np.arange(0.0, 80.0, 10.0), np.arange(0.0, 80.0, 10.0), np.ones((8, 8)), None, "too large"),
        (np.arange(3.0), np.arange(4.0), np.ones((3, 4)), 1.0, "pass a larger cell_m"),
    ],
)
def test_regrid_rejects(lat, lon, depth, cell_m, match):
    with pytest.raises(MapError, match=match):
        regrid_geographic(lat, lon, depth, cell_m=cell_m, name="bad")


# --- GeoTIFF -------------------------------------------------------------------------------------------
UTM_CRS = "EPSG:32629"  # UTM 29N: Porto
UTM_WEST, UTM_NORTH, UTM_PIXEL = 528000.0, 4560000.0, 10.0


def elevation_xy(x, y):
    return -(20.0 + 0.01 * (x - UTM_WEST) + 0.02 * (UTM_NORTH - y))


def from_origin(west: float, north: float, xsize: float, ysize: float) -> Affine:
    """North-up transform (rasterio's own helper triggers an Affine deprecation warning)."""
    return Affine(xsize, 0.0, west, 0.0, -ysize, north)


def write_tif(path: Path, data: np.ndarray, *, crs, transform, nodata=None) -> Path:
    with rasterio.open(
        path, "w", driver="GTiff", height=data.shape[0], width=data.shape[1], count=1,
        dtype=data.dtype, crs=crs, transform=transform, nodata=nodata,
    ) as dst:
        dst.write(data, 1)
    return path


def utm_raster(height: int = 20, width: int = 30) -> tuple[np.ndarray, Affine]:
    transform = from_origin(UTM_WEST, UTM_NORTH, UTM_PIXEL, UTM_PIXEL)
    cols, rows = np.meshgrid(np.arange(width), np.arange(height))
    x = UTM_WEST + (cols + 0.5) * UTM_PIXEL
    y = UTM_NORTH - (rows + 0.5) * UTM_PIXEL
    return elevation_xy(x, y).astype(np.float32), transform


def test_geotiff_utm_round_trip(tmp_path):
    data, transform = utm_raster()
    data[0, 0] = -9999.0  # north-west pixel: nodata
    m = load_geotiff(write_tif(tmp_path / "utm.tif", data, crs=UTM_CRS, transform=transform, nodata=-9999.0))
    assert m.shape == (20, 30) and m.cell_m == UTM_PIXEL and (m.east0_m, m.north0_m) == (0.0, 0.0)
    # Row 0 is the south row, nodes are pixel centres, the local frame is the raster's CRS shifted.
    x_sw, y_sw = UTM_WEST + 5.0, UTM_NORTH - 20 * UTM_PIXEL + 5.0
    assert (m.georef.false_east_m, m.georef.false_north_m) == (x_sw, y_sw)
    assert np.isnan(m.depth_m[-1, 0])
    rows, cols = np.nonzero(np.isfinite(m.depth_m))
    east, north = m.cell_center(rows, cols)
    np.testing.assert_allclose(m.depth_m[rows, cols], -elevation_xy(east + x_sw, north + y_sw), atol=1e-4)
    # Geodetic positions agree with PROJ's UTM.
    lon, lat = pyproj.Transformer.from_crs(UTM_CRS, "EPSG:4326", always_xy=True).transform(x_sw, y_sw)
    lat_m, lon_m = m.to_geodetic(0.0, 0.0)
    assert float(lat_m) == pytest.approx(lat, abs=1e-9) and float(lon_m) == pytest.approx(lon, abs=1e-9)


def test_geotiff_depth_values(tmp_path):
    data, transform = utm_raster()
    path = write_tif(tmp_path / "depth.tif", -data, crs=UTM_CRS, transform=transform)
    m = load_map(path, values="depth")
    np.testing.assert_allclose(m.depth_m, (-data)[::-1, :], atol=1e-6)
    with pytest.raises(MapError, match=r"depth\.tif: no cell below sea level.*values='depth'"):
        load_geotiff(path)
    with pytest.raises(MapError, match=r"depth\.tif: depths are mostly negative.*values='elevation'"):
        load_geotiff(write_tif(tmp_path / "depth.tif", data, crs=UTM_CRS, transform=transform), values="depth")


def test_geotiff_geographic_is_regridded(tmp_path):
    step = 1.0 / 240.0
    lat_c = 41.2 - (np.arange(25) + 0.5) * step  # north-up: row 0 north
    lon_c = -8.85 + (np.arange(31) + 0.5) * step
    z = elevation_ll(*np.meshgrid(lat_c, lon_c, indexing="ij")).astype(np.float64)
    path = write_tif(tmp_path / "geo.tif", z, crs="EPSG:4326", transform=from_origin(-8.85, 41.2, step, step))
    m = load_geotiff(path)
    assert_matches_surface(m, lambda la, lo: -elevation_ll(la, lo), atol=1e-6, min_valid=400)
    assert m.cell_m == pytest.approx(463.0, abs=1.0)
    assert load_geotiff(path, cell_m=300.0).cell_m == 300.0


def test_geotiff_rotated_non_square_and_no_crs(tmp_path):
    data, transform = utm_raster()
    rotated = Affine(10.0, 2.0, UTM_WEST, 2.0, -10.0, UTM_NORTH)
    with pytest.raises(MapError, match=r"rot\.tif: raster is rotated"):
        load_geotiff(write_tif(tmp_path / "rot.tif", data, crs=UTM_CRS, transform=rotated))
    with pytest.raises(MapError, match=r"rect\.tif: pixels are not square"):
        load_geotiff(write_tif(tmp_path / "rect.tif", data, crs=UTM_CRS, transform=from_origin(UTM_WEST, UTM_NORTH, 10.0, 5.0)))
    with pytest.warns(rasterio.errors.NotGeoreferencedWarning):
        path = write_tif(tmp_path / "nocrs.tif", data, crs=None, transform=Affine.identity())
        with pytest.raises(MapError, match=r"nocrs\.tif: raster has no CRS"):
            load_geotiff(path)


def test_geotiff_all_nodata_and_corrupt(tmp_path):
    data, transform = utm_raster()
    data[:] = -9999.0
    with pytest.raises(MapError, match=r"void\.tif: no valid data"):
        load_geotiff(write_tif(tmp_path / "void.tif", data, crs=UTM_CRS, transform=transform, nodata=-9999.0))
    with pytest.raises(MapError, match=r"junk\.tif: unreadable or corrupt GeoTIFF"):
        load_geotiff(write_garbage(tmp_path / "junk.tif"))


# --- XYZ soundings ----------------------------------------------------------------------------------------
def depth_en(east, north):
    return 20.0 + 0.05 * east + 0.02 * north


def scattered_soundings(seed: int = 5, n: int = 3000) -> np.ndarray:
    """Random soundings over 200 x 150 m with an empty disc (r = 40 m) in the middle."""
    rng = np.random.default_rng(seed)
    e = rng.uniform(0.0, 200.0, n)
    nn = rng.uniform(0.0, 150.0, n)
    keep = np.hypot(e - 100.0, nn - 75.0) > 40.0
    return np.column_stack([e[keep], nn[keep], depth_en(e[keep], nn[keep])])


def write_xyz(path: Path, pts: np.ndarray, header: str = "", sep: str = " ") -> Path:
    lines = [header] if header else []
    lines += [sep.join(f"{v:.6f}" for v in row) for row in pts]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_xyz_east_north_round_trip(tmp_path):
    pts = scattered_soundings()
    header = f"# survey; origin_lat_deg={ORIGIN_LAT_DEG} origin_lon_deg={ORIGIN_LON_DEG}"
    m = load_xyz(write_xyz(tmp_path / "survey.xyz", pts, header))
    # Default cell: median nearest-neighbour spacing of ~2800 random points over 25000 m^2.
    assert 1.0 < m.cell_m < 3.0
    rows, cols = np.nonzero(np.isfinite(m.depth_m))
    east, north = m.cell_center(rows, cols)
    # Linear interpolation reproduces a plane up to the 1e-6 m rounding of the text file.
    np.testing.assert_allclose(m.depth_m[rows, cols], depth_en(east, north), atol=1e-5)
    # The empty disc is farther than 3 cells from any sounding: no data there.
    assert np.isnan(m.depth_at(100.0, 75.0))
    assert np.isfinite(m.depth_at(20.0, 20.0))
    lat, lon = m.to_geodetic(0.0, 0.0)
    assert float(lat) == pytest.approx(ORIGIN_LAT_DEG, abs=1e-12) and float(lon) == pytest.approx(ORIGIN_LON_DEG, abs=1e-12)


def test_xyz_keywords_and_explicit_cell(tmp_path):
    path = write_xyz(tmp_path / "soundings.csv", scattered_soundings(), "easting,northing,depth", sep=",")
    with pytest.raises(MapError, match=r"soundings\.csv: east/north soundings need origin_lat_deg"):
        load_xyz(path)
    m = load_map(path, origin_lat_deg=ORIGIN_LAT_DEG, origin_lon_deg=ORIGIN_LON_DEG, cell_m=4.0)
    assert m.cell_m == 4.0
    rows, cols = np.nonzero(np.isfinite(m.depth_m))
    np.testing.assert_allclose(m.depth_m[rows, cols], depth_en(*m.cell_center(rows, cols)), atol=1e-5)


def test_xyz_lon_lat_depth(tmp_path):
    frame = Georeference.local_tangent(ORIGIN_LAT_DEG, ORIGIN_LON_DEG)
    pts = scattered_soundings()
    lat, lon = frame.to_geodetic(pts[:, 0], pts[:, 1])
    rows = np.column_stack([lon, lat, pts[:, 2]])
    path = tmp_path / "ll.txt"
    path.write_text("# columns=lonlatdepth\n" + "\n".join(f"{a:.9f}\t{b:.9f}\t{c:.6f}" for a, b, c in rows) + "\n")
    m = load_xyz(path)
    r, c = np.nonzero(np.isfinite(m.depth_m))
    lat_n, lon_n = m.to_geodetic(*m.cell_center(r, c))
    e_ref, n_ref = frame.to_local(lat_n, lon_n)
    # Two tangent frames ~100 m apart differ by far less than a millimetre over 200 m.
    np.testing.assert_allclose(m.depth_m[r, c], depth_en(e_ref, n_ref), atol=1e-3)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("1 2 3\n4 5 6\n\n7 8 oops\n", r"line 4: not numeric"),
        ("1 2 3\n4 5\n7 8 9\n", r"line 2: expected 3 columns"),
        ("1 2 3\n4 5 nan\n7 8 9\n", r"line 2: non-finite"),
        ("1 2 3\n4 5 6\n", r"only 2 sounding"),
        ("# nothing here\n", r"only 0 sounding"),
        ("0 0 5\n1 1 5\n2 2 5\n3 3 5\n", r"degenerate"),
        ("0 0 -5\n1 0 -5\n0 1 -5\n1 1 4\n", r"mostly negative.*elevation"),
    ],
)
def test_xyz_bad_content(tmp_path, text, match):
    path = tmp_path / "bad.xyz"
    path.write_text(text)
    with pytest.raises(MapError, match=match) as exc:
        load_xyz(path, origin_lat_deg=ORIGIN_LAT_DEG, origin_lon_deg=ORIGIN_LON_DEG)
    assert "bad.xyz" in str(exc.value)


def test_xyz_bad_columns_keyword_and_binary(tmp_path):
    path = write_xyz(tmp_path / "s.xyz", scattered_soundings()[:50])
    with pytest.raises(MapError, match=r"s\.xyz: columns must be one of"):
        load_xyz(path, columns="xyz")
    with pytest.raises(MapError, match=r"junk\.xyz: not a text file"):
        load_xyz(write_garbage(tmp_path / "junk.xyz"))


# --- load_map dispatch -----------------------------------------------------------------------------------
def test_builtin_names():
    assert BUILTIN_MAPS == ("toy", "salish-sea")


def test_load_map_missing_file_and_unsupported_extension(tmp_path):
    for name in ("nowhere.nc", "nowhere.tif", "nowhere.npz", "nowhere.xyz"):
        with pytest.raises(MapError, match=re.escape(name) + ": no such file"):
            load_map(tmp_path / name)
    (tmp_path / "map.shp").write_bytes(b"")
    with pytest.raises(MapError, match=r"map\.shp: unsupported map format '\.shp'"):
        load_map(tmp_path / "map.shp")
    with pytest.raises(MapError, match=r"atlantis: not a built-in map"):
        load_map("atlantis")


def test_load_map_rejects_unknown_options(tmp_path):
    path = save_npz(sample_map(), tmp_path / "a.npz")
    with pytest.raises(MapError, match=r"a\.npz: option\(s\) cell_m not accepted"):
        load_map(path, cell_m=3.0)
    with pytest.raises(MapError, match=r"toy: built-in maps take no options"):
        load_map("toy", cell_m=3.0)


def test_load_map_extension_is_case_insensitive(tmp_path):
    data, transform = utm_raster()
    path = write_tif(tmp_path / "UPPER.TIF", data, crs=UTM_CRS, transform=transform)
    assert load_map(str(path)).shape == (20, 30)
