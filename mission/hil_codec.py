"""Pure conversions between the vehicle I/O records and MAVLink 2 HIL messages, both directions.

This is the wire format of the SITL link (``docs/sitl-protocol.md`` is the contract); the
simulator (:mod:`sim_vehicle.server`) encodes sensor frames and decodes actuator commands, the
autopilot does the opposite with the same functions. No sockets, no clock, no randomness: every
input is an argument, every output a value, so both ends are testable in memory.

Frames and signs. The in-process records use the paper's frame (heading ``theta`` from east,
counter-clockwise; sway ``v`` positive to port; yaw rate ``r`` counter-clockwise). MAVLink uses
the body FRD frame (x forward, y starboard, z down) and yaw from north, clockwise. Hence

    yacc = -accel_v,  zgyro = -gyro_r,  yaw_from_north = pi/2 - theta,
    controls[1] = -yaw_torque / 10 N m  (positive = nose to starboard).

Sim -> autopilot, one datagram per physics step, in this order:
``HIL_STATE_QUATERNION`` (ground truth, optional), ``DISTANCE_SENSOR`` (the downward sonar),
``HIL_GPS`` (only when the sample carries a fix, i.e. at the surface) and ``HIL_SENSOR`` last
(it marks the frame complete).

Autopilot -> sim: ``HIL_ACTUATOR_CONTROLS`` with controls[0] = thrust / 10 N, controls[1] = FRD yaw
torque / 10 N m, controls[2] = commanded depth / 100 m, controls[15] = frame counter, flags bit 0 =
lockstep; to start a new session (the only way to reset the simulation) flags also has
``SESSION_START_FLAG`` and controls[14] = a session id, acknowledged by a ``COMMAND_ACK``
(``SESSION_START_COMMAND``) echoing the id in ``result_param2`` in front of the reply's frame.

pymavlink's generated dialect class is used directly (it is sans-I/O: ``msg.pack(mav)``,
``mav.parse_buffer(data)``); ``mavutil`` is not. Note that ``msg.pack`` does not advance the
sequence number (only ``MAVLink.send`` does), so the encoders here advance ``mav.seq`` themselves.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple, Protocol

from pymavlink.dialects.v20 import common as mavlink

from mission.vehicle_interface import ActuatorCommand, GpsFix, SensorSample
from sim_vehicle.dynamics import LauvState
from sim_vehicle.sensors import SonarParams

MAVLink = mavlink.MAVLink
MAVLinkMessage = mavlink.MAVLink_message

# --- identities ----------------------------------------------------------------------------------
SIM_COMPONENT_ID = mavlink.MAV_COMP_ID_IMU  # 200: the simulator speaks as the vehicle's IMU
MSG_ID_HIL_ACTUATOR_CONTROLS = mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS  # 93
MSG_ID_HIL_SENSOR = mavlink.MAVLINK_MSG_ID_HIL_SENSOR  # 107
MSG_ID_HIL_GPS = mavlink.MAVLINK_MSG_ID_HIL_GPS  # 113
MSG_ID_HIL_STATE_QUATERNION = mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION  # 115
MSG_ID_DISTANCE_SENSOR = mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR  # 132
SENSOR_FRAME_MSG_IDS = frozenset(
    {MSG_ID_HIL_STATE_QUATERNION, MSG_ID_DISTANCE_SENSOR, MSG_ID_HIL_GPS, MSG_ID_HIL_SENSOR}
)

# --- actuator scaling (controls[] are normalised; the LAUV limits set the scale) -----------------
THRUST_SCALE_N = 10.0  # controls[0] = 1 -> 10 N, the LAUV's maximum thrust (no reverse)
YAW_TORQUE_SCALE_N_M = 10.0  # controls[1] = +-1 -> +-10 N m
DEPTH_SCALE_M = 100.0  # controls[2] = 1 -> 100 m, the LAUV's depth rating
CONTROL_THRUST = 0
CONTROL_YAW_TORQUE = 1
CONTROL_DEPTH = 2
CONTROL_FRAME_COUNTER = 15
FRAME_COUNTER_MAX = 2**24  # float32 holds every integer up to here exactly
LOCKSTEP_FLAG = mavlink.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP  # 1

# --- the session start (docs/sitl-protocol.md, "Sessions") -------------------------------------------
# A HIL_ACTUATOR_CONTROLS with this flag asks the simulator for a new session (lockstep: the world
# back to t = 0) before its command acts; controls[CONTROL_SESSION_ID] carries the session id. It
# rides in the command itself so that the autopilot's datagram stays ONE MAVLink packet (a .tlog
# record is one packet; the autopilot logs each datagram it sends as one). Bit 32: clear of the
# low bits where MAVLink defines HIL_ACTUATOR_CONTROLS_FLAGS (LOCKSTEP = 1 so far).
SESSION_START_FLAG = 1 << 32
CONTROL_SESSION_ID = 14  # an unused control; float32 holds every id up to SESSION_ID_MAX exactly
SESSION_ID_MAX = 2**24
# The acknowledgement is a COMMAND_ACK for this command id (the common dialect reserves
# MAV_CMD_USER_1..5 for private commands), the session id echoed in result_param2.
MSG_ID_COMMAND_ACK = mavlink.MAVLINK_MSG_ID_COMMAND_ACK  # 77
SESSION_START_COMMAND = mavlink.MAV_CMD_USER_1  # 31010

# --- physical constants of the sensor encodings ---------------------------------------------------
SEA_LEVEL_PRESSURE_HPA = 1013.25
WATER_DENSITY_KG_M3 = 1025.0
GRAVITY_M_S2 = 9.80665
_PA_PER_M = WATER_DENSITY_KG_M3 * GRAVITY_M_S2  # hydrostatic pressure per metre of depth
EARTH_FIELD_HORIZONTAL_GAUSS = 0.25  # points to magnetic north, taken equal to grid north here
EARTH_FIELD_DOWN_GAUSS = 0.4
WATER_TEMPERATURE_DEGC = 12.0
HIL_SENSOR_FIELDS_UPDATED = (
    mavlink.HIL_SENSOR_UPDATED_XACC
    | mavlink.HIL_SENSOR_UPDATED_YACC
    | mavlink.HIL_SENSOR_UPDATED_ZACC
    | mavlink.HIL_SENSOR_UPDATED_XGYRO
    | mavlink.HIL_SENSOR_UPDATED_YGYRO
    | mavlink.HIL_SENSOR_UPDATED_ZGYRO
    | mavlink.HIL_SENSOR_UPDATED_XMAG
    | mavlink.HIL_SENSOR_UPDATED_YMAG
    | mavlink.HIL_SENSOR_UPDATED_ZMAG
    | mavlink.HIL_SENSOR_UPDATED_ABS_PRESSURE
    | mavlink.HIL_SENSOR_UPDATED_PRESSURE_ALT
    | mavlink.HIL_SENSOR_UPDATED_TEMPERATURE
)  # = 0x1BFF; diff_pressure (bit 10) is not a sensor of this vehicle
_MAG_BITS = mavlink.HIL_SENSOR_UPDATED_XMAG | mavlink.HIL_SENSOR_UPDATED_YMAG
_PRESSURE_BIT = mavlink.HIL_SENSOR_UPDATED_ABS_PRESSURE

# --- DISTANCE_SENSOR / HIL_GPS encodings ------------------------------------------------------------
UINT16_MAX = 65535
DISTANCE_UNKNOWN_CM = UINT16_MAX  # "unknown" current_distance
DISTANCE_MAX_CM = UINT16_MAX - 1  # largest representable distance
SIGNAL_QUALITY_INVALID = 1
SIGNAL_QUALITY_GOOD = 100
SONAR_ORIENTATION = mavlink.MAV_SENSOR_ROTATION_PITCH_270  # 25: looking down
SONAR_TYPE = mavlink.MAV_DISTANCE_SENSOR_ULTRASOUND  # 1: the closest type to an acoustic sonar
COVARIANCE_MAX_CM2 = 254  # 255 = unknown, so 254 saturates
GPS_FIX_3D = 3
GPS_SATELLITES = 10

_TWO_PI = 2.0 * math.pi


class CodecError(ValueError):
    """A message or frame that does not follow the SITL contract."""


class NonFiniteControlError(CodecError):
    """A HIL_ACTUATOR_CONTROLS whose used controls (0, 1, 2, 15) are not all finite."""


class _ToLocal(Protocol):
    def to_local(self, lat_deg, lon_deg): ...  # BathymetryMap and Georeference both qualify


@dataclass(frozen=True, kw_only=True)
class TruthState:
    """The ground truth carried by HIL_STATE_QUATERNION, for logging and evaluation only.

    Paper frame (theta from east, counter-clockwise; v positive to port). ``u_m_s`` / ``v_m_s``
    are the GROUND velocity resolved on the body axes: the message carries the ground velocity
    (vx/vy/vz) and the speed through the water (airspeed), not the water-relative velocity
    vector, so with a water current they differ from the dynamics' water-relative u, v by the
    current; ``water_speed_m_s`` is |(u, v)| relative to the water. With no current both agree.
    """

    time_s: float
    east_m: float  # NaN when decoded without a georeference
    north_m: float
    depth_m: float
    lat_deg: float
    lon_deg: float
    theta_rad: float
    u_m_s: float
    v_m_s: float
    r_rad_s: float
    water_speed_m_s: float
    down_m_s: float = 0.0  # depth rate, positive down
    accel_u_m_s2: float = 0.0  # mean body acceleration over the last step (no gravity)
    accel_v_m_s2: float = 0.0

    @property
    def ground_velocity_ned_m_s(self) -> tuple[float, float, float]:
        """(north, east, down) ground velocity in m/s."""
        c, s = math.cos(self.theta_rad), math.sin(self.theta_rad)
        east = c * self.u_m_s - s * self.v_m_s
        north = s * self.u_m_s + c * self.v_m_s
        return (north, east, self.down_m_s)


class SensorFrame(NamedTuple):
    """A decoded sensor datagram; unpacks as ``sample, truth, mag_theta_rad``."""

    sample: SensorSample
    truth: TruthState | None
    mag_theta_rad: float  # compass heading (from east, ccw); NaN if the frame has no magnetometer


# --- small helpers ------------------------------------------------------------------------------
def _wrap_rad(angle_rad: float) -> float:
    """Wrap to [-pi, pi), as the dynamics do."""
    if -math.pi <= angle_rad < math.pi:
        return angle_rad
    return (angle_rad + math.pi) % _TWO_PI - math.pi


def _clamp_int(value: float, lo: int, hi: int) -> int:
    """Round to the nearest integer and saturate to a field's range (struct would raise)."""
    return min(hi, max(lo, int(round(value))))


