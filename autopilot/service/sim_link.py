"""The autopilot's side of the lockstep HIL link to ``lauv-sim`` (sans-I/O).

Contract (``docs/sitl-protocol.md``, codec :mod:`mission.hil_codec`): the autopilot sends
HIL_ACTUATOR_CONTROLS with a frame counter (controls[15], from 1, +1 per new command); the
simulator answers each new counter with one datagram [HIL_STATE_QUATERNION] DISTANCE_SENSOR
[HIL_GPS] HIL_SENSOR, re-sends the same datagram for a repeated counter and ignores a lower one.
Under lockstep nothing moves between two frames, so the autopilot's clock is the frames'
``time_usec``.

Sessions: one :class:`SimSession` is one session (one autopilot process). It picks a random
session id and, until the simulator has acknowledged it, every HIL_ACTUATOR_CONTROLS it sends
carries a session start (``hil_codec.SESSION_START_FLAG`` in flags, the id in controls[14]):
the simulator applies it before the command (a new session resets the world to t = 0, the
current one again is a no-op) and leads its reply with a COMMAND_ACK echoing the id. Resending
it until acknowledged makes the step survive lost datagrams, the sim-lost failsafe's new
counters, and a simulator that only lets a new address take over after its previous autopilot
fell silent. It stays inside the one packet of the command (the datagram is logged to the
.tlog as one record); an older simulator ignores the flag and the unused control.

Classifying what arrives by its absolute time (never by counting frames):

- NEW: time_usec later than the last frame consumed: step with it;
- DUPLICATE: the time of a frame already consumed (a reply to a retransmission, or a late
  copy): ignore it, except that it proves the link is alive;
- RESTART: earlier than the last frame and not one of the recent ones: the simulator process
  was restarted (it starts again near t = 0 and steps on whatever counter it sees first);
- MALFORMED: not a sensor frame.

HIL_STATE_QUATERNION (ground truth) is removed before the frame is decoded: it is logged to the
tlog as received and never reaches the estimator or guidance.
"""

from __future__ import annotations

import enum
import logging
import secrets
from collections import deque
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from mission.vehicle_interface import ActuatorCommand, SensorSample
from mission import hil_codec

log = logging.getLogger(__name__)

RECENT_FRAMES = 64


def new_session_id() -> int:
    """A random session id in [1, 2^24]: unique per autopilot process (a seed would repeat it
    when the same run is restarted, and the simulator would take the restart for a resend)."""
    return 1 + secrets.randbelow(hil_codec.SESSION_ID_MAX)


class FrameKind(enum.Enum):
    NEW = "new"
    DUPLICATE = "duplicate"
    RESTART = "restart"
    MALFORMED = "malformed"


@dataclass(frozen=True)
class Received:
    kind: FrameKind
    messages: list[mavlink.MAVLink_message]  # everything parsed (for the tlog)
    errors: list[str]
    sample: SensorSample | None = None
    compass_theta_rad: float = float("nan")
    time_usec: int = -1
    distance: mavlink.MAVLink_message | None = None  # the raw DISTANCE_SENSOR (for re-publishing)
    sensor: mavlink.MAVLink_message | None = None  # the raw HIL_SENSOR (pressure, temperature)


