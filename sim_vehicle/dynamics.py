"""3-DOF (surge, sway, yaw) LAUV dynamics plus a first-order depth channel.

The model is the paper's (França et al. 2015, eqs. 10-11) with the LAUV numbers of
the project brief's LAUV reference numbers (lauv-model.md) (da Silva et al. 2007 via DUNE, dReal and uuv_simulator):

    ground velocity   [x', y'] = J(theta) [u, v] + current,   theta' = r            (eq. 10)
    body dynamics     M nu' = tau + D(nu) nu [+ couplings + lift + Coriolis]       (eq. 11)

with ``nu = [u, v, r]`` relative to the water, ``tau = [F, 0, tau_theta]`` and M = diag(19, 34, 2.1).

Frames. ``theta_rad`` is the heading from EAST, counter-clockwise (the paper's theta), so ``v`` is
positive to port (left) and ``r`` positive counter-clockwise. Every hydrodynamic term below is odd
in (v, r) jointly in sway and yaw and even in surge, so the coefficients published for the marine
NED / starboard-positive convention apply unchanged in this mirrored frame.

Terms simulated (each group switchable, see :class:`LauvParams`):

- always: diagonal linear + quadratic damping in surge, sway and yaw (eq. 11 exactly);
- ``include_couplings`` (default on): sway-yaw damping couplings Y_r, Y_r|r|, N_v, N_v|v|
  (signs of sources A, C, D);
- ``include_lift`` (default on): body lift Y += -20.6 u v + 3.84 u r, N += 6 u v - 1.53 u r;
- ``include_coriolis`` (default on): rigid-body + added-mass Coriolis/centripetal terms of the
  diagonal M, i.e. X += m22 v r, Y += -m11 u r, N += -(m22 - m11) u v (the last one is the
  destabilising Munk moment, -15 u v).

:meth:`LauvParams.paper` gives eq. 11 alone (diagonal damping, no coupling, lift or Coriolis).
With all terms on, the straight course at full speed is directionally stable (the linearised
sway-yaw matrix at u = 1.6 m/s has eigenvalues near -1.0 and -6.4 per second).

Actuators. Thrust is saturated to [-max_reverse_thrust_n, max_thrust_n]. The yaw torque comes from
the fins, whose moment scales with u^2 (3.84 N m per (m/s)^2 per rad, at most 45 deg), so the
available torque is

    min(max_yaw_torque_n_m, max(yaw_torque_floor_n_m, fin_moment * u^2 * max_fin_rad))

evaluated continuously inside the integration (the fin servo keeps delivering the commanded torque
while the speed changes, until it hits the deflection limit). The floor is a modelling convenience,
standing for the propeller wash over the fins: it lets a vehicle that has stopped come about slowly
(about 1 deg/s with the default 0.2 N m) instead of dead-locking an autopilot; set it to 0 for a
strictly fin-only vehicle.

Depth. Not part of the paper's 3-DOF model: the depth follows the commanded depth (clamped to
[0, max_depth_m]) as a first-order lag with time constant ``depth_time_constant_s`` whose rate is
limited to ``max_vertical_speed_m_s``. That rate-limited lag is solved in closed form over each
step, so the depth never overshoots, never leaves [0, max_depth_m] and is exact for any dt.

Integration. Classical RK4 on (east, north, theta, u, v, r) with the step split into equal substeps
of at most ``max_substep_s`` (default 0.05 s). The stiffest mode is the yaw damping (about -4.6 per
second at rest, up to about -11 per second in a fast turn once the quadratic term and couplings
act); explicit Euler at the paper's T_s would go unstable above about 0.3 s, while RK4 at 0.05 s
keeps |lambda h| < 0.6, far inside its stability region (2.78), so dt = 1 s and dt = 0.1 s give the
same trajectory to well below 0.1 %. Inputs are held constant over the step (zero-order hold).

Everything is plain Python floats and ``math`` (no numpy): one vehicle, called up to 1e5 times per
run, where numpy's per-call overhead would dominate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

_FIN_MAX_DEG = 45.0  # DUNE etc/auv/control.ini


@dataclass(frozen=True, kw_only=True)
class LauvParams:
    """LAUV 3-DOF model and actuator limits; hydrodynamic derivatives are signed (SNAME style).

    Units are in the names: ``kg_s`` = N per (m/s), ``kg_m`` = N per (m/s)^2, ``kg_m2_s`` = N m per
    (rad/s), ``kg_m2`` = N m per (rad/s)^2, ``kg_m_s`` = N per (rad/s) or N m per (m/s), ``kg`` =
    N per (m/s rad/s) or N m per (m/s)^2. ``absu`` means ``|u|``: X_u|u| multiplies ``|u| u``.
    """

    # Inertia: M = diag(m - X_udot, m - Y_vdot, Iz) = diag(19, 34, 2.1).
    m11_kg: float = 19.0
    m22_kg: float = 34.0
    m33_kg_m2: float = 2.1
    # Diagonal damping, the paper's D(nu) (eq. 11).
    x_u_kg_s: float = -2.4
    x_uabsu_kg_m: float = -2.4
    y_v_kg_s: float = -23.0
    y_vabsv_kg_m: float = -80.0
    n_r_kg_m2_s: float = -9.7
    n_rabsr_kg_m2: float = -9.1
    # Sway-yaw damping couplings (sources A, C, D; B has the opposite signs).
    y_r_kg_m_s: float = 11.5
    y_rabsr_kg_m: float = 0.3
    n_v_kg_m_s: float = -3.1
    n_vabsv_kg: float = -1.5
    # Body lift (sources A, B, C).
    y_uv_kg_m: float = -20.6
    y_ur_kg: float = 3.84
    n_uv_kg: float = 6.0
    n_ur_kg_m: float = -1.53
    # Which terms beyond eq. 11 are simulated (module docstring).
    include_couplings: bool = True
    include_lift: bool = True
    include_coriolis: bool = True
    # Actuators.
    max_thrust_n: float = 10.0
    max_reverse_thrust_n: float = 0.0  # the LAUV propeller is run forward only; < 0 commands coast
    max_yaw_torque_n_m: float = 10.0
    fin_moment_n_m_per_m2s2_rad: float = 3.84  # C_L 3 * area 0.0064 m^2 * arm 0.4 m * rho/2
    max_fin_rad: float = math.radians(_FIN_MAX_DEG)
    yaw_torque_floor_n_m: float = 0.2  # see module docstring; 0 = fins only
    # Depth channel.
    depth_time_constant_s: float = 5.0
    max_vertical_speed_m_s: float = 0.5
    max_depth_m: float = 100.0  # LAUV rating
    # Integrator.
    max_substep_s: float = 0.05

    # Pre-computed coefficient tuple for the hot loop (derived, not a parameter).
    _coef: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for f in fields(self):
            if not f.init:
                continue
            value = getattr(self, f.name)
            if f.name.startswith("include_"):
                if not isinstance(value, bool):
                    raise ValueError(f"LauvParams.{f.name} must be a bool, got {value!r}")
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"LauvParams.{f.name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"LauvParams.{f.name} must be finite, got {value!r}")
        for name in (
            "m11_kg",
            "m22_kg",
            "m33_kg_m2",
            "max_thrust_n",
            "max_yaw_torque_n_m",
            "depth_time_constant_s",
            "max_vertical_speed_m_s",
            "max_depth_m",
            "max_substep_s",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"LauvParams.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("max_reverse_thrust_n", "fin_moment_n_m_per_m2s2_rad", "yaw_torque_floor_n_m"):
            if getattr(self, name) < 0:
                raise ValueError(f"LauvParams.{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 < self.max_fin_rad <= math.pi / 2:
            raise ValueError(f"LauvParams.max_fin_rad must be in (0, pi/2], got {self.max_fin_rad!r}")
        # Dissipation: positive damping coefficients would make the vehicle accelerate by itself.
        for name in ("x_u_kg_s", "x_uabsu_kg_m", "y_v_kg_s", "y_vabsv_kg_m", "n_r_kg_m2_s", "n_rabsr_kg_m2"):
            if getattr(self, name) > 0:
                raise ValueError(
                    f"LauvParams.{name} is a damping derivative and must be <= 0, got {getattr(self, name)!r}"
                )
        if self.x_u_kg_s == 0 and self.x_uabsu_kg_m == 0:
            raise ValueError("LauvParams.x_u_kg_s/x_uabsu_kg_m: surge needs some damping (both are 0)")
        if self.yaw_torque_floor_n_m > self.max_yaw_torque_n_m:
            raise ValueError(
                f"LauvParams.yaw_torque_floor_n_m ({self.yaw_torque_floor_n_m}) exceeds "
                f"max_yaw_torque_n_m ({self.max_yaw_torque_n_m})"
            )
        object.__setattr__(self, "_coef", self._coefficients())

    @classmethod
    def paper(cls, **overrides: float) -> LauvParams:
        """Eq. 11 only: diagonal damping, no couplings, lift or Coriolis (same vehicle limits)."""
        base = dict(include_couplings=False, include_lift=False, include_coriolis=False)
        base.update(overrides)
        return cls(**base)

    def steady_surge_speed_m_s(self, thrust_n: float | None = None) -> float:
        """Straight-line speed where thrust balances surge damping (10 N -> 1.6 m/s by default)."""
        f = self.max_thrust_n if thrust_n is None else min(max(thrust_n, 0.0), self.max_thrust_n)
        a, b = -self.x_uabsu_kg_m, -self.x_u_kg_s
        if a == 0:
            return f / b
        return (-b + math.sqrt(b * b + 4.0 * a * f)) / (2.0 * a)

    def _coefficients(self) -> tuple[float, ...]:
        # Divide by the masses once so the derivative is a handful of multiply-adds.
        i1, i2, i3 = 1.0 / self.m11_kg, 1.0 / self.m22_kg, 1.0 / self.m33_kg_m2
        cp = 1.0 if self.include_couplings else 0.0
        lf = 1.0 if self.include_lift else 0.0
        co = 1.0 if self.include_coriolis else 0.0
        fin = self.fin_moment_n_m_per_m2s2_rad * self.max_fin_rad
        return (
            i1,
            i2,
            i3,
            self.x_u_kg_s * i1,
            self.x_uabsu_kg_m * i1,
            co * self.m22_kg * i1,  # X: + m22 v r
            self.y_v_kg_s * i2,
            self.y_vabsv_kg_m * i2,
            cp * self.y_r_kg_m_s * i2,
            cp * self.y_rabsr_kg_m * i2,
            lf * self.y_uv_kg_m * i2,
            (lf * self.y_ur_kg - co * self.m11_kg) * i2,  # Y: lift u r and -m11 u r
            self.n_r_kg_m2_s * i3,
            self.n_rabsr_kg_m2 * i3,
            cp * self.n_v_kg_m_s * i3,
            cp * self.n_vabsv_kg * i3,
            (lf * self.n_uv_kg - co * (self.m22_kg - self.m11_kg)) * i3,  # N: lift u v and Munk
            lf * self.n_ur_kg_m * i3,
            fin,
            self.max_yaw_torque_n_m,
            self.yaw_torque_floor_n_m,
        )


@dataclass(frozen=True, kw_only=True, slots=True)
class LauvState:
    """Ground-truth vehicle state. Position in the map's local east/north frame (metres).

    ``theta_rad`` is the heading from east, counter-clockwise, wrapped to [-pi, pi); ``u, v, r``
    are body-frame velocities relative to the water (v to port, r counter-clockwise).
    """

    east_m: float
    north_m: float
    theta_rad: float
    u_m_s: float
    v_m_s: float
    r_rad_s: float
    depth_m: float

    def __post_init__(self) -> None:
        if not (
            math.isfinite(self.east_m)
            and math.isfinite(self.north_m)
            and math.isfinite(self.theta_rad)
            and math.isfinite(self.u_m_s)
            and math.isfinite(self.v_m_s)
            and math.isfinite(self.r_rad_s)
            and math.isfinite(self.depth_m)
        ):
            bad = [n for n in LauvState.__slots__ if not math.isfinite(getattr(self, n))]
            raise ValueError(f"LauvState.{bad[0]} must be finite, got {getattr(self, bad[0])!r}")
        if self.depth_m < 0:
            raise ValueError(f"LauvState.depth_m must be >= 0 (positive down), got {self.depth_m!r}")


def saturate_thrust_n(thrust_n: float, params: LauvParams) -> float:
    """The thrust the propeller delivers for a commanded thrust."""
    return min(max(thrust_n, -params.max_reverse_thrust_n), params.max_thrust_n)


def available_yaw_torque_n_m(u_m_s: float, params: LauvParams) -> float:
    """Largest |yaw torque| the fins deliver at surge speed ``u_m_s`` (module docstring)."""
    c = params._coef
    return min(c[19], max(c[20], c[18] * u_m_s * u_m_s))


def _deriv(
    th: float, u: float, v: float, r: float, f_n: float, tau_cmd: float, ce: float, cn: float, c: tuple
) -> tuple[float, float, float, float, float, float]:
    """d/dt of (east, north, theta, u, v, r); ``f_n`` already saturated, torque saturated here."""
    (i1, _i2, i3, xu, xuu, xvr, yv, yvv, yr, yrr, yuv, yur, nr, nrr, nv, nvv, nuv, nur, fin, tmax, tfloor) = c
    avail = fin * u * u
    if avail < tfloor:
        avail = tfloor
    if avail > tmax:
        avail = tmax
    tau = tau_cmd if -avail <= tau_cmd <= avail else (avail if tau_cmd > 0 else -avail)
    au, av, ar = abs(u), abs(v), abs(r)
    du = f_n * i1 + (xu + xuu * au) * u + xvr * v * r
    dv = (yv + yvv * av + yuv * u) * v + (yr + yrr * ar + yur * u) * r
    dr = tau * i3 + (nr + nrr * ar + nur * u) * r + (nv + nvv * av + nuv * u) * v
    ct, st = math.cos(th), math.sin(th)
    return (ct * u - st * v + ce, st * u + ct * v + cn, r, du, dv, dr)


def nu_dot(
    state: LauvState, thrust_n: float, yaw_torque_n_m: float, params: LauvParams
) -> tuple[float, float, float]:
    """(du/dt, dv/dt, dr/dt) at ``state`` for the commanded inputs (saturated as in :func:`step`)."""
    d = _deriv(
        state.theta_rad,
        state.u_m_s,
        state.v_m_s,
        state.r_rad_s,
        saturate_thrust_n(thrust_n, params),
        yaw_torque_n_m,
        0.0,
        0.0,
        params._coef,
    )
    return (d[3], d[4], d[5])


def depth_response_m(depth_m: float, depth_cmd_m: float, dt_s: float, params: LauvParams) -> float:
    """Exact solution over ``dt_s`` of d' = clamp((cmd - d) / T, -w_max, w_max), cmd in [0, max]."""
    cmd = min(max(depth_cmd_m, 0.0), params.max_depth_m)
    err = depth_m - cmd
    if err == 0.0:
        return cmd
    tc = params.depth_time_constant_s
    w_max = params.max_vertical_speed_m_s
    err_linear = w_max * tc  # below this error the lag is not rate limited
    mag = abs(err)
    sign = 1.0 if err > 0 else -1.0
    if mag > err_linear:
        t_sat = (mag - err_linear) / w_max
        if dt_s <= t_sat:
            return depth_m - sign * w_max * dt_s
        return cmd + sign * err_linear * math.exp(-(dt_s - t_sat) / tc)
    return cmd + err * math.exp(-dt_s / tc)


