"""``lauv-sitl`` end to end: two real flights of the toy goal with the same seed.

Each run starts lauv-sim and lauv-autopilot as child processes, flies the paper's goal (60, 25)
as a ground station (arm, GUIDED, SET_POSITION_TARGET_LOCAL_NED) and writes the report. Checked:

- the goal is reached and the estimate (GLOBAL_POSITION_INT as sent) is within 3 m of the truth
  (HIL_STATE_QUATERNION as received) at arrival, over the same simulation frame;
- lockstep determinism: the two runs send identical actuator frames (every frame, by counter),
  see identical truth, and report identical estimates wherever both logged one at the same
  simulation time (the position stream is paced by the wall clock, so its sample times differ);
- the autopilot's .tlog reads back with pymavlink's mavutil and holds HEARTBEAT and HIL_SENSOR.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mission.maps import load_map
from sitl.evaluation import read_trajectories

RUN_TIMEOUT_S = 120


def _fly(out: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sitl", "--out", str(out), "--seed", "4", "--keep-logs", "--no-progress"],
        capture_output=True, text=True, timeout=RUN_TIMEOUT_S, start_new_session=True,
    )


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    outs = []
    for name in ("a", "b"):
        out = tmp_path_factory.mktemp(f"sitl_{name}")
        proc = _fly(out)
        assert proc.returncode == 0, proc.stderr[-3000:]
        outs.append((out, proc))
    return outs


def test_report_and_goal_reached(two_runs):
    out, proc = two_runs[0]
    rows = json.loads((out / "results.json").read_text())
    assert len(rows) == 1
    row = rows[0]
    for key in ("scenario", "map", "planner", "seeds", "rmse_m", "final_error_m", "max_error_m", "path_length_m",
                "reached_goal", "real_time_factor"):
        assert key in row, key
    assert row["map"] == "toy" and row["planner"] == "localization-aware" and row["seeds"] == 1
    assert row["reached_goal"] == 1.0
    assert row["arrived_by"] in ("estimate", "autopilot")  # not the time limit
    # The toy flight stays localised and its final approach is straight (replans and go-arounds
    # are counted from the autopilot's STATUSTEXTs).
    assert row["replans"] == 0 and row["go_arounds"] == 0
    assert row["final_error_m"] < 3.0  # estimate vs truth at arrival
    assert row["max_error_m"] < 5.0
    assert 40.0 < row["path_length_m"] < 90.0
    # Lockstep runs as fast as the two processes can: faster than real time even on a loaded CI
    # machine (the speed targets themselves are benchmarks/sitl_speed.py's, not a test's).
    assert row["real_time_factor"] > 1.0
    assert (out / "run_sitl-toy.png").stat().st_size > 10_000
    assert "real-time factor" in proc.stdout
    assert f"logs in {out / 'logs'}" in proc.stderr  # --keep-logs: kept, and said where
    assert math.isfinite(row["consistency"]) and math.isfinite(row["crlb_rmse_m"])


def test_same_seed_same_trajectory(two_runs):
    bathy = load_map("toy")
    (out_a, _), (out_b, _) = two_runs
    a = read_trajectories(out_a / "logs" / "autopilot.tlog", bathy)
    b = read_trajectories(out_b / "logs" / "autopilot.tlog", bathy)
    # Every actuator frame (computed from the estimate) until the shorter run stopped.
    n = min(len(a.actuator_frames), len(b.actuator_frames))
    assert n > 2000  # 20 s of surface fix + about 60 s of flight at 50 Hz
    assert a.actuator_frames[:n] == b.actuator_frames[:n]
    # The truth of every common frame.
    m = min(len(a.truth_time_s), len(b.truth_time_s))
    assert (a.truth_time_s[:m] == b.truth_time_s[:m]).all()
    assert (a.truth_en_m[:m] == b.truth_en_m[:m]).all()
    # The estimates both runs reported at the same simulation time.
    est_a = dict(zip(a.estimate_time_s.tolist(), map(tuple, a.estimate_en_m.tolist())))
    est_b = dict(zip(b.estimate_time_s.tolist(), map(tuple, b.estimate_en_m.tolist())))
    common = sorted(set(est_a) & set(est_b))
    assert len(common) >= 3
    assert all(est_a[t] == est_b[t] for t in common)


def test_tlog_reads_back_with_mavutil(two_runs):
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    out, _ = two_runs[0]
    log = mavutil.mavlink_connection(str(out / "logs" / "autopilot.tlog"))
    types: dict[str, int] = {}
    while (msg := log.recv_match()) is not None:
        types[msg.get_type()] = types.get(msg.get_type(), 0) + 1
    for name in ("HEARTBEAT", "HIL_SENSOR", "HIL_ACTUATOR_CONTROLS", "HIL_STATE_QUATERNION", "GLOBAL_POSITION_INT",
                 "COMMAND_ACK", "STATUSTEXT"):
        assert types.get(name, 0) > 0, (name, types)
    assert types["HIL_SENSOR"] > 2000


ROOT = Path(__file__).resolve().parents[1]


def test_lauv_sitl_flies_a_mission_file(tmp_path):
    """``lauv-sitl --mission FILE``: upload, arm, MISSION_START, every item reached, the same report."""
    mission = ROOT / "examples" / "toy-mission.plan"
    proc = subprocess.run(
        [sys.executable, "-m", "sitl", "--mission", str(mission), "--out", str(tmp_path), "--seed", "0", "--no-progress",
         "--no-zenoh"],  # Zenoh's default port stays free for the README flight (tests run in parallel)
        capture_output=True, text=True, timeout=RUN_TIMEOUT_S, start_new_session=True, cwd=str(ROOT),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    row = json.loads((tmp_path / "results.json").read_text())[0]
    assert row["scenario"] == "sitl-toy-mission" and row["planner"] == "localization-aware"
    assert row["arrived_by"] == "mission complete"
    assert row["mission"]["items"] == 5 and row["mission"]["items_reached"] == [0, 1, 2, 3, 4]
    assert row["mission"]["complete"] == 1.0 and row["mission"]["all_items_reached"] == 1.0
    assert row["reached_goal"] == 1.0  # the truth came within 3 m of the last waypoint
    # The mission ends at the surface, where the GPS fix takes over within a few frames: the final
    # error is the estimate's just before or just after that reset, whichever frame ends the run.
    assert row["final_error_m"] < 5.0 and row["max_error_m"] < 5.0
    assert (tmp_path / "run_sitl-toy-mission.png").stat().st_size > 10_000
    assert "5/5 items reached" in proc.stdout and "COMPLETE" in proc.stdout


def test_lauv_sitl_mission_arguments(tmp_path):
    def run(*args):
        return subprocess.run([sys.executable, "-m", "sitl", "--out", str(tmp_path), *args], capture_output=True,
                              text=True, timeout=60, start_new_session=True, cwd=str(ROOT))

    missing = run("--mission", str(tmp_path / "nope.plan"))
    assert missing.returncode == 2 and "no such file" in missing.stderr
    both = run("--mission", str(ROOT / "examples" / "toy-mission.plan"), "--goal-east", "40", "--goal-north", "20")
    assert both.returncode == 2 and "not both" in both.stderr


# --- goals that are and are not reached (short toy flights; --no-zenoh: no shared port) -------------
def _sitl(tmp_path: Path, *args: str, timeout_s: float = RUN_TIMEOUT_S) -> subprocess.CompletedProcess:
    # TMPDIR here: the flight's temporary lauv-sitl-* folder is made (and must be removed) in tmp_path.
    env = dict(os.environ, TMPDIR=str(tmp_path))
    return subprocess.run(
        [sys.executable, "-m", "sitl", "--out", str(tmp_path / "out"), "--no-progress", "--no-figures", "--no-zenoh",
         *args],
        capture_output=True, text=True, timeout=timeout_s, start_new_session=True, cwd=str(ROOT), env=env,
    )


def _leftovers(tmp_path: Path) -> list[Path]:
    return sorted(tmp_path.glob("lauv-sitl-*"))


def test_a_near_goal_reports_consistency_and_the_crlb(tmp_path):
    proc = _sitl(tmp_path, "--goal-east", "30", "--goal-north", "15", "--seed", "1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    row = json.loads((tmp_path / "out" / "results.json").read_text())[0]
    assert row["reached_goal"] == 1.0 and row["grounded"] == 0.0
    assert math.isfinite(row["consistency"]) and 0.0 <= row["consistency"] <= 1.0
    assert math.isfinite(row["crlb_rmse_m"]) and 0.0 < row["crlb_rmse_m"] < 5.0
    settings = row["settings"]
    assert settings["profile"] == "toy" and settings["dt_s"] == 0.02 and settings["cruise_speed_m_s"] == 1.5
    assert settings["goal_radius_m"] == 3.0 and settings["n_particles"] == 200
    assert "consistency" in proc.stdout and "CRLB" in proc.stdout
    assert _leftovers(tmp_path) == [] and "logs in" not in proc.stderr


def test_an_unreachable_goal_exits_3_with_one_line_why(tmp_path):
    proc = _sitl(tmp_path, "--goal-east", "75", "--goal-north", "45", "--time-limit", "5")
    assert proc.returncode == 3, proc.stderr[-3000:]
    [reason] = [line for line in proc.stderr.splitlines() if line.startswith("lauv-sitl:")]
    assert reason.startswith("lauv-sitl: goal not reached: the truth came within ") and "5 s time limit" in reason
    row = json.loads((tmp_path / "out" / "results.json").read_text())[0]  # the report is still written
    assert row["reached_goal"] == 0.0 and row["arrived_by"] == "time limit"
    assert _leftovers(tmp_path) == []


def test_a_refused_goal_exits_3_with_the_autopilot_s_whole_reason(tmp_path):
    """The bump top at (25, 33) is 24 m deep: too shallow at 25 m. The refusal is longer than one
    50-character STATUSTEXT chunk and must arrive whole."""
    proc = _sitl(tmp_path, "--goal-east", "25", "--goal-north", "33", "--depth", "25")
    assert proc.returncode == 3, proc.stderr[-3000:]
    [reason] = [line for line in proc.stderr.splitlines() if line.startswith("lauv-sitl:")]
    assert reason.startswith("lauv-sitl: goal (25.0, 33.0) refused by the autopilot: Goal refused: ")
    assert reason.endswith("(vehicle depth 25.0 m + clearance 2.0 m)") and len(reason.split(": ", 2)[2]) > 100
    # A failed flight's temporary folder goes too (only --keep-logs keeps logs, and then says where).
    assert _leftovers(tmp_path) == [] and "logs in" not in proc.stderr
