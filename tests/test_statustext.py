"""mission.statustext: whole texts from MAVLink 2 STATUSTEXT chunks (sans-I/O, explicit time).

The chunks are made by the autopilot's own splitter (``autopilot.service.telemetry.statustexts``)
and go through pymavlink's pack/parse, so what is reassembled is what a ground station receives.
"""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.service.telemetry import statustexts
from mission.statustext import CHUNK_LEN, GAP, Statustext, StatustextAssembler

LONG = ("Goal refused: goal (25.00, 33.00) (cell (48, 25)) is not traversable: seafloor 24.0 m deep, "
        "need >= 27.0 m (vehicle depth 25.0 m + clearance 2.0 m)")


def wire(msgs, *, sysid: int = 1, compid: int = 1):
    """The messages as a ground station parses them off the wire."""
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    out = []
    for msg in msgs:
        out += parser.parse_buffer(msg.pack(mav)) or []
    return out


def feed(assembler, msgs, *, now_s: float = 0.0) -> list[Statustext]:
    got = []
    for msg in msgs:
        got += assembler.add_message(msg, now_s=now_s)
    return got


def test_in_order_chunks_give_one_whole_text():
    chunks = wire(statustexts(mavlink.MAV_SEVERITY_WARNING, LONG, 7))
    assert len(chunks) == 3 and all(c.id == 7 for c in chunks)
    a = StatustextAssembler()
    assert feed(a, chunks[:-1]) == []  # nothing until the short last chunk
    [text] = feed(a, chunks[-1:])
    assert text.text == LONG and text.complete and text.severity == mavlink.MAV_SEVERITY_WARNING
    assert (text.sysid, text.compid) == (1, 1) and a.pending == 0


def test_id_zero_is_a_text_of_its_own():
    a = StatustextAssembler()
    [msg] = wire(statustexts(mavlink.MAV_SEVERITY_INFO, "Armed", 3))
    assert msg.id == 0
    assert [t.text for t in a.add_message(msg, now_s=0.0)] == ["Armed"]
    # A MAVLink 1 sender has no id at all: the same.
    assert [t.text for t in a.add(mavlink.MAV_SEVERITY_INFO, b"Disarmed\x00\x00", now_s=0.0)] == ["Disarmed"]


def test_interleaved_ids_and_senders_are_kept_apart():
    first = wire(statustexts(mavlink.MAV_SEVERITY_WARNING, LONG, 1))
    second_text = "Mission refused: " + "x" * 60 + " (item 3)"
    second = wire(statustexts(mavlink.MAV_SEVERITY_ERROR, second_text, 2))
    other_sender = wire(statustexts(mavlink.MAV_SEVERITY_WARNING, LONG[::-1], 1), sysid=2)
    a = StatustextAssembler()
    order = [first[0], second[0], other_sender[0], first[1], other_sender[1], second[1], other_sender[2], first[2]]
    got = feed(a, order)
    assert [(t.sysid, t.text) for t in got] == [(1, second_text), (2, LONG[::-1]), (1, LONG)]
    assert all(t.complete for t in got) and a.pending == 0


def test_a_lost_chunk_is_flushed_after_the_timeout_with_a_gap():
    chunks = wire(statustexts(mavlink.MAV_SEVERITY_WARNING, LONG, 9))
    a = StatustextAssembler(timeout_s=1.0)
    assert feed(a, [chunks[0], chunks[2]], now_s=10.0) == []  # the end came, the middle did not
    assert a.poll(10.9) == []
    [text] = a.poll(11.0)
    assert not text.complete
    assert text.text == LONG[:CHUNK_LEN] + GAP + LONG[2 * CHUNK_LEN:]
    assert a.pending == 0


def test_a_lost_last_chunk_and_an_exact_multiple_of_50_flush_as_they_came():
    exact = "y" * (2 * CHUNK_LEN)  # no shorter last chunk: only the timeout ends it
    chunks = wire(statustexts(mavlink.MAV_SEVERITY_WARNING, exact, 4))
    a = StatustextAssembler(timeout_s=0.5)
    assert feed(a, chunks, now_s=0.0) == []
    # The next message (of any id) after the timeout flushes it.
    got = a.add(mavlink.MAV_SEVERITY_INFO, "Localised", now_s=0.6)
    assert [(t.text, t.complete) for t in got] == [(exact, False), ("Localised", True)]


def test_a_nul_ends_a_text_and_a_repeated_chunk_changes_nothing():
    a = StatustextAssembler()
    head = "z" * CHUNK_LEN
    assert a.add(4, head, text_id=5, chunk_seq=0, now_s=0.0) == []
    assert a.add(4, "q" * CHUNK_LEN, text_id=5, chunk_seq=0, now_s=0.0) == []  # duplicate seq 0: first wins
    [text] = a.add(4, b"end\x00garbage", text_id=5, chunk_seq=1, now_s=0.0)
    assert text.text == head + "end" and text.complete


def test_flush_and_bad_timeout():
    a = StatustextAssembler()
    a.add(4, "w" * CHUNK_LEN, text_id=8, chunk_seq=0, now_s=0.0)
    [text] = a.flush()
    assert text.text == "w" * CHUNK_LEN and not text.complete and a.pending == 0
    with pytest.raises(ValueError, match="timeout_s"):
        StatustextAssembler(timeout_s=0)
