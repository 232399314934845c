"""The MAVLink mission protocol, both ends, as sans-I/O state machines (in the style of h11).

:class:`VehicleMissionServer` is the vehicle side (plugged into ``lauv-autopilot``),
:class:`GcsMissionClient` the ground-station side (``lauv-mission``, tests, benchmarks). Neither
touches a socket or a clock: feed them received pymavlink message objects with ``now_s`` from an
injected clock (``receive(msg, now_s=...)``; the vehicle side also takes the sender's transport
``address`` as data), call ``poll(now_s=...)`` for the timers (at ``next_deadline_s`` or on a
regular tick), and send what they return. Every call returns a
:class:`Step`: ``messages`` (each an :class:`Outgoing` with its destination system/component and
the opaque ``peer`` token it belongs to) and ``events``.

Spec rules implemented (mavlink-devguide ``services/mission.md``; see ``docs/missions.md``):

- upload MISSION_COUNT -> MISSION_REQUEST_INT(seq)... -> MISSION_ACK(opaque_id); requests are
  addressed to the sender of MISSION_COUNT (MAVProxy ignores requests not for its own ids);
  download MISSION_REQUEST_LIST -> MISSION_COUNT(opaque_id) -> items -> MISSION_ACK; clear
  MISSION_CLEAR_ALL -> MISSION_ACK; MISSION_ACK(OPERATION_CANCELLED or any error) from either
  side ends a transfer;
- MISSION_ITEM_INT on the wire; a legacy MISSION_REQUEST is answered with MISSION_ITEM_INT and a
  legacy MISSION_ITEM in an upload is converted (degrees -> degE7);
- timeouts 1500 ms (default) and 250 ms (items), at most 5 retries, then the operation is
  cancelled (a MISSION_ACK OPERATION_CANCELLED is sent so the other end goes idle too) and the
  machine is idle; a timeout is reported as TIMEOUT, never as an error code;
- an out-of-order item is dropped and the expected one re-requested; a duplicate (an older seq)
  is ignored: re-requesting on duplicates would start a second request stream that never dies;
- **atomic**: an upload replaces the plan only when every item arrived and the plan validated;
  any error or cancellation keeps the previous plan;
- a transfer belongs to a :class:`Sender`: the sender's transport address (host, port) AND its
  sysid/compid. Two ground stations with the same ids (255/190 is the default of QGroundControl
  and ``lauv-mission``) on two ports are two senders;
- one upload at a time: MISSION_COUNT / MISSION_CLEAR_ALL from any other sender while an upload
  runs get MISSION_ACK DENIED; its items and MISSION_ACKs are ignored (logged). Nothing but the
  owner's messages changes the upload, so the plan stored and ACKed is only ever the owner's.
  Downloads are served to anyone at any time from a per-requester snapshot of the plan taken at
  MISSION_REQUEST_LIST, so a download that overlaps an upload is never a mix of two plans;
- MISSION, FENCE and RALLY are separate plans (one per ``mission_type``), each replaced
  atomically by its own uploads; a type is stored when the vehicle gives a validator for it
  (else its uploads are UNSUPPORTED and its download is empty). One upload at a time, whatever its
  type; MISSION_CLEAR_ALL with MAV_MISSION_TYPE_ALL clears every stored plan.

pymavlink 2.4.50's common dialect predates MISSION_ACK.opaque_id, MISSION_COUNT.opaque_id and
MISSION_CURRENT.mission_id (MAVLink 2 extension fields). :func:`mission_ack_message`,
:func:`mission_count_message` and :func:`mission_current_message` build messages that carry them
(same message id and CRC_EXTRA: extensions are outside the CRC_EXTRA, and a receiver that does
not know them ignores the extra bytes); :func:`opaque_id_of` reads them back from a received
message's raw bytes.
"""

from __future__ import annotations

import enum
import logging
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, Protocol, Sequence

from pymavlink.dialects.v20 import common as mavlink

from mission.mission_items import (
    ACCEPTED,
    EMPTY_PLAN,
    MISSION_TYPE_ALL,
    MISSION_TYPE_FENCE,
    MISSION_TYPE_MISSION,
    MISSION_TYPE_RALLY,
    ItemConversionError,
    MissionPlan,
    Verdict,
    WireItem,
    mission_result_name,
    mission_type_name,
)

log = logging.getLogger(__name__)

DENIED = mavlink.MAV_MISSION_DENIED
CANCELLED = mavlink.MAV_MISSION_OPERATION_CANCELLED
UNSUPPORTED = mavlink.MAV_MISSION_UNSUPPORTED
INVALID_SEQUENCE = mavlink.MAV_MISSION_INVALID_SEQUENCE
AUTOPILOT_COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1
MISSIONPLANNER_COMPID = mavlink.MAV_COMP_ID_MISSIONPLANNER  # 190
GCS_SYSID = 255

MSG_COUNT = mavlink.MAVLINK_MSG_ID_MISSION_COUNT
MSG_ITEM = mavlink.MAVLINK_MSG_ID_MISSION_ITEM
MSG_ITEM_INT = mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT
MSG_REQUEST = mavlink.MAVLINK_MSG_ID_MISSION_REQUEST
MSG_REQUEST_INT = mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_INT
MSG_REQUEST_LIST = mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_LIST
MSG_ACK = mavlink.MAVLINK_MSG_ID_MISSION_ACK
MSG_CLEAR_ALL = mavlink.MAVLINK_MSG_ID_MISSION_CLEAR_ALL
MSG_CURRENT = mavlink.MAVLINK_MSG_ID_MISSION_CURRENT


