"""Figures for a reproduction or SITL run, in the spirit of the paper's Figs. 2-7 (PNG, Agg backend)."""

from __future__ import annotations

import logging
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mission.bathymetry import BathymetryMap  # noqa: E402
from mission.maps import load_map  # noqa: E402

log = logging.getLogger(__name__)

_SNAP_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red")


def _extent_km(bathy: BathymetryMap, scale: float):
    e0, e1, n0, n1 = bathy.extent_m
    half = bathy.cell_m / 2
    return [(e0 - half) / scale, (e1 + half) / scale, (n0 - half) / scale, (n1 + half) / scale]


def _scale(bathy: BathymetryMap) -> tuple[float, str]:
    return (1000.0, "km") if bathy.cell_m >= 100 else (1.0, "m")


def plot_map(bathy: BathymetryMap, path: Path, start=None, goal=None) -> None:
    """Depth and terrain variation M_I side by side (paper Figs. 2 and 5)."""
    s, unit = _scale(bathy)
    ext = _extent_km(bathy, s)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), constrained_layout=True)
    im = axes[0].imshow(bathy.depth_m, origin="lower", extent=ext, cmap="viridis_r")
    fig.colorbar(im, ax=axes[0], label="depth [m]")
    axes[0].set_title(f"{bathy.name}: depth")
    im = axes[1].imshow(bathy.terrain_variation, origin="lower", extent=ext, cmap="magma", vmin=0, vmax=1)
    fig.colorbar(im, ax=axes[1], label="M_I (eq. 4)")
    axes[1].set_title("terrain variation M_I")
    for ax in axes:
        if start is not None:
            ax.plot(start[0] / s, start[1] / s, "wo", mec="k", label="start")
        if goal is not None:
            ax.plot(goal[0] / s, goal[1] / s, "w*", mec="k", ms=14, label="goal")
        ax.set_xlabel(f"east [{unit}]")
        ax.set_ylabel(f"north [{unit}]")
    if start is not None:
        axes[0].legend(loc="upper right")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_run(bathy: BathymetryMap, route, result, path: Path, title: str) -> None:
    """Planned route, true vs estimated trajectory and particle snapshots (paper Figs. 3, 4, 6, 7)."""
    s, unit = _scale(bathy)
    fig, ax = plt.subplots(figsize=(10, 6), constrained_layout=True)
    ax.imshow(bathy.depth_m, origin="lower", extent=_extent_km(bathy, s), cmap="Greys", alpha=0.6)
    for (t, p), c in zip(result.snapshots, _SNAP_COLOURS):
        ax.scatter(p[:, 0] / s, p[:, 1] / s, s=3, color=c, alpha=0.5, label=f"particles t={t:.0f} s")
    wp = route.waypoints_en_m
    ax.plot(wp[:, 0] / s, wp[:, 1] / s, "k--", lw=1, label=f"planned route ({route.planner})")
    ax.plot(result.truth_en_m[:, 0] / s, result.truth_en_m[:, 1] / s, "b-", lw=1.5, label="true trajectory")
    ax.plot(result.estimate_en_m[:, 0] / s, result.estimate_en_m[:, 1] / s, "r-", lw=1.2, label="estimate")
    ax.plot(wp[0, 0] / s, wp[0, 1] / s, "ko")
    ax.plot(wp[-1, 0] / s, wp[-1, 1] / s, "k*", ms=14)
    # Zoom on the route and the truth (the estimate may wander far off when lost).
    pts = np.vstack([wp, result.truth_en_m]) / s
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.15 * max(float(np.max(hi - lo)), 10.0 * bathy.cell_m / s)
    ext = _extent_km(bathy, s)
    ax.set_xlim(max(ext[0], lo[0] - pad), min(ext[1], hi[0] + pad))
    ax.set_ylim(max(ext[2], lo[1] - pad), min(ext[3], hi[1] + pad))
    ax.set_title(f"{title}  (rmse {result.rmse_m:.2f} m, final error {result.final_error_m:.2f} m)")
    ax.set_xlabel(f"east [{unit}]")
    ax.set_ylabel(f"north [{unit}]")
    ax.legend(loc="best", fontsize=8, markerscale=3)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_errors(groups: dict[str, list], path: Path, title: str) -> None:
    """Position error of the estimate against time, every seed, one colour per planner."""
    fig, ax = plt.subplots(figsize=(9, 4.5), constrained_layout=True)
    for (label, results), c in zip(groups.items(), ("tab:red", "tab:blue", "tab:green", "tab:purple")):
        for i, r in enumerate(results):
            err = np.hypot(*(r.estimate_en_m - r.truth_en_m).T)
            ax.plot(r.time_s, err, color=c, alpha=0.35, lw=0.8, label=label if i == 0 else None)
            if r.crlb_sigma_m is not None:
                # The physical limit along this run's true track (posterior CRLB, 1 sigma).
                ax.plot(r.time_s, r.crlb_sigma_m, color=c, lw=1.2, ls="--", alpha=0.8,
                        label=f"{label}: CRLB" if i == 0 else None)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("position error [m]")
    ax.set_title(title)
    ax.legend()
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
        plot_errors(groups, out_dir / f"errors_{label}.png", f"{label}: estimate error, all seeds")
    log.info("figures written to %s", out_dir)
