"""Geofences and rally points: the typed model, its MISSION_ITEM_INT form, and vehicle validation.

The vehicle stores FENCE and RALLY plans as :class:`~mission.mission_items.MissionPlan` values of
their mission type, exactly as received (so a download gives back the very items uploaded, in
whatever frame the ground station chose). This module turns those wire items into a model the
rest of the autopilot can use, and refuses the ones that do not make a fence:

- :class:`Geofence` (``polygons``, ``circles``, an optional ``return_point``) with
  :class:`FencePolygon` (vertices as ``(lat_deg, lon_deg)``, ``inclusion``, ``group``) and
  :class:`FenceCircle`; :meth:`Geofence.local` gives the map's east/north metres
  (:class:`mission.fence_geometry.LocalGeofence`, the safety envelope's input).
- :class:`RallyPlan` of :class:`RallyPoint` (lat, lon, depth; altitude = -depth, as missions).

Wire rules (mavlink-devguide ``services/geofence.md``, common.xml): MAV_CMD_NAV_FENCE_POLYGON_VERTEX_
INCLUSION 5001 / _EXCLUSION 5002 carry the polygon's vertex count in param1, every vertex of a
polygon the same count, sent consecutively (so two adjacent polygons of the same count are told
apart by counting); param2 of an inclusion is its group. CIRCLE_INCLUSION 5003 / _EXCLUSION 5004:
param1 = radius (m), param2 (inclusion) = group. FENCE_RETURN_POINT 5000: one at most. RALLY_POINT
5100. Positions in a global frame (x = lat, y = lon in degE7); reserved parameters are ignored.

Refusals (:class:`FenceRefused`, carrying a :class:`~mission.mission_items.Verdict` with the
item's seq) use the most specific MAV_MISSION_RESULT, in item order:

============================================================  ==============================
a command that is not a fence (rally) item                     UNSUPPORTED
a frame that is not global                                     UNSUPPORTED_FRAME
vertex count not an integer >= 3, or the polygon "open" (its   INVALID_PARAM1
vertices are not ``count`` consecutive items of the same
command and count), radius NaN / <= 0
group not an integer >= 0 or not the same on every vertex       INVALID_PARAM2
latitude outside -90..90 (NaN/inf cannot be carried: a legacy  INVALID_PARAM5_X
MISSION_ITEM with a NaN x is refused with this code when it
arrives)
longitude outside -180..180                                     INVALID_PARAM6_Y
return point / rally point depth NaN or outside 0..max          INVALID_PARAM7
a second return point; a self-intersecting or degenerate        INVALID
polygon (the spec: "must not be self-intersecting")
============================================================  ==============================

On the vehicle (:class:`FenceValidator`) a shape that does not overlap the map at all is refused
too (INVALID_PARAM5_X if it is north or south of the map, INVALID_PARAM6_Y if east or west,
the mission's rule), since a fence drawn on the wrong map or with swapped coordinates would
otherwise fence nothing (an exclusion) or everything (an inclusion). Rally points are checked as
waypoints are (:func:`mission.mission_items.validate_items`: on the map, in water deep enough for
depth + clearance).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from mission.bathymetry import BathymetryMap
from mission.fence_geometry import LocalGeofence, polygon_signed_distance_m
from mission.mission_items import (
    ACCEPTED,
    CMD_NAV_WAYPOINT,
    DEG_E7,
    FRAME_GLOBAL,
    FRAME_GLOBAL_RELATIVE_ALT,
    GLOBAL_FRAMES,
    INVALID_PARAM,
    INVALID_PARAM5_X,
    INVALID_PARAM6_Y,
    INVALID_PARAM7,
    MISSION_TYPE_FENCE,
    MISSION_TYPE_RALLY,
    NO_SPACE,
    OK,
    UNSUPPORTED,
    UNSUPPORTED_FRAME,
    MissionPlan,
    VehicleLimits,
    Verdict,
    WireItem,
    mission_type_name,
    scaled_int,
    validate_items,
)

log = logging.getLogger(__name__)

CMD_FENCE_RETURN_POINT = mavlink.MAV_CMD_NAV_FENCE_RETURN_POINT  # 5000
CMD_FENCE_POLYGON_INCLUSION = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION  # 5001
CMD_FENCE_POLYGON_EXCLUSION = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION  # 5002
CMD_FENCE_CIRCLE_INCLUSION = mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION  # 5003
CMD_FENCE_CIRCLE_EXCLUSION = mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION  # 5004
CMD_RALLY_POINT = mavlink.MAV_CMD_NAV_RALLY_POINT  # 5100
INVALID = mavlink.MAV_MISSION_INVALID
POLYGON_COMMANDS = frozenset({CMD_FENCE_POLYGON_INCLUSION, CMD_FENCE_POLYGON_EXCLUSION})
CIRCLE_COMMANDS = frozenset({CMD_FENCE_CIRCLE_INCLUSION, CMD_FENCE_CIRCLE_EXCLUSION})
FENCE_COMMANDS = POLYGON_COMMANDS | CIRCLE_COMMANDS | {CMD_FENCE_RETURN_POINT}
# What the model writes (files, lauv-mission): MAVProxy's and QGroundControl's frame for fence
# shapes; the points with an altitude in the frame missions use for depth.
FENCE_FRAME = FRAME_GLOBAL
POINT_FRAME = FRAME_GLOBAL_RELATIVE_ALT


class FenceRefused(ValueError):
    """Wire items that are not a valid fence / rally plan; ``verdict`` is what the vehicle answers."""

    def __init__(self, verdict: Verdict) -> None:
        super().__init__(str(verdict))
        self.verdict = verdict


def _check_lat_lon(lat_deg: float, lon_deg: float, what: str) -> None:
    """For the model's constructors (files, code); wire items are checked with their seq."""
    for name, value, bound in (("latitude", lat_deg, 90.0), ("longitude", lon_deg, 180.0)):
        if not (isinstance(value, (int, float, np.floating, np.integer)) and math.isfinite(value)
                and -bound <= value <= bound):
            raise ValueError(f"{what}: {name} must be a number in -{bound:g}..{bound:g}, got {value!r}")


