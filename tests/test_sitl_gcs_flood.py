"""Issue 11, findings 1 and 4 and "bounded work", against the real processes: a ground station
flooding packed requests (64 KB datagrams, or MTU-sized ones at 100/s) neither stalls the
autopilot into a false failsafe nor starves another station; 100 distinct GUIDED goals a second
are coalesced (the simulation keeps its speed, the vehicle flies the last one); a full peer
table never locks a new ground station out."""

from __future__ import annotations

import math
import random
import socket
import threading
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from test_sitl_failsafe import _arm, work  # noqa: F401  (work is a fixture)

from mission.mission_files import read_mission_file
from mission import hil_codec
from sitl.gcs_client import GcsClient
from sitl.processes import start_autopilot, start_sim

GUIDED = 4
MAX_UDP_PAYLOAD = 65507
MTU_PAYLOAD = 1472  # an Ethernet MTU's UDP payload
MAX_HEARTBEAT_GAP_S = 1.5  # the autopilot heartbeats at 1 Hz; more than this is a stall
EXAMPLE_PLAN = Path(__file__).resolve().parents[1] / "examples" / "toy-mission.plan"


class LinkWatch:
    """What an honest ground station sees of the vehicle while it polls: the gaps between the
    autopilot's HEARTBEATs (wall clock), every mode and armed state they reported, and the
    simulation clock (GLOBAL_POSITION_INT.time_boot_ms) against the wall clock."""

    def __init__(self, gcs: GcsClient) -> None:
        self.heartbeats_s: list[float] = []
        self.modes: set[int] = set()
        self.armed: set[bool] = set()
        self.sim_clock: list[tuple[float, float]] = []  # (wall s, simulation s)
        gcs.on_message = self._on_message

    def _on_message(self, msg) -> None:
        now = time.monotonic()
        if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
            self.heartbeats_s.append(now)
            self.modes.add(msg.custom_mode)
            self.armed.add(bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED))
        elif msg.get_type() == "GLOBAL_POSITION_INT":
            self.sim_clock.append((now, msg.time_boot_ms / 1000.0))

    def reset(self) -> None:
        self.heartbeats_s.clear()
        self.modes.clear()
        self.armed.clear()
        self.sim_clock.clear()

    def max_gap_s(self, until_s: float | None = None) -> float:
        """The longest heartbeat gap, counting the time since the last one up to ``until_s``."""
        times = self.heartbeats_s + ([until_s] if until_s is not None else [])
        return max((b - a for a, b in zip(times, times[1:])), default=math.inf)

    def sim_rate(self) -> float:
        """Simulation seconds per wall second over what was watched."""
        (w0, s0), (w1, s1) = self.sim_clock[0], self.sim_clock[-1]
        return (s1 - s0) / (w1 - w0)


def _start(tmp, children, *extra: str):
    sim, sim_ready = start_sim(["--seed", "7", "--dt", "0.02"], log_path=tmp / "sim.log")
    children.append(sim)
    ap, ap_ready = start_autopilot(
        ["--sim", sim_ready.url, "--gcs", "udpin://127.0.0.1:0", "--state-dir", str(tmp / "state"), "--seed", "7",
         *extra],
        log_path=tmp / "autopilot.log",
    )
    children.append(ap)
    return ap, ap_ready.udpin_port()


def _raw_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    return sock


def _count_param_values(sock: socket.socket, duration_s: float) -> int:
    parser = hil_codec.new_parser()
    n = 0
    deadline = time.monotonic() + duration_s
    while (remaining := deadline - time.monotonic()) > 0:
        sock.settimeout(min(remaining, 0.2))
        try:
            data, _ = sock.recvfrom(65535)
        except socket.timeout:
            continue
        n += sum(m.get_msgId() == mavlink.MAVLINK_MSG_ID_PARAM_VALUE
                 for m in hil_codec.parse_datagram(parser, data).messages)
    return n


