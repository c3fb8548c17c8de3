"""Kinematic drift test: each position channel against the integral of its velocity channel.

Slow position drifts are the blind spot of the GOS bank: its observers weight the position
channels strongly, so a ramp of rate rho leaves only rho / l in their residuals (l the
observer's position gain; measured: a 0.02 m/s x drift on ``paper`` keeps every statistic
below 0.55 of its threshold, docs/fault-decision.md).  The kinematic relation between a
position channel and its velocity channel, ``p' = v`` (ENU world position and velocity,
:data:`design.conventions.STATE_NAMES`; the wind and the paper's disturbance enter the
velocity equations, not this one, unless ``lpv.R`` says otherwise), holds whatever the
vehicle does, so its inconsistency needs no model margin.  Per pair ``(p, v)`` of
:data:`PAIRS` and measurement set k (period dt):

.. math::

    \\nu_k = y_{p,k} - \\hat p_k, \\qquad
    \\hat p_{k+1} = \\hat p_k + dt\\, y_{v,k} + \\kappa_k \\nu_k, \\qquad
    m_{k+1} = m_k + a (\\nu_k - m_k)

a complementary tracker of time constant ``tau_s`` (``kappa = dt / tau_s``; ``kappa_k =
max(kappa, 1 / n)`` for the n-th sample after a restart: the running mean of ``y_p - int
y_v`` first, so a restart starts from no single noisy sample) and an exponential moving mean
of its innovation (``a = 1 - exp(-dt / tau_mean_s)``).  A drift rho on p gives
``nu -> rho tau_s`` (m); the noise gives a stationary ``std(m) = sigma_m``
(:func:`statistic_std`, the discrete Lyapunov equation of (e, m), ``e = p_hat - p``, driven
by the channels' design noise and the disturbance that reaches the position row).  The
pair's statistic is ``q = |m| / (drift_sigmas sigma_m)`` (> 1: inconsistent).

Where it enters the decision (:func:`companion.core_kernels._decision_update`): GOS residual
k's statistic becomes ``max(s_k, q_k T_k)`` with ``q_k`` the largest q over the pairs whose
position channel observer k uses, so a drift on x fires every residual but ``no_x``'s: the
signature of x.  It is a test for what the fast statistics cannot see, so

* every pair restarts (tracker re-anchored, mean zero, ``warm`` samples before it counts)
  when a fast statistic is above its threshold: a step, a glitch or any fault the fast part
  sees needs no slow test, and the slow test would hold its memory of the step for several
  ``tau_s`` after the fault ends;
* a pair restarts when its mean changes sign after having been over its threshold (a
  drift's inconsistency is monotonic; its end is the jump back);
* a pair restarts when either channel is invalid, or after a gap of more than two periods.

A bias on the velocity channel has the signature of a drift on the position channel (the
stream has no second absolute horizontal position): the bank already names ``x`` for a
0.5 m/s bias on u (measured on ``paper`` and ``realistic`` before this test existed).
"""

from __future__ import annotations

import math
from typing import Any, Final, Mapping, Sequence

import numpy as np
from numba import njit

from design.conventions import STATE_INDEX

__all__ = ["PAIRS", "statistic_std", "disturbance_step_variance", "drift_memory",
           "D_ROWS", "drift_update", "drift_restart"]

#: (position channel, velocity channel) pairs of ``p' = v`` (ENU, m and m/s).
PAIRS: Final[tuple[tuple[str, str], ...]] = (("x", "u"), ("y", "v"), ("z", "w"))

# Rows of the per-pair float table ``f`` (D_ROWS, n_pairs) and the scalar header row 0 of
# ``c`` (3, n_pairs) int64: position channel, velocity channel, samples since restart.
(D_PHAT, D_MEAN, D_Q, D_INV_THR, D_SIGN, D_T_LAST, D_KAPPA, D_ALPHA, D_WARM,
 D_GAP, D_V_LAST) = range(11)
D_ROWS: Final[int] = 11
C_POS, C_VEL, C_COUNT = 0, 1, 2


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
    """Stationary std (m) of the moving mean m of the module docstring's recursion.

    With ``e = p_hat - p`` (p the true position) and white channel noise n_p (std
    ``sigma_p``, m), n_v (``sigma_v``, m/s), w (the disturbance's position increment per
    set, variance ``q_dist`` m^2)::

        e+ = (1 - kappa) e + kappa n_p + dt n_v - w
        m+ = (1 - a) m + a (n_p - e)

    the covariance of (e, m) solves the discrete Lyapunov equation ``P = A P A^T + B Q B^T``
    (scipy.linalg.solve_discrete_lyapunov); returns ``sqrt(P[1, 1])``.
    """
    from scipy.linalg import solve_discrete_lyapunov

    kappa = dt / tau_s
    a = 1.0 - math.exp(-dt / tau_mean_s)
    A = np.array([[1.0 - kappa, 0.0], [-a, 1.0 - a]])
    B = np.array([[kappa, dt, -1.0], [a, 0.0, 0.0]])
    Q = np.diag([sigma_p * sigma_p, sigma_v * sigma_v, q_dist])
    P = solve_discrete_lyapunov(A, B @ Q @ B.T)
    return math.sqrt(float(P[1, 1]))


