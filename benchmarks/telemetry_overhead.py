"""Telemetry overhead: lockstep SITL speed with Zenoh off vs the Zenoh endpoint unreachable.

Flies ``lauv-sitl`` (toy map, lockstep, as fast as possible) several times in each mode,
interleaved so that machine drift hits both alike, and prints the real-time factor of each
(simulated seconds of flight per wall second, as ``lauv-sitl`` reports it) and whether the
unreachable case stays within 10 % of Zenoh off (the acceptance criterion). Modes:

- ``off``: ``--no-zenoh``;
- ``unreachable``: peer mode connecting to a closed loopback port, listening nowhere (no router,
  no network: Zenoh retries in the background for the whole flight);
- ``monitored`` (``--with-monitor``): the autopilot listens on a free port and a ``lauv-monitor``
  process subscribes to everything;
- ``stalled`` (``--with-monitor``): the same, the monitor SIGSTOPped after 2 s (a stalled subscriber).

On a 2-core machine the monitor process itself competes with the two SITL processes for CPU
while it runs, so ``monitored`` measures that too, not only the cost inside the control loop.

    .venv/bin/python benchmarks/telemetry_overhead.py                 # 3 runs per mode
    .venv/bin/python benchmarks/telemetry_overhead.py --repeat 5 --with-monitor

It needs ``lauv-sitl`` with the ``--zenoh-*`` options (docs/telemetry.md, Wiring) and says so
otherwise (exit status 2).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RTF_RE = re.compile(r"real-time factor (?P<rtf>[0-9.]+)x")
WITHIN = 0.10


def program(name: str) -> list[str]:
    local = Path(sys.executable).with_name(name)
    if local.exists():
        return [str(local)]
    found = shutil.which(name)
    if found:
        return [found]
    raise SystemExit(f"{name} is not installed (pip install -e .)")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sitl_has_zenoh_options() -> bool:
    out = subprocess.run(program("lauv-sitl") + ["--help"], capture_output=True, text=True, timeout=60).stdout
    return all(opt in out for opt in ("--no-zenoh", "--zenoh-connect", "--zenoh-listen", "--zenoh-mode"))


def fly(mode: str, args: argparse.Namespace, work: Path) -> float:
    out = work / f"out-{mode}"
    base = program("lauv-sitl") + ["--no-figures", "--no-progress", "--out", str(out), "--map", args.map,
                                   "--seed", str(args.seed), "--particles", str(args.particles), *args.sitl_arg]
    monitor = None
    if mode == "off":
        cmd = base + ["--no-zenoh"]
    elif mode == "unreachable":
        cmd = base + ["--zenoh-mode", "peer", "--zenoh-connect", f"tcp/127.0.0.1:{free_port()}",
                      "--zenoh-listen", "none"]
    else:
        ep = f"tcp/127.0.0.1:{free_port()}"
        cmd = base + ["--zenoh-listen", ep]
        # The monitor connects as a client and keeps retrying until the autopilot listens.
        monitor = subprocess.Popen(
            [sys.executable, "-c", _MONITOR_LOOP, ep], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
    try:
        t0 = time.monotonic()
        if mode == "stalled":
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            time.sleep(2.0)
            assert monitor is not None
            os.killpg(monitor.pid, signal.SIGSTOP)
            stdout, stderr = proc.communicate(timeout=600)
            returncode = proc.returncode
        else:
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
            stdout, stderr, returncode = done.stdout, done.stderr, done.returncode
        wall = time.monotonic() - t0
    finally:
        if monitor is not None:
            os.killpg(monitor.pid, signal.SIGKILL)
            monitor.wait(10)
    m = RTF_RE.search(stdout)
    if returncode != 0 or m is None:
        raise SystemExit(f"lauv-sitl ({mode}) failed (status {returncode}):\n{stdout}\n{stderr}")
    rtf = float(m["rtf"])
    print(f"  {mode:12s} real-time factor {rtf:6.1f}x  (run {wall:.1f} s wall)", flush=True)
    return rtf


# A monitor that (re)connects until it can, then subscribes to everything until killed.
_MONITOR_LOOP = r"""
import sys, time, zenoh
from telemetry.options import ZenohOptions, build_config
conf = build_config(ZenohOptions(mode="client", connect=(sys.argv[1],)))
while True:
    try:
        s = zenoh.open(conf)
        break
    except zenoh.ZError:
        time.sleep(0.05)
n = [0]
s.declare_subscriber("lauv/**", lambda sample: n.__setitem__(0, n[0] + 1))
while True:
    time.sleep(1)
"""


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeat", type=int, default=3, help="runs per mode (default 3)")
    p.add_argument("--map", default="toy")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--particles", type=int, default=200)
    p.add_argument("--with-monitor", action="store_true", help="also the monitored and stalled-subscriber modes")
    p.add_argument("--sitl-arg", action="append", default=[], help="extra lauv-sitl argument (repeatable)")
    args = p.parse_args()
    if not sitl_has_zenoh_options():
        print("lauv-sitl has no --zenoh-* options yet (the wiring in docs/telemetry.md is not done): "
              "nothing to compare", file=sys.stderr)
        return 2
    modes = ["off", "unreachable"] + (["monitored", "stalled"] if args.with_monitor else [])
    results: dict[str, list[float]] = {m: [] for m in modes}
    print(f"lockstep SITL, map {args.map}, M = {args.particles}, {args.repeat} run(s) per mode, interleaved")
    with tempfile.TemporaryDirectory(prefix="lauv-telemetry-bench-") as tmp:
        for r in range(args.repeat):
            # Rotate the order every round so that no mode always runs first or last.
            for mode in modes[r % len(modes):] + modes[:r % len(modes)]:
                results[mode].append(fly(mode, args, Path(tmp)))
    print("median real-time factor:")
    off = statistics.median(results["off"])
    for mode in modes:
        med = statistics.median(results[mode])
        spread = f" (min {min(results[mode]):.1f}, max {max(results[mode]):.1f})" if len(results[mode]) > 1 else ""
        print(f"  {mode:12s} {med:6.1f}x{spread}  {100 * (med / off - 1):+5.1f} % vs off")
    ratio = statistics.median(results["unreachable"]) / off
    verdict = "within" if ratio >= 1 - WITHIN else "NOT within"
    print(f"Zenoh unreachable vs off: {100 * (ratio - 1):+.1f} %: {verdict} {100 * WITHIN:.0f} %")
    return 0 if ratio >= 1 - WITHIN else 1


if __name__ == "__main__":
    raise SystemExit(main())
