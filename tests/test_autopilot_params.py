"""The parameter table and protocol in memory (sans-I/O): validation, echo, persistence."""

from __future__ import annotations

import json
import math

import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.service import tuning
from autopilot.service.params import ParamKind, ParamProtocol, ParamSpec, ParamStore, ParamTable
from mission.maps import load_map


@pytest.fixture(scope="module")
def toy():
    return load_map("toy")


def make_table(toy, stored=None, overrides=None) -> ParamTable:
    return ParamTable(tuning.param_specs(toy), validate=tuning.validate, stored=stored, overrides=overrides)


def test_defaults_build_the_components(toy):
    table = make_table(toy)
    values = table.values()
    config = tuning.autopilot_config(values)
    assert config.filter.n_particles == 200 and config.filter.resample_period == 130
    assert config.filter.estimate_imu_bias
    assert config.vehicle_depth_m == 20.0
    # The toy flight profile's guidance (mission.flight_profile), as lauv-reproduce flies it.
    assert config.guidance.lookahead_m == 5.0 and config.guidance.acceptance_radius_m == 1.0
    assert config.guidance.cruise_speed_m_s == 1.5
    planner = tuning.planner_params(values)
    assert planner.alpha == pytest.approx(0.3) and planner.lambda_goal == 100.0 and planner.gamma == 1.0
    assert all(len(s.name) <= 16 for s in table.specs)
    salish = make_table(load_map("salish-sea"))
    assert salish["GUID_LOOKAHEAD"] == 400.0 and salish["GUID_ACC_RAD"] == 300.0


def test_set_validates_and_echoes(toy):
    table = make_table(toy)
    changes = []
    table.add_listener(lambda name, value: changes.append((name, value)))
    version = table.version
    ok = table.set("PLN_ALPHA", 0.4)
    assert ok.accepted and ok.value == pytest.approx(0.4) and ok.value == table["PLN_ALPHA"]
    assert ok.message and "next goal" in ok.message  # when it takes effect
    assert table.version == version + 1 and changes == [("PLN_ALPHA", ok.value)]
    for name, value, fragment in (
        ("GUID_SPEED", math.nan, "finite"),
        ("GUID_SPEED", math.inf, "finite"),
        ("GUID_SPEED", 3.0, "out of range"),
        ("GUID_SPEED", 0.0, "cruise_speed_m_s"),  # GuidanceParams' own validation
        ("PLN_ALPHA", 1.0, "alpha"),  # PlannerParams' own validation
        ("PF_PARTICLES", 10.5, "integer"),
        ("SYSID_THISMAV", 2, "read-only"),
        ("NO_SUCH_PARAM", 1.0, "no parameter"),
    ):
        before = table.values()
        out = table.set(name, value)
        assert not out.accepted, name
        assert fragment in out.message, (name, out.message)
        assert table.values() == before
    assert len(changes) == 1


def test_overrides_and_stored_values(toy):
    table = make_table(toy, stored={"GUID_SPEED": 1.2, "BOGUS": 3.0, "PLN_GAMMA": 7.0}, overrides={"PF_PARTICLES": 300})
    assert table["GUID_SPEED"] == pytest.approx(1.2)
    assert table["PLN_GAMMA"] == 1.0  # an invalid stored value falls back to the default
    assert table["PF_PARTICLES"] == 300
    assert table.stored == {"GUID_SPEED": pytest.approx(1.2)}  # command-line values are not persisted
    with pytest.raises(ValueError):
        make_table(toy, overrides={"NAV_DEPTH": -1.0})


def test_store_is_atomic_and_tolerant(tmp_path):
    store = ParamStore(tmp_path / "state" / "params.json")
    assert store.load() == {}
    store.save({"B": 2.0, "A": 1.0})
    assert store.load() == {"A": 1.0, "B": 2.0}
    assert [p.name for p in (tmp_path / "state").iterdir()] == ["params.json"]
    assert json.loads(store.path.read_text())["format"] == 1
    store.path.write_text("{not json")
    assert store.load() == {}


def test_protocol_list_read_set(toy, tmp_path):
    store = ParamStore(tmp_path / "params.json")
    table = make_table(toy)
    proto = ParamProtocol(table, store)
    listing = proto.handle(mavlink.MAVLink_param_request_list_message(1, 1)).to_sender
    assert [m.param_index for m in listing] == list(range(table.count))
    assert {m.param_count for m in listing} == {table.count}
    by_name = {m.param_id: m for m in listing}
    assert by_name["PF_PARTICLES"].param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert by_name["NAV_DEPTH"].param_type == mavlink.MAV_PARAM_TYPE_REAL32
    read = proto.handle(mavlink.MAVLink_param_request_read_message(1, 1, b"NAV_DEPTH", -1)).to_sender
    assert read[0].param_id == "NAV_DEPTH" and read[0].param_value == 20.0
    index = by_name["GUID_SPEED"].param_index
    read = proto.handle(mavlink.MAVLink_param_request_read_message(1, 1, b"", index)).to_sender
    assert read[0].param_id == "GUID_SPEED"
    assert proto.handle(mavlink.MAVLink_param_request_read_message(1, 1, b"NOPE", -1)).to_sender == []
    # Accepted: broadcast with the new value, persisted.
    out = proto.handle(mavlink.MAVLink_param_set_message(1, 1, b"NAV_DEPTH", 15.0, mavlink.MAV_PARAM_TYPE_REAL32))
    assert out.broadcast[0].param_value == 15.0 and out.broadcast[0].param_index == by_name["NAV_DEPTH"].param_index
    assert store.load() == {"NAV_DEPTH": 15.0}
    # Refused: the old value, and a warning naming the problem.
    out = proto.handle(mavlink.MAVLink_param_set_message(1, 1, b"NAV_DEPTH", math.nan, mavlink.MAV_PARAM_TYPE_REAL32))
    assert out.broadcast[0].param_value == 15.0
    assert out.texts and out.texts[0][0] == mavlink.MAV_SEVERITY_WARNING and "NAV_DEPTH" in out.texts[0][1]
    assert store.load() == {"NAV_DEPTH": 15.0}


def test_spec_rejects_bad_definitions():
    with pytest.raises(ValueError):
        ParamSpec(name="lower_case", kind=ParamKind.REAL32, default=0, min_value=0, max_value=1)
    with pytest.raises(ValueError):
        ParamSpec(name="WAY_TOO_LONG_NAME_X", kind=ParamKind.REAL32, default=0, min_value=0, max_value=1)
    with pytest.raises(ValueError):
        ParamSpec(name="OUT", kind=ParamKind.REAL32, default=2, min_value=0, max_value=1)
