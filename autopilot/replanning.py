"""When the vehicle should plan its route again because its filter has weakened.

A route is planned once, from the estimate at the time. Over flat floor the particle cloud
spreads; after a divergence the navigator re-spreads it (FS_NAV_ACTION 0). Either way the
route ahead was chosen for a vehicle that knew where it was. The monitor says when to plan
again from the estimate, over the nearest informative terrain
(:func:`autopilot.planner.plan_recovery_route`): when the reported 2-sigma spread exceeds
``spread_threshold_m``, or the innovation test flags a divergence.

It is a small state machine, so that one weakening gives one replan, not one per watch:

- ``ARMED``: the next trigger replans (and moves to ``SPENT``);
- ``SPENT``: no replan until the filter has been healthy again (not diverged, spread below
  ``rearm_fraction`` x the threshold) for ``rearm_after_s``, which re-arms it. A replan that
  fails (no informative terrain reachable) also spends it, so a failing planner is not asked
  every second. (The debounce matters: a re-spread cloud over rugged floor splits into modes
  and its spread jumps between a few metres and tens of metres for seconds; in a trial without
  it one forced spread replanned twice in 5 s.)

Pure logic: times and numbers in, a decision out; the caller plans and says so.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

__all__ = ["ReplanMonitor", "ReplanParams", "ReplanState"]


@dataclass(frozen=True, kw_only=True)
class ReplanParams:
    enabled: bool = True
    spread_threshold_m: float = 30.0  # the filter's reported 2-sigma spread that triggers a replan
    # Re-armed once the spread is back below this fraction of the threshold (hysteresis: a
    # spread hovering at the threshold must not replan at every watch).
    rearm_fraction: float = 0.5
    rearm_after_s: float = 5.0  # ... for this long (simulation time)

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f"enabled must be a bool, got {self.enabled!r}")
        if not (math.isfinite(self.spread_threshold_m) and self.spread_threshold_m > 0):
            raise ValueError(f"spread_threshold_m must be a finite number > 0, got {self.spread_threshold_m!r}")
        if not 0.0 < self.rearm_fraction <= 1.0:
            raise ValueError(f"rearm_fraction must be in (0, 1], got {self.rearm_fraction!r}")
        if not (math.isfinite(self.rearm_after_s) and self.rearm_after_s >= 0):
            raise ValueError(f"rearm_after_s must be a finite number >= 0, got {self.rearm_after_s!r}")


class ReplanState(enum.Enum):
    ARMED = "armed"
    SPENT = "spent"


class ReplanMonitor:
    def __init__(self) -> None:
        self._state = ReplanState.ARMED
        self._healthy_since_s = math.nan

    @property
    def state(self) -> ReplanState:
        return self._state

    def reset(self) -> None:
        """A new route from the operator (goal, mission leg) or a fresh filter: armed again."""
        self._state = ReplanState.ARMED
        self._healthy_since_s = math.nan

    def update(self, params: ReplanParams, *, time_s: float, spread_m: float, diverged: bool) -> str | None:
        """The reason to replan now ("spread 41 m > 30 m", "navigation diverged"), or None."""
        if self._state is ReplanState.SPENT:
            healthy = not diverged and math.isfinite(spread_m) and spread_m < params.rearm_fraction * params.spread_threshold_m
            if not healthy:
                self._healthy_since_s = math.nan
            elif not math.isfinite(self._healthy_since_s):
                self._healthy_since_s = time_s
            if healthy and time_s - self._healthy_since_s >= params.rearm_after_s:
                self.reset()
            return None
        if not params.enabled:
            return None
        if diverged:
            reason = "navigation diverged"
        elif math.isfinite(spread_m) and spread_m > params.spread_threshold_m:
            reason = f"spread {spread_m:.0f} m > {params.spread_threshold_m:g} m"
        else:
            return None
        self._state = ReplanState.SPENT
        return reason
