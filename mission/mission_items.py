"""Mission items: the typed model, their MISSION_ITEM_INT wire form, plans and vehicle validation.

Three layers, each a frozen value:

- :class:`WireItem` is one MISSION_ITEM_INT exactly as it travels (seq, frame, command, current,
  autocontinue, param1..4 as float32, x/y as int32, z as float32, mission_type). The protocol
  machine (:mod:`mission.mission_protocol`) and the file readers speak it.
- Typed items (:class:`Waypoint`, :class:`LoiterTime`, :class:`ReturnToLaunch`,
  :class:`Surface`, :class:`ChangeSpeed`) carry every parameter their command defines, with units
  in the names; :class:`RawItem` holds anything else (an unknown command, or a known command in a
  frame it does not take), so that a ground station can still send it and hear the vehicle's
  refusal. :func:`item_from_wire` / ``item.to_wire(seq)`` convert.
- :class:`MissionPlan`: the items of one mission type plus its ``opaque_id``.

Conventions (ArduSub's, documented in ``docs/missions.md``):

- **Depth** is positive down. Global frames carry altitude, and the sea surface is altitude 0
  (home is at the surface), so ``z = -depth_m`` in MAV_FRAME_GLOBAL(_INT) and
  MAV_FRAME_GLOBAL_RELATIVE_ALT(_INT); in MAV_FRAME_LOCAL_NED ``z = depth_m`` (down).
- **Positions**: global frames have x = latitude, y = longitude, both in degE7 on the wire (also
  for the non-INT frame numbers 0 and 3, as QGroundControl, PX4 and ArduPilot do in
  MISSION_ITEM_INT); MAV_FRAME_LOCAL_NED has x = north, y = east in metres * 1e4, in the map's
  local frame (origin at the map's (0, 0), as the autopilot's SET_POSITION_TARGET_LOCAL_NED).
- Commands without a position (DO_CHANGE_SPEED, RETURN_TO_LAUNCH, NAV_LAND "here") use
  MAV_FRAME_MISSION; the global frames are also accepted for them because Mission Planner writes
  frame 3 for every line; their x/y/z are ignored.
- A parameter a command does not use (the spec's "empty"/"reserved") is not stored in the typed
  item and goes out as 0.

Equality of items is equality of their wire encoding (so NaN "unchanged" parameters compare
equal, and 41.15000001 deg equals its degE7 rounding): a plan is equal to its own round trip.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import ClassVar, Union

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from mission.bathymetry import BathymetryMap

# --- MAVLink numbers used here -----------------------------------------------------------------
FRAME_GLOBAL = mavlink.MAV_FRAME_GLOBAL  # 0
FRAME_LOCAL_NED = mavlink.MAV_FRAME_LOCAL_NED  # 1
FRAME_MISSION = mavlink.MAV_FRAME_MISSION  # 2
FRAME_GLOBAL_RELATIVE_ALT = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT  # 3
FRAME_GLOBAL_INT = mavlink.MAV_FRAME_GLOBAL_INT  # 5
FRAME_GLOBAL_RELATIVE_ALT_INT = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT  # 6
GLOBAL_FRAMES = frozenset({FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT})
POSITION_FRAMES = GLOBAL_FRAMES | {FRAME_LOCAL_NED}
POSITIONLESS_FRAMES = GLOBAL_FRAMES | {FRAME_MISSION}  # x/y/z ignored

CMD_NAV_WAYPOINT = mavlink.MAV_CMD_NAV_WAYPOINT  # 16
CMD_NAV_LOITER_TIME = mavlink.MAV_CMD_NAV_LOITER_TIME  # 19
CMD_NAV_RETURN_TO_LAUNCH = mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH  # 20
CMD_NAV_LAND = mavlink.MAV_CMD_NAV_LAND  # 21: ArduSub surfaces
CMD_DO_CHANGE_SPEED = mavlink.MAV_CMD_DO_CHANGE_SPEED  # 178

MISSION_TYPE_MISSION = mavlink.MAV_MISSION_TYPE_MISSION  # 0
MISSION_TYPE_FENCE = mavlink.MAV_MISSION_TYPE_FENCE  # 1
MISSION_TYPE_RALLY = mavlink.MAV_MISSION_TYPE_RALLY  # 2
MISSION_TYPE_ALL = mavlink.MAV_MISSION_TYPE_ALL  # 255, only in MISSION_CLEAR_ALL
PLAN_MISSION_TYPES = frozenset({MISSION_TYPE_MISSION, MISSION_TYPE_FENCE, MISSION_TYPE_RALLY})

ACCEPTED = mavlink.MAV_MISSION_ACCEPTED
UNSUPPORTED_FRAME = mavlink.MAV_MISSION_UNSUPPORTED_FRAME
UNSUPPORTED = mavlink.MAV_MISSION_UNSUPPORTED
NO_SPACE = mavlink.MAV_MISSION_NO_SPACE
INVALID_PARAM = (
    mavlink.MAV_MISSION_INVALID_PARAM1,
    mavlink.MAV_MISSION_INVALID_PARAM2,
    mavlink.MAV_MISSION_INVALID_PARAM3,
    mavlink.MAV_MISSION_INVALID_PARAM4,
)
INVALID_PARAM5_X = mavlink.MAV_MISSION_INVALID_PARAM5_X
INVALID_PARAM6_Y = mavlink.MAV_MISSION_INVALID_PARAM6_Y
INVALID_PARAM7 = mavlink.MAV_MISSION_INVALID_PARAM7
INVALID_SEQUENCE = mavlink.MAV_MISSION_INVALID_SEQUENCE

SPEED_TYPE_AIRSPEED = mavlink.SPEED_TYPE_AIRSPEED  # 0: for a submarine, speed through the water
SPEED_TYPE_GROUNDSPEED = mavlink.SPEED_TYPE_GROUNDSPEED  # 1
SPEED_NO_CHANGE = -1.0  # DO_CHANGE_SPEED param2: -1 no change, -2 back to the default
SPEED_DEFAULT = -2.0

DEG_E7 = 1e7
LOCAL_SCALE = 1e4  # local x/y in MISSION_ITEM_INT are metres * 1e4
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
FLOAT32_MAX = float(np.finfo(np.float32).max)
MAX_PLAN_ITEMS = 65535  # MISSION_COUNT.count is a uint16


def mission_result_name(code: int) -> str:
    """'MAV_MISSION_INVALID_PARAM5_X' for 10; unknown codes get a generic name."""
    entry = mavlink.enums["MAV_MISSION_RESULT"].get(code)
    if entry is None or entry.name.endswith("ENUM_END"):
        return f"MAV_MISSION_RESULT_{code}"
    return entry.name


def mission_type_name(mission_type: int) -> str:
    entry = mavlink.enums["MAV_MISSION_TYPE"].get(mission_type)
    return entry.name if entry is not None and not entry.name.endswith("ENUM_END") else f"MISSION_TYPE_{mission_type}"


class WireError(ValueError):
    """A value that cannot be put in a MISSION_ITEM_INT field (the message names the field)."""


class ItemConversionError(ValueError):
    """A received item that cannot become a MISSION_ITEM_INT; ``result`` is the MAV_MISSION code."""

    def __init__(self, result: int, text: str) -> None:
        super().__init__(text)
        self.result = result


# --- float32 / int32 helpers ---------------------------------------------------------------------
_F32 = struct.Struct("<f")
_CANONICAL_NAN = _F32.pack(math.nan)


def _is_real(value: object) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def check_f32(name: str, value: float) -> float:
    """``value`` as a float that fits a float32 field (NaN and +-inf do; 1e39 does not)."""
    if not _is_real(value):
        raise WireError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if math.isfinite(v) and abs(v) > FLOAT32_MAX:
        raise WireError(f"{name} = {v:g} does not fit a float32")
    return v


def check_int(name: str, value: int, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise WireError(f"{name} must be an integer, got {value!r}")
    if not lo <= int(value) <= hi:
        raise WireError(f"{name} = {value} outside {lo}..{hi}")
    return int(value)


def _f32_bytes(value: float) -> bytes:
    # One encoding per value so that the CRC does not depend on NaN payloads or the sign of zero.
    if math.isnan(value):
        return _CANONICAL_NAN
    return _F32.pack(0.0 if value == 0.0 else value)


def _f32(value: float) -> float:
    """The float32 the wire carries for ``value`` (as a Python float)."""
    return _F32.unpack(_F32.pack(value))[0] if math.isfinite(value) else value


def scaled_int(name: str, value: float, scale: float) -> int:
    """``round(value * scale)`` as an int32, or WireError naming the field."""
    if not _is_real(value) or not math.isfinite(float(value)):
        raise WireError(f"{name} must be a finite number, got {value!r}")
    n = round(float(value) * scale)
    if not INT32_MIN <= n <= INT32_MAX:
        raise WireError(f"{name} = {value} is out of range for an int32 scaled by {scale:g}")
    return n


# --- the wire form --------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True, eq=False)
class WireItem:
    """One MISSION_ITEM_INT's content (addressing aside). Params are float32 values, x/y int32."""

    seq: int
    frame: int
    command: int
    current: int = 0
    autocontinue: int = 1
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    mission_type: int = MISSION_TYPE_MISSION

    def __post_init__(self) -> None:
        check_int("seq", self.seq, 0, 65535)
        check_int("frame", self.frame, 0, 255)
        check_int("command", self.command, 0, 65535)
        check_int("current", self.current, 0, 255)
        check_int("autocontinue", self.autocontinue, 0, 255)
        check_int("x", self.x, INT32_MIN, INT32_MAX)
        check_int("y", self.y, INT32_MIN, INT32_MAX)
        check_int("mission_type", self.mission_type, 0, 255)
        for name in ("param1", "param2", "param3", "param4", "z"):
            # Stored as the float32 the wire carries, so an item equals its own round trip.
            object.__setattr__(self, name, _f32(check_f32(name, getattr(self, name))))

    @property
    def params(self) -> tuple[float, float, float, float]:
        return (self.param1, self.param2, self.param3, self.param4)

    def canonical_bytes(self) -> bytes:
        """The encoding the plan's CRC is taken over: every field but ``current`` (transfer state)."""
        floats = b"".join(_f32_bytes(v) for v in (*self.params, self.z))
        head = struct.pack("<HBHB", self.seq, self.frame, self.command, 1 if self.autocontinue else 0)
        return head + floats + struct.pack("<iiB", self.x, self.y, self.mission_type)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, WireItem):
            return NotImplemented
        return self.current == other.current and self.canonical_bytes() == other.canonical_bytes()

    def __hash__(self) -> int:
        return hash((self.current, self.canonical_bytes()))

    def replace(self, **changes) -> WireItem:
        values = {f: getattr(self, f) for f in self.__dataclass_fields__}
        values.update(changes)
        return WireItem(**values)

    # --- MAVLink messages ---------------------------------------------------------------------
    def to_message(self, *, target_system: int, target_component: int) -> mavlink.MAVLink_mission_item_int_message:
        return mavlink.MAVLink_mission_item_int_message(
            target_system=target_system, target_component=target_component, seq=self.seq,
            frame=self.frame, command=self.command, current=self.current,
            autocontinue=self.autocontinue, param1=self.param1, param2=self.param2,
            param3=self.param3, param4=self.param4, x=self.x, y=self.y, z=self.z,
            mission_type=self.mission_type,
        )

    @classmethod
    def from_message(cls, msg: mavlink.MAVLink_message) -> WireItem:
        """From a MISSION_ITEM_INT, or a legacy MISSION_ITEM (float x/y, converted by frame).

        Raises ItemConversionError with the MAV_MISSION code the vehicle should answer.
        """
        msg_id = msg.get_msgId()
        if msg_id == mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT:
            x, y = int(msg.x), int(msg.y)
        elif msg_id == mavlink.MAVLINK_MSG_ID_MISSION_ITEM:
            x, y = legacy_xy_to_int(msg.frame, float(msg.x), float(msg.y))
        else:
            raise ItemConversionError(mavlink.MAV_MISSION_ERROR, f"{msg.get_type()} is not a mission item")
        try:
            return cls(
                seq=int(msg.seq), frame=int(msg.frame), command=int(msg.command), current=int(msg.current),
                autocontinue=int(msg.autocontinue), param1=float(msg.param1), param2=float(msg.param2),
                param3=float(msg.param3), param4=float(msg.param4), x=x, y=y, z=float(msg.z),
                mission_type=int(getattr(msg, "mission_type", 0)),
            )
        except WireError as exc:  # cannot happen for a parsed message; kept for hand-built ones
            raise ItemConversionError(mavlink.MAV_MISSION_ERROR, str(exc)) from None


