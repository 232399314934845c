"""The ground station's end of the MAVLink parameter protocol, as sans-I/O state machines.

``en/services/parameter.md``: PARAM_REQUEST_LIST -> the vehicle sends every PARAM_VALUE (id, value,
type, count, index); PARAM_REQUEST_READ by name (index -1) or index -> that PARAM_VALUE; PARAM_SET
-> the vehicle broadcasts PARAM_VALUE with the value in force: the new one, or the old one when it
refused (this project's autopilot then also sends a STATUSTEXT saying why). There is no
acknowledgement beyond that echo, no transaction id, and nothing tells a ground station which
values of a list were lost, so:

- :class:`ParamListFetch` (``param list``/``save``/``load``): PARAM_REQUEST_LIST, resent after
  ``list_timeout_s`` while nothing has come (``list_retries`` times). Once values flow, a value
  lost on the way is only noticed as a hole in the indices: when the stream ends (the last index
  arrived) or falls silent for ``gap_s``, the missing indices are asked for one by one with
  PARAM_REQUEST_READ(index), ``read_batch`` at a time, the least asked-for first, until
  ``read_retries`` + 1 rounds in a row bring no new value (so a poor link that still makes progress
  is not given up on, and a dead one is after that many rounds), as QGroundControl
  (ParameterManager: per-parameter re-reads after the list stalls) and MAVProxy (``fetch_check``:
  up to 10 missing indices after 1 s without a PARAM_VALUE) do. Re-sending
  PARAM_REQUEST_LIST instead would stream the whole table again for every lost value. A
  ``param_count`` that changes in the middle restarts the fetch (the vehicle's set changed; the
  indices we hold mean nothing), at most ``list_retries`` times. The whole fetch gives up after
  ``list_max_s`` whatever happens.
- :class:`ParamRead`: PARAM_REQUEST_READ by name, resent on silence. A vehicle does not answer a
  read of a name it does not have (the spec defines no reply), so "no answer" is told apart from
  "no such parameter" by whether anything else from the vehicle arrived meanwhile
  (:attr:`ParamReadResult.heard_vehicle`).
- :class:`ParamWrite`: PARAM_SET with the vehicle's own ``param_type`` (read first), resent while
  no echo comes. An echo that differs from what we asked for is a refusal, but only after
  ``refusal_settle_s`` without the matching one: a late duplicate of an earlier PARAM_VALUE of the
  same name (reordering, a re-read) is otherwise indistinguishable from the refusal echo.

Values use C-cast encoding (PARAM_VALUE.param_value is the number itself, also for integer
types), as ArduPilot and this project's autopilot (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST).
Every machine takes received pymavlink messages and ``now_s`` from the caller's clock and returns
the messages to send; :attr:`next_deadline_s` says when :meth:`poll` is due. No sockets, no sleeping.
"""

from __future__ import annotations

import logging
import math
import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from mission.param_files import INTEGER_PARAM_TYPES, PARAM_ID_LEN, ParamValue

log = logging.getLogger(__name__)

VEHICLE_COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1
NO_INDEX = (-1, 65535)  # PARAM_VALUE.param_index when the vehicle gives none (uint16 on the wire)
FLOAT24_EXACT = 2**24  # integers above this are not all representable in the float32 that carries them

# The integer MAV_PARAM_TYPEs and the values each can hold (the autopilot's PARAM_SET check uses it too).
INTEGER_PARAM_RANGES = {
    mavlink.MAV_PARAM_TYPE_UINT8: (0, 2**8 - 1),
    mavlink.MAV_PARAM_TYPE_INT8: (-(2**7), 2**7 - 1),
    mavlink.MAV_PARAM_TYPE_UINT16: (0, 2**16 - 1),
    mavlink.MAV_PARAM_TYPE_INT16: (-(2**15), 2**15 - 1),
    mavlink.MAV_PARAM_TYPE_UINT32: (0, 2**32 - 1),
    mavlink.MAV_PARAM_TYPE_INT32: (-(2**31), 2**31 - 1),
    mavlink.MAV_PARAM_TYPE_UINT64: (0, 2**64 - 1),
    mavlink.MAV_PARAM_TYPE_INT64: (-(2**63), 2**63 - 1),
}