def drift_memory(gains: Any, states: Sequence[str], tau_s: float, tau_mean_s: float,
                 sigmas: float, observer_channels: Sequence[Sequence[str]],
                 disturbance_factor: float = 2.0
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The test's arrays for ``gains``: ``f`` (D_ROWS, n_pairs), ``c`` (3, n_pairs) int64,
    ``k`` (n_gos,) int64 (bit i: GOS residual k includes pair i).

    ``states``: the position states tested (a subset of x, y, z with their velocity
    channel in the stream; empty: no test).  ``observer_channels``: the channels of each
    GOS observer (``gains.observers[...].channels``, GOS order).  Thresholds from
    :func:`statistic_std` with the design's channel noise (``gains.channels[*].noise_std``)
    and the disturbance of :func:`disturbance_step_variance` with its amplitude times
    ``disturbance_factor`` (measured on ``paper``, whose d enters the x row: with the
    design's amplitude, 6.7 alarms per hour with the disturbance doubled; 2 covers that).
    """
    names = list(gains.channel_names)
    noise = {c["name"]: float(c["noise_std"]) for c in gains.channels}
    dt = float(gains.sample_time_s)
    pairs = [(p, v) for p, v in PAIRS if p in states and p in names and v in names]
    unknown = set(states) - {p for p, _ in PAIRS}
    if unknown:
        raise ValueError(f"drift test states must be among {[p for p, _ in PAIRS]}, got "
                         f"{sorted(unknown)}")
    n = len(pairs)
    f = np.zeros((D_ROWS, max(n, 1)))
    c = np.zeros((3, max(n, 1)), dtype=np.int64)
    c[C_POS] = c[C_VEL] = -1
    for i, (p, v) in enumerate(pairs):
        if not (tau_s > 0 and tau_mean_s > 0 and sigmas > 0):
            raise ValueError("drift test time constants and sigmas must be positive")
        s = statistic_std(noise[p], noise[v], dt, tau_s, tau_mean_s,
                          disturbance_factor ** 2 * disturbance_step_variance(gains, p, dt))
        f[D_INV_THR, i] = 1.0 / (sigmas * s)
        f[D_KAPPA, i] = dt / tau_s
        f[D_ALPHA, i] = 1.0 - math.exp(-dt / tau_mean_s)
        f[D_WARM, i] = max(tau_s, 2.0 * tau_mean_s) / dt
        f[D_GAP, i] = 2.5 * dt
        f[D_T_LAST, i] = np.nan
        c[C_POS, i], c[C_VEL, i] = names.index(p), names.index(v)
    k = np.array([sum(1 << i for i, (p, _) in enumerate(pairs) if p in chans)
                  for chans in observer_channels], dtype=np.int64)
    return f, c, k


@njit(cache=True, _nrt=False)
def drift_restart(i: int, f: np.ndarray, c: np.ndarray) -> None:
    """Pair i starts again from its next valid sample (statistic 0 until warm)."""
    c[C_COUNT, i] = 0
    f[D_MEAN, i] = 0.0
    f[D_Q, i] = 0.0
    f[D_SIGN, i] = 0.0


@njit(cache=True, _nrt=False)
def drift_update(t_s: float, y: np.ndarray, valid: np.ndarray, f: np.ndarray,
                 c: np.ndarray) -> None:
    """One measurement set into every pair (module docstring): ``f[D_Q]`` is each pair's
    statistic q (0 while warming up)."""
    for i in range(f.shape[1]):
        ip, iv = c[C_POS, i], c[C_VEL, i]
        if ip < 0:
            continue
        yp, yv = y[ip], y[iv]
        gap = t_s - f[D_T_LAST, i]
        if not (valid[ip] and valid[iv] and math.isfinite(yp) and math.isfinite(yv)):
            drift_restart(i, f, c)
            f[D_T_LAST, i] = np.nan
            continue
        if not gap <= f[D_GAP, i]:            # a gap (or the first sample): restart
            drift_restart(i, f, c)
        n = c[C_COUNT, i] + 1
        c[C_COUNT, i] = n
        if n == 1:                            # anchored on this sample
            pred = yp
        else:                                 # p_hat + dt v of the last set (forward Euler)
            pred = f[D_PHAT, i] + gap * f[D_V_LAST, i]
        nu = yp - pred
        kappa = f[D_KAPPA, i]
        if 1.0 / n > kappa:
            kappa = 1.0 / n
        m = f[D_MEAN, i] + f[D_ALPHA, i] * (nu - f[D_MEAN, i])
        f[D_MEAN, i] = m
        f[D_PHAT, i] = pred + kappa * nu
        f[D_V_LAST, i] = yv
        f[D_T_LAST, i] = t_s
        q = abs(m) * f[D_INV_THR, i] if n >= f[D_WARM, i] else 0.0
        sign = f[D_SIGN, i]
        if sign != 0.0 and sign * m < 0.0:
            drift_restart(i, f, c)            # the inconsistency reversed: its end
            continue
        if q > 1.0 and sign == 0.0:
            f[D_SIGN, i] = 1.0 if m > 0.0 else -1.0
        f[D_Q, i] = q
