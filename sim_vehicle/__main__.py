"""``lauv-sim``: the simulated LAUV as a process serving MAVLink 2 HIL over UDP (lockstep SITL).

Arguments are parsed here, at the edge, into frozen config dataclasses
(:class:`~sim_vehicle.lockstep.SimConfig`, :class:`~sim_vehicle.server.ServerConfig`); an invalid
value is an argparse error naming the option (exit status 2). :func:`main` takes the configs.
Once the socket is bound, exactly one line goes to stdout:

    LAUV-SIM READY udp://127.0.0.1:<port> sysid=<n> map=<name>

The vehicle measures the world (``--world-error-m``, ``--world``; :mod:`sim_vehicle.world`), not
the map the autopilot flies with; ``--map`` stays the frame of positions and the start pose.

It serves one autopilot address, ``--autopilot`` or the first one heard, and ignores every other
(:mod:`sim_vehicle.peer_lock`); only a session start from that autopilot resets the simulation.

Logs go to stderr. SIGINT / SIGTERM stop the server cleanly (exit status 0).
The wire protocol is ``docs/sitl-protocol.md``.
"""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import logging
import math
import re
import signal
import sys
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mission.cli_types import (
    finite as _finite,
    int_in as _int_in,
    non_negative as _non_negative,
    positive as _positive,
    probability as _probability,
)
from mission.bathymetry import BathymetryMap, MapError
from mission.builtin_maps import SALISH_START_EN_M, TOY_START_EN_M
from mission.flight_profile import TABLE1_SAMPLE_TIME_S
from mission.maps import BUILTIN_MAPS, load_map
from sim_vehicle.dynamics import LauvParams, LauvState
from sim_vehicle.lockstep import FrameSimulator, LockstepMachine, SimConfig, seed_streams
from sim_vehicle.peer_lock import DEFAULT_TAKEOVER_AFTER_S, PeerLockParams
from sim_vehicle.sensors import ImuNoise, SonarParams, table1_imu
from sim_vehicle.server import BoundServer, Mode, ServerConfig, is_loopback_host, serve
from sim_vehicle.world import WorldParams, load_world, make_world, world_difference_m

from telemetry.options import DEFAULT_ENDPOINT, ZenohOptions, add_zenoh_arguments, options_or_exit
from telemetry.publisher import TelemetryConnectError, TelemetryPublisher

log = logging.getLogger("sim_vehicle")

DEFAULT_START_EN_M: dict[str, tuple[float, float]] = {"toy": TOY_START_EN_M, "salish-sea": SALISH_START_EN_M}
DEFAULT_HEADING_DEG = 90.0  # east = the paper's theta = 0
MAX_DT_S = 60.0
_LISTEN_RE = re.compile(r"^udp://(?:\[(?P<v6>[^\]]+)\]|(?P<host>[^:/\[\]]+)):(?P<port>\d{1,5})$")
# --autopilot: HOST:PORT, [V6]:PORT, optionally as udp://...; an IP literal or localhost (the lock
# compares addresses, so a name would need a resolution the simulator does not do).
_PEER_RE = re.compile(r"^(?:udp://)?(?:\[(?P<v6>[^\]]+)\]|(?P<host>[^:/\[\]]+)):(?P<port>\d{1,5})$")


@dataclass(frozen=True, kw_only=True)
class Listen:
    host: str
    port: int


@dataclass(frozen=True, kw_only=True)
class CliConfig:
    """Everything ``lauv-sim`` was asked to do, before the map is loaded."""

    map_spec: str
    start_east_m: float | None  # None = the map's default start
    start_north_m: float | None
    start_heading_deg: float  # from north, clockwise
    start_depth_m: float
    dt_usec: int
    seed: int
    sysid: int
    include_truth: bool
    zenoh: ZenohOptions
    sonar: SonarParams
    imu: ImuNoise
    current_east_m_s: float
    current_north_m_s: float
    compass_deviation_rad: float
    world: WorldParams  # the error field added to the map to make the world
    world_spec: str | None  # --world: a grid that is the world instead
    server: ServerConfig
    log_level: str


# --- argparse value types (their messages name the option through argparse) ---------------------
def _dt_usec(text: str) -> int:
    value = _finite(text)
    if not 0 < value <= MAX_DT_S:
        raise argparse.ArgumentTypeError(f"must be in (0, {MAX_DT_S:g}] seconds, got {text!r}")
    usec = round(value * 1e6)
    # Simulation time is kept in integer microseconds, so dt must be a whole number of them.
    if usec < 1 or abs(value * 1e6 - usec) > 1e-3:
        raise argparse.ArgumentTypeError(f"must be a whole number of microseconds, got {text!r}")
    return usec