# --- the model ----------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class FencePolygon:
    """A simple polygon, vertices ``(lat_deg, lon_deg)`` in order, closed implicitly."""

    vertices: tuple[tuple[float, float], ...]
    inclusion: bool = True
    group: int = 0  # inclusion groups (param2); 0 for exclusions

    def __post_init__(self) -> None:
        verts = tuple((float(lat), float(lon)) for lat, lon in self.vertices)
        object.__setattr__(self, "vertices", verts)
        if len(verts) < 3:
            raise ValueError(f"a fence polygon needs at least 3 vertices, got {len(verts)}")
        for i, (lat, lon) in enumerate(verts):
            _check_lat_lon(lat, lon, f"vertex {i}")
        if not (isinstance(self.group, int) and self.group >= 0):
            raise ValueError(f"group must be an integer >= 0, got {self.group!r}")
        problem = polygon_problem(np.array([[lon, lat] for lat, lon in verts]))
        if problem is not None:
            raise ValueError(f"fence polygon: {problem}")


@dataclass(frozen=True, kw_only=True)
class FenceCircle:
    center_lat_deg: float
    center_lon_deg: float
    radius_m: float
    inclusion: bool = True
    group: int = 0

    def __post_init__(self) -> None:
        _check_lat_lon(self.center_lat_deg, self.center_lon_deg, "circle centre")
        if not (math.isfinite(self.radius_m) and self.radius_m > 0):
            raise ValueError(f"radius_m must be > 0, got {self.radius_m!r}")
        if not (isinstance(self.group, int) and self.group >= 0):
            raise ValueError(f"group must be an integer >= 0, got {self.group!r}")


@dataclass(frozen=True, kw_only=True)
class FenceReturnPoint:
    """Where to go after a breach (the spec prefers rally points; kept for ground stations that send it)."""

    lat_deg: float
    lon_deg: float
    depth_m: float = 0.0  # altitude = -depth

    def __post_init__(self) -> None:
        _check_lat_lon(self.lat_deg, self.lon_deg, "return point")
        if not math.isfinite(self.depth_m):
            raise ValueError(f"depth_m must be finite, got {self.depth_m!r}")


