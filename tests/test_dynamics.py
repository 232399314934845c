"""LAUV dynamics: reference values, saturation, depth channel, current, integrator stability."""

from __future__ import annotations

import dataclasses
import math

import pytest

from sim_vehicle.dynamics import (
    LauvParams,
    LauvState,
    available_yaw_torque_n_m,
    depth_response_m,
    nu_dot,
    saturate_thrust_n,
    step,
)

DEFAULT = LauvParams()
PAPER = LauvParams.paper()


def rest(**kw: float) -> LauvState:
    base = dict(east_m=0.0, north_m=0.0, theta_rad=0.0, u_m_s=0.0, v_m_s=0.0, r_rad_s=0.0, depth_m=20.0)
    base.update(kw)
    return LauvState(**base)


def run(state: LauvState, seconds: float, dt_s: float, params: LauvParams = DEFAULT, **inputs: float):
    thrust = inputs.pop("thrust_n", 0.0)
    torque = inputs.pop("yaw_torque_n_m", 0.0)
    depth_cmd = inputs.pop("depth_cmd_m", state.depth_m)
    states = [state]
    for _ in range(int(round(seconds / dt_s))):
        state, _ = step(state, thrust, torque, depth_cmd, dt_s, params, **inputs)
        states.append(state)
    return states


def surge_speed_exact(t_s: float, thrust_n: float = 10.0) -> float:
    """Closed form of 19 u' = F - 2.4 u - 2.4 u^2 from rest (a Riccati equation)."""
    a, b, m = 2.4, 2.4, 19.0
    disc = math.sqrt(a * a + 4 * b * thrust_n)
    u1, u2 = (-a + disc) / (2 * b), (-a - disc) / (2 * b)
    k = b * (u1 - u2) / m
    e = math.exp(-k * t_s)
    return u1 * u2 * (1 - e) / (u2 - u1 * e)


# --- surge ---------------------------------------------------------------------------------------
def test_steady_surge_speed_at_max_thrust_is_1_6_m_s():
    final = run(rest(), 120.0, 0.1, thrust_n=10.0)[-1]
    assert abs(final.u_m_s - 1.6) < 0.02
    # 10 = 2.4 u + 2.4 u^2 -> u = (-1 + sqrt(1 + 4 * 10 / 2.4)) / 2 = 1.6016 m/s
    assert final.u_m_s == pytest.approx((-1 + math.sqrt(1 + 40 / 2.4)) / 2, abs=1e-6)
    assert DEFAULT.steady_surge_speed_m_s() == pytest.approx(final.u_m_s, abs=1e-6)
    assert final.v_m_s == 0.0 and final.r_rad_s == 0.0 and final.north_m == 0.0


def test_surge_transient_matches_closed_form_and_time_constant_is_plausible():
    states = run(rest(), 20.0, 0.1, thrust_n=10.0)
    for k in (5, 10, 20, 50, 100, 200):
        assert states[k].u_m_s == pytest.approx(surge_speed_exact(0.1 * k), abs=1e-7)
    # Time to 63 % of the final speed: about 2 s for a 19 kg vehicle with this damping.
    u_ss = surge_speed_exact(1e3)
    t63 = next(0.1 * k for k, s in enumerate(states) if s.u_m_s >= 0.632 * u_ss)
    assert 1.0 < t63 < 4.0


def test_straight_run_follows_heading():
    theta = math.radians(60.0)
    final = run(rest(theta_rad=theta), 30.0, 0.1, thrust_n=8.0)[-1]
    assert math.atan2(final.north_m, final.east_m) == pytest.approx(theta, abs=1e-12)
    assert final.theta_rad == pytest.approx(theta, abs=1e-12)


