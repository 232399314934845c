"""Telemetry logs in the standard ``.tlog`` format: every MAVLink packet in and out.

A ``.tlog`` (QGroundControl / MAVProxy / Mission Planner) is a plain concatenation of records,
each an 8-byte big-endian timestamp in microseconds since the Unix epoch followed by one raw
MAVLink packet. ``pymavlink.mavutil.mavlink_connection(path)`` and ``mavlogdump.py`` read it.

Timestamps are wall-clock time (what the format means and what the tools display); the
simulation time of a sensor frame is inside its messages (``time_usec`` / ``time_boot_ms``).
Writes are buffered and flushed by :meth:`TlogWriter.flush` (the service calls it about once a
second and on exit), so logging costs no system call per packet.
"""

from __future__ import annotations

import logging
import os
import struct
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from mission import hil_codec  # the pure SITL codec: robust datagram parsing

log = logging.getLogger(__name__)

_STAMP = struct.Struct(">Q")
_V2_MAGIC = 0xFD
_V1_MAGIC = 0xFE


class TlogWriter:
    """Append MAVLink packets with a wall-clock timestamp to a ``.tlog`` file."""

    def __init__(self, path: Path, *, clock_s: Callable[[], float] = time.time) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "ab", buffering=1 << 16)
        self._clock_s = clock_s
        self.packets = 0

    def write(self, packet: bytes) -> None:
        """Log one raw MAVLink packet (header to CRC/signature)."""
        if self._file.closed:
            return
        self._file.write(_STAMP.pack(int(self._clock_s() * 1e6)) + packet)
        self.packets += 1

    def write_message(self, msg: mavlink.MAVLink_message) -> None:
        buf = msg.get_msgbuf()
        if buf:
            self.write(bytes(buf))

    def flush(self) -> None:
        if not self._file.closed:
            self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            log.info("tlog %s: %d packets", self.path, self.packets)


def packet_length(header: bytes) -> int | None:
    """Total length of the MAVLink packet starting with ``header`` (>= 3 bytes), or None."""
    if len(header) < 3:
        return None
    if header[0] == _V2_MAGIC:
        signed = bool(header[2] & mavlink.MAVLINK_IFLAG_SIGNED)
        return 10 + header[1] + 2 + (13 if signed else 0)
    if header[0] == _V1_MAGIC:
        return 6 + header[1] + 2
    return None


@dataclass
class TlogScan:
    """What :func:`read_tlog` found, filled in as it reads (for tools that must tell a damaged log
    from a whole one: ``lauv-replay``). ``end_offset < size`` once it is exhausted: it stopped at
    a torn record or at bytes that are no record (a truncated file, or not a tlog)."""

    size: int = 0
    end_offset: int = 0
    records: int = 0
    bad_packets: int = 0  # whole records whose packet did not parse (CRC, unknown id)

    @property
    def complete(self) -> bool:
        return self.end_offset == self.size


def read_tlog(path: Path, *, scan: TlogScan | None = None) -> Iterator[tuple[float, mavlink.MAVLink_message]]:
    """(wall time s, message) for every well-formed record of a ``.tlog``; stops at a torn tail.

    A lighter reader than ``mavutil`` for the launcher and tests (no dialect guessing). ``scan``,
    if given, is kept up to date with where it got to.
    """
    parser = hil_codec.new_parser()
    data = Path(path).read_bytes()
    scan = scan if scan is not None else TlogScan()
    scan.size = len(data)
    pos = 0
    while pos + 8 + 3 <= len(data):
        (stamp_us,) = _STAMP.unpack_from(data, pos)
        length = packet_length(data[pos + 8 : pos + 11])
        if length is None or pos + 8 + length > len(data):
            break
        packet = data[pos + 8 : pos + 8 + length]
        pos += 8 + length
        scan.end_offset = pos
        scan.records += 1
        parsed = hil_codec.parse_datagram(parser, packet)
        if parsed.errors:
            scan.bad_packets += 1
        for msg in parsed.messages:
            yield stamp_us / 1e6, msg
