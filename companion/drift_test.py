"""Kinematic drift test: each position or heading channel against the integral of its rate.

Slow position drifts are the blind spot of the GOS bank: its observers weight the position
channels strongly, so a ramp of rate rho leaves only rho / l in their residuals (l the
observer's position gain; measured: a 0.02 m/s x drift on ``paper`` keeps every statistic
below 0.55 of its threshold, docs/fault-decision.md).  The kinematic relation between a
position channel and its velocity channel, ``p' = v`` (ENU world position and velocity,
:data:`design.conventions.STATE_NAMES`; the wind and the paper's disturbance enter the
velocity equations, not this one, unless ``lpv.R`` says otherwise), holds whatever the
vehicle does, so its inconsistency needs no model margin.  The same holds for the heading:
``psi' = (q sin(phi) + r cos(phi)) / cos(theta)`` with the gyro's FLU rates and the attitude
channels.  Per pair ``(p, v)`` of :data:`PAIRS` (x-u, y-v, z-w, z_baro-w, psi-yaw rate,
psi_mag-yaw rate, and psi_mag - psi with rate 0) and each fresh sample k of p (period dt,
the sets between integrated):

.. math::

    \\nu_k = y_{p,k} - \\hat p_k, \\qquad
    \\hat p_{k+1} = \\hat p_k + dt\\, y_{v,k} + \\kappa_k \\nu_k, \\qquad
    m_{k+1} = m_k + a (\\nu_k - m_k)

(angles: nu and p_hat wrapped to [-pi, pi)), a complementary tracker of time constant
``tau_s`` (``kappa = dt / tau_s``; ``kappa_k =
max(kappa, 1 / n)`` for the n-th sample after a restart: the running mean of ``y_p - int
y_v`` first, so a restart starts from no single noisy sample) and an exponential moving mean
of its innovation (``a = 1 - exp(-dt / tau_mean_s)``).  A drift rho on p gives
``nu -> rho tau_s`` (m); the noise gives a stationary ``std(m) = sigma_m``
(:func:`statistic_std`, the discrete Lyapunov equation of (e, m), ``e = p_hat - p``, driven
by the channels' design noise and the disturbance that reaches the position row; a channel
sampled every n sets, the baro and the magnetometer at 50 Hz, has its own value per n,
picked from the measured period).  The pair's statistic is ``q = |m| / (drift_sigmas
sigma_m)`` (> 1: inconsistent).

Where it enters the decision (:func:`companion.core_kernels._fold_drift`): GOS residual k's
statistic becomes ``max(s_k, q_k^2 T_k)`` with ``q_k`` the largest q over the pairs whose
every channel (the channel and those of its rate) observer k uses; squared, so that it
fires at q > 1 but its fault-free level stays under the lower threshold.  A drift on x fires
every residual but ``no_x``'s (the signature of x); a psi step psi-yaw rate (all but
``no_psi``, ``no_gyro``) and psi_mag - psi (all but ``no_psi``, ``no_mag``), together the
signature of psi; a magnetometer fault that of mag; a yaw-gyro bias that of the gyro.

* A pair restarts (tracker re-anchored, mean zero, ``warm_s`` before it counts) when its
  mean changes sign after having been over its threshold: a drift's inconsistency is
  monotonic and a step's decays without changing sign, so a reversal is the fault's end
  (the jump back), and the test holds no memory of the fault past it.
* Every pair restarts while a fault is isolated and a fast statistic is over its threshold:
  the fast part holds that fault and clears it (the slow memory of the paper's y sinusoid
  otherwise held its alarm 3.4 s past its end).
* A pair restarts when a rate channel is invalid, or after a gap of more than two set
  periods; a channel that is not fresh in a set is only integrated over.

A bias on the velocity channel has the signature of a drift on the position channel (the
stream has no second absolute horizontal position): the bank already names ``x`` for a
0.5 m/s bias on u (measured on ``paper`` and ``realistic`` before this test existed).
"""

from __future__ import annotations

