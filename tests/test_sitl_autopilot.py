"""lauv-autopilot as a ground station sees it: real processes, MAVLink over loopback UDP.

One module-scoped pair of processes (lauv-sim at 5x real time, so the 20 s surface fix takes
4 s of wall time and the arming refusal before it can be observed; lauv-autopilot with a udpin
GCS port chosen by the OS), driven from a pymavlink GCS socket. Readiness by the READY lines;
the process groups are killed in the fixture finalizer.
"""

from __future__ import annotations

import math
import os
import random
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.service import telemetry  # noqa: F401  registers PROTOCOL_VERSION (300) with pymavlink
from mission.maps import load_map
from sitl.gcs_client import GcsClient, GcsTimeout
from sitl.processes import start_autopilot, start_sim

MANUAL, GUIDED, AUTO, SURFACE = 19, 4, 3, 9
# ArduSub's base_mode in every mode: custom mode, stabilize and manual input (stick mixing) always.
ARDUSUB_BASE = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
                | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)


@pytest.fixture(scope="module")
def sitl(tmp_path_factory):
    work = tmp_path_factory.mktemp("sitl")
    sim, sim_ready = start_sim(
        ["--seed", "3", "--dt", "0.02", "--speedup", "5"], log_path=work / "sim.log", ready_timeout_s=60
    )
    try:
        ap, ap_ready = start_autopilot(
            ["--sim", sim_ready.url, "--gcs", "udpin://127.0.0.1:0", "--state-dir", str(work / "state"),
             "--tlog", str(work / "autopilot.tlog"), "--seed", "3"],
            log_path=work / "autopilot.log", ready_timeout_s=60,
        )
    except BaseException:
        sim.stop()
        raise
    gcs = GcsClient(ap_ready.udpin_port())
    yield {"gcs": gcs, "ap": ap, "sim": sim, "work": work, "port": ap_ready.udpin_port(), "ready": ap_ready}
    gcs.close()
    ap.stop()
    sim.stop()


def test_ready_line_names_the_links(sitl):
    ready = sitl["ready"]
    assert ready.sysid == 1
    assert len(ready.gcs_urls) == 1 and ready.gcs_urls[0].startswith("udpin://127.0.0.1:")
    assert ready.udpin_port() > 0


def test_heartbeat_identity(sitl):
    gcs: GcsClient = sitl["gcs"]
    hb = gcs.wait_heartbeat(5.0)
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.type == mavlink.MAV_TYPE_SUBMARINE
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA  # ArduSub's, so GCSs name the modes
    assert hb.base_mode == ARDUSUB_BASE  # disarmed MANUAL, as GCS_MAVLINK_Sub::base_mode builds it
    assert hb.custom_mode == MANUAL  # boots in MANUAL, as ArduSub
    assert hb.system_status == mavlink.MAV_STATE_STANDBY
    # About 1 Hz (wall clock): three heartbeats take two to four seconds.
    t0 = time.monotonic()
    for _ in range(3):
        gcs.wait_heartbeat(3.0)
    assert 1.5 < time.monotonic() - t0 < 4.5


def test_arming_refused_until_the_surface_fix_settles(sitl):
    gcs: GcsClient = sitl["gcs"]
    ack = gcs.arm()
    assert ack.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert ack.target_system == 255  # addressed back to the sender
    assert "surface fix" in gcs.wait_text("PreArm:", 2.0)


