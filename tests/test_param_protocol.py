"""The ground station's parameter protocol (mission.param_protocol) against the autopilot's own
parameter server (autopilot.service.params: ParamProtocol + the paced ParamListTransfer), in memory.

Every message is packed by its sender's MAVLink instance and parsed by the receiver's, through the
seeded lossy, duplicating, reordering links of test_mission_protocol, on a simulated clock.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from test_mission_protocol import LossyLink

from autopilot.service.params import ParamKind, ParamListTransfer, ParamProtocol, ParamSpec, ParamTable
from mission.hil_codec import new_parser, parse_datagram
from mission.param_files import ParamValue
from mission.param_protocol import (
    ParamListFetch,
    ParamRead,
    ParamTimeouts,
    ParamWrite,
    to_float32,
    wire_value,
)

M = mavlink
N_PARAMS = 60
VALUES_PER_TICK = 5  # as the autopilot's PARAM_VALUES_PER_PEER_PER_TICK
TICK_S = 0.01


def specs() -> list[ParamSpec]:
    out = []
    for i in range(N_PARAMS):
        kind = ParamKind.INT32 if i % 3 == 0 else ParamKind.REAL32
        default = float(i) if kind is ParamKind.INT32 else i + 0.1
        out.append(ParamSpec(name=f"P_{i:02d}", kind=kind, default=default, min_value=-1000, max_value=1000))
    return out


class MemVehicle:
    """The autopilot's parameter server, as the service wires it: replies, broadcasts, paced lists."""

    def __init__(self) -> None:
        self.table = ParamTable(specs())
        self.protocol = ParamProtocol(self.table, None)
        self.transfer = ParamListTransfer(self.table.count)
        self.mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser = new_parser()
        self.texts: list[str] = []
        self.next_heartbeat_s = 0.0
        self.heartbeats = True

    def receive(self, data: bytes) -> list[bytes]:
        out = []
        for msg in parse_datagram(self.parser, data)[0]:
            replies = self.protocol.handle(msg)
            if replies.list_requested:
                self.transfer.request()
            out += [m.pack(self.mav) for m in replies.to_sender + replies.broadcast]
            for severity, text in replies.texts:
                self.texts.append(text)
                out.append(M.MAVLink_statustext_message(severity, text.encode()[:50]).pack(self.mav))
        return out

    def tick(self, now_s: float) -> list[bytes]:
        out = [self.protocol.param_value(i).pack(self.mav) for i in self.transfer.take(VALUES_PER_TICK)]
        if self.heartbeats and now_s >= self.next_heartbeat_s:
            self.next_heartbeat_s = now_s + 1.0
            heartbeat = M.MAVLink_heartbeat_message(M.MAV_TYPE_SUBMARINE, 3, 0, 0, M.MAV_STATE_STANDBY, 3)
            out.append(heartbeat.pack(self.mav))
        return out


class Pair:
    """A machine and a MemVehicle over two LossyLinks; ``run`` steps the simulated clock."""

    def __init__(self, vehicle: MemVehicle | None = None, *, up: LossyLink | None = None,
                 down: LossyLink | None = None) -> None:
        self.vehicle = vehicle or MemVehicle()
        self.up = up or LossyLink()
        self.down = down or LossyLink()
        self.gcs = M.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = new_parser()
        self.now_s = 0.0
        self.sent: list[M.MAVLink_message] = []

    def _send(self, messages) -> None:
        for m in messages:
            self.sent.append(m)
            self.up.send(m.pack(self.gcs), self.now_s)

    def run(self, machine, *, max_s: float = 300.0) -> float:
        start_s = self.now_s
        self._send(machine.start(now_s=self.now_s))
        while not machine.done:
            assert self.now_s - start_s < max_s, "machine never finished"
            self.now_s = round(self.now_s + TICK_S, 6)
            for data in self.up.due(self.now_s):
                for reply in self.vehicle.receive(data):
                    self.down.send(reply, self.now_s)
            for data in self.vehicle.tick(self.now_s):
                self.down.send(data, self.now_s)
            for data in self.down.due(self.now_s):
                for msg in parse_datagram(self.parser, data)[0]:
                    self._send(machine.receive(msg, now_s=self.now_s))
            self._send(machine.poll(now_s=self.now_s))
        return self.now_s - start_s


def vehicle_values(vehicle: MemVehicle) -> list[tuple[str, float, int]]:
    return [(s.name, vehicle.table[s.name], int(s.kind)) for s in vehicle.table.specs]


