"""The crane's and the controller's configuration as validated frozen dataclasses, SI units
throughout: every field's range and the rules between fields, and :func:`load_config`.

The raw tables (the shipped defaults in ``hil/data/manipulator.toml``, the physical crane,
and ``hil/data/control.toml``, controller, sea state, simulation; a user's file over them)
are :mod:`hil.core.toml_tables`'. A user file has the same shape and may set any subset of
their keys; an unknown key, a wrong type, a wrong list length or a value out of range raises
:class:`ConfigError` naming the field, e.g. ``controller.rate_hz: -5.0 must be > 0``. The CLI
turns that into one line on stderr and exit code 2.

This module is pure data: it knows neither the law nor the rig model."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.core.conditioning import MruConditioning, conditioning_from_table
from hil.core.errors import ConfigError, unknown_key_message
from hil.core.mru_bridge_config import MruBridgeSettings, parse_mru_bridge
from hil.core.toml_tables import merge_into, raw_defaults, read_toml
from hil.core.values import is_int

__all__ = [
    "Config",
    "ConfigError",
    "Controller",
    "Cylinder",
    "Lever",
    "LoopSettings",
    "Manipulator",
    "SeaState",
    "SimSettings",
    "check_live",
    "default_config",
    "load_config",
    "unknown_key_message",
]


# --------------------------------------------------------------------------- dataclasses


@dataclass(frozen=True, slots=True)
class MruLimits:
    """Plausibility bounds (SI) and the feed's conditioning."""

    heave_max_m: float = 0.5
    heave_rate_max_m_s: float = 1.0
    pitch_max_rad: float = 0.3
    pitch_rate_max_rad_s: float = 1.0
    jump_heave_m: float = 0.02        # |h - (h_last + h_dot_last dt)| above this is a jump
    jump_pitch_rad: float = 0.02
    stale_s: float = 0.05
    max_predict_s: float = 0.1        # never extrapolate further than this
    resync_s: float = 1.0             # nothing accepted for this long: accept afresh (seq, time, source)
    conditioning: MruConditioning = MruConditioning()   # [mru.conditioning] (hil.core.conditioning)


@dataclass(frozen=True, slots=True)
class Lever:
    """Cylinder attachment of a revolute joint (Fig. 3); see manipulator.toml."""

    radius_m: float
    pivot_distance_m: float
    psi0_rad: float


@dataclass(frozen=True, slots=True)
class Cylinder:
    """Double-acting differential cylinder."""

    bore_m: float
    rod_m: float
    dead_volume_a_m3: float
    dead_volume_b_m3: float

    @property
    def area_a_m2(self) -> float:
        """Piston-side area A_A = pi D^2 / 4 (m^2)."""
        return math.pi * self.bore_m**2 / 4.0

    @property
    def area_b_m2(self) -> float:
        """Rod-side annulus area A_B = pi (D^2 - d^2) / 4 (m^2)."""
        return math.pi * (self.bore_m**2 - self.rod_m**2) / 4.0


@dataclass(frozen=True, slots=True)
class Manipulator:
    """Everything physical about the crane, its hydraulics and its sensors."""

    link1_m: float
    link2_m: float
    q_min: tuple[float, float, float]
    q_max: tuple[float, float, float]
    base_offset_m: float
    levers: tuple[Lever, Lever]
    cylinders: tuple[Cylinder, Cylinder, Cylinder]
    valve_nominal_flow_m3_s: tuple[float, float, float]
    valve_nominal_dp_pa: tuple[float, float, float]
    valve_bandwidth_hz: tuple[float, float, float]
    valve_damping_ratio: tuple[float, float, float]
    valve_null_leakage_m3_s_pa: tuple[float, float, float]
    laminar_dp_pa: float
    supply_pa: float
    tank_pa: float
    bulk_modulus_pa: float
    cavitation_pa: float
    link1_kg: float
    link1_com_m: float
    link1_inertia_kg_m2: float
    link2_kg: float
    link2_com_m: float
    link2_inertia_kg_m2: float
    telescope_kg: float
    telescope_com_from_tip_m: float
    telescope_inertia_kg_m2: float
    payload_kg: float
    viscous_n_s_m: tuple[float, float, float]
    coulomb_n: tuple[float, float, float]
    tanh_velocity_m_s: float
    stop_stiffness_n_m: tuple[float, float, float]
    stop_damping_n_s_m: tuple[float, float, float]
    encoder_counts_per_rev: int
    pot_range_m: float
    pot_noise_m: float
    pressure_range_pa: float
    pressure_noise_pa: float

    def valve_gain(self, i: int) -> float:
        """Orifice coefficient K = Q_N / sqrt(dp_N) of valve i (m^3/s/sqrt(Pa)), eq. (20)."""
        return self.valve_nominal_flow_m3_s[i] / math.sqrt(self.valve_nominal_dp_pa[i])