def test_autopilot_version_capabilities(sitl):
    gcs: GcsClient = sitl["gcs"]
    ack = gcs.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    version = gcs.wait_for("AUTOPILOT_VERSION", 2.0)
    caps = version.capabilities
    for bit in (
        mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
        mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
        mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT,
        mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
        mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST,
        mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
    ):
        assert caps & bit, bit
    assert not caps & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert not caps & mavlink.MAV_PROTOCOL_CAPABILITY_FTP
    # The deprecated request is answered too.
    ack = gcs.command_long(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert gcs.wait_for("AUTOPILOT_VERSION", 2.0).capabilities == caps


def test_mission_list_is_empty(sitl):
    gcs: GcsClient = sitl["gcs"]
    gcs.send(mavlink.MAVLink_mission_request_list_message(1, 1, mavlink.MAV_MISSION_TYPE_MISSION))
    count = gcs.wait_for("MISSION_COUNT", 2.0)
    assert count.count == 0 and count.target_system == 255


def test_telemetry_streams_and_rates(sitl):
    gcs: GcsClient = sitl["gcs"]
    needed = {"SYS_STATUS", "ATTITUDE", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "VFR_HUD", "ESTIMATOR_STATUS",
              "DISTANCE_SENSOR", "SCALED_PRESSURE", "SYSTEM_TIME", "MISSION_CURRENT"}
    seen: set[str] = set()
    deadline = time.monotonic() + 5.0
    while not needed <= seen and time.monotonic() < deadline:
        seen.add(gcs.wait_for(lambda m: True, 1.0).get_type())
    assert needed <= seen, needed - seen
    sonar = gcs.latest["DISTANCE_SENSOR"]
    assert sonar.orientation == mavlink.MAV_SENSOR_ROTATION_PITCH_270
    assert 2500 < sonar.current_distance < 3500  # ~30 m of water under the surface
    status = gcs.latest["SYS_STATUS"]
    imu = mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL | mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    assert status.onboard_control_sensors_health & imu == imu
    assert status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_SENSOR_GPS  # at the surface
    est = gcs.latest["ESTIMATOR_STATUS"]
    assert est.flags & mavlink.ESTIMATOR_POS_HORIZ_ABS
    assert 0 < est.pos_horiz_accuracy < 5.0
    # The estimate near the simulator's start (15, 15) on the toy map.
    pos = gcs.latest["GLOBAL_POSITION_INT"]
    east, north = load_map("toy").to_local(pos.lat / 1e7, pos.lon / 1e7)
    assert math.hypot(float(east) - 15.0, float(north) - 15.0) < 3.0
    local = gcs.latest["LOCAL_POSITION_NED"]
    assert abs(local.x - float(north)) < 0.05 and abs(local.y - float(east)) < 0.05
    # SET_MESSAGE_INTERVAL: ATTITUDE at 20 Hz, then off.
    ack = gcs.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 50_000)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    gcs.wait_for("ATTITUDE", 1.0)
    t0 = time.monotonic()
    n = 0
    while time.monotonic() - t0 < 1.0:
        try:
            gcs.wait_for("ATTITUDE", 0.5)
            n += 1
        except GcsTimeout:
            break
    assert 8 <= n <= 30  # 20 Hz asked; loose bounds for a loaded machine
    assert gcs.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, -1).result == 0
    gcs.poll(0.3)
    with pytest.raises(GcsTimeout):
        gcs.wait_for("ATTITUDE", 1.0)
    assert gcs.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 0).result == 0
    gcs.wait_for("ATTITUDE", 1.0)
    # Unknown message ids and the fixed HEARTBEAT rate are refused.
    assert gcs.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 100_000).result == mavlink.MAV_RESULT_DENIED
    assert gcs.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 100_000).result == mavlink.MAV_RESULT_DENIED


