r"""LMI syntheses (cvxpy + clarabel): the robust LPV observer bank and the integral tracker.

Observer (paper Theorem 3.1, extended as SPEC section 5 requires)
----------------------------------------------------------------
For an observer driven by channels ``C`` (p x n) the internal error
:math:`\varepsilon = T_1 x - z` obeys, with measurement noise :math:`v = S_v \tilde v`,

.. math::
    \dot\varepsilon = \sum_i \mu_i \left[N_i \varepsilon + T_1 R_i d - L_i S_v \tilde v\right],
    \qquad r = W C \varepsilon + W (I - C T_2) S_v \tilde v,

    N_i = T_1 A_i - K_i C,\quad L_i = K_i (I - C T_2) + T_1 A_i T_2 .

With :math:`\Phi_i = P K_i` (so :math:`P L_i = \Phi_i (I - C T_2) + P T_1 A_i T_2`) the
conditions, for every vertex i, are all linear in :math:`(P, \Phi_i, \gamma^2)`:

* H-infinity from ``(d, noise)`` to the residual (the paper's LMI 18 with the noise channel
  added, which bounds the gains: a large K amplifies noise);
* decay rate :math:`\alpha`: :math:`\mathrm{He}(P N_i) + 2 \alpha P < 0`;
* disk :math:`|\lambda| < \rho` (Chilali-Gahinet):
  :math:`[[-\rho P, P N_i], [N_i^T P, -\rho P]] < 0`; ``rho`` is chosen so that the ZOH update
  at the companion's sample time is accurate (``rho * dt`` well below 1);
* :math:`I \le P \le p_{max} I`.

Strictness: each block is solved twice (:class:`MarginPolicy`): minimum gamma, then, with
gamma fixed a little above it, the largest strictness margin relative to each LMI's scale; the
certificate demands 100 times the solver's feasibility tolerance, set explicitly
(:data:`SOLVER_SETTINGS`).  The noise input is the channel noise
standard deviations times ``noise_weight`` (default 10): the weight sets the trade-off
between attenuating d and passing noise, and with it how much of a position fault the
observer absorbs.  The LMIs are solved per decoupled block of the model
(:func:`decoupled_blocks`), in SI units for the observer (its blocks are well scaled once
split) and in Riccati-scaled coordinates for the tracker.  The certificate
(:mod:`design.certificate`) re-checks everything.

States that no measurement reaches and that feed no other state (x when the x sensor is
dropped, y for y) are not observable; the observer is designed on the observable subsystem
and those states are dead-reckoned (rows of the model on the measured velocity, see
:mod:`design.observer_form`), see
:func:`observer_structure`.  Why not a redundant source: a quadrotor has no second
horizontal-position sensor in this rig; z keeps the barometer and psi the magnetometer.

Tracker (Corollary 4.1)
-----------------------
:math:`X > 0`, :math:`\Xi_i` (``K_i = \Xi_i X^{-1}``):

.. math::
    \begin{bmatrix} Z_i + R_{ci} R_{ci}^T + 2\alpha X & X C_z^T \\ * & -\gamma_c^2 I\end{bmatrix} < 0,
    \quad Z_i = X A_{ci}^T + A_{ci} X - B_{ci}\Xi_i - \Xi_i^T B_{ci}^T

plus a disk ``|lambda| < rho_c`` keeping the gains inside what the sample rate supports.  The
cross terms of the paper's "for all i, j" vanish here because ``B_ci`` is the same at every
vertex (the hover input matrix does not depend on yaw): :math:`\sum_{ij}\mu_i\mu_j(A_i - B K_j)
= \sum_i \mu_i (A_i - B K_i)`, so the vertex conditions are sufficient; the certificate checks
that ``B_ci`` is indeed common.  Two formulations:

* ``heading-frame`` (default): errors expressed in the yaw-aligned frame; the hover model is
  then yaw-invariant (``T(psi) A_c(psi) T(psi)^-1 = A_c(0)``) and one gain is certified for
  every heading of a full turn.
* ``paper-lpv``: the paper's vertex gains blended by mu over the tracker's own vertices; a
  common X is feasible for spans up to about a quarter turn (SPEC section 6).
"""

from __future__ import annotations

import hashlib
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla

from design.conventions import (INPUT_NAMES, N_INPUT, N_STATE, STATE_NAMES, TRACKED_INDEX,
                               TRACKED_STATES)
from design.errors import InfeasibleLMIError
from design.lpv import LPVModel, build_lpv
from design.measurements import CHANNEL_INDEX, CHANNELS, output_matrix
from design.observer_form import vertex_matrices

log = logging.getLogger(__name__)

#: Defaults in one named place (SPEC sections 5 and 6).
DEFAULT_SAMPLE_TIME_S = 1.0 / 250.0
DEFAULT_OBSERVER_ALPHA = 2.0           # 1/s, decay rate of the estimation error
DEFAULT_OBSERVER_RADIUS = 60.0         # rad/s, pole disk (rho * dt = 0.24 at 250 Hz)
DEFAULT_TRACKER_ALPHA = 2.0            # 1/s, the paper's alpha
DEFAULT_TRACKER_RADIUS = 10.0          # rad/s: keeps the gains (and the noise they pass) moderate
DEFAULT_TRACKER_INPUT_WEIGHT = 0.1     # 1/N: weight of the input in the tracker's output
#: Noise-to-motor bound of the tracker (issue 16): the estimate noise the tracker passes to
#: each motor setpoint has standard deviation <= this (normalised thrust, thrust / thrust_max),
#: for an estimate error as large as the channels' noise; 0 switches the bound off.
DEFAULT_TRACKER_MOTOR_STD = 0.09
#: The integrator states' share of the noise ellipsoid: their tracked state's noise times this.
INTEGRATOR_NOISE_TIME_S = 1.0
#: With the noise-to-input bound, the disturbance input of Corollary 4.1 is weighted by this:
#: the square root of the intensity (m^2/s^3 for R = e1 in m/s) of a white disturbance, here
#: the paper's d (uniform +-0.5 m/s, new sample every 1 ms: 0.5^2/3 x 1e-3 = 8.3e-5, root 0.009)
DEFAULT_TRACKER_DISTURBANCE_WEIGHT = 0.01
#: Undisturbed tracker blocks minimise their share t of the noise bound down to this.
NOISE_SHARE_FLOOR = 0.25
#: gamma slacks tried after the policy's when a block has the input bound (gamma matters less
#: than the decay rate there)
BOUND_EXTRA_SLACKS = (0.2, 0.5, 1.0)
#: Where a block has no decay rate down to the floor within the motor noise bound, the bound
#: is relaxed by these factors in turn (the design says so, per block)
MOTOR_STD_RELAX = (1.0, 2.0, 4.0, 8.0)
#: Lowest decay rate the tracker may fall back to when alpha is out of reach within the bounds.
DEFAULT_TRACKER_ALPHA_FLOOR = 0.2
DEFAULT_NOISE_WEIGHT = 10.0            # noise input = weight x channel std: lower gains keep
#                                        the x and y channels sensitive to faults (see README)
DEFAULT_P_MAX = 1.0e4                  # bound on the observer's Lyapunov matrix
DEFAULT_EPS = 1.0e-9                   # absolute floor of every LMI's strictness (min-gamma stage)
DEFAULT_SOLVER = "CLARABEL"

