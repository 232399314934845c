"""``lauv-replay TLOG``: run a flight's sensor frames through the autopilot's navigator again, offline.

As ArduPilot's Replay and PX4's ekf2 replay do for their EKFs: the sensor frames the autopilot
received (HIL_SENSOR, HIL_GPS, DISTANCE_SENSOR, as its tlog holds them) go through the flight
code again -- :class:`autopilot.service.sim_link.SimSession` classifies and decodes each logged
datagram, :class:`autopilot.service.navigator.Navigator` does with it what it did in flight
(surface fixes, rest calibration, filter resets, core rebuilds on parameter changes, divergence
re-spreads) around the same :class:`autopilot.core.AutopilotCore` and particle filter -- with the
run's parameters, or with other ones (``--param PF_PARTICLES=500``), and the estimate it reports
is set against the one the autopilot sent.

What is replayed, and from where (``autopilot.service.replay_log`` writes what no message held):

- the filter's random seed, the map, the system id and the parameters at start: the tlog-only
  header and PARAM_VALUE records at the start of the run;
- parameter changes: the PARAM_VALUE records written when they happened (a ``--param`` given
  here wins over the recorded changes of that parameter for the whole replay);
- the sensor frames, in the order received (duplicates and simulator restarts are classified
  by the flight code itself);
- what the vehicle did: the navigator's own decision (mode, goal, guidance) cannot be made
  again open-loop -- the vehicle moved as it moved in flight, whatever the replayed estimate --
  so :class:`_ReplayNavigator` takes the command the run sent for each frame (its
  HIL_ACTUATOR_CONTROLS) as the decision. What the filter path reads of it (whether the
  vehicle was driven, which decides between a rest calibration and a surface reset) is then as
  in flight; nothing else of the decision reaches the filter.

**Equality is judged in the recorded representation** (a decision, see ``docs/autopilot.md``):
the estimate went out as float32 (LOCAL_POSITION_NED, LOCAL_POSITION_NED_COV) and 1e-7 deg
(GLOBAL_POSITION_INT), so each sent message is compared with the message the same telemetry
function (:mod:`autopilot.service.telemetry`) builds from the replayed estimate at the same point
of the log, packed the same way: ``identical`` means every estimate field (x, y, the covariance
entries, lat, lon) is bit for bit the one sent. A replay that reproduces the run therefore has a
difference of exactly 0 m, well inside the 1e-6 m asked for; recording a float64 estimate per
frame as well would have doubled the tlog for no more certainty (a replay that is off by one
rounding would already differ in float32 as soon as the cloud moves). The differences and errors
reported are between those quantised values (float32 is ~4 um at 60 m from the origin).

Exit status: 0 after a replay (whether or not it reproduced the run: read the summary); 2 for
bad input, one line on stderr (a missing or unreadable file, not a tlog, a truncated tlog without
``--allow-truncated``, no replay header, an unknown parameter or a bad value, a map that is not
the run's); 1 when the outputs cannot be written.
"""

from __future__ import annotations

import argparse
import csv
import difflib
import json
import logging
import math
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from autopilot.service import replay_log, sim_link, telemetry, tuning
from autopilot.service.commander import Mode
from autopilot.service.navigator import ZERO_COMMAND, Navigator
from autopilot.service.params import STORE_MAX_BYTES as PARAM_FILE_MAX_BYTES, ParamTable, parse_store
from autopilot.service.sim_link import FrameKind, Received, SimSession
from autopilot.service.tlog import TlogScan, read_tlog
from autopilot.service.vehicle_state import VehicleState
from mission.bathymetry import BathymetryMap, MapError
from mission.bounded_json import InputLimitError, read_file_bounded
from mission.maps import load_map
from mission.param_files import ParamFileError, parse_param_text, parse_param_value
from mission.statustext import StatustextAssembler
from mission.vehicle_interface import ActuatorCommand

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_OUTPUT = 1
EXIT_BAD_INPUT = 2  # argparse's
AUTOPILOT_COMPONENT = mavlink.MAV_COMP_ID_AUTOPILOT1
REPRODUCED_TOLERANCE_M = 1e-6  # what "the same" must meet; identical messages give exactly 0
ESTIMATE_TYPES = (  # in order of preference for the track: time_usec and the covariance first
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED_COV,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
)
_BUILDERS = {
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED_COV: telemetry.local_position_ned_cov,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: telemetry.local_position_ned,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: telemetry.global_position_int,
}


