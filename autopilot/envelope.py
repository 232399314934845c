"""The safety envelope: fences and limits judged with the filter's uncertainty (sans-I/O).

A fence is breached when the VEHICLE might be beyond it, not only the estimate: the filter says
where the vehicle is to within its cloud, so the envelope asks the cloud.

Limits (each off unless enabled; ``FENCE_*`` are ArduSub's names, ``ENV_*`` this vehicle's):

- **depth fence** (FENCE_TYPE bit 8, FENCE_ALT_MIN = -max depth, ArduSub's "maximum depth"):
  the pressure sensor's depth against the limit (a measured quantity: no cloud involved);
- **horizontal fences**: the uploaded inclusion/exclusion polygons and circles (FENCE_TYPE bit
  4) and a circle of FENCE_RADIUS around home (bit 2). Breached when EITHER the filter's
  k-sigma ellipse (k = FENCE_SIGMA, from the 2x2 covariance) reaches beyond the allowed area's
  boundary, OR more than FENCE_PART_FRAC of the particle weight is beyond it. The ellipse rule
  is the Gaussian reading of the cloud; the weight rule catches what a covariance hides (a
  cloud split in two modes, one of them across a boundary);
- **minimum altitude** (ENV_MIN_ALT): the sonar's range to the seafloor when it has a return;
  without one, the map's depth under each particle minus the vehicle's depth, breached when
  more than FENCE_PART_FRAC of the weight is below the limit;
- **mission time** (ENV_MAX_TIME): simulation seconds since arming.

Hysteresis: a limit is breached at once (acting late is the failure that matters) and clears
only after its measure has been back inside by ``clear_margin_m`` (and the weight beyond below
half its threshold) for ``clear_after_s``; one breach is one episode: one action, one CRITICAL
text, one count in FENCE_STATUS.breach_count.

Prediction (FENCE_PRED_S): the cloud is moved along the active route at the current speed
over ground (its shape kept) and the same rules are applied every ``predict_step_s`` up to the
horizon; the first time they fail is "breach predicted in N s". It can only predict what the
filter knows: a water current the vehicle does not sense pushes the true vehicle off the route
while the cloud is projected along it, so a drift towards a fence is seen only as the cloud
itself moves (the k-sigma rule then fires with the cloud's own margin), never ahead of time.
Prediction warns; it does not act.

Actions (FENCE_ACTION, ENV_ALT_ACTION, ENV_TIME_ACTION) use ArduPilot's FENCE_ACTION numbers
where this vehicle can do the same thing (:class:`EnvelopeAction`); ArduSub itself only reports
fence breaches (its fence_check has the actions commented out).

Pure logic: numbers and arrays in, a :class:`EnvelopeStep` out; the service acts and speaks.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from mission.fence_geometry import LocalGeofence

__all__ = [
    "ACTION_CODES",
    "EnvelopeAction",
    "EnvelopeEvent",
    "EnvelopeInput",
    "EnvelopeMonitor",
    "EnvelopeParams",
    "EnvelopeStatus",
    "EnvelopeStep",
    "EventKind",
    "FENCE_TYPE_ALT_MAX",
    "FENCE_TYPE_ALT_MIN",
    "FENCE_TYPE_CIRCLE",
    "FENCE_TYPE_POLYGON",
    "Limit",
    "ellipse_points_en_m",
    "planning_margin_m",
    "project_along_route",
]

# FENCE_TYPE bits (ArduPilot's AC_Fence).
FENCE_TYPE_ALT_MAX = 1  # maximum altitude: not supported (a surfacing AUV would breach it every dive)
FENCE_TYPE_CIRCLE = 2  # FENCE_RADIUS around home
FENCE_TYPE_POLYGON = 4  # the uploaded inclusion/exclusion polygons and circles
FENCE_TYPE_ALT_MIN = 8  # FENCE_ALT_MIN: for ArduSub the maximum depth

ELLIPSE_POINTS = 48  # points on the k-sigma ellipse (chord error 0.2 % of its radius)
MAX_PARTICLES_EVALUATED = 4000  # the weight rule on a stride subsample beyond this (std error < 0.3 %)
MAX_PARTICLES_PREDICTED = 500


class EnvelopeAction(enum.IntEnum):
    """What a breach does, numbered as ArduPilot's FENCE_ACTION where the meaning is the same."""

    REPORT = 0  # ArduPilot 0 "Report Only": a CRITICAL STATUSTEXT, nothing else
    RTL = 1  # ArduPilot 1 "RTL or Land": GUIDED to the nearest rally point (home if none); surface if no route
    SURFACE = 2  # ArduPilot 2 "Always Land": a submarine lands at the surface (NAV_LAND is SURFACE here)
    HOLD = 4  # ArduPilot (Copter) 4 "Brake or Land": stop (zero thrust) at the commanded depth