def _clamp(value: float, lo: float, hi: float) -> float:
    return min(hi, max(lo, value))


def _pack(mav: MAVLink, msg: MAVLinkMessage) -> bytes:
    data = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256  # pack() leaves the sequence to send(); we never call send()
    return data


def yaw_from_north_rad(theta_rad: float) -> float:
    """MAVLink yaw (from north, clockwise) for the paper's heading (from east, counter-clockwise)."""
    return _wrap_rad(math.pi / 2.0 - theta_rad)


def theta_from_yaw_rad(yaw_rad: float) -> float:
    """The paper's heading (from east, counter-clockwise) for a MAVLink yaw (from north, cw)."""
    return _wrap_rad(math.pi / 2.0 - yaw_rad)


def earth_field_body_gauss(theta_rad: float) -> tuple[float, float]:
    """(xmag, ymag) in gauss, body FRD, of the 0.25 G horizontal field pointing to north."""
    yaw = math.pi / 2.0 - theta_rad
    return (EARTH_FIELD_HORIZONTAL_GAUSS * math.cos(yaw), -EARTH_FIELD_HORIZONTAL_GAUSS * math.sin(yaw))


def mag_heading_theta_rad(xmag_gauss: float, ymag_gauss: float) -> float:
    """Compass heading (paper frame, from east ccw) from the horizontal body field components.

    The field points north; seen from a body at yaw psi it is (B cos psi, -B sin psi), so
    psi = atan2(-ymag, xmag). Roll and pitch are zero in this 3-DOF model (no tilt compensation).
    """
    if not (math.isfinite(xmag_gauss) and math.isfinite(ymag_gauss)) or (xmag_gauss == 0 and ymag_gauss == 0):
        return math.nan
    return theta_from_yaw_rad(math.atan2(-ymag_gauss, xmag_gauss))


