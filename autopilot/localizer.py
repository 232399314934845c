"""Terrain-based localisation: the particle filter of Franca et al. (2015), section 3.

Each particle is a full navigation state ``(east_m, north_m, theta_rad, u_m_s, v_m_s)``:
position in the map's local frame, heading from east counter-clockwise (the paper's theta),
and body surge/sway velocity. Velocity must be part of the state because the IMU gives only
accelerations (paper eq. 12), so "prediction from the IMU measurements only" integrates each
particle's own velocity.

One step (:meth:`ParticleFilter.step`) is

1. predict (paper step 2, eqs. 10 and 12): every particle integrates the measured accelerations
   and yaw rate plus its own process noise, then moves with eq. 10;
2. update (step 3, eqs. 3 and 13): log-weights += -(zbar_i - z)^2 / (2 sigma_w^2), where
   zbar_i = m(x_i, y_i) - d is the sonar range the map predicts at the particle;
3. resample (step 4) only every ``resample_period`` samples (the paper's Remark 1: 130 samples)
   and/or when the effective sample size drops below a threshold.

Weights are kept in the log domain and carried between resamplings (eq. 3 is recursive), so the
estimate is the weighted mean; with uniform weights it is exactly eq. 2's 1/M mean.

The filter never sees ground truth: its inputs are the IMU, the sonar, the pressure depth, the
map and the initial fix. Everything is vectorised over particles (no per-particle Python loop);
the cost of a step is linear in the number of particles (plus O(M log M) only for the stratified
and multinomial schemes at a resampling).

Two backends compute the same model (``ParticleFilterParams.backend``): ``"numpy"``, the
reference below, and ``"fast"``, fused numba kernels (:mod:`autopilot.pf_kernels`) that draw the
process noise from a counter-based generator seeded by the same ``rng`` (equal in distribution,
not draw by draw). ``"auto"`` (the default) takes the fast one from
:data:`AUTO_FAST_MIN_PARTICLES` particles on when numba is installed, the reference otherwise.
"""

from __future__ import annotations

import importlib.util
import logging
import math
import numbers
from collections import deque
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np

from autopilot.resampling import RESAMPLING_SCHEMES, effective_sample_size, get_scheme
from mission.bathymetry import BathymetryMap
from mission.flight_profile import TABLE1_SAMPLE_TIME_S
from mission.vehicle_interface import SensorSample

logger = logging.getLogger(__name__)

__all__ = [
    "EAST",
    "NORTH",
    "THETA",
    "U",
    "V",
    "STATE_NAMES",
    "NavEstimate",
    "ParticleFilter",
    "ParticleFilterParams",
    "AUTO_FAST_MIN_PARTICLES",
]

# Rows of the [D, M] structure-of-arrays particle block: the navigation state, then (when
# ``estimate_imu_bias``) the IMU biases of each particle's hypothesis.
EAST, NORTH, THETA, U, V, BIAS_AU, BIAS_AV, BIAS_G = range(8)
STATE_NAMES: tuple[str, ...] = (
    "east_m",
    "north_m",
    "theta_rad",
    "u_m_s",
    "v_m_s",
    "accel_bias_u_m_s2",
    "accel_bias_v_m_s2",
    "gyro_bias_rad_s",
)
_NAV_DIM = 5
_DTYPES = {"float64": np.float64, "float32": np.float32}
_BACKENDS = ("auto", "numpy", "fast")
# backend="auto" switches to the fused kernels from this many particles on: below it a numpy step
# takes well under a millisecond anyway, and a process that never gets there never imports numba
# (an import and a kernel-cache load cost ~0.5 s at process start, see benchmarks/README.md).
AUTO_FAST_MIN_PARTICLES = 5_000
_RESET_CHUNK = 65_536  # particles drawn per call at reset: bounded temporaries, same stream


def _resolve_backend(params: "ParticleFilterParams") -> str:
    """"numpy" or "fast" for these parameters (see ParticleFilterParams.backend)."""
    if params.backend == "numpy":
        return "numpy"
    if params.backend == "auto" and params.n_particles < AUTO_FAST_MIN_PARTICLES:
        return "numpy"
    if importlib.util.find_spec("numba") is not None:
        return "fast"
    if params.backend == "fast":
        logger.warning("backend='fast' needs numba, which is not installed: using the numpy backend")
    return "numpy"


@lru_cache(maxsize=256)
def _chi2_mean_threshold(dof: int, quantile: float) -> float:
    """Quantile of chi2(dof) / dof: the largest window mean of dof NIS values a consistent filter
    exceeds with probability 1 - quantile."""
    from scipy.stats import chi2

    return float(chi2.ppf(quantile, dof) / dof)


