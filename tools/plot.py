"""The paper's figures, redrawn from a run folder: ``python -m tools.plot RUN_FOLDER``.

PNG files written into the folder (matplotlib, Agg backend):

* ``fig3_scheduling.png`` -- scheduling functions mu_i(psi_hat(t)) of the LPV model (paper
  Fig. 3), from the companion's estimated yaw and the gains' vertices / sigma
  (:func:`design.lpv.scheduling_weights`).
* ``fig4_tracking.png`` -- reference vs true position, x, y, z, psi (Fig. 4), and the four
  motor setpoints.
* ``fig5_residuals_fault_free.png`` -- normalised residual norms of every observer without
  faults (Fig. 5): from a fault-free run in ``<folder>/fault-free`` (or a sibling folder
  ``fault-free``) if there is one, else the part of this run before the first fault.
* ``fig6_faulty_residuals.png`` -- decision statistic / threshold of each GOS observer (one
  panel each, alarm line at 1) and the induced faults (measured - ideal channel, from
  truth.csv) (Fig. 6).
* ``fig7_ftc.png`` -- the faulty axis around each fault with FTC off and on (Fig. 7); for a
  ``--compare-ftc`` folder (sub-folders ``ftc-off``, ``ftc-on``) both, else the one run.

Fault windows are shaded on every time axis; the grey band is the convergence window.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path
from typing import Any, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from tools import metrics, runlog  # noqa: E402

log = logging.getLogger("tools.plot")

FAULT_COLOURS = ("tab:red", "tab:orange", "tab:purple", "tab:brown", "tab:pink")
AXIS_UNITS = {"x": "m", "y": "m", "z": "m", "psi": "rad"}
DPI = 110


def _shade(ax: Any, faults: Sequence[metrics.FaultWindow], label: bool = True,
           convergence_s: float | None = metrics.CONVERGENCE_S, colour_index: int = 0) -> None:
    """Shade the fault windows (and the convergence window) on a time axis."""
    if convergence_s:
        ax.axvspan(0.0, convergence_s, color="0.85", alpha=0.5, lw=0,
                   label="convergence window" if label else None)
    for i, f in enumerate(faults):
        ax.axvspan(f.onset_s, f.end_s,
                   color=FAULT_COLOURS[(i + colour_index) % len(FAULT_COLOURS)], alpha=0.15,
                   lw=0, label=(f.label or f"fault {f.sensor} {f.kind}") if label else None)


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    log.info("wrote %s", path)
    return path


def _title(run: runlog.Run) -> str:
    return (f"scenario {run.meta.get('scenario', {}).get('name', '?')}, "
            f"FTC {run.ftc()}")


# --------------------------------------------------------------------------- figures
def fig_scheduling(run: runlog.Run, out: Path) -> Path | None:
    """Fig. 3: mu_i(psi_hat(t)) for every LPV vertex."""
    from design import gains as gains_io
    from design.lpv import scheduling_weights

    gpath = run.folder / "gains.json"
    if not gpath.is_file():
        log.warning("no gains.json in %s: Fig. 3 skipped", run.folder)
        return None
    g = gains_io.load(gpath)
    t = run.companion.t_s
    psi = run.companion.num["xhat_psi"]
    mu = np.array([scheduling_weights(p, g.vertices_rad, g.sigma_rad) for p in psi])
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(9, 6), sharex=True,
                                 gridspec_kw={"height_ratios": [2, 1]})
    for i, v in enumerate(g.vertices_rad):
        a0.plot(t, mu[:, i], label=f"mu_{i + 1} (psi_{i + 1} = {math.degrees(v):.0f} deg)")
    _shade(a0, run.faults, label=False)
    a0.set_ylabel("mu_i (-)")
    a0.set_ylim(-0.05, 1.05)
    a0.set_title(f"Fig. 3 - scheduling functions mu_i(psi_hat), sigma = "
                 f"{math.degrees(g.sigma_rad):.1f} deg ({_title(run)})")
    a0.legend(loc="upper right", fontsize=8)
    a0.grid(alpha=0.3)
    a1.plot(t, np.degrees(psi), label="psi_hat (companion)")
    a1.plot(run.truth_t_s, np.degrees(run.truth["true_psi_rad"]), "--", label="psi true")
    _shade(a1, run.faults, label=False)
    a1.set_ylabel("yaw psi (deg)")
    a1.set_xlabel("time (s)")
    a1.legend(loc="upper right", fontsize=8)
    a1.grid(alpha=0.3)
    return _save(fig, out / "fig3_scheduling.png")


def fig_tracking(run: runlog.Run, out: Path) -> Path:
    """Fig. 4: reference vs true position per axis, and the four motor setpoints the plant
    applied (truth.csv ``cmd_1..4``, normalised thrust; [0, 1] marked, issue 16)."""
    t, ref, pos, _ = run.joined()
    fig, axs = plt.subplots(5, 1, figsize=(9, 11), sharex=True)
    ax_m = axs[-1]
    tt = run.truth_t_s
    for k in range(4):
        c = run.truth.get(f"cmd_{k + 1}")
        if c is not None:
            ax_m.plot(tt, c, lw=0.6, label=f"motor {k + 1}")
    ax_m.axhline(0.0, color="k", lw=0.8, ls=":")
    ax_m.axhline(1.0, color="k", lw=0.8, ls=":")
    _shade(ax_m, run.faults, label=False)
    ax_m.set_ylabel("setpoint (-)")
    ax_m.grid(alpha=0.3)
    ax_m.legend(loc="upper right", fontsize=7, ncol=4)
    cm = np.concatenate([run.truth[f"cmd_{k + 1}"] for k in range(4)
                         if f"cmd_{k + 1}" in run.truth])
    if cm.size:
        _robust_ylim(ax_m, np.concatenate([cm[np.isfinite(cm)], [0.0, 1.0]]))
    for i, (ax, name) in enumerate(zip(axs[:4], metrics.AXES)):
        ax.plot(t, ref[:, i], "k--", lw=1.2, label="reference")
        ax.plot(t, pos[:, i], "tab:blue", lw=1.0, label="true")
        _shade(ax, run.faults, label=i == 0)
        ax.set_ylabel(f"{name} ({AXIS_UNITS[name]})")
        ax.grid(alpha=0.3)
        _robust_ylim(ax, np.concatenate([ref[:, i], pos[:, i]]))
    axs[0].legend(loc="upper right", fontsize=8, ncol=2)
    axs[0].set_title(f"Fig. 4 - reference vs true position, motor setpoints ({_title(run)})")
    axs[-1].set_xlabel("time (s)")
    return _save(fig, out / "fig4_tracking.png")


def _robust_ylim(ax: Any, v: np.ndarray, margin: float = 0.15) -> None:
    v = v[np.isfinite(v)]
    if v.size == 0:
        return
    lo, hi = np.percentile(v, [0.5, 99.5])
    span = max(hi - lo, 1e-3)
    ax.set_ylim(lo - margin * span, hi + margin * span)


def _fault_free_source(run: runlog.Run) -> tuple[runlog.Run, float, str]:
    for cand in (run.folder / "fault-free", run.folder.parent / "fault-free"):
        if (cand / "run_meta.json").is_file() and (cand / "companion.csv").is_file():
            ff = runlog.load_run(cand)
            if not ff.faults:
                return ff, float(ff.truth_t_s[-1]), f"fault-free run {cand.name}"
    faults = run.faults
    t_end = min((f.onset_s for f in faults), default=float(run.truth_t_s[-1]))
    return run, t_end, ("this run before the first fault" if faults else "this run (no faults)")


def fig_residuals_fault_free(run: runlog.Run, out: Path) -> Path:
    """Fig. 5: normalised residual norms of every observer without faults."""
    src, t_end, what = _fault_free_source(run)
    cl = src.companion
    m = cl.t_s <= t_end
    fig, ax = plt.subplots(figsize=(9, 4.5))
    post = cl.t_s[m] >= metrics.CONVERGENCE_S
    vals = []
    for obs in cl.observers():
        r = cl.num[f"res_{obs}"][m]
        ax.plot(cl.t_s[m], r, lw=0.8, label=obs)
        vals.append(r[post])
    _shade(ax, [], label=True)
    if vals:
        allv = np.concatenate(vals)
        allv = allv[np.isfinite(allv)]
        if allv.size:
            ax.set_ylim(0, 1.3 * float(np.percentile(allv, 99.5)))
    ax.set_xlim(0, t_end)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("normalised residual norm (-)")
    ax.set_title(f"Fig. 5 - fault-free residuals ({what}; start-up transient clipped)")
    ax.legend(loc="upper right", fontsize=8, ncol=3)
    ax.grid(alpha=0.3)
    return _save(fig, out / "fig5_residuals_fault_free.png")


def _induced_fault(run: runlog.Run, f: metrics.FaultWindow) -> tuple[np.ndarray, str] | None:
    """measured - ideal of the faulty channel (truth.csv), with its unit; None if unknown."""
    cols = list(run.truth)
    meas = [c for c in cols if c.startswith(f"meas_{f.sensor}_")]
    ideal = [c for c in cols if c.startswith(f"ideal_{f.sensor}_")]
    if meas and ideal:
        unit = meas[0][len(f"meas_{f.sensor}_"):].replace("_", "/")
        return run.truth[meas[0]] - run.truth[ideal[0]], unit
    if f.sensor == "z_baro" and "meas_pressure_alt_m" in run.truth and "ideal_pressure_Pa" in run.truth:
        from design.conventions import altitude_from_pressure
        ideal_alt = np.array([altitude_from_pressure(p) for p in run.truth["ideal_pressure_Pa"]])
        return run.truth["meas_pressure_alt_m"] - ideal_alt, "m"
    return None


def fig_faulty_residuals(run: runlog.Run, out: Path) -> Path:
    """Fig. 6: statistic / threshold per GOS observer (line at 1) and the induced faults."""
    cl = run.companion
    gos = [o for o in cl.observers() if np.any(np.isfinite(cl.num.get(f"thr_{o}", [np.nan])))]
    faults = run.faults
    n = len(gos) + max(1, len(faults))
    fig, axs = plt.subplots(n, 1, figsize=(9, 1.9 * n + 1), sharex=True)
    axs = np.atleast_1d(axs)
    t = cl.t_s
    for i, (ax, o) in enumerate(zip(axs, gos)):
        ratio = cl.num[f"stat_{o}"] / cl.num[f"thr_{o}"]
        ax.plot(t, ratio, lw=0.8, color="tab:blue", label=f"{o}: statistic / threshold")
        ax.axhline(1.0, color="k", ls="--", lw=1.0, label="threshold (= 1)")
        _shade(ax, faults, label=False)
        post = ratio[(t >= metrics.CONVERGENCE_S) & np.isfinite(ratio)]
        top = max(2.0, 1.2 * float(np.percentile(post, 99.5))) if post.size else 2.0
        ax.set_ylim(0, min(top, 50.0))
        ax.set_ylabel(f"{o} (-)")
        ax.legend(loc="upper left", fontsize=7)
        ax.grid(alpha=0.3)
    fax = axs[len(gos):]
    if not faults:
        fax[0].text(0.5, 0.5, "no faults injected", ha="center", va="center",
                    transform=fax[0].transAxes)
    for i, (ax, f) in enumerate(zip(fax, faults)):
        got = _induced_fault(run, f)
        colour = FAULT_COLOURS[i % len(FAULT_COLOURS)]
        if got is None:
            col = f"fault_{i + 1}_active"
            ax.step(run.truth_t_s, run.truth.get(col, np.zeros_like(run.truth_t_s)), where="post",
                    color=colour)
            ax.set_ylabel(f"{f.sensor} active (0/1)")
        else:
            v, unit = got
            ax.plot(run.truth_t_s, v, color=colour, lw=0.8)
            ax.set_ylabel(f"{f.sensor} fault ({unit})")
        _shade(ax, [f], label=False, convergence_s=None, colour_index=i)
        ax.set_title(f"induced fault: {f.label or f.sensor + ' ' + f.kind} "
                     "(measured - ideal, incl. noise)", fontsize=9)
        ax.grid(alpha=0.3)
    axs[0].set_title(f"Fig. 6 - normalised GOS residuals and induced faults ({_title(run)})")
    axs[-1].set_xlabel("time (s)")
    return _save(fig, out / "fig6_faulty_residuals.png")


def fig_ftc(runs: dict[str, runlog.Run], out: Path) -> Path | None:
    """Fig. 7: the faulty axis around each fault, one line per FTC setting."""
    any_run = next(iter(runs.values()))
    faults = [f for f in any_run.faults if metrics.tracked_axis(f.sensor)]
    if not faults:
        log.info("no fault on a tracked axis: Fig. 7 skipped")
        return None
    fig, axs = plt.subplots(len(faults), 1, figsize=(9, 3.2 * len(faults)))
    axs = np.atleast_1d(axs)
    styles = {"off": ("tab:red", "FTC off"), "on": ("tab:green", "FTC on")}
    all_faults = any_run.faults
    for ax, f in zip(axs, faults):
        axis = metrics.tracked_axis(f.sensor)
        i = metrics.AXES.index(axis)
        a, b = f.onset_s - 3.0, f.end_s + 5.0
        ref_drawn = False
        texts = []
        for ftc, run in runs.items():
            t, ref, pos, _ = run.joined()
            m = (t >= a) & (t <= b)
            if not ref_drawn:
                ax.plot(t[m], ref[m, i], "k--", lw=1.2, label="reference")
                ref_drawn = True
            colour, label = styles.get(ftc, ("tab:blue", f"FTC {ftc}"))
            ax.plot(t[m], pos[m, i], color=colour, lw=1.0, label=f"true {axis}, {label}")
            r = metrics.faulty_axis_rmse(t, ref, pos, f, ftc)["rmse"]
            texts.append(f"{label}: RMSE {r:.3f} {AXIS_UNITS[axis]}" if r is not None else label)
        _shade(ax, [f], label=False, convergence_s=None, colour_index=all_faults.index(f))
        ax.set_xlim(a, min(b, float(any_run.truth_t_s[-1])))
        ax.set_ylabel(f"{axis} ({AXIS_UNITS[axis]})")
        ax.set_xlabel("time (s)")
        ax.set_title(f"{f.label or f.sensor + ' ' + f.kind} (shaded); " + "; ".join(texts),
                     fontsize=9)
        ax.legend(loc="upper left", fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle("Fig. 7 - tracking of the faulty axis under sensor faults")
    return _save(fig, out / "fig7_ftc.png")


# --------------------------------------------------------------------------- folders
def is_compare_folder(folder: Path) -> bool:
    """A ``--compare-ftc`` folder: sub-folders ``ftc-off`` and ``ftc-on`` with runs in them."""
    return all((folder / f"ftc-{s}" / "run_meta.json").is_file() for s in ("off", "on"))


def plot_run(folder: Path, with_fig7: bool = True) -> list[Path]:
    """Figures 3-6 (and 7 for this run alone) of one run folder."""
    run = runlog.load_run(folder)
    paths = [p for p in (fig_scheduling(run, folder), fig_tracking(run, folder),
                         fig_residuals_fault_free(run, folder),
                         fig_faulty_residuals(run, folder)) if p]
    if with_fig7:
        p = fig_ftc({run.ftc(): run}, folder)
        if p:
            paths.append(p)
    return paths


def plot_run_folder(folder: str | Path) -> list[Path]:
    """Every figure of a run folder or of a ``--compare-ftc`` folder; returns the PNG paths."""
    folder = Path(folder)
    if is_compare_folder(folder):
        runs = {s: runlog.load_run(folder / f"ftc-{s}") for s in ("off", "on")}
        paths: list[Path] = []
        for s in ("off", "on"):
            paths += plot_run(folder / f"ftc-{s}", with_fig7=True)
        p = fig_ftc(runs, folder)
        return paths + ([p] if p else [])
    return plot_run(folder)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m tools.plot",
        description="Redraw the paper's figures (Fig. 3-7) from a run folder of tools.sitl "
                    "(or a --compare-ftc folder with ftc-off/ and ftc-on/).")
    p.add_argument("run_folder", type=Path, help="run folder (holds run_meta.json, "
                                                 "truth.csv, companion.csv)")
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    args = p.parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level.upper()),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        paths = plot_run_folder(args.run_folder)
    except runlog.RunFolderError as exc:
        log.error("%s", exc)
        return 2
    for path in paths:
        print(path)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
