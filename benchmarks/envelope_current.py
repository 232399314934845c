"""The safety envelope against a current the filter does not sense (issue 13): 20 seeds.

Real processes (lauv-sim + lauv-autopilot over loopback MAVLink, lockstep, toy map, 50 Hz). The
vehicle flies a GUIDED goal at (40, 15) 20 m deep, 6 m south of an exclusion zone uploaded as a
FENCE plan (everything north of 21 m between 5 and 75 m east), then holds there with zero thrust
while a 0.15 m/s current (``lauv-sim --current-north``) pushes it north into the zone. The IMU
senses no steady current, so only the sonar against the map tells the filter that it drifts.
FENCE_ACTION 4 (hold) keeps the vehicle drifting after the breach, so on the same run we see when
the envelope acted (FENCE_STATUS.breach_time, simulation time), when the filter's mean crossed
into the zone and when the truth did (the simulator's HIL_STATE_QUATERNION in the tlog).

    .venv/bin/python benchmarks/envelope_current.py            # seeds 0-19
    .venv/bin/python benchmarks/envelope_current.py --seeds 3

Target: the action before the truth crosses on 20 of 20 seeds. Printed per seed (times in
simulation seconds); the exit status is 0 either way (a benchmark reports).
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from mission.fence import FencePolygon, Geofence  # noqa: E402
from mission.fence_geometry import LocalGeofence  # noqa: E402
from mission.maps import load_map  # noqa: E402
from sitl.evaluation import read_trajectories  # noqa: E402
from sitl.gcs_client import GcsClient  # noqa: E402
from sitl.mission import arm_when_ready  # noqa: E402
from sitl.processes import start_autopilot, start_sim  # noqa: E402

GUIDED = 4
GOAL_EN_M = (40.0, 15.0)
ZONE_SOUTH_M = 21.0
ZONE_EN_M = np.array([[5.0, ZONE_SOUTH_M], [75.0, ZONE_SOUTH_M], [75.0, 53.0], [5.0, 53.0]])
CURRENT_NORTH_M_S = 0.15
AFTER_BREACH_S = 30.0  # simulation seconds flown on after the breach (the truth crosses in them)


@dataclass(frozen=True)
class SeedResult:
    seed: int
    breach_s: float  # FENCE_STATUS.breach_time: when the envelope acted
    mean_cross_s: float  # the estimate's mean entered the zone
    truth_cross_s: float  # the true vehicle entered the zone (inf: not in the run)
    text: str  # the breach STATUSTEXT

    @property
    def before_truth(self) -> bool:
        return math.isfinite(self.breach_s) and self.breach_s < self.truth_cross_s


def _first_inside(times_s: np.ndarray, en_m: np.ndarray, zone: LocalGeofence, after_s: float) -> float:
    later = times_s >= after_s
    inside = ~zone.contains(en_m) & later  # the zone is an exclusion: "not allowed" = inside it
    return float(times_s[np.argmax(inside)]) if inside.any() else math.inf


def run_current_seed(seed: int, work: Path, *, wall_timeout_s: float = 90.0) -> SeedResult:
    """One run; raises on a setup failure (the processes are stopped either way)."""
    bathy = load_map("toy")
    zone_latlon = tuple((float(a), float(b)) for a, b in zip(*bathy.to_geodetic(ZONE_EN_M[:, 0], ZONE_EN_M[:, 1])))
    fence = Geofence(polygons=(FencePolygon(vertices=zone_latlon, inclusion=False),))
    zone = LocalGeofence(exclusion_polygons_en_m=(ZONE_EN_M,))
    work.mkdir(parents=True, exist_ok=True)
    tlog = work / "autopilot.tlog"
    children = []
    try:
        sim, sim_ready = start_sim(["--seed", str(seed), "--dt", "0.02", "--current-north", f"{CURRENT_NORTH_M_S:g}"],
                                   log_path=work / "sim.log")
        children.append(sim)
        ap, ready = start_autopilot(["--sim", sim_ready.url, "--gcs", "udpin://127.0.0.1:0", "--state-dir",
                                     str(work / "state"), "--seed", str(seed), "--tlog", str(tlog)],
                                    log_path=work / "autopilot.log")
        children.append(ap)
        with GcsClient(ready.udpin_port()) as gcs:
            gcs.wait_heartbeat(5.0)
            result = gcs.upload_mission(fence.to_plan())
            if result.result != mavlink.MAV_MISSION_ACCEPTED:
                raise RuntimeError(f"fence upload refused: {result}")
            for name, value in (("FENCE_ENABLE", 1), ("FENCE_TYPE", 4), ("FENCE_ACTION", 4)):
                assert gcs.param_set(name, value, mavlink.MAV_PARAM_TYPE_INT32).param_value == value
            arm_when_ready(gcs, 60.0)
            assert gcs.set_mode(GUIDED).result == mavlink.MAV_RESULT_ACCEPTED
            gcs.goal_local_ned(GOAL_EN_M[1], GOAL_EN_M[0])
            gcs.wait_text("Goal accepted", 10.0)
            deadline = time.monotonic() + wall_timeout_s
            status = gcs.wait_for(lambda m: m.get_type() == "FENCE_STATUS" and m.breach_count >= 1,
                                  max(deadline - time.monotonic(), 1.0))
            breach_s = status.breach_time / 1e3
            text = next((t for _, t in gcs.texts if t.startswith("Fence:") and "predicted" not in t), "")
            # Fly on (holding, drifting) until the truth has had time to cross.
            gcs.wait_for(lambda m: m.get_type() == "GLOBAL_POSITION_INT"
                         and m.time_boot_ms / 1e3 > breach_s + AFTER_BREACH_S, max(deadline - time.monotonic(), 1.0))
    finally:
        for child in reversed(children):
            child.stop()
    traj = read_trajectories(tlog, bathy)
    mean_cross = _first_inside(traj.estimate_time_s, traj.estimate_en_m, zone, 0.0)
    truth_cross = _first_inside(traj.truth_time_s, traj.truth_en_m, zone, 0.0)
    return SeedResult(seed=seed, breach_s=breach_s, mean_cross_s=mean_cross, truth_cross_s=truth_cross, text=text)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=20, help="seeds 0..N-1 (default 20)")
    p.add_argument("--first-seed", type=int, default=0)
    a = p.parse_args(argv)
    results = []
    with tempfile.TemporaryDirectory(prefix="envelope-current-") as tmp:
        print(f"{'seed':>4} {'breach s':>9} {'mean in s':>9} {'truth in s':>10} {'lead s':>7}  before truth")
        for seed in range(a.first_seed, a.first_seed + a.seeds):
            started = time.monotonic()
            try:
                r = run_current_seed(seed, Path(tmp) / f"seed{seed}")
            except Exception as exc:  # noqa: BLE001 - a benchmark reports every seed
                print(f"{seed:>4} failed: {type(exc).__name__}: {exc}")
                continue
            results.append(r)
            lead = r.truth_cross_s - r.breach_s
            print(f"{seed:>4} {r.breach_s:>9.1f} {r.mean_cross_s:>9.1f} {r.truth_cross_s:>10.1f} {lead:>7.1f}  "
                  f"{'yes' if r.before_truth else 'NO'}   ({time.monotonic() - started:.0f} s wall)", flush=True)
    ok = sum(r.before_truth for r in results)
    print(f"action before the truth crossed: {ok} of {a.seeds} seeds (target {a.seeds} of {a.seeds})")
    if results:
        leads = [r.truth_cross_s - r.breach_s for r in results]
        print(f"lead (truth crossing - breach), s: min {min(leads):.1f}, median {float(np.median(leads)):.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
