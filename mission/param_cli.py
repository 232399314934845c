"""``lauv-mission param ...``: list, get, set, save and load a vehicle's parameters.

The protocol is :mod:`mission.param_protocol` (sans-I/O), driven here over the command line's
:class:`mission.cli.Session`; files are :mod:`mission.param_files`. Exit codes are the command
line's: 0 done, 1 the output file cannot be written, 2 bad file or arguments (nothing sent),
3 refused by the vehicle or unknown to it, 4 no answer (timeout).

``param load`` goes through the whole file whatever happens to one line, in file order: a name
the vehicle does not have, a value it refuses (reported with the reason it gives in its
STATUSTEXT and the value it kept) or a set that got no echo are reported with their line and the
next line is tried; only values that differ from the vehicle's (as the float32 it holds) are sent.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from datetime import datetime, timezone
from typing import IO

from pymavlink.dialects.v20 import common as mavlink

from mission import cli
from mission.param_files import (
    ParamFile,
    ParamFileError,
    ParamValue,
    format_param_lines,
    format_param_value,
    read_param_file,
    write_param_file,
)
from mission.param_protocol import (
    ParamListFetch,
    ParamListResult,
    ParamRead,
    ParamTimeouts,
    ParamWrite,
    wire_value,
)

log = logging.getLogger(__name__)

REFUSAL_TEXT_WAIT_S = 0.5  # the STATUSTEXT that explains a refusal follows its PARAM_VALUE echo
SAFETY_MARGIN_S = 5.0  # beyond a machine's own bounds, in case a vehicle keeps it busy forever


def load_param_file(path, err: IO[str]) -> ParamFile | None:
    """The file for ``param load``, or None after printing every problem (before any link is opened)."""
    try:
        return read_param_file(path)
    except ParamFileError as exc:
        print(f"bad parameter file:\n{exc}", file=err)
        return None


def _drive(session: cli.Session, machine, *, cap_s: float) -> None:
    """Run one param_protocol machine to its end on the session's link."""
    for msg in machine.start(now_s=session.clock()):
        session.send(msg)
    hard_deadline_s = session.clock() + cap_s
    while not machine.done and session.clock() < hard_deadline_s:
        now = session.clock()
        due = machine.next_deadline_s if machine.next_deadline_s is not None else now + 0.1
        for msg in session.pump(min(due, hard_deadline_s)):
            for reply in machine.receive(msg, now_s=session.clock()):
                session.send(reply)
        for reply in machine.poll(now_s=session.clock()):
            session.send(reply)


def _timeouts(config: cli.CliConfig) -> ParamTimeouts:
    return ParamTimeouts(set_timeout_s=config.command_timeout_s, set_retries=config.command_retries)


def fetch_list(session: cli.Session, config: cli.CliConfig) -> ParamListResult:
    timeouts = _timeouts(config)
    fetch = ParamListFetch(target_system=session.target_system or 1, timeouts=timeouts)
    _drive(session, fetch, cap_s=timeouts.list_max_s + SAFETY_MARGIN_S)
    if fetch.result is None:  # only if the safety cap ended it
        fetch._finish("no end")  # noqa: SLF001 - the machine's own way of closing with what it has
    assert fetch.result is not None
    return fetch.result


def _list_failed(result: ParamListResult, session: cli.Session, err: IO[str]) -> int:
    if result.count is None:
        print(f"parameter list: no PARAM_VALUE from system {session.target_system} ({result.detail})", file=err)
    else:
        shown = ", ".join(map(str, result.missing[:10])) + (" ..." if len(result.missing) > 10 else "")
        print(f"parameter list: got {len(result.params)} of {result.count} from system {session.target_system}, "
              f"missing index {shown} ({result.detail})", file=err)
    return cli.EXIT_TIMEOUT


