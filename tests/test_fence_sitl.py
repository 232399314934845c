"""Fences and rally points on the real processes (lauv-sim + lauv-autopilot over loopback UDP),
driven by MAVProxy 1.8.75 (`fence load` / `fence list`), MAVSDK-Python 4.1's geofence plugin,
lauv-mission and a raw pymavlink ground station. Fixtures and helpers: tests/test_mission_sitl.py.
"""

from __future__ import annotations

import asyncio
import math
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from mission.fence import (
    CMD_FENCE_CIRCLE_INCLUSION,
    CMD_FENCE_POLYGON_INCLUSION,
    FenceCircle,
    FencePolygon,
    Geofence,
    RallyPlan,
    RallyPoint,
)
from mission.maps import load_map
from mission.mission_files import read_mission_file, write_mission_file
from mission.mission_items import MISSION_TYPE_FENCE, MISSION_TYPE_RALLY, MissionPlan, WireItem
from mission.mission_protocol import mission_count_message
from sitl.gcs_client import GcsClient
from test_mission_sitl import EXAMPLE_PLAN, lauv_mission, vehicles  # noqa: F401 (fixture)

TOY = load_map("toy")
MAVPROXY = Path(sys.executable).parent / "mavproxy.py"


def ll(east: float, north: float) -> tuple[float, float]:
    lat, lon = TOY.to_geodetic(east, north)
    return round(float(lat), 7), round(float(lon), 7)


FENCE = Geofence(
    polygons=(FencePolygon(vertices=(ll(5, -10), ll(75, -10), ll(75, 50), ll(5, 50))),
              FencePolygon(vertices=(ll(30, 10), ll(40, 10), ll(35, 20)), inclusion=False)),
    circles=(FenceCircle(center_lat_deg=ll(55, 30)[0], center_lon_deg=ll(55, 30)[1], radius_m=6.0, inclusion=False),),
)
RALLY = RallyPlan(points=(RallyPoint(lat_deg=ll(40, 25)[0], lon_deg=ll(40, 25)[1], depth_m=5.0),
                          RallyPoint(lat_deg=ll(20, 30)[0], lon_deg=ll(20, 30)[1], depth_m=0.0)))


def wire_key(w) -> tuple:
    return (w.seq, w.frame, w.command, w.autocontinue, float(w.param1), float(w.param2), w.x, w.y, float(w.z))


def download_fence(port: int, path: Path) -> MissionPlan:
    dl = lauv_mission(port, "download", "--type", "fence", path)
    assert dl.returncode == 0, dl.stderr
    return read_mission_file(path, mission_type=MISSION_TYPE_FENCE).plan


def mavproxy(port: int, commands: str, cwd: Path) -> str:
    """A scripted MAVProxy run (it always exits with status 1: judge by its output)."""
    cmd = [sys.executable, str(MAVPROXY), f"--master=udpout:127.0.0.1:{port}", "--target-system=1",
           "--target-component=1", "--non-interactive", "--no-state", f"--cmd={commands}"]
    r = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=60, cwd=str(cwd),
                       start_new_session=True)
    return r.stdout