def depth_to_abs_pressure_hpa(depth_m: float) -> float:
    return SEA_LEVEL_PRESSURE_HPA + _PA_PER_M * depth_m / 100.0


def abs_pressure_hpa_to_depth_m(abs_pressure_hpa: float) -> float:
    return (abs_pressure_hpa - SEA_LEVEL_PRESSURE_HPA) * 100.0 / _PA_PER_M


def sonar_covariance_cm2(sigma_m: float) -> int:
    """DISTANCE_SENSOR.covariance: (sigma in cm)^2, saturated at 254 (0.2 m -> 400 -> 254)."""
    return _clamp_int((sigma_m * 100.0) ** 2, 0, COVARIANCE_MAX_CM2)


def truth_from_state(
    state: LauvState,
    *,
    time_s: float,
    lat_deg: float,
    lon_deg: float,
    current_east_m_s: float = 0.0,
    current_north_m_s: float = 0.0,
    down_m_s: float = 0.0,
    accel_u_m_s2: float = 0.0,
    accel_v_m_s2: float = 0.0,
) -> TruthState:
    """The :class:`TruthState` of a simulator state (water-relative u, v plus the current)."""
    c, s = math.cos(state.theta_rad), math.sin(state.theta_rad)
    # Ground velocity = J(theta) nu + current (paper eq. 10), then back onto the body axes.
    east = c * state.u_m_s - s * state.v_m_s + current_east_m_s
    north = s * state.u_m_s + c * state.v_m_s + current_north_m_s
    return TruthState(
        time_s=time_s,
        east_m=state.east_m,
        north_m=state.north_m,
        depth_m=state.depth_m,
        lat_deg=lat_deg,
        lon_deg=lon_deg,
        theta_rad=state.theta_rad,
        u_m_s=c * east + s * north,
        v_m_s=-s * east + c * north,
        r_rad_s=state.r_rad_s,
        water_speed_m_s=math.hypot(state.u_m_s, state.v_m_s),
        down_m_s=down_m_s,
        accel_u_m_s2=accel_u_m_s2,
        accel_v_m_s2=accel_v_m_s2,
    )