@dataclass(frozen=True, slots=True)
class Controller:
    """Gains and settings of the tool-point law (Fig. 5 and 6)."""

    rate_hz: float
    kp_task_1_s: float
    kd_task: float
    qd_min: tuple[float, float, float]
    qd_max: tuple[float, float, float]
    null_space_gain: float
    null_space: bool
    pi_kp_1_m_s: tuple[float, float, float]
    pi_ki_1_m: tuple[float, float, float]
    ff_weight: float
    dp_min_frac: float
    velocity_filter_hz: float


@dataclass(frozen=True, slots=True)
class SeaState:
    """Wave spectrum and its down-scaling onto the Stewart platform (section 3.1)."""

    spectrum: str
    significant_height_m: float
    mean_period_s: float
    jonswap_gamma: float
    components: int
    omega_min_rad_s: float
    omega_max_rad_s: float
    heave_scale: float
    pitch_scale_rad_s_m: float
    ramp_s: float


@dataclass(frozen=True, slots=True)
class SimSettings:
    """Offline closed-loop simulation settings."""

    duration_s: float
    seed: int
    q0: tuple[float, float, float]
    rig_step_s: float


@dataclass(frozen=True, slots=True)
class LoopSettings:
    """The live control loop: timing, modes and safety (``hil run``)."""

    collect_frac: float
    spin_s: float
    telemetry_hz: float
    missing_cycles_fault: int
    limit_margin: tuple[float, float, float]
    ramp_s: float
    rt_priority: int                  # SCHED_FIFO priority of the cycle's thread (1-99), 0 = normal scheduling
    late_share_fault: float           # an input missing at the read in more than this share of recent cycles


@dataclass(frozen=True, slots=True)
class Config:
    """The whole validated configuration."""

    manipulator: Manipulator
    controller: Controller
    sea: SeaState
    sim: SimSettings
    loop: LoopSettings
    mru: MruLimits
    mru_bridge: MruBridgeSettings = MruBridgeSettings()   # [mru_bridge] (hil.core.mru_bridge_config)


# --------------------------------------------------------------------------- validation


def _check(where: str, value: float, lo: float | None = None, hi: float | None = None,
           lo_open: bool = True) -> float:
    if not math.isfinite(value):
        raise ConfigError(f"{where}: {value!r} must be finite")
    if lo is not None:
        if lo_open and not value > lo:
            raise ConfigError(f"{where}: {value!r} must be > {lo}")
        if not lo_open and not value >= lo:
            raise ConfigError(f"{where}: {value!r} must be >= {lo}")
    if hi is not None and not value <= hi:
        raise ConfigError(f"{where}: {value!r} must be <= {hi}")
    return value


def _int_in(where: str, value: Any, lo: int, hi: int) -> int:
    if not is_int(value):
        raise ConfigError(f"{where}: {value!r} must be an integer")
    if not lo <= value <= hi:
        raise ConfigError(f"{where}: {value} must be in [{lo}, {hi}]")
    return value


