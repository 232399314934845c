"""The posterior Cramer-Rao bound of terrain navigation along one flown track.

What it is. Tichavsky, Muravchik & Nehorai (1998), "Posterior Cramer-Rao bounds for discrete-time
nonlinear filtering", IEEE TSP 46(5), give a recursion for the Fisher information J_k of the
state x_k such that any estimator's error covariance satisfies E[(x^ - x)(x^ - x)'] >= J_k^-1.
Here it is evaluated along ONE given true track: the Jacobians are taken at the true states and
no expectation over tracks is taken (averaging such per-track bounds over tracks gives the
classical PCRB; Bergman, Ljung & Gustafsson 1999, IEEE Control Systems 19(3), evaluate the same
bound for terrain navigation). The result, :class:`CrlbTrack`, is what a particle filter's
per-run error (``rmse_m`` of :mod:`experiments.closed_loop`) can be set against.

The model is the filter's own (:mod:`autopilot.localizer`): state x = (east_m, north_m,
theta_rad, u_m_s, v_m_s), theta from east counter-clockwise, u/v body surge/sway, and the
explicit Euler step over dt

    east  += dt (u cos th - v sin th),   north += dt (u sin th + v cos th),
    u += dt a_u,   v += dt a_v,   th += dt g,

with the velocity and heading from the start of the step. Process noise is additive and
Gaussian: white accelerometer and gyro noise and an optional position random walk, given as
densities so that the bound does not depend on the sample time. Each sample k >= 1 carries one
sonar ping, z_k = d(east_k, north_k) - depth_k + w_k, so H_k = [dd/de, dd/dn, 0, 0, 0] is the map
gradient at the true position and the information added per ping is g g' / R: rank one, only
the across-contour direction is observed.

Recursion. For additive Gaussian noise Tichavsky's recursion, J_{k+1} = D22 - D21 (J_k + D11)^-1
D12 with D11 = F' Q^-1 F, D12 = D21' = -F' Q^-1, D22 = Q^-1 + H' R^-1 H, equals by the matrix
inversion lemma

    J_{k+1} = (Q + F J_k^-1 F')^-1 + H' R^-1 H

(Tichavsky et al. 1998, sec. IV; Ristic, Arulampalam & Gordon 2004, "Beyond the Kalman Filter",
ch. 4): the Riccati recursion of a Kalman filter linearised at the truth. It is run here on
P_k = J_k^-1 directly (predict P = F P F' + Q, then the rank-one Sherman-Morrison update of a
ping), which needs neither Q^-1 nor any matrix inverse, so Q may be singular (a zero density is
an exact model, no floor is needed) and so may the prior (a zero initial sigma: a known state).

Assumptions, and what they do to the bound:
- White map error: ``map_sigma_m`` is treated as independent from ping to ping. Real map errors
  are correlated along the track (survey and gridding errors span cells), so consecutive pings
  over one error patch are not independent evidence, and the bound is then OPTIMISTIC (too
  small). Decimating pings to the correlation length (``sonar_valid``) or inflating
  ``map_sigma_m`` makes it honest.
- The footprint term R += (|grad d| footprint_m)^2 inflates the noise where the floor slopes; its
  own dependence on the position is not counted as information (that would need the map's
  curvature and is usually small).
- The map is the bilinear surface of :meth:`mission.bathymetry.BathymetryMap.depth_at`; its
  gradient is piecewise (discontinuous across cell edges), taken on the cell that ``depth_at``
  uses. A step whose cell touches a hole, or that lies off the map, carries no information.
- No IMU bias states: constant biases are not in the model. With unknown biases the achievable
  error is larger, so the bound stays a lower bound but a looser one.
- The vehicle depth (pressure sensor) is taken as known; fold its noise into ``sonar_sigma_m``.
- A lower bound on the mean-square error of any estimator under this model; a particle filter
  with few particles, or a filter tuned with different noise, can be far above it.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from mission.bathymetry import BathymetryMap

__all__ = [
    "CrlbParams",
    "CrlbTrack",
    "posterior_crlb",
]

_NAV_DIM = 5  # east, north, theta, u, v (the order of autopilot.localizer's rows)
# Re-symmetrise P every this many steps: the rank-one updates keep it symmetric up to rounding,
# and the occasional average stops the rounding from accumulating over ~1e5 steps.
_SYMMETRISE_EVERY = 64


@dataclass(frozen=True, kw_only=True)
class CrlbParams:
    """Noise of the world the track was flown in (not the filter's tuning), as densities.

    A rate sensor given as a per-sample sigma s at sample time dt (e.g. the simulator's Table 1
    IMU) has density s * sqrt(dt) (its velocity/heading increment per step is dt * s, and
    density * sqrt(dt) = dt * s); a per-sample position jump of sigma p has density p / sqrt(dt).
    """

    # White accelerometer noise on surge and sway: velocity increment std per step = density *
    # sqrt(dt), so the velocity random-walks by density^2 m^2/s^2 per second.
    accel_density_m_s2_rthz: float
    # White gyro noise: heading random walk, heading increment std per step = density * sqrt(dt).
    gyro_density_rad_s_rthz: float
    # Unmodelled motion (currents, slip): position random walk per axis, std density * sqrt(dt).
    position_density_m_rthz: float = 0.0
    # Measurement variance R = sonar^2 + map^2 (+ (|grad d| * footprint_m)^2). R must be > 0.
    sonar_sigma_m: float
    map_sigma_m: float = 0.0
    footprint_m: float = 0.0  # footprint radius of the beam on the floor; 0: no slope term
    # A compass heading every sample (white, this 1-sigma); 0 = none (the paper's IMU only).
    compass_sigma_rad: float = 0.0
    # The prior: 1-sigma uncertainties of the initial fix (0 = known exactly).
    init_sigma_east_m: float
    init_sigma_north_m: float
    init_sigma_theta_rad: float
    init_sigma_u_m_s: float
    init_sigma_v_m_s: float

    def __post_init__(self) -> None:
        for name in (
            "accel_density_m_s2_rthz",
            "gyro_density_rad_s_rthz",
            "position_density_m_rthz",
            "sonar_sigma_m",
            "map_sigma_m",
            "footprint_m",
            "compass_sigma_rad",
            "init_sigma_east_m",
            "init_sigma_north_m",
            "init_sigma_theta_rad",
            "init_sigma_u_m_s",
            "init_sigma_v_m_s",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ValueError(f"{name} must be a real number, got {value!r}")
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        if self.sonar_sigma_m == 0 and self.map_sigma_m == 0:
            # R = 0 would make one ping pin the across-contour position exactly.
            raise ValueError("sonar_sigma_m and map_sigma_m are both 0: the measurement variance must be > 0")

    @property
    def base_measurement_variance_m2(self) -> float:
        """sonar^2 + map^2: R on a flat floor (the footprint term adds to it on a slope)."""
        return self.sonar_sigma_m**2 + self.map_sigma_m**2

    def initial_covariance(self) -> np.ndarray:
        """P_0 = J_0^-1: diagonal prior in the state order (east, north, theta, u, v)."""
        return np.diag(
            np.square(
                [
                    self.init_sigma_east_m,
                    self.init_sigma_north_m,
                    self.init_sigma_theta_rad,
                    self.init_sigma_u_m_s,
                    self.init_sigma_v_m_s,
                ]
            )
        ).astype(np.float64)

    def process_covariance(self, dt_s: float) -> np.ndarray:
        """Q for one step of dt_s: every row a random walk, variance density^2 * dt."""
        pos = self.position_density_m_rthz**2
        acc = self.accel_density_m_s2_rthz**2
        gyro = self.gyro_density_rad_s_rthz**2
        return np.diag([pos, pos, gyro, acc, acc]) * float(dt_s)


@dataclass(frozen=True, kw_only=True, eq=False)
class CrlbTrack:
    """The bound at every sample of the track; arrays are read-only.

    Sample 0 is the initial fix (the prior alone); sample k >= 1 has seen the pings of samples
    1..k that were valid and had a gradient.
    """

    time_s: np.ndarray  # [K], as given
    position_sigma_m: np.ndarray  # [K] sqrt(trace of the east/north block of J^-1)
    covariance_en_m2: np.ndarray  # [K, 2, 2] east/north block of J^-1
    # [K, 5, 5] the whole J^-1, order (east_m, north_m, theta_rad, u_m_s, v_m_s), SI units.
    state_covariance: np.ndarray
    # [K] bool: sample k's ping entered the bound (valid, on the map, gradient defined). On a flat
    # floor it enters with a zero gradient and adds nothing.
    ping_used: np.ndarray

    @property
    def rmse_m(self) -> float:
        """sqrt(mean over all K samples of trace): the bound on a filter's position RMSE.

        experiments.closed_loop's ``rmse_m`` averages over samples 1..K-1 (not the fix at 0); over
        a run of many samples the difference is negligible.
        """
        return float(math.sqrt(np.mean(np.square(self.position_sigma_m))))

    @property
    def final_sigma_m(self) -> float:
        return float(self.position_sigma_m[-1])


def _as_track_array(name: str, values, length: int | None) -> np.ndarray:
    a = np.asarray(values, dtype=np.float64)
    if a.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array, got shape {a.shape}")
    if length is not None and a.shape[0] != length:
        raise ValueError(
            f"{name} has {a.shape[0]} samples but time_s has {length}: all track arrays must have the same length"
        )
    if not np.isfinite(a).all():
        raise ValueError(f"{name} must be finite (first bad sample {int(np.argmin(np.isfinite(a)))})")
    return a


def posterior_crlb(
    time_s,
    east_m,
    north_m,
    theta_rad,
    u_m_s,
    v_m_s,
    bathymetry: BathymetryMap,
    params: CrlbParams,
    *,
    sonar_valid=None,
) -> CrlbTrack:
    """The PCRB along the true track (arrays of length K, the truth at ``time_s``).

    Sample 0 is the initial fix: P_0 from ``params``' initial sigmas and no ping. Step k (k >= 1)
    predicts over dt_k = time_s[k] - time_s[k-1] with F evaluated at the true state of sample
    k-1 (the Euler step uses the start-of-step state) and Q(dt_k), then adds sample k's ping if
    ``sonar_valid[k]`` (default: every sample) and the map gradient at the true position k is
    finite. ``sonar_valid[0]`` is not used: nothing is measured at the fix.
    """
    if not isinstance(params, CrlbParams):
        raise TypeError(f"params must be CrlbParams, got {type(params).__name__}")
    if not isinstance(bathymetry, BathymetryMap):
        raise TypeError(f"bathymetry must be a BathymetryMap, got {type(bathymetry).__name__}")
    t = _as_track_array("time_s", time_s, None)
    k_n = t.shape[0]
    if k_n < 1:
        raise ValueError("time_s is empty: the track needs at least one sample")
    e = _as_track_array("east_m", east_m, k_n)
    n = _as_track_array("north_m", north_m, k_n)
    th = _as_track_array("theta_rad", theta_rad, k_n)
    u = _as_track_array("u_m_s", u_m_s, k_n)
    v = _as_track_array("v_m_s", v_m_s, k_n)
    dt = np.diff(t)
    if (dt <= 0).any():
        bad = int(np.argmax(dt <= 0))
        raise ValueError(
            f"time_s must be strictly increasing: time_s[{bad + 1}] = {t[bad + 1]!r} <= time_s[{bad}] = {t[bad]!r}"
        )
    if sonar_valid is None:
        valid = np.ones(k_n, dtype=bool)
    else:
        valid = np.asarray(sonar_valid)
        if valid.dtype != np.bool_:
            raise ValueError(f"sonar_valid must be a bool array, got dtype {valid.dtype}")
        if valid.shape != (k_n,):
            raise ValueError(f"sonar_valid has shape {valid.shape} but time_s has {k_n} samples")

    # Measurement side, vectorised: gradient at every true position, R with the slope term.
    g_e, g_n = bathymetry.depth_gradient_at(e, n)
    ping_used = valid & np.isfinite(g_e) & np.isfinite(g_n)
    ping_used[0] = False
    g_e = np.where(ping_used, g_e, 0.0)
    g_n = np.where(ping_used, g_n, 0.0)
    r_m2 = params.base_measurement_variance_m2 + (np.hypot(g_e, g_n) * params.footprint_m) ** 2

    # Motion side, vectorised: F_k = I + dt * G(x_{k-1}); only rows east/north, columns
    # theta/u/v of G are non-zero (d(east rate)/d theta = -u sin th - v cos th, and so on).
    th0, u0, v0 = th[:-1], u[:-1], v[:-1]
    cos_t, sin_t = np.cos(th0), np.sin(th0)
    f_all = np.broadcast_to(np.eye(_NAV_DIM), (k_n - 1, _NAV_DIM, _NAV_DIM)).copy()
    f_all[:, 0, 2] = dt * (-u0 * sin_t - v0 * cos_t)
    f_all[:, 0, 3] = dt * cos_t
    f_all[:, 0, 4] = -dt * sin_t
    f_all[:, 1, 2] = dt * (u0 * cos_t - v0 * sin_t)
    f_all[:, 1, 3] = dt * sin_t
    f_all[:, 1, 4] = dt * cos_t
    q_rate = np.diag(params.process_covariance(1.0))  # Q(dt) = dt * diag(q_rate)

    compass_var = params.compass_sigma_rad**2
    p_all = np.empty((k_n, _NAV_DIM, _NAV_DIM))
    p = params.initial_covariance()
    p_all[0] = p
    diag = np.diag_indices(_NAV_DIM)
    for k in range(1, k_n):
        f = f_all[k - 1]
        p = f @ p @ f.T
        p[diag] += dt[k - 1] * q_rate
        if ping_used[k]:
            # J += h h'/R with h = (g_e, g_n, 0, 0, 0), as the Sherman-Morrison update of P:
            # P -= P h h' P / (R + h' P h). R > 0 keeps the denominator positive.
            ph = p[:, 0] * g_e[k] + p[:, 1] * g_n[k]
            s = r_m2[k] + g_e[k] * ph[0] + g_n[k] * ph[1]
            p = p - np.outer(ph, ph / s)
        if compass_var > 0:
            # J += e3 e3' / sigma_c^2 (the heading row): the same rank-one update on theta.
            ph = p[:, 2].copy()
            p = p - np.outer(ph, ph / (compass_var + ph[2]))
        if k % _SYMMETRISE_EVERY == 0:
            p = 0.5 * (p + p.T)
        p_all[k] = p

    cov_en = p_all[:, :2, :2].copy()
    # Rounding can leave a trace a hair below 0 only when it is 0 to machine precision.
    sigma = np.sqrt(np.maximum(cov_en[:, 0, 0] + cov_en[:, 1, 1], 0.0))
    time_out = t.copy()
    for a in (time_out, sigma, cov_en, p_all, ping_used):
        a.setflags(write=False)
    return CrlbTrack(
        time_s=time_out,
        position_sigma_m=sigma,
        covariance_en_m2=cov_en,
        state_covariance=p_all,
        ping_used=ping_used,
    )