# --- MAVLink 2 extension fields the dialect lacks --------------------------------------------------------
class _MissionAckWithId(mavlink.MAVLink_mission_ack_message):
    _wire = struct.Struct("<BBBBI")  # target_system, target_component, type, [ext] mission_type, opaque_id

    def __init__(self, target_system: int, target_component: int, type: int, mission_type: int = 0,
                 opaque_id: int = 0) -> None:
        super().__init__(target_system, target_component, type, mission_type)
        self.opaque_id = opaque_id
        self._fieldnames = [*mavlink.MAVLink_mission_ack_message.fieldnames, "opaque_id"]

    def pack(self, mav: mavlink.MAVLink, force_mavlink1: bool = False) -> bytes:
        payload = self._wire.pack(self.target_system, self.target_component, self.type, self.mission_type, self.opaque_id)
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)


class _MissionCountWithId(mavlink.MAVLink_mission_count_message):
    _wire = struct.Struct("<HBBBI")  # count, target_system, target_component, [ext] mission_type, opaque_id

    def __init__(self, target_system: int, target_component: int, count: int, mission_type: int = 0,
                 opaque_id: int = 0) -> None:
        super().__init__(target_system, target_component, count, mission_type)
        self.opaque_id = opaque_id
        self._fieldnames = [*mavlink.MAVLink_mission_count_message.fieldnames, "opaque_id"]

    def pack(self, mav: mavlink.MAVLink, force_mavlink1: bool = False) -> bytes:
        payload = self._wire.pack(self.count, self.target_system, self.target_component, self.mission_type, self.opaque_id)
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)


class _MissionCurrentWithIds(mavlink.MAVLink_mission_current_message):
    # seq, [ext] total, mission_state, mission_mode, mission_id, fence_id, rally_points_id
    _wire = struct.Struct("<HHBBIII")

    def __init__(self, seq: int, total: int = 0, mission_state: int = 0, mission_mode: int = 0,
                 mission_id: int = 0, fence_id: int = 0, rally_points_id: int = 0) -> None:
        super().__init__(seq, total, mission_state, mission_mode)
        self.mission_id = mission_id
        self.fence_id = fence_id
        self.rally_points_id = rally_points_id
        self._fieldnames = [*mavlink.MAVLink_mission_current_message.fieldnames, "mission_id", "fence_id",
                            "rally_points_id"]

    def pack(self, mav: mavlink.MAVLink, force_mavlink1: bool = False) -> bytes:
        payload = self._wire.pack(self.seq, self.total, self.mission_state, self.mission_mode, self.mission_id,
                                  self.fence_id, self.rally_points_id)
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)


def mission_ack_message(*, target_system: int, target_component: int, result: int, mission_type: int,
                        opaque_id: int = 0) -> mavlink.MAVLink_mission_ack_message:
    """MISSION_ACK with the ``opaque_id`` extension (0 = none, e.g. on errors)."""
    return _MissionAckWithId(target_system, target_component, result, mission_type, opaque_id)


def mission_count_message(*, target_system: int, target_component: int, count: int, mission_type: int,
                          opaque_id: int = 0) -> mavlink.MAVLink_mission_count_message:
    """MISSION_COUNT with the ``opaque_id`` extension (0 on upload, the plan's id on download)."""
    return _MissionCountWithId(target_system, target_component, count, mission_type, opaque_id)


def mission_current_message(*, seq: int, total: int, mission_state: int, mission_mode: int = 0,
                            mission_id: int = 0, fence_id: int = 0,
                            rally_points_id: int = 0) -> mavlink.MAVLink_mission_current_message:
    """MISSION_CURRENT with ``mission_id`` (= the plan's opaque_id), ``fence_id``, ``rally_points_id``."""
    return _MissionCurrentWithIds(seq, total, mission_state, mission_mode, mission_id, fence_id, rally_points_id)


_EXTENSION_OFFSETS = {
    MSG_ACK: ("opaque_id", 4),
    MSG_COUNT: ("opaque_id", 5),
    MSG_CURRENT: ("mission_id", 6),
}


def opaque_id_of(msg: mavlink.MAVLink_message) -> int:
    """MISSION_ACK.opaque_id, MISSION_COUNT.opaque_id or MISSION_CURRENT.mission_id; 0 if absent."""
    name, offset = _EXTENSION_OFFSETS.get(msg.get_msgId(), (None, -1))
    if name is None:
        return 0
    value = getattr(msg, name, None)
    if isinstance(value, int):
        return value
    buf = msg.get_msgbuf()
    if not buf:
        return 0
    header = 10 if buf[0] == mavlink.PROTOCOL_MARKER_V2 else 6
    payload = bytes(buf[header: header + buf[1]])
    payload += b"\x00" * max(0, offset + 4 - len(payload))  # MAVLink 2 trims trailing zero bytes
    return struct.unpack_from("<I", payload, offset)[0]


# --- common values -------------------------------------------------------------------------------------------
Address = tuple  # (host, port) as the transport reports it (asyncio / socket.recvfrom)


@dataclass(frozen=True)
class Sender:
    """Who a message came from, and so who a transfer belongs to: the transport ``address``
    (None on a transport without one: a serial line, an in-memory test) and the MAVLink ids.

    The ids alone do not tell two ground stations apart: QGroundControl and ``lauv-mission`` are
    both 255/190 by default, and with sessions keyed by the ids a second one's MISSION_COUNT was
    taken for the first restarting, so the vehicle stored (and ACKed) C0 C1 A2 A3 (issue 11).
    """

    address: Address | None
    system: int
    component: int

    @property
    def ids(self) -> tuple[int, int]:
        return self.system, self.component

    def __str__(self) -> str:
        ids = f"{self.system}/{self.component}"
        if self.address is None:
            return ids
        return f"{ids} at {self.address[0]}:{self.address[1]}"


