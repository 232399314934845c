"""500-item mission upload over loopback UDP: how long from MISSION_COUNT to MISSION_ACK.

Two vehicles (``--target``, default both):

- ``protocol``: a child process (this script with ``--vehicle``): one loopback UDP socket, the
  real :class:`mission.mission_protocol.VehicleMissionServer` validating against the toy map, and
  a HEARTBEAT: the protocol alone;
- ``autopilot``: the real ``lauv-autopilot`` (with ``lauv-sim`` at dt 0.1 s, both started by
  ``sitl.processes`` in a temporary state directory), which also writes every accepted plan to
  ``<state-dir>/mission.plan`` (fsync'ed) before it ACKs, while running the lockstep simulation
  on the same event loop.

The ground station (:class:`mission.mission_protocol.GcsMissionClient` over
:class:`mission.mavlink_udp.MavlinkUdpLink`, what ``lauv-mission`` uses) uploads a plan of N
waypoints several times and the upload time is printed (target: < 1 s for 500 items), then one
``lauv-mission upload`` process is timed end to end (start-up, heartbeat wait, upload). Run:

    .venv/bin/python benchmarks/mission_upload.py              # 500 items, 5 repeats, both vehicles
    .venv/bin/python benchmarks/mission_upload.py --target autopilot
    .venv/bin/python benchmarks/mission_upload.py --target autopilot --flying   # also while a goal is flown
    .venv/bin/python benchmarks/mission_upload.py --items 1000 --repeat 3 --target protocol
"""

from __future__ import annotations

import argparse
import select
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mission.builtin_maps import toy_map  # noqa: E402
from mission.cli import Session  # noqa: E402
from mission.hil_codec import new_parser, parse_datagram  # noqa: E402
from mission.mavlink_udp import MavlinkUdpLink, parse_link_url  # noqa: E402
from mission.mission_files import write_qgc_plan  # noqa: E402
from mission.mission_items import GeoPosition, MissionPlan, MissionValidator, VehicleLimits, Waypoint  # noqa: E402
from mission.mission_protocol import GcsMissionClient, VehicleMissionServer  # noqa: E402


def make_plan(n: int, seed: int = 0) -> MissionPlan:
    bathy = toy_map()
    rng = np.random.default_rng(seed)
    lat, lon = bathy.to_geodetic(rng.uniform(5, 75, n), rng.uniform(-10, 50, n))
    return MissionPlan(items=tuple(Waypoint(position=GeoPosition(lat_deg=float(a), lon_deg=float(o), depth_m=15.0))
                                   for a, o in zip(lat, lon)))


