"""The posterior Cramer-Rao bound along a track (autopilot/crlb.py).

The references are computed independently here: dead reckoning by P = F P F' + Q with F from
finite differences of the Euler step, Tichavsky's information recursion with explicit inverses,
closed forms for random walks on a straight track, and the steady state of the continuous
Riccati equation of a double integrator for the across-contour direction of a planar slope.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from autopilot.crlb import CrlbParams, CrlbTrack, posterior_crlb
from mission.bathymetry import BathymetryMap
from mission.geodesy import Georeference

GEOREF = Georeference.local_tangent(41.15, -8.75)

# Table 1 of the paper at 50 Hz as densities (per-sample sigma * sqrt(0.02 s)), the filter's
# default initial spread, and a 0.5 m sigma_w split between sonar and map.
BASE = CrlbParams(
    accel_density_m_s2_rthz=0.001 * math.sqrt(0.02),
    gyro_density_rad_s_rthz=0.1 * math.sqrt(0.02),
    position_density_m_rthz=0.0,
    sonar_sigma_m=0.3,
    map_sigma_m=0.4,
    init_sigma_east_m=1.0,
    init_sigma_north_m=1.0,
    init_sigma_theta_rad=0.02,
    init_sigma_u_m_s=0.05,
    init_sigma_v_m_s=0.02,
)


def grid_map(depth_fn, *, size_m: float, cell_m: float, origin_m: float = 0.0) -> BathymetryMap:
    nodes = origin_m + np.arange(int(round(size_m / cell_m)) + 1) * cell_m
    east, north = np.meshgrid(nodes, nodes)
    return BathymetryMap(
        depth_m=depth_fn(east, north), cell_m=cell_m, georef=GEOREF, east0_m=origin_m, north0_m=origin_m
    )


def flat_map(size_m: float = 400.0) -> BathymetryMap:
    return grid_map(lambda e, n: np.full(e.shape, 30.0), size_m=size_m, cell_m=2.0)


def rugged_map(size_m: float = 400.0) -> BathymetryMap:
    def depth(e, n):
        return (
            30.0
            + 3.0 * np.sin(2 * np.pi * e / 47.0) * np.cos(2 * np.pi * n / 31.0)
            + 2.0 * np.sin(2 * np.pi * (e + 0.6 * n) / 23.0)
            + 1.0 * np.cos(2 * np.pi * (0.4 * e - n) / 13.0)
        )

    return grid_map(depth, size_m=size_m, cell_m=1.0)


def straight_track(*, duration_s: float, dt_s: float, speed_m_s: float, heading_rad: float, start=(50.0, 50.0)):
    t = np.arange(int(round(duration_s / dt_s)) + 1) * dt_s
    k = t.size
    return dict(
        time_s=t,
        east_m=start[0] + speed_m_s * math.cos(heading_rad) * t,
        north_m=start[1] + speed_m_s * math.sin(heading_rad) * t,
        theta_rad=np.full(k, heading_rad),
        u_m_s=np.full(k, speed_m_s),
        v_m_s=np.zeros(k),
    )


def arc_track(
    *, duration_s: float, dt_s: float, speed_m_s=1.5, sway_m_s=0.1, yaw_rate_rad_s=0.02, start=(150.0, 120.0)
):
    """A circular arc defined in continuous time (so that two sample times fly the same path)."""
    t = np.arange(int(round(duration_s / dt_s)) + 1) * dt_s
    th = 0.4 + yaw_rate_rad_s * t
    # Velocity in the map frame rotates with theta; integrate analytically.
    ground = math.hypot(speed_m_s, sway_m_s)
    phase = math.atan2(sway_m_s, speed_m_s)
    r = ground / yaw_rate_rad_s
    east = start[0] + r * (np.sin(th + phase) - math.sin(0.4 + phase))
    north = start[1] - r * (np.cos(th + phase) - math.cos(0.4 + phase))
    k = t.size
    return dict(
        time_s=t, east_m=east, north_m=north, theta_rad=th, u_m_s=np.full(k, speed_m_s), v_m_s=np.full(k, sway_m_s)
    )


def euler_step(x, dt):
    """The filter's motion model without noise (autopilot/localizer.py predict), written anew."""
    e, n, th, u, v = x
    return np.array([e + dt * (u * np.cos(th) - v * np.sin(th)), n + dt * (u * np.sin(th) + v * np.cos(th)), th, u, v])


