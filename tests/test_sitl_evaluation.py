"""sitl.evaluation on hand-made tlogs: truth motion, consistency, the CRLB, grounding in the world."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.service.tlog import TlogWriter
from mission.maps import load_map
from mission import hil_codec
from sim_vehicle.lockstep import seed_streams
from sim_vehicle.world import WorldParams, make_world
from sitl.evaluation import consistency, crlb_rmse_m, evaluate, read_trajectories

TOY = load_map("toy")
DT_US = 20_000


def truth_message(time_us: int, east: float, north: float, theta: float, u: float, v: float, depth: float = 20.0):
    lat, lon = (float(x) for x in TOY.to_geodetic(east, north))
    half_yaw = 0.5 * hil_codec.yaw_from_north_rad(theta)
    c, s = math.cos(theta), math.sin(theta)
    ve, vn = c * u - s * v, s * u + c * v
    return mavlink.MAVLink_hil_state_quaternion_message(
        time_us, [math.cos(half_yaw), 0.0, 0.0, math.sin(half_yaw)], 0, 0, 0, round(lat * 1e7), round(lon * 1e7),
        round(-depth * 1000), round(vn * 100), round(ve * 100), 0, 0, 0, 0, 0, 0)


def cov_message(time_us: int, east: float, north: float, cov_en):
    cov = [math.nan] * 45
    cov[0], cov[1], cov[9] = cov_en[1][1], cov_en[0][1], cov_en[0][0]  # x = north, y = east
    return mavlink.MAVLink_local_position_ned_cov_message(
        time_us, mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT, north, east, 20.0, 0, 0, 0, math.nan, math.nan, math.nan, cov)


def write_tlog(path, msgs, *, sysid: int = 1):
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    sim = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=200)
    tlog = TlogWriter(path)
    for msg in msgs:
        tlog.write(msg.pack(sim if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION else mav))
    tlog.close()
    return path


def straight_track(n: int = 500, *, east0: float = 15.0, north0: float = 15.0, heading: float = 0.3, speed=1.5):
    out = []
    for k in range(n):
        t = k * DT_US
        out.append((t, east0 + speed * math.cos(heading) * t / 1e6, north0 + speed * math.sin(heading) * t / 1e6))
    return out


def test_truth_heading_and_body_velocities_read_back(tmp_path):
    theta, u, v = 0.7, 1.4, -0.2
    msgs = [truth_message(k * DT_US, 20.0 + k * 0.03, 15.0, theta, u, v) for k in range(3)]
    msgs.append(msgs[1])  # a retransmitted frame: once
    traj = read_trajectories(write_tlog(tmp_path / "a.tlog", msgs), TOY)
    assert traj.truth_time_s.tolist() == [0.0, 0.02, 0.04]
    np.testing.assert_allclose(traj.truth_theta_rad, theta, atol=1e-6)
    np.testing.assert_allclose(traj.truth_uv_m_s, [[u, v]] * 3, atol=0.01)  # cm/s on the wire
    assert traj.cov_time_s.size == 0


def test_consistency_counts_errors_inside_the_95_percent_ellipse(tmp_path):
    track = straight_track(6)
    msgs = [truth_message(t, e, n, 0.3, 1.5, 0.0) for t, e, n in track]
    p = [[1.0, 0.0], [0.0, 4.0]]  # sigma 1 m east, 2 m north: the 95 % ellipse is 2.45 sigma
    offsets = [(0.5, 0.5), (2.0, 0.0), (0.0, 4.5), (3.0, 0.0), (0.0, 5.0)]  # inside, inside, inside, out, out
    for (t, e, n), (de, dn) in zip(track[1:], offsets):
        msgs.append(cov_message(t, e + de, n + dn, p))
    bad = [math.nan] * 45
    msgs.append(mavlink.MAVLink_local_position_ned_cov_message(track[0][0], 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, bad))
    traj = read_trajectories(write_tlog(tmp_path / "c.tlog", msgs), TOY)
    assert traj.cov_time_s.size == 5  # the unknown covariance is skipped
    assert consistency(traj) == pytest.approx(3 / 5)
    assert consistency(traj, start_s=0.05) == pytest.approx(1 / 3)  # the last three: one inside


def test_consistency_without_covariance_is_nan_with_a_warning(tmp_path, caplog):
    msgs = [truth_message(t, e, n, 0.3, 1.5, 0.0) for t, e, n in straight_track(4)]
    traj = read_trajectories(write_tlog(tmp_path / "n.tlog", msgs), TOY)
    with caplog.at_level(logging.WARNING, logger="sitl.evaluation"):
        assert math.isnan(consistency(traj))
    assert "LOCAL_POSITION_NED_COV" in caplog.text


def test_crlb_along_the_flown_track(tmp_path):
    rest = [truth_message(k * DT_US, 15.0, 15.0, 0.3, 0.0, 0.0, depth=0.0) for k in range(100)]  # 2 s at rest
    t0 = 100 * DT_US
    flight = [truth_message(t0 + t, e, n, 0.3, 1.5, 0.0) for t, e, n in straight_track(1500)]
    traj = read_trajectories(write_tlog(tmp_path / "b.tlog", rest + flight), TOY)
    start = t0 / 1e6
    bound = crlb_rmse_m(traj, TOY, map_sigma_m=0.0, start_s=start)
    assert math.isfinite(bound) and 0.0 < bound < 5.0
    # A worse map can only loosen it; nothing to bound without truth.
    assert crlb_rmse_m(traj, TOY, map_sigma_m=1.0, start_s=start) >= bound
    assert crlb_rmse_m(traj, TOY, map_sigma_m=0.0, start_s=start, compass=True) <= bound  # more information
    assert math.isnan(crlb_rmse_m(traj, TOY, map_sigma_m=0.0, start_s=1e6))


def test_grounding_is_decided_against_the_world(tmp_path):
    """A truth just above the map's floor is grounded where the simulated seafloor is higher."""
    world = make_world(TOY, WorldParams(error_sigma_m=3.0), np.random.default_rng(seed_streams(0).world))
    track = straight_track(200)
    floor_map = np.array([float(TOY.depth_at(e, n)) for _, e, n in track])
    floor_world = np.array([float(world.depth_at(e, n)) for _, e, n in track])
    depth = float(floor_map.min()) - 0.5  # above the map's floor everywhere
    assert (floor_world < depth).any()  # ... but not above the world's somewhere
    msgs = [truth_message(t, e, n, 0.3, 1.5, 0.0, depth=depth) for t, e, n in track]
    traj = read_trajectories(write_tlog(tmp_path / "g.tlog", msgs), TOY)
    assert not evaluate(traj, TOY, until_s=None).grounded
    assert evaluate(traj, TOY, until_s=None, world=world).grounded