# --- sim -> autopilot ---------------------------------------------------------------------------
def _truth_message(truth: TruthState, time_usec: int) -> MAVLinkMessage:
    half_yaw = 0.5 * yaw_from_north_rad(truth.theta_rad)
    north, east, down = truth.ground_velocity_ned_m_s
    mg_per_m_s2 = 1000.0 / GRAVITY_M_S2
    return mavlink.MAVLink_hil_state_quaternion_message(
        time_usec=time_usec,
        attitude_quaternion=[math.cos(half_yaw), 0.0, 0.0, math.sin(half_yaw)],  # w, x, y, z
        rollspeed=0.0,
        pitchspeed=0.0,
        yawspeed=-truth.r_rad_s,
        lat=_clamp_int(truth.lat_deg * 1e7, -(2**31), 2**31 - 1),
        lon=_clamp_int(truth.lon_deg * 1e7, -(2**31), 2**31 - 1),
        alt=_clamp_int(-truth.depth_m * 1000.0, -(2**31), 2**31 - 1),
        vx=_clamp_int(north * 100.0, -32767, 32767),
        vy=_clamp_int(east * 100.0, -32767, 32767),
        vz=_clamp_int(down * 100.0, -32767, 32767),
        ind_airspeed=_clamp_int(truth.water_speed_m_s * 100.0, 0, UINT16_MAX),
        true_airspeed=_clamp_int(truth.water_speed_m_s * 100.0, 0, UINT16_MAX),
        xacc=_clamp_int(truth.accel_u_m_s2 * mg_per_m_s2, -32767, 32767),
        yacc=_clamp_int(-truth.accel_v_m_s2 * mg_per_m_s2, -32767, 32767),
        zacc=0,  # gravity is not simulated (3-DOF model)
    )


