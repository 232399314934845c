"""Truth vs estimate from the autopilot's tlog, and the report ``lauv-reproduce`` writes.

The tlog holds every packet in and out of the autopilot, so after a run it has both sides:

- the ground truth: HIL_STATE_QUATERNION as received from the simulator (one per frame; it is
  logged, never used by the autopilot);
- the estimate: GLOBAL_POSITION_INT as sent to the ground stations (stamped with the
  simulation time of the frame it was computed on, ``time_boot_ms``).

Both are keyed by simulation time, so an estimate is compared with the truth of the very frame
it was computed from (no interpolation). Duplicates (retransmitted frames, the same message sent
to several peers) are removed by time.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from autopilot.service.tlog import read_tlog
from mission.bathymetry import BathymetryMap


@dataclass(frozen=True)
class Trajectories:
    truth_time_s: np.ndarray  # [N]
    truth_en_m: np.ndarray  # [N, 2]
    truth_depth_m: np.ndarray  # [N]
    estimate_time_s: np.ndarray  # [K]
    estimate_en_m: np.ndarray  # [K, 2]
    truth_at_estimate_en_m: np.ndarray  # [K, 2], the truth of the same frame
    actuator_frames: list[tuple[int, int, tuple[float, ...]]]  # (counter, time_usec, controls 0..2)


def read_trajectories(tlog_path: Path, bathy: BathymetryMap, *, sysid: int = 1) -> Trajectories:
    truth: dict[int, tuple[float, float]] = {}  # time_ms -> (lat, lon)
    depth: dict[int, float] = {}
    estimate: dict[int, tuple[float, float]] = {}
    actuators: dict[int, tuple[int, int, tuple[float, ...]]] = {}
    for _, msg in read_tlog(tlog_path):
        msg_id = msg.get_msgId()
        if msg_id == mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION:
            truth.setdefault(int(msg.time_usec) // 1000, (msg.lat / 1e7, msg.lon / 1e7))
            depth.setdefault(int(msg.time_usec) // 1000, -msg.alt / 1e3)
        elif msg_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT and msg.get_srcSystem() == sysid:
            estimate.setdefault(int(msg.time_boot_ms), (msg.lat / 1e7, msg.lon / 1e7))
        elif msg_id == mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS and msg.get_srcSystem() == sysid:
            counter = int(msg.controls[15])
            actuators.setdefault(counter, (counter, int(msg.time_usec), tuple(float(c) for c in msg.controls[:3])))

    def to_en(points: dict[int, tuple[float, float]], keys: list[int]) -> np.ndarray:
        if not keys:
            return np.zeros((0, 2))
        lat = np.array([points[k][0] for k in keys])
        lon = np.array([points[k][1] for k in keys])
        east, north = bathy.to_local(lat, lon)
        return np.column_stack([np.asarray(east, float), np.asarray(north, float)])

    t_keys = sorted(truth)
    e_keys = sorted(k for k in estimate if k in truth)
    return Trajectories(
        truth_time_s=np.array(t_keys, float) / 1e3,
        truth_en_m=to_en(truth, t_keys),
        truth_depth_m=np.array([depth[k] for k in t_keys], float),
        estimate_time_s=np.array(e_keys, float) / 1e3,
        estimate_en_m=to_en(estimate, e_keys),
        truth_at_estimate_en_m=to_en(truth, e_keys),
        actuator_frames=[actuators[k] for k in sorted(actuators)],
    )


@dataclass(frozen=True, kw_only=True)
class RunResult:
    """What ``autopilot.report.plot_run`` and the summary need (the LoopResult shape)."""

    time_s: np.ndarray
    truth_en_m: np.ndarray  # the full true trajectory (every frame)
    estimate_en_m: np.ndarray  # the estimate samples
    snapshots: list = field(default_factory=list)  # no particle snapshots over MAVLink
    rmse_m: float
    final_error_m: float
    max_error_m: float
    path_length_m: float
    final_truth_en_m: tuple[float, float]
    arrival_time_s: float | None
    grounded: bool  # the truth went over land, off the map or into the seafloor


def evaluate(traj: Trajectories, bathy: BathymetryMap, *, until_s: float | None, start_s: float = 0.0) -> RunResult:
    """Errors of the estimate against the truth of the same frames, over [start_s, until_s]."""
    end = math.inf if until_s is None else until_s
    sel_e = (traj.estimate_time_s >= start_s) & (traj.estimate_time_s <= end)
    err = np.hypot(*(traj.estimate_en_m[sel_e] - traj.truth_at_estimate_en_m[sel_e]).T) if sel_e.any() else np.zeros(0)
    sel_t = (traj.truth_time_s >= start_s) & (traj.truth_time_s <= end)
    truth = traj.truth_en_m[sel_t]
    steps = np.diff(truth, axis=0)
    floor = bathy.depth_at(truth[:, 0], truth[:, 1]) if len(truth) else np.zeros(0)
    with np.errstate(invalid="ignore"):
        grounded = bool((~np.isfinite(floor) | (floor <= traj.truth_depth_m[sel_t])).any())
    return RunResult(
        time_s=traj.truth_time_s[sel_t],
        truth_en_m=truth,
        estimate_en_m=traj.estimate_en_m[sel_e],
        rmse_m=float(np.sqrt(np.mean(err**2))) if err.size else math.nan,
        final_error_m=float(err[-1]) if err.size else math.nan,
        max_error_m=float(err.max()) if err.size else math.nan,
        path_length_m=float(np.hypot(steps[:, 0], steps[:, 1]).sum()) if len(steps) else 0.0,
        final_truth_en_m=(float(truth[-1, 0]), float(truth[-1, 1])) if len(truth) else (math.nan, math.nan),
        arrival_time_s=until_s,
        grounded=grounded,
    )


def write_results(out_dir: Path, rows: list[dict]) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "results.json"
    path.write_text(json.dumps(rows, indent=2) + "\n")
    return path
