"""Survey maps in the autopilot: the flight profile's parameter defaults and rest calibration, the
compass underwater, and a diverged filter detected and acted on (FS_NAV_ACTION).

Sans-I/O, as tests/test_autopilot_navigator.py: lauv-sim's lockstep machine and the autopilot's
navigator frame by frame through the real HIL codec, here at the survey profile's 10 Hz on a
rugged synthetic "file" map (source "", 5 m cells: profile kind "survey"). The last test runs the
same loop through the service itself (AutopilotService, no sockets) for the wiring: mode, SYS_STATUS,
STATUSTEXT, the Zenoh health message and LOCAL_POSITION_NED_COV.

A "wrong start" is the live filter reset 100 m east of where it believes the vehicle is, once the
vehicle is under water (no GPS to correct it): a consistent-looking but wrong belief. Seeded; the
detection takes 2.6-3.1 s on seeds 0-5 of this map, the re-spreads come every FS_NAV_RESPREAD.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from scipy.ndimage import gaussian_filter

from autopilot.core import filter_params_for, terrain_nav_filter_params
from autopilot.service import telemetry, tuning
from autopilot.service.commander import Mode
from autopilot.service.navigator import Navigator
from autopilot.service.params import ParamTable
from autopilot.service.sim_link import FrameKind, SimSession
from mission.bathymetry import BathymetryMap
from mission.flight_profile import imu_noise_scale, profile_for, profile_kind
from mission.geodesy import Georeference
from mission.maps import load_map
from mission import hil_codec
from sim_vehicle.dynamics import LauvState
from sim_vehicle.lockstep import FrameSimulator, LockstepMachine, SimConfig
from sim_vehicle.sensors import ImuNoise

DT_USEC = 100_000  # the survey profile's 10 Hz
GEOREF = Georeference.local_tangent(41.15, -8.75)
START_EN_M = (500.0, 500.0)
GOAL_EN_M = (800.0, 600.0)
WRONG_START_M = 100.0
CRITICAL, WARNING = mavlink.MAV_SEVERITY_CRITICAL, mavlink.MAV_SEVERITY_WARNING
DIVERGED_RE = re.compile(r"^Navigation diverged: innovation test failed \(NIS (\d+\.\d) > (\d+\.\d)\)$")
RESPREAD_RE = re.compile(r"^Navigation: re-spread the particle cloud \(sigma (\d+) m\)$")


def rugged_map(seed: int, *, name: str = "rugged", n: int = 200, cell_m: float = 5.0) -> BathymetryMap:
    """A 1 km survey grid, 60 m deep with 5 m (1 sigma) of relief correlated over ~2 cells: a
    seafloor on which 100 m of position error changes the depth by metres."""
    field = gaussian_filter(np.random.default_rng(seed).standard_normal((n, n)), 2.0, mode="wrap")
    return BathymetryMap(depth_m=60.0 + 5.0 * field / field.std(), cell_m=cell_m, georef=GEOREF, name=name, source="")


RUGGED = rugged_map(2)


def reset_off(pf, est, offset_east_m: float = WRONG_START_M) -> None:
    """Reset a filter offset_east_m east of its estimate: speed and biases kept, a tight cloud as
    after a surface fix (a consistent-looking but wrong belief)."""
    pf.reset(est.east_m + offset_east_m, est.north_m, est.theta_rad, u_m_s=est.u_m_s, v_m_s=est.v_m_s,
             sigma_east_m=1.0, sigma_north_m=1.0,
             accel_bias_m_s2=(est.accel_bias_u_m_s2, est.accel_bias_v_m_s2), gyro_bias_rad_s=est.gyro_bias_rad_s,
             sigma_accel_bias_m_s2=1e-4, sigma_gyro_bias_rad_s=1e-3)


class SurveyLoop:
    """lauv-sim's lockstep machine and the navigator at 10 Hz; does what the service does with a
    surface request (FS_NAV_ACTION 1): mode SURFACE, goal dropped, decide again."""

    def __init__(self, bathymetry: BathymetryMap, seed: int, *, overrides=None, world=None) -> None:
        self.map = bathymetry
        scale = imu_noise_scale(DT_USEC / 1e6)  # Table 1 per-sample sigmas at 10 Hz, as lauv-sim --dt
        start = LauvState(east_m=START_EN_M[0], north_m=START_EN_M[1], theta_rad=0.0, u_m_s=0.0, v_m_s=0.0,
                          r_rad_s=0.0, depth_m=0.0)
        self.machine = LockstepMachine(FrameSimulator(SimConfig(
            bathymetry=bathymetry, initial_state=start, seed=seed, dt_usec=DT_USEC, world=world,
            imu=ImuNoise(accel_sigma_m_s2=0.001 * scale, gyro_sigma_rad_s=0.1 * scale))))
        self.params = ParamTable(tuning.param_specs(bathymetry), validate=tuning.validator(bathymetry),
                                 overrides=overrides)
        self.nav = Navigator(bathymetry, self.params, np.random.default_rng(seed + 100))
        self.session = SimSession(sysid=1, lockstep=True)
        self.parser = hil_codec.new_parser()
        self.cmd = self.nav.command
        self.t_us = 0
        self.truth = None
        self.mode, self.armed = Mode.MANUAL, False
        self.notices: list[tuple[float, int, str]] = []  # (sim time, severity, text)
        self.compass_frames = 0  # frames under water that carried a compass heading

    @property
    def t(self) -> float:
        return self.t_us / 1e6

    def step(self) -> None:
        data = self.session.command(self.cmd, time_usec=self.t_us)
        msg = hil_codec.parse_datagram(self.parser, data).messages[0]
        cmd, counter, _ = hil_codec.decode_actuator_command(msg)
        rx = self.session.receive(self.machine.on_command(cmd, counter).datagram)
        assert rx.kind is FrameKind.NEW
        self.truth = hil_codec.decode_sensor_frame(rx.messages, georef=self.map).truth  # for the checks only
        self.t_us = rx.time_usec
        if rx.sample.gps is None and math.isfinite(rx.compass_theta_rad):
            self.compass_frames += 1
        self.cmd = self.nav.on_frame(rx.sample, rx.compass_theta_rad, mode=self.mode, armed=self.armed,
                                     manual=None, wall_time_s=self.t)
        self.notices += [(self.t, sev, text) for sev, text in self.nav.drain_notices()]
        request = self.nav.take_surface_request()
        if request is not None:  # what AutopilotService._failsafe_surface does
            self.notices.append((self.t, CRITICAL, request))
            self.mode = Mode.SURFACE
            self.nav.clear_goal()
            self.cmd = self.nav.redecide(mode=self.mode, armed=self.armed, manual=None, wall_time_s=self.t)

    def run_s(self, seconds: float) -> None:
        for _ in range(int(round(seconds * 1e6 / DT_USEC))):
            self.step()

    def rest_arm_and_dive(self, dive_s: float) -> None:
        """The profile's rest calibration at the surface, then GUIDED to GOAL_EN_M for dive_s."""
        self.run_s(profile_for(self.map).calibration_s + 0.5)
        assert self.nav.prearm_problem() is None
        self.armed, self.mode = True, Mode.GUIDED
        self.nav.set_goal(*GOAL_EN_M, None)
        self.cmd = self.nav.redecide(mode=self.mode, armed=self.armed, manual=None, wall_time_s=self.t)
        self.run_s(dive_s)

    def wrong_start(self) -> float:
        """The live filter reset WRONG_START_M east of its estimate (:func:`reset_off`), under
        water; returns the simulation time it happened."""
        assert self.truth.depth_m > 2.0, "must be under water (no GPS)"
        reset_off(self.nav.filter, self.nav.estimate)
        self.step()  # the navigator's cached estimate is of the cloud before the reset until its next frame
        return self.t

    def error_m(self) -> float:
        est = self.nav.estimate
        return math.hypot(est.east_m - self.truth.east_m, est.north_m - self.truth.north_m)

    def texts(self, since_s: float = -math.inf, severity: int | None = None) -> list[tuple[float, str]]:
        return [(t, x) for t, s, x in self.notices if t >= since_s and (severity is None or s == severity)]


