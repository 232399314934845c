"""Telemetry schemas: JSON round trips, strict decoding, the particle layout, adapters, the docs."""

from __future__ import annotations

import dataclasses
import json
import math
import re
import struct
from pathlib import Path
from types import SimpleNamespace as NS

import numpy as np
import pytest

from telemetry import adapters
from telemetry.keys import DEFAULT_KEYS, alive_key, key_expr, split_key
from telemetry.schemas import (
    JSON_MESSAGES,
    PARTICLE_HEADER,
    HealthV1,
    MissionStateV1,
    NavEstimateV1,
    ParticleCloudV1,
    RouteV1,
    SchemaError,
    SetpointV1,
    SonarV1,
    StatusV1,
    TruthV1,
    message_from_json,
)

DOC = Path(__file__).resolve().parents[1] / "docs" / "telemetry.md"
UNIT_SUFFIXES = ("_m", "_m2", "_deg", "_rad", "_m_s", "_rad_s", "_n", "_n_m", "_s")
# Dimensionless or non-physical fields (counts, flags, names, ids).
UNITLESS = {
    "ess", "ess_fraction", "n_particles", "localised", "route_id", "planner", "waypoints_en_m",
    "waypoints_latlon_deg", "active_index", "finished", "state", "mode", "armed", "current_item", "item_count",
    "mission_state", "opaque_id", "prearm_problem", "failsafes", "comm_errors", "sim_frames", "sim_retransmissions",
    "system_id", "diverged", "nis_mean", "reason",
    # the safety envelope (HealthV1, FenceV1)
    "envelope_breached", "envelope_predicted", "fence_enabled", "fence_breach_count", "fence_weight_outside",
    "enabled", "radius_circle",
    "role", "version", "pid", "published", "dropped", "send_errors", "keys", "nav", "mission", "health", "truth",
} | {f"{n}_ok" for n in ("sim_link", "gcs_link", "imu", "compass", "pressure", "gps", "sonar", "prearm", "motors")}


def nav(**kw) -> NavEstimateV1:
    base = dict(time_s=95.42, lat_deg=41.15, lon_deg=-8.75, east_m=32.4, north_m=18.9, depth_m=20.0, heading_deg=77.5,
                theta_rad=0.2187, u_m_s=1.0, v_m_s=-0.01, cov_ee_m2=0.08, cov_en_m2=0.01, cov_nn_m2=0.06,
                theta_sigma_rad=0.015, spread_m=0.6, ess=143.0, ess_fraction=0.715, n_particles=200, localised=True)
    base.update(kw)
    return NavEstimateV1(**base)


def samples() -> list:
    health = HealthV1(time_s=3.0, sim_link_ok=True, gcs_link_ok=False, imu_ok=True, compass_ok=True, pressure_ok=True,
                      gps_ok=False, sonar_ok=True, localised=True, prearm_ok=False, motors_ok=True,
                      prearm_problem="filter not localised", failsafes=("gcs_lost", "nav_diverged"), comm_errors=2,
                      sim_frames=10, sim_retransmissions=1, diverged=True, nis_mean=14.5)
    mission = MissionStateV1(time_s=3.0, state="following", mode="AUTO", armed=True, current_item=2, item_count=5,
                             mission_state="active", opaque_id=0xDEADBEEF, goal_east_m=60.0, goal_north_m=25.0,
                             goal_depth_m=20.0, distance_to_goal_m=12.5)
    truth = TruthV1(time_s=3.0, lat_deg=41.15, lon_deg=-8.75, east_m=32.0, north_m=19.0, depth_m=20.0, heading_deg=78.0,
                    theta_rad=0.21, u_m_s=1.0, v_m_s=0.0, r_rad_s=0.001, water_speed_m_s=1.0)
    return [
        nav(),
        RouteV1(time_s=1.0, route_id=3, planner="shortest", length_m=47.0, depth_m=20.0, goal_east_m=60.0,
                goal_north_m=25.0, waypoints_en_m=((15.0, 15.0), (60.0, 25.0)),
                waypoints_latlon_deg=((41.1501, -8.7498), (41.1502, -8.7493))),
        SetpointV1(time_s=2.0, active_index=1, waypoint_east_m=60.0, waypoint_north_m=25.0, desired_heading_deg=80.0,
                   desired_speed_m_s=1.0, depth_cmd_m=20.0, cross_track_m=0.2, distance_to_waypoint_m=10.0,
                   thrust_n=6.0, yaw_torque_n_m=-0.1, finished=False),
        mission, health,
        SonarV1(time_s=3.0, range_m=None, depth_m=20.0, seafloor_depth_m=None, max_range_m=100.0),
        truth,
        StatusV1(time_s=3.0, system_id=1, role="autopilot", version="0.1.0", pid=1, wall_uptime_s=2.0,
                 last_publish_age_s=None, published=4, dropped=0, send_errors=0, keys=("lauv/1/nav",), nav=nav(),
                 mission=mission, health=health, truth=None),
    ]


