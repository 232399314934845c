"""Aggregated tables of a campaign: one row per group of axes (every label but the seed)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from campaign.spec import LABELS, CampaignRun

Z_95 = 1.959963984540054  # the standard normal's 97.5 % quantile: a two-sided 95 % interval


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (Wilson 1927), (0, 1) for n = 0.

    Unlike the normal approximation it stays inside [0, 1] and does not collapse to a point at
    0 or n successes, which is what small campaigns mostly see."""
    if n < 0 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n, got {successes}/{n}")
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    z2 = z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def _describe(values: Sequence[float], key: str) -> dict:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], float)
    if v.size == 0:
        return {f"{key}_median": math.nan, f"{key}_mean": math.nan, f"{key}_p90": math.nan}
    return {f"{key}_median": float(np.median(v)), f"{key}_mean": float(v.mean()),
            f"{key}_p90": float(np.percentile(v, 90))}


def groups(runs: Sequence[CampaignRun]) -> dict[tuple, list[CampaignRun]]:
    """The runs by group (their labels), in the spec's order."""
    out: dict[tuple, list[CampaignRun]] = {}
    for run in runs:
        out.setdefault(run.group, []).append(run)
    return out


def aggregate(runs: Sequence[CampaignRun], records: dict[str, dict]) -> list[dict]:
    """One row per group: runs stored / expected, median, mean and 90th percentile of the RMSE
    and the final error, the success (goal reached) rate and its Wilson 95 % interval."""
    rows = []
    for group, members in groups(runs).items():
        done = [records[r.run_id] for r in members if r.run_id in records]
        metrics = [rec["metrics"] for rec in done]
        k = sum(bool(m["reached_goal"]) for m in metrics)
        low, high = wilson_interval(k, len(metrics))
        rows.append({
            **dict(zip(LABELS, group)),
            "runs": len(metrics),
            "runs_expected": len(members),
            **_describe([m["rmse_m"] for m in metrics], "rmse_m"),
            **_describe([m["final_error_m"] for m in metrics], "final_error_m"),
            "successes": k,
            "success_rate": k / len(metrics) if metrics else math.nan,
            "success_ci95_low": low,
            "success_ci95_high": high,
            "grounded_rate": (sum(bool(m["grounded"]) for m in metrics) / len(metrics)) if metrics else math.nan,
        })
    return rows


def markdown(rows: Sequence[dict], *, title: str) -> str:
    head = ("| map | route | planner | particles | world_error_m | mode | runs | rmse_m median / mean / p90 "
            "| final_error_m median / mean / p90 | success (95 % CI) |\n"
            "|---|---|---|---|---|---|---|---|---|---|")
    lines = [f"# {title}", "", head]
    for r in rows:
        runs = f"{r['runs']}" if r["runs"] == r["runs_expected"] else f"{r['runs']} of {r['runs_expected']}"
        lines.append(
            f"| {r['map']} | {r['route']} | {r['planner']} | {r['particles']} | {r['world_error_m']:g} | {r['mode']} "
            f"| {runs} | {r['rmse_m_median']:.2f} / {r['rmse_m_mean']:.2f} / {r['rmse_m_p90']:.2f} "
            f"| {r['final_error_m_median']:.2f} / {r['final_error_m_mean']:.2f} / {r['final_error_m_p90']:.2f} "
            f"| {r['success_rate']:.2f} ({r['success_ci95_low']:.2f}-{r['success_ci95_high']:.2f}) |")
    lines += ["", "Success: the true track came within the goal radius without grounding; the interval is "
                  "Wilson's score interval (95 %)."]
    return "\n".join(lines) + "\n"