def _wrap(theta_rad: float) -> float:
    """Wrap to [-pi, pi); an angle already in range is returned untouched (no rounding drift)."""
    if -math.pi <= theta_rad < math.pi:
        return theta_rad
    return (theta_rad + math.pi) % (2.0 * math.pi) - math.pi


def step(
    state: LauvState,
    thrust_n: float,
    yaw_torque_n_m: float,
    depth_cmd_m: float,
    dt_s: float,
    params: LauvParams,
    current_east_m_s: float = 0.0,
    current_north_m_s: float = 0.0,
) -> tuple[LauvState, tuple[float, float, float]]:
    """Advance ``state`` by ``dt_s`` with the inputs held; return (new state, nu_dot at the start).

    ``nu_dot`` = (du/dt, dv/dt, dr/dt) at the start of the step, what an ideal accelerometer and
    gyro-rate derivative see at that instant. Commands are saturated to the actuator limits; a NaN
    command raises (it would silently poison the state). The current (east, north, m/s, constant)
    adds to the ground velocity: the vehicle moves relative to the water.
    """
    if not dt_s > 0 or not math.isfinite(dt_s):
        raise ValueError(f"dt_s must be a positive finite number, got {dt_s!r}")
    if thrust_n != thrust_n or yaw_torque_n_m != yaw_torque_n_m or depth_cmd_m != depth_cmd_m:
        raise ValueError(
            f"command must not be NaN (thrust_n={thrust_n}, yaw_torque_n_m={yaw_torque_n_m}, "
            f"depth_cmd_m={depth_cmd_m})"
        )
    c = params._coef
    f_n = min(max(thrust_n, -params.max_reverse_thrust_n), params.max_thrust_n)
    tau = yaw_torque_n_m
    ce, cn = current_east_m_s, current_north_m_s
    n_sub = int(math.ceil(dt_s / params.max_substep_s - 1e-9))
    if n_sub < 1:
        n_sub = 1
    h = dt_s / n_sub
    h2 = 0.5 * h
    h6 = h / 6.0
    x, y, th = state.east_m, state.north_m, state.theta_rad
    u, v, r = state.u_m_s, state.v_m_s, state.r_rad_s
    nu_dot0: tuple[float, float, float] | None = None
    for _ in range(n_sub):
        k1 = _deriv(th, u, v, r, f_n, tau, ce, cn, c)
        if nu_dot0 is None:
            nu_dot0 = (k1[3], k1[4], k1[5])
        k2 = _deriv(th + h2 * k1[2], u + h2 * k1[3], v + h2 * k1[4], r + h2 * k1[5], f_n, tau, ce, cn, c)
        k3 = _deriv(th + h2 * k2[2], u + h2 * k2[3], v + h2 * k2[4], r + h2 * k2[5], f_n, tau, ce, cn, c)
        k4 = _deriv(th + h * k3[2], u + h * k3[3], v + h * k3[4], r + h * k3[5], f_n, tau, ce, cn, c)
        x += h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0])
        y += h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1])
        th += h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2])
        u += h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3])
        v += h6 * (k1[4] + 2.0 * (k2[4] + k3[4]) + k4[4])
        r += h6 * (k1[5] + 2.0 * (k2[5] + k3[5]) + k4[5])
    depth = depth_response_m(state.depth_m, depth_cmd_m, dt_s, params)
    new_state = LauvState(
        east_m=x, north_m=y, theta_rad=_wrap(th), u_m_s=u, v_m_s=v, r_rad_s=r, depth_m=depth
    )
    assert nu_dot0 is not None
    return new_state, nu_dot0
