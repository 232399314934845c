"""The autopilot's MAVLink 2 signing: its key, its state file, SETUP_SIGNING, refusal counts.

The mechanics (signing outgoing frames, checking incoming ones, streams and timestamps) are
:class:`mission.signing.SigningState`, shared with ``lauv-mission``; this module is the vehicle's
policy around it (``docs/autopilot.md``, "Signing" and "Threat model"):

- **Key.** ``--signing-key FILE`` for the run; otherwise the key a SETUP_SIGNING stored; otherwise
  none (signing off: everything is accepted and nothing signed, as before). ``--require-signing``
  refuses to start without a key and refuses SETUP_SIGNING's "signing off".
- **SETUP_SIGNING** is applied only when it arrives on a secure link (``--secure-gcs URL``, always
  loopback: ArduPilot's channel 0 / USB); elsewhere it is refused with a STATUSTEXT. The new key
  takes effect on every link at once and is stored (as ArduPilot keeps it in its storage), so
  the vehicle keeps it across restarts. The all-zero key with timestamp 0 turns signing off.
- **State file** ``<state-dir>/signing.json`` (``{"format": 1, "timestamp": T, "streams":
  [[link_id, sysid, compid, T], ...], "key": "<64 hex>"}``, ``key`` only when SETUP_SIGNING set
  one; mode 0600): written atomically (temporary file, fsync, ``os.replace``, as ``params.json``)
  every :data:`SAVE_PERIOD_S` of wall clock while signing is on, after a SETUP_SIGNING, and at
  exit. While running, the stored timestamp is the current one plus :data:`TIMESTAMP_RESERVE_S`,
  so even after ``kill -9`` (up to a save period of frames unsaved) and with a clock that is
  behind, the next run never signs with a timestamp it already used; at exit it is the last one
  used (+1), so restarts in a row do not push it ahead of the clock. A file that cannot be read is moved aside
  (``signing.json.corrupt-<UTC time>``, :mod:`autopilot.service.state_files`) with a CRITICAL
  start-up notice.
- **A station that was refused** gets a signed HEARTBEAT (at most 1/s per address, no peer slot):
  see :meth:`VehicleSigning.hint_due`.
- **Refusals** are counted by kind (unsigned, bad signature, replayed), logged rate-limited with
  the sender's address, reported in SYS_STATUS ``errors_count1..3`` and, when they grew, in a
  WARNING STATUSTEXT at most every :data:`REPORT_PERIOD_S`.
"""

from __future__ import annotations

import errno
import glob
import json
import logging
import math
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from autopilot.service.state_files import fsync_directory, move_aside, remove_stale_temporaries
from mission.bounded_json import InputLimitError, loads_bounded, read_file_bounded
from mission.link_url import LinkUrl
from mission.mission_files import write_text_atomically
from mission.signing import (
    KEY_LEN_BYTES,
    TIMESTAMP_MAX,
    TIMESTAMP_UNITS_PER_S,
    Refusal,
    SigningKeyError,
    SigningState,
    describe_refusals,
    key_fingerprint,
)

log = logging.getLogger(__name__)

SIGNING_FILE = "signing.json"
STORE_FORMAT = 1
STORE_MAX_BYTES = 64 << 10
SAVE_PERIOD_S = 10.0
# More than a save period: frames signed after the last save (up to SAVE_PERIOD_S of them at the
# wall clock's pace) are below what the next run starts from.
TIMESTAMP_RESERVE_S = SAVE_PERIOD_S + 5.0
REPORT_PERIOD_S = 10.0
LOG_PERIOD_S = 5.0
HINT_PERIOD_S = 1.0
HINT_ADDRESSES = 64

Notice = tuple[int, str]  # (MAV_SEVERITY, text)


@dataclass(frozen=True)
class StoredSigning:
    timestamp: int = 0
    key: bytes | None = None
    streams: tuple[tuple[int, int, int, int], ...] = ()


