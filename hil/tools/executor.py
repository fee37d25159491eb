"""Batches of closed-loop runs as Dask tasks: a ``LocalCluster`` on this machine, or an existing cluster.

:class:`DaskExecutor` is what ``hil operability`` and ``hil tune --backend dask`` run their
evaluations on. Each task is one call of :func:`run_batch_task` on a list of
configurations: the caller's task function (for both commands
:func:`hil.tools.tune.closed_loop.run_batch`, the vectorised closed loop, numpy over the batch)
in one worker, the summaries back in order; the executor knows nothing of the model. Tasks
are batches sized to the workers (one per worker thread by default), never one scalar run per
task: the vectorised loop costs nearly the same per cycle whatever the batch size, so fewer,
larger batches are faster.

Embedded default: ``LocalCluster(n_workers=cores, threads_per_worker=1, processes=True,
host="127.0.0.1", dashboard_address="127.0.0.1:0")`` (loopback only; the scheduler's HTTP endpoint,
which ``None`` does not turn off, on a free loopback port), started by the command's entry function (its
workers are spawned processes; the task functions here are importable module-level
functions). ``scheduler="tcp://HOST:PORT"`` uses an existing cluster instead, unchanged;
its workers must be able to import this project.

Progress: a running task reports the simulated seconds it has done through a Dask event
topic (``Worker.log_event``, at most about once a second); the client adds them up per
task (a retried task starts again from 0) and calls ``progress(runs_done_equivalent,
runs_total)``.

Failures: a worker that dies mid-task (killed, out of memory) is noticed by the scheduler,
and its tasks are run again on another worker (Dask's ``allowed-failures``, 3 by default);
``retries`` re-runs a task that raised. The result is complete or the call raises.
Results depend only on the configurations (a run's figures do not depend on which batch
or worker it ran in: tested), so the same seeds give the same figures on 1 or N workers.
"""

from __future__ import annotations

import logging
import os
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from typing import Any

from hil.core.params import ConfigError

__all__ = ["DaskExecutor", "run_batch_task", "split_batches"]

log = logging.getLogger(__name__)

_REPORT_EVERY_S = 1.0
"""Wall seconds between two progress events of one task."""


def run_batch_task(task: Callable[[list, Callable[[float], None]], list], cfgs: list, topic: str | None,
                   key: str) -> list[dict | None]:
    """One Dask task: ``task(cfgs, progress)``, the summaries of ``cfgs`` in order (None: that run
    failed). ``task`` is a module-level function (it is pickled to the worker), e.g.
    :func:`hil.tools.tune.closed_loop.run_batch` (the vectorised batch, one run_sim each if it
    raises) or :func:`hil.tools.tune.closed_loop.run_each` (one run_sim each); it calls
    ``progress(fraction done)``. Progress goes to the Dask event ``topic`` as ``{"key", "start",
    "done_s", "total_s", "pid"}`` (simulated seconds).
    """
    total_s = float(sum(c.sim.duration_s for c in cfgs))
    worker = None
    if topic is not None:
        try:
            from distributed import get_worker

            worker = get_worker()
        except (ImportError, ValueError):
            worker = None
    start = time.time()
    last = [0.0]

    def emit(done_s: float) -> None:
        if worker is not None:
            worker.log_event(topic, {"key": key, "start": start, "done_s": float(done_s), "total_s": total_s,
                                     "pid": os.getpid()})

    emit(0.0)

    def prog(frac: float) -> None:
        now = time.monotonic()
        if frac >= 1.0 or now - last[0] >= _REPORT_EVERY_S:
            last[0] = now
            emit(frac * total_s)

    out = task(cfgs, prog)
    emit(total_s)
    return out


