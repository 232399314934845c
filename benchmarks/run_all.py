"""Every benchmark in one run, ours and the peers side by side on the same inputs.

    .venv/bin/pip install -e ".[bench]"          # numba + the peers (see benchmarks/README.md)
    .venv/bin/python benchmarks/run_all.py        # about 5 minutes; writes benchmarks/results.json
    .venv/bin/python benchmarks/run_all.py --quick --skip-sitl --skip-campaign
    LAUV_HARBOUR_MAP=../shared/maps/apdl-large.npz .venv/bin/python benchmarks/run_all.py --only campaign

Peers run in the same process as ours, interleaved repetition by repetition, so that ratios
mean something on a noisy machine. Each figure is the median of the repetitions with its
min-max spread. Missing peers are reported as "not available".
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import statistics
import subprocess
import sys
import textwrap
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.terrain import fractal_map  # noqa: E402
from mission.bathymetry import BathymetryMap  # noqa: E402
from mission.vehicle_interface import SensorSample  # noqa: E402

DT_S = 0.1
SPEED_M_S = 1.5
VEHICLE_DEPTH_M = 20.0
SONAR_SIGMA_M = 0.5
rows_out: list[dict] = []


def _v(name: str) -> str:
    try:
        return version(name)
    except PackageNotFoundError:
        return "not installed"


def summary(times_s: list[float]) -> dict:
    return {"median_s": statistics.median(times_s), "min_s": min(times_s), "max_s": max(times_s), "n": len(times_s)}


def fmt_ms(s: dict | None) -> str:
    if s is None:
        return "not available"
    return f"{s['median_s'] * 1e3:9.2f} ms  [{s['min_s'] * 1e3:.2f}-{s['max_s'] * 1e3:.2f}]"


def record(group: str, case: str, impl: str, stats: dict | None, **extra) -> None:
    rows_out.append({"group": group, "case": case, "impl": impl, "stats": stats, **extra})


# --- particle filter ---------------------------------------------------------------------------
def pf_scenario(bathymetry: BathymetryMap, n_steps: int, seed: int = 0):
    """A true track at 1.5 m/s with gentle turns, its IMU-like readings and sonar ranges."""
    rng = np.random.default_rng(seed)
    e, n, th = 1000.0, 1000.0, 0.3
    gyro, sonar, truth = [], [], []
    for k in range(n_steps):
        r = 0.05 * math.cos(2 * math.pi * k * DT_S / 40)
        e += DT_S * SPEED_M_S * math.cos(th)
        n += DT_S * SPEED_M_S * math.sin(th)
        th += DT_S * r
        gyro.append(r + rng.normal(0, 0.01))
        sonar.append(float(bathymetry.depth_at(e, n)) - VEHICLE_DEPTH_M + rng.normal(0, 0.2))
        truth.append((e, n, th))
    return np.array(gyro), np.array(sonar), np.array(truth)


def bilinear_clipped(depth: np.ndarray, e: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Plain numpy bilinear lookup (1 m cells from the origin), clipped to the map."""
    rows, cols = depth.shape
    fx = np.clip(e, 0, cols - 1.000001)
    fy = np.clip(n, 0, rows - 1.000001)
    ix = fx.astype(np.int64)
    iy = fy.astype(np.int64)
    tx = fx - ix
    ty = fy - iy
    d = depth
    return ((1 - tx) * (1 - ty) * d[iy, ix] + tx * (1 - ty) * d[iy, ix + 1]
            + (1 - tx) * ty * d[iy + 1, ix] + tx * ty * d[iy + 1, ix + 1])


