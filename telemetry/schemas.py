"""Telemetry messages: one frozen dataclass per schema, JSON on the wire (binary for particles).

Every message carries ``time_s``: the vehicle's clock in seconds (simulation time under SITL,
the ``time_usec`` of the sensor frame the value belongs to), never the wall clock. Units are in
the field names (``_m``, ``_deg``, ``_rad``, ``_m_s``, ``_m2``, ``_n``, ``_n_m``). Frames:

- ``east_m`` / ``north_m``: the map's local frame (metres east / north of its origin);
- ``lat_deg`` / ``lon_deg``: WGS 84 through the map's georeference;
- ``heading_deg``: from north, clockwise, in [0, 360) (what a ground station shows);
- ``theta_rad``: the paper's heading, from east, counter-clockwise, in [-pi, pi);
- ``depth_m``: positive down.

JSON encoding rules (:meth:`Message.to_json_bytes`): one object, keys = the dataclass fields
plus ``"schema"`` (e.g. ``"lauv.NavEstimate.v1"``, the same name the Zenoh encoding carries:
``application/json;lauv.NavEstimate.v1``); tuples become arrays; NaN and infinities become
``null`` (JSON has neither); compact separators, UTF-8.

The particle cloud is binary (:class:`ParticleCloudV1`), little-endian:

    offset  size  type      field
    0       4     bytes     magic b"LPC1"
    4       4     uint32    count: records that follow (N)
    8       8     float64   time_s
    16      4     uint32    total_particles: particles in the filter (M >= N; N < M when subsampled)
    20      4     uint32    reserved, 0
    24      12*N  float32   N records (east_m, north_m, weight), interleaved

The weights of the N records are normalised to sum to 1. The header is 24 bytes so the records
start 4-byte aligned (``Float32Array(buf, 24)`` in a browser). Encoding
``application/octet-stream;lauv.ParticleCloud.v1``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import numpy as np

__all__ = [
    "SCHEMA_PREFIX",
    "SchemaError",
    "Message",
    "NavEstimateV1",
    "RouteV1",
    "SetpointV1",
    "MissionStateV1",
    "HealthV1",
    "FenceV1",
    "SonarV1",
    "TruthV1",
    "StatusV1",
    "ParticleCloudV1",
    "PARTICLE_MAGIC",
    "PARTICLE_HEADER",
    "PARTICLE_RECORD_DTYPE",
    "JSON_MESSAGES",
    "message_from_json",
    "encoding_of",
    "schema_from_encoding",
]

SCHEMA_PREFIX = "lauv."
JSON_MIME = "application/json"
BINARY_MIME = "application/octet-stream"

M = TypeVar("M", bound="Message")


class SchemaError(ValueError):
    """A payload that does not match its schema; the message says which field and why."""


def _jsonable(value: Any) -> Any:
    """Field value -> what json.dumps accepts: NaN/inf -> None, tuples -> lists, messages -> dicts."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (bool, int, str)) or value is None:
        return value
    if isinstance(value, Message):
        return value.to_dict()
    if isinstance(value, (tuple, list)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):  # a numpy scalar slipped through an adapter
        return _jsonable(value.item())
    raise TypeError(f"cannot encode {type(value).__name__} as JSON")


