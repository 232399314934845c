"""``lauv-sim`` as a real process: READY handshake, lockstep over UDP, robustness, options, the peer
lock and the session start (issue 11: one datagram from another socket used to reset the world).

Each simulator runs as ``python -m sim_vehicle`` in its own process group; readiness is the READY
line on stdout (never a sleep); the client socket is bound to 127.0.0.1:0; every process group
is killed in the fixture's finalizer. Every sending loop is bounded in count and wall time.
"""

from __future__ import annotations

import math
import os
import re
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from mission.builtin_maps import TOY_START_EN_M
from mission.maps import load_map
from mission.vehicle_interface import ActuatorCommand
from mission import hil_codec
from sim_vehicle.__main__ import parse_config
from sim_vehicle.dynamics import LauvParams

PROJECT_ROOT = Path(__file__).resolve().parents[1]
READY_RE = re.compile(r"^LAUV-SIM READY udp://127\.0\.0\.1:(\d+) sysid=(\d+) map=(\S+)$")
READY_TIMEOUT_S = 30.0  # a cold start imports numpy, pyproj and the MAVLink dialect
REPLY_TIMEOUT_S = 3.0
DT_USEC = 100_000


class Sim:
    """One lauv-sim process and a client socket talking to it."""

    def __init__(self, args: list[str], stderr_path: Path, sock: socket.socket | None = None) -> None:
        self.stderr_path = stderr_path
        self._stderr = open(stderr_path, "wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sim_vehicle", *args],
            cwd=PROJECT_ROOT,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            stdin=subprocess.DEVNULL,
            start_new_session=True,  # its own process group, killed as a whole
        )
        self.ready_line: str | None = None
        self.port: int | None = None
        self.sock: socket.socket | None = sock  # the autopilot's socket (bound to 127.0.0.1:0 if not given)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser = hil_codec.new_parser()

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> str:
        deadline = time.monotonic() + timeout_s
        buf = b""
        fd = self.proc.stdout.fileno()
        while b"\n" not in buf:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError(f"no READY line within {timeout_s} s; stderr: {self.stderr()}")
            readable, _, _ = select.select([fd], [], [], remaining)
            if readable:
                chunk = os.read(fd, 4096)
                if not chunk:
                    raise AssertionError(f"lauv-sim exited before READY ({self.proc.wait()}): {self.stderr()}")
                buf += chunk
        self.ready_line = buf.split(b"\n", 1)[0].decode()
        m = READY_RE.match(self.ready_line)
        assert m, f"unexpected READY line {self.ready_line!r}"
        self.port = int(m.group(1))
        if self.sock is None:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.bind(("127.0.0.1", 0))
        return self.ready_line

    def stderr(self) -> str:
        self._stderr.flush()
        return self.stderr_path.read_text(errors="replace")

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, ("127.0.0.1", self.port))

    def command(self, counter: int, thrust: float = 0.0, yaw: float = 0.0, depth: float = 0.0) -> None:
        cmd = ActuatorCommand(thrust_n=thrust, yaw_torque_n_m=yaw, depth_cmd_m=depth)
        self.send(hil_codec.encode_actuator_command(cmd, counter, 0, True, mav=self.mav))

    def recv(self, timeout_s: float = REPLY_TIMEOUT_S) -> bytes | None:
        self.sock.settimeout(timeout_s)
        try:
            data, addr = self.sock.recvfrom(65535)
        except TimeoutError:
            return None
        assert addr == ("127.0.0.1", self.port)
        return data

    def exchange(self, counter: int, **kw: float) -> bytes:
        self.command(counter, **kw)
        data = self.recv()
        assert data is not None, f"no reply to counter {counter}; stderr: {self.stderr()}"
        return data

    def messages(self, datagram: bytes) -> list:
        parsed = hil_codec.parse_datagram(self.parser, datagram)
        assert parsed.errors == []
        return parsed.messages

    def frame(self, datagram: bytes) -> hil_codec.SensorFrame:
        return hil_codec.decode_sensor_frame(self.messages(datagram), georef=load_map("toy"))

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int:
        self.proc.send_signal(sig)
        return self.proc.wait(timeout_s)

    def kill(self) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.proc.wait(10)
        if self.sock is not None:
            self.sock.close()
        self.proc.stdout.close()
        self._stderr.close()


