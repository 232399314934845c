"""The parameter protocol as a sans-I/O component: a fixed table, validated sets, persistence.

MAVLink parameter service (``en/services/parameter.md``):

- PARAM_REQUEST_LIST -> one PARAM_VALUE per parameter (id <= 16 chars, float value, type,
  count, index), to the requester, paced: :meth:`ParamProtocol.handle` only says a list was
  asked for (``ParamReplies.list_requested``) and the I/O layer keeps one
  :class:`ParamListTransfer` per ground station, sent a few values per tick (as ArduPilot
  streams the list from its update loop instead of inside the request's handler); a repeat
  while a transfer is running is coalesced into it, so no number of requests queues more than
  one list per station;
- PARAM_REQUEST_READ by name (``param_index`` = -1) or by index -> that PARAM_VALUE;
- PARAM_SET -> PARAM_VALUE broadcast to every ground station: the new value when accepted, the
  OLD value plus a STATUSTEXT naming the problem when refused (NaN, out of range, not an
  integer for an INT32 parameter, read-only, refused by the component's own validation, or a
  ``param_type`` that is not a MAV_PARAM_TYPE or does not fit the value: see below).

The set of parameters never changes after start (a GCS that synced the list keeps indices that
stay valid). INT32 values travel as the float of the integer (MAV_PROTOCOL_CAPABILITY_PARAM_
ENCODE_C_CAST, as ArduPilot); REAL32 values are rounded to float32 when set, so the echo equals
what is stored.

``param_type`` of a PARAM_SET: ArduPilot, whose C-cast encoding this is, takes the type from its
own table and ignores the sender's, so ground stations and pymavlink (whose default type is
REAL32 for everything) get away with any type. This table does the same wherever the type can
carry the number: a real type (REAL32/REAL64), or an integer type whose value is an integer in
that type's range, is taken as the number (an INT32 parameter then needs a whole number, as
always). Refused (:func:`param_type_problem`): a type outside MAV_PARAM_TYPE (1..10), and an
integer type whose float is not such an integer, which is what a sender using bytewise encoding
produces (the bits of INT32 21 read as a float are 2.9e-44): taking that as the number would set
NAV_DEPTH to 2.9e-44 m.

Values a ground station sets are persisted (:class:`ParamStore`: JSON, written to a temporary
file and moved into place with ``os.replace``, so a crash leaves the old or the new file, never a
torn one) and reloaded at the next start. Command-line overrides apply to the run they were given
for and are not written. A stored file that cannot be used is never overwritten: it is moved
aside (:mod:`autopilot.service.state_files`) and the table starts on its defaults; a stored value
the table or a component refuses falls back to that parameter's default
(:attr:`ParamTable.refused_stored`), the other stored values still apply.
"""

from __future__ import annotations

import enum
import errno
import glob
import json
import logging
import math
import re
import struct
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from autopilot.service.state_files import move_aside, remove_stale_temporaries
from mission.bounded_json import InputLimitError, loads_bounded, read_file_bounded
from mission.mission_files import write_text_atomically
from mission.param_protocol import INTEGER_PARAM_RANGES

log = logging.getLogger(__name__)

PARAM_ID_LEN = 16
_NAME_RE = re.compile(r"^[A-Z][A-Z0-9_]{0,15}$")
STORE_FORMAT = 1
# The whole table is about 1 kB of JSON; a file a thousand times that is not one we wrote.
STORE_MAX_BYTES = 1 << 20
_SHOW_CHARS = 40  # of a stored name or value quoted in a message


class ParamKind(enum.IntEnum):
    INT32 = mavlink.MAV_PARAM_TYPE_INT32
    REAL32 = mavlink.MAV_PARAM_TYPE_REAL32


def to_float32(value: float) -> float:
    return struct.unpack("<f", struct.pack("<f", value))[0]


@dataclass(frozen=True, kw_only=True)
class ParamSpec:
    name: str
    kind: ParamKind
    default: float
    min_value: float
    max_value: float
    units: str = ""
    description: str = ""
    read_only: bool = False
    # When a new value is used, for the note sent with an accepted set ("" = immediately).
    takes_effect: str = ""

    def __post_init__(self) -> None:
        if not _NAME_RE.match(self.name):
            raise ValueError(f"parameter name {self.name!r}: 1..16 characters A-Z, 0-9, _")
        if not (math.isfinite(self.min_value) and math.isfinite(self.max_value) and self.min_value <= self.max_value):
            raise ValueError(f"{self.name}: bad range [{self.min_value}, {self.max_value}]")
        problem = self.check(self.default)
        if problem:
            raise ValueError(f"{self.name}: default {self.default!r}: {problem}")

    def check(self, value: float) -> str | None:
        """Why ``value`` is not acceptable for this parameter on its own, or None."""
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
            return f"value must be a finite number, got {value!r}"
        if self.kind is ParamKind.INT32 and value != int(value):
            return f"must be an integer, got {value:g}"
        if not self.min_value <= value <= self.max_value:
            return f"{value:g} out of range [{self.min_value:g}, {self.max_value:g}]{' ' + self.units if self.units else ''}"
        return None

    def normalise(self, value: float) -> float:
        return float(int(value)) if self.kind is ParamKind.INT32 else to_float32(float(value))


