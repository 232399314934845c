"""Bathymetry loaders: .npz, NetCDF (GEBCO), GeoTIFF and scattered XYZ soundings.

Every loader returns a :class:`~mission.bathymetry.BathymetryMap` in metres (depth positive
down, NaN = land or no data, row 0 south, column 0 west, square cells). Every failure raises
:class:`~mission.bathymetry.MapError` with one message naming the file and the problem; library
exceptions are caught at this boundary and never escape.

Elevation vs depth: NetCDF and GeoTIFF hold *elevation* (negative below sea level) unless
``values="depth"`` is passed; land (elevation >= 0) becomes NaN. ``.npz`` and XYZ files hold
depth (positive down). A grid that comes out mostly negative, or with no sea cell at all, is
reported as a probable sign mix-up.

Geographic grids (regular in degrees) are resampled by :func:`regrid_geographic` onto a
regular metric grid in a local tangent frame centred on the grid centre.
"""

from __future__ import annotations

import logging
import math
import os
import re
import zipfile
from pathlib import Path
from typing import Literal

import numpy as np
import pyproj
from scipy.interpolate import RegularGridInterpolator, griddata
from scipy.spatial import QhullError, cKDTree

from mission.bathymetry import BathymetryMap, MapError
from mission.geodesy import Georeference

log = logging.getLogger(__name__)

PathLike = str | os.PathLike[str]
Values = Literal["elevation", "depth"]
XyzColumns = Literal["eastnorthdepth", "lonlatdepth"]

NPZ_REQUIRED = ("depth_m", "east_m", "north_m", "origin_lat_deg", "origin_lon_deg", "cell_m")
NETCDF_LAT_NAMES = ("lat", "latitude", "y")
NETCDF_LON_NAMES = ("lon", "longitude", "x")
NETCDF_ELEVATION_NAMES = ("elevation", "z", "Band1")
XYZ_COLUMNS: tuple[str, ...] = ("eastnorthdepth", "lonlatdepth")

SPACING_RTOL = 1e-3  # coordinate vectors must be uniform to this fraction of a cell
MAX_NODES = 50_000_000  # a metric grid larger than this is almost surely a wrong cell_m
MAX_HALF_EXTENT_M = 2_000_000.0  # beyond this one tangent frame distorts distances by > 1 %
XYZ_EMPTY_RADIUS_CELLS = 3.0  # cells farther than this from any sounding are "no data"

_WGS84_GEOD = pyproj.Geod(ellps="WGS84")


# --- shared helpers ------------------------------------------------------------------------------
def _existing_file(path: PathLike) -> Path:
    p = Path(path)
    if not p.exists():
        raise MapError(f"{path}: no such file")
    if not p.is_file():
        raise MapError(f"{path}: not a regular file")
    if not os.access(p, os.R_OK):
        raise MapError(f"{path}: file is not readable (permission denied)")
    return p


def _positive_cell(cell_m: float | None, where: str) -> float | None:
    if cell_m is None:
        return None
    try:
        value = float(cell_m)
    except (TypeError, ValueError):
        raise MapError(f"{where}: cell_m must be a number, got {cell_m!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise MapError(f"{where}: cell_m must be a positive number, got {cell_m!r}")
    return value


def _check_values(values: str, where: str) -> None:
    if values not in ("elevation", "depth"):
        raise MapError(f"{where}: values must be 'elevation' or 'depth', got {values!r}")


def _to_float_grid(a, where: str, what: str) -> np.ndarray:
    """A float64 array with masked/non-finite entries as NaN."""
    try:
        if np.ma.isMaskedArray(a):
            return np.ma.filled(np.ma.asarray(a).astype(np.float64), np.nan)
        return np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError):
        raise MapError(f"{where}: {what} is not numeric") from None


