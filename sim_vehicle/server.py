"""The UDP shell around the lockstep machine: ``lauv-sim``'s network side.

One asyncio datagram endpoint. Every datagram is parsed on its own (a datagram is a complete
unit; see :func:`sim_vehicle.hil_codec.parse_datagram`); each HIL_ACTUATOR_CONTROLS in it is
decoded and handed to the :class:`~sim_vehicle.lockstep.LockstepMachine`, and the reply goes to the
sender of that message (the latest autopilot address seen). Everything else is logged
(rate-limited, so a flood cannot flood the log) and ignored: malformed or truncated datagrams,
unknown message ids, messages addressed to another system. Nothing a peer sends can stop the
server; only SIGINT/SIGTERM (or the ``stop`` event) do.

Modes:

- lockstep (default): physics advances only on a new frame counter; ``speedup`` > 0 caps the pace
  at that many times real time by holding each reply until its wall-clock slot (0 = reply at once);
- realtime: a timer steps the physics every ``dt / speedup`` seconds of wall time with the latest
  command and sends each frame to the latest autopilot address. The clock starts with the first
  valid actuator message (until then nobody would receive the frames).
"""

from __future__ import annotations

import asyncio
import enum
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from sim_vehicle import hil_codec
from sim_vehicle.lockstep import LockstepEvent, LockstepMachine

from mission.link_url import is_loopback_host
from mission.ratelimit import RateLimitedLog
from telemetry import adapters
from telemetry.keys import TRUTH
from telemetry.publisher import TelemetryPublisher

log = logging.getLogger(__name__)

Address = tuple  # (host, port) or (host, port, flowinfo, scope_id)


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

    @property
    def bind_host(self) -> str:
        return "127.0.0.1" if self.host.lower() == "localhost" else self.host


def _format_addr(addr: Address) -> str:
    host, port = addr[0], addr[1]
    return f"[{host}]:{port}" if ":" in str(host) else f"{host}:{port}"


class SimProtocol(asyncio.DatagramProtocol):
    """Datagrams in, lockstep machine, datagrams out (module docstring)."""

    def __init__(
        self, machine: LockstepMachine, config: ServerConfig, sysid: int, telemetry: TelemetryPublisher | None = None
    ) -> None:
        self._machine = machine
        self._telemetry = telemetry or TelemetryPublisher.disabled(system_id=sysid, role="sim")
        self._config = config
        self._sysid = sysid
        self._parser = hil_codec.new_parser()
        self._ratelog = RateLimitedLog(log, config.log_interval_s)
        self._transport: asyncio.DatagramTransport | None = None
        self.peer: Address | None = None  # the sender of the latest valid actuator message
        self.first_command = asyncio.Event()
        # Lockstep pacing: wall-clock (loop.time()) slot of the latest reply.
        self._period_s = machine.simulator.config.dt_s / config.speedup if config.speedup > 0 else 0.0
        self._last_slot_s = -math.inf
        self._pending_until_s = -math.inf
        self._flag_mismatch_logged = False
        self.frames_sent = 0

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
        parsed = hil_codec.parse_datagram(self._parser, data)
        for err in parsed.errors:
            self._ratelog(logging.WARNING, "malformed", "ignoring malformed input from %s: %s", _format_addr(addr), err)
        for msg in parsed.messages:
            msg_id = msg.get_msgId()
            if msg_id != hil_codec.MSG_ID_HIL_ACTUATOR_CONTROLS:
                target = getattr(msg, "target_system", None)
                if target not in (None, 0, self._sysid):
                    self._ratelog(
                        logging.DEBUG, f"target:{target}", "ignoring %s for system %s (we are %s)",
                        msg.get_type(), target, self._sysid,
                    )
                else:
                    self._ratelog(logging.DEBUG, f"id:{msg_id}", "ignoring %s (id %d)", msg.get_type(), msg_id)
                continue
            self._handle_actuators(msg, addr)

    def _handle_actuators(self, msg: hil_codec.MAVLinkMessage, addr: Address) -> None:
        try:
            cmd, counter, lockstep_flag = hil_codec.decode_actuator_command(msg)
        except hil_codec.NonFiniteControlError as exc:
            self._ratelog(logging.WARNING, "nan", "refusing HIL_ACTUATOR_CONTROLS from %s: %s", _format_addr(addr), exc)
            if self._config.mode is Mode.LOCKSTEP:
                self._reply(self._machine.on_refused().datagram, addr, retransmission=True)
            return
        except hil_codec.CodecError as exc:
            self._ratelog(logging.WARNING, "badcmd", "ignoring HIL_ACTUATOR_CONTROLS from %s: %s", _format_addr(addr), exc)
            return
        if self.peer != addr:
            log.info("autopilot at %s", _format_addr(addr))
        self.peer = addr
        self.first_command.set()
        expected_flag = self._config.mode is Mode.LOCKSTEP
        if lockstep_flag != expected_flag and not self._flag_mismatch_logged:
            self._flag_mismatch_logged = True
            log.warning(
                "autopilot %s the lockstep flag but the simulator runs %s",
                "sets" if lockstep_flag else "does not set", self._config.mode.value,
            )
        if self._config.mode is Mode.REALTIME:
            self._machine.latch(cmd, counter)
            return
        reply = self._machine.on_command(cmd, counter)
        self._publish_truth()
        if reply.event is LockstepEvent.RESET:
            log.info("frame counter went back to %d: autopilot restarted, simulation reset to t=0", counter)
            self._last_slot_s = -math.inf
        self._reply(reply.datagram, addr, retransmission=reply.event is LockstepEvent.RETRANSMITTED)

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
            if self.peer is not None:
                self._send(datagram, self.peer)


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
        log.info("stopped after %d frames sent, simulation time %.3f s", protocol.frames_sent, machine.time_usec / 1e6)
