"""What the vehicle does with each sensor frame: surface fixes, dives, goals, routes, commands.

The navigator owns the :class:`~autopilot.core.AutopilotCore` (localizer + guidance) and wraps
it with the behaviour of a surfacing AUV. It is sans-I/O: frames in, actuator commands out.

Surface and dive:

- At the surface (the frame carries a GPS fix) the filter is (re)initialised from the fix and
  the compass. While the vehicle is at rest (zero command for a while, or since boot) the fixes
  are averaged (:mod:`~autopilot.service.surface_fix`) and the filter is reset on every frame
  around the average, with the IMU biases calibrated at rest. While it moves at the surface a fix
  resets the filter only when it says more than the filter does (filter spread > 2 x the fix
  accuracy), so a good averaged start is not thrown away on the way down.
- Armed in GUIDED with a goal, it dives to the route's depth (NAV_DEPTH unless the goal gave
  one) and follows the route planned from the ESTIMATE (never the truth) with the particle
  filter only (no GPS below the surface).

Behaviours, from (armed, mode): disarmed or SURFACE -> zero thrust and depth 0; armed MANUAL ->
MANUAL_CONTROL sticks (thrust, yaw torque; depth held, z moves it); armed GUIDED with an active
route -> follow it; armed AUTO -> what the mission executor (:mod:`autopilot.mission_executor`)
says: follow the planned leg, hold, or surface; otherwise (GUIDED goal reached or none, AUTO
without a mission or with it complete) -> hold: zero thrust at the depth last commanded.

AUTO: the executor is asked every ``MISSION_STEP_S`` of simulation time (and at once after an
operator action or when the follower finishes a leg) with the ESTIMATE, the measured depth and
the simulation time; a new leg's route goes to ``AutopilotCore.set_route`` with the mission's
cruise speed (DO_CHANGE_SPEED). Leaving AUTO or disarming pauses an active mission.
:attr:`Navigator.active_route` is the route being flown (a GUIDED goal's, or the current AUTO
leg's) for telemetry.

Parameters (:mod:`~autopilot.service.tuning`): the core is rebuilt with the current PF_* and
GUID_* values at each GPS reset, the planner reads PLN_* and NAV_DEPTH per goal. The filter is the
map's flight profile's (:func:`mission.flight_profile.profile_for`) with the PF_* overrides; the
compass heading of every frame goes to the filter (fused where the profile fuses it: survey maps).

Rest calibration: the surface fix is complete (and arming possible) after the longer of the
averaging time (``SurfaceFixParams.settle_s``) and the profile's IMU calibration time
(``FlightProfile.calibration_s``: 20 s toy, 60 s regional, 120 s survey), so the IMU biases the
dive starts with were measured over at least that long at rest.

Divergence (:meth:`Navigator._watch_divergence`): when the filter fails its innovation test
(``NavEstimate.diverged``), a divergence episode begins: one CRITICAL
notice; once the test also fails at the stricter ``nis_action_quantile`` (0.999), the
FS_NAV_ACTION: 0 re-spreads the cloud around its estimate (sigma = max(3 x the
spread reported before the divergence, 5 map cells), heading 0.2 rad) and flies on, again at most
once per FS_NAV_RESPREAD seconds of simulation time while the filter stays inconsistent; 1 asks
the service to surface (:meth:`Navigator.take_surface_request`: the service switches to SURFACE,
as for a lost ground station), where the GPS fix resets the filter. The episode ends when the
filter has been localised again for ``LOCALISED_DEBOUNCE_S`` (as long as the localisation watch
waits before it announces "Localised"), so a filter that touches "localised" between two failed
tests stays in one episode (one CRITICAL notice).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from autopilot.core import AutopilotConfig, AutopilotCore, ImuCalibration
from autopilot.guidance import GuidanceOutput, WaypointFollower
from autopilot.localizer import NavEstimate
from autopilot.mission_executor import (
    Event as MissionEvent,
    ExecutorSettings,
    MissionExecutor,
    MissionState,
    Target,
    TargetKind,
)
from autopilot.planner import (
    FenceClearance,
    PlannedRoute,
    PlanningError,
    check_endpoint,
    plan_recovery_route,
    plan_route,
    plan_shortest_route,
)
from autopilot.replanning import ReplanMonitor
from autopilot.service import tuning
from autopilot.service.commander import Mode
from autopilot.service.surface_fix import AveragedFix, SurfaceFixAverager, SurfaceFixParams
from mission.bathymetry import BathymetryMap
from mission.fence_geometry import LocalGeofence
from mission.flight_profile import profile_for
from mission.mission_items import MissionPlan
from mission.vehicle_interface import ActuatorCommand, SensorSample

log = logging.getLogger(__name__)

MAX_DEPTH_M = 100.0  # the LAUV's rating (and the HIL depth channel's full scale)
MANUAL_INPUT_TIMEOUT_S = 1.0  # wall clock: sticks older than this count as released
MANUAL_DEPTH_RATE_M_S = 0.5  # full z stick moves the held depth this fast
LOCALISED_DEBOUNCE_S = 3.0  # simulation time a change of the localised flag must last to be announced
LOCALISED_WATCH_S = 0.2  # how often (simulation time) the localised flag is looked at
ZERO_COMMAND = ActuatorCommand(thrust_n=0.0, yaw_torque_n_m=0.0, depth_cmd_m=0.0)
MISSION_STEP_S = 0.1  # simulation time between mission-executor updates (it costs an estimate)
RESPREAD_SPREAD_FACTOR = 3.0  # re-spread sigma: this x the spread reported before the divergence ...
RESPREAD_MIN_CELLS = 5.0  # ... and at least this many map cells
RESPREAD_THETA_SIGMA_RAD = 0.2  # heading sigma of a re-spread (a divergence may come from the heading)

Notice = tuple[int, str]  # (MAV_SEVERITY, text)


@dataclass(frozen=True, kw_only=True)
class GoalPacing:
    """How often ground-station goals are planned (:meth:`Navigator.request_goal`).

    A plan costs ~10-20 ms on the toy map (far more on survey maps); a station streaming distinct
    setpoints at 100/s had every one planned at once, which took more CPU than the lockstep loop
    itself (issue 11: the simulation ran ~7x slower). Planning is rate-limited instead, the
    latest goal winning: after a plan the next one waits ``min_interval_s`` of wall time, and at
    least ``1 / max_duty`` times as long as that plan took, so goal planning uses at most
    ``max_duty`` of the loop whatever the map. A plan the planner refused is followed by the duty
    bound only (a refusal is mostly a quick check, and the next goal should not wait behind it)."""

    min_interval_s: float = 0.2
    max_duty: float = 0.25

    def __post_init__(self) -> None:
        if not (math.isfinite(self.min_interval_s) and self.min_interval_s >= 0):
            raise ValueError(f"min_interval_s must be finite and >= 0, got {self.min_interval_s!r}")
        if not (math.isfinite(self.max_duty) and 0 < self.max_duty <= 1):
            raise ValueError(f"max_duty must be in (0, 1], got {self.max_duty!r}")


@dataclass(frozen=True, kw_only=True)
class PendingGoal:
    """A ground-station goal waiting for its plan (the latest request only)."""

    east_m: float
    north_m: float
    depth_m: float


class ParamSource(Protocol):
    """The parameter table as the navigator reads it (``ParamTable``)."""

    @property
    def version(self) -> int: ...
    def values(self) -> dict[str, float]: ...


class GoalRefused(ValueError):
    """A goal that cannot be flown; the message says why (it becomes the STATUSTEXT)."""


GOAL_SAME_M = 0.01  # a goal this close to the current one (position and depth) is the same goal


def _same_goal(a, b) -> bool:
    return math.hypot(a.east_m - b.east_m, a.north_m - b.north_m) < GOAL_SAME_M and abs(a.depth_m - b.depth_m) < GOAL_SAME_M


@dataclass(frozen=True, kw_only=True)
class ManualInput:
    thrust_fraction: float  # 0..1 of max thrust (the LAUV has no reverse)
    yaw_fraction: float  # -1..1, positive = nose to starboard (clockwise), as a joystick
    depth_rate_fraction: float  # -1..1, positive = up (ArduSub z above 500)
    wall_time_s: float


@dataclass(frozen=True, kw_only=True)
class Goal:
    east_m: float
    north_m: float
    depth_m: float
    route: PlannedRoute


@dataclass(frozen=True, kw_only=True)
class Divergence:
    """A divergence episode: from the first failed test until the filter is localised again."""

    start_s: float  # simulation time it was detected
    reason: str  # "innovation test failed (NIS 12.3 > 6.6)"
    spread_before_m: float  # the spread the filter reported when it was last localised
    respreads: int = 0  # re-spreads in this episode (FS_NAV_ACTION 0)
    surfacing: bool = False  # FS_NAV_ACTION 1 asked the service to surface


@dataclass(frozen=True, kw_only=True)
class ActiveRoute:
    """The route the vehicle is flying, for ground stations and telemetry.

    ``route_id`` changes whenever a new route is handed to the follower (a new GUIDED goal, a new
    AUTO leg, a leg planned again); ``source`` says which; ``mission_seq``, ``leg_index`` and
    ``leg_count`` are set for AUTO legs. ``waypoints_en_m``, ``planner`` and ``length_m`` are the
    :class:`~autopilot.planner.PlannedRoute`'s, so this duck-types as one.
    """

    route_id: int
    source: str  # "guided" or "mission"
    route: PlannedRoute
    depth_m: float
    goal_en_m: tuple[float, float]
    mission_seq: int | None = None
    leg_index: int | None = None
    leg_count: int | None = None
    cruise_speed_m_s: float | None = None  # None = GUID_SPEED
    acceptance_radius_m: float | None = None  # None = GUID_ACC_RAD (a mission item's param2 otherwise)
    reason: str = ""  # "" as the operator asked; "replan: <why>" when planned again (_watch_replan)

    @property
    def waypoints_en_m(self) -> np.ndarray:
        return self.route.waypoints_en_m

    @property
    def planner(self) -> str:
        return self.route.planner

    @property
    def length_m(self) -> float:
        return self.route.length_m


class _ServiceCore(AutopilotCore):
    """AutopilotCore whose routes can be flown at a cruise speed and with an acceptance radius
    other than its configured ones (a mission's DO_CHANGE_SPEED, an item's param2 radius).
    AutopilotCore builds its follower from its own GuidanceParams; this rebuilds it with those
    replaced (the follower is the core's ``_follower``)."""

    def set_route(self, waypoints_en_m, *, cruise_speed_m_s: float | None = None,
                  acceptance_radius_m: float | None = None) -> None:
        changes = {}
        if cruise_speed_m_s is not None:
            changes["cruise_speed_m_s"] = float(cruise_speed_m_s)
        if acceptance_radius_m is not None:
            changes["acceptance_radius_m"] = float(acceptance_radius_m)
        super().set_route(waypoints_en_m)  # resets what the core keeps of the previous route
        if changes:
            self._follower = WaypointFollower(waypoints_en_m, replace(self.config.guidance, **changes))

    def set_cruise_speed(self, cruise_speed_m_s: float) -> None:
        """The route being flown goes on at this speed from where the follower is."""
        if self._follower is not None:
            self._follower.set_cruise_speed(cruise_speed_m_s)


class Navigator:
    """Surface/dive behaviour and goal following around one AutopilotCore."""

    def __init__(
        self,
        bathymetry: BathymetryMap,
        params: ParamSource,
        rng: np.random.Generator,
        *,
        surface: SurfaceFixParams = SurfaceFixParams(),
        calibration_s: float | None = None,
        goal_pacing: GoalPacing = GoalPacing(),
    ) -> None:
        """``calibration_s``: the IMU rest calibration arming waits for (None: the map's flight
        profile's); the surface fix completes after max(surface.settle_s, calibration_s)."""
        self._map = bathymetry
        self._goal_pacing = goal_pacing
        self._pending_goal: PendingGoal | None = None
        self._next_goal_plan_s = -math.inf  # wall clock: request_goal plans at once from then on
        self.goal_plans = 0  # goals planned since start (request_goal, set_goal; tests)
        self._params = params
        self._rng = rng
        self._core: AutopilotCore | None = None
        self._calibration_s = profile_for(bathymetry).calibration_s if calibration_s is None else float(calibration_s)
        if not (math.isfinite(self._calibration_s) and self._calibration_s >= 0):
            raise ValueError(f"calibration_s must be finite and >= 0, got {calibration_s!r}")
        # One notion of "complete" for the fix and the calibration: the lockstep idle hold stops
        # simulation time once the fix is complete, so a calibration still running then would
        # never finish and arming would wait forever.
        self._fix_settle_s = surface.settle_s
        surface = replace(surface, settle_s=max(surface.settle_s, self._calibration_s))
        self._averager = SurfaceFixAverager(surface)
        self._surface_params = surface
        self._notices: list[Notice] = []
        self._estimate_cache: NavEstimate | None = None
        self._last_watch_s = -math.inf
        self._config_version = -1
        self._config_cache: AutopilotConfig | None = None
        self._goal: Goal | None = None
        self._goal_reached = False
        self._following = False
        self._depth_cmd_m = 0.0
        self._command = ZERO_COMMAND
        self._last_active_command_s = -math.inf  # sim time of the last non-zero command
        self._last_time_s = math.nan
        self._frame_dt_s = math.nan
        self._last_sample: SensorSample | None = None
        self._gps_time_s = -math.inf
        self._sonar_time_s = -math.inf
        self._depth_rate_m_s = 0.0
        self._home_en_m: tuple[float, float] | None = None
        self._home_frozen = False
        self._announced_localised: bool | None = None
        self._flag_since_s = math.nan
        self._divergence: Divergence | None = None
        self._spread_before_m = math.nan  # the spread at the last watch the filter was localised
        self._recovered_since_s = math.nan  # localised again since (ends an episode after the debounce)
        self._last_respread_s = -math.inf
        self._surface_request: str | None = None
        self._calibration = ImuCalibration()
        self._bias_sigmas: tuple[float, float] | None = None
        self._imu_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._last_average: AveragedFix | None = None  # set while at rest at the surface
        self.imu_ok = True
        # The route handed to the core's follower: (ActiveRoute, cruise speed) or None.
        self._route: ActiveRoute | None = None
        self._route_counter = 0
        self._mission = MissionExecutor(bathymetry)
        self._mission_target: Target = Target(kind=TargetKind.IDLE)
        self._mission_due_s = -math.inf
        self._mission_force = True
        self._mission_route_id: int | None = None  # the executor's id of the leg given to the core
        self._mission_settings_version = -1
        self._mission_settings: ExecutorSettings | None = None
        self._replan = ReplanMonitor()
        self._go_arounds_announced = 0  # of the route being flown
        # A GCS's DO_PAUSE_CONTINUE: hold where the vehicle is (GUIDED keeps its goal, AUTO pauses
        # its mission) until continued or the mode changes; and its DO_CHANGE_SPEED (None = the
        # route's own speed), applied to the route being flown and to later ones.
        self._paused = False
        self._speed_override_m_s: float | None = None
        self.replans = 0  # routes planned again since start (telemetry, tests)
        # The safety envelope's horizontal fences (set_fence): goals beyond them are refused and
        # every route keeps the margin from them.
        self._fence: LocalGeofence | None = None
        self._fence_clearance: FenceClearance | None = None
        self._fence_version = 0
        self._fence_max_depth_m: float | None = None

    # --- state for telemetry -------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        return self._core is not None

    @property
    def estimate(self) -> NavEstimate | None:
        """The filter's estimate now (computed on demand: it costs a pass over the particles)."""
        if self._estimate_cache is None and self._core is not None:
            self._estimate_cache = self._core.estimate()
        return self._estimate_cache

    @property
    def filter(self):
        """The particle filter (read-only views of its arrays), or None before the first fix."""
        if self._core is None:
            return None
        try:
            return self._core.filter
        except RuntimeError:  # core created, filter not initialised yet
            return None

    @property
    def guidance(self) -> GuidanceOutput | None:
        return self._core.last_guidance if (self._core is not None and self._following) else None

    @property
    def goal(self) -> Goal | None:
        return self._goal

    @property
    def following(self) -> bool:
        return self._following

    @property
    def command(self) -> ActuatorCommand:
        return self._command

    @property
    def depth_cmd_m(self) -> float:
        return self._depth_cmd_m

    @property
    def last_sample(self) -> SensorSample | None:
        return self._last_sample

    @property
    def depth_rate_m_s(self) -> float:
        return self._depth_rate_m_s

    @property
    def home_en_m(self) -> tuple[float, float] | None:
        return self._home_en_m

    @property
    def surface_fix_complete(self) -> bool:
        return self._averager.complete

    @property
    def calibration_s(self) -> float:
        """The rest calibration arming waits for (simulation seconds)."""
        return self._calibration_s

    @property
    def divergence(self) -> Divergence | None:
        """The divergence episode in progress, or None (see the module docstring)."""
        return self._divergence

    def take_surface_request(self) -> str | None:
        """The STATUSTEXT of a surfacing the navigator asks for (FS_NAV_ACTION 1), once; None if
        there is none. The service switches to SURFACE on it (the mode is not the navigator's)."""
        out, self._surface_request = self._surface_request, None
        return out

    def gps_age_s(self, now_s: float) -> float:
        return now_s - self._gps_time_s

    def sonar_age_s(self, now_s: float) -> float:
        return now_s - self._sonar_time_s

    def active_waypoint_en_m(self) -> tuple[float, float] | None:
        g = self.guidance
        if g is None or self._route is None:
            return None
        wps = self._route.route.waypoints_en_m
        i = min(max(g.active_index, 0), len(wps) - 1)
        return float(wps[i][0]), float(wps[i][1])

    @property
    def active_route(self) -> ActiveRoute | None:
        """The route being flown: the GUIDED goal's (while there is a goal) or the current AUTO
        leg's (while the mission is ACTIVE); None otherwise."""
        r = self._route
        if r is None:
            return None
        if r.source == "guided":
            return r if self._goal is not None else None
        return r if self._mission.state is MissionState.ACTIVE and self._mission.leg is not None else None

    # --- the mission (AUTO) ---------------------------------------------------------------------
    @property
    def mission(self) -> MissionExecutor:
        """The executor (read its state; change it through the methods below)."""
        return self._mission

    def mission_load(self, plan: MissionPlan) -> None:
        self._mission.load(plan)
        self._mission_force = True

    def mission_start(self, first: int, last: int | None) -> str | None:
        self._mission_force = True
        return self._mission.start(first, last)

    def mission_set_current(self, seq: int) -> str | None:
        self._mission_force = True
        return self._mission.set_current(seq)

    def mission_auto_requested(self) -> None:
        self._mission_force = True
        self._mission.auto_requested()

    def drain_mission_events(self) -> list[MissionEvent]:
        return self._mission.drain_events()

    def drain_notices(self) -> list[Notice]:
        out, self._notices = self._notices, []
        return out

    def prearm_problem(self) -> str | None:
        """Why arming would be unsafe now, or None."""
        if self._last_sample is None:
            return "no sensor data"
        if not self.imu_ok:
            return "IMU data invalid"
        if self._core is None:
            return "no position yet (waiting for a GPS fix)"
        if self._last_sample.gps is not None and not self._averager.complete:
            done, needed = self._averager.duration_s(), self._surface_params.settle_s
            if self._calibration_s > self._fix_settle_s:  # the IMU calibration is what takes longest
                return f"IMU calibrating ({done:.0f}/{needed:.0f} s)"
            return f"surface fix settling ({done:.0f}/{needed:.0f} s)"
        if self._divergence is not None:
            return f"navigation diverged: {self._divergence.reason}"
        est = self.estimate
        if est is None or not est.localised:
            return "not localised"
        return None

    def idle(self) -> bool:
        """At rest at the surface with a complete fix and nothing commanded (see the service:
        lockstep SITL stops advancing simulation time then)."""
        return (
            self._last_sample is not None
            and self._last_sample.gps is not None
            and self._averager.complete
            and self._command.thrust_n == 0.0
            and self._command.yaw_torque_n_m == 0.0
            and self._depth_cmd_m == 0.0
            and not self._following
            and self._mission.state is not MissionState.ACTIVE  # a loiter at the surface must time out
        )

    # --- home ------------------------------------------------------------------------------
    def freeze_home(self) -> None:
        """Home = where the dive begins: the estimate when armed."""
        est = self.estimate
        if est is not None:
            self._home_en_m = (est.east_m, est.north_m)
            self._home_frozen = True

    # --- geofences (the safety envelope's; autopilot.envelope) -----------------------------------
    def set_fence(self, fence: LocalGeofence | None, margin_m: float, *, max_depth_m: float | None = None) -> None:
        """The horizontal fences routes must keep ``margin_m`` from (None: none), and the depth
        fence goals must stay above (None: none). The fence is rasterised once per fence object
        (the same object again only changes the margin)."""
        self._fence_max_depth_m = max_depth_m
        if fence is None or fence.empty:
            changed = self._fence is not None
            self._fence, self._fence_clearance = None, None
        else:
            changed = fence is not self._fence or self._fence_clearance is None or \
                self._fence_clearance.margin_m != margin_m
            if fence is not self._fence or self._fence_clearance is None:
                grid = fence.signed_distance_grid_m(self._map)
                grid.setflags(write=False)
            else:
                grid = self._fence_clearance.distance_m
            self._fence = fence
            self._fence_clearance = FenceClearance(distance_m=grid, margin_m=float(margin_m))
        if changed:
            self._fence_version += 1

    @property
    def fence_clearance(self) -> FenceClearance | None:
        return self._fence_clearance

    def _check_goal_fence(self, east_m: float, north_m: float) -> None:
        """Refuse a goal beyond a fence, inside an exclusion zone or within the fence margin,
        naming the fence (GoalRefused)."""
        if self._fence is None or self._fence_clearance is None:
            return
        shape, d = self._fence.nearest_limit((east_m, north_m))  # the vehicle's depth is checked by the caller
        margin = self._fence_clearance.margin_m
        if shape is None or d >= margin:
            return
        where = f"goal ({east_m:g}, {north_m:g})"
        if d < 0 and shape.kind == "inclusion":
            raise GoalRefused(f"{where} is beyond the geofence ({shape.name}, {-d:.1f} m outside it)")
        if d < 0:
            raise GoalRefused(f"{where} is inside the geofence's {shape.name} ({-d:.1f} m in)")
        raise GoalRefused(f"{where} is {d:.1f} m from the geofence's {shape.name}, inside the fence margin of "
                          f"{margin:g} m")

    # --- goals -----------------------------------------------------------------------------
    @property
    def pending_goal(self) -> PendingGoal | None:
        """The latest goal request waiting for its plan (:meth:`request_goal`), or None."""
        return self._pending_goal

    def _checked_goal(self, east_m: float, north_m: float, depth_m: float | None) -> PendingGoal:
        """What can be refused without planning (cheap: the GCS gets its answer at once, even
        when the goal then waits for its plan): not finite, depth, no estimate, and the planner's
        own checks of the goal's cell (off the map, land, too shallow)."""
        values = self._params.values()
        if depth_m is None:
            depth_m = float(values["NAV_DEPTH"])
        if not (math.isfinite(east_m) and math.isfinite(north_m)):
            raise GoalRefused(f"goal ({east_m}, {north_m}) is not a finite position")
        if not (math.isfinite(depth_m) and 0.0 <= depth_m <= MAX_DEPTH_M):
            raise GoalRefused(f"goal depth {depth_m:g} m outside 0..{MAX_DEPTH_M:g} m")
        if self._core is None or self.estimate is None:
            raise GoalRefused("no position estimate yet")
        try:
            check_endpoint(self._map, (east_m, north_m), "goal", vehicle_depth_m=depth_m,
                           clearance_m=float(values["PLN_CLEARANCE"]))
        except PlanningError as exc:
            raise GoalRefused(str(exc)) from None
        if self._fence_max_depth_m is not None and depth_m > self._fence_max_depth_m:
            raise GoalRefused(f"goal depth {depth_m:g} m is below the depth fence ({self._fence_max_depth_m:g} m, "
                              f"FENCE_ALT_MIN {-self._fence_max_depth_m:g})")
        self._check_goal_fence(float(east_m), float(north_m))
        return PendingGoal(east_m=float(east_m), north_m=float(north_m), depth_m=float(depth_m))

    def request_goal(self, east_m: float, north_m: float, depth_m: float | None, *,
                     wall_time_s: float) -> Goal | None:
        """A goal from a ground station, planned at most as often as :class:`GoalPacing` allows.

        Refused at once (GoalRefused) for what needs no plan. If the last plan was long enough
        ago it is planned now: the Goal, or GoalRefused with the planner's reason (the previous
        goal is kept). Otherwise it becomes the pending goal, replacing an older pending one
        (the latest wins), and None is returned; :meth:`plan_pending_goal` plans it once the
        interval is over and says in a notice if it was refused. The current goal again (a
        station streaming its setpoint) drops a pending one and plans nothing."""
        goal = self._checked_goal(east_m, north_m, depth_m)
        current = self._goal
        if current is not None and _same_goal(current, goal):
            self._pending_goal = None
            return current
        if wall_time_s < self._next_goal_plan_s:
            if self._pending_goal is None:
                log.debug("goal (%.1f, %.1f) waits for its plan (%.3f s)", goal.east_m, goal.north_m,
                          self._next_goal_plan_s - wall_time_s)
            self._pending_goal = goal
            return None
        return self._plan_paced(goal, wall_time_s)

    def plan_pending_goal(self, *, wall_time_s: float) -> bool:
        """Plan the pending goal if its time has come; True if a plan was attempted (a refusal
        keeps the previous goal and becomes a WARNING notice, as a SET_POSITION_TARGET's does)."""
        goal = self._pending_goal
        if goal is None or wall_time_s < self._next_goal_plan_s:
            return False
        self._pending_goal = None
        try:
            self._plan_paced(goal, wall_time_s)
        except GoalRefused as exc:
            log.info("goal (%.1f, %.1f) refused: %s", goal.east_m, goal.north_m, exc)
            self._notices.append((mavlink.MAV_SEVERITY_WARNING, f"Goal refused: {exc}"))
        return True

    def _plan_paced(self, goal: PendingGoal, wall_time_s: float) -> Goal:
        started_s = time.perf_counter()  # what the plan costs, whatever clock wall_time_s is
        pacing = self._goal_pacing
        try:
            planned = self.set_goal(goal.east_m, goal.north_m, goal.depth_m)
        except GoalRefused:
            # Only the duty bound: a refusal is mostly a quick check (off the map, on land), and
            # the operator's next goal (or a DO_REPOSITION, whose ACK carries the verdict when it
            # is planned at once) should not wait behind it.
            self._next_goal_plan_s = wall_time_s + (time.perf_counter() - started_s) / pacing.max_duty
            raise
        self._next_goal_plan_s = wall_time_s + max(pacing.min_interval_s,
                                                   (time.perf_counter() - started_s) / pacing.max_duty)
        return planned

    def set_goal(self, east_m: float, north_m: float, depth_m: float | None) -> Goal:
        """Plan from the current estimate to the goal now (unpaced: ground-station goals go
        through :meth:`request_goal`); keep the previous goal if this fails."""
        values = self._params.values()
        checked = self._checked_goal(east_m, north_m, depth_m)
        depth_m = checked.depth_m
        est = self.estimate
        self._pending_goal = None  # older than this one
        self.goal_plans += 1
        planner = plan_route if int(values["PLN_AWARE"]) else plan_shortest_route
        try:
            route = planner(
                self._map,
                (est.east_m, est.north_m),
                (east_m, north_m),
                vehicle_depth_m=depth_m,
                params=tuning.planner_params(values, self._map),
                fence=self._fence_clearance,
            )
        except (PlanningError, ValueError) as exc:
            raise GoalRefused(str(exc)) from None
        goal = Goal(east_m=east_m, north_m=north_m, depth_m=depth_m, route=route)
        self._goal = goal
        self._goal_reached = False
        self._replan.reset()
        self._apply_route(ActiveRoute(route_id=0, source="guided", route=route, depth_m=depth_m,
                                      goal_en_m=(east_m, north_m)))
        log.info(
            "goal (%.1f, %.1f) at %.1f m: %s route %.1f m, %d waypoints",
            east_m, north_m, depth_m, route.planner, route.length_m, len(route.waypoints_en_m),
        )
        self._notices.append(
            (mavlink.MAV_SEVERITY_INFO, f"Goal accepted: {route.length_m:.0f} m {route.planner} route")
        )
        return goal

    def clear_goal(self) -> None:
        # A cleared goal just stops being followed (the follower keeps its route until the next).
        self._goal = None
        self._goal_reached = False
        self._pending_goal = None  # asked for in a mode or a world that is gone

    @property
    def paused(self) -> bool:
        return self._paused

    def set_paused(self, paused: bool) -> None:
        """DO_PAUSE_CONTINUE: hold (zero thrust at the commanded depth; an AUTO mission is
        suspended, MISSION_CURRENT says PAUSED) or go on from where the vehicle is. The service
        checks the mode; a mode change or disarming ends a pause (:meth:`end_pause`)."""
        self._paused = bool(paused)
        self._mission_force = True  # the executor hears of it at the next frame

    def end_pause(self) -> None:
        self._paused = False

    @property
    def speed_override_m_s(self) -> float | None:
        return self._speed_override_m_s

    def set_speed_override(self, speed_m_s: float | None) -> None:
        """DO_CHANGE_SPEED as a command: fly the current route (from where the follower is) and
        every later one at ``speed_m_s``; None = back to each route's own speed (GUID_SPEED, or a
        mission's DO_CHANGE_SPEED item, which also wins for the legs after it)."""
        self._speed_override_m_s = None if speed_m_s is None else float(speed_m_s)
        route = self._route
        if self._core is None or route is None:
            return
        speed = self._speed_override_m_s
        if speed is None:
            speed = route.cruise_speed_m_s if route.cruise_speed_m_s is not None else self._core.config.guidance.cruise_speed_m_s
        self._core.set_cruise_speed(speed)

    # --- the per-frame step ----------------------------------------------------------------------
    def restart(self) -> None:
        """The simulator restarted (time went back): forget time-based state, keep the filter."""
        self._last_time_s = math.nan
        self._last_watch_s = -math.inf
        self._flag_since_s = math.nan
        self._divergence = None  # its times were of the old simulation
        self._surface_request = None
        self._recovered_since_s = math.nan
        self._last_respread_s = -math.inf
        self._last_average = None
        self._calibration = ImuCalibration()
        self._last_active_command_s = -math.inf  # a restarted simulator starts at rest
        self._averager.clear()
        self._gps_time_s = -math.inf
        self._sonar_time_s = -math.inf

    def on_frame(
        self,
        sample: SensorSample,
        compass_theta_rad: float,
        *,
        mode: Mode,
        armed: bool,
        manual: ManualInput | None,
        wall_time_s: float,
    ) -> ActuatorCommand:
        """Fuse one sensor frame and decide the next command."""
        t = sample.time_s
        dt = t - self._last_time_s if math.isfinite(self._last_time_s) else math.nan
        prev = self._last_sample
        self._last_time_s = t
        self._frame_dt_s = dt
        self._last_sample = sample
        if sample.gps is not None:
            self._gps_time_s = t
        if math.isfinite(sample.sonar_range_m):
            self._sonar_time_s = t
        if prev is not None and math.isfinite(dt) and dt > 0 and math.isfinite(sample.depth_m) and math.isfinite(prev.depth_m):
            rate = (sample.depth_m - prev.depth_m) / dt
            self._depth_rate_m_s += min(1.0, dt / 1.0) * (rate - self._depth_rate_m_s)  # ~1 s smoothing
        self.imu_ok = all(math.isfinite(v) for v in (sample.accel_u_m_s2, sample.accel_v_m_s2, sample.gyro_r_rad_s))
        step_cmd: ActuatorCommand | None = None
        if self._core is not None and math.isfinite(dt) and dt > 0 and self.imu_ok:
            # Predict + update (sonar, and the compass where the profile fuses it underwater) +
            # guidance on the new estimate (when a route is set).
            step_cmd = self._core.step(sample, dt, compass_theta_rad=compass_theta_rad)
        self._estimate_cache = None
        if sample.gps is not None:
            if self._on_fix(sample, compass_theta_rad):
                step_cmd = None  # the filter moved: guidance must run again on the new estimate
        else:
            self._averager.clear()
            self._calibration = ImuCalibration()
            self._last_average = None
        if self._core is not None and not t - self._last_watch_s < LOCALISED_WATCH_S:
            self._last_watch_s = t
            if self._watch_divergence(t, armed=armed, mode=mode):
                step_cmd = None  # the cloud was re-spread: guidance must run on the new estimate
            if self._watch_replan(t, armed=armed):
                step_cmd = None  # guidance ran on the route just replaced
            self._watch_localisation(t)
        self._command = self._decide(
            sample, mode=mode, armed=armed, manual=manual, wall_time_s=wall_time_s, step_cmd=step_cmd
        )
        if self._command.thrust_n != 0.0 or self._command.yaw_torque_n_m != 0.0:
            self._last_active_command_s = t
        return self._command

    def redecide(self, *, mode: Mode, armed: bool, manual: ManualInput | None, wall_time_s: float) -> ActuatorCommand:
        """Decide again on the last frame (a command changed while simulation time stands still)."""
        if self._last_sample is None:
            return self._command
        self._command = self._decide(self._last_sample, mode=mode, armed=armed, manual=manual, wall_time_s=wall_time_s)
        if self._command.thrust_n != 0.0 or self._command.yaw_torque_n_m != 0.0:
            self._last_active_command_s = self._last_sample.time_s
        return self._command

    def _watch_localisation(self, time_s: float) -> None:
        """STATUSTEXT on a change of the localised flag that lasts LOCALISED_DEBOUNCE_S."""
        est = self.estimate
        assert est is not None
        if self._announced_localised is None:
            self._announced_localised = est.localised
        if est.localised == self._announced_localised:
            self._flag_since_s = math.nan
            return
        if not math.isfinite(self._flag_since_s):
            self._flag_since_s = time_s
        if time_s - self._flag_since_s >= LOCALISED_DEBOUNCE_S:
            self._announced_localised = est.localised
            self._flag_since_s = math.nan
            if est.localised:
                self._notices.append((mavlink.MAV_SEVERITY_INFO, f"Localised (spread {est.spread_m:.1f} m)"))
            else:
                self._notices.append((mavlink.MAV_SEVERITY_WARNING, f"NOT localised (spread {est.spread_m:.1f} m)"))

    def _watch_divergence(self, time_s: float, *, armed: bool, mode: Mode) -> bool:
        """Detect a divergence and act on it (FS_NAV_ACTION); True if the cloud was re-spread."""
        est = self.estimate
        pf = self.filter
        assert est is not None and pf is not None
        # Only the innovation test starts an episode. An ESS collapse at a resampling clears
        # "localised" (health bits) but is no divergence by itself: a wide cloud over flat floor
        # that reaches informative terrain contracts in a few pings, which is the filter working.
        # Treated as one, it re-spread a filter 5 m off by 89 m on the harbour and lost it (SITL).
        if not est.diverged:
            if est.localised:
                self._spread_before_m = est.spread_m
            ep = self._divergence
            if ep is not None:
                # Over only once localised for as long as the announcement needs: a filter that
                # touches "localised" between two failed tests is still the same episode.
                if not est.localised:
                    self._recovered_since_s = math.nan
                elif not math.isfinite(self._recovered_since_s):
                    self._recovered_since_s = time_s
                elif time_s - self._recovered_since_s >= LOCALISED_DEBOUNCE_S:
                    log.info("navigation recovered after %.1f s (%d re-spreads)", time_s - ep.start_s, ep.respreads)
                    self._divergence = None
            return False
        self._recovered_since_s = math.nan
        values = self._params.values()
        action = int(values["FS_NAV_ACTION"])
        if self._divergence is None:
            mean, threshold, _ = pf.nis_status()
            reason = f"innovation test failed (NIS {mean:.1f} > {threshold:.1f})"
            before = self._spread_before_m if math.isfinite(self._spread_before_m) else est.spread_m
            self._divergence = Divergence(start_s=time_s, reason=reason, spread_before_m=before)
            log.error("navigation diverged at %.1f s: %s", time_s, reason)
            self._notices.append((mavlink.MAV_SEVERITY_CRITICAL, f"Navigation diverged: {reason}"))
        # Flagged at the filter's nis_quantile (health, notice); acted on only once the test
        # fails at its stricter nis_action_quantile: both actions discard what the filter knows.
        if not pf.divergence_confirmed:
            return False
        ep = self._divergence
        if action == tuning.FS_NAV_SURFACE:
            if not ep.surfacing and armed and mode is not Mode.SURFACE:
                self._divergence = replace(ep, surfacing=True)
                self._surface_request = "Failsafe: navigation diverged, surfacing"
            return False
        if action != tuning.FS_NAV_RESPREAD:
            return False
        # At most one re-spread per FS_NAV_RESPREAD, across episodes: a filter that stays
        # inconsistent is not reset every frame.
        if time_s - self._last_respread_s < float(values["FS_NAV_RESPREAD"]):
            return False
        sigma_m = max(RESPREAD_SPREAD_FACTOR * ep.spread_before_m, RESPREAD_MIN_CELLS * self._map.cell_m)
        pf.respread(sigma_m, sigma_theta_rad=RESPREAD_THETA_SIGMA_RAD)
        self._estimate_cache = None
        self._last_respread_s = time_s
        self._divergence = replace(ep, respreads=ep.respreads + 1)
        log.warning("navigation: particle cloud re-spread at %.1f s (sigma %.1f m)", time_s, sigma_m)
        self._notices.append(
            (mavlink.MAV_SEVERITY_WARNING, f"Navigation: re-spread the particle cloud (sigma {sigma_m:.0f} m)"))
        return True

    def _watch_replan(self, time_s: float, *, armed: bool) -> bool:
        """Plan the route being flown again, over the nearest informative terrain, when the filter
        weakens (:mod:`autopilot.replanning`, PLN_REPLAN, PLN_REPLAN_SPRD); True if replaced.

        Only while a route is followed (GUIDED goal or AUTO leg); the new route goes from the
        estimate to the same goal at the same depth, keeps the leg's identity for the mission
        executor, and is announced (STATUSTEXT, the Zenoh route key's ``reason``)."""
        route, est = self._route, self.estimate
        if not (armed and self._following and route is not None and est is not None):
            return False
        values = self._params.values()
        params = tuning.replan_params(values)
        # A divergence counts once the cloud has been re-spread around the estimate (FS_NAV_ACTION
        # 0): replanning from the estimate the innovation test has just refused would plan from a
        # wrong place, and with FS_NAV_ACTION 1 the vehicle surfaces instead.
        ep = self._divergence
        reason = self._replan.update(params, time_s=time_s, spread_m=est.spread_m,
                                     diverged=ep is not None and ep.respreads > 0)
        if reason is None:
            return False
        # Terrain whose one crossing would bring the 2-sigma spread to the re-arm level.
        sigma_m = params.rearm_fraction * params.spread_threshold_m / 2.0
        try:
            new = plan_recovery_route(
                self._map, (est.east_m, est.north_m), route.goal_en_m, vehicle_depth_m=route.depth_m,
                params=tuning.planner_params(values, self._map), sigma_m=sigma_m, aware=bool(int(values["PLN_AWARE"])),
                fence=self._fence_clearance,
            )
        except (PlanningError, ValueError) as exc:
            log.warning("replan (%s) failed: %s", reason, exc)
            self._notices.append((mavlink.MAV_SEVERITY_WARNING, f"Replan ({reason}) failed: {exc}"))
            return False
        via = new.via_en_m
        away_m = math.hypot(via[0] - est.east_m, via[1] - est.north_m) if via is not None else math.nan
        self.replans += 1
        self._apply_route(replace(route, route=new, reason=f"replan: {reason}"))
        if route.source == "guided" and self._goal is not None:
            self._goal = replace(self._goal, route=new)
        text = f"Replanning ({reason}): via informative terrain {away_m:.0f} m away, {new.length_m:.0f} m route"
        log.warning("%s", text)
        self._notices.append((mavlink.MAV_SEVERITY_WARNING, text))
        return True

    def _on_fix(self, sample: SensorSample, compass_theta_rad: float) -> bool:
        """Use a GPS fix; True if the filter was reset."""
        fix = sample.gps
        assert fix is not None
        if not (math.isfinite(fix.lat_deg) and math.isfinite(fix.lon_deg)):
            return False
        east, north = (float(v) for v in self._map.to_local(fix.lat_deg, fix.lon_deg))
        if not (math.isfinite(east) and math.isfinite(north)):
            return False
        accuracy = fix.horiz_accuracy_m if math.isfinite(fix.horiz_accuracy_m) and fix.horiz_accuracy_m > 0 else 2.5
        at_rest = sample.time_s - self._last_active_command_s >= self._surface_params.rest_after_thrust_s
        theta = compass_theta_rad
        if not math.isfinite(theta):
            est = self.estimate
            theta = est.theta_rad if est is not None else 0.0
        if at_rest:
            avg = self._averager.add(
                time_s=sample.time_s, east_m=east, north_m=north, accuracy_m=accuracy, compass_theta_rad=theta
            )
            self._calibration.add(sample)  # raw readings: at rest they are the biases
            self._last_average = avg
            self._reset_at_rest(avg, theta)
            if not self._home_frozen:
                self._home_en_m = (avg.east_m, avg.north_m)
            return True
        self._averager.clear()
        self._calibration = ImuCalibration()
        self._last_average = None
        est = self.estimate
        lost = self._divergence is not None or (est is not None and not est.localised)
        if self._core is None or lost or (est is not None and est.spread_m > 2.0 * accuracy):
            # A fix says more than the filter, or than a filter that has lost the vehicle (e.g.
            # surfaced after a divergence: its spread can be small and wrong): restart around
            # it, keeping the IMU calibration.
            self._reset(east, north, theta, sigma_m=accuracy)
            if self._home_en_m is None:
                self._home_en_m = (east, north)
            return True
        return False

    def apply_params(self) -> None:
        """Parameters changed: rebuild the core now if it would be at the next frame anyway
        (at rest at the surface), so a change made while simulation time is held applies."""
        avg = self._last_average
        if avg is not None and self._core is not None and self._core.config != self._config():
            self._reset_at_rest(avg, avg.theta_rad if math.isfinite(avg.theta_rad) else self.estimate.theta_rad)

    def _reset_at_rest(self, avg: AveragedFix, compass_theta_rad: float) -> None:
        theta = avg.theta_rad if math.isfinite(avg.theta_rad) else compass_theta_rad
        if self._calibration.n_samples >= 2:
            # AutopilotCore.apply_calibration() with our own position sigma: readings corrected
            # by the measured biases, the bias states model the residual with a prior of the
            # calibration's standard errors x 1.5 (its allowance for the bias's wander).
            self._imu_bias = self._calibration.biases()
            se_u, se_v, se_g = self._calibration.standard_errors()
            self._bias_sigmas = (1.5 * max(se_u, se_v), 1.5 * se_g)
        self._reset(avg.east_m, avg.north_m, theta, sigma_m=avg.sigma_m)

    def _config(self) -> AutopilotConfig:
        if self._config_version != self._params.version:
            self._config_cache = tuning.autopilot_config(self._params.values(), self._map)
            self._config_version = self._params.version
        return self._config_cache

    def _reset(self, east_m: float, north_m: float, theta_rad: float, *, sigma_m: float) -> None:
        config = self._config()
        if self._core is None or self._core.config != config:
            if self._core is not None:
                log.info("navigation core rebuilt with new parameters")
            self._core = _ServiceCore(config, self._map, self._rng)
            self._core.initialise(east_m=east_m, north_m=north_m, theta_rad=theta_rad)
            if self._route is not None:  # the route being flown goes on in the new core
                self._core.set_route(self._route.route.waypoints_en_m, cruise_speed_m_s=self._route.cruise_speed_m_s,
                                     acceptance_radius_m=self._route.acceptance_radius_m)
        self._core.set_imu_bias(*self._imu_bias)
        sa, sg = self._bias_sigmas if self._bias_sigmas is not None else (None, None)
        self._core.filter.reset(
            east_m, north_m, theta_rad, sigma_east_m=sigma_m, sigma_north_m=sigma_m,
            sigma_accel_bias_m_s2=sa, sigma_gyro_bias_rad_s=sg,
        )
        self._estimate_cache = None

    def _decide(
        self,
        sample: SensorSample,
        *,
        mode: Mode,
        armed: bool,
        manual: ManualInput | None,
        wall_time_s: float,
        step_cmd: ActuatorCommand | None = None,
    ) -> ActuatorCommand:
        self._following = False
        if not armed or mode is not Mode.AUTO or self._core is None:
            self._mission.disengage()
        if not armed or mode is Mode.SURFACE or self._core is None:
            self._depth_cmd_m = 0.0
            return ZERO_COMMAND
        if mode is Mode.MANUAL:
            return self._manual(sample, manual, wall_time_s)
        if self._paused and mode in (Mode.GUIDED, Mode.AUTO):
            self._mission.disengage()  # an active mission is PAUSED; continuing resumes it
            return replace(ZERO_COMMAND, depth_cmd_m=self._depth_cmd_m)
        if mode is Mode.AUTO:
            return self._auto(sample, step_cmd)
        if mode is Mode.GUIDED and self._goal is not None and not self._goal_reached:
            self._following = True
            self._depth_cmd_m = self._goal.depth_m
            if step_cmd is not None:
                cmd = step_cmd  # AutopilotCore.step() already ran guidance on this frame's estimate
            else:
                yaw_rate = sample.gyro_r_rad_s - self._imu_bias[2] if self.imu_ok else 0.0
                cmd = self._core.command(yaw_rate)
            self._announce_go_around()
            if self._core.route_finished:
                self._goal_reached = True
                self._following = False
                # The follower accepts the goal only with the estimate inside GUID_ACC_RAD, or
                # gives up after its go-arounds (autopilot.guidance); say which, how far the
                # estimate was, and how far the estimate itself may be off: its 2-sigma is
                # NavEstimate.spread_m (2 x the std along the covariance's major axis).
                est = self.estimate
                g = self._core.last_guidance
                off = g.arrival_distance_m if g is not None and math.isfinite(g.arrival_distance_m) else (
                    math.hypot(est.east_m - self._goal.east_m, est.north_m - self._goal.north_m) if est else math.nan)
                radius_m = self._core.config.guidance.acceptance_radius_m
                two_sigma_m = est.spread_m if est is not None else math.nan
                tail = f"(radius {radius_m:g} m, estimate 2-sigma {two_sigma_m:.1f} m)"
                if g is not None and g.arrival_missed:
                    n = g.go_arounds
                    plural = "" if n == 1 else "s"
                    text = f"Goal missed: estimate {off:.1f} m from it after {n} go-around{plural} {tail}"
                    log.warning("%s", text)
                    self._notices.append((mavlink.MAV_SEVERITY_WARNING, text))
                else:
                    text = f"Goal reached: estimate {off:.1f} m from it {tail}"
                    log.info("%s", text)
                    self._notices.append((mavlink.MAV_SEVERITY_INFO, text))
                return replace(ZERO_COMMAND, depth_cmd_m=self._depth_cmd_m)
            return replace(cmd, depth_cmd_m=self._depth_cmd_m)
        return replace(ZERO_COMMAND, depth_cmd_m=self._depth_cmd_m)

    def _announce_go_around(self) -> None:
        """INFO when the follower starts a go-around (it missed the final approach)."""
        g = self._core.last_guidance if self._core is not None else None
        if g is None or not g.going_around or g.go_arounds <= self._go_arounds_announced:
            return
        self._go_arounds_announced = g.go_arounds
        limit = self._core.config.guidance.max_go_arounds
        text = (f"Missed the approach ({g.distance_to_waypoint_m:.1f} m from it by the estimate): "
                f"going around ({g.go_arounds}/{limit})")
        log.info("%s", text)
        self._notices.append((mavlink.MAV_SEVERITY_INFO, text))

    # --- AUTO ---------------------------------------------------------------------------------
    def _apply_route(self, route: ActiveRoute) -> None:
        """Hand a route to the follower (a new route id each time)."""
        assert self._core is not None
        self._route_counter += 1
        self._route = replace(route, route_id=self._route_counter)
        # A mission's own DO_CHANGE_SPEED item is the later word for its legs; a GCS's command
        # speed otherwise (set_speed_override).
        speed = route.cruise_speed_m_s if route.cruise_speed_m_s is not None else self._speed_override_m_s
        self._core.set_route(route.route.waypoints_en_m, cruise_speed_m_s=speed,
                             acceptance_radius_m=route.acceptance_radius_m)
        self._go_arounds_announced = 0
        if route.source != "mission":
            self._mission_route_id = None

    def _executor_settings(self) -> ExecutorSettings:
        version = (self._params.version, self._fence_version)
        if self._mission_settings is None or self._mission_settings_version != version:
            values = self._params.values()
            planner = plan_route if int(values["PLN_AWARE"]) else plan_shortest_route
            params = tuning.planner_params(values, self._map)
            fence = self._fence_clearance

            def plan_leg(start, goal, depth_m: float) -> PlannedRoute:
                return planner(self._map, start, goal, vehicle_depth_m=depth_m, params=params, fence=fence)

            self._mission_settings = ExecutorSettings(acceptance_radius_m=float(values["GUID_ACC_RAD"]),
                                                      plan_leg=plan_leg)
            self._mission_settings_version = version
        return self._mission_settings

    def _auto(self, sample: SensorSample, step_cmd: ActuatorCommand | None) -> ActuatorCommand:
        assert self._core is not None
        ex = self._mission
        t = sample.time_s
        waiting = ex.state in (MissionState.NOT_STARTED, MissionState.PAUSED) and not ex.blocked
        if self._mission_force or t >= self._mission_due_s or waiting:
            # The estimate costs a pass over the particles: only when the executor can use it.
            est = self.estimate if (waiting or ex.state is MissionState.ACTIVE) else None
            following_leg = self._route is not None and self._route.source == "mission"
            finished = self._mission_route_id if (following_leg and self._core.route_finished) else None
            self._mission_target = ex.update(
                now_s=t,
                position_en_m=(est.east_m, est.north_m) if est is not None else None,
                depth_m=sample.depth_m,
                finished_route_id=finished,
                home_en_m=self._home_en_m,
                settings=self._executor_settings(),
            )
            self._mission_due_s = t + MISSION_STEP_S
            self._mission_force = False
        target = self._mission_target
        if target.kind is TargetKind.FOLLOW:
            leg = target.leg
            assert leg is not None
            if self._mission_route_id != leg.route_id:
                self._apply_route(ActiveRoute(
                    route_id=0, source="mission", route=leg.route, depth_m=leg.depth_m, goal_en_m=leg.target_en_m,
                    mission_seq=leg.seq, leg_index=leg.index, leg_count=leg.count,
                    cruise_speed_m_s=leg.cruise_speed_m_s, acceptance_radius_m=leg.acceptance_radius_m))
                self._mission_route_id = leg.route_id
                self._replan.reset()
                step_cmd = None  # the step ran guidance on the previous route
            self._following = True
            self._depth_cmd_m = leg.depth_m
            if step_cmd is not None:
                cmd = step_cmd
            else:
                yaw_rate = sample.gyro_r_rad_s - self._imu_bias[2] if self.imu_ok else 0.0
                cmd = self._core.command(yaw_rate)
            self._announce_go_around()
            if self._core.route_finished:
                self._mission_force = True  # the executor decides what comes next, on the next frame
                self._following = False
                return replace(ZERO_COMMAND, depth_cmd_m=self._depth_cmd_m)
            return replace(cmd, depth_cmd_m=self._depth_cmd_m)
        if target.kind is TargetKind.SURFACE:
            self._depth_cmd_m = 0.0
            return ZERO_COMMAND
        if target.depth_m is not None:
            self._depth_cmd_m = target.depth_m
        return replace(ZERO_COMMAND, depth_cmd_m=self._depth_cmd_m)

    def _manual(self, sample: SensorSample, manual: ManualInput | None, wall_time_s: float) -> ActuatorCommand:
        if manual is None or wall_time_s - manual.wall_time_s > MANUAL_INPUT_TIMEOUT_S:
            return replace(ZERO_COMMAND, depth_cmd_m=self._depth_cmd_m)
        cfg = self._config().guidance
        dt = self._frame_dt_s if math.isfinite(self._frame_dt_s) else 0.0
        step_m = manual.depth_rate_fraction * MANUAL_DEPTH_RATE_M_S * dt  # stick up = shallower
        self._depth_cmd_m = min(max(self._depth_cmd_m - step_m, 0.0), MAX_DEPTH_M)
        return ActuatorCommand(
            thrust_n=min(max(manual.thrust_fraction, 0.0), 1.0) * cfg.max_thrust_n,
            # Joystick right = clockwise = minus the paper's counter-clockwise torque.
            yaw_torque_n_m=-min(max(manual.yaw_fraction, -1.0), 1.0) * cfg.max_yaw_torque_n_m,
            depth_cmd_m=self._depth_cmd_m,
        )
