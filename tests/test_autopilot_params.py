"""The parameter table and protocol in memory (sans-I/O): validation, echo, persistence."""

from __future__ import annotations

import json
import math
import struct

import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.service import tuning
from autopilot.service.params import (
    ParamKind,
    ParamListTransfer,
    ParamProtocol,
    ParamSpec,
    ParamStore,
    ParamTable,
    StoreUnavailable,
    parse_store,
)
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


def test_stored_values_the_components_refuse_fall_back_one_by_one(toy):
    """A stored value that passes its own range but not the component (PlannerParams refuses
    alpha = 1) used to stop the table from being built, and so the start-up."""
    table = make_table(toy, stored={"PLN_ALPHA": 1.0, "GUID_SPEED": 1.2, "PF_PARTICLES": 5.0, "SYSID_THISMAV": 7.0,
                                    "GONE_PARAM": 2.0})
    assert table["PLN_ALPHA"] == pytest.approx(0.3) and table["PF_PARTICLES"] == 200 and table["SYSID_THISMAV"] == 1
    assert table["GUID_SPEED"] == pytest.approx(1.2)  # the others still apply
    assert table.stored == {"GUID_SPEED": pytest.approx(1.2)}
    refused = {r.name: r for r in table.refused_stored}
    assert set(refused) == {"PLN_ALPHA", "PF_PARTICLES", "SYSID_THISMAV", "GONE_PARAM"}
    text = refused["PLN_ALPHA"].text()
    assert text.startswith("Stored PLN_ALPHA=1 refused: ") and "alpha" in text and text.endswith("using 0.3")
    assert "out of range" in refused["PF_PARTICLES"].text() and "using 200" in refused["PF_PARTICLES"].text()
    assert "read-only" in refused["SYSID_THISMAV"].reason
    assert refused["GONE_PARAM"].text().endswith("no such parameter; ignored")
    # A command-line value wins; a stored value for it that is valid is still kept for later runs.
    table = make_table(toy, stored={"NAV_DEPTH": 12.0}, overrides={"NAV_DEPTH": 30.0})
    assert table["NAV_DEPTH"] == 30.0 and table.stored == {"NAV_DEPTH": 12.0} and table.refused_stored == ()


def test_store_is_atomic(tmp_path):
    store = ParamStore(tmp_path / "state" / "params.json")
    assert store.load().values == {}
    store.save({"B": 2.0, "A": 1.0})
    loaded = store.load()
    assert loaded.values == {"A": 1.0, "B": 2.0} and loaded.problem is None and loaded.text("params.json") is None
    assert [p.name for p in (tmp_path / "state").iterdir()] == ["params.json"]
    assert json.loads(store.path.read_text())["format"] == 1


@pytest.mark.parametrize("content, fragment", [
    (b"{not json", "not valid JSON"),
    (b'{"format": 1, "params": {"NAV_DEPTH": 15', "not valid JSON"),  # truncated
    (b"", "empty"),
    (b"\n  \n", "empty"),
    (b"\xff\xfe{}", "not UTF-8"),
    (b"[1, 2]", "not a JSON object"),
    (b'"params"', "not a JSON object"),
    (b'{"format": 1}', "no 'params' object"),
    (b'{"params": [1]}', "'params' is an array"),
    (b'{"format": 2, "params": {}}', "format 2"),
    (b'{"format": true, "params": {}}', "format true"),
    (b'{"params": {"NAV_DEPTH": "15"}}', 'NAV_DEPTH is "15", not a number'),
    (b'{"params": {"NAV_DEPTH": true}}', "not a number"),
    (b'{"params": {"NAV_DEPTH": null}}', "not a number"),
    (b'{"params": {"NAV_DEPTH": NaN}}', "not a finite number"),
    (b'{"params": {"NAV_DEPTH": 1e999}}', "not a finite number"),
    (b'{"params": {"NAV_DEPTH": 1' + b"0" * 400 + b"}}", "not a finite number"),
    (b'{"params": {"NAV_DEPTH": 1' + b"0" * 5000 + b"}}", "not valid JSON"),
    (b"[" * 100_000, "nested 100000 levels"),
    (b'{"params": ' + b"{" * 100_000, "nested"),
])
def test_store_parse_refuses_anything_it_did_not_write(content, fragment):
    with pytest.raises(ValueError) as info:
        parse_store(content)
    assert fragment in str(info.value)
    assert len(str(info.value)) < 200  # it goes into a STATUSTEXT


