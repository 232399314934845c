"""Missions on the real processes: lauv-sim + lauv-autopilot over loopback UDP, driven by real
ground stations (lauv-mission, MAVSDK-Python's mission_raw, MAVProxy) and a raw pymavlink one.

Every process runs in its own process group (sitl.processes), on ports the OS chose, ready by its
READY line; every wait is bounded and the groups are killed at teardown. The flight that must
reach its waypoints runs at the toy map's dt 0.02 s; the others at the simulator's dt 0.1 s.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from mission.maps import load_map
from mission.mission_files import read_mission_file, write_mission_file
from mission.mission_items import (
    FRAME_GLOBAL,
    ChangeSpeed,
    GeoPosition,
    MissionPlan,
    Surface,
    Waypoint,
)
from mission.mission_protocol import mission_count_message, opaque_id_of
from sitl.gcs_client import GcsClient, GcsTimeout
from sitl.processes import ChildProcess, start_autopilot, start_sim

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE_PLAN = ROOT / "examples" / "toy-mission.plan"
EXAMPLE_WPL = ROOT / "examples" / "toy-mission.waypoints"
TOY = load_map("toy")
AUTO = 3
ACTIVE, COMPLETE = mavlink.MISSION_STATE_ACTIVE, mavlink.MISSION_STATE_COMPLETE
OPAQUE_RE = re.compile(r"opaque_id 0x([0-9a-f]{8})")


def geo(east: float, north: float, depth: float) -> GeoPosition:
    lat, lon = TOY.to_geodetic(east, north)
    return GeoPosition(lat_deg=round(float(lat), 7), lon_deg=round(float(lon), 7), depth_m=depth)


class Vehicle:
    """lauv-sim and lauv-autopilot on one state directory; the autopilot can be killed and restarted
    (the simulator resets itself when the autopilot's frame counter starts again)."""

    def __init__(self, work: Path, dt: float, extra_args: tuple[str, ...] = ()) -> None:
        self.work = work
        self.extra_args = tuple(extra_args)  # more lauv-autopilot options (e.g. --signing-key)
        self.state_dir = work / "state"
        self.children: list[ChildProcess] = []
        self.sim, self.sim_ready = start_sim(["--seed", "2", "--dt", f"{dt:g}"], log_path=work / "sim.log",
                                             ready_timeout_s=60)
        self.children.append(self.sim)
        self.ap: ChildProcess | None = None
        self.port = 0
        self.start_autopilot()

    def start_autopilot(self) -> None:
        n = len(self.children)
        self.ap, ready = start_autopilot(
            ["--sim", self.sim_ready.url, "--gcs", "udpin://127.0.0.1:0", "--state-dir", str(self.state_dir),
             "--tlog", str(self.work / f"autopilot-{n}.tlog"), "--seed", "2", *self.extra_args],
            log_path=self.work / f"autopilot-{n}.log", ready_timeout_s=60)
        self.children.append(self.ap)
        self.ready = ready  # every link as bound (e.g. a --gcs tcpin:// in extra_args)
        self.port = ready.udpin_port()

    def kill_autopilot(self) -> None:
        assert self.ap is not None
        self.ap.kill()  # SIGKILL to its process group: no shutdown code runs
        assert not self.ap.running

    def stop(self) -> None:
        for child in reversed(self.children):
            child.stop()


@pytest.fixture
def vehicles(tmp_path):
    started: list[Vehicle] = []

    def start(dt: float = 0.1, extra_args: tuple[str, ...] = ()) -> Vehicle:
        v = Vehicle(tmp_path / f"v{len(started)}", dt, extra_args)
        started.append(v)
        return v

    yield start
    for v in started:
        v.stop()


def lauv_mission(port: int, *args, gcs: GcsClient | None = None, timeout_s: float = 30.0,
                 connect: str | None = None) -> subprocess.CompletedProcess:
    """Run lauv-mission as a process (own group), keeping ``gcs`` polled meanwhile; ``connect``:
    another --connect URL than the udpin ``port`` (tcp://, serial://)."""
    argv = [sys.executable, "-m", "mission.cli", "--connect", connect or f"udpout://127.0.0.1:{port}",
            *map(str, args)]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            cwd=str(ROOT))
    deadline = time.monotonic() + timeout_s
    try:
        while proc.poll() is None:
            if time.monotonic() > deadline:
                raise TimeoutError(f"lauv-mission {args} still running after {timeout_s} s")
            if gcs is not None:
                gcs.poll(0.05)
            else:
                time.sleep(0.05)
        out, err = proc.communicate(timeout=5)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


