r"""The full-size (12-state) observer of one vertex from its reduced design: one definition.

The synthesis (:func:`design.synthesis.observer_matrices`), the companion's structural check at
load (:mod:`design.gains_check`) and the certificate (:mod:`design.certificate`) all build the
stored ``N``, ``G``, ``L`` from the LMI result with :func:`vertex_matrices`.

An observer on channels ``C`` estimates the feedback states ``S`` (the observable subsystem,
``C_S = C[:, S]``) with the paper's form, ``xhat_S = z_S + T_2 y``,

.. math::
    z_S' = N_S z_S + T_1 B_S \delta u + L_S y,\qquad N_S = T_1 A_{SS} - K C_S,
    \qquad L_S = K + N_S T_2,

and dead-reckons the states ``D`` that no channel measures and no other state depends on (x
when the x sensor is dropped, y for y, psi for the psi|mag group): their rows integrate the
model, ``x_D' = A_{DS} v_S + B_D \delta u``, on

.. math::
    v_S = (I - \Pi)\, \hat x_S + M y ,

the estimate with every state a channel measures replaced by the mean of its channels
(``Pi`` selects those states, ``M`` averages their channels).  For the position rows
(``x' = u``, ``y' = v``: world velocities) this integrates the measured velocity rather than
the estimate's: white measurement noise integrates to a random walk (0.05 m/s at 250 Hz:
7 mm after 5 s), while the estimate's velocity carries what the observer's model misses --
on ``realistic`` the wind gusts bias it by 0.03-0.05 m/s for seconds (seed 8: 0.13 m of
dead-reckoned drift over a 5 s y fault).  Written in ``z``:
``N_DS = A_DS (I - Pi)``, ``L_D = A_DS ((I - Pi) T_2 + M)``, ``G_D = B_D``.

Dead-reckoned rows feed neither the residuals (``C`` has no D column) nor the S states, so
they change only the estimate an FTC switch hands to the tracker, never a diagnosis.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from design.conventions import N_STATE


def measured_average(Cs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(Pi, M)`` of the feedback states for channels ``Cs`` (p, |S|).

    ``Pi`` (|S|,) is 1 where at least one channel measures the state, ``M`` (|S|, p) averages
    the channels of each measured state (``M[s, c] = Cs[c, s] / n_s``, rows of 0 elsewhere).
    """
    counts = np.abs(Cs).sum(axis=0)
    Pi = (counts > 0).astype(float)
    M = np.divide(Cs.T, counts[:, None], out=np.zeros(Cs.T.shape), where=counts[:, None] > 0)
    return Pi, M


def vertex_matrices(A: np.ndarray, B: np.ndarray, S: Sequence[int], D: Sequence[int],
                    Cs: np.ndarray, T1: np.ndarray, T2: np.ndarray,
                    Ks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Full-size continuous ``(N, G, L)`` of one vertex (module docstring).

    Parameters
    ----------
    A, B : (12, 12), (12, m) the vertex's hover model (SI, ENU/FLU).
    S, D : feedback and dead-reckoned state indices (disjoint; the rest of the 12 unused).
    Cs : (p, |S|) the observer's channels on S; ``T1`` (|S|, |S|), ``T2`` (|S|, p) with
        ``T1 + T2 Cs = I``; ``Ks`` (|S|, p) the gain of the LMI result.

    Returns
    -------
    N (12, 12), G (12, m), L (12, p): ``z' = N z + G du + L y``; rows outside S and D zero.
    """
    S, D = list(S), list(D)
    p = Cs.shape[0]
    N = np.zeros((N_STATE, N_STATE))
    G = np.zeros((N_STATE, B.shape[1]))
    L = np.zeros((N_STATE, p))
    Ns = T1 @ A[np.ix_(S, S)] - Ks @ Cs
    N[np.ix_(S, S)] = Ns
    G[S] = T1 @ B[S]
    L[S] = Ks + Ns @ T2
    if D:
        Pi, M = measured_average(Cs)
        ADS = A[np.ix_(D, S)]
        keep = ADS * (1.0 - Pi)[None, :]                  # A_DS (I - Pi)
        N[np.ix_(D, S)] = keep
        G[D] = B[D]
        L[D] = keep @ T2 + ADS @ M
    return N, G, L
