"""lauv-campaign: spec expansion, run hashes, the store's torn-line tolerance, Wilson intervals, and
a small campaign (2 maps x 2 planners x 3 seeds) on a 2-worker LocalCluster that loses a worker
mid-way and still stores every run exactly once; a second invocation does nothing."""

from __future__ import annotations

import json
import os
import shutil
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from campaign import __main__ as campaign_cli
from campaign.runner import SchedulerAddressError, check_scheduler, local_cluster, run_campaign
from campaign.spec import SpecError, builtin_spec, expand, load_spec
from campaign.stats import aggregate, wilson_interval
from campaign.store import RunStore, read_records
from mission.bathymetry import BathymetryMap
from mission.geodesy import Georeference
from mission.map_io import save_npz

# Runs of ~1 s: a 16 m route, 100 particles, 10 Hz, 2 s of rest calibration.
SPEC = """
[campaign]
name = "small"

[axes]
maps = ["toy", "ripples.npz"]
routes = [{ name = "short", start_en_m = [15.0, 15.0], goal_en_m = [30.0, 20.0] }]
planners = ["shortest", "localization-aware"]
particles = [100]
seeds = [0, 1, 2]

[fixed]
calibration_s = 2
dt_s = 0.1
"""


def _ripples(path: Path, depth_m: float = 30.0) -> Path:
    """A synthetic 1 m grid over the toy's extent (a file: the survey flight profile)."""
    east, north = np.arange(0.0, 80.0), np.arange(0.0, 40.0)
    depth = depth_m + 3.0 * np.sin(east[None, :] / 6.0) * np.cos(north[:, None] / 5.0)
    bmap = BathymetryMap(depth_m=depth, cell_m=1.0, georef=Georeference.local_tangent(41.18, -8.70),
                         east0_m=0.0, north0_m=0.0, name="ripples")
    return save_npz(bmap, path)


@pytest.fixture
def spec_file(tmp_path) -> Path:
    _ripples(tmp_path / "ripples.npz")
    path = tmp_path / "small.toml"
    path.write_text(SPEC)
    return path


def _data(**axes) -> dict:
    import tomllib

    data = tomllib.loads(SPEC)
    data["axes"].update(axes)
    return data


# --- expansion and hashes ---------------------------------------------------------------------------
def test_spec_expands_to_the_cartesian_product(spec_file):
    spec = load_spec(spec_file)
    assert len(spec.runs) == 12 and len({r.run_id for r in spec.runs}) == 12
    assert {r.label_dict["map"] for r in spec.runs} == {"toy", "ripples"}
    assert {(r.label_dict["planner"], r.seed) for r in spec.runs} == {
        (p, s) for p in ("shortest", "localization-aware") for s in (0, 1, 2)}
    assert set(spec.varied) == {"map", "planner", "world_error_m"}  # the survey profile's 0.3 m world on ripples
    run = spec.runs[0]
    assert run.scenario.calibration_s == 2.0 and run.scenario.filter.n_particles == 100 and run.scenario.dt_s == 0.1
    # The file map by content, never by path.
    ripples = next(r for r in spec.runs if r.label_dict["map"] == "ripples")
    assert set(ripples.settings["map"]) == {"sha256"} and str(spec_file.parent) not in json.dumps(ripples.settings)


def test_same_settings_same_hash_and_any_axis_changes_it(spec_file, tmp_path):
    base = {r.run_id for r in expand(_data(), base_dir=tmp_path).runs}
    assert base == {r.run_id for r in load_spec(spec_file).runs}
    # The same file elsewhere, and 2.0 written as 2: the same runs.
    moved = tmp_path / "moved"
    moved.mkdir()
    shutil.copy(tmp_path / "ripples.npz", moved / "elsewhere.npz")
    same = _data(maps=["toy", "moved/elsewhere.npz"])
    same["fixed"]["calibration_s"] = 2.0
    assert {r.run_id for r in expand(same, base_dir=tmp_path).runs} == base
    _ripples(tmp_path / "deeper.npz", depth_m=31.0)
    changes = {
        "maps": dict(maps=["deeper.npz"]),
        "routes": dict(routes=[{"name": "short", "start_en_m": [15.0, 15.0], "goal_en_m": [31.0, 20.0]}]),
        "planners": dict(planners=["dead-reckoning"]),
        "particles": dict(particles=[101]),
        "world_error_m": dict(world_error_m=[0.1]),
        "seeds": dict(seeds=[3]),
    }
    for axis, change in changes.items():
        ids = {r.run_id for r in expand(_data(**change), base_dir=tmp_path).runs}
        assert ids and not ids & base, f"changing {axis} kept a hash"
    fixed = _data()
    fixed["fixed"]["planner_params.hazard_margin_m"] = 3.0
    assert not {r.run_id for r in expand(fixed, base_dir=tmp_path).runs} & base
    # A label alone is not a setting: renaming the route keeps the runs.
    renamed = _data(routes=[{"name": "other", "start_en_m": [15.0, 15.0], "goal_en_m": [30.0, 20.0]}])
    assert {r.run_id for r in expand(renamed, base_dir=tmp_path).runs} == base