def arm(gcs: GcsClient, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while (ack := gcs.arm()).result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED:
        assert time.monotonic() < deadline, gcs.texts[-3:]
        gcs.poll(0.1)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED


def same_items(a, b) -> bool:
    """Wire fields equal, NaN equal to NaN."""
    def key(i):
        params = tuple("nan" if math.isnan(p) else float(np.float32(p)) for p in (i.param1, i.param2, i.param3, i.param4))
        return (i.seq, i.frame, i.command, i.autocontinue, params, i.x, i.y, float(np.float32(i.z)))

    return [key(i) for i in a] == [key(i) for i in b]


# --- (1) lauv-mission upload, AUTO to completion --------------------------------------------------------
def test_lauv_mission_upload_then_auto_flies_every_item(vehicles, tmp_path):
    v = vehicles(dt=0.02)
    wps = {0: (30.0, 12.0), 2: (45.0, 22.0)}
    plan = MissionPlan(items=(Waypoint(position=geo(*wps[0], 12.0), acceptance_radius_m=2.0), ChangeSpeed(speed_m_s=1.3),
                              Waypoint(position=geo(*wps[2], 12.0), acceptance_radius_m=2.0), Surface()))
    path = tmp_path / "short.plan"
    write_mission_file(path, plan)
    up = lauv_mission(v.port, "upload", path)
    assert up.returncode == 0, up.stderr
    opaque = int(OPAQUE_RE.search(up.stdout).group(1), 16)
    assert opaque == plan.opaque_id
    reached: list[int] = []
    states: list[int] = []
    closest = {0: math.inf, 2: math.inf}
    targets = 0
    with GcsClient(v.port) as gcs:
        gcs.wait_heartbeat(5.0)
        gcs.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 20_000)

        def on_message(msg) -> None:
            nonlocal targets
            kind = msg.get_type()
            if kind == "MISSION_ITEM_REACHED":
                reached.append(msg.seq)
            elif kind == "MISSION_CURRENT":
                states.append(msg.mission_state)
            elif kind == "POSITION_TARGET_GLOBAL_INT":
                targets += 1
            elif kind == "GLOBAL_POSITION_INT":  # the estimate
                east, north = (float(x) for x in TOY.to_local(msg.lat / 1e7, msg.lon / 1e7))
                for seq, wp in wps.items():
                    closest[seq] = min(closest[seq], math.hypot(east - wp[0], north - wp[1]))

        gcs.on_message = on_message
        current = gcs.wait_for("MISSION_CURRENT", 3.0)
        assert (current.total, current.mission_state, opaque_id_of(current)) == (4, mavlink.MISSION_STATE_NOT_STARTED, opaque)
        arm(gcs)
        mode = lauv_mission(v.port, "mode", "AUTO", gcs=gcs)  # DO_SET_MODE, ArduSub custom mode 3
        assert mode.returncode == 0, mode.stderr
        done = gcs.wait_for(lambda m: m.get_type() == "MISSION_CURRENT" and m.mission_state == COMPLETE, 90.0)
        gcs.poll(0.3)
        hb = gcs.wait_heartbeat(3.0)
        texts = [t for _, t in gcs.texts]
    assert reached == [0, 1, 2, 3]  # MISSION_ITEM_REACHED for every item, in order, once
    assert ACTIVE in states and done.seq == 3 and done.total == 4 and opaque_id_of(done) == opaque
    assert hb.custom_mode == AUTO
    assert any(t.startswith("Leg 1/2: item 0") for t in texts) and any(t.startswith("Leg 2/2: item 2") for t in texts)
    assert "Mission complete (4 items)" in texts
    assert targets > 0  # POSITION_TARGET_GLOBAL_INT: the active leg's waypoint
    assert closest[0] <= 2.5 and closest[2] <= 2.5  # the estimate came to each waypoint