def legacy_xy_to_int(frame: int, x: float, y: float) -> tuple[int, int]:
    """Float x/y (MISSION_ITEM, files) -> the int32 the MISSION_ITEM_INT carries for ``frame``.

    Global frames: degrees -> degE7; LOCAL_NED: metres -> m * 1e4; other frames (MISSION): the
    value rounded (param5/6 of a DO_ command), NaN -> 0 because an int32 has no NaN.
    """
    if frame in GLOBAL_FRAMES or frame == FRAME_LOCAL_NED:
        scale = DEG_E7 if frame in GLOBAL_FRAMES else LOCAL_SCALE
        out = []
        for value, code, name in ((x, INVALID_PARAM5_X, "x"), (y, INVALID_PARAM6_Y, "y")):
            try:
                out.append(scaled_int(name, value, scale))
            except WireError as exc:
                raise ItemConversionError(code, str(exc)) from None
        return out[0], out[1]
    out = []
    for value, code, name in ((x, INVALID_PARAM5_X, "x"), (y, INVALID_PARAM6_Y, "y")):
        if math.isnan(value):
            out.append(0)
            continue
        try:
            out.append(scaled_int(name, value, 1.0))
        except WireError as exc:
            raise ItemConversionError(code, str(exc)) from None
    return out[0], out[1]


