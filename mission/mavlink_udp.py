"""A small blocking MAVLink 2 UDP link for ground-station tools (``lauv-mission``, benchmarks).

URL forms (the PX4 / MAVSDK spelling, as ``lauv-autopilot --gcs`` takes them):

- ``udpout://HOST:PORT``: send to a vehicle listening at HOST:PORT (e.g. the autopilot's udpin
  port) from an OS-chosen local port; replies come back to that port;
- ``udpin://HOST:PORT``: bind HOST:PORT (port 0 = chosen by the OS, see ``local_url``) and talk
  to whoever sends MAVLink to it (the latest sender of a well-formed packet), e.g. an autopilot
  with ``--gcs udpout://127.0.0.1:PORT``.

Only loopback hosts are accepted unless ``allow_remote``: a ground-station tool should not
reach onto a network by accident. Hosts are IP literals or ``localhost``; no name resolution.

One pymavlink dialect parser per link (MAVLink parsing is stateful); each datagram is parsed as
a unit by :func:`mission.hil_codec.parse_datagram`, the parser the autopilot and the simulator use
(state reset before and after), so a truncated packet cannot swallow the next datagram.
Packing advances our sequence number (``msg.pack`` alone does not). Time comes from an injected
clock so that the callers' timeouts are testable.

Signing: with a :class:`mission.signing.SigningState` (``signing=``) every frame we send is signed
and the peer's frames are checked (the state counts what it refuses); without one, or with a
state that has no key, nothing is signed and signed frames are accepted unchecked.
"""

from __future__ import annotations

import logging
import select
import socket
import time
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

from mission.hil_codec import new_parser, parse_datagram  # the one datagram parser (the autopilot's too)
from mission.link_url import LinkUrl, LinkUrlError, is_loopback_host, parse_link_url
from mission.signing import SigningState

log = logging.getLogger(__name__)

MAX_DATAGRAM = 65535


def packer_and_parser(sysid: int, compid: int, signing: SigningState | None) -> tuple[mavlink.MAVLink, mavlink.MAVLink]:
    """Our packer (its ids and sequence) and the peer's parser, both on ``signing`` if given:
    what every ground-station link (UDP, TCP, serial) holds."""
    packer = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    parser = new_parser()
    if signing is not None:
        signing.attach(packer)
        signing.attach(parser)
    return packer, parser


class MavlinkUdpLink:
    """One UDP socket speaking MAVLink 2 as (``sysid``, ``compid``); blocking with timeouts."""

    def __init__(self, url: LinkUrl, *, sysid: int, compid: int, clock: Callable[[], float] = time.monotonic,
                 signing: SigningState | None = None) -> None:
        self.url = url
        self.clock = clock
        family = socket.AF_INET6 if url.is_ipv6 else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            if url.scheme == "udpin":
                self._sock.bind((url.ip, url.port))
                self.peer: tuple | None = None
            else:
                if url.is_loopback:
                    bind_host = "::1" if url.is_ipv6 else "127.0.0.1"
                else:
                    bind_host = "::" if url.is_ipv6 else "0.0.0.0"
                self._sock.bind((bind_host, 0))
                self.peer = (url.ip, url.port)
        except OSError:
            self._sock.close()
            raise
        self._sock.setblocking(False)
        self._packer, self._parser = packer_and_parser(sysid, compid, signing)
        self.signing = signing
        self.rx_errors = 0
        self.tx_packets = 0

    # --- addresses -------------------------------------------------------------------------------
    @property
    def local_address(self) -> tuple[str, int]:
        name = self._sock.getsockname()
        return name[0], int(name[1])

    @property
    def local_url(self) -> str:
        host, port = self.local_address
        host = f"[{host}]" if ":" in host else host
        return f"{self.url.scheme}://{host}:{port}"

    # --- I/O ---------------------------------------------------------------------------------------
    def send(self, msg: mavlink.MAVLink_message) -> bool:
        """Pack and send to the peer; False if there is no peer yet (udpin before anyone spoke)."""
        if self.peer is None:
            return False
        data = msg.pack(self._packer)
        self._packer.seq = (self._packer.seq + 1) % 256
        if not self.send_raw(data):
            return False
        self.tx_packets += 1
        return True

    def send_raw(self, data: bytes) -> bool:
        """Send bytes as they are (a test's malformed or replayed frames); False without a peer."""
        if self.peer is None:
            return False
        try:
            self._sock.sendto(data, self.peer)
        except OSError as exc:
            log.debug("send to %s failed: %s", self.peer, exc)
            return False
        return True

    @property
    def packer(self) -> mavlink.MAVLink:
        """The MAVLink instance our frames are packed with (its ids, sequence and signing)."""
        return self._packer

    @property
    def socket(self) -> socket.socket:
        return self._sock

    def receive(self, timeout_s: float) -> list[mavlink.MAVLink_message]:
        """Messages of every datagram that arrives within ``timeout_s`` (at least one wait)."""
        try:
            ready, _, _ = select.select([self._sock], [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            return []
        if not ready:
            return []
        out: list[mavlink.MAVLink_message] = []
        while True:
            try:
                data, addr = self._sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # ConnectionRefused from an earlier send: nobody listening
                log.debug("receive: %s", exc)
                break
            parsed = parse_datagram(self._parser, data)
            messages = parsed.messages
            self.rx_errors += len(parsed.errors)
            if messages and self.url.scheme == "udpin":
                self.peer = addr  # talk to whoever talks to us (the latest well-formed sender)
            out.extend(messages)
        return out

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> MavlinkUdpLink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