def _listen(text: str) -> Listen:
    m = _LISTEN_RE.match(text.strip())
    if m is None:
        raise argparse.ArgumentTypeError(f"expected udp://HOST:PORT (e.g. udp://127.0.0.1:0), got {text!r}")
    port = int(m["port"])
    if port > 65535:
        raise argparse.ArgumentTypeError(f"port must be in 0..65535, got {port}")
    return Listen(host=m["v6"] or m["host"], port=port)


def _peer(text: str) -> tuple[str, int]:
    m = _PEER_RE.match(text.strip())
    if m is None:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT (e.g. 127.0.0.1:14600 or [::1]:14600), got {text!r}")
    host, port = m["v6"] or m["host"], int(m["port"])
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port must be in 1..65535 (the autopilot's own sending port), got {port}")
    if host.lower() == "localhost":
        host = "127.0.0.1"
    try:
        ipaddress.ip_address(host)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{host!r} is not an IP address (or localhost)") from None
    return (host, port)


def _ip_version(host: str) -> int | None:
    """4 or 6 for an IP literal (localhost = 4, as it is bound); None for anything else."""
    if host.lower() == "localhost":
        return 4
    try:
        return ipaddress.ip_address(host).version
    except ValueError:
        return None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="lauv-sim",
        description=(
            "The simulated LAUV as a MAVLink 2 HIL simulator over UDP (lockstep SITL). Answers each "
            "HIL_ACTUATOR_CONTROLS with one datagram [HIL_STATE_QUATERNION] DISTANCE_SENSOR [HIL_GPS] "
            "HIL_SENSOR. Prints 'LAUV-SIM READY udp://HOST:PORT sysid=N map=NAME' once bound. "
            "Protocol: docs/sitl-protocol.md."
        ),
    )
    p.add_argument("--map", default="toy", metavar="NAME|FILE",
                   help=f"bathymetry: a built-in map ({', '.join(BUILTIN_MAPS)}) or a map file (default: toy)")
    p.add_argument("--listen", type=_listen, default=Listen(host="127.0.0.1", port=0), metavar="udp://HOST:PORT",
                   help="address to bind (default udp://127.0.0.1:0, port 0 = chosen by the OS); "
                        "non-loopback hosts are refused unless --allow-remote")
    p.add_argument("--allow-remote", action="store_true",
                   help="allow --listen (and --autopilot) on a non-loopback address")
    p.add_argument("--autopilot", type=_peer, default=None, metavar="HOST:PORT",
                   help="serve only the autopilot sending from this address (its port, not ours), for good; "
                        "default: the first address that sends a valid command. Loopback unless --allow-remote")
    p.add_argument("--takeover-after-s", type=_positive, default=None, metavar="SECONDS",
                   help="after the served autopilot has been silent this long (wall time), a session start from "
                        f"another address may take the simulator over (default {DEFAULT_TAKEOVER_AFTER_S:g}; "
                        "not with --autopilot, which is never taken over)")
    p.add_argument("--sysid", type=_int_in(1, 255), default=1, metavar="N",
                   help="MAVLink system id the simulator sends with (component 200, IMU) (default 1)")
    p.add_argument("--seed", type=_int_in(0, 2**63 - 1), default=0, metavar="N",
                   help="random seed of every sensor noise stream and of the world's error field (default 0)")
    p.add_argument("--dt", type=_dt_usec, default=100_000, metavar="SECONDS",
                   help="physics step / sample time, a whole number of microseconds (default 0.1). The IMU's "
                        f"Table 1 sigmas are per sample at {TABLE1_SAMPLE_TIME_S:g} s: at another dt they are "
                        f"scaled by sqrt({TABLE1_SAMPLE_TIME_S:g} / dt) (the same noise density; 1 at "
                        f"{TABLE1_SAMPLE_TIME_S:g} s, 0.45 at 0.1 s); biases are not scaled")
    g = p.add_argument_group("start pose")
    g.add_argument("--start-east", type=_finite, metavar="M",
                   help="start east in the map frame (default: the map's start, toy 15; a file map's centre)")
    g.add_argument("--start-north", type=_finite, metavar="M", help="start north (default: toy 15)")
    g.add_argument("--start-heading-deg", type=_finite, default=DEFAULT_HEADING_DEG, metavar="DEG",
                   help="start heading from NORTH, clockwise, as a ground station shows it (default 90 = east)")
    g.add_argument("--start-depth", type=_non_negative, default=0.0, metavar="M",
                   help="start depth, positive down (default 0: at the surface, with GPS)")
    g = p.add_argument_group("timing")
    mode = g.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="mode", action="store_const", const=Mode.LOCKSTEP,
                      help="step the physics once per new actuator frame counter (default)")
    mode.add_argument("--realtime", dest="mode", action="store_const", const=Mode.REALTIME,
                      help="free-running: step on a timer at --speedup x real time and send each frame "
                           "to the latest autopilot address")
    g.add_argument("--speedup", type=_non_negative, default=None, metavar="X",
                   help="lockstep: at most X times real time, 0 = as fast as possible (default 0); "
                        "realtime: X times real time (default 1)")
    g = p.add_argument_group("faults and environment")
    g.add_argument("--sonar-dropout", type=_probability, default=0.0, metavar="P",
                   help="probability that a sonar ping gives no return (default 0)")
    g.add_argument("--sonar-max-range", type=_finite, default=SonarParams().max_range_m, metavar="M",
                   help=f"sonar maximum range (default {SonarParams().max_range_m:g})")
    g.add_argument("--imu-accel-bias", type=_finite, default=0.0, metavar="M_S2",
                   help="extra accelerometer bias on both axes, on top of Table 1 (default 0)")
    g.add_argument("--imu-gyro-bias", type=_finite, default=0.0, metavar="RAD_S",
                   help="extra gyro bias, on top of Table 1 (default 0)")
    g.add_argument("--current-east", type=_finite, default=0.0, metavar="M_S", help="water current east (default 0)")
    g.add_argument("--current-north", type=_finite, default=0.0, metavar="M_S", help="water current north (default 0)")
    g.add_argument("--compass-deviation-deg", type=_finite, default=0.0, metavar="DEG",
                   help="constant deviation of the magnetometer's heading (default 0; lauv-sitl draws one per "
                        "seed on survey maps)")
    g = p.add_argument_group(
        "the world (the simulator's own seafloor; the autopilot only has --map)",
        description="By default the sonar measures the map itself, which makes terrain navigation look perfect.",
    )
    g.add_argument("--world-error-m", type=_non_negative, default=0.0, metavar="SIGMA",
                   help="std of a smooth Gaussian error field added to the map to make the seafloor the "
                        "vehicle measures, seeded from --seed (default 0 = the map itself)")
    g.add_argument("--world-error-length-m", type=_positive, default=None, metavar="L",
                   help="correlation length of that field, exp(-r^2 / (2 L^2)) (default: 2 map cells)")
    g.add_argument("--world", default=None, metavar="NAME|FILE",
                   help="another grid (e.g. a finer survey of the same area) as the seafloor; it must cover "
                        "at least half of the map")
    p.add_argument("--no-truth", dest="truth", action="store_false",
                   help="do not send HIL_STATE_QUATERNION (ground truth)")
    p.add_argument("--log-level", default="INFO", type=str.upper,
                   choices=["DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"], help="stderr log level (default INFO)")
    # Ground truth also goes to lauv/<id>/sim/truth; by default the simulator connects to the
    # autopilot's loopback listener (docs/telemetry.md).
    add_zenoh_arguments(p, default_connect=(DEFAULT_ENDPOINT,))
    return p


