"""A campaign's figures (PNG, Agg, experiments/report.py's style): per map and route, the
estimate's error against time (median and 10-90 % band over the seeds) and the CDF of the final
error, one curve per group; and the success rate (Wilson 95 % bars) against the particle count
and the world's error when the campaign varies them."""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Sequence
from pathlib import Path

from experiments import report  # noqa: F401 - selects the Agg backend before pyplot

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from campaign.spec import LABELS, CampaignRun  # noqa: E402
from campaign.stats import groups  # noqa: E402

log = logging.getLogger(__name__)

ENVELOPE_POINTS = 200
BAND_PERCENTILES = (10.0, 90.0)
# The envelope stops where fewer than this fraction of a group's runs are still flying (a median
# over the one slowest run is not an envelope).
ENVELOPE_MIN_FRACTION = 0.5
AXIS_TITLES = {"particles": "particle count M", "world_error_m": "world error sigma (m)"}


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", str(text)).strip("_") or "x"


def _curve_label(labels: dict, shown: Sequence[str]) -> str:
    parts = []
    for k in shown:
        v = labels[k]
        parts.append(f"M={v}" if k == "particles" else f"world {v:g} m" if k == "world_error_m" else str(v))
    return ", ".join(parts) or "all runs"


def envelope(series: Sequence[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(time, median, low, high) of the error over runs, on a common grid up to where fewer than
    ENVELOPE_MIN_FRACTION of the runs remain."""
    ends = [s["time_s"][-1] for s in series if s["time_s"]]
    if not ends:
        return (np.zeros(0),) * 4
    grid = np.linspace(0.0, max(ends), ENVELOPE_POINTS)
    rows = []
    for s in series:
        t = np.asarray(s["time_s"], float)
        e = np.asarray([math.nan if v is None else v for v in s["error_m"]], float)
        if t.size == 0:
            continue
        rows.append(np.where((grid >= t[0]) & (grid <= t[-1]), np.interp(grid, t, e), np.nan))
    stack = np.vstack(rows)
    alive = np.isfinite(stack).sum(axis=0) >= max(1, math.ceil(ENVELOPE_MIN_FRACTION * len(rows)))
    stack, grid = stack[:, alive], grid[alive]
    with np.errstate(all="ignore"):
        med = np.nanmedian(stack, axis=0)
        low, high = np.nanpercentile(stack, BAND_PERCENTILES, axis=0)
    return grid, med, low, high


def envelope_figure(curves: dict[str, list[dict]], title: str):
    fig, ax = plt.subplots(figsize=(9, 4.5), constrained_layout=True)
    for (label, series), colour in zip(curves.items(), plt.rcParams["axes.prop_cycle"].by_key()["color"] * 10):
        t, med, low, high = envelope(series)
        ax.plot(t, med, color=colour, lw=1.5, label=f"{label}: median ({len(series)} runs)")
        ax.fill_between(t, low, high, color=colour, alpha=0.2, lw=0, label=f"{label}: 10-90 %")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position error of the estimate (m)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return fig


def cdf_figure(curves: dict[str, list[float]], title: str):
    fig, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
    for label, values in curves.items():
        v = np.sort(np.asarray([x for x in values if x is not None and math.isfinite(x)], float))
        if v.size:
            ax.step(np.concatenate([[0.0], v]), np.arange(v.size + 1) / v.size, where="post",
                    label=f"{label} ({v.size} runs)")
    ax.set_xlabel("final position error (m)")
    ax.set_ylabel("fraction of runs (CDF)")
    ax.set_ylim(0, 1.02)
    ax.set_title(title)
    ax.legend(fontsize=8)
    return fig


def success_figure(rows: Sequence[dict], axis: str, shown: Sequence[str], title: str):
    """Success rate with its Wilson 95 % interval against ``axis``, a line per other group."""
    fig, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
    lines: dict[str, list[dict]] = {}
    for r in rows:
        if r["runs"]:
            lines.setdefault(_curve_label(r, [k for k in shown if k != axis]), []).append(r)
    for label, members in lines.items():
        members.sort(key=lambda r: r[axis])
        x = np.array([r[axis] for r in members], float)
        y = np.array([r["success_rate"] for r in members])
        err = np.array([[r["success_rate"] - r["success_ci95_low"] for r in members],
                        [r["success_ci95_high"] - r["success_rate"] for r in members]])
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=label)
    ax.set_xlabel(AXIS_TITLES.get(axis, axis))
    if axis == "particles":
        ax.set_xscale("log")
    ax.set_ylabel("success rate (goal reached), Wilson 95 %")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.legend(fontsize=8)
    return fig


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_figures(out_dir: Path, runs: Sequence[CampaignRun], records: dict[str, dict], rows: Sequence[dict],
                  varied: Sequence[str], name: str) -> list[Path]:
    """Every figure of the module docstring to ``out_dir``; the files written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    shown = [k for k in varied if k not in ("map", "route")]
    by_place: dict[tuple, dict[str, list[dict]]] = {}
    for group, members in groups(runs).items():
        labels = dict(zip(LABELS, group))
        done = [records[r.run_id] for r in members if r.run_id in records]
        if done:
            by_place.setdefault((labels["map"], labels["route"]), {})[_curve_label(labels, shown)] = done
    for (map_label, route), curves in by_place.items():
        where = f"map {map_label}, route {route}"
        written.append(_save(envelope_figure({k: [r["series"] for r in v] for k, v in curves.items()},
                                             f"{name}: {where}: error against time"),
                             out_dir / f"errors_{_slug(map_label)}_{_slug(route)}.png"))
        written.append(_save(cdf_figure({k: [r["metrics"]["final_error_m"] for r in v] for k, v in curves.items()},
                                        f"{name}: {where}: final error"),
                             out_dir / f"cdf_final_error_{_slug(map_label)}_{_slug(route)}.png"))
    for axis in ("world_error_m", "particles"):
        if axis in varied:
            written.append(_save(success_figure(rows, axis, [k for k in varied if k != "mode"] , f"{name}: success "
                                                f"against {AXIS_TITLES[axis]}"), out_dir / f"success_vs_{axis}.png"))
    log.info("%d figure(s) written to %s", len(written), out_dir)
    return written
