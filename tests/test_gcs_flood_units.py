"""Issue 11 in memory: the watchdogs credit the loop's own stalls, and one datagram's work is
bounded by ``parse_datagram(max_frames=...)``."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.service.failsafe import LinkEvent, LinkState, Watchdog
from sim_vehicle import hil_codec


def test_watchdog_does_not_count_own_stall_as_silence():
    w = Watchdog(1.0, start_s=0.0, lost_when_never_heard=True)
    assert w.heard(10.0) is None
    # The loop was blocked 10.2 .. 13.2: a datagram queued meanwhile was not late.
    w.excuse(3.0, 13.2)
    assert w.poll(13.2) is None and w.silent_for_s(13.2) == pytest.approx(0.2)
    assert w.poll(13.9) is None
    assert w.poll(14.3) is LinkEvent.LOST  # real silence after the stall still counts
    # A stall credit never exceeds the time since the last arrival, and an arrival clears it.
    assert w.heard(20.0) is LinkEvent.RESTORED
    w.excuse(50.0, 20.5)
    assert w.silent_for_s(20.5) == 0.0
    assert w.poll(21.6) is LinkEvent.LOST and w.state is LinkState.LOST


def test_parse_datagram_bounded_frames():
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    frame = mavlink.MAVLink_param_request_list_message(1, 1).pack(mav)
    parser = hil_codec.new_parser()
    parsed = hil_codec.parse_datagram(parser, frame * 4000, max_frames=32)
    assert len(parsed.messages) == 32 and parsed.errors == []
    assert parsed.unparsed_bytes == len(frame) * (4000 - 32)
    # Unbounded, and a truncated end is still an error (not "unparsed").
    parsed = hil_codec.parse_datagram(parser, frame * 3 + frame[:5])
    assert len(parsed.messages) == 3 and parsed.unparsed_bytes == 0 and "truncated" in parsed.errors[0]
    # The parser is reset: the next datagram parses from its start.
    assert len(hil_codec.parse_datagram(parser, frame).messages) == 1