# --- equations -----------------------------------------------------------------------------------
def test_nu_dot_paper_preset_is_eq_11():
    s = rest(u_m_s=1.2, v_m_s=-0.1, r_rad_s=0.2)
    du, dv, dr = nu_dot(s, 6.0, 0.5, PAPER)
    assert du == pytest.approx((6.0 - 2.4 * 1.2 - 2.4 * 1.2 * 1.2) / 19.0, rel=1e-12)
    assert dv == pytest.approx((-23.0 * -0.1 - 80.0 * 0.1 * -0.1) / 34.0, rel=1e-12)
    assert dr == pytest.approx((0.5 - 9.7 * 0.2 - 9.1 * 0.2 * 0.2) / 2.1, rel=1e-12)


def test_nu_dot_full_model_terms():
    u, v, r = 1.2, -0.1, 0.2
    du, dv, dr = nu_dot(rest(u_m_s=u, v_m_s=v, r_rad_s=r), 6.0, 0.5, DEFAULT)
    x = 6.0 - 2.4 * u - 2.4 * u * abs(u) + 34.0 * v * r
    y = -23 * v - 80 * v * abs(v) + 11.5 * r + 0.3 * r * abs(r) - 20.6 * u * v + 3.84 * u * r - 19.0 * u * r
    n = 0.5 - 9.7 * r - 9.1 * r * abs(r) - 3.1 * v - 1.5 * v * abs(v) + 6 * u * v - 1.53 * u * r - 15.0 * u * v
    assert (du, dv, dr) == pytest.approx((x / 19.0, y / 34.0, n / 2.1), rel=1e-12)


def test_flags_switch_term_groups_off():
    u, v, r = 1.0, 0.05, 0.1
    s = rest(u_m_s=u, v_m_s=v, r_rad_s=r)
    only_lift = LauvParams.paper(include_lift=True)
    _, dv_l, dr_l = nu_dot(s, 0.0, 0.0, only_lift)
    _, dv_p, dr_p = nu_dot(s, 0.0, 0.0, PAPER)
    assert (dv_l - dv_p) * 34.0 == pytest.approx(-20.6 * u * v + 3.84 * u * r, rel=1e-12)
    assert (dr_l - dr_p) * 2.1 == pytest.approx(6.0 * u * v - 1.53 * u * r, rel=1e-12)


def test_full_model_is_directionally_stable():
    # A yaw-rate disturbance with zero torque at full speed dies out.
    final = run(rest(u_m_s=1.6, r_rad_s=0.3, v_m_s=0.05), 60.0, 0.1, thrust_n=10.0)[-1]
    assert abs(final.r_rad_s) < 1e-6 and abs(final.v_m_s) < 1e-6


# --- turns ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("params", [DEFAULT, PAPER], ids=["full", "paper"])
def test_positive_torque_turns_counter_clockwise_on_a_circle(params: LauvParams):
    dt = 0.1
    states = run(rest(u_m_s=1.6), 200.0, dt, params, thrust_n=10.0, yaw_torque_n_m=2.0)
    last = states[-1]
    assert last.r_rad_s > 0.05
    # Steady turn reached.
    assert states[-50].r_rad_s == pytest.approx(last.r_rad_s, rel=1e-6)
    # Heading increases (counter-clockwise) at the yaw rate.
    dtheta = math.remainder(states[-1].theta_rad - states[-11].theta_rad, 2 * math.pi)
    assert dtheta == pytest.approx(10 * dt * last.r_rad_s, rel=1e-6)
    # The ground track is a circle of radius |V| / r, turning left of the velocity.
    speed = math.hypot(last.u_m_s, last.v_m_s)
    radius = speed / last.r_rad_s
    period_steps = int(round(2 * math.pi / last.r_rad_s / dt))
    lap = states[-period_steps:]
    ce = sum(s.east_m for s in lap) / len(lap)
    cn = sum(s.north_m for s in lap) / len(lap)
    for s in lap[::10]:
        assert math.hypot(s.east_m - ce, s.north_m - cn) == pytest.approx(radius, rel=5e-3)
    # Centre lies to the left of the course (counter-clockwise circle).
    course = last.theta_rad + math.atan2(last.v_m_s, last.u_m_s)
    to_centre = math.atan2(cn - last.north_m, ce - last.east_m)
    assert math.remainder(to_centre - course, 2 * math.pi) == pytest.approx(math.pi / 2, abs=0.02)