def _wrap_angle(angle_rad):
    """Wrap to [-pi, pi)."""
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True, kw_only=True)
class ParticleFilterParams:
    """Particle-filter settings; defaults are the paper's where it gives one (M = 200, 130).

    Noise figures are standard deviations; process noise is given as densities, so that the
    spread after a given time does not depend on the sample time.
    """

    n_particles: int = 200  # paper, section 5.2
    # Initial spread around the fix (paper step 1: "random deviations from a known initial pose").
    init_sigma_east_m: float = 1.0
    init_sigma_north_m: float = 1.0
    init_sigma_theta_rad: float = 0.02
    init_sigma_u_m_s: float = 0.05
    init_sigma_v_m_s: float = 0.02
    # Process noise (paper step 2: predictions "perturbed by random variables"), as DENSITIES so
    # that the cloud's growth over a given time does not depend on the sample time: a white
    # acceleration noise of density q (m/s^2/sqrt(Hz)) adds q*sqrt(dt) of velocity per sample, a
    # random walk of density q (m/sqrt(s)) adds q*sqrt(dt) of position (Groves, *Principles of
    # GNSS, Inertial, and Multisensor Integrated Navigation*, ch. 4 and 14). The defaults are the
    # per-sample figures the paper's toy was tuned with, read at its 50 Hz (sigma * sqrt(0.02 s)):
    # a toy run at 0.02 s is unchanged.
    # Accelerometer: Table 1 is N(0.01, 0.001); the 0.01 m/s^2 bias, not the 0.001 noise,
    # dominates dead reckoning, and the paper's filter does not estimate it, so its particles'
    # velocities must diffuse fast enough for the sonar to select those that absorb it (0.1
    # per sample at 50 Hz; with 0.02 the cloud drifted with the bias in 24 of 24 trials).
    accel_noise_density_m_s2_rthz: float = 0.1 * math.sqrt(TABLE1_SAMPLE_TIME_S)
    # Twice the gyroscope's Table 1 sigma (0.1 rad/s per sample at 50 Hz): the heading must also
    # absorb the unmodelled gyro bias and the heading/sway ambiguity.
    gyro_noise_density_rad_s_rthz: float = 0.2 * math.sqrt(TABLE1_SAMPLE_TIME_S)
    # Random walk of position: unmodelled motion (currents, slip); 0.02 m per sample at 50 Hz.
    position_noise_density_m_rthz: float = 0.02 / math.sqrt(TABLE1_SAMPLE_TIME_S)
    # Measurement (eqs. 3, 13). The sonar's own noise; larger than Table 1's 0.2 m by default
    # because the paper's filter has no map-error model: sigma_w must then absorb the bilinear-
    # interpolation error of the map, its survey error and the footprint on a slope (MBARI TRN
    # adds 1 m^2 of map variance for the same reason). With map_sigma_m > 0 this is the sonar
    # alone and the map's error is modelled below.
    sonar_sigma_m: float = 0.5
    # The map's vertical error (1 sigma, metres) and its correlation length along the seafloor.
    # Consecutive pings over the same error patch are one piece of evidence, not many: with a
    # length, every particle carries its own estimate of the map's error where it is (a
    # Gauss-Markov state along the track, see ParticleFilter._ping_variance_m2), so a survey
    # error does not masquerade as position information; without one (0) the error is white and
    # adds map_sigma^2 to every ping (MBARI TRN's model). 0 sigma = a perfect map (the paper).
    map_sigma_m: float = 0.0
    map_error_length_m: float = 0.0
    # Radius of the sonar's footprint on the seafloor: on a slope g the footprint averages depths
    # over +-g*footprint (evaluated at the cloud's mean, where the map's gradient is looked up).
    footprint_m: float = 0.0
    # Compass (beyond the paper, whose filter predicts from the IMU only): 1-sigma of the
    # magnetic heading the vehicle's AHRS gives underwater, fused as a heading likelihood on
    # every frame that carries one. Without it the heading random-walks with the gyro (Table 1:
    # 0.8 deg/sqrt(s)) and the cloud grows by tens of metres a minute over flat floor. 0 = off.
    compass_sigma_rad: float = 0.0
    # The compass readings are averaged (circular mean) over this long and fused once per
    # interval with compass_sigma_rad: a compass's error is mostly slow (deviation, soft iron),
    # so ten readings a second are not ten independent ones, and weighting every sample
    # resampled the cloud every few samples, whose genetic drift walked the mean of the
    # unobserved states (surge speed) away from the truth by ~0.05 m/s in 800 s (measured).
    compass_interval_s: float = 1.0
    # 1-sigma of the compass's constant deviation (magnetic deviation, mounting), a state of
    # every particle when > 0: a compass reads the heading plus this bias, which no amount of
    # averaging removes and which makes compass-aided dead reckoning drift across the track.
    compass_bias_sigma_rad: float = 0.0
    # Per-ping log-likelihood floor: a particle off the map or over a no-data cell (NaN lookup)
    # gets this, as does any particle whose innovation is worse than sqrt(-2 floor) sigma_w
    # (10 sigma_w for -50). Finite, so such particles die at the next resampling instead of
    # poisoning the weights with NaN, and one outlier ping cannot wipe out every particle.
    log_likelihood_floor: float = -50.0
    # Resampling (paper step 4, Remark 1: "importance resampling every 130 samples").
    # With the Table 1 IMU and 200 particles the fixed period alone lets the weights collapse
    # onto one particle long before the 130th sample, and the filter lost track in most trials
    # (>80 % of them ended more than 2 m off); ess_threshold_fraction=0.5 fixed that. The
    # defaults stay the paper's so that the reproduction runs what the paper describes.
    resample_period: int | None = 130  # samples since the last resampling; None: no fixed period
    ess_threshold_fraction: float | None = None  # also resample when ESS < this * M
    scheme: str = "systematic"
    # Roughening after resampling (Gordon et al. 1993): jitter each state with
    # sigma = K * E * M^(-1/d), E its max-min range over the particles, d = 5. 0 disables.
    # Meant for infrequent resampling: with ESS-triggered resampling (every few samples on
    # rugged terrain) K = 0.2 inflated the cloud until the filter diverged in trials.
    roughening_k: float = 0.0
    # Health: "not localised" when the 2-sigma horizontal spread exceeds this, or when the ESS
    # fraction found at a resampling was below min_ess_fraction (the cloud had collapsed).
    not_localised_spread_m: float = 5.0
    min_ess_fraction: float = 0.01
    # Order of the Euler step. False: eq. 10 with the velocity and heading at the start of the
    # sample, then the velocities (eq. 11 order, explicit Euler: a sample's IMU reading is the
    # acceleration over the interval that ends at it). True: velocities first (semi-implicit).
    use_updated_velocity: bool = False
    # IMU bias estimation (beyond the paper). Table 1's means are biases (0.01 m/s^2, 0.01 rad/s)
    # that nothing in the paper's filter estimates: integrated, they make the dead reckoning
    # drift quadratically (0.005 t^2 m and 0.01 t rad), far faster than the noise does. With
    # this on, every particle also carries its own accelerometer (u, v) and gyro biases, drawn
    # around ``initial_*_bias`` at reset and slowly random-walking; the terrain then selects
    # the particles whose biases explain the sonar, and dead reckoning after an informative
    # stretch runs on calibrated rates (the same idea as the bias states of an INS error
    # filter). Off = the paper's filter.
    estimate_imu_bias: bool = False
    init_sigma_accel_bias_m_s2: float = 0.015
    init_sigma_gyro_bias_rad_s: float = 0.015
    # Bias instability as random walks of the biases (densities, per sqrt(s)): 2e-5 per sample
    # at 50 Hz.
    accel_bias_walk_m_s2_rts: float = 2e-5 / math.sqrt(TABLE1_SAMPLE_TIME_S)
    gyro_bias_walk_rad_s_rts: float = 2e-5 / math.sqrt(TABLE1_SAMPLE_TIME_S)
    # Divergence test (Bar-Shalom, Li, Kirubarajan, ch. 5): the normalised innovation squared of
    # each ping, e = nu^2 / S (nu = measured minus the cloud's mean predicted range, S = the
    # ping's marginal variance sonar^2 + map^2 + the cloud's variance of the predicted range),
    # averaged over the last nis_window_s seconds; the filter is flagged "diverged" when the mean
    # exceeds the chi-square quantile nis_quantile with as many degrees of freedom as independent
    # map patches in the window (>= 1; every ping without a map-error length). 0 = off.
    nis_window_s: float = 5.0
    nis_quantile: float = 0.99
    # A stricter level for ACTING on a divergence (re-spreading the cloud or surfacing, which
    # discard what the filter knows): flagged at nis_quantile, acted on at this one. On the
    # harbour a filter 10-16 m off near the goal read NIS 6.7 against the 0.99 level's 6.6 for
    # a moment; re-spread there, it was lost (SITL). Consistent filters stayed below both.
    nis_action_quantile: float = 0.999
    nis_min_pings: int = 10  # no verdict from fewer pings in the window
    dtype: str = "float64"  # or "float32" (halves memory; the random stream is the same)
    # "numpy": the reference implementation in this module; "fast": fused numba kernels (same
    # model, same parameters, its own counter-based noise stream seeded from the rng); "auto":
    # fast from AUTO_FAST_MIN_PARTICLES particles on when numba is installed, else numpy.
    backend: Literal["auto", "numpy", "fast"] = "auto"

    def __post_init__(self) -> None:
        n = self.n_particles
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
            raise ValueError(f"n_particles must be an integer, got {self.n_particles!r}")
        if self.n_particles < 1:
            raise ValueError(f"n_particles must be >= 1, got {self.n_particles}")
        for name in (
            "init_sigma_east_m",
            "init_sigma_north_m",
            "init_sigma_theta_rad",
            "init_sigma_u_m_s",
            "init_sigma_v_m_s",
            "accel_noise_density_m_s2_rthz",
            "gyro_noise_density_rad_s_rthz",
            "position_noise_density_m_rthz",
            "map_sigma_m",
            "map_error_length_m",
            "footprint_m",
            "nis_window_s",
            "compass_sigma_rad",
            "compass_interval_s",
            "compass_bias_sigma_rad",
            "roughening_k",
            "min_ess_fraction",
            "init_sigma_accel_bias_m_s2",
            "init_sigma_gyro_bias_rad_s",
            "accel_bias_walk_m_s2_rts",
            "gyro_bias_walk_rad_s_rts",
        ):
            value = getattr(self, name)
            if not (isinstance(value, numbers.Real) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        if not (0.5 < self.nis_quantile < 1):
            raise ValueError(f"nis_quantile must be in (0.5, 1), got {self.nis_quantile!r}")
        if not (self.nis_quantile <= self.nis_action_quantile < 1):
            raise ValueError(
                f"nis_action_quantile must be in [nis_quantile, 1), got {self.nis_action_quantile!r}")
        if isinstance(self.nis_min_pings, bool) or not isinstance(self.nis_min_pings, int) or self.nis_min_pings < 1:
            raise ValueError(f"nis_min_pings must be an integer >= 1, got {self.nis_min_pings!r}")
        for name in ("sonar_sigma_m", "not_localised_spread_m"):
            value = getattr(self, name)
            if not (isinstance(value, numbers.Real) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        floor = self.log_likelihood_floor
        if not (isinstance(floor, numbers.Real) and math.isfinite(floor) and floor < 0):
            raise ValueError(f"log_likelihood_floor must be finite and < 0, got {floor!r}")
        period = self.resample_period
        if period is not None:
            if isinstance(period, bool) or not isinstance(period, (int, np.integer)) or period < 1:
                raise ValueError(f"resample_period must be an integer >= 1 or None, got {period!r}")
        frac = self.ess_threshold_fraction
        if frac is not None and not (isinstance(frac, numbers.Real) and 0 < frac <= 1):
            raise ValueError(f"ess_threshold_fraction must be in (0, 1] or None, got {frac!r}")
        if self.min_ess_fraction > 1:
            raise ValueError(f"min_ess_fraction must be in [0, 1], got {self.min_ess_fraction!r}")
        if self.scheme not in RESAMPLING_SCHEMES:
            known = ", ".join(sorted(RESAMPLING_SCHEMES))
            raise ValueError(f"scheme: unknown resampling scheme {self.scheme!r} (known: {known})")
        if self.dtype not in _DTYPES:
            raise ValueError(f"dtype must be one of {sorted(_DTYPES)}, got {self.dtype!r}")
        if self.backend not in _BACKENDS:
            raise ValueError(f"backend must be one of {list(_BACKENDS)}, got {self.backend!r}")
        if not isinstance(self.use_updated_velocity, bool):
            raise ValueError(
                f"use_updated_velocity must be a bool, got {self.use_updated_velocity!r}"
            )


@dataclass(frozen=True, kw_only=True)
class NavEstimate:
    """The filter's belief summarised (paper eq. 2, weighted); carries no time of its own."""

    east_m: float
    north_m: float
    theta_rad: float  # circular weighted mean, in [-pi, pi)
    u_m_s: float
    v_m_s: float
    covariance_en_m2: np.ndarray  # 2x2 weighted covariance of (east, north), read-only
    theta_sigma_rad: float  # weighted RMS of the wrapped heading deviations
    ess: float  # effective sample size of the current weights, in [1, M]
    ess_fraction: float  # ess / M
    spread_m: float  # 2 * sqrt(largest eigenvalue of covariance_en_m2)
    localised: bool
    samples_since_resample: int
    # Innovation test (ParticleFilterParams.nis_window_s): the window mean of the normalised
    # innovation squared (NaN until enough pings) and whether it says the filter has diverged.
    nis_mean: float = math.nan
    diverged: bool = False
    # Estimated IMU biases (0 when the filter does not estimate them).
    accel_bias_u_m_s2: float = 0.0
    accel_bias_v_m_s2: float = 0.0
    gyro_bias_rad_s: float = 0.0


class ParticleFilter:
    """Bootstrap particle filter fusing IMU, a single down-looking sonar and a bathymetry map.

    Particles are a [5, M] structure-of-arrays (rows EAST, NORTH, THETA, U, V); heading is
    kept unwrapped between resamplings so that spreads and roughening never see a 2 pi jump.
    """

    def __init__(
        self,
        params: ParticleFilterParams,
        bathymetry: BathymetryMap,
        *,
        initial_east_m: float,
        initial_north_m: float,
        initial_theta_rad: float,
        initial_u_m_s: float = 0.0,
        initial_v_m_s: float = 0.0,
        rng: np.random.Generator,
    ) -> None:
        if not isinstance(params, ParticleFilterParams):
            raise TypeError(f"params must be ParticleFilterParams, got {type(params).__name__}")
        if not isinstance(bathymetry, BathymetryMap):
            raise TypeError(f"bathymetry must be a BathymetryMap, got {type(bathymetry).__name__}")
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        self._params = params
        self._map = bathymetry
        self._rng = rng
        self._dtype = np.dtype(_DTYPES[params.dtype])
        self._resample = get_scheme(params.scheme)
        m = params.n_particles
        self._has_imu_bias = params.estimate_imu_bias
        self._dim = len(STATE_NAMES) if params.estimate_imu_bias else _NAV_DIM
        # Map-error state (map_sigma_m > 0 with a correlation length): one more row, each
        # particle's estimate of the map's error where it is, Rao-Blackwellised (below).
        self._mb_row = -1
        if params.map_sigma_m > 0 and params.map_error_length_m > 0:
            self._mb_row = self._dim
            self._dim += 2  # b and its derivative along the track
        # Compass bias state (compass fused with compass_bias_sigma_rad > 0): each particle's
        # hypothesis of the compass's deviation, which the terrain then selects.
        self._cb_row = -1
        if params.compass_sigma_rad > 0 and params.compass_bias_sigma_rad > 0:
            self._cb_row = self._dim
            self._dim += 1
        self._mb_cov = self._map_error_prior()  # common 2x2 covariance of every particle's (b, b')
        self._mb_step = (np.eye(2), np.zeros(2))  # (transition, gain) of the current ping
        self._distance_at_ping_m = 0.0
        self._x = np.empty((self._dim, m), dtype=self._dtype)
        self._log_w = np.zeros(m, dtype=np.float64)
        self._backend = _resolve_backend(params)
        self._kernels = None
        if self._backend == "fast":
            from autopilot import pf_kernels

            self._kernels = pf_kernels
            # The map as the kernels read it: row-major, NaN where there is no data (a view of
            # the map's own array when it is already contiguous).
            self._depth_flat = np.ascontiguousarray(bathymetry.depth_m).reshape(-1)
            rows, cols = bathymetry.shape
            self._geometry = (rows, cols, bathymetry.east0_m, bathymetry.north0_m, bathymetry.cell_m)
        # Fast backend only: the maximum log-weight of the last update, subtracted lazily (by the
        # next update's kernel or before anything reads the weights) to save a pass over them.
        self._lw_shift = 0.0
        self._scratch: np.ndarray | None = None  # resampling buffer, allocated on first use
        self._wbuf: np.ndarray | None = None  # exp(log-weights), fast backend
        self._wcache: tuple[np.ndarray, float, float] | None = None  # (w, sum, sum of squares)
        self._samples_since_resample = 0
        self._ess_collapsed = False
        self._n_resamples = 0
        self._n_respreads = 0
        self._was_localised = True
        self._last_dt_s = 0.1  # until the first predict
        self._ping_var_m2 = (params.sonar_sigma_m**2, params.sonar_sigma_m**2)
        # NIS test: (time, e, distance) of the pings of the last nis_window_s, on a fixed
        # stride subsample of the cloud (a few hundred particles estimate a mean and a variance
        # of the predicted range well enough, at a fraction of the cost of all of them).
        self._nis: deque[tuple[float, float, float]] = deque()
        self._nis_idx = np.arange(0, m, max(1, m // 512))
        self._t_nis_s = 0.0
        self._dt_since_ping_s = 0.0
        self._distance_m = 0.0
        self.reset(
            initial_east_m,
            initial_north_m,
            initial_theta_rad,
            u_m_s=initial_u_m_s,
            v_m_s=initial_v_m_s,
        )

    # --- accessors --------------------------------------------------------------------------
    @property
    def params(self) -> ParticleFilterParams:
        return self._params

    @property
    def n_particles(self) -> int:
        return self._params.n_particles

    @property
    def backend(self) -> str:
        """The backend in use: "numpy" (reference) or "fast" (numba kernels)."""
        return self._backend

    @property
    def particles(self) -> np.ndarray:
        """Read-only live [D, M] view of the particle states (rows EAST, NORTH, THETA, U, V, then
        BIAS_AU, BIAS_AV, BIAS_G when biases are estimated).

        It follows the filter (copy it to keep a snapshot); heading is unwrapped.
        """
        view = self._x.view()
        view.flags.writeable = False
        return view

    @property
    def log_weights(self) -> np.ndarray:
        """Read-only copy of the log-weights, normalised so that their maximum is 0.

        A copy, and the filter's own array is left as it is: telemetry reads this at wall-clock
        times, and applying the fast backend's pending shift then (rather than in the next
        update's kernel) changed the rounding of later weights, so two SITL runs of one seed
        drifted apart (first seen at 337 s of a harbour flight).
        """
        out = self._log_w - self._lw_shift if self._lw_shift != 0.0 else self._log_w.copy()
        out.setflags(write=False)
        return out

    @property
    def samples_since_resample(self) -> int:
        return self._samples_since_resample

    @property
    def n_resamples(self) -> int:
        """How many resamplings have happened since construction or the last reset."""
        return self._n_resamples

    # --- initialisation ---------------------------------------------------------------------
    def reset(
        self,
        east_m: float,
        north_m: float,
        theta_rad: float,
        *,
        u_m_s: float = 0.0,
        v_m_s: float = 0.0,
        sigma_east_m: float | None = None,
        sigma_north_m: float | None = None,
        sigma_theta_rad: float | None = None,
        accel_bias_m_s2: tuple[float, float] = (0.0, 0.0),
        gyro_bias_rad_s: float = 0.0,
        sigma_accel_bias_m_s2: float | None = None,
        sigma_gyro_bias_rad_s: float | None = None,
    ) -> None:
        """Re-draw every particle around a fix (paper step 1) and make the weights uniform.

        ``accel_bias_m_s2`` (u, v) and ``gyro_bias_rad_s`` centre the bias states and the
        ``sigma_*_bias`` arguments override their prior spread (e.g. with the standard errors of
        a calibration taken at rest); ignored unless the filter estimates biases.

        ``sigma_east_m``/``sigma_north_m`` override the parameters' initial spread, e.g. with a
        GPS fix's horizontal accuracy; the other spreads come from the parameters.
        """
        values = {
            "east_m": east_m,
            "north_m": north_m,
            "theta_rad": theta_rad,
            "u_m_s": u_m_s,
            "v_m_s": v_m_s,
        }
        for name, value in values.items():
            if not math.isfinite(value):
                raise ValueError(f"reset: {name} must be finite, got {value!r}")
        p = self._params
        sigmas = [
            p.init_sigma_east_m if sigma_east_m is None else sigma_east_m,
            p.init_sigma_north_m if sigma_north_m is None else sigma_north_m,
            p.init_sigma_theta_rad if sigma_theta_rad is None else sigma_theta_rad,
            p.init_sigma_u_m_s,
            p.init_sigma_v_m_s,
        ]
        for name, sigma in (
            ("sigma_east_m", sigmas[EAST]),
            ("sigma_north_m", sigmas[NORTH]),
            ("sigma_theta_rad", sigmas[THETA]),
        ):
            if not (math.isfinite(sigma) and sigma >= 0):
                raise ValueError(f"reset: {name} must be finite and >= 0, got {sigma!r}")
        mean_list = [east_m, north_m, float(_wrap_angle(theta_rad)), u_m_s, v_m_s]
        if self._has_imu_bias:
            biases = (float(accel_bias_m_s2[0]), float(accel_bias_m_s2[1]), float(gyro_bias_rad_s))
            if not all(math.isfinite(b) for b in biases):
                raise ValueError(f"reset: biases must be finite, got {biases!r}")
            mean_list += list(biases)
            sa = p.init_sigma_accel_bias_m_s2 if sigma_accel_bias_m_s2 is None else sigma_accel_bias_m_s2
            sg = p.init_sigma_gyro_bias_rad_s if sigma_gyro_bias_rad_s is None else sigma_gyro_bias_rad_s
            if not (math.isfinite(sa) and sa >= 0 and math.isfinite(sg) and sg >= 0):
                raise ValueError(f"reset: bias sigmas must be finite and >= 0, got {sa!r}, {sg!r}")
            sigmas += [sa, sa, sg]
        if self._mb_row >= 0:
            mean_list += [0.0, 0.0]  # no map error known yet; its variance is the common one
            sigmas += [0.0, 0.0]
        if self._cb_row >= 0:
            mean_list.append(0.0)
            sigmas.append(p.compass_bias_sigma_rad)
        # Drawn in float64 whatever the storage dtype, so float32 and float64 filters given the
        # same seed consume the same random numbers; row by row in chunks, which is the same
        # stream as one [D, M] draw (numpy fills it in C order) without [D, M] temporaries.
        m = self.n_particles
        draws = np.empty(min(m, _RESET_CHUNK))
        for row, (mean, sigma) in enumerate(zip(mean_list, sigmas)):
            for lo in range(0, m, _RESET_CHUNK):
                chunk = draws[: min(_RESET_CHUNK, m - lo)]
                self._rng.standard_normal(out=chunk)
                chunk *= sigma
                chunk += mean
                self._x[row, lo : lo + chunk.size] = chunk
        self._log_w.fill(0.0)
        self._lw_shift = 0.0
        self._wcache = None
        self._samples_since_resample = 0
        self._ess_collapsed = False
        self._n_resamples = 0
        self._was_localised = True
        self._nis.clear()
        self._compass_sum = [0.0, 0.0, 0.0]  # sin, cos, seconds since the last compass fusion
        self._mb_cov = self._map_error_prior()
        self._distance_at_ping_m = self._distance_m
        logger.debug(
            "particle filter reset at east=%.2f north=%.2f theta=%.3f (M=%d)",
            east_m,
            north_m,
            theta_rad,
            self.n_particles,
        )

    # --- the three steps --------------------------------------------------------------------
    def predict(
        self, accel_u_m_s2: float, accel_v_m_s2: float, gyro_r_rad_s: float, dt_s: float
    ) -> None:
        """Propagate every particle by one sample with the IMU readings (eqs. 10, 12).

        u += dt (a_u + n_a), v += dt (a_v + n_a), theta += dt (g + n_g),
        east += dt (u cos theta - v sin theta) + n_p, north += dt (u sin theta + v cos theta) + n_p,
        with the velocity and heading from before this sample's increment (explicit Euler, the
        order of eqs. 10-11) unless ``use_updated_velocity``.
        """
        self._check_predict_inputs(accel_u_m_s2, accel_v_m_s2, gyro_r_rad_s, dt_s)
        self._last_dt_s = dt_s
        if self._kernels is not None:
            self._fast_step((accel_u_m_s2, accel_v_m_s2, gyro_r_rad_s), dt_s, None)
            return
        p = self._params
        x = self._x
        if p.use_updated_velocity:
            self._integrate_velocity(accel_u_m_s2, accel_v_m_s2, gyro_r_rad_s, dt_s)
        cos_t = np.cos(x[THETA])
        sin_t = np.sin(x[THETA])
        u, v = x[U], x[V]
        x[EAST] += dt_s * (u * cos_t - v * sin_t)
        x[NORTH] += dt_s * (u * sin_t + v * cos_t)
        if not p.use_updated_velocity:
            self._integrate_velocity(accel_u_m_s2, accel_v_m_s2, gyro_r_rad_s, dt_s)
        step_pos_m = p.position_noise_density_m_rthz * math.sqrt(dt_s)
        if step_pos_m > 0:
            noise = self._rng.standard_normal((2, self.n_particles))
            noise *= step_pos_m
            x[EAST:NORTH + 1] += noise

    @staticmethod
    def _check_predict_inputs(accel_u_m_s2: float, accel_v_m_s2: float, gyro_r_rad_s: float, dt_s: float) -> None:
        for name, value in (
            ("accel_u_m_s2", accel_u_m_s2),
            ("accel_v_m_s2", accel_v_m_s2),
            ("gyro_r_rad_s", gyro_r_rad_s),
        ):
            if not math.isfinite(value):
                raise ValueError(f"predict: {name} must be finite, got {value!r}")
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"predict: dt_s must be finite and > 0, got {dt_s!r}")

    def _integrate_velocity(
        self, accel_u_m_s2: float, accel_v_m_s2: float, gyro_r_rad_s: float, dt_s: float
    ) -> None:
        """Velocities and heading: measured rate plus each particle's own noise, times dt."""
        p = self._params
        x = self._x
        if self._has_imu_bias:
            # Each particle corrects the readings with its own bias hypothesis.
            x[U] += dt_s * (accel_u_m_s2 - x[BIAS_AU])
            x[V] += dt_s * (accel_v_m_s2 - x[BIAS_AV])
            x[THETA] += dt_s * (gyro_r_rad_s - x[BIAS_G])
            walk_a = p.accel_bias_walk_m_s2_rts * math.sqrt(dt_s)
            walk_g = p.gyro_bias_walk_rad_s_rts * math.sqrt(dt_s)
            if walk_a > 0:
                x[BIAS_AU:BIAS_AV + 1] += walk_a * self._rng.standard_normal((2, self.n_particles))
            if walk_g > 0:
                x[BIAS_G] += walk_g * self._rng.standard_normal(self.n_particles)
        else:
            x[U] += dt_s * accel_u_m_s2
            x[V] += dt_s * accel_v_m_s2
            x[THETA] += dt_s * gyro_r_rad_s
        # Noise rows are drawn only for non-zero sigmas (a zero sigma is an exact model), and
        # always in float64 so that the stream does not depend on the storage dtype.
        # Velocity and heading increments of white rate noise: density * sqrt(dt).
        rt_dt = math.sqrt(dt_s)
        if p.accel_noise_density_m_s2_rthz > 0:
            noise = self._rng.standard_normal((2, self.n_particles))
            noise *= rt_dt * p.accel_noise_density_m_s2_rthz
            x[U:V + 1] += noise
        if p.gyro_noise_density_rad_s_rthz > 0:
            x[THETA] += (rt_dt * p.gyro_noise_density_rad_s_rthz) * self._rng.standard_normal(self.n_particles)

    def update(self, sonar_range_m: float, vehicle_depth_m: float) -> bool:
        """Weight the particles by one sonar range (eqs. 3 and 13, in the log domain).

        Returns False (and changes nothing) when there is no return (NaN range) or no depth.
        """
        if not (math.isfinite(sonar_range_m) and math.isfinite(vehicle_depth_m)):
            return False
        self._ping_var_m2 = self._ping_variance_m2()
        if self._kernels is not None:
            self._fast_step(None, 0.0, (sonar_range_m, vehicle_depth_m))
            self._after_ping(sonar_range_m, vehicle_depth_m)
            return True
        p = self._params
        expected_range_m = self._map.depth_at(self._x[EAST], self._x[NORTH])
        expected_range_m -= vehicle_depth_m
        innovation = expected_range_m - sonar_range_m
        if self._mb_row >= 0:
            phi, gain = self._mb_step
            r = self._mb_row
            b0 = self._x[r].copy()
            c0 = self._x[r + 1]
            self._x[r] = phi[0, 0] * b0 + phi[0, 1] * c0
            self._x[r + 1] = phi[1, 0] * b0 + phi[1, 1] * c0
            innovation += self._x[r]
            step = np.where(np.isfinite(innovation), innovation, 0.0)
            self._x[r] -= gain[0] * step
            self._x[r + 1] -= gain[1] * step
        log_lik = innovation * innovation
        log_lik *= -0.5 / self._ping_var_m2[0]
        # fmax maps NaN (off the map / no data) to the floor as well as capping outliers.
        np.fmax(log_lik, p.log_likelihood_floor, out=log_lik)
        self._log_w += log_lik
        # Subtracting the maximum keeps the best particle at 0: no drift towards -inf, and the
        # normalisation constant of eq. 3 is irrelevant anyway.
        self._log_w -= self._log_w.max()
        self._after_ping(sonar_range_m, vehicle_depth_m)
        return True

    def _accumulate_compass(self, compass_theta_rad: float, dt_s: float) -> None:
        """Average the compass over compass_interval_s, then fuse the mean (update_heading)."""
        p = self._params
        if p.compass_sigma_rad <= 0 or not math.isfinite(compass_theta_rad):
            return
        self._compass_sum[0] += math.sin(compass_theta_rad)
        self._compass_sum[1] += math.cos(compass_theta_rad)
        self._compass_sum[2] += dt_s
        if self._compass_sum[2] >= p.compass_interval_s - 1e-9:
            mean = math.atan2(self._compass_sum[0], self._compass_sum[1])
            self._compass_sum = [0.0, 0.0, 0.0]
            self.update_heading(mean)

    def update_heading(self, compass_theta_rad: float) -> bool:
        """Weight the particles by a compass heading (from east, counter-clockwise).

        Returns False (and changes nothing) without a reading or with compass_sigma_rad = 0.
        """
        sigma = self._params.compass_sigma_rad
        if sigma <= 0 or not math.isfinite(compass_theta_rad):
            return False
        self._normalise_log_w()
        theta = self._x[THETA] if self._cb_row < 0 else self._x[THETA] + self._x[self._cb_row]
        dtheta = _wrap_angle(theta - compass_theta_rad)
        log_lik = dtheta * dtheta
        log_lik *= -0.5 / (sigma * sigma)
        np.fmax(log_lik, self._params.log_likelihood_floor, out=log_lik)
        self._log_w += log_lik
        self._log_w -= self._log_w.max()
        self._wcache = None
        return True

    def _step_sigmas(self, dt_s: float) -> tuple[float, float, float, float, float]:
        """The densities as the kernels apply them per sample: (accel, gyro) sigmas that are
        multiplied by dt, then the position and bias-walk steps (density * sqrt(dt))."""
        p = self._params
        rt = math.sqrt(dt_s)
        return (
            p.accel_noise_density_m_s2_rthz / rt,
            p.gyro_noise_density_rad_s_rthz / rt,
            p.position_noise_density_m_rthz * rt,
            p.accel_bias_walk_m_s2_rts * rt,
            p.gyro_bias_walk_rad_s_rts * rt,
        )

    def _ping_variance_m2(self) -> tuple[float, float]:
        """(variance of this ping in the likelihood, its variance for the NIS test); also sets
        the map-error state's (phi, gain) for this ping.

        Measurement z = m(x) + b(x) - depth + n: the map's error b where the particle is, plus
        the sonar's white noise n (sigma_s, and the footprint on a slope: (slope * footprint)^2).
        Without a correlation length b is white too and simply adds map_sigma^2. With one, b is
        a smooth Gauss-Markov process along the track (:meth:`_map_error_transition`), so pings
        over the same error patch are one piece of evidence, not many, and every particle keeps
        its own estimate of (b, db/ds) (a Kalman filter per particle): their prior covariance is
        the same for every particle (it depends only on the distance flown), so the covariance,
        the gain and the likelihood's variance P_b + sigma_s^2 are shared, and only the means
        differ. This is the Rao-Blackwellised map-error state; MBARI's TRN instead
        adds a fixed map variance to every ping (Meduna, Rock, McEwen 2008), which treats
        consecutive pings over the same error as independent and makes the filter overconfident.
        """
        p = self._params
        sonar2 = p.sonar_sigma_m * p.sonar_sigma_m
        if p.footprint_m > 0:
            x = self._x
            slope = self._slope_at(float(x[EAST].mean()), float(x[NORTH].mean()))
            sonar2 += (slope * p.footprint_m) ** 2
        map2 = p.map_sigma_m * p.map_sigma_m
        if self._mb_row < 0:
            return sonar2 + map2, sonar2 + map2
        ds = max(self._distance_m - self._distance_at_ping_m, 0.0)
        self._distance_at_ping_m = self._distance_m
        phi, q = self._map_error_transition(ds)
        prior = phi @ self._mb_cov @ phi.T + q
        total = float(prior[0, 0]) + sonar2
        gain = prior[:, 0] / total
        self._mb_cov = prior - np.outer(gain, gain) * total
        self._mb_step = (phi, gain)
        # The NIS test uses the MARGINAL variance of a ping (sonar^2 + map^2) and a prediction
        # without the map-error state: b can absorb any slowly varying misfit (it is what lets
        # a lost cloud explain metres of difference), so only the unconditioned innovation tells
        # a wrong place from a wrong map. With the conditional variance (P_b + sonar^2, ~0.2 m)
        # a rightly estimated 0.5 m map error read as a 2.5-sigma innovation: false alarms on
        # a consistent filter (measured on the harbour).
        return total, sonar2 + map2

    def _map_error_prior(self) -> np.ndarray:
        """Stationary covariance of (b, db/ds): diag(sigma^2, sigma^2 / L^2)."""
        p = self._params
        var = p.map_sigma_m**2
        length = p.map_error_length_m if p.map_error_length_m > 0 else 1.0
        return np.diag([var, var / (length * length)])

    def _map_error_transition(self, ds_m: float) -> tuple[np.ndarray, np.ndarray]:
        """(Phi, Q) of the map error over ``ds_m`` of track.

        A second-order Gauss-Markov process (critically damped): correlation
        (1 + s/L) exp(-s/L), which like a survey's smooth error field is differentiable, so it
        cannot follow the terrain's small-scale relief (a first-order one, exp(-s/L), has rough
        increments and absorbed the terrain signal within a metre in trials). Its curvature at
        0 matches a Gaussian correlation exp(-s^2 / (2 L^2)) of the same L.
        """
        length = self._params.map_error_length_m
        a = ds_m / length
        e = math.exp(-a)
        phi = e * np.array([[1.0 + a, ds_m], [-a / length, 1.0 - a]])
        p_inf = self._map_error_prior()
        return phi, p_inf - phi @ p_inf @ phi.T

    def _slope_at(self, east_m: float, north_m: float) -> float:
        """|grad depth| of the map's bilinear surface at a point (0 off the map or at a hole)."""
        g_e, g_n = self._map.depth_gradient_at(east_m, north_m)
        slope = math.hypot(float(g_e), float(g_n))
        return slope if math.isfinite(slope) else 0.0

    # --- divergence -------------------------------------------------------------------------
    def _after_ping(self, sonar_range_m: float, vehicle_depth_m: float) -> None:
        """Normalised innovation squared of this ping over a subsample of the cloud (NIS test)."""
        p = self._params
        if p.nis_window_s <= 0:
            return
        idx = self._nis_idx
        self._normalise_log_w()
        self._wcache = None
        # Normalised on the subsample's own best: the cloud's best particle may not be in it, and
        # exp(log_w) of the subsample alone can underflow to all zeros.
        lw = self._log_w[idx]
        w = np.exp(lw - lw.max())
        pred = self._map.depth_at(self._x[EAST, idx], self._x[NORTH, idx]) - vehicle_depth_m
        ok = np.isfinite(pred)
        self._t_nis_s += self._dt_since_ping_s
        self._dt_since_ping_s = 0.0
        if not ok.any():
            e = math.inf  # the whole cloud is off the map or over holes: nothing predicts the ping
        else:
            w = w[ok]
            total = w.sum()
            w = w / total if total > 0 else np.full(w.size, 1.0 / w.size)
            mean = float(w @ pred[ok])
            var = float(w @ (pred[ok] - mean) ** 2)
            e = (sonar_range_m - mean) ** 2 / (self._ping_var_m2[1] + var)
        self._nis.append((self._t_nis_s, e, self._distance_m))
        horizon = self._t_nis_s - p.nis_window_s
        while self._nis and self._nis[0][0] < horizon:
            self._nis.popleft()

    def nis_status(self, quantile: float | None = None) -> tuple[float, float, int]:
        """(window mean of the NIS, its threshold at ``quantile`` (default nis_quantile), pings in
        the window); mean NaN when too few."""
        p = self._params
        quantile = p.nis_quantile if quantile is None else quantile
        n = len(self._nis)
        if p.nis_window_s <= 0 or n < p.nis_min_pings:
            return math.nan, math.inf, n
        vals = np.fromiter((e for _, e, _ in self._nis), float, n)
        mean = float(vals.mean())
        if p.map_error_length_m > 0:
            span_m = self._nis[-1][2] - self._nis[0][2]
            dof = max(1, int(span_m / p.map_error_length_m))
        else:
            dof = n
        return mean, _chi2_mean_threshold(dof, quantile), n

    @property
    def diverged(self) -> bool:
        """The innovation test says the cloud does not explain the pings (see nis_status)."""
        mean, threshold, _ = self.nis_status()
        return bool(mean > threshold)

    @property
    def divergence_confirmed(self) -> bool:
        """The innovation test fails at the stricter nis_action_quantile: act on it."""
        mean, threshold, _ = self.nis_status(self._params.nis_action_quantile)
        return bool(mean > threshold)

    def respread(self, sigma_m: float, *, sigma_theta_rad: float | None = None) -> None:
        """Recovery from a divergence: draw the cloud anew around its current estimate with a
        position spread ``sigma_m`` (and a wider heading), keeping the speed and bias estimates.

        The current mean is the last trustworthy estimate carried forward by the filter's own
        dead reckoning and updates; the spread is what the caller knows the error can be.
        """
        est = self.estimate()
        p = self._params
        th_sigma = max(p.init_sigma_theta_rad, est.theta_sigma_rad) if sigma_theta_rad is None else sigma_theta_rad
        self.reset(
            est.east_m,
            est.north_m,
            est.theta_rad,
            u_m_s=est.u_m_s,
            v_m_s=est.v_m_s,
            sigma_east_m=sigma_m,
            sigma_north_m=sigma_m,
            sigma_theta_rad=th_sigma,
            accel_bias_m_s2=(est.accel_bias_u_m_s2, est.accel_bias_v_m_s2),
            gyro_bias_rad_s=est.gyro_bias_rad_s,
        )
        self._n_respreads += 1

    @property
    def n_respreads(self) -> int:
        return self._n_respreads

    def _fast_step(self, readings, dt_s: float, sonar) -> None:
        """Fast backend: predict (readings given) and/or update (sonar given) in one kernel."""
        p = self._params
        predict = readings is not None
        update = sonar is not None
        key = int(self._rng.integers(0, 2**64, dtype=np.uint64)) if predict else 0
        sonar_m, depth_m = sonar if update else (0.0, 0.0)
        new_max = self._kernels.fused_step(
            self._x,
            self._log_w,
            key,
            bias=self._has_imu_bias,
            predict=predict,
            update=update,
            updated=p.use_updated_velocity,
            dt=dt_s,
            readings=readings if predict else (0.0, 0.0, 0.0),
            sigmas=self._step_sigmas(dt_s) if predict else (0.0, 0.0, 0.0, 0.0, 0.0),
            depth=self._depth_flat,
            geometry=self._geometry,
            shift=self._lw_shift,
            offset_m=depth_m,
            sonar_m=sonar_m,
            half_inv_var=0.5 / self._ping_var_m2[0],
            map_error=(self._mb_row, *self._mb_step) if self._mb_row >= 0 else None,
            floor=p.log_likelihood_floor,
        )
        if update:
            self._lw_shift = new_max
            self._wcache = None

    def _normalise_log_w(self) -> None:
        """Apply a pending shift (fast backend) so that the maximum log-weight is 0."""
        if self._lw_shift != 0.0:
            self._log_w -= self._lw_shift
            self._lw_shift = 0.0

    def effective_sample_size(self) -> float:
        if self._kernels is not None:
            _, s1, s2 = self._fast_weights()
            return s1 * s1 / s2
        return effective_sample_size(self._log_w)

    def maybe_resample(self) -> bool:
        """Resample if the period has elapsed or the ESS is below the threshold; True if done."""
        p = self._params
        due = p.resample_period is not None and self._samples_since_resample >= p.resample_period
        if not due and p.ess_threshold_fraction is not None:
            due = self.effective_sample_size() < p.ess_threshold_fraction * self.n_particles
        if due:
            self.resample()
        return due

    def resample(self) -> None:
        """Importance resampling (paper step 4), then uniform weights and optional roughening."""
        p = self._params
        m = self.n_particles
        ess = self.effective_sample_size()
        self._ess_collapsed = ess < p.min_ess_fraction * m
        if self._ess_collapsed:
            logger.debug("ESS collapsed to %.1f of %d particles at resampling", ess, m)
        if self._kernels is not None:
            self._fast_resample()
        else:
            weights = np.exp(self._log_w - self._log_w.max())
            weights /= weights.sum()
            indices = self._resample(weights, self._rng, m)
            self._x[...] = self._x[:, indices]
            self._log_w.fill(0.0)
            # Re-centre headings on their circular mean: bounded magnitudes (float32 precision)
            # and one branch of the angle for every particle.
            theta = self._x[THETA]
            mean_theta = math.atan2(float(np.sin(theta).mean()), float(np.cos(theta).mean()))
            theta[...] = mean_theta + _wrap_angle(theta - mean_theta)
        if p.roughening_k > 0:
            self._roughen()
        self._samples_since_resample = 0
        self._n_resamples += 1

    def _fast_weights(self) -> tuple[np.ndarray, float, float]:
        """(w, sum w, sum w^2) with w = exp(log_w - max), unnormalised (fast backend).

        Cached until the weights change, so an ESS test and the resampling or estimate that
        follows it in the same step share one pass.
        """
        if self._wcache is None:
            if self._wbuf is None:
                self._wbuf = np.empty(self.n_particles)
            s1, s2 = self._kernels.weights(self._log_w, self._lw_shift, self._wbuf)
            self._wcache = (self._wbuf, s1, s2)
        return self._wcache

    def _fast_resample(self) -> None:
        """The reference resampling with counts instead of an index array (same ancestors)."""
        m = self.n_particles
        weights, total, _ = self._fast_weights()
        if self._params.scheme == "systematic":
            # resampling.systematic's single uniform, then its counts in one pass.
            upper = self._kernels.systematic_upper(weights, self._rng.random(), m)
        else:
            indices = self._resample(weights / total, self._rng, m)
            upper = np.cumsum(np.bincount(indices, minlength=m))
        if self._scratch is None:
            self._scratch = np.empty_like(self._x)
            self._ancestors = np.empty(m, np.int32)
        self._kernels.resample_inplace(self._x, self._scratch, upper, self._ancestors)
        self._log_w.fill(0.0)
        self._lw_shift = 0.0
        self._wcache = None

    def _roughen(self) -> None:
        """Gordon et al. (1993) roughening: sigma_j = K * E_j * M^(-1/d) for each state j."""
        m = self.n_particles
        spread = self._x.max(axis=1).astype(np.float64) - self._x.min(axis=1)
        sigma = self._params.roughening_k * spread * m ** (-1.0 / self._dim)
        self._x += sigma[:, None] * self._rng.standard_normal((self._dim, m))

    def step(self, sample: SensorSample, dt_s: float, *, compass_theta_rad: float = math.nan) -> bool:
        """predict + update + maybe_resample for one sensor sample; True if it resampled.

        Every sample counts towards ``resample_period``, with or without a sonar return.

        ``sample`` carries the IMU readings over the ``dt_s`` that ends at ``sample.time_s`` and
        the sonar range taken there. A GPS fix in the sample is not used here: the caller
        re-initialises with :meth:`reset` (it owns the map's georeference and the policy).
        """
        self._dt_since_ping_s += dt_s
        if self._params.map_error_length_m > 0:
            # Distance flown by the cloud's (unweighted) mean speed: the map-error state's
            # decorrelation and the NIS test's count of independent map patches.
            self._distance_m += dt_s * math.hypot(float(self._x[U].mean()), float(self._x[V].mean()))
        if self._kernels is not None and math.isfinite(sample.sonar_range_m) and math.isfinite(sample.depth_m):
            self._check_predict_inputs(sample.accel_u_m_s2, sample.accel_v_m_s2, sample.gyro_r_rad_s, dt_s)
            readings = (sample.accel_u_m_s2, sample.accel_v_m_s2, sample.gyro_r_rad_s)
            self._last_dt_s = dt_s
            self._ping_var_m2 = self._ping_variance_m2()
            self._fast_step(readings, dt_s, (sample.sonar_range_m, sample.depth_m))  # one pass
            self._after_ping(sample.sonar_range_m, sample.depth_m)
        else:
            self.predict(sample.accel_u_m_s2, sample.accel_v_m_s2, sample.gyro_r_rad_s, dt_s)
            self.update(sample.sonar_range_m, sample.depth_m)
        self._accumulate_compass(compass_theta_rad, dt_s)
        self._samples_since_resample += 1
        return self.maybe_resample()

    # --- belief -----------------------------------------------------------------------------
    def estimate(self) -> NavEstimate:
        """Weighted mean and spread of the particles (eq. 2 with the current weights)."""
        if self._kernels is not None:
            return self._fast_estimate()
        w = np.exp(self._log_w - self._log_w.max())
        w /= w.sum()
        x = self._x.astype(np.float64, copy=False)
        east = float(w @ x[EAST])
        north = float(w @ x[NORTH])
        u = float(w @ x[U])
        v = float(w @ x[V])
        sin_t = np.sin(x[THETA])
        cos_t = np.cos(x[THETA])
        theta = math.atan2(float(w @ sin_t), float(w @ cos_t))
        dtheta = _wrap_angle(x[THETA] - theta)
        theta_sigma = math.sqrt(float(w @ (dtheta * dtheta)))
        de = x[EAST] - east
        dn = x[NORTH] - north
        wde = w * de
        var_e = float(wde @ de)
        cov_en = float(wde @ dn)
        var_n = float((w * dn) @ dn)
        ess = float(1.0 / (w @ w))
        biases = {}
        if self._has_imu_bias:
            biases = dict(
                accel_bias_u_m_s2=float(w @ x[BIAS_AU]),
                accel_bias_v_m_s2=float(w @ x[BIAS_AV]),
                gyro_bias_rad_s=float(w @ x[BIAS_G]),
            )
        return self._make_estimate(east, north, theta, u, v, var_e, cov_en, var_n, theta_sigma, ess, biases)

    def _fast_estimate(self) -> NavEstimate:
        """estimate() in two fused passes (weighted sums, then central moments)."""
        w, _, _ = self._fast_weights()
        sums, central = self._kernels.estimate_moments(self._x, w)
        d = self._dim
        total = sums[0]
        mean = sums[2 : 2 + d] / total
        theta = math.atan2(float(sums[2 + d]), float(sums[3 + d]))
        var_e, cov_en, var_n, dtheta2 = central(float(mean[EAST]), float(mean[NORTH]), theta) / total
        ess = float(total * total / sums[1])
        biases = {}
        if self._has_imu_bias:
            biases = dict(
                accel_bias_u_m_s2=float(mean[BIAS_AU]),
                accel_bias_v_m_s2=float(mean[BIAS_AV]),
                gyro_bias_rad_s=float(mean[BIAS_G]),
            )
        return self._make_estimate(
            float(mean[EAST]), float(mean[NORTH]), theta, float(mean[U]), float(mean[V]),
            float(var_e), float(cov_en), float(var_n), math.sqrt(max(float(dtheta2), 0.0)), ess, biases,
        )

    def _make_estimate(self, east, north, theta, u, v, var_e, cov_en, var_n, theta_sigma, ess, biases) -> NavEstimate:
        p = self._params
        m = self.n_particles
        # 1 <= ESS <= M exactly; uniform weights can round to M (1 + 1e-16) otherwise.
        ess = min(max(ess, 1.0), float(m))
        cov = np.array([[var_e, cov_en], [cov_en, var_n]])
        cov.setflags(write=False)
        half_trace = 0.5 * (var_e + var_n)
        lam_max = half_trace + math.hypot(0.5 * (var_e - var_n), cov_en)
        spread = 2.0 * math.sqrt(max(lam_max, 0.0))
        nis_mean, nis_threshold, _ = self.nis_status()
        diverged = bool(nis_mean > nis_threshold)
        localised = spread <= p.not_localised_spread_m and not self._ess_collapsed and not diverged
        if localised != self._was_localised:
            logger.debug(
                "particle filter %s (spread %.2f m, ESS %.1f)",
                "localised" if localised else "NOT localised",
                spread,
                ess,
            )
            self._was_localised = localised
        return NavEstimate(
            **biases,
            east_m=east,
            north_m=north,
            theta_rad=float(_wrap_angle(theta)),
            u_m_s=u,
            v_m_s=v,
            covariance_en_m2=cov,
            theta_sigma_rad=theta_sigma,
            ess=ess,
            ess_fraction=ess / m,
            spread_m=spread,
            localised=localised,
            samples_since_resample=self._samples_since_resample,
            nis_mean=nis_mean,
            diverged=diverged,
        )
