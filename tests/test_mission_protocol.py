"""The mission protocol's two ends in memory (mission.mission_protocol), h11 ConnectionPair style.

:class:`MissionPair` connects a GcsMissionClient and a VehicleMissionServer through two lossy
one-way links (seeded loss, duplication, delay jitter that reorders) on a simulated clock; every
message is packed to bytes by its sender's MAVLink instance and parsed by the receiver's, as on
a real link. No sockets, no sleeping: a 500-item upload under 20 % loss runs in a fraction of a
second.
"""

from __future__ import annotations

import functools
import heapq
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from mission.bathymetry import BathymetryMap
from mission.builtin_maps import TOY_GOAL_EN_M, TOY_START_EN_M, toy_map
from mission.geodesy import Georeference
from mission.hil_codec import new_parser, parse_datagram
from mission.mission_items import (
    FRAME_GLOBAL,
    FRAME_GLOBAL_RELATIVE_ALT,
    FRAME_MISSION,
    ChangeSpeed,
    GeoPosition,
    LocalNedPosition,
    LoiterTime,
    MissionPlan,
    MissionValidator,
    RawItem,
    ReturnToLaunch,
    Surface,
    VehicleLimits,
    Waypoint,
)
from mission.mission_protocol import (
    GcsMissionClient,
    OperationFinished,
    OperationResult,
    Outgoing,
    PlanAccepted,
    Sender,
    Step,
    UploadFailed,
    VehicleMissionServer,
    mission_current_message,
    opaque_id_of,
)

M = mavlink
ORIGIN = (41.15, -8.75)


# --- fixtures ----------------------------------------------------------------------------------------------
def island_map() -> BathymetryMap:
    """60 x 60 m, 1 m cells, 30 m deep, a dry island (NaN) at east 40..50, north 40..50."""
    depth = np.full((61, 61), 30.0)
    depth[40:51, 40:51] = np.nan
    depth[10:15, 50:55] = 5.0  # a shoal
    return BathymetryMap(depth_m=depth, cell_m=1.0, georef=Georeference.local_tangent(*ORIGIN), name="island")


MAP = island_map()


def geo(east_m: float, north_m: float, depth_m: float = 10.0, frame: int = 6) -> GeoPosition:
    lat, lon = MAP.to_geodetic(east_m, north_m)
    return GeoPosition(lat_deg=float(lat), lon_deg=float(lon), depth_m=depth_m, frame=frame)


def waypoint_plan(n: int, *, depth_m: float = 10.0, seed: int = 0) -> MissionPlan:
    rng = np.random.default_rng(seed)
    east = rng.uniform(2, 35, n)
    north = rng.uniform(2, 35, n)
    lat, lon = MAP.to_geodetic(east, north)
    return MissionPlan(items=tuple(
        Waypoint(position=GeoPosition(lat_deg=float(a), lon_deg=float(o), depth_m=depth_m),
                 acceptance_radius_m=float(rng.integers(0, 5)))
        for a, o in zip(lat, lon)))


def mixed_plan() -> MissionPlan:
    return MissionPlan(items=(
        ChangeSpeed(speed_m_s=1.2),
        Waypoint(position=geo(10, 10, 12.5), hold_s=3, acceptance_radius_m=2, yaw_deg=90),
        Waypoint(position=LocalNedPosition(north_m=20.25, east_m=15.5, depth_m=8)),
        LoiterTime(position=geo(20, 30, 5, frame=FRAME_GLOBAL), time_s=30, radius_m=3),
        Waypoint(position=geo(30, 20, 15, frame=FRAME_GLOBAL_RELATIVE_ALT), pass_radius_m=-1.5),
        Surface(position=geo(30, 30, 0)),
        ReturnToLaunch(),
        Surface(),
    ))


def vehicle(plan: MissionPlan = MissionPlan(), *, limits: VehicleLimits = VehicleLimits(), events=None) -> VehicleMissionServer:
    on = events.append if events is not None else None
    return VehicleMissionServer(validator=MissionValidator(bathymetry=MAP, limits=limits), sysid=1, plan=plan,
                                on_plan_accepted=on)


class LossyLink:
    """One direction: each datagram is lost, duplicated and delayed with a seeded generator."""

    def __init__(self, rng: np.random.Generator | None = None, *, loss: float = 0.0, duplicate: float = 0.0,
                 delay_s: tuple[float, float] = (0.001, 0.001)) -> None:
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.loss, self.duplicate, self.delay_s = loss, duplicate, delay_s
        self.queue: list[tuple[float, int, bytes]] = []
        self.counter = 0
        self.sent = 0
        self.dead = False

    def send(self, data: bytes, now_s: float) -> None:
        self.sent += 1
        copies = 2 if self.rng.random() < self.duplicate else 1
        for _ in range(copies):
            if self.dead or self.rng.random() < self.loss:
                continue
            self.counter += 1
            heapq.heappush(self.queue, (now_s + self.rng.uniform(*self.delay_s), self.counter, data))

    def due(self, now_s: float) -> list[bytes]:
        out = []
        while self.queue and self.queue[0][0] <= now_s:
            out.append(heapq.heappop(self.queue)[2])
        return out

    @property
    def next_s(self) -> float | None:
        return self.queue[0][0] if self.queue else None