# --- (d) per-map defaults -------------------------------------------------------------------------
def test_survey_map_parameter_defaults_are_the_profiles_filter():
    depth = 40.0 + np.add.outer(np.sin(np.arange(60) / 5.0), np.cos(np.arange(80) / 7.0))
    survey = BathymetryMap(depth_m=depth, cell_m=10.0, georef=GEOREF, name="harbour", source="")
    assert profile_kind(survey) == "survey"
    profile = profile_for(survey)
    table = ParamTable(tuning.param_specs(survey), validate=tuning.validator(survey))
    assert table["PF_PARTICLES"] == profile.particles >= 5000 and table["PF_RESAMPLE_PER"] == 0
    assert table["PF_ESS_FRAC"] == 0.5 and table["PF_BIAS_EST"] == 1
    assert table["PF_MAP_SIGMA"] == pytest.approx(profile.map_sigma_m, rel=1e-6) and profile.map_sigma_m > 0
    assert table["PF_MAP_CORR"] == pytest.approx(profile.map_error_length_cells * 10.0)
    assert table["PF_COMPASS_SIG"] == pytest.approx(profile.compass_sigma_deg) and profile.compass_sigma_deg > 0
    assert table["PF_SONAR_SIGMA"] == pytest.approx(profile.sonar_sigma_m, rel=1e-6)
    pf = tuning.autopilot_config(table.values(), survey).filter
    # The defaults build exactly the profile's filter (not a float32 neighbour of it) ...
    assert pf == filter_params_for(profile, survey)
    assert pf.n_particles == profile.particles and pf.resample_period is None and pf.ess_threshold_fraction == 0.5
    assert pf.map_sigma_m > 0 and pf.map_error_length_m == 20.0 and pf.compass_sigma_rad == pytest.approx(
        math.radians(profile.compass_sigma_deg))
    # ... and a set value overrides only itself: the survey's unexposed settings stay.
    assert table.set("PF_MAP_SIGMA", 0.6).accepted and table.set("PF_COMPASS_SIG", 0.0).accepted
    changed = tuning.autopilot_config(table.values(), survey).filter
    assert changed.map_sigma_m == pytest.approx(0.6) and changed.compass_sigma_rad == 0.0
    assert changed.accel_noise_density_m_s2_rthz == pf.accel_noise_density_m_s2_rthz
    assert changed.not_localised_spread_m == pf.not_localised_spread_m == 30.0
    assert table.set("PF_PARTICLES", 100_000).accepted and not table.set("PF_PARTICLES", 100_001).accepted
    # The navigator flies the table's filter.
    nav = Navigator(survey, table, np.random.default_rng(0))
    assert nav.calibration_s == profile.calibration_s == 120.0
    new = {s.name: s for s in table.specs if s.name in ("PF_MAP_SIGMA", "PF_MAP_CORR", "PF_COMPASS_SIG",
                                                       "FS_NAV_ACTION", "FS_NAV_RESPREAD")}
    assert len(new) == 5 and all(len(name) <= 16 for name in new)
    assert {new[n].takes_effect for n in ("PF_MAP_SIGMA", "PF_MAP_CORR", "PF_COMPASS_SIG")} == {tuning.AT_SURFACE}
    assert new["FS_NAV_ACTION"].kind is tuning.INT and new["FS_NAV_RESPREAD"].kind is tuning.REAL
    assert table["FS_NAV_ACTION"] == 0 and table["FS_NAV_RESPREAD"] == 30.0