def to_float32(value: float) -> float:
    return struct.unpack("<f", struct.pack("<f", value))[0]


def param_type_name(param_type: int) -> str:
    entry = mavlink.enums["MAV_PARAM_TYPE"].get(param_type)
    return entry.name.removeprefix("MAV_PARAM_TYPE_") if entry is not None else f"type {param_type}"


def wire_value(value: float, param_type: int) -> tuple[float | None, str | None]:
    """(the PARAM_SET value, None) for ``value`` as a ``param_type`` parameter, or (None, why not).

    C-cast: the value itself, rounded to the float32 the field carries. What the echo must equal.
    """
    if not math.isfinite(value):
        return None, f"{value!r} is not a finite number"
    if param_type in INTEGER_PARAM_TYPES:
        if value != int(value):
            return None, f"{value:g} is not an integer ({param_type_name(param_type)} parameter)"
        lo, hi = INTEGER_PARAM_RANGES[param_type]
        if not lo <= value <= hi:
            return None, f"{value:g} is outside {lo}..{hi} ({param_type_name(param_type)} parameter)"
        if abs(value) > FLOAT24_EXACT and to_float32(value) != value:
            return None, f"{int(value)} cannot be carried exactly by PARAM_SET's float32 (C-cast encoding)"
        return float(int(value)), None
    try:
        return to_float32(float(value)), None
    except OverflowError:
        return None, f"{value:g} does not fit a float32"


def param_name(param_id: str | bytes) -> str:
    """A PARAM_VALUE's param_id as text (char[16], NUL-padded unless 16 long)."""
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", errors="replace")
    return param_id.split("\x00", 1)[0][:PARAM_ID_LEN]


def _value_of(msg: mavlink.MAVLink_message) -> ParamValue:
    return ParamValue(name=param_name(msg.param_id), value=float(msg.param_value), param_type=int(msg.param_type),
                      index=int(msg.param_index))


@dataclass(frozen=True, kw_only=True)
class ParamTimeouts:
    list_timeout_s: float = 1.5  # PARAM_REQUEST_LIST unanswered: ask again
    list_retries: int = 3  # re-sent requests, and restarts on a changed param_count
    gap_s: float = 1.0  # a running list silent this long: read the missing indices (MAVProxy: 1 s)
    read_timeout_s: float = 0.5  # per PARAM_REQUEST_READ round
    read_retries: int = 5  # per index or name (QGroundControl: 5)
    read_batch: int = 10  # PARAM_REQUEST_READs in flight at once (MAVProxy: 10)
    list_max_s: float = 120.0  # the whole list, whatever happens
    set_timeout_s: float = 1.0  # PARAM_SET without an echo: send it again
    set_retries: int = 3
    refusal_settle_s: float = 0.3  # after a differing echo, wait this long for the matching one

    def __post_init__(self) -> None:
        for name in ("list_timeout_s", "gap_s", "read_timeout_s", "list_max_s", "set_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be > 0, got {value}")
        if not (math.isfinite(self.refusal_settle_s) and self.refusal_settle_s >= 0):
            raise ValueError(f"refusal_settle_s must be >= 0, got {self.refusal_settle_s}")
        for name in ("list_retries", "read_retries", "set_retries"):
            if not 0 <= getattr(self, name) <= 100:
                raise ValueError(f"{name} must be in 0..100, got {getattr(self, name)}")
        if not 1 <= self.read_batch <= 1000:
            raise ValueError(f"read_batch must be in 1..1000, got {self.read_batch}")


