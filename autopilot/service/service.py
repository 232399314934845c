"""The asyncio wiring of ``lauv-autopilot``: links, the lockstep loop, telemetry and failsafes.

One event loop runs everything:

- the simulator link: every sensor frame is handled in its datagram callback (decode, filter,
  guidance, next actuator frame sent at once), so under lockstep the simulation runs as fast as
  the two processes allow, and every frame boundary is a point where ground-station datagrams
  get handled too (nothing blocks the loop for longer than one frame; planning is synchronous,
  milliseconds on the built-in maps, and so happens at a frame boundary, which keeps lockstep
  runs deterministic; ground-station goals are rate-limited, see below);
- a 10 ms wall-clock tick: retransmission of an unanswered frame (``retransmit_s``), keep-alive
  resends while holding or while the simulator is lost (``keepalive_s``), watchdogs (credited
  with the loop's own stalls), telemetry streams, paced PARAM_REQUEST_LIST transfers, peer
  expiry and tlog flushes.

Ground-station datagrams do bounded work (issue 11): at most MAX_FRAMES_PER_DATAGRAM frames are
parsed, and no more than the peer's frame budget (good and bad frames alike) has left; the
messages are queued per peer and handled by _serve_requests, once per loop iteration,
round-robin with a budget per peer and per pass; PARAM_REQUEST_LIST only starts (or extends)
the peer's one list transfer; GUIDED goals are planned at most once per
:class:`~autopilot.service.navigator.GoalPacing` interval, the latest winning; an address takes a
peer slot once it sent a well-formed message, and a full table evicts its least recently heard
peer.

Missions: :class:`mission.mission_protocol.VehicleMissionServer` is the vehicle's end of the
mission protocol (wired as ``docs/missions.md`` says): ground-station messages in its
``HANDLED_MSG_IDS`` go to it instead of :class:`GcsProtocol`, its replies go to the peer the
transfer belongs to, it is polled from the wall-clock tick; an accepted plan is written to
``<state-dir>/mission.plan`` (temporary file, fsync, ``os.replace``, directory fsync) BEFORE its
MISSION_ACK leaves, reloaded at start, and handed to the navigator's mission executor, which
flies it in AUTO (:mod:`autopilot.mission_executor`); its events become MISSION_ITEM_REACHED,
MISSION_CURRENT and STATUSTEXT broadcasts. The same server stores the FENCE and RALLY plans
(``<state-dir>/fence.waypoints`` / ``rally.waypoints``, persisted the same way); their models are
:attr:`AutopilotService.geofence` / :attr:`AutopilotService.rally` (``fence_version``,
``add_fence_listener``) for the safety envelope.

State files at start (``params.json``, ``mission.plan``): temporaries of an interrupted save are
removed; a file that cannot be read or parsed is moved aside to ``<name>.corrupt-<UTC time>``
(:mod:`autopilot.service.state_files`) and the service starts without it (parameter defaults, no
mission), so the next save writes a new file and never the operator's old one; a stored
parameter value that is refused falls back to its default. Nothing in a state file stops the
start. Each such problem is logged and becomes a start-up notice: a STATUSTEXT sent to every
ground station on its first GCS HEARTBEAT (one that connects later gets them then too), because
at start nobody is listening yet.

Idle hold (lockstep only): when the vehicle floats at rest at the surface with a complete
surface fix and nothing is commanded (:meth:`Navigator.idle`), the autopilot stops advancing
simulation time: it keeps resending the last frame (same counter, which the simulator answers
without stepping, so the link stays watched) and resumes on the first command that changes
what the vehicle does. A ground-station-driven run (arm, GUIDED, goal) is thereby deterministic
in simulation time: those commands all land on the same frame whatever the wall-clock timing.
"""

from __future__ import annotations

import asyncio
import glob
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import replace

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from autopilot.envelope import (
    FENCE_TYPE_ALT_MIN,
    FENCE_TYPE_CIRCLE,
    EnvelopeAction,
    EnvelopeEvent,
    EnvelopeInput,
    EnvelopeMonitor,
    EventKind,
    Limit,
    planning_margin_m,
)
from autopilot.mission_executor import CurrentChanged, ItemReached, MissionState, Notice, StateChanged
from autopilot.service import telemetry, tuning
from autopilot.service.commander import Commander, Mode, Outcome
from autopilot.service.config import ServiceConfig
from autopilot.service.failsafe import GcsLossAction, LinkEvent, LinkState, Watchdog, gcs_loss_action
from autopilot.service.gcs_protocol import GcsProtocol, Replies
from autopilot.service.links import Address, DatagramEndpoint, LinkUrl, bind_host_for, open_endpoint
from autopilot.service.mavlink_peer import MavlinkPeer
from autopilot.service.navigator import ZERO_COMMAND, ActiveRoute, GoalRefused, ManualInput, Navigator
from autopilot.service.params import ParamListTransfer, ParamProtocol, ParamStore, ParamTable
from autopilot.service.state_files import fsync_directory, move_aside, remove_stale_temporaries
from autopilot.service.ratelimit import RateLimitedLog, TokenBucket
from autopilot.service.sim_link import FrameKind, Received, SimSession
from autopilot.service.stream_links import SerialEndpoint, StreamConnection, TcpServerEndpoint
from autopilot.service.streams import StreamScheduler
from autopilot.service.replay_log import ReplayRecorder
from autopilot.service.tlog import TlogWriter
from autopilot.service.vehicle_signing import VehicleSigning
from autopilot.service.vehicle_state import SensorHealth, VehicleState
from mission.bathymetry import BathymetryMap
from mission.fence_geometry import LocalGeofence
from mission.flight_profile import profile_for
from mission.fence import FenceValidator, Geofence, RallyPlan, RallyValidator
from mission.link_url import SerialUrl
from mission.mission_files import MissionFileError, read_mission_file, write_mission_file
from mission.mission_items import (
    FRAME_GLOBAL,
    MISSION_TYPE_FENCE,
    MISSION_TYPE_MISSION,
    MISSION_TYPE_RALLY,
    GeoPosition,
    MissionPlan,
    MissionValidator,
    VehicleLimits,
)
from mission.mission_protocol import PlanAccepted, Step, UploadFailed, VehicleMissionServer
from mission.signing import SigningState
from mission.vehicle_interface import ActuatorCommand

from telemetry import adapters as zenoh_adapters
from telemetry.keys import FENCE, HEALTH, MISSION, NAV, PARTICLES, ROUTE, SETPOINT, SONAR
from telemetry.publisher import TelemetryConnectError, TelemetryPublisher

log = logging.getLogger(__name__)

TICK_S = 0.01
POWER_ACTION_DELAY_S = 0.3
EXIT_REBOOT = 75  # main()'s status for "start me again": the CLI re-executes itself (autopilot/__main__.py)  # wall time between a reboot/shutdown ACK and the act (lets the ACK out)
TLOG_FLUSH_S = 1.0
GPS_FRESH_S = 1.0  # simulation time
SONAR_FRESH_S = 5.0  # simulation time
INT16_UNUSED = 32767  # MANUAL_CONTROL: axis not used
MISSION_FILE = "mission.plan"  # in the state directory (QGroundControl .plan JSON)
# FENCE and RALLY plans: QGC WPL 110 without a home line (MAVProxy's `fence save` / `rally save`
# form), which keeps every wire field of every item, so a plan reloaded after a restart downloads
# exactly as it was uploaded, in whatever frame the ground station chose (a .plan's geoFence
# section keeps shapes, not frames or groups).
FENCE_FILE = "fence.waypoints"
RALLY_FILE = "rally.waypoints"
PLAN_NOUNS = {MISSION_TYPE_MISSION: "Mission", MISSION_TYPE_FENCE: "Fence", MISSION_TYPE_RALLY: "Rally"}
PARAMS_FILE = "params.json"  # in the state directory (autopilot.service.params.ParamStore)
MAX_REFUSAL_NOTICES = 10  # stored values refused at start, one STATUSTEXT each; the rest summed up
MISSION_MAX_ITEMS = 1000
# 1000 items as the service writes them are about 0.5 MB; a stored file far larger is not ours.
MISSION_FILE_MAX_BYTES = 4 << 20
MISSION_MAX_DEPTH_M = 100.0
MISSION_MAX_SPEED_M_S = 1.6  # full thrust (GUID_SPEED's range)
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
# Bounded work per ground-station datagram and per peer (issue 11: one 64 KB datagram held 4,679
# PARAM_REQUEST_LISTs and stalled the loop for seconds). A real GCS sends a few frames per
# datagram and tens per second; the rest is parsed no further, counted and logged rate-limited.
MAX_FRAMES_PER_DATAGRAM = 32
PEER_FRAMES_PER_S = 500.0  # sustained, per peer (TokenBucket)
PEER_FRAMES_BURST = 200.0
# PARAM_REQUEST_LIST is answered from the tick, paced (ArduPilot streams the list from its
# update loop too): per peer and in total per 10 ms tick, round-robin over the peers, so a
# ~20-value list takes ~40 ms and no station's list can delay another's by more than a tick.
PARAM_VALUES_PER_PEER_PER_TICK = 5
PARAM_VALUES_PER_TICK = 40
# A tick later than this is the loop's own stall (a long callback), not link silence: the
# watchdogs are credited with it (failsafe.Watchdog.excuse). Scheduling jitter stays below it.
STALL_THRESHOLD_S = 0.1
# Ground-station requests are queued per peer by the datagram callback (which only parses, and
# no further than the peer's frame budget) and served by _serve_requests, scheduled once per
# event-loop iteration: round-robin over the peers with something queued, at most
# REQUESTS_PER_PEER_PER_PASS each and REQUESTS_PER_PASS in all, then the loop's I/O (simulator
# frames, other stations' datagrams) runs again. A flooding station's backlog therefore delays
# another station's request by at most one pass (~REQUESTS_PER_PASS handlers, a few ms), never
# by the flood's length. A queue holds at most PEER_INBOX_MAX (the frame budget's burst: what the
# budget admits at once always fits); beyond that it is dropped and counted.
REQUESTS_PER_PEER_PER_PASS = 8
REQUESTS_PER_PASS = 32
PEER_INBOX_MAX = int(PEER_FRAMES_BURST)