def test_toy_map_filter_is_unchanged():
    toy = load_map("toy")
    table = ParamTable(tuning.param_specs(toy), validate=tuning.validator(toy))
    pf = tuning.autopilot_config(table.values(), toy).filter
    assert pf == terrain_nav_filter_params() == tuning.autopilot_config(table.values()).filter
    assert pf.n_particles == 200 and pf.resample_period == 130 and pf.map_sigma_m == 0 and pf.compass_sigma_rad == 0
    assert (table["PF_MAP_SIGMA"], table["PF_MAP_CORR"], table["PF_COMPASS_SIG"]) == (0.0, 0.0, 0.0)


# --- rest calibration and the compass -----------------------------------------------------------------
def test_survey_rest_calibration_gates_arming_and_the_compass_is_fused_under_water():
    loop = SurveyLoop(RUGGED, seed=3, overrides={"PF_PARTICLES": 500})
    loop.run_s(1.0)
    assert loop.nav.prearm_problem() == "IMU calibrating (1/120 s)"
    loop.run_s(60.0)
    assert loop.nav.prearm_problem() == "IMU calibrating (61/120 s)"
    assert not loop.nav.idle()  # simulation time must go on (lockstep would hold it once idle)
    loop.run_s(58.5)  # 119.5 s, of which 119.4 s of rest fixes
    assert loop.nav.prearm_problem().startswith("IMU calibrating") and not loop.nav.surface_fix_complete
    loop.run_s(0.7)
    assert loop.nav.prearm_problem() is None and loop.nav.surface_fix_complete and loop.nav.idle()
    assert loop.nav.filter.params.compass_sigma_rad > 0 and loop.nav.filter.n_particles == 500
    # A dive with the compass in every frame, fused: the cloud's heading spread stays at the
    # compass's sigma (without it, the gyro's random walk: about twice that here, in trials).
    compass_sigma = loop.nav.filter.params.compass_sigma_rad
    loop.armed, loop.mode = True, Mode.GUIDED
    loop.nav.set_goal(*GOAL_EN_M, None)
    loop.run_s(20.0)
    spreads = []
    for _ in range(80):
        loop.run_s(1.0)
        spreads.append(loop.nav.estimate.theta_sigma_rad)
    assert loop.truth.depth_m > 15.0 and loop.compass_frames > 900
    assert np.mean(spreads) < 1.25 * compass_sigma, (np.mean(spreads), compass_sigma)
    est = loop.nav.estimate
    assert abs(math.remainder(est.theta_rad - loop.truth.theta_rad, 2 * math.pi)) < math.radians(5)
    assert est.localised and not est.diverged and loop.error_m() < 3.0
    assert not loop.texts(severity=CRITICAL)


