"""The service's configuration: frozen, validated, built from the command line in ``__main__``."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

from autopilot.service.links import LinkUrl, LinkUrlError
from mission.link_url import SerialUrl
from telemetry.options import ZenohOptions

DEFAULT_GCS_URLS = ("udpin://127.0.0.1:0", "udpout://127.0.0.1:14550")  # as PX4 SITL
GCS_FAILSAFE_ACTIONS = ("continue", "surface")
GCS_SCHEMES = ("udpin", "udpout", "tcpin", "serial")  # --gcs (autopilot/service/stream_links.py for the last two)


def default_state_dir() -> Path:
    """Per-user state directory ($XDG_STATE_HOME/lauv-autopilot, else ~/.local/state/...)."""
    base = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return Path(base) / "lauv-autopilot"


@dataclass(frozen=True, kw_only=True)
class ServiceConfig:
    sim: LinkUrl
    gcs: tuple[LinkUrl | SerialUrl, ...]
    map_spec: str = "toy"
    state_dir: Path
    tlog_path: Path | None = None  # None = <state_dir>/<timestamp>.tlog
    seed: int | None = None  # None = fresh OS entropy (logged, so a run can be replayed)
    lockstep: bool = True
    allow_remote: bool = False
    # Command-line values of parameters (None = the stored or default value).
    sysid: int = 1
    # Off for configs built by hand (in-process tests); the command line turns it on.
    zenoh: ZenohOptions = field(default_factory=ZenohOptions.disabled)
    particles: int | None = None
    vehicle_depth_m: float | None = None
    gcs_failsafe: str | None = None
    gcs_timeout_s: float | None = None
    sim_timeout_s: float | None = None
    retransmit_s: float = 0.02  # lockstep: resend an unanswered actuator frame after this
    keepalive_s: float = 0.1  # resend period while holding or while the simulator is lost
    max_gcs_peers_per_link: int = 8
    gcs_peer_expiry_s: float = 30.0
    # MAVLink 2 signing (autopilot/service/vehicle_signing.py). The key never appears in a repr.
    signing_key: bytes | None = field(default=None, repr=False)
    signing_key_source: str | None = None  # the file it came from, for the log
    require_signing: bool = False
    # GCS links on which SETUP_SIGNING is accepted and unsigned frames too (ArduPilot's channel 0,
    # USB): loopback only, whatever --allow-remote says.
    secure_gcs: tuple[LinkUrl, ...] = ()

    def __post_init__(self) -> None:
        if self.sim.scheme != "udp":
            raise LinkUrlError(f"--sim must be udp://HOST:PORT, got {self.sim}")
        for url in self.gcs:
            if url.scheme not in GCS_SCHEMES:
                raise LinkUrlError(f"--gcs must be udpin://, udpout://, tcpin:// or serial://, got {url}")
        for url in (self.sim, *self.gcs):
            # A serial device is no network address: --allow-remote is about networks.
            if not self.allow_remote and not isinstance(url, SerialUrl) and not url.is_loopback:
                raise LinkUrlError(f"{url}: not a loopback address (use --allow-remote to permit it)")
        for url in self.secure_gcs:
            if url.scheme not in ("udpin", "udpout"):
                raise LinkUrlError(f"--secure-gcs must be udpin:// or udpout://, got {url}")
            if not url.is_loopback:
                raise LinkUrlError(f"--secure-gcs {url}: a secure link must be loopback (it accepts unsigned "
                                   "frames and SETUP_SIGNING)")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ValueError("a signing key is 32 bytes")
        if not 1 <= self.sysid <= 255:
            raise ValueError(f"sysid must be in 1..255, got {self.sysid}")
        if self.gcs_failsafe is not None and self.gcs_failsafe not in GCS_FAILSAFE_ACTIONS:
            raise ValueError(f"gcs_failsafe must be one of {GCS_FAILSAFE_ACTIONS}, got {self.gcs_failsafe!r}")
        if self.seed is not None and not 0 <= self.seed < 2**63:
            raise ValueError(f"seed must be in 0..2^63-1, got {self.seed}")
        for name in ("retransmit_s", "keepalive_s", "gcs_peer_expiry_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be > 0, got {value!r}")

    def param_overrides(self) -> dict[str, float]:
        """Parameters given on the command line (they win over stored values for this run)."""
        out: dict[str, float] = {"SYSID_THISMAV": float(self.sysid)}
        if self.particles is not None:
            out["PF_PARTICLES"] = float(self.particles)
        if self.vehicle_depth_m is not None:
            out["NAV_DEPTH"] = self.vehicle_depth_m
        if self.gcs_failsafe is not None:
            out["FS_GCS_ENABLE"] = float(GCS_FAILSAFE_ACTIONS.index(self.gcs_failsafe))
        if self.gcs_timeout_s is not None:
            out["FS_GCS_TIMEOUT"] = self.gcs_timeout_s
        if self.sim_timeout_s is not None:
            out["FS_SIM_TIMEOUT"] = self.sim_timeout_s
        return out
