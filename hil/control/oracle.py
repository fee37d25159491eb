"""Test oracle: the tool-point law's equations in plain numpy matrices.

The same equations as :mod:`hil.core.kinematics`, :mod:`hil.control.redundancy`,
:mod:`hil.control.actuator`, :mod:`hil.control.reference` and :class:`hil.control.law.ToolPointLaw`,
written the textbook way (2x3 Jacobian, ``np.linalg`` inverses, rotation
matrices A and B of (31), the lever arm from vectors rather than the law of
sines) so that the tests can compare two independent codings. Too slow for the
control cycle (about 10x the closed form); never imported by it.

Units: SI throughout; q = (rad, rad, m), spool fractions in [-1, 1].
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.core.params import Controller, Manipulator

__all__ = [
    "OracleLaw",
    "compensation_reference",
    "cylinder_matrix",
    "forward_kinematics",
    "jacobian",
    "joint_limit_cost",
    "joint_limit_gradient",
    "lever_arm",
    "null_space_projector",
    "rotation_a",
    "rotation_b",
    "tool_point_earth",
    "valve_feedforward",
    "weight_matrix",
    "weighted_pinv",
]

Array = NDArray[np.float64]


# --------------------------------------------------------------------------- kinematics


def forward_kinematics(q: ArrayLike, l1_m: float, l2_m: float) -> Array:
    """Tool point x = f(q) (m), shape (2,), eqs. (1)-(3)."""
    q1, q2, q3 = np.asarray(q, dtype=float)
    r = l2_m + q3
    return np.array([l1_m * np.cos(q1) + r * np.cos(q1 - q2),
                     l1_m * np.sin(q1) + r * np.sin(q1 - q2)])


def jacobian(q: ArrayLike, l1_m: float, l2_m: float) -> Array:
    """J = df/dq, eq. (5), shape (2, 3); columns 1-2 in m/rad, column 3 dimensionless."""
    q1, q2, q3 = np.asarray(q, dtype=float)
    r, a = l2_m + q3, q1 - q2
    return np.array([[-l1_m * np.sin(q1) - r * np.sin(a), r * np.sin(a), np.cos(a)],
                     [l1_m * np.cos(q1) + r * np.cos(a), -r * np.cos(a), np.sin(a)]])


# --------------------------------------------------------------------------- redundancy


def weight_matrix(qd_min: ArrayLike, qd_max: ArrayLike) -> Array:
    """W = diag(1 / (v^U - v^L)^2), eqs. (9)-(11), shape (3, 3) (s^2/rad^2, s^2/m^2)."""
    span = np.asarray(qd_max, dtype=float) - np.asarray(qd_min, dtype=float)
    return np.diag(1.0 / span**2)


def weighted_pinv(j: Array, w: Array) -> Array:
    """J_W^+ = W^-1 J^T (J W^-1 J^T)^-1, eq. (12), shape (3, 2)."""
    wi = np.linalg.inv(w)
    return wi @ j.T @ np.linalg.inv(j @ wi @ j.T)


def null_space_projector(j: Array, w: Array) -> Array:
    """(I - J_W^+ J), the n x n projector of (13), shape (3, 3) (docs/paper.md, departure 1)."""
    return np.eye(j.shape[1]) - weighted_pinv(j, w) @ j


def joint_limit_cost(q: ArrayLike, q_min: ArrayLike, q_max: ArrayLike) -> float:
    """h(q) = 1/3 sum ((q_i - a_i) / (a_i - y_i^U))^2, a = (y^U + y^L) / 2, eqs. (15)-(16)."""
    q, lo, hi = (np.asarray(v, dtype=float) for v in (q, q_min, q_max))
    a = 0.5 * (hi + lo)
    return float(np.sum(((q - a) / (a - hi)) ** 2) / 3.0)


def joint_limit_gradient(q: ArrayLike, q_min: ArrayLike, q_max: ArrayLike) -> Array:
    """dh/dq = 2/3 (q - a) / (a - y^U)^2, shape (3,) (1/rad, 1/rad, 1/m)."""
    q, lo, hi = (np.asarray(v, dtype=float) for v in (q, q_min, q_max))
    a = 0.5 * (hi + lo)
    return 2.0 / 3.0 * (q - a) / (a - hi) ** 2


# --------------------------------------------------------------------------- actuators


def lever_arm(q_rad: float, radius_m: float, pivot_m: float, psi0_rad: float) -> float:
    """dl/dq = R cos(gamma) (m/rad), eq. (18), from vectors in the joint's plane.

    Joint at the origin, barrel pivot at (d, 0), rod eye at R (cos psi, sin psi),
    psi = q + psi0. The eye moves along R n (n the unit normal to the lever
    radius) per radian, so dl/dq = R n . c with c the cylinder's unit axis, and
    n . c = cos(gamma).
    """
    psi = q_rad + psi0_rad
    eye = radius_m * np.array([np.cos(psi), np.sin(psi)])
    axis = eye - np.array([pivot_m, 0.0])
    normal = np.array([-np.sin(psi), np.cos(psi)])
    return float(radius_m * normal @ axis / np.linalg.norm(axis))


def cylinder_matrix(q: ArrayLike, manip: Manipulator) -> Array:
    """C(q) = diag(R1 cos g1, R2 cos g2, 1), eqs. (17)-(18), shape (3, 3)."""
    q = np.asarray(q, dtype=float)
    c = [lever_arm(q[i], lv.radius_m, lv.pivot_distance_m, lv.psi0_rad)
         for i, lv in enumerate(manip.levers)]
    return np.diag([c[0], c[1], 1.0])


def valve_feedforward(v_m_s: ArrayLike, pa_pa: ArrayLike, pb_pa: ArrayLike, ps_pa: ArrayLike,
                      pt_pa: ArrayLike, area_a_m2: ArrayLike, area_b_m2: ArrayLike,
                      k_valve: ArrayLike, dp_min_pa: ArrayLike) -> Array:
    """Two-chamber feed-forward D(p) of (19)-(23), element-wise; spool fraction in [-1, 1].

    u = (v / K) sqrt((A_A^3 + A_B^3) / den) with
    den = A_A (p_s - p_A) + A_B (p_B - p_T) for v >= 0, A_A (p_A - p_T) + A_B (p_s - p_B)
    for v < 0; K in m^3/s/sqrt(Pa). Guards as :func:`hil.control.actuator.valve_feedforward`:
    non-finite den -> (p_s - p_T)/2 (A_A + A_B); den floored at dp_min (A_A + A_B);
    u clipped to [-1, 1]; NaN v -> 0.
    """
    v, pa, pb, ps, pt, aa, ab, k, dpm = np.broadcast_arrays(
        *(np.asarray(x, dtype=float) for x in
          (v_m_s, pa_pa, pb_pa, ps_pa, pt_pa, area_a_m2, area_b_m2, k_valve, dp_min_pa)))
    with np.errstate(invalid="ignore", over="ignore"):
        den = np.where(v >= 0.0, aa * (ps - pa) + ab * (pb - pt), aa * (pa - pt) + ab * (ps - pb))
        den = np.where(np.isfinite(den), den, 0.5 * (ps - pt) * (aa + ab))
        floor = dpm * (aa + ab)
        den = np.where(den >= floor, den, floor)
        u = v / k * np.sqrt((aa**3 + ab**3) / den)
        u = np.clip(u, -1.0, 1.0)
    return np.where(np.isnan(u), 0.0, u)


def _pi_step(integral: Array, err: Array, dt_s: float, kp: Array, ki: Array, u_ff: Array
             ) -> tuple[Array, Array]:
    """Fig. 5's PI, vectorised, with clamping anti-windup: I frozen while u saturates outward."""
    u0 = u_ff + kp * err + ki * integral
    frozen = ((u0 >= 1.0) & (err > 0.0)) | ((u0 <= -1.0) & (err < 0.0))
    integral = np.where(frozen, integral, integral + err * dt_s)
    u = np.clip(u_ff + kp * err + ki * integral, -1.0, 1.0)
    return np.where(np.isnan(u), 0.0, u), integral


