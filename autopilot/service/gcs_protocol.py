"""What each ground-station message does (sans-I/O): messages in, replies and actions out.

:class:`GcsProtocol` decodes and validates; the vehicle behind it is a :class:`VehicleControl`
(the service). Replies are returned, never sent, so the whole protocol runs in memory in tests.

Addressing: a message with a ``target_system`` other than ours or 0 (broadcast) is ignored, as
is one for a ``target_component`` other than 1 (the autopilot) or 0.

Commands (COMMAND_LONG, and COMMAND_INT with x/y in degE7), each answered by one COMMAND_ACK
to the sender:

=====  ==============================  ============================================================
400    COMPONENT_ARM_DISARM            p1 1 arm / 0 disarm; p2 21196 forces; TEMPORARILY_REJECTED
                                       while the pre-arm check fails
176    DO_SET_MODE                     p1 must have MAV_MODE_FLAG_CUSTOM_MODE_ENABLED; p2 = ArduSub
                                       custom mode (MANUAL 19, GUIDED 4, AUTO 3, SURFACE 9), or PX4
                                       main/sub modes as MAVSDK sends them (p2 main, p3 sub: 4/4
                                       AUTO/MISSION = AUTO, 4/3 AUTO/LOITER = GUIDED; or the packed
                                       (main << 16) | (sub << 24)): commander.decode_mode_request
300    MISSION_START                   p1 first item, p2 last item (0, or < p1: to the end); needs
                                       armed (else TEMPORARILY_REJECTED) and a mission (else DENIED);
                                       switches to AUTO
224    DO_SET_MISSION_CURRENT          p1 = seq (-1 = the current one): ACK + MISSION_CURRENT;
                                       FAILED (as its spec says) for an item that does not exist
20     NAV_RETURN_TO_LAUNCH            GUIDED goal at home at the commanded depth
512    REQUEST_MESSAGE                 p1 = message id: ACK then the message
520    REQUEST_AUTOPILOT_CAPABILITIES  p1 = 1: ACK then AUTOPILOT_VERSION (deprecated form)
511    SET_MESSAGE_INTERVAL            p1 = id, p2 = us (0 default, -1 off), for the sender's link
192    DO_REPOSITION                   goal at x/y (lat/lon), z = altitude (-depth; NaN = NAV_DEPTH);
                                       p2 bit 0 switches to GUIDED; DENIED for a goal that cannot be
                                       flown (STATUSTEXT says why), TEMPORARILY_REJECTED outside GUIDED
21     NAV_LAND                        ArduSub's surfacing: mode SURFACE (position ignored, as ArduSub)
193    DO_PAUSE_CONTINUE               p1 0 pause (hold: zero thrust at the commanded depth; an AUTO
                                       mission is PAUSED), 1 continue; GUIDED or AUTO only (else DENIED)
178    DO_CHANGE_SPEED                 p1 speed type 0/1 (through the water), p2 m/s: the route being
                                       flown and later ones (-1 no change, -2 back to the default)
246    PREFLIGHT_REBOOT_SHUTDOWN       p1 1 reboot (the process restarts itself), 2 shutdown (exits);
                                       disarmed only (else FAILED, as ArduPilot)
519    REQUEST_PROTOCOL_VERSION        p1 = 1: ACK then PROTOCOL_VERSION (MAVLink 2.0)
other  -                               UNSUPPORTED
=====  ==============================  ============================================================

A used parameter that is NaN or out of range -> DENIED (pymavlink 2.4.50's common dialect has
no MAV_RESULT_INVALID); an optional one that is NaN takes its default (the MAV_CMD convention:
MAVSDK sends NaN for the parameters it does not use, e.g. ARM_DISARM's param2). Also: SET_MODE
(acked as DO_SET_MODE, as ArduPilot does), SET_POSITION_TARGET_GLOBAL_INT / _LOCAL_NED (GUIDED
goals; no ACK exists, so a refusal is a STATUSTEXT and the previous goal is kept),
MANUAL_CONTROL, PARAM_*, HEARTBEAT (GCS liveness), REQUEST_DATA_STREAM (ArduPilot's stream groups
onto this peer's message intervals: ``streams.DATA_STREAM_MESSAGES``; no ACK, as ArduPilot),
MISSION_SET_CURRENT (answered with a MISSION_CURRENT broadcast, or a STATUSTEXT if the item does
not exist). The mission transfer messages (MISSION_COUNT, _ITEM(_INT), _REQUEST(_INT),
_REQUEST_LIST, _ACK, _CLEAR_ALL) never get here: the service routes them to
``mission.mission_protocol.VehicleMissionServer`` together with the datagram's source address,
which with the sender's ids owns a transfer (two ground stations with the same 255/190 on two
ports are two uploaders, the second DENIED: ``docs/missions.md``). Anything else is ignored.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Protocol

from pymavlink.dialects.v20 import common as mavlink

from autopilot.service.commander import ACCEPTED_ENCODINGS, ARM_FORCE_MAGIC, Mode, Outcome, decode_mode_request
from autopilot.service.mavlink_peer import AUTOPILOT_COMPONENT_ID
from autopilot.service.params import ParamProtocol
from autopilot.service.ratelimit import RateLimitedLog
from autopilot.service.telemetry import protocol_version_message

log = logging.getLogger(__name__)

SEV_INFO = mavlink.MAV_SEVERITY_INFO
SEV_WARNING = mavlink.MAV_SEVERITY_WARNING

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = mavlink.MAV_RESULT_DENIED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED

_POS_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
_Z_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
_GLOBAL_FRAMES = (
    mavlink.MAV_FRAME_GLOBAL,
    mavlink.MAV_FRAME_GLOBAL_INT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
)
_REPOSITION_CHANGE_MODE = 1  # MAV_DO_REPOSITION_FLAGS_CHANGE_MODE


class VehicleControl(Protocol):
    """What the protocol can ask of the vehicle (implemented by the service)."""

    sysid: int

    def arm(self, *, force: bool) -> Outcome: ...
    def disarm(self) -> Outcome: ...
    def set_mode(self, number: float) -> Outcome: ...
    @property
    def mode(self) -> Mode: ...
    def set_goal(self, east_m: float, north_m: float, depth_m: float | None) -> str | None:
        """Plan and fly to the goal; None if accepted, else why not (the old goal is kept).
        Paced (navigator.GoalPacing): None also when the goal waits for its plan; a refusal then
        is a STATUSTEXT."""
    def goal_is_current(self, east_m: float, north_m: float, depth_m: float | None) -> bool: ...
    def to_local(self, lat_deg: float, lon_deg: float) -> tuple[float, float]: ...
    def estimate_en_m(self) -> tuple[float, float] | None: ...
    def manual_input(self, x: int, y: int, z: int, r: int) -> None: ...
    def gcs_heartbeat(self) -> None: ...
    def build_message(self, msg_id: int) -> mavlink.MAVLink_message | None | str:
        """The message, None if not available yet, or a reason string if not supported."""
    def set_message_interval(self, peer: object, msg_id: int, interval_us: float) -> str | None: ...
    def mission_start(self, first: int, last: int | None) -> Outcome: ...
    def set_mission_current(self, seq: int) -> str | None:
        """Make ``seq`` (-1 = the current item) the current mission item; None if done, else why not."""
    def mission_current(self) -> mavlink.MAVLink_message:
        """MISSION_CURRENT as it is now."""
    def return_to_launch(self) -> Outcome: ...
    def surface(self) -> Outcome:
        """NAV_LAND: ArduSub's surfacing (mode SURFACE)."""
    def pause_continue(self, *, pause: bool) -> Outcome: ...
    def change_speed(self, speed_m_s: float) -> Outcome:
        """DO_CHANGE_SPEED param2: -1 no change, -2 the default, else the new cruise speed."""
    def power_action(self, action: str) -> Outcome:
        """PREFLIGHT_REBOOT_SHUTDOWN: "reboot" or "shutdown", after the ACK has gone out."""
    def request_data_stream(self, peer: object, stream_id: int, rate_hz: int, start: bool) -> None: ...


