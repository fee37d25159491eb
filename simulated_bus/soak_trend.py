"""Watching the system's processes over a long run: who is who, how much memory, is it growing.

The pure part of the soak (bench/soak.py): the processes of the system on loopback found by
their command line (``python -m hil router|bus|rig|platform|run``, the commands
:mod:`simulated_bus.system` and ``hil demo`` start), their resident memory from ``/proc``,
and the trend test on a series sampled over time:

- :func:`ols_slope`: least-squares slope of y on t (units of y per unit of t);
- :func:`trend`: that slope with a 95 % moving-block bootstrap interval of the residuals
  (blocks of consecutive samples, so the interval respects the series' autocorrelation;
  fixed seed) and a verdict against a practical threshold;
- :func:`rates_per_min`: a cumulative counter (overruns) as a rate per minute.

Standard library and numpy only; nothing here starts or stops a process.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

__all__ = ["ORDER", "ROLES", "Trend", "children", "ols_slope", "option", "rates_per_min", "role_of", "rss_kib",
           "trend"]

#: ``python -m hil <command>`` -> the role of that process in the system
ROLES = {"router": "router", "bus": "bus", "rig": "rig", "platform": "platform", "run": "gateway"}
#: the roles in report order ("soak": the sampling process itself)
ORDER = ("router", "bus", "rig", "platform", "gateway", "soak")


# --------------------------------------------------------------------------- trend (pure)

@dataclass(frozen=True)
class Trend:
    """Least-squares slope of y over t (units of y per unit of t) with a bootstrap interval
    [lo, hi] of ``n`` samples, the ``threshold`` it was judged against and the verdict."""

    slope: float
    lo: float
    hi: float
    n: int
    threshold: float
    verdict: str


def ols_slope(t: np.ndarray, y: np.ndarray) -> float:
    """Least-squares slope of y on t (NaN with fewer than 2 distinct t)."""
    t, y = np.asarray(t, float), np.asarray(y, float)
    if len(t) < 2 or np.ptp(t) == 0.0:
        return math.nan
    tc = t - t.mean()
    return float(np.dot(tc, y - y.mean()) / np.dot(tc, tc))


def trend(t: np.ndarray, y: np.ndarray, threshold: float, block: int = 6, n_boot: int = 2000,
          seed: int = 0, conf: float = 0.95) -> Trend:
    """Slope of ``y`` over ``t`` with a moving-block bootstrap interval of its residuals.

    The fit's residuals are resampled in blocks of ``block`` consecutive samples (kept
    together: neighbouring samples are correlated), added back to the fitted line and
    refitted ``n_boot`` times; the interval is the (1 - conf)/2 and (1 + conf)/2
    quantiles of those slopes. Verdict: "upward trend" iff lo > 0 and slope > threshold,
    else "no upward trend"; "too few samples" below 4 samples.
    """
    t, y = np.asarray(t, float), np.asarray(y, float)
    n = len(t)
    slope = ols_slope(t, y)
    if n < 4 or not math.isfinite(slope):
        return Trend(slope, math.nan, math.nan, n, threshold, "too few samples")
    fit = y.mean() + slope * (t - t.mean())
    resid = y - fit
    b = max(1, min(block, n // 2))
    rng = np.random.default_rng(seed)
    n_blocks = -(-n // b)
    starts = rng.integers(0, n - b + 1, size=(n_boot, n_blocks))
    idx = (starts[:, :, None] + np.arange(b)[None, None, :]).reshape(n_boot, -1)[:, :n]
    ys = fit[None, :] + resid[idx]
    tc = t - t.mean()
    slopes = (ys - ys.mean(axis=1, keepdims=True)) @ tc / np.dot(tc, tc)
    lo, hi = np.quantile(slopes, [(1 - conf) / 2, (1 + conf) / 2])
    up = lo > 0.0 and slope > threshold
    return Trend(slope, float(lo), float(hi), n, threshold, "upward trend" if up else "no upward trend")


def rates_per_min(t_s: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-interval rate (counts per minute) of a cumulative counter sampled at ``t_s`` (s),
    at the interval midpoints (min); intervals of zero length are left out."""
    t_s, counts = np.asarray(t_s, float), np.asarray(counts, float)
    dt = np.diff(t_s)
    ok = dt > 0
    return ((t_s[1:] + t_s[:-1]) / 2.0 / 60.0)[ok], (np.diff(counts)[ok] / dt[ok] * 60.0)


# --------------------------------------------------------------------------- the processes (/proc)

def rss_kib(pid: int) -> int | None:
    """VmRSS of ``pid`` in KiB, None if it is gone."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def children(ppid: int) -> dict[int, list[str]]:
    """Direct children of ``ppid``: pid -> argv (from /proc/*/stat and cmdline)."""
    out: dict[int, list[str]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", encoding="ascii", errors="replace") as fh:
                stat = fh.read()
            parent = int(stat.rpartition(")")[2].split()[1])
            if parent != ppid:
                continue
            with open(f"/proc/{entry}/cmdline", "rb") as fh:
                argv = [a.decode(errors="replace") for a in fh.read().split(b"\0") if a]
        except (OSError, ValueError, IndexError):
            continue
        out[int(entry)] = argv
    return out


def role_of(argv: list[str]) -> str | None:
    """The role (:data:`ROLES`) of a process by its argv: 'gateway' for ``python -m hil run ...``,
    'router' for ``python -m hil router ...`` etc.; None for anything else."""
    for i, a in enumerate(argv[:-1]):
        if a == "-m" and argv[i + 1] == "hil" and i + 2 < len(argv):
            return ROLES.get(argv[i + 2])
    return None


def option(argv: list[str], name: str) -> str | None:
    """The value after the option ``name`` in ``argv`` (``--zenoh-port 7`` -> '7'); None if absent."""
    for i, a in enumerate(argv[:-1]):
        if a == name:
            return argv[i + 1]
    return None
