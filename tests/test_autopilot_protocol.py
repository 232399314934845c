"""The sans-I/O pieces of lauv-autopilot in memory: GCS protocol, modes, streams, the lockstep
link's frame classification, link URLs, telemetry packing and the tlog format."""

from __future__ import annotations

import math
import os

import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.service import telemetry, tuning
from autopilot.service.commander import Commander, Mode, Outcome, decode_mode_request
from autopilot.service.gcs_protocol import GcsProtocol
from autopilot.service.links import LinkUrlError, parse_link_url
from autopilot.service.params import ParamProtocol, ParamTable
from autopilot.service.sim_link import FrameKind, SimSession
from autopilot.service.streams import StreamScheduler
from autopilot.service.tlog import TlogWriter, read_tlog
from autopilot.service.vehicle_state import SensorHealth, VehicleState
from mission.maps import load_map
from mission.vehicle_interface import ActuatorCommand, SensorSample
from mission import hil_codec
from sim_vehicle.sensors import SonarParams

GCS = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)


def rx(msg: mavlink.MAVLink_message) -> mavlink.MAVLink_message:
    """As the autopilot receives it (packed and parsed: header fields set)."""
    parser = hil_codec.new_parser()
    return hil_codec.parse_datagram(parser, msg.pack(GCS)).messages[0]


class FakeVehicle:
    """VehicleControl with a real Commander; records goals."""

    sysid = 1

    def __init__(self) -> None:
        self.commander = Commander()
        self.prearm: str | None = None
        self.goals: list[tuple] = []
        self.refuse_goal: str | None = None
        self.intervals: list[tuple] = []
        self.heartbeats = 0
        self.mission_starts: list[tuple] = []

    @property
    def mode(self) -> Mode:
        return self.commander.mode

    def arm(self, *, force: bool) -> Outcome:
        return self.commander.arm(prearm_problem=self.prearm, force=force)

    def disarm(self) -> Outcome:
        return self.commander.disarm()

    def set_mode(self, number: float) -> Outcome:
        return self.commander.set_mode(number)

    def set_goal(self, east_m, north_m, depth_m):
        if self.refuse_goal:
            return self.refuse_goal
        self.goals.append((east_m, north_m, depth_m))
        return None

    def goal_is_current(self, east_m, north_m, depth_m) -> bool:
        return bool(self.goals) and self.goals[-1] == (east_m, north_m, depth_m)

    def to_local(self, lat_deg, lon_deg):
        east, north = load_map("toy").to_local(lat_deg, lon_deg)
        return float(east), float(north)

    def estimate_en_m(self):
        return (15.0, 15.0)

    def manual_input(self, x, y, z, r) -> None:
        pass

    def gcs_heartbeat(self) -> None:
        self.heartbeats += 1

    def build_message(self, msg_id):
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return telemetry.autopilot_version(VehicleState(sysid=1), load_map("toy"))
        if msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            return None
        return "unsupported"

    def set_message_interval(self, peer, msg_id, interval_us):
        self.intervals.append((msg_id, interval_us))
        return None if msg_id == 30 else "no"

    # missions: a 3-item plan
    mission_total = 3
    mission_seq = 0

    def mission_start(self, first, last):
        if not self.commander.armed:
            return Outcome(mavlink.MAV_RESULT_TEMPORARILY_REJECTED, "Mission start refused: not armed")
        self.mission_starts.append((first, last))
        self.commander.set_mode(Mode.AUTO)
        return Outcome(mavlink.MAV_RESULT_ACCEPTED, "started", changed=True)

    def set_mission_current(self, seq):
        if seq == -1:
            seq = self.mission_seq
        if not 0 <= seq < self.mission_total:
            return f"mission item {seq} does not exist"
        self.mission_seq = seq
        return None

    def mission_current(self):
        from mission.mission_protocol import mission_current_message

        return mission_current_message(seq=self.mission_seq, total=self.mission_total, mission_state=2, mission_id=7)

    def return_to_launch(self):
        return Outcome(mavlink.MAV_RESULT_TEMPORARILY_REJECTED, "RTL refused: no home position yet")


@pytest.fixture
def proto():
    toy = load_map("toy")
    table = ParamTable(tuning.param_specs(toy), validate=tuning.validate)
    vehicle = FakeVehicle()
    return GcsProtocol(vehicle, ParamProtocol(table, None)), vehicle