@pytest.fixture
def launch(tmp_path):
    sims: list[Sim] = []

    def start(*args: str, ready: bool = True, sock: socket.socket | None = None) -> Sim:
        sim = Sim(list(args), tmp_path / f"sim{len(sims)}.stderr", sock)
        sims.append(sim)
        if ready:
            sim.wait_ready()
        return sim

    yield start
    for sim in sims:
        sim.kill()


def test_ready_line_lockstep_frames_and_retransmission(launch):
    sim = launch("--seed", "1")
    assert sim.port > 0 and sim.ready_line.endswith("sysid=1 map=toy")
    times = []
    for counter in range(1, 101):
        msgs = sim.messages(sim.exchange(counter, thrust=6.0))
        assert msgs[-1].get_type() == "HIL_SENSOR"
        times.append(msgs[-1].time_usec)
    assert times == [n * DT_USEC for n in range(1, 101)]
    # A repeated counter is a retransmission: the same datagram, byte for byte, no step.
    last = sim.exchange(101, thrust=6.0)
    assert sim.exchange(101, thrust=6.0) == last
    assert sim.messages(sim.exchange(102, thrust=6.0))[-1].time_usec == 102 * DT_USEC
    assert sim.stop(signal.SIGTERM) == 0


def test_starts_at_the_surface_with_gps_then_dives(launch):
    sim = launch()
    toy = load_map("toy")
    lat, lon = (float(x) for x in toy.to_geodetic(*TOY_START_EN_M))
    first = sim.frame(sim.exchange(1))
    assert first.sample.gps is not None
    # 1.5 m GPS sigma per axis: 8 m is over 5 sigma.
    east, north = (float(x) for x in toy.to_local(first.sample.gps.lat_deg, first.sample.gps.lon_deg))
    assert math.hypot(east - TOY_START_EN_M[0], north - TOY_START_EN_M[1]) < 8.0
    assert first.truth.lat_deg == pytest.approx(lat, abs=1e-6) and first.truth.lon_deg == pytest.approx(lon, abs=1e-6)
    assert first.truth.east_m == pytest.approx(TOY_START_EN_M[0], abs=0.05)
    assert first.mag_theta_rad == pytest.approx(0.0, abs=0.1)  # heading 90 deg from north = east
    frames = [sim.frame(sim.exchange(c, depth=20.0)) for c in range(2, 102)]  # controls[2] = 0.2
    has_gps = [f.sample.gps is not None for f in frames]
    dived_at = has_gps.index(False)
    assert dived_at < 30 and not any(has_gps[dived_at:])  # GPS gone once under 0.5 m, stays gone
    assert [m.get_type() for m in sim.messages(sim.exchange(102, depth=20.0))] == [
        "HIL_STATE_QUATERNION", "DISTANCE_SENSOR", "HIL_SENSOR",
    ]
    last = frames[-1]
    assert 3.0 < last.truth.depth_m < 20.0
    assert last.sample.depth_m == pytest.approx(last.truth.depth_m, abs=0.1)  # pressure depth, 0.02 m noise
    assert last.sample.sonar_range_m == pytest.approx(30.0 - last.truth.depth_m, abs=1.0)
    assert sim.stop(signal.SIGINT) == 0


def test_full_thrust_straight_reaches_the_steady_speed(launch):
    sim = launch("--start-depth", "10")
    for counter in range(1, 301):  # 30 s of simulation, about 15 surge time constants
        frame = sim.frame(sim.exchange(counter, thrust=10.0, depth=10.0))
    target = LauvParams().steady_surge_speed_m_s()
    assert target == pytest.approx(1.6, abs=0.01)
    assert frame.truth.water_speed_m_s == pytest.approx(target, abs=0.02)
    assert frame.truth.u_m_s == pytest.approx(target, abs=0.02)
    assert frame.truth.east_m > TOY_START_EN_M[0] + 35.0  # went east
    assert frame.truth.north_m == pytest.approx(TOY_START_EN_M[1], abs=1.0)


