"""Domain objects -> telemetry messages, for the wiring in the service and the simulator.

Duck-typed on purpose: this package imports neither ``autopilot`` nor ``sim_vehicle`` (the
processes depend on telemetry, not the reverse). Each function names the attributes it reads:

- ``NavEstimate`` (autopilot.localizer): east_m, north_m, theta_rad, u_m_s, v_m_s,
  covariance_en_m2, theta_sigma_rad, ess, ess_fraction, spread_m, localised;
- ``PlannedRoute`` (autopilot.planner): waypoints_en_m, length_m, planner;
- ``GuidanceOutput`` (autopilot.guidance): desired_theta_rad, desired_speed_m_s, cross_track_m,
  distance_to_waypoint_m, active_index, finished, thrust_n, yaw_torque_n_m;
- ``TruthState`` (mission.hil_codec) / ``LauvState`` (sim_vehicle.dynamics).

A ``georef`` is anything with ``to_geodetic(east_m, north_m) -> (lat_deg, lon_deg)``, e.g. the
``BathymetryMap``. These run on the control loop's thread, so each is a handful of float
conversions; call them only when :meth:`TelemetryPublisher.due` says the key is due.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from telemetry.schemas import (
    FenceV1,
    HealthV1,
    MissionStateV1,
    NavEstimateV1,
    ParticleCloudV1,
    RouteV1,
    SetpointV1,
    SonarV1,
    TruthV1,
)

__all__ = [
    "heading_deg_from_theta",
    "nav_message",
    "particle_message",
    "route_message",
    "empty_route_message",
    "setpoint_message",
    "MISSION_STATES",
    "mission_state",
    "mission_message",
    "health_message",
    "sonar_message",
    "truth_message",
    "truth_message_from_state",
]


class Georef(Protocol):
    def to_geodetic(self, east_m: Any, north_m: Any) -> tuple[Any, Any]: ...


def heading_deg_from_theta(theta_rad: float) -> float:
    """The paper's theta (from east, counter-clockwise) -> heading from north, clockwise, [0, 360)."""
    return (90.0 - math.degrees(theta_rad)) % 360.0


def _latlon(georef: Georef, east_m: float, north_m: float) -> tuple[float, float]:
    lat, lon = georef.to_geodetic(east_m, north_m)
    return float(lat), float(lon)


def _opt(value: float | None) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


def nav_message(estimate: Any, *, time_s: float, georef: Georef, depth_m: float, n_particles: int) -> NavEstimateV1:
    cov = np.asarray(estimate.covariance_en_m2, dtype=float)
    east, north = float(estimate.east_m), float(estimate.north_m)
    lat, lon = _latlon(georef, east, north)
    return NavEstimateV1(
        time_s=float(time_s),
        lat_deg=lat,
        lon_deg=lon,
        east_m=east,
        north_m=north,
        depth_m=float(depth_m),
        heading_deg=heading_deg_from_theta(float(estimate.theta_rad)),
        theta_rad=float(estimate.theta_rad),
        u_m_s=float(estimate.u_m_s),
        v_m_s=float(estimate.v_m_s),
        cov_ee_m2=float(cov[0, 0]),
        cov_en_m2=float(cov[0, 1]),
        cov_nn_m2=float(cov[1, 1]),
        theta_sigma_rad=float(estimate.theta_sigma_rad),
        spread_m=float(estimate.spread_m),
        ess=float(estimate.ess),
        ess_fraction=float(estimate.ess_fraction),
        n_particles=int(n_particles),
        localised=bool(estimate.localised),
    )


def particle_message(
    particles: np.ndarray, log_weights: np.ndarray, *, time_s: float, max_points: int = 200
) -> ParticleCloudV1:
    """From the filter's [D, M] state block (rows 0 = east, 1 = north) and its log-weights.

    Copies: the filter updates its arrays in place on the next step."""
    return ParticleCloudV1.from_arrays(
        time_s=time_s, east_m=particles[0], north_m=particles[1], log_weights=log_weights, max_points=max_points
    )


def route_message(
    route: Any,
    *,
    time_s: float,
    route_id: int,
    georef: Georef,
    depth_m: float,
    goal_en_m: Sequence[float] | None = None,
    reason: str = "",
) -> RouteV1:
    wps = np.asarray(route.waypoints_en_m, dtype=float).reshape(-1, 2)
    lat, lon = georef.to_geodetic(wps[:, 0], wps[:, 1])
    lat = np.atleast_1d(np.asarray(lat, dtype=float))
    lon = np.atleast_1d(np.asarray(lon, dtype=float))
    goal = goal_en_m if goal_en_m is not None else wps[-1]
    via = getattr(route, "via_en_m", None)
    return RouteV1(
        time_s=float(time_s),
        route_id=int(route_id),
        planner=str(route.planner),
        length_m=float(route.length_m),
        depth_m=float(depth_m),
        goal_east_m=float(goal[0]),
        goal_north_m=float(goal[1]),
        waypoints_en_m=tuple((float(e), float(n)) for e, n in wps),
        waypoints_latlon_deg=tuple((float(a), float(b)) for a, b in zip(lat, lon, strict=True)),
        reason=reason,
        via_east_m=float(via[0]) if via is not None else math.nan,
        via_north_m=float(via[1]) if via is not None else math.nan,
    )


