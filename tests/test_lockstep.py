"""The lockstep rule in memory: new / repeated / lower frame counters, the session start (the only
reset), exact time, free-running."""

from __future__ import annotations

import math

import pytest

from mission.builtin_maps import TOY_START_EN_M
from mission.maps import load_map
from mission.vehicle_interface import ActuatorCommand, SensorSample
from mission import hil_codec
from sim_vehicle import lockstep
from sim_vehicle.dynamics import LauvState
from sim_vehicle.lockstep import FrameSimulator, LockstepEvent, LockstepMachine, SessionEvent, SimConfig

CRUISE = ActuatorCommand(thrust_n=8.0, yaw_torque_n_m=0.5, depth_cmd_m=20.0)
START = LauvState(
    east_m=TOY_START_EN_M[0], north_m=TOY_START_EN_M[1], theta_rad=0.0, u_m_s=0.0, v_m_s=0.0, r_rad_s=0.0, depth_m=0.0
)


def config(**kw) -> SimConfig:
    base = dict(bathymetry=load_map("toy"), initial_state=START, dt_usec=100_000, seed=3)
    base.update(kw)
    return SimConfig(**base)


def machine(**kw) -> LockstepMachine:
    return LockstepMachine(FrameSimulator(config(**kw)))


def decode(datagram: bytes) -> hil_codec.SensorFrame:
    parsed = hil_codec.parse_datagram(hil_codec.new_parser(), datagram)
    assert parsed.errors == []
    return hil_codec.decode_sensor_frame(parsed.messages)


def test_new_counter_steps_once():
    m = machine()
    reply = m.on_command(CRUISE, 1)
    assert reply.event is LockstepEvent.STEPPED
    assert m.time_usec == 100_000 and m.simulator.steps == 1
    assert decode(reply.datagram).sample.time_s == 0.1
    # A jump in the counter (the autopilot skipped numbers) is still ONE new command.
    reply = m.on_command(CRUISE, 7)
    assert reply.event is LockstepEvent.STEPPED and m.simulator.steps == 2 and m.last_counter == 7


def test_repeated_counter_returns_identical_bytes_without_stepping():
    m = machine()
    first = m.on_command(CRUISE, 1).datagram
    state = m.simulator.state
    again = m.on_command(ActuatorCommand(thrust_n=0, yaw_torque_n_m=0, depth_cmd_m=0), 1)
    assert again.event is LockstepEvent.RETRANSMITTED
    assert again.datagram == first  # byte-identical, MAVLink sequence numbers included
    assert m.time_usec == 100_000 and m.simulator.state == state
    assert m.on_refused().datagram == first  # a refused (NaN) command is a retransmission too


def test_lower_counter_is_stale_and_changes_nothing():
    """Issue 11: a counter of 1 mid-run used to reset the world; now it is ignored (no reply)."""
    m = machine()
    for c in range(1, 21):
        m.on_command(CRUISE, c)
    state, last = m.simulator.state, m.last_reply()
    for c in (1, 0, 19):
        reply = m.on_command(ActuatorCommand(thrust_n=0, yaw_torque_n_m=0, depth_cmd_m=0), c)
        assert reply.event is LockstepEvent.STALE and reply.datagram is None
    assert m.time_usec == 2_000_000 and m.last_counter == 20 and m.simulator.state == state
    assert m.last_reply() == last
    assert m.on_command(CRUISE, 21).event is LockstepEvent.STEPPED and m.time_usec == 2_100_000