#: Solver tolerances, set explicitly rather than left to the solver's defaults: the certificate
#: demands a margin of ``MARGIN_OVER_TOLERANCE`` times the feasibility tolerance, so a point the
#: solver returns never passes or fails by rounding (names are each solver's own settings).
SOLVER_FEAS_TOL = 1.0e-8
SOLVER_SETTINGS: dict[str, dict[str, float | int]] = {
    "CLARABEL": {"tol_feas": SOLVER_FEAS_TOL, "tol_gap_abs": SOLVER_FEAS_TOL,
                 "tol_gap_rel": SOLVER_FEAS_TOL, "tol_infeas_abs": SOLVER_FEAS_TOL,
                 "tol_infeas_rel": SOLVER_FEAS_TOL, "max_iter": 200},
    # SCS is a first-order method: 1e-8 is out of its reach in reasonable time; at 1e-6 its
    # points are often rejected by the certificate (tools/bench_design reports it).
    "SCS": {"eps_abs": 1.0e-6, "eps_rel": 1.0e-6, "max_iters": 100_000},
}
#: The minimum-gamma stage needs gamma_min only well inside the slack: looser, fewer iterations.
STAGE1_SETTINGS: dict[str, dict[str, float]] = {
    "CLARABEL": {"tol_gap_abs": 1.0e-6, "tol_gap_rel": 1.0e-6, "tol_feas": 1.0e-7},
}
MARGIN_OVER_TOLERANCE = 100.0
#: Relative strictness every LMI must show in the certificate: largest eigenvalue of the LMI
#: <= -REQUIRED_MARGIN * (its largest eigenvalue magnitude, at least 1).
REQUIRED_MARGIN = MARGIN_OVER_TOLERANCE * SOLVER_FEAS_TOL
#: gamma (or the tracker's gain bound) is fixed at (1 + slack) x its minimum and the LMIs'
#: strictness maximised; the slacks are tried in turn until the margin is reached.
DEFAULT_GAMMA_SLACKS = (0.02, 0.05)
#: A slack is kept when its margin is this many times the requirement (else the next is tried).
MARGIN_HEADROOM = 2.0

#: Decoupled blocks are often the same problem in several observers (the vertical block of
#: every observer that keeps z, say): each distinct block LMI is solved once per process.
_BLOCK_CACHE: dict[str, tuple] = {}

# Our status words for the solver's (one table, as cvxpy does for its solvers).
_STATUS = {
    "optimal": "optimal",
    "optimal_inaccurate": "inaccurate",
    "infeasible": "infeasible",
    "infeasible_inaccurate": "infeasible",
    "unbounded": "unbounded",
    "unbounded_inaccurate": "unbounded",
}


@dataclass
class ObserverStructure:
    """Which states an observer estimates with feedback and which it dead-reckons."""

    excluded_sensor: str | None
    channels: tuple[str, ...]
    C: np.ndarray                   # (p, 12)
    feedback_states: tuple[int, ...]   # S: observable subsystem
    dead_reckoned: tuple[int, ...]     # D: propagated open loop


@dataclass
class ObserverResult:
    structure: ObserverStructure
    gamma: float
    alpha: float
    radius: float
    P: np.ndarray                   # (nS, nS), SI coordinates
    K: np.ndarray                   # (h, nS, p)
    T1: np.ndarray                  # (nS, nS)
    T2: np.ndarray                  # (nS, p)
    W: np.ndarray                   # (p, p)
    noise_std: np.ndarray           # (p,)
    status: str
    solve_s: float
    setup_s: float
    solver: str
    gamma_min: float = float("nan")   # stage-1 optimum (gamma is within the margin slack of it)
    margin: dict = field(default_factory=dict)   # :func:`_margin_summary`


@dataclass
class TrackerResult:
    formulation: str
    vertices_rad: np.ndarray
    sigma_rad: float
    A: np.ndarray                   # (h, 16, 16) augmented
    B: np.ndarray                   # (h, 16, 4)
    R: np.ndarray                   # (h, 16, nd)
    K: np.ndarray                   # (h, 4, 16)
    X: np.ndarray                   # (16, 16), SI coordinates
    scaling: np.ndarray             # (16, 16): design coordinates x~ = scaling @ x_c
    gamma: float
    alpha: float
    radius: float
    status: str
    solve_s: float
    setup_s: float
    solver: str
    extra: dict = field(default_factory=dict)
    gamma_min: float = float("nan")
    margin: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- helpers
def _sym(M):
    """Symmetric part of a cvxpy expression (LMIs must be visibly symmetric for cvxpy)."""
    return 0.5 * (M + M.T)


def _solve(problem, which: str, solver: str, hint: str, **opts) -> tuple[str, float]:
    """Solve with the tolerances of :data:`SOLVER_SETTINGS`; (our status word, seconds)."""
    import cvxpy as cp  # solver imports stay inside the functions that need them

    t0 = time.perf_counter()
    try:
        problem.solve(solver=getattr(cp, solver), **{**SOLVER_SETTINGS.get(solver, {}), **opts})
    except cp.error.SolverError as exc:
        raise InfeasibleLMIError(which, f"solver error: {exc}", hint) from exc
    dt = time.perf_counter() - t0
    st = problem.solver_stats
    log.debug("%s: %s in %.3f s (solver %.3f s, %s iterations)", which, problem.status, dt,
              st.solve_time or float("nan"), st.num_iters)
    status = _STATUS.get(problem.status, problem.status)
    if status not in ("optimal", "inaccurate"):
        raise InfeasibleLMIError(which, problem.status, hint)
    return status, dt


# --------------------------------------------------------------------------- margin
@dataclass(frozen=True)
class MarginPolicy:
    r"""How every LMI of a block gets its strictness margin (two solves per block).

    Stage 1 minimises the performance variable :math:`t` (:math:`\gamma^2`, or the squared
    gain bound :math:`\kappa` of an undisturbed tracker block) with the LMIs merely strict,
    :math:`M_k \preceq -\epsilon I`.  Stage 2 fixes :math:`t \le (1 + \delta)^2 t_{min}` and
    maximises the common relative margin :math:`s`:

    .. math:: M_k \preceq -(\epsilon + s\, c_k) I, \qquad c_k = \max(1, \|M_k(x_1)\|_2),

    ``c_k`` being the scale of LMI k at the stage-1 point :math:`x_1`.  The slacks
    :math:`\delta` are tried in turn until every LMI shows :data:`MARGIN_HEADROOM` x
    ``required`` in the certificate's measure (:func:`relative_margin`); the last slack is
    kept if it shows ``required``.  ``fixed`` (tests, studies) instead imposes
    :math:`s = ` ``fixed`` and minimises :math:`t`: a point that lands where it is told.
    """

    slacks: tuple[float, ...] = DEFAULT_GAMMA_SLACKS
    required: float = REQUIRED_MARGIN
    fixed: float | None = None


