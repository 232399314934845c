"""Geofence shapes in the map's local east/north metres (the safety envelope's input), and their
geometry: signed distances of many points at once, inside/outside, and rasterisation onto a map
grid for the planner.

Pure numpy, no I/O. The allowed area follows ArduPilot's default (``FENCE_OPTIONS`` bit 1 clear):
the vehicle must be inside EVERY inclusion shape and outside every exclusion shape, so the
allowed area is an intersection and its signed distance is the minimum over the shapes of each
shape's own signed distance (inclusions: positive inside; exclusions: positive outside). Inside
the allowed area that minimum is the exact distance to the nearest boundary that matters; outside
it is a lower bound of how far the point is out, which is what a breach test needs.

A polygon is an (N, 2) array of vertices (east, north), N >= 3, closed implicitly (the last vertex
joins the first), simple (not self-intersecting; inside is decided by the even-odd rule, which
for a simple polygon is the usual inside). A circle is (east, north, radius_m).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["LocalGeofence", "FenceShape", "polygon_signed_distance_m", "circle_signed_distance_m"]

# Points are processed in chunks so that a whole map grid (10^6 cells) times a polygon's edges
# never builds a (points x edges) array larger than this many elements.
_CHUNK_ELEMENTS = 4_000_000


def _as_points(points_en_m) -> np.ndarray:
    pts = np.asarray(points_en_m, dtype=np.float64)
    if pts.ndim == 1:
        pts = pts.reshape(1, 2)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points must be (N, 2) east/north, got shape {pts.shape}")
    return pts


def polygon_signed_distance_m(vertices_en_m: np.ndarray, points_en_m) -> np.ndarray:
    """Signed distance (m) of each point to the polygon's boundary: positive inside, negative
    outside (vectorised over points and edges, chunked over points)."""
    v = np.asarray(vertices_en_m, dtype=np.float64)
    pts = _as_points(points_en_m)
    a = v
    b = np.roll(v, -1, axis=0)
    ab = b - a
    ab_len2 = np.maximum((ab**2).sum(axis=1), 1e-300)
    out = np.empty(len(pts))
    step = max(1, _CHUNK_ELEMENTS // max(len(v), 1))
    for start in range(0, len(pts), step):
        p = pts[start:start + step, None, :]  # (n, 1, 2)
        ap = p - a[None, :, :]  # (n, E, 2)
        t = np.clip((ap * ab[None]).sum(axis=2) / ab_len2[None], 0.0, 1.0)
        closest = a[None] + t[..., None] * ab[None]
        dist = np.sqrt(((p - closest) ** 2).sum(axis=2)).min(axis=1)
        # Even-odd rule: count edges crossed by a ray towards +east.
        py = p[:, :, 1]
        px = p[:, :, 0]
        ay, by = a[None, :, 1], b[None, :, 1]
        straddles = (ay > py) != (by > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = a[None, :, 0] + (py - ay) * ab[None, :, 0] / (by - ay)
        inside = (straddles & (px < x_cross)).sum(axis=1) % 2 == 1
        out[start:start + step] = np.where(inside, dist, -dist)
    return out


def circle_signed_distance_m(circle: tuple[float, float, float], points_en_m) -> np.ndarray:
    """Signed distance (m) to a circle's boundary: positive inside."""
    e, n, r = circle
    pts = _as_points(points_en_m)
    return r - np.hypot(pts[:, 0] - e, pts[:, 1] - n)


@dataclass(frozen=True, kw_only=True)
class FenceShape:
    """One shape of a fence, for naming it to the operator."""

    kind: str  # "inclusion" or "exclusion"
    shape: str  # "polygon" or "circle"
    index: int  # 1-based among the shapes of the same kind and shape

    @property
    def name(self) -> str:
        return f"{self.kind} {self.shape} {self.index}"


