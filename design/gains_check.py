"""The cheap part of ``python -m design verify``, for the companion at load (no cvxpy, no scipy).

:func:`check_file` reads a gains file and refuses it (:class:`GainsIntegrityError`, a
:class:`design.errors.GainsFileError`) when

1. its integrity record is missing, or a field's digest no longer matches its content (the
   file was edited after the design wrote it: the message names the first field that
   differs, e.g. ``tracker.K``), or the record's own table digest does not match;
2. a structural identity of the design does not hold (microseconds each, numpy only):
   the bank's incidence (``nominal`` on every channel, then one ``no_<s>`` observer per
   monitored sensor, in order, on every channel but that sensor's; then one ``no_<a|b>`` per group of units the decision reports together, on every channel but the group's), the states split into
   Lyapunov and dead-reckoned ones, ``T2 = pinv([I; C])`` of the observer's channels (zero
   rows on the dead-reckoned states), per vertex ``N = T1 A - K C``, ``L = K + N T2``,
   ``G = T1 B`` (dead-reckoned rows: :mod:`design.observer_form`), ``P`` and the tracker's ``X``
   symmetric positive definite, the tracker's gain count (one for ``heading-frame``).

What it does not redo: the LMIs, the pole regions, the ZOH discretisation (``Phi``,
``Gamma_u``, ``Gamma_y``: covered by the digests) -- that is ``python -m design verify``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from design.conventions import N_STATE, STATE_INDEX, STATE_NAMES
from design.errors import GainsFileError
from design.gains import (
    INTEGRITY_SCHEME,
    Gains,
    field_digests,
    from_dict,
    observer_name,
    read_dict,
    table_digest,
)
from design.measurements import output_matrix
from design.observer_form import vertex_matrices

STRUCT_TOL = 1.0e-7        # relative, as the certificate's structure check


class GainsIntegrityError(GainsFileError):
    """A gains file differs from what the design wrote (``field``: the first one named)."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


def integrity_problems(d: dict[str, Any]) -> tuple[list[str], str | None]:
    """(fields whose digest differs / is missing / is extra, in file order; a problem with
    the record itself or None)."""
    rec = d.get("integrity")
    if not isinstance(rec, dict) or not isinstance(rec.get("fields"), dict):
        return [], "no integrity record"
    if rec.get("scheme") != INTEGRITY_SCHEME:
        return [], f"integrity scheme {rec.get('scheme')!r} is not {INTEGRITY_SCHEME!r}"
    stored: dict[str, str] = rec["fields"]
    now = field_digests(d)
    differ = [k for k, v in now.items() if stored.get(k) != v]
    differ += [k for k in stored if k not in now]
    if not differ and rec.get("sha256") != table_digest(stored):
        return [], "the integrity record's table digest does not match its fields"
    return differ, None


def check_integrity(d: dict[str, Any], source: str) -> None:
    """Raise :class:`GainsIntegrityError` unless every field matches its recorded digest."""
    differ, problem = integrity_problems(d)
    if problem == "no integrity record":
        raise GainsIntegrityError(
            f"{source}: gains file has no integrity record (written before gains files "
            f"carried hashes, or by hand): re-run `python -m design --out {source}`")
    if problem is not None:
        raise GainsIntegrityError(f"{source}: gains file integrity record edited: {problem}")
    if differ:
        when = "certification" if d.get("certified") is True else "the design wrote it"
        more = f" ({len(differ)} fields differ: {', '.join(differ[:6])}" \
               f"{', ...' if len(differ) > 6 else ''})" if len(differ) > 1 else ""
        raise GainsIntegrityError(
            f"{source}: gains file edited after {when}: {differ[0]} differs from the "
            f"certified hash{more}", field=differ[0])


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / max(1.0, float(np.abs(a).max()))) if a.size else 0.0


def _spd(M: np.ndarray) -> str | None:
    """Why ``M`` is not symmetric positive definite (None if it is)."""
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        return f"is not square ({M.shape})"
    if _rel(M, M.T) > 1e-9:
        return f"is not symmetric (relative asymmetry {_rel(M, M.T):.1e})"
    try:
        np.linalg.cholesky(0.5 * (M + M.T))
    except np.linalg.LinAlgError:
        return "is not positive definite"
    return None


