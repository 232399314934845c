"""Every console script's --help is plain text: no RST markup from the module docstrings
(double backquotes, :func:/:mod:/:class: roles) reaches the reader."""

from __future__ import annotations

import argparse
import importlib
import re
import sys
import tomllib
from pathlib import Path

import pytest

from mission.cli_types import plain_help

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
MARKUP = re.compile(r"``|:(?:func|mod|class|meth|attr|data|obj|exc):")


def _entry_point(name: str):
    module, _, func = SCRIPTS[name].partition(":")
    return importlib.import_module(module), func


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_help_is_plain_text(name, monkeypatch, capsys):
    module, func = _entry_point(name)
    monkeypatch.setattr(sys, "argv", [name, "--help"])
    with pytest.raises(SystemExit) as info:
        getattr(module, func)()
    assert info.value.code in (0, None)
    text = capsys.readouterr().out
    assert text.startswith("usage:") and name in text
    assert not MARKUP.search(text), text
    # Subcommands too (lauv-mission upload --help, ...).
    parser = getattr(module, "build_parser", None)
    if parser is not None:
        for action in parser()._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub, sub_parser in action.choices.items():
                    assert not MARKUP.search(sub_parser.format_help()), f"{name} {sub}"


def test_plain_help_strips_roles_and_literals():
    doc = """``lauv-x``: reads :mod:`mission.maps`, calls :func:`evaluate` and
    :class:`~telemetry.monitor.MonitorState` on ``lauv/**`` and `text`.

    Not this paragraph."""
    assert plain_help(doc) == ("lauv-x: reads mission.maps, calls evaluate and\n"
                               "    MonitorState on lauv/** and text.")
    assert plain_help(None) == ""
