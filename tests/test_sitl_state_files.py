"""State files on the real processes: a damaged params.json or mission.plan is never silently lost.

lauv-sim (one per module; it starts over whenever a new autopilot's frame counter does) and a
fresh lauv-autopilot per case on its own state directory, prepared before the start, then a
pymavlink ground station on its OS-chosen udpin port. Each case failed before the fix: the
damaged file was silently replaced by defaults (and overwritten by the next PARAM_SET), deeply
nested JSON stopped the start with a RecursionError traceback, a stored value a component
refused stopped it with exit status 2, params.json temporaries stayed, and PARAM_SET took any
``param_type`` (type 99; an INT32 bit pattern set NAV_DEPTH to 2.9e-44).
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from mission.mission_files import read_mission_file
from sitl.gcs_client import GcsClient
from sitl.processes import ChildProcess, start_autopilot, start_sim

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE_PLAN = ROOT / "examples" / "toy-mission.plan"
CRITICAL, WARNING = mavlink.MAV_SEVERITY_CRITICAL, mavlink.MAV_SEVERITY_WARNING


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    child, ready = start_sim(["--seed", "4"], log_path=tmp_path_factory.mktemp("sim") / "sim.log", ready_timeout_s=60)
    yield ready
    child.stop()


@pytest.fixture
def autopilot(sim, tmp_path):
    """start(state_dir) -> (process, udpin port); every process started is stopped at teardown."""
    started: list[ChildProcess] = []

    def start(state: Path, *extra: str) -> tuple[ChildProcess, int]:
        n = len(started)
        ap, ready = start_autopilot(
            ["--sim", sim.url, "--gcs", "udpin://127.0.0.1:0", "--state-dir", str(state), "--seed", "4",
             "--tlog", str(tmp_path / f"autopilot-{n}.tlog"), *extra],
            log_path=tmp_path / f"autopilot-{n}.log", ready_timeout_s=60)
        started.append(ap)
        return ap, ready.udpin_port()

    yield start
    for ap in started:
        ap.stop()
    for log in tmp_path.glob("autopilot-*.log"):
        assert "Traceback" not in log.read_text(errors="replace"), log


def _state(tmp_path: Path, **files: bytes) -> Path:
    state = tmp_path / "state"
    state.mkdir(exist_ok=True)
    for name, content in files.items():
        (state / name.replace("_", ".")).write_bytes(content)
    return state


def _wait_text(gcs: GcsClient, fragment: str, severity: int, timeout_s: float = 5.0) -> str:
    text = gcs.wait_text(fragment, timeout_s)
    assert (severity, text) in gcs.texts, (severity, gcs.texts)
    return text


def _saved_params() -> bytes:
    return json.dumps({"format": 1, "params": {"GUID_SPEED": 1.25, "NAV_DEPTH": 15.0}}, indent=2).encode() + b"\n"


CORRUPT_PARAMS = {
    "garbage": (bytes(range(256)) * 4, "not UTF-8"),
    "truncated": (_saved_params()[:37], "not valid JSON"),
    "nested": (b"[" * 100_000, "nested 100000 levels deep"),
    "not_an_object": (b"[1, 2, 3]\n", "not a JSON object"),
    "wrong_type": (b'{"format": 1, "params": {"NAV_DEPTH": "15"}}\n', 'NAV_DEPTH is "15", not a number'),
    "huge": (b'{"format": 1, "params": {}, "pad": "' + b"x" * (2 << 20) + b'"}', "larger than the 1048576"),
}


@pytest.mark.parametrize("case", sorted(CORRUPT_PARAMS))
def test_a_corrupt_params_json_is_moved_aside_and_announced(autopilot, tmp_path, case):
    content, problem = CORRUPT_PARAMS[case]
    state = _state(tmp_path, params_json=content)
    ap, port = autopilot(state)
    moved = sorted(state.glob("params.json.corrupt-*"))
    assert len(moved) == 1 and moved[0].read_bytes() == content  # kept whole, under a new name
    assert not (state / "params.json").exists()
    with GcsClient(port) as gcs:
        gcs.wait_heartbeat(5.0)
        text = _wait_text(gcs, "params.json corrupt", CRITICAL)
        assert problem in text and f"moved to {moved[0].name}" in text and "defaults" in text
        assert gcs.param_read("NAV_DEPTH").param_value == 20.0  # the default
        # The next set writes a fresh file; the moved one is left alone.
        assert gcs.param_set("NAV_DEPTH", 12.0).param_value == 12.0
    assert json.loads((state / "params.json").read_text())["params"] == {"NAV_DEPTH": 12.0}
    assert moved[0].read_bytes() == content and sorted(state.glob("params.json.corrupt-*")) == moved
    assert "moved to" in ap.stderr_tail() and " ERROR " in ap.stderr_tail()
    assert ap.running


def test_a_ground_station_connecting_late_is_told_too(autopilot, tmp_path):
    state = _state(tmp_path, params_json=b"{\"format\": 1, \"params\": {\"NAV_DE")
    ap, port = autopilot(state)
    with GcsClient(port) as first:
        first.wait_heartbeat(5.0)
        _wait_text(first, "params.json corrupt", CRITICAL)
        first.poll(1.5)
        assert sum("params.json corrupt" in t for _, t in first.texts) == 1  # once per station, not repeated
        with GcsClient(port) as late:  # another operator, seconds later
            late.wait_heartbeat(5.0)
            _wait_text(late, "params.json corrupt", CRITICAL)
        first.poll(0.5)
        assert sum("params.json corrupt" in t for _, t in first.texts) == 1


def test_a_second_corrupt_file_gets_its_own_name(autopilot, tmp_path):
    """Corrupt again after a restart (or within the same second): a new name, never a replaced file."""
    state = _state(tmp_path, params_json=b"first")
    ap, _ = autopilot(state)
    ap.stop()
    (state / "params.json").write_bytes(b"second")
    autopilot(state)
    moved = sorted(state.glob("params.json.corrupt-*"))
    assert sorted(p.read_bytes() for p in moved) == [b"first", b"second"]


@pytest.mark.parametrize("case", ["nested", "truncated", "garbage"])
def test_a_corrupt_mission_plan_is_moved_aside_and_announced(autopilot, tmp_path, case):
    plan_text = EXAMPLE_PLAN.read_bytes()
    content = {"nested": b'{"fileType": "Plan", "mission": ' + b"[" * 100_000,
               "truncated": plan_text[: len(plan_text) // 2],
               "garbage": b"\x00\x01PK\x03\x04" * 100}[case]
    state = _state(tmp_path, mission_plan=content)
    ap, port = autopilot(state)
    moved = sorted(state.glob("mission.plan.corrupt-*"))
    assert len(moved) == 1 and moved[0].read_bytes() == content
    with GcsClient(port) as gcs:
        gcs.wait_heartbeat(5.0)
        text = _wait_text(gcs, "mission.plan corrupt", CRITICAL)
        assert f"moved to {moved[0].name}" in text and "no mission loaded" in text
        assert len(gcs.download_mission().plan) == 0
        # An upload saves a fresh mission.plan; the moved file stays.
        plan = read_mission_file(EXAMPLE_PLAN).plan
        assert gcs.upload_mission(plan).ok
    assert read_mission_file(state / "mission.plan").plan == plan
    assert moved[0].read_bytes() == content
    assert ap.running


def test_stored_values_a_component_refuses_fall_back_to_their_defaults(autopilot, tmp_path):
    """PLN_ALPHA = 1 is inside its table range but PlannerParams refuses it: the start used to
    stop (exit status 2); PF_PARTICLES 5 is out of range; GUID_SPEED 1.25 is fine."""
    stored = {"format": 1, "params": {"PLN_ALPHA": 1.0, "PF_PARTICLES": 5, "GUID_SPEED": 1.25}}
    state = _state(tmp_path, params_json=json.dumps(stored).encode())
    ap, port = autopilot(state)
    with GcsClient(port) as gcs:
        gcs.wait_heartbeat(5.0)
        alpha = _wait_text(gcs, "Stored PLN_ALPHA=1 refused", WARNING)
        assert "alpha" in alpha and alpha.endswith("using 0.3")
        particles = _wait_text(gcs, "Stored PF_PARTICLES=5 refused", WARNING)
        assert "out of range" in particles and particles.endswith("using 200")
        assert gcs.param_read("PLN_ALPHA").param_value == pytest.approx(0.3)
        assert gcs.param_read("PF_PARTICLES").param_value == 200
        assert gcs.param_read("GUID_SPEED").param_value == 1.25  # the rest of the file applies
        assert not any("corrupt" in t for _, t in gcs.texts)
    assert json.loads((state / "params.json").read_text()) == stored  # not moved: it is not corrupt


def test_stale_temporaries_are_removed_at_start(autopilot, tmp_path):
    state = _state(tmp_path, params_json=_saved_params())
    (state / "params.json.x7k2p9.tmp").write_text('{"format": 1, "par')  # a save cut short by a crash
    (state / ".mission.plan.q1w2e3.tmp").write_text('{"fileType": "Pl')
    (state / "notes.tmp").write_text("not ours")
    ap, port = autopilot(state)
    assert not (state / "params.json.x7k2p9.tmp").exists()
    assert not (state / ".mission.plan.q1w2e3.tmp").exists()
    assert (state / "notes.tmp").exists()
    log = ap.stderr_tail(20000)
    assert "removed" in log and "params.json.x7k2p9.tmp" in log and ".mission.plan.q1w2e3.tmp" in log
    with GcsClient(port) as gcs:
        assert gcs.param_read("NAV_DEPTH").param_value == 15.0  # the real file was read


def _int32_bits_as_float(n: int) -> float:
    return struct.unpack("<f", struct.pack("<i", n))[0]


def test_param_set_checks_param_type(autopilot, tmp_path):
    ap, port = autopilot(_state(tmp_path))
    with GcsClient(port) as gcs:
        gcs.wait_heartbeat(5.0)
        for value, ptype, fragment in (
            (15.0, 99, "param_type 99 is not a MAV_PARAM_TYPE"),
            (_int32_bits_as_float(21), mavlink.MAV_PARAM_TYPE_INT32, "bytewise"),
            (12.5, mavlink.MAV_PARAM_TYPE_INT16, "12.5 is not an integer"),
            (-3.0, mavlink.MAV_PARAM_TYPE_UINT8, "-3 is outside 0..255"),
        ):
            n = len(gcs.texts)
            echo = gcs.param_set("NAV_DEPTH", value, ptype)
            assert echo.param_value == 20.0 and echo.param_type == mavlink.MAV_PARAM_TYPE_REAL32  # the current value
            text = gcs.wait_text(lambda t: t.startswith("NAV_DEPTH: refused, param_type"), 3.0, since=n)
            assert fragment in text
        # C-cast, whatever type carries the number (pymavlink sends REAL32 for an INT32 parameter).
        assert gcs.param_set("NAV_DEPTH", 15.0, mavlink.MAV_PARAM_TYPE_INT32).param_value == 15.0
        assert gcs.param_set("FS_GCS_ENABLE", 1.0, mavlink.MAV_PARAM_TYPE_REAL32).param_value == 1.0
    stored = json.loads((tmp_path / "state" / "params.json").read_text())["params"]
    assert stored == {"FS_GCS_ENABLE": 1.0, "NAV_DEPTH": 15.0}