def command(p: GcsProtocol, cmd: int, *params: float, target=(1, 1)):
    args = list(params) + [0.0] * (7 - len(params))
    out = p.handle(rx(mavlink.MAVLink_command_long_message(target[0], target[1], cmd, 0, *args)), peer=None)
    return out


def ack_of(out) -> int:
    acks = [m for m in out.to_sender if m.get_type() == "COMMAND_ACK"]
    assert len(acks) == 1
    assert acks[0].target_system == 255 and acks[0].target_component == 190
    return acks[0].result


def test_arm_disarm_and_force(proto):
    p, v = proto
    v.prearm = "not localised"
    assert ack_of(command(p, 400, 1)) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert not v.commander.armed
    assert ack_of(command(p, 400, 1, 21196)) == mavlink.MAV_RESULT_ACCEPTED  # forced
    assert v.commander.armed
    assert ack_of(command(p, 400, 0)) == mavlink.MAV_RESULT_ACCEPTED
    v.prearm = None
    assert ack_of(command(p, 400, 1)) == mavlink.MAV_RESULT_ACCEPTED
    assert ack_of(command(p, 400, math.nan)) == mavlink.MAV_RESULT_DENIED
    assert ack_of(command(p, 400, 0.5)) == mavlink.MAV_RESULT_DENIED


def test_modes(proto):
    p, v = proto
    flag = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    for mode in (4, 3, 9, 19):
        assert ack_of(command(p, 176, flag, mode)) == mavlink.MAV_RESULT_ACCEPTED
        assert v.mode == mode
    assert ack_of(command(p, 176, 0, 4)) == mavlink.MAV_RESULT_DENIED  # no CUSTOM_MODE_ENABLED
    assert ack_of(command(p, 176, flag, 5)) == mavlink.MAV_RESULT_DENIED  # not a mode
    assert ack_of(command(p, 176, flag, math.nan)) == mavlink.MAV_RESULT_DENIED
    assert v.mode is Mode.MANUAL
    out = p.handle(rx(mavlink.MAVLink_set_mode_message(1, flag, 9)), peer=None)
    assert ack_of(out) == mavlink.MAV_RESULT_ACCEPTED and v.mode is Mode.SURFACE


def test_targets_other_systems_and_unknown_commands(proto):
    p, v = proto
    assert command(p, 400, 1, target=(7, 1)).to_sender == []  # another system: ignored
    assert command(p, 400, 1, target=(1, 50)).to_sender == []  # another component: ignored
    assert ack_of(command(p, 400, 1, target=(0, 0))) == mavlink.MAV_RESULT_ACCEPTED  # broadcast
    assert ack_of(command(p, 12345)) == mavlink.MAV_RESULT_UNSUPPORTED
    out = p.handle(rx(mavlink.MAVLink_command_int_message(1, 1, 0, 12345, 0, 0, 0, 0, 0, 0, 0, 0, 0)), peer=None)
    assert ack_of(out) == mavlink.MAV_RESULT_UNSUPPORTED


def test_request_message_and_intervals(proto):
    p, v = proto
    out = command(p, 512, 148)
    assert ack_of(out) == mavlink.MAV_RESULT_ACCEPTED
    assert [m.get_type() for m in out.to_sender] == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    assert ack_of(command(p, 512, 242)) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # no home yet
    assert ack_of(command(p, 512, 9999)) == mavlink.MAV_RESULT_DENIED
    assert ack_of(command(p, 512, math.nan)) == mavlink.MAV_RESULT_DENIED
    assert ack_of(command(p, 520, 1)) == mavlink.MAV_RESULT_ACCEPTED
    assert ack_of(command(p, 511, 30, 50_000)) == mavlink.MAV_RESULT_ACCEPTED
    assert ack_of(command(p, 511, 31, 50_000)) == mavlink.MAV_RESULT_DENIED
    assert ack_of(command(p, 511, 30, math.nan)) == mavlink.MAV_RESULT_DENIED