# --- typed items ----------------------------------------------------------------------------------
class _WireEquality:
    """Items and positions compare (and hash) by what they put on the wire.

    So a RawItem equals the typed item with the same encoding (a file may spell a waypoint
    either way), and a position's key includes its frame (global and local never compare equal).
    """

    def _wire_key(self) -> bytes:
        raise NotImplementedError

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, _WireEquality) or isinstance(other, _Item) != isinstance(self, _Item):
            return NotImplemented
        return self._wire_key() == other._wire_key()

    def __hash__(self) -> int:
        return hash(self._wire_key())


@dataclass(frozen=True, kw_only=True, eq=False)
class GeoPosition(_WireEquality):
    """WGS84 latitude/longitude and depth below the surface, in one of the four global frames."""

    lat_deg: float
    lon_deg: float
    depth_m: float
    frame: int = FRAME_GLOBAL_RELATIVE_ALT_INT

    def __post_init__(self) -> None:
        if self.frame not in GLOBAL_FRAMES:
            raise WireError(f"GeoPosition.frame must be a global frame {sorted(GLOBAL_FRAMES)}, got {self.frame}")
        scaled_int("lat_deg", self.lat_deg, DEG_E7)
        scaled_int("lon_deg", self.lon_deg, DEG_E7)
        check_f32("depth_m", self.depth_m)

    @property
    def xyz(self) -> tuple[int, int, float]:
        # 0.0 - depth: the surface is altitude +0, never -0 (files would show "-0")
        return scaled_int("lat_deg", self.lat_deg, DEG_E7), scaled_int("lon_deg", self.lon_deg, DEG_E7), 0.0 - float(self.depth_m)

    def _wire_key(self) -> bytes:
        x, y, z = self.xyz
        return struct.pack("<Bii", self.frame, x, y) + _f32_bytes(z)

    @classmethod
    def from_wire(cls, frame: int, x: int, y: int, z: float) -> GeoPosition:
        return cls(lat_deg=x / DEG_E7, lon_deg=y / DEG_E7, depth_m=-z + 0.0, frame=frame)