def empty_route_message(*, time_s: float, route_id: int) -> RouteV1:
    """"No route any more" (goal dropped, failsafe): planner "none", no waypoints."""
    return RouteV1(
        time_s=float(time_s), route_id=int(route_id), planner="none", length_m=0.0, depth_m=math.nan,
        goal_east_m=math.nan, goal_north_m=math.nan, waypoints_en_m=(), waypoints_latlon_deg=(),
    )


def setpoint_message(
    guidance: Any, *, time_s: float, waypoint_en_m: Sequence[float] | None, depth_cmd_m: float
) -> SetpointV1:
    wp = waypoint_en_m if waypoint_en_m is not None else (math.nan, math.nan)
    return SetpointV1(
        time_s=float(time_s),
        active_index=int(guidance.active_index),
        waypoint_east_m=float(wp[0]),
        waypoint_north_m=float(wp[1]),
        desired_heading_deg=heading_deg_from_theta(float(guidance.desired_theta_rad)),
        desired_speed_m_s=float(guidance.desired_speed_m_s),
        depth_cmd_m=float(depth_cmd_m),
        cross_track_m=float(guidance.cross_track_m),
        distance_to_waypoint_m=float(guidance.distance_to_waypoint_m),
        thrust_n=float(guidance.thrust_n),
        yaw_torque_n_m=float(guidance.yaw_torque_n_m),
        finished=bool(guidance.finished),
    )


MISSION_STATES = ("disarmed", "manual", "holding", "following", "goal_reached", "surfacing", "failsafe")


def mission_state(
    *, armed: bool, mode: str, following: bool, has_goal: bool, failsafe: bool = False
) -> str:
    """The ``state`` word of MissionState.v1 (one of :data:`MISSION_STATES`).

    ``failsafe`` wins (a failsafe forced SURFACE); then disarmed; SURFACE = surfacing; MANUAL;
    following a route; a goal that is no longer followed in GUIDED = goal_reached; else holding
    (GUIDED/AUTO without a goal: zero thrust at the commanded depth).
    """
    if failsafe:
        return "failsafe"
    if not armed:
        return "disarmed"
    if mode == "SURFACE":
        return "surfacing"
    if mode == "MANUAL":
        return "manual"
    if following:
        return "following"
    if has_goal and mode == "GUIDED":
        return "goal_reached"
    return "holding"


def mission_message(
    *,
    time_s: float,
    state: str,
    mode: str,
    armed: bool,
    goal_en_m: Sequence[float] | None = None,
    goal_depth_m: float | None = None,
    estimate_en_m: Sequence[float] | None = None,
    current_item: int = -1,
    item_count: int = 0,
    mission_state: str = "none",
    opaque_id: int | None = None,
) -> MissionStateV1:
    distance = None
    if goal_en_m is not None and estimate_en_m is not None:
        distance = _opt(math.dist(tuple(map(float, goal_en_m)), tuple(map(float, estimate_en_m))))
    return MissionStateV1(
        time_s=float(time_s),
        state=str(state),
        mode=str(mode),
        armed=bool(armed),
        current_item=int(current_item),
        item_count=int(item_count),
        mission_state=str(mission_state),
        opaque_id=None if opaque_id is None else int(opaque_id),
        goal_east_m=_opt(goal_en_m[0]) if goal_en_m is not None else None,
        goal_north_m=_opt(goal_en_m[1]) if goal_en_m is not None else None,
        goal_depth_m=_opt(goal_depth_m),
        distance_to_goal_m=distance,
    )


