"""Mission items (mission.mission_items): typed model <-> MISSION_ITEM_INT, plans, opaque_id, validation."""

from __future__ import annotations

import math
import struct
import zlib

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from mission.bathymetry import BathymetryMap
from mission.geodesy import Georeference
from mission.hil_codec import new_parser, parse_datagram
from mission.mission_items import (
    FRAME_GLOBAL,
    FRAME_GLOBAL_INT,
    FRAME_GLOBAL_RELATIVE_ALT,
    FRAME_GLOBAL_RELATIVE_ALT_INT,
    FRAME_LOCAL_NED,
    FRAME_MISSION,
    ChangeSpeed,
    GeoPosition,
    ItemConversionError,
    LocalNedPosition,
    LoiterTime,
    MissionPlan,
    MissionValidator,
    RawItem,
    ReturnToLaunch,
    Surface,
    VehicleLimits,
    Verdict,
    Waypoint,
    WireError,
    WireItem,
    check_count,
    item_from_wire,
    mission_result_name,
    validate_items,
)

M = mavlink


def sea_map() -> BathymetryMap:
    depth = np.full((41, 41), 30.0)
    depth[20:25, 20:25] = np.nan  # land
    return BathymetryMap(depth_m=depth, cell_m=1.0, georef=Georeference.local_tangent(41.15, -8.75), name="sea")


MAP = sea_map()


def geo(east: float, north: float, depth: float = 10.0, frame: int = FRAME_GLOBAL_RELATIVE_ALT_INT) -> GeoPosition:
    lat, lon = MAP.to_geodetic(east, north)
    return GeoPosition(lat_deg=float(lat), lon_deg=float(lon), depth_m=depth, frame=frame)


def every_item() -> list:
    return [
        Waypoint(position=geo(5, 5, 12.5), hold_s=2, acceptance_radius_m=1.5, pass_radius_m=0.5, yaw_deg=270),
        Waypoint(position=geo(5, 6, 3, frame=FRAME_GLOBAL)),
        Waypoint(position=geo(5, 7, 3, frame=FRAME_GLOBAL_INT)),
        Waypoint(position=geo(5, 8, 3, frame=FRAME_GLOBAL_RELATIVE_ALT)),
        Waypoint(position=LocalNedPosition(north_m=12.3456, east_m=1.5, depth_m=4), autocontinue=False),
        LoiterTime(position=geo(10, 10, 8), time_s=45, heading_required=1, radius_m=2, xtrack_location=0),
        LoiterTime(position=LocalNedPosition(north_m=3, east_m=4, depth_m=5), time_s=5),
        ReturnToLaunch(),
        ReturnToLaunch(frame=FRAME_GLOBAL_RELATIVE_ALT),
        Surface(),
        Surface(position=geo(15, 15, 0), yaw_deg=10),
        ChangeSpeed(speed_m_s=1.25),
        ChangeSpeed(speed_m_s=-1, speed_type=1, frame=FRAME_GLOBAL_RELATIVE_ALT),
        RawItem(command=M.MAV_CMD_DO_JUMP, frame=FRAME_MISSION, param1=1, param2=3),
        RawItem(command=16, frame=M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, x=411500000, y=-87500000, z=5, param4=math.nan),
    ]


@pytest.mark.parametrize("item", every_item(), ids=lambda i: type(i).__name__)
def test_item_wire_round_trip(item):
    wire = item.to_wire(seq=7)
    assert wire.seq == 7
    back = item_from_wire(wire)
    assert type(back) is type(item) and back == item and hash(back) == hash(item)
    # and through real bytes
    mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
    [msg] = parse_datagram(new_parser(), wire.to_message(target_system=1, target_component=1).pack(mav))[0]
    assert msg.get_type() == "MISSION_ITEM_INT"
    assert WireItem.from_message(msg) == wire


def test_depth_convention():
    w = Waypoint(position=geo(5, 5, 20)).to_wire()
    assert w.frame == FRAME_GLOBAL_RELATIVE_ALT_INT and w.z == -20.0  # ArduSub: altitude = -depth
    w = Waypoint(position=LocalNedPosition(north_m=1, east_m=2, depth_m=20)).to_wire()
    assert (w.frame, w.x, w.y, w.z) == (FRAME_LOCAL_NED, 10000, 20000, 20.0)  # x north, y east, z down, m*1e4
    item = item_from_wire(WireItem(seq=0, frame=FRAME_GLOBAL_INT, command=16, x=411500000, y=-87500000, z=-7.5))
    assert item.position.lat_deg == 41.15 and item.position.lon_deg == -8.75 and item.position.depth_m == 7.5


