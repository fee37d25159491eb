"""The tool-point control law of Fig. 5 and 6, one cycle as a method on Python floats.

    x, x_dot        = f(q), J(q) q_dot                              (1)-(5)
    x_ref, x_ref_dot  from the MRU sample (compensate, (29)-(33)) or a fixed
                      base-frame point (hold)
    x_cmd_dot       = x_ref_dot + Kp (x_ref - x) + Kd (x_ref_dot - x_dot)   Fig. 6
    q_ref_dot       = J_W^+ x_cmd_dot + (I - J_W^+ J) q0_dot,
                      q0_dot = -k_h W^-1 dh/dq                      (11)-(16)
    v_ref, v        = C(q) q_ref_dot, C(q) q_dot                    (17)-(18)
    u               = w_ff D(p) v_ref + PI(v_ref - v), clipped      Fig. 5, (19)-(23)

The null-space velocity descends the joint-limit cost (15) in the metric of W
(docs/paper.md, departure 2; (14) as printed ascends it). Scaling the gradient by W^-1 makes
the projected self-motion (I - J_W^+ J) W^-1 dh/dq a descent direction at every
pose, because (I - J_W^+ J) W^-1 is symmetric positive semi-definite; the plain
-k dh/dq of the paper, projected by the W-weighted (13), raises h at some poses.

No I/O, no time, no threads: the caller owns the clock and passes the cycle's
measurements; :meth:`ToolPointLaw.step` returns three spool fractions in [-1, 1].
"""

from __future__ import annotations

from hil.control.actuator import pi_step, valve_feedforward
from hil.control.redundancy import (
    joint_limit_gradient_coefficients,
    velocity_weights_inverse,
    weighted_rates,
)
from hil.control.reference import compensation_reference
from hil.core.geometry import lever_arm
from hil.core.kinematics import forward_kinematics, kinematics, tool_point_earth
from hil.core.params import Controller, Manipulator

__all__ = ["COMPENSATE", "HOLD", "ToolPointLaw"]

COMPENSATE = "compensate"
"""Global fixation: hold the tool point fixed in the earth frame (section 3.2)."""
HOLD = "hold"
"""Hold the tool point fixed in the base frame."""


