"""Stream ground-station links on the real processes: ``--gcs tcpin://`` (ArduPilot SITL's TCP
convention) and ``--gcs serial://`` (a telemetry radio, here a pair of pseudo-terminals).

lauv-sim + lauv-autopilot come from tests/test_mission_sitl.py's ``vehicles`` fixture (its udpin
link stays, the stream link is added with ``extra_args``); lauv-mission and MAVProxy run as
processes; a raw TCP client (below) writes frames byte by byte, many per write, garbage, and
one that never reads.
"""

from __future__ import annotations

import os
import pty
import random
import re
import select
import shutil
import socket
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.service.stream_links import TCP_LIMITS
from mission.mavlink_stream import parse_stream
from mission.mavlink_udp import new_parser
from mission.mission_files import read_mission_file
from mission.signing import write_key_file
from sitl.gcs_client import GcsClient
from test_mission_sitl import EXAMPLE_PLAN, EXAMPLE_WPL, lauv_mission, vehicles  # noqa: F401 (fixture)
from test_sitl_gcs_flood import MAX_HEARTBEAT_GAP_S, LinkWatch

TCPIN = ("--gcs", "tcpin://127.0.0.1:0")
MAX_FRAME_BYTES = 280


def tcp_port(v) -> int:
    for url in v.ready.gcs_urls:
        if url.startswith("tcpin://"):
            return int(url.rsplit(":", 1)[1])
    raise AssertionError(f"no tcpin link in {v.ready.gcs_urls}")


def gcs_heartbeat() -> mavlink.MAVLink_message:
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                             mavlink.MAV_STATE_ACTIVE, 3)


def read_param(name: bytes = b"", index: int = -1) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_param_request_read_message(1, 1, name, index)


class TcpGcs:
    """A raw ground station on one TCP connection (its own stream parser, as lauv-mission's)."""

    def __init__(self, port: int, *, receive_buffer_bytes: int | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if receive_buffer_bytes is not None:  # before connect: it sets the advertised window
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_buffer_bytes)
        self.sock.connect(("127.0.0.1", port))
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = new_parser()
        self.errors = 0

    def pack(self, msg: mavlink.MAVLink_message) -> bytes:
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return data

    def write(self, data: bytes, *, one_byte_per_write: bool = False) -> None:
        if not one_byte_per_write:
            self.sock.sendall(data)
            return
        for i in range(len(data)):
            self.sock.sendall(data[i:i + 1])
            time.sleep(0.001)  # with TCP_NODELAY: one segment each, the vehicle reads them one by one

    def messages(self, timeout_s: float) -> list[mavlink.MAVLink_message]:
        if not select.select([self.sock], [], [], timeout_s)[0]:
            return []
        data = self.sock.recv(65536)
        assert data, "the vehicle closed the connection"
        messages, errors = parse_stream(self.parser, data)
        self.errors += len(errors)
        return messages

    def wait_for(self, predicate, timeout_s: float, *, resend: bytes | None = None) -> mavlink.MAVLink_message:
        deadline = time.monotonic() + timeout_s
        next_beat = 0.0
        while (now := time.monotonic()) < deadline:
            if now >= next_beat:  # stay a live ground station meanwhile (and resend the request)
                self.write(self.pack(gcs_heartbeat()) + (resend or b""))
                next_beat = now + 1.0
            for msg in self.messages(min(0.2, deadline - now)):
                if predicate(msg):
                    return msg
        raise AssertionError(f"nothing matching within {timeout_s} s")

    def close(self) -> None:
        self.sock.close()


def is_param(name: str):
    return lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name


# --- lauv-mission and MAVProxy over TCP --------------------------------------------------------------------
def test_lauv_mission_uploads_and_downloads_over_tcp(vehicles, tmp_path):
    v = vehicles(dt=0.1, extra_args=TCPIN)
    url = f"tcp://127.0.0.1:{tcp_port(v)}"
    up = lauv_mission(0, "upload", EXAMPLE_PLAN, connect=url)
    assert up.returncode == 0 and "uploaded 5 items" in up.stdout, up.stderr
    back = tmp_path / "back.plan"
    dl = lauv_mission(0, "download", back, connect=url)
    assert dl.returncode == 0 and "downloaded 5 items" in dl.stdout, dl.stderr
    assert read_mission_file(back).plan.items == read_mission_file(EXAMPLE_PLAN).plan.items
    assert re.search(r"opaque_id (0x[0-9a-f]{8})", up.stdout)[1] == re.search(r"opaque_id (0x[0-9a-f]{8})", dl.stdout)[1]


