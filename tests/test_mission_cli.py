"""lauv-mission as a real process against a UDP vehicle built from the real vehicle-side machine.

:class:`UdpVehicle` is a small vehicle in a thread: one loopback UDP socket (port chosen by the
OS), a 5 Hz HEARTBEAT from component 1, the protocol's own :class:`VehicleMissionServer` for every
mission message, COMMAND_ACKs from a table, HOME_POSITION on request and a few telemetry streams.
"""

from __future__ import annotations

import json
import select
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.service.telemetry import statustexts
from mission import cli as mission_cli
from mission.bathymetry import BathymetryMap
from mission.geodesy import Georeference
from mission.hil_codec import new_parser, parse_datagram
from mission.mission_files import read_mission_file, write_qgc_plan, write_wpl
from mission.mission_items import GeoPosition, MissionPlan, MissionValidator, Surface, Waypoint
from mission.mission_protocol import UploadFailed, VehicleMissionServer, mission_current_message

M = mavlink
ROOT = Path(__file__).resolve().parents[1]
HOME_LAT_LON = (41.15, -8.75)


def island_map() -> BathymetryMap:
    depth = np.full((61, 61), 30.0)
    depth[40:51, 40:51] = np.nan  # land
    return BathymetryMap(depth_m=depth, cell_m=1.0, georef=Georeference.local_tangent(*HOME_LAT_LON), name="island")


MAP = island_map()


def geo(east: float, north: float, depth: float = 10.0) -> GeoPosition:
    lat, lon = MAP.to_geodetic(east, north)
    return GeoPosition(lat_deg=float(lat), lon_deg=float(lon), depth_m=depth)


def sea_plan(n: int = 4) -> MissionPlan:
    return MissionPlan(items=(*(Waypoint(position=geo(5 + 5 * i, 10 + 3 * i), acceptance_radius_m=2) for i in range(n)),
                              Surface()))


class UdpVehicle(threading.Thread):
    def __init__(self, *, plan: MissionPlan = MissionPlan(), answer_commands: bool = True,
                 command_results: dict[int, int] | None = None, send_to: tuple[str, int] | None = None,
                 command_texts: dict[int, str] | None = None) -> None:
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser = new_parser()
        self.server = VehicleMissionServer(validator=MissionValidator(bathymetry=MAP), sysid=1, plan=plan)
        self.answer_commands = answer_commands
        self.command_results = {M.MAV_CMD_MISSION_START: M.MAV_RESULT_UNSUPPORTED, **(command_results or {})}
        # A STATUSTEXT after a command's ACK, split into 50-character chunks as the autopilot does.
        self.command_texts = dict(command_texts or {})
        self.text_id = 0
        self.commands: list[tuple[int, tuple[float, ...]]] = []
        self.peers: set[tuple[str, int]] = set()
        self.send_to = send_to
        self.stop_event = threading.Event()
        self.lock = threading.Lock()

    def __enter__(self) -> UdpVehicle:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop_event.set()
        self.join(2)
        self.sock.close()

    def _send(self, msg, addr) -> None:
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.sock.sendto(data, addr)

    def _broadcast(self, msg) -> None:
        for addr in list(self.peers):
            self._send(msg, addr)

    def _telemetry(self) -> None:
        plan = self.server.plan
        self._broadcast(M.MAVLink_heartbeat_message(M.MAV_TYPE_SUBMARINE, M.MAV_AUTOPILOT_GENERIC,
                                                    M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 19, M.MAV_STATE_STANDBY, 3))
        self._broadcast(M.MAVLink_global_position_int_message(0, 411500000, -87500000, -5000, -5000, 0, 0, 0, 9000))
        self._broadcast(M.MAVLink_estimator_status_message(0, 0, 0, 0.2, 0, 0, 0, 0, 1.5, 0))
        self._broadcast(mission_current_message(seq=0, total=len(plan), mission_state=2 if len(plan) else 1,
                                                mission_id=plan.opaque_id))
        self._broadcast(M.MAVLink_nav_controller_output_message(0, 0, 0, 0, 42, 0, 0, 0))
        present = M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_AHRS
        self._broadcast(M.MAVLink_sys_status_message(present, present, M.MAV_SYS_STATUS_AHRS, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))

    def _on_command(self, msg, addr) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self.commands.append((msg.command, params))
        if not self.answer_commands:
            return
        result = self.command_results.get(msg.command, M.MAV_RESULT_ACCEPTED)
        self._send(M.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()),
                   addr)
        if msg.command in self.command_texts:
            self.text_id += 1
            for chunk in statustexts(M.MAV_SEVERITY_WARNING, self.command_texts[msg.command], self.text_id):
                self._send(chunk, addr)
        if msg.command == M.MAV_CMD_REQUEST_MESSAGE and int(msg.param1) == M.MAVLINK_MSG_ID_HOME_POSITION:
            self._send(M.MAVLink_home_position_message(411500000, -87500000, 0, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0), addr)

    def run(self) -> None:
        next_beat = 0.0
        while not self.stop_event.is_set():
            now = time.monotonic()
            if self.send_to is not None:
                self.peers.add(self.send_to)
            if now >= next_beat:
                self._telemetry()
                next_beat = now + 0.2
            ready, _, _ = select.select([self.sock], [], [], 0.01)
            if ready:
                try:
                    data, addr = self.sock.recvfrom(65535)
                except OSError:
                    continue
                for msg in parse_datagram(self.parser, data)[0]:
                    if addr not in self.peers:
                        self.peers.add(addr)
                        next_beat = 0.0  # a new ground station: greet it at once
                    with self.lock:
                        if self.server.handles(msg):
                            step = self.server.receive(msg, now_s=time.monotonic(), peer=addr)
                            for out in step.messages:
                                self._send(out.message, out.peer)
                            for event in step.events:  # what the service does: say why, in a STATUSTEXT
                                if isinstance(event, UploadFailed):
                                    text = f"Mission refused: {event.reason}"[:50].encode()
                                    self._send(M.MAVLink_statustext_message(M.MAV_SEVERITY_WARNING, text), addr)
                        elif msg.get_msgId() == M.MAVLINK_MSG_ID_COMMAND_LONG:
                            self._on_command(msg, addr)
            with self.lock:
                for out in self.server.poll(now_s=time.monotonic()).messages:
                    self._send(out.message, out.peer)


