"""Lockstep SITL as a sans-I/O state machine: frame counters in, sensor datagrams out.

:class:`FrameSimulator` is the simulated vehicle behind the wire: one :meth:`~FrameSimulator.step`
= one physics step of ``dt`` = one encoded sensor datagram (:mod:`mission.hil_codec`).
:class:`LockstepMachine` applies the ArduPilot JSON-backend rule to the frame counter of each
actuator command (``docs/sitl-protocol.md``):

- counter > last: a new command, step the physics once with it, remember the reply, return it;
- counter == last: a retransmission (the reply was lost), return the remembered reply unchanged,
  do not step again;
- counter < last: stale (a late copy, or an autopilot that restarted without saying so): ignored,
  no step and no reply. A low counter alone never resets anything: one stray datagram with
  counter 1 used to throw the world back to t = 0 mid-flight.

Resetting takes an explicit session start (:meth:`LockstepMachine.start_session`; on the wire a
flag and an id in the command, ``docs/sitl-protocol.md`` "Sessions"): a new session id resets the simulation to
its initial state, its seed and time 0 and the counter to 0; the current session's id again is a
retransmission of the request and changes nothing.

A fresh machine behaves as if it had seen counter 0 with the initial frame (time 0, no step) as
its reply: so counter 0 returns that frame, and so does a refused command before any step.

Time is absolute: ``time_usec = steps * dt_usec`` in integers, never a float sum and never a count
of received packets (ArduPilot's JSBSim SITL drifted 9 s by counting, issue 10612).

Free-running mode: :meth:`LockstepMachine.latch` only records the newest command and
:meth:`LockstepMachine.tick` steps with it, on whatever timer the I/O shell runs; a session start
there restarts the counter but not the physics (a real vehicle keeps moving while its computer
reboots).

Who may send commands at all is not decided here: that is the server's peer lock
(:mod:`sim_vehicle.peer_lock`).

The vehicle's sonar and GPS use ``SimConfig.world`` (the simulator's own
seafloor, :mod:`sim_vehicle.world`) when one is given; ``SimConfig.bathymetry`` (the map the
autopilot flies with) stays the frame of the truth's and the GPS's geodetic positions.

No sockets and no clock here; all randomness comes from ``numpy`` generators seeded by the
config, so the same seed and the same command sequence give byte-identical datagrams.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, fields

import numpy as np

from mission.bathymetry import BathymetryMap
from mission.vehicle_interface import ActuatorCommand, SensorSample
from mission import hil_codec
from sim_vehicle.dynamics import LauvParams, LauvState
from sim_vehicle.sensors import DepthSensorParams, GpsParams, ImuNoise, SonarParams
from sim_vehicle.vehicle import SimulatedLauv

MAG_SIGMA_GAUSS = 0.005  # per horizontal axis: about 1.1 deg of compass noise on 0.25 G


@dataclass(frozen=True)
class SeedStreams:
    """The independent random streams of one seed (children of ``SeedSequence(seed)``).

    The vehicle's sensors, the compass, the t = 0 frame and the world's error field each have
    their own, so neither the compass, nor asking for the initial frame, nor a different world
    shifts the vehicle's sensor noise. New streams go at the END (spawn keys 0, 1, 2 must keep
    their meaning or every seeded run changes).
    """

    vehicle: np.random.SeedSequence
    mag: np.random.SeedSequence
    initial: np.random.SeedSequence
    world: np.random.SeedSequence


def seed_streams(seed: int) -> SeedStreams:
    return SeedStreams(*np.random.SeedSequence(seed).spawn(len(fields(SeedStreams))))


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    """Everything that defines a simulation run (and so what a reset goes back to)."""

    bathymetry: BathymetryMap = field(repr=False)  # the map: georeference of truth and GPS
    initial_state: LauvState
    dt_usec: int = 100_000
    seed: int = 0
    sysid: int = 1
    include_truth: bool = True
    params: LauvParams = field(default_factory=LauvParams)
    imu: ImuNoise = field(default_factory=ImuNoise)
    sonar: SonarParams = field(default_factory=SonarParams)
    depth_sensor: DepthSensorParams = field(default_factory=DepthSensorParams)
    gps: GpsParams = field(default_factory=GpsParams)
    current_east_m_s: float = 0.0
    current_north_m_s: float = 0.0
    # The compass's constant deviation (magnetic deviation, mounting): the magnetometer reads
    # the field of heading theta + this. 0 = a perfectly calibrated compass.
    compass_deviation_rad: float = 0.0
    mag_sigma_gauss: float = MAG_SIGMA_GAUSS
    # The true seafloor the sonar measures (a vehicle under it gets no return), in the map's
    # frame; None = the map itself.
    world: BathymetryMap | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.bathymetry, BathymetryMap):
            raise ValueError(f"SimConfig.bathymetry must be a BathymetryMap, got {type(self.bathymetry).__name__}")
        if self.world is not None:
            if not isinstance(self.world, BathymetryMap):
                raise ValueError(f"SimConfig.world must be a BathymetryMap or None, got {type(self.world).__name__}")
            # Positions are map-frame metres on both, so the frames must be one.
            if self.world.georef != self.bathymetry.georef:
                raise ValueError(
                    f"SimConfig.world {self.world.name!r} is not in the frame of map {self.bathymetry.name!r} "
                    "(sim_vehicle.world.load_world resamples a grid into it)"
                )
        if not isinstance(self.initial_state, LauvState):
            raise ValueError("SimConfig.initial_state must be a LauvState")
        if isinstance(self.dt_usec, bool) or not isinstance(self.dt_usec, int) or self.dt_usec <= 0:
            raise ValueError(f"SimConfig.dt_usec must be a positive integer, got {self.dt_usec!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"SimConfig.seed must be a non-negative integer, got {self.seed!r}")
        if isinstance(self.sysid, bool) or not isinstance(self.sysid, int) or not 1 <= self.sysid <= 255:
            raise ValueError(f"SimConfig.sysid must be in 1..255, got {self.sysid!r}")
        for name in ("current_east_m_s", "current_north_m_s", "mag_sigma_gauss", "compass_deviation_rad"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"SimConfig.{name} must be finite, got {getattr(self, name)!r}")
        if self.mag_sigma_gauss < 0:
            raise ValueError(f"SimConfig.mag_sigma_gauss must be >= 0, got {self.mag_sigma_gauss!r}")

    @property
    def dt_s(self) -> float:
        return self.dt_usec / 1e6

    @property
    def seafloor(self) -> BathymetryMap:
        """The seafloor the vehicle's sensors see: the world if given, else the map."""
        return self.world if self.world is not None else self.bathymetry


