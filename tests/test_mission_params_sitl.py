"""``lauv-mission param`` against the real processes: lauv-sim + lauv-autopilot over loopback UDP
(test_mission_sitl's Vehicle and lauv_mission helper), with .parm files that MAVProxy's reader
(pymavlink mavparm) reads the same way."""

from __future__ import annotations

import contextlib
import io
import re
import socket
import struct

import pytest
from pymavlink import mavparm
from test_mission_sitl import lauv_mission, vehicles  # noqa: F401 (fixture)

from autopilot.service.tuning import param_specs
from mission.maps import load_map
from mission.param_files import read_param_file

N_PARAMS = len(param_specs(load_map("toy")))  # autopilot/service/tuning.py's table, as the vehicle serves it


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def run(port: int, *args):
    r = lauv_mission(port, "param", *args)
    assert "Traceback" not in r.stderr, r.stderr
    return r


def get(port: int, name: str) -> str:
    r = run(port, "get", name)
    assert r.returncode == 0, r.stderr
    got_name, value = r.stdout.split()
    assert got_name == name
    return value


def test_save_edit_load_get_and_the_values_survive_a_restart(vehicles, tmp_path):
    v = vehicles()
    listed = run(v.port, "list")
    assert listed.returncode == 0, listed.stderr
    names = [line.split()[0] for line in listed.stdout.splitlines()]
    assert len(names) == N_PARAMS and names[:2] == ["SYSID_THISMAV", "NAV_DEPTH"]  # the vehicle's index order

    saved = tmp_path / "vehicle.parm"
    r = run(v.port, "save", saved)
    assert r.returncode == 0 and f"saved {N_PARAMS} parameters from system 1" in r.stdout, r.stderr
    ours = {e.name: e.value for e in read_param_file(saved).entries}
    parm = mavparm.MAVParmDict()
    with contextlib.redirect_stdout(io.StringIO()):
        assert parm.load(str(saved), use_excludes=False)
    assert dict(parm) == ours  # MAVProxy's reader reads the same file identically
    listed_values = {line.split()[0]: f32(float(line.split()[1])) for line in listed.stdout.splitlines()}
    assert {k: f32(x) for k, x in ours.items()} == listed_values  # list and save print the same values
    assert re.search(r"^PF_PARTICLES +200$", saved.read_text(), re.M)  # an INT32 without a decimal point

    # Loading the file as saved changes nothing, also in Mission Planner's NAME,VALUE form.
    mp = tmp_path / "vehicle.param"
    mp.write_text("".join(f"{line.split()[0]},{line.split()[1]}\n" for line in saved.read_text().splitlines()
                          if not line.startswith("#")))
    r = run(v.port, "load", mp)
    assert r.returncode == 0 and f"0 set, {N_PARAMS} unchanged, 0 refused, 0 unknown" in r.stdout, r.stderr

    edited = tmp_path / "edited.parm"
    text = re.sub(r"^NAV_DEPTH +20\.0$", "NAV_DEPTH        33.3", saved.read_text(), flags=re.M)
    text = re.sub(r"^PF_PARTICLES +200$", "PF_PARTICLES     300  # more particles", text, flags=re.M)
    assert text != saved.read_text()
    edited.write_text(text)
    r = run(v.port, "load", edited)
    assert r.returncode == 0, r.stderr
    assert f"2 set, {N_PARAMS - 2} unchanged, 0 refused, 0 unknown" in r.stdout
    assert re.search(r"edited\.parm:\d+: NAV_DEPTH: 20\.0 -> 33\.3", r.stdout)
    assert get(v.port, "NAV_DEPTH") == "33.3" and get(v.port, "PF_PARTICLES") == "300"

    v.kill_autopilot()  # SIGKILL: the values were persisted at each set, not at shutdown
    v.start_autopilot()
    assert get(v.port, "NAV_DEPTH") == "33.3" and get(v.port, "PF_PARTICLES") == "300"
    after = tmp_path / "after.parm"
    assert run(v.port, "save", after).returncode == 0
    assert {e.name: f32(e.value) for e in read_param_file(after).entries} == \
        {e.name: f32(e.value) for e in read_param_file(edited).entries}


