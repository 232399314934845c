"""MAVLink telemetry built from the :class:`~autopilot.service.vehicle_state.VehicleState`.

Pure functions: state in, message object out (None when there is nothing honest to say yet,
e.g. no position before the first fix). Packing (sequence numbers, system id) is the link's.

Frames and conventions:

- positions and velocities are the particle filter's ESTIMATE; lat/lon via the map's
  georeference; LOCAL_POSITION_NED has its origin at the map's local (0, 0), x = north,
  y = east, z = depth (down);
- LOCAL_POSITION_NED_COV: the same estimate with the filter's 2x2 horizontal covariance (the
  particles' weighted covariance of east/north, swapped into NED: x = north, y = east); the other
  entries of the 9x9 upper triangle are NaN (not estimated); ``time_usec`` = simulation time of
  the frame the estimate belongs to, ``estimator_type`` = MAV_ESTIMATOR_TYPE_AUTOPILOT;
- yaw = pi/2 - theta (MAVLink: from north, clockwise; the paper: from east, counter-clockwise);
- altitude = -depth (the sea surface is MSL 0 and home is at the surface), as ArduSub reports;
- NAV_CONTROLLER_OUTPUT.alt_error = target altitude - altitude = depth - commanded depth (ArduSub);
- SYS_STATUS sensor bits (present / enabled / healthy):
  3D_ACCEL, 3D_GYRO = IMU data fresh and finite; 3D_MAG = compass fresh; ABSOLUTE_PRESSURE =
  depth sensor fresh; GPS = a fix in the last second (so unhealthy below the surface, as on any
  AUV); PROXIMITY = the down-looking sonar returned in the last 5 s (MAVLink has no sonar bit;
  LASER_POSITION means a laser positioning system, PROXIMITY a range sensor); AHRS = the
  localizer is healthy (NavEstimate.localised); XY_POSITION_CONTROL / YAW_POSITION enabled while
  a route is followed, healthy when localised; Z_ALTITUDE_CONTROL enabled when armed, healthy
  with fresh depth; MOTOR_OUTPUTS = the simulator consumes actuator frames; PREARM_CHECK =
  arming would be accepted. While the simulator link is lost every health bit is cleared.
- ESTIMATOR_STATUS: pos_horiz_accuracy = the particle spread (2 sigma of the cloud, m);
  pos_horiz_ratio = spread / not-localised threshold (> 1 = failing); flags: ATTITUDE once
  the filter has a pose, VELOCITY_HORIZ and POS_HORIZ_ABS only while localised (absolute:
  the map is georeferenced), POS_VERT_ABS with fresh depth.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

from autopilot.service.commander import Mode
from autopilot.service.vehicle_state import VehicleState
from mission.bathymetry import BathymetryMap
from mission.mission_protocol import mission_current_message

STATUSTEXT_LEN = 50
UINT16_MAX = 65535
INT16_MAX = 32767

CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    # Missions travel as MISSION_ITEM_INT (MAVSDK will not even connect without this bit).
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
)

_S = mavlink  # short alias for the sensor bit names below
SENSORS_PRESENT = (
    _S.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | _S.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | _S.MAV_SYS_STATUS_SENSOR_3D_MAG
    | _S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | _S.MAV_SYS_STATUS_SENSOR_GPS
    | _S.MAV_SYS_STATUS_SENSOR_PROXIMITY
    | _S.MAV_SYS_STATUS_AHRS
    | _S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | _S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | _S.MAV_SYS_STATUS_PREARM_CHECK
)
POSITION_TARGET_TYPE_MASK = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)


def _clamp_int(value: float, lo: int, hi: int) -> int:
    if not math.isfinite(value):
        return lo if value < 0 else hi
    return min(hi, max(lo, int(round(value))))


def _degE7(value_deg: float) -> int:
    return _clamp_int(value_deg * 1e7, -(2**31), 2**31 - 1)


def yaw_rad(theta_rad: float) -> float:
    """MAVLink yaw (from north, clockwise, [-pi, pi)) of the paper's heading."""
    return (math.pi / 2.0 - theta_rad + math.pi) % (2.0 * math.pi) - math.pi