def _pos3(d: dict[str, Any], table: str, key: str, allow_zero: bool = False) -> tuple[float, float, float]:
    vals = d[key]
    return tuple(_check(f"{table}.{key}[{i}]", float(v), 0.0, lo_open=not allow_zero)
                 for i, v in enumerate(vals))  # type: ignore[return-value]


def _pos(d: dict[str, Any], table: str, key: str, allow_zero: bool = False) -> float:
    return _check(f"{table}.{key}", float(d[key]), 0.0, lo_open=not allow_zero)


def _manipulator(raw: dict[str, Any]) -> Manipulator:
    g = raw["geometry"]
    q_min = tuple(float(v) for v in g["q_min"])
    q_max = tuple(float(v) for v in g["q_max"])
    for i in range(3):
        _check(f"geometry.q_min[{i}]", q_min[i])
        _check(f"geometry.q_max[{i}]", q_max[i])
        if not q_max[i] > q_min[i]:
            raise ConfigError(f"geometry.q_max[{i}]: {q_max[i]} must be > geometry.q_min[{i}] = {q_min[i]}")
    if q_min[2] < 0.0:
        raise ConfigError(f"geometry.q_min[2]: {q_min[2]} must be >= 0 (telescope extension)")
    levers = []
    for j in (1, 2):
        t = raw["lever"][f"joint{j}"]
        name = f"lever.joint{j}"
        lev = Lever(_pos(t, name, "radius_m"), _pos(t, name, "pivot_distance_m"),
                    _check(f"{name}.psi0_rad", float(t["psi0_rad"])))
        for which, q in (("q_min", q_min[j - 1]), ("q_max", q_max[j - 1])):
            psi = q + lev.psi0_rad
            if not 0.0 < psi < math.pi:
                raise ConfigError(
                    f"{name}.psi0_rad: at geometry.{which}[{j - 1}] the lever angle psi = {psi:.3f} rad "
                    "leaves (0, pi): the cylinder would pass over its dead centre")
        levers.append(lev)
    cyls = []
    for j in (1, 2, 3):
        t = raw["cylinder"][f"joint{j}"]
        name = f"cylinder.joint{j}"
        c = Cylinder(_pos(t, name, "bore_m"), _pos(t, name, "rod_m"),
                     _pos(t, name, "dead_volume_a_m3"), _pos(t, name, "dead_volume_b_m3"))
        if not c.rod_m < c.bore_m:
            raise ConfigError(f"{name}.rod_m: {c.rod_m} must be < bore_m = {c.bore_m}")
        cyls.append(c)
    v = raw["valve"]
    s = raw["supply"]
    supply = _pos(s, "supply", "pressure_pa")
    tank = _check("supply.tank_pressure_pa", float(s["tank_pressure_pa"]), 0.0, lo_open=False)
    if not tank < supply:
        raise ConfigError(f"supply.tank_pressure_pa: {tank} must be < supply.pressure_pa = {supply}")
    o = raw["oil"]
    m = raw["mass"]
    f = raw["friction"]
    e = raw["end_stop"]
    se = raw["sensors"]
    cpr = _int_in("sensors.encoder_counts_per_rev", se["encoder_counts_per_rev"], 2, 2**32)
    return Manipulator(
        link1_m=_pos(g, "geometry", "link1_m"),
        link2_m=_pos(g, "geometry", "link2_m"),
        q_min=q_min,  # type: ignore[arg-type]
        q_max=q_max,  # type: ignore[arg-type]
        base_offset_m=_check("geometry.base_offset_m", float(g["base_offset_m"])),
        levers=(levers[0], levers[1]),
        cylinders=(cyls[0], cyls[1], cyls[2]),
        valve_nominal_flow_m3_s=_pos3(v, "valve", "nominal_flow_m3_s"),
        valve_nominal_dp_pa=_pos3(v, "valve", "nominal_dp_pa"),
        valve_bandwidth_hz=_pos3(v, "valve", "bandwidth_hz"),
        valve_damping_ratio=_pos3(v, "valve", "damping_ratio"),
        valve_null_leakage_m3_s_pa=_pos3(v, "valve", "null_leakage_m3_s_pa", allow_zero=True),
        laminar_dp_pa=_pos(v, "valve", "laminar_dp_pa"),
        supply_pa=supply,
        tank_pa=tank,
        bulk_modulus_pa=_pos(o, "oil", "bulk_modulus_pa"),
        cavitation_pa=_check("oil.cavitation_pa", float(o["cavitation_pa"]), -101325.0, hi=tank, lo_open=False),
        link1_kg=_pos(m, "mass", "link1_kg"),
        link1_com_m=_pos(m, "mass", "link1_com_m", allow_zero=True),
        link1_inertia_kg_m2=_pos(m, "mass", "link1_inertia_kg_m2", allow_zero=True),
        link2_kg=_pos(m, "mass", "link2_kg"),
        link2_com_m=_pos(m, "mass", "link2_com_m", allow_zero=True),
        link2_inertia_kg_m2=_pos(m, "mass", "link2_inertia_kg_m2", allow_zero=True),
        telescope_kg=_pos(m, "mass", "telescope_kg"),
        telescope_com_from_tip_m=_pos(m, "mass", "telescope_com_from_tip_m", allow_zero=True),
        telescope_inertia_kg_m2=_pos(m, "mass", "telescope_inertia_kg_m2", allow_zero=True),
        payload_kg=_pos(m, "mass", "payload_kg", allow_zero=True),
        viscous_n_s_m=_pos3(f, "friction", "viscous_n_s_m", allow_zero=True),
        coulomb_n=_pos3(f, "friction", "coulomb_n", allow_zero=True),
        tanh_velocity_m_s=_pos(f, "friction", "tanh_velocity_m_s"),
        stop_stiffness_n_m=_pos3(e, "end_stop", "stiffness_n_m"),
        stop_damping_n_s_m=_pos3(e, "end_stop", "damping_n_s_m", allow_zero=True),
        encoder_counts_per_rev=int(cpr),
        pot_range_m=_pos(se, "sensors", "pot_range_m"),
        pot_noise_m=_pos(se, "sensors", "pot_noise_m", allow_zero=True),
        pressure_range_pa=_pos(se, "sensors", "pressure_range_pa"),
        pressure_noise_pa=_pos(se, "sensors", "pressure_noise_pa", allow_zero=True),
    )