def _elevation_to_depth(values_grid: np.ndarray, values: str, where: str) -> np.ndarray:
    """Depth positive down; land (elevation >= 0) -> NaN. Catches a likely sign mix-up."""
    finite = np.isfinite(values_grid)
    if not finite.any():
        raise MapError(f"{where}: no valid data (every cell is no-data/NaN)")
    if values == "depth":
        _check_depth_sign(values_grid, where, hint="the file seems to hold elevation; pass values='elevation'")
        return values_grid
    with np.errstate(invalid="ignore"):
        sea = finite & (values_grid < 0)
    if not sea.any():
        raise MapError(
            f"{where}: no cell below sea level (all elevations >= 0): if the file holds depths "
            "(positive down) rather than elevation, pass values='depth'"
        )
    land_fraction = 1.0 - sea.sum() / finite.sum()
    if land_fraction > 0.5:
        log.warning(
            "%s: %.0f%% of the cells are land (elevation >= 0); if the file holds depths "
            "(positive down), pass values='depth'",
            where,
            100 * land_fraction,
        )
    return np.where(sea, -values_grid, np.nan)


def _check_depth_sign(depth: np.ndarray, where: str, *, hint: str) -> None:
    finite = depth[np.isfinite(depth)]
    if finite.size and np.count_nonzero(finite < 0) > 0.5 * finite.size:
        raise MapError(
            f"{where}: depths are mostly negative ({np.count_nonzero(finite < 0)} of {finite.size} "
            f"cells); depth must be positive down: {hint}"
        )


def _make_map(where: str, depth: np.ndarray, **kwargs) -> BathymetryMap:
    """Build the map, making sure any validation message names the file."""
    if depth.ndim == 2 and not np.isfinite(depth).any():
        raise MapError(f"{where}: no valid data (every cell is NaN after loading)")
    try:
        return BathymetryMap(depth_m=depth, **kwargs)
    except MapError as exc:
        msg = str(exc)
        raise MapError(msg if msg.startswith(where) else f"{where}: {msg}") from None


def _regular_axis(coord: np.ndarray, what: str, where: str, *, uniform: bool = True) -> tuple[np.ndarray, bool]:
    """Validate a 1-D coordinate vector as strictly monotonic (and uniform); return it ascending."""
    if coord.ndim != 1 or coord.size < 2:
        raise MapError(f"{where}: {what} must be a 1-D vector of at least 2 values, got shape {coord.shape}")
    if not np.isfinite(coord).all():
        raise MapError(f"{where}: {what} has non-finite values")
    step = np.diff(coord)
    if not ((step > 0).all() or (step < 0).all()):
        raise MapError(f"{where}: {what} is not strictly monotonic")
    flipped = bool(step[0] < 0)
    if flipped:
        coord, step = coord[::-1], -step[::-1]
    if not uniform:
        return coord, flipped
    mean_step = (coord[-1] - coord[0]) / (coord.size - 1)
    # float32 coordinates (common in GIS files) carry rounding far above 1e-3 of a fine step.
    tol = max(SPACING_RTOL * mean_step, 8 * np.finfo(np.float32).eps * float(np.abs(coord).max()))
    if np.abs(step - mean_step).max() > tol:
        raise MapError(
            f"{where}: {what} is irregularly spaced (steps from {step.min():.6g} to {step.max():.6g}); "
            "a regular grid is required"
        )
    return coord, flipped


