"""``lauv-monitor``: a live console view of every vehicle publishing under ``lauv/**``.

Subscribes to ``lauv/**`` and to the liveliness tokens ``lauv/*/alive/*`` and shows, per system
id: the estimate and, when a simulator publishes it, the truth and their distance (the truth
interpolated at the estimate's time), the filter's accuracy (2-sigma spread, ESS, localised),
mission progress, setpoint, health and failsafes, the sonar, message rates and the age of the
last update. ``--plot FILE.png`` also writes a map snapshot: the depth shading of ``--map``
(drawn once), the active route and goal, particles, the true and estimated tracks and the
estimate with its 2-sigma ellipse.

    lauv-monitor                                   # client of tcp/127.0.0.1:7447 (the autopilot)
    lauv-monitor --zenoh-connect tcp/127.0.0.1:7447 --plot out/monitor.png --map toy
    lauv-monitor --once --duration 3 --json        # one snapshot for scripts (also queries status/plan)

:class:`MonitorState` is the pure part (payloads in, snapshot/text out); :func:`run` is the
Zenoh shell. Samples arrive on Zenoh's threads into ring channels (oldest dropped) and are
handled on the main thread only.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mission.cli_types import plain_help
from telemetry.keys import FENCE, HEALTH, MISSION, NAV, PARTICLES, PLAN, ROUTE, SETPOINT, SONAR, TRUTH, split_key
from telemetry.options import (
    DEFAULT_ENDPOINT,
    TelemetryConfigError,
    add_zenoh_arguments,
    build_config,
    clean_zenoh_error,
    describe_config,
    options_from_args,
)
from telemetry.schemas import (
    JSON_MESSAGES,
    FenceV1,
    HealthV1,
    Message,
    MissionStateV1,
    NavEstimateV1,
    ParticleCloudV1,
    RouteV1,
    SchemaError,
    SetpointV1,
    SonarV1,
    TruthV1,
    schema_from_encoding,
)

log = logging.getLogger(__name__)

TRAJECTORY_POINTS = 20_000
TRUTH_MATCH_GAP_S = 2.0  # truth samples further apart than this are not interpolated between


@dataclass
class KeyStats:
    count: int = 0
    first_wall_s: float = math.nan
    last_wall_s: float = math.nan
    encoding: str = ""

    def add(self, wall_s: float, encoding: str) -> None:
        if self.count == 0:
            self.first_wall_s = wall_s
        self.count += 1
        self.last_wall_s = wall_s
        self.encoding = encoding

    def rate_hz(self) -> float | None:
        span = self.last_wall_s - self.first_wall_s
        return (self.count - 1) / span if self.count > 1 and span > 0 else None


@dataclass
class Vehicle:
    system_id: int
    alive: set[str] = field(default_factory=set)
    latest: dict[str, Message | ParticleCloudV1] = field(default_factory=dict)
    stats: dict[str, KeyStats] = field(default_factory=lambda: collections.defaultdict(KeyStats))
    nav_track: collections.deque = field(default_factory=lambda: collections.deque(maxlen=TRAJECTORY_POINTS))
    truth_track: collections.deque = field(default_factory=lambda: collections.deque(maxlen=TRAJECTORY_POINTS))
    decode_errors: int = 0
    last_wall_s: float = math.nan

    def _truth_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        tr = np.asarray(self.truth_track, dtype=float).reshape(-1, 3)
        return tr[:, 0], tr[:, 1], tr[:, 2]

    def truth_at(self, time_s: float) -> tuple[float, float, float] | None:
        """(east_m, north_m, gap_s): the truth linearly interpolated at ``time_s`` between the two
        samples around it (gap_s = their spacing), else the nearest sample (gap_s = its distance
        in time). None without truth."""
        if not self.truth_track:
            return None
        e, n, gap = _match(*self._truth_arrays(), np.array([time_s], dtype=float))
        return float(e[0]), float(n[0]), float(gap[0])

    def errors_m(self) -> np.ndarray:
        """Estimate-truth distance for every estimate that truth samples bracket closely."""
        if not self.truth_track or not self.nav_track:
            return np.empty(0)
        nav = np.asarray(self.nav_track, dtype=float).reshape(-1, 3)
        e, n, gap = _match(*self._truth_arrays(), nav[:, 0])
        ok = gap <= TRUTH_MATCH_GAP_S
        return np.hypot(nav[ok, 1] - e[ok], nav[ok, 2] - n[ok])


def _match(t: np.ndarray, east: np.ndarray, north: np.ndarray, times: np.ndarray):
    """Truth (sorted by time) at ``times``: interpolated inside a bracket, else nearest; and the gap."""
    i = np.clip(np.searchsorted(t, times), 1, max(len(t) - 1, 1))
    if len(t) == 1:
        return np.full(len(times), east[0]), np.full(len(times), north[0]), np.abs(times - t[0])
    t0, t1 = t[i - 1], t[i]
    inside = (times >= t0) & (times <= t1)
    span = np.where(t1 > t0, t1 - t0, 1.0)
    a = np.clip((times - t0) / span, 0.0, 1.0)
    nearest = np.where(np.abs(times - t0) <= np.abs(times - t1), i - 1, i)
    e = np.where(inside, east[i - 1] + a * (east[i] - east[i - 1]), east[nearest])
    n = np.where(inside, north[i - 1] + a * (north[i] - north[i - 1]), north[nearest])
    exact = np.isclose(times, t0) | np.isclose(times, t1)
    gap = np.where(exact, 0.0, np.where(inside, t1 - t0, np.abs(times - t[nearest])))
    return e, n, gap


class MonitorState:
    """Everything the monitor knows, fed by :meth:`ingest` (pure: no Zenoh, no clock of its own)."""

    def __init__(self) -> None:
        self.vehicles: dict[int, Vehicle] = {}
        self.unknown_keys = 0

    def vehicle(self, system_id: int) -> Vehicle:
        if system_id not in self.vehicles:
            self.vehicles[system_id] = Vehicle(system_id)
        return self.vehicles[system_id]

    def ingest(self, key: str, encoding: str, payload: bytes, wall_s: float) -> None:
        where = split_key(key)
        if where is None:
            self.unknown_keys += 1
            return
        system_id, suffix = where
        v = self.vehicle(system_id)
        answer = suffix == PLAN  # a reply of the plan queryable: the route, not a sample of the key
        if answer:
            suffix = ROUTE
        mime, schema = schema_from_encoding(encoding)
        try:
            if schema == ParticleCloudV1.SCHEMA:
                message: Message | ParticleCloudV1 = ParticleCloudV1.from_bytes(payload)
            elif schema in JSON_MESSAGES:
                message = JSON_MESSAGES[schema].from_json_bytes(payload)
            else:
                raise SchemaError(f"unknown schema {schema!r} on {key}")
        except SchemaError as exc:
            v.decode_errors += 1
            log.debug("%s: %s", key, exc)
            return
        if answer:
            if suffix not in v.latest:  # never older than a sample already received
                v.latest[suffix] = message
            return
        v.stats[suffix].add(wall_s, str(encoding))
        v.last_wall_s = wall_s
        v.latest[suffix] = message
        if isinstance(message, NavEstimateV1):
            self._append(v.nav_track, (message.time_s, message.east_m, message.north_m))
        elif isinstance(message, TruthV1):
            self._append(v.truth_track, (message.time_s, message.east_m, message.north_m))

    @staticmethod
    def _append(track: collections.deque, point: tuple[float, float, float]) -> None:
        if track and point[0] < track[-1][0]:
            track.clear()  # time went back: the simulator restarted
        if track and point[0] == track[-1][0]:
            return
        track.append(point)

    def liveliness(self, key: str, present: bool) -> None:
        parts = str(key).split("/")
        if len(parts) == 4 and parts[0] == "lauv" and parts[2] == "alive" and parts[1].isdigit():
            v = self.vehicle(int(parts[1]))
            (v.alive.add if present else v.alive.discard)(parts[3])

    # --- views ----------------------------------------------------------------------------------
    def snapshot(self, now_wall_s: float) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for sid, v in sorted(self.vehicles.items()):
            keys: dict[str, Any] = {}
            for suffix, st in sorted(v.stats.items()):
                msg = v.latest.get(suffix)
                if isinstance(msg, ParticleCloudV1):
                    last: Any = {
                        "time_s": msg.time_s, "count": len(msg.records), "total_particles": msg.total_particles,
                        "weight_sum": float(np.sum(msg.weight, dtype=np.float64)),
                    }
                else:
                    last = msg.to_dict() if msg is not None else None
                keys[suffix] = {
                    "count": st.count, "rate_hz": st.rate_hz(), "age_s": now_wall_s - st.last_wall_s,
                    "encoding": st.encoding, "last": last,
                }
            errors = v.errors_m()
            now_error = None
            nav = v.latest.get(NAV)
            if isinstance(nav, NavEstimateV1):
                m = v.truth_at(nav.time_s)
                if m is not None:
                    now_error = {"error_m": math.hypot(nav.east_m - m[0], nav.north_m - m[1]), "truth_gap_s": m[2]}
            out[str(sid)] = {
                "alive": sorted(v.alive),
                "keys": keys,
                "error_now": now_error,
                "error_rms_m": float(np.sqrt(np.mean(errors**2))) if len(errors) else None,
                "error_max_m": float(np.max(errors)) if len(errors) else None,
                "error_samples": len(errors),
                "decode_errors": v.decode_errors,
                "age_s": now_wall_s - v.last_wall_s if math.isfinite(v.last_wall_s) else None,
            }
        return out

    def render(self, now_wall_s: float) -> str:
        if not self.vehicles:
            return "no vehicle yet (waiting for lauv/**)"
        lines: list[str] = []
        for sid, v in sorted(self.vehicles.items()):
            age = now_wall_s - v.last_wall_s if math.isfinite(v.last_wall_s) else math.nan
            lines.append(f"LAUV {sid}   alive: {', '.join(sorted(v.alive)) or 'none'}   "
                         f"last update {_fmt(age, '.1f')} s ago")
            nav, truth = v.latest.get(NAV), v.latest.get(TRUTH)
            if isinstance(nav, NavEstimateV1):
                lines.append(f"  estimate  t={nav.time_s:9.2f} s  {_latlon(nav.lat_deg, nav.lon_deg)}  "
                             f"E {nav.east_m:9.2f} N {nav.north_m:9.2f} m  hdg {nav.heading_deg:5.1f} deg  "
                             f"depth {_fmt(nav.depth_m, '.1f')} m  u {nav.u_m_s:.2f} m/s")
            else:
                lines.append("  estimate  none yet")
            if isinstance(truth, TruthV1):
                lines.append(f"  truth     t={truth.time_s:9.2f} s  {_latlon(truth.lat_deg, truth.lon_deg)}  "
                             f"E {truth.east_m:9.2f} N {truth.north_m:9.2f} m  hdg {truth.heading_deg:5.1f} deg  "
                             f"depth {truth.depth_m:.1f} m")
            if isinstance(nav, NavEstimateV1):
                acc = (f"  accuracy  2-sigma spread {nav.spread_m:.2f} m, ESS {nav.ess:.0f}/{nav.n_particles} "
                       f"({100 * nav.ess_fraction:.0f} %), localised {'yes' if nav.localised else 'NO'}")
                m = v.truth_at(nav.time_s)
                if m is not None:
                    errors = v.errors_m()
                    rms = float(np.sqrt(np.mean(errors**2))) if len(errors) else math.nan
                    acc += (f"; error {math.hypot(nav.east_m - m[0], nav.north_m - m[1]):.2f} m "
                            f"(truth {'interpolated' if m[2] <= TRUTH_MATCH_GAP_S else 'nearest'}, gap {m[2]:.2f} s), "
                            f"RMS {_fmt(rms, '.2f')} m over {len(errors)}")
                lines.append(acc)
            mission, route = v.latest.get(MISSION), v.latest.get(ROUTE)
            if isinstance(mission, MissionStateV1):
                goal = (f"goal ({mission.goal_east_m:.1f}, {mission.goal_north_m:.1f})"
                        if mission.goal_east_m is not None and mission.goal_north_m is not None else "no goal")
                togo = f", {mission.distance_to_goal_m:.1f} m to go" if mission.distance_to_goal_m is not None else ""
                item = (f"; mission {mission.mission_state}, item {mission.current_item}/{mission.item_count}"
                        if mission.item_count else "")
                if mission.opaque_id is not None:
                    item += f" (id 0x{mission.opaque_id:08x})"
                lines.append(f"  mission   {mission.mode} {'ARMED' if mission.armed else 'disarmed'} {mission.state}; "
                             f"{goal}{togo}{item}")
            if isinstance(route, RouteV1):
                lines.append(f"  route     #{route.route_id} {route.planner}: {len(route.waypoints_en_m)} waypoints, "
                             f"{route.length_m:.1f} m at {_fmt(route.depth_m, '.1f')} m depth")
            sp = v.latest.get(SETPOINT)
            if isinstance(sp, SetpointV1):
                lines.append(f"  setpoint  wp {sp.active_index} ({_fmt(sp.waypoint_east_m, '.1f')}, "
                             f"{_fmt(sp.waypoint_north_m, '.1f')}) {sp.distance_to_waypoint_m:.1f} m away, "
                             f"hdg {sp.desired_heading_deg:.0f} deg, {sp.desired_speed_m_s:.2f} m/s, "
                             f"cross-track {sp.cross_track_m:.2f} m, depth cmd {sp.depth_cmd_m:.1f} m")
            health = v.latest.get(HEALTH)
            if isinstance(health, HealthV1):
                bad = [name for name in ("imu_ok", "compass_ok", "pressure_ok", "sonar_ok", "motors_ok")
                       if not getattr(health, name)]
                lines.append(f"  health    {'OK' if not bad else 'BAD: ' + ', '.join(b[:-3] for b in bad)}; "
                             f"failsafes: {', '.join(health.failsafes) or 'none'}; "
                             f"prearm: {health.prearm_problem or 'ok'}; gps {'yes' if health.gps_ok else 'no'}")
            sonar = v.latest.get(SONAR)
            if isinstance(sonar, SonarV1):
                lines.append(f"  sonar     range {_fmt(sonar.range_m, '.2f')} m, seafloor "
                             f"{_fmt(sonar.seafloor_depth_m, '.2f')} m")
            rates = ", ".join(f"{k} {_fmt(st.rate_hz(), '.1f')} Hz" for k, st in sorted(v.stats.items()))
            errors = f"; decode errors {v.decode_errors}" if v.decode_errors else ""
            lines.append(f"  rates     {rates or 'none'}{errors}")
        return "\n".join(lines)


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None or not math.isfinite(value) else format(value, spec)


def _latlon(lat: float, lon: float) -> str:
    if not (math.isfinite(lat) and math.isfinite(lon)):
        return "lat/lon -"
    return f"{abs(lat):.6f} {'N' if lat >= 0 else 'S'} {abs(lon):.6f} {'E' if lon >= 0 else 'W'}"


DEPTH_LABEL = "seafloor depth (m)"


def _covariance_ellipse(east: float, north: float, cov_ee: float, cov_en: float, cov_nn: float, *, sigmas: float = 2.0):
    """(centre, width, height, angle_deg) of the ``sigmas``-sigma ellipse of a horizontal
    covariance (east/north, m^2); None when it is unknown (NaN) or not a covariance."""
    cov = np.array([[cov_ee, cov_en], [cov_en, cov_nn]], dtype=float)
    if not np.all(np.isfinite(cov)):
        return None
    values, vectors = np.linalg.eigh(cov)
    if values[0] < 0:
        return None
    major = vectors[:, 1]
    angle = math.degrees(math.atan2(major[1], major[0]))
    return (east, north), 2 * sigmas * math.sqrt(values[1]), 2 * sigmas * math.sqrt(values[0]), angle


class SnapshotPlot:
    """The ``--plot`` figure. The map's depth shading and its colorbar are drawn once, at
    construction; :meth:`update` redraws only the vehicles (particles sized by weight, the active
    route and its goal, the true and estimated tracks, the estimate with its 2-sigma ellipse).

    ``bathy``: the map the autopilot flies (``--map``), None for no shading. No pyplot: the
    figure belongs to this object, not to a global state."""

    def __init__(self, bathy=None) -> None:
        from matplotlib.figure import Figure

        self.bathy = bathy
        self.fig = Figure(figsize=(8, 6), dpi=100, layout="constrained")
        self.ax = self.fig.add_subplot()
        self.map_image = None
        self._dynamic: list[Any] = []
        ax = self.ax
        if bathy is not None:
            e0, e1, n0, n1 = bathy.extent_m
            half = bathy.cell_m / 2
            self._extent = (e0 - half, e1 + half, n0 - half, n1 + half)
            self.map_image = ax.imshow(bathy.depth_m, origin="lower", extent=self._extent, cmap="Blues",
                                       alpha=0.8, interpolation="nearest", zorder=0)
            self.fig.colorbar(self.map_image, ax=ax, label=DEPTH_LABEL)
        else:
            self._extent = None
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.set_aspect("equal", adjustable="box")  # the limits _zoom sets are kept
        ax.grid(True, alpha=0.3)

    def _draw(self, artist: Any) -> Any:
        self._dynamic.append(artist)
        return artist

    def update(self, state: MonitorState, *, wall_time: float | None = None) -> None:
        """Redraw the vehicles of ``state`` over the map (what the next :meth:`save` writes)."""
        from matplotlib.patches import Ellipse

        ax = self.ax
        for artist in self._dynamic:
            artist.remove()
        self._dynamic.clear()
        points: list[np.ndarray] = []
        planners: list[str] = []
        many = len(state.vehicles) > 1
        latest_s = None
        for sid, v in sorted(state.vehicles.items()):
            who = f"LAUV {sid}: " if many else ""
            fence = v.latest.get(FENCE)
            if isinstance(fence, FenceV1):
                points.extend(self._draw_fence(fence, who))
            cloud = v.latest.get(PARTICLES)
            if isinstance(cloud, ParticleCloudV1) and len(cloud.records):
                w = cloud.weight.astype(float)
                size = np.clip(3 + 12 * w / max(float(w.mean()), 1e-12), 3, 60)  # uniform weights: 15
                self._draw(ax.scatter(cloud.east_m, cloud.north_m, s=size, alpha=0.4, color="tab:orange",
                                      label=f"{who}particles (size: weight)", linewidths=0, zorder=2))
                points.append(np.column_stack([cloud.east_m, cloud.north_m]).astype(float))
            route = v.latest.get(ROUTE)
            if isinstance(route, RouteV1) and route.waypoints_en_m:
                wp = np.asarray(route.waypoints_en_m, dtype=float).reshape(-1, 2)
                self._draw(ax.plot(wp[:, 0], wp[:, 1], "k--o", ms=3, lw=1, zorder=3,
                                   label=f"{who}route #{route.route_id} ({route.planner} planner)")[0])
                points.append(wp)
                planners.append(route.planner)
            goal = _goal_of(v)
            if goal is not None:
                self._draw(ax.plot(*goal, "*", color="gold", mec="k", ms=14, zorder=5, label=f"{who}goal")[0])
                points.append(np.array([goal]))
            if v.truth_track:
                tr = np.asarray(v.truth_track, dtype=float)
                self._draw(ax.plot(tr[:, 1], tr[:, 2], color="tab:green", lw=1.5, zorder=3,
                                   label=f"{who}true track (simulator)")[0])
                points.append(tr[:, 1:])
            if v.nav_track:
                nv = np.asarray(v.nav_track, dtype=float)
                self._draw(ax.plot(nv[:, 1], nv[:, 2], color="tab:blue", lw=1, zorder=4,
                                   label=f"{who}estimated track")[0])
                points.append(nv[:, 1:])
            nav = v.latest.get(NAV)
            if isinstance(nav, NavEstimateV1):
                latest_s = nav.time_s if latest_s is None else max(latest_s, nav.time_s)
                self._draw(ax.plot(nav.east_m, nav.north_m, "o", color="tab:blue", mec="k", zorder=6,
                                   label=f"{who}estimate now")[0])
                points.append(np.array([[nav.east_m, nav.north_m]]))
                ellipse = _covariance_ellipse(nav.east_m, nav.north_m, nav.cov_ee_m2, nav.cov_en_m2, nav.cov_nn_m2)
                if ellipse is not None:
                    centre, width, height, angle = ellipse
                    self._draw(ax.add_patch(Ellipse(centre, width, height, angle=angle, fill=False, color="tab:blue",
                                                    lw=1.5, zorder=6, label=f"{who}estimate 2-sigma ellipse")))
                    r = max(width, height) / 2
                    points.append(np.array([[nav.east_m - r, nav.north_m - r], [nav.east_m + r, nav.north_m + r]]))
        self._zoom(points)
        handles, labels = ax.get_legend_handles_labels()
        legend = ax.get_legend()
        if legend is not None:
            legend.remove()
        if handles:
            ax.legend(handles, labels, loc="best", fontsize=8)
        where = f"map {self.bathy.name}" if self.bathy is not None else "no map (give --map for the depth shading)"
        route_text = f", {' / '.join(dict.fromkeys(planners))} route" if planners else ", no route yet"
        clock = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(wall_time))
        vehicle_time = f", vehicle time {latest_s:.1f} s" if latest_s is not None else ""
        ax.set_title(f"lauv-monitor snapshot: {where}{route_text}\n{clock}{vehicle_time}", fontsize=10)

    def _draw_fence(self, fence: FenceV1, who: str) -> list[np.ndarray]:
        """The geofences: inclusion shapes green, exclusion zones red and hatched, dashed when
        FENCE_ENABLE is 0 (uploaded but not enforced). Returns their points for the zoom."""
        from matplotlib.patches import Circle, Polygon

        style = dict(lw=1.5, zorder=1, linestyle="-" if fence.enabled else "--")
        state = "" if fence.enabled else " (FENCE_ENABLE 0)"
        drawn: list[np.ndarray] = []
        first = {True: True, False: True}
        for inclusion, polys, circles in ((True, fence.inclusion_polygons_en_m, fence.inclusion_circles_en_m),
                                          (False, fence.exclusion_polygons_en_m, fence.exclusion_circles_en_m)):
            colour = "tab:green" if inclusion else "tab:red"
            kind = "inclusion fence" if inclusion else "exclusion zone"
            extra = dict(fill=False) if inclusion else dict(fill=True, alpha=0.25, hatch="//")
            shapes = [Polygon(np.asarray(p, dtype=float), closed=True) for p in polys]
            shapes += [Circle((e, n), r) for e, n, r in circles]
            for i, patch in enumerate(shapes):
                patch.set(edgecolor=colour, facecolor=colour if not inclusion else "none", **style, **extra)
                if first[inclusion]:
                    patch.set_label(f"{who}{kind}{state}")
                    first[inclusion] = False
                self._draw(self.ax.add_patch(patch))
            drawn += [np.asarray(p, dtype=float) for p in polys]
            # The FENCE_RADIUS circle (300 m by default) must not zoom a 80 m map out to it.
            drawn += [np.array([[e - r, n - r], [e + r, n + r]]) for i, (e, n, r) in enumerate(circles)
                      if not (inclusion and i == fence.radius_circle)]
        return drawn

    def _zoom(self, points: list[np.ndarray]) -> None:
        """Frame what was drawn (with a margin), inside the map; the whole map when nothing was."""
        ax = self.ax
        pts = np.vstack(points) if points else np.zeros((0, 2))
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if not len(pts):
            if self._extent is not None:
                ax.set_xlim(self._extent[0], self._extent[1])
                ax.set_ylim(self._extent[2], self._extent[3])
            return
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        floor = 10.0 * self.bathy.cell_m if self.bathy is not None else 10.0
        pad = 0.15 * max(float(np.max(hi - lo)), floor)
        x0, x1, y0, y1 = lo[0] - pad, hi[0] + pad, lo[1] - pad, hi[1] + pad
        if self._extent is not None:
            e0, e1, n0, n1 = self._extent
            x0, x1 = max(e0, x0), min(e1, x1)
            y0, y1 = max(n0, y0), min(n1, y1)
            if x0 >= x1 or y0 >= y1:  # everything off the map: frame it anyway
                x0, x1, y0, y1 = lo[0] - pad, hi[0] + pad, lo[1] - pad, hi[1] + pad
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)

    def save(self, path: Path) -> None:
        """Write the figure to ``path`` atomically (a viewer never sees a half-written file)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.png")
        self.fig.savefig(tmp)
        os.replace(tmp, path)


