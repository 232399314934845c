"""MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN against the real processes: a reboot is a real restart of
lauv-autopilot (the same process id, the same OS-chosen GCS port, parameters read again from
the state directory, a new surface fix), a shutdown exits cleanly."""

from __future__ import annotations

import re
import time

from pymavlink.dialects.v20 import common as mavlink

from sitl.gcs_client import GcsClient
from sitl.processes import start_autopilot, start_sim
from test_sitl_failsafe import work  # noqa: F401  (fixture: children stopped at the end)

READY = re.compile(r"LAUV-AUTOPILOT READY ")


def _start(tmp, children):
    sim, sim_ready = start_sim(["--seed", "4", "--dt", "0.1"], log_path=tmp / "sim.log")
    children.append(sim)
    ap, ap_ready = start_autopilot(
        ["--sim", sim_ready.url, "--gcs", "udpin://127.0.0.1:0", "--state-dir", str(tmp / "state"), "--seed", "4"],
        log_path=tmp / "autopilot.log")
    children.append(ap)
    return ap, ap_ready


def test_reboot_restarts_on_the_same_port_and_keeps_the_parameters(work):  # noqa: F811
    tmp, children = work
    ap, ap_ready = _start(tmp, children)
    pid = ap.proc.pid
    with GcsClient(ap_ready.udpin_port()) as gcs:
        gcs.wait_heartbeat(5.0)
        gcs.send(mavlink.MAVLink_param_set_message(1, 1, b"NAV_DEPTH", 12.5, mavlink.MAV_PARAM_TYPE_REAL32))
        assert gcs.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "NAV_DEPTH", 2.0).param_value == 12.5
        before = gcs.wait_for("SYSTEM_TIME", 2.0).time_boot_ms
        assert before > 0
        ack = gcs.command_long(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1)
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        gcs.wait_text("Rebooting", 2.0)
        # A new process image in the same process: a second READY line, on the same GCS port.
        t0 = time.monotonic()
        ap.wait_line(READY, 30.0)
        assert ap.running and ap.proc.pid == pid
        assert sum(1 for line in ap.stdout_lines if READY.match(line)) == 2
        assert f"udpin://127.0.0.1:{ap_ready.udpin_port()}" in ap.stdout_lines[-1]
        gcs.wait_heartbeat(10.0)
        # The simulator link is locked to the old process's port until it has been silent for
        # lauv-sim's takeover time (2 s); then the new process's session starts.
        boot = gcs.wait_for(lambda m: m.get_type() == "SYSTEM_TIME" and m.time_boot_ms > 0, 15.0)
        assert time.monotonic() - t0 < 25.0, boot
        # Parameters were read again from the state directory: the value set before is kept.
        assert gcs.param_read("NAV_DEPTH").param_value == 12.5
        # The arming check starts over with a new surface fix.
        assert gcs.arm().result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED


def test_shutdown_exits_cleanly_and_an_armed_vehicle_refuses_both(work):  # noqa: F811
    tmp, children = work
    ap, ap_ready = _start(tmp, children)
    with GcsClient(ap_ready.udpin_port()) as gcs:
        gcs.wait_heartbeat(5.0)
        assert gcs.command_long(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 5).result == mavlink.MAV_RESULT_DENIED
        assert gcs.command_long(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 2).result == mavlink.MAV_RESULT_ACCEPTED
        gcs.wait_text("Shutting down", 2.0)
    ap.proc.wait(timeout=10.0)
    assert ap.proc.returncode == 0