class MissionPair:
    """A ground station and a vehicle joined by two LossyLinks, on a simulated clock."""

    def __init__(self, vehicle: VehicleMissionServer, gcs: GcsMissionClient | None = None, *,
                 up: LossyLink | None = None, down: LossyLink | None = None) -> None:
        self.vehicle = vehicle
        self.gcs = gcs or GcsMissionClient(target_system=vehicle.sysid)
        self.up = up or LossyLink()
        self.down = down or LossyLink()
        self.gcs_mav = M.MAVLink(None, srcSystem=self.gcs.sysid, srcComponent=self.gcs.compid)
        self.vehicle_mav = M.MAVLink(None, srcSystem=vehicle.sysid, srcComponent=vehicle.compid)
        self.to_vehicle: list[M.MAVLink_message] = []  # as received, in order
        self.to_gcs: list[tuple[float, M.MAVLink_message]] = []
        self.events: list[object] = []
        self.plans_seen: list[MissionPlan] = [vehicle.plan]
        self.now_s = 0.0

    def _pack(self, mav: M.MAVLink, step: Step, link: LossyLink) -> None:
        for out in step.messages:
            data = out.message.pack(mav)
            mav.seq = (mav.seq + 1) % 256
            link.send(data, self.now_s)
        self.events.extend(step.events)

    def _watch_plan(self) -> None:
        if self.vehicle.plan is not self.plans_seen[-1]:
            self.plans_seen.append(self.vehicle.plan)

    def start(self, step: Step) -> None:
        self._pack(self.gcs_mav, step, self.up)

    def run(self, *, limit_s: float = 600.0) -> OperationResult | None:
        """Until the GCS operation is over, the vehicle idle and nothing is in flight."""
        parser_v, parser_g = new_parser(), new_parser()
        while True:
            for data in self.up.due(self.now_s):
                for msg in parse_datagram(parser_v, data)[0]:
                    self.to_vehicle.append(msg)
                    self._pack(self.vehicle_mav, self.vehicle.receive(msg, now_s=self.now_s, peer="gcs"), self.down)
                    self._watch_plan()
            for data in self.down.due(self.now_s):
                for msg in parse_datagram(parser_g, data)[0]:
                    self.to_gcs.append((self.now_s, msg))
                    self._pack(self.gcs_mav, self.gcs.receive(msg, now_s=self.now_s), self.up)
            self._pack(self.vehicle_mav, self.vehicle.poll(now_s=self.now_s), self.down)
            self._watch_plan()
            self._pack(self.gcs_mav, self.gcs.poll(now_s=self.now_s), self.up)
            if not self.gcs.busy and not self.vehicle.busy and not self.up.queue and not self.down.queue:
                return self.gcs.result
            times = [t for t in (self.up.next_s, self.down.next_s, self.gcs.next_deadline_s) if t is not None]
            if self.vehicle.busy:
                times.append(self.vehicle.next_deadline_s)
            if not times:
                return self.gcs.result
            self.now_s = max(self.now_s, min(times))
            assert self.now_s <= limit_s, "the exchange did not end"

    def upload(self, plan: MissionPlan, **kw) -> OperationResult:
        self.start(self.gcs.upload(plan, now_s=self.now_s))
        result = self.run(**kw)
        assert result is not None
        return result

    def download(self, mission_type: int = 0) -> OperationResult:
        self.start(self.gcs.download(now_s=self.now_s, mission_type=mission_type))
        result = self.run()
        assert result is not None
        return result

    def clear(self, mission_type: int = 0) -> OperationResult:
        self.start(self.gcs.clear(now_s=self.now_s, mission_type=mission_type))
        result = self.run()
        assert result is not None
        return result


def received(pair: MissionPair, msg_type: str) -> list[M.MAVLink_message]:
    return [m for _, m in pair.to_gcs if m.get_type() == msg_type]


# --- happy paths -------------------------------------------------------------------------------------------
def test_upload_then_download_round_trip_with_opaque_id():
    v = vehicle()
    pair = MissionPair(v)
    plan = mixed_plan()
    up = pair.upload(plan)
    assert up.ok and up.name == "MAV_MISSION_ACCEPTED"
    assert v.plan == plan and up.opaque_id == plan.opaque_id == v.plan.opaque_id != 0
    [ack] = received(pair, "MISSION_ACK")
    assert opaque_id_of(ack) == plan.opaque_id  # the extension field went over the wire
    down = pair.download()
    assert down.ok and down.plan == plan and down.opaque_id == plan.opaque_id
    [count] = received(pair, "MISSION_COUNT")
    assert count.count == len(plan) and opaque_id_of(count) == plan.opaque_id
    assert [type(i) for i in down.plan.items] == [type(i) for i in plan.items]


def test_requests_are_addressed_to_the_sender_of_mission_count():
    v = vehicle()
    mavproxy = GcsMissionClient(target_system=1, sysid=255, compid=230)  # MAVProxy's own ids
    pair = MissionPair(v, mavproxy)
    assert pair.upload(waypoint_plan(4)).ok
    requests = received(pair, "MISSION_REQUEST_INT")
    assert [r.seq for r in requests] == [0, 1, 2, 3]
    assert {(r.target_system, r.target_component) for r in requests} == {(255, 230)}
    ack = received(pair, "MISSION_ACK")[-1]
    assert (ack.target_system, ack.target_component) == (255, 230)
    other = MissionPair(v, GcsMissionClient(target_system=1, sysid=200, compid=191))
    assert other.upload(waypoint_plan(2)).ok
    assert {(r.target_system, r.target_component) for r in received(other, "MISSION_REQUEST_INT")} == {(200, 191)}


def test_messages_for_another_vehicle_or_from_another_vehicle_are_ignored():
    v = vehicle()
    gcs = GcsMissionClient(target_system=7)  # not our vehicle (sysid 1)
    pair = MissionPair(v, gcs)
    result = pair.upload(waypoint_plan(2), limit_s=20)
    assert result.timed_out and pair.to_gcs == []  # the vehicle never answered a COUNT for system 7
    assert len([m for m in pair.to_vehicle if m.get_type() == "MISSION_COUNT"]) == 6  # first + 5 retries


