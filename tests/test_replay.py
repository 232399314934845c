"""``lauv-replay`` on the tlog of a real SITL flight.

One short ``lauv-sitl`` flight on the toy map (``--particles 150``, so the run's parameters are
not the defaults, and the launcher sets GUID_SPEED, a recorded change), kept with ``--keep-logs``;
then:

- replayed with the run's parameters, every estimate the autopilot sent (LOCAL_POSITION_NED_COV,
  LOCAL_POSITION_NED, GLOBAL_POSITION_INT) is reproduced bit for bit in its recorded
  representation (float32 / degE7; autopilot/replay.py says why that is the criterion): the
  difference is exactly 0 m, so within the 1e-6 m asked for;
- replayed with other PF_* parameters (on the command line or from a file) the estimate differs
  by more than DIFFERENT_MIN_M somewhere along the track;
- bad input is one line on stderr and exit status 2, never a traceback;
- the tlog-only records (header, parameters) read back with pymavlink's mavutil.
"""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from autopilot import replay

ROOT = Path(__file__).resolve().parents[1]
RUN_TIMEOUT_S = 180
SAME_TOLERANCE_M = 1e-6
DIFFERENT_MIN_M = 0.01  # 500 particles and sigma 0.3 m instead of 150 and 0.5 m: ~0.4 m measured


