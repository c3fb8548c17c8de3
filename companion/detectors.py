"""Alternative fault detectors of the companion: the peers the GOS bank is compared with.

``--detector gos|ekf-gates|cusum|kf-bank`` (:data:`DETECTORS`; ``gos``, the LPV
H-infinity bank, is the default).  Every detector runs on the same measurement sets (the
14-channel ``y``, ``valid``), the same LPV model of the gains file (``lpv.A``, ``lpv.B``,
``lpv.R`` at the vertices, scheduled on psi) and publishes the same diagnosis codes through
the decision state machine of :func:`companion.core_kernels.decide`; the tracker and the
FTC selector keep the GOS bank's estimates (the detector only decides).  The equations,
gates, rules and calibration are written out in ``docs/detectors.md``; in short:

* **The Kalman filters** (:func:`kalman_observer`): per observer of the GOS bank (the same
  channels), per vertex i the steady-state one-step predictor of the ZOH-discretised LPV
  vertex ``(Ad_i, Bd_i)`` at ``sample_time_s``, gain from the discrete-time algebraic
  Riccati equation (``scipy.linalg.solve_discrete_are``, at start-up; the companion never
  uses cvxpy), blended with the scheduling weights like the GOS gains.  Process noise
  ``Qc = R R' / w^2 + diag(q_model)`` (``w`` the design's ``noise_input_weight``: the
  H-infinity LMI weighs a unit disturbance against measurement noise ``w sigma``, so the
  stochastic counterpart has disturbance intensity ``1 / w^2`` relative to ``sigma^2``; the
  small model-mismatch intensities :data:`Q_MODEL` give the Riccati equation a stabilising
  solution on the integrators ``R`` does not drive), discretised by Van Loan's method;
  measurement noise ``diag(noise_std^2)``.  The dead-reckoned states of an observer (no
  channel measures them, nothing depends on them) are propagated open loop (zero gain).
  Written in the bank's own form (:mod:`companion.kernels`, ``bank_correct`` /
  ``bank_propagate``), so the filters run in the very kernels of the GOS bank::

      z = x^-  (prior),  T2 = 0,  Phi_i = Ad_i (I - K_i C),  Gamma_u_i = Bd_i,
      Gamma_y_i = Ad_i K_i,  W = diag(1 / sqrt(S_cc)),  S = C P C' + Rn (mean over vertices)

  so the bank's residual ``W (y - C xhat)`` is the per-channel normalised innovation
  ``nu_c / sqrt(S_cc)``.
* **kf-bank**: one Kalman filter per excluded monitored unit plus the nominal one; its
  normalised innovations go through the GOS decision filters (moving RMS of the peak and
  moving mean, :mod:`companion.decision`) with thresholds calibrated the GOS way
  (:func:`companion.decision.calibrate` on the Kalman bank), the same incidence matrix.
* **ekf-gates** (PX4 EKF2 style, on the nominal Kalman filter): per channel of a monitored
  unit the test ratio ``nu^2 / (gate^2 S)``; gates :data:`GATES_SIGMA` (EKF2_GPS_P_GATE 5
  for x, y, z, EKF2_BARO_GATE 5, EKF2_MAG_GATE 3, EKF2_HDG_GATE 2.6; every other unit 5);
  a rejected measurement is kept out of the filter's update (replaced by the prediction);
  a unit is declared faulty while its test failed on at least :data:`GATE_N` of the last
  :data:`GATE_M` sets, and then all its channels are kept out.
* **cusum** (on the same filter): per channel ``g = max(0, g + |nu| - k)`` (deadband
  :data:`CUSUM_K` sigma, saturated at 2 h), the unit is alarmed while ``max_c g_c > h``;
  ``h`` from the known distribution (:func:`cusum_limit`: a fault-free average run length
  of one hour for white Gaussian innovations :data:`CUSUM_NOISE_MARGIN` times the design's
  sigma); alarmed units are kept out of the filter's update.
* For the two single-filter detectors the set A of alarmed units becomes the GOS fired
  pattern ``P = AND_{j in A} col_j`` (residual k fires iff A is not empty and k not in A:
  the signature of a fault on the units of A), into the state machine with persistence 1
  (the detectors have their own), so ``isolated`` / ``ambiguous`` / groups read as for GOS.

Every detector has one knob ``threshold_scale`` (default 1) multiplying all its alarm
thresholds (gos and kf-bank: the calibrated thresholds; ekf-gates: the gate sizes; cusum:
the limit h), for a comparison at a matched false-alarm rate.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from design.conventions import N_INPUT, N_STATE, STATE_INDEX
from design.gains import Gains, ObserverGains, observer_name

log = logging.getLogger(__name__)

__all__ = ["DETECTORS", "DETECTOR_CODES", "GATES_SIGMA", "GATE_N", "GATE_M", "CUSUM_K",
           "CUSUM_NOISE_MARGIN", "CUSUM_ARL_S", "Q_MODEL", "check_detector", "kalman_observer", "kalman_gains", "DetectorSetup",
           "setup", "scaled_decision", "cusum_limit"]

#: The detectors, ``--detector`` choices (``gos`` the default).
DETECTORS: Final[tuple[str, ...]] = ("gos", "ekf-gates", "cusum", "kf-bank")
#: Their codes in ``CoreMemory.ints[I_DETECTOR]`` (companion.kernels DET_* literals).
DETECTOR_CODES: Final[dict[str, int]] = {"gos": 0, "ekf-gates": 1, "cusum": 2, "kf-bank": 3}
#: EKF2 default innovation gates (sigma) per failure unit (PX4 parameters EKF2_GPS_P_GATE,
#: EKF2_BARO_GATE, EKF2_MAG_GATE, EKF2_HDG_GATE); a unit not listed: 5.
GATES_SIGMA: Final[dict[str, float]] = {"x": 5.0, "y": 5.0, "z": 5.0, "baro": 5.0,
                                        "mag": 3.0, "psi": 2.6}
_GATE_DEFAULT = 5.0
#: ekf-gates persistence: faulty while the test failed on >= GATE_N of the last GATE_M sets.
GATE_N: Final[int] = 10
GATE_M: Final[int] = 25
#: cusum deadband k (sigma of the normalised innovation), the noise margin its limit is
#: computed for (innovations this many times the design's sigma) and the fault-free
#: average run length it is computed for (s): :func:`cusum_limit`.
CUSUM_K: Final[float] = 1.5
CUSUM_NOISE_MARGIN: Final[float] = 1.5
CUSUM_ARL_S: Final[float] = 3600.0
#: Model-mismatch process noise intensity per state (STATE_NAMES order, units^2/s): small
#: position / angle random walks, acceleration and angular acceleration noise.
Q_MODEL: Final[np.ndarray] = np.array([1e-2, 1e-2, 1e-2, 1e-3, 1e-3, 1e-3,
                                       1.0, 1.0, 1.0, 1e-1, 1e-1, 1e-1])


def check_detector(name: str) -> str:
    """``name`` if it is a detector, else ValueError listing the choices."""
    if name not in DETECTORS:
        raise ValueError(f"unknown detector {name!r}; choose one of {', '.join(DETECTORS)}")
    return name


# --------------------------------------------------------------------------- Kalman filters
def _zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation of ``x' = A x + B u``: (Ad, Bd)."""
    import scipy.linalg as sla          # at start-up only (a quarter second to import)

    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = sla.expm(M * dt)
    return E[:n, :n], E[:n, n:]


