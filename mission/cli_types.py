"""argparse value types shared by the command-line programs (their errors name the option
through argparse, exit status 2), and their plain-text ``--help`` descriptions (:func:`plain_help`)."""

from __future__ import annotations

import argparse
import math
import re
from collections.abc import Callable


def finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def non_negative(text: str) -> float:
    value = finite(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value


def positive(text: str) -> float:
    value = finite(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def probability(text: str) -> float:
    value = finite(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text!r}")
    return value


def int_in(lo: int, hi: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text, 10)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be in {lo}..{hi}, got {text!r}")
        return value

    parse.__name__ = "integer"  # argparse names the type in "invalid integer value"
    return parse


_RST_ROLE = re.compile(r":[A-Za-z]+(?::[A-Za-z]+)?:`~?([^`<]*?)(?:\s*<[^>]*>)?`")
_RST_LITERAL = re.compile(r"``(.+?)``", re.DOTALL)
_RST_DEFAULT_ROLE = re.compile(r"`([^`]+)`")


def plain_help(doc: str | None) -> str:
    """The first paragraph of a module docstring as plain text, for an argparse description:
    RST roles (:func:`x`, :mod:`x`, :class:`~a.B` -> B) and inline literals (``x``) lose their
    markup, so that ``--help`` reads as text."""
    text = (doc or "").strip().split("\n\n")[0]

    def role(match: re.Match) -> str:
        target = match.group(1).strip()
        return target.rsplit(".", 1)[-1] if match.group(0).split("`", 1)[1].startswith("~") else target

    text = _RST_ROLE.sub(role, text)
    text = _RST_LITERAL.sub(r"\1", text)
    return _RST_DEFAULT_ROLE.sub(r"\1", text)