def numeric_jacobian(x, dt, h=1e-30):
    """Complex-step derivative of euler_step (Squire & Trapp 1998): no subtractive cancellation,
    so it is exact to rounding and independent of how crlb.py writes F down."""
    jac = np.empty((5, 5))
    for j in range(5):
        z = np.array(x, dtype=complex)
        z[j] += 1j * h
        jac[:, j] = euler_step(z, dt).imag / h
    return jac


def q_matrix(params: CrlbParams, dt):
    pos, acc, gyro = params.position_density_m_rthz, params.accel_density_m_s2_rthz, params.gyro_density_rad_s_rthz
    return np.diag([pos**2, pos**2, gyro**2, acc**2, acc**2]) * dt


def p0_matrix(params: CrlbParams):
    return np.diag(
        [
            params.init_sigma_east_m**2,
            params.init_sigma_north_m**2,
            params.init_sigma_theta_rad**2,
            params.init_sigma_u_m_s**2,
            params.init_sigma_v_m_s**2,
        ]
    )


def states(track):
    return np.stack([track[k] for k in ("east_m", "north_m", "theta_rad", "u_m_s", "v_m_s")], axis=1)


def run(track, bathymetry, params=BASE, **kw) -> CrlbTrack:
    return posterior_crlb(
        track["time_s"], track["east_m"], track["north_m"], track["theta_rad"], track["u_m_s"], track["v_m_s"],
        bathymetry, params, **kw,
    )


def along_cross(cov_en, heading_rad):
    a = np.array([math.cos(heading_rad), math.sin(heading_rad)])
    c = np.array([-math.sin(heading_rad), math.cos(heading_rad)])
    return np.einsum("i,kij,j->k", a, cov_en, a), np.einsum("i,kij,j->k", c, cov_en, c)


# --- 1. flat floor = dead reckoning ---------------------------------------------------------------
def test_flat_floor_is_dead_reckoning_propagated_by_f_p_f_plus_q():
    params = dataclasses.replace(BASE, position_density_m_rthz=0.01, gyro_density_rad_s_rthz=0.02)
    track = arc_track(duration_s=60.0, dt_s=0.05)
    x = states(track)
    p = p0_matrix(params)
    expected = [p]
    for k in range(1, x.shape[0]):
        dt = track["time_s"][k] - track["time_s"][k - 1]
        f = numeric_jacobian(x[k - 1], dt)
        p = f @ p @ f.T + q_matrix(params, dt)
        expected.append(p)
    expected = np.array(expected)
    out = run(track, flat_map(), params)
    np.testing.assert_allclose(out.state_covariance, expected, rtol=1e-7, atol=1e-12)
    assert out.ping_used[1:].all()  # every ping counted, with a zero gradient: no information
    assert np.all(np.diff(out.position_sigma_m) > 0)
    assert out.position_sigma_m[-1] > 3 * out.position_sigma_m[0]


def test_straight_track_heading_random_walk_matches_the_closed_form():
    """Only gyro noise, exact prior: cross-track variance u^2 q_g^2 dt^3 sum m^2 ~ u^2 q_g^2 t^3 / 3."""
    u, q_g, dt, heading = 1.5, 0.02, 0.1, 0.5
    params = dataclasses.replace(
        BASE,
        accel_density_m_s2_rthz=0.0,
        gyro_density_rad_s_rthz=q_g,
        init_sigma_east_m=0.0,
        init_sigma_north_m=0.0,
        init_sigma_theta_rad=0.0,
        init_sigma_u_m_s=0.0,
        init_sigma_v_m_s=0.0,
    )
    track = straight_track(duration_s=60.0, dt_s=dt, speed_m_s=u, heading_rad=heading)
    out = run(track, flat_map(), params)
    along, cross = along_cross(out.covariance_en_m2, heading)
    n = np.arange(track["time_s"].size)
    # The Euler sum exactly (heading error after j steps has variance q_g^2 dt j).
    discrete = u**2 * q_g**2 * dt**3 * (n - 1) * n * (2 * n - 1) / 6
    np.testing.assert_allclose(cross[1:], discrete[1:], rtol=1e-9)
    t = track["time_s"][-1]
    continuous = u**2 * q_g**2 * t**3 / 3
    # Discretisation error of the sum is 3 / (2 n) = 0.25 % at n = 600: tolerance 1 %.
    assert cross[-1] == pytest.approx(continuous, rel=0.01)
    # To first order a heading error moves the vehicle across the track only.
    np.testing.assert_allclose(along, 0.0, atol=1e-12)