def _van_loan(A: np.ndarray, Qc: np.ndarray, dt: float) -> np.ndarray:
    """Discrete process noise ``Qd = int_0^dt e^{A s} Qc e^{A' s} ds`` (Van Loan)."""
    import scipy.linalg as sla

    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n], M[:n, n:], M[n:, n:] = -A, Qc, A.T
    E = sla.expm(M * dt)
    Ad = E[n:, n:].T
    Qd = Ad @ E[:n, n:]
    return 0.5 * (Qd + Qd.T)


def _output_matrix(gains: Gains, channels: tuple[str, ...]) -> np.ndarray:
    """(p, 12) rows selecting the state each of ``channels`` measures (gains' channel table)."""
    state_of = {c["name"]: c["state"] for c in gains.channels}
    C = np.zeros((len(channels), N_STATE))
    for k, c in enumerate(channels):
        C[k, STATE_INDEX[state_of[c]]] = 1.0
    return C


def kalman_observer(gains: Gains, obs: ObserverGains
                    ) -> tuple[ObserverGains, np.ndarray, np.ndarray, np.ndarray]:
    """The steady-state Kalman predictor on ``obs``'s channels, in the bank's form.

    Returns (observer record, K (h, 12, p) per-vertex Kalman gains, S (h, p, p) per-vertex
    innovation covariances, P (h, 12, 12) per-vertex prior covariances, zero on the
    dead-reckoned states); see the module docstring for the equations.  ValueError if a
    dead-reckoned state feeds another state (the open-loop split would be wrong).
    """
    import scipy.linalg as sla

    dt = float(gains.sample_time_s)
    sigma = {c["name"]: float(c["noise_std"]) for c in gains.channels}
    ch = tuple(obs.channels)
    C = _output_matrix(gains, ch)
    Rn = np.diag([sigma[c] ** 2 for c in ch])
    w = float(obs.noise_input_weight) or 1.0
    dr = [STATE_INDEX[s] for s in obs.dead_reckoned_states]
    ob = [s for s in range(N_STATE) if s not in dr]
    h = len(gains.vertices_rad)
    Phi, Gu, Gy = (np.zeros((h, N_STATE, N_STATE)), np.zeros((h, N_STATE, N_INPUT)),
                   np.zeros((h, N_STATE, len(ch))))
    Ks, Ss = np.zeros((h, N_STATE, len(ch))), np.zeros((h, len(ch), len(ch)))
    Ps = np.zeros((h, N_STATE, N_STATE))
    for i in range(h):
        A, B, R = (np.asarray(gains.A[i], float), np.asarray(gains.B[i], float),
                   np.asarray(gains.R[i], float))
        Ad, Bd = _zoh(A, B, dt)
        if dr and np.any(Ad[np.ix_(ob, dr)] != 0.0):
            raise ValueError(f"observer {obs.name}: dead-reckoned states "
                             f"{obs.dead_reckoned_states} feed other states")
        Qd = _van_loan(A, R @ R.T / w ** 2 + np.diag(Q_MODEL), dt)
        Co = C[:, ob]
        P = sla.solve_discrete_are(Ad[np.ix_(ob, ob)].T, Co.T, Qd[np.ix_(ob, ob)], Rn)
        S = Co @ P @ Co.T + Rn
        K = np.zeros((N_STATE, len(ch)))
        K[ob] = np.linalg.solve(S, Co @ P).T          # P C' S^-1 (S symmetric)
        Ks[i], Ss[i] = K, S
        Ps[i][np.ix_(ob, ob)] = P
        IKC = np.eye(N_STATE) - K @ C
        Phi[i], Gu[i], Gy[i] = Ad @ IKC, Bd, Ad @ K
    W = np.diag(1.0 / np.sqrt(np.mean(np.diagonal(Ss, axis1=1, axis2=2), axis=0)))
    rec = dataclasses.replace(obs, T2=np.zeros((N_STATE, len(ch))), W=W, Phi=Phi,
                              Gamma_u=Gu, Gamma_y=Gy, K=Ks)
    return rec, Ks, Ss, Ps