class GcsPeer:
    """A ground station on one link: parser/packer plus its own stream intervals."""

    def __init__(self, link: GcsLink, address: Address, sysid: int, now_s: float, *, fixed: bool,
                 param_count: int, clock_s: Callable[[], float] = time.monotonic,
                 signing: SigningState | None = None) -> None:
        self.link = link
        self.address = address
        self.mav = MavlinkPeer(link_name=str(link.url), address=address, sysid=sysid, signing=signing,
                               secure=link.secure, link_id=link.link_id, stream=link.stream)
        self.created_s = now_s  # a TCP connection is a peer before it is heard (expiry counts from here)
        self.streams = StreamScheduler(now_s)
        self.param_list = ParamListTransfer(param_count)  # at most one list in flight per peer
        self.frame_budget = TokenBucket(rate_per_s=PEER_FRAMES_PER_S, burst=PEER_FRAMES_BURST, clock_s=clock_s)
        self.dropped_frames = 0  # over MAX_FRAMES_PER_DATAGRAM or the frame budget
        self.fixed = fixed  # udpout / serial: the configured peer, never expires
        self.told_notices = False  # the start-up notices went to it (on its first GCS HEARTBEAT)
        self.inbox: deque[mavlink.MAVLink_message] = deque()  # parsed, admitted, not yet handled

    def __repr__(self) -> str:
        return f"GcsPeer({self.link.url} <-> {self.address[0]}:{self.address[1]})"


class GcsLink:
    def __init__(self, url: LinkUrl | SerialUrl, endpoint: DatagramEndpoint | TcpServerEndpoint | SerialEndpoint, *,
                 secure: bool = False, link_id: int = 0) -> None:
        self.url = url
        self.endpoint = endpoint
        # tcpin / serial: a byte stream per peer (stream_links), parsed statefully, read with backpressure
        self.stream = url.scheme in ("tcpin", "serial")
        self.secure = secure  # --secure-gcs: SETUP_SIGNING and unsigned frames accepted (vehicle_signing)
        self.link_id = link_id  # our signing link_id on it
        self.peers: dict[Address, GcsPeer] = {}