# --------------------------------------------------------------------------- reference


def rotation_a(phi_rad: float) -> Array:
    """A(phi) of (31): earth -> base frame rotation, shape (2, 2)."""
    c, s = np.cos(phi_rad), np.sin(phi_rad)
    return np.array([[c, s], [-s, c]])


def rotation_b(phi_rad: float) -> Array:
    """B = dA/dphi of (31), shape (2, 2)."""
    c, s = np.cos(phi_rad), np.sin(phi_rad)
    return np.array([[-s, c], [-c, -s]])


def compensation_reference(target_m: ArrayLike, h_m: float, hd_m_s: float, phi_rad: float,
                           phid_rad_s: float, e_m: float) -> tuple[Array, Array]:
    """(x_ref (m), x_ref_dot (m/s)) in the base frame holding the earth point ``target_m``.

    x_A = [-e cos phi, h - e sin phi] (32); x_PA = x_P - x_A;
    x_PA_dot = -x_A_dot = [-e sin(phi) phi_dot, -(h_dot - e cos(phi) phi_dot)] (33, first
    component with the corrected sign, docs/paper.md, departure 3);
    x_ref = A x_PA (29), x_ref_dot = phi_dot B x_PA + A x_PA_dot (30).
    """
    x_a = np.array([-e_m * np.cos(phi_rad), h_m - e_m * np.sin(phi_rad)])
    x_a_dot = np.array([e_m * np.sin(phi_rad) * phid_rad_s, hd_m_s - e_m * np.cos(phi_rad) * phid_rad_s])
    x_pa = np.asarray(target_m, dtype=float) - x_a
    a, b = rotation_a(phi_rad), rotation_b(phi_rad)
    return a @ x_pa, phid_rad_s * b @ x_pa + a @ (-x_a_dot)