def lauv_mission() -> list[str]:
    script = Path(sys.executable).parent / "lauv-mission"
    return [str(script)] if script.exists() else [sys.executable, "-m", "mission.cli"]


def run_cli(*args: str, timeout_s: float = 20.0) -> subprocess.CompletedProcess:
    return subprocess.run([*lauv_mission(), *args], capture_output=True, text=True, timeout=timeout_s, cwd=ROOT)


def connect(v: UdpVehicle) -> list[str]:
    return ["--connect", f"udpout://127.0.0.1:{v.port}"]


# --- missions ----------------------------------------------------------------------------------------------
def test_upload_plan_then_download_both_formats(tmp_path):
    plan = sea_plan()
    src = tmp_path / "survey.plan"
    src.write_text(write_qgc_plan(plan))
    with UdpVehicle() as v:
        r = run_cli(*connect(v), "upload", str(src))
        assert r.returncode == 0, r.stderr
        assert f"uploaded {len(plan)} items to system 1 (opaque_id 0x{plan.opaque_id:08x})" in r.stdout
        assert v.server.plan == plan
        for name in ("back.plan", "back.waypoints"):
            r = run_cli(*connect(v), "download", str(tmp_path / name))
            assert r.returncode == 0, r.stderr
            back = read_mission_file(tmp_path / name)
            assert back.plan == plan
            assert back.home == GeoPosition(lat_deg=41.15, lon_deg=-8.75, depth_m=0, frame=0)  # HOME_POSITION
        assert json.loads((tmp_path / "back.plan").read_text())["fileType"] == "Plan"
        assert (tmp_path / "back.waypoints").read_text().startswith("QGC WPL 110\n0\t1\t0\t16")


def test_upload_wpl_and_clear(tmp_path):
    plan = sea_plan(2)
    src = tmp_path / "route.txt"
    src.write_text(write_wpl(plan))
    with UdpVehicle() as v:
        r = run_cli(*connect(v), "upload", str(src))
        assert r.returncode == 0, r.stderr
        assert v.server.plan == plan  # line 0 (home) was not uploaded
        r = run_cli(*connect(v), "clear")
        assert r.returncode == 0, r.stderr
        assert len(v.server.plan) == 0


def test_refused_upload_exits_3_with_the_mission_result_and_keeps_the_plan(tmp_path):
    old = sea_plan(3)
    bad = MissionPlan(items=(*sea_plan(2).items, Waypoint(position=geo(45, 45))))  # on the island
    src = tmp_path / "bad.plan"
    src.write_text(write_qgc_plan(bad))
    with UdpVehicle(plan=old) as v:
        r = run_cli(*connect(v), "upload", str(src))
        assert r.returncode == 3
        assert "upload refused by the vehicle: MAV_MISSION_INVALID_PARAM5_X" in r.stderr
        assert "vehicle: Mission refused: MAV_MISSION_INVALID_PARAM5_X" in r.stderr  # its STATUSTEXT
        assert v.server.plan is old


