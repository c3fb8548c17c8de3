"""Residual evaluation and the FDI decision (GOS incidence matrix, paper Table II).

Pure Python/numpy; called once per measurement set with the normalised residual norms of the
GOS observers (:attr:`companion.estimation.ObserverBank.gos_residual_norm`, residual k is
the observer that ignores monitored sensor k; by default the infinity norm of the weighted
residual ``W_j (y_j - C_j xhat_j)``, i.e. its largest component in channel-noise sigmas).

Statistic (per residual k), :class:`ResidualFilter`:
    a running median over ``median_window`` samples (default 3: a single-sample spike,
    however large, is removed), then an exponential moving RMS with time constant
    ``tau_s`` (default 0.2 s): ``s2 += a (m^2 - s2)``, ``a = 1 - exp(-dt / tau)``,
    statistic ``s = sqrt(s2)`` (dimensionless, like the residual norm).

Threshold rule (one threshold per residual), :func:`calibrate_thresholds`:
    ``threshold_k = margin x P99.9(s_k)`` with ``margin = 3`` and ``P99.9`` the 99.9th
    percentile of the statistic of residual k in a fault-free, disturbance-free (by default)
    linear simulation of the bank itself: the plant held at hover (two headings: the first
    scheduling vertex and the midpoint to the next, half the time each), every channel
    corrupted by white Gaussian noise of the design's ``gains.channels[*]['noise_std']``
    at ``gains.sample_time_s``, the observers started at the true state, the first
    ``5 tau + 1 s`` discarded.  The margin covers what the simulation leaves out (the
    nonlinear model, the disturbance d, reference steps).  The lower (clear) threshold is
    ``clear_ratio x threshold`` (default 0.5).

Decision, :class:`FaultDecision`:
    * convergence window: no residual can fire before ``t_conv_s`` (default 3 s) after the
      first update -- the paper's initial estimation error (0.2 m in y, 1.22 rad in psi) makes
      every residual large at first; the state is ``nominal`` meanwhile, and at its end the
      moving RMS restarts from the current sample so the transient does not leak past it;
    * persistence: residual k fires after ``persistence_samples`` (default 10, 40 ms at
      250 Hz) consecutive samples with ``s_k > threshold_k``;
    * hysteresis: a fired residual clears after ``s_k < clear_ratio threshold_k`` for
      ``clear_time_s`` (default 1 s) without interruption (``latch=True``: never clears);
    * isolation: the fired pattern (tuple of bools over the GOS residuals) is matched to the
      columns of the incidence matrix (a fault on sensor k fires every residual but k):
      no residual fired -> ``nominal``; a pattern that changed within the last
      ``stable_samples`` (default 25, 0.1 s) -> ``detected``; a stable pattern equal to
      column k -> ``isolated`` (sensor k); any other stable pattern -> ``ambiguous``.
      Once isolated on k, a pattern that is a non-empty subset of column k (residuals
      clearing one after the other as the fault ends) keeps ``isolated`` on k; more
      generally, residuals clearing never change the verdict of an episode (an ``ambiguous``
      episode stays ambiguous while it fades instead of passing through some column's
      pattern), only newly fired residuals do;
    * onset estimate: back-tracking, the time of the first sample after which the statistic
      stayed above the lower threshold up to the alarm (the earliest over the residuals of
      the episode); it lags the true onset by the filter delay (a fraction of ``tau_s``);
    * overrides (the I/O layer calls them): ``link-lost`` (:meth:`FaultDecision.set_link_lost`)
      wins over ``sensor-invalid`` (:meth:`FaultDecision.mark_sensor_invalid`), which wins
      over the residual verdict; the residual logic keeps running underneath.

Note on observability: a constant bias on the x or y position is indistinguishable from a
displacement (nothing else measures absolute horizontal position), so it shows in the
residuals only as a transient of the observers' time constants (the step, not the offset).
z and psi have redundant sources (baro, magnetometer) and show persistent residuals.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, replace
from typing import Final, Mapping, Sequence

import numpy as np

from design.conventions import IPSI, N_STATE
from design.gains import Gains

log = logging.getLogger(__name__)

__all__ = ["NOMINAL", "DETECTED", "ISOLATED", "AMBIGUOUS", "SENSOR_INVALID", "LINK_LOST",
           "STATES", "DecisionConfig", "Diagnosis", "ResidualFilter", "FaultDecision",
           "incidence_matrix", "match_pattern", "consistent_sensors", "calibrate_thresholds", "decision_from_gains"]

NOMINAL: Final[str] = "nominal"
DETECTED: Final[str] = "detected"
ISOLATED: Final[str] = "isolated"
AMBIGUOUS: Final[str] = "ambiguous"
SENSOR_INVALID: Final[str] = "sensor-invalid"
LINK_LOST: Final[str] = "link-lost"
#: The diagnosis states (the strings of the Zenoh schema, :data:`companion.schema.STATES`).
STATES: Final[tuple[str, ...]] = (NOMINAL, DETECTED, ISOLATED, AMBIGUOUS, SENSOR_INVALID,
                                  LINK_LOST)


@dataclass(frozen=True)
class DecisionConfig:
    """Tuning of the residual evaluation (defaults in one place; see the module docstring).

    Attributes
    ----------
    sample_time_s : nominal update period (s); sets the EMA coefficient.
    thresholds : per GOS residual (monitored_sensors order), dimensionless; ``None`` until
        calibrated (:func:`calibrate_thresholds`, :func:`decision_from_gains`).
    tau_s : time constant of the exponential moving RMS (s).
    median_window : samples of the running median before the EMA (odd, 1 = off).
    persistence_samples : consecutive samples above threshold before a residual fires.
    clear_ratio : lower threshold / threshold (hysteresis band).
    clear_time_s : continuous time below the lower threshold before a residual clears (s).
    stable_samples : samples the fired pattern must stay unchanged before isolating.
    t_conv_s : convergence window after the first update, no decision before it (s).
    latch : keep residuals fired until :meth:`FaultDecision.reset` (off by default).
    margin, percentile : of the threshold rule (used by :func:`calibrate_thresholds`).
    """

    sample_time_s: float = 0.004
    thresholds: tuple[float, ...] | None = None
    tau_s: float = 0.2
    median_window: int = 3
    persistence_samples: int = 10
    clear_ratio: float = 0.5
    clear_time_s: float = 1.0
    stable_samples: int = 25
    t_conv_s: float = 3.0
    latch: bool = False
    margin: float = 3.0
    percentile: float = 99.9

    def __post_init__(self) -> None:
        if not (self.sample_time_s > 0 and self.tau_s > 0):
            raise ValueError("sample_time_s and tau_s must be positive")
        if self.median_window < 1 or self.median_window % 2 == 0:
            raise ValueError(f"median_window must be odd and >= 1, got {self.median_window}")
        if self.persistence_samples < 1 or self.stable_samples < 1:
            raise ValueError("persistence_samples and stable_samples must be >= 1")
        if not 0.0 < self.clear_ratio <= 1.0:
            raise ValueError(f"clear_ratio must be in (0, 1], got {self.clear_ratio}")
        if self.thresholds is not None and not all(
                math.isfinite(t) and t > 0 for t in self.thresholds):
            raise ValueError(f"thresholds must be positive and finite, got {self.thresholds}")


@dataclass(frozen=True, slots=True)
class Diagnosis:
    """One decision (what the Zenoh diagnosis payload carries).

    Attributes
    ----------
    t_s : simulation time of the measurement set (s).
    state : one of :data:`STATES`.
    sensor : isolated sensor (``isolated``), invalid sensor (``sensor-invalid``), else None.
    onset_s : estimated onset of the current episode (s), None when nominal.
    fired : per GOS residual (monitored_sensors order), after persistence/hysteresis.
    statistics : smoothed statistic per GOS residual (dimensionless).
    thresholds : alarm threshold per GOS residual (dimensionless).
    changed : ``(state, sensor)`` differs from the previous diagnosis returned.
    candidates : sensors whose incidence column contains the fired pattern (empty if nominal).
    invalid_sensors : sensors currently marked invalid by the I/O layer.
    """

    t_s: float
    state: str
    sensor: str | None
    onset_s: float | None
    fired: tuple[bool, ...]
    statistics: tuple[float, ...]
    thresholds: tuple[float, ...]
    changed: bool
    candidates: tuple[str, ...] = ()
    invalid_sensors: tuple[str, ...] = ()


# --------------------------------------------------------------------------- pure helpers
def incidence_matrix(monitored_sensors: Sequence[str]) -> np.ndarray:
    """(n, n) bool, ``[j, k]`` = residual j fires for a fault on sensor k (paper Table II).

    Residual j is the observer that ignores sensor j, so column k is True except at row k.
    """
    n = len(monitored_sensors)
    return ~np.eye(n, dtype=bool)


def match_pattern(fired: Sequence[bool], incidence: np.ndarray) -> int | None:
    """Column of ``incidence`` equal to the fired pattern, or None (no exact match)."""
    f = np.asarray(fired, dtype=bool)
    hits = np.flatnonzero((incidence == f[:, None]).all(axis=0))
    return int(hits[0]) if hits.size == 1 else None


def consistent_sensors(fired: Sequence[bool], incidence: np.ndarray) -> tuple[int, ...]:
    """Columns whose pattern contains every fired residual (a superset of ``fired``)."""
    f = np.asarray(fired, dtype=bool)
    if not f.any():
        return ()
    return tuple(int(k) for k in np.flatnonzero((incidence | ~f[:, None]).all(axis=0)))


class ResidualFilter:
    """Running median (spike rejection) then exponential moving RMS, per residual.

    Parameters
    ----------
    n : number of residuals.
    sample_time_s : update period (s).
    tau_s : EMA time constant (s).
    median_window : odd window length (samples); 1 disables the median.
    """

    def __init__(self, n: int, sample_time_s: float, tau_s: float, median_window: int = 3) -> None:
        self.n = n
        self.alpha = 1.0 - math.exp(-sample_time_s / tau_s)
        self.window = median_window
        self.reset()

    def reset(self) -> None:
        self._hist: list[deque[float]] = [deque(maxlen=self.window) for _ in range(self.n)]
        self._s2 = [0.0] * self.n
        self._m = [0.0] * self.n
        self.statistic: list[float] = [0.0] * self.n

    def restart(self) -> None:
        """Restart the moving RMS from the last (median-filtered) sample: forget the past."""
        self._s2 = [m * m for m in self._m]
        self.statistic = [abs(m) for m in self._m]

    def update(self, values: Sequence[float] | np.ndarray) -> list[float]:
        """Feed one sample per residual (non-finite values count as 0); return the statistics."""
        vals = values.tolist() if isinstance(values, np.ndarray) else [float(v) for v in values]
        a, use_median, isfinite, sqrt = self.alpha, self.window > 1, math.isfinite, math.sqrt
        s2s, hist, stat = self._s2, self._hist, self.statistic
        for k in range(self.n):
            v = vals[k]
            if not isfinite(v):
                v = 0.0
            if use_median:
                h = hist[k]
                h.append(v)
                m = sorted(h)[len(h) // 2]
            else:
                m = v
            self._m[k] = m
            s2 = s2s[k] + a * (m * m - s2s[k])
            s2s[k] = s2
            stat[k] = sqrt(s2)
        return stat


# --------------------------------------------------------------------------- the decision
class FaultDecision:
    """GOS residual evaluation: persistence, hysteresis, isolation (see module docstring).

    Parameters
    ----------
    monitored_sensors : the GOS bank's sensors (``gains.monitored_sensors``), residual k <->
        sensor k.
    config : tuning; ``config.thresholds`` must be set (one per monitored sensor).
    """

    def __init__(self, monitored_sensors: Sequence[str], config: DecisionConfig) -> None:
        self.sensors: tuple[str, ...] = tuple(monitored_sensors)
        if config.thresholds is None:
            raise ValueError("DecisionConfig.thresholds is not set: calibrate them first "
                             "(companion.decision.calibrate_thresholds or decision_from_gains)")
        if len(config.thresholds) != len(self.sensors):
            raise ValueError(f"{len(config.thresholds)} thresholds for "
                             f"{len(self.sensors)} monitored sensors {self.sensors}")
        self.config = config
        self.thresholds: tuple[float, ...] = tuple(float(t) for t in config.thresholds)
        self._low = [config.clear_ratio * t for t in self.thresholds]
        self.incidence = incidence_matrix(self.sensors)
        self.filter = ResidualFilter(len(self.sensors), config.sample_time_s, config.tau_s,
                                     config.median_window)
        self._invalid: dict[str, None] = {}
        self._link_lost = False
        self._candidates: dict[tuple[bool, ...], tuple[str, ...]] = {}
        self.reset()

    def reset(self) -> None:
        """Back to the start (the convergence window starts again at the next update)."""
        n = len(self.sensors)
        self.filter.reset()
        self._t0: float | None = None
        self._converged = False
        self._fired = [False] * n
        self._above = [0] * n
        self._below_since: list[float | None] = [None] * n
        self._rise_t: list[float | None] = [None] * n   # first sample above low, this rise
        self._onset_k: list[float | None] = [None] * n
        self._pattern: tuple[bool, ...] = (False,) * n
        self._stable = 0
        self._shrinking = False
        self._fdi_state = NOMINAL
        self._fdi_sensor: str | None = None
        self._episode_onset: float | None = None
        self._last: Diagnosis | None = None
        self._t_last = 0.0

    # ------------------------------------------------------------------ overrides
    def mark_sensor_invalid(self, sensor: str) -> None:
        """Report that ``sensor`` (any failure unit, e.g. ``"baro"``) delivers no valid data."""
        if sensor not in self._invalid:
            log.info("sensor '%s' marked invalid", sensor)
        self._invalid[sensor] = None

    def clear_sensor_invalid(self, sensor: str | None = None) -> None:
        """``sensor`` valid again (None: all of them)."""
        if sensor is None:
            self._invalid.clear()
        else:
            self._invalid.pop(sensor, None)

    def set_link_lost(self, lost: bool) -> None:
        """The I/O layer's view of the MAVLink link (True: no measurement sets arrive)."""
        self._link_lost = bool(lost)

    @property
    def invalid_sensors(self) -> tuple[str, ...]:
        return tuple(self._invalid)

    # ------------------------------------------------------------------ the update
    def update(self, t_s: float, residual_norm_gos: Sequence[float]) -> Diagnosis:
        """One decision step.

        Parameters
        ----------
        t_s : simulation time of the measurement set (s).
        residual_norm_gos : (n_gos,) normalised residual norms of the GOS observers,
            monitored_sensors order (dimensionless).
        """
        cfg = self.config
        if self._t0 is None:
            self._t0 = t_s
        stats = self.filter.update(residual_norm_gos)
        converged = t_s - self._t0 >= cfg.t_conv_s
        if converged and not self._converged:
            # The initial-error transient must not leak past the window through the EMA's
            # memory: restart it from the current sample (a fault present now still shows).
            self._converged = True
            self.filter.restart()
            stats = self.filter.statistic
        if converged:
            self._step_residuals(t_s, stats)
        self._evaluate_pattern()
        self._t_last = t_s
        return self._emit(t_s)

    def _step_residuals(self, t_s: float, stats: list[float]) -> None:
        """Persistence, hysteresis and onset back-tracking of each residual (after t_conv)."""
        cfg = self.config
        rise, fired, above, below = self._rise_t, self._fired, self._above, self._below_since
        n_fire, t_clear, latch = cfg.persistence_samples, cfg.clear_time_s, cfg.latch
        for k, (s, thr, low) in enumerate(zip(stats, self.thresholds, self._low)):
            if s <= low:
                rise[k] = None
            elif rise[k] is None:
                rise[k] = t_s
            if not fired[k]:
                above[k] = above[k] + 1 if s > thr else 0
                if above[k] >= n_fire:
                    fired[k] = True
                    below[k] = None
                    self._onset_k[k] = rise[k] if rise[k] is not None else t_s
                    log.debug("residual %s fired at %.3f s (onset %.3f s)", self.sensors[k],
                              t_s, self._onset_k[k])
            elif not latch:
                if s < low:
                    if below[k] is None:
                        below[k] = t_s
                    elif t_s - below[k] >= t_clear:
                        fired[k] = False
                        above[k] = 0
                        self._onset_k[k] = None
                else:
                    below[k] = None

    def refresh(self, t_s: float) -> Diagnosis:
        """The current diagnosis with the overrides applied, without new residual data."""
        return self._emit(t_s)

    def _evaluate_pattern(self) -> None:
        pattern = tuple(self._fired)
        if pattern == self._pattern:
            self._stable += 1
        else:
            # Alarms ending never change an episode's verdict; only new alarms do.
            grew = any(p and not q for p, q in zip(pattern, self._pattern))
            self._shrinking = not grew
            self._pattern, self._stable = pattern, 1
        if not any(pattern):
            self._fdi_state, self._fdi_sensor, self._episode_onset = NOMINAL, None, None
            self._shrinking = False
            return
        if self._shrinking and self._fdi_state in (ISOLATED, AMBIGUOUS):
            return
        onsets = [o for o, f in zip(self._onset_k, pattern) if f and o is not None]
        if onsets:
            first = min(onsets)
            self._episode_onset = first if self._episode_onset is None else min(
                self._episode_onset, first)
        if self._fdi_state == ISOLATED and self._fdi_sensor is not None:
            k = self.sensors.index(self._fdi_sensor)
            if all(self.incidence[j, k] or not pattern[j] for j in range(len(pattern))):
                return  # a fault fading (or re-growing) within its own signature
        if self._stable < self.config.stable_samples:
            self._fdi_state, self._fdi_sensor = DETECTED, None
            return
        k = match_pattern(pattern, self.incidence)
        if k is None:
            if self._fdi_state != AMBIGUOUS:
                log.info("ambiguous residual pattern %s", pattern)
            self._fdi_state, self._fdi_sensor = AMBIGUOUS, None
        else:
            if self._fdi_state != ISOLATED or self._fdi_sensor != self.sensors[k]:
                log.info("fault isolated on sensor '%s'", self.sensors[k])
            self._fdi_state, self._fdi_sensor = ISOLATED, self.sensors[k]

    def _emit(self, t_s: float) -> Diagnosis:
        state, sensor = self._fdi_state, self._fdi_sensor
        onset = self._episode_onset if state != NOMINAL else None
        if self._link_lost:
            state, sensor = LINK_LOST, None
        elif self._invalid:
            state, sensor = SENSOR_INVALID, next(iter(self._invalid))
        prev = self._last
        changed = prev is None or prev.state != state or prev.sensor != sensor
        cand = self._candidates.get(self._pattern)
        if cand is None:
            cand = tuple(self.sensors[k] for k in consistent_sensors(self._pattern, self.incidence))
            self._candidates[self._pattern] = cand
        d = Diagnosis(t_s=float(t_s), state=state, sensor=sensor, onset_s=onset,
                      fired=self._pattern, statistics=tuple(self.filter.statistic),
                      thresholds=self.thresholds, changed=changed, candidates=cand,
                      invalid_sensors=tuple(self._invalid))
        self._last = d
        return d


