"""A campaign spec (TOML) and its expansion to runs, each identified by a hash of its settings.

A spec::

    [campaign]
    name = "particles-vs-error"
    mode = "in-process"        # or "sitl": every run a lauv-sim + lauv-autopilot process pair
    keep_tracks = false        # true: store each run's tracks and particle snapshots (run figures)
    harbour_map = "apdl-large.npz"   # for the harbour-* named routes (default: lauv-reproduce's)

    [axes]                     # the runs are the cartesian product of these
    maps = ["toy", "survey.npz"]     # built-in names or files (relative to this file)
    routes = [
        { name = "short", start_en_m = [15.0, 15.0], goal_en_m = [40.0, 20.0] },
        "toy-localization-aware",    # a scenario of experiments.reproduce, or its base ("toy")
    ]
    planners = ["shortest", "localization-aware"]
    particles = [200, 1000]
    world_error_m = [0.0, 0.3]       # the simulated seafloor's error against the map (sigma)
    seeds = { start = 0, count = 20 } # or a list [0, 1, 2]

    [fixed]                    # any experiments.reproduce.Scenario field, nested ones dotted
    calibration_s = 20.0
    "planner_params.payoff" = "information"

Routes given as start/goal pairs run on every map of ``maps`` (or only on their own ``map =``),
with the map's flight profile (:func:`experiments.reproduce.profile_scenario`, the settings
``lauv-sitl`` flies); named routes bring their own map and settings (``lauv-reproduce``'s
scenarios). A base name (``toy``, ``harbour``, ``harbour-channel``, ``salish-sea``) takes its
planner from ``planners``; a full name (``toy-shortest``) keeps its own. Missing axes: the
scenario's own value (planner ``shortest`` for start/goal routes, seed 0). Settings are applied
in this order: the route's scenario, ``[fixed]``, then the axes (an axis and a fixed setting of
the same field is an error).

What is hashed (:func:`run_settings`): a canonical JSON (sorted keys, no spaces, tuples as lists,
ints written for float fields turned into floats) of everything the result depends on: the hash
schema (:data:`HASH_SCHEMA`) and the package version; the mode and the seed; the map by identity
(a built-in's name, a file's SHA-256, never its path); every field of the resolved Scenario
except its name and description (the filter, the IMU noise, the planner, the world's error with
its correlation length resolved from the map's cells), and the defaults the run resolves them
against (the sonar, the vehicle, the compass, the loop's time budget and snapshot times). A SITL
run hashes its lauv-sitl argument vector (the map by identity) and the map's flight profile
instead, since that is what the two processes fly. Labels (route names) are not hashed: two
routes with the same coordinates are the same run. Code changes are seen only through the
package version and :data:`HASH_SCHEMA`: bump the latter when a change alters results.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import logging
import math
import os
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from experiments import reproduce
from experiments.reproduce import PLANNERS, Scenario
from mission.maps import BUILTIN_MAPS, load_map
from mission.flight_profile import profile_for

from sim_vehicle.dynamics import LauvParams
from sim_vehicle.sensors import CompassParams, SonarParams
from sim_vehicle.world import WorldParams

log = logging.getLogger(__name__)

HASH_SCHEMA = 1  # bump when a code change alters what a run computes from the same settings
MODES = ("in-process", "sitl")
AXES = ("maps", "routes", "planners", "particles", "world_error_m", "seeds")
# The axes a run is labelled by (the groups of the tables are these minus the seed).
LABELS = ("map", "route", "planner", "particles", "world_error_m", "mode")
SITL_PLANNERS = ("shortest", "localization-aware")  # lauv-sitl --planner (no dead reckoning there)
SITL_FIXED = ("world_error_length_m",)  # the only [fixed] settings a SITL run can honour


class SpecError(ValueError):
    """A spec that cannot be expanded (one line: what and where)."""


@dataclass(frozen=True, kw_only=True)
class CampaignRun:
    """One run: its settings, what it is labelled by, and its identity."""

    run_id: str  # sha256 of canonical_json(settings), hex
    seed: int
    mode: str
    scenario: Scenario  # map_name is an absolute path (or a built-in name), as the workers load it
    labels: tuple[tuple[str, object], ...]  # LABELS, in order
    settings: Mapping  # what the hash is of
    sitl_args: tuple[str, ...] = ()  # lauv-sitl's arguments (mode "sitl")
    keep_track: bool = False
    map_sha256: str | None = None  # a file map's content, checked where the run executes

    @property
    def label_dict(self) -> dict[str, object]:
        return dict(self.labels)

    @property
    def group(self) -> tuple[object, ...]:
        return tuple(v for _, v in self.labels)


@dataclass(frozen=True, kw_only=True)
class CampaignSpec:
    name: str
    mode: str
    keep_tracks: bool
    runs: tuple[CampaignRun, ...]
    varied: tuple[str, ...] = ()  # LABELS with more than one value (what the figures plot against)
    source: Path | None = None
    skipped: tuple[str, ...] = field(default=())  # named routes left out (no harbour map), said once


# --- canonical settings and the hash -------------------------------------------------------------
def _plain(value):
    """JSON-ready: dataclasses as dicts, tuples as lists, numpy scalars as Python numbers."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "item") and callable(value.item):  # numpy scalar
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)  # "inf", "nan": JSON has no literal for them
    return value