@dataclass(frozen=True, kw_only=True)
class Geofence:
    polygons: tuple[FencePolygon, ...] = ()
    circles: tuple[FenceCircle, ...] = ()
    return_point: FenceReturnPoint | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "polygons", tuple(self.polygons))
        object.__setattr__(self, "circles", tuple(self.circles))

    @property
    def empty(self) -> bool:
        return not self.polygons and not self.circles

    def __len__(self) -> int:
        """Shapes (polygons + circles); the return point is not a shape."""
        return len(self.polygons) + len(self.circles)

    def summary(self) -> str:
        """``2 polygons, 1 circle`` (for a STATUSTEXT)."""
        parts = [f"{n} {word}{'s' if n != 1 else ''}" for n, word in
                 ((len(self.polygons), "polygon"), (len(self.circles), "circle")) if n]
        if self.return_point is not None:
            parts.append("a return point")
        return ", ".join(parts) or "no shapes"

    def to_wire_items(self) -> tuple[WireItem, ...]:
        """The items a ground station sends for this fence: return point, polygons, circles (in
        QGroundControl's order), frame GLOBAL (MAVProxy's and QGroundControl's choice)."""
        out: list[WireItem] = []

        def add(command: int, frame: int, lat: float, lon: float, *, p1: float = 0.0, p2: float = 0.0,
                z: float = 0.0) -> None:
            out.append(WireItem(seq=len(out), frame=frame, command=command, param1=p1, param2=p2,
                                x=scaled_int("lat_deg", lat, DEG_E7), y=scaled_int("lon_deg", lon, DEG_E7),
                                z=z, mission_type=MISSION_TYPE_FENCE))

        if self.return_point is not None:
            rp = self.return_point
            add(CMD_FENCE_RETURN_POINT, POINT_FRAME, rp.lat_deg, rp.lon_deg, z=0.0 - rp.depth_m)
        for poly in self.polygons:
            command = CMD_FENCE_POLYGON_INCLUSION if poly.inclusion else CMD_FENCE_POLYGON_EXCLUSION
            for lat, lon in poly.vertices:
                add(command, FENCE_FRAME, lat, lon, p1=len(poly.vertices), p2=poly.group if poly.inclusion else 0)
        for c in self.circles:
            command = CMD_FENCE_CIRCLE_INCLUSION if c.inclusion else CMD_FENCE_CIRCLE_EXCLUSION
            add(command, FENCE_FRAME, c.center_lat_deg, c.center_lon_deg, p1=c.radius_m,
                p2=c.group if c.inclusion else 0)
        return tuple(out)

    def to_plan(self) -> MissionPlan:
        return MissionPlan.from_wire(self.to_wire_items(), MISSION_TYPE_FENCE)

    @classmethod
    def from_wire_items(cls, items: Sequence[WireItem]) -> Geofence:
        """The fence the items describe; FenceRefused (with the MAV_MISSION code and seq) if none."""
        return _parse_fence(items)

    @classmethod
    def from_plan(cls, plan: MissionPlan) -> Geofence:
        return _parse_fence(plan.wire_items)

    def local(self, bathymetry: BathymetryMap) -> LocalGeofence:
        """The shapes in the map's east/north metres (polygons (N, 2), circles (east, north, r))."""
        def poly_en(p: FencePolygon) -> np.ndarray:
            lat = np.array([v[0] for v in p.vertices])
            lon = np.array([v[1] for v in p.vertices])
            east, north = bathymetry.to_local(lat, lon)
            return np.column_stack([np.atleast_1d(east), np.atleast_1d(north)]).astype(np.float64)

        def circle_en(c: FenceCircle) -> tuple[float, float, float]:
            east, north = bathymetry.to_local(c.center_lat_deg, c.center_lon_deg)
            return float(east), float(north), float(c.radius_m)

        return LocalGeofence(
            inclusion_polygons_en_m=tuple(poly_en(p) for p in self.polygons if p.inclusion),
            exclusion_polygons_en_m=tuple(poly_en(p) for p in self.polygons if not p.inclusion),
            inclusion_circles_en_m=tuple(circle_en(c) for c in self.circles if c.inclusion),
            exclusion_circles_en_m=tuple(circle_en(c) for c in self.circles if not c.inclusion),
        )


@dataclass(frozen=True, kw_only=True)
class RallyPoint:
    lat_deg: float
    lon_deg: float
    depth_m: float = 0.0  # the item's altitude is -depth (sea surface = 0), as in missions

    def __post_init__(self) -> None:
        _check_lat_lon(self.lat_deg, self.lon_deg, "rally point")
        if not math.isfinite(self.depth_m):
            raise ValueError(f"depth_m must be finite, got {self.depth_m!r}")