def test_same_seed_gives_byte_identical_frames(launch):
    # Started together so the three cold starts overlap.
    sims = [launch("--seed", seed, ready=False) for seed in ("7", "7", "8")]
    for sim in sims:
        sim.wait_ready()
    runs = []
    for sim in sims:
        runs.append([sim.exchange(c, thrust=10.0, yaw=math.sin(0.2 * c), depth=5.0) for c in range(1, 51)])
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]


def test_bad_input_is_ignored_and_the_next_good_frame_answered(launch):
    sim = launch()
    first = sim.exchange(1, thrust=5.0)
    good = hil_codec.encode_actuator_command(
        ActuatorCommand(thrust_n=5.0, yaw_torque_n_m=0.0, depth_cmd_m=0.0), 2, 0, True, mav=sim.mav
    )
    heartbeat = mavlink.MAVLink_heartbeat_message(12, 0, 0, 0, 0, 3).pack(sim.mav)
    unknown_id = bytearray(heartbeat)
    unknown_id[7:10] = (0xABCDE).to_bytes(3, "little")  # a message id no dialect defines
    wrong_target = mavlink.MAVLink_command_long_message(7, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(sim.mav)
    rng_bytes = bytes((37 * k + 11) % 256 for k in range(300))
    for junk in (rng_bytes, b"\xfd", good[:20], good[:-1], heartbeat, bytes(unknown_id), wrong_target, b""):
        sim.send(junk)
    # NaN in a used control: refused and treated as a retransmission of the last reply.
    nan_msg = mavlink.MAVLink_hil_actuator_controls_message(0, [math.nan] + [0.0] * 14 + [2.0], 0, 1)
    sim.send(nan_msg.pack(sim.mav))
    assert sim.recv() == first
    reply = sim.exchange(2, thrust=5.0)
    assert sim.messages(reply)[-1].time_usec == 2 * DT_USEC
    assert sim.recv(timeout_s=0.2) is None  # the junk produced no replies of its own
    assert sim.proc.poll() is None
    log = sim.stderr()
    assert "malformed" in log and "refusing HIL_ACTUATOR_CONTROLS" in log


def test_realtime_mode_sends_frames_on_its_own(launch):
    sim = launch("--realtime", "--dt", "0.02")  # 50 Hz
    sim.command(1, thrust=5.0)  # tells the simulator where the autopilot is
    first = sim.recv()
    assert first is not None
    times = [sim.messages(first)[-1].time_usec]
    t_end = time.monotonic() + 1.0
    while time.monotonic() < t_end and len(times) < 500:
        data = sim.recv(timeout_s=max(0.01, t_end - time.monotonic()))
        if data is not None:
            times.append(sim.messages(data)[-1].time_usec)
    # A behaviour check, not a speed target: about 50 frames in 1 s, generous for a loaded box.
    assert 25 <= len(times) <= 70
    assert all(b - a == 20_000 for a, b in zip(times, times[1:]))


def test_remote_listen_address_is_refused_before_binding(launch):
    sim = launch("--listen", "udp://8.8.8.8:0", ready=False)
    assert sim.proc.wait(30) == 2
    assert sim.proc.stdout.read() == b""
    err = sim.stderr()
    assert "--listen" in err and "loopback" in err and "8.8.8.8" in err


def test_invalid_option_in_a_real_process_exits_2(launch):
    sim = launch("--dt", "-1", ready=False)
    assert sim.proc.wait(30) == 2 and "--dt" in sim.stderr()
    sim = launch("--map", "no-such-map", ready=False)
    assert sim.proc.wait(30) == 2 and "--map" in sim.stderr()


@pytest.mark.parametrize(
    ("args", "option"),
    [
        (["--dt", "0"], "--dt"),
        (["--dt", "0.0000001"], "--dt"),  # not a whole number of microseconds
        (["--dt", "nan"], "--dt"),
        (["--sysid", "0"], "--sysid"),
        (["--sysid", "256"], "--sysid"),
        (["--seed", "-1"], "--seed"),
        (["--speedup", "-1"], "--speedup"),
        (["--realtime", "--speedup", "0"], "--speedup"),
        (["--lockstep", "--realtime"], "--realtime"),
        (["--sonar-dropout", "1.5"], "--sonar-dropout"),
        (["--sonar-max-range", "0.1"], "--sonar-max-range"),
        (["--start-depth", "-1"], "--start-depth"),
        (["--start-depth", "150"], "--start-depth"),
        (["--start-east", "3"], "--start-east"),
        (["--current-east", "inf"], "--current-east"),
        (["--imu-gyro-bias", "x"], "--imu-gyro-bias"),
        (["--listen", "tcp://127.0.0.1:5"], "--listen"),
        (["--listen", "udp://127.0.0.1:70000"], "--listen"),
        (["--listen", "udp://example.com:0"], "--listen"),
        (["--log-level", "loud"], "--log-level"),
    ],
)
def test_invalid_option_values_exit_2_naming_the_option(args, option, capsys):
    with pytest.raises(SystemExit) as exc:
        parse_config(args)
    assert exc.value.code == 2
    assert option in capsys.readouterr().err


def test_defaults_and_remote_opt_in():
    cfg = parse_config([])
    assert (cfg.map_spec, cfg.dt_usec, cfg.seed, cfg.sysid, cfg.start_depth_m) == ("toy", 100_000, 0, 1, 0.0)
    assert (cfg.server.host, cfg.server.port, cfg.server.speedup, cfg.server.mode.value) == ("127.0.0.1", 0, 0.0, "lockstep")
    assert cfg.start_heading_deg == 90.0 and cfg.include_truth
    assert parse_config(["--realtime"]).server.speedup == 1.0
    assert parse_config(["--listen", "udp://[::1]:0"]).server.host == "::1"
    assert parse_config(["--listen", "udp://0.0.0.0:14560", "--allow-remote"]).server.port == 14560


def test_world_error_changes_the_sonar_only(launch):
    # Same seed, one simulator on the map itself and one on the map plus a 0.5 m error field: the
    # field is drawn from its own child of the seed, so the sensor noise is the same and only the
    # sonar (which measures the world) differs.
    plain, perturbed = (launch("--seed", "3", "--start-depth", "5", *extra, ready=False)
                        for extra in ((), ("--world-error-m", "0.5")))
    for sim in (plain, perturbed):
        sim.wait_ready()
    assert perturbed.ready_line.endswith("map=toy")  # the autopilot's map is still the one named
    frames = [[sim.frame(sim.exchange(c, thrust=8.0, depth=5.0)) for c in range(1, 41)] for sim in (plain, perturbed)]
    sonar_diff = []
    for a, b in zip(*frames):
        assert (a.sample.accel_u_m_s2, a.sample.gyro_r_rad_s, a.sample.depth_m) == (
            b.sample.accel_u_m_s2, b.sample.gyro_r_rad_s, b.sample.depth_m)
        assert (a.truth.lat_deg, a.truth.lon_deg) == (b.truth.lat_deg, b.truth.lon_deg)
        sonar_diff.append(b.sample.sonar_range_m - a.sample.sonar_range_m)
    assert max(abs(d) for d in sonar_diff) > 0.1  # 0.5 m sigma: 40 samples along ~30 m of track
    log = perturbed.stderr()
    assert "world toy+world(0.5 m, 2 m)" in log and "differs from map toy by rms" in log
    assert "world: the map itself" in plain.stderr()


# --- the peer lock and the session start (issue 11, finding 3) ---------------------------------------
FOREIGN_WAIT_S = 0.5  # how long a foreign socket listens for the answer it must not get


def _client() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    return sock


def _silent(sock: socket.socket, timeout_s: float = FOREIGN_WAIT_S) -> bool:
    """True when nothing at all arrives on ``sock`` within ``timeout_s``."""
    sock.settimeout(timeout_s)
    try:
        sock.recvfrom(65535)
    except TimeoutError:
        return True
    return False


def _hello(mav: mavlink.MAVLink, session_id: int, counter: int = 1) -> bytes:
    """What a starting autopilot sends (autopilot.service.sim_link): its command with a session start."""
    cmd = ActuatorCommand(thrust_n=0.0, yaw_torque_n_m=0.0, depth_cmd_m=0.0)
    return hil_codec.encode_actuator_command(cmd, counter, 0, True, mav=mav, session_start=session_id)


def test_a_foreign_socket_cannot_reset_step_or_get_answers(launch):
    """The regression of the finding: one HIL_ACTUATOR_CONTROLS with counter 1 from any local
    socket restarted the simulation (and was answered). Now the simulator serves the address that
    spoke first; the other socket's datagrams, counter 1, the next counter, a session start and
    junk, change nothing: the served autopilot's frames are byte for byte those of an undisturbed
    simulator with the same seed."""
    attacked, reference = (launch("--seed", "9", ready=False) for _ in range(2))
    for sim in (attacked, reference):
        sim.wait_ready()

    def drive(sim: Sim, counters: range) -> list[bytes]:
        return [sim.exchange(c, thrust=8.0, yaw=math.sin(0.3 * c), depth=5.0) for c in counters]

    expected = drive(reference, range(1, 61))
    assert drive(attacked, range(1, 31)) == expected[:30]
    foreign = _client()
    try:
        fmav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)  # the autopilot's identity: only the address differs
        zero = ActuatorCommand(thrust_n=0.0, yaw_torque_n_m=0.0, depth_cmd_m=0.0)
        nan = mavlink.MAVLink_hil_actuator_controls_message(0, [math.nan] + [0.0] * 14 + [31.0], 0, 1).pack(fmav)
        attack = [
            hil_codec.encode_actuator_command(zero, 1, 0, True, mav=fmav),  # the finding: counter 1
            hil_codec.encode_actuator_command(zero, 31, 0, True, mav=fmav),  # the next counter: would step
            hil_codec.encode_actuator_command(zero, 0, 0, True, mav=fmav),  # would be answered with the t=0 frame
            _hello(fmav, 4242),  # a deliberate session start while the served autopilot is live
            nan,
            b"\xfd\x09garbage",
        ]
        n_sent = 0
        for k in range(200):  # bounded: 200 datagrams, about 12 kB, well inside the socket buffer
            foreign.sendto(attack[k % len(attack)], ("127.0.0.1", attacked.port))
            n_sent += 1
        assert _silent(foreign), "the simulator answered a foreign socket"
        foreign_port = foreign.getsockname()[1]
    finally:
        foreign.close()
    # Time, physics, noise streams and even the MAVLink sequence continue as if nothing happened.
    assert drive(attacked, range(31, 61)) == expected[30:]
    assert attacked.messages(expected[-1])[-1].time_usec == 60 * DT_USEC
    assert attacked.stop() == 0
    log = attacked.stderr()
    assert f"ignoring a datagram from 127.0.0.1:{foreign_port}" in log
    assert log.count("ignoring a datagram from") <= 2  # rate-limited: not one line per datagram
    assert f"{n_sent} datagram(s) from other addresses ignored" in log  # but every one counted
    assert "reset" not in log