def test_a_corrupt_store_is_moved_aside_never_overwritten(tmp_path):
    state = tmp_path / "state"
    state.mkdir()
    store = ParamStore(state / "params.json", unix_s=lambda: 1_700_000_000.0)  # 2023-11-14T22:13:20Z
    (state / "params.json").write_text('{"format": 1, "params": {"NAV_DEPTH": 1')
    (state / "params.json.corrupt-20231114T221320Z").write_text("an earlier one")
    (state / "params.json.k3j4.tmp").write_text("half a save")
    loaded = store.load()
    assert loaded.values == {} and "not valid JSON" in loaded.problem
    assert loaded.moved_to == state / "params.json.corrupt-20231114T221320Z-2"
    assert loaded.removed_temporaries == (state / "params.json.k3j4.tmp",)
    assert loaded.text("params.json").startswith("params.json corrupt (not valid JSON")
    assert "moved to params.json.corrupt-20231114T221320Z-2" in loaded.text("params.json")
    assert (state / "params.json.corrupt-20231114T221320Z").read_text() == "an earlier one"
    assert loaded.moved_to.read_text() == '{"format": 1, "params": {"NAV_DEPTH": 1'
    store.save({"NAV_DEPTH": 12.0})  # the next set writes a fresh file; the moved one stays
    assert store.load().values == {"NAV_DEPTH": 12.0}
    assert sorted(p.name for p in state.iterdir()) == [
        "params.json", "params.json.corrupt-20231114T221320Z", "params.json.corrupt-20231114T221320Z-2"]


