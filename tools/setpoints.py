"""Motor setpoint statistics from the plant's truth log (issue 16).

What the tracker asks of the motors, from ``truth.csv`` (the plant's record, not the
companion's): the normalised commands ``cmd_1..cmd_4`` the plant applied over each tick
(thrust / thrust_max, MOTOR_NAMES order).  On an airframe with limits the companion
desaturates before sending (and the plant refuses values outside [0, 1]), so there the
commands are in range by construction and the figure that says how hard the motors are
driven is the fraction of ticks at a limit; on the paper airframe (saturation ignored) the
out-of-range fraction is the honest one: every such tick is a setpoint no real motor gives.

Figures (:func:`setpoint_stats`):

* ``out_of_range_fraction``: ticks at or after ``t_from_s`` with any motor outside [0, 1];
  ``out_of_range_fraction_per_motor`` the same per motor;
* ``at_limit_fraction``: ticks with any motor within 1e-6 of the airframe's normalised limits
  (``thrust_min / thrust_max`` or 1) -- the clamped ticks of a limited airframe;
* ``min``, ``max`` per motor over the same ticks;
* ``hover``: per steady window (``windows``, default :data:`STEADY_WINDOWS`: between the
  reference steps of the built-in scenarios and outside their fault windows, transients
  excluded), the mean and the standard deviation of each motor, and ``std_max`` the largest
  of those standard deviations (the "std at hover" of the issue);
* ``tracking_rmse_steady`` (:func:`steady_rmse`): reference - true position per axis in each
  window, the reference being the scenario's (held, ramped or yaw-rate entries) from
  run_meta.json.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

#: Steady windows of the built-in scenarios ``paper`` and ``realistic`` (s): 7 s after the
#: step at 5 s to the y fault at 20 s; from 3 s after the y fault's end to the step at 35 s;
#: 5 s after that step to the z fault at 45 s.
#: Windows are half-open, [a, b): b is a reference step time, and the one tick at the step
#: (a 0.5 m error) would otherwise add 0.5 / sqrt(ticks), about 1.1 cm, to an 8 s window's RMSE.
STEADY_WINDOWS: tuple[tuple[float, float], ...] = ((12.0, 20.0), (30.0, 35.0), (40.0, 45.0))
#: Ticks before this are the initial convergence, not counted (the runner's convergence window).
DEFAULT_T_FROM_S = 5.0
CMD_COLS = ("cmd_1", "cmd_2", "cmd_3", "cmd_4")
POS_COLS = ("true_x_m", "true_y_m", "true_z_m", "true_psi_rad")
AXES = ("x", "y", "z", "psi")


def _commands(truth: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(truth["t_us"], float) * 1e-6
    c = np.column_stack([np.asarray(truth[k], float) for k in CMD_COLS])
    ok = np.all(np.isfinite(c), axis=1)      # a never-answered last tick is NaN
    return t[ok], c[ok]


def setpoint_stats(truth: dict[str, np.ndarray], *, t_from_s: float = DEFAULT_T_FROM_S,
                   windows: Sequence[tuple[float, float]] = STEADY_WINDOWS,
                   limits: tuple[float, float] = (0.0, 1.0)) -> dict[str, Any]:
    """Setpoint figures of a truth table (columns ``t_us``, ``cmd_1..4``; see the module
    docstring).  ``limits`` are the airframe's normalised motor limits (for ``at_limit``)."""
    t, c = _commands(truth)
    sel = t >= t_from_s
    cs = c[sel]
    n = int(cs.shape[0])
    out_m = (cs < 0.0) | (cs > 1.0)
    lo, hi = limits
    at_lim = (np.abs(cs - lo) <= 1e-6) | (np.abs(cs - hi) <= 1e-6)
    res: dict[str, Any] = {
        "t_from_s": float(t_from_s),
        "ticks": n,
        "out_of_range_ticks": int(np.any(out_m, axis=1).sum()),
        "out_of_range_fraction": float(np.any(out_m, axis=1).mean()) if n else float("nan"),
        "out_of_range_fraction_per_motor": [float(v) for v in out_m.mean(axis=0)] if n
        else [float("nan")] * 4,
        "at_limit_fraction": float(np.any(at_lim, axis=1).mean()) if n else float("nan"),
        "min": [float(v) for v in cs.min(axis=0)] if n else [float("nan")] * 4,
        "max": [float(v) for v in cs.max(axis=0)] if n else [float("nan")] * 4,
    }
    hover = []
    for a, b in windows:
        w = (t >= a) & (t < b)
        if not np.any(w):
            continue
        hover.append({"window_s": [float(a), float(b)], "ticks": int(w.sum()),
                      "mean": [float(v) for v in c[w].mean(axis=0)],
                      "std": [float(v) for v in c[w].std(axis=0)]})
    res["hover"] = hover
    res["std_max"] = max((max(h["std"]) for h in hover), default=float("nan"))
    return res


