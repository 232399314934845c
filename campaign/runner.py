"""The runs of a campaign that are not in the store yet, on Dask, appended as they finish.

Where they run:

- ``scheduler=None`` (default): an embedded ``distributed.LocalCluster`` on loopback, one worker
  *process* per CPU this process may use, one thread each (the particle filter's numba kernels
  and numpy are single-threaded by design: processes, not threads, use the cores);
- ``scheduler="tcp://HOST:8786"``: a running Dask scheduler (``dask-scheduler``, e.g.
  docker/compose.yaml's). Loopback only unless ``allow_remote``: a Dask scheduler runs whatever
  its clients send it, so reaching one over a network is a decision, not a default. Its workers
  need the package installed and the spec's map files at the same paths (each run checks the
  file's SHA-256 against the campaign's before flying);
- ``workers=1`` without a scheduler: in this process, one run after another (no cluster).

Only this client writes the store (:class:`campaign.store.RunStore`): results come back with
``as_completed`` and are appended one by one, so a killed worker loses only its in-flight runs.
Dask reschedules those on the other workers (a run may be on up to :data:`ALLOWED_FAILURES`
workers that die; the scheduler's ``distributed.scheduler.allowed-failures``, set here for the
embedded cluster, the scheduler's own config for a remote one), and retries a run that raised
``retries`` times. Each run's Dask key is its hash, and the store refuses a run it has, so every
run ends up in the store exactly once.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from urllib.parse import urlsplit

from campaign.execute import execute_run
from campaign.spec import CampaignRun
from campaign.store import RunStore
from mission.link_url import is_loopback_host

log = logging.getLogger(__name__)

ALLOWED_FAILURES = 3  # workers a run may see die under it before it counts as failed (KilledWorker)
DEFAULT_RETRIES = 2  # re-runs of a run that raised (a SITL pair's start-up can fail transiently)
# One thread per process for every library that could start its own pool inside a worker.
# (LAUV_PF_THREADS: the fast particle filter's own threads, autopilot/pf_kernels.py.)
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1",
              "LAUV_PF_THREADS": "1"}


class SchedulerAddressError(ValueError):
    """A scheduler address that is malformed, or off loopback without allow_remote."""


@dataclass(frozen=True)
class Outcome:
    total: int  # runs in the campaign
    already: int  # in the store before this invocation
    computed: int  # appended by this invocation
    failed: tuple[tuple[str, str], ...] = field(default=())  # (run_id, why)
    wall_s: float = 0.0
    workers: int = 0


def quiet_dask_logs() -> None:
    """Dask's INFO lines (every worker start and stop) drown a campaign's own: warnings only.
    For the command-line programs; a library caller keeps its logging as it set it."""
    import distributed  # noqa: F401 - configures its loggers on import: after that, not before

    for name in ("distributed", "dask"):
        logging.getLogger(name).setLevel(logging.WARNING)


def default_workers() -> int:
    """Worker processes for the embedded cluster: the CPUs this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def local_cluster(n_workers: int):
    """The embedded cluster: ``n_workers`` processes of one thread each, everything on loopback.

    No dashboard; the scheduler's HTTP server (it always has one) on an OS-chosen loopback port,
    so that campaigns side by side do not fight over 8787."""
    from distributed import LocalCluster

    return LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                        scheduler_port=0, dashboard_address=None, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                        env=WORKER_ENV, silence_logs=logging.ERROR)


def check_scheduler(address: str, *, allow_remote: bool) -> str:
    """``tcp://HOST:PORT`` (or tls://); SchedulerAddressError off loopback without allow_remote."""
    parts = urlsplit(address if "://" in address else f"tcp://{address}")
    if parts.scheme not in ("tcp", "tls") or not parts.hostname:
        raise SchedulerAddressError(f"--scheduler {address!r}: give tcp://HOST:PORT (e.g. tcp://127.0.0.1:8786)")
    try:
        parts.port  # noqa: B018 - raises ValueError for a bad port
    except ValueError:
        raise SchedulerAddressError(f"--scheduler {address!r}: bad port") from None
    if not allow_remote and not is_loopback_host(parts.hostname):
        raise SchedulerAddressError(
            f"--scheduler {address!r}: {parts.hostname} is not a loopback address; a Dask scheduler runs what its "
            "clients send, so a remote one needs --allow-remote")
    return f"{parts.scheme}://{parts.netloc}"