def _goal_of(v: Vehicle) -> tuple[float, float] | None:
    """The goal being flown: the mission state's, else the route's."""
    mission, route = v.latest.get(MISSION), v.latest.get(ROUTE)
    if isinstance(mission, MissionStateV1) and mission.goal_east_m is not None and mission.goal_north_m is not None:
        goal = (float(mission.goal_east_m), float(mission.goal_north_m))
    elif isinstance(route, RouteV1) and route.waypoints_en_m:
        goal = (float(route.goal_east_m), float(route.goal_north_m))
    else:
        return None
    return goal if all(math.isfinite(g) for g in goal) else None


def plot_snapshot(state: MonitorState, path: Path, bathy=None) -> None:
    """One map snapshot of ``state`` to ``path`` (:class:`SnapshotPlot`, drawn and saved once)."""
    plot = SnapshotPlot(bathy)
    plot.update(state)
    plot.save(path)


# --- the Zenoh shell ----------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lauv-monitor", description=plain_help(__doc__))
    p.add_argument("--zenoh", dest="zenoh_connect", action="append", metavar="ENDPOINT",
                   help="same as --zenoh-connect")
    add_zenoh_arguments(p, default_connect=(DEFAULT_ENDPOINT,), default_mode="client")
    p.add_argument("--key", default="lauv/**", help="key expression to subscribe to (default lauv/**)")
    p.add_argument("--refresh", type=float, default=1.0, metavar="S", help="console refresh period (default 1 s)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S wall seconds (with --once: how long to listen, default 3)")
    p.add_argument("--once", action="store_true", help="listen for --duration, print one snapshot, exit "
                   "(status 1 if nothing arrived); also queries lauv/*/status, lauv/*/plan, lauv/*/sim/status")
    p.add_argument("--json", action="store_true", help="print snapshots as JSON (one object per line)")
    p.add_argument("--plot", type=Path, metavar="FILE.png", help="also write a map snapshot to FILE.png")
    p.add_argument("--map", metavar="NAME|FILE",
                   help="the map the vehicle flies (the autopilot's --map), drawn under the --plot snapshot "
                        "as depth shading (default: none)")
    p.add_argument("--plot-every", type=float, default=5.0, metavar="S", help="map snapshot period (default 5 s)")
    p.add_argument("--log-level", default="WARNING", type=str.upper,
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="stderr log level (default WARNING)")
    return p