def test_count_zero_upload_clears_and_empty_download_is_count_zero():
    events: list = []
    v = vehicle(waypoint_plan(3), events=events)
    pair = MissionPair(v)
    result = pair.upload(MissionPlan())
    assert result.ok and len(v.plan) == 0 and result.opaque_id == MissionPlan().opaque_id == 1
    assert len(events) == 1 and isinstance(events[0], PlanAccepted) and len(events[0].previous) == 3
    down = pair.download()
    assert down.ok and len(down.plan) == 0
    assert received(pair, "MISSION_COUNT")[-1].count == 0
    assert received(pair, "MISSION_REQUEST_INT") == []


@pytest.mark.parametrize("mission_type", [0, 255])
def test_clear_all_clears_the_mission(mission_type):
    v = vehicle(waypoint_plan(3))
    pair = MissionPair(v)
    result = pair.clear(mission_type)
    assert result.ok and len(v.plan) == 0
    assert received(pair, "MISSION_ACK")[-1].mission_type == mission_type


@pytest.mark.parametrize("mission_type", [1, 2])
def test_fence_and_rally_download_is_empty_and_clear_is_accepted(mission_type):
    old = waypoint_plan(3)
    v = vehicle(old)
    pair = MissionPair(v)
    down = pair.download(mission_type)
    assert down.ok and len(down.plan) == 0 and down.plan.mission_type == mission_type
    count = received(pair, "MISSION_COUNT")[-1]
    assert count.mission_type == mission_type and opaque_id_of(count) == 0
    assert pair.clear(mission_type).ok
    assert v.plan is old  # clearing the (non-existent) fence leaves the mission alone


def test_legacy_mission_request_is_answered_with_mission_item_int():
    v = vehicle(mixed_plan())
    gcs = M.MAVLink(None, srcSystem=255, srcComponent=190)
    parser = new_parser()

    def rx(msg):
        return parse_datagram(parser, msg.pack(gcs))[0][0]

    v.receive(rx(M.MAVLink_mission_request_list_message(1, 1, 0)), now_s=0.0)
    step = v.receive(rx(M.MAVLink_mission_request_message(1, 1, 1, 0)), now_s=0.1)
    [out] = step.messages
    assert out.message.get_msgId() == M.MAVLINK_MSG_ID_MISSION_ITEM_INT and out.message.seq == 1
    assert (out.target_system, out.target_component) == (255, 190)
    assert out.message.x == mixed_plan().wire_items[1].x  # degE7, not float degrees


def test_legacy_mission_item_upload_is_converted():
    plan = mixed_plan()
    v = vehicle()
    gcs = M.MAVLink(None, srcSystem=255, srcComponent=190)
    parser = new_parser()

    def rx(msg):
        return parse_datagram(parser, msg.pack(gcs))[0][0]

    step = v.receive(rx(M.MAVLink_mission_count_message(1, 1, len(plan), 0)), now_s=0.0)
    for w in plan.wire_items:
        [req] = step.messages
        assert req.message.seq == w.seq
        if w.frame in (0, 3, 5, 6):
            x, y = w.x / 1e7, w.y / 1e7
        elif w.frame == 1:
            x, y = w.x / 1e4, w.y / 1e4
        else:
            x, y = float(w.x), float(w.y)
        legacy = M.MAVLink_mission_item_message(1, 1, w.seq, w.frame, w.command, 0, w.autocontinue, w.param1, w.param2,
                                                w.param3, w.param4, x, y, w.z, 0)
        step = v.receive(rx(legacy), now_s=0.01 * w.seq)
    [ack] = step.messages
    assert ack.message.type == M.MAV_MISSION_ACCEPTED
    # a float32 latitude near 41 deg has a 3.8e-6 deg step: positions within half of it, the rest exact
    for got, want in zip(v.plan.wire_items, plan.wire_items):
        assert abs(got.x - want.x) <= 20 and abs(got.y - want.y) <= 20
        assert got.replace(x=want.x, y=want.y) == want


# --- refusals: every MAV_MISSION_* answer -----------------------------------------------------------------------
REFUSALS = [
    ("MAV_MISSION_UNSUPPORTED", RawItem(command=M.MAV_CMD_NAV_TAKEOFF, frame=6)),
    ("MAV_MISSION_UNSUPPORTED_FRAME", RawItem(command=16, frame=FRAME_MISSION, x=1, y=1, z=-10)),
    ("MAV_MISSION_UNSUPPORTED_FRAME", RawItem(command=16, frame=M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, x=1, y=1)),
    ("MAV_MISSION_INVALID_PARAM1", Waypoint(position=geo(10, 10), hold_s=math.nan)),
    ("MAV_MISSION_INVALID_PARAM1", LoiterTime(position=geo(10, 10), time_s=-1)),
    ("MAV_MISSION_INVALID_PARAM2", Waypoint(position=geo(10, 10), acceptance_radius_m=math.nan)),
    ("MAV_MISSION_INVALID_PARAM2", ChangeSpeed(speed_m_s=5.0)),
    ("MAV_MISSION_INVALID_PARAM2", ChangeSpeed(speed_m_s=math.nan)),
    ("MAV_MISSION_INVALID_PARAM3", Waypoint(position=geo(10, 10), pass_radius_m=math.nan)),
    ("MAV_MISSION_INVALID_PARAM4", Waypoint(position=geo(10, 10), yaw_deg=math.inf)),
    ("MAV_MISSION_INVALID_PARAM5_X", Waypoint(position=geo(45, 45))),  # on the island (no data)
    ("MAV_MISSION_INVALID_PARAM5_X", Waypoint(position=geo(52, 12, depth_m=10))),  # shoal: 5 m < 10 + 2
    ("MAV_MISSION_INVALID_PARAM5_X", Waypoint(position=geo(10, 200))),  # north of the map
    ("MAV_MISSION_INVALID_PARAM5_X", Waypoint(position=GeoPosition(lat_deg=95, lon_deg=-8.75, depth_m=5))),
    ("MAV_MISSION_INVALID_PARAM5_X", Surface(position=geo(45, 45))),
    ("MAV_MISSION_INVALID_PARAM6_Y", Waypoint(position=LocalNedPosition(north_m=10, east_m=-5, depth_m=5))),
    ("MAV_MISSION_INVALID_PARAM6_Y", Waypoint(position=GeoPosition(lat_deg=41.15, lon_deg=190, depth_m=5))),
    ("MAV_MISSION_INVALID_PARAM7", Waypoint(position=geo(10, 10, depth_m=150))),  # beyond 100 m
    ("MAV_MISSION_INVALID_PARAM7", Waypoint(position=geo(10, 10, depth_m=-5))),  # above the surface
    ("MAV_MISSION_INVALID_PARAM7", Waypoint(position=geo(10, 10, depth_m=math.nan))),
]