def test_guided_setpoints(proto):
    p, v = proto
    local = mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0xDF8, 25, 60, 20, 0, 0, 0, 0, 0, 0, 0, 0)
    out = p.handle(rx(local), peer=None)
    assert v.goals == [] and "not in GUIDED" in out.texts[0][1]  # no ACK exists: a STATUSTEXT
    command(p, 176, 1, 4)
    p.handle(rx(local), peer=None)
    assert v.goals == [(60.0, 25.0, 20.0)]
    p.handle(rx(local), peer=None)  # the same setpoint again: not re-planned
    assert len(v.goals) == 1
    z_ignored = mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, 0xDF8 | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE, 20, 40, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    p.handle(rx(z_ignored), peer=None)
    assert v.goals[-1] == (40.0, 20.0, None)  # depth None = NAV_DEPTH
    toy = load_map("toy")
    lat, lon = (float(x) for x in toy.to_geodetic(50.0, 10.0))
    glob = mavlink.MAVLink_set_position_target_global_int_message(
        0, 1, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0xDF8, round(lat * 1e7), round(lon * 1e7), -12.0,
        0, 0, 0, 0, 0, 0, 0, 0)
    p.handle(rx(glob), peer=None)
    east, north, depth = v.goals[-1]
    assert abs(east - 50.0) < 0.05 and abs(north - 10.0) < 0.05 and depth == 12.0
    velocity_only = mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0b111111000111, 0, 0, 0,
                                                                         1, 0, 0, 0, 0, 0, 0, 0)
    n = len(v.goals)
    out = p.handle(rx(velocity_only), peer=None)
    assert len(v.goals) == n and "only position" in out.texts[0][1]
    # DO_REPOSITION as COMMAND_INT: a refused goal is DENIED with the reason.
    v.refuse_goal = "goal (500, 25) is off the map"
    out = p.handle(rx(mavlink.MAVLink_command_int_message(
        1, 1, mavlink.MAV_FRAME_GLOBAL_INT, 192, 0, 0, -1, 0, 0, math.nan, round(lat * 1e7), round(lon * 1e7), -20)),
        peer=None)
    assert ack_of(out) == mavlink.MAV_RESULT_DENIED and "off the map" in out.texts[0][1]


def test_mission_transfer_messages_are_not_the_protocols(proto):
    # MISSION_COUNT / _REQUEST_LIST / _CLEAR_ALL belong to VehicleMissionServer (the service routes them).
    p, _ = proto
    for msg in (mavlink.MAVLink_mission_request_list_message(1, 1, 0), mavlink.MAVLink_mission_count_message(1, 1, 3, 0),
                mavlink.MAVLink_mission_clear_all_message(1, 1, 0)):
        out = p.handle(rx(msg), peer=None)
        assert out.to_sender == [] and out.broadcast == [] and out.texts == []


def test_mission_commands(proto):
    p, v = proto
    # MISSION_START needs armed: TEMPORARILY_REJECTED (arm first), then ACCEPTED into AUTO.
    assert ack_of(command(p, 300, 0, 0)) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert ack_of(command(p, 300, -1, 0)) == mavlink.MAV_RESULT_DENIED
    assert ack_of(command(p, 300, math.nan, 0)) == mavlink.MAV_RESULT_DENIED
    v.commander.arm(prearm_problem=None, force=False)
    assert ack_of(command(p, 300, 0, 0)) == mavlink.MAV_RESULT_ACCEPTED and v.mode is Mode.AUTO
    assert ack_of(command(p, 300, 1, 2)) == mavlink.MAV_RESULT_ACCEPTED
    assert ack_of(command(p, 300, 2, 1)) == mavlink.MAV_RESULT_ACCEPTED  # last < first: to the end
    assert v.mission_starts[-3:] == [(0, None), (1, 2), (2, None)]
    # DO_SET_MISSION_CURRENT: ACK + MISSION_CURRENT; FAILED (its spec) for an item that does not exist.
    out = command(p, 224, 2)
    assert ack_of(out) == mavlink.MAV_RESULT_ACCEPTED
    current = [m for m in out.to_sender if m.get_type() == "MISSION_CURRENT"]
    assert len(current) == 1 and current[0].seq == 2 and v.mission_seq == 2
    assert ack_of(command(p, 224, -1)) == mavlink.MAV_RESULT_ACCEPTED and v.mission_seq == 2  # -1 = keep
    out = command(p, 224, 7)
    assert ack_of(out) == mavlink.MAV_RESULT_FAILED and "does not exist" in out.texts[0][1]
    assert ack_of(command(p, 224, 0.5)) == mavlink.MAV_RESULT_DENIED
    # MISSION_SET_CURRENT (the message MAVSDK sends): a MISSION_CURRENT broadcast, or a STATUSTEXT.
    out = p.handle(rx(mavlink.MAVLink_mission_set_current_message(1, 1, 1)), peer=None)
    assert [m.get_type() for m in out.broadcast] == ["MISSION_CURRENT"] and out.broadcast[0].seq == 1
    out = p.handle(rx(mavlink.MAVLink_mission_set_current_message(1, 1, 9)), peer=None)
    assert out.broadcast == [] and "does not exist" in out.texts[0][1]
    # NAV_RETURN_TO_LAUNCH is a command too.
    assert ack_of(command(p, 20)) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED


