"""The surface fix: GPS, compass and IMU averaged while the vehicle floats at rest.

At the surface the filter is (re)initialised from GPS. A single fix is only good to its
horizontal accuracy (1.5 m per axis in the simulator); a vehicle that is not moving can do much
better by averaging, and the same quiet interval calibrates the IMU: at rest the true body
accelerations and yaw rate are zero, so the mean readings are the sensor biases (the paper's
Table 1 biases are what makes dead reckoning drift quadratically).

The averager keeps running means since the vehicle came to rest. Its estimate of the position
has sigma = accuracy / sqrt(n), floored at ``accuracy_floor_m`` (real GPS errors are correlated
over minutes, so averaging cannot beat that); heading is the circular mean of the compass;
IMU biases are the Bayesian combination of the mean reading with a zero-mean prior of the
filter's own initial bias spread (so a noisy gyro averaged briefly does not inject a bias
estimate worse than none).

The fix is "complete" (a pre-arm condition) after ``settle_s`` of simulation time at rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, kw_only=True)
class SurfaceFixParams:
    settle_s: float = 10.0  # of fixes at rest before the surface fix counts as complete
    rest_after_thrust_s: float = 30.0  # zero command this long = at rest (the LAUV coasts ~8 s)
    accuracy_floor_m: float = 0.5
    max_window_s: float = 600.0  # older fixes stop being averaged in (a slow drift)

    def __post_init__(self) -> None:
        for name in ("settle_s", "rest_after_thrust_s", "accuracy_floor_m", "max_window_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class AveragedFix:
    east_m: float
    north_m: float
    sigma_m: float
    theta_rad: float  # NaN if no compass reading was averaged
    accel_u_mean_m_s2: float
    accel_v_mean_m_s2: float
    gyro_mean_rad_s: float
    accel_var_m2_s4: float  # sample variance per reading (for the bias posterior)
    gyro_var_rad2_s2: float
    n: int
    duration_s: float


class _Mean:
    """Running mean and variance (Welford)."""

    __slots__ = ("n", "mean", "m2")

    def __init__(self) -> None:
        self.n = 0
        self.mean = 0.0
        self.m2 = 0.0

    def add(self, x: float) -> None:
        self.n += 1
        d = x - self.mean
        self.mean += d / self.n
        self.m2 += d * (x - self.mean)

    @property
    def var(self) -> float:
        return self.m2 / (self.n - 1) if self.n > 1 else math.inf


class SurfaceFixAverager:
    """Running means of fixes, compass and IMU since the vehicle came to rest."""

    def __init__(self, params: SurfaceFixParams = SurfaceFixParams()) -> None:
        self._params = params
        self.clear()

    def clear(self) -> None:
        self._east = _Mean()
        self._north = _Mean()
        self._au = _Mean()
        self._av = _Mean()
        self._g = _Mean()
        self._sin = 0.0
        self._cos = 0.0
        self._n_compass = 0
        self._accuracy_m = math.nan
        self._t0_s = math.nan
        self._t_last_s = math.nan

    @property
    def n(self) -> int:
        return self._east.n

    def duration_s(self) -> float:
        return self._t_last_s - self._t0_s if self.n else 0.0

    @property
    def complete(self) -> bool:
        return self.n > 0 and self.duration_s() >= self._params.settle_s

    def add(
        self,
        *,
        time_s: float,
        east_m: float,
        north_m: float,
        accuracy_m: float,
        compass_theta_rad: float,
        accel_u_m_s2: float,
        accel_v_m_s2: float,
        gyro_r_rad_s: float,
    ) -> AveragedFix:
        if self.n and time_s - self._t0_s > self._params.max_window_s:
            self.clear()
        if not self.n:
            self._t0_s = time_s
        self._t_last_s = time_s
        self._east.add(east_m)
        self._north.add(north_m)
        if math.isfinite(accuracy_m) and accuracy_m > 0:
            self._accuracy_m = accuracy_m if not math.isfinite(self._accuracy_m) else max(self._accuracy_m, accuracy_m)
        if math.isfinite(compass_theta_rad):
            self._sin += math.sin(compass_theta_rad)
            self._cos += math.cos(compass_theta_rad)
            self._n_compass += 1
        for acc, value in ((self._au, accel_u_m_s2), (self._av, accel_v_m_s2), (self._g, gyro_r_rad_s)):
            if math.isfinite(value):
                acc.add(value)
        accuracy = self._accuracy_m if math.isfinite(self._accuracy_m) else self._params.accuracy_floor_m
        return AveragedFix(
            east_m=self._east.mean,
            north_m=self._north.mean,
            sigma_m=max(accuracy / math.sqrt(self.n), self._params.accuracy_floor_m),
            theta_rad=math.atan2(self._sin, self._cos) if self._n_compass else math.nan,
            accel_u_mean_m_s2=self._au.mean,
            accel_v_mean_m_s2=self._av.mean,
            gyro_mean_rad_s=self._g.mean,
            accel_var_m2_s4=max(self._au.var, self._av.var),
            gyro_var_rad2_s2=self._g.var,
            n=self.n,
            duration_s=self.duration_s(),
        )


def bias_posterior_mean(mean: float, sample_var: float, n: int, prior_sigma: float) -> float:
    """Posterior mean of a bias from n readings at rest, prior N(0, prior_sigma^2)."""
    if n < 2 or not math.isfinite(sample_var) or prior_sigma <= 0:
        return 0.0
    prior_var = prior_sigma * prior_sigma
    return mean * prior_var / (prior_var + sample_var / n)
