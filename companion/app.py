"""The companion's main loop: MAVLink in -> observer bank -> decision -> FTC -> tracker -> out.

Per measurement set (one per plant tick, :mod:`companion.assembly`)::

    bank.correct(y, valid)                       # companion.estimation
    diagnosis = decision.update(t, r_gos)        # companion.decision
    source = selector (FTC)                      # companion.control
    command = tracker.step(xhat[source], ref)    # companion.control
    HIL_ACTUATOR_CONTROLS(time_usec = t, controls[0..3] = command.motor_normalised)
    bank.propagate(U_applied - u0)

then logging (``companion.csv``), Zenoh publishing (queued, never blocking) and STATUSTEXT on
diagnosis changes.  Between sets the loop waits on the socket (at most 50 ms) and does the
housekeeping: HEARTBEAT 1 Hz, status 1 Hz, diagnosis keep-alive 1 Hz, link-loss detection,
``--exit-after-silence-s`` and ``--max-duration-s``.

Published diagnosis state, first that applies: ``link-lost`` (no accepted measurement set for
``link_timeout_s`` of wall time; decided here), ``sensor-invalid`` (a sensor has had no valid
channel for ``sensor_timeout_s`` of sensor time: the assembler lists it, the decision is told
with ``mark_sensor_invalid`` and ranks it above its residual verdict), then the fault
decision's state (``nominal`` / ``detected`` / ``isolated`` / ``ambiguous``).

The numerical core is reached only through :class:`Core` (a thin adapter over the API of
``notes/INTERFACES.md``), so the I/O shell can be tested with a stand-in core.
"""

from __future__ import annotations

import bisect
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
from companion.kernels import lagged_input as _lagged_input
from companion.kernels import matvec_into as _matvec_into
from companion.steplog import StepLog
from companion.zenoh_io import LatestValue, NullPublisher, ZenohPublisher, ZenohSettings
from design.conventions import DEFAULT_EARTH_FIELD_ENU_G, IZ, N_STATE
from design.vehicle import allocation_matrix, mixer_matrix
from design.measurements import CHANNEL_INDEX, CHANNEL_NAMES

log = logging.getLogger(__name__)

_FLOAT32_MAX: float = float(np.finfo(np.float32).max)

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


