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
(DESIGN point 2; (14) as printed ascends it). Scaling the gradient by W^-1 makes
the projected self-motion (I - J_W^+ J) W^-1 dh/dq a descent direction at every
pose, because (I - J_W^+ J) W^-1 is symmetric positive semi-definite; the plain
-k dh/dq of the paper, projected by the W-weighted (13), raises h at some poses.

No I/O, no time, no threads: the caller owns the clock and passes the cycle's
measurements; :meth:`ToolPointLaw.step` returns three spool fractions in [-1, 1].
"""

from __future__ import annotations

from hil.actuator import lever_arm, pi_step, valve_feedforward
from hil.kinematics import forward_kinematics, jacobian
from hil.params import Controller, Manipulator
from hil.redundancy import joint_limit_gradient, resolve_rates, velocity_weights_inverse, weighted_pinv
from hil.reference import compensation_reference, tool_point_earth

__all__ = ["ToolPointLaw", "COMPENSATE", "HOLD"]

COMPENSATE = "compensate"
"""Global fixation: hold the tool point fixed in the earth frame (section 3.2)."""
HOLD = "hold"
"""Hold the tool point fixed in the base frame."""


class ToolPointLaw:
    """Tool-point law with its only state: the three PI integrators and the target.

    Units: q (rad, rad, m), q_dot (rad/s, rad/s, m/s), pressures (Pa), MRU sample
    (h m, h_dot m/s, phi rad, phi_dot rad/s). After each step the intermediate
    signals are readable as attributes (``x``, ``x_ref``, ``qd_ref``, ``v_ref``,
    ``u_ff``) for telemetry.
    """

    __slots__ = (
        "_l1", "_l2", "_qmin", "_qmax", "_winv", "_kp", "_kd", "_kh", "_e",
        "_lev1", "_lev2", "_aa", "_ab", "_kv", "_ps", "_pt", "_dpmin", "_pikp", "_piki", "_wff",
        "dt_s", "integral", "mode", "target",
        "x", "xd", "x_ref", "xd_ref", "qd_ref", "v_ref", "u_ff",
    )

    def __init__(self, manip: Manipulator, ctrl: Controller) -> None:
        self._l1 = manip.link1_m
        self._l2 = manip.link2_m
        self._qmin = manip.q_min
        self._qmax = manip.q_max
        self._winv = velocity_weights_inverse(ctrl.qd_min, ctrl.qd_max)
        self._kp = ctrl.kp_task_1_s
        self._kd = ctrl.kd_task
        self._kh = ctrl.null_space_gain if ctrl.null_space else 0.0
        self._e = manip.base_offset_m
        lv = manip.levers
        self._lev1 = (lv[0].radius_m, lv[0].pivot_distance_m, lv[0].psi0_rad)
        self._lev2 = (lv[1].radius_m, lv[1].pivot_distance_m, lv[1].psi0_rad)
        self._aa = tuple(c.area_a_m2 for c in manip.cylinders)
        self._ab = tuple(c.area_b_m2 for c in manip.cylinders)
        self._kv = tuple(manip.valve_gain(i) for i in range(3))
        self._ps = manip.supply_pa
        self._pt = manip.tank_pa
        self._dpmin = ctrl.dp_min_frac * manip.supply_pa
        self._pikp = ctrl.pi_kp_1_m_s
        self._piki = ctrl.pi_ki_1_m
        self._wff = ctrl.ff_weight
        self.dt_s = 1.0 / ctrl.rate_hz
        self.integral = [0.0, 0.0, 0.0]
        self.mode = COMPENSATE
        self.target = (0.0, 0.0)
        self.x = self.xd = self.x_ref = self.xd_ref = (0.0, 0.0)
        self.qd_ref = self.v_ref = self.u_ff = (0.0, 0.0, 0.0)

    # ------------------------------------------------------------------ targets

    def tool_point(self, q: tuple[float, float, float]) -> tuple[float, float]:
        """Base-frame tool point f(q) (m)."""
        return forward_kinematics(q[0], q[1], q[2], self._l1, self._l2)

    def capture_target(self, q: tuple[float, float, float], mru: tuple[float, float, float, float],
                       mode: str = COMPENSATE) -> None:
        """Make the current tool point the target of ``mode`` and reset the integrators.

        compensate: the target is the tool point in the earth frame, from q and
        the MRU's (h, phi); hold: the tool point in the base frame.
        """
        x1, x2 = self.tool_point(q)
        if mode == COMPENSATE:
            self.target = tool_point_earth(x1, x2, mru[0], mru[2], self._e)
        elif mode == HOLD:
            self.target = (x1, x2)
        else:
            raise ValueError(f"mode: {mode!r} is not {COMPENSATE!r} or {HOLD!r}")
        self.mode = mode
        self.integral = [0.0, 0.0, 0.0]

    # ------------------------------------------------------------------ the cycle

    def step(self, q: tuple[float, float, float], qd: tuple[float, float, float],
             pa: tuple[float, float, float], pb: tuple[float, float, float],
             mru: tuple[float, float, float, float]) -> tuple[float, float, float]:
        """One control cycle: measurements in, spool fractions (u1, u2, u3) out."""
        if self.mode == COMPENSATE:
            xr1, xr2, xdr1, xdr2 = compensation_reference(
                self.target[0], self.target[1], mru[0], mru[1], mru[2], mru[3], self._e)
        else:
            xr1, xr2 = self.target
            xdr1 = xdr2 = 0.0
        return self.step_reference(q, qd, pa, pb, xr1, xr2, xdr1, xdr2)

    def step_reference(self, q: tuple[float, float, float], qd: tuple[float, float, float],
                       pa: tuple[float, float, float], pb: tuple[float, float, float],
                       xr1: float, xr2: float, xdr1: float, xdr2: float) -> tuple[float, float, float]:
        """One control cycle towards a given base-frame reference (m, m/s)."""
        q1, q2, q3 = q
        qd1, qd2, qd3 = qd
        l1, l2 = self._l1, self._l2
        x1, x2 = forward_kinematics(q1, q2, q3, l1, l2)
        j = jacobian(q1, q2, q3, l1, l2)
        xd1 = j[0] * qd1 + j[1] * qd2 + j[2] * qd3
        xd2 = j[3] * qd1 + j[4] * qd2 + j[5] * qd3
        kp, kd = self._kp, self._kd
        xc1 = xdr1 + kp * (xr1 - x1) + kd * (xdr1 - xd1)
        xc2 = xdr2 + kp * (xr2 - x2) + kd * (xdr2 - xd2)
        p = weighted_pinv(j, self._winv)
        kh = self._kh
        if kh:
            g1, g2, g3 = joint_limit_gradient(q1, q2, q3, self._qmin, self._qmax)
            w = self._winv
            qd0 = (-kh * w[0] * g1, -kh * w[1] * g2, -kh * w[2] * g3)
        else:
            qd0 = (0.0, 0.0, 0.0)
        r1, r2, r3 = resolve_rates(j, p, xc1, xc2, qd0)
        c1 = lever_arm(q1, *self._lev1)
        c2 = lever_arm(q2, *self._lev2)
        vr1, vr2, vr3 = c1 * r1, c2 * r2, r3
        aa, ab, kv, ps, pt, dpmin, wff = self._aa, self._ab, self._kv, self._ps, self._pt, self._dpmin, self._wff
        f1 = wff * valve_feedforward(vr1, pa[0], pb[0], ps, pt, aa[0], ab[0], kv[0], dpmin)
        f2 = wff * valve_feedforward(vr2, pa[1], pb[1], ps, pt, aa[1], ab[1], kv[1], dpmin)
        f3 = wff * valve_feedforward(vr3, pa[2], pb[2], ps, pt, aa[2], ab[2], kv[2], dpmin)
        integ, dt, pkp, pki = self.integral, self.dt_s, self._pikp, self._piki
        u1, integ[0] = pi_step(integ[0], vr1 - c1 * qd1, dt, pkp[0], pki[0], f1)
        u2, integ[1] = pi_step(integ[1], vr2 - c2 * qd2, dt, pkp[1], pki[1], f2)
        u3, integ[2] = pi_step(integ[2], vr3 - qd3, dt, pkp[2], pki[2], f3)
        self.x = (x1, x2)
        self.xd = (xd1, xd2)
        self.x_ref = (xr1, xr2)
        self.xd_ref = (xdr1, xdr2)
        self.qd_ref = (r1, r2, r3)
        self.v_ref = (vr1, vr2, vr3)
        self.u_ff = (f1, f2, f3)
        return u1, u2, u3