@pytest.mark.parametrize("name,bad", REFUSALS, ids=[f"{n}-{i}" for i, (n, _) in enumerate(REFUSALS)])
def test_every_refusal_keeps_the_old_plan(name, bad):
    old = waypoint_plan(3)
    events: list = []
    v = vehicle(old, events=events)
    pair = MissionPair(v)
    plan = MissionPlan(items=(*waypoint_plan(4, seed=1).items, bad, *waypoint_plan(2, seed=2).items))
    result = pair.upload(plan)
    assert result.name == name and not result.ok
    assert v.plan is old and events == []  # atomic: the old plan, untouched, no acceptance
    failed = [e for e in pair.events if isinstance(e, UploadFailed)]
    assert failed and failed[0].name == name and "item 4" in failed[0].reason
    assert pair.download().plan == old


def test_no_space_is_refused_at_count_time():
    v = vehicle(limits=VehicleLimits(max_items=10))
    pair = MissionPair(v)
    result = pair.upload(waypoint_plan(11))
    assert result.name == "MAV_MISSION_NO_SPACE"
    assert received(pair, "MISSION_REQUEST_INT") == []  # no item was asked for
    assert pair.upload(waypoint_plan(10)).ok


@pytest.mark.parametrize("mission_type", [1, 2])
def test_fence_and_rally_uploads_are_unsupported(mission_type):
    old = waypoint_plan(2)
    v = vehicle(old)
    pair = MissionPair(v)
    fence = MissionPlan(items=(RawItem(command=M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, frame=5, param1=3),),
                        mission_type=mission_type)
    result = pair.upload(fence)
    assert result.name == "MAV_MISSION_UNSUPPORTED" and v.plan is old
    assert received(pair, "MISSION_ACK")[-1].mission_type == mission_type


def test_download_of_a_missing_item_is_invalid_sequence():
    v = vehicle(waypoint_plan(2))
    gcs = M.MAVLink(None, srcSystem=255, srcComponent=190)
    parser = new_parser()
    msg = parse_datagram(parser, M.MAVLink_mission_request_int_message(1, 1, 5, 0).pack(gcs))[0][0]
    [ack] = v.receive(msg, now_s=0.0).messages
    assert ack.message.get_type() == "MISSION_ACK" and ack.message.type == M.MAV_MISSION_INVALID_SEQUENCE


# --- concurrency, ordering, duplicates ------------------------------------------------------------------------
class Hub:
    """A vehicle and several ground stations, lossless and immediate, driven by hand."""

    def __init__(self, v: VehicleMissionServer) -> None:
        self.v = v
        self.vmav = M.MAVLink(None, srcSystem=1, srcComponent=1)
        self.gcs: dict[str, tuple[GcsMissionClient, M.MAVLink]] = {}
        self.address: dict[str, tuple[str, int] | None] = {}
        self.inbox: dict[str, list] = {}
        self.events: list[object] = []
        self.now_s = 0.0

    def add(self, name: str, sysid: int, compid: int, address: tuple[str, int] | None = None) -> GcsMissionClient:
        client = GcsMissionClient(target_system=1, sysid=sysid, compid=compid)
        self.gcs[name] = (client, M.MAVLink(None, srcSystem=sysid, srcComponent=compid))
        self.address[name] = address
        self.inbox[name] = []
        return client

    def send(self, name: str, *messages: M.MAVLink_message) -> None:
        """Raw messages from ``name`` (a ground station that does not follow the protocol)."""
        self.to_vehicle(name, Step(tuple(Outgoing(m, 1, 1) for m in messages)))

    def to_vehicle(self, name: str, step: Step) -> None:
        _, mav = self.gcs[name]
        for out in step.messages:
            [msg] = parse_datagram(new_parser(), out.message.pack(mav))[0]
            reply = self.v.receive(msg, now_s=self.now_s, peer=name, address=self.address[name])
            self.events.extend(reply.events)
            for r in reply.messages:
                assert r.peer == name  # replies go back where the request came from
                [parsed] = parse_datagram(new_parser(), r.message.pack(self.vmav))[0]
                self.inbox[name].append(parsed)

    def deliver(self, name: str, n: int | None = None) -> None:
        """Hand up to n queued vehicle messages to GCS ``name`` and forward its answers."""
        client, _ = self.gcs[name]
        count = 0
        while self.inbox[name] and (n is None or count < n):
            msg = self.inbox[name].pop(0)
            count += 1
            self.to_vehicle(name, client.receive(msg, now_s=self.now_s))


