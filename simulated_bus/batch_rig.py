"""The rig model over a batch of runs at once: :class:`simulated_bus.rig.RigModel` in numpy.

:class:`BatchRig` is the same model and the same integrator as ``RigModel.step`` (see
``simulated_bus/rig.py``: spool by exact zero-order hold, velocities semi-implicit in
friction and end-stop damping, positions symplectic, pressures linearly implicit) on
arrays of shape ``(3, *batch)``, one column per run. It is for the offline tools that run
many trajectories (``hil tune``, ``hil calibrate``); ``RigModel`` stays the reference and
the fast path for one run (a batch of one costs ~11x a scalar step).

The spool is an option: :meth:`BatchRig.spool_step` integrates it (the closed loop of
``hil tune``), or the openings are computed once beforehand with :func:`spool_openings`
(``hil calibrate``: the spool does not depend on the fitted parameters). The spool
discretisation is :func:`simulated_bus.rig.spool_discretisation`, the bodies
:func:`simulated_bus.rig.body_constants`, gravity :data:`simulated_bus.rig.GRAVITY_M_S2`, the
base acceleration :func:`simulated_bus.platform.base_acceleration`, the sensors' steps
:func:`simulated_bus.sensors.sensor_steps`: each written once, shared with the scalar model.
``tests/test_batch_rig.py`` holds every step to ``RigModel.step``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from hil.core.geometry import cylinder_length
from hil.core.params import Manipulator
from simulated_bus.rig import GRAVITY_M_S2, body_constants, spool_discretisation
from simulated_bus.sensors import INT16_FULL_SCALE, sensor_steps

__all__ = ["BatchRig", "BatchSensors", "orifice", "spool_openings"]


class BatchRig:
    """:meth:`simulated_bus.rig.RigModel.step` over a batch of trajectories at once.

    State arrays ``q`` (rad, rad, m), ``w`` (joint velocities), ``pa``, ``pb`` (Pa) and,
    with the spool integrated, ``xs``, ``vs`` (spool position and velocity) have shape
    ``(3, *batch)`` with ``len(batch) == batch_ndim``. The parameters a fit varies may
    differ per trajectory (``kv`` valve gains, ``visc``, ``coul`` broadcast to
    ``(3, *batch)``, ``beta`` bulk modulus and ``payload`` to ``batch``); left out, they
    are the manipulator's.
    """

    def __init__(self, manip: Manipulator, dt_s: float, batch_ndim: int = 1) -> None:
        m = manip
        self.m = m
        self.dt = dt_s
        self.lev = [(lv.radius_m, lv.pivot_distance_m, lv.psi0_rad) for lv in m.levers]
        self.lmin = [cylinder_length(m.q_min[i], *self.lev[i]) for i in range(2)]
        lmax = [cylinder_length(m.q_max[i], *self.lev[i]) for i in range(2)]
        stroke = [lmax[0] - self.lmin[0], lmax[1] - self.lmin[1], m.q_max[2] - m.q_min[2]]
        shape = (3,) + (1,) * batch_ndim

        def col(v) -> np.ndarray:
            return np.asarray(v, dtype=float).reshape(shape)

        c = m.cylinders
        self.aa = col([x.area_a_m2 for x in c])
        self.ab = col([x.area_b_m2 for x in c])
        self.v0a = col([x.dead_volume_a_m3 for x in c])
        self.v0b = col([x.dead_volume_b_m3 for x in c])
        self.gl = col(m.valve_null_leakage_m3_s_pa)
        self.kst = col(m.stop_stiffness_n_m)
        self.cst = col(m.stop_damping_n_s_m)
        self.qlo = col(m.q_min)
        self.qhi = col(m.q_max)
        self.stroke = col(stroke)
        self.leak0 = self.gl * (m.supply_pa + m.tank_pa)
        self.kv = col([m.valve_gain(i) for i in range(3)])
        self.visc = col(m.viscous_n_s_m)
        self.coul = col(m.coulomb_n)
        # per lever: R^2 + d^2, 2 R d, cos(psi0), sin(psi0)
        self._trig = [(r * r + d * d, 2.0 * r * d, math.cos(p0), math.sin(p0)) for r, d, p0 in self.lev]
        self._inv_veps = 1.0 / m.tanh_velocity_m_s
        self._coul_veps = self.coul * self._inv_veps
        # joints 1-2 as (2, *batch) columns: R^2 + d^2, 2 R d, psi0, l_min
        col2 = lambda v: np.asarray(v, dtype=float).reshape((2,) + (1,) * batch_ndim)  # noqa: E731
        self._rr_dd = col2([r * r + d * d for r, d, _ in self.lev[:2]])
        self._two_rd = col2([2.0 * r * d for r, d, _ in self.lev[:2]])
        self._psi0 = col2([p0 for _, _, p0 in self.lev[:2]])
        self._lmin2 = col2(self.lmin)
        # the bodies (as RigModel), with the payload-free sums
        l1, l2, m1, lc1, i1, m2, lc2, i2, m3, lc3, i3, _ = body_constants(m)
        iz = i2 + i3
        self._mass = (l1, l2, m1, lc1, i1, m2, lc2, m3, lc3, iz, m2 * lc2, m2 * lc2 * lc2, i1 + iz,
                      i1 + m1 * lc1 * lc1 + iz)
        self.spool_coefficients = spool_discretisation(m, dt_s)
        e = np.array(self.spool_coefficients)  # (3, 6)
        self._spool = tuple(col(e[:, i]) for i in range(6))

    def spool_step(self, xs: np.ndarray, vs: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Advance the spools (3, *batch) in place by one step with the commands ``u`` held
        (already limited to [-1, 1], not NaN); returns the openings, limited to [-1, 1]."""
        e00, e01, e02, e10, e11, e12 = self._spool
        x_new = e00 * xs + e01 * vs + e02 * u
        vs[...] = e10 * xs + e11 * vs + e12 * u
        xs[...] = x_new
        return np.minimum(np.maximum(xs, -1.0), 1.0)

    @staticmethod
    def acceleration_field(base: Sequence[np.ndarray]) -> tuple[np.ndarray, ...]:
        """(g_x, g_y, phi_dot, phi_ddot): gravity plus the base's translation acceleration in
        the base frame (m/s^2), and the pitch rate and acceleration, from ``base`` = (phi,
        phi_dot, phi_ddot, a_Ax, a_Ay) (as ``RigModel``). Held base motion: compute it once
        and pass it to :meth:`step` as ``field``."""
        phi, phid, phidd, aax, aay = base
        cp, sp = np.cos(phi), np.sin(phi)
        gay = aay + GRAVITY_M_S2
        return cp * aax + sp * gay, cp * gay - sp * aax, phid, phidd

    def step(self, q: np.ndarray, w: np.ndarray, pa: np.ndarray, pb: np.ndarray, opening: np.ndarray,
             base: Sequence[np.ndarray] | None, kv=None, beta=None, visc=None, coul=None, payload=None,
             field: Sequence[np.ndarray] | None = None) -> None:
        """Advance the state arrays in place by one step after the spool update: ``opening``
        (3, *batch) the spool openings in [-1, 1], ``base`` = (phi, phi_dot, phi_ddot, a_Ax,
        a_Ay) (rad, rad/s, rad/s^2, m/s^2, m/s^2), each broadcastable to the batch, or instead
        its :meth:`acceleration_field` as ``field``."""
        m = self.m
        dt = self.dt
        gx, gy, phid, phidd = self.acceleration_field(base) if field is None else field
        kv = self.kv if kv is None else kv
        beta = m.bulk_modulus_pa if beta is None else beta
        if visc is None:
            visc = self.visc
        if coul is None:
            coul, coul_veps = self.coul, self._coul_veps
        else:
            coul_veps = coul * (1.0 / m.tanh_velocity_m_s)
        mp = m.payload_kg if payload is None else payload
        (l1, l2, m1, lc1, i1, m2, lc2, m3, lc3, iz, m2lc2, m2lc2lc2, i1_iz, m11_0) = self._mass
        q1, q2, q3 = q[0], q[1], q[2]
        w1, w2r, w3 = w[0], w[1], w[2]
        c1, s1 = np.cos(q1), np.sin(q1)
        cq2, sq2 = np.cos(q2), np.sin(q2)
        c12 = c1 * cq2 + s1 * sq2          # cos(q1 - q2)
        s12 = s1 * cq2 - c1 * sq2          # sin(q1 - q2)
        s3 = lc3 + q3
        s4 = l2 + q3
        k0 = m2 + m3 + mp
        k1 = m2lc2 + m3 * s3 + mp * s4
        k2 = m2lc2lc2 + m3 * s3 * s3 + mp * s4 * s4
        d0 = m3 + mp
        d1 = m3 * s3 + mp * s4
        wa1 = w1 + phid
        wa2 = w1 - w2r + phid
        wa1s = wa1 * wa1
        wa2s = wa2 * wa2
        gn1 = c1 * gy - s1 * gx
        n0 = phidd * l1 * cq2 - l1 * wa1s * sq2 - s12 * gx + c12 * gy
        u0 = -l1 * wa1s * cq2 - phidd * l1 * sq2 + c12 * gx + s12 * gy
        cor = 2.0 * w3 * wa2
        t2 = k1 * n0 + k2 * phidd + d1 * cor
        f1 = (-m1 * lc1 * (gn1 + phidd * lc1) - i1_iz * phidd
              - l1 * (k0 * (gn1 + phidd * l1) + k1 * (wa2s * sq2 + phidd * cq2) + d0 * cor * cq2) - t2)
        f2 = t2 + iz * phidd
        f3 = d1 * wa2s - d0 * u0
        l1cq2k1 = l1 * cq2 * k1
        m11 = m11_0 + k0 * (l1 * l1) + k2 + 2.0 * l1cq2k1
        m12 = -iz - k2 - l1cq2k1
        m13 = -l1 * sq2 * d0
        m22 = iz + k2
        m33 = d0
        # cylinders: geometry, friction, end stops (cylinder coordinates)
        ka, kb_ = self._trig
        # cos and sin of psi = q + psi0 by angle addition
        la = np.sqrt(ka[0] - ka[1] * (c1 * ka[2] - s1 * ka[3]))
        lb = np.sqrt(kb_[0] - kb_[1] * (cq2 * kb_[2] - sq2 * kb_[3]))
        lever = np.empty_like(q)
        lever[0] = 0.5 * ka[1] * (s1 * ka[2] + c1 * ka[3]) / la
        lever[1] = 0.5 * kb_[1] * (sq2 * kb_[2] + cq2 * kb_[3]) / lb
        lever[2] = 1.0
        xc = np.empty_like(q)
        xc[0] = la - self.lmin[0]
        xc[1] = lb - self.lmin[1]
        xc[2] = q3 - m.q_min[2]
        vel = lever * w
        th = np.tanh(vel * self._inv_veps)
        force = -visc * vel - coul * th
        slope = visc + coul_veps * (1.0 - th * th)
        pen_lo = self.qlo - q
        pen_hi = q - self.qhi
        lo = pen_lo > 0.0
        hi = pen_hi > 0.0
        if lo.any() or hi.any():
            force = (force + np.where(lo, self.kst * lever * pen_lo - self.cst * vel, 0.0)
                     - np.where(hi, self.kst * lever * pen_hi + self.cst * vel, 0.0))
            slope = slope + np.where(lo | hi, self.cst, 0.0)
        dsl = lever * lever * slope
        tau = lever * (force + pa * self.aa - pb * self.ab)
        b0 = dt * (f1 + tau[0])
        b1 = dt * (f2 + tau[1])
        b2 = dt * (f3 + tau[2])
        a22 = m22 + dt * dsl[1]
        a33 = m33 + dt * dsl[2]
        a11 = m11 + dt * dsl[0]
        y1 = (b0 - m12 * b1 / a22 - m13 * b2 / a33) / (a11 - m12 * m12 / a22 - m13 * m13 / a33)
        w[0] += y1
        w[1] += (b1 - m12 * y1) / a22
        w[2] += (b2 - m13 * y1) / a33
        q += dt * w
        # pressures, linearly implicit; piston displacement over mid-step volumes
        xn = np.empty_like(q)
        xn[0:2] = np.sqrt(self._rr_dd - self._two_rd * np.cos(q[0:2] + self._psi0)) - self._lmin2
        xn[2] = q[2] - m.q_min[2]
        v = (xn - xc) * (1.0 / dt)
        xi = np.minimum(np.maximum(0.5 * (xn + xc), 0.0), self.stroke)
        ps, pt, dptr = m.supply_pa, m.tank_pa, m.laminar_dp_pa
        pos = opening >= 0.0
        k = kv * np.abs(opening)
        g = k * (1.0 / math.sqrt(dptr))
        qa, sa = _orifice(k, g, np.where(pos, ps - pa, pa - pt), dptr)
        qb, sb = _orifice(k, g, np.where(pos, pb - pt, ps - pb), dptr)
        gl = self.gl
        qa = np.where(pos, qa, -qa) + (self.leak0 - 2.0 * gl * pa) - self.aa * v
        qb = np.where(pos, -qb, qb) + (self.leak0 - 2.0 * gl * pb) + self.ab * v
        kb = dt * beta
        c_a = kb / (self.v0a + self.aa * xi)
        c_b = kb / (self.v0b + self.ab * (self.stroke - xi))
        pcav = m.cavitation_pa
        np.maximum(pa + c_a * qa / (1.0 + c_a * (sa + 2.0 * gl)), pcav, out=pa)
        np.maximum(pb + c_b * qb / (1.0 + c_b * (sb + 2.0 * gl)), pcav, out=pb)


