"""Bounded reading and parsing (mission.bounded_json), mission files under hostile input, and what
the autopilot does with a state file it cannot use (autopilot.service.state_files)."""

from __future__ import annotations

import json
import os
import random
import threading
from pathlib import Path

import pytest

from autopilot.service.state_files import move_aside, remove_stale_temporaries, utc_stamp
from mission.bounded_json import InputLimitError, json_nesting_depth, loads_bounded, read_file_bounded
from mission.mission_files import MissionFileError, parse_mission_text, read_mission_file

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = [ROOT / "examples" / "toy-mission.plan", ROOT / "examples" / "toy-mission.waypoints"]


# --- mission.bounded_json --------------------------------------------------------------------------
@pytest.mark.parametrize("value", [0, "x", [], {}, [[[]]], {"a": [{"b": [1, {"c": None}]}]}, ["[[[", "]]", "{\"{"]])
def test_depth_of_valid_json_is_exact(value):
    def depth(v):
        if isinstance(v, list):
            return 1 + max((depth(x) for x in v), default=0)
        if isinstance(v, dict):
            return 1 + max((depth(x) for x in v.values()), default=0)
        return 0

    text = json.dumps(value)
    assert json_nesting_depth(text) == depth(value)
    assert json_nesting_depth(json.dumps(value, indent=3, ensure_ascii=False)) == depth(value)


def test_depth_ignores_brackets_in_strings_and_escapes():
    assert json_nesting_depth(r'{"a": "[[[\"[[{{", "b\\": [[1]]}') == 3
    assert json_nesting_depth('"é[ü{"') == 0 and json_nesting_depth('["é", ["ü"]]') == 2
    assert json_nesting_depth("]]]][[") == 0  # the parser stops at the first "]"


def test_depth_never_undercounts_what_the_parser_reaches():
    """Random bracket soup: loads_bounded never lets the parser recurse past the limit."""
    rng = random.Random(3)
    for _ in range(3000):
        text = "".join(rng.choice('[]{}",:\\1a ') for _ in range(rng.randint(0, 60)))
        try:
            loads_bounded(text, max_depth=4)
        except ValueError:
            pass  # JSONDecodeError or InputLimitError: never RecursionError or anything else


@pytest.mark.parametrize("text", ["[" * 100_000, '{"a":' * 100_000, "[" * 65 + "]" * 65])
def test_deep_nesting_is_refused_before_parsing(text):
    with pytest.raises(InputLimitError, match="nested"):
        loads_bounded(text)


def test_loads_bounded_accepts_the_limit_and_scans_large_input_quickly():
    assert loads_bounded("[" * 64 + "]" * 64) is not None
    big = "[" + ",".join(['{"a": [1, 2, "x]"]}'] * 200_000) + "]"  # 4 MB
    assert len(loads_bounded(big)) == 200_000


def test_read_file_bounded(tmp_path):
    path = tmp_path / "f"
    path.write_bytes(b"x" * 100)
    assert read_file_bounded(path, max_bytes=100) == b"x" * 100
    with pytest.raises(InputLimitError, match="101 bytes, larger than the 100"):
        path.write_bytes(b"x" * 101)
        read_file_bounded(path, max_bytes=100)
    with pytest.raises(InputLimitError, match="not a regular file"):
        read_file_bounded(tmp_path, max_bytes=100)
    with pytest.raises(FileNotFoundError):
        read_file_bounded(tmp_path / "missing", max_bytes=100)


def test_read_file_bounded_refuses_a_fifo_without_blocking(tmp_path):
    fifo = tmp_path / "params.json"
    os.mkfifo(fifo)
    result: list[BaseException] = []
    reader = threading.Thread(target=lambda: _capture(result, read_file_bounded, fifo, max_bytes=100), daemon=True)
    reader.start()
    reader.join(5.0)
    assert not reader.is_alive(), "blocked on a FIFO"
    assert isinstance(result[0], InputLimitError)


def _capture(out, fn, *args, **kwargs):
    try:
        fn(*args, **kwargs)
    except BaseException as exc:  # noqa: BLE001 - handed to the test
        out.append(exc)


# --- mission files under hostile input -------------------------------------------------------------
@pytest.mark.parametrize("text, fragment", [
    ('{"fileType": "Plan", "mission": ' + "[" * 100_000, "nested 100001 levels deep"),
    ('{"fileType": "Plan", "version": 1' + "0" * 5000 + "}", "not valid JSON"),
    ('{"fileType": "Plan", "mission": {"items": [{"type": "SimpleItem", "command": 1' + "0" * 400 + "}]}}",
     "outside 0..65535"),
    ('{"fileType": "Plan", "mission": {"items": [{"type": "SimpleItem", "command": 16, "frame": 3, '
     '"params": [0, 0, 0, 0, 1' + "0" * 400 + ", 0, 0]}]}}", "does not fit a float32"),
    ('{"fileType": ' + json.dumps("x" * 100_000) + "}", 'got "xxxxxxxx'),
])
def test_plan_files_never_raise_anything_but_mission_file_error(text, fragment):
    with pytest.raises(MissionFileError) as info:
        parse_mission_text(text, source="m.plan")
    assert fragment in str(info.value) and len(str(info.value)) < 300