# --- geographic -> metric --------------------------------------------------------------------------
def regrid_geographic(
    lat_deg: np.ndarray,
    lon_deg: np.ndarray,
    depth_m: np.ndarray,
    *,
    cell_m: float | None = None,
    name: str,
    source: str = "",
    rectilinear: bool = False,
) -> BathymetryMap:
    """Resample a grid regular in lat/lon onto square metric cells in a local tangent frame.

    ``depth_m[i, j]`` is the depth at (``lat_deg[i]``, ``lon_deg[j]``); latitude may descend and
    longitude may use 0..360 (or cross the antimeridian). The axes must be uniformly spaced unless
    ``rectilinear`` (then merely strictly monotonic, e.g. latitudes spaced evenly in Mercator).
    The frame is ``Georeference.local_tangent`` at the grid centre, with a node on the centre; the
    default cell is the (mean) native north-south spacing in metres. Interpolation is bilinear in
    lat/lon; nodes outside the grid, or with a NaN corner of non-zero weight, are NaN.
    """
    where = source or name
    lat = _to_float_grid(lat_deg, where, "latitude")
    lon = _to_float_grid(lon_deg, where, "longitude")
    depth = _to_float_grid(depth_m, where, "depth grid")
    lat, lat_flipped = _regular_axis(lat, "latitude", where, uniform=not rectilinear)
    lon, lon_flipped = _regular_axis(lon, "longitude", where, uniform=not rectilinear)
    if depth.shape != (lat.size, lon.size):
        raise MapError(
            f"{where}: depth grid shape {depth.shape} does not match latitude ({lat.size}) x "
            f"longitude ({lon.size})"
        )
    if lat[0] < -90 or lat[-1] > 90:
        raise MapError(f"{where}: latitude outside [-90, 90] ({lat[0]:.6g}..{lat[-1]:.6g})")
    if lon[0] < -360 or lon[-1] > 360 or lon[-1] - lon[0] > 360:
        raise MapError(f"{where}: longitude range {lon[0]:.6g}..{lon[-1]:.6g} is not a valid span of degrees")
    if lat_flipped:
        depth = depth[::-1, :]
    if lon_flipped:
        depth = depth[:, ::-1]
    if not np.isfinite(depth).any():
        raise MapError(f"{where}: no valid data (every cell is NaN)")
    cell_m = _positive_cell(cell_m, where)

    lat_c = 0.5 * (lat[0] + lat[-1])
    lon_c_axis = 0.5 * (lon[0] + lon[-1])  # in the axis's own convention (may be > 180)
    lon_c = ((lon_c_axis + 180.0) % 360.0) - 180.0
    georef = Georeference.local_tangent(float(lat_c), float(lon_c))
    if cell_m is None:
        dlat = (lat[-1] - lat[0]) / (lat.size - 1)
        _, _, cell_m = _WGS84_GEOD.inv(lon_c, lat_c - dlat / 2, lon_c, lat_c + dlat / 2)
        cell_m = float(cell_m)

    # The outline bounds the image of the whole grid (a continuous map sends interior to interior).
    lat_edge = np.concatenate([lat, lat, np.full(lon.size, lat[0]), np.full(lon.size, lat[-1])])
    lon_edge = np.concatenate([np.full(lat.size, lon[0]), np.full(lat.size, lon[-1]), lon, lon])
    e_edge, n_edge = georef.to_local(lat_edge, ((lon_edge + 180.0) % 360.0) - 180.0)
    if not (np.isfinite(e_edge).all() and np.isfinite(n_edge).all()):
        raise MapError(f"{where}: grid outline could not be projected (too close to a pole?)")
    half_extent_m = max(np.abs(e_edge).max(), np.abs(n_edge).max())
    if half_extent_m > MAX_HALF_EXTENT_M:
        raise MapError(
            f"{where}: grid is too large for one local metric frame ({2 * half_extent_m / 1e3:.0f} km "
            "across); crop it to the area of operation"
        )
    east0 = cell_m * math.floor(e_edge.min() / cell_m)
    north0 = cell_m * math.floor(n_edge.min() / cell_m)
    cols = int(math.floor((e_edge.max() - east0) / cell_m + 1e-9)) + 1
    rows = int(math.floor((n_edge.max() - north0) / cell_m + 1e-9)) + 1
    if rows * cols > MAX_NODES:
        raise MapError(
            f"{where}: a {cell_m:g} m cell gives {rows} x {cols} nodes (limit {MAX_NODES}); pass a larger cell_m"
        )
    east, north = np.meshgrid(east0 + np.arange(cols) * cell_m, north0 + np.arange(rows) * cell_m)
    q_lat, q_lon = georef.to_geodetic(east, north)
    # Back into the axis's longitude convention, unwrapped around the grid centre.
    q_lon = lon_c_axis + ((q_lon - lon_c_axis + 180.0) % 360.0) - 180.0
    points = np.stack([q_lat.ravel(), q_lon.ravel()], axis=-1)

    # Interpolating NaN-filled values plus a NaN indicator gives exact nodes next to missing data
    # (scipy alone propagates NaN even through zero weights).
    missing = ~np.isfinite(depth)
    filled = RegularGridInterpolator((lat, lon), np.where(missing, 0.0, depth), bounds_error=False, fill_value=np.nan)
    nan_weight = RegularGridInterpolator((lat, lon), missing.astype(np.float64), bounds_error=False, fill_value=1.0)
    out = filled(points)
    out[nan_weight(points) > 1e-9] = np.nan
    out = out.reshape(rows, cols)
    if not np.isfinite(out).any():
        raise MapError(f"{where}: no valid cell left after regridding to {cell_m:g} m cells")
    log.info("%s: regridded %dx%d geographic grid to %dx%d cells of %.1f m", where, lat.size, lon.size, rows, cols, cell_m)
    return _make_map(
        where, out, cell_m=cell_m, georef=georef, east0_m=east0, north0_m=north0, name=name, source=source
    )