# --------------------------------------------------------------------------- thresholds
def _fault_free_statistics(gains: Gains, seconds: float, rng: np.random.Generator,
                           config: DecisionConfig, noise_std: np.ndarray,
                           disturbance_amplitude: float, psi_rad: float,
                           residual_kind: str) -> np.ndarray:
    """(steps, n_gos) statistic of the GOS residuals in one fault-free linear run."""
    from companion.estimation import ObserverBank  # local: estimation imports nothing of us

    dt = gains.sample_time_s
    steps = int(round(seconds / dt))
    # The plant: linear hover model at the vertex nearest psi, x' = A x + R d (u = u0).
    i = int(np.argmin(np.abs(np.angle(np.exp(1j * (gains.vertices_rad - psi_rad))))))
    A, R = gains.A[i], gains.R[i]
    x = np.zeros(N_STATE)
    x[IPSI] = psi_rad
    x_dev = np.zeros(N_STATE)
    bank = ObserverBank(gains, x0=x.copy(), residual_kind=residual_kind)
    filt = ResidualFilter(len(gains.monitored_sensors), dt, config.tau_s, config.median_window)
    C = bank.C
    du = np.zeros(4)
    out = np.empty((steps, len(gains.monitored_sensors)))
    noise = rng.standard_normal((steps, len(noise_std))) * noise_std
    nd = R.shape[1]
    for k in range(steps):
        bank.correct(C @ (x + x_dev) + noise[k])
        out[k] = filt.update(bank.gos_residual_norm)
        bank.propagate(du)
        if disturbance_amplitude > 0.0:
            d = rng.uniform(-disturbance_amplitude, disturbance_amplitude, nd)
            # RK4 of the linear model over one step with d held (pure numpy, 4th order).
            f = lambda s: A @ s + R @ d  # noqa: E731 - local one-liner
            k1 = f(x_dev); k2 = f(x_dev + 0.5 * dt * k1)
            k3 = f(x_dev + 0.5 * dt * k2); k4 = f(x_dev + dt * k3)
            x_dev = x_dev + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    warm = int(round((5.0 * config.tau_s + 1.0) / dt))
    return out[min(warm, steps - 1):]