ACTION_CODES = tuple(int(a) for a in EnvelopeAction)


class Limit(enum.Enum):
    DEPTH = "depth"
    FENCE = "fence"  # the horizontal fences (polygons, circles, FENCE_RADIUS)
    ALTITUDE = "altitude"
    TIME = "time"


class EventKind(enum.Enum):
    BREACH = "breach"
    PREDICTED = "predicted"
    CLEARED = "cleared"


@dataclass(frozen=True, kw_only=True)
class EnvelopeParams:
    """The envelope's settings (tuning.envelope_params builds them from the FENCE_* / ENV_* table)."""

    fence_enabled: bool = False  # FENCE_ENABLE: the fences (depth, horizontal); ENV_* limits have their own 0 = off
    fence_types: int = FENCE_TYPE_CIRCLE | FENCE_TYPE_POLYGON | FENCE_TYPE_ALT_MIN  # FENCE_TYPE
    fence_action: int = int(EnvelopeAction.RTL)  # FENCE_ACTION (ArduPilot's default: RTL or Land)
    max_depth_m: float = 100.0  # -FENCE_ALT_MIN
    radius_m: float = 300.0  # FENCE_RADIUS (ArduPilot's default)
    margin_m: float = 2.0  # FENCE_MARGIN: routes keep at least this far from fences
    sigma_k: float = 2.0  # FENCE_SIGMA: the k of the k-sigma ellipse
    # FENCE_PART_FRAC: a Gaussian cloud whose 2-sigma ellipse just touches a straight boundary has
    # 2.3 % of its weight beyond it, so at the defaults the two rules agree on a Gaussian cloud.
    particle_fraction: float = 0.025
    predict_s: float = 30.0  # FENCE_PRED_S (0 = no prediction)
    min_altitude_m: float = 0.0  # ENV_MIN_ALT (0 = off)
    altitude_action: int = int(EnvelopeAction.SURFACE)  # ENV_ALT_ACTION
    max_time_s: float = 0.0  # ENV_MAX_TIME (0 = off)
    time_action: int = int(EnvelopeAction.RTL)  # ENV_TIME_ACTION
    clear_margin_m: float = 1.0  # a breach clears this far back inside ...
    clear_after_s: float = 2.0  # ... held this long (simulation time)
    fence_period_s: float = 0.2  # the horizontal and altitude rules at most this often (sim time)
    predict_period_s: float = 1.0
    predict_step_s: float = 1.0

    def __post_init__(self) -> None:
        def check(ok: bool, name: str, rule: str) -> None:
            if not ok:
                raise ValueError(f"{name} must be {rule}, got {getattr(self, name)!r}")

        for name in ("fence_action", "altitude_action", "time_action"):
            check(getattr(self, name) in ACTION_CODES, name,
                  "one of 0 report, 1 RTL (rally point, home) or surface, 2 surface, 4 hold")
        check(isinstance(self.fence_types, int) and 0 <= self.fence_types <= 15, "fence_types", "a bitmask 0..15")
        for name in ("max_depth_m", "radius_m", "sigma_k", "predict_s", "min_altitude_m", "max_time_s",
                     "margin_m", "clear_margin_m", "clear_after_s"):
            value = getattr(self, name)
            check(math.isfinite(value) and value >= 0, name, "a finite number >= 0")
        check(0.0 <= self.particle_fraction <= 1.0, "particle_fraction", "in [0, 1]")
        for name in ("fence_period_s", "predict_period_s", "predict_step_s"):
            value = getattr(self, name)
            check(math.isfinite(value) and value > 0, name, "a finite number > 0")

    def has(self, fence_type: int) -> bool:
        return self.fence_enabled and bool(self.fence_types & fence_type)


