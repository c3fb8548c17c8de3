"""Residual evaluation and the FDI decision (GOS incidence matrix, paper Table II).

The per-step filter numerics are numba kernels compiled (or loaded from numba's cache) at
import, called once per measurement set by the compiled core with the normalised residual
norms of the GOS observers (:attr:`companion.estimation.ObserverBank.gos_residual_norm`,
residual k is the observer that ignores monitored sensor k; by default the infinity norm of the weighted
residual ``W_j (y_j - C_j xhat_j)``, i.e. its largest component in channel-noise sigmas)
and, for the default statistic, the weighted residual vectors themselves
(:attr:`companion.estimation.ObserverBank.gos_residual`).

Statistic (per residual k), ``DecisionConfig.statistic``:
    ``"rms"`` -- :class:`ResidualFilter` on the bank's residual norm: a running median over
    ``median_window`` samples (default 3: a single-sample spike, however large, is removed),
    then an exponential moving RMS with time constant ``tau_s`` (default 0.2 s):
    ``s2 += a (m^2 - s2)``, ``a = 1 - exp(-dt / tau)``, statistic ``s = sqrt(s2)``.

    ``"max"`` (default) -- the larger of two statistics, each relative to its own threshold,
    reported on the scale of the first: ``s_k = max(s_rms_k, s_mean_k x T_k / Tm_k)``, fired
    when ``s_k > T_k`` (i.e. when either part exceeds its threshold):

    * ``s_rms_k``: as ``"rms"``, but of the peak ``max_c |r_k,c|`` over the channels that
      measure the monitored states (``rms_states``, default x, y, z, psi: the position and
      yaw sensors and their redundant sources, baro and magnetometer), so that oscillating
      faults keep their sensitivity;
    * ``s_mean_k`` (:class:`MeanFilter`): per channel c of the weighted residual vector
      ``r_k = W_k (y - C xhat_k)`` a running median of 3, then an exponential moving *mean*
      ``mbar += a_m (m - mbar)`` (``tau_mean_s``, default 0.2 s); ``s_mean_k = max_c
      w_k,c |mbar_k,c|`` over the channels of ``mean_states`` (default x, y, z), with
      ``w_k,c = 1 / P99.9(|mbar_k,c|)`` from the calibration run, so each channel counts in
      units of its own noise floor.  An RMS does not average noise away (a bias of b sigma
      in one channel moves the RMS from about 1 to sqrt(1 + b^2)); the mean does: with
      tau = 0.2 s at 250 Hz it averages about 100 samples, so its noise floor is a fraction
      of a sigma and a bias of one to two sigma stands out.

    Channels left out, and why (measured on the ``realistic`` scenario, small_quad, wind):
    the kinematic channels (attitude, velocity, rates) carry the model mismatch of the
    hover model (wind gusts, tilts of 25-35 deg while a fault is being isolated) as slowly
    varying biases the noise-only calibration does not know: their moving means reached
    2-15 x their calibrated P99.9 fault-free (the velocities most, under the gusts), and
    the gyro channels drove the peak of the non-faulty residual ``no_y`` over its
    threshold after the y fault was isolated (one run in seven ended ``ambiguous``).  The yaw channels stay in the peak (a psi fault must
    show) but not in the mean: their means carried the yaw-model mismatch of manoeuvres
    (1.5 x threshold on ``no_y`` on ``paper`` after the y isolation, 0.97 x fault-free on
    ``realistic``).  A psi *bias* is therefore seen by the peak's moving RMS only.

    With the GOS bank the compiled core adds a third part, the kinematic drift test of
    :mod:`companion.drift_test` (each position channel against the integral of its velocity
    or heading rate; ``drift_*`` fields), as ``max(s_k, q_k^2 T_k)``: slow drifts that both parts miss.

Threshold rule (one threshold per statistic and residual), :func:`calibrate`:
    ``threshold_k = margin x P99.9(s_k)`` with ``margin = 3`` and ``P99.9`` the 99.9th
    percentile of the statistic of residual k in a fault-free linear simulation of the bank
    itself, driven by the disturbance process the design is for (``Gains.disturbance``, the
    gains file's record: the paper's d uniform +-0.5 m/s at 1 kHz through R = e1 by default,
    drawn by the plant's generator and averaged over each step; a file without the record:
    none) with its amplitude times ``disturbance_margin`` (1): the plant held at hover (two
    headings: the first scheduling vertex and the midpoint to the next, half the time each),
    every channel corrupted by white Gaussian noise of the design's
    ``gains.channels[*]['noise_std']`` and delivered at its own rate as the assembly
    delivers it (:func:`channel_periods`: a channel of ``rate_hz`` gets a fresh sample every
    ``n = round(1 / (rate_hz x sample_time_s))`` sets and is held, marked invalid, in
    between; every set without a ``rate_hz`` record), the observers started at the true
    state, the first ``5 tau + 1 s`` discarded.  For ``"max"`` the same run gives
    both thresholds ``T`` (the moving RMS of the restricted peak) and ``Tm`` (the weighted
    moving mean, computed after the channel weights ``w``).  The margin covers what the
    simulation leaves out (the nonlinear model, a disturbance beyond the margin's, reference
    steps).  The lower (clear) threshold is ``clear_ratio x threshold`` (default 0.5).
    Thresholds given in the config are used as given (the mean part only if its weights
    and thresholds are given too; otherwise the decision is ``"rms"``).

Decision (compiled, :func:`companion.core_kernels.decide`, whose docstring tables the
states and transitions): a convergence window of ``t_conv_s`` (default 3 s) after the first
set (no residual fires; at its end both filters restart from zero); persistence
(``persistence_samples`` consecutive samples above
threshold fire a residual), hysteresis (``clear_time_s`` below ``clear_ratio x threshold``
clears it, never with ``latch``); the fired pattern matched to the columns of the incidence
matrix (a fault on sensor k fires every residual but k): ``nominal`` / ``detected`` (the
pattern changed within ``stable_samples``) / ``isolated`` / ``ambiguous``; residuals
clearing never change an episode's verdict; the onset back-tracked to the first sample above
the lower threshold; overrides ``link-lost`` > ``sensor-invalid`` > the residual verdict.
:class:`FaultDecision` here is its configuration (thresholds, filter memory).

Note on observability: a constant bias on the x or y position is indistinguishable from a
displacement (nothing else measures absolute horizontal position), so it shows in the
residuals only as a transient of the observers' time constants (the step, not the offset).
z and psi have redundant sources (baro, magnetometer) and show persistent residuals.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace
from typing import Any, Final, Mapping, Sequence

import numpy as np
from numba import njit
from numba import types as nbtypes

from design.conventions import IPSI, N_STATE
from design.gains import Gains

log = logging.getLogger(__name__)

__all__ = ["NOMINAL", "DETECTED", "ISOLATED", "AMBIGUOUS", "SENSOR_INVALID", "LINK_LOST",
           "LOSS_OF_CONTROL", "STATES", "isolability_of", "verdict_table", "candidates_of", "STATISTICS", "DecisionConfig", "ResidualFilter", "MeanFilter",
           "FaultDecision", "mean_channel_mask", "incidence_matrix", "consistent_sensors",
           "calibrate_thresholds", "calibrate", "Calibration", "decision_from_gains",
           "channel_periods"]

NOMINAL: Final[str] = "nominal"
DETECTED: Final[str] = "detected"
ISOLATED: Final[str] = "isolated"
AMBIGUOUS: Final[str] = "ambiguous"
SENSOR_INVALID: Final[str] = "sensor-invalid"
LINK_LOST: Final[str] = "link-lost"
LOSS_OF_CONTROL: Final[str] = "loss-of-control"
#: The diagnosis states (the strings of the Zenoh schema, :data:`companion.schema.STATES`).
STATES: Final[tuple[str, ...]] = (NOMINAL, DETECTED, ISOLATED, AMBIGUOUS, SENSOR_INVALID,
                                  LINK_LOST, LOSS_OF_CONTROL)
#: Decision statistics (:attr:`DecisionConfig.statistic`).
STATISTICS: Final[tuple[str, ...]] = ("max", "rms")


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
    latch : keep residuals fired until the core is reset (off by default).
    margin, percentile : of the threshold rule (used by :func:`calibrate_thresholds`).
    statistic : ``"max"`` (default: the larger of the moving-RMS and the moving-mean
        statistics, each relative to its own threshold) or ``"rms"`` (moving RMS only).
        With ``"max"`` the mean part runs only once calibrated (``mean_weights`` and
        ``mean_thresholds`` set, :func:`decision_from_gains` does it); without them the
        decision is the moving RMS alone.
    tau_mean_s : time constant of the per-channel exponential moving mean (s).
    mean_states : states whose channels enter the moving mean (default x, y, z: the
        position channels; see the module docstring for why not psi).
    mean_weights : per GOS residual, per channel (``gains.channel_names`` order) the
        inverse of the calibrated P99.9 of that channel's |moving mean|; 0 where the
        channel is not used (not an input of the observer or not in ``mean_states``).
    mean_thresholds : per GOS residual, threshold of the weighted moving-mean statistic.
    rms_states : with ``"max"``: states whose channels enter the peak that the moving RMS
        evaluates (default x, y, z, psi: the monitored sensors' channels and their
        redundant sources); None: the bank's residual norm over every channel.
    rms_channels : per GOS residual, per channel, 1.0 where the channel enters that peak
        (set with the mean part by :func:`decision_from_gains`); None: every channel.
    gate_states : states whose channels are gated against outliers (glitches) before the
        bank's correction (companion.kernels.bank_gate); None: no gate.  The kinematic
        channels are left out for the reason the statistics leave them out, the states with
        a redundant source (z, psi) because the gate would keep out the good source.
    gate_margin : gate = margin x P99.9 of the channel's normalised one-step innovation
        ``|y_c - yhat_c| / sigma_c`` of the nominal observer in the calibration run.
    gate_hold_s : a channel gated this long without a break is re-admitted (s).
    far_gate_sigmas : the gate of the z channels (GNSS z, baro), in channel sigmas (0: not
        gated): far beyond the calibrated gates, only samples no sensor gives.
    gates : per channel (``gains.channel_names`` order) the gate in sigmas, 0 = not gated;
        None until calibrated (given thresholds without gates: no gate).
    gate_noise_std : per channel the 1-sigma noise (state units) the gates are counted in
        (the calibration's); set with ``gates``.
    isolation_hold : while a unit is isolated and FTC flies on an observer that does not
        read it, its channels are held out of every observer (companion.kernels.bank_gate's
        isolation hold): the others do not absorb the fault, and its end is seen at once.
    hold_exit_s : a hold ends after its samples have been back inside for this long (s).
    hold_backoff_s : a channel's hold ends that way at most once in this long (s); within
        it the isolation clears the usual way (a stuck sensor agreeing with a vehicle
        that holds still would flap).
    holds : per channel the isolation hold's limit in sigmas (0: never held), calibrated
        as the gates (``gate_margin`` x P99.9 of the one-step innovation) for the channels
        not gated; set with ``gates``.
    disturbance_margin : the calibration's disturbance amplitude over the design's.
    drift_channels, drift_tau_s, drift_tau_mean_s, drift_sigmas : the kinematic drift test
        (:mod:`companion.drift_test`): the position and heading channels tested against the
        integral of their rate (empty: no test), the tracker's and the moving
        mean's time constants (s), the threshold in stationary stds of the mean.
    drift_disturbance_factor : the drift test's thresholds hold for the design's
        disturbance with its amplitude times this.
    drift_mag_inclination_deg : the magnetometer heading's noise in the drift test
        includes the levelling error for a field of this inclination (deg).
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
    statistic: str = "max"
    tau_mean_s: float = 0.2
    mean_states: tuple[str, ...] = ("x", "y", "z")
    mean_weights: tuple[tuple[float, ...], ...] | None = None
    mean_thresholds: tuple[float, ...] | None = None
    rms_states: tuple[str, ...] | None = ("x", "y", "z", "psi")
    rms_channels: tuple[tuple[float, ...], ...] | None = None
    # x and y only: a state with two sources (z: GNSS z and baro; psi: ATTITUDE yaw and the
    # magnetometer) is not gated, because a fault on one source pulls the nominal prediction
    # toward it and the gate then holds out the *good* source (measured: a 5 m baro bias
    # gated GNSS z, the nominal followed the baro and every residual fired, isolated as
    # attitude|velocity, where without the gate it is `baro` in 0.05 s).
    gate_states: tuple[str, ...] | None = ("x", "y")
    gate_margin: float = 2.0
    gate_hold_s: float = 2.0
    #: the gate of the z channels (GNSS z, baro: two sources of one state), in channel
    #: sigmas: only samples no sensor gives (0: not gated)
    far_gate_sigmas: float = 100.0
    gates: tuple[float, ...] | None = None
    gate_noise_std: tuple[float, ...] | None = None
    isolation_hold: bool = True
    hold_exit_s: float = 0.5
    hold_backoff_s: float = 10.0
    holds: tuple[float, ...] | None = None
    #: the calibration run's disturbance is the design's (``Gains.disturbance``) with its
    #: amplitude times this (1: the disturbance designed for; ``margin`` covers the rest,
    #: a disturbance twice as large included: docs/fault-decision.md)
    disturbance_margin: float = 1.0
    #: the kinematic drift test (companion.drift_test): channels tested against the
    #: integral of their rate (empty: off), its tracker and mean time constants (s) and its
    #: threshold in stationary standard deviations of the mean
    drift_channels: tuple[str, ...] = ("x", "y", "z", "z_baro", "psi", "psi_mag")
    drift_tau_s: float = 4.0
    drift_tau_mean_s: float = 2.0
    drift_sigmas: float = 5.5
    #: the drift test's threshold is for the design's disturbance with its amplitude times
    #: this (a disturbance twice the design's, as the fast thresholds' margin covers)
    drift_disturbance_factor: float = 2.0
    #: the field inclination the magnetometer heading's levelling error is counted for
    drift_mag_inclination_deg: float = 70.0

    def __post_init__(self) -> None:
        if self.statistic not in STATISTICS:
            raise ValueError(f"statistic must be one of {STATISTICS}, got {self.statistic!r}")
        if not (self.drift_tau_s > 0 and self.drift_tau_mean_s > 0 and self.drift_sigmas > 0
                and self.drift_disturbance_factor >= 0):
            raise ValueError("drift_tau_s, drift_tau_mean_s and drift_sigmas must be positive "
                             "(drift_disturbance_factor >= 0)")
        if not self.tau_mean_s > 0:
            raise ValueError("tau_mean_s must be positive")
        if (self.mean_weights is None) != (self.mean_thresholds is None):
            raise ValueError("mean_weights and mean_thresholds go together (both or neither)")
        if self.mean_thresholds is not None and not all(
                math.isfinite(t) and t > 0 for t in self.mean_thresholds):
            raise ValueError(f"mean_thresholds must be positive and finite, got "
                             f"{self.mean_thresholds}")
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
        if not (self.gate_margin > 0 and self.gate_hold_s > 0):
            raise ValueError("gate_margin and gate_hold_s must be positive")
        if not (self.hold_backoff_s >= 0 and self.hold_exit_s >= 0):
            raise ValueError(f"hold_exit_s and hold_backoff_s must be >= 0, got "
                             f"{self.hold_exit_s}, {self.hold_backoff_s}")
        if self.holds is not None and (self.gates is None or len(self.holds) != len(self.gates)
                                       or not all(math.isfinite(h) and h >= 0
                                                  for h in self.holds)):
            raise ValueError("holds go with gates, one finite value >= 0 per channel")
        if self.gates is not None and not all(math.isfinite(g) and g >= 0 for g in self.gates):
            raise ValueError(f"gates must be finite and >= 0 (0: not gated), got {self.gates}")
        if (self.gates is None) != (self.gate_noise_std is None) or (
                self.gates is not None and len(self.gates) != len(self.gate_noise_std)):
            raise ValueError("gates and gate_noise_std go together, one value per channel")


# --------------------------------------------------------------------------- pure helpers
def incidence_matrix(monitored_sensors: Sequence[str]) -> np.ndarray:
    """(n, n) bool, ``[j, k]`` = residual j fires for a fault on sensor k (paper Table II).

    Residual j is the observer that ignores sensor j, so column k is True except at row k.
    """
    n = len(monitored_sensors)
    return ~np.eye(n, dtype=bool)


def consistent_sensors(fired: Sequence[bool], incidence: np.ndarray) -> tuple[int, ...]:
    """Columns whose pattern contains every fired residual (a superset of ``fired``)."""
    f = np.asarray(fired, dtype=bool)
    if not f.any():
        return ()
    return tuple(int(k) for k in np.flatnonzero((incidence | ~f[:, None]).all(axis=0)))


def isolability_of(gains: Gains) -> dict:
    """The design's isolability analysis of ``gains`` (:func:`design.isolability.analyse`):
    the gains file's own record when it describes this bank, else recomputed from the LPV
    vertices and the bank's channels (a file written before the record; numpy only)."""
    from design.isolability import analyse

    a = getattr(gains, "isolability", None)
    if a and tuple(a.get("monitored", ())) == tuple(gains.monitored_sensors):
        return a
    return analyse(np.asarray(gains.A), gains.channel_names, tuple(gains.monitored_sensors))