class AutopilotService:
    """The autopilot process: construct, ``await run(stop)``."""

    def __init__(
        self,
        config: ServiceConfig,
        bathymetry: BathymetryMap,
        *,
        monotonic_s: Callable[[], float] = time.monotonic,
        unix_s: Callable[[], float] = time.time,
        on_ready: Callable[[str], None] | None = None,
        zenoh_pub: TelemetryPublisher | None = None,
    ) -> None:
        self.config = config
        # Zenoh telemetry (docs/telemetry.md); "telemetry" in this package is the MAVLink one.
        self.zenoh_pub = zenoh_pub or TelemetryPublisher.disabled(system_id=config.sysid, role="autopilot")
        self._published_route_id: int | None = None
        self._published_fence_key: tuple | None = None
        self.map = bathymetry
        self._now = monotonic_s
        self._unix = unix_s
        self._on_ready = on_ready or (lambda line: print(line, flush=True))
        self.sysid = config.sysid
        self._ratelog = RateLimitedLog(log)
        # Problems found in the state files at start: (MAV_SEVERITY, text) for every ground station.
        self._notices: list[tuple[int, str]] = []
        # Parameters: stored values, then command-line overrides; validated by the components.
        self._store = ParamStore(config.state_dir / PARAMS_FILE, unix_s=unix_s)
        loaded = self._store.load()
        if (text := loaded.text(PARAMS_FILE)) is not None:
            self._notices.append((mavlink.MAV_SEVERITY_CRITICAL, text))
        self.params = ParamTable(
            tuning.param_specs(bathymetry),
            validate=tuning.validator(bathymetry),
            stored=loaded.values,
            overrides=config.param_overrides(),  # a bad one raises ValueError: main() reports it
        )
        refused = self.params.refused_stored
        self._notices.extend((mavlink.MAV_SEVERITY_WARNING, r.text()) for r in refused[:MAX_REFUSAL_NOTICES])
        if len(refused) > MAX_REFUSAL_NOTICES:
            self._notices.append((mavlink.MAV_SEVERITY_WARNING, f"... and {len(refused) - MAX_REFUSAL_NOTICES} "
                                                                f"more stored parameters refused (see the log)"))
        self.params.add_listener(self._on_param)
        self._param_protocol = ParamProtocol(self.params, self._store)
        seed_seq = np.random.SeedSequence(config.seed)
        log.info("random seed %s", config.seed if config.seed is not None else f"entropy {seed_seq.entropy}")
        self.navigator = Navigator(bathymetry, self.params, np.random.default_rng(seed_seq))
        # The safety envelope (autopilot.envelope, docs/autopilot.md "Safety envelope"): judged on
        # every sensor frame (the cloud's rules at most every 0.2 s of simulation time).
        self.envelope = EnvelopeMonitor(tuning.envelope_params(self.params.values()), bathymetry=bathymetry)
        self._fence_override: LocalGeofence | None = None  # set_local_geofence (tests, until uploads set self.geofence)
        self._fence_source: object = None  # the uploaded fence object last converted ...
        self._uploaded_local: LocalGeofence | None = None  # ... and what it converted to
        self._fence_key: tuple | None = None
        self._planning_fence: LocalGeofence | None = None
        self._armed_since_s: float | None = None  # simulation time of arming (ENV_MAX_TIME)
        self.commander = Commander()
        self.session = SimSession(sysid=self.sysid, lockstep=config.lockstep)
        self.protocol = GcsProtocol(self, self._param_protocol)
        self.state = VehicleState(sysid=self.sysid)
        now = self._now()
        self._sim_watchdog = Watchdog(self.params["FS_SIM_TIMEOUT"], start_s=now, lost_when_never_heard=True)
        self._gcs_watchdog = Watchdog(self.params["FS_GCS_TIMEOUT"], start_s=now, lost_when_never_heard=False)
        self._text_bucket = TokenBucket(rate_per_s=5.0, burst=20.0, clock_s=monotonic_s)
        self._text_id = 0
        self._manual: ManualInput | None = None
        self._holding = False
        self._compass_ok = False
        self._last_sim_send_s = -math.inf
        self._last_frame_wall_s = -math.inf
        self._last_flush_s = now
        self._ready = False
        self._sim_endpoint: DatagramEndpoint | None = None
        self._sim_addr: Address = (config.sim.ip, config.sim.port)
        self._links: list[GcsLink] = []
        self._last_tick_s: float | None = None  # for measuring the loop's own stalls
        self._stop_event: asyncio.Event | None = None
        # "reboot" / "shutdown" asked by PREFLIGHT_REBOOT_SHUTDOWN; main() acts on it after run().
        self.power_request: str | None = None
        self._param_rr = 0  # round-robin start over the peers sending a parameter list
        self._serve_rr = 0  # round-robin start over the peers with queued requests
        self._serve_scheduled = False  # a _serve_requests pass is due in the next loop iteration
        # MAVLink signing: one state for every ground-station peer (a bad key file raised earlier).
        self.signing = VehicleSigning(state_dir=config.state_dir, key=config.signing_key,
                                      key_source=config.signing_key_source, require=config.require_signing,
                                      gcs_urls=(*config.gcs, *config.secure_gcs), unix_s=unix_s,
                                      monotonic_s=monotonic_s)
        self._notices.extend(self.signing.notices)
        tlog_path = config.tlog_path or config.state_dir / time.strftime("lauv-autopilot-%Y%m%d-%H%M%S.tlog")
        self.tlog = TlogWriter(tlog_path, clock_s=unix_s)
        # What a replay needs beyond the messages (seed, map, parameters): tlog-only records, first.
        self._replay_log = ReplayRecorder(self.tlog, sysid=self.sysid)
        self._replay_log.start(seed_sequence=seed_seq, map_spec=config.map_spec, bathymetry=bathymetry,
                               lockstep=config.lockstep, params=self.params)
        # Missions (docs/missions.md, "Integrating into the autopilot service"); FENCE and RALLY
        # plans are stored by the same server, each its own atomic, persisted plan.
        self.missions = VehicleMissionServer(validator=self._mission_validator(), sysid=self.sysid, compid=1,
                                             on_plan_accepted=self._persist_plan,
                                             fence_validator=self._fence_validator(),
                                             rally_validator=self._rally_validator())
        self._mission_path = config.state_dir / MISSION_FILE
        self._plan_paths = {MISSION_TYPE_MISSION: self._mission_path, MISSION_TYPE_FENCE: config.state_dir / FENCE_FILE,
                            MISSION_TYPE_RALLY: config.state_dir / RALLY_FILE}
        self._mission_unsavable: str | None = None  # why saving would overwrite a file we must keep
        self._plan_unsavable: dict[int, str] = {}  # the same for FENCE / RALLY
        # The accepted fence and rally points as models, for the rest of the autopilot (the safety
        # envelope): None when there is none. fence_version counts changes of either; listeners
        # are called (no arguments) after each change, on the event loop.
        self.geofence: Geofence | None = None
        self.rally: RallyPlan | None = None
        self.fence_version = 0
        self._fence_listeners: list[Callable[[], None]] = []
        self._load_stored_mission()
        for mission_type in (MISSION_TYPE_FENCE, MISSION_TYPE_RALLY):
            self._load_stored_plan(mission_type)

    # --- lifecycle --------------------------------------------------------------------------
    async def start(self) -> None:
        sim = self.config.sim
        self._sim_endpoint = await open_endpoint("sim", bind_host_for(sim), 0, self._on_sim_datagram)
        now = self._now()
        links = [(url, False) for url in self.config.gcs] + [(url, True) for url in self.config.secure_gcs]
        for link_id, (url, secure) in enumerate(links):
            if url.scheme in ("tcpin", "serial"):
                self._links.append(await self._open_stream_link(url, secure=secure, link_id=link_id))
                continue
            link_box: list[GcsLink] = []
            endpoint = await open_endpoint(
                str(url),
                bind_host_for(url),
                url.port if url.scheme == "udpin" else 0,
                lambda data, addr, box=link_box: self._on_gcs_datagram(box[0], data, addr),
            )
            bound = url.with_port(endpoint.local_port) if url.scheme == "udpin" else url
            link = GcsLink(bound, endpoint, secure=secure, link_id=link_id)
            link_box.append(link)
            if url.scheme == "udpout":
                addr = (url.ip, url.port)
                link.peers[addr] = self._new_peer(link, addr, now, fixed=True)
            self._links.append(link)
        log.info(
            "map %s, sysid %d, %s, tlog %s, sim %s, gcs %s",
            self.map.name, self.sysid, "lockstep" if self.config.lockstep else "realtime", self.tlog.path,
            sim, ", ".join(str(link.url) for link in self._links),
        )
        # Frame 1 (zero command, depth 0) starts the simulation; its reply is the first frame.
        self._send_command(self.navigator.command, time_usec=0)

    @property
    def gcs_urls(self) -> list[LinkUrl]:
        return [link.url for link in self._links]

    def ready_line(self) -> str:
        gcs = ",".join(str(link.url) for link in self._links if not link.secure)
        secure = ",".join(str(link.url) for link in self._links if link.secure)
        return f"LAUV-AUTOPILOT READY gcs={gcs} sim={self.config.sim} sysid={self.sysid}" + (
            f" secure={secure}" if secure else "")

    async def run(self, stop: asyncio.Event) -> None:
        self._stop_event = stop  # PREFLIGHT_REBOOT_SHUTDOWN ends the run through it
        await self.start()
        try:
            while not stop.is_set():
                self._tick()
                try:
                    await asyncio.wait_for(stop.wait(), TICK_S)
                except asyncio.TimeoutError:
                    pass
        finally:
            self.close()

    def close(self) -> None:
        for link in self._links:
            link.endpoint.close()
        if self._sim_endpoint is not None:
            self._sim_endpoint.close()
        self.signing.close()
        self.tlog.close()

    # --- simulator link -----------------------------------------------------------------------
    def _send_sim(self, data: bytes) -> None:
        assert self._sim_endpoint is not None
        self._sim_endpoint.send(data, self._sim_addr)
        self.tlog.write(data)
        self._last_sim_send_s = self._now()

    def _send_command(self, cmd: ActuatorCommand, *, time_usec: int) -> None:
        if not all(math.isfinite(v) for v in (cmd.thrust_n, cmd.yaw_torque_n_m, cmd.depth_cmd_m)):
            # A bug upstream must not stall lockstep (a refused frame is never answered).
            self._ratelog(logging.ERROR, "nan-command", "non-finite command %s: sending zero thrust", cmd)
            cmd = ZERO_COMMAND
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.commander.armed else 0)
        self._send_sim(self.session.command(cmd, time_usec=time_usec, base_mode=base))

    def _on_sim_datagram(self, data: bytes, addr: Address) -> None:
        if addr[1] != self._sim_addr[1] or addr[0] != self._sim_addr[0]:
            self._ratelog(logging.WARNING, "sim-stranger", "ignoring datagram on the simulator link from %s", addr)
            return
        rx = self.session.receive(data)
        for msg in rx.messages:
            self.tlog.write_message(msg)
        if rx.errors:
            self.state.comm_errors += len(rx.errors)
            self._ratelog(logging.WARNING, "sim-malformed", "malformed simulator datagram: %s", "; ".join(rx.errors))
        if rx.kind is FrameKind.MALFORMED:
            return
        now = self._now()
        self._last_frame_wall_s = now
        if self._sim_watchdog.heard(now) is LinkEvent.RESTORED:
            self._sim_restored()
        if rx.kind is FrameKind.DUPLICATE:
            return
        if rx.kind is FrameKind.RESTART:
            # The simulated world started over (the vehicle is back at its start, at the
            # surface): a route planned in the old one must not be flown on.
            log.warning("simulator restarted (time went back to %.3f s)", rx.time_usec / 1e6)
            self.commander.force_mode(Mode.SURFACE)
            self.navigator.clear_goal()
            self.navigator.restart()
            self._text(mavlink.MAV_SEVERITY_WARNING, "Simulator restarted: SURFACE, surface fix again")
        self._on_frame(rx, now)

    def _on_frame(self, rx: Received, now: float) -> None:
        assert rx.sample is not None
        st = self.state
        st.sim_time_us = rx.time_usec
        st.sim_frames = self.session.frames
        st.sim_retransmissions = self.session.retransmissions
        if rx.distance is not None:
            st.sonar_min_cm = int(rx.distance.min_distance)
            st.sonar_max_cm = int(rx.distance.max_distance)
            st.sonar_covariance = int(rx.distance.covariance)
        if rx.sensor is not None:
            st.pressure_hpa = float(rx.sensor.abs_pressure)
            st.temperature_c = float(rx.sensor.temperature)
        self._compass_ok = math.isfinite(rx.compass_theta_rad)
        try:
            cmd = self.navigator.on_frame(
                rx.sample,
                rx.compass_theta_rad,
                mode=self.commander.mode,
                armed=self.commander.armed,
                manual=self._manual,
                wall_time_s=now,
            )
        except Exception:  # the frame must still be answered, or lockstep stops for good
            self._ratelog(logging.ERROR, "frame-error", "error handling the sensor frame at %.3f s: zero thrust",
                          rx.time_usec / 1e6)
            log.debug("traceback", exc_info=True)
            cmd = ZERO_COMMAND
        self._after_decision()
        surfacing = self.navigator.take_surface_request()
        if surfacing is not None:  # FS_NAV_ACTION 1: the filter diverged (its notice went out above)
            log.error("navigation diverged: failsafe SURFACE")
            self._failsafe_surface(surfacing)
            cmd = self.navigator.redecide(mode=self.commander.mode, armed=self.commander.armed, manual=self._manual,
                                          wall_time_s=now)
            self._after_decision()
        if self._check_envelope(rx.sample):  # a breach acted: this frame's command changes
            cmd = self.navigator.redecide(mode=self.commander.mode, armed=self.commander.armed, manual=self._manual,
                                          wall_time_s=now)
            self._after_decision()
        self._publish_frame(rx)
        if not self._ready:
            self._ready = True
            self._on_ready(self.ready_line())
        if self.config.lockstep and self.navigator.idle():
            if not self._holding:
                log.info("idle at the surface: holding simulation time at %.1f s", rx.time_usec / 1e6)
            self._holding = True
            return
        self._holding = False
        self._send_command(cmd, time_usec=rx.time_usec)

    def _after_decision(self) -> None:
        # Per frame only the notices; the telemetry record is refreshed by the tick and on
        # request (it costs an estimate, and frames come much faster than telemetry goes out).
        for severity, text in self.navigator.drain_notices():
            self._text(severity, text)
        self._drain_mission_events()

    def _wake(self) -> None:
        """Something a GCS did may change the command: re-decide on the held frame."""
        if not self._holding:
            return
        cmd = self.navigator.redecide(
            mode=self.commander.mode, armed=self.commander.armed, manual=self._manual, wall_time_s=self._now()
        )
        self._after_decision()
        if not self.navigator.idle():
            self._holding = False
            log.info("resuming simulation at %.1f s", self.state.sim_time_us / 1e6)
            self._send_command(cmd, time_usec=self.state.sim_time_us)

    def _sim_lost(self) -> None:
        silent = self._sim_watchdog.silent_for_s(self._now())
        log.error("simulator silent for %.1f s: failsafe SURFACE", silent)
        self.state.sim_lost = True
        self.commander.force_mode(Mode.SURFACE)
        self.navigator.clear_goal()
        self._text(mavlink.MAV_SEVERITY_CRITICAL, f"Failsafe: simulator lost ({silent:.1f} s), SURFACE")
        cmd = self.navigator.redecide(mode=self.commander.mode, armed=self.commander.armed, manual=None,
                                      wall_time_s=self._now())
        self._after_decision()
        # A new frame with zero thrust, resent until a simulator answers it.
        self._holding = False
        self._send_command(cmd, time_usec=self.state.sim_time_us)

    def _sim_restored(self) -> None:
        log.warning("simulator link restored")
        self.state.sim_lost = False
        self._text(mavlink.MAV_SEVERITY_NOTICE, "Simulator link restored (staying in SURFACE)")

    # --- the tick -----------------------------------------------------------------------------
    # --- Zenoh telemetry (queued by the publisher: never blocks the frame) ------------------------
    def _publish_frame(self, rx: Received) -> None:
        """Per frame: each key only when due (the estimate costs a pass over the particles)."""
        tm, nav, sample = self.zenoh_pub, self.navigator, rx.sample
        if not tm.enabled or sample is None:
            return
        try:
            t = rx.time_usec / 1e6
            pf = nav.filter
            if tm.due(NAV) and (est := nav.estimate) is not None and pf is not None:
                tm.publish(NAV, zenoh_adapters.nav_message(est, time_s=t, georef=self.map, depth_m=sample.depth_m,
                                                           n_particles=pf.n_particles))
            if tm.due(PARTICLES) and pf is not None:
                tm.publish(PARTICLES, zenoh_adapters.particle_message(pf.particles, pf.log_weights, time_s=t))
            if tm.due(SETPOINT) and (g := nav.guidance) is not None:
                tm.publish(SETPOINT, zenoh_adapters.setpoint_message(
                    g, time_s=t, waypoint_en_m=nav.active_waypoint_en_m(), depth_cmd_m=nav.depth_cmd_m))
            if tm.due(SONAR):
                tm.publish(SONAR, zenoh_adapters.sonar_message(
                    time_s=t, range_m=sample.sonar_range_m, depth_m=sample.depth_m,
                    max_range_m=self.state.sonar_max_cm / 100.0))
        except Exception:  # telemetry must never take the control loop down
            self._ratelog(logging.WARNING, "zenoh-frame", "telemetry publish failed")
            log.debug("traceback", exc_info=True)

    def _publish_status(self) -> None:
        """Per tick: the route when it changes, mission and health (the publisher sends those on
        a change and at 1 Hz)."""
        tm, st = self.zenoh_pub, self.state
        if not tm.enabled:
            return
        try:
            t = st.sim_time_us / 1e6
            active = st.active_route
            route_id = active.route_id if active is not None else None
            if route_id != self._published_route_id:
                self._published_route_id = route_id
                if active is not None:
                    msg = zenoh_adapters.route_message(active.route, time_s=t, route_id=active.route_id, georef=self.map,
                                                       depth_m=active.depth_m, goal_en_m=active.goal_en_m,
                                                       reason=active.reason)
                else:
                    msg = zenoh_adapters.empty_route_message(time_s=t, route_id=0)
                tm.publish(ROUTE, msg)
            est = st.estimate
            failsafe = st.sim_lost or ((st.gcs_lost or st.nav_surfacing) and st.mode is Mode.SURFACE)
            goal = self.navigator.goal
            tm.publish(MISSION, zenoh_adapters.mission_message(
                time_s=t, mode=st.mode.name, armed=st.armed,
                state=zenoh_adapters.mission_state(armed=st.armed, mode=st.mode.name, following=st.following,
                                                   has_goal=goal is not None, failsafe=failsafe),
                goal_en_m=st.goal_en_m, goal_depth_m=goal.depth_m if goal is not None else None,
                estimate_en_m=(est.east_m, est.north_m) if est is not None else None,
                current_item=int(st.mission_seq), item_count=int(st.mission_total),
                mission_state=_MISSION_STATE_WORDS.get(int(st.mission_state), "none"),
                opaque_id=int(st.mission_id) if st.mission_id else None))
            tm.publish(HEALTH, zenoh_adapters.health_message(
                st.health, time_s=t, sim_lost=st.sim_lost, gcs_lost=st.gcs_lost, prearm_problem=self.prearm_problem(),
                comm_errors=st.comm_errors, sim_frames=st.sim_frames, sim_retransmissions=st.sim_retransmissions,
                nav_diverged=st.nav_diverged, nis_mean=est.nis_mean if est is not None else math.nan,
                envelope=st.envelope))
            if self._fence_key != self._published_fence_key:
                self._published_fence_key = self._fence_key
                env = self.envelope.params
                fence = self._planning_fence
                radius = FENCE_TYPE_CIRCLE if env.has(FENCE_TYPE_CIRCLE) and self.navigator.home_en_m is not None else 0
                tm.publish(FENCE, zenoh_adapters.fence_message(
                    fence, time_s=t, enabled=env.fence_enabled,
                    max_depth_m=env.max_depth_m if env.has(FENCE_TYPE_ALT_MIN) else None,
                    margin_m=self.navigator.fence_clearance.margin_m if self.navigator.fence_clearance else math.nan,
                    # horizontal_fence appends the FENCE_RADIUS circle last
                    radius_circle=len(fence.inclusion_circles_en_m) - 1 if radius and fence is not None else -1))
        except Exception:
            self._ratelog(logging.WARNING, "zenoh-status", "telemetry publish failed")
            log.debug("traceback", exc_info=True)

    def _tick(self) -> None:
        now = self._now()
        self._credit_stall(now)
        if self._sim_watchdog.poll(now) is LinkEvent.LOST:
            self._sim_lost()
        self._resend_if_due(now)
        if self._gcs_watchdog.poll(now) is LinkEvent.LOST:
            self._gcs_lost()
        self._route_mission(self.missions.poll(now_s=now))  # wall clock: the timeouts are the link's
        self._drain_mission_events()
        self._sync_fence()
        self._refresh_state()
        self._publish_status()
        self._streams(now)
        self._send_param_lists()
        self._drain_streams()
        if (notice := self.signing.poll()) is not None:  # periodic save; refusals grew: a bounded report
            self._text(*notice)
        if self.navigator.plan_pending_goal(wall_time_s=now):  # coalesced GUIDED goals (GoalPacing)
            self._after_decision()
            self._wake()
        self._expire_peers(now)
        if now - self._last_flush_s >= TLOG_FLUSH_S:
            self.tlog.flush()
            self._last_flush_s = now

    def _credit_stall(self, now: float) -> None:
        """Take the loop's own stall off the watchdogs' silence (issue 11: a stalled loop cannot
        receive, so a link that kept sending looked silent and the failsafes fired)."""
        last, self._last_tick_s = self._last_tick_s, now
        if last is None:
            return
        gap = now - last
        if gap > STALL_THRESHOLD_S:
            stall = gap - TICK_S
            self._sim_watchdog.excuse(stall, now)
            self._gcs_watchdog.excuse(stall, now)
            self._ratelog(logging.WARNING, "loop-stall", "event loop blocked for %.2f s: not counted as link silence",
                          stall)

    def _resend_if_due(self, now: float) -> None:
        since = now - self._last_sim_send_s
        lost = self._sim_watchdog.state is LinkState.LOST
        if self.config.lockstep and self.session.awaiting_reply and not lost and not self._holding:
            due = since >= self.config.retransmit_s
        else:
            # Holding, lost, or free-running: a slow keep-alive (also wakes a restarted simulator).
            due = since >= self.config.keepalive_s and (now - self._last_frame_wall_s) >= self.config.keepalive_s
        if due:
            data = self.session.retransmission()
            if data is not None:
                self._send_sim(data)

    def _gcs_lost(self) -> None:
        action = gcs_loss_action(int(self.params["FS_GCS_ENABLE"]), armed=self.commander.armed)
        self.state.gcs_lost = True
        timeout = self.params["FS_GCS_TIMEOUT"]
        if action is GcsLossAction.SURFACE:
            log.error("no ground-station heartbeat for %.1f s: failsafe SURFACE", timeout)
            self._failsafe_surface(f"Failsafe: GCS lost ({timeout:g} s), SURFACE")
            self._wake()
        else:
            log.warning("no ground-station heartbeat for %.1f s: continuing (FS_GCS_ENABLE=0)", timeout)
            self._text(mavlink.MAV_SEVERITY_WARNING, f"GCS lost ({timeout:g} s): continuing")

    def _failsafe_surface(self, text: str) -> None:
        """A failsafe that surfaces (GCS loss with FS_GCS_ENABLE 1, a diverged filter with
        FS_NAV_ACTION 1): mode SURFACE (the operator may change it again), the goal dropped (a
        mission in AUTO pauses by leaving AUTO), a CRITICAL STATUSTEXT. The caller re-decides."""
        self.commander.force_mode(Mode.SURFACE)
        self.navigator.clear_goal()
        self._text(mavlink.MAV_SEVERITY_CRITICAL, text)

    def _refresh_state(self) -> None:
        st = self.state
        nav = self.navigator
        now = self._now()
        timeout = self.params["FS_SIM_TIMEOUT"]
        fresh = (now - self._last_frame_wall_s) <= timeout and not st.sim_lost
        sample = nav.last_sample
        sim_now_s = st.sim_time_us / 1e6
        est = nav.estimate
        st.armed = self.commander.armed
        st.mode = self.commander.mode
        st.initialised = nav.initialised
        st.estimate = est
        st.depth_m = sample.depth_m if sample is not None else math.nan
        st.depth_rate_m_s = nav.depth_rate_m_s
        st.depth_cmd_m = nav.depth_cmd_m
        st.yaw_rate_rad_s = sample.gyro_r_rad_s if sample is not None and nav.imu_ok else 0.0
        st.command = nav.command
        st.guidance = nav.guidance
        st.following = nav.following
        st.active_waypoint_en_m = nav.active_waypoint_en_m()
        st.goal_en_m = (nav.goal.east_m, nav.goal.north_m) if nav.goal is not None else None
        st.home_en_m = nav.home_en_m
        st.active_route = nav.active_route
        pf = nav.filter
        if pf is not None:
            st.not_localised_spread_m = pf.params.not_localised_spread_m
        st.nav_diverged = nav.divergence is not None
        st.nav_surfacing = st.nav_diverged and nav.divergence.surfacing
        self._refresh_mission_fields()
        st.sonar_range_m = sample.sonar_range_m if sample is not None else math.nan
        st.signing_refused = self.signing.refused_counts
        st.envelope = self.envelope.status()
        st.fence_action = self.envelope.params.fence_action
        prearm = self.prearm_problem()
        st.health = SensorHealth(
            imu=fresh and nav.imu_ok,
            compass=fresh and self._compass_ok,
            pressure=fresh and sample is not None and math.isfinite(sample.depth_m),
            gps=fresh and nav.gps_age_s(sim_now_s) <= GPS_FRESH_S,
            sonar=fresh and nav.sonar_age_s(sim_now_s) <= SONAR_FRESH_S,
            localised=fresh and est is not None and est.localised,
            prearm_ok=prearm is None,
            motors=fresh,
        )

    # --- the safety envelope (autopilot.envelope) -----------------------------------------------
    def set_local_geofence(self, fence: LocalGeofence | None) -> None:
        """Install fences directly (in-process tests; a ground station's FENCE upload, where
        accepted, sets ``self.geofence`` instead, which wins once it is not None)."""
        self._fence_override = fence
        self._sync_fence()

    def _current_local_fence(self) -> LocalGeofence | None:
        uploaded = getattr(self, "geofence", None)  # mission.fence.Geofence (the FENCE upload), or None
        if uploaded is None:
            return self._fence_override
        if uploaded is not self._fence_source:
            self._fence_source = uploaded
            self._uploaded_local = uploaded.local(self.map)
        return self._uploaded_local

    def _rally_points(self) -> list[tuple[float, float, float | None]]:
        """(east, north, depth or None) of the uploaded rally points (mission.fence.RallyPlan)."""
        rally = getattr(self, "rally", None)
        out = []
        for point in getattr(rally, "points", ()) or ():
            east, north = self.map.to_local(point.lat_deg, point.lon_deg)
            depth = getattr(point, "depth_m", None)
            out.append((float(east), float(north), float(depth) if depth is not None and math.isfinite(depth) else None))
        return out

    def _sync_fence(self) -> None:
        """Give the envelope and the planner the fences as they are now (a new upload, home
        frozen at arming, FENCE_* changed); cheap when nothing changed (the planner's raster is
        rebuilt only for a new fence)."""
        env = self.envelope.params
        local = self._current_local_fence()
        home = self.navigator.home_en_m
        key = (id(local) if local is not None else None, env.fence_enabled, env.fence_types, env.radius_m,
               home if env.has(FENCE_TYPE_CIRCLE) else None)
        if key != self._fence_key:
            self._fence_key = key
            self.envelope.set_fence(local)
            self._planning_fence = self.envelope.horizontal_fence(home)
        values = self.params.values()
        margin = planning_margin_m(env, hazard_margin_m=float(values["PLN_HAZ_MARGIN"]),
                                   position_sigma_m=profile_for(self.map).position_sigma_m)
        self.navigator.set_fence(self._planning_fence, margin,
                                 max_depth_m=env.max_depth_m if env.has(FENCE_TYPE_ALT_MIN) else None)

    def _envelope_active(self) -> bool:
        p = self.envelope.params
        return self.commander.armed and (p.fence_enabled or p.min_altitude_m > 0 or p.max_time_s > 0)

    def _check_envelope(self, sample) -> bool:
        """Judge the envelope on this frame; act on a breach. True if the mode or goal changed."""
        if not self._envelope_active():
            if self.commander.armed is False:
                self.envelope.update(EnvelopeInput(time_s=sample.time_s, armed=False, depth_m=sample.depth_m))
            return False
        nav = self.navigator
        t = sample.time_s
        est = pf = None
        route = nav.active_route if nav.following else None
        if self.envelope.wants_cloud(t):  # the estimate costs a pass over the particles: only when used
            est, pf = nav.estimate, nav.filter
        particles = weights = None
        if pf is not None:
            particles = np.column_stack([pf.particles[0], pf.particles[1]])
            lw = np.asarray(pf.log_weights, dtype=np.float64)
            weights = np.exp(lw - lw.max())
        step = self.envelope.update(EnvelopeInput(
            time_s=t, armed=True, depth_m=sample.depth_m, sonar_range_m=sample.sonar_range_m,
            mean_en_m=(est.east_m, est.north_m) if est is not None else None,
            covariance_en_m2=est.covariance_en_m2 if est is not None else None,
            particles_en_m=particles, weights=weights,
            speed_m_s=math.hypot(est.u_m_s, est.v_m_s) if est is not None else 0.0,
            depth_rate_m_s=nav.depth_rate_m_s,
            route_en_m=route.waypoints_en_m if route is not None else None,
            route_depth_m=route.depth_m if route is not None else None,
            home_en_m=nav.home_en_m, armed_since_s=self._armed_since_s))
        acted = False
        for event in step.events:
            acted |= self._envelope_event(event)
        return acted

    _ENVELOPE_WORDS = {Limit.DEPTH: "Depth fence", Limit.FENCE: "Fence", Limit.ALTITUDE: "Altitude",
                       Limit.TIME: "Time limit"}

    def _envelope_event(self, event: EnvelopeEvent) -> bool:
        word = self._ENVELOPE_WORDS[event.limit]
        if event.kind is EventKind.PREDICTED:
            self._text(mavlink.MAV_SEVERITY_CRITICAL, f"{word}: {event.text}")
            return False
        if event.kind is EventKind.CLEARED:
            self._text(mavlink.MAV_SEVERITY_NOTICE, f"{word}: {event.text}")
            return False
        log.error("envelope breach (%s): %s; action %s", event.limit.value, event.text, event.action.name)
        head = f"{word}: {event.text}"
        mode = self.commander.mode
        if event.action is EnvelopeAction.REPORT or mode is Mode.SURFACE:
            self._text(mavlink.MAV_SEVERITY_CRITICAL, head + ("" if event.action is EnvelopeAction.REPORT else
                                                               " (already surfacing)"))
            return False
        if event.action is EnvelopeAction.SURFACE:
            self._failsafe_surface(f"{head}: SURFACE")
            return True
        if event.action is EnvelopeAction.HOLD:
            if mode not in (Mode.GUIDED, Mode.AUTO):
                self.commander.force_mode(Mode.GUIDED)  # GUIDED without a goal holds at the commanded depth
                self.navigator.clear_goal()
            else:
                self.navigator.set_paused(True)
            self._text(mavlink.MAV_SEVERITY_CRITICAL, f"{head}: HOLD")
            return True
        return self._envelope_rtl(head)

    def _envelope_rtl(self, head: str) -> bool:
        """RTL to the nearest rally point (home if there is none), else the next nearest, else
        home; surface when none of them can be planned (ArduPilot's "RTL or Land")."""
        nav = self.navigator
        est = nav.estimate
        here = (est.east_m, est.north_m) if est is not None else nav.home_en_m
        targets = [(e, n, d, f"rally point {i + 1}") for i, (e, n, d) in enumerate(self._rally_points())]
        if here is not None:
            targets.sort(key=lambda p: math.hypot(p[0] - here[0], p[1] - here[1]))
        if nav.home_en_m is not None:
            targets.append((nav.home_en_m[0], nav.home_en_m[1], None, "home"))
        self.commander.force_mode(Mode.GUIDED)
        nav.end_pause()
        nav.set_speed_override(None)
        nav.clear_goal()
        problems = []
        for east, north, depth, name in targets:
            try:
                nav.set_goal(east, north, depth if depth is not None else nav.depth_cmd_m)
            except GoalRefused as exc:
                problems.append(f"{name}: {exc}")
                continue
            self._text(mavlink.MAV_SEVERITY_CRITICAL, f"{head}: RTL to {name}")
            return True
        why = "; ".join(problems) if problems else "no rally point and no home"
        log.error("envelope RTL impossible (%s): surfacing", why)
        self._failsafe_surface(f"{head}: RTL impossible, SURFACE")
        return True

    # --- ground stations ----------------------------------------------------------------------
    def _new_peer(self, link: GcsLink, addr: Address, now: float, *, fixed: bool) -> GcsPeer:
        return GcsPeer(link, addr, self.sysid, now, fixed=fixed, param_count=self.params.count, clock_s=self._now,
                       signing=self.signing.state)

    def _admit(self, link: GcsLink, peer: GcsPeer, now: float) -> bool:
        """A new address that sent a well-formed message takes a slot. When the table is full
        the least recently heard peer is evicted (issue 11: seven ports heartbeating every 5 s
        locked a new ground station out for 35 s); a station evicted by mistake is re-admitted
        on its next datagram (1 Hz heartbeats), with default stream intervals."""
        if len(link.peers) >= self.config.max_gcs_peers_per_link:
            evictable = [p for p in link.peers.values() if not p.fixed]
            if not evictable:
                self._ratelog(logging.WARNING, f"peers:{link.url}", "%s: peer table full, ignoring %s",
                              link.url, peer.address)
                return False
            oldest = min(evictable, key=lambda p: p.mav.last_heard_s)
            del link.peers[oldest.address]
            link.endpoint.disconnect(oldest.address)  # a TCP connection is closed with its slot
            self._ratelog(logging.WARNING, f"evict:{link.url}",
                          "%s: peer table full (%d): dropped %s:%s (silent %.1f s) for %s:%s", link.url,
                          self.config.max_gcs_peers_per_link, oldest.address[0], oldest.address[1],
                          now - oldest.mav.last_heard_s, peer.address[0], peer.address[1])
        link.peers[peer.address] = peer
        log.info("ground station %s:%s on %s", peer.address[0], peer.address[1], link.url)
        return True

    def _on_gcs_datagram(self, link: GcsLink, data: bytes, addr: Address) -> None:
        """Parse (bounded), admit and queue; the requests are handled by _serve_requests."""
        now = self._now()
        peer = link.peers.get(addr)
        known = peer is not None
        if peer is None:
            # Not in the table until it sends one well-formed message: garbage takes no slot.
            peer = self._new_peer(link, addr, now, fixed=False)
        # Parsing costs ~45 us a frame: a peer over its frame budget is not parsed further than
        # the budget would let through (a flood of MTU-sized datagrams cost 1.4 ms each).
        tokens = int(peer.frame_budget.available())
        if tokens < 1:
            if peer.mav.stream:  # a byte stream loses nothing: the bytes wait in its parser (_drain_streams)
                peer.mav.parse(data, max_frames=0)
                return
            peer.dropped_frames += 1
            self._ratelog(logging.WARNING, f"gcs-flood:{addr}", "flood from %s: datagram of %d bytes over budget "
                          "not parsed (%d dropped from this peer so far)", addr, len(data), peer.dropped_frames)
            return
        parsed = peer.mav.parse(data, max_frames=min(MAX_FRAMES_PER_DATAGRAM, tokens))
        if peer.mav.refused_last:  # signing: unsigned / bad signature / replayed (not comm errors)
            self.signing.refused(peer.mav.refused_last, addr, str(link.url))
            if not known and self.signing.hint_due(addr):
                # A signed HEARTBEAT (no slot, bounded per address): a station without the key
                # learns that we sign, one with a slow clock takes our timestamp (vehicle_signing).
                self._send_gcs(peer, self._build(mavlink.MAVLINK_MSG_ID_HEARTBEAT, self._unix()))
        if parsed.errors:
            self.state.comm_errors += len(parsed.errors)
            self._ratelog(logging.INFO, f"gcs-malformed:{addr}", "malformed datagram from %s: %s", addr, parsed.errors[0])
            for _ in parsed.errors:  # a bad frame costs its parse as a good one does: same budget
                peer.frame_budget.take()
        if not parsed.messages:
            return  # nothing heard: garbage neither refreshes a peer nor keeps it alive
        if not known and not self._admit(link, peer, now):
            return
        peer.mav.last_heard_s = now
        messages = parsed.messages
        for taken, msg in enumerate(messages):
            if not peer.frame_budget.take():
                messages = messages[:taken]
                break
        dropped = len(parsed.messages) - len(messages)
        for msg in messages:
            self.tlog.write_message(msg)
            if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == 1:
                continue  # our own traffic looped back
            if len(peer.inbox) >= PEER_INBOX_MAX:
                dropped += 1
                continue
            peer.inbox.append(msg)
        if dropped or parsed.unparsed_bytes:
            peer.dropped_frames += dropped
            self._ratelog(logging.WARNING, f"gcs-flood:{addr}",
                          "flood from %s: %d frames over budget dropped, %d bytes past %d frames not parsed "
                          "(%d dropped from this peer so far)", addr, dropped, parsed.unparsed_bytes,
                          min(MAX_FRAMES_PER_DATAGRAM, tokens), peer.dropped_frames)
        if peer.inbox:
            self._schedule_serve()

    def _schedule_serve(self) -> None:
        if self._serve_scheduled:
            return
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # driven without a loop (in-memory tests): serve at once
            self._serve_requests()
            return
        self._serve_scheduled = True
        loop.call_soon(self._serve_requests)  # after this iteration's I/O callbacks

    def _serve_requests(self) -> None:
        """One pass over the queued requests (see REQUESTS_PER_PASS); another pass is scheduled
        for the next loop iteration while any remain."""
        self._serve_scheduled = False
        queued = [p for p in self._peers() if p.inbox]  # an evicted or expired peer's queue goes with it
        if not queued:
            return
        start = self._serve_rr % len(queued)
        self._serve_rr = start + 1
        budget = REQUESTS_PER_PASS
        for peer in queued[start:] + queued[:start]:
            for _ in range(min(REQUESTS_PER_PEER_PER_PASS, budget)):
                if not peer.inbox:
                    break
                self._handle_gcs_message(peer, peer.inbox.popleft())
                budget -= 1
            if budget <= 0:
                break
        self._wake()
        if any(p.inbox for p in self._peers()):
            self._schedule_serve()

    def _handle_gcs_message(self, peer: GcsPeer, msg: mavlink.MAVLink_message) -> None:
        addr = peer.address
        if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_SETUP_SIGNING:
            if msg.target_system in (0, self.sysid) and msg.target_component in (0, 1):
                self._text(*self.signing.handle_setup_signing(msg, secure=peer.link.secure, link=str(peer.link.url)))
            return
        if self.missions.handles(msg):
            try:
                # The address as well as the ids owns a transfer: two ground stations with
                # the same 255/190 on two ports must not feed one upload (issue 11).
                step = self.missions.receive(msg, now_s=self._now(), peer=peer, address=addr)
            except Exception:  # a bug in the mission machine must not stop the vehicle
                log.exception("error handling %s from %s", msg.get_type(), addr)
                return
            self._route_mission(step)
            return
        try:
            replies = self.protocol.handle(msg, peer)
        except Exception:  # a bug in one handler must not stop the vehicle
            log.exception("error handling %s from %s", msg.get_type(), addr)
            return
        self._route(replies, peer)
        if replies.param_list:
            peer.param_list.request()  # sent paced from the tick (_send_param_lists)
        if (not peer.told_notices and msg.get_msgId() == mavlink.MAVLINK_MSG_ID_HEARTBEAT
                and msg.type == mavlink.MAV_TYPE_GCS):
            self._tell_notices(peer)

    def _tell_notices(self, peer: GcsPeer) -> None:
        """The start-up notices, to one ground station, once (on its first GCS HEARTBEAT).

        Per station, not broadcast: at start nobody listens, and an operator whose station
        connects an hour later must still learn that the parameters were reset. Outside the
        STATUSTEXT budget: a few texts per station (MAX_REFUSAL_NOTICES + 3 at most)."""
        peer.told_notices = True
        if not self._notices:
            return
        log.info("start-up notices (%d) to %s:%s", len(self._notices), peer.address[0], peer.address[1])
        for severity, text in self._notices:
            self._text_id = (self._text_id % 65535) + 1
            for msg in telemetry.statustexts(severity, text, self._text_id):
                self._send_gcs(peer, msg)

    def _route(self, replies: Replies, peer: GcsPeer) -> None:
        for msg in replies.to_sender:
            self._send_gcs(peer, msg)
        for msg in replies.broadcast:
            self._broadcast(msg)
        for severity, text in replies.texts:
            self._text(severity, text)

    def _send_gcs(self, peer: GcsPeer, msg: mavlink.MAVLink_message, *, telemetry: bool = False) -> None:
        """``telemetry``: a stream message, the first to go when a stream link's reader is slow."""
        try:
            data = peer.mav.pack(msg)
        except Exception:  # a field out of range is a bug here, not a reason to stop
            self._ratelog(logging.ERROR, f"pack:{msg.get_type()}", "cannot pack %s", msg.get_type())
            log.debug("pack failure", exc_info=True)
            return
        if peer.link.endpoint.send(data, peer.address, droppable=telemetry):
            self.tlog.write(data)  # what went out (a slow stream reader's dropped telemetry did not)

    def _peers(self):
        for link in self._links:
            yield from list(link.peers.values())

    def _broadcast(self, msg: mavlink.MAVLink_message) -> None:
        for peer in self._peers():
            self._send_gcs(peer, msg)

    def _text(self, severity: int, text: str) -> None:
        if not self._text_bucket.take():
            self._ratelog(logging.WARNING, "statustext-flood", "STATUSTEXT rate limit: dropped %r", text)
            return
        log.log(logging.WARNING if severity <= mavlink.MAV_SEVERITY_WARNING else logging.INFO, "STATUSTEXT %s", text)
        self._text_id = (self._text_id % 65535) + 1
        for msg in telemetry.statustexts(severity, text, self._text_id):
            self._broadcast(msg)

    def _streams(self, now: float) -> None:
        wall = self._unix()
        cache: dict[int, mavlink.MAVLink_message | None] = {}
        for peer in self._peers():
            for msg_id in peer.streams.due(now):
                if msg_id not in cache:
                    cache[msg_id] = self._build(msg_id, wall)
                built = cache[msg_id]
                for msg in built if isinstance(built, list) else (() if built is None else (built,)):
                    self._send_gcs(peer, msg, telemetry=True)

    def _send_param_lists(self) -> None:
        """The running PARAM_REQUEST_LIST transfers: round-robin over the peers, at most
        PARAM_VALUES_PER_PEER_PER_TICK each and PARAM_VALUES_PER_TICK in all."""
        sending = [p for p in self._peers() if p.param_list.sending]
        if not sending:
            return
        start = self._param_rr % len(sending)
        self._param_rr = start + 1
        budget = PARAM_VALUES_PER_TICK
        for peer in sending[start:] + sending[:start]:
            if budget <= 0:
                break
            for index in peer.param_list.take(min(PARAM_VALUES_PER_PEER_PER_TICK, budget)):
                self._send_gcs(peer, self._param_protocol.param_value(index))
                budget -= 1

    def _build(self, msg_id: int, wall_s: float) -> mavlink.MAVLink_message | list[mavlink.MAVLink_message] | None:
        # A list for NAMED_VALUE_FLOAT (one message per name); None if not available yet.
        if msg_id == mavlink.MAVLINK_MSG_ID_SYSTEM_TIME:
            return telemetry.system_time(self.state, self.map, wall_time_s=wall_s)
        builder = telemetry.BUILDERS.get(msg_id)
        return builder(self.state, self.map) if builder is not None else None

    def _expire_peers(self, now: float) -> None:
        for link in self._links:
            for addr, peer in list(link.peers.items()):
                if not peer.fixed and now - max(peer.mav.last_heard_s, peer.created_s) > self.config.gcs_peer_expiry_s:
                    log.info("ground station %s:%s silent, dropped", addr[0], addr[1])
                    del link.peers[addr]
                    link.endpoint.disconnect(addr)

    # --- stream links (tcpin, serial: autopilot/service/stream_links.py) ------------------------
    async def _open_stream_link(self, url: LinkUrl | SerialUrl, *, secure: bool, link_id: int) -> GcsLink:
        """The link exists before its endpoint starts: a serial device's peer opens at once."""
        box: list[GcsLink] = []
        callbacks = dict(on_open=lambda conn: self._on_stream_open(box[0], conn),
                         on_data=lambda conn, data: self._on_stream_data(box[0], conn, data),
                         on_closed=lambda conn: self._on_stream_closed(box[0], conn), clock_s=self._now)
        endpoint = SerialEndpoint(url, **callbacks) if isinstance(url, SerialUrl) else TcpServerEndpoint(url, **callbacks)
        link = GcsLink(url, endpoint, secure=secure, link_id=link_id)
        box.append(link)
        await endpoint.start()
        if isinstance(endpoint, TcpServerEndpoint):
            link.url = url.with_port(endpoint.local_port)
            endpoint.name = str(link.url)
        return link

    def _on_stream_open(self, link: GcsLink, conn: StreamConnection) -> bool:
        """A connection (or the serial device) is a peer from the start: it holds the stream's
        parser state, and gets telemetry at once (as on ArduPilot's TCP and serial ports). A full
        tcpin link evicts its least recently heard peer (_admit): a connection never heard first."""
        now = self._now()
        return self._admit(link, self._new_peer(link, conn.address, now, fixed=isinstance(link.url, SerialUrl)), now)

    def _on_stream_data(self, link: GcsLink, conn: StreamConnection, data: bytes) -> None:
        """Bytes of one read: the same per-peer handling as a datagram's, then reading paused while
        more than the link's limit waits to be parsed (the frame budget parses no faster)."""
        peer = link.peers.get(conn.address)
        if peer is None:
            return  # evicted or expired: its connection is being closed
        self._on_gcs_datagram(link, data, conn.address)
        link.endpoint.throttle(conn.address, peer.mav.pending_bytes)

    def _on_stream_closed(self, link: GcsLink, conn: StreamConnection) -> None:
        if link.peers.pop(conn.address, None) is not None:
            log.info("ground station %s:%s on %s disconnected", conn.address[0], conn.address[1], link.url)

    def _drain_streams(self) -> None:
        """From the tick: frames a stream peer sent past its per-read share or its frame budget
        (a read parses at most MAX_FRAMES_PER_DATAGRAM, as a datagram does)."""
        for link in self._links:
            if not link.stream:
                continue
            for addr, peer in list(link.peers.items()):
                if peer.mav.pending_bytes:
                    self._on_gcs_datagram(link, b"", addr)
                    link.endpoint.throttle(addr, peer.mav.pending_bytes)

    # --- missions -----------------------------------------------------------------------------
    @property
    def active_route(self) -> ActiveRoute | None:
        """The route being flown (a GUIDED goal's or the current AUTO leg's), for telemetry:
        ``route_id`` changes with every new route; see :class:`ActiveRoute`."""
        return self.navigator.active_route

    def _mission_validator(self) -> MissionValidator:
        return MissionValidator(bathymetry=self.map, limits=VehicleLimits(
            max_depth_m=MISSION_MAX_DEPTH_M, clearance_m=float(self.params["PLN_CLEARANCE"]),
            max_items=MISSION_MAX_ITEMS, max_speed_m_s=MISSION_MAX_SPEED_M_S))

    def _limits(self) -> VehicleLimits:
        return VehicleLimits(max_depth_m=MISSION_MAX_DEPTH_M, clearance_m=float(self.params["PLN_CLEARANCE"]),
                             max_items=MISSION_MAX_ITEMS, max_speed_m_s=MISSION_MAX_SPEED_M_S)

    def _fence_validator(self) -> FenceValidator:
        return FenceValidator(bathymetry=self.map, limits=self._limits())

    def _rally_validator(self) -> RallyValidator:
        return RallyValidator(bathymetry=self.map, limits=self._limits())

    def add_fence_listener(self, listener: Callable[[], None]) -> None:
        """Call ``listener()`` after every change of :attr:`geofence` or :attr:`rally`."""
        self._fence_listeners.append(listener)

    def _fence_or_rally_changed(self, plan: MissionPlan) -> None:
        """Rebuild the model of an accepted FENCE / RALLY plan (validated already, so it parses)."""
        if plan.mission_type == MISSION_TYPE_FENCE:
            self.geofence = Geofence.from_plan(plan) if len(plan) else None
        else:
            self.rally = RallyPlan.from_plan(plan) if len(plan) else None
        self.fence_version += 1
        for listener in list(self._fence_listeners):
            try:
                listener()
            except Exception:  # a listener's bug must not lose the plan or the ACK
                log.exception("fence listener failed")

    def _load_stored_plan(self, mission_type: int) -> None:
        """The FENCE or RALLY plan accepted before the last shutdown, as _load_stored_mission does
        for the mission: unreadable -> moved aside (CRITICAL), refused by this map -> left in place."""
        path = self._plan_paths[mission_type]
        noun = PLAN_NOUNS[mission_type]
        remove_stale_temporaries(path.parent, f".{glob.escape(path.name)}.*.tmp")
        if not (path.exists() or path.is_symlink()):
            return
        try:
            plan = read_mission_file(path, max_bytes=MISSION_FILE_MAX_BYTES, mission_type=mission_type).plan
        except Exception as exc:  # noqa: BLE001 - MissionFileError, or a reader bug: never a failed start
            if not isinstance(exc, MissionFileError):
                log.debug("traceback", exc_info=True)
            problem = exc.problem if isinstance(exc, MissionFileError) else f"{type(exc).__name__}: {exc}"
            self._mission_file_unusable(path, problem, mission_type)
            return
        verdict = self.missions.load_plan(plan)
        if not verdict.accepted:
            log.warning("stored %s %s refused (%s), starting with none", noun.lower(), path, verdict)
            self._notices.append((mavlink.MAV_SEVERITY_WARNING, f"Stored {noun.lower()} refused, none loaded: {verdict}"))
            return
        self._fence_or_rally_changed(plan)
        log.info("%s of %d items loaded from %s (opaque_id 0x%08x)", noun.lower(), len(plan), path, plan.opaque_id)

    def _load_stored_mission(self) -> None:
        """The plan accepted before the last shutdown (or crash), if it still validates.

        A file that cannot be read is moved aside (it may be the only copy of a plan); one that
        reads but that this map refuses stays where it is (started again with the right map, the
        vehicle has it back), until an upload replaces it."""
        path = self._mission_path
        # write_mission_file's temporaries: a save interrupted by a crash.
        remove_stale_temporaries(path.parent, f".{glob.escape(path.name)}.*.tmp")
        if not (path.exists() or path.is_symlink()):
            return
        try:
            plan = read_mission_file(path, max_bytes=MISSION_FILE_MAX_BYTES).plan
        except Exception as exc:  # noqa: BLE001 - MissionFileError, or a reader bug: never a failed start
            if not isinstance(exc, MissionFileError):
                log.debug("traceback", exc_info=True)
            problem = exc.problem if isinstance(exc, MissionFileError) else f"{type(exc).__name__}: {exc}"
            self._mission_file_unusable(path, problem)
            return
        verdict = self.missions.load_plan(plan)
        if not verdict.accepted:
            log.warning("stored mission %s refused (%s), starting with none", path, verdict)
            self._notices.append((mavlink.MAV_SEVERITY_WARNING, f"Stored mission refused, none loaded: {verdict}"))
            return
        self.navigator.mission_load(plan)
        self.navigator.drain_mission_events()  # nobody to tell yet
        log.info("mission of %d items loaded from %s (opaque_id 0x%08x)", len(plan), path, plan.opaque_id)

    def _mission_file_unusable(self, path, problem: str, mission_type: int = MISSION_TYPE_MISSION) -> None:
        what = PLAN_NOUNS[mission_type].lower()
        try:
            moved = move_aside(path, unix_s=self._unix())
        except OSError as exc:
            unsavable = f"{path.name} unusable and not movable ({exc.strerror or exc})"
            if mission_type == MISSION_TYPE_MISSION:
                self._mission_unsavable = unsavable
            else:
                self._plan_unsavable[mission_type] = unsavable
            log.error("stored %s %s: %s; cannot move it aside (%s): no %s, and uploads will NOT be "
                      "saved in this run (that would overwrite it)", what, path, problem, exc, what)
            self._notices.append((mavlink.MAV_SEVERITY_CRITICAL,
                                  f"{path.name} unusable ({problem}) and not movable: no {what}, uploads NOT saved"))
            return
        log.error("stored %s %s: %s; moved to %s, starting with no %s", what, path, problem, moved, what)
        self._notices.append((mavlink.MAV_SEVERITY_CRITICAL,
                              f"{path.name} corrupt ({problem}): moved to {moved.name}; no {what} loaded"))

    def _home_geo(self) -> GeoPosition | None:
        home = self.navigator.home_en_m
        if home is None:
            return None
        lat, lon = self.map.to_geodetic(home[0], home[1])
        return GeoPosition(lat_deg=float(lat), lon_deg=float(lon), depth_m=0.0, frame=FRAME_GLOBAL)

    def _persist_plan(self, event: PlanAccepted) -> None:
        """VehicleMissionServer's on_plan_accepted: runs BEFORE the MISSION_ACK is returned, so a
        ground station that saw ACCEPTED knows the plan is on disk."""
        if event.plan.mission_type != MISSION_TYPE_MISSION:
            self._persist_other_plan(event.plan)
            return
        if self._mission_unsavable is not None:
            log.error("mission accepted but not saved: %s", self._mission_unsavable)
            self._text(mavlink.MAV_SEVERITY_WARNING, f"Mission accepted but NOT saved: {self._mission_unsavable}")
            return
        try:
            write_mission_file(self._mission_path, event.plan, self._home_geo())  # temp, fsync, rename
            fsync_directory(self._mission_path.parent)
        except (OSError, ValueError) as exc:
            log.error("mission accepted but not saved to %s: %s", self._mission_path, exc)
            self._text(mavlink.MAV_SEVERITY_WARNING,
                       f"Mission accepted but NOT saved: {getattr(exc, 'strerror', None) or exc}")
            return
        log.info("mission of %d items saved to %s", len(event.plan), self._mission_path)

    def _persist_other_plan(self, plan: MissionPlan) -> None:
        """A FENCE / RALLY plan to its file (WPL, every wire field), then its model to the listeners."""
        path = self._plan_paths[plan.mission_type]
        noun = PLAN_NOUNS[plan.mission_type]
        unsavable = self._plan_unsavable.get(plan.mission_type)
        try:
            if unsavable is not None:
                raise ValueError(unsavable)
            write_mission_file(path, plan, fmt="wpl")  # temp, fsync, rename
            fsync_directory(path.parent)
            log.info("%s of %d items saved to %s", noun.lower(), len(plan), path)
        except (OSError, ValueError) as exc:
            log.error("%s accepted but not saved to %s: %s", noun.lower(), path, exc)
            self._text(mavlink.MAV_SEVERITY_WARNING, f"{noun} accepted but NOT saved: {getattr(exc, 'strerror', None) or exc}")
        self._fence_or_rally_changed(plan)

    def _route_mission(self, step: Step) -> None:
        for out in step.messages:
            if isinstance(out.peer, GcsPeer):
                self._send_gcs(out.peer, out.message)
            else:
                log.error("mission reply %s without a peer: dropped", out.message.get_type())
        for event in step.events:
            if isinstance(event, PlanAccepted):
                n = len(event.plan)
                if event.plan.mission_type == MISSION_TYPE_FENCE:
                    fence = self.geofence
                    self._text(mavlink.MAV_SEVERITY_INFO, f"Fence accepted: {fence.summary()}" if fence else "Fence cleared")
                    continue
                if event.plan.mission_type == MISSION_TYPE_RALLY:
                    self._text(mavlink.MAV_SEVERITY_INFO, f"Rally accepted: {n} points" if n else "Rally cleared")
                    continue
                self._text(mavlink.MAV_SEVERITY_INFO, f"Mission accepted: {n} items" if n else "Mission cleared")
                self.navigator.mission_load(event.plan)
                self._drain_mission_events()
                self._wake()
            elif isinstance(event, UploadFailed):
                noun = PLAN_NOUNS.get(event.mission_type, "Mission")
                if event.result is None:
                    self._text(mavlink.MAV_SEVERITY_WARNING, f"{noun} upload timed out")
                elif event.result == mavlink.MAV_MISSION_OPERATION_CANCELLED:
                    self._text(mavlink.MAV_SEVERITY_WARNING, f"{noun} upload cancelled: {event.reason}")
                else:
                    self._text(mavlink.MAV_SEVERITY_WARNING, f"{noun} refused: {event.reason}")

    def _refresh_mission_fields(self) -> None:
        st = self.state
        ex = self.navigator.mission
        plan = self.missions.plan
        st.mission_total = len(plan)
        st.mission_seq = ex.current_seq if len(plan) else 0
        st.mission_state = int(ex.state) if len(plan) else int(MissionState.NO_MISSION)
        st.mission_mode = 1 if self.commander.mode is Mode.AUTO else 2
        st.mission_id = plan.opaque_id

    def _mission_current_msg(self) -> mavlink.MAVLink_message:
        self._refresh_mission_fields()
        return telemetry.mission_current(self.state, self.map)

    def _drain_mission_events(self) -> None:
        events = self.navigator.drain_mission_events()
        if not events:
            return
        changed = False
        for event in events:
            if isinstance(event, ItemReached):
                log.info("mission item %d reached", event.seq)
                self._broadcast(telemetry.mission_item_reached(event.seq))
            elif isinstance(event, CurrentChanged):
                if 0 <= event.seq < len(self.missions.plan):
                    self.missions.set_current(event.seq)  # downloads mark it current
                changed = True
            elif isinstance(event, StateChanged):
                log.info("mission %s", event.state.name)
                changed = True
            elif isinstance(event, Notice):
                self._text(event.severity, event.text)
        if changed:  # the spec: MISSION_CURRENT on every change, not only at 1 Hz
            self._broadcast(self._mission_current_msg())

    # --- parameters ---------------------------------------------------------------------------
    def _on_param(self, name: str, value: float) -> None:
        self._replay_log.param_changed(self.params, name)  # before anything reacts to it (lauv-replay)
        self.navigator.apply_params()
        if name == "PLN_CLEARANCE" and hasattr(self, "missions"):
            self.missions.validator = self._mission_validator()  # applies to the next validation
            self.missions.set_validator(MISSION_TYPE_RALLY, self._rally_validator())
        if name.startswith(("FENCE_", "ENV_")) or name == "PLN_HAZ_MARGIN":
            self.envelope.set_params(tuning.envelope_params(self.params.values()))
            self._sync_fence()
        if name == "FS_SIM_TIMEOUT":
            self._sim_watchdog.timeout_s = value
        elif name == "FS_GCS_TIMEOUT":
            self._gcs_watchdog.timeout_s = value

    # --- VehicleControl (what GcsProtocol may ask) ---------------------------------------------
    @property
    def mode(self) -> Mode:
        return self.commander.mode

    def prearm_problem(self) -> str | None:
        if self.state.sim_lost:
            return "simulator link lost"
        return self.navigator.prearm_problem()

    def arm(self, *, force: bool) -> Outcome:
        outcome = self.commander.arm(prearm_problem=self.prearm_problem(), force=force)
        if outcome.changed:
            self.navigator.freeze_home()
            self._armed_since_s = self.state.sim_time_us / 1e6
            self._sync_fence()  # FENCE_RADIUS is around the home just frozen
        return outcome

    def disarm(self) -> Outcome:
        self.navigator.end_pause()
        self._armed_since_s = None
        return self.commander.disarm()

    def set_mode(self, number: float) -> Outcome:
        before = self.commander.mode
        outcome = self.commander.set_mode(number, lockout="simulator link lost" if self.state.sim_lost else None)
        if outcome.result != ACCEPTED:
            return outcome
        if outcome.changed:
            # A pause and a commanded speed belong to the mode they were given in (ArduPilot:
            # DO_CHANGE_SPEED lasts until the mode changes).
            self.navigator.end_pause()
            self.navigator.set_speed_override(None)
        if outcome.changed and before is Mode.GUIDED:
            self.navigator.clear_goal()
        if self.commander.mode is Mode.AUTO:
            self.navigator.mission_auto_requested()  # a COMPLETE mission starts over, a failed leg is retried
            if outcome.changed and len(self.missions.plan) == 0:
                outcome = replace(outcome, text="Mode AUTO: no mission loaded, holding")
        return outcome

    def mission_start(self, first: int, last: int | None) -> Outcome:
        n = len(self.missions.plan)
        if n == 0:
            return Outcome(mavlink.MAV_RESULT_DENIED, "Mission start refused: no mission loaded")
        if first >= n:
            return Outcome(mavlink.MAV_RESULT_DENIED, f"Mission start refused: no item {first} ({n} items)")
        if not self.commander.armed:
            # A condition that changes (arm first), like the pre-arm refusals.
            return Outcome(mavlink.MAV_RESULT_TEMPORARILY_REJECTED, "Mission start refused: not armed")
        outcome = self.set_mode(Mode.AUTO)
        if outcome.result != ACCEPTED:
            return outcome
        problem = self.navigator.mission_start(first, last)
        if problem is not None:
            return Outcome(mavlink.MAV_RESULT_DENIED, f"Mission start refused: {problem}")
        self.missions.set_current(first)
        upto = f" to {last}" if last is not None else ""
        return Outcome(ACCEPTED, f"Mission started at item {first}{upto}", changed=True)

    def set_mission_current(self, seq: int) -> str | None:
        if seq == -1:
            seq = self.navigator.mission.current_seq
        problem = self.missions.set_current(seq)
        if problem is not None:
            return problem
        return self.navigator.mission_set_current(seq)

    def mission_current(self) -> mavlink.MAVLink_message:
        return self._mission_current_msg()

    def return_to_launch(self) -> Outcome:
        home = self.navigator.home_en_m
        if home is None:
            return Outcome(mavlink.MAV_RESULT_TEMPORARILY_REJECTED, "RTL refused: no home position yet")
        outcome = self.set_mode(Mode.GUIDED)
        if outcome.result != ACCEPTED:
            return outcome
        depth = self.navigator.depth_cmd_m
        problem = self.set_goal(home[0], home[1], depth)
        if problem is not None:
            return Outcome(mavlink.MAV_RESULT_DENIED, f"RTL refused: {problem}")
        return Outcome(ACCEPTED, f"Returning to launch at {depth:.0f} m depth", changed=True)

    def set_goal(self, east_m: float, north_m: float, depth_m: float | None) -> str | None:
        # Paced (navigator.GoalPacing): planned now, or queued behind a plan made less than the
        # interval ago (latest wins; a refusal then is a STATUSTEXT from the tick).
        try:
            self.navigator.request_goal(east_m, north_m, depth_m, wall_time_s=self._now())
        except GoalRefused as exc:
            log.info("goal (%.1f, %.1f) refused: %s", east_m, north_m, exc)
            return str(exc)
        self._after_decision()
        return None

    def goal_is_current(self, east_m: float, north_m: float, depth_m: float | None) -> bool:
        goal = self.navigator.pending_goal or self.navigator.goal  # the latest asked for
        if goal is None:
            return False
        depth = depth_m if depth_m is not None else self.params["NAV_DEPTH"]
        return math.hypot(goal.east_m - east_m, goal.north_m - north_m) < 0.01 and abs(goal.depth_m - depth) < 0.01

    def to_local(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        east, north = self.map.to_local(lat_deg, lon_deg)
        return float(east), float(north)

    def estimate_en_m(self) -> tuple[float, float] | None:
        est = self.navigator.estimate
        return (est.east_m, est.north_m) if est is not None else None

    def manual_input(self, x: int, y: int, z: int, r: int) -> None:
        def axis(v: int, scale: float, offset: float = 0.0) -> float:
            return 0.0 if v == INT16_UNUSED else (v - offset) / scale

        self._manual = ManualInput(
            thrust_fraction=max(0.0, min(1.0, axis(x, 1000.0))),
            yaw_fraction=max(-1.0, min(1.0, axis(r, 1000.0))),
            depth_rate_fraction=max(-1.0, min(1.0, axis(z, 500.0, 500.0))),
            wall_time_s=self._now(),
        )

    def gcs_heartbeat(self) -> None:
        if self._gcs_watchdog.heard(self._now()) is LinkEvent.RESTORED:
            self.state.gcs_lost = False
            self._text(mavlink.MAV_SEVERITY_NOTICE, "GCS link regained")

    def surface(self) -> Outcome:
        outcome = self.set_mode(Mode.SURFACE)
        if outcome.result == ACCEPTED:
            return replace(outcome, text="Surfacing (NAV_LAND: ArduSub's SURFACE)")
        return outcome

    def pause_continue(self, *, pause: bool) -> Outcome:
        word = "Pause" if pause else "Continue"
        mode = self.commander.mode
        if mode not in (Mode.GUIDED, Mode.AUTO):
            return Outcome(mavlink.MAV_RESULT_DENIED, f"{word} refused: only in GUIDED or AUTO (mode {mode.name})")
        if self.navigator.paused == pause:
            return Outcome(ACCEPTED)  # already so: idempotent, as arming when armed
        self.navigator.set_paused(pause)
        self._after_decision()
        text = "Paused: holding at the commanded depth" if pause else f"Continuing in {mode.name}"
        return Outcome(ACCEPTED, text, changed=True)

    def change_speed(self, speed_m_s: float) -> Outcome:
        limit = MISSION_MAX_SPEED_M_S  # a mission's DO_CHANGE_SPEED item has the same range
        if speed_m_s == -1.0:
            return Outcome(ACCEPTED)
        if speed_m_s == -2.0:
            self.navigator.set_speed_override(None)
            return Outcome(ACCEPTED, "Speed: back to the route's own", changed=True)
        if not 0.0 < speed_m_s <= limit:
            return Outcome(mavlink.MAV_RESULT_DENIED,
                           f"Speed refused: {speed_m_s:g} m/s is not -1, -2 or in (0, {limit:g}] m/s")
        self.navigator.set_speed_override(speed_m_s)
        return Outcome(ACCEPTED, f"Speed {speed_m_s:g} m/s", changed=True)

    def power_action(self, action: str) -> Outcome:
        if self.commander.armed:
            return Outcome(mavlink.MAV_RESULT_FAILED, f"{action.capitalize()} refused: disarm first")
        if self._stop_event is None:
            return Outcome(mavlink.MAV_RESULT_TEMPORARILY_REJECTED, f"{action.capitalize()} refused: not running")
        self.power_request = action
        # After the ACK and the text have gone out (they are sent when this handler returns).
        asyncio.get_running_loop().call_later(POWER_ACTION_DELAY_S, self._stop_event.set)
        return Outcome(ACCEPTED, "Rebooting" if action == "reboot" else "Shutting down", changed=True)

    def request_data_stream(self, peer: object, stream_id: int, rate_hz: int, start: bool) -> bool:
        assert isinstance(peer, GcsPeer)
        return peer.streams.request_data_stream(stream_id, rate_hz, start, self._now())

    def build_message(self, msg_id: int) -> mavlink.MAVLink_message | None | str:
        if msg_id != mavlink.MAVLINK_MSG_ID_SYSTEM_TIME and msg_id not in telemetry.BUILDERS:
            return f"message {msg_id} is not provided"
        self._refresh_state()
        return self._build(msg_id, self._unix())

    def set_message_interval(self, peer: object, msg_id: int, interval_us: float) -> str | None:
        assert isinstance(peer, GcsPeer)
        return peer.streams.set_interval_us(msg_id, interval_us, self._now())


_MISSION_STATE_WORDS = {1: "none", 2: "not_started", 3: "active", 4: "paused", 5: "complete"}


def main(config: ServiceConfig, *, bound_links: list[tuple[LinkUrl, bool]] | None = None) -> int:
    """Run the autopilot until SIGINT/SIGTERM or PREFLIGHT_REBOOT_SHUTDOWN; returns the exit
    status, EXIT_REBOOT for a reboot (the caller starts the process again). ``bound_links``, if
    given, receives (url, secure) of every ground-station link as bound (port 0 resolved), so a
    rebooted process listens where ground stations already send."""
    import signal

    from mission.bathymetry import MapError
    from mission.maps import load_map

    try:
        bathymetry = load_map(config.map_spec)
    except (MapError, OSError) as exc:
        log.error("cannot load map %s: %s", config.map_spec, exc)
        return 2
    try:
        config.state_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        log.error("cannot create state directory %s: %s", config.state_dir, exc)
        return 2

    async def run() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        service = AutopilotService(config, bathymetry, zenoh_pub=zenoh_pub)
        await service.run(stop)
        if bound_links is not None:
            bound_links[:] = [(link.url, link.secure) for link in service._links]
        return service.power_request

    try:
        zenoh_pub = TelemetryPublisher.open(config.zenoh, system_id=config.sysid, role="autopilot")
    except TelemetryConnectError as exc:
        log.error("%s", exc)
        return 1
    try:
        power_request = asyncio.run(run())
    except OSError as exc:  # e.g. a port in use
        log.error("%s", exc)
        return 1
    except ValueError as exc:  # a command-line parameter the components refuse (stored ones fall back)
        log.error("%s", exc)
        return 2
    finally:
        zenoh_pub.close()
    if power_request == "reboot":
        log.warning("rebooting (PREFLIGHT_REBOOT_SHUTDOWN)")
        return EXIT_REBOOT
    if power_request == "shutdown":
        log.warning("shut down (PREFLIGHT_REBOOT_SHUTDOWN)")
    return 0