def got(result) -> list[tuple[str, float, int]]:
    return [(p.name, p.value, p.param_type) for p in result.params]


def from_vehicle(msg: M.MAVLink_message, sysid: int = 1, compid: int = 1) -> M.MAVLink_message:
    (parsed,) = parse_datagram(new_parser(), msg.pack(M.MAVLink(None, srcSystem=sysid, srcComponent=compid))).messages
    return parsed


def param_value(name: str, value: float, *, index: int = 0, count: int = 3, sysid: int = 1, compid: int = 1,
                param_type: int = M.MAV_PARAM_TYPE_REAL32) -> M.MAVLink_message:
    return from_vehicle(M.MAVLink_param_value_message(name.encode(), value, param_type, count, index), sysid, compid)


# --- the list ----------------------------------------------------------------------------------------
def test_clean_list_is_one_request_and_every_value_in_index_order():
    pair = Pair()
    fetch = ParamListFetch(target_system=1)
    elapsed = pair.run(fetch)
    r = fetch.result
    assert r.ok and r.count == N_PARAMS and r.requests == 1 and r.reads == 0
    assert got(r) == vehicle_values(pair.vehicle) and [p.index for p in r.params] == list(range(N_PARAMS))
    assert elapsed < 0.3


def test_a_lost_value_in_the_middle_is_read_by_index_when_the_stream_ends():
    class Dropping(LossyLink):
        def send(self, data, now_s):
            msgs = parse_datagram(new_parser(), data)[0]
            if msgs and msgs[0].get_type() == "PARAM_VALUE" and msgs[0].param_index in (7, 31) and not self.dropped:
                self.dropped = msgs[0].param_index == 31 or self.dropped
                return
            super().send(data, now_s)

    down = Dropping()
    down.dropped = False
    pair = Pair(down=down)
    fetch = ParamListFetch(target_system=1)
    elapsed = pair.run(fetch)
    r = fetch.result
    assert r.ok and got(r) == vehicle_values(pair.vehicle)
    reads = [m.param_index for m in pair.sent if m.get_type() == "PARAM_REQUEST_READ"]
    assert reads == [7, 31] and r.requests == 1
    assert elapsed < fetch.timeouts.gap_s  # no waiting for silence: the last index said the stream ended


def test_a_lost_last_value_is_read_after_the_gap():
    class DropLast(LossyLink):
        def send(self, data, now_s):
            msgs = parse_datagram(new_parser(), data)[0]
            if msgs and msgs[0].get_type() == "PARAM_VALUE" and msgs[0].param_index == N_PARAMS - 1 and not self.done:
                self.done = True
                return
            super().send(data, now_s)

    down = DropLast()
    down.done = False
    pair = Pair(down=down)
    fetch = ParamListFetch(target_system=1, timeouts=ParamTimeouts(gap_s=0.4))
    elapsed = pair.run(fetch)
    assert fetch.result.ok and fetch.result.reads == 1
    assert 0.4 <= elapsed < 0.7


@pytest.mark.parametrize("loss", [0.1, 0.3])
def test_lossy_links_complete_exactly_or_fail_cleanly_within_bounds(loss):
    outcomes = []
    for seed in range(25):
        rng = np.random.default_rng(seed)
        pair = Pair(up=LossyLink(rng, loss=loss, duplicate=0.05, delay_s=(0.002, 0.03)),
                    down=LossyLink(rng, loss=loss, duplicate=0.05, delay_s=(0.002, 0.03)))
        timeouts = ParamTimeouts(list_max_s=60.0)
        fetch = ParamListFetch(target_system=1, timeouts=timeouts)
        elapsed = pair.run(fetch)
        r = fetch.result
        assert elapsed <= timeouts.list_max_s + TICK_S
        if r.ok:
            assert got(r) == vehicle_values(pair.vehicle)  # exact, in index order, each once
        else:
            assert r.missing and r.detail  # says what is missing and why
            assert {p.index for p in r.params}.isdisjoint(r.missing)
        assert r.requests <= timeouts.list_retries + 1
        outcomes.append(r.ok)
    assert sum(outcomes) >= (25 if loss <= 0.1 else 22), outcomes


def test_no_answer_gives_up_after_the_list_retries():
    pair = Pair(down=LossyLink(loss=1.0))
    timeouts = ParamTimeouts(list_timeout_s=1.0, list_retries=2)
    fetch = ParamListFetch(target_system=1, timeouts=timeouts)
    elapsed = pair.run(fetch)
    r = fetch.result
    assert not r.ok and r.count is None and r.requests == 3 and "no PARAM_VALUE after 3" in r.detail
    assert 3.0 <= elapsed < 3.1