def _query(session: Any, selector: str, timeout_s: float) -> list[dict[str, Any]]:
    out = []
    for reply in session.get(selector, timeout=timeout_s):
        if reply.ok is not None:
            s = reply.ok
            try:
                body: Any = json.loads(s.payload.to_bytes())
            except ValueError:
                body = None
            out.append({"key": str(s.key_expr), "encoding": str(s.encoding), "ok": True, "payload": body})
        else:
            try:
                body = json.loads(reply.err.payload.to_bytes())
            except ValueError:
                body = reply.err.payload.to_bytes().decode("utf-8", "replace")
            out.append({"ok": False, "error": body})
    return out


def run(args: argparse.Namespace, options: Any, bathy: Any = None) -> int:
    """The Zenoh loop; ``bathy``: the map under the --plot snapshot (None: none)."""
    import zenoh

    conf = build_config(options)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        print(f"lauv-monitor: cannot open the Zenoh session ({describe_config(conf)}): {clean_zenoh_error(exc)}; "
              "is the autopilot (or a router) listening there?", file=sys.stderr)
        return 1
    state = MonitorState()
    plot = SnapshotPlot(bathy) if args.plot is not None else None  # the map drawn once, here
    duration = args.duration if args.duration is not None else (3.0 if args.once else None)
    tty = sys.stdout.isatty() and not args.json and not args.once
    try:
        sub = session.declare_subscriber(args.key, zenoh.handlers.RingChannel(8192))
        alive = session.liveliness().declare_subscriber("lauv/*/alive/*", zenoh.handlers.RingChannel(256), history=True)
        start = time.monotonic()
        next_render = start + (args.refresh if not args.once else math.inf)
        next_plot = start + args.plot_every
        # The route is published when it changes (and every 5 s): ask each new vehicle for it.
        asked: set[int] = set()
        plans: list[Any] = []
        while True:
            now = time.monotonic()
            handled = 0
            while (sample := alive.try_recv()) is not None:
                state.liveliness(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            while handled < 10_000 and (sample := sub.try_recv()) is not None:
                state.ingest(str(sample.key_expr), str(sample.encoding), sample.payload.to_bytes(), now)
                handled += 1
            for sid in set(state.vehicles) - asked:
                asked.add(sid)
                plans.append(session.get(f"lauv/{sid}/plan", zenoh.handlers.FifoChannel(4), timeout=2.0))
            for handler in list(plans):
                try:
                    while (reply := handler.try_recv()) is not None:
                        if reply.ok is not None:
                            s = reply.ok
                            state.ingest(str(s.key_expr), str(s.encoding), s.payload.to_bytes(), now)
                except zenoh.ZError:  # the query is complete: its channel is closed
                    plans.remove(handler)
            if duration is not None and now - start >= duration:
                break
            if now >= next_render:
                _emit(state, now, args.json, tty)
                next_render = now + args.refresh
            if plot is not None and now >= next_plot:
                plot.update(state)
                plot.save(args.plot)
                next_plot = now + args.plot_every
            if handled == 0:
                time.sleep(0.02)
        now = time.monotonic()
        if plot is not None:
            plot.update(state)
            plot.save(args.plot)
        if args.once:
            snap = {"vehicles": state.snapshot(now), "duration_s": now - start,
                    "status": _query(session, "lauv/*/status", 2.0),
                    "plan": _query(session, "lauv/*/plan", 2.0),
                    "sim_status": _query(session, "lauv/*/sim/status", 2.0)}
            print(json.dumps(snap) if args.json else state.render(now), flush=True)
            return 0 if state.vehicles else 1
        _emit(state, now, args.json, tty)
        return 0
    finally:
        session.close()


def _emit(state: MonitorState, now: float, as_json: bool, tty: bool) -> None:
    if as_json:
        print(json.dumps({"vehicles": state.snapshot(now)}), flush=True)
    elif tty:
        print("\x1b[H\x1b[2J" + state.render(now), flush=True)  # redraw in place
    else:
        print(state.render(now) + "\n", flush=True)


def cli(argv: Sequence[str] | None = None) -> None:
    """Console entry point ``lauv-monitor``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(stream=sys.stderr, level=args.log_level, format="%(levelname)s %(name)s: %(message)s")
    if args.refresh <= 0 or args.plot_every <= 0 or (args.duration is not None and args.duration < 0):
        parser.error("--refresh and --plot-every must be > 0, --duration >= 0")
    try:
        options = options_from_args(args)
        if not options.enabled:
            parser.error("--no-zenoh: the monitor has nothing to do without Zenoh")
        build_config(options)  # a bad endpoint or config file: one clear error now
    except TelemetryConfigError as exc:
        parser.error(str(exc))
    bathy = None
    if args.plot is not None and args.map is not None:
        from mission.bathymetry import MapError
        from mission.maps import load_map

        try:
            bathy = load_map(args.map)
        except (MapError, OSError) as exc:
            parser.error(f"--map: {exc}")
    elif args.plot is not None:
        print("lauv-monitor: no --map: the --plot snapshot has no depth shading (give the autopilot's --map)",
              file=sys.stderr)
    try:
        status = run(args, options, bathy)
    except KeyboardInterrupt:
        status = 0
    sys.exit(status)


if __name__ == "__main__":
    cli()
