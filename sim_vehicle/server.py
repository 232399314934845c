"""The UDP shell around the lockstep machine: ``lauv-sim``'s network side.

One asyncio datagram endpoint. Every datagram is first screened by its sender
(:class:`~sim_vehicle.peer_lock.PeerLock`): the simulator serves ONE autopilot address, the first
that sends a valid HIL_ACTUATOR_CONTROLS or session start (or the ``--autopilot`` one), and a
datagram from any other address is dropped unparsed, counted and logged at a bounded rate: it
neither steps, resets nor gets an answer. The served peer's datagrams are parsed on their own (a
datagram is a complete unit; see :func:`mission.hil_codec.parse_datagram`): each
HIL_ACTUATOR_CONTROLS is decoded, its session start (``SESSION_START_FLAG``) if any is applied
first, and its command handed to the :class:`~sim_vehicle.lockstep.LockstepMachine`; the reply
goes back to the peer, led by the session's COMMAND_ACK when the command carried a session
start. Everything else is logged
(rate-limited, so a flood cannot flood the log) and ignored: malformed or truncated datagrams,
unknown message ids, messages addressed to another system. Nothing a peer sends can stop the
server; only SIGINT/SIGTERM (or the ``stop`` event) do.

Modes:

- lockstep (default): physics advances only on a new frame counter; ``speedup`` > 0 caps the pace
  at that many times real time by holding each reply until its wall-clock slot (0 = reply at once);
- realtime: a timer steps the physics every ``dt / speedup`` seconds of wall time with the latest
  command and sends each frame to the served autopilot. The clock starts with the first valid
  actuator message (until then nobody would receive the frames).
"""

from __future__ import annotations

import asyncio
import enum
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from mission import hil_codec
from sim_vehicle.lockstep import LockstepEvent, LockstepMachine, SessionEvent
from sim_vehicle.peer_lock import Address, Admission, PeerLock, PeerLockParams, Screen, format_peer

from mission.link_url import is_loopback_host
from mission.ratelimit import RateLimitedLog
from telemetry import adapters
from telemetry.keys import TRUTH
from telemetry.publisher import TelemetryPublisher

log = logging.getLogger(__name__)


class Mode(enum.Enum):
    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


@dataclass(frozen=True, kw_only=True)
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 0  # 0 = chosen by the OS
    mode: Mode = Mode.LOCKSTEP
    speedup: float = 0.0  # lockstep: at most this x real time (0 = unpaced); realtime: this x real time
    allow_remote: bool = False
    log_interval_s: float = 5.0  # rate limit of repeated warnings
    peer_lock: PeerLockParams = field(default_factory=PeerLockParams)  # which autopilot is served

    def __post_init__(self) -> None:
        if not self.host:
            raise ValueError("ServerConfig.host must not be empty")
        if not self.allow_remote and not is_loopback_host(self.host):
            raise ValueError(f"ServerConfig.host {self.host!r} is not a loopback address (allow_remote is off)")
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ValueError(f"ServerConfig.port must be in 0..65535, got {self.port!r}")
        if not isinstance(self.mode, Mode):
            raise ValueError(f"ServerConfig.mode must be a Mode, got {self.mode!r}")
        if not (math.isfinite(self.speedup) and self.speedup >= 0):
            raise ValueError(f"ServerConfig.speedup must be a finite number >= 0, got {self.speedup!r}")
        if self.mode is Mode.REALTIME and self.speedup <= 0:
            raise ValueError("ServerConfig.speedup must be > 0 in realtime mode")
        if not self.log_interval_s >= 0:
            raise ValueError(f"ServerConfig.log_interval_s must be >= 0, got {self.log_interval_s!r}")
        if not isinstance(self.peer_lock, PeerLockParams):
            raise ValueError(f"ServerConfig.peer_lock must be a PeerLockParams, got {self.peer_lock!r}")
        pinned = self.peer_lock.pinned
        if pinned is not None and not self.allow_remote and not is_loopback_host(pinned[0]):
            raise ValueError(
                f"ServerConfig.peer_lock.pinned {format_peer(pinned)} is not a loopback address (allow_remote is off)"
            )

    @property
    def bind_host(self) -> str:
        return "127.0.0.1" if self.host.lower() == "localhost" else self.host


def _format_addr(addr: Address) -> str:
    host, port = addr[0], addr[1]
    return f"[{host}]:{port}" if ":" in str(host) else f"{host}:{port}"


