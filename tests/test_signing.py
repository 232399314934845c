"""MAVLink 2 signing in memory: key files, the shared SigningState, the vehicle's policy and state file."""

from __future__ import annotations

import hashlib
import json
import os

import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.service.vehicle_signing import SIGNING_FILE, TIMESTAMP_RESERVE_S, VehicleSigning
from mission.link_url import parse_link_url
from mission.signing import (
    KEY_LEN_BYTES,
    SIGNING_EPOCH_UNIX_S,
    TIMESTAMP_UNITS_PER_S,
    Refusal,
    SigningKeyError,
    SigningParams,
    SigningState,
    frame_is_signed,
    frame_signature_fields,
    key_from_passphrase,
    load_key_file,
    parse_key,
    timestamp_at,
    write_key_file,
)
from mission import hil_codec

KEY = bytes(range(1, 33))
OTHER = bytes(range(101, 133))
T0 = SIGNING_EPOCH_UNIX_S + 3.0e8  # a Unix time in 2024


class Clock:
    def __init__(self, t: float = T0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def heartbeat() -> mavlink.MAVLink_message:
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)


def command(mode: int = 4) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, mode, 0, 0, 0, 0, 0)


def sender(key: bytes | None, clock: Clock | None = None, *, sysid: int = 255, compid: int = 190):
    state = SigningState(key, unix_s=clock or Clock())
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    state.attach(mav)
    return state, mav


def receiver(key: bytes | None, clock: Clock | None = None, **kw):
    state = SigningState(key, unix_s=clock or Clock(), **kw)
    parser = hil_codec.new_parser()
    state.attach(parser)
    return state, parser


def parse(parser, data: bytes):
    return hil_codec.parse_datagram(parser, data).messages


# --- key files -------------------------------------------------------------------------------------
def test_key_file_formats(tmp_path):
    raw = tmp_path / "raw"
    raw.write_bytes(KEY)
    assert load_key_file(raw) == KEY
    hexfile = tmp_path / "hex"
    hexfile.write_text(KEY.hex().upper() + "\n")
    assert load_key_file(hexfile) == KEY
    phrase = tmp_path / "phrase"
    phrase.write_text("passphrase:correct-horse\n")
    # MAVProxy's passphrase_to_key: sha256 of the ASCII passphrase.
    assert load_key_file(phrase) == hashlib.sha256(b"correct-horse").digest() == key_from_passphrase("correct-horse")


@pytest.mark.parametrize("content, fragment", [
    (b"\x01" * 31, "31 bytes, not a key"),
    (b"ab" * 31, "got 62 characters"),
    (b"\xff" * 40, "40 bytes, not a key"),
    (b"\0" * 32, "all-zero key"),
    (b"passphrase:two words", "must be one word"),
    (b"passphrase:", "must be one word"),
    (b"", "0 bytes, not a key"),
])
def test_bad_key_files_name_the_file_and_the_problem(tmp_path, content, fragment):
    path = tmp_path / "key"
    path.write_bytes(content)
    with pytest.raises(SigningKeyError) as info:
        load_key_file(path)
    assert fragment in str(info.value) and str(path) in str(info.value)


def test_key_file_that_is_missing_a_directory_or_huge(tmp_path):
    with pytest.raises(SigningKeyError, match="cannot read"):
        load_key_file(tmp_path / "none")
    with pytest.raises(SigningKeyError, match="not a regular file"):
        load_key_file(tmp_path)
    big = tmp_path / "big"
    big.write_bytes(b"0" * 10000)
    with pytest.raises(SigningKeyError, match="10000 bytes"):
        load_key_file(big)


def test_write_key_file_is_private_and_readable_back(tmp_path):
    path = tmp_path / "k"
    key = write_key_file(path, passphrase="abc")
    assert load_key_file(path) == key == key_from_passphrase("abc")
    assert os.stat(path).st_mode & 0o777 == 0o600
    with pytest.raises(FileExistsError):
        write_key_file(path)
    assert len(write_key_file(tmp_path / "k2")) == KEY_LEN_BYTES


def test_timestamp_units():
    assert timestamp_at(SIGNING_EPOCH_UNIX_S) == 0
    assert timestamp_at(SIGNING_EPOCH_UNIX_S + 1.5) == 150000
    assert timestamp_at(0) == 0


# --- the shared state ------------------------------------------------------------------------------
def test_signed_frames_pass_and_outgoing_timestamps_are_monotonic_and_follow_the_clock():
    clock = Clock()
    tx, mav = sender(KEY, clock)
    frames = [heartbeat().pack(mav) for _ in range(3)]
    stamps = [frame_signature_fields(f)[1] for f in frames]
    assert stamps[0] == timestamp_at(T0) and stamps == [stamps[0], stamps[0] + 1, stamps[0] + 2]
    clock.t += 10.0
    assert frame_signature_fields(heartbeat().pack(mav))[1] == timestamp_at(T0 + 10.0)
    rx, parser = receiver(KEY, Clock(T0))
    for f in frames:
        [msg] = parse(parser, f)
        assert msg.get_signed() and frame_is_signed(msg)
    assert rx.counts.accepted == 3 and rx.counts.refused_total == 0
    assert rx.last_timestamp == stamps[-1]  # our own timestamp follows the newest accepted one


