"""Mission files: QGC WPL 110 (Mission Planner / MAVProxy text) and QGroundControl ``.plan`` JSON.

Both are read into a :class:`PlanFile` (a :class:`~mission.mission_items.MissionPlan` plus the
file's planned home) and written from one. A malformed file raises :class:`MissionFileError`,
whose message names the file, where (``line 7`` or the JSON path ``mission.items[3].params[4]``)
and the field that is wrong.

**Home.** Line 0 of a WPL file is, by the convention of Mission Planner and ArduPilot, the home
position, and a ``.plan`` has ``plannedHomePosition``. Home is not a mission item for this vehicle
(it sets home itself at the surface fix before a dive), so it is never uploaded: WPL line 0 must
be a NAV_WAYPOINT in a global frame and becomes ``PlanFile.home``; items are the lines after it,
seq = INDEX - 1. Writers put the given home (the vehicle's HOME_POSITION on download) in line 0 /
``plannedHomePosition``; without one, WPL line 0 is all zeros and ``plannedHomePosition`` is the
first global position of the plan at altitude 0 (QGroundControl needs some point to centre on).

**Fences and rally points.** A ``.plan`` also has ``geoFence`` (``polygons``: ``{inclusion,
polygon: [[lat, lon], ...], version: 1}``, ``circles``: ``{inclusion, circle: {center: [lat, lon],
radius}, version: 1}``, optional ``breachReturn [lat, lon, alt]``, version 2) and ``rallyPoints``
(``points: [[lat, lon, alt], ...]``, version 2), QGroundControl's field names; they are read into
:class:`~mission.fence.Geofence` / :class:`~mission.fence.RallyPlan` (``PlanFile.fence`` /
``PlanFile.rally``) and written from them. A WPL file read or written for a FENCE or RALLY plan
has no home line: its items are numbered from 0, as MAVProxy's ``fence save`` / ``rally save``
write them and its ``fence load`` reads them.

**Numbers.** Latitude/longitude are written from the degE7 integers exactly (7 decimals), local
x/y from the m * 1e4 integers (4 decimals), params and z as the shortest text of their float32;
so write -> read -> wire is the identity. NaN parameters are ``nan`` in WPL and ``null`` in JSON
(as QGroundControl writes them).

Values are refused as malformed when the wire cannot carry them (not a number, integers out of
range) and when a global position is not a position (latitude outside +-90, longitude outside
+-180). Whether the vehicle can fly a plan is not the file's business: that is
:func:`mission.mission_items.validate_items`, on the vehicle.

**Bounds.** No input raises anything but :class:`MissionFileError`: a file is read only if it is
a regular file of at most :data:`MAX_FILE_BYTES`, JSON nested deeper than
:data:`mission.bounded_json.DEFAULT_MAX_DEPTH` is refused before parsing (the json module would
raise RecursionError), and numbers too large for a float are refused by field.
"""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from mission.bounded_json import InputLimitError, loads_bounded, read_file_bounded
from mission.fence import FenceCircle, FencePolygon, FenceReturnPoint, Geofence, RallyPlan, RallyPoint
from mission.mission_items import (
    DEG_E7,
    FRAME_GLOBAL,
    FRAME_LOCAL_NED,
    GLOBAL_FRAMES,
    LOCAL_SCALE,
    CMD_NAV_WAYPOINT,
    MISSION_TYPE_MISSION,
    PLAN_MISSION_TYPES,
    GeoPosition,
    ItemConversionError,
    MissionPlan,
    WireError,
    WireItem,
    check_f32,
    item_from_wire,
    legacy_xy_to_int,
)

