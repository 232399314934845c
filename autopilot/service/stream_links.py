"""Ground-station links over byte streams: ``tcpin://HOST:PORT`` and ``serial:///dev/...:BAUD``.

- ``tcpin``: we listen (ArduPilot SITL's 5760 convention; port 0 = chosen by the OS); every
  accepted connection is one ground-station peer, at the remote (host, port) of the connection.
- ``serial``: a telemetry radio or USB link; one peer, whoever is on the other end, at
  (device path, baud). A device that fails (unplugged, the other end of a pty gone) is closed
  and opened again every :data:`SERIAL_REOPEN_S`.

The endpoints only move bytes: every chunk read goes to ``on_data(connection, bytes)``, where the
service feeds the peer's stream parser (:class:`~autopilot.service.mavlink_peer.MavlinkPeer`,
``stream=True``) and runs the same per-peer bounds as for a UDP datagram. What this module
bounds is memory and reading:

- **reading**: one read of at most ``read_chunk_bytes`` per readiness event; when the service
  reports that a peer has more than ``rx_pending_max_bytes`` received and not parsed yet (it
  parses no faster than the peer's frame budget), reading from it pauses until that is down to
  half. TCP's flow control then pushes back on the sender: a flooding station slows itself down
  and costs us a bounded buffer, not an unbounded one.
- **writing, with backpressure**: a frame goes out only while the connection's write buffer
  (ours, above the kernel's) is small: telemetry (``droppable``) is dropped above
  ``telemetry_buffer_max_bytes`` (ArduPilot skips a stream message when the port lacks the space
  for it), everything above ``write_buffer_max_bytes``; whole frames only, so the stream stays
  valid MAVLink (the reader sees a sequence gap). A TCP connection that stays above the
  telemetry limit for ``stalled_close_s`` (a reader that takes nothing: hung, or gone without a
  FIN) is closed, its slot and buffer freed; a serial link is never closed for it (its one peer
  is just slow: a radio at the edge of range).
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass

from autopilot.service.links import Address
from mission.link_url import LinkUrl, SerialUrl
from mission.ratelimit import RateLimitedLog

log = logging.getLogger(__name__)

SERIAL_REOPEN_S = 1.0
# Our own end of an accepted TCP connection: a small kernel send buffer (autotuning would let it
# grow to megabytes) so a reader that stops reading shows in our write buffer within ~64 KB.
TCP_SEND_BUFFER_BYTES = 64 << 10
SERIAL_BITS_PER_BYTE = 10  # 8N1: start + 8 data + stop


@dataclass(frozen=True, kw_only=True)
class StreamLimits:
    write_buffer_max_bytes: int  # above: every frame to this peer is dropped
    telemetry_buffer_max_bytes: int  # above: telemetry to it is dropped (replies still go)
    stalled_close_s: float | None  # above the telemetry limit this long: closed (None = never)
    rx_pending_max_bytes: int = 64 << 10  # received, not yet parsed: reading pauses above it
    read_chunk_bytes: int = 16 << 10  # one read per readiness event

    def __post_init__(self) -> None:
        if not 0 < self.telemetry_buffer_max_bytes <= self.write_buffer_max_bytes:
            raise ValueError("need 0 < telemetry_buffer_max_bytes <= write_buffer_max_bytes")
        if self.rx_pending_max_bytes < 2 * 280:  # room for a partial frame, always
            raise ValueError("rx_pending_max_bytes too small")


TCP_LIMITS = StreamLimits(write_buffer_max_bytes=64 << 10, telemetry_buffer_max_bytes=32 << 10, stalled_close_s=10.0)


def serial_limits(baud: int) -> StreamLimits:
    """One second of line time at most in our write buffer, telemetry up to half of it (at 57600
    baud: 5,760 and 2,880 bytes), so a reply never waits behind more than a second of telemetry."""
    line_bytes_per_s = baud // SERIAL_BITS_PER_BYTE
    hard = max(1024, line_bytes_per_s)
    return StreamLimits(write_buffer_max_bytes=hard, telemetry_buffer_max_bytes=hard // 2, stalled_close_s=None,
                        rx_pending_max_bytes=max(4096, min(64 << 10, 4 * line_bytes_per_s)),
                        read_chunk_bytes=4096)


class StreamConnection(asyncio.BufferedProtocol):
    """One byte stream (a TCP connection or the serial device) of a :class:`StreamEndpoint`."""

    def __init__(self, endpoint: StreamEndpoint, address: Address | None = None) -> None:
        self.endpoint = endpoint
        self.limits = endpoint.limits
        self.address: Address = address or ("?", 0)
        self.transport = None
        self._read_buffer = bytearray(self.limits.read_chunk_bytes)
        self._reading_paused = False
        self._blocked_since_s: float | None = None
        self.dropped_frames = 0  # not written: the write buffer was over a limit
        self.closed = False

    # --- asyncio protocol -----------------------------------------------------------------
    def connection_made(self, transport) -> None:
        self.transport = transport
        peername = transport.get_extra_info("peername")
        if peername:
            self.address = (peername[0], int(peername[1]))
            sock = transport.get_extra_info("socket")
            if sock is not None:
                try:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, TCP_SEND_BUFFER_BYTES)
                except OSError as exc:
                    log.debug("SO_SNDBUF not set: %s", exc)
        self.endpoint._opened(self)

    def get_buffer(self, sizehint: int) -> bytearray:
        return self._read_buffer  # bounds one read to read_chunk_bytes

    def buffer_updated(self, nbytes: int) -> None:
        self.data_received(bytes(self._read_buffer[:nbytes]))

    def data_received(self, data: bytes) -> None:
        if not self.closed:
            self.endpoint._data(self, data)

    def eof_received(self) -> bool:
        return False  # the peer's FIN: close our side too

    def connection_lost(self, exc: Exception | None) -> None:
        if self.closed:
            return
        self.closed = True
        self.endpoint._closed(self, exc)

    # --- what the service calls -------------------------------------------------------------
    def send(self, data: bytes, *, droppable: bool) -> bool:
        """Write one whole frame unless the write buffer is over its limit (see the module)."""
        t = self.transport
        if t is None or self.closed or t.is_closing():
            return False
        size = t.get_write_buffer_size()
        limits = self.limits
        if size <= limits.telemetry_buffer_max_bytes:
            self._blocked_since_s = None
        else:
            now = self.endpoint.clock_s()
            if self._blocked_since_s is None:
                self._blocked_since_s = now
            elif limits.stalled_close_s is not None and now - self._blocked_since_s >= limits.stalled_close_s:
                log.warning("%s: %s:%s has read nothing for %.0f s (%d bytes waiting, %d frames dropped): "
                            "connection closed", self.endpoint.name, self.address[0], self.address[1],
                            now - self._blocked_since_s, size, self.dropped_frames)
                self.close(abort=True)
                return False
            if droppable or size > limits.write_buffer_max_bytes:
                self.dropped_frames += 1
                self.endpoint.dropped_sends += 1
                self.endpoint._ratelog(logging.WARNING, f"slow-reader:{self.address}",
                                       "%s: %s:%s reads slower than we send: %s dropped (%d bytes waiting, %d frames "
                                       "dropped so far)", self.endpoint.name, self.address[0], self.address[1],
                                       "telemetry" if size <= limits.write_buffer_max_bytes else "every frame",
                                       size, self.dropped_frames)
                return False
        t.write(data)
        return True

    def throttle(self, pending_bytes: int) -> None:
        """Pause reading while the peer has more than rx_pending_max_bytes waiting to be parsed."""
        t = self.transport
        if t is None or self.closed:
            return
        if not self._reading_paused and pending_bytes > self.limits.rx_pending_max_bytes:
            self._reading_paused = True
            t.pause_reading()
            self.endpoint._ratelog(logging.WARNING, f"rx-paused:{self.address}",
                                   "%s: %s:%s sends faster than its frame budget: reading paused (%d bytes waiting)",
                                   self.endpoint.name, self.address[0], self.address[1], pending_bytes)
        elif self._reading_paused and pending_bytes <= self.limits.rx_pending_max_bytes // 2:
            self._reading_paused = False
            t.resume_reading()

    def close(self, *, abort: bool = False) -> None:
        t = self.transport
        if t is not None and not t.is_closing():
            t.abort() if abort else t.close()


class StreamEndpoint:
    """The connections of one stream link, by address; callbacks into the service."""

    def __init__(self, name: str, limits: StreamLimits, *, on_open: Callable[[StreamConnection], bool],
                 on_data: Callable[[StreamConnection, bytes], None],
                 on_closed: Callable[[StreamConnection], None], clock_s: Callable[[], float] = time.monotonic) -> None:
        self.name = name
        self.limits = limits
        self._on_open = on_open
        self._on_data = on_data
        self._on_closed = on_closed
        self.clock_s = clock_s
        self.connections: dict[Address, StreamConnection] = {}
        self.errors = 0
        self.dropped_sends = 0
        self._ratelog = RateLimitedLog(log)

    # --- the same calls as DatagramEndpoint (links.py) ------------------------------------------
    def send(self, data: bytes, addr: Address, *, droppable: bool = False) -> bool:
        conn = self.connections.get(addr)
        return conn.send(data, droppable=droppable) if conn is not None else False

    def disconnect(self, addr: Address) -> None:
        """Close the connection at ``addr`` (evicted or expired by the service)."""
        conn = self.connections.get(addr)
        if conn is not None:
            conn.close()

    def throttle(self, addr: Address, pending_bytes: int) -> None:
        conn = self.connections.get(addr)
        if conn is not None:
            conn.throttle(pending_bytes)

    def close(self) -> None:
        for conn in list(self.connections.values()):
            conn.close(abort=True)

    # --- from the connections -------------------------------------------------------------------
    def _opened(self, conn: StreamConnection) -> None:
        self.connections[conn.address] = conn
        try:
            admitted = self._on_open(conn)
        except Exception:  # noqa: BLE001 - a bug must not take the listener down
            log.exception("%s: error admitting %s", self.name, conn.address)
            admitted = False
        if not admitted:
            conn.close(abort=True)

    def _data(self, conn: StreamConnection, data: bytes) -> None:
        try:
            self._on_data(conn, data)
        except Exception:  # noqa: BLE001 - one bad chunk (or a bug) must not take the link down
            self.errors += 1
            log.exception("%s: error handling data from %s", self.name, conn.address)

    def _closed(self, conn: StreamConnection, exc: Exception | None) -> None:
        if self.connections.get(conn.address) is conn:
            del self.connections[conn.address]
        log.debug("%s: %s:%s closed%s", self.name, conn.address[0], conn.address[1], f" ({exc})" if exc else "")
        try:
            self._on_closed(conn)
        except Exception:  # noqa: BLE001
            log.exception("%s: error closing %s", self.name, conn.address)


class TcpServerEndpoint(StreamEndpoint):
    """``tcpin://HOST:PORT``: every accepted connection is a peer. ``await start()`` listens."""

    def __init__(self, url: LinkUrl, limits: StreamLimits = TCP_LIMITS, **kw) -> None:
        super().__init__(str(url), limits, **kw)
        self.url = url
        self.server: asyncio.AbstractServer | None = None

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        # reuse_address: a rebooted autopilot (PREFLIGHT_REBOOT_SHUTDOWN) binds the same port at once.
        self.server = await loop.create_server(lambda: StreamConnection(self), self.url.ip, self.url.port,
                                               reuse_address=True)

    @property
    def local_port(self) -> int:
        assert self.server is not None
        return int(self.server.sockets[0].getsockname()[1])

    def close(self) -> None:
        if self.server is not None:
            self.server.close()  # no new connections; the open ones are aborted below
        super().close()