def test_straight_track_all_noise_terms_match_the_closed_form():
    """Along: s_e^2 + s_u^2 t^2 + (a^2 t^3)/3 + p^2 t; cross adds heading terms (u t s_th)^2, u^2 g^2 t^3/3."""
    u, dt, heading = 1.5, 0.05, -2.0
    params = dataclasses.replace(
        BASE, accel_density_m_s2_rthz=0.01, gyro_density_rad_s_rthz=0.01, position_density_m_rthz=0.02
    )
    track = straight_track(duration_s=120.0, dt_s=dt, speed_m_s=u, heading_rad=heading, start=(350.0, 350.0))
    out = run(track, flat_map(), params)
    along, cross = along_cross(out.covariance_en_m2, heading)
    p = params
    t = track["time_s"]
    a2, g2, p2 = p.accel_density_m_s2_rthz**2, p.gyro_density_rad_s_rthz**2, p.position_density_m_rthz**2
    along_ref = p.init_sigma_east_m**2 + (p.init_sigma_u_m_s * t) ** 2 + a2 * t**3 / 3 + p2 * t
    # The prior is isotropic in position (1 m both axes), so it projects unchanged.
    cross_ref = (
        p.init_sigma_north_m**2
        + (u * t * p.init_sigma_theta_rad) ** 2
        + (p.init_sigma_v_m_s * t) ** 2
        + (a2 + u**2 * g2) * t**3 / 3
        + p2 * t
    )
    late = t >= 30.0  # the t^3 terms carry O(1/n) discretisation error; 1 % from 30 s on
    np.testing.assert_allclose(along[late], along_ref[late], rtol=0.01)
    np.testing.assert_allclose(cross[late], cross_ref[late], rtol=0.01)
    assert np.all(np.diff(along) > 0) and np.all(np.diff(cross) > 0)


# --- 2. planar slope: rank-one information --------------------------------------------------------
SLOPE = 0.05  # m/m, depth rising northwards


def test_planar_slope_bounds_across_contour_only():
    u, dt = 1.5, 0.1
    slope = grid_map(lambda e, n: 30.0 + SLOPE * n, size_m=600.0, cell_m=5.0)
    track = straight_track(duration_s=300.0, dt_s=dt, speed_m_s=u, heading_rad=0.0)  # along the contour
    on_slope = run(track, slope)
    on_flat = run(track, flat_map(600.0))
    assert on_slope.ping_used[1:].all()
    # East (along-contour) is decoupled from north on this track: exactly the flat-floor growth.
    np.testing.assert_allclose(on_slope.covariance_en_m2[:, 0, 0], on_flat.covariance_en_m2[:, 0, 0], rtol=1e-9)
    assert on_slope.covariance_en_m2[-1, 0, 0] > 10 * on_slope.covariance_en_m2[0, 0, 0]
    # North: across-contour position of a double integrator (north'' = u w_g + w_a) observed with
    # R dt / grad^2 per second; the continuous Riccati steady state is sqrt(2) Qc^1/4 Rc^3/4.
    qc = (u * BASE.gyro_density_rad_s_rthz) ** 2 + BASE.accel_density_m_s2_rthz**2
    rc = BASE.base_measurement_variance_m2 * dt / SLOPE**2
    steady = math.sqrt(2.0) * qc**0.25 * rc**0.75
    north = on_slope.covariance_en_m2[:, 1, 1]
    late = track["time_s"] >= 150.0  # ten time constants (rc/qc)^(1/4) ~ 12 s in
    np.testing.assert_allclose(north[late], steady, rtol=0.05)
    assert north[-1] < 0.05 * on_flat.covariance_en_m2[-1, 1, 1]


