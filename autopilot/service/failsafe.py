"""Link watchdogs and failsafe decisions (sans-I/O; times are wall-clock seconds passed in).

Two links are watched, both on the wall clock (the simulator can be stopped, a ground station
can go away; neither is measured in simulation time):

- the simulator: no sensor frame for FS_SIM_TIMEOUT -> LOST: the vehicle goes to SURFACE with
  zero thrust, health bits are cleared and the HEARTBEAT says CRITICAL; the autopilot keeps
  resending its last actuator frame so that the link comes back by itself (a restarted simulator
  answers any counter). The first frame afterwards -> RESTORED; the mode stays SURFACE until the
  operator changes it.
- the ground stations: no HEARTBEAT from any GCS for FS_GCS_TIMEOUT -> LOST, then the action of
  FS_GCS_ENABLE (ArduSub's FS_GCS_ENABLE, reduced to the two actions an AUV can take on its own):
  0 = continue (a warning only: an AUV normally flies out of radio range), 1 = surface (only if
  armed). Like ArduSub, this watchdog only starts once a GCS heartbeat has been seen.

Silence is judged by what arrived, not by the autopilot's own stalls: while the event loop is
blocked (a long callback), nothing can be received, so a datagram queued in the socket would
otherwise be "late" by the length of the stall. The service measures its stalls (the gap
between wall-clock ticks beyond the expected period) and :meth:`Watchdog.excuse` takes them off
the silence; a new arrival clears the credit.
"""

from __future__ import annotations

import enum
import math


class LinkState(enum.Enum):
    WAITING = "waiting"  # never heard
    OK = "ok"
    LOST = "lost"


class LinkEvent(enum.Enum):
    LOST = "lost"
    RESTORED = "restored"


class Watchdog:
    """Heard / silent for longer than a timeout, with edge events."""

    def __init__(self, timeout_s: float, *, start_s: float, lost_when_never_heard: bool) -> None:
        self.timeout_s = timeout_s
        self._last_s = -math.inf
        self._start_s = start_s
        self._lost_when_never_heard = lost_when_never_heard
        self._state = LinkState.WAITING
        self._excused_s = 0.0  # own loop stalls since the last arrival (not the link's silence)

    @property
    def state(self) -> LinkState:
        return self._state

    @property
    def last_heard_s(self) -> float:
        return self._last_s

    def _since_s(self, now_s: float) -> float:
        return now_s - (self._last_s if self._last_s > -math.inf else self._start_s)

    def silent_for_s(self, now_s: float) -> float:
        return self._since_s(now_s) - self._excused_s

    def excuse(self, stall_s: float, now_s: float) -> None:
        """The caller's loop was blocked for ``stall_s`` up to ``now_s``: not silence of the link
        (never more than the time since the last arrival: a stall that began before it is not
        credited twice)."""
        if stall_s > 0:
            self._excused_s = min(self._excused_s + stall_s, self._since_s(now_s))

    def heard(self, now_s: float) -> LinkEvent | None:
        self._last_s = now_s
        self._excused_s = 0.0
        previous = self._state
        self._state = LinkState.OK
        return LinkEvent.RESTORED if previous is LinkState.LOST else None

    def poll(self, now_s: float) -> LinkEvent | None:
        if self._state is LinkState.LOST:
            return None
        if self._state is LinkState.WAITING and not self._lost_when_never_heard:
            return None
        if self.silent_for_s(now_s) > self.timeout_s:
            self._state = LinkState.LOST
            return LinkEvent.LOST
        return None


class GcsLossAction(enum.Enum):
    WARN = "warn"
    SURFACE = "surface"


def gcs_loss_action(fs_gcs_enable: int, *, armed: bool) -> GcsLossAction:
    """What FS_GCS_ENABLE asks for when the ground stations fall silent."""
    if fs_gcs_enable == 1 and armed:
        return GcsLossAction.SURFACE
    return GcsLossAction.WARN
