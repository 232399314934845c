"""Which autopilot ``lauv-sim`` serves: the peer lock, a sans-I/O state machine.

The HIL link has no authentication (MAVLink 2 unsigned, UDP), so the simulator's only defence
against another local socket is the sender address. It serves ONE autopilot address (host, port)
and ignores every other one: a datagram from elsewhere neither steps, resets nor gets an answer
(``docs/sitl-protocol.md``, "Peer lock")::

    OPEN --first valid command (with or without a session start) from A--> LOCKED(A)
    LOCKED(A) --anything from A--> LOCKED(A)            (served; refreshes "last heard")
    LOCKED(A) --anything from B--> LOCKED(A)            (ignored) ...
    LOCKED(A) --a command with a session start from B, A silent >= takeover_after_s--> LOCKED(B)
    PINNED(A) (``--autopilot``): like LOCKED(A), but never taken over

Why a takeover at all, and why only so: a restarted autopilot binds a new ephemeral port, so it
comes back from a new address. It always opens with a session start, and a live autopilot is
never silent for long (it retransmits every 20 ms while waiting and keeps the link alive every
100 ms while holding), so "the locked peer has been silent for ``takeover_after_s`` of wall time
AND the newcomer deliberately starts a session" lets the restart through while a hostile local
peer can never take over a live session. A plain command from a new address never takes over
(it would be an unannounced reset or a step of somebody else's world).

No sockets and no clock here: the caller passes the wall time (monotonic seconds) in.
"""

from __future__ import annotations

import enum
import functools
import ipaddress
import math
from dataclasses import dataclass

Address = tuple  # as asyncio gives it: (host, port) or (host, port, flowinfo, scope_id)
PeerKey = tuple[str, int]  # a normalised (ip, port): what the lock compares

DEFAULT_TAKEOVER_AFTER_S = 2.0  # 20 autopilot keep-alives; the autopilot's own FS_SIM_TIMEOUT default


def peer_key(addr: Address) -> PeerKey:
    """(ip, port) with the IP normalised: ``localhost`` -> 127.0.0.1, an IPv4-mapped IPv6 sender
    (a dual-stack socket) -> its IPv4 address, IPv6 compressed; flowinfo and scope are dropped."""
    return (_normal_host(str(addr[0])), int(addr[1]))


@functools.lru_cache(maxsize=256)  # every datagram is keyed: parse each sender's host once (bounded)
def _normal_host(host: str) -> str:
    if host.lower() == "localhost":
        return "127.0.0.1"
    try:
        ip = ipaddress.ip_address(host.split("%", 1)[0])
    except ValueError:
        return host
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return str(ip)


def format_peer(key: PeerKey) -> str:
    host, port = key
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


@dataclass(frozen=True, kw_only=True)
class PeerLockParams:
    """``pinned``: the one autopilot address to serve (``--autopilot``), None = the first heard.
    ``takeover_after_s``: wall-clock silence of the locked peer after which a session start from
    another address may take over (never when pinned)."""

    pinned: PeerKey | None = None
    takeover_after_s: float = DEFAULT_TAKEOVER_AFTER_S

    def __post_init__(self) -> None:
        if self.pinned is not None:
            if not (isinstance(self.pinned, tuple) and len(self.pinned) == 2):
                raise ValueError(f"PeerLockParams.pinned must be (host, port), got {self.pinned!r}")
            port = self.pinned[1]
            if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
                raise ValueError(f"PeerLockParams.pinned port must be in 1..65535, got {port!r}")
            object.__setattr__(self, "pinned", peer_key(self.pinned))
        if not (math.isfinite(self.takeover_after_s) and self.takeover_after_s > 0):
            raise ValueError(f"PeerLockParams.takeover_after_s must be finite and > 0, got {self.takeover_after_s!r}")


class LockState(enum.Enum):
    OPEN = "open"  # nobody served yet: the first valid command locks
    LOCKED = "locked"  # serving one address; a session start may take over after its silence
    PINNED = "pinned"  # serving the --autopilot address only, for good


class Screen(enum.Enum):
    """What a datagram may be, from its sender alone (before it is parsed)."""

    PEER = "peer"  # from the served autopilot
    CANDIDATE = "candidate"  # may lock (OPEN) or take over (silent peer): parse it and ask admit()
    FOREIGN = "foreign"  # another address while the peer is live or pinned: drop unparsed


class Admission(enum.Enum):
    PEER = "peer"  # from the served autopilot
    LOCKED = "locked"  # the first autopilot heard: locked to it just now
    TAKEN_OVER = "taken over"  # a session start from a new address after the old peer fell silent
    FOREIGN = "foreign"  # not the peer: drop without an answer

    @property
    def served(self) -> bool:
        return self is not Admission.FOREIGN


class PeerLock:
    """The lock (module docstring). ``screen`` every datagram, ``admit`` every message that would
    act (a valid command, possibly with a session start); act only when admitted."""

    def __init__(self, params: PeerLockParams | None = None) -> None:
        self._params = params or PeerLockParams()
        self._peer: PeerKey | None = self._params.pinned
        self._state = LockState.PINNED if self._peer is not None else LockState.OPEN
        self._last_heard_s = -math.inf

    @property
    def params(self) -> PeerLockParams:
        return self._params

    @property
    def state(self) -> LockState:
        return self._state

    @property
    def peer(self) -> PeerKey | None:
        """The served address (normalised); None while OPEN."""
        return self._peer

    def is_peer(self, addr: Address) -> bool:
        return self._peer is not None and peer_key(addr) == self._peer

    def silent_for_s(self, now_s: float) -> float:
        """Wall time since the peer was last heard (inf if never)."""
        return now_s - self._last_heard_s

    def _takeover_open(self, now_s: float) -> bool:
        return self._state is LockState.LOCKED and self.silent_for_s(now_s) >= self._params.takeover_after_s

    def screen(self, addr: Address, now_s: float) -> Screen:
        """Classify a datagram by its sender; a datagram from the peer refreshes "last heard"
        (any datagram: the address is what is trusted, and a live autopilot only sends to us)."""
        key = peer_key(addr)
        if key == self._peer:
            self._last_heard_s = now_s
            return Screen.PEER
        if self._state is LockState.OPEN or self._takeover_open(now_s):
            return Screen.CANDIDATE
        return Screen.FOREIGN

    def admit(self, addr: Address, now_s: float, *, session_start: bool) -> Admission:
        """May a valid command from ``addr`` act? ``session_start``: it carries a session start."""
        key = peer_key(addr)
        if key == self._peer:
            self._last_heard_s = now_s
            return Admission.PEER
        if self._state is LockState.OPEN:
            self._lock(key, now_s)
            return Admission.LOCKED
        if session_start and self._takeover_open(now_s):
            self._lock(key, now_s)
            return Admission.TAKEN_OVER
        return Admission.FOREIGN

    def _lock(self, key: PeerKey, now_s: float) -> None:
        self._peer = key
        self._state = LockState.LOCKED
        self._last_heard_s = now_s
