"""Telemetry during a real SITL run: lauv-sim + lauv-autopilot as processes on loopback with their
default topology (the autopilot listens, the simulator connects), a SEPARATE monitor process
subscribing to lauv/** while the vehicle flies a goal, a separate liveliness watcher, and the
queryables. Skipped until both programs have the --zenoh-* options (docs/telemetry.md, Wiring)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from telemetry.schemas import (
    FenceV1,
    HealthV1,
    MissionStateV1,
    NavEstimateV1,
    RouteV1,
    SetpointV1,
    SonarV1,
    StatusV1,
    TruthV1,
)

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _wired() -> bool:
    from autopilot.__main__ import build_parser as autopilot_parser
    from sim_vehicle.__main__ import build_parser as sim_parser

    return "--zenoh-listen" in autopilot_parser().format_help() and "--zenoh-connect" in sim_parser().format_help()


pytestmark = pytest.mark.skipif(not _wired(), reason="lauv-sim / lauv-autopilot have no --zenoh-* options yet")

WATCHER = r"""
import sys, time, zenoh
from telemetry.options import ZenohOptions, build_config
s = zenoh.open(build_config(ZenohOptions(mode="client", connect=(sys.argv[1],))))
sub = s.liveliness().declare_subscriber("lauv/*/alive/*", zenoh.handlers.RingChannel(64), history=True)
print("WATCHING", flush=True)
while True:
    sample = sub.try_recv()
    if sample is None:
        time.sleep(0.005)
        continue
    print("PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE", sample.key_expr, flush=True)
"""


class Lines:
    """A child's stdout lines, read by a thread (a test never blocks on a silent child)."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._t.start()

    def _read(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            self.lines.append(line.strip())

    def wait(self, line: str, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if line in self.lines:
                return True
            time.sleep(0.01)
        return line in self.lines


def fields(cls) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)} | {"schema"}