def _controller(raw: dict[str, Any]) -> Controller:
    c = raw["controller"]
    qd_min = tuple(_check(f"controller.qd_min[{i}]", float(v), hi=0.0) for i, v in enumerate(c["qd_min"]))
    qd_max = tuple(_check(f"controller.qd_max[{i}]", float(v), 0.0, lo_open=False) for i, v in enumerate(c["qd_max"]))
    for i in range(3):
        if not qd_max[i] > qd_min[i]:
            raise ConfigError(f"controller.qd_max[{i}]: {qd_max[i]} must be > controller.qd_min[{i}] = {qd_min[i]}")
    return Controller(
        rate_hz=_pos(c, "controller", "rate_hz"),
        kp_task_1_s=_pos(c, "controller", "kp_task_1_s", allow_zero=True),
        kd_task=_check("controller.kd_task", float(c["kd_task"]), 0.0, 1.0, lo_open=False),
        qd_min=qd_min,  # type: ignore[arg-type]
        qd_max=qd_max,  # type: ignore[arg-type]
        null_space_gain=_pos(c, "controller", "null_space_gain", allow_zero=True),
        null_space=bool(c["null_space"]),
        pi_kp_1_m_s=_pos3(c, "controller", "pi_kp_1_m_s", allow_zero=True),
        pi_ki_1_m=_pos3(c, "controller", "pi_ki_1_m", allow_zero=True),
        ff_weight=_check("controller.ff_weight", float(c["ff_weight"]), 0.0, 2.0, lo_open=False),
        dp_min_frac=_check("controller.dp_min_frac", float(c["dp_min_frac"]), 0.0, 1.0),
        velocity_filter_hz=_pos(c, "controller", "velocity_filter_hz"),
    )