@pytest.mark.parametrize("change, message", [
    ({"axes": {"colours": ["red"]}}, "unknown axis"),
    ({"axes": {"routes": ["atlantis"]}}, "no scenario 'atlantis'"),
    ({"axes": {"planners": ["fastest"]}}, "axes.planners"),
    ({"axes": {"seeds": {"count": 0}}}, "axes.seeds"),
    ({"fixed": {"warp_factor": 9}}, "has no setting 'warp_factor'"),
    ({"fixed": {"filter.n_particles": 5}}, "also an axis"),
    ({"campaign": {"mode": "hil"}}, "mode"),
])
def test_bad_specs_say_what_is_wrong(change, message, tmp_path):
    _ripples(tmp_path / "ripples.npz")
    data = _data()
    for section, values in change.items():
        data.setdefault(section, {}).update(values)
    with pytest.raises(SpecError, match=message):
        expand(data, base_dir=tmp_path)


def test_paper_spec_is_lauv_reproduces_runs(tmp_path):
    """The built-in spec and lauv-reproduce's scenarios are the same runs (one code path)."""
    from campaign.spec import scenario_runs
    from experiments import reproduce

    spec = load_spec(builtin_spec("paper"), harbour_map=tmp_path / "absent.npz")
    assert {r.label_dict["route"] for r in spec.runs} == {"toy-shortest", "toy-localization-aware",
                                                           "salish-sea-shortest", "salish-sea-localization-aware"}
    assert len(spec.skipped) == 6 and len(spec.runs) == 4 * 20
    scenarios = reproduce.default_scenarios(tmp_path / "absent.npz")
    assert {r.run_id for r in spec.runs} == {r.run_id for s in scenarios for r in scenario_runs(s, range(20))}


def test_the_scheduler_stays_on_loopback_unless_allowed():
    assert check_scheduler("tcp://127.0.0.1:8786", allow_remote=False) == "tcp://127.0.0.1:8786"
    assert check_scheduler("localhost:8786", allow_remote=False) == "tcp://localhost:8786"
    with pytest.raises(SchedulerAddressError, match="--allow-remote"):
        check_scheduler("tcp://10.0.0.5:8786", allow_remote=False)
    assert check_scheduler("tcp://scheduler:8786", allow_remote=True) == "tcp://scheduler:8786"
    with pytest.raises(SystemExit) as exc:
        campaign_cli.main(["paper", "--scheduler", "tcp://192.0.2.1:8786", "--dry-run"])
    assert exc.value.code == 2


# --- the store and the statistics ------------------------------------------------------------------
def test_store_skips_a_torn_last_line_and_appends_after_it(tmp_path):
    path = tmp_path / "runs.jsonl"
    path.write_text(json.dumps({"run_id": "a", "x": 1}) + "\n" + json.dumps({"run_id": "b", "x": 2}) + "\n"
                    + '{"run_id": "c", "x"')
    assert [r["run_id"] for r in read_records(path)] == ["a", "b"]
    with RunStore(path) as store:
        assert len(store) == 2 and "a" in store and "c" not in store
        assert store.append({"run_id": "c", "x": 3})
        assert not store.append({"run_id": "a", "x": 99})  # already stored: nothing written
    lines = path.read_text().splitlines()
    assert [json.loads(line)["run_id"] for line in lines] == ["a", "b", "c"]
    assert json.loads(lines[0])["x"] == 1


