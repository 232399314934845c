"""Arming and flight modes as a small state machine (sans-I/O).

State = (armed, mode). Modes are numbered as ArduSub's, which is what ``custom_mode`` of the
HEARTBEAT carries and what DO_SET_MODE / SET_MODE take:

==========  ==  =====================================================================
MANUAL      19  MANUAL_CONTROL sticks drive thrust and yaw torque; depth is held.
GUIDED       4  fly to the goal of SET_POSITION_TARGET_* / DO_REPOSITION; hold after.
AUTO         3  accepted; with no mission (missions come next) it holds like GUIDED.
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
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger(__name__)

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


@dataclass(frozen=True)
class Outcome:
    result: int  # MAV_RESULT
    text: str | None = None  # for the operator (STATUSTEXT), if any
    changed: bool = False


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
            return Outcome(mavlink.MAV_RESULT_TEMPORARILY_REJECTED, f"Arming refused: {prearm_problem}")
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