def test_negative_torque_mirrors_positive():
    left = run(rest(u_m_s=1.0), 30.0, 0.1, thrust_n=6.0, yaw_torque_n_m=1.5)[-1]
    right = run(rest(u_m_s=1.0), 30.0, 0.1, thrust_n=6.0, yaw_torque_n_m=-1.5)[-1]
    assert right.r_rad_s == pytest.approx(-left.r_rad_s, rel=1e-12)
    assert right.v_m_s == pytest.approx(-left.v_m_s, rel=1e-12)
    assert right.north_m == pytest.approx(-left.north_m, rel=1e-12)
    assert right.east_m == pytest.approx(left.east_m, rel=1e-12)


def test_zero_torque_keeps_a_straight_line():
    states = run(rest(theta_rad=-2.0, u_m_s=1.0), 60.0, 0.1, thrust_n=5.0)
    assert all(s.theta_rad == -2.0 and s.v_m_s == 0.0 and s.r_rad_s == 0.0 for s in states)


def test_full_model_turn_rate_at_max_fin_is_near_lauv_limit():
    # DUNE limits the LAUV heading rate to 30 deg/s; full fin at full thrust gives slightly less.
    last = run(rest(u_m_s=1.6), 100.0, 0.1, thrust_n=10.0, yaw_torque_n_m=100.0)[-1]
    assert 20.0 < math.degrees(last.r_rad_s) < 30.0
    assert last.u_m_s < 1.6  # a turn costs speed through the Coriolis / sideslip drag
    assert last.v_m_s < 0  # the sideslip points out of the (left) turn


# --- saturation ----------------------------------------------------------------------------------
def test_thrust_saturates_at_10_n():
    a = run(rest(), 60.0, 0.1, thrust_n=100.0)[-1]
    b = run(rest(), 60.0, 0.1, thrust_n=10.0)[-1]
    assert a == b
    assert saturate_thrust_n(100.0, DEFAULT) == 10.0
    assert saturate_thrust_n(-5.0, DEFAULT) == 0.0  # no reverse thrust by default: coast
    assert saturate_thrust_n(-5.0, LauvParams(max_reverse_thrust_n=3.0)) == -3.0
    assert saturate_thrust_n(math.inf, DEFAULT) == 10.0


def test_yaw_torque_limit_scales_with_speed_squared():
    fin = 3.84 * math.radians(45.0)
    assert available_yaw_torque_n_m(1.0, DEFAULT) == pytest.approx(fin, rel=1e-12)
    assert available_yaw_torque_n_m(1.5, DEFAULT) == pytest.approx(fin * 2.25, rel=1e-12)
    assert available_yaw_torque_n_m(0.0, DEFAULT) == DEFAULT.yaw_torque_floor_n_m
    assert available_yaw_torque_n_m(0.0, LauvParams(yaw_torque_floor_n_m=0.0)) == 0.0
    assert available_yaw_torque_n_m(3.0, DEFAULT) == DEFAULT.max_yaw_torque_n_m
    s = rest(u_m_s=1.0)
    assert nu_dot(s, 0.0, 100.0, DEFAULT) == nu_dot(s, 0.0, fin, DEFAULT)
    assert nu_dot(s, 0.0, -100.0, DEFAULT) == nu_dot(s, 0.0, -fin, DEFAULT)
    # Below the limit the command passes through.
    assert nu_dot(s, 0.0, 1.0, DEFAULT)[2] == pytest.approx((1.0) / 2.1, rel=1e-12)


def test_stopped_vehicle_turns_only_slowly():
    last = run(rest(), 60.0, 0.1, yaw_torque_n_m=5.0)[-1]
    assert 0.0 < math.degrees(last.r_rad_s) < 2.0
    frozen = run(rest(), 60.0, 0.1, LauvParams(yaw_torque_floor_n_m=0.0), yaw_torque_n_m=5.0)[-1]
    assert frozen.r_rad_s == 0.0


