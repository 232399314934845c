"""Mission files (mission.mission_files): QGC WPL 110 and QGroundControl .plan, both ways."""

from __future__ import annotations

import json
import math

import pytest

from mission.mission_files import (
    MissionFileError,
    format_for_path,
    read_mission_file,
    read_qgc_plan,
    read_wpl,
    write_mission_file,
    write_qgc_plan,
    write_wpl,
)
from mission.mission_items import (
    FRAME_GLOBAL,
    FRAME_GLOBAL_RELATIVE_ALT,
    ChangeSpeed,
    GeoPosition,
    LocalNedPosition,
    LoiterTime,
    MissionPlan,
    RawItem,
    ReturnToLaunch,
    Surface,
    Waypoint,
)

# What Mission Planner / MAVProxy write: tabs, line 0 = home, frame 3 everywhere, 6-8 decimals.
WPL_SAMPLE = """QGC WPL 110
0\t1\t0\t16\t0\t0\t0\t0\t41.150000\t-8.750000\t0.000000\t1
1\t0\t3\t16\t0.000000\t2.000000\t0.000000\t0.000000\t41.15013500\t-8.74982100\t-10.000000\t1
2\t0\t3\t178\t0.000000\t1.200000\t-1.000000\t0.000000\t0.000000\t0.000000\t0.000000\t1
3\t0\t3\t19\t30.000000\t0.000000\t0.000000\t0.000000\t41.15020000\t-8.74970000\t-15.000000\t1
4\t0\t1\t16\t0\t0\t0\tnan\t20.5\t10.25\t5\t1
5\t0\t3\t20\t0.000000\t0.000000\t0.000000\t0.000000\t0.000000\t0.000000\t0.000000\t1
"""

# What QGroundControl 4.x writes (AltitudeMode & co. are extra keys, NaN params are null).
PLAN_SAMPLE = {
    "fileType": "Plan",
    "geoFence": {"circles": [], "polygons": [], "version": 2},
    "groundStation": "QGroundControl",
    "mission": {
        "cruiseSpeed": 15,
        "firmwareType": 3,
        "globalPlanAltitudeMode": 1,
        "hoverSpeed": 5,
        "items": [
            {"AMSLAltAboveTerrain": None, "Altitude": -10, "AltitudeMode": 1, "autoContinue": True, "command": 16,
             "doJumpId": 1, "frame": 3, "params": [0, 0, 0, None, 41.150135, -8.749821, -10], "type": "SimpleItem"},
            {"autoContinue": True, "command": 178, "doJumpId": 2, "frame": 2, "params": [1, 1.2, -1, 0, 0, 0, 0],
             "type": "SimpleItem"},
            {"AMSLAltAboveTerrain": None, "Altitude": -15, "AltitudeMode": 1, "autoContinue": True, "command": 19,
             "doJumpId": 3, "frame": 3, "params": [30, 0, 0, None, 41.1502, -8.7497, -15], "type": "SimpleItem"},
            {"autoContinue": True, "command": 20, "doJumpId": 4, "frame": 2, "params": [0, 0, 0, 0, 0, 0, 0],
             "type": "SimpleItem"},
        ],
        "plannedHomePosition": [41.15, -8.75, 0],
        "vehicleType": 12,
        "version": 2,
    },
    "rallyPoints": {"points": [], "version": 2},
    "version": 1,
}