def test_planar_slope_without_process_noise_averages_pings():
    """Known heading and velocity, no noise: north variance 1 / (1/s_n^2 + n grad^2 / R)."""
    params = dataclasses.replace(
        BASE, accel_density_m_s2_rthz=0.0, gyro_density_rad_s_rthz=0.0, init_sigma_theta_rad=0.0,
        init_sigma_u_m_s=0.0, init_sigma_v_m_s=0.0,
    )
    slope = grid_map(lambda e, n: 30.0 + SLOPE * n, size_m=300.0, cell_m=5.0)
    track = straight_track(duration_s=100.0, dt_s=0.1, speed_m_s=1.5, heading_rad=0.0)
    out = run(track, slope, params)
    n = np.arange(track["time_s"].size)
    expected = 1.0 / (1.0 / params.init_sigma_north_m**2 + n * SLOPE**2 / params.base_measurement_variance_m2)
    np.testing.assert_allclose(out.covariance_en_m2[:, 1, 1], expected, rtol=1e-9)
    # O(sigma_w / grad / sqrt(n)): 1000 pings alone give 0.5 m / 0.05 / sqrt(1000) = 0.316 m; the
    # 1 m prior adds 1 m^-2 to their 10 m^-2, so sigma = sqrt(1 / 11) = 0.3015 m.
    assert math.sqrt(out.covariance_en_m2[-1, 1, 1]) == pytest.approx(math.sqrt(1 / 11), rel=1e-9)
    np.testing.assert_allclose(out.covariance_en_m2[:, 0, 0], params.init_sigma_east_m**2, rtol=1e-12)


def test_rotated_slope_gives_the_same_bound_in_contour_coordinates():
    """Rotating map gradient and track together changes nothing (catches sign errors in F)."""
    phi = 0.7  # direction of the gradient
    grad = SLOPE * np.array([math.cos(phi), math.sin(phi)])
    slope = grid_map(lambda e, n: 60.0 + grad[0] * e + grad[1] * n, size_m=600.0, cell_m=5.0)
    along_contour = phi + math.pi / 2
    rotated_track = straight_track(
        duration_s=200.0, dt_s=0.1, speed_m_s=1.5, heading_rad=along_contour, start=(400.0, 100.0)
    )
    rotated = run(rotated_track, slope)
    axis_map = grid_map(lambda e, n: 30.0 + SLOPE * n, size_m=600.0, cell_m=5.0)
    axis = run(straight_track(duration_s=200.0, dt_s=0.1, speed_m_s=1.5, heading_rad=0.0), axis_map)
    along, across = along_cross(rotated.covariance_en_m2, along_contour)
    # The prior is isotropic in position, so the two problems are the same up to a rotation.
    np.testing.assert_allclose(along, axis.covariance_en_m2[:, 0, 0], rtol=1e-9)
    np.testing.assert_allclose(across, axis.covariance_en_m2[:, 1, 1], rtol=1e-9)


# --- 3. rugged terrain ------------------------------------------------------------------------------
def test_rugged_terrain_bound_is_far_below_dead_reckoning():
    track = arc_track(duration_s=120.0, dt_s=0.1)
    rugged = run(track, rugged_map())
    flat = run(track, flat_map())
    assert rugged.ping_used[1:].all()
    assert rugged.rmse_m < 0.2 * flat.rmse_m
    assert rugged.final_sigma_m < 0.05 * flat.final_sigma_m
    # Information in every direction: both eigenvalues of the final covariance are small.
    assert np.linalg.eigvalsh(rugged.covariance_en_m2[-1]).max() < 0.1