# --- MAVProxy: fence load / fence list, and the fence after kill -9 --------------------------------------------
def test_mavproxy_fence_load_list_and_kill_restart(vehicles, tmp_path):
    if not MAVPROXY.exists():
        pytest.skip("MAVProxy is not installed in this environment")
    v = vehicles(dt=0.1)
    fence_file = tmp_path / "fence.txt"
    write_mission_file(fence_file, FENCE.to_plan())  # QGC WPL without home: MAVProxy's fence file
    sent = FENCE.to_plan().wire_items
    # `fence list` after the upload is over (a download from the uploader mid-upload ends the upload).
    out = mavproxy(v.port, f"fence load {fence_file};repeat add 3 fence list;set requireexit True;repeat add 5 exit",
                   tmp_path)
    assert f"Sent all {len(sent)} fence items" in out and "Got MISSION_ACK: TYPE_FENCE: ACCEPTED" in out, out[-3000:]
    listing = re.findall(r"^(500\d) (\d+) (-?[\d.]+) (-?[\d.]+) (-?[\d.]+) p1=(-?[\d.]+)", out, re.MULTILINE)
    assert len(listing) >= len(sent), out[-3000:]
    shown = listing[:len(sent)]
    assert [int(c) for c, *_ in shown] == [w.command for w in sent]
    # MAVProxy truncates degrees * 1e7 to an int on upload: within one degE7 of the file.
    for (c, frame, x, y, z, p1), w in zip(shown, sent):
        assert abs(float(x) - w.x / 1e7) <= 1.1e-7 and abs(float(y) - w.y / 1e7) <= 1.1e-7 and float(p1) == w.param1
    before = download_fence(v.port, tmp_path / "before.waypoints")
    assert len(before) == len(sent)
    assert [(w.command, w.param1, w.frame) for w in before.wire_items] == [(w.command, w.param1, w.frame) for w in sent]
    assert all(abs(a.x - b.x) <= 1 and abs(a.y - b.y) <= 1 for a, b in zip(before.wire_items, sent))
    # The listing MAVProxy downloaded is what lauv-mission downloads.
    assert [round(float(x) * 1e7) for _, _, x, *_ in shown] == [w.x for w in before.wire_items]
    assert (v.state_dir / "fence.waypoints").exists()
    v.kill_autopilot()  # SIGKILL: no shutdown code runs
    v.start_autopilot()
    after = download_fence(v.port, tmp_path / "after.waypoints")
    assert [wire_key(w) for w in after.wire_items] == [wire_key(w) for w in before.wire_items]
    assert after.opaque_id == before.opaque_id
    out = mavproxy(v.port, "repeat add 2 fence list;set requireexit True;repeat add 4 exit", tmp_path)
    relisted = re.findall(r"^(500\d) (\d+) (-?[\d.]+) (-?[\d.]+) (-?[\d.]+) p1=(-?[\d.]+)", out, re.MULTILINE)
    assert relisted[:len(sent)] == shown


# --- MAVSDK's geofence plugin ---------------------------------------------------------------------------------
def test_mavsdk_geofence_upload_accepted(vehicles, tmp_path):
    pytest.importorskip("mavsdk")
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.geofence import Circle, FenceType, GeofenceAsync, GeofenceData, Point, Polygon

    v = vehicles(dt=0.1)
    square = [ll(5, -10), ll(75, -10), ll(75, 50), ll(5, 50)]
    center = ll(40, 20)

    async def session():
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as mavsdk:
            await mavsdk.add_any_connection(f"udpout://127.0.0.1:{v.port}")
            system = await mavsdk.first_autopilot(timeout_s=10.0)
            assert system is not None
            geofence = GeofenceAsync(system)
            data = GeofenceData(polygons=[Polygon([Point(lat, lon) for lat, lon in square], FenceType.INCLUSION)],
                                circles=[Circle(Point(*center), 8.0, FenceType.EXCLUSION)])
            await geofence.upload_geofence(data)  # raises GeofenceError unless ACCEPTED
            return await geofence.download_geofence()

    downloaded = asyncio.run(asyncio.wait_for(session(), 60.0))
    (poly,) = downloaded.polygons
    assert [(round(p.latitude_deg, 7), round(p.longitude_deg, 7)) for p in poly.points] == square
    (circle,) = downloaded.circles
    assert circle.radius == pytest.approx(8.0)
    # What the vehicle holds, through lauv-mission, as a .plan's geoFence section.
    back = tmp_path / "mavsdk.plan"
    dl = lauv_mission(v.port, "download", "--type", "fence", back)
    assert dl.returncode == 0, dl.stderr
    fence = read_mission_file(back).fence
    assert [p.vertices for p in fence.polygons] == [tuple(square)] and fence.polygons[0].inclusion
    (c,) = fence.circles
    assert (c.center_lat_deg, c.center_lon_deg, c.radius_m, c.inclusion) == (*center, 8.0, False)


# --- malformed fences: the specific code, the previous fence kept ---------------------------------------------
def _vertex(seq: int, lat_lon, count: float, command: int = CMD_FENCE_POLYGON_INCLUSION) -> WireItem:
    return WireItem(seq=seq, frame=0, command=command, param1=count, x=round(lat_lon[0] * 1e7),
                    y=round(lat_lon[1] * 1e7), mission_type=MISSION_TYPE_FENCE)