def example_plan() -> MissionPlan:
    return MissionPlan(items=(
        ChangeSpeed(speed_m_s=0.8),
        Waypoint(position=GeoPosition(lat_deg=41.1501234, lon_deg=-8.7498765, depth_m=12.3), hold_s=1.5,
                 acceptance_radius_m=2.0, yaw_deg=None),
        Waypoint(position=GeoPosition(lat_deg=-0.0000001, lon_deg=179.9999999, depth_m=0, frame=FRAME_GLOBAL)),
        Waypoint(position=LocalNedPosition(north_m=-3.0001, east_m=12.5, depth_m=7.7), autocontinue=False),
        LoiterTime(position=GeoPosition(lat_deg=41.1502, lon_deg=-8.7497, depth_m=15, frame=FRAME_GLOBAL_RELATIVE_ALT),
                   time_s=30, radius_m=2.5, xtrack_location=None),
        Surface(),
        Surface(position=GeoPosition(lat_deg=41.1503, lon_deg=-8.7496, depth_m=0)),
        ReturnToLaunch(),
        RawItem(command=177, frame=2, param1=2, param2=-1),  # DO_JUMP: kept as it is
        RawItem(command=16, frame=6, param1=math.nan, x=411500000, y=-87500000, z=1e-7),
    ))


HOME = GeoPosition(lat_deg=41.15, lon_deg=-8.75, depth_m=0, frame=FRAME_GLOBAL)


# --- reading what other tools write --------------------------------------------------------------------------
def test_read_mission_planner_wpl():
    f = read_wpl(WPL_SAMPLE, source="mp.waypoints")
    assert f.format == "wpl" and f.home == HOME
    wp, speed, loiter, local, rtl = f.plan.items  # line 0 (home) is not an item
    assert isinstance(wp, Waypoint) and wp.position.frame == FRAME_GLOBAL_RELATIVE_ALT
    assert wp.position.depth_m == 10 and wp.acceptance_radius_m == 2
    assert wp.position.xyz[:2] == (411501350, -87498210)
    assert isinstance(speed, ChangeSpeed) and speed.speed_m_s == pytest.approx(1.2) and speed.frame == 3
    assert isinstance(loiter, LoiterTime) and loiter.time_s == 30 and loiter.position.depth_m == 15
    assert isinstance(local, Waypoint) and local.position == LocalNedPosition(north_m=20.5, east_m=10.25, depth_m=5)
    assert local.yaw_deg is None  # nan
    assert isinstance(rtl, ReturnToLaunch)


def test_read_qgroundcontrol_plan():
    f = read_qgc_plan(json.dumps(PLAN_SAMPLE, indent=4), source="qgc.plan")
    assert f.format == "plan" and f.home == HOME and f.fence_shapes == 0 and f.rally_points == 0
    wp, speed, loiter, rtl = f.plan.items
    assert isinstance(wp, Waypoint) and wp.yaw_deg is None and wp.position.depth_m == 10
    assert wp.position.xyz[:2] == (411501350, -87498210)
    assert isinstance(speed, ChangeSpeed) and speed.speed_type == 1 and speed.throttle_pct == -1
    assert isinstance(loiter, LoiterTime) and loiter.time_s == 30
    assert isinstance(rtl, ReturnToLaunch) and rtl.frame == 2
    assert read_wpl(WPL_SAMPLE).plan.items[0].position == wp.position  # the same point in both formats


# --- round trips --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("writer,reader", [(write_wpl, read_wpl), (write_qgc_plan, read_qgc_plan)], ids=["wpl", "plan"])
def test_write_read_round_trip_is_exact_on_the_wire(writer, reader):
    plan = example_plan()
    f = reader(writer(plan, HOME))
    assert f.plan == plan and f.home == HOME
    assert f.plan.wire_items == plan.wire_items and f.plan.opaque_id == plan.opaque_id
    assert writer(f.plan, f.home) == writer(plan, HOME)  # and the text is stable


def test_cross_format_round_trip():
    plan = example_plan()
    via_wpl = read_wpl(write_wpl(read_qgc_plan(write_qgc_plan(plan, HOME)).plan, HOME))
    assert via_wpl.plan == plan


def test_wpl_text_layout():
    text = write_wpl(MissionPlan(items=(
        Waypoint(position=GeoPosition(lat_deg=41.1501234, lon_deg=-8.7498765, depth_m=12.5), acceptance_radius_m=0.1),
    )))
    lines = text.splitlines()
    assert lines[0] == "QGC WPL 110"
    assert lines[1] == "0\t1\t0\t16\t0\t0\t0\t0\t0.0000000\t0.0000000\t0\t1"  # no home known: zeros
    assert lines[2] == "1\t0\t6\t16\t0\t0.1\t0\tnan\t41.1501234\t-8.7498765\t-12.5\t1"


