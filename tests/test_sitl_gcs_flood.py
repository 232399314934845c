"""Issue 11, findings 1 and 4, against the real processes: a ground station flooding packed
PARAM_REQUEST_LISTs neither stalls the autopilot into a false failsafe nor starves another
station, and a full peer table never locks a new ground station out."""

from __future__ import annotations

import socket
import time

from pymavlink.dialects.v20 import common as mavlink

from test_sitl_failsafe import _arm, work  # noqa: F401  (work is a fixture)

from sim_vehicle import hil_codec
from sitl.gcs_client import GcsClient
from sitl.processes import start_autopilot, start_sim

GUIDED = 4
MAX_UDP_PAYLOAD = 65507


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
        n_texts = len(gcs.texts)

        flooder = _raw_socket()
        packer = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)
        frame = mavlink.MAVLink_param_request_list_message(1, 1).pack(packer)
        datagram = frame * (MAX_UDP_PAYLOAD // len(frame))
        assert len(datagram) > 64000
        with flooder, GcsClient(port, sysid=253) as other:
            for _ in range(3):
                flooder.sendto(datagram, ("127.0.0.1", port))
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
        hb = gcs.wait_heartbeat(2.0)
        assert hb.custom_mode == GUIDED
    assert ap.running
    log_text = (tmp / "autopilot.log").read_text()
    assert "flood from" in log_text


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
