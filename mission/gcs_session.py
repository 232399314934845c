"""A ground station's session on one MAVLink link: heartbeats, vehicle discovery, whole
STATUSTEXTs, bounded waiting loops, COMMAND_LONG transactions and mission operations.

The one ground-station client of the project: ``lauv-mission`` (:mod:`mission.cli`) and the
launcher's and tests' pymavlink station (:class:`sitl.gcs_client.GcsClient`) both run on it, over
any link with the :class:`mission.mavlink_udp.MavlinkUdpLink` interface (UDP, TCP, serial:
:func:`mission.mavlink_stream.open_link`). Time comes from an injected clock.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

from mission.mavlink_stream import MavlinkStreamLink
from mission.mavlink_udp import MavlinkUdpLink
from mission.mission_items import FRAME_GLOBAL, GeoPosition
from mission.mission_protocol import GCS_SYSID, MISSIONPLANNER_COMPID, GcsMissionClient, OperationResult, Step
from mission.statustext import StatustextAssembler

__all__ = ["CommandTransaction", "HEARTBEAT_PERIOD_S", "NoVehicle", "Session", "VEHICLE_COMPID", "command_result_name"]

VEHICLE_COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1
HEARTBEAT_PERIOD_S = 1.0


# --- commands (sans-I/O) ---------------------------------------------------------------------------------------
class CommandTransaction:
    """One COMMAND_LONG: resent (confirmation + 1) on timeout, at most ``retries`` times.

    ``result`` is the MAV_RESULT of the matching COMMAND_ACK, None while waiting or after the
    last timeout (``done`` tells which). IN_PROGRESS extends the wait without counting a retry,
    but at most ``retries`` + 1 times too, so the whole exchange stays bounded.
    """

    def __init__(self, *, target_system: int, target_component: int, command: int, params: tuple[float, ...],
                 timeout_s: float, retries: int, sysid: int = GCS_SYSID, compid: int = MISSIONPLANNER_COMPID) -> None:
        if len(params) != 7:
            raise ValueError("COMMAND_LONG has 7 params")
        self.target_system = target_system
        self.target_component = target_component
        self.command = command
        self.params = params
        self.timeout_s = timeout_s
        self.retries = retries
        self.sysid = sysid
        self.compid = compid
        self.attempts = 0
        self.in_progress_waits = 0
        self.result: int | None = None
        self.done = False
        self.deadline_s = math.inf

    def _message(self) -> mavlink.MAVLink_command_long_message:
        return mavlink.MAVLink_command_long_message(self.target_system, self.target_component, self.command,
                                                    min(self.attempts - 1, 255), *self.params)

    def start(self, *, now_s: float) -> mavlink.MAVLink_message:
        self.attempts = 1
        self.deadline_s = now_s + self.timeout_s
        return self._message()

    def receive(self, msg: mavlink.MAVLink_message, *, now_s: float) -> None:
        if self.done or msg.get_msgId() != mavlink.MAVLINK_MSG_ID_COMMAND_ACK or msg.command != self.command:
            return
        if msg.get_srcSystem() != self.target_system:
            return
        if getattr(msg, "target_system", 0) not in (0, self.sysid) or getattr(msg, "target_component", 0) not in (0, self.compid):
            return
        if msg.result == mavlink.MAV_RESULT_IN_PROGRESS and self.in_progress_waits < self.retries + 1:
            self.in_progress_waits += 1
            self.deadline_s = now_s + self.timeout_s
            return
        self.result = int(msg.result)
        self.done = True

    def poll(self, *, now_s: float) -> mavlink.MAVLink_message | None:
        if self.done or now_s < self.deadline_s:
            return None
        if self.attempts > self.retries:
            self.done = True
            return None
        self.attempts += 1
        self.deadline_s = now_s + self.timeout_s
        return self._message()


def command_result_name(result: int | None) -> str:
    if result is None:
        return "TIMEOUT"
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT_{result}"


# --- the link session ---------------------------------------------------------------------------------------------
class NoVehicle(RuntimeError):
    pass


def _heard_summary(heard: dict[tuple[int, int], dict[str, int]]) -> str:
    """What was heard instead of a vehicle's HEARTBEAT (for NoVehicle), in a few words."""
    if not heard:
        return "nothing was received at all (no MAVLink frame passed)"
    parts = []
    for (system, component), kinds in sorted(heard.items(), key=lambda kv: -sum(kv[1].values()))[:3]:
        names = ", ".join(sorted(kinds, key=lambda k: -kinds[k])[:4]) + (", ..." if len(kinds) > 4 else "")
        parts.append(f"{sum(kinds.values())} frame(s) from system {system} component {component} ({names})")
    more = f" and {len(heard) - 3} other sender(s)" if len(heard) > 3 else ""
    vehicle_talks = any(c == VEHICLE_COMPID and "HEARTBEAT" not in kinds for (_, c), kinds in heard.items())
    why = (": a vehicle that talks but sends us no HEARTBEAT (it may keep no slot for us, e.g. its ground-station "
           "table is full and churning)" if vehicle_talks else "")
    return "heard " + "; ".join(parts) + more + why


