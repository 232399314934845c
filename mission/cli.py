"""``lauv-mission``: a ground-station command line for the LAUV autopilot (or any MAVLink vehicle).

    lauv-mission --connect udpout://127.0.0.1:PORT upload survey.plan
    lauv-mission --connect udpout://127.0.0.1:PORT download back.waypoints
    lauv-mission --connect udpin://127.0.0.1:14550 monitor --count 10
    lauv-mission --connect tcp://127.0.0.1:5760 upload survey.plan      # a vehicle's tcpin:// port
    lauv-mission --connect serial:///dev/ttyUSB0:57600 download back.plan

We are system 255, component 190 (MAV_COMP_ID_MISSIONPLANNER), a MAV_TYPE_GCS with a 1 Hz
HEARTBEAT. The vehicle is the first system whose component 1 sends a HEARTBEAT (or the one given by
``--target-system``). Missions use :class:`mission.mission_protocol.GcsMissionClient` (the same
protocol implementation the vehicle side uses), commands are COMMAND_LONG with a bounded number
of retries, each waiting for COMMAND_ACK.

Exit codes (also in ``--help``): 0 success, 1 other error (e.g. the link cannot be opened),
2 bad file or arguments (the message names the line or JSON path and the field), 3 refused by the
vehicle (the MAV_MISSION_* or MAV_RESULT_* name is printed), 4 timeout (no answer, or the vehicle
cancelled the transfer), 5 no vehicle (no HEARTBEAT within ``--heartbeat-timeout``), 6 signing
mismatch (the vehicle signs and we have no ``--signing-key``, or its frames fail our key's check),
130 interrupted.

Signing (``--signing-key FILE``, :mod:`mission.signing`, the same implementation the autopilot
uses): every frame we send is signed, and the vehicle's frames must carry a valid signature.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Literal

from pymavlink.dialects.v20 import common as mavlink

from mission.link_url import SerialUrl
from mission.mavlink_stream import MavlinkStreamLink, open_link
from mission.mavlink_udp import LinkUrl, LinkUrlError, MavlinkUdpLink, parse_link_url
from mission.mission_files import MissionFileError, PlanFile, read_mission_file, write_mission_file
from mission.mission_items import FRAME_GLOBAL, GeoPosition
from mission.mission_protocol import (
    CANCELLED,
    GCS_SYSID,
    MISSIONPLANNER_COMPID,
    GcsMissionClient,
    MissionTimeouts,
    OperationResult,
    Step,
    opaque_id_of,
)
from mission.param_files import name_problem, parse_param_value
from mission.signing import (
    Refusal,
    SigningKeyError,
    SigningState,
    describe_refusals,
    frame_is_signed,
    load_key_file,
)
from mission.statustext import StatustextAssembler

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_BAD_INPUT = 2
EXIT_REFUSED = 3
EXIT_TIMEOUT = 4
EXIT_NO_VEHICLE = 5
EXIT_SIGNING = 6
EXIT_INTERRUPTED = 130

VEHICLE_COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1
HEARTBEAT_PERIOD_S = 1.0
MONITOR_PERIOD_S = 0.5  # ~2 Hz refresh
LINK_LOST_S = 3.0
WARNING_HOLD_S = 10.0
ARM_FORCE_MAGIC = 21196
CONNECT_SCHEMES = ("udpout", "udpin", "tcp", "tcpout", "serial")  # --connect (mission/mavlink_stream.py: the last 3)
MODES = {"MANUAL": 19, "GUIDED": 4, "AUTO": 3, "SURFACE": 9}  # ArduSub custom modes
MODE_NAMES = {**{v: k for k, v in MODES.items()}, 0: "STABILIZE", 2: "ALT_HOLD", 16: "POSHOLD"}
MISSION_STATES = {0: "UNKNOWN", 1: "NO_MISSION", 2: "NOT_STARTED", 3: "ACTIVE", 4: "PAUSED", 5: "COMPLETE"}

Action = Literal["upload", "download", "clear", "arm", "disarm", "mode", "start", "monitor", "param"]
PARAM_ACTIONS = ("list", "get", "set", "save", "load")  # lauv-mission param ... (mission/param_cli.py)


@dataclass(frozen=True, kw_only=True)
class CliConfig:
    url: LinkUrl | SerialUrl
    action: Action
    file: Path | None = None
    mode_name: str | None = None
    force: bool = False
    target_system: int | None = None
    heartbeat_timeout_s: float = 3.0
    command_timeout_s: float = 1.5
    command_retries: int = 3
    count: int | None = None
    duration_s: float | None = None
    log_level: str = "WARNING"
    signing_key: bytes | None = field(default=None, repr=False)  # never printed
    param_action: str | None = None  # one of PARAM_ACTIONS
    param_name: str | None = None
    param_value: float | None = None

    def __post_init__(self) -> None:
        if self.action == "param":
            if self.param_action not in PARAM_ACTIONS:
                raise ValueError(f"param needs one of {', '.join(PARAM_ACTIONS)}, got {self.param_action!r}")
            if self.param_action in ("get", "set") and not self.param_name:
                raise ValueError(f"param {self.param_action} needs a NAME")
            if self.param_action == "set" and self.param_value is None:
                raise ValueError("param set needs a VALUE")
            if self.param_action in ("save", "load") and self.file is None:
                raise ValueError(f"param {self.param_action} needs a FILE")
        if self.action in ("upload", "download") and self.file is None:
            raise ValueError(f"{self.action} needs a FILE")
        if self.action == "mode" and self.mode_name not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode_name!r}")
        if self.target_system is not None and not 1 <= self.target_system <= 255:
            raise ValueError(f"--target-system must be in 1..255, got {self.target_system}")
        for name in ("heartbeat_timeout_s", "command_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be > 0, got {value}")
        if not 0 <= self.command_retries <= 20:
            raise ValueError(f"--command-retries must be in 0..20, got {self.command_retries}")
        if self.count is not None and self.count < 1:
            raise ValueError(f"--count must be >= 1, got {self.count}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"--duration must be > 0, got {self.duration_s}")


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
                 on_message: Callable[[mavlink.MAVLink_message, float], None] | None = None) -> None:
        self.link = link
        self.clock = clock
        self.target_system = target_system
        self.on_message = on_message
        # Whole STATUSTEXTs as they complete (long ones come in 50-character chunks), and who
        # wants them as they do (the monitor's status line).
        self.on_text: Callable[[int, str, float], None] | None = None
        self.next_heartbeat_s = -math.inf
        self.texts: list[tuple[int, str]] = []
        self.latest: dict[int, mavlink.MAVLink_message] = {}
        self._assembler = StatustextAssembler()

    def _keep_texts(self, texts, now_s: float) -> None:
        for t in texts:
            self.texts.append((t.severity, t.text))
            if self.on_text is not None:
                self.on_text(t.severity, t.text, now_s)

    def _heartbeat_if_due(self) -> None:
        now = self.clock()
        if now >= self.next_heartbeat_s:
            self.link.send(mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3))
            self.next_heartbeat_s = now + HEARTBEAT_PERIOD_S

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
        wait = max(0.0, min(until_s, self.next_heartbeat_s) - now)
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

    def request_home(self, config: CliConfig) -> GeoPosition | None:
        """The vehicle's HOME_POSITION (streamed or on MAV_CMD_REQUEST_MESSAGE), if it has one."""
        msg_id = mavlink.MAVLINK_MSG_ID_HOME_POSITION
        if msg_id not in self.latest:
            txn = CommandTransaction(target_system=self.target_system or 1, target_component=VEHICLE_COMPID,
                                     command=mavlink.MAV_CMD_REQUEST_MESSAGE, params=(msg_id, 0, 0, 0, 0, 0, 0),
                                     timeout_s=min(config.command_timeout_s, 1.0), retries=1)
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


