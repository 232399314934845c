"""The safety envelope with the real processes (lauv-sim + lauv-autopilot, lockstep, toy map).

Fences are installed the way a ground station does it: a FENCE plan uploaded over the mission
protocol (mission_type FENCE), FENCE_* / ENV_* set with PARAM_SET. Times compared are simulation
time (the tlog's HIL_STATE_QUATERNION truth and HIL_ACTUATOR_CONTROLS frames, FENCE_STATUS).
"""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from mission.fence import FencePolygon, Geofence
from mission.maps import load_map
from sitl.evaluation import read_trajectories
from sitl.gcs_client import GcsClient
from sitl.mission import arm_when_ready
from sitl.processes import start_autopilot, start_sim

GUIDED, SURFACE = 4, 9
INT32 = mavlink.MAV_PARAM_TYPE_INT32
ROOT = Path(__file__).resolve().parents[1]


from test_sitl_failsafe import work  # noqa: E402,F401  (fixture: children stopped at the end)


def _start(tmp, children, sim_args=(), seed=3):
    sim, sim_ready = start_sim(["--seed", str(seed), "--dt", "0.02", *sim_args], log_path=tmp / "sim.log")
    children.append(sim)
    ap, ready = start_autopilot(["--sim", sim_ready.url, "--gcs", "udpin://127.0.0.1:0", "--state-dir",
                                 str(tmp / "state"), "--seed", str(seed), "--tlog", str(tmp / "ap.tlog")],
                                log_path=tmp / "autopilot.log")
    children.append(ap)
    return ap, ready


def _set(gcs: GcsClient, **values) -> None:
    for name, value in values.items():
        kind = INT32 if isinstance(value, int) else mavlink.MAV_PARAM_TYPE_REAL32
        assert gcs.param_set(name, value, kind).param_value == pytest.approx(value), name


def _fence_plan(bathy, polygon_en_m, *, inclusion: bool):
    lat, lon = bathy.to_geodetic(polygon_en_m[:, 0], polygon_en_m[:, 1])
    return Geofence(polygons=(FencePolygon(vertices=tuple(zip(map(float, lat), map(float, lon))),
                                           inclusion=inclusion),)).to_plan()


def test_depth_fence_breach_surfaces_within_one_second(work):
    tmp, children = work
    ap, ready = _start(tmp, children)
    limit_m = 15.0
    with GcsClient(ready.udpin_port()) as gcs:
        gcs.wait_heartbeat(5.0)
        _set(gcs, FENCE_TYPE=8, FENCE_ALT_MIN=-limit_m, FENCE_ACTION=2)
        arm_when_ready(gcs, 60.0)
        assert gcs.set_mode(GUIDED).result == mavlink.MAV_RESULT_ACCEPTED
        gcs.goal_local_ned(15.0, 40.0, 20.0)  # 20 m deep: accepted while the fence is off ...
        gcs.wait_text("Goal accepted", 10.0)
        _set(gcs, FENCE_ENABLE=1)  # ... which it is no longer on the way down
        predicted = gcs.wait_text("Depth fence: breach predicted in", 60.0)
        text = gcs.wait_text("below the depth fence of 15 m", 60.0)
        assert text.startswith("Depth fence: depth 15.") and text.endswith("SURFACE"), (predicted, text)
        gcs.wait_heartbeat(3.0, predicate=lambda m: m.custom_mode == SURFACE)
        status = gcs.wait_for(lambda m: m.get_type() == "FENCE_STATUS" and m.breach_count >= 1, 5.0)
        assert status.breach_type == mavlink.FENCE_BREACH_MINALT  # (breach_status may be 0 again: surfacing clears it)
        sys_status = gcs.wait_for("SYS_STATUS", 3.0)
        bit = mavlink.MAV_SYS_STATUS_GEOFENCE
        assert sys_status.onboard_control_sensors_present & bit and sys_status.onboard_control_sensors_enabled & bit
    ap.stop()
    traj = read_trajectories(tmp / "ap.tlog", load_map("toy"))
    # The pressure sensor's noise may see the limit a few cm before the truth reaches it: the
    # truth within 10 cm of the limit counts as the crossing.
    reached = traj.truth_depth_m >= limit_m - 0.1
    assert reached.any()
    cross_s = float(traj.truth_time_s[np.argmax(reached)])
    # The first frame answered with the surfacing command (thrust 0, depth 0) after the crossing.
    acted_s = min(t_us / 1e6 for _, t_us, c in traj.actuator_frames
                  if t_us / 1e6 > cross_s - 1.0 and c[0] == 0.0 and c[2] == 0.0)
    print(f"depth {limit_m} m crossed at {cross_s:.2f} s (truth), surfacing command from {acted_s:.2f} s")
    assert acted_s - cross_s < 1.0