def test_unsigned_bad_signature_and_replay_are_refused_and_counted_apart():
    _, good = sender(KEY)
    _, plain = sender(None)
    _, wrong = sender(OTHER)
    rx, parser = receiver(KEY)
    refused = []
    rx.on_refused = lambda reason, msg_id: refused.append((reason, msg_id))
    captured = command().pack(good)
    assert len(parse(parser, captured)) == 1
    assert parse(parser, command().pack(plain)) == []
    assert parse(parser, command().pack(wrong)) == []
    assert parse(parser, captured) == []  # the same frame again
    counts = rx.counts.refused
    assert counts == {Refusal.UNSIGNED: 1, Refusal.BAD_SIGNATURE: 1, Refusal.REPLAY: 1}
    assert [r for r, _ in refused] == [Refusal.UNSIGNED, Refusal.BAD_SIGNATURE, Refusal.REPLAY]
    assert all(m == mavlink.MAVLINK_MSG_ID_COMMAND_LONG for _, m in refused)


def test_radio_status_may_come_unsigned_and_a_secure_link_takes_anything():
    _, plain = sender(None)
    rx, parser = receiver(KEY)
    radio = mavlink.MAVLink_radio_status_message(1, 2, 3, 4, 5, 6, 7).pack(plain)
    assert len(parse(parser, radio)) == 1
    assert rx.counts.accepted_unsigned == 1 and rx.counts.refused_total == 0
    secure = hil_codec.new_parser()
    rx.attach(secure, accept_unsigned=True)
    assert len(parse(secure, command().pack(plain))) == 1
    assert rx.counts.refused_total == 0


def test_a_forged_far_future_frame_does_not_lock_the_real_stream_out():
    """pymavlink's own check records the timestamp before the signature: not here."""
    clock = Clock()
    _, good = sender(KEY, clock)
    rx, parser = receiver(KEY, Clock())
    assert len(parse(parser, heartbeat().pack(good))) == 1
    forged = bytearray(heartbeat().pack(good))
    forged[-12:-6] = (timestamp_at(T0 + 86400)).to_bytes(6, "little")  # tomorrow, signature now wrong
    assert parse(parser, bytes(forged)) == []
    assert rx.counts.refused[Refusal.BAD_SIGNATURE] == 1
    assert len(parse(parser, heartbeat().pack(good))) == 1  # the station's next frame still passes


def test_a_new_stream_more_than_a_minute_old_is_a_replay():
    old_clock = Clock(T0 - 61.0)
    _, old = sender(KEY, old_clock, sysid=7)
    stale = heartbeat().pack(old)
    rx, parser = receiver(KEY, Clock(T0))
    assert parse(parser, stale) == []
    assert rx.counts.refused[Refusal.REPLAY] == 1
    old_clock.t = T0 - 59.0
    assert len(parse(parser, heartbeat().pack(old))) == 1  # within the minute: a new stream


def test_streams_are_per_link_system_and_component_and_bounded():
    rx, parser = receiver(KEY, params=SigningParams(max_streams=2))
    for sysid in (1, 2, 3):
        _, mav = sender(KEY, sysid=sysid)
        assert len(parse(parser, heartbeat().pack(mav))) == 1
    assert [s[1] for s in rx.streams] == [2, 3]  # the least recently accepted one forgotten


def test_a_key_set_later_applies_to_every_attached_parser_and_packer():
    state = SigningState(None, unix_s=Clock())
    parser, packer = hil_codec.new_parser(), mavlink.MAVLink(None, 1, 1)
    state.attach(parser)
    state.attach(packer)
    _, plain = sender(None)
    assert len(parse(parser, command().pack(plain))) == 1  # off: accepted
    assert not frame_is_signed(parse(hil_codec.new_parser(), heartbeat().pack(packer))[0])
    state.key = KEY
    assert parse(parser, command().pack(plain)) == []
    assert frame_is_signed(parse(hil_codec.new_parser(), heartbeat().pack(packer))[0])
    with pytest.raises(SigningKeyError):
        state.key = b"\0" * 32


def test_unknown_message_ids_follow_the_same_rules():
    rx, _ = receiver(KEY)
    _, good = sender(KEY)
    _, plain = sender(None)
    unknown = mavlink.MAVLink_unknown(60000, bytearray(heartbeat().pack(plain)))
    assert not rx.admit_unknown(unknown)
    assert rx.counts.refused[Refusal.UNSIGNED] == 1
    signed = mavlink.MAVLink_unknown(60000, bytearray(heartbeat().pack(good)))
    signed._header = mavlink.MAVLink_header(0, srcSystem=255, srcComponent=190)
    assert rx.admit_unknown(signed)
    assert not rx.admit_unknown(signed)  # replayed
    assert SigningState(None).admit_unknown(unknown)