def run_vehicle() -> None:
    """The child: answer mission messages until stdin closes."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = new_parser()
    server = VehicleMissionServer(validator=MissionValidator(bathymetry=toy_map(), limits=VehicleLimits(max_items=5000)),
                                  sysid=1)
    print(f"READY {sock.getsockname()[1]}", flush=True)
    peers: set = set()
    next_beat = 0.0

    def send(msg, addr) -> None:
        data = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        sock.sendto(data, addr)

    while True:
        now = time.monotonic()
        if now >= next_beat:
            for addr in peers:
                send(mavlink.MAVLink_heartbeat_message(12, 0, 1, 19, 3, 3), addr)
            next_beat = now + 1.0
        ready, _, _ = select.select([sock, sys.stdin], [], [], 0.05)
        if sys.stdin in ready and not sys.stdin.readline():
            return
        if sock in ready:
            data, addr = sock.recvfrom(65535)
            if addr not in peers:
                peers.add(addr)
                next_beat = 0.0
            for msg in parse_datagram(parser, data)[0]:
                if server.handles(msg):
                    for out in server.receive(msg, now_s=time.monotonic(), peer=addr).messages:
                        send(out.message, out.peer)
        for out in server.poll(now_s=time.monotonic()).messages:
            send(out.message, out.peer)


def measure(url, args, label: str) -> float:
    """Time the uploads to the vehicle at ``url``; print and return the median."""
    with MavlinkUdpLink(url, sysid=255, compid=190) as link:
        session = Session(link, clock=time.monotonic)
        session.wait_for_vehicle(10.0)
        times = []
        for i in range(args.repeat):
            plan = make_plan(args.items, seed=i)  # a different plan each time: the vehicle must replace it
            client = GcsMissionClient(target_system=session.target_system or 1)
            start = time.perf_counter()
            result = session.run_mission(client, client.upload(plan, now_s=time.monotonic()), cap_s=60)
            elapsed = time.perf_counter() - start
            if not result.ok or result.opaque_id != plan.opaque_id:
                raise SystemExit(f"{label}: upload {i} failed: {result.name} {result.detail}")
            times.append(elapsed)
        median = statistics.median(times)
        print(f"{label}: {args.items}-item upload over loopback UDP ({args.repeat} runs, validated on the toy map): "
              f"median {median:.3f} s, min {min(times):.3f} s, max {max(times):.3f} s (target < 1 s)", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.plan"
        path.write_text(write_qgc_plan(make_plan(args.items, seed=99)))
        script = Path(sys.executable).parent / "lauv-mission"
        cmd = [str(script)] if script.exists() else [sys.executable, "-m", "mission.cli"]
        start = time.perf_counter()
        r = subprocess.run([*cmd, "--connect", str(url), "upload", str(path)], capture_output=True, text=True)
        elapsed = time.perf_counter() - start
        status = "ok" if r.returncode == 0 else f"exit {r.returncode}: {r.stderr.strip()}"
        print(f"{label}: lauv-mission upload ({args.items} items) as a process, end to end: {elapsed:.3f} s ({status})",
              flush=True)
    return median


def measure_flying(port: int, args) -> None:
    """Uploads while the autopilot flies a GUIDED goal (lockstep frames on the same event loop)."""
    from sitl.gcs_client import GcsClient

    with GcsClient(port) as gcs:
        gcs.wait_heartbeat(5.0)
        deadline = time.monotonic() + 60.0
        while gcs.arm().result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED and time.monotonic() < deadline:
            gcs.poll(0.1)
        gcs.set_mode(4)  # GUIDED
        gcs.goal_local_ned(25.0, 60.0)
        gcs.poll(0.5)
        times = []
        for i in range(args.repeat):
            plan = make_plan(args.items, seed=100 + i)
            start = time.perf_counter()
            result = gcs.upload_mission(plan)
            times.append(time.perf_counter() - start)
            if not result.ok:
                raise SystemExit(f"upload while flying failed: {result.name}")
        print(f"lauv-autopilot while flying a goal: {args.items}-item upload ({args.repeat} runs): median "
              f"{statistics.median(times):.3f} s, min {min(times):.3f} s, max {max(times):.3f} s", flush=True)


def bench_protocol(args) -> float:
    child = subprocess.Popen([sys.executable, __file__, "--vehicle"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             text=True)
    try:
        port = int(child.stdout.readline().split()[1])
        return measure(parse_link_url(f"udpout://127.0.0.1:{port}"), args, "protocol vehicle")
    finally:
        child.stdin.close()
        child.wait(5)


def bench_autopilot(args) -> float:
    from sitl.processes import start_autopilot, start_sim

    with tempfile.TemporaryDirectory(prefix="lauv-bench-") as tmp:
        work = Path(tmp)
        sim, sim_ready = start_sim(["--dt", "0.1", "--seed", "0"], log_path=work / "sim.log")
        try:
            ap, ready = start_autopilot(
                ["--sim", sim_ready.url, "--gcs", "udpin://127.0.0.1:0", "--state-dir", str(work / "state"),
                 "--tlog", str(work / "autopilot.tlog"), "--seed", "0"], log_path=work / "autopilot.log")
            try:
                median = measure(parse_link_url(f"udpout://127.0.0.1:{ready.udpin_port()}"), args, "lauv-autopilot")
                saved = work / "state" / "mission.plan"
                print(f"lauv-autopilot: plan saved to <state-dir>/mission.plan: {saved.stat().st_size} bytes", flush=True)
                if args.flying:
                    measure_flying(ready.udpin_port(), args)
                return median
            finally:
                ap.stop()
        finally:
            sim.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--items", type=int, default=500)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--target", choices=["protocol", "autopilot", "both"], default="both",
                    help="which vehicle to upload to (default both)")
    ap.add_argument("--flying", action="store_true",
                    help="autopilot: also upload while it flies a GUIDED goal (dt 0.1 s lockstep)")
    ap.add_argument("--vehicle", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.vehicle:
        run_vehicle()
        return
    if args.target in ("protocol", "both"):
        bench_protocol(args)
    if args.target in ("autopilot", "both"):
        bench_autopilot(args)


if __name__ == "__main__":
    main()