def _read(session: cli.Session, config: cli.CliConfig, name: str, err: IO[str]) -> ParamValue | int:
    """The vehicle's value of ``name``, or the exit code after saying why not."""
    timeouts = _timeouts(config)
    read = ParamRead(name, target_system=session.target_system or 1, timeouts=timeouts)
    _drive(session, read, cap_s=(timeouts.read_retries + 1) * timeouts.read_timeout_s + SAFETY_MARGIN_S)
    result = read.result
    if result is not None and result.value is not None:
        return result.value
    attempts = result.attempts if result is not None else read.attempts
    if result is not None and result.heard_vehicle:
        # The vehicle is there and answers nothing else: it has no such parameter (no reply is
        # defined for an unknown name, so this is all a ground station can know).
        print(f"{name}: system {session.target_system} has no such parameter "
              f"(no PARAM_VALUE after {attempts} PARAM_REQUEST_READs)", file=err)
        return cli.EXIT_REFUSED
    print(f"{name}: no answer from system {session.target_system} after {attempts} PARAM_REQUEST_READs", file=err)
    return cli.EXIT_TIMEOUT


def _texts_about(session: cli.Session, name: str, since: int) -> list[str]:
    """The vehicle's warnings since ``since``, and its notes on ``name`` (e.g. when a value takes effect)."""
    return [text for severity, text in session.texts[since:]
            if severity <= mavlink.MAV_SEVERITY_WARNING or text.startswith(f"{name}:")]


def _write(session: cli.Session, config: cli.CliConfig, current: ParamValue, value: float):
    """(ParamSetResult, the vehicle's texts about it)."""
    timeouts = _timeouts(config)
    since = len(session.texts)
    write = ParamWrite(current, value, target_system=session.target_system or 1, timeouts=timeouts)
    _drive(session, write, cap_s=(timeouts.set_retries + 1) * timeouts.set_timeout_s
           + timeouts.refusal_settle_s + SAFETY_MARGIN_S)
    if write.result is None:
        write._finish(None, None)  # noqa: SLF001 - ended by the safety cap: a timeout
    result = write.result
    assert result is not None
    if result.accepted is False:
        # Wait a moment for the STATUSTEXT that says why (sent after the echo; it may be lost).
        deadline = session.clock() + REFUSAL_TEXT_WAIT_S
        while session.clock() < deadline:
            if any(current.name in text for text in _texts_about(session, current.name, since)):
                break
            session.pump(deadline)
    return result, _texts_about(session, current.name, since)


def do_param(session: cli.Session, config: cli.CliConfig, param_file: ParamFile | None,
             out: IO[str], err: IO[str]) -> int:
    action = config.param_action
    if action in ("list", "save"):
        result = fetch_list(session, config)
        if not result.ok:
            return _list_failed(result, session, err)
        if action == "list":
            for line in format_param_lines(result.params):
                print(line, file=out)
            return cli.EXIT_OK
        return _save(session, config, result.params, out, err)
    if action == "get":
        assert config.param_name is not None
        value = _read(session, config, config.param_name, err)
        if isinstance(value, int):
            return value
        print(format_param_lines([value])[0], file=out)
        return cli.EXIT_OK
    if action == "set":
        return _set(session, config, out, err)
    assert action == "load" and param_file is not None
    return _load(session, config, param_file, out, err)


def _save(session: cli.Session, config: cli.CliConfig, params: Sequence[ParamValue], out: IO[str],
          err: IO[str]) -> int:
    assert config.file is not None
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    header = f"lauv-mission param save: system {session.target_system}, {len(params)} parameters, {stamp}"
    try:
        write_param_file(config.file, params, header=header)
    except OSError as exc:
        print(f"{config.file}: cannot write: {exc.strerror or exc}", file=err)
        return cli.EXIT_ERROR
    print(f"saved {len(params)} parameters from system {session.target_system} to {config.file}", file=out)
    return cli.EXIT_OK


