"""hil_codec: both directions of the SITL wire format, round trips and sign conventions."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink

from mission.maps import load_map
from mission.vehicle_interface import ActuatorCommand, GpsFix, SensorSample
from mission import hil_codec
from sim_vehicle.dynamics import LauvState
from sim_vehicle.sensors import SonarParams

SONAR = SonarParams()


def sim_mav() -> mavlink.MAVLink:
    return mavlink.MAVLink(None, srcSystem=1, srcComponent=hil_codec.SIM_COMPONENT_ID)


def parse(datagram: bytes) -> list:
    parsed = hil_codec.parse_datagram(hil_codec.new_parser(), datagram)
    assert parsed.errors == []
    return parsed.messages


def make_sample(**kw) -> SensorSample:
    base = dict(
        time_s=12.3,
        accel_u_m_s2=0.123,
        accel_v_m_s2=-0.0456,
        gyro_r_rad_s=0.0789,
        depth_m=12.34,
        sonar_range_m=17.66,
        gps=None,
    )
    base.update(kw)
    return SensorSample(**base)


def encode(sample: SensorSample, *, theta_rad: float = 0.4, truth=None, time_usec: int = 12_300_000, **kw) -> bytes:
    return hil_codec.encode_sensor_frame(
        sample,
        mav=sim_mav(),
        time_usec=time_usec,
        mag_body_gauss=hil_codec.earth_field_body_gauss(theta_rad),
        sonar=SONAR,
        truth=truth,
        **kw,
    )


def test_sensor_round_trip_within_quantisation():
    toy = load_map("toy")
    lat, lon = (float(x) for x in toy.to_geodetic(15.0, 15.0))
    sample = make_sample(depth_m=0.2, gps=GpsFix(lat_deg=lat, lon_deg=lon, horiz_accuracy_m=1.5))
    state = LauvState(east_m=15.0, north_m=15.0, theta_rad=0.4, u_m_s=1.2, v_m_s=-0.05, r_rad_s=0.03, depth_m=0.2)
    truth = hil_codec.truth_from_state(
        state, time_s=12.3, lat_deg=lat, lon_deg=lon, down_m_s=0.21, accel_u_m_s2=0.3, accel_v_m_s2=-0.1
    )
    msgs = parse(encode(sample, theta_rad=0.4, truth=truth, ground_velocity_ned_m_s=(0.5, 1.1, 0.21)))
    assert [m.get_type() for m in msgs] == ["HIL_STATE_QUATERNION", "DISTANCE_SENSOR", "HIL_GPS", "HIL_SENSOR"]
    assert all(m.get_srcComponent() == 200 and m.get_srcSystem() == 1 for m in msgs)
    assert [m.get_seq() for m in msgs] == [0, 1, 2, 3]  # pack() does not advance seq; the codec does

    got, got_truth, mag_theta = hil_codec.decode_sensor_frame(msgs, georef=toy)
    assert got.time_s == 12.3 and round(got.time_s * 1e6) == 12_300_000
    # float32 fields: relative 1e-7; pressure depth: float32 hPa near 1 bar, ~1e-6 m.
    assert got.accel_u_m_s2 == pytest.approx(0.123, rel=1e-6)
    assert got.accel_v_m_s2 == pytest.approx(-0.0456, rel=1e-6)
    assert got.gyro_r_rad_s == pytest.approx(0.0789, rel=1e-6)
    assert got.depth_m == pytest.approx(0.2, abs=1e-5)
    assert got.sonar_range_m == pytest.approx(17.66, abs=0.005)  # centimetres
    assert got.gps is not None
    assert got.gps.lat_deg == pytest.approx(lat, abs=0.6e-7) and got.gps.lon_deg == pytest.approx(lon, abs=0.6e-7)
    assert got.gps.horiz_accuracy_m == 1.5
    assert mag_theta == pytest.approx(0.4, abs=1e-6)

    assert got_truth is not None
    assert got_truth.time_s == 12.3
    assert got_truth.theta_rad == pytest.approx(0.4, abs=1e-6)  # float32 quaternion
    assert got_truth.east_m == pytest.approx(15.0, abs=0.02) and got_truth.north_m == pytest.approx(15.0, abs=0.02)
    assert got_truth.depth_m == pytest.approx(0.2, abs=0.0005)  # millimetres
    # cm/s: the ground velocity on body axes (no current here, so u, v themselves)
    assert got_truth.u_m_s == pytest.approx(1.2, abs=0.01) and got_truth.v_m_s == pytest.approx(-0.05, abs=0.01)
    assert got_truth.r_rad_s == pytest.approx(0.03, rel=1e-6)
    assert got_truth.water_speed_m_s == pytest.approx(math.hypot(1.2, 0.05), abs=0.005)
    assert got_truth.down_m_s == pytest.approx(0.21, abs=0.005)
    assert got_truth.accel_u_m_s2 == pytest.approx(0.3, abs=0.005)  # milli-g
    assert got_truth.accel_v_m_s2 == pytest.approx(-0.1, abs=0.005)

    # Without a georeference the truth still decodes, east/north unknown.
    _, no_geo, _ = hil_codec.decode_sensor_frame(msgs)
    assert math.isnan(no_geo.east_m) and no_geo.lat_deg == got_truth.lat_deg


def test_wire_fields_follow_the_contract():
    sample = make_sample(depth_m=10.0, gps=GpsFix(lat_deg=41.15, lon_deg=-8.75, horiz_accuracy_m=1.5))
    truth = hil_codec.truth_from_state(
        LauvState(east_m=0, north_m=0, theta_rad=0.0, u_m_s=1.0, v_m_s=0.0, r_rad_s=0.1, depth_m=10.0),
        time_s=12.3, lat_deg=41.15, lon_deg=-8.75,
    )
    quat, dist, gps, sensor = parse(encode(sample, theta_rad=0.0, truth=truth, ground_velocity_ned_m_s=(0.0, 1.0, 0.0)))
    assert sensor.fields_updated == 0x1BFF == hil_codec.HIL_SENSOR_FIELDS_UPDATED
    assert sensor.time_usec == 12_300_000 and sensor.id == 0
    assert sensor.abs_pressure == pytest.approx(1013.25 + 1025 * 9.80665 * 10.0 / 100.0, rel=1e-7)
    assert sensor.pressure_alt == pytest.approx(-10.0) and sensor.diff_pressure == 0 and sensor.temperature == 12.0
    assert (sensor.zacc, sensor.xgyro, sensor.ygyro) == (0.0, 0.0, 0.0)
    assert sensor.zmag == pytest.approx(0.4)
    # Heading east (theta 0 = yaw 90 deg): north, where the field points, is to port (-y in FRD).
    assert sensor.xmag == pytest.approx(0.0, abs=1e-7) and sensor.ymag == pytest.approx(-0.25)

    assert dist.time_boot_ms == 12_300
    assert (dist.min_distance, dist.max_distance, dist.current_distance) == (30, 20000, 1766)
    assert (dist.type, dist.id, dist.orientation, dist.signal_quality) == (1, 0, 25, 100)
    assert dist.covariance == 254  # (0.2 m = 20 cm)^2 = 400 cm^2 saturates the uint8
    assert hil_codec.sonar_covariance_cm2(0.05) == 25

    assert (gps.fix_type, gps.satellites_visible, gps.eph, gps.epv) == (3, 10, 150, 65535)
    assert (gps.lat, gps.lon, gps.alt) == (411500000, -87500000, -10000)
    assert (gps.vn, gps.ve, gps.vd, gps.vel, gps.cog) == (0, 100, 0, 100, 9000)  # moving east: 90.00 deg

    w, x, y, z = quat.attitude_quaternion
    assert (w, x, y, z) == pytest.approx((math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)))
    assert quat.yawspeed == pytest.approx(-0.1)  # ccw-positive r -> cw-positive yawspeed
    assert (quat.vx, quat.vy, quat.vz) == (0, 100, 0) and quat.true_airspeed == 100 and quat.alt == -10000


def test_no_sonar_return_is_65535_and_decodes_to_nan():
    msgs = parse(encode(make_sample(sonar_range_m=math.nan)))
    dist = next(m for m in msgs if m.get_type() == "DISTANCE_SENSOR")
    assert dist.current_distance == 65535 and dist.signal_quality == 1
    assert math.isnan(hil_codec.decode_sensor_frame(msgs).sample.sonar_range_m)
    # A range beyond what uint16 centimetres carry is "unknown" too; max_distance saturates.
    far = hil_codec.encode_sensor_frame(
        make_sample(sonar_range_m=700.0), mav=sim_mav(), time_usec=0, mag_body_gauss=(0.25, 0.0),
        sonar=SonarParams(max_range_m=1000.0),
    )
    dist = parse(far)[0]
    assert (dist.current_distance, dist.max_distance) == (65535, 65534)


def test_gps_only_when_the_sample_has_a_fix():
    msgs = parse(encode(make_sample(gps=None)))
    assert [m.get_type() for m in msgs] == ["DISTANCE_SENSOR", "HIL_SENSOR"]  # no truth given either
    frame = hil_codec.decode_sensor_frame(msgs)
    assert frame.sample.gps is None and frame.truth is None


@pytest.mark.parametrize("theta_rad", [0.0, 1.0, math.pi / 2, 3.0, -3.0, -math.pi / 2, -0.2])
def test_heading_conventions_round_trip(theta_rad):
    assert hil_codec.mag_heading_theta_rad(*hil_codec.earth_field_body_gauss(theta_rad)) == pytest.approx(theta_rad)
    yaw = hil_codec.yaw_from_north_rad(theta_rad)
    assert -math.pi <= yaw < math.pi
    assert hil_codec.theta_from_yaw_rad(yaw) == pytest.approx(theta_rad)
    truth = hil_codec.truth_from_state(
        LauvState(east_m=0, north_m=0, theta_rad=theta_rad, u_m_s=1.0, v_m_s=0.2, r_rad_s=0.0, depth_m=5.0),
        time_s=0.0, lat_deg=41.15, lon_deg=-8.75,
    )
    msgs = parse(encode(make_sample(), theta_rad=theta_rad, truth=truth))
    frame = hil_codec.decode_sensor_frame(msgs)
    assert math.remainder(frame.truth.theta_rad - theta_rad, 2 * math.pi) == pytest.approx(0.0, abs=1e-6)
    assert math.remainder(frame.mag_theta_rad - theta_rad, 2 * math.pi) == pytest.approx(0.0, abs=1e-6)
    assert frame.truth.u_m_s == pytest.approx(1.0, abs=0.015) and frame.truth.v_m_s == pytest.approx(0.2, abs=0.015)


def test_body_signs_port_sway_and_ccw_yaw_rate_flip_in_frd():
    sensor = parse(encode(make_sample(accel_v_m_s2=0.5, gyro_r_rad_s=0.2)))[-1]
    assert sensor.yacc == pytest.approx(-0.5) and sensor.zgyro == pytest.approx(-0.2)


def test_truth_with_current_carries_ground_velocity_and_water_speed():
    # Heading north (theta pi/2) at 1 m/s through the water, current 0.3 m/s east.
    state = LauvState(east_m=0, north_m=0, theta_rad=math.pi / 2, u_m_s=1.0, v_m_s=0.0, r_rad_s=0.0, depth_m=5)
    truth = hil_codec.truth_from_state(state, time_s=0.0, lat_deg=0.0, lon_deg=0.0, current_east_m_s=0.3)
    assert truth.ground_velocity_ned_m_s == pytest.approx((1.0, 0.3, 0.0))
    assert truth.u_m_s == pytest.approx(1.0) and truth.v_m_s == pytest.approx(-0.3)  # drift to starboard
    quat = parse(encode(make_sample(), truth=truth))[0]
    assert (quat.vx, quat.vy, quat.true_airspeed) == (100, 30, 100)


def test_actuator_round_trip_and_yaw_torque_sign():
    autopilot = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    cmd = ActuatorCommand(thrust_n=7.5, yaw_torque_n_m=2.5, depth_cmd_m=20.0)
    data = hil_codec.encode_actuator_command(cmd, 42, 4_200_000, True, mav=autopilot, base_mode=129)
    (msg,) = parse(data)
    assert msg.get_type() == "HIL_ACTUATOR_CONTROLS"
    assert msg.controls[0] == pytest.approx(0.75)
    assert msg.controls[1] == pytest.approx(-0.25)  # positive paper (ccw) torque = nose to port = negative FRD
    assert msg.controls[2] == pytest.approx(0.2) and msg.controls[15] == 42.0
    assert msg.flags == 1 and msg.time_usec == 4_200_000 and msg.mode == 129
    got, counter, lockstep = hil_codec.decode_actuator_command(msg)
    assert got.thrust_n == pytest.approx(7.5) and got.yaw_torque_n_m == pytest.approx(2.5)
    assert got.depth_cmd_m == pytest.approx(20.0, rel=1e-6)
    assert (counter, lockstep) == (42, True)
    (msg,) = parse(hil_codec.encode_actuator_command(cmd, 2**24, 0, False, mav=autopilot))
    assert hil_codec.decode_actuator_command(msg)[1:] == (2**24, False)  # float32-exact at 2^24


def test_actuator_clamping_both_ways():
    autopilot = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    cmd = ActuatorCommand(thrust_n=-3.0, yaw_torque_n_m=-40.0, depth_cmd_m=500.0)
    (msg,) = parse(hil_codec.encode_actuator_command(cmd, 1, 0, True, mav=autopilot))
    assert list(msg.controls[:3]) == [0.0, 1.0, 1.0]  # no reverse thrust; torque and depth saturate
    raw = mavlink.MAVLink_hil_actuator_controls_message(0, [3.0, -7.0, -1.0] + [0.0] * 12 + [5.0], 0, 1)
    got, _, _ = hil_codec.decode_actuator_command(raw)
    assert (got.thrust_n, got.yaw_torque_n_m, got.depth_cmd_m) == (10.0, 10.0, 0.0)


@pytest.mark.parametrize("index", [0, 1, 2, 15])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_controls_are_refused(index, bad):
    controls = [0.5, 0.0, 0.1] + [0.0] * 12 + [3.0]
    controls[index] = bad
    msg = mavlink.MAVLink_hil_actuator_controls_message(0, controls, 0, 1)
    with pytest.raises(hil_codec.NonFiniteControlError):
        hil_codec.decode_actuator_command(msg)


def test_unused_controls_may_be_anything():
    controls = [0.5, 0.0, 0.1] + [math.nan] * 12 + [3.0]
    msg = mavlink.MAVLink_hil_actuator_controls_message(0, controls, 0, 1)
    assert hil_codec.decode_actuator_command(msg)[1] == 3


@pytest.mark.parametrize("counter", [2.5, -1.0, 2.0**24 + 2])
def test_bad_frame_counter_is_a_codec_error(counter):
    msg = mavlink.MAVLink_hil_actuator_controls_message(0, [0.0] * 15 + [counter], 0, 1)
    with pytest.raises(hil_codec.CodecError):
        hil_codec.decode_actuator_command(msg)


def test_encoder_refuses_what_the_wire_cannot_carry():
    mav = mavlink.MAVLink(None)
    with pytest.raises(ValueError):
        hil_codec.encode_actuator_command(ActuatorCommand(thrust_n=math.nan, yaw_torque_n_m=0, depth_cmd_m=0), 1, 0, True, mav=mav)
    with pytest.raises(ValueError):
        hil_codec.encode_actuator_command(ActuatorCommand(thrust_n=1, yaw_torque_n_m=0, depth_cmd_m=0), 2**24 + 1, 0, True, mav=mav)
    with pytest.raises(ValueError):
        encode(make_sample(), time_usec=-1)
    with pytest.raises(hil_codec.CodecError):
        hil_codec.decode_actuator_command(mavlink.MAVLink_heartbeat_message(12, 0, 0, 0, 0, 3))


def test_frame_must_end_with_hil_sensor():
    msgs = parse(encode(make_sample()))
    with pytest.raises(hil_codec.CodecError, match="HIL_SENSOR"):
        hil_codec.decode_sensor_frame(msgs[::-1])
    with pytest.raises(hil_codec.CodecError, match="no HIL_SENSOR"):
        hil_codec.decode_sensor_frame(msgs[:-1])
    # Other message ids in the datagram are skipped.
    heartbeat = mavlink.MAVLink_heartbeat_message(12, 0, 0, 0, 0, 3)
    assert hil_codec.decode_sensor_frame([heartbeat, *msgs]).sample.depth_m == pytest.approx(12.34, abs=1e-4)


def test_parse_datagram_never_raises_and_isolates_datagrams():
    parser = hil_codec.new_parser()
    good = hil_codec.encode_actuator_command(
        ActuatorCommand(thrust_n=5, yaw_torque_n_m=0, depth_cmd_m=0), 1, 0, True, mav=mavlink.MAVLink(None)
    )
    for junk in (b"", b"\x00" * 7, bytes(range(256)), good[: len(good) // 2], b"\xfd\xff" + b"\x01" * 40):
        parsed = hil_codec.parse_datagram(parser, junk)
        assert parsed.messages == []
        assert (parsed.errors != []) == (junk != b"")
        # A truncated packet left in the parser must not swallow the next datagram.
        assert [m.get_type() for m in hil_codec.parse_datagram(parser, good).messages] == ["HIL_ACTUATOR_CONTROLS"]
    corrupted = bytearray(good)
    corrupted[-1] ^= 0xFF  # bad CRC
    parsed = hil_codec.parse_datagram(parser, bytes(corrupted) + good)
    assert [m.get_type() for m in parsed.messages] == ["HIL_ACTUATOR_CONTROLS"] and len(parsed.errors) == 1