def test_session_start_resets_to_initial_state_and_time():
    m = machine()
    assert m.session_id is None
    assert m.start_session(7) is SessionEvent.STARTED and m.session_id == 7  # on a fresh machine: a no-op reset
    run1 = [decode(m.on_command(CRUISE, c).datagram) for c in range(1, 21)]
    assert m.simulator.state != START
    # The same session's request again (a resend) changes nothing.
    assert m.start_session(7) is SessionEvent.DUPLICATE and m.time_usec == 2_000_000 and m.last_counter == 20
    assert m.start_session(8) is SessionEvent.STARTED
    assert m.time_usec == 0 and m.last_counter == 0 and m.simulator.state == START
    assert decode(m.on_command(CRUISE, 0).datagram).sample.time_s == 0.0  # the initial frame again
    # Reset includes the random streams: the restarted run repeats the first one exactly.
    run2 = [decode(m.on_command(CRUISE, c).datagram) for c in range(1, 21)]
    assert [repr(f) for f in run2] == [repr(f) for f in run1]
    # A new peer's ids are not comparable with the old one's: forgetting the id makes any id new.
    m.end_session()
    assert m.start_session(8) is SessionEvent.STARTED and m.time_usec == 0


def test_fresh_machine_answers_counter_zero_and_refusals_with_the_initial_frame():
    m = machine()
    initial = m.on_refused().datagram
    frame = decode(initial)
    assert frame.sample.time_s == 0.0 and m.time_usec == 0
    assert frame.sample.gps is not None  # at the surface
    assert m.on_command(CRUISE, 0).datagram == initial and m.simulator.steps == 0
    # Asking for the initial frame does not shift the vehicle's random stream.
    plain = machine()
    assert repr(decode(m.on_command(CRUISE, 1).datagram)) == repr(decode(plain.on_command(CRUISE, 1).datagram))


def test_time_usec_is_exact_after_each_step():
    m = machine(dt_usec=33_333)  # not a binary fraction of a second, on purpose
    for n in range(1, 301):
        sensor = hil_codec.parse_datagram(hil_codec.new_parser(), m.on_command(CRUISE, n).datagram).messages[-1]
        assert sensor.get_type() == "HIL_SENSOR" and sensor.time_usec == n * 33_333


def test_no_time_drift_over_1e5_steps(monkeypatch):
    # The physics and the encoder are stubbed out (1e5 real steps would take seconds): this pins
    # the time keeping of the machine and the simulator, which is integer steps * dt_usec.
    seen_usec: list[int] = []

    def fake_encode(sample, *, time_usec, **_):
        seen_usec.append(time_usec)
        return time_usec.to_bytes(8, "little")

    monkeypatch.setattr(hil_codec, "encode_sensor_frame", fake_encode)
    held = SensorSample(time_s=0.0, accel_u_m_s2=0.0, accel_v_m_s2=0.0, gyro_r_rad_s=0.0, depth_m=0.0)
    monkeypatch.setattr(lockstep.SimulatedLauv, "step", lambda self, cmd, dt_s: held)
    m = machine(dt_usec=100_000, include_truth=False)
    n = 100_000
    for c in range(1, n + 1):
        m.on_command(CRUISE, c)
    assert m.time_usec == n * 100_000 == 10_000_000_000
    assert seen_usec[-1] == 10_000_000_000 and seen_usec[:3] == [100_000, 200_000, 300_000]
    float_sum = 0.0
    for _ in range(n):
        float_sum += 0.1
    assert float_sum != 10_000.0  # what accumulating a float dt would have given instead


def test_same_seed_same_bytes_different_seed_different():
    cmds = [ActuatorCommand(thrust_n=10.0, yaw_torque_n_m=math.sin(0.1 * k), depth_cmd_m=5.0) for k in range(50)]
    a, b, c = machine(seed=11), machine(seed=11), machine(seed=12)
    out_a = [a.on_command(cmd, k + 1).datagram for k, cmd in enumerate(cmds)]
    out_b = [b.on_command(cmd, k + 1).datagram for k, cmd in enumerate(cmds)]
    out_c = [c.on_command(cmd, k + 1).datagram for k, cmd in enumerate(cmds)]
    assert out_a == out_b and out_a != out_c