@pytest.fixture(scope="module")
def tlog(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("replay_sitl")
    proc = subprocess.run(
        [sys.executable, "-m", "sitl", "--out", str(out), "--seed", "4", "--particles", "150",
         "--goal-east", "35", "--goal-north", "20", "--keep-logs", "--no-progress", "--no-figures", "--no-zenoh"],
        capture_output=True, text=True, timeout=RUN_TIMEOUT_S, start_new_session=True, cwd=str(ROOT),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    path = out / "logs" / "autopilot.tlog"
    assert path.stat().st_size > 100_000
    return path


def _replay(tlog: Path, out: Path, *args: str) -> tuple[subprocess.CompletedProcess, dict]:
    proc = subprocess.run(
        [sys.executable, "-m", "autopilot.replay", str(tlog), "--out", str(out), *args],
        capture_output=True, text=True, timeout=RUN_TIMEOUT_S, cwd=str(ROOT),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    return proc, json.loads((out / "replay.json").read_text())


def test_same_parameters_reproduce_the_run(tlog, tmp_path):
    proc, s = _replay(tlog, tmp_path, "--figure")
    assert s["overrides"] == {} and s["map"] == "toy" and s["seed"] == 4
    assert s["frames"] > 1500 and s["frame_errors"] == 0 and s["time_mismatches"] == 0
    assert s["param_changes_applied"] >= 1  # GUID_SPEED, set by the launcher before arming
    # Every estimate message the autopilot sent, compared in its own representation.
    for name in ("LOCAL_POSITION_NED_COV", "GLOBAL_POSITION_INT"):
        assert s["estimates"][name]["sent"] > 100
        assert s["estimates"][name]["identical"] == s["estimates"][name]["sent"], name
    assert s["identical"] is True and s["reproduced"] is True
    assert s["track"] == "LOCAL_POSITION_NED_COV" and s["track_samples"] > 100
    assert s["max_difference_m"] == 0.0 <= SAME_TOLERANCE_M and s["rms_difference_m"] == 0.0
    assert s["has_truth"] and s["recorded_rmse_m"] == s["replayed_rmse_m"] < 1.0
    rows = list(csv.DictReader(open(tmp_path / "replay.csv")))
    assert len(rows) == s["track_samples"]
    assert all(float(r["difference_m"]) == 0.0 for r in rows)
    assert all(r["recorded_east_m"] == r["replayed_east_m"] and r["recorded_north_m"] == r["replayed_north_m"]
               for r in rows)
    assert all(math.isfinite(float(r["truth_east_m"])) for r in rows)
    assert (tmp_path / "replay.png").stat().st_size > 10_000
    assert "identical to the run's messages" in proc.stdout and "max difference 0 m" in proc.stdout


def test_other_parameters_differ(tlog, tmp_path):
    _, s = _replay(tlog, tmp_path, "--param", "PF_PARTICLES=500", "--param", "PF_SONAR_SIGMA=0.3")
    assert s["overrides"] == {"PF_PARTICLES": 500.0, "PF_SONAR_SIGMA": 0.3}
    assert s["identical"] is False and s["reproduced"] is False
    assert s["max_difference_m"] > DIFFERENT_MIN_M
    assert s["rms_difference_m"] > 0.0
    assert math.isfinite(s["replayed_rmse_m"]) and s["replayed_rmse_m"] != s["recorded_rmse_m"]


def test_parameter_file(tlog, tmp_path):
    params = tmp_path / "tuning.parm"
    params.write_text("# MAVProxy-style\nPF_PARTICLES 500\nPF_SONAR_SIGMA,0.3\n")
    _, s = _replay(tlog, tmp_path / "out", "--params", str(params))
    assert s["overrides"] == {"PF_PARTICLES": 500.0, "PF_SONAR_SIGMA": 0.3}
    assert s["max_difference_m"] > DIFFERENT_MIN_M


def test_replay_records_read_back_with_mavutil(tlog):
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(tlog))
    header_chunks, params = [], {}
    while (msg := log.recv_match(type=["STATUSTEXT", "PARAM_VALUE"])) is not None:
        if msg.get_srcComponent() != 155:  # MAV_COMP_ID_LOG: the tlog-only records
            continue
        if msg.get_type() == "STATUSTEXT":
            header_chunks.append(msg.text)
        else:
            params.setdefault(msg.param_id, msg.param_value)
    header = json.loads("".join(header_chunks)[len("LAUV-REPLAY "):])
    assert header["seed"] == 4 and header["map"] == "toy" and header["params"] == len(params)
    assert params["PF_PARTICLES"] == 150.0


# --- bad input ------------------------------------------------------------------------------------
def _bad(tmp_path: Path, tlog: Path, case: str) -> list[str]:
    if case == "missing file":
        return [str(tmp_path / "nope.tlog")]
    if case == "not a tlog":
        path = tmp_path / "random.tlog"
        path.write_bytes(os.urandom(4096))
        return [str(path)]
    if case == "truncated tlog":
        path = tmp_path / "cut.tlog"
        path.write_bytes(tlog.read_bytes()[: tlog.stat().st_size // 2 + 7])
        return [str(path)]
    if case == "no replay header":
        return [str(_from_record_after_header(tlog, tmp_path))]
    if case == "bad parameter file":
        path = tmp_path / "bad.parm"
        path.write_text("PF_PARTICLES 500\nPF_SONAR_SIGMA\n")
        return [str(tlog), "--params", str(path)]
    if case == "unknown parameter":
        return [str(tlog), "--param", "PF_NPART=500"]
    if case == "value out of range":
        return [str(tlog), "--param", "PF_PARTICLES=5"]
    if case == "value not an integer":
        return [str(tlog), "--param", "PF_PARTICLES=50.5"]
    if case == "not a map of the run":
        return [str(tlog), "--map", "salish-sea"]
    raise AssertionError(case)


def _from_record_after_header(tlog: Path, tmp_path: Path) -> Path:
    """The tlog without its first records (the header): a log of no replayable run."""
    from autopilot.service.tlog import packet_length

    data = tlog.read_bytes()
    pos = 0
    for _ in range(100):  # well past the header and the parameter records
        pos += 8 + packet_length(data[pos + 8 : pos + 11])
    path = tmp_path / "headless.tlog"
    path.write_bytes(data[pos:])
    return path


BAD_CASES = ["missing file", "not a tlog", "truncated tlog", "no replay header", "bad parameter file", "unknown parameter",
             "value out of range", "value not an integer", "not a map of the run"]


@pytest.mark.parametrize("case", BAD_CASES)
def test_bad_input_is_one_line_and_status_2(tlog, tmp_path, case, capsys, monkeypatch):
    monkeypatch.setenv("LAUV_PF_THREADS", "1")  # main() would set it for the process otherwise
    rc = replay.main([*_bad(tmp_path, tlog, case), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2, (case, err)
    assert len(err) == 1 and err[0].startswith("lauv-replay: error: "), (case, err)
    assert not (tmp_path / "out").exists()


def test_bad_value_syntax_is_argparse_status_2_without_traceback(tlog, tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "autopilot.replay", str(tlog), "--param", "PF_SONAR_SIGMA=abc", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=RUN_TIMEOUT_S, cwd=str(ROOT),
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == (
        "lauv-replay: error: argument --param: PF_SONAR_SIGMA=abc: value 'abc' is not a number")
