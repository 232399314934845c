"""MAVLink UDP link URLs (``udpin://HOST:PORT``, ``udpout://HOST:PORT``, ``udp://HOST:PORT``),
shared by the autopilot, the simulator and the ground-station CLI.

Hosts are IP literals or ``localhost`` only: no name resolution, so a loopback check cannot be
fooled by a resolver, and every link stays on loopback unless the caller allows remote hosts.
"""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass
from typing import Literal

Scheme = Literal["udpin", "udpout", "udp"]
SCHEMES: tuple[str, ...] = ("udpin", "udpout", "udp")

_URL_RE = re.compile(r"^(?P<scheme>[a-z]+)://(?:\[(?P<v6>[^\]]+)\]|(?P<host>[^:/\[\]]+)):(?P<port>\d{1,5})$")


class LinkUrlError(ValueError):
    """A link URL that cannot be used; the message says why."""


def is_loopback_host(host: str) -> bool:
    """True for a loopback IP literal or ``localhost`` (no name resolution is attempted)."""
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
        if self.scheme not in SCHEMES:
            raise LinkUrlError(f"unknown link scheme {self.scheme!r} ({', '.join(SCHEMES)})")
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
    def is_ipv6(self) -> bool:
        return ":" in self.ip

    @property
    def is_loopback(self) -> bool:
        return is_loopback_host(self.host)

    def with_port(self, port: int) -> LinkUrl:
        return LinkUrl(scheme=self.scheme, host=self.host, port=port)

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.scheme}://{host}:{self.port}"


def parse_link_url(
    text: str, *, schemes: tuple[str, ...] = ("udpin", "udpout"), allow_remote: bool = False
) -> LinkUrl:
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
