"""The store of finished runs: JSON Lines, one record per line, appended by one writer.

Each record is written as one line and fsync'ed before the next, so an interruption (Ctrl-C, a
killed client, a power cut) loses at most the line being written. That torn last line (no
newline, or not JSON) is skipped by the reader, and cut off before the writer appends again, so
the next record starts on a line of its own. Records are keyed by ``run_id``
(:func:`campaign.spec.run_hash`): :meth:`RunStore.append` refuses a run already stored, so every
run is in the store once however often it was computed (Dask retries, a re-run campaign). An
advisory lock (``flock``) keeps a second campaign from writing the same file at the same time.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
from collections.abc import Iterator
from pathlib import Path

log = logging.getLogger(__name__)


class StoreLockedError(RuntimeError):
    """Another process holds the store's write lock."""


def read_records(path: Path) -> Iterator[dict]:
    """The records of a store, skipping a torn last line (and, with a warning, any other line
    that is not a JSON object with a ``run_id``)."""
    path = Path(path)
    if not path.exists():
        return
    with open(path, "rb") as f:
        data = f.read()
    lines = data.split(b"\n")
    torn_tail = lines.pop()  # after the last newline: b"" for a clean file
    if torn_tail:
        log.warning("%s: ignoring a torn last line (%d bytes: an interrupted write)", path, len(torn_tail))
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except ValueError:
            log.warning("%s:%d: not JSON, skipped", path, number)
            continue
        if not isinstance(record, dict) or "run_id" not in record:
            log.warning("%s:%d: not a run record, skipped", path, number)
            continue
        yield record


class RunStore:
    """The append side of a store (one per campaign invocation); a context manager."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "a+b")
        try:
            fcntl.flock(self._file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._file.close()
            raise StoreLockedError(f"{self.path}: another lauv-campaign is writing this store") from None
        self._repair_tail()
        self.records: dict[str, dict] = {}
        for record in read_records(self.path):
            self.records.setdefault(record["run_id"], record)  # the first copy wins, as append does

    def _repair_tail(self) -> None:
        """Cut a torn last line off so the next record starts on a line of its own."""
        f = self._file
        f.seek(0, os.SEEK_END)
        size = f.tell()
        if size == 0:
            return
        f.seek(max(0, size - (1 << 20)))
        tail = f.read()
        if tail.endswith(b"\n"):
            return
        cut = tail.rfind(b"\n")
        keep = size - len(tail) + cut + 1 if cut >= 0 else 0
        if cut < 0 and size > len(tail):  # a torn line over 1 MiB long: find its start the slow way
            f.seek(0)
            keep = f.read().rfind(b"\n") + 1
        log.warning("%s: cutting a torn last line (%d bytes) off before appending", self.path, size - keep)
        f.truncate(keep)
        os.fsync(f.fileno())

    def __contains__(self, run_id: str) -> bool:
        return run_id in self.records

    def __len__(self) -> int:
        return len(self.records)

    def append(self, record: dict) -> bool:
        """Write ``record`` durably; False (and nothing written) if its run is already stored."""
        run_id = record["run_id"]
        if run_id in self.records:
            return False
        line = json.dumps(record, separators=(",", ":"), allow_nan=True).encode() + b"\n"
        self._file.seek(0, os.SEEK_END)
        self._file.write(line)
        self._file.flush()
        os.fsync(self._file.fileno())
        self.records[run_id] = record
        return True

    def close(self) -> None:
        if not self._file.closed:
            fcntl.flock(self._file.fileno(), fcntl.LOCK_UN)
            self._file.close()

    def __enter__(self) -> RunStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