def _set(session: cli.Session, config: cli.CliConfig, out: IO[str], err: IO[str]) -> int:
    name, value = config.param_name, config.param_value
    assert name is not None and value is not None
    current = _read(session, config, name, err)
    if isinstance(current, int):
        return current
    _, problem = wire_value(value, current.param_type)
    if problem is not None:
        print(f"param set {name}: {problem}; not sent", file=err)
        return cli.EXIT_BAD_INPUT
    result, texts = _write(session, config, current, value)
    for text in texts:
        print(f"vehicle: {text}", file=err)
    if result.accepted:
        print(f"{name} = {format_param_value(result.requested, current.param_type)} (was {current.text})", file=out)
        return cli.EXIT_OK
    if result.timed_out:
        print(f"{name}: no PARAM_VALUE echo after {result.attempts} PARAM_SETs: it may or may not be set; "
              f"check with 'param get {name}'", file=err)
        return cli.EXIT_TIMEOUT
    assert result.value is not None
    print(f"{name}: refused by the vehicle, which kept {format_param_value(result.value, current.param_type)}",
          file=err)
    return cli.EXIT_REFUSED


def _load(session: cli.Session, config: cli.CliConfig, param_file: ParamFile, out: IO[str], err: IO[str]) -> int:
    assert config.file is not None
    source = str(config.file)
    listed = fetch_list(session, config)
    if not listed.ok:
        print(f"{source}: nothing loaded", file=err)
        return _list_failed(listed, session, err)
    on_vehicle = {p.name: p for p in listed.params}
    counts = {"set": 0, "unchanged": 0, "refused": 0, "unknown": 0, "timed out": 0}

    def summary() -> str:
        return (f"loaded {source} into system {session.target_system}: "
                + ", ".join(f"{n} {what}" for what, n in counts.items() if n or what != "timed out"))

    try:
        for entry in param_file.entries:
            where = f"{source}:{entry.line}: {entry.name}"
            current = on_vehicle.get(entry.name)
            if current is None:
                close = [n for n in on_vehicle if n.upper() == entry.name.upper()]
                hint = f" (did you mean {close[0]}? names are case-sensitive)" if close else ""
                print(f"{where}: unknown: system {session.target_system} has no such parameter{hint}", file=err)
                counts["unknown"] += 1
                continue
            wire, problem = wire_value(entry.value, current.param_type)
            if problem is not None:
                print(f"{where} = {entry.text}: refused: {problem}; not sent, the vehicle keeps {current.text}",
                      file=err)
                counts["refused"] += 1
                continue
            if wire == current.value:
                counts["unchanged"] += 1
                continue
            result, texts = _write(session, config, current, entry.value)
            if result.accepted:
                counts["set"] += 1
                new = format_param_value(result.requested, current.param_type)
                on_vehicle[entry.name] = ParamValue(name=current.name, value=result.requested,
                                                    param_type=current.param_type, index=current.index)
                print(f"{where}: {current.text} -> {new}", file=out)
                for text in texts:
                    print(f"{where}: vehicle: {text}", file=err)
            elif result.timed_out:
                counts["timed out"] += 1
                print(f"{where} = {entry.text}: no PARAM_VALUE echo after {result.attempts} PARAM_SETs "
                      f"(it may or may not be set)", file=err)
            else:
                counts["refused"] += 1
                assert result.value is not None
                kept = format_param_value(result.value, current.param_type)
                reason = f": {'; '.join(texts)}" if texts else ""
                print(f"{where} = {entry.text}: refused by the vehicle, kept {kept}{reason}", file=err)
    except KeyboardInterrupt:
        print(f"interrupted; so far: {summary()}", file=err)
        raise
    print(summary(), file=out)
    if counts["timed out"]:
        return cli.EXIT_TIMEOUT
    if counts["refused"] or counts["unknown"]:
        return cli.EXIT_REFUSED
    return cli.EXIT_OK


__all__ = ["do_param", "fetch_list", "load_param_file"]
