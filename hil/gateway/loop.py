"""The fixed-rate control loop: read -> update -> write, in the manner of ros2_control.

The loop owns time. Each cycle, at an absolute deadline (sleep until ``spin_s``
before it, then spin):
    hardware.start_cycle()                 SYNC
    publish(the cycle before's sample)     every 1 / telemetry_hz, while the TPDOs are on the wire
    hardware.wait_inputs(collect)          this cycle's sensor frames, by a deadline (from SYNC)
    m = hardware.read()                    SI values, missing frames, device faults
    safety checks -> maybe the safe state  (latched until reset)
    u = law.step(q, q_dot, pA, pB, MRU predicted to now, dt since the last cycle)
    hardware.write(u, active)
A cycle that ends after the next deadline is an overrun (counted, as
ros2_control counts them); the deadlines it missed are skipped (counted too),
never caught up in a burst: the next cycle starts at the next deadline still ahead. Statistics live in
preallocated ring buffers (no allocation in the cycle); telemetry is handed to a
non-blocking publisher every ``1 / telemetry_hz``, the sample of one cycle at the
start of the next, while the wire carries its TPDOs (:data:`STAGES`).

The hardware is anything with the :class:`Hardware` methods (hil.core.hardware): the CANopen device
set (``hil.gateway.process``), or a mock. The law never sees it.

Faults are :class:`hil.core.faults.Fault` records (source, kind, detail, time): the
hardware's (``Measurement.faults``) and the loop's own (an input silent, late or not
finite, a joint near its limit, the MRU feed stale). The first one of a cycle puts the
loop in the safe state and is kept in ``ControlLoop.faults``; the ``safe_state`` health
event carries it (``fault`` its text, ``fault_kind``, ``fault_source``) and every other
fault of that cycle (``fault_records``); the state sample lists the texts (``faults``)
and the records (``fault_records``).

Inputs (:data:`INPUTS`, by signal name: hil.core.signals) are conditioned before anything stateful
sees them. A non-finite value (NaN, +-inf) is skipped: the last good value of that
input is held, the velocity estimate skips it (hil.control.estimator), and it is counted
(``nonfinite_inputs`` in telemetry); the same input non-finite for
``loop.missing_cycles_fault`` cycles in a row is the fault "<input>: not finite for
... ms" and the safe state. Until an input has had one good value the valves stay
neutral. An input the hardware reports as not this cycle's (``Measurement.stale``:
its frame missing or late) is degraded in the same way; a cycle with a degraded
joint runs the degraded policy (``degraded_policy``; docs/faults.md, "Degraded
mode"): by default the joint is predicted from its last good position and the law's
joint velocity reference, the PI integrators are frozen and the feed-forward goes
on; a degraded pressure is held (it only shapes the feed-forward). Telemetry says so
(``degraded``: which inputs, for how many cycles). The latched safe state and its
thresholds are unchanged: degraded is between healthy and safe.

Modes: ``idle`` (valves neutral), ``hold`` (tool point fixed in the base frame),
``compensate`` (fixed in the earth frame, entered with a ramp). The safe state:
valves neutral (HOLD, spool 0), mode idle, the fault published, then confirmed
once the valves report neutral on the bus (``safe_confirmed``); it latches until
a ``reset`` command. Commands come from any thread
through :meth:`ControlLoop.command`, which answers at once (accepted, or refused
with the reason) and hands accepted ones to the loop for its next cycle.
"""

from __future__ import annotations

import math
import queue
import threading
from collections.abc import Callable

from hil.control.estimator import VelocityEstimator
from hil.control.law import COMPENSATE, HOLD, ToolPointLaw
from hil.core.clock import WALL, Clock
from hil.core.faults import Fault, FaultKind
from hil.core.hardware import Hardware, Measurement
from hil.core.params import Config
from hil.core.rt import missed_deadlines, sleep_until
from hil.core.signals import INPUTS
from hil.gateway.loop_stats import COMPUTE_FROM, COMPUTE_TO, STAGES, LoopStats
from hil.gateway.mru import MruFilter
from hil.gateway.telemetry import state_sample

__all__ = ["COMPENSATE", "COMPUTE_FROM", "COMPUTE_TO", "DEGRADED_POLICIES", "HOLD", "IDLE", "INPUTS", "MODES",
           "STAGES", "ControlLoop", "Hardware", "LoopStats", "Measurement"]