# --- (a) a wrong start is flagged ---------------------------------------------------------------------
def test_wrong_start_100_m_off_is_flagged_within_10_s():
    loop = SurveyLoop(RUGGED, seed=0)  # the survey profile's 5000 particles
    loop.rest_arm_and_dive(15.0)
    assert loop.nav.estimate.localised and loop.error_m() < 3.0
    assert not loop.texts(severity=CRITICAL), "no alarm while the filter is right"
    t0 = loop.wrong_start()
    flagged_s = episode = None
    track = []
    while loop.t < t0 + 10.0:
        loop.step()
        track.append((loop.truth.east_m, loop.truth.north_m))
        if flagged_s is None and loop.nav.divergence is not None:
            flagged_s, episode = loop.t, loop.nav.divergence
            est = loop.nav.estimate
            # Its localised flag (which SYS_STATUS AHRS and the position bits follow) is down
            # (the innovation test failed), and arming would be refused.
            assert not est.localised  # diverged, or re-spread wide in the same frame
            assert loop.nav.prearm_problem().startswith("navigation diverged: innovation test failed")
            assert loop.error_m() > 50.0
    # The premise: 100 m east, this seafloor is metres different from under the vehicle.
    east, north = np.array(track).T
    assert np.sqrt(np.mean((RUGGED.depth_at(east, north) - RUGGED.depth_at(east + WRONG_START_M, north)) ** 2)) > 2.0
    assert flagged_s is not None and flagged_s - t0 <= 10.0, "not flagged within 10 s"
    critical = loop.texts(t0, CRITICAL)
    match = DIVERGED_RE.match(critical[0][1])
    assert match and critical[0][0] == flagged_s and float(match.group(1)) > float(match.group(2))
    # FS_NAV_ACTION 0 (default): re-spread, by max(3 x the spread before, 5 cells), once the
    # test also fails at the stricter action level -- within the same 10 s here.
    respreads = [(t, x) for t, x in loop.texts(t0, WARNING) if RESPREAD_RE.match(x)]
    assert respreads and flagged_s <= respreads[0][0] <= t0 + 10.0 and loop.nav.filter.n_respreads >= 1
    assert 0.0 < episode.spread_before_m < 5.0  # the spread of the (wrong) tight cloud
    expected = max(3.0 * episode.spread_before_m, 5.0 * RUGGED.cell_m)
    assert int(RESPREAD_RE.match(respreads[0][1]).group(1)) == round(expected)