def test_autopilot_option_pins_the_peer(launch):
    autopilot = _client()
    sim = launch("--autopilot", f"127.0.0.1:{autopilot.getsockname()[1]}", sock=autopilot)
    foreign = _client()
    try:
        # The foreign socket speaks first: an unpinned simulator would have locked to it.
        foreign.sendto(_hello(mavlink.MAVLink(None, srcSystem=1, srcComponent=1), 99), ("127.0.0.1", sim.port))
        assert _silent(foreign)
    finally:
        foreign.close()
    times = [sim.messages(sim.exchange(c, thrust=5.0))[-1].time_usec for c in range(1, 6)]
    assert times == [n * DT_USEC for n in range(1, 6)]  # the foreign start neither reset nor stepped
    log = sim.stderr()
    assert "(pinned)" in log and "ignoring a datagram from 127.0.0.1:" in log


def test_the_session_start_is_the_one_reset_and_is_acknowledged(launch):
    sim = launch("--seed", "2")
    run1 = [sim.frame(sim.exchange(c, thrust=8.0, depth=5.0)) for c in range(1, 21)]
    # A lower counter alone is stale from the served autopilot too: no reply, no reset.
    sim.command(1, thrust=8.0, depth=5.0)
    assert sim.recv(timeout_s=0.3) is None
    assert sim.messages(sim.exchange(21, thrust=8.0, depth=5.0))[-1].time_usec == 21 * DT_USEC
    # The documented step: the session start acts before its command (counter 1).
    cmd = ActuatorCommand(thrust_n=8.0, yaw_torque_n_m=0.0, depth_cmd_m=5.0)
    start = hil_codec.encode_actuator_command(cmd, 1, 0, True, mav=sim.mav, session_start=77)
    sim.send(start)
    reply = sim.recv()
    assert reply is not None, sim.stderr()
    msgs = sim.messages(reply)
    ack = msgs[0]
    assert ack.get_type() == "COMMAND_ACK" and hil_codec.decode_session_ack(ack) == (77, mavlink.MAV_RESULT_ACCEPTED)
    assert (ack.target_system, ack.target_component) == (1, 1)  # addressed to the sender
    assert msgs[-1].get_type() == "HIL_SENSOR" and msgs[-1].time_usec == DT_USEC  # reset, then one step
    # The request resent (its reply was lost): the same reply, byte for byte; no second reset.
    sim.send(start)
    assert sim.recv() == reply
    run2 = [sim.frame(reply)] + [sim.frame(sim.exchange(c, thrust=8.0, depth=5.0)) for c in range(2, 21)]
    assert [repr(f) for f in run2] == [repr(f) for f in run1]  # the seed's run again
    # A late copy once the session moved on: acknowledged again with the current frame, no reset.
    sim.send(start)
    late = sim.messages(sim.recv())
    assert late[0].get_type() == "COMMAND_ACK" and late[-1].time_usec == 20 * DT_USEC
    assert sim.messages(sim.exchange(21, thrust=8.0, depth=5.0))[-1].time_usec == 21 * DT_USEC
    assert "session 77 started by 127.0.0.1:" in sim.stderr()