def test_a_vehicle_that_stops_answering_reads_ends_with_the_missing_indices():
    class Cut(LossyLink):  # the list gets through up to index 40, then nothing at all
        def send(self, data, now_s):
            msgs = parse_datagram(new_parser(), data)[0]
            if msgs and msgs[0].get_type() == "PARAM_VALUE" and msgs[0].param_index > 40:
                return
            super().send(data, now_s)

    pair = Pair(down=Cut())
    timeouts = ParamTimeouts(gap_s=0.5, read_timeout_s=0.2, read_retries=2, read_batch=10)
    fetch = ParamListFetch(target_system=1, timeouts=timeouts)
    elapsed = pair.run(fetch)
    r = fetch.result
    assert not r.ok and r.missing == tuple(range(41, N_PARAMS)) and len(r.params) == 41
    assert "19 values missing after 3 rounds" in r.detail
    assert elapsed < 0.15 + 0.5 + 0.2 * 3 + 0.05  # the list, the gap, three rounds of 10 reads unanswered
    reads = [m.param_index for m in pair.sent if m.get_type() == "PARAM_REQUEST_READ"]
    assert len(reads) == 30 and set(reads) == set(r.missing)  # the least asked-for first


def test_a_changed_param_count_starts_over_and_other_senders_are_ignored():
    fetch = ParamListFetch(target_system=1, timeouts=ParamTimeouts(list_retries=1))
    fetch.start(now_s=0.0)
    assert fetch.receive(param_value("A", 1.0, index=0, count=2, sysid=2), now_s=0.1) == []  # another vehicle
    fetch.receive(param_value("A", 1.0, index=0, count=2, compid=100), now_s=0.1)  # another component
    fetch.receive(param_value("A", 1.0, index=65535, count=2), now_s=0.1)  # no index: an echo
    assert fetch.count is None
    fetch.receive(param_value("A", 1.0, index=0, count=2), now_s=0.1)
    again = fetch.receive(param_value("A", 1.0, index=0, count=3), now_s=0.2)
    assert [m.get_type() for m in again] == ["PARAM_REQUEST_LIST"] and fetch.count is None and not fetch.received
    for i in range(3):
        fetch.receive(param_value(f"P{i}", float(i), index=i, count=3), now_s=0.3)
    assert fetch.done and fetch.result.ok and [p.name for p in fetch.result.params] == ["P0", "P1", "P2"]
    second = ParamListFetch(target_system=1, timeouts=ParamTimeouts(list_retries=0))
    second.start(now_s=0.0)
    second.receive(param_value("A", 1.0, index=0, count=2), now_s=0.1)
    second.receive(param_value("A", 1.0, index=0, count=5), now_s=0.1)
    assert second.done and not second.result.ok and "param_count changed" in second.result.detail


# --- one parameter -----------------------------------------------------------------------------------
def test_read_by_name_and_an_unknown_name_is_told_from_a_dead_link():
    pair = Pair()
    read = ParamRead("P_04", target_system=1)
    pair.run(read)
    assert read.result.value.value == to_float32(4.1) and read.result.attempts == 1
    unknown = ParamRead("NOPE", target_system=1, timeouts=ParamTimeouts(read_timeout_s=0.5, read_retries=3))
    elapsed = pair.run(unknown)
    assert unknown.result.value is None and unknown.result.heard_vehicle and unknown.result.attempts == 4
    assert 2.0 <= elapsed < 2.1
    dead = Pair(down=LossyLink(loss=1.0))
    read = ParamRead("P_04", target_system=1)
    dead.run(read)
    assert read.result.value is None and not read.result.heard_vehicle


def current(pair: Pair, name: str) -> ParamValue:
    read = ParamRead(name, target_system=1)
    pair.run(read)
    return read.result.value


