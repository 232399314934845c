"""Conversions between WGS84 latitude/longitude and a map's local east/north metres.

All projection maths is delegated to PROJ (via pyproj); nothing here hand-writes a formula.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pyproj

WGS84 = "EPSG:4326"


@dataclass(frozen=True, kw_only=True)
class Georeference:
    """A metric frame tied to the Earth.

    Local coordinates are ``east_m = X - false_east_m`` and ``north_m = Y - false_north_m`` where
    (X, Y) are coordinates in ``crs`` (any projected CRS pyproj accepts: an EPSG code, WKT or a
    PROJ string). Use :meth:`local_tangent` for an azimuthal-equidistant frame centred on a point,
    which is what a survey given as metres east/north of a reference point means.
    """

    crs: str
    false_east_m: float = 0.0
    false_north_m: float = 0.0

    def __post_init__(self) -> None:
        try:
            crs = pyproj.CRS.from_user_input(self.crs)
        except pyproj.exceptions.CRSError as exc:
            raise ValueError(f"Georeference.crs: not a valid CRS ({exc})") from None
        if not crs.is_projected:
            raise ValueError(f"Georeference.crs: {crs.name!r} is not a projected (metric) CRS")
        if not (np.isfinite(self.false_east_m) and np.isfinite(self.false_north_m)):
            raise ValueError("Georeference.false_east_m/false_north_m must be finite")

    @classmethod
    def local_tangent(cls, origin_lat_deg: float, origin_lon_deg: float) -> Georeference:
        """Azimuthal equidistant frame with (0, 0) at the given WGS84 point, east/north axes."""
        if not (-90.0 <= origin_lat_deg <= 90.0) or not np.isfinite(origin_lon_deg):
            raise ValueError(
                f"origin_lat_deg/origin_lon_deg out of range: {origin_lat_deg}, {origin_lon_deg}"
            )
        lon = ((origin_lon_deg + 180.0) % 360.0) - 180.0
        return cls(crs=f"+proj=aeqd +lat_0={origin_lat_deg:.10f} +lon_0={lon:.10f} +datum=WGS84 +units=m +no_defs")

    @cached_property
    def _forward(self) -> pyproj.Transformer:
        return pyproj.Transformer.from_crs(WGS84, self.crs, always_xy=True)

    @cached_property
    def _inverse(self) -> pyproj.Transformer:
        return pyproj.Transformer.from_crs(self.crs, WGS84, always_xy=True)

    def to_local(self, lat_deg, lon_deg):
        """WGS84 degrees -> (east_m, north_m) in this frame; arrays broadcast."""
        x, y = self._forward.transform(np.asarray(lon_deg, float), np.asarray(lat_deg, float))
        return np.asarray(x) - self.false_east_m, np.asarray(y) - self.false_north_m

    def to_geodetic(self, east_m, north_m):
        """(east_m, north_m) in this frame -> WGS84 (lat_deg, lon_deg); arrays broadcast."""
        lon, lat = self._inverse.transform(
            np.asarray(east_m, float) + self.false_east_m, np.asarray(north_m, float) + self.false_north_m
        )
        return np.asarray(lat), np.asarray(lon)