def kalman_gains(gains: Gains, bank: bool = True) -> Gains:
    """``gains`` with its observers replaced by Kalman predictors (:func:`kalman_observer`).

    ``bank``: the nominal filter and one per monitored unit (``no_<unit>``, the GOS
    observers' channels; kf-bank); else the nominal filter alone, monitoring nothing
    (ekf-gates, cusum).
    """
    keep = [observer_name(None)] + ([observer_name(s) for s in gains.monitored_sensors]
                                    if bank else [])
    obs = [kalman_observer(gains, gains.observer(n))[0] for n in keep]
    return dataclasses.replace(gains, observers=obs,
                               monitored_sensors=tuple(gains.monitored_sensors) if bank else ())


# --------------------------------------------------------------------------- decisions
def scaled_decision(decision: Any, scale: float) -> Any:
    """``decision`` with every alarm threshold (and its clear threshold) times ``scale``.

    The moving-mean thresholds scale alike, so the combined statistic's scale factor
    ``T / Tm`` is unchanged.  ``scale == 1``: the decision itself.
    """
    from companion.decision import FaultDecision

    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"threshold_scale must be positive and finite, got {scale}")
    if scale == 1.0:
        return decision
    cfg = decision.config
    cfg = dataclasses.replace(
        cfg, thresholds=tuple(t * scale for t in cfg.thresholds),
        mean_thresholds=(None if cfg.mean_thresholds is None
                         else tuple(t * scale for t in cfg.mean_thresholds)))
    return FaultDecision(decision.sensors, cfg)


def _slot_decision(gains: Gains) -> Any:
    """The state machine's configuration for ekf-gates / cusum: per GOS residual slot a
    0/1 statistic (threshold 0.5, fires at once, clears after the usual clear time)."""
    from companion.decision import DecisionConfig, FaultDecision

    n = len(gains.monitored_sensors)
    cfg = DecisionConfig(sample_time_s=gains.sample_time_s, thresholds=(0.5,) * n,
                         persistence_samples=1, clear_ratio=1.0, statistic="rms")
    return FaultDecision(gains.monitored_sensors, cfg)


@dataclass
class DetectorSetup:
    """What :func:`companion.core_kernels.build_memory` needs for a detector.

    ``name``, ``code`` (:data:`DETECTOR_CODES`), ``scale`` (threshold_scale), ``decision``
    (the FaultDecision the state machine runs: GOS's, the Kalman bank's, or the 0/1 slot
    one), ``kalman`` (the Kalman gains, None for gos), ``params`` (3, n_y) float rows
    1/sqrt(S_cc), the limit (gate sigma x scale for ekf-gates; h x scale for cusum), the
    deadband k; ``chan`` (3, n_y) int rows unit slot (-1: not tested), state index,
    1 for a yaw channel (wrapped); ``n_of``, ``window`` (ekf-gates persistence).
    """

    name: str
    code: int
    scale: float
    decision: Any
    kalman: Gains | None = None
    params: np.ndarray | None = None
    chan: np.ndarray | None = None
    n_of: int = GATE_N
    window: int = GATE_M


