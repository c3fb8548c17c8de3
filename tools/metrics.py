"""Figures of merit of a run (SPEC section 10), defined once; the SITL summary and the tests use them.

Everything here is a pure function on arrays or small records, so the tests can feed it
synthetic data.  Reading the run folder is :mod:`tools.runlog`'s job.

Definitions (times are simulation time, s):

* **alarm**: the published diagnosis state is one of :data:`ALARM_STATES` (``detected``,
  ``isolated``, ``ambiguous``, and ``sensor-invalid``: a sensor reported as giving no valid
  data is an alarm too, it is how a dropout fault shows).
* **convergence window** ``[0, convergence_s)`` (default :data:`CONVERGENCE_S` = 5 s): the
  observers start from ``x_hat(0) != x(0)``; nothing in it counts, neither as detection nor
  as false alarm.
* **detection**: for a fault with onset ``t_on`` and end ``t_end``, the first instant
  ``t >= t_on`` at which an alarm is active, searched in ``[t_on, t_end + grace_s]``
  (default grace :data:`GRACE_S` = 3 s).  ``detection delay = detected_s - onset_s``.  An
  alarm already active at the onset gives delay 0 (and is a false alarm before it).
* **isolation**: the sensor of the first ``isolated`` (or ``sensor-invalid``) diagnosis in
  the same window that names one unit (a group ``"a|b"`` of units the design cannot tell
  apart counts only when no single unit follows it in the window: the decision may report
  the group first and the unit once the signature has grown); ``correct`` when it equals the faulty sensor mapped onto the companion's
  failure units (:func:`failure_unit`: plant target ``z_baro`` is unit ``baro`` and so on).
* **clearing**: the first instant ``t >= t_end`` with no alarm active (``cleared_s``); a
  fault that lasts to the end of the run has none.
* **false alarm**: any alarm inside a *fault-free interval*: ``[convergence_s, t_run_end]``
  minus every ``[t_on, t_end + grace_s]``.  One record per alarm episode and interval, at
  the first instant of the overlap, so an alarm that does not clear within the grace period
  after a fault shows as a false alarm at ``t_end + grace_s``.
* **loss of control** (:func:`control_outcome`): the true tilt ``acos(cos theta cos phi)``
  beyond :data:`LOC_TILT_DEG`, or the true position more than :data:`LOC_POSITION_M` from
  the reference on an axis, or the companion's own ``loss-of-control`` diagnosis; the SITL
  runner then exits with :data:`LOSS_OF_CONTROL_EXIT`.
* **tracking RMSE** per axis x, y, z (m) and psi (rad, error wrapped to [-pi, pi)) of
  ``reference - true`` over a stated window (:func:`tracking_rmse`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

#: Diagnosis states that are an alarm.
ALARM_STATES: tuple[str, ...] = ("detected", "isolated", "ambiguous", "sensor-invalid",
                                 "loss-of-control")
#: States that name a sensor (isolation result).
ISOLATING_STATES: tuple[str, ...] = ("isolated", "sensor-invalid")
#: Initial convergence window (s): excluded from false-alarm counting and from tracking RMSE.
CONVERGENCE_S: float = 5.0
#: Grace period after a fault ends (s): late detection still counts, the alarm may clear.
GRACE_S: float = 3.0
#: Settling time allowed after isolation before the FTC'd faulty axis is judged (s).
FTC_SETTLE_S: float = 1.5
#: Loss of control (the bounds of companion.core_kernels' own diagnosis): tilt (deg), position
#: error on an axis (m); and the runner's exit status when a run lost control.
LOC_TILT_DEG: float = 80.0
LOC_POSITION_M: float = 20.0
LOSS_OF_CONTROL_EXIT: int = 3
#: Tracked axes, in the order of the tracker (ENU m, m, m, rad).
AXES: tuple[str, ...] = ("x", "y", "z", "psi")


# --------------------------------------------------------------------------- records
@dataclass(frozen=True)
class FaultWindow:
    """One injected fault: plant target ``sensor``, ``kind``, active over [onset_s, end_s] (s)."""

    sensor: str
    kind: str
    onset_s: float
    end_s: float
    label: str = ""


@dataclass(frozen=True)
class DiagnosisChange:
    """The diagnosis became ``state`` (with ``sensor``, or None) at ``t_s`` (s, sim time)."""

    t_s: float
    state: str
    sensor: str | None = None


@dataclass(frozen=True)
class AlarmEpisode:
    """A maximal run of alarm states over [start_s, end_s) with the (state, sensor) changes in it."""

    start_s: float
    end_s: float
    changes: tuple[DiagnosisChange, ...]


@dataclass
class FaultOutcome:
    """What the diagnosis made of one fault (all times s; None when it did not happen)."""

    sensor: str
    kind: str
    onset_s: float
    end_s: float
    detected_s: float | None
    detection_delay_s: float | None
    isolated_sensor: str | None
    isolated_s: float | None
    correct: bool
    cleared_s: float | None
    label: str = ""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class FalseAlarm:
    """An alarm in a fault-free interval: first instant ``t_s``, lasting ``duration_s`` in it."""

    t_s: float
    sensor: str | None
    state: str
    duration_s: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class MetricSettings:
    """The stated windows of every metric (s)."""

    convergence_s: float = CONVERGENCE_S
    grace_s: float = GRACE_S

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


# --------------------------------------------------------------------------- mapping
_PREFIX_UNITS: tuple[tuple[str, str | None], ...] = (
    ("mag", "mag"), ("psi_mag", "mag"), ("gyro", "gyro"), ("pressure", "baro"),
    ("temperature", "baro"), ("baro", "baro"), ("z_baro", "baro"), ("accel", None),
    ("euler", "attitude"), ("velocity", "velocity"), ("position", None),
)


def failure_unit(target: str) -> str | None:
    """The companion's failure unit (``design.measurements`` sensor) hit by plant fault target.

    ``y`` -> ``y``, ``z_baro`` -> ``baro``, ``mag_x`` / ``psi_mag`` -> ``mag``, ``p`` /
    ``gyro_x`` -> ``gyro``, ``theta`` -> ``attitude``, ``u`` -> ``velocity``; None for a
    target no channel of the companion uses (``accel_*``, ATTITUDE rates) or one that spans
    several units (``position``).
    """
    from design.measurements import CHANNEL_INDEX, CHANNELS

    if target in CHANNEL_INDEX:
        return CHANNELS[CHANNEL_INDEX[target]].sensor
    for prefix, unit in _PREFIX_UNITS:
        if target == prefix or target.startswith(prefix + "_"):
            return unit
    return None


def tracked_axis(target: str) -> str | None:
    """The tracked axis (x, y, z, psi) whose feedback a fault on ``target`` corrupts, or None."""
    unit = failure_unit(target)
    if unit in AXES:
        return unit
    return {"baro": "z", "mag": "psi"}.get(unit or "")


# --------------------------------------------------------------------------- diagnosis timeline
def is_alarm(state: str) -> bool:
    """True for a state of :data:`ALARM_STATES`."""
    return state in ALARM_STATES


def changes_from_samples(t_s: Sequence[float] | np.ndarray, states: Sequence[str],
                         sensors: Sequence[str | None] | None = None) -> list[DiagnosisChange]:
    """Change points of a sampled diagnosis (e.g. one row per step of companion.csv).

    ``t_s`` (s) ascending; ``states`` the state per sample; ``sensors`` the sensor per sample
    (``''`` or None for none).  Returns one :class:`DiagnosisChange` per change of
    (state, sensor), the first sample included.
    """
    out: list[DiagnosisChange] = []
    prev: tuple[str, str | None] | None = None
    for i, t in enumerate(t_s):
        s = sensors[i] if sensors is not None else None
        key = (str(states[i]), s or None)
        if key != prev:
            out.append(DiagnosisChange(float(t), key[0], key[1]))
            prev = key
    return out


def changes_from_payloads(payloads: Iterable[Mapping[str, Any]]) -> list[DiagnosisChange]:
    """Change points from ``quadfdi.diagnosis`` payloads (keep-alives collapse), by t_sim_s."""
    rows = [(float(p["t_sim_s"]), str(p["state"]), p.get("sensor"))
            for p in payloads if p.get("t_sim_s") is not None]
    rows.sort(key=lambda r: r[0])
    return changes_from_samples([r[0] for r in rows], [r[1] for r in rows],
                                [r[2] for r in rows])


def alarm_episodes(changes: Sequence[DiagnosisChange], t_end_s: float) -> list[AlarmEpisode]:
    """Maximal intervals of alarm states; the last one ends at ``t_end_s`` if still active."""
    eps: list[AlarmEpisode] = []
    start: float | None = None
    cur: list[DiagnosisChange] = []
    for c in changes:
        if is_alarm(c.state):
            if start is None:
                start, cur = c.t_s, []
            cur.append(c)
        elif start is not None:
            eps.append(AlarmEpisode(start, c.t_s, tuple(cur)))
            start = None
    if start is not None:
        eps.append(AlarmEpisode(start, max(t_end_s, start), tuple(cur)))
    return eps


def _state_at(changes: Sequence[DiagnosisChange], t: float) -> DiagnosisChange | None:
    last = None
    for c in changes:
        if c.t_s <= t:
            last = c
        else:
            break
    return last


def first_alarm_in(changes: Sequence[DiagnosisChange], t_end_s: float, a: float,
                   b: float) -> float | None:
    """First instant in [a, b] (s) at which an alarm is active, or None."""
    for ep in alarm_episodes(changes, t_end_s):
        if ep.end_s > a and ep.start_s <= b and ep.end_s > ep.start_s:
            return max(ep.start_s, a)
        if ep.start_s == ep.end_s and a <= ep.start_s <= b:   # zero-length at the very end
            return ep.start_s
    return None


def fault_outcome(changes: Sequence[DiagnosisChange], fault: FaultWindow, t_end_s: float,
                  settings: MetricSettings = MetricSettings()) -> FaultOutcome:
    """Detection, isolation and clearing of ``fault`` (see the module docstring)."""
    b = fault.end_s + settings.grace_s
    detected = first_alarm_in(changes, t_end_s, fault.onset_s, b)
    iso_sensor, iso_t = None, None
    prior = _state_at(changes, fault.onset_s)
    cands = ([prior] if prior is not None else []) + [
        c for c in changes if fault.onset_s < c.t_s <= b]
    # the first verdict naming one unit; a group ("psi|mag") only if no unit follows it
    for c in cands:
        if c.state in ISOLATING_STATES and c.sensor and (iso_sensor is None or "|" in iso_sensor):
            iso_sensor, iso_t = c.sensor, max(c.t_s, fault.onset_s)
            if "|" not in c.sensor:
                break
    cleared = None
    if fault.end_s < t_end_s:
        cur = _state_at(changes, fault.end_s)
        if cur is None or not is_alarm(cur.state):
            cleared = fault.end_s
        else:
            cleared = next((c.t_s for c in changes
                            if c.t_s > fault.end_s and not is_alarm(c.state)), None)
    unit = failure_unit(fault.sensor)
    return FaultOutcome(
        sensor=fault.sensor, kind=fault.kind, onset_s=fault.onset_s, end_s=fault.end_s,
        detected_s=detected,
        detection_delay_s=None if detected is None else detected - fault.onset_s,
        isolated_sensor=iso_sensor, isolated_s=iso_t,
        correct=iso_sensor is not None and iso_sensor == unit,
        cleared_s=cleared, label=fault.label)


def control_outcome(t_s: np.ndarray, tilt_rad: np.ndarray | None, position: np.ndarray,
                    reference: np.ndarray, changes: Sequence[DiagnosisChange],
                    tilt_bound_deg: float = LOC_TILT_DEG,
                    position_bound_m: float = LOC_POSITION_M) -> dict[str, Any]:
    """Whether a run lost control (module docstring) and the figures behind it.

    ``tilt_rad`` (N,) true tilt on the ticks of ``t_s`` (None: not known), ``position`` /
    ``reference`` (N, 4).  Returns ``lost`` (bool), ``t_s`` (first instant, truth or
    diagnosis), ``max_tilt_deg``, ``max_position_error_m``, ``diagnosed_s`` (first
    ``loss-of-control`` diagnosis or None) and the bounds."""
    t = np.asarray(t_s, dtype=float)
    err = np.abs(np.asarray(position)[:, :3] - np.asarray(reference)[:, :3])
    err = np.where(np.isfinite(err), err, np.inf)
    first = []
    max_tilt = None
    if tilt_rad is not None and len(tilt_rad):
        tl = np.degrees(np.asarray(tilt_rad, dtype=float))
        tl = np.where(np.isfinite(tl), tl, 180.0)
        max_tilt = float(tl.max())
        over = np.flatnonzero(tl > tilt_bound_deg)
        if over.size:
            first.append(float(t[over[0]]))
    over = np.flatnonzero((err > position_bound_m).any(axis=1)) if err.size else []
    if len(over):
        first.append(float(t[over[0]]))
    diag = next((c.t_s for c in changes if c.state == "loss-of-control"), None)
    if diag is not None:
        first.append(float(diag))
    return {"lost": bool(first), "t_s": min(first) if first else None,
            "max_tilt_deg": max_tilt,
            "max_position_error_m": float(err.max()) if err.size else None,
            "diagnosed_s": diag, "tilt_bound_deg": tilt_bound_deg,
            "position_bound_m": position_bound_m}


def faults_in_run(faults: Sequence[FaultWindow], t_end_s: float) -> list[FaultWindow]:
    """The faults that start before ``t_end_s``, their end clipped to it (a shortened run)."""
    return [FaultWindow(f.sensor, f.kind, f.onset_s, min(f.end_s, t_end_s), f.label)
            for f in faults if f.onset_s < t_end_s]


def fault_free_intervals(faults: Sequence[FaultWindow], t_end_s: float,
                         settings: MetricSettings = MetricSettings()) -> list[tuple[float, float]]:
    """[convergence_s, t_end_s] minus every [onset_s, end_s + grace_s], as sorted intervals (s)."""
    busy = sorted((f.onset_s, f.end_s + settings.grace_s) for f in faults)
    out: list[tuple[float, float]] = []
    a = settings.convergence_s
    for s, e in busy:
        if s > a:
            out.append((a, min(s, t_end_s)))
        a = max(a, e)
        if a >= t_end_s:
            break
    if a < t_end_s:
        out.append((a, t_end_s))
    return [(s, e) for s, e in out if e > s]


def false_alarms(changes: Sequence[DiagnosisChange], faults: Sequence[FaultWindow],
                 t_end_s: float, settings: MetricSettings = MetricSettings()) -> list[FalseAlarm]:
    """Alarms inside the fault-free intervals (one per episode and interval)."""
    out: list[FalseAlarm] = []
    episodes = alarm_episodes(changes, t_end_s)
    for a, b in fault_free_intervals(faults, t_end_s, settings):
        for ep in episodes:
            if ep.end_s <= a or ep.start_s >= b:
                continue
            t0 = max(ep.start_s, a)
            c = _state_at(ep.changes, t0) or ep.changes[0]
            out.append(FalseAlarm(t_s=t0, sensor=c.sensor, state=c.state,
                                  duration_s=min(ep.end_s, b) - t0))
    out.sort(key=lambda f: f.t_s)
    return out


# --------------------------------------------------------------------------- tracking
def wrap_pi(a: np.ndarray) -> np.ndarray:
    """Angle(s) wrapped to [-pi, pi) (rad)."""
    return (np.asarray(a, dtype=float) + math.pi) % (2.0 * math.pi) - math.pi


def rmse(error: np.ndarray) -> float | None:
    """Root mean square of the finite entries of ``error``; None when there are none."""
    e = np.asarray(error, dtype=float)
    e = e[np.isfinite(e)]
    if e.size == 0:
        return None
    return float(np.sqrt(np.mean(e * e)))


def tracking_errors(reference: np.ndarray, position: np.ndarray) -> np.ndarray:
    """``reference - position`` (N, 4) in AXES order (m, m, m, rad), psi wrapped."""
    r = np.asarray(reference, dtype=float)
    p = np.asarray(position, dtype=float)
    e = r - p
    e[:, 3] = wrap_pi(e[:, 3])
    return e


def tracking_rmse(t_s: np.ndarray, reference: np.ndarray, position: np.ndarray,
                  window_s: tuple[float, float]) -> dict[str, float | None]:
    """RMSE per axis of ``reference - position`` over ``t_s`` in [window_s[0], window_s[1]].

    ``t_s`` (N,) s; ``reference`` and ``position`` (N, 4) in AXES order (m, m, m, rad).
    Returns ``{x, y, z, psi}`` in m, m, m, rad (None where the window holds no sample).
    """
    t = np.asarray(t_s, dtype=float)
    m = (t >= window_s[0]) & (t <= window_s[1])
    e = tracking_errors(reference, position)[m]
    return {ax: rmse(e[:, i]) for i, ax in enumerate(AXES)}


def tracking_rmse_intervals(t_s: np.ndarray, reference: np.ndarray, position: np.ndarray,
                            intervals: Sequence[tuple[float, float]]) -> dict[str, float | None]:
    """RMSE per axis over the union of ``intervals`` (s), e.g. :func:`fault_free_intervals`.

    Same units and arrays as :func:`tracking_rmse`.
    """
    t = np.asarray(t_s, dtype=float)
    m = np.zeros(t.shape, dtype=bool)
    for a, b in intervals:
        m |= (t >= a) & (t <= b)
    e = tracking_errors(reference, position)[m]
    return {ax: rmse(e[:, i]) for i, ax in enumerate(AXES)}


def faulty_axis_rmse(t_s: np.ndarray, reference: np.ndarray, position: np.ndarray,
                     fault: FaultWindow, ftc: str, isolated_s: float | None = None,
                     settle_s: float = FTC_SETTLE_S) -> dict[str, Any]:
    """RMSE of the axis a fault corrupts, over the fault window (all axes if none maps).

    Returns ``{sensor, kind, onset_s, end_s, axis, rmse, unit, ftc, settled_window_s,
    rmse_settled}``: ``rmse`` over [onset_s, end_s]; ``rmse_settled`` over
    [isolated_s + settle_s, end_s] (what FTC achieves once it has switched; None without an
    isolation or when that window is empty).  Values in m (x, y, z) or rad (psi); with
    ``axis`` None they are per-axis dicts.
    """
    axis = tracked_axis(fault.sensor)
    per_axis = tracking_rmse(t_s, reference, position, (fault.onset_s, fault.end_s))
    settled_w = None
    settled: Any = None
    if isolated_s is not None and isolated_s + settle_s < fault.end_s:
        settled_w = [isolated_s + settle_s, fault.end_s]
        pa = tracking_rmse(t_s, reference, position, (settled_w[0], settled_w[1]))
        settled = pa[axis] if axis else pa
    return {"sensor": fault.sensor, "kind": fault.kind, "onset_s": fault.onset_s,
            "end_s": fault.end_s, "axis": axis,
            "rmse": per_axis[axis] if axis else per_axis,
            "unit": ("rad" if axis == "psi" else "m") if axis else "m|rad",
            "ftc": ftc, "settled_window_s": settled_w, "rmse_settled": settled}


# --------------------------------------------------------------------------- loop timing
def loop_stats(compute_ms: np.ndarray, cmd_source: np.ndarray | None = None,
               ticks_planned: int | None = None) -> dict[str, Any]:
    """Median and 99th percentile of the companion's compute time (ms), and dropped ticks.

    ``compute_ms`` per step (ms); ``cmd_source`` per plant tick (0 = fresh command, see
    plant_sim.logs); ``dropped`` = plant ticks not run on a fresh command (held, failsafe,
    unanswered) plus planned ticks never run.
    """
    c = np.asarray(compute_ms, dtype=float)
    c = c[np.isfinite(c)]
    dropped = None
    if cmd_source is not None:
        cs = np.asarray(cmd_source, dtype=float)
        dropped = int(np.sum(cs != 0))
        if ticks_planned is not None:
            dropped += max(0, int(ticks_planned) - cs.size)
    return {"median_ms": float(np.median(c)) if c.size else None,
            "p99_ms": float(np.percentile(c, 99)) if c.size else None,
            "dropped": dropped}


# --------------------------------------------------------------------------- summary
@dataclass
class RunRecords:
    """What the summary needs from one run, as arrays (see :func:`tools.runlog.load_run`)."""

    t_s: np.ndarray                       # (N,) s, companion step times joined with truth
    reference: np.ndarray                 # (N, 4) m, m, m, rad
    position: np.ndarray                  # (N, 4) true x, y, z, psi (m, m, m, rad)
    changes: list[DiagnosisChange]        # diagnosis change points
    faults: list[FaultWindow]
    t_end_s: float                        # end of the run (s)
    compute_ms: np.ndarray                # (N,) ms
    cmd_source: np.ndarray | None = None  # (ticks,) plant command source per tick
    ticks_planned: int | None = None
    ftc: str = "on"
    extra: dict[str, Any] = field(default_factory=dict)
    tilt_rad: np.ndarray | None = None    # (N,) true tilt on the ticks of t_s (rad)


def summarize(rec: RunRecords, settings: MetricSettings = MetricSettings(),
              wall_s: float | None = None) -> dict[str, Any]:
    """The SITL summary object (keys documented in tools/README.md)."""
    window = (settings.convergence_s, rec.t_end_s)
    faults = faults_in_run(rec.faults, rec.t_end_s)
    outcomes = [fault_outcome(rec.changes, f, rec.t_end_s, settings) for f in faults]
    out: dict[str, Any] = {
        "faults": [o.to_dict() for o in outcomes],
        "false_alarms": [fa.to_dict() for fa in
                         false_alarms(rec.changes, faults, rec.t_end_s, settings)],
        "tracking_rmse": tracking_rmse(rec.t_s, rec.reference, rec.position, window),
        "tracking_window_s": list(window),
        "tracking_rmse_fault_free": tracking_rmse_intervals(
            rec.t_s, rec.reference, rec.position,
            fault_free_intervals(faults, rec.t_end_s, settings)),
        "tracking_fault_free_intervals_s": [list(iv) for iv in
                                            fault_free_intervals(faults, rec.t_end_s, settings)],
        "tracking_rmse_faulty_axis": [
            faulty_axis_rmse(rec.t_s, rec.reference, rec.position, f, rec.ftc,
                             o.isolated_s if o.correct else None)
            for f, o in zip(faults, outcomes)],
        "loop": loop_stats(rec.compute_ms, rec.cmd_source, rec.ticks_planned),
        "loss_of_control": control_outcome(rec.t_s, rec.tilt_rad, rec.position, rec.reference,
                                           rec.changes),
        "wall_s": wall_s,
        "sim_s": rec.t_end_s,
        "ftc": rec.ftc,
        "metric_settings": {**settings.to_dict(), "ftc_settle_s": FTC_SETTLE_S,
                            "alarm_states": list(ALARM_STATES)},
    }
    out.update(rec.extra)
    return out