@pytest.mark.parametrize("message", samples(), ids=lambda m: m.SCHEMA)
def test_json_round_trip_and_encoding(message):
    payload = message.to_json_bytes()
    data = json.loads(payload)
    assert data["schema"] == message.SCHEMA
    assert list(data)[1] == "time_s"  # every sample carries its vehicle time, first
    assert type(message).encoding() == f"application/json;{message.SCHEMA}"
    assert message_from_json(payload, message.SCHEMA) == message
    assert b" " not in payload.replace(b"filter not localised", b"")  # compact


@pytest.mark.parametrize("cls", list(JSON_MESSAGES.values()), ids=lambda c: c.SCHEMA)
def test_units_in_field_names(cls):
    for f in dataclasses.fields(cls):
        assert f.name in UNITLESS or f.name.endswith(UNIT_SUFFIXES), f"{cls.SCHEMA}.{f.name} has no unit in its name"
    assert dataclasses.fields(cls)[0].name == "time_s"
    with pytest.raises(dataclasses.FrozenInstanceError):
        samples()[0].east_m = 0.0  # type: ignore[misc]


def test_nan_is_null_and_reads_back_as_nan():
    payload = nav(depth_m=math.nan, spread_m=math.inf).to_json_bytes()
    data = json.loads(payload)
    assert data["depth_m"] is None and data["spread_m"] is None
    back = NavEstimateV1.from_json_bytes(payload)
    assert math.isnan(back.depth_m) and math.isnan(back.spread_m)
    # Optional fields stay None.
    sonar = SonarV1(time_s=1.0, range_m=None, depth_m=2.0, seafloor_depth_m=None, max_range_m=100.0)
    assert SonarV1.from_json_bytes(sonar.to_json_bytes()).range_m is None


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda d: d.pop("east_m"), "missing field 'east_m'"),
        (lambda d: d.update(eest_m=1.0), "unknown field"),
        (lambda d: d.update(localised="yes"), "expected a boolean"),
        (lambda d: d.update(n_particles=2.5), "expected an integer"),
        (lambda d: d.update(east_m="32"), "expected a number"),
        (lambda d: d.update(localised=None), "null not allowed"),
        (lambda d: d.update(schema="lauv.Truth.v1"), "expected schema lauv.NavEstimate.v1"),
    ],
)
def test_strict_decoding(mutate, match):
    data = nav().to_dict()
    mutate(data)
    with pytest.raises(SchemaError, match=match):
        NavEstimateV1.from_dict(data)


def test_decoding_garbage():
    with pytest.raises(SchemaError, match="not JSON"):
        NavEstimateV1.from_json_bytes(b"\xff{")
    with pytest.raises(SchemaError, match="expected a JSON object"):
        NavEstimateV1.from_json_bytes(b"[1, 2]")
    with pytest.raises(SchemaError, match="unknown schema"):
        message_from_json(b"{}", "lauv.Nope.v1")