def test_second_uploader_is_denied_without_disturbing_the_first():
    v = vehicle(waypoint_plan(2))
    hub = Hub(v)
    a = hub.add("a", 255, 190)
    b = hub.add("b", 254, 190)
    plan_a, plan_b = waypoint_plan(20, seed=5), waypoint_plan(5, seed=6)
    hub.to_vehicle("a", a.upload(plan_a, now_s=0.0))
    hub.deliver("a", 7)  # A is part-way through
    assert v.busy and v.uploader == (255, 190)
    hub.to_vehicle("b", b.upload(plan_b, now_s=0.0))
    hub.deliver("b")
    assert b.result is not None and b.result.name == "MAV_MISSION_DENIED"
    hub.to_vehicle("b", b.clear(now_s=0.0))  # clearing under A's feet is refused too
    hub.deliver("b")
    assert b.result.name == "MAV_MISSION_DENIED"
    hub.to_vehicle("b", b.download(now_s=0.0))  # but B may read the (old) plan meanwhile
    hub.deliver("b")
    assert b.result.ok and b.result.plan == waypoint_plan(2)
    hub.deliver("a")
    assert a.result is not None and a.result.ok and v.plan == plan_a
    hub.to_vehicle("b", b.upload(plan_b, now_s=1.0))  # once A is done, B can upload
    hub.deliver("b")
    assert b.result.ok and v.plan == plan_b


def test_a_download_overlapping_an_upload_sees_one_consistent_plan():
    old = waypoint_plan(6, seed=3)
    v = vehicle(old)
    hub = Hub(v)
    reader = hub.add("reader", 250, 190)
    writer = hub.add("writer", 255, 190)
    hub.to_vehicle("reader", reader.download(now_s=0.0))
    hub.deliver("reader", 3)  # reader has COUNT and a few items
    hub.to_vehicle("writer", writer.upload(waypoint_plan(6, seed=4), now_s=0.0))
    hub.deliver("writer")
    assert writer.result.ok and v.plan == waypoint_plan(6, seed=4)
    hub.deliver("reader")
    assert reader.result.ok and reader.result.plan == old  # the snapshot, not a mix


# --- two ground stations with the same ids (issue 11, finding 2) ----------------------------------------------
ADDR_A, ADDR_C = ("127.0.0.1", 50001), ("127.0.0.1", 50002)  # A and C: both 255/190, two ports


def count_msg(n: int) -> M.MAVLink_message:
    return M.MAVLink_mission_count_message(1, 1, n, 0)


def items_of(plan: MissionPlan, *seqs: int) -> list[M.MAVLink_message]:
    return [plan.wire_items[seq].to_message(target_system=1, target_component=1) for seq in seqs]


def kinds(inbox: list) -> list[tuple[str, int]]:
    return [(m.get_type(), m.type if m.get_type() == "MISSION_ACK" else m.seq) for m in inbox]


def test_interleaved_uploaders_with_the_same_ids_never_mix_a_plan():
    """The finding: A is half-way (asked for item 2) when C, also 255/190 but on another port,
    sends MISSION_COUNT and its items 0 and 1; then A sends 2 and 3. Keyed by the ids alone this
    was C0 C1 A2 A3, accepted, stored and ACKed. Now C is DENIED and its items ignored."""
    accepted: list[PlanAccepted] = []
    old = waypoint_plan(2, seed=1)
    v = vehicle(old, events=accepted)
    hub = Hub(v)
    a = hub.add("a", 255, 190, ADDR_A)
    hub.add("c", 255, 190, ADDR_C)
    plan_a, plan_c = waypoint_plan(4, seed=5), waypoint_plan(4, seed=6)
    hub.to_vehicle("a", a.upload(plan_a, now_s=0.0))
    hub.deliver("a", 2)  # A sent items 0 and 1; the vehicle's request for item 2 is on its way
    assert v.upload_owner == Sender(ADDR_A, 255, 190) and v.uploader == (255, 190)
    hub.send("c", count_msg(4))
    assert kinds(hub.inbox["c"]) == [("MISSION_ACK", M.MAV_MISSION_DENIED)]
    hub.send("c", *items_of(plan_c, 0, 1))  # C pushes its items whatever it was told
    assert kinds(hub.inbox["c"]) == [("MISSION_ACK", M.MAV_MISSION_DENIED)]  # ignored, not answered
    assert v.upload_owner == Sender(ADDR_A, 255, 190) and v.plan == old
    hub.deliver("a")  # A: items 2 and 3
    assert a.result is not None and a.result.ok and a.result.opaque_id == plan_a.opaque_id
    assert v.plan == plan_a  # exactly A's
    assert [(e.plan, e.source_address) for e in accepted] == [(plan_a, ADDR_A)]  # what is written to disk
    [denied] = [e for e in hub.events if isinstance(e, UploadFailed)]
    assert (denied.result, denied.source_address, denied.peer) == (M.MAV_MISSION_DENIED, ADDR_C, "c")
    assert denied.reason == "upload by 255/190 at 127.0.0.1:50001 in progress"  # names who holds it


def test_a_second_client_with_the_same_ids_is_denied_and_cannot_disturb_the_upload():
    """Every transfer message of C (same ids, another port) during A's upload: COUNT and
    CLEAR_ALL are DENIED; REQUEST_LIST, requests and ACKs are C's own download; none of them
    ends, restarts or feeds A's upload (a REQUEST_LIST or an error ACK from the owner would)."""
    old = waypoint_plan(3, seed=2)
    v = vehicle(old)
    hub = Hub(v)
    a = hub.add("a", 255, 190, ADDR_A)
    c = hub.add("c", 255, 190, ADDR_C)
    plan_a = waypoint_plan(10, seed=7)
    hub.to_vehicle("a", a.upload(plan_a, now_s=0.0))
    hub.deliver("a", 4)
    for start in (lambda: c.upload(waypoint_plan(5, seed=8), now_s=0.0), lambda: c.clear(now_s=0.0)):
        hub.to_vehicle("c", start())
        hub.deliver("c")
        assert c.result is not None and c.result.name == "MAV_MISSION_DENIED"
    hub.to_vehicle("c", c.download(now_s=0.0))  # the accepted plan, never A's partial one
    hub.deliver("c")
    assert c.result.ok and c.result.plan == old
    hub.send("c", M.MAVLink_mission_ack_message(1, 1, M.MAV_MISSION_OPERATION_CANCELLED, 0))
    hub.send("c", M.MAVLink_mission_request_list_message(1, 1, 0))
    hub.inbox["c"].clear()
    assert v.upload_owner == Sender(ADDR_A, 255, 190)
    hub.deliver("a")
    assert a.result.ok and v.plan == plan_a
    assert not [e for e in hub.events if isinstance(e, UploadFailed) and e.source_address == ADDR_A]