FileFormat = Literal["wpl", "plan"]
WPL_HEADER = "QGC WPL 110"
WPL_COLUMNS = ("INDEX", "CURRENT", "FRAME", "COMMAND", "P1", "P2", "P3", "P4", "LAT", "LON", "ALT", "AUTOCONTINUE")
PLAN_FILE_VERSION = 1  # top-level "version" QGroundControl writes
PLAN_MISSION_VERSION = 2  # "mission.version"
PLAN_GEOFENCE_VERSION = 2
PLAN_RALLY_VERSION = 2
MAV_AUTOPILOT_ARDUPILOTMEGA = 3  # the vehicle identifies as ArduSub does, so QGroundControl opens its plans as ArduSub's
MAV_TYPE_SUBMARINE = 12
# 65535 items of a .plan written with indent 4 are about 26 MB; 32 MiB admits the largest mission
# the protocol can carry and refuses the file that would exhaust memory.
MAX_FILE_BYTES = 32 << 20
_SHOW_CHARS = 40  # of a refused JSON value quoted in a message


class MissionFileError(ValueError):
    """A file that cannot be read as a mission; ``where`` and ``field`` locate the problem."""

    def __init__(self, source: str, where: str, problem: str, *, field: str | None = None) -> None:
        self.source = source
        self.where = where
        self.field = field
        self.problem = problem
        text = f"{source}: {where}" + (f": {field}" if field else "") + f": {problem}"
        super().__init__(text)


@dataclass(frozen=True, kw_only=True)
class PlanFile:
    """What a mission file holds: the plan (of the type the file was read for), its planned home,
    and a ``.plan``'s fence and rally points (empty when the sections are empty or absent)."""

    plan: MissionPlan
    home: GeoPosition | None = None
    format: FileFormat = "plan"
    fence: Geofence = Geofence()
    rally: RallyPlan = RallyPlan()

    @property
    def fence_shapes(self) -> int:
        return len(self.fence)

    @property
    def rally_points(self) -> int:
        return len(self.rally)


# --- number formatting ------------------------------------------------------------------------------
def _fmt_f32(value: float) -> str:
    if math.isnan(value):
        return "nan"
    if math.isinf(value):
        return "inf" if value > 0 else "-inf"
    v32 = np.float32(value)
    if v32 == 0:
        return "0"
    if not 1e-6 <= abs(float(v32)) < 1e16:
        return np.format_float_scientific(v32, unique=True, trim="-")
    return np.format_float_positional(v32, unique=True, trim="-")


def _fmt_scaled(n: int, decimals: int) -> str:
    """An integer scaled by 10**-decimals, exactly (no float rounding)."""
    sign = "-" if n < 0 else ""
    whole, frac = divmod(abs(n), 10**decimals)
    return f"{sign}{whole}.{frac:0{decimals}d}"


def _fmt_xy(frame: int, v: int) -> str:
    if frame in GLOBAL_FRAMES:
        return _fmt_scaled(v, 7)
    if frame == FRAME_LOCAL_NED:
        return _fmt_scaled(v, 4)
    return str(v)


def _xy_json(frame: int, v: int) -> float | int:
    if frame in GLOBAL_FRAMES:
        return v / DEG_E7
    if frame == FRAME_LOCAL_NED:
        return v / LOCAL_SCALE
    return v


def _json_f32(value: float) -> float | int | None:
    if math.isnan(value):
        return None
    if value == int(value) and abs(value) < 2**53:
        return int(value)
    return float(_fmt_f32(value))


