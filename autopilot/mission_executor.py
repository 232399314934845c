"""AUTO mode: the mission sequencer, a pure state machine (no I/O, no clock, no randomness).

Given the accepted plan (:class:`mission.mission_items.MissionPlan`), the vehicle's ESTIMATED
position (never the truth), its measured depth and the simulation time, :meth:`MissionExecutor.update`
returns what the vehicle should do now (a :class:`Target`) and queues events
(:class:`ItemReached`, :class:`CurrentChanged`, :class:`StateChanged`, :class:`Notice`) for the
caller to turn into MAVLink (MISSION_ITEM_REACHED, MISSION_CURRENT, STATUSTEXT).

Items (the typed items of ``mission.mission_items``):

- ``Waypoint`` (NAV_WAYPOINT): a *leg* is planned from the current estimate to the point, at the
  item's depth, with the injected leg planner (``autopilot.planner.plan_route``, or the shortest
  route with ``PLN_AWARE = 0``); the route is followed (:class:`Target` FOLLOW, the caller hands
  it to ``AutopilotCore.set_route``). The item is reached when the estimate is within its
  acceptance radius (param2; 0 = the ``GUID_ACC_RAD`` default in :class:`ExecutorSettings`).
  The route follower accepts the leg's last waypoint only inside its own radius (GUID_ACC_RAD),
  going around when it misses the approach, and gives up after its ``max_go_arounds``
  (:mod:`autopilot.guidance`). When it finishes with the estimate outside the item's radius (it
  gave up, or the item's radius is smaller than GUID_ACC_RAD) the item is *missed*: a WARNING
  :class:`Notice` says by how much, and the mission moves on as ArduPilot does after a waypoint
  it flew past ("Passed waypoint"): the item completes (MISSION_ITEM_REACHED, which tells a
  ground station the item is done, not that it was hit) and its hold, loiter or surfacing
  follows where the vehicle is. Stopping instead would leave a vehicle that cannot hover
  circling or drifting at zero thrust with the rest of the plan unflown. ``hold_s`` > 0 then
  holds (zero thrust at the item's depth) for that many seconds of simulation time.
- ``LoiterTime`` (NAV_LOITER_TIME): a leg to the point (arrival radius max(param3, the default)),
  then hold there for param1 seconds of SIMULATION time: zero thrust at the item's depth (the
  LAUV has no reverse and coasts to a stop near the point; it does not orbit).
- ``ReturnToLaunch`` (NAV_RETURN_TO_LAUNCH): a leg to home (the surface fix where the dive
  began) at the depth the mission is flying at (0 = at the surface if no leg has dived yet).
- ``Surface`` (NAV_LAND, ArduSub's surfacing): with a position, a leg there first (at the
  mission depth; at the surface if the point cannot be reached at depth); then zero thrust and
  depth command 0 until the depth sensor reads at most ``surfaced_depth_m`` (the GPS antenna is
  out of the water), or ``surface_timeout_s`` of simulation time passed (a warning says so).
- ``ChangeSpeed`` (DO_CHANGE_SPEED): the cruise speed of the LATER legs (param2 m/s, through the
  water or over ground alike: there is no current model; -1 no change; -2 back to ``GUID_SPEED``).
  Reached at once.
- anything else cannot be in an accepted plan (the validator refuses it); if it were, it is
  skipped with a warning and no MISSION_ITEM_REACHED.

Every item that completes emits :class:`ItemReached` (as ArduPilot, also for DO items and for
NAV_LAND once surfaced). A leg that cannot be planned (``PlanningError``) pauses the mission
(PAUSED, a warning :class:`Notice`) and the vehicle holds; it stays paused until an operator
acts (MISSION_START, set current, or a new request for AUTO), which plans the leg again.

Mission states (MAV_MISSION_STATE): NO_MISSION (empty plan), NOT_STARTED (loaded, never flown
since), ACTIVE (flying: AUTO and armed), PAUSED (left AUTO, disarmed, or a leg failed), COMPLETE
(the last item, or the last item MISSION_START asked for, completed). The mission runs only while
``engaged`` (AUTO and armed): engaging a NOT_STARTED or PAUSED mission makes it ACTIVE from the
current item (a paused leg is planned again from where the vehicle is); disengaging an ACTIVE
one pauses it. At COMPLETE the vehicle holds: zero thrust, at depth 0 if the last item surfaced,
else at the last leg's depth (the same hold as a reached GUIDED goal).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, Union

from autopilot.planner import PlannedRoute, PlanningError
from mission.mission_items import (
    EMPTY_PLAN,
    ChangeSpeed,
    GeoPosition,
    LocalNedPosition,
    LoiterTime,
    MissionItem,
    MissionPlan,
    ReturnToLaunch,
    SPEED_DEFAULT,
    SPEED_NO_CHANGE,
    Surface,
    Waypoint,
)

SEV_WARNING = 4  # MAV_SEVERITY_WARNING
SEV_INFO = 6  # MAV_SEVERITY_INFO

EN = tuple[float, float]  # (east_m, north_m) in the map's local frame
LegPlanner = Callable[[EN, EN, float], PlannedRoute]  # (start, goal, depth) -> route; raises PlanningError


class MissionState(enum.IntEnum):
    """MAV_MISSION_STATE."""

    NO_MISSION = 1
    NOT_STARTED = 2
    ACTIVE = 3
    PAUSED = 4
    COMPLETE = 5


class TargetKind(enum.Enum):
    IDLE = "idle"  # not engaged: the caller's own behaviour applies
    FOLLOW = "follow"  # follow ``leg.route`` at ``leg.depth_m``
    HOLD = "hold"  # zero thrust at ``depth_m`` (None = keep the depth commanded now)
    SURFACE = "surface"  # zero thrust, depth command 0


class Localiser(Protocol):
    def to_local(self, lat_deg, lon_deg): ...


@dataclass(frozen=True, kw_only=True)
class ExecutorSettings:
    """What the vehicle's parameters say (rebuilt by the caller when they change)."""

    acceptance_radius_m: float  # GUID_ACC_RAD: waypoints with param2 = 0
    plan_leg: LegPlanner
    surfaced_depth_m: float = 0.5  # the simulated GPS antenna is out of the water above 0.5 m
    surface_timeout_s: float = 300.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.acceptance_radius_m) and self.acceptance_radius_m > 0):
            raise ValueError(f"acceptance_radius_m must be > 0, got {self.acceptance_radius_m}")