def heading_deg(theta_rad: float) -> float:
    """Compass heading in [0, 360)."""
    return math.degrees(math.pi / 2.0 - theta_rad) % 360.0


def _ground_velocity_ne(state: VehicleState) -> tuple[float, float]:
    est = state.estimate
    assert est is not None
    c, s = math.cos(est.theta_rad), math.sin(est.theta_rad)
    east = c * est.u_m_s - s * est.v_m_s
    north = s * est.u_m_s + c * est.v_m_s
    return north, east


def _depth(state: VehicleState) -> float:
    return state.depth_m if math.isfinite(state.depth_m) else 0.0


# --- identity -------------------------------------------------------------------------------------
def heartbeat(state: VehicleState, bathy: BathymetryMap) -> mavlink.MAVLink_message:
    """ArduSub's HEARTBEAT (GCS_MAVLINK_Sub::base_mode): MAV_AUTOPILOT_ARDUPILOTMEGA with
    MAV_TYPE_SUBMARINE, which is what ground stations key on to name ArduSub's mode numbers
    (QGroundControl's ArduSub plugin, MAVProxy's mode_mapping_sub, MAVSDK's ArduPilot table).

    base_mode as ArduSub builds it: STABILIZE and MANUAL_INPUT always (every ArduSub mode has
    stick mixing), GUIDED in AUTO and GUIDED (ArduPilot never sets AUTO_ENABLED: that flag means
    "finds its own goals"), SAFETY_ARMED when armed, CUSTOM_MODE always. system_status STANDBY
    disarmed, ACTIVE armed, CRITICAL while a failsafe holds (the simulator link lost).
    """
    base = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
            | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
    if state.armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    if state.mode in (Mode.GUIDED, Mode.AUTO):
        base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    if state.sim_lost:
        status = mavlink.MAV_STATE_CRITICAL
    elif state.armed:
        status = mavlink.MAV_STATE_ACTIVE
    else:
        status = mavlink.MAV_STATE_STANDBY
    return mavlink.MAVLink_heartbeat_message(
        type=mavlink.MAV_TYPE_SUBMARINE,
        autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode=base,
        custom_mode=int(state.mode),
        system_status=status,
        mavlink_version=3,
    )


def software_version() -> int:
    """flight_sw_version: major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE."""
    try:
        from importlib.metadata import version

        parts = [int(p) for p in version("lauv-terrain-nav").split(".")[:3]]
    except Exception:  # noqa: BLE001 - not installed (running from a checkout)
        parts = [0, 1, 0]
    parts += [0] * (3 - len(parts))
    return (parts[0] << 24) | (parts[1] << 16) | (parts[2] << 8) | mavlink.FIRMWARE_VERSION_TYPE_DEV


def autopilot_version(state: VehicleState, bathy: BathymetryMap) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_autopilot_version_message(
        capabilities=CAPABILITIES,
        flight_sw_version=software_version(),
        middleware_sw_version=0,
        os_sw_version=0,
        board_version=0,
        flight_custom_version=[0] * 8,
        middleware_custom_version=[0] * 8,
        os_custom_version=[0] * 8,
        vendor_id=0,
        product_id=0,
        uid=state.sysid,
        uid2=[0] * 18,
    )