def test_one_writer_per_store(tmp_path):
    from campaign.store import StoreLockedError

    with RunStore(tmp_path / "runs.jsonl"):
        with pytest.raises(StoreLockedError):
            RunStore(tmp_path / "runs.jsonl")


@pytest.mark.parametrize("k, n, low, high", [
    # Reference values: Wilson's score interval without continuity correction (as R's
    # prop.test(correct = FALSE) and statsmodels' proportion_confint(method="wilson")).
    (8, 10, 0.4901625, 0.9433178),
    (0, 10, 0.0, 0.2775328),
    (10, 10, 0.7224672, 1.0),
    (50, 100, 0.4038315, 0.5961685),
    (1, 20, 0.0088814, 0.2361312),
])
def test_wilson_interval_reference_values(k, n, low, high):
    assert wilson_interval(k, n) == pytest.approx((low, high), abs=1e-6)


def test_wilson_interval_edges():
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


# --- a campaign on a cluster that loses a worker -----------------------------------------------------
def test_campaign_survives_a_killed_worker_and_a_rerun_does_nothing(spec_file, tmp_path, capsys):
    from distributed import Client

    spec = load_spec(spec_file)
    out = tmp_path / "out"
    store_path = out / "runs.jsonl"
    killed: list[int] = []
    with local_cluster(2) as cluster, Client(cluster) as client:
        pids = list(client.run(os.getpid).values())

        def kill_one_mid_way() -> None:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                if store_path.exists() and store_path.read_bytes().count(b"\n") >= 2:
                    os.kill(pids[0], signal.SIGKILL)  # its in-flight run is lost and rescheduled
                    killed.append(pids[0])
                    return
                time.sleep(0.05)

        killer = threading.Thread(target=kill_one_mid_way, daemon=True)
        killer.start()
        with RunStore(store_path) as store:
            outcome = run_campaign(spec.runs, store, scheduler=cluster.scheduler_address, progress=False)
        killer.join()
    assert killed, "no worker was killed"
    assert outcome.failed == () and outcome.computed == 12 and outcome.already == 0
    records = list(read_records(store_path))
    assert sorted(r["run_id"] for r in records) == sorted(r.run_id for r in spec.runs)  # each exactly once
    assert len(store_path.read_text().splitlines()) == 12
    assert {r["pid"] for r in records} - {killed[0]}, "a surviving or restarted worker ran the rest"
    rows = aggregate(spec.runs, {r["run_id"]: r for r in records})
    assert len(rows) == 4 and all(r["runs"] == 3 for r in rows)
    assert all(0.0 <= r["success_ci95_low"] <= r["success_rate"] <= r["success_ci95_high"] <= 1.0 for r in rows)

    # The command line on the same store: nothing to do, no cluster, the store untouched.
    before = store_path.read_bytes()
    capsys.readouterr()
    t0 = time.monotonic()
    assert campaign_cli.main([str(spec_file), "--out", str(out), "--no-progress"]) == 0
    assert "nothing to do: all 12 runs of small are in" in capsys.readouterr().out
    assert store_path.read_bytes() == before and time.monotonic() - t0 < 10


def test_report_writes_tables_and_figures_from_the_store(spec_file, tmp_path, capsys):
    """Two runs in this process (--workers 1): the tables and the figures, success against the world's error."""
    text = SPEC.replace('maps = ["toy", "ripples.npz"]', 'maps = ["ripples.npz"]').replace(
        'planners = ["shortest", "localization-aware"]', 'planners = ["shortest"]\nworld_error_m = [0.0, 0.3]').replace(
        "seeds = [0, 1, 2]", "seeds = [0]")
    spec_file.write_text(text)
    out = tmp_path / "out"
    assert campaign_cli.main([str(spec_file), "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert [(r["world_error_m"], r["runs"]) for r in summary] == [(0.0, 1), (0.3, 1)]
    assert "| ripples | short | shortest | 100 | 0.3 | in-process | 1 |" in (out / "summary.md").read_text()
    assert {p.name for p in out.glob("*.png")} == {"errors_ripples_short.png", "cdf_final_error_ripples_short.png",
                                                   "success_vs_world_error_m.png"}