import math
from typing import Any, Final, Mapping, Sequence

import numpy as np
from numba import njit

from companion.assembly_kernels import _wrap_pi
from design.conventions import STATE_INDEX
from shared.jit_cache import drop_stale, module_files

# the compiled functions here have _wrap_pi compiled into their cache
drop_stale(__file__, module_files("companion.assembly_kernels"))

__all__ = ["PAIRS", "YAW_RATE", "DIFFERENCE", "heading_noise", "statistic_std", "disturbance_step_variance", "drift_memory",
           "D_ROWS", "C_ROWS", "MAX_PERIOD_SETS", "drift_update", "drift_restart"]

#: The rate of a heading channel: psi' from the gyro (q, r FLU) and the attitude (phi, theta).
YAW_RATE: Final[str] = "yaw rate"
#: A pair of two sources of one quantity: their difference, whose rate is 0.
DIFFERENCE: Final[str] = "difference"
#: (channel, its rate: a velocity channel, YAW_RATE, or DIFFERENCE, the other source, the
#: state it measures).  psi_mag - psi tells a heading step from a yaw-gyro bias: a psi fault
#: makes psi-yaw rate and psi_mag - psi inconsistent, a magnetometer fault psi_mag-yaw rate
#: and psi_mag - psi, a gyro bias the two yaw-rate pairs.
PAIRS: Final[tuple[tuple[str, str, str], ...]] = (
    ("x", "u", "x"), ("y", "v", "y"), ("z", "w", "z"), ("z_baro", "w", "z"),
    ("psi", YAW_RATE, "psi"), ("psi_mag", YAW_RATE, "psi"), ("psi_mag", DIFFERENCE, "psi"))
#: Longest sampling period of a position channel, in sets, with its own threshold (a
#: slower one counts with this one's, and restarts on the gap rule only if its rate does).
MAX_PERIOD_SETS: Final[int] = 25

# Rows of the per-pair float table ``f`` (D_ROWS, n_pairs).
(D_PRED, D_MEAN, D_Q, D_SIGN, D_T_LAST, D_T_POS, D_T_ANCHOR, D_V_LAST, D_KAPPA_RATE,
 D_ALPHA_TAU, D_WARM_S, D_GAP, D_DT) = range(13)
D_ROWS: Final[int] = 13
# Rows of the per-pair int table ``c`` (C_ROWS, n_pairs): channel, rate channel (-1 for the
# yaw rate; the other source of a difference), updates since the restart, kind (0
# velocity, 1 yaw rate, 2 difference), q, r, phi, theta, angle (1: wrapped to [-pi, pi)).
C_POS, C_VEL, C_COUNT, C_KIND, C_Q, C_R, C_PHI, C_THETA, C_ANGLE = range(9)
C_ROWS: Final[int] = 9


def disturbance_step_variance(gains: Any, state: str, dt: float,
                              process: Mapping[str, Any] | None = None) -> float:
    """Variance (m^2) of the disturbance's share of the position increment over one set.

    ``d`` (``gains.disturbance``: kind, amplitude, rate_hz, correlation_time_s) enters
    ``x' = A x + B u + R d``; its row for ``state`` (the largest over the vertices) times d,
    held for ``1 / rate_hz`` s, adds ``var(d) dt / rate_hz`` per set of dt s; a correlated
    (Gauss-Markov, tau_d) d counts with its low-frequency intensity ``2 var(d) tau_d dt``,
    which is what a test averaging over seconds sees.  ``var(d)``: amplitude^2 / 3 for
    ``uniform``, amplitude^2 for ``gaussian``.  0 without a disturbance record.
    """
    proc = gains.disturbance if process is None else process
    if not proc:
        return 0.0
    R = np.asarray(gains.R, dtype=float)
    row = R[:, STATE_INDEX[state], :]
    gain2 = float(np.max(np.sum(row * row, axis=-1))) if row.size else 0.0
    if gain2 == 0.0:
        return 0.0
    amp = float(proc["amplitude"])
    var = amp * amp / 3.0 if proc.get("kind") == "uniform" else amp * amp
    rate = float(proc.get("rate_hz") or 0.0)
    tau_d = float(proc.get("correlation_time_s") or 0.0)
    hold = 1.0 / rate if rate > 0 else dt
    return gain2 * var * dt * max(hold, 2.0 * tau_d)


