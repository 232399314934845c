"""``lauv-campaign SPEC``: every run of a campaign spec (TOML, see campaign/spec.py; ``paper`` is
the built-in spec of lauv-reproduce's scenarios), the ones not yet in the store, on an embedded
Dask cluster (one worker process per CPU) or on a running scheduler (``--scheduler
tcp://HOST:8786``; loopback only unless ``--allow-remote``). Results are appended to
OUT/runs.jsonl as they finish, so an interrupted campaign resumes where it stopped and a
finished one does nothing; then OUT/summary.md and summary.json (per group of axes: median, mean
and 90th percentile of the RMSE and the final error, the success rate and its Wilson 95 %
interval) and the figures (error envelopes, final-error CDFs, success against the particle count
or the world's error).

Exit status: 0 every run is in the store; 1 some runs failed (each said on stderr; a re-run
retries them); 2 a bad spec or option; 130 interrupted (the runs stored so far stay).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from campaign.runner import (DEFAULT_RETRIES, SchedulerAddressError, check_scheduler, default_workers, quiet_dask_logs,
                             run_campaign)
from campaign.spec import BUILTIN_SPECS_DIR, CampaignSpec, SpecError, builtin_spec, load_spec
from campaign.stats import aggregate, markdown
from campaign.store import RunStore, StoreLockedError, read_records
from mission.cli_types import plain_help

log = logging.getLogger("campaign")

STORE_NAME = "runs.jsonl"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lauv-campaign", description=plain_help(__doc__))
    builtin = sorted(f.stem for f in BUILTIN_SPECS_DIR.glob("*.toml"))
    p.add_argument("spec", metavar="SPEC", help=f"campaign spec file (TOML), or a built-in one: {', '.join(builtin)}")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="output directory (default out/campaign/<the spec's name>)")
    p.add_argument("--store", type=Path, default=None, metavar="FILE",
                   help=f"the run store, JSON Lines (default OUT/{STORE_NAME})")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                       help="a running Dask scheduler (default: an embedded LocalCluster on this machine)")
    where.add_argument("--workers", type=int, default=None, metavar="N",
                       help=f"worker processes of the embedded cluster (default {default_workers()}, the CPUs; "
                            "1 = in this process, no cluster)")
    p.add_argument("--allow-remote", action="store_true", help="allow a --scheduler that is not on loopback")
    p.add_argument("--sitl", action="store_true",
                   help="fly every run as a lauv-sim + lauv-autopilot process pair (the spec's mode = \"sitl\")")
    p.add_argument("--harbour-map", type=Path, default=None, metavar="FILE",
                   help="the harbour survey for harbour-* routes (default: the spec's harbour_map, else "
                        "lauv-reproduce's ../shared/maps/apdl-large.npz)")
    p.add_argument("--retries", type=int, default=DEFAULT_RETRIES, metavar="N",
                   help=f"re-runs of a run that raised (default {DEFAULT_RETRIES})")
    p.add_argument("--dry-run", action="store_true", help="say how many runs there are and are left; run nothing")
    p.add_argument("--report", action="store_true", help="only write the tables and figures from the store")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def spec_path(text: str) -> Path:
    path = Path(text)
    if not path.exists() and "/" not in text and not text.endswith(".toml") and builtin_spec(text).is_file():
        return builtin_spec(text)
    return path


def write_report(spec: CampaignSpec, records: dict[str, dict], out: Path, *, figures: bool) -> list[dict]:
    """summary.json, summary.md and the figures of the spec's runs that are in ``records``."""
    rows = aggregate(spec.runs, records)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(rows, indent=2) + "\n")
    table = markdown(rows, title=f"Campaign {spec.name}")
    (out / "summary.md").write_text(table)
    if figures:
        from campaign import figures as campaign_figures

        campaign_figures.write_figures(out, spec.runs, records, rows, spec.varied, spec.name)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    quiet_dask_logs()
    if args.workers is not None and args.workers < 1:
        ap.error("--workers must be >= 1")
    if args.retries < 0:
        ap.error("--retries must be >= 0")
    if args.scheduler is not None:
        try:
            check_scheduler(args.scheduler, allow_remote=args.allow_remote)
        except SchedulerAddressError as exc:
            ap.error(str(exc))
    try:
        spec = load_spec(spec_path(args.spec), sitl=args.sitl, harbour_map=args.harbour_map)
    except SpecError as exc:
        ap.error(str(exc))
    for name in spec.skipped:
        print(f"lauv-campaign: route {name} skipped: no harbour map (give --harbour-map FILE)", file=sys.stderr)
    out = args.out or Path("out") / "campaign" / spec.name
    store_path = args.store or out / STORE_NAME
    unique = {r.run_id for r in spec.runs}
    if args.dry_run or args.report:
        records = {r["run_id"]: r for r in read_records(store_path)}
        have = len(unique & set(records))
        print(f"lauv-campaign: {spec.name}: {len(unique)} runs, {have} in {store_path}, {len(unique) - have} to do")
        if args.report:
            print(markdown(write_report(spec, records, out, figures=not args.no_figures), title=f"Campaign {spec.name}"))
        return 0
    try:
        store = RunStore(store_path)
    except StoreLockedError as exc:
        print(f"lauv-campaign: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"lauv-campaign: --store: {exc}", file=sys.stderr)
        return 2
    with store:
        try:
            outcome = run_campaign(spec.runs, store, scheduler=args.scheduler, workers=args.workers,
                                   allow_remote=args.allow_remote, progress=not args.no_progress,
                                   retries=args.retries, desc=spec.name)
        except KeyboardInterrupt:
            print(f"lauv-campaign: interrupted; {len(unique & set(store.records))} of {len(unique)} runs are in "
                  f"{store_path} (run again to resume)", file=sys.stderr)
            return 130
        if outcome.computed == 0 and not outcome.failed:
            print(f"lauv-campaign: nothing to do: all {outcome.total} runs of {spec.name} are in {store_path}")
            return 0
        records = dict(store.records)
    rows = write_report(spec, records, out, figures=not args.no_figures)
    print(markdown(rows, title=f"Campaign {spec.name}"))
    rate = 3600.0 * outcome.computed / outcome.wall_s if outcome.wall_s > 0 else float("nan")
    print(f"{outcome.computed} run(s) in {outcome.wall_s:.1f} s wall on {outcome.workers} worker(s) "
          f"({rate:.0f} runs/hour); {outcome.already} were already stored; results in {out}")
    for run_id, why in outcome.failed:
        print(f"lauv-campaign: run {run_id[:12]} failed: {why}", file=sys.stderr)
    return 1 if outcome.failed else 0


def cli() -> None:
    sys.exit(main())


if __name__ == "__main__":
    cli()