# --- the vehicle's policy --------------------------------------------------------------------------
LOOPBACK = (parse_link_url("udpin://127.0.0.1:0"),)


def vehicle(tmp_path, key=KEY, *, require=False, urls=LOOPBACK, clock=None) -> VehicleSigning:
    return VehicleSigning(state_dir=tmp_path, key=key, key_source="test", require=require, gcs_urls=urls,
                          unix_s=clock or Clock(), monotonic_s=Clock(0.0))


def setup_signing(key: bytes, timestamp: int = 0) -> mavlink.MAVLink_message:
    msg = mavlink.MAVLink_setup_signing_message(1, 1, list(key), timestamp)
    # As received: pymavlink decodes uint8_t[32] from the wire.
    return hil_codec.parse_datagram(hil_codec.new_parser(), msg.pack(mavlink.MAVLink(None, 255, 190))).messages[0]


def test_require_signing_without_a_key_refuses_to_start(tmp_path):
    with pytest.raises(ValueError, match="--require-signing: no signing key"):
        vehicle(tmp_path, None, require=True)


def test_signing_off_on_a_remote_link_is_a_loud_notice(tmp_path):
    v = vehicle(tmp_path, None, urls=(parse_link_url("udpin://0.0.0.0:14551", allow_remote=True),))
    [(severity, text)] = v.notices
    assert severity == mavlink.MAV_SEVERITY_CRITICAL and "signing OFF on a non-loopback link" in text
    assert vehicle(tmp_path / "b", None).notices == []


def test_setup_signing_only_on_a_secure_link_and_the_key_is_kept(tmp_path):
    v = vehicle(tmp_path, None)
    severity, text = v.handle_setup_signing(setup_signing(KEY), secure=False, link="udpin://127.0.0.1:1")
    assert "SETUP_SIGNING refused: not a secure link" in text and not v.active
    assert not (tmp_path / SIGNING_FILE).exists()
    severity, text = v.handle_setup_signing(setup_signing(KEY, 5), secure=True, link="udpin://127.0.0.1:2")
    assert text.startswith("Signing key set") and v.state.key == KEY
    stored = json.loads((tmp_path / SIGNING_FILE).read_text())
    assert stored["key"] == KEY.hex() and os.stat(tmp_path / SIGNING_FILE).st_mode & 0o777 == 0o600
    # The next start without --signing-key signs with it.
    assert vehicle(tmp_path, None).state.key == KEY
    # The zero key turns signing off (and is refused under --require-signing).
    assert "refused" in vehicle(tmp_path, None, require=True).handle_setup_signing(
        setup_signing(b"\0" * 32), secure=True, link="x")[1]
    v2 = vehicle(tmp_path, None)
    assert "Signing off" in v2.handle_setup_signing(setup_signing(b"\0" * 32), secure=True, link="x")[1]
    assert not v2.active and "key" not in json.loads((tmp_path / SIGNING_FILE).read_text())


def test_timestamp_and_streams_persist_and_never_go_back(tmp_path):
    clock = Clock()
    v = vehicle(tmp_path, clock=clock)
    _, gcs = sender(KEY, Clock(T0))
    parser = hil_codec.new_parser()
    v.state.attach(parser)
    captured = command().pack(gcs)
    assert len(parse(parser, captured)) == 1
    v.poll()  # the periodic save: with the reserve
    stored = json.loads((tmp_path / SIGNING_FILE).read_text())
    assert stored["timestamp"] >= timestamp_at(T0) + TIMESTAMP_RESERVE_S * TIMESTAMP_UNITS_PER_S
    v.close()  # at exit: the last timestamp used, no reserve
    final = json.loads((tmp_path / SIGNING_FILE).read_text())
    assert timestamp_at(T0) < final["timestamp"] <= timestamp_at(T0) + 10
    # Restarted with a clock an hour behind: the stored timestamp wins, and the replay is refused.
    v2 = vehicle(tmp_path, clock=Clock(T0 - 3600))
    assert v2.state.timestamp >= final["timestamp"]
    parser2 = hil_codec.new_parser()
    v2.state.attach(parser2)
    assert parse(parser2, captured) == []
    assert v2.refused_counts == (0, 0, 1)


@pytest.mark.parametrize("content", [b"{", b"[]", b'{"timestamp": -1}', b'{"timestamp": 1, "key": "zz"}',
                                     b'{"timestamp": 1, "streams": [[1, 2]]}', b"\xff\xfe"])
def test_a_corrupt_state_file_is_moved_aside_with_a_notice(tmp_path, content):
    (tmp_path / SIGNING_FILE).write_bytes(content)
    v = vehicle(tmp_path)
    [(severity, text)] = v.notices
    assert severity == mavlink.MAV_SEVERITY_CRITICAL and "signing.json corrupt" in text
    assert list(tmp_path.glob("signing.json.corrupt-*")) and not (tmp_path / SIGNING_FILE).exists()
    assert v.active  # the command line's key still applies