class ToolPointLaw:
    """Tool-point law with its only state: the three PI integrators and the target.

    Units: q (rad, rad, m), q_dot (rad/s, rad/s, m/s), pressures (Pa), MRU sample
    (h m, h_dot m/s, phi rad, phi_dot rad/s). After each step the intermediate
    signals are readable as properties (``x``, ``xd``, ``x_ref``, ``xd_ref``,
    ``qd_ref``, ``v_ref``, ``u_ff``) for telemetry; the cycle itself only stores
    one tuple.
    """

    __slots__ = (
        "_e",
        "_k",
        "_l1",
        "_l2",
        "_sig",
        "blend",
        "blend_rate_1_s",
        "dt_s",
        "hold_point",
        "integral",
        "mode",
        "target",
    )

    def __init__(self, manip: Manipulator, ctrl: Controller) -> None:
        self._l1 = manip.link1_m
        self._l2 = manip.link2_m
        lv = manip.levers
        winv = velocity_weights_inverse(ctrl.qd_min, ctrl.qd_max)
        kh = ctrl.null_space_gain if ctrl.null_space else 0.0
        centre, coef = joint_limit_gradient_coefficients(manip.q_min, manip.q_max)
        # every constant of the cycle in one tuple, unpacked once per step
        self._k = (
            manip.link1_m, manip.link2_m, ctrl.kp_task_1_s, ctrl.kd_task, winv, centre,
            tuple(-kh * w * c for w, c in zip(winv, coef)),
            (lv[0].radius_m, lv[0].pivot_distance_m, lv[0].psi0_rad),
            (lv[1].radius_m, lv[1].pivot_distance_m, lv[1].psi0_rad),
            tuple(c.area_a_m2 for c in manip.cylinders), tuple(c.area_b_m2 for c in manip.cylinders),
            tuple(manip.valve_gain(i) for i in range(3)), manip.supply_pa, manip.tank_pa,
            ctrl.dp_min_frac * manip.supply_pa, ctrl.ff_weight,
            ctrl.pi_kp_1_m_s, ctrl.pi_ki_1_m,
        )
        self._e = manip.base_offset_m
        self.dt_s = 1.0 / ctrl.rate_hz
        self.integral = [0.0, 0.0, 0.0]
        self.mode = COMPENSATE
        self.target = (0.0, 0.0)
        self._sig = (0.0,) * 17
        self.blend = 1.0
        self.blend_rate_1_s = 0.0
        self.hold_point = (0.0, 0.0)

    # ------------------------------------------------------------------ targets

    def tool_point(self, q: tuple[float, float, float]) -> tuple[float, float]:
        """Base-frame tool point f(q) (m)."""
        return forward_kinematics(q[0], q[1], q[2], self._l1, self._l2)

    def capture_target(self, q: tuple[float, float, float], mru: tuple[float, float, float, float],
                       mode: str = COMPENSATE, ramp_s: float = 0.0) -> None:
        """Make the current tool point the target of ``mode`` and reset the integrators.

        compensate: the target is the tool point in the earth frame, from q and
        the MRU's (h, phi); hold: the tool point in the base frame. With
        ``ramp_s`` > 0, entering compensate blends the reference from holding the
        base-frame point to the earth-fixed one over that time (never a step):
            x_ref = x_hold + b (x_comp - x_hold),  b: 0 -> 1 at rate 1 / ramp_s,
            x_ref_dot = b x_comp_dot + b_dot (x_comp - x_hold).
        """
        x1, x2 = self.tool_point(q)
        if mode == COMPENSATE:
            self.target = tool_point_earth(x1, x2, mru[0], mru[2], self._e)
            self.blend = 0.0 if ramp_s > 0.0 else 1.0
            self.blend_rate_1_s = 1.0 / ramp_s if ramp_s > 0.0 else 0.0
        elif mode == HOLD:
            self.target = (x1, x2)
        else:
            raise ValueError(f"mode: {mode!r} is not {COMPENSATE!r} or {HOLD!r}")
        self.hold_point = (x1, x2)
        self.mode = mode
        self.integral = [0.0, 0.0, 0.0]

    # ------------------------------------------------------------------ the cycle

    def step(self, q: tuple[float, float, float], qd: tuple[float, float, float],
             pa: tuple[float, float, float], pb: tuple[float, float, float],
             mru: tuple[float, float, float, float], dt_s: float | None = None) -> tuple[float, float, float]:
        """One control cycle: measurements in, spool fractions (u1, u2, u3) out.

        The reference is (29)-(33) from the MRU sample in compensate mode, the
        captured base-frame point (zero velocity) in hold mode. ``dt_s`` (s) is the
        time this cycle stands for, by which the PI integrators and the blend advance:
        the loop clock's time since the previous cycle, more than a period after
        skipped deadlines; None: the nominal period 1 / rate_hz.
        """
        dt = self.dt_s if dt_s is None else dt_s
        if self.mode == COMPENSATE:
            xr1, xr2, xdr1, xdr2 = compensation_reference(
                self.target[0], self.target[1], mru[0], mru[1], mru[2], mru[3], self._e)
            b = self.blend
            if b < 1.0:
                h1, h2 = self.hold_point
                rate = self.blend_rate_1_s
                xdr1 = b * xdr1 + rate * (xr1 - h1)
                xdr2 = b * xdr2 + rate * (xr2 - h2)
                xr1 = h1 + b * (xr1 - h1)
                xr2 = h2 + b * (xr2 - h2)
                b += rate * dt
                self.blend = min(1.0, b)
        else:
            xr1, xr2 = self.target
            xdr1 = xdr2 = 0.0
        q1, q2, q3 = q
        qd1, qd2, qd3 = qd
        (l1, l2, kp, kd, winv, (a1, a2, a3), (n1, n2, n3), lev1, lev2, aa, ab, kv, ps, pt, dpmin, wff,
         pkp, pki) = self._k
        x1, x2, j11, j12, j13, j21, j22, j23 = kinematics(q1, q2, q3, l1, l2)
        j = (j11, j12, j13, j21, j22, j23)
        xd1 = j11 * qd1 + j12 * qd2 + j13 * qd3
        xd2 = j21 * qd1 + j22 * qd2 + j23 * qd3
        xc1 = xdr1 + kp * (xr1 - x1) + kd * (xdr1 - xd1)
        xc2 = xdr2 + kp * (xr2 - x2) + kd * (xdr2 - xd2)
        # q0_dot = -k_h W^-1 dh/dq, with dh/dq_i = c_i (q_i - a_i) and n_i = -k_h W^-1_i c_i
        r1, r2, r3 = weighted_rates(j, winv, xc1, xc2, (n1 * (q1 - a1), n2 * (q2 - a2), n3 * (q3 - a3)))
        c1 = lever_arm(q1, *lev1)
        c2 = lever_arm(q2, *lev2)
        vr1, vr2, vr3 = c1 * r1, c2 * r2, r3
        f1 = wff * valve_feedforward(vr1, pa[0], pb[0], ps, pt, aa[0], ab[0], kv[0], dpmin)
        f2 = wff * valve_feedforward(vr2, pa[1], pb[1], ps, pt, aa[1], ab[1], kv[1], dpmin)
        f3 = wff * valve_feedforward(vr3, pa[2], pb[2], ps, pt, aa[2], ab[2], kv[2], dpmin)
        integ = self.integral
        u1, integ[0] = pi_step(integ[0], vr1 - c1 * qd1, dt, pkp[0], pki[0], f1)
        u2, integ[1] = pi_step(integ[1], vr2 - c2 * qd2, dt, pkp[1], pki[1], f2)
        u3, integ[2] = pi_step(integ[2], vr3 - qd3, dt, pkp[2], pki[2], f3)
        self._sig = (x1, x2, xd1, xd2, xr1, xr2, xdr1, xdr2, r1, r2, r3, vr1, vr2, vr3, f1, f2, f3)
        return u1, u2, u3

    # ------------------------------------------------------------------ last cycle's signals

    @property
    def x(self) -> tuple[float, float]:
        """Tool point f(q) in the base frame (m)."""
        return self._sig[0:2]

    @property
    def xd(self) -> tuple[float, float]:
        """Tool velocity J q_dot in the base frame (m/s)."""
        return self._sig[2:4]

    @property
    def x_ref(self) -> tuple[float, float]:
        """Reference tool point in the base frame (m)."""
        return self._sig[4:6]

    @property
    def xd_ref(self) -> tuple[float, float]:
        """Reference tool velocity in the base frame (m/s)."""
        return self._sig[6:8]

    @property
    def qd_ref(self) -> tuple[float, float, float]:
        """Joint velocity reference of (13) (rad/s, rad/s, m/s)."""
        return self._sig[8:11]

    @property
    def v_ref(self) -> tuple[float, float, float]:
        """Cylinder velocity reference C(q) q_ref_dot (m/s)."""
        return self._sig[11:14]

    @property
    def u_ff(self) -> tuple[float, float, float]:
        """Weighted feed-forward spool fractions w_ff D(p) v_ref."""
        return self._sig[14:17]