# --- actions ------------------------------------------------------------------------------------------------------
def _finish_texts(session: Session, result: OperationResult, texts_from: int) -> list[str]:
    """The vehicle's warnings during the operation; after a refusal, wait a moment for the
    STATUSTEXT that explains it (it may trail the MISSION_ACK)."""
    if not result.ok and not result.timed_out:
        deadline = session.clock() + 0.3
        while session.clock() < deadline:
            session.pump(deadline)
    return session.vehicle_texts(texts_from)


def _mission_exit(result: OperationResult, what: str, err: IO[str], texts: list[str]) -> int:
    for text in texts:
        print(f"vehicle: {text}", file=err)
    if result.ok:
        return EXIT_OK
    if result.timed_out:
        print(f"{what} timed out: no answer from the vehicle ({result.detail})", file=err)
        if result.operation == "upload" and result.sent_all_items:
            print("every item was sent: the vehicle may have accepted the plan; check with 'download'", file=err)
        return EXIT_TIMEOUT
    if result.result == CANCELLED:
        print(f"{what} cancelled by the vehicle ({result.name}): the link dropped too many messages", file=err)
        return EXIT_TIMEOUT
    print(f"{what} refused by the vehicle: {result.name}", file=err)
    return EXIT_REFUSED


def _cap_s(items: int) -> float:
    # Generous: the protocol's own timeouts end a stalled transfer long before this.
    return 30.0 + 0.5 * items