def test_mode_request_encodings(proto):
    # ArduSub numbers, PX4 main/sub as MAVSDK's start_mission sends them (p2 main 4 AUTO, p3 sub 4
    # MISSION), and PX4's packed custom_mode (main << 16 | sub << 24).
    assert decode_mode_request(3) is Mode.AUTO and decode_mode_request(4) is Mode.GUIDED
    assert decode_mode_request(4, 4) is Mode.AUTO  # PX4 AUTO/MISSION, not ArduSub GUIDED
    assert decode_mode_request(4, 3) is Mode.GUIDED  # PX4 AUTO/LOITER = hold
    assert decode_mode_request((4 << 16) | (4 << 24)) is Mode.AUTO
    assert decode_mode_request((4 << 16) | (3 << 24)) is Mode.GUIDED
    for bad in ((5, 0), (4, 5), (4, 0.5), (6 << 16, 0), ((4 << 16) | (4 << 24) | 1, 0), (math.inf, 0)):
        assert decode_mode_request(*bad) is None, bad
    p, v = proto
    flag = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert ack_of(command(p, 176, flag, 4, 4)) == mavlink.MAV_RESULT_ACCEPTED and v.mode is Mode.AUTO
    assert ack_of(command(p, 176, flag, 19)) == mavlink.MAV_RESULT_ACCEPTED and v.mode is Mode.MANUAL
    out = command(p, 176, flag, 4, 9)
    assert ack_of(out) == mavlink.MAV_RESULT_DENIED and "PX4" in out.texts[0][1]
    out = p.handle(rx(mavlink.MAVLink_set_mode_message(1, flag, (4 << 16) | (4 << 24))), peer=None)
    assert ack_of(out) == mavlink.MAV_RESULT_ACCEPTED and v.mode is Mode.AUTO


def test_gcs_heartbeats_only_from_ground_stations(proto):
    p, v = proto
    p.handle(rx(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, 8, 0, 0, 4, 3)), peer=None)
    p.handle(rx(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, 8, 0, 0, 4, 3)), peer=None)
    assert v.heartbeats == 1


def test_stream_scheduler():
    s = StreamScheduler(now_s=0.0)
    first = s.due(0.0)
    assert mavlink.MAVLINK_MSG_ID_HEARTBEAT in first and mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION not in first
    assert s.due(0.1) == []
    due = s.due(0.26)
    assert mavlink.MAVLINK_MSG_ID_ATTITUDE in due and mavlink.MAVLINK_MSG_ID_HEARTBEAT not in due
    assert s.set_interval_us(mavlink.MAVLINK_MSG_ID_ATTITUDE, -1, 0.3) is None
    assert mavlink.MAVLINK_MSG_ID_ATTITUDE not in s.due(10.0)
    assert s.set_interval_us(mavlink.MAVLINK_MSG_ID_ATTITUDE, 1, 10.0) is None  # clamped to 100 Hz
    assert s.interval_s(mavlink.MAVLINK_MSG_ID_ATTITUDE) == 0.01
    assert s.set_interval_us(mavlink.MAVLINK_MSG_ID_HEARTBEAT, 100_000, 10.0) is not None
    assert s.set_interval_us(4242, 100_000, 10.0) is not None
    assert s.set_interval_us(mavlink.MAVLINK_MSG_ID_ATTITUDE, -5, 10.0) is not None
    # After a stall nothing bursts: each message is due once.
    assert s.due(100.0).count(mavlink.MAVLINK_MSG_ID_SYS_STATUS) == 1


def _frame(mav, time_usec: int) -> bytes:
    sample = SensorSample(time_s=time_usec / 1e6, accel_u_m_s2=0.0, accel_v_m_s2=0.0, gyro_r_rad_s=0.0,
                          depth_m=0.0, sonar_range_m=30.0)
    return hil_codec.encode_sensor_frame(sample, mav=mav, time_usec=time_usec, mag_body_gauss=(0.25, 0.0),
                                         sonar=SonarParams())