IDLE = "idle"
# INPUTS (hil.core.signals): the measurement's inputs by signal name (the rig configuration's
# names), in the order q, pa, pb, ps of :class:`Measurement`
DEGRADED_POLICIES = ("predict_ref", "predict_est", "hold_command", "neutral", "last_value")
"""What a cycle with a joint missing or non-finite does (docs/faults.md, "Degraded mode"):
``predict_ref`` (the default, chosen by measurement) the joint from its last good
position and the law's joint velocity reference (what the valves were told), PI
integrators frozen, feed-forward on; ``predict_est`` the same with the estimated
velocity held from the last good cycle; ``hold_command`` the last spool command;
``neutral`` spool 0 at once; ``last_value`` the law on the last value as if it were
fresh (the behaviour before issue 17)."""
MODES = (IDLE, HOLD, COMPENSATE)
_COMMAND_FIELDS: dict[str, tuple[str, ...]] = {"mode": ("mode",), "reset": ()}
RESET_WAIT_S = 5.0          # a reset waits this long for a fault-free cycle (valve fault reset, node re-init)
MAX_PREDICT_STEP_S = 0.1    # the time a cycle may stand for (s): the step of the PI integrators and the blend,
                            # of a degraded joint's prediction and of the velocity estimate; longer (a clock
                            # jump) counts as one period