def test_parameter_list_read_and_set(sitl):
    gcs: GcsClient = sitl["gcs"]
    params = gcs.param_list()
    count = next(iter(params.values())).param_count
    assert sorted(params) == list(range(count))  # every index exactly once
    assert all(m.param_count == count for m in params.values())
    names = [params[i].param_id for i in range(count)]
    assert len(set(names)) == count and all(len(n) <= 16 for n in names)
    by_name = {m.param_id: m for m in params.values()}
    for name in ("PF_PARTICLES", "PF_SONAR_SIGMA", "PF_RESAMPLE_PER", "PLN_ALPHA", "PLN_LAMBDA_G", "PLN_LAMBDA_C",
                 "PLN_GAMMA", "GUID_SPEED", "GUID_LOOKAHEAD", "GUID_ACC_RAD", "NAV_DEPTH", "FS_GCS_ENABLE",
                 "FS_GCS_TIMEOUT", "FS_SIM_TIMEOUT", "SYSID_THISMAV"):
        assert name in by_name, name
    assert by_name["PF_PARTICLES"].param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert by_name["PF_PARTICLES"].param_value == 200.0
    assert by_name["PLN_ALPHA"].param_type == mavlink.MAV_PARAM_TYPE_REAL32
    # Read by name and by index.
    assert gcs.param_read("NAV_DEPTH").param_value == 20.0
    index = by_name["GUID_SPEED"].param_index
    assert gcs.param_read(index=index).param_id == "GUID_SPEED"
    # A valid set is echoed with the new value.
    echo = gcs.param_set("GUID_LOOKAHEAD", 5.0)
    assert echo.param_value == 5.0 and echo.param_index == by_name["GUID_LOOKAHEAD"].param_index
    assert gcs.param_read("GUID_LOOKAHEAD").param_value == 5.0
    n_texts = len(gcs.texts)
    # Refused sets: the OLD value comes back, and a STATUSTEXT says why.
    for name, value, ptype in (
        ("GUID_SPEED", float("nan"), mavlink.MAV_PARAM_TYPE_REAL32),
        ("GUID_SPEED", 7.0, mavlink.MAV_PARAM_TYPE_REAL32),
        ("PLN_ALPHA", 1.0, mavlink.MAV_PARAM_TYPE_REAL32),  # refused by PlannerParams itself
        ("PF_PARTICLES", 12.5, mavlink.MAV_PARAM_TYPE_INT32),
        ("SYSID_THISMAV", 7.0, mavlink.MAV_PARAM_TYPE_INT32),
    ):
        old = by_name[name].param_value
        echo = gcs.param_set(name, value, ptype)
        assert echo.param_value == old, name
        gcs.wait_for(lambda m: m.get_type() == "STATUSTEXT" and m.text.startswith(name), 2.0)
    texts = " | ".join(t for _, t in gcs.texts[n_texts:])
    assert "out of range" in texts and "alpha" in texts and "integer" in texts and "read-only" in texts
    # The table never changes shape.
    assert len(gcs.param_list()) == count


def test_modes_are_acked_and_reported(sitl):
    gcs: GcsClient = sitl["gcs"]
    for mode in (AUTO, SURFACE, GUIDED, MANUAL):
        ack = gcs.set_mode(mode)
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED, mode
        hb = gcs.wait_heartbeat(3.0, predicate=lambda m, mode=mode: m.custom_mode == mode)
        # ArduSub's identity and base_mode in each mode (GUIDED_ENABLED in AUTO and GUIDED only).
        assert (hb.autopilot, hb.type) == (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAV_TYPE_SUBMARINE)
        guided = mavlink.MAV_MODE_FLAG_GUIDED_ENABLED if mode in (AUTO, GUIDED) else 0
        assert hb.base_mode == ARDUSUB_BASE | guided, (mode, hb.base_mode)
    # Unknown custom mode, missing CUSTOM_MODE_ENABLED flag, NaN: DENIED, mode unchanged.
    assert gcs.set_mode(42).result == mavlink.MAV_RESULT_DENIED
    assert gcs.command_long(mavlink.MAV_CMD_DO_SET_MODE, 0, GUIDED).result == mavlink.MAV_RESULT_DENIED
    assert gcs.command_long(mavlink.MAV_CMD_DO_SET_MODE, 1, float("nan")).result == mavlink.MAV_RESULT_DENIED
    # The SET_MODE message is acked as DO_SET_MODE.
    gcs.send(mavlink.MAVLink_set_mode_message(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, SURFACE))
    ack = gcs.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == mavlink.MAV_CMD_DO_SET_MODE, 2.0)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    gcs.wait_heartbeat(3.0, predicate=lambda m: m.custom_mode == SURFACE)
    assert gcs.set_mode(MANUAL).result == mavlink.MAV_RESULT_ACCEPTED


def test_commands_with_bad_parameters(sitl):
    gcs: GcsClient = sitl["gcs"]
    nan = float("nan")
    assert gcs.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, nan).result == mavlink.MAV_RESULT_DENIED
    assert gcs.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 3).result == mavlink.MAV_RESULT_DENIED
    assert gcs.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, nan).result == mavlink.MAV_RESULT_DENIED
    assert gcs.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, 123456).result == mavlink.MAV_RESULT_DENIED
    assert gcs.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, nan).result == mavlink.MAV_RESULT_DENIED
    assert gcs.command_long(31999).result == mavlink.MAV_RESULT_UNSUPPORTED
    assert gcs.command_int(31999).result == mavlink.MAV_RESULT_UNSUPPORTED