def planning_margin_m(params: EnvelopeParams, *, hazard_margin_m: float, position_sigma_m: float) -> float:
    """How far a route keeps from every fence: max(hazard margin, FENCE_MARGIN, k x sigma),
    with sigma the position error expected where the route is flown (1 sigma, m)."""
    sigma = position_sigma_m if math.isfinite(position_sigma_m) else 0.0
    return max(float(hazard_margin_m), params.margin_m, params.sigma_k * sigma)


@dataclass(frozen=True, kw_only=True, eq=False)
class EnvelopeInput:
    """One look at the vehicle. Positions in the map's east/north metres; times simulation s."""

    time_s: float
    armed: bool
    depth_m: float  # the pressure sensor's
    sonar_range_m: float = math.nan  # NaN: no return
    mean_en_m: tuple[float, float] | None = None  # the estimate (None before the first fix)
    covariance_en_m2: np.ndarray | None = None  # 2x2
    particles_en_m: np.ndarray | None = None  # (M, 2), optional: the weight rule needs them
    weights: np.ndarray | None = None  # (M,), normalised or not
    speed_m_s: float = 0.0  # over ground, for the prediction
    depth_rate_m_s: float = 0.0  # positive down
    route_en_m: np.ndarray | None = None  # the active route's waypoints (W, 2), None when not following
    route_depth_m: float | None = None
    home_en_m: tuple[float, float] | None = None
    armed_since_s: float | None = None


@dataclass(frozen=True, kw_only=True)
class EnvelopeEvent:
    kind: EventKind
    limit: Limit
    text: str  # for the operator (the service adds what it did)
    action: EnvelopeAction = EnvelopeAction.REPORT  # BREACH only
    predicted_in_s: float = math.nan  # PREDICTED only


@dataclass(frozen=True, kw_only=True)
class EnvelopeStatus:
    """What telemetry reports (FENCE_STATUS, SYS_STATUS GEOFENCE, the Zenoh health record)."""

    fence_enabled: bool = False  # FENCE_ENABLE and at least one fence type to watch
    breached: tuple[str, ...] = ()  # Limit values in breach now
    breach_count: int = 0  # breach episodes of the fences (depth, altitude, horizontal) since start
    breach_type: int = 0  # MAVLink FENCE_BREACH of the latest: 0 none, 1 min alt (depth/altitude), 3 boundary
    breach_time_s: float = math.nan  # simulation time of the latest
    predicted: tuple[str, ...] = ()  # limits with a breach predicted within FENCE_PRED_S
    predicted_in_s: float = math.nan  # the soonest
    fence_clearance_m: float = math.inf  # the k-sigma ellipse's signed distance to the fences (< 0 = beyond)
    weight_outside: float = 0.0  # particle weight beyond the fences

    @property
    def fence_breached(self) -> bool:
        """A fence (not the time limit) is breached: what SYS_STATUS's GEOFENCE health says."""
        return any(b != Limit.TIME.value for b in self.breached)


@dataclass(frozen=True)
class EnvelopeStep:
    events: tuple[EnvelopeEvent, ...] = ()


def ellipse_points_en_m(mean_en_m, covariance_en_m2, k: float, n: int = ELLIPSE_POINTS) -> np.ndarray:
    """(n, 2) points on the k-sigma ellipse of a 2x2 covariance (eigen-decomposed: robust to a
    covariance that is only positive semi-definite)."""
    cov = np.asarray(covariance_en_m2, dtype=np.float64).reshape(2, 2)
    cov = 0.5 * (cov + cov.T)
    values, vectors = np.linalg.eigh(cov)
    axes = vectors * np.sqrt(np.clip(values, 0.0, None))[None, :]  # columns: semi-axes for k = 1
    angles = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    unit = np.stack([np.cos(angles), np.sin(angles)])  # (2, n)
    return np.asarray(mean_en_m, dtype=np.float64)[None, :] + k * (axes @ unit).T


