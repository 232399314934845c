"""Figures for a reproduction or SITL run, in the spirit of the paper's Figs. 2-7 (PNG, Agg backend)."""

from __future__ import annotations

import logging
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import PathCollection  # noqa: E402

from mission.bathymetry import BathymetryMap  # noqa: E402
from mission.maps import load_map  # noqa: E402

log = logging.getLogger(__name__)

_SNAP_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red")
DEPTH_LABEL = "seafloor depth (m)"
MISSION_WAYPOINT_LABEL = "mission waypoint (item seq)"


def _extent_km(bathy: BathymetryMap, scale: float):
    e0, e1, n0, n1 = bathy.extent_m
    half = bathy.cell_m / 2
    return [(e0 - half) / scale, (e1 + half) / scale, (n0 - half) / scale, (n1 + half) / scale]


def _scale(bathy: BathymetryMap) -> tuple[float, str]:
    return (1000.0, "km") if bathy.cell_m >= 100 else (1.0, "m")


def _label_axes(ax, unit: str) -> None:
    ax.set_xlabel(f"east ({unit})")
    ax.set_ylabel(f"north ({unit})")


def _depth_shading(fig, ax, bathy: BathymetryMap, s: float, **kw):
    """The map's depth as an image with its colorbar (the unit on the bar)."""
    im = ax.imshow(bathy.depth_m, origin="lower", extent=_extent_km(bathy, s), **kw)
    fig.colorbar(im, ax=ax, label=DEPTH_LABEL)
    return im


def map_figure(bathy: BathymetryMap, start=None, goal=None):
    """Depth and terrain variation M_I side by side (paper Figs. 2 and 5); the figure."""
    s, unit = _scale(bathy)
    ext = _extent_km(bathy, s)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), constrained_layout=True)
    _depth_shading(fig, axes[0], bathy, s, cmap="viridis_r")
    axes[0].set_title("seafloor depth")
    im = axes[1].imshow(bathy.terrain_variation, origin="lower", extent=ext, cmap="magma", vmin=0, vmax=1)
    fig.colorbar(im, ax=axes[1], label="terrain variation M_I (eq. 4, dimensionless)")
    axes[1].set_title("terrain variation M_I")
    for ax in axes:
        if start is not None:
            ax.plot(start[0] / s, start[1] / s, "wo", mec="k", label="start")
        if goal is not None:
            ax.plot(goal[0] / s, goal[1] / s, "w*", mec="k", ms=14, label="goal")
        _label_axes(ax, unit)
        if start is not None or goal is not None:
            ax.legend(loc="upper right")
    fig.suptitle(f"Map {bathy.name} ({bathy.cell_m:g} m cells)")
    return fig