def test_change_keys_ignore_continuous_fields():
    m = samples()[3]
    assert dataclasses.replace(m, time_s=99.0, distance_to_goal_m=1.0).change_key() == m.change_key()
    assert dataclasses.replace(m, state="goal_reached").change_key() != m.change_key()
    h = samples()[4]
    assert dataclasses.replace(h, sim_frames=999).change_key() == h.change_key()
    assert dataclasses.replace(h, failsafes=()).change_key() != h.change_key()


# --- particle cloud ---------------------------------------------------------------------------
def test_particle_layout_is_exactly_documented():
    cloud = ParticleCloudV1.from_arrays(time_s=96.16, east_m=np.array([32.26, 32.52]),
                                        north_m=np.array([18.805, 18.86]), weights=np.array([2.0, 2.0]))
    raw = cloud.to_bytes()
    assert len(raw) == 24 + 12 * 2
    magic, count, time_s, total, reserved = struct.unpack_from("<4sIdII", raw)
    assert (magic, count, time_s, total, reserved) == (b"LPC1", 2, 96.16, 2, 0)
    rec = struct.unpack_from("<6f", raw, 24)
    assert rec == pytest.approx((32.26, 18.805, 0.5, 32.52, 18.86, 0.5), rel=1e-6)
    assert PARTICLE_HEADER.size == 24
    assert ParticleCloudV1.encoding() == "application/octet-stream;lauv.ParticleCloud.v1"
    back = ParticleCloudV1.from_bytes(raw)
    assert back.time_s == 96.16 and back.total_particles == 2
    np.testing.assert_array_equal(back.records, cloud.records)


def test_particle_subsampling_log_weights_and_snapshot():
    rng = np.random.default_rng(0)
    east, north = rng.normal(size=1000), rng.normal(size=1000)
    lw = rng.normal(size=1000) * 3 - 500  # log-weights far from 0 must not underflow
    cloud = ParticleCloudV1.from_arrays(time_s=1.0, east_m=east, north_m=north, log_weights=lw, max_points=200)
    assert len(cloud.records) == 200 and cloud.total_particles == 1000
    assert float(np.sum(cloud.weight, dtype=np.float64)) == pytest.approx(1.0, abs=1e-6)
    assert cloud.east_m[0] == np.float32(east[0]) and cloud.east_m[-1] == np.float32(east[-1])
    east[0] = 1e6  # the filter moves its particles in place: the message must not follow
    assert cloud.east_m[0] != np.float32(1e6)
    assert not cloud.records.flags.writeable
    small = ParticleCloudV1.from_arrays(time_s=1.0, east_m=[1.0], north_m=[2.0], weights=[0.0])
    assert small.weight[0] == 1.0  # degenerate weights become uniform, never NaN


@pytest.mark.parametrize(
    "payload, match",
    [
        (b"LPC1", "shorter than"),
        (b"XXXX" + bytes(20), "bad magic"),
        (struct.pack("<4sIdII", b"LPC1", 3, 0.0, 3, 0) + bytes(12), "expected 60"),
        (struct.pack("<4sIdII", b"LPC1", 1, 0.0, 0, 0) + bytes(12), "total_particles"),
    ],
)
def test_particle_decoding_refuses_bad_payloads(payload, match):
    with pytest.raises(SchemaError, match=match):
        ParticleCloudV1.from_bytes(payload)


# --- keys -------------------------------------------------------------------------------------
def test_keys():
    assert key_expr(7, "nav") == "lauv/7/nav"
    assert alive_key(7, "sim") == "lauv/7/alive/sim"
    assert split_key("lauv/7/sim/truth") == (7, "sim/truth")
    assert split_key("lauv/x/nav") is None and split_key("other/1/nav") is None and split_key("lauv/300/nav") is None
    with pytest.raises(ValueError):
        key_expr(0, "nav")
    assert {s for s, spec in DEFAULT_KEYS.items() if spec.role == "sim"} == {"sim/truth"}
    assert all(s.startswith("sim/") == (spec.role == "sim") for s, spec in DEFAULT_KEYS.items())


