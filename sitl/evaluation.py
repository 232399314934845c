"""Truth vs estimate from the autopilot's tlog, and the report ``lauv-reproduce`` writes.

The tlog holds every packet in and out of the autopilot, so after a run it has both sides:

- the ground truth: HIL_STATE_QUATERNION as received from the simulator (one per frame; it is
  logged, never used by the autopilot);
- the estimate: GLOBAL_POSITION_INT as sent to the ground stations (stamped with the
  simulation time of the frame it was computed on, ``time_boot_ms``);
- the estimate with the filter's position covariance: LOCAL_POSITION_NED_COV (``time_usec`` =
  the simulation time of its frame; x = north, y = east from the map's local origin).

All are keyed by simulation time, so an estimate is compared with the truth of the very frame
it was computed from (no interpolation). Duplicates (retransmitted frames, the same message sent
to several peers) are removed by time.

Beyond the errors (:func:`evaluate`):

- :func:`consistency`: the fraction of LOCAL_POSITION_NED_COV estimates whose true error lies
  inside their reported 95 % ellipse (``experiments.closed_loop.inside_ellipse``; ~0.95 for a
  consistent filter), NaN with a warning when the tlog has none;
- :func:`crlb_rmse_m`: the posterior Cramer-Rao bound (``autopilot.crlb.posterior_crlb``) along
  the flown true track, with the simulator's noise: what the filter's rmse_m can be set against;
- grounding is decided against the world the simulator flew (``evaluate(world=...)``), which is
  not the map when it has an error field (``sitl.mission.simulated_world``).
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from experiments.closed_loop import inside_ellipse
from autopilot.crlb import CrlbParams, posterior_crlb
from autopilot.service.tlog import read_tlog
from mission.bathymetry import BathymetryMap
from mission.flight_profile import TABLE1_SAMPLE_TIME_S
from mission import hil_codec
from sim_vehicle.lockstep import MAG_SIGMA_GAUSS
from sim_vehicle.sensors import GpsParams, ImuNoise, SonarParams

log = logging.getLogger(__name__)



@dataclass(frozen=True)
class Trajectories:
    truth_time_s: np.ndarray  # [N]
    truth_en_m: np.ndarray  # [N, 2]
    truth_depth_m: np.ndarray  # [N]
    estimate_time_s: np.ndarray  # [K]
    estimate_en_m: np.ndarray  # [K, 2]
    truth_at_estimate_en_m: np.ndarray  # [K, 2], the truth of the same frame
    actuator_frames: list[tuple[int, int, tuple[float, ...]]]  # (counter, time_usec, controls 0..2)
    truth_theta_rad: np.ndarray  # [N] true heading (from east, counter-clockwise)
    truth_uv_m_s: np.ndarray  # [N, 2] true body surge/sway over ground
    # LOCAL_POSITION_NED_COV as sent (C samples; C = 0 if the autopilot does not send it).
    cov_time_s: np.ndarray  # [C]
    cov_estimate_en_m: np.ndarray  # [C, 2]
    cov_en_m2: np.ndarray  # [C, 2, 2] the filter's position covariance, east/north
    truth_at_cov_en_m: np.ndarray  # [C, 2] the truth of the same frame


def _heading_and_body_velocity(msg) -> tuple[float, float, float]:
    """(theta, u, v) of a HIL_STATE_QUATERNION: the yaw of its quaternion as the paper's heading,
    its ground velocity (vx north, vy east, cm/s) turned onto the body axes."""
    w, x, y, z = (float(q) for q in msg.attitude_quaternion)
    theta = hil_codec.theta_from_yaw_rad(math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))
    north, east = msg.vx / 100.0, msg.vy / 100.0
    c, s = math.cos(theta), math.sin(theta)
    return theta, c * east + s * north, -s * east + c * north


def _covariance_en(cov) -> np.ndarray | None:
    """The east/north block of LOCAL_POSITION_NED_COV.covariance (the upper triangle of the 9x9
    matrix over x = north, y = east, z, ...: [0] = xx, [1] = xy, [9] = yy); None if unknown
    (MAVLink: NaN in the first element)."""
    xx, xy, yy = float(cov[0]), float(cov[1]), float(cov[9])
    if not (math.isfinite(xx) and math.isfinite(xy) and math.isfinite(yy)):
        return None
    return np.array([[yy, xy], [xy, xx]])


def read_trajectories(tlog_path: Path, bathy: BathymetryMap, *, sysid: int = 1) -> Trajectories:
    truth: dict[int, tuple[float, float]] = {}  # time_ms -> (lat, lon)
    truth_us: dict[int, int] = {}  # time_usec -> the time_ms key of that frame
    depth: dict[int, float] = {}
    motion: dict[int, tuple[float, float, float]] = {}  # time_ms -> (theta, u, v)
    estimate: dict[int, tuple[float, float]] = {}
    covs: dict[int, tuple[float, float, np.ndarray]] = {}  # time_usec -> (east, north, P_en)
    actuators: dict[int, tuple[int, int, tuple[float, ...]]] = {}
    for _, msg in read_tlog(tlog_path):
        msg_id = msg.get_msgId()
        if msg_id == mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION:
            key = int(msg.time_usec) // 1000
            if key not in truth:
                truth[key] = (msg.lat / 1e7, msg.lon / 1e7)
                depth[key] = -msg.alt / 1e3
                motion[key] = _heading_and_body_velocity(msg)
                truth_us[int(msg.time_usec)] = key
        elif msg_id == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED_COV and msg.get_srcSystem() == sysid:
            p = _covariance_en(msg.covariance)
            if p is not None and int(msg.time_usec) not in covs:
                covs[int(msg.time_usec)] = (float(msg.y), float(msg.x), p)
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
    c_keys = sorted(k for k in covs if k in truth_us)  # the truth of the very frame
    return Trajectories(
        truth_time_s=np.array(t_keys, float) / 1e3,
        truth_en_m=to_en(truth, t_keys),
        truth_depth_m=np.array([depth[k] for k in t_keys], float),
        estimate_time_s=np.array(e_keys, float) / 1e3,
        estimate_en_m=to_en(estimate, e_keys),
        truth_at_estimate_en_m=to_en(truth, e_keys),
        actuator_frames=[actuators[k] for k in sorted(actuators)],
        truth_theta_rad=np.array([motion[k][0] for k in t_keys], float),
        truth_uv_m_s=np.array([motion[k][1:] for k in t_keys], float).reshape(-1, 2),
        cov_time_s=np.array(c_keys, float) / 1e6,
        cov_estimate_en_m=np.array([covs[k][:2] for k in c_keys], float).reshape(-1, 2),
        cov_en_m2=np.array([covs[k][2] for k in c_keys], float).reshape(-1, 2, 2),
        truth_at_cov_en_m=to_en(truth, [truth_us[k] for k in c_keys]),
    )


@dataclass(frozen=True, kw_only=True)
class RunResult:
    """What ``experiments.report.plot_run`` and the summary need (the LoopResult shape)."""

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


def evaluate(traj: Trajectories, bathy: BathymetryMap, *, until_s: float | None, start_s: float = 0.0,
             world: BathymetryMap | None = None) -> RunResult:
    """Errors of the estimate against the truth of the same frames, over [start_s, until_s].

    ``world`` is the seafloor the simulator flew (None: the map itself): the truth is grounded
    where it went below that floor, over its land or off it."""
    seafloor = bathy if world is None else world
    end = math.inf if until_s is None else until_s
    sel_e = (traj.estimate_time_s >= start_s) & (traj.estimate_time_s <= end)
    err = np.hypot(*(traj.estimate_en_m[sel_e] - traj.truth_at_estimate_en_m[sel_e]).T) if sel_e.any() else np.zeros(0)
    sel_t = (traj.truth_time_s >= start_s) & (traj.truth_time_s <= end)
    truth = traj.truth_en_m[sel_t]
    steps = np.diff(truth, axis=0)
    floor = seafloor.depth_at(truth[:, 0], truth[:, 1]) if len(truth) else np.zeros(0)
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


def consistency(traj: Trajectories, *, start_s: float = 0.0, until_s: float | None = None) -> float:
    """Fraction of the covariance-carrying estimates in [start_s, until_s] whose true error lies
    inside their reported 95 % ellipse; NaN (with a warning) when there are none."""
    end = math.inf if until_s is None else until_s
    sel = (traj.cov_time_s >= start_s) & (traj.cov_time_s <= end)
    if not sel.any():
        where = "during the flight" if traj.cov_time_s.size else "at all"
        log.warning("the tlog has no LOCAL_POSITION_NED_COV from the autopilot %s: consistency is NaN", where)
        return math.nan
    error = traj.cov_estimate_en_m[sel] - traj.truth_at_cov_en_m[sel]
    return float(np.mean(inside_ellipse(error, traj.cov_en_m2[sel])))


def simulator_crlb_params(*, map_sigma_m: float, rest_samples: int, compass: bool = False) -> CrlbParams:
    """The simulator's noise as densities: Table 1's per-sample sigmas at its 50 Hz x sqrt(0.02 s)
    (lauv-sim scales the per-sample sigmas for its --dt so that these stay the same), the sonar's
    sigma, and the world's departure from the map as the map error. ``compass``: the
    magnetometer's heading every frame too (lauv-sim always sends it; count it where the
    autopilot's filter fuses it, as lauv-reproduce does, so the bound is of the same sensors).

    The prior is what ``rest_samples`` frames at rest at the surface tell (the vehicle floats
    still from boot until the goal): the GPS and the magnetometer averaged over them, a known
    zero speed. Fewer would make the bound exceed what the autopilot, which averages them, can
    reach; it is then no bound.
    """
    imu, sonar = ImuNoise(), SonarParams()
    n = max(int(rest_samples), 1)
    compass_sigma_rad = MAG_SIGMA_GAUSS / hil_codec.EARTH_FIELD_HORIZONTAL_GAUSS  # small-angle, per sample
    return CrlbParams(
        accel_density_m_s2_rthz=imu.accel_sigma_m_s2 * math.sqrt(TABLE1_SAMPLE_TIME_S),
        gyro_density_rad_s_rthz=imu.gyro_sigma_rad_s * math.sqrt(TABLE1_SAMPLE_TIME_S),
        sonar_sigma_m=sonar.sigma_m,
        map_sigma_m=float(map_sigma_m),
        compass_sigma_rad=compass_sigma_rad if compass else 0.0,
        init_sigma_east_m=GpsParams().sigma_m / math.sqrt(n),
        init_sigma_north_m=GpsParams().sigma_m / math.sqrt(n),
        init_sigma_theta_rad=compass_sigma_rad / math.sqrt(n),
        init_sigma_u_m_s=0.0,
        init_sigma_v_m_s=0.0,
    )


def crlb_rmse_m(traj: Trajectories, bathy: BathymetryMap, *, map_sigma_m: float, start_s: float = 0.0,
                until_s: float | None = None, compass: bool = False) -> float:
    """The posterior CRLB's position RMSE along the true track in [start_s, until_s] on the
    autopilot's map (autopilot.crlb: a lower bound for a filter of the IMU, the sonar and, with
    ``compass``, the magnetometer flying that track); NaN without truth. The frames before
    ``start_s`` are the rest at the surface (the prior)."""
    end = math.inf if until_s is None else until_s
    sel = (traj.truth_time_s >= start_s) & (traj.truth_time_s <= end)
    if not sel.any():
        return math.nan
    params = simulator_crlb_params(map_sigma_m=map_sigma_m, rest_samples=int((traj.truth_time_s < start_s).sum()),
                                   compass=compass)
    track = posterior_crlb(
        traj.truth_time_s[sel], traj.truth_en_m[sel, 0], traj.truth_en_m[sel, 1], traj.truth_theta_rad[sel],
        traj.truth_uv_m_s[sel, 0], traj.truth_uv_m_s[sel, 1], bathy, params,
    )
    return track.rmse_m


def write_results(out_dir: Path, rows: list[dict]) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "results.json"
    path.write_text(json.dumps(rows, indent=2) + "\n")
    return path