@dataclass(frozen=True, kw_only=True)
class StoredRefusal:
    """A stored value the table did not apply at start, and why."""

    name: str
    value: object  # as stored (a number for files ParamStore read)
    reason: str
    in_force: float | None  # the value used instead (the default or the command line's); None: no such parameter

    def text(self) -> str:
        """For the operator (STATUSTEXT): the parameter, the stored value, why, what is used."""
        shown = f"{self.value:g}" if isinstance(self.value, float) else _show(self.value)
        instead = f"; using {self.in_force:g}" if self.in_force is not None else "; ignored"
        return f"Stored {_show(self.name, quote=False)}={shown} refused: {self.reason}{instead}"


@dataclass(frozen=True, kw_only=True)
class SetOutcome:
    accepted: bool
    name: str
    value: float  # the value in force afterwards (the old one when refused)
    message: str | None  # the reason when refused; a note (e.g. when it takes effect) when accepted


class ParamTable:
    """A fixed, ordered set of parameters with per-parameter and whole-table validation.

    ``validate(values)`` is the components' own check (it builds their frozen parameter
    dataclasses and raises ValueError with their message); it sees the complete candidate table.

    At construction the defaults and ``overrides`` (the command line: a bad one raises
    ValueError, the caller's error to report) form the base; then each ``stored`` value, in table
    order, is checked on its own and by ``validate`` with the values accepted so far. One that
    fails falls back to what the base has and is listed in :attr:`refused_stored`: a stored file
    never stops the table from being built.
    """

    def __init__(
        self,
        specs: Sequence[ParamSpec],
        *,
        validate: Callable[[Mapping[str, float]], None] = lambda values: None,
        stored: Mapping[str, float] | None = None,
        overrides: Mapping[str, float] | None = None,
    ) -> None:
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise ValueError("duplicate parameter names")
        self._specs = tuple(specs)
        self._index = {s.name: i for i, s in enumerate(self._specs)}
        self._validate = validate
        self._values = {s.name: s.normalise(s.default) for s in self._specs}
        self._stored: dict[str, float] = {}
        self._listeners: list[Callable[[str, float], None]] = []
        self.version = 0  # incremented on every accepted change (lets readers cache derived configs)
        overrides = dict(overrides or {})
        for name, value in overrides.items():
            problem = self._problem(name, value, allow_read_only=True)
            if problem:
                raise ValueError(f"{name}={value!r}: {problem}")
            self._values[name] = self._specs[self._index[name]].normalise(value)
        validate(dict(self._values))
        refused: list[StoredRefusal] = []
        stored = dict(stored or {})
        known = [s.name for s in self._specs if s.name in stored]
        for name in known + [n for n in stored if n not in self._index]:
            value = stored[name]
            if name not in self._index:  # e.g. written by a version that had it
                problem = "no such parameter"
            else:
                problem = self._problem(name, value, allow_read_only=False)
            if problem is None and name not in overrides:
                candidate = dict(self._values)
                candidate[name] = self._specs[self._index[name]].normalise(value)
                try:
                    validate(candidate)
                except Exception as exc:  # noqa: BLE001 - whatever a component raises, start-up goes on
                    problem = str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__}: {exc}"
            if problem is not None:
                in_force = self._values[name] if name in self._index else None
                refusal = StoredRefusal(name=name, value=value, reason=problem, in_force=in_force)
                log.warning("%s", refusal.text())
                refused.append(refusal)
                continue
            normalised = self._specs[self._index[name]].normalise(value)
            self._stored[name] = normalised  # persisted again by the next save
            if name not in overrides:  # the command line wins for this run
                self._values[name] = normalised
        self.refused_stored: tuple[StoredRefusal, ...] = tuple(refused)

    # --- reading ----------------------------------------------------------------------------
    @property
    def count(self) -> int:
        return len(self._specs)

    @property
    def specs(self) -> tuple[ParamSpec, ...]:
        return self._specs

    def index_of(self, name: str) -> int | None:
        return self._index.get(name)

    def spec(self, name: str) -> ParamSpec:
        return self._specs[self._index[name]]

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def values(self) -> dict[str, float]:
        return dict(self._values)

    @property
    def stored(self) -> dict[str, float]:
        """What should be persisted: the values set by ground stations (and loaded ones)."""
        return dict(self._stored)

    def add_listener(self, callback: Callable[[str, float], None]) -> None:
        """``callback(name, value)`` after every accepted change."""
        self._listeners.append(callback)

    # --- writing ----------------------------------------------------------------------------
    def _problem(self, name: str, value: float, *, allow_read_only: bool) -> str | None:
        index = self._index.get(name)
        if index is None:
            return f"no parameter named {name!r}"
        spec = self._specs[index]
        if spec.read_only and not allow_read_only:
            return "read-only"
        return spec.check(value)

    def set(self, name: str, value: float) -> SetOutcome:
        index = self._index.get(name)
        if index is None:
            return SetOutcome(accepted=False, name=name, value=math.nan, message=f"no parameter named {name!r}")
        spec = self._specs[index]
        old = self._values[name]
        problem = self._problem(name, value, allow_read_only=False)
        if problem is None:
            candidate = dict(self._values)
            candidate[name] = spec.normalise(value)
            try:
                self._validate(candidate)
            except ValueError as exc:
                problem = str(exc)
        if problem is not None:
            return SetOutcome(accepted=False, name=name, value=old, message=f"{name}: {problem}")
        new = spec.normalise(value)
        self._values[name] = new
        self._stored[name] = new
        self.version += 1
        for callback in self._listeners:
            callback(name, new)
        note = f"{name}: takes effect {spec.takes_effect}" if spec.takes_effect and new != old else None
        return SetOutcome(accepted=True, name=name, value=new, message=note)