class SimSession:
    """Frame counter, last datagram (for retransmission) and reply classification."""

    def __init__(
        self, *, sysid: int, lockstep: bool, compid: int = mavlink.MAV_COMP_ID_AUTOPILOT1,
        session_id: int | None = None,
    ) -> None:
        self.lockstep = lockstep
        self._mav = hil_codec.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.session_id = session_id if session_id is not None else new_session_id()
        self.session_acknowledged = False  # the simulator's COMMAND_ACK for session_id seen
        self._parser = hil_codec.new_parser()
        self.counter = 0
        self._last_datagram: bytes | None = None
        self.last_time_usec: int | None = None
        self._recent: deque[int] = deque(maxlen=RECENT_FRAMES)
        self.awaiting_reply = False
        self.frames = 0
        self.duplicates = 0
        self.restarts = 0
        self.retransmissions = 0

    # --- out ----------------------------------------------------------------------------------
    def command(self, cmd: ActuatorCommand, *, time_usec: int, base_mode: int = 0) -> bytes:
        """A new actuator frame (next counter) answering the frame at ``time_usec``."""
        self.counter += 1
        if self.counter > hil_codec.FRAME_COUNTER_MAX:
            # 2^24 frames = 19 days at 10 Hz; wrapping to 1 would reset the simulator.
            raise OverflowError("frame counter exhausted")
        # The session start rides in the command (one packet, as a .tlog record must be) until
        # the simulator has acknowledged it.
        self._last_datagram = hil_codec.encode_actuator_command(
            cmd, self.counter, max(time_usec, 0), self.lockstep, mav=self._mav, base_mode=base_mode,
            session_start=None if self.session_acknowledged else self.session_id,
        )
        self.awaiting_reply = True
        return self._last_datagram

    def retransmission(self) -> bytes | None:
        """The last frame again, same counter (the simulator will not step twice for it)."""
        if self._last_datagram is not None:
            self.retransmissions += 1
        return self._last_datagram

    # --- in -----------------------------------------------------------------------------------
    def _on_ack(self, msg: mavlink.MAVLink_message) -> None:
        ack = hil_codec.decode_session_ack(msg)
        if ack is None or self.session_acknowledged:
            return
        session_id, result = ack
        if session_id != self.session_id:
            return  # another session's (an earlier autopilot's) acknowledgement
        if result == mavlink.MAV_RESULT_ACCEPTED:
            self.session_acknowledged = True
            log.info("simulator session %d acknowledged", session_id)
        else:
            log.warning("simulator refused session %d (MAV_RESULT %d); still asking", session_id, result)

    def receive(self, datagram: bytes) -> Received:
        parsed = hil_codec.parse_datagram(self._parser, datagram)
        sensor = distance = None
        navigation: list[mavlink.MAVLink_message] = []  # the frame without the ground truth
        for msg in parsed.messages:
            msg_id = msg.get_msgId()
            if msg_id == hil_codec.MSG_ID_HIL_STATE_QUATERNION:
                continue  # truth: logged by the caller, never decoded for navigation
            if msg_id == hil_codec.MSG_ID_COMMAND_ACK:
                self._on_ack(msg)
                continue
            navigation.append(msg)
            if msg_id == hil_codec.MSG_ID_HIL_SENSOR:
                sensor = msg
            elif msg_id == hil_codec.MSG_ID_DISTANCE_SENSOR:
                distance = msg
        if sensor is None:
            return Received(FrameKind.MALFORMED, parsed.messages, parsed.errors + ["no HIL_SENSOR"])
        try:
            frame = hil_codec.decode_sensor_frame(navigation)
        except hil_codec.CodecError as exc:
            return Received(FrameKind.MALFORMED, parsed.messages, parsed.errors + [str(exc)])
        t = int(sensor.time_usec)
        if self.last_time_usec is None or t > self.last_time_usec:
            kind = FrameKind.NEW
        elif t in self._recent:
            kind = FrameKind.DUPLICATE
        else:
            kind = FrameKind.RESTART
        if kind is FrameKind.DUPLICATE:
            self.duplicates += 1
        else:
            if kind is FrameKind.RESTART:
                self.restarts += 1
                self._recent.clear()
            self.last_time_usec = t
            self._recent.append(t)
            self.awaiting_reply = False
            self.frames += 1
        return Received(
            kind,
            parsed.messages,
            parsed.errors,
            sample=frame.sample,
            compass_theta_rad=frame.mag_theta_rad,
            time_usec=t,
            distance=distance,
            sensor=sensor,
        )


# --- offline use (lauv-replay): the same codec applied to the records of a .tlog -------------------
# The replay tool goes through these (never through the simulator's package) so that the HIL codec
# has one way into the autopilot's code, here.
CodecError = hil_codec.CodecError


def is_simulator_message(msg: mavlink.MAVLink_message) -> bool:
    """Whether a message logged in a tlog came from the simulator (its component id), not from the
    autopilot itself or a ground station: a tlog records both directions without saying which."""
    return msg.get_srcComponent() == hil_codec.SIM_COMPONENT_ID


def frame_truth(messages: list[mavlink.MAVLink_message], georef) -> hil_codec.TruthState | None:
    """The ground truth a logged sensor frame carried (HIL_STATE_QUATERNION, in the map frame of
    ``georef``), or None; for offline evaluation only, never for navigation. Raises CodecError for
    a frame that does not decode."""
    return hil_codec.decode_sensor_frame(messages, georef=georef).truth


def decode_command(msg: mavlink.MAVLink_message) -> tuple[ActuatorCommand, int]:
    """A logged HIL_ACTUATOR_CONTROLS as (the command, its frame counter); raises CodecError."""
    cmd, counter, _ = hil_codec.decode_actuator_command(msg)
    return cmd, counter