def test_set_confirmed_by_its_echo_and_a_refusal_reports_the_kept_value():
    pair = Pair()
    write = ParamWrite(current(pair, "P_04"), 12.3, target_system=1)
    pair.run(write)
    r = write.result
    assert r.accepted and r.value == to_float32(12.3) and pair.vehicle.table["P_04"] == to_float32(12.3)
    refused = ParamWrite(current(pair, "P_04"), 5000.0, target_system=1)
    elapsed = pair.run(refused)
    assert refused.result.accepted is False and refused.result.value == to_float32(12.3)
    assert refused.result.attempts == 1 and elapsed >= refused.timeouts.refusal_settle_s
    assert "P_04: 5000 out of range [-1000, 1000]" in pair.vehicle.texts
    sent = [m for m in pair.sent if m.get_type() == "PARAM_SET"]
    assert sent[-1].param_type == M.MAV_PARAM_TYPE_REAL32
    int_set = ParamWrite(current(pair, "P_03"), 7, target_system=1)
    pair.run(int_set)
    assert int_set.result.accepted and pair.sent[-1].param_type == M.MAV_PARAM_TYPE_INT32  # the vehicle's own type


def test_set_is_resent_when_the_echo_is_lost_and_times_out_without_one():
    class DropFirstEcho(LossyLink):
        def send(self, data, now_s):
            msgs = parse_datagram(new_parser(), data)[0]
            if msgs and msgs[0].get_type() == "PARAM_VALUE" and msgs[0].param_id == "P_05" and not self.dropped:
                self.dropped = True
                return
            super().send(data, now_s)

    down = DropFirstEcho()
    down.dropped = True  # let the read through
    pair = Pair(down=down)
    before = current(pair, "P_05")
    down.dropped = False
    write = ParamWrite(before, 9.0, target_system=1, timeouts=ParamTimeouts(set_timeout_s=0.5))
    elapsed = pair.run(write)
    assert write.result.accepted and write.result.attempts == 2 and 0.5 <= elapsed < 0.6
    dead = Pair(down=LossyLink(loss=1.0))
    write = ParamWrite(before, 9.0, target_system=1, timeouts=ParamTimeouts(set_timeout_s=0.5, set_retries=2))
    elapsed = dead.run(write)
    assert write.result.timed_out and write.result.attempts == 3 and 1.5 <= elapsed < 1.6


def test_a_stale_differing_echo_is_not_taken_for_a_refusal():
    now = ParamValue(name="A", value=1.0, param_type=M.MAV_PARAM_TYPE_REAL32, index=0)
    write = ParamWrite(now, 2.0, target_system=1, timeouts=ParamTimeouts(refusal_settle_s=0.3))
    write.start(now_s=0.0)
    write.receive(param_value("A", 1.0), now_s=0.01)  # e.g. a late duplicate of the read before
    assert not write.done and write.poll(now_s=0.2) == []
    write.receive(param_value("A", 2.0), now_s=0.25)
    assert write.result.accepted
    refused = ParamWrite(now, 2.0, target_system=1)
    refused.start(now_s=0.0)
    refused.receive(param_value("A", 1.0), now_s=0.01)
    refused.poll(now_s=0.5)
    assert refused.result.accepted is False and refused.result.value == 1.0


@pytest.mark.parametrize(("value", "param_type", "wire", "problem"), [
    (2.5, M.MAV_PARAM_TYPE_REAL32, 2.5, None),
    (0.1, M.MAV_PARAM_TYPE_REAL32, to_float32(0.1), None),
    (3.0, M.MAV_PARAM_TYPE_INT32, 3.0, None),
    (2.5, M.MAV_PARAM_TYPE_INT32, None, "not an integer"),
    (256.0, M.MAV_PARAM_TYPE_UINT8, None, "outside 0..255"),
    (-1.0, M.MAV_PARAM_TYPE_UINT16, None, "outside"),
    (2.0**31, M.MAV_PARAM_TYPE_INT32, None, "outside"),
    (16777217.0, M.MAV_PARAM_TYPE_INT32, None, "exactly"),
    (math.nan, M.MAV_PARAM_TYPE_REAL32, None, "finite"),
    (1e39, M.MAV_PARAM_TYPE_REAL32, None, "float32"),
])
def test_wire_value(value, param_type, wire, problem):
    got_wire, got_problem = wire_value(value, param_type)
    assert got_wire == wire
    assert (got_problem is None) if problem is None else (problem in got_problem)
    if problem is not None:
        with pytest.raises(ValueError):
            ParamWrite(ParamValue(name="A", value=0.0, param_type=param_type, index=0), value, target_system=1)


def test_timeouts_are_checked():
    with pytest.raises(ValueError):
        ParamTimeouts(gap_s=0)
    with pytest.raises(ValueError):
        ParamTimeouts(read_batch=0)
    with pytest.raises(ValueError):
        ParamTimeouts(set_retries=-1)