class StoreUnavailable(OSError):
    """Saving is off for this run: the stored file could not be read and could not be moved aside."""


@dataclass(frozen=True, kw_only=True)
class StoreLoad:
    """What :meth:`ParamStore.load` found."""

    values: dict[str, float] = field(default_factory=dict)
    problem: str | None = None  # why the file was not used (None: it was used, or there was none)
    moved_to: Path | None = None  # where the unusable file now is (None with a problem: it could not be moved)
    removed_temporaries: tuple[Path, ...] = ()

    def text(self, name: str) -> str | None:
        """The operator's notice (STATUSTEXT) when the file was not used, else None."""
        if self.problem is None:
            return None
        if self.moved_to is not None:
            return f"{name} corrupt ({self.problem}): moved to {self.moved_to.name}; parameters at defaults"
        return f"{name} unusable ({self.problem}) and not movable: parameters at defaults, changes NOT saved"


class ParamStore:
    """Parameters persisted as JSON in a state directory, replaced atomically.

    :meth:`load` (once, at start) removes temporary files an interrupted save left, reads the file
    with bounds (at most :data:`STORE_MAX_BYTES`, JSON nesting bounded) and checks its structure
    (``{"format": 1, "params": {NAME: finite number, ...}}``). A file that is not exactly that is
    moved aside to ``params.json.corrupt-<UTC time>`` and the load is empty: the next save writes a
    fresh file and the operator's old one stays. If it cannot even be moved, saving is off for the
    run (:class:`StoreUnavailable`), so it is not overwritten either.
    """

    def __init__(self, path: Path, *, unix_s: Callable[[], float] = time.time,
                 max_bytes: int = STORE_MAX_BYTES) -> None:
        self.path = Path(path)
        self._unix_s = unix_s
        self._max_bytes = max_bytes
        self._unavailable: str | None = None

    @property
    def temporary_glob(self) -> str:
        """What :meth:`save` names its temporary files (``params.json.<random>.tmp``)."""
        return glob.escape(self.path.name) + ".*.tmp"

    def load(self) -> StoreLoad:
        removed = tuple(remove_stale_temporaries(self.path.parent, self.temporary_glob))
        try:
            data = read_file_bounded(self.path, max_bytes=self._max_bytes)
        except FileNotFoundError:
            return StoreLoad(removed_temporaries=removed)
        except OSError as exc:
            problem = f"unreadable: {exc.strerror or exc}"
        except InputLimitError as exc:
            problem = str(exc)
        else:
            try:
                return StoreLoad(values=parse_store(data), removed_temporaries=removed)
            except ValueError as exc:
                problem = str(exc)
        try:
            moved = move_aside(self.path, unix_s=self._unix_s())
        except OSError as exc:
            self._unavailable = f"{self.path.name} unusable and not movable ({exc.strerror or exc})"
            log.error("stored parameters %s: %s; cannot move it aside (%s): defaults, and parameter changes "
                      "will NOT be saved in this run (that would overwrite it)", self.path, problem, exc)
            return StoreLoad(problem=problem, removed_temporaries=removed)
        log.error("stored parameters %s: %s; moved to %s, starting on defaults", self.path, problem, moved)
        return StoreLoad(problem=problem, moved_to=moved, removed_temporaries=removed)

    def save(self, values: Mapping[str, float]) -> None:
        """Write all of ``values``: temporary file in the same directory, fsync, os.replace."""
        if self._unavailable is not None:
            raise StoreUnavailable(errno.EROFS, self._unavailable)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps({"format": STORE_FORMAT, "params": dict(sorted(values.items()))}, indent=2) + "\n"
        write_text_atomically(self.path, text, temp_prefix=self.path.name + ".")