def test_plan_text_layout_is_what_qgroundcontrol_reads():
    doc = json.loads(write_qgc_plan(example_plan(), HOME))
    assert doc["fileType"] == "Plan" and doc["version"] == 1 and doc["mission"]["version"] == 2
    assert doc["geoFence"]["version"] == 2 and doc["rallyPoints"]["version"] == 2
    assert doc["mission"]["plannedHomePosition"] == [41.15, -8.75, 0]
    item = doc["mission"]["items"][1]
    assert item == {"autoContinue": True, "command": 16, "doJumpId": 2, "frame": 6,
                    "params": [1.5, 2, 0, None, 41.1501234, -8.7498765, -12.3], "type": "SimpleItem"}
    # without a home, QGroundControl still gets a point to centre on
    no_home = json.loads(write_qgc_plan(example_plan()))
    assert no_home["mission"]["plannedHomePosition"] == [41.1501234, -8.7498765, 0]


# --- malformed files: refused with the line / path and the field -------------------------------------------------
def wpl_with(line: str, at: int = 2) -> str:
    lines = WPL_SAMPLE.splitlines()
    lines[at] = line
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("text,where,field", [
    ("QGC WPL 120\n", "line 1", None),
    (wpl_with("1\t0\t3\t16\t0\t0\t0\t0\t41.1\t-8.7\t-10"), "line 3", None),  # 11 fields
    (wpl_with("1\t0\t3\t16\t0\t0\tabc\t0\t41.1\t-8.7\t-10\t1"), "line 3", "P3"),
    (wpl_with("2\t0\t3\t16\t0\t0\t0\t0\t41.1\t-8.7\t-10\t1"), "line 3", "INDEX"),  # skips index 1
    (wpl_with("1\t0\t3\t16\t0\t0\t0\t0\t95.0\t-8.7\t-10\t1"), "line 3", "LAT"),
    (wpl_with("1\t0\t3\t16\t0\t0\t0\t0\t41.1\t-190\t-10\t1"), "line 3", "LON"),
    (wpl_with("1\t0\t3\t16\t0\t0\t0\t0\t41.1\t-8.7\t-10\t2"), "line 3", "AUTOCONTINUE"),
    (wpl_with("1\t0\t3\t1e6\t0\t0\t0\t0\t41.1\t-8.7\t-10\t1"), "line 3", "COMMAND"),
    (wpl_with("1\t0\t3\t16\t1e40\t0\t0\t0\t41.1\t-8.7\t-10\t1"), "line 3", "P1"),
    (wpl_with("0\t1\t2\t178\t0\t1\t0\t0\t0\t0\t0\t1", at=1), "line 2", "COMMAND/FRAME"),  # line 0 not a home
])
def test_malformed_wpl_names_line_and_field(text, where, field):
    with pytest.raises(MissionFileError) as exc:
        read_wpl(text, source="bad.waypoints")
    assert exc.value.where == where and exc.value.field == field
    assert str(exc.value).startswith(f"bad.waypoints: {where}")


def plan_with(change) -> str:
    doc = json.loads(json.dumps(PLAN_SAMPLE))
    change(doc)
    return json.dumps(doc, indent=4)