def test_truth_is_optional_and_follows_the_state():
    with_truth = decode(machine().on_command(CRUISE, 1).datagram)
    assert with_truth.truth is not None and with_truth.truth.time_s == 0.1
    assert decode(machine(include_truth=False).on_command(CRUISE, 1).datagram).truth is None
    m = machine()
    for c in range(1, 51):
        frame = decode(m.on_command(CRUISE, c).datagram)
    st = m.simulator.state
    assert frame.truth.theta_rad == pytest.approx(st.theta_rad, abs=1e-6)
    assert frame.truth.depth_m == pytest.approx(st.depth_m, abs=5e-4)
    assert frame.truth.water_speed_m_s == pytest.approx(math.hypot(st.u_m_s, st.v_m_s), abs=5e-3)


def test_compass_reads_the_true_heading_with_small_noise():
    m = machine(seed=5)
    errors = []
    for c in range(1, 201):
        frame = decode(m.on_command(ActuatorCommand(thrust_n=10, yaw_torque_n_m=2.0, depth_cmd_m=0), c).datagram)
        errors.append(math.remainder(frame.mag_theta_rad - m.simulator.state.theta_rad, 2 * math.pi))
    rms = math.sqrt(sum(e * e for e in errors) / len(errors))
    # sigma 0.005 G on 0.25 G: 0.02 rad per axis component across the field; 3x margin.
    assert 0.005 < rms < 0.06
    assert abs(sum(errors) / len(errors)) < 0.01


def test_compass_deviation_offsets_the_reading():
    """--compass-deviation-deg: the magnetometer reads the heading plus the deviation (mean error
    within 0.01 rad of 0.05 rad over 200 frames, as the unbiased test above), the truth does not."""
    m = machine(seed=5, compass_deviation_rad=0.05)
    errors = []
    for c in range(1, 201):
        frame = decode(m.on_command(ActuatorCommand(thrust_n=10, yaw_torque_n_m=2.0, depth_cmd_m=0), c).datagram)
        errors.append(math.remainder(frame.mag_theta_rad - m.simulator.state.theta_rad, 2 * math.pi))
        assert frame.truth.theta_rad == pytest.approx(m.simulator.state.theta_rad, abs=1e-6)
    assert abs(sum(errors) / len(errors) - 0.05) < 0.01


def test_free_running_latch_and_tick():
    m = machine()
    assert m.latch(CRUISE, 1).event is LockstepEvent.LATCHED and m.time_usec == 0  # latch never steps
    assert m.latch(ActuatorCommand(thrust_n=0, yaw_torque_n_m=0, depth_cmd_m=0), 1).event is LockstepEvent.IGNORED
    assert m.latest_command == CRUISE
    frames = [decode(m.tick()) for _ in range(5)]
    assert [f.sample.time_s for f in frames] == [0.1, 0.2, 0.3, 0.4, 0.5]
    assert m.simulator.state.u_m_s > 0  # the latched thrust was used
    # A lower counter is stale; an autopilot restart (a session start) restarts the counter but
    # does not teleport the vehicle in free-running mode.
    assert m.latch(CRUISE, 1).event is LockstepEvent.IGNORED
    assert m.latch(ActuatorCommand(thrust_n=0, yaw_torque_n_m=0, depth_cmd_m=0), 2).event is LockstepEvent.LATCHED
    assert m.latch(CRUISE, 1).event is LockstepEvent.STALE and m.latest_command.thrust_n == 0
    assert m.start_session(5, reset_world=False) is SessionEvent.STARTED
    assert m.latch(CRUISE, 1).event is LockstepEvent.LATCHED and m.time_usec == 500_000
    assert m.simulator.state.u_m_s > 0


def test_sim_config_validation():
    with pytest.raises(ValueError, match="dt_usec"):
        config(dt_usec=0)
    with pytest.raises(ValueError, match="sysid"):
        config(sysid=0)
    with pytest.raises(ValueError, match="current_east"):
        config(current_east_m_s=math.nan)