class _Transaction:
    """Addressing shared by the three machines: what is for us, and how we address the vehicle."""

    def __init__(self, *, target_system: int, target_component: int, timeouts: ParamTimeouts) -> None:
        self.target_system = target_system
        self.target_component = target_component
        self.timeouts = timeouts
        self.done = False
        self.next_deadline_s: float | None = None

    def _from_vehicle(self, msg: mavlink.MAVLink_message) -> bool:
        return msg.get_srcSystem() == self.target_system and msg.get_srcComponent() == self.target_component

    def _is_param_value(self, msg: mavlink.MAVLink_message) -> bool:
        return msg.get_msgId() == mavlink.MAVLINK_MSG_ID_PARAM_VALUE and self._from_vehicle(msg)

    def _read_by_index(self, index: int) -> mavlink.MAVLink_message:
        return mavlink.MAVLink_param_request_read_message(self.target_system, self.target_component, b"", index)

    def _read_by_name(self, name: str) -> mavlink.MAVLink_message:
        return mavlink.MAVLink_param_request_read_message(self.target_system, self.target_component,
                                                          name.encode("ascii"), -1)


# --- the whole list -----------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class ParamListResult:
    params: tuple[ParamValue, ...]  # by index; complete when ok, what arrived otherwise
    count: int | None  # the vehicle's param_count (None: no PARAM_VALUE ever came)
    missing: tuple[int, ...] = ()
    detail: str = ""
    requests: int = 0  # PARAM_REQUEST_LIST sent
    reads: int = 0  # PARAM_REQUEST_READ(index) sent to fill holes

    @property
    def ok(self) -> bool:
        return self.count is not None and not self.missing and len(self.params) == self.count