def test_matches_tichavsky_information_recursion():
    """J_{k+1} = D22 - D21 (J_k + D11)^-1 D12 with explicit inverses (Q invertible here)."""
    params = dataclasses.replace(BASE, position_density_m_rthz=0.01, footprint_m=1.0)
    track = arc_track(duration_s=40.0, dt_s=0.1)
    bathymetry = rugged_map()
    out = run(track, bathymetry, params)
    x = states(track)
    j = np.linalg.inv(p0_matrix(params))
    g_e, g_n = bathymetry.depth_gradient_at(x[:, 0], x[:, 1])
    for k in range(1, x.shape[0]):
        dt = track["time_s"][k] - track["time_s"][k - 1]
        f = numeric_jacobian(x[k - 1], dt)
        q_inv = np.linalg.inv(q_matrix(params, dt))
        h = np.array([g_e[k], g_n[k], 0.0, 0.0, 0.0])
        r = params.base_measurement_variance_m2 + (math.hypot(g_e[k], g_n[k]) * params.footprint_m) ** 2
        d11 = f.T @ q_inv @ f
        d12 = -f.T @ q_inv
        d22 = q_inv + np.outer(h, h) / r
        j = d22 - d12.T @ np.linalg.inv(j + d11) @ d12
        if k % 50 == 0 or k == x.shape[0] - 1:
            np.testing.assert_allclose(np.linalg.inv(j), out.state_covariance[k], rtol=1e-6, atol=1e-12)


# --- 4. static vehicle ------------------------------------------------------------------------------
def test_static_vehicle_accumulates_k_g_g_over_r():
    grad = np.array([0.03, -0.04])
    params = dataclasses.replace(
        BASE,
        accel_density_m_s2_rthz=0.0,
        gyro_density_rad_s_rthz=0.0,
        position_density_m_rthz=0.0,
        footprint_m=2.0,
        init_sigma_east_m=2.0,
        init_sigma_north_m=3.0,
        init_sigma_u_m_s=0.0,
        init_sigma_v_m_s=0.0,
    )
    slope = grid_map(lambda e, n: 40.0 + grad[0] * e + grad[1] * n, size_m=100.0, cell_m=1.0)
    k_n = 2001
    track = dict(
        time_s=np.arange(k_n) * 0.1,
        east_m=np.full(k_n, 43.3),
        north_m=np.full(k_n, 57.8),
        theta_rad=np.full(k_n, 1.0),
        u_m_s=np.zeros(k_n),
        v_m_s=np.zeros(k_n),
    )
    out = run(track, slope, params)
    r = 0.3**2 + 0.4**2 + (0.05 * 2.0) ** 2  # |grad| = 0.05: R = 0.26 m^2
    assert r == pytest.approx(0.26)
    j0 = np.diag([1 / 2.0**2, 1 / 3.0**2])
    for k in (0, 1, 10, 100, 1000, 2000):
        expected = j0 + k * np.outer(grad, grad) / r
        np.testing.assert_allclose(np.linalg.inv(out.covariance_en_m2[k]), expected, rtol=1e-9)
    # k = 2000: J = [[0.25 + 6.923, -9.231], [-9.231, 0.111 + 12.308]], det 3.871, trace 19.592,
    # so trace J^-1 = 19.592 / 3.871 = 5.057 and sigma = 2.249 m.
    j_2000 = j0 + 2000 * np.outer(grad, grad) / r
    assert out.position_sigma_m[2000] == pytest.approx(math.sqrt(np.trace(np.linalg.inv(j_2000))), rel=1e-9)
    assert out.position_sigma_m[2000] == pytest.approx(2.2489, abs=1e-3)


# --- 5. sample-time invariance ----------------------------------------------------------------------
@pytest.mark.parametrize("make_track", [straight_track, arc_track], ids=["straight", "arc"])
def test_flat_floor_bound_does_not_depend_on_the_sample_time(make_track):
    params = dataclasses.replace(BASE, accel_density_m_s2_rthz=0.005, position_density_m_rthz=0.01)
    kw = dict(speed_m_s=1.5, heading_rad=0.3) if make_track is straight_track else {}
    fine = run(make_track(duration_s=60.0, dt_s=0.02, **kw), flat_map(), params)
    coarse = run(make_track(duration_s=60.0, dt_s=0.1, **kw), flat_map(), params)
    assert fine.time_s[-1] == pytest.approx(60.0) and coarse.time_s[-1] == pytest.approx(60.0)
    assert coarse.final_sigma_m == pytest.approx(fine.final_sigma_m, rel=0.02)
    np.testing.assert_allclose(coarse.covariance_en_m2[-1], fine.covariance_en_m2[-1], rtol=0.02, atol=1e-3)