# --- .npz ----------------------------------------------------------------------------------------------
def load_npz(path: PathLike) -> BathymetryMap:
    """Load the project's .npz layout (see ``save_npz``)."""
    p = _existing_file(path)
    where = str(path)
    try:
        z = np.load(p, allow_pickle=False)
    except ValueError:
        # numpy reports unrecognised bytes as refused pickle data, which would only confuse.
        raise MapError(f"{where}: corrupt or not an .npz archive (unrecognised content)") from None
    except (OSError, EOFError, zipfile.BadZipFile) as exc:
        raise MapError(f"{where}: unreadable or corrupt .npz archive ({exc})") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise MapError(f"{where}: not an .npz archive (a single .npy array?)")
    try:
        missing = [k for k in NPZ_REQUIRED if k not in z.files]
        if missing:
            raise MapError(
                f"{where}: missing array(s) {', '.join(map(repr, missing))} "
                f"(expected {', '.join(NPZ_REQUIRED)})"
            )
        arrays = {k: z[k] for k in NPZ_REQUIRED}
        provenance = str(z["source"]) if "source" in z.files else ""
    except MapError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise MapError(f"{where}: unreadable or corrupt .npz archive ({exc})") from None
    finally:
        z.close()

    depth = _to_float_grid(arrays["depth_m"], where, "depth_m")
    if depth.ndim != 2:
        raise MapError(f"{where}: depth_m must be 2-D [rows, cols], got shape {depth.shape}")
    rows, cols = depth.shape
    scalars = {}
    for key in ("origin_lat_deg", "origin_lon_deg", "cell_m"):
        a = arrays[key]
        if a.size != 1 or not np.issubdtype(a.dtype, np.number):
            raise MapError(f"{where}: {key} must be a single number, got shape {a.shape} dtype {a.dtype}")
        scalars[key] = float(a.reshape(()))
        if not math.isfinite(scalars[key]):
            raise MapError(f"{where}: {key} is not finite")
    cell_m = scalars["cell_m"]
    if cell_m <= 0:
        raise MapError(f"{where}: cell_m must be positive, got {cell_m}")
    for key, n in (("east_m", cols), ("north_m", rows)):
        a = _to_float_grid(arrays[key], where, key)
        if a.shape != (n,):
            raise MapError(f"{where}: {key} has shape {a.shape} but depth_m {depth.shape} needs ({n},)")
        if not np.isfinite(a).all():
            raise MapError(f"{where}: {key} has non-finite values")
        step = np.diff(a)
        if (step <= 0).any():
            raise MapError(f"{where}: {key} is not strictly increasing (row 0 must be south, column 0 west)")
        if np.abs(step - cell_m).max() > SPACING_RTOL * cell_m:
            raise MapError(
                f"{where}: {key} is not uniformly spaced by cell_m={cell_m:g} "
                f"(steps {step.min():.6g}..{step.max():.6g})"
            )
        arrays[key] = a
    _check_depth_sign(depth, where, hint="the file seems to hold elevation (negative below sea level)")
    try:
        georef = Georeference.local_tangent(scalars["origin_lat_deg"], scalars["origin_lon_deg"])
    except ValueError as exc:
        raise MapError(f"{where}: bad reference point ({exc})") from None
    return _make_map(
        where,
        depth,
        cell_m=cell_m,
        georef=georef,
        east0_m=float(arrays["east_m"][0]),
        north0_m=float(arrays["north_m"][0]),
        name=p.stem,
        source=provenance or where,
    )


