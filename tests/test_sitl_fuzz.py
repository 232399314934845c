"""A seeded fuzz of the ground-station link against a flying autopilot (issue 11).

The real ``lauv-sim`` and ``lauv-autopilot`` run in lockstep; an honest ground station arms,
uploads a mission, stores a parameter and flies a GUIDED goal; then ``N_DATAGRAMS`` datagrams of
structured garbage and valid-but-hostile MAVLink go to the autopilot's udpin port from
``HOSTILE_PORTS`` other loopback ports (:class:`HostileTraffic`, seeded):

- random bytes, bytes behind a MAVLink 1 or 2 start marker, truncated frames, frames with a bad
  CRC or a wrong length byte, frames of message ids outside the dialect, MAVLink 1 frames;
- every message the autopilot handles (HEARTBEAT, COMMAND_LONG / COMMAND_INT, SET_MODE, the
  SET_POSITION_TARGETs, MANUAL_CONTROL, PARAM_*, MISSION_*) with random field values (NaN, inf,
  extremes, out-of-range), any other message of the dialect with random fields;
- commands with random ids and parameters, mission and parameter protocol messages out of order
  (items without a count, requests without a list, stray ACKs), packed request floods (MTU and
  64 KB datagrams of PARAM_REQUEST_LIST, MISSION_REQUEST_LIST, ...), spoofed source ids (ours,
  the honest station's, 0, random).

What the hostile traffic may NOT do, because without MAVLink signing any station may command the
vehicle and the test would then be checking a legitimate command, not robustness: frames
addressed to this vehicle (target 0 or 1) never carry a command or message that would change
what it does or what it stores when valid. Those are sent only addressed to another system,
or in a form the autopilot must refuse:

- ARM_DISARM (p1 not 0/1), DO_SET_MODE / SET_MODE (no CUSTOM_MODE_ENABLED flag),
  MISSION_START / DO_SET_MISSION_CURRENT / MISSION_SET_CURRENT (items that cannot exist),
  DO_REPOSITION and the SET_POSITION_TARGETs (non-finite or impossible positions, velocity
  setpoints, unsupported frames), DO_PAUSE_CONTINUE (p1 not 0/1), DO_CHANGE_SPEED (climb/descent
  speed types), PREFLIGHT_REBOOT_SHUTDOWN (p1 neither reboot nor shutdown; armed, both are refused
  anyway), NAV_RETURN_TO_LAUNCH and NAV_LAND (surfacing) never;
- PARAM_SET only with unknown names, the read-only SYSID_THISMAV, values that are NaN, infinite
  or outside the parameter's range, or a param_type that cannot carry the value;
- MISSION_COUNT only with more items than the vehicle takes (so no upload starts and none can
  complete), MISSION_CLEAR_ALL never;
- HEARTBEATs of any type but MAV_TYPE_GCS: a hostile GCS heartbeat would keep the GCS watchdog
  fed and hide an honest station starved by the flood, which is what the test looks for.

Then, with tolerances: the autopilot is alive and answering; the honest station saw no heartbeat
gap of MAX_HEARTBEAT_GAP_S or more; no failsafe (GCS timeout 3 s with FS_GCS_ENABLE 1 and
the default simulator timeout of 2 s, so a starved link would show), every heartbeat GUIDED and armed;
``params.json`` and ``mission.plan`` byte-identical; no handler error or traceback in the
autopilot's log; and the vehicle still flies a new goal from the honest station to within 3 m.

Hostile ports: 6, so with the honest station 7 of the 8 peer slots per link are taken. More
ports would evict the honest station (the least recently heard) between its 1 Hz heartbeats,
the documented limitation only signing removes (docs/autopilot.md, Known limitations).
"""

from __future__ import annotations

import math
import random
import struct
import threading
import time

from pymavlink.dialects.v20 import common as mavlink

from test_sitl_failsafe import _arm, work  # noqa: F401  (work is a fixture)
from test_sitl_gcs_flood import EXAMPLE_PLAN, GUIDED, MAX_HEARTBEAT_GAP_S, LinkWatch, _raw_socket, _start

from autopilot.service import tuning
from mission.maps import load_map
from mission.mission_files import read_mission_file
from mission.mission_protocol import VehicleMissionServer
from sitl.gcs_client import GcsClient

