"""Parameter files (mission.param_files): MAVProxy's .parm and Mission Planner's .param, read as
pymavlink's mavparm reader (what MAVProxy's ``param load`` uses) reads them, written so that every
float32 comes back exactly."""

from __future__ import annotations

import contextlib
import io
import math
import os
import struct

import numpy as np
import pytest
from pymavlink import mavparm
from pymavlink.dialects.v20 import common as mavlink

from mission.param_files import (
    ParamFileError,
    ParamValue,
    format_param_value,
    parse_param_text,
    read_param_file,
    write_param_file,
)

REAL32, INT32 = mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT32


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def mavproxy_read(path) -> dict[str, float]:
    """pymavlink's own reader (MAVProxy's ``param load`` / ``preload``), its prints swallowed."""
    parm = mavparm.MAVParmDict()
    with contextlib.redirect_stdout(io.StringIO()):
        assert parm.load(str(path), use_excludes=False)
    return dict(parm)


def as_dict(text: str) -> dict[str, float]:
    return {e.name: e.value for e in parse_param_text(text).entries}


VALID_TEXT = (
    "# MAVProxy param save\n"
    "NAV_DEPTH        25.5\n"
    "PF_PARTICLES\t300\n"
    "GUID_SPEED,1.2\n"  # Mission Planner
    "GUID_ACC_RAD, 1.5   # trailing comment\n"
    "\n"
    "   \n"
    "PLN_ALPHA 3e-1\r\n"  # CRLF
    "PLN_CLEARANCE 0x10\n"  # hexadecimal, as MAVProxy reads it
    "FS_GCS_TIMEOUT -0\r"  # old Mac line end
    "FS_NAV_RESPREAD  +30\n"
    "FS_SIM_TIMEOUT 2.000000"  # MAVProxy's %f, no final newline
)


def test_reads_mavproxy_and_mission_planner_forms(tmp_path):
    ours = as_dict(VALID_TEXT)
    assert ours == {"NAV_DEPTH": 25.5, "PF_PARTICLES": 300, "GUID_SPEED": 1.2, "GUID_ACC_RAD": 1.5, "PLN_ALPHA": 0.3,
                    "PLN_CLEARANCE": 16, "FS_GCS_TIMEOUT": 0.0, "FS_NAV_RESPREAD": 30.0, "FS_SIM_TIMEOUT": 2.0}
    path = tmp_path / "v.parm"
    path.write_bytes(VALID_TEXT.encode())
    assert mavproxy_read(path) == ours  # the same file means the same to MAVProxy
    lines = {e.name: e.line for e in read_param_file(path).entries}
    assert lines["NAV_DEPTH"] == 2 and lines["PLN_ALPHA"] == 8 and lines["FS_SIM_TIMEOUT"] == 12


@pytest.mark.parametrize(("text", "line", "needle"), [
    ("NAV_DEPTH\n", 1, "got 1 fields"),
    ("A 1\nNAV_DEPTH 1 2\n", 2, "got 3 fields"),
    ("NAV_DEPTH,1,2\n", 1, "got 3 fields"),
    ("1\t1\tNAV_DEPTH\t20\t9\n", 1, "QGroundControl .params"),
    ("NAV_DEPTH abc\n", 1, "'abc' is not a number"),
    ("NAV_DEPTH 0xZZ\n", 1, "is not a number"),
    ("NAV_DEPTH nan\n", 1, "not a finite number"),
    ("NAV_DEPTH -inf\n", 1, "not a finite number"),
    ("NAV_DEPTH 1e39\n", 1, "does not fit a float32"),
    ("NAV_DEPTH 1" + "0" * 400 + "\n", 1, "does not fit a float32"),
    ("ABCDEFGHIJKLMNOPQ 1\n", 1, "longer than 16"),
    ("NAVÉ 1\n", 1, "not printable ASCII"),
    ("X 1\n\nNAV_DEPTH 2\nNAV_DEPTH 3\n", 4, "on line 3"),
])
def test_malformed_lines_name_the_line(text, line, needle):
    with pytest.raises(ParamFileError) as info:
        parse_param_text(text, source="f.parm")
    assert info.value.problems[0].line == line
    assert needle in str(info.value) and f"f.parm:{line}:" in str(info.value)


