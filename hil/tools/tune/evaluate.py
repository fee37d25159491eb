"""Evaluation of ``hil tune``'s candidates, in parallel: :class:`Evaluator` runs many
closed-loop configurations on a process pool (one :func:`hil.tools.sim.run_sim` each, or
:func:`hil.tools.tune.closed_loop.batch_run` batches) or on Dask; :func:`evaluate_gains` and
:func:`make_objective` turn gain vectors into configurations and costs."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

from hil.core.params import Config, ConfigError, build_config
from hil.core.toml_tables import merge_overrides
from hil.tools.tune.closed_loop import run_batch, run_each, run_one
from hil.tools.tune.scenarios import Scenario, scenario_cost, scenario_raw
from hil.tools.tune.space import Gain, controller_overrides

__all__ = ["Evaluator", "evaluate_gains", "make_objective"]

_SHARED_DONE = None  # per worker process: multiprocessing.Value counting simulated seconds done


def _worker_init(done) -> None:
    global _SHARED_DONE
    _SHARED_DONE = done


def _count(seconds: float) -> None:
    if _SHARED_DONE is not None:
        with _SHARED_DONE.get_lock():
            _SHARED_DONE.value += seconds


def _counting(total_s: float) -> Callable[[float], None]:
    """A progress callback (fraction done of ``total_s`` simulated seconds) that adds what it
    advances (or takes back what it goes back) to this process's shared counter."""
    last = [0.0]

    def prog(frac: float) -> None:
        _count((frac - last[0]) * total_s)
        last[0] = frac

    return prog


def _run_one(cfg: Config) -> dict | None:
    """Pool task: one run_sim (:func:`hil.tools.tune.closed_loop.run_one`), counted."""
    return run_one(cfg, _counting(cfg.sim.duration_s))


def _run_batch(cfgs: list[Config]) -> list[dict | None]:
    """Pool task: batch_run, one run_sim each if the batch raises (:func:`hil.tools.tune.closed_loop.run_batch`), counted."""
    return run_batch(cfgs, _counting(sum(c.sim.duration_s for c in cfgs)))