@dataclass(frozen=True, kw_only=True)
class MissionTimeouts:
    """The spec's recommended values (QGroundControl uses exactly these)."""

    default_s: float = 1.5
    item_s: float = 0.25
    max_retries: int = 5

    def __post_init__(self) -> None:
        if not (self.default_s > 0 and self.item_s > 0):
            raise ValueError("timeouts must be > 0")
        if not (isinstance(self.max_retries, int) and self.max_retries >= 0):
            raise ValueError(f"max_retries must be an integer >= 0, got {self.max_retries}")

    @property
    def session_expiry_s(self) -> float:
        """How long an idle download session or a finished upload's memo is kept."""
        return self.default_s * (self.max_retries + 1)


@dataclass(frozen=True)
class Outgoing:
    """A message to send to ``target_system``/``target_component`` (``peer``: the caller's token)."""

    message: mavlink.MAVLink_message
    target_system: int
    target_component: int
    peer: object | None = None


@dataclass(frozen=True)
class PlanAccepted:
    """The vehicle replaced its plan (upload accepted, count-0 upload or MISSION_CLEAR_ALL)."""

    plan: MissionPlan
    previous: MissionPlan
    source_system: int
    source_component: int
    peer: object | None = None
    source_address: Address | None = None


@dataclass(frozen=True)
class UploadFailed:
    """An upload that did not replace the plan; ``result`` None = timed out."""

    result: int | None
    reason: str
    source_system: int
    source_component: int
    peer: object | None = None
    source_address: Address | None = None
    mission_type: int = MISSION_TYPE_MISSION

    @property
    def name(self) -> str:
        return "TIMEOUT" if self.result is None else mission_result_name(self.result)


Operation = Literal["upload", "download", "clear"]


@dataclass(frozen=True)
class OperationResult:
    """How a ground-station operation ended. ``result`` is the MAV_MISSION code, None = TIMEOUT."""

    operation: Operation
    result: int | None
    mission_type: int
    plan: MissionPlan | None = None  # download: what was received; upload: what was sent
    opaque_id: int = 0
    detail: str = ""
    sent_all_items: bool = False  # upload: every item went out (a TIMEOUT may then hide an accept)

    @property
    def ok(self) -> bool:
        return self.result == ACCEPTED

    @property
    def timed_out(self) -> bool:
        return self.result is None

    @property
    def name(self) -> str:
        return "TIMEOUT" if self.result is None else mission_result_name(self.result)


@dataclass(frozen=True)
class OperationFinished:
    result: OperationResult


@dataclass(frozen=True)
class Step:
    messages: tuple[Outgoing, ...] = ()
    events: tuple[object, ...] = ()

    def __add__(self, other: Step) -> Step:
        return Step(self.messages + other.messages, self.events + other.events)


NOTHING = Step()


class PlanValidator(Protocol):
    """What the vehicle checks (:class:`mission.mission_items.MissionValidator` implements it)."""

    def check_count(self, count: int, mission_type: int) -> Verdict: ...
    def validate(self, items: Sequence[WireItem]) -> Verdict: ...


def _empty_plan(mission_type: int) -> MissionPlan:
    return EMPTY_PLAN if mission_type == MISSION_TYPE_MISSION else MissionPlan(mission_type=mission_type)


def _source(msg: mavlink.MAVLink_message) -> tuple[int, int]:
    return msg.get_srcSystem(), msg.get_srcComponent()


def _sender(msg: mavlink.MAVLink_message, address: Address | None) -> Sender:
    return Sender(address, msg.get_srcSystem(), msg.get_srcComponent())


def _mission_type(msg: mavlink.MAVLink_message) -> int:
    return int(getattr(msg, "mission_type", MISSION_TYPE_MISSION))


# --- the vehicle side -----------------------------------------------------------------------------------------
@dataclass
class _Upload:
    owner: Sender
    peer: object | None
    mission_type: int
    count: int
    items: list[WireItem] = field(default_factory=list)
    retries: int = 0
    deadline_s: float = 0.0
    # Senders whose stray messages were already logged at INFO during this upload: one line per
    # intruder, not one per item (a 500-item push would otherwise flood the log).
    intruders_logged: set[Sender] = field(default_factory=set)


@dataclass
class _DownloadSession:
    plan: MissionPlan
    peer: object | None
    expires_s: float


@dataclass(frozen=True)
class _Finished:
    """A finished upload, so that a re-sent last item (the final ACK was lost) gets the ACK again."""

    count: int
    result: int
    mission_type: int
    opaque_id: int
    expires_s: float


