"""The simulator's peer lock and session start in memory (issue 11, finding 3): the lock's state
machine on a fake clock, the session-start codec, ``lauv-sim``'s UDP handler on a fake transport,
the autopilot's side (``SimSession``) against it, and the ``--autopilot`` option. The real
processes are in ``test_sim_process.py``."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.service.sim_link import FrameKind, SimSession
from mission.builtin_maps import TOY_START_EN_M
from mission.maps import load_map
from mission.vehicle_interface import ActuatorCommand
from mission import hil_codec
from sim_vehicle.__main__ import parse_config
from sim_vehicle.dynamics import LauvState
from sim_vehicle.lockstep import FrameSimulator, LockstepMachine, SimConfig
from sim_vehicle.peer_lock import Admission, LockState, PeerLock, PeerLockParams, Screen, peer_key
from sim_vehicle.server import Mode, ServerConfig, SimProtocol

A = ("127.0.0.1", 40001)  # the autopilot
B = ("127.0.0.1", 40002)  # another local socket
DT_USEC = 100_000
CRUISE = ActuatorCommand(thrust_n=8.0, yaw_torque_n_m=0.0, depth_cmd_m=5.0)
ZERO = ActuatorCommand(thrust_n=0.0, yaw_torque_n_m=0.0, depth_cmd_m=0.0)


# --- the lock ------------------------------------------------------------------------------------
def test_first_sender_locks_and_others_are_foreign():
    lock = PeerLock(PeerLockParams(takeover_after_s=2.0))
    assert lock.state is LockState.OPEN and lock.peer is None
    assert lock.screen(B, 0.0) is Screen.CANDIDATE  # nobody served yet: worth parsing
    assert lock.admit(A, 0.0, session_start=False) is Admission.LOCKED
    assert lock.state is LockState.LOCKED and lock.peer == A
    assert lock.screen(A, 0.1) is Screen.PEER and lock.admit(A, 0.1, session_start=False) is Admission.PEER
    assert lock.screen(B, 0.2) is Screen.FOREIGN
    assert lock.admit(B, 0.2, session_start=True) is Admission.FOREIGN  # a live peer is never taken over
    assert lock.peer == A


def test_takeover_needs_both_silence_and_a_session_start():
    lock = PeerLock(PeerLockParams(takeover_after_s=2.0))
    lock.admit(A, 10.0, session_start=False)
    assert lock.screen(A, 11.0) is Screen.PEER  # any datagram from the peer keeps it alive
    assert lock.screen(B, 12.9) is Screen.FOREIGN  # 1.9 s of silence: still live
    assert lock.screen(B, 13.0) is Screen.CANDIDATE  # 2 s: a takeover is possible now...
    assert lock.admit(B, 13.0, session_start=False) is Admission.FOREIGN  # ...but not by a plain command
    assert lock.admit(B, 13.0, session_start=True) is Admission.TAKEN_OVER
    assert lock.peer == B and lock.screen(A, 13.1) is Screen.FOREIGN  # the old address is foreign now


def test_a_pinned_peer_is_never_taken_over():
    lock = PeerLock(PeerLockParams(pinned=("localhost", 40001)))
    assert lock.state is LockState.PINNED and lock.peer == A  # localhost normalised
    assert lock.screen(B, 0.0) is Screen.FOREIGN  # not even before the autopilot spoke
    assert lock.admit(B, 1e6, session_start=True) is Admission.FOREIGN  # silence does not matter
    assert lock.admit(A, 1e6, session_start=False) is Admission.PEER


def test_peer_keys_compare_addresses_not_spellings():
    assert peer_key(("::ffff:127.0.0.1", 5, 0, 0)) == ("127.0.0.1", 5)  # a dual-stack socket's IPv4 sender
    assert peer_key(("0:0:0:0:0:0:0:1", 5, 0, 0)) == ("::1", 5)
    assert peer_key(("127.0.0.1", 5)) != peer_key(("127.0.0.1", 6))  # the port is part of the identity
    for bad in (dict(pinned=("127.0.0.1", 0)), dict(pinned=("127.0.0.1", 70000)), dict(takeover_after_s=0.0),
                dict(takeover_after_s=math.inf)):
        with pytest.raises(ValueError):
            PeerLockParams(**bad)
    with pytest.raises(ValueError, match="loopback"):
        ServerConfig(peer_lock=PeerLockParams(pinned=("10.0.0.1", 5)))
    assert ServerConfig(peer_lock=PeerLockParams(pinned=("10.0.0.1", 5)), allow_remote=True)


# --- the codec -------------------------------------------------------------------------------------
def test_session_start_and_ack_round_trip():
    mav = hil_codec.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = hil_codec.new_parser()
    (msg,) = hil_codec.parse_datagram(
        parser, hil_codec.encode_actuator_command(CRUISE, 1, 0, True, mav=mav, session_start=2**24)).messages
    assert hil_codec.decode_session_start(msg) == 2**24  # exact in the float32 control
    assert msg.flags == hil_codec.LOCKSTEP_FLAG | hil_codec.SESSION_START_FLAG
    cmd, counter, lockstep = hil_codec.decode_actuator_command(msg)  # the command is untouched by it
    assert (counter, lockstep) == (1, True) and cmd.thrust_n == pytest.approx(8.0)
    (plain,) = hil_codec.parse_datagram(parser, hil_codec.encode_actuator_command(CRUISE, 1, 0, True, mav=mav)).messages
    assert hil_codec.decode_session_start(plain) is None
    (ack,) = hil_codec.parse_datagram(
        parser, hil_codec.encode_session_ack(5, mav=mav, target_system=1, target_component=1)).messages
    assert (ack.command, ack.result_param2) == (mavlink.MAV_CMD_USER_1, 5)
    assert hil_codec.decode_session_ack(ack) == (5, mavlink.MAV_RESULT_ACCEPTED)
    assert hil_codec.decode_session_start(ack) is None and hil_codec.decode_session_ack(msg) is None
    controls = [0.0] * 16
    controls[14], controls[15] = 1.5, 1.0
    bad = mavlink.MAVLink_hil_actuator_controls_message(0, controls, 0, hil_codec.SESSION_START_FLAG)
    with pytest.raises(hil_codec.CodecError):
        hil_codec.decode_session_start(bad)
    for session_id in (0, 2**24 + 1, True):
        with pytest.raises(ValueError):
            hil_codec.encode_actuator_command(CRUISE, 1, 0, True, mav=mav, session_start=session_id)


# --- lauv-sim's handler on a fake transport ------------------------------------------------------------
class FakeTransport:
    def __init__(self) -> None:
        self.sent: list[tuple[bytes, tuple]] = []

    def sendto(self, data: bytes, addr: tuple) -> None:
        self.sent.append((data, addr))

    def is_closing(self) -> bool:
        return False


class Clock:
    def __init__(self) -> None:
        self.now_s = 0.0

    def __call__(self) -> float:
        return self.now_s


def make_server(mode: Mode = Mode.LOCKSTEP, **lock) -> tuple[SimProtocol, FakeTransport, Clock]:
    start = LauvState(east_m=TOY_START_EN_M[0], north_m=TOY_START_EN_M[1], theta_rad=0.0, u_m_s=0.0, v_m_s=0.0,
                      r_rad_s=0.0, depth_m=0.0)
    machine = LockstepMachine(FrameSimulator(SimConfig(bathymetry=load_map("toy"), initial_state=start, seed=1)))
    speedup = 1.0 if mode is Mode.REALTIME else 0.0
    config = ServerConfig(mode=mode, speedup=speedup, peer_lock=PeerLockParams(**lock), log_interval_s=60.0)
    clock = Clock()
    protocol = SimProtocol(machine, config, sysid=1, clock_s=clock)
    transport = FakeTransport()
    protocol.connection_made(transport)
    return protocol, transport, clock


def messages(datagram: bytes) -> list:
    parsed = hil_codec.parse_datagram(hil_codec.new_parser(), datagram)
    assert parsed.errors == []
    return parsed.messages


def command(mav, counter: int, cmd: ActuatorCommand = CRUISE, session_start: int | None = None) -> bytes:
    return hil_codec.encode_actuator_command(cmd, counter, 0, True, mav=mav, session_start=session_start)


def test_foreign_datagrams_never_reach_the_simulation(caplog):
    server, transport, clock = make_server()
    mav_a, mav_b = (hil_codec.MAVLink(None, srcSystem=1, srcComponent=1) for _ in range(2))
    for c in range(1, 4):
        server.datagram_received(command(mav_a, c), A)
    assert [a for _, a in transport.sent] == [A] * 3 and server.peer == A
    caplog.set_level("WARNING", logger="sim_vehicle.server")
    for k in range(500):  # a flood of every kind from another port
        data = [command(mav_b, 1), command(mav_b, 4), command(mav_b, 1, session_start=9), b"junk"][k % 4]
        server.datagram_received(data, B)
    assert len(transport.sent) == 3  # no answer to B
    assert server.foreign_datagrams == 500 and server.sessions_started == 0
    machine = server._machine
    assert machine.time_usec == 3 * DT_USEC and machine.last_counter == 3  # no reset, no step
    assert sum("ignoring a datagram from 127.0.0.1:40002" in r.getMessage() for r in caplog.records) == 1
    server.datagram_received(command(mav_a, 4), A)
    assert messages(transport.sent[-1][0])[-1].time_usec == 4 * DT_USEC


def test_session_start_in_memory_and_the_takeover_after_silence():
    server, transport, clock = make_server(takeover_after_s=2.0)
    mav_a, mav_b = (hil_codec.MAVLink(None, srcSystem=1, srcComponent=1) for _ in range(2))
    for c in range(1, 11):
        clock.now_s += 0.01
        server.datagram_received(command(mav_a, c), A)
    # B restarts "on a new port" while A is live: ignored, however often it asks.
    hello = command(mav_b, 1, ZERO, session_start=31)
    clock.now_s += 1.9
    server.datagram_received(hello, B)
    assert len(transport.sent) == 10
    clock.now_s += 0.1  # A silent for 2 s
    server.datagram_received(command(mav_b, 2), B)  # a plain command does not take over
    assert len(transport.sent) == 10
    server.datagram_received(hello, B)
    reply, addr = transport.sent[-1]
    msgs = messages(reply)
    assert addr == B and hil_codec.decode_session_ack(msgs[0]) == (31, mavlink.MAV_RESULT_ACCEPTED)
    assert msgs[-1].time_usec == DT_USEC and server.peer == B and server.sessions_started == 1
    server.datagram_received(command(mav_a, 11), A)  # the old autopilot is foreign now
    assert transport.sent[-1][1] == B
    # A late copy of the start once the session moved on: acknowledged again with the current
    # frame, no reset. A counter-0 start is answered with the t = 0 frame.
    server.datagram_received(command(mav_b, 2), B)
    server.datagram_received(hello, B)
    msgs = messages(transport.sent[-1][0])
    assert hil_codec.decode_session_ack(msgs[0])[0] == 31 and msgs[-1].time_usec == 2 * DT_USEC
    server.datagram_received(command(mav_b, 0, ZERO, session_start=32), B)
    msgs = messages(transport.sent[-1][0])
    assert hil_codec.decode_session_ack(msgs[0])[0] == 32 and msgs[-1].time_usec == 0  # reset: t = 0


def test_the_autopilot_session_against_the_simulator_handler():
    """autopilot.service.sim_link's side: the session start rides in every command until the
    simulator acknowledged it, inside the command's one packet (a .tlog record is one packet)."""
    server, transport, clock = make_server()
    session = SimSession(sysid=1, lockstep=True, session_id=12345)
    first = session.command(ZERO, time_usec=0)
    msgs = messages(first)
    assert [m.get_type() for m in msgs] == ["HIL_ACTUATOR_CONTROLS"] and len(first) == len(msgs[0].get_msgbuf())
    assert hil_codec.decode_session_start(msgs[0]) == 12345
    assert session.retransmission() == first  # the same bytes, the same session
    server.datagram_received(first, A)
    server.datagram_received(first, A)  # the resend: no second reset
    assert transport.sent[0][0] == transport.sent[1][0]
    rx = session.receive(transport.sent[-1][0])
    assert rx.kind is FrameKind.NEW and rx.time_usec == DT_USEC and session.session_acknowledged
    second = session.command(CRUISE, time_usec=rx.time_usec)
    assert hil_codec.decode_session_start(messages(second)[0]) is None  # acknowledged: plain again
    server.datagram_received(second, A)
    assert session.receive(transport.sent[-1][0]).time_usec == 2 * DT_USEC
    # An autopilot restarted on the same address (a new session id) resets the world.
    restarted = SimSession(sysid=1, lockstep=True, session_id=54321)
    server.datagram_received(restarted.command(ZERO, time_usec=0), A)
    rx = restarted.receive(transport.sent[-1][0])
    assert rx.kind is FrameKind.NEW and rx.time_usec == DT_USEC and restarted.session_acknowledged
    # Another session's acknowledgement does not count.
    other = SimSession(sysid=1, lockstep=True, session_id=7)
    other.receive(transport.sent[-1][0])
    assert not other.session_acknowledged
    assert 1 <= SimSession(sysid=1, lockstep=True).session_id <= hil_codec.SESSION_ID_MAX


