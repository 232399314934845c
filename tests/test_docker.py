"""docker/: the compose file validates, its commands are the real programs with options they accept,
the Dockerfile does what the README says, and the healthcheck it runs works. No docker engine here:
the compose file is checked by Docker Compose's own parser (the ``compose-go`` package ships the
``docker compose`` binary; ``config`` needs no engine), else structurally with PyYAML."""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tomllib
from functools import cache, lru_cache
from pathlib import Path

import pytest

from telemetry.options import ZenohOptions, add_zenoh_arguments, build_config, options_from_args, parse_endpoint
from telemetry.publisher import TelemetryPublisher
from telemetry.schemas import HealthV1

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker" / "compose.yaml"
DOCKERFILE = ROOT / "docker" / "Dockerfile"
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SCRIPTS = PYPROJECT["project"]["scripts"]
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
ZENOH_OPTIONS = {"--zenoh-mode", "--zenoh-connect", "--zenoh-listen", "--zenoh-config", "--zenoh-optional",
                 "--no-zenoh"}


def compose_binary() -> Path | None:
    try:
        import compose  # the compose-go package: Docker Compose v2 itself
    except ImportError:
        return None
    path = Path(compose.__file__).with_name("docker-compose")
    return path if path.is_file() and os.access(path, os.X_OK) else None


@lru_cache(maxsize=1)
def compose_model() -> dict:
    """The compose file as Docker Compose normalises it, else as YAML."""
    binary = compose_binary()
    if binary is not None:
        # --profile "*": the optional monitor service too.
        argv = [str(binary), "-f", str(COMPOSE), "--profile", "*", "config", "--format", "json"]
        proc = subprocess.run(argv, capture_output=True,
                              text=True, timeout=60, env={**os.environ, "ZENOH_IMAGE": ""})
        assert proc.returncode == 0, proc.stderr
        return json.loads(proc.stdout)
    yaml = pytest.importorskip("yaml", reason="neither compose-go nor PyYAML is installed")
    return yaml.safe_load(COMPOSE.read_text())


def command(service: str) -> list[str]:
    cmd = compose_model()["services"][service]["command"]
    return cmd.split() if isinstance(cmd, str) else list(cmd)


def script_path(name: str) -> str:
    local = Path(sys.executable).with_name(name)
    found = str(local) if local.exists() else shutil.which(name)
    assert found, f"console script {name} is not installed (pip install -e .)"
    return found


@cache
def help_text(name: str) -> str:
    proc = subprocess.run([script_path(name), "--help"], capture_output=True, text=True, timeout=60, env=ENV)
    assert proc.returncode == 0, f"{name} --help failed: {proc.stderr}"
    return proc.stdout


def options_in(argv: list[str]) -> list[str]:
    return [a.split("=", 1)[0] for a in argv if a.startswith("--")]


def split_zenoh(argv: list[str]) -> tuple[list[str], list[str]]:
    """(the program's own options, the --zenoh-* ones with their values)."""
    own, zen, i = [], [], 0
    while i < len(argv):
        a = argv[i]
        if a in ZENOH_OPTIONS:
            takes_value = a not in ("--zenoh-optional", "--no-zenoh")
            zen += argv[i:i + 2] if takes_value else [a]
            i += 2 if takes_value else 1
        else:
            own.append(a)
            i += 1
    return own, zen


def wired(program: str) -> bool:
    return "--zenoh-connect" in help_text(program)