def project_along_route(route_en_m: np.ndarray, position_en_m, distances_m: np.ndarray) -> np.ndarray:
    """Points ``distances_m`` ahead along the route from the point nearest ``position_en_m``
    (clamped at the route's end): (len(distances_m), 2)."""
    wp = np.asarray(route_en_m, dtype=np.float64).reshape(-1, 2)
    p = np.asarray(position_en_m, dtype=np.float64)
    if len(wp) == 1:
        return np.repeat(wp, len(distances_m), axis=0)
    a, b = wp[:-1], wp[1:]
    ab = b - a
    seg_len = np.hypot(ab[:, 0], ab[:, 1])
    t = np.clip(((p - a) * ab).sum(axis=1) / np.maximum(seg_len**2, 1e-12), 0.0, 1.0)
    nearest = a + t[:, None] * ab
    i = int(np.argmin(np.hypot(*(nearest - p).T)))
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    s = np.clip(cum[i] + t[i] * seg_len[i] + np.asarray(distances_m, dtype=np.float64), 0.0, cum[-1])
    j = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg_len) - 1)
    frac = np.where(seg_len[j] > 0, (s - cum[j]) / np.maximum(seg_len[j], 1e-12), 0.0)
    return a[j] + frac[:, None] * ab[j]


@dataclass
class _LimitState:
    breached: bool = False
    clear_since_s: float = math.nan
    predicted: bool = False
    predicted_in_s: float = math.nan
    unpredicted_since_s: float = math.nan


def _weighted_fraction(mask: np.ndarray, weights: np.ndarray) -> float:
    total = float(weights.sum())
    return float(weights[mask].sum()) / total if total > 0 else float(mask.mean())


def _subsample(n: int, limit: int) -> slice:
    return slice(None) if n <= limit else slice(None, None, int(math.ceil(n / limit)))


