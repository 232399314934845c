"""``python -m telemetry.healthcheck``: is a LAUV process alive and answering? (container healthcheck)

Connects as a Zenoh client (default ``tcp/127.0.0.1:7447``: inside a container, the process's
own loopback listener, so the check does not depend on the router), then requires

1. the liveliness token ``lauv/<sysid>/alive/<role>``, and
2. an answer from its status queryable (``lauv/<sysid>/status`` or ``lauv/<sysid>/sim/status``),
   whose ``last_publish_age_s`` is at most ``--max-age`` (the process's loop still publishes;
   0 = do not check).

Exit status 0 = healthy; 1 = not, with one line on stderr saying why (Docker keeps it).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from mission.cli_types import plain_help
from telemetry.keys import SIM_STATUS, STATUS
from telemetry.options import (
    DEFAULT_ENDPOINT,
    TelemetryConfigError,
    add_zenoh_arguments,
    build_config,
    clean_zenoh_error,
    options_from_args,
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m telemetry.healthcheck", description=plain_help(__doc__))
    p.add_argument("--role", choices=["autopilot", "sim", "any"], default="any",
                   help="which process must be alive (default any)")
    p.add_argument("--sysid", default="*", help="MAVLink system id, or * for any (default *)")
    p.add_argument("--timeout", type=float, default=3.0, metavar="S", help="query timeout (default 3 s)")
    p.add_argument("--max-age", type=float, default=30.0, metavar="S",
                   help="fail if the process last published more than S wall seconds ago (0 = no check; default 30)")
    add_zenoh_arguments(p, default_connect=(DEFAULT_ENDPOINT,), default_mode="client")
    return p


def check(args: argparse.Namespace) -> str | None:
    """None when healthy, else the reason."""
    import zenoh

    conf = build_config(options_from_args(args))
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        return f"cannot connect: {clean_zenoh_error(exc)}"
    try:
        sysid = args.sysid
        roles = ["autopilot", "sim"] if args.role == "any" else [args.role]
        tokens = [str(r.ok.key_expr) for r in session.liveliness().get(f"lauv/{sysid}/alive/*", timeout=args.timeout)
                  if r.ok is not None]
        found = [t for t in tokens if t.rsplit("/", 1)[-1] in roles]
        if not found:
            return f"no liveliness token lauv/{sysid}/alive/{'|'.join(roles)} (seen: {', '.join(tokens) or 'none'})"
        role = found[0].rsplit("/", 1)[-1]
        sid = found[0].split("/")[1]
        selector = f"lauv/{sid}/{STATUS if role == 'autopilot' else SIM_STATUS}"
        replies = [r.ok for r in session.get(selector, timeout=args.timeout) if r.ok is not None]
        if not replies:
            return f"{selector}: no answer within {args.timeout:g} s"
        status = json.loads(replies[0].payload.to_bytes())
        age = status.get("last_publish_age_s")
        if args.max_age > 0 and (age is None or age > args.max_age):
            return f"{selector}: last published {age if age is not None else 'never'} s ago (> {args.max_age:g} s)"
        return None
    finally:
        session.close()


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        reason = check(args)
    except TelemetryConfigError as exc:
        parser.error(str(exc))
    if reason is not None:
        print(f"unhealthy: {reason}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