def statistic_std(sigma_p: float, sigma_v: float, dt: float, tau_s: float,
                  tau_mean_s: float, q_dist: float = 0.0) -> float:
    """Stationary std of the moving mean m of the module docstring's recursion, one update
    every ``dt`` s (units of the channel).

    With ``e = p_hat - p`` (p the truth) and white noise n_p (std ``sigma_p``), n_v (the rate's
    noise, ``sigma_v`` per unit time; over dt its integral has std ``dt sigma_v``), w (the
    disturbance's share of the increment, variance ``q_dist``)::

        e+ = (1 - kappa) e + kappa n_p + dt n_v - w,    kappa = dt / tau_s
        m+ = (1 - a) m + a (n_p - e),                   a = 1 - exp(-dt / tau_mean_s)

    the covariance of (e, m) solves the discrete Lyapunov equation ``P = A P A^T + B Q B^T``
    (scipy.linalg.solve_discrete_lyapunov); returns ``sqrt(P[1, 1])``.  A channel sampled
    every n sets of dt0: ``dt = n dt0``, ``sigma_v / sqrt(n)`` (n rate samples of dt0
    integrated), ``q_dist`` times n.
    """
    from scipy.linalg import solve_discrete_lyapunov

    kappa = dt / tau_s
    a = 1.0 - math.exp(-dt / tau_mean_s)
    A = np.array([[1.0 - kappa, 0.0], [-a, 1.0 - a]])
    B = np.array([[kappa, dt, -1.0], [a, 0.0, 0.0]])
    Q = np.diag([sigma_p * sigma_p, sigma_v * sigma_v, q_dist])
    P = solve_discrete_lyapunov(A, B @ Q @ B.T)
    return math.sqrt(float(P[1, 1]))


def heading_noise(gains: Any, channel: str, inclination_deg: float) -> float:
    """1-sigma noise (rad) of a heading channel for the test: the design's, and for the
    magnetometer heading also the levelling error, ``sigma_att tan(I)`` (the field levelled
    with noisy roll and pitch: a tilt error d turns the heading by about d tan(I), I the
    field's inclination; measured on ``realistic``, I = 65 deg: the heading mean's std was
    1.3 x the design noise's alone)."""
    noise = {c["name"]: float(c["noise_std"]) for c in gains.channels}
    s = noise[channel]
    if channel != "psi_mag":
        return s
    att = max(noise.get("theta", 0.0), noise.get("phi", 0.0))
    return math.hypot(s, att * math.tan(math.radians(inclination_deg)))


