"""Geofence and rally model (mission/fence.py), its validation codes, the .plan geoFence /
rallyPoints sections and fence WPL files (mission/mission_files.py), and FENCE / RALLY plans in
the vehicle's protocol machine (mission/mission_protocol.py)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from mission.fence import (
    CMD_FENCE_CIRCLE_EXCLUSION,
    CMD_FENCE_CIRCLE_INCLUSION,
    CMD_FENCE_POLYGON_EXCLUSION,
    CMD_FENCE_POLYGON_INCLUSION,
    CMD_FENCE_RETURN_POINT,
    CMD_RALLY_POINT,
    FenceCircle,
    FencePolygon,
    FenceRefused,
    FenceReturnPoint,
    FenceValidator,
    Geofence,
    RallyPlan,
    RallyPoint,
    RallyValidator,
)
from mission.fence_geometry import LocalGeofence
from mission.maps import load_map
from mission.mission_files import (
    MissionFileError,
    parse_mission_text,
    read_mission_file,
    write_mission_file,
    write_qgc_plan,
    write_wpl,
)
from mission.mission_items import (
    MISSION_TYPE_ALL,
    MISSION_TYPE_FENCE,
    MISSION_TYPE_MISSION,
    MISSION_TYPE_RALLY,
    MissionPlan,
    MissionValidator,
    WireItem,
)
from mission.mission_protocol import GcsMissionClient, PlanAccepted, UploadFailed, VehicleMissionServer

TOY = load_map("toy")  # east 0..80 m, north -15..54 m


def ll(east: float, north: float) -> tuple[float, float]:
    lat, lon = TOY.to_geodetic(east, north)
    return round(float(lat), 7), round(float(lon), 7)


SQUARE = (ll(10, 0), ll(70, 0), ll(70, 40), ll(10, 40))
FENCE = Geofence(
    polygons=(FencePolygon(vertices=SQUARE), FencePolygon(vertices=(ll(30, 10), ll(40, 10), ll(35, 20)), inclusion=False)),
    circles=(FenceCircle(center_lat_deg=ll(50, 30)[0], center_lon_deg=ll(50, 30)[1], radius_m=4.0, inclusion=False),),
    return_point=FenceReturnPoint(lat_deg=ll(20, 20)[0], lon_deg=ll(20, 20)[1], depth_m=0.0),
)
RALLY = RallyPlan(points=(RallyPoint(lat_deg=ll(40, 20)[0], lon_deg=ll(40, 20)[1], depth_m=5.0),
                          RallyPoint(lat_deg=ll(60, 30)[0], lon_deg=ll(60, 30)[1], depth_m=0.0)))


def verdict(items) -> tuple[str, int | None]:
    v = FenceValidator(bathymetry=TOY).validate(items)
    return v.name, v.seq


def vertex(seq: int, lat_lon, *, count: float = 3, cmd: int = CMD_FENCE_POLYGON_INCLUSION, frame: int = 0,
           group: float = 0.0) -> WireItem:
    return WireItem(seq=seq, frame=frame, command=cmd, param1=count, param2=group, x=round(lat_lon[0] * 1e7),
                    y=round(lat_lon[1] * 1e7), mission_type=MISSION_TYPE_FENCE)


def triangle(start: int = 0, **kw) -> list[WireItem]:
    return [vertex(start + k, p, **kw) for k, p in enumerate((ll(10, 0), ll(70, 0), ll(40, 40)))]


# --- model <-> wire ---------------------------------------------------------------------------------
def test_wire_round_trip_and_order():
    items = FENCE.to_wire_items()
    assert [w.command for w in items] == [CMD_FENCE_RETURN_POINT] + [CMD_FENCE_POLYGON_INCLUSION] * 4 + \
        [CMD_FENCE_POLYGON_EXCLUSION] * 3 + [CMD_FENCE_CIRCLE_EXCLUSION]
    assert [w.seq for w in items] == list(range(9)) and all(w.mission_type == MISSION_TYPE_FENCE for w in items)
    assert items[1].param1 == 4 and items[5].param1 == 3 and items[8].param1 == 4.0
    assert Geofence.from_wire_items(items) == FENCE  # lat/lon already on the degE7 grid
    assert Geofence.from_plan(FENCE.to_plan()) == FENCE
    assert RallyPlan.from_wire_items(RALLY.to_wire_items()) == RALLY
    assert RALLY.to_wire_items()[0].z == -5.0 and RALLY.to_wire_items()[0].command == CMD_RALLY_POINT
    assert FenceValidator(bathymetry=TOY).validate(items).accepted
    assert RallyValidator(bathymetry=TOY).validate(RALLY.to_wire_items()).accepted


def test_adjacent_polygons_with_the_same_count_are_told_apart_by_counting():
    items = triangle(0) + triangle(3, cmd=CMD_FENCE_POLYGON_INCLUSION, group=1)
    fence = Geofence.from_wire_items(items)
    assert len(fence.polygons) == 2 and [p.group for p in fence.polygons] == [0, 1]


def test_local_gives_the_contract_shapes_in_map_metres():
    local = FENCE.local(TOY)
    assert isinstance(local, LocalGeofence)
    (inc,) = local.inclusion_polygons_en_m
    assert inc.shape == (4, 2) and np.allclose(inc, [[10, 0], [70, 0], [70, 40], [10, 40]], atol=0.02)
    (exc,) = local.exclusion_polygons_en_m
    assert exc.shape == (3, 2)
    assert local.inclusion_circles_en_m == ()
    (e, n, r), = local.exclusion_circles_en_m
    assert (e, n, r) == pytest.approx((50, 30, 4.0), abs=0.02)


# --- refusals, with the specific code and item ------------------------------------------------------------
def test_fewer_than_three_vertices_is_param1():
    assert verdict([vertex(0, ll(10, 0), count=2), vertex(1, ll(20, 0), count=2)]) == ("MAV_MISSION_INVALID_PARAM1", 0)


def test_open_polygon_is_param1_at_the_item_that_breaks_it():
    items = triangle()
    items[2] = vertex(2, ll(40, 40), count=4)  # the third vertex claims another count
    assert verdict(items) == ("MAV_MISSION_INVALID_PARAM1", 2)
    items = triangle()[:2] + [vertex(2, ll(50, 30), cmd=CMD_FENCE_POLYGON_EXCLUSION)]  # another command
    assert verdict(items) == ("MAV_MISSION_INVALID_PARAM1", 2)
    v = FenceValidator(bathymetry=TOY).validate(triangle()[:2])  # the plan ends inside the polygon
    assert (v.name, v.seq) == ("MAV_MISSION_INVALID_PARAM1", 1) and "open polygon" in v.reason


def test_bad_coordinates_are_param5_and_param6():
    items = triangle()
    items[1] = items[1].replace(x=91 * 10**7)
    assert verdict(items) == ("MAV_MISSION_INVALID_PARAM5_X", 1)
    items = triangle()
    items[2] = items[2].replace(y=-181 * 10**7)
    assert verdict(items) == ("MAV_MISSION_INVALID_PARAM6_Y", 2)


def test_bad_radius_is_param1():
    for radius in (0.0, -5.0, math.nan, math.inf):
        circle = WireItem(seq=0, frame=0, command=CMD_FENCE_CIRCLE_INCLUSION, param1=radius, x=round(ll(40, 20)[0] * 1e7),
                          y=round(ll(40, 20)[1] * 1e7), mission_type=MISSION_TYPE_FENCE)
        assert verdict([circle]) == ("MAV_MISSION_INVALID_PARAM1", 0), radius


def test_frame_command_group_return_point():
    assert verdict(triangle(frame=1)) == ("MAV_MISSION_UNSUPPORTED_FRAME", 0)
    assert verdict(triangle(frame=2)) == ("MAV_MISSION_UNSUPPORTED_FRAME", 0)
    assert verdict(triangle(frame=6)) == ("MAV_MISSION_ACCEPTED", None)  # every global frame
    waypoint = WireItem(seq=3, frame=0, command=16, x=round(ll(40, 20)[0] * 1e7), y=round(ll(40, 20)[1] * 1e7),
                        mission_type=MISSION_TYPE_FENCE)
    assert verdict(triangle() + [waypoint]) == ("MAV_MISSION_UNSUPPORTED", 3)
    items = triangle()
    items[1] = items[1].replace(param2=2.0)
    assert verdict(items) == ("MAV_MISSION_INVALID_PARAM2", 1)
    rp = FENCE.to_wire_items()[0]
    assert verdict([rp, rp.replace(seq=1)]) == ("MAV_MISSION_INVALID", 1)
    assert verdict([rp.replace(z=-150.0)]) == ("MAV_MISSION_INVALID_PARAM7", 0)  # 150 m deep


def test_self_intersecting_polygon_is_invalid_and_says_so():
    bow = [vertex(k, p, count=4) for k, p in enumerate((ll(10, 0), ll(70, 40), ll(70, 0), ll(10, 40)))]
    v = FenceValidator(bathymetry=TOY).validate(bow)
    assert (v.name, v.seq) == ("MAV_MISSION_INVALID", 0) and "self-intersecting" in v.reason
    repeated = [vertex(k, p, count=4) for k, p in enumerate((ll(10, 0), ll(70, 0), ll(70, 0), ll(10, 40)))]
    assert "coincide" in FenceValidator(bathymetry=TOY).validate(repeated).reason
    line = [vertex(k, p) for k, p in enumerate((ll(10, 0), ll(20, 0), ll(30, 0)))]
    assert "zero area" in FenceValidator(bathymetry=TOY).validate(line).reason


def test_fence_off_the_map_is_refused_with_a_message():
    far_east = [vertex(k, p) for k, p in enumerate((ll(500, 0), ll(560, 0), ll(530, 40)))]
    v = FenceValidator(bathymetry=TOY).validate(far_east)
    assert (v.name, v.seq) == ("MAV_MISSION_INVALID_PARAM6_Y", 0) and "entirely off the map 'toy'" in v.reason
    far_north = WireItem(seq=0, frame=0, command=CMD_FENCE_CIRCLE_EXCLUSION, param1=20.0, x=round(ll(40, 300)[0] * 1e7),
                         y=round(ll(40, 300)[1] * 1e7), mission_type=MISSION_TYPE_FENCE)
    assert verdict([far_north]) == ("MAV_MISSION_INVALID_PARAM5_X", 0)
    # A circle around the whole map overlaps it: accepted (the vehicle is inside it everywhere).
    around = far_north.replace(param1=5000.0, x=round(ll(40, 20)[0] * 1e7), y=round(ll(40, 20)[1] * 1e7))
    assert verdict([around]) == ("MAV_MISSION_ACCEPTED", None)
    # So is a polygon around the whole map (no vertex inside it).
    big = [vertex(k, p) for k, p in enumerate((ll(-500, -500), ll(500, -500), ll(0, 500)))]
    assert verdict(big) == ("MAV_MISSION_ACCEPTED", None)


def test_rally_refusals_use_the_waypoint_rules():
    items = list(RALLY.to_wire_items())
    rv = RallyValidator(bathymetry=TOY)
    assert rv.validate([items[0].replace(command=16)]).name == "MAV_MISSION_UNSUPPORTED"
    assert rv.validate([items[0].replace(frame=1)]).name == "MAV_MISSION_UNSUPPORTED_FRAME"
    assert rv.validate([items[0].replace(z=10.0)]).name == "MAV_MISSION_INVALID_PARAM7"  # above the surface
    off = rv.validate([items[0], items[1].replace(y=round(ll(500, 20)[1] * 1e7))])
    assert (off.name, off.seq) == ("MAV_MISSION_INVALID_PARAM6_Y", 1) and "off the map" in off.reason


def test_model_constructors_refuse_what_the_wire_would():
    with pytest.raises(ValueError, match="at least 3"):
        FencePolygon(vertices=SQUARE[:2])
    with pytest.raises(ValueError, match="self-intersecting"):
        FencePolygon(vertices=(SQUARE[0], SQUARE[2], SQUARE[1], SQUARE[3]))
    with pytest.raises(ValueError, match="latitude"):
        FencePolygon(vertices=((math.nan, 0.0), (1.0, 0.0), (1.0, 1.0)))
    with pytest.raises(ValueError, match="radius"):
        FenceCircle(center_lat_deg=41.0, center_lon_deg=-8.0, radius_m=0.0)
    with pytest.raises(FenceRefused) as info:
        Geofence.from_wire_items(triangle()[:2])
    assert info.value.verdict.name == "MAV_MISSION_INVALID_PARAM1"


# --- files --------------------------------------------------------------------------------------------
def test_plan_sections_round_trip_with_qgc_field_names(tmp_path):
    mission = MissionPlan()
    path = tmp_path / "all.plan"
    write_mission_file(path, mission, fence=FENCE, rally=RALLY)
    doc = json.loads(path.read_text())
    fence = doc["geoFence"]
    assert fence["version"] == 2 and doc["rallyPoints"]["version"] == 2
    assert fence["polygons"][0] == {"inclusion": True, "polygon": [list(p) for p in SQUARE], "version": 1}
    assert fence["circles"][0] == {"circle": {"center": list(ll(50, 30)), "radius": 4}, "inclusion": False,
                                   "version": 1}
    assert fence["breachReturn"] == [*ll(20, 20), 0]
    assert doc["rallyPoints"]["points"][0] == [*ll(40, 20), -5]
    back = read_mission_file(path)
    assert back.fence == FENCE and back.rally == RALLY and back.fence_shapes == 3 and back.rally_points == 2


@pytest.mark.parametrize("edit, where", [
    (lambda d: d["geoFence"]["polygons"].append({"inclusion": True, "polygon": [[41.15, -8.75], [41.16, -8.75]]}),
     "geoFence.polygons[0].polygon: a fence polygon needs at least 3 vertices"),
    (lambda d: d["geoFence"]["polygons"].append({"inclusion": True, "polygon": [[41.15, -8.75], [None, -8.7], [41.2, -8.7]]}),
     "geoFence.polygons[0].polygon[1][0]: must be a number"),
    (lambda d: d["geoFence"]["polygons"].append({"polygon": [[41.15, -8.75], [41.1, -8.7], [41.2, -8.7]]}),
     "geoFence.polygons[0].inclusion: must be true or false"),
    (lambda d: d["geoFence"]["circles"].append({"inclusion": False, "circle": {"center": [41.15, -8.75], "radius": -1}}),
     "geoFence.circles[0].circle.radius: must be > 0 m"),
    (lambda d: d["geoFence"]["circles"].append({"inclusion": False, "circle": {"center": [95, -8.75], "radius": 3}}),
     "geoFence.circles[0].circle.center[0]: latitude 95 outside -90..90"),
    (lambda d: d["rallyPoints"]["points"].append([41.15, -8.75]), "rallyPoints.points[0]: must be [lat, lon, alt]"),
    (lambda d: d["geoFence"].update(version=1, polygons=[{"inclusion": True, "polygon": [[41.15, -8.75], [41.1, -8.7], [41.2, -8.7]]}]),
     "geoFence.version: unsupported version 1"),
])
def test_malformed_sections_name_the_json_path(edit, where):
    doc = json.loads(write_qgc_plan(MissionPlan()))
    edit(doc)
    with pytest.raises(MissionFileError) as info:
        parse_mission_text(json.dumps(doc), source="f.plan")
    assert where in str(info.value)


def test_fence_wpl_has_no_home_line_and_is_mavproxys_format(tmp_path):
    plan = FENCE.to_plan()
    text = write_wpl(plan)
    lines = text.splitlines()
    assert lines[0] == "QGC WPL 110" and lines[1].startswith("0\t0\t3\t5000\t") and len(lines) == 1 + len(plan)
    back = parse_mission_text(text, source="f.waypoints", mission_type=MISSION_TYPE_FENCE).plan
    assert back == plan and back.mission_type == MISSION_TYPE_FENCE and back.opaque_id == plan.opaque_id
    # pymavlink's own reader (MAVProxy's `fence load`) sees the same items. In a process of its
    # own: the loader needs MAVLINK20=1 set before pymavlink.mavutil is first imported, which in
    # this process another test may already have done.
    path = tmp_path / "fence.txt"
    write_mission_file(path, plan)
    script = ("import json, sys\nfrom pymavlink import mavwp\n"
              "loader = mavwp.MissionItemProtocol_Fence(target_system=1, target_component=1)\n"
              "n = loader.load(sys.argv[1])\n"
              "print(json.dumps([n, [[w.command, round(w.x * 1e7), round(w.y * 1e7), w.param1] for w in loader.wpoints]]))\n")
    r = subprocess.run([sys.executable, "-c", script, str(path)], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "MAVLINK20": "1"})
    assert r.returncode == 0, r.stderr
    n, items = json.loads(r.stdout)
    assert n == len(plan)
    assert items == [[w.command, w.x, w.y, w.param1] for w in plan.wire_items]
    with pytest.raises(ValueError, match="fence="):
        write_mission_file(tmp_path / "x.plan", plan)


# --- the protocol machine -------------------------------------------------------------------------------
class Link:
    """The two machines wired back to back (lossless, in order)."""

    def __init__(self):
        self.events: list = []
        self.vehicle = VehicleMissionServer(validator=MissionValidator(bathymetry=TOY), sysid=1,
                                            fence_validator=FenceValidator(bathymetry=TOY),
                                            rally_validator=RallyValidator(bathymetry=TOY),
                                            on_plan_accepted=self.events.append)
        self.gcs = GcsMissionClient(target_system=1)
        self.mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
        self.vmav = M.MAVLink(None, srcSystem=1, srcComponent=1)
        self.vehicle_events: list = []

    def _parse(self, mav, msg):
        return M.MAVLink(None).decode(bytearray(msg.pack(mav)))

    def run(self, step):
        now = 0.0
        to_vehicle = list(step.messages)
        for _ in range(100_000):
            if not to_vehicle:
                if not self.gcs.busy:
                    return self.gcs.result
                now += 0.3
                to_vehicle += self.gcs.poll(now_s=now).messages
                continue
            out = to_vehicle.pop(0)
            vstep = self.vehicle.receive(self._parse(self.mav, out.message), now_s=now, address=("h", 1))
            self.vehicle_events.extend(vstep.events)
            for vout in vstep.messages:
                to_vehicle += self.gcs.receive(self._parse(self.vmav, vout.message), now_s=now).messages
        raise AssertionError("no end")


def test_fence_and_rally_are_separate_atomic_plans():
    link = Link()
    fence_plan = FENCE.to_plan()
    res = link.run(link.gcs.upload(fence_plan, now_s=0.0))
    assert res.ok and res.opaque_id == fence_plan.opaque_id
    assert link.vehicle.plan_of(MISSION_TYPE_FENCE) == fence_plan and len(link.vehicle.plan) == 0
    res = link.run(link.gcs.upload(RALLY.to_plan(), now_s=0.0))
    assert res.ok and link.vehicle.plan_of(MISSION_TYPE_RALLY) == RALLY.to_plan()
    down = link.run(link.gcs.download(now_s=0.0, mission_type=MISSION_TYPE_FENCE))
    assert down.ok and down.plan == fence_plan and down.opaque_id == fence_plan.opaque_id
    # A malformed fence: refused with its code, the previous fence kept.
    bad = MissionPlan.from_wire(triangle()[:2], MISSION_TYPE_FENCE)
    res = link.run(link.gcs.upload(bad, now_s=0.0))
    assert res.name == "MAV_MISSION_INVALID_PARAM1"
    assert link.vehicle.plan_of(MISSION_TYPE_FENCE) == fence_plan
    failed = [e for e in link.vehicle_events if isinstance(e, UploadFailed)]
    assert failed[-1].mission_type == MISSION_TYPE_FENCE
    # CLEAR_ALL with ALL clears the three, one PlanAccepted each.
    link.events.clear()
    res = link.run(link.gcs.clear(now_s=0.0, mission_type=MISSION_TYPE_ALL))
    assert res.ok
    assert sorted(e.plan.mission_type for e in link.events if isinstance(e, PlanAccepted)) == [0, 1, 2]
    assert len(link.vehicle.plan_of(MISSION_TYPE_FENCE)) == 0 and len(link.vehicle.plan_of(MISSION_TYPE_RALLY)) == 0


def test_a_server_without_fence_validator_still_refuses_fence_uploads():
    vehicle = VehicleMissionServer(validator=MissionValidator(bathymetry=TOY), sysid=1)
    assert vehicle.stored_types == frozenset({MISSION_TYPE_MISSION})
    assert vehicle.load_plan(FENCE.to_plan()).name == "MAV_MISSION_UNSUPPORTED"
