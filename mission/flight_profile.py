"""Flight profiles: the settings a flight on a kind of map is run with, the same for ``lauv-sitl``,
``lauv-reproduce`` and the autopilot's parameter defaults.

A profile is plain numbers (both processes import :mod:`mission`; the autopilot turns the
filter's part into its ``ParticleFilterParams`` in :func:`autopilot.core.filter_params_for`).

Kinds:

- ``toy``: the paper's Fig. 2 map, flown as the paper's experiment (50 Hz, perfect map, IMU-only
  filter: its results are the reproduction's);
- ``regional``: coarse open-sea grids (GEBCO class, the built-in Salish Sea, cells > 50 m);
- ``survey``: harbour and survey grids (multibeam / single-beam surveys, cells <= 50 m), e.g.
  the Leixoes maps: 10 Hz, a 2-minute rest alignment, the map's survey error modelled, the
  compass fused underwater, and by default a simulated seafloor that differs from the map.

Noise scaling. The paper's Table 1 sigmas are read as per-sample values at 50 Hz (the toy's
rate, where the paper's numbers reproduce). The same sensor sampled every ``dt_s`` has per-sample
sigmas scaled by sqrt(0.02 / dt_s) (an IMU averages its internal samples): :func:`imu_noise_scale`,
which ``sim_vehicle.sensors.table1_imu`` applies for ``lauv-sim --dt`` and ``lauv-reproduce``.
Biases do not scale.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mission.bathymetry import BathymetryMap

__all__ = ["FlightProfile", "PROFILES", "TABLE1_SAMPLE_TIME_S", "imu_noise_scale", "profile_for", "profile_kind"]

TABLE1_SAMPLE_TIME_S = 0.02  # Table 1 read as per-sample sigmas at the toy's 50 Hz
REGIONAL_MIN_CELL_M = 50.0  # file maps with coarser cells than this are "regional"


def imu_noise_scale(dt_s: float) -> float:
    """Factor on Table 1's per-sample sigmas for a sensor sampled every ``dt_s``."""
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
    return math.sqrt(TABLE1_SAMPLE_TIME_S / dt_s)


@dataclass(frozen=True, kw_only=True)
class FlightProfile:
    kind: str
    dt_s: float  # simulator and filter sample time
    calibration_s: float  # rest alignment of the IMU biases before the run
    cruise_speed_m_s: float
    lookahead_m: float  # LOS guidance
    acceptance_radius_m: float
    goal_radius_m: float  # the truth must come this close to the goal for a run to count as reached
    sonar_max_range_m: float
    time_budget_factor: float  # flight-time limit = factor * planned length / speed (+ margin)
    # The simulated seafloor for evaluation (sim_vehicle.world): error added to the map.
    world_error_m: float
    world_error_length_cells: float  # correlation length, in map cells
    # The simulated compass's constant deviation is drawn per run from N(0, this).
    world_compass_bias_deg: float
    # The filter's part (autopilot.core.filter_params_for).
    particles: int
    map_sigma_m: float  # the survey's vertical error the filter assumes (0 = perfect map)
    map_error_length_cells: float  # its correlation length, in map cells
    compass_sigma_deg: float  # 0 = the paper's IMU-only prediction
    compass_bias_sigma_deg: float  # the filter's prior on the compass's constant deviation
    sonar_sigma_m: float
    # The planner's part (autopilot.core.planner_params_for, autopilot.route_costs).
    planner_payoff: str  # "threshold" (Algorithm 1) or "information"
    terrain_quantile: float  # the threshold payoff's normalisation (1.0 = the map's peak, the paper)
    information_sigma_m: float  # the information payoff counts a cell one half at this accuracy
    hazard_margin_m: float  # no route nearer a hazard; ~2 x the position error expected here
    # The position error expected here, 1 sigma (m): routes keep FENCE_SIGMA x this from geofences
    # (autopilot.envelope.planning_margin_m). Toy 1 m and survey 5 m (the ~5 m RMSE measured on
    # the harbour runs, half their hazard margin); regional 0: not measured there, the live
    # estimate's sigma is used alone.
    position_sigma_m: float
    hazard_soft_m: float  # a soft cost beyond it, over this width
    replan_spread_m: float  # replan over informative terrain when the 2-sigma spread exceeds this

    def world_error_length_m(self, bathymetry: BathymetryMap) -> float:
        return self.world_error_length_cells * bathymetry.cell_m

    def map_error_length_m(self, bathymetry: BathymetryMap) -> float:
        return self.map_error_length_cells * bathymetry.cell_m


