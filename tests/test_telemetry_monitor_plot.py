"""lauv-monitor's --plot snapshot from synthetic telemetry samples (no Zenoh): the map drawn once
with its depth colorbar, the active route, the goal, the tracks, the estimate and its 2-sigma
ellipse, all in the legend."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import matplotlib
import numpy as np
import pytest
from matplotlib.patches import Ellipse

from mission.maps import load_map
from telemetry.keys import MISSION, NAV, PARTICLES, ROUTE, TRUTH, key_expr
from telemetry.monitor import MonitorState, SnapshotPlot, _covariance_ellipse, plot_snapshot
from telemetry.schemas import MissionStateV1, NavEstimateV1, ParticleCloudV1, RouteV1, TruthV1, encoding_of

matplotlib.use("Agg")

ROOT = Path(__file__).resolve().parents[1]


def nav(time_s: float, east: float, north: float, **kw) -> NavEstimateV1:
    base = dict(time_s=time_s, lat_deg=41.15, lon_deg=-8.75, east_m=east, north_m=north, depth_m=20.0,
                heading_deg=77.5, theta_rad=0.22, u_m_s=1.0, v_m_s=0.0, cov_ee_m2=0.25, cov_en_m2=0.0,
                cov_nn_m2=0.04, theta_sigma_rad=0.015, spread_m=1.0, ess=143.0, ess_fraction=0.715,
                n_particles=200, localised=True)
    base.update(kw)
    return NavEstimateV1(**base)


def feed(state: MonitorState, suffix: str, message, system_id: int = 1) -> None:
    payload = message.to_bytes() if isinstance(message, ParticleCloudV1) else message.to_json_bytes()
    state.ingest(key_expr(system_id, suffix), encoding_of(message), payload, 1.0)


def flying_state(system_ids=(1,)) -> MonitorState:
    state = MonitorState()
    for sid in system_ids:
        feed(state, ROUTE, RouteV1(time_s=1.0, route_id=3, planner="localization-aware", length_m=56.0, depth_m=20.0,
                                   goal_east_m=60.0, goal_north_m=25.0,
                                   waypoints_en_m=((15.0, 15.0), (35.0, 24.0), (60.0, 25.0)),
                                   waypoints_latlon_deg=((41.1501, -8.7498), (41.1502, -8.7495), (41.1502, -8.7493))),
             sid)
        feed(state, MISSION, MissionStateV1(time_s=2.0, state="following", mode="GUIDED", armed=True, current_item=-1,
                                            item_count=0, mission_state="none", opaque_id=None, goal_east_m=60.0,
                                            goal_north_m=25.0, goal_depth_m=20.0, distance_to_goal_m=30.0), sid)
        for k in range(10):
            feed(state, TRUTH, TruthV1(time_s=10.0 + k, lat_deg=41.15, lon_deg=-8.75, east_m=20.0 + k, north_m=18.0,
                                       depth_m=20.0, heading_deg=90.0, theta_rad=0.0, u_m_s=1.0, v_m_s=0.0,
                                       r_rad_s=0.0, water_speed_m_s=1.0), sid)
            feed(state, NAV, nav(10.0 + k, 20.2 + k, 18.1), sid)
        rng = np.random.default_rng(sid)
        feed(state, PARTICLES, ParticleCloudV1.from_arrays(time_s=19.0, east_m=29 + rng.normal(0, 0.5, 300),
                                                           north_m=18 + rng.normal(0, 0.5, 300),
                                                           weights=rng.random(300)), sid)
    return state


def legend_texts(ax) -> list[str]:
    legend = ax.get_legend()
    assert legend is not None
    return [t.get_text() for t in legend.get_texts()]


def test_snapshot_has_the_map_the_route_and_the_estimate_with_its_ellipse():
    plot = SnapshotPlot(load_map("toy"))
    plot.update(flying_state())
    ax = plot.ax
    assert len(ax.images) == 1 and ax.images[0] is plot.map_image
    assert plot.map_image.colorbar.ax.get_ylabel() == "seafloor depth (m)"
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("east (m)", "north (m)")
    labels = legend_texts(ax)
    for wanted in ("route #3 (localization-aware planner)", "goal", "true track (simulator)", "estimated track",
                   "estimate now", "estimate 2-sigma ellipse", "particles (size: weight)"):
        assert wanted in labels, labels
    route = next(line for line in ax.lines if line.get_label().startswith("route"))
    np.testing.assert_allclose(np.column_stack(route.get_data()), [[15, 15], [35, 24], [60, 25]])
    ellipse = next(p for p in ax.patches if isinstance(p, Ellipse))
    # cov diag(0.25, 0.04): 2 sigma = 1.0 m east, 0.4 m north; width/height are full axes.
    assert ellipse.center == pytest.approx((29.2, 18.1))
    assert (ellipse.width, ellipse.height) == pytest.approx((2.0, 0.8))
    assert ellipse.angle % 180 == pytest.approx(0.0, abs=1e-6)
    title = ax.get_title()
    assert "map toy" in title and "localization-aware route" in title
    # Framed on what is drawn, inside the map.
    e0, e1, n0, n1 = load_map("toy").extent_m
    x0, x1 = ax.get_xlim()
    assert e0 - 1 <= x0 <= 15.0 and 60.0 <= x1 <= e1 + 1


def test_updates_redraw_the_vehicles_only_and_keep_the_map(tmp_path):
    plot = SnapshotPlot(load_map("toy"))
    image, colorbars = plot.map_image, len(plot.fig.axes)
    state = flying_state()
    plot.update(state)
    n_lines, n_patches = len(plot.ax.lines), len(plot.ax.patches)
    for k in range(3):
        feed(state, NAV, nav(30.0 + k, 40.0 + k, 20.0))
        plot.update(state)
        plot.save(tmp_path / "monitor.png")
    assert list(plot.ax.images) == [image] and len(plot.fig.axes) == colorbars  # one map, one colorbar
    assert (len(plot.ax.lines), len(plot.ax.patches)) == (n_lines, n_patches)  # nothing piles up
    assert len(legend_texts(plot.ax)) == len(set(legend_texts(plot.ax)))
    now = next(line for line in plot.ax.lines if line.get_label() == "estimate now")
    assert tuple(np.ravel(now.get_data())) == (42.0, 20.0)
    assert (tmp_path / "monitor.png").stat().st_size > 0 and not list(tmp_path.glob("*.tmp.png"))


def test_without_a_map_and_with_several_vehicles(tmp_path):
    plot = SnapshotPlot(None)
    plot.update(flying_state((1, 2)))
    assert plot.map_image is None and not plot.ax.images
    labels = legend_texts(plot.ax)
    assert "LAUV 1: goal" in labels and "LAUV 2: route #3 (localization-aware planner)" in labels
    assert "--map" in plot.ax.get_title()
    plot_snapshot(MonitorState(), tmp_path / "empty.png", load_map("toy"))  # nothing yet: the map alone
    assert (tmp_path / "empty.png").is_file()


def test_covariance_ellipse():
    centre, width, height, angle = _covariance_ellipse(1.0, 2.0, 1.0, 0.0, 4.0)
    assert centre == (1.0, 2.0) and (width, height) == pytest.approx((8.0, 4.0))  # major along north
    assert angle % 180 == pytest.approx(90.0)
    assert _covariance_ellipse(0, 0, math.nan, 0, 1) is None


def test_a_bad_map_is_one_clear_error(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "telemetry.monitor", "--once", "--duration", "0", "--plot",
                           str(tmp_path / "m.png"), "--map", str(tmp_path / "missing.npz")],
                          capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert proc.returncode == 2 and "lauv-monitor: error: --map" in proc.stderr and "Traceback" not in proc.stderr


def test_snapshot_draws_the_fences():
    from telemetry.keys import FENCE
    from telemetry.schemas import FenceV1

    state = flying_state()
    feed(state, FENCE, FenceV1(time_s=0.0, enabled=True,
                               inclusion_polygons_en_m=(((5.0, 5.0), (75.0, 5.0), (75.0, 50.0), (5.0, 50.0)),),
                               exclusion_polygons_en_m=(), inclusion_circles_en_m=(),
                               exclusion_circles_en_m=((40.0, 20.0, 6.0),), radius_circle=-1, max_depth_m=25.0,
                               margin_m=2.0))
    plot = SnapshotPlot(load_map("toy"))
    plot.update(state)
    labels = legend_texts(plot.ax)
    assert "inclusion fence" in labels and "exclusion zone" in labels