def test_goal_beyond_an_inclusion_fence_refused_and_mission_time_limit(work):
    tmp, children = work
    ap, ready = _start(tmp, children)
    bathy = load_map("toy")
    box = np.array([[5.0, 5.0], [50.0, 5.0], [50.0, 45.0], [5.0, 45.0]])
    with GcsClient(ready.udpin_port()) as gcs:
        gcs.wait_heartbeat(5.0)
        assert gcs.upload_mission(_fence_plan(bathy, box, inclusion=True)).result == mavlink.MAV_MISSION_ACCEPTED
        _set(gcs, FENCE_ENABLE=1, FENCE_TYPE=4, ENV_MAX_TIME=30.0, ENV_TIME_ACTION=2, FENCE_PRED_S=20.0)
        arm_when_ready(gcs, 60.0)
        assert gcs.set_mode(GUIDED).result == mavlink.MAV_RESULT_ACCEPTED
        n = len(gcs.texts)
        gcs.goal_local_ned(15.0, 70.0)
        text = gcs.wait_text("Goal refused", 5.0, since=n)
        assert "beyond the geofence (inclusion polygon 1, 20.0 m outside it)" in text, text
        gcs.goal_local_ned(25.0, 30.0)  # well inside: the cloud grows while it holds there
        gcs.wait_text("Goal accepted", 10.0, since=n)
        warned = gcs.wait_text("Time limit: breach predicted in", 60.0, since=n)
        text = gcs.wait_text(lambda t: t.startswith("Time limit: mission time"), 60.0, since=n)
        assert "over ENV_MAX_TIME 30 s" in text and text.endswith("SURFACE"), (warned, text)
        gcs.wait_heartbeat(3.0, predicate=lambda m: m.custom_mode == SURFACE)
        sys_status = gcs.wait_for("SYS_STATUS", 3.0)
        assert sys_status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_GEOFENCE  # time is no fence


def _current_benchmark():
    spec = importlib.util.spec_from_file_location("envelope_current", ROOT / "benchmarks" / "envelope_current.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_current_towards_an_exclusion_zone_acts_before_the_estimate_crosses(tmp_path):
    """What the envelope can promise: it acts no later than the filter's estimate crosses the
    fence (the k-sigma ellipse reaches it first), and says which fence. Acting before the TRUTH
    crosses is issue 13's target and is not met (8 of 20 seeds: the filter does not sense the
    current, benchmarks/envelope_current.py prints every seed); it is the benchmark's number."""
    bench = _current_benchmark()
    r = bench.run_current_seed(0, tmp_path)
    print(f"breach {r.breach_s:.1f} s, mean in {r.mean_cross_s:.1f} s, truth in {r.truth_cross_s:.1f} s")
    assert r.text.startswith("Fence: exclusion polygon 1") and r.text.endswith("HOLD"), r.text
    assert math.isfinite(r.breach_s) and (not math.isfinite(r.mean_cross_s) or r.breach_s <= r.mean_cross_s), r