def test_realtime_frames_go_to_the_served_peer_and_the_ack_leads_the_next_frame():
    server, transport, clock = make_server(Mode.REALTIME)
    mav_a, mav_b = (hil_codec.MAVLink(None, srcSystem=1, srcComponent=1) for _ in range(2))
    server.datagram_received(command(mav_a, 1, session_start=3), A)
    server.datagram_received(command(mav_b, 5), B)  # used to redirect every frame to B
    assert transport.sent == [] and server.peer == A  # free-running: frames come from the timer
    frame = server._machine.tick()  # what run_realtime does once per period
    server._send(server._pending_ack + frame, server.peer)
    assert transport.sent[-1][1] == A
    assert hil_codec.decode_session_ack(messages(transport.sent[-1][0])[0]) == (3, mavlink.MAV_RESULT_ACCEPTED)


# --- the options ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--autopilot", "8.8.8.8:14600"], "loopback"),
        (["--autopilot", "127.0.0.1"], "HOST:PORT"),
        (["--autopilot", "127.0.0.1:0"], "1..65535"),
        (["--autopilot", "example.com:14600"], "IP address"),
        (["--autopilot", "[::1]:14600"], "IPv6"),  # cannot reach the default IPv4 socket
        (["--autopilot", "127.0.0.1:14600", "--takeover-after-s", "1"], "never taken over"),
        (["--takeover-after-s", "0"], "--takeover-after-s"),
    ],
)
def test_invalid_autopilot_options_exit_2(args, needle, capsys):
    with pytest.raises(SystemExit) as exc:
        parse_config(args)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert needle in err and ("--autopilot" in err or "--takeover-after-s" in err)


def test_autopilot_option_forms():
    assert parse_config(["--autopilot", "127.0.0.1:14600"]).server.peer_lock.pinned == ("127.0.0.1", 14600)
    assert parse_config(["--autopilot", "udp://localhost:14600"]).server.peer_lock.pinned == ("127.0.0.1", 14600)
    six = parse_config(["--listen", "udp://[::1]:0", "--autopilot", "[::1]:14600"])
    assert six.server.peer_lock.pinned == ("::1", 14600)
    remote = parse_config(["--listen", "udp://0.0.0.0:0", "--allow-remote", "--autopilot", "10.1.2.3:14600"])
    assert remote.server.peer_lock.pinned == ("10.1.2.3", 14600)
    default = parse_config([]).server.peer_lock
    assert default.pinned is None and default.takeover_after_s == 2.0
    assert parse_config(["--takeover-after-s", "0.5"]).server.peer_lock.takeover_after_s == 0.5