def parse_config(argv: Sequence[str] | None, parser: argparse.ArgumentParser | None = None) -> CliConfig:
    """Arguments -> :class:`CliConfig`; invalid values exit 2 through ``parser.error``."""
    parser = parser or build_parser()
    a = parser.parse_args(argv)
    mode = a.mode or Mode.LOCKSTEP
    speedup = a.speedup if a.speedup is not None else (1.0 if mode is Mode.REALTIME else 0.0)
    if mode is Mode.REALTIME and speedup <= 0:
        parser.error("argument --speedup: must be > 0 with --realtime")
    # Refused here, before anything is bound or sent.
    if not a.allow_remote and not is_loopback_host(a.listen.host):
        parser.error(
            f"argument --listen: {a.listen.host} is not a loopback address; "
            "the simulator only listens on loopback unless --allow-remote is given"
        )
    if (a.start_east is None) != (a.start_north is None):
        parser.error("argument --start-east/--start-north: give both or neither")
    try:
        sonar = SonarParams(dropout_probability=a.sonar_dropout, max_range_m=a.sonar_max_range)
    except ValueError as exc:
        parser.error(f"argument --sonar-max-range: {exc}")
    imu = table1_imu(a.dt / 1e6, extra_accel_bias_m_s2=a.imu_accel_bias, extra_gyro_bias_rad_s=a.imu_gyro_bias)
    max_depth_m = LauvParams().max_depth_m
    if a.start_depth > max_depth_m:
        parser.error(f"argument --start-depth: must be <= {max_depth_m:g} m (the LAUV rating), got {a.start_depth:g}")
    peer_lock = _peer_lock_params(parser, a)
    try:
        server = ServerConfig(
            host=a.listen.host, port=a.listen.port, mode=mode, speedup=speedup, allow_remote=a.allow_remote,
            peer_lock=peer_lock,
        )
    except ValueError as exc:
        parser.error(f"argument --listen/--speedup: {exc}")
    if a.world is not None and a.world_error_m > 0:
        parser.error("argument --world: not allowed with --world-error-m > 0 (the loaded grid is the world)")
    if a.world is not None and a.world_error_length_m is not None:
        parser.error("argument --world: not allowed with --world-error-length-m (it shapes --world-error-m)")
    try:
        world = WorldParams(error_sigma_m=a.world_error_m, error_length_m=a.world_error_length_m)
    except ValueError as exc:
        parser.error(f"argument --world-error-m/--world-error-length-m: {exc}")
    zenoh_options = options_or_exit(parser, a)
    return CliConfig(
        zenoh=zenoh_options,
        map_spec=a.map,
        start_east_m=a.start_east,
        start_north_m=a.start_north,
        start_heading_deg=a.start_heading_deg,
        start_depth_m=a.start_depth,
        dt_usec=a.dt,
        seed=a.seed,
        sysid=a.sysid,
        include_truth=a.truth,
        sonar=sonar,
        imu=imu,
        current_east_m_s=a.current_east,
        current_north_m_s=a.current_north,
        compass_deviation_rad=math.radians(a.compass_deviation_deg),
        world=world,
        world_spec=a.world,
        server=server,
        log_level=a.log_level,
    )