def verdict_table(gains: Gains) -> list[tuple[int, tuple[str, ...]]]:
    """(fired pattern as a bit mask over the GOS residuals, the failure units it points to)
    for every pattern some unit's fault produces (:func:`design.isolability.verdict_table`):
    one unit -> ``isolated`` on it; several -> ``isolated`` on their group (named
    ``"a|b"``), never on one of them."""
    a = isolability_of(gains)
    return [(int(v["mask"]), tuple(v["units"])) for v in a["verdicts"]]


def candidates_of(pattern: int, table: Sequence[tuple[int, tuple[str, ...]]]
                  ) -> tuple[str, ...]:
    """The units whose signature (in ``table``) contains every fired residual of
    ``pattern`` (exact matches first), each once."""
    if pattern == 0:
        return ()
    exact = [u for m, us in table if m == pattern for u in us]
    sup = [u for m, us in table if m != pattern and (pattern & ~m) == 0 for u in us]
    return tuple(dict.fromkeys(exact + sup))


# --------------------------------------------------------------------------- compiled kernels
# The per-step numerics (peak over channels, median, moving RMS, moving mean, combine) run as
# numba kernels on preallocated arrays: as Python lists and small numpy calls they cost tens
# of microseconds per control step, nearly all of it interpreter and call overhead on a few
# dozen numbers.  Explicit signatures compile them when this module is imported (or load them
# from numba's on-disk cache), so no lazy JIT compile can fall on the first control step (a
# lockstep plant waits at most 5 s for it).  No fastmath: the results must be those of plain
# IEEE float64 arithmetic in the order of the Python reference
# (tests/test_decision_kernels.py checks them against it).
#
# State lives in two C-contiguous float64 arrays, so that a decision step passes few
# arguments (numba unboxes each array argument, about 0.1 us apiece):
#   per residual, ``res`` (rows, n):  a ResidualFilter from row r0 = the ring of its last
#       ``window`` samples, then s2 (moving mean square), m (last median), the statistic
#       sqrt(s2), the sample count (in column 0; a float is exact up to 2^53 samples);
#       a MeanFilter from row m0 = its statistic, its sample count (column 0);
#   per channel, ``chan`` (rows, n, n_y): a MeanFilter from row c0 = the ring of its last
#       three samples, the median, the moving mean, the channel weights.
# A filter made alone owns its arrays; a FaultDecision puts both filters and its own rows
# (_DV_*) into one pair.  The filters keep (array, row) references, never views: copy.deepcopy
# and pickle (tools/inprocess.py copies a calibrated decision per run) keep references to
# one array shared, but turn a stored view into an unrelated copy.

