"""MAVLink link URLs, shared by the autopilot, the simulator and the ground-station CLI.

- UDP (the PX4 / MAVSDK spelling): ``udpin://HOST:PORT``, ``udpout://HOST:PORT``, ``udp://HOST:PORT``;
- TCP: ``tcpin://HOST:PORT`` listens (ArduPilot SITL's port 5760 convention; port 0 = chosen by the
  OS), ``tcp://HOST:PORT`` (or MAVSDK 2's ``tcpout://``) connects to a listener;
- serial (:class:`SerialUrl`): ``serial:///dev/ttyUSB0:57600`` (MAVSDK's form), also written
  ``serial:///dev/ttyUSB0?baud=57600``; without a rate 57600 (a SiK radio's default).

Hosts are IP literals or ``localhost`` only: no name resolution, so a loopback check cannot be
fooled by a resolver, and every link stays on loopback unless the caller allows remote hosts. A
serial device is not a network address: the loopback rule does not apply to it (the operator names
the device), but it does not count as loopback either (a radio's other end is whoever is in range).
"""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass
from typing import Literal

Scheme = Literal["udpin", "udpout", "udp", "tcpin", "tcp", "tcpout"]
SCHEMES: tuple[str, ...] = ("udpin", "udpout", "udp", "tcpin", "tcp", "tcpout")
# Schemes that name the peer to reach (so port 0 makes no sense); the others bind.
_CONNECTING_SCHEMES = ("udpout", "udp", "tcp", "tcpout")
SERIAL_DEFAULT_BAUD = 57600  # SiK telemetry radios and ArduPilot's SERIALn_BAUD 57
SERIAL_BAUD_RANGE = (50, 4_000_000)

_URL_RE = re.compile(r"^(?P<scheme>[a-z]+)://(?:\[(?P<v6>[^\]]+)\]|(?P<host>[^:/\[\]]+)):(?P<port>\d{1,5})$")
# serial://PATH[:BAUD] (MAVSDK) or serial://PATH?baud=BAUD; PATH is absolute, so three slashes.
_SERIAL_RE = re.compile(r"^serial://(?P<path>/[^?:\s]+)(?::(?P<baud>\d+)|\?baud=(?P<qbaud>\d+))?$")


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
        if self.scheme in _CONNECTING_SCHEMES and self.port == 0:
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


@dataclass(frozen=True, kw_only=True)
class SerialUrl:
    """A serial device (a telemetry radio, a USB link): ``serial:///dev/ttyUSB0:57600``."""

    path: str
    baud: int = SERIAL_DEFAULT_BAUD
    scheme: Literal["serial"] = "serial"

    def __post_init__(self) -> None:
        if not self.path.startswith("/") or any(c.isspace() for c in self.path) or "?" in self.path:
            raise LinkUrlError(f"a serial device is an absolute path, got {self.path!r}")
        lo, hi = SERIAL_BAUD_RANGE
        if not lo <= self.baud <= hi:
            raise LinkUrlError(f"baud rate must be in {lo}..{hi}, got {self.baud}")

    @property
    def is_loopback(self) -> bool:
        return False  # not a network address, and its other end is not this machine

    def __str__(self) -> str:
        return f"serial://{self.path}:{self.baud}"


AnyLinkUrl = LinkUrl | SerialUrl


def _parse_serial(text: str) -> SerialUrl:
    m = _SERIAL_RE.match(text)
    if m is None:
        raise LinkUrlError(f"expected serial:///dev/DEVICE[:BAUD] or serial:///dev/DEVICE?baud=BAUD, got {text!r}")
    baud = m["baud"] or m["qbaud"]
    return SerialUrl(path=m["path"], baud=int(baud) if baud else SERIAL_DEFAULT_BAUD)


def parse_link_url(
    text: str, *, schemes: tuple[str, ...] = ("udpin", "udpout"), allow_remote: bool = False
) -> AnyLinkUrl:
    """Parse ``scheme://HOST:PORT`` (or a ``serial://`` device); refuse other schemes and
    (unless allowed) remote hosts."""
    text = text.strip()
    if text.startswith("serial:"):
        if "serial" not in schemes:
            raise LinkUrlError(f"scheme 'serial' not allowed here (expected {', '.join(schemes)}), got {text!r}")
        return _parse_serial(text)
    m = _URL_RE.match(text)
    if m is None:
        raise LinkUrlError(f"expected {'|'.join(schemes)}://HOST:PORT, got {text!r}")
    scheme = m["scheme"]
    if scheme not in schemes:
        raise LinkUrlError(f"scheme {scheme!r} not allowed here (expected {', '.join(schemes)}), got {text!r}")
    url = LinkUrl(scheme=scheme, host=m["v6"] or m["host"], port=int(m["port"]))  # type: ignore[arg-type]
    if not allow_remote and not url.is_loopback:
        raise LinkUrlError(f"{url}: {url.host} is not a loopback address (use --allow-remote to permit it)")
    return url
