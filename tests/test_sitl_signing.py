"""MAVLink 2 signing against the real processes (lauv-sim + lauv-autopilot, OS-chosen loopback
ports): unsigned, wrongly signed and replayed commands refused and counted, signed ones obeyed;
replay across a restart; the timestamp persisted; SETUP_SIGNING only on a secure link;
lauv-mission and MAVProxy with the key."""

from __future__ import annotations

import json
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from mission.mission_files import read_mission_file
from mission.signing import (
    SigningState,
    frame_is_signed,
    frame_signature_fields,
    key_from_passphrase,
    timestamp_at,
    write_key_file,
)
from sitl.gcs_client import GcsClient, GcsTimeout
from sitl.processes import start_autopilot, start_sim
from test_mission_sitl import EXAMPLE_PLAN, EXAMPLE_WPL, ROOT, lauv_mission, vehicles  # noqa: F401 (fixture)
from test_sitl_failsafe import work  # noqa: F401 (fixture)

GUIDED, MANUAL, SURFACE = 4, 19, 9
PASSPHRASE = "lauv-signing-test"
N_EACH = 10  # frames of each kind an attacker sends per command


def _key_file(directory: Path, name: str = "key", passphrase: str = PASSPHRASE) -> tuple[Path, bytes]:
    path = directory / name
    return path, write_key_file(path, passphrase=passphrase)


def _start(tmp: Path, children: list, *extra: str, state: str = "state", sim=None):
    if sim is None:
        sim, sim_ready = start_sim(["--seed", "3"], log_path=tmp / "sim.log")
        children.append(sim)
        sim_url = sim_ready.url
    else:
        sim_url = sim
    n = len(children)
    ap, ready = start_autopilot(["--sim", sim_url, "--gcs", "udpin://127.0.0.1:0", "--state-dir", str(tmp / state),
                                 "--seed", "3", *extra], log_path=tmp / f"autopilot-{n}.log")
    children.append(ap)
    return ap, ready, sim_url


def _refused(gcs: GcsClient) -> tuple[int, int, int]:
    """SYS_STATUS errors_count1..3: the autopilot's unsigned / bad signature / replayed counts."""
    s = gcs.wait_for("SYS_STATUS", 3.0)
    return s.errors_count1, s.errors_count2, s.errors_count3


def _wait_refused(gcs: GcsClient, expected: tuple[int, int, int], timeout_s: float = 5.0) -> tuple[int, int, int]:
    deadline = time.monotonic() + timeout_s
    got = _refused(gcs)
    while got != expected and time.monotonic() < deadline:
        got = _refused(gcs)
    return got


def _packed(msg: mavlink.MAVLink_message, key: bytes | None) -> bytes:
    state = SigningState(key)
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    state.attach(mav)
    return msg.pack(mav)


def _heard(sock: socket.socket, duration_s: float) -> list[mavlink.MAVLink_message]:
    """Every message that arrives on ``sock`` within ``duration_s`` (parsed without a key)."""
    parser = mavlink.MAVLink(None)
    out = []
    deadline = time.monotonic() + duration_s
    while (remaining := deadline - time.monotonic()) > 0:
        sock.settimeout(remaining)
        try:
            data, _ = sock.recvfrom(65535)
        except socket.timeout:
            break
        out.extend(parser.parse_buffer(data) or [])
    return out