def parse_store(data: bytes) -> dict[str, float]:
    """The ``params`` of a stored file; ValueError naming what is wrong with it.

    Strict: everything a save writes and nothing else, so a file damaged in any way is moved aside
    whole rather than half applied. Names are not checked here (an unknown one is the table's
    per-parameter refusal: a parameter a later version removed must not make the file corrupt).
    """
    if not data.strip():
        raise ValueError("empty (truncated?)")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError("not UTF-8 text") from None
    try:
        root = loads_bounded(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"not valid JSON: {exc.msg}: line {exc.lineno} column {exc.colno}") from None
    except InputLimitError as exc:
        raise ValueError(str(exc)) from None
    except ValueError as exc:  # the json module's own refusals (an integer of more than 4300 digits)
        raise ValueError(f"not valid JSON: {exc}") from None
    if not isinstance(root, dict):
        raise ValueError(f"not a JSON object but {_json_kind(root)}")
    if "format" in root and (type(root["format"]) is not int or root["format"] != STORE_FORMAT):
        raise ValueError(f"format {_show(root['format'])}, this version reads {STORE_FORMAT}")
    if "params" not in root:
        raise ValueError("no 'params' object")
    params = root["params"]
    if not isinstance(params, dict):
        raise ValueError(f"'params' is {_json_kind(params)}, not an object")
    out: dict[str, float] = {}
    for name, value in params.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{_show(name, quote=False)} is {_show(value)}, not a number")
        try:
            number = float(value)
        except OverflowError:  # an integer literal beyond float range
            number = math.inf
        if not math.isfinite(number):
            raise ValueError(f"{_show(name, quote=False)} is {_show(value)}, not a finite number")
        out[name] = number
    return out


def _json_kind(value: object) -> str:
    names = {dict: "an object", list: "an array", str: "a string", bool: "a boolean", type(None): "null"}
    return names.get(type(value), "a number")


def _show(value: object, *, quote: bool = True) -> str:
    """A value for a message, cut short (a name or value in a damaged file can be any length)."""
    text = json.dumps(value) if quote or not isinstance(value, str) else value
    return text if len(text) <= _SHOW_CHARS else text[: _SHOW_CHARS - 3] + "..."


@dataclass
class ParamReplies:
    """What a parameter message produced (the I/O layer routes it)."""

    to_sender: list[mavlink.MAVLink_message]
    broadcast: list[mavlink.MAVLink_message]
    texts: list[tuple[int, str]]  # (MAV_SEVERITY, text) to broadcast as STATUSTEXT
    list_requested: bool = False  # PARAM_REQUEST_LIST: start/extend the sender's ParamListTransfer


class ParamListTransfer:
    """One ground station's PARAM_REQUEST_LIST transfer, as a two-state machine.

    IDLE (``remaining == 0``) -> :meth:`request` -> SENDING: :meth:`take` hands out the next
    indices, at most ``budget`` per call, wrapping around, until ``count`` values have gone.
    A request while SENDING neither queues a second list nor restarts at index 0 (a station
    flooding requests would then never get past the first values): it continues from where the
    transfer is and sends ``count`` more, so every value still goes out at least once after the
    station's latest request, and the work per station is one list however many requests came.
    """

    def __init__(self, count: int) -> None:
        self.count = count
        self._next = 0
        self.remaining = 0
        self.coalesced = 0  # requests that arrived while SENDING (for logs/tests)

    @property
    def sending(self) -> bool:
        return self.remaining > 0

    def request(self) -> None:
        if self.sending:
            self.coalesced += 1
        else:
            self._next = 0
        self.remaining = self.count

    def take(self, budget: int) -> list[int]:
        n = max(0, min(budget, self.remaining))
        out = [(self._next + i) % self.count for i in range(n)] if self.count else []
        self._next = (self._next + n) % self.count if self.count else 0
        self.remaining -= n
        return out