# --- QGC WPL 110 ---------------------------------------------------------------------------------------
def _wpl_number(source: str, line_no: int, column: str, text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise MissionFileError(source, f"line {line_no}", f"{text!r} is not a number", field=column) from None
    if math.isinf(v):
        raise MissionFileError(source, f"line {line_no}", f"{text!r} is not finite", field=column)
    try:
        return check_f32(column, v)
    except WireError as exc:
        raise MissionFileError(source, f"line {line_no}", str(exc), field=column) from None


def _wpl_int(source: str, line_no: int, column: str, text: str, lo: int, hi: int) -> int:
    try:
        v = float(text)
    except ValueError:
        raise MissionFileError(source, f"line {line_no}", f"{text!r} is not an integer", field=column) from None
    if not (math.isfinite(v) and v == int(v)):
        raise MissionFileError(source, f"line {line_no}", f"{text!r} is not an integer", field=column)
    if not lo <= int(v) <= hi:
        raise MissionFileError(source, f"line {line_no}", f"{int(v)} outside {lo}..{hi}", field=column)
    return int(v)


def _check_lat_lon(frame: int, lat: float, lon: float, fail) -> None:
    if frame in GLOBAL_FRAMES:
        if not -90.0 <= lat <= 90.0:
            fail(0, f"latitude {lat:g} outside -90..90")
        if not -180.0 <= lon <= 180.0:
            fail(1, f"longitude {lon:g} outside -180..180")


def read_wpl(text: str, *, source: str = "<wpl>", mission_type: int = MISSION_TYPE_MISSION) -> PlanFile:
    """Parse a QGC WPL 110 file (line 0 = home for a MISSION plan; no home line for FENCE / RALLY)."""
    if mission_type not in PLAN_MISSION_TYPES:
        raise ValueError(f"mission_type must be 0, 1 or 2, got {mission_type}")
    has_home = mission_type == MISSION_TYPE_MISSION
    lines = text.lstrip("\ufeff").splitlines()
    if not lines or not re.fullmatch(r"QGC WPL 110\s*", lines[0]):
        got = lines[0][:40] if lines else "an empty file"
        raise MissionFileError(source, "line 1", f"expected the header {WPL_HEADER!r}, got {got!r}")
    home: GeoPosition | None = None
    items: list[WireItem] = []
    expected_index = 0
    for line_no, raw in enumerate(lines[1:], start=2):
        if not raw.strip():
            continue
        fields = raw.strip().split("\t") if "\t" in raw else raw.split()
        fields = [f.strip() for f in fields]
        if len(fields) != len(WPL_COLUMNS):
            raise MissionFileError(
                source, f"line {line_no}",
                f"expected {len(WPL_COLUMNS)} tab-separated fields ({' '.join(WPL_COLUMNS)}), got {len(fields)}")
        index = _wpl_int(source, line_no, "INDEX", fields[0], 0, 65536)
        if index != expected_index:
            raise MissionFileError(source, f"line {line_no}", f"{index}, expected {expected_index} (indices count up from 0)",
                                   field="INDEX")
        current = _wpl_int(source, line_no, "CURRENT", fields[1], 0, 1)
        frame = _wpl_int(source, line_no, "FRAME", fields[2], 0, 255)
        command = _wpl_int(source, line_no, "COMMAND", fields[3], 0, 65535)
        params = [_wpl_number(source, line_no, f"P{i + 1}", fields[4 + i]) for i in range(4)]
        x_f = _wpl_number(source, line_no, "LAT", fields[8])
        y_f = _wpl_number(source, line_no, "LON", fields[9])
        z = _wpl_number(source, line_no, "ALT", fields[10])
        autocontinue = _wpl_int(source, line_no, "AUTOCONTINUE", fields[11], 0, 1)

        def fail(which: int, why: str, _line=line_no) -> None:
            raise MissionFileError(source, f"line {_line}", why, field=("LAT", "LON")[which])

        _check_lat_lon(frame, x_f, y_f, fail)
        try:
            x, y = legacy_xy_to_int(frame, x_f, y_f)
        except ItemConversionError as exc:
            fail(0 if exc.result == 10 else 1, str(exc))
        if index == 0 and has_home:
            if command != CMD_NAV_WAYPOINT or frame not in GLOBAL_FRAMES:
                raise MissionFileError(
                    source, f"line {line_no}",
                    f"line 0 of a QGC WPL file is the home position: it must be a NAV_WAYPOINT (16) in a global "
                    f"frame {sorted(GLOBAL_FRAMES)}, got command {command} frame {frame}", field="COMMAND/FRAME")
            home = GeoPosition(lat_deg=x / DEG_E7, lon_deg=y / DEG_E7, depth_m=-z + 0.0, frame=frame)
        else:
            items.append(WireItem(seq=index - 1 if has_home else index, frame=frame, command=command, current=current,
                                  autocontinue=autocontinue, param1=params[0], param2=params[1], param3=params[2],
                                  param4=params[3], x=x, y=y, z=z, mission_type=mission_type))
        expected_index += 1
    if len(items) > 65535:
        raise MissionFileError(source, f"line {len(lines)}", f"{len(items)} items, at most 65535")
    plan = MissionPlan(items=tuple(item_from_wire(w) for w in items), mission_type=mission_type)
    return PlanFile(plan=plan, home=home, format="wpl")


def write_wpl(plan: MissionPlan, home: GeoPosition | None = None) -> str:
    """QGC WPL 110 text: line 0 = ``home`` (zeros if None), then the items; a FENCE or RALLY
    plan has no home line (MAVProxy's ``fence save`` / ``rally save`` form)."""
    out = [WPL_HEADER]
    first = 1
    if plan.mission_type != MISSION_TYPE_MISSION:
        first = 0
    elif home is not None:
        hx, hy, hz = home.xyz
        out.append("\t".join(["0", "1", str(home.frame), str(CMD_NAV_WAYPOINT), "0", "0", "0", "0",
                              _fmt_scaled(hx, 7), _fmt_scaled(hy, 7), _fmt_f32(hz), "1"]))
    else:
        out.append("\t".join(["0", "1", str(FRAME_GLOBAL), str(CMD_NAV_WAYPOINT), "0", "0", "0", "0",
                              "0.0000000", "0.0000000", "0", "1"]))
    for w in plan.wire_items:
        out.append("\t".join([
            str(w.seq + first), "0", str(w.frame), str(w.command),
            *(_fmt_f32(p) for p in w.params),
            _fmt_xy(w.frame, w.x), _fmt_xy(w.frame, w.y), _fmt_f32(w.z), "1" if w.autocontinue else "0",
        ]))
    return "\n".join(out) + "\n"


# --- QGroundControl .plan -----------------------------------------------------------------------------------
def _show(value: Any) -> str:
    """A JSON value for a message, cut short (a refused value may be a megabyte of array)."""
    text = json.dumps(value)
    return text if len(text) <= _SHOW_CHARS else text[: _SHOW_CHARS - 3] + "..."


def _json_number(source: str, path: str, value: Any, *, allow_null: bool = False) -> float:
    if value is None and allow_null:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise MissionFileError(source, path, f"must be a number{' or null' if allow_null else ''}, got {_show(value)}")
    try:
        v = float(value)
    except OverflowError:  # an integer literal beyond float range (JSON has no size limit)
        raise MissionFileError(source, path, "does not fit a float32") from None
    if math.isinf(v):
        raise MissionFileError(source, path, "must be finite")
    try:
        return check_f32(path, v)
    except WireError as exc:
        raise MissionFileError(source, path, str(exc)) from None


def _json_int(source: str, path: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (
            isinstance(value, float) and not value.is_integer()):
        raise MissionFileError(source, path, f"must be an integer, got {_show(value)}")
    if not lo <= value <= hi:  # compared before int(): a huge integer needs no conversion to be refused
        shown = str(int(value)) if isinstance(value, float) else _show(value)
        raise MissionFileError(source, path, f"{shown} outside {lo}..{hi}")
    return int(value)


def _json_object(source: str, path: str, value: Any) -> dict:
    if not isinstance(value, dict):
        raise MissionFileError(source, path, f"must be a JSON object, got {type(value).__name__}")
    return value


def _json_list(source: str, path: str, value: Any) -> list:
    if not isinstance(value, list):
        raise MissionFileError(source, path, f"must be a JSON array, got {type(value).__name__}")
    return value


def read_qgc_plan(text: str, *, source: str = "<plan>") -> PlanFile:
    """Parse a QGroundControl .plan (SimpleItems only; ComplexItems are refused by name)."""
    try:
        root = loads_bounded(text.lstrip("\ufeff"))
    except json.JSONDecodeError as exc:
        raise MissionFileError(source, f"line {exc.lineno} column {exc.colno}", f"not valid JSON ({exc.msg})") from None
    except InputLimitError as exc:
        raise MissionFileError(source, "(top level)", str(exc)) from None
    except ValueError as exc:  # the json module's own refusals, e.g. an integer of more than 4300 digits
        raise MissionFileError(source, "(top level)", f"not valid JSON ({exc})") from None
    root = _json_object(source, "(top level)", root)
    if root.get("fileType") != "Plan":
        raise MissionFileError(source, "fileType", f"must be \"Plan\", got {_show(root.get('fileType'))}")
    if "version" in root and _json_int(source, "version", root["version"], 0, 1000) != PLAN_FILE_VERSION:
        raise MissionFileError(source, "version", f"unsupported Plan file version {root['version']} "
                                                  f"(QGroundControl writes {PLAN_FILE_VERSION})")
    if "mission" not in root:
        raise MissionFileError(source, "mission", "missing")
    mission = _json_object(source, "mission", root["mission"])
    if "version" in mission and _json_int(source, "mission.version", mission["version"], 0, 1000) != PLAN_MISSION_VERSION:
        raise MissionFileError(source, "mission.version", f"unsupported mission version {mission['version']} "
                                                          f"(QGroundControl writes {PLAN_MISSION_VERSION})")
    raw_items = _json_list(source, "mission.items", mission.get("items"))
    items: list[WireItem] = []
    for i, raw in enumerate(raw_items):
        base = f"mission.items[{i}]"
        item = _json_object(source, base, raw)
        kind = item.get("type")
        if kind == "ComplexItem":
            complex_type = item.get("complexItemType", "?")
            raise MissionFileError(
                source, base,
                f"ComplexItem ({complex_type}) is not supported: surveys, corridor and structure scans are "
                f"expanded by QGroundControl only; replace it with simple waypoints", field="type")
        if kind != "SimpleItem":
            raise MissionFileError(source, f"{base}.type", f"must be \"SimpleItem\", got {_show(kind)}")
        command = _json_int(source, f"{base}.command", item.get("command"), 0, 65535)
        frame = _json_int(source, f"{base}.frame", item.get("frame"), 0, 255)
        params = _json_list(source, f"{base}.params", item.get("params"))
        if len(params) != 7:
            raise MissionFileError(source, f"{base}.params", f"must have 7 entries, got {len(params)}")
        p = [_json_number(source, f"{base}.params[{k}]", params[k], allow_null=True) for k in range(4)]
        positional = frame in GLOBAL_FRAMES or frame == FRAME_LOCAL_NED
        x_f = _json_number(source, f"{base}.params[4]", params[4], allow_null=not positional)
        y_f = _json_number(source, f"{base}.params[5]", params[5], allow_null=not positional)
        z = _json_number(source, f"{base}.params[6]", params[6], allow_null=True)
        auto = item.get("autoContinue", True)
        if not isinstance(auto, bool):
            raise MissionFileError(source, f"{base}.autoContinue", f"must be true or false, got {_show(auto)}")
        if "doJumpId" in item:
            _json_int(source, f"{base}.doJumpId", item["doJumpId"], 0, 2**31 - 1)

        def fail(which: int, why: str, _base=base) -> None:
            raise MissionFileError(source, f"{_base}.params[{4 + which}]", why)

        _check_lat_lon(frame, x_f, y_f, fail)
        try:
            x, y = legacy_xy_to_int(frame, x_f, y_f)
        except ItemConversionError as exc:
            fail(0 if exc.result == 10 else 1, str(exc))
        items.append(WireItem(seq=i, frame=frame, command=command, autocontinue=int(auto),
                              param1=p[0], param2=p[1], param3=p[2], param4=p[3], x=x, y=y, z=z))
    home = None
    if mission.get("plannedHomePosition") is not None:
        hp = _json_list(source, "mission.plannedHomePosition", mission["plannedHomePosition"])
        if len(hp) != 3:
            raise MissionFileError(source, "mission.plannedHomePosition", f"must be [lat, lon, alt], got {len(hp)} entries")
        lat = _json_number(source, "mission.plannedHomePosition[0]", hp[0])
        lon = _json_number(source, "mission.plannedHomePosition[1]", hp[1])
        alt = _json_number(source, "mission.plannedHomePosition[2]", hp[2], allow_null=True)

        def fail_home(which: int, why: str) -> None:
            raise MissionFileError(source, f"mission.plannedHomePosition[{which}]", why)

        _check_lat_lon(FRAME_GLOBAL, lat, lon, fail_home)
        home = GeoPosition(lat_deg=lat, lon_deg=lon, depth_m=0.0 if math.isnan(alt) else -alt + 0.0, frame=FRAME_GLOBAL)
    fence = _read_geofence(source, root.get("geoFence"))
    rally = _read_rally(source, root.get("rallyPoints"))
    plan = MissionPlan(items=tuple(item_from_wire(w) for w in items))
    return PlanFile(plan=plan, home=home, format="plan", fence=fence, rally=rally)


def _json_lat_lon(source: str, path: str, value: Any, *, with_alt: bool) -> tuple[float, float, float]:
    """[lat, lon] or [lat, lon, alt] (alt NaN if absent and not required)."""
    pair = _json_list(source, path, value)
    want = 3 if with_alt else 2
    if len(pair) != want:
        shape = "[lat, lon, alt]" if with_alt else "[lat, lon]"
        raise MissionFileError(source, path, f"must be {shape}, got {len(pair)} entries")
    lat = _json_number(source, f"{path}[0]", pair[0])
    lon = _json_number(source, f"{path}[1]", pair[1])
    alt = _json_number(source, f"{path}[2]", pair[2]) if with_alt else math.nan

    def fail(which: int, why: str) -> None:
        raise MissionFileError(source, f"{path}[{which}]", why)

    _check_lat_lon(FRAME_GLOBAL, lat, lon, fail)
    return lat, lon, alt


def _json_bool(source: str, path: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise MissionFileError(source, path, f"must be true or false, got {_show(value)}")
    return value


def _section_version(source: str, path: str, section: dict, expected: int, has_content: bool) -> None:
    if "version" not in section and not has_content:
        return
    version = _json_int(source, f"{path}.version", section.get("version"), 0, 1000)
    if version != expected:
        raise MissionFileError(source, f"{path}.version",
                               f"unsupported version {version} (QGroundControl writes {expected}, and ignores "
                               f"older sections)")


def _read_geofence(source: str, raw: Any) -> Geofence:
    if raw is None:
        return Geofence()
    section = _json_object(source, "geoFence", raw)
    raw_polygons = _json_list(source, "geoFence.polygons", section.get("polygons", []))
    raw_circles = _json_list(source, "geoFence.circles", section.get("circles", []))
    _section_version(source, "geoFence", section, PLAN_GEOFENCE_VERSION,
                     bool(raw_polygons or raw_circles or "breachReturn" in section))
    polygons = []
    for i, raw_poly in enumerate(raw_polygons):
        base = f"geoFence.polygons[{i}]"
        poly = _json_object(source, base, raw_poly)
        inclusion = _json_bool(source, f"{base}.inclusion", poly.get("inclusion"))
        raw_vertices = _json_list(source, f"{base}.polygon", poly.get("polygon"))
        vertices = [_json_lat_lon(source, f"{base}.polygon[{k}]", v, with_alt=False)[:2]
                    for k, v in enumerate(raw_vertices)]
        try:
            polygons.append(FencePolygon(vertices=tuple(vertices), inclusion=inclusion))
        except ValueError as exc:
            raise MissionFileError(source, f"{base}.polygon", str(exc)) from None
    circles = []
    for i, raw_circle in enumerate(raw_circles):
        base = f"geoFence.circles[{i}]"
        entry = _json_object(source, base, raw_circle)
        inclusion = _json_bool(source, f"{base}.inclusion", entry.get("inclusion"))
        circle = _json_object(source, f"{base}.circle", entry.get("circle"))
        lat, lon, _ = _json_lat_lon(source, f"{base}.circle.center", circle.get("center"), with_alt=False)
        radius = _json_number(source, f"{base}.circle.radius", circle.get("radius"))
        if not radius > 0:
            raise MissionFileError(source, f"{base}.circle.radius", f"must be > 0 m, got {_show(circle.get('radius'))}")
        circles.append(FenceCircle(center_lat_deg=lat, center_lon_deg=lon, radius_m=radius, inclusion=inclusion))
    return_point = None
    if section.get("breachReturn") is not None:
        lat, lon, alt = _json_lat_lon(source, "geoFence.breachReturn", section["breachReturn"], with_alt=True)
        return_point = FenceReturnPoint(lat_deg=lat, lon_deg=lon, depth_m=0.0 - alt)
    return Geofence(polygons=tuple(polygons), circles=tuple(circles), return_point=return_point)


def _read_rally(source: str, raw: Any) -> RallyPlan:
    if raw is None:
        return RallyPlan()
    section = _json_object(source, "rallyPoints", raw)
    raw_points = _json_list(source, "rallyPoints.points", section.get("points", []))
    _section_version(source, "rallyPoints", section, PLAN_RALLY_VERSION, bool(raw_points))
    points = []
    for i, raw_point in enumerate(raw_points):
        lat, lon, alt = _json_lat_lon(source, f"rallyPoints.points[{i}]", raw_point, with_alt=True)
        points.append(RallyPoint(lat_deg=lat, lon_deg=lon, depth_m=0.0 - alt))
    return RallyPlan(points=tuple(points))


def _deg7(value: float) -> float:
    """Degrees as the degE7 integer the wire carries would write them (7 decimals, exact)."""
    return round(float(value), 7)


def _geofence_json(fence: Geofence) -> dict:
    doc: dict[str, Any] = {
        "circles": [{"circle": {"center": [_deg7(c.center_lat_deg), _deg7(c.center_lon_deg)],
                                "radius": _json_f32(c.radius_m)},
                     "inclusion": c.inclusion, "version": 1} for c in fence.circles],
        "polygons": [{"inclusion": p.inclusion, "polygon": [[_deg7(lat), _deg7(lon)] for lat, lon in p.vertices],
                      "version": 1} for p in fence.polygons],
        "version": PLAN_GEOFENCE_VERSION,
    }
    if fence.return_point is not None:
        rp = fence.return_point
        doc["breachReturn"] = [_deg7(rp.lat_deg), _deg7(rp.lon_deg), _json_f32(0.0 - rp.depth_m)]
    return doc


def write_qgc_plan(plan: MissionPlan, home: GeoPosition | None = None, *, fence: Geofence | None = None,
                   rally: RallyPlan | None = None) -> str:
    """A QGroundControl .plan (file version 1, mission version 2) with SimpleItems, and the
    ``geoFence`` / ``rallyPoints`` sections from ``fence`` / ``rally`` (empty if None)."""
    items = []
    for w in plan.wire_items:
        params = [_json_f32(v) for v in w.params]
        params += [_xy_json(w.frame, w.x), _xy_json(w.frame, w.y), _json_f32(w.z)]
        items.append({
            "autoContinue": bool(w.autocontinue),
            "command": w.command,
            "doJumpId": w.seq + 1,  # QGroundControl numbers its SimpleItems from 1 for DO_JUMP
            "frame": w.frame,
            "params": params,
            "type": "SimpleItem",
        })
    if home is not None:
        hx, hy, hz = home.xyz
        planned_home = [hx / DEG_E7, hy / DEG_E7, _json_f32(hz)]
    else:
        first = next((w for w in plan.wire_items if w.frame in GLOBAL_FRAMES and (w.x, w.y) != (0, 0)), None)
        planned_home = [first.x / DEG_E7, first.y / DEG_E7, 0] if first is not None else [0, 0, 0]
    doc = {
        "fileType": "Plan",
        "geoFence": _geofence_json(fence or Geofence()),
        "groundStation": "lauv-mission",
        "mission": {
            "cruiseSpeed": 1,
            "firmwareType": MAV_AUTOPILOT_ARDUPILOTMEGA,
            "hoverSpeed": 1,
            "items": items,
            "plannedHomePosition": planned_home,
            "vehicleType": MAV_TYPE_SUBMARINE,
            "version": PLAN_MISSION_VERSION,
        },
        "rallyPoints": {"points": [[_deg7(p.lat_deg), _deg7(p.lon_deg), _json_f32(0.0 - p.depth_m)]
                                   for p in (rally or RallyPlan()).points],
                        "version": PLAN_RALLY_VERSION},
        "version": PLAN_FILE_VERSION,
    }
    return json.dumps(doc, indent=4, allow_nan=False) + "\n"


# --- files on disk -----------------------------------------------------------------------------------------
def sniff_format(text: str) -> FileFormat | None:
    """'wpl' for a QGC WPL header, 'plan' for JSON, None for anything else."""
    head = text.lstrip("\ufeff").lstrip()
    if head.startswith("QGC WPL"):
        return "wpl"
    if head.startswith("{"):
        return "plan"
    return None


def parse_mission_text(text: str, *, source: str, mission_type: int = MISSION_TYPE_MISSION) -> PlanFile:
    """``mission_type``: what a WPL file holds (a .plan says so itself: ``plan``, ``fence``, ``rally``)."""
    fmt = sniff_format(text)
    if fmt == "wpl":
        return read_wpl(text, source=source, mission_type=mission_type)
    if fmt == "plan":
        return read_qgc_plan(text, source=source)
    raise MissionFileError(source, "line 1", "neither a QGC WPL 110 file (first line 'QGC WPL 110') nor a "
                                             "QGroundControl .plan (JSON object)")


def read_mission_file(path: str | os.PathLike[str], *, max_bytes: int = MAX_FILE_BYTES,
                      mission_type: int = MISSION_TYPE_MISSION) -> PlanFile:
    """Read a .plan or QGC WPL file, recognised by content (not by extension); ``mission_type``
    says what a WPL file's items are (FENCE / RALLY files have no home line).

    Every failure is a MissionFileError: unreadable, not a regular file, more than ``max_bytes``,
    not UTF-8, malformed (see the module docstring's bounds)."""
    source = str(path)
    try:
        data = read_file_bounded(path, max_bytes=max_bytes)
    except OSError as exc:
        raise MissionFileError(source, "file", exc.strerror or str(exc)) from None
    except InputLimitError as exc:
        raise MissionFileError(source, "file", str(exc)) from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise MissionFileError(source, f"line {line}", "not UTF-8 text") from None
    return parse_mission_text(text, source=source, mission_type=mission_type)


def format_for_path(path: str | os.PathLike[str]) -> FileFormat:
    """By extension: .plan -> QGroundControl JSON, anything else (.waypoints, .txt) -> QGC WPL."""
    return "plan" if Path(path).suffix.lower() == ".plan" else "wpl"


def write_mission_file(path: str | os.PathLike[str], plan: MissionPlan, home: GeoPosition | None = None,
                       fmt: FileFormat | None = None, *, fence: Geofence | None = None,
                       rally: RallyPlan | None = None) -> None:
    """Write atomically (temporary file in the same directory, fsync, rename): never half a file.

    A WPL file holds ``plan`` only (of any mission type); a .plan holds a MISSION ``plan`` with
    ``fence`` and ``rally`` in their sections."""
    fmt = fmt or format_for_path(path)
    if fmt == "plan":
        if plan.mission_type != MISSION_TYPE_MISSION:
            raise ValueError("a .plan's mission section holds a MISSION plan; pass fences and rally points "
                             "as fence= / rally=")
        text = write_qgc_plan(plan, home, fence=fence, rally=rally)
    else:
        text = write_wpl(plan, home)
    write_text_atomically(path, text)


def write_text_atomically(path: str | os.PathLike[str], text: str, *, temp_prefix: str | None = None) -> None:
    """Temporary file in the same directory, fsync, rename: a reader sees the old or the new file.

    The temporary is ``<temp_prefix>XXXX.tmp`` (default ``.<name>.``), created 0600 by mkstemp
    (so a stored secret is the owner's only); the autopilot's state files name theirs
    ``<name>.`` so that its start-up clean-up (state_files.remove_stale_temporaries) finds them.
    """
    target = Path(path)
    prefix = temp_prefix if temp_prefix is not None else f".{target.name}."
    fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=".tmp", dir=str(target.parent or Path(".")))
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
