"""``hil explore``: the fault explorer, random fault schedules over the whole system in virtual time."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

DESCRIPTION = ("Run random fault schedules (every fault kind of docs/faults.md, random onsets, durations and "
               "overlaps, with the operator's reset, mode changes and stops between them) over the whole "
               "system on one simulated clock, checking the gateway's invariants every cycle: spool commands "
               "finite and in range, the safe state and neutral valves within each latching fault's bound and "
               "until reset, the excursion within issue 17's bounds, recovery after reset and compensate, no "
               "exception, the loop always cycling, every frame accounted for. A violation prints its seed, a "
               "command that replays it exactly, and the shortest schedule found that still violates (written "
               "as a --faults file). Exit 0: no violation, 1: violations.")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rig", metavar="FILE", help="rig file (default: the shipped devices/data/rig.toml)")
    p.add_argument("--config", metavar="FILE", help="controller, loop and MRU settings over the defaults")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="first seed (default 0)")
    p.add_argument("--seeds", type=int, metavar="N", help="seeds S, S+1, ... S+N-1 (default 3, or what --hours asks)")
    p.add_argument("--hours", type=float, metavar="H", help="simulated hours to explore (each seed is 60 s)")
    p.add_argument("--replay", type=int, metavar="S", help="run seed S alone, exactly as before, and print its verdict")
    p.add_argument("--span", type=float, default=None, metavar="S", help="virtual seconds per seed (default 60)")
    p.add_argument("--out", metavar="DIR", default=".", help="where shrunk schedules go (default: here)")
    p.add_argument("--no-shrink", action="store_true", help="report violations without shrinking them")
    p.add_argument("--json", action="store_true", help="one JSON object with every seed's verdict")


SEED_SPAN_S = 60.0            # hil.tools.explore.SEED_SPAN_S (checked there), without importing it first


def run(a: argparse.Namespace) -> int:
    from hil.core.errors import ConfigError

    span = a.span if a.span is not None else SEED_SPAN_S
    if not span >= 10.0:
        raise ConfigError(f"--span: {span!r} must be at least 10 s (the start-up and the compensate ramp)")
    if a.seeds is not None and a.seeds < 1:
        raise ConfigError(f"--seeds: {a.seeds} must be at least 1")
    if a.hours is not None and not a.hours > 0:
        raise ConfigError(f"--hours: {a.hours!r} must be > 0")
    from hil.core.clock import WALL
    from hil.core.params import load_config
    from hil.tools.commands.common import params, rig_config
    from hil.tools.explore import SEED_SPAN_S as SPAN_DEFAULT
    from hil.tools.explore import explore

    assert SPAN_DEFAULT == SEED_SPAN_S, "hil explore: the command's and the explorer's default span differ"
    rig = rig_config(a.rig)
    cfg = params(a) if a.config else load_config()
    if a.replay is not None:
        seeds = [a.replay]
    else:
        n = a.seeds if a.seeds is not None else (math.ceil(a.hours * 3600.0 / span) if a.hours else 3)
        seeds = list(range(a.seed, a.seed + n))
    w0 = WALL.perf_counter()
    def told(frac: float, r) -> None:             # one line a seed on stderr, as it ends
        v = r.violations[0].line() if r.violations else "every invariant held"
        if r.protective:
            v += f"; {len(r.protective)} joint-limit safe state(s), the gateway protecting the crane"
        print(f"hil explore: seed {r.seed} ({100 * frac:.0f} %): {len(r.events)} events, {v}", file=sys.stderr,
              flush=True)

    results = explore(cfg, rig, seeds, span, shrink_found=not a.no_shrink and a.replay is None, progress=told)
    wall_s = WALL.perf_counter() - w0
    sim_s = sum(r.sim_s for r in results)
    found = [r for r in results if r.violations]
    rig_arg = f" --rig {a.rig}" if a.rig else ""
    cfg_arg = f" --config {a.config}" if a.config else ""
    out = {"seeds": len(results), "sim_hours": sim_s / 3600.0, "wall_s": wall_s,
           "sim_hours_per_wall_minute": (sim_s / 3600.0) / (wall_s / 60.0) if wall_s > 0 else math.inf,
           "cycles": sum(r.cycles for r in results), "events": sum(len(r.events) for r in results),
           "violations": [],
           "protective": [{"seed": r.seed, "t_s": t, "fault": text} for r in results for t, text in r.protective]}
    for r in found:
        v = r.violations[0]
        entry = {"seed": r.seed, "invariant": v.invariant, "t_s": v.t_s, "detail": v.detail,
                 "replay": f"hil explore --replay {r.seed}{rig_arg}{cfg_arg}" + (f" --span {span:g}" if a.span else ""),
                 "all": [x.line() for x in r.violations]}
        if r.shrunk is not None:
            Path(a.out).mkdir(parents=True, exist_ok=True)
            path = Path(a.out) / f"explore-seed{r.seed}-{v.invariant}.toml"
            path.write_text("".join(e.as_toml() + "\n" for e in r.shrunk))
            entry["shrunk_events"] = len(r.shrunk)
            entry["shrunk_file"] = str(path)
            entry["shrunk_replay"] = (f"hil sim --can --seed {r.seed} --duration {span:g} --faults {path}"
                                      f"{rig_arg}{cfg_arg}")
        out["violations"].append(entry)
    if a.json:
        print(json.dumps(out))
    else:
        print(f"hil explore: {out['seeds']} seeds, {out['sim_hours']:.3f} simulated h in {wall_s:.1f} s "
              f"({out['sim_hours_per_wall_minute']:.3f} simulated h per wall minute), {out['events']} events, "
              f"{len(found)} with a violation, {len(out['protective'])} joint-limit safe states")
        for e in out["violations"]:
            print(f"seed {e['seed']}: {e['invariant']} at t = {e['t_s']:.6f} s: {e['detail']}")
            print(f"  replay: {e['replay']}")
            if "shrunk_file" in e:
                print(f"  shrunk to {e['shrunk_events']} events: {e['shrunk_replay']}")
    sys.stdout.flush()
    return 1 if found else 0