def canonical_json(settings) -> str:
    return json.dumps(_plain(settings), sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def run_hash(settings) -> str:
    return hashlib.sha256(canonical_json(settings).encode()).hexdigest()


def package_version() -> str:
    try:
        return version("lauv-terrain-nav")
    except PackageNotFoundError:  # a source tree that was never installed
        return "unknown"


@functools.lru_cache(maxsize=64)
def _file_sha256(path: str, size: int, mtime_ns: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def file_sha256(path: str | os.PathLike) -> str:
    """The file's SHA-256, cached per (path, size, mtime) in this process."""
    st = os.stat(path)
    return _file_sha256(str(path), st.st_size, st.st_mtime_ns)


def is_builtin(map_spec: str) -> bool:
    return map_spec.strip().lower() in BUILTIN_MAPS


def map_identity(map_spec: str | None) -> dict | None:
    """A built-in map by name, a file by content (moving it does not re-run, editing it does)."""
    if map_spec is None:
        return None
    if is_builtin(map_spec):
        return {"builtin": map_spec.strip().lower()}
    return {"sha256": file_sha256(map_spec)}


def map_label(map_spec: str) -> str:
    return map_spec.strip().lower() if is_builtin(map_spec) else Path(map_spec).stem


@functools.lru_cache(maxsize=64)
def _cell_m(map_spec: str) -> float:
    return float(load_map(map_spec).cell_m)


def run_settings(scenario: Scenario, seed: int) -> dict:
    """What an in-process run's result depends on (the module docstring, "What is hashed")."""
    body = _plain(scenario)
    for cosmetic in ("name", "description", "map_name", "world_file"):
        body.pop(cosmetic)
    if scenario.world_file is not None or scenario.world_error_m == 0:
        body["world_error_length_m"] = None  # no error field: its length changes nothing
    elif scenario.world_error_length_m is None:
        body["world_error_length_m"] = WorldParams(error_sigma_m=scenario.world_error_m).length_m(
            _cell_m(scenario.map_name))
    return {
        "schema": HASH_SCHEMA,
        "package": package_version(),
        "mode": "in-process",
        "seed": int(seed),
        "map": map_identity(scenario.map_name),
        "world_file": map_identity(scenario.world_file),
        "scenario": body,
        "defaults": {
            "sonar": _plain(SonarParams()),
            "vehicle": _plain(LauvParams()),
            "compass": _plain(CompassParams()),
            "min_time_budget_s": reproduce.MIN_TIME_BUDGET_S,
            "snapshot_fractions": list(reproduce.SNAPSHOT_FRACTIONS),
        },
    }


def sitl_settings(scenario: Scenario, seed: int, sitl_args: Sequence[str]) -> dict:
    """What a SITL run depends on: lauv-sitl's arguments (the map by identity) and the profile."""
    argv = list(sitl_args)
    argv[argv.index("--map") + 1] = "<map>"
    return {
        "schema": HASH_SCHEMA,
        "package": package_version(),
        "mode": "sitl",
        "seed": int(seed),
        "map": map_identity(scenario.map_name),
        "profile": _plain(profile_for(load_map(scenario.map_name))),
        "argv": argv,
    }


# --- overrides -----------------------------------------------------------------------------------
def _coerce(owner, name: str, value):
    """A TOML value for dataclass field ``name`` of ``owner``: lists as tuples, ints as floats
    for float fields (``2`` and ``2.0`` must hash alike)."""
    fields = {f.name: f for f in dataclasses.fields(owner)}
    if name not in fields:
        raise SpecError(f"{type(owner).__name__} has no setting {name!r} (one of: {', '.join(sorted(fields))})")
    kind = str(fields[name].type)
    if isinstance(value, list):
        return tuple(float(v) if "float" in kind and isinstance(v, int) and not isinstance(v, bool) else v
                     for v in value)
    if isinstance(value, int) and not isinstance(value, bool) and "float" in kind and "int" not in kind:
        return float(value)
    return value


def apply_settings(scenario: Scenario, settings: Mapping[str, object]) -> Scenario:
    """``scenario`` with ``settings`` (Scenario field names, nested ones dotted:
    ``filter.n_particles``); SpecError for an unknown field or a value the dataclass refuses."""
    nested: dict[str, dict[str, object]] = {}
    top: dict[str, object] = {}
    for key, value in settings.items():
        head, dot, rest = key.partition(".")
        if dot:
            if "." in rest:
                raise SpecError(f"setting {key!r}: one level of nesting only (e.g. filter.n_particles)")
            nested.setdefault(head, {})[rest] = value
        else:
            top[key] = value
    try:
        changes = {k: _coerce(scenario, k, v) for k, v in top.items()}
        for head, values in nested.items():
            _coerce(scenario, head, None)  # SpecError for a field Scenario does not have
            inner = getattr(scenario, head)
            if not dataclasses.is_dataclass(inner):
                raise SpecError(f"setting {head!r} has no fields")
            changes[head] = replace(inner, **{k: _coerce(inner, k, v) for k, v in values.items()})
        return replace(scenario, **changes)
    except SpecError:
        raise
    except (TypeError, ValueError) as exc:
        raise SpecError(str(exc)) from None


# --- expansion -----------------------------------------------------------------------------------
def _seeds(value) -> list[int]:
    if value is None:
        return [0]
    if isinstance(value, Mapping):
        unknown = set(value) - {"start", "count"}
        if unknown or "count" not in value:
            raise SpecError("axes.seeds: a list of seeds, or { start = S, count = N }")
        start, count = int(value.get("start", 0)), int(value["count"])
        if count < 1 or start < 0:
            raise SpecError(f"axes.seeds: count must be >= 1 and start >= 0, got {dict(value)}")
        return list(range(start, start + count))
    if isinstance(value, list) and value and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                                                  for s in value):
        if len(set(value)) != len(value):
            raise SpecError(f"axes.seeds: repeated seeds in {value}")
        return list(value)
    raise SpecError(f"axes.seeds: a list of integers >= 0 or {{ start, count }}, got {value!r}")


def _axis(axes: Mapping, name: str) -> list | None:
    value = axes.get(name)
    if value is None:
        return None
    if not isinstance(value, list) or not value:
        raise SpecError(f"axes.{name}: a non-empty list, got {value!r}")
    if len(set(map(repr, value))) != len(value):
        raise SpecError(f"axes.{name}: repeated values in {value}")
    return value


def _resolve_path(text: str, base_dir: Path) -> str:
    if is_builtin(text):
        return text.strip().lower()
    path = Path(text).expanduser()
    path = path if path.is_absolute() else base_dir / path
    if not path.is_file():
        raise SpecError(f"map {text!r}: no such file ({path})")
    return str(path.resolve())


def _pair(value, what: str) -> tuple[float, float]:
    if not (isinstance(value, list) and len(value) == 2 and all(isinstance(v, (int, float)) for v in value)):
        raise SpecError(f"{what}: [east_m, north_m], got {value!r}")
    return float(value[0]), float(value[1])


def _base_scenarios(route, maps: list[str] | None, planners: list[str] | None, table: dict[str, Scenario],
                    base_dir: Path, harbour_map: Path, skipped: list[str]) -> list[Scenario]:
    """The scenarios a route entry stands for, before [fixed] and the particle/world axes."""
    if isinstance(route, str):
        # Scenario maps as the workers open them: built-in names, or absolute paths.
        here = lambda sc: replace(sc, map_name=_resolve_path(sc.map_name, Path.cwd()))  # noqa: E731
        if route in table:
            return [here(table[route])]  # a full name keeps its planner
        names = [f"{route}-{p}" for p in (planners or PLANNERS[:2])]
        if all(n in table for n in names):
            return [here(table[n]) for n in names]
        if route in reproduce.SCENARIO_NAMES or any(n in reproduce.SCENARIO_NAMES for n in names):
            skipped.append(route)  # a harbour scenario without its map: said once by the caller
            return []
        known = sorted(set(table) | {n.rsplit("-", 1)[0] for n in table})
        raise SpecError(f"axes.routes: no scenario {route!r} (known: {', '.join(known)}), "
                        "or give { start_en_m = [...], goal_en_m = [...] }")
    if not isinstance(route, Mapping):
        raise SpecError(f"axes.routes: a scenario name or a table, got {route!r}")
    unknown = set(route) - {"name", "start_en_m", "goal_en_m", "start_theta_rad", "map"}
    if unknown:
        raise SpecError(f"axes.routes: unknown key(s) {', '.join(sorted(unknown))} in {dict(route)}")
    start = _pair(route.get("start_en_m"), "axes.routes start_en_m")
    goal = _pair(route.get("goal_en_m"), "axes.routes goal_en_m")
    name = str(route.get("name") or f"({start[0]:g},{start[1]:g})->({goal[0]:g},{goal[1]:g})")
    on = [_resolve_path(route["map"], base_dir)] if "map" in route else maps
    if not on:
        raise SpecError(f"axes.routes {name!r}: no map (give axes.maps or the route's own map = ...)")
    out = []
    for map_spec, planner in itertools.product(on, planners or ["shortest"]):
        try:
            out.append(reproduce.profile_scenario(map_spec, name=name, planner=planner, start_en_m=start,
                                                  goal_en_m=goal, start_theta_rad=route.get("start_theta_rad")))
        except ValueError as exc:
            raise SpecError(f"axes.routes {name!r} on map {map_label(map_spec)}: {exc}") from None
    return out


def sitl_arguments(scenario: Scenario, seed: int, *, particles: int | None, world_error_m: float | None,
                   world_error_length_m: float | None) -> tuple[str, ...]:
    """lauv-sitl's arguments for a run (the campaign adds --no-zenoh and its work directory)."""
    if scenario.planner not in SITL_PLANNERS:
        raise SpecError(f"mode sitl: planner {scenario.planner!r} is not flown in SITL ({', '.join(SITL_PLANNERS)})")
    args = ["--map", scenario.map_name, "--seed", str(seed), "--planner", scenario.planner,
            "--start-east", repr(scenario.start_en_m[0]), "--start-north", repr(scenario.start_en_m[1]),
            "--goal-east", repr(scenario.goal_en_m[0]), "--goal-north", repr(scenario.goal_en_m[1]),
            "--start-heading-deg", repr(math.degrees(math.pi / 2 - scenario.start_theta_rad) % 360.0)]
    if particles is not None:
        args += ["--particles", str(particles)]
    if world_error_m is not None:
        args += ["--world-error-m", repr(float(world_error_m))]
    if world_error_length_m is not None:
        args += ["--world-error-length-m", repr(float(world_error_length_m))]
    return tuple(args)


def scenario_runs(base: Scenario, seeds: Sequence[int], *, mode: str = "in-process", keep_track: bool = False,
                  particles: int | None = None, world_error_m: float | None = None,
                  world_error_length_m: float | None = None) -> list[CampaignRun]:
    """The runs of one scenario over ``seeds``, with the particle count and the world's error
    of an axis (None: the scenario's own); ``world_error_length_m``: a SITL run's."""
    axis_values: dict[str, object] = {}
    if particles is not None:
        axis_values["filter.n_particles"] = particles
    if world_error_m is not None:
        axis_values["world_error_m"] = float(world_error_m)
    scenario = apply_settings(base, axis_values)
    n_particles = scenario.filter.n_particles
    if mode == "sitl" and particles is None:  # the autopilot's PF_PARTICLES default: the profile's
        n_particles = profile_for(load_map(scenario.map_name)).particles
    labels = (("map", map_label(scenario.map_name)), ("route", scenario.name), ("planner", scenario.planner),
              ("particles", n_particles), ("world_error_m", scenario.world_error_m), ("mode", mode))
    sha = None if is_builtin(scenario.map_name) else file_sha256(scenario.map_name)
    runs = []
    for seed in seeds:
        if mode == "sitl":
            args = sitl_arguments(scenario, seed, particles=particles, world_error_m=world_error_m,
                                  world_error_length_m=world_error_length_m)
            settings = sitl_settings(scenario, seed, args)
        else:
            args, settings = (), run_settings(scenario, seed)
        runs.append(CampaignRun(run_id=run_hash(settings), seed=int(seed), mode=mode, scenario=scenario, labels=labels,
                                settings=settings, sitl_args=args, keep_track=keep_track, map_sha256=sha))
    return runs


def expand(data: Mapping, *, base_dir: Path = Path("."), harbour_map: Path | None = None,
           source: Path | None = None) -> CampaignSpec:
    """The runs of a parsed spec (module docstring); SpecError says what is wrong."""
    unknown = set(data) - {"campaign", "axes", "fixed"}
    if unknown:
        raise SpecError(f"unknown section(s) {', '.join(sorted(unknown))} (campaign, axes, fixed)")
    head = dict(data.get("campaign", {}))
    axes = dict(data.get("axes", {}))
    fixed = dict(data.get("fixed", {}))
    bad = set(head) - {"name", "mode", "keep_tracks", "harbour_map", "description"}
    if bad:
        raise SpecError(f"[campaign]: unknown key(s) {', '.join(sorted(bad))}")
    bad = set(axes) - set(AXES)
    if bad:
        raise SpecError(f"[axes]: unknown axis/axes {', '.join(sorted(bad))} (one of {', '.join(AXES)})")
    mode = head.get("mode", "in-process")
    if mode not in MODES:
        raise SpecError(f"[campaign] mode: one of {', '.join(MODES)}, got {mode!r}")
    keep_tracks = bool(head.get("keep_tracks", False))
    name = str(head.get("name") or (source.stem if source else "campaign"))
    if harbour_map is None:
        harbour_map = (base_dir / head["harbour_map"]) if "harbour_map" in head else reproduce.DEFAULT_HARBOUR_MAP
    maps = [_resolve_path(str(m), base_dir) for m in (_axis(axes, "maps") or [])] or None
    planners = _axis(axes, "planners")
    for p in planners or ():
        if p not in PLANNERS:
            raise SpecError(f"axes.planners: {p!r} is not one of {', '.join(PLANNERS)}")
    particles = _axis(axes, "particles")
    for m in particles or ():
        if not (isinstance(m, int) and not isinstance(m, bool) and m >= 1):
            raise SpecError(f"axes.particles: integers >= 1, got {m!r}")
    worlds = _axis(axes, "world_error_m")
    for w in worlds or ():
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not (math.isfinite(w) and w >= 0):
            raise SpecError(f"axes.world_error_m: numbers >= 0, got {w!r}")
    seeds = _seeds(axes.get("seeds"))
    routes = _axis(axes, "routes")
    if routes is None:
        raise SpecError("axes.routes: give at least one route (a scenario name or a start/goal table)")
    clash = {"filter.n_particles": particles, "world_error_m": worlds, "planner": planners, "map_name": maps}
    for key, axis in clash.items():
        if axis is not None and key in fixed:
            raise SpecError(f"[fixed] {key} is also an axis")
    if isinstance(fixed.get("world_file"), str):
        fixed["world_file"] = _resolve_path(fixed["world_file"], base_dir)
    if mode == "sitl":
        bad = set(fixed) - set(SITL_FIXED)
        if bad:
            raise SpecError(f"mode sitl flies the map's flight profile: [fixed] {', '.join(sorted(bad))} cannot be "
                            f"honoured (only {', '.join(SITL_FIXED)})")
    table = reproduce.scenario_by_name(Path(harbour_map))
    skipped: list[str] = []
    runs: list[CampaignRun] = []
    for route in routes:
        for base in _base_scenarios(route, maps, planners, table, base_dir, Path(harbour_map), skipped):
            if mode != "sitl":
                base = apply_settings(base, fixed)
            for m, w in itertools.product(particles or [None], worlds or [None]):
                runs += scenario_runs(base, seeds, mode=mode, keep_track=keep_tracks, particles=m, world_error_m=w,
                                      world_error_length_m=fixed.get("world_error_length_m") if mode == "sitl" else None)
    if not runs and not skipped:
        raise SpecError("the spec expands to no runs")
    varied = tuple(k for i, k in enumerate(LABELS) if len({r.labels[i][1] for r in runs}) > 1)
    return CampaignSpec(name=name, mode=mode, keep_tracks=keep_tracks, runs=tuple(runs), varied=varied,
                        source=source, skipped=tuple(skipped))


def load_spec(path: Path, *, sitl: bool = False, harbour_map: Path | None = None) -> CampaignSpec:
    """Read and expand a spec file (``sitl``: every run in mode "sitl"); SpecError (with the
    file's name) if it cannot be."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(f"{path}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path}: not TOML: {exc}") from None
    if sitl:
        data.setdefault("campaign", {})["mode"] = "sitl"
    try:
        return expand(data, base_dir=path.resolve().parent, harbour_map=harbour_map, source=path)
    except SpecError as exc:
        raise SpecError(f"{path}: {exc}") from None


BUILTIN_SPECS_DIR = Path(__file__).with_name("specs")


def builtin_spec(name: str) -> Path:
    """A spec shipped in campaign/specs/ (``paper``: lauv-reproduce's scenarios)."""
    return BUILTIN_SPECS_DIR / f"{name}.toml"
