"""The search of ``hil tune``: a parallel coordinate pattern search in the normalised gain
space (the method of :mod:`hil.tools.tune`). Generic: it sees only an objective that maps a
list of candidates to their costs, evaluated as one batch per iteration."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from hil.tools.tune.scenarios import FAILED_COST
from hil.tools.tune.space import Gain

__all__ = ["TuneResult", "pattern_search"]

@dataclass
class TuneResult:
    """What :func:`pattern_search` found."""

    space: list[Gain]
    start: list[float]
    values: list[float]
    start_cost: float
    cost: float
    iterations: int
    candidates: int
    history: list[tuple[int, float, int]]  # (iteration, best cost, candidates so far)
    stopped: str
    wall_s: float

    def gains(self) -> dict[str, float]:
        return {g.name: v for g, v in zip(self.space, self.values)}


def pattern_search(objective: Callable[[list[list[float]], Callable[[float], None] | None], list[float]],
                   space: Sequence[Gain], start: Sequence[float], *, iterations: int = 20,
                   step0: float = 0.125, step_min: float = 1.0 / 128.0, rel_tol: float = 2e-3,
                   max_time_s: float | None = None, progress: Callable[[float], None] | None = None,
                   on_iteration: Callable[[int, float], None] | None = None) -> TuneResult:
    """Parallel coordinate pattern search (module docstring) of ``objective`` over ``space``.

    ``objective(candidates, progress)`` maps a list of gain vectors (physical units)
    to their costs; it is called once per iteration with the whole poll.
    """
    space = list(space)
    n = len(space)
    t0 = time.perf_counter()
    u = [g.to_unit(v) for g, v in zip(space, start)]
    start_values = [g.from_unit(x) for g, x in zip(space, u)]
    h = [step0] * n
    cache: dict[tuple[float, ...], float] = {}
    key = lambda y: tuple(round(v, 12) for v in y)  # noqa: E731
    fx = math.inf
    prev_move: list[float] | None = None
    combo: list[float] | None = None
    history: list[tuple[int, float, int]] = []
    stopped = f"{iterations} iterations"
    it_wall: list[float] = []
    start_cost = math.inf
    it = 0
    for it in range(iterations):
        ti = time.perf_counter()
        polls: list[tuple[list[float], Any]] = []
        if it == 0:
            polls.append((list(u), ("start",)))
        for i in range(n):
            for sgn in (1.0, -1.0):
                y = list(u)
                y[i] = min(1.0, max(0.0, u[i] + sgn * h[i]))
                if y[i] != u[i]:
                    polls.append((y, ("poll", i, sgn)))
        for extra, tag in ((prev_move, "pattern"), (combo, "combo")):
            if extra is not None:
                y = [min(1.0, max(0.0, a + b)) for a, b in zip(u, extra)]
                if y != u:
                    polls.append((y, (tag,)))
        uniq: dict[tuple[float, ...], list[float]] = {}
        for y, _ in polls:
            kk = key(y)
            if kk not in cache:
                uniq.setdefault(kk, y)
        todo = list(uniq.items())
        if todo:
            def sub(frac: float, _it=it) -> None:
                if progress is not None:
                    progress((_it + frac) / iterations)
            costs = objective([[g.from_unit(x) for g, x in zip(space, y)] for _, y in todo], sub)
            for (kk, _), c in zip(todo, costs):
                cache[kk] = c if math.isfinite(c) else FAILED_COST
        if it == 0:
            fx = start_cost = cache[key(u)]
        results = [(cache[key(y)], y, tag) for y, tag in polls if tag[0] != "start"]
        thresh = fx - rel_tol * abs(fx)
        improved = [False] * n
        best_step: dict[int, tuple[float, float]] = {}
        for c, y, tag in results:
            if tag[0] == "poll" and c < thresh:
                i = tag[1]
                improved[i] = True
                if i not in best_step or c < best_step[i][0]:
                    best_step[i] = (c, y[i] - u[i])
        best = min(results, key=lambda r: r[0]) if results else None
        if best is not None and best[0] < thresh:
            move = [a - b for a, b in zip(best[1], u)]
            rest = {i: d for i, (_, d) in best_step.items() if move[i] == 0.0}
            combo = [rest.get(i, 0.0) for i in range(n)] if rest else None
            prev_move = move
            u = best[1]
            fx = best[0]
        else:
            prev_move = combo = None
        for i in range(n):
            if not improved[i]:
                h[i] *= 0.5
        history.append((it + 1, fx, len(cache)))
        it_wall.append(time.perf_counter() - ti)
        if on_iteration is not None:
            on_iteration(it + 1, fx)
        if progress is not None:
            progress((it + 1) / iterations)
        if max(h) < step_min:
            stopped = f"every step below {step_min:g} after {it + 1} iterations"
            break
        elapsed = time.perf_counter() - t0
        if max_time_s is not None and it + 1 < iterations and elapsed + max(it_wall[-3:]) > max_time_s:
            stopped = f"time budget {max_time_s:g} s after {it + 1} iterations"
            break
    return TuneResult(space, start_values, [g.from_unit(x) for g, x in zip(space, u)], start_cost, fx,
                      len(history), len(cache), history, stopped, time.perf_counter() - t0)
