"""TelemetryPublisher: rates, queueing and queries in memory; then real sessions on loopback with a
SEPARATE subscriber process (the monitor, or a liveliness watcher), liveliness on close and on
kill, the queryables, unreachable endpoints, a stalled subscriber, and the cost of publish()."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace as NS

import numpy as np
import pytest

from telemetry.keys import DEFAULT_KEYS
from telemetry.options import TelemetryConfigError, ZenohOptions, build_config
from telemetry.publisher import TelemetryConnectError, TelemetryPublisher
from telemetry.schemas import (
    HealthV1,
    MissionStateV1,
    NavEstimateV1,
    ParticleCloudV1,
    RouteV1,
    SetpointV1,
    SonarV1,
    StatusV1,
    TruthV1,
)

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


# --- messages ---------------------------------------------------------------------------------
def nav(t: float = 1.0) -> NavEstimateV1:
    return NavEstimateV1(time_s=t, lat_deg=41.15, lon_deg=-8.75, east_m=15.0 + t, north_m=15.0, depth_m=20.0,
                         heading_deg=90.0, theta_rad=0.0, u_m_s=1.0, v_m_s=0.0, cov_ee_m2=0.1, cov_en_m2=0.0,
                         cov_nn_m2=0.1, theta_sigma_rad=0.01, spread_m=0.6, ess=150.0, ess_fraction=0.75,
                         n_particles=200, localised=True)


def truth(t: float = 1.0) -> TruthV1:
    return TruthV1(time_s=t, lat_deg=41.15, lon_deg=-8.75, east_m=15.2 + t, north_m=15.1, depth_m=20.0,
                   heading_deg=90.0, theta_rad=0.0, u_m_s=1.0, v_m_s=0.0, r_rad_s=0.0, water_speed_m_s=1.0)


def route(route_id: int = 1, t: float = 0.0) -> RouteV1:
    return RouteV1(time_s=t, route_id=route_id, planner="localization-aware", length_m=47.0, depth_m=20.0,
                   goal_east_m=60.0, goal_north_m=25.0, waypoints_en_m=((15.0, 15.0), (60.0, 25.0)),
                   waypoints_latlon_deg=((41.1501, -8.7498), (41.1502, -8.7493)))


def setpoint(t: float = 1.0) -> SetpointV1:
    return SetpointV1(time_s=t, active_index=1, waypoint_east_m=60.0, waypoint_north_m=25.0, desired_heading_deg=80.0,
                      desired_speed_m_s=1.0, depth_cmd_m=20.0, cross_track_m=0.1, distance_to_waypoint_m=40.0,
                      thrust_n=6.0, yaw_torque_n_m=0.0, finished=False)


def mission(t: float = 1.0, state: str = "following") -> MissionStateV1:
    return MissionStateV1(time_s=t, state=state, mode="GUIDED", armed=True, current_item=-1, item_count=0,
                          mission_state="none", opaque_id=None, goal_east_m=60.0, goal_north_m=25.0, goal_depth_m=20.0,
                          distance_to_goal_m=40.0 - t)


def health(t: float = 1.0) -> HealthV1:
    return HealthV1(time_s=t, sim_link_ok=True, gcs_link_ok=True, imu_ok=True, compass_ok=True, pressure_ok=True,
                    gps_ok=False, sonar_ok=True, localised=True, prearm_ok=True, motors_ok=True, prearm_problem=None,
                    failsafes=(), comm_errors=0, sim_frames=int(t * 50), sim_retransmissions=0)


def sonar(t: float = 1.0) -> SonarV1:
    return SonarV1(time_s=t, range_m=9.5, depth_m=20.0, seafloor_depth_m=29.5, max_range_m=100.0)


def cloud(t: float = 1.0, n: int = 200) -> ParticleCloudV1:
    rng = np.random.default_rng(0)
    return ParticleCloudV1.from_arrays(time_s=t, east_m=rng.normal(15, 1, n), north_m=rng.normal(15, 1, n),
                                       log_weights=np.zeros(n))


# --- in memory: a fake session and a fake clock -------------------------------------------------
class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class FakeSession:
    def __init__(self, block: threading.Event | None = None) -> None:
        self.puts: list[tuple[str, bytes]] = []
        self.queryables: dict[str, object] = {}
        self.tokens: list[str] = []
        self.closed = False
        self.block = block
        self.entered = threading.Event()

    def declare_publisher(self, key, **kw):
        def put(payload):
            self.entered.set()
            if self.block is not None:
                self.block.wait()
            self.puts.append((key, payload))
        return NS(put=put, encoding=kw.get("encoding"))

    def declare_queryable(self, key, callback):
        self.queryables[key] = callback
        return NS(key=key)

    def liveliness(self):
        return NS(declare_token=lambda key: self.tokens.append(key) or NS(key=key))

    def close(self):
        self.closed = True


def wait_for(predicate, timeout_s: float = 2.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


def test_rate_limits_on_change_and_latch_with_a_fake_clock():
    clock, session = FakeClock(), FakeSession()
    pub = TelemetryPublisher(system_id=2, role="autopilot", session=session, clock_s=clock, worker_poll_s=0.005)
    try:
        assert session.tokens == ["lauv/2/alive/autopilot"]
        assert set(session.queryables) == {"lauv/2/status", "lauv/2/plan"}
        # nav: 10 Hz
        assert pub.due("nav") and pub.publish("nav", nav(1.0))
        clock.t += 0.05
        assert not pub.due("nav") and not pub.publish("nav", nav(1.5))
        clock.t += 0.0625
        assert pub.publish("nav", nav(2.0))
        # mission: 1 Hz, at once on a change of its discrete fields, but not within 50 ms
        assert pub.publish("mission", mission(1.0))
        clock.t += 0.01
        assert not pub.publish("mission", mission(1.1))  # only the distance changed
        assert not pub.publish("mission", mission(1.1, state="goal_reached"))  # changed, but too soon
        clock.t += 0.05
        assert pub.publish("mission", mission(1.2, state="goal_reached"))
        clock.t += 1.0
        assert pub.publish("mission", mission(2.2, state="goal_reached"))  # the 1 Hz period
        # route: only on change, never by time; latched re-send every 5 s by the worker
        assert not pub.due("route")
        assert pub.publish("route", route(1))
        clock.t += 100.0
        assert not pub.publish("route", route(1, t=5.0))
        assert pub.publish("route", route(2))
        assert wait_for(lambda: sum(k == "lauv/2/route" for k, _ in session.puts) == 2)
        clock.t += 5.0
        assert wait_for(lambda: sum(k == "lauv/2/route" for k, _ in session.puts) == 3)
        last_route = [p for k, p in session.puts if k == "lauv/2/route"][-1]
        assert RouteV1.from_json_bytes(last_route).route_id == 2
        assert wait_for(lambda: pub.stats().queued == 0)
        keys = [k for k, _ in session.puts]
        assert keys.count("lauv/2/nav") == 2 and keys.count("lauv/2/mission") == 3
        assert pub.stats().skipped == 4
    finally:
        pub.close()
    assert session.closed


def test_wiring_mistakes_raise_even_when_disabled():
    pub = TelemetryPublisher.disabled(system_id=1, role="autopilot")
    assert not pub.enabled and not pub.due("nav") and not pub.publish("nav", nav())
    with pytest.raises(ValueError, match="not a autopilot telemetry key"):
        pub.publish("sim/truth", truth())
    with pytest.raises(TypeError, match="nav takes NavEstimateV1, got TruthV1"):
        pub.publish("nav", truth())
    sim = TelemetryPublisher.disabled(system_id=1, role="sim")
    assert sim.keys == ("sim/truth",)
    pub.close()
    pub.close()  # idempotent


def test_full_queue_drops_the_oldest_and_close_is_bounded(caplog):
    block = threading.Event()
    session = FakeSession(block=block)
    pub = TelemetryPublisher(system_id=1, role="autopilot", session=session, queue_size=4, worker_poll_s=0.005,
                             specs={"nav": dataclasses.replace(DEFAULT_KEYS["nav"], period_s=1e-9)})
    pub.publish("nav", nav(0.0))
    assert session.entered.wait(2.0)  # the worker is now stuck in put()
    t0 = time.perf_counter()
    for i in range(1, 11):
        assert pub.publish("nav", nav(float(i)))
    assert time.perf_counter() - t0 < 0.05  # a stuck worker never slows publish()
    assert pub.stats().dropped == 6 and pub.stats().queued == 4
    block.set()
    assert wait_for(lambda: len(session.puts) == 5)
    times = [json.loads(p)["time_s"] for _, p in session.puts]
    assert times == [0.0, 7.0, 8.0, 9.0, 10.0]  # the newest survive
    # A worker stuck for good: close() gives up after its timeout and says so.
    block.clear()
    pub.publish("nav", nav(11.0))
    time.sleep(0.05)
    t0 = time.monotonic()
    with caplog.at_level(logging.WARNING, logger="telemetry.publisher"):
        pub.close(timeout_s=0.3)
    assert time.monotonic() - t0 < 1.0
    assert "did not stop" in caplog.text
    block.set()


def test_queries_are_answered_by_the_worker_not_the_callback():
    session = FakeSession()
    pub = TelemetryPublisher(system_id=4, role="autopilot", session=session, worker_poll_s=0.005)
    replies: list = []
    done = threading.Event()

    def query():
        return NS(reply=lambda key, payload, encoding=None: replies.append((key, payload, str(encoding))),
                  reply_err=lambda payload, encoding=None: replies.append(("err", payload, str(encoding))),
                  drop=done.set)

    try:
        caller = threading.current_thread()
        session.queryables["lauv/4/plan"](query())  # the callback returns at once
        assert done.wait(2.0) and replies[-1][0] == "err"
        assert json.loads(replies[-1][1]) == {"error": "no route planned yet"}
        pub.publish("route", route(7))
        pub.publish("nav", nav(3.0))
        done.clear()
        session.queryables["lauv/4/plan"](query())
        assert done.wait(2.0)
        assert replies[-1][0] == "lauv/4/plan" and RouteV1.from_json_bytes(replies[-1][1]).route_id == 7
        done.clear()
        session.queryables["lauv/4/status"](query())
        assert done.wait(2.0)
        status = StatusV1.from_json_bytes(replies[-1][1])
        assert replies[-1][2] == "application/json;lauv.Status.v1"
        assert status.role == "autopilot" and status.system_id == 4 and status.nav == nav(3.0)
        assert status.time_s == 3.0 and status.pid == os.getpid() and caller is threading.current_thread()
    finally:
        pub.close()


# --- real sessions, separate processes ----------------------------------------------------------
def run_monitor(ep: str, duration_s: float) -> dict:
    proc = subprocess.run(
        [sys.executable, "-m", "telemetry.monitor", "--zenoh-connect", ep, "--once", "--json",
         "--duration", str(duration_s)],
        capture_output=True, text=True, timeout=30, cwd=ROOT, env=ENV,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


class Flight:
    """Both roles publishing every documented key from a thread, as the processes would."""

    def __init__(self, ep: str, system_id: int = 1) -> None:
        self.autopilot = TelemetryPublisher.open(ZenohOptions(listen=(ep,)), system_id=system_id, role="autopilot")
        self.sim = TelemetryPublisher.open(ZenohOptions(connect=(ep,)), system_id=system_id, role="sim")
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def run(self) -> None:
        ap, sim = self.autopilot, self.sim
        t, route_id, next_route = 0.0, 0, 0.0
        start = time.monotonic()
        while not self.stop.is_set():
            t += 0.02  # lockstep-like: simulation time runs ~10x faster than the wall clock here
            if ap.due("nav"):
                ap.publish("nav", nav(t))
            if ap.due("particles"):
                ap.publish("particles", cloud(t))
            if ap.due("setpoint"):
                ap.publish("setpoint", setpoint(t))
            if ap.due("sonar"):
                ap.publish("sonar", sonar(t))
            ap.publish("mission", mission(t))
            ap.publish("health", health(t))
            if time.monotonic() - start >= next_route:  # a new plan every 0.5 s
                route_id += 1
                ap.publish("route", route(route_id, t))
                next_route += 0.5
            if sim.due("sim/truth"):
                sim.publish("sim/truth", truth(t))
            time.sleep(0.002)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2.0)
        self.sim.close()
        self.autopilot.close()


def test_every_key_arrives_in_a_separate_subscriber_process(endpoint):
    flight = Flight(endpoint)
    try:
        snap = run_monitor(endpoint, 2.5)
    finally:
        flight.close()
    v = snap["vehicles"]["1"]
    assert v["alive"] == ["autopilot", "sim"]
    assert v["decode_errors"] == 0
    keys = v["keys"]
    expected = {"nav": NavEstimateV1, "route": RouteV1, "setpoint": SetpointV1, "mission": MissionStateV1,
                "health": HealthV1, "sonar": SonarV1, "sim/truth": TruthV1}
    assert set(keys) == set(expected) | {"particles"}
    for suffix, cls in expected.items():
        k = keys[suffix]
        assert k["encoding"] == f"application/json;{cls.SCHEMA}"
        assert set(k["last"]) == {f.name for f in dataclasses.fields(cls)} | {"schema"}, suffix
        assert k["age_s"] < 2.0
    assert keys["particles"]["encoding"] == "application/octet-stream;lauv.ParticleCloud.v1"
    assert keys["particles"]["last"]["count"] == 200
    assert keys["particles"]["last"]["weight_sum"] == pytest.approx(1.0, abs=1e-5)
    # Rates as documented (wall clock), within the jitter of a loaded 2-core machine.
    documented_hz = {"nav": 10, "particles": 2, "setpoint": 5, "sonar": 5, "sim/truth": 20, "mission": 1, "health": 1}
    for suffix, hz in documented_hz.items():
        assert keys[suffix]["rate_hz"] == pytest.approx(hz, rel=0.35), (suffix, keys[suffix]["rate_hz"])
    # Plausible values: the estimate against the truth, by the monitor.
    # Truth interpolated at each estimate's time: exact for this straight-line motion.
    assert v["error_rms_m"] == pytest.approx(math.hypot(0.2, 0.1), abs=0.01) and v["error_samples"] >= 10
    assert keys["nav"]["last"]["time_s"] > 0 and keys["sim/truth"]["last"]["time_s"] > 0
    # The queryables answered the separate process.
    (status,) = [r for r in snap["status"] if r["ok"]]
    assert status["key"] == "lauv/1/status" and status["encoding"] == "application/json;lauv.Status.v1"
    s = StatusV1.from_dict(status["payload"])
    assert s.role == "autopilot" and s.nav is not None and s.health is not None and s.published > 10
    assert s.last_publish_age_s is not None and s.last_publish_age_s < 1.0
    (plan,) = snap["plan"]
    assert plan["ok"] and RouteV1.from_dict(plan["payload"]).waypoints_en_m[-1] == (60.0, 25.0)
    (sim_status,) = snap["sim_status"]
    assert StatusV1.from_dict(sim_status["payload"]).truth is not None


WATCHER = r"""
import sys, time, zenoh
from telemetry.options import ZenohOptions, build_config
s = zenoh.open(build_config(ZenohOptions(mode="client", connect=(sys.argv[1],))))
sub = s.liveliness().declare_subscriber("lauv/*/alive/*", zenoh.handlers.RingChannel(64), history=True)
data = s.declare_subscriber("lauv/**", lambda sample: None)
print("WATCHING", flush=True)
end = time.monotonic() + float(sys.argv[2])
while time.monotonic() < end:
    sample = sub.try_recv()
    if sample is None:
        time.sleep(0.005)
        continue
    print("PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE", sample.key_expr, flush=True)