# --- status ---------------------------------------------------------------------------------------
def sensor_bits(state: VehicleState) -> tuple[int, int, int]:
    """(present, enabled, healthy) SYS_STATUS bitmasks."""
    h = state.health
    enabled = (
        _S.MAV_SYS_STATUS_SENSOR_3D_ACCEL
        | _S.MAV_SYS_STATUS_SENSOR_3D_GYRO
        | _S.MAV_SYS_STATUS_SENSOR_3D_MAG
        | _S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
        | _S.MAV_SYS_STATUS_SENSOR_GPS
        | _S.MAV_SYS_STATUS_SENSOR_PROXIMITY
        | _S.MAV_SYS_STATUS_AHRS
        | _S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        | _S.MAV_SYS_STATUS_PREARM_CHECK
    )
    if state.following:
        enabled |= _S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | _S.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    if state.armed:
        enabled |= _S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    healthy = 0
    if not state.sim_lost:
        for ok, bits in (
            (h.imu, _S.MAV_SYS_STATUS_SENSOR_3D_ACCEL | _S.MAV_SYS_STATUS_SENSOR_3D_GYRO),
            (h.compass, _S.MAV_SYS_STATUS_SENSOR_3D_MAG),
            (h.pressure, _S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | _S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL),
            (h.gps, _S.MAV_SYS_STATUS_SENSOR_GPS),
            (h.sonar, _S.MAV_SYS_STATUS_SENSOR_PROXIMITY),
            (
                h.localised,
                _S.MAV_SYS_STATUS_AHRS
                | _S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
                | _S.MAV_SYS_STATUS_SENSOR_YAW_POSITION,
            ),
            (h.motors, _S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS),
            (h.prearm_ok, _S.MAV_SYS_STATUS_PREARM_CHECK),
        ):
            if ok:
                healthy |= bits
    # GEOFENCE is healthy while no fence is breached (ArduPilot's AP_Fence health): with no fence
    # it is neither present nor enabled but healthy, as ArduPilot reports it; MAVProxy, which reads
    # the bit for ArduPilot vehicles, says "fence breach" when it is not. With FENCE_ENABLE = 1 it
    # is present and enabled too, and healthy unless a fence (depth, altitude, horizontal; not the
    # time limit) is breached.
    env = state.envelope
    present = SENSORS_PRESENT
    healthy &= SENSORS_PRESENT
    if env.fence_enabled:
        present |= _S.MAV_SYS_STATUS_GEOFENCE
        enabled |= _S.MAV_SYS_STATUS_GEOFENCE
    if not env.fence_breached:
        healthy |= _S.MAV_SYS_STATUS_GEOFENCE
    return present, enabled, healthy


def sys_status(state: VehicleState, bathy: BathymetryMap) -> mavlink.MAVLink_message:
    present, enabled, healthy = sensor_bits(state)
    frames = max(state.sim_frames + state.sim_retransmissions, 1)
    return mavlink.MAVLink_sys_status_message(
        onboard_control_sensors_present=present,
        onboard_control_sensors_enabled=enabled,
        onboard_control_sensors_health=healthy,
        load=0,
        voltage_battery=UINT16_MAX,  # no battery model
        current_battery=-1,
        battery_remaining=-1,
        # Simulator link quality: retransmitted actuator frames per 10 000 (centi-percent).
        drop_rate_comm=_clamp_int(10000 * state.sim_retransmissions / frames, 0, 10000),
        errors_comm=_clamp_int(state.comm_errors, 0, UINT16_MAX),
        # MAVLink signing refusals since start (docs/autopilot.md, "Signing"): unsigned, bad
        # signature, replayed; saturating at 65535 like errors_comm.
        errors_count1=_clamp_int(state.signing_refused[0], 0, UINT16_MAX),
        errors_count2=_clamp_int(state.signing_refused[1], 0, UINT16_MAX),
        errors_count3=_clamp_int(state.signing_refused[2], 0, UINT16_MAX),
        errors_count4=0,
    )


def system_time(state: VehicleState, bathy: BathymetryMap, *, wall_time_s: float) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_system_time_message(
        time_unix_usec=int(wall_time_s * 1e6), time_boot_ms=state.time_boot_ms
    )


def statustexts(severity: int, text: str, chunk_id: int) -> list[mavlink.MAVLink_message]:
    """STATUSTEXT, split into 50-character chunks sharing ``chunk_id`` when longer (MAVLink 2)."""
    data = text.encode("ascii", errors="replace")
    if len(data) <= STATUSTEXT_LEN:
        return [mavlink.MAVLink_statustext_message(severity=severity, text=data, id=0, chunk_seq=0)]
    chunks = [data[i : i + STATUSTEXT_LEN] for i in range(0, len(data), STATUSTEXT_LEN)]
    return [
        mavlink.MAVLink_statustext_message(severity=severity, text=c, id=chunk_id & 0xFFFF, chunk_seq=i)
        for i, c in enumerate(chunks[:256])
    ]


