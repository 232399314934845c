"""One remote MAVLink endpoint: its own parser (stream state) and our packer (sequence numbers).

MAVLink parsing is stateful (partial packets, sequence and signing state per stream), so every
peer on every link gets its own parser and two ground stations never share one. Each datagram is
parsed as a complete unit: a truncated packet at its end is dropped, it cannot swallow the start
of the next datagram (:func:`mission.hil_codec.parse_datagram`, the codec's pure parser).
A peer on a byte stream (``stream=True``: a TCP connection, a serial link) has no datagrams: its
parser keeps the partial frame at the end of a read, and frames past ``max_frames`` wait in it
for the next call (:func:`mission.mavlink_stream.parse_stream`; ``pending_bytes``).

Signing (:mod:`mission.signing`): with a :class:`~mission.signing.SigningState` the parser checks
and the packer signs with it; every peer of the service shares the one state (key, timestamp,
streams), so a frame replayed from another address or link is still a replay. Frames refused by
signing are not comm errors: they are counted in ``refused_frames`` (``refused_last`` for the
latest datagram) and dropped like garbage.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from autopilot.service.links import Address
from mission.mavlink_stream import parse_stream, pending_bytes
from mission.signing import SigningState
from mission import hil_codec

AUTOPILOT_COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1: GCSs only create vehicles from it


class MavlinkPeer:
    """A ground station (or the simulator) at one address on one link."""

    def __init__(self, *, link_name: str, address: Address, sysid: int, compid: int = AUTOPILOT_COMPONENT_ID,
                 signing: SigningState | None = None, secure: bool = False, link_id: int = 0,
                 stream: bool = False) -> None:
        self.link_name = link_name
        self.address = address
        self.stream = stream
        self._parser = hil_codec.new_parser()
        self._packer = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._signing = signing
        self._secure = secure
        if signing is not None:
            signing.attach(self._parser, accept_unsigned=secure)
            signing.attach(self._packer, link_id=link_id)
        self.refused_frames = 0  # refused by signing (unsigned, bad signature, replayed)
        self.refused_last = 0
        self.last_heard_s = -1.0  # wall clock, monotonic; < 0 = never
        self.rx_messages = 0
        self.rx_errors = 0
        self.tx_packets = 0

    def parse(self, datagram: bytes, *, max_frames: int | None = None) -> hil_codec.ParsedDatagram:
        signing = self._signing
        before = signing.counts.refused_total if signing is not None else 0
        if self.stream:  # nothing is dropped: what is not parsed now waits in the parser
            parsed = hil_codec.ParsedDatagram(*parse_stream(self._parser, datagram, max_frames=max_frames))
        else:
            parsed = hil_codec.parse_datagram(self._parser, datagram, max_frames=max_frames)
        self.refused_last = 0
        if signing is not None and signing.active:
            messages = [m for m in parsed.messages
                        if not isinstance(m, mavlink.MAVLink_unknown) or signing.admit_unknown(m, secure=self._secure)]
            refused = signing.counts.refused_total - before
            if refused or len(messages) != len(parsed.messages):
                # pymavlink reports a refused frame as bad data "Invalid signature": not a comm error.
                errors, skip = [], refused - (len(parsed.messages) - len(messages))
                for e in parsed.errors:
                    if skip > 0 and "Invalid signature" in e:
                        skip -= 1
                        continue
                    errors.append(e)
                parsed = parsed._replace(messages=messages, errors=errors)
                self.refused_last = refused
                self.refused_frames += refused
        self.rx_messages += len(parsed.messages)
        self.rx_errors += len(parsed.errors)
        return parsed

    @property
    def pending_bytes(self) -> int:
        """A stream peer's bytes received and not parsed yet (0 for a datagram peer)."""
        return pending_bytes(self._parser) if self.stream else 0

    def pack(self, msg: mavlink.MAVLink_message) -> bytes:
        """Pack with this peer's sequence number (``msg.pack`` does not advance it)."""
        data = msg.pack(self._packer)
        self._packer.seq = (self._packer.seq + 1) % 256
        self.tx_packets += 1
        return data

    def __repr__(self) -> str:
        return f"MavlinkPeer({self.link_name} {self.address[0]}:{self.address[1]})"