@dataclass(frozen=True, kw_only=True)
class RallyPlan:
    points: tuple[RallyPoint, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "points", tuple(self.points))

    def __len__(self) -> int:
        return len(self.points)

    def to_wire_items(self) -> tuple[WireItem, ...]:
        return tuple(WireItem(seq=i, frame=POINT_FRAME, command=CMD_RALLY_POINT,
                              x=scaled_int("lat_deg", p.lat_deg, DEG_E7), y=scaled_int("lon_deg", p.lon_deg, DEG_E7),
                              z=0.0 - p.depth_m, mission_type=MISSION_TYPE_RALLY)
                     for i, p in enumerate(self.points))

    def to_plan(self) -> MissionPlan:
        return MissionPlan.from_wire(self.to_wire_items(), MISSION_TYPE_RALLY)

    @classmethod
    def from_wire_items(cls, items: Sequence[WireItem]) -> RallyPlan:
        """FenceRefused for a non-rally command, a non-global frame, a bad lat/lon or depth."""
        points = []
        for w in items:
            if w.command != CMD_RALLY_POINT:
                raise FenceRefused(Verdict(UNSUPPORTED, w.seq, f"command {w.command} is not a rally point (5100)"))
            _position_checks(w)
            depth = 0.0 - w.z
            if not math.isfinite(depth):
                raise FenceRefused(Verdict(INVALID_PARAM7, w.seq, f"depth {depth:g} m is not a number"))
            points.append(RallyPoint(lat_deg=w.x / DEG_E7, lon_deg=w.y / DEG_E7, depth_m=depth))
        return cls(points=tuple(points))

    @classmethod
    def from_plan(cls, plan: MissionPlan) -> RallyPlan:
        return cls.from_wire_items(plan.wire_items)


# --- wire -> model --------------------------------------------------------------------------------
def _position_checks(w: WireItem) -> None:
    if w.frame not in GLOBAL_FRAMES:
        raise FenceRefused(Verdict(UNSUPPORTED_FRAME, w.seq,
                                   f"frame {w.frame} not supported (a global frame {sorted(GLOBAL_FRAMES)})"))
    lat, lon = w.x / DEG_E7, w.y / DEG_E7
    if not -90.0 <= lat <= 90.0:
        raise FenceRefused(Verdict(INVALID_PARAM5_X, w.seq, f"latitude {lat:.7f} outside -90..90"))
    if not -180.0 <= lon <= 180.0:
        raise FenceRefused(Verdict(INVALID_PARAM6_Y, w.seq, f"longitude {lon:.7f} outside -180..180"))


def _group(w: WireItem) -> int:
    g = w.param2
    if not (math.isfinite(g) and g >= 0 and g == int(g)):
        raise FenceRefused(Verdict(INVALID_PARAM[1], w.seq, f"param2 inclusion group must be an integer >= 0 (got {g:g})"))
    return int(g)


def _parse_fence(items: Sequence[WireItem]) -> Geofence:
    polygons: list[FencePolygon] = []
    circles: list[FenceCircle] = []
    return_point: FenceReturnPoint | None = None
    i = 0
    n_items = len(items)
    while i < n_items:
        w = items[i]
        if w.command not in FENCE_COMMANDS:
            raise FenceRefused(Verdict(UNSUPPORTED, w.seq, f"command {w.command} is not a fence item (5000-5004)"))
        _position_checks(w)
        if w.command == CMD_FENCE_RETURN_POINT:
            if return_point is not None:
                raise FenceRefused(Verdict(INVALID, w.seq, "a second fence return point (one at most)"))
            depth = 0.0 - w.z
            if not math.isfinite(depth):
                raise FenceRefused(Verdict(INVALID_PARAM7, w.seq, f"return point depth {depth:g} m is not a number"))
            return_point = FenceReturnPoint(lat_deg=w.x / DEG_E7, lon_deg=w.y / DEG_E7, depth_m=depth)
            i += 1
        elif w.command in CIRCLE_COMMANDS:
            radius = w.param1
            if not (math.isfinite(radius) and radius > 0):
                raise FenceRefused(Verdict(INVALID_PARAM[0], w.seq, f"param1 circle radius must be > 0 m (got {radius:g})"))
            inclusion = w.command == CMD_FENCE_CIRCLE_INCLUSION
            circles.append(FenceCircle(center_lat_deg=w.x / DEG_E7, center_lon_deg=w.y / DEG_E7, radius_m=float(radius),
                                       inclusion=inclusion, group=_group(w) if inclusion else 0))
            i += 1
        else:
            polygons.append(_parse_polygon(items, i))
            i += len(polygons[-1].vertices)
    return Geofence(polygons=tuple(polygons), circles=tuple(circles), return_point=return_point)


