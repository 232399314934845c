"""Child processes for SITL: own process group, READY handshake, whole-group teardown.

Readiness is by handshake, never by sleeping: each program prints one READY line on stdout once
its sockets are bound (``LAUV-SIM READY udp://...``, ``LAUV-AUTOPILOT READY gcs=... sim=...``);
:meth:`ChildProcess.wait_ready` returns the line or raises with the program's stderr tail. A
reader thread keeps draining stdout afterwards so a chatty child can never block on a full pipe.
"""

from __future__ import annotations

import logging
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

SIM_READY_RE = re.compile(r"^LAUV-SIM READY (?P<url>udp://\S+) sysid=(?P<sysid>\d+) map=(?P<map>\S+)")
AUTOPILOT_READY_RE = re.compile(r"^LAUV-AUTOPILOT READY gcs=(?P<gcs>\S+) sim=(?P<sim>\S+) sysid=(?P<sysid>\d+)"
                                r"(?: secure=(?P<secure>\S+))?")


class ChildError(RuntimeError):
    """A child process failed to start or become ready."""


@dataclass(frozen=True)
class SimReady:
    url: str
    host: str
    port: int
    sysid: int
    map_name: str


@dataclass(frozen=True)
class AutopilotReady:
    gcs_urls: tuple[str, ...]
    sim_url: str
    sysid: int
    secure_urls: tuple[str, ...] = ()  # --secure-gcs links (SETUP_SIGNING accepted there)

    def udpin_port(self) -> int:
        for url in self.gcs_urls:
            if url.startswith("udpin://"):
                return int(url.rsplit(":", 1)[1])
        raise ChildError(f"the autopilot has no udpin link: {self.gcs_urls}")

    def secure_udpin_port(self) -> int:
        for url in self.secure_urls:
            if url.startswith("udpin://"):
                return int(url.rsplit(":", 1)[1])
        raise ChildError(f"the autopilot has no secure udpin link: {self.secure_urls}")


def _host_port(url: str) -> tuple[str, int]:
    rest = url.split("://", 1)[1]
    host, port = rest.rsplit(":", 1)
    return host.strip("[]"), int(port)


class ChildProcess:
    """One program in its own session (process group), stderr to a log file."""

    def __init__(self, name: str, argv: Sequence[str], *, log_path: Path, env: dict[str, str] | None = None) -> None:
        self.name = name
        self.argv = list(argv)
        self.log_path = Path(log_path)
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._stderr = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            self.argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            start_new_session=True,  # its own process group: one killpg tears everything down
            env=env,
            text=True,
            bufsize=1,
        )
        self._lines: queue.Queue[str | None] = queue.Queue()
        self.stdout_lines: list[str] = []
        self._reader = threading.Thread(target=self._read, name=f"{name}-stdout", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            line = line.rstrip("\n")
            self.stdout_lines.append(line)
            self._lines.put(line)
        self._lines.put(None)

    def stderr_tail(self, n_chars: int = 3000) -> str:
        try:
            self._stderr.flush()
            return self.log_path.read_text(errors="replace")[-n_chars:]
        except OSError:
            return ""

    def wait_line(self, pattern: re.Pattern[str], timeout_s: float) -> re.Match[str]:
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise ChildError(f"{self.name}: no READY line within {timeout_s:g} s\n{self.stderr_tail()}")
            try:
                line = self._lines.get(timeout=remaining)
            except queue.Empty:
                continue
            if line is None:
                code = self.proc.wait()
                raise ChildError(f"{self.name} exited with status {code} before READY\n{self.stderr_tail()}")
            m = pattern.match(line)
            if m:
                return m

    @property
    def running(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """SIGTERM to the whole group, then SIGKILL if it does not go; returns the exit status."""
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.kill()
        self._close()
        return self.proc.returncode

    def kill(self) -> None:
        """SIGKILL to the whole group (a crash, as far as the others can tell)."""
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        try:
            self.proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            log.error("%s (pid %d) did not die", self.name, self.proc.pid)
        self._close()

    def _close(self) -> None:
        self._reader.join(timeout=1.0)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        if not self._stderr.closed:
            self._stderr.close()


def python_module(module: str, *args: str) -> list[str]:
    """argv to run a module of this project with the current interpreter.

    Children started without any Zenoh option get ``--no-zenoh``: the autopilot's default is
    to listen on tcp/127.0.0.1:7447, and two of them (tests, benchmarks) cannot share that port.
    ``lauv-sitl`` always passes its Zenoh options explicitly.
    """
    if module in ("autopilot", "sim_vehicle") and not any(a.startswith("--zenoh") or a == "--no-zenoh" for a in args):
        args = (*args, "--no-zenoh")
    return [sys.executable, "-m", module, *args]


def start_sim(args: Sequence[str], *, log_path: Path, ready_timeout_s: float = 30.0) -> tuple[ChildProcess, SimReady]:
    child = ChildProcess("lauv-sim", python_module("sim_vehicle", *args), log_path=log_path)
    try:
        m = child.wait_line(SIM_READY_RE, ready_timeout_s)
    except BaseException:
        child.stop()
        raise
    host, port = _host_port(m["url"])
    return child, SimReady(url=m["url"], host=host, port=port, sysid=int(m["sysid"]), map_name=m["map"])


def start_autopilot(
    args: Sequence[str], *, log_path: Path, ready_timeout_s: float = 30.0
) -> tuple[ChildProcess, AutopilotReady]:
    child = ChildProcess("lauv-autopilot", python_module("autopilot", *args), log_path=log_path)
    try:
        m = child.wait_line(AUTOPILOT_READY_RE, ready_timeout_s)
    except BaseException:
        child.stop()
        raise
    return child, AutopilotReady(gcs_urls=tuple(m["gcs"].split(",")), sim_url=m["sim"], sysid=int(m["sysid"]),
                                 secure_urls=tuple(m["secure"].split(",")) if m["secure"] else ())