def calibrate_thresholds(gains: Gains, seconds: float = 60.0, seed: int = 0,
                         config: DecisionConfig | None = None,
                         noise_std: Mapping[str, float] | None = None,
                         disturbance_amplitude: float = 0.0,
                         headings_rad: Sequence[float] | None = None,
                         residual_kind: str | None = None) -> tuple[float, ...]:
    """Alarm thresholds per GOS residual from a fault-free linear simulation of the bank.

    ``threshold_k = config.margin x percentile(config.percentile) of the statistic of
    residual k`` (module docstring), maximised over the headings.

    Parameters
    ----------
    gains : the gain set the bank will run.
    seconds : simulated time in total (s), split evenly over the headings.
    seed : seed of the noise generator (the result is deterministic for a seed).
    config : supplies tau_s, median_window, margin, percentile (defaults if None).
    noise_std : per channel name, 1-sigma noise (state units) overriding the design's
        ``gains.channels[*]['noise_std']`` (e.g. a scenario's noise table).
    disturbance_amplitude : uniform disturbance d in [-a, a] through ``gains.R`` (state
        units/s), new sample every step; 0 (default) for measurement noise only.
    headings_rad : yaw angles of the hover runs (default: the first vertex and the midpoint
        between the first two vertices, where the blend is most mixed).
    residual_kind : the bank's residual scalar (``"peak"`` or ``"rms"``); must be the one
        the running bank uses (default: :data:`companion.estimation.DEFAULT_RESIDUAL_KIND`).

    Returns
    -------
    tuple of float, one per ``gains.monitored_sensors``.
    """
    from companion.estimation import DEFAULT_RESIDUAL_KIND

    cfg = config or DecisionConfig(sample_time_s=gains.sample_time_s)
    kind = residual_kind or DEFAULT_RESIDUAL_KIND
    sigma = np.array([float((noise_std or {}).get(c["name"], c["noise_std"]))
                      for c in gains.channels])
    if headings_rad is None:
        v = np.sort(np.asarray(gains.vertices_rad, dtype=float))
        headings_rad = (float(v[0]),) if v.size == 1 else (float(v[0]), float(0.5 * (v[0] + v[1])))
    rng = np.random.default_rng(seed)
    per = seconds / len(headings_rad)
    worst = np.zeros(len(gains.monitored_sensors))
    for psi in headings_rad:
        s = _fault_free_statistics(gains, per, rng, cfg, sigma, disturbance_amplitude, psi, kind)
        worst = np.maximum(worst, np.percentile(s, cfg.percentile, axis=0))
    thr = tuple(float(cfg.margin * w) for w in worst)
    log.info("calibrated GOS thresholds %s", dict(zip(gains.monitored_sensors,
                                                      (round(t, 3) for t in thr))))
    return thr


def decision_from_gains(gains: Gains, config: DecisionConfig | None = None,
                        seconds: float = 60.0, seed: int = 0,
                        **calibration: object) -> FaultDecision:
    """A :class:`FaultDecision` for ``gains``, calibrating thresholds if the config has none."""
    cfg = config or DecisionConfig()
    cfg = replace(cfg, sample_time_s=gains.sample_time_s)
    if cfg.thresholds is None:
        cfg = replace(cfg, thresholds=calibrate_thresholds(gains, seconds, seed, cfg,
                                                           **calibration))  # type: ignore[arg-type]
    return FaultDecision(gains.monitored_sensors, cfg)

