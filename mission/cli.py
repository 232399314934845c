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
from mission.mavlink_stream import open_link
from mission.mavlink_udp import LinkUrl, LinkUrlError, parse_link_url
from mission.fence import FenceRefused, Geofence, RallyPlan
from mission.mission_files import MissionFileError, format_for_path, read_mission_file, write_mission_file
from mission.mission_items import (
    MISSION_TYPE_ALL,
    MISSION_TYPE_FENCE,
    MISSION_TYPE_MISSION,
    MISSION_TYPE_RALLY,
    MissionPlan,
)
from mission.mission_protocol import (
    CANCELLED,
    GCS_SYSID,
    MISSIONPLANNER_COMPID,
    GcsMissionClient,
    MissionTimeouts,
    OperationResult,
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
from mission.gcs_session import (  # noqa: F401  (CommandTransaction, command_result_name: public here too)
    VEHICLE_COMPID,
    CommandTransaction,
    NoVehicle,
    Session,
    command_result_name,
)

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_BAD_INPUT = 2
EXIT_REFUSED = 3
EXIT_TIMEOUT = 4
EXIT_NO_VEHICLE = 5
EXIT_SIGNING = 6
EXIT_INTERRUPTED = 130

MONITOR_PERIOD_S = 0.5  # ~2 Hz refresh
LINK_LOST_S = 3.0
WARNING_HOLD_S = 10.0
ARM_FORCE_MAGIC = 21196
CONNECT_SCHEMES = ("udpout", "udpin", "tcp", "tcpout", "serial")  # --connect (mission/mavlink_stream.py: the last 3)
MODES = {"MANUAL": 19, "GUIDED": 4, "AUTO": 3, "SURFACE": 9}  # ArduSub custom modes
MODE_NAMES = {**{v: k for k, v in MODES.items()}, 0: "STABILIZE", 2: "ALT_HOLD", 16: "POSHOLD"}
MISSION_STATES = {0: "UNKNOWN", 1: "NO_MISSION", 2: "NOT_STARTED", 3: "ACTIVE", 4: "PAUSED", 5: "COMPLETE"}

Action = Literal["upload", "download", "clear", "arm", "disarm", "mode", "start", "monitor", "param"]
# --type of upload / download / clear: which of the vehicle's plans (MAV_MISSION_TYPE).
PLAN_TYPES = {"mission": MISSION_TYPE_MISSION, "fence": MISSION_TYPE_FENCE, "rally": MISSION_TYPE_RALLY}
PLAN_TYPE_CHOICES = (*PLAN_TYPES, "all")
PLAN_WORDS = {MISSION_TYPE_MISSION: "mission", MISSION_TYPE_FENCE: "fence", MISSION_TYPE_RALLY: "rally points"}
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
    plan_type: str | None = None  # upload/download/clear --type (None: by the file, see _plans_for_upload)

    def __post_init__(self) -> None:
        if self.plan_type is not None and self.plan_type not in PLAN_TYPE_CHOICES:
            raise ValueError(f"--type must be one of {', '.join(PLAN_TYPE_CHOICES)}, got {self.plan_type!r}")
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


# --- the link session (mission/gcs_session.py) -------------------------------------------------------------------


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


def do_upload(session: Session, config: CliConfig, plans: list[MissionPlan], out: IO[str], err: IO[str]) -> int:
    """Each plan in turn (mission, fence, rally: QGroundControl's order), stopping at the first
    that does not go through: the vehicle keeps that one's previous plan, and the ones after it."""
    for plan in plans:
        client = GcsMissionClient(target_system=session.target_system or 1, timeouts=MissionTimeouts())
        texts_from = len(session.texts)
        result = session.run_mission(client, client.upload(plan, now_s=session.clock()), cap_s=_cap_s(len(plan)))
        what = "upload" if plan.mission_type == MISSION_TYPE_MISSION else f"{PLAN_WORDS[plan.mission_type]} upload"
        code = _mission_exit(result, what, err, _finish_texts(session, result, texts_from))
        if code != EXIT_OK:
            later = [PLAN_WORDS[p.mission_type] for p in plans[plans.index(plan) + 1:]]
            if later:
                print(f"not uploaded: {', '.join(later)}", file=err)
            return code
        if plan.mission_type == MISSION_TYPE_MISSION:
            print(f"uploaded {len(plan)} items to system {session.target_system} "
                  f"(opaque_id 0x{result.opaque_id:08x})", file=out)
        else:
            print(f"uploaded {PLAN_WORDS[plan.mission_type]}: {len(plan)} items to system {session.target_system} "
                  f"(opaque_id 0x{result.opaque_id:08x})", file=out)
    return EXIT_OK


def _download_types(config: CliConfig) -> list[int]:
    """--type, or by the file: a .plan holds all three plans (QGroundControl downloads all three
    into it), any other file the mission."""
    assert config.file is not None
    if config.plan_type in PLAN_TYPES:
        return [PLAN_TYPES[config.plan_type]]
    if config.plan_type == "all" or format_is_plan(config.file):
        return [MISSION_TYPE_MISSION, MISSION_TYPE_FENCE, MISSION_TYPE_RALLY]
    return [MISSION_TYPE_MISSION]


def format_is_plan(path: Path) -> bool:
    return format_for_path(path) == "plan"


def do_download(session: Session, config: CliConfig, out: IO[str], err: IO[str]) -> int:
    assert config.file is not None
    types = _download_types(config)
    if len(types) > 1 and not format_is_plan(config.file):
        print(f"{config.file}: a QGC WPL file holds one plan; --type all needs a .plan", file=err)
        return EXIT_BAD_INPUT
    home = session.request_home(config.command_timeout_s) if MISSION_TYPE_MISSION in types else None
    got: dict[int, OperationResult] = {}
    for mission_type in types:
        client = GcsMissionClient(target_system=session.target_system or 1)
        texts_from = len(session.texts)
        result = session.run_mission(client, client.download(now_s=session.clock(), mission_type=mission_type),
                                     cap_s=_cap_s(1000))
        what = "download" if mission_type == MISSION_TYPE_MISSION else f"{PLAN_WORDS[mission_type]} download"
        code = _mission_exit(result, what, err, _finish_texts(session, result, texts_from))
        if code != EXIT_OK:
            return code
        assert result.plan is not None
        got[mission_type] = result
    try:
        if format_is_plan(config.file):
            fence = rally = None
            try:
                if MISSION_TYPE_FENCE in got:
                    fence = Geofence.from_plan(got[MISSION_TYPE_FENCE].plan)
                if MISSION_TYPE_RALLY in got:
                    rally = RallyPlan.from_plan(got[MISSION_TYPE_RALLY].plan)
            except FenceRefused as exc:
                print(f"{config.file}: the vehicle's fence or rally items do not fit a .plan's sections "
                      f"({exc}); download them to a .waypoints file (--type fence / rally)", file=err)
                return EXIT_ERROR
            mission = got[MISSION_TYPE_MISSION].plan if MISSION_TYPE_MISSION in got else MissionPlan()
            write_mission_file(config.file, mission, home, fence=fence, rally=rally)
        else:
            (only,) = got.values()
            write_mission_file(config.file, only.plan, home)
    except OSError as exc:
        print(f"{config.file}: cannot write: {exc.strerror or exc}", file=err)
        return EXIT_ERROR
    for mission_type, result in got.items():
        if mission_type == MISSION_TYPE_MISSION:
            print(f"downloaded {len(result.plan)} items from system {session.target_system} to {config.file} "
                  f"(opaque_id 0x{result.opaque_id:08x}{', no home position' if home is None else ''})", file=out)
        else:
            print(f"downloaded {PLAN_WORDS[mission_type]}: {len(result.plan)} items from system "
                  f"{session.target_system} to {config.file} (opaque_id 0x{result.opaque_id:08x})", file=out)
    return EXIT_OK


def do_clear(session: Session, config: CliConfig, out: IO[str], err: IO[str]) -> int:
    mission_type = MISSION_TYPE_ALL if config.plan_type == "all" else PLAN_TYPES[config.plan_type or "mission"]
    client = GcsMissionClient(target_system=session.target_system or 1)
    texts_from = len(session.texts)
    result = session.run_mission(client, client.clear(now_s=session.clock(), mission_type=mission_type),
                                 cap_s=_cap_s(0))
    code = _mission_exit(result, "clear", err, _finish_texts(session, result, texts_from))
    if code == EXIT_OK:
        what = "mission, fence and rally points" if mission_type == MISSION_TYPE_ALL else PLAN_WORDS[mission_type]
        print(f"cleared the {what} on system {session.target_system}", file=out)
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
fences and rally points: --type fence|rally|mission|all on upload, download and clear. A .plan's
geoFence and rallyPoints sections are uploaded after its mission when they are not empty (--type
all: all three, an empty one clearing that plan, as QGroundControl does); a fence or rally WPL
file is MAVProxy's (fence save / fence load: no home line).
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
    up = sub.add_parser("upload", help="upload a .plan or QGC WPL file (replaces the vehicle's plans atomically)")
    up.add_argument("file", type=Path, metavar="FILE")
    up.add_argument("--type", dest="plan_type", choices=PLAN_TYPE_CHOICES,
                    help="which plan: mission, fence or rally (a WPL file's items are of that type; from a .plan, "
                         "that section), or all (a .plan's three sections, an empty one clearing that plan, as "
                         "QGroundControl does). Default: a WPL file is a mission; a .plan uploads its mission and "
                         "the fence and rally sections that are not empty")
    down = sub.add_parser("download", help="download to FILE (.plan -> JSON, else QGC WPL)")
    down.add_argument("file", type=Path, metavar="FILE")
    down.add_argument("--type", dest="plan_type", choices=PLAN_TYPE_CHOICES,
                      help="mission, fence, rally or all (.plan only). Default: a .plan gets all three, another "
                           "file the mission; a fence or rally WPL file has no home line (MAVProxy's fence save)")
    clear = sub.add_parser("clear", help="clear the vehicle's mission (--type: fence, rally or all)")
    clear.add_argument("--type", dest="plan_type", choices=PLAN_TYPE_CHOICES,
                       help="mission (default), fence, rally or all (MAV_MISSION_TYPE_ALL)")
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
            plan_type=getattr(args, "plan_type", None), **_param_args(args),
        )
    except (LinkUrlError, ValueError) as exc:
        parser.error(str(exc))  # exits 2
        raise  # unreachable