def _local_tangent_origin(georef: Georeference) -> tuple[float, float] | None:
    """(lat, lon) of an azimuthal-equidistant WGS84 frame without false origin, else None."""
    crs = pyproj.CRS.from_user_input(georef.crs)
    op = crs.coordinate_operation
    if op is None or op.method_name != "Azimuthal Equidistant" or crs.ellipsoid.name != "WGS 84":
        return None
    params = {p.name: p.value for p in op.params}
    if params.get("False easting", 0.0) != 0.0 or params.get("False northing", 0.0) != 0.0:
        return None
    return params["Latitude of natural origin"], params["Longitude of natural origin"]


def save_npz(bmap: BathymetryMap, path: PathLike) -> Path:
    """Write ``bmap`` in the .npz layout ``load_npz`` reads; returns the path written.

    The layout can only express a local tangent frame (metres east/north of a WGS84 point), so
    maps in another CRS (e.g. a UTM GeoTIFF) are refused.
    """
    where = str(path)
    origin = _local_tangent_origin(bmap.georef)
    if origin is None:
        raise MapError(
            f"{where}: the .npz layout needs a local tangent frame (Georeference.local_tangent); "
            f"map {bmap.name!r} uses another CRS"
        )
    rows, cols = bmap.shape
    # The file's offsets are from the origin point itself, so the frame's false origin is folded in.
    east = bmap.east0_m + bmap.georef.false_east_m + np.arange(cols) * bmap.cell_m
    north = bmap.north0_m + bmap.georef.false_north_m + np.arange(rows) * bmap.cell_m
    p = Path(path)
    try:
        with open(p, "wb") as f:  # a file object stops numpy from appending ".npz"
            np.savez(
                f,
                depth_m=np.asarray(bmap.depth_m, dtype=np.float64),
                east_m=east,
                north_m=north,
                origin_lat_deg=np.float64(origin[0]),
                origin_lon_deg=np.float64(origin[1]),
                cell_m=np.float64(bmap.cell_m),
                source=np.str_(bmap.source or bmap.name),
            )
    except OSError as exc:
        raise MapError(f"{where}: cannot write ({exc.strerror or exc})") from None
    log.info("%s: wrote %dx%d map %r", where, rows, cols, bmap.name)
    return p


# --- NetCDF -------------------------------------------------------------------------------------------
def _find_variable(ds, names: tuple[str, ...]):
    for n in names:
        if n in ds.variables:
            return ds.variables[n]
    lower = {k.lower(): k for k in ds.variables}
    for n in names:
        if n.lower() in lower:
            return ds.variables[lower[n.lower()]]
    return None


def load_netcdf(path: PathLike, *, cell_m: float | None = None, values: Values = "elevation") -> BathymetryMap:
    """Load a GEBCO-style NetCDF grid (lat, lon, elevation) and regrid it to metric cells."""
    import netCDF4  # imported here: only this loader needs the C library

    p = _existing_file(path)
    where = str(path)
    _check_values(values, where)
    try:
        with netCDF4.Dataset(p, "r") as ds:
            lat_v = _find_variable(ds, NETCDF_LAT_NAMES)
            lon_v = _find_variable(ds, NETCDF_LON_NAMES)
            z_v = _find_variable(ds, NETCDF_ELEVATION_NAMES)
            expected = {
                "latitude": NETCDF_LAT_NAMES,
                "longitude": NETCDF_LON_NAMES,
                "elevation": NETCDF_ELEVATION_NAMES,
            }
            for what, var in (("latitude", lat_v), ("longitude", lon_v), ("elevation", z_v)):
                if var is None:
                    names = ", ".join(map(repr, expected[what]))
                    raise MapError(f"{where}: no {what} variable (expected one of {names})")
            for what, var in (("latitude", lat_v), ("longitude", lon_v)):
                if var.ndim != 1:
                    raise MapError(f"{where}: {what} variable {var.name!r} must be 1-D, got dims {var.dimensions}")
                units = str(getattr(var, "units", "")).lower()
                if units and "degree" not in units:
                    raise MapError(
                        f"{where}: {what} variable {var.name!r} has units {units!r}, not degrees "
                        "(projected NetCDF grids are not supported; convert to GeoTIFF)"
                    )
            if z_v.ndim != 2:
                raise MapError(f"{where}: elevation variable {z_v.name!r} must be 2-D, got dims {z_v.dimensions}")
            lat = _to_float_grid(lat_v[:], where, "latitude")
            lon = _to_float_grid(lon_v[:], where, "longitude")
            z = _to_float_grid(z_v[:], where, "elevation")
            lat_dim, lon_dim = lat_v.dimensions[0], lon_v.dimensions[0]
            transpose = lat_dim != lon_dim and z_v.dimensions == (lon_dim, lat_dim)
    except MapError:
        raise
    except (OSError, RuntimeError, ValueError, IndexError, TypeError, KeyError) as exc:
        raise MapError(f"{where}: unreadable or corrupt NetCDF file ({exc})") from None
    if transpose:  # stored (lon, lat)
        z = z.T
    if z.shape != (lat.size, lon.size):
        raise MapError(
            f"{where}: elevation shape {z.shape} does not match latitude ({lat.size}) x longitude ({lon.size})"
        )
    depth = _elevation_to_depth(z, values, where)
    return regrid_geographic(lat, lon, depth, cell_m=cell_m, name=p.stem, source=where)