PROFILES: dict[str, FlightProfile] = {
    "toy": FlightProfile(
        kind="toy", dt_s=0.02, calibration_s=20.0, cruise_speed_m_s=1.5, lookahead_m=5.0,
        acceptance_radius_m=1.0, goal_radius_m=3.0, sonar_max_range_m=200.0, time_budget_factor=3.0,
        world_error_m=0.0, world_error_length_cells=2.0, world_compass_bias_deg=0.0,
        particles=200, map_sigma_m=0.0, map_error_length_cells=0.0, compass_sigma_deg=0.0, compass_bias_sigma_deg=0.0,
        sonar_sigma_m=0.5,
        planner_payoff="threshold", terrain_quantile=1.0, information_sigma_m=1.0,
        hazard_margin_m=2.0, hazard_soft_m=2.0, replan_spread_m=4.0, position_sigma_m=1.0,
    ),
    "regional": FlightProfile(
        kind="regional", dt_s=1.0, calibration_s=60.0, cruise_speed_m_s=1.5, lookahead_m=400.0,
        acceptance_radius_m=300.0, goal_radius_m=1000.0, sonar_max_range_m=2000.0, time_budget_factor=2.0,
        world_error_m=0.0, world_error_length_cells=2.0, world_compass_bias_deg=0.0,
        particles=200, map_sigma_m=0.0, map_error_length_cells=0.0, compass_sigma_deg=0.0, compass_bias_sigma_deg=0.0,
        sonar_sigma_m=0.5,
        planner_payoff="threshold", terrain_quantile=1.0, information_sigma_m=300.0,
        hazard_margin_m=0.0, hazard_soft_m=0.0, replan_spread_m=3000.0, position_sigma_m=0.0,
    ),
    # Harbour surveys. 10 Hz keeps a 30-minute flight affordable; two minutes at rest bring the
    # gyro bias residual to ~0.0013 rad/s (Table 1 at 10 Hz); 1.5 m/s is the LAUV's cruise. The
    # survey error (0.3 m, two cells) is a multibeam harbour survey's (terrain-nav-theory.md);
    # the filter assumes 1.5 x that (0.45 m): its along-track error model (a smooth
    # Gauss-Markov process) is not the 2-D field, and with 0.3 m it was overconfident on 2 of 4
    # harbour runs (consistency 0.47, 0.55) where 0.45 m gave 0.98-0.99 at the same accuracy;
    # the compass sigma (2 deg) is above the simulated magnetometer's 1.1 deg on purpose: the
    # autopilot's noise figures are not the simulator's. A compass keeps a deviation of a degree
    # or two after calibration (simulated: N(0, 1.5 deg) per run; the filter's prior 2 deg).
    "survey": FlightProfile(
        kind="survey", dt_s=0.1, calibration_s=120.0, cruise_speed_m_s=1.5, lookahead_m=20.0,
        acceptance_radius_m=10.0, goal_radius_m=30.0, sonar_max_range_m=200.0, time_budget_factor=2.0,
        world_error_m=0.3, world_error_length_cells=2.0, world_compass_bias_deg=1.5,
        particles=10000, map_sigma_m=0.45, map_error_length_cells=2.0, compass_sigma_deg=2.0, compass_bias_sigma_deg=2.0,
        sonar_sigma_m=0.2,
        planner_payoff="information", terrain_quantile=0.95, information_sigma_m=10.0,
        hazard_margin_m=10.0, hazard_soft_m=20.0, replan_spread_m=30.0, position_sigma_m=5.0,
    ),
}
_BUILTIN_KINDS = {"toy": "toy", "salish-sea": "regional"}


def profile_kind(bathymetry: BathymetryMap) -> str:
    """The profile kind of a map: built-ins by name (their ``source`` says "built-in"), files by
    cell size."""
    if bathymetry.source.startswith("built-in") and bathymetry.name in _BUILTIN_KINDS:
        return _BUILTIN_KINDS[bathymetry.name]
    return "regional" if bathymetry.cell_m > REGIONAL_MIN_CELL_M else "survey"


def profile_for(bathymetry: BathymetryMap) -> FlightProfile:
    return PROFILES[profile_kind(bathymetry)]