class Message:
    """Base of the JSON messages: the schema name, the encoding, encode and strict decode.

    Subclasses are frozen, keyword-only dataclasses whose first field is ``time_s``.
    ``CHANGE_FIELDS`` names the fields whose change makes an on-change key publish at once
    (the publisher compares them, not the continuously varying ones).
    """

    SCHEMA: ClassVar[str]
    MIME: ClassVar[str] = JSON_MIME
    CHANGE_FIELDS: ClassVar[tuple[str, ...]] = ()
    # Fields that hold nested messages, for from_dict: name -> message class.
    NESTED: ClassVar[Mapping[str, type[Message]]] = {}

    time_s: float

    @classmethod
    def encoding(cls) -> str:
        """The Zenoh encoding string, e.g. ``application/json;lauv.NavEstimate.v1``."""
        return f"{cls.MIME};{cls.SCHEMA}"

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"schema": self.SCHEMA}
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            out[f.name] = _jsonable(getattr(self, f.name))
        return out

    def to_json_bytes(self) -> bytes:
        return json.dumps(self.to_dict(), separators=(",", ":"), allow_nan=False).encode("utf-8")

    def change_key(self) -> tuple:
        return tuple(getattr(self, name) for name in self.CHANGE_FIELDS)

    @classmethod
    def from_dict(cls: type[M], data: Mapping[str, Any]) -> M:
        """Strict decode: every field present (``null`` allowed where the type allows it, and for
        floats, which read back as NaN), the schema name matching; unknown keys are refused so a
        misspelt field fails loudly instead of reading as a default."""
        if not isinstance(data, Mapping):
            raise SchemaError(f"{cls.SCHEMA}: expected a JSON object, got {type(data).__name__}")
        schema = data.get("schema", cls.SCHEMA)
        if schema != cls.SCHEMA:
            raise SchemaError(f"expected schema {cls.SCHEMA}, got {schema!r}")
        names = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = set(data) - set(names) - {"schema"}
        if unknown:
            raise SchemaError(f"{cls.SCHEMA}: unknown field(s) {sorted(unknown)}")
        kwargs: dict[str, Any] = {}
        for name, f in names.items():
            if name not in data:
                if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
                    continue
                raise SchemaError(f"{cls.SCHEMA}: missing field {name!r}")
            kwargs[name] = _decode_value(cls, name, str(f.type), data[name])
        try:
            return cls(**kwargs)
        except (TypeError, ValueError) as exc:
            raise SchemaError(f"{cls.SCHEMA}: {exc}") from None

    @classmethod
    def from_json_bytes(cls: type[M], payload: bytes) -> M:
        try:
            data = json.loads(payload)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise SchemaError(f"{cls.SCHEMA}: not JSON: {exc}") from None
        return cls.from_dict(data)


