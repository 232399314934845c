"""The harbour benchmark: the paper's real-map route flown end to end in SITL, several seeds.

Runs the real ``lauv-sitl`` (lauv-sim + lauv-autopilot as two processes over loopback MAVLink)
on the Leixoes survey ``apdl-large.npz`` from the paper's start cell (90, 110) to its goal cell
(250, 25) at 2 m depth, over a simulated seafloor that differs from the map by a 0.3 m smooth
error field, at the autopilot's defaults for a survey map, and summarises what each run's
``results.json`` says. The map is not the project's: give it with ``--map`` (default
``../shared/maps/apdl-large.npz``); without it the benchmark says so and exits 0.

    .venv/bin/python benchmarks/harbour_sitl.py                   # seeds 0-4, shortest route
    .venv/bin/python benchmarks/harbour_sitl.py --planner localization-aware --seeds 10

Targets (issue 9): RMSE median <= 10 m, the truth within 30 m of the goal on >= 4 of 5 runs,
never grounded, consistency >= 0.9 on every run, every run >= 20x real time. They are printed
against the measured values; the exit status is 0 either way (a benchmark reports, it does not
fail a build).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

DEFAULT_MAP = Path("..") / "shared" / "maps" / "apdl-large.npz"
START_EN_M = (-1646.0, 1081.0)
GOAL_EN_M = (-46.0, 231.0)


def run_seed(map_path: Path, seed: int, planner: str, out: Path, world_error_m: float) -> dict:
    cmd = [
        sys.executable, "-m", "sitl", "--map", str(map_path),
        "--start-east", f"{START_EN_M[0]:g}", "--start-north", f"{START_EN_M[1]:g}",
        "--goal-east", f"{GOAL_EN_M[0]:g}", "--goal-north", f"{GOAL_EN_M[1]:g}",
        "--depth", "2", "--world-error-m", f"{world_error_m:g}", "--planner", planner,
        "--seed", str(seed), "--no-progress", "--no-figures", "--out", str(out),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    rows = json.loads((out / "results.json").read_text()) if (out / "results.json").is_file() else []
    row = rows[0] if rows else {}
    row["exit_status"] = proc.returncode
    if not rows:
        row["error"] = (proc.stderr.strip().splitlines() or ["no results.json"])[-1]
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", type=Path, default=DEFAULT_MAP, help=f"the survey (default {DEFAULT_MAP})")
    ap.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 (default 5)")
    ap.add_argument("--planner", choices=("shortest", "localization-aware"), default="shortest")
    ap.add_argument("--world-error-m", type=float, default=0.3)
    ap.add_argument("--out", type=Path, default=Path("out/harbour-sitl"), help="results.json of the benchmark")
    args = ap.parse_args(argv)
    if not args.map.is_file():
        print(f"harbour_sitl: no map at {args.map} (give --map FILE): skipped")
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    with tempfile.TemporaryDirectory(prefix="harbour-sitl-") as tmp:
        for seed in range(args.seeds):
            row = run_seed(args.map, seed, args.planner, Path(tmp) / f"seed{seed}", args.world_error_m)
            row["seed"] = seed
            rows.append(row)
            print(f"seed {seed}: exit {row['exit_status']}, rmse {row.get('rmse_m', float('nan')):.2f} m, "
                  f"crlb {row.get('crlb_rmse_m', float('nan')):.2f} m, consistency {row.get('consistency', float('nan')):.2f}, "
                  f"closest {row.get('closest_to_goal_m', float('nan')):.1f} m, grounded {row.get('grounded')}, "
                  f"{row.get('real_time_factor', float('nan')):.1f}x real time", flush=True)
    ok = [r for r in rows if "rmse_m" in r]
    summary = {
        "map": str(args.map), "planner": args.planner, "seeds": args.seeds, "world_error_m": args.world_error_m,
        "rmse_median_m": statistics.median(r["rmse_m"] for r in ok) if ok else None,
        "crlb_rmse_median_m": statistics.median(r["crlb_rmse_m"] for r in ok) if ok else None,
        "reached": sum(bool(r.get("reached_goal")) for r in ok),
        "grounded": sum(bool(r.get("grounded")) for r in ok),
        "consistency_min": min((r["consistency"] for r in ok), default=None),
        "real_time_factor_min": min((r["real_time_factor"] for r in ok), default=None),
        "runs": rows,
    }
    (args.out / "results.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(
        f"\n{args.planner}, {len(ok)}/{args.seeds} runs with results: RMSE median {summary['rmse_median_m']:.2f} m "
        f"(target <= 10), reached {summary['reached']}/{args.seeds} (target >= {round(0.8 * args.seeds)}), "
        f"grounded {summary['grounded']} (target 0), consistency min {summary['consistency_min']:.2f} (target >= 0.9), "
        f"real-time factor min {summary['real_time_factor_min']:.1f}x (target >= 20x); {args.out / 'results.json'}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
