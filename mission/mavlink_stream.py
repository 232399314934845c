"""MAVLink over byte streams (TCP, serial) for ground-station tools, and the stream parser the
autopilot's stream links use too.

URL forms (:mod:`mission.link_url`):

- ``tcp://HOST:PORT`` (or ``tcpout://``): connect to a vehicle listening there, e.g. the
  autopilot's ``--gcs tcpin://`` port (MAVProxy's ``--master=tcp:HOST:PORT``, ArduPilot SITL's 5760);
- ``serial:///dev/ttyUSB0:57600`` (or ``?baud=57600``): a telemetry radio or USB link.

A byte stream has no datagram boundaries: a frame may arrive split over several reads or many
frames in one. :func:`parse_stream` therefore keeps the partial frame at the end of the bytes in
the parser for the next read (what pymavlink's ``parse_buffer`` does on a persistent parser),
and compacts the parser's buffer, which pymavlink only empties when it happens to be fully
consumed (split frames on a busy stream would grow it for ever). Garbage is reported as errors
and skipped; the parser resynchronises on the next frame start.

:class:`MavlinkStreamLink` has :class:`mission.mavlink_udp.MavlinkUdpLink`'s interface (``send``,
``receive``, ``close``, ``url``, ``local_url``, ``rx_errors``, ``tx_packets``, ``signing``), so
``lauv-mission`` drives either; :func:`open_link` picks the class for a URL.
"""

from __future__ import annotations

import logging
import os
import select
import socket
import time
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

from mission.link_url import LinkUrl, SerialUrl
from mission.mavlink_udp import MavlinkUdpLink, packer_and_parser
from mission.signing import SigningState

log = logging.getLogger(__name__)

READ_CHUNK_BYTES = 16384  # one read; a receive() call reads until the stream has nothing more
# The parser's buffer is compacted once this much of it has been consumed (a copy of the
# partial frame, at most 280 bytes, every few KB: cheap).
COMPACT_AFTER_BYTES = 4096
CONNECT_TIMEOUT_S = 3.0
SEND_TIMEOUT_S = 2.0  # a blocking send that long means the vehicle stopped reading


def parse_stream(parser: mavlink.MAVLink, data: bytes = b"", *,
                 max_frames: int | None = None) -> tuple[list[mavlink.MAVLink_message], list[str]]:
    """Append ``data`` to the stream's parser and take up to ``max_frames`` frames (good or bad)
    from what it holds: (well-formed messages, what was wrong with the bad ones). A partial frame
    stays in the parser; so do frames past ``max_frames`` (the caller comes back for them with
    ``data=b""``; :meth:`pending_bytes`). Never raises."""
    messages: list[mavlink.MAVLink_message] = []
    errors: list[str] = []
    limit = max_frames if max_frames is not None else 1 << 30
    chunk = data
    while len(messages) + len(errors) < limit:
        try:
            msg = parser.parse_char(chunk)
        except Exception as exc:  # noqa: BLE001 - pymavlink raises several types on malformed input
            # Skip the byte that started the bad frame; the next frame start resynchronises.
            parser.buf_index = min(parser.buf_index + 1, len(parser.buf))
            parser.expected_length = mavlink.HEADER_LEN_V1 + 2
            errors.append(f"unparsable: {exc}")
            chunk = b""
            continue
        chunk = b""
        if msg is None:
            break
        if isinstance(msg, mavlink.MAVLink_bad_data):
            errors.append(f"bad data ({msg.reason}, {len(msg.data)} bytes)")
        else:
            messages.append(msg)
    if chunk:  # max_frames was 0: keep the bytes for later
        parser.buf.extend(chunk)
    if parser.buf_index >= COMPACT_AFTER_BYTES:
        del parser.buf[:parser.buf_index]
        parser.buf_index = 0
    return messages, errors


def pending_bytes(parser: mavlink.MAVLink) -> int:
    """Bytes in the parser not yet taken as frames (a partial frame, or frames past max_frames)."""
    return parser.buf_len()


