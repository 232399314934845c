"""Issue 11 in memory: the watchdogs credit the loop's own stalls, one datagram's work is
bounded by ``parse_datagram(max_frames=...)`` and the peer's frame budget, queued requests are
served round-robin with a budget per event-loop iteration, and GUIDED goals are planned at most
once per GoalPacing interval, the latest winning."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.service.failsafe import LinkEvent, LinkState, Watchdog
from mission import hil_codec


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


# --- bounded work per loop iteration (issue 11, "bounded work") ----------------------------------


class _FakeEndpoint:
    """A GCS link's endpoint without a socket: records what the service sends, to whom."""

    def __init__(self) -> None:
        self.sent: list[tuple[bytes, tuple]] = []

    def send(self, data: bytes, addr: tuple, *, droppable: bool = False) -> bool:
        self.sent.append((data, addr))
        return True

    def disconnect(self, addr: tuple) -> None:
        pass

    def close(self) -> None:
        pass


def _service_with_link(tmp_path, clock):
    from autopilot.service.config import ServiceConfig
    from autopilot.service.links import parse_link_url
    from autopilot.service.service import AutopilotService, GcsLink
    from mission.maps import load_map

    config = ServiceConfig(sim=parse_link_url("udp://127.0.0.1:9", schemes=("udp",)), gcs=(), state_dir=tmp_path,
                           tlog_path=tmp_path / "run.tlog", seed=1)
    service = AutopilotService(config, load_map("toy"), monotonic_s=lambda: clock["t"], unix_s=lambda: clock["t"],
                               on_ready=lambda line: None)
    link = GcsLink(parse_link_url("udpin://127.0.0.1:14551", schemes=("udpin",)), _FakeEndpoint())
    service._links.append(link)
    return service, link


def _param_values_to(link, addr) -> list[int]:
    parser = hil_codec.new_parser()
    return [m.param_index for data, to in link.endpoint.sent if to == addr
            for m in hil_codec.parse_datagram(parser, data).messages
            if m.get_msgId() == mavlink.MAVLINK_MSG_ID_PARAM_VALUE]


def test_requests_are_served_round_robin_per_loop_iteration(tmp_path):
    import asyncio

    from autopilot.service import service as service_module

    clock = {"t": 100.0}  # frozen: the frame budgets do not refill during the test
    service, link = _service_with_link(tmp_path, clock)
    flooder, other = ("127.0.0.1", 40001), ("127.0.0.1", 40002)
    mav = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)
    read = mavlink.MAVLink_param_request_read_message(1, 1, b"", 0).pack(mav)
    per_pass = service_module.REQUESTS_PER_PEER_PER_PASS

    async def scenario() -> None:
        # Six datagrams of 32 frames: 192 requests queued (the frame budget's burst is 200).
        for _ in range(6):
            service._on_gcs_datagram(link, read * 32, flooder)
        peer = link.peers[flooder]
        assert len(peer.inbox) == 192 and _param_values_to(link, flooder) == []  # queued, not handled
        # Its budget has 8 tokens left: the next datagram is parsed no further than 8 frames.
        service._on_gcs_datagram(link, read * 32, flooder)
        assert len(peer.inbox) == 200 and peer.frame_budget.available() < 1
        service._on_gcs_datagram(link, read * 32, flooder)  # over budget: not even parsed
        assert len(peer.inbox) == 200 and peer.dropped_frames >= 1
        service._on_gcs_datagram(link, mavlink.MAVLink_param_request_read_message(1, 1, b"", 1).pack(mav), other)
        await asyncio.sleep(0)  # one loop iteration: one pass
        # The other station was served in the first pass, behind at most one share of the flood.
        assert _param_values_to(link, other) == [1]
        assert len(_param_values_to(link, flooder)) == per_pass and len(peer.inbox) == 200 - per_pass
        passes = 1
        while peer.inbox:
            await asyncio.sleep(0)
            passes += 1
        assert passes == 200 // per_pass  # every pass served the flooder's share, no more
        assert len(_param_values_to(link, flooder)) == 200

    asyncio.run(scenario())
    service.close()