class FrameSimulator:
    """The simulated LAUV plus the sensor-frame encoder: a step returns the datagram to send."""

    def __init__(self, config: SimConfig, *, mav: hil_codec.MAVLink | None = None) -> None:
        self._config = config
        # The sequence number belongs to the link, not the run: it is not reset with the physics.
        self._mav = mav if mav is not None else hil_codec.MAVLink(
            None, srcSystem=config.sysid, srcComponent=hil_codec.SIM_COMPONENT_ID
        )
        self._dt_s = config.dt_s
        self.reset()

    @property
    def config(self) -> SimConfig:
        return self._config

    @property
    def mav(self) -> hil_codec.MAVLink:
        """The link's encoder (the simulator's identity and sequence): for any other message the
        simulator sends, e.g. a session start's COMMAND_ACK."""
        return self._mav

    @property
    def steps(self) -> int:
        return self._steps

    @property
    def time_usec(self) -> int:
        return self._steps * self._config.dt_usec

    @property
    def state(self) -> LauvState:
        """Ground truth now."""
        return self._vehicle.state

    @property
    def idle_command(self) -> ActuatorCommand:
        """What the actuators hold before any command: no thrust, no torque, stay at this depth."""
        return ActuatorCommand(thrust_n=0.0, yaw_torque_n_m=0.0, depth_cmd_m=self._config.initial_state.depth_m)

    def reset(self) -> None:
        """Back to the initial state, time 0 and the seed's random streams."""
        cfg = self._config
        streams = seed_streams(cfg.seed)  # the world's stream is used where the world is made
        self._vehicle = self._make_vehicle(np.random.default_rng(streams.vehicle))
        self._mag_rng = np.random.default_rng(streams.mag)
        self._initial_seq = streams.initial
        self._steps = 0

    def _make_vehicle(self, rng: np.random.Generator) -> SimulatedLauv:
        cfg = self._config
        return SimulatedLauv(
            cfg.seafloor,
            initial_state=cfg.initial_state,
            rng=rng,
            params=cfg.params,
            imu=cfg.imu,
            sonar=cfg.sonar,
            depth_sensor=cfg.depth_sensor,
            gps=cfg.gps,
            current_east_m_s=cfg.current_east_m_s,
            current_north_m_s=cfg.current_north_m_s,
        )

    def initial_frame(self) -> bytes:
        """The frame at time 0 (no step), a pure function of the seed."""
        rng = np.random.default_rng(self._initial_seq)
        vehicle = self._make_vehicle(rng)
        st = vehicle.state
        return self._encode(vehicle.sample(), st, 0, rng, accel=(0.0, 0.0), down_m_s=0.0)

    def step(self, cmd: ActuatorCommand) -> bytes:
        """Hold ``cmd`` for dt, then encode the sensors at the new time."""
        before = self._vehicle.state
        sample = self._vehicle.step(cmd, self._dt_s)
        self._steps += 1
        after = self._vehicle.state
        inv_dt = 1.0 / self._dt_s
        accel = ((after.u_m_s - before.u_m_s) * inv_dt, (after.v_m_s - before.v_m_s) * inv_dt)
        down = (after.depth_m - before.depth_m) * inv_dt
        return self._encode(sample, after, self.time_usec, self._mag_rng, accel=accel, down_m_s=down)

    def _encode(
        self,
        sample: SensorSample,
        after: LauvState,
        time_usec: int,
        mag_rng: np.random.Generator,
        *,
        accel: tuple[float, float],
        down_m_s: float,
    ) -> bytes:
        cfg = self._config
        # Two draws always, whatever the heading, so the compass stream stays aligned.
        noise = mag_rng.standard_normal(2)
        mx, my = hil_codec.earth_field_body_gauss(after.theta_rad + cfg.compass_deviation_rad)
        mag = (mx + cfg.mag_sigma_gauss * float(noise[0]), my + cfg.mag_sigma_gauss * float(noise[1]))
        c, s = math.cos(after.theta_rad), math.sin(after.theta_rad)
        ve = c * after.u_m_s - s * after.v_m_s + cfg.current_east_m_s
        vn = s * after.u_m_s + c * after.v_m_s + cfg.current_north_m_s
        truth = None
        if cfg.include_truth:
            lat, lon = cfg.bathymetry.to_geodetic(after.east_m, after.north_m)
            truth = hil_codec.truth_from_state(
                after,
                time_s=time_usec / 1e6,
                lat_deg=float(lat),
                lon_deg=float(lon),
                current_east_m_s=cfg.current_east_m_s,
                current_north_m_s=cfg.current_north_m_s,
                down_m_s=down_m_s,
                accel_u_m_s2=accel[0],
                accel_v_m_s2=accel[1],
            )
        return hil_codec.encode_sensor_frame(
            sample,
            mav=self._mav,
            time_usec=time_usec,
            mag_body_gauss=mag,
            sonar=cfg.sonar,
            ground_velocity_ned_m_s=(vn, ve, down_m_s),
            truth=truth,
        )