@dataclass
class Replies:
    to_sender: list[mavlink.MAVLink_message] = field(default_factory=list)
    broadcast: list[mavlink.MAVLink_message] = field(default_factory=list)
    texts: list[tuple[int, str]] = field(default_factory=list)
    param_list: bool = False  # PARAM_REQUEST_LIST: the service sends the list, paced, to the sender


def _finite(*values: float) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def _is_int(value: float) -> bool:
    return _finite(value) and value == int(value)


class GcsProtocol:
    """Dispatch of ground-station messages (module docstring)."""

    def __init__(self, vehicle: VehicleControl, params: ParamProtocol) -> None:
        self._vehicle = vehicle
        self._params = params
        self._ratelog = RateLimitedLog(log)
        self._handlers = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mavlink.MAVLINK_MSG_ID_COMMAND_LONG: self._command_long,
            mavlink.MAVLINK_MSG_ID_COMMAND_INT: self._command_int,
            mavlink.MAVLINK_MSG_ID_SET_MODE: self._set_mode_msg,
            mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: self._target_global,
            mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self._target_local,
            mavlink.MAVLINK_MSG_ID_MANUAL_CONTROL: self._manual_control,
            mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._param,
            mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._param,
            mavlink.MAVLINK_MSG_ID_PARAM_SET: self._param,
            mavlink.MAVLINK_MSG_ID_MISSION_SET_CURRENT: self._mission_set_current,
            mavlink.MAVLINK_MSG_ID_REQUEST_DATA_STREAM: self._request_data_stream,
        }
        self._commands = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_interval,
            mavlink.MAV_CMD_DO_REPOSITION: self._cmd_reposition,
            mavlink.MAV_CMD_MISSION_START: self._cmd_mission_start,
            mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: self._cmd_set_mission_current,
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_return_to_launch,
            mavlink.MAV_CMD_NAV_LAND: self._cmd_land,
            mavlink.MAV_CMD_DO_PAUSE_CONTINUE: self._cmd_pause_continue,
            mavlink.MAV_CMD_DO_CHANGE_SPEED: self._cmd_change_speed,
            mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: self._cmd_reboot_shutdown,
            mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION: self._cmd_protocol_version,
        }

    # --- entry ----------------------------------------------------------------------------------
    def handle(self, msg: mavlink.MAVLink_message, peer: object) -> Replies:
        out = Replies()
        handler = self._handlers.get(msg.get_msgId())
        if handler is None:
            self._ratelog(logging.DEBUG, f"ignored:{msg.get_msgId()}", "ignoring %s", msg.get_type())
            return out
        if not self._for_us(msg):
            self._ratelog(
                logging.INFO, f"target:{msg.get_msgId()}", "ignoring %s for system %s component %s",
                msg.get_type(), getattr(msg, "target_system", getattr(msg, "target", None)),
                getattr(msg, "target_component", None),
            )
            return out
        handler(msg, peer, out)
        return out

    def _for_us(self, msg: mavlink.MAVLink_message) -> bool:
        target = getattr(msg, "target_system", getattr(msg, "target", 0))
        if target not in (0, self._vehicle.sysid):
            return False
        component = getattr(msg, "target_component", 0)
        return component in (0, AUTOPILOT_COMPONENT_ID)

    # --- simple messages ------------------------------------------------------------------------
    def _heartbeat(self, msg, peer, out: Replies) -> None:
        if msg.type == mavlink.MAV_TYPE_GCS:
            self._vehicle.gcs_heartbeat()

    def _param(self, msg, peer, out: Replies) -> None:
        r = self._params.handle(msg)
        out.to_sender.extend(r.to_sender)
        out.broadcast.extend(r.broadcast)
        out.texts.extend(r.texts)
        out.param_list = out.param_list or r.list_requested

    def _manual_control(self, msg, peer, out: Replies) -> None:
        self._vehicle.manual_input(msg.x, msg.y, msg.z, msg.r)

    def _mission_set_current(self, msg, peer, out: Replies) -> None:
        problem = self._vehicle.set_mission_current(int(msg.seq))
        if problem is not None:
            out.texts.append((SEV_WARNING, f"Set current refused: {problem}"))
            return
        out.broadcast.append(self._vehicle.mission_current())  # the spec's answer (MAVSDK waits for it)

    def _request_data_stream(self, msg, peer, out: Replies) -> None:
        # No ACK exists for it (ArduPilot sends none either); a bad stream id is only logged.
        if not self._vehicle.request_data_stream(peer, int(msg.req_stream_id), int(msg.req_message_rate),
                                                 bool(msg.start_stop)):
            self._ratelog(logging.INFO, "datastream", "REQUEST_DATA_STREAM: unknown stream %d", msg.req_stream_id)

    def _set_mode_msg(self, msg, peer, out: Replies) -> None:
        if not msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result, text = DENIED, "SET_MODE: base_mode must have CUSTOM_MODE_ENABLED"
        else:
            result, text = self._set_mode(msg.custom_mode, 0.0)
        out.to_sender.append(self._ack(msg, mavlink.MAV_CMD_DO_SET_MODE, result))
        if text:
            out.texts.append((SEV_INFO if result == ACCEPTED else SEV_WARNING, text))

    # --- GUIDED setpoints -----------------------------------------------------------------------
    def _target_global(self, msg, peer, out: Replies) -> None:
        if msg.coordinate_frame not in _GLOBAL_FRAMES:
            out.texts.append((SEV_WARNING, f"Goal refused: frame {msg.coordinate_frame} unsupported"))
            return
        if msg.type_mask & _POS_IGNORE:
            out.texts.append((SEV_WARNING, "Goal refused: only position setpoints are supported"))
            return
        lat, lon = msg.lat_int / 1e7, msg.lon_int / 1e7
        depth = None if msg.type_mask & _Z_IGNORE else -float(msg.alt)
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            out.texts.append((SEV_WARNING, f"Goal refused: lat/lon {lat:.7f}, {lon:.7f} invalid"))
            return
        east, north = self._vehicle.to_local(lat, lon)
        self._setpoint(east, north, depth, out)

    def _target_local(self, msg, peer, out: Replies) -> None:
        if msg.type_mask & _POS_IGNORE:
            out.texts.append((SEV_WARNING, "Goal refused: only position setpoints are supported"))
            return
        depth = None if msg.type_mask & _Z_IGNORE else float(msg.z)
        if msg.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED:
            east, north = float(msg.y), float(msg.x)
        elif msg.coordinate_frame == mavlink.MAV_FRAME_LOCAL_OFFSET_NED:
            here = self._vehicle.estimate_en_m()
            if here is None:
                out.texts.append((SEV_WARNING, "Goal refused: no position estimate yet"))
                return
            east, north = here[0] + float(msg.y), here[1] + float(msg.x)
            if depth is not None:
                depth = None  # an offset in depth is not supported: keep NAV_DEPTH
        else:
            out.texts.append((SEV_WARNING, f"Goal refused: frame {msg.coordinate_frame} unsupported"))
            return
        self._setpoint(east, north, depth, out)

    def _setpoint(self, east: float, north: float, depth: float | None, out: Replies) -> None:
        if self._vehicle.mode is not Mode.GUIDED:
            out.texts.append((SEV_WARNING, f"Goal ignored: not in GUIDED ({self._vehicle.mode.name})"))
            return
        if self._vehicle.goal_is_current(east, north, depth):
            return  # a GCS streaming the same setpoint must not trigger a re-plan each time
        problem = self._vehicle.set_goal(east, north, depth)
        if problem is not None:
            out.texts.append((SEV_WARNING, f"Goal refused: {problem}"))

    # --- commands -------------------------------------------------------------------------------
    def _command_long(self, msg, peer, out: Replies) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(msg, msg.command, params, None, peer, out)

    def _command_int(self, msg, peer, out: Replies) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self._command(msg, msg.command, params, msg.frame, peer, out)

    def _command(self, msg, command: int, params: tuple, frame: int | None, peer, out: Replies) -> None:
        handler = self._commands.get(command)
        if handler is None:
            self._ratelog(logging.INFO, f"cmd:{command}", "unsupported command %d", command)
            out.to_sender.append(self._ack(msg, command, UNSUPPORTED))
            return
        result, text, extra = handler(params, frame, peer)
        out.to_sender.append(self._ack(msg, command, result))
        out.to_sender.extend(extra)
        if isinstance(text, tuple):  # (severity, text): a handler that words its own severity
            out.texts.append(text)
        elif text:
            out.texts.append((SEV_INFO if result == ACCEPTED else SEV_WARNING, text))

    def _ack(self, msg, command: int, result: int) -> mavlink.MAVLink_message:
        return mavlink.MAVLink_command_ack_message(
            command=command, result=result, progress=0, result_param2=0,
            target_system=msg.get_srcSystem(), target_component=msg.get_srcComponent(),
        )

    CommandResult = tuple[int, str | None, list]

    def _cmd_arm(self, p, frame, peer) -> CommandResult:
        if not _finite(p[0]) or p[0] not in (0.0, 1.0):
            return DENIED, f"ARM_DISARM: param1 must be 0 or 1, got {p[0]}", []
        if p[0] == 1.0:
            # An unused param may be NaN ("default", MAVSDK sends that): not forced.
            outcome = self._vehicle.arm(force=_finite(p[1]) and p[1] == ARM_FORCE_MAGIC)
        else:
            outcome = self._vehicle.disarm()
        text = (outcome.severity, outcome.text) if outcome.text and outcome.severity is not None else outcome.text
        return outcome.result, text, []

    def _cmd_set_mode(self, p, frame, peer) -> CommandResult:
        if not _finite(p[0], p[1]) or not _is_int(p[0]):
            return DENIED, "DO_SET_MODE: param1/param2 must be finite", []
        if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return DENIED, "DO_SET_MODE: param1 must have CUSTOM_MODE_ENABLED", []
        result, text = self._set_mode(p[1], p[2] if _finite(p[2]) else 0.0)
        return result, text, []

    def _set_mode(self, custom_mode: float, sub_mode: float) -> tuple[int, str | None]:
        mode = decode_mode_request(custom_mode, sub_mode)
        if mode is None:
            shown = f"{custom_mode:g}" + (f"/{sub_mode:g}" if sub_mode else "")
            return DENIED, f"Mode {shown} unknown ({ACCEPTED_ENCODINGS})"
        outcome = self._vehicle.set_mode(mode)
        return outcome.result, outcome.text

    # --- missions -------------------------------------------------------------------------------
    def _cmd_mission_start(self, p, frame, peer) -> CommandResult:
        last_p = p[1] if _finite(p[1]) else 0.0  # NaN = default: to the end
        if not (_is_int(p[0]) and _is_int(last_p)) or p[0] < 0:
            return DENIED, f"MISSION_START: items must be integers >= 0, got {p[0]}, {p[1]}", []
        first, last = int(p[0]), int(last_p)
        outcome = self._vehicle.mission_start(first, last if last > 0 and last >= first else None)
        return outcome.result, outcome.text, []

    def _cmd_set_mission_current(self, p, frame, peer) -> CommandResult:
        if not _is_int(p[0]) or p[0] < -1:
            return DENIED, f"DO_SET_MISSION_CURRENT: seq must be an integer >= -1, got {p[0]}", []
        problem = self._vehicle.set_mission_current(int(p[0]))
        if problem is not None:  # the command's own spec: FAILED for a seq out of range
            return mavlink.MAV_RESULT_FAILED, f"Set current refused: {problem}", []
        return ACCEPTED, None, [self._vehicle.mission_current()]

    def _cmd_return_to_launch(self, p, frame, peer) -> CommandResult:
        outcome = self._vehicle.return_to_launch()
        return outcome.result, outcome.text, []

    def _cmd_land(self, p, frame, peer) -> CommandResult:
        # ArduSub maps NAV_LAND to SURFACE (a submarine lands at the surface); its position
        # parameters are ignored there too.
        outcome = self._vehicle.surface()
        return outcome.result, outcome.text, []

    def _cmd_pause_continue(self, p, frame, peer) -> CommandResult:
        if not _finite(p[0]) or p[0] not in (0.0, 1.0):
            return DENIED, f"DO_PAUSE_CONTINUE: param1 must be 0 (pause) or 1 (continue), got {p[0]}", []
        outcome = self._vehicle.pause_continue(pause=p[0] == 0.0)
        return outcome.result, outcome.text, []

    def _cmd_change_speed(self, p, frame, peer) -> CommandResult:
        # param1 speed type (air/ground/climb/descent): through the water is the only speed this
        # vehicle controls, so types 0 and 1 both set it; climb and descent rates are refused.
        speed_type = p[0] if _finite(p[0]) else 0.0
        if speed_type not in (0.0, 1.0):
            return DENIED, f"DO_CHANGE_SPEED: speed type {speed_type:g} unsupported (0 or 1: speed through water)", []
        if not _finite(p[1]):
            return DENIED, "DO_CHANGE_SPEED: param2 (speed) must be finite", []
        outcome = self._vehicle.change_speed(float(p[1]))
        return outcome.result, outcome.text, []

    def _cmd_reboot_shutdown(self, p, frame, peer) -> CommandResult:
        # param1 (the autopilot): 0 nothing, 1 reboot, 2 shutdown, 3 reboot into the bootloader
        # (no bootloader here). param2.. (onboard computer, camera) are not ours: ignored.
        action = {1.0: "reboot", 2.0: "shutdown"}.get(p[0]) if _finite(p[0]) else None
        if p[0] == 0.0:
            return ACCEPTED, None, []
        if action is None:
            return DENIED, f"PREFLIGHT_REBOOT_SHUTDOWN: param1 must be 0, 1 (reboot) or 2 (shutdown), got {p[0]}", []
        outcome = self._vehicle.power_action(action)
        return outcome.result, outcome.text, []

    def _cmd_protocol_version(self, p, frame, peer) -> CommandResult:
        # MAVLink version handshake: ACK, then PROTOCOL_VERSION in MAVLink 2 framing.
        if p[0] != 1.0:
            return DENIED, None, []
        return ACCEPTED, None, [protocol_version_message()]

    def _requested(self, msg_id: float) -> CommandResult:
        if not _is_int(msg_id) or not 0 <= msg_id < 2**24:
            return DENIED, None, []
        built = self._vehicle.build_message(int(msg_id))
        if isinstance(built, str):
            return DENIED, None, []
        if built is None:
            return TEMPORARILY_REJECTED, None, []
        return ACCEPTED, None, [built]

    def _cmd_request_message(self, p, frame, peer) -> CommandResult:
        return self._requested(p[0])

    def _cmd_request_capabilities(self, p, frame, peer) -> CommandResult:
        if p[0] != 1.0:
            return DENIED, None, []
        return self._requested(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)

    def _cmd_set_interval(self, p, frame, peer) -> CommandResult:
        if not _is_int(p[0]) or not _finite(p[1]):
            return DENIED, None, []
        problem = self._vehicle.set_message_interval(peer, int(p[0]), float(p[1]))
        if problem is not None:
            log.info("SET_MESSAGE_INTERVAL refused: %s", problem)
            return DENIED, None, []
        return ACCEPTED, None, []

    def _cmd_reposition(self, p, frame, peer) -> CommandResult:
        if not _finite(p[4], p[5]):
            return DENIED, "DO_REPOSITION: position must be finite", []
        flags = int(p[1]) if _finite(p[1]) else 0  # NaN = default (no flags)
        if frame is None:  # COMMAND_LONG: degrees as floats
            lat, lon = p[4], p[5]
        elif frame in _GLOBAL_FRAMES:
            lat, lon = p[4] / 1e7, p[5] / 1e7
        else:
            return DENIED, f"DO_REPOSITION: frame {frame} unsupported", []
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            return DENIED, f"DO_REPOSITION: lat/lon {lat}, {lon} invalid", []
        depth = -float(p[6]) if _finite(p[6]) else None  # NaN altitude = keep the mission depth
        if self._vehicle.mode is not Mode.GUIDED:
            if not flags & _REPOSITION_CHANGE_MODE:
                return TEMPORARILY_REJECTED, "DO_REPOSITION needs GUIDED mode", []
            outcome = self._vehicle.set_mode(Mode.GUIDED)
            if outcome.result != ACCEPTED:
                return outcome.result, outcome.text, []
        east, north = self._vehicle.to_local(lat, lon)
        problem = self._vehicle.set_goal(east, north, depth)
        if problem is not None:
            return DENIED, f"Goal refused: {problem}", []
        return ACCEPTED, None, []