def drift_memory(gains: Any, channels: Sequence[str], tau_s: float, tau_mean_s: float,
                 sigmas: float, observer_channels: Sequence[Sequence[str]],
                 disturbance_factor: float = 2.0, inclination_deg: float = 70.0
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The test's arrays for ``gains``: ``f`` (D_ROWS, n_pairs), ``c`` (C_ROWS, n_pairs)
    int64, ``k`` (n_gos,) int64 (bit i: GOS residual k includes pair i), ``thr``
    (n_pairs, MAX_PERIOD_SETS): 1 / threshold for a channel sampled every n sets (column
    n - 1).

    ``channels``: the channels tested (among :data:`PAIRS`; those of the stream with every
    channel of their rate; empty: no test).  ``observer_channels``: the channels of each GOS
    observer (``gains.observers[...].channels``, GOS order).  Thresholds from
    :func:`statistic_std` with the design's channel noise (``gains.channels[*].noise_std``;
    the yaw rate counts with the noise of r) and the disturbance of
    :func:`disturbance_step_variance` with its amplitude times ``disturbance_factor``
    (measured on ``paper``, whose d enters the x row: with the design's amplitude, 6.7 alarms
    per hour with the disturbance doubled; 2 covers that); the magnetometer heading's with
    :func:`heading_noise` for a field of ``inclination_deg`` (70 deg: about 55 deg of
    latitude).
    """
    if not (tau_s > 0 and tau_mean_s > 0 and sigmas > 0):
        raise ValueError("drift test time constants and sigmas must be positive")
    known = sorted({p for p, _, _ in PAIRS})
    unknown = [ch for ch in channels if ch not in known]
    if unknown:
        raise ValueError(f"drift test channels must be among {known}, got {unknown}")
    names = list(gains.channel_names)
    noise = {c["name"]: float(c["noise_std"]) for c in gains.channels}
    if "psi_mag" in noise:
        noise["psi_mag"] = heading_noise(gains, "psi_mag", inclination_deg)
    dt = float(gains.sample_time_s)
    yaw_chans = ("q", "r", "phi", "theta")

    def rate_channels(rate: str, state: str) -> tuple[str, ...]:
        if rate == DIFFERENCE:
            return (state,)                   # the state's own channel (psi)
        return yaw_chans if rate == YAW_RATE else (rate,)

    pairs = [(p, r, st) for p, r, st in PAIRS if p in channels and p in names
             and all(ch in names for ch in rate_channels(r, st))]
    n = len(pairs)
    f = np.zeros((D_ROWS, max(n, 1)))
    c = np.full((C_ROWS, max(n, 1)), -1, dtype=np.int64)
    thr = np.zeros((max(n, 1), MAX_PERIOD_SETS))
    for i, (p, rate, state) in enumerate(pairs):
        if rate == DIFFERENCE:                # y_p - y_state, rate 0, no disturbance
            sig_p, sig_v, q1 = math.hypot(noise[p], noise[state]), 0.0, 0.0
        else:
            sig_p = noise[p]
            sig_v = noise["r"] if rate == YAW_RATE else noise[rate]
            q1 = disturbance_factor ** 2 * disturbance_step_variance(gains, state, dt)
        for k in range(1, MAX_PERIOD_SETS + 1):
            s = statistic_std(sig_p, sig_v / math.sqrt(k), k * dt, tau_s, tau_mean_s, k * q1)
            thr[i, k - 1] = 1.0 / (sigmas * s)
        f[D_KAPPA_RATE, i] = 1.0 / tau_s
        f[D_ALPHA_TAU, i] = tau_mean_s
        f[D_WARM_S, i] = max(tau_s, 2.0 * tau_mean_s)
        f[D_GAP, i] = 2.5 * dt
        f[D_DT, i] = dt
        f[D_T_LAST, i] = f[D_T_POS, i] = np.nan
        c[C_POS, i] = names.index(p)
        c[C_COUNT, i] = 0
        c[C_ANGLE, i] = 1 if state == "psi" else 0
        if rate == YAW_RATE:
            c[C_KIND, i] = 1
            c[C_Q, i], c[C_R, i], c[C_PHI, i], c[C_THETA, i] = (names.index(ch)
                                                                for ch in yaw_chans)
        elif rate == DIFFERENCE:
            c[C_KIND, i] = 2
            c[C_VEL, i] = names.index(state)
        else:
            c[C_KIND, i] = 0
            c[C_VEL, i] = names.index(rate)
    k_mask = np.array([sum(1 << i for i, (p, r, st) in enumerate(pairs)
                           if p in chans and all(ch in chans for ch in rate_channels(r, st)))
                       for chans in observer_channels], dtype=np.int64)
    return f, c, k_mask, thr


@njit(cache=True, _nrt=False)
def drift_restart(i: int, f: np.ndarray, c: np.ndarray) -> None:
    """Pair i starts again from its next fresh sample (statistic 0 until warm)."""
    c[C_COUNT, i] = 0
    f[D_MEAN, i] = 0.0
    f[D_Q, i] = 0.0
    f[D_SIGN, i] = 0.0


@njit(cache=True, _nrt=False)
def _rate(i: int, y: np.ndarray, valid: np.ndarray, c: np.ndarray) -> float:
    """Pair i's rate this set (NaN when a channel of it is invalid or not finite; a
    difference's is 0 while its other source is valid)."""
    kind = c[C_KIND, i]
    if kind == 0 or kind == 2:
        iv = c[C_VEL, i]
        if not (valid[iv] and math.isfinite(y[iv])):
            return np.nan
        return y[iv] if kind == 0 else 0.0
    iq, ir, iphi, ith = c[C_Q, i], c[C_R, i], c[C_PHI, i], c[C_THETA, i]
    if not (valid[iq] and valid[ir] and valid[iphi] and valid[ith]):
        return np.nan
    phi, th = y[iphi], y[ith]
    return (y[iq] * math.sin(phi) + y[ir] * math.cos(phi)) / math.cos(th)