def tool_point_earth(x_m: ArrayLike, h_m: float, phi_rad: float, e_m: float) -> Array:
    """Earth-frame position of a base-frame point: x^(0) = x_A + A^T x (m)."""
    x_a = np.array([-e_m * np.cos(phi_rad), h_m - e_m * np.sin(phi_rad)])
    return x_a + rotation_a(phi_rad).T @ np.asarray(x_m, dtype=float)


# --------------------------------------------------------------------------- the law


class OracleLaw:
    """Numpy mirror of :class:`hil.control.law.ToolPointLaw` (same constructor, state and outputs).

    After :meth:`step` the attributes ``x``, ``xd``, ``x_ref``, ``xd_ref``, ``xd_cmd``,
    ``qd_ref``, ``v_ref``, ``u_ff`` hold the cycle's signals as arrays.
    """

    def __init__(self, manip: Manipulator, ctrl: Controller) -> None:
        self.manip = manip
        self.w = weight_matrix(ctrl.qd_min, ctrl.qd_max)
        self.kp, self.kd = ctrl.kp_task_1_s, ctrl.kd_task
        self.kh = ctrl.null_space_gain if ctrl.null_space else 0.0
        self.aa = np.array([c.area_a_m2 for c in manip.cylinders])
        self.ab = np.array([c.area_b_m2 for c in manip.cylinders])
        self.kv = np.array([manip.valve_gain(i) for i in range(3)])
        self.dp_min = ctrl.dp_min_frac * manip.supply_pa
        self.pi_kp, self.pi_ki = np.array(ctrl.pi_kp_1_m_s), np.array(ctrl.pi_ki_1_m)
        self.w_ff = ctrl.ff_weight
        self.dt_s = 1.0 / ctrl.rate_hz
        self.integral = np.zeros(3)
        self.mode = "compensate"
        self.target = np.zeros(2)

    def capture_target(self, q: ArrayLike, mru: ArrayLike, mode: str = "compensate") -> None:
        """Current tool point becomes the target (earth frame for compensate, base for hold)."""
        m = self.manip
        x = forward_kinematics(q, m.link1_m, m.link2_m)
        if mode == "compensate":
            self.target = tool_point_earth(x, mru[0], mru[2], m.base_offset_m)
        elif mode == "hold":
            self.target = x
        else:
            raise ValueError(mode)
        self.mode = mode
        self.integral = np.zeros(3)

    def step(self, q: ArrayLike, qd: ArrayLike, pa: ArrayLike, pb: ArrayLike, mru: ArrayLike) -> Array:
        """One cycle; returns the three spool fractions, shape (3,)."""
        if self.mode == "compensate":
            h, hd, phi, phid = mru
            x_ref, xd_ref = compensation_reference(self.target, h, hd, phi, phid, self.manip.base_offset_m)
        else:
            x_ref, xd_ref = np.asarray(self.target, dtype=float), np.zeros(2)
        return self.step_reference(q, qd, pa, pb, x_ref, xd_ref)

    def step_reference(self, q: ArrayLike, qd: ArrayLike, pa: ArrayLike, pb: ArrayLike,
                       x_ref: Array, xd_ref: Array) -> Array:
        """One cycle towards a base-frame reference (m, m/s) (Fig. 5 and 6)."""
        m = self.manip
        q, qd = np.asarray(q, dtype=float), np.asarray(qd, dtype=float)
        j = jacobian(q, m.link1_m, m.link2_m)
        x = forward_kinematics(q, m.link1_m, m.link2_m)
        xd = j @ qd
        xd_cmd = xd_ref + self.kp * (x_ref - x) + self.kd * (xd_ref - xd)
        qd0 = -self.kh * np.linalg.solve(self.w, joint_limit_gradient(q, m.q_min, m.q_max))
        qd_ref = weighted_pinv(j, self.w) @ xd_cmd + null_space_projector(j, self.w) @ qd0
        c = cylinder_matrix(q, m)
        v_ref, v = c @ qd_ref, c @ qd
        u_ff = self.w_ff * valve_feedforward(v_ref, pa, pb, m.supply_pa, m.tank_pa,
                                             self.aa, self.ab, self.kv, self.dp_min)
        u, self.integral = _pi_step(self.integral, v_ref - v, self.dt_s, self.pi_kp, self.pi_ki, u_ff)
        self.x, self.xd, self.x_ref, self.xd_ref, self.xd_cmd = x, xd, x_ref, xd_ref, xd_cmd
        self.qd_ref, self.v_ref, self.u_ff = qd_ref, v_ref, u_ff
        return u