def test_unsigned_wrongly_signed_and_replayed_commands_are_all_refused_and_counted(work):
    tmp, children = work
    key_path, key = _key_file(tmp)
    _, ready, _ = _start(tmp, children, "--signing-key", str(key_path))
    port = ready.udpin_port()
    with GcsClient(port, signing_key=key) as gcs:
        hb = gcs.wait_heartbeat(5.0)
        assert frame_is_signed(hb) and hb.get_signed()  # checked against our key
        assert gcs.set_mode(GUIDED).result == mavlink.MAV_RESULT_ACCEPTED  # signed: obeyed
        assert gcs.upload_mission(read_mission_file(EXAMPLE_PLAN).plan).ok
        total = gcs.wait_for("MISSION_CURRENT", 3.0).total
        assert total > 0
        base = _refused(gcs)
        # A captured signed command (MANUAL), accepted once by the vehicle ...
        captured = _packed(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                                                 mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MANUAL,
                                                                 0, 0, 0, 0, 0), key)
        gcs.send_raw(captured)
        gcs.wait_heartbeat(3.0, predicate=lambda m: m.custom_mode == MANUAL)
        assert gcs.set_mode(GUIDED).result == mavlink.MAV_RESULT_ACCEPTED

        commands = [
            mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196,
                                                 0, 0, 0, 0, 0),  # forced: would arm if obeyed
            mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                                 mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, SURFACE, 0, 0, 0, 0, 0),
            mavlink.MAVLink_mission_clear_all_message(1, 1, mavlink.MAV_MISSION_TYPE_MISSION),
        ]
        other_key = key_from_passphrase("not-the-key")
        attackers = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
        try:
            for s in attackers:
                s.bind(("127.0.0.1", 0))
            for _ in range(N_EACH):
                for msg in commands:
                    attackers[0].sendto(_packed(msg, None), ("127.0.0.1", port))  # unsigned
                    attackers[0].sendto(_packed(msg, other_key), ("127.0.0.1", port))  # wrong key
                # The captured frame again, from the station's own port and from another one.
                gcs.send_raw(captured)
                attackers[1].sendto(captured, ("127.0.0.1", port))
            expected = (base[0] + 3 * N_EACH, base[1] + 3 * N_EACH, base[2] + 2 * N_EACH)
            assert _wait_refused(gcs, expected) == expected  # every one refused and counted, nothing else
            # Nothing was obeyed: still disarmed in GUIDED, the mission still there; no ACK to anyone.
            hb = gcs.wait_heartbeat(3.0)
            assert hb.custom_mode == GUIDED and not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            assert gcs.wait_for("MISSION_CURRENT", 3.0).total == total
            # A refused station hears only signed HEARTBEATs (at most 1/s: "this vehicle signs"), no answer.
            for s in attackers:
                heard = _heard(s, 1.5)
                assert heard and all(m.get_type() == "HEARTBEAT" and frame_is_signed(m) for m in heard)
                assert len(heard) <= 3
            assert not any(m.get_type() == "COMMAND_ACK" and m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM
                           for m in gcs.received)
            gcs.wait_text("Signing: refused", 12.0)  # the operator's bounded report
        finally:
            for s in attackers:
                s.close()
        assert gcs.signing.counts.refused_total == 0  # every frame of the vehicle passed our check
        # Signed commands still work after all that.
        assert gcs.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == mavlink.MAV_RESULT_ACCEPTED


def test_replay_after_a_restart_is_refused_and_the_timestamp_never_goes_back(work):
    tmp, children = work
    key_path, key = _key_file(tmp)
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a udpout ground station: only listens
    out.bind(("127.0.0.1", 0))
    out_url = f"udpout://127.0.0.1:{out.getsockname()[1]}"
    parser = mavlink.MAVLink(None)
    SigningState(key).attach(parser)

    def heartbeat_stamps(n: int) -> list[int]:
        stamps = []
        out.settimeout(5.0)
        while len(stamps) < n:
            data, _ = out.recvfrom(65535)
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() == "HEARTBEAT":
                    assert msg.get_signed()
                    stamps.append(frame_signature_fields(msg.get_msgbuf())[1])
        return stamps

    def drain() -> None:  # what a stopped autopilot left in the socket
        out.settimeout(0.2)
        try:
            while True:
                out.recvfrom(65535)
        except socket.timeout:
            pass

    try:
        ap, ready, sim_url = _start(tmp, children, "--signing-key", str(key_path), "--gcs", out_url)
        first = heartbeat_stamps(2)
        with GcsClient(ready.udpin_port(), signing_key=key) as gcs:
            gcs.wait_heartbeat(5.0)
            captured = _packed(mavlink.MAVLink_command_long_message(
                1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED,
                0, 0, 0, 0, 0), key)
            gcs.send_raw(captured)
            gcs.wait_heartbeat(3.0, predicate=lambda m: m.custom_mode == GUIDED)
        last_before = max(first + heartbeat_stamps(1))
        ap.stop()
        drain()
        stored = json.loads((tmp / "state" / "signing.json").read_text())
        assert stored["timestamp"] > last_before
        assert [255, 190] in [s[1:3] for s in stored["streams"]]

        # Restarted (the simulator resets on the new counter): the captured frame is a replay.
        ap2, ready2, _ = _start(tmp, children, "--signing-key", str(key_path), "--gcs", out_url, sim=sim_url)
        assert min(heartbeat_stamps(1)) > last_before
        with GcsClient(ready2.udpin_port(), signing_key=key) as gcs:
            gcs.wait_heartbeat(5.0)
            base = _refused(gcs)
            gcs.send_raw(captured)
            assert _wait_refused(gcs, (base[0], base[1], base[2] + 1)) == (base[0], base[1], base[2] + 1)
            assert gcs.wait_heartbeat(3.0).custom_mode == MANUAL  # the boot mode: not obeyed
        ap2.stop()
        drain()

        # A vehicle whose clock is an hour behind its stored timestamp still signs from the stored one.
        ahead = timestamp_at(time.time() + 3600)
        path = tmp / "state" / "signing.json"
        path.write_text(json.dumps({**json.loads(path.read_text()), "timestamp": ahead}))
        _start(tmp, children, "--signing-key", str(key_path), "--gcs", out_url, sim=sim_url)
        assert min(heartbeat_stamps(2)) >= ahead
    finally:
        out.close()