_RF_S2, _RF_M, _RF_STAT, _RF_COUNT = 0, 1, 2, 3    # ResidualFilter rows after its ring
_RF_ROWS = 4                                         # ... so window + 4 rows in all
_MF_MED, _MF_MEAN, _MF_W = 3, 4, 5                   # MeanFilter per-channel rows (ring 0-2)
_MF_CHAN_ROWS = 6
_MF_STAT, _MF_COUNT = 0, 1                           # MeanFilter per-residual rows
_MF_RES_ROWS = 2
_USE_PEAK, _USE_MEAN, _RESTART = 1, 2, 4             # _decision_step flags


@njit(cache=True)
def _med3(a: float, b: float, c: float) -> float:
    # the numpy formula of the reference, max(min(a, b), min(max(a, b), c)); for finite
    # inputs it is one of the three values (the median), whatever their order
    lo = a if a < b else b
    hi = b if a < b else a
    hi = hi if hi < c else c
    return lo if lo > hi else hi


@njit(cache=True)
def _rf_feed(v: float, k: int, res: np.ndarray, r0: int, window: int, count: int,
             alpha: float) -> None:
    """Residual k's sample ``v`` into the ResidualFilter at row r0 (``count`` samples before)."""
    if not math.isfinite(v):
        v = 0.0
    res[r0 + count % window, k] = v
    filled = count + 1 if count < window else window   # the length of the reference's deque
    if filled == 1:
        m = v
    elif window == 3:
        m = _med3(res[r0, k], res[r0 + 1, k], res[r0 + 2, k]) if filled == 3 else \
            max(res[r0, k], res[r0 + 1, k])              # sorted of two: the upper one
    else:
        tmp = np.empty(filled)                           # sorted(window)[len // 2]
        for i in range(filled):
            x = res[r0 + i, k]
            j = i
            while j > 0 and tmp[j - 1] > x:
                tmp[j] = tmp[j - 1]
                j -= 1
            tmp[j] = x
        m = tmp[filled // 2]
    b = r0 + window
    res[b + _RF_M, k] = m
    s2 = res[b + _RF_S2, k]
    s2 = s2 + alpha * (m * m - s2)
    res[b + _RF_S2, k] = s2
    res[b + _RF_STAT, k] = math.sqrt(s2)


@njit(cache=True)
def _rf_restart_rows(res: np.ndarray, r0: int, window: int) -> None:
    """Moving RMS restarted from zero (s2 = 0, statistic 0; the median's ring is kept).

    From zero, not from the last sample: restarted from one sample, the statistic *is*
    that sample's |m| for the first samples after a restart, and one large sample at the
    end of the convergence window fired residuals (``realistic`` seeds 1533, 1579, 3.036 s);
    from zero it rises to its level within about tau, so a residual must stay large to fire.
    """
    b = r0 + window
    for k in range(res.shape[1]):
        res[b + _RF_S2, k] = 0.0
        res[b + _RF_STAT, k] = 0.0


@njit(cache=True)
def _rf_update(values: np.ndarray, res: np.ndarray, r0: int, window: int,
               alpha: float) -> None:
    """:meth:`ResidualFilter.update` on its rows."""
    c = r0 + window + _RF_COUNT
    count = int(res[c, 0])
    for k in range(res.shape[1]):
        _rf_feed(values[k], k, res, r0, window, count, alpha)
    res[c, 0] = count + 1


@njit(cache=True)
def _weighted_abs_max(x: np.ndarray, w: np.ndarray) -> float:
    """max_c w[c] |x[c]| of two rows, NaN if any product is NaN (as numpy's max)."""
    best = abs(x[0]) * w[0]
    for c in range(1, x.shape[0]):
        if math.isnan(best):
            break
        v = abs(x[c]) * w[c]
        if v > best or math.isnan(v):
            best = v
    return best


@njit(cache=True)
def _mf_stat(chan: np.ndarray, c0: int, res: np.ndarray, m0: int) -> None:
    """stat_k = max_c w[k, c] |mean[k, c]|, NaN if any product is NaN (as numpy's max)."""
    for k in range(chan.shape[1]):
        res[m0 + _MF_STAT, k] = _weighted_abs_max(chan[c0 + _MF_MEAN, k], chan[c0 + _MF_W, k])


@njit(cache=True)
def _mf_feed(r: np.ndarray, chan: np.ndarray, c0: int, res: np.ndarray, m0: int,
             alpha: float, window: int) -> None:
    """One (n, n_y) sample into the MeanFilter at rows c0 / m0 (non-finite entries: 0)."""
    n, ny = chan.shape[1], chan.shape[2]
    count = int(res[m0 + _MF_COUNT, 0])
    res[m0 + _MF_COUNT, 0] = count + 1
    slot = c0 + count % 3
    for k in range(n):
        for c in range(ny):
            v = r[k, c]
            if not math.isfinite(v):
                v = 0.0
            if window == 3:
                # before three samples the ring holds zeros (the reference does the same)
                chan[slot, k, c] = v
                v = _med3(chan[c0, k, c], chan[c0 + 1, k, c], chan[c0 + 2, k, c])
            chan[c0 + _MF_MED, k, c] = v
            mean = chan[c0 + _MF_MEAN, k, c]
            chan[c0 + _MF_MEAN, k, c] = mean + alpha * (v - mean)
    _mf_stat(chan, c0, res, m0)


@njit(cache=True)
def _mf_restart_rows(chan: np.ndarray, c0: int, res: np.ndarray, m0: int) -> None:
    """Moving mean restarted from zero, statistic recomputed."""
    chan[c0 + _MF_MEAN] = 0.0
    _mf_stat(chan, c0, res, m0)


#: FaultDecision rows of ``res`` after both filters' (offsets from _dv_row0(window)).
_DV_SCALE, _DV_LOW, _DV_STAT = 0, 1, 2
_DV_ROWS = 3
#: FaultDecision row of ``chan`` after the MeanFilter's: the peak's channel weights.
_PEAK_W = _MF_CHAN_ROWS


def _dv_row0(window: int) -> int:
    """First FaultDecision row of ``res``: after the ResidualFilter and MeanFilter rows."""
    return window + _RF_ROWS + _MF_RES_ROWS


# Inputs typed read-only ('A' layout): a writable or read-only, contiguous or strided array
# then matches the one compiled signature (with explicit signatures numba compiles nothing
# more; a call that matched none would fail).
_IN2 = nbtypes.Array(nbtypes.float64, 2, "A", readonly=True)
_IN1 = nbtypes.Array(nbtypes.float64, 1, "A", readonly=True)


@njit(nbtypes.int64(_IN2, _IN1, nbtypes.float64[:, ::1], nbtypes.float64[:, :, ::1],
                    nbtypes.float64, nbtypes.float64, nbtypes.int64, nbtypes.int64,
                    nbtypes.int64), cache=True)
def _decision_step(r: np.ndarray, norms: np.ndarray, res: np.ndarray, chan: np.ndarray,
                   alpha: float, alpha_mean: float, window: int, mean_window: int,
                   flags: int) -> int:
    """The filters of one decision step (:func:`companion.core_kernels.decide`) on the
    decision's arrays.

    Moving RMS (ResidualFilter at row 0 of ``res``) of the restricted peak
    (``flags & _USE_PEAK``: ``max_c w[k, c] |r[k, c]|`` with the weights in
    ``chan[_PEAK_W]``, NaN if a product is NaN, as numpy's max) or of ``norms``; moving mean
    of ``r`` (``flags & _USE_MEAN``: MeanFilter at row 0 of ``chan`` and row window + 4 of
    ``res``); ``flags & _RESTART``: both restarted after the update (the end of the
    convergence window); then ``s_k = max(rms_k, mean_k x scale_k)`` into the _DV_STAT row.
    Returns the bit mask of the statistics not below their lower threshold (bit k:
    ``not s_k <= low_k``, so NaN counts as above).
    """
    n = res.shape[1]
    m0 = window + _RF_ROWS
    d0 = m0 + _MF_RES_ROWS
    count = int(res[window + _RF_COUNT, 0])
    for k in range(n):
        if flags & _USE_PEAK:
            v = _weighted_abs_max(r[k], chan[_PEAK_W, k])
        else:
            v = norms[k]
        _rf_feed(v, k, res, 0, window, count, alpha)
    res[window + _RF_COUNT, 0] = count + 1
    use_mean = (flags & _USE_MEAN) != 0
    if use_mean:
        _mf_feed(r, chan, 0, res, m0, alpha_mean, mean_window)
    if flags & _RESTART:
        _rf_restart_rows(res, 0, window)
        if use_mean:
            _mf_restart_rows(chan, 0, res, m0)
    up = 0
    for k in range(n):
        s = res[window + _RF_STAT, k]
        if use_mean:
            sm = res[m0 + _MF_STAT, k] * res[d0 + _DV_SCALE, k]
            if not s >= sm:
                s = sm
        res[d0 + _DV_STAT, k] = s
        if not s <= res[d0 + _DV_LOW, k]:
            up |= 1 << k
    return up


# --------------------------------------------------------------------------- filters
class ResidualFilter:
    """Running median (spike rejection) then exponential moving RMS, per residual.

    State in preallocated arrays, updated by a compiled kernel; :attr:`statistic` is a live
    (n,) view of it (updated in place by every update, as the list it replaced was).

    Parameters
    ----------
    n : number of residuals.
    sample_time_s : update period (s).
    tau_s : EMA time constant (s).
    median_window : odd window length (samples); 1 disables the median.  Before the window
        is full the median is over the samples so far (the upper middle of an even count).
    _state : (res, row) to keep the state in rows row.. of a shared (rows, n) array (the
        layout above the kernels); None: own array.
    """

    def __init__(self, n: int, sample_time_s: float, tau_s: float, median_window: int = 3,
                 *, _state: tuple[np.ndarray, int] | None = None) -> None:
        if median_window < 1 or median_window % 2 == 0:
            raise ValueError(f"median_window must be odd and >= 1, got {median_window}")
        self.n = n
        self.alpha = 1.0 - math.exp(-sample_time_s / tau_s)
        self.window = median_window
        self._res, self._r0 = _state if _state is not None else (
            np.zeros((median_window + _RF_ROWS, n)), 0)
        self.reset()

    @property
    def statistic(self) -> np.ndarray:
        """(n,) current statistics: a view of the state."""
        return self._res[self._r0 + self.window + _RF_STAT]

    def reset(self) -> None:
        self._res[self._r0:self._r0 + self.window + _RF_ROWS] = 0.0

    def restart(self) -> None:
        """Restart the moving RMS from zero: forget the past (the median's ring is kept)."""
        _rf_restart_rows(self._res, self._r0, self.window)

    def update(self, values: Sequence[float] | np.ndarray) -> np.ndarray:
        """Feed one sample per residual (non-finite values count as 0); return the statistics
        (:attr:`statistic`, updated in place)."""
        v = np.asarray(values, dtype=np.float64)
        if v.shape != (self.n,):
            raise ValueError(f"expected {self.n} residual values, got shape {v.shape}")
        _rf_update(v, self._res, self._r0, self.window, self.alpha)
        return self.statistic


class MeanFilter:
    """Per-channel running median of 3 then exponential moving mean of residual vectors.

    Statistic of row k: ``max_c w[k, c] |m[k, c]|`` with ``m`` the moving mean of the
    (median-filtered) weighted residual ``W_k (y - C xhat_k)`` and ``w`` the channel weights
    (0 drops a channel).  Everything is preallocated; an update is one compiled kernel call
    on (n, n_y) arrays.

    Parameters
    ----------
    weights : (n, n_y) channel weights (row k: GOS residual k).
    sample_time_s, tau_s : update period and EMA time constant (s).
    median_window : 3 (per-channel median of the last three samples) or 1 (off).
    _state : (chan, c0, res, m0) to keep the state in shared arrays (the layout above the
        kernels); None: own arrays.
    """

    def __init__(self, weights: np.ndarray | Sequence[Sequence[float]], sample_time_s: float,
                 tau_s: float, median_window: int = 3, *,
                 _state: tuple[np.ndarray, int, np.ndarray, int] | None = None) -> None:
        w = np.array(weights, dtype=float)
        if w.ndim != 2:
            raise ValueError("weights must be (n_residuals, n_channels)")
        if median_window not in (1, 3):
            raise ValueError(f"MeanFilter supports a median window of 1 or 3, got {median_window}")
        self.alpha = 1.0 - math.exp(-sample_time_s / tau_s)
        self.window = median_window
        self._shape: tuple[int, int] = w.shape
        if _state is None:
            _state = (np.zeros((_MF_CHAN_ROWS,) + w.shape), 0,
                      np.zeros((_MF_RES_ROWS, w.shape[0])), 0)
        self._chan, self._c0, self._res, self._m0 = _state
        self.weights = w
        self.reset()

    @property
    def weights(self) -> np.ndarray:
        """(n, n_y) channel weights (a view of the state)."""
        return self._chan[self._c0 + _MF_W]

    @weights.setter
    def weights(self, value: np.ndarray | Sequence[Sequence[float]]) -> None:
        self._chan[self._c0 + _MF_W] = value

    @property
    def statistic(self) -> np.ndarray:
        """(n,) current statistics: a view of the state (updated in place)."""
        return self._res[self._m0 + _MF_STAT]

    def reset(self) -> None:
        self._chan[self._c0:self._c0 + _MF_MEAN + 1] = 0.0     # ring, median, mean
        self._res[self._m0:self._m0 + _MF_RES_ROWS] = 0.0

    def restart(self) -> None:
        """Restart the moving mean from zero (no evidence yet): forget the past.

        Not from the last sample, as the moving RMS does: one sample of noise is about one
        sigma per channel, many times the noise floor of the mean.
        """
        _mf_restart_rows(self._chan, self._c0, self._res, self._m0)

    @property
    def mean(self) -> np.ndarray:
        """(n, n_y) current moving means (a copy)."""
        return self._chan[self._c0 + _MF_MEAN].copy()

    def update(self, residuals: np.ndarray) -> np.ndarray:
        """Feed one (n, n_y) residual sample (non-finite entries count as 0); the statistics."""
        r = np.asarray(residuals, dtype=np.float64)
        if r.shape != self._shape:
            raise ValueError(f"expected residuals of shape {self._shape}, got {r.shape}")
        _mf_feed(r, self._chan, self._c0, self._res, self._m0, self.alpha, self.window)
        return self.statistic


def mean_channel_mask(gains: Gains, states: Sequence[str]) -> np.ndarray:
    """(n_gos, n_y) bool: channel c enters residual k's moving mean.

    True where GOS observer k uses channel c and the channel measures one of ``states``.
    """
    wanted = set(states)
    by_state = np.array([c["state"] in wanted for c in gains.channels])
    col = {n: j for j, n in enumerate(gains.channel_names)}
    obs = {o.name: o for o in gains.observers}
    from design.gains import observer_name  # local: keep the import list short
    mask = np.zeros((len(gains.monitored_sensors), len(gains.channels)), dtype=bool)
    for k, s in enumerate(gains.monitored_sensors):
        for c in obs[observer_name(s)].channels:
            mask[k, col[c]] = True
    return mask & by_state[None, :]


# --------------------------------------------------------------------------- the decision
class FaultDecision:
    """The configured fault decision: thresholds, incidence, filter memory (its layout).

    What the compiled core needs to run the decision (:func:`companion.core_kernels.decide`,
    where the persistence, hysteresis and isolation state machine is written, once):
    the thresholds and lower thresholds, the incidence matrix, and the filters' state arrays
    ``_res`` / ``_chan`` (layout above the kernels) with the kernel scalars.
    :func:`companion.core_kernels.build_memory` copies them; this object is never advanced.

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
        n = len(self.sensors)
        self.config = config
        self.thresholds: tuple[float, ...] = tuple(float(t) for t in config.thresholds)
        self._low = [config.clear_ratio * t for t in self.thresholds]
        self.incidence = incidence_matrix(self.sensors)
        #: per channel gate in sigmas (0: not gated; empty: no gate)
        self.gates: tuple[float, ...] = tuple(config.gates or ())
        self.gate_noise_std: tuple[float, ...] = tuple(config.gate_noise_std or ())
        #: per channel isolation hold limit in sigmas (0: never held; empty: none)
        self.holds: tuple[float, ...] = tuple(config.holds or ())
        mean_on = config.statistic == "max" and config.mean_thresholds is not None
        if mean_on and (len(config.mean_thresholds) != n or len(config.mean_weights or ()) != n):
            raise ValueError("mean_weights / mean_thresholds need one row per monitored "
                             f"sensor {self.sensors}")
        self._rms_w: np.ndarray | None = None
        if mean_on and config.rms_channels is not None:
            self._rms_w = np.array(config.rms_channels, dtype=float)
            if self._rms_w.shape != np.shape(config.mean_weights):
                raise ValueError("rms_channels must have the shape of mean_weights")
        # One pair of state arrays for both filters and the kernel's own rows (layout above
        # the kernels): one decision step is then a single kernel call with four arrays.
        window = config.median_window
        self._res = np.zeros((_dv_row0(window) + _DV_ROWS, n))
        self._chan = np.zeros((_MF_CHAN_ROWS + 1,) + (np.shape(config.mean_weights)
                                                      if mean_on else (1, 1)))
        self.filter = ResidualFilter(n, config.sample_time_s, config.tau_s, window,
                                     _state=(self._res, 0))
        self.mean_filter: MeanFilter | None = None
        self._mean_scale: list[float] = []
        d0 = _dv_row0(window)
        self._res[d0 + _DV_LOW] = self._low
        if mean_on:
            self.mean_filter = MeanFilter(config.mean_weights, config.sample_time_s,
                                          config.tau_mean_s, min(window, 3),
                                          _state=(self._chan, 0, self._res,
                                                  window + _RF_ROWS))
            # the moving-mean statistic expressed on the scale of the RMS threshold
            self._mean_scale = [t / m for t, m in zip(self.thresholds, config.mean_thresholds)]
            self._res[d0 + _DV_SCALE] = self._mean_scale
        if self._rms_w is not None:
            self._chan[_PEAK_W] = self._rms_w
        self._stat_row = d0 + _DV_STAT
        self._flags = ((_USE_PEAK if self._rms_w is not None else 0)
                       | (_USE_MEAN if mean_on else 0))
        # kernel scalars, read once per step (attribute chains cost as much as the maths)
        self._alpha, self._window = self.filter.alpha, self.filter.window
        self._alpha_mean = 0.0 if self.mean_filter is None else self.mean_filter.alpha
        self._t_conv = config.t_conv_s
        self._mean_window = 1 if self.mean_filter is None else self.mean_filter.window
        self.reset()

    def reset(self) -> None:
        """The filters back to their start (statistics zero)."""
        self.filter.reset()
        if self.mean_filter is not None:
            self.mean_filter.reset()
        self._res[self._stat_row] = 0.0

    @property
    def uses_residual_vectors(self) -> bool:
        """True when the moving-mean part runs (it needs the GOS residual vectors)."""
        return self.mean_filter is not None


# --------------------------------------------------------------------------- thresholds
def _fault_free_run(gains: Gains, seconds: float, rng: np.random.Generator,
                    config: DecisionConfig, noise_std: np.ndarray,
                    disturbance: Mapping[str, Any] | None, psi_rad: float,
                    residual_kind: str, means: bool = False,
                    rms_channels: np.ndarray | None = None,
                    periods: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """One fault-free linear run of the bank, warm-up discarded.

    ``periods``: (n_y,) sets between two fresh samples of each channel
    (:func:`channel_periods`); a channel with n > 1 is delivered as the assembly delivers
    it (:func:`_deliver`: fresh at the sets k with ``k % n == 0``, held and invalid in
    between); None: every channel fresh in every set.

    ``disturbance``: the process record of the gains file (``Gains.disturbance``: kind,
    amplitude, rate_hz, correlation_time_s) driving ``x' = A x + R w`` with ``w`` the
    process averaged over each step (:func:`shared.disturbance.step_means`, the plant's
    generator); None or kind ``none``: measurement noise only.

    Returns the (steps, n_gos) moving-RMS statistic (of the bank's residual norm, or with
    ``rms_channels`` (n_gos, n_y) of the peak over those channels), if ``means`` the
    (steps, n_gos, n_y) absolute per-channel moving means of the GOS residuals (else None),
    and the (steps, n_y) normalised one-step innovations ``|y_c - yhat_c| / sigma_c`` of
    the nominal observer (companion.kernels.bank_gate, gating off).
    """
    from companion import kernels  # local: estimation imports nothing of us
    from companion.estimation import ObserverBank
    from design.gains import observer_name

    dt = gains.sample_time_s
    steps = int(round(seconds / dt))
    # The plant: linear hover model at the vertex nearest psi, x' = A x + R d (u = u0).
    i = int(np.argmin(np.abs(np.angle(np.exp(1j * (gains.vertices_rad - psi_rad))))))
    A, R = gains.A[i], gains.R[i]
    x = np.zeros(N_STATE)
    x[IPSI] = psi_rad
    x_dev = np.zeros(N_STATE)
    bank = ObserverBank(gains, x0=x.copy(), residual_kind=residual_kind)
    n_gos = len(gains.monitored_sensors)
    filt = ResidualFilter(n_gos, dt, config.tau_s, config.median_window)
    C = bank.C
    du = np.zeros(4)
    out = np.empty((steps, n_gos))
    vec = np.empty((steps, n_gos, bank.n_y)) if (means or rms_channels is not None) else None
    noise = rng.standard_normal((steps, len(noise_std))) * noise_std
    w = _disturbance_steps(disturbance, R, dt, steps, rng)
    ny = bank.n_y
    gate = np.zeros((kernels.G_ROWS, ny))
    gate[kernels.G_INV_SIGMA] = np.where(noise_std > 0, 1.0 / np.where(noise_std > 0,
                                                                       noise_std, 1.0), 0.0)
    gate[kernels.G_SINCE] = np.nan
    nu = np.zeros((steps, ny))
    y_sub = np.zeros(ny)
    nominal = bank.index(observer_name(None))
    valid = np.ones(ny, dtype=bool)
    every = None if periods is None or not (np.asarray(periods) > 1).any() \
        else np.asarray(periods, dtype=np.int64)
    held = np.zeros(ny)
    for k in range(steps):
        yk = C @ (x + x_dev) + noise[k]
        if every is not None:
            yk = _deliver(k, yk, every, held, valid)
        if k > 0:                  # (the first set initialises the bank)
            kernels.bank_gate(k * dt, yk, valid, nominal, False, 1.0, 0.5, 1, 0, 0, 1.0, 1.0,
                              gate,
                              bank._fmem, bank._imem, y_sub)
            nu[k] = gate[kernels.G_NU]
        bank.correct(yk, valid)
        if vec is None:
            out[k] = filt.update(bank.gos_residual_norm)
        else:
            vec[k] = bank.gos_residual   # the filters run vectorised after the loop
        bank.propagate(du)
        if w is not None:
            wk = w[k]
            # RK4 of the linear model over one step with R d held at its mean (4th order).
            f = lambda s: A @ s + wk  # noqa: E731 - local one-liner
            k1 = f(x_dev); k2 = f(x_dev + 0.5 * dt * k1)
            k3 = f(x_dev + 0.5 * dt * k2); k4 = f(x_dev + dt * k3)
            x_dev = x_dev + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    mout = None
    if vec is not None:
        # The same filters as ResidualFilter / MeanFilter, along the time axis at once; they
        # differ from the step-by-step ones only by the start of the median window, a
        # transient that decays as (1 - a)^k (below 1e-5 after 2 s, inside the warm-up).
        a = 1.0 - math.exp(-dt / config.tau_s)
        peak = np.abs(vec).max(axis=2) if rms_channels is None else \
            (np.abs(vec) * rms_channels).max(axis=2)
        out[:] = np.sqrt(_ema(_median3(peak) ** 2 if config.median_window == 3 else
                              peak ** 2, a))
        if means:
            am = 1.0 - math.exp(-dt / config.tau_mean_s)
            mout = np.abs(_ema(_median3(vec) if config.median_window >= 3 else vec, am))
    warm = min(int(round((5.0 * max(config.tau_s, config.tau_mean_s) + 1.0) / dt)), steps - 1)
    return out[warm:], (None if mout is None else mout[warm:]), nu[warm:]


def channel_periods(gains: Gains, rates_hz: Mapping[str, float] | None = None) -> np.ndarray:
    """(n_y,) int64: the sets between two fresh samples of each channel of ``gains``.

    ``n_c = round(1 / (rate_hz_c x gains.sample_time_s))`` with ``rate_hz_c`` (Hz) from
    ``rates_hz`` (by channel name) or the channel record's ``rate_hz`` (the rate the design
    was told the stream refreshes it at, ``python -m design --channel-rates``; the
    ``realistic`` barometer and magnetometer: 50 Hz, n = 5 at 250 Hz); 1 (every set)
    without either (a gains file written before the record).  ValueError for a rate that is
    not positive and finite or above the set rate.
    """
    dt = float(gains.sample_time_s)
    out = np.ones(len(gains.channels), dtype=np.int64)
    for c, ch in enumerate(gains.channels):
        rate = (rates_hz or {}).get(ch["name"], ch.get("rate_hz"))
        if rate is None:
            continue
        rate = float(rate)
        if not (math.isfinite(rate) and rate > 0 and rate * dt <= 1.0 + 1e-9):
            raise ValueError(f"channel {ch['name']}: rate_hz must be positive and at most the "
                             f"set rate {1.0 / dt:g} Hz, got {rate}")
        out[c] = max(1, int(round(1.0 / (rate * dt))))
    return out


def _deliver(k: int, y: np.ndarray, periods: np.ndarray, held: np.ndarray,
             valid: np.ndarray) -> np.ndarray:
    """Set k of the calibration run as the assembly delivers it: channel c is fresh
    (``valid[c]``, ``held[c] = y[c]``) when ``k % periods[c] == 0`` and otherwise keeps its
    last fresh value, invalid.  ``held`` and ``valid`` (n_y,) are updated in place; returns
    ``held`` (so a sample is ``y`` of the last set k' <= k with ``k' % n == 0``)."""
    np.equal(k % periods, 0, out=valid)
    np.copyto(held, y, where=valid)
    return held


def _disturbance_steps(disturbance: Mapping[str, Any] | None, R: np.ndarray, dt: float,
                       steps: int, rng: np.random.Generator) -> np.ndarray | None:
    """(steps, 12) ``R d`` per step of the calibration run, or None without a disturbance."""
    from shared.disturbance import step_means
    from shared.scenario import DisturbanceSpec

    if not disturbance or disturbance.get("kind", "none") == "none" \
            or not float(disturbance.get("amplitude", 0.0)) > 0.0:
        return None
    spec = DisturbanceSpec(kind=str(disturbance["kind"]),
                           amplitude=float(disturbance["amplitude"]),
                           rate_hz=int(disturbance["rate_hz"]),
                           matrix=tuple(tuple(float(v) for v in col) for col in R.T),
                           matrix_name="gains",
                           correlation_time_s=float(disturbance.get("correlation_time_s", 0.0)))
    return step_means(spec, dt, steps, rng)


def _median3(x: np.ndarray) -> np.ndarray:
    """Running median of the last three samples along axis 0 (the first two: as available)."""
    b = np.concatenate((x[:1], x[:-1]))
    c = np.concatenate((x[:1], x[:1], x[:-2]))
    return np.maximum(np.minimum(x, b), np.minimum(np.maximum(x, b), c))


def _ema(x: np.ndarray, alpha: float, block: int = 256) -> np.ndarray:
    """``m[k] = m[k-1] + alpha (x[k] - m[k-1])`` along axis 0 from ``m[-1] = 0``.

    Blockwise closed form (one small matrix product per block of ``block`` samples).
    """
    n = x.shape[0]
    flat = x.reshape(n, -1)
    out = np.empty_like(flat)
    q = 1.0 - alpha
    i = np.arange(block)
    lag = i[:, None] - i[None, :]
    T = np.where(lag >= 0, alpha * q ** np.maximum(lag, 0), 0.0)     # (block, block)
    carry_w = q ** (i + 1.0)                                          # decay of the carry
    carry = np.zeros(flat.shape[1])
    for s0 in range(0, n, block):
        xb = flat[s0:s0 + block]
        m = xb.shape[0]
        yb = T[:m, :m] @ xb + carry_w[:m, None] * carry[None, :]
        out[s0:s0 + m] = yb
        carry = yb[-1]
    return out.reshape(x.shape)


def _fault_free_statistics(gains: Gains, seconds: float, rng: np.random.Generator,
                           config: DecisionConfig, noise_std: np.ndarray,
                           disturbance: Mapping[str, Any] | None, psi_rad: float,
                           residual_kind: str) -> np.ndarray:
    """(steps, n_gos) moving-RMS statistic of the GOS residuals in one fault-free linear run."""
    return _fault_free_run(gains, seconds, rng, config, noise_std, disturbance,
                           psi_rad, residual_kind)[0]


@dataclass(frozen=True)
class Calibration:
    """What :func:`calibrate` returns (see the module docstring for the rule).

    Attributes
    ----------
    thresholds : per GOS residual, threshold of the moving-RMS statistic.
    rms_channels : per GOS residual, per channel, 1.0 where the channel enters the peak of
        the moving RMS; None: every channel (the bank's residual norm).
    mean_weights : per GOS residual, per channel, ``1 / P99.9(|moving mean|)`` (0: unused);
        None when not calibrated.
    mean_thresholds : per GOS residual, threshold of the weighted moving-mean statistic.
    gates : per channel, the outlier gate in sigmas (0: not gated); None without
        ``gate_states``.
    gate_noise_std : per channel, the sigma the gates count in (the run's noise).
    holds : per channel, the isolation hold's limit in sigmas (0: never held: the gated
        channels); None without ``gate_states``.
    """

    thresholds: tuple[float, ...]
    mean_weights: tuple[tuple[float, ...], ...] | None = None
    mean_thresholds: tuple[float, ...] | None = None
    rms_channels: tuple[tuple[float, ...], ...] | None = None
    gates: tuple[float, ...] | None = None
    gate_noise_std: tuple[float, ...] | None = None
    holds: tuple[float, ...] | None = None


def calibrate(gains: Gains, seconds: float = 60.0, seed: int = 0,
              config: DecisionConfig | None = None,
              noise_std: Mapping[str, float] | None = None,
              disturbance: Mapping[str, Any] | None = None,
              headings_rad: Sequence[float] | None = None,
              residual_kind: str | None = None,
              means: bool | None = None,
              rates_hz: Mapping[str, float] | None = None) -> Calibration:
    """Thresholds (and moving-mean weights) from a fault-free linear simulation of the bank.

    Parameters as :func:`calibrate_thresholds`; ``means`` (default: ``config.statistic ==
    "max"``) also calibrates the moving-mean statistic from the same simulated run, and
    then the moving RMS is that of the peak over the channels of ``config.rms_states``
    (:attr:`DecisionConfig.rms_states`; all channels if None).
    """
    from companion.estimation import DEFAULT_RESIDUAL_KIND

    cfg = config or DecisionConfig(sample_time_s=gains.sample_time_s)
    kind = residual_kind or DEFAULT_RESIDUAL_KIND
    with_means = (cfg.statistic == "max") if means is None else bool(means)
    sigma = np.array([float((noise_std or {}).get(c["name"], c["noise_std"]))
                      for c in gains.channels])
    if headings_rad is None:
        v = np.sort(np.asarray(gains.vertices_rad, dtype=float))
        headings_rad = (float(v[0]),) if v.size == 1 else (float(v[0]), float(0.5 * (v[0] + v[1])))
    rng = np.random.default_rng(seed)
    per = seconds / len(headings_rad)
    n_gos = len(gains.monitored_sensors)
    proc = gains.disturbance if disturbance is None else disturbance
    if proc and proc.get("kind", "none") != "none":
        proc = {**proc, "amplitude": float(proc["amplitude"]) * cfg.disturbance_margin}
    log.info("calibration disturbance %s", proc or "none (measurement noise only)")
    rms_ch = None
    if with_means and cfg.rms_states is not None:
        rms_ch = mean_channel_mask(gains, cfg.rms_states).astype(float)
        if not rms_ch.any(axis=1).all():
            raise ValueError(f"rms_states {cfg.rms_states} leave a GOS residual without channel")
    worst = np.zeros(n_gos)
    nu_worst = np.zeros(len(sigma))
    runs = []
    periods = channel_periods(gains, rates_hz)
    if (periods > 1).any():
        log.info("calibration channels held between fresh samples (sets) %s",
                 {gains.channel_names[c]: int(periods[c]) for c in np.flatnonzero(periods > 1)})
    for psi in headings_rad:
        s, m, nu = _fault_free_run(gains, per, rng, cfg, sigma, proc, psi,
                                   kind, means=with_means, rms_channels=rms_ch,
                                   periods=periods)
        worst = np.maximum(worst, np.percentile(s, cfg.percentile, axis=0))
        nu_worst = np.maximum(nu_worst, np.percentile(nu, cfg.percentile, axis=0))
        if m is not None:
            runs.append(m)
    thr = tuple(float(cfg.margin * w) for w in worst)
    log.info("calibrated GOS thresholds %s", dict(zip(gains.monitored_sensors,
                                                      (round(t, 3) for t in thr))))
    gates = holds = None
    if cfg.gate_states is not None:
        gated = mean_channel_mask(gains, cfg.gate_states).any(axis=0) & (sigma > 0)
        gates = tuple(float(cfg.gate_margin * w) if g else 0.0
                      for g, w in zip(gated, nu_worst))
        holds = tuple(float(cfg.gate_margin * w) if s > 0 and not g else 0.0
                      for g, s, w in zip(gated, sigma, nu_worst))
        log.info("calibrated outlier gates (sigmas) %s",
                 {gains.channel_names[c]: round(gates[c], 2) for c in np.flatnonzero(gated)})
    gnoise = None if gates is None else tuple(float(v) for v in sigma)
    if not with_means:
        return Calibration(thr, gates=gates, gate_noise_std=gnoise, holds=holds)
    mask = mean_channel_mask(gains, cfg.mean_states)
    if not mask.any(axis=1).all():
        raise ValueError(f"mean_states {cfg.mean_states} leave a GOS residual without channel")
    scale = np.max([np.percentile(m, cfg.percentile, axis=0) for m in runs], axis=0)
    weights = np.where(mask & (scale > 0), 1.0 / np.where(scale > 0, scale, 1.0), 0.0)
    mworst = np.max([np.percentile((m * weights).max(axis=2), cfg.percentile, axis=0)
                     for m in runs], axis=0)
    mthr = tuple(float(cfg.margin * w) for w in mworst)
    log.info("calibrated GOS moving-mean thresholds %s (channels %s)",
             dict(zip(gains.monitored_sensors, (round(t, 3) for t in mthr))),
             [gains.channel_names[c] for c in np.flatnonzero(mask.any(axis=0))])
    return Calibration(thr, tuple(tuple(float(w) for w in row) for row in weights), mthr,
                       None if rms_ch is None else tuple(tuple(float(w) for w in row)
                                                         for row in rms_ch), gates, gnoise,
                       holds)


def calibrate_thresholds(gains: Gains, seconds: float = 60.0, seed: int = 0,
                         config: DecisionConfig | None = None,
                         noise_std: Mapping[str, float] | None = None,
                         disturbance: Mapping[str, Any] | None = None,
                         headings_rad: Sequence[float] | None = None,
                         residual_kind: str | None = None,
                         rates_hz: Mapping[str, float] | None = None) -> tuple[float, ...]:
    """Alarm thresholds of the moving-RMS statistic per GOS residual (fault-free simulation).

    ``threshold_k = config.margin x percentile(config.percentile) of the statistic of
    residual k`` (module docstring), maximised over the headings.  :func:`calibrate` does
    the same and, from the same run, the moving-mean statistic.

    Parameters
    ----------
    gains : the gain set the bank will run.
    seconds : simulated time in total (s), split evenly over the headings.
    seed : seed of the noise generator (the result is deterministic for a seed).
    config : supplies tau_s, median_window, margin, percentile (defaults if None).
    noise_std : per channel name, 1-sigma noise (state units) overriding the design's
        ``gains.channels[*]['noise_std']`` (e.g. a scenario's noise table).
    disturbance : the disturbance process through ``gains.R`` (the gains file's record:
        kind, amplitude, rate_hz, correlation_time_s; :mod:`shared.disturbance` draws it as
        the plant does), its amplitude times ``config.disturbance_margin``; None (default):
        ``gains.disturbance``, the process the design is for (none in a file written
        before it); ``{"kind": "none"}``: noise only.
    headings_rad : yaw angles of the hover runs (default: the first vertex and the midpoint
        between the first two vertices, where the blend is most mixed).
    residual_kind : the bank's residual scalar (``"peak"`` or ``"rms"``); must be the one
        the running bank uses (default: :data:`companion.estimation.DEFAULT_RESIDUAL_KIND`).
    rates_hz : per channel name, the refresh rate (Hz) overriding the channel record's
        ``rate_hz`` (:func:`channel_periods`); the run delivers each channel at its rate,
        held and invalid between fresh samples, as the assembly does.

    Returns
    -------
    tuple of float, one per ``gains.monitored_sensors``.
    """
    return calibrate(gains, seconds, seed, config, noise_std, disturbance,
                     headings_rad, residual_kind, means=False, rates_hz=rates_hz).thresholds


def decision_from_gains(gains: Gains, config: DecisionConfig | None = None,
                        seconds: float = 60.0, seed: int = 0,
                        **calibration: object) -> FaultDecision:
    """A :class:`FaultDecision` for ``gains``, calibrating what the config leaves unset.

    Thresholds (and, for ``statistic="max"``, the moving-mean weights and thresholds) come
    from one :func:`calibrate` run.
    """
    cfg = config or DecisionConfig()
    cfg = replace(cfg, sample_time_s=gains.sample_time_s)
    # Given thresholds are used as they are (with the mean part only if given as well).
    need_mean = cfg.statistic == "max" and cfg.mean_thresholds is None
    if cfg.thresholds is None:
        cal = calibrate(gains, seconds, seed, cfg, means=need_mean,
                        **calibration)  # type: ignore[arg-type]
        cfg = replace(cfg, thresholds=cal.thresholds, gates=cal.gates,
                      gate_noise_std=cal.gate_noise_std, holds=cal.holds)
        if need_mean:
            cfg = replace(cfg, mean_weights=cal.mean_weights, mean_thresholds=cal.mean_thresholds,
                          rms_channels=cal.rms_channels)
    return FaultDecision(gains.monitored_sensors, cfg)