# --- (2) MAVSDK-Python mission_raw -----------------------------------------------------------------------
def test_mavsdk_mission_raw_upload_download_start(vehicles):
    pytest.importorskip("mavsdk")
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.mission_raw import MissionItem, MissionRawAsync
    from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync
    from mavsdk.plugins.mavlink_direct import MavlinkMessage
    from mavsdk.plugins.mission_raw import MissionRawError, MissionRawResult

    v = vehicles(dt=0.1)
    plan = read_mission_file(EXAMPLE_PLAN).plan
    items = [MissionItem(seq=w.seq, frame=w.frame, command=w.command, current=int(w.seq == 0),
                         autocontinue=w.autocontinue, param1=w.param1, param2=w.param2, param3=w.param3,
                         param4=w.param4, x=w.x, y=w.y, z=w.z, mission_type=0) for w in plan.wire_items]
    # A pymavlink watcher on its own socket sees what every ground station is sent.
    seen = {"states": [], "reached": [], "modes": [], "current": []}
    stop = threading.Event()
    watcher = GcsClient(v.port)

    def on_message(msg) -> None:
        kind = msg.get_type()
        if kind == "MISSION_CURRENT":
            seen["states"].append(msg.mission_state)
            seen["current"].append(msg.seq)
        elif kind == "MISSION_ITEM_REACHED":
            seen["reached"].append(msg.seq)
        elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
            seen["modes"].append(msg.custom_mode)

    watcher.on_message = on_message
    thread = threading.Thread(target=lambda: [watcher.poll(0.1) for _ in iter(stop.is_set, True)], daemon=True)
    thread.start()

    async def session() -> tuple:
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as mavsdk:
            await mavsdk.add_any_connection(f"udpout://127.0.0.1:{v.port}")
            system = await mavsdk.first_autopilot(timeout_s=10.0)
            assert system is not None
            mission = MissionRawAsync(system)
            assert await mission.upload_mission(items) == MissionRawResult.SUCCESS
            downloaded = await mission.download_mission()
            assert await mission.set_current_mission_item(1) == MissionRawResult.SUCCESS
            assert await mission.set_current_mission_item(0) == MissionRawResult.SUCCESS
            action = ActionAsync(system)  # MAVSDK's own arming (COMPONENT_ARM_DISARM)
            deadline = time.monotonic() + 30.0
            while True:
                try:
                    await action.arm()
                    break
                except Exception:  # refused while the surface fix settles (TEMPORARILY_REJECTED)
                    assert time.monotonic() < deadline
                    await asyncio.sleep(0.3)
            # MAVSDK's start_mission cannot command an ArduSub vehicle ("Cannot translate flight
            # mode to ArduPilot mode, for MAV_TYPE: 12", as with a real ArduSub): it fails, and the
            # mission is started as ArduSub's users start it, with MISSION_START (here through
            # MAVSDK's own MAVLink-direct plugin).
            try:
                await mission.start_mission()
            except MissionRawError:
                pass  # MAVSDK 4.1 refuses for MAV_TYPE_SUBMARINE; the mode is set below
            direct = MavlinkDirectAsync(system)
            fields = {"target_system": 1, "target_component": 1, "command": mavlink.MAV_CMD_MISSION_START,
                      "confirmation": 0, **{f"param{i}": 0 for i in range(1, 8)}}
            await direct.send_message(MavlinkMessage(message_name="COMMAND_LONG", system_id=255, component_id=190,
                                                     target_system_id=1, target_component_id=1,
                                                     fields_json=json.dumps(fields)))
            telemetry = TelemetryAsync(system)
            modes = set()
            deadline = time.monotonic() + 30.0
            while COMPLETE not in seen["states"] and time.monotonic() < deadline:
                modes.add(await telemetry.flight_mode())  # MAVSDK names ArduSub's AUTO as MISSION
                await asyncio.sleep(0.2)
            return downloaded, modes

    try:
        downloaded, modes = asyncio.run(asyncio.wait_for(session(), 90.0))
    finally:
        stop.set()
        thread.join(5)
        watcher.close()
    assert same_items(downloaded, items)
    assert [i.current for i in downloaded] == [1, 0, 0, 0, 0]
    assert 1 in seen["current"]  # set_current_mission_item was answered with MISSION_CURRENT
    assert AUTO in seen["modes"] and 4 not in seen["modes"]  # the mission ran in AUTO, not GUIDED
    assert FlightMode.MISSION in modes, modes
    assert ACTIVE in seen["states"] and COMPLETE in seen["states"]
    assert sorted(set(seen["reached"])) == [0, 1, 2, 3, 4]