# --- adapters ---------------------------------------------------------------------------------
class FlatGeoref:
    def to_geodetic(self, east_m, north_m):
        return 41.0 + np.asarray(north_m) / 111_000.0, -8.0 + np.asarray(east_m) / 84_000.0


def test_heading_convention():
    assert adapters.heading_deg_from_theta(0.0) == pytest.approx(90.0)  # theta 0 = east
    assert adapters.heading_deg_from_theta(math.pi / 2) == pytest.approx(0.0)  # north
    assert adapters.heading_deg_from_theta(-math.pi / 2) == pytest.approx(180.0)
    assert adapters.heading_deg_from_theta(math.pi) == pytest.approx(270.0)


def test_nav_adapter_reads_a_nav_estimate():
    from autopilot.localizer import NavEstimate

    est = NavEstimate(east_m=10.0, north_m=20.0, theta_rad=0.0, u_m_s=1.0, v_m_s=0.0,
                      covariance_en_m2=np.array([[0.5, 0.1], [0.1, 0.4]]), theta_sigma_rad=0.01, ess=100.0,
                      ess_fraction=0.5, spread_m=1.5, localised=True, samples_since_resample=3)
    m = adapters.nav_message(est, time_s=4.0, georef=FlatGeoref(), depth_m=20.0, n_particles=200)
    assert (m.east_m, m.north_m, m.heading_deg, m.cov_en_m2, m.n_particles) == (10.0, 20.0, 90.0, 0.1, 200)
    assert m.lat_deg == pytest.approx(41.0 + 20 / 111_000)
    assert NavEstimateV1.from_json_bytes(m.to_json_bytes()) == m


def test_truth_adapter_agrees_with_the_simulator_codec():
    from sim_vehicle.dynamics import LauvState
    from mission.hil_codec import truth_from_state

    state = LauvState(east_m=5.0, north_m=6.0, theta_rad=0.7, u_m_s=1.2, v_m_s=0.1, r_rad_s=0.02, depth_m=12.0)
    geo = FlatGeoref()
    lat, lon = geo.to_geodetic(5.0, 6.0)
    ref = truth_from_state(state, time_s=3.5, lat_deg=float(lat), lon_deg=float(lon), current_east_m_s=0.3,
                           current_north_m_s=-0.2)
    a = adapters.truth_message_from_state(state, time_s=3.5, georef=geo, current_east_m_s=0.3, current_north_m_s=-0.2)
    b = adapters.truth_message(ref)
    for name in ("time_s", "lat_deg", "lon_deg", "east_m", "north_m", "depth_m", "theta_rad", "u_m_s", "v_m_s",
                 "r_rad_s", "water_speed_m_s", "heading_deg"):
        assert getattr(a, name) == pytest.approx(getattr(b, name), abs=1e-12), name