# --- navigation -----------------------------------------------------------------------------------
def attitude(state: VehicleState, bathy: BathymetryMap) -> mavlink.MAVLink_message | None:
    est = state.estimate
    if est is None:
        return None
    return mavlink.MAVLink_attitude_message(
        time_boot_ms=state.time_boot_ms,
        roll=0.0,
        pitch=0.0,  # 3-DOF vehicle: no roll or pitch
        yaw=yaw_rad(est.theta_rad),
        rollspeed=0.0,
        pitchspeed=0.0,
        yawspeed=-state.yaw_rate_rad_s,
    )


def global_position_int(state: VehicleState, bathy: BathymetryMap) -> mavlink.MAVLink_message | None:
    est = state.estimate
    if est is None:
        return None
    lat, lon = bathy.to_geodetic(est.east_m, est.north_m)
    vn, ve = _ground_velocity_ne(state)
    alt_mm = _clamp_int(-_depth(state) * 1000.0, -(2**31), 2**31 - 1)
    return mavlink.MAVLink_global_position_int_message(
        time_boot_ms=state.time_boot_ms,
        lat=_degE7(float(lat)),
        lon=_degE7(float(lon)),
        alt=alt_mm,
        relative_alt=alt_mm,  # home is at the surface
        vx=_clamp_int(vn * 100.0, -INT16_MAX, INT16_MAX),
        vy=_clamp_int(ve * 100.0, -INT16_MAX, INT16_MAX),
        vz=_clamp_int(state.depth_rate_m_s * 100.0, -INT16_MAX, INT16_MAX),
        hdg=_clamp_int(heading_deg(est.theta_rad) * 100.0, 0, 35999),
    )


def local_position_ned(state: VehicleState, bathy: BathymetryMap) -> mavlink.MAVLink_message | None:
    est = state.estimate
    if est is None:
        return None
    vn, ve = _ground_velocity_ne(state)
    return mavlink.MAVLink_local_position_ned_message(
        time_boot_ms=state.time_boot_ms,
        x=est.north_m,
        y=est.east_m,
        z=_depth(state),
        vx=vn,
        vy=ve,
        vz=state.depth_rate_m_s,
    )


COV_SIZE = 9  # LOCAL_POSITION_NED_COV: states x, y, z, vx, vy, vz, ax, ay, az


def cov_index(row: int, col: int) -> int:
    """Index of (row, col), row <= col, in the row-major upper triangle of a 9x9 matrix (the
    layout of LOCAL_POSITION_NED_COV.covariance: row 0 is entries 0-8, row 1 entries 9-16, ...)."""
    if not 0 <= row <= col < COV_SIZE:
        raise ValueError(f"(row, col) = ({row}, {col}) is not in the 9x9 upper triangle")
    return row * COV_SIZE - row * (row - 1) // 2 + (col - row)


