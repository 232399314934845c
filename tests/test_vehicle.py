"""SimulatedLauv: determinism, time keeping, IMU-over-the-step semantics, sensors in the loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mission.bathymetry import BathymetryMap
from mission.geodesy import Georeference
from mission.vehicle_interface import ActuatorCommand, SensorSample
from sim_vehicle.dynamics import LauvParams, LauvState
from sim_vehicle.sensors import DepthSensorParams, GpsParams, ImuNoise, SonarParams
from sim_vehicle.vehicle import SimulatedLauv

QUIET_IMU = ImuNoise(accel_bias_m_s2=0.0, accel_sigma_m_s2=0.0, gyro_bias_rad_s=0.0, gyro_sigma_rad_s=0.0)


def sloped_map() -> BathymetryMap:
    """200 m x 200 m, 60 m deep at the west edge deepening 0.1 m per metre east."""
    east = np.arange(41) * 5.0
    depth = np.tile(60.0 + 0.1 * east, (41, 1))
    return BathymetryMap(depth_m=depth, cell_m=5.0, georef=Georeference.local_tangent(41.15, -8.75))


def start(**kw: float) -> LauvState:
    base = dict(east_m=50.0, north_m=100.0, theta_rad=0.3, u_m_s=0.0, v_m_s=0.0, r_rad_s=0.0, depth_m=20.0)
    base.update(kw)
    return LauvState(**base)


def make(seed: int = 0, **kw) -> SimulatedLauv:
    kw.setdefault("initial_state", start())
    return SimulatedLauv(sloped_map(), rng=np.random.default_rng(seed), **kw)


def cmds(n: int) -> list[ActuatorCommand]:
    # A varied but deterministic command sequence: accelerate, turn both ways, change depth.
    return [
        ActuatorCommand(
            thrust_n=8.0 + 2.0 * math.sin(0.05 * k),
            yaw_torque_n_m=1.5 * math.sin(0.02 * k),
            depth_cmd_m=20.0 + 5.0 * math.sin(0.01 * k),
        )
        for k in range(n)
    ]


def run(sim: SimulatedLauv, commands: list[ActuatorCommand], dt_s: float = 0.1) -> list[SensorSample]:
    return [sim.step(c, dt_s) for c in commands]


def test_same_seed_same_samples_different_seed_different():
    commands = cmds(300)
    a = run(make(seed=42), commands)
    b = run(make(seed=42), commands)
    c = run(make(seed=43), commands)
    # repr compares floats exactly and treats NaN fields alike.
    assert [repr(s) for s in a] == [repr(s) for s in b]
    assert all(repr(x) != repr(y) for x, y in zip(a, c))
    assert all(math.isfinite(s.sonar_range_m) for s in a)


def test_time_is_absolute_simulation_time():
    sim = make(initial_time_s=100.0)
    assert sim.sample().time_s == 100.0
    cmd = ActuatorCommand(thrust_n=5.0, yaw_torque_n_m=0.0, depth_cmd_m=20.0)
    times = [sim.step(cmd, dt).time_s for dt in (0.1, 0.5, 1.0)]
    assert times == pytest.approx([100.1, 100.6, 101.6], abs=1e-12)
    assert sim.time_s == pytest.approx(101.6, abs=1e-12)


def test_sample_does_not_advance_time_or_state():
    sim = make()
    s0, t0 = sim.state, sim.time_s
    first = sim.sample()
    second = sim.sample()
    assert sim.state == s0 and sim.time_s == t0 == first.time_s
    assert first != second  # fresh noise each time


def test_noiseless_imu_integrates_back_to_the_truth():
    """The step's IMU values are the means over the step: u += a_u dt reproduces u exactly."""
    dt = 0.1
    sim = make(imu=QUIET_IMU)
    u, v, theta = sim.state.u_m_s, sim.state.v_m_s, sim.state.theta_rad
    for cmd in cmds(600):
        s = sim.step(cmd, dt)
        u += s.accel_u_m_s2 * dt
        v += s.accel_v_m_s2 * dt
        theta += s.gyro_r_rad_s * dt
    truth = sim.state
    assert u == pytest.approx(truth.u_m_s, abs=1e-9)
    assert v == pytest.approx(truth.v_m_s, abs=1e-9)
    assert math.remainder(theta - truth.theta_rad, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_initial_sample_reports_the_instantaneous_derivative():
    sim = make(imu=QUIET_IMU, initial_state=start(u_m_s=1.0, r_rad_s=0.1))
    s = sim.sample()
    # Zero command held before the first step: surge decelerates by the damping alone.
    assert s.accel_u_m_s2 == pytest.approx((-2.4 - 2.4) / 19.0 + 34.0 * 0.0 * 0.1 / 19.0, rel=1e-12)
    assert s.gyro_r_rad_s == 0.1


def test_stationary_vehicle_imu_statistics():
    sim = make(seed=5)
    hold = ActuatorCommand(thrust_n=0.0, yaw_torque_n_m=0.0, depth_cmd_m=20.0)
    samples = [sim.step(hold, 0.1) for _ in range(100_000)]
    assert sim.state == start()  # truly stationary
    n = len(samples)
    for values, mean, sigma in (
        (np.array([s.accel_u_m_s2 for s in samples]), 0.01, 0.001),
        (np.array([s.accel_v_m_s2 for s in samples]), 0.01, 0.001),
        (np.array([s.gyro_r_rad_s for s in samples]), 0.01, 0.1),
        (np.array([s.depth_m for s in samples]), 20.0, 0.02),
        (np.array([s.sonar_range_m for s in samples]) - (65.0 - 20.0), 0.01, 0.2),
    ):
        assert abs(values.mean() - mean) < 4 * sigma / math.sqrt(n)
        assert values.std(ddof=1) == pytest.approx(sigma, rel=0.02)


def test_sonar_sees_the_terrain_under_the_true_position():
    sim = make(sonar=SonarParams(bias_m=0.0, sigma_m=0.0), initial_state=start(theta_rad=0.0, u_m_s=1.5))
    for _ in range(200):
        s = sim.step(ActuatorCommand(thrust_n=10.0, yaw_torque_n_m=0.0, depth_cmd_m=20.0), 0.1)
        st = sim.state
        assert s.sonar_range_m == pytest.approx(60.0 + 0.1 * st.east_m - st.depth_m, abs=1e-9)
    assert sim.state.east_m > 50.0 + 250.0 * 0.1 * 1.0  # it moved east over the slope


def test_sonar_goes_quiet_off_the_map():
    sim = make(initial_state=start(east_m=195.0, theta_rad=0.0, u_m_s=1.6))
    fwd = ActuatorCommand(thrust_n=10.0, yaw_torque_n_m=0.0, depth_cmd_m=20.0)
    seen = []
    for _ in range(20):
        sample = sim.step(fwd, 0.5)
        seen.append((sim.state.east_m, sample.sonar_range_m))
    assert math.isfinite(seen[0][1])
    assert all(math.isnan(z) == (east > 200.0) for east, z in seen)
    assert seen[-1][0] > 200.0


def test_gps_only_while_at_the_surface():
    sim = make(initial_state=start(depth_m=0.0))
    assert sim.sample().gps is not None
    dive = ActuatorCommand(thrust_n=5.0, yaw_torque_n_m=0.0, depth_cmd_m=10.0)
    samples = [sim.step(dive, 0.1) for _ in range(100)]
    with_fix = [s.gps is not None for s in samples]
    # 0.5 m/s descent: the antenna goes under after 1 s (0.5 m).
    assert all(with_fix[:9]) and not any(with_fix[11:])
    fix = samples[0].gps
    east, north = sim_map_local(fix.lat_deg, fix.lon_deg)
    assert math.hypot(east - 50.0, north - 100.0) < 10.0  # within a few 1.5 m sigmas
    deep = make(initial_state=start(depth_m=20.0), gps=GpsParams(sigma_m=0.5))
    assert deep.sample().gps is None


def sim_map_local(lat_deg: float, lon_deg: float) -> tuple[float, float]:
    e, n = sloped_map().to_local(lat_deg, lon_deg)
    return float(e), float(n)


def test_current_drifts_the_vehicle_but_not_the_imu():
    sim = make(current_east_m_s=0.2, imu=QUIET_IMU)
    hold = ActuatorCommand(thrust_n=0.0, yaw_torque_n_m=0.0, depth_cmd_m=20.0)
    samples = [sim.step(hold, 0.1) for _ in range(500)]
    assert sim.state.east_m == pytest.approx(50.0 + 0.2 * 50.0, rel=1e-9)
    assert sim.state.north_m == pytest.approx(100.0, abs=1e-12)
    # A constant current is invisible to the accelerometers.
    assert all(s.accel_u_m_s2 == 0.0 and s.accel_v_m_s2 == 0.0 for s in samples)
    assert sim.current_m_s == (0.2, 0.0)


def test_depth_sensor_tracks_the_depth_channel():
    sim = make(depth_sensor=DepthSensorParams(sigma_m=0.0), initial_state=start(depth_m=0.0))
    cmd = ActuatorCommand(thrust_n=5.0, yaw_torque_n_m=0.0, depth_cmd_m=20.0)
    samples, truth = [], []
    for _ in range(120):
        samples.append(sim.step(cmd, 1.0))
        truth.append(sim.state.depth_m)
    assert [s.depth_m for s in samples] == pytest.approx(truth, abs=1e-12)
    assert samples[-1].depth_m == pytest.approx(20.0, abs=1e-3)
    assert min(s.depth_m for s in samples) >= 0.0


def test_params_preset_changes_the_dynamics():
    turn = [ActuatorCommand(thrust_n=10.0, yaw_torque_n_m=3.0, depth_cmd_m=20.0)] * 300
    full = make(initial_state=start(u_m_s=1.6))
    paper = make(initial_state=start(u_m_s=1.6), params=LauvParams.paper())
    run(full, turn)
    run(paper, turn)
    assert paper.state.v_m_s == 0.0 and full.state.v_m_s < 0.0
    assert full.params.include_lift and not paper.params.include_lift


def test_invalid_inputs_rejected():
    sim = make()
    with pytest.raises(ValueError, match="dt_s"):
        sim.step(ActuatorCommand(thrust_n=1.0, yaw_torque_n_m=0.0, depth_cmd_m=20.0), -0.1)
    with pytest.raises(ValueError, match="NaN"):
        sim.step(ActuatorCommand(thrust_n=math.nan, yaw_torque_n_m=0.0, depth_cmd_m=20.0), 0.1)
    assert sim.time_s == 0.0 and sim.state == start()  # a rejected step changes nothing
    with pytest.raises(ValueError, match="rng"):
        SimulatedLauv(sloped_map(), initial_state=start(), rng=np.random.RandomState(0))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="current_east_m_s"):
        make(current_east_m_s=math.nan)
