"""``hil tune``: tune the controller's gains on the rig model, over several sea states and seeds.

What it does
    Minimises, over a configurable set of gains (default: task-space Kp and Kd,
    the actuator PI's proportional and integral gain per joint, the null-space
    gain and the feed-forward weighting), the objective

        J = mean over the tuning runs s of c_s  +  w_rob x mean over the gain-margin runs r of c_r
        c  = min(error_rms / heave_rms, 1)                                the earth-frame
                                                                          tool-point error
           + w_sat * max(0, spool_saturated_frac - max_saturation)        spool saturation bound
           + w_lim * sum_i max(0, m_i - min_limit_margin_i) / m_i         margin to the limits

    A tuning run is (sea state, seed, duration) in closed loop on the model
    (:func:`hil.tools.sim.run_sim`); m_i is the required margin to joint i's limits
    (default ``loop.limit_margin``, where the live loop faults); a run that fails
    (non-finite figures, or an exception from the model) costs :data:`FAILED_COST`.
    The penalties are large against the error term (a good run has c of a few
    1e-3), so they act as constraints. An unstable candidate (the lightly damped
    oil-column modes go unstable at high Kp, Kd or PI gains) shows as a large
    error ratio, saturation or a limit hit: a bad point, never an exception.

    Gain margin (``--gain-margin``, default 1.5; ``w_rob`` = ``--robust-weight``, 0.5):
    the gain-margin runs repeat one seed per sea state with every feedback gain
    (Kp, Kd, PI) of the candidate multiplied by the margin. Without them the
    search walks up to the stability boundary of the operating points the short
    tuning runs visit, and a longer run elsewhere in the workspace (where the
    valve's flow gain, which goes with sqrt(dp), is higher) breaks into a 7 Hz
    oscillation: measured, the first default search without this term tuned Kp
    to 9.6, twice as good on the tuning runs, no better on held-out 60 s runs
    (one sea state 2x worse), and unstable with its gains x1.5. The shipped gains
    are stable at x1.5 and marginal at x2.

    The same seeds are used for every candidate (common random numbers), so J is
    deterministic, but rough: quantised sensors, noise and stability cliffs make
    it non-smooth.

Method: parallel coordinate pattern search in normalised gain space
    Each gain is mapped to [0, 1] between its bounds, in log space for the positive
    gains (they act multiplicatively and span decades), linearly for Kd and the
    feed-forward weight (which include or sit near 0 and 1). Each iteration polls
    the 2n points x +- h_i e_i, plus the Hooke-Jeeves pattern point x + (x - x_prev)
    after a successful move and the sum of the last poll's other improving steps,
    all evaluated at once; it moves to the best point if it lowers J by more than
    a relative tolerance (0.2 %), and halves h_i of every coordinate whose two polls
    did not improve. Bounds are honoured by clipping; evaluated points are cached.
    It stops when every h_i is below 1/128 (from 1/8), after ``--iterations``, or
    before an iteration would end past ``--max-time``. The default search (10
    gains, 9 runs of 20 s per candidate) converged in 12 iterations, about 230
    candidates, in about 4 minutes here.
    Why this and not scipy's Nelder-Mead / Powell / differential evolution:
    - it needs no gradient and no smoothness (J is piecewise flat at the
      quantisation level and has cliffs where the loop goes unstable); a poll that
      lands on an unstable point just fails, and the step shrinks away from it;
    - one iteration is 2n + 2 independent candidates, so the whole iteration is one
      parallel batch (Nelder-Mead and Powell are sequential: one or two points at a
      time, which would leave the second core, or the vectorised batch, idle);
    - with a budget of a few hundred candidates in 10 dimensions, differential
      evolution with even a small population (5n = 50) gets only a handful of
      generations; the pattern search uses the default gains as a good starting
      point (they are already stable) and converges locally;
    - bounds are natural (clip), and the per-coordinate steps adapt to the very
      different sensitivities (the feed-forward weight matters 10x more than the
      null-space gain).

Evaluation in parallel, two ways (``--backend``; ``bench/tune.py`` measures both)
    process:  each scenario is one :func:`hil.tools.sim.run_sim` in a
              ``concurrent.futures.ProcessPoolExecutor`` (``--workers``, default 2).
    vector:   :func:`batch_run`, the same closed loop (sensors, velocity estimator,
              law, rig integrator) written over numpy arrays with one element per
              (candidate, scenario), split over the same worker processes. Every
              element of a batch must share the manipulator, rate and duration; the
              gains, sea state and seed may differ. Same equations, same order, same
              sensor noise stream as ``run_sim``; only the rounding of numpy's
              transcendental functions and a few reassociated sums differ, so the
              summaries agree to about 6 digits (tested to 1e-4, unstable runs
              too). Its cost per cycle is nearly flat in the batch size, so it
              wins when a batch is large (an iteration is about (2n + 2) x runs
              per candidate).
    dask:     the vector batches (and the held-out ``run_sim`` runs) as tasks on Dask
              (:class:`hil.tools.executor.DaskExecutor`, the executor of ``hil operability``): a
              LocalCluster of ``--workers`` processes on 127.0.0.1, or ``--scheduler
              tcp://HOST:PORT``; the same figures as vector, on as many machines as the
              cluster has.
    The held-out evaluation at the end always uses ``run_sim`` itself.

After the search
    The tuned gains are rounded to 4 significant digits and evaluated, with the
    starting gains, on held-out seeds (not those tuned on) at each sea state; the
    table gives both errors and the factor, and the gains are written as a TOML
    fragment with a ``[controller]`` table that :func:`hil.core.params.load_config` (so
    ``hil sim --config`` and ``hil run --config``) reads.

The package, by concern
    space        the gains, their bounds and their [0, 1] map
    scenarios    sea states, seeds, gain-margin runs, the cost of one run
    closed_loop  :func:`batch_run`, the vectorised closed loop (simulated_bus.batch_rig +
                 hil.control.batch_law), and the task functions of the pools
    evaluate     :class:`Evaluator` (process pool, vector batches, Dask), the objective
    search       :func:`pattern_search`, generic
    output       the TOML fragment and the held-out table
    command      ``hil tune``: DESCRIPTION, add_arguments, run (= add_tune_arguments, main_tune)
"""

from __future__ import annotations

from hil.tools.tune.closed_loop import batch_run
from hil.tools.tune.command import add_tune_arguments, main_tune
from hil.tools.tune.evaluate import Evaluator, evaluate_gains, make_objective
from hil.tools.tune.output import write_fragment
from hil.tools.tune.scenarios import (
    DEFAULT_SEAS,
    FAILED_COST,
    FEEDBACK_KEYS,
    Scenario,
    scenario_cost,
    scenario_raw,
    scenarios_for,
)
from hil.tools.tune.search import TuneResult, pattern_search
from hil.tools.tune.space import (
    DEFAULT_GAINS,
    GAIN_BOUNDS,
    Gain,
    controller_overrides,
    gain_space,
    gains_from_raw,
    round_sig,
)

__all__ = [
    "DEFAULT_GAINS",
    "DEFAULT_SEAS",
    "FAILED_COST",
    "FEEDBACK_KEYS",
    "GAIN_BOUNDS",
    "Evaluator",
    "Gain",
    "Scenario",
    "TuneResult",
    "add_tune_arguments",
    "batch_run",
    "controller_overrides",
    "evaluate_gains",
    "gain_space",
    "gains_from_raw",
    "main_tune",
    "make_objective",
    "pattern_search",
    "round_sig",
    "scenario_cost",
    "scenario_raw",
    "scenarios_for",
    "write_fragment",
]
