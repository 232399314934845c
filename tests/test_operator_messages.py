"""Issue 12, operator friction: what a new user reads when lauv-sitl or lauv-mission cannot do what
was asked. One line that says why, the documented exit status, never a traceback, and no
``lauv-sitl-*`` folder left in the temporary directory (unless --keep-logs, which says where).

Most checks run in-process (no child started); the few flights are short toy ones with
``--no-zenoh`` (no shared port) and ``--speedup 0``.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from mission import cli as mission_cli
from mission import gcs_session
from mission.maps import load_map
from mission.mission_items import VehicleLimits
from mission.mission_protocol import OperationResult
from sitl import __main__ as sitl_main
from sitl import mission as sitl_mission
from sitl.gcs_client import GcsTimeout

ROOT = Path(__file__).resolve().parents[1]
OFF_MAP_WPL = "QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t0\t0\t0\t1\n1\t0\t3\t16\t0\t0\t0\t0\t0\t0\t-20\t1\n"
RUN_TIMEOUT_S = 120


# --- lauv-sitl: everything decided before a process starts ---------------------------------------
def _run_in_process(tmp_path: Path, capsys, *argv: str) -> tuple[int, str]:
    args = sitl_main.build_parser().parse_args(["--no-zenoh", "--no-progress", "--no-figures",
                                                "--out", str(tmp_path / "out"), *argv])
    code = sitl_main.run(args)
    return code, capsys.readouterr().err


def test_a_mission_off_the_map_is_refused_up_front_with_the_vehicle_s_reason(tmp_path, capsys, monkeypatch):
    mission = tmp_path / "f.waypoints"
    mission.write_text(OFF_MAP_WPL)
    monkeypatch.setattr(sitl_main, "fly", lambda *a: pytest.fail("a refused mission must not fly"))
    t0 = time.monotonic()
    code, err = _run_in_process(tmp_path, capsys, "--mission", str(mission))
    assert time.monotonic() - t0 < 5.0
    assert code == 2 and err.count("\n") == 1, err
    assert err.startswith(f"lauv-sitl: error: --mission: {mission}: the autopilot would refuse it on map toy: "
                          "MAV_MISSION_INVALID_PARAM5_X (item 0: ")
    assert "off the map 'toy': north outside -15..54 m)" in err
    assert err.count("MAV_MISSION_INVALID_PARAM5_X") == 1
    assert not (tmp_path / "out").exists()


def test_the_launcher_checks_missions_with_the_autopilot_s_own_limits():
    from autopilot.service.service import MISSION_MAX_DEPTH_M, MISSION_MAX_ITEMS, MISSION_MAX_SPEED_M_S

    limits = sitl_main.mission_limits(load_map("toy"))
    assert limits == VehicleLimits(max_depth_m=MISSION_MAX_DEPTH_M, clearance_m=2.0, max_items=MISSION_MAX_ITEMS,
                                   max_speed_m_s=MISSION_MAX_SPEED_M_S)


def _bad_files(tmp: Path) -> dict[str, Path]:
    (tmp / "empty.plan").write_bytes(b"")
    (tmp / "binary.plan").write_bytes(bytes(range(256)) * 8)
    (tmp / "header.waypoints").write_text("QGC WPL 110\n")
    (tmp / "partial.plan").write_text('{"fileType": "Plan"}')
    (tmp / "inf.waypoints").write_text("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\tnan\tinf\t0\t1\n")
    (tmp / "a-directory").mkdir()
    return {p.name: p for p in tmp.iterdir()}


@pytest.mark.parametrize("name, message", [
    ("empty.plan", "line 1: neither a QGC WPL 110 file"),
    ("binary.plan", "line 2: not UTF-8 text"),
    ("header.waypoints", "the mission has no items"),
    ("partial.plan", "mission: missing"),
    ("inf.waypoints", "line 2: LON: 'inf' is not finite"),
    ("a-directory", "file: not a regular file"),
    ("missing.plan", "no such file"),
])
def test_bad_mission_files_are_one_line_and_exit_2(tmp_path, capsys, name, message):
    files = _bad_files(tmp_path)
    path = files.get(name, tmp_path / name)
    code, err = _run_in_process(tmp_path, capsys, "--mission", str(path))
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"lauv-sitl: error: --mission: {path}: ") and message in err, err


@pytest.mark.parametrize("argv, message", [
    (["--map", "{tmp}/binary.plan"], "--map: "),
    (["--map", "{tmp}/a-directory"], "--map: "),
    (["--map", "{tmp}/empty.plan"], "--map: "),
    (["--world", "{tmp}/binary.plan"], "--world: "),
    (["--signing-key", "{tmp}/a-directory"], "--signing-key: "),
    (["--signing-key", "{tmp}/binary.plan"], "--signing-key: "),
    (["--signing-key", "{tmp}/empty.plan"], "--signing-key: "),
    (["--out", "{tmp}/binary.plan"], "--out: {tmp}/binary.plan: exists and is not a directory"),
    (["--out", "/dev/null/out"], "--out: /dev/null/out: Not a directory"),
    (["--start-east", "1e308", "--start-north", "10"], "the start (1e+308, 10.0) m (--start-east/--start-north) is off"),
    (["--goal-east", "99999999999999999999999", "--goal-north", "10"], "the goal (1e+23, 10.0) m"),
    (["--goal-lat", "1e308", "--goal-lon", "0"], "--goal-lat/--goal-lon: 1e+308, 0 is not a latitude/longitude"),
    (["--depth", "1e308"], "--depth: must be <= 100 m"),
    (["--particles", "99999999999999999999999"], "--particles: must be in 10..100000"),
])
def test_bad_inputs_are_one_line_and_exit_2(tmp_path, capsys, argv, message):
    _bad_files(tmp_path)
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    code, err = _run_in_process(tmp_path, capsys, *argv)
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("lauv-sitl: error: ") and message.replace("{tmp}", str(tmp_path)) in err, err
    assert len(err) < 400


@pytest.mark.parametrize("option", ["--start-east", "--depth", "--dt", "--speedup", "--time-limit", "--world-error-m",
                                    "--compass-deviation-deg", "--start-lat", "--particles", "--seed"])
@pytest.mark.parametrize("value", ["nan", "inf", "1e309", "abc", "", "0x10"])
def test_bad_numbers_are_argparse_errors(option, value, capsys):
    with pytest.raises(SystemExit) as exc:
        sitl_main.build_parser().parse_args([option, value])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.splitlines()[-1].startswith(f"lauv-sitl: error: argument {option}: "), err
    assert "Traceback" not in err


def test_a_goal_off_the_map_fails_fast_before_anything_starts(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sitl_main, "fly", lambda *a: pytest.fail("an off-map goal must not fly"))
    code, err = _run_in_process(tmp_path, capsys, "--goal-east", "200", "--goal-north", "10")
    assert code == 2 and err == ("lauv-sitl: error: the goal (200.0, 10.0) m (--goal-east/--goal-north) is off map toy "
                                 "(east 0..80 m, north -15..54 m)\n")


# --- lauv-sitl: why a flight did not achieve its goal -----------------------------------------------
def _row(reached: bool, *, grounded: bool = False, closest: float = 1.0) -> dict:
    return {"reached_goal": float(reached), "grounded": float(grounded), "closest_to_goal_m": closest,
            "settings": {"goal_radius_m": 3.0}}


def _flight(**kw) -> sitl_mission.FlightLog:
    flight = sitl_mission.FlightLog(goal_en_m=(60.0, 25.0), time_limit_s=300.0)
    for key, value in kw.items():
        setattr(flight, key, value)
    return flight


MISSED = "Goal missed: estimate 4.2 m from it after 2 go-arounds (radius 2 m, estimate 2-sigma 1.1 m)"


@pytest.mark.parametrize("row, flight, expected", [
    (_row(True), _flight(arrived_by="estimate"), None),
    (_row(True), _flight(arrived_by="autopilot"), None),
    # The truth passed within the radius, but the autopilot gave up: not achieved.
    (_row(True), _flight(arrived_by="autopilot gave up", texts=[(4, MISSED)]),
     f"goal not reached: the autopilot gave up: {MISSED}; the truth came within 1.0 m of the goal (3 m needed)"),
    (_row(False, closest=12.5), _flight(arrived_by=""),
     "goal not reached: the truth came within 12.5 m of the goal (3 m needed), stopped at the 300 s time limit"),
    (_row(False, grounded=True), _flight(arrived_by="estimate"),
     "goal not reached: the vehicle grounded (its true track went into the simulated seafloor, over land or off "
     "the map)"),
    (_row(True), _flight(mission_file=Path("m.plan"), mission_items=3, items_reached=[0, 1, 2], mission_complete=True,
                         arrived_by="mission complete"), None),
    (_row(False, closest=30.0), _flight(mission_file=Path("m.plan"), mission_items=4, items_reached=[0], arrived_by=""),
     "mission not complete: 1/4 items reached (not 1, 2, 3), stopped at the 300 s time limit"),
    (_row(False, closest=30.0), _flight(mission_file=Path("m.plan"), mission_items=2, items_reached=[0],
                                        arrived_by="mission paused",
                                        texts=[(2, "Mission paused: item 1: no route (blocked)")]),
     "mission not complete: 1/2 items reached (not 1), the autopilot paused it: Mission paused: item 1: no route "
     "(blocked)"),
    # A mission not complete whose truth happened to pass its last point is still not achieved.
    (_row(True), _flight(mission_file=Path("m.plan"), mission_items=2, items_reached=[0, 1], arrived_by=""),
     "mission not complete: 2/2 items reached, stopped at the 300 s time limit"),
])
def test_not_reached_reasons(row, flight, expected):
    assert sitl_main.not_reached_reason(row, flight) == expected


class _RefusingGcs:
    """upload_plan's view of a GcsClient whose vehicle refuses (the reason trails the ACK)."""

    def __init__(self, text: str | None) -> None:
        self.texts: list[tuple[int, str]] = [(6, "Mission accepted: 3 items")]  # an older one: not the reason
        self.text = text

    def upload_mission(self, plan, *, timeout_s):
        return OperationResult("upload", mavlink.MAV_MISSION_INVALID_PARAM5_X, 0,
                               detail="vehicle answered MAV_MISSION_INVALID_PARAM5_X")

    def wait_text(self, match, timeout_s, *, since=0):
        if self.text is not None and match(self.text):
            return self.text
        raise GcsTimeout("none")