def do_upload(session: Session, config: CliConfig, plan_file: PlanFile, out: IO[str], err: IO[str]) -> int:
    client = GcsMissionClient(target_system=session.target_system or 1, timeouts=MissionTimeouts())
    texts_from = len(session.texts)
    result = session.run_mission(client, client.upload(plan_file.plan, now_s=session.clock()),
                                 cap_s=_cap_s(len(plan_file.plan)))
    code = _mission_exit(result, "upload", err, _finish_texts(session, result, texts_from))
    if code == EXIT_OK:
        print(f"uploaded {len(plan_file.plan)} items to system {session.target_system} "
              f"(opaque_id 0x{result.opaque_id:08x})", file=out)
    return code


def do_download(session: Session, config: CliConfig, out: IO[str], err: IO[str]) -> int:
    assert config.file is not None
    home = session.request_home(config)
    client = GcsMissionClient(target_system=session.target_system or 1)
    texts_from = len(session.texts)
    result = session.run_mission(client, client.download(now_s=session.clock()), cap_s=_cap_s(1000))
    code = _mission_exit(result, "download", err, _finish_texts(session, result, texts_from))
    if code != EXIT_OK:
        return code
    assert result.plan is not None
    try:
        write_mission_file(config.file, result.plan, home)
    except OSError as exc:
        print(f"{config.file}: cannot write: {exc.strerror or exc}", file=err)
        return EXIT_ERROR
    print(f"downloaded {len(result.plan)} items from system {session.target_system} to {config.file} "
          f"(opaque_id 0x{result.opaque_id:08x}{', no home position' if home is None else ''})", file=out)
    return EXIT_OK


def do_clear(session: Session, config: CliConfig, out: IO[str], err: IO[str]) -> int:
    client = GcsMissionClient(target_system=session.target_system or 1)
    texts_from = len(session.texts)
    result = session.run_mission(client, client.clear(now_s=session.clock()), cap_s=_cap_s(0))
    code = _mission_exit(result, "clear", err, _finish_texts(session, result, texts_from))
    if code == EXIT_OK:
        print(f"cleared the mission on system {session.target_system}", file=out)
    return code


def _command(session: Session, config: CliConfig, command: int, params: tuple[float, ...], what: str,
             out: IO[str], err: IO[str]) -> int:
    txn = CommandTransaction(target_system=session.target_system or 1, target_component=VEHICLE_COMPID,
                             command=command, params=params, timeout_s=config.command_timeout_s,
                             retries=config.command_retries)
    texts_from = len(session.texts)
    result = session.run_command(txn)
    # STATUSTEXTs explain refusals (e.g. the pre-arm check); they may trail the ACK a little.
    deadline = session.clock() + (0.2 if result not in (None, mavlink.MAV_RESULT_ACCEPTED) else 0.0)
    while session.clock() < deadline:
        session.pump(deadline)
    for text in session.vehicle_texts(texts_from):
        print(f"vehicle: {text}", file=err)
    if result == mavlink.MAV_RESULT_ACCEPTED:
        print(f"{what}: accepted", file=out)
        return EXIT_OK
    if result is None:
        print(f"{what}: no COMMAND_ACK after {txn.attempts} attempt(s) of {config.command_timeout_s:g} s", file=err)
        return EXIT_TIMEOUT
    print(f"{what}: refused by the vehicle: {command_result_name(result)}", file=err)
    return EXIT_REFUSED