def _decode_value(cls: type[Message], name: str, type_text: str, value: Any) -> Any:
    where = f"{cls.SCHEMA}.{name}"
    if name in cls.NESTED:
        return None if value is None else cls.NESTED[name].from_dict(value)
    optional = "None" in type_text
    if value is None:
        if type_text.startswith("float"):
            return math.nan if not optional else None
        if optional:
            return None
        raise SchemaError(f"{where}: null not allowed")
    if type_text.startswith("bool"):
        if not isinstance(value, bool):
            raise SchemaError(f"{where}: expected a boolean, got {value!r}")
        return value
    if type_text.startswith("int"):
        if isinstance(value, bool) or not isinstance(value, int):
            raise SchemaError(f"{where}: expected an integer, got {value!r}")
        return value
    if type_text.startswith("float"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SchemaError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if type_text.startswith("str"):
        if not isinstance(value, str):
            raise SchemaError(f"{where}: expected a string, got {value!r}")
        return value
    if type_text.startswith("tuple[tuple[tuple[float, float]"):
        try:
            return tuple(tuple((float(a), float(b)) for a, b in ring) for ring in value)
        except (TypeError, ValueError):
            raise SchemaError(f"{where}: expected [[[x, y], ...], ...], got {value!r}") from None
    if type_text.startswith("tuple[tuple[float, float, float]"):
        try:
            return tuple((float(a), float(b), float(c)) for a, b, c in value)
        except (TypeError, ValueError):
            raise SchemaError(f"{where}: expected [[x, y, r], ...], got {value!r}") from None
    if type_text.startswith("tuple[tuple[float, float]"):
        try:
            return tuple((float(a), float(b)) for a, b in value)
        except (TypeError, ValueError):
            raise SchemaError(f"{where}: expected [[x, y], ...], got {value!r}") from None
    if type_text.startswith("tuple[str"):
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise SchemaError(f"{where}: expected a list of strings, got {value!r}")
        return tuple(value)
    raise SchemaError(f"{where}: unsupported field type {type_text}")  # pragma: no cover - a schema bug


# --- the messages ----------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class NavEstimateV1(Message):
    """The particle filter's estimate (weighted mean of the cloud), never the truth."""

    SCHEMA: ClassVar[str] = "lauv.NavEstimate.v1"

    time_s: float
    lat_deg: float
    lon_deg: float
    east_m: float
    north_m: float
    depth_m: float  # the pressure sensor's (the filter estimates the horizontal position only)
    heading_deg: float  # from north, clockwise, [0, 360)
    theta_rad: float  # the paper's: from east, counter-clockwise
    u_m_s: float  # body surge speed
    v_m_s: float  # body sway speed (positive to port)
    cov_ee_m2: float  # horizontal covariance of (east, north)
    cov_en_m2: float
    cov_nn_m2: float
    theta_sigma_rad: float
    spread_m: float  # 2 sigma along the major axis: the filter's accuracy figure
    ess: float  # effective sample size, in [1, n_particles]
    ess_fraction: float
    n_particles: int
    localised: bool


@dataclass(frozen=True, kw_only=True)
class RouteV1(Message):
    """The route being flown (empty waypoints and planner "none" when a route is dropped)."""

    SCHEMA: ClassVar[str] = "lauv.Route.v1"
    CHANGE_FIELDS: ClassVar[tuple[str, ...]] = ("route_id", "planner", "waypoints_en_m", "depth_m")

    time_s: float  # when it was planned
    route_id: int  # increases with every new plan; the same id = the same route
    planner: str  # "localization-aware", "shortest" or "none"
    length_m: float
    depth_m: float
    goal_east_m: float
    goal_north_m: float
    waypoints_en_m: tuple[tuple[float, float], ...]  # (east_m, north_m), start first, goal last
    waypoints_latlon_deg: tuple[tuple[float, float], ...]  # (lat_deg, lon_deg), same order
    # Why this route was planned: "" for an operator's goal or mission leg, "replan: <why>" when the
    # autopilot planned it again because its filter weakened (then via_* is the informative
    # terrain it goes over first).
    reason: str = ""
    via_east_m: float = math.nan
    via_north_m: float = math.nan

    def __post_init__(self) -> None:
        if len(self.waypoints_en_m) != len(self.waypoints_latlon_deg):
            raise ValueError("waypoints_en_m and waypoints_latlon_deg must have the same length")


@dataclass(frozen=True, kw_only=True)
class SetpointV1(Message):
    """What guidance steers to now: the active waypoint and the controllers' commands."""

    SCHEMA: ClassVar[str] = "lauv.Setpoint.v1"

    time_s: float
    active_index: int  # index into the route's waypoints
    waypoint_east_m: float
    waypoint_north_m: float
    desired_heading_deg: float  # from north, clockwise
    desired_speed_m_s: float
    depth_cmd_m: float
    cross_track_m: float
    distance_to_waypoint_m: float
    thrust_n: float
    yaw_torque_n_m: float
    finished: bool


@dataclass(frozen=True, kw_only=True)
class MissionStateV1(Message):
    """Mode, arming and progress, and the mission (items) being flown.

    ``current_item`` / ``item_count`` / ``mission_state`` / ``opaque_id`` are MAVLink's
    MISSION_CURRENT seq / total / mission_state / mission_id: ``opaque_id`` is the uint32 that
    identifies the mission plan's content (MISSION_ACK.opaque_id), None without a mission."""

    SCHEMA: ClassVar[str] = "lauv.MissionState.v1"
    CHANGE_FIELDS: ClassVar[tuple[str, ...]] = (
        "state", "mode", "armed", "current_item", "item_count", "mission_state", "opaque_id", "goal_east_m",
        "goal_north_m",
    )

    time_s: float
    state: str  # see docs/telemetry.md: idle, ready, holding, following, goal_reached, surfacing, manual, failsafe
    mode: str  # MANUAL, GUIDED, AUTO, SURFACE
    armed: bool
    current_item: int  # -1: no mission item
    item_count: int
    mission_state: str  # none, not_started, active, paused, complete (MAVLink MISSION_STATE)
    opaque_id: int | None
    goal_east_m: float | None
    goal_north_m: float | None
    goal_depth_m: float | None
    distance_to_goal_m: float | None  # from the estimate


@dataclass(frozen=True, kw_only=True)
class HealthV1(Message):
    """Sensor and link health as SYS_STATUS reports it, plus the active failsafes."""

    SCHEMA: ClassVar[str] = "lauv.Health.v1"
    CHANGE_FIELDS: ClassVar[tuple[str, ...]] = (
        "sim_link_ok", "gcs_link_ok", "imu_ok", "compass_ok", "pressure_ok", "gps_ok", "sonar_ok",
        "localised", "prearm_ok", "motors_ok", "prearm_problem", "failsafes", "diverged",
        "envelope_breached", "envelope_predicted", "fence_enabled",
    )

    time_s: float
    sim_link_ok: bool
    gcs_link_ok: bool
    imu_ok: bool
    compass_ok: bool
    pressure_ok: bool
    gps_ok: bool  # no fix is expected below the surface
    sonar_ok: bool
    localised: bool
    prearm_ok: bool
    motors_ok: bool
    prearm_problem: str | None
    failsafes: tuple[str, ...]  # e.g. ("sim_lost",), ("gcs_lost",), ("nav_diverged",)
    comm_errors: int
    sim_frames: int
    sim_retransmissions: int
    # The navigation filter: a divergence episode in progress (from the failed innovation test
    # until it is localised again) and the window mean of its normalised innovation squared
    # (dimensionless; null until enough pings). Defaults: payloads from before these fields.
    diverged: bool = False
    nis_mean: float = math.nan
    # The safety envelope (autopilot.envelope; docs/autopilot.md "Safety envelope"): the limits
    # breached now ("depth", "fence", "altitude", "time") and those with a breach predicted within
    # FENCE_PRED_S (the soonest in predicted_in_s), FENCE_ENABLE, breach episodes since start, the
    # k-sigma ellipse's signed distance to the horizontal fences (m, < 0 = beyond; null without
    # one) and the particle weight beyond them. Defaults: payloads from before these fields.
    envelope_breached: tuple[str, ...] = ()
    envelope_predicted: tuple[str, ...] = ()
    predicted_in_s: float = math.nan
    fence_enabled: bool = False
    fence_breach_count: int = 0
    fence_clearance_m: float = math.nan
    fence_weight_outside: float = math.nan


@dataclass(frozen=True, kw_only=True)
class FenceV1(Message):
    """The geofences the autopilot enforces (published when they change, latched): the uploaded
    inclusion/exclusion polygons and circles in the map frame, the FENCE_RADIUS circle around home
    among the inclusion circles (``radius_circle`` says which, -1 none), the depth fence and the
    margin routes keep. Empty shapes and ``enabled`` false: no fence."""

    SCHEMA: ClassVar[str] = "lauv.Fence.v1"
    CHANGE_FIELDS: ClassVar[tuple[str, ...]] = (
        "enabled", "inclusion_polygons_en_m", "exclusion_polygons_en_m", "inclusion_circles_en_m",
        "exclusion_circles_en_m", "max_depth_m",
    )

    time_s: float
    enabled: bool  # FENCE_ENABLE
    inclusion_polygons_en_m: tuple[tuple[tuple[float, float], ...], ...]  # (east_m, north_m) vertices
    exclusion_polygons_en_m: tuple[tuple[tuple[float, float], ...], ...]
    inclusion_circles_en_m: tuple[tuple[float, float, float], ...]  # (east_m, north_m, radius_m)
    exclusion_circles_en_m: tuple[tuple[float, float, float], ...]
    radius_circle: int  # index of the FENCE_RADIUS circle in inclusion_circles_en_m, -1 none
    max_depth_m: float | None  # the depth fence (-FENCE_ALT_MIN), None when off
    margin_m: float  # routes keep this far from the horizontal fences (NaN: none)


@dataclass(frozen=True, kw_only=True)
class SonarV1(Message):
    """The down-looking sonar as the autopilot received it."""

    SCHEMA: ClassVar[str] = "lauv.Sonar.v1"

    time_s: float
    range_m: float | None  # None: no return
    depth_m: float  # vehicle depth (pressure)
    seafloor_depth_m: float | None  # depth + range: the measured seafloor depth
    max_range_m: float


@dataclass(frozen=True, kw_only=True)
class TruthV1(Message):
    """The simulator's ground truth (published under ``lauv/<id>/sim/truth`` only)."""

    SCHEMA: ClassVar[str] = "lauv.Truth.v1"

    time_s: float
    lat_deg: float
    lon_deg: float
    east_m: float
    north_m: float
    depth_m: float
    heading_deg: float
    theta_rad: float
    u_m_s: float  # ground velocity on the body axes
    v_m_s: float
    r_rad_s: float
    water_speed_m_s: float


@dataclass(frozen=True, kw_only=True)
class StatusV1(Message):
    """The answer of the ``status`` queryables: who answers, counters, the latest values."""

    SCHEMA: ClassVar[str] = "lauv.Status.v1"
    NESTED: ClassVar[Mapping[str, type[Message]]] = {
        "nav": NavEstimateV1, "mission": MissionStateV1, "health": HealthV1, "truth": TruthV1,
    }

    time_s: float  # the latest vehicle time published (null before the first sample)
    system_id: int
    role: str  # "autopilot" or "sim"
    version: str
    pid: int
    wall_uptime_s: float
    last_publish_age_s: float | None  # wall seconds since the process last published
    published: int
    dropped: int  # queue overflow (drop-oldest)
    send_errors: int
    keys: tuple[str, ...]  # the keys this process publishes
    nav: NavEstimateV1 | None = None
    mission: MissionStateV1 | None = None
    health: HealthV1 | None = None
    truth: TruthV1 | None = None


JSON_MESSAGES: dict[str, type[Message]] = {
    cls.SCHEMA: cls
    for cls in (NavEstimateV1, RouteV1, SetpointV1, MissionStateV1, HealthV1, FenceV1, SonarV1, TruthV1, StatusV1)
}


def message_from_json(payload: bytes, schema: str) -> Message:
    """Decode a JSON payload by its schema name (as carried in the encoding)."""
    cls = JSON_MESSAGES.get(schema)
    if cls is None:
        raise SchemaError(f"unknown schema {schema!r}")
    return cls.from_json_bytes(payload)


# --- the particle cloud ----------------------------------------------------------------------
PARTICLE_MAGIC = b"LPC1"
PARTICLE_HEADER = struct.Struct("<4sIdII")  # 24 bytes
PARTICLE_RECORD_DTYPE = np.dtype([("east_m", "<f4"), ("north_m", "<f4"), ("weight", "<f4")])


@dataclass(frozen=True, kw_only=True, eq=False)  # eq on arrays would be ambiguous
class ParticleCloudV1:
    """A (subsampled) particle cloud; the arrays are private read-only float32 copies."""

    SCHEMA: ClassVar[str] = "lauv.ParticleCloud.v1"
    MIME: ClassVar[str] = BINARY_MIME

    time_s: float
    records: np.ndarray = field(repr=False)  # PARTICLE_RECORD_DTYPE, shape [N]
    total_particles: int

    def __post_init__(self) -> None:
        if self.records.dtype != PARTICLE_RECORD_DTYPE or self.records.ndim != 1:
            raise ValueError("records must be a 1-D PARTICLE_RECORD_DTYPE array")
        if self.total_particles < len(self.records):
            raise ValueError("total_particles must be >= the number of records")

    @classmethod
    def encoding(cls) -> str:
        return f"{cls.MIME};{cls.SCHEMA}"

    @classmethod
    def from_arrays(
        cls,
        *,
        time_s: float,
        east_m: np.ndarray,
        north_m: np.ndarray,
        log_weights: np.ndarray | None = None,
        weights: np.ndarray | None = None,
        max_points: int = 200,
    ) -> ParticleCloudV1:
        """Copy (and subsample) the filter's particles into a snapshot safe to hand to a thread.

        Subsampling takes ``max_points`` evenly spaced indices (deterministic, no random draw:
        the publisher must not touch the filter's random stream) and renormalises their
        weights; the filter's particle order carries no meaning, so the subset is as
        representative as a random one. Give either log-weights (the filter's) or weights.
        """
        east = np.asarray(east_m, dtype=np.float64).ravel()
        north = np.asarray(north_m, dtype=np.float64).ravel()
        total = len(east)
        if len(north) != total:
            raise ValueError("east_m and north_m must have the same length")
        if max_points < 1:
            raise ValueError(f"max_points must be >= 1, got {max_points}")
        if (log_weights is None) == (weights is None):
            raise ValueError("give exactly one of log_weights and weights")
        idx = np.linspace(0, total - 1, max_points).round().astype(np.intp) if total > max_points else slice(None)
        if log_weights is not None:
            lw = np.asarray(log_weights, dtype=np.float64).ravel()[idx]
            w = np.exp(lw - np.max(lw)) if len(lw) else lw
        else:
            w = np.asarray(weights, dtype=np.float64).ravel()[idx]
        s = float(np.sum(w))
        w = w / s if s > 0 and math.isfinite(s) else np.full(len(w), 1.0 / max(len(w), 1))
        rec = np.empty(len(w), dtype=PARTICLE_RECORD_DTYPE)
        rec["east_m"] = east[idx]
        rec["north_m"] = north[idx]
        rec["weight"] = w
        rec.flags.writeable = False
        return cls(time_s=float(time_s), records=rec, total_particles=total)

    @property
    def east_m(self) -> np.ndarray:
        return self.records["east_m"]

    @property
    def north_m(self) -> np.ndarray:
        return self.records["north_m"]

    @property
    def weight(self) -> np.ndarray:
        return self.records["weight"]

    def to_bytes(self) -> bytes:
        header = PARTICLE_HEADER.pack(PARTICLE_MAGIC, len(self.records), self.time_s, self.total_particles, 0)
        return header + self.records.tobytes()

    @classmethod
    def from_bytes(cls, payload: bytes) -> ParticleCloudV1:
        if len(payload) < PARTICLE_HEADER.size:
            raise SchemaError(
                f"{cls.SCHEMA}: {len(payload)} bytes, shorter than the {PARTICLE_HEADER.size}-byte header"
            )
        magic, count, time_s, total, _reserved = PARTICLE_HEADER.unpack_from(payload)
        if magic != PARTICLE_MAGIC:
            raise SchemaError(f"{cls.SCHEMA}: bad magic {magic!r} (expected {PARTICLE_MAGIC!r})")
        expected = PARTICLE_HEADER.size + count * PARTICLE_RECORD_DTYPE.itemsize
        if len(payload) != expected:
            raise SchemaError(f"{cls.SCHEMA}: {len(payload)} bytes for {count} records (expected {expected})")
        if total < count:
            raise SchemaError(f"{cls.SCHEMA}: total_particles {total} < count {count}")
        rec = np.frombuffer(payload, dtype=PARTICLE_RECORD_DTYPE, count=count, offset=PARTICLE_HEADER.size).copy()
        rec.flags.writeable = False
        return cls(time_s=time_s, records=rec, total_particles=total)


def encoding_of(message: Message | ParticleCloudV1) -> str:
    return type(message).encoding()


def schema_from_encoding(encoding: str) -> tuple[str, str | None]:
    """``"application/json;lauv.NavEstimate.v1"`` -> ``("application/json", "lauv.NavEstimate.v1")``."""
    mime, _, schema = str(encoding).partition(";")
    return mime, (schema or None)