class PlainNumpyBootstrap:
    """The peers' model written straightforwardly: state (x, y, heading), float64."""

    def __init__(self, m: int, depth: np.ndarray, gyro, sonar, resample: bool, seed: int = 0):
        self.rng = np.random.default_rng(seed)
        self.x = np.array([1000.0, 1000.0, 0.3])[:, None] + np.array([1.0, 1.0, 0.02])[:, None] * self.rng.standard_normal((3, m))
        self.lw = np.zeros(m)
        self.depth, self.gyro, self.sonar, self.resample, self.t = depth, gyro, sonar, resample, 0

    def step(self) -> None:
        m = self.lw.size
        if self.resample:
            w = np.exp(self.lw - self.lw.max())
            c = np.cumsum(w)
            idx = np.searchsorted(c / c[-1], (self.rng.random() + np.arange(m)) / m)
            self.x = self.x[:, np.minimum(idx, m - 1)]
            self.lw[:] = 0.0
        th = self.x[2].copy()
        self.x[0] += DT_S * SPEED_M_S * np.cos(th) + 0.05 * self.rng.standard_normal(m)
        self.x[1] += DT_S * SPEED_M_S * np.sin(th) + 0.05 * self.rng.standard_normal(m)
        self.x[2] += DT_S * self.gyro[self.t] + 0.01 * self.rng.standard_normal(m)
        pred = bilinear_clipped(self.depth, self.x[0], self.x[1]) - VEHICLE_DEPTH_M
        self.lw += -0.5 * ((pred - self.sonar[self.t]) / SONAR_SIGMA_M) ** 2
        self.t += 1


def particles_filter(m: int, depth: np.ndarray, gyro, sonar, resample: bool):
    """The same bootstrap model in Chopin's `particles` (SMC iterator: one next() = one step)."""
    import particles
    from particles import distributions as dists
    from particles import state_space_models as ssm

    class TerrainBootstrap(ssm.StateSpaceModel):
        def PX0(self):
            return dists.IndepProd(dists.Normal(loc=1000.0, scale=1.0), dists.Normal(loc=1000.0, scale=1.0),
                                   dists.Normal(loc=0.3, scale=0.02))

        def PX(self, t, xp):
            th = xp[:, 2]
            return dists.IndepProd(
                dists.Normal(loc=xp[:, 0] + DT_S * SPEED_M_S * np.cos(th), scale=0.05),
                dists.Normal(loc=xp[:, 1] + DT_S * SPEED_M_S * np.sin(th), scale=0.05),
                dists.Normal(loc=th + DT_S * gyro[t], scale=0.01),
            )

        def PY(self, t, xp, x):
            return dists.Normal(loc=bilinear_clipped(depth, x[:, 0], x[:, 1]) - VEHICLE_DEPTH_M, scale=SONAR_SIGMA_M)

    fk = ssm.Bootstrap(ssm=TerrainBootstrap(), data=list(sonar))
    alg = particles.SMC(fk=fk, N=m, resampling="systematic", ESSrmin=1.0 if resample else 0.0,
                        collect=None, store_history=False, verbose=False)
    next(alg)  # t = 0: initial draw
    return alg


