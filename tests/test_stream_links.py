"""Stream links without processes: link URLs, the stream parser, and the write backpressure of
autopilot/service/stream_links.py on a fake transport (the real processes: test_sitl_links.py)."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.service.config import ServiceConfig
from autopilot.service.mavlink_peer import MavlinkPeer
from autopilot.service.stream_links import TCP_LIMITS, StreamConnection, StreamEndpoint, serial_limits
from mission.link_url import LinkUrlError, SerialUrl, parse_link_url
from mission.mavlink_stream import COMPACT_AFTER_BYTES, parse_stream
from mission.mavlink_udp import new_parser

ALL = ("udpin", "udpout", "tcpin", "tcp", "tcpout", "serial")


def frames(n: int) -> list[bytes]:
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    out = []
    for i in range(n):
        out.append(mavlink.MAVLink_param_request_read_message(1, 1, b"", i).pack(mav))
        mav.seq = (mav.seq + 1) % 256
    return out


def test_link_urls():
    assert str(parse_link_url("tcpin://127.0.0.1:0", schemes=ALL)) == "tcpin://127.0.0.1:0"
    assert parse_link_url("serial:///dev/ttyUSB0?baud=115200", schemes=ALL) == SerialUrl(path="/dev/ttyUSB0", baud=115200)
    assert parse_link_url("serial:///dev/ttyUSB0:921600", schemes=ALL).baud == 921600
    assert str(parse_link_url("serial:///dev/ttyACM0", schemes=ALL)) == "serial:///dev/ttyACM0:57600"
    for bad in ("tcp://127.0.0.1:0", "serial://dev/ttyUSB0", "serial:///dev/x:0", "tcpin://192.0.2.1:5760"):
        with pytest.raises(LinkUrlError):
            parse_link_url(bad, schemes=ALL)
    with pytest.raises(LinkUrlError):
        parse_link_url("serial:///dev/ttyUSB0", schemes=("udpin", "udpout"))
    # A serial device needs no --allow-remote (not a network), but is not loopback (signing warns).
    url = parse_link_url("serial:///dev/ttyUSB0", schemes=ALL)
    assert not url.is_loopback
    config = ServiceConfig(sim=parse_link_url("udp://127.0.0.1:9", schemes=("udp",)), gcs=(url,), state_dir=".")
    assert config.gcs == (url,)


def test_parse_stream_split_merged_garbage_and_compaction():
    data = b"".join(frames(50))
    parser = new_parser()
    got = []
    for i in range(len(data)):  # one byte at a time
        messages, errors = parse_stream(parser, data[i:i + 1])
        assert not errors
        got += messages
    assert [m.param_index for m in got] == list(range(50))
    assert len(parser.buf) < COMPACT_AFTER_BYTES + 300  # compacted: no growth with the stream
    # Merged, bounded: 32 now, the rest waits in the parser.
    messages, errors = parse_stream(parser, data, max_frames=32)
    assert len(messages) == 32 and parser.buf_len() > 0
    messages, _ = parse_stream(parser)
    assert len(messages) == 18 and parser.buf_len() == 0
    # max_frames=0 keeps the bytes for later; garbage is one error and skipped.
    parse_stream(parser, b"\x00garbage\x01" + data[:40], max_frames=0)
    messages, errors = parse_stream(parser)
    assert len(errors) == 1 and len(messages) == 40 // len(frames(1)[0])


def test_stream_peer_keeps_partial_frames_a_datagram_peer_drops_them():
    frame = frames(1)[0]
    stream = MavlinkPeer(link_name="tcpin", address=("127.0.0.1", 1), sysid=1, stream=True)
    datagram = MavlinkPeer(link_name="udpin", address=("127.0.0.1", 2), sysid=1)
    assert not stream.parse(frame[:7]).errors and stream.pending_bytes == 7
    assert len(stream.parse(frame[7:]).messages) == 1 and stream.pending_bytes == 0
    assert datagram.parse(frame[:7]).errors and not datagram.parse(frame[7:]).messages


class FakeTransport:
    def __init__(self) -> None:
        self.buffered = 0
        self.closed = False
        self.paused = False

    def get_extra_info(self, name, default=None):
        return ("127.0.0.1", 4242) if name == "peername" else default

    def write(self, data: bytes) -> None:
        self.buffered += len(data)  # a reader that never reads

    def get_write_buffer_size(self) -> int:
        return self.buffered

    def is_closing(self) -> bool:
        return self.closed

    def close(self) -> None:
        self.closed = True

    abort = close

    def pause_reading(self) -> None:
        self.paused = True

    def resume_reading(self) -> None:
        self.paused = False


def test_slow_reader_loses_telemetry_then_replies_then_the_connection():
    clock = [0.0]
    endpoint = StreamEndpoint("tcpin://test", TCP_LIMITS, on_open=lambda c: True, on_data=lambda c, d: None,
                              on_closed=lambda c: None, clock_s=lambda: clock[0])
    conn = StreamConnection(endpoint)
    transport = FakeTransport()
    conn.connection_made(transport)
    addr = ("127.0.0.1", 4242)
    frame = b"x" * 100
    while endpoint.send(frame, addr, droppable=True):
        pass
    assert TCP_LIMITS.telemetry_buffer_max_bytes < transport.buffered <= TCP_LIMITS.telemetry_buffer_max_bytes + 100
    while endpoint.send(frame, addr):  # replies still go, up to the hard limit
        pass
    assert TCP_LIMITS.write_buffer_max_bytes < transport.buffered <= TCP_LIMITS.write_buffer_max_bytes + 100
    assert not transport.closed
    clock[0] = TCP_LIMITS.stalled_close_s + 0.1
    assert not endpoint.send(frame, addr) and transport.closed
    # Reading pauses while too much waits to be parsed, resumes at half.
    conn2 = StreamConnection(endpoint)
    t2 = FakeTransport()
    conn2.connection_made(t2)
    conn2.throttle(TCP_LIMITS.rx_pending_max_bytes + 1)
    assert t2.paused
    conn2.throttle(TCP_LIMITS.rx_pending_max_bytes // 2)
    assert not t2.paused


def test_serial_limits_are_a_second_of_line_time():
    limits = serial_limits(57600)
    assert limits.write_buffer_max_bytes == 5760 and limits.telemetry_buffer_max_bytes == 2880
    assert limits.stalled_close_s is None