def test_mavproxy_wp_load_over_tcp(vehicles, tmp_path):
    mavproxy = Path(sys.executable).parent / "mavproxy.py"
    if not mavproxy.exists():
        pytest.skip("MAVProxy is not installed in this environment")
    v = vehicles(dt=0.1, extra_args=TCPIN)
    wpl = tmp_path / "m.waypoints"
    shutil.copy(EXAMPLE_WPL, wpl)
    cmd = [sys.executable, str(mavproxy), f"--master=tcp:127.0.0.1:{tcp_port(v)}", "--target-system=1",
           "--target-component=1", "--non-interactive", "--no-state",
           f"--cmd=wp load {wpl};repeat add 2 wp list;set requireexit True;repeat add 4 exit"]
    r = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=60, cwd=str(tmp_path),
                       start_new_session=True)  # MAVProxy always exits with status 1
    assert "Sent all 6 waypoints" in r.stdout and "Got MISSION_ACK: TYPE_MISSION: ACCEPTED" in r.stdout, r.stdout[-3000:]
    # The vehicle holds it: counted over UDP by another station.
    gcs = GcsClient(v.port)
    try:
        gcs.wait_heartbeat(5.0)
        gcs.send(mavlink.MAVLink_mission_request_list_message(1, 1, 0))
        assert gcs.wait_for("MISSION_COUNT", 3.0).count == 6
    finally:
        gcs.close()


# --- framing: split, merged, garbage ---------------------------------------------------------------------
def test_tcp_frames_split_merged_and_garbage(vehicles):
    v = vehicles(dt=0.1, extra_args=TCPIN)
    gcs = TcpGcs(tcp_port(v))
    try:
        # One byte per write: a heartbeat and a request, 40-odd reads for the vehicle.
        gcs.write(gcs.pack(gcs_heartbeat()) + gcs.pack(read_param(b"SYSID_THISMAV")), one_byte_per_write=True)
        count = gcs.wait_for(is_param("SYSID_THISMAV"), 5.0).param_count
        # Many frames per write: every one answered (within the frame budget's burst of 200).
        n = min(40, count)
        gcs.write(b"".join(gcs.pack(read_param(index=i)) for i in range(n)))
        seen: set[int] = set()
        gcs.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and (seen.add(m.param_index) or len(seen) == n), 5.0)
        # Garbage with no frame start in it: counted (SYS_STATUS errors_comm), skipped, the next frame served.
        before = gcs.wait_for(lambda m: m.get_type() == "SYS_STATUS", 5.0).errors_comm
        rng = random.Random(12)
        garbage = bytes(b for b in rng.randbytes(2000) if b not in (0xFD, 0xFE))[:1000]
        gcs.write(garbage + gcs.pack(read_param(b"NAV_DEPTH")))
        gcs.wait_for(is_param("NAV_DEPTH"), 5.0)
        gcs.wait_for(lambda m: m.get_type() == "SYS_STATUS" and m.errors_comm > before, 5.0)
        # Random bytes with frame starts: a false header can swallow what follows it, but the
        # parser resynchronises and the same connection serves a request again.
        gcs.write(rng.randbytes(3000))
        request = gcs.pack(read_param(b"FS_GCS_TIMEOUT"))
        gcs.wait_for(is_param("FS_GCS_TIMEOUT"), 10.0, resend=request)
    finally:
        gcs.close()


# --- a reader that never reads ---------------------------------------------------------------------------
def _rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return int(re.search(r"VmRSS:\s+(\d+) kB", f.read())[1])