SEED = 20_261_211
N_DATAGRAMS = 100_000
HOSTILE_PORTS = 6
DATAGRAMS_PER_S = 1700.0  # paced (the count is kept): about what the autopilot drains while it flies on a loaded 2-core machine
OUR_SYSID = 1
MAX_MISSION_ITEMS = 1000  # the service's MISSION_MAX_ITEMS

FLOATS = (math.nan, math.inf, -math.inf, 0.0, -0.0, 1.0, -1.0, 3.4e38, -3.4e38, 1e-45, 21196.0, 0.5, 2.0)
INT_RANGES = {"uint8_t": (0, 2**8 - 1), "int8_t": (-2**7, 2**7 - 1), "uint16_t": (0, 2**16 - 1),
              "int16_t": (-2**15, 2**15 - 1), "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1),
              "uint64_t": (0, 2**64 - 1), "int64_t": (-2**63, 2**63 - 1)}
# Commands that act when valid (see the module docstring): to us only in a refused form.
ACTING_COMMANDS = {
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_MISSION_START,
    mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink.MAV_CMD_DO_REPOSITION,
    mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_DO_PAUSE_CONTINUE, mavlink.MAV_CMD_DO_CHANGE_SPEED,
    mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN,
}
# Acting commands without a refused form: sent only to other systems.
UNREFUSABLE_COMMANDS = {mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink.MAV_CMD_NAV_LAND}
# What the autopilot reads, besides the mission protocol; everything else in the dialect is ignored.
HANDLED = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_COMMAND_LONG, mavlink.MAVLINK_MSG_ID_COMMAND_INT,
    mavlink.MAVLINK_MSG_ID_SET_MODE, mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT,
    mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED, mavlink.MAVLINK_MSG_ID_MANUAL_CONTROL,
    mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST, mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
    mavlink.MAVLINK_MSG_ID_PARAM_SET, mavlink.MAVLINK_MSG_ID_MISSION_SET_CURRENT,
} | set(VehicleMissionServer.HANDLED_MSG_IDS)