def test_malformed_fences_are_refused_with_their_code_and_the_fence_kept(vehicles):
    v = vehicles(dt=0.1)
    good = FENCE.to_plan()
    tri = (ll(10, 0), ll(70, 0), ll(40, 40))
    bad_plans = {
        "open polygon": ([_vertex(0, tri[0], 3), _vertex(1, tri[1], 3), _vertex(2, tri[2], 4)],
                         "MAV_MISSION_INVALID_PARAM1"),
        "< 3 vertices": ([_vertex(0, tri[0], 2), _vertex(1, tri[1], 2)], "MAV_MISSION_INVALID_PARAM1"),
        "bad radius": ([WireItem(seq=0, frame=0, command=CMD_FENCE_CIRCLE_INCLUSION, param1=-3.0, x=round(tri[0][0] * 1e7),
                                 y=round(tri[0][1] * 1e7), mission_type=MISSION_TYPE_FENCE)], "MAV_MISSION_INVALID_PARAM1"),
        "NaN radius": ([WireItem(seq=0, frame=0, command=CMD_FENCE_CIRCLE_INCLUSION, param1=math.nan,
                                 x=round(tri[0][0] * 1e7), y=round(tri[0][1] * 1e7), mission_type=MISSION_TYPE_FENCE)],
                       "MAV_MISSION_INVALID_PARAM1"),
        "latitude out of range": ([_vertex(0, tri[0], 3), _vertex(1, (91.0, tri[1][1]), 3), _vertex(2, tri[2], 3)],
                                  "MAV_MISSION_INVALID_PARAM5_X"),
        "self-intersecting": ([_vertex(k, p, 4) for k, p in enumerate((ll(10, 0), ll(70, 40), ll(70, 0), ll(10, 40)))],
                              "MAV_MISSION_INVALID"),
    }
    with GcsClient(v.port) as gcs:
        gcs.wait_heartbeat(5.0)
        client = gcs.mission_client()
        assert gcs.run_mission_operation(client, client.upload(good, now_s=time.monotonic())).ok
        for what, (items, code) in bad_plans.items():
            client = gcs.mission_client()
            result = gcs.run_mission_operation(client, client.upload(MissionPlan.from_wire(items, MISSION_TYPE_FENCE),
                                                                     now_s=time.monotonic()))
            assert result.name == code, what
        # A NaN vertex can only come as a legacy MISSION_ITEM (float x): refused when it arrives.
        gcs.send(mission_count_message(target_system=1, target_component=1, count=3, mission_type=MISSION_TYPE_FENCE))
        gcs.wait_for(lambda m: m.get_type() == "MISSION_REQUEST_INT" and m.mission_type == MISSION_TYPE_FENCE, 3.0)
        gcs.send(mavlink.MAVLink_mission_item_message(1, 1, 0, 0, CMD_FENCE_POLYGON_INCLUSION, 0, 1, 3, 0, 0, 0,
                                                      math.nan, tri[0][1], 0, MISSION_TYPE_FENCE))
        ack = gcs.wait_for(lambda m: m.get_type() == "MISSION_ACK" and m.mission_type == MISSION_TYPE_FENCE, 3.0)
        assert ack.type == mavlink.MAV_MISSION_INVALID_PARAM5_X
        text = gcs.wait_text("Fence refused", 3.0)
        client = gcs.mission_client()
        down = gcs.run_mission_operation(client, client.download(now_s=time.monotonic(), mission_type=MISSION_TYPE_FENCE))
    assert "Fence refused" in text
    assert down.ok and down.plan == good and down.opaque_id == good.opaque_id


