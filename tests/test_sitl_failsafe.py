"""Failsafes with real processes: ground-station loss, simulator killed and restarted, and
parameters persisted across an autopilot restart."""

from __future__ import annotations

import json
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl.gcs_client import GcsClient
from sitl.mission import arm_when_ready
from sitl.processes import start_autopilot, start_sim

GUIDED, SURFACE = 4, 9
IMU_BITS = mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL | mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO


@pytest.fixture
def work(tmp_path):
    children = []
    yield tmp_path, children
    for child in reversed(children):
        child.stop()


def _arm(gcs: GcsClient, timeout_s: float = 30.0) -> None:
    # Paced by SYS_STATUS's PREARM_CHECK bit (lauv-sitl's own helper): a 10 Hz retry loop used up
    # the autopilot's STATUSTEXT budget (5/s, burst 20) on a loaded machine, and the "Goal
    # accepted" a test waits for next was dropped.
    arm_when_ready(gcs, timeout_s)


def test_gcs_loss_then_simulator_loss_and_recovery(work):
    tmp, children = work
    sim, sim_ready = start_sim(["--seed", "5", "--dt", "0.02"], log_path=tmp / "sim.log")
    children.append(sim)
    ap, ap_ready = start_autopilot(
        ["--sim", sim_ready.url, "--gcs", "udpin://127.0.0.1:0", "--state-dir", str(tmp / "state"), "--seed", "5",
         "--sim-timeout", "1.0", "--gcs-timeout", "2.0", "--gcs-failsafe", "surface"],
        log_path=tmp / "autopilot.log",
    )
    children.append(ap)
    with GcsClient(ap_ready.udpin_port()) as gcs:
        gcs.wait_heartbeat(5.0)
        _arm(gcs)
        assert gcs.set_mode(GUIDED).result == mavlink.MAV_RESULT_ACCEPTED

        # Ground station silent for longer than FS_GCS_TIMEOUT: FS_GCS_ENABLE=1 surfaces.
        assert not any("GCS lost" in t for _, t in gcs.texts)  # 1 Hz heartbeats keep it alive
        gcs.send_heartbeats = False
        text = gcs.wait_text("GCS lost", 5.0)
        assert 1.9 < time.monotonic() - gcs.last_heartbeat_s < 4.0, text
        assert "SURFACE" in text
        gcs.wait_heartbeat(2.0, predicate=lambda m: m.custom_mode == SURFACE)
        n = len(gcs.texts)
        gcs.send_heartbeats = True
        gcs.wait_text("GCS link regained", 3.0, since=n)
        assert gcs.set_mode(GUIDED).result == mavlink.MAV_RESULT_ACCEPTED

        # Simulator killed: within FS_SIM_TIMEOUT (1 s) the vehicle fails safe.
        status = gcs.wait_for("SYS_STATUS", 3.0)
        assert status.onboard_control_sensors_health & IMU_BITS == IMU_BITS
        n = len(gcs.texts)
        t0 = time.monotonic()
        sim.kill()
        msg = gcs.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "simulator lost" in m.text, 4.0)
        assert msg.severity == mavlink.MAV_SEVERITY_CRITICAL
        # The link was last heard at most one 100 ms keep-alive before the kill.
        assert 0.8 < time.monotonic() - t0 < 3.5
        hb = gcs.wait_heartbeat(2.0)
        assert hb.custom_mode == SURFACE and hb.system_status == mavlink.MAV_STATE_CRITICAL
        status = gcs.wait_for("SYS_STATUS", 3.0)
        assert status.onboard_control_sensors_health == mavlink.MAV_SYS_STATUS_GEOFENCE  # only "no fence breached"
        # While the simulator is lost, only SURFACE is accepted.
        assert gcs.set_mode(GUIDED).result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED

        # A simulator restarted on the same port answers the resent frame: the link recovers.
        sim2, _ = start_sim(["--seed", "5", "--dt", "0.02", "--listen", f"udp://127.0.0.1:{sim_ready.port}"],
                            log_path=tmp / "sim2.log")
        children.append(sim2)
        gcs.wait_text("Simulator link restored", 5.0, since=n)
        hb = gcs.wait_heartbeat(3.0, predicate=lambda m: m.system_status != mavlink.MAV_STATE_CRITICAL)
        assert hb.custom_mode == SURFACE  # stays in SURFACE until the operator changes it
        status = gcs.wait_for("SYS_STATUS", 3.0)
        deadline = time.monotonic() + 3.0
        while status.onboard_control_sensors_health & IMU_BITS != IMU_BITS and time.monotonic() < deadline:
            status = gcs.wait_for("SYS_STATUS", 3.0)
        assert status.onboard_control_sensors_health & IMU_BITS == IMU_BITS
        assert gcs.set_mode(GUIDED).result == mavlink.MAV_RESULT_ACCEPTED
    assert ap.running


def test_parameters_persist_across_restart(work):
    tmp, children = work
    state = tmp / "state"
    sim, sim_ready = start_sim(["--seed", "1"], log_path=tmp / "sim.log")
    children.append(sim)
    args = ["--sim", sim_ready.url, "--gcs", "udpin://127.0.0.1:0", "--state-dir", str(state), "--seed", "1"]
    ap, ready = start_autopilot(args, log_path=tmp / "autopilot.log")
    with GcsClient(ready.udpin_port()) as gcs:
        assert gcs.param_set("GUID_SPEED", 1.25).param_value == 1.25
        assert gcs.param_set("FS_GCS_ENABLE", 1, mavlink.MAV_PARAM_TYPE_INT32).param_value == 1
        assert gcs.param_set("PLN_ALPHA", float("nan")).param_value == pytest.approx(0.3)
    ap.stop()
    stored = json.loads((state / "params.json").read_text())["params"]
    assert stored == {"FS_GCS_ENABLE": 1.0, "GUID_SPEED": 1.25}
    assert not list(state.glob("*.tmp"))  # written atomically, no temporary file left
    # A new autopilot process (the simulator resets on its counter 1) reads them back.
    ap2, ready2 = start_autopilot(args, log_path=tmp / "autopilot2.log")
    children.append(ap2)
    with GcsClient(ready2.udpin_port()) as gcs:
        assert gcs.param_read("GUID_SPEED").param_value == 1.25
        assert gcs.param_read("FS_GCS_ENABLE").param_value == 1
        assert gcs.param_read("PLN_ALPHA").param_value == pytest.approx(0.3)