class ControlLoop:
    """The gateway's cycle. ``run()`` blocks until ``stop()`` (or ``duration_s``)."""

    def __init__(self, cfg: Config, hardware: Hardware, mru: MruFilter,
                 publish: Callable[[dict], None] | None = None,
                 publish_health: Callable[[dict], None] | None = None,
                 clock: Clock = WALL,
                 extra_telemetry: Callable[[], dict] | None = None,
                 degraded_policy: str = "predict_ref") -> None:
        if degraded_policy not in DEGRADED_POLICIES:
            raise ValueError(f"degraded_policy: {degraded_policy!r} is not one of {', '.join(DEGRADED_POLICIES)}")
        self.degraded_policy = degraded_policy
        self.cfg = cfg
        self.hw = hardware
        self.mru = mru
        self.law = ToolPointLaw(cfg.manipulator, cfg.controller)
        self.period_s = 1.0 / cfg.controller.rate_hz
        self.est = VelocityEstimator(self.period_s, cfg.controller.velocity_filter_hz)
        self.publish = publish
        self.publish_health = publish_health
        self.clock = clock                 # time, sleeping: the machine's, or virtual (hil.core.clock)
        self._perf = clock.perf_counter
        self.extra_telemetry = extra_telemetry     # more counters for the state sample (the gateway's links)
        self.stats = LoopStats()
        self.mode = IDLE
        self.safe = False                  # latched safe state
        self.stopped = False               # operator stop, latched
        self.faults: list[Fault] = []      # the fault of each safe-state entry since the last reset
        self._commands: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._decim = max(1, round(cfg.controller.rate_hz / cfg.loop.telemetry_hz))
        self._lock = threading.Lock()
        self.last_u = (0.0, 0.0, 0.0)
        self.last_m: Measurement | None = None
        self.safe_confirmed = False
        self._k = 0                                # cycles run by cycle()
        self._ts = [0.0] * (len(STAGES) + 1)       # this cycle's stage boundaries (perf_counter s)
        self._sample_due: tuple | None = None      # (clock s, MRU used, MRU age s) of a cycle to publish
        self._stages_pub: dict = {}                # per-stage p50/p99 for telemetry, refreshed once a second
        self._stages_at = 0
        self._miss: dict[str, list] = {}           # input label -> [consecutive misses, last cycle missed, share]
        self._reset_cycles = 0                     # > 0 while a reset waits for a fault-free cycle
        # input conditioning, per INPUTS entry
        self._good = [math.nan] * len(INPUTS)      # last good (finite, this cycle's) value
        self._bad_run = [0] * len(INPUTS)          # consecutive cycles non-finite
        self.degraded_run = [0] * len(INPUTS)          # consecutive cycles missing or non-finite
        self.nonfinite_inputs = [0] * len(INPUTS)  # non-finite values skipped, total
        self._qpred = [math.nan] * 3               # predicted joint positions while degraded
        self._t_prev_s = math.nan                  # the loop clock at the previous cycle (s)
        self.q_used = (math.nan, math.nan, math.nan)   # the joint positions the cycle used
        self.mru_degraded = 0                          # consecutive compensate cycles, MRU older than max_predict_s

    # ------------------------------------------------------------------ commands (any thread)

    def command(self, name: str, args: dict) -> dict:
        """Validate an operator command against the current state; accepted ones run next cycle.

        Commands (the schema): ``mode`` {"mode": "idle"|"hold"|"compensate"} (the mode
        the loop is already in is a no-op: nothing re-captured, no new ramp), ``stop``
        (valves neutral, latched; any arguments are ignored: a stop is never refused
        for a formality), ``reset`` {} (clears a stop; in the safe state, resets the
        devices' faults and leaves the safe state at the first cycle without a fault,
        within RESET_WAIT_S, else publishes ``reset_refused``). A field the schema does not name is refused, naming it.
        """
        with self._lock:
            if name == "stop":
                self._commands.put(("stop", None))
                return {"accepted": True}
            extra = sorted(str(k) for k in args if k not in _COMMAND_FIELDS.get(name, ())) \
                if isinstance(args, dict) else []
            if extra and name in _COMMAND_FIELDS:
                return {"accepted": False, "reason": f"{name}: unknown field {extra[0][:40]!r} "
                                                     f"(takes {', '.join(_COMMAND_FIELDS[name]) or 'none'})"}
            if name == "reset":
                self._commands.put(("reset", None))
                return {"accepted": True}
            if name == "mode":
                mode = args.get("mode") if isinstance(args, dict) else None
                if mode not in MODES:
                    return {"accepted": False, "reason": f"mode: {mode!r} is not one of {', '.join(MODES)}"}
                if self.stopped:
                    return {"accepted": False, "reason": "stop is latched: send reset first"}
                if self.safe and mode != IDLE:
                    why = "; ".join(f.text for f in self.faults[-3:]) or "no fault text"
                    return {"accepted": False, "reason": f"in the safe state: send reset first ({why})"}
                if mode == COMPENSATE:
                    now = self.clock.time()
                    if self.mru.stale(now, self.clock.monotonic()):
                        return {"accepted": False, "reason": "no fresh MRU sample: compensation needs the feed"}
                self._commands.put(("mode", mode))
                return {"accepted": True}
            return {"accepted": False, "reason": f"unknown command {name!r} (mode, stop, reset)"}

    def stop(self) -> None:
        self._stop.set()

    # ------------------------------------------------------------------ the cycle

    def _finish_reset(self, fault: Fault | None, now: float) -> None:
        """A reset leaves the safe state only once a cycle finds no fault; it waits up to
        RESET_WAIT_S for the devices to clear (valve fault reset, re-initialisation)."""
        if fault is None:
            self._reset_cycles = 0
            self.safe = False
            self.faults.clear()
            if self.publish_health is not None:
                self.publish_health({"t_s": now, "event": "reset", "detail": "safe state left: no fault"})
            return
        self._reset_cycles -= 1
        if self._reset_cycles == 0 and self.publish_health is not None:
            self.publish_health({"t_s": now, "event": "reset_refused", **fault.event_fields(),
                                 "detail": f"a fault is still there after {RESET_WAIT_S:g} s: the safe state stays"})

    def _enter_safe(self, fault: Fault, others: tuple[Fault, ...] = ()) -> None:
        """The safe state for ``fault`` (the first of the cycle); ``others``: the cycle's
        device faults, published with it."""
        if not self.safe:
            self.safe = True
            self.faults.append(fault)
            self.mode = IDLE
            self.safe_confirmed = False
            self.hw.write((0.0, 0.0, 0.0), False)
            if self.publish_health is not None:
                seen = [fault, *(f for f in others if f is not fault)]
                self.publish_health({"t_s": self.clock.time(), "event": "safe_state", **fault.event_fields(),
                                     "fault_records": [f.as_dict() for f in seen]})

    def _apply_commands(self, q: tuple[float, float, float], mru4) -> None:
        while True:
            try:
                kind, arg = self._commands.get_nowait()
            except queue.Empty:
                return
            if kind == "stop":
                self.stopped = True
                self.mode = IDLE
                self.safe_confirmed = False
            elif kind == "reset":
                self.stopped = False
                self._miss.clear()                 # the operator's reset restarts the late-share memory
                if self.safe:
                    done = self.hw.reset_faults()
                    self._reset_cycles = max(1, round(RESET_WAIT_S / self.period_s))
                    if self.publish_health is not None:
                        self.publish_health({"t_s": self.clock.time(), "event": "reset_requested", "devices": done})
            elif kind == "mode" and not self.stopped and not self.safe:
                if arg == self.mode:
                    continue                       # already there: nothing re-captured, no new ramp
                if arg != IDLE and not all(v - v == 0.0 for v in q):
                    if self.publish_health is not None:
                        self.publish_health({"t_s": self.clock.time(), "event": "mode_refused", "mode": arg,
                                             "detail": "no finite reading of every joint yet: nothing to capture"})
                    continue
                if arg == COMPENSATE:
                    self.law.capture_target(q, mru4, COMPENSATE, self.cfg.loop.ramp_s)
                elif arg == HOLD:
                    self.law.capture_target(q, mru4, HOLD)
                self.mode = arg

    def _misses(self, m: Measurement, now: float) -> Fault | None:
        """Per input frame: consecutive cycles without it by the read, and the share of
        recent cycles without it (exponential average over twice ``missing_cycles_fault``
        cycles, so that a device gone silent trips the first bound first). Either past
        its bound is a fault: a silent device, or frames that come too late or too
        seldom to be this cycle's (their values would be stale)."""
        k, n = self._k, self.cfg.loop.missing_cycles_fault
        a = 0.5 / n
        for label in m.missing:
            st = self._miss.get(label)
            if st is None:
                st = self._miss[label] = [0, -2, 0.0]
            run = st[0] + 1 if st[1] == k - 1 else 1
            share = (1.0 - a) * st[2] * (1.0 - a) ** max(k - st[1] - 1, 0) + a
            st[0], st[1], st[2] = run, k, share
            if run >= n:
                return Fault(label, FaultKind.INPUT_SILENT,
                             f"silent for {1e3 * run * self.period_s:.0f} ms (>= {n} cycles)", now)
            if share > self.cfg.loop.late_share_fault:
                return Fault(label, FaultKind.INPUT_LATE,
                             f"late or missing in {100 * share:.1f} % of the last ~{2 * n} cycles "
                             f"(> {100 * self.cfg.loop.late_share_fault:.0f} %)", now)
        return None

    def _condition(self, m: Measurement, now: float) -> tuple[list[float], list[int], Fault | None]:
        """This cycle's inputs: the value where it is this cycle's and finite, else the last
        good one. Returns (values in INPUTS order, indices of the degraded inputs, the
        non-finite fault or None). Counts non-finite values per input, and the cycle in
        ``stats.nonfinite`` if it had one."""
        raw = (*m.q, *m.pa, *m.pb, m.ps_pa)
        stale = m.stale
        good, deg_run = self._good, self.degraded_run
        deg: list[int] = []
        fault = None
        bad = False
        for j in range(len(INPUTS)):
            v = raw[j]
            if stale and INPUTS[j] in stale:
                pass                                 # not this cycle's: held, degraded
            elif v - v == 0.0:                       # finite
                good[j] = v
                self._bad_run[j] = 0
                deg_run[j] = 0
                continue
            else:                                    # NaN or +-inf: skipped, held, counted
                bad = True
                self.nonfinite_inputs[j] += 1
                self._bad_run[j] += 1
                n = self._bad_run[j]
                if fault is None and n >= self.cfg.loop.missing_cycles_fault:
                    fault = Fault(INPUTS[j], FaultKind.INPUT_NONFINITE,
                                  f"not finite for {1e3 * n * self.period_s:.0f} ms "
                                  f"(>= {self.cfg.loop.missing_cycles_fault} cycles)", now)
            deg_run[j] += 1
            deg.append(j)
        if bad:
            self.stats.nonfinite += 1
        return good, deg, fault

    def _check(self, m: Measurement, q_used, nonfinite: Fault | None, now: float,
               now_mono: float) -> Fault | None:
        """This cycle's fault, the first of: the hardware's, an input frame silent or late,
        an input not finite, a joint near its limit, the MRU stale while compensating."""
        if m.faults:
            return m.faults[0]
        if m.missing:
            missing = self._misses(m, now)
            if missing is not None:
                return missing
        if nonfinite is not None:
            return nonfinite
        man, marg = self.cfg.manipulator, self.cfg.loop.limit_margin
        for i in range(3):
            q = q_used[i]
            if not math.isfinite(q):
                continue       # no good reading yet: the law is skipped
            if not man.q_min[i] + marg[i] <= q <= man.q_max[i] - marg[i]:
                return Fault(INPUTS[i], FaultKind.JOINT_LIMIT, f"q = {q:.4f} within {marg[i]} of its limits "
                                                               f"[{man.q_min[i]}, {man.q_max[i]}]", now)
        if self.mode == COMPENSATE and self.mru.stale(now, now_mono):
            return Fault("mru", FaultKind.MRU_STALE, f"feed stale ({1e3 * self.mru.age(now, now_mono):.0f} ms > "
                                                     f"{1e3 * self.mru.limits.stale_s:.0f} ms)", now)
        return None

    def cycle(self) -> tuple[float, float, tuple[float, float, float, float]]:
        """One read -> update -> write cycle (exposed for tests and mocks).

        Returns (perf_counter at read, clock time, the MRU prediction used)."""
        hw = self.hw
        ts = self._ts
        ts[0] = self._perf()
        hw.start_cycle()
        ts[1] = self._perf()
        if self._sample_due is not None:           # the cycle before's sample, while the TPDOs are on the wire
            self._publish_due()
        ts[2] = self._perf()
        hw.wait_inputs(max(0.0, self.cfg.loop.collect_frac * self.period_s - (ts[2] - ts[1])))
        t_c0 = ts[3] = self._perf()
        m = hw.read()
        ts[4] = self._perf()
        if m.missing:
            self.stats.incomplete += 1
        now, now_mono = self.clock.time(), self.clock.monotonic()
        dt_s = now - self._t_prev_s                # the time this cycle stands for: more than a
        self._t_prev_s = now                       # period after skipped deadlines
        if not 0.0 < dt_s <= MAX_PREDICT_STEP_S:
            dt_s = self.period_s                   # the first cycle, or the clock jumped
        mru4 = self.mru.predict(now, now_mono)
        self._k += 1
        v, deg, nonfinite = self._condition(m, now)
        q_deg = [j for j in deg if j < 3]
        if q_deg:                                  # the estimator skips what is not this cycle's
            q_est = [v[0], v[1], v[2]]
            for j in q_deg:
                q_est[j] = math.nan
            qd = self.est.update(q_est, dt_s)
        else:
            qd = self.est.update(m.q, dt_s)        # every joint this cycle's and finite
        q = self._joints(v, q_deg, qd, dt_s)
        self.q_used = q
        if deg:
            self.stats.degraded += 1
            self.last_m = Measurement(q, (v[3], v[4], v[5]), (v[6], v[7], v[8]), v[9], m.spool, m.missing,
                                      m.faults, m.valves_neutral, m.stale)
        else:
            self.last_m = m
        self._apply_commands(q, mru4)
        fault = self._check(m, q, nonfinite, now, now_mono)
        if self._reset_cycles:
            self._finish_reset(fault, now)
        elif fault is not None and not self.safe:
            self._enter_safe(fault, m.faults)
        finite = not deg or all(x - x == 0.0 for x in v[:9])   # every input has had a good value
        if self.mode == COMPENSATE and self.mru.age(now, now_mono) > self.mru.limits.max_predict_s:
            self.mru_degraded += 1                     # the reference no longer predicted: degraded
        else:
            self.mru_degraded = 0
        policy = self.degraded_policy if q_deg else None
        if policy is None and self.mru_degraded and self.degraded_policy in ("predict_ref", "predict_est"):
            policy = "predict_ref"                 # the joints are fresh: only the integration frozen
        ts[6] = ts[5] = self._perf()          # checks done; the law's stage starts
        if self.mode == IDLE or self.safe or self.stopped or not finite:
            u = (0.0, 0.0, 0.0)
            hw.write(u, False)
            if (self.safe or self.stopped) and not self.safe_confirmed and m.valves_neutral:
                self.safe_confirmed = True          # the valves report neutral on the bus
                if self.publish_health is not None:
                    self.publish_health({"t_s": now, "event": "safe_state_confirmed",
                                         **(self.faults[-1].event_fields() if self.faults else {"fault": "stop"})})
        elif policy is None or policy == "last_value":
            u = self.law.step(q, (qd[0], qd[1], qd[2]), (v[3], v[4], v[5]), (v[6], v[7], v[8]), mru4, dt_s)
            ts[6] = self._perf()
            hw.write(u, True)
        elif policy == "hold_command":
            u = self.last_u
            hw.write(u, True)
        elif policy == "neutral":
            u = (0.0, 0.0, 0.0)
            hw.write(u, True)
        else:                                      # predict_ref, predict_est: feedback integration frozen
            integ = self.law.integral
            held = (integ[0], integ[1], integ[2])
            u = self.law.step(q, (qd[0], qd[1], qd[2]), (v[3], v[4], v[5]), (v[6], v[7], v[8]), mru4, dt_s)
            integ[0], integ[1], integ[2] = held
            ts[6] = self._perf()
            hw.write(u, True)
        self.last_u = u
        ts[7] = self._perf()
        return t_c0, now, mru4

    def _publish_due(self) -> None:
        """Publish the state sample of the cycle marked by :meth:`run` (its fields are still
        that cycle's: this one has only sent SYNC so far)."""
        now, mru4, age = self._sample_due
        self._sample_due = None
        self.publish(self.telemetry(now, mru4, age))

    def _joints(self, v: list[float], q_deg: list[int], qd, dt_s: float) -> tuple[float, float, float]:
        """The joint positions the cycle uses: this cycle's where good; for a degraded
        joint under ``predict_ref`` its last good position advanced each cycle by the law's
        joint velocity reference (``predict_est``: by the velocity estimate, held since
        the last good cycle) times ``dt_s``, the loop clock's time since the previous
        cycle (s; more than a period after skipped deadlines: the valves kept moving the
        joint meanwhile), while the law runs, else the last good position."""
        if not q_deg:
            return v[0], v[1], v[2]
        q = [v[0], v[1], v[2]]
        policy = self.degraded_policy
        running = self.mode != IDLE and not self.safe and not self.stopped
        if running and policy in ("predict_ref", "predict_est"):     # idle: nothing moves it, held
            qp = self._qpred
            rate = self.law.qd_ref if policy == "predict_ref" else qd
            for j in q_deg:
                if self.degraded_run[j] == 1 or qp[j] != qp[j]:
                    qp[j] = v[j]                   # the last good position
                qp[j] += rate[j] * dt_s
                q[j] = qp[j]
        return q[0], q[1], q[2]

    def run(self, duration_s: float | None = None) -> dict:
        """Run cycles at absolute deadlines until stop() or duration; returns the stats summary."""
        period, spin = self.period_s, self.cfg.loop.spin_s
        clock = self.clock
        t_start = clock.monotonic()
        deadline = t_start + period
        k = 0
        while not self._stop.is_set():
            sleep_until(deadline, spin, clock)     # sleep to just before the deadline, then spin
            t0 = clock.monotonic()
            lateness = t0 - deadline
            t_c0, now, mru4 = self.cycle()
            ts = self._ts
            compute = ts[COMPUTE_TO] - t_c0
            k += 1
            age = self.mru.age(now, clock.monotonic())
            if self.publish is not None and k % self._decim == 0:
                self._sample_due = (now, mru4, age)    # published by the next cycle, after its SYNC
            self.stats.record_stages(ts)
            self.stats.record(lateness, compute, age)
            deadline += period
            skipped = missed_deadlines(deadline, period, clock.monotonic())
            if skipped:                            # overrun: skip the missed deadlines
                self.stats.overruns += 1
                self.stats.skipped += skipped
                deadline += skipped * period
            if duration_s is not None and clock.monotonic() - t_start >= duration_s - 1e-9:
                break
        if self._sample_due is not None:           # the last cycle's sample
            self._publish_due()
        return self.stats.summary()

    # ------------------------------------------------------------------ telemetry

    def stages_recent(self) -> dict:
        """Per-stage p50/p99 (us) over the last second of cycles, recomputed once a second
        (with the rest of the state sample, in the next cycle's wire time: STAGES)."""
        n = self.stats.n
        per_s = max(1, int(round(1.0 / self.period_s)))
        if n and (not self._stages_pub or n - self._stages_at >= per_s):
            self._stages_pub = self.stats.stages_us(last=min(n, per_s, self.stats.size))
            self._stages_at = n
        return self._stages_pub

    def telemetry(self, now: float, mru4, mru_age_s: float | None = None) -> dict:
        """The state sample published on hil/<rig>/state (hil.gateway.telemetry.state_sample)."""
        return state_sample(self, now, mru4, mru_age_s)