def _distance_message(range_m: float, time_usec: int, sonar: SonarParams) -> MAVLinkMessage:
    max_cm = _clamp_int(sonar.max_range_m * 100.0, 0, DISTANCE_MAX_CM)
    if math.isfinite(range_m) and range_m * 100.0 <= DISTANCE_MAX_CM:
        # The sonar noise is not clipped (paper eq. 13), so a return near min_range can be
        # slightly negative; uint16 cannot carry that, it is sent as 0 cm.
        current_cm = _clamp_int(range_m * 100.0, 0, DISTANCE_MAX_CM)
        quality = SIGNAL_QUALITY_GOOD
    else:
        # No return, or one beyond what uint16 centimetres can carry (> 655.34 m).
        current_cm = DISTANCE_UNKNOWN_CM
        quality = SIGNAL_QUALITY_INVALID
    return mavlink.MAVLink_distance_sensor_message(
        time_boot_ms=(time_usec // 1000) & 0xFFFFFFFF,
        min_distance=_clamp_int(sonar.min_range_m * 100.0, 0, DISTANCE_MAX_CM),
        max_distance=max_cm,
        current_distance=current_cm,
        type=SONAR_TYPE,
        id=0,
        orientation=SONAR_ORIENTATION,
        covariance=sonar_covariance_cm2(sonar.sigma_m),
        horizontal_fov=0.0,
        vertical_fov=0.0,
        quaternion=[0.0, 0.0, 0.0, 0.0],
        signal_quality=quality,
    )


def _gps_message(
    fix: GpsFix, depth_m: float, ground_velocity_ned_m_s: tuple[float, float, float], time_usec: int
) -> MAVLinkMessage:
    vn, ve, vd = ground_velocity_ned_m_s
    vel_cm_s = _clamp_int(math.hypot(vn, ve) * 100.0, 0, UINT16_MAX - 1)
    if vel_cm_s == 0:
        cog_cdeg = UINT16_MAX  # course over ground is undefined when not moving
    else:
        cog_cdeg = _clamp_int((math.degrees(math.atan2(ve, vn)) % 360.0) * 100.0, 0, 36000) % 36000
    return mavlink.MAVLink_hil_gps_message(
        time_usec=time_usec,
        fix_type=GPS_FIX_3D,
        lat=_clamp_int(fix.lat_deg * 1e7, -(2**31), 2**31 - 1),
        lon=_clamp_int(fix.lon_deg * 1e7, -(2**31), 2**31 - 1),
        alt=_clamp_int(-depth_m * 1000.0, -(2**31), 2**31 - 1),
        eph=_clamp_int(fix.horiz_accuracy_m * 100.0, 0, UINT16_MAX - 1),
        epv=UINT16_MAX,  # unknown
        vel=vel_cm_s,
        vn=_clamp_int(vn * 100.0, -32767, 32767),
        ve=_clamp_int(ve * 100.0, -32767, 32767),
        vd=_clamp_int(vd * 100.0, -32767, 32767),
        cog=cog_cdeg,
        satellites_visible=GPS_SATELLITES,
        id=0,
        yaw=0,  # 0 = not available
    )


def _sensor_message(sample: SensorSample, mag_body_gauss: tuple[float, float], time_usec: int) -> MAVLinkMessage:
    return mavlink.MAVLink_hil_sensor_message(
        time_usec=time_usec,
        xacc=sample.accel_u_m_s2,
        yacc=-sample.accel_v_m_s2,  # FRD y is starboard, the paper's v is port
        zacc=0.0,  # gravity is not simulated (3-DOF model): an at-rest vehicle reads 0, not -g
        xgyro=0.0,
        ygyro=0.0,
        zgyro=-sample.gyro_r_rad_s,  # FRD yaw rate is clockwise-positive
        xmag=mag_body_gauss[0],
        ymag=mag_body_gauss[1],
        zmag=EARTH_FIELD_DOWN_GAUSS,
        abs_pressure=depth_to_abs_pressure_hpa(sample.depth_m),
        diff_pressure=0.0,
        pressure_alt=-sample.depth_m,
        temperature=WATER_TEMPERATURE_DEGC,
        fields_updated=HIL_SENSOR_FIELDS_UPDATED,
        id=0,
    )


def encode_sensor_frame(
    sample: SensorSample,
    *,
    mav: MAVLink,
    time_usec: int,
    mag_body_gauss: tuple[float, float],
    sonar: SonarParams,
    ground_velocity_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0),
    truth: TruthState | None = None,
) -> bytes:
    """One sensor datagram: [HIL_STATE_QUATERNION] DISTANCE_SENSOR [HIL_GPS] HIL_SENSOR.

    ``time_usec`` is the absolute simulation time and is what every message carries
    (``sample.time_s`` is not used, so a float clock cannot leak into the wire time).
    ``mag_body_gauss`` is the (xmag, ymag) reading, noise included (see
    :func:`earth_field_body_gauss`); ``sonar`` supplies the range limits and sigma reported with
    the range; ``ground_velocity_ned_m_s`` is the GPS velocity (only sent with a fix); HIL_GPS
    is sent iff ``sample.gps`` is not None; ``truth`` None omits HIL_STATE_QUATERNION.
    """
    if isinstance(time_usec, bool) or not isinstance(time_usec, int) or not 0 <= time_usec < 2**64:
        raise ValueError(f"time_usec must be a non-negative integer, got {time_usec!r}")
    parts: list[bytes] = []
    if truth is not None:
        parts.append(_pack(mav, _truth_message(truth, time_usec)))
    parts.append(_pack(mav, _distance_message(sample.sonar_range_m, time_usec, sonar)))
    if sample.gps is not None:
        parts.append(_pack(mav, _gps_message(sample.gps, sample.depth_m, ground_velocity_ned_m_s, time_usec)))
    parts.append(_pack(mav, _sensor_message(sample, mag_body_gauss, time_usec)))
    return b"".join(parts)