class MavlinkStreamLink:
    """A byte stream speaking MAVLink 2 as (``sysid``, ``compid``); blocking with timeouts.
    Subclasses provide the file descriptor and how to read and write it."""

    def __init__(self, url: LinkUrl | SerialUrl, *, sysid: int, compid: int,
                 clock: Callable[[], float] = time.monotonic, signing: SigningState | None = None) -> None:
        self.url = url
        self.clock = clock
        self._packer, self._parser = packer_and_parser(sysid, compid, signing)
        self.signing = signing
        self.rx_errors = 0
        self.tx_packets = 0
        self.closed_by_peer = False
        self.peer = url  # always known: the other end of the stream

    # --- what a stream provides ---------------------------------------------------------------
    def fileno(self) -> int:
        raise NotImplementedError

    def _read(self) -> bytes | None:
        """What is there to read now (b"" = nothing), None when the stream ended."""
        raise NotImplementedError

    def _write(self, data: bytes) -> None:
        raise NotImplementedError

    @property
    def local_url(self) -> str:
        return str(self.url)

    # --- I/O ---------------------------------------------------------------------------------------
    def send(self, msg: mavlink.MAVLink_message) -> bool:
        if self.closed_by_peer:
            return False
        data = msg.pack(self._packer)
        self._packer.seq = (self._packer.seq + 1) % 256
        try:
            self._write(data)
        except OSError as exc:
            log.warning("%s: send failed: %s", self.url, exc)
            self.closed_by_peer = True
            return False
        self.tx_packets += 1
        return True

    def receive(self, timeout_s: float) -> list[mavlink.MAVLink_message]:
        """Messages of everything that arrives within ``timeout_s`` (at least one wait)."""
        if self.closed_by_peer:
            time.sleep(max(0.0, timeout_s))  # keep the callers' loops paced until they time out
            return []
        try:
            ready, _, _ = select.select([self.fileno()], [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            return []
        if not ready:
            return []
        out: list[mavlink.MAVLink_message] = []
        while True:
            try:
                data = self._read()
            except OSError as exc:
                log.warning("%s: receive failed: %s", self.url, exc)
                data = None
            if data is None:
                log.warning("%s: the vehicle closed the link", self.url)
                self.closed_by_peer = True
                break
            if not data:
                break
            messages, errors = parse_stream(self._parser, data)
            self.rx_errors += len(errors)
            out.extend(messages)
        return out

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> MavlinkStreamLink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class MavlinkTcpLink(MavlinkStreamLink):
    """``tcp://HOST:PORT``: one TCP connection to a listening vehicle."""

    def __init__(self, url: LinkUrl, **kw) -> None:
        super().__init__(url, **kw)
        self._sock = socket.create_connection((url.ip, url.port), timeout=CONNECT_TIMEOUT_S)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # small frames, now
        self._sock.settimeout(SEND_TIMEOUT_S)

    def fileno(self) -> int:
        return self._sock.fileno()

    @property
    def local_url(self) -> str:
        host, port = self._sock.getsockname()[:2]
        return f"tcp://{f'[{host}]' if ':' in host else host}:{port}"

    def _read(self) -> bytes | None:
        # Not MSG_DONTWAIT: a socket with a timeout waits out EAGAIN itself (for the timeout).
        if not select.select([self._sock], [], [], 0)[0]:
            return b""
        data = self._sock.recv(READ_CHUNK_BYTES)
        return data if data else None  # b"" from a readable socket = the peer closed

    def _write(self, data: bytes) -> None:
        self._sock.sendall(data)  # socket.timeout (an OSError) after SEND_TIMEOUT_S

    def close(self) -> None:
        self._sock.close()


class MavlinkSerialLink(MavlinkStreamLink):
    """``serial:///dev/...:BAUD``: a serial device, 8N1, no flow control (pyserial sets it up)."""

    def __init__(self, url: SerialUrl, **kw) -> None:
        import serial  # noqa: PLC0415 - pyserial, only for serial links

        super().__init__(url, **kw)
        self._port = serial.Serial(url.path, baudrate=url.baud, timeout=0, write_timeout=SEND_TIMEOUT_S)

    def fileno(self) -> int:
        return self._port.fileno()

    def _read(self) -> bytes | None:
        try:
            return os.read(self._port.fileno(), READ_CHUNK_BYTES)
        except (BlockingIOError, InterruptedError):
            return b""

    def _write(self, data: bytes) -> None:
        import serial  # noqa: PLC0415

        try:
            self._port.write(data)
        except serial.SerialTimeoutException as exc:
            raise OSError(f"write timed out after {SEND_TIMEOUT_S:g} s") from exc

    def close(self) -> None:
        self._port.close()


def open_link(url: LinkUrl | SerialUrl, *, sysid: int, compid: int, clock: Callable[[], float] = time.monotonic,
              signing: SigningState | None = None) -> MavlinkUdpLink | MavlinkStreamLink:
    """The link for ``url``: UDP (udpin/udpout), TCP (tcp/tcpout) or serial. Raises OSError."""
    kw = dict(sysid=sysid, compid=compid, clock=clock, signing=signing)
    if isinstance(url, SerialUrl):
        return MavlinkSerialLink(url, **kw)
    if url.scheme in ("tcp", "tcpout"):
        return MavlinkTcpLink(url, **kw)
    return MavlinkUdpLink(url, **kw)