def test_a_store_that_cannot_be_moved_is_not_overwritten(toy, tmp_path, monkeypatch):
    """If the unusable file cannot be renamed (a read-only directory, say), saving is off for the run."""
    import errno

    from autopilot.service import params

    def refuse(path, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(params, "move_aside", refuse)
    state = tmp_path / "state"
    (state / "params.json").mkdir(parents=True)  # not even a file
    store = ParamStore(state / "params.json")
    loaded = store.load()
    assert loaded.values == {} and loaded.moved_to is None and "not a regular file" in loaded.problem
    assert "changes NOT saved" in loaded.text("params.json")
    with pytest.raises(StoreUnavailable) as info:
        store.save({"NAV_DEPTH": 12.0})
    assert "not movable (Permission denied)" in info.value.strerror
    assert (state / "params.json").is_dir()
    # A set is still accepted (the vehicle must stay tunable) and says it was not saved.
    out = ParamProtocol(make_table(toy), store).handle(
        mavlink.MAVLink_param_set_message(1, 1, b"NAV_DEPTH", 12.0, mavlink.MAV_PARAM_TYPE_REAL32))
    assert out.broadcast[0].param_value == 12.0
    assert any(sev == mavlink.MAV_SEVERITY_ERROR and "NAV_DEPTH set but not saved" in text for sev, text in out.texts)


def test_protocol_list_read_set(toy, tmp_path):
    store = ParamStore(tmp_path / "params.json")
    table = make_table(toy)
    proto = ParamProtocol(table, store)
    out = proto.handle(mavlink.MAVLink_param_request_list_message(1, 1))
    # Not answered inline (one datagram may hold thousands of requests): the service paces it.
    assert out.list_requested and out.to_sender == []
    transfer = ParamListTransfer(table.count)
    transfer.request()
    listing = [proto.param_value(i) for i in transfer.take(table.count + 5)]
    assert not transfer.sending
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
    assert store.load().values == {"NAV_DEPTH": 15.0}
    # Refused: the old value, and a warning naming the problem.
    out = proto.handle(mavlink.MAVLink_param_set_message(1, 1, b"NAV_DEPTH", math.nan, mavlink.MAV_PARAM_TYPE_REAL32))
    assert out.broadcast[0].param_value == 15.0
    assert out.texts and out.texts[0][0] == mavlink.MAV_SEVERITY_WARNING and "NAV_DEPTH" in out.texts[0][1]
    assert store.load().values == {"NAV_DEPTH": 15.0}


def _int32_bits_as_float(n: int) -> float:
    return struct.unpack("<f", struct.pack("<i", n))[0]


def test_param_set_checks_param_type(toy, tmp_path):
    """C-cast (ArduPilot): any MAV_PARAM_TYPE carrying the number is taken (pymavlink sends REAL32
    for everything); a type outside the enum, or an integer type whose float is not such an
    integer (a bytewise sender's bit pattern), is refused with the current value echoed."""
    store = ParamStore(tmp_path / "params.json")
    proto = ParamProtocol(make_table(toy), store)

    def set_(name, value, ptype):
        return proto.handle(mavlink.MAVLink_param_set_message(1, 1, name.encode(), value, ptype))

    for name, value, ptype in (
        ("NAV_DEPTH", 99.0, 99),
        ("NAV_DEPTH", 99.0, 0),
        ("NAV_DEPTH", _int32_bits_as_float(21), mavlink.MAV_PARAM_TYPE_INT32),  # was accepted: 2.9e-44 m
        ("FS_GCS_ENABLE", _int32_bits_as_float(1), mavlink.MAV_PARAM_TYPE_INT32),
        ("NAV_DEPTH", 12.5, mavlink.MAV_PARAM_TYPE_INT32),
        ("NAV_DEPTH", 300.0, mavlink.MAV_PARAM_TYPE_UINT8),
        ("PF_PARTICLES", -5.0, mavlink.MAV_PARAM_TYPE_UINT32),
    ):
        out = set_(name, value, ptype)
        assert [m.param_value for m in out.broadcast] == [proto._table[name]], (name, value, ptype)
        assert out.broadcast[0].param_type == proto._table.spec(name).kind
        (severity, text), = out.texts
        assert severity == mavlink.MAV_SEVERITY_WARNING and text.startswith(f"{name}: refused, param_type"), text
    assert proto._table["NAV_DEPTH"] == 20.0 and not store.path.exists()
    assert "99 is not a MAV_PARAM_TYPE" in set_("NAV_DEPTH", 1.0, 99).texts[0][1]
    assert "bytewise" in set_("NAV_DEPTH", _int32_bits_as_float(21), mavlink.MAV_PARAM_TYPE_INT32).texts[0][1]
    # The number itself, whatever type carries it.
    assert set_("NAV_DEPTH", 15.0, mavlink.MAV_PARAM_TYPE_INT32).broadcast[0].param_value == 15.0
    assert set_("NAV_DEPTH", 16.0, mavlink.MAV_PARAM_TYPE_REAL64).broadcast[0].param_value == 16.0
    assert set_("PF_PARTICLES", 300.0, mavlink.MAV_PARAM_TYPE_REAL32).broadcast[0].param_value == 300.0
    assert set_("FS_GCS_ENABLE", 1.0, mavlink.MAV_PARAM_TYPE_UINT8).broadcast[0].param_value == 1.0
    assert store.load().values == {"NAV_DEPTH": 16.0, "PF_PARTICLES": 300.0, "FS_GCS_ENABLE": 1.0}


def test_spec_rejects_bad_definitions():
    with pytest.raises(ValueError):
        ParamSpec(name="lower_case", kind=ParamKind.REAL32, default=0, min_value=0, max_value=1)
    with pytest.raises(ValueError):
        ParamSpec(name="WAY_TOO_LONG_NAME_X", kind=ParamKind.REAL32, default=0, min_value=0, max_value=1)
    with pytest.raises(ValueError):
        ParamSpec(name="OUT", kind=ParamKind.REAL32, default=2, min_value=0, max_value=1)


def test_param_list_transfer_coalesces_repeats():
    """One list in flight per station: a repeat continues it and sends one full list more from
    where it is (every value still goes out after the latest request); a flood of requests is
    still one list of work."""
    t = ParamListTransfer(5)
    assert not t.sending and t.take(3) == []
    t.request()
    assert t.take(2) == [0, 1]
    for _ in range(1000):
        t.request()
    assert t.coalesced == 1000 and t.remaining == 5
    sent = []
    while t.sending:
        sent += t.take(2)
    assert sent == [2, 3, 4, 0, 1]
    t.request()  # idle again: a new list from index 0
    assert t.take(10) == [0, 1, 2, 3, 4]