class SimProtocol(asyncio.DatagramProtocol):
    """Datagrams in, peer lock, lockstep machine, datagrams out (module docstring)."""

    def __init__(
        self,
        machine: LockstepMachine,
        config: ServerConfig,
        sysid: int,
        telemetry: TelemetryPublisher | None = None,
        *,
        clock_s: Callable[[], float] = time.monotonic,
    ) -> None:
        self._machine = machine
        self._telemetry = telemetry or TelemetryPublisher.disabled(system_id=sysid, role="sim")
        self._config = config
        self._sysid = sysid
        self._clock_s = clock_s  # wall time of the peer lock's silence rule
        self._parser = hil_codec.new_parser()
        self._ratelog = RateLimitedLog(log, config.log_interval_s)
        self._transport: asyncio.DatagramTransport | None = None
        self._lock = PeerLock(config.peer_lock)
        self._peer_addr: Address | None = None  # the served autopilot as the socket names it
        self._session_ack: bytes | None = None  # the current session's COMMAND_ACK, resent byte for byte
        self._pending_ack: bytes | None = None  # free-running: goes in front of the next frame
        self.first_command = asyncio.Event()
        # Lockstep pacing: wall-clock (loop.time()) slot of the latest reply.
        self._period_s = machine.simulator.config.dt_s / config.speedup if config.speedup > 0 else 0.0
        self._last_slot_s = -math.inf
        self._pending_until_s = -math.inf
        self._flag_mismatch_logged = False
        self.frames_sent = 0
        self.foreign_datagrams = 0  # datagrams dropped because they came from another address
        self.sessions_started = 0

    @property
    def peer(self) -> Address | None:
        """The served autopilot's address (as last seen on the socket); None before it is heard."""
        return self._peer_addr

    @property
    def lock(self) -> PeerLock:
        return self._lock

    # --- asyncio callbacks ---------------------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self._transport = transport  # type: ignore[assignment]

    def error_received(self, exc: Exception) -> None:
        # e.g. ICMP port unreachable after the autopilot went away: not ours to fix.
        self._ratelog(logging.WARNING, "socket", "socket error: %s", exc)

    def datagram_received(self, data: bytes, addr: Address) -> None:
        try:
            self._handle_datagram(data, addr)
        except Exception:  # a bug must not take the simulator down mid-run
            self._ratelog(logging.ERROR, "internal", "internal error handling a datagram from %s", _format_addr(addr))
            log.debug("traceback", exc_info=True)

    # --- handling ------------------------------------------------------------------------------
    def _handle_datagram(self, data: bytes, addr: Address) -> None:
        now_s = self._clock_s()
        if self._lock.screen(addr, now_s) is Screen.FOREIGN:
            # Dropped before parsing: a flood from elsewhere costs a dict lookup, not a parse.
            self._ignore_foreign(addr)
            return
        parsed = hil_codec.parse_datagram(self._parser, data)
        for err in parsed.errors:
            self._ratelog(logging.WARNING, "malformed", "ignoring malformed input from %s: %s", _format_addr(addr), err)
        for msg in parsed.messages:
            msg_id = msg.get_msgId()
            if msg_id == hil_codec.MSG_ID_HIL_ACTUATOR_CONTROLS:
                self._handle_actuators(msg, addr, now_s)
                continue
            target = getattr(msg, "target_system", None)
            if target not in (None, 0, self._sysid):
                self._ratelog(
                    logging.DEBUG, f"target:{target}", "ignoring %s for system %s (we are %s)",
                    msg.get_type(), target, self._sysid,
                )
            else:
                self._ratelog(logging.DEBUG, f"id:{msg_id}", "ignoring %s (id %d)", msg.get_type(), msg_id)
        if self._lock.peer is not None and not self._lock.is_peer(addr):
            self._ignore_foreign(addr)  # parsed (it might have locked or taken over) but not served

    def _ignore_foreign(self, addr: Address) -> None:
        self.foreign_datagrams += 1
        peer = self._lock.peer
        self._ratelog(
            logging.WARNING, "foreign", "ignoring a datagram from %s: serving the autopilot at %s (%d ignored so far)",
            _format_addr(addr), format_peer(peer) if peer is not None else "?", self.foreign_datagrams,
        )

    def _admitted(self, admission: Admission, addr: Address) -> None:
        """Bookkeeping of a served message: where replies go, and the log of a new lock."""
        if admission is Admission.LOCKED:
            log.info("serving the autopilot at %s; datagrams from any other address are ignored", _format_addr(addr))
        elif self._peer_addr is None:
            log.info("autopilot at %s (%s)", _format_addr(addr), self._lock.state.value)
        self._peer_addr = addr

    def _start_session(self, session_id: int, msg: hil_codec.MAVLinkMessage, addr: Address) -> bytes:
        """Start (or recognise) the session; return its COMMAND_ACK, built once per session so a
        resent request is answered byte for byte like the first."""
        lockstep = self._config.mode is Mode.LOCKSTEP
        if self._machine.start_session(session_id, reset_world=lockstep) is SessionEvent.STARTED:
            self.sessions_started += 1
            self._session_ack = hil_codec.encode_session_ack(
                session_id, mav=self._machine.simulator.mav,
                target_system=msg.get_srcSystem(), target_component=msg.get_srcComponent(),
            )
            if lockstep:
                self._last_slot_s = -math.inf
                log.info("session %d started by %s: simulation reset to t=0", session_id, _format_addr(addr))
            else:
                log.info("session %d started by %s: frame counter restarted, the vehicle keeps moving",
                         session_id, _format_addr(addr))
        assert self._session_ack is not None  # a DUPLICATE is of the session that built it
        return self._session_ack

    def _handle_actuators(self, msg: hil_codec.MAVLinkMessage, addr: Address, now_s: float) -> None:
        """One HIL_ACTUATOR_CONTROLS: admit, start a session if it asks to, then the command."""
        try:
            cmd, counter, lockstep_flag = hil_codec.decode_actuator_command(msg)
            session_id = hil_codec.decode_session_start(msg)
        except hil_codec.NonFiniteControlError as exc:
            self._ratelog(logging.WARNING, "nan", "refusing HIL_ACTUATOR_CONTROLS from %s: %s", _format_addr(addr), exc)
            # Answered (as a retransmission) only to the served autopilot: a refused command
            # is not valid, so it never locks, and it never starts a session.
            if self._config.mode is Mode.LOCKSTEP and self._lock.is_peer(addr):
                self._reply(self._machine.on_refused().datagram, addr, retransmission=True)
            return
        except hil_codec.CodecError as exc:
            self._ratelog(logging.WARNING, "badcmd", "ignoring HIL_ACTUATOR_CONTROLS from %s: %s",
                          _format_addr(addr), exc)
            return
        old_peer, silent_s = self._lock.peer, self._lock.silent_for_s(now_s)
        admission = self._lock.admit(addr, now_s, session_start=session_id is not None)
        if not admission.served:
            return
        if admission is Admission.TAKEN_OVER:
            assert old_peer is not None
            log.warning(
                "the autopilot at %s has been silent for %.1f s: %s takes over with a session start",
                format_peer(old_peer), silent_s, _format_addr(addr),
            )
            self._machine.end_session()  # the new peer's ids say nothing about the old one's
            self._pending_ack = None
        self._admitted(admission, addr)
        self.first_command.set()
        expected_flag = self._config.mode is Mode.LOCKSTEP
        if lockstep_flag != expected_flag and not self._flag_mismatch_logged:
            self._flag_mismatch_logged = True
            log.warning(
                "autopilot %s the lockstep flag but the simulator runs %s",
                "sets" if lockstep_flag else "does not set", self._config.mode.value,
            )
        ack = self._start_session(session_id, msg, addr) if session_id is not None else None
        if self._config.mode is Mode.REALTIME:
            if ack is not None:
                self._pending_ack = ack  # free-running: it leads the next timer frame
            if self._machine.latch(cmd, counter).event is LockstepEvent.STALE:
                self._log_stale(counter, addr)
            return
        reply = self._machine.on_command(cmd, counter)
        if reply.event is LockstepEvent.STALE or reply.datagram is None:
            self._log_stale(counter, addr)
            if ack is None:
                return
            # A late copy of the session's start: acknowledged again, with the current frame.
            datagram, retransmission = self._machine.last_reply(), True
        else:
            self._publish_truth()
            datagram, retransmission = reply.datagram, reply.event is LockstepEvent.RETRANSMITTED
        if ack is not None:  # the acknowledgement leads the reply (HIL_SENSOR stays last)
            datagram = ack + datagram
        self._reply(datagram, addr, retransmission=retransmission)

    def _log_stale(self, counter: int, addr: Address) -> None:
        self._ratelog(
            logging.WARNING, "stale",
            "ignoring HIL_ACTUATOR_CONTROLS counter %d from %s: below the last one (%d); a late copy, or an "
            "autopilot that restarted without a session start (docs/sitl-protocol.md, Sessions)",
            counter, _format_addr(addr), self._machine.last_counter,
        )

    def _publish_truth(self) -> None:
        """Ground truth to lauv/<id>/sim/truth when due (queued; never blocks the step)."""
        tm = self._telemetry
        if tm.enabled and tm.due(TRUTH):
            cfg = self._machine.simulator.config
            tm.publish(TRUTH, adapters.truth_message_from_state(
                self._machine.simulator.state, time_s=self._machine.time_usec / 1e6, georef=cfg.bathymetry,
                current_east_m_s=cfg.current_east_m_s, current_north_m_s=cfg.current_north_m_s))

    def _reply(self, datagram: bytes | None, addr: Address, *, retransmission: bool) -> None:
        if datagram is None or self._transport is None:
            return
        if self._period_s <= 0:
            self._send(datagram, addr)
            return
        loop = asyncio.get_running_loop()
        now = loop.time()
        if retransmission:
            if now < self._pending_until_s:
                return  # the held reply is this one; it goes out at its slot
            self._send(datagram, addr)
            return
        # At most speedup x real time, without bursts to catch up after a slow autopilot.
        slot = max(now, self._last_slot_s + self._period_s)
        self._last_slot_s = slot
        if slot <= now:
            self._send(datagram, addr)
        else:
            self._pending_until_s = slot
            loop.call_at(slot, self._send, datagram, addr)

    def _send(self, datagram: bytes, addr: Address) -> None:
        if self._transport is None or self._transport.is_closing():
            return
        self._transport.sendto(datagram, addr)
        self.frames_sent += 1

    # --- free-running --------------------------------------------------------------------------
    async def run_realtime(self) -> None:
        """Step on a wall-clock timer once the first autopilot message arrived."""
        await self.first_command.wait()
        loop = asyncio.get_running_loop()
        period_s = self._machine.simulator.config.dt_s / self._config.speedup
        anchor = loop.time()
        n = 0
        log.info("free-running at %.3g x real time (a frame every %.4f s)", self._config.speedup, period_s)
        while True:
            n += 1
            due = anchor + n * period_s
            delay = due - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            elif -delay > period_s:
                # Too slow to keep up: drop the backlog (simulation time then runs slower than
                # asked) rather than bursting frames at the autopilot.
                self._ratelog(logging.WARNING, "behind", "free-running %.3f s behind schedule; skipping", -delay)
                anchor = loop.time() - n * period_s
            datagram = self._machine.tick()
            self._publish_truth()
            if self._peer_addr is not None:
                if self._pending_ack is not None:  # a session start's acknowledgement leads the frame
                    datagram, self._pending_ack = self._pending_ack + datagram, None
                self._send(datagram, self._peer_addr)


