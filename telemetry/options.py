"""Zenoh options of a process: command line -> :class:`ZenohOptions` -> ``zenoh.Config``.

Defaults keep every packet on loopback: no multicast and no gossip scouting, explicit loopback
endpoints only (the autopilot listens on ``tcp/127.0.0.1:7447``; the simulator, ``lauv-sitl``
and the monitor connect to it). Zenoh's own defaults are never used implicitly, because they
listen on every interface (``tcp/[::]:7447`` for a router, ``tcp/[::]:0`` for a peer) and
scout by UDP multicast.

Precedence for each setting: the command line, then what the ``--zenoh-config`` file sets
explicitly, then the process's default. Scouting stays off unless the file enables it; multicast
scouting and any endpoint off loopback are refused without ``--allow-remote``. Every mistake is
one :class:`TelemetryConfigError` whose message names the option or the file.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:  # zenoh is imported only when a config is built (a disabled run never loads it)
    import zenoh

__all__ = [
    "TelemetryError",
    "TelemetryConfigError",
    "Endpoint",
    "ZenohOptions",
    "DEFAULT_ENDPOINT",
    "parse_endpoint",
    "add_zenoh_arguments",
    "options_from_args",
    "build_config",
    "describe_config",
    "clean_zenoh_error",
    "child_arguments",
]

Mode = Literal["peer", "client", "router"]
MODES: tuple[Mode, ...] = ("peer", "client", "router")
DEFAULT_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"
IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
LOCAL_PROTOCOLS = ("unixsock-stream",)
_ENDPOINT_RE = re.compile(r"^(?P<proto>[a-z][a-z0-9-]*)/(?P<addr>[^#?]*)(?P<rest>[#?].*)?$")
_HOSTPORT_RE = re.compile(r"^(?:\[(?P<v6>[0-9A-Fa-f:.%a-zA-Z]+)\]|(?P<host>[^:\[\]/]+)):(?P<port>[0-9]{1,5})$")
_LABEL = r"[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
_HOSTNAME_RE = re.compile(rf"^(?=.{{1,253}}$){_LABEL}(?:\.{_LABEL})*$")
# zenoh's messages end with the Rust source location: noise for an operator.
_RUST_LOCATION_RE = re.compile(r"\s*at /\S+\.rs:\d+\.?")
_PARSE_POSITION_RE = re.compile(r"-->\s*(\d+):(\d+)")
_PARSE_EXPECTED_RE = re.compile(r"^\s*=\s*(.+)$", flags=re.M)


class TelemetryError(RuntimeError):
    """Base of the telemetry errors."""


class TelemetryConfigError(TelemetryError, ValueError):
    """A Zenoh option, endpoint or config file that cannot be used; one line saying why."""


def clean_zenoh_error(exc: BaseException) -> str:
    """zenoh's error text on one line, without the Rust source locations; a JSON5 syntax error
    (a multi-line caret diagram) becomes ``line L, column C: what was expected``."""
    text = _RUST_LOCATION_RE.sub("", str(exc))
    where = _PARSE_POSITION_RE.search(text)
    what = _PARSE_EXPECTED_RE.search(text)
    if where and what:
        return f"line {where[1]}, column {where[2]}: {what[1].strip()}"
    return " ".join(text.split())


@dataclass(frozen=True)
class Endpoint:
    """A parsed Zenoh endpoint ``PROTOCOL/ADDRESS[#config]``."""

    text: str
    protocol: str
    host: str | None  # None for unix sockets
    port: int | None

    @property
    def is_loopback(self) -> bool:
        if self.protocol in LOCAL_PROTOCOLS:
            return True
        assert self.host is not None
        if self.host.lower() == "localhost":
            return True
        try:
            return ipaddress.ip_address(self.host.split("%", 1)[0]).is_loopback
        except ValueError:
            return False  # a host name: it may resolve anywhere


def parse_endpoint(text: str, *, what: str = "endpoint", listen: bool = False, allow_remote: bool = False) -> Endpoint:
    """Check one endpoint; ``what`` names the option in the error (e.g. ``--zenoh-connect``)."""
    if not isinstance(text, str):
        raise TelemetryConfigError(f"{what}: expected a string like {DEFAULT_ENDPOINT}, got {text!r}")
    raw = text.strip()
    m = _ENDPOINT_RE.match(raw)
    if m is None:
        raise TelemetryConfigError(f"{what} {text!r}: expected PROTOCOL/HOST:PORT, e.g. {DEFAULT_ENDPOINT}")
    proto, addr = m["proto"], m["addr"]
    if proto in LOCAL_PROTOCOLS:
        if not addr:
            raise TelemetryConfigError(f"{what} {text!r}: {proto} needs a socket path")
        return Endpoint(text=raw, protocol=proto, host=None, port=None)
    if proto not in IP_PROTOCOLS:
        known = ", ".join(IP_PROTOCOLS + LOCAL_PROTOCOLS)
        raise TelemetryConfigError(f"{what} {text!r}: unknown protocol {proto!r} (one of {known})")
    hp = _HOSTPORT_RE.match(addr)
    if hp is None:
        raise TelemetryConfigError(f"{what} {text!r}: expected {proto}/HOST:PORT, e.g. {DEFAULT_ENDPOINT}")
    port = int(hp["port"])
    if not (0 if listen else 1) <= port <= 65535:
        raise TelemetryConfigError(
            f"{what} {text!r}: port must be in {'0' if listen else '1'}..65535, got {port}"
        )
    host = hp["v6"] or hp["host"]
    if hp["v6"] is not None:
        try:
            ipaddress.IPv6Address(host.split("%", 1)[0])
        except ValueError:
            raise TelemetryConfigError(f"{what} {text!r}: {host!r} is not an IPv6 address") from None
    else:
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            if re.fullmatch(r"[0-9.]+", host) or not _HOSTNAME_RE.match(host):
                raise TelemetryConfigError(f"{what} {text!r}: {host!r} is not an IPv4 address or host name") from None
    ep = Endpoint(text=raw, protocol=proto, host=host, port=port)
    if not allow_remote and not ep.is_loopback:
        raise TelemetryConfigError(
            f"{what} {text!r}: {host} is not a loopback address; Zenoh traffic stays on 127.0.0.0/8 "
            "unless --allow-remote is given"
        )
    return ep


@dataclass(frozen=True, kw_only=True)
class ZenohOptions:
    """What a process was asked to do with Zenoh.

    ``connect`` / ``listen`` / ``mode`` are None when not given on the command line: then the
    config file's explicit setting applies, else ``default_*``.
    """

    enabled: bool = True
    mode: Mode | None = None
    connect: tuple[str, ...] | None = None
    listen: tuple[str, ...] | None = None
    config_file: Path | None = None
    allow_remote: bool = False
    optional: bool = False  # an unreachable endpoint at start-up: telemetry off instead of an error
    default_mode: Mode = "peer"
    default_connect: tuple[str, ...] = ()
    default_listen: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for name in ("mode", "default_mode"):
            value = getattr(self, name)
            if value is not None and value not in MODES:
                raise TelemetryConfigError(f"--zenoh-mode: expected one of {', '.join(MODES)}, got {value!r}")
        # Command-line endpoints are checked here, so a mistake is an error at parse time.
        for name, listen in (("connect", False), ("listen", True)):
            for text in getattr(self, name) or ():
                parse_endpoint(text, what=f"--zenoh-{name}", listen=listen, allow_remote=self.allow_remote)
            for text in getattr(self, f"default_{name}"):
                parse_endpoint(text, what=f"default {name} endpoint", listen=listen, allow_remote=True)

    @classmethod
    def disabled(cls) -> ZenohOptions:
        return cls(enabled=False)


def _endpoint_list(values: Sequence[str] | None) -> tuple[str, ...] | None:
    """argparse's list -> tuple; the word ``none`` alone means an explicitly empty list."""
    if values is None:
        return None
    flat = [v.strip() for v in values]
    if any(v.lower() == "none" for v in flat):
        if len(flat) > 1:
            raise TelemetryConfigError("'none' cannot be combined with other endpoints")
        return ()
    return tuple(flat)


def add_zenoh_arguments(
    parser: argparse.ArgumentParser,
    *,
    default_listen: Sequence[str] = (),
    default_connect: Sequence[str] = (),
    default_mode: Mode = "peer",
) -> argparse._ArgumentGroup:
    """Add ``--zenoh-mode/-connect/-listen/-config``, ``--zenoh-optional``, ``--no-zenoh`` (and
    ``--allow-remote`` if the parser has none yet: one flag allows every non-loopback address).
    The defaults are recorded on the parser for :func:`options_from_args`."""
    g = parser.add_argument_group(
        "telemetry (Zenoh)",
        "publish telemetry under lauv/<sysid>/ (docs/telemetry.md); loopback only, no scouting, "
        "unless --allow-remote or the config file says otherwise",
    )
    g.add_argument("--zenoh-mode", choices=MODES, default=None,
                   help=f"session mode (default: the config file's, else {default_mode})")
    g.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT",
                   help="endpoint to connect to, repeatable, e.g. tcp/127.0.0.1:7447; 'none' = no connect "
                        f"(default: {', '.join(default_connect) or 'none'})")
    g.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on, repeatable; 'none' = do not listen "
                        f"(default: {', '.join(default_listen) or 'none'})")
    g.add_argument("--zenoh-config", type=Path, metavar="FILE",
                   help="a zenoh config file (JSON5/YAML); command-line options win over it")
    g.add_argument("--zenoh-optional", action="store_true",
                   help="if the session cannot be opened (e.g. client mode and no router), run with telemetry "
                        "off instead of exiting")
    g.add_argument("--no-zenoh", dest="zenoh", action="store_false", help="no telemetry: Zenoh is not used at all")
    try:
        g.add_argument("--allow-remote", action="store_true",
                       help="allow non-loopback endpoints and multicast scouting")
    except argparse.ArgumentError:
        pass  # the program already has one; it covers Zenoh too
    parser.set_defaults(
        _zenoh_defaults=(default_mode, tuple(default_connect), tuple(default_listen)),
    )
    return g