def bench_pf(args) -> None:
    from autopilot.localizer import ParticleFilter, ParticleFilterParams

    bathymetry = fractal_map(2000, seed=1)
    depth = np.nan_to_num(bathymetry.depth_m)
    sizes = [1_000, 10_000, 100_000, 1_000_000]
    try:
        import particles  # noqa: F401

        have_particles = True
    except Exception:  # noqa: BLE001 - any import problem means "not available"
        have_particles = False
    for m in sizes:
        steps = 8 if m >= 1_000_000 else (20 if m >= 100_000 else 60)
        if args.quick:
            steps = max(4, steps // 3)
        gyro, sonar, truth = pf_scenario(bathymetry, steps + 2)
        for resample in (True, False):
            mode = "resample every step" if resample else "predict + weight"
            impls = {}

            def ours(backend, dtype):
                p = ParticleFilterParams(n_particles=m, backend=backend, dtype=dtype, init_sigma_east_m=1.0,
                                         init_sigma_north_m=1.0, resample_period=1 if resample else None,
                                         ess_threshold_fraction=None)
                pf = ParticleFilter(p, bathymetry, initial_east_m=1000.0, initial_north_m=1000.0,
                                    initial_theta_rad=0.3, initial_u_m_s=SPEED_M_S, rng=np.random.default_rng(0))
                state = {"t": 0}

                def step():
                    t = state["t"]
                    pf.step(SensorSample(time_s=(t + 1) * DT_S, accel_u_m_s2=0.0, accel_v_m_s2=0.0, gyro_r_rad_s=gyro[t],
                                         depth_m=VEHICLE_DEPTH_M, sonar_range_m=sonar[t]), DT_S)
                    state["t"] = t + 1

                return step

            impls["ours fast (float32, 5 states)"] = ours("fast", "float32")
            if m <= 1_000_000 and not (args.quick and m >= 1_000_000):
                impls["ours numpy reference (float64, 5 states)"] = ours("numpy", "float64")
            plain = PlainNumpyBootstrap(m, depth, gyro, sonar, resample)
            impls["plain numpy (x, y, heading)"] = plain.step
            if have_particles:
                alg = particles_filter(m, depth, gyro, sonar, resample)
                impls["particles (x, y, heading)"] = lambda alg=alg: next(alg)
            times = {k: [] for k in impls}
            for name, fn in impls.items():
                fn()  # warm-up (compilation, first touch)
            for _ in range(steps):
                for name, fn in impls.items():
                    t0 = time.perf_counter()
                    fn()
                    times[name].append(time.perf_counter() - t0)
            for name in impls:
                record("pf", f"M={m:,} {mode}", name, summary(times[name]))
            if not have_particles:
                record("pf", f"M={m:,} {mode}", "particles (x, y, heading)", None)
        print(f"  pf M={m:,} done", flush=True)


# --- planner -----------------------------------------------------------------------------------
def bench_planner(args) -> None:
    from autopilot.planner import PlannerParams, plan_route, reference_value_iteration  # noqa: F401

    try:
        from skimage.graph import MCP_Geometric
    except Exception:  # noqa: BLE001
        MCP_Geometric = None
    for n in ([250, 1000] if args.quick else [250, 1000, 2000]):
        bathymetry = fractal_map(n, seed=2)
        _ = bathymetry.terrain_variation  # a cached map property, not part of planning
        trav = bathymetry.traversable(VEHICLE_DEPTH_M + 2.0)
        free = np.argwhere(trav)
        # Long route: near the south-west corner to near the north-east corner.
        start_rc = free[np.argmin(free.sum(axis=1))]
        goal_rc = free[np.argmax(free.sum(axis=1))]
        # Discounted scenario: the same goal, a start 80 cells away (a discounted goal farther
        # than ~110 cells is invisible: the optimal policy circles, see autopilot/planner.py).
        near = free[np.argmin(np.abs(np.hypot(*(free - goal_rc).T) - 80.0))]
        reps = 3 if n >= 2000 else 5
        if args.quick:
            reps = 2
        en = lambda rc: (float(rc[1]), float(rc[0]))  # noqa: E731 - 1 m cells from the origin

        def ours(start, gamma, solver="auto"):
            return lambda: plan_route(bathymetry, en(start), en(goal_rc), vehicle_depth_m=VEHICLE_DEPTH_M,
                                      params=PlannerParams(gamma=gamma, solver=solver))

        def mcp(start):
            def run():
                from autopilot.planner import payoff_grid

                payoff = payoff_grid(bathymetry.terrain_variation, tuple(goal_rc), PlannerParams())
                costs = np.where(trav, 1.0 - payoff, np.inf)  # per-cell cost, > 0
                costs[tuple(goal_rc)] = 1.0
                graph = MCP_Geometric(costs, fully_connected=True)
                graph.find_costs([tuple(goal_rc)])
                return graph.traceback(tuple(start))

            return run

        cases = {
            f"{n}x{n} discounted gamma=0.99, start 80 cells from goal": {
                "ours exact sweep solver (gamma=0.99)": ours(near, 0.99),
                "scipy dijkstra (gamma=1 shortest-route problem)": ours(near, 1.0, "dijkstra"),
            },
            f"{n}x{n} long route corner to corner": {
                "ours exact sweep solver (gamma=0.99, full grid solved)": None,
                "ours default (gamma=1, solver auto)": ours(start_rc, 1.0),
                "scipy dijkstra (gamma=1 shortest-route problem)": ours(start_rc, 1.0, "dijkstra"),
            },
        }
        if MCP_Geometric is not None:
            cases[f"{n}x{n} discounted gamma=0.99, start 80 cells from goal"]["scikit-image MCP_Geometric"] = mcp(near)
            cases[f"{n}x{n} long route corner to corner"]["scikit-image MCP_Geometric"] = mcp(start_rc)
        del cases[f"{n}x{n} long route corner to corner"]["ours exact sweep solver (gamma=0.99, full grid solved)"]
        if n <= 250:
            cases[f"{n}x{n} discounted gamma=0.99, start 80 cells from goal"][
                "paper's synchronous value iteration (gamma=0.99)"] = ours(near, 0.99, "value_iteration")
        for case, impls in cases.items():
            times = {k: [] for k in impls}
            for fn in impls.values():
                fn()  # warm-up: compilation, caches
            for _ in range(reps):
                for name, fn in impls.items():
                    t0 = time.perf_counter()
                    fn()
                    times[name].append(time.perf_counter() - t0)
            for name in impls:
                record("planner", case, name, summary(times[name]))
            if MCP_Geometric is None:
                record("planner", case, "scikit-image MCP_Geometric", None)
        print(f"  planner {n}x{n} done", flush=True)
    # Same grid, the solver alone (graph build included for scipy) and the value agreement.
    from autopilot.planner import payoff_grid, shortest_path_values, sweep_values

    for n in ([1000] if args.quick else [1000, 2000]):
        bathymetry = fractal_map(n, seed=2)
        trav = bathymetry.traversable(VEHICLE_DEPTH_M + 2.0)
        goal = tuple(np.argwhere(trav)[-1])
        payoff = payoff_grid(bathymetry.terrain_variation, goal, PlannerParams())
        t = {"sweep": [], "dijkstra": []}
        for _ in range(3 if not args.quick else 1):
            t0 = time.perf_counter()
            v1 = sweep_values(payoff, trav, goal, PlannerParams(solver="sweep"))
            t["sweep"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            v2 = shortest_path_values(payoff, trav, goal, PlannerParams())
            t["dijkstra"].append(time.perf_counter() - t0)
        finite = np.isfinite(v2)
        diff = float(np.abs(v1[finite] - v2[finite]).max())
        record("planner", f"{n}x{n} solver only, gamma=1", "ours sweep solver", summary(t["sweep"]), max_abs_diff=diff)
        record("planner", f"{n}x{n} solver only, gamma=1", "scipy dijkstra (+graph build)", summary(t["dijkstra"]))


# --- numba start-up cost, memory, SITL -------------------------------------------------------------
STARTUP_SNIPPET = textwrap.dedent("""
    import time, numpy as np, sys
    t0 = time.perf_counter()
    sys.path.insert(0, {root!r})
    from autopilot.localizer import ParticleFilter, ParticleFilterParams
    from autopilot.planner import PlannerParams, sweep_values
    from mission.bathymetry import BathymetryMap
    from mission.geodesy import Georeference
    from mission.vehicle_interface import SensorSample
    t_import = time.perf_counter() - t0
    m = BathymetryMap(depth_m=np.full((50, 50), 40.0), cell_m=1.0, georef=Georeference.local_tangent(41.0, -8.0))
    t1 = time.perf_counter()
    for bias in (False, True):
        for dtype in ("float32", "float64"):
            pf = ParticleFilter(ParticleFilterParams(n_particles=100, backend="fast", dtype=dtype, estimate_imu_bias=bias,
                                resample_period=1), m, initial_east_m=25.0, initial_north_m=25.0, initial_theta_rad=0.0,
                                rng=np.random.default_rng(0))
            pf.step(SensorSample(time_s=0.1, accel_u_m_s2=0.0, accel_v_m_s2=0.0, gyro_r_rad_s=0.0, depth_m=20.0,
                                 sonar_range_m=20.0), 0.1)
            pf.estimate()
    t_pf = time.perf_counter() - t1
    t2 = time.perf_counter()
    trav = np.ones((20, 20), bool)
    sweep_values(np.full((20, 20), -1.0), trav, (0, 0), PlannerParams(gamma=0.99, solver="sweep"))
    t_plan = time.perf_counter() - t2
    print(f"{{t_import:.3f}} {{t_pf:.3f}} {{t_plan:.3f}}")
""")


def bench_startup() -> None:
    import tempfile

    code = STARTUP_SNIPPET.format(root=str(ROOT))
    with tempfile.TemporaryDirectory(prefix="lauv-numba-cache-") as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        for label in ("cold compile (empty cache)", "cached load (second process)"):
            out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
            if out.returncode != 0:
                record("startup", label, "numba kernels", None, error=out.stderr[-500:])
                continue
            t_import, t_pf, t_plan = (float(v) for v in out.stdout.split()[-3:])
            record("startup", label, "import autopilot + numba", summary([t_import]))
            record("startup", label, "particle-filter kernels (4 variants)", summary([t_pf]))
            record("startup", label, "planner kernels", summary([t_plan]))


MEMORY_SNIPPET = textwrap.dedent("""
    import sys, tracemalloc, numpy as np
    sys.path.insert(0, {root!r})
    from autopilot.localizer import ParticleFilter, ParticleFilterParams
    from benchmarks.terrain import fractal_map
    from mission.vehicle_interface import SensorSample
    m = fractal_map(2000, seed=1)
    backend, dtype, bias = sys.argv[1], sys.argv[2], sys.argv[3] == "1"
    warm = ParticleFilter(ParticleFilterParams(n_particles=10, backend=backend, dtype=dtype, estimate_imu_bias=bias),
                          m, initial_east_m=1000.0, initial_north_m=1000.0, initial_theta_rad=0.0, rng=np.random.default_rng(0))
    tracemalloc.start()
    pf = ParticleFilter(ParticleFilterParams(n_particles=1_000_000, backend=backend, dtype=dtype, estimate_imu_bias=bias,
                        resample_period=2), m, initial_east_m=1000.0, initial_north_m=1000.0, initial_theta_rad=0.0,
                        rng=np.random.default_rng(0))
    for k in range(4):
        pf.step(SensorSample(time_s=0.1, accel_u_m_s2=0.0, accel_v_m_s2=0.0, gyro_r_rad_s=0.0, depth_m=20.0,
                             sonar_range_m=30.0), 0.1)
        pf.estimate()
    peak = tracemalloc.get_traced_memory()[1]
    print(pf.particles.nbytes + pf.log_weights.nbytes, peak)
""")


def bench_memory() -> None:
    code = MEMORY_SNIPPET.format(root=str(ROOT))
    for backend, dtype, bias in (("fast", "float32", "0"), ("fast", "float32", "1"), ("fast", "float64", "0"),
                                 ("numpy", "float64", "0")):
        label = f"{backend} {dtype}{' + bias states' if bias == '1' else ''}"
        out = subprocess.run([sys.executable, "-c", code, backend, dtype, bias], capture_output=True, text=True, timeout=600)
        if out.returncode != 0:
            record("memory", "M=1,000,000", label, None, error=out.stderr[-500:])
            continue
        state, peak = (int(v) for v in out.stdout.split()[-2:])
        record("memory", "M=1,000,000", label, None, state_mb=state / 1e6, peak_mb=peak / 1e6)


def bench_sitl(args) -> None:
    script = ROOT / "benchmarks" / "sitl_speed.py"
    for m in (200, 10_000):
        if not script.exists():
            record("sitl", f"lockstep real-time factor M={m:,}", "benchmarks/sitl_speed.py", None, note="not available")
            continue
        cmd = [sys.executable, str(script), "--dt", "0.1", "--particles", str(m)]
        try:
            out = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=ROOT)
            text = (out.stdout + out.stderr).strip()
            factor = re.findall(r"([\d.]+)x real time", out.stdout)
            record("sitl", f"lockstep real-time factor M={m:,} (dt 0.1 s)", "benchmarks/sitl_speed.py", None,
                   factor=float(factor[-1]) if factor else None, output=text[-600:])
        except subprocess.TimeoutExpired:
            record("sitl", f"lockstep real-time factor M={m:,}", "benchmarks/sitl_speed.py", None, note="timed out")
    script = ROOT / "benchmarks" / "mission_upload.py"
    if not script.exists():
        record("sitl", "500-item mission upload", "benchmarks/mission_upload.py", None, note="not available")
        return
    try:
        out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=900, cwd=ROOT)
        record("sitl", "500-item mission upload", "benchmarks/mission_upload.py", None, output=(out.stdout + out.stderr).strip()[-600:])
    except subprocess.TimeoutExpired:
        record("sitl", "500-item mission upload", "benchmarks/mission_upload.py", None, note="timed out")


