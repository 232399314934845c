"""Link URLs and the asyncio UDP endpoints behind them.

URL forms (the PX4 / MAVSDK spelling):

- ``udpin://HOST:PORT``: bind HOST:PORT (port 0 = chosen by the OS) and answer whoever talks;
- ``udpout://HOST:PORT``: send to a ground station listening at HOST:PORT (from an ephemeral
  local port), the way PX4 SITL talks to QGroundControl on 14550;
- ``udp://HOST:PORT``: the simulator, listening at HOST:PORT (we send from an ephemeral port).

Only loopback hosts are accepted unless ``allow_remote`` (a SITL autopilot has no business on a
network by accident). Hosts are IP literals or ``localhost``; no name resolution happens.
"""

from __future__ import annotations

import asyncio
import logging
import socket
from collections.abc import Callable

from mission.link_url import LinkUrl, LinkUrlError, is_loopback_host, parse_link_url
from mission.ratelimit import RateLimitedLog

__all__ = ["Address", "DatagramEndpoint", "LinkUrl", "LinkUrlError", "is_loopback_host", "parse_link_url"]

log = logging.getLogger(__name__)

Address = tuple  # (host, port) as asyncio reports it


# asyncio's own datagram transport reads ONE datagram per readiness event, i.e. per loop
# iteration; under lockstep every iteration also handles a simulator frame, so a flooded
# ground-station socket was drained at the frame rate (~300 datagrams/s on a loaded 2-core
# machine) and the kernel dropped the rest, an honest station's heartbeats with them (a false
# "GCS lost", found by tests/test_sitl_fuzz.py). This endpoint reads up to this many per event.
MAX_DATAGRAMS_PER_WAKEUP = 16  # x ~0.3 ms: an iteration stays a few ms even when flooded
MAX_DATAGRAM_BYTES = 65535
# Room for bursts (a few 64 KB datagrams fill the default ~208 KB): the kernel caps it at
# net.core.rmem_max; bounded memory either way.
RECEIVE_BUFFER_BYTES = 1 << 20


class DatagramEndpoint:
    """A non-blocking UDP socket on the event loop: every datagram goes to a callback (up to
    MAX_DATAGRAMS_PER_WAKEUP per readiness event), nothing here raises."""

    def __init__(self, name: str, on_datagram: Callable[[bytes, Address], None], sock: socket.socket,
                 loop: asyncio.AbstractEventLoop) -> None:
        self.name = name
        self._on_datagram = on_datagram
        self._sock: socket.socket | None = sock
        self._loop = loop
        self.errors = 0
        self.dropped_sends = 0  # the socket's send buffer was full (UDP: lost like on the wire)
        self._ratelog = RateLimitedLog(log)
        loop.add_reader(sock.fileno(), self._read_ready)

    def _read_ready(self) -> None:
        for _ in range(MAX_DATAGRAMS_PER_WAKEUP):
            if self._sock is None:
                return
            try:
                data, addr = self._sock.recvfrom(MAX_DATAGRAM_BYTES)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. ICMP port unreachable reported on the next receive
                self.error_received(exc)
                return
            self.datagram_received(data, addr)

    def datagram_received(self, data: bytes, addr: Address) -> None:
        try:
            self._on_datagram(data, addr)
        except Exception:  # one bad datagram (or a bug) must not take the endpoint down
            self.errors += 1
            log.exception("%s: error handling a datagram from %s", self.name, addr)

    def error_received(self, exc: Exception) -> None:
        # e.g. ICMP port unreachable from an udpout peer that is not listening (yet).
        self.errors += 1
        log.debug("%s: socket error %s", self.name, exc)

    def send(self, data: bytes, addr: Address, *, droppable: bool = False) -> bool:
        """Send one datagram; False if it was not (``droppable``, telemetry, matters to stream
        links only: a full UDP send buffer drops any datagram, as the wire would)."""
        if self._sock is None:
            return False
        try:
            self._sock.sendto(data, addr)
        except (BlockingIOError, InterruptedError):
            self.dropped_sends += 1
            self._ratelog(logging.WARNING, f"send-full:{self.name}", "%s: send buffer full, datagram to %s dropped "
                          "(%d so far)", self.name, addr, self.dropped_sends)
            return False
        except OSError as exc:
            self.error_received(exc)
            return False
        return True

    def disconnect(self, addr: Address) -> None:
        """Nothing to close for a UDP peer (stream links close its connection)."""

    @property
    def local_port(self) -> int:
        assert self._sock is not None
        return int(self._sock.getsockname()[1])

    def close(self) -> None:
        if self._sock is not None:
            self._loop.remove_reader(self._sock.fileno())
            self._sock.close()
            self._sock = None


async def open_endpoint(
    name: str, bind_host: str, bind_port: int, on_datagram: Callable[[bytes, Address], None]
) -> DatagramEndpoint:
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET6 if ":" in bind_host else socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setblocking(False)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        except OSError as exc:  # not fatal: the default buffer still works
            log.debug("%s: SO_RCVBUF not set: %s", name, exc)
        sock.bind((bind_host, bind_port))
    except BaseException:
        sock.close()
        raise
    return DatagramEndpoint(name, on_datagram, sock, loop)


def bind_host_for(url: LinkUrl) -> str:
    """Where to bind for a link: the URL's own host for udpin/tcpin, else the matching local side."""
    if url.scheme in ("udpin", "tcpin"):
        return url.ip
    if url.is_loopback:
        return "::1" if ":" in url.ip else "127.0.0.1"
    return "::" if ":" in url.ip else "0.0.0.0"