def options_from_args(ns: argparse.Namespace) -> ZenohOptions:
    """The parsed arguments -> :class:`ZenohOptions`; raises :class:`TelemetryConfigError`."""
    default_mode, default_connect, default_listen = getattr(ns, "_zenoh_defaults", ("peer", (), ()))
    if not getattr(ns, "zenoh", True):
        return ZenohOptions.disabled()
    return ZenohOptions(
        enabled=True,
        mode=ns.zenoh_mode,
        connect=_endpoint_list(ns.zenoh_connect),
        listen=_endpoint_list(ns.zenoh_listen),
        config_file=ns.zenoh_config,
        allow_remote=bool(getattr(ns, "allow_remote", False)),
        optional=bool(ns.zenoh_optional),
        default_mode=default_mode,
        default_connect=default_connect,
        default_listen=default_listen,
    )


def _get(conf: zenoh.Config, key: str) -> Any:
    return json.loads(conf.get_json(key))


def _flatten_endpoints(value: Any) -> list[str]:
    """connect/listen endpoints are a list, or a per-mode object {router: [...], peer: [...]}."""
    if value is None:
        return []
    if isinstance(value, list):
        return list(value)
    if isinstance(value, dict):
        return [e for v in value.values() for e in _flatten_endpoints(v)]
    return [value]