def test_sim_session_classifies_frames():
    sim_mav = hil_codec.MAVLink(None, srcSystem=1, srcComponent=200)
    s = SimSession(sysid=1, lockstep=True)
    data = s.command(ActuatorCommand(thrust_n=1.0, yaw_torque_n_m=0.0, depth_cmd_m=0.0), time_usec=0)
    msg = hil_codec.parse_datagram(hil_codec.new_parser(), data).messages[0]
    cmd, counter, lockstep = hil_codec.decode_actuator_command(msg)
    assert counter == 1 and lockstep and cmd.thrust_n == pytest.approx(1.0)
    assert s.retransmission() == data  # same counter, byte for byte
    assert s.receive(_frame(sim_mav, 20_000)).kind is FrameKind.NEW
    assert s.receive(_frame(sim_mav, 20_000)).kind is FrameKind.DUPLICATE
    assert s.receive(_frame(sim_mav, 40_000)).kind is FrameKind.NEW
    assert s.receive(_frame(sim_mav, 20_000)).kind is FrameKind.DUPLICATE  # a late copy
    r = s.receive(_frame(sim_mav, 60_000))
    assert r.kind is FrameKind.NEW and r.sample.sonar_range_m == pytest.approx(30.0)
    assert math.isclose(r.compass_theta_rad, math.pi / 2, abs_tol=1e-6)  # field along x = heading north
    s2 = SimSession(sysid=1, lockstep=True)
    for t in range(1, 100):
        s2.receive(_frame(sim_mav, t * 20_000))
    assert s2.receive(_frame(sim_mav, 20_000)).kind is FrameKind.RESTART  # far back: a new simulator
    assert s.receive(b"\xfd\x00garbage").kind is FrameKind.MALFORMED


def test_link_urls():
    url = parse_link_url("udpin://127.0.0.1:0", schemes=("udpin", "udpout"))
    assert url.scheme == "udpin" and url.port == 0 and str(url) == "udpin://127.0.0.1:0"
    assert parse_link_url("udp://localhost:5760", schemes=("udp",)).ip == "127.0.0.1"
    assert parse_link_url("udpout://[::1]:14550", schemes=("udpout",)).host == "::1"
    for bad, schemes in (
        ("udpin://10.0.0.1:14550", ("udpin",)),  # not loopback
        ("tcp://127.0.0.1:5760", ("udpin", "udpout")),
        ("udpout://127.0.0.1:0", ("udpout",)),  # needs the peer's port
        ("udpin://example.com:1", ("udpin",)),  # no name resolution
        ("127.0.0.1:14550", ("udpin",)),
    ):
        with pytest.raises(LinkUrlError):
            parse_link_url(bad, schemes=schemes)
    assert parse_link_url("udpin://10.0.0.1:14550", schemes=("udpin",), allow_remote=True).port == 14550


def test_telemetry_packs_and_uses_the_estimate():
    from autopilot.localizer import NavEstimate
    import numpy as np

    toy = load_map("toy")
    est = NavEstimate(east_m=30.0, north_m=20.0, theta_rad=0.0, u_m_s=1.0, v_m_s=0.0,
                      covariance_en_m2=np.eye(2), theta_sigma_rad=0.01, ess=150.0, ess_fraction=0.75,
                      spread_m=1.5, localised=True, samples_since_resample=3)
    state = VehicleState(sysid=1, sim_time_us=12_345_000, estimate=est, depth_m=19.0, armed=True, mode=Mode.GUIDED,
                         health=SensorHealth(imu=True, localised=True), sonar_max_cm=20000, pressure_hpa=3000.0)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    for msg_id, builder in telemetry.BUILDERS.items():
        built = builder(state, toy)  # a list for NAMED_VALUE_FLOAT
        for msg in built if isinstance(built, list) else ([] if built is None else [built]):
            msg.pack(mav)  # every field in range
    names = {m.name: m.value for m in telemetry.named_values(state, toy)}
    assert names["NAV_SPREAD"] == 1.5 and names["NAV_ESS"] == 0.75 and names["MAP_DEPTH"] == pytest.approx(30.0, abs=6.0)
    gpi = telemetry.global_position_int(state, toy)
    east, north = toy.to_local(gpi.lat / 1e7, gpi.lon / 1e7)
    assert abs(float(east) - 30.0) < 0.02 and abs(float(north) - 20.0) < 0.02
    assert gpi.relative_alt == -19000 and gpi.hdg == 9000 and gpi.vy == 100 and gpi.time_boot_ms == 12345
    att = telemetry.attitude(state, toy)
    assert att.yaw == pytest.approx(math.pi / 2)  # theta 0 (east) = yaw 90 deg
    hb = telemetry.heartbeat(state, toy)
    assert hb.custom_mode == 4 and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == mavlink.MAV_STATE_ACTIVE
    state.sim_lost = True
    assert telemetry.heartbeat(state, toy).system_status == mavlink.MAV_STATE_CRITICAL
    assert telemetry.sys_status(state, toy).onboard_control_sensors_health == mavlink.MAV_SYS_STATUS_GEOFENCE  # no fence: healthy
    est_status = telemetry.estimator_status(VehicleState(sysid=1, estimate=est), toy)
    assert est_status.flags & mavlink.ESTIMATOR_POS_HORIZ_ABS and est_status.pos_horiz_accuracy == 1.5
    chunks = telemetry.statustexts(4, "x" * 120, chunk_id=7)
    assert [len(c.text) for c in chunks] == [50, 50, 20] and {c.id for c in chunks} == {7}