def reference_at(reference: Sequence[dict[str, float]], t_s: np.ndarray) -> np.ndarray:
    """(N, 4) reference (x, y, z, psi) of a scenario's ``reference`` list (run_meta.json
    entries ``t_s, x_m, y_m, z_m, psi_rad`` and the optional ``psi_rate_rad_s``, ``ramp``),
    by the compiled :func:`shared.reference.reference_at` the companion evaluates."""
    from shared.reference import reference_table, reference_values, rows_from_dicts
    return reference_values(reference_table(rows_from_dicts(reference)), np.asarray(t_s))


def steady_rmse(truth: dict[str, np.ndarray], reference: Sequence[dict[str, float]], *,
                windows: Sequence[tuple[float, float]] = STEADY_WINDOWS) -> list[dict[str, Any]]:
    """RMSE of reference - true (x, y, z m; psi rad, wrapped) in each window."""
    t = np.asarray(truth["t_us"], float) * 1e-6
    pos = np.column_stack([np.asarray(truth[k], float) for k in POS_COLS])
    err = reference_at(reference, t) - pos
    err[:, 3] = (err[:, 3] + math.pi) % (2 * math.pi) - math.pi
    out = []
    for a, b in windows:
        w = (t >= a) & (t < b)
        if not np.any(w):
            continue
        rm = np.sqrt(np.mean(err[w] ** 2, axis=0))
        out.append({"window_s": [float(a), float(b)],
                    **{ax: float(v) for ax, v in zip(AXES, rm)}})
    return out


def run_setpoints(truth: dict[str, np.ndarray], meta: dict[str, Any], *,
                  windows: Sequence[tuple[float, float]] = STEADY_WINDOWS) -> dict[str, Any]:
    """:func:`setpoint_stats` and :func:`steady_rmse` of a run (truth.csv + run_meta.json)."""
    af = meta.get("airframe", {}) or {}
    fmax = float(af.get("thrust_max_per_motor_N", 1.0) or 1.0)
    lo = float(af.get("thrust_min_per_motor_N", 0.0)) / fmax
    res = setpoint_stats(truth, windows=windows, limits=(lo, 1.0))
    res["airframe_limits"] = not bool(af.get("ignore_saturation", False))
    # paper mode: the airframe ignores saturation, so out-of-range setpoints are flown as sent
    res["unflyable_setpoints"] = (not res["airframe_limits"]) and res["out_of_range_ticks"] > 0
    ref = (meta.get("scenario") or {}).get("reference")
    res["tracking_rmse_steady"] = steady_rmse(truth, ref, windows=windows) if ref else []
    return res


def format_setpoints(s: dict[str, Any]) -> list[str]:
    """Summary lines (the runner prints them next to the tracking RMSE)."""
    if not s:
        return []
    std = ", ".join(f"[{h['window_s'][0]:.0f}, {h['window_s'][1]:.0f}] "
                    + "/".join(f"{v:.3f}" for v in h["std"]) for h in s["hover"])
    lines = [f"motor setpoints after {s['t_from_s']:.1f} s ({s['ticks']} ticks): outside [0, 1] "
             f"{100 * s['out_of_range_fraction']:.1f} % of ticks, at a limit "
             f"{100 * s['at_limit_fraction']:.1f} %, range "
             f"{min(s['min']):.3f}..{max(s['max']):.3f}",
             f"  std at hover (motors 1/2/3/4) {std}: max {s['std_max']:.3f}"]
    if s.get("unflyable_setpoints"):
        lines.append(f"  PAPER MODE: the airframe ignores saturation; {s['out_of_range_ticks']} "
                     f"ticks had a setpoint outside [0, 1] that no real motor gives (the "
                     f"paper airframe's thrust: docs/design.md, noise-to-input bound)")
    if s.get("tracking_rmse_steady"):
        lines.append("  tracking RMSE in the steady windows: " + "; ".join(
            f"[{r['window_s'][0]:.0f}, {r['window_s'][1]:.0f}] x {100 * r['x']:.1f} cm, "
            f"y {100 * r['y']:.1f} cm, z {100 * r['z']:.1f} cm, psi {r['psi']:.4f} rad"
            for r in s["tracking_rmse_steady"]))
    return lines
