"""The companion's main loop: MAVLink in -> observer bank -> decision -> FTC -> tracker -> out.

Per measurement set (one per plant tick, :mod:`companion.assembly`)::

    r = core.step(t, y, valid, reference, invalid_sensors)   # companion.core_kernels.core_step:
                                                 #   bank, decision, FTC, tracker, wire clamp
    HIL_ACTUATOR_CONTROLS(time_usec = t, controls[0..3] = r.motors)
    core.propagate(r.du)                         # core_propagate: the bank's time update

then logging (``companion.csv``), Zenoh publishing (queued, never blocking) and STATUSTEXT on
diagnosis changes.  Between sets the loop waits on the socket (at most 50 ms) and does the
housekeeping: HEARTBEAT 1 Hz, status 1 Hz, diagnosis keep-alive 1 Hz, link-loss detection,
``--exit-after-silence-s`` and ``--max-duration-s``.

Published diagnosis state, first that applies: ``link-lost`` (no accepted measurement set for
``link_timeout_s`` of wall time; decided here), ``sensor-invalid`` (a sensor has had no valid
channel for ``sensor_timeout_s`` of sensor time: the assembler lists it, the compiled
decision ranks it above its residual verdict), then the fault decision's state
(``nominal`` / ``detected`` / ``isolated`` / ``ambiguous``).

The numerical core is reached only through :class:`Core` (a thin shell that owns the
compiled core's memory), so the I/O shell can be tested with a stand-in core.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import time
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from companion import schema
from companion.assembly import Assembler, AssemblyConfig, MeasurementSet, RejectCounters
from companion.link import DEFAULT_URL, MavlinkEndpoint, load_signing_key
from companion.kernels import desaturate_into as _desaturate_into
from companion.steplog import StepLog
from companion.zenoh_io import LatestValue, NullPublisher, ZenohPublisher, ZenohSettings
from design.conventions import DEFAULT_EARTH_FIELD_ENU_G, IZ, N_STATE
from design.measurements import CHANNEL_INDEX, CHANNEL_NAMES
from shared.reference import reference_at, reference_table

log = logging.getLogger(__name__)

_ndarray = np.ndarray
_F8 = np.dtype(np.float64)      # canonical dtype instances: an identity test is enough
_BOOL = np.dtype(np.bool_)
_REF_SHAPE = (4,)

NOMINAL = "nominal"


# =========================================================================== configuration
@dataclass
class AppConfig:
    """Everything the loop needs (the CLI fills it; see ``python -m companion --help``)."""

    gains_path: Path
    scenario: str | None = None
    vehicle: str = schema.DEFAULT_VEHICLE
    mavlink_url: str = DEFAULT_URL
    zenoh: ZenohSettings | None = field(default_factory=ZenohSettings)  # None: --no-zenoh
    ftc: bool = True
    log_dir: Path | None = None
    signing_key_file: Path | None = None
    lockstep: bool = True
    max_duration_s: float | None = None        # wall clock
    exit_after_silence_s: float | None = None  # wall clock, no accepted set for this long
    #                                            (counted from the last set: never before
    #                                            the first, whose wait is the next bound)
    first_set_timeout_s: float | None = None   # wall clock from start, no first set: exit
    setpoint: tuple[float, float, float, float] | None = None  # x_m, y_m, z_m, psi_rad
    link_timeout_s: float = 0.5                # wall clock -> link-lost
    reinit_gap_s: float = 0.5                  # sensor time gap that re-initialises the bank
    sensor_timeout_s: float = 0.25             # sensor time -> sensor-invalid
    residual_rate_hz: float = 10.0             # sensor time decimation of the residual topic
    home_alt_m: float | None = None            # None: scenario value (or 0); see baro_zero
    baro_zero_at_start: bool = False
    plant_sysid: int = 1
    plant_compid: int = 1
    zenoh_queue_size: int = 256
    detector: str = "gos"                      # companion.detectors.DETECTORS
    threshold_scale: float = 1.0               # multiplies the detector's alarm thresholds


# =========================================================================== reference
class ReferenceSchedule:
    """The reference w(t) = (x_m, y_m, z_m, psi_rad), ENU, by sensor time (s).

    ``entries``: ``(t_s, x_m, y_m, z_m, psi_rad)`` (held from ``t_s``) or with
    ``psi_rate_rad_s, ramp`` appended (a scenario's ``ReferencePoint.as_row``); evaluated
    by the compiled :func:`shared.reference.reference_at` (held, ramped, yaw-rate entries;
    psi unwrapped), the one the in-process engine calls.  ``table``: the packed entries;
    ``times``, ``values``: each entry's time and its (4,) values at that time.
    """

    def __init__(self, entries: Sequence[Sequence[float]]) -> None:
        self.table = reference_table(entries)     # ValueError on bad entries, sorted by time
        self.times = [float(t) for t in self.table[:, 0]]
        self.values = [self.table[k, 1:5].copy() for k in range(len(self.times))]
        self.at(self.times[0])      # compile, or load from the cache, now: not at a set

    @classmethod
    def constant(cls, x: float, y: float, z: float, psi: float) -> "ReferenceSchedule":
        return cls([(0.0, x, y, z, psi)])

    def at(self, t_s: float) -> np.ndarray:
        """w(t_s), a new (4,) array (before the first entry: the first entry's values)."""
        out = np.empty(4)
        reference_at(float(t_s), self.table, out)
        return out


def parse_setpoint_arg(text: str) -> tuple[float, float, float, float]:
    """``"x,y,z,psi"`` (m, m, m, rad; ENU) -> tuple; raises ValueError with the reason."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 4:
        raise ValueError(f"--setpoint needs 4 comma-separated numbers x,y,z,psi, got {text!r}")
    vals = tuple(float(p) for p in parts)
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"--setpoint values must be finite, got {text!r}")
    return vals  # type: ignore[return-value]


@dataclass
class ScenarioInputs:
    """What the companion takes from a scenario file (shared.scenario.load_scenario)."""

    name: str
    initial_estimate: np.ndarray | None
    reference: list[tuple[float, ...]]      # ReferenceSchedule entries (ReferencePoint.as_row)
    home_alt_m: float
    earth_field_enu_g: tuple[float, float, float]
    control_rate_hz: float | None


def scenario_inputs(name_or_path: str) -> ScenarioInputs:
    """Load a scenario through ``shared.scenario.load_scenario`` (pure parsing)."""
    from shared.scenario import load_scenario

    scn = load_scenario(name_or_path)
    return ScenarioInputs(
        name=scn.name,
        initial_estimate=np.asarray(scn.initial_estimate, dtype=float),
        reference=[r.as_row() for r in scn.reference],
        home_alt_m=float(scn.home_alt_m),
        earth_field_enu_g=tuple(float(v) for v in scn.earth_field_enu_gauss),  # type: ignore
        control_rate_hz=float(scn.rates.control))


# =========================================================================== core adapter
@dataclass(slots=True)
class StepResult:
    """What one control step produced (the loop logs and publishes it).

    Slots: one is built per control step, and without an instance dict that is cheaper.
    """

    xhat_source: np.ndarray     # (12,) estimate fed to the tracker
    xhat_nominal: np.ndarray    # (12,)
    residual_norm: np.ndarray   # (n_obs,) observer order
    statistic: np.ndarray       # (n_obs,) decision statistic (NaN where none)
    threshold: np.ndarray       # (n_obs,) (NaN where none)
    state: str                  # decision state (nominal/detected/isolated/ambiguous)
    sensor: str | None
    onset_t_s: float | None
    signature: dict[str, bool]  # monitored sensor -> residual of no_<sensor> fired
    candidates: tuple[str, ...]  # sensors whose signature contains the fired pattern
    source: str                 # observer feeding the tracker
    U: np.ndarray               # (4,) generalised input applied (N, N, N, N m)
    motors: np.ndarray          # (4,) normalised motor commands, MOTOR_NAMES order
    saturated: bool
    du: np.ndarray              # (4,) U - u0 for bank.propagate


class CoreLike(Protocol):
    """The narrow interface the loop uses (the real :class:`Core`, or a test stand-in)."""

    observer_names: tuple[str, ...]
    monitored_sensors: tuple[str, ...]

    def reset(self, x0: np.ndarray | None) -> None: ...
    def set_link_lost(self, lost: bool) -> None: ...
    def step(self, t_s: float, y: np.ndarray, valid: np.ndarray, reference: np.ndarray,
             invalid_sensors: Sequence[str]) -> StepResult: ...
    def propagate(self, du: np.ndarray) -> None: ...


def desaturate(U: np.ndarray, alloc: np.ndarray, f_max: float) -> np.ndarray:
    """Motor thrusts (N) in [0, f_max] closest in priority to the demand ``U`` (4,).

    The wire-side safety net (the plant rejects a motor command outside its range): keep
    total thrust, give up yaw torque first, then roll/pitch (the order PX4's mixer uses),
    and only then clip total thrust to [0, 4 f_max].  ``alloc`` maps U to motor thrusts.
    Compiled (:func:`companion.kernels.desaturate_into`, which the compiled core calls too).
    """
    U = np.asarray(U, dtype=np.float64)
    A = np.ascontiguousarray(alloc, dtype=np.float64)
    if U.shape != (4,) or A.shape != (4, 4):     # the kernel reads these without bounds checks
        raise ValueError(f"need U (4,) and alloc (4, 4), got {U.shape} and {A.shape}")
    F = np.empty(4)
    _desaturate_into(U, A, float(f_max), F)
    return F


class Core:
    """The companion core: a thin shell over the compiled one (:mod:`companion.core_kernels`).

    Owns the packed :class:`~companion.core_kernels.CoreMemory` (built from the gains),
    calls :func:`~companion.core_kernels.core_step` / ``core_propagate`` on it and turns
    their codes into a :class:`StepResult` (names by table look-up).  No numerics here.

    Parameters
    ----------
    gains : loaded gains (``design.gains.load``).
    x0 : (12,) initial estimate, or None: from the first measurement set.
    ftc : fault-tolerant control on / off.
    decision : a calibrated :class:`companion.decision.FaultDecision` (thresholds, filter
        layout); None: calibrated here (``decision_from_gains``, a second or so).
    airframe : default the one recorded in the gains file.
    ramp_s, anchor_guard_s, anchor_window_s, history_s : the FTC selector's bumpless ramp
        (s), re-anchoring guard before the onset (s), the window the anchor is averaged
        over (s) and estimate history (s)
        (:func:`companion.core_kernels.build_memory`).
    detector : the fault detector (:data:`companion.detectors.DETECTORS`, default
        ``gos``), or a prepared :class:`companion.detectors.DetectorSetup` (calibrated
        once, :class:`tools.inprocess.CoreFactory`; its decision is used when
        ``decision`` is None).  The tracker and FTC keep the GOS bank's estimates.
    threshold_scale : multiplies every alarm threshold of the detector (a name only).
    """

    def __init__(self, gains: Any, x0: np.ndarray | None, ftc: bool,
                 decision: Any | None = None, airframe: Any | None = None, *,
                 ramp_s: float = 0.5, anchor_guard_s: float = 0.5,
                 anchor_window_s: float = 1.0,
                 history_s: float = 6.0, detector: Any = "gos",
                 threshold_scale: float = 1.0) -> None:
        from companion import core_kernels as ck
        from companion import detectors
        from companion.decision import candidates_of, verdict_table
        from design.gains import observer_name

        self._ck = ck
        self.gains = gains
        self.ftc = ftc
        self.airframe = airframe
        self._selector = {"ramp_s": ramp_s, "anchor_guard_s": anchor_guard_s,
                          "anchor_window_s": anchor_window_s, "history_s": history_s}
        self.observer_names = tuple(o.name for o in gains.observers)
        self.monitored_sensors = tuple(gains.monitored_sensors)
        t0 = time.perf_counter()
        if isinstance(detector, str):
            # gos scales a given decision; the others calibrate their own
            detector = detectors.setup(gains, detector, threshold_scale, decision)
            decision = None
        #: the detector's setup (companion.detectors.DetectorSetup); name in .detector
        self.detector_setup = detector
        self.detector: str = detector.name
        self.decision = decision if decision is not None else detector.decision
        log.info("fault decision ready (detector %s, thresholds %s, %.2f s)", self.detector,
                 dict(zip(self.monitored_sensors,
                          (round(t, 3) for t in self.decision.thresholds))),
                 time.perf_counter() - t0)
        self.u0 = np.ascontiguousarray(gains.trim_input, dtype=float)
        self._templates: dict[bytes | None, Any] = {}
        self.mem = self._fresh_memory(x0)
        n_obs, n_y = len(self.observer_names), len(gains.channels)
        n = len(self.monitored_sensors)
        # bank_out layout (companion.kernels.bank_correct): xhat, residual, rms, peak
        o_norm = n_obs * N_STATE + n_obs * n_y + (n_obs if self.mem.ints[ck.I_PEAK] else 0)
        self._norm = slice(o_norm, o_norm + n_obs)
        self._nominal = self.observer_names.index(observer_name(None))
        self._gos = np.asarray(self.mem.gos)
        self._thr = np.full(n_obs, np.nan)
        self._thr[self._gos] = self.decision.thresholds
        self._thr.flags.writeable = False
        # tables: codes -> names, invalid-sensor tuples -> masks, pattern -> signature
        self._state_of = ck.STATE_CODES
        # sensor codes: the units, then the groups of the isolability analysis; -1 -> None
        self.group_names = ck.verdict_codes(gains)[2]
        self._sensor_of = ck.SENSOR_CODES + self.group_names + (None,)
        self._masks: dict[tuple[str, ...], int] = {(): 0}
        table = verdict_table(gains)
        self._signature = []
        self._candidates = []
        for p in range(1 << n):
            fired = tuple(bool((p >> k) & 1) for k in range(n))
            self._signature.append(dict(zip(self.monitored_sensors, fired)))
            self._candidates.append(candidates_of(p, table))
        self._motors = np.empty(4)
        self._xs = np.empty(N_STATE)
        self._codes = np.zeros(4, dtype=np.int64)
        self._y_shape = (len(CHANNEL_NAMES),)
        g = self._gos.tolist()      # the GOS rows, a slice when consecutive (a view, no copy)
        self._gos_rows: slice | np.ndarray = (
            slice(g[0], g[-1] + 1) if g and g == list(range(g[0], g[0] + len(g))) else self._gos)
        self._stat0 = np.full(n_obs, np.nan)
        self._step, self._propagate = self._compiled()

    def _compiled(self) -> tuple[Callable[..., None], Callable[..., None]]:
        """core_step / core_propagate, compiled (or loaded from numba's cache) now, on a
        throwaway copy of the memory: no compile may fall on the first control step (a
        lockstep plant waits at most a few seconds for an answer).  Returned as their
        compiled entry points, without the dispatcher's type resolution of the 43 arrays
        (``step`` checks its inputs' class, dtype and shape; the rest is our own memory)."""
        from numba import typeof

        ck = self._ck
        mem = ck.copy_memory(self.mem)
        y = np.zeros(self._y_shape)
        args = (0.0, y, np.zeros(self._y_shape, dtype=np.bool_), np.zeros(4), 0, mem,
                np.empty(4), np.empty(N_STATE), np.zeros(4, dtype=np.int64))
        ck.core_step(*args)
        ck.core_propagate(mem)
        entries = []
        for kernel, a in ((ck.core_step, args), (ck.core_propagate, (mem,))):
            ov = kernel.overloads.get(tuple(typeof(v) for v in a))
            ep = getattr(ov, "entry_point", None)
            entries.append(ep if callable(ep) else kernel)
        return entries[0], entries[1]

    def _fresh_memory(self, x0: np.ndarray | None) -> Any:
        """A fresh memory for ``x0`` (built once per x0, then copied)."""
        key = None if x0 is None else np.asarray(x0, dtype=float).tobytes()
        t = self._templates.get(key)
        if t is None:
            t = self._templates[key] = self._ck.build_memory(
                self.gains, None if x0 is None else np.asarray(x0, dtype=float), self.ftc,
                self.decision, self.airframe, detector=self.detector_setup, **self._selector)
        return self._ck.copy_memory(t)

    @property
    def ftc_fallbacks(self) -> int:
        """FTC fall-backs to the nominal observer so far (its own residual fired)."""
        return int(self.mem.ints[self._ck.I_FALLBACKS])

    @property
    def loss_of_control_s(self) -> float | None:
        """Sensor time (s) at which loss of control was diagnosed, None if not."""
        t = float(self.mem.fs[self._ck.F_LOC_T])
        return None if t != t else t

    @property
    def outliers(self) -> dict[str, int]:
        """Samples the outlier gate kept out of the bank, per channel (those with any;
        companion.kernels.bank_gate)."""
        return self._ck.outlier_counts(self.mem, self.gains.channel_names)

    def outliers_reported(self, sets: int) -> list[str]:
        """Channels whose gated fraction of ``sets`` measurement sets exceeds the bound
        ``1 - percentile / 100`` (1e-3 by default): the calibration's gate is ``margin``
        times that percentile of the fault-free innovation, so fault-free flight gates far
        fewer."""
        bound = 1.0 - self.decision.config.percentile / 100.0
        return [c for c, n in self.outliers.items() if sets > 0 and n / sets > bound]

    @property
    def wire_clamped(self) -> int:
        """Motor commands clamped to what the plant accepts so far."""
        return int(self.mem.ints[self._ck.I_WIRE_CLAMPED])

    def reset(self, x0: np.ndarray | None) -> None:
        """Re-initialise bank, decision, selector and tracker (x0 None: from the next set)."""
        clamped = self.wire_clamped
        link_lost = self.mem.ints[self._ck.I_LINK_LOST]
        self.mem = self._fresh_memory(x0)
        self.mem.ints[self._ck.I_WIRE_CLAMPED] = clamped      # a count over the whole run
        self.mem.ints[self._ck.I_LINK_LOST] = link_lost

    def set_link_lost(self, lost: bool) -> None:
        self.mem.ints[self._ck.I_LINK_LOST] = int(bool(lost))

    def _mask(self, invalid_sensors: Sequence[str]) -> int:
        key = tuple(invalid_sensors)
        m = self._masks.get(key)
        if m is None:
            m = self._masks[key] = sum(1 << self._ck.SENSOR_CODES.index(s) for s in set(key))
        return m

    def step(self, t_s: float, y: np.ndarray, valid: np.ndarray, reference: np.ndarray,
             invalid_sensors: Sequence[str]) -> StepResult:
        """One measurement set (``core_step``); the result's arrays are this step's own."""
        ck, mem, codes = self._ck, self.mem, self._codes
        shape = self._y_shape
        if y.__class__ is not _ndarray or y.dtype is not _F8 or not y.flags.c_contiguous:
            y = np.ascontiguousarray(y, dtype=np.float64)
        if valid.__class__ is not _ndarray or valid.dtype is not _BOOL \
                or not valid.flags.c_contiguous:
            valid = np.ascontiguousarray(valid, dtype=np.bool_)
        ref = reference
        if ref.__class__ is not _ndarray or ref.dtype is not _F8 or not ref.flags.c_contiguous:
            ref = np.ascontiguousarray(ref, dtype=np.float64)
        if y.shape != shape or valid.shape != shape or ref.shape != _REF_SHAPE:
            raise ValueError(f"need y and valid {shape}, reference (4,); got "
                             f"{y.shape}, {valid.shape}, {ref.shape}")
        self._step(float(t_s), y, valid, ref, self._mask(invalid_sensors), mem,
                   self._motors, self._xs, codes)
        state, sensor, source, clamped = codes.tolist()
        ints = mem.ints
        if clamped:
            n = int(ints[ck.I_WIRE_CLAMPED])
            if n == 1 or n % 1000 == 0:
                log.warning("motor command outside what the plant accepts, clamped (%d so "
                            "far): %s", n, np.round(self._motors, 3))
        stat = self._stat0.copy()
        stat[self._gos_rows] = mem.dec_res[ints[ck.I_STAT_ROW]]
        out = mem.bank_out
        onset = float(mem.fs[ck.F_EPISODE_ONSET])
        pattern = int(ints[ck.I_PATTERN_MASK])
        cmd = mem.cmd
        nom = self._nominal * N_STATE
        # Positional, in field order: xhat_source, xhat_nominal, residual_norm, statistic,
        # threshold, state, sensor, onset_t_s, signature, candidates, source, U, motors,
        # saturated, du.
        return StepResult(
            self._xs.copy(), out[nom:nom + N_STATE].copy(), out[self._norm].copy(), stat,
            self._thr, self._state_of[state], self._sensor_of[sensor],
            None if ints[ck.I_FDI_STATE] == 0 or onset != onset else onset,
            self._signature[pattern].copy(), self._candidates[pattern],
            self.observer_names[source], cmd[ck._C_APPLIED_U].copy(), self._motors.copy(),
            bool(ints[ck.I_SATURATED]), cmd[ck._C_DU].copy())

    def propagate(self, du: np.ndarray) -> None:
        """The bank's time update over the tick with the input deviation ``du`` (4,)
        (``StepResult.du``: U applied - u0, N, N, N, N m); ``core_propagate`` (with the
        airframe's motor lag, the tick-average of the lagged thrusts)."""
        d = np.asarray(du, dtype=np.float64)
        if d.shape != (4,):      # the compiled kernel reads four values without bounds checks
            raise ValueError(f"du must have shape (4,), got {d.shape}")
        self.mem.cmd[self._ck._C_DU] = d
        self._propagate(self.mem)


# =========================================================================== the loop
def _percentile_ms(samples_us: array, q: float) -> float | None:
    if not samples_us:
        return None
    return float(np.percentile(np.frombuffer(samples_us, dtype=np.float64), q)) / 1000.0


#: Wall seconds without a set after the plant's POWEROFF HEARTBEAT before the run counts as
#: ended (the plant said so: no need to wait for the link timeout).
RUN_END_GRACE_S = 0.25
#: Wall seconds between rewrites of a running companion's companion_summary.json.
SUMMARY_PERIOD_S = 1.0

STATUSTEXT_SEVERITY = {"isolated": "WARNING", "ambiguous": "CRITICAL",
                       "loss-of-control": "EMERGENCY",
                       "sensor-invalid": "WARNING", "nominal": "INFO", "detected": "NOTICE"}


class CompanionApp:
    """The I/O shell around a :class:`CoreLike` (see the module docstring).

    Parameters
    ----------
    cfg : configuration.
    core : the numerical core (built from the gains file by :func:`build_app` normally).
    link : MAVLink endpoint (anything with poll/heartbeat/send_* like MavlinkEndpoint).
    publisher : ZenohPublisher or NullPublisher.
    reference : schedule; None: hold the position/yaw of the first measurement set.
    """

    def __init__(self, cfg: AppConfig, core: CoreLike, link: Any, publisher: Any,
                 assembler: Assembler, counters: RejectCounters,
                 reference: ReferenceSchedule | None, x0: np.ndarray | None,
                 zenoh_setpoint: LatestValue | None = None) -> None:
        self.cfg = cfg
        self.core = core
        self.link = link
        self.pub = publisher
        self.asm = assembler
        self.counters = counters
        self.reference = reference
        self.x0 = x0
        self.zenoh_setpoint = zenoh_setpoint
        self.stop_reason: str | None = None
        self.steps = 0
        self.compute_us = array("d")
        self.step_us = array("d")
        self.send_us = array("d")
        self._next_summary = time.monotonic() + SUMMARY_PERIOD_S
        self.diagnoses: list[dict[str, Any]] = []
        self.link_events: list[dict[str, Any]] = []
        self.link_state = "waiting"
        self._run_ended = False     # the plant announced the end of its run (POWEROFF)
        self._reference_from_first_set = False
        self._t_start = time.monotonic()
        self._last_set_wall: float | None = None
        self._last_set_t_s: float | None = None
        # Longest gap bridged by propagating with the held command; beyond it, a link loss.
        # (A core without gains, a test stand-in, gets no catch-up.)
        gains = getattr(core, "gains", None)
        self._dt = float(gains.sample_time_s) if gains is not None else 1.0
        self._max_catch_up = (max(int(round(self.cfg.reinit_gap_s / self._dt)), 0)
                              if gains is not None else 0)
        self._last_public: tuple[str, str | None, str, tuple[str, ...]] | None = None
        self._last_result: StepResult | None = None
        self._last_invalid: tuple[str, ...] = ()
        self._seq = {"diagnosis": 0, "residuals": 0, "status": 0}
        self._next_keepalive = 0.0
        self._next_status = 0.0
        self._next_residual_t = -math.inf
        self._residual_period = 1.0 / cfg.residual_rate_hz if cfg.residual_rate_hz > 0 else math.inf
        self._zenoh_sp_seen = 0
        self._next_reject_log = 0.0
        self._rejects_logged = 0
        self.steplog: StepLog | None = None
        if cfg.log_dir is not None:
            cfg.log_dir.mkdir(parents=True, exist_ok=True)
            self.steplog = StepLog(cfg.log_dir / "companion.csv", core.observer_names)

    # ------------------------------------------------------------------ reference
    def _reference(self, ms: MeasurementSet) -> np.ndarray:
        sp = self.zenoh_setpoint.get() if self.zenoh_setpoint is not None else None
        if sp is not None:
            if self.zenoh_setpoint.updates != self._zenoh_sp_seen:
                self._zenoh_sp_seen = self.zenoh_setpoint.updates
                self.reference = ReferenceSchedule.constant(*sp)
        if self.reference is None:
            # No schedule given: hover where the first set says the vehicle is.
            y = ms.y
            self.reference = ReferenceSchedule.constant(
                float(y[CHANNEL_INDEX["x"]]), float(y[CHANNEL_INDEX["y"]]),
                float(y[CHANNEL_INDEX["z"]]), float(y[CHANNEL_INDEX["psi"]]))
            self._reference_from_first_set = True
            log.info("no reference given: holding the first measured position %s",
                     self.reference.values[0].round(3).tolist())
        return self.reference.at(ms.t_s)

    # ------------------------------------------------------------------ one set
    def on_set(self, ms: MeasurementSet) -> None:
        """Run one control step for measurement set ``ms`` and answer the plant."""
        t0 = time.perf_counter_ns()
        now = time.monotonic()
        if self.link_state != "up":
            self._link_up(ms, now)
        elif self._last_result is not None and self._last_set_t_s is not None:
            # Sets lost on the way (real time, lossy link): the plant held the last command
            # over the missing ticks, so the bank is advanced over them with it, keeping its
            # time aligned with the sensors instead of falling behind by one tick per loss.
            missed = round((ms.t_s - self._last_set_t_s) / self._dt) - 1
            for _ in range(min(max(missed, 0), self._max_catch_up)):
                self.core.propagate(self._last_result.du)
        self._last_set_wall = now
        self._last_set_t_s = ms.t_s
        ref = self._reference(ms)
        r = self.core.step(ms.t_s, ms.y, ms.valid, ref, ms.invalid_sensors)
        t1 = time.perf_counter_ns()
        self.link.send_actuator_controls(ms.t_us, r.motors, self.cfg.lockstep)
        # Compute (set in -> motor command decided) and send (pack + sendto) apart: on a
        # loaded host the sendto that wakes the plant can hand the CPU to it before it
        # returns, which is the link's latency (tools.bench loopback), not our compute.
        self.send_us.append((time.perf_counter_ns() - t1) / 1000.0)
        self.core.propagate(r.du)
        compute_us = (t1 - t0) / 1000.0
        self.compute_us.append(compute_us)
        self.steps += 1
        self._last_result = r
        self._last_invalid = ms.invalid_sensors
        # The decision already ranks sensor-invalid above its residual verdict.
        state, sensor = r.state, r.sensor
        if self.steplog is not None:
            self.steplog.write(ms, r, state, sensor, ref, compute_us)
        self._maybe_diagnosis(ms.t_s, state, sensor, r, now)
        if ms.t_s >= self._next_residual_t:
            self._next_residual_t = ms.t_s + self._residual_period
            self._publish_residuals(ms.t_s, state, r)
        self.step_us.append((time.perf_counter_ns() - t0) / 1000.0)

    def _link_up(self, ms: MeasurementSet, now: float) -> None:
        previous = self.link_state
        self.link_state = "up"
        if previous == "waiting":
            log.info("first measurement set at t=%.3f s", ms.t_s)
            if self._run_ended:
                # A new run after a completed one: nothing of the old one carries over.
                self._run_ended = False
                self.core.reset(self.x0 if ms.t_s <= self.cfg.reinit_gap_s else None)
                self._last_result = None
                self._last_set_t_s = None
                self._next_residual_t = -math.inf     # sensor time starts again
                if self._reference_from_first_set:
                    self.reference = None            # hold where this run starts
            # Tell status subscribers at the next housekeeping, not at the next 1 Hz tick
            # (a short lockstep run can end before it); the summary likewise.
            self._next_status = now
            self._next_summary = now
            if ms.t_s > self.cfg.reinit_gap_s:
                # Joining a flight under way (a restarted companion): the scenario's initial
                # estimate belongs to t = 0, so start from this measurement set instead.
                log.warning("joining at t=%.3f s: observer bank initialised from this set",
                            ms.t_s)
                self.core.reset(None)
            return
        gap_s = None if self._last_set_t_s is None else ms.t_s - self._last_set_t_s
        reinit = gap_s is None or gap_s < 0 or gap_s > self.cfg.reinit_gap_s
        log.warning("link restored at t=%.3f s (sensor-time gap %s s)%s", ms.t_s,
                    "?" if gap_s is None else f"{gap_s:.3f}",
                    "; observer bank re-initialised from this set" if reinit else "")
        self.link_events.append({"event": "restored", "t_sim_s": ms.t_s,
                                 "t_wall_unix_s": time.time(), "gap_sim_s": gap_s,
                                 "reinitialised": reinit})
        self.core.set_link_lost(False)
        if reinit:
            self.core.reset(None)  # None: start from this measurement set
        self.link.send_statustext("INFO", "quadfdi: link restored")
        self._next_status = now

    def _maybe_diagnosis(self, t_s: float | None, state: str, sensor: str | None,
                         r: StepResult | None, now: float) -> None:
        source = r.source if r is not None else NOMINAL
        key = (state, sensor, source, self._last_invalid)
        if key != self._last_public:
            prev = self._last_public
            self._last_public = key
            self._publish_diagnosis(t_s, state, sensor, r, reason="change")
            self._next_keepalive = now + 1.0
            entry = {"t_sim_s": t_s, "t_wall_unix_s": time.time(), "state": state,
                     "sensor": sensor, "source": source,
                     "onset_t_s": r.onset_t_s if r is not None else None}
            self.diagnoses.append(entry)
            # A change of the invalid-sensor set alone is published but logged at debug.
            level = (logging.INFO if prev is None or prev[:3] != key[:3] else logging.DEBUG)
            log.log(level, "diagnosis %s%s (ftc source %s) at t=%s%s", state,
                    f" sensor {sensor}" if sensor else "", source,
                    "?" if t_s is None else f"{t_s:.3f} s",
                    f", invalid {list(self._last_invalid)}" if self._last_invalid else "")
            if prev is not None and (prev[0], prev[1]) != (state, sensor):
                self._statustext(state, sensor, source, prev[0])
        elif now >= self._next_keepalive:
            self._next_keepalive = now + 1.0
            self._publish_diagnosis(t_s, state, sensor, r, reason="keepalive")

    def _statustext(self, state: str, sensor: str | None, source: str, prev: str) -> None:
        if state == "link-lost":
            return  # nobody to tell over a lost link
        if state == "isolated":
            text = f"quadfdi: sensor {sensor} isolated, FTC {source}"
        elif state == "ambiguous":
            text = "quadfdi: fault detected, ambiguous signature"
        elif state == "sensor-invalid":
            text = f"quadfdi: sensor {sensor} invalid (no data)"
        elif state == "detected":
            text = "quadfdi: fault detected, isolating"
        elif state == "nominal":
            text = "quadfdi: fault cleared, nominal"
        else:
            text = f"quadfdi: {state}" + (f" sensor {sensor}" if sensor else "")
        self.link.send_statustext(STATUSTEXT_SEVERITY.get(state, "INFO"), text)

    # ------------------------------------------------------------------ publishing
    def _names_map(self, values: np.ndarray) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.core.observer_names, values.tolist())}

    def _publish_diagnosis(self, t_s: float | None, state: str, sensor: str | None,
                           r: StepResult | None, reason: str) -> None:
        self._seq["diagnosis"] += 1
        p = schema.diagnosis_payload(
            vehicle=self.cfg.vehicle, seq=self._seq["diagnosis"], t_sim_s=t_s,
            t_wall_unix_s=time.time(), state=state, sensor=sensor,
            onset_t_s=r.onset_t_s if r is not None else None,
            signature=r.signature if r is not None else {},
            residuals=self._names_map(r.residual_norm) if r is not None else {},
            thresholds=self._names_map(r.threshold) if r is not None else {},
            ftc_enabled=self.cfg.ftc, ftc_source=r.source if r is not None else NOMINAL,
            invalid_sensors=list(self._last_invalid),
            candidates=list(r.candidates) if r is not None else [], reason=reason)
        self.pub.publish("diagnosis", p)

    def _publish_residuals(self, t_s: float, state: str, r: StepResult) -> None:
        self._seq["residuals"] += 1
        self.pub.publish("residuals", schema.residuals_payload(
            vehicle=self.cfg.vehicle, seq=self._seq["residuals"], t_sim_s=t_s,
            t_wall_unix_s=time.time(), state=state, residuals=self._names_map(r.residual_norm),
            statistics=self._names_map(r.statistic), thresholds=self._names_map(r.threshold),
            ftc_source=r.source))

    def loop_timing(self) -> dict[str, Any]:
        """Per step, ms: compute (set ready -> motor command decided), send (pack + sendto of
        HIL_ACTUATOR_CONTROLS) and the whole step (both, the time update, logs, publishing)."""
        return {"steps": self.steps, "compute_median_ms": _percentile_ms(self.compute_us, 50),
                "compute_p99_ms": _percentile_ms(self.compute_us, 99),
                "compute_max_ms": (max(self.compute_us) / 1000.0) if self.compute_us else None,
                "send_median_ms": _percentile_ms(self.send_us, 50),
                "send_p99_ms": _percentile_ms(self.send_us, 99),
                "step_median_ms": _percentile_ms(self.step_us, 50),
                "step_p99_ms": _percentile_ms(self.step_us, 99)}

    def _publish_status(self, now: float) -> None:
        self._seq["status"] += 1
        age = None if self._last_set_wall is None else now - self._last_set_wall
        # The last 1000 steps only: a status must not cost a sort of the whole run.
        recent = array("d", self.compute_us[-1000:])
        self.pub.publish("status", schema.status_payload(
            vehicle=self.cfg.vehicle, seq=self._seq["status"], t_sim_s=self._last_set_t_s,
            t_wall_unix_s=time.time(),
            link={"state": self.link_state, "last_set_age_s": age,
                  "url": self.cfg.mavlink_url, "signing": self.cfg.signing_key_file is not None,
                  "sets": self.asm.stats["sets"], "answered": self.steps},
            rejected=self.counters.as_dict(),
            loop={"steps": self.steps, "compute_median_ms": _percentile_ms(recent, 50),
                  "compute_p99_ms": _percentile_ms(recent, 99)},
            zenoh=self.pub.counters(), lockstep=self.cfg.lockstep, ftc_enabled=self.cfg.ftc))

    # ------------------------------------------------------------------ housekeeping
    def housekeeping(self, now: float) -> None:
        """Heartbeat, link loss, keep-alives, status and exit conditions (wall clock)."""
        self.link.heartbeat(now)
        if (self.link_state == "up" and self._last_set_wall is not None
                and now - self._last_set_wall > min(self.cfg.link_timeout_s, RUN_END_GRACE_S)
                and self.asm.plant_finished):
            # The plant said its run is complete (HEARTBEAT POWEROFF): no link-lost alarm;
            # wait for a new run, which starts the observers again.
            log.info("plant finished its run (last set at t=%.3f s): waiting for a new run",
                     self._last_set_t_s or float("nan"))
            self.link_state = "waiting"
            self._run_ended = True
            self.link_events.append({"event": "ended", "t_sim_s": self._last_set_t_s,
                                     "t_wall_unix_s": time.time()})
            self.asm.reset_time_base()
            self._next_status = now
        elif (self.link_state == "up" and self._last_set_wall is not None
                and now - self._last_set_wall > self.cfg.link_timeout_s):
            self.link_state = "lost"
            log.warning("link lost: no measurement set for %.2f s (last at t=%.3f s)",
                        now - self._last_set_wall, self._last_set_t_s or float("nan"))
            self.link_events.append({"event": "lost", "t_sim_s": self._last_set_t_s,
                                     "t_wall_unix_s": time.time()})
            # Accept whatever stamps come next (a restarted plant starts at t = 0 again).
            self.asm.reset_time_base()
            self.core.set_link_lost(True)
            self._next_status = now  # tell subscribers now, not at the next 1 Hz tick
            self._maybe_diagnosis(self._last_set_t_s, "link-lost", None, self._last_result,
                                  now)
        elif self.link_state == "lost":
            self._maybe_diagnosis(self._last_set_t_s, "link-lost", None, self._last_result,
                                  now)
        elif self.link_state == "up" and self._last_result is not None and now >= self._next_keepalive:
            st, se = self._last_public[0], self._last_public[1]  # type: ignore[index]
            self._maybe_diagnosis(self._last_set_t_s, st, se, self._last_result, now)
        if now >= self._next_status:
            self._next_status = now + 1.0
            self._publish_status(now)
        if now >= self._next_summary:
            # Rewritten every SUMMARY_PERIOD_S of wall time, so a kill -9 leaves one at most
            # that old (about 2 ms each: percentiles of the loop timing and the JSON).
            self._next_summary = now + SUMMARY_PERIOD_S
            self._write_summary(partial=True)
        if now >= self._next_reject_log:
            self._next_reject_log = now + 5.0
            total = self.counters.total
            if total != self._rejects_logged:
                log.warning("rejected input: %d new in the last 5 s (%s)",
                            total - self._rejects_logged, self.counters.as_dict())
                self._rejects_logged = total
        # Silence is counted from the last set only: before the first one the plant may
        # still be starting (a slower import than ours, a first compile), and a companion
        # that gave up on it after a couple of seconds would leave the plant waiting for
        # a peer that has gone.  The wait for the first set has its own bound.
        if self._last_set_wall is None:
            if (self.cfg.first_set_timeout_s is not None
                    and now - self._t_start > self.cfg.first_set_timeout_s):
                self.stop_reason = (f"no measurement set within {self.cfg.first_set_timeout_s}"
                                    f" s of start")
        elif (self.cfg.exit_after_silence_s is not None
                and now - self._last_set_wall > self.cfg.exit_after_silence_s):
            self.stop_reason = f"no measurement set for {self.cfg.exit_after_silence_s} s"
        if self.cfg.max_duration_s is not None and now - self._t_start > self.cfg.max_duration_s:
            self.stop_reason = f"max duration {self.cfg.max_duration_s} s reached"

    def run(self) -> str:
        """Serve until a stop condition or :meth:`request_stop`; return the stop reason."""
        log.info("companion running (vehicle %s, %s, FTC %s)", self.cfg.vehicle,
                 "lockstep" if self.cfg.lockstep else "real time",
                 "on" if self.cfg.ftc else "off")
        self.housekeeping(time.monotonic())  # HEARTBEAT first: announces us to the plant
        next_hk = time.monotonic() + 0.05
        steplog = self.steplog
        poll = self._set_poller()
        while self.stop_reason is None:
            timeout = max(0.0, min(0.05, next_hk - time.monotonic()))
            if steplog is not None and steplog.pending:
                # Idle work: format one queued log row when no input is waiting (in
                # lockstep, while the plant integrates), never ahead of a sensor set.
                sets = poll(0.0)
                if not sets:
                    steplog.drain(1)
                    sets = poll(0.0) if steplog.pending else poll(timeout)
            else:
                sets = poll(timeout)
            for ms in sets:
                self.on_set(ms)
            now = time.monotonic()
            if now >= next_hk:
                next_hk = now + 0.05
                self.housekeeping(now)
        log.info("stopping: %s", self.stop_reason)
        return self.stop_reason

    def _set_poller(self) -> Callable[[float], list[MeasurementSet]]:
        """``poll(timeout_s)``: wait up to ``timeout_s`` for input; the measurement sets it
        completes, in order.

        A link with ``poll_sets`` (:class:`companion.link.MavlinkEndpoint`) assembles each
        datagram itself (the plant's usual datagram without message objects); any other
        link's messages go through the assembler one by one -- the same sets either way.
        Chosen once per run, not per poll.
        """
        poll_sets = getattr(self.link, "poll_sets", None)
        if poll_sets is not None:
            return functools.partial(poll_sets, assembler=self.asm)
        poll, ingest = self.link.poll, self.asm.ingest
        return lambda timeout_s: [ms for msg in poll(timeout_s) for ms in ingest(msg)]

    def request_stop(self, reason: str) -> None:
        """Ask :meth:`run` to return (safe from a signal handler)."""
        self.stop_reason = reason

    # ------------------------------------------------------------------ shutdown
    def summary(self, timing: bool = True) -> dict[str, Any]:
        """``companion_summary.json`` content (``timing`` False: ``loop_timing`` None, for
        the partial rewrites inside the loop: its percentiles sort every step's sample,
        tens of ms after an hour at 250 Hz)."""
        return {
            "schema": "quadfdi.companion_summary", "version": 1,
            "vehicle": self.cfg.vehicle, "stop_reason": self.stop_reason,
            "wall_s": time.monotonic() - self._t_start,
            "lockstep": self.cfg.lockstep, "ftc": self.cfg.ftc,
            "detector": getattr(self.core, "detector", self.cfg.detector),
            "threshold_scale": self.cfg.threshold_scale,
            "mavlink": {"url": self.cfg.mavlink_url,
                        "signing": self.cfg.signing_key_file is not None,
                        "sent": dict(getattr(self.link, "sent", {})),
                        "signing_counters": (self.link.signing_counters()
                                             if hasattr(self.link, "signing_counters") else {})},
            "last_t_sim_s": self._last_set_t_s,
            "steps": self.steps, "sets": dict(self.asm.stats),
            "accepted": dict(self.asm.accepted),
            "rejected": dict(self.counters.by_reason),
            "rejected_detail": dict(self.counters.by_detail),
            "rejected_total": self.counters.total,
            "loop_timing": self.loop_timing() if timing else None,
            "diagnoses": self.diagnoses, "link_events": self.link_events,
            "baro_home_alt_m": self.asm.home_alt_m,
            "zenoh": self.pub.counters(),
            "plant_statustext": list(self.asm.plant_statustext),
            "motor_commands_clamped": int(getattr(self.core, "wire_clamped", 0)),
            "ftc_fallbacks": int(getattr(self.core, "ftc_fallbacks", 0)),
            "loss_of_control_s": getattr(self.core, "loss_of_control_s", None),
            "outliers": dict(getattr(self.core, "outliers", {})),
            "outliers_reported": (self.core.outliers_reported(self.steps)
                                  if hasattr(self.core, "outliers_reported") else []),
        }

    def close(self) -> dict[str, Any]:
        """Flush logs, write the summary, close Zenoh and the link; return the summary."""
        if self.steplog is not None:
            self.steplog.close()
        self.pub.close()
        summary = self._write_summary(partial=False)
        self.link.close()
        return summary

    def _write_summary(self, partial: bool) -> dict[str, Any]:
        """Write ``companion_summary.json`` (temporary file + rename: a reader, or a kill -9,
        sees the previous complete file or this one); ``partial`` while still running."""
        summary = self.summary(timing=not partial)
        if partial:
            summary["partial"] = True
        if self.cfg.log_dir is not None:
            path = self.cfg.log_dir / "companion_summary.json"
            tmp = path.with_suffix(".json.tmp")
            tmp.write_text(json.dumps(schema._clean(summary), indent=1))
            os.replace(tmp, path)
            if not partial:
                log.info("summary written to %s", path)
        return summary


# =========================================================================== wiring
def build_app(cfg: AppConfig, core: CoreLike | None = None) -> CompanionApp:
    """Load gains/scenario/key, open the link and Zenoh, build the core; ready to run."""
    from design.gains import load as load_gains

    scn = scenario_inputs(cfg.scenario) if cfg.scenario else None
    gains = load_gains(cfg.gains_path) if core is None else None
    if gains is not None:
        if tuple(gains.channel_names) != CHANNEL_NAMES:
            raise ValueError(f"{cfg.gains_path}: channel order {gains.channel_names} differs "
                             f"from design.measurements {CHANNEL_NAMES}")
        if not gains.certified:
            log.warning("%s: gains are NOT certified", cfg.gains_path)
        if scn is not None and scn.control_rate_hz:
            dt = 1.0 / scn.control_rate_hz
            if abs(dt - gains.sample_time_s) > 1e-9:
                log.warning("gains sample time %.6f s differs from the scenario control "
                            "period %.6f s", gains.sample_time_s, dt)
    x0 = scn.initial_estimate if scn is not None else None
    if x0 is not None and x0.shape != (N_STATE,):
        raise ValueError(f"scenario initial.estimate has shape {x0.shape}, expected (12,)")
    reference: ReferenceSchedule | None = None
    if cfg.setpoint is not None:
        reference = ReferenceSchedule.constant(*cfg.setpoint)
    elif scn is not None and scn.reference:
        reference = ReferenceSchedule(scn.reference)
    home = cfg.home_alt_m if cfg.home_alt_m is not None else (scn.home_alt_m if scn else 0.0)
    acfg = AssemblyConfig(
        plant_sysid=cfg.plant_sysid, plant_compid=cfg.plant_compid,
        home_alt_m=None if cfg.baro_zero_at_start else home,
        z_init_m=float(x0[IZ]) if x0 is not None else 0.0,
        earth_field_enu_g=scn.earth_field_enu_g if scn else DEFAULT_EARTH_FIELD_ENU_G,
        sensor_timeout_s=cfg.sensor_timeout_s)
    counters = RejectCounters()
    y_init = None
    if x0 is not None:
        from design.measurements import output_matrix
        y_init = output_matrix() @ x0
    assembler = Assembler(acfg, counters, y_init)
    if core is None:
        core = Core(gains, x0, cfg.ftc, detector=cfg.detector,
                    threshold_scale=cfg.threshold_scale)
    key = load_signing_key(cfg.signing_key_file) if cfg.signing_key_file else None
    link = MavlinkEndpoint(cfg.mavlink_url, counters, key)
    setpoint = LatestValue()
    if cfg.zenoh is None:
        pub: Any = NullPublisher()
    else:
        pub = ZenohPublisher(cfg.vehicle, cfg.zenoh, cfg.zenoh_queue_size, setpoint=setpoint)
        log.info("Zenoh: listen %s connect %s, key expressions %s/...", pub.settings.listen,
                 pub.settings.connect, f"{schema.PREFIX}/{cfg.vehicle}")
    return CompanionApp(cfg, core, link, pub, assembler, counters, reference, x0,
                        zenoh_setpoint=setpoint if cfg.zenoh is not None else None)


__all__ = ["AppConfig", "CompanionApp", "Core", "CoreLike", "ReferenceSchedule", "StepResult",
           "build_app", "parse_setpoint_arg", "scenario_inputs"]
