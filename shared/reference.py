"""The tracking reference w(t) = (x, y, z, psi) of a scenario: one compiled evaluation.

A scenario's ``[[reference]]`` entries are packed by :func:`reference_table` into one
float64 table (one row per entry, columns :data:`REF_COLUMNS`) and evaluated by the numba
kernel :func:`reference_at`, which every consumer calls: the companion
(``companion.app.ReferenceSchedule.at``), the in-process engine (``tools.loop_kernel.run``,
from inside its compiled loop), ``shared.scenario.Scenario.reference_at`` and the run
analysis (:func:`reference_series`).

Semantics of entry ``j`` (times ``t_j`` strictly increasing, ``t_0 = 0``), for
``t_j <= t < t_{j+1}`` (the last entry: to the end of the run), ``tau = t - t_j``:

* default (old files): ``w(t) = w_j`` (piecewise constant, held from ``t_j``);
* ``ramp`` (not on the last entry): ``w(t) = w_j + (tau / (t_{j+1} - t_j)) (w_{j+1} - w_j)``,
  linear from this entry's values to the next entry's, reached at ``t_{j+1}``;
* ``psi_rate`` (rad/s, non-zero): ``psi(t) = psi_j + psi_rate tau`` whether or not the
  entry ramps (a ramp then moves x, y, z only), until the next entry, whose ``psi_rad`` is
  in force from ``t_{j+1}`` (it jumps there unless the file states the continuing value).

Before ``t_0`` (never in a run; a caller's ``t < 0``) the first entry's values hold, with
``tau = 0``.  psi is not wrapped: a yaw-rate entry grows it without bound, which is the
tracker's convention (``companion.control``: the estimate's psi is unwrapped and the
integrator wraps the psi error into [-pi, pi)), and the run analysis wraps its psi errors
(``tools.metrics.tracking_errors``).  ENU metres and radians, seconds of sensor time.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final

import numpy as np
from numba import njit

#: Columns of a reference table: time (s), x, y, z (m, ENU), psi (rad), psi rate (rad/s),
#: ramp (1.0: linear to the next entry, 0.0: held).
REF_T, REF_X, REF_Y, REF_Z, REF_PSI, REF_PSI_RATE, REF_RAMP = range(7)
REF_COLUMNS: Final[tuple[str, ...]] = ("t_s", "x_m", "y_m", "z_m", "psi_rad",
                                       "psi_rate_rad_s", "ramp")
N_REF_COLUMNS: Final[int] = len(REF_COLUMNS)


def reference_table(rows: Sequence[Sequence[float]]) -> np.ndarray:
    """Pack reference entries into the table :func:`reference_at` evaluates.

    ``rows``: entries ``(t_s, x_m, y_m, z_m, psi_rad)`` (piecewise constant) or
    ``(t_s, x_m, y_m, z_m, psi_rad, psi_rate_rad_s, ramp)``, in any order (sorted by time
    here).  Returns a C-contiguous float64 array ``(n, 7)``, columns :data:`REF_COLUMNS`.

    Raises ValueError for no entries, a row of another length, non-finite numbers, two
    entries at one time, or a ramp on the last entry (nothing to ramp to).
    """
    if len(rows) == 0:
        raise ValueError("a reference needs at least one entry")
    out = np.zeros((len(rows), N_REF_COLUMNS))
    for k, r in enumerate(rows):
        if len(r) not in (5, N_REF_COLUMNS):
            raise ValueError(f"reference entry {k}: expected 5 or {N_REF_COLUMNS} numbers "
                             f"{REF_COLUMNS}, got {len(r)}")
        out[k, :len(r)] = [float(v) for v in r]
    if not np.all(np.isfinite(out)):
        raise ValueError("reference entries must be finite")
    out = out[np.argsort(out[:, REF_T], kind="stable")]
    if np.any(np.diff(out[:, REF_T]) <= 0.0):
        raise ValueError("reference entries must have distinct times")
    out[:, REF_RAMP] = out[:, REF_RAMP] != 0.0
    if out[-1, REF_RAMP]:
        raise ValueError("the last reference entry cannot ramp (no next entry)")
    return np.ascontiguousarray(out)


@njit(cache=True)
def reference_at(t_s: float, table: np.ndarray,
                 out: np.ndarray) -> None:  # pragma: no cover (compiled)
    """w(t_s) into ``out`` (4,) = (x, y, z, psi) (module docstring; ENU, m, rad).

    ``table`` (n, 7) from :func:`reference_table` (rows sorted by time).  The entry in
    force is the last with ``t_j <= t_s`` (the first before it), found by bisection:
    ``searchsorted(times, t_s, side="right") - 1``, clipped at 0.
    """
    n = table.shape[0]
    lo, hi = 0, n
    while lo < hi:                          # lo = number of entries with t_j <= t_s
        mid = (lo + hi) // 2
        if table[mid, REF_T] <= t_s:
            lo = mid + 1
        else:
            hi = mid
    j = lo - 1 if lo > 0 else 0
    tau = t_s - table[j, REF_T]
    if tau < 0.0:
        tau = 0.0
    if table[j, REF_RAMP] != 0.0 and j + 1 < n:
        s = tau / (table[j + 1, REF_T] - table[j, REF_T])
        for i in range(4):
            a = table[j, REF_X + i]
            out[i] = a + s * (table[j + 1, REF_X + i] - a)
    else:
        for i in range(4):
            out[i] = table[j, REF_X + i]
    rate = table[j, REF_PSI_RATE]
    if rate != 0.0:
        out[3] = table[j, REF_PSI] + rate * tau


@njit(cache=True)
def reference_series(t_s: np.ndarray, table: np.ndarray,
                     out: np.ndarray) -> None:  # pragma: no cover (compiled)
    """:func:`reference_at` at every ``t_s[k]`` into ``out[k]`` ((N,) s -> (N, 4))."""
    for k in range(t_s.shape[0]):
        reference_at(t_s[k], table, out[k])


def reference_values(table: np.ndarray, t_s: float | np.ndarray) -> np.ndarray:
    """w at ``t_s``: (4,) for a scalar time, (N, 4) for an array (allocates the result)."""
    if np.ndim(t_s) == 0:
        out = np.empty(4)
        reference_at(float(t_s), table, out)
        return out
    t = np.ascontiguousarray(t_s, dtype=float).reshape(-1)
    res = np.empty((t.shape[0], 4))
    reference_series(t, table, res)
    return res


def rows_from_dicts(entries: Sequence[dict[str, float]]) -> list[tuple[float, ...]]:
    """Table rows of reference entries as dicts (``run_meta.json`` ``scenario.reference``:
    keys :data:`REF_COLUMNS`; the two optional ones default to 0 and false)."""
    return [(float(e["t_s"]), float(e["x_m"]), float(e["y_m"]), float(e["z_m"]),
             float(e["psi_rad"]), float(e.get("psi_rate_rad_s", 0.0) or 0.0),
             1.0 if e.get("ramp", False) else 0.0) for e in entries]


__all__ = ["N_REF_COLUMNS", "REF_COLUMNS", "reference_at", "reference_series",
           "reference_table", "reference_values", "rows_from_dicts"]
