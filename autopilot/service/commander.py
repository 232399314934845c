"""Arming and flight modes as a small state machine (sans-I/O).

State = (armed, mode). Modes are numbered as ArduSub's, which is what ``custom_mode`` of the
HEARTBEAT carries and what DO_SET_MODE / SET_MODE take:

==========  ==  =====================================================================
MANUAL      19  MANUAL_CONTROL sticks drive thrust and yaw torque; depth is held.
GUIDED       4  fly to the goal of SET_POSITION_TARGET_* / DO_REPOSITION; hold after.
AUTO         3  fly the stored mission (:mod:`autopilot.mission_executor`); without one, hold.
SURFACE      9  zero thrust, depth command 0 (also the failsafe mode).
==========  ==  =====================================================================

Transitions and their results (MAV_RESULT):

- arm: ACCEPTED if the pre-arm check passes (or ``force``), else TEMPORARILY_REJECTED with the
  reason (waiting for it fixes it: sensor data, the surface fix, localisation);
  arming when armed is ACCEPTED (idempotent);
- disarm: always ACCEPTED (zero thrust; the LAUV floats up);
- set mode: ACCEPTED for a known mode; DENIED for an unknown number; TEMPORARILY_REJECTED
  while a lock-out holds the vehicle in SURFACE (the simulator link is lost);
- failsafe: ``force_mode`` switches regardless and says whether anything changed.

Boot state: disarmed, MANUAL (as ArduSub).

Mode requests (:func:`decode_mode_request`): DO_SET_MODE p2 / SET_MODE.custom_mode carry an
ArduSub number above; for ground stations that treat a MAV_AUTOPILOT_GENERIC vehicle as PX4
(MAVSDK's ``start_mission``, ``hold``), PX4's main/sub modes are also understood: DO_SET_MODE
p2 = main mode with p3 = sub mode (p3 != 0), or the packed ``custom_mode`` (main << 16) |
(sub << 24) of SET_MODE / HEARTBEAT: AUTO/MISSION (4/4) = AUTO, AUTO/LOITER (4/3) = GUIDED (hold).
The HEARTBEAT always reports the ArduSub number.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger(__name__)

PREARM_PREFIX = "PreArm: "  # of an arming refusal's STATUSTEXT, as ArduPilot words it
ARM_FORCE_MAGIC = 21196  # param2 of MAV_CMD_COMPONENT_ARM_DISARM: bypass the pre-arm checks


class Mode(enum.IntEnum):
    AUTO = 3
    GUIDED = 4
    SURFACE = 9
    MANUAL = 19


def mode_from_number(number: float) -> Mode | None:
    try:
        as_int = int(number)
    except (ValueError, OverflowError):
        return None
    if as_int != number:
        return None
    try:
        return Mode(as_int)
    except ValueError:
        return None


PX4_MAIN_MODE_AUTO = 4
PX4_SUB_MODE_AUTO_LOITER = 3
PX4_SUB_MODE_AUTO_MISSION = 4
PX4_MODES: dict[tuple[int, int], Mode] = {
    (PX4_MAIN_MODE_AUTO, PX4_SUB_MODE_AUTO_MISSION): Mode.AUTO,
    (PX4_MAIN_MODE_AUTO, PX4_SUB_MODE_AUTO_LOITER): Mode.GUIDED,  # PX4 "Hold": we hold in GUIDED
}
ACCEPTED_ENCODINGS = ("ArduSub MANUAL 19, GUIDED 4, AUTO 3, SURFACE 9; "
                      "PX4 main/sub AUTO/MISSION 4/4, AUTO/LOITER 4/3")


def _as_int(value: float) -> int | None:
    try:
        as_int = int(value)
    except (ValueError, OverflowError, TypeError):
        return None
    return as_int if as_int == value else None


def decode_mode_request(custom_mode: float, sub_mode: float = 0.0) -> Mode | None:
    """The mode a DO_SET_MODE (p2 = ``custom_mode``, p3 = ``sub_mode``) or a SET_MODE
    (``custom_mode``) asks for, or None if it is none of the accepted encodings (module docstring)."""
    if isinstance(sub_mode, (int, float)) and sub_mode == sub_mode and sub_mode != 0:
        main, sub = _as_int(custom_mode), _as_int(sub_mode)
        if main is None or sub is None:
            return None
        return PX4_MODES.get((main, sub))
    mode = mode_from_number(custom_mode)
    if mode is not None:
        return mode
    packed = _as_int(custom_mode)
    if packed is None or not 0 < packed < 2**32 or packed & 0xFFFF:
        return None
    return PX4_MODES.get(((packed >> 16) & 0xFF, (packed >> 24) & 0xFF))


@dataclass(frozen=True)
class Outcome:
    result: int  # MAV_RESULT
    text: str | None = None  # for the operator (STATUSTEXT), if any
    changed: bool = False
    severity: int | None = None  # of that text; None: INFO when accepted, else WARNING


class Commander:
    """(armed, mode) with the transition rules of the module docstring."""

    def __init__(self, initial_mode: Mode = Mode.MANUAL) -> None:
        self._armed = False
        self._mode = initial_mode

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def mode(self) -> Mode:
        return self._mode

    def arm(self, *, prearm_problem: str | None, force: bool) -> Outcome:
        if self._armed:
            return Outcome(mavlink.MAV_RESULT_ACCEPTED)
        if prearm_problem is not None and not force:
            # ArduPilot's form: "PreArm: <check>" at CRITICAL, which ground stations show
            # prominently (QGroundControl pops CRITICAL texts up).
            return Outcome(mavlink.MAV_RESULT_TEMPORARILY_REJECTED, f"{PREARM_PREFIX}{prearm_problem}",
                           severity=mavlink.MAV_SEVERITY_CRITICAL)
        self._armed = True
        note = f"Armed (forced: {prearm_problem})" if prearm_problem else "Armed"
        log.info(note)
        return Outcome(mavlink.MAV_RESULT_ACCEPTED, note, changed=True)

    def disarm(self) -> Outcome:
        if not self._armed:
            return Outcome(mavlink.MAV_RESULT_ACCEPTED)
        self._armed = False
        log.info("disarmed")
        return Outcome(mavlink.MAV_RESULT_ACCEPTED, "Disarmed", changed=True)

    def set_mode(self, number: float, *, lockout: str | None = None) -> Outcome:
        mode = mode_from_number(number)
        if mode is None:
            known = ", ".join(f"{m.name} {m.value}" for m in Mode)
            return Outcome(mavlink.MAV_RESULT_DENIED, f"Mode {number:g} unknown ({known})")
        if lockout is not None and mode is not Mode.SURFACE:
            return Outcome(mavlink.MAV_RESULT_TEMPORARILY_REJECTED, f"Mode {mode.name} refused: {lockout}")
        if mode is self._mode:
            return Outcome(mavlink.MAV_RESULT_ACCEPTED)
        self._mode = mode
        log.info("mode %s", mode.name)
        return Outcome(mavlink.MAV_RESULT_ACCEPTED, f"Mode {mode.name}", changed=True)

    def force_mode(self, mode: Mode) -> bool:
        """Failsafe switch; True if the mode changed."""
        if mode is self._mode:
            return False
        self._mode = mode
        log.warning("mode forced to %s", mode.name)
        return True