# --- map gradient, masks and holes ------------------------------------------------------------------
def test_gradient_is_exact_on_a_plane_and_the_derivative_of_depth_at():
    plane = grid_map(lambda e, n: 20.0 + 0.3 * e - 0.2 * n, size_m=100.0, cell_m=2.5, origin_m=-40.0)
    rng = np.random.default_rng(7)
    e = rng.uniform(-40.0, 60.0, 2000)
    n = rng.uniform(-40.0, 60.0, 2000)
    g_e, g_n = plane.depth_gradient_at(e, n)
    np.testing.assert_allclose(g_e, 0.3, rtol=1e-9)
    np.testing.assert_allclose(g_n, -0.2, rtol=1e-9)
    # On a rough map: central differences of depth_at inside cells (away from cell edges).
    rough = BathymetryMap(
        depth_m=rng.uniform(10.0, 50.0, (20, 30)), cell_m=2.0, georef=GEOREF, east0_m=5.0, north0_m=-3.0
    )
    col = rng.integers(0, 29, 500) + rng.uniform(0.1, 0.9, 500)
    row = rng.integers(0, 19, 500) + rng.uniform(0.1, 0.9, 500)
    e, n = 5.0 + 2.0 * col, -3.0 + 2.0 * row
    g_e, g_n = rough.depth_gradient_at(e, n)
    h = 1e-5
    fd_e = (rough.depth_at(e + h, n) - rough.depth_at(e - h, n)) / (2 * h)
    fd_n = (rough.depth_at(e, n + h) - rough.depth_at(e, n - h)) / (2 * h)
    np.testing.assert_allclose(g_e, fd_e, rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(g_n, fd_n, rtol=1e-5, atol=1e-8)


def test_gradient_is_nan_off_the_map_and_next_to_holes():
    depth = np.full((10, 10), 30.0)
    depth[4, 4] = np.nan
    m = BathymetryMap(depth_m=depth, cell_m=1.0, georef=GEOREF)
    g_e, g_n = m.depth_gradient_at([-0.1, 9.5, 3.5, 4.5, 4.5, 1.0, 9.0], [1.0, 1.0, 3.5, 4.5, 3.5, 1.0, 9.0])
    assert np.isnan(g_e[:5]).all() and np.isnan(g_n[:5]).all()
    np.testing.assert_array_equal(g_e[5:], 0.0)  # flat; the far corner (9, 9) is on the lattice
    np.testing.assert_array_equal(g_n[5:], 0.0)


def test_no_ping_or_a_hole_means_no_information():
    bathymetry = rugged_map()
    track = arc_track(duration_s=60.0, dt_s=0.1)
    k_n = track["time_s"].size
    dead = run(track, flat_map())
    silent = run(track, bathymetry, sonar_valid=np.zeros(k_n, bool))
    np.testing.assert_allclose(silent.state_covariance, dead.state_covariance, rtol=1e-12)
    assert not silent.ping_used.any()
    # A hole over part of the track gives the same bound as masking those pings.
    depth = np.array(bathymetry.depth_m)
    i = k_n // 2
    row, col = bathymetry.nearest_cell(track["east_m"][i], track["north_m"][i])
    depth[int(row) - 8 : int(row) + 9, int(col) - 8 : int(col) + 9] = np.nan
    holed = BathymetryMap(depth_m=depth, cell_m=bathymetry.cell_m, georef=GEOREF)
    with_hole = run(track, holed)
    lost = ~with_hole.ping_used[1:]
    assert 5 < lost.sum() < 200
    mask = np.ones(k_n, bool)
    mask[1:][lost] = False
    masked = run(track, bathymetry, sonar_valid=mask)
    np.testing.assert_allclose(with_hole.state_covariance, masked.state_covariance, rtol=1e-12, atol=1e-15)
    full = run(track, bathymetry)
    assert with_hole.rmse_m > full.rmse_m


def test_track_result_shape_rmse_and_read_only():
    track = arc_track(duration_s=20.0, dt_s=0.1)
    out = run(track, rugged_map())
    k_n = track["time_s"].size
    assert out.position_sigma_m.shape == (k_n,)
    assert out.covariance_en_m2.shape == (k_n, 2, 2)
    assert out.state_covariance.shape == (k_n, 5, 5)
    np.testing.assert_allclose(out.position_sigma_m**2, np.trace(out.covariance_en_m2, axis1=1, axis2=2))
    assert out.rmse_m == pytest.approx(math.sqrt(np.mean(out.position_sigma_m**2)))
    assert out.position_sigma_m[0] == pytest.approx(math.sqrt(2.0))  # the prior: 1 m per axis
    assert not out.ping_used[0] and out.ping_used[1:].all()  # nothing is measured at the fix
    np.testing.assert_array_equal(out.time_s, track["time_s"])
    for a in (out.time_s, out.position_sigma_m, out.covariance_en_m2, out.state_covariance, out.ping_used):
        with pytest.raises(ValueError):
            a[0] = 0
    # A single sample is just the prior.
    single = run({k: v[:1] for k, v in track.items()}, rugged_map())
    assert single.position_sigma_m.tolist() == [pytest.approx(math.sqrt(2.0))]


# --- 6. bad input -----------------------------------------------------------------------------------
def test_bad_track_input_raises_a_clear_value_error():
    track = arc_track(duration_s=5.0, dt_s=0.1)
    m = flat_map()
    with pytest.raises(ValueError, match="north_m has 50 samples but time_s has 51"):
        run({**track, "north_m": track["north_m"][:-1]}, m)
    t = track["time_s"].copy()
    t[10] = t[9]
    with pytest.raises(ValueError, match=r"strictly increasing: time_s\[10\]"):
        run({**track, "time_s": t}, m)
    with pytest.raises(ValueError, match="strictly increasing"):
        run({**track, "time_s": track["time_s"][::-1].copy()}, m)
    bad = track["theta_rad"].copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="theta_rad must be finite"):
        run({**track, "theta_rad": bad}, m)
    with pytest.raises(ValueError, match="u_m_s must be a 1-D array"):
        run({**track, "u_m_s": track["u_m_s"][:, None]}, m)
    with pytest.raises(ValueError, match="time_s is empty"):
        run({k: v[:0] for k, v in track.items()}, m)
    with pytest.raises(ValueError, match="sonar_valid has shape"):
        run(track, m, sonar_valid=np.ones(3, bool))
    with pytest.raises(ValueError, match="sonar_valid must be a bool array"):
        run(track, m, sonar_valid=np.ones(track["time_s"].size))
    with pytest.raises(TypeError, match="bathymetry"):
        run(track, m.depth_m)
    with pytest.raises(TypeError, match="params"):
        run(track, m, params=dataclasses.asdict(BASE))


@pytest.mark.parametrize(
    "field, value",
    [
        ("accel_density_m_s2_rthz", -1e-3),
        ("gyro_density_rad_s_rthz", math.nan),
        ("position_density_m_rthz", math.inf),
        ("sonar_sigma_m", -0.1),
        ("map_sigma_m", "0.5"),
        ("footprint_m", True),
        ("init_sigma_east_m", -1.0),
        ("init_sigma_theta_rad", math.nan),
        ("init_sigma_v_m_s", -0.01),
    ],
)
def test_bad_params_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(BASE, **{field: value})


def test_measurement_variance_must_be_positive():
    with pytest.raises(ValueError, match="sonar_sigma_m and map_sigma_m"):
        dataclasses.replace(BASE, sonar_sigma_m=0.0, map_sigma_m=0.0)
    assert dataclasses.replace(BASE, sonar_sigma_m=0.0).base_measurement_variance_m2 == pytest.approx(0.16)