def _decode_truth(msg: MAVLinkMessage, georef: _ToLocal | None) -> TruthState:
    w, x, y, z = (float(q) for q in msg.attitude_quaternion)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    theta = theta_from_yaw_rad(yaw)
    lat_deg = msg.lat / 1e7
    lon_deg = msg.lon / 1e7
    if georef is not None:
        east, north = georef.to_local(lat_deg, lon_deg)
        east_m, north_m = float(east), float(north)
    else:
        east_m = north_m = math.nan
    vn, ve, vd = msg.vx / 100.0, msg.vy / 100.0, msg.vz / 100.0
    c, s = math.cos(theta), math.sin(theta)
    m_s2_per_mg = GRAVITY_M_S2 / 1000.0
    return TruthState(
        time_s=msg.time_usec / 1e6,
        east_m=east_m,
        north_m=north_m,
        depth_m=-msg.alt / 1000.0,
        lat_deg=lat_deg,
        lon_deg=lon_deg,
        theta_rad=theta,
        u_m_s=c * ve + s * vn,
        v_m_s=-s * ve + c * vn,
        r_rad_s=-float(msg.yawspeed),
        water_speed_m_s=msg.true_airspeed / 100.0,
        down_m_s=vd,
        accel_u_m_s2=msg.xacc * m_s2_per_mg,
        accel_v_m_s2=-msg.yacc * m_s2_per_mg,
    )


def _decode_sonar_range_m(msg: MAVLinkMessage) -> float:
    if msg.current_distance == DISTANCE_UNKNOWN_CM or msg.signal_quality == SIGNAL_QUALITY_INVALID:
        return math.nan
    return msg.current_distance / 100.0


def _decode_gps(msg: MAVLinkMessage) -> GpsFix | None:
    if msg.fix_type < 2:  # 0/1 = no fix; a 2-D fix still gives the horizontal position
        return None
    accuracy_m = math.nan if msg.eph == UINT16_MAX else msg.eph / 100.0
    return GpsFix(lat_deg=msg.lat / 1e7, lon_deg=msg.lon / 1e7, horiz_accuracy_m=accuracy_m)


def decode_sensor_frame(msgs: Sequence[MAVLinkMessage], *, georef: _ToLocal | None = None) -> SensorFrame:
    """Invert :func:`encode_sensor_frame` (to the message quantisation).

    ``msgs`` are the messages of ONE datagram (:func:`parse_datagram`). Messages of other ids are
    skipped. Raises :class:`CodecError` unless exactly one HIL_SENSOR is present and no other
    frame message follows it. ``georef`` (anything with ``to_local(lat, lon)``, e.g. the
    BathymetryMap) fills the truth's east/north; without it they are NaN. A frame without
    DISTANCE_SENSOR decodes as no sonar return; without HIL_GPS as no fix.
    ``sample.time_s`` = time_usec / 1e6 exactly (``round(time_s * 1e6)`` gives time_usec back).
    """
    sensor = truth_msg = distance = gps = None
    for msg in msgs:
        msg_id = msg.get_msgId()
        if msg_id not in SENSOR_FRAME_MSG_IDS:
            continue
        if sensor is not None:
            raise CodecError(f"{msg.get_type()} after HIL_SENSOR: HIL_SENSOR must end the frame")
        if msg_id == MSG_ID_HIL_SENSOR:
            sensor = msg
        elif msg_id == MSG_ID_HIL_STATE_QUATERNION:
            truth_msg = msg
        elif msg_id == MSG_ID_DISTANCE_SENSOR:
            if msg.orientation == SONAR_ORIENTATION:  # other distance sensors are not the sonar
                distance = msg
        else:
            gps = msg
    if sensor is None:
        raise CodecError("no HIL_SENSOR: incomplete sensor frame")
    if sensor.fields_updated & _PRESSURE_BIT:
        depth_m = abs_pressure_hpa_to_depth_m(float(sensor.abs_pressure))
    else:
        depth_m = math.nan
    if sensor.fields_updated & _MAG_BITS == _MAG_BITS:
        mag_theta = mag_heading_theta_rad(float(sensor.xmag), float(sensor.ymag))
    else:
        mag_theta = math.nan
    sample = SensorSample(
        time_s=sensor.time_usec / 1e6,
        accel_u_m_s2=float(sensor.xacc),
        accel_v_m_s2=-float(sensor.yacc),
        gyro_r_rad_s=-float(sensor.zgyro),
        depth_m=depth_m,
        sonar_range_m=_decode_sonar_range_m(distance) if distance is not None else math.nan,
        gps=_decode_gps(gps) if gps is not None else None,
    )
    truth = _decode_truth(truth_msg, georef) if truth_msg is not None else None
    return SensorFrame(sample=sample, truth=truth, mag_theta_rad=mag_theta)