def test_route_setpoint_mission_health_sonar_adapters():
    route = NS(waypoints_en_m=np.array([[15.0, 15.0], [40.0, 20.0], [60.0, 25.0]]), length_m=47.0,
               planner="localization-aware")
    r = adapters.route_message(route, time_s=1.0, route_id=2, georef=FlatGeoref(), depth_m=20.0)
    assert r.waypoints_en_m[-1] == (60.0, 25.0) and (r.goal_east_m, r.goal_north_m) == (60.0, 25.0)
    assert len(r.waypoints_latlon_deg) == 3
    assert RouteV1.from_json_bytes(r.to_json_bytes()) == r
    empty = adapters.empty_route_message(time_s=2.0, route_id=3)
    assert empty.planner == "none" and empty.waypoints_en_m == ()
    g = NS(active_index=1, desired_theta_rad=math.pi / 2, desired_speed_m_s=1.0, cross_track_m=0.3,
           distance_to_waypoint_m=5.0, thrust_n=6.0, yaw_torque_n_m=0.1, finished=False)
    sp = adapters.setpoint_message(g, time_s=1.0, waypoint_en_m=(40.0, 20.0), depth_cmd_m=20.0)
    assert sp.desired_heading_deg == pytest.approx(0.0) and sp.waypoint_east_m == 40.0
    m = adapters.mission_message(time_s=1.0, state="following", mode="GUIDED", armed=True, goal_en_m=(3.0, 4.0),
                                 estimate_en_m=(0.0, 0.0))
    assert m.distance_to_goal_m == pytest.approx(5.0) and m.goal_depth_m is None
    assert adapters.mission_message(time_s=1.0, state="disarmed", mode="MANUAL", armed=False).distance_to_goal_m is None
    health = NS(imu=True, compass=True, pressure=True, gps=False, sonar=True, localised=False, prearm_ok=False,
                motors=True)
    h = adapters.health_message(health, time_s=1.0, sim_lost=True, gcs_lost=False, prearm_problem="simulator lost")
    assert h.failsafes == ("sim_lost",) and not h.sim_link_ok and h.gcs_link_ok
    assert not h.diverged and math.isnan(h.nis_mean)
    h = adapters.health_message(health, time_s=1.0, sim_lost=False, gcs_lost=False, prearm_problem=None,
                                nav_diverged=True, nis_mean=23.5)
    assert h.failsafes == ("nav_diverged",) and h.diverged and h.nis_mean == 23.5
    assert HealthV1.from_json_bytes(h.to_json_bytes()) == h
    # A payload from before the divergence fields still decodes (they have defaults).
    old = {k: v for k, v in json.loads(h.to_json_bytes()).items() if k not in ("diverged", "nis_mean")}
    assert not HealthV1.from_dict(old).diverged
    s = adapters.sonar_message(time_s=1.0, range_m=math.nan, depth_m=20.0, max_range_m=100.0)
    assert s.range_m is None and s.seafloor_depth_m is None
    s = adapters.sonar_message(time_s=1.0, range_m=9.5, depth_m=20.0, max_range_m=100.0)
    assert s.seafloor_depth_m == pytest.approx(29.5)


@pytest.mark.parametrize(
    "kw, expected",
    [
        (dict(armed=False, mode="GUIDED", following=False, has_goal=False), "disarmed"),
        (dict(armed=True, mode="MANUAL", following=False, has_goal=False), "manual"),
        (dict(armed=True, mode="GUIDED", following=True, has_goal=True), "following"),
        (dict(armed=True, mode="GUIDED", following=False, has_goal=True), "goal_reached"),
        (dict(armed=True, mode="GUIDED", following=False, has_goal=False), "holding"),
        (dict(armed=True, mode="SURFACE", following=False, has_goal=False), "surfacing"),
        (dict(armed=True, mode="SURFACE", following=False, has_goal=False, failsafe=True), "failsafe"),
    ],
)
def test_mission_state_words(kw, expected):
    assert adapters.mission_state(**kw) == expected
    assert expected in adapters.MISSION_STATES


# --- the documentation ------------------------------------------------------------------------
def test_every_schema_has_a_decodable_example_in_the_docs():
    text = DOC.read_text()
    blocks = re.findall(r"```json\n(.*?)\n```", text, flags=re.S)
    decoded = {}
    for block in blocks:
        data = json.loads(block)
        decoded[data["schema"]] = message_from_json(block.encode(), data["schema"])
    assert set(decoded) == set(JSON_MESSAGES), "one example payload per JSON schema"
    for cls in JSON_MESSAGES.values():  # every field documented in its example
        assert set(json.loads(decoded[cls.SCHEMA].to_json_bytes())) >= {f.name for f in dataclasses.fields(cls)}
    for suffix in DEFAULT_KEYS:
        assert f"`lauv/<id>/{suffix}`" in text, f"key {suffix} not in the key table"
    # The documented particle example decodes to what the text says.
    hexes = re.search(r"Example, 2 records \(hex\): `(.*?)`", text, flags=re.S).group(1)
    raw = bytes.fromhex(re.sub(r"[\s|]", "", hexes))
    cloud = ParticleCloudV1.from_bytes(raw)
    assert cloud.time_s == 96.16 and cloud.total_particles == 200
    assert cloud.east_m.tolist() == pytest.approx([32.26, 32.52], rel=1e-6)