def _parse_polygon(items: Sequence[WireItem], start: int) -> FencePolygon:
    first = items[start]
    count_f = first.param1
    if not (math.isfinite(count_f) and count_f == int(count_f) and count_f >= 3):
        raise FenceRefused(Verdict(INVALID_PARAM[0], first.seq,
                                   f"param1 vertex count must be an integer >= 3 (got {count_f:g}): "
                                   f"a polygon needs at least 3 vertices"))
    count = int(count_f)
    inclusion = first.command == CMD_FENCE_POLYGON_INCLUSION
    group = _group(first) if inclusion else 0
    vertices = []
    for k in range(count):
        if start + k >= len(items):
            last = items[-1]
            raise FenceRefused(Verdict(INVALID_PARAM[0], last.seq,
                                       f"open polygon: the polygon from item {first.seq} has {k} of its {count} "
                                       f"vertices when the plan ends"))
        w = items[start + k]
        if w.command != first.command or w.param1 != count_f:
            what = (f"command {w.command}" if w.command != first.command else f"vertex count {w.param1:g}")
            raise FenceRefused(Verdict(INVALID_PARAM[0], w.seq,
                                       f"open polygon: the polygon from item {first.seq} needs {count} vertices "
                                       f"(param1), item {w.seq} is vertex {k + 1} but has {what}"))
        _position_checks(w)
        if inclusion and _group(w) != group:
            raise FenceRefused(Verdict(INVALID_PARAM[1], w.seq,
                                       f"param2 group {w.param2:g} differs from the polygon's ({group}, item {first.seq})"))
        vertices.append((w.x / DEG_E7, w.y / DEG_E7))
    # Intersections are invariant under affine maps, so (lon, lat) degrees decide as well as metres.
    problem = polygon_problem(np.array([[lon, lat] for lat, lon in vertices]))
    if problem is not None:
        raise FenceRefused(Verdict(INVALID, first.seq, f"polygon from item {first.seq}: {problem}"))
    return FencePolygon(vertices=tuple(vertices), inclusion=inclusion, group=group)


def polygon_problem(xy: np.ndarray) -> str | None:
    """Why the closed polygon ``xy`` (N, 2) is not simple (None if it is): a repeated consecutive
    vertex, zero area, or two non-adjacent edges that touch or cross (the spec: "must not be
    self-intersecting"). O(N^2) vectorised; fence polygons have tens of vertices."""
    n = len(xy)
    a = xy
    b = np.roll(xy, -1, axis=0)
    same = np.flatnonzero(np.all(a == b, axis=1))
    if same.size:
        k = int(same[0])
        return f"vertices {k + 1} and {(k + 1) % n + 1} coincide"
    if n < 4:  # three distinct points: simple unless on one line
        area2 = float(np.sum(a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1]))
        return "it has zero area (all vertices on one line)" if area2 == 0.0 else None
    # Edge i = a[i] -> b[i]. Pairs (i, j), j > i, not adjacent (j != i + 1, and not (0, n - 1)).
    i_idx, j_idx = np.triu_indices(n, k=2)
    keep = ~((i_idx == 0) & (j_idx == n - 1))
    i_idx, j_idx = i_idx[keep], j_idx[keep]
    p, p2, q, q2 = a[i_idx], b[i_idx], a[j_idx], b[j_idx]

    def orient(u, v, w):
        return np.sign((v[:, 0] - u[:, 0]) * (w[:, 1] - u[:, 1]) - (v[:, 1] - u[:, 1]) * (w[:, 0] - u[:, 0]))

    def on_segment(u, v, w):  # w on segment u-v, given collinear
        return ((np.minimum(u[:, 0], v[:, 0]) <= w[:, 0]) & (w[:, 0] <= np.maximum(u[:, 0], v[:, 0]))
                & (np.minimum(u[:, 1], v[:, 1]) <= w[:, 1]) & (w[:, 1] <= np.maximum(u[:, 1], v[:, 1])))

    o1, o2, o3, o4 = orient(p, p2, q), orient(p, p2, q2), orient(q, q2, p), orient(q, q2, p2)
    hit = ((o1 != o2) & (o3 != o4) & (o1 != 0) & (o2 != 0) & (o3 != 0) & (o4 != 0))
    hit |= (o1 == 0) & on_segment(p, p2, q)
    hit |= (o2 == 0) & on_segment(p, p2, q2)
    hit |= (o3 == 0) & on_segment(q, q2, p)
    hit |= (o4 == 0) & on_segment(q, q2, p2)
    bad = np.flatnonzero(hit)
    if bad.size == 0:
        return None
    i, j = int(i_idx[bad[0]]), int(j_idx[bad[0]])
    return (f"self-intersecting: edge {i + 1}-{(i + 1) % n + 1} meets edge {j + 1}-{(j + 1) % n + 1} "
            f"(vertices numbered from 1)")