def do_arm(session, config, out, err) -> int:
    force = float(ARM_FORCE_MAGIC) if config.force else 0.0
    return _command(session, config, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1, force, 0, 0, 0, 0, 0), "arm", out, err)


def do_disarm(session, config, out, err) -> int:
    return _command(session, config, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (0, 0, 0, 0, 0, 0, 0), "disarm", out, err)


def do_mode(session, config, out, err) -> int:
    assert config.mode_name is not None
    number = MODES[config.mode_name]
    params = (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(number), 0, 0, 0, 0, 0)
    return _command(session, config, mavlink.MAV_CMD_DO_SET_MODE, params, f"mode {config.mode_name} ({number})", out, err)


def do_start(session, config, out, err) -> int:
    return _command(session, config, mavlink.MAV_CMD_MISSION_START, (0, 0, 0, 0, 0, 0, 0), "mission start", out, err)


# --- monitor ------------------------------------------------------------------------------------------------------
@dataclass
class StatusBoard:
    """The latest vehicle state, rendered as one status line."""

    target_system: int
    heartbeat: mavlink.MAVLink_message | None = None
    heartbeat_s: float = -math.inf
    position: mavlink.MAVLink_message | None = None
    estimator: mavlink.MAVLink_message | None = None
    current: mavlink.MAVLink_message | None = None
    nav: mavlink.MAVLink_message | None = None
    nav_s: float = -math.inf
    sys_status: mavlink.MAVLink_message | None = None
    warnings: list[tuple[float, str]] = field(default_factory=list)

    def update(self, msg: mavlink.MAVLink_message, now_s: float) -> None:
        if msg.get_srcSystem() != self.target_system:
            return
        msg_id = msg.get_msgId()
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT and msg.get_srcComponent() == VEHICLE_COMPID:
            self.heartbeat, self.heartbeat_s = msg, now_s
        elif msg_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            self.position = msg
        elif msg_id == mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS:
            self.estimator = msg
        elif msg_id == mavlink.MAVLINK_MSG_ID_MISSION_CURRENT:
            self.current = msg
        elif msg_id == mavlink.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT:
            self.nav, self.nav_s = msg, now_s
        elif msg_id == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            self.sys_status = msg
        # STATUSTEXT: whole texts come through add_text (Session.on_text), not chunk by chunk.

    def add_text(self, severity: int, text: str, now_s: float) -> None:
        if severity <= mavlink.MAV_SEVERITY_WARNING:
            self.warnings.append((now_s, text))
            del self.warnings[:-3]

    def line(self, now_s: float) -> str:
        parts = [f"sys {self.target_system}"]
        hb = self.heartbeat
        if hb is None:
            parts.append("no heartbeat")
        else:
            parts.append(MODE_NAMES.get(hb.custom_mode, f"mode {hb.custom_mode}"))
            parts.append("ARMED" if hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED else "disarmed")
        if self.position is not None:
            p = self.position
            acc = ""
            if self.estimator is not None and math.isfinite(self.estimator.pos_horiz_accuracy):
                acc = f" +-{self.estimator.pos_horiz_accuracy:.1f} m"
            parts.append(f"{p.lat / 1e7:.7f} {p.lon / 1e7:.7f}{acc} depth {0.0 - p.relative_alt / 1000.0:.1f} m")
        else:
            parts.append("no position")
        if self.current is not None:
            c = self.current
            state = MISSION_STATES.get(getattr(c, "mission_state", 0), "?")
            parts.append(f"item {c.seq}/{getattr(c, 'total', 0)} {state} id 0x{opaque_id_of(c):08x}")
        if self.nav is not None and now_s - self.nav_s < 3.0:
            parts.append(f"wp {self.nav.wp_dist} m")
        else:
            parts.append("wp --")
        parts.append(self._failsafes(now_s))
        return " | ".join(parts)

    def _failsafes(self, now_s: float) -> str:
        flags = []
        if self.heartbeat is not None and now_s - self.heartbeat_s > LINK_LOST_S:
            flags.append(f"LINK LOST {now_s - self.heartbeat_s:.0f} s")
        if self.heartbeat is not None and self.heartbeat.system_status >= mavlink.MAV_STATE_CRITICAL:
            flags.append(mavlink.enums["MAV_STATE"][self.heartbeat.system_status].name.removeprefix("MAV_STATE_"))
        s = self.sys_status
        if s is not None:
            bad = s.onboard_control_sensors_present & s.onboard_control_sensors_enabled & ~s.onboard_control_sensors_health
            names = [e.name.removeprefix("MAV_SYS_STATUS_").removeprefix("SENSOR_")
                     for bit, e in mavlink.enums["MAV_SYS_STATUS_SENSOR"].items() if bit & bad and bit < 2**31]
            if names:
                flags.append("unhealthy " + ",".join(names))
        flags += [f"! {text}" for t, text in self.warnings if now_s - t < WARNING_HOLD_S]
        return "; ".join(flags) if flags else "ok"