@dataclass(frozen=True)
class BoundServer:
    """What :func:`serve` reports once bound (for the READY line)."""

    host: str
    port: int

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"udp://{host}:{self.port}"


async def serve(
    machine: LockstepMachine,
    config: ServerConfig,
    *,
    sysid: int,
    on_ready: Callable[[BoundServer], None],
    stop: asyncio.Event,
    telemetry: TelemetryPublisher | None = None,
) -> None:
    """Bind, call ``on_ready``, serve until ``stop`` is set, then close the socket."""
    loop = asyncio.get_running_loop()
    transport, protocol = await loop.create_datagram_endpoint(
        lambda: SimProtocol(machine, config, sysid, telemetry), local_addr=(config.bind_host, config.port)
    )
    tasks: list[asyncio.Task] = []
    try:
        sockname = transport.get_extra_info("sockname")
        on_ready(BoundServer(host=str(sockname[0]), port=int(sockname[1])))
        if config.mode is Mode.REALTIME:
            tasks.append(asyncio.create_task(protocol.run_realtime()))
        stopper = asyncio.create_task(stop.wait())
        tasks.append(stopper)
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in done:
            if task is not stopper:
                task.result()  # the timer loop only ends by raising: let the error out
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            try:
                await task
            except asyncio.CancelledError:
                pass
        transport.close()
        log.info(
            "stopped after %d frames sent, simulation time %.3f s, %d session(s), %d datagram(s) from other "
            "addresses ignored", protocol.frames_sent, machine.time_usec / 1e6, protocol.sessions_started,
            protocol.foreign_datagrams,
        )