class ParamProtocol:
    """PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET over a :class:`ParamTable`."""

    def __init__(self, table: ParamTable, store: ParamStore | None) -> None:
        self._table = table
        self._store = store

    def param_value(self, index: int) -> mavlink.MAVLink_message:
        spec = self._table.specs[index]
        return mavlink.MAVLink_param_value_message(
            param_id=spec.name.encode("ascii"),
            param_value=float(self._table[spec.name]),
            param_type=int(spec.kind),
            param_count=self._table.count,
            param_index=index,
        )

    def handle(self, msg: mavlink.MAVLink_message) -> ParamReplies:
        out = ParamReplies([], [], [])
        msg_id = msg.get_msgId()
        if msg_id == mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            # Not answered here: ~20 PARAM_VALUEs per request, and one datagram can hold
            # thousands of requests. The service paces the list (ParamListTransfer).
            out.list_requested = True
        elif msg_id == mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            index = msg.param_index if msg.param_index >= 0 else self._table.index_of(_param_name(msg.param_id))
            if index is not None and 0 <= index < self._table.count:
                out.to_sender.append(self.param_value(index))
            else:
                # No reply is defined for an unknown parameter; the GCS times out. Say why.
                what = f"index {msg.param_index}" if msg.param_index >= 0 else repr(_param_name(msg.param_id))
                log.info("PARAM_REQUEST_READ for unknown parameter %s", what)
        elif msg_id == mavlink.MAVLINK_MSG_ID_PARAM_SET:
            self._handle_set(msg, out)
        return out

    def _handle_set(self, msg: mavlink.MAVLink_message, out: ParamReplies) -> None:
        name = _param_name(msg.param_id)
        index = self._table.index_of(name)
        if index is None:
            out.texts.append((mavlink.MAV_SEVERITY_WARNING, f"PARAM_SET: no parameter {name!r}"))
            return
        value = float(msg.param_value)
        problem = param_type_problem(int(msg.param_type), value)
        if problem is not None:
            outcome = SetOutcome(accepted=False, name=name, value=self._table[name], message=f"{name}: {problem}")
        else:
            outcome = self._table.set(name, value)
        if outcome.accepted:
            log.info("parameter %s = %g", name, outcome.value)
            if self._store is not None:
                try:
                    self._store.save(self._table.stored)
                except OSError as exc:
                    log.error("cannot persist parameters to %s: %s", self._store.path, exc)
                    out.texts.append((mavlink.MAV_SEVERITY_ERROR, f"{name} set but not saved: {exc.strerror}"))
            if outcome.message:
                out.texts.append((mavlink.MAV_SEVERITY_INFO, outcome.message))
        else:
            log.info("refused PARAM_SET %s=%r: %s", name, value, outcome.message)
            out.texts.append((mavlink.MAV_SEVERITY_WARNING, outcome.message or f"{name}: refused"))
        out.broadcast.append(self.param_value(index))


# The integer MAV_PARAM_TYPEs and the values each can hold (the ground-station client's table);
# REAL32/REAL64 carry any number.
_REAL_TYPES = (mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_REAL64)


def param_type_problem(param_type: int, value: float) -> str | None:
    """Why a PARAM_SET's ``param_type`` and value cannot be taken as a number (C-cast), or None.

    The module docstring says why the type is otherwise not matched against the parameter's kind.
    """
    if param_type in _REAL_TYPES:
        return None
    bounds = INTEGER_PARAM_RANGES.get(param_type)
    if bounds is None:
        return f"refused, param_type {param_type} is not a MAV_PARAM_TYPE (1..10)"
    lo, hi = bounds
    short = mavlink.enums["MAV_PARAM_TYPE"][param_type].name.removeprefix("MAV_PARAM_TYPE_")
    if not (math.isfinite(value) and value == int(value)):
        return (f"refused, param_type {short} but value {value:.6g} is not an integer "
                f"(bytewise-encoded? send the number itself, C-cast)")
    if not lo <= value <= hi:
        return f"refused, param_type {short} but value {value:.6g} is outside {lo}..{hi}"
    return None


def _param_name(param_id: str | bytes) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.split(b"\x00", 1)[0].decode("ascii", errors="replace")
    return param_id.split("\x00", 1)[0][:PARAM_ID_LEN]