class VehicleMissionServer:
    """The vehicle's end of the mission protocol; holds the accepted plan.

    Route every message in :attr:`HANDLED_MSG_IDS` to :meth:`receive` with the sender's transport
    ``address`` (MISSION_SET_CURRENT and MAV_CMD_DO_SET_MISSION_CURRENT stay with the service: it
    calls :meth:`set_current`), send the returned messages to their ``peer``, call :meth:`poll`
    every tick (or at :attr:`next_deadline_s`). Every session (upload, download, the memo of a
    finished upload) belongs to one :class:`Sender`, address and ids. :attr:`plan` is the
    accepted plan (immutable); ``on_plan_accepted`` (and the :class:`PlanAccepted` event) fires,
    before the ACK is returned, whenever it changes.
    """

    HANDLED_MSG_IDS = frozenset({MSG_COUNT, MSG_ITEM, MSG_ITEM_INT, MSG_REQUEST, MSG_REQUEST_INT, MSG_REQUEST_LIST,
                                 MSG_ACK, MSG_CLEAR_ALL})

    def __init__(
        self,
        *,
        validator: PlanValidator,
        sysid: int,
        compid: int = AUTOPILOT_COMPID,
        plan: MissionPlan = EMPTY_PLAN,
        timeouts: MissionTimeouts = MissionTimeouts(),
        on_plan_accepted: Callable[[PlanAccepted], None] | None = None,
        fence_validator: PlanValidator | None = None,
        rally_validator: PlanValidator | None = None,
    ) -> None:
        if plan.mission_type != MISSION_TYPE_MISSION:
            raise ValueError("plan must be a MISSION plan (load FENCE and RALLY plans with load_plan)")
        self.sysid = sysid
        self.compid = compid
        # A mission type is stored iff it has a validator; the others are answered as before
        # (upload UNSUPPORTED, download empty) so a GCS never hangs on them.
        self._validators: dict[int, PlanValidator] = {MISSION_TYPE_MISSION: validator}
        if fence_validator is not None:
            self._validators[MISSION_TYPE_FENCE] = fence_validator
        if rally_validator is not None:
            self._validators[MISSION_TYPE_RALLY] = rally_validator
        self._timeouts = timeouts
        self._on_plan_accepted = on_plan_accepted
        self._plans: dict[int, MissionPlan] = {t: _empty_plan(t) for t in self._validators}
        self._plans[MISSION_TYPE_MISSION] = plan
        self._current_seq = 0
        self._upload: _Upload | None = None
        # Both expire after session_expiry_s; their number is bounded by the senders the
        # transport admits (the service caps ground stations per link).
        self._downloads: dict[Sender, _DownloadSession] = {}
        self._finished: dict[Sender, _Finished] = {}
        self._handlers = {
            MSG_COUNT: self._on_count,
            MSG_ITEM: self._on_item,
            MSG_ITEM_INT: self._on_item,
            MSG_REQUEST: self._on_request,
            MSG_REQUEST_INT: self._on_request,
            MSG_REQUEST_LIST: self._on_request_list,
            MSG_ACK: self._on_ack,
            MSG_CLEAR_ALL: self._on_clear_all,
        }

    # --- state ------------------------------------------------------------------------------------
    @property
    def validator(self) -> PlanValidator:
        """The MISSION plan's checks (:meth:`set_validator` for the other types)."""
        return self._validators[MISSION_TYPE_MISSION]

    @validator.setter
    def validator(self, validator: PlanValidator) -> None:
        """Replace the checks (e.g. after PLN_CLEARANCE changed); a running upload uses the new ones."""
        self._validators[MISSION_TYPE_MISSION] = validator

    def set_validator(self, mission_type: int, validator: PlanValidator) -> None:
        """Replace the checks of a stored mission type (not a way to start storing one)."""
        if mission_type not in self._validators:
            raise ValueError(f"{mission_type_name(mission_type)} plans are not stored by this server")
        self._validators[mission_type] = validator

    @property
    def stored_types(self) -> frozenset[int]:
        return frozenset(self._validators)

    @property
    def plan(self) -> MissionPlan:
        """The accepted MISSION plan (never a partial upload)."""
        return self._plans[MISSION_TYPE_MISSION]

    def plan_of(self, mission_type: int) -> MissionPlan:
        """The accepted plan of ``mission_type`` (an empty one for a type not stored)."""
        return self._plans.get(mission_type) or _empty_plan(mission_type)

    @property
    def current_seq(self) -> int:
        return self._current_seq

    @property
    def busy(self) -> bool:
        """An upload is in progress."""
        return self._upload is not None

    @property
    def uploader(self) -> tuple[int, int] | None:
        """The running upload's sysid/compid (see :attr:`upload_owner` for its address too)."""
        return self._upload.owner.ids if self._upload is not None else None

    @property
    def upload_owner(self) -> Sender | None:
        return self._upload.owner if self._upload is not None else None

    @property
    def next_deadline_s(self) -> float | None:
        times = [u.deadline_s for u in (self._upload,) if u is not None]
        times += [s.expires_s for s in self._downloads.values()]
        times += [f.expires_s for f in self._finished.values()]
        return min(times) if times else None

    def set_current(self, seq: int) -> str | None:
        """Make ``seq`` the current item; None if done, else why not (for a STATUSTEXT)."""
        plan = self.plan
        if not isinstance(seq, int) or not 0 <= seq < len(plan):
            return f"mission item {seq} does not exist (plan has {len(plan)} items)"
        self._current_seq = seq
        return None

    def load_plan(self, plan: MissionPlan) -> Verdict:
        """Install a stored plan of its mission type (e.g. at start) if it validates; no event, no callback."""
        validator = self._validators.get(plan.mission_type)
        if validator is None:
            return Verdict(UNSUPPORTED, reason=f"{mission_type_name(plan.mission_type)} plans are not stored")
        verdict = validator.check_count(len(plan), plan.mission_type)
        if verdict.accepted:
            verdict = validator.validate(plan.wire_items)
        if verdict.accepted:
            self._plans[plan.mission_type] = plan
            if plan.mission_type == MISSION_TYPE_MISSION:
                self._current_seq = 0
        return verdict

    def handles(self, msg: mavlink.MAVLink_message) -> bool:
        return msg.get_msgId() in self.HANDLED_MSG_IDS

    # --- events in ---------------------------------------------------------------------------------
    def receive(self, msg: mavlink.MAVLink_message, *, now_s: float, peer: object | None = None,
                address: Address | None = None) -> Step:
        """``address``: where the message came from, (host, port), as data; None on a transport
        without addresses (then the ids alone identify a sender, as before)."""
        handler = self._handlers.get(msg.get_msgId())
        if handler is None:
            return NOTHING
        if getattr(msg, "target_system", 0) not in (0, self.sysid) or getattr(msg, "target_component", 0) not in (0, self.compid):
            return NOTHING
        return handler(msg, _sender(msg, address), now_s, peer)

    def poll(self, *, now_s: float) -> Step:
        step = NOTHING
        up = self._upload
        if up is not None and now_s >= up.deadline_s:
            up.retries += 1
            if up.retries > self._timeouts.max_retries:
                expected = len(up.items)
                log.warning("mission upload from %s: no item %d after %d requests, cancelled (old plan kept)",
                            up.owner, expected, up.retries)
                step = self._end_upload(up, CANCELLED, now_s, reason=f"timed out waiting for item {expected}",
                                        timed_out=True)
            else:
                step = Step((self._request(up, now_s),))
        for key in [k for k, s in self._downloads.items() if now_s >= s.expires_s]:
            del self._downloads[key]
        for key in [k for k, f in self._finished.items() if now_s >= f.expires_s]:
            del self._finished[key]
        return step

    # --- handlers ----------------------------------------------------------------------------------
    def _ack(self, to: Sender, peer, result: int, mission_type: int, opaque_id: int = 0) -> Outgoing:
        msg = mission_ack_message(target_system=to.system, target_component=to.component, result=result,
                                  mission_type=mission_type, opaque_id=opaque_id)
        return Outgoing(msg, to.system, to.component, peer)

    def _request(self, up: _Upload, now_s: float) -> Outgoing:
        seq = len(up.items)
        up.deadline_s = now_s + self._timeouts.item_s
        # Addressed to the sender of MISSION_COUNT: MAVProxy drops requests for other ids.
        msg = mavlink.MAVLink_mission_request_int_message(
            target_system=up.owner.system, target_component=up.owner.component, seq=seq, mission_type=up.mission_type)
        return Outgoing(msg, up.owner.system, up.owner.component, up.peer)

    def _ignored(self, up: _Upload, sender: Sender, what: str) -> Step:
        """A transfer message from someone who does not own the running upload: it must not touch
        it. Logged once per intruder per upload at INFO (then DEBUG), never answered: the owner's
        MISSION_COUNT denial already told it, and an answer per stray item would be a flood."""
        level = logging.DEBUG if sender in up.intruders_logged else logging.INFO
        up.intruders_logged.add(sender)
        log.log(level, "mission %s from %s ignored: upload by %s in progress", what, sender, up.owner)
        return NOTHING

    def _on_count(self, msg, sender: Sender, now_s: float, peer) -> Step:
        mission_type = _mission_type(msg)
        count = int(msg.count)
        up = self._upload
        if up is not None and up.owner != sender:
            # Whoever it claims to be: the same ids from another address are another ground station.
            reason = f"upload by {up.owner} in progress"
            log.info("mission upload from %s refused: %s", sender, reason)
            return Step((self._ack(sender, peer, DENIED, mission_type),),
                        (UploadFailed(DENIED, reason, sender.system, sender.component, peer, sender.address,
                                      mission_type),))
        # The same ground station starting again restarts from item 0: continuing a partial upload
        # could mix two plans if it changed the mission in between.
        self._upload = None
        self._downloads.pop(sender, None)
        self._finished.pop(sender, None)
        validator = self._validators.get(mission_type)
        if validator is None:
            verdict = Verdict(UNSUPPORTED, reason=f"{mission_type_name(mission_type)} plans are not supported")
        else:
            verdict = validator.check_count(count, mission_type)
        if not verdict.accepted:
            log.info("mission upload of %d %s items refused: %s", count, mission_type_name(mission_type), verdict)
            return Step((self._ack(sender, peer, verdict.result, mission_type),),
                        (UploadFailed(verdict.result, str(verdict), sender.system, sender.component, peer,
                                      sender.address, mission_type),))
        if count == 0:  # an empty upload is a clear
            return self._replace(MissionPlan(mission_type=mission_type), sender, peer, now_s, count=0)
        up = _Upload(owner=sender, peer=peer, mission_type=mission_type, count=count)
        self._upload = up
        log.info("mission upload of %d %s items from %s", count, mission_type_name(mission_type), sender)
        return Step((self._request(up, now_s),))

    def _on_item(self, msg, sender: Sender, now_s: float, peer) -> Step:
        up = self._upload
        seq = int(msg.seq)
        if up is None or up.owner != sender:
            step = self._after_upload_item(sender, seq, _mission_type(msg), peer)
            if up is not None and not step.messages:
                return self._ignored(up, sender, f"item {seq}")
            return step
        if _mission_type(msg) != up.mission_type:
            log.debug("item for mission type %d during a %d upload dropped", _mission_type(msg), up.mission_type)
            return NOTHING
        expected = len(up.items)
        if seq < expected:
            return NOTHING  # a duplicate: harmless; the timer re-requests if the next one is lost
        if seq > expected:
            log.debug("mission item %d out of order (expected %d): dropped, re-requested", seq, expected)
            return Step((self._request(up, now_s),))
        try:
            item = WireItem.from_message(msg)
        except ItemConversionError as exc:
            return self._end_upload(up, exc.result, now_s, reason=f"item {seq}: {exc}")
        up.items.append(item)
        up.retries = 0
        if len(up.items) < up.count:
            return Step((self._request(up, now_s),))
        verdict = self._validators[up.mission_type].validate(up.items)
        if not verdict.accepted:
            log.info("mission upload from %s refused: %s", sender, verdict)
            return self._end_upload(up, verdict.result, now_s, reason=str(verdict))
        try:
            plan = MissionPlan.from_wire(up.items, up.mission_type)
        except ValueError as exc:  # a validator that let through what the model cannot hold
            log.error("validated plan could not be built: %s", exc)
            return self._end_upload(up, mavlink.MAV_MISSION_ERROR, now_s, reason=str(exc))
        self._upload = None
        return self._replace(plan, sender, peer or up.peer, now_s, count=up.count)

    def _after_upload_item(self, sender: Sender, seq: int, mission_type: int, peer) -> Step:
        """An item outside the sender's own upload: a re-sent final item gets the final ACK again,
        from the memo of THAT sender's last upload (never another's, even with the same ids)."""
        done = self._finished.get(sender)
        if done is None or done.mission_type != mission_type:
            return NOTHING  # stray (late duplicate, or an upload we never started): ignore
        if done.result == ACCEPTED and seq == done.count - 1:
            return Step((self._ack(sender, peer, ACCEPTED, done.mission_type, done.opaque_id),))
        if done.result != ACCEPTED and seq < done.count:
            return Step((self._ack(sender, peer, done.result, done.mission_type),))
        return NOTHING

    def _end_upload(self, up: _Upload, result: int, now_s: float, *, reason: str, timed_out: bool = False) -> Step:
        self._upload = None
        self._finished[up.owner] = _Finished(up.count, result, up.mission_type, 0,
                                             now_s + self._timeouts.session_expiry_s)
        return Step((self._ack(up.owner, up.peer, result, up.mission_type),),
                    (UploadFailed(None if timed_out else result, reason, up.owner.system, up.owner.component, up.peer,
                                  up.owner.address, up.mission_type),))

    def _replace(self, plan: MissionPlan, sender: Sender, peer, now_s: float, *, count: int) -> Step:
        previous = self._plans[plan.mission_type]
        self._plans[plan.mission_type] = plan
        if plan.mission_type == MISSION_TYPE_MISSION:
            self._current_seq = 0
        self._finished[sender] = _Finished(count, ACCEPTED, plan.mission_type, plan.opaque_id,
                                           now_s + self._timeouts.session_expiry_s)
        event = PlanAccepted(plan, previous, sender.system, sender.component, peer, sender.address)
        log.info("%s plan of %d items accepted from %s (opaque_id 0x%08x)", mission_type_name(plan.mission_type),
                 len(plan), sender, plan.opaque_id)
        if self._on_plan_accepted is not None:
            try:
                self._on_plan_accepted(event)
            except Exception:  # the plan is accepted in memory either way; persistence is the caller's
                log.exception("on_plan_accepted callback failed")
        return Step((self._ack(sender, peer, ACCEPTED, plan.mission_type, plan.opaque_id),), (event,))

    def _snapshot(self, mission_type: int) -> MissionPlan:
        return self.plan_of(mission_type)

    def _on_request_list(self, msg, sender: Sender, now_s: float, peer) -> Step:
        mission_type = _mission_type(msg)
        events: tuple = ()
        up = self._upload
        if up is not None and up.owner == sender:  # the uploader changed its mind
            self._upload = None
            events = (UploadFailed(CANCELLED, "superseded by a download", sender.system, sender.component, peer,
                                   sender.address, up.mission_type),)
        if mission_type not in (MISSION_TYPE_MISSION, MISSION_TYPE_FENCE, MISSION_TYPE_RALLY):
            return Step((self._ack(sender, peer, UNSUPPORTED, mission_type),), events)
        # A type not stored is an empty plan, so a GCS asking for it does not hang.
        # Anyone else may download meanwhile: from the accepted plan, never the partial upload.
        plan = self._snapshot(mission_type)
        self._downloads[sender] = _DownloadSession(plan, peer, now_s + self._timeouts.session_expiry_s)
        opaque = plan.opaque_id if mission_type in self._validators else 0
        msg_out = mission_count_message(target_system=sender.system, target_component=sender.component,
                                        count=len(plan), mission_type=mission_type, opaque_id=opaque)
        return Step((Outgoing(msg_out, sender.system, sender.component, peer),), events)

    def _on_request(self, msg, sender: Sender, now_s: float, peer) -> Step:
        mission_type = _mission_type(msg)
        session = self._downloads.get(sender)  # the sender's own snapshot, never another's
        if session is not None and session.plan.mission_type == mission_type:
            plan = session.plan
            session.expires_s = now_s + self._timeouts.session_expiry_s
        elif mission_type in (MISSION_TYPE_MISSION, MISSION_TYPE_FENCE, MISSION_TYPE_RALLY):
            plan = self._snapshot(mission_type)  # a request without MISSION_REQUEST_LIST first
        else:
            return Step((self._ack(sender, peer, UNSUPPORTED, mission_type),))
        seq = int(msg.seq)
        if not 0 <= seq < len(plan):
            self._downloads.pop(sender, None)
            return Step((self._ack(sender, peer, INVALID_SEQUENCE, mission_type),))
        wire = plan.wire_items[seq]
        current = 1 if mission_type == MISSION_TYPE_MISSION and seq == self._current_seq else 0
        # MISSION_ITEM_INT also for a legacy MISSION_REQUEST (the spec's rule).
        item = wire.replace(current=current).to_message(target_system=sender.system, target_component=sender.component)
        return Step((Outgoing(item, sender.system, sender.component, peer),))

    def _on_ack(self, msg, sender: Sender, now_s: float, peer) -> Step:
        up = self._upload
        if up is not None and up.owner == sender:
            if msg.type == ACCEPTED:
                return NOTHING  # e.g. the late final ACK of an earlier download: not a cancel
            log.info("mission upload from %s ended by the ground station (%s); old plan kept",
                     sender, mission_result_name(msg.type))
            self._upload = None
            return Step((), (UploadFailed(msg.type, "ended by the ground station", sender.system, sender.component,
                                          peer, sender.address),))
        # A download finished (or was cancelled) by its requester: only the sender's own session.
        if self._downloads.pop(sender, None) is None and up is not None and msg.type != ACCEPTED:
            return self._ignored(up, sender, f"ACK {mission_result_name(msg.type)}")  # not the owner's cancel
        return NOTHING

    def _on_clear_all(self, msg, sender: Sender, now_s: float, peer) -> Step:
        mission_type = _mission_type(msg)
        up = self._upload
        if up is not None and up.owner != sender:
            log.info("MISSION_CLEAR_ALL from %s refused: upload by %s in progress", sender, up.owner)
            return Step((self._ack(sender, peer, DENIED, mission_type),))
        if mission_type in self._validators or mission_type == MISSION_TYPE_ALL:
            self._upload = None
            self._downloads.pop(sender, None)
            if mission_type != MISSION_TYPE_ALL:
                return self._replace(_empty_plan(mission_type), sender, peer, now_s, count=0)
            # ALL: every stored plan, each its own PlanAccepted (so each is persisted); one ACK,
            # echoing the type that was asked for.
            events: tuple = ()
            for stored in sorted(self._validators):
                events += self._replace(_empty_plan(stored), sender, peer, now_s, count=0).events
            ack = self._ack(sender, peer, ACCEPTED, MISSION_TYPE_ALL, EMPTY_PLAN.opaque_id)
            return Step((ack,), events)
        if mission_type in (MISSION_TYPE_FENCE, MISSION_TYPE_RALLY):
            return Step((self._ack(sender, peer, ACCEPTED, mission_type),))  # not stored, nothing to clear
        return Step((self._ack(sender, peer, UNSUPPORTED, mission_type),))