# --- depth ---------------------------------------------------------------------------------------
def test_depth_converges_rate_limited_and_never_above_surface():
    dt = 0.1
    states = run(rest(depth_m=0.0), 120.0, dt, depth_cmd_m=20.0)
    rates = [(b.depth_m - a.depth_m) / dt for a, b in zip(states, states[1:])]
    assert max(abs(w) for w in rates) <= DEFAULT.max_vertical_speed_m_s + 1e-12
    assert rates[0] == pytest.approx(0.5, rel=1e-12)  # 20 m away: saturated at 0.5 m/s
    assert all(w >= 0 for w in rates)  # no overshoot
    assert states[-1].depth_m == pytest.approx(20.0, abs=1e-3)
    # Commanding above the surface surfaces the vehicle and stops there.
    up = run(states[-1], 200.0, dt, depth_cmd_m=-10.0)
    assert min(s.depth_m for s in up) >= 0.0
    assert up[-1].depth_m == pytest.approx(0.0, abs=1e-6)
    # Commanding below the rated depth stops at max_depth_m.
    down = run(rest(depth_m=90.0), 200.0, 1.0, depth_cmd_m=500.0)
    assert max(s.depth_m for s in down) <= DEFAULT.max_depth_m
    assert down[-1].depth_m == pytest.approx(100.0, abs=1e-6)


def test_depth_response_is_exact_for_any_step():
    one_step = depth_response_m(0.0, 20.0, 45.0, DEFAULT)
    fine = run(rest(depth_m=0.0), 45.0, 0.1, depth_cmd_m=20.0)[-1].depth_m
    coarse = run(rest(depth_m=0.0), 45.0, 1.0, depth_cmd_m=20.0)[-1].depth_m
    assert fine == pytest.approx(one_step, abs=1e-9)
    assert coarse == pytest.approx(one_step, abs=1e-9)
    # 17.5 m at 0.5 m/s (35 s), then the last 2.5 m decay with tau = 5 s for 10 s.
    assert one_step == pytest.approx(20.0 - 2.5 * math.exp(-2.0), abs=1e-12)


# --- current -------------------------------------------------------------------------------------
def test_zero_thrust_drifts_with_the_current():
    states = run(rest(theta_rad=1.0), 100.0, 0.1, current_east_m_s=0.2)
    final = states[-1]
    assert final.east_m == pytest.approx(20.0, rel=1e-9)
    assert final.north_m == pytest.approx(0.0, abs=1e-12)
    assert final.u_m_s == 0.0 and final.theta_rad == 1.0  # still at rest relative to the water


def test_current_adds_to_the_ground_velocity():
    s0 = rest(theta_rad=math.pi / 2, u_m_s=1.0)
    with_c = run(s0, 10.0, 0.1, thrust_n=4.8, current_east_m_s=0.2, current_north_m_s=-0.1)[-1]
    without = run(s0, 10.0, 0.1, thrust_n=4.8)[-1]
    assert with_c.east_m - without.east_m == pytest.approx(2.0, rel=1e-9)
    assert with_c.north_m - without.north_m == pytest.approx(-1.0, rel=1e-9)
    assert with_c.u_m_s == without.u_m_s


# --- integrator ----------------------------------------------------------------------------------
@pytest.mark.parametrize("params", [DEFAULT, PAPER], ids=["full", "paper"])
def test_dt_1_s_and_0_1_s_agree(params: LauvParams):
    fine = run(rest(), 120.0, 0.1, params, thrust_n=10.0, yaw_torque_n_m=3.0)[-1]
    coarse = run(rest(), 120.0, 1.0, params, thrust_n=10.0, yaw_torque_n_m=3.0)[-1]
    assert coarse.u_m_s == pytest.approx(fine.u_m_s, rel=0.02)
    assert coarse.r_rad_s == pytest.approx(fine.r_rad_s, rel=0.02)
    # In fact the substepped RK4 makes them agree far better than 2 %.
    assert coarse.u_m_s == pytest.approx(fine.u_m_s, rel=1e-6)
    assert coarse.r_rad_s == pytest.approx(fine.r_rad_s, rel=1e-6)
    assert math.hypot(coarse.east_m - fine.east_m, coarse.north_m - fine.north_m) < 1e-3


