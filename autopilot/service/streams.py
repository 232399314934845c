"""Telemetry streams: which message goes out how often, per ground-station peer.

Intervals are WALL-CLOCK time, also under lockstep SITL: at 100x real time a simulation-time
pace would send hundreds of position messages per wall second, while a ground station expects
the rates it sees from a real vehicle (and "timeouts towards ground stations stay in wall-clock
time"). The content is always the latest state, stamped with simulation time (time_boot_ms).

MAV_CMD_SET_MESSAGE_INTERVAL (511) changes an interval per peer: param2 > 0 = that many
microseconds (at least :data:`MIN_INTERVAL_S`, so one request cannot flood the link), 0 = back
to the default, -1 = off. HEARTBEAT stays at 1 Hz whatever is asked (peers count missed
heartbeats to detect link loss).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from pymavlink.dialects.v20 import common as mavlink

MIN_INTERVAL_S = 0.01  # 100 Hz at most per message and peer
HEARTBEAT_INTERVAL_S = 1.0

DEFAULT_INTERVALS_S: dict[int, float | None] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: HEARTBEAT_INTERVAL_S,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 0.25,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.25,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.25,
    # The estimate's covariance, on the position messages' schedule (same interval, same tick).
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED_COV: 0.25,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 0.25,
    mavlink.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT: 0.5,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT: 0.5,
    mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR: 0.25,
    mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE: 0.5,
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 5.0,
    # The navigation state by name (spread, ESS, NIS, seafloor, map depth): telemetry.NAMED_VALUES.
    mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: 1.0,
    # While a fence is enabled (FENCE_ENABLE = 1; nothing is sent otherwise, as ArduPilot).
    mavlink.MAVLINK_MSG_ID_FENCE_STATUS: 1.0,
    # Requestable (MAV_CMD_REQUEST_MESSAGE) and streamable on request, off by default.
    mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: None,
}

# REQUEST_DATA_STREAM (MAVProxy, Mission Planner): ArduPilot's stream groups (its SRn_* parameters,
# GCS_Common's stream tables) mapped onto the messages this vehicle has. MAV_DATA_STREAM_ALL (0)
# is every group; RC_CHANNELS and RAW_CONTROLLER have nothing here.
DATA_STREAM_MESSAGES: dict[int, tuple[int, ...]] = {
    mavlink.MAV_DATA_STREAM_RAW_SENSORS: (mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE,),
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: (
        mavlink.MAVLINK_MSG_ID_SYS_STATUS, mavlink.MAVLINK_MSG_ID_MISSION_CURRENT,
        mavlink.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT, mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT,
        mavlink.MAVLINK_MSG_ID_FENCE_STATUS),  # ArduPilot sends FENCE_STATUS in EXTENDED_STATUS
    mavlink.MAV_DATA_STREAM_RC_CHANNELS: (),
    mavlink.MAV_DATA_STREAM_RAW_CONTROLLER: (),
    mavlink.MAV_DATA_STREAM_POSITION: (
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED_COV),
    mavlink.MAV_DATA_STREAM_EXTRA1: (mavlink.MAVLINK_MSG_ID_ATTITUDE,),
    mavlink.MAV_DATA_STREAM_EXTRA2: (mavlink.MAVLINK_MSG_ID_VFR_HUD,),
    mavlink.MAV_DATA_STREAM_EXTRA3: (
        mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR,
        mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS, mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT),
}
DATA_STREAM_MESSAGES[mavlink.MAV_DATA_STREAM_ALL] = tuple(
    m for ids in DATA_STREAM_MESSAGES.values() for m in ids)
MAX_DATA_STREAM_RATE_HZ = 50  # ArduPilot caps SRn_ rates at 50 Hz too


class StreamScheduler:
    """Per-message intervals and due times for one peer (times in seconds of one wall clock)."""

    def __init__(self, now_s: float, defaults: Mapping[int, float | None] = DEFAULT_INTERVALS_S) -> None:
        self._defaults = dict(defaults)
        self._interval_s: dict[int, float | None] = dict(defaults)
        # Everything is due at once: a new peer gets a full picture immediately.
        self._next_s: dict[int, float] = {msg_id: now_s for msg_id in defaults}

    def streamable(self, msg_id: int) -> bool:
        return msg_id in self._defaults

    def interval_s(self, msg_id: int) -> float | None:
        return self._interval_s.get(msg_id)

    def set_interval_us(self, msg_id: int, interval_us: float, now_s: float) -> str | None:
        """Apply MAV_CMD_SET_MESSAGE_INTERVAL; returns why it is refused, or None."""
        if msg_id not in self._defaults:
            return f"message {msg_id} is not streamed by this vehicle"
        if not math.isfinite(interval_us):
            return f"interval must be finite, got {interval_us!r}"
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return "HEARTBEAT is fixed at 1 Hz" if interval_us != 0 else None
        if interval_us == 0:
            self._interval_s[msg_id] = self._defaults[msg_id]
        elif interval_us == -1:
            self._interval_s[msg_id] = None
        elif interval_us > 0:
            self._interval_s[msg_id] = max(interval_us / 1e6, MIN_INTERVAL_S)
        else:
            return f"interval {interval_us:g} us is neither > 0, 0 (default) nor -1 (off)"
        self._next_s[msg_id] = now_s
        return None

    def request_data_stream(self, stream_id: int, rate_hz: int, start: bool, now_s: float) -> bool:
        """REQUEST_DATA_STREAM: every message of the group at ``rate_hz`` (capped at
        MAX_DATA_STREAM_RATE_HZ), or off when ``start`` is false or the rate 0 (as ArduPilot);
        False for an unknown stream id."""
        ids = DATA_STREAM_MESSAGES.get(stream_id)
        if ids is None:
            return False
        on = start and rate_hz > 0
        interval_us = 1e6 / min(rate_hz, MAX_DATA_STREAM_RATE_HZ) if on else -1.0
        for msg_id in ids:
            if msg_id in self._defaults:
                self.set_interval_us(msg_id, interval_us, now_s)
        return True

    def due(self, now_s: float) -> list[int]:
        """Message ids due now, in table order; each is rescheduled one interval later."""
        out = []
        for msg_id, interval in self._interval_s.items():
            if interval is None:
                continue
            next_s = self._next_s[msg_id]
            if now_s >= next_s:
                out.append(msg_id)
                # Keep the phase, but never try to catch up after a stall (no bursts).
                next_s += interval
                self._next_s[msg_id] = next_s if next_s > now_s else now_s + interval
        return out

    def next_due_s(self) -> float:
        times = [self._next_s[m] for m, i in self._interval_s.items() if i is not None]
        return min(times) if times else math.inf
