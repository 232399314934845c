"""Reading files and JSON with bounds, so that no input can exhaust memory or the stack.

The standard library's JSON parser recurses once per nesting level: ``"[" * 100000`` raises
RecursionError (not the ValueError callers handle), and ``read_text`` on a multi-gigabyte file,
or on a FIFO someone put in its place, either exhausts memory or blocks. The state files and
mission files of this project are small and shallow, so both are refused before parsing:

- :func:`read_file_bounded`: a regular file of at most ``max_bytes`` (opened non-blocking, so a
  FIFO or device is refused instead of hanging the caller);
- :func:`loads_bounded`: ``json.loads`` after a linear pre-scan that measures the bracket
  nesting depth outside string literals, refused above ``max_depth``.

Everything refused raises :class:`InputLimitError` (a ValueError) with a message for a person.
"""

from __future__ import annotations

import json
import os
import re
import stat
from typing import Any

import numpy as np

__all__ = ["DEFAULT_MAX_DEPTH", "InputLimitError", "json_nesting_depth", "loads_bounded", "read_file_bounded"]

# A QGroundControl plan is about 5 levels deep, the parameter store 2; 64 leaves room for any
# honest file and is far below the interpreter's recursion limit (1000).
DEFAULT_MAX_DEPTH = 64

# A JSON string literal (escapes included); the unrolled form has no nested quantifier, so the
# scan stays linear on any input. DOTALL: a backslash before a newline is consumed too (the
# parser refuses it anyway, but it must not make the scan miss a closing quote).
_STRING_RE = re.compile(r'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)
_SCAN_CHUNK = 1 << 20  # bytes per step of the depth scan


class InputLimitError(ValueError):
    """Input refused before it was parsed: too large, too deeply nested, or not a regular file."""


def read_file_bounded(path: str | os.PathLike[str], *, max_bytes: int) -> bytes:
    """The bytes of the regular file ``path``; InputLimitError beyond ``max_bytes``, OSError as usual."""
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    fd = os.open(path, flags)
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise InputLimitError("not a regular file")
        if info.st_size > max_bytes:
            raise InputLimitError(f"{info.st_size} bytes, larger than the {max_bytes} bytes accepted")
        chunks: list[bytes] = []
        total = 0
        # Read to EOF but never more than max_bytes + 1: the file may grow while it is read.
        while total <= max_bytes:
            chunk = os.read(fd, min(1 << 20, max_bytes + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
        if total > max_bytes:
            raise InputLimitError(f"larger than the {max_bytes} bytes accepted")
        return b"".join(chunks)
    finally:
        os.close(fd)


def json_nesting_depth(text: str) -> int:
    """The deepest ``[``/``{`` nesting of ``text``, counting brackets outside string literals.

    For valid JSON this is exact. For invalid JSON it never under-counts the depth the parser
    reaches before its first error (up to that error both see the same string literals), so a
    limit on it bounds the parser's recursion on any input.
    """
    # Bytes, not characters: in UTF-8 every byte of a multi-byte character is >= 0x80, so the
    # four ASCII bracket codes are found exactly, and numpy scans megabytes in milliseconds.
    # In chunks, so the scan's memory stays a few megabytes whatever the input's size.
    data = np.frombuffer(_STRING_RE.sub("", text).encode("utf-8", errors="surrogatepass"), dtype=np.uint8)
    level = deepest = 0
    for start in range(0, data.size, _SCAN_CHUNK):
        codes = data[start : start + _SCAN_CHUNK]
        steps = ((codes == ord("[")) | (codes == ord("{"))).astype(np.int32)
        steps -= (codes == ord("]")) | (codes == ord("}"))
        running = np.cumsum(steps, dtype=np.int64) + level
        deepest = max(deepest, int(running.max()))
        level = int(running[-1])
    return deepest


def loads_bounded(text: str, *, max_depth: int = DEFAULT_MAX_DEPTH) -> Any:
    """``json.loads(text)``, refusing nesting deeper than ``max_depth`` (InputLimitError).

    Raises ValueError for anything that is not acceptable JSON: json.JSONDecodeError (with
    line and column), InputLimitError, or the json module's own ValueError (an integer literal
    of more than 4300 digits)."""
    depth = json_nesting_depth(text)
    if depth > max_depth:
        raise InputLimitError(f"JSON nested {depth} levels deep, more than the {max_depth} accepted")
    return json.loads(text)