class SerialTransport:
    """The few transport calls :class:`StreamConnection` makes, on a serial device's file
    descriptor (non-blocking reads and writes on the event loop; pyserial only sets the line up)."""

    def __init__(self, loop: asyncio.AbstractEventLoop, port, protocol: StreamConnection) -> None:
        self._loop = loop
        self._port = port
        self._fd = port.fileno()
        os.set_blocking(self._fd, False)
        self._protocol = protocol
        self._chunk = protocol.limits.read_chunk_bytes
        self._buffer = bytearray()
        self._closing = False
        self._reading = True
        loop.add_reader(self._fd, self._read_ready)

    def get_extra_info(self, name: str, default=None):
        return default

    def _read_ready(self) -> None:
        try:
            data = os.read(self._fd, self._chunk)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:  # EIO: unplugged, or the other end of a pty closed
            self._fail(exc)
            return
        if not data:  # readable with nothing to read: the line hung up
            self._fail(OSError("hang-up"))
            return
        self._protocol.data_received(data)

    def write(self, data: bytes) -> None:
        if self._closing:
            return
        if not self._buffer:
            try:
                n = os.write(self._fd, data)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError as exc:
                self._fail(exc)
                return
            if n == len(data):
                return
            self._loop.add_writer(self._fd, self._write_ready)
            data = data[n:]
        self._buffer.extend(data)

    def _write_ready(self) -> None:
        try:
            n = os.write(self._fd, self._buffer)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._fail(exc)
            return
        del self._buffer[:n]
        if not self._buffer:
            self._loop.remove_writer(self._fd)

    def get_write_buffer_size(self) -> int:
        return len(self._buffer)

    def pause_reading(self) -> None:
        if self._reading and not self._closing:
            self._reading = False
            self._loop.remove_reader(self._fd)

    def resume_reading(self) -> None:
        if not self._reading and not self._closing:
            self._reading = True
            self._loop.add_reader(self._fd, self._read_ready)

    def is_closing(self) -> bool:
        return self._closing

    def _fail(self, exc: Exception) -> None:
        self._close(exc)

    def close(self) -> None:
        self._close(None)

    abort = close

    def _close(self, exc: Exception | None) -> None:
        if self._closing:
            return
        self._closing = True
        self._loop.remove_reader(self._fd)
        self._loop.remove_writer(self._fd)
        self._buffer.clear()
        try:
            self._port.close()
        except OSError:
            pass
        self._loop.call_soon(self._protocol.connection_lost, exc)