def test_tcp_reader_that_never_reads_is_bounded_and_stalls_nobody(vehicles):
    v = vehicles(dt=0.1, extra_args=TCPIN)
    udp = GcsClient(v.port)
    watch = LinkWatch(udp)
    stuck = TcpGcs(tcp_port(v), receive_buffer_bytes=4096)
    try:
        udp.wait_heartbeat(5.0)
        # The most telemetry the vehicle sends: every stream at 100 Hz to the stuck connection.
        requests = [gcs_heartbeat(), mavlink.MAVLink_request_data_stream_message(1, 1, mavlink.MAV_DATA_STREAM_ALL,
                                                                                   50, 1)]
        requests += [mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id,
                                                          10_000, 0, 0, 0, 0, 0)
                     for msg_id in (mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                                    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_VFR_HUD,
                                    mavlink.MAVLINK_MSG_ID_SYS_STATUS, mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE,
                                    mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS, mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR,
                                    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED_COV)]
        stuck.write(b"".join(stuck.pack(m) for m in requests))
        udp.poll(1.0)
        rss_start_kb = _rss_kb(v.ap.proc.pid)
        watch.reset()
        t0 = time.monotonic()
        rss_max_kb = rss_start_kb
        while time.monotonic() - t0 < 20.0:  # past TCP_LIMITS.stalled_close_s (10 s) after the buffers filled
            # It keeps talking (heartbeats, parameter lists) but never reads a byte.
            try:
                stuck.sock.send(stuck.pack(gcs_heartbeat()) + stuck.pack(
                    mavlink.MAVLink_param_request_list_message(1, 1)), socket.MSG_DONTWAIT)
            except (BlockingIOError, BrokenPipeError, ConnectionResetError):
                pass
            udp.poll(0.5)
            rss_max_kb = max(rss_max_kb, _rss_kb(v.ap.proc.pid))
        gap = watch.max_gap_s(until_s=time.monotonic())
    finally:
        stuck.close()
        udp.close()
    assert gap < MAX_HEARTBEAT_GAP_S, gap
    log = (v.work / "autopilot-1.log").read_text()
    waiting = [int(b) for b in re.findall(r"reads slower than we send: \w[\w ]* dropped \((\d+) bytes waiting", log)]
    assert waiting, log[-3000:]
    assert max(waiting) <= TCP_LIMITS.write_buffer_max_bytes + MAX_FRAME_BYTES, waiting
    assert re.search(r"has read nothing for 1\d s .*connection closed", log), log[-3000:]
    # Bounded: our write buffer (64 KB) and the kernel's small one, not 20 s of 100 Hz streams.
    assert rss_max_kb - rss_start_kb < 8 * 1024, (rss_start_kb, rss_max_kb)


# --- signing over TCP ---------------------------------------------------------------------------------------
def test_signing_over_tcp_as_over_udp(vehicles, tmp_path):
    key_path = tmp_path / "key"
    write_key_file(key_path, passphrase="lauv-links-test")
    v = vehicles(dt=0.1, extra_args=(*TCPIN, "--signing-key", str(key_path)))
    url = f"tcp://127.0.0.1:{tcp_port(v)}"
    up = lauv_mission(0, "--signing-key", key_path, "upload", EXAMPLE_PLAN, connect=url)
    assert up.returncode == 0 and "uploaded 5 items" in up.stdout, up.stderr
    r = lauv_mission(0, "--heartbeat-timeout", "2", "clear", connect=url)
    assert r.returncode == 6 and "signs its messages" in r.stderr, (r.returncode, r.stderr)
    dl = lauv_mission(0, "--signing-key", key_path, "download", tmp_path / "back.plan", connect=url)
    assert dl.returncode == 0 and "downloaded 5 items" in dl.stdout, dl.stderr


# --- serial: a pseudo-terminal pair ---------------------------------------------------------------------------
class PtyPair:
    """Two pseudo-terminals joined by a relay thread (what two radios are): a program on one
    slave end talks to a program on the other; both are real tty devices."""

    def __init__(self) -> None:
        self._masters, self._slaves, self.paths = [], [], []
        for _ in range(2):
            master, slave = pty.openpty()
            tty.setraw(slave)  # no echo, no line discipline before pyserial opens it
            self._masters.append(master)
            self._slaves.append(slave)  # kept open: a master reads EIO while no slave is open
            self.paths.append(os.ttyname(slave))
        self.bytes_relayed = 0
        self._stop = False
        self._thread = threading.Thread(target=self._relay, daemon=True)
        self._thread.start()

    def _relay(self) -> None:
        a, b = self._masters
        while not self._stop:
            for fd in select.select([a, b], [], [], 0.1)[0]:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    continue
                os.write(b if fd == a else a, data)
                self.bytes_relayed += len(data)

    def close(self) -> None:
        self._stop = True
        self._thread.join(2)
        for fd in self._masters + self._slaves:
            os.close(fd)


def test_serial_link_over_a_pty_pair_uploads_a_mission(vehicles, tmp_path):
    pair = PtyPair()
    try:
        vehicle_end, gcs_end = pair.paths
        v = vehicles(dt=0.1, extra_args=("--gcs", f"serial://{vehicle_end}?baud=115200"))
        assert f"serial://{vehicle_end}:115200" in v.ready.gcs_urls
        up = lauv_mission(0, "upload", EXAMPLE_PLAN, connect=f"serial://{gcs_end}?baud=115200")
        assert up.returncode == 0 and "uploaded 5 items" in up.stdout, up.stderr
        assert pair.bytes_relayed > 0
        # The vehicle has it (downloaded over its UDP link).
        back = tmp_path / "back.plan"
        dl = lauv_mission(v.port, "download", back)
        assert dl.returncode == 0, dl.stderr
        assert read_mission_file(back).plan.items == read_mission_file(EXAMPLE_PLAN).plan.items
    finally:
        pair.close()