# --- GeoTIFF -------------------------------------------------------------------------------------------
def load_geotiff(path: PathLike, *, values: Values = "elevation", cell_m: float | None = None) -> BathymetryMap:
    """Load band 1 of a GeoTIFF: projected north-up rasters keep their CRS, EPSG:4326 is regridded.

    ``cell_m`` applies only to geographic rasters (a projected raster keeps its pixels).
    """
    import rasterio  # imported here: only this loader needs GDAL
    import rasterio.errors

    p = _existing_file(path)
    where = str(path)
    _check_values(values, where)
    try:
        with rasterio.open(p) as src:
            if src.count < 1:
                raise MapError(f"{where}: raster has no band")
            band = src.read(1, masked=True)
            crs = src.crs
            t = src.transform
            height, width = src.height, src.width
    except MapError:
        raise
    except (rasterio.errors.RasterioError, OSError, ValueError) as exc:
        raise MapError(f"{where}: unreadable or corrupt GeoTIFF ({exc})") from None
    if crs is None:
        raise MapError(f"{where}: raster has no CRS (not georeferenced)")
    if t.b != 0 or t.d != 0:
        raise MapError(f"{where}: raster is rotated/sheared (transform {tuple(t)[:6]}); only north-up rasters are supported")
    if t.a == 0 or t.e == 0:
        raise MapError(f"{where}: degenerate pixel size in transform {tuple(t)[:6]}")
    grid = _to_float_grid(band, where, "band 1")
    # Pixel centres in raster order (row 0 = top for the usual negative t.e).
    xs = t.c + (np.arange(width) + 0.5) * t.a
    ys = t.f + (np.arange(height) + 0.5) * t.e
    if crs.is_geographic:
        if crs.to_epsg() != 4326:
            log.warning("%s: geographic CRS %s treated as WGS84 (EPSG:4326)", where, crs.to_string())
        depth = _elevation_to_depth(grid, values, where)
        return regrid_geographic(ys, xs, depth, cell_m=cell_m, name=p.stem, source=where)
    if not crs.is_projected:
        raise MapError(f"{where}: CRS {crs.to_string()} is neither projected nor geographic")
    if cell_m is not None:
        raise MapError(f"{where}: cell_m applies to geographic rasters only; this one is projected")
    if not math.isclose(abs(t.a), abs(t.e), rel_tol=1e-6):
        raise MapError(f"{where}: pixels are not square ({abs(t.a):g} x {abs(t.e):g}); resample the raster first")
    try:
        unit_factor = pyproj.CRS.from_wkt(crs.to_wkt()).axis_info[0].unit_conversion_factor
    except pyproj.exceptions.CRSError as exc:
        raise MapError(f"{where}: CRS not understood ({exc})") from None
    if not math.isclose(unit_factor, 1.0):
        raise MapError(f"{where}: CRS units are not metres (factor {unit_factor:g}); reproject to a metric CRS")
    depth = _elevation_to_depth(grid, values, where)
    if t.e < 0:  # north-up: flip so row 0 is south
        depth, ys = depth[::-1, :], ys[::-1]
    if t.a < 0:
        depth, xs = depth[:, ::-1], xs[::-1]
    try:
        georef = Georeference(crs=crs.to_wkt(), false_east_m=float(xs[0]), false_north_m=float(ys[0]))
    except ValueError as exc:
        raise MapError(f"{where}: CRS not usable as a metric frame ({exc})") from None
    return _make_map(
        where,
        np.ascontiguousarray(depth),
        cell_m=float(abs(t.a)),
        georef=georef,
        east0_m=0.0,
        north0_m=0.0,
        name=p.stem,
        source=where,
    )