# --- validation on the vehicle ------------------------------------------------------------------------
def _off_map(bathymetry: BathymetryMap, kind: str, *, polygon_en: np.ndarray | None = None,
             circle_en: tuple[float, float, float] | None = None) -> tuple[int, str] | None:
    """(MAV_MISSION code, reason) if the shape does not overlap the map's rectangle at all."""
    e0, e1, n0, n1 = bathymetry.extent_m
    if circle_en is not None:
        e, n, r = circle_en
        de = max(e0 - e, 0.0, e - e1)
        dn = max(n0 - n, 0.0, n - n1)
        if math.hypot(de, dn) < r:
            return None
        lo_e, hi_e, lo_n, hi_n = e - r, e + r, n - r, n + r
    else:
        assert polygon_en is not None
        pe, pn = polygon_en[:, 0], polygon_en[:, 1]
        lo_e, hi_e, lo_n, hi_n = pe.min(), pe.max(), pn.min(), pn.max()
        if _polygon_meets_rect(polygon_en, (e0, e1, n0, n1)):
            return None
    where = f"{kind} entirely off the map {bathymetry.name!r}"
    if hi_n < n0 or lo_n > n1:
        return INVALID_PARAM5_X, f"{where} (north {lo_n:.0f}..{hi_n:.0f} m, the map {n0:g}..{n1:g} m)"
    if hi_e < e0 or lo_e > e1:
        return INVALID_PARAM6_Y, f"{where} (east {lo_e:.0f}..{hi_e:.0f} m, the map {e0:g}..{e1:g} m)"
    return INVALID_PARAM5_X, f"{where} (outside a corner of it)"


def _polygon_meets_rect(poly: np.ndarray, rect: tuple[float, float, float, float]) -> bool:
    e0, e1, n0, n1 = rect
    inside = (poly[:, 0] >= e0) & (poly[:, 0] <= e1) & (poly[:, 1] >= n0) & (poly[:, 1] <= n1)
    if inside.any():
        return True
    corners = np.array([[e0, n0], [e1, n0], [e1, n1], [e0, n1]], dtype=np.float64)
    if (polygon_signed_distance_m(poly, corners) >= 0).any():
        return True  # the map lies (partly) inside the polygon
    # No vertex inside the rectangle and no corner inside the polygon: they meet only if edges cross.
    for k in range(4):
        c, d = corners[k], corners[(k + 1) % 4]
        for m in range(len(poly)):
            if _segments_meet(poly[m], poly[(m + 1) % len(poly)], c, d):
                return True
    return False


def _segments_meet(p, p2, q, q2) -> bool:
    def orient(u, v, w) -> float:
        return float(np.sign((v[0] - u[0]) * (w[1] - u[1]) - (v[1] - u[1]) * (w[0] - u[0])))

    o1, o2, o3, o4 = orient(p, p2, q), orient(p, p2, q2), orient(q, q2, p), orient(q, q2, p2)
    return o1 != o2 and o3 != o4


