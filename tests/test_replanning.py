"""Replanning online when the filter weakens (autopilot.replanning, the navigator's _watch_replan).

The monitor's state machine on its own, then the navigator frame by frame through lauv-sim's
lockstep machine and the real HIL codec (the SurveyLoop of tests/test_navigator_divergence.py) on
its rugged synthetic survey map: a filter whose spread is forced above PLN_REPLAN_SPRD replans
exactly once, says so (STATUSTEXT, the route's reason for the Zenoh route key), and flies on to
the same goal; PLN_REPLAN = 0 turns it off.
"""

from __future__ import annotations

import math
import re

import pytest
from test_navigator_divergence import GOAL_EN_M, RUGGED, WARNING, SurveyLoop

from autopilot.replanning import ReplanMonitor, ReplanParams, ReplanState
from autopilot.service import tuning
from autopilot.service.params import ParamTable
from mission.flight_profile import profile_for

REPLAN_RE = re.compile(r"^Replanning \(spread (\d+) m > 30 m\): via informative terrain (\d+) m away, (\d+) m route$")


def test_monitor_replans_once_per_weakening():
    params = ReplanParams(spread_threshold_m=30.0, rearm_fraction=0.5, rearm_after_s=5.0)
    mon = ReplanMonitor()
    assert mon.update(params, time_s=0.0, spread_m=10.0, diverged=False) is None and mon.state is ReplanState.ARMED
    assert mon.update(params, time_s=1.0, spread_m=41.2, diverged=False) == "spread 41 m > 30 m"
    assert mon.state is ReplanState.SPENT
    # Hovering at the threshold, and coming back only part of the way, do not replan again; nor
    # does a spread that dips below half the threshold for less than rearm_after_s.
    for t, spread in enumerate((45.0, 31.0, 29.0, 20.0, 35.0, 16.0, 9.0, 12.0, 80.0, 14.0), start=2):
        assert mon.update(params, time_s=float(t), spread_m=spread, diverged=False) is None
    assert mon.state is ReplanState.SPENT
    # Healthy for 5 s re-arms it (a divergence restarts the count).
    for t, div in ((12.0, False), (14.0, True), (15.0, False), (19.9, False)):
        assert mon.update(params, time_s=t, spread_m=5.0, diverged=div) is None and mon.state is ReplanState.SPENT
    assert mon.update(params, time_s=20.0, spread_m=5.0, diverged=False) is None and mon.state is ReplanState.ARMED
    assert mon.update(params, time_s=21.0, spread_m=5.0, diverged=True) == "navigation diverged"
    mon.reset()
    assert mon.update(ReplanParams(enabled=False), time_s=22.0, spread_m=100.0, diverged=True) is None
    assert mon.state is ReplanState.ARMED
    assert mon.update(params, time_s=23.0, spread_m=math.nan, diverged=False) is None
    for bad in (dict(spread_threshold_m=0.0), dict(spread_threshold_m=math.inf), dict(rearm_fraction=0.0),
                dict(enabled=1), dict(rearm_after_s=-1.0)):
        with pytest.raises(ValueError):
            ReplanParams(**bad)


def test_replan_parameters_default_to_the_profile_and_are_range_checked():
    table = ParamTable(tuning.param_specs(RUGGED), validate=tuning.validator(RUGGED))
    assert table["PLN_REPLAN"] == 1 and table["PLN_REPLAN_SPRD"] == profile_for(RUGGED).replan_spread_m == 30.0
    assert not table.set("PLN_REPLAN", 2).accepted and not table.set("PLN_REPLAN_SPRD", 0.0).accepted
    assert table.set("PLN_REPLAN", 0).accepted and not tuning.replan_params(table.values()).enabled


def forced_spread_loop(seed: int, **overrides) -> tuple[SurveyLoop, float, int]:
    loop = SurveyLoop(RUGGED, seed=seed, overrides={"PF_PARTICLES": 2000, **overrides})
    loop.rest_arm_and_dive(15.0)
    est = loop.nav.estimate
    assert est.localised and est.spread_m < 15.0 and loop.error_m() < 3.0
    route_id = loop.nav.active_route.route_id
    # The cloud forced wide around the (right) estimate: 2-sigma spread ~40 m > PLN_REPLAN_SPRD.
    loop.nav.filter.respread(20.0)
    loop.step()
    return loop, loop.t, route_id


def test_forced_spread_triggers_exactly_one_replan_and_a_statustext():
    loop, t0, route_id = forced_spread_loop(seed=1)
    spreads = []
    while loop.t < t0 + 30.0:
        loop.step()
        spreads.append(loop.nav.estimate.spread_m)
    replans = [(t, x) for t, x in loop.texts(t0, WARNING) if x.startswith("Replanning")]
    assert len(replans) == 1 and loop.nav.replans == 1, loop.texts(t0)
    t, text = replans[0]
    match = REPLAN_RE.match(text)
    assert match and t - t0 <= 0.5, text  # at the next watch (every 0.2 s)
    assert int(match.group(1)) > 30
    route = loop.nav.active_route
    assert route.route_id == route_id + 1 and route.reason.startswith("replan: spread ")
    assert route.goal_en_m == GOAL_EN_M and route.route.via_en_m is not None
    assert max(spreads) > 30.0 and spreads[-1] < 15.0  # it did weaken, and recovered
    assert loop.error_m() < 5.0
    # It goes on to the same goal: still following, with the goal the operator gave.
    assert loop.nav.following and loop.nav.goal.route is route.route


def test_replanning_off_keeps_the_route():
    loop, t0, route_id = forced_spread_loop(seed=1, PLN_REPLAN=0)
    spreads = []
    while loop.t < t0 + 5.0:
        loop.step()
        spreads.append(loop.nav.estimate.spread_m)
    assert max(spreads) > 30.0  # the premise: it did weaken past PLN_REPLAN_SPRD
    assert loop.nav.replans == 0 and loop.nav.active_route.route_id == route_id
    assert not [x for _, x in loop.texts(t0) if x.startswith("Replan")]