@dataclass(frozen=True, kw_only=True, eq=False)
class LocalNedPosition(_WireEquality):
    """North/east metres in the map's local frame (origin = the map's (0, 0)), depth down."""

    north_m: float
    east_m: float
    depth_m: float
    frame: ClassVar[int] = FRAME_LOCAL_NED

    def __post_init__(self) -> None:
        scaled_int("north_m", self.north_m, LOCAL_SCALE)
        scaled_int("east_m", self.east_m, LOCAL_SCALE)
        check_f32("depth_m", self.depth_m)

    @property
    def xyz(self) -> tuple[int, int, float]:
        return (scaled_int("north_m", self.north_m, LOCAL_SCALE), scaled_int("east_m", self.east_m, LOCAL_SCALE),
                float(self.depth_m) + 0.0)

    def _wire_key(self) -> bytes:
        x, y, z = self.xyz
        return struct.pack("<Bii", FRAME_LOCAL_NED, x, y) + _f32_bytes(z)

    @classmethod
    def from_wire(cls, x: int, y: int, z: float) -> LocalNedPosition:
        return cls(north_m=x / LOCAL_SCALE, east_m=y / LOCAL_SCALE, depth_m=z + 0.0)


Position = Union[GeoPosition, LocalNedPosition]


def _position_from_wire(w: WireItem) -> Position:
    if w.frame == FRAME_LOCAL_NED:
        return LocalNedPosition.from_wire(w.x, w.y, w.z)
    return GeoPosition.from_wire(w.frame, w.x, w.y, w.z)


def _opt(value: float | None) -> float:
    return math.nan if value is None else float(value)


def _from_opt(value: float) -> float | None:
    return None if math.isnan(value) else value


class _Item(_WireEquality):
    COMMAND: ClassVar[int]
    autocontinue: bool

    def to_wire(self, seq: int = 0, mission_type: int = MISSION_TYPE_MISSION) -> WireItem:
        raise NotImplementedError

    def _wire_key(self) -> bytes:
        return self.to_wire().canonical_bytes()

    def _check_params(self, *names: str) -> None:
        for name in names:
            value = getattr(self, name)
            if value is not None:
                check_f32(name, value)


def _positional_wire(item, seq: int, mission_type: int, p: tuple[float, float, float, float]) -> WireItem:
    x, y, z = item.position.xyz
    return WireItem(seq=seq, frame=item.position.frame, command=item.COMMAND, autocontinue=int(bool(item.autocontinue)),
                    param1=p[0], param2=p[1], param3=p[2], param4=p[3], x=x, y=y, z=z, mission_type=mission_type)


@dataclass(frozen=True, kw_only=True, eq=False)
class Waypoint(_Item):
    """MAV_CMD_NAV_WAYPOINT (16): go to ``position``; acceptance radius 0 = the vehicle's GUID_ACC_RAD."""

    COMMAND: ClassVar[int] = CMD_NAV_WAYPOINT
    position: Position
    hold_s: float = 0.0  # param1
    acceptance_radius_m: float = 0.0  # param2
    pass_radius_m: float = 0.0  # param3 (0 = through the waypoint)
    yaw_deg: float | None = None  # param4; None (NaN on the wire) = keep the heading mode
    autocontinue: bool = True

    def __post_init__(self) -> None:
        self._check_params("hold_s", "acceptance_radius_m", "pass_radius_m", "yaw_deg")

    def to_wire(self, seq: int = 0, mission_type: int = MISSION_TYPE_MISSION) -> WireItem:
        return _positional_wire(self, seq, mission_type,
                                (self.hold_s, self.acceptance_radius_m, self.pass_radius_m, _opt(self.yaw_deg)))


@dataclass(frozen=True, kw_only=True, eq=False)
class LoiterTime(_Item):
    """MAV_CMD_NAV_LOITER_TIME (19): hold at ``position`` for ``time_s`` after reaching it."""

    COMMAND: ClassVar[int] = CMD_NAV_LOITER_TIME
    position: Position
    time_s: float  # param1
    heading_required: float = 0.0  # param2, 0 or 1 (forward-flying exit rule; the LAUV ignores it)
    radius_m: float = 0.0  # param3 (0 = hold at the point)
    xtrack_location: float | None = None  # param4; None (NaN) = system default
    autocontinue: bool = True

    def __post_init__(self) -> None:
        self._check_params("time_s", "heading_required", "radius_m", "xtrack_location")

    def to_wire(self, seq: int = 0, mission_type: int = MISSION_TYPE_MISSION) -> WireItem:
        return _positional_wire(self, seq, mission_type,
                                (self.time_s, self.heading_required, self.radius_m, _opt(self.xtrack_location)))