def _plans_for_upload(path: Path, plan_type: str | None, err: IO[str]) -> list[MissionPlan] | None:
    """The plans to upload, in QGroundControl's order (mission, fence, rally); None after a
    message if the file or the --type does not fit.

    A WPL file holds one plan: a mission (default; line 0 is home) or, with --type fence / rally,
    MAVProxy's fence / rally file (no home line). A .plan holds three: by default its mission
    and the fence / rally sections that have something (an empty section leaves the vehicle's
    plan alone: an old mission file must not silently remove a fence); --type all sends all
    three, an empty section clearing that plan, as QGroundControl's upload does."""
    mission_type = PLAN_TYPES.get(plan_type or "mission", MISSION_TYPE_MISSION)
    try:
        plan_file = read_mission_file(path, mission_type=mission_type)
    except MissionFileError as exc:
        print(f"bad mission file: {exc}", file=err)
        return None
    if plan_file.format == "wpl":
        if plan_type == "all":
            print(f"bad mission file: {path}: a QGC WPL file holds one plan; give --type mission, fence or rally",
                  file=err)
            return None
        return [plan_file.plan]
    sections = {MISSION_TYPE_MISSION: plan_file.plan, MISSION_TYPE_FENCE: plan_file.fence.to_plan(),
                MISSION_TYPE_RALLY: plan_file.rally.to_plan()}
    if plan_type in PLAN_TYPES:
        return [sections[PLAN_TYPES[plan_type]]]
    if plan_type == "all":
        return list(sections.values())
    return [plan for t, plan in sections.items() if t == MISSION_TYPE_MISSION or len(plan)]


def main(config: CliConfig, *, out: IO[str] | None = None, err: IO[str] | None = None,
         clock: Callable[[], float] = time.monotonic) -> int:
    out = out or sys.stdout
    err = err or sys.stderr
    plans = None
    if config.action == "upload":
        assert config.file is not None
        plans = _plans_for_upload(config.file, config.plan_type, err)
        if plans is None:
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
                assert plans is not None
                return do_upload(session, config, plans, out, err)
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