@njit(cache=True, _nrt=False)
def drift_update(t_s: float, y: np.ndarray, valid: np.ndarray, f: np.ndarray,
                 c: np.ndarray, thr: np.ndarray) -> None:
    """One measurement set into every pair (module docstring): ``f[D_Q]`` is each pair's
    statistic q (0 while warming up; held between fresh samples of its channel)."""
    for i in range(f.shape[1]):
        ip = c[C_POS, i]
        if ip < 0:
            continue
        v = _rate(i, y, valid, c)
        if not math.isfinite(v):
            drift_restart(i, f, c)
            f[D_T_LAST, i] = np.nan
            continue
        gap = t_s - f[D_T_LAST, i]
        if not gap <= f[D_GAP, i]:            # a gap (or the first set): restart
            drift_restart(i, f, c)
        elif c[C_COUNT, i] > 0:               # p_hat + integral of the rate (forward Euler)
            f[D_PRED, i] = f[D_PRED, i] + gap * f[D_V_LAST, i]
        f[D_V_LAST, i] = v
        f[D_T_LAST, i] = t_s
        yp = y[ip]
        if not (valid[ip] and math.isfinite(yp)):
            continue                          # not fresh: integrate only
        yaw = c[C_ANGLE, i] == 1
        if c[C_KIND, i] == 2:                 # the difference of the two sources
            yp = yp - y[c[C_VEL, i]]
            if yaw:
                yp = _wrap_pi(yp)
        n = c[C_COUNT, i] + 1
        c[C_COUNT, i] = n
        if n == 1:                            # anchored on this sample
            f[D_PRED, i] = yp
            f[D_T_POS, i] = f[D_T_ANCHOR, i] = t_s
            f[D_Q, i] = 0.0
            continue
        h = t_s - f[D_T_POS, i]               # since the last fresh sample
        f[D_T_POS, i] = t_s
        nu = yp - f[D_PRED, i]
        if yaw:
            nu = _wrap_pi(nu)
        kappa = h * f[D_KAPPA_RATE, i]
        if 1.0 / n > kappa:
            kappa = 1.0 / n
        m = f[D_MEAN, i] + (1.0 - math.exp(-h / f[D_ALPHA_TAU, i])) * (nu - f[D_MEAN, i])
        f[D_MEAN, i] = m
        pred = f[D_PRED, i] + kappa * nu
        f[D_PRED, i] = _wrap_pi(pred) if yaw else pred
        col = int(round(h / f[D_DT, i])) - 1  # the channel's period in sets - 1
        if col < 0:
            col = 0
        elif col >= thr.shape[1]:
            col = thr.shape[1] - 1
        q = abs(m) * thr[i, col] if t_s - f[D_T_ANCHOR, i] >= f[D_WARM_S, i] else 0.0
        sign = f[D_SIGN, i]
        if sign != 0.0 and sign * m < 0.0:
            drift_restart(i, f, c)            # the inconsistency reversed: its end
            continue
        if q > 1.0 and sign == 0.0:
            f[D_SIGN, i] = 1.0 if m > 0.0 else -1.0
        f[D_Q, i] = q