@dataclass
class MarginOutcome:
    """What the margin stage of one block achieved (all margins relative, see
    :func:`relative_margin`)."""

    perf_min: float                 # stage-1 optimum of t (gamma^2 or kappa)
    perf: float                     # t at the returned point
    slack: float | None             # gamma slack of the returned point (None: fixed margin)
    margin: float                   # smallest margin over the block's LMIs
    worst: str                      # the LMI that has it
    tried: list[tuple[float, float]]   # (slack, margin) of every attempt
    status: str
    solve_s: float


def lmi_extremes(M: np.ndarray) -> tuple[float, float]:
    """(largest eigenvalue, relative margin) of the symmetric part of an LMI matrix ``M``.

    relative margin = ``-lambda_max / max(1, max|lambda|)``: positive when ``M`` is negative
    definite, and the measure of strictness of the whole design (the margin stage maximises
    it, :mod:`design.certificate` demands it).
    """
    ev = np.linalg.eigvalsh(0.5 * (M + M.T))
    return float(ev[-1]), float(-ev[-1] / max(1.0, float(np.max(np.abs(ev)))))


def relative_margin(M: np.ndarray) -> float:
    """The relative margin of :func:`lmi_extremes`."""
    return lmi_extremes(M)[1]


def _solve_with_margin(perf, base: list, lmis: list[tuple[str, object, int]], which: str,
                       solver: str, hint: str, policy: MarginPolicy,
                       eps: float) -> MarginOutcome:
    """The two stages of :class:`MarginPolicy` on one block, as one parametrised problem.

    ``perf`` is the cvxpy variable of stage 1, ``base`` the constraints without a margin
    (bounds on the Lyapunov matrix), ``lmis`` (label, symmetric expression that must be
    negative definite, size).  The problem is written once with parameters (cvxpy DPP): the
    later solves reuse its compilation.  Raises :class:`InfeasibleLMIError` naming the LMI
    and the slacks tried when no slack reaches ``policy.required``.
    """
    import cvxpy as cp

    # Stage 1: c = 0 (s does not enter the LMIs), inv_cap = 0 (no cap on t).  A cap is
    # written as inv_cap * t <= 1 because a large finite cap (t <= 1e12) upsets the solver.
    s = cp.Variable(nonneg=True)
    c = cp.Parameter(len(lmis), nonneg=True, value=np.zeros(len(lmis)))
    inv_cap = cp.Parameter(nonneg=True, value=0.0)
    w_t = cp.Parameter(nonneg=True, value=1.0)
    w_s = cp.Parameter(nonneg=True, value=0.0)
    s_lo = cp.Parameter(nonneg=True, value=0.0)
    s_hi = cp.Parameter(nonneg=True, value=1.0)
    cons = list(base)
    for k, (_, M, n) in enumerate(lmis):
        cons.append(M << -(eps + c[k] * s) * np.eye(n))
    cons += [inv_cap * perf <= 1.0, s >= s_lo, s <= s_hi]
    prob = cp.Problem(cp.Minimize(w_t * perf - w_s * s), cons)

    def margins() -> tuple[float, str]:
        vals = [(relative_margin(np.asarray(M.value)), label) for label, M, _ in lmis]
        return min(vals)

    # Stage 1 only locates gamma_min for the cap (to 1e-6 of itself: far inside any slack);
    # the point kept comes from stage 2, at the full tolerances.
    status, solve_s = _solve(prob, which, solver, hint, **STAGE1_SETTINGS.get(solver, {}))
    perf_min = float(perf.value)
    c.value = np.array([max(1.0, float(np.max(np.abs(np.linalg.eigvalsh(
        0.5 * (np.asarray(M.value) + np.asarray(M.value).T)))))) for _, M, _ in lmis])
    tried: list[tuple[float, float]] = []
    if policy.fixed is not None:
        s_lo.value = s_hi.value = float(policy.fixed)
        status, dt = _solve(prob, which, solver, hint)
        m, worst = margins()
        return MarginOutcome(perf_min, float(perf.value), None, m, worst, [], status,
                             solve_s + dt)
    w_t.value, w_s.value, s_hi.value = 0.0, 1.0, 1.0
    m, worst = margins()
    for slack in policy.slacks:
        inv_cap.value = 1.0 / ((1.0 + slack) ** 2 * perf_min + 1e-12 * max(1.0, perf_min))
        status, dt = _solve(prob, f"{which} (margin stage, gamma slack {slack:.0%})", solver,
                            hint)
        solve_s += dt
        m, worst = margins()
        tried.append((slack, m))
        log.debug("%s: gamma slack %.0f%% -> margin %.2e (%s)", which, 100 * slack, m, worst)
        # Twice the requirement before settling (a larger slack is tried otherwise); the
        # last slack is kept if it reaches the requirement itself.
        last = slack == policy.slacks[-1]
        if m >= (1.0 if last else MARGIN_HEADROOM) * policy.required:
            return MarginOutcome(perf_min, float(perf.value), slack, m, worst, tried, status,
                                 solve_s)
    raise InfeasibleLMIError(
        which, "margin not reached",
        f"the {worst} LMI keeps a relative margin of {m:.2e} < {policy.required:.0e} with "
        f"gamma fixed at {', '.join(f'+{100 * d:.0f}%' for d, _ in tried)} of its minimum "
        f"(margins {', '.join(f'{mm:.2e}' for _, mm in tried)}); allow a larger slack "
        f"(--gamma-slacks) or "
        f"{hint}")