# --- rally points, and a .plan with all three sections ----------------------------------------------------------
def test_plan_with_mission_fence_and_rally_round_trips_and_survives_restart(vehicles, tmp_path):
    v = vehicles(dt=0.1)
    mission = read_mission_file(EXAMPLE_PLAN)
    src = tmp_path / "all.plan"
    write_mission_file(src, mission.plan, mission.home, fence=FENCE, rally=RALLY)
    up = lauv_mission(v.port, "upload", src)  # QGroundControl's order: mission, fence, rally
    assert up.returncode == 0, up.stderr
    lines = up.stdout.splitlines()
    assert lines[0].startswith("uploaded 5 items") and lines[1].startswith("uploaded fence: 8 items") \
        and lines[2].startswith("uploaded rally points: 2 items"), up.stdout
    rally_wpl = tmp_path / "rally.waypoints"
    dl = lauv_mission(v.port, "download", "--type", "rally", rally_wpl)
    assert dl.returncode == 0, dl.stderr
    assert read_mission_file(rally_wpl, mission_type=MISSION_TYPE_RALLY).plan == RALLY.to_plan()
    v.kill_autopilot()
    v.start_autopilot()
    back = tmp_path / "back.plan"
    dl = lauv_mission(v.port, "download", back)  # a .plan gets all three
    assert dl.returncode == 0, dl.stderr
    got = read_mission_file(back)
    assert got.plan == mission.plan and got.fence == FENCE and got.rally == RALLY
    # Rally upload on its own (the WPL form), then CLEAR_ALL of every type.
    one = RallyPlan(points=RALLY.points[:1])
    write_mission_file(rally_wpl, one.to_plan())
    assert lauv_mission(v.port, "upload", "--type", "rally", rally_wpl).returncode == 0
    dl = lauv_mission(v.port, "download", "--type", "rally", tmp_path / "one.plan")
    assert read_mission_file(tmp_path / "one.plan").rally == one
    clear = lauv_mission(v.port, "clear", "--type", "all")
    assert clear.returncode == 0, clear.stderr
    dl = lauv_mission(v.port, "download", back)
    got = read_mission_file(back)
    assert len(got.plan) == 0 and got.fence.empty and len(got.rally) == 0


def test_rally_point_on_land_is_refused(vehicles, tmp_path):
    v = vehicles(dt=0.1)
    rally = tmp_path / "r.waypoints"
    land = RallyPlan(points=(RallyPoint(lat_deg=ll(40, 20)[0], lon_deg=ll(40, 20)[1], depth_m=5.0),
                             RallyPoint(lat_deg=ll(2000, 20)[0], lon_deg=ll(2000, 20)[1], depth_m=5.0)))
    write_mission_file(rally, land.to_plan())
    up = lauv_mission(v.port, "upload", "--type", "rally", rally)
    assert up.returncode == 3 and "MAV_MISSION_INVALID_PARAM6_Y" in up.stderr, up.stderr


# --- a corrupt stored fence: moved aside, announced at CRITICAL, never silently lost ------------------------------
def test_corrupt_fence_file_is_moved_aside_with_a_critical_notice(tmp_path):
    from autopilot.service.config import ServiceConfig
    from autopilot.service.links import parse_link_url
    from autopilot.service.service import AutopilotService

    (tmp_path / "fence.waypoints").write_text("QGC WPL 110\n0\t0\t0\t5001\tgarbage\n")
    write_mission_file(tmp_path / "rally.waypoints", RALLY.to_plan())
    config = ServiceConfig(sim=parse_link_url("udp://127.0.0.1:9", schemes=("udp",)), gcs=(), state_dir=tmp_path,
                           tlog_path=tmp_path / "run.tlog", seed=1)
    service = AutopilotService(config, TOY, on_ready=lambda line: None)
    try:
        (severity, text), = [n for n in service._notices if "fence.waypoints" in n[1]]
        assert severity == mavlink.MAV_SEVERITY_CRITICAL and "corrupt" in text and "no fence loaded" in text
        moved = list(tmp_path.glob("fence.waypoints.corrupt-*"))
        assert len(moved) == 1 and "garbage" in moved[0].read_text()
        assert service.geofence is None and service.rally == RALLY and service.fence_version == 1
        seen = []
        service.add_fence_listener(lambda: seen.append(service.fence_version))
        service._persist_plan(_accepted(FENCE.to_plan()))
        assert seen == [2] and service.geofence == FENCE
        assert read_mission_file(tmp_path / "fence.waypoints", mission_type=MISSION_TYPE_FENCE).plan == FENCE.to_plan()
    finally:
        service.close()


def _accepted(plan: MissionPlan):
    from mission.mission_protocol import PlanAccepted

    return PlanAccepted(plan=plan, previous=MissionPlan(mission_type=plan.mission_type), source_system=255,
                        source_component=190, peer=None)