@dataclass(frozen=True, kw_only=True, eq=False)
class FenceValidator:
    """The vehicle's checks of a FENCE plan (what VehicleMissionServer calls for mission_type 1)."""

    bathymetry: BathymetryMap
    limits: VehicleLimits = field(default_factory=VehicleLimits)

    def check_count(self, count: int, mission_type: int) -> Verdict:
        if mission_type != MISSION_TYPE_FENCE:
            return Verdict(UNSUPPORTED, reason=f"{mission_type_name(mission_type)} is not a fence plan")
        if count > self.limits.max_items:
            return Verdict(NO_SPACE, reason=f"{count} fence items, at most {self.limits.max_items}")
        return OK

    def parse(self, items: Sequence[WireItem]) -> tuple[Geofence | None, Verdict]:
        """The fence and ACCEPTED, or None and the refusal."""
        if len(items) > self.limits.max_items:
            return None, Verdict(NO_SPACE, reason=f"{len(items)} fence items, at most {self.limits.max_items}")
        try:
            fence = Geofence.from_wire_items(items)
        except FenceRefused as exc:
            return None, exc.verdict
        if fence.return_point is not None:
            rp = fence.return_point
            if not 0.0 <= rp.depth_m <= self.limits.max_depth_m:
                seq = next(w.seq for w in items if w.command == CMD_FENCE_RETURN_POINT)
                return None, Verdict(INVALID_PARAM7, seq,
                                     f"return point depth {rp.depth_m:g} m outside 0..{self.limits.max_depth_m:g} m")
        # Each shape's first item, in the order they were parsed (polygons and circles apart).
        poly_seqs, circle_seqs = _shape_seqs(items)
        for poly, seq in zip(fence.polygons, poly_seqs):
            en = Geofence(polygons=(poly,)).local(self.bathymetry)
            shape = (en.inclusion_polygons_en_m or en.exclusion_polygons_en_m)[0]
            off = _off_map(self.bathymetry, f"{'inclusion' if poly.inclusion else 'exclusion'} polygon", polygon_en=shape)
            if off is not None:
                return None, Verdict(off[0], seq, off[1])
        for circle, seq in zip(fence.circles, circle_seqs):
            en = Geofence(circles=(circle,)).local(self.bathymetry)
            shape = (en.inclusion_circles_en_m or en.exclusion_circles_en_m)[0]
            off = _off_map(self.bathymetry, f"{'inclusion' if circle.inclusion else 'exclusion'} circle", circle_en=shape)
            if off is not None:
                return None, Verdict(off[0], seq, off[1])
        return fence, OK

    def validate(self, items: Sequence[WireItem]) -> Verdict:
        return self.parse(items)[1]


def _shape_seqs(items: Sequence[WireItem]) -> tuple[list[int], list[int]]:
    polys, circles = [], []
    i = 0
    while i < len(items):
        w = items[i]
        if w.command in POLYGON_COMMANDS:
            polys.append(w.seq)
            i += max(int(w.param1), 1)
            continue
        if w.command in CIRCLE_COMMANDS:
            circles.append(w.seq)
        i += 1
    return polys, circles


@dataclass(frozen=True, kw_only=True, eq=False)
class RallyValidator:
    """The vehicle's checks of a RALLY plan: each point as a waypoint would be (on the map, in
    water at least depth + clearance deep), with the same MAV_MISSION codes."""

    bathymetry: BathymetryMap
    limits: VehicleLimits = field(default_factory=VehicleLimits)

    def check_count(self, count: int, mission_type: int) -> Verdict:
        if mission_type != MISSION_TYPE_RALLY:
            return Verdict(UNSUPPORTED, reason=f"{mission_type_name(mission_type)} is not a rally plan")
        if count > self.limits.max_items:
            return Verdict(NO_SPACE, reason=f"{count} rally points, at most {self.limits.max_items}")
        return OK

    def validate(self, items: Sequence[WireItem]) -> Verdict:
        if len(items) > self.limits.max_items:
            return Verdict(NO_SPACE, reason=f"{len(items)} rally points, at most {self.limits.max_items}")
        try:
            RallyPlan.from_wire_items(items)
        except FenceRefused as exc:
            return exc.verdict
        # One implementation of "can the vehicle be there": the mission's waypoint checks.
        as_waypoints = [WireItem(seq=w.seq, frame=w.frame, command=CMD_NAV_WAYPOINT, x=w.x, y=w.y, z=w.z)
                        for w in items]
        verdict = validate_items(as_waypoints, self.bathymetry, self.limits)
        if verdict.result == ACCEPTED:
            return OK
        return Verdict(verdict.result, verdict.seq, f"rally point: {verdict.reason}")