# --- (3) MAVProxy wp load / wp list ------------------------------------------------------------------------
def test_mavproxy_wp_load_and_list(vehicles, tmp_path):
    mavproxy = Path(sys.executable).parent / "mavproxy.py"
    if not mavproxy.exists():
        pytest.skip("MAVProxy is not installed in this environment")
    v = vehicles(dt=0.1)
    wpl = tmp_path / "m.waypoints"
    shutil.copy(EXAMPLE_WPL, wpl)
    # The reference notes' non-interactive invocation; `wp list` repeated after the upload is done.
    cmd = [sys.executable, str(mavproxy), f"--master=udpout:127.0.0.1:{v.port}", "--target-system=1",
           "--target-component=1", "--non-interactive", "--no-state",
           f"--cmd=wp load {wpl};repeat add 2 wp list;set requireexit True;repeat add 4 exit"]
    r = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=60, cwd=str(tmp_path),
                       start_new_session=True)  # MAVProxy always exits with status 1
    out = r.stdout
    assert "Sent all 6 waypoints" in out and "Got MISSION_ACK: TYPE_MISSION: ACCEPTED" in out, out[-3000:]
    listing = re.findall(r"^(\d+) (\d+) (-?[\d.]+) (-?[\d.]+) (-?[\d.]+) p1=", out, re.MULTILINE)
    assert [int(c) for c, *_ in listing[:6]] == [16, 16, 178, 16, 16, 21]  # line 0 (home) is uploaded as item 0
    assert [float(alt) for *_, alt in listing[:6]] == [0.0, -20.0, 0.0, -20.0, -20.0, 0.0]
    # The vehicle's plan, downloaded with lauv-mission: MAVProxy's home item, then the file's items.
    back = tmp_path / "back.waypoints"
    dl = lauv_mission(v.port, "download", back)
    assert dl.returncode == 0, dl.stderr
    got = read_mission_file(back).plan
    expected = read_mission_file(EXAMPLE_WPL)
    assert len(got) == 6 and got.items[1:] == expected.plan.items
    home = got.items[0]
    assert isinstance(home, Waypoint) and home.position.depth_m == 0.0
    assert (home.position.lat_deg, home.position.lon_deg) == (expected.home.lat_deg, expected.home.lon_deg)
    assert int(OPAQUE_RE.search(dl.stdout).group(1), 16) == got.opaque_id


# --- (4) kill -9 and restart: the same mission ----------------------------------------------------------
def test_mavproxy_scripted_mode_arm_and_wp_load(vehicles, tmp_path):
    """One scripted MAVProxy run sets GUIDED by name, arms and loads a mission. ``--cmd`` runs
    before the first HEARTBEAT tells MAVProxy the vehicle type (so before it knows ArduSub's mode
    names), hence the mode and arm commands go through ``repeat``, which fires after the link is up
    (both are idempotent on the vehicle; the form docs/missions.md gives)."""
    mavproxy = Path(sys.executable).parent / "mavproxy.py"
    if not mavproxy.exists():
        pytest.skip("MAVProxy is not installed in this environment")
    v = vehicles(dt=0.1)
    wpl = tmp_path / "m.waypoints"
    shutil.copy(EXAMPLE_WPL, wpl)
    cmd = [sys.executable, str(mavproxy), f"--master=udpout:127.0.0.1:{v.port}", "--target-system=1",
           "--target-component=1", "--non-interactive", "--no-state",
           f"--cmd=wp load {wpl};repeat add 2 mode GUIDED;repeat add 3 arm throttle;set requireexit True;"
           "repeat add 18 exit"]
    r = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=90, cwd=str(tmp_path),
                       start_new_session=True)
    out = r.stdout
    assert "Got MISSION_ACK: TYPE_MISSION: ACCEPTED" in out, out[-3000:]
    assert "Unknown mode" not in out and "No mode mapping" not in out, out[-3000:]
    # The vehicle is armed in GUIDED (named by MAVProxy's ArduSub table) and holds the mission.
    gcs = GcsClient(v.port)
    try:
        hb = gcs.wait_heartbeat(5.0)
        assert hb.custom_mode == 4 and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, (hb, out[-2000:])
        gcs.send(mavlink.MAVLink_mission_request_list_message(1, 1, 0))
        assert gcs.wait_for("MISSION_COUNT", 3.0).count == 6
    finally:
        gcs.close()
    assert "GUIDED" in out  # MAVProxy names the mode it sees