def pinv_T(C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[T1 T2] = pinv([I; C]) (eq. 12), so that T1 + T2 C = I."""
    n = C.shape[1]
    T = np.linalg.pinv(np.vstack([np.eye(n), C]))
    return T[:, :n], T[:, n:]


def observer_structure(model: LPVModel, channels: tuple[str, ...],
                       excluded_sensor: str | None) -> ObserverStructure:
    """Split states into the observable subsystem and the dead-reckoned states.

    A state is dead-reckoned when no channel measures it and no other state depends on it
    (its column of every A_i is zero): it is then unobservable, and propagating it from the
    model rows (``x' = u``) is exact in the linear model.  Any other unobservable mode is an
    error that names the observer and the states (PBH test at every vertex).
    """
    C = output_matrix(channels)
    measured = np.any(C != 0, axis=0)
    offdiag = np.abs(model.A) * (1.0 - np.eye(N_STATE))
    feeds = np.any(offdiag > 0, axis=(0, 1))  # column j non-zero off the diagonal
    dead = tuple(j for j in range(N_STATE) if not measured[j] and not feeds[j])
    keep = tuple(j for j in range(N_STATE) if j not in dead)
    Cs = C[:, keep]
    for i, Ai in enumerate(model.A):
        As = Ai[np.ix_(keep, keep)]
        ev = np.linalg.eigvals(As)
        for lam in ev:
            M = np.vstack([As - lam * np.eye(len(keep)), Cs])
            if np.linalg.matrix_rank(M, tol=1e-9) < len(keep):
                _, _, vh = np.linalg.svd(M)
                mode = np.abs(vh[-1])
                names = [STATE_NAMES[keep[j]] for j in np.argsort(-mode)[:3] if mode[j] > 1e-6]
                raise InfeasibleLMIError(
                    f"observer {excluded_sensor or 'nominal'}", "unobservable",
                    f"mode at eigenvalue {lam:.3g} (states {names}) is unobservable at vertex "
                    f"{i} from channels {list(channels)}; add a channel that measures it "
                    f"(e.g. z_baro for z, psi_mag for psi)")
    return ObserverStructure(excluded_sensor, tuple(channels), C, keep, dead)


# --------------------------------------------------------------------------- decoupling
def decoupled_blocks(A: np.ndarray, *maps: np.ndarray) -> list[list[int]]:
    """Partition state indices into blocks that no matrix couples.

    ``A`` is a vertex stack (h, n, n); each of ``maps`` is an (r, n) or (h, r, n) matrix
    (an output map, or a transposed input/disturbance map) whose rows tie together the states
    they touch.  At hover the quadrotor splits into lateral, vertical and heading blocks (and
    in the yaw-aligned frame the lateral block into two axes).  Solving the LMIs per block
    with a block-diagonal Lyapunov matrix gives the same pole-region guarantee for the whole
    system, and the H-infinity bound of a block-diagonal system is the largest block bound;
    the block LMIs are far smaller, which is what keeps the design within seconds.
    """
    n = A.shape[-1]
    parent = list(range(n))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    def union(i: int, j: int) -> None:
        ri, rj = find(i), find(j)
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)

    coupled = np.any(np.abs(A) > 0, axis=0)
    for i, j in zip(*np.nonzero(coupled | coupled.T)):
        union(int(i), int(j))
    for M in maps:
        M2 = np.any(np.abs(M) > 0, axis=0) if M.ndim == 3 else np.abs(M) > 0
        for row in M2:
            idx = np.flatnonzero(row)
            for j in idx[1:]:
                union(int(idx[0]), int(j))
    blocks: dict[int, list[int]] = {}
    for i in range(n):
        blocks.setdefault(find(i), []).append(i)
    return sorted(blocks.values())


# --------------------------------------------------------------------------- observer
def _observer_block_lmis(A: np.ndarray, R: np.ndarray, C: np.ndarray, noise: np.ndarray, *,
                         alpha: float, radius: float, noise_channel: bool, noise_weight: float,
                         p_max: float):
    """LMIs of Theorem 3.1 + region + noise channel for one decoupled block.

    A: (h, nb, nb), R: (h, nb, nd), C: (pb, nb) (SI).  Returns (t, base constraints,
    [(label, LMI expression that must be negative definite, size)], P, [Phi_i]); ``t`` is
    gamma^2.
    """
    import cvxpy as cp

    h, nb, _ = A.shape
    pb = C.shape[0]
    T1, T2 = pinv_T(C)
    IC = np.eye(pb) - C @ T2
    Sv = noise_weight * np.diag(noise) if noise_channel else np.zeros((pb, pb))
    P = cp.Variable((nb, nb), symmetric=True)
    t = cp.Variable(nonneg=True)            # gamma^2
    I_, Z = np.eye, np.zeros
    base = [P >> I_(nb), P << p_max * I_(nb)]
    lmis, Phis = [], []
    for i in range(h):
        Ri = R[i]
        nd = Ri.shape[1]
        Phi = cp.Variable((nb, pb))
        Phis.append(Phi)
        PN = P @ (T1 @ A[i]) - Phi @ C
        He = PN + PN.T
        lmis.append((f"vertex {i} decay", _sym(He + 2 * alpha * P), nb))
        lmis.append((f"vertex {i} disk",
                     _sym(cp.bmat([[-radius * P, PN], [PN.T, -radius * P]])), 2 * nb))
        PL = Phi @ IC + P @ (T1 @ A[i] @ T2)
        # Performance output C eps (the residual without its direct noise feedthrough, which
        # no gain can change); its row [C, 0, 0, -I] of LMI 18 is Schur-complemented into the
        # first block, giving an LMI of size nb + nd + pb instead of nb + nd + 2 pb.
        H = cp.bmat([
            [He + C.T @ C, P @ (T1 @ Ri), -PL @ Sv],
            [(P @ (T1 @ Ri)).T, -t * I_(nd), Z((nd, pb))],
            [-(PL @ Sv).T, Z((pb, nd)), -t * I_(pb)],
        ])
        lmis.append((f"vertex {i} H-infinity", _sym(H), nb + nd + pb))
    return t, base, lmis, P, Phis


def synthesize_observer(model: LPVModel, structure: ObserverStructure, *,
                        alpha: float = DEFAULT_OBSERVER_ALPHA,
                        radius: float = DEFAULT_OBSERVER_RADIUS,
                        noise_channel: bool = True,
                        noise_weight: float = DEFAULT_NOISE_WEIGHT,
                        noise_std: dict[str, float] | None = None,
                        p_max: float = DEFAULT_P_MAX, eps: float = DEFAULT_EPS,
                        solver: str = DEFAULT_SOLVER,
                        margin: MarginPolicy = MarginPolicy()) -> ObserverResult:
    """Solve Theorem 3.1 + pole region + noise channel for one observer (min gamma, then
    the largest strictness margin at gamma within the slack of :class:`MarginPolicy`).

    ``noise_std`` overrides the channels' default noise (channel name -> 1-sigma, its units).
    Solved per decoupled block (:func:`decoupled_blocks`); gamma is the largest block value.
    """
    t_setup = time.perf_counter()
    S = list(structure.feedback_states)
    chans = structure.channels
    nS, p = len(S), len(chans)
    A = model.A[:, S][:, :, S]
    R = model.R[:, S]
    C = structure.C[:, S]
    noise = np.array([(noise_std or {}).get(c, CHANNELS[CHANNEL_INDEX[c]].noise_std)
                      for c in chans])
    blocks = decoupled_blocks(A, C, np.transpose(R, (0, 2, 1)))
    P_full = np.zeros((nS, nS))
    K = np.zeros((model.h, nS, p))
    gamma2, gamma2_min, solve_s, outcomes = 0.0, 0.0, 0.0, []
    name = f"observer {structure.excluded_sensor or 'nominal'}"
    setup_s = time.perf_counter() - t_setup
    for blk in blocks:
        rows = [k for k in range(p) if np.any(C[k, blk] != 0)]
        if not rows:
            raise InfeasibleLMIError(name, "unobservable",
                                     f"states {[STATE_NAMES[S[j]] for j in blk]} have no channel")
        args = (A[:, blk][:, :, blk], R[:, blk], C[np.ix_(rows, blk)], noise[rows])
        settings = (alpha, radius, noise_channel, noise_weight, p_max, eps, solver, margin,
                    SOLVER_SETTINGS.get(solver))
        key = hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes() for a in args)
                             + repr([a.shape for a in args]).encode() + repr(settings).encode()
                             ).hexdigest()
        label = f"{name}, block {[STATE_NAMES[S[j]] for j in blk]}"
        if key not in _BLOCK_CACHE:
            t0 = time.perf_counter()
            t, base, lmis, P, Phis = _observer_block_lmis(
                *args, alpha=alpha, radius=radius, noise_channel=noise_channel,
                noise_weight=noise_weight, p_max=p_max)
            setup_s += time.perf_counter() - t0
            out = _solve_with_margin(
                t, base, lmis, label, solver,
                f"relax the pole region (alpha={alpha} lower or radius={radius} higher), raise "
                f"p_max={p_max}, or add channels (currently {list(chans)})", margin, eps)
            Pv = np.asarray(P.value)
            Pv = 0.5 * (Pv + Pv.T)
            Kb = [np.linalg.solve(Pv, np.asarray(Ph.value)) for Ph in Phis]
            _BLOCK_CACHE[key] = (out, Pv, Kb)
            solve_s += out.solve_s
        else:
            log.debug("%s: identical to a block solved before; reused", label)
        out, Pv, Kb = _BLOCK_CACHE[key]
        outcomes.append((label, out))
        P_full[np.ix_(blk, blk)] = Pv
        for i, Kbi in enumerate(Kb):
            K[i][np.ix_(blk, rows)] = Kbi
        gamma2 = max(gamma2, out.perf)
        gamma2_min = max(gamma2_min, out.perf_min)
    T1, T2 = pinv_T(C)
    W = np.diag(1.0 / noise)
    status = "optimal" if all(o.status == "optimal" for _, o in outcomes) else "inaccurate"
    return ObserverResult(structure, math.sqrt(max(gamma2, 0.0)), alpha, radius, P_full, K,
                          T1, T2, W, noise, status, solve_s, setup_s, solver,
                          gamma_min=math.sqrt(max(gamma2_min, 0.0)),
                          margin=_margin_summary(outcomes))


def _margin_summary(outcomes: list[tuple[str, MarginOutcome]]) -> dict:
    """What the gains file keeps of the margin stage: the block with the smallest margin,
    and per block the slack used and the margins tried."""
    label, worst = min(outcomes, key=lambda lo: lo[1].margin)
    return {"synthesis_margin": worst.margin, "worst_block": label, "worst_lmi": worst.worst,
            "required_margin": REQUIRED_MARGIN, "solver_feas_tol": SOLVER_FEAS_TOL,
            "blocks": [{"block": lb, "gamma_slack": o.slack, "margin": o.margin,
                        "tried": [list(t) for t in o.tried]} for lb, o in outcomes]}


def observer_matrices(model: LPVModel, res: ObserverResult) -> dict[str, np.ndarray]:
    """Full-size (12-state) continuous observer matrices N, G, L, T2 per vertex
    (:func:`design.observer_form.vertex_matrices`: dead-reckoned rows integrate the model on
    the measured states' channels and the estimate of the rest)."""
    S = list(res.structure.feedback_states)
    D = list(res.structure.dead_reckoned)
    Cs = res.structure.C[:, S]
    p = Cs.shape[0]
    h = model.h
    N = np.zeros((h, N_STATE, N_STATE))
    G = np.zeros((h, N_STATE, N_INPUT))
    L = np.zeros((h, N_STATE, p))
    T2 = np.zeros((N_STATE, p))
    T2[S] = res.T2
    for i in range(h):
        N[i], G[i], L[i] = vertex_matrices(model.A[i], model.B[i], S, D, Cs, res.T1, res.T2,
                                           res.K[i])
    return {"N": N, "G": G, "L": L, "T2": T2}


def zoh(N: np.ndarray, G: np.ndarray, L: np.ndarray, dt: float) -> tuple[np.ndarray, ...]:
    """Exact zero-order-hold discretisation of ``z' = N z + G u + L y`` (vertex stacks)."""
    h, n, _ = N.shape
    m, p = G.shape[2], L.shape[2]
    Phi = np.zeros_like(N)
    Gu = np.zeros_like(G)
    Gy = np.zeros_like(L)
    for i in range(h):
        M = np.zeros((n + m + p, n + m + p))
        M[:n, :n] = N[i]
        M[:n, n:n + m] = G[i]
        M[:n, n + m:] = L[i]
        E = sla.expm(M * dt)
        Phi[i], Gu[i], Gy[i] = E[:n, :n], E[:n, n:n + m], E[:n, n + m:]
    return Phi, Gu, Gy


# --------------------------------------------------------------------------- tracker
def augmented_model(model: LPVModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A_c, B_c, R_c) vertex stacks of the integral-comparator system (SPEC section 6)."""
    h = model.h
    nt = len(TRACKED_STATES)
    Ct = np.zeros((nt, N_STATE))
    for k, j in enumerate(TRACKED_INDEX):
        Ct[k, j] = 1.0
    n = N_STATE + nt
    Ac = np.zeros((h, n, n))
    Bc = np.zeros((h, n, N_INPUT))
    Rc = np.zeros((h, n, model.R.shape[2]))
    for i in range(h):
        Ac[i][:N_STATE, :N_STATE] = model.A[i]
        Ac[i][N_STATE:, :N_STATE] = -Ct
        Bc[i][:N_STATE] = model.B[i]
        Rc[i][:N_STATE] = model.R[i]
    return Ac, Bc, Rc


def _tracker_scaling(A: np.ndarray, B: np.ndarray, alpha: float) -> np.ndarray:
    """Change of coordinates x~ = S x from the Cholesky factor of a shifted-LQR Riccati
    solution: in those coordinates the closed loop is near-normal and the LMI entries are of
    order one (unscaled, clarabel fails on feasible problems, SPEC section 6)."""
    n = A.shape[0]
    Pr = sla.solve_continuous_are(A + alpha * np.eye(n), B, np.eye(n), np.eye(B.shape[1]))
    Lc = np.linalg.cholesky(0.5 * (Pr + Pr.T))
    return Lc.T / np.sqrt(np.linalg.norm(Pr, 2))


@dataclass(frozen=True)
class InputBound:
    r"""Noise-to-input bound of one tracker block (issue 16), as LMIs on ``(X, Xi)``.

    The tracker is fed the estimate :math:`\hat x_c = x_c - e`, so the noise part of its input
    is :math:`\delta u = K e`; with an estimate error of covariance :math:`\Sigma` (SI, the
    channels' noise) its covariance is :math:`K \Sigma K^T = \Xi X^{-1} \Sigma X^{-1} \Xi^T`.
    From :math:`(X - \Sigma)^T \Sigma^{-1} (X - \Sigma) \ge 0`, :math:`X \Sigma^{-1} X \ge
    2X - \Sigma`, so

    .. math::
        \begin{bmatrix} \nu^2 I & \Xi \\ \Xi^T & 2X - \Sigma\end{bmatrix} > 0
        \quad\Rightarrow\quad K \Sigma K^T < \nu^2 I

    (the noise the block passes to its input has standard deviation below ``nu``; the family
    :math:`2\mu X - \mu^2 \Sigma` is no wider: mu is the scale of X, which the other LMIs
    leave free), and also :math:`K X K^T < 2 \nu^2`: on the ellipsoid
    :math:`\mathcal E = \{x: x^T X^{-1} x \le 1\}`, which the decay LMI keeps invariant,
    :math:`|u| < \sqrt 2 \nu`.  A reference step ``x0`` with

    .. math:: \begin{bmatrix} \bar u^2 / (2\nu^2) & x_0^T \\ x_0 & X\end{bmatrix} > 0

    lies in :math:`\bar u^2/(2\nu^2)\,\mathcal E`: its response never asks for more than
    ``u_bar`` (the thrust margin).  A disturbed block keeps its objective gamma_c; in a block
    the disturbance does not reach the objective is ``t`` (``nu^2`` replaced by ``t nu^2``,
    ``NOISE_SHARE_FLOOR <= t < 1``: quieter than the bound where the decay rate allows it; the
    floor leaves the margin stage room).
    """

    cov: np.ndarray                  # (nb, nb) estimate-error covariance, SI
    nu: float                        # bound on the input noise std (N or N m)
    u_bar: float                     # bound on |u| over the ellipsoid (N or N m)
    steps: tuple[np.ndarray, ...] = ()   # reference steps x0 (nb,) the ellipsoid must hold


def _tracker_block_lmis(A: np.ndarray, B: np.ndarray, R: np.ndarray, *, alpha: float,
                        radius: float, input_weight: float, x_max: float, eps: float,
                        bound: InputBound | None = None, keep_gamma: bool = True):
    """LMIs of Corollary 4.1 + disk for one block, in Riccati-scaled coordinates, plus the
    noise-to-input bound (:class:`InputBound`) when ``bound`` is given.

    A (h, nb, nb), B (h, nb, mb), R (h, nb, nd) in SI.  Returns (t, base constraints,
    [(label, LMI expression that must be negative definite, size)], X, [Xi], Sm); ``t`` is
    gamma_c^2, or the squared gain bound kappa of a block the disturbance does not reach.
    """
    import cvxpy as cp

    h, nb, _ = A.shape
    mb = B.shape[2]
    Sm = _tracker_scaling(A[0], B[0], alpha)
    Smi = np.linalg.inv(Sm)
    X = cp.Variable((nb, nb), symmetric=True)
    I_ = np.eye
    # A block the disturbance does not reach has gamma_c = 0 for any stabilising gain, and
    # its LMIs are homogeneous in (X, Xi): minimising gamma would drive X to zero.  There the
    # design is instead the smallest gain bound ||Xi_i||^2 <= kappa with X >= I under the
    # same pole region, which is well posed and gives the gentlest gain the region allows.
    # With an input bound the ellipsoid's size is fixed by the noise and the steps instead
    # (the LMIs are no longer homogeneous): X >= eps I there.
    # With the input bound every block has the bound's objective; the disturbance (weighted
    # by the caller) enters the decay LMI, He(A_cl X) + 2 alpha X + R R^T < 0, so X also
    # bounds the state covariance a white disturbance of that intensity drives.
    disturbed = bool(np.any(np.abs(R) > 0)) and (bound is None or keep_gamma)
    t = cp.Variable(nonneg=True)
    base = [X >> (eps if disturbed or bound is not None else 1.0) * I_(nb),
            X << x_max * I_(nb)]
    lmis, Xis = [], []
    if bound is not None:
        Ss = Sm @ bound.cov @ Sm.T
        lam = float(np.linalg.eigvalsh(Ss)[-1])
    for i in range(h):
        As, Bs, Rs = Sm @ A[i] @ Smi, Sm @ B[i], Sm @ R[i]
        Xi = cp.Variable((mb, nb))
        Xis.append(Xi)
        AX = As @ X - Bs @ Xi
        Zi = AX + AX.T
        if disturbed:
            # Performance output z = [x_c; rho u] = [Sm^-1 x~; -rho K x~]: the paper weighs
            # the augmented state; the input term (rho > 0) keeps the gains, and so the
            # noise the tracker passes to the motors, bounded.
            Zo = cp.vstack([Smi @ X, -input_weight * Xi]) if input_weight > 0 else Smi @ X
            nz = nb + (mb if input_weight > 0 else 0)
            lmis.append((f"vertex {i} corollary 4.1",
                         _sym(cp.bmat([[Zi + Rs @ Rs.T + 2 * alpha * X, Zo.T],
                                       [Zo, -t * I_(nz)]])), nb + nz))
        else:
            Zd = Zi + 2 * alpha * X + (Rs @ Rs.T if bound is not None and np.any(Rs) else 0.0)
            lmis.append((f"vertex {i} decay", _sym(Zd), nb))
            if bound is None:
                base.append(_sym(cp.bmat([[t * I_(mb), Xi], [Xi.T, I_(nb)]])) >> 0)
        lmis.append((f"vertex {i} disk",
                     _sym(cp.bmat([[-radius * X, AX], [AX.T, -radius * X]])), 2 * nb))
        if bound is not None:
            # K X K^T < nu^2, written after the congruence diag(I / nu, I / sqrt(lam)) (same
            # sign, entries of order one: u in units of nu, X in units of the noise
            # ellipsoid's size lam)
            # (undisturbed block: K X K^T < t nu^2, t the objective, see InputBound)
            Xn = Xi / (bound.nu * math.sqrt(lam))
            q = I_(mb) if disturbed else t * I_(mb)
            lmis.append((f"vertex {i} input bound",
                         -_sym(cp.bmat([[q, Xn], [Xn.T, (2 * X - Ss) / lam]])), mb + nb))
    if bound is not None:
        if not disturbed:
            base.append(t >= NOISE_SHARE_FLOOR)
            lmis.append(("noise bound", cp.reshape(t - 1.0, (1, 1), order="C"), 1))
        for k, x0 in enumerate(bound.steps):
            # [[(u_bar/nu)^2 / 2, x0^T], [x0, X]] > 0 after the congruence
            # diag(sqrt(2) nu / u_bar, 1 / sqrt(lam))
            x0s = ((Sm @ x0).reshape(nb, 1) * (math.sqrt(2.0) * bound.nu / bound.u_bar)
                   / math.sqrt(lam))
            lmis.append((f"step {k} ellipsoid",
                         -_sym(cp.bmat([[np.ones((1, 1)), x0s.T], [x0s, X / lam]])), nb + 1))
    return t, base, lmis, X, Xis, Sm


def hinf_sweep(A: np.ndarray, B: np.ndarray, C: np.ndarray, n_freq: int = 400) -> float:
    """Largest singular value of C (jw I - A)^-1 B over a log grid 1e-3..1e3 rad/s and w = 0
    (a lower bound of the H-infinity norm, fine on a grid for these lightly damped loops)."""
    if not np.any(B):
        return 0.0
    best = 0.0
    n = A.shape[0]
    for w in np.concatenate([[0.0], np.logspace(-3, 3, n_freq)]):
        G = C @ np.linalg.solve(1j * w * np.eye(n) - A, B)
        best = max(best, float(np.linalg.svd(G, compute_uv=False)[0]))
    return best


def state_noise_std(noise_std: dict[str, float] | None = None) -> np.ndarray:
    """(12,) noise std per state: the smallest of its channels' (defaults of
    :data:`design.measurements.CHANNELS`, ``noise_std`` overriding by channel name)."""
    over = noise_std or {}
    out = np.full(N_STATE, np.inf)
    for c in CHANNELS:
        j = STATE_NAMES.index(c.state)
        out[j] = min(out[j], float(over.get(c.name, c.noise_std)))
    return np.where(np.isfinite(out), out, 0.0)


def motor_input_coefficients(af) -> np.ndarray:
    """(4,) largest |d setpoint / d U_k| over the motors: the allocation's entries divided by
    the thrust range (normalised setpoint per N, or per N m for U4)."""
    from design.vehicle import allocation_matrix
    return np.abs(allocation_matrix(af)).max(axis=0) / af.thrust_max_per_motor_N


def _block_bound(af, blk: list[int], inputs: list[int], sigma: np.ndarray, motor_std: float,
                 steps: dict[int, float] | None, nb_inputs_per_motor: int = 3) -> InputBound:
    """The :class:`InputBound` of one block: the motor budget ``motor_std`` shared equally
    (in variance) by the ``nb_inputs_per_motor`` inputs each motor mixes (U1, U2 or U3, U4),
    so that every motor's setpoint noise std stays below ``motor_std``; ``steps`` (augmented
    state index -> step size) makes the ellipsoid hold those reference steps with the input
    inside the thrust the airframe has at hover (its share of the smaller of the margins
    down to the lower and up to the upper limit)."""
    coef = motor_input_coefficients(af)[inputs].max()
    nu = motor_std / math.sqrt(nb_inputs_per_motor) / coef
    n = len(blk)
    # An integrator state xi = int (r - x) gets its tracked state's noise times 1 s: the
    # ellipsoid must not be flat along it (min-noise would squeeze X to zero there, leaving
    # the decay LMI without margin); conservative, as int e dt is smaller than e x 1 s.
    sig = np.array([sigma[j] if j < N_STATE else
                    sigma[TRACKED_INDEX[j - N_STATE]] * INTEGRATOR_NOISE_TIME_S for j in blk])
    cov = np.diag(sig ** 2)
    x0s = []
    if steps:
        for k, j in enumerate(blk):
            if j in steps:
                x0 = np.zeros(n)
                x0[k] = steps[j]
                x0s.append(x0)
    if x0s:
        hover = af.hover_thrust_N / 4.0
        margin = min(hover - af.thrust_min_per_motor_N, af.thrust_max_per_motor_N - hover)
        # the same equal share of the margin as of the noise budget, less 3 noise sigmas
        u_bar = max((margin / af.thrust_max_per_motor_N - 3 * motor_std)
                    / math.sqrt(nb_inputs_per_motor) / coef, 1e-3 * nu)
    else:
        u_bar = 3.0 * nu      # any value: without steps only the ratio u_bar / nu matters
    return InputBound(cov=cov, nu=float(nu), u_bar=float(u_bar), steps=tuple(x0s))


def synthesize_tracker(af, model: LPVModel, *, formulation: str = "heading-frame",
                       vertices_rad: np.ndarray | None = None, sigma_rad: float | None = None,
                       alpha: float = DEFAULT_TRACKER_ALPHA,
                       radius: float = DEFAULT_TRACKER_RADIUS,
                       input_weight: float = DEFAULT_TRACKER_INPUT_WEIGHT,
                       x_max: float = 1.0e4, eps: float = DEFAULT_EPS,
                       solver: str = DEFAULT_SOLVER,
                       margin: MarginPolicy = MarginPolicy(),
                       noise_std: dict[str, float] | None = None,
                       motor_std: float | None = None,
                       step_sizes: dict[str, float] | None = None,
                       alpha_floor: float = DEFAULT_TRACKER_ALPHA_FLOOR,
                       disturbance_weight: float = DEFAULT_TRACKER_DISTURBANCE_WEIGHT
                       ) -> TrackerResult:
    """Corollary 4.1 (min gamma_c with alpha-stability) plus a pole disk, per decoupled block,
    then the largest strictness margin within the slack of :class:`MarginPolicy`.

    ``heading-frame`` designs one gain on the yaw-aligned model (the hover model at psi = 0);
    ``paper-lpv`` designs vertex gains over ``vertices_rad`` (default: the model's vertices).

    ``motor_std`` (None: :data:`DEFAULT_TRACKER_MOTOR_STD` on an airframe with thrust limits,
    0 on one that ignores saturation, the paper's, whose thrust cannot give the paper's
    speed, see docs/design.md) > 0 adds the noise-to-input bound of :class:`InputBound` to every block: an
    estimate error with the channels' noise (``noise_std``, :func:`state_noise_std`) moves
    each motor setpoint by at most ``motor_std`` (std, normalised thrust).  ``step_sizes``
    (tracked state -> reference step, m or rad) also makes every block's input stay within
    the airframe's thrust margin at hover for such a step.  Where a block cannot have
    ``alpha`` within those bounds its decay rate is the largest one that it can (bisection
    down to ``alpha_floor``, to 2 %); ``extra["block_alpha"]`` says which, and the result's
    ``alpha`` is the smallest (the decay the certificate checks for the whole loop).  With the
    bound, R enters Corollary 4.1 weighted by ``disturbance_weight`` (its gamma is then per
    unit of the weighted disturbance; ``extra["disturbance_weight"]``).
    """
    t_setup = time.perf_counter()
    if motor_std is None:
        motor_std = 0.0 if af.ignore_saturation else DEFAULT_TRACKER_MOTOR_STD
    if formulation == "heading-frame":
        tmodel = build_lpv(af, (0.0,), math.pi, R=model.R[0])
    elif formulation == "paper-lpv":
        vert = model.vertices_rad if vertices_rad is None else np.asarray(vertices_rad, float)
        tmodel = build_lpv(af, vert, sigma_rad, R=model.R[0])
    else:
        raise ValueError(f"unknown tracker formulation '{formulation}' "
                         f"(choose 'heading-frame' or 'paper-lpv')")
    Ac, Bc, Rc = augmented_model(tmodel)
    h, n, m = Bc.shape
    blocks = decoupled_blocks(Ac, np.transpose(Bc, (0, 2, 1)), np.transpose(Rc, (0, 2, 1)))
    K = np.zeros((h, m, n))
    X_full = np.zeros((n, n))
    S_full = np.zeros((n, n))
    gamma2, gamma2_min, solve_s = 0.0, 0.0, 0.0
    outcomes = []
    names = list(STATE_NAMES) + [f"xi_{s}" for s in TRACKED_STATES]
    sigma = state_noise_std(noise_std)
    block_alpha: list[float] = []
    input_bounds: list[dict] = []
    setup_s = time.perf_counter() - t_setup
    for blk in blocks:
        inputs = [k for k in range(m) if np.any(Bc[:, blk, k] != 0)]
        if not inputs:
            raise InfeasibleLMIError(f"tracker ({formulation})", "uncontrollable",
                                     f"states {[names[j] for j in blk]} have no input")
        t0 = time.perf_counter()
        Rb = Rc[:, blk]
        bound = None
        if motor_std > 0:

            steps = {N_STATE + k: float(step_sizes[st]) for k, st in enumerate(TRACKED_STATES)
                     if step_sizes and st in step_sizes}
            bound = _block_bound(af, blk, inputs, sigma, motor_std, steps)
        else:
            steps = {}
        label = f"tracker ({formulation}), block {[names[j] for j in blk]}"

        def attempt(a_blk: float, bound: InputBound | None):
            # quiet objective: X bounds the state covariance the disturbance of intensity
            # w^2 R R^T drives (He(A_cl X) + w^2 R R^T < 0), and the input bound holds over
            # it too; w sets the disturbance's size against the noise
            Ru = Rb if mode == "gamma" or bound is None else Rb * disturbance_weight
            t, base, lmis, X, Xis, Sm = _tracker_block_lmis(
                Ac[:, blk][:, :, blk], Bc[:, blk][:, :, inputs], Ru, alpha=a_blk,
                radius=radius, input_weight=input_weight, x_max=x_max, eps=eps, bound=bound,
                keep_gamma=mode == "gamma")
            out = _solve_with_margin(
                t, base, lmis, label, solver,
                f"lower alpha={a_blk:.4g}, raise radius={radius}, raise the motor noise bound "
                f"(motor_std={motor_std}), or for 'paper-lpv' narrow the yaw span of the "
                f"tracker vertices (a common X is feasible up to about 90 deg)",
                pol, eps)
            return out, X, Xis, Sm

        pol = margin
        if bound is not None and margin.fixed is None:
            pol = MarginPolicy(slacks=tuple(margin.slacks) + BOUND_EXTRA_SLACKS,
                               required=margin.required)

        def search(bound: InputBound | None):
            """(decay rate, solution): alpha, or the largest below it that the bound allows
            (halve until one is found, then bisect to 2 %); None if none down to the floor."""
            try:
                return alpha, attempt(alpha, bound)
            except InfeasibleLMIError:
                if bound is None or alpha_floor >= alpha:
                    raise
            hi, lo, best = alpha, 0.5 * alpha, None
            while best is None:
                if lo < alpha_floor:
                    return None
                try:
                    best = (lo, attempt(lo, bound))
                except InfeasibleLMIError:
                    hi, lo = lo, 0.5 * lo
            while hi - lo > 0.02 * hi:
                mid = 0.5 * (lo + hi)
                try:
                    best = (mid, attempt(mid, bound))
                    lo = mid
                except InfeasibleLMIError:
                    hi = mid
            return best

        # A disturbed block keeps Corollary 4.1's gamma as its objective under the bound
        # ("gamma": the stiffest loop the noise budget allows); where that is out of reach
        # numerically it takes the quiet objective ("quiet", see InputBound)
        disturbed_blk = bool(np.any(np.abs(Rb) > 0))
        modes = ("gamma", "quiet") if bound is not None and disturbed_blk else ("quiet",)
        found, m_std, mode = None, motor_std, modes[0]
        for factor in (MOTOR_STD_RELAX if bound is not None else (1.0,)):
            m_std = motor_std * factor
            b_try = (None if bound is None else
                     _block_bound(af, blk, inputs, sigma, m_std, steps))
            for mode in modes:
                found = search(b_try)
                if found is not None:
                    break
            if found is not None:
                bound = b_try
                break
            log.warning("%s: no decay rate down to alpha %.3g within a motor noise std of %.3g; "
                        "the bound is relaxed", label, alpha_floor, m_std)
        if found is None:
            raise InfeasibleLMIError(label, f"infeasible down to alpha={alpha_floor}",
                                     f"the noise-to-input bound (motor std up to {m_std:.3g}) "
                                     f"is out of reach: raise it or lower the noise; raise "
                                     f"radius={radius}, or for 'paper-lpv' narrow the yaw span "
                                     f"of the tracker vertices (a common X is feasible up to "
                                     f"about 90 deg)")
        a_blk, (out, X, Xis, Sm) = found
        if a_blk < alpha:
            log.info("%s: alpha %.3g out of reach within a motor noise std of %.3g; decay %.3g",
                     label, alpha, m_std, a_blk)
        block_alpha.append(a_blk)
        if bound is not None:
            input_bounds.append({"states": [names[j] for j in blk],
                                 "inputs": [INPUT_NAMES[k] for k in inputs],
                                 "alpha": a_blk, "motor_std": m_std, "objective": mode,
                                 "nu": bound.nu, "u_bar": bound.u_bar,
                                 "noise_std": [float(v) for v in np.sqrt(np.diag(bound.cov))],
                                 "steps": [x.tolist() for x in bound.steps]})
        setup_s += time.perf_counter() - t0 - out.solve_s
        solve_s += out.solve_s
        outcomes.append((label, out))
        Xv = np.asarray(X.value)
        Xv = 0.5 * (Xv + Xv.T)
        Xinv = np.linalg.inv(Xv)
        for i, Xi in enumerate(Xis):
            K[i][np.ix_(inputs, blk)] = np.asarray(Xi.value) @ Xinv @ Sm
        Smi = np.linalg.inv(Sm)
        X_full[np.ix_(blk, blk)] = Smi @ Xv @ Smi.T
        S_full[np.ix_(blk, blk)] = Sm
        if bound is not None and mode != "gamma":
            pass                        # t is the noise share; gamma from the sweep below
        elif np.any(np.abs(Rb) > 0):    # t is gamma_c^2 only where the disturbance acts
            gamma2 = max(gamma2, out.perf)
            gamma2_min = max(gamma2_min, out.perf_min)
    status = "optimal" if all(o.status == "optimal" for _, o in outcomes) else "inaccurate"
    if motor_std > 0 and gamma2 == 0.0 and np.any(Rc):
        # a disturbed block had the quiet objective: gamma from the closed loop instead,
        # the H-infinity norm from d to z = [x_c; rho u] (frequency sweep, vertex 0)
        gamma2 = gamma2_min = hinf_sweep(Ac[0] - Bc[0] @ K[0], Rc[0],
                                         np.vstack([np.eye(n), -input_weight * K[0]])) ** 2
    return TrackerResult(formulation, tmodel.vertices_rad, tmodel.sigma_rad, Ac, Bc, Rc, K,
                         X_full, S_full, math.sqrt(max(gamma2, 0.0)), min(block_alpha),
                         radius, status, solve_s, setup_s, solver,
                         extra={"blocks": [[names[j] for j in b] for b in blocks],
                                "block_alpha": block_alpha, "alpha_asked": alpha,
                                "motor_std": motor_std,
                                "disturbance_weight": disturbance_weight if motor_std > 0
                                else 1.0,
                                "input_bound": input_bounds},
                         gamma_min=math.sqrt(max(gamma2_min, 0.0)),
                         margin=_margin_summary(outcomes))