@dataclass(frozen=True, kw_only=True, eq=False)
class ReturnToLaunch(_Item):
    """MAV_CMD_NAV_RETURN_TO_LAUNCH (20): back to home (no parameters)."""

    COMMAND: ClassVar[int] = CMD_NAV_RETURN_TO_LAUNCH
    frame: int = FRAME_MISSION
    autocontinue: bool = True

    def __post_init__(self) -> None:
        if self.frame not in POSITIONLESS_FRAMES:
            raise WireError(f"ReturnToLaunch.frame must be one of {sorted(POSITIONLESS_FRAMES)}, got {self.frame}")

    def to_wire(self, seq: int = 0, mission_type: int = MISSION_TYPE_MISSION) -> WireItem:
        return WireItem(seq=seq, frame=self.frame, command=self.COMMAND, autocontinue=int(bool(self.autocontinue)),
                        mission_type=mission_type)


@dataclass(frozen=True, kw_only=True, eq=False)
class Surface(_Item):
    """MAV_CMD_NAV_LAND (21), which ArduSub maps to surfacing: our SURFACE command.

    ``position`` None (frame MISSION on the wire), or lat = lon = 0 in a global frame (the
    ArduPilot convention), surfaces where the vehicle is; otherwise it goes there first.
    """

    COMMAND: ClassVar[int] = CMD_NAV_LAND
    position: Position | None = None
    abort_alt_m: float = 0.0  # param1 (aircraft; ignored)
    land_mode: float = 0.0  # param2 (PRECISION_LAND_MODE; ignored)
    yaw_deg: float | None = None  # param4
    autocontinue: bool = True

    def __post_init__(self) -> None:
        self._check_params("abort_alt_m", "land_mode", "yaw_deg")

    @property
    def here(self) -> bool:
        p = self.position
        return p is None or (isinstance(p, GeoPosition) and p.xyz[:2] == (0, 0))

    def to_wire(self, seq: int = 0, mission_type: int = MISSION_TYPE_MISSION) -> WireItem:
        params = (self.abort_alt_m, self.land_mode, 0.0, _opt(self.yaw_deg))
        if self.position is None:
            return WireItem(seq=seq, frame=FRAME_MISSION, command=self.COMMAND, autocontinue=int(bool(self.autocontinue)),
                            param1=params[0], param2=params[1], param4=params[3], mission_type=mission_type)
        return _positional_wire(self, seq, mission_type, params)


@dataclass(frozen=True, kw_only=True, eq=False)
class ChangeSpeed(_Item):
    """MAV_CMD_DO_CHANGE_SPEED (178): cruise at ``speed_m_s`` (-1 no change, -2 the default)."""

    COMMAND: ClassVar[int] = CMD_DO_CHANGE_SPEED
    speed_m_s: float  # param2
    speed_type: float = SPEED_TYPE_AIRSPEED  # param1: 0 = through the water, 1 = over ground
    throttle_pct: float = -1.0  # param3 (-1 no change; the LAUV ignores it)
    frame: int = FRAME_MISSION
    autocontinue: bool = True

    def __post_init__(self) -> None:
        self._check_params("speed_m_s", "speed_type", "throttle_pct")
        if self.frame not in POSITIONLESS_FRAMES:
            raise WireError(f"ChangeSpeed.frame must be one of {sorted(POSITIONLESS_FRAMES)}, got {self.frame}")

    def to_wire(self, seq: int = 0, mission_type: int = MISSION_TYPE_MISSION) -> WireItem:
        return WireItem(seq=seq, frame=self.frame, command=self.COMMAND, autocontinue=int(bool(self.autocontinue)),
                        param1=self.speed_type, param2=self.speed_m_s, param3=self.throttle_pct,
                        mission_type=mission_type)


@dataclass(frozen=True, kw_only=True, eq=False)
class RawItem(_Item):
    """Any other item, kept exactly as on the wire (x/y int32 as in MISSION_ITEM_INT)."""

    COMMAND: ClassVar[int] = -1
    command: int
    frame: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    autocontinue: bool = True

    def __post_init__(self) -> None:
        self.to_wire()  # raises WireError for anything the wire cannot carry

    def to_wire(self, seq: int = 0, mission_type: int = MISSION_TYPE_MISSION) -> WireItem:
        return WireItem(seq=seq, frame=self.frame, command=self.command, autocontinue=int(bool(self.autocontinue)),
                        param1=self.param1, param2=self.param2, param3=self.param3, param4=self.param4,
                        x=self.x, y=self.y, z=self.z, mission_type=mission_type)


MissionItem = Union[Waypoint, LoiterTime, ReturnToLaunch, Surface, ChangeSpeed, RawItem]
SUPPORTED_COMMANDS: dict[int, frozenset[int]] = {
    CMD_NAV_WAYPOINT: POSITION_FRAMES,
    CMD_NAV_LOITER_TIME: POSITION_FRAMES,
    CMD_NAV_RETURN_TO_LAUNCH: POSITIONLESS_FRAMES,
    CMD_NAV_LAND: POSITION_FRAMES | {FRAME_MISSION},
    CMD_DO_CHANGE_SPEED: POSITIONLESS_FRAMES,
}