def health_message(
    health: Any,
    *,
    time_s: float,
    sim_lost: bool,
    gcs_lost: bool,
    prearm_problem: str | None,
    comm_errors: int = 0,
    sim_frames: int = 0,
    sim_retransmissions: int = 0,
    nav_diverged: bool = False,
    nis_mean: float = math.nan,
    envelope: Any = None,
) -> HealthV1:
    """From a ``SensorHealth``-like record (imu, compass, pressure, gps, sonar, localised,
    prearm_ok, motors), the link flags, the navigation filter's divergence state and the safety
    envelope's state (an ``autopilot.envelope.EnvelopeStatus``-like record, or None)."""
    breached = tuple(getattr(envelope, "breached", ()) or ())
    failsafes = tuple(
        name for name, on in (("sim_lost", sim_lost), ("gcs_lost", gcs_lost), ("nav_diverged", nav_diverged)) if on
    ) + tuple(f"envelope_{limit}" for limit in breached)
    clearance = float(getattr(envelope, "fence_clearance_m", math.nan))
    return HealthV1(
        time_s=float(time_s),
        sim_link_ok=not sim_lost,
        gcs_link_ok=not gcs_lost,
        imu_ok=bool(health.imu),
        compass_ok=bool(health.compass),
        pressure_ok=bool(health.pressure),
        gps_ok=bool(health.gps),
        sonar_ok=bool(health.sonar),
        localised=bool(health.localised),
        prearm_ok=bool(health.prearm_ok),
        motors_ok=bool(health.motors),
        prearm_problem=prearm_problem,
        failsafes=failsafes,
        comm_errors=int(comm_errors),
        sim_frames=int(sim_frames),
        sim_retransmissions=int(sim_retransmissions),
        diverged=bool(nav_diverged),
        nis_mean=float(nis_mean),
        envelope_breached=breached,
        envelope_predicted=tuple(getattr(envelope, "predicted", ()) or ()),
        predicted_in_s=float(getattr(envelope, "predicted_in_s", math.nan)),
        fence_enabled=bool(getattr(envelope, "fence_enabled", False)),
        fence_breach_count=int(getattr(envelope, "breach_count", 0)),
        fence_clearance_m=clearance if math.isfinite(clearance) else math.nan,
        fence_weight_outside=float(getattr(envelope, "weight_outside", math.nan)) if math.isfinite(clearance)
        else math.nan,
    )


def fence_message(fence: Any, *, time_s: float, enabled: bool, max_depth_m: float | None, margin_m: float,
                  radius_circle: int = -1) -> FenceV1:
    """From a ``LocalGeofence``-like record (its four tuples of shapes), or None for none."""
    def rings(polys) -> tuple:
        return tuple(tuple((float(e), float(n)) for e, n in np.asarray(p, dtype=float).reshape(-1, 2)) for p in polys)

    def circles(cs) -> tuple:
        return tuple((float(e), float(n), float(r)) for e, n, r in cs)

    return FenceV1(
        time_s=float(time_s),
        enabled=bool(enabled),
        inclusion_polygons_en_m=rings(getattr(fence, "inclusion_polygons_en_m", ())),
        exclusion_polygons_en_m=rings(getattr(fence, "exclusion_polygons_en_m", ())),
        inclusion_circles_en_m=circles(getattr(fence, "inclusion_circles_en_m", ())),
        exclusion_circles_en_m=circles(getattr(fence, "exclusion_circles_en_m", ())),
        radius_circle=int(radius_circle),
        max_depth_m=None if max_depth_m is None else float(max_depth_m),
        margin_m=float(margin_m),
    )


def sonar_message(*, time_s: float, range_m: float, depth_m: float, max_range_m: float) -> SonarV1:
    r = _opt(range_m)
    d = float(depth_m)
    return SonarV1(
        time_s=float(time_s),
        range_m=r,
        depth_m=d,
        seafloor_depth_m=(d + r) if (r is not None and math.isfinite(d)) else None,
        max_range_m=float(max_range_m),
    )


def truth_message(truth: Any) -> TruthV1:
    """From a ``TruthState`` (it carries its time, lat/lon and local position)."""
    theta = float(truth.theta_rad)
    return TruthV1(
        time_s=float(truth.time_s),
        lat_deg=float(truth.lat_deg),
        lon_deg=float(truth.lon_deg),
        east_m=float(truth.east_m),
        north_m=float(truth.north_m),
        depth_m=float(truth.depth_m),
        heading_deg=heading_deg_from_theta(theta),
        theta_rad=theta,
        u_m_s=float(truth.u_m_s),
        v_m_s=float(truth.v_m_s),
        r_rad_s=float(truth.r_rad_s),
        water_speed_m_s=float(truth.water_speed_m_s),
    )


def truth_message_from_state(
    state: Any, *, time_s: float, georef: Georef, current_east_m_s: float = 0.0, current_north_m_s: float = 0.0
) -> TruthV1:
    """From a ``LauvState`` (water-relative u, v) at ``time_s``: the ground velocity on the body
    axes adds the water current, as HIL_STATE_QUATERNION's truth does."""
    theta = float(state.theta_rad)
    c, s = math.cos(theta), math.sin(theta)
    u_w, v_w = float(state.u_m_s), float(state.v_m_s)
    u = u_w + c * current_east_m_s + s * current_north_m_s
    v = v_w - s * current_east_m_s + c * current_north_m_s
    east, north = float(state.east_m), float(state.north_m)
    lat, lon = _latlon(georef, east, north)
    return TruthV1(
        time_s=float(time_s),
        lat_deg=lat,
        lon_deg=lon,
        east_m=east,
        north_m=north,
        depth_m=float(state.depth_m),
        heading_deg=heading_deg_from_theta(theta),
        theta_rad=theta,
        u_m_s=u,
        v_m_s=v,
        r_rad_s=float(state.r_rad_s),
        water_speed_m_s=math.hypot(u_w, v_w),
    )
