"""A synchronous ground station for the launcher and the tests: the project's one ground-station
client, :class:`mission.gcs_session.Session` (heartbeats, whole STATUSTEXTs, bounded waits,
mission operations; ``lauv-mission`` runs on it too) over a :class:`mission.mavlink_udp.MavlinkUdpLink`
(the one datagram parser, MAVLink 2 signing), with the request/response patterns a test needs
(command -> COMMAND_ACK, PARAM_* -> PARAM_VALUE, upload / download through the protocol's own
:class:`mission.mission_protocol.GcsMissionClient`). It talks to the autopilot's ``udpin`` port from
an OS-chosen loopback port. Every wait has a timeout; nothing here loops unbounded.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

from mission.gcs_session import Session
from mission.link_url import LinkUrl
from mission.mavlink_udp import MavlinkUdpLink
from mission.mission_items import MissionPlan
from mission.mission_protocol import GcsMissionClient, OperationResult, Step
from mission.signing import SigningState

Message = mavlink.MAVLink_message


class GcsTimeout(TimeoutError):
    pass


class GcsClient:
    def __init__(
        self,
        port: int,
        *,
        host: str = "127.0.0.1",
        sysid: int = 255,
        compid: int = mavlink.MAV_COMP_ID_MISSIONPLANNER,
        target_system: int = 1,
        target_component: int = 1,
        heartbeat_interval_s: float = 1.0,
        signing_key: bytes | None = None,
    ) -> None:
        self.address = (host, port)
        # MAVLink 2 signing (mission/signing.py): with a key every frame is signed and the
        # vehicle's frames are checked (unsigned / wrongly signed / replayed ones are dropped).
        self.signing = SigningState(signing_key)
        self.link = MavlinkUdpLink(LinkUrl(scheme="udpout", host=host, port=port), sysid=sysid, compid=compid,
                                   signing=self.signing)
        self.session = Session(self.link, clock=time.monotonic, heartbeat_period_s=heartbeat_interval_s)
        self.target_system = target_system
        self.target_component = target_component
        self.latest: dict[str, Message] = {}  # by type name
        self.received: deque[Message] = deque(maxlen=20000)
        self.on_message: Callable[[Message], None] | None = None
        self._unseen: deque[Message] = deque()  # received, not yet offered to a waiter

    # The session's state under the names the tests use.
    @property
    def texts(self) -> list[tuple[int, str]]:
        """Whole texts (severity, text), in the order they completed."""
        return self.session.texts

    @property
    def send_heartbeats(self) -> bool:
        return self.session.heartbeats

    @send_heartbeats.setter
    def send_heartbeats(self, on: bool) -> None:
        self.session.heartbeats = bool(on)

    @property
    def last_heartbeat_s(self) -> float:
        return self.session.last_heartbeat_s

    @property
    def mav(self) -> mavlink.MAVLink:
        return self.link.packer

    @property
    def sock(self):
        return self.link.socket

    def close(self) -> None:
        self.link.close()

    def __enter__(self) -> GcsClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- sending --------------------------------------------------------------------------------
    def send_raw(self, data: bytes) -> None:
        self.link.send_raw(data)

    def send(self, msg: Message) -> None:
        self.link.send(msg)

    def heartbeat(self) -> None:
        self.session.send_heartbeat()

    # --- receiving ------------------------------------------------------------------------------
    def _receive_once(self, timeout_s: float) -> list[Message]:
        """The messages a waiter has not looked at yet: the rest of a batch a previous wait
        stopped in (a link read returns every datagram waiting), else what arrives within
        ``timeout_s``."""
        if self._unseen:
            msgs = list(self._unseen)
            self._unseen.clear()
            return msgs
        msgs = self.session.pump(time.monotonic() + max(timeout_s, 1e-4))
        for msg in msgs:
            self.latest[msg.get_type()] = msg
            self.received.append(msg)
            if self.on_message is not None:
                self.on_message(msg)
        return msgs

    def poll(self, duration_s: float) -> None:
        """Receive (and keep heartbeating) for ``duration_s``."""
        deadline = time.monotonic() + duration_s
        while (remaining := deadline - time.monotonic()) > 0:
            self._receive_once(min(remaining, 0.2))

    def wait_for(self, predicate: Callable[[Message], bool] | str, timeout_s: float) -> Message:
        """The first message (from now on) matching ``predicate`` or of that type name."""
        if isinstance(predicate, str):
            name = predicate
            predicate = lambda m: m.get_type() == name  # noqa: E731
        deadline = time.monotonic() + timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            msgs = self._receive_once(min(remaining, 0.2))
            for i, msg in enumerate(msgs):
                if predicate(msg):
                    self._unseen.extendleft(reversed(msgs[i + 1:]))  # for the next wait
                    return msg
        raise GcsTimeout(f"no matching message within {timeout_s:g} s")

    def wait_heartbeat(self, timeout_s: float = 5.0, *, predicate: Callable[[Message], bool] | None = None) -> Message:
        def match(m: Message) -> bool:
            return m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and (predicate is None or predicate(m))

        return self.wait_for(match, timeout_s)

    def wait_text(self, fragment: str | Callable[[str], bool], timeout_s: float, *, since: int = 0) -> str:
        """A whole STATUSTEXT containing ``fragment`` (or matching it, a predicate): among the
        texts from index ``since`` on (already received ones count), else the next to complete."""
        match = fragment if callable(fragment) else (lambda text: fragment in text)
        deadline = time.monotonic() + timeout_s
        checked = since
        while True:
            for _, text in self.texts[checked:]:
                if match(text):
                    return text
            checked = max(checked, len(self.texts))
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise GcsTimeout(f"no STATUSTEXT matching {fragment!r} within {timeout_s:g} s")
            self._receive_once(min(remaining, 0.2))

    # --- requests -------------------------------------------------------------------------------
    def command_long(self, command: int, *params: float, timeout_s: float = 2.0, retries: int = 3) -> Message:
        p = list(params) + [0.0] * (7 - len(params))
        for attempt in range(retries):
            self.send(mavlink.MAVLink_command_long_message(
                self.target_system, self.target_component, command, attempt, *p))
            try:
                return self.wait_for(
                    lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, timeout_s)
            except GcsTimeout:
                continue
        raise GcsTimeout(f"no COMMAND_ACK for command {command} after {retries} tries")

    def command_int(
        self, command: int, *, frame: int = mavlink.MAV_FRAME_GLOBAL_INT, params: tuple = (0, 0, 0, 0),
        x: int = 0, y: int = 0, z: float = 0.0, timeout_s: float = 2.0, retries: int = 3,
    ) -> Message:
        p = list(params) + [0.0] * (4 - len(params))
        for _ in range(retries):
            self.send(mavlink.MAVLink_command_int_message(
                self.target_system, self.target_component, frame, command, 0, 0, *p, x, y, z))
            try:
                return self.wait_for(
                    lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, timeout_s)
            except GcsTimeout:
                continue
        raise GcsTimeout(f"no COMMAND_ACK for command {command} after {retries} tries")

    def arm(self, *, force: bool = False) -> Message:
        return self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196 if force else 0)

    def disarm(self) -> Message:
        return self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)

    def set_mode(self, custom_mode: int) -> Message:
        return self.command_long(
            mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode)

    def goal_local_ned(self, north_m: float, east_m: float, depth_m: float | None = None) -> None:
        mask = 0b110111111000 | (mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE if depth_m is None else 0)
        self.send(mavlink.MAVLink_set_position_target_local_ned_message(
            0, self.target_system, self.target_component, mavlink.MAV_FRAME_LOCAL_NED, mask,
            north_m, east_m, depth_m or 0.0, 0, 0, 0, 0, 0, 0, 0, 0))

    def goal_global(self, lat_deg: float, lon_deg: float, depth_m: float | None = None) -> None:
        mask = 0b110111111000 | (mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE if depth_m is None else 0)
        self.send(mavlink.MAVLink_set_position_target_global_int_message(
            0, self.target_system, self.target_component, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mask,
            int(round(lat_deg * 1e7)), int(round(lon_deg * 1e7)), -(depth_m or 0.0), 0, 0, 0, 0, 0, 0, 0, 0))

    def param_read(self, name: str | None = None, index: int = -1, timeout_s: float = 2.0) -> Message:
        self.send(mavlink.MAVLink_param_request_read_message(
            self.target_system, self.target_component, (name or "").encode(), index))
        if name is not None:
            return self.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, timeout_s)
        return self.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_index == index, timeout_s)

    def param_set(self, name: str, value: float, param_type: int = mavlink.MAV_PARAM_TYPE_REAL32,
                  timeout_s: float = 2.0) -> Message:
        self.send(mavlink.MAVLink_param_set_message(
            self.target_system, self.target_component, name.encode(), value, param_type))
        return self.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, timeout_s)

    def param_list(self, timeout_s: float = 5.0) -> dict[int, Message]:
        self.send(mavlink.MAVLink_param_request_list_message(self.target_system, self.target_component))
        got: dict[int, Message] = {}
        count = None
        deadline = time.monotonic() + timeout_s
        while (count is None or len(got) < count) and (remaining := deadline - time.monotonic()) > 0:
            for msg in self._receive_once(min(remaining, 0.2)):
                if msg.get_type() == "PARAM_VALUE":
                    got[msg.param_index] = msg
                    count = msg.param_count
        if count is None or len(got) < count:
            raise GcsTimeout(f"parameter list incomplete: {len(got)} of {count}")
        return got

    # --- missions (the protocol's own ground-station machine over this socket) --------------------
    def mission_client(self) -> GcsMissionClient:
        return GcsMissionClient(target_system=self.target_system, target_component=self.target_component,
                                sysid=self.mav.srcSystem, compid=self.mav.srcComponent)

    def run_mission_operation(self, client: GcsMissionClient, first: Step, *, timeout_s: float = 60.0) -> OperationResult:
        """Drive ``client`` until its operation ends; cancelled (as TIMEOUT) after ``timeout_s``."""
        return self.session.run_mission(client, first, cap_s=timeout_s)

    def upload_mission(self, plan: MissionPlan, *, timeout_s: float = 60.0) -> OperationResult:
        client = self.mission_client()
        return self.run_mission_operation(client, client.upload(plan, now_s=time.monotonic()), timeout_s=timeout_s)

    def download_mission(self, *, timeout_s: float = 60.0) -> OperationResult:
        client = self.mission_client()
        return self.run_mission_operation(client, client.download(now_s=time.monotonic()), timeout_s=timeout_s)
