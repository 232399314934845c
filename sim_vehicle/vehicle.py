"""The simulated LAUV: ground-truth dynamics plus sensors, exchanging the vehicle I/O records.

``SimulatedLauv.step(cmd, dt_s)`` holds the :class:`ActuatorCommand` for ``dt_s`` seconds, advances
:func:`sim_vehicle.dynamics.step`, then samples every sensor at the new simulation time and
returns a :class:`SensorSample`. Which dynamic terms are simulated is set by ``params``
(:class:`LauvParams`; see :mod:`sim_vehicle.dynamics`), the sensor models are in
:mod:`sim_vehicle.sensors`.

IMU timing. The accelerometer and gyro values in a sample returned by ``step`` are the MEAN body
acceleration and yaw rate over the step just simulated, ``(nu_{k+1} - nu_k) / dt`` and
``(theta_{k+1} - theta_k) / dt``, plus the eq. 12 noise: what a strapdown IMU's delta-velocity /
delta-angle output divided by its interval gives. Noise-free, integrating them with the same dt
(``u += a_u dt``, ``theta += g dt``) reproduces the true velocities and heading exactly, which is
what "a sample covering the last dt" should mean for the dead reckoning of the paper's eq. 10-11.
The gyro mean is taken from the wrapped heading change, so it is valid while |r| dt < pi.
``sample()`` (no step) instead reports the instantaneous derivative at the current state under the
last command held (zero command before the first step).

Pure and deterministic: no I/O, no clock, all randomness from the injected generator; the same
seed and commands give the same samples.
"""

from __future__ import annotations

import math

import numpy as np

from mission.bathymetry import BathymetryMap
from mission.vehicle_interface import ActuatorCommand, SensorSample
from sim_vehicle import dynamics
from sim_vehicle.dynamics import LauvParams, LauvState
from sim_vehicle.sensors import (
    DepthSensorParams,
    GpsParams,
    ImuNoise,
    SonarParams,
    depth_reading_m,
    gps_fix,
    imu_reading,
    sonar_range_m,
)

_TWO_PI = 2.0 * math.pi


class SimulatedLauv:
    """One simulated vehicle on a bathymetry map, stepped in simulation time.

    ``bathymetry`` is the TRUE seafloor its sonar and GPS use: give it a world
    (:mod:`sim_vehicle.world`) rather than the autopilot's own map to avoid an inverse crime.
    """

    def __init__(
        self,
        bathymetry: BathymetryMap,
        *,
        initial_state: LauvState,
        rng: np.random.Generator,
        params: LauvParams | None = None,
        imu: ImuNoise | None = None,
        sonar: SonarParams | None = None,
        depth_sensor: DepthSensorParams | None = None,
        gps: GpsParams | None = None,
        current_east_m_s: float = 0.0,
        current_north_m_s: float = 0.0,
        initial_time_s: float = 0.0,
    ) -> None:
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        if not isinstance(initial_state, LauvState):
            raise ValueError(f"initial_state must be a LauvState, got {type(initial_state).__name__}")
        for name, value in (
            ("current_east_m_s", current_east_m_s),
            ("current_north_m_s", current_north_m_s),
            ("initial_time_s", initial_time_s),
        ):
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value!r}")
        self._map = bathymetry
        self._rng = rng
        self._params = params if params is not None else LauvParams()
        self._imu = imu if imu is not None else ImuNoise()
        self._sonar = sonar if sonar is not None else SonarParams()
        self._depth_sensor = depth_sensor if depth_sensor is not None else DepthSensorParams()
        self._gps = gps if gps is not None else GpsParams()
        self._current = (float(current_east_m_s), float(current_north_m_s))
        self._state = initial_state
        self._time_s = float(initial_time_s)
        # Zero-order hold of the actuators: before any command, no thrust and no torque.
        self._last_cmd = ActuatorCommand(thrust_n=0.0, yaw_torque_n_m=0.0, depth_cmd_m=initial_state.depth_m)

    # --- read-only views -----------------------------------------------------------------------
    @property
    def state(self) -> LauvState:
        """Ground truth (for recording and evaluation; an autopilot must not read it)."""
        return self._state

    @property
    def time_s(self) -> float:
        return self._time_s

    @property
    def params(self) -> LauvParams:
        return self._params

    @property
    def current_m_s(self) -> tuple[float, float]:
        """The water current (east, north) in m/s."""
        return self._current

    # --- simulation ----------------------------------------------------------------------------
    def step(self, cmd: ActuatorCommand, dt_s: float) -> SensorSample:
        """Hold ``cmd`` for ``dt_s`` seconds, then sample the sensors at the new time."""
        before = self._state
        after, _ = dynamics.step(
            before,
            cmd.thrust_n,
            cmd.yaw_torque_n_m,
            cmd.depth_cmd_m,
            dt_s,
            self._params,
            self._current[0],
            self._current[1],
        )
        self._state = after
        self._time_s += dt_s
        self._last_cmd = cmd
        inv_dt = 1.0 / dt_s
        return self._measure(
            (after.u_m_s - before.u_m_s) * inv_dt,
            (after.v_m_s - before.v_m_s) * inv_dt,
            math.remainder(after.theta_rad - before.theta_rad, _TWO_PI) * inv_dt,
        )

    def sample(self) -> SensorSample:
        """A sample at the current state and time without stepping (e.g. the initial sample)."""
        cmd = self._last_cmd
        du, dv, _ = dynamics.nu_dot(self._state, cmd.thrust_n, cmd.yaw_torque_n_m, self._params)
        return self._measure(du, dv, self._state.r_rad_s)

    def _measure(self, accel_u_m_s2: float, accel_v_m_s2: float, r_rad_s: float) -> SensorSample:
        # Fixed draw order (IMU, depth, sonar, GPS) so a seed fixes the whole sample sequence.
        st = self._state
        rng = self._rng
        a_u, a_v, g = imu_reading(accel_u_m_s2, accel_v_m_s2, r_rad_s, self._imu, rng)
        depth = depth_reading_m(st.depth_m, self._depth_sensor, rng)
        sonar = sonar_range_m(self._map, st.east_m, st.north_m, st.depth_m, self._sonar, rng)
        fix = gps_fix(self._map, st.east_m, st.north_m, st.depth_m, self._gps, rng)
        return SensorSample(
            time_s=self._time_s,
            accel_u_m_s2=a_u,
            accel_v_m_s2=a_v,
            gyro_r_rad_s=g,
            depth_m=depth,
            sonar_range_m=sonar,
            gps=fix,
        )