def _peer_lock_params(parser: argparse.ArgumentParser, a: argparse.Namespace) -> PeerLockParams:
    """--autopilot / --takeover-after-s -> PeerLockParams; refused here, before anything is bound."""
    if a.autopilot is None:
        takeover = a.takeover_after_s if a.takeover_after_s is not None else DEFAULT_TAKEOVER_AFTER_S
        return PeerLockParams(takeover_after_s=takeover)
    if a.takeover_after_s is not None:
        parser.error("argument --takeover-after-s: not allowed with --autopilot (a pinned autopilot is never "
                     "taken over)")
    host, port = a.autopilot
    if not a.allow_remote and not is_loopback_host(host):
        parser.error(f"argument --autopilot: {host} is not a loopback address; "
                     "the simulator only serves a loopback autopilot unless --allow-remote is given")
    listen_version, peer_version = _ip_version(a.listen.host), _ip_version(host)
    # An IPv4 autopilot cannot reach an IPv6 socket (or the reverse), except a dual-stack "::".
    if listen_version is not None and listen_version != peer_version and a.listen.host != "::":
        parser.error(f"argument --autopilot: an IPv{peer_version} address cannot reach a simulator listening on "
                     f"{a.listen.host} (IPv{listen_version})")
    return PeerLockParams(pinned=(host, port))


def theta_from_heading_deg(heading_deg: float) -> float:
    """Ground-station heading (from north, clockwise) -> the paper's theta (from east, ccw)."""
    theta = math.radians(90.0 - heading_deg)
    return (theta + math.pi) % (2.0 * math.pi) - math.pi


def default_start_en_m(bathymetry: BathymetryMap, map_spec: str) -> tuple[float, float]:
    """A built-in map's experiment start, else the centre of the map's extent."""
    key = map_spec.strip().lower()
    if key in DEFAULT_START_EN_M:
        return DEFAULT_START_EN_M[key]
    e0, e1, n0, n1 = bathymetry.extent_m
    return (0.5 * (e0 + e1), 0.5 * (n0 + n1))


