"""One closed loop in one process: simulator -> sensors -> localizer -> guidance -> control -> simulator.

The loop exchanges only ``SensorSample`` and ``ActuatorCommand`` records between the simulated
vehicle and the autopilot, the same records a MAVLink link carries in SITL. Ground truth is read
from the simulator only to *record* the run for evaluation; the autopilot never receives it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from autopilot.core import AutopilotConfig, AutopilotCore, ImuCalibration
from mission.vehicle_interface import ActuatorCommand
from mission.bathymetry import BathymetryMap
from sim_vehicle.dynamics import LauvParams, LauvState
from sim_vehicle.sensors import CompassParams, ImuNoise, SonarParams, compass_theta_rad
from sim_vehicle.vehicle import SimulatedLauv


@dataclass(frozen=True, kw_only=True)
class LoopSettings:
    dt_s: float = 0.1
    max_time_s: float = 600.0
    snapshot_times_s: tuple[float, ...] = ()
    record_every: int = 1  # keep every n-th sample of the trajectory (all metrics use every sample)
    # Before the run the vehicle rests this long at its start while the autopilot averages the
    # IMU (bias alignment); not part of the run's time or metrics. 0 = no calibration.
    calibration_s: float = 0.0
    sonar: SonarParams = field(default_factory=SonarParams)
    imu: ImuNoise = field(default_factory=ImuNoise)
    vehicle: LauvParams = field(default_factory=LauvParams)
    compass: CompassParams = field(default_factory=CompassParams)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt_s) and self.dt_s > 0):
            raise ValueError(f"dt_s must be positive, got {self.dt_s}")
        if not (math.isfinite(self.max_time_s) and self.max_time_s > 0):
            raise ValueError(f"max_time_s must be positive, got {self.max_time_s}")
        if self.record_every < 1:
            raise ValueError(f"record_every must be >= 1, got {self.record_every}")


@dataclass(frozen=True, kw_only=True)
class LoopResult:
    time_s: np.ndarray  # [K]
    truth_en_m: np.ndarray  # [K, 2]
    estimate_en_m: np.ndarray  # [K, 2]
    spread_m: np.ndarray  # [K]
    covariance_en_m2: np.ndarray  # [K, 2, 2], the filter's reported position covariance
    localised: np.ndarray  # [K] bool
    snapshots: list[tuple[float, np.ndarray]]  # (time_s, particle east/north [M, 2])
    rmse_m: float
    final_error_m: float
    max_error_m: float
    path_length_m: float
    route_finished: bool  # the follower finished the route (arrived, or gave up: ``arrival_missed``)
    grounded: bool  # truth went over land / off the map / into the seafloor
    duration_s: float
    final_truth_en_m: tuple[float, float]
    closest_to_goal_m: float  # closest approach of the truth to the last waypoint
    # Fraction of estimates (every sample) whose true error lies inside the reported 95 % ellipse
    # (Mahalanobis distance <= CONSISTENCY_MAHALANOBIS); a consistent filter scores ~0.95.
    consistency: float = math.nan
    heading_truth_rad: np.ndarray | None = None  # [K] true heading, for the bound
    speed_truth_uv_m_s: np.ndarray | None = None  # [K, 2] true body velocities
    sonar_valid: np.ndarray | None = None  # [K] a sonar return was in the recorded sample
    crlb_sigma_m: np.ndarray | None = None  # [K] posterior CRLB on the position error (evaluation)
    crlb_rmse_m: float = math.nan  # the bound's RMSE over every sample of the run
    # The follower's final approach (autopilot.guidance): go-arounds flown, whether it gave up
    # (finished outside the acceptance radius), and the estimate's distance to the last waypoint
    # when it finished (NaN if it did not).
    go_arounds: int = 0
    arrival_missed: bool = False
    arrival_distance_m: float = math.nan


# sqrt of the chi-square(2) 95 % quantile (5.991): the reported 95 % ellipse in 2-D.
CONSISTENCY_MAHALANOBIS = math.sqrt(5.991464547107979)


def inside_ellipse(error_en_m, covariance_en_m2, *, mahalanobis: float = CONSISTENCY_MAHALANOBIS) -> np.ndarray:
    """True where the error e (..., 2) satisfies e' P^-1 e <= mahalanobis^2 (P (..., 2, 2)).

    Written out for 2x2 so that a singular P (a collapsed cloud) counts as outside unless the
    error is exactly zero, instead of raising.
    """
    e = np.asarray(error_en_m, float)
    p = np.asarray(covariance_en_m2, float)
    a, b, d = p[..., 0, 0], p[..., 0, 1], p[..., 1, 1]
    det = a * d - b * b
    x, y = e[..., 0], e[..., 1]
    q = d * x * x - 2.0 * b * x * y + a * y * y  # e' adj(P) e
    with np.errstate(divide="ignore", invalid="ignore"):
        m2 = np.where(det > 0, q / det, np.where(q == 0, 0.0, np.inf))
    return m2 <= mahalanobis * mahalanobis


def run_closed_loop(
    bathymetry: BathymetryMap,
    waypoints_en_m: np.ndarray,
    *,
    start_theta_rad: float,
    config: AutopilotConfig,
    settings: LoopSettings,
    seed: int,
    world: BathymetryMap | None = None,
) -> LoopResult:
    """Fly ``waypoints_en_m`` from its first point; return the recorded run and its error metrics.

    ``world`` is the simulated seafloor (:func:`sim_vehicle.world.make_world`), the truth the
    sonar measures and the vehicle can run into; None = the map itself (a perfect survey). The
    autopilot is given ``bathymetry`` only.
    """
    world = bathymetry if world is None else world
    # spawn(3)[:2] are spawn(2)'s children: adding the compass stream kept the other two.
    sim_seq, ap_seq, compass_seq = np.random.SeedSequence(seed).spawn(3)
    compass_rng = np.random.default_rng(compass_seq)
    start = np.asarray(waypoints_en_m, float)[0]
    initial = LauvState(
        east_m=float(start[0]),
        north_m=float(start[1]),
        theta_rad=start_theta_rad,
        u_m_s=0.0,
        v_m_s=0.0,
        r_rad_s=0.0,
        depth_m=config.vehicle_depth_m,
    )
    sim = SimulatedLauv(
        world,
        initial_state=initial,
        rng=np.random.default_rng(sim_seq),
        params=settings.vehicle,
        sonar=settings.sonar,
        imu=settings.imu,
    )
    core = AutopilotCore(config, bathymetry, np.random.default_rng(ap_seq))
    # The known initial pose of the paper (a GPS fix before the dive); not the running truth.
    core.initialise(east_m=float(start[0]), north_m=float(start[1]), theta_rad=start_theta_rad)
    dt = settings.dt_s
    if settings.calibration_s > 0:
        cal = ImuCalibration()
        rest = ActuatorCommand(thrust_n=0.0, yaw_torque_n_m=0.0, depth_cmd_m=config.vehicle_depth_m)
        for _ in range(int(round(settings.calibration_s / dt))):
            cal.add(sim.step(rest, dt))
        core.apply_calibration(cal, east_m=float(start[0]), north_m=float(start[1]), theta_rad=start_theta_rad)
    t0 = sim.time_s
    core.set_route(waypoints_en_m)

    n_max = int(math.ceil(settings.max_time_s / dt))
    min_floor_m = config.vehicle_depth_m  # truth below this seafloor depth = collision
    snap_times = sorted(settings.snapshot_times_s)
    snapshots: list[tuple[float, np.ndarray]] = []

    times, truth, est_en, spread, loc, covs, heads, uvs, sonar_ok = [], [], [], [], [], [], [], [], []
    n_inside = 0
    sq_err_sum = 0.0
    max_err = 0.0
    n_err = 0
    path_len = 0.0
    grounded = False
    prev = (initial.east_m, initial.north_m)
    err = 0.0
    goal = np.asarray(waypoints_en_m, float)[-1]
    closest = math.hypot(initial.east_m - goal[0], initial.north_m - goal[1])

    def record(t: float, st, est, sonar_valid: bool) -> None:
        times.append(t)
        truth.append((st.east_m, st.north_m))
        est_en.append((est.east_m, est.north_m))
        spread.append(est.spread_m)
        loc.append(est.localised)
        covs.append(est.covariance_en_m2)
        heads.append(st.theta_rad)
        uvs.append((st.u_m_s, st.v_m_s))
        sonar_ok.append(sonar_valid)

    est = core.estimate()
    record(0.0, sim.state, est, False)
    cmd = core.command(0.0)
    for k in range(1, n_max + 1):
        sample = sim.step(cmd, dt)
        compass = compass_theta_rad(sim.state.theta_rad, settings.compass, compass_rng)
        cmd = core.step(sample, dt, compass_theta_rad=compass)
        st = sim.state
        est = core.estimate()
        err_e, err_n = est.east_m - st.east_m, est.north_m - st.north_m
        err = math.hypot(err_e, err_n)
        n_inside += bool(inside_ellipse((err_e, err_n), est.covariance_en_m2))
        sq_err_sum += err * err
        n_err += 1
        max_err = max(max_err, err)
        path_len += math.hypot(st.east_m - prev[0], st.north_m - prev[1])
        prev = (st.east_m, st.north_m)
        closest = min(closest, math.hypot(st.east_m - goal[0], st.north_m - goal[1]))
        t = sample.time_s - t0
        if k % settings.record_every == 0:
            record(t, st, est, math.isfinite(sample.sonar_range_m))
        while snap_times and t >= snap_times[0]:
            snap_times.pop(0)
            p = core.filter.particles
            snapshots.append((t, p[:2].T.astype(np.float32)))
        floor = float(world.depth_at(st.east_m, st.north_m))
        if not math.isfinite(floor) or floor < min_floor_m:
            grounded = True
            break
        if core.route_finished:
            break
    if times[-1] != t:
        record(t, st, est, math.isfinite(sample.sonar_range_m))
    g = core.last_guidance
    return LoopResult(
        time_s=np.asarray(times),
        truth_en_m=np.asarray(truth),
        estimate_en_m=np.asarray(est_en),
        spread_m=np.asarray(spread),
        covariance_en_m2=np.asarray(covs).reshape(-1, 2, 2),
        localised=np.asarray(loc, bool),
        snapshots=snapshots,
        rmse_m=math.sqrt(sq_err_sum / max(n_err, 1)),
        final_error_m=err,
        max_error_m=max_err,
        path_length_m=path_len,
        route_finished=core.route_finished,
        grounded=grounded,
        duration_s=t,
        final_truth_en_m=(st.east_m, st.north_m),
        closest_to_goal_m=closest,
        consistency=n_inside / max(n_err, 1),
        heading_truth_rad=np.asarray(heads),
        speed_truth_uv_m_s=np.asarray(uvs).reshape(-1, 2),
        sonar_valid=np.asarray(sonar_ok, bool),
        go_arounds=g.go_arounds if g is not None else 0,
        arrival_missed=bool(g is not None and g.arrival_missed),
        arrival_distance_m=g.arrival_distance_m if g is not None else math.nan,
    )