@dataclass(frozen=True, kw_only=True)
class Leg:
    """One planned leg: the route from where the vehicle was to an item's point."""

    route_id: int  # unique per executor: a new id = a new route to hand to the follower
    seq: int  # the mission item it flies to
    index: int  # 1-based leg number in the plan
    count: int  # legs in the plan
    route: PlannedRoute
    target_en_m: EN
    depth_m: float
    cruise_speed_m_s: float | None  # None = the guidance default (GUID_SPEED)
    acceptance_radius_m: float

    @property
    def text(self) -> str:
        return (f"Leg {self.index}/{self.count}: item {self.seq}, {len(self.route.waypoints_en_m)} waypoints, "
                f"{self.route.length_m:.0f} m")


@dataclass(frozen=True, kw_only=True)
class Target:
    kind: TargetKind
    depth_m: float | None = None
    leg: Leg | None = None


IDLE = Target(kind=TargetKind.IDLE)
HOLD_HERE = Target(kind=TargetKind.HOLD)
SURFACE = Target(kind=TargetKind.SURFACE, depth_m=0.0)


@dataclass(frozen=True)
class ItemReached:
    seq: int


@dataclass(frozen=True)
class CurrentChanged:
    seq: int


@dataclass(frozen=True)
class StateChanged:
    state: MissionState


@dataclass(frozen=True)
class Notice:
    severity: int
    text: str


Event = Union[ItemReached, CurrentChanged, StateChanged, Notice]


class _Phase(enum.Enum):
    START = "start"  # the current item has not been entered yet
    TRANSIT = "transit"  # following the leg
    HOLD = "hold"  # holding until ``_hold_until_s``
    SURFACING = "surfacing"


def _travels(item: MissionItem) -> bool:
    return isinstance(item, (Waypoint, LoiterTime, ReturnToLaunch)) or (isinstance(item, Surface) and not item.here)