# --- the report lauv-sitl writes (results.md and the figure), from a tlog, no processes --------
def estimate_message(time_us: int, east: float, north: float):
    lat, lon = (float(x) for x in TOY.to_geodetic(east, north))
    return mavlink.MAVLink_global_position_int_message(time_us // 1000, round(lat * 1e7), round(lon * 1e7),
                                                       -20_000, -20_000, 0, 0, 0, 0)


def test_sitl_report_of_a_mission_flight(tmp_path, monkeypatch, capsys):
    """A one-seed SITL report: results.md prints values alone (no "±"), and the figure marks and
    numbers the mission's waypoints over the map's depth, with start and goal in the legend."""
    import argparse

    import matplotlib
    import matplotlib.pyplot as plt

    matplotlib.use("Agg")
    from experiments import report
    from mission.flight_profile import profile_for
    from mission.mission_files import read_mission_file
    from sitl import __main__ as sitl_main
    from sitl.mission import FlightConfig, FlightLog, mission_waypoints_en_m

    mission_file = Path(__file__).resolve().parents[1] / "examples" / "toy-mission.plan"
    plan = read_mission_file(mission_file).plan
    track = straight_track(300)
    msgs = [truth_message(t, e, n, 0.3, 1.5, 0.0) for t, e, n in track]
    msgs += [estimate_message(t, e + 0.2, n - 0.1) for t, e, n in track[::10]]
    flight = FlightLog(goal_en_m=track[-1][1:], start_en_m=track[0][1:], goal_time_s=0.0,
                       arrival_time_s=track[-1][0] / 1e6, arrived_by="mission complete", planner="shortest",
                       acceptance_radius_m=1.0, route_waypoints_en_m=[track[0][1:], track[-1][1:]],
                       tlog_path=write_tlog(tmp_path / "m.tlog", msgs), mission_file=mission_file,
                       mission_items=len(plan), items_reached=list(range(len(plan))), mission_complete=True,
                       mission_waypoints_en_m=mission_waypoints_en_m(plan, TOY))
    # Numbered by seq as MISSION_CURRENT counts the items (item 1 changes the speed: no point).
    assert [seq for seq, _, _ in flight.mission_waypoints_en_m] == [0, 2, 3]
    seen = {}

    def spy(bathy, route, result, path, title, **kw):
        fig = report.run_figure(bathy, route, result, title, **kw)
        ax = fig.axes[0]
        seen.update(labels=[t.get_text() for t in ax.get_legend().get_texts()], title=ax.get_title(),
                    numbers=[t.get_text() for t in ax.texts], colorbar=ax.images[0].colorbar.ax.get_ylabel())
        plt.close(fig)

    monkeypatch.setattr(report, "plot_run", spy)
    out = tmp_path / "out"
    args = argparse.Namespace(out=out, mission=mission_file, seed=0, no_figures=False)
    config = FlightConfig(profile=profile_for(TOY), map_spec="toy", work_dir=tmp_path, mission_file=mission_file)
    sitl_main._report(args, config, TOY, None, flight, 0.0)
    capsys.readouterr()
    table = (out / "results.md").read_text()
    assert "| sitl-toy-mission | shortest | 1 |" in table and "±" not in table
    assert seen["colorbar"] == "seafloor depth (m)"
    assert {"start", "mission waypoint (item seq)", "planned route (shortest planner)"} <= set(seen["labels"])
    assert any(label.startswith("goal") for label in seen["labels"])
    assert seen["numbers"] == ["0", "2", "3"]
    assert "map toy" in seen["title"] and "shortest planner" in seen["title"] and "seed 0" in seen["title"]