def do_monitor(session: Session, config: CliConfig, out: IO[str], err: IO[str]) -> int:
    assert session.target_system is not None
    board = StatusBoard(session.target_system)
    for msg in session.latest.values():
        board.update(msg, session.clock())
    session.on_message = board.update
    session.on_text = board.add_text
    tty = out.isatty()
    start = session.clock()
    next_line = start
    lines = 0
    try:
        while True:
            now = session.clock()
            if config.duration_s is not None and now - start >= config.duration_s:
                break
            if now >= next_line:
                text = board.line(now)
                if tty:
                    out.write("\r\x1b[2K" + text)
                else:
                    out.write(text + "\n")
                out.flush()
                lines += 1
                next_line += MONITOR_PERIOD_S
                if config.count is not None and lines >= config.count:
                    break
            end = next_line if config.duration_s is None else min(next_line, start + config.duration_s)
            session.pump(end)
    finally:
        if tty:
            out.write("\n")
    return EXIT_OK


# --- entry points -------------------------------------------------------------------------------------------------
EPILOG = """\
exit codes:
  0  success
  1  other error (e.g. the link cannot be opened)
  2  bad file or arguments (the message names the line / JSON path and the field)
  3  refused by the vehicle (the MAV_MISSION_* or MAV_RESULT_* name is printed)
  4  timeout: no answer, or the vehicle cancelled the transfer (MAV_MISSION_OPERATION_CANCELLED)
  5  no vehicle: no HEARTBEAT from component 1 within --heartbeat-timeout
  6  signing mismatch: the vehicle signs (MAVLink 2) and no --signing-key was given, or its
     frames fail the check of the key given (a wrong key, or a vehicle that does not sign)
  130 interrupted (a running transfer is cancelled first)

files: upload reads QGroundControl .plan or QGC WPL 110 (.waypoints/.txt), recognised by content;
download writes .plan for a .plan name and QGC WPL otherwise, with the vehicle's home in line 0 /
plannedHomePosition. WPL line 0 (home) is never uploaded.
parameters: param list | get NAME | set NAME VALUE | save FILE | load FILE. Files are MAVProxy's
.parm (NAME VALUE) or Mission Planner's .param (NAME,VALUE), '#' comments; a malformed file is
exit 2 with FILE:LINE and nothing is sent; load sets only what differs, reports unknown names and
refused values per line and exits 3 if there were any (4 if a set got no answer).
modes (ArduSub numbers): MANUAL 19, GUIDED 4, AUTO 3, SURFACE 9."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="lauv-mission", description="Upload, download and clear missions, command and monitor a MAVLink vehicle.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--connect", required=True, metavar="URL",
                   help="udpout://HOST:PORT (send to a vehicle listening there, e.g. the autopilot's udpin port), "
                        "udpin://HOST:PORT (listen for a vehicle sending to us; port 0 = any, printed on stderr), "
                        "tcp://HOST:PORT (connect to a vehicle's TCP port, e.g. the autopilot's tcpin or ArduPilot "
                        "SITL's 5760) or serial:///dev/DEVICE:BAUD (also ?baud=BAUD; default 57600)")
    p.add_argument("--allow-remote", action="store_true", help="allow non-loopback addresses")
    p.add_argument("--signing-key", type=Path, metavar="FILE",
                   help="sign with this MAVLink 2 key and accept only frames signed with it: a file of 32 raw bytes, "
                        "64 hex digits or 'passphrase:WORD' (MAVProxy's 'signing key WORD')")
    p.add_argument("--target-system", type=int, metavar="N", help="the vehicle's system id (default: the first seen)")
    p.add_argument("--heartbeat-timeout", type=float, default=3.0, metavar="S",
                   help="wait this long for the vehicle's HEARTBEAT (default 3 s)")
    p.add_argument("--command-timeout", type=float, default=1.5, metavar="S", help="per COMMAND_LONG attempt (1.5 s)")
    p.add_argument("--command-retries", type=int, default=3, metavar="N", help="COMMAND_LONG resends (3)")
    p.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    sub = p.add_subparsers(dest="action", required=True, metavar="COMMAND")
    up = sub.add_parser("upload", help="upload a .plan or QGC WPL file (replaces the vehicle's mission atomically)")
    up.add_argument("file", type=Path, metavar="FILE")
    down = sub.add_parser("download", help="download the mission to FILE (.plan -> JSON, else QGC WPL)")
    down.add_argument("file", type=Path, metavar="FILE")
    sub.add_parser("clear", help="clear the vehicle's mission")
    arm = sub.add_parser("arm", help="arm (MAV_CMD_COMPONENT_ARM_DISARM)")
    arm.add_argument("--force", action="store_true", help="skip the pre-arm checks (param2 = 21196)")
    sub.add_parser("disarm", help="disarm")
    mode = sub.add_parser("mode", help="set the mode (MAV_CMD_DO_SET_MODE, custom mode)")
    mode.add_argument("mode_name", metavar="NAME", type=str.upper, choices=list(MODES), help=", ".join(MODES))
    sub.add_parser("start", help="start the mission (MAV_CMD_MISSION_START)")
    mon = sub.add_parser("monitor", help="a live one-line status, refreshed at 2 Hz")
    mon.add_argument("--count", type=int, metavar="N", help="stop after N status lines")
    mon.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    par = sub.add_parser("param", help="list, get, set, save or load parameters (.parm / .param files)")
    psub = par.add_subparsers(dest="param_action", required=True, metavar="PARAM_COMMAND")
    psub.add_parser("list", help="print NAME VALUE for every parameter, in the vehicle's index order")
    pget = psub.add_parser("get", help="print one parameter")
    pget.add_argument("param_name", metavar="NAME", type=str.upper)
    pset = psub.add_parser("set", help="set one parameter (confirmed by the vehicle's PARAM_VALUE echo)")
    pset.add_argument("param_name", metavar="NAME", type=str.upper)
    pset.add_argument("param_value", metavar="VALUE", help="a number (0x... is hexadecimal)")
    psave = psub.add_parser("save", help="write every parameter to FILE (MAVProxy .parm: NAME VALUE)")
    psave.add_argument("file", type=Path, metavar="FILE")
    pload = psub.add_parser("load", help="set every parameter of FILE that differs from the vehicle's value")
    pload.add_argument("file", type=Path, metavar="FILE")
    return p


def _param_args(args: argparse.Namespace) -> dict:
    """CliConfig fields of ``param ...``; ValueError for a NAME or VALUE no vehicle can take."""
    if getattr(args, "action", None) != "param":
        return {}
    name = getattr(args, "param_name", None)
    if name is not None and (problem := name_problem(name)):
        raise ValueError(problem)
    text = getattr(args, "param_value", None)
    return {"param_action": args.param_action, "param_name": name,
            "param_value": parse_param_value(text) if text is not None else None}


def parse_config(argv: list[str] | None = None) -> CliConfig:
    parser = build_parser()
    args = parser.parse_args(argv)
    signing_key = None
    if args.signing_key is not None:
        try:
            signing_key = load_key_file(args.signing_key)
        except SigningKeyError as exc:
            parser.error(f"argument --signing-key: {exc}")  # exits 2
    try:
        url = parse_link_url(args.connect, schemes=CONNECT_SCHEMES, allow_remote=args.allow_remote)
        return CliConfig(
            url=url, action=args.action, file=getattr(args, "file", None), mode_name=getattr(args, "mode_name", None),
            force=getattr(args, "force", False), target_system=args.target_system,
            heartbeat_timeout_s=args.heartbeat_timeout, command_timeout_s=args.command_timeout,
            command_retries=args.command_retries, count=getattr(args, "count", None),
            duration_s=getattr(args, "duration", None), log_level=args.log_level, signing_key=signing_key,
            **_param_args(args),
        )
    except (LinkUrlError, ValueError) as exc:
        parser.error(str(exc))  # exits 2
        raise  # unreachable


def _load_for_upload(path: Path, err: IO[str]) -> PlanFile | None:
    try:
        plan_file = read_mission_file(path)
    except MissionFileError as exc:
        print(f"bad mission file: {exc}", file=err)
        return None
    extras = []
    if plan_file.fence_shapes:
        extras.append(f"{plan_file.fence_shapes} geofence shape(s)")
    if plan_file.rally_points:
        extras.append(f"{plan_file.rally_points} rally point(s)")
    if extras:
        print(f"bad mission file: {path}: has {' and '.join(extras)}, which this vehicle does not support "
              f"(FENCE and RALLY uploads are refused with MAV_MISSION_UNSUPPORTED); remove them and upload again",
              file=err)
        return None
    return plan_file


def main(config: CliConfig, *, out: IO[str] | None = None, err: IO[str] | None = None,
         clock: Callable[[], float] = time.monotonic) -> int:
    out = out or sys.stdout
    err = err or sys.stderr
    plan_file = None
    if config.action == "upload":
        assert config.file is not None
        plan_file = _load_for_upload(config.file, err)
        if plan_file is None:
            return EXIT_BAD_INPUT
    param_file = None
    if config.action == "param":
        from mission import param_cli  # noqa: PLC0415 - it imports this module

        if config.param_action == "load":  # a bad file is refused before anything is sent
            param_file = param_cli.load_param_file(config.file, err)
            if param_file is None:
                return EXIT_BAD_INPUT
    signing = SigningState(config.signing_key)
    try:
        link = open_link(config.url, sysid=GCS_SYSID, compid=MISSIONPLANNER_COMPID, clock=clock, signing=signing)
    except OSError as exc:
        print(f"cannot open {config.url}: {exc.strerror or exc}", file=err)
        return EXIT_ERROR
    with link:
        if config.url.scheme == "udpin":
            print(f"lauv-mission: listening on {link.local_url}", file=err, flush=True)
        session = Session(link, clock=clock, target_system=config.target_system)
        try:
            session.wait_for_vehicle(config.heartbeat_timeout_s)
        except NoVehicle as exc:
            if signing.counts.refused_total:
                print(f"signing mismatch: no vehicle frame passed the --signing-key check "
                      f"({describe_refusals(signing.counts)} frames refused): "
                      + ("the vehicle does not sign (it has no key, or another link); "
                         if signing.counts.refused_total == signing.counts.refused[Refusal.UNSIGNED]
                         else "a wrong key? ")
                      + "use the vehicle's key", file=err)
                return EXIT_SIGNING
            hint = (" (with --signing-key: a vehicle with another key never answers frames signed with this one)"
                    if signing.active else "")
            print(f"no vehicle: {exc}{hint}", file=err)
            return EXIT_NO_VEHICLE
        except KeyboardInterrupt:
            return EXIT_INTERRUPTED
        heartbeat = session.latest.get(mavlink.MAVLINK_MSG_ID_HEARTBEAT)
        if not signing.active and heartbeat is not None and frame_is_signed(heartbeat):
            # It would refuse every unsigned frame of ours: say so now instead of timing out.
            print(f"signing mismatch: system {session.target_system} signs its messages (MAVLink 2 signing) and "
                  "refuses unsigned ones; give its key with --signing-key FILE", file=err)
            return EXIT_SIGNING
        log.info("vehicle: system %d", session.target_system)
        try:
            if config.action == "upload":
                assert plan_file is not None
                return do_upload(session, config, plan_file, out, err)
            if config.action == "param":
                return param_cli.do_param(session, config, param_file, out, err)
            actions = {"download": do_download, "clear": do_clear, "arm": do_arm, "disarm": do_disarm,
                       "mode": do_mode, "start": do_start, "monitor": do_monitor}
            return actions[config.action](session, config, out, err)
        except KeyboardInterrupt:
            if config.action == "monitor":
                return EXIT_OK
            print("interrupted", file=err)
            return EXIT_INTERRUPTED


def cli(argv: list[str] | None = None) -> None:
    config = parse_config(argv)
    logging.basicConfig(level=config.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sys.exit(main(config))


if __name__ == "__main__":
    cli()