# =========================================================================== reference
class ReferenceSchedule:
    """Piecewise-constant reference (x_m, y_m, z_m, psi_rad), ENU, by sensor time (s)."""

    def __init__(self, entries: Sequence[tuple[float, float, float, float, float]]) -> None:
        if not entries:
            raise ValueError("a reference schedule needs at least one entry")
        rows = sorted((float(e[0]), *map(float, e[1:5])) for e in entries)
        self.times = [r[0] for r in rows]
        self.values = [np.array(r[1:5]) for r in rows]

    @classmethod
    def constant(cls, x: float, y: float, z: float, psi: float) -> "ReferenceSchedule":
        return cls([(0.0, x, y, z, psi)])

    def at(self, t_s: float) -> np.ndarray:
        """Reference in force at ``t_s`` (the first entry before the schedule starts)."""
        k = bisect.bisect_right(self.times, t_s) - 1
        return self.values[max(k, 0)]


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
    reference: list[tuple[float, float, float, float, float]]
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
        reference=[(r.t_s, r.x_m, r.y_m, r.z_m, r.psi_rad) for r in scn.reference],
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
    """Adapter over companion.estimation / decision / control (their APIs, INTERFACES.md).

    ``step``: ``bank.correct`` -> invalid-sensor overrides -> ``decision.update`` ->
    ``selector.update`` (FTC, bumpless) -> ``tracker.step``; ``propagate``:
    ``bank.propagate(U_applied - u0)``.
    """

    def __init__(self, gains: Any, x0: np.ndarray | None, ftc: bool,
                 decision: Any | None = None) -> None:
        from companion.control import EstimateSelector, Tracker, airframe_of_gains
        from companion.decision import decision_from_gains
        from companion.estimation import ObserverBank

        self.gains = gains
        self.ftc = ftc
        self.bank = ObserverBank(gains, None if x0 is None else np.asarray(x0, dtype=float))
        self.observer_names = tuple(self.bank.names)
        self.monitored_sensors = tuple(gains.monitored_sensors)
        t0 = time.perf_counter()
        self.decision = decision if decision is not None else decision_from_gains(gains)
        log.info("fault decision ready (thresholds %s, %.2f s)",
                 dict(zip(self.monitored_sensors,
                          (round(t, 3) for t in self.decision.thresholds))),
                 time.perf_counter() - t0)
        af = airframe_of_gains(gains)
        self.tracker = Tracker(gains, af)
        # What the plant accepts on the wire (plant_sim.physics.validate_command): [0, 1], or
        # any finite value when the airframe ignores saturation.  Never send anything else.
        self._wire_max = math.inf if af.ignore_saturation else 1.0
        self._wire_min = -math.inf if af.ignore_saturation else 0.0
        # The same range clipped to the finite floats: one chained comparison per motor then
        # also rejects inf and NaN (what the plant checks, in Python floats, is cheaper than
        # four numpy reductions on four numbers).
        # HIL_ACTUATOR_CONTROLS carries float32: a finite double beyond its range cannot be
        # packed (the send would raise), so that is the widest range ever sent.
        self._wire_lo = max(self._wire_min, -_FLOAT32_MAX)
        self._wire_hi = min(self._wire_max, _FLOAT32_MAX)
        self._f_max = float(af.thrust_max_per_motor_N)
        self._mixer = mixer_matrix(af)
        self._alloc = allocation_matrix(af)
        self.wire_clamped = 0
        self.selector = EstimateSelector(gains, ftc=ftc)
        self.u0 = np.ascontiguousarray(gains.trim_input, dtype=float)
        self._gos = np.asarray(self.bank.gos_index)
        # The GOS rows are normally consecutive (1..n after the nominal observer): a slice
        # then takes them as a view, where the bank's gos_* properties fancy-index a copy
        # (a few microseconds per step).  Same values either way.
        g = self._gos.tolist()
        self._gos_rows: slice | np.ndarray = (
            slice(g[0], g[-1] + 1) if g and g == list(range(g[0], g[0] + len(g))) else self._gos)
        n = len(self.observer_names)
        self._stat = np.full(n, np.nan)
        self._thr = np.full(n, np.nan)
        self._thr[self._gos] = self.decision.thresholds
        # the moving-mean statistic needs the residual vectors, not only their norms; the
        # moving RMS of their restricted peak does not need the norms at all
        self._vectors = bool(getattr(self.decision, "uses_residual_vectors", False))
        self._norms = bool(getattr(self.decision, "uses_residual_norms", True))
        self._signatures: dict[tuple[bool, ...], dict[str, bool]] = {}
        self._fresh_tracker = True
        # Motor lag model for propagate: exp(-dt/tau) per tick and the tick-average factor.
        tau, dt = float(af.motor_time_constant_s), float(gains.sample_time_s)
        self._lag_a = math.exp(-dt / tau) if tau > 0 else None
        self._lag_avg = tau / dt * (1.0 - math.exp(-dt / tau)) if tau > 0 else 0.0
        self._alloc = np.ascontiguousarray(self._alloc, dtype=float)
        self._mixer = np.ascontiguousarray(self._mixer, dtype=float)
        self._F_hover = self._alloc @ self.u0
        self._F_lag = self._F_hover.copy()

    def reset(self, x0: np.ndarray | None) -> None:
        """Re-initialise bank, decision and tracker (x0 None: from the next set)."""
        self._F_lag = self._F_hover.copy()
        self.bank.reset(x0)
        self.decision.reset()
        self.selector.reset(self.bank)
        self._fresh_tracker = True

    def set_link_lost(self, lost: bool) -> None:
        self.decision.set_link_lost(lost)

    def step(self, t_s: float, y: np.ndarray, valid: np.ndarray, reference: np.ndarray,
             invalid_sensors: Sequence[str]) -> StepResult:
        bank, dec = self.bank, self.decision
        bank.correct(y, valid)
        marked = dec.invalid_sensors
        if invalid_sensors or marked:
            for s in invalid_sensors:
                if s not in marked:
                    dec.mark_sensor_invalid(s)
            for s in marked:
                if s not in invalid_sensors:
                    dec.clear_sensor_invalid(s)
        rows = self._gos_rows
        diag = dec.update(t_s, bank.residual_norm[rows] if self._norms else None,
                          bank.residual[rows] if self._vectors else None)
        x_feed = self.selector.update(diag, bank)
        if self._fresh_tracker:
            # Integrator where the feedback vanishes: the first command is the hover trim.
            self.tracker.reset(x_feed)
            self._fresh_tracker = False
        cmd = self.tracker.step(x_feed, reference)
        self._stat[rows] = diag.statistics
        U, motors, saturated = cmd.U, cmd.motor_normalised, cmd.saturated
        lo, hi = self._wire_lo, self._wire_hi
        accepted = True
        for m in motors.tolist():
            if not lo <= m <= hi:
                accepted = False
                break
        if not accepted:
            # The plant would reject this command (and a lockstep plant would stop): send
            # the nearest acceptable one and propagate the bank with what is applied.
            F = desaturate(np.asarray(cmd.U_demand),
                           self._alloc, self._wire_hi * self._f_max)
            motors = F / self._f_max
            U = np.empty(4)
            _matvec_into(self._mixer, F, U)            # the mixer U = M F of what is applied
            saturated = True
            self.wire_clamped += 1
            if self.wire_clamped == 1 or self.wire_clamped % 1000 == 0:
                log.warning("motor command outside what the plant accepts, clamped (%d so "
                            "far): %s", self.wire_clamped, np.round(cmd.motor_normalised, 3))
        # {sensor: fired}: a fresh dict per step, copied from one cached per pattern (a
        # fifth of the cost of building it)
        sig = self._signatures.get(diag.fired)
        if sig is None:
            sig = self._signatures[diag.fired] = dict(zip(self.monitored_sensors, diag.fired))
        # Positional, in field order (keywords cost another microsecond per step):
        # xhat_source, xhat_nominal, residual_norm, statistic, threshold, state, sensor,
        # onset_t_s, signature, candidates, source, U, motors, saturated, du.
        return StepResult(
            x_feed, bank.xhat[0], bank.residual_norm, self._stat, self._thr,
            diag.state, diag.sensor, diag.onset_s, sig.copy(), diag.candidates,
            self.selector.source, U, motors, saturated, U - self.u0)

    def propagate(self, du: np.ndarray) -> None:
        """Advance the bank with the input the vehicle actually produces over the tick.

        The motors follow their commands with a first-order lag (airframe
        ``motor_time_constant_s``), which the LPV model leaves out; with a lag of a few ticks
        and a small airframe's inertia the gap shows as large gyro residuals.  So the bank
        is driven with the tick-average of the lagged motor thrusts, the same exact
        first-order response the plant integrates, instead of the command itself.
        """
        if self._lag_a is None:
            self.bank.propagate(du)
            return
        du = np.asarray(du, dtype=np.float64)
        if du.shape != (4,):     # the compiled kernel reads four values without bounds checks
            raise ValueError(f"du must have shape (4,), got {du.shape}")
        # One compiled call (the compiled core's own, companion.kernels.lagged_input_into);
        # updates _F_lag in place.
        self.bank.propagate(_lagged_input(du, self.u0,
                                          self._alloc, self._mixer, self._F_lag,
                                          self._lag_a, self._lag_avg))