class Evaluator:
    """Runs many closed-loop configurations, in parallel.

    ``backend="process"``: one :func:`hil.tools.sim.run_sim` per configuration in a process
    pool; ``"vector"``: :func:`hil.tools.tune.closed_loop.batch_run` over the configurations, split into
    ``workers`` batches run in the pool. ``workers=1`` runs in this process.
    Worker processes are spawned once (single-threaded BLAS) and reused. ``"dask"``: the
    vector batches (and ``"process"`` runs, one ``run_sim`` each) as tasks on
    :class:`hil.tools.executor.DaskExecutor` (a LocalCluster of ``workers`` processes, or
    ``scheduler``). Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, backend: str = "vector", workers: int = 2, scheduler: str | None = None) -> None:
        if backend not in ("process", "vector", "dask"):
            raise ConfigError(f"tune.backend: {backend!r} must be 'process', 'vector' or 'dask'")
        if workers < 1:
            raise ConfigError(f"tune.workers: {workers} must be >= 1")
        self.backend = backend
        self.workers = workers
        self._dask = None
        if backend == "dask":
            from hil.tools.executor import DaskExecutor

            self._dask = DaskExecutor(scheduler, workers)
        self._pool = None
        self._done = None
        self.runs = 0
        self.sim_s = 0.0

    def __enter__(self) -> Evaluator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._dask is not None:
            self._dask.close()

    def start(self) -> None:
        """Start the worker processes now (otherwise at the first parallel run)."""
        if self._dask is not None:
            self._dask.start()
        elif self.workers > 1:
            self._ensure_pool()

    def _ensure_pool(self):
        if self._pool is None:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            ctx = mp.get_context("spawn")
            self._done = ctx.Value("d", 0.0)
            # one thread per worker: numpy's BLAS would otherwise start its own per core
            saved = {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
            for k in saved:
                os.environ[k] = "1"
            try:
                self._pool = ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=_worker_init,
                                                 initargs=(self._done,))
                # start the workers now, while the environment says one thread
                list(self._pool.map(_noop, range(self.workers)))
            finally:
                for k, v in saved.items():
                    if v is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = v
        return self._pool

    def _done_s(self) -> float:
        global _SHARED_DONE
        if self._done is not None:
            return self._done.value
        return _SHARED_DONE.value if _SHARED_DONE is not None else 0.0

    def run(self, cfgs: Sequence[Config], progress: Callable[[float], None] | None = None,
            backend: str | None = None) -> list[dict | None]:
        """One summary per configuration (None: the run failed), in order; ``backend`` overrides this once."""
        backend = backend or self.backend
        cfgs = list(cfgs)
        if not cfgs:
            return []
        total = sum(c.sim.duration_s for c in cfgs)
        self.runs += len(cfgs)
        self.sim_s += total
        if self._dask is not None:
            prog = None if progress is None else (lambda done, n: progress(done / n))
            scalar = backend == "process"
            return self._dask.run(cfgs, prog, task=run_each if scalar else run_batch, scalar=scalar)
        if backend == "vector":
            groups: dict[Any, list[int]] = {}
            for i, c in enumerate(cfgs):
                key = (c.manipulator, c.controller.rate_hz, c.sim.rig_step_s, c.sim.duration_s, c.sim.q0)
                groups.setdefault(key, []).append(i)
            jobs = []
            for idx in groups.values():
                parts = min(self.workers, len(idx))
                for p in range(parts):
                    part = idx[p::parts]
                    jobs.append((part, [cfgs[i] for i in part]))
            fn, items = _run_batch, [j[1] for j in jobs]
        else:
            jobs = [([i], c) for i, c in enumerate(cfgs)]
            fn, items = _run_one, [j[1] for j in jobs]
        results: list[Any] = [None] * len(jobs)
        if self.workers == 1:
            global _SHARED_DONE
            if _SHARED_DONE is None:
                _SHARED_DONE = _Counter()
            start = _SHARED_DONE.value
            for k, item in enumerate(items):
                results[k] = fn(item)
                if progress is not None:
                    progress(min(1.0, (_SHARED_DONE.value - start) / total))
        else:
            from concurrent.futures import FIRST_COMPLETED, wait

            pool = self._ensure_pool()
            start = self._done_s()
            futs = {pool.submit(fn, item): k for k, item in enumerate(items)}
            pending = set(futs)
            while pending:
                done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                for f in done:
                    results[futs[f]] = f.result()
                if progress is not None:
                    progress(min(1.0, (self._done_s() - start) / total))
        out: list[dict | None] = [None] * len(cfgs)
        for (idx, _), res in zip(jobs, results):
            if backend == "vector":
                for i, s in zip(idx, res):
                    out[i] = s
            else:
                out[idx[0]] = res
        return out


def _noop(_: int) -> int:
    return 0


class _Counter:
    """In-process stand-in for a multiprocessing.Value (workers=1)."""

    def __init__(self) -> None:
        self.value = 0.0

    def get_lock(self):
        import contextlib

        return contextlib.nullcontext()


def evaluate_gains(raw: dict[str, Any], space: Sequence[Gain], candidates: Sequence[Sequence[float]],
                   scenarios: Sequence[Scenario], evaluator: Evaluator,
                   progress: Callable[[float], None] | None = None,
                   backend: str | None = None) -> list[list[dict | None]]:
    """Summaries for every (candidate, scenario): ``out[c][s]``.

    A candidate whose gains fail the configuration's own validation gets None everywhere.
    """
    cfgs: list[Config] = []
    where: list[tuple[int, int]] = []
    out: list[list[dict | None]] = [[None] * len(scenarios) for _ in candidates]
    for ci, values in enumerate(candidates):
        try:
            base = merge_overrides(raw, controller_overrides(raw, space, values))
        except ConfigError:
            continue
        for si, sc in enumerate(scenarios):
            try:
                cfgs.append(build_config(scenario_raw(base, sc)))
            except ConfigError:
                continue
            where.append((ci, si))
    for (ci, si), s in zip(where, evaluator.run(cfgs, progress, backend)):
        out[ci][si] = s
    return out


def make_objective(raw: dict[str, Any], space: Sequence[Gain], scenarios: Sequence[Scenario],
                   evaluator: Evaluator, margin_m: Sequence[float], max_saturation: float,
                   robust: Sequence[Scenario] = (), robust_weight: float = 0.5):
    """objective(candidates, progress) -> J per candidate (module docstring).

    J = mean of the scenario costs over ``scenarios`` + ``robust_weight`` x the mean over
    ``robust`` (the gain-margin runs), all run in one batch.
    """
    nom, rob = list(scenarios), list(robust)

    def objective(cands: list[list[float]], progress=None) -> list[float]:
        summ = evaluate_gains(raw, space, cands, nom + rob, evaluator, progress)
        out = []
        for row in summ:
            c = [scenario_cost(s, margin_m, max_saturation) for s in row]
            j = sum(c[:len(nom)]) / len(nom)
            if rob:
                j += robust_weight * sum(c[len(nom):]) / len(rob)
            out.append(j)
        return out

    return objective