@dataclass(frozen=True, kw_only=True, eq=False)  # eq on arrays would be ambiguous
class LocalGeofence:
    """Inclusion/exclusion polygons ((N, 2) arrays of east, north m) and circles ((east, north, radius_m))."""

    inclusion_polygons_en_m: tuple[np.ndarray, ...] = ()
    exclusion_polygons_en_m: tuple[np.ndarray, ...] = ()
    inclusion_circles_en_m: tuple[tuple[float, float, float], ...] = ()
    exclusion_circles_en_m: tuple[tuple[float, float, float], ...] = ()
    _shapes: tuple[FenceShape, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        def polygons(name: str) -> tuple[np.ndarray, ...]:
            out = []
            for i, poly in enumerate(getattr(self, name)):
                arr = np.array(poly, dtype=np.float64)
                if arr.ndim != 2 or arr.shape[1] != 2 or len(arr) < 3:
                    raise ValueError(f"{name}[{i}] must be an (N >= 3, 2) array of east/north, got shape {arr.shape}")
                if not np.isfinite(arr).all():
                    raise ValueError(f"{name}[{i}] has a non-finite vertex")
                if len(arr) > 3 and np.allclose(arr[0], arr[-1]):
                    arr = arr[:-1]  # an explicitly closed ring: the closing vertex is implied here
                arr.setflags(write=False)
                out.append(arr)
            return tuple(out)

        def circles(name: str) -> tuple[tuple[float, float, float], ...]:
            out = []
            for i, c in enumerate(getattr(self, name)):
                e, n, r = (float(x) for x in c)
                if not (np.isfinite(e) and np.isfinite(n) and np.isfinite(r) and r > 0):
                    raise ValueError(f"{name}[{i}] must be finite (east, north, radius > 0), got {c!r}")
                out.append((e, n, r))
            return tuple(out)

        for name in ("inclusion_polygons_en_m", "exclusion_polygons_en_m"):
            object.__setattr__(self, name, polygons(name))
        for name in ("inclusion_circles_en_m", "exclusion_circles_en_m"):
            object.__setattr__(self, name, circles(name))
        shapes = (
            [FenceShape(kind="inclusion", shape="polygon", index=i + 1) for i in range(len(self.inclusion_polygons_en_m))]
            + [FenceShape(kind="inclusion", shape="circle", index=i + 1) for i in range(len(self.inclusion_circles_en_m))]
            + [FenceShape(kind="exclusion", shape="polygon", index=i + 1) for i in range(len(self.exclusion_polygons_en_m))]
            + [FenceShape(kind="exclusion", shape="circle", index=i + 1) for i in range(len(self.exclusion_circles_en_m))]
        )
        object.__setattr__(self, "_shapes", tuple(shapes))

    # --- what it holds -------------------------------------------------------------------------
    @property
    def empty(self) -> bool:
        return not self._shapes

    @property
    def shapes(self) -> tuple[FenceShape, ...]:
        """The shapes in the order of :meth:`shape_distances_m`'s rows."""
        return self._shapes

    def with_circle(self, circle: tuple[float, float, float]) -> LocalGeofence:
        """This fence plus one more inclusion circle (FENCE_RADIUS around home)."""
        return LocalGeofence(inclusion_polygons_en_m=self.inclusion_polygons_en_m,
                             exclusion_polygons_en_m=self.exclusion_polygons_en_m,
                             inclusion_circles_en_m=(*self.inclusion_circles_en_m, tuple(circle)),
                             exclusion_circles_en_m=self.exclusion_circles_en_m)

    # --- geometry ----------------------------------------------------------------------------
    def shape_distances_m(self, points_en_m) -> np.ndarray:
        """(shapes, N) signed distances, each positive on the allowed side of that shape."""
        pts = _as_points(points_en_m)
        rows = [polygon_signed_distance_m(p, pts) for p in self.inclusion_polygons_en_m]
        rows += [circle_signed_distance_m(c, pts) for c in self.inclusion_circles_en_m]
        rows += [-polygon_signed_distance_m(p, pts) for p in self.exclusion_polygons_en_m]
        rows += [-circle_signed_distance_m(c, pts) for c in self.exclusion_circles_en_m]
        if not rows:
            return np.zeros((0, len(pts)))
        return np.vstack(rows)

    def signed_distance_m(self, points_en_m) -> np.ndarray:
        """(N,) signed distance to the allowed area's boundary: positive inside it (by that much
        at least), negative outside; +inf everywhere for a fence without shapes."""
        pts = _as_points(points_en_m)
        if self.empty:
            return np.full(len(pts), np.inf)
        return self.shape_distances_m(pts).min(axis=0)

    def contains(self, points_en_m) -> np.ndarray:
        """(N,) bool: inside the allowed area (on the boundary counts as inside)."""
        return self.signed_distance_m(points_en_m) >= 0.0

    def nearest_limit(self, point_en_m) -> tuple[FenceShape | None, float]:
        """The shape whose boundary limits this point (the smallest signed distance) and that
        distance (m, negative = on the wrong side of it); (None, inf) without shapes."""
        if self.empty:
            return None, float("inf")
        d = self.shape_distances_m(_as_points(point_en_m))[:, 0]
        i = int(np.argmin(d))
        return self._shapes[i], float(d[i])

    def signed_distance_grid_m(self, bathymetry) -> np.ndarray:
        """The signed distance at every cell centre of a map grid (rows north, cols east, as
        ``bathymetry.depth_m``): the fence rasterised for the planner (``autopilot.planner``'s
        ``fence_distance_m``). Exact at the centres, unlike a distance transform of a cell mask
        (which is off by up to ~0.7 cell)."""
        rows, cols = np.indices(bathymetry.shape)
        east, north = bathymetry.cell_center(rows.ravel(), cols.ravel())
        pts = np.column_stack([np.asarray(east, dtype=np.float64), np.asarray(north, dtype=np.float64)])
        return self.signed_distance_m(pts).reshape(bathymetry.shape)