class LockstepEvent(enum.Enum):
    STEPPED = "stepped"  # a new counter: the physics advanced one dt
    RETRANSMITTED = "retransmitted"  # same counter (or a refused command): last reply re-sent
    STALE = "stale"  # a lower counter: ignored (no step, no reply; only a session start resets)
    LATCHED = "latched"  # free-running: the command will be used by the next ticks
    IGNORED = "ignored"  # free-running: a duplicate counter


class SessionEvent(enum.Enum):
    STARTED = "started"  # a new session id: counter back to 0 (lockstep: the world back to t = 0)
    DUPLICATE = "duplicate"  # the current session's id again (the request was resent): no change


@dataclass(frozen=True)
class Reply:
    datagram: bytes | None  # what to send back now (None: nothing, free-running latch)
    event: LockstepEvent


class LockstepMachine:
    """The frame-counter rule over a :class:`FrameSimulator` (module docstring)."""

    def __init__(self, sim: FrameSimulator) -> None:
        self._sim = sim
        self._last_counter = 0
        self._last_reply: bytes | None = None  # None = the initial frame, made when first needed
        self._latest_cmd = sim.idle_command
        self._session_id: int | None = None  # None: no session started (a fresh simulator)

    @property
    def last_counter(self) -> int:
        return self._last_counter

    @property
    def time_usec(self) -> int:
        return self._sim.time_usec

    @property
    def latest_command(self) -> ActuatorCommand:
        return self._latest_cmd

    @property
    def simulator(self) -> FrameSimulator:
        return self._sim

    @property
    def session_id(self) -> int | None:
        return self._session_id

    def start_session(self, session_id: int, *, reset_world: bool = True) -> SessionEvent:
        """An explicit session start: a new id restarts the counter and, with ``reset_world``
        (lockstep), resets the simulation (:meth:`reset`); the current id again changes nothing,
        so a retransmitted request cannot reset a session that has moved on."""
        if session_id == self._session_id:
            return SessionEvent.DUPLICATE
        self._session_id = session_id
        if reset_world:
            self.reset()
        else:
            self._last_counter = 0  # free-running: the vehicle keeps moving; only the count restarts
        return SessionEvent.STARTED

    def end_session(self) -> None:
        """Forget the session id (the peer changed: its ids are not comparable with the old one's)."""
        self._session_id = None

    def on_command(self, cmd: ActuatorCommand, frame_counter: int) -> Reply:
        """Lockstep: one actuator command in, the datagram to send back out (None: stale)."""
        if frame_counter < 0:
            raise ValueError(f"frame_counter must be >= 0, got {frame_counter}")
        if frame_counter < self._last_counter:
            return Reply(None, LockstepEvent.STALE)
        if frame_counter == self._last_counter:
            # Same counter: never step twice for one command. (At counter 0 this is the initial
            # frame: a fresh or just-reset simulation has "seen" counter 0.)
            return Reply(self.last_reply(), LockstepEvent.RETRANSMITTED)
        self._last_counter = frame_counter
        self._latest_cmd = cmd
        self._last_reply = self._sim.step(cmd)
        return Reply(self._last_reply, LockstepEvent.STEPPED)

    def on_refused(self) -> Reply:
        """A command that could not be used (e.g. NaN): treat it as a retransmission."""
        return Reply(self.last_reply(), LockstepEvent.RETRANSMITTED)

    def last_reply(self) -> bytes:
        if self._last_reply is None:
            self._last_reply = self._sim.initial_frame()
        return self._last_reply

    def reset(self) -> None:
        """The simulation back to its initial state, time 0 and seed; counter back to 0."""
        self._sim.reset()
        self._last_counter = 0
        self._last_reply = None
        self._latest_cmd = self._sim.idle_command

    # --- free-running -------------------------------------------------------------------------
    def latch(self, cmd: ActuatorCommand, frame_counter: int) -> Reply:
        """Free-running: remember ``cmd`` for the next ticks (no physics step here).

        A repeated counter is a duplicate and a lower one stale: neither changes anything. An
        autopilot that restarts says so with a session start (``start_session(...,
        reset_world=False)``: the counter restarts, the vehicle keeps moving).
        """
        if frame_counter < self._last_counter:
            return Reply(None, LockstepEvent.STALE)
        if frame_counter == self._last_counter:
            return Reply(None, LockstepEvent.IGNORED)
        self._last_counter = frame_counter
        self._latest_cmd = cmd
        return Reply(None, LockstepEvent.LATCHED)

    def tick(self) -> bytes:
        """Free-running: step once with the latest command; return the datagram."""
        self._last_reply = self._sim.step(self._latest_cmd)
        return self._last_reply