def bench_campaign(args) -> None:
    """Harbour missions per hour through lauv-campaign (benchmarks/campaign_throughput.py); the
    map from $LAUV_HARBOUR_MAP, else lauv-reproduce's default; skipped without it."""
    script = ROOT / "benchmarks" / "campaign_throughput.py"
    case = "harbour missions per hour (lauv-campaign, in-process, all CPUs)"
    cmd = [sys.executable, str(script), "--runs", "4" if args.quick else "8"]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=7200, cwd=ROOT)
    except subprocess.TimeoutExpired:
        record("campaign", case, "benchmarks/campaign_throughput.py", None, note="timed out")
        return
    text = (out.stdout + out.stderr).strip()
    rate = re.findall(r": (\d+) missions/hour", out.stdout)
    note = next((line for line in out.stdout.splitlines() if "skipped" in line), None)
    record("campaign", case, "benchmarks/campaign_throughput.py", None,
           **({"note": note} if note else {"per_hour": float(rate[-1]) if rate else None,
                                           "output": out.stdout.strip()[-600:] or text[-600:]}))


# --- report ------------------------------------------------------------------------------------
def print_table(meta: dict) -> None:
    print()
    print(f"machine: {meta['cpus']} CPUs ({meta['cpu']}), Python {meta['python']}, " + ", ".join(
        f"{k} {v}" for k, v in meta["versions"].items()))
    group = case = None
    for row in rows_out:
        if row["group"] != group:
            group = row["group"]
            print(f"\n=== {group} ===")
            case = None
        if row["case"] != case:
            case = row["case"]
            print(f"  {case}")
        extra = ""
        if "state_mb" in row:
            extra = f"particle state {row['state_mb']:.1f} MB, peak traced {row['peak_mb']:.1f} MB"
        elif row.get("per_hour") is not None:
            extra = f"{row['per_hour']:.0f} missions/hour"
        elif "factor" in row or "output" in row or "note" in row:
            extra = (f"{row['factor']:.1f}x real time" if row.get("factor") else
                     row.get("note") or row.get("output", "").replace("\n", " | ")[-300:])
        elif "max_abs_diff" in row:
            extra = f"{fmt_ms(row['stats'])}  (max |V - V_dijkstra| = {row['max_abs_diff']:.1e})"
        else:
            extra = fmt_ms(row["stats"])
        if row["group"] in ("pf", "planner") and row["stats"] is not None and "max_abs_diff" not in row:
            ours = next((r for r in rows_out if r["case"] == case and r["impl"].startswith("ours") and r["stats"]), None)
            if ours is not None and ours is not row:
                extra += f"   {row['stats']['median_s'] / ours['stats']['median_s']:.1f}x ours"
        print(f"    {row['impl']:<58} {extra}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer sizes and repetitions (a smoke run)")
    ap.add_argument("--skip-sitl", action="store_true", help="skip the SITL and mission-upload benchmarks")
    ap.add_argument("--skip-campaign", action="store_true", help="skip the campaign throughput benchmark (minutes)")
    ap.add_argument("--only", choices=["pf", "planner", "startup", "memory", "sitl", "campaign"], action="append")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results.json")
    args = ap.parse_args()
    meta = {
        "cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "cpu": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "versions": {name: _v(name) for name in ("numpy", "scipy", "numba", "llvmlite", "particles", "scikit-image")},
        "date": time.strftime("%Y-%m-%d %H:%M"),
    }
    try:
        meta["cpu"] = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    wanted = args.only or ["startup", "pf", "planner", "memory", "sitl", "campaign"]
    t0 = time.perf_counter()
    if "startup" in wanted:
        print("numba start-up cost ...", flush=True)
        bench_startup()
    if "pf" in wanted:
        print("particle filter ...", flush=True)
        bench_pf(args)
    if "planner" in wanted:
        print("planner ...", flush=True)
        bench_planner(args)
    if "memory" in wanted:
        print("memory ...", flush=True)
        bench_memory()
    if "sitl" in wanted and not args.skip_sitl:
        print("SITL ...", flush=True)
        bench_sitl(args)
    if "campaign" in wanted and not args.skip_campaign:
        print("campaign throughput ...", flush=True)
        bench_campaign(args)
    meta["wall_s"] = time.perf_counter() - t0
    print_table(meta)
    args.out.write_text(json.dumps({"meta": meta, "results": rows_out}, indent=1))
    print(f"\nwrote {args.out.relative_to(ROOT) if args.out.is_relative_to(ROOT) else args.out} ({meta['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