class BatchSensors:
    """:class:`simulated_bus.sensors.SensorModel` readings of a batch in SI: the encoders
    rounded to counts, the potentiometer and pressures with their noise rounded to INT16
    LSBs and clipped (the same steps, :func:`simulated_bus.sensors.sensor_steps`)."""

    def __init__(self, manip: Manipulator) -> None:
        self.rad_per_count, self.m_per_lsb, self.pa_per_lsb = sensor_steps(manip)
        self.pot_noise_m = manip.pot_noise_m
        self.pressure_noise_pa = manip.pressure_noise_pa

    def measure(self, q: np.ndarray, pa: np.ndarray, pb: np.ndarray, noise: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q (3, n) rad, rad, m; pA (3, n) Pa; pB (3, n) Pa) measured from the true state,
        ``noise`` (NOISE_DRAWS_PER_READING, n) the readings' standard normals in
        ``SensorModel.raw``'s order (the supply pressure's draw is unused)."""
        mini, maxi = np.minimum, np.maximum  # ufuncs: np.clip costs ~10x more on small arrays
        lo, hi = -INT16_FULL_SCALE - 1, INT16_FULL_SCALE
        rpc, m_lsb, pa_lsb = self.rad_per_count, self.m_per_lsb, self.pa_per_lsb
        qm = np.empty_like(q)
        qm[0:2] = np.rint(q[0:2] / rpc) * rpc
        qm[2] = mini(maxi(np.rint((q[2] + self.pot_noise_m * noise[0]) / m_lsb), lo), hi) * m_lsb
        sig = self.pressure_noise_pa
        pam = mini(maxi(np.rint((pa + sig * noise[1:7:2]) / pa_lsb), lo), hi) * pa_lsb
        pbm = mini(maxi(np.rint((pb + sig * noise[2:7:2]) / pa_lsb), lo), hi) * pa_lsb
        return qm, pam, pbm


def orifice(k: np.ndarray, dp: np.ndarray, dptr: float) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised :func:`simulated_bus.hydraulics.orifice`: flow (m^3/s) and dQ/d(dp) (>= 0)
    of metering edges of gain ``k`` (m^3/s/sqrt(Pa)) at pressure drops ``dp`` (Pa), laminar
    below ``dptr`` (Pa)."""
    return _orifice(k, k * (1.0 / math.sqrt(dptr)), dp, dptr)