def test_setup_signing_is_refused_on_a_plain_link_and_applied_and_kept_on_a_secure_one(work):
    tmp, children = work
    ap, ready, sim_url = _start(tmp, children, "--secure-gcs", "udpin://127.0.0.1:0")
    key = key_from_passphrase(PASSPHRASE)
    setup = mavlink.MAVLink_setup_signing_message(1, 1, list(key), timestamp_at(time.time()))
    with GcsClient(ready.udpin_port()) as plain:
        plain.wait_heartbeat(5.0)
        plain.send(setup)
        assert "not a secure link" in plain.wait_text("SETUP_SIGNING refused", 5.0)
        assert plain.set_mode(GUIDED).result == mavlink.MAV_RESULT_ACCEPTED  # still unsigned: not applied
        assert not frame_is_signed(plain.wait_heartbeat(3.0))
        with GcsClient(ready.secure_udpin_port()) as secure:
            secure.wait_heartbeat(5.0)
            secure.send(setup)
            secure.wait_text("Signing key set", 5.0)
            # The secure link still takes unsigned frames (ArduPilot's USB rule); the plain one no more.
            assert secure.set_mode(MANUAL).result == mavlink.MAV_RESULT_ACCEPTED
        with pytest.raises(GcsTimeout):
            plain.command_long(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED,
                               timeout_s=0.5, retries=2)
    with GcsClient(ready.udpin_port(), signing_key=key) as signed:
        assert signed.set_mode(GUIDED).result == mavlink.MAV_RESULT_ACCEPTED
    ap.stop()
    # Kept like ArduPilot keeps it: the next start without --signing-key requires the same key.
    _, ready2, _ = _start(tmp, children, sim=sim_url)
    with GcsClient(ready2.udpin_port(), signing_key=key) as signed:
        hb = signed.wait_heartbeat(5.0)
        assert hb.get_signed()
        assert signed.set_mode(GUIDED).result == mavlink.MAV_RESULT_ACCEPTED


def test_lauv_mission_with_the_key_uploads_and_without_it_fails_clearly(vehicles, tmp_path):
    key_path, _ = _key_file(tmp_path)
    v = vehicles(dt=0.1, extra_args=("--signing-key", str(key_path)))
    up = lauv_mission(v.port, "--signing-key", key_path, "upload", EXAMPLE_PLAN)
    assert up.returncode == 0 and "uploaded 5 items" in up.stdout, up.stderr
    for args, rc, fragment in [
        ((), 6, "signs its messages (MAVLink 2 signing) and refuses unsigned ones; give its key with --signing-key"),
        (("--signing-key", _key_file(tmp_path, "other", "another-passphrase")[0]), 6, "a wrong key?"),
    ]:
        r = lauv_mission(v.port, *args, "--heartbeat-timeout", "2", "clear")
        assert r.returncode == rc and fragment in r.stderr, (r.returncode, r.stderr)
        assert "Traceback" not in r.stderr
    bad = tmp_path / "short"
    bad.write_bytes(b"\x01" * 31)
    r = lauv_mission(v.port, "--signing-key", bad, "clear")
    assert r.returncode == 2 and "31 bytes, not a key" in r.stderr and "Traceback" not in r.stderr
    # The mission is still there (the unsigned clear was refused).
    dl = lauv_mission(v.port, "--signing-key", key_path, "download", tmp_path / "back.plan")
    assert dl.returncode == 0 and "downloaded 5 items" in dl.stdout, dl.stderr