def test_arm_then_guided_goals(sitl):
    gcs: GcsClient = sitl["gcs"]
    deadline = time.monotonic() + 30.0
    while (ack := gcs.arm()).result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED:
        assert time.monotonic() < deadline, gcs.texts[-3:]
        gcs.poll(0.2)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    gcs.wait_heartbeat(3.0, predicate=lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    hb = gcs.wait_heartbeat(3.0)
    assert hb.system_status == mavlink.MAV_STATE_ACTIVE
    assert hb.base_mode == ARDUSUB_BASE | mavlink.MAV_MODE_FLAG_SAFETY_ARMED  # armed in MANUAL
    assert gcs.wait_for("HOME_POSITION", 7.0).latitude != 0
    # A goal while not in GUIDED is ignored with a STATUSTEXT.
    gcs.goal_local_ned(25.0, 60.0)
    gcs.wait_text("not in GUIDED", 2.0)
    assert gcs.set_mode(GUIDED).result == mavlink.MAV_RESULT_ACCEPTED
    bathy = load_map("toy")
    # Off the map and on a too-shallow seafloor: refused, STATUSTEXT names the problem.
    gcs.goal_local_ned(25.0, 500.0)
    assert "off the map" in gcs.wait_text("off the map", 3.0)
    gcs.goal_local_ned(25.0, 60.0, depth_m=95.0)  # deeper than the 30 m seafloor
    assert "not traversable" in gcs.wait_text("not traversable", 3.0)
    lat, lon = (float(v) for v in bathy.to_geodetic(500.0, 25.0))
    ack = gcs.command_int(mavlink.MAV_CMD_DO_REPOSITION, frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                          params=(-1, 0, 0, float("nan")), x=round(lat * 1e7), y=round(lon * 1e7), z=-20.0)
    assert ack.result == mavlink.MAV_RESULT_DENIED
    ack = gcs.command_long(mavlink.MAV_CMD_DO_REPOSITION, -1, 0, 0, 0, float("nan"), float("nan"), -20)
    assert ack.result == mavlink.MAV_RESULT_DENIED
    # A good goal (as DO_REPOSITION with lat/lon in degE7): accepted, the vehicle dives and moves.
    lat, lon = (float(v) for v in bathy.to_geodetic(40.0, 20.0))
    before = gcs.wait_for("GLOBAL_POSITION_INT", 2.0)
    ack = gcs.command_int(mavlink.MAV_CMD_DO_REPOSITION, frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                          params=(-1, 0, 0, float("nan")), x=round(lat * 1e7), y=round(lon * 1e7), z=float("nan"))
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    gcs.wait_text("Goal accepted", 2.0)
    target = gcs.wait_for("POSITION_TARGET_GLOBAL_INT", 3.0)
    assert target.coordinate_frame == mavlink.MAV_FRAME_GLOBAL_INT and target.alt == -20.0
    nav = gcs.wait_for("NAV_CONTROLLER_OUTPUT", 3.0)
    assert nav.wp_dist > 0
    gcs.poll(1.5)
    after = gcs.wait_for("GLOBAL_POSITION_INT", 2.0)
    assert after.time_boot_ms > before.time_boot_ms  # simulation time advances again
    assert after.relative_alt < before.relative_alt  # diving (altitude = -depth)


def _valid_packets(gcs: GcsClient) -> list[bytes]:
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    msgs = [
        mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, 8, 0, 0, 4, 3),
        mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0),
        mavlink.MAVLink_param_request_read_message(1, 1, b"NAV_DEPTH", -1),
        mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0xDF8, 20, 40, 0, 0, 0, 0, 0, 0, 0, 0, 0),
    ]
    return [m.pack(mav) for m in msgs]