def split_batches(n_items: int, n_tasks: int, max_batch: int | None = None) -> list[list[int]]:
    """Indices 0..n_items-1 in contiguous batches: ``n_tasks`` of them (as even as can be), more if a
    batch would exceed ``max_batch``. Contiguous, so a cell's seeds (adjacent) mostly share a task."""
    if n_items <= 0:
        return []
    n = max(1, min(n_items, n_tasks))
    if max_batch is not None and max_batch > 0:
        n = max(n, -(-n_items // max_batch))
    base, extra = divmod(n_items, n)
    out, i = [], 0
    for k in range(n):
        size = base + (1 if k < extra else 0)
        out.append(list(range(i, i + size)))
        i += size
    return out


class DaskExecutor:
    """A Dask client on a LocalCluster (``scheduler=None``) or on ``scheduler`` (``tcp://HOST:PORT``).

    ``n_workers``: LocalCluster worker processes (default: the machine's cores), one thread each.
    Use as a context manager (the LocalCluster and the client are closed on exit).
    """

    def __init__(self, scheduler: str | None = None, n_workers: int | None = None,
                 connect_timeout_s: float = 30.0) -> None:
        if scheduler is not None and not scheduler.strip():
            raise ConfigError("executor.scheduler: empty address (tcp://HOST:PORT)")
        if scheduler is not None and "://" not in scheduler:
            raise ConfigError(f"executor.scheduler: {scheduler!r} must be an address like tcp://127.0.0.1:8786")
        if n_workers is not None and n_workers < 1:
            raise ConfigError(f"executor.workers: {n_workers} must be >= 1")
        self.scheduler = scheduler
        self.n_workers = n_workers if n_workers is not None else (os.cpu_count() or 1)
        self.connect_timeout_s = connect_timeout_s
        self.cluster = None
        self.client = None
        self.last_attempts: dict[str, int] = {}
        """Per task of the last :meth:`run`: how many times it was started (2: run again after a failure)."""

    # --- lifetime
    def __enter__(self) -> DaskExecutor:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        """Start the LocalCluster (or connect), once."""
        if self.client is not None:
            return
        try:
            from distributed import Client, LocalCluster
        except ImportError:  # pragma: no cover - a dependency
            raise ConfigError("executor: the Dask package 'distributed' is not installed "
                              "(pip install distributed)") from None
        if self.scheduler is None:
            # dashboard_address=None still opens the scheduler's HTTP endpoint, on 127.0.0.1:8787 (distributed
            # 2026.11): a second cluster on the machine then warns and moves; port 0 on loopback never collides
            self.cluster = LocalCluster(n_workers=self.n_workers, threads_per_worker=1, processes=True,
                                        host="127.0.0.1", dashboard_address="127.0.0.1:0",
                                        silence_logs=logging.WARNING)
            self.client = Client(self.cluster, timeout=self.connect_timeout_s)
        else:
            try:
                self.client = Client(self.scheduler, timeout=self.connect_timeout_s)
            except (OSError, TimeoutError) as exc:
                raise ConfigError(f"executor.scheduler: cannot connect to {self.scheduler} ({exc})") from None
            if not self.client.nthreads():
                self.client.wait_for_workers(1, timeout=self.connect_timeout_s)
        log.info("dask: %s, %d worker threads", self.client.scheduler.address, self.nthreads)

    def close(self) -> None:
        """Close the client and the LocalCluster (bounded: 30 s each; on a starved machine a slow close is
        logged, and the cluster's worker processes, daemonic children, still end with this process)."""
        if self.client is not None:
            try:
                self.client.close(timeout=30)
            except TimeoutError:
                log.warning("dask: the client did not close within 30 s")
            finally:
                self.client = None
        if self.cluster is not None:
            try:
                self.cluster.close(timeout=30)
            except TimeoutError:
                log.warning("dask: the LocalCluster did not close within 30 s")
            finally:
                self.cluster = None

    @property
    def nthreads(self) -> int:
        """Worker threads in the cluster now (the batch count is sized to this)."""
        self.start()
        return max(1, sum(self.client.nthreads().values()))

    def worker_pids(self) -> dict[str, int]:
        """Worker address -> process id (tests kill one to see the retry)."""
        self.start()
        return self.client.run(os.getpid)

    # --- work
    def run(self, cfgs: Sequence[Any], progress: Callable[[float, int], None] | None = None, *,
            task: Callable[[list, Callable[[float], None]], list],
            max_batch: int | None = None, n_tasks: int | None = None, retries: int = 2,
            on_event: Callable[[dict], None] | None = None, scalar: bool = False) -> list[dict | None]:
        """One summary per configuration, in order (None: that run failed), each task computed by
        ``task(cfgs, progress)`` (:func:`run_batch_task`).

        Configurations that do not share what a batch must share (manipulator, rate, rig step,
        duration, q0) go to separate batches. ``progress(runs_done, runs_total)`` is called from
        this thread about 5 times a second while tasks run; ``on_event`` gets every progress
        event (tests use it to kill a worker mid-task). ``scalar``: one task per configuration
        instead of batches (for a ``task`` that runs the scalar model).
        """
        self.start()
        cfgs = list(cfgs)
        if not cfgs:
            return []
        groups: dict[Any, list[int]] = {}
        for i, c in enumerate(cfgs):
            key = (c.manipulator, c.controller.rate_hz, c.sim.rig_step_s, c.sim.duration_s, c.sim.q0)
            groups.setdefault(key, []).append(i)
        want = n_tasks if n_tasks is not None else self.nthreads
        jobs: list[list[int]] = [[i] for i in range(len(cfgs))] if scalar else []
        for idx in ([] if scalar else groups.values()):
            per_group = max(1, round(want * len(idx) / len(cfgs)))
            for part in split_batches(len(idx), per_group, max_batch):
                jobs.append([idx[p] for p in part])
        topic = f"hil-progress-{uuid.uuid4().hex}"
        run_s = {f"{topic}-{k}": cfgs[job[0]].sim.duration_s for k, job in enumerate(jobs)}
        sizes = {f"{topic}-{k}": len(job) for k, job in enumerate(jobs)}
        done_s: dict[str, float] = {}
        starts: dict[str, float] = {}
        lock = threading.Lock()
        events: list[dict] = []

        def handler(event) -> None:
            _, msg = event
            with lock:
                k = msg.get("key")
                if k not in sizes:
                    return
                if msg["start"] >= starts.get(k, -1.0):  # the latest attempt of a task counts
                    starts[k] = msg["start"]
                    done_s[k] = msg["done_s"]
                events.append(msg)

        self.client.subscribe_topic(topic, handler)
        futures = []
        try:
            for k, job in enumerate(jobs):
                key = f"{topic}-{k}"
                futures.append(self.client.submit(run_batch_task, task, [cfgs[i] for i in job], topic, key,
                                                  key=key, pure=False, retries=retries))
            index = {f.key: k for k, f in enumerate(futures)}
            results: list[Any] = [None] * len(futures)
            pending = set(futures)
            seen = 0
            total = len(cfgs)
            while pending:
                time.sleep(0.2)
                finished = {f for f in pending if f.done()}
                pending -= finished
                for f in finished:
                    results[index[f.key]] = f.result()
                    with lock:
                        done_s[f.key] = run_s[f.key]
                with lock:
                    new = events[seen:]
                    seen = len(events)
                    runs_done = sum(done_s.get(k, 0.0) / run_s[k] * sizes[k] for k in sizes) if sizes else 0.0
                if on_event is not None:
                    for msg in new:
                        on_event(msg)
                if progress is not None:
                    progress(min(float(total), runs_done), total)
        finally:
            for f in futures:
                if not f.done():
                    f.cancel()
            try:
                self.client.unsubscribe_topic(topic)
            except Exception:  # noqa: BLE001 - the client may be closing
                pass
        out: list[dict | None] = [None] * len(cfgs)
        for job, res in zip(jobs, results):
            for i, s in zip(job, res):
                out[i] = s
        self.last_attempts = {k: len({e["start"] for e in events if e["key"] == k}) for k in sizes}
        return out
