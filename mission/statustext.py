"""Whole STATUSTEXTs from MAVLink 2 chunks: a small sans-I/O reassembler for ground stations.

MAVLink 2's STATUSTEXT carries at most 50 characters; a longer text goes out as several
messages with the same non-zero ``id`` and ``chunk_seq`` 0, 1, 2, ... (the autopilot's
``autopilot.service.telemetry.statustexts``). A text ends with a chunk that is shorter than 50
characters or holds a NUL; ``id`` 0 is a text of its own (MAVLink 1 senders, short texts).
A text whose end never arrives (its last chunk was lost, or it is exactly a multiple of 50
characters long and so has no shorter last chunk: the two cannot be told apart) is flushed as it
is after ``timeout_s`` without a new chunk, ``complete=False``, with ``[...]`` where chunks in
the middle are missing.

:class:`StatustextAssembler` keeps texts in progress per (system, component, id), so chunks of
several senders and several ids may interleave. Feed it every STATUSTEXT (:meth:`add` or
:meth:`add_message`) and call :meth:`poll` now and then; both return the texts they completed.
No sockets and no clock: the caller passes the time.
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["CHUNK_LEN", "DEFAULT_TIMEOUT_S", "GAP", "Statustext", "StatustextAssembler"]

CHUNK_LEN = 50  # STATUSTEXT.text is char[50]
DEFAULT_TIMEOUT_S = 1.0
GAP = "[...]"  # stands for chunks that never arrived


@dataclass(frozen=True)
class Statustext:
    severity: int
    text: str
    sysid: int = 0
    compid: int = 0
    complete: bool = True  # False: flushed by the timeout (its end, or a chunk, was lost)


@dataclass
class _Pending:
    severity: int
    chunks: dict[int, str] = field(default_factory=dict)
    last_seq: int | None = None  # the seq of the terminating chunk, once seen
    updated_s: float = 0.0


def _decode(text: str | bytes) -> tuple[str, bool]:
    """(the text before any NUL, whether a NUL was there)."""
    if isinstance(text, (bytes, bytearray)):
        text = bytes(text).decode("utf-8", "replace")
    head, nul, _ = str(text).partition("\x00")
    return head, bool(nul)


class StatustextAssembler:
    """Chunks in, whole texts out (module docstring)."""

    def __init__(self, *, timeout_s: float = DEFAULT_TIMEOUT_S) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
        self.timeout_s = float(timeout_s)
        self._pending: dict[tuple[int, int, int], _Pending] = {}

    @property
    def pending(self) -> int:
        """Texts still waiting for chunks."""
        return len(self._pending)

    def add(
        self,
        severity: int,
        text: str | bytes,
        *,
        text_id: int = 0,
        chunk_seq: int = 0,
        sysid: int = 0,
        compid: int = 0,
        now_s: float,
    ) -> list[Statustext]:
        """One STATUSTEXT; returns the texts it completed (plus any that timed out by ``now_s``)."""
        out = self.poll(now_s)
        body, had_nul = _decode(text)
        if not text_id:
            out.append(Statustext(int(severity), body, sysid, compid))
            return out
        key = (sysid, compid, int(text_id))
        pending = self._pending.get(key)
        if pending is None:
            pending = self._pending[key] = _Pending(severity=int(severity))
        pending.chunks.setdefault(int(chunk_seq), body)  # a repeated chunk changes nothing
        pending.updated_s = now_s
        if had_nul or len(body) < CHUNK_LEN:
            pending.last_seq = int(chunk_seq) if pending.last_seq is None else min(pending.last_seq, int(chunk_seq))
        if pending.last_seq is not None and all(s in pending.chunks for s in range(pending.last_seq + 1)):
            del self._pending[key]
            out.append(self._join(key, pending, complete=True))
        return out

    def add_message(self, msg, *, now_s: float) -> list[Statustext]:
        """A pymavlink STATUSTEXT (MAVLink 1 ones have no ``id``: each is a text of its own)."""
        src_system = msg.get_srcSystem() if hasattr(msg, "get_srcSystem") else 0
        src_component = msg.get_srcComponent() if hasattr(msg, "get_srcComponent") else 0
        return self.add(
            int(msg.severity), msg.text, text_id=int(getattr(msg, "id", 0) or 0),
            chunk_seq=int(getattr(msg, "chunk_seq", 0) or 0), sysid=src_system, compid=src_component, now_s=now_s,
        )

    def poll(self, now_s: float) -> list[Statustext]:
        """Texts that got no chunk for ``timeout_s``, as far as they came."""
        stale = [key for key, p in self._pending.items() if now_s - p.updated_s >= self.timeout_s]
        return [self._join(key, self._pending.pop(key), complete=False) for key in stale]

    def flush(self) -> list[Statustext]:
        """Every text in progress, as far as it came (e.g. when the link closes)."""
        keys = list(self._pending)
        return [self._join(key, self._pending.pop(key), complete=False) for key in keys]

    @staticmethod
    def _join(key: tuple[int, int, int], pending: _Pending, *, complete: bool) -> Statustext:
        last = pending.last_seq if pending.last_seq is not None else max(pending.chunks)
        parts: list[str] = []
        for seq in range(last + 1):
            if seq in pending.chunks:
                parts.append(pending.chunks[seq])
            elif not parts or parts[-1] != GAP:
                parts.append(GAP)
        return Statustext(pending.severity, "".join(parts), key[0], key[1], complete=complete)