# --- the ground-station side ------------------------------------------------------------------------------------
class _Phase(enum.Enum):
    COUNT = "awaiting first request"
    UPLOAD_ITEMS = "sending items"
    LIST = "awaiting count"
    DOWNLOAD_ITEMS = "receiving items"
    CLEAR = "awaiting clear ack"


class GcsMissionClient:
    """A ground station's end: one operation at a time, each ending in an :class:`OperationResult`.

    Start an operation (:meth:`upload`, :meth:`download`, :meth:`clear`), send its messages, feed
    replies to :meth:`receive` and call :meth:`poll`; the operation is over when a step carries
    :class:`OperationFinished` (also :attr:`result`). Only messages from ``target_system`` /
    ``target_component`` and addressed to us (or broadcast) are considered.
    """

    def __init__(
        self,
        *,
        target_system: int,
        target_component: int = AUTOPILOT_COMPID,
        sysid: int = GCS_SYSID,
        compid: int = MISSIONPLANNER_COMPID,
        timeouts: MissionTimeouts = MissionTimeouts(),
    ) -> None:
        self.target_system = target_system
        self.target_component = target_component
        self.sysid = sysid
        self.compid = compid
        self._timeouts = timeouts
        self._op: Operation | None = None
        self._phase: _Phase | None = None
        self._mission_type = MISSION_TYPE_MISSION
        self._plan: MissionPlan | None = None
        self._count = 0
        self._items: list[WireItem] = []
        self._opaque_id = 0
        self._sent_all = False
        self._retries = 0
        self._deadline_s: float | None = None
        self._last: Outgoing | None = None
        self.result: OperationResult | None = None

    @property
    def busy(self) -> bool:
        return self._op is not None

    @property
    def next_deadline_s(self) -> float | None:
        return self._deadline_s

    # --- operations ----------------------------------------------------------------------------------
    def upload(self, plan: MissionPlan, *, now_s: float) -> Step:
        self._start("upload", plan.mission_type)
        self._plan = plan
        self._count = len(plan)
        self._phase = _Phase.COUNT
        msg = mission_count_message(target_system=self.target_system, target_component=self.target_component,
                                    count=len(plan), mission_type=plan.mission_type)
        return self._send(msg, now_s, self._timeouts.default_s)

    def download(self, *, now_s: float, mission_type: int = MISSION_TYPE_MISSION) -> Step:
        self._start("download", mission_type)
        self._phase = _Phase.LIST
        msg = mavlink.MAVLink_mission_request_list_message(
            target_system=self.target_system, target_component=self.target_component, mission_type=mission_type)
        return self._send(msg, now_s, self._timeouts.default_s)

    def clear(self, *, now_s: float, mission_type: int = MISSION_TYPE_MISSION) -> Step:
        self._start("clear", mission_type)
        self._phase = _Phase.CLEAR
        msg = mavlink.MAVLink_mission_clear_all_message(
            target_system=self.target_system, target_component=self.target_component, mission_type=mission_type)
        return self._send(msg, now_s, self._timeouts.default_s)

    def cancel(self, *, now_s: float) -> Step:
        """Abort the running operation (MISSION_ACK OPERATION_CANCELLED to the vehicle)."""
        if self._op is None:
            return NOTHING
        return self._finish(CANCELLED, detail="cancelled", notify=CANCELLED)

    # --- events in -----------------------------------------------------------------------------------
    def receive(self, msg: mavlink.MAVLink_message, *, now_s: float) -> Step:
        if self._op is None:
            return NOTHING
        if _source(msg) != (self.target_system, self.target_component):
            return NOTHING
        if getattr(msg, "target_system", 0) not in (0, self.sysid) or getattr(msg, "target_component", 0) not in (0, self.compid):
            return NOTHING
        msg_id = msg.get_msgId()
        if msg_id == MSG_ACK:
            return self._on_ack(msg)
        if _mission_type(msg) != self._mission_type:
            return NOTHING
        if msg_id in (MSG_REQUEST_INT, MSG_REQUEST) and self._op == "upload":
            return self._on_request(msg, now_s)
        if msg_id == MSG_COUNT and self._op == "download":
            return self._on_count(msg, now_s)
        if msg_id in (MSG_ITEM_INT, MSG_ITEM) and self._op == "download":
            return self._on_item(msg, now_s)
        return NOTHING

    def poll(self, *, now_s: float) -> Step:
        if self._op is None or self._deadline_s is None or now_s < self._deadline_s:
            return NOTHING
        self._retries += 1
        if self._retries > self._timeouts.max_retries:
            log.info("mission %s: no answer after %d retries (%s)", self._op, self._timeouts.max_retries,
                     self._phase.value if self._phase else "")
            notify = None if self._op == "clear" else CANCELLED  # tell the vehicle to go idle too
            return self._finish(None, detail=f"no answer while {self._phase.value if self._phase else ''}", notify=notify)
        assert self._last is not None
        timeout = self._timeouts.item_s if self._phase is _Phase.DOWNLOAD_ITEMS else self._timeouts.default_s
        self._deadline_s = now_s + timeout
        return Step((self._last,))

    # --- internals -----------------------------------------------------------------------------------
    def _start(self, op: Operation, mission_type: int) -> None:
        if self._op is not None:
            raise RuntimeError(f"a mission {self._op} is already in progress")
        self._op = op
        self._mission_type = mission_type
        self._plan = None
        self._count = 0
        self._items = []
        self._opaque_id = 0
        self._sent_all = False
        self._retries = 0
        self.result = None

    def _send(self, msg: mavlink.MAVLink_message, now_s: float, timeout_s: float) -> Step:
        out = Outgoing(msg, self.target_system, self.target_component)
        self._last = out
        self._deadline_s = now_s + timeout_s
        return Step((out,))

    def _finish(self, result: int | None, *, detail: str = "", notify: int | None = None,
                plan: MissionPlan | None = None) -> Step:
        assert self._op is not None
        res = OperationResult(
            operation=self._op, result=result, mission_type=self._mission_type,
            plan=plan if plan is not None else self._plan, opaque_id=self._opaque_id, detail=detail,
            sent_all_items=self._sent_all,
        )
        messages: tuple[Outgoing, ...] = ()
        if notify is not None:
            ack = mission_ack_message(target_system=self.target_system, target_component=self.target_component,
                                      result=notify, mission_type=self._mission_type)
            messages = (Outgoing(ack, self.target_system, self.target_component),)
        self._op = None
        self._phase = None
        self._deadline_s = None
        self._last = None
        self.result = res
        return Step(messages, (OperationFinished(res),))

    def _on_ack(self, msg) -> Step:
        mission_type = _mission_type(msg)
        if mission_type != self._mission_type and self._mission_type != MISSION_TYPE_ALL:
            return NOTHING
        result = int(msg.type)
        if self._op == "upload" and result == ACCEPTED:
            if self._count > 0 and not self._sent_all:
                return NOTHING  # an ACCEPTED before we sent the last item is stale (an earlier operation)
            self._opaque_id = opaque_id_of(msg)
            return self._finish(ACCEPTED)
        if self._op == "download" and result == ACCEPTED:
            return NOTHING  # vehicles do not ACK downloads; a stray ACCEPTED means nothing here
        if self._op == "clear":
            self._opaque_id = opaque_id_of(msg)
        return self._finish(result, detail=f"vehicle answered {mission_result_name(result)}")

    def _on_request(self, msg, now_s: float) -> Step:
        assert self._plan is not None
        seq = int(msg.seq)
        if not 0 <= seq < self._count:
            log.debug("vehicle requested item %d of %d: ignored", seq, self._count)
            return NOTHING
        self._phase = _Phase.UPLOAD_ITEMS
        self._retries = 0
        if seq == self._count - 1:
            self._sent_all = True
        item = self._plan.wire_items[seq].to_message(target_system=self.target_system,
                                                     target_component=self.target_component)
        # The vehicle drives the pace and re-requests; our own timer only nudges with the last item
        # (it also brings back the final ACK if that was lost).
        return self._send(item, now_s, self._timeouts.default_s)

    def _on_count(self, msg, now_s: float) -> Step:
        if self._phase is not _Phase.LIST:
            return NOTHING  # a duplicate answer to a re-sent MISSION_REQUEST_LIST
        self._count = int(msg.count)
        self._opaque_id = opaque_id_of(msg)
        self._retries = 0
        if self._count == 0:
            return self._finish_download()
        self._phase = _Phase.DOWNLOAD_ITEMS
        return self._request_item(now_s)

    def _request_item(self, now_s: float) -> Step:
        msg = mavlink.MAVLink_mission_request_int_message(
            target_system=self.target_system, target_component=self.target_component, seq=len(self._items),
            mission_type=self._mission_type)
        return self._send(msg, now_s, self._timeouts.item_s)

    def _on_item(self, msg, now_s: float) -> Step:
        if self._phase is not _Phase.DOWNLOAD_ITEMS:
            return NOTHING
        seq = int(msg.seq)
        expected = len(self._items)
        if seq < expected:
            return NOTHING
        if seq > expected:
            return self._request_item(now_s)
        try:
            item = WireItem.from_message(msg)
        except ItemConversionError as exc:
            return self._finish(exc.result, detail=f"item {seq}: {exc}", notify=exc.result)
        self._items.append(item)
        self._retries = 0
        if len(self._items) < self._count:
            return self._request_item(now_s)
        return self._finish_download()

    def _finish_download(self) -> Step:
        try:
            plan = MissionPlan.from_wire(self._items, self._mission_type)
        except ValueError as exc:
            return self._finish(mavlink.MAV_MISSION_ERROR, detail=str(exc), notify=mavlink.MAV_MISSION_ERROR)
        return self._finish(ACCEPTED, notify=ACCEPTED, plan=plan)