class MissionExecutor:
    """The AUTO sequencer of the module docstring. Not thread-safe; one per vehicle."""

    def __init__(self, bathymetry: Localiser) -> None:
        self._map = bathymetry
        self._plan: MissionPlan = EMPTY_PLAN
        self._state = MissionState.NO_MISSION
        self._seq = 0
        self._last_seq: int | None = None  # MISSION_START's last item (None = to the end)
        self._phase = _Phase.START
        self._leg: Leg | None = None
        self._hold_until_s = math.nan
        self._phase_since_s = math.nan
        self._blocked = False  # paused by a leg that could not be planned
        self._speed: float | None = None  # DO_CHANGE_SPEED; None = default
        self._depth_m = 0.0  # the depth the mission flies at (the last leg's)
        self._final = HOLD_HERE
        self._route_counter = 0
        self._events: list[Event] = []
        self._leg_index: tuple[int, ...] = ()
        self._leg_count = 0

    # --- state ------------------------------------------------------------------------------
    @property
    def plan(self) -> MissionPlan:
        return self._plan

    @property
    def state(self) -> MissionState:
        return self._state

    @property
    def current_seq(self) -> int:
        return self._seq

    @property
    def total(self) -> int:
        return len(self._plan)

    @property
    def leg(self) -> Leg | None:
        """The leg being flown (or held at), None when there is none."""
        return self._leg if self._state is MissionState.ACTIVE else None

    @property
    def cruise_speed_m_s(self) -> float | None:
        return self._speed

    @property
    def blocked(self) -> bool:
        return self._blocked

    def drain_events(self) -> list[Event]:
        out, self._events = self._events, []
        return out

    # --- operator actions ---------------------------------------------------------------------
    def load(self, plan: MissionPlan) -> None:
        """A new accepted plan (or the stored one at start): NOT_STARTED at item 0."""
        self._plan = plan
        counts, n = [], 0
        for item in plan.items:
            if _travels(item):
                n += 1
            counts.append(n)
        self._leg_index = tuple(counts)
        self._leg_count = n
        self._last_seq = None
        self._speed = None
        self._blocked = False
        self._final = HOLD_HERE
        self._set_current(0, force=True)
        self._restart_item()
        self._set_state(MissionState.NO_MISSION if len(plan) == 0 else MissionState.NOT_STARTED)

    def start(self, first: int, last: int | None = None) -> str | None:
        """MAV_CMD_MISSION_START: run from ``first`` (to ``last``; None = the end). None if done,
        else why not. The mission becomes ACTIVE once engaged (at once if it already is)."""
        n = len(self._plan)
        if n == 0:
            return "no mission loaded"
        if not (isinstance(first, int) and 0 <= first < n):
            return f"first item {first} does not exist (plan has {n} items)"
        if last is not None and not (isinstance(last, int) and first <= last < n):
            last = None
        self._last_seq = last
        self._blocked = False
        self._set_current(first)
        self._restart_item()
        if self._state is not MissionState.ACTIVE:
            self._set_state(MissionState.NOT_STARTED)
        return None

    def set_current(self, seq: int) -> str | None:
        """MISSION_SET_CURRENT / MAV_CMD_DO_SET_MISSION_CURRENT: continue at ``seq`` (an ACTIVE
        mission goes there at once; a COMPLETE one becomes PAUSED at it, as the command's spec
        says, and so resumes there when engaged)."""
        n = len(self._plan)
        if not (isinstance(seq, int) and 0 <= seq < n):
            return f"mission item {seq} does not exist (plan has {n} items)"
        if self._last_seq is not None and seq > self._last_seq:
            self._last_seq = None
        self._blocked = False
        self._set_current(seq)
        self._restart_item()
        if self._state is MissionState.COMPLETE:
            self._set_state(MissionState.PAUSED)
        return None

    def auto_requested(self) -> None:
        """An operator asked for AUTO (even if already in it): a COMPLETE mission starts over
        from item 0; a mission paused by a failed leg tries that leg again."""
        if self._state is MissionState.COMPLETE:
            self._last_seq = None
            self._set_current(0)
            self._restart_item()
            self._set_state(MissionState.NOT_STARTED)
        elif self._blocked:
            self._blocked = False
            self._restart_item()

    def disengage(self) -> None:
        """Left AUTO or disarmed: an ACTIVE mission pauses (the current item is flown again,
        from where the vehicle then is, when it is engaged again)."""
        if self._state is MissionState.ACTIVE:
            self._restart_item()
            self._set_state(MissionState.PAUSED)

    # --- the step -----------------------------------------------------------------------------
    def update(
        self,
        *,
        now_s: float,
        position_en_m: EN | None,
        depth_m: float,
        finished_route_id: int | None,
        home_en_m: EN | None,
        settings: ExecutorSettings,
    ) -> Target:
        """What to do now, while engaged (AUTO and armed). ``finished_route_id`` is the route id
        of the leg whose route the follower has finished (None if it has not)."""
        state = self._state
        if state is MissionState.NO_MISSION:
            return HOLD_HERE
        if state is MissionState.COMPLETE:
            return self._final
        if state in (MissionState.NOT_STARTED, MissionState.PAUSED):
            if self._blocked:
                return HOLD_HERE
            self._set_state(MissionState.ACTIVE)
        # ACTIVE: items that complete at once (DO items, reached points) chain within one call.
        for _ in range(len(self._plan) + 1):
            target = self._step(now_s, position_en_m, depth_m, finished_route_id, home_en_m, settings)
            if target is not None:
                return target
            if self._state is MissionState.COMPLETE:
                return self._final
        return HOLD_HERE  # unreachable: every pass either returns, completes or advances the sequence

    # --- internals ----------------------------------------------------------------------------
    def _set_state(self, state: MissionState) -> None:
        if state is not self._state:
            self._state = state
            self._events.append(StateChanged(state))

    def _set_current(self, seq: int, *, force: bool = False) -> None:
        if seq != self._seq or force:
            self._seq = seq
            self._events.append(CurrentChanged(seq))

    def _restart_item(self) -> None:
        self._phase = _Phase.START
        self._leg = None
        self._hold_until_s = math.nan
        self._phase_since_s = math.nan

    def _pause(self, reason: str) -> Target:
        self._blocked = True
        self._restart_item()
        self._events.append(Notice(SEV_WARNING, f"Mission paused: item {self._seq}: {reason}"))
        self._set_state(MissionState.PAUSED)
        return HOLD_HERE

    def _complete_item(self, final: Target) -> None:
        seq = self._seq
        self._events.append(ItemReached(seq))
        last = self._last_seq if self._last_seq is not None else len(self._plan) - 1
        self._restart_item()
        if seq >= last:
            self._final = final
            self._events.append(Notice(SEV_INFO, f"Mission complete ({len(self._plan)} items)"))
            self._set_state(MissionState.COMPLETE)
        else:
            self._set_current(seq + 1)

    def _point_en(self, item) -> EN:
        pos = item.position
        if isinstance(pos, LocalNedPosition):
            return (float(pos.east_m), float(pos.north_m))
        assert isinstance(pos, GeoPosition)
        east, north = self._map.to_local(pos.lat_deg, pos.lon_deg)
        return (float(east), float(north))

    def _plan_leg(self, start: EN, goal: EN, depth_m: float, radius_m: float, settings: ExecutorSettings) -> Leg:
        route = settings.plan_leg(start, goal, depth_m)  # raises PlanningError / ValueError
        self._route_counter += 1
        seq = self._seq
        return Leg(route_id=self._route_counter, seq=seq, index=self._leg_index[seq], count=self._leg_count,
                   route=route, target_en_m=goal, depth_m=depth_m, cruise_speed_m_s=self._speed,
                   acceptance_radius_m=radius_m)

    def _step(self, now_s, position, depth_m, finished_route_id, home, settings) -> Target | None:
        item = self._plan.items[self._seq]
        if self._phase is _Phase.START:
            return self._enter(item, now_s, position, home, settings)
        if self._phase is _Phase.TRANSIT:
            leg = self._leg
            assert leg is not None
            off_m = math.dist(position, leg.target_en_m) if position is not None else math.nan
            if off_m <= leg.acceptance_radius_m:
                return self._arrived(item, now_s)
            if finished_route_id != leg.route_id:
                return Target(kind=TargetKind.FOLLOW, depth_m=leg.depth_m, leg=leg)
            # The follower is done but the estimate is not inside the item's radius: a miss,
            # said as one (module docstring), then on as after an arrival.
            where = f"estimate {off_m:.1f} m from it" if math.isfinite(off_m) else "no estimate"
            self._events.append(Notice(SEV_WARNING, f"Item {self._seq}: missed, {where} "
                                                     f"(radius {leg.acceptance_radius_m:g} m); moving on"))
            return self._arrived(item, now_s)
        if self._phase is _Phase.HOLD:
            if now_s >= self._hold_until_s:
                self._complete_item(Target(kind=TargetKind.HOLD, depth_m=self._depth_m))
                return None
            return Target(kind=TargetKind.HOLD, depth_m=self._depth_m, leg=self._leg)
        # SURFACING
        if math.isfinite(depth_m) and depth_m <= settings.surfaced_depth_m:
            self._depth_m = 0.0
            self._complete_item(SURFACE)
            return None
        if now_s - self._phase_since_s >= settings.surface_timeout_s:
            self._events.append(Notice(SEV_WARNING, f"item {self._seq}: not at the surface after "
                                                     f"{settings.surface_timeout_s:.0f} s (depth {depth_m:.1f} m)"))
            self._depth_m = 0.0
            self._complete_item(SURFACE)
            return None
        return SURFACE

    def _enter(self, item, now_s, position, home, settings) -> Target | None:
        if isinstance(item, ChangeSpeed):
            if item.speed_m_s == SPEED_DEFAULT:
                self._speed = None
                text = "default"
            elif item.speed_m_s != SPEED_NO_CHANGE and item.speed_m_s > 0:
                self._speed = float(item.speed_m_s)
                text = f"{self._speed:g} m/s"
            else:
                text = "unchanged"
            self._events.append(Notice(SEV_INFO, f"Item {self._seq}: cruise speed {text} for the next legs"))
            self._complete_item(HOLD_HERE)
            return None
        if isinstance(item, Surface) and item.here:
            self._phase = _Phase.SURFACING
            self._phase_since_s = now_s
            self._events.append(Notice(SEV_INFO, f"Item {self._seq}: surfacing"))
            return SURFACE
        if not _travels(item):
            self._events.append(Notice(SEV_WARNING, f"Item {self._seq}: command {getattr(item, 'command', '?')} "
                                                     "not supported, skipped"))
            self._restart_item()
            last = self._last_seq if self._last_seq is not None else len(self._plan) - 1
            if self._seq >= last:
                self._final = HOLD_HERE
                self._set_state(MissionState.COMPLETE)
            else:
                self._set_current(self._seq + 1)
            return None
        if position is None:
            return HOLD_HERE  # no estimate yet: wait (nothing to plan from)
        radius = settings.acceptance_radius_m
        if isinstance(item, Waypoint):
            goal, depth = self._point_en(item), float(item.position.depth_m)
            if item.acceptance_radius_m > 0:
                radius = float(item.acceptance_radius_m)
        elif isinstance(item, LoiterTime):
            goal, depth = self._point_en(item), float(item.position.depth_m)
            radius = max(radius, float(item.radius_m))
        elif isinstance(item, ReturnToLaunch):
            if home is None:
                return self._pause("no home position to return to")
            goal, depth = (float(home[0]), float(home[1])), self._depth_m
        else:  # Surface at a point: go there at the mission depth first
            goal, depth = self._point_en(item), self._depth_m
        try:
            leg = self._plan_leg(position, goal, depth, radius, settings)
        except (PlanningError, ValueError) as exc:
            if not (isinstance(item, Surface) and depth > 0):
                return self._pause(str(exc))
            try:  # the point may be too shallow to reach at depth: go at the surface
                leg = self._plan_leg(position, goal, 0.0, radius, settings)
            except (PlanningError, ValueError) as exc2:
                return self._pause(str(exc2))
        self._leg = leg
        self._depth_m = leg.depth_m
        self._phase = _Phase.TRANSIT
        self._phase_since_s = now_s
        self._events.append(Notice(SEV_INFO, leg.text))
        return Target(kind=TargetKind.FOLLOW, depth_m=leg.depth_m, leg=leg)

    def _arrived(self, item, now_s) -> Target | None:
        if isinstance(item, Waypoint) and item.hold_s > 0:
            hold = float(item.hold_s)
        elif isinstance(item, LoiterTime):
            hold = float(item.time_s)
        elif isinstance(item, Surface):
            self._phase = _Phase.SURFACING
            self._phase_since_s = now_s
            self._events.append(Notice(SEV_INFO, f"Item {self._seq}: surfacing"))
            return SURFACE
        else:
            self._complete_item(Target(kind=TargetKind.HOLD, depth_m=self._depth_m))
            return None
        self._phase = _Phase.HOLD
        self._phase_since_s = now_s
        self._hold_until_s = now_s + hold
        self._events.append(Notice(SEV_INFO, f"Item {self._seq}: holding {hold:g} s"))
        return Target(kind=TargetKind.HOLD, depth_m=self._depth_m, leg=self._leg)