def test_mission_survives_kill_and_restart(vehicles, tmp_path):
    v = vehicles(dt=0.1)
    up = lauv_mission(v.port, "upload", EXAMPLE_PLAN)
    assert up.returncode == 0, up.stderr
    opaque = int(OPAQUE_RE.search(up.stdout).group(1), 16)
    v.kill_autopilot()
    v.start_autopilot()
    back = tmp_path / "back.plan"
    dl = lauv_mission(v.port, "download", back)
    assert dl.returncode == 0, dl.stderr
    assert int(OPAQUE_RE.search(dl.stdout).group(1), 16) == opaque
    assert read_mission_file(back).plan == read_mission_file(EXAMPLE_PLAN).plan
    with GcsClient(v.port) as gcs:
        current = gcs.wait_for("MISSION_CURRENT", 3.0)
    assert (current.total, current.mission_state, opaque_id_of(current)) == (5, mavlink.MISSION_STATE_NOT_STARTED,
                                                                             opaque)


# --- (5) kill -9 during an upload: the previous mission intact ---------------------------------------------
def test_kill_during_upload_keeps_the_previous_mission(vehicles):
    v = vehicles(dt=0.1)
    old = read_mission_file(EXAMPLE_PLAN).plan
    rng = np.random.default_rng(5)
    big = MissionPlan(items=tuple(Waypoint(position=geo(float(e), float(n), 15.0))
                                  for e, n in zip(rng.uniform(5, 75, 500), rng.uniform(-10, 50, 500))))
    with GcsClient(v.port) as gcs:  # a raw pymavlink ground station
        gcs.wait_heartbeat(5.0)
        assert gcs.upload_mission(old).opaque_id == old.opaque_id
        gcs.send(mission_count_message(target_system=1, target_component=1, count=len(big), mission_type=0))
        answered = 0
        while answered < 200:  # answer part of the requests, then the autopilot dies mid-upload
            req = gcs.wait_for(lambda m: m.get_type() == "MISSION_REQUEST_INT", 2.0)
            if req.seq == answered:
                gcs.send(big.wire_items[req.seq].to_message(target_system=1, target_component=1))
                answered += 1
        gcs.wait_for(lambda m: m.get_type() == "MISSION_REQUEST_INT" and m.seq == 200, 2.0)
        v.kill_autopilot()
    v.start_autopilot()
    with GcsClient(v.port) as gcs:
        gcs.wait_heartbeat(5.0)
        result = gcs.download_mission()
        current = gcs.wait_for("MISSION_CURRENT", 3.0)
    assert result.ok and result.plan == old and result.opaque_id == old.opaque_id
    assert current.total == len(old) and opaque_id_of(current) == old.opaque_id
    stored = read_mission_file(v.state_dir / "mission.plan")
    assert stored.plan == old
    assert [p.name for p in v.state_dir.iterdir() if p.name.startswith(".") or p.suffix == ".tmp"] == []


def test_a_stored_mission_the_map_refuses_is_not_loaded(vehicles, tmp_path):
    """The stored file is validated again at start; a plan the vehicle cannot fly is dropped, said once."""
    v = vehicles(dt=0.1)
    v.kill_autopilot()
    bad = MissionPlan(items=(Waypoint(position=geo(40.0, 20.0, 95.0)),))  # deeper than the 30 m seafloor
    home = GeoPosition(lat_deg=41.15, lon_deg=-8.75, depth_m=0.0, frame=FRAME_GLOBAL)
    write_mission_file(v.state_dir / "mission.plan", bad, home)
    (v.state_dir / ".mission.plan.x1y2.tmp").write_text("half a file")  # as a crash mid-save leaves it
    v.start_autopilot()
    with GcsClient(v.port) as gcs:
        gcs.wait_heartbeat(5.0)
        gcs.wait_text("Stored mission refused", 3.0)
        count = gcs.download_mission()
        said = "".join(t for _, t in gcs.texts)  # a long STATUSTEXT comes in 50-character chunks
    assert "Stored mission refused, none loaded: MAV_MISSION_INVALID_PARAM5_X (item 0:" in said and "seafloor" in said
    assert count.ok and len(count.plan) == 0
    assert not (v.state_dir / ".mission.plan.x1y2.tmp").exists()


