"""The key space and the default publication policy of every key.

Everything lives under ``lauv/<system_id>/`` (the MAVLink system id). The simulator's keys are
under ``lauv/<system_id>/sim/`` so that nothing can take the ground truth for the estimate.

Rates are WALL-CLOCK limits: lockstep SITL runs at ~30-150x real time, and a rate in simulation
time would flood dashboards exactly when nobody can read them. A call to
:meth:`~telemetry.publisher.TelemetryPublisher.publish` that comes sooner than the key's period
is skipped (cheaply), so the service may call it every frame.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Literal

from telemetry.schemas import (
    FenceV1,
    HealthV1,
    MissionStateV1,
    NavEstimateV1,
    ParticleCloudV1,
    RouteV1,
    SetpointV1,
    SonarV1,
    StatusV1,
    TruthV1,
)

Role = Literal["autopilot", "sim"]
ROLES: tuple[Role, ...] = ("autopilot", "sim")
ROOT = "lauv"

# Key suffixes (after lauv/<id>/).
NAV = "nav"
PARTICLES = "particles"
ROUTE = "route"
SETPOINT = "setpoint"
MISSION = "mission"
HEALTH = "health"
FENCE = "fence"
SONAR = "sonar"
TRUTH = "sim/truth"
# Queryables.
STATUS = "status"
PLAN = "plan"
SIM_STATUS = "sim/status"


@dataclass(frozen=True, kw_only=True)
class KeySpec:
    """How one key is published.

    ``period_s``: at most one sample per period (wall clock); ``math.inf`` = never by time.
    ``on_change``: a message whose ``CHANGE_FIELDS`` differ from the last one sent goes out at
    once, subject only to ``min_gap_s`` (so a flapping flag cannot flood).
    ``latch_repeat_s``: the publisher's worker re-sends the last sample this often (for keys the
    caller publishes only when they change, so a late subscriber still gets them).
    """

    suffix: str
    message_type: type
    role: Role
    period_s: float
    on_change: bool = False
    min_gap_s: float = 0.0
    latch_repeat_s: float | None = None

    def __post_init__(self) -> None:
        if not (self.period_s > 0):
            raise ValueError(f"{self.suffix}: period_s must be > 0 (math.inf = never by time)")
        if self.min_gap_s < 0:
            raise ValueError(f"{self.suffix}: min_gap_s must be >= 0")

    @property
    def rate_hz(self) -> float:
        return 0.0 if math.isinf(self.period_s) else 1.0 / self.period_s


DEFAULT_KEYS: dict[str, KeySpec] = {
    spec.suffix: spec
    for spec in (
        KeySpec(suffix=NAV, message_type=NavEstimateV1, role="autopilot", period_s=0.1),
        KeySpec(suffix=PARTICLES, message_type=ParticleCloudV1, role="autopilot", period_s=0.5),
        KeySpec(suffix=ROUTE, message_type=RouteV1, role="autopilot", period_s=math.inf, on_change=True,
                latch_repeat_s=5.0),
        KeySpec(suffix=SETPOINT, message_type=SetpointV1, role="autopilot", period_s=0.2),
        KeySpec(suffix=MISSION, message_type=MissionStateV1, role="autopilot", period_s=1.0, on_change=True,
                min_gap_s=0.05),
        KeySpec(suffix=HEALTH, message_type=HealthV1, role="autopilot", period_s=1.0, on_change=True,
                min_gap_s=0.05),
        KeySpec(suffix=SONAR, message_type=SonarV1, role="autopilot", period_s=0.2),
        # Published when the fences change; latched so a late monitor still draws them.
        KeySpec(suffix=FENCE, message_type=FenceV1, role="autopilot", period_s=math.inf, on_change=True,
                latch_repeat_s=5.0),
        KeySpec(suffix=TRUTH, message_type=TruthV1, role="sim", period_s=0.05),
    )
}

# Queryables per role: suffix -> what it answers.
QUERYABLES: dict[Role, dict[str, type]] = {
    "autopilot": {STATUS: StatusV1, PLAN: RouteV1},
    "sim": {SIM_STATUS: StatusV1},
}

_ID_RE = re.compile(r"^[0-9]{1,3}$")


def check_system_id(system_id: int) -> int:
    if isinstance(system_id, bool) or not isinstance(system_id, int) or not 1 <= system_id <= 255:
        raise ValueError(f"system_id must be an integer in 1..255 (the MAVLink system id), got {system_id!r}")
    return system_id


def key_expr(system_id: int, suffix: str) -> str:
    """``key_expr(1, "nav")`` -> ``"lauv/1/nav"``."""
    return f"{ROOT}/{check_system_id(system_id)}/{suffix}"


def alive_key(system_id: int, role: Role) -> str:
    """The liveliness token of a process: ``lauv/<id>/alive/<role>``."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    return f"{ROOT}/{check_system_id(system_id)}/alive/{role}"


def split_key(key: str) -> tuple[int, str] | None:
    """``"lauv/1/sim/truth"`` -> ``(1, "sim/truth")``; None for keys outside the tree."""
    parts = str(key).split("/", 2)
    if len(parts) != 3 or parts[0] != ROOT or not _ID_RE.match(parts[1]):
        return None
    system_id = int(parts[1])
    if not 1 <= system_id <= 255:
        return None
    return system_id, parts[2]


def keys_for(role: Role, specs: dict[str, KeySpec] | None = None) -> dict[str, KeySpec]:
    specs = DEFAULT_KEYS if specs is None else specs
    return {suffix: spec for suffix, spec in specs.items() if spec.role == role}