def test_packed_param_request_lists_do_not_stall_or_fail_safe(work):
    tmp, children = work
    # Short timeouts: the reported stall was 3-7 s per datagram.
    ap, port = _start(tmp, children, "--sim-timeout", "1.0", "--gcs-timeout", "2.0", "--gcs-failsafe", "surface")
    with GcsClient(port) as gcs:
        gcs.wait_heartbeat(5.0)
        count = gcs.param_read(index=0).param_count
        _arm(gcs)
        assert gcs.set_mode(GUIDED).result == mavlink.MAV_RESULT_ACCEPTED
        gcs.goal_local_ned(25.0, 60.0)
        gcs.wait_text("Goal accepted", 3.0)
        gcs.wait_for("POSITION_TARGET_GLOBAL_INT", 3.0)  # following the route
        n_texts = len(gcs.texts)
        watch = LinkWatch(gcs)

        flooder, flooder2 = _raw_socket(), _raw_socket()
        packer = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)
        frame = mavlink.MAVLink_param_request_list_message(1, 1).pack(packer)
        datagram = frame * (MAX_UDP_PAYLOAD // len(frame))
        assert len(datagram) > 64000
        # The other requests a GCS makes, packed the same way (from a second port).
        others = [_packed(packer, m, MAX_UDP_PAYLOAD) for m in (
            mavlink.MAVLink_mission_request_list_message(1, 1, mavlink.MAV_MISSION_TYPE_MISSION),
            mavlink.MAVLink_param_request_read_message(1, 1, b"NAV_DEPTH", -1),
            mavlink.MAVLink_mission_request_int_message(1, 1, 0, mavlink.MAV_MISSION_TYPE_MISSION),
            mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                                 mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0),
        )]
        with flooder, flooder2, GcsClient(port, sysid=253) as other:
            for _ in range(3):
                flooder.sendto(datagram, ("127.0.0.1", port))
                for packed in others:
                    flooder2.sendto(packed, ("127.0.0.1", port))
                gcs.poll(0.3)
            # Another ground station is served at once.
            t0 = time.monotonic()
            other.wait_heartbeat(3.0)
            assert other.param_read(index=1, timeout_s=3.0).param_index == 1
            assert len(other.param_list(timeout_s=3.0)) == count  # the paced list is complete
            assert time.monotonic() - t0 < 4.0
            # The flooder gets its list (coalesced: at most one list more per datagram), not 14,000
            # lists; counted from its socket buffer after a while (the stations keep heartbeating).
            gcs.poll(1.5)
            received = _count_param_values(flooder, 0.5)
            assert count <= received <= 3 * count, (received, count)

        # No failsafe: the simulator and this ground station never went silent.
        gcs.poll(2.5)
        texts = [t for _, t in gcs.texts[n_texts:]]
        assert not any("lost" in t.lower() or "Failsafe" in t for t in texts), texts
        assert not any(t.startswith("Goal") for t in texts), texts  # the route was not touched
        hb = gcs.wait_heartbeat(2.0)
        assert hb.custom_mode == GUIDED
        assert watch.max_gap_s() < MAX_HEARTBEAT_GAP_S, watch.heartbeats_s
        assert watch.modes == {GUIDED} and watch.armed == {True}
        gcs.wait_for("POSITION_TARGET_GLOBAL_INT", 2.0)  # still following it
    assert ap.running
    log_text = (tmp / "autopilot.log").read_text()
    assert "flood from" in log_text


def _packed(packer: mavlink.MAVLink, msg: mavlink.MAVLink_message, size: int) -> bytes:
    """As many copies of ``msg`` as fit in ``size`` bytes, in one datagram."""
    frame = msg.pack(packer)
    return frame * (size // len(frame))


def test_mtu_request_flood_does_not_delay_another_station(work):
    """One station sends 100 MTU-sized datagrams of requests a second (~45 frames each, 9x its
    frame budget); another station's parameter read and mission download complete promptly."""
    tmp, children = work
    ap, port = _start(tmp, children, "--sim-timeout", "1.0", "--gcs-timeout", "2.0", "--gcs-failsafe", "surface")
    plan = read_mission_file(EXAMPLE_PLAN).plan
    with GcsClient(port) as gcs:
        gcs.wait_heartbeat(5.0)
        assert gcs.upload_mission(plan, timeout_s=10.0).result == mavlink.MAV_MISSION_ACCEPTED
        _arm(gcs)
        assert gcs.set_mode(GUIDED).result == mavlink.MAV_RESULT_ACCEPTED
        gcs.goal_local_ned(25.0, 60.0)
        gcs.wait_text("Goal accepted", 3.0)
        n_texts = len(gcs.texts)
        watch = LinkWatch(gcs)

        packer = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)
        kinds = [
            mavlink.MAVLink_param_request_read_message(1, 1, b"", 0),
            mavlink.MAVLink_param_request_list_message(1, 1),
            mavlink.MAVLink_mission_request_list_message(1, 1, mavlink.MAV_MISSION_TYPE_MISSION),
            mavlink.MAVLink_mission_request_int_message(1, 1, 1, mavlink.MAV_MISSION_TYPE_MISSION),
        ]
        datagrams = [_packed(packer, m, MTU_PAYLOAD) for m in kinds]
        stop = threading.Event()
        sent = [0]

        def flood() -> None:
            with _raw_socket() as sock:
                t0 = time.monotonic()
                while not stop.is_set():
                    sock.sendto(datagrams[sent[0] % len(datagrams)], ("127.0.0.1", port))
                    sent[0] += 1
                    time.sleep(max(0.0, t0 + sent[0] / 100.0 - time.monotonic()))  # 100 datagrams/s

        flooder = threading.Thread(target=flood, daemon=True)
        flooder.start()
        try:
            gcs.poll(1.0)  # the flood is established
            with GcsClient(port, sysid=253) as other:
                other.wait_heartbeat(3.0)
                for index in range(5):
                    t0 = time.monotonic()
                    assert other.param_read(index=index, timeout_s=2.0).param_index == index
                    assert time.monotonic() - t0 < 0.5  # bound for one read under the flood
                    gcs.poll(0.1)
                t0 = time.monotonic()
                result = other.download_mission(timeout_s=5.0)
                download_s = time.monotonic() - t0
                assert result.result == mavlink.MAV_MISSION_ACCEPTED and result.plan == plan
                assert download_s < 2.0, download_s  # 5 items, request by request
            gcs.poll(1.0)
        finally:
            stop.set()
            flooder.join(2.0)
        assert sent[0] >= 200  # the flood ran throughout (~100/s)
        texts = [t for _, t in gcs.texts[n_texts:]]
        assert not any("lost" in t.lower() or "Failsafe" in t for t in texts), texts
        assert watch.max_gap_s(time.monotonic()) < MAX_HEARTBEAT_GAP_S
        assert watch.modes == {GUIDED} and watch.armed == {True}
    assert ap.running
    assert "flood from" in (tmp / "autopilot.log").read_text()