def build_config(options: ZenohOptions) -> zenoh.Config:
    """The ``zenoh.Config`` for ``options`` (see the module docstring for the rules)."""
    if not options.enabled:
        raise TelemetryConfigError("Zenoh is disabled (--no-zenoh): there is no config to build")
    import zenoh

    default = zenoh.Config()
    source = "--zenoh-config"
    if options.config_file is not None:
        path = Path(options.config_file)
        source = f"--zenoh-config {path}"
        if not path.is_file():
            raise TelemetryConfigError(f"{source}: no such file")
        try:
            path.read_bytes()
        except OSError as exc:
            raise TelemetryConfigError(f"{source}: cannot read: {exc.strerror or exc}") from None
        try:
            conf = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise TelemetryConfigError(f"{source}: {clean_zenoh_error(exc)}") from None
    else:
        conf = zenoh.Config()

    def insert(key: str, value: Any) -> None:
        try:
            conf.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise TelemetryConfigError(f"{source}: {key}: {clean_zenoh_error(exc)}") from None

    mode = options.mode or _get(conf, "mode") or options.default_mode
    if mode not in MODES:
        raise TelemetryConfigError(f"{source}: mode must be one of {', '.join(MODES)}, got {mode!r}")
    insert("mode", mode)

    file_connect = _get(conf, "connect/endpoints")
    if options.connect is not None:
        connect: Any = list(options.connect)
        connect_from = "--zenoh-connect"
    elif options.config_file is not None and file_connect not in ([], None, _get(default, "connect/endpoints")):
        connect, connect_from = file_connect, source
    else:
        connect, connect_from = list(options.default_connect), "default connect endpoint"
    file_listen = _get(conf, "listen/endpoints")
    if options.listen is not None:
        listen: Any = list(options.listen)
        listen_from = "--zenoh-listen"
    elif options.config_file is not None and file_listen != _get(default, "listen/endpoints"):
        listen, listen_from = file_listen, source
    else:
        # A client does not listen; the process's default listener only applies to peers/routers.
        listen, listen_from = ([] if mode == "client" else list(options.default_listen)), "default listen endpoint"
    if mode == "client" and _flatten_endpoints(listen) and listen_from != "default listen endpoint":
        raise TelemetryConfigError(f"{listen_from}: a client does not listen; use --zenoh-mode peer or router")
    for text in _flatten_endpoints(connect):
        parse_endpoint(text, what=connect_from, allow_remote=options.allow_remote)
    for text in _flatten_endpoints(listen):
        parse_endpoint(text, what=listen_from, listen=True, allow_remote=options.allow_remote)
    if mode == "client" and not _flatten_endpoints(connect):
        raise TelemetryConfigError(
            f"client mode needs an endpoint to connect to (--zenoh-connect, e.g. {DEFAULT_ENDPOINT})"
        )
    insert("connect/endpoints", connect)
    insert("listen/endpoints", listen)

    # Scouting: off unless the file sets it (an unset value reads back as null).
    multicast = _get(conf, "scouting/multicast/enabled")
    gossip = _get(conf, "scouting/gossip/enabled")
    if multicast is None:
        insert("scouting/multicast/enabled", False)
    elif multicast and not options.allow_remote:
        raise TelemetryConfigError(
            f"{source}: enables multicast scouting, which sends beyond loopback; pass --allow-remote to permit it"
        )
    if gossip is None:
        insert("scouting/gossip/enabled", False)
    return conf