def test_a_vehicle_refusal_in_flight_is_its_whole_reason_with_the_code_once():
    reason = "MAV_MISSION_INVALID_PARAM5_X (item 1: (1.0 E, 99.0 N m) off the map 'toy': north outside -15..54 m)"
    with pytest.raises(sitl_mission.MissionRefusedError) as exc:
        sitl_mission.upload_plan(_RefusingGcs(f"Mission refused: {reason}"), sitl_mission.MissionPlan())
    assert str(exc.value) == f"mission upload refused by the autopilot: {reason}"
    assert isinstance(exc.value, sitl_mission.GoalRefusedError)  # lauv-sitl: exit 3
    with pytest.raises(sitl_mission.MissionRefusedError) as exc:
        sitl_mission.upload_plan(_RefusingGcs(None), sitl_mission.MissionPlan())
    assert str(exc.value) == "mission upload refused by the autopilot: MAV_MISSION_INVALID_PARAM5_X (no reason given)"


# --- lauv-sitl as a process: exit status and no leftover folder ------------------------------------
def _sitl_argv(tmp_path: Path, *args: str) -> list[str]:
    return [sys.executable, "-m", "sitl", "--out", str(tmp_path / "out"), "--no-progress", "--no-figures",
            "--no-zenoh", *args]