class ReplayError(ValueError):
    """Bad input: the message is the one line the user gets."""


# --- the replay ---------------------------------------------------------------------------------
class _ReplayNavigator(Navigator):
    """The flight Navigator whose decision is the command the run sent (module docstring).

    Only ``_decide`` is replaced: on_frame, the surface-fix logic, resets, parameter rebuilds and
    the divergence watch are the flight code, and on_frame reads the returned command exactly as
    in flight (a driven vehicle is not at rest)."""

    recorded_command: ActuatorCommand = ZERO_COMMAND

    def _decide(self, sample, **_flight_inputs) -> ActuatorCommand:
        self._following = False  # no route is followed here (a replan would change nothing the filter sees)
        return self.recorded_command


@dataclass(frozen=True, kw_only=True)
class ReplaySettings:
    """What to replay and with which changes."""

    tlog_path: Path
    overrides: Mapping[str, float] = field(default_factory=dict)  # NAME -> value, for the whole replay
    map_spec: str | None = None  # None: the run's (from its header)
    run: int = 1  # which run of a tlog several runs were appended to (1 = the first)
    allow_truncated: bool = False


@dataclass(frozen=True, kw_only=True)
class Sample:
    """One estimate the autopilot sent, and the replayed one at the same point of the log."""

    msg_type: str
    time_s: float  # simulation time of the frame it belongs to
    recorded_en_m: tuple[float, float]
    replayed_en_m: tuple[float, float]  # quantised as the message quantises it
    truth_en_m: tuple[float, float]  # NaN without HIL_STATE_QUATERNION
    identical: bool  # every estimate field of the two messages bit for bit equal

    @property
    def difference_m(self) -> float:
        return math.hypot(self.replayed_en_m[0] - self.recorded_en_m[0], self.replayed_en_m[1] - self.recorded_en_m[1])


@dataclass(frozen=True, kw_only=True)
class ReplayResult:
    header: replay_log.ReplayHeader
    runs_in_tlog: int
    bathymetry: BathymetryMap
    overrides: dict[str, float]
    samples: list[Sample]
    track_type: str | None  # the message type of the track (the preferred one the log holds)
    frames: int
    duplicates: int
    restarts: int
    frame_errors: int
    param_changes: int
    param_changes_ignored: int  # recorded changes of a parameter given with --param
    time_mismatches: int  # estimates stamped with another frame's time than the replay was at
    tlog_complete: bool
    tlog_path: Path
    run_index: int

    def track(self) -> list[Sample]:
        """The samples of the track's message type, exact repeats (one per ground station) removed."""
        out: list[Sample] = []
        for s in self.samples:
            if s.msg_type == self.track_type and not (out and out[-1] == s):
                out.append(s)
        return out

    def summary(self) -> dict:
        track = self.track()
        diffs = np.array([s.difference_m for s in track])
        by_type: dict[str, dict[str, int]] = {}
        for s in self.samples:
            d = by_type.setdefault(s.msg_type, {"sent": 0, "identical": 0})
            d["sent"] += 1
            d["identical"] += int(s.identical)

        def rmse(pick) -> float:
            err = [math.hypot(pick(s)[0] - s.truth_en_m[0], pick(s)[1] - s.truth_en_m[1]) for s in track
                   if math.isfinite(s.truth_en_m[0])]
            return float(np.sqrt(np.mean(np.square(err)))) if err else math.nan

        identical = bool(self.samples) and all(s.identical for s in self.samples)
        max_diff = float(diffs.max()) if diffs.size else math.nan
        return {
            "tlog": str(self.tlog_path),
            "run": self.run_index,
            "runs_in_tlog": self.runs_in_tlog,
            "tlog_complete": self.tlog_complete,
            "map": self.bathymetry.name,
            "map_spec": self.header.map_spec,
            "seed": self.header.seed_entropy,
            "sysid": self.header.sysid,
            "overrides": self.overrides,
            "frames": self.frames,
            "duplicate_frames": self.duplicates,
            "restarts": self.restarts,
            "frame_errors": self.frame_errors,
            "param_changes_applied": self.param_changes,
            "param_changes_ignored": self.param_changes_ignored,
            "time_mismatches": self.time_mismatches,
            "estimates": by_type,
            "track": self.track_type,
            "track_samples": len(track),
            "identical": identical,
            "reproduced": identical or (math.isfinite(max_diff) and max_diff <= REPRODUCED_TOLERANCE_M),
            "max_difference_m": max_diff,
            "rms_difference_m": float(np.sqrt(np.mean(diffs**2))) if diffs.size else math.nan,
            "has_truth": any(math.isfinite(s.truth_en_m[0]) for s in track),
            "recorded_rmse_m": rmse(lambda s: s.recorded_en_m),
            "replayed_rmse_m": rmse(lambda s: s.replayed_en_m),
        }


