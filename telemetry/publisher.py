"""The one Zenoh adapter of a process: a session, its publishers, a liveliness token, queryables.

The control loop only ever calls :meth:`TelemetryPublisher.publish` (or :meth:`~TelemetryPublisher.due`
first, to skip building a message that would not be sent). ``publish`` checks the key's rate,
caches the message for the queryables and appends it to a bounded deque: no encoding, no I/O,
no lock, no Zenoh call. When the deque is full the OLDEST sample is dropped (and counted):
telemetry is worth less the older it gets, and the loop must never wait for it.

A single worker thread does everything else: JSON/binary encoding, ``put`` with
``CongestionControl.DROP`` (a stalled subscriber or a congested link drops samples in Zenoh
instead of blocking), the re-sends of latched keys (the route), and the answers to queries. The
queryable callbacks run on Zenoh's threads, so they only append the query to a deque; the
worker replies (``query.reply`` then ``query.drop``, which finalises it for the querier).

Start-up (:meth:`TelemetryPublisher.open`): a bad option or config file raises
:class:`~telemetry.options.TelemetryConfigError`. If the session cannot be opened (client mode
and nothing listening at the endpoint, a listen port in use) it raises
:class:`TelemetryConnectError`, unless the options say ``optional``: then it logs one warning
and returns a disabled publisher. In peer mode an unreachable endpoint is not an error: the
session opens and Zenoh keeps retrying in the background.

``close()`` is bounded: the worker drains what is queued, closes the session (which removes the
liveliness token) and is waited for at most ``timeout_s``; a worker still stuck then is left
behind (it is a daemon thread) with a warning, and the process goes on.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from mission.ratelimit import RateLimitedLog
from telemetry.keys import (
    DEFAULT_KEYS,
    HEALTH,
    MISSION,
    NAV,
    PLAN,
    QUERYABLES,
    ROUTE,
    TRUTH,
    KeySpec,
    Role,
    alive_key,
    check_system_id,
    key_expr,
    keys_for,
)
from telemetry.options import TelemetryError, ZenohOptions, build_config, clean_zenoh_error, describe_config
from telemetry.schemas import Message, ParticleCloudV1, StatusV1

if TYPE_CHECKING:
    import zenoh


log = logging.getLogger(__name__)

__all__ = ["TelemetryConnectError", "PublisherStats", "TelemetryPublisher", "package_version"]

DEFAULT_QUEUE_SIZE = 256
WORKER_POLL_S = 0.02  # the worker's batching period: telemetry latency <= 20 ms, no wake-up per sample
ERROR_LOG_INTERVAL_S = 10.0


class TelemetryConnectError(TelemetryError):
    """The Zenoh session could not be opened (e.g. client mode and no router at the endpoint)."""


def package_version() -> str:
    try:
        from importlib.metadata import PackageNotFoundError, version

        return version("lauv-terrain-nav")
    except PackageNotFoundError:  # running from a source tree that was never installed
        return "unknown"


@dataclass(frozen=True, kw_only=True)
class PublisherStats:
    enqueued: int  # accepted by publish()
    skipped: int  # publish() calls refused by the key's rate
    dropped: int  # accepted but pushed out of the full queue (drop-oldest)
    published: int  # put to Zenoh by the worker (including latched re-sends)
    send_errors: int
    queries: int
    queued: int


@dataclass
class _KeyState:
    spec: KeySpec
    last_s: float = -math.inf  # clock time of the last accepted sample
    last_change: tuple | None = None


class TelemetryPublisher:
    """See the module docstring. Build with :meth:`open` (or :meth:`disabled`)."""

    def __init__(
        self,
        *,
        system_id: int,
        role: Role,
        session: zenoh.Session | None = None,
        specs: Mapping[str, KeySpec] | None = None,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        clock_s: Callable[[], float] = time.monotonic,
        worker_poll_s: float = WORKER_POLL_S,
    ) -> None:
        check_system_id(system_id)
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        self.system_id = system_id
        self.role: Role = role
        self._clock_s = clock_s
        self._start_s = clock_s()
        self._keys = keys_for(role, dict(specs) if specs is not None else None)
        self._state = {suffix: _KeyState(spec) for suffix, spec in self._keys.items()}
        self._queue: collections.deque[tuple[str, Message | ParticleCloudV1]] = collections.deque(maxlen=queue_size)
        self._queries: collections.deque[tuple[str, Any]] = collections.deque()
        self._latest: dict[str, Message | ParticleCloudV1] = {}
        self._latest_time_s = math.nan
        self._last_publish_s = -math.inf
        self._enqueued = 0
        self._skipped = 0
        self._dropped = 0
        self._published = 0
        self._send_errors = 0
        self._n_queries = 0
        self._version = package_version()
        self._session = session
        self._enabled = session is not None
        self._closed = False
        self._stop = threading.Event()
        self._poll_s = worker_poll_s
        self._ratelog = RateLimitedLog(log, ERROR_LOG_INTERVAL_S)
        self._worker: threading.Thread | None = None
        self._publishers: dict[str, Any] = {}
        self._latched: dict[str, tuple[bytes, float]] = {}  # suffix -> (payload, clock time sent)
        self._token: Any = None
        self._queryables: list[Any] = []
        if session is not None:
            self._declare(session)
            self._worker = threading.Thread(target=self._run, name=f"lauv-telemetry-{role}", daemon=True)
            self._worker.start()

    # --- construction ---------------------------------------------------------------------------
    @classmethod
    def disabled(cls, *, system_id: int, role: Role, specs: Mapping[str, KeySpec] | None = None) -> TelemetryPublisher:
        """A publisher that accepts every call and sends nothing (``--no-zenoh``)."""
        return cls(system_id=system_id, role=role, session=None, specs=specs)

    @classmethod
    def open(
        cls,
        options: ZenohOptions,
        *,
        system_id: int,
        role: Role,
        periods_s: Mapping[str, float] | None = None,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        clock_s: Callable[[], float] = time.monotonic,
    ) -> TelemetryPublisher:
        """Open the session for ``options`` (see the module docstring for what fails how).

        ``periods_s`` overrides the default period of some keys, e.g. ``{"nav": 0.02}``.
        """
        specs = dict(DEFAULT_KEYS)
        for suffix, period in (periods_s or {}).items():
            if suffix not in specs:
                raise ValueError(f"unknown telemetry key {suffix!r} (one of {', '.join(specs)})")
            specs[suffix] = dataclasses.replace(specs[suffix], period_s=float(period))
        if not options.enabled:
            log.info("telemetry off (--no-zenoh)")
            return cls.disabled(system_id=system_id, role=role, specs=specs)
        import zenoh

        conf = build_config(options)  # TelemetryConfigError: never "optional", it is the operator's mistake
        described = describe_config(conf)
        try:
            session = zenoh.open(conf)
        except zenoh.ZError as exc:
            reason = clean_zenoh_error(exc)
            if "Address already in use" in reason:
                hint = "another process listens there: give another --zenoh-listen"
            elif "Unable to connect" in reason:
                hint = ("is a Zenoh router or the autopilot listening there? --zenoh-mode peer keeps retrying in "
                        "the background; --zenoh-optional runs without telemetry; --no-zenoh turns it off")
            else:
                hint = "--zenoh-optional runs without telemetry; --no-zenoh turns it off"
            message = f"cannot open the Zenoh session ({described}): {reason}"
            if options.optional:
                log.warning("%s; telemetry off (--zenoh-optional)", message)
                return cls.disabled(system_id=system_id, role=role, specs=specs)
            raise TelemetryConnectError(f"{message}; {hint}") from None
        try:
            publisher = cls(system_id=system_id, role=role, session=session, specs=specs, queue_size=queue_size,
                            clock_s=clock_s)
        except BaseException:
            session.close()
            raise
        log.info("telemetry on lauv/%d/ as %s (%s)", system_id, role, described)
        return publisher

    def _declare(self, session: zenoh.Session) -> None:
        import zenoh

        try:
            for suffix, spec in self._keys.items():
                encoding = zenoh.Encoding(spec.message_type.MIME).with_schema(spec.message_type.SCHEMA)
                self._publishers[suffix] = session.declare_publisher(
                    key_expr(self.system_id, suffix),
                    encoding=encoding,
                    congestion_control=zenoh.CongestionControl.DROP,
                )
            for suffix in QUERYABLES[self.role]:
                # The callback runs on a Zenoh thread: hand the query over, nothing else.
                self._queryables.append(session.declare_queryable(
                    key_expr(self.system_id, suffix), lambda query, s=suffix: self._queries.append((s, query))
                ))
            self._token = session.liveliness().declare_token(alive_key(self.system_id, self.role))
        except zenoh.ZError as exc:
            raise TelemetryConnectError(f"cannot declare the telemetry keys: {clean_zenoh_error(exc)}") from None

    # --- the hot path ---------------------------------------------------------------------------
    @property
    def enabled(self) -> bool:
        return self._enabled

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(self._keys)

    def due(self, suffix: str) -> bool:
        """Would a sample of this key be sent now by time? (False when disabled or for keys that
        only go out on change, like the route.) Lets the caller skip building the message."""
        st = self._state[suffix]
        period = st.spec.period_s
        return self._enabled and not math.isinf(period) and self._clock_s() - st.last_s >= period

    def publish(self, suffix: str, message: Message | ParticleCloudV1) -> bool:
        """Queue ``message`` on ``lauv/<id>/<suffix>`` if the key's rate allows; never blocks.

        Returns True when the sample was queued. Raises for a key this role does not publish or
        a message of the wrong type (wiring mistakes), even when telemetry is off.
        """
        st = self._state.get(suffix)
        if st is None:
            raise ValueError(f"{suffix!r} is not a {self.role} telemetry key (one of {', '.join(self._keys)})")
        spec = st.spec
        if type(message) is not spec.message_type:
            raise TypeError(f"{suffix} takes {spec.message_type.__name__}, got {type(message).__name__}")
        if not self._enabled:
            return False
        now = self._clock_s()
        since = now - st.last_s
        if since < spec.period_s:
            if not (spec.on_change and since >= spec.min_gap_s and message.change_key() != st.last_change):  # type: ignore[union-attr]
                self._skipped += 1
                return False
        st.last_s = now
        if spec.on_change:
            st.last_change = message.change_key()  # type: ignore[union-attr]
        self._latest[suffix] = message
        if spec.latch_repeat_s is None:  # a route carries the time it was planned, not "now"
            self._latest_time_s = message.time_s
        self._last_publish_s = now
        if len(self._queue) == self._queue.maxlen:
            self._dropped += 1  # deque(maxlen) pushes the oldest out on append
        self._queue.append((suffix, message))
        self._enqueued += 1
        return True

    def latest(self, suffix: str) -> Message | ParticleCloudV1 | None:
        return self._latest.get(suffix)

    def stats(self) -> PublisherStats:
        return PublisherStats(
            enqueued=self._enqueued, skipped=self._skipped, dropped=self._dropped, published=self._published,
            send_errors=self._send_errors, queries=self._n_queries, queued=len(self._queue),
        )

    def status(self) -> StatusV1:
        """What the status queryable answers (also usable locally)."""
        now = self._clock_s()
        latest = self._latest
        return StatusV1(
            time_s=self._latest_time_s,
            system_id=self.system_id,
            role=self.role,
            version=self._version,
            pid=os.getpid(),
            wall_uptime_s=now - self._start_s,
            last_publish_age_s=None if math.isinf(self._last_publish_s) else now - self._last_publish_s,
            published=self._published,
            dropped=self._dropped,
            send_errors=self._send_errors,
            keys=tuple(key_expr(self.system_id, s) for s in self._keys),
            nav=latest.get(NAV),  # type: ignore[arg-type]
            mission=latest.get(MISSION),  # type: ignore[arg-type]
            health=latest.get(HEALTH),  # type: ignore[arg-type]
            truth=latest.get(TRUTH),  # type: ignore[arg-type]
        )

    # --- lifecycle ------------------------------------------------------------------------------
    def close(self, timeout_s: float = 2.0) -> None:
        """Flush, close the session (the liveliness token goes with it); waits at most ``timeout_s``."""
        if self._closed:
            return
        self._closed = True
        self._enabled = False
        self._stop.set()
        worker = self._worker
        if worker is not None:
            worker.join(timeout_s)
            if worker.is_alive():
                log.warning("telemetry worker did not stop within %.1f s; leaving it behind", timeout_s)
        stats = self.stats()
        if self._session is not None:
            log.info("telemetry closed: %d published, %d dropped, %d skipped by rate, %d send errors",
                     stats.published, stats.dropped, stats.skipped, stats.send_errors)

    def __enter__(self) -> TelemetryPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- the worker -----------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            while True:
                stopping = self._stop.wait(self._poll_s)
                self._drain()
                self._answer_queries()
                if stopping:
                    break
                self._repeat_latched()
        except Exception:  # a bug here must not go unnoticed, but must not take the process down
            log.exception("telemetry worker failed; telemetry stops")
        finally:
            self._teardown()

    def _put(self, suffix: str, payload: bytes) -> None:
        try:
            self._publishers[suffix].put(payload)
            self._published += 1
        except Exception as exc:  # zenoh.ZError, or a session closed under us
            self._send_errors += 1
            self._ratelog(logging.WARNING, f"put:{suffix}", "telemetry put on %s failed: %s", suffix,
                          clean_zenoh_error(exc))

    def _drain(self) -> None:
        queue = self._queue
        while queue:
            try:
                suffix, message = queue.popleft()
            except IndexError:
                return
            try:
                payload = message.to_bytes() if isinstance(message, ParticleCloudV1) else message.to_json_bytes()
            except (TypeError, ValueError) as exc:  # a non-encodable value: an adapter bug
                self._send_errors += 1
                self._ratelog(logging.ERROR, f"encode:{suffix}", "cannot encode %s: %s", suffix, exc)
                continue
            self._put(suffix, payload)
            if self._keys[suffix].latch_repeat_s is not None:
                self._latched[suffix] = (payload, self._clock_s())

    def _repeat_latched(self) -> None:
        now = self._clock_s()
        for suffix, (payload, sent_s) in list(self._latched.items()):
            repeat = self._keys[suffix].latch_repeat_s
            if repeat is not None and now - sent_s >= repeat:
                self._put(suffix, payload)
                self._latched[suffix] = (payload, now)

    def _answer_queries(self) -> None:
        while self._queries:
            try:
                suffix, query = self._queries.popleft()
            except IndexError:
                return
            self._n_queries += 1
            try:
                self._answer(suffix, query)
            except Exception as exc:
                self._ratelog(logging.WARNING, f"query:{suffix}", "cannot answer a query on %s: %s", suffix,
                              clean_zenoh_error(exc))
            finally:
                try:
                    query.drop()  # finalises the query: the querier's get() completes now
                except Exception:
                    pass

    def _answer(self, suffix: str, query: Any) -> None:
        key = key_expr(self.system_id, suffix)
        if suffix == PLAN:
            route = self._latest.get(ROUTE)
            if route is None:
                query.reply_err(json.dumps({"error": "no route planned yet"}).encode(), encoding="application/json")
                return
            query.reply(key, route.to_json_bytes(), encoding=type(route).encoding())  # type: ignore[union-attr]
            return
        status = self.status()
        query.reply(key, status.to_json_bytes(), encoding=StatusV1.encoding())

    def _teardown(self) -> None:
        while self._queries:  # unanswered queries must still be finalised
            try:
                self._queries.popleft()[1].drop()
            except Exception:
                pass
        if self._session is not None:
            try:
                self._session.close()
            except Exception as exc:
                log.warning("closing the Zenoh session: %s", clean_zenoh_error(exc))