def local_position_ned_cov(state: VehicleState, bathy: BathymetryMap) -> mavlink.MAVLink_message | None:
    est = state.estimate
    if est is None:
        return None
    vn, ve = _ground_velocity_ne(state)
    cov_en = est.covariance_en_m2  # [[var_e, cov_en], [cov_en, var_n]]
    cov = [math.nan] * (COV_SIZE * (COV_SIZE + 1) // 2)
    cov[cov_index(0, 0)] = float(cov_en[1][1])  # x = north
    cov[cov_index(0, 1)] = float(cov_en[0][1])  # north-east (symmetric)
    cov[cov_index(1, 1)] = float(cov_en[0][0])  # y = east
    return mavlink.MAVLink_local_position_ned_cov_message(
        time_usec=state.sim_time_us,
        estimator_type=mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT,
        x=est.north_m,
        y=est.east_m,
        z=_depth(state),
        vx=vn,
        vy=ve,
        vz=state.depth_rate_m_s,
        ax=math.nan,  # not estimated (the filter's state has no acceleration)
        ay=math.nan,
        az=math.nan,
        covariance=cov,
    )


def vfr_hud(state: VehicleState, bathy: BathymetryMap) -> mavlink.MAVLink_message | None:
    est = state.estimate
    if est is None:
        return None
    vn, ve = _ground_velocity_ne(state)
    thrust = state.command.thrust_n if state.command is not None else 0.0
    return mavlink.MAVLink_vfr_hud_message(
        airspeed=est.u_m_s,  # speed through the water (surge), as ArduSub
        groundspeed=math.hypot(vn, ve),
        heading=_clamp_int(heading_deg(est.theta_rad), 0, 359),
        throttle=_clamp_int(100.0 * thrust / state.max_thrust_n, 0, 100),
        alt=-_depth(state),
        climb=-state.depth_rate_m_s,
    )


def nav_controller_output(state: VehicleState, bathy: BathymetryMap) -> mavlink.MAVLink_message | None:
    g, est = state.guidance, state.estimate
    if g is None or est is None or not state.following:
        return None
    wp = state.active_waypoint_en_m
    if wp is not None:
        target_bearing = math.degrees(math.atan2(wp[0] - est.east_m, wp[1] - est.north_m)) % 360.0
    else:
        target_bearing = heading_deg(g.desired_theta_rad)
    return mavlink.MAVLink_nav_controller_output_message(
        nav_roll=0.0,
        nav_pitch=0.0,
        nav_bearing=_clamp_int(heading_deg(g.desired_theta_rad), 0, 359),
        target_bearing=_clamp_int(target_bearing, 0, 359),
        wp_dist=_clamp_int(g.distance_to_waypoint_m, 0, UINT16_MAX),
        alt_error=_depth(state) - state.depth_cmd_m,
        aspd_error=g.desired_speed_m_s - est.u_m_s,
        xtrack_error=g.cross_track_m,
    )


def position_target_global_int(state: VehicleState, bathy: BathymetryMap) -> mavlink.MAVLink_message | None:
    wp = state.active_waypoint_en_m
    if wp is None or not state.following:
        return None
    lat, lon = bathy.to_geodetic(wp[0], wp[1])
    return mavlink.MAVLink_position_target_global_int_message(
        time_boot_ms=state.time_boot_ms,
        coordinate_frame=mavlink.MAV_FRAME_GLOBAL_INT,  # altitude above MSL = the sea surface
        type_mask=POSITION_TARGET_TYPE_MASK,
        lat_int=_degE7(float(lat)),
        lon_int=_degE7(float(lon)),
        alt=-state.depth_cmd_m,
        vx=0.0, vy=0.0, vz=0.0, afx=0.0, afy=0.0, afz=0.0, yaw=0.0, yaw_rate=0.0,
    )


def estimator_status(state: VehicleState, bathy: BathymetryMap) -> mavlink.MAVLink_message | None:
    est = state.estimate
    if est is None:
        return None
    flags = mavlink.ESTIMATOR_ATTITUDE
    if est.localised and not state.sim_lost:
        flags |= mavlink.ESTIMATOR_VELOCITY_HORIZ | mavlink.ESTIMATOR_POS_HORIZ_ABS
    if state.health.pressure:
        flags |= mavlink.ESTIMATOR_POS_VERT_ABS
    threshold = state.not_localised_spread_m
    return mavlink.MAVLink_estimator_status_message(
        time_usec=state.sim_time_us,
        flags=flags,
        vel_ratio=0.0,
        pos_horiz_ratio=est.spread_m / threshold,
        pos_vert_ratio=0.0,
        mag_ratio=0.0,
        hagl_ratio=0.0,
        tas_ratio=0.0,
        pos_horiz_accuracy=est.spread_m,
        pos_vert_accuracy=0.0,
    )


def distance_sensor(state: VehicleState, bathy: BathymetryMap) -> mavlink.MAVLink_message | None:
    if state.sonar_max_cm == 0:  # nothing received from the sonar yet
        return None
    r = state.sonar_range_m
    has_return = math.isfinite(r)
    return mavlink.MAVLink_distance_sensor_message(
        time_boot_ms=state.time_boot_ms,
        min_distance=state.sonar_min_cm,
        max_distance=state.sonar_max_cm,
        current_distance=_clamp_int(r * 100.0, 0, UINT16_MAX - 1) if has_return else UINT16_MAX,
        type=mavlink.MAV_DISTANCE_SENSOR_ULTRASOUND,
        id=0,
        orientation=mavlink.MAV_SENSOR_ROTATION_PITCH_270,  # looking down
        covariance=state.sonar_covariance,
        horizontal_fov=0.0,
        vertical_fov=0.0,
        quaternion=[0.0, 0.0, 0.0, 0.0],
        signal_quality=100 if has_return else 1,
    )


def scaled_pressure(state: VehicleState, bathy: BathymetryMap) -> mavlink.MAVLink_message | None:
    if not math.isfinite(state.pressure_hpa):
        return None
    temp = state.temperature_c if math.isfinite(state.temperature_c) else 0.0
    return mavlink.MAVLink_scaled_pressure_message(
        time_boot_ms=state.time_boot_ms,
        press_abs=state.pressure_hpa,
        press_diff=0.0,
        temperature=_clamp_int(temp * 100.0, -INT16_MAX, INT16_MAX),
        temperature_press_diff=0,
    )


def mission_current(state: VehicleState, bathy: BathymetryMap) -> mavlink.MAVLink_message:
    """MISSION_CURRENT with the MAVLink 2 extensions total, mission_state, mission_mode and
    mission_id (= the plan's opaque_id)."""
    return mission_current_message(
        seq=_clamp_int(state.mission_seq, 0, UINT16_MAX), total=_clamp_int(state.mission_total, 0, UINT16_MAX),
        mission_state=state.mission_state, mission_mode=state.mission_mode, mission_id=state.mission_id & 0xFFFFFFFF,
    )


def mission_item_reached(seq: int) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_mission_item_reached_message(seq=_clamp_int(seq, 0, UINT16_MAX))


def home_position(state: VehicleState, bathy: BathymetryMap) -> mavlink.MAVLink_message | None:
    if state.home_en_m is None:
        return None
    east, north = state.home_en_m
    lat, lon = bathy.to_geodetic(east, north)
    return mavlink.MAVLink_home_position_message(
        latitude=_degE7(float(lat)),
        longitude=_degE7(float(lon)),
        altitude=0,  # the sea surface
        x=north,
        y=east,
        z=0.0,
        q=[1.0, 0.0, 0.0, 0.0],
        approach_x=0.0,
        approach_y=0.0,
        approach_z=0.0,
        time_usec=state.sim_time_us,
    )


# --- PROTOCOL_VERSION (300) ----------------------------------------------------------------------
class ProtocolVersionMessage(mavlink.MAVLink_message):
    """PROTOCOL_VERSION, the answer to MAV_CMD_REQUEST_PROTOCOL_VERSION (the MAVLink version
    handshake). pymavlink 2.4.50's dialects lack it (it is in minimal.xml of later releases), so
    it is defined here with the wire layout of the MAVLink definition (id 300, CRC extra 217:
    uint16 version, min_version, max_version, uint8[8] spec_version_hash, library_version_hash)
    and registered with the dialect, so that our own parsers (tlog readers, tests) decode it."""

    id = 300
    msgname = "PROTOCOL_VERSION"
    fieldnames = ["version", "min_version", "max_version", "spec_version_hash", "library_version_hash"]
    ordered_fieldnames = fieldnames
    fieldtypes = ["uint16_t", "uint16_t", "uint16_t", "uint8_t", "uint8_t"]
    fielddisplays_by_name: dict = {}
    fieldenums_by_name: dict = {}
    fieldunits_by_name: dict = {}
    native_format = bytearray(b"<HHHBB")
    orders = [0, 1, 2, 3, 4]
    lengths = [1, 1, 1, 8, 8]
    array_lengths = [0, 0, 0, 8, 8]
    crc_extra = 217
    unpacker = struct.Struct("<HHH8B8B")
    instance_field = None
    instance_offset = -1

    def __init__(self, version: int, min_version: int, max_version: int, spec_version_hash, library_version_hash) -> None:
        mavlink.MAVLink_message.__init__(self, ProtocolVersionMessage.id, ProtocolVersionMessage.msgname)
        self._fieldnames = ProtocolVersionMessage.fieldnames
        self._instance_field = None
        self._instance_offset = -1
        self.version = version
        self.min_version = min_version
        self.max_version = max_version
        self.spec_version_hash = list(spec_version_hash)
        self.library_version_hash = list(library_version_hash)

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        payload = self.unpacker.pack(self.version, self.min_version, self.max_version,
                                     *self.spec_version_hash, *self.library_version_hash)
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)