# --- XYZ soundings --------------------------------------------------------------------------------------
_SPLIT = re.compile(r"[\s,;]+")
_HEADER_KV = re.compile(r"(\w+)\s*=\s*([^\s,;]+)")


def _parse_xyz(p: Path, where: str) -> tuple[np.ndarray, dict[str, str]]:
    """(N, 3) float array of the first three columns, and key=value pairs from '#' lines."""
    header: dict[str, str] = {}
    rows: list[tuple[float, float, float]] = []
    seen_data = False
    try:
        with open(p, encoding="utf-8", errors="strict") as f:
            for lineno, line in enumerate(f, start=1):
                text = line.strip()
                if not text:
                    continue
                if text.startswith("#"):
                    header.update(_HEADER_KV.findall(text))
                    continue
                tokens = [t for t in _SPLIT.split(text) if t]
                try:
                    numbers = [float(t) for t in tokens[:3]]
                except ValueError:
                    numbers = None
                if numbers is None and not seen_data and not any(_is_number(t) for t in tokens):
                    seen_data = True  # a column-name header line such as "x,y,z"
                    continue
                seen_data = True
                if numbers is None:
                    raise MapError(f"{where}: line {lineno}: not numeric: {text[:60]!r}")
                if len(numbers) < 3:
                    raise MapError(f"{where}: line {lineno}: expected 3 columns, got {len(tokens)}: {text[:60]!r}")
                if not all(math.isfinite(v) for v in numbers):
                    raise MapError(f"{where}: line {lineno}: non-finite value: {text[:60]!r}")
                rows.append((numbers[0], numbers[1], numbers[2]))
    except UnicodeDecodeError:
        raise MapError(f"{where}: not a text file (cannot decode as UTF-8)") from None
    except OSError as exc:
        raise MapError(f"{where}: cannot read ({exc.strerror or exc})") from None
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3), header


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _header_float(header: dict[str, str], key: str, where: str) -> float | None:
    if key not in header:
        return None
    try:
        return float(header[key])
    except ValueError:
        raise MapError(f"{where}: header {key}={header[key]!r} is not a number") from None