def test_mutated_mission_files_only_raise_mission_file_error():
    rng = random.Random(11)
    pieces = list('[]{}",:0123456789.eE-+\\\t\n') + ["1e999", "9" * 400, "null", "true", "NaN", "[[[[", "{}"]
    for example in EXAMPLES:
        base = example.read_text()
        for _ in range(1500):
            text = base[: rng.randrange(len(base) + 1)]
            if rng.random() < 0.7:
                text = base
                for _ in range(rng.randint(1, 4)):
                    i = rng.randrange(len(text) + 1)
                    text = text[:i] + rng.choice(pieces) + text[i + rng.randint(0, 8):]
            try:
                parse_mission_text(text, source=example.name)
            except MissionFileError:
                pass


def test_read_mission_file_bounds(tmp_path):
    path = tmp_path / "m.plan"
    path.write_bytes(EXAMPLES[0].read_bytes())
    assert len(read_mission_file(path).plan) == 5
    with pytest.raises(MissionFileError, match="larger than the 100 bytes accepted"):
        read_mission_file(path, max_bytes=100)
    with pytest.raises(MissionFileError, match="not a regular file"):
        read_mission_file(tmp_path)


# --- autopilot.service.state_files ------------------------------------------------------------------
def test_move_aside_never_replaces_a_file(tmp_path):
    t = 1_700_000_000.0
    assert utc_stamp(t) == "20231114T221320Z"
    path = tmp_path / "params.json"
    names = []
    for n in range(3):
        path.write_text(f"version {n}")
        names.append(move_aside(path, unix_s=t).name)
        assert not path.exists()
    assert names == ["params.json.corrupt-20231114T221320Z", "params.json.corrupt-20231114T221320Z-2",
                     "params.json.corrupt-20231114T221320Z-3"]
    assert [(tmp_path / n).read_text() for n in names] == ["version 0", "version 1", "version 2"]


def test_move_aside_a_directory_and_a_missing_file(tmp_path):
    path = tmp_path / "mission.plan"
    path.mkdir()
    (path / "inside").write_text("x")
    moved = move_aside(path, unix_s=0.0)
    assert moved.name == "mission.plan.corrupt-19700101T000000Z" and (moved / "inside").read_text() == "x"
    with pytest.raises(FileNotFoundError):
        move_aside(path, unix_s=0.0)


def test_remove_stale_temporaries(tmp_path):
    for name in ("params.json.abc.tmp", "params.json.def.tmp", "params.json", "params.json.corrupt-x", "other.tmp"):
        (tmp_path / name).write_text("x")
    (tmp_path / "params.json.dir.tmp").mkdir()
    removed = remove_stale_temporaries(tmp_path, "params.json.*.tmp")
    assert [p.name for p in removed] == ["params.json.abc.tmp", "params.json.def.tmp"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "other.tmp", "params.json", "params.json.corrupt-x", "params.json.dir.tmp"]
    assert remove_stale_temporaries(tmp_path / "missing", "*.tmp") == []


# --- the service, in process: a mission.plan that cannot even be moved ------------------------------
def test_an_unmovable_mission_file_is_not_overwritten_by_an_upload(tmp_path, monkeypatch):
    """The path no SITL test can reach as root: the rename fails, so uploads are not saved."""
    import errno

    from autopilot.service import service as service_module
    from autopilot.service.config import ServiceConfig
    from autopilot.service.links import parse_link_url
    from mission.maps import load_map
    from mission.mission_items import MissionPlan
    from mission.mission_protocol import PlanAccepted
    from pymavlink.dialects.v20 import common as mavlink

    def refuse(path, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(service_module, "move_aside", refuse)
    (tmp_path / "mission.plan").write_bytes(b"[" * 10_000)
    (tmp_path / "params.json").write_bytes(b'{"format": 1, "params": {"PLN_ALPHA": 1.0, "NAV_DEPTH": 12}}')
    config = ServiceConfig(sim=parse_link_url("udp://127.0.0.1:9", schemes=("udp",)), gcs=(), state_dir=tmp_path,
                           tlog_path=tmp_path / "run.tlog", seed=1)
    service = service_module.AutopilotService(config, load_map("toy"), on_ready=lambda line: None)
    try:
        notices = service._notices
        assert (mavlink.MAV_SEVERITY_WARNING, service.params.refused_stored[0].text()) in notices
        assert service.params["NAV_DEPTH"] == 12.0 and service.params["PLN_ALPHA"] == pytest.approx(0.3)
        (severity, text), = [n for n in notices if "mission.plan" in n[1]]
        assert severity == mavlink.MAV_SEVERITY_CRITICAL and "not movable" in text and "uploads NOT saved" in text
        texts = []
        service._text = lambda severity, text: texts.append((severity, text))
        service._persist_plan(PlanAccepted(plan=MissionPlan(items=()), previous=MissionPlan(items=()),
                                           source_system=255, source_component=190, peer=None))
        assert texts and "Mission accepted but NOT saved" in texts[0][1]
        assert (tmp_path / "mission.plan").read_bytes() == b"[" * 10_000
    finally:
        service.close()