def pending_runs(runs: Sequence[CampaignRun], store: RunStore) -> list[CampaignRun]:
    """The runs not in the store, each once (two axes values can resolve to the same run)."""
    seen: set[str] = set()
    out = []
    for run in runs:
        if run.run_id not in store and run.run_id not in seen:
            seen.add(run.run_id)
            out.append(run)
    return out


def run_campaign(runs: Sequence[CampaignRun], store: RunStore, *, scheduler: str | None = None,
                 workers: int | None = None, allow_remote: bool = False, progress: bool = True,
                 retries: int = DEFAULT_RETRIES, desc: str = "runs") -> Outcome:
    """Compute the runs ``store`` does not have and append them (module docstring)."""
    from tqdm import tqdm

    unique = {r.run_id for r in runs}
    todo = pending_runs(runs, store)
    already = len(unique) - len(todo)
    if not todo:
        return Outcome(total=len(unique), already=already, computed=0)
    t0 = time.perf_counter()
    bar = tqdm(total=len(unique), initial=already, desc=desc, unit="run", disable=not progress, file=sys.stderr)
    failed: list[tuple[str, str]] = []
    computed = 0

    def stored(record: dict) -> None:
        nonlocal computed
        computed += store.append(record)
        bar.update()

    try:
        if scheduler is None and (workers or default_workers()) == 1:
            for run in todo:
                try:
                    stored(execute_run(run))
                except Exception as exc:  # noqa: BLE001 - one failed run must not lose the others
                    log.error("run %s (%s) failed: %s", run.run_id[:12], _describe(run), exc)
                    failed.append((run.run_id, f"{type(exc).__name__}: {exc}"))
            n_workers = 1
        else:
            n_workers = _run_on_dask(todo, stored, failed, scheduler=scheduler, workers=workers,
                                     allow_remote=allow_remote, retries=retries)
    finally:
        bar.close()
    return Outcome(total=len(unique), already=already, computed=computed, failed=tuple(failed),
                   wall_s=time.perf_counter() - t0, workers=n_workers)


def _describe(run: CampaignRun) -> str:
    return ", ".join(f"{k} {v}" for k, v in run.labels) + f", seed {run.seed}"


def _run_on_dask(todo: list[CampaignRun], stored, failed: list, *, scheduler: str | None, workers: int | None,
                 allow_remote: bool, retries: int) -> int:
    import dask
    from distributed import Client, as_completed

    cluster = None
    with dask.config.set({"distributed.scheduler.allowed-failures": ALLOWED_FAILURES,
                          # Runs are minutes of CPU in a numba kernel: no "unresponsive event loop" noise.
                          "distributed.admin.tick.limit": "1h"}):
        if scheduler is None:
            n = workers or default_workers()
            cluster = local_cluster(n)
            address = cluster.scheduler_address
        else:
            address = check_scheduler(scheduler, allow_remote=allow_remote)
        try:
            with Client(address, timeout="30s") as client:
                n_workers = len(client.scheduler_info().get("workers", {}))
                log.info("%d run(s) on %s (%d worker(s))", len(todo), address, n_workers)
                by_key = {f"lauv-run-{r.run_id}": r for r in todo}
                futures = client.map(execute_run, todo, key=list(by_key), retries=retries, pure=False)
                try:
                    for future in as_completed(futures):
                        run = by_key[future.key]
                        if future.status == "finished":
                            record = future.result()
                            if record.get("run_id") != run.run_id:  # a worker with other code
                                failed.append((run.run_id, f"the worker returned run {record.get('run_id')}"))
                            else:
                                stored(record)
                        else:
                            exc = future.exception()
                            log.error("run %s (%s) failed: %s", run.run_id[:12], _describe(run), exc)
                            failed.append((run.run_id, f"{type(exc).__name__}: {exc}"))
                        future.release()
                except BaseException:
                    client.cancel(futures)  # Ctrl-C: the stored runs stay, the rest is not waited for
                    raise
        finally:
            if cluster is not None:
                cluster.close()
    return n_workers