def test_unknown_names_and_refused_values_are_reported_by_line_and_the_rest_applied(vehicles, tmp_path):
    v = vehicles()
    path = tmp_path / "mixed.parm"
    path.write_text("# two good lines, two bad ones\n"
                    "NAV_DEPTH 22\n"
                    "NO_SUCH_PARAM 1\n"
                    "GUID_SPEED 9.5\n"
                    "PLN_ALPHA,0.5\n"
                    "nav_depth 3\n"
                    "PF_PARTICLES 2.5\n")
    r = run(v.port, "load", path)
    assert r.returncode == 3, (r.stdout, r.stderr)
    assert "mixed.parm:3: NO_SUCH_PARAM: unknown: system 1 has no such parameter" in r.stderr
    assert re.search(r"mixed\.parm:4: GUID_SPEED = 9\.5: refused by the vehicle, kept 1\.5: "
                     r"GUID_SPEED: 9\.5 out of range", r.stderr), r.stderr
    assert "mixed.parm:6: nav_depth: unknown" in r.stderr and "did you mean NAV_DEPTH?" in r.stderr
    assert "mixed.parm:7: PF_PARTICLES = 2.5: refused: 2.5 is not an integer (INT32 parameter); not sent" in r.stderr
    assert "2 set, 0 unchanged, 2 refused, 2 unknown" in r.stdout
    assert get(v.port, "NAV_DEPTH") == "22.0" and get(v.port, "PLN_ALPHA") == "0.5"
    assert get(v.port, "GUID_SPEED") == "1.5" and get(v.port, "PF_PARTICLES") == "200"


def test_get_and_set_exit_codes(vehicles):
    v = vehicles()
    r = run(v.port, "set", "nav_depth", "12.5")  # names are upper-cased, as MAVProxy's param set does
    assert r.returncode == 0 and "NAV_DEPTH = 12.5 (was 20.0)" in r.stdout, r.stderr
    r = run(v.port, "set", "NAV_DEPTH", "500")
    assert r.returncode == 3
    assert "vehicle: NAV_DEPTH: 500 out of range [0, 100] m" in r.stderr
    assert "NAV_DEPTH: refused by the vehicle, which kept 12.5" in r.stderr
    r = run(v.port, "set", "SYSID_THISMAV", "7")
    assert r.returncode == 3 and "read-only" in r.stderr
    r = run(v.port, "set", "PF_PARTICLES", "2.5")
    assert r.returncode == 2 and "not an integer" in r.stderr
    r = run(v.port, "set", "PF_PARTICLES", "0x12C")
    assert r.returncode == 0 and "PF_PARTICLES = 300 (was 200)" in r.stdout
    r = run(v.port, "get", "NO_SUCH_PARAM")
    assert r.returncode == 3 and "system 1 has no such parameter" in r.stderr
    r = run(v.port, "set", "NO_SUCH_PARAM", "1")
    assert r.returncode == 3
    assert get(v.port, "NAV_DEPTH") == "12.5"


@pytest.mark.parametrize("args", [
    ("set", "NAV_DEPTH", "abc"), ("set", "NAV_DEPTH", "nan"), ("set", "NAV_DEPTH", "1e39"),
    ("get", "A_NAME_LONGER_THAN_16"), ("set", "NAV_DEPTH"), ("frobnicate",), (),
])
def test_bad_arguments_exit_2_before_any_link(args):
    r = run(free_udp_port(), *args)
    assert r.returncode == 2, (r.stdout, r.stderr)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_malformed_file_exits_2_naming_every_line_and_sends_nothing(tmp_path):
    path = tmp_path / "bad.parm"
    path.write_text("NAV_DEPTH 25\nGUID_SPEED abc\nPLN_ALPHA\nNAV_DEPTH 26\n")
    r = run(free_udp_port(), "load", path)  # nobody listens there: exit 2 comes before any link is opened
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "bad.parm:2: GUID_SPEED: value 'abc' is not a number" in r.stderr
    assert "bad.parm:3: expected NAME VALUE or NAME,VALUE, got 1 fields" in r.stderr
    assert "bad.parm:4: NAV_DEPTH = 26 here but 25 on line 1" in r.stderr
    r = run(free_udp_port(), "load", tmp_path / "missing.parm")
    assert r.returncode == 2 and "cannot read" in r.stderr