def test_budget_per_pass_bounds_the_work_of_many_stations(tmp_path):
    import asyncio

    from autopilot.service import service as service_module

    clock = {"t": 100.0}
    service, link = _service_with_link(tmp_path, clock)
    mav = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)
    read = mavlink.MAVLink_param_request_read_message(1, 1, b"", 0).pack(mav)
    addrs = [("127.0.0.1", 41000 + i) for i in range(8)]

    async def scenario() -> None:
        for addr in addrs:
            service._on_gcs_datagram(link, read * 32, addr)
        await asyncio.sleep(0)
        handled = [len(_param_values_to(link, a)) for a in addrs]
        assert sum(handled) == service_module.REQUESTS_PER_PASS
        assert max(handled) <= service_module.REQUESTS_PER_PEER_PER_PASS
        for _ in range(8 * 32 // service_module.REQUESTS_PER_PASS):
            await asyncio.sleep(0)
        assert [len(_param_values_to(link, a)) for a in addrs] == [32] * 8

    asyncio.run(scenario())
    service.close()


def test_guided_goals_are_coalesced_latest_wins(monkeypatch):
    from autopilot.service.commander import Mode
    from autopilot.service.navigator import GoalPacing, GoalRefused

    from test_autopilot_navigator import Loop

    loop = Loop(seed=4)
    loop.run_s(20.2)
    nav = loop.nav
    pacing = GoalPacing()
    loop.armed, loop.mode = True, Mode.GUIDED
    first = nav.request_goal(60.0, 25.0, None, wall_time_s=0.0)
    assert first is not None and nav.goal_plans == 1  # nothing planned lately: at once
    # Distinct goals within the interval: none planned, the latest kept.
    for i in range(50):
        assert nav.request_goal(40.0 + 0.1 * i, 30.0, None, wall_time_s=0.001 * (i + 1)) is None
    assert nav.goal_plans == 1 and nav.goal is first
    assert (nav.pending_goal.east_m, nav.pending_goal.north_m) == pytest.approx((44.9, 30.0))
    assert not nav.plan_pending_goal(wall_time_s=pacing.min_interval_s / 2)
    assert nav.plan_pending_goal(wall_time_s=pacing.min_interval_s)
    assert nav.goal_plans == 2 and (nav.goal.east_m, nav.goal.north_m) == pytest.approx((44.9, 30.0))
    assert nav.pending_goal is None and not nav.plan_pending_goal(wall_time_s=10.0)
    # Cheap checks answer at once, paced or not; the current goal again drops a pending one.
    with pytest.raises(GoalRefused, match="depth"):
        nav.request_goal(50.0, 30.0, 500.0, wall_time_s=0.25)
    assert nav.request_goal(60.0, 25.0, None, wall_time_s=0.25) is None and nav.pending_goal is not None
    assert nav.request_goal(44.9, 30.0, None, wall_time_s=0.26) is nav.goal and nav.pending_goal is None
    # The planner's own checks of the goal's cell answer at once too, paced or not.
    with pytest.raises(GoalRefused, match="off the map"):
        nav.request_goal(500.0, 30.0, None, wall_time_s=0.27)
    assert nav.pending_goal is None
    # A pending goal the planner refuses keeps the previous goal and says so (a notice).
    from autopilot.service import navigator as navigator_module

    def unreachable(*args, **kwargs):
        raise navigator_module.PlanningError("goal unreachable")

    nav.drain_notices()
    assert nav.request_goal(50.0, 10.0, None, wall_time_s=0.28) is None
    monkeypatch.setattr(navigator_module, "plan_route", unreachable)
    assert nav.plan_pending_goal(wall_time_s=1.0)
    monkeypatch.undo()
    assert (nav.goal.east_m, nav.goal.north_m) == pytest.approx((44.9, 30.0))
    assert "Goal refused: goal unreachable" in [t for _, t in nav.drain_notices()]
    # A refusal does not hold the next goal back by the whole interval (only by the duty bound).
    assert nav.request_goal(60.0, 25.0, None, wall_time_s=1.05) is not None  # planned at once
    # Leaving GUIDED (clear_goal) forgets a pending goal too.
    assert nav.request_goal(44.9, 30.0, None, wall_time_s=1.21) is None
    nav.clear_goal()
    assert nav.pending_goal is None and not nav.plan_pending_goal(wall_time_s=5.0)


def test_goal_pacing_is_validated():
    from autopilot.service.navigator import GoalPacing

    with pytest.raises(ValueError):
        GoalPacing(min_interval_s=-1.0)
    with pytest.raises(ValueError):
        GoalPacing(max_duty=0.0)


def test_endpoint_drains_several_datagrams_per_wakeup():
    """links.DatagramEndpoint reads up to MAX_DATAGRAMS_PER_WAKEUP per readiness event (asyncio's
    transport read one per loop iteration: a flooded socket overflowed and the kernel dropped an
    honest station's heartbeats), answers through the same socket, and closes cleanly."""
    import asyncio
    import socket

    from autopilot.service import links

    async def scenario() -> None:
        got: list[bytes] = []
        endpoint = await links.open_endpoint("test", "127.0.0.1", 0, lambda data, addr: got.append(data))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer:
            peer.bind(("127.0.0.1", 0))
            for i in range(3 * links.MAX_DATAGRAMS_PER_WAKEUP):
                peer.sendto(bytes([i]), ("127.0.0.1", endpoint.local_port))
            await asyncio.sleep(0.05)
            endpoint._read_ready()  # whatever is left: at most one batch per call
            assert got == [bytes([i]) for i in range(3 * links.MAX_DATAGRAMS_PER_WAKEUP)]
            endpoint.send(b"back", peer.getsockname())
            peer.settimeout(1.0)
            assert peer.recvfrom(16)[0] == b"back"
        endpoint.close()
        endpoint.send(b"after close", ("127.0.0.1", 9))  # a no-op, never raises
        endpoint.close()

    asyncio.run(scenario())