def structure_problems(g: Gains) -> list[str]:
    """Every structural identity that fails (module docstring, item 2); [] if all hold."""
    bad: list[str] = []
    names = [c["name"] for c in g.channels]
    sensor_of = {c["name"]: c.get("sensor") for c in g.channels}
    # incidence: nominal, then one observer per monitored sensor, in order
    expected = [None, *g.monitored_sensors]
    got = [o.excluded_sensor for o in g.observers]
    units = {c.get("sensor") for c in g.channels}
    # after the GOS bank: the safe observers of the groups (excluded "a|b", every unit known)
    extra = got[len(expected):]
    if got[:len(expected)] != expected or any(
            e is None or "|" not in e or not set(e.split("|")) <= units for e in extra):
        bad.append(f"observers exclude {got}, expected {expected} (nominal, then "
                   f"monitored_sensors in order, then groups 'a|b')")
    for o in g.observers:
        where = f"observers[{o.name}]"
        if o.name != observer_name(o.excluded_sensor):
            bad.append(f"{where}: name does not match its excluded sensor "
                       f"{o.excluded_sensor!r}")
        excl = set() if o.excluded_sensor is None else set(o.excluded_sensor.split("|"))
        want = [n for n in names if sensor_of[n] not in excl]
        if list(o.channels) != want:
            bad.append(f"{where}.channels: {list(o.channels)}, expected {want} (every "
                       f"channel but those of sensor {o.excluded_sensor})")
            continue
        if sorted(o.lyapunov_states + o.dead_reckoned_states, key=STATE_INDEX.get) \
                != list(STATE_NAMES) or set(o.lyapunov_states) & set(o.dead_reckoned_states):
            bad.append(f"{where}: lyapunov_states and dead_reckoned_states do not split "
                       f"the states")
            continue
        S = [STATE_INDEX[s] for s in o.lyapunov_states]
        D = [STATE_INDEX[s] for s in o.dead_reckoned_states]
        C = output_matrix(o.channels)
        Cs = C[:, S]
        if D and np.abs(C[:, D]).max() > 0:
            bad.append(f"{where}: a dead-reckoned state is measured by its channels")
        T = np.linalg.pinv(np.vstack([np.eye(len(S)), Cs]))
        T1, T2 = T[:, :len(S)], T[:, len(S):]
        if _rel(T2, o.T2[S]) > 1e-8 or (D and np.abs(o.T2[D]).max() > 0):
            bad.append(f"{where}.T2 is not pinv([I; C]) of the observer's channels")
        why = _spd(o.P)
        if o.P.shape != (len(S), len(S)):
            bad.append(f"{where}.P has shape {o.P.shape}, expected {(len(S), len(S))}")
        elif why:
            bad.append(f"{where}.P {why}")
        for i in range(len(g.vertices_rad)):
            A, B = g.A[i], g.B[i]
            N_ref, G_ref, L_ref = vertex_matrices(A, B, S, D, Cs, T1, T2, o.K[i][S])
            for name, mine, theirs in (("N", N_ref, o.N[i]), ("G", G_ref, o.G[i]),
                                       ("L", L_ref, o.L[i])):
                e = _rel(mine, theirs)
                if e > STRUCT_TOL:
                    bad.append(f"{where}.{name}: vertex {i} differs from its definition "
                               f"({'N = T1 A - K C' if name == 'N' else 'L = K + N T2' if name == 'L' else 'G = T1 B'}) "
                               f"by {e:.1e}")
    t = g.tracker
    n_t = N_STATE + len(t.tracked_states)
    if t.formulation == "heading-frame" and t.K.shape[0] != 1:
        bad.append(f"tracker.K: heading-frame holds one gain, not {t.K.shape[0]}")
    why = _spd(t.X)
    if t.X.shape != (n_t, n_t):
        bad.append(f"tracker.X has shape {t.X.shape}, expected {(n_t, n_t)}")
    elif why:
        bad.append(f"tracker.X {why}")
    if t.scaling.shape != (n_t, n_t):
        bad.append(f"tracker.scaling has shape {t.scaling.shape}, expected {(n_t, n_t)}")
    return bad


def check_dict(d: dict[str, Any], source: str = "<gains>", integrity: bool = True) -> Gains:
    """Parse ``d`` (:func:`design.gains.from_dict`) and check it: integrity (unless
    ``integrity`` is False), then structure.  Raises :class:`GainsIntegrityError`."""
    if integrity:
        check_integrity(d, source)
    g = from_dict(d, source)
    bad = structure_problems(g)
    if bad:
        raise GainsIntegrityError(f"{source}: gains file fails a structural identity of the "
                                  f"design: {bad[0]}"
                                  + (f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""),
                                  field=bad[0].split(":")[0].split(" ")[0])
    return g


def check_file(path: str | Path, integrity: bool = True) -> Gains:
    """Read and check a gains file (module docstring); the parsed gains."""
    return check_dict(read_dict(path), str(path), integrity)