def load_xyz(
    path: PathLike,
    *,
    columns: XyzColumns | None = None,
    origin_lat_deg: float | None = None,
    origin_lon_deg: float | None = None,
    cell_m: float | None = None,
) -> BathymetryMap:
    """Grid scattered soundings (text, whitespace/comma separated) into a BathymetryMap.

    Columns are ``east_m north_m depth_m`` in a local frame (``columns="eastnorthdepth"``, the
    default, which needs ``origin_lat_deg``/``origin_lon_deg``), or ``lon lat depth``
    (``columns="lonlatdepth"``: the frame is then centred on the soundings). Depth is positive
    down. Each of these can also be given in a comment line of the file, e.g.
    ``# columns=eastnorthdepth origin_lat_deg=41.18 origin_lon_deg=-8.70``; keyword arguments
    win over the header. Lines starting with ``#`` are comments; one leading line of column names
    is skipped. Gridding is linear (Delaunay) with cell ``cell_m`` (default: the median
    nearest-neighbour spacing of the soundings); nodes farther than 3 cells from any sounding are
    NaN.
    """
    p = _existing_file(path)
    where = str(path)
    pts, header = _parse_xyz(p, where)
    columns = columns if columns is not None else header.get("columns", "eastnorthdepth")
    if columns not in XYZ_COLUMNS:
        raise MapError(f"{where}: columns must be one of {', '.join(map(repr, XYZ_COLUMNS))}, got {columns!r}")
    if pts.shape[0] < 3:
        raise MapError(f"{where}: only {pts.shape[0]} sounding(s); at least 3 are needed to grid")
    cell_m = _positive_cell(cell_m if cell_m is not None else _header_float(header, "cell_m", where), where)
    _check_depth_sign(pts[:, 2], where, hint="the third column seems to be elevation (negative below sea level)")

    if columns == "lonlatdepth":
        lon, lat = pts[:, 0], pts[:, 1]
        if np.abs(lat).max() > 90 or np.abs(lon).max() > 360:
            raise MapError(f"{where}: lon/lat values out of range; are the columns east/north metres?")
        lon = ((lon + 180.0) % 360.0) - 180.0
        lon_c = 0.5 * (lon.min() + lon.max())
        if lon.max() - lon.min() > 180:  # soundings straddle the antimeridian
            lon_c = ((0.5 * ((lon % 360).min() + (lon % 360).max()) + 180.0) % 360.0) - 180.0
        georef = Georeference.local_tangent(0.5 * (lat.min() + lat.max()), lon_c)
        east, north = georef.to_local(lat, lon)
    else:
        lat0 = origin_lat_deg if origin_lat_deg is not None else _header_float(header, "origin_lat_deg", where)
        lon0 = origin_lon_deg if origin_lon_deg is not None else _header_float(header, "origin_lon_deg", where)
        if lat0 is None or lon0 is None:
            raise MapError(
                f"{where}: east/north soundings need origin_lat_deg and origin_lon_deg (keyword arguments "
                "or a '# origin_lat_deg=... origin_lon_deg=...' header line); pass columns='lonlatdepth' "
                "if the columns are lon lat depth"
            )
        try:
            georef = Georeference.local_tangent(float(lat0), float(lon0))
        except ValueError as exc:
            raise MapError(f"{where}: bad reference point ({exc})") from None
        east, north = pts[:, 0], pts[:, 1]
    xy = np.column_stack([east, north])
    tree = cKDTree(xy)
    if cell_m is None:
        dist, _ = tree.query(xy, k=2)
        spacing = dist[:, 1][dist[:, 1] > 0]
        if spacing.size == 0:
            raise MapError(f"{where}: all soundings are at the same position")
        median = float(np.median(spacing))
        cell_m = float(f"{median:.3g}")  # 3 significant digits: a readable cell, not 1.99999
    e0, n0 = float(east.min()), float(north.min())
    cols = int(math.floor((east.max() - e0) / cell_m + 1e-9)) + 1
    rows = int(math.floor((north.max() - n0) / cell_m + 1e-9)) + 1
    if rows * cols > MAX_NODES:
        raise MapError(f"{where}: a {cell_m:g} m cell gives {rows} x {cols} nodes (limit {MAX_NODES}); pass a larger cell_m")
    if rows < 2 or cols < 2:
        raise MapError(f"{where}: soundings span less than two {cell_m:g} m cells in east or north")
    ge, gn = np.meshgrid(e0 + np.arange(cols) * cell_m, n0 + np.arange(rows) * cell_m)
    try:
        depth = griddata(xy, pts[:, 2], (ge, gn), method="linear")
    except QhullError:
        raise MapError(f"{where}: soundings are degenerate (collinear or coincident); cannot triangulate") from None
    near, _ = tree.query(np.column_stack([ge.ravel(), gn.ravel()]), distance_upper_bound=XYZ_EMPTY_RADIUS_CELLS * cell_m)
    depth[~np.isfinite(near.reshape(rows, cols))] = np.nan
    log.info("%s: gridded %d soundings to %dx%d cells of %g m", where, pts.shape[0], rows, cols, cell_m)
    return _make_map(
        where, depth, cell_m=cell_m, georef=georef, east0_m=e0, north0_m=n0, name=p.stem, source=where
    )
