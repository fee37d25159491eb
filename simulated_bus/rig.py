"""Time-domain model of the hydraulic rig: three links on a moving base, three valve-
controlled differential cylinders, and their fixed-step integrator.

State x (18 floats, SI):
    x[0:3]   q        joint positions (rad, rad, m)
    x[3:6]   q_dot    joint velocities (rad/s, rad/s, m/s)
    x[6:12]  p        chamber pressures pA1, pB1, pA2, pB2, pA3, pB3 (Pa, gauge)
    x[12:15] xs       spool positions (fraction of stroke; the metering opening is
                      the position limited to [-1, 1])
    x[15:18] vs       spool velocities (1/s)
Input: spool commands u (fraction, clipped to [-1, 1]) and the base motion
    base = (phi, phi_dot, phi_ddot, a_Ax, a_Ay): platform pitch (rad, rad/s,
    rad/s^2) and the earth-frame acceleration of joint 1 (m/s^2).

Mechanics (Lagrange on the moving base, in the base frame):
    M(q) q_ddot = tau_cyl(q, q_dot, p) - b(q, q_dot) - Q_field(q, q_dot, base)
where the field term carries gravity, the base's translation acceleration, and
the Euler, centrifugal and Coriolis terms of the pitching frame. Each body's
generalized force is -m J^T a with a the acceleration its COM would have at
q_ddot = 0 (earth frame, expressed in the base frame). Every body on link 2 sits
on its axis at distance s from joint 2, so their sums reduce to the moments
sum m, sum m s, sum m s^2 (and the same over the telescoping bodies): the code
works with those, no loop over bodies. Bodies: link 1
(mass, COM, inertia), link 2, the telescope sliding in link 2, a point payload at
the tool point. tau_cyl_i = (dl_i/dq_i) F_i with F = pA A_A - pB A_B - b v -
F_c tanh(v / v_eps) + end-stop force (cylinder coordinates; see hil.control.actuator for
the lever geometry shared with the law).

Hydraulics: dpA/dt = beta / V_A (Q_A - A_A v), dpB/dt = beta / V_B (Q_B + A_B v),
V_A = V_0A + A_A x, V_B = V_0B + A_B (S - x), valve flows per metering edge
(simulated_bus.hydraulics). Spool: xs'' = w^2 (u - xs) - 2 zeta w xs'.

Integrator (:meth:`RigModel.step`), fixed step dt, default 0.5 ms:
  1. spool: exact zero-order-hold discretisation of its linear 2nd-order model
     (no step limit from its 80 Hz pole);
  2. velocities: semi-implicit Euler, (M + dt D) dq_dot = dt rhs(q_n, q_dot_n, p_n),
     with D the diagonal slopes of friction (tanh Coulomb is stiff near v = 0) and
     end-stop damping, taken implicitly so they cannot destabilise the step;
  3. positions: q_{n+1} = q_n + dt q_dot_{n+1} (symplectic with 2.);
  4. pressures: linearly implicit Euler in the orifice and leakage conductance
     dQ/dp (unbounded at small dp and small volumes); the compression term is the
     piston displacement of the step over the mid-step chamber volume, so a
     closed chamber conserves its oil; floored at the cavitation pressure.
Why: the oil columns make stiff, lightly damped modes (15-130 Hz here) and the
orifice conductance is stiffer still near dp = 0. Explicit RK4 would need
dt <~ 0.1 ms; a full implicit method costs a Newton solve per step. This scheme is
symplectic for the oil-spring/mass oscillation (stable for w dt < 2; w dt is
about 1.0-1.3 at 0.5 ms for the stiffest case, the telescope against its end
stop, which is why the step is 0.5 ms and not the 2 ms control period) and
unconditionally stable for the dissipative terms, at ~1 evaluation of the model
per step. `bench/rig_speed.py` compares it with scipy's solve_ivp at matching
accuracy; `rhs` is the same model as a plain f(t, x, u, params) ODE for that.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from math import cos, sin, tanh

import numpy as np
from scipy.linalg import expm

from hil.core.geometry import cylinder_geometry, cylinder_length, lever_arm
from hil.core.params import Manipulator
from simulated_bus.hydraulics import valve_flows

__all__ = ["GRAVITY_M_S2", "STATE_SIZE", "BaseMotion", "RigModel", "SpoolCoefficients", "body_constants",
           "spool_discretisation"]

STATE_SIZE = 18
GRAVITY_M_S2 = 9.81

BaseMotion = tuple[float, float, float, float, float]
"""(phi rad, phi_dot rad/s, phi_ddot rad/s^2, a_Ax m/s^2, a_Ay m/s^2)."""

REST: BaseMotion = (0.0, 0.0, 0.0, 0.0, 0.0)


SpoolCoefficients = tuple[float, float, float, float, float, float]
"""(e00, e01, e02, e10, e11, e12): one step of a spool, x' = e00 x + e01 v + e02 u, v' = e10 x + e11 v + e12 u."""


def spool_discretisation(manip: Manipulator, dt_s: float) -> tuple[SpoolCoefficients, ...]:
    """Each valve's spool step over dt_s (s): the exact zero-order-hold discretisation of
    x'' = w^2 (u - x) - 2 zeta w x' (w = 2 pi valve_bandwidth_hz, zeta = valve_damping_ratio),
    the command u held over the step. The one discretisation of the scalar and batched rigs."""
    out = []
    for i in range(3):
        w = 2.0 * math.pi * manip.valve_bandwidth_hz[i]
        z = manip.valve_damping_ratio[i]
        a = np.array([[0.0, 1.0, 0.0], [-w * w, -2.0 * z * w, w * w], [0.0, 0.0, 0.0]])
        e = expm(a * dt_s)
        out.append((float(e[0, 0]), float(e[0, 1]), float(e[0, 2]), float(e[1, 0]), float(e[1, 1]), float(e[1, 2])))
    return tuple(out)


def body_constants(manip: Manipulator) -> tuple[float, ...]:
    """The bodies' constants of the mechanics, in the order the models unpack them:
    (L1 m, L2 m, m1 kg, lc1 m, I1 kg m^2, m2 kg, lc2 m, I2 kg m^2, m3 kg, lc3 m, I3 kg m^2, m_payload kg):
    link 1, link 2 and the telescope (mass, COM from their joint along the link, inertia about
    the COM; the telescope's COM at lc3 + q3 from joint 2) and the point payload at the tool."""
    m = manip
    return (m.link1_m, m.link2_m, m.link1_kg, m.link1_com_m, m.link1_inertia_kg_m2,
            m.link2_kg, m.link2_com_m, m.link2_inertia_kg_m2,
            m.telescope_kg, m.link2_m - m.telescope_com_from_tip_m, m.telescope_inertia_kg_m2, m.payload_kg)


@dataclass(frozen=True, slots=True)
class _Derived:
    l_min: tuple[float, float]       # cylinder length at q_min (m), joints 1-2
    stroke: tuple[float, float, float]


class RigModel:
    """The rig's physics for given :class:`hil.core.params.Manipulator` parameters.

    ``spool_coefficients``: the spools' step over ``dt_s``, :func:`spool_discretisation`.
    """

    def __init__(self, manip: Manipulator, dt_s: float = 5e-4) -> None:
        self.params = manip
        self.dt_s = dt_s
        lv = manip.levers
        self._lev = tuple((l.radius_m, l.pivot_distance_m, l.psi0_rad) for l in lv)
        l_min = tuple(cylinder_length(manip.q_min[i], *self._lev[i]) for i in range(2))
        l_max = tuple(cylinder_length(manip.q_max[i], *self._lev[i]) for i in range(2))
        self.derived = _Derived(
            l_min=l_min,  # type: ignore[arg-type]
            stroke=(l_max[0] - l_min[0], l_max[1] - l_min[1], manip.q_max[2] - manip.q_min[2]),
        )
        for i in range(2):
            if not self.derived.stroke[i] > 0.0:
                raise ValueError(f"lever.joint{i + 1}: the cylinder must extend as q{i + 1} rises")
        self.spool_coefficients = spool_discretisation(manip, dt_s)
        self._spool_w = tuple(2.0 * math.pi * f for f in manip.valve_bandwidth_hz)
        self._hyd = tuple(
            (c.area_a_m2, c.area_b_m2, manip.valve_gain(i), manip.valve_null_leakage_m3_s_pa[i],
             c.dead_volume_a_m3, c.dead_volume_b_m3, self.derived.stroke[i])
            for i, c in enumerate(manip.cylinders))
        self._fr = tuple(
            (manip.viscous_n_s_m[i], manip.coulomb_n[i], manip.stop_stiffness_n_m[i], manip.stop_damping_n_s_m[i],
             manip.q_min[i], manip.q_max[i]) for i in range(3))
        self._k = body_constants(manip)

    # ------------------------------------------------------------------ helpers

    def cylinder_positions(self, q: tuple[float, float, float] | list[float]) -> tuple[float, float, float]:
        """Piston positions from fully retracted (m)."""
        d = self.derived
        return (cylinder_length(q[0], *self._lev[0]) - d.l_min[0],
                cylinder_length(q[1], *self._lev[1]) - d.l_min[1],
                q[2] - self.params.q_min[2])

    def generalized_gravity(self, q: tuple[float, float, float], base: BaseMotion = REST
                            ) -> tuple[float, float, float]:
        """Joint torques/force (N m, N m, N) the actuators must supply to hold q at rest."""
        f = self._core(list(q) + [0.0, 0.0, 0.0], base, need_mass=False)[0]
        return (-f[0], -f[1], -f[2])

    def equilibrium_state(self, q0: tuple[float, float, float], pb_frac: float = 0.35,
                          base: BaseMotion = REST) -> list[float]:
        """State at rest at q0 with the pressures that hold the load; spools at null.

        The B-chamber pressure is set to ``pb_frac`` of the supply pressure, A
        follows from the force balance F = pA A_A - pB A_B.
        """
        m = self.params
        tau = self.generalized_gravity(q0, base)
        x = [q0[0], q0[1], q0[2], 0.0, 0.0, 0.0] + [0.0] * 12
        for i in range(3):
            c = lever_arm(q0[i], *self._lev[i]) if i < 2 else 1.0
            force = tau[i] / c
            cyl = m.cylinders[i]
            pb = pb_frac * m.supply_pa
            pa = (force + pb * cyl.area_b_m2) / cyl.area_a_m2
            if not m.tank_pa < pa < m.supply_pa:
                raise ValueError(f"joint {i + 1}: holding pressure {pa:.3g} Pa outside tank..supply")
            x[6 + 2 * i], x[7 + 2 * i] = pa, pb
        return x

    # ------------------------------------------------------------------ the model

    def _core(self, x: list[float], base: BaseMotion, need_mass: bool = True):
        """Generalized forces and mass matrix at state x (mechanical part only).

        Returns (f, M, lever, v_cyl, d_slope, x_cyl) with f = tau_cyl - b - Q_field
        (N m, N m, N); M as (M11, M12, M13, M22, M33) (M23 = 0); the lever arms
        dl/dq; cylinder velocities (m/s); the joint-space damping slopes of
        friction and end stops; and the piston positions from retracted (m).
        """
        (l1, l2, m1, lc1, i1, m2, lc2, i2, m3, lc3, i3, mp) = self._k
        mp_ = self.params
        q1, q2, q3, w1, w2r, w3 = x[0], x[1], x[2], x[3], x[4], x[5]
        phi, phid, phidd, aax, aay = base
        # gravity and base translation as an acceleration field, in the base frame
        cp, sp = cos(phi), sin(phi)
        gay = aay + GRAVITY_M_S2
        gx = cp * aax + sp * gay
        gy = -sp * aax + cp * gay
        c1, s1 = cos(q1), sin(q1)
        c12, s12 = cos(q1 - q2), sin(q1 - q2)
        cq2, sq2 = cos(q2), sin(q2)
        iz = i2 + i3
        # Mass moments of the bodies on link 2 about joint 2 (s = distance along link 2,
        # delta = ds/dq3): link 2 (s = lc2, delta 0), telescope (lc3 + q3, 1), payload (L2 + q3, 1).
        s3, s4 = lc3 + q3, l2 + q3
        k0 = m2 + m3 + mp                                  # sum m
        k1 = m2 * lc2 + m3 * s3 + mp * s4                  # sum m s
        k2 = m2 * lc2 * lc2 + m3 * s3 * s3 + mp * s4 * s4  # sum m s^2
        d0 = m3 + mp                                       # sum m delta
        d1 = m3 * s3 + mp * s4                             # sum m delta s
        # Absolute (earth) angular rates of links 1 and 2, and the field at joint 2 projected
        # on link 2's axis u, its normal n and link 1's normal n1 (see the module docstring).
        wa1 = w1 + phid
        wa2 = w1 - w2r + phid
        gn1 = -s1 * gx + c1 * gy
        n10 = gn1 + phidd * l1
        n0 = -l1 * wa1 * wa1 * sq2 + phidd * l1 * cq2 - s12 * gx + c12 * gy
        u0 = -l1 * wa1 * wa1 * cq2 - phidd * l1 * sq2 + c12 * gx + s12 * gy
        cor = 2.0 * w3 * wa2
        t2 = k1 * n0 + k2 * phidd + d1 * cor
        f1 = (-m1 * lc1 * (gn1 + phidd * lc1) - (i1 + iz) * phidd
              - l1 * (k0 * n10 + k1 * (wa2 * wa2 * sq2 + phidd * cq2) + d0 * cor * cq2) - t2)
        f2 = t2 + iz * phidd
        f3 = -d0 * u0 + d1 * wa2 * wa2
        if need_mass:
            m11 = i1 + m1 * lc1 * lc1 + iz + k0 * l1 * l1 + k2 + 2.0 * l1 * cq2 * k1
            m12 = -iz - k2 - l1 * cq2 * k1
            m13 = -l1 * sq2 * d0
            m22 = iz + k2
            m33 = d0
        else:
            m11 = m12 = m13 = m22 = m33 = 0.0
        # --- cylinders: friction and end stops in cylinder coordinates
        lev = self._lev
        la, ca = cylinder_geometry(q1, *lev[0])
        lb, cb = cylinder_geometry(q2, *lev[1])
        lmin = self.derived.l_min
        xc = (la - lmin[0], lb - lmin[1], q3 - mp_.q_min[2])
        levers = (ca, cb, 1.0)
        vel = (ca * w1, cb * w2r, w3)
        veps = mp_.tanh_velocity_m_s
        fc = [0.0, 0.0, 0.0]
        dsl = [0.0, 0.0, 0.0]
        qs = (q1, q2, q3)
        for i in range(3):
            visc, coul, kst, cst, qlo, qhi = self._fr[i]
            c, v = levers[i], vel[i]
            th = tanh(v / veps)
            force = -visc * v - coul * th
            slope = visc + coul / veps * (1.0 - th * th)
            pen = qlo - qs[i]
            if pen > 0.0:
                force += kst * c * pen - cst * v
                slope += cst
            else:
                pen = qs[i] - qhi
                if pen > 0.0:
                    force -= kst * c * pen + cst * v
                    slope += cst
            fc[i] = force
            dsl[i] = c * c * slope
        f = [f1 + ca * fc[0], f2 + cb * fc[1], f3 + fc[2]]
        return f, (m11, m12, m13, m22, m33), levers, vel, dsl, xc

    def _pressure_terms(self, x: list[float], xc, vel, opening: tuple[float, float, float]):
        """Cylinder pressure forces (N), chamber flows (m^3/s), slopes and volumes (m^3)."""
        mp_ = self.params
        ps, pt, dptr = mp_.supply_pa, mp_.tank_pa, mp_.laminar_dp_pa
        out = []
        for i in range(3):
            aa, ab, kv, gl, v0a, v0b, stroke = self._hyd[i]
            pa, pb = x[6 + 2 * i], x[7 + 2 * i]
            qa, qb, sa, sb = valve_flows(opening[i], pa, pb, ps, pt, kv, gl, dptr)
            xi = xc[i]
            xi = 0.0 if xi < 0.0 else (min(xi, stroke))
            out.append((pa * aa - pb * ab, qa - aa * vel[i], qb + ab * vel[i], sa, sb,
                        v0a + aa * xi, v0b + ab * (stroke - xi)))
        return out

    @staticmethod
    def _solve(mm, d, dt, b):
        """Solve (M + dt diag(d)) y = b for symmetric M with M23 = 0."""
        m11, m12, m13, m22, m33 = mm
        a11 = m11 + dt * d[0]
        a22 = m22 + dt * d[1]
        a33 = m33 + dt * d[2]
        y1 = (b[0] - m12 * b[1] / a22 - m13 * b[2] / a33) / (a11 - m12 * m12 / a22 - m13 * m13 / a33)
        return y1, (b[1] - m12 * y1) / a22, (b[2] - m13 * y1) / a33

    def rhs(self, t: float, x, u: tuple[float, float, float], base: BaseMotion = REST) -> list[float]:
        """dx/dt = f(t, x, u, base): the same model as a plain ODE (for solve_ivp and tests)."""
        x = list(x)
        f, mm, levers, vel, _, xc = self._core(x, base)
        opening = tuple(min(1.0, max(-1.0, x[12 + i])) for i in range(3))
        pt = self._pressure_terms(x, xc, vel, opening)  # type: ignore[arg-type]
        beta = self.params.bulk_modulus_pa
        tau = [f[i] + levers[i] * pt[i][0] for i in range(3)]
        qdd = self._solve(mm, (0.0, 0.0, 0.0), 0.0, tau)
        dx = [x[3], x[4], x[5], qdd[0], qdd[1], qdd[2]]
        for i in range(3):
            _, qa, qb, _, _, va, vb = pt[i]
            dx += [beta / va * qa, beta / vb * qb]
        dx += x[15:18]
        for i in range(3):
            w = self._spool_w[i]
            uc = u[i]
            uc = 1.0 if uc > 1.0 else (-1.0 if uc < -1.0 else (uc if uc == uc else 0.0))
            dx.append(w * w * (uc - x[12 + i]) - 2.0 * self.params.valve_damping_ratio[i] * w * x[15 + i])
        return dx

    def step(self, x: list[float], u: tuple[float, float, float], base: BaseMotion = REST) -> None:
        """Advance the state list ``x`` in place by one fixed step dt (see the module docstring)."""
        dt = self.dt_s
        # 1. spools, exact ZOH
        for i in range(3):
            ui = u[i]
            ui = 1.0 if ui > 1.0 else (-1.0 if ui < -1.0 else (ui if ui == ui else 0.0))
            e00, e01, e02, e10, e11, e12 = self.spool_coefficients[i]
            xs, vs = x[12 + i], x[15 + i]
            x[12 + i] = e00 * xs + e01 * vs + e02 * ui
            x[15 + i] = e10 * xs + e11 * vs + e12 * ui
        # 2. velocities, semi-implicit in friction and stop damping
        f, mm, levers, _, dsl, xc = self._core(x, base)
        opening = (min(1.0, max(-1.0, x[12])), min(1.0, max(-1.0, x[13])), min(1.0, max(-1.0, x[14])))
        mp_ = self.params
        h0, h1, h2 = self._hyd
        tau0 = f[0] + levers[0] * (x[6] * h0[0] - x[7] * h0[1])
        tau1 = f[1] + levers[1] * (x[8] * h1[0] - x[9] * h1[1])
        tau2 = f[2] + (x[10] * h2[0] - x[11] * h2[1])
        d1, d2, d3 = self._solve(mm, dsl, dt, (dt * tau0, dt * tau1, dt * tau2))
        x[3] += d1
        x[4] += d2
        x[5] += d3
        # 3. positions
        x[0] += dt * x[3]
        x[1] += dt * x[4]
        x[2] += dt * x[5]
        # 4. pressures, linearly implicit in dQ/dp; the piston displacement of this step
        #    over the mid-step volumes, so a closed chamber keeps its oil (V exp(p / beta))
        lev, lmin = self._lev, self.derived.l_min
        xn = (cylinder_geometry(x[0], *lev[0])[0] - lmin[0], cylinder_geometry(x[1], *lev[1])[0] - lmin[1],
              x[2] - mp_.q_min[2])
        inv_dt = 1.0 / dt
        vel = ((xn[0] - xc[0]) * inv_dt, (xn[1] - xc[1]) * inv_dt, (xn[2] - xc[2]) * inv_dt)
        xmid = (0.5 * (xn[0] + xc[0]), 0.5 * (xn[1] + xc[1]), 0.5 * (xn[2] + xc[2]))
        terms = self._pressure_terms(x, xmid, vel, opening)
        kb = dt * mp_.bulk_modulus_pa
        pcav = mp_.cavitation_pa
        for i in range(3):
            _, qa, qb, sa, sb, va, vb = terms[i]
            ca = kb / va
            cb = kb / vb
            pa = x[6 + 2 * i] + ca * qa / (1.0 - ca * sa)
            pb = x[7 + 2 * i] + cb * qb / (1.0 - cb * sb)
            x[6 + 2 * i] = max(pcav, pa)
            x[7 + 2 * i] = max(pcav, pb)

    # ------------------------------------------------------------------ diagnostics

    def energy(self, x: list[float]) -> float:
        """Mechanical + compressed-oil energy (J), base at rest: 1/2 qd^T M qd + potential + oil.

        Oil: for dp = -beta dV / V the energy stored in a chamber of volume V at
        gauge pressure p is V beta (exp(p / beta) - 1 - p / beta) (~ V p^2 / (2 beta)).

        Potential from gravity with the base level and still. Without supply
        inflow (closed valves, no leakage) and without base motion, it cannot grow.
        """
        _, mm, levers, vel, _, xc = self._core(list(x), REST)
        m11, m12, m13, m22, m33 = mm
        w1, w2, w3 = x[3], x[4], x[5]
        kin = 0.5 * (m11 * w1 * w1 + m22 * w2 * w2 + m33 * w3 * w3) + m12 * w1 * w2 + m13 * w1 * w3
        (l1, l2, m1, lc1, _, m2, lc2, _, m3, lc3, _, mp) = self._k
        q1, q2, q3 = x[0], x[1], x[2]
        s1, s12 = sin(q1), sin(q1 - q2)
        pot = GRAVITY_M_S2 * (m1 * lc1 * s1 + m2 * (l1 * s1 + lc2 * s12)
                              + m3 * (l1 * s1 + (lc3 + q3) * s12) + mp * (l1 * s1 + (l2 + q3) * s12))
        terms = self._pressure_terms(list(x), xc, vel, (0.0, 0.0, 0.0))
        beta = self.params.bulk_modulus_pa
        oil = sum(v * beta * math.expm1(p / beta) - v * p
                  for i, t in enumerate(terms) for v, p in ((t[5], x[6 + 2 * i]), (t[6], x[7 + 2 * i])))
        # stop springs store energy too
        mp_ = self.params
        stop = 0.0
        for i in range(3):
            c = levers[i]
            pen = max(mp_.q_min[i] - x[i], x[i] - mp_.q_max[i], 0.0)
            stop += 0.5 * mp_.stop_stiffness_n_m[i] * (c * pen) ** 2
        return kin + pot + oil + stop