def build_world(cli: CliConfig, bathymetry: BathymetryMap) -> BathymetryMap | None:
    """The seafloor the vehicle measures: ``--world``, the map plus ``--world-error-m``, or None
    (the map itself). Raises MapError for a ``--world`` grid that cannot be used, ValueError for
    an error field that cannot be made on this map."""
    if cli.world_spec is not None:
        world = load_world(cli.world_spec, bathymetry)
    elif cli.world.error_sigma_m > 0:
        # Its own child of the seed, so a different world leaves the sensor noise unchanged.
        world = make_world(bathymetry, cli.world, np.random.default_rng(seed_streams(cli.seed).world))
    else:
        log.info("world: the map itself (no --world-error-m or --world): the sonar measures the autopilot's map")
        return None
    diff = world_difference_m(world, bathymetry)
    log.info(
        "world %s: %dx%d cells of %g m, differs from map %s by rms %.3g m, max %.3g m (%d nodes)",
        world.name, *world.shape, world.cell_m, bathymetry.name, diff["rms_m"], diff["max_m"], diff["nodes"],
    )
    return world


def sim_config(cli: CliConfig, bathymetry: BathymetryMap, world: BathymetryMap | None = None) -> SimConfig:
    if cli.start_east_m is None or cli.start_north_m is None:
        east, north = default_start_en_m(bathymetry, cli.map_spec)
    else:
        east, north = cli.start_east_m, cli.start_north_m
    state = LauvState(
        east_m=east, north_m=north, theta_rad=theta_from_heading_deg(cli.start_heading_deg),
        u_m_s=0.0, v_m_s=0.0, r_rad_s=0.0, depth_m=cli.start_depth_m,
    )
    return SimConfig(
        bathymetry=bathymetry,
        world=world,
        initial_state=state,
        dt_usec=cli.dt_usec,
        seed=cli.seed,
        sysid=cli.sysid,
        include_truth=cli.include_truth,
        imu=cli.imu,
        sonar=cli.sonar,
        current_east_m_s=cli.current_east_m_s,
        current_north_m_s=cli.current_north_m_s,
        compass_deviation_rad=cli.compass_deviation_rad,
    )


def main(sim: SimConfig, server: ServerConfig, telemetry: TelemetryPublisher | None = None) -> int:
    """Run the simulator until SIGINT/SIGTERM; returns the exit status."""
    machine = LockstepMachine(FrameSimulator(sim))
    map_name = sim.bathymetry.name

    def ready(bound: BoundServer) -> None:
        # The one line on stdout: launchers and tests wait for it (readiness by handshake).
        print(f"LAUV-SIM READY {bound.url} sysid={sim.sysid} map={map_name}", flush=True)
        st = sim.initial_state
        log.info(
            "serving %s (seafloor %s) on %s: start (%.1f, %.1f) m, heading %.1f deg from north, depth %.1f m, "
            "dt %.6g s, %s",
            map_name, sim.seafloor.name, bound.url, st.east_m, st.north_m,
            math.degrees(math.pi / 2 - st.theta_rad) % 360.0, st.depth_m, sim.dt_s, server.mode.value,
        )

    async def run() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await serve(machine, server, sysid=sim.sysid, on_ready=ready, stop=stop, telemetry=telemetry)

    asyncio.run(run())
    return 0


def cli(argv: Sequence[str] | None = None) -> None:
    """Console entry point ``lauv-sim``."""
    parser = build_parser()
    config = parse_config(argv, parser)
    logging.basicConfig(
        stream=sys.stderr, level=config.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        bathymetry = load_map(config.map_spec)
    except MapError as exc:
        parser.error(f"argument --map: {exc}")
    try:
        world = build_world(config, bathymetry)
    except MapError as exc:  # before ValueError: a MapError is one
        parser.error(f"argument --world: {exc}")
    except ValueError as exc:
        parser.error(f"argument --world-error-m/--world-error-length-m: {exc}")
    try:
        sim = sim_config(config, bathymetry, world)
    except ValueError as exc:
        parser.error(str(exc))
    try:
        telemetry = TelemetryPublisher.open(config.zenoh, system_id=sim.sysid, role="sim")
    except TelemetryConnectError as exc:
        log.error("%s", exc)
        sys.exit(1)
    try:
        status = main(sim, config.server, telemetry)
    except OSError as exc:  # e.g. the port is taken
        log.error("cannot serve on %s:%d: %s", config.server.host, config.server.port, exc)
        status = 1
    finally:
        telemetry.close()
    sys.exit(status)


if __name__ == "__main__":
    cli()
