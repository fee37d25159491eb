"""The figures behind docs/paper.md: where the printed equations of the paper fail, measured.

    python bench/paper_departures.py [--poses 20000] [--seed 0]

1. Null-space gradient: over poses drawn uniformly inside the joint limits of the shipped
   crane, the share at which the projected self-motion *raises* the joint-limit cost (15)
   with (14) as printed (ascending), with plain descent -k dh/dq, and with descent in the
   metric of W, -k W^-1 dh/dq (what hil.control.law does).
2. (33), first component: the largest difference between (30) built with the printed sign
   and the central finite difference of (29), and the same with the corrected sign.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from hil.control import oracle
from hil.core.params import default_config


def nullspace_shares(n: int, seed: int) -> dict[str, float]:
    cfg = default_config()
    m, c = cfg.manipulator, cfg.controller
    qmin, qmax = np.array(m.q_min), np.array(m.q_max)
    w = oracle.weight_matrix(c.qd_min, c.qd_max)
    rng = np.random.default_rng(seed)
    up = {"printed_ascent": 0, "plain_descent": 0, "w_metric_descent": 0}
    for _ in range(n):
        q = qmin + rng.random(3) * (qmax - qmin)
        p = oracle.null_space_projector(oracle.jacobian(q, m.link1_m, m.link2_m), w)
        g = oracle.joint_limit_gradient(q, qmin, qmax)
        # dh/dt = g . P q0_dot, for each choice of q0_dot
        up["printed_ascent"] += g @ p @ g > 1e-15
        up["plain_descent"] += g @ p @ (-g) > 1e-15
        up["w_metric_descent"] += g @ p @ (-np.linalg.solve(w, g)) > 1e-15
    return {k: v / n for k, v in up.items()}


def eq33_errors(e_m: float | None = None) -> tuple[float, float]:
    """Max |(30) - d/dt (29)| over 0..20 s (m/s): printed first component, corrected."""
    target = np.array([1.2, 0.4])
    e_m = default_config().manipulator.base_offset_m if e_m is None else e_m

    def motion(t: float):
        return (0.1 * math.sin(0.8 * t), 0.08 * math.cos(0.8 * t), 0.05 * math.sin(0.6 * t + 0.3),
                0.03 * math.cos(0.6 * t + 0.3))

    def ref(t: float) -> np.ndarray:
        x, xd = oracle.compensation_reference(target, *motion(t), e_m)
        return np.concatenate([x, xd])

    worst_printed = worst_fixed = 0.0
    dt = 1e-5
    for t in np.linspace(0.0, 20.0, 201):
        h, hd, phi, phid = motion(t)
        fd = (ref(t + dt)[:2] - ref(t - dt)[:2]) / (2 * dt)
        x_pa = target - [-e_m * math.cos(phi), h - e_m * math.sin(phi)]
        printed_dot = -np.array([-e_m * math.sin(phi) * phid, hd - e_m * math.cos(phi) * phid])
        printed = phid * oracle.rotation_b(phi) @ x_pa + oracle.rotation_a(phi) @ printed_dot
        worst_printed = max(worst_printed, float(np.max(np.abs(printed - fd))))
        worst_fixed = max(worst_fixed, float(np.max(np.abs(ref(t)[2:] - fd))))
    return worst_printed, worst_fixed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--poses", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    s = nullspace_shares(a.poses, a.seed)
    print(f"null space, {a.poses} poses inside the limits (seed {a.seed}): the cost (15) rises at")
    print(f"  (14) as printed (ascent)        {s['printed_ascent']:7.2%}")
    print(f"  plain descent -k dh/dq          {s['plain_descent']:7.2%}")
    print(f"  descent in W's metric (hil.control.law) {s['w_metric_descent']:7.2%}")
    p, f = eq33_errors()
    print(f"(33) first component: max |(30) - d/dt (29)| printed {p * 1e3:.3f} mm/s, corrected {f * 1e3:.2e} mm/s")


if __name__ == "__main__":
    main()