def test_bad_input_does_not_stop_the_vehicle(sitl):
    gcs: GcsClient = sitl["gcs"]
    rng = random.Random(7)
    valid = _valid_packets(gcs)
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    other_system = [
        mavlink.MAVLink_command_long_message(42, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav),
        mavlink.MAVLink_set_mode_message(42, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, SURFACE).pack(mav),
        mavlink.MAVLink_param_set_message(42, 1, b"NAV_DEPTH", 1.0, 9).pack(mav),
        mavlink.MAVLink_command_long_message(1, 77, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, SURFACE, 0, 0, 0, 0, 0).pack(mav),
    ]
    burst: list[bytes] = []
    for i in range(2000):
        kind = i % 5
        if kind == 0:
            burst.append(os.urandom(rng.randint(1, 300)))
        elif kind == 1:
            p = rng.choice(valid)
            burst.append(p[: rng.randint(1, len(p) - 1)])  # truncated
        elif kind == 2:
            p = bytearray(rng.choice(valid))
            p[rng.randrange(len(p))] ^= 1 << rng.randrange(8)  # bit flip
            burst.append(bytes(p))
        elif kind == 3:
            p = bytearray(rng.choice(valid))  # unknown message id (fixed up so the CRC cannot match anyway)
            p[7], p[8], p[9] = 0x39, 0x30, 0x00
            burst.append(bytes(p))
        else:
            burst.append(rng.choice(other_system))
    gcs.send_heartbeats = False
    t0 = time.monotonic()
    for datagram in burst:
        gcs.send_raw(datagram)
    assert time.monotonic() - t0 < 5.0
    # The burst came from this station's own port and spent its frame budget (500 frames/s, burst
    # 200, bad frames included): a request sent while the autopilot still drains it is dropped.
    gcs.poll(1.0)
    gcs.send_heartbeats = True
    # Still alive: heartbeats, answers, the mode untouched by messages for system 42 / component 77,
    # and simulation time still advancing (the GUIDED goal of the previous test is being flown).
    hb = gcs.wait_heartbeat(5.0)
    assert hb.custom_mode == GUIDED and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert gcs.param_read("NAV_DEPTH").param_value == 20.0
    t_a = gcs.wait_for("GLOBAL_POSITION_INT", 2.0).time_boot_ms
    gcs.poll(1.0)
    t_b = gcs.wait_for("GLOBAL_POSITION_INT", 2.0).time_boot_ms
    assert t_b > t_a
    status = gcs.wait_for("SYS_STATUS", 3.0)
    assert status.errors_comm > 0  # the malformed datagrams were counted
    assert sitl["ap"].running and sitl["sim"].running


def _rate_hz(gcs: GcsClient, kind: str, window_s: float = 2.0) -> float:
    seen: list[float] = []
    gcs.on_message = lambda m: seen.append(time.monotonic()) if m.get_type() == kind else None
    try:
        gcs.poll(window_s)
    finally:
        gcs.on_message = None
    return len(seen) / window_s


def test_protocol_version_data_streams_and_named_values(sitl):
    gcs: GcsClient = sitl["gcs"]
    # The MAVLink version handshake (QGroundControl asks it at connect): ACK, then PROTOCOL_VERSION.
    ack = gcs.command_long(mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION, 1)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    version = gcs.wait_for("PROTOCOL_VERSION", 2.0)
    assert (version.version, version.min_version, version.max_version) == (200, 100, 200)
    # REQUEST_DATA_STREAM (MAVProxy, Mission Planner): POSITION at 10 Hz, then off, then back.
    gcs.send(mavlink.MAVLink_request_data_stream_message(1, 1, mavlink.MAV_DATA_STREAM_POSITION, 10, 1))
    gcs.poll(0.5)
    assert 7.0 <= _rate_hz(gcs, "GLOBAL_POSITION_INT") <= 13.0  # 10 Hz of wall clock, +-30 %
    gcs.send(mavlink.MAVLink_request_data_stream_message(1, 1, mavlink.MAV_DATA_STREAM_POSITION, 10, 0))
    gcs.poll(0.5)
    assert _rate_hz(gcs, "GLOBAL_POSITION_INT") == 0.0
    assert _rate_hz(gcs, "HEARTBEAT", 1.5) > 0  # other streams untouched
    assert gcs.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                            0).result == mavlink.MAV_RESULT_ACCEPTED  # back to the default
    # The navigation state by name, 1 Hz: spread and ESS of the filter, the measured seafloor.
    names = {}
    deadline = time.monotonic() + 4.0
    while len(names) < 5 and time.monotonic() < deadline:
        m = gcs.wait_for("NAMED_VALUE_FLOAT", 2.0)
        names[m.name.rstrip("\x00") if isinstance(m.name, str) else m.name.decode().rstrip("\x00")] = m.value
    assert set(names) == {"NAV_SPREAD", "NAV_ESS", "NAV_NIS", "SEAFLOOR", "MAP_DEPTH"}, names
    assert 0.0 < names["NAV_SPREAD"] < 10.0 and 0.0 < names["NAV_ESS"] <= 1.0
    assert 20.0 < names["MAP_DEPTH"] <= 30.0  # the toy: a 30 m floor with 6 m hills