# --- (6) two ground stations with the same ids: never a mixed plan (issue 11, finding 2) ---------------------
def test_two_uploaders_with_the_same_ids_never_mix_a_plan(vehicles):
    """A and C are both 255/190 (QGroundControl's and lauv-mission's default) on two ports. A is
    half-way (the vehicle asked it for item 2) when C sends MISSION_COUNT and pushes its items 0
    and 1; then A sends its items 2 and 3. With sessions keyed by the ids alone the vehicle took
    C's COUNT as A restarting and stored, and ACKed, C0 C1 A2 A3. Keyed by address as well, C is
    DENIED (and told why), its items are ignored, and the plan on disk and read back is A's."""
    v = vehicles(dt=0.1)
    plan_a = MissionPlan(items=tuple(Waypoint(position=geo(e, n, 12.0))
                                     for e, n in ((20, 10), (30, 12), (40, 18), (45, 22))))
    plan_c = MissionPlan(items=tuple(Waypoint(position=geo(e, n, 12.0))
                                     for e, n in ((25, 30), (35, 35), (50, 30), (60, 25))))
    mixed = MissionPlan(items=plan_c.items[:2] + plan_a.items[2:])  # what the finding stored

    def item(plan: MissionPlan, seq: int):
        return plan.wire_items[seq].to_message(target_system=1, target_component=1)

    def request(seq: int):
        return lambda m: m.get_type() == "MISSION_REQUEST_INT" and m.seq == seq

    def transfer_reply(m) -> bool:
        return m.get_type() in ("MISSION_ACK", "MISSION_REQUEST_INT")

    with GcsClient(v.port) as a, GcsClient(v.port) as c:
        assert (a.mav.srcSystem, a.mav.srcComponent) == (c.mav.srcSystem, c.mav.srcComponent) == (255, 190)
        port_a = a.sock.getsockname()[1]
        assert port_a != c.sock.getsockname()[1]
        a.wait_heartbeat(5.0)
        c.wait_heartbeat(5.0)
        a.send(mission_count_message(target_system=1, target_component=1, count=len(plan_a), mission_type=0))
        for seq in (0, 1):
            a.wait_for(request(seq), 2.0)
            a.send(item(plan_a, seq))
        a.wait_for(request(2), 2.0)  # A is half-way
        c.send(mission_count_message(target_system=1, target_component=1, count=len(plan_c), mission_type=0))
        c_answer = c.wait_for(transfer_reply, 2.0)
        # C pushes its first items whatever it was told, then A goes on: C0 C1 A2 A3 on the wire.
        c.send(item(plan_c, 0))
        c.send(item(plan_c, 1))
        a.send(item(plan_a, 2))
        a.send(item(plan_a, 3))
        a_ack = a.wait_for(lambda m: m.get_type() == "MISSION_ACK", 3.0)
        c.poll(0.5)
        c_transfer = [(m.get_type(), m.type if m.get_type() == "MISSION_ACK" else m.seq)
                      for m in c.received if transfer_reply(m)]
        stored = read_mission_file(v.state_dir / "mission.plan").plan
        readback = a.download_mission()
        try:
            refused = c.wait_text("Mission refused", 3.0)
        except GcsTimeout:
            refused = ""
        # Once A is done, C may upload.
        c_later = c.upload_mission(plan_c)
        stored_later = read_mission_file(v.state_dir / "mission.plan").plan
    assert stored != mixed, "the vehicle stored a mix of two uploads (C0 C1 A2 A3)"
    assert stored == plan_a
    assert a_ack.type == mavlink.MAV_MISSION_ACCEPTED and opaque_id_of(a_ack) == plan_a.opaque_id
    assert c_answer.get_type() == "MISSION_ACK" and c_answer.type == mavlink.MAV_MISSION_DENIED
    assert c_transfer == [("MISSION_ACK", mavlink.MAV_MISSION_DENIED)], "C was asked for items or ACKed"
    assert readback.ok and readback.plan == plan_a and readback.opaque_id == plan_a.opaque_id
    assert f"upload by 255/190 at 127.0.0.1:{port_a} in progress" in refused, refused  # who holds it
    assert c_later.ok and c_later.opaque_id == plan_c.opaque_id and stored_later == plan_c