def test_local_position_ned_cov_carries_the_covariance_in_ned():
    from autopilot.localizer import NavEstimate
    import numpy as np

    toy = load_map("toy")
    # Asymmetric on purpose: var(east) 4, var(north) 1, cov 0.5 -> x = north first.
    cov_en = np.array([[4.0, 0.5], [0.5, 1.0]])
    est = NavEstimate(east_m=30.0, north_m=20.0, theta_rad=math.pi / 2, u_m_s=1.0, v_m_s=0.0,
                      covariance_en_m2=cov_en, theta_sigma_rad=0.01, ess=150.0, ess_fraction=0.75,
                      spread_m=4.2, localised=True, samples_since_resample=3)
    state = VehicleState(sysid=1, sim_time_us=98_765_432, estimate=est, depth_m=19.0)
    assert telemetry.local_position_ned_cov(VehicleState(sysid=1), toy) is None  # nothing honest yet
    msg = telemetry.local_position_ned_cov(state, toy)
    # Through the wire: pack as the autopilot does, parse as a ground station does.
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    parsed = mavlink.MAVLink(None).parse_char(msg.pack(mav))
    assert parsed.get_type() == "LOCAL_POSITION_NED_COV" and parsed.time_usec == 98_765_432  # the frame's time
    assert parsed.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT
    assert (parsed.x, parsed.y, parsed.z) == pytest.approx((20.0, 30.0, 19.0))  # north, east, depth
    assert parsed.vx == pytest.approx(1.0, abs=1e-6) and parsed.vy == pytest.approx(0.0, abs=1e-6)  # heading north
    cov = parsed.covariance
    assert len(cov) == 45
    # Row-major upper triangle of the 9x9 (x, y, z, vx, ...): [0] = (x, x), [1] = (x, y), [9] = (y, y).
    assert (cov[0], cov[1], cov[9]) == pytest.approx((1.0, 0.5, 4.0))
    assert telemetry.cov_index(1, 1) == 9 and telemetry.cov_index(2, 2) == 17 and telemetry.cov_index(8, 8) == 44
    assert all(math.isnan(c) for i, c in enumerate(cov) if i not in (0, 1, 9))  # not estimated
    # On the position messages' schedule, and streamable / requestable like them.
    s = StreamScheduler(now_s=0.0)
    cov_id, lpn_id = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED_COV, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    assert s.interval_s(cov_id) == s.interval_s(lpn_id) == s.interval_s(mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
    for now in (0.0, 0.25, 0.5, 0.75):
        due = s.due(now)
        assert (cov_id in due) == (lpn_id in due) == (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT in due)
    assert s.set_interval_us(cov_id, 10_000, 1.0) is None and s.interval_s(cov_id) == 0.01
    assert cov_id in telemetry.BUILDERS


def test_tlog_round_trip(tmp_path):
    path = tmp_path / "t.tlog"
    clock = iter(range(1_700_000_000, 1_700_000_100))
    log = TlogWriter(path, clock_s=lambda: float(next(clock)))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    log.write(mavlink.MAVLink_heartbeat_message(12, 0, 1, 19, 3, 3).pack(mav))
    log.write(mavlink.MAVLink_statustext_message(6, b"hello", 0, 0).pack(mav))
    log.close()
    records = list(read_tlog(path))
    assert [m.get_type() for _, m in records] == ["HEARTBEAT", "STATUSTEXT"]
    assert records[0][0] == 1_700_000_000.0
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path))
    assert conn.recv_match().get_type() == "HEARTBEAT"