def item_from_wire(w: WireItem) -> MissionItem:
    """The typed item for a supported command in a frame it takes, else a RawItem (lossless)."""
    frames = SUPPORTED_COMMANDS.get(w.command)
    auto = bool(w.autocontinue)
    if frames is None or w.frame not in frames:
        return RawItem(command=w.command, frame=w.frame, param1=w.param1, param2=w.param2, param3=w.param3,
                       param4=w.param4, x=w.x, y=w.y, z=w.z, autocontinue=auto)
    if w.command == CMD_NAV_WAYPOINT:
        return Waypoint(position=_position_from_wire(w), hold_s=w.param1, acceptance_radius_m=w.param2,
                        pass_radius_m=w.param3, yaw_deg=_from_opt(w.param4), autocontinue=auto)
    if w.command == CMD_NAV_LOITER_TIME:
        return LoiterTime(position=_position_from_wire(w), time_s=w.param1, heading_required=w.param2,
                          radius_m=w.param3, xtrack_location=_from_opt(w.param4), autocontinue=auto)
    if w.command == CMD_NAV_RETURN_TO_LAUNCH:
        return ReturnToLaunch(frame=w.frame, autocontinue=auto)
    if w.command == CMD_NAV_LAND:
        position = None if w.frame == FRAME_MISSION else _position_from_wire(w)
        return Surface(position=position, abort_alt_m=w.param1, land_mode=w.param2, yaw_deg=_from_opt(w.param4),
                       autocontinue=auto)
    return ChangeSpeed(speed_type=w.param1, speed_m_s=w.param2, throttle_pct=w.param3, frame=w.frame,
                       autocontinue=auto)


# --- plans ----------------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class MissionPlan:
    """The items of one mission type. Immutable; ``opaque_id`` identifies its content."""

    items: tuple[MissionItem, ...] = ()
    mission_type: int = MISSION_TYPE_MISSION

    def __post_init__(self) -> None:
        object.__setattr__(self, "items", tuple(self.items))
        if self.mission_type not in PLAN_MISSION_TYPES:
            raise ValueError(f"mission_type must be MISSION, FENCE or RALLY (0, 1, 2), got {self.mission_type}")
        if len(self.items) > MAX_PLAN_ITEMS:
            raise ValueError(f"a plan holds at most {MAX_PLAN_ITEMS} items (MISSION_COUNT is a uint16), got {len(self.items)}")
        for i, item in enumerate(self.items):
            if not isinstance(item, _Item):
                raise TypeError(f"items[{i}] is not a mission item: {item!r}")

    def __len__(self) -> int:
        return len(self.items)

    @cached_property
    def wire_items(self) -> tuple[WireItem, ...]:
        return tuple(item.to_wire(seq, self.mission_type) for seq, item in enumerate(self.items))

    @cached_property
    def opaque_id(self) -> int:
        """CRC32 of the canonical wire encoding of the items; never 0 (0 means "no id" in MAVLink)."""
        crc = zlib.crc32(b"".join(w.canonical_bytes() for w in self.wire_items))
        return crc or 1

    @classmethod
    def from_wire(cls, items: Sequence[WireItem], mission_type: int = MISSION_TYPE_MISSION) -> MissionPlan:
        for i, w in enumerate(items):
            if w.seq != i:
                raise ValueError(f"wire item {i} has seq {w.seq}")
        return cls(items=tuple(item_from_wire(w) for w in items), mission_type=mission_type)


EMPTY_PLAN = MissionPlan()


# --- validation against the vehicle ----------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class VehicleLimits:
    """What a plan must respect to be accepted (the LAUV: 100 m rating, 1.6 m/s at full thrust)."""

    max_depth_m: float = 100.0
    clearance_m: float = 2.0  # seafloor at least depth + clearance below a waypoint
    max_items: int = 1000
    max_speed_m_s: float = 1.6

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_depth_m) and self.max_depth_m > 0):
            raise ValueError(f"max_depth_m must be > 0, got {self.max_depth_m}")
        if not (math.isfinite(self.clearance_m) and self.clearance_m >= 0):
            raise ValueError(f"clearance_m must be >= 0, got {self.clearance_m}")
        if not (isinstance(self.max_items, int) and 0 <= self.max_items <= MAX_PLAN_ITEMS):
            raise ValueError(f"max_items must be an integer in 0..{MAX_PLAN_ITEMS}, got {self.max_items}")
        if not (math.isfinite(self.max_speed_m_s) and self.max_speed_m_s > 0):
            raise ValueError(f"max_speed_m_s must be > 0, got {self.max_speed_m_s}")


@dataclass(frozen=True)
class Verdict:
    """A MAV_MISSION_RESULT with the item it concerns and a human reason (for a STATUSTEXT)."""

    result: int
    seq: int | None = None
    reason: str = ""

    @property
    def accepted(self) -> bool:
        return self.result == ACCEPTED

    @property
    def name(self) -> str:
        return mission_result_name(self.result)

    def __str__(self) -> str:
        where = f"item {self.seq}: " if self.seq is not None else ""
        return f"{self.name}" + (f" ({where}{self.reason})" if self.reason else "")