class EnvelopeMonitor:
    """Breach and prediction state per limit, with hysteresis (see the module docstring)."""

    def __init__(self, params: EnvelopeParams = EnvelopeParams(), *, bathymetry=None) -> None:
        """``bathymetry``: the map the altitude rule reads under the cloud when the sonar has no
        return (None: that rule is off)."""
        self.params = params
        self._bathymetry = bathymetry
        self._fence: LocalGeofence | None = None
        self._states = {limit: _LimitState() for limit in Limit}
        self._breach_count = 0
        self._breach_type = 0
        self._breach_time_s = math.nan
        self._next_fence_s = -math.inf
        self._next_predict_s = -math.inf
        self._clearance_m = math.inf
        self._weight_outside = 0.0

    # --- configuration -----------------------------------------------------------------------
    def set_params(self, params: EnvelopeParams) -> None:
        self.params = params
        self._next_fence_s = self._next_predict_s = -math.inf  # judge again with them at once

    def set_fence(self, fence: LocalGeofence | None) -> None:
        """The uploaded polygons/circles (None or an empty fence: none)."""
        self._fence = fence if fence is not None and not fence.empty else None
        self._next_fence_s = self._next_predict_s = -math.inf

    def horizontal_fence(self, home_en_m: tuple[float, float] | None) -> LocalGeofence | None:
        """The fences the horizontal rules use now: the uploaded shapes (FENCE_TYPE 4) and the
        FENCE_RADIUS circle around home (FENCE_TYPE 2, once home is known); None if neither."""
        p = self.params
        fence = self._fence if p.has(FENCE_TYPE_POLYGON) else None
        if p.has(FENCE_TYPE_CIRCLE) and home_en_m is not None and p.radius_m > 0:
            circle = (float(home_en_m[0]), float(home_en_m[1]), p.radius_m)
            fence = (fence or LocalGeofence()).with_circle(circle)
        return fence

    # --- state ---------------------------------------------------------------------------------
    def status(self) -> EnvelopeStatus:
        p = self.params
        watched = p.fence_enabled and bool(p.fence_types & (FENCE_TYPE_CIRCLE | FENCE_TYPE_POLYGON | FENCE_TYPE_ALT_MIN))
        predicted = [(lim, s.predicted_in_s) for lim, s in self._states.items() if s.predicted]
        return EnvelopeStatus(
            fence_enabled=watched,
            breached=tuple(lim.value for lim, s in self._states.items() if s.breached),
            breach_count=self._breach_count,
            breach_type=self._breach_type,
            breach_time_s=self._breach_time_s,
            predicted=tuple(lim.value for lim, _ in predicted),
            predicted_in_s=min((t for _, t in predicted), default=math.nan),
            fence_clearance_m=self._clearance_m,
            weight_outside=self._weight_outside,
        )

    def wants_cloud(self, time_s: float) -> bool:
        """Whether :meth:`update` at this time will look at the cloud (estimate, covariance,
        particles): the caller may leave them out otherwise (they cost a pass over the particles)."""
        return time_s >= self._next_fence_s or (self.params.predict_s > 0 and time_s >= self._next_predict_s)

    def breached(self, limit: Limit) -> bool:
        return self._states[limit].breached

    def reset(self) -> None:
        """Disarmed: every episode ends (the counters stay)."""
        for limit in Limit:
            self._states[limit] = _LimitState()
        self._clearance_m = math.inf
        self._weight_outside = 0.0

    # --- the step ------------------------------------------------------------------------------
    def update(self, x: EnvelopeInput) -> EnvelopeStep:
        """Judge every limit on this look (cheap ones each call, the cloud's at most every
        ``fence_period_s`` and the prediction every ``predict_period_s`` of simulation time)."""
        if not x.armed:
            if any(s.breached or s.predicted for s in self._states.values()):
                self.reset()
            return EnvelopeStep()
        p = self.params
        events: list[EnvelopeEvent] = []
        t = x.time_s
        # Depth: measured, every call (a depth breach must act within a frame).
        if p.has(FENCE_TYPE_ALT_MIN) and math.isfinite(x.depth_m):
            over = x.depth_m - p.max_depth_m
            self._judge(events, Limit.DEPTH, t, breach=over > 0, clear=over <= -p.clear_margin_m,
                        text=f"depth {x.depth_m:.1f} m below the depth fence of {p.max_depth_m:g} m "
                             f"(FENCE_ALT_MIN {-p.max_depth_m:g})", action=p.fence_action)
        elif self._states[Limit.DEPTH].breached:
            self._states[Limit.DEPTH] = _LimitState()
        # Altitude from the sonar: measured, every call.
        sonar = math.isfinite(x.sonar_range_m)
        if p.min_altitude_m > 0 and sonar:
            below = p.min_altitude_m - x.sonar_range_m
            self._judge(events, Limit.ALTITUDE, t, breach=below > 0, clear=below <= -p.clear_margin_m,
                        text=f"{x.sonar_range_m:.1f} m above the seafloor (sonar), below ENV_MIN_ALT "
                             f"{p.min_altitude_m:g} m", action=p.altitude_action)
        elif p.min_altitude_m <= 0 and self._states[Limit.ALTITUDE].breached:
            self._states[Limit.ALTITUDE] = _LimitState()
        # Mission time.
        if p.max_time_s > 0 and x.armed_since_s is not None:
            elapsed = t - x.armed_since_s
            self._judge(events, Limit.TIME, t, breach=elapsed > p.max_time_s, clear=False,
                        text=f"mission time {elapsed:.0f} s over ENV_MAX_TIME {p.max_time_s:g} s",
                        action=p.time_action)
            if p.predict_s > 0:
                left = p.max_time_s - elapsed
                self._predict(events, Limit.TIME, t, left if 0 < left <= p.predict_s else math.nan,
                              "mission time limit (ENV_MAX_TIME)")
        if t >= self._next_fence_s:
            self._next_fence_s = t + p.fence_period_s
            self._judge_cloud(events, x, sonar)
        if p.predict_s > 0 and t >= self._next_predict_s:
            self._next_predict_s = t + p.predict_period_s
            self._predict_route(events, x)
        return EnvelopeStep(events=tuple(events))

    # --- rules -----------------------------------------------------------------------------
    def _cloud(self, x: EnvelopeInput) -> tuple[np.ndarray | None, np.ndarray | None]:
        if x.particles_en_m is None:
            return None, None
        pts = np.asarray(x.particles_en_m, dtype=np.float64).reshape(-1, 2)
        w = np.ones(len(pts)) if x.weights is None else np.asarray(x.weights, dtype=np.float64).reshape(-1)
        sub = _subsample(len(pts), MAX_PARTICLES_EVALUATED)
        return pts[sub], w[sub]

    def _judge_cloud(self, events: list[EnvelopeEvent], x: EnvelopeInput, sonar: bool) -> None:
        p = self.params
        t = x.time_s
        pts, w = self._cloud(x)
        fence = self.horizontal_fence(x.home_en_m)
        if fence is not None and x.mean_en_m is not None and x.covariance_en_m2 is not None:
            ring = ellipse_points_en_m(x.mean_en_m, x.covariance_en_m2, p.sigma_k)
            ring = np.vstack([np.asarray(x.mean_en_m, dtype=np.float64)[None, :], ring])
            d_ring = fence.signed_distance_m(ring)
            worst = int(np.argmin(d_ring))
            clearance = float(d_ring[worst])
            outside = 0.0
            if pts is not None and len(pts):
                outside = _weighted_fraction(fence.signed_distance_m(pts) < 0.0, w)
            self._clearance_m, self._weight_outside = clearance, outside
            shape, _ = fence.nearest_limit(ring[worst])
            where = shape.name if shape is not None else "fence"
            if shape is not None and x.home_en_m is not None and shape.kind == "inclusion" and shape.shape == "circle" \
                    and shape.index == len(fence.inclusion_circles_en_m) and p.has(FENCE_TYPE_CIRCLE):
                where = f"FENCE_RADIUS {p.radius_m:g} m around home"
            frac_breach = pts is not None and outside > p.particle_fraction
            self._judge(
                events, Limit.FENCE, t, breach=clearance < 0 or frac_breach,
                clear=clearance >= p.clear_margin_m and outside <= 0.5 * p.particle_fraction,
                text=(f"{where}: the {p.sigma_k:g}-sigma ellipse reaches {max(-clearance, 0.0):.1f} m beyond it, "
                      f"{100 * outside:.1f} % of the particle weight is beyond it"),
                action=p.fence_action)
        else:
            self._clearance_m, self._weight_outside = math.inf, 0.0
            if self._states[Limit.FENCE].breached:
                self._states[Limit.FENCE] = _LimitState()
        # Altitude without a sonar return: the map under the cloud.
        if p.min_altitude_m > 0 and not sonar and pts is not None and len(pts) and math.isfinite(x.depth_m) \
                and self._bathymetry is not None:
            floor = np.asarray(self._bathymetry.depth_at(pts[:, 0], pts[:, 1]), dtype=np.float64)
            altitude = floor - x.depth_m
            known = np.isfinite(altitude)
            low = _weighted_fraction(known & (altitude < p.min_altitude_m), w)
            clear_low = _weighted_fraction(known & (altitude < p.min_altitude_m + p.clear_margin_m), w)
            self._judge(events, Limit.ALTITUDE, t, breach=low > p.particle_fraction,
                        clear=clear_low <= 0.5 * p.particle_fraction,
                        text=(f"no sonar return; the map under {100 * low:.0f} % of the particle weight is less than "
                              f"ENV_MIN_ALT {p.min_altitude_m:g} m below the vehicle"),
                        action=p.altitude_action)

    def _predict_route(self, events: list[EnvelopeEvent], x: EnvelopeInput) -> None:
        p = self.params
        fence = self.horizontal_fence(x.home_en_m)
        when = math.nan
        where = ""
        if (fence is not None and x.route_en_m is not None and len(x.route_en_m) and x.mean_en_m is not None
                and x.covariance_en_m2 is not None and x.speed_m_s > 0 and not self._states[Limit.FENCE].breached):
            steps = np.arange(p.predict_step_s, p.predict_s + 1e-9, p.predict_step_s)
            mean = np.asarray(x.mean_en_m, dtype=np.float64)
            ahead = project_along_route(x.route_en_m, mean, x.speed_m_s * steps)  # (T, 2)
            shift = ahead - mean[None, :]
            ring = ellipse_points_en_m(mean, x.covariance_en_m2, p.sigma_k)
            pts, w = self._cloud(x)
            if pts is not None:
                sub = _subsample(len(pts), MAX_PARTICLES_PREDICTED)
                pts, w = pts[sub], w[sub]
            for i, dt in enumerate(steps):
                d_ring = fence.signed_distance_m(ring + shift[i])
                bad = float(d_ring.min()) < 0
                if not bad and pts is not None and len(pts):
                    bad = _weighted_fraction(fence.signed_distance_m(pts + shift[i]) < 0, w) > p.particle_fraction
                if bad:
                    when = float(dt)
                    shape, _ = fence.nearest_limit((ring + shift[i])[int(np.argmin(d_ring))])
                    where = shape.name if shape is not None else "fence"
                    break
        self._predict(events, Limit.FENCE, x.time_s, when,
                      f"{where}, along the route at {x.speed_m_s:.1f} m/s (a current the filter does not sense "
                      f"is not in this)")
        # Depth: the route's depth, or the depth rate, towards the depth fence.
        depth_when = math.nan
        if p.has(FENCE_TYPE_ALT_MIN) and not self._states[Limit.DEPTH].breached and math.isfinite(x.depth_m):
            # Descending towards the fence, and nothing stops the descent above it (the route's
            # depth is below the fence, or there is no route: MANUAL).
            target = x.route_depth_m
            if x.depth_rate_m_s > 0 and (target is None or target > p.max_depth_m):
                depth_when = max(p.max_depth_m - x.depth_m, 0.0) / x.depth_rate_m_s
            if not depth_when <= p.predict_s:
                depth_when = math.nan
        self._predict(events, Limit.DEPTH, x.time_s, depth_when, f"depth fence {p.max_depth_m:g} m at "
                      f"{x.depth_rate_m_s:.2f} m/s down")

    def _predict(self, events: list[EnvelopeEvent], limit: Limit, t: float, when_s: float, text: str) -> None:
        """A prediction is announced once per episode; it ends after clear_after_s without one."""
        s = self._states[limit]
        if math.isfinite(when_s):
            s.unpredicted_since_s = math.nan
            s.predicted_in_s = when_s
            if not s.predicted:
                s.predicted = True
                events.append(EnvelopeEvent(kind=EventKind.PREDICTED, limit=limit, predicted_in_s=when_s,
                                            text=f"breach predicted in {when_s:.0f} s ({text})"))
            return
        if s.predicted:
            if not math.isfinite(s.unpredicted_since_s):
                s.unpredicted_since_s = t
            if t - s.unpredicted_since_s >= self.params.clear_after_s:
                s.predicted = False
                s.predicted_in_s = math.nan

    def _judge(self, events: list[EnvelopeEvent], limit: Limit, t: float, *, breach: bool, clear: bool,
               text: str, action: int) -> None:
        s = self._states[limit]
        if not s.breached:
            if breach:
                s.breached = True
                s.clear_since_s = math.nan
                s.predicted = False  # it is here
                if limit is not Limit.TIME:
                    self._breach_count += 1
                    self._breach_type = 3 if limit is Limit.FENCE else 1  # MAVLink FENCE_BREACH
                    self._breach_time_s = t
                events.append(EnvelopeEvent(kind=EventKind.BREACH, limit=limit, text=text,
                                            action=EnvelopeAction(action)))
            return
        if breach or not clear:
            s.clear_since_s = math.nan
            return
        if not math.isfinite(s.clear_since_s):
            s.clear_since_s = t
        if t - s.clear_since_s >= self.params.clear_after_s:
            s.breached = False
            s.clear_since_s = math.nan
            events.append(EnvelopeEvent(kind=EventKind.CLEARED, limit=limit, text=f"{limit.value} back inside"))