class ParamListFetch(_Transaction):
    """PARAM_REQUEST_LIST, then PARAM_REQUEST_READ(index) for the holes (module docstring)."""

    def __init__(self, *, target_system: int, target_component: int = VEHICLE_COMPID,
                 timeouts: ParamTimeouts = ParamTimeouts()) -> None:
        super().__init__(target_system=target_system, target_component=target_component, timeouts=timeouts)
        self.count: int | None = None
        self.received: dict[int, ParamValue] = {}
        self.result: ParamListResult | None = None
        self._start_s = 0.0
        self._list_sent = 0
        self._restarts = 0
        self._last_value_s = -math.inf
        self._filling = False  # reading holes by index
        self._read_attempts: dict[int, int] = {}
        self._in_flight: set[int] = set()
        self._stalled_rounds = 0  # read rounds in a row that brought no new value
        self._got_in_round = False
        self._reads_sent = 0
        self._round_deadline_s = math.inf

    def _request_list(self, now_s: float) -> list[mavlink.MAVLink_message]:
        self._list_sent += 1
        self.next_deadline_s = now_s + self.timeouts.list_timeout_s
        return [mavlink.MAVLink_param_request_list_message(self.target_system, self.target_component)]

    def start(self, *, now_s: float) -> list[mavlink.MAVLink_message]:
        self._start_s = now_s
        return self._request_list(now_s)

    @property
    def missing(self) -> list[int]:
        return [] if self.count is None else [i for i in range(self.count) if i not in self.received]

    def _finish(self, detail: str = "") -> None:
        self.done = True
        self.next_deadline_s = None
        params = tuple(self.received[i] for i in sorted(self.received))
        self.result = ParamListResult(params=params, count=self.count, missing=tuple(self.missing), detail=detail,
                                      requests=self._list_sent, reads=self._reads_sent)

    def _restart(self, now_s: float, why: str) -> list[mavlink.MAVLink_message]:
        self._restarts += 1
        if self._restarts > self.timeouts.list_retries:
            self._finish(f"{why}, {self._restarts - 1} restarts already")
            return []
        log.warning("parameter list: %s; starting over", why)
        self.count = None
        self.received.clear()
        self._filling = False
        self._read_attempts.clear()
        self._in_flight.clear()
        self._last_value_s = -math.inf
        return self._request_list(now_s)

    def receive(self, msg: mavlink.MAVLink_message, *, now_s: float) -> list[mavlink.MAVLink_message]:
        if self.done or not self._is_param_value(msg):
            return []
        value = _value_of(msg)
        count = int(msg.param_count)
        if value.index in NO_INDEX or count in NO_INDEX:
            return []  # e.g. an echo of someone's PARAM_SET without an index: no place in the list
        if self.count is None:
            self.count = count
        elif count != self.count:
            return self._restart(now_s, f"param_count changed from {self.count} to {count}")
        if not 0 <= value.index < count:
            return []
        if value.index not in self.received:
            self._got_in_round = True
        self.received.setdefault(value.index, value)  # a duplicate of an index changes nothing
        self._in_flight.discard(value.index)
        self._last_value_s = now_s
        if len(self.received) == self.count:
            self._finish()
            return []
        if self._filling:
            if not self._in_flight:  # this round is complete: the next one at once
                return self._read_round(now_s)
            return []
        if value.index == self.count - 1:
            # The stream has ended (the vehicle sends in index order): what is missing was lost.
            self._filling = True
            return self._read_round(now_s)
        self.next_deadline_s = now_s + self.timeouts.gap_s
        return []

    def _read_round(self, now_s: float) -> list[mavlink.MAVLink_message]:
        missing = self.missing
        if self._in_flight or self._read_attempts:  # the end of a round: did it bring anything?
            self._stalled_rounds = 0 if self._got_in_round else self._stalled_rounds + 1
        self._got_in_round = False
        if self._stalled_rounds > self.timeouts.read_retries:
            self._finish(f"{len(missing)} values missing after {self._stalled_rounds} rounds of "
                         f"PARAM_REQUEST_READ without an answer")
            return []
        batch = sorted(missing, key=lambda i: (self._read_attempts.get(i, 0), i))[: self.timeouts.read_batch]
        for i in batch:
            self._read_attempts[i] = self._read_attempts.get(i, 0) + 1
        self._in_flight = set(batch)
        self._reads_sent += len(batch)
        self._round_deadline_s = now_s + self.timeouts.read_timeout_s
        self.next_deadline_s = min(self._round_deadline_s, self._start_s + self.timeouts.list_max_s)
        return [self._read_by_index(i) for i in batch]

    def poll(self, *, now_s: float) -> list[mavlink.MAVLink_message]:
        if self.done or self.next_deadline_s is None or now_s < self.next_deadline_s:
            return []
        if now_s >= self._start_s + self.timeouts.list_max_s:
            self._finish(f"gave up after {self.timeouts.list_max_s:g} s")
            return []
        if self.count is None:  # nothing yet: the request (or every answer) was lost
            if self._list_sent > self.timeouts.list_retries:
                self._finish(f"no PARAM_VALUE after {self._list_sent} PARAM_REQUEST_LISTs")
                return []
            return self._request_list(now_s)
        if not self._filling:  # the list stalled with holes
            self._filling = True
        return self._read_round(now_s)


# --- one parameter ------------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class ParamReadResult:
    name: str
    value: ParamValue | None  # None: no answer
    heard_vehicle: bool  # something else from the vehicle arrived while we waited (the link works)
    attempts: int