def describe_config(conf: zenoh.Config) -> str:
    """One line for the log: mode, endpoints, scouting."""
    def flat(key: str) -> str:
        return ",".join(_flatten_endpoints(_get(conf, key))) or "none"

    return (
        f"mode {_get(conf, 'mode')}, connect {flat('connect/endpoints')}, listen {flat('listen/endpoints')}, "
        f"multicast scouting {'on' if _get(conf, 'scouting/multicast/enabled') else 'off'}, "
        f"gossip {'on' if _get(conf, 'scouting/gossip/enabled') else 'off'}"
    )



def options_or_exit(parser: argparse.ArgumentParser, args: argparse.Namespace) -> ZenohOptions:
    """The Zenoh options of a program's arguments, with a config file read and checked now, so
    that a malformed file or endpoint is one clear argparse error (exit 2) at start-up."""
    try:
        options = options_from_args(args)
        if options.enabled:
            build_config(options)
    except TelemetryConfigError as exc:
        parser.error(str(exc))
    return options


def child_arguments(options: ZenohOptions) -> tuple[list[str], list[str]]:
    """For a launcher (``lauv-sitl``) that starts both processes: (autopilot args, simulator args).

    The launcher takes the same options as the autopilot (``add_zenoh_arguments`` with the
    autopilot's ``default_listen``): the autopilot gets the listen and connect endpoints; the
    simulator connects to where the autopilot listens (wildcard addresses replaced by loopback)
    plus the same connect endpoints, and listens nowhere. ``--no-zenoh`` goes to both.
    """
    if not options.enabled:
        return ["--no-zenoh"], ["--no-zenoh"]
    common: list[str] = []
    if options.mode is not None:
        common += ["--zenoh-mode", options.mode]
    if options.config_file is not None:
        common += ["--zenoh-config", str(options.config_file)]
    if options.optional:
        common.append("--zenoh-optional")
    if options.allow_remote:
        common.append("--allow-remote")
    listen = list(options.listen if options.listen is not None else options.default_listen)
    if options.mode == "client":
        listen = []
    connect = list(options.connect if options.connect is not None else options.default_connect)
    autopilot = list(common)
    for ep in listen or ["none"]:
        autopilot += ["--zenoh-listen", ep]
    for ep in connect or ["none"]:
        autopilot += ["--zenoh-connect", ep]
    sim_connect = [_reachable(ep) for ep in listen] + [ep for ep in connect if ep not in listen]
    sim = list(common)
    for ep in sim_connect or ["none"]:
        sim += ["--zenoh-connect", ep]
    sim += ["--zenoh-listen", "none"]
    return autopilot, sim


def _reachable(endpoint: str) -> str:
    """A listen endpoint as another local process connects to it (0.0.0.0 / [::] -> loopback)."""
    ep = parse_endpoint(endpoint, listen=True, allow_remote=True)
    if ep.host == "0.0.0.0":
        return endpoint.replace("0.0.0.0", "127.0.0.1", 1)
    if ep.host == "::":
        return endpoint.replace("[::]", "[::1]", 1)
    return endpoint