def test_the_lost_final_ack_memo_answers_its_owner_only():
    v = vehicle()
    hub = Hub(v)
    a = hub.add("a", 255, 190, ADDR_A)
    hub.add("c", 255, 190, ADDR_C)
    plan = waypoint_plan(3, seed=9)
    hub.to_vehicle("a", a.upload(plan, now_s=0.0))
    hub.deliver("a")
    assert a.result.ok
    hub.send("c", *items_of(plan, 2))  # C re-sending "its" last item: not C's upload, no ACK
    assert hub.inbox["c"] == []
    hub.send("a", *items_of(plan, 2))  # A's final ACK was lost: A re-sends and hears it again
    [ack] = hub.inbox["a"]
    assert ack.type == M.MAV_MISSION_ACCEPTED and opaque_id_of(ack) == plan.opaque_id


def test_a_silent_owner_times_out_then_another_address_may_upload():
    old = waypoint_plan(2, seed=1)
    v = vehicle(old)
    hub = Hub(v)
    hub.add("a", 255, 190, ADDR_A)
    c = hub.add("c", 255, 190, ADDR_C)
    hub.send("a", count_msg(4))  # ... and A goes silent
    hub.send("c", count_msg(2))
    assert kinds(hub.inbox["c"]) == [("MISSION_ACK", M.MAV_MISSION_DENIED)]
    hub.inbox["c"].clear()
    cancelled = None
    for _ in range(100):  # 5 re-requests 250 ms apart, then OPERATION_CANCELLED to A
        hub.now_s = v.next_deadline_s
        step = v.poll(now_s=hub.now_s)
        cancelled = next((o for o in step.messages if o.message.get_type() == "MISSION_ACK"), None)
        assert all(o.peer == "a" for o in step.messages)  # only the owner is asked or told
        if cancelled is not None:
            break
    assert cancelled is not None and cancelled.message.type == M.MAV_MISSION_OPERATION_CANCELLED
    assert not v.busy and v.plan == old and hub.now_s == pytest.approx(1.5)
    plan_c = waypoint_plan(2, seed=6)
    hub.to_vehicle("c", c.upload(plan_c, now_s=hub.now_s))
    hub.deliver("c")
    assert c.result.ok and v.plan == plan_c


def test_downloads_by_the_same_ids_from_two_addresses_keep_their_own_snapshots():
    """A reads the old plan; meanwhile W uploads a new one and C (A's ids, another port) starts a
    download. Keyed by the ids alone C's MISSION_REQUEST_LIST replaced A's snapshot and A got the
    old plan's first items followed by the new plan's."""
    old, new = waypoint_plan(6, seed=3), waypoint_plan(6, seed=4)
    v = vehicle(old)
    hub = Hub(v)
    a = hub.add("a", 255, 190, ADDR_A)
    c = hub.add("c", 255, 190, ADDR_C)
    w = hub.add("w", 250, 190, ("127.0.0.1", 50003))
    hub.to_vehicle("a", a.download(now_s=0.0))
    hub.deliver("a", 3)  # A has the count and two items
    hub.to_vehicle("w", w.upload(new, now_s=0.0))
    hub.deliver("w")
    assert w.result.ok and v.plan == new
    hub.to_vehicle("c", c.download(now_s=0.0))
    hub.deliver("c", 2)  # C's snapshot (the new plan) is open
    hub.deliver("a")
    hub.deliver("c")
    assert a.result.ok and a.result.plan == old and a.result.opaque_id == old.opaque_id
    assert c.result.ok and c.result.plan == new


def test_without_an_address_the_ids_identify_the_sender_as_before():
    """A transport without addresses (a serial line, these in-memory tests) passes none: the
    same ids are the same ground station, whose MISSION_COUNT restarts its own upload."""
    v = vehicle()
    hub = Hub(v)
    hub.add("x", 255, 190)
    hub.send("x", count_msg(3))
    assert v.upload_owner == Sender(None, 255, 190) and str(v.upload_owner) == "255/190"
    hub.send("x", count_msg(2))  # a restart, not a denial
    assert kinds(hub.inbox["x"]) == [("MISSION_REQUEST_INT", 0), ("MISSION_REQUEST_INT", 0)]


def test_out_of_order_item_is_dropped_and_the_expected_one_re_requested():
    v = vehicle()
    plan = waypoint_plan(4)
    gcs = M.MAVLink(None, srcSystem=255, srcComponent=190)

    def rx(msg):
        return parse_datagram(new_parser(), msg.pack(gcs))[0][0]

    def item(seq):
        return rx(plan.wire_items[seq].to_message(target_system=1, target_component=1))

    [req] = v.receive(rx(M.MAVLink_mission_count_message(1, 1, 4, 0)), now_s=0.0).messages
    assert req.message.seq == 0
    [req] = v.receive(item(0), now_s=0.01).messages
    assert req.message.seq == 1
    [req] = v.receive(item(2), now_s=0.02).messages  # ahead of time: dropped, 1 asked again
    assert req.message.seq == 1
    assert v.receive(item(0), now_s=0.03).messages == ()  # a duplicate: harmless, no new stream
    for seq in (1, 2):
        [req] = v.receive(item(seq), now_s=0.04).messages
        assert req.message.seq == seq + 1
    [ack] = v.receive(item(3), now_s=0.05).messages
    assert ack.message.type == M.MAV_MISSION_ACCEPTED and v.plan == plan
    # The final ACK was lost: the GCS re-sends the last item and gets the same ACK again.
    [again] = v.receive(item(3), now_s=0.5).messages
    assert again.message.type == M.MAV_MISSION_ACCEPTED and opaque_id_of(again.message) == plan.opaque_id