def test_guided_goal_flood_is_coalesced(work):
    """100 distinct GUIDED goals a second for 4 s: planned at most every GoalPacing interval,
    the latest winning. Before, every goal was planned in its datagram's callback (~15 ms each
    on the toy map) and the lockstep simulation ran ~7x slower; now it keeps at least half its
    unflooded speed, and the vehicle flies to the last goal."""
    tmp, children = work
    ap, port = _start(tmp, children)
    rng = random.Random(11)
    bases_en_m = [(60.0, 25.0), (25.0, 40.0), (50.0, 10.0)]  # water at 20 m on the toy map
    last_en_m = (40.0, 30.0)
    flood_s, goals_per_s = 4.0, 100.0
    with GcsClient(port) as gcs, GcsClient(port, sysid=252) as steer:
        gcs.wait_heartbeat(5.0)
        _arm(gcs)
        assert gcs.set_mode(GUIDED).result == mavlink.MAV_RESULT_ACCEPTED
        gcs.goal_local_ned(25.0, 60.0)
        gcs.wait_text("Goal accepted", 3.0)
        watch = LinkWatch(gcs)
        gcs.poll(3.0)
        unflooded = watch.sim_rate()
        watch.reset()
        t0 = time.monotonic()
        n = 0
        while (now := time.monotonic()) < t0 + flood_s:
            if now >= t0 + n / goals_per_s:
                east, north = bases_en_m[(n // 10) % len(bases_en_m)]
                steer.goal_local_ned(north + rng.uniform(-3, 3), east + rng.uniform(-3, 3))
                n += 1
            gcs.poll(0.002)
        steer.goal_local_ned(last_en_m[1], last_en_m[0])
        flooded = watch.sim_rate()
        assert n >= 0.9 * flood_s * goals_per_s
        assert flooded > 0.5 * unflooded, (flooded, unflooded)
        print(f"goal flood: {n} goals, simulation {flooded:.2f} s/s against {unflooded:.2f} s/s unflooded")
        assert watch.max_gap_s() < MAX_HEARTBEAT_GAP_S and watch.modes == {GUIDED}
        # The vehicle ends up flying the last goal: its estimate comes within 3 m of it.
        deadline = time.monotonic() + 30.0
        while True:
            pos = gcs.wait_for("LOCAL_POSITION_NED", 2.0)
            if math.hypot(pos.y - last_en_m[0], pos.x - last_en_m[1]) < 3.0:
                break
            assert time.monotonic() < deadline, (pos.x, pos.y)
    assert ap.running
    plans = sum(" route " in line and "goal (" in line for line in (tmp / "autopilot.log").read_text().splitlines())
    # One plan per interval (0.2 s) at most, plus the first goal and the last: ~22, not ~400.
    assert plans <= flood_s / 0.2 + 4, plans


def test_full_peer_table_never_locks_out_a_new_station(work):
    tmp, children = work
    ap, port = _start(tmp, children)
    sockets = []
    try:
        # Garbage from eight ports takes no slot.
        for _ in range(8):
            s = _raw_socket()
            sockets.append(s)
            s.sendto(b"\xfd\x09garbage" * 4, ("127.0.0.1", port))
        with GcsClient(port) as first:
            first.wait_heartbeat(5.0)
            # Seven ports with one heartbeat each (as a station heartbeating every 5 s): with the
            # first station the 8-peer table is full.
            packer = mavlink.MAVLink(None, srcSystem=250, srcComponent=190)
            hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                   mavlink.MAV_STATE_ACTIVE, 3)
            for _ in range(7):
                s = _raw_socket()
                sockets.append(s)
                s.sendto(hb.pack(packer), ("127.0.0.1", port))
            time.sleep(0.2)
            first.heartbeat()  # heard last: not the one evicted
            time.sleep(0.05)
            with GcsClient(port) as new:
                t0 = time.monotonic()
                new.wait_heartbeat(2.0)
                assert time.monotonic() - t0 < 2.0
            first.wait_heartbeat(2.0)  # the active station kept its slot
    finally:
        for s in sockets:
            s.close()
    assert ap.running
    assert "peer table full" in (tmp / "autopilot.log").read_text()