def plot_map(bathy: BathymetryMap, path: Path, start=None, goal=None) -> None:
    """:func:`map_figure` to a PNG."""
    fig = map_figure(bathy, start, goal)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_figure(bathy: BathymetryMap, route, result, title: str, *, mission_waypoints=None):
    """Planned route, true vs estimated trajectory and particle snapshots (paper Figs. 3, 4, 6, 7)
    over the map's depth; the figure.

    ``route``: ``waypoints_en_m`` (start first, goal last) and ``planner``; ``title``: the run
    (scenario and seed), completed with the map and the planner; ``mission_waypoints``: the
    flown mission's points as (item seq, east_m, north_m), marked and numbered by seq."""
    s, unit = _scale(bathy)
    fig, ax = plt.subplots(figsize=(10, 6), constrained_layout=True)
    _depth_shading(fig, ax, bathy, s, cmap="Greys", alpha=0.6)
    for (t, p), c in zip(result.snapshots, _SNAP_COLOURS):
        ax.scatter(p[:, 0] / s, p[:, 1] / s, s=3, color=c, alpha=0.5, label=f"particles t={t:.0f} s")
    wp = np.asarray(route.waypoints_en_m, dtype=float).reshape(-1, 2)
    ax.plot(wp[:, 0] / s, wp[:, 1] / s, "k--", lw=1, label=f"planned route ({route.planner} planner)")
    ax.plot(result.truth_en_m[:, 0] / s, result.truth_en_m[:, 1] / s, "b-", lw=1.5, label="true trajectory")
    ax.plot(result.estimate_en_m[:, 0] / s, result.estimate_en_m[:, 1] / s, "r-", lw=1.2, label="estimate")
    marks = [wp]
    if mission_waypoints:
        pts = np.array([(e, n) for _, e, n in mission_waypoints], dtype=float)
        ax.plot(pts[:, 0] / s, pts[:, 1] / s, "s", color="tab:purple", mec="k", ms=7, ls="none", zorder=4,
                label=MISSION_WAYPOINT_LABEL)
        for number, e, n in mission_waypoints:
            ax.annotate(str(number), (e / s, n / s), textcoords="offset points", xytext=(6, 6), fontsize=9,
                        fontweight="bold", zorder=5,
                        bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="tab:purple", alpha=0.85))
        marks.append(pts)
    if len(wp):
        ax.plot(wp[0, 0] / s, wp[0, 1] / s, "ko", label="start")
        ax.plot(wp[-1, 0] / s, wp[-1, 1] / s, "k*", ms=14, label="goal" if not mission_waypoints else "goal (mission end)")
    # Zoom on the route and the truth (the estimate may wander far off when lost).
    pts = np.vstack([*marks, result.truth_en_m.reshape(-1, 2)]) / s
    ext = _extent_km(bathy, s)
    if len(pts):
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        pad = 0.15 * max(float(np.max(hi - lo)), 10.0 * bathy.cell_m / s)
        ax.set_xlim(max(ext[0], lo[0] - pad), min(ext[1], hi[0] + pad))
        ax.set_ylim(max(ext[2], lo[1] - pad), min(ext[3], hi[1] + pad))
    ax.set_title(f"{title}: map {bathy.name}, {route.planner} planner\n"
                 f"rmse {result.rmse_m:.2f} m, final error {result.final_error_m:.2f} m")
    _label_axes(ax, unit)
    legend = ax.legend(loc="best", fontsize=8)
    for handle in getattr(legend, "legend_handles", ()):  # particle dots readable, other markers as drawn
        if isinstance(handle, PathCollection):
            handle.set_sizes([20.0])
    return fig


def plot_run(bathy: BathymetryMap, route, result, path: Path, title: str, *, mission_waypoints=None) -> None:
    """:func:`run_figure` to a PNG."""
    fig = run_figure(bathy, route, result, title, mission_waypoints=mission_waypoints)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def errors_figure(groups: dict[str, list], title: str):
    """Position error of the estimate against time, every seed, one colour per scenario; the figure."""
    fig, ax = plt.subplots(figsize=(9, 4.5), constrained_layout=True)
    for (label, results), c in zip(groups.items(), ("tab:red", "tab:blue", "tab:green", "tab:purple")):
        for i, r in enumerate(results):
            err = np.hypot(*(r.estimate_en_m - r.truth_en_m).T)
            ax.plot(r.time_s, err, color=c, alpha=0.35, lw=0.8, label=label if i == 0 else None)
            if r.crlb_sigma_m is not None:
                # The physical limit along this run's true track (posterior CRLB, 1 sigma).
                ax.plot(r.time_s, r.crlb_sigma_m, color=c, lw=1.2, ls="--", alpha=0.8,
                        label=f"{label}: CRLB (1 sigma)" if i == 0 else None)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position error of the estimate (m)")
    ax.set_title(title)
    ax.legend()
    return fig


def plot_errors(groups: dict[str, list], path: Path, title: str) -> None:
    """:func:`errors_figure` to a PNG."""
    fig = errors_figure(groups, title)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_figures(out_dir: Path, scenarios, routes, by_scenario) -> None:
    maps_done = {}
    for sc in scenarios:
        bathy = load_map(sc.map_name)
        if sc.map_name not in maps_done:
            plot_map(bathy, out_dir / f"map_{bathy.name}.png", sc.start_en_m, sc.goal_en_m)
            maps_done[sc.map_name] = bathy.name
        results = by_scenario[sc.name]
        first = results[min(results)]
        plot_run(bathy, routes[sc.name], first, out_dir / f"run_{sc.name}.png", f"{sc.name}, seed {min(results)}")
    for map_name, label in maps_done.items():
        groups = {
            sc.name: [by_scenario[sc.name][k] for k in sorted(by_scenario[sc.name])]
            for sc in scenarios
            if sc.map_name == map_name
        }
        seeds = sorted({len(runs) for runs in groups.values()})
        how_many = f"{seeds[0]} seed{'s' if seeds[0] != 1 else ''}" if len(seeds) == 1 else "all seeds"
        plot_errors(groups, out_dir / f"errors_{label}.png",
                    f"Map {label}: position error of the estimate against time, {how_many} per scenario")
    log.info("figures written to %s", out_dir)