@pytest.mark.parametrize("text,where", [
    ('{"fileType": "Plan", "mission": {"items": [}', "line 1 column 44"),
    (plan_with(lambda d: d.update(fileType="GeoFence")), "fileType"),
    (plan_with(lambda d: d.update(version=2)), "version"),
    (plan_with(lambda d: d["mission"].update(version=1)), "mission.version"),
    (plan_with(lambda d: d["mission"].pop("items")), "mission.items"),
    (plan_with(lambda d: d["mission"]["items"][3]["params"].__setitem__(4, "north")), "mission.items[3].params[4]"),
    (plan_with(lambda d: d["mission"]["items"][0]["params"].__setitem__(4, None)), "mission.items[0].params[4]"),
    (plan_with(lambda d: d["mission"]["items"][0]["params"].__setitem__(4, 91.0)), "mission.items[0].params[4]"),
    (plan_with(lambda d: d["mission"]["items"][2]["params"].__setitem__(0, True)), "mission.items[2].params[0]"),
    (plan_with(lambda d: d["mission"]["items"][1]["params"].pop()), "mission.items[1].params"),
    (plan_with(lambda d: d["mission"]["items"][1].update(command=16.5)), "mission.items[1].command"),
    (plan_with(lambda d: d["mission"]["items"][1].update(autoContinue="yes")), "mission.items[1].autoContinue"),
    (plan_with(lambda d: d["mission"]["items"][1].update(type="Mystery")), "mission.items[1].type"),
    (plan_with(lambda d: d["mission"].update(plannedHomePosition=[41.15, -8.75])), "mission.plannedHomePosition"),
])
def test_malformed_plan_names_the_json_path(text, where):
    with pytest.raises(MissionFileError) as exc:
        read_qgc_plan(text, source="bad.plan")
    assert exc.value.where == where, str(exc.value)
    assert str(exc.value).startswith(f"bad.plan: {where}")


def test_complex_items_are_refused_by_name():
    survey = {"type": "ComplexItem", "complexItemType": "survey", "version": 5, "TransectStyleComplexItem": {}}
    text = plan_with(lambda d: d["mission"]["items"].insert(1, survey))
    with pytest.raises(MissionFileError) as exc:
        read_qgc_plan(text, source="survey.plan")
    assert exc.value.where == "mission.items[1]" and "ComplexItem (survey)" in str(exc.value)


def test_fence_and_rally_content_is_reported():
    def add(d):
        d["geoFence"]["polygons"].append({"inclusion": True, "polygon": [[41.1, -8.7], [41.2, -8.7], [41.2, -8.8]]})
        d["geoFence"]["circles"].append({"circle": {"center": [41.1, -8.7], "radius": 50}, "inclusion": False})
        d["rallyPoints"]["points"].append([41.15, -8.75, 0])

    f = read_qgc_plan(plan_with(add))
    assert f.fence_shapes == 2 and f.rally_points == 1 and len(f.plan) == 4


# --- files on disk ------------------------------------------------------------------------------------------------
def test_files_are_recognised_by_content_and_written_by_extension(tmp_path):
    plan = example_plan()
    json_in_txt = tmp_path / "mission.txt"
    json_in_txt.write_text(write_qgc_plan(plan, HOME))
    assert read_mission_file(json_in_txt).format == "plan"
    for name, fmt in (("a.plan", "plan"), ("a.waypoints", "wpl"), ("a.txt", "wpl"), ("A.PLAN", "plan")):
        path = tmp_path / name
        assert format_for_path(path) == fmt
        write_mission_file(path, plan, HOME)
        back = read_mission_file(path)
        assert back.format == fmt and back.plan == plan and back.home == HOME
    assert sorted(p.name for p in tmp_path.iterdir()) == ["A.PLAN", "a.plan", "a.txt", "a.waypoints", "mission.txt"]


def test_unreadable_files_are_reported(tmp_path):
    with pytest.raises(MissionFileError, match="line 1: neither a QGC WPL 110 file"):
        (tmp_path / "x.txt").write_text("hello\n")
        read_mission_file(tmp_path / "x.txt")
    with pytest.raises(MissionFileError, match="file"):
        read_mission_file(tmp_path / "missing.plan")
    (tmp_path / "bin.plan").write_bytes(b"{\n\xff\xfe}")
    with pytest.raises(MissionFileError, match="line 2: not UTF-8"):
        read_mission_file(tmp_path / "bin.plan")
