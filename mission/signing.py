"""MAVLink 2 message signing, one implementation for the vehicle and the ground-station tools.

The spec (MAVLink developer guide, "Message Signing"): a signed frame carries a 13-byte trailer,
``link_id`` (1 byte), a 48-bit ``timestamp`` in units of 10 us since 2015-01-01 00:00 UTC, and the
first 6 bytes of SHA-256(secret key + header + payload + CRC + link_id + timestamp). A receiver
refuses a bad signature, a timestamp not newer than the last one it accepted on that stream
(``link_id``, system id, component id), and a stream it has not seen whose timestamp is more
than one minute behind its own; its own timestamp is the largest of its clock, the last one it
sent plus one and the newest one it accepted. Unsigned frames are refused except for a few
message ids (RADIO_STATUS and RADIO: what a radio modem injects, as ArduPilot's GCS_Signing).

pymavlink does the wire format: packing signs every frame (``MAVLink_message.sign_packet``, with
``mav.signing``), parsing splits off the trailer and asks ``mav.check_signature`` and the
``allow_unsigned_callback``. :class:`SigningState` plugs into both through a view object per
``MAVLink`` instance (:meth:`SigningState.attach`), so any number of parsers and packers (one per
peer in the autopilot) share ONE key, ONE timestamp and ONE table of streams, and a key set at
run time (SETUP_SIGNING) takes effect on all of them at once.

The incoming check is written here (``_check``, a few lines of hashlib) instead of pymavlink's
``MAVLink.check_signature`` because that one cannot do what is required: it records a stream's
timestamp BEFORE it compares the signature, so one forged frame with a far-future timestamp
would lock a real ground station's stream out (every later genuine frame is then "old"); it
compares the digest with ``!=`` (not constant-time); and it cannot tell a replay from a bad
signature, which are counted apart here. Frames of message ids outside the dialect come back from
pymavlink as ``MAVLink_unknown`` without any signature check; :meth:`SigningState.admit_unknown`
applies the same rules to them.

Key files (:func:`load_key_file`): exactly 32 bytes = the raw key; otherwise text, either 64
hexadecimal digits, or ``passphrase:`` followed by a passphrase, whose key is SHA-256 of the
passphrase's ASCII bytes: MAVProxy's ``signing setup`` / ``signing key PASSPHRASE`` convention
(``MAVProxy/modules/mavproxy_signing.py``, ``passphrase_to_key``). The key is never logged; only a
fingerprint (:func:`key_fingerprint`).
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import logging
import os
import secrets
import stat
import string
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger(__name__)

KEY_LEN_BYTES = 32
SIGNATURE_BLOCK_LEN_BYTES = 13  # link_id (1) + timestamp (6) + signature (6)
SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z
TIMESTAMP_UNITS_PER_S = 100_000  # 10 us
TIMESTAMP_MAX = (1 << 48) - 1
PASSPHRASE_PREFIX = "passphrase:"
KEY_FILE_MAX_BYTES = 4096  # a key file is tens of bytes; anything larger is not one
MSG_ID_RADIO = 166  # ardupilotmega.xml RADIO (not in the common dialect)
# What a radio modem injects without knowing the key (ArduPilot's GCS_Signing accept list).
ALLOWED_UNSIGNED_MSG_IDS = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS, MSG_ID_RADIO})
_IFLAG_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
_MAGIC_V2 = mavlink.PROTOCOL_MARKER_V2


class SigningKeyError(ValueError):
    """A key file or key that cannot be used; the message is for a person (names the file)."""


class Refusal(enum.Enum):
    UNSIGNED = "unsigned"
    BAD_SIGNATURE = "bad signature"
    REPLAY = "replayed"  # timestamp not newer than the stream's last, or a new stream > 1 min old


@dataclass(frozen=True, kw_only=True)
class SigningParams:
    new_stream_window_s: float = 60.0  # the spec's "one minute"
    # Streams remembered (ArduPilot keeps 16); only frames with a valid signature create one, so
    # nobody without the key can fill the table. The least recently accepted one is forgotten.
    max_streams: int = 64
    allowed_unsigned_msg_ids: frozenset[int] = ALLOWED_UNSIGNED_MSG_IDS

    def __post_init__(self) -> None:
        if not self.new_stream_window_s > 0:
            raise ValueError(f"new_stream_window_s must be > 0, got {self.new_stream_window_s}")
        if self.max_streams < 1:
            raise ValueError(f"max_streams must be >= 1, got {self.max_streams}")


# --- keys ----------------------------------------------------------------------------------------
def key_from_passphrase(passphrase: str) -> bytes:
    """MAVProxy's key for ``signing setup PASSPHRASE``: SHA-256 of the passphrase's ASCII bytes."""
    try:
        data = passphrase.encode("ascii")
    except UnicodeEncodeError:
        raise SigningKeyError("a signing passphrase must be ASCII (MAVProxy encodes it so)") from None
    return hashlib.sha256(data).digest()


def parse_key(data: bytes, *, source: str = "key") -> bytes:
    """The 32-byte key in ``data`` (raw, 64 hex digits or ``passphrase:...``); SigningKeyError."""
    if len(data) == KEY_LEN_BYTES:
        key = bytes(data)
    else:
        try:
            text = data.decode("ascii").strip()
        except UnicodeDecodeError:
            raise SigningKeyError(f"{source}: {len(data)} bytes, not a key: a signing key file holds exactly "
                                  f"{KEY_LEN_BYTES} raw bytes, or {2 * KEY_LEN_BYTES} hexadecimal digits, or "
                                  f"'{PASSPHRASE_PREFIX}' and a MAVProxy passphrase") from None
        if text.startswith(PASSPHRASE_PREFIX):
            passphrase = text[len(PASSPHRASE_PREFIX):].strip()
            if not passphrase or any(c.isspace() for c in passphrase):
                raise SigningKeyError(f"{source}: the passphrase after '{PASSPHRASE_PREFIX}' must be one word "
                                      "(MAVProxy's 'signing key' takes one)")
            key = key_from_passphrase(passphrase)
        elif len(text) == 2 * KEY_LEN_BYTES and all(c in string.hexdigits for c in text):
            key = bytes.fromhex(text)
        else:
            raise SigningKeyError(f"{source}: {len(data)} bytes, not a key: a signing key file holds exactly "
                                  f"{KEY_LEN_BYTES} raw bytes, or {2 * KEY_LEN_BYTES} hexadecimal digits "
                                  f"(got {len(text)} characters), or '{PASSPHRASE_PREFIX}' and a MAVProxy passphrase")
    if not any(key):
        # SETUP_SIGNING with an all-zero key means "signing off"; it is no key.
        raise SigningKeyError(f"{source}: the all-zero key is not a key (it means 'signing off')")
    return key


def load_key_file(path: str | os.PathLike[str]) -> bytes:
    """The key in the file ``path``; SigningKeyError (with the file's name) for anything else."""
    name = str(path)
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        raise SigningKeyError(f"{name}: cannot read the signing key: {exc.strerror or exc}") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise SigningKeyError(f"{name}: not a regular file (a signing key file holds 32 bytes)")
        if info.st_size > KEY_FILE_MAX_BYTES:
            raise SigningKeyError(f"{name}: {info.st_size} bytes, not a key (a signing key file holds 32 raw "
                                  f"bytes, 64 hexadecimal digits or '{PASSPHRASE_PREFIX}' and a passphrase)")
        data = os.read(fd, KEY_FILE_MAX_BYTES + 1)
    except OSError as exc:
        raise SigningKeyError(f"{name}: cannot read the signing key: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    return parse_key(data, source=name)


def write_key_file(path: str | os.PathLike[str], *, passphrase: str | None = None) -> bytes:
    """Create ``path`` (mode 0600, must not exist) with a new random key; the key.

    With ``passphrase`` the file holds ``passphrase:<it>`` (so MAVProxy's ``signing key`` can use
    the same secret); otherwise 64 hex digits of ``secrets.token_bytes``.
    """
    if passphrase is not None:
        text = f"{PASSPHRASE_PREFIX}{passphrase}\n"
    else:
        text = secrets.token_bytes(KEY_LEN_BYTES).hex() + "\n"
    key = parse_key(text.encode("ascii"), source=str(path))
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    return key


def new_passphrase() -> str:
    """A random one-word passphrase (URL-safe base64 of 24 random bytes: 192 bits)."""
    return secrets.token_urlsafe(24)


def key_fingerprint(key: bytes) -> str:
    """8 hex digits that identify a key in logs without revealing it."""
    return hashlib.sha256(b"lauv-signing-fingerprint" + key).hexdigest()[:8]


def timestamp_at(unix_s: float) -> int:
    """The signing timestamp of a Unix time: 10 us units since 2015-01-01 (0 before it)."""
    return max(0, min(TIMESTAMP_MAX, int((unix_s - SIGNING_EPOCH_UNIX_S) * TIMESTAMP_UNITS_PER_S)))


def frame_is_signed(msg: mavlink.MAVLink_message) -> bool:
    """Whether the frame ``msg`` was parsed from carries a signature (whatever the parser's key)."""
    buf = msg.get_msgbuf()
    return len(buf) > 2 and buf[0] == _MAGIC_V2 and bool(buf[2] & _IFLAG_SIGNED)


def frame_signature_fields(buf: bytes) -> tuple[int, int]:
    """(link_id, timestamp) of a signed frame's trailer."""
    return buf[-13], int.from_bytes(buf[-12:-6], "little")


# --- the shared state ------------------------------------------------------------------------------
@dataclass
class SigningCounts:
    accepted: int = 0  # signed frames that passed
    accepted_unsigned: int = 0  # unsigned frames let through (allowed ids, secure link)
    refused: dict[Refusal, int] = field(default_factory=lambda: {r: 0 for r in Refusal})

    @property
    def refused_total(self) -> int:
        return sum(self.refused.values())


class SigningState:
    """One key, one outgoing timestamp and one stream table, shared by every attached MAVLink.

    ``key`` None = signing off: attached parsers then accept everything (signed frames too,
    their signature unchecked, as pymavlink without a key) and packers do not sign.
    ``on_refused(refusal, msg_id)`` is called for every refused frame.
    """

    def __init__(self, key: bytes | None = None, *, params: SigningParams = SigningParams(),
                 unix_s: Callable[[], float] = time.time, initial_timestamp: int = 0,
                 on_refused: Callable[[Refusal, int], None] | None = None) -> None:
        self.params = params
        self._unix_s = unix_s
        self._key: bytes | None = None
        self.streams: OrderedDict[tuple[int, int, int], int] = OrderedDict()  # least recently accepted first
        self.key = key
        self._timestamp = max(0, min(TIMESTAMP_MAX, int(initial_timestamp)))
        self.counts = SigningCounts()
        self.on_refused = on_refused
        self._pending: Refusal | None = None  # why the signature check just failed (for the callback)
        self._window = int(params.new_stream_window_s * TIMESTAMP_UNITS_PER_S)

    # --- key and timestamp -------------------------------------------------------------------
    @property
    def key(self) -> bytes | None:
        return self._key

    @key.setter
    def key(self, key: bytes | None) -> None:
        if key is not None and (len(key) != KEY_LEN_BYTES or not any(key)):
            raise SigningKeyError(f"a signing key is {KEY_LEN_BYTES} bytes, not all zero")
        if key != self._key:
            self.streams.clear()  # what was accepted under another key says nothing now
        self._key = bytes(key) if key is not None else None

    @property
    def active(self) -> bool:
        return self._key is not None

    @property
    def timestamp(self) -> int:
        """Our timestamp now: the largest of the clock, the last one used (+1 per frame sent) and
        the newest one accepted."""
        return max(self._timestamp, timestamp_at(self._unix_s()))

    def advance_to(self, timestamp: int) -> None:
        self._timestamp = max(self._timestamp, min(TIMESTAMP_MAX, int(timestamp)))

    @property
    def last_timestamp(self) -> int:
        """The newest timestamp used or accepted (what must never be reused after a restart)."""
        return self._timestamp

    # --- wiring into pymavlink ---------------------------------------------------------------
    def attach(self, mav: mavlink.MAVLink, *, link_id: int = 0, accept_unsigned: bool = False) -> None:
        """Make ``mav`` (a parser, a packer, or both) sign and check with this state.

        ``accept_unsigned``: the link is a secure one (ArduPilot's channel 0, USB): unsigned and
        wrongly signed frames are let through on it (and counted as accepted unsigned).
        """
        if not 0 <= link_id <= 255:
            raise ValueError(f"link_id must be in 0..255, got {link_id}")
        mav.signing = _SigningView(self, link_id=link_id, accept_unsigned=accept_unsigned)
        # decode() calls self.check_signature(...): an instance attribute takes precedence.
        mav.check_signature = lambda msgbuf, src_system, src_component: self._check(msgbuf, src_system, src_component)

    def _check(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        key = self._key
        assert key is not None
        digest = hashlib.sha256(key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            self._pending = Refusal.BAD_SIGNATURE
            return False
        link_id, timestamp = frame_signature_fields(msgbuf)
        stream = (link_id, src_system, src_component)
        last = self.streams.get(stream)
        if last is not None:
            if timestamp <= last:
                self._pending = Refusal.REPLAY
                return False
        elif timestamp + self._window < self.timestamp:
            self._pending = Refusal.REPLAY  # a new stream from more than a minute ago
            return False
        # Recorded only now, after the signature passed: a forgery cannot move a stream on.
        self.streams[stream] = timestamp
        self.streams.move_to_end(stream)
        while len(self.streams) > self.params.max_streams:
            self.streams.popitem(last=False)
        self.advance_to(timestamp)
        self.counts.accepted += 1
        return True

    def _allow_unsigned(self, msg_id: int, *, secure: bool) -> bool:
        """pymavlink's allow_unsigned_callback: after a failed check, or for an unsigned frame."""
        reason, self._pending = (self._pending or Refusal.UNSIGNED), None
        if secure or msg_id in self.params.allowed_unsigned_msg_ids:
            self.counts.accepted_unsigned += 1
            return True
        self.counts.refused[reason] += 1
        if self.on_refused is not None:
            self.on_refused(reason, msg_id)
        return False

    def admit_unknown(self, msg: mavlink.MAVLink_message, *, secure: bool = False) -> bool:
        """The signing rules for a frame pymavlink returned as MAVLink_unknown (an id outside the
        dialect, which pymavlink does not check): True if it may be handled."""
        if not self.active:
            return True
        buf = bytearray(msg.get_msgbuf())
        if frame_is_signed(msg) and len(buf) > SIGNATURE_BLOCK_LEN_BYTES + 10:
            if self._check(buf, msg.get_srcSystem(), msg.get_srcComponent()):
                return True
        return self._allow_unsigned(msg.get_msgId(), secure=secure)

    # --- persistence helpers (the autopilot's state file) ---------------------------------------
    def stream_records(self) -> list[list[int]]:
        return [[link, sysid, compid, ts] for (link, sysid, compid), ts in self.streams.items()]

    def restore_streams(self, records: Iterable[Iterable[int]]) -> None:
        for link, sysid, compid, ts in records:
            self.streams[(int(link), int(sysid), int(compid))] = int(ts)
        while len(self.streams) > self.params.max_streams:
            self.streams.popitem(last=False)


class _SigningView(mavlink.MAVLinkSigning):
    """What pymavlink reads as ``mav.signing``: the shared key and timestamp, this link's id.

    ``MAVLinkSigning.__init__`` is not called: its attributes are properties here (the shared
    state's), the rest are set below.
    """

    def __init__(self, state: SigningState, *, link_id: int, accept_unsigned: bool) -> None:  # noqa: D107
        self._state = state
        self.link_id = link_id
        self.secure = accept_unsigned
        self.stream_timestamps: dict = {}  # pymavlink's own table, unused (SigningState.streams)
        self.sig_count = self.badsig_count = self.goodsig_count = self.unsigned_count = self.reject_count = 0
        self.allow_unsigned_callback = self._allow

    def _allow(self, mav: mavlink.MAVLink, msg_id: int) -> bool:
        return self._state._allow_unsigned(msg_id, secure=self.secure)

    @property
    def secret_key(self) -> bytes | None:  # type: ignore[override]
        return self._state.key

    @secret_key.setter
    def secret_key(self, value) -> None:
        raise AttributeError("set the key on the SigningState")

    @property
    def sign_outgoing(self) -> bool:  # type: ignore[override]
        return self._state.active

    @sign_outgoing.setter
    def sign_outgoing(self, value) -> None:
        raise AttributeError("signing follows the SigningState's key")

    @property
    def timestamp(self) -> int:  # type: ignore[override]
        # sign_packet reads this, signs with it and writes it back + 1: monotonic per state.
        return self._state.timestamp

    @timestamp.setter
    def timestamp(self, value: int) -> None:
        self._state.advance_to(value)


def describe_refusals(counts: SigningCounts) -> str:
    r = counts.refused
    return (f"{r[Refusal.UNSIGNED]} unsigned, {r[Refusal.BAD_SIGNATURE]} bad signature, "
            f"{r[Refusal.REPLAY]} replayed")