class Session:
    """The ground station on one link: heartbeats, vehicle discovery, waiting loops."""

    def __init__(self, link: MavlinkUdpLink | MavlinkStreamLink, *, clock: Callable[[], float],
                 target_system: int | None = None,
                 on_message: Callable[[mavlink.MAVLink_message, float], None] | None = None,
                 heartbeat_period_s: float = HEARTBEAT_PERIOD_S) -> None:
        self.link = link
        self.clock = clock
        self.target_system = target_system  # None: keep every system's messages
        self.on_message = on_message
        # Whole STATUSTEXTs as they complete (long ones come in 50-character chunks), and who
        # wants them as they do (the monitor's status line).
        self.on_text: Callable[[int, str, float], None] | None = None
        # Our GCS HEARTBEAT while pumping; a test turns it off to play a silent ground station.
        self.heartbeats = True
        self.heartbeat_period_s = heartbeat_period_s
        self.next_heartbeat_s = -math.inf
        self.last_heartbeat_s = -math.inf
        self.texts: list[tuple[int, str]] = []
        self.latest: dict[int, mavlink.MAVLink_message] = {}
        self._assembler = StatustextAssembler()

    def _keep_texts(self, texts, now_s: float) -> None:
        for t in texts:
            self.texts.append((t.severity, t.text))
            if self.on_text is not None:
                self.on_text(t.severity, t.text, now_s)

    def send_heartbeat(self) -> None:
        self.link.send(mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3))
        self.last_heartbeat_s = self.clock()

    def _heartbeat_if_due(self) -> None:
        now = self.clock()
        if self.heartbeats and now >= self.next_heartbeat_s:
            self.send_heartbeat()
            self.next_heartbeat_s = now + self.heartbeat_period_s

    def send(self, step_or_msg: Step | mavlink.MAVLink_message | None) -> None:
        if step_or_msg is None:
            return
        if isinstance(step_or_msg, Step):
            for out in step_or_msg.messages:
                self.link.send(out.message)
        else:
            self.link.send(step_or_msg)

    def pump(self, until_s: float) -> list[mavlink.MAVLink_message]:
        """Wait for messages until ``until_s`` (or the first batch), sending heartbeats meanwhile."""
        self._heartbeat_if_due()
        now = self.clock()
        wait = max(0.0, min(until_s, self.next_heartbeat_s if self.heartbeats else math.inf) - now)
        messages = self.link.receive(wait)
        now = self.clock()
        out = []
        for msg in messages:
            if self.target_system is not None and msg.get_srcSystem() != self.target_system:
                continue
            if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_STATUSTEXT:
                self._keep_texts(self._assembler.add_message(msg, now_s=now), now)
            self.latest[msg.get_msgId()] = msg
            if self.on_message is not None:
                self.on_message(msg, now)
            out.append(msg)
        self._keep_texts(self._assembler.poll(now), now)  # a text whose end was lost
        return out

    def wait_for_vehicle(self, timeout_s: float) -> int:
        """The system id of the first HEARTBEAT from component 1 (matching --target-system)."""
        deadline = self.clock() + timeout_s
        heard: dict[tuple[int, int], dict[str, int]] = {}  # (system, component) -> message type -> count
        while self.clock() < deadline:
            for msg in self.pump(deadline):
                kinds = heard.setdefault((msg.get_srcSystem(), msg.get_srcComponent()), {})
                kinds[msg.get_type()] = kinds.get(msg.get_type(), 0) + 1
                if (msg.get_msgId() == mavlink.MAVLINK_MSG_ID_HEARTBEAT and msg.get_srcComponent() == VEHICLE_COMPID
                        and msg.type != mavlink.MAV_TYPE_GCS):
                    self.target_system = msg.get_srcSystem()
                    # Keep only what the chosen vehicle said (others may share the link).
                    self.latest = {k: m for k, m in self.latest.items() if m.get_srcSystem() == self.target_system}
                    self.texts.clear()
                    return self.target_system
        raise NoVehicle("no HEARTBEAT from a vehicle (component 1"
                        + (f", system {self.target_system}" if self.target_system is not None else "")
                        + f") on {self.link.url} within {timeout_s:g} s; " + _heard_summary(heard))

    def run_mission(self, client: GcsMissionClient, first: Step, *, cap_s: float) -> OperationResult:
        """Drive ``client`` until its operation ends (cancelled as TIMEOUT after ``cap_s``)."""
        self.send(first)
        hard_deadline = self.clock() + cap_s
        try:
            self._drive(client, hard_deadline, cap_s)
        except KeyboardInterrupt:
            self.send(client.cancel(now_s=self.clock()))  # leave the vehicle idle, its plan untouched
            raise
        assert client.result is not None
        return client.result

    def _drive(self, client: GcsMissionClient, hard_deadline: float, cap_s: float) -> None:
        while client.busy:
            now = self.clock()
            if now >= hard_deadline:
                self.send(client.cancel(now_s=now))
                assert client.result is not None
                r = client.result
                client.result = OperationResult(r.operation, None, r.mission_type, detail=f"gave up after {cap_s:g} s",
                                                sent_all_items=r.sent_all_items)
                return
            due = client.next_deadline_s if client.next_deadline_s is not None else now + 0.1
            for msg in self.pump(min(due, hard_deadline)):
                self.send(client.receive(msg, now_s=self.clock()))
            self.send(client.poll(now_s=self.clock()))

    def run_command(self, txn: CommandTransaction) -> int | None:
        self.send(txn.start(now_s=self.clock()))
        while not txn.done:
            for msg in self.pump(txn.deadline_s):
                txn.receive(msg, now_s=self.clock())
            self.send(txn.poll(now_s=self.clock()))
        return txn.result

    def request_home(self, command_timeout_s: float = 1.0) -> GeoPosition | None:
        """The vehicle's HOME_POSITION (streamed or on MAV_CMD_REQUEST_MESSAGE), if it has one."""
        msg_id = mavlink.MAVLINK_MSG_ID_HOME_POSITION
        if msg_id not in self.latest:
            txn = CommandTransaction(target_system=self.target_system or 1, target_component=VEHICLE_COMPID,
                                     command=mavlink.MAV_CMD_REQUEST_MESSAGE, params=(msg_id, 0, 0, 0, 0, 0, 0),
                                     timeout_s=min(command_timeout_s, 1.0), retries=1)
            if self.run_command(txn) == mavlink.MAV_RESULT_ACCEPTED:
                deadline = self.clock() + 1.0
                while msg_id not in self.latest and self.clock() < deadline:
                    self.pump(deadline)
        home = self.latest.get(msg_id)
        if home is None:
            return None
        try:
            return GeoPosition(lat_deg=home.latitude / 1e7, lon_deg=home.longitude / 1e7,
                               depth_m=-home.altitude / 1000.0 + 0.0, frame=FRAME_GLOBAL)
        except ValueError:
            return None

    def vehicle_texts(self, since: int) -> list[str]:
        return [text for severity, text in self.texts[since:] if severity <= mavlink.MAV_SEVERITY_WARNING]