def _env(tmp_path: Path) -> dict[str, str]:
    return dict(os.environ, TMPDIR=str(tmp_path))


def _leftovers(tmp_path: Path) -> list[Path]:
    return sorted(tmp_path.glob("lauv-sitl-*"))


def test_the_issue_s_off_map_mission_as_a_process(tmp_path):
    mission = tmp_path / "f.waypoints"
    mission.write_text(OFF_MAP_WPL)
    proc = subprocess.run(_sitl_argv(tmp_path, "--mission", str(mission)), capture_output=True, text=True,
                          timeout=RUN_TIMEOUT_S, cwd=str(ROOT), env=_env(tmp_path))
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "MAV_MISSION_INVALID_PARAM5_X (item 0: " in proc.stderr and "off the map 'toy'" in proc.stderr
    assert _leftovers(tmp_path) == []


def _children_of(marker: str) -> list[int]:
    """PIDs of processes whose command line holds ``marker`` (this test's own tmp_path)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if marker in cmdline and "-m autopilot" in cmdline:
                pids.append(int(entry.name))
    return pids


def _start_flight(tmp_path: Path) -> tuple[subprocess.Popen, int]:
    """A toy flight paced at real time (it lasts minutes), once its autopilot runs: (launcher, autopilot pid)."""
    proc = subprocess.Popen(_sitl_argv(tmp_path, "--speedup", "1"), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=str(ROOT), env=_env(tmp_path), start_new_session=True)
    deadline = time.monotonic() + 60
    # Both children up and the autopilot past its READY line: its tlog (opened in start(), before
    # READY) holds frames once the lockstep session runs. A fixed sleep raced on a loaded machine.
    while not ((pids := _children_of(str(tmp_path)))
               and any(t.stat().st_size > 0 for t in tmp_path.glob("lauv-sitl-*/**/*.tlog"))):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.2)
    time.sleep(1.0)  # the launcher's ground station connected
    return proc, pids[0]


@pytest.mark.parametrize("signum, code, line", [(signal.SIGINT, 130, "lauv-sitl: interrupted"),
                                                (signal.SIGTERM, 143, "lauv-sitl: stopped by SIGTERM")])
def test_ctrl_c_and_sigterm_stop_the_children_and_remove_the_folder(tmp_path, signum, code, line):
    proc, ap_pid = _start_flight(tmp_path)
    try:
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == code and err.strip().splitlines()[-1] == line, err
    assert "Traceback" not in err
    assert _leftovers(tmp_path) == []
    assert _children_of(str(tmp_path)) == []  # the autopilot went too (it has its own session)


def test_a_child_crash_is_said_and_the_folder_removed(tmp_path):
    proc, ap_pid = _start_flight(tmp_path)
    try:
        os.kill(ap_pid, signal.SIGKILL)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    [reason] = [l for l in err.splitlines() if l.startswith("lauv-sitl:")]
    assert proc.returncode == 1, err
    assert reason.startswith("lauv-sitl: lauv-autopilot was killed by signal 9 during the flight"), err
    assert reason.endswith("(the logs were removed: --keep-logs keeps them)")
    assert _leftovers(tmp_path) == []


def test_kept_logs_of_a_failed_run_say_where(tmp_path):
    proc = subprocess.run(_sitl_argv(tmp_path, "--goal-east", "75", "--goal-north", "45", "--time-limit", "3",
                                     "--keep-logs"),
                          capture_output=True, text=True, timeout=RUN_TIMEOUT_S, cwd=str(ROOT), env=_env(tmp_path))
    assert proc.returncode == 3, proc.stderr[-3000:]
    lines = proc.stderr.strip().splitlines()
    assert lines[-2].startswith("lauv-sitl: goal not reached: ")
    assert lines[-1] == f"logs in {tmp_path / 'out' / 'logs'}"
    assert (tmp_path / "out" / "logs" / "lauv-autopilot.log").is_file()
    assert _leftovers(tmp_path) == []


def test_a_mission_not_completed_exits_3_with_the_items(tmp_path):
    proc = subprocess.run(_sitl_argv(tmp_path, "--mission", str(ROOT / "examples" / "toy-mission.plan"),
                                     "--time-limit", "3"),
                          capture_output=True, text=True, timeout=RUN_TIMEOUT_S, cwd=str(ROOT), env=_env(tmp_path))
    assert proc.returncode == 3, proc.stderr[-3000:]
    [reason] = [l for l in proc.stderr.splitlines() if l.startswith("lauv-sitl:")]
    assert reason.startswith("lauv-sitl: mission not complete: 0/5 items reached (not 0, 1, 2, 3, 4)"), reason
    assert reason.endswith("stopped at the 3 s time limit")
    assert _leftovers(tmp_path) == []


# --- lauv-mission: a full peer table, and what "no vehicle" knows ------------------------------------
def test_no_vehicle_says_what_was_heard():
    assert gcs_session._heard_summary({}) == "nothing was received at all (no MAVLink frame passed)"
    heard = {(1, 1): {"SYS_STATUS": 3, "PARAM_VALUE": 1}, (255, 190): {"HEARTBEAT": 2}}
    text = gcs_session._heard_summary(heard)
    assert text.startswith("heard 4 frame(s) from system 1 component 1 (SYS_STATUS, PARAM_VALUE); "
                           "2 frame(s) from system 255 component 190 (HEARTBEAT)")
    assert "a vehicle that talks but sends us no HEARTBEAT" in text


def test_lauv_mission_against_a_silent_port_says_nothing_was_heard():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))  # a port that takes datagrams and never answers
    try:
        proc = subprocess.run([sys.executable, "-m", "mission.cli", "--connect",
                               f"udpout://127.0.0.1:{sock.getsockname()[1]}", "--heartbeat-timeout", "0.5",
                               "mode", "MANUAL"], capture_output=True, text=True, timeout=60, cwd=str(ROOT))
    finally:
        sock.close()
    assert proc.returncode == 5 and proc.stderr.count("\n") == 1, proc.stderr
    assert proc.stderr.rstrip().endswith("within 0.5 s; nothing was received at all (no MAVLink frame passed)")


@pytest.mark.parametrize("argv", [
    ["--heartbeat-timeout", "nan", "mode", "MANUAL"], ["--heartbeat-timeout", "inf", "mode", "MANUAL"],
    ["--heartbeat-timeout", "-1", "mode", "MANUAL"], ["--command-timeout", "1e309", "mode", "MANUAL"],
    ["--command-retries", "1e308", "mode", "MANUAL"], ["--command-retries", "99999999999999999999", "mode", "MANUAL"],
    ["--target-system", "nan", "mode", "MANUAL"], ["--target-system", "256", "mode", "MANUAL"],
    ["monitor", "--count", "inf"], ["monitor", "--duration", "nan"], ["monitor", "--count", "0"],
    ["mode", "FLY"], [],
])
def test_lauv_mission_bad_numbers_are_one_line_and_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        mission_cli.parse_config(["--connect", "udpout://127.0.0.1:9", *argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.splitlines()[-1].startswith("lauv-mission") and "error: " in err.splitlines()[-1], err
    assert "Traceback" not in err


@pytest.mark.parametrize("name, message", [
    ("empty.plan", "line 1: neither a QGC WPL 110 file"), ("binary.plan", "line 2: not UTF-8 text"),
    ("partial.plan", "mission: missing"), ("inf.waypoints", "line 2: LON: 'inf' is not finite"),
    ("a-directory", "file: not a regular file"), ("missing.plan", "file: No such file or directory"),
])
def test_lauv_mission_bad_upload_files_exit_2_before_sending(tmp_path, name, message):
    files = _bad_files(tmp_path)
    path = files.get(name, tmp_path / name)
    out, err = _Buffer(), _Buffer()
    config = mission_cli.parse_config(["--connect", "udpout://127.0.0.1:9", "upload", str(path)])
    assert mission_cli.main(config, out=out, err=err) == 2
    assert err.text.startswith(f"bad mission file: {path}: {message}"), err.text
    assert err.text.count("\n") == 1


class _Buffer:
    def __init__(self) -> None:
        self.text = ""

    def write(self, s: str) -> int:
        self.text += s
        return len(s)

    def flush(self) -> None:
        pass


def test_lauv_mission_gets_through_a_full_peer_table(tmp_path):
    """The autopilot's table (8 ground stations a link) full of heartbeating stations: lauv-mission
    evicts the least recently heard one and gets its answers (mode and a mission download)."""
    from sitl.processes import start_autopilot, start_sim

    children = []
    stop = threading.Event()
    sockets: list[socket.socket] = []
    try:
        sim, sim_ready = start_sim(["--seed", "3", "--dt", "0.02"], log_path=tmp_path / "sim.log")
        children.append(sim)
        ap, ap_ready = start_autopilot(["--sim", sim_ready.url, "--gcs", "udpin://127.0.0.1:0", "--state-dir",
                                        str(tmp_path / "state")], log_path=tmp_path / "autopilot.log")
        children.append(ap)
        port = ap_ready.udpin_port()
        packer = mavlink.MAVLink(None, srcSystem=250, srcComponent=190)
        heartbeat = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                      mavlink.MAV_STATE_ACTIVE, 3).pack(packer)
        for _ in range(8):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            sockets.append(s)

        def stations() -> None:  # 8 stations heartbeating at 5 Hz, reading nothing back
            while not stop.wait(0.2):
                for s in sockets:
                    s.sendto(heartbeat, ("127.0.0.1", port))
                    try:
                        while s.recv(65535):
                            pass
                    except BlockingIOError:
                        pass

        threading.Thread(target=stations, daemon=True).start()
        time.sleep(1.0)
        for args in (["mode", "MANUAL"], ["download", str(tmp_path / "back.waypoints")]):
            proc = subprocess.run([sys.executable, "-m", "mission.cli", "--connect", f"udpout://127.0.0.1:{port}",
                                   *args], capture_output=True, text=True, timeout=60, cwd=str(ROOT))
            assert proc.returncode == 0, (args, proc.stderr)
        assert (tmp_path / "back.waypoints").is_file()
    finally:
        stop.set()
        for child in reversed(children):
            child.stop()
        for s in sockets:
            s.close()
    assert "peer table full" in (tmp_path / "autopilot.log").read_text()
