"""The parameter protocol as a sans-I/O component: a fixed table, validated sets, persistence.

MAVLink parameter service (``en/services/parameter.md``):

- PARAM_REQUEST_LIST -> one PARAM_VALUE per parameter (id <= 16 chars, float value, type,
  count, index), to the requester;
- PARAM_REQUEST_READ by name (``param_index`` = -1) or by index -> that PARAM_VALUE;
- PARAM_SET -> PARAM_VALUE broadcast to every ground station: the new value when accepted, the
  OLD value plus a STATUSTEXT naming the problem when refused (NaN, out of range, not an
  integer for an INT32 parameter, read-only, or refused by the component's own validation).

The set of parameters never changes after start (a GCS that synced the list keeps indices that
stay valid). INT32 values travel as the float of the integer (MAV_PROTOCOL_CAPABILITY_PARAM_
ENCODE_C_CAST); REAL32 values are rounded to float32 when set, so the echo equals what is stored.

Values a ground station sets are persisted (:class:`ParamStore`: JSON, written to a temporary
file and moved into place with ``os.replace``, so a crash leaves the old or the new file, never a
torn one) and reloaded at the next start. Command-line overrides apply to the run they were given
for and are not written.
"""

from __future__ import annotations

import enum
import json
import logging
import math
import os
import re
import struct
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger(__name__)

PARAM_ID_LEN = 16
_NAME_RE = re.compile(r"^[A-Z][A-Z0-9_]{0,15}$")
STORE_FORMAT = 1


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
class SetOutcome:
    accepted: bool
    name: str
    value: float  # the value in force afterwards (the old one when refused)
    message: str | None  # the reason when refused; a note (e.g. when it takes effect) when accepted


class ParamTable:
    """A fixed, ordered set of parameters with per-parameter and whole-table validation.

    ``validate(values)`` is the components' own check (it builds their frozen parameter
    dataclasses and raises ValueError with their message); it sees the complete candidate table.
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
        for name, value in (stored or {}).items():
            problem = self._problem(name, value, allow_read_only=False)
            if problem:
                log.warning("ignoring stored parameter %s=%r: %s", name, value, problem)
                continue
            spec = self._specs[self._index[name]]
            self._values[name] = spec.normalise(value)
            self._stored[name] = self._values[name]
        for name, value in (overrides or {}).items():
            problem = self._problem(name, value, allow_read_only=True)
            if problem:
                raise ValueError(f"{name}={value!r}: {problem}")
            self._values[name] = self._specs[self._index[name]].normalise(value)
        validate(dict(self._values))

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


class ParamStore:
    """Parameters persisted as JSON in a state directory, replaced atomically."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    def load(self) -> dict[str, float]:
        try:
            data = json.loads(self.path.read_text())
        except FileNotFoundError:
            return {}
        except (OSError, ValueError) as exc:
            log.warning("cannot read stored parameters %s (%s); using defaults", self.path, exc)
            return {}
        params = data.get("params") if isinstance(data, dict) else None
        if not isinstance(params, dict):
            log.warning("stored parameters %s: no 'params' object; using defaults", self.path)
            return {}
        out = {}
        for name, value in params.items():
            if isinstance(name, str) and isinstance(value, (int, float)) and not isinstance(value, bool):
                out[name] = float(value)
            else:
                log.warning("stored parameters %s: ignoring entry %r", self.path, name)
        return out

    def save(self, values: Mapping[str, float]) -> None:
        """Write all of ``values``: temporary file in the same directory, fsync, os.replace."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps({"format": STORE_FORMAT, "params": dict(sorted(values.items()))}, indent=2) + "\n"
        fd, tmp = tempfile.mkstemp(prefix=self.path.name + ".", suffix=".tmp", dir=self.path.parent)
        try:
            with os.fdopen(fd, "w") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
        except BaseException:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise


@dataclass
class ParamReplies:
    """What a parameter message produced (the I/O layer routes it)."""

    to_sender: list[mavlink.MAVLink_message]
    broadcast: list[mavlink.MAVLink_message]
    texts: list[tuple[int, str]]  # (MAV_SEVERITY, text) to broadcast as STATUSTEXT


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
            out.to_sender.extend(self.param_value(i) for i in range(self._table.count))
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
        if msg.param_type == mavlink.MAV_PARAM_TYPE_INT32 and self._table.spec(name).kind is ParamKind.REAL32:
            # A sender using bytewise encoding would put int bits here; C-cast is what we advertise.
            log.debug("PARAM_SET %s sent as INT32 for a REAL32 parameter; taking the value as is", name)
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


def _param_name(param_id: str | bytes) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.split(b"\x00", 1)[0].decode("ascii", errors="replace")
    return param_id.split("\x00", 1)[0][:PARAM_ID_LEN]