def test_bad_file_exits_2_naming_the_line(tmp_path):
    src = tmp_path / "broken.waypoints"
    src.write_text("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t41.15\t-8.75\t0\t1\n1\t0\t3\t16\t0\t0\t0\t0\t41.15\n")
    r = run_cli("--connect", "udpout://127.0.0.1:9", "upload", str(src))
    assert r.returncode == 2
    assert "line 3" in r.stderr and "expected 12 tab-separated fields" in r.stderr
    fenced = tmp_path / "fenced.plan"
    doc = json.loads(write_qgc_plan(sea_plan(1)))
    # Fences are uploaded now (tests/test_fence_sitl.py); a malformed section is still exit 2, by JSON path.
    doc["geoFence"]["circles"].append({"circle": {"center": [41.15, -8.75], "radius": 0}, "inclusion": True})
    fenced.write_text(json.dumps(doc))
    r = run_cli("--connect", "udpout://127.0.0.1:9", "upload", str(fenced))
    assert r.returncode == 2 and "geoFence.circles[0].circle.radius" in r.stderr and "must be > 0" in r.stderr


def test_no_vehicle_exits_5_within_a_few_seconds():
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a port that never answers
    silent.bind(("127.0.0.1", 0))
    try:
        start = time.monotonic()
        r = run_cli("--connect", f"udpout://127.0.0.1:{silent.getsockname()[1]}", "clear")
        elapsed = time.monotonic() - start
    finally:
        silent.close()
    assert r.returncode == 5 and "no vehicle" in r.stderr
    assert elapsed < 6.0