# --- autopilot -> sim ---------------------------------------------------------------------------
def encode_actuator_command(
    cmd: ActuatorCommand,
    frame_counter: int,
    time_usec: int,
    lockstep: bool,
    *,
    mav: MAVLink,
    base_mode: int = 0,
    session_start: int | None = None,
) -> bytes:
    """One packed HIL_ACTUATOR_CONTROLS (controls clamped to the contract's ranges).

    ``time_usec`` = the time_usec of the last sensor frame consumed; ``base_mode`` is
    informational. ``session_start`` = a session id in [1, 2^24]: the command also starts that
    session (:data:`SESSION_START_FLAG`). Raises ValueError for a non-finite command, a counter
    outside [0, 2^24] or a bad session id.
    """
    if session_start is not None:
        _check_session_id(session_start)
    values = (cmd.thrust_n, cmd.yaw_torque_n_m, cmd.depth_cmd_m)
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"command must be finite, got {cmd!r}")
    if isinstance(frame_counter, bool) or not isinstance(frame_counter, int):
        raise ValueError(f"frame_counter must be an integer, got {frame_counter!r}")
    if not 0 <= frame_counter <= FRAME_COUNTER_MAX:
        raise ValueError(f"frame_counter must be in [0, {FRAME_COUNTER_MAX}], got {frame_counter}")
    controls = [0.0] * 16
    controls[CONTROL_THRUST] = _clamp(cmd.thrust_n / THRUST_SCALE_N, 0.0, 1.0)
    # MAVLink body FRD: positive = nose to starboard = clockwise = minus the paper's tau_theta.
    controls[CONTROL_YAW_TORQUE] = _clamp(-cmd.yaw_torque_n_m / YAW_TORQUE_SCALE_N_M, -1.0, 1.0)
    controls[CONTROL_DEPTH] = _clamp(cmd.depth_cmd_m / DEPTH_SCALE_M, 0.0, 1.0)
    controls[CONTROL_FRAME_COUNTER] = float(frame_counter)
    flags = LOCKSTEP_FLAG if lockstep else 0
    if session_start is not None:
        controls[CONTROL_SESSION_ID] = float(session_start)
        flags |= SESSION_START_FLAG
    msg = mavlink.MAVLink_hil_actuator_controls_message(
        time_usec=time_usec,
        controls=controls,
        mode=base_mode & 0xFF,
        flags=flags,
    )
    return _pack(mav, msg)


def decode_actuator_command(msg: MAVLinkMessage) -> tuple[ActuatorCommand, int, bool]:
    """HIL_ACTUATOR_CONTROLS -> (ActuatorCommand, frame_counter, lockstep).

    Controls are clamped to the contract's ranges. Raises :class:`NonFiniteControlError` when a
    used control (0, 1, 2, 15) is NaN or infinite, :class:`CodecError` for another message type
    or a frame counter that is not an integer in [0, 2^24].
    """
    if msg.get_msgId() != MSG_ID_HIL_ACTUATOR_CONTROLS:
        raise CodecError(f"expected HIL_ACTUATOR_CONTROLS, got {msg.get_type()}")
    controls = msg.controls
    used = (
        controls[CONTROL_THRUST],
        controls[CONTROL_YAW_TORQUE],
        controls[CONTROL_DEPTH],
        controls[CONTROL_FRAME_COUNTER],
    )
    if not all(math.isfinite(v) for v in used):
        raise NonFiniteControlError(f"non-finite control in {list(used)} (controls 0, 1, 2, 15)")
    counter_f = float(controls[CONTROL_FRAME_COUNTER])
    if counter_f != int(counter_f) or not 0 <= counter_f <= FRAME_COUNTER_MAX:
        raise CodecError(f"frame counter controls[15] = {counter_f!r} is not an integer in [0, 2^24]")
    cmd = ActuatorCommand(
        thrust_n=_clamp(float(controls[CONTROL_THRUST]), 0.0, 1.0) * THRUST_SCALE_N,
        yaw_torque_n_m=-_clamp(float(controls[CONTROL_YAW_TORQUE]), -1.0, 1.0) * YAW_TORQUE_SCALE_N_M,
        depth_cmd_m=_clamp(float(controls[CONTROL_DEPTH]), 0.0, 1.0) * DEPTH_SCALE_M,
    )
    return cmd, int(counter_f), bool(msg.flags & LOCKSTEP_FLAG)