def _sea(raw: dict[str, Any]) -> SeaState:
    s = raw["sea"]
    spectrum = s["spectrum"]
    if spectrum not in ("pm", "jonswap"):
        raise ConfigError(f"sea.spectrum: {spectrum!r} must be 'pm' or 'jonswap'")
    n = s["components"]
    if n < 1:
        raise ConfigError(f"sea.components: {n} must be >= 1")
    if n > 100_000:
        raise ConfigError(f"sea.components: {n} must be <= 100000 (one cosine per component per sample)")
    wmin = _pos(s, "sea", "omega_min_rad_s")
    wmax = _pos(s, "sea", "omega_max_rad_s")
    if not wmax > wmin:
        raise ConfigError(f"sea.omega_max_rad_s: {wmax} must be > sea.omega_min_rad_s = {wmin}")
    return SeaState(
        spectrum=spectrum,
        significant_height_m=_pos(s, "sea", "significant_height_m", allow_zero=True),
        mean_period_s=_pos(s, "sea", "mean_period_s"),
        jonswap_gamma=_check("sea.jonswap_gamma", float(s["jonswap_gamma"]), 1.0, lo_open=False),
        components=int(n),
        omega_min_rad_s=wmin,
        omega_max_rad_s=wmax,
        heave_scale=_pos(s, "sea", "heave_scale", allow_zero=True),
        pitch_scale_rad_s_m=_check("sea.pitch_scale_rad_s_m", float(s["pitch_scale_rad_s_m"])),
        ramp_s=_pos(s, "sea", "ramp_s", allow_zero=True),
    )


def _sim(raw: dict[str, Any], manip: Manipulator) -> SimSettings:
    s = raw["sim"]
    q0 = tuple(_check(f"sim.q0[{i}]", float(v)) for i, v in enumerate(s["q0"]))
    for i in range(3):
        if not manip.q_min[i] < q0[i] < manip.q_max[i]:
            raise ConfigError(
                f"sim.q0[{i}]: {q0[i]} must lie inside the joint limits "
                f"({manip.q_min[i]}, {manip.q_max[i]})")
    seed = _int_in("sim.seed", s["seed"], 0, 2**63 - 1)
    return SimSettings(
        duration_s=_pos(s, "sim", "duration_s"),
        seed=int(seed),
        q0=q0,  # type: ignore[arg-type]
        # above 1 ms the telescope's end stop is past the integrator's stability limit
        rig_step_s=_check("sim.rig_step_s", float(s["rig_step_s"]), 0.0, 0.001),
    )


def _loop(raw: dict[str, Any]) -> LoopSettings:
    t = raw["loop"]
    n = _int_in("loop.missing_cycles_fault", t["missing_cycles_fault"], 1, 1_000_000)
    return LoopSettings(
        collect_frac=_check("loop.collect_frac", float(t["collect_frac"]), 0.0, 0.95),
        spin_s=_check("loop.spin_s", float(t["spin_s"]), 0.0, 0.01, lo_open=False),
        telemetry_hz=_pos(t, "loop", "telemetry_hz"),
        missing_cycles_fault=int(n),
        limit_margin=_pos3(t, "loop", "limit_margin", allow_zero=True),
        ramp_s=_pos(t, "loop", "ramp_s", allow_zero=True),
        rt_priority=_int_in("loop.rt_priority", t["rt_priority"], 0, 99),
        late_share_fault=_check("loop.late_share_fault", float(t["late_share_fault"]), 0.0, 1.0),
    )