def test_udpin_listens_for_a_vehicle_that_sends_to_us(tmp_path):
    proc = subprocess.Popen([*lauv_mission(), "--connect", "udpin://127.0.0.1:0", "--heartbeat-timeout", "10",
                             "download", str(tmp_path / "m.plan")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        line = proc.stderr.readline()
        assert line.startswith("lauv-mission: listening on udpin://127.0.0.1:"), line
        port = int(line.strip().rsplit(":", 1)[1])
        with UdpVehicle(plan=sea_plan(2), send_to=("127.0.0.1", port)):
            out, err = proc.communicate(timeout=20)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert read_mission_file(tmp_path / "m.plan").plan == sea_plan(2)


def test_remote_address_needs_allow_remote():
    r = run_cli("--connect", "udpout://192.0.2.1:14550", "clear")
    assert r.returncode == 2 and "--allow-remote" in r.stderr


# --- commands and monitor ------------------------------------------------------------------------------------------
def test_commands_arm_mode_start():
    with UdpVehicle() as v:
        assert run_cli(*connect(v), "arm").returncode == 0
        assert run_cli(*connect(v), "mode", "guided").returncode == 0
        r = run_cli(*connect(v), "start")
        assert r.returncode == 3 and "MAV_RESULT_UNSUPPORTED" in r.stderr
        assert run_cli(*connect(v), "disarm").returncode == 0
    cmds = [(c, p[:2]) for c, p in v.commands]
    assert cmds == [
        (M.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0.0)),
        (M.MAV_CMD_DO_SET_MODE, (float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 4.0)),
        (M.MAV_CMD_MISSION_START, (0.0, 0.0)),
        (M.MAV_CMD_COMPONENT_ARM_DISARM, (0.0, 0.0)),
    ]


def test_a_long_refusal_is_printed_whole():
    """The vehicle's reason comes in 50-character STATUSTEXT chunks; lauv-mission prints it as one text."""
    reason = ("PreArm: IMU calibrating (12/120 s): the vehicle must rest at the surface "
              "until its biases are measured")
    assert len(reason) > 100
    with UdpVehicle(command_results={M.MAV_CMD_COMPONENT_ARM_DISARM: M.MAV_RESULT_TEMPORARILY_REJECTED},
                    command_texts={M.MAV_CMD_COMPONENT_ARM_DISARM: reason}) as v:
        r = run_cli(*connect(v), "arm")
    assert r.returncode == 3 and "MAV_RESULT_TEMPORARILY_REJECTED" in r.stderr
    assert f"vehicle: {reason}\n" in r.stderr
    assert [line for line in r.stderr.splitlines() if line.startswith("vehicle: ")] == [f"vehicle: {reason}"]


def test_session_reassembles_chunks_and_flushes_a_lost_end():
    """Session.pump on a scripted link: whole texts in Session.texts and to on_text, in order."""
    chunks = statustexts(M.MAV_SEVERITY_WARNING, "Z" * 120, 3)
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = new_parser()
    received = [m for c in chunks for m in parse_datagram(parser, c.pack(mav))[0]]
    clock = [0.0]

    class ScriptedLink:
        url = "udpout://127.0.0.1:9"

        def __init__(self, batches):
            self.batches = list(batches)

        def send(self, msg):
            pass

        def receive(self, wait_s):
            clock[0] += 0.1
            return self.batches.pop(0) if self.batches else []

    session = mission_cli.Session(ScriptedLink([received[:1], received[2:]]), clock=lambda: clock[0])
    seen = []
    session.on_text = lambda severity, text, now: seen.append(text)
    session.pump(0.0)
    session.pump(0.0)  # the middle chunk never comes
    assert session.texts == []
    for _ in range(12):  # ~1.2 s of silence
        session.pump(0.0)
    flushed = "Z" * 50 + "[...]" + "Z" * 20
    assert session.texts == [(M.MAV_SEVERITY_WARNING, flushed)] and seen == [flushed]


def test_command_without_ack_exits_4_after_bounded_retries():
    with UdpVehicle(answer_commands=False) as v:
        r = run_cli(*connect(v), "--command-timeout", "0.2", "--command-retries", "2", "arm")
    assert r.returncode == 4 and "no COMMAND_ACK after 3 attempt(s)" in r.stderr
    assert [c for c, _ in v.commands] == [M.MAV_CMD_COMPONENT_ARM_DISARM] * 3


def test_monitor_prints_status_lines():
    with UdpVehicle(plan=sea_plan(3)) as v:
        r = run_cli(*connect(v), "monitor", "--count", "3")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert len(lines) == 3
    last = lines[-1]
    assert "MANUAL" in last and "disarmed" in last and "41.1500000 -8.7500000 +-1.5 m depth 5.0 m" in last
    assert "item 0/4 NOT_STARTED" in last and "wp 42 m" in last and "unhealthy GPS" in last


# --- in-process pieces -----------------------------------------------------------------------------------------------
def test_command_transaction_retries_and_in_progress():
    txn = mission_cli.CommandTransaction(target_system=1, target_component=1, command=400, params=(1, 0, 0, 0, 0, 0, 0),
                                         timeout_s=1.0, retries=2)
    first = txn.start(now_s=0.0)
    assert first.confirmation == 0
    again = txn.poll(now_s=1.0)
    assert again is not None and again.confirmation == 1
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)

    def ack(result, target=255):
        return parse_datagram(new_parser(), M.MAVLink_command_ack_message(400, result, 0, 0, target, 190).pack(mav))[0][0]

    txn.receive(ack(M.MAV_RESULT_ACCEPTED, target=42), now_s=1.1)  # for another GCS
    assert not txn.done
    txn.receive(ack(M.MAV_RESULT_IN_PROGRESS), now_s=1.2)
    assert not txn.done and txn.poll(now_s=2.0) is None  # waiting extended to 2.2
    txn.receive(ack(M.MAV_RESULT_DENIED), now_s=2.1)
    assert txn.done and mission_cli.command_result_name(txn.result) == "MAV_RESULT_DENIED"


def test_parse_config_errors_exit_2(capsys):
    for argv in (["clear"], ["--connect", "tcp://127.0.0.1:0", "clear"], ["--connect", "udpout://127.0.0.1:0", "clear"],
                 ["--connect", "serial://dev/ttyUSB0", "clear"], ["--connect", "sctp://127.0.0.1:1", "clear"],
                 ["--connect", "udpout://127.0.0.1:5", "mode", "FLY"]):
        with pytest.raises(SystemExit) as exc:
            mission_cli.parse_config(argv)
        assert exc.value.code == 2
    config = mission_cli.parse_config(["--connect", "udpin://[::1]:0", "monitor", "--duration", "2"])
    assert config.url.scheme == "udpin" and config.duration_s == 2.0
    assert mission_cli.parse_config(["--connect", "tcp://127.0.0.1:5760", "clear"]).url.scheme == "tcp"
    assert str(mission_cli.parse_config(["--connect", "serial:///dev/ttyUSB0?baud=115200", "clear"]).url) == \
        "serial:///dev/ttyUSB0:115200"