mavlink.mavlink_map.setdefault(ProtocolVersionMessage.id, ProtocolVersionMessage)


def protocol_version_message() -> ProtocolVersionMessage:
    """MAVLink 2 (200) spoken, MAVLink 1 (100) understood; no definition hashes (zeros, which the
    spec allows when they are unknown)."""
    return ProtocolVersionMessage(200, 100, 200, bytes(8), bytes(8))


# --- NAMED_VALUE_FLOAT: the navigation state, for a GCS to plot ---------------------------------------
# Names (10 characters at most) and what they are; ArduSub sends NAMED_VALUE_FLOAT for its own
# extra values the same way (QGroundControl and MAVProxy graph them by name).
NAMED_VALUES = {
    "NAV_SPREAD": "the filter's 2-sigma horizontal spread, m",
    "NAV_ESS": "effective sample size, fraction of the particles",
    "NAV_NIS": "window mean of the normalised innovation squared (NaN until enough pings)",
    "SEAFLOOR": "measured seafloor depth (vehicle depth + sonar range), m; NaN without a return",
    "MAP_DEPTH": "the map's depth under the estimate, m; NaN off the map",
}


def fence_status(state: VehicleState, bathy: BathymetryMap) -> mavlink.MAVLink_message | None:
    """FENCE_STATUS while a fence is enabled (None otherwise, as ArduPilot sends it only then):
    breach_status 1 while a fence is breached, breach_count the episodes since start, breach_type
    the latest's FENCE_BREACH (MINALT for the depth fence and ENV_MIN_ALT, BOUNDARY for the
    horizontal fences), breach_time its time_boot_ms; breach_mitigation NONE when FENCE_ACTION only
    reports, UNKNOWN otherwise (the action is not one MAVLink's FENCE_MITIGATE names)."""
    env = state.envelope
    if not env.fence_enabled:
        return None
    breach_ms = 0 if not math.isfinite(env.breach_time_s) else int(env.breach_time_s * 1000) & 0xFFFFFFFF
    return mavlink.MAVLink_fence_status_message(
        breach_status=1 if env.fence_breached else 0,
        breach_count=_clamp_int(env.breach_count, 0, UINT16_MAX),
        breach_type=int(env.breach_type),
        breach_time=breach_ms,
        breach_mitigation=mavlink.FENCE_MITIGATE_NONE if state.fence_action == 0 else mavlink.FENCE_MITIGATE_UNKNOWN,
    )


