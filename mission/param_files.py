"""Parameter files: MAVProxy's ``.parm`` (``NAME VALUE``) and Mission Planner's ``.param`` (``NAME,VALUE``).

**Reading** follows the rules of MAVProxy's own reader (pymavlink ``mavparm.MAVParmDict.load``, which
MAVProxy's ``param load`` calls), so that a file means the same thing to both:

- everything from the first ``#`` on a line is a comment; the rest is stripped, and a line left
  empty is skipped (line ends: ``\\n``, ``\\r\\n`` or ``\\r``, as Python's text files read them);
- every ``,`` becomes a space, and the line is split on runs of whitespace: so ``NAME VALUE``,
  ``NAME<TAB>VALUE``, ``NAME,VALUE`` and ``NAME, VALUE`` are the same. Exactly two fields;
- a value starting with ``0x`` or ``0X`` is hexadecimal (``int(value[2:], 16)``), any other is
  Python's ``float(value)`` (``1``, ``-2.5``, ``1e-3``).

Where MAVProxy prints ``Invalid line`` and carries on (or raises on a bad number), this reader
refuses the whole file (:class:`ParamFileError`, every problem with its line), because a load that
quietly skips a line leaves the vehicle half configured. It also refuses what MAVProxy would
pass on to the vehicle although no vehicle can take it: a name that is not 1..16 ASCII
characters (the size of PARAM_SET.param_id), a value that is not finite or does not fit a float32
(PARAM_SET.param_value), and the same name twice with different values. Whether a name exists on
the vehicle and whether it takes the value is the vehicle's to say (``lauv-mission param load``).

**Writing** is MAVProxy's ``param save`` form, ``NAME`` padded to 16 characters, a space, the
value, after a ``#`` header line. Values are written so that the float32 the vehicle holds comes
back exactly: integer-typed parameters (MAV_PARAM_TYPE_UINT8..INT64) as integers without a decimal
point, real ones as the shortest decimal text of their float32 with at least one decimal
(``2.0``, ``0.3``, ``1e-07``). MAVProxy writes ``%f`` (six decimals), which does not round-trip.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from mission.bounded_json import InputLimitError, read_file_bounded
from mission.mission_files import _fmt_f32, write_text_atomically
from mission.mission_items import FLOAT32_MAX

PARAM_ID_LEN = 16  # PARAM_SET / PARAM_VALUE param_id is char[16]
# A parameter file is tens of kB (ArduPilot's ~1500 parameters are ~40 kB); 4 MiB is not one.
MAX_FILE_BYTES = 4 << 20
MAX_PROBLEMS_SHOWN = 20
_SHOW_CHARS = 40

INTEGER_PARAM_TYPES = frozenset({
    mavlink.MAV_PARAM_TYPE_UINT8, mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_UINT16,
    mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_UINT32, mavlink.MAV_PARAM_TYPE_INT32,
    mavlink.MAV_PARAM_TYPE_UINT64, mavlink.MAV_PARAM_TYPE_INT64,
})


@dataclass(frozen=True)
class FileProblem:
    line: int  # 1-based; 0 = the file as a whole
    problem: str


class ParamFileError(ValueError):
    """A parameter file that cannot be used; ``problems`` lists each one with its line."""

    def __init__(self, source: str, problems: Iterable[FileProblem]) -> None:
        self.source = source
        self.problems = tuple(problems)
        shown = [f"{source}:{p.line}: {p.problem}" if p.line else f"{source}: {p.problem}"
                 for p in self.problems[:MAX_PROBLEMS_SHOWN]]
        if len(self.problems) > MAX_PROBLEMS_SHOWN:
            shown.append(f"{source}: ... and {len(self.problems) - MAX_PROBLEMS_SHOWN} more")
        super().__init__("\n".join(shown))


@dataclass(frozen=True, kw_only=True)
class ParamLine:
    name: str
    value: float
    line: int
    text: str  # the value as written in the file (for messages)


@dataclass(frozen=True, kw_only=True)
class ParamFile:
    entries: tuple[ParamLine, ...]  # in file order, each name once


def _show(text: str) -> str:
    return repr(text if len(text) <= _SHOW_CHARS else text[: _SHOW_CHARS - 3] + "...")


def parse_param_value(text: str) -> float:
    """MAVProxy's number rule (``0x`` hexadecimal, else ``float``); ValueError saying why not."""
    try:
        if text.lower().startswith("0x"):
            number: float = float(int(text[2:], 16))
        else:
            number = float(text)
    except (ValueError, OverflowError):
        raise ValueError(f"value {_show(text)} is not a number") from None
    spelled_infinite = text.lstrip("+-").lower() in ("inf", "infinity", "nan")
    if not math.isfinite(number) and spelled_infinite:
        raise ValueError(f"value {_show(text)} is not a finite number")
    if not math.isfinite(number) or abs(number) > FLOAT32_MAX:  # a literal beyond even float64
        raise ValueError(f"value {_show(text)} does not fit a float32 (PARAM_SET.param_value)")
    return number