def test_positions_are_held_at_wire_resolution_for_equality():
    a = Waypoint(position=GeoPosition(lat_deg=41.150000001, lon_deg=-8.75, depth_m=10.1))
    b = Waypoint(position=GeoPosition(lat_deg=41.15, lon_deg=-8.75, depth_m=10.1))
    assert a == b  # 1e-9 deg is below degE7
    c = Waypoint(position=GeoPosition(lat_deg=41.1500001, lon_deg=-8.75, depth_m=10.1))
    assert a != c
    assert Waypoint(position=geo(1, 1), yaw_deg=None) == Waypoint(position=geo(1, 1), yaw_deg=math.nan)


def test_nan_parameters_compare_equal():
    a = RawItem(command=16, frame=6, param1=math.nan, param4=math.nan)
    b = RawItem(command=16, frame=6, param1=float("nan"), param4=-math.nan)
    assert a == b and hash(a) == hash(b)


def test_unknown_command_or_frame_becomes_raw():
    w = WireItem(seq=0, frame=6, command=M.MAV_CMD_NAV_TAKEOFF, param1=15, x=1, y=2, z=3)
    assert isinstance(item_from_wire(w), RawItem)
    w = WireItem(seq=0, frame=FRAME_MISSION, command=16, x=1, y=2, z=3)  # a waypoint without a real frame
    assert isinstance(item_from_wire(w), RawItem)
    assert item_from_wire(w).to_wire() == w


def test_unencodable_values_are_refused_by_name():
    with pytest.raises(WireError, match="lat_deg"):
        GeoPosition(lat_deg=300, lon_deg=0, depth_m=1)
    with pytest.raises(WireError, match="lon_deg"):
        GeoPosition(lat_deg=0, lon_deg=math.nan, depth_m=1)
    with pytest.raises(WireError, match="float32"):
        ChangeSpeed(speed_m_s=1e39)
    with pytest.raises(WireError, match="frame"):
        GeoPosition(lat_deg=0, lon_deg=0, depth_m=1, frame=FRAME_LOCAL_NED)
    with pytest.raises(WireError, match="x"):
        WireItem(seq=0, frame=0, command=16, x=2**31)
    with pytest.raises(WireError, match="seq"):
        WireItem(seq=70000, frame=0, command=16)


def test_legacy_mission_item_conversion_by_frame():
    def legacy(frame, x, y):
        return M.MAVLink_mission_item_message(1, 1, 0, frame, 16, 0, 1, 0, 0, 0, 0, x, y, -5, 0)

    assert WireItem.from_message(legacy(FRAME_GLOBAL_RELATIVE_ALT, 41.15, -8.75)).x == 411500000
    w = WireItem.from_message(legacy(FRAME_LOCAL_NED, 1.25, -2.5))
    assert (w.x, w.y) == (12500, -25000)
    w = WireItem.from_message(legacy(FRAME_MISSION, math.nan, 3.0))
    assert (w.x, w.y) == (0, 3)
    with pytest.raises(ItemConversionError) as exc:
        WireItem.from_message(legacy(FRAME_GLOBAL_INT, math.nan, 0.0))
    assert exc.value.result == M.MAV_MISSION_INVALID_PARAM5_X
    with pytest.raises(ItemConversionError) as exc:
        WireItem.from_message(legacy(FRAME_GLOBAL_INT, 0.0, 1e10))
    assert exc.value.result == M.MAV_MISSION_INVALID_PARAM6_Y


# --- plans -----------------------------------------------------------------------------------------------------
def test_opaque_id_is_the_crc32_of_the_canonical_items_and_never_zero():
    plan = MissionPlan(items=tuple(every_item()))
    expected = zlib.crc32(b"".join(w.canonical_bytes() for w in plan.wire_items)) or 1
    assert plan.opaque_id == expected != 0
    assert MissionPlan().opaque_id == 1  # crc32(b"") is 0, mapped to 1
    assert MissionPlan.from_wire(plan.wire_items).opaque_id == plan.opaque_id
    changed = MissionPlan(items=(*plan.items[:-1], ChangeSpeed(speed_m_s=1.0)))
    assert changed.opaque_id != plan.opaque_id
    # transfer state and NaN payloads do not change the id
    w = plan.wire_items[0]
    assert w.replace(current=1).canonical_bytes() == w.canonical_bytes()
    odd_nan = struct.unpack("<f", struct.pack("<I", 0x7FC00001))[0]
    assert RawItem(command=16, frame=6, param4=odd_nan).to_wire().canonical_bytes() == \
        RawItem(command=16, frame=6, param4=math.nan).to_wire().canonical_bytes()


def test_plan_checks_its_shape():
    with pytest.raises(ValueError, match="mission_type"):
        MissionPlan(mission_type=255)
    with pytest.raises(TypeError):
        MissionPlan(items=("not an item",))
    with pytest.raises(ValueError, match="seq"):
        MissionPlan.from_wire([WireItem(seq=1, frame=2, command=20)])
    plan = MissionPlan(items=[ReturnToLaunch()])
    assert isinstance(plan.items, tuple) and len(plan) == 1