# --- (b) FS_NAV_ACTION 0: at most one re-spread per FS_NAV_RESPREAD ------------------------------------
def test_respread_at_most_once_per_period_while_the_filter_stays_inconsistent():
    # The seafloor is 20 m deeper than the map says (a wrong chart datum): no place on the map
    # explains the pings, so the filter fails its test again as soon as it has the pings to.
    period_s = 10.0
    deeper = BathymetryMap(depth_m=RUGGED.depth_m + 20.0, cell_m=RUGGED.cell_m, georef=GEOREF, name="deeper")
    loop = SurveyLoop(RUGGED, seed=1, overrides={"PF_PARTICLES": 1000, "FS_NAV_RESPREAD": period_s}, world=deeper)
    loop.rest_arm_and_dive(0.0)
    t0 = loop.t
    held = 0  # frames where the filter failed the test but the period held the re-spread back
    episodes = 0
    last_respread = -math.inf
    before = loop.nav.filter.n_respreads
    previous = None
    seen = len(loop.notices)
    while loop.t < t0 + 60.0:
        loop.step()
        ep = loop.nav.divergence
        episodes += ep is not None and previous is None
        previous = ep
        if any(RESPREAD_RE.match(x) for _, _, x in loop.notices[seen:]):
            last_respread = loop.t
        elif ep is not None and loop.nav.estimate.diverged and loop.t - last_respread < period_s:
            held += 1
        seen = len(loop.notices)
    times = [t for t, x in loop.texts(t0) if RESPREAD_RE.match(x)]
    # Never sooner than the period; the first one as soon as it allows (to the 0.2 s the watch
    # runs at). Later ones wait for the innovation window to fill again after each re-spread
    # (the wider cloud predicts a wider spread of ranges, so the test needs a few seconds).
    assert len(times) >= 4, times
    assert all(b - a >= period_s - 1e-6 for a, b in zip(times, times[1:])), times
    assert times[1] - times[0] <= period_s + 0.5, times
    assert loop.nav.filter.n_respreads - before == len(times)
    assert held > 0, "the period never had to hold a re-spread back"
    # One CRITICAL per episode, not one per failed test.
    assert len([x for _, x in loop.texts(t0, CRITICAL) if x.startswith("Navigation diverged")]) == episodes >= 1


# --- (c) FS_NAV_ACTION 1: surface for a GPS fix ----------------------------------------------------
def test_surface_action_surfaces_and_the_fix_recovers():
    loop = SurveyLoop(RUGGED, seed=2, overrides={"PF_PARTICLES": 1000, "FS_NAV_ACTION": tuning.FS_NAV_SURFACE})
    loop.rest_arm_and_dive(15.0)
    t0 = loop.wrong_start()
    while loop.mode is not Mode.SURFACE and loop.t < t0 + 10.0:
        loop.step()
    assert loop.mode is Mode.SURFACE, "no surfacing within 10 s"
    texts = [x for _, x in loop.texts(t0, CRITICAL)]
    assert DIVERGED_RE.match(texts[0]) and texts[1] == "Failsafe: navigation diverged, surfacing"
    assert loop.nav.goal is None and loop.cmd.depth_cmd_m == 0.0 and loop.cmd.thrust_n == 0.0
    assert loop.nav.divergence.surfacing
    while loop.truth.depth_m > 0.3 and loop.t < t0 + 60.0:
        loop.step()
    assert loop.truth.depth_m <= 0.3, "did not surface"
    loop.run_s(2.0)  # the first fixes reset the filter, whatever its spread
    assert loop.error_m() < 5.0
    loop.run_s(4.0)
    assert loop.nav.divergence is None  # localised for 3 s: the episode is over
    assert any(x.startswith("Localised") for _, x in loop.texts(t0))
    assert loop.nav.filter.n_respreads == 0  # action 1 does not re-spread
    assert not [x for _, x in loop.texts(t0) if RESPREAD_RE.match(x)]


# --- the service's wiring (no sockets) ------------------------------------------------------------
class FakeZenoh:
    """What AutopilotService needs of a TelemetryPublisher; records what it publishes."""

    enabled = True

    def __init__(self) -> None:
        self.published: list[tuple[str, object]] = []

    def due(self, key: str) -> bool:
        return False  # the per-frame keys are not what this test looks at

    def publish(self, key: str, message) -> None:
        self.published.append((key, message))

    def close(self) -> None:
        pass