def test_pause_continue_and_change_speed_while_flying(sitl):
    gcs: GcsClient = sitl["gcs"]
    hb = gcs.wait_heartbeat(3.0)
    assert hb.custom_mode == GUIDED and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED  # still on the goal
    gcs.goal_local_ned(25.0, 60.0)  # a goal far enough to fly for a while
    gcs.wait_text("Goal accepted", 3.0)
    # DO_CHANGE_SPEED: out of range DENIED; 0.8 m/s ACCEPTED and flown (VFR_HUD groundspeed).
    assert gcs.command_long(mavlink.MAV_CMD_DO_CHANGE_SPEED, 0, 5.0).result == mavlink.MAV_RESULT_DENIED
    assert gcs.command_long(mavlink.MAV_CMD_DO_CHANGE_SPEED, 3, 1.0).result == mavlink.MAV_RESULT_DENIED
    assert gcs.command_long(mavlink.MAV_CMD_DO_CHANGE_SPEED, 1, 0.8).result == mavlink.MAV_RESULT_ACCEPTED
    gcs.poll(3.0)
    slow = gcs.wait_for("VFR_HUD", 2.0).groundspeed
    assert 0.5 < slow < 1.1, slow  # the estimate's speed, converging on 0.8 m/s
    # Pause: ACCEPTED, the vehicle holds (zero thrust: VFR_HUD throttle 0); continue: it goes on.
    ack = gcs.command_long(mavlink.MAV_CMD_DO_PAUSE_CONTINUE, 0)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    gcs.wait_text("Paused", 2.0)
    gcs.poll(0.5)
    assert gcs.wait_for("VFR_HUD", 2.0).throttle == 0
    assert gcs.command_long(mavlink.MAV_CMD_DO_PAUSE_CONTINUE, 0).result == mavlink.MAV_RESULT_ACCEPTED  # idempotent
    assert gcs.command_long(mavlink.MAV_CMD_DO_PAUSE_CONTINUE, 7).result == mavlink.MAV_RESULT_DENIED
    assert gcs.command_long(mavlink.MAV_CMD_DO_PAUSE_CONTINUE, 1).result == mavlink.MAV_RESULT_ACCEPTED
    gcs.wait_text("Continuing in GUIDED", 2.0)
    gcs.poll(0.5)
    assert gcs.wait_for("VFR_HUD", 2.0).throttle > 0
    # Reboot refused while armed (FAILED), as ArduPilot refuses it.
    ack = gcs.command_long(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1)
    assert ack.result == mavlink.MAV_RESULT_FAILED
    assert "disarm first" in gcs.wait_text("Reboot refused", 2.0)


def test_disarm_always_accepted(sitl):
    gcs: GcsClient = sitl["gcs"]
    assert gcs.disarm().result == mavlink.MAV_RESULT_ACCEPTED
    gcs.wait_heartbeat(3.0, predicate=lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


def test_nav_land_surfaces_as_ardusub_does(sitl):
    gcs: GcsClient = sitl["gcs"]
    assert gcs.command_long(mavlink.MAV_CMD_NAV_LAND).result == mavlink.MAV_RESULT_ACCEPTED
    gcs.wait_heartbeat(3.0, predicate=lambda m: m.custom_mode == SURFACE)
    # Pause/continue only mean something in GUIDED and AUTO.
    assert gcs.command_long(mavlink.MAV_CMD_DO_PAUSE_CONTINUE, 0).result == mavlink.MAV_RESULT_DENIED
    assert gcs.set_mode(MANUAL).result == mavlink.MAV_RESULT_ACCEPTED