OK = Verdict(ACCEPTED)


def check_count(count: int, mission_type: int, limits: VehicleLimits) -> Verdict:
    """The MISSION_COUNT check: mission type stored here, and room for ``count`` items."""
    if mission_type != MISSION_TYPE_MISSION:
        return Verdict(UNSUPPORTED, reason=f"{mission_type_name(mission_type)} plans are not supported")
    if count > limits.max_items:
        return Verdict(NO_SPACE, reason=f"{count} items, at most {limits.max_items}")
    return OK


def _finite(v: float) -> bool:
    return math.isfinite(v)


def _param_problem(w: WireItem) -> Verdict | None:
    """Parameter checks (params 1-4) per command; None if fine."""
    p = w.params

    def bad(i: int, why: str) -> Verdict:
        return Verdict(INVALID_PARAM[i], w.seq, f"param{i + 1} {why} (got {p[i]:g})")

    cmd = w.command
    if cmd == CMD_NAV_WAYPOINT:
        if not (_finite(p[0]) and p[0] >= 0):
            return bad(0, "hold time must be a number >= 0 s")
        if not (_finite(p[1]) and p[1] >= 0):
            return bad(1, "acceptance radius must be a number >= 0 m")
        if not _finite(p[2]):
            return bad(2, "pass radius must be a number")
        if math.isinf(p[3]):
            return bad(3, "yaw must be a number or NaN")
    elif cmd == CMD_NAV_LOITER_TIME:
        if not (_finite(p[0]) and p[0] >= 0):
            return bad(0, "loiter time must be a number >= 0 s")
        if p[1] not in (0.0, 1.0):
            return bad(1, "heading required must be 0 or 1")
        if not _finite(p[2]):
            return bad(2, "radius must be a number")
        if math.isinf(p[3]):
            return bad(3, "xtrack location must be a number or NaN")
    elif cmd == CMD_NAV_LAND:
        if math.isinf(p[3]):
            return bad(3, "yaw must be a number or NaN")
    elif cmd == CMD_DO_CHANGE_SPEED:
        if p[0] not in (SPEED_TYPE_AIRSPEED, SPEED_TYPE_GROUNDSPEED):
            return bad(0, "speed type must be 0 (through water) or 1 (over ground)")
    return None


def validate_items(items: Sequence[WireItem], bathymetry: BathymetryMap, limits: VehicleLimits) -> Verdict:
    """The MAV_MISSION_RESULT for a fully received plan (pure; what the vehicle answers).

    Checked per item in order (the first failing item wins, the first failing check within it):
    command supported (UNSUPPORTED), frame (UNSUPPORTED_FRAME), params 1-4 (INVALID_PARAMn:
    NaN where a number is needed, or out of range), then the position:

    - x is latitude (global frames) or north (LOCAL_NED), y longitude or east: latitude outside
      -90..90 -> INVALID_PARAM5_X, longitude outside -180..180 -> INVALID_PARAM6_Y;
    - depth (-z in global frames, z in LOCAL_NED) NaN or outside 0..max_depth_m -> INVALID_PARAM7;
    - off the map: the nearest map node's row (north) outside the grid -> INVALID_PARAM5_X, else
      its column (east) outside the grid -> INVALID_PARAM6_Y;
    - on land / no data / seafloor shallower than depth + clearance at the nearest node (the
      planner's rule) -> INVALID_PARAM5_X (the position as a whole; x is its first coordinate).

    NAV_LAND (surface) is checked for sea under the point (clearance only); lat = lon = 0 or frame
    MISSION means "surface here" and needs no check. DO_CHANGE_SPEED param2 must be -1, -2 or in
    (0, max_speed_m_s]. Item count and mission type are checked at MISSION_COUNT time
    (:func:`check_count`); a plan with more than ``max_items`` items is NO_SPACE here too.
    """
    if len(items) > limits.max_items:
        return Verdict(NO_SPACE, reason=f"{len(items)} items, at most {limits.max_items}")
    # Cheap per-item checks first; positions are collected and checked against the map at once
    # (one vectorised projection + lookup), then the lowest failing seq wins.
    first: Verdict | None = None
    map_rows: list[tuple[int, float, float, float, bool]] = []  # (seq, east, north, needed depth, is_geo)
    geo_idx: list[int] = []
    geo_lat: list[float] = []
    geo_lon: list[float] = []
    for w in items:
        problem, check = _item_problem(w, limits)
        if problem is not None:
            first = problem
            break
        if check is not None:
            need_m, is_geo = check
            if is_geo:
                geo_idx.append(len(map_rows))
                geo_lat.append(w.x / DEG_E7)
                geo_lon.append(w.y / DEG_E7)
                map_rows.append((w.seq, math.nan, math.nan, need_m, True))
            else:
                map_rows.append((w.seq, w.y / LOCAL_SCALE, w.x / LOCAL_SCALE, need_m, False))
    if not map_rows:
        return first or OK
    east = np.array([r[1] for r in map_rows])
    north = np.array([r[2] for r in map_rows])
    if geo_idx:
        e, n = bathymetry.to_local(np.array(geo_lat), np.array(geo_lon))
        east[geo_idx] = np.atleast_1d(e)
        north[geo_idx] = np.atleast_1d(n)
    need = np.array([r[3] for r in map_rows])
    seqs = [r[0] for r in map_rows]
    map_problem = _map_problem(bathymetry, seqs, east, north, need, [r[4] for r in map_rows])
    if map_problem is not None and (first is None or map_problem.seq < first.seq):  # type: ignore[operator]
        return map_problem
    return first or OK


