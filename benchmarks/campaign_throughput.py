"""Harbour missions per hour through lauv-campaign on this machine (in-process runs, the embedded
Dask cluster: one worker process per CPU).

    .venv/bin/python benchmarks/campaign_throughput.py --map ../shared/maps/apdl-large.npz --runs 8

The missions are lauv-reproduce's harbour pair (``harbour-localization-aware`` and
``harbour-shortest`` on the Leixoes survey apdl-large.npz, 10,000 particles, 10 Hz, ~1.3 km
routes, 120 s of rest calibration), alternating, seeds 0, 1, ...; the store starts empty, so
every run is computed. The rate counts the campaign's whole wall time, cluster start-up and the
workers' first (numba-loading) runs included: a short campaign understates the steady rate. On a
machine shared with other work, the runs' CPU seconds give the rate of free cores as well. The
issue's target: >= 300 real-map missions per hour on 2 cores. Without the map (``--map``, else
$LAUV_HARBOUR_MAP, else lauv-reproduce's default) it says so and exits 0.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from campaign import __main__ as campaign_cli  # noqa: E402
from campaign.runner import default_workers  # noqa: E402
from experiments.reproduce import DEFAULT_HARBOUR_MAP  # noqa: E402

ROUTES = ("harbour-localization-aware", "harbour-shortest")
TARGET_PER_HOUR = 300.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", type=Path, default=Path(os.environ.get("LAUV_HARBOUR_MAP", DEFAULT_HARBOUR_MAP)),
                    help="the Leixoes survey apdl-large.npz (default $LAUV_HARBOUR_MAP, else "
                         f"{DEFAULT_HARBOUR_MAP})")
    ap.add_argument("--runs", type=int, default=8, help="missions (default 8, half on each route)")
    ap.add_argument("--workers", type=int, default=default_workers(), help="worker processes (default: the CPUs)")
    ap.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    if not args.map.is_file():
        print(f"campaign throughput: skipped: no harbour map at {args.map} (give --map FILE or LAUV_HARBOUR_MAP)")
        return 0
    per_route = max(1, args.runs // len(ROUTES))
    with tempfile.TemporaryDirectory(prefix="lauv-campaign-bench-") as tmp:
        spec = Path(tmp) / "harbour.toml"
        spec.write_text(
            '[campaign]\nname = "harbour-throughput"\n'
            f"harbour_map = {json.dumps(str(args.map.resolve()))}\n"
            f"[axes]\nroutes = {json.dumps(list(ROUTES))}\nseeds = {{ start = 0, count = {per_route} }}\n")
        t0 = time.perf_counter()
        code = campaign_cli.main([str(spec), "--out", str(Path(tmp) / "out"), "--workers", str(args.workers),
                                  "--no-figures", "--no-progress"])
        wall_s = time.perf_counter() - t0
        records = [json.loads(line) for line in (Path(tmp) / "out" / "runs.jsonl").read_text().splitlines()]
    n = len(records)
    run_s = [r["wall_s"] for r in records]
    cpu_s = [r["cpu_s"] for r in records]
    rate = 3600.0 * n / wall_s
    steady = 3600.0 * args.workers / (sum(run_s) / n)
    # On a machine other work shares, the CPU seconds a mission costs say what free cores would do.
    per_core = 3600.0 / (sum(cpu_s) / n)
    print(f"campaign throughput: {n} harbour missions in {wall_s:.1f} s wall on {args.workers} worker(s): "
          f"{rate:.0f} missions/hour; steady state from the mean run time ({sum(run_s) / n:.1f} s wall per worker): "
          f"{steady:.0f}/hour; from the mean CPU time ({sum(cpu_s) / n:.1f} s per mission): {per_core:.0f}/hour per "
          f"free core, {2 * per_core:.0f}/hour on 2 (target {TARGET_PER_HOUR:.0f}/hour on 2 cores)")
    if args.json is not None:
        args.json.write_text(json.dumps({"runs": n, "wall_s": wall_s, "workers": args.workers, "per_hour": rate,
                                         "steady_per_hour": steady, "per_free_core_per_hour": per_core,
                                         "run_wall_s": run_s, "run_cpu_s": cpu_s}, indent=1))
    return code


if __name__ == "__main__":
    raise SystemExit(main())