def test_every_problem_is_reported_and_a_repeat_of_the_same_value_is_not_one():
    with pytest.raises(ParamFileError) as info:
        parse_param_text("A x\nB 1\nC\nB 1\nD 1 1\n", source="f")
    assert [p.line for p in info.value.problems] == [1, 3, 5]
    assert as_dict("B 1\nB 1.0\n") == {"B": 1.0}


def test_file_level_problems(tmp_path):
    missing = tmp_path / "nope.parm"
    with pytest.raises(ParamFileError, match="nope.parm: cannot read"):
        read_param_file(missing)
    with pytest.raises(ParamFileError, match="not a regular file"):
        read_param_file(tmp_path)
    bad = tmp_path / "bin.parm"
    bad.write_bytes(b"A 1\nB \xff\xfe\n")
    with pytest.raises(ParamFileError) as info:
        read_param_file(bad)
    assert info.value.problems[0].line == 2 and "not UTF-8" in str(info.value)
    big = tmp_path / "big.parm"
    big.write_bytes(b"A 1\n" * 300)
    with pytest.raises(ParamFileError, match="larger than"):
        read_param_file(big, max_bytes=1000)
    empty = tmp_path / "empty.parm"
    empty.write_text("# nothing\n\n")
    assert read_param_file(empty).entries == ()


@pytest.mark.parametrize(("value", "param_type", "text"), [
    (2.0, REAL32, "2.0"), (f32(0.3), REAL32, "0.3"), (f32(1e-7), REAL32, "1e-07"), (-5.0, REAL32, "-5.0"),
    (0.0, REAL32, "0.0"), (f32(1.6), REAL32, "1.6"), (f32(3.4e38), REAL32, "3.4e+38"),
    (200.0, INT32, "200"), (-3.0, mavlink.MAV_PARAM_TYPE_INT8, "-3"), (1.0, mavlink.MAV_PARAM_TYPE_UINT8, "1"),
])
def test_format_param_value(value, param_type, text):
    assert format_param_value(value, param_type) == text


def test_write_then_read_is_exact_for_every_float32_in_ours_and_mavproxys_reader(tmp_path):
    rng = np.random.default_rng(7)
    reals = np.concatenate([rng.standard_normal(300) * 10.0 ** rng.integers(-12, 12, 300),
                            rng.uniform(0, 2, 300), [0.1, 1 / 3, 1e-30, 3.4e38, 16777217.0]]).astype(np.float32)
    ints = rng.integers(-(2**24), 2**24, 200)
    params = [ParamValue(name=f"R{i}", value=float(v), param_type=REAL32, index=i) for i, v in enumerate(reals)]
    params += [ParamValue(name=f"I{i}", value=float(v), param_type=INT32, index=len(params) + i)
               for i, v in enumerate(ints)]
    path = tmp_path / "all.parm"
    write_param_file(path, params, header="a header\nof two lines")
    text = path.read_text()
    assert text.startswith("# a header\n# of two lines\n") and "\nI0 " in text
    assert all(len(line.split()[0]) <= 16 and line[16] == " " for line in text.splitlines()[2:])
    back = {e.name: e.value for e in read_param_file(path).entries}
    theirs = mavproxy_read(path)
    for p in params:
        assert f32(back[p.name]) == p.value, (p, back[p.name])
        assert f32(theirs[p.name]) == p.value
        if p.param_type == INT32:
            assert "." not in p.text and back[p.name] == p.value
    assert not any(os.path.basename(n).startswith(".all.parm.") for n in os.listdir(tmp_path))  # no temporary left


def test_random_bytes_never_raise_anything_else():
    rng = np.random.default_rng(3)
    alphabet = list("AZ_09 ,\t#\n\r.-+ex") + ["0x", "nan", "\x00", "é", "\x0c"]
    for _ in range(2000):
        text = "".join(rng.choice(alphabet, rng.integers(0, 40)))
        try:
            parsed = parse_param_text(text)
        except ParamFileError as exc:
            assert exc.problems and all(p.line >= 1 for p in exc.problems)
        else:
            assert all(math.isfinite(e.value) for e in parsed.entries)