# --- session start / acknowledgement ------------------------------------------------------------------
def decode_session_start(msg: MAVLinkMessage) -> int | None:
    """The session id a HIL_ACTUATOR_CONTROLS starts; None without :data:`SESSION_START_FLAG` (or
    for another message). Raises :class:`CodecError` when the flag is set but
    controls[CONTROL_SESSION_ID] is not an integer in [1, 2^24]."""
    if msg.get_msgId() != MSG_ID_HIL_ACTUATOR_CONTROLS or not int(msg.flags) & SESSION_START_FLAG:
        return None
    value = float(msg.controls[CONTROL_SESSION_ID])
    if not math.isfinite(value) or value != int(value) or not 1 <= value <= SESSION_ID_MAX:
        raise CodecError(
            f"session start with controls[{CONTROL_SESSION_ID}] = {value!r}: not a session id in [1, 2^24]"
        )
    return int(value)


def encode_session_ack(
    session_id: int, *, mav: MAVLink, target_system: int, target_component: int,
    result: int = mavlink.MAV_RESULT_ACCEPTED,
) -> bytes:
    """One packed COMMAND_ACK for a session start: ``result_param2`` echoes the session id, so a
    stale acknowledgement (of an earlier session) cannot be mistaken for this one's."""
    _check_session_id(session_id)
    msg = mavlink.MAVLink_command_ack_message(
        SESSION_START_COMMAND, result, 0, session_id, target_system, target_component
    )
    return _pack(mav, msg)


def decode_session_ack(msg: MAVLinkMessage) -> tuple[int, int] | None:
    """(session id, MAV_RESULT) of a session-start COMMAND_ACK; None for any other message."""
    if msg.get_msgId() != MSG_ID_COMMAND_ACK or msg.command != SESSION_START_COMMAND:
        return None
    return int(msg.result_param2), int(msg.result)


def _check_session_id(session_id: int) -> None:
    if isinstance(session_id, bool) or not isinstance(session_id, int) or not 1 <= session_id <= SESSION_ID_MAX:
        raise ValueError(f"session_id must be an integer in [1, {SESSION_ID_MAX}], got {session_id!r}")


# --- datagram parsing ---------------------------------------------------------------------------
class ParsedDatagram(NamedTuple):
    messages: list[MAVLinkMessage]  # the well-formed messages, in order (unknown ids included)
    errors: list[str]  # what was wrong with the rest (bad CRC, garbage, truncated packet)
    unparsed_bytes: int = 0  # left unparsed because ``max_frames`` was reached (not an error)


def new_parser() -> MAVLink:
    """A MAVLink instance for :func:`parse_datagram` (robust: bad bytes become errors, not raises)."""
    mav = MAVLink(None)
    mav.robust_parsing = True
    return mav


def parse_datagram(parser: MAVLink, datagram: bytes, *, max_frames: int | None = None) -> ParsedDatagram:
    """Split one UDP datagram into MAVLink messages; never raises on bad input.

    A datagram is a complete unit: any bytes left incomplete at its end are a truncated packet,
    reported as an error and discarded, so they cannot corrupt the parse of the next datagram.
    Messages with ids outside the dialect come back as ``MAVLink_unknown`` (type ``UNKNOWN_<id>``).

    ``max_frames`` bounds the work one datagram can cause (a 64 KB datagram holds ~4,700 small
    frames): parsing stops after that many frames (good or bad) and the rest of the datagram is
    not parsed at all; its size is returned as ``unparsed_bytes`` for the caller to count.
    """
    _reset_parser(parser)
    messages: list[MAVLinkMessage] = []
    errors: list[str] = []
    limit = max_frames if max_frames is not None else len(datagram) + 1  # a frame is >= 1 byte
    unparsed = 0
    try:
        # parse_buffer's own loop (parse_char(data), then parse_char(b"") until None), bounded.
        parsed = []
        msg = parser.parse_char(datagram)
        while msg is not None:
            parsed.append(msg)
            if len(parsed) >= limit:
                unparsed = parser.buf_len()
                break
            msg = parser.parse_char(b"")
    except Exception as exc:  # pymavlink raises several types on malformed input
        parsed = []
        errors.append(f"unparsable: {exc}")
    for msg in parsed:
        if isinstance(msg, mavlink.MAVLink_bad_data):
            errors.append(f"bad data ({msg.reason}, {len(msg.data)} bytes)")
        else:
            messages.append(msg)
    leftover = parser.buf_len()
    if leftover and not unparsed:
        errors.append(f"truncated packet ({leftover} bytes at the end of the datagram)")
    _reset_parser(parser)
    return ParsedDatagram(messages, errors, unparsed)


def _reset_parser(parser: MAVLink) -> None:
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mavlink.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False