s.close()
"""


def read_line(proc: subprocess.Popen, timeout_s: float) -> str:
    box: list[str] = []
    t = threading.Thread(target=lambda: box.append(proc.stdout.readline()), daemon=True)
    t.start()
    t.join(timeout_s)
    assert box, f"no line from the child within {timeout_s} s"
    return box[0].strip()


def test_liveliness_appears_and_disappears_when_the_publisher_closes(endpoint):
    pub = TelemetryPublisher.open(ZenohOptions(listen=(endpoint,)), system_id=9, role="autopilot")
    watcher = subprocess.Popen([sys.executable, "-c", WATCHER, endpoint, "15"], stdout=subprocess.PIPE, text=True,
                               cwd=ROOT, env=ENV)
    try:
        assert read_line(watcher, 10) == "WATCHING"
        assert read_line(watcher, 5) == "PUT lauv/9/alive/autopilot"
        t0 = time.monotonic()
        pub.close()
        assert time.monotonic() - t0 < 2.0
        assert read_line(watcher, 5) == "DELETE lauv/9/alive/autopilot"
    finally:
        pub.close()
        watcher.kill()
        watcher.wait(5)


PUBLISHER = r"""
import sys, time
from telemetry.options import ZenohOptions
from telemetry.publisher import TelemetryPublisher
pub = TelemetryPublisher.open(ZenohOptions(listen=(sys.argv[1],)), system_id=8, role="sim")
print("READY", flush=True)
time.sleep(60)
"""


def test_liveliness_disappears_when_the_process_is_killed(endpoint):
    import zenoh

    child = subprocess.Popen([sys.executable, "-c", PUBLISHER, endpoint], stdout=subprocess.PIPE, text=True, cwd=ROOT,
                             env=ENV, start_new_session=True)
    session = None
    try:
        assert read_line(child, 10) == "READY"
        session = zenoh.open(build_config(ZenohOptions(mode="client", connect=(endpoint,))))
        events: list[tuple[str, str]] = []
        session.liveliness().declare_subscriber(
            "lauv/*/alive/*",
            lambda s: events.append(("PUT" if s.kind == zenoh.SampleKind.PUT else "DELETE", str(s.key_expr))),
            history=True)
        assert wait_for(lambda: ("PUT", "lauv/8/alive/sim") in events, 5.0), events
        os.killpg(child.pid, signal.SIGKILL)  # no chance to undeclare anything
        assert wait_for(lambda: ("DELETE", "lauv/8/alive/sim") in events, 5.0), events
    finally:
        if session is not None:
            session.close()
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
        child.wait(5)


def test_client_mode_unreachable_is_one_clear_error_or_optional(caplog):
    dead = f"tcp/127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    with pytest.raises(TelemetryConnectError) as info:
        TelemetryPublisher.open(ZenohOptions(mode="client", connect=(dead,)), system_id=1, role="sim")
    assert time.monotonic() - t0 < 2.0
    text = str(info.value)
    assert f"cannot open the Zenoh session (mode client, connect {dead}" in text
    assert "--zenoh-optional" in text and "\n" not in text and ".rs:" not in text
    with caplog.at_level(logging.WARNING, logger="telemetry.publisher"):
        pub = TelemetryPublisher.open(ZenohOptions(mode="client", connect=(dead,), optional=True), system_id=1,
                                      role="sim")
    assert not pub.enabled and "telemetry off (--zenoh-optional)" in caplog.text
    assert not pub.publish("sim/truth", truth())


def test_listen_port_in_use_is_one_clear_error():
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        ep = f"tcp/127.0.0.1:{busy.getsockname()[1]}"
        with pytest.raises(TelemetryConnectError, match="Address already in use.*give another --zenoh-listen"):
            TelemetryPublisher.open(ZenohOptions(listen=(ep,)), system_id=1, role="autopilot")


def test_malformed_config_is_an_error_even_when_optional(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(TelemetryConfigError, match="--zenoh-config .*bad.json5"):
        TelemetryPublisher.open(ZenohOptions(config_file=bad, optional=True), system_id=1, role="autopilot")


def test_publish_never_blocks_with_the_endpoint_unreachable():
    dead = f"tcp/127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    # Peer mode: the session opens (Zenoh retries in the background) and nothing is listening.
    pub = TelemetryPublisher.open(ZenohOptions(connect=(dead,)), system_id=1, role="autopilot",
                                  periods_s={"nav": 1e-9})  # rate limit off: every call is queued
    open_s = time.monotonic() - t0
    message = nav()
    per_call: list[float] = []
    try:
        t_all = time.perf_counter()
        for _ in range(10_000):
            t = time.perf_counter()
            pub.publish("nav", message)
            per_call.append(time.perf_counter() - t)
        total_s = time.perf_counter() - t_all
        limited = TelemetryPublisher.open(ZenohOptions(connect=(dead,)), system_id=2, role="autopilot")
        t = time.perf_counter()
        for _ in range(10_000):
            limited.publish("nav", message)  # the default 10 Hz: almost all skipped
        limited_s = time.perf_counter() - t
        limited.close()
    finally:
        t = time.monotonic()
        pub.close()
        close_s = time.monotonic() - t
    median_us = statistics.median(per_call) * 1e6
    p99_us = sorted(per_call)[9_899] * 1e6
    print(f"\npublish() x 10,000, endpoint unreachable: total {total_s * 1e3:.1f} ms, median {median_us:.2f} us, "
          f"p99 {p99_us:.2f} us, max {max(per_call) * 1e6:.0f} us; rate-limited {limited_s / 1e4 * 1e6:.2f} us/call; "
          f"open {open_s:.2f} s, close {close_s * 1e3:.1f} ms; {pub.stats()}")
    assert median_us < 50.0
    assert total_s < 0.5
    assert close_s < 2.5
    assert pub.stats().enqueued == 10_000


def test_a_stalled_subscriber_slows_neither_publish_nor_the_others(endpoint):
    import zenoh

    pub = TelemetryPublisher.open(ZenohOptions(listen=(endpoint,)), system_id=5, role="autopilot",
                                  periods_s={"particles": 1e-9})
    stalled = subprocess.Popen([sys.executable, "-c", WATCHER, endpoint, "60"], stdout=subprocess.PIPE, text=True,
                               cwd=ROOT, env=ENV, start_new_session=True)
    healthy = None
    try:
        assert read_line(stalled, 10) == "WATCHING"
        assert read_line(stalled, 5) == "PUT lauv/5/alive/autopilot"
        os.killpg(stalled.pid, signal.SIGSTOP)  # subscribed, then stalled: its socket fills up
        healthy = zenoh.open(build_config(ZenohOptions(mode="client", connect=(endpoint,))))
        got = [0]
        healthy.declare_subscriber("lauv/5/particles", lambda s: got.__setitem__(0, got[0] + 1))
        time.sleep(0.3)
        big = cloud(1.0)
        per_call = []
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            t = time.perf_counter()
            pub.publish("particles", big)
            per_call.append(time.perf_counter() - t)
            time.sleep(0.0005)
        received = got[0]
        print(f"\nstalled subscriber: {len(per_call)} publish() calls, median "
              f"{statistics.median(per_call) * 1e6:.2f} us, max {max(per_call) * 1e6:.0f} us; the healthy subscriber "
              f"got {received}; {pub.stats()}")
        assert statistics.median(per_call) < 50e-6
        assert received > 100  # the others still get their samples
        t = time.monotonic()
        pub.close()
        assert time.monotonic() - t < 2.5
    finally:
        pub.close()
        if healthy is not None:
            healthy.close()
        os.killpg(stalled.pid, signal.SIGKILL)
        stalled.wait(5)