def name_problem(name: str) -> str | None:
    """Why ``name`` cannot be a MAVLink parameter name, or None."""
    if not name.isascii() or not name.isprintable():
        return f"name {_show(name)} is not printable ASCII"
    if len(name) > PARAM_ID_LEN:
        return f"name {_show(name)} is longer than {PARAM_ID_LEN} characters (MAVLink's param_id)"
    return None


def parse_param_text(text: str, *, source: str = "<parm>") -> ParamFile:
    """The entries of a ``.parm``/``.param`` text (module docstring); ParamFileError otherwise."""
    problems: list[FileProblem] = []
    entries: dict[str, ParamLine] = {}
    # Python's universal newlines (what MAVProxy's "for line in f" sees), not str.splitlines,
    # which also splits at form feeds and Unicode separators and would shift line numbers.
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    for number, raw in enumerate(lines, start=1):
        line = raw.split("#")[0].strip()
        if not line:
            continue
        fields = line.replace(",", " ").split()
        if len(fields) != 2:
            hint = ""
            if len(fields) == 5 and fields[0].isdigit() and fields[1].isdigit():
                hint = " (this looks like a QGroundControl .params line, which is not read)"
            problems.append(FileProblem(number, f"expected NAME VALUE or NAME,VALUE, got {len(fields)} fields{hint}"))
            continue
        name, value_text = fields
        problem = name_problem(name)
        if problem is not None:
            problems.append(FileProblem(number, problem))
            continue
        try:
            value = parse_param_value(value_text)
        except ValueError as exc:
            problems.append(FileProblem(number, f"{name}: {exc}"))
            continue
        earlier = entries.get(name)
        if earlier is not None:
            if earlier.value != value:
                problems.append(FileProblem(number, f"{name} = {value_text} here but {earlier.text} on line "
                                                    f"{earlier.line}: which one is meant?"))
            continue  # the same value again changes nothing
        entries[name] = ParamLine(name=name, value=value, line=number, text=value_text)
    if problems:
        raise ParamFileError(source, problems)
    return ParamFile(entries=tuple(entries.values()))


def read_param_file(path: str | os.PathLike[str], *, max_bytes: int = MAX_FILE_BYTES) -> ParamFile:
    """Read a parameter file; every failure (unreadable, too large, not UTF-8, malformed) is ParamFileError."""
    source = str(path)
    try:
        data = read_file_bounded(path, max_bytes=max_bytes)
    except OSError as exc:
        raise ParamFileError(source, [FileProblem(0, f"cannot read: {exc.strerror or exc}")]) from None
    except InputLimitError as exc:
        raise ParamFileError(source, [FileProblem(0, str(exc))]) from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise ParamFileError(source, [FileProblem(line, "not UTF-8 text")]) from None
    return parse_param_text(text, source=source)


# --- writing ------------------------------------------------------------------------------------------
def format_param_value(value: float, param_type: int) -> str:
    """The text that reads back (float32) exactly: integers bare, reals with a decimal point."""
    if param_type in INTEGER_PARAM_TYPES and math.isfinite(value) and value == int(value):
        return str(int(value))
    text = _fmt_f32(value)
    if text.lstrip("-").isdigit():  # "2" -> "2.0": a reader can see the parameter is a real one
        text += ".0"
    return text


@dataclass(frozen=True, kw_only=True)
class ParamValue:
    """One parameter as the vehicle reported it (PARAM_VALUE)."""

    name: str
    value: float
    param_type: int
    index: int

    @property
    def text(self) -> str:
        return format_param_value(self.value, self.param_type)


def format_param_lines(params: Iterable[ParamValue]) -> list[str]:
    """``NAME VALUE`` lines as MAVProxy's ``param save`` lays them out (name padded to 16)."""
    return [f"{p.name:<{PARAM_ID_LEN}} {p.text}" for p in params]


def write_param_file(path: str | os.PathLike[str], params: Iterable[ParamValue], *, header: str = "") -> None:
    """Write MAVProxy's ``.parm`` form atomically (temporary file, fsync, rename)."""
    lines = [f"# {line}" for line in header.splitlines()] + format_param_lines(params)
    write_text_atomically(path, "\n".join(lines) + "\n")
