"""Lockstep SITL speed: how many times faster than real time lauv-sim + lauv-autopilot run.

Starts both as real processes on loopback (the same way ``lauv-sitl`` does), arms, sends the toy
map's goal and measures simulation seconds per wall second while the vehicle flies (the surface
fix before it is excluded: simulation time stands still while the vehicle waits idle; after the
goal the vehicle holds at depth and the simulation goes on). Each run times the same number of
frames whatever dt. Run:

    .venv/bin/python benchmarks/sitl_speed.py            # M = 200, dt 0.1 s and 0.02 s
    .venv/bin/python benchmarks/sitl_speed.py --dt 0.1 --particles 500 --repeat 3 --frames 5000
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sitl.gcs_client import GcsClient  # noqa: E402
from sitl.processes import start_autopilot, start_sim  # noqa: E402


def measure(dt_s: float, particles: int, flight_s: float, work: Path) -> float:
    sim, sim_ready = start_sim(["--seed", "0", "--dt", f"{dt_s:g}"], log_path=work / "sim.log")
    try:
        ap, ready = start_autopilot(
            ["--sim", sim_ready.url, "--gcs", "udpin://127.0.0.1:0", "--state-dir", str(work / "state"),
             "--tlog", str(work / "bench.tlog"), "--seed", "0", "--particles", str(particles),
             "--log-level", "WARNING"],
            log_path=work / "autopilot.log",
        )
    except BaseException:
        sim.stop()
        raise
    try:
        with GcsClient(ready.udpin_port()) as gcs:
            gcs.wait_heartbeat(10.0)
            deadline = time.monotonic() + 120.0
            while gcs.arm().result != mavlink.MAV_RESULT_ACCEPTED:
                if time.monotonic() > deadline:
                    raise RuntimeError("could not arm")
                gcs.poll(0.05)
            gcs.set_mode(4)
            gcs.goal_local_ned(25.0, 60.0)
            first = gcs.wait_for("GLOBAL_POSITION_INT", 5.0)
            w0 = time.monotonic()
            last = first
            while (last.time_boot_ms - first.time_boot_ms) / 1e3 < flight_s:
                last = gcs.wait_for("GLOBAL_POSITION_INT", 5.0)
            return (last.time_boot_ms - first.time_boot_ms) / 1e3 / (time.monotonic() - w0)
    finally:
        ap.stop()
        sim.stop()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dt", type=float, action="append", help="simulator sample time(s) (default 0.1 and 0.02)")
    p.add_argument("--particles", type=int, default=200)
    p.add_argument("--frames", type=int, default=3000, help="frames of flight to time per run (default 3000)")
    p.add_argument("--repeat", type=int, default=1)
    a = p.parse_args()
    print(f"lockstep SITL real-time factor, M = {a.particles}, {a.frames} frames of flight per run")
    for dt in a.dt or [0.1, 0.02]:
        factors = []
        for _ in range(a.repeat):
            with tempfile.TemporaryDirectory(prefix="lauv-bench-") as tmp:
                factors.append(measure(dt, a.particles, a.frames * dt, Path(tmp)))
        spread = f" (min {min(factors):.1f}, max {max(factors):.1f})" if len(factors) > 1 else ""
        print(f"  dt {dt:g} s ({1 / dt:g} Hz frames): {statistics.median(factors):.1f}x real time{spread}, "
              f"{statistics.median(factors) / dt:.0f} frames/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