# --- validation ----------------------------------------------------------------------------------------------------
def verdict(*items, limits=VehicleLimits()) -> Verdict:
    return validate_items(MissionPlan(items=items).wire_items, MAP, limits)


def test_a_valid_plan_is_accepted():
    assert verdict(*[i for i in every_item() if not isinstance(i, RawItem)]).accepted


@pytest.mark.parametrize("item,name", [
    (RawItem(command=M.MAV_CMD_DO_JUMP, frame=2), "MAV_MISSION_UNSUPPORTED"),
    (RawItem(command=16, frame=M.MAV_FRAME_BODY_FRD), "MAV_MISSION_UNSUPPORTED_FRAME"),
    (RawItem(command=178, frame=FRAME_LOCAL_NED, param2=1), "MAV_MISSION_UNSUPPORTED_FRAME"),
    (LoiterTime(position=geo(5, 5), time_s=math.nan), "MAV_MISSION_INVALID_PARAM1"),
    (LoiterTime(position=geo(5, 5), time_s=5, heading_required=0.5), "MAV_MISSION_INVALID_PARAM2"),
    (LoiterTime(position=geo(5, 5), time_s=5, radius_m=math.nan), "MAV_MISSION_INVALID_PARAM3"),
    (ChangeSpeed(speed_m_s=1, speed_type=2), "MAV_MISSION_INVALID_PARAM1"),  # climb speed
    (ChangeSpeed(speed_m_s=0), "MAV_MISSION_INVALID_PARAM2"),
    (ChangeSpeed(speed_m_s=1.7), "MAV_MISSION_INVALID_PARAM2"),
    (Surface(position=geo(5, 5), yaw_deg=math.inf), "MAV_MISSION_INVALID_PARAM4"),
    (LoiterTime(position=geo(22, 22), time_s=5), "MAV_MISSION_INVALID_PARAM5_X"),  # land
    (LoiterTime(position=geo(5, -3), time_s=5), "MAV_MISSION_INVALID_PARAM5_X"),  # south of the map
    (LoiterTime(position=geo(50, 5), time_s=5), "MAV_MISSION_INVALID_PARAM6_Y"),  # east of the map
    (LoiterTime(position=geo(5, 5, 29), time_s=5), "MAV_MISSION_INVALID_PARAM5_X"),  # 30 m < 29 + 2
    (LoiterTime(position=geo(5, 5, 101), time_s=5), "MAV_MISSION_INVALID_PARAM7"),
    (LoiterTime(position=LocalNedPosition(north_m=5, east_m=5, depth_m=-1), time_s=5), "MAV_MISSION_INVALID_PARAM7"),
])
def test_refusal_codes(item, name):
    v = verdict(ReturnToLaunch(), item)
    assert v.name == name and v.seq == 1 and v.reason
    assert name in str(v)


def test_first_failing_item_wins_and_checks_run_in_order():
    land = Waypoint(position=geo(22, 22))
    too_deep = Waypoint(position=geo(5, 5, 500))
    assert verdict(land, too_deep).seq == 0
    assert verdict(too_deep, land).name == "MAV_MISSION_INVALID_PARAM7"
    # within one item: the frame before the params, the params before the position
    assert verdict(RawItem(command=16, frame=12, param1=math.nan)).name == "MAV_MISSION_UNSUPPORTED_FRAME"
    assert verdict(Waypoint(position=geo(22, 22, 500), hold_s=-1)).name == "MAV_MISSION_INVALID_PARAM1"


def test_surface_here_needs_no_map_check_and_clearance_is_configurable():
    here = Surface(position=GeoPosition(lat_deg=0, lon_deg=0, depth_m=0))
    assert verdict(here).accepted and verdict(Surface()).accepted
    assert verdict(Waypoint(position=geo(5, 5, 29)), limits=VehicleLimits(clearance_m=0.5)).accepted


def test_count_checks():
    limits = VehicleLimits(max_items=5)
    assert check_count(5, 0, limits).accepted
    assert check_count(6, 0, limits).name == "MAV_MISSION_NO_SPACE"
    assert check_count(1, 1, limits).name == "MAV_MISSION_UNSUPPORTED"
    assert check_count(1, 2, limits).name == "MAV_MISSION_UNSUPPORTED"
    validator = MissionValidator(bathymetry=MAP, limits=limits)
    assert validator.check_count(0, 0).accepted
    assert validator.validate([ReturnToLaunch().to_wire(s) for s in range(6)]).name == "MAV_MISSION_NO_SPACE"


def test_limits_are_validated():
    with pytest.raises(ValueError, match="max_depth_m"):
        VehicleLimits(max_depth_m=-1)
    with pytest.raises(ValueError, match="max_items"):
        VehicleLimits(max_items=70000)


def test_result_names():
    assert mission_result_name(0) == "MAV_MISSION_ACCEPTED"
    assert mission_result_name(10) == "MAV_MISSION_INVALID_PARAM5_X"
    assert mission_result_name(99) == "MAV_MISSION_RESULT_99"