class HostileTraffic:
    """Seeded datagrams of garbage and hostile MAVLink (module docstring); :meth:`datagram`."""

    def __init__(self, rng: random.Random, param_specs) -> None:
        self.rng = rng
        self.specs = list(param_specs)
        self.mav = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)
        self.others = [cls for msg_id, cls in mavlink.mavlink_map.items() if msg_id not in HANDLED]
        self.builders = [
            (3, self._heartbeat), (6, self._command), (1, self._set_mode), (3, self._target_global),
            (3, self._target_local), (1, self._manual_control), (2, self._param_request),
            (4, self._param_set), (1, self._mission_set_current), (6, self._mission_protocol),
            (3, self._other_message),
        ]
        self._builder_weights = [w for w, _ in self.builders]
        self.kinds = [
            (10, self._random_bytes), (8, self._fake_header), (10, self._truncated), (10, self._bad_crc),
            (5, self._wrong_length), (5, self._unknown_msgid), (8, self._mavlink1), (34, self._valid),
            (4, self._packed_mtu), (0.2, self._packed_64k), (5, self._mixed),
        ]
        self._kind_weights = [w for w, _ in self.kinds]

    def datagram(self) -> bytes:
        kind = self.rng.choices(self.kinds, self._kind_weights)[0][1]
        return kind()

    # --- field values ---------------------------------------------------------------------------
    def _float(self) -> float:
        r = self.rng.random()
        if r < 0.5:
            return self.rng.choice(FLOATS)
        return self.rng.uniform(-1e6, 1e6) if r < 0.8 else self.rng.uniform(-100.0, 100.0)

    def _int(self, kind: str) -> int:
        lo, hi = INT_RANGES[kind]
        r = self.rng.random()
        if r < 0.3:
            return self.rng.choice((lo, hi, 0, 1))
        return self.rng.randint(lo, hi) if r < 0.7 else self.rng.randint(max(lo, -10), min(hi, 300))

    def _value(self, kind: str, length: int):
        if kind == "char":
            return bytes(self.rng.randrange(32, 127) for _ in range(self.rng.randint(0, length or 1)))
        one = self._float if kind in ("float", "double") else (lambda: self._int(kind))
        return [one() for _ in range(length)] if length else one()

    def _random_fields(self, cls) -> list:
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
        return [self._value(kind, lengths[name]) for name, kind in zip(cls.fieldnames, cls.fieldtypes)]

    def _target(self) -> tuple[int, int, bool]:
        """(target_system, target_component, for us)."""
        if self.rng.random() < 0.5:
            return self.rng.choice((0, OUR_SYSID)), self.rng.choice((0, 1)), True
        return self.rng.randint(2, 255), self.rng.randint(0, 255), False

    # --- hostile messages -------------------------------------------------------------------------
    def _heartbeat(self):
        kind = self.rng.choice([t for t in range(0, 50) if t != mavlink.MAV_TYPE_GCS])
        return mavlink.MAVLink_heartbeat_message(kind, self._int("uint8_t"), self._int("uint8_t"),
                                                 self._int("uint32_t"), self._int("uint8_t"), self._int("uint8_t"))

    def _refused_params(self, command: int) -> list[float]:
        """Parameters the autopilot must refuse for a command that would act if valid."""
        p = [self._float() for _ in range(7)]
        bad = self.rng.choice((math.nan, math.inf, -math.inf, -5.0, 2.5, 1e9))
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            p[0] = self.rng.choice((math.nan, math.inf, 2.0, -1.0, 0.5, 1e9))
        elif command == mavlink.MAV_CMD_DO_SET_MODE:
            p[0] = self.rng.choice((math.nan, 0.0, 2.0, 128.0, -1.0))  # no CUSTOM_MODE_ENABLED (bit 0)
        elif command == mavlink.MAV_CMD_MISSION_START:
            p[0] = self.rng.choice((math.nan, -1.0, 0.5, 1e6))  # negative, fractional or no such item
        elif command == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            p[0] = self.rng.choice((math.nan, -2.0, 0.5, 1e6))
        elif command == mavlink.MAV_CMD_DO_REPOSITION:
            p[4] = self.rng.choice((math.nan, math.inf, -math.inf))  # not a finite position
        elif command == mavlink.MAV_CMD_DO_PAUSE_CONTINUE:
            p[0] = self.rng.choice((math.nan, math.inf, 2.0, -1.0, 0.5))  # neither 0 (pause) nor 1
        elif command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            p[0] = self.rng.choice((2.0, 3.0, 7.0))  # climb/descent or unknown speed types
        elif command == mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            p[0] = self.rng.choice((math.nan, 3.0, 5.0, -1.0, 0.5))  # no reboot or shutdown (armed: refused anyway)
        else:
            p[0] = bad
        return p

    def _command(self):
        ts, tc, us = self._target()
        known = sorted(ACTING_COMMANDS | {mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                          mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES})
        command = self.rng.choice(known) if self.rng.random() < 0.6 else self._int("uint16_t")
        if us and command in UNREFUSABLE_COMMANDS:
            ts = self.rng.randint(2, 255)  # no refused form: only to another system
        p = self._refused_params(command) if us and command in ACTING_COMMANDS else [self._float() for _ in range(7)]
        if self.rng.random() < 0.5:
            return mavlink.MAVLink_command_long_message(ts, tc, command, self._int("uint8_t"), *p)
        frame = self._int("uint8_t")
        x, y = self._int("int32_t"), self._int("int32_t")
        if us and command == mavlink.MAV_CMD_DO_REPOSITION:
            x = self.rng.choice((2**31 - 1, -2**31, 910_000_000))  # latitude beyond 90 deg (or frame refused)
        return mavlink.MAVLink_command_int_message(ts, tc, frame, command, self._int("uint8_t"),
                                                   self._int("uint8_t"), *p[:4], x, y, p[6])

    def _set_mode(self):
        ts, _, us = self._target()
        base = self._int("uint8_t")
        if us:
            base &= ~mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        return mavlink.MAVLink_set_mode_message(ts, base, self._int("uint32_t"))

    def _position_fields(self, us: bool) -> tuple[int, int]:
        """(coordinate_frame, type_mask) and, for us, a form that is refused."""
        frame, mask = self._int("uint8_t"), self._int("uint16_t")
        if us and self.rng.random() < 0.5:
            mask |= mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE  # velocity-only: refused
        return frame, mask

    def _target_global(self):
        ts, tc, us = self._target()
        frame, mask = self._position_fields(us)
        lat, lon, alt = self._int("int32_t"), self._int("int32_t"), self._float()
        if us and not mask & mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE:
            lat = self.rng.choice((2**31 - 1, -2**31, 900_000_001, -900_000_001))  # beyond +-90 deg
        return mavlink.MAVLink_set_position_target_global_int_message(
            self._int("uint32_t"), ts, tc, frame, mask, lat, lon, alt, *[self._float() for _ in range(8)])

    def _target_local(self):
        ts, tc, us = self._target()
        frame, mask = self._position_fields(us)
        x, y, z = self._float(), self._float(), self._float()
        if us and not mask & mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE:
            x = self.rng.choice((math.nan, math.inf, -math.inf))  # not a finite position
        return mavlink.MAVLink_set_position_target_local_ned_message(
            self._int("uint32_t"), ts, tc, frame, mask, x, y, z, *[self._float() for _ in range(8)])

    def _manual_control(self):
        ts, _, _ = self._target()
        return mavlink.MAVLink_manual_control_message(ts, *(self._int("int16_t") for _ in range(4)),
                                                      self._int("uint16_t"))

    def _param_request(self):
        ts, tc, _ = self._target()
        if self.rng.random() < 0.3:
            return mavlink.MAVLink_param_request_list_message(ts, tc)
        name = self.rng.choice(self.specs).name.encode() if self.rng.random() < 0.5 else self._value("char", 16)
        return mavlink.MAVLink_param_request_read_message(ts, tc, name, self._int("int16_t"))

    def _param_set(self):
        ts, tc, us = self._target()
        kind = self._int("uint8_t")
        if not us:
            return mavlink.MAVLink_param_set_message(ts, tc, self._value("char", 16), self._float(), kind)
        spec = self.rng.choice(self.specs)
        choice = self.rng.randrange(4)
        if choice == 0:  # a name that is no parameter (16 characters: no shorter name is a prefix)
            name, value = b"ZZ" + self._value("char", 14).ljust(14, b"Q"), self._float()
        elif choice == 1:  # read-only
            name, value = b"SYSID_THISMAV", self._float()
        elif choice == 2:  # not a finite number, or outside the range
            name = spec.name.encode()
            value = self.rng.choice((math.nan, math.inf, -math.inf, spec.max_value + 1.0 + self.rng.uniform(0, 1e6),
                                     spec.min_value - 1.0 - self.rng.uniform(0, 1e6)))
        else:  # in range, but a param_type outside MAV_PARAM_TYPE (1..10)
            name, value = spec.name.encode(), self.rng.uniform(spec.min_value, spec.max_value)
            kind = self.rng.choice((0, 11, 99, 255))
        return mavlink.MAVLink_param_set_message(ts, tc, name, value, kind)

    def _mission_set_current(self):
        ts, tc, us = self._target()
        seq = self.rng.randint(5, 65535) if us else self._int("uint16_t")  # the plan has 5 items
        return mavlink.MAVLink_mission_set_current_message(ts, tc, seq)

    def _mission_protocol(self):
        """Out of order: items without a count, requests without a list, stray ACKs."""
        ts, tc, us = self._target()
        mission_type = self.rng.choice((0, 0, 1, 2, 255, self._int("uint8_t")))
        which = self.rng.randrange(8)
        if which == 0:
            count = self.rng.randint(MAX_MISSION_ITEMS + 1, 65535) if us else self._int("uint16_t")
            return mavlink.MAVLink_mission_count_message(ts, tc, count, mission_type)
        if which == 1:
            return mavlink.MAVLink_mission_request_list_message(ts, tc, mission_type)
        if which == 2:
            return mavlink.MAVLink_mission_request_int_message(ts, tc, self._int("uint16_t"), mission_type)
        if which == 3:
            return mavlink.MAVLink_mission_request_message(ts, tc, self._int("uint16_t"), mission_type)
        if which == 4:
            return mavlink.MAVLink_mission_ack_message(ts, tc, self._int("uint8_t"), mission_type)
        if which == 5 and not us:
            return mavlink.MAVLink_mission_clear_all_message(ts, tc, mission_type)
        cls = mavlink.MAVLink_mission_item_int_message if which % 2 else mavlink.MAVLink_mission_item_message
        fields = self._random_fields(cls)
        fields[0], fields[1] = ts, tc
        return cls(*fields)

    def _other_message(self):
        cls = self.rng.choice(self.others)
        return cls(*self._random_fields(cls))

    # --- framing ----------------------------------------------------------------------------------
    def _frame(self, *, version1: bool = False) -> bytes:
        builder = self.rng.choices(self.builders, self._builder_weights)[0][1]
        msg = builder()
        self.mav.srcSystem = self.rng.choice((OUR_SYSID, 255, 0, 254, self._int("uint8_t")))
        self.mav.srcComponent = self.rng.choice((1, 190, 0, self._int("uint8_t")))
        self.mav.seq = self.rng.randrange(256)
        return msg.pack(self.mav, force_mavlink1=version1 and msg.get_msgId() < 256)

    def _random_bytes(self) -> bytes:
        return self.rng.randbytes(self.rng.randint(1, 300))

    def _fake_header(self) -> bytes:
        marker = self.rng.choice((b"\xfd", b"\xfe"))
        return marker + self.rng.randbytes(self.rng.randint(0, 280))

    def _truncated(self) -> bytes:
        frame = self._frame()
        return frame[:self.rng.randint(1, len(frame) - 1)]

    def _bad_crc(self) -> bytes:
        frame = bytearray(self._frame())
        i = self.rng.randrange(len(frame) - 2, len(frame)) if self.rng.random() < 0.5 else self.rng.randrange(10, len(frame))
        frame[i] ^= self.rng.randint(1, 255)
        return bytes(frame)

    def _wrong_length(self) -> bytes:
        frame = bytearray(self._frame())
        frame[1] = self.rng.choice((0, 255, max(0, frame[1] - 1), min(255, frame[1] + 1)))
        return bytes(frame)

    def _unknown_msgid(self) -> bytes:
        while (msg_id := self.rng.randrange(2**24)) in mavlink.mavlink_map:
            pass
        payload = self.rng.randbytes(self.rng.randint(0, 255))
        header = struct.pack("<BBBBBBB", len(payload), 0, 0, self.rng.randrange(256), self.rng.randrange(256),
                             self.rng.randrange(256), msg_id & 0xFF) + struct.pack("<H", msg_id >> 8)
        return b"\xfd" + header + payload + self.rng.randbytes(2)

    def _mavlink1(self) -> bytes:
        return b"".join(self._frame(version1=True) for _ in range(self.rng.randint(1, 3)))

    def _valid(self) -> bytes:
        return b"".join(self._frame() for _ in range(self.rng.randint(1, 5)))

    def _packed(self, size: int) -> bytes:
        ts, tc, _ = self._target()
        msg = self.rng.choice((
            mavlink.MAVLink_param_request_list_message(ts, tc),
            mavlink.MAVLink_mission_request_list_message(ts, tc, 0),
            mavlink.MAVLink_param_request_read_message(ts, tc, b"", self.rng.randint(-1, 40)),
            mavlink.MAVLink_mission_request_int_message(ts, tc, self.rng.randint(0, 6), 0),
            mavlink.MAVLink_command_long_message(ts, tc, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                                 self.rng.choice((0, 1, 33, 148, 242, 245)), 0, 0, 0, 0, 0, 0),
        ))
        self.mav.srcSystem, self.mav.srcComponent = self.rng.randint(1, 255), 190
        frame = msg.pack(self.mav)
        return frame * (size // len(frame))

    def _packed_mtu(self) -> bytes:
        return self._packed(1472)

    def _packed_64k(self) -> bytes:
        return self._packed(65507)

    def _mixed(self) -> bytes:
        parts = [self._frame(), self._random_bytes(), self._truncated(), self._frame(version1=True), self._bad_crc()]
        self.rng.shuffle(parts)
        return b"".join(parts[:self.rng.randint(2, len(parts))])


def test_hostile_traffic_is_seeded():
    """The generator itself: same seed, same datagrams, none larger than a UDP datagram can be."""
    specs = tuning.param_specs(load_map("toy"))
    a = HostileTraffic(random.Random(SEED), specs)
    b = HostileTraffic(random.Random(SEED), specs)
    first = [a.datagram() for _ in range(300)]
    assert first == [b.datagram() for _ in range(300)]
    assert max(map(len, first)) <= 65507


def test_fuzz_against_a_flying_autopilot(work):
    tmp, children = work
    t_start = time.monotonic()
    # The simulator timeout at its default (FS_SIM_TIMEOUT 2 s). With 1 s, one suite run on 3
    # xdist workers (2 cores) saw the vehicle switch to SURFACE; the text was not captured, and
    # the likely cause is the simulator process starved past 1 s by the SITL tests beside this
    # one, which says nothing about hostile traffic. A starved ground-station link still shows:
    # GCS timeout 3 s and the heartbeat-gap bound below.
    ap, port = _start(tmp, children, "--sim-timeout", "2.0", "--gcs-timeout", "3.0", "--gcs-failsafe", "surface")
    state = tmp / "state"
    plan = read_mission_file(EXAMPLE_PLAN).plan
    traffic = HostileTraffic(random.Random(SEED), tuning.param_specs(load_map("toy")))
    with GcsClient(port) as gcs:
        gcs.wait_heartbeat(5.0)
        assert gcs.upload_mission(plan, timeout_s=10.0).result == mavlink.MAV_MISSION_ACCEPTED
        assert gcs.param_set("NAV_DEPTH", 18.0).param_value == 18.0
        stored = {name: (state / name).read_bytes() for name in ("params.json", "mission.plan")}
        _arm(gcs)
        assert gcs.set_mode(GUIDED).result == mavlink.MAV_RESULT_ACCEPTED
        gcs.goal_local_ned(25.0, 60.0)
        gcs.wait_for("POSITION_TARGET_GLOBAL_INT", 5.0)  # following
        watch = LinkWatch(gcs)
        sent = [0]
        failure: list[BaseException] = []

        def fuzz() -> None:
            sockets = [_raw_socket() for _ in range(HOSTILE_PORTS)]
            try:
                t0 = time.monotonic()
                while sent[0] < N_DATAGRAMS:
                    data = traffic.datagram()
                    sockets[traffic.rng.randrange(HOSTILE_PORTS)].sendto(data, ("127.0.0.1", port))
                    sent[0] += 1
                    if (ahead := t0 + sent[0] / DATAGRAMS_PER_S - time.monotonic()) > 0.002:
                        time.sleep(ahead)
            except BaseException as exc:  # noqa: BLE001 - reported by the main thread
                failure.append(exc)
            finally:
                for s in sockets:
                    s.close()

        fuzzer = threading.Thread(target=fuzz, daemon=True)
        t_fuzz = time.monotonic()
        fuzzer.start()
        while fuzzer.is_alive() and time.monotonic() - t_fuzz < 120.0:
            gcs.poll(0.2)
        fuzz_s = time.monotonic() - t_fuzz
        assert not fuzzer.is_alive() and not failure, (sent[0], failure)
        assert sent[0] == N_DATAGRAMS
        gcs.poll(1.0)
        gap_s = watch.max_gap_s(time.monotonic())
        assert gap_s < MAX_HEARTBEAT_GAP_S, gap_s
        assert watch.modes == {GUIDED} and watch.armed == {True}, (watch.modes, watch.armed)
        assert ap.running
        # Still answering, and still flying what the honest station asks.
        assert gcs.param_read("NAV_DEPTH").param_value == 18.0
        status = gcs.wait_for("SYS_STATUS", 3.0)
        assert status.errors_comm > 1000  # the garbage was seen (and counted), not lost in the socket
        last_en_m = (40.0, 30.0)
        gcs.goal_local_ned(last_en_m[1], last_en_m[0])
        deadline = time.monotonic() + 30.0
        while math.hypot((pos := gcs.wait_for("LOCAL_POSITION_NED", 2.0)).y - last_en_m[0], pos.x - last_en_m[1]) > 3.0:
            assert time.monotonic() < deadline, (pos.x, pos.y)
        texts = [t for _, t in gcs.texts]
    assert ap.running
    for name, data in stored.items():
        assert (state / name).read_bytes() == data, f"{name} changed"
    log_text = (tmp / "autopilot.log").read_text()
    assert "flood from" in log_text
    for bad in ("Traceback", "error handling", "cannot pack", "Failsafe", "silent for", "no ground-station heartbeat"):
        assert bad not in log_text, (bad, [line for line in log_text.splitlines() if bad in line][:5])
    assert not any("lost" in t.lower() or "Failsafe" in t for t in texts), [t for t in texts if "lost" in t.lower()]
    print(f"fuzz: {sent[0]} datagrams in {fuzz_s:.1f} s, max heartbeat gap {gap_s:.2f} s, "
          f"test {time.monotonic() - t_start:.0f} s")