def _item_problem(w: WireItem, limits: VehicleLimits) -> tuple[Verdict | None, tuple[float, bool] | None]:
    """(problem, map check): map check = (water depth needed at the point, is a global frame)."""
    frames = SUPPORTED_COMMANDS.get(w.command)
    if frames is None:
        return Verdict(UNSUPPORTED, w.seq, f"command {w.command} not supported"), None
    if w.frame not in frames:
        return Verdict(UNSUPPORTED_FRAME, w.seq, f"frame {w.frame} not supported for command {w.command}"), None
    problem = _param_problem(w)
    if problem is not None:
        return problem, None
    if w.command == CMD_DO_CHANGE_SPEED:
        speed = w.param2
        if not (speed in (SPEED_NO_CHANGE, SPEED_DEFAULT) or (_finite(speed) and 0 < speed <= limits.max_speed_m_s)):
            return Verdict(INVALID_PARAM[1], w.seq,
                           f"speed must be -1, -2 or in (0, {limits.max_speed_m_s:g}] m/s (got {speed:g})"), None
        return None, None
    if w.command == CMD_NAV_RETURN_TO_LAUNCH:
        return None, None
    if w.command == CMD_NAV_LAND and (w.frame == FRAME_MISSION or (w.frame in GLOBAL_FRAMES and w.x == 0 and w.y == 0)):
        return None, None  # surface where the vehicle is
    is_geo = w.frame in GLOBAL_FRAMES
    if is_geo:
        lat, lon = w.x / DEG_E7, w.y / DEG_E7
        if not -90.0 <= lat <= 90.0:
            return Verdict(INVALID_PARAM5_X, w.seq, f"latitude {lat:.7f} outside -90..90"), None
        if not -180.0 <= lon <= 180.0:
            return Verdict(INVALID_PARAM6_Y, w.seq, f"longitude {lon:.7f} outside -180..180"), None
    if w.command == CMD_NAV_LAND:
        return None, (limits.clearance_m, is_geo)  # surfacing: depth ignored, sea under it
    depth = -w.z if is_geo else w.z
    if not (_finite(depth) and 0.0 <= depth <= limits.max_depth_m):
        return Verdict(INVALID_PARAM7, w.seq, f"depth {depth:g} m outside 0..{limits.max_depth_m:g} m"), None
    return None, (depth + limits.clearance_m, is_geo)


def _map_problem(bathymetry: BathymetryMap, seqs: list[int], east: np.ndarray, north: np.ndarray,
                 need_m: np.ndarray, is_geo: list[bool]) -> Verdict | None:
    rows, cols = bathymetry.shape
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(east) & np.isfinite(north)
        row, col = bathymetry.nearest_cell(np.where(finite, east, 0.0), np.where(finite, north, 0.0))
    row_out = ~finite | (row < 0) | (row >= rows)
    col_out = (col < 0) | (col >= cols)
    inside = ~row_out & ~col_out
    seafloor = np.full(len(seqs), np.nan)
    seafloor[inside] = bathymetry.depth_m[row[inside], col[inside]]
    with np.errstate(invalid="ignore"):
        shallow = inside & ~(seafloor >= need_m)  # NaN (land / no data) counts as shallow
    bad = np.flatnonzero(row_out | col_out | shallow)
    if bad.size == 0:
        return None
    i = int(bad[0])
    e0, e1, n0, n1 = bathymetry.extent_m
    where = f"({east[i]:.1f} E, {north[i]:.1f} N m)"
    if row_out[i]:
        return Verdict(INVALID_PARAM5_X, seqs[i], f"{where} off the map {bathymetry.name!r}: north outside {n0:g}..{n1:g} m")
    if col_out[i]:
        return Verdict(INVALID_PARAM6_Y, seqs[i], f"{where} off the map {bathymetry.name!r}: east outside {e0:g}..{e1:g} m")
    floor = seafloor[i]
    why = "on land / no depth data" if not np.isfinite(floor) else f"seafloor {floor:.1f} m deep"
    return Verdict(INVALID_PARAM5_X, seqs[i], f"{where} {why}, needs >= {need_m[i]:.1f} m of water")


@dataclass(frozen=True, kw_only=True, eq=False)
class MissionValidator:
    """The vehicle's checks bound to its map and limits (what the vehicle-side machine calls)."""

    bathymetry: BathymetryMap
    limits: VehicleLimits = field(default_factory=VehicleLimits)

    def check_count(self, count: int, mission_type: int) -> Verdict:
        return check_count(count, mission_type, self.limits)

    def validate(self, items: Sequence[WireItem]) -> Verdict:
        return validate_items(items, self.bathymetry, self.limits)