def test_service_acts_on_a_divergence(tmp_path):
    from autopilot.service.config import ServiceConfig
    from autopilot.service.links import parse_link_url
    from autopilot.service.service import AutopilotService
    from telemetry.keys import HEALTH

    loop = SurveyLoop(RUGGED, seed=4)  # its machine is the simulator; its navigator is not used
    clock = {"t": 1000.0}
    zenoh = FakeZenoh()
    config = ServiceConfig(sim=parse_link_url("udp://127.0.0.1:9", schemes=("udp",)), gcs=(), state_dir=tmp_path,
                           tlog_path=tmp_path / "run.tlog", seed=4, particles=1000)
    service = AutopilotService(config, RUGGED, monotonic_s=lambda: clock["t"], unix_s=lambda: clock["t"],
                               on_ready=lambda line: None, zenoh_pub=zenoh)
    assert service.params.set("FS_NAV_ACTION", tuning.FS_NAV_SURFACE).accepted
    sent: list[bytes] = []
    service._send_sim = sent.append  # the simulator link, without a socket
    texts: list[tuple[int, str]] = []
    say = service._text
    service._text = lambda severity, text: (texts.append((severity, text)), say(severity, text))
    parser = hil_codec.new_parser()
    sim_addr = (config.sim.ip, config.sim.port)

    def frame() -> bool:
        """Answer the service's last actuator frame; False when it holds (idle)."""
        if not sent:
            return False
        data = sent[-1]  # the newest frame (a re-decision may have replaced the one before)
        sent.clear()
        msg = hil_codec.parse_datagram(parser, data).messages[0]
        cmd, counter, _ = hil_codec.decode_actuator_command(msg)
        reply = loop.machine.on_command(cmd, counter)
        loop.truth = hil_codec.decode_sensor_frame(
            hil_codec.parse_datagram(hil_codec.new_parser(), reply.datagram).messages, georef=RUGGED).truth
        clock["t"] += DT_USEC / 1e6
        service._on_sim_datagram(reply.datagram, sim_addr)
        return True

    service._send_command(service.navigator.command, time_usec=0)  # frame 1, as start() sends it
    while frame():
        pass  # until the service holds: at rest with a complete surface fix
    assert service.state.sim_time_us / 1e6 >= 120.0 and service.prearm_problem() is None
    assert service.arm(force=False).result == mavlink.MAV_RESULT_ACCEPTED
    assert service.set_mode(Mode.GUIDED).result == mavlink.MAV_RESULT_ACCEPTED
    assert service.set_goal(*GOAL_EN_M, None) is None
    service._wake()
    for _ in range(150):
        frame()
    nav = service.navigator
    est = nav.estimate
    service._refresh_state()
    ahrs = mavlink.MAV_SYS_STATUS_AHRS
    assert telemetry.sys_status(service.state, RUGGED).onboard_control_sensors_health & ahrs
    assert loop.truth.depth_m > 2.0
    # (e) LOCAL_POSITION_NED_COV: the estimate's covariance, east/north swapped into NED, stamped
    # with the frame's simulation time.
    cov_msg = service.build_message(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED_COV)
    cov = np.asarray(est.covariance_en_m2)
    assert cov_msg.time_usec == service.state.sim_time_us and cov_msg.time_usec % DT_USEC == 0
    assert (cov_msg.x, cov_msg.y) == (est.north_m, est.east_m)
    assert (cov_msg.covariance[0], cov_msg.covariance[1], cov_msg.covariance[9]) == (cov[1, 1], cov[0, 1], cov[0, 0])
    gpi = service.build_message(mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
    assert gpi.time_boot_ms == cov_msg.time_usec // 1000
    # The wrong start, on the service's own filter.
    reset_off(nav.filter, est)
    t0 = service.state.sim_time_us / 1e6
    while service.commander.mode is not Mode.SURFACE and service.state.sim_time_us / 1e6 < t0 + 10.0:
        frame()
    assert service.commander.mode is Mode.SURFACE, "the service did not surface within 10 s"
    diverged = [i for i, (s, x) in enumerate(texts) if s == CRITICAL and DIVERGED_RE.match(x)]
    assert len(diverged) == 1  # first what happened, then what is done about it
    assert texts.index((CRITICAL, "Failsafe: navigation diverged, surfacing")) == diverged[0] + 1
    assert nav.goal is None and nav.command.depth_cmd_m == 0.0  # this very frame surfaced
    service._refresh_state()
    service._publish_status()
    state = service.state
    assert not telemetry.sys_status(state, RUGGED).onboard_control_sensors_health & ahrs
    assert not telemetry.estimator_status(state, RUGGED).flags & mavlink.ESTIMATOR_POS_HORIZ_ABS
    assert telemetry.heartbeat(state, RUGGED).custom_mode == int(Mode.SURFACE)
    health = [m for k, m in zenoh.published if k == HEALTH][-1]
    assert health.diverged and "nav_diverged" in health.failsafes and not health.localised
    assert health.nis_mean == pytest.approx(nav.estimate.nis_mean, nan_ok=True)
    assert state.not_localised_spread_m == nav.filter.params.not_localised_spread_m == 15.0
