"""The autopilot's parameter table and its mapping onto the components' frozen dataclasses.

Every parameter is a real setting of a component; a set is validated twice: by the table's own
range, then by building the component's parameter dataclass (``ParticleFilterParams``,
``GuidanceParams``, ``PlannerParams``, ``AutopilotConfig``), whose ValueError message becomes the
STATUSTEXT of a refused PARAM_SET.

When a new value is used:

- FS_*: immediately;
- PLN_* and NAV_DEPTH: with the next goal (a route is planned for one depth and one set of
  planner weights; changing them under a route being flown would not re-plan it);
- PF_* and GUID_*: at the next GPS (re)initialisation at the surface, where the navigation core
  is rebuilt with them (immediately while the vehicle is at rest at the surface). AutopilotCore
  takes its configuration at construction and a particle cloud cannot be moved into a new core,
  so they cannot change mid-dive.

Defaults: the filter the autopilot core flies with on this map's kind of map
(:func:`autopilot.core.filter_params_for` of :func:`mission.flight_profile.profile_for`): on the
built-in toy and regional maps the paper's M = 200 and resampling period 130 plus per-particle IMU
bias states (:func:`autopilot.core.terrain_nav_filter_params`); on survey maps (file maps with
cells <= 50 m) 5000 particles, ESS resampling at M/2, the map's survey error as a state and the
compass fused underwater. The PF_* values of the table are overrides of that profile's filter, so
the settings no parameter exposes (process-noise densities, bias walks, the not-localised
threshold) stay the profile's. The paper's planner (alpha 0.3, lambda_G 100, lambda_c 1, gamma 1)
and depth (20 m). GUID_SPEED, GUID_LOOKAHEAD and GUID_ACC_RAD default to the map's flight
profile, as ``lauv-reproduce`` flies it (toy 1.5 m/s, 5 m, 1 m; survey maps 1.5 m/s, 20 m, 10 m;
the Salish Sea 1.5 m/s, 400 m, 300 m).

FS_NAV_ACTION (modelled on ArduSub's FS_EKF_ACTION) says what the navigator does when the filter
fails its innovation test (:mod:`autopilot.service.navigator`): 0 re-spread the cloud and go on,
at most once per FS_NAV_RESPREAD seconds of simulation time; 1 surface for a GPS fix.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from functools import partial

from autopilot.envelope import EnvelopeParams
from autopilot.core import AutopilotConfig, filter_params_for, planner_params_for, terrain_nav_filter_params
from autopilot.guidance import GuidanceParams
from autopilot.localizer import ParticleFilterParams
from autopilot.planner import PlannerParams
from autopilot.replanning import ReplanParams
from autopilot.service.params import ParamKind, ParamSpec, to_float32
from mission.bathymetry import BathymetryMap
from mission.flight_profile import PROFILES, profile_for

AT_SURFACE = "at the next GPS fix at the surface"
NEXT_GOAL = "with the next goal"

INT = ParamKind.INT32
REAL = ParamKind.REAL32

FS_GCS_CONTINUE = 0
FS_GCS_SURFACE = 1
FS_NAV_RESPREAD = 0  # FS_NAV_ACTION: re-spread the particle cloud and continue
FS_NAV_SURFACE = 1  # FS_NAV_ACTION: surface for a GPS fix

PF_PARTICLES_MAX = 100_000
MAX_DEPTH_M = 100.0  # the LAUV's rating (navigator.MAX_DEPTH_M)
ACTIONS_TEXT = "0 report, 1 RTL to the nearest rally point (home if none) or surface, 2 surface, 4 hold (ArduPilot's numbers)"
PAYOFF_CODES = {"threshold": 0, "information": 1}  # PLN_PAYOFF


def default_lookahead_m(bathymetry: BathymetryMap) -> float:
    """The map's flight profile's LOS lookahead (mission.flight_profile), as lauv-reproduce flies."""
    return profile_for(bathymetry).lookahead_m


def default_acceptance_radius_m(bathymetry: BathymetryMap) -> float:
    return profile_for(bathymetry).acceptance_radius_m


def default_cruise_speed_m_s(bathymetry: BathymetryMap) -> float:
    return profile_for(bathymetry).cruise_speed_m_s


def _filter_builder(
    bathymetry: BathymetryMap | None,
) -> tuple[Callable[..., ParticleFilterParams], ParticleFilterParams]:
    """(build(**overrides), the defaults) of the filter for this map's flight profile.

    ``bathymetry=None``: the paper's maps' filter (:func:`terrain_nav_filter_params`), for callers
    that have no map (it is also what the toy profile gives)."""
    if bathymetry is None:
        return terrain_nav_filter_params, terrain_nav_filter_params()
    build = partial(filter_params_for, profile_for(bathymetry), bathymetry)
    return build, build()


def default_filter_params(bathymetry: BathymetryMap) -> ParticleFilterParams:
    """The filter the PF_* defaults describe on this map (its flight profile's)."""
    return _filter_builder(bathymetry)[1]


def param_specs(bathymetry: BathymetryMap) -> list[ParamSpec]:
    """The table, in the order ground stations list it (grouped by prefix)."""
    big = 1e6
    pf = default_filter_params(bathymetry)
    profile = profile_for(bathymetry)
    env = EnvelopeParams()
    return [
        ParamSpec(name="SYSID_THISMAV", kind=INT, default=1, min_value=1, max_value=255, read_only=True,
                  description="MAVLink system id (read-only: set with --sysid)"),
        ParamSpec(name="NAV_DEPTH", kind=REAL, default=20.0, min_value=0.0, max_value=100.0, units="m",
                  takes_effect=NEXT_GOAL, description="mission depth a goal is flown at (positive down)"),
        ParamSpec(name="PF_PARTICLES", kind=INT, default=pf.n_particles, min_value=10, max_value=PF_PARTICLES_MAX,
                  takes_effect=AT_SURFACE, description="particle filter: number of particles M"),
        ParamSpec(name="PF_SONAR_SIGMA", kind=REAL, default=pf.sonar_sigma_m, min_value=0.01, max_value=100.0,
                  units="m", takes_effect=AT_SURFACE,
                  description="particle filter: sonar likelihood sigma_w (eq. 3)"),
        ParamSpec(name="PF_RESAMPLE_PER", kind=INT, default=pf.resample_period or 0, min_value=0, max_value=100000,
                  takes_effect=AT_SURFACE, description="particle filter: resample every N samples (0 = never by period)"),
        ParamSpec(name="PF_ESS_FRAC", kind=REAL, default=pf.ess_threshold_fraction or 0.0, min_value=0.0,
                  max_value=1.0, takes_effect=AT_SURFACE,
                  description="particle filter: also resample when ESS < this * M (0 = off)"),
        ParamSpec(name="PF_BIAS_EST", kind=INT, default=int(pf.estimate_imu_bias), min_value=0, max_value=1,
                  takes_effect=AT_SURFACE, description="particle filter: estimate IMU biases (1) or not (0, the paper)"),
        ParamSpec(name="PF_MAP_SIGMA", kind=REAL, default=pf.map_sigma_m, min_value=0.0, max_value=100.0, units="m",
                  takes_effect=AT_SURFACE,
                  description="particle filter: the map's vertical error, 1 sigma (0 = a perfect map)"),
        ParamSpec(name="PF_MAP_CORR", kind=REAL, default=pf.map_error_length_m, min_value=0.0, max_value=big,
                  units="m", takes_effect=AT_SURFACE,
                  description="particle filter: correlation length of the map error (0 = white, per ping)"),
        ParamSpec(name="PF_COMPASS_SIG", kind=REAL, default=math.degrees(pf.compass_sigma_rad), min_value=0.0,
                  max_value=180.0, units="deg", takes_effect=AT_SURFACE,
                  description="particle filter: compass heading sigma underwater (0 = off: IMU-only heading)"),
        ParamSpec(name="PF_CMP_DEV_SIG", kind=REAL, default=math.degrees(pf.compass_bias_sigma_rad), min_value=0.0,
                  max_value=45.0, units="deg", takes_effect=AT_SURFACE,
                  description="particle filter: prior sigma of the compass's constant deviation (a state; 0 = none)"),
        ParamSpec(name="PLN_AWARE", kind=INT, default=1, min_value=0, max_value=1, takes_effect=NEXT_GOAL,
                  description="planner: 1 localization-aware MDP route, 0 shortest route"),
        ParamSpec(name="PLN_ALPHA", kind=REAL, default=0.3, min_value=0.0, max_value=1.0, takes_effect=NEXT_GOAL,
                  description="planner: terrain-importance threshold alpha"),
        ParamSpec(name="PLN_LAMBDA_G", kind=REAL, default=100.0, min_value=0.0, max_value=big, takes_effect=NEXT_GOAL,
                  description="planner: goal payoff lambda_G"),
        ParamSpec(name="PLN_LAMBDA_C", kind=REAL, default=1.0, min_value=0.0, max_value=1.0, takes_effect=NEXT_GOAL,
                  description="planner: per-cell cost lambda_c"),
        ParamSpec(name="PLN_GAMMA", kind=REAL, default=1.0, min_value=0.0, max_value=1.0, takes_effect=NEXT_GOAL,
                  description="planner: discount gamma"),
        ParamSpec(name="PLN_CLEARANCE", kind=REAL, default=2.0, min_value=0.0, max_value=100.0, units="m",
                  takes_effect=NEXT_GOAL, description="planner: seafloor clearance below the mission depth"),
        ParamSpec(name="PLN_PAYOFF", kind=INT, default=PAYOFF_CODES[profile.planner_payoff], min_value=0, max_value=1,
                  takes_effect=NEXT_GOAL,
                  description="planner: terrain payoff, 0 threshold on the slope (the paper), 1 sonar information"),
        ParamSpec(name="PLN_TERR_QUANT", kind=REAL, default=profile.terrain_quantile, min_value=0.01, max_value=1.0,
                  takes_effect=NEXT_GOAL,
                  description="planner: threshold payoff's slope normalisation quantile (1 = the map's steepest cell)"),
        ParamSpec(name="PLN_INFO_SIGMA", kind=REAL, default=profile.information_sigma_m, min_value=0.01, max_value=big,
                  units="m", takes_effect=NEXT_GOAL,
                  description="planner: information payoff counts a cell half where one crossing gives this accuracy"),
        ParamSpec(name="PLN_HAZ_MARGIN", kind=REAL, default=profile.hazard_margin_m, min_value=0.0, max_value=big,
                  units="m", takes_effect=NEXT_GOAL,
                  description="planner: routes keep at least this far from shallow water, land and the map edge"),
        ParamSpec(name="PLN_HAZ_SOFT", kind=REAL, default=profile.hazard_soft_m, min_value=0.0, max_value=big,
                  units="m", takes_effect=NEXT_GOAL,
                  description="planner: width of the soft cost beyond the hazard margin (0 = none)"),
        ParamSpec(name="PLN_REPLAN", kind=INT, default=1, min_value=0, max_value=1,
                  description="planner: 1 replan over informative terrain when the filter weakens, 0 never"),
        ParamSpec(name="PLN_REPLAN_SPRD", kind=REAL, default=profile.replan_spread_m, min_value=0.1, max_value=big,
                  units="m", description="planner: replan when the filter's 2-sigma spread exceeds this"),
        ParamSpec(name="GUID_SPEED", kind=REAL, default=default_cruise_speed_m_s(bathymetry), min_value=0.0, max_value=1.6, units="m/s",
                  takes_effect=AT_SURFACE, description="guidance: cruise speed (1.6 m/s is full thrust)"),
        ParamSpec(name="GUID_LOOKAHEAD", kind=REAL, default=default_lookahead_m(bathymetry), min_value=0.0,
                  max_value=big, units="m", takes_effect=AT_SURFACE, description="guidance: LOS lookahead"),
        ParamSpec(name="GUID_ACC_RAD", kind=REAL, default=default_acceptance_radius_m(bathymetry), min_value=0.0,
                  max_value=big, units="m", takes_effect=AT_SURFACE, description="guidance: waypoint acceptance radius"),
        ParamSpec(name="FS_GCS_ENABLE", kind=INT, default=FS_GCS_CONTINUE, min_value=0, max_value=1,
                  description="ground-station loss: 0 continue (warn), 1 surface"),
        ParamSpec(name="FS_GCS_TIMEOUT", kind=REAL, default=5.0, min_value=1.0, max_value=600.0, units="s",
                  description="ground-station loss after this long without a GCS HEARTBEAT (wall clock)"),
        ParamSpec(name="FS_SIM_TIMEOUT", kind=REAL, default=2.0, min_value=0.1, max_value=600.0, units="s",
                  description="simulator loss after this long without a sensor frame (wall clock)"),
        ParamSpec(name="FS_NAV_ACTION", kind=INT, default=FS_NAV_RESPREAD, min_value=0, max_value=1,
                  description="navigation diverged (innovation test failed): 0 re-spread the particles, 1 surface"),
        ParamSpec(name="FS_NAV_RESPREAD", kind=REAL, default=30.0, min_value=1.0, max_value=3600.0, units="s",
                  description="FS_NAV_ACTION 0: at most one re-spread per this long (simulation time)"),
        # The safety envelope (autopilot.envelope; docs/autopilot.md "Safety envelope"). FENCE_* are
        # ArduSub's names and numbers where ArduSub has them.
        ParamSpec(name="FENCE_ENABLE", kind=INT, default=0, min_value=0, max_value=1,
                  description="fences (depth, FENCE_RADIUS, uploaded polygons/circles): 0 off, 1 on"),
        ParamSpec(name="FENCE_TYPE", kind=INT, default=env.fence_types, min_value=0, max_value=15,
                  description="fence types, bitmask: 2 circle of FENCE_RADIUS around home, 4 uploaded "
                              "polygons/circles, 8 depth (FENCE_ALT_MIN); 1 (max altitude) is ignored"),
        ParamSpec(name="FENCE_ACTION", kind=INT, default=env.fence_action, min_value=0, max_value=4,
                  description=f"fence breach: {ACTIONS_TEXT}"),
        ParamSpec(name="FENCE_ALT_MIN", kind=REAL, default=-env.max_depth_m, min_value=-MAX_DEPTH_M, max_value=0.0,
                  units="m", description="depth fence: minimum altitude = -maximum depth (ArduSub's)"),
        ParamSpec(name="FENCE_RADIUS", kind=REAL, default=env.radius_m, min_value=1.0, max_value=big, units="m",
                  description="circle fence: maximum distance from home"),
        ParamSpec(name="FENCE_MARGIN", kind=REAL, default=env.margin_m, min_value=0.0, max_value=big, units="m",
                  takes_effect=NEXT_GOAL, description="routes keep at least this far from fences"),
        ParamSpec(name="FENCE_SIGMA", kind=REAL, default=env.sigma_k, min_value=0.0, max_value=10.0,
                  description="a fence is breached when the filter's k-sigma ellipse reaches beyond it (k); routes "
                              "keep k x the expected position error from fences"),
        ParamSpec(name="FENCE_PART_FRAC", kind=REAL, default=env.particle_fraction, min_value=0.0, max_value=1.0,
                  description="... or when more than this fraction of the particle weight is beyond it (1 = off)"),
        ParamSpec(name="FENCE_PRED_S", kind=REAL, default=env.predict_s, min_value=0.0, max_value=600.0, units="s",
                  description="warn of a breach predicted this far ahead along the route (0 = off)"),
        ParamSpec(name="ENV_MIN_ALT", kind=REAL, default=env.min_altitude_m, min_value=0.0, max_value=MAX_DEPTH_M,
                  units="m", description="minimum altitude above the seafloor (sonar; the map under the cloud "
                                         "without a return); 0 = off"),
        ParamSpec(name="ENV_ALT_ACTION", kind=INT, default=env.altitude_action, min_value=0, max_value=4,
                  description=f"ENV_MIN_ALT breach: {ACTIONS_TEXT}"),
        ParamSpec(name="ENV_MAX_TIME", kind=REAL, default=env.max_time_s, min_value=0.0, max_value=1e7, units="s",
                  description="maximum mission time since arming (simulation time); 0 = off"),
        ParamSpec(name="ENV_TIME_ACTION", kind=INT, default=env.time_action, min_value=0, max_value=4,
                  description=f"ENV_MAX_TIME reached: {ACTIONS_TEXT}"),
    ]


def _real(values: Mapping[str, float], name: str, default: float) -> float:
    """A REAL32 parameter. The table stores the profile's default rounded to float32, so a value
    equal to that rounding IS the default and gets the profile's exact float64 value: the table's
    defaults then build exactly the profile's filter (the same config, not a float32 neighbour)."""
    value = float(values[name])
    return default if to_float32(default) == value else value


def _radians(values: Mapping[str, float], name: str, default_rad: float) -> float:
    """A REAL32 parameter in degrees, as radians (the default kept exact, as in :func:`_real`)."""
    value = float(values[name])
    return default_rad if to_float32(math.degrees(default_rad)) == value else math.radians(value)


def filter_params(values: Mapping[str, float], bathymetry: BathymetryMap | None = None) -> ParticleFilterParams:
    """The filter of the map's flight profile with the table's PF_* values as overrides
    (``bathymetry=None``: the paper's maps' filter)."""
    build, base = _filter_builder(bathymetry)
    period = int(values["PF_RESAMPLE_PER"])
    ess = _real(values, "PF_ESS_FRAC", base.ess_threshold_fraction or 0.0)
    return build(
        n_particles=int(values["PF_PARTICLES"]),
        sonar_sigma_m=_real(values, "PF_SONAR_SIGMA", base.sonar_sigma_m),
        resample_period=period if period > 0 else None,
        ess_threshold_fraction=ess if ess > 0 else None,
        estimate_imu_bias=bool(int(values["PF_BIAS_EST"])),
        map_sigma_m=_real(values, "PF_MAP_SIGMA", base.map_sigma_m),
        map_error_length_m=_real(values, "PF_MAP_CORR", base.map_error_length_m),
        compass_sigma_rad=_radians(values, "PF_COMPASS_SIG", base.compass_sigma_rad),
        compass_bias_sigma_rad=_radians(values, "PF_CMP_DEV_SIG", base.compass_bias_sigma_rad),
    )


def guidance_params(values: Mapping[str, float]) -> GuidanceParams:
    return GuidanceParams(
        cruise_speed_m_s=float(values["GUID_SPEED"]),
        lookahead_m=float(values["GUID_LOOKAHEAD"]),
        acceptance_radius_m=float(values["GUID_ACC_RAD"]),
    )


def planner_params(values: Mapping[str, float], bathymetry: BathymetryMap | None = None) -> PlannerParams:
    """The map's flight profile's planner (:func:`autopilot.core.planner_params_for`) with the
    table's PLN_* values, and the noise figures of the filter the PF_* values describe
    (``bathymetry=None``: the toy profile's)."""
    profile = profile_for(bathymetry) if bathymetry is not None else PROFILES["toy"]
    payoff = {code: name for name, code in PAYOFF_CODES.items()}[int(values["PLN_PAYOFF"])]
    return planner_params_for(
        profile,
        filter_params(values, bathymetry),
        alpha=float(values["PLN_ALPHA"]),
        lambda_goal=float(values["PLN_LAMBDA_G"]),
        lambda_cost=float(values["PLN_LAMBDA_C"]),
        gamma=float(values["PLN_GAMMA"]),
        clearance_m=float(values["PLN_CLEARANCE"]),
        payoff=payoff,
        terrain_quantile=_real(values, "PLN_TERR_QUANT", profile.terrain_quantile),
        information_sigma_m=_real(values, "PLN_INFO_SIGMA", profile.information_sigma_m),
        hazard_margin_m=_real(values, "PLN_HAZ_MARGIN", profile.hazard_margin_m),
        hazard_soft_m=_real(values, "PLN_HAZ_SOFT", profile.hazard_soft_m),
        ping_spacing_m=float(values["GUID_SPEED"]) * profile.dt_s if float(values["GUID_SPEED"]) > 0
        else profile.cruise_speed_m_s * profile.dt_s,
    )


def replan_params(values: Mapping[str, float]) -> ReplanParams:
    return ReplanParams(enabled=bool(int(values["PLN_REPLAN"])), spread_threshold_m=float(values["PLN_REPLAN_SPRD"]))


def autopilot_config(values: Mapping[str, float], bathymetry: BathymetryMap | None = None) -> AutopilotConfig:
    return AutopilotConfig(
        filter=filter_params(values, bathymetry),
        guidance=guidance_params(values),
        vehicle_depth_m=float(values["NAV_DEPTH"]),
    )


def envelope_params(values: Mapping[str, float]) -> EnvelopeParams:
    """The safety envelope's settings (its ValueError refuses e.g. FENCE_ACTION 3)."""
    return EnvelopeParams(
        fence_enabled=bool(int(values["FENCE_ENABLE"])),
        fence_types=int(values["FENCE_TYPE"]),
        fence_action=int(values["FENCE_ACTION"]),
        max_depth_m=-float(values["FENCE_ALT_MIN"]),
        radius_m=float(values["FENCE_RADIUS"]),
        margin_m=float(values["FENCE_MARGIN"]),
        sigma_k=float(values["FENCE_SIGMA"]),
        particle_fraction=float(values["FENCE_PART_FRAC"]),
        predict_s=float(values["FENCE_PRED_S"]),
        min_altitude_m=float(values["ENV_MIN_ALT"]),
        altitude_action=int(values["ENV_ALT_ACTION"]),
        max_time_s=float(values["ENV_MAX_TIME"]),
        time_action=int(values["ENV_TIME_ACTION"]),
    )


def validate(values: Mapping[str, float], bathymetry: BathymetryMap | None = None) -> None:
    """Raise the components' ValueError if the table would not build their configurations."""
    autopilot_config(values, bathymetry)
    planner_params(values, bathymetry)
    replan_params(values)
    envelope_params(values)


def validator(bathymetry: BathymetryMap) -> Callable[[Mapping[str, float]], None]:
    """``validate`` for this map, as ``ParamTable(validate=...)`` takes it."""
    return partial(validate, bathymetry=bathymetry)
