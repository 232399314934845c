"""``lauv-autopilot``: the terrain-navigation autopilot as a MAVLink vehicle in front of ``lauv-sim``.

Arguments are parsed here into a frozen :class:`~autopilot.service.config.ServiceConfig` and
handed to :func:`autopilot.service.service.main`. Once every socket is bound and the first
sensor frame has arrived, exactly one line goes to stdout:

    LAUV-AUTOPILOT READY gcs=udpin://127.0.0.1:<port>,udpout://127.0.0.1:14550 sim=udp://HOST:PORT sysid=N

Logs go to stderr. SIGINT / SIGTERM stop it (exit status 0). See ``docs/autopilot.md``.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from autopilot.service.config import DEFAULT_GCS_URLS, GCS_FAILSAFE_ACTIONS, GCS_SCHEMES, ServiceConfig, default_state_dir
from autopilot.service.links import LinkUrl, LinkUrlError, parse_link_url
from mission.cli_types import int_in as _int_in, non_negative as _non_negative, positive as _positive
from mission.signing import SigningKeyError, load_key_file
from telemetry.options import DEFAULT_ENDPOINT, add_zenoh_arguments, options_or_exit


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="lauv-autopilot",
        description=(
            "Terrain-navigation autopilot (particle filter on bathymetry, localization-aware planner) "
            "as a MAVLink 2 submarine, driving lauv-sim over the HIL lockstep protocol. Prints "
            "'LAUV-AUTOPILOT READY gcs=... sim=... sysid=N' once bound and the first sensor frame arrived."
        ),
    )
    p.add_argument("--sim", required=True, metavar="udp://HOST:PORT", help="the simulator (its READY line's URL)")
    p.add_argument("--gcs", action="append", metavar="URL",
                   help="ground-station link, repeatable: udpin://HOST:PORT (listen, answer whoever talks; "
                        "port 0 = OS-chosen), udpout://HOST:PORT (send to a listening GCS), tcpin://HOST:PORT "
                        "(listen for TCP connections, one GCS each, as ArduPilot SITL's 5760; port 0 = OS-chosen) "
                        "or serial:///dev/DEVICE:BAUD (also ?baud=BAUD; a telemetry radio or USB link, default "
                        f"57600) (default: {' and '.join(DEFAULT_GCS_URLS)}, as PX4 SITL)")
    p.add_argument("--allow-remote", action="store_true", help="allow non-loopback addresses")
    p.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                   help="MAVLink 2 signing key: a file of 32 raw bytes, 64 hex digits, or 'passphrase:WORD' "
                        "(MAVProxy's 'signing key WORD'); ground stations must then sign, unsigned, wrongly signed "
                        "and replayed frames are refused (default: the key a SETUP_SIGNING stored, else off)")
    p.add_argument("--require-signing", action="store_true",
                   help="refuse to start without a signing key, and refuse SETUP_SIGNING's 'signing off'")
    p.add_argument("--secure-gcs", action="append", metavar="URL", default=None,
                   help="a loopback ground-station link (udpin:// or udpout://, repeatable) trusted like "
                        "ArduPilot's USB port: SETUP_SIGNING is accepted there, and unsigned frames")
    p.add_argument("--map", default="toy", metavar="NAME|FILE", help="bathymetry map (default toy; must match the sim's)")
    p.add_argument("--sysid", type=_int_in(1, 255), default=1, metavar="N", help="MAVLink system id (default 1)")
    p.add_argument("--state-dir", type=Path, default=None, metavar="DIR",
                   help=f"parameters and logs (default {default_state_dir()})")
    p.add_argument("--tlog", type=Path, default=None, metavar="FILE", help="telemetry log (default: in --state-dir)")
    p.add_argument("--particles", type=_int_in(10, 100000), default=None, metavar="N",
                   help="particles M (parameter PF_PARTICLES; default: the stored value, else the map's flight profile: 200 on the toy, 10000 on survey maps)")
    p.add_argument("--seed", type=_int_in(0, 2**63 - 1), default=None, metavar="N",
                   help="random seed of the particle filter (default: fresh entropy, logged)")
    p.add_argument("--vehicle-depth", type=_non_negative, default=None, metavar="M",
                   help="mission depth (parameter NAV_DEPTH; default stored value or 20)")
    p.add_argument("--gcs-failsafe", choices=GCS_FAILSAFE_ACTIONS, default=None,
                   help="on ground-station loss (parameter FS_GCS_ENABLE; default stored value or continue)")
    p.add_argument("--gcs-timeout", type=_positive, default=None, metavar="S",
                   help="ground-station loss after S s without HEARTBEAT (FS_GCS_TIMEOUT; default 5)")
    p.add_argument("--sim-timeout", type=_positive, default=None, metavar="S",
                   help="simulator loss after S s (wall clock) without a frame (FS_SIM_TIMEOUT; default 2)")
    timing = p.add_mutually_exclusive_group()
    timing.add_argument("--lockstep", dest="lockstep", action="store_true", default=True,
                        help="step the simulator frame by frame (default; the simulator must run --lockstep)")
    timing.add_argument("--realtime", dest="lockstep", action="store_false",
                        help="answer a free-running simulator (lauv-sim --realtime)")
    p.add_argument("--log-level", default="INFO", type=str.upper,
                   choices=["DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"], help="stderr log level (default INFO)")
    # Telemetry: the autopilot listens on a loopback endpoint; the simulator and monitors connect.
    add_zenoh_arguments(p, default_listen=(DEFAULT_ENDPOINT,))
    return p


def parse_config(argv: Sequence[str] | None, parser: argparse.ArgumentParser | None = None) -> tuple[ServiceConfig, str]:
    """Arguments -> (ServiceConfig, log level); invalid values exit 2 through ``parser.error``."""
    parser = parser or build_parser()
    a = parser.parse_args(argv)
    try:
        sim = parse_link_url(a.sim, schemes=("udp",), allow_remote=a.allow_remote)
    except LinkUrlError as exc:
        parser.error(f"argument --sim: {exc}")
    gcs: list[LinkUrl] = []
    for text in a.gcs or DEFAULT_GCS_URLS:
        try:
            gcs.append(parse_link_url(text, schemes=GCS_SCHEMES, allow_remote=a.allow_remote))
        except LinkUrlError as exc:
            parser.error(f"argument --gcs: {exc}")
    secure: list[LinkUrl] = []
    for text in a.secure_gcs or ():
        try:
            secure.append(parse_link_url(text, schemes=("udpin", "udpout"), allow_remote=False))
        except LinkUrlError as exc:
            parser.error(f"argument --secure-gcs: {exc} (a secure link is loopback only)")
    signing_key = None
    if a.signing_key is not None:
        try:
            signing_key = load_key_file(a.signing_key)
        except SigningKeyError as exc:
            parser.error(f"argument --signing-key: {exc}")
    zenoh_options = options_or_exit(parser, a)
    try:
        config = ServiceConfig(
            zenoh=zenoh_options,
            sim=sim,
            gcs=tuple(gcs),
            map_spec=a.map,
            state_dir=a.state_dir if a.state_dir is not None else default_state_dir(),
            tlog_path=a.tlog,
            seed=a.seed,
            lockstep=a.lockstep,
            allow_remote=a.allow_remote,
            sysid=a.sysid,
            particles=a.particles,
            vehicle_depth_m=a.vehicle_depth,
            gcs_failsafe=a.gcs_failsafe,
            gcs_timeout_s=a.gcs_timeout,
            sim_timeout_s=a.sim_timeout,
            signing_key=signing_key,
            signing_key_source=str(a.signing_key) if a.signing_key is not None else None,
            require_signing=a.require_signing,
            secure_gcs=tuple(secure),
        )
    except ValueError as exc:
        parser.error(str(exc))
    return config, a.log_level


def reboot_argv(argv: Sequence[str], bound_links) -> list[str]:
    """The command line a rebooted autopilot runs with: the same options, with the ground-station
    links replaced by the ones it had bound (an OS-chosen udpin port stays the same port, so
    ground stations keep their link across the reboot, as with a real vehicle's fixed ports)."""
    out: list[str] = []
    skip = False
    for arg in argv:
        if skip:
            skip = False
            continue
        if arg in ("--gcs", "--secure-gcs"):
            skip = True
            continue
        if arg.startswith(("--gcs=", "--secure-gcs=")):
            continue
        out.append(arg)
    for url, secure in bound_links:
        out += ["--secure-gcs" if secure else "--gcs", str(url)]
    return out


def cli(argv: Sequence[str] | None = None) -> None:
    """Console entry point ``lauv-autopilot``."""
    args = list(sys.argv[1:] if argv is None else argv)
    config, level = parse_config(args)
    logging.basicConfig(stream=sys.stderr, level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from autopilot.service.service import EXIT_REBOOT, main

    bound: list = []
    status = main(config, bound_links=bound)
    if status == EXIT_REBOOT:
        # PREFLIGHT_REBOOT_SHUTDOWN: a real restart (state files, parameters and mission read
        # again, a new surface fix), in the same process id so a supervisor sees no exit.
        sys.stdout.flush()
        sys.stderr.flush()
        os.execv(sys.executable, [sys.executable, "-m", "autopilot", *reboot_argv(args, bound)])
    sys.exit(status)


if __name__ == "__main__":
    cli()