class ParamRead(_Transaction):
    """PARAM_REQUEST_READ by name, resent ``read_retries`` times on silence."""

    def __init__(self, name: str, *, target_system: int, target_component: int = VEHICLE_COMPID,
                 timeouts: ParamTimeouts = ParamTimeouts()) -> None:
        super().__init__(target_system=target_system, target_component=target_component, timeouts=timeouts)
        self.name = name
        self.attempts = 0
        self.heard_vehicle = False
        self.result: ParamReadResult | None = None

    def _send(self, now_s: float) -> list[mavlink.MAVLink_message]:
        self.attempts += 1
        self.next_deadline_s = now_s + self.timeouts.read_timeout_s
        return [self._read_by_name(self.name)]

    def start(self, *, now_s: float) -> list[mavlink.MAVLink_message]:
        return self._send(now_s)

    def _finish(self, value: ParamValue | None) -> None:
        self.done = True
        self.next_deadline_s = None
        self.result = ParamReadResult(name=self.name, value=value, heard_vehicle=self.heard_vehicle,
                                      attempts=self.attempts)

    def receive(self, msg: mavlink.MAVLink_message, *, now_s: float) -> list[mavlink.MAVLink_message]:
        if self.done or msg.get_srcSystem() != self.target_system:
            return []
        self.heard_vehicle = True
        if self._is_param_value(msg) and param_name(msg.param_id) == self.name:
            self._finish(_value_of(msg))
        return []

    def poll(self, *, now_s: float) -> list[mavlink.MAVLink_message]:
        if self.done or self.next_deadline_s is None or now_s < self.next_deadline_s:
            return []
        if self.attempts > self.timeouts.read_retries:
            self._finish(None)
            return []
        return self._send(now_s)


@dataclass(frozen=True, kw_only=True)
class ParamSetResult:
    name: str
    requested: float  # the value sent (as the wire carries it)
    accepted: bool | None  # None: no echo at all (timeout)
    value: float | None  # the value in force that the echo reported (the old one when refused)
    attempts: int

    @property
    def timed_out(self) -> bool:
        return self.accepted is None


class ParamWrite(_Transaction):
    """PARAM_SET confirmed by its PARAM_VALUE echo (module docstring)."""

    def __init__(self, current: ParamValue, value: float, *, target_system: int,
                 target_component: int = VEHICLE_COMPID, timeouts: ParamTimeouts = ParamTimeouts()) -> None:
        super().__init__(target_system=target_system, target_component=target_component, timeouts=timeouts)
        wire, problem = wire_value(value, current.param_type)
        if problem is not None:
            raise ValueError(f"{current.name}: {problem}")
        assert wire is not None
        self.name = current.name
        self.param_type = current.param_type
        self.requested = wire
        self.attempts = 0
        self.result: ParamSetResult | None = None
        self._differing: float | None = None  # a refusal echo, pending refusal_settle_s
        self._settle_deadline_s = math.inf

    def _send(self, now_s: float) -> list[mavlink.MAVLink_message]:
        self.attempts += 1
        self.next_deadline_s = now_s + self.timeouts.set_timeout_s
        return [mavlink.MAVLink_param_set_message(self.target_system, self.target_component,
                                                  self.name.encode("ascii"), self.requested, self.param_type)]

    def start(self, *, now_s: float) -> list[mavlink.MAVLink_message]:
        return self._send(now_s)

    def _finish(self, accepted: bool | None, value: float | None) -> None:
        self.done = True
        self.next_deadline_s = None
        self.result = ParamSetResult(name=self.name, requested=self.requested, accepted=accepted, value=value,
                                     attempts=self.attempts)

    def receive(self, msg: mavlink.MAVLink_message, *, now_s: float) -> list[mavlink.MAVLink_message]:
        if self.done or not self._is_param_value(msg) or param_name(msg.param_id) != self.name:
            return []
        echoed = float(msg.param_value)
        if echoed == self.requested:
            self._finish(True, echoed)
        elif self._differing is None:
            self._differing = echoed
            self._settle_deadline_s = now_s + self.timeouts.refusal_settle_s
            self.next_deadline_s = self._settle_deadline_s
            if self.timeouts.refusal_settle_s == 0:
                self._finish(False, echoed)
        else:
            self._differing = echoed  # the latest word on what the vehicle kept
        return []

    def poll(self, *, now_s: float) -> list[mavlink.MAVLink_message]:
        if self.done or self.next_deadline_s is None or now_s < self.next_deadline_s:
            return []
        if self._differing is not None:
            self._finish(False, self._differing)
            return []
        if self.attempts > self.timeouts.set_retries:
            self._finish(None, None)
            return []
        return self._send(now_s)