def _channel_tables(gains: Gains, kal: Gains) -> tuple[np.ndarray, np.ndarray]:
    """(params, chan) of :class:`DetectorSetup` without the limits (set by the caller)."""
    names = gains.channel_names
    ny = len(names)
    nominal = kal.observer(observer_name(None))
    col = {c: k for k, c in enumerate(nominal.channels)}
    params = np.zeros((3, ny))
    chan = np.full((3, ny), -1, dtype=np.int64)
    mon = tuple(gains.monitored_sensors)
    for c, ch in enumerate(gains.channels):
        k = col[ch["name"]]
        params[0, c] = nominal.W[k, k]
        chan[0, c] = mon.index(ch["sensor"]) if ch["sensor"] in mon else -1
        chan[1, c] = STATE_INDEX[ch["state"]]
        chan[2, c] = 1 if ch["state"] == "psi" else 0
    return params, chan


def cusum_limit(k: float = CUSUM_K, noise_margin: float = CUSUM_NOISE_MARGIN,
                arl_s: float = CUSUM_ARL_S, dt: float = 0.004) -> float:
    """The CUSUM limit h for a fault-free run length of ``arl_s`` (s) at ``dt``.

    For innovations ``nu ~ N(0, s^2)`` (``s = noise_margin``: the design's noise levels
    may be that much too small; ``s = 1`` is a Kalman filter's normalised innovation on its
    own model) the increments ``X = |nu| - k`` have ``E X < 0`` and the CUSUM's run
    length to ``g > h`` is about ``exp(theta h)`` sets (Siegmund's approximation, constant
    factor left out), ``theta > 0`` the root of ``E exp(theta X) = 1``, i.e. of
    ``ln 2 + theta^2 s^2 / 2 + ln Phi(theta s) - theta k = 0``; so
    ``h = ln(arl_s / dt) / theta``.  ValueError when ``E|nu| = s sqrt(2/pi) >= k``
    (the statistic would drift up without a fault).
    """
    from scipy.optimize import brentq
    from scipy.special import log_ndtr

    s = float(noise_margin)
    if not s * math.sqrt(2.0 / math.pi) < k:
        raise ValueError(f"cusum deadband k={k} must exceed E|nu| = {s * math.sqrt(2 / math.pi):.3f}")

    def f(theta: float) -> float:
        return math.log(2.0) + 0.5 * theta * theta * s * s + float(log_ndtr(theta * s)) \
            - theta * k

    theta = brentq(f, 1e-9, 100.0 / max(k, 1e-9))
    return math.log(arl_s / dt) / theta


def setup(gains: Gains, detector: str = "gos", threshold_scale: float = 1.0,
          decision: Any | None = None) -> DetectorSetup:
    """Calibrate ``detector`` for ``gains`` (once; a core per run copies the result).

    ``decision``: the GOS decision when already calibrated (gos only; else calibrated
    here, :func:`companion.decision.decision_from_gains`).
    """
    from companion.decision import decision_from_gains

    check_detector(detector)
    scale = float(threshold_scale)
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"threshold_scale must be positive and finite, got {threshold_scale}")
    code = DETECTOR_CODES[detector]
    if detector == "gos":
        dec = decision if decision is not None else decision_from_gains(gains)
        return DetectorSetup(detector, code, scale, scaled_decision(dec, scale))
    if detector == "kf-bank":
        kal = kalman_gains(gains, bank=True)
        dec = scaled_decision(decision_from_gains(kal), scale)
        log.info("kf-bank thresholds %s", dict(zip(gains.monitored_sensors,
                                                   (round(t, 3) for t in dec.thresholds))))
        return DetectorSetup(detector, code, scale, dec, kal)
    kal = kalman_gains(gains, bank=False)
    params, chan = _channel_tables(gains, kal)
    mon = tuple(gains.monitored_sensors)
    if detector == "ekf-gates":
        for c, ch in enumerate(gains.channels):
            params[1, c] = GATES_SIGMA.get(ch["sensor"], _GATE_DEFAULT) * scale
        log.info("ekf-gates: gates %s sigma, faulty on >= %d of %d sets",
                 {s: GATES_SIGMA.get(s, _GATE_DEFAULT) * scale for s in mon}, GATE_N, GATE_M)
    else:
        params[2] = CUSUM_K
        h = cusum_limit(CUSUM_K, dt=float(gains.sample_time_s))
        params[1] = np.where(chan[0] >= 0, h * scale, np.inf)
        log.info("cusum: k %.2f sigma, h %.3f", CUSUM_K, h * scale)
    return DetectorSetup(detector, code, scale, _slot_decision(gains), kal, params, chan)