# =========================================================================== the loop
def _percentile_ms(samples_us: array, q: float) -> float | None:
    if not samples_us:
        return None
    return float(np.percentile(np.frombuffer(samples_us, dtype=np.float64), q)) / 1000.0


STATUSTEXT_SEVERITY = {"isolated": "WARNING", "ambiguous": "CRITICAL",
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
        self.link.send_actuator_controls(ms.t_us, r.motors, self.cfg.lockstep)
        t1 = time.perf_counter_ns()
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
            # (a short lockstep run can end before it).
            self._next_status = now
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
        elif state == "nominal" and prev in ("isolated", "ambiguous", "sensor-invalid",
                                             "detected"):
            text = "quadfdi: fault cleared, nominal"
        else:
            return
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
        """Compute time per step (set ready -> command sent), ms."""
        return {"steps": self.steps, "compute_median_ms": _percentile_ms(self.compute_us, 50),
                "compute_p99_ms": _percentile_ms(self.compute_us, 99),
                "compute_max_ms": (max(self.compute_us) / 1000.0) if self.compute_us else None,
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
                and now - self._last_set_wall > self.cfg.link_timeout_s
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
        if now >= self._next_reject_log:
            self._next_reject_log = now + 5.0
            total = self.counters.total
            if total != self._rejects_logged:
                log.warning("rejected input: %d new in the last 5 s (%s)",
                            total - self._rejects_logged, self.counters.as_dict())
                self._rejects_logged = total
        silence_ref = self._last_set_wall if self._last_set_wall is not None else self._t_start
        if (self.cfg.exit_after_silence_s is not None
                and now - silence_ref > self.cfg.exit_after_silence_s):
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
    def summary(self) -> dict[str, Any]:
        """``companion_summary.json`` content."""
        return {
            "schema": "quadfdi.companion_summary", "version": 1,
            "vehicle": self.cfg.vehicle, "stop_reason": self.stop_reason,
            "wall_s": time.monotonic() - self._t_start,
            "lockstep": self.cfg.lockstep, "ftc": self.cfg.ftc,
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
            "loop_timing": self.loop_timing(),
            "diagnoses": self.diagnoses, "link_events": self.link_events,
            "baro_home_alt_m": self.asm.home_alt_m,
            "zenoh": self.pub.counters(),
            "plant_statustext": list(self.asm.plant_statustext),
            "motor_commands_clamped": int(getattr(self.core, "wire_clamped", 0)),
        }

    def close(self) -> dict[str, Any]:
        """Flush logs, write the summary, close Zenoh and the link; return the summary."""
        if self.steplog is not None:
            self.steplog.close()
        self.pub.close()
        summary = self.summary()
        if self.cfg.log_dir is not None:
            path = self.cfg.log_dir / "companion_summary.json"
            tmp = path.with_suffix(".json.tmp")
            tmp.write_text(json.dumps(schema._clean(summary), indent=1))
            os.replace(tmp, path)
            log.info("summary written to %s", path)
        self.link.close()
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
        core = Core(gains, x0, cfg.ftc)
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