def parse_signing_store(data: bytes) -> StoredSigning:
    """The content of ``signing.json``; ValueError naming what is wrong (strict, as params.json)."""
    try:
        obj = loads_bounded(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise ValueError("not UTF-8") from None
    except InputLimitError:
        raise
    except ValueError as exc:
        raise ValueError(f"not valid JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise ValueError("not a JSON object")
    if obj.get("format", STORE_FORMAT) != STORE_FORMAT:
        raise ValueError(f"format {obj.get('format')!r}, expected {STORE_FORMAT}")
    ts = obj.get("timestamp")
    if not isinstance(ts, int) or isinstance(ts, bool) or not 0 <= ts <= TIMESTAMP_MAX:
        raise ValueError(f"timestamp {ts!r} is not an integer in 0..2^48-1")
    key = None
    if "key" in obj:
        text = obj["key"]
        if not isinstance(text, str) or len(text) != 2 * KEY_LEN_BYTES:
            raise ValueError("key is not 64 hexadecimal digits")
        try:
            key = bytes.fromhex(text)
        except ValueError:
            raise ValueError("key is not 64 hexadecimal digits") from None
        if not any(key):
            raise ValueError("key is all zero")
    streams = obj.get("streams", [])
    if not isinstance(streams, list) or len(streams) > 1024:
        raise ValueError("streams is not a list of at most 1024 entries")
    out = []
    for entry in streams:
        if (not isinstance(entry, list) or len(entry) != 4
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in entry)
                or not (0 <= entry[0] <= 255 and 0 <= entry[1] <= 255 and 0 <= entry[2] <= 255
                        and 0 <= entry[3] <= TIMESTAMP_MAX)):
            raise ValueError(f"stream entry {entry!r} is not [link_id, sysid, compid, timestamp]")
        out.append(tuple(entry))
    return StoredSigning(timestamp=ts, key=key, streams=tuple(out))


class SigningStore:
    """``signing.json`` in the state directory, replaced atomically (as ``params.json``)."""

    def __init__(self, path: Path, *, unix_s: Callable[[], float] = time.time) -> None:
        self.path = Path(path)
        self._unix_s = unix_s
        self.unavailable: str | None = None  # why saving is off for this run

    def load(self) -> tuple[StoredSigning, str | None]:
        """(what is stored, a notice text if the file could not be used)."""
        remove_stale_temporaries(self.path.parent, glob.escape(self.path.name) + ".*.tmp")
        try:
            data = read_file_bounded(self.path, max_bytes=STORE_MAX_BYTES)
        except FileNotFoundError:
            return StoredSigning(), None
        except OSError as exc:
            problem = f"unreadable: {exc.strerror or exc}"
        except InputLimitError as exc:
            problem = str(exc)
        else:
            try:
                return parse_signing_store(data), None
            except ValueError as exc:
                problem = str(exc)
        try:
            moved = move_aside(self.path, unix_s=self._unix_s())
        except OSError as exc:
            self.unavailable = f"{self.path.name} unusable and not movable ({exc.strerror or exc})"
            log.error("signing state %s: %s; cannot move it aside (%s): not saved in this run", self.path, problem, exc)
            return StoredSigning(), (f"{self.path.name} corrupt ({problem}), cannot be moved: signing timestamp "
                                     "from the clock, a stored key (if any) lost for this run")
        log.error("signing state %s: %s; moved to %s", self.path, problem, moved)
        return StoredSigning(), (f"{self.path.name} corrupt ({problem}): moved to {moved.name}; signing timestamp "
                                 "from the clock, a stored key (if any) not loaded")

    def save(self, stored: StoredSigning) -> None:
        if self.unavailable is not None:
            raise OSError(errno.EROFS, self.unavailable)
        obj: dict = {"format": STORE_FORMAT, "timestamp": int(stored.timestamp),
                     "streams": [list(s) for s in stored.streams]}
        if stored.key is not None:
            obj["key"] = stored.key.hex()
        text = json.dumps(obj) + "\n"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # mkstemp creates the file 0600: the key, if stored, is readable by the owner only.
        write_text_atomically(self.path, text, temp_prefix=self.path.name + ".")
        fsync_directory(self.path.parent)


class VehicleSigning:
    """The autopilot's signing: one :class:`SigningState` for every ground-station peer."""

    def __init__(self, *, state_dir: Path, key: bytes | None, key_source: str | None, require: bool,
                 gcs_urls: Sequence[LinkUrl], unix_s: Callable[[], float] = time.time,
                 monotonic_s: Callable[[], float] = time.monotonic) -> None:
        self._unix_s = unix_s
        self._now = monotonic_s
        self.require = require
        self.notices: list[Notice] = []
        self.store = SigningStore(state_dir / SIGNING_FILE, unix_s=unix_s)
        stored, problem = self.store.load()
        if problem is not None:
            self.notices.append((mavlink.MAV_SEVERITY_CRITICAL, problem))
        self._stored_key = stored.key  # what SETUP_SIGNING set; kept in the file as it is
        active = key if key is not None else stored.key
        if require and active is None:
            raise ValueError("--require-signing: no signing key (give --signing-key FILE, or store one with "
                             "SETUP_SIGNING on a --secure-gcs link first)")
        self.state = SigningState(active, unix_s=unix_s, initial_timestamp=stored.timestamp)
        self.state.restore_streams(stored.streams)
        self._last_saved_s = -math.inf
        self._last_report_s = -math.inf
        self._reported_total = 0
        self._last_log_s = -math.inf
        self._suppressed = 0
        self._hints: OrderedDict = OrderedDict()  # address -> when it last got a signed HEARTBEAT
        if active is not None:
            source = key_source if key is not None else f"{SIGNING_FILE} (set by SETUP_SIGNING)"
            log.info("MAVLink signing on: key %s from %s, timestamp %d", key_fingerprint(active), source,
                     self.state.timestamp)
        else:
            remote = [str(u) for u in gcs_urls if not u.is_loopback]
            if remote:
                text = (f"MAVLink signing OFF on a non-loopback link ({', '.join(remote)}): anyone who reaches it "
                        "can command the vehicle; use --signing-key FILE (and --require-signing)")
                log.warning("%s", text)
                self.notices.append((mavlink.MAV_SEVERITY_CRITICAL, text))

    @property
    def active(self) -> bool:
        return self.state.active

    @property
    def refused_counts(self) -> tuple[int, int, int]:
        r = self.state.counts.refused
        return r[Refusal.UNSIGNED], r[Refusal.BAD_SIGNATURE], r[Refusal.REPLAY]

    # --- SETUP_SIGNING ------------------------------------------------------------------------
    def handle_setup_signing(self, msg: mavlink.MAVLink_message, *, secure: bool, link: str) -> Notice:
        """Apply (secure link) or refuse a SETUP_SIGNING; the STATUSTEXT that says which."""
        if not secure:
            log.warning("SETUP_SIGNING from %s/%s on %s refused: not a secure link", msg.get_srcSystem(),
                        msg.get_srcComponent(), link)
            return (mavlink.MAV_SEVERITY_WARNING, "SETUP_SIGNING refused: not a secure link (only --secure-gcs "
                                                  "links may set the key)")
        key = bytes(msg.secret_key) if not isinstance(msg.secret_key, bytes) else msg.secret_key
        key = key[:KEY_LEN_BYTES].ljust(KEY_LEN_BYTES, b"\0")  # pymavlink strips trailing NULs
        if not any(key):
            if self.require:
                return (mavlink.MAV_SEVERITY_WARNING, "SETUP_SIGNING refused: signing is required (--require-signing)")
            self.state.key = None
            self._stored_key = None
            text = "Signing off (SETUP_SIGNING with the zero key)"
        else:
            try:
                self.state.key = key
            except SigningKeyError as exc:
                return (mavlink.MAV_SEVERITY_WARNING, f"SETUP_SIGNING refused: {exc}")
            self._stored_key = key
            self.state.advance_to(int(msg.initial_timestamp))
            text = f"Signing key set (fingerprint {key_fingerprint(key)})"
        log.warning("%s by %s/%s on %s", text, msg.get_srcSystem(), msg.get_srcComponent(), link)
        try:
            self.save()
        except OSError as exc:
            log.error("signing state not saved: %s", exc)
            return (mavlink.MAV_SEVERITY_CRITICAL, f"{text}, but NOT saved: {exc.strerror or exc}")
        return (mavlink.MAV_SEVERITY_NOTICE, text)

    # --- refusals -----------------------------------------------------------------------------
    def refused(self, count: int, address, link: str) -> None:
        """``count`` frames of one datagram from ``address`` were refused: logged rate-limited."""
        now = self._now()
        if now - self._last_log_s < LOG_PERIOD_S:
            self._suppressed += count
            return
        self._last_log_s = now
        more = f" (+{self._suppressed} since the last line)" if self._suppressed else ""
        self._suppressed = 0
        log.warning("signing: refused %d frame(s) from %s:%s on %s%s; totals %s", count, address[0], address[1], link,
                    more, describe_refusals(self.state.counts))

    def hint_due(self, address) -> bool:
        """Whether an address whose frames were refused gets a signed HEARTBEAT now: at most one
        per :data:`HINT_PERIOD_S` per address, :data:`HINT_ADDRESSES` addresses remembered.

        A udpin link only answers stations it has heard, so without this a station without the
        key (or with a clock more than a minute behind ours, whose new stream is refused) would
        hear nothing at all: a radio link would carry our heartbeats to it anyway. The answer is
        one small signed frame a second per address, never a peer slot or a stream."""
        now = self._now()
        last = self._hints.get(address)
        if last is not None and now - last < HINT_PERIOD_S:
            return False
        self._hints[address] = now
        self._hints.move_to_end(address)
        while len(self._hints) > HINT_ADDRESSES:
            self._hints.popitem(last=False)
        return True

    def poll(self) -> Notice | None:
        """From the tick: the periodic save, and a STATUSTEXT when the refusals grew (bounded)."""
        now = self._now()
        if self.state.active and now - self._last_saved_s >= SAVE_PERIOD_S:
            try:
                self.save()
            except OSError as exc:
                self._last_saved_s = now  # retried a period later, not every tick
                log.error("signing state not saved: %s", exc)
        total = self.state.counts.refused_total
        if total > self._reported_total and now - self._last_report_s >= REPORT_PERIOD_S:
            self._last_report_s = now
            self._reported_total = total
            return (mavlink.MAV_SEVERITY_WARNING, f"Signing: refused {describe_refusals(self.state.counts)} frames")
        return None

    def save(self, *, final: bool = False) -> None:
        """``final``: at exit, nothing more will be signed, so the timestamp is stored as it is
        (restarts in a row do not push it ahead of the clock); while running, with the reserve."""
        self._last_saved_s = self._now()
        ahead = 1 if final else int(TIMESTAMP_RESERVE_S * TIMESTAMP_UNITS_PER_S)
        self.store.save(StoredSigning(timestamp=min(TIMESTAMP_MAX, self.state.timestamp + ahead), key=self._stored_key,
                                      streams=tuple(tuple(r) for r in self.state.stream_records())))

    def close(self) -> None:
        if not (self.state.active or self._stored_key is not None or self.store.path.exists()):
            return  # never signed: no file to write
        try:
            self.save(final=True)
        except OSError as exc:
            log.error("signing state not saved at exit: %s", exc)
        c = self.state.counts
        log.info("signing: %d signed frames accepted, %d unsigned let through, refused %s", c.accepted,
                 c.accepted_unsigned, describe_refusals(c))