class SerialEndpoint(StreamEndpoint):
    """``serial:///dev/...:BAUD``: the one peer on the other end of the line."""

    def __init__(self, url: SerialUrl, **kw) -> None:
        super().__init__(str(url), serial_limits(url.baud), **kw)
        self.url = url
        self._stopped = False
        self._reopen: asyncio.TimerHandle | None = None

    async def start(self) -> None:
        self.open()

    def open(self) -> None:
        """Open the device now (raises OSError: a missing device is a start-up error)."""
        import serial  # noqa: PLC0415 - pyserial, only for serial links

        loop = asyncio.get_running_loop()
        try:
            # exclusive: TIOCEXCL, so a second program cannot open the radio under us.
            port = serial.Serial(self.url.path, baudrate=self.url.baud, timeout=0, write_timeout=0, exclusive=True)
        except serial.SerialException as exc:
            raise OSError(f"{self.url}: {exc}") from exc
        conn = StreamConnection(self, (self.url.path, self.url.baud))
        conn.connection_made(SerialTransport(loop, port, conn))

    def _closed(self, conn: StreamConnection, exc: Exception | None) -> None:
        super()._closed(conn, exc)
        if not self._stopped:
            log.warning("%s: device closed (%s): opening it again every %g s", self.name, exc or "closed",
                        SERIAL_REOPEN_S)
            self._schedule_reopen()

    def _schedule_reopen(self) -> None:
        self._reopen = asyncio.get_running_loop().call_later(SERIAL_REOPEN_S, self._try_reopen)

    def _try_reopen(self) -> None:
        if self._stopped:
            return
        try:
            self.open()
        except OSError as exc:
            self._ratelog(logging.WARNING, "serial-reopen", "%s: cannot open: %s", self.name, exc)
            self._schedule_reopen()
            return
        log.warning("%s: device open again", self.name)

    def close(self) -> None:
        self._stopped = True
        if self._reopen is not None:
            self._reopen.cancel()
        super().close()
