"""The companion core, compiled: the one implementation, called by everything.

:func:`core_step` runs one measurement set and :func:`core_propagate` the time update
after it, on one packed :class:`CoreMemory` built from the gains by :func:`build_memory`.
``python -m companion`` reaches them through :class:`companion.app.Core` (a thin shell
that owns the memory and decodes the codes), the in-process engine (:mod:`tools.fastloop`,
:mod:`tools.loop_kernel`) calls them from its own compiled loop.  Per set::

    outlier gate                     companion.kernels.bank_gate (after the convergence
                                     window): a channel far outside its gate is corrected
                                     with the prediction of the observer feeding the
                                     tracker; the residuals get the raw y back
                                     (bank_raw_residual)
    bank correction                  companion.kernels.bank_correct (first set: bank_initialise)
    alternative detector             (``--detector`` not gos, companion.detectors) the Kalman
                                     bank's correction, ekf-gates / cusum:
                                     companion.kernels.detector_step (_detector_correct)
    fault decision (:func:`decide`)  invalid-sensor overrides, companion.decision._decision_step
                                     (filters), persistence / hysteresis / isolation
    FTC selector (:func:`select`)    target observer, re-anchoring, bumpless ramp
    tracker                          companion.kernels.tracker_reset (first set), tracker_step
    wire clamp                       companion.kernels.desaturate_into when a motor is
                                     outside what the plant accepts

and :func:`core_propagate`: companion.kernels.lagged_input_into (motor lag) then
companion.kernels.bank_propagate (of the Kalman bank too, with the same input).  The
tracker and the FTC selector always use the GOS bank's estimates; a detector other than
gos only changes what the decision reads (docs/detectors.md).  The state machine's states and transitions are written
once, in :func:`decide`'s docstring.

Codes (what ``codes`` returns): the state is the index in :data:`STATE_CODES`, the sensor the
index in :data:`SENSOR_CODES` (-1: None), the source the observer row (``source_names``).
The invalid sensors come as a bit mask over :data:`SENSOR_CODES`; sensors that become
invalid in the same step are marked in code order.

Frames and units: y (14,) in ``design.measurements`` channel order, SI, ENU world / FLU
body, yaw channels any branch; reference (4,) x, y, z (m, ENU), psi (rad); estimates (12,)
in ``design.conventions.STATE_NAMES`` order; motors normalised thrusts, MOTOR_NAMES order;
du (4,) N, N, N, N m.  Times are sensor time (s) and must be finite (a NaN time would read
as "no time" below).

Compilation: lazily at the first call, then from numba's on-disk cache.  numba keys that
cache on *this* file only, and the compiled kernels of companion/kernels.py and
companion/decision.py that core_step calls are linked into its cached code:
``shared.jit_cache.drop_stale`` below drops it when one of those changed.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from companion import decision as _decision_mod
from companion.decision import STATES, _decision_step
from companion.drift_test import D_Q, drift_memory, drift_restart, drift_update
from companion.kernels import (B_NOBS, B_NY, B_STATE, B_USES, B_XH, DET_CUSUM, DET_GATES,
                               DET_GOS, DET_KF_BANK, G_COUNT, G_DY, G_ENDED, G_HEND, G_HOLD,
                               G_HSINCE, G_INV_SIGMA, G_LIMIT, G_ROWS, G_SINCE, T_XI, T_NT,
                               T_NA, bank_correct, bank_gate,
                               bank_initialise, bank_propagate, bank_raw_residual,
                               desaturate_into, detector_step,
                               lagged_input_into, matvec_into, tracker_reset, tracker_step)
from design.conventions import IPSI, N_INPUT, N_STATE, STATE_INDEX
from design.gains import observer_name
from shared.jit_cache import drop_stale, module_files
from design.measurements import CHANNELS as _CHANNELS, sensors as _sensors

# The compiled functions here have the bank, tracker and decision kernels compiled into
# their cache: drop it when one of those modules changed (shared.jit_cache).
drop_stale(__file__, module_files("companion.kernels", "companion.decision",
                                  "companion.drift_test"))

__all__ = ["STATE_CODES", "SENSOR_CODES", "CoreMemory", "core_memory", "source_names",
           "build_memory", "copy_memory", "core_step", "core_propagate", "decide", "select",
           "feed_decision", "verdict_codes", "I_LINK_LOST", "I_WIRE_CLAMPED", "I_LOC",
           "I_FALLBACKS", "F_LOC_T", "F_FALLBACK_T", "LOC_TILT_DEG", "LOC_POSITION_M",
           "I_GATED_SETS", "outlier_counts"]

#: State code = index in this tuple (companion.decision.STATES).
STATE_CODES: tuple[str, ...] = STATES
#: Sensor code = index in this tuple (design.measurements.sensors()); -1 = None.
SENSOR_CODES: tuple[str, ...] = _sensors()

# State codes as literals: numba freezes globals into the cached machine code and
# invalidates the cache only when *this* file changes; the assert ties them to STATES.
_NOMINAL, _DETECTED, _ISOLATED, _AMBIGUOUS, _SENSOR_INVALID, _LINK_LOST, _LOSS_OF_CONTROL = \
    0, 1, 2, 3, 4, 5, 6
assert STATES[:7] == ("nominal", "detected", "isolated", "ambiguous", "sensor-invalid",
                      "link-lost", "loss-of-control"), "core_kernels state codes out of date"
_NS, _NU, _IPSI, _ITHETA, _IPHI = 12, 4, 3, 4, 5
assert (_NS, _NU, _IPSI, _ITHETA, _IPHI) == (N_STATE, N_INPUT, IPSI, STATE_INDEX["theta"],
                                             STATE_INDEX["phi"]), \
    "core_kernels constants out of date"
#: Loss of control (:func:`core_step`): the nominal estimate's tilt beyond this (deg), or
#: its position this far from the reference (m), or not finite.
LOC_TILT_DEG: float = 80.0
LOC_POSITION_M: float = 20.0
_PI = math.pi
_FLOAT32_MAX: float = float(np.finfo(np.float32).max)
_TWO_PI = 2.0 * math.pi

# The per-step functions below take the whole CoreMemory (43 arrays).  numba increfs every
# array of a tuple argument on entry to a compiled function and decrefs it on exit (atomic
# operations through NRT_incref/NRT_decref): about 1 us per call of such a function, most
# of the core's time.  They allocate nothing and are compiled without reference counting
# (numba's ``_nrt=False``): their arguments are owned by the caller, which outlives the
# call, and they keep no reference (views made inside do not escape).  numba compiles a
# callee without explicit options with its caller's flags; the kernels of
# companion.kernels that allocate (tracker_reset's lstsq, desaturate_into's and
# lagged_input_into's scratch) have explicit signatures and their own flags.
_no_refcount = njit(cache=True, _nrt=False)

# ``CoreMemory.ints`` slots (int64 scalars).  Owner-module constants that the compiled code
# needs (decision flags, rows, kernels' header slots) are copied in here by build_memory,
# not read as globals, for the cache reason above.
(I_BANK_INIT, I_HAS_X0, I_PEAK, I_CONVERGED, I_FIRED_MASK, I_PATTERN_MASK, I_STABLE,
 I_SHRINKING, I_FDI_STATE, I_FDI_SENSOR, I_SETTLED, I_N_INVALID, I_LINK_LOST, I_DEC_FLAGS,
 I_RESTART, I_WINDOW, I_MEAN_WINDOW, I_STAT_ROW, I_PERSIST, I_STABLE_SAMPLES, I_LATCH, I_FTC,
 I_RAMP_STEPS, I_SOURCE, I_HAS_OUTPUT, I_LEFT, I_SWITCHES, I_HIST_POS, I_FRESH_TRACKER,
 I_HAS_LAST, I_LAST_SAT, I_WIRE_CLAMPED, I_LAG, I_NOMINAL, I_B_NOBS, I_B_NY, I_B_STATE,
 I_B_XH, I_T_XI, I_T_NT, I_T_NA, I_SATURATED, I_FALLBACK, I_FALLBACKS, I_LOC,
 I_N_SENSORS, I_EP_ISOLATED, I_DETECTOR, I_DET_INIT, I_DET_ALARM, I_DET_N,
 I_GATED_SETS, I_GATE_END, I_GATE_EXIT_N, I_B_USES) = range(55)
_N_INTS = 55
# ``CoreMemory.fs`` slots (float64 scalars; NaN stands for None in the time slots).
(F_T0, F_EPISODE_ONSET, F_ALPHA, F_ALPHA_MEAN, F_T_CONV, F_CLEAR_TIME, F_ANCHOR_GUARD,
 F_WIRE_LO, F_WIRE_HI, F_FMAX, F_LAG_A, F_LAG_AVG, F_LOC_TILT, F_LOC_POS, F_LOC_T,
 F_FALLBACK_T, F_GATE_HOLD, F_GATE_EXIT, F_GATE_MIN, F_GATE_OVER_T,
 F_GATE_TAU, F_ANCHOR_WINDOW, F_HOLD_BACKOFF, F_HOLD_EXIT) = range(24)
_N_FS = 24
# Rows of ``CoreMemory.dec_kf`` (per GOS residual, time or NaN = None) and ``dec_ki``.
_K_RISE, _K_ONSET, _K_BELOW = 0, 1, 2
_K_FIRED, _K_ABOVE = 0, 1
# Rows of ``CoreMemory.sel_x`` (12,) each.
_X_OUTPUT, _X_OFFSET, _X_FEED, _X_DELTA = 0, 1, 2, 3
# Rows of ``CoreMemory.cmd`` (4,) each: the tracker's last good command, the hover command,
# the applied command of this step, the wire clamp's motor thrusts, the input deviation.
# (_C_LAG_DU: the input deviation core_propagate drives the bank with under a motor lag.)
(_C_U, _C_MOTORS, _C_UDEM, _C_HOVER_U, _C_HOVER_MOTORS, _C_APPLIED_U, _C_APPLIED_MOTORS,
 _C_F, _C_DU, _C_LAG_DU) = range(10)
_N_CMD = 10


class CoreMemory(NamedTuple):
    """Everything :func:`core_step` / :func:`core_propagate` read and write (numpy arrays).

    Built by :func:`build_memory`; C-contiguous float64 / int64 / bool.  One argument in
    numba (a heterogeneous tuple).  Scalars live in ``ints`` / ``fs`` at the ``I_*`` /
    ``F_*`` slots of this module (e.g. ``mem.ints[I_LINK_LOST] = 1`` is
    ``Core.set_link_lost(True)``, ``mem.ints[I_WIRE_CLAMPED]`` counts the wire clamps).
    """

    bank_f: np.ndarray      # ObserverBank._fmem (companion.kernels.bank_memory layout)
    bank_i: np.ndarray      # ObserverBank._imem
    bank_out: np.ndarray    # bank_correct output: xhat, residual, rms, peak
    x0: np.ndarray          # (12,) initial estimate (valid when ints[I_HAS_X0])
    gos: np.ndarray         # (n_gos,) int64 bank rows of the GOS observers
    gos_r: np.ndarray       # (n_gos, n_y) GOS residual vectors of this step
    gos_norm: np.ndarray    # (n_gos,) GOS residual norms of this step
    dec_res: np.ndarray     # decision filters per residual (companion.decision layout)
    dec_chan: np.ndarray    # decision filters per residual and channel
    dec_thr: np.ndarray     # (n_gos,) alarm thresholds
    dec_low: np.ndarray     # (n_gos,) lower (clear) thresholds
    dec_col: np.ndarray     # (n_gos,) int64 incidence column k as a bit mask over residuals
    ver_mask: np.ndarray    # (n_ver,) int64 fired patterns that point to a unit or a group
    ver_code: np.ndarray    # (n_ver,) int64 their sensor code (>= n_sensors: a group)
    obs_gos: np.ndarray     # (n_obs,) int64 GOS residual index of each observer (-1 nominal)
    dec_kf: np.ndarray      # (3, n_gos) rise time, onset, below-since (s; NaN = None)
    dec_ki: np.ndarray      # (2, n_gos) int64 fired (0/1), samples above threshold
    mon_code: np.ndarray    # (n_gos,) int64 SENSOR_CODES index of monitored sensor k
    inv_order: np.ndarray   # (n_sensors,) int64 invalid sensor codes, marking order
    inv_scratch: np.ndarray  # (n_sensors,) int64
    sens_target: np.ndarray  # (n_sensors + n_groups,) int64 FTC observer row per sensor or
    #                          group code (-1 none: hold)
    obs_sensor: np.ndarray  # (n_obs,) int64 sensor code each observer ignores (-1 nominal)
    dr_idx: np.ndarray      # (n_obs, 12) int64 dead-reckoned state indices per observer
    dr_n: np.ndarray        # (n_obs,) int64 their count
    hist_t: np.ndarray      # (n_hist,) selector history times (s; -inf unfilled)
    hist_x: np.ndarray      # (n_hist, n_obs, 12) history of every observer's estimate
    sel_x: np.ndarray       # (4, 12) selector output, ramp offset, fed estimate, scratch
    trk_f: np.ndarray       # Tracker._fmem (companion.kernels.tracker_memory layout)
    trk_i: np.ndarray       # Tracker._imem
    trk_out: np.ndarray     # tracker_step output: U, motors, U_demand, thrust, xi
    alloc: np.ndarray       # (4, 4) allocation (U -> motor thrusts, N)
    mixer: np.ndarray       # (4, 4) mixer (motor thrusts -> U)
    u0: np.ndarray          # (4,) trim input
    F_lag: np.ndarray       # (4,) lagged motor thrusts (N) of core_propagate
    cmd: np.ndarray         # (_N_CMD, 4) command rows (see the _C_* slots)
    ints: np.ndarray        # int64 scalars (I_* slots)
    fs: np.ndarray          # float64 scalars (F_* slots)
    # The alternative detector (companion.detectors; ints[I_DETECTOR] != DET_GOS): its
    # Kalman bank in the GOS bank's layout, and the single-filter detectors' tables.  For
    # gos one-element placeholders (the same array types, so one compiled core_step).
    det_f: np.ndarray       # Kalman bank fmem (companion.kernels.bank_memory layout)
    det_i: np.ndarray       # Kalman bank imem
    det_out: np.ndarray     # its bank_correct output: xhat, residual, rms, peak
    det_gos: np.ndarray     # (n_gos,) int64 kf-bank rows of the filters leaving out unit k
    det_p: np.ndarray       # (3, n_y) detector_step params: 1/sqrt(S_cc), limit, deadband
    det_c: np.ndarray       # (3, n_y) int64 unit slot (-1 untested), state, yaw flag
    det_s: np.ndarray       # (2, n_y) normalised innovation, test ratio (gates) or g (cusum)
    det_w: np.ndarray       # (n_units, M + 2) int64 gate outcome ring, position, count
    det_y: np.ndarray       # (n_y,) the measurement the Kalman filter is corrected with
    # The outlier gate (companion.kernels.bank_gate; G_* rows): 1/sigma, gate (sigmas; 0:
    # never gated), gated-since, count, re-admitted, |nu|/sigma, y - y_sub; and y_sub.
    gate: np.ndarray        # (G_ROWS, n_y)
    y_sub: np.ndarray       # (n_y,) the measurement the bank is corrected with
    gate_units: np.ndarray  # (n_sensors + n_groups,) int64 bit mask of each sensor's or
    #                         group's channels (an isolated one's gated runs are kept out)
    # The kinematic drift test (companion.drift_test, D_* rows / C_* rows): per pair the
    # tracker, mean, statistic and constants; channels and count; per GOS residual the bit
    # mask of the pairs it includes.
    drift_f: np.ndarray     # (D_ROWS, n_pairs)
    drift_c: np.ndarray     # (C_ROWS, n_pairs) int64
    drift_k: np.ndarray     # (n_gos,) int64
    drift_t: np.ndarray     # (n_pairs, MAX_PERIOD_SETS) 1 / threshold per sampling period
    inv_t: np.ndarray       # (n_sensors,) sensor time each sensor was last marked invalid
    #                         (s; -inf: never)


def verdict_codes(gains) -> tuple[list[int], list[int], tuple[str, ...]]:
    """(pattern masks, their sensor codes, the group names) of the decision's verdict
    table (:func:`companion.decision.verdict_table`): a pattern pointing to one unit has
    that unit's SENSOR_CODES index, one pointing to a group ``len(SENSOR_CODES) + g`` with
    ``group_names[g]`` its name (``"z|baro"``)."""
    from companion.decision import verdict_table
    from design.isolability import group_name

    masks, codes, groups = [], [], []
    for m, units in verdict_table(gains):
        masks.append(int(m))
        if len(units) == 1:
            codes.append(SENSOR_CODES.index(units[0]))
        else:
            name = group_name(units)
            if name not in groups:
                groups.append(name)
            codes.append(len(SENSOR_CODES) + groups.index(name))
    return masks, codes, tuple(groups)


def source_names(core) -> tuple[str, ...]:
    """Observer names; source code = index (``Core.observer_names``)."""
    return tuple(core.observer_names)


def _c(a, dtype=np.float64) -> np.ndarray:
    """A C-contiguous copy (never a view of the builders' memory)."""
    return np.array(a, dtype=dtype, order="C", copy=True)


def build_memory(gains, x0: np.ndarray | None, ftc: bool, decision, airframe=None, *,
                 ramp_s: float = 0.5, anchor_guard_s: float = 0.5,
                 anchor_window_s: float = 1.0,
                 history_s: float = 6.0, loc_tilt_deg: float = LOC_TILT_DEG,
                 loc_position_m: float = LOC_POSITION_M, detector=None) -> CoreMemory:
    """A fresh :class:`CoreMemory` for ``gains`` (nothing stepped yet).

    Parameters
    ----------
    gains : :class:`design.gains.Gains` (observers, tracker, trim, sample time).
    x0 : (12,) initial estimate (STATE_NAMES order, SI, ENU/FLU), or None: the first set's
        measurements (companion.kernels.bank_initialise).
    ftc : fault-tolerant control (the tracker follows the GOS observer of an isolated or
        invalid monitored sensor) on / off (always ``nominal``).
    decision : a calibrated :class:`companion.decision.FaultDecision` (thresholds and
        filter memory; it is copied, not advanced).
    airframe : default ``companion.control.airframe_of_gains(gains)`` (thrust limits,
        mixer, motor lag, whether saturation is ignored).
    ramp_s : bumpless FTC switch, the offset decays linearly over this time (s).
    anchor_guard_s : a dead-reckoned state is re-anchored to the nominal estimate this long
        before the episode onset (s).
    anchor_window_s : that nominal estimate is averaged over this long a window ending there
        (s; 0: the one sample): it carries the position channels' noise through T2 (on
        ``realistic`` 0.07 m of the 0.15 m), and the dead-reckoned state keeps the anchor's
        error for the whole fault.
    history_s : length of the estimate history kept for the re-anchoring (s).
    loc_tilt_deg, loc_position_m : loss-of-control bounds (:func:`core_step`).
    detector : a :class:`companion.detectors.DetectorSetup` (its ``decision`` is the one
        to pass as ``decision``), or None: the GOS bank decides.

    The bank and the tracker memories are laid out by their owners
    (:class:`companion.estimation.ObserverBank`, :class:`companion.control.Tracker`, via
    companion.kernels.bank_memory / tracker_memory), the decision filters by
    :class:`companion.decision.FaultDecision`; this copies them and adds the state machine's
    and the selector's slots.
    """
    from companion.control import Tracker, airframe_of_gains
    from companion.estimation import ObserverBank

    af = airframe if airframe is not None else airframe_of_gains(gains)
    bank = ObserverBank(gains, None if x0 is None else np.asarray(x0, dtype=float))
    trk = Tracker(gains, af)
    dec = decision
    names = tuple(bank.names)
    n_obs, ny = bank.n_obs, bank.n_y
    monitored = tuple(gains.monitored_sensors)
    if tuple(dec.sensors) != monitored:
        raise ValueError(f"decision sensors {dec.sensors} differ from the gains' monitored "
                         f"sensors {monitored}")
    for s in monitored:
        if s not in SENSOR_CODES:
            raise ValueError(f"monitored sensor {s!r} is not in SENSOR_CODES {SENSOR_CODES}")
    n = len(monitored)
    # observer j ignores sensor obs_sensor[j] (-1: nominal); sources are named by it
    obs_sensor = []
    ver_mask, ver_code, group_names = verdict_codes(gains)
    all_codes = SENSOR_CODES + group_names           # a group's safe observer: its code
    for name in names:
        code = next((i for i, s in enumerate(all_codes) if observer_name(s) == name), None)
        if code is None and name != observer_name(None):
            raise ValueError(f"observer {name!r} is not named after a sensor or a group")
        obs_sensor.append(-1 if code is None else code)
    # a group: its safe observer (every channel but the group's) when the design made one,
    # else -1 (FTC holds)
    sens_target = [names.index(observer_name(s))
                   if s in monitored and observer_name(s) in names else -1
                   for s in SENSOR_CODES] + [names.index(observer_name(gname))
                                             if observer_name(gname) in names else -1
                                             for gname in group_names]
    gos_rows = [int(r) for r in bank.gos_index]
    obs_gos = [gos_rows.index(j) if j in gos_rows else -1 for j in range(n_obs)]
    dr_idx = np.zeros((n_obs, N_STATE), dtype=np.int64)
    dr_n = np.zeros(n_obs, dtype=np.int64)
    for o in gains.observers:
        if o.dead_reckoned_states:
            j = names.index(o.name)
            idx = [STATE_INDEX[s] for s in o.dead_reckoned_states]
            dr_n[j] = len(idx)
            dr_idx[j, :len(idx)] = idx
    dt = float(gains.sample_time_s)
    n_hist = max(int(round(history_s / dt)), 1) if ftc else 0
    inc = np.asarray(dec.incidence, dtype=bool)
    dec_col = [sum(1 << j for j in range(n) if inc[j, k]) for k in range(n)]
    ints = np.zeros(_N_INTS, dtype=np.int64)
    fs = np.zeros(_N_FS)
    x0m = np.zeros(N_STATE)
    if x0 is not None:
        x0m[:] = bank._x0
        ints[I_HAS_X0] = 1
    ints[I_PEAK] = int(bank._peak)
    ints[I_SETTLED] = 1
    ints[I_FDI_STATE] = _NOMINAL
    ints[I_FDI_SENSOR] = -1
    ints[I_DEC_FLAGS] = dec._flags
    ints[I_RESTART] = _decision_mod._RESTART
    ints[I_WINDOW], ints[I_MEAN_WINDOW] = dec._window, dec._mean_window
    ints[I_STAT_ROW] = dec._stat_row
    ints[I_PERSIST] = dec.config.persistence_samples
    ints[I_STABLE_SAMPLES] = dec.config.stable_samples
    ints[I_LATCH] = int(dec.config.latch)
    ints[I_FTC] = int(bool(ftc))
    ints[I_RAMP_STEPS] = max(int(round(ramp_s / dt)), 0)
    ints[I_NOMINAL] = ints[I_SOURCE] = names.index(observer_name(None))
    ints[I_FRESH_TRACKER] = 1
    # the kernels' header slots, copied for the cache reason above
    ints[I_B_NOBS], ints[I_B_NY], ints[I_B_STATE], ints[I_B_XH] = B_NOBS, B_NY, B_STATE, B_XH
    ints[I_B_USES] = B_USES
    ints[I_T_XI], ints[I_T_NT], ints[I_T_NA] = T_XI, T_NT, T_NA
    fs[F_T0] = fs[F_EPISODE_ONSET] = np.nan
    fs[F_ALPHA], fs[F_ALPHA_MEAN] = dec._alpha, dec._alpha_mean
    fs[F_T_CONV], fs[F_CLEAR_TIME] = dec._t_conv, dec.config.clear_time_s
    fs[F_ANCHOR_GUARD] = float(anchor_guard_s)
    fs[F_ANCHOR_WINDOW] = float(anchor_window_s)
    if not 0.0 <= anchor_window_s <= history_s:
        raise ValueError(f"anchor_window_s must be in [0, history_s = {history_s}] s, got "
                         f"{anchor_window_s!r}")
    fs[F_LOC_TILT] = math.radians(loc_tilt_deg)
    fs[F_LOC_POS] = float(loc_position_m)
    fs[F_LOC_T] = fs[F_FALLBACK_T] = np.nan
    ints[I_N_SENSORS] = len(SENSOR_CODES)
    # What the plant accepts on the wire (plant_sim.physics.validate_command): [0, 1], or
    # any finite value when the airframe ignores saturation, clipped to the float32 range
    # of HIL_ACTUATOR_CONTROLS (a finite double beyond it cannot be packed).
    fs[F_WIRE_LO] = -_FLOAT32_MAX if af.ignore_saturation else 0.0
    fs[F_WIRE_HI] = _FLOAT32_MAX if af.ignore_saturation else 1.0
    fs[F_FMAX] = float(af.thrust_max_per_motor_N)
    # Motor lag of core_propagate: exp(-dt/tau) per tick and the tick-average factor.
    tau = float(af.motor_time_constant_s)
    ints[I_LAG] = int(tau > 0)
    fs[F_LAG_A] = math.exp(-dt / tau) if tau > 0 else np.nan
    fs[F_LAG_AVG] = tau / dt * (1.0 - math.exp(-dt / tau)) if tau > 0 else 0.0
    alloc, mixer = _c(trk.alloc), _c(trk.mixer)
    u0 = _c(gains.trim_input)
    F_hover = np.empty(N_INPUT)
    matvec_into(alloc, u0, F_hover)           # allocation F = M^-1 u0
    cmd = np.zeros((_N_CMD, N_INPUT))
    cmd[_C_HOVER_U] = u0                      # the command before the tracker's first step
    cmd[_C_HOVER_MOTORS] = F_hover / fs[F_FMAX]
    n_sens = len(SENSOR_CODES)
    det = _detector_arrays(detector, x0, ny, n)
    ints[I_DETECTOR] = det.pop("code")
    ints[I_DET_N] = det.pop("n_of")
    gate = np.zeros((G_ROWS, ny))
    gate[G_SINCE] = gate[G_HSINCE] = gate[G_HEND] = np.nan
    if dec.gates:
        if len(dec.gates) != ny:
            raise ValueError(f"{len(dec.gates)} gates for {ny} channels")
        sig = np.asarray(dec.gate_noise_std, dtype=float)
        gate[G_INV_SIGMA] = np.where(sig > 0, 1.0 / np.where(sig > 0, sig, 1.0), 0.0)
        gate[G_LIMIT] = dec.gates
        # z has two sources (GNSS z, baro) and is not gated at the calibrated gate (a fault
        # on one source pulls the prediction towards it, and the gate would then hold out
        # the good one) but at ``far_gate_sigmas``: a sample that far out is no sensor
        # reading (a pressure scaled by 1.1 puts the baro 850 m below home, and took the
        # nominal estimate, and the vehicle, with it), and at its first sample the
        # prediction has not been pulled yet.  Not psi: an angle is at most pi off, and a
        # stuck magnetometer in a yaw turn, gated that way, ended in a loss of control
        # (realistic, seed 1).
        far = float(dec.config.far_gate_sigmas)
        for c, ch in enumerate(gains.channels):
            if gate[G_LIMIT, c] <= 0.0 and far > 0.0 and sig[c] > 0.0 and ch["state"] == "z":
                gate[G_LIMIT, c] = far
        if dec.config.isolation_hold and dec.holds:
            gate[G_HOLD] = dec.holds
    fs[F_HOLD_BACKOFF] = float(dec.config.hold_backoff_s)
    fs[F_HOLD_EXIT] = float(dec.config.hold_exit_s)
    fs[F_GATE_HOLD] = float(dec.config.gate_hold_s)
    unit_of = {c.name: c.sensor for c in _CHANNELS}
    gate_units = [sum(1 << c for c, name in enumerate(gains.channel_names)
                      if unit_of[name] in code.split("|")) for code in all_codes]
    fs[F_GATE_EXIT] = float(dec.config.clear_ratio)
    # a run ends after one filter time constant back inside (an oscillating fault, whose
    # zero crossings are brief, is one run)
    ints[I_GATE_EXIT_N] = max(int(round(dec.config.tau_s / dt)), 1)
    fs[F_GATE_OVER_T] = np.nan
    fs[F_GATE_TAU] = float(dec.config.tau_s)
    # a gated run this long could have fired a residual: its end restarts the decision
    fs[F_GATE_MIN] = dec.config.persistence_samples * dt
    return CoreMemory(
        bank_f=_c(bank._fmem), bank_i=_c(bank._imem, np.int64),
        bank_out=np.zeros(n_obs * (N_STATE + ny + 2)), x0=x0m,
        gos=_c(bank.gos_index, np.int64), gos_r=np.zeros((n, ny)), gos_norm=np.zeros(n),
        dec_res=_c(dec._res), dec_chan=_c(dec._chan), dec_thr=_c(dec.thresholds),
        dec_low=_c(dec._low), dec_col=_c(dec_col, np.int64),
        ver_mask=_c(ver_mask, np.int64), ver_code=_c(ver_code, np.int64),
        obs_gos=_c(obs_gos, np.int64),
        dec_kf=np.full((3, n), np.nan), dec_ki=np.zeros((2, n), dtype=np.int64),
        mon_code=_c([SENSOR_CODES.index(s) for s in monitored], np.int64),
        inv_order=np.full(n_sens, -1, dtype=np.int64),
        inv_scratch=np.zeros(n_sens, dtype=np.int64),
        sens_target=_c(sens_target, np.int64), obs_sensor=_c(obs_sensor, np.int64),
        dr_idx=dr_idx, dr_n=dr_n, hist_t=np.full(n_hist, -np.inf),
        hist_x=np.zeros((n_hist, n_obs, N_STATE)),
        sel_x=np.zeros((4, N_STATE)), trk_f=_c(trk._fmem), trk_i=_c(trk._imem, np.int64),
        trk_out=np.zeros(4 * N_INPUT + trk.nt),
        alloc=alloc, mixer=mixer, u0=u0, F_lag=F_hover.copy(),
        cmd=cmd, ints=ints, fs=fs, **det, gate=gate, y_sub=np.zeros(ny),
        gate_units=_c(gate_units, np.int64), **_drift_arrays(gains, dec.config, bank),
        inv_t=np.full(n_sens, -np.inf))


def _drift_arrays(gains, config, bank) -> dict:
    """The drift test's arrays (companion.drift_test.drift_memory) for the GOS observers."""
    by_name = {o.name: o for o in gains.observers}
    chans = [tuple(by_name[bank.names[int(r)]].channels) for r in bank.gos_index]
    f, c, k, t = drift_memory(gains, tuple(config.drift_channels), float(config.drift_tau_s),
                           float(config.drift_tau_mean_s), float(config.drift_sigmas), chans,
                           float(config.drift_disturbance_factor),
                           float(config.drift_mag_inclination_deg))
    return {"drift_f": f, "drift_c": c, "drift_k": k, "drift_t": t}


def _detector_arrays(detector, x0: np.ndarray | None, ny: int, n_gos: int) -> dict:
    """The ``det_*`` arrays of :class:`CoreMemory` (and ``code``, ``n_of``) for a
    :class:`companion.detectors.DetectorSetup` (None or gos: placeholders)."""
    from companion.estimation import ObserverBank

    one_f, one_i = np.zeros(1), np.zeros(1, dtype=np.int64)
    out = dict(code=DET_GOS, n_of=1, det_f=one_f, det_i=one_i.copy(), det_out=one_f.copy(),
               det_gos=np.zeros(0, dtype=np.int64), det_p=np.zeros((3, ny)),
               det_c=np.full((3, ny), -1, dtype=np.int64), det_s=np.zeros((2, ny)),
               det_w=np.zeros((1, 3), dtype=np.int64), det_y=np.zeros(ny))
    if detector is None or detector.code == DET_GOS:
        return out
    kal = detector.kalman
    bank = ObserverBank(kal, None if x0 is None else np.asarray(x0, dtype=float))
    if bank.n_y != ny:
        raise ValueError(f"the Kalman bank has {bank.n_y} channels, the GOS bank {ny}")
    n_obs = bank.n_obs
    out.update(code=int(detector.code), det_f=_c(bank._fmem), det_i=_c(bank._imem, np.int64),
               det_out=np.zeros(n_obs * (N_STATE + ny + 2)),
               det_gos=_c(bank.gos_index, np.int64))
    if detector.code == DET_KF_BANK:
        if len(bank.gos_index) != n_gos or int(bank._peak) != 1:
            raise ValueError("the Kalman bank must have the GOS bank's residuals (peak norm)")
    else:
        m = int(detector.window) if detector.code == DET_GATES else 1
        out.update(n_of=int(detector.n_of), det_p=_c(detector.params),
                   det_c=_c(detector.chan, np.int64),
                   det_w=np.zeros((max(n_gos, 1), m + 2), dtype=np.int64))
    return out


def copy_memory(mem: CoreMemory) -> CoreMemory:
    """An independent copy of ``mem`` (every array copied)."""
    return CoreMemory(*(a.copy() for a in mem))


def fresh(mem: CoreMemory) -> bool:
    """True when ``mem`` has not stepped yet (as :func:`build_memory` made it)."""
    return mem.ints[I_BANK_INIT] == 0 and mem.ints[I_FRESH_TRACKER] == 1 \
        and mem.ints[I_HAS_OUTPUT] == 0 and math.isnan(mem.fs[F_T0])


def core_memory(core) -> CoreMemory:
    """A copy of a freshly built (or reset) :class:`companion.app.Core`'s memory.

    For the in-process engine (tools.fastloop), which steps the copy in its compiled loop;
    the Core itself is left untouched.  Raises ValueError if the Core has already stepped.
    """
    if not fresh(core.mem):
        raise ValueError("core_memory needs a freshly built or reset Core (it has stepped)")
    return copy_memory(core.mem)


# =========================================================================== bank
@_no_refcount
def _wrap(a: float) -> float:
    """a (rad) into [-pi, pi) (as design.conventions.wrap_pi, float modulo)."""
    return (a + _PI) % _TWO_PI - _PI


@_no_refcount
def _bank_initialise(y: np.ndarray, valid: np.ndarray, mem: CoreMemory) -> None:
    """ObserverBank._initialise (companion.kernels.bank_initialise): xhat_j = x0 (first set).

    Without an initial estimate, x0 is the mean of the valid channels of each state,
    written into mem.x0.
    """
    ints = mem.ints
    bank_initialise(y, valid, mem.x0, ints[I_HAS_X0] != 0, mem.bank_f, mem.bank_i)
    ints[I_HAS_X0] = 1
    ints[I_BANK_INIT] = 1


# =========================================================================== decision
@_no_refcount
def _set_invalid(t_s: float, mask: int, mem: CoreMemory) -> None:
    """Mark / clear the invalid sensors (``mask``: bit i <=> SENSOR_CODES[i]) at sensor time
    ``t_s`` (each marked sensor's ``mem.inv_t``).

    The marked ones keep their marking order;
    newly invalid ones are appended in code order.
    """
    ints, order, scratch = mem.ints, mem.inv_order, mem.inv_scratch
    for i in range(mem.inv_t.shape[0]):
        if (mask >> i) & 1:
            mem.inv_t[i] = t_s
    n_old = ints[I_N_INVALID]
    n = 0
    seen = 0
    for i in range(n_old):                    # cleared: dropped, the others keep their order
        s = order[i]
        if (mask >> s) & 1:
            scratch[n] = s
            n += 1
            seen |= 1 << s
    for s in range(order.shape[0]):           # newly marked: appended
        if (mask >> s) & 1 and not (seen >> s) & 1:
            scratch[n] = s
            n += 1
    for i in range(n):
        order[i] = scratch[i]
    for i in range(n, order.shape[0]):
        order[i] = -1
    ints[I_N_INVALID] = n


@_no_refcount
def _step_residuals(t_s: float, mem: CoreMemory) -> None:
    """Per residual: persistence, hysteresis, onset back-tracking (see :func:`decide`)."""
    ints, fs, kf, ki = mem.ints, mem.fs, mem.dec_kf, mem.dec_ki
    stats = mem.dec_res[ints[I_STAT_ROW]]
    n_fire, t_clear, latch = ints[I_PERSIST], fs[F_CLEAR_TIME], ints[I_LATCH] != 0
    for k in range(stats.shape[0]):
        s, thr, low = stats[k], mem.dec_thr[k], mem.dec_low[k]
        if s <= low:
            kf[_K_RISE, k] = np.nan
        elif math.isnan(kf[_K_RISE, k]):
            kf[_K_RISE, k] = t_s
        if ki[_K_FIRED, k] == 0:
            ki[_K_ABOVE, k] = ki[_K_ABOVE, k] + 1 if s > thr else 0
            if ki[_K_ABOVE, k] >= n_fire:
                ki[_K_FIRED, k] = 1
                ints[I_FIRED_MASK] |= 1 << k
                kf[_K_BELOW, k] = np.nan
                rise = kf[_K_RISE, k]
                kf[_K_ONSET, k] = rise if not math.isnan(rise) else t_s
        elif not latch:
            if s < low:
                if math.isnan(kf[_K_BELOW, k]):
                    kf[_K_BELOW, k] = t_s
                elif t_s - kf[_K_BELOW, k] >= t_clear:
                    ki[_K_FIRED, k] = 0
                    ints[I_FIRED_MASK] &= ~(1 << k)
                    ki[_K_ABOVE, k] = 0
                    kf[_K_ONSET, k] = np.nan
            else:
                kf[_K_BELOW, k] = np.nan


@_no_refcount
def _evaluate_pattern(mem: CoreMemory) -> None:
    """The residual state machine of :func:`decide` (patterns: bit masks over residuals)."""
    ints, fs, kf = mem.ints, mem.fs, mem.dec_kf
    fired, old = ints[I_FIRED_MASK], ints[I_PATTERN_MASK]
    if fired == old:
        ints[I_STABLE] += 1
    else:
        # alarms ending never change an episode's verdict; only new alarms do
        ints[I_SHRINKING] = 0 if (fired & ~old) != 0 else 1
        ints[I_PATTERN_MASK] = fired
        ints[I_STABLE] = 1
    pattern = ints[I_PATTERN_MASK]
    if pattern == 0:
        ints[I_FDI_STATE], ints[I_FDI_SENSOR] = _NOMINAL, -1
        fs[F_EPISODE_ONSET] = np.nan
        ints[I_SHRINKING] = 0
        ints[I_EP_ISOLATED] = 0
        return
    state = ints[I_FDI_STATE]
    if ints[I_SHRINKING] != 0 and (state == _ISOLATED or state == _AMBIGUOUS):
        return
    first = np.nan                            # min() of the fired residuals' onsets
    for k in range(mem.dec_col.shape[0]):
        o = kf[_K_ONSET, k]
        if (pattern >> k) & 1 and not math.isnan(o):
            if math.isnan(first) or o < first:
                first = o
    if not math.isnan(first):
        ep = fs[F_EPISODE_ONSET]
        fs[F_EPISODE_ONSET] = first if math.isnan(ep) else (first if first < ep else ep)
    v_iso = ints[I_FDI_SENSOR]
    if state == _ISOLATED and v_iso >= 0 and (pattern & ~mem.ver_mask[v_iso]) == 0:
        return                                # a fault fading (or re-growing) in its signature
    if ints[I_STABLE] < ints[I_STABLE_SAMPLES]:
        ints[I_FDI_STATE], ints[I_FDI_SENSOR] = _DETECTED, -1
        return
    hit, n_hit = -1, 0                        # the verdict row of the pattern (unit or group)
    for v in range(mem.ver_mask.shape[0]):
        if mem.ver_mask[v] == pattern:
            hit = v
            n_hit += 1
    every = (1 << mem.dec_col.shape[0]) - 1
    if n_hit == 1 and not (pattern == every and ints[I_EP_ISOLATED] != 0):
        ints[I_FDI_STATE], ints[I_FDI_SENSOR] = _ISOLATED, hit
        ints[I_EP_ISOLATED] = 1
    else:
        ints[I_FDI_STATE], ints[I_FDI_SENSOR] = _AMBIGUOUS, -1


@_no_refcount
def _detector_slots(mem: CoreMemory) -> int:
    """The alarmed units A (``ints[I_DET_ALARM]``) as GOS residual statistics: slot k is
    1 when A is not empty and k is not in A (the pattern AND of col_j over A), else 0;
    returns the bit mask of the slots above their lower threshold (as _decision_step)."""
    alarm = mem.ints[I_DET_ALARM]
    stats = mem.dec_res[mem.ints[I_STAT_ROW]]
    up = 0
    for k in range(stats.shape[0]):
        s = 1.0 if alarm != 0 and ((alarm >> k) & 1) == 0 else 0.0
        stats[k] = s
        if not s <= mem.dec_low[k]:
            up |= 1 << k
    return up


@_no_refcount
def _detector_correct(t_s: float, y: np.ndarray, valid: np.ndarray, mem: CoreMemory) -> None:
    """The alternative detector's correction of one set (``ints[I_DETECTOR]``).

    kf-bank: the Kalman bank corrected with the set, its normalised innovations replace
    the GOS residuals the decision filters read (``gos_r``, ``gos_norm``).  ekf-gates,
    cusum: companion.kernels.detector_step on the nominal filter's prior (gating after the
    decision's convergence window), the alarmed units into ``ints[I_DET_ALARM]``, then
    the filter corrected with the measurement it returns (rejected channels kept out).
    """
    ints, det = mem.ints, mem.ints[I_DETECTOR]
    if ints[I_DET_INIT] == 0:
        bank_initialise(y, valid, mem.x0, True, mem.det_f, mem.det_i)
        ints[I_DET_INIT] = 1
    if det == DET_KF_BANK:
        bank_correct(y, valid, mem.det_f, mem.det_i, mem.det_out)
        bi = mem.det_i
        n_obs, ny = bi[ints[I_B_NOBS]], bi[ints[I_B_NY]]
        o_r = n_obs * _NS
        o_norm = o_r + n_obs * ny + n_obs
        for k in range(mem.det_gos.shape[0]):
            row = mem.det_gos[k]
            for c in range(ny):
                mem.gos_r[k, c] = mem.det_out[o_r + row * ny + c]
            mem.gos_norm[k] = mem.det_out[o_norm + row]
        return
    t0 = mem.fs[F_T0]
    gating = (not math.isnan(t0)) and t_s - t0 >= mem.fs[F_T_CONV]
    ints[I_DET_ALARM] = detector_step(y, valid, mem.det_f[:_NS], mem.det_p, mem.det_c,
                                      mem.det_s, mem.det_w, det, ints[I_DET_N], gating,
                                      mem.det_y)
    bank_correct(mem.det_y, valid, mem.det_f, mem.det_i, mem.det_out)


@_no_refcount
def _fold_drift(mem: CoreMemory) -> int:
    """The drift test into the GOS statistics (companion.drift_test): s_k = max(s_k,
    q_k^2 T_k), q_k the largest statistic of the pairs residual k includes.  Squared, so
    that it fires at q > 1 as before but its fault-free level (q about 0.2-0.6: |m| of one
    to three of the 5.5 standard deviations) stays below the lower threshold (0.5 T: clear
    at q < 0.71) and cannot hold an alarm that the other parts have let go.  Every pair
    restarts instead while a fault is isolated and another part's statistic is over its
    threshold (they hold that fault).  Returns the bit mask of the residuals the drift part
    puts above their lower threshold."""
    stats = mem.dec_res[mem.ints[I_STAT_ROW]]
    f = mem.drift_f
    if mem.ints[I_FDI_STATE] == _ISOLATED:
        for k in range(stats.shape[0]):
            if stats[k] > mem.dec_thr[k]:
                # the other parts see the isolated fault: they hold it and clear it; the
                # slow memory of it would outlive it (a sinusoid leaves the mean high)
                for i in range(f.shape[1]):
                    drift_restart(i, f, mem.drift_c)
                return 0
    up = 0
    for k in range(stats.shape[0]):
        mask = mem.drift_k[k]
        q = 0.0
        for i in range(f.shape[1]):
            if (mask >> i) & 1 and f[D_Q, i] > q:
                q = f[D_Q, i]
        s = q * q * mem.dec_thr[k]
        if s > stats[k]:
            stats[k] = s
            if s > mem.dec_low[k]:
                up |= 1 << k
    return up


@_no_refcount
def _decision_update(t_s: float, mem: CoreMemory) -> None:
    """Filters, then the residual state machine, on this step's GOS residuals
    (mem.gos_r, mem.gos_norm): see :func:`decide`."""
    ints, fs = mem.ints, mem.fs
    if math.isnan(fs[F_T0]):
        fs[F_T0] = t_s
    flags = ints[I_DEC_FLAGS]
    converged = t_s - fs[F_T0] >= fs[F_T_CONV]
    if converged and ints[I_CONVERGED] == 0:
        # the end of the convergence window: the kernel restarts both filters
        ints[I_CONVERGED] = 1
        flags |= ints[I_RESTART]
    det = ints[I_DETECTOR]
    glitch_over = converged and ints[I_GATE_END] != 0
    ints[I_GATE_END] = 0
    if glitch_over and det != DET_GATES and det != DET_CUSUM:
        flags |= ints[I_RESTART]
        if det == DET_GOS:
            # the drift test's pairs too: re-anchored on samples back inside, not on the
            # faulty ones they may have tracked (the jump back would read as a new fault)
            for i in range(mem.drift_f.shape[1]):
                drift_restart(i, mem.drift_f, mem.drift_c)
    if det == DET_GATES or det == DET_CUSUM:
        up = _detector_slots(mem)
    else:
        up = _decision_step(mem.gos_r, mem.gos_norm, mem.dec_res, mem.dec_chan, fs[F_ALPHA],
                            fs[F_ALPHA_MEAN], ints[I_WINDOW], ints[I_MEAN_WINDOW], flags)
        if det == DET_GOS:                    # the drift test is the GOS bank's (core_step)
            up |= _fold_drift(mem)
    if glitch_over:
        fs[F_GATE_OVER_T] = t_s
    if t_s - fs[F_GATE_OVER_T] <= fs[F_GATE_TAU]:
        # A gated run ended inside the gate: the outliers never reached the estimates, so
        # the evidence ended with them.  The filters restarted above (both from zero); a
        # fired residual below its lower threshold within one filter time constant of that
        # clears at once.
        stats = mem.dec_res[ints[I_STAT_ROW]]
        for k in range(stats.shape[0]):
            if mem.dec_ki[_K_FIRED, k] != 0 and stats[k] <= mem.dec_low[k]:
                mem.dec_kf[_K_BELOW, k] = t_s - fs[F_CLEAR_TIME]
                ints[I_SETTLED] = 0
    if converged and (up != ints[I_FIRED_MASK] or ints[I_SETTLED] == 0):
        _step_residuals(t_s, mem)
        ints[I_SETTLED] = 1 if up == ints[I_FIRED_MASK] else 0
    fired = ints[I_FIRED_MASK]
    state = ints[I_FDI_STATE]
    if fired == ints[I_PATTERN_MASK] and (fired == 0 or state == _ISOLATED
                                          or state == _AMBIGUOUS):
        ints[I_STABLE] += 1                   # a settled verdict: only count the set
    else:
        _evaluate_pattern(mem)


@_no_refcount
def decide(t_s: float, invalid_mask: int, mem: CoreMemory, codes: np.ndarray) -> None:
    """The fault decision of one measurement set: codes[0] = state, codes[1] = sensor.

    Input: this step's GOS residual vectors ``mem.gos_r`` (n_gos, n_y) and norms
    ``mem.gos_norm`` (n_gos,) (dimensionless, channel-noise sigmas), residual k from the
    observer that ignores monitored sensor k; ``invalid_mask`` (bit i: SENSOR_CODES[i] has
    had no valid channel for the sensor timeout); ``mem.ints[I_LINK_LOST]`` (set by the I/O
    shell).  Filters: companion.decision._decision_step gives the statistic s_k.  With
    ``--detector kf-bank`` the residuals are the Kalman bank's normalised innovations; with
    ekf-gates / cusum s_k is 1 when some unit but k is alarmed and k is not
    (:func:`_detector_slots`), instead of the filters.

    Per residual k (:func:`_step_residuals`), only after the convergence window
    ``t - t0 >= t_conv`` (t0 = the first set's time)::

        fires  after ``persistence`` consecutive sets with s_k > T_k
                 (onset_k = first set of the rise with s_k > low_k, back-tracked)
        clears after s_k < low_k = clear_ratio T_k for ``clear_time`` s without
                 interruption (never with ``latch``); at once when a gated run of at
                 least ``persistence`` sets has ended inside its gate (the outliers never
                 reached the estimates: both filters restart, as at the end of the
                 convergence window, and a fired residual below low_k within ``tau`` s
                 of that clears)

    The residual state machine (:func:`_evaluate_pattern`) on the pattern P (bit mask of
    the fired residuals) and the verdict table's patterns col_v (``mem.ver_mask``, from
    the design's isolability analysis: the signature of a fault on one failure unit, or
    the common signature of a group of units that cannot be told apart; for a monitored
    unit k, every residual but k's):

    ==========  ==========================================  ===========================
    from        condition (first that applies)               to
    ==========  ==========================================  ===========================
    any         P = 0                                         nominal
    isolated,   P lost residuals only (no new bit since the   unchanged (an episode's
    ambiguous   last change)                                  verdict holds as it fades)
    isolated v  P a subset of col_v                           isolated v
    any         P changed less than ``stable`` sets ago       detected
    any         P stable, P = col_v for exactly one v         isolated v (but every
                                                              residual after an isolation
                                                              in the same episode:
                                                              ambiguous)
    any         P stable, no column equal                     ambiguous
    ==========  ==========================================  ===========================

    Every residual firing is the signature of the units without an observer of their own,
    but also what a second fault or a large model mismatch (a vehicle thrown by a fault
    FTC did not catch) looks like: it names that group only as an episode's first verdict.

    The published state (written to codes), first that applies: ``link-lost`` (sensor -1),
    ``loss-of-control`` (latched by :func:`core_step`, sensor -1), ``sensor-invalid`` (the
    first-marked invalid sensor; newly invalid sensors are marked in code order), the
    residual state above (sensor = ``ver_code[v]`` when isolated: the SENSOR_CODES index of
    the unit, or ``len(SENSOR_CODES) + g`` for group g of :func:`verdict_codes`; else -1).
    The residual logic runs underneath the overrides.
    """
    ints = mem.ints
    _set_invalid(t_s, invalid_mask, mem)
    _decision_update(t_s, mem)
    if ints[I_LINK_LOST] != 0:
        codes[0], codes[1] = _LINK_LOST, -1
    elif ints[I_LOC] != 0:
        codes[0], codes[1] = _LOSS_OF_CONTROL, -1
    elif ints[I_N_INVALID] > 0:
        codes[0], codes[1] = _SENSOR_INVALID, mem.inv_order[0]
    else:
        codes[0] = ints[I_FDI_STATE]
        v = ints[I_FDI_SENSOR]
        codes[1] = mem.ver_code[v] if v >= 0 else -1


# =========================================================================== selector
@_no_refcount
def _reanchor(j: int, t_anchor: float, mem: CoreMemory) -> None:
    """Shift observer j's dead-reckoned states s by ``delta_s = mean(xhat_nom,s - xhat_j,s)``
    over the history rows in ``[t_anchor - F_ANCHOR_WINDOW, t_anchor]`` (s), or, with none
    there, at the row latest at or before ``t_anchor`` (the oldest kept if none).

    Averaging the difference (j dead-reckons s smoothly, the nominal measures it through the
    noisy channel) takes the channel noise out of the anchor; psi differences are wrapped
    near the first one (no branch mixing)."""
    ht, hx = mem.hist_t, mem.hist_x
    size = ht.shape[0]
    any_finite = False
    for i in range(size):
        if math.isfinite(ht[i]):
            any_finite = True
    if not any_finite:
        return
    row = -1                                  # the first latest sample at or before t_anchor
    for i in range(size):                     # (unfilled -inf slots count, as in numpy)
        if ht[i] <= t_anchor and (row < 0 or ht[i] > ht[row]):
            row = i
    if row < 0:                               # older than the history: the oldest kept
        best = math.inf
        for i in range(size):
            v = ht[i] if math.isfinite(ht[i]) else math.inf
            if row < 0 or v < best:
                row, best = i, v
    nom = mem.ints[I_NOMINAL]
    delta = mem.sel_x[_X_DELTA]
    for s in range(_NS):
        delta[s] = 0.0
    t_lo = t_anchor - mem.fs[F_ANCHOR_WINDOW]
    for q in range(mem.dr_n[j]):
        s = mem.dr_idx[j, q]
        first = hx[row, nom, s] - hx[row, j, s]
        acc, n = 0.0, 0
        for i in range(size):
            if math.isfinite(ht[i]) and t_lo <= ht[i] and ht[i] <= t_anchor:
                d = hx[i, nom, s] - hx[i, j, s]
                if s == _IPSI:
                    d = first + _wrap(d - first)
                acc += d
                n += 1
        delta[s] = acc / n if n > 0 else first
    bf, bi = mem.bank_f, mem.bank_i
    o_xh = bi[mem.ints[I_B_XH]]
    for s in range(_NS):
        bf[j * _NS + s] += delta[s]
        x = mem.bank_out[j * _NS + s] + delta[s]
        mem.bank_out[j * _NS + s] = x
        bf[o_xh + j * _NS + s] = x


@_no_refcount
def select(t_s: float, state: int, sensor: int, mem: CoreMemory) -> None:
    """The FTC selector: the estimate fed to the tracker, into ``mem.sel_x[_X_FEED]`` (12,).

    Target observer (``ints[I_SOURCE]`` becomes it): FTC off -> nominal; ``isolated`` or
    ``sensor-invalid`` on a monitored sensor s with an observer ``no_<s>`` -> that observer,
    but only once that observer's own GOS residual is quiet (not fired, statistic not
    above its threshold); ``isolated`` on a group g with a safe observer ``no_<g>`` (every
    channel but the group's; not a GOS residual, so no residual of its own to check) ->
    that observer; ``nominal`` -> nominal; otherwise (detected, ambiguous, a group without
    a safe observer, link-lost, loss-of-control) the current source.  Consistency after the switch: when
    the selected observer's own residual fires while some other residual is quiet, the
    selector falls back to the nominal observer and stays there until the verdict is
    ``nominal`` again (``ints[I_FALLBACK]``; counted in ``ints[I_FALLBACKS]``, the last at
    ``fs[F_FALLBACK_T]``); when every residual fires it holds the selected observer.
    On a switch to observer j:

    * re-anchoring: its dead-reckoned states (``dr_idx[j]``, which no channel of j
      measures) take the nominal estimate of ``anchor_guard`` s before the episode onset
      (from the estimate history ``hist_*``) plus j's own motion since:
      ``z_j += delta``, ``xhat_j += delta``, ``delta = mean(xhat_nom - xhat_j)`` over the
      history rows of the ``anchor_window`` s up to that time (:func:`_reanchor`);
    * bumpless: ``offset = fed_before - xhat_j`` (psi wrapped to [-pi, pi)), then the fed
      estimate is ``xhat_source + (left / ramp_steps) offset``, ``left`` counting down from
      ``ramp_steps`` to 1 (one set each).
    """
    ints, fs = mem.ints, mem.fs
    source = ints[I_SOURCE]
    nominal = ints[I_NOMINAL]
    fired = ints[I_FIRED_MASK]
    stats = mem.dec_res[ints[I_STAT_ROW]]
    if state == _NOMINAL:
        ints[I_FALLBACK] = 0                  # a new episode may switch again
    if ints[I_FTC] == 0:
        new = nominal
    elif ints[I_FALLBACK] != 0:
        new = nominal                         # fell back in this episode: stay there
    elif (state == _ISOLATED or state == _SENSOR_INVALID) and sensor >= 0 \
            and mem.sens_target[sensor] >= 0:
        new = mem.sens_target[sensor]
        k = mem.obs_gos[new]
        if new != source and k >= 0 and (((fired >> k) & 1) != 0
                                         or not stats[k] <= mem.dec_thr[k]):
            new = source                      # its own residual is not quiet: not yet
    elif state == _NOMINAL:
        new = nominal
    else:
        new = source                          # detected / ambiguous / group / lost: hold
    # after the switch: the selected observer's own residual must stay quiet, or back to
    # the nominal observer (reported: ints[I_FALLBACKS], fs[F_FALLBACK_T]) -- unless every
    # residual fires: that says nothing against the selected observer in particular (a
    # vehicle shaken by the fault's first samples breaks the hover model of all of them),
    # while the nominal one still reads the isolated unit's channels
    k = mem.obs_gos[new]
    every = (1 << mem.dec_col.shape[0]) - 1
    if ints[I_FTC] != 0 and new != nominal and k >= 0 and ((fired >> k) & 1) != 0 \
            and fired != every:
        new = nominal
        ints[I_FALLBACK] = 1
        ints[I_FALLBACKS] += 1
        fs[F_FALLBACK_T] = t_s
    xhat = mem.bank_out
    out, off = mem.sel_x[_X_OUTPUT], mem.sel_x[_X_OFFSET]
    if new != source:
        # the episode onset unless the residual verdict is nominal
        onset = fs[F_EPISODE_ONSET] if ints[I_FDI_STATE] != _NOMINAL else np.nan
        t_anchor = (t_s if math.isnan(onset) else onset) - fs[F_ANCHOR_GUARD]
        if mem.dr_n[new] > 0:
            _reanchor(new, t_anchor, mem)
        if ints[I_HAS_OUTPUT] != 0 and ints[I_RAMP_STEPS] > 0:
            for s in range(_NS):
                off[s] = out[s] - xhat[new * _NS + s]
            off[_IPSI] = _wrap(off[_IPSI])
            # an isolated unit that was valid over the anchor's window: no ramp on the
            # re-anchored states, their difference is what it put into the estimate fed so
            # far, which the ramp would keep feeding (a sensor-invalid unit put nothing in,
            # and one invalid in the window leaves the anchor no better than the
            # observer's own dead reckoning: the ramp smooths those switches)
            if state == _ISOLATED and 0 <= sensor < mem.inv_t.shape[0] \
                    and mem.inv_t[sensor] < t_anchor - fs[F_ANCHOR_WINDOW]:
                for q in range(mem.dr_n[new]):
                    off[mem.dr_idx[new, q]] = 0.0
            ints[I_LEFT] = ints[I_RAMP_STEPS]
        ints[I_SOURCE] = source = new
        ints[I_SWITCHES] += 1
    size = mem.hist_t.shape[0]
    if size > 0:
        pos = ints[I_HIST_POS]
        mem.hist_t[pos] = t_s
        n_obs = mem.hist_x.shape[1]
        for j in range(n_obs):
            for s in range(_NS):
                mem.hist_x[pos, j, s] = xhat[j * _NS + s]
        ints[I_HIST_POS] = (pos + 1) % size
    for s in range(_NS):
        out[s] = xhat[source * _NS + s]
    left = ints[I_LEFT]
    if left > 0:
        c = left / ints[I_RAMP_STEPS]
        for s in range(_NS):
            out[s] += c * off[s]
        ints[I_LEFT] = left - 1
    ints[I_HAS_OUTPUT] = 1
    feed = mem.sel_x[_X_FEED]
    for s in range(_NS):
        feed[s] = out[s]


# =========================================================================== tracker, wire
@_no_refcount
def _tracker_reset(x: np.ndarray, mem: CoreMemory) -> None:
    """Tracker.reset(x) (companion.kernels.tracker_reset), no previous command."""
    tracker_reset(x, mem.trk_f, mem.trk_i)
    mem.ints[I_HAS_LAST] = 0


# =========================================================================== the step
@_no_refcount
def _loss_of_control(t_s: float, reference: np.ndarray, mem: CoreMemory) -> None:
    """Latch ``loss-of-control`` (ints[I_LOC], at fs[F_LOC_T]) when the nominal estimate
    tilts beyond fs[F_LOC_TILT] (rad, acos(cos theta cos phi)), its position is more than
    fs[F_LOC_POS] (m) from a finite reference on an axis, or it is not finite."""
    o = mem.ints[I_NOMINAL] * _NS
    xh = mem.bank_out
    lost = False
    for s in range(_NS):
        if not math.isfinite(xh[o + s]):
            lost = True
    if not lost:
        c = math.cos(xh[o + _ITHETA]) * math.cos(xh[o + _IPHI])
        c = 1.0 if c > 1.0 else (-1.0 if c < -1.0 else c)
        if math.acos(c) > mem.fs[F_LOC_TILT]:
            lost = True
        for a in range(3):
            r = reference[a]
            if math.isfinite(r) and abs(xh[o + a] - r) > mem.fs[F_LOC_POS]:
                lost = True
    if lost:
        mem.ints[I_LOC] = 1
        mem.fs[F_LOC_T] = t_s


@_no_refcount
def _held_channels(unit_mask: int, source: int, mem: CoreMemory) -> int:
    """The channels of ``unit_mask`` (an isolated unit's) that observer ``source`` does
    not use: bank_gate holds them out of every observer while the isolation lasts, on
    ``source``'s prediction, which the fault cannot have reached.  (Before FTC has
    switched to the unit's observer the source still reads them: nothing is held.)"""
    bi = mem.bank_i
    ny = bi[mem.ints[I_B_NY]]
    o = bi[mem.ints[I_B_USES]] + source * ny
    hold = 0
    for c in range(ny):
        if (unit_mask >> c) & 1 and bi[o + c] == 0:
            hold |= 1 << c
    return hold


@_no_refcount
def core_step(t_s: float, y: np.ndarray, valid: np.ndarray, reference: np.ndarray,
              invalid_mask: int, mem: CoreMemory, motors: np.ndarray,
              xhat_source: np.ndarray, codes: np.ndarray) -> None:
    """One measurement set on ``mem``: bank correction, decision, FTC, tracker, wire clamp
    (with an alternative detector, its correction before the decision: _detector_correct).

    Parameters
    ----------
    t_s : sensor time of the measurement set (s, finite).
    y : (14,) measurements, channel order, SI, ENU/FLU (yaw any branch; non-finite allowed).
    valid : (14,) bool, channel received this step.
    reference : (4,) x, y, z (m, ENU), psi (rad).
    invalid_mask : bit i set <=> SENSOR_CODES[i] in MeasurementSet.invalid_sensors.
    mem : :func:`build_memory`; updated in place.
    motors : (4,) written: StepResult.motors (normalised thrusts, MOTOR_NAMES order).
    xhat_source : (12,) written: StepResult.xhat_source (the estimate fed to the tracker).
    codes : (4,) int64 written: state code, sensor code (-1 None), source code, 1 if the
        wire clamp (desaturate) acted this step.
    """
    ints, fs, cmd = mem.ints, mem.fs, mem.cmd
    # ---- outlier gate, bank.correct
    if ints[I_BANK_INIT] == 0:
        _bank_initialise(y, valid, mem)
    t0 = fs[F_T0]
    # the gate is part of FTC: with FTC off nothing could take over from a channel held out
    # (a long fault would leave the nominal open-loop on it, then re-admit it with a jump)
    active = ints[I_FTC] != 0 and ints[I_LOC] == 0 and not math.isnan(t0) \
        and t_s - t0 >= fs[F_T_CONV]
    keep = 0                                  # the isolated unit's channels stay out
    hold = 0
    if ints[I_FDI_STATE] == _ISOLATED and ints[I_FDI_SENSOR] >= 0:
        keep = mem.gate_units[mem.ver_code[ints[I_FDI_SENSOR]]]
        hold = _held_channels(keep, ints[I_SOURCE], mem)
    # (FTC takes over after the hold time)
    # the prediction of the observer feeding the tracker: after an isolation the nominal
    # one has absorbed part of the fault (a drifting baro pulls its z away from GNSS z)
    n_gated = bank_gate(t_s, y, valid, ints[I_SOURCE], active, fs[F_GATE_HOLD],
                        fs[F_GATE_EXIT], ints[I_GATE_EXIT_N], keep, hold, fs[F_HOLD_EXIT],
                        fs[F_HOLD_BACKOFF], mem.gate, mem.bank_f, mem.bank_i, mem.y_sub)
    ended = mem.gate[G_ENDED]
    for c in range(ended.shape[0]):
        if ended[c] >= fs[F_GATE_MIN]:
            ints[I_GATE_END] = 1              # read (and reset) by _decision_update
    if n_gated > 0:
        # the estimate is corrected with the prediction, the residuals keep the raw y
        bank_correct(mem.y_sub, valid, mem.bank_f, mem.bank_i, mem.bank_out)
        bank_raw_residual(mem.gate[G_DY], mem.bank_f, mem.bank_i, mem.bank_out)
        ints[I_GATED_SETS] += 1
    else:
        bank_correct(y, valid, mem.bank_f, mem.bank_i, mem.bank_out)
    if ints[I_LOC] == 0:
        _loss_of_control(t_s, reference, mem)
    n_obs, ny = mem.bank_i[ints[I_B_NOBS]], mem.bank_i[ints[I_B_NY]]
    o_r = n_obs * _NS                         # bank_out: xhat, residual, rms, peak
    o_norm = o_r + n_obs * ny + (n_obs if ints[I_PEAK] != 0 else 0)
    for k in range(mem.gos.shape[0]):
        row = mem.gos[k]
        for c in range(ny):
            mem.gos_r[k, c] = mem.bank_out[o_r + row * ny + c]
        mem.gos_norm[k] = mem.bank_out[o_norm + row]
    if ints[I_DETECTOR] != DET_GOS:
        _detector_correct(t_s, y, valid, mem)
    else:
        drift_update(t_s, y, valid, mem.drift_f, mem.drift_c, mem.drift_t)
    # ---- overrides, the fault decision, the FTC selector
    decide(t_s, invalid_mask, mem, codes)
    state, sensor = codes[0], codes[1]
    select(t_s, state, sensor, mem)
    # ---- tracker
    x_feed = mem.sel_x[_X_FEED]
    if ints[I_FRESH_TRACKER] != 0:
        # integrator where the feedback vanishes: the first command is the hover trim
        _tracker_reset(x_feed, mem)
        ints[I_FRESH_TRACKER] = 0
    status = tracker_step(x_feed, reference, mem.trk_f, mem.trk_i, mem.trk_out)
    if status >= 0:
        for i in range(_NU):
            cmd[_C_U, i] = mem.trk_out[i]
            cmd[_C_MOTORS, i] = mem.trk_out[_NU + i]
            cmd[_C_UDEM, i] = mem.trk_out[2 * _NU + i]
        ints[I_HAS_LAST] = 1
        ints[I_LAST_SAT] = 1 if status == 1 else 0
    # (a non-finite estimate or reference: the tracker's previous command, hover before it)
    if ints[I_HAS_LAST] != 0:
        U_row, m_row, ud_row, saturated = _C_U, _C_MOTORS, _C_UDEM, ints[I_LAST_SAT]
    else:
        U_row, m_row, ud_row, saturated = _C_HOVER_U, _C_HOVER_MOTORS, _C_HOVER_U, 0
    lo, hi = fs[F_WIRE_LO], fs[F_WIRE_HI]
    accepted = True
    for i in range(_NU):
        m = cmd[m_row, i]
        if not (lo <= m and m <= hi):
            accepted = False
    Ua, ma = cmd[_C_APPLIED_U], cmd[_C_APPLIED_MOTORS]
    if accepted:
        for i in range(_NU):
            Ua[i] = cmd[U_row, i]
            ma[i] = cmd[m_row, i]
        codes[3] = 0
    else:
        # the plant would reject this command: send the nearest acceptable one and
        # propagate the bank with what is applied
        f_max = fs[F_FMAX]
        F = cmd[_C_F]
        desaturate_into(cmd[ud_row], mem.alloc, hi * f_max, F)   # companion.app.desaturate
        for i in range(_NU):
            ma[i] = F[i] / f_max
        matvec_into(mem.mixer, F, Ua)         # U = M F of what is applied
        saturated = 1
        ints[I_WIRE_CLAMPED] += 1
        codes[3] = 1
    ints[I_SATURATED] = saturated
    du = cmd[_C_DU]
    for i in range(_NU):
        du[i] = Ua[i] - mem.u0[i]
        motors[i] = ma[i]
    for s in range(_NS):
        xhat_source[s] = x_feed[s]
    codes[0], codes[1], codes[2] = state, sensor, ints[I_SOURCE]


@_no_refcount
def core_propagate(mem: CoreMemory) -> None:
    """The bank's time update with the du of the last :func:`core_step` (N, N, N, N m).

    With a motor lag the bank is driven by the tick-average of the lagged thrusts
    (companion.kernels.lagged_input_into, which also advances mem.F_lag); before the first
    set the bank is not advanced.
    """
    du = mem.cmd[_C_DU]
    ints = mem.ints
    if ints[I_LAG] != 0:
        d = mem.cmd[_C_LAG_DU]
        lagged_input_into(du, mem.u0, mem.alloc, mem.mixer, mem.F_lag, mem.fs[F_LAG_A],
                          mem.fs[F_LAG_AVG], d)
        if ints[I_BANK_INIT] != 0:
            bank_propagate(d, mem.bank_f, mem.bank_i)
        if ints[I_DET_INIT] != 0:
            bank_propagate(d, mem.det_f, mem.det_i)
    else:
        if ints[I_BANK_INIT] != 0:
            bank_propagate(du, mem.bank_f, mem.bank_i)
        if ints[I_DET_INIT] != 0:
            bank_propagate(du, mem.det_f, mem.det_i)


# =========================================================================== Python side
def outlier_counts(mem: CoreMemory, channel_names) -> dict[str, int]:
    """Gated samples (outliers kept out of the bank, companion.kernels.bank_gate) per
    channel name, the channels with at least one."""
    cnt = mem.gate[G_COUNT]
    return {str(n): int(cnt[c]) for c, n in enumerate(channel_names) if cnt[c] > 0}


def feed_decision(mem: CoreMemory, t_s: float, residuals: np.ndarray, norms: np.ndarray,
                  invalid_mask: int = 0) -> tuple[int, int]:
    """:func:`decide` on given GOS residuals (a scripted stream, calibration, tests).

    ``residuals`` (n_gos, n_y) weighted residual vectors, ``norms`` (n_gos,) their norms
    (dimensionless); returns (state code, sensor code).  The bank and tracker parts of
    ``mem`` are not touched.
    """
    mem.gos_r[:] = residuals
    mem.gos_norm[:] = norms
    codes = np.zeros(4, dtype=np.int64)
    decide(float(t_s), int(invalid_mask), mem, codes)
    return int(codes[0]), int(codes[1])
