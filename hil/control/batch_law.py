"""The tool-point law of :mod:`hil.control.law` over a batch of runs at once, in numpy.

:class:`BatchToolPointLaw` is :meth:`hil.control.law.ToolPointLaw.step` in compensate mode
(the earth-fixed target captured at the start, no blend ramp) on arrays with one column per
run: kinematics (1)-(5), the task-space PD of Fig. 6, the weighted rates with the
null-space term (11)-(16), the lever arms (17)-(18), the two-chamber feed-forward (19)-(23)
with its guards and Fig. 5's PI with conditional integration. The gains may differ per
run; the manipulator is shared. The same operations in the same order as the scalar law
(only numpy's rounding of transcendental functions differs); ``tests/test_batch_law.py``
holds it to ``ToolPointLaw``. It is for the offline tools (``hil tune``, ``hil
operability``); the gateway runs ``ToolPointLaw``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hil.control.redundancy import joint_limit_gradient_coefficients, velocity_weights_inverse, weighted_rates
from hil.control.reference import reference_from_rotation
from hil.core.params import Controller, Manipulator

__all__ = ["BatchToolPointLaw", "compensation_references", "tool_points_earth"]


def compensation_references(xt_m, yt_m, h_m, hd_m_s, phi_rad, phid_rad_s, e_m: float):
    """:func:`hil.control.reference.compensation_reference` (29)-(33) on arrays (broadcast):
    (x_ref1, x_ref2, x_ref1_dot, x_ref2_dot) in m and m/s, base frame."""
    return reference_from_rotation(np.cos(phi_rad), np.sin(phi_rad), xt_m, yt_m, h_m, hd_m_s, phid_rad_s, e_m)


def tool_points_earth(x1_m, x2_m, h_m, phi_rad, e_m: float):
    """:func:`hil.core.kinematics.tool_point_earth` on arrays: earth-frame (X, Y) (m) of
    base-frame points."""
    c, s = np.cos(phi_rad), np.sin(phi_rad)
    return -e_m * c + c * x1_m - s * x2_m, h_m - e_m * s + s * x1_m + c * x2_m


class BatchToolPointLaw:
    """``ToolPointLaw`` for ``len(ctrls)`` runs: one column per controller of ``ctrls``.

    State: the PI integrators ``integral`` (3, n) (m). Units as ``ToolPointLaw``: q (rad,
    rad, m), q_dot (rad/s, rad/s, m/s), pressures (Pa); arrays (3, n).
    """

    def __init__(self, manip: Manipulator, ctrls: Sequence[Controller]) -> None:
        n = len(ctrls)
        rates = {c.rate_hz for c in ctrls}
        if len(rates) > 1:
            raise ValueError("BatchToolPointLaw: every controller must share rate_hz")

        def col(v) -> np.ndarray:
            return np.asarray(v, dtype=float).reshape(-1, 1)

        def per(fn) -> np.ndarray:
            return np.array([fn(c) for c in ctrls], dtype=float)

        self.n = n
        self.l1, self.l2 = manip.link1_m, manip.link2_m
        self.dt_s = 1.0 / ctrls[0].rate_hz if n else 0.0
        lev = [(lv.radius_m, lv.pivot_distance_m, lv.psi0_rad) for lv in manip.levers]
        r_l = col([lv[0] for lv in lev])
        d_l = col([lv[1] for lv in lev])
        self._psi0 = col([lv[2] for lv in lev])
        self._rr_dd = r_l * r_l + d_l * d_l
        self._two_rd = 2.0 * r_l * d_l
        self._rd = r_l * d_l
        self.kp = per(lambda c: c.kp_task_1_s)
        self.kd = per(lambda c: c.kd_task)
        self.ff_weight = per(lambda c: c.ff_weight)
        self.pi_kp = np.array([c.pi_kp_1_m_s for c in ctrls], dtype=float).T.reshape(3, n)
        self.pi_ki = np.array([c.pi_ki_1_m for c in ctrls], dtype=float).T.reshape(3, n)
        self.winv = np.array([velocity_weights_inverse(c.qd_min, c.qd_max) for c in ctrls],
                             dtype=float).T.reshape(3, n)
        centre, coef = joint_limit_gradient_coefficients(manip.q_min, manip.q_max)
        self._centre = col(centre)
        kh = per(lambda c: c.null_space_gain if c.null_space else 0.0)
        self._ncoef = -kh * self.winv * col(coef)
        aa = col([cy.area_a_m2 for cy in manip.cylinders])
        ab = col([cy.area_b_m2 for cy in manip.cylinders])
        self._aa, self._ab = aa, ab
        self._kv = col([manip.valve_gain(i) for i in range(3)])
        self._ps, self._pt = manip.supply_pa, manip.tank_pa
        self._ff_num = aa * aa * aa + ab * ab * ab
        self._ff_fallback = 0.5 * (self._ps - self._pt) * (aa + ab)
        self._ff_floor = per(lambda c: c.dp_min_frac) * self._ps * (aa + ab)
        self.integral = np.zeros((3, n))
        self.lever = np.ones((3, n))

    def step(self, q: np.ndarray, qd: np.ndarray, pa: np.ndarray, pb: np.ndarray,
             xr1, xr2, xdr1, xdr2) -> np.ndarray:
        """One control cycle: measurements (3, n) and the base-frame reference (x_ref (m),
        x_ref_dot (m/s), each (n,) or broadcastable) in, spool fractions (3, n) in [-1, 1] out."""
        mini, maxi = np.minimum, np.maximum  # ufuncs: np.clip costs ~10x more on small arrays
        kp, kd = self.kp, self.kd
        # kinematics (1)-(5), as hil.core.kinematics.kinematics
        q1, q2, q3 = q
        r = self.l2 + q3
        a_ = q1 - q2
        ca_, sa_ = np.cos(a_), np.sin(a_)
        c1 = self.l1 * np.cos(q1)
        s1 = self.l1 * np.sin(q1)
        rs, rc = r * sa_, r * ca_
        x1 = c1 + rc
        x2 = s1 + rs
        j11, j12, j13, j21, j22, j23 = -s1 - rs, rs, ca_, x1, -rc, sa_
        qd1, qd2, qd3 = qd
        xd1 = j11 * qd1 + j12 * qd2 + j13 * qd3
        xd2 = j21 * qd1 + j22 * qd2 + j23 * qd3
        xc1 = xdr1 + kp * (xr1 - x1) + kd * (xdr1 - xd1)
        xc2 = xdr2 + kp * (xr2 - x2) + kd * (xdr2 - xd2)
        # (11)-(16): weighted rates with the null-space term (plain arithmetic: it broadcasts)
        r1, r2, r3 = weighted_rates((j11, j12, j13, j21, j22, j23), self.winv, xc1, xc2,
                                    tuple(self._ncoef * (q - self._centre)))
        # (17)-(18): lever arms, as hil.core.geometry.lever_arm
        psi = q[0:2] + self._psi0
        lev = self.lever
        lev[0:2] = self._rd * np.sin(psi) / np.sqrt(self._rr_dd - self._two_rd * np.cos(psi))
        vr = np.empty((3, self.n))
        vr[0] = lev[0] * r1
        vr[1] = lev[1] * r2
        vr[2] = r3
        # (19)-(23) feed-forward, two-chamber, with its guards (hil.control.actuator.valve_feedforward)
        aa, ab, ps, pt = self._aa, self._ab, self._ps, self._pt
        pos = vr >= 0.0
        den = np.where(pos, aa * (ps - pa) + ab * (pb - pt), aa * (pa - pt) + ab * (ps - pb))
        den = np.where(np.isfinite(den), den, self._ff_fallback)
        den = np.where(den >= self._ff_floor, den, self._ff_floor)
        uff = mini(maxi(vr / self._kv * np.sqrt(self._ff_num / den), -1.0), 1.0)
        uff = self.ff_weight * np.where(np.isnan(uff), 0.0, uff)
        # Fig. 5 PI with conditional integration (hil.control.actuator.pi_step)
        pkp, pki, integ = self.pi_kp, self.pi_ki, self.integral
        err = vr - lev * qd
        u_raw = uff + pkp * err + pki * integ
        frozen = ((u_raw >= 1.0) & (err > 0.0)) | ((u_raw <= -1.0) & (err < 0.0)) | ~np.isfinite(err)
        integ = np.where(frozen, integ, integ + err * self.dt_s)
        self.integral = integ
        u = np.where(np.isfinite(err), uff + pkp * err + pki * integ, uff + pki * integ)
        u = mini(maxi(u, -1.0), 1.0)
        return np.where(np.isnan(u), 0.0, u)