def _mru(raw: dict[str, Any]) -> MruLimits:
    t = raw["mru"]
    lim = MruLimits(**{k: _pos(t, "mru", k) for k in t if k != "conditioning"},
                    conditioning=conditioning_from_table(t["conditioning"]))
    if hasattr(lim, "resync_s") and not lim.resync_s > lim.stale_s:
        raise ConfigError(f"mru.resync_s: {lim.resync_s:g} must be > mru.stale_s = {lim.stale_s:g} (a feed is "
                          "taken afresh only after it has gone stale)")
    return lim


def build_config(raw: dict[str, Any]) -> Config:
    """Validate a merged raw dictionary into a :class:`Config`."""
    manip = _manipulator(raw)
    ctrl = _controller(raw)
    sim = _sim(raw, manip)
    ratio = 1.0 / ctrl.rate_hz / sim.rig_step_s
    if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
        raise ConfigError(
            f"sim.rig_step_s: {sim.rig_step_s} must divide the control period 1/controller.rate_hz = "
            f"{1.0 / ctrl.rate_hz}")
    loop = _loop(raw)
    for i in range(3):
        span = manip.q_max[i] - manip.q_min[i]
        if not 2.0 * loop.limit_margin[i] < span:
            raise ConfigError(
                f"loop.limit_margin[{i}]: {loop.limit_margin[i]} on both ends leaves nothing of the joint range "
                f"geometry.q_min[{i}]..q_max[{i}] = {manip.q_min[i]}..{manip.q_max[i]}")
    return Config(manip, ctrl, _sea(raw), sim, loop, _mru(raw), parse_mru_bridge(raw["mru_bridge"]))


def check_live(cfg: Config, rate_hz: float, rate_field: str = "controller.rate_hz") -> None:
    """Cross-checks of the [loop] settings against the rate the live loop runs at (``hil run``:
    the rig's gateway.rate_hz, named by ``rate_field``); ConfigError naming the field.

    - ``loop.telemetry_hz`` is decimated from the loop: it cannot exceed the loop rate;
    - after the collect window (``collect_frac`` of the period) the loop sleeps until
      ``spin_s`` before the next deadline: ``spin_s`` must fit in the rest of the period,
      or the loop spins the whole cycle;
    - ``sim.q0`` (where ``hil rig`` starts the simulated crane) must lie inside the
      limit margins, or the gateway faults on its first cycle.
    """
    lp = cfg.loop
    if not lp.telemetry_hz <= rate_hz:
        raise ConfigError(f"loop.telemetry_hz: {lp.telemetry_hz:g} must be <= the loop rate "
                          f"{rate_field} = {rate_hz:g}")
    period_s = 1.0 / rate_hz
    rest_s = (1.0 - lp.collect_frac) * period_s
    if not lp.spin_s < rest_s:
        raise ConfigError(f"loop.spin_s: {lp.spin_s:g} s must be shorter than the {1e3 * rest_s:.3g} ms left of the "
                          f"{1e3 * period_s:.3g} ms period after loop.collect_frac = {lp.collect_frac:g} "
                          f"(at {rate_field} = {rate_hz:g})")
    man, marg, q0 = cfg.manipulator, lp.limit_margin, cfg.sim.q0
    for i in range(3):             # the loop's own limit check (hil.gateway.loop), on the start position
        if not man.q_min[i] + marg[i] <= q0[i] <= man.q_max[i] - marg[i]:
            raise ConfigError(f"sim.q0[{i}]: {q0[i]:g} lies within loop.limit_margin[{i}] = {marg[i]:g} of the "
                              f"joint limits geometry.q_min[{i}]..q_max[{i}] = {man.q_min[i]:g}..{man.q_max[i]:g}: "
                              "the gateway would fault on its first cycle")


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> Config:
    """Defaults, then the TOML file at ``path`` (if any), then ``overrides``."""
    raw = raw_defaults()
    if path is not None:
        merge_into(raw, read_toml(path))
    if overrides:
        merge_into(raw, overrides)
    return build_config(raw)


def default_config() -> Config:
    """The shipped defaults, validated."""
    return load_config()