def test_a_restarted_autopilot_on_a_new_port_takes_over_only_after_silence(launch):
    takeover_s = 0.5
    sim = launch("--takeover-after-s", f"{takeover_s:g}")
    for c in range(1, 11):
        sim.exchange(c, thrust=8.0)
    old_last_s = time.monotonic()
    new = _client()  # the restarted autopilot: a new ephemeral port
    try:
        hello = _hello(mavlink.MAVLink(None, srcSystem=1, srcComponent=1), 1234)
        reply = None
        for _ in range(100):  # bounded: every 50 ms for at most 5 s, as the autopilot retransmits
            new.sendto(hello, ("127.0.0.1", sim.port))
            new.settimeout(0.05)
            try:
                reply, _ = new.recvfrom(65535)
                break
            except TimeoutError:
                pass
        took_s = time.monotonic() - old_last_s
        assert reply is not None, sim.stderr()
    finally:
        new.close()
    # Not while the old autopilot could still be alive; soon after it fell silent.
    assert takeover_s - 0.1 <= took_s < takeover_s + 3.0
    msgs = sim.messages(reply)
    assert hil_codec.decode_session_ack(msgs[0]) == (1234, mavlink.MAV_RESULT_ACCEPTED)
    assert msgs[-1].time_usec == DT_USEC  # a new session: the world from t = 0
    # The old address is now the foreign one.
    sim.command(11, thrust=8.0)
    assert sim.recv(timeout_s=0.3) is None
    assert "takes over with a session start" in sim.stderr()