@dataclass
class _Run:
    header: replay_log.ReplayHeader
    messages: list[mavlink.MAVLink_message] = field(default_factory=list)


def _read_runs(path: Path, *, allow_truncated: bool) -> tuple[list[_Run], TlogScan]:
    """The tlog's runs (each from its replay header on), or ReplayError."""
    if not path.exists():
        raise ReplayError(f"{path}: no such file")
    if not path.is_file():
        raise ReplayError(f"{path}: not a regular file")
    scan = TlogScan()
    try:
        messages = [msg for _, msg in read_tlog(path, scan=scan)]
    except OSError as exc:
        raise ReplayError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    if scan.size == 0:
        raise ReplayError(f"{path}: empty file, not a tlog")
    if scan.records == 0 or not messages:
        raise ReplayError(f"{path}: not a tlog (no MAVLink record at its start)")
    if not scan.complete and not allow_truncated:
        raise ReplayError(
            f"{path}: truncated or damaged tlog: {scan.records} whole records, then {scan.size - scan.end_offset} bytes "
            f"that are not one (at byte {scan.end_offset}); --allow-truncated replays the whole records")
    runs: list[_Run] = []
    texts = StatustextAssembler()
    for msg in messages:
        if msg.get_srcComponent() == replay_log.RECORD_COMPONENT and msg.get_msgId() == mavlink.MAVLINK_MSG_ID_STATUSTEXT:
            for done in texts.add_message(msg, now_s=0.0):  # chunks are consecutive: no timeout needed
                if done.text.startswith(replay_log.HEADER_PREFIX):
                    try:
                        runs.append(_Run(replay_log.ReplayHeader.parse(done.text)))
                    except replay_log.ReplayLogError as exc:
                        raise ReplayError(f"{path}: {exc}") from None
            continue
        if runs:
            runs[-1].messages.append(msg)
    if not runs:
        raise ReplayError(f"{path}: no replay header (a tlog of lauv-autopilot from before lauv-replay, "
                          f"or of another program)")
    return runs, scan


def _start_values(run: _Run, table_names: Sequence[str], path: Path) -> tuple[dict[str, float], int]:
    """(the parameters at start, the index of the first message after them)."""
    values: dict[str, float] = {}
    n = run.header.param_count
    i = 0
    for i, msg in enumerate(run.messages):
        if len(values) == n:
            break
        if msg.get_srcComponent() == replay_log.RECORD_COMPONENT and msg.get_msgId() == mavlink.MAVLINK_MSG_ID_PARAM_VALUE:
            values[str(msg.param_id)] = float(msg.param_value)
    else:
        i = len(run.messages)
    if len(values) < n:
        raise ReplayError(f"{path}: the run's parameter records end after {len(values)} of {n}")
    unknown = sorted(set(values) - set(table_names))
    if unknown:
        raise ReplayError(f"{path}: the run has parameters this version does not know: {', '.join(unknown)}")
    return values, i


def _quantised(msg: mavlink.MAVLink_message) -> mavlink.MAVLink_message:
    """The message as a receiver reads it (packed and parsed: float32, integers)."""
    buf = msg.pack(mavlink.MAVLink(None))
    return mavlink.MAVLink(None).decode(bytearray(buf))


def _estimate_fields(msg) -> tuple:
    """The fields of an estimate message that come from the filter's estimate."""
    if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
        return (int(msg.lat), int(msg.lon))
    fields = (float(msg.x), float(msg.y))
    if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED_COV:
        fields += tuple(float(msg.covariance[k]) for k in (telemetry.cov_index(0, 0), telemetry.cov_index(0, 1),
                                                          telemetry.cov_index(1, 1)))
    # Bit for bit: the bytes of the float32 values (NaN == NaN, -0.0 != 0.0).
    return tuple(np.float32(v).tobytes() if isinstance(v, float) else v for v in fields)