def test_lost_final_ack_is_recovered_by_the_gcs_resending_the_last_item():
    v = vehicle()
    down = LossyLink()
    pair = MissionPair(v, down=down)
    plan = waypoint_plan(3)
    original_send = down.send

    def drop_first_ack(data, now_s, _state={"dropped": False}):
        if not _state["dropped"] and data[7:10] == bytes([M.MAVLINK_MSG_ID_MISSION_ACK, 0, 0]):
            _state["dropped"] = True
            return
        original_send(data, now_s)

    down.send = drop_first_ack
    result = pair.upload(plan)
    assert result.ok and result.opaque_id == plan.opaque_id and v.plan == plan
    assert pair.now_s >= 1.5  # it took the GCS's 1500 ms timeout


# --- timeouts and cancel ------------------------------------------------------------------------------------------
def test_vehicle_times_out_after_five_re_requests_and_keeps_the_old_plan():
    old = waypoint_plan(2)
    v = vehicle(old)
    up = LossyLink()
    pair = MissionPair(v, up=up)
    plan = waypoint_plan(10, seed=9)
    original_send = up.send
    items_sent = []

    def cut_after_three_items(data, now_s):
        if data[7] == M.MAVLINK_MSG_ID_MISSION_ITEM_INT:
            items_sent.append(now_s)
            if len(items_sent) > 3:
                return  # the uplink dies after item 2
        original_send(data, now_s)

    up.send = cut_after_three_items
    result = pair.upload(plan)
    requests = [(t, m.seq) for t, m in pair.to_gcs if m.get_type() == "MISSION_REQUEST_INT" and m.seq == 3]
    assert len(requests) == 6  # the first request + 5 retries
    gaps = np.diff([t for t, _ in requests])
    assert np.allclose(gaps, 0.25, atol=0.005)  # the 250 ms item timeout
    acks = received(pair, "MISSION_ACK")
    assert [a.type for a in acks] == [M.MAV_MISSION_OPERATION_CANCELLED]  # a cancel, not an error
    assert result.name == "MAV_MISSION_OPERATION_CANCELLED"
    assert v.plan is old and not v.busy
    failed = [e for e in pair.events if isinstance(e, UploadFailed)]
    assert failed[-1].name == "TIMEOUT"


def test_gcs_times_out_with_no_vehicle_and_cancels():
    v = vehicle()
    up = LossyLink()
    up.dead = True
    pair = MissionPair(v, up=up)
    result = pair.upload(waypoint_plan(3))
    assert result.timed_out and result.name == "TIMEOUT"
    assert up.sent == 7  # MISSION_COUNT + 5 retries, then the cancel
    assert pair.now_s == pytest.approx(9.0)  # 6 x 1500 ms
    assert not pair.gcs.busy


def test_download_times_out_when_items_stop():
    v = vehicle(waypoint_plan(5))
    down = LossyLink()
    pair = MissionPair(v, down=down)
    original_send = down.send

    def cut_items(data, now_s):
        if data[7] != M.MAVLINK_MSG_ID_MISSION_ITEM_INT:
            original_send(data, now_s)

    down.send = cut_items
    result = pair.download()
    assert result.timed_out and result.operation == "download"
    requests = [m for m in pair.to_vehicle if m.get_type() == "MISSION_REQUEST_INT"]
    assert [m.seq for m in requests] == [0] * 6
    assert pair.to_vehicle[-1].get_type() == "MISSION_ACK"
    assert pair.to_vehicle[-1].type == M.MAV_MISSION_OPERATION_CANCELLED


def test_gcs_cancel_aborts_the_upload_and_keeps_the_old_plan():
    old = waypoint_plan(2)
    v = vehicle(old)
    hub = Hub(v)
    a = hub.add("a", 255, 190)
    hub.to_vehicle("a", a.upload(waypoint_plan(10, seed=3), now_s=0.0))
    hub.deliver("a", 4)
    assert v.busy
    hub.to_vehicle("a", a.cancel(now_s=0.1))
    assert a.result.name == "MAV_MISSION_OPERATION_CANCELLED"
    assert not v.busy and v.plan is old
    hub.inbox["a"].clear()
    assert v.poll(now_s=5.0).messages == ()  # idle: no more requests
    # a late item of the cancelled transfer is ignored
    late = waypoint_plan(10, seed=3).wire_items[4].to_message(target_system=1, target_component=1)
    [msg] = parse_datagram(new_parser(), late.pack(M.MAVLink(None, 255, 190)))[0]
    assert v.receive(msg, now_s=5.1).messages == () and v.plan is old


def test_vehicle_side_cancel_ends_the_gcs_operation():
    v = vehicle(waypoint_plan(2))
    hub = Hub(v)
    a = hub.add("a", 255, 190)
    hub.to_vehicle("a", a.download(now_s=0.0))
    hub.deliver("a", 2)
    ack = M.MAVLink_mission_ack_message(255, 190, M.MAV_MISSION_OPERATION_CANCELLED, 0)
    [msg] = parse_datagram(new_parser(), ack.pack(hub.vmav))[0]
    step = a.receive(msg, now_s=0.2)
    assert any(isinstance(e, OperationFinished) for e in step.events)
    assert a.result.name == "MAV_MISSION_OPERATION_CANCELLED" and not a.busy