def test_mavproxy_with_its_signing_module_uploads_and_flies_a_mission(vehicles, tmp_path):
    mavproxy = Path(sys.executable).parent / "mavproxy.py"
    if not mavproxy.exists():
        pytest.skip("MAVProxy is not installed in this environment")
    key_path, _ = _key_file(tmp_path)
    v = vehicles(dt=0.1, extra_args=("--signing-key", str(key_path)))
    wpl = tmp_path / "m.waypoints"
    shutil.copy(EXAMPLE_WPL, wpl)
    # MAVProxy's 'signing key PASSPHRASE' = sha256(passphrase), the key file's 'passphrase:' form.
    cmd = [sys.executable, str(mavproxy), f"--master=udpout:127.0.0.1:{v.port}", "--target-system=1",
           "--target-component=1", "--non-interactive", "--no-state",
           f"--cmd=signing key {PASSPHRASE};wp load {wpl};repeat add 2 arm throttle;repeat add 3 mode AUTO;"
           "set requireexit True;repeat add 18 exit"]
    r = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=60, cwd=str(tmp_path),
                       start_new_session=True)  # MAVProxy always exits with status 1
    out = r.stdout
    assert "Sent all 6 waypoints" in out and "Got MISSION_ACK: TYPE_MISSION: ACCEPTED" in out, out[-3000:]
    # ... and flew it: armed by MAVProxy's signed 'arm throttle', AUTO by its signed mode command.
    assert "ARMED" in out and "AUTO>" in out, out[-3000:]
    current = [int(n) for n in re.findall(r"^waypoint (\d+)$", out, re.MULTILINE)]  # MISSION_CURRENT as it advances
    assert current and max(current) >= 3, out[-3000:]
    assert "fence breach" not in out  # the GEOFENCE health bit of an ArduPilot vehicle without a fence
    dl = lauv_mission(v.port, "--signing-key", key_path, "download", tmp_path / "back.waypoints")
    assert dl.returncode == 0 and "downloaded 6 items" in dl.stdout, dl.stderr
    # Without the key MAVProxy's upload is refused: the plan stays the signed one.
    cmd2 = [c for c in cmd if not c.startswith("--cmd=")] + [
        "--cmd=wp clear;set requireexit True;repeat add 3 exit"]
    subprocess.run(cmd2, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=60, cwd=str(tmp_path),
                   start_new_session=True)
    dl = lauv_mission(v.port, "--signing-key", key_path, "download", tmp_path / "again.waypoints")
    assert dl.returncode == 0 and "downloaded 6 items" in dl.stdout, dl.stderr


@pytest.mark.parametrize("args, fragment", [
    (["--require-signing"], "--require-signing: no signing key"),
    (["--signing-key", "{short}"], "31 bytes, not a key"),
    (["--secure-gcs", "udpin://0.0.0.0:0", "--allow-remote"], "a secure link is loopback only"),
])
def test_bad_signing_options_are_one_clear_line_and_status_2(tmp_path, args, fragment):
    short = tmp_path / "short"
    short.write_bytes(b"\x01" * 31)
    argv = [sys.executable, "-m", "autopilot", "--sim", "udp://127.0.0.1:9", "--state-dir", str(tmp_path / "s"),
            "--no-zenoh", *[a.format(short=short) for a in args]]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=60, cwd=str(ROOT))
    assert r.returncode == 2 and fragment in r.stderr and "Traceback" not in r.stderr, r.stderr