def named_values(state: VehicleState, bathy: BathymetryMap) -> list[mavlink.MAVLink_message]:
    est = state.estimate
    if est is None:
        return []
    seafloor = state.depth_m + state.sonar_range_m if math.isfinite(state.sonar_range_m) else math.nan
    map_depth = float(bathy.depth_at(est.east_m, est.north_m))
    values = (("NAV_SPREAD", est.spread_m), ("NAV_ESS", est.ess_fraction), ("NAV_NIS", est.nis_mean),
              ("SEAFLOOR", seafloor), ("MAP_DEPTH", map_depth))
    return [mavlink.MAVLink_named_value_float_message(state.time_boot_ms, name.encode(), float(value))
            for name, value in values]


Builder = Callable[[VehicleState, BathymetryMap], "mavlink.MAVLink_message | list[mavlink.MAVLink_message] | None"]

BUILDERS: dict[int, Builder] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: heartbeat,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: sys_status,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: attitude,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: global_position_int,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: local_position_ned,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED_COV: local_position_ned_cov,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: vfr_hud,
    mavlink.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT: nav_controller_output,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT: position_target_global_int,
    mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS: estimator_status,
    mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR: distance_sensor,
    mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE: scaled_pressure,
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: mission_current,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: home_position,
    mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: autopilot_version,
    mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: named_values,  # several messages, one per name
    mavlink.MAVLINK_MSG_ID_FENCE_STATUS: fence_status,
}
# SYSTEM_TIME needs the wall clock; the service binds it (see service.py).
