"""Structural isolability of the failure units: which can have a GOS observer, which fire
which observer, and which pairs of units can be told apart with the channels the stream
carries.  Small pure functions on numpy arrays (no cvxpy, no scipy).

Definitions (``A`` the (h, 12, 12) stack of LPV vertices, channels and units of
:mod:`design.measurements`):

* **own observer** (:func:`observer_feasible`): unit k can have a GOS observer ``no_k``
  when the pair (A_i, C) of the channels without k's is observable at every vertex once the
  states that no channel measures and no other state depends on are set aside
  (dead-reckoned, as :func:`design.synthesis.observer_structure` does).  Any other
  unobservable mode makes the pair undetectable (the hover model has no stable
  unobservable mode: every eigenvalue is 0) and the unit gets no observer.
* **signature** of a fault on unit k (:func:`signatures`): which GOS observers' residuals it
  reaches.  Two signatures per unit:

  - ``any``: observer j uses a channel of k (a time-varying fault on a channel an observer
    uses always reaches its residual: the observers that use k measure k's states through
    the dynamics as well, or they would be dead-reckoned);
  - ``bias``: additionally the fault is seen when it is a *constant* bias: it is not when
    some constant state deviation explains it, ``A_i e = 0`` and ``C_j e = F_k b`` for a
    ``b != 0`` (an invariant zero at s = 0 of (A_i, C_j) with the fault directions F_k;
    rank test at every vertex).  A bias on x (or y) is hidden from every observer (nothing
    else measures horizontal position); a bias on psi is hidden from ``no_mag``, where psi
    is the only heading source, and one on mag from ``no_psi``: the bias signatures of psi
    and mag are equal.

* **isolable** (:func:`pairwise`): units a and b can be told apart when both their ``any``
  and their ``bias`` signatures differ (``"yes"``); ``"not-bias"`` when only the ``any``
  signatures differ (a constant bias on one looks like one on the other); ``"no"`` when
  the ``any`` signatures are equal.
* **groups** (:func:`verdict_table`): the decision's table from a fired pattern (bit mask
  over the bank's GOS residuals) to the units whose ``any`` or ``bias`` signature is that
  pattern.  One unit: it is isolated; several: they are reported as their group, never as
  one of them.  All-zero signatures (undetectable) are left out.

The disturbance input R is not an unknown input here (the observers attenuate it, they do
not decouple it); see docs/design.md.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from design.conventions import STATE_NAMES
from design.errors import QuadfdiError
from design.measurements import CHANNEL_NAMES, CHANNELS, CHANNEL_INDEX, output_matrix, sensors

_RANK_TOL = 1e-9

class IsolabilityError(QuadfdiError, ValueError):
    """A requested monitored unit is unknown or cannot have its own observer."""


#: Pairwise verdicts (:func:`pairwise`).
YES, NOT_BIAS, NO = "yes", "not-bias", "no"


def unit_channels(unit: str, channels: Sequence[str] = CHANNEL_NAMES) -> tuple[str, ...]:
    """The channels of ``channels`` that belong to ``unit``."""
    return tuple(c for c in channels if CHANNELS[CHANNEL_INDEX[c]].sensor == unit)


def without(unit: str | None, channels: Sequence[str] = CHANNEL_NAMES) -> tuple[str, ...]:
    """The channels of ``channels`` not of ``unit`` (None: all)."""
    return tuple(c for c in channels if unit is None or CHANNELS[CHANNEL_INDEX[c]].sensor != unit)


def dead_reckoned(A: np.ndarray, C: np.ndarray) -> tuple[int, ...]:
    """States no row of C measures and no other state depends on (zero off-diagonal column
    of every vertex): propagated open loop."""
    measured = np.any(C != 0, axis=0)
    off = np.abs(A) * (1.0 - np.eye(A.shape[-1]))
    feeds = np.any(off > 0, axis=(0, 1))
    return tuple(j for j in range(A.shape[-1]) if not measured[j] and not feeds[j])


def unobservable_states(A: np.ndarray, C: np.ndarray) -> tuple[str, ...]:
    """Names of the states in an unobservable mode of (A_i, C) at some vertex, after the
    dead-reckoned states are set aside (PBH test); () when the rest is observable."""
    dead = dead_reckoned(A, C)
    keep = [j for j in range(A.shape[-1]) if j not in dead]
    Cs = C[:, keep]
    bad: set[str] = set()
    for Ai in A:
        As = Ai[np.ix_(keep, keep)]
        for lam in np.linalg.eigvals(As):
            M = np.vstack([As - lam * np.eye(len(keep)), Cs])
            if np.linalg.matrix_rank(M, tol=_RANK_TOL) < len(keep):
                _, _, vh = np.linalg.svd(M)
                mode = np.abs(vh[-1])
                bad.update(STATE_NAMES[keep[j]] for j in np.flatnonzero(mode > 1e-6))
    return tuple(s for s in STATE_NAMES if s in bad)


def observer_feasible(A: np.ndarray, unit: str,
                      channels: Sequence[str] = CHANNEL_NAMES) -> tuple[bool, tuple[str, ...]]:
    """(can unit have its own GOS observer, the states left unobservable without it)."""
    rest = without(unit, channels)
    if not rest:
        return False, tuple(STATE_NAMES)
    bad = unobservable_states(A, output_matrix(rest))
    return not bad, bad


def bias_visible(A: np.ndarray, obs_channels: Sequence[str], unit: str) -> bool:
    """A constant bias on ``unit``'s channels reaches an observer on ``obs_channels``.

    Hidden when ``[[A_i, 0], [C, -F]]`` has a null vector with a non-zero bias part at every
    vertex (F: the unit's channels as columns of the identity on ``obs_channels``)."""
    chans = list(obs_channels)
    idx = [k for k, c in enumerate(chans) if CHANNELS[CHANNEL_INDEX[c]].sensor == unit]
    if not idx:
        return False
    C = output_matrix(chans)
    F = np.zeros((len(chans), len(idx)))
    for col, k in enumerate(idx):
        F[k, col] = 1.0
    n, m = A.shape[-1], len(idx)
    for Ai in A:
        M = np.block([[Ai, np.zeros((n, m))], [C, -F]])
        _, sv, vh = np.linalg.svd(M)
        rank = int(np.sum(sv > _RANK_TOL * max(1.0, sv[0])))
        null = vh[rank:]
        # visible at this vertex when no null vector moves the bias: then visible at all
        if null.shape[0] == 0 or np.linalg.norm(null[:, n:]) < 1e-9:
            return True
    return False


def signatures(A: np.ndarray, bank: Mapping[str, Sequence[str]],
               units: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """(S_any, S_bias), each (len(bank), len(units)) bool: row j = GOS observer j of
    ``bank`` (name -> its channels, in residual order), column k = a fault on unit k."""
    names = list(bank)
    S_any = np.zeros((len(names), len(units)), dtype=bool)
    S_bias = np.zeros_like(S_any)
    for j, name in enumerate(names):
        chans = tuple(bank[name])
        for k, u in enumerate(units):
            S_any[j, k] = bool(unit_channels(u, chans))
            S_bias[j, k] = S_any[j, k] and bias_visible(A, chans, u)
    return S_any, S_bias


def pairwise(S_any: np.ndarray, S_bias: np.ndarray, units: Sequence[str]
             ) -> dict[str, dict[str, str]]:
    """Per pair of units: ``"yes"``, ``"not-bias"`` or ``"no"`` (module docstring)."""
    out: dict[str, dict[str, str]] = {}
    for a, ua in enumerate(units):
        row = {}
        for b, ub in enumerate(units):
            if a == b:
                continue
            if np.array_equal(S_any[:, a], S_any[:, b]):
                row[ub] = NO
            elif np.array_equal(S_bias[:, a], S_bias[:, b]) and S_bias[:, a].any():
                row[ub] = NOT_BIAS
            else:
                row[ub] = YES
        out[ua] = row
    return out


def mask_of(column: np.ndarray) -> int:
    """A signature column as a bit mask over residuals (bit j: residual j fires)."""
    return int(sum(1 << j for j in np.flatnonzero(column)))


def verdict_table(S_any: np.ndarray, S_bias: np.ndarray, units: Sequence[str]
                  ) -> list[tuple[int, tuple[str, ...]]]:
    """(pattern mask, the units it points to) for every non-zero signature, ``any``
    signatures first in unit order, then the ``bias`` ones not already listed; a unit is
    named once per pattern."""
    table: dict[int, list[str]] = {}
    for S in (S_any, S_bias):
        for k, u in enumerate(units):
            m = mask_of(S[:, k])
            if m and u not in table.setdefault(m, []):
                table[m].append(u)
    return [(m, tuple(u for u in units if u in us)) for m, us in table.items()]


def group_name(units: Sequence[str]) -> str:
    """The reported name of a group of units (``"psi|mag"``); one unit: its name."""
    return "|".join(units)


#: Units the design's own choice leaves out although they pass the analysis, and why
#: (``python -m design --monitored`` can still ask for them).
LEFT_OUT: dict[str, str] = {
    "velocity": "its observer estimates velocity from the position channels alone and "
                "carries the hover model's manoeuvre mismatch: fault-free it fired after "
                "the reference step in 9 of 20 runs of the default campaign",
}


def analyse(A: np.ndarray, channels: Sequence[str] = CHANNEL_NAMES,
            monitored: Sequence[str] | None = None,
            left_out: Mapping[str, str] | None = None) -> dict[str, Any]:
    """The whole analysis for the gains file and ``python -m design``.

    ``monitored``: the GOS bank's units (None: every unit that can have an observer, the
    design's choice, but those of ``left_out``, default :data:`LEFT_OUT`).  Returns plain JSON-ready data: ``units``, ``observable`` (unit ->
    bool), ``unobservable_without`` (unit -> states), ``candidates`` (the units that can
    have an observer), ``monitored``, ``residuals`` (observer names in residual order),
    ``signature_any`` / ``signature_bias`` (rows residuals, columns units, 0/1),
    ``pairwise``, ``verdicts`` (list of ``{"mask", "units", "name"}``) and ``groups`` (the
    verdicts with more than one unit).
    """
    units = tuple(u for u in sensors() if unit_channels(u, channels))
    feas = {u: observer_feasible(A, u, channels) for u in units}
    candidates = tuple(u for u in units if feas[u][0])
    left = dict(LEFT_OUT if left_out is None else left_out) if monitored is None else {}
    mon = tuple(u for u in candidates if u not in left) if monitored is None \
        else tuple(monitored)
    for u in mon:
        if u not in units:
            raise IsolabilityError(f"unknown failure unit {u!r}; units are {units}")
        if not feas[u][0]:
            raise IsolabilityError(f"unit {u!r} cannot have its own observer: without its channels "
                             f"the states {list(feas[u][1])} are unobservable")
    bank = {f"no_{u}": without(u, channels) for u in mon}
    S_any, S_bias = signatures(A, bank, units)
    table = verdict_table(S_any, S_bias, units)
    return {
        "units": list(units),
        "observable": {u: bool(feas[u][0]) for u in units},
        "unobservable_without": {u: list(feas[u][1]) for u in units},
        "candidates": list(candidates),
        "monitored": list(mon),
        "residuals": list(bank),
        "signature_any": S_any.astype(int).tolist(),
        "signature_bias": S_bias.astype(int).tolist(),
        "pairwise": pairwise(S_any, S_bias, units),
        "verdicts": [{"mask": m, "units": list(us), "name": group_name(us)}
                     for m, us in table],
        "groups": [list(us) for _, us in table if len(us) > 1],
        "left_out": {u: why for u, why in left.items() if u in candidates},
    }


def format_table(a: Mapping[str, Any]) -> str:
    """The analysis as text (printed by ``python -m design``)."""
    units = a["units"]
    w = max(8, max(len(u) for u in units) + 1)
    wr = max([w] + [len(r) + 1 for r in a["residuals"]])
    lines = ["isolability (structural, channels the stream carries):",
             "  own observer: " + ", ".join(
                 f"{u} {'yes' if a['observable'][u] else 'no (' + ','.join(a['unobservable_without'][u]) + ' unobservable)'}"
                 for u in units),
             "  monitored: " + ",".join(a["monitored"]),
             "  signature (fault on unit -> residuals that fire; 1 any fault, b only "
             "time-varying, . none):",
             "  " + "residual".ljust(wr) + "".join(u.rjust(w) for u in units)]
    for j, r in enumerate(a["residuals"]):
        cells = []
        for k in range(len(units)):
            s_any, s_b = a["signature_any"][j][k], a["signature_bias"][j][k]
            cells.append(("1" if s_b else "b" if s_any else ".").rjust(w))
        lines.append("  " + r.ljust(wr) + "".join(cells))
    lines.append("  pairwise (+ isolable, b isolable unless a constant bias, - not):")
    sym = {YES: "+", NOT_BIAS: "b", NO: "-"}
    lines.append("  " + "".ljust(w) + "".join(u.rjust(w) for u in units))
    for ua in units:
        lines.append("  " + ua.ljust(w) + "".join(
            ("=" if ua == ub else sym[a["pairwise"][ua][ub]]).rjust(w) for ub in units))
    groups = a["groups"]
    for u, why in (a.get("left_out") or {}).items():
        lines.append(f"  {u}: observable, left out of the design's choice ({why})")
    for u, why in (a.get("synthesis_failed") or {}).items():
        lines.append(f"  {u}: observable, but its observer LMIs are infeasible: not monitored "
                     f"({why.split('. ')[0]})")
    safe = a.get("safe_observers") or {}
    lines.append("  groups reported as one: " + (", ".join(
        "|".join(g) + (f" (FTC: {safe['|'.join(g)]})" if safe.get("|".join(g)) else
                       " (no safe observer: FTC holds)" if "|".join(g) in safe else "")
        for g in groups) if groups else "none"))
    return "\n".join(lines)