def _en_m(msg, bathymetry: BathymetryMap) -> tuple[float, float]:
    if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
        east, north = bathymetry.to_local(msg.lat / 1e7, msg.lon / 1e7)
        return float(east), float(north)
    return float(msg.y), float(msg.x)  # NED: x = north, y = east


def _msg_time_us(msg) -> int:
    if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED_COV:
        return int(msg.time_usec)
    return int(msg.time_boot_ms) * 1000


def _load_map(spec: str, header: replay_log.ReplayHeader, *, given: bool) -> BathymetryMap:
    try:
        bathymetry = load_map(spec)
    except (MapError, OSError) as exc:
        hint = "" if given else " (the run's --map; give --map NAME|FILE where it is)"
        raise ReplayError(f"cannot load map {spec}{hint}: {exc}") from None
    digest = replay_log.map_digest(bathymetry)
    if digest != header.map_sha256:
        raise ReplayError(f"map {spec} is not the run's map {header.map_spec} (digest {digest}, the run's "
                          f"{header.map_sha256})")
    return bathymetry


def _param_table(bathymetry: BathymetryMap, start: Mapping[str, float], overrides: Mapping[str, float]) -> ParamTable:
    specs = tuning.param_specs(bathymetry)
    by_name = {s.name: s for s in specs}
    for name in overrides:
        if name not in by_name:
            close = difflib.get_close_matches(name, list(by_name), n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise ReplayError(f"--param {name}: no such parameter{hint}")
        if by_name[name].read_only:
            raise ReplayError(f"--param {name}: read-only (it is the run's)")
    try:
        return ParamTable(specs, validate=tuning.validator(bathymetry), overrides={**start, **overrides})
    except ValueError as exc:
        raise ReplayError(f"--param: {exc}") from None


@dataclass(frozen=True, kw_only=True)
class LoadedRun:
    """A run of a tlog, read and checked, before anything is replayed."""

    settings: ReplaySettings
    run: _Run
    runs_in_tlog: int
    scan: TlogScan

    @property
    def header(self) -> replay_log.ReplayHeader:
        return self.run.header


def load(settings: ReplaySettings) -> LoadedRun:
    """Read the tlog and pick the run (ReplayError for bad input)."""
    runs, scan = _read_runs(settings.tlog_path, allow_truncated=settings.allow_truncated)
    if not 1 <= settings.run <= len(runs):
        raise ReplayError(f"--run {settings.run}: the tlog holds {len(runs)} run(s)")
    return LoadedRun(settings=settings, run=runs[settings.run - 1], runs_in_tlog=len(runs), scan=scan)


def replay(settings: ReplaySettings | LoadedRun) -> ReplayResult:
    """Replay one run of a tlog (ReplayError for bad input)."""
    loaded = settings if isinstance(settings, LoadedRun) else load(settings)
    settings, run, header = loaded.settings, loaded.run, loaded.header
    path = settings.tlog_path
    bathymetry = _load_map(settings.map_spec or header.map_spec, header, given=settings.map_spec is not None)
    names = [s.name for s in tuning.param_specs(bathymetry)]
    start, first = _start_values(run, names, path)
    overrides = dict(settings.overrides)
    table = _param_table(bathymetry, start, overrides)
    # As the service builds it: the same seed sequence, the same constructor defaults.
    nav = _ReplayNavigator(bathymetry, table, np.random.default_rng(np.random.SeedSequence(header.seed_entropy)))
    table.add_listener(lambda name, value: nav.apply_params())  # what AutopilotService._on_param does for it
    session = SimSession(sysid=header.sysid, lockstep=header.lockstep)

    # Pass 1: group the simulator's records into the datagrams they were logged from and classify
    # them with the flight code (it depends on nothing else); the commands are needed ahead of
    # the frame they answer.
    events: list[tuple[str, object]] = []
    pending: list[bytes] = []

    def flush_datagram() -> None:
        if pending:
            events.append(("frame", session.receive(b"".join(pending))))
            pending.clear()

    last_counter = 0
    sysid = header.sysid
    for msg in run.messages[first:]:
        if sim_link.is_simulator_message(msg):
            pending.append(bytes(msg.get_msgbuf()))
            if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_HIL_SENSOR:  # always last in its datagram
                flush_datagram()
            continue
        flush_datagram()
        msg_id, comp = msg.get_msgId(), msg.get_srcComponent()
        if msg.get_srcSystem() != sysid:
            continue
        if comp == replay_log.RECORD_COMPONENT and msg_id == mavlink.MAVLINK_MSG_ID_PARAM_VALUE:
            events.append(("param", (str(msg.param_id), float(msg.param_value))))
        elif comp != AUTOPILOT_COMPONENT:
            continue
        elif msg_id == mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS:
            try:
                cmd, counter = sim_link.decode_command(msg)
            except sim_link.CodecError:
                continue
            if counter > last_counter:  # a retransmission repeats its counter
                last_counter = counter
                events.append(("command", cmd))
        elif msg_id in _BUILDERS:
            events.append(("estimate", msg))
    flush_datagram()

    # Pass 2: the navigator, in log order.
    samples: list[Sample] = []
    truth: dict[int, tuple[float, float]] = {}
    frames = duplicates = restarts = frame_errors = changes = ignored = mismatches = 0
    time_us = 0
    for i, (kind, item) in enumerate(events):
        if kind == "frame":
            rx: Received = item
            if rx.kind is FrameKind.MALFORMED:
                continue
            if rx.kind is FrameKind.DUPLICATE:
                duplicates += 1
                continue
            if rx.kind is FrameKind.RESTART:  # as AutopilotService._on_sim_datagram
                restarts += 1
                nav.clear_goal()
                nav.restart()
            frames += 1
            time_us = rx.time_usec
            try:
                t = sim_link.frame_truth(rx.messages, bathymetry)
            except sim_link.CodecError:
                t = None
            if t is not None:
                truth[time_us] = (t.east_m, t.north_m)
            nav.recorded_command = _command_answering(events, i)
            try:
                nav.on_frame(rx.sample, rx.compass_theta_rad, mode=Mode.SURFACE, armed=False, manual=None,
                             wall_time_s=0.0)
            except Exception:  # noqa: BLE001 - the service answers such a frame with zero thrust and goes on
                frame_errors += 1
                log.debug("frame at %.3f s raised", time_us / 1e6, exc_info=True)
        elif kind == "param":
            name, value = item
            if name in overrides:
                ignored += 1
                continue
            outcome = table.set(name, value)
            if outcome.accepted:
                changes += 1
            else:
                ignored += 1
                log.warning("recorded change %s=%g not applied with the --param values: %s", name, value,
                            outcome.message)
        elif kind == "estimate":
            recorded: mavlink.MAVLink_message = item
            if _msg_time_us(recorded) != (time_us if recorded.get_msgId() == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED_COV
                                          else (time_us // 1000) * 1000):
                mismatches += 1
            est = nav.estimate
            sample = nav.last_sample
            state = VehicleState(sysid=sysid, sim_time_us=time_us, estimate=est,
                                 depth_m=sample.depth_m if sample is not None else math.nan,
                                 depth_rate_m_s=nav.depth_rate_m_s)
            built = _BUILDERS[recorded.get_msgId()](state, bathymetry) if est is not None else None
            replayed = _quantised(built) if built is not None else None
            rec_en = _en_m(recorded, bathymetry)
            samples.append(Sample(
                msg_type=recorded.get_type(),
                time_s=_msg_time_us(recorded) / 1e6,
                recorded_en_m=rec_en,
                replayed_en_m=_en_m(replayed, bathymetry) if replayed is not None else (math.nan, math.nan),
                truth_en_m=truth.get(time_us, (math.nan, math.nan)),
                identical=replayed is not None and _estimate_fields(replayed) == _estimate_fields(recorded),
            ))
    present = {s.msg_type for s in samples}
    track_type = next((mavlink.mavlink_map[t].msgname for t in ESTIMATE_TYPES if mavlink.mavlink_map[t].msgname in present),
                      None)
    return ReplayResult(
        header=header, runs_in_tlog=loaded.runs_in_tlog, bathymetry=bathymetry, overrides=overrides, samples=samples,
        track_type=track_type, frames=frames, duplicates=duplicates, restarts=restarts, frame_errors=frame_errors,
        param_changes=changes, param_changes_ignored=ignored, time_mismatches=mismatches,
        tlog_complete=loaded.scan.complete, tlog_path=settings.tlog_path, run_index=settings.run,
    )


def _command_answering(events: list[tuple[str, object]], i: int) -> ActuatorCommand:
    """What the run decided on the frame at events[i]: the commands it sent before the next new
    frame (its answer, and a re-decision while simulation time was held: both stamp this frame's
    time as the last driven one when they drive the vehicle). The first that drives it, else
    the first, else none was sent (held at rest: the decision was zero thrust)."""
    first: ActuatorCommand | None = None
    for kind, item in events[i + 1:]:
        if kind == "frame" and item.kind in (FrameKind.NEW, FrameKind.RESTART):
            break
        if kind == "command":
            if item.thrust_n != 0.0 or item.yaw_torque_n_m != 0.0:
                return item
            if first is None:
                first = item
    return first or ZERO_COMMAND


# --- outputs ------------------------------------------------------------------------------------
def _json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    return value


def write_outputs(result: ReplayResult, out: Path, *, figure: bool) -> dict[str, Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = {"csv": out / "replay.csv", "json": out / "replay.json"}
    track = result.track()
    with open(paths["csv"], "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time_s", "recorded_east_m", "recorded_north_m", "replayed_east_m", "replayed_north_m",
                    "difference_m", "truth_east_m", "truth_north_m"])
        for s in track:
            truth = [repr(v) for v in s.truth_en_m] if math.isfinite(s.truth_en_m[0]) else ["", ""]
            w.writerow([repr(s.time_s), repr(s.recorded_en_m[0]), repr(s.recorded_en_m[1]), repr(s.replayed_en_m[0]),
                        repr(s.replayed_en_m[1]), repr(s.difference_m), *truth])
    summary = result.summary()
    paths["json"].write_text(json.dumps(_json_safe(summary), indent=2) + "\n")
    if figure:
        paths["figure"] = out / "replay.png"
        _figure(result, track, paths["figure"])
    return paths


def _figure(result: ReplayResult, track: list[Sample], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec = np.array([s.recorded_en_m for s in track]).reshape(-1, 2)
    rep = np.array([s.replayed_en_m for s in track]).reshape(-1, 2)
    tru = np.array([s.truth_en_m for s in track]).reshape(-1, 2)
    t = np.array([s.time_s for s in track])
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 5))
    if np.isfinite(tru).any():
        ax.plot(tru[:, 0], tru[:, 1], "k-", lw=1, label="truth")
    ax.plot(rec[:, 0], rec[:, 1], "-", lw=1.5, label="recorded estimate")
    ax.plot(rep[:, 0], rep[:, 1], "--", lw=1.5, label="replayed estimate")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend()
    changed = ", ".join(f"{k}={v:g}" for k, v in result.overrides.items()) or "the run's parameters"
    ax.set_title(f"{result.bathymetry.name}: replay with {changed}")
    bx.plot(t, [s.difference_m for s in track], label="replayed - recorded")
    if np.isfinite(tru).any():
        bx.plot(t, np.hypot(*(rec - tru).T), lw=0.8, label="recorded error")
        bx.plot(t, np.hypot(*(rep - tru).T), lw=0.8, label="replayed error")
    bx.set_xlabel("simulation time (s)")
    bx.set_ylabel("m")
    bx.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def format_summary(s: dict) -> list[str]:
    def m(v) -> str:
        return "n/a" if v is None or not math.isfinite(v) else f"{v:.6g} m"

    lines = [
        f"replayed {s['frames']} frames of {s['tlog']} (run {s['run']}/{s['runs_in_tlog']}, map {s['map']}, "
        f"seed {s['seed']}, {s['param_changes_applied']} parameter changes)",
        "parameters: " + (", ".join(f"{k}={v:g}" for k, v in s["overrides"].items()) or "the run's"),
        f"{s['track_samples']} {s['track'] or 'estimate'} samples: max difference {m(s['max_difference_m'])}, "
        f"rms {m(s['rms_difference_m'])}; " + ("identical to the run's messages" if s["identical"] else
                                              "NOT identical to the run's messages"),
    ]
    if s["has_truth"]:
        lines.append(f"rms error against truth: recorded {m(s['recorded_rmse_m'])}, replayed {m(s['replayed_rmse_m'])}")
    if not s["tlog_complete"]:
        lines.append("warning: the tlog was truncated; its whole records were replayed")
    if s["frame_errors"] or s["time_mismatches"]:
        lines.append(f"warning: {s['frame_errors']} frames raised, {s['time_mismatches']} estimates out of step")
    return lines


# --- command line -------------------------------------------------------------------------------
def _param_arg(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep or not name.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=VALUE")
    try:
        return name.strip().upper(), parse_param_value(value.strip())  # as in a .parm file
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{text}: {exc}") from None


def read_param_file(path: Path) -> dict[str, float]:
    """A parameter file: the autopilot's own ``params.json`` (:func:`autopilot.service.params.
    parse_store`), or MAVProxy's ``.parm`` / Mission Planner's ``.param`` (``NAME VALUE`` /
    ``NAME,VALUE`` lines, :mod:`mission.param_files`, the reader ``lauv-mission`` uses)."""
    try:
        data = read_file_bounded(path, max_bytes=PARAM_FILE_MAX_BYTES)
    except OSError as exc:
        raise ReplayError(f"--params {path}: cannot read it ({exc.strerror or exc})") from None
    except InputLimitError as exc:
        raise ReplayError(f"--params {path}: {exc}") from None
    if data.lstrip().startswith(b"{"):
        try:
            values = parse_store(data)
        except ValueError as exc:
            raise ReplayError(f"--params {path}: {exc}") from None
    else:
        try:
            values = {e.name: e.value for e in parse_param_text(data.decode("utf-8", "replace"), source=str(path)).entries}
        except ParamFileError as exc:
            lines = str(exc).splitlines()  # one per problem: the first, and how many more
            more = f" (and {len(lines) - 1} more problems)" if len(lines) > 1 else ""
            raise ReplayError(f"--params {lines[0]}{more}") from None
    return {name.upper(): float(value) for name, value in values.items()}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="lauv-replay",
        description=("Replay a lauv-autopilot .tlog's sensor frames through the autopilot's navigator and "
                     "particle filter offline, with the run's parameters or others, and compare the replayed "
                     "estimate with the one the autopilot sent (and with the truth the tlog holds)."),
    )
    p.add_argument("tlog", type=Path, metavar="TLOG", help="the autopilot's .tlog (lauv-sitl --keep-logs: OUT/logs/autopilot.tlog)")
    p.add_argument("--param", action="append", type=_param_arg, default=[], metavar="NAME=VALUE",
                   help="replay with this parameter value instead of the run's (repeatable; e.g. PF_PARTICLES=500, "
                        "PF_SONAR_SIGMA=0.3); it also wins over the run's later changes of it")
    p.add_argument("--params", type=Path, default=None, metavar="FILE",
                   help="parameter values from a file (the autopilot's params.json, or a MAVProxy .parm / Mission Planner "
                        ".param: 'NAME VALUE' or 'NAME,VALUE' lines); --param wins over it")
    p.add_argument("--map", default=None, metavar="NAME|FILE",
                   help="the run's map, when its --map path does not resolve from here (it must be the same grid)")
    p.add_argument("--run", type=int, default=1, metavar="N", help="which run of a tlog several were appended to (default 1)")
    p.add_argument("--allow-truncated", action="store_true",
                   help="replay the whole records of a truncated tlog (e.g. of a killed autopilot) instead of refusing it")
    p.add_argument("--out", type=Path, default=Path("out/replay"), metavar="DIR",
                   help="writes replay.csv and replay.json there (default out/replay)")
    p.add_argument("--figure", action="store_true", help="also write replay.png (tracks and differences)")
    p.add_argument("--log-level", default="WARNING", type=str.upper,
                   choices=["DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"], help="stderr log level (default WARNING)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    a = parser.parse_args(argv)
    logging.basicConfig(stream=sys.stderr, level=a.log_level, format="%(levelname)s %(name)s: %(message)s")
    try:
        overrides = read_param_file(a.params) if a.params is not None else {}
        overrides.update(dict(a.param))
        settings = ReplaySettings(tlog_path=a.tlog, overrides=overrides, map_spec=a.map, run=a.run,
                                  allow_truncated=a.allow_truncated)
        loaded = load(settings)
        # Above 65,536 particles the filter's sums are chunked by its thread count: take the run's
        # (autopilot.pf_kernels.thread_count reads it), unless told otherwise.
        os.environ.setdefault("LAUV_PF_THREADS", str(loaded.header.pf_threads))
        result = replay(loaded)
    except ReplayError as exc:
        # One line (argparse's form without its usage: the command line itself was well-formed).
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        paths = write_outputs(result, a.out, figure=a.figure)
    except OSError as exc:
        print(f"lauv-replay: cannot write the outputs to {a.out}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_OUTPUT
    for line in format_summary(result.summary()):
        print(line)
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return EXIT_OK


def cli(argv: Sequence[str] | None = None) -> None:
    """Console entry point ``lauv-replay``."""
    sys.exit(main(argv))


if __name__ == "__main__":
    cli()