def test_telemetry_of_a_sitl_flight(tmp_path):
    from pymavlink.dialects.v20 import common as mavlink

    from sitl.gcs_client import GcsClient
    from sitl.processes import start_autopilot, start_sim

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    # Paced at 4x real time so the flight lasts longer than the monitor listens.
    sim, sim_ready = start_sim(["--seed", "0", "--dt", "0.02", "--speedup", "4", "--zenoh-connect", ep],
                               log_path=tmp_path / "sim.log")
    ap = watcher = None
    try:
        ap, ready = start_autopilot(
            ["--sim", sim_ready.url, "--gcs", "udpin://127.0.0.1:0", "--state-dir", str(tmp_path / "state"),
             "--tlog", str(tmp_path / "ap.tlog"), "--seed", "0", "--zenoh-listen", ep, "--log-level", "WARNING"],
            log_path=tmp_path / "autopilot.log",
        )
        watcher = subprocess.Popen([sys.executable, "-c", WATCHER, ep], stdout=subprocess.PIPE, text=True, cwd=ROOT,
                                   env=ENV, start_new_session=True)
        events = Lines(watcher)
        assert events.wait("WATCHING", 15)
        assert events.wait("PUT lauv/1/alive/autopilot", 5), events.lines
        assert events.wait("PUT lauv/1/alive/sim", 5), events.lines
        with GcsClient(ready.udpin_port()) as gcs:
            gcs.wait_heartbeat(10.0)
            deadline = time.monotonic() + 60.0
            while gcs.arm().result != mavlink.MAV_RESULT_ACCEPTED:
                assert time.monotonic() < deadline, "could not arm"
                gcs.poll(0.05)
            gcs.set_mode(4)
            gcs.goal_local_ned(25.0, 60.0)
            gcs.wait_for("POSITION_TARGET_GLOBAL_INT", 10.0)  # following the route
            result: list[subprocess.CompletedProcess] = []
            monitor = threading.Thread(target=lambda: result.append(subprocess.run(
                [sys.executable, "-m", "telemetry.monitor", "--zenoh-connect", ep, "--once", "--json",
                 "--duration", "6"], capture_output=True, text=True, timeout=60, cwd=ROOT, env=ENV)))
            monitor.start()
            while monitor.is_alive():
                gcs.heartbeat()  # stay a live ground station while the monitor listens
                gcs.poll(0.2)
        (done,) = result
        assert done.returncode == 0, done.stderr
        snap = json.loads(done.stdout)
        # Liveliness goes with each process: the simulator first (the autopilot still routes).
        sim.stop()
        assert events.wait("DELETE lauv/1/alive/sim", 5), events.lines
        ap.stop()
        assert events.wait("DELETE lauv/1/alive/autopilot", 5), events.lines
    finally:
        for child in (ap, sim):
            if child is not None:
                child.stop()
        if watcher is not None:
            watcher.kill()
            watcher.wait(5)

    v = snap["vehicles"]["1"]
    assert v["alive"] == ["autopilot", "sim"] and v["decode_errors"] == 0
    keys = v["keys"]
    expected = {"nav": NavEstimateV1, "route": RouteV1, "setpoint": SetpointV1, "mission": MissionStateV1,
                "health": HealthV1, "sonar": SonarV1, "sim/truth": TruthV1,
                "fence": FenceV1}  # published (empty) with no fence too, so a monitor can clear its drawing
    assert set(keys) == set(expected) | {"particles"}, sorted(keys)
    for suffix, cls in expected.items():
        assert keys[suffix]["encoding"] == f"application/json;{cls.SCHEMA}"
        assert set(keys[suffix]["last"]) == fields(cls), suffix
    # Documented rates (wall clock); the route: its 5 s repeat fell inside the 6 s window.
    for suffix, hz in {"nav": 10, "particles": 2, "setpoint": 5, "sonar": 5, "sim/truth": 20}.items():
        assert keys[suffix]["rate_hz"] == pytest.approx(hz, rel=0.35), (suffix, keys[suffix]["rate_hz"])
    for suffix in ("mission", "health"):
        assert 0.5 <= keys[suffix]["rate_hz"] <= 3.0, (suffix, keys[suffix]["rate_hz"])
    # Plausible values.
    nav = NavEstimateV1.from_dict(keys["nav"]["last"])
    truth = TruthV1.from_dict(keys["sim/truth"]["last"])
    assert nav.lat_deg == pytest.approx(41.15, abs=0.01) and nav.lon_deg == pytest.approx(-8.75, abs=0.01)
    assert 10 < nav.east_m < 65 and 10 < nav.north_m < 30 and nav.localised and nav.spread_m < 5.0
    assert nav.n_particles == 200 and 1 <= nav.ess <= 200 and 0 <= nav.heading_deg < 360
    assert nav.time_s > 20 and truth.time_s > 20  # simulation time, past the surface fix
    assert v["error_rms_m"] is not None and v["error_rms_m"] < 3.0 and v["error_samples"] >= 20
    mission = MissionStateV1.from_dict(keys["mission"]["last"])
    assert (mission.mode, mission.armed, mission.state) == ("GUIDED", True, "following")
    assert (mission.goal_east_m, mission.goal_north_m) == (60.0, 25.0) and 0 < mission.distance_to_goal_m < 50
    health = HealthV1.from_dict(keys["health"]["last"])
    assert health.sim_link_ok and health.imu_ok and health.failsafes == ()
    route = RouteV1.from_dict(keys["route"]["last"])
    assert route.route_id == 1 and math.dist(route.waypoints_en_m[-1], (60.0, 25.0)) < 1.0
    sonar = SonarV1.from_dict(keys["sonar"]["last"])
    assert sonar.range_m is not None and 0 < sonar.range_m < sonar.max_range_m
    assert keys["particles"]["last"]["count"] == 200 and keys["particles"]["last"]["total_particles"] == 200
    # The queryables answered the separate process.
    (status,) = [StatusV1.from_dict(r["payload"]) for r in snap["status"] if r["ok"]]
    assert status.role == "autopilot" and status.nav is not None and status.dropped == 0
    (plan,) = snap["plan"]
    assert plan["ok"] and RouteV1.from_dict(plan["payload"]).route_id == 1
    (sim_status,) = [StatusV1.from_dict(r["payload"]) for r in snap["sim_status"] if r["ok"]]
    assert sim_status.role == "sim" and sim_status.truth is not None