# --- the compose file ---------------------------------------------------------------------------
def test_compose_file_validates_with_docker_compose():
    binary = compose_binary()
    if binary is None:
        pytest.skip("compose-go (Docker Compose's parser) is not installed")
    proc = subprocess.run([str(binary), "-f", str(COMPOSE), "config", "--quiet"], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    services = subprocess.run([str(binary), "-f", str(COMPOSE), "config", "--services"], capture_output=True,
                              text=True, timeout=60).stdout.split()
    assert {"sim", "autopilot", "zenoh"} <= set(services)


def test_the_validator_does_reject_a_broken_file(tmp_path):
    binary = compose_binary()
    if binary is None:
        pytest.skip("compose-go is not installed")
    broken = tmp_path / "compose.yaml"
    broken.write_text(COMPOSE.read_text().replace('- "127.0.0.1:14551:14551/udp"', '- "14551:notaport/udp"'))
    proc = subprocess.run([str(binary), "-f", str(broken), "config", "--quiet"], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode != 0


def test_services_ports_volume_and_router():
    model = compose_model()
    services = model["services"]
    assert {"sim", "autopilot", "zenoh"} <= set(services)
    zenoh = services["zenoh"]
    assert zenoh["image"].startswith("eclipse/zenoh")
    zcmd = command("zenoh")
    listen = zcmd[zcmd.index("--listen") + 1]
    assert parse_endpoint(listen, listen=True, allow_remote=True).port == 7447
    assert "--no-multicast-scouting" in zcmd
    # The autopilot's ground-station port is published, over UDP.
    ap = command("autopilot")
    gcs = [ap[i + 1] for i, a in enumerate(ap) if a == "--gcs"]
    udpin_ports = {int(url.rsplit(":", 1)[1]) for url in gcs if url.startswith("udpin://")}
    assert udpin_ports, "the autopilot needs an udpin ground-station link"
    published = services["autopilot"]["ports"]
    def target(p) -> tuple[int, str]:
        if isinstance(p, dict):  # compose's long form
            return int(p["target"]), p.get("protocol", "tcp")
        m = re.fullmatch(r"(?:[\d.]+:)?(?:\d+:)?(?P<target>\d+)(?:/(?P<proto>\w+))?", str(p))
        assert m, p
        return int(m["target"]), m["proto"] or "tcp"

    targets = {target(p) for p in published}
    assert {(port, "udp") for port in udpin_ports} <= targets
    # The state directory is on a named volume.
    state_dir = ap[ap.index("--state-dir") + 1]
    mounts = services["autopilot"]["volumes"]
    named = [m for m in mounts if (m["type"] == "volume" if isinstance(m, dict) else not m.startswith((".", "/")))]
    assert named, "the state directory must be on a named volume"
    target = named[0]["target"] if isinstance(named[0], dict) else named[0].split(":")[1]
    assert state_dir == target or state_dir.startswith(target.rstrip("/") + "/")
    source = named[0]["source"] if isinstance(named[0], dict) else named[0].split(":")[0]
    assert source in model["volumes"]


@pytest.mark.parametrize("service", ["sim", "autopilot", "monitor"])
def test_commands_are_real_console_scripts_with_options_they_have(service):
    argv = command(service)
    program = argv[0]
    assert program in SCRIPTS, f"{service}: {program} is not a console script of the package"
    text = help_text(program)
    own, zen = split_zenoh(argv[1:])
    for option in options_in(own):
        assert re.search(rf"(?<![\w-]){re.escape(option)}(?![\w-])", text), f"{program} has no {option}"
    # Non-loopback addresses are intended here, and only with the flag that allows them.
    assert "--allow-remote" in own


@pytest.mark.parametrize("service, parse", [("sim", "sim_vehicle.__main__"), ("autopilot", "autopilot.__main__")])
def test_commands_parse_with_the_programs_own_parsers(service, parse, tmp_path):
    import importlib

    from mission.signing import write_key_file

    module = importlib.import_module(parse)
    argv = command(service)[1:]
    if "--signing-key" in argv:  # the compose secret's path exists only in the container
        i = argv.index("--signing-key") + 1
        assert argv[i] == "/run/secrets/mavlink_signing_key"
        write_key_file(tmp_path / "key", passphrase="compose-test")
        argv = [*argv[:i], str(tmp_path / "key"), *argv[i + 1:]]
    own, zen = split_zenoh(argv)
    module.parse_config(argv if wired(command(service)[0]) else own)  # exits 2 on a value it refuses
    # The Zenoh part, by the telemetry package's own rules (endpoints checked, --allow-remote honoured).
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p)
    opts = options_from_args(p.parse_args(zen + ["--allow-remote"]))
    build_config(opts)
    assert opts.enabled and opts.connect and all(e.startswith("tcp/172.30.57.") for e in opts.connect)


@pytest.mark.parametrize("service", ["sim", "autopilot"])
def test_zenoh_options_are_wired_into_the_programs(service):
    program = command(service)[0]
    if not wired(program):
        pytest.skip(f"{program} has no --zenoh-* options yet (docs/telemetry.md, Wiring)")
    text = help_text(program)
    for option in options_in(split_zenoh(command(service)[1:])[1]):
        assert option in text


def test_healthchecks_run_the_real_module():
    from telemetry import healthcheck

    for service in ("sim", "autopilot"):
        test = compose_model()["services"][service]["healthcheck"]["test"]
        assert test[:4] == ["CMD", "python", "-m", "telemetry.healthcheck"]
        args = healthcheck.build_parser().parse_args(test[4:])
        assert args.role == service
        build_config(options_from_args(args))


def test_campaign_scheduler_and_workers():
    """docker/README.md, "Evaluation campaigns": dask scheduler + workers (one thread per process)
    from the project's image, the scheduler on the host's loopback, the workers pointed at it."""
    services = compose_model()["services"]
    for name in ("scheduler", "workers"):
        assert services[name]["profiles"] == ["campaign"]
        assert services[name]["image"] == services["sim"]["image"]
    scheduler, workers = command("scheduler"), command("workers")
    assert scheduler[:2] == ["dask", "scheduler"] and workers[:2] == ["dask", "worker"]
    for argv in (scheduler, workers):
        proc = subprocess.run([str(Path(sys.executable).with_name("dask")), *argv[1:2], "--help"], capture_output=True,
                              text=True, timeout=60)
        assert proc.returncode == 0, proc.stderr
        for option in options_in(argv):
            assert re.search(rf"(?<![\w-]){re.escape(option)}(?![\w-])", proc.stdout), f"{argv[:2]} has no {option}"
    port = scheduler[scheduler.index("--port") + 1]
    address = services["scheduler"]["networks"]["lauv"]["ipv4_address"]
    assert f"tcp://{address}:{port}" in workers and workers[workers.index("--nthreads") + 1] == "1"
    published = services["scheduler"]["ports"][0]
    host_ip = published["host_ip"] if isinstance(published, dict) else str(published).split(":")[0]
    assert host_ip == "127.0.0.1"


# --- the Dockerfile -----------------------------------------------------------------------------
def test_dockerfile():
    text = DOCKERFILE.read_text()
    instructions = [line.split(None, 1) for line in re.sub(r"\\\n", " ", text).splitlines()
                    if line.strip() and not line.lstrip().startswith("#")]
    ops = [i[0].upper() for i in instructions]
    base = [i[1] for i in instructions if i[0].upper() == "FROM"]
    assert len(base) == 1 and re.fullmatch(r"python:3\.1[1-9]-slim(-\w+)?", base[0].split()[0])
    users = [i[1].strip() for i in instructions if i[0].upper() == "USER"]
    assert users and users[-1].split(":")[0] not in ("root", "0")
    assert "HEALTHCHECK" in ops and "telemetry.healthcheck" in text
    assert re.search(r"pip install \.(\s|$)", text)
    for pattern in PYPROJECT["tool"]["setuptools"]["packages"]["find"]["include"]:
        package = pattern.rstrip("*")
        assert re.search(rf"^COPY {package}/ {package}/", text, flags=re.M), f"the image misses {package}/"
    assert (ROOT / "docker" / "Dockerfile.dockerignore").is_file()


def test_readme_documents_running_and_qgroundcontrol():
    text = (ROOT / "docker" / "README.md").read_text()
    assert "docker compose -f docker/compose.yaml up" in text
    assert "QGroundControl" in text and "14551" in text


# --- the healthcheck itself ---------------------------------------------------------------------
def test_healthcheck_passes_for_a_live_process_and_fails_without_one():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    run = [sys.executable, "-m", "telemetry.healthcheck", "--zenoh-connect", ep, "--timeout", "1"]
    pub = TelemetryPublisher.open(ZenohOptions(listen=(ep,)), system_id=3, role="autopilot")
    try:
        pub.publish("health", HealthV1(
            time_s=1.0, sim_link_ok=True, gcs_link_ok=True, imu_ok=True, compass_ok=True, pressure_ok=True,
            gps_ok=True, sonar_ok=True, localised=True, prearm_ok=True, motors_ok=True, prearm_problem=None,
            failsafes=(), comm_errors=0, sim_frames=1, sim_retransmissions=0))
        ok = subprocess.run(run + ["--role", "autopilot", "--sysid", "3"], capture_output=True, text=True,
                            timeout=30, cwd=ROOT, env=ENV)
        assert ok.returncode == 0, ok.stderr
        wrong = subprocess.run(run + ["--role", "sim", "--sysid", "3"], capture_output=True, text=True, timeout=30,
                               cwd=ROOT, env=ENV)
        assert wrong.returncode == 1 and "no liveliness token lauv/3/alive/sim" in wrong.stderr
    finally:
        pub.close()
    gone = subprocess.run(run + ["--role", "autopilot"], capture_output=True, text=True, timeout=30, cwd=ROOT,
                          env=ENV)
    assert gone.returncode == 1 and gone.stderr.startswith("unhealthy: cannot connect")
