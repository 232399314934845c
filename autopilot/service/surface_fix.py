"""The surface fix: GPS and compass averaged while the vehicle floats at rest.

At the surface the filter is (re)initialised from GPS. A single fix is only good to its
horizontal accuracy (1.5 m per axis in the simulator); a vehicle that is not moving can do much
better by averaging. (The same quiet interval calibrates the IMU: the navigator feeds the rest
samples to :class:`autopilot.core.ImuCalibration`.)

The averager keeps running means since the vehicle came to rest. Its estimate of the position
has sigma = accuracy / sqrt(n), floored at ``accuracy_floor_m`` (real GPS errors are correlated
over minutes, so averaging cannot beat that); the heading is the circular mean of the compass.

The fix is "complete" (a pre-arm condition) after ``settle_s`` of simulation time at rest: the
20 s of IMU alignment ``lauv-reproduce`` validated the filter with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, kw_only=True)
class SurfaceFixParams:
    settle_s: float = 20.0  # of fixes at rest before the surface fix counts as complete
    rest_after_thrust_s: float = 30.0  # zero command this long = at rest (the LAUV coasts ~8 s)
    accuracy_floor_m: float = 0.5

    def __post_init__(self) -> None:
        for name in ("settle_s", "rest_after_thrust_s", "accuracy_floor_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class AveragedFix:
    east_m: float
    north_m: float
    sigma_m: float
    theta_rad: float  # NaN if no compass reading was averaged
    n: int
    duration_s: float


class _Mean:
    """Running mean."""

    __slots__ = ("n", "mean")

    def __init__(self) -> None:
        self.n = 0
        self.mean = 0.0

    def add(self, x: float) -> None:
        self.n += 1
        self.mean += (x - self.mean) / self.n


class SurfaceFixAverager:
    """Running means of fixes and compass since the vehicle came to rest."""

    def __init__(self, params: SurfaceFixParams = SurfaceFixParams()) -> None:
        self._params = params
        self.clear()

    def clear(self) -> None:
        self._east = _Mean()
        self._north = _Mean()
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
    ) -> AveragedFix:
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
        accuracy = self._accuracy_m if math.isfinite(self._accuracy_m) else self._params.accuracy_floor_m
        return AveragedFix(
            east_m=self._east.mean,
            north_m=self._north.mean,
            sigma_m=max(accuracy / math.sqrt(self.n), self._params.accuracy_floor_m),
            theta_rad=math.atan2(self._sin, self._cos) if self._n_compass else math.nan,
            n=self.n,
            duration_s=self.duration_s(),
        )
