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
from collections.abc import Callable

from mission.link_url import LinkUrl, LinkUrlError, is_loopback_host, parse_link_url

__all__ = ["Address", "DatagramEndpoint", "LinkUrl", "LinkUrlError", "is_loopback_host", "parse_link_url"]

log = logging.getLogger(__name__)

Address = tuple  # (host, port) as asyncio reports it


class DatagramEndpoint(asyncio.DatagramProtocol):
    """An asyncio UDP endpoint that hands every datagram to a callback and never raises."""

    def __init__(self, name: str, on_datagram: Callable[[bytes, Address], None]) -> None:
        self.name = name
        self._on_datagram = on_datagram
        self.transport: asyncio.DatagramTransport | None = None
        self.errors = 0

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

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

    def send(self, data: bytes, addr: Address) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(data, addr)

    @property
    def local_port(self) -> int:
        assert self.transport is not None
        return int(self.transport.get_extra_info("sockname")[1])

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


async def open_endpoint(
    name: str, bind_host: str, bind_port: int, on_datagram: Callable[[bytes, Address], None]
) -> DatagramEndpoint:
    loop = asyncio.get_running_loop()
    _, endpoint = await loop.create_datagram_endpoint(
        lambda: DatagramEndpoint(name, on_datagram), local_addr=(bind_host, bind_port)
    )
    return endpoint


def bind_host_for(url: LinkUrl) -> str:
    """Where to bind for a link: the URL's own host for udpin, else the matching local side."""
    if url.scheme == "udpin":
        return url.ip
    if url.is_loopback:
        return "::1" if ":" in url.ip else "127.0.0.1"
    return "::" if ":" in url.ip else "0.0.0.0"