# --- the property: never a partial plan ----------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)  # the aggregate test below reuses the parametrized runs
def run_lossy_upload(seed: int, n_items: int, loss: float):
    old = waypoint_plan(7, seed=1000 + seed)
    new = waypoint_plan(n_items, seed=seed)
    v = vehicle(old)
    rng = np.random.default_rng(seed)
    pair = MissionPair(
        v,
        up=LossyLink(rng, loss=loss, duplicate=0.05, delay_s=(0.002, 0.03)),
        down=LossyLink(rng, loss=loss, duplicate=0.05, delay_s=(0.002, 0.03)),
    )
    result = pair.upload(new, limit_s=3600)
    # Whatever happened, the vehicle only ever held the old plan or the complete new one.
    assert all(p is old or p == new for p in pair.plans_seen), "a partial or mixed plan was visible"
    check = MissionPair(v)  # read back over a clean link
    check.now_s = pair.now_s + 20
    stored = check.download()
    assert stored.ok
    return result, v, old, new, stored.plan


@pytest.mark.parametrize("seed", range(16))
def test_500_item_upload_under_20_percent_loss_is_all_or_nothing(seed):
    result, v, old, new, stored = run_lossy_upload(seed, 500, 0.20)
    if result.ok:
        assert v.plan == new and stored == new and result.opaque_id == new.opaque_id
    elif v.plan is old:
        assert stored == old  # failed cleanly: the old plan intact
    else:
        # The two-generals corner: every item arrived, the vehicle accepted and all six of its final
        # ACKs were lost; the GCS reports TIMEOUT (and says the plan may have been accepted).
        assert v.plan == new and stored == new and result.timed_out and result.sent_all_items


def test_lossy_uploads_sometimes_complete_and_sometimes_fail():
    outcomes = [run_lossy_upload(seed, 500, 0.20)[0].ok for seed in range(16)]
    assert any(outcomes) and not all(outcomes)  # both paths of the property above are exercised


@pytest.mark.parametrize("seed", range(8))
def test_smaller_uploads_under_loss_complete_exactly(seed):
    result, v, old, new, stored = run_lossy_upload(100 + seed, 50, 0.10)
    assert result.ok and v.plan == new == stored


@pytest.mark.parametrize("seed", range(6))
def test_download_under_loss_is_exact_or_times_out(seed):
    plan = waypoint_plan(200, seed=seed)
    v = vehicle(plan)
    rng = np.random.default_rng(seed)
    pair = MissionPair(v, up=LossyLink(rng, loss=0.2, duplicate=0.05, delay_s=(0.002, 0.03)),
                       down=LossyLink(rng, loss=0.2, duplicate=0.05, delay_s=(0.002, 0.03)))
    result = pair.download()
    assert result.ok and result.plan == plan or result.timed_out


# --- the vehicle's other duties --------------------------------------------------------------------------------------
def test_set_current_validates_and_marks_the_item_on_download():
    v = vehicle(waypoint_plan(3))
    assert v.set_current(5) is not None and v.current_seq == 0
    assert v.set_current(2) is None and v.current_seq == 2
    pair = MissionPair(v)
    pair.download()
    items = received(pair, "MISSION_ITEM_INT")
    assert [i.current for i in items] == [0, 0, 1]
    assert pair.upload(waypoint_plan(4)).ok and v.current_seq == 0  # a new plan starts at 0


def test_load_plan_validates_a_stored_plan():
    v = vehicle()
    assert v.load_plan(waypoint_plan(3)).accepted and len(v.plan) == 3
    bad = MissionPlan(items=(Waypoint(position=geo(45, 45)),))
    verdict = v.load_plan(bad)
    assert verdict.name == "MAV_MISSION_INVALID_PARAM5_X" and len(v.plan) == 3


def test_plan_accepted_callback_and_event_carry_the_plan():
    events: list = []
    v = vehicle(events=events)
    pair = MissionPair(v)
    plan = waypoint_plan(5)
    pair.upload(plan)
    assert [e.plan for e in events] == [plan]
    assert [e.plan for e in pair.events if isinstance(e, PlanAccepted)] == [plan]
    assert events[0].source_system == 255 and events[0].peer == "gcs"


def test_mission_current_carries_the_mission_id_extension():
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    msg = mission_current_message(seq=3, total=10, mission_state=M.MISSION_STATE_ACTIVE, mission_id=0xDEADBEEF)
    [parsed] = parse_datagram(new_parser(), msg.pack(mav))[0]
    assert (parsed.seq, parsed.total, parsed.mission_state) == (3, 10, M.MISSION_STATE_ACTIVE)
    assert opaque_id_of(parsed) == 0xDEADBEEF
    plain = M.MAVLink_mission_current_message(3, 10, 3, 0)
    [parsed] = parse_datagram(new_parser(), plain.pack(mav))[0]
    assert opaque_id_of(parsed) == 0  # absent extension reads as 0


def test_toy_map_route_plan_is_accepted():
    """The toy map's start -> goal as a plan: what lauv-sitl would fly in AUTO."""
    toy = toy_map()
    items = []
    for east, north in (TOY_START_EN_M, (37.5, 20.0), TOY_GOAL_EN_M):
        lat, lon = toy.to_geodetic(east, north)
        items.append(Waypoint(position=GeoPosition(lat_deg=float(lat), lon_deg=float(lon), depth_m=20)))
    plan = MissionPlan(items=(*items, Surface()))
    v = VehicleMissionServer(validator=MissionValidator(bathymetry=toy), sysid=1)
    assert MissionPair(v).upload(plan).ok and v.plan == plan
    deep = MissionPlan(items=(Waypoint(position=items[0].position.__class__(
        lat_deg=items[0].position.lat_deg, lon_deg=items[0].position.lon_deg, depth_m=29)),))
    assert MissionPair(v).upload(deep).name == "MAV_MISSION_INVALID_PARAM5_X"  # 30 m floor < 29 + 2
