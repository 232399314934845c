"""Zenoh options: endpoints, the command line, the config that is built, and bad input."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest

from telemetry.options import (
    DEFAULT_ENDPOINT,
    TelemetryConfigError,
    ZenohOptions,
    add_zenoh_arguments,
    build_config,
    child_arguments,
    describe_config,
    options_from_args,
    parse_endpoint,
)

ROOT = Path(__file__).resolve().parents[1]


def get(conf, key):
    return json.loads(conf.get_json(key))


def parser(**defaults) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="prog")
    add_zenoh_arguments(p, **defaults)
    return p


def options(argv, **defaults) -> ZenohOptions:
    return options_from_args(parser(**defaults).parse_args(argv))


# --- endpoints --------------------------------------------------------------------------------
@pytest.mark.parametrize("text", ["tcp/127.0.0.1:7447", "udp/127.0.0.5:1", "tcp/[::1]:7447", "tcp/localhost:7447",
                                  "tls/127.0.0.1:7447", "quic/127.0.0.1:7447", "ws/127.0.0.1:80",
                                  "unixsock-stream//tmp/zenoh.sock", "tcp/127.0.0.1:7447#iface=lo"])
def test_loopback_endpoints_are_accepted(text):
    assert parse_endpoint(text).is_loopback


@pytest.mark.parametrize(
    "text, match",
    [
        ("tcp/127.0.0.1", "expected tcp/HOST:PORT"),
        ("127.0.0.1:7447", "expected PROTOCOL/HOST:PORT"),
        ("tcp://127.0.0.1:7447", "expected PROTOCOL/HOST:PORT"),
        ("foo/127.0.0.1:7447", "unknown protocol 'foo'"),
        ("tcp/127.0.0.1:70000", "port must be in 1..65535"),
        ("tcp/127.0.0.1:0", "port must be in 1..65535"),
        ("tcp/1.2.3:7447", "not an IPv4 address or host name"),
        ("tcp/[zz::1]:7447", "not an IPv6 address"),
        ("tcp/192.168.1.10:7447", "not a loopback address"),
        ("tcp/0.0.0.0:7447", "not a loopback address"),
        ("tcp/zenoh.example.org:7447", "not a loopback address"),
        ("", "expected PROTOCOL/HOST:PORT"),
    ],
)
def test_bad_endpoints_are_refused_with_the_reason(text, match):
    with pytest.raises(TelemetryConfigError, match=match):
        parse_endpoint(text, what="--zenoh-connect")


def test_remote_endpoints_need_allow_remote():
    assert not parse_endpoint("tcp/192.168.1.10:7447", allow_remote=True).is_loopback
    assert parse_endpoint("tcp/zenoh:7447", allow_remote=True).host == "zenoh"
    assert parse_endpoint("tcp/127.0.0.1:0", listen=True).port == 0  # listen on an OS-chosen port


# --- the command line -------------------------------------------------------------------------
def test_defaults_and_overrides():
    o = options([], default_listen=(DEFAULT_ENDPOINT,))
    assert o.enabled and o.mode is None and o.connect is None and o.listen is None
    assert o.default_listen == (DEFAULT_ENDPOINT,) and o.default_mode == "peer" and not o.allow_remote
    o = options(["--zenoh-mode", "client", "--zenoh-connect", "tcp/127.0.0.1:1", "--zenoh-connect", "tcp/[::1]:2",
                 "--zenoh-listen", "none", "--zenoh-optional"])
    assert o.mode == "client" and o.connect == ("tcp/127.0.0.1:1", "tcp/[::1]:2") and o.listen == ()
    assert o.optional
    assert not options(["--no-zenoh"]).enabled


def test_bad_command_line_values():
    with pytest.raises(TelemetryConfigError, match="--zenoh-connect 'tcp/127.0.0.1'"):
        options(["--zenoh-connect", "tcp/127.0.0.1"])
    with pytest.raises(TelemetryConfigError, match="--zenoh-listen 'tcp/10.0.0.1:7447'.*--allow-remote"):
        options(["--zenoh-listen", "tcp/10.0.0.1:7447"])
    assert options(["--zenoh-listen", "tcp/10.0.0.1:7447", "--allow-remote"]).allow_remote
    with pytest.raises(TelemetryConfigError, match="'none' cannot be combined"):
        options(["--zenoh-connect", "none", "--zenoh-connect", "tcp/127.0.0.1:1"])
    with pytest.raises(SystemExit):
        parser().parse_args(["--zenoh-mode", "gateway"])


def test_an_existing_allow_remote_flag_is_reused():
    p = argparse.ArgumentParser()
    p.add_argument("--allow-remote", action="store_true", help="the program's own")
    add_zenoh_arguments(p)
    assert options_from_args(p.parse_args(["--allow-remote", "--zenoh-connect", "tcp/10.1.1.1:7447"])).allow_remote


# --- the config that is built -----------------------------------------------------------------
def test_defaults_build_a_loopback_config_without_scouting():
    conf = build_config(options([], default_listen=(DEFAULT_ENDPOINT,)))
    assert get(conf, "mode") == "peer"
    assert get(conf, "listen/endpoints") == [DEFAULT_ENDPOINT]
    assert get(conf, "connect/endpoints") == []
    assert get(conf, "scouting/multicast/enabled") is False
    assert get(conf, "scouting/gossip/enabled") is False
    assert "multicast scouting off" in describe_config(conf)
    # Zenoh's own default listeners (every interface) are never used implicitly.
    conf = build_config(options([], default_connect=(DEFAULT_ENDPOINT,)))
    assert get(conf, "listen/endpoints") == [] and get(conf, "connect/endpoints") == [DEFAULT_ENDPOINT]
    conf = build_config(options(["--zenoh-mode", "router"]))
    assert get(conf, "listen/endpoints") == []


def test_client_mode_rules():
    conf = build_config(options(["--zenoh-mode", "client", "--zenoh-connect", DEFAULT_ENDPOINT],
                                default_listen=(DEFAULT_ENDPOINT,)))
    assert get(conf, "listen/endpoints") == []  # the default listener is a peer's, not a client's
    with pytest.raises(TelemetryConfigError, match="client mode needs an endpoint to connect to"):
        build_config(options(["--zenoh-mode", "client"]))
    with pytest.raises(TelemetryConfigError, match="a client does not listen"):
        build_config(options(["--zenoh-mode", "client", "--zenoh-connect", DEFAULT_ENDPOINT,
                              "--zenoh-listen", "tcp/127.0.0.1:7448"]))


def test_config_file_settings_and_precedence(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{\n  // a comment\n  mode: "router",\n  listen: { endpoints: ["tcp/127.0.0.1:7448"] },\n'
                 '  scouting: { gossip: { enabled: true } },\n}\n')
    conf = build_config(options(["--zenoh-config", str(f)], default_listen=(DEFAULT_ENDPOINT,)))
    assert get(conf, "mode") == "router"
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7448"]  # the file's, not the default
    assert get(conf, "scouting/gossip/enabled") is True  # the file says so explicitly
    assert get(conf, "scouting/multicast/enabled") is False  # the file says nothing: off
    conf = build_config(options(["--zenoh-config", str(f), "--zenoh-mode", "peer", "--zenoh-listen",
                                 "tcp/127.0.0.1:7449"]))
    assert get(conf, "mode") == "peer" and get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7449"]
    y = tmp_path / "z.yaml"
    y.write_text("connect:\n  endpoints: [\"tcp/127.0.0.1:7450\"]\n")
    conf = build_config(options(["--zenoh-config", str(y)], default_connect=(DEFAULT_ENDPOINT,)))
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7450"]


def test_config_file_cannot_leave_loopback_without_allow_remote(tmp_path):
    f = tmp_path / "lan.json5"
    f.write_text('{ scouting: { multicast: { enabled: true } } }')
    with pytest.raises(TelemetryConfigError, match=r"lan.json5: enables multicast scouting.*--allow-remote"):
        build_config(options(["--zenoh-config", str(f)]))
    assert get(build_config(options(["--zenoh-config", str(f), "--allow-remote"])), "scouting/multicast/enabled")
    g = tmp_path / "remote.json5"
    g.write_text('{ connect: { endpoints: ["tcp/203.0.113.7:7447"] } }')
    with pytest.raises(TelemetryConfigError, match=r"remote.json5 'tcp/203.0.113.7:7447'.*not a loopback"):
        build_config(options(["--zenoh-config", str(g)]))


@pytest.mark.parametrize(
    "content, match",
    [
        ("{ mode: ", "expected array, boolean"),
        ('{ mode: "peeer" }', "unknown variant `peeer`"),
        ("{ no_such_key: 1 }", "unknown field `no_such_key`"),
        ('{ listen: { endpoints: ["tcp/127.0.0.1:99999"] } }', "port must be in 0..65535"),
    ],
)
def test_malformed_config_file_is_one_clear_error(tmp_path, content, match):
    f = tmp_path / "bad.json5"
    f.write_text(content)
    with pytest.raises(TelemetryConfigError, match=match) as info:
        build_config(options(["--zenoh-config", str(f)]))
    text = str(info.value)
    assert text.startswith(f"--zenoh-config {f}")
    assert "\n" not in text and ".rs:" not in text  # one line, no Rust source locations


def test_missing_config_file(tmp_path):
    with pytest.raises(TelemetryConfigError, match="no such file"):
        build_config(options(["--zenoh-config", str(tmp_path / "nope.json5")]))


def test_building_a_disabled_config_is_a_mistake():
    with pytest.raises(TelemetryConfigError, match="disabled"):
        build_config(ZenohOptions.disabled())


# --- launcher forwarding ----------------------------------------------------------------------
def test_child_arguments_for_a_launcher():
    ap, sim = child_arguments(options([], default_listen=(DEFAULT_ENDPOINT,)))
    assert ap == ["--zenoh-listen", DEFAULT_ENDPOINT, "--zenoh-connect", "none"]
    assert sim == ["--zenoh-connect", DEFAULT_ENDPOINT, "--zenoh-listen", "none"]
    ap, sim = child_arguments(options(["--zenoh-connect", "tcp/127.0.0.1:9", "--zenoh-listen", "none"],
                                      default_listen=(DEFAULT_ENDPOINT,)))
    assert ap == ["--zenoh-listen", "none", "--zenoh-connect", "tcp/127.0.0.1:9"]
    assert sim == ["--zenoh-connect", "tcp/127.0.0.1:9", "--zenoh-listen", "none"]
    ap, sim = child_arguments(options(["--zenoh-listen", "tcp/0.0.0.0:7447", "--allow-remote"]))
    assert sim == ["--allow-remote", "--zenoh-connect", "tcp/127.0.0.1:7447", "--zenoh-listen", "none"]
    assert "--allow-remote" in ap
    assert child_arguments(options(["--no-zenoh"])) == (["--no-zenoh"], ["--no-zenoh"])
    # What the launcher forwards, the children's parsers accept.
    for argv in (ap, sim):
        options_from_args(parser().parse_args(argv))


# --- at process level: one clear error at start-up ----------------------------------------------
@pytest.mark.parametrize(
    "args, match",
    [
        (["--zenoh-connect", "tcp/127.0.0.1"], "--zenoh-connect 'tcp/127.0.0.1': expected tcp/HOST:PORT"),
        (["--zenoh-config", "BAD"], "--zenoh-config BAD"),
    ],
)
def test_monitor_start_up_errors(tmp_path, args, match):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    args = [str(bad) if a == "BAD" else a for a in args]
    match = match.replace("BAD", str(bad))
    proc = subprocess.run([sys.executable, "-m", "telemetry.monitor", "--once", "--duration", "0", *args],
                          capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.splitlines() if line.startswith("lauv-monitor: error:")]
    assert len(lines) == 1 and match in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