def test_large_step_with_violent_initial_rates_stays_bounded():
    # Explicit Euler at dt = 1 s would blow up here (yaw eigenvalue ~ -30 /s at r = 3 rad/s).
    states = run(rest(u_m_s=1.6, v_m_s=0.5, r_rad_s=3.0), 20.0, 1.0, thrust_n=10.0)
    assert all(abs(s.r_rad_s) <= 3.0 and abs(s.v_m_s) <= 0.5 for s in states)
    assert abs(states[-1].r_rad_s) < 1e-3


def test_nu_dot_returned_is_at_the_start_of_the_step():
    s = rest(u_m_s=0.5, r_rad_s=0.1)
    _, start = step(s, 10.0, 1.0, 20.0, 1.0, DEFAULT)
    assert start == nu_dot(s, 10.0, 1.0, DEFAULT)


def test_theta_is_wrapped():
    states = run(rest(u_m_s=1.6), 60.0, 0.1, thrust_n=10.0, yaw_torque_n_m=5.0)
    assert all(-math.pi <= s.theta_rad < math.pi for s in states)


# --- validation ----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "field, value",
    [
        ("m11_kg", 0.0),
        ("m33_kg_m2", -2.1),
        ("max_thrust_n", -1.0),
        ("x_u_kg_s", 2.4),
        ("n_rabsr_kg_m2", 9.1),
        ("y_v_kg_s", math.nan),
        ("depth_time_constant_s", 0.0),
        ("max_vertical_speed_m_s", -0.5),
        ("max_substep_s", 0.0),
        ("max_fin_rad", 2.0),
        ("yaw_torque_floor_n_m", -0.1),
        ("include_lift", 1),
        ("max_depth_m", math.inf),
        ("n_uv_kg", "6"),
    ],
)
def test_invalid_params_rejected_naming_the_field(field: str, value):
    with pytest.raises(ValueError, match=field):
        LauvParams(**{field: value})


def test_params_are_frozen_and_paper_preset_flags():
    with pytest.raises(dataclasses.FrozenInstanceError):
        DEFAULT.max_thrust_n = 5.0  # type: ignore[misc]
    assert not (PAPER.include_couplings or PAPER.include_lift or PAPER.include_coriolis)
    assert DEFAULT.include_couplings and DEFAULT.include_lift and DEFAULT.include_coriolis
    assert LauvParams.paper(max_thrust_n=12.0).max_thrust_n == 12.0
    assert dataclasses.replace(DEFAULT, include_lift=False) == LauvParams(include_lift=False)


@pytest.mark.parametrize("field, value", [("east_m", math.nan), ("r_rad_s", math.inf), ("depth_m", -1.0)])
def test_invalid_state_rejected_naming_the_field(field: str, value: float):
    with pytest.raises(ValueError, match=field):
        rest(**{field: value})


def test_invalid_step_inputs_rejected():
    with pytest.raises(ValueError, match="dt_s"):
        step(rest(), 1.0, 0.0, 0.0, 0.0, DEFAULT)
    with pytest.raises(ValueError, match="dt_s"):
        step(rest(), 1.0, 0.0, 0.0, math.nan, DEFAULT)
    with pytest.raises(ValueError, match="NaN"):
        step(rest(), math.nan, 0.0, 0.0, 0.1, DEFAULT)
    with pytest.raises(ValueError, match="NaN"):
        step(rest(), 1.0, 0.0, math.nan, 0.1, DEFAULT)