def _orifice(k: np.ndarray, g: np.ndarray, dp: np.ndarray, dptr: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`orifice` with its laminar conductance ``g`` = k / sqrt(dptr) given."""
    a = np.abs(dp)
    turb = a >= dptr
    r = np.sqrt(np.maximum(a, dptr))
    return np.where(turb, np.copysign(k * r, dp), g * dp), np.where(turb, 0.5 * k / r, g)


def spool_openings(u: np.ndarray, manip: Manipulator, dt_s: float, n_sub: int,
                   spool0: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """(N * n_sub, 3): each valve's opening after each rig step's spool update, the (N, 3)
    commands ``u`` held over their cycle of ``n_sub`` steps of ``dt_s`` (s), the spools at
    ``spool0`` and at rest at row 0."""
    coeffs = spool_discretisation(manip, dt_s)
    n = len(u)
    out = np.empty((n * n_sub, 3))
    uc = np.nan_to_num(np.clip(u, -1.0, 1.0))
    for i in range(3):
        e00, e01, e02, e10, e11, e12 = coeffs[i]
        xs, vs = float(spool0[i]), 0.0
        col = np.empty(n * n_sub)
        j = 0
        for ui in uc[:, i].tolist():
            for _ in range(n_sub):
                xs, vs = e00 * xs + e01 * vs + e02 * ui, e10 * xs + e11 * vs + e12 * ui
                col[j] = xs
                j += 1
        out[:, i] = col
    return np.clip(out, -1.0, 1.0)
