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
import ipaddress
import logging
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

log = logging.getLogger(__name__)

Address = tuple  # (host, port) as asyncio reports it
Scheme = Literal["udpin", "udpout", "udp"]

_URL_RE = re.compile(r"^(?P<scheme>[a-z]+)://(?:\[(?P<v6>[^\]]+)\]|(?P<host>[^:/\[\]]+)):(?P<port>\d{1,5})$")


class LinkUrlError(ValueError):
    """A link URL that cannot be used; the message says why."""


def is_loopback_host(host: str) -> bool:
    """True for a loopback IP literal or ``localhost``."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True, kw_only=True)
class LinkUrl:
    scheme: Scheme
    host: str
    port: int

    def __post_init__(self) -> None:
        if self.scheme not in ("udpin", "udpout", "udp"):
            raise LinkUrlError(f"unknown link scheme {self.scheme!r} (udpin, udpout or udp)")
        if not 0 <= self.port <= 65535:
            raise LinkUrlError(f"port must be in 0..65535, got {self.port}")
        if self.scheme in ("udpout", "udp") and self.port == 0:
            raise LinkUrlError(f"{self.scheme}:// needs the peer's port, got 0")
        if self.host.lower() != "localhost":
            try:
                ipaddress.ip_address(self.host)
            except ValueError:
                raise LinkUrlError(f"host must be an IP address or localhost, got {self.host!r}") from None

    @property
    def ip(self) -> str:
        return "127.0.0.1" if self.host.lower() == "localhost" else self.host

    @property
    def is_loopback(self) -> bool:
        return is_loopback_host(self.host)

    def with_port(self, port: int) -> LinkUrl:
        return LinkUrl(scheme=self.scheme, host=self.host, port=port)

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.scheme}://{host}:{self.port}"


def parse_link_url(text: str, *, schemes: tuple[str, ...], allow_remote: bool = False) -> LinkUrl:
    """Parse ``scheme://HOST:PORT``; refuse other schemes and (unless allowed) remote hosts."""
    m = _URL_RE.match(text.strip())
    if m is None:
        raise LinkUrlError(f"expected {'|'.join(schemes)}://HOST:PORT, got {text!r}")
    scheme = m["scheme"]
    if scheme not in schemes:
        raise LinkUrlError(f"scheme {scheme!r} not allowed here (expected {', '.join(schemes)}), got {text!r}")
    url = LinkUrl(scheme=scheme, host=m["v6"] or m["host"], port=int(m["port"]))  # type: ignore[arg-type]
    if not allow_remote and not url.is_loopback:
        raise LinkUrlError(f"{url}: {url.host} is not a loopback address (use --allow-remote to permit it)")
    return url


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
