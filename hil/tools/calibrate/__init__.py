"""``hil calibrate``: fit the uncertain parameters of the rig model to a recording.

The paper's second step (section 4, Figs. 9 and 10): replay the recorded spool
commands and base motion into the time-domain model and adjust its uncertain
parameters until the modelled chamber pressures and joint positions match the
measured ones. The fitted set is configurable; by default

    valve_flow[i]   valve.nominal_flow_m3_s[i]   nominal flow Q_N of valve i (m^3/s)
    bulk_modulus    oil.bulk_modulus_pa          effective bulk modulus (Pa)
    viscous[i]      friction.viscous_n_s_m[i]    viscous friction of cylinder i (N s/m)
    coulomb[i]      friction.coulomb_n[i]        Coulomb friction of cylinder i (N)
    payload         mass.payload_kg              payload mass (kg)

(indices 0-based, as in the TOML lists). Everything else comes from the start
configuration and is held.

Method
------
* The recording is the CSV that ``hil sim --out DIR`` writes (``timeseries.csv``,
  columns of :data:`hil.tools.sim.COLUMNS`), or any CSV with those column names, one row
  per control cycle. Used: the measured q and chamber pressures (fitted), the spool
  commands u (inputs, held over each cycle as the gateway holds them), heave,
  pitch and their rates (the base motion). The base's accelerations are not
  recorded: they come from a Savitzky-Golay derivative of the recorded rates (21
  samples, cubic), which on the shipped sea states is exact to ~1e-5. The spool
  positions are the valves' modelled response to u (their dynamics are not
  fitted) from the first recorded spool position; the recorded ``qd`` columns are
  not used.
* Multiple shooting on short segments. An open-loop replay of a hydraulic arm
  drifts (the joints integrate the valve flow), so the recording is cut into
  segments of ``segment_s`` (default 1 s) and each is replayed from its own initial
  state (q, q_dot and the six pressures, 12 per segment). Those initial states are
  unknowns too, started from the measured values (q_dot from a smoothing
  derivative of q): the measurements at every sample anchor them, so no continuity
  constraint between segments is needed, and the noise of an initial sample cannot
  leak into the parameters. They are solved inside each evaluation (variable
  projection): for given parameters, Gauss-Newton on all segments at once,
  warm-started, with a weak prior on the initial velocities (1-sigma 3 mm/s or
  mrad/s; some are barely observable once the oil column has taken over).
* The model is :class:`simulated_bus.rig.RigModel`'s fixed-step integrator, run by
  :class:`simulated_bus.batch_rig.BatchRig` over all segments and all forward-difference
  perturbations at once (numpy arrays instead of Python floats; the same operations, equal to
  ``RigModel.step`` to ~1e-12 relative, tested). One replay, of one segment's
  length with the segments side by side, gives the residual and the Jacobian in
  the parameters and in every segment's initial state.
* ``scipy.optimize.least_squares`` (trust-region reflective, bounds) sees the
  parameters only: its Jacobian is the parameters' columns projected orthogonally
  to each segment's initial-state columns (Kaufman's variable projection). The
  residuals are divided by each sensor's 1-sigma: the encoder quantisation step /
  sqrt(12) for q1, q2; the potentiometer noise and step for q3; the pressure
  transducers' noise and step for the pressures (``[sensors]`` of the start
  configuration), so they are dimensionless and, with the right parameters, have
  RMS about 1. Parameters are fitted as ratios to their start values, bounded to
  [1/10, 10] (friction and payload down to 0).
* 1-sigma confidence: from the projected Jacobian at the solution, J^T J of which
  is the parameters' information with the initial states eliminated (the Schur
  complement of the full J^T J), inverted and scaled by the residual variance per
  degree of freedom.
* Refusal. Before fitting, the recording's excitation is checked directly (a valve
  never commanded, a joint that does not move, pressures that never change), then
  the Jacobian at the start values predicts every parameter's 1-sigma at the
  sensor noise (the information matrix with the initial states eliminated; a
  parameter without effect on the signals has a zero column there): a parameter
  whose predicted 1-sigma exceeds 5 x ``max_rel_sigma`` is refused before the fit
  (the prediction is made at values that may be 30 % off), and after the fit one
  whose 1-sigma, at the fitted values and the actual residual level, exceeds
  ``max_rel_sigma`` (default 2 % of its value). Either way
  :class:`CalibrationError` (a :class:`hil.core.params.ConfigError`) names each such
  parameter, its TOML key and the reason (with the parameter it trades off
  against, if any), and no parameter file is written.

Outputs (in ``out_dir``): ``manipulator_calibrated.toml`` (every table and key of
``hil/data/manipulator.toml``, the fitted ones replaced, with their 1-sigma and
start values as comments: ``hil sim --config`` and :func:`hil.core.params.load_config`
read it), ``fig9_pressures_fit.png`` and ``fig10_joints_fit.png`` (recording
against the model at the start and fitted values), ``calibration.json``; the
residual RMS per signal, in SI units, is printed.

Modules, one concern each:

    specs            the fitted parameter groups, ParamSpec, SIGNALS, CalibrationError
    recording        load_recording, base_motion, the sensors' 1-sigma
    identifiability  the excitation checks, the 1-sigma check, the refusal
    fit              ShootingProblem (multiple shooting, variable projection), run_calibrate
    output           CalibrationResult, the report, the calibrated TOML, the plots
    command          ``hil calibrate``: DESCRIPTION, add_arguments, run
    synthetic        make_recording: a recording from the simulated rig (closed loop, known
                     parameters, sensor noise and quantisation on q and the pressures) for
                     tests and ``bench/calibrate.py``; not re-exported here

The library logs its progress through :mod:`logging` (or a ``log`` callable); only the
command prints.
"""


from hil.tools.calibrate.command import DESCRIPTION, add_arguments, main_calibrate
from hil.tools.calibrate.fit import ShootingProblem, run_calibrate
from hil.tools.calibrate.output import CalibrationResult, format_result, write_calibrated_toml
from hil.tools.calibrate.recording import Recording, base_motion, load_recording, sensor_sigma
from hil.tools.calibrate.specs import DEFAULT_PARAMS, PARAM_GROUPS, SIGNALS, CalibrationError, ParamSpec, parse_params

__all__ = [
    "DEFAULT_PARAMS",
    "DESCRIPTION",
    "PARAM_GROUPS",
    "SIGNALS",
    "CalibrationError",
    "CalibrationResult",
    "ParamSpec",
    "Recording",
    "ShootingProblem",
    "add_arguments",
    "base_motion",
    "format_result",
    "load_recording",
    "main_calibrate",
    "parse_params",
    "run_calibrate",
    "sensor_sigma",
    "write_calibrated_toml",
]
