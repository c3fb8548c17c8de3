"""The GOS bank against the peer detectors at a matched false-alarm rate (issue 15).

``python -m tools.compare [--quick] [--json] [--workers N | --scheduler ADDRESS] [--out DIR]``
``python -m tools.compare --from DIR``  (recompute the table from a run folder, no runs)

For every detector of :data:`companion.detectors.DETECTORS` and every scenario (``paper``,
``realistic``; the fault-free bases ``paper-fault-free`` and ``realistic-fault-free``, each
with the gains ``python -m tools.sitl --scenario NAME`` designs for it):

1. **Tuning** to a matched false-alarm rate.  ``threshold_scale`` (the factor on every alarm
   threshold of a detector, ``tools.inprocess.CoreFactory``) is chosen so that the alarms
   of ``--fault-free-hours`` (10) of fault-free flight, as many runs of
   ``--fault-free-run-s`` (50 s, the base scenario's flight) with their own seeds, number at
   most ``target`` = ``--target-per-hour`` (1) x hours.  Rule: the *smallest* scale found
   whose alarm count is <= target (the most sensitive detector that keeps the budget),
   searched on a log scale: from 1, doubled or halved until the budget is bracketed, then
   bisected (geometric mean) until ``hi / lo <= 1 + --rel-tol`` (0.05).  The rate reported
   is the one *measured* at the chosen scale (count / hours), not the target.
   Every evaluation uses the same seeds (common random numbers), and runs are reused: a
   run with no alarm at scale s has none at any s' >= s (its thresholds are only higher and,
   without an alarm, nothing else in the loop changes), so it is not run again; an
   evaluation stops as soon as its count exceeds the target (the rest of its runs would
   not change the answer).
2. **Fault grid** at the tuned scale: every monitored unit of the gains (x, y, z, psi and
   baro, mag, gyro where monitored; plant targets :data:`UNIT_TARGETS`), kinds bias, drift,
   sinusoid (1 Hz), noise, stuck, spikes (probability 0.05 per sample), magnitudes
   ``--sigmas`` (0.5 ... 20) times the unit's 1-sigma noise
   (:func:`shared.scenario.measurement_noise_std` of the scenario's ``[noise]``; a drift's
   magnitude is its rate in sigma per second; stuck has none), ``--seeds`` seeds each, one
   fault from ``--fault-start-s`` (8) to ``--fault-end-s`` (20) in a ``--duration-s`` (22 s)
   run.  Every run is scored by :func:`tools.campaign.evaluate` (:mod:`tools.metrics`).

Report (pure function :func:`summarize`; per detector, both scenarios pooled, and per
scenario): ``detection_rate`` (detected faulty runs / faulty runs); ``median_delay_s`` and
``p95_delay_s`` of the detected runs; ``wrong_isolations`` (runs whose first isolation names a
unit, or group of units, not containing the faulty one) and ``confusion`` (true unit ->
isolated unit, ``"none"`` when nothing was isolated); ``false_alarms_per_hour`` measured at the
tuned scale over ``fault_free_hours``; ``min_detectable`` per scenario, unit and kind: the
smallest magnitude (in sigma) detected within 1 s and within 10 s of the onset in >= 90 % of
its runs (None if none); ``cpu_us_per_set``: the core's compute (``core_step`` +
``core_propagate``, the loop's cycle counters as in ``python -m tools.bench_kernels``) per
measurement set; ``threshold_scale`` per scenario.

Outputs in ``--out DIR`` (default ``runs/compare-<UTC stamp>``): ``rows.jsonl`` (every run's
row: fault-free runs at every scale tried and the grid), ``tuning.json`` (each search's
evaluations and choice), ``summary.json``, ``compare.txt`` and ``compare_delay.png`` (median
delay against magnitude per detector, one panel per kind); ``--figure PATH`` writes the figure
there too (``docs/figures/compare_delay.png``).  Execution: :class:`tools.campaign.Runner`
(local process pool, or Dask with ``--scheduler``), tqdm bars on stderr.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np

from tools import campaign
from tools.campaign import RunTask

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parent.parent
#: scenario -> its fault-free base (shared/scenarios)
SCENARIOS: dict[str, str] = {"paper": "paper-fault-free", "realistic": "realistic-fault-free"}
#: failure unit -> (plant fault target, design channel whose noise is the unit's sigma)
UNIT_TARGETS: dict[str, tuple[str, str]] = {
    "x": ("x", "x"), "y": ("y", "y"), "z": ("z", "z"), "psi": ("psi", "psi"),
    "baro": ("z_baro", "z_baro"), "mag": ("psi_mag", "psi_mag"), "gyro": ("gyro", "p")}
KINDS: tuple[str, ...] = ("bias", "drift", "sinusoid", "noise", "stuck", "spikes")
SIGMAS: tuple[float, ...] = (0.5, 1.0, 2.0, 5.0, 10.0, 20.0)
#: delays drawn no lower than one control tick (s; log axis)
DELAY_FLOOR_S = 0.004
#: the delay bounds of min_detectable (s)
WITHIN_S: tuple[float, ...] = (1.0, 10.0)
QUICK: dict[str, Any] = {"units": ("y", "z"), "kinds": ("bias", "drift"), "sigmas": (2.0, 20.0),
                         "seeds": 1, "fault_free_hours": 0.05, "rel_tol": 1.0}
#: the quick grid's extra run (target units): the 1 m z step each detector must isolate
QUICK_Z_STEP_M = 1.0


def detector_names() -> tuple[str, ...]:
    """The companion's detectors (``companion.detectors.DETECTORS``)."""
    from companion.detectors import DETECTORS

    return tuple(DETECTORS)


# =========================================================================== tuning (pure)
@dataclass
class Evaluation:
    """One alarm count of a threshold search: ``alarms`` > ``budget`` means infeasible
    (the count may then be partial: the evaluation stopped once over budget)."""

    scale: float
    alarms: int
    budget: float
    runs_made: int = 0

    @property
    def feasible(self) -> bool:
        return self.alarms <= self.budget


@dataclass
class Tuning:
    """A threshold search's result: the chosen ``scale`` and its complete alarm count."""

    scale: float
    alarms: int
    bracketed: bool
    evaluations: list[Evaluation] = field(default_factory=list)

    @property
    def feasible(self) -> bool:
        """The chosen scale keeps the budget (False: the search hit its upper limit)."""
        return bool(self.evaluations) and any(e.scale == self.scale and e.feasible
                                              for e in self.evaluations)

    def to_dict(self) -> dict[str, Any]:
        return {"scale": self.scale, "feasible": self.feasible, "alarms": self.alarms, "bracketed": self.bracketed,
                "evaluations": [asdict(e) for e in self.evaluations]}


def search_scale(count: Callable[[float], Evaluation], start: float = 1.0,
                 factor: float = 2.0, rel_tol: float = 0.05, lo_limit: float = 1.0 / 64,
                 hi_limit: float = 64.0) -> Tuning:
    """Smallest feasible threshold scale, for alarm counts non-increasing in the scale.

    ``count(s)`` evaluates scale s.  From ``start``: multiply by ``factor`` until feasible
    (or divide until infeasible) to bracket [lo infeasible, hi feasible], then bisect
    geometrically, ``s = sqrt(lo hi)``, until ``hi / lo <= 1 + rel_tol``; returns ``hi``.
    Not bracketed within [``lo_limit``, ``hi_limit``]: the feasible limit (``lo_limit`` when
    even it keeps the budget) or, if none is feasible, ``hi_limit`` with its count.
    """
    if not (start > 0 and factor > 1 and rel_tol > 0 and 0 < lo_limit <= start <= hi_limit):
        raise ValueError("need factor > 1, rel_tol > 0, 0 < lo_limit <= start <= hi_limit")
    evals: list[Evaluation] = []

    def ev(s: float) -> Evaluation:
        e = count(s)
        evals.append(e)
        return e

    e = ev(start)
    lo: Evaluation | None = None if e.feasible else e
    hi: Evaluation | None = e if e.feasible else None
    while hi is None:                              # raise until the budget holds
        s = min(lo.scale * factor, hi_limit)
        e = ev(s)
        if e.feasible:
            hi = e
        elif s >= hi_limit:
            return Tuning(scale=e.scale, alarms=e.alarms, bracketed=False, evaluations=evals)
        else:
            lo = e
    while lo is None:                              # lower until it breaks
        s = max(hi.scale / factor, lo_limit)
        e = ev(s)
        if not e.feasible:
            lo = e
        else:
            hi = e
            if s <= lo_limit:
                return Tuning(scale=e.scale, alarms=e.alarms, bracketed=False, evaluations=evals)
    while hi.scale / lo.scale > 1.0 + rel_tol:
        e = ev(math.sqrt(lo.scale * hi.scale))
        if e.feasible:
            hi = e
        else:
            lo = e
    return Tuning(scale=hi.scale, alarms=hi.alarms, bracketed=True, evaluations=evals)


class AlarmCounter:
    """Alarm counts of a fixed set of fault-free runs at any scale, reusing runs.

    ``run_batch(scale, indices)`` yields ``(index, alarms)`` for those runs at that scale (in
    any order; it is closed early when the count is over budget).  A run seen without an
    alarm at scale s counts 0 at every s' >= s without running (module docstring); the runs
    that alarmed most recently go first, so an over-budget evaluation stops soon.
    """

    def __init__(self, n_runs: int, budget: float,
                 run_batch: Callable[[float, list[int]], Iterator[tuple[int, int]]]) -> None:
        if n_runs < 1:
            raise ValueError("need at least one fault-free run")
        self.n_runs, self.budget, self.run_batch = n_runs, budget, run_batch
        self.zero_from = [math.inf] * n_runs      # smallest scale seen without an alarm
        self.last_alarms = [0] * n_runs

    def __call__(self, scale: float, stop_over_budget: bool = True) -> Evaluation:
        todo = sorted((i for i in range(self.n_runs) if self.zero_from[i] > scale),
                      key=lambda i: -self.last_alarms[i])
        total = made = 0
        gen = self.run_batch(scale, todo)
        try:
            for i, alarms in gen:
                made += 1
                total += alarms
                self.last_alarms[i] = alarms
                if alarms == 0:
                    self.zero_from[i] = min(self.zero_from[i], scale)
                if stop_over_budget and total > self.budget:
                    break
        finally:
            close = getattr(gen, "close", None)
            if close is not None:
                close()
        return Evaluation(scale=scale, alarms=total, budget=self.budget, runs_made=made)


def alarms_at(rows: Iterable[Mapping[str, Any]], scale: float) -> tuple[int, float, int]:
    """(alarms, fault-free hours, runs) of fault-free rows at ``scale``, with the reuse rule.

    A run (seed) counts its row at ``scale`` if there is one, else 0 if it has a row without
    an alarm at a scale <= ``scale``; a run with neither is left out (and so are its hours).
    """
    by_seed: dict[int, list[Mapping[str, Any]]] = {}
    for r in rows:
        if r["fault_free"]:
            by_seed.setdefault(int(r["seed"]), []).append(r)
    n = runs = 0
    secs = 0.0
    for rs in by_seed.values():
        at = [r for r in rs if r["threshold_scale"] == scale]
        zero = [r for r in rs if r["threshold_scale"] <= scale and r["false_alarms"] == 0]
        if at:
            n += int(at[0]["false_alarms"])
        elif not zero:
            continue
        runs += 1
        secs += float((at or zero)[0]["fault_free_s"])
    return n, secs / 3600.0, runs


# =========================================================================== tasks
def unit_sigmas(base: str, units: Sequence[str]) -> dict[str, float]:
    """1-sigma noise of each unit in the scenario (its channel's, target units)."""
    from shared.scenario import load_scenario, measurement_noise_std

    noise = measurement_noise_std(load_scenario(base))
    return {u: float(noise[UNIT_TARGETS[u][1]]) for u in units}


def grid_units(monitored: Sequence[str]) -> tuple[str, ...]:
    """The monitored units the grid faults (those with a plant target here)."""
    return tuple(u for u in monitored if u in UNIT_TARGETS)


def fault_free_tasks(base: str, gains: str, detector: str, hours: float,
                     run_s: float) -> list[RunTask]:
    """Enough ``run_s`` runs (seeds 1000...) for ``hours`` after the convergence window."""
    from tools.metrics import CONVERGENCE_S

    if run_s <= CONVERGENCE_S:
        raise ValueError(f"--fault-free-run-s must exceed the {CONVERGENCE_S} s convergence")
    n = max(1, math.ceil(hours * 3600.0 / (run_s - CONVERGENCE_S) - 1e-9))
    return [RunTask(seed=1000 + i, sensor=None, kind=None, magnitude=0.0, duration_s=run_s,
                    fault_start_s=run_s, fault_end_s=run_s, base=base, gains=gains,
                    detector=detector, timed=True) for i in range(n)]


def grid_tasks(base: str, gains: str, detector: str, scale: float, units: Sequence[str],
               kinds: Sequence[str], sigmas: Sequence[float], sigma_of: Mapping[str, float],
               seeds: Sequence[int], duration_s: float, start_s: float, end_s: float,
               extra: Sequence[tuple[str, str, float]] = ()) -> list[RunTask]:
    """The fault grid of one detector and scenario (magnitudes in target units), plus
    ``extra`` (unit, kind, magnitude in target units) runs."""
    points = [(u, k, 0.0 if k == "stuck" else s * sigma_of[u])
              for u in units for k in kinds for s in ((0.0,) if k == "stuck" else sigmas)]
    points += list(extra)
    return [RunTask(seed=seed, sensor=UNIT_TARGETS[u][0], kind=k, magnitude=m,
                    duration_s=duration_s, fault_start_s=start_s, fault_end_s=end_s,
                    base=base, gains=gains, detector=detector, threshold_scale=scale,
                    timed=True)
            for seed in seeds for (u, k, m) in points]


# =========================================================================== report (pure)
def _unit_of(target: str) -> str:
    return next(u for u, (t, _) in UNIT_TARGETS.items() if t == target)


def _min_detectable(rows: Sequence[Mapping[str, Any]], within_s: float,
                    rate: float) -> float | None:
    """Smallest magnitude (sigma) whose runs are detected within ``within_s`` at ``rate``."""
    by_m: dict[float, list[bool]] = {}
    for r in rows:
        ok = bool(r["detected"]) and r["delay_s"] is not None and r["delay_s"] <= within_s
        by_m.setdefault(float(r["magnitude_sigma"]), []).append(ok)
    return next((m for m, v in sorted(by_m.items()) if sum(v) / len(v) >= rate), None)


def fault_figures(rows: Sequence[Mapping[str, Any]], detect_rate: float = 0.9) -> dict[str, Any]:
    """Detection, delay and isolation figures of faulty rows (see the module docstring)."""
    detected = [r for r in rows if r["detected"]]
    delays = sorted(float(r["delay_s"]) for r in detected)
    confusion: dict[str, dict[str, int]] = {}
    wrong = 0
    for r in rows:
        iso = r["isolated_sensor"] or "none"
        row = confusion.setdefault(r["unit"], {})
        row[iso] = row.get(iso, 0) + 1
        wrong += campaign.wrong_isolation(r["unit"], r["isolated_sensor"])
    return {"runs": len(rows),
            "detection_rate": len(detected) / len(rows) if rows else None,
            "median_delay_s": campaign._q(delays, 50), "p95_delay_s": campaign._q(delays, 95),
            "wrong_isolations": wrong,
            "correct_isolations": sum(bool(r["correct"]) for r in rows),
            "confusion": {u: dict(sorted(v.items())) for u, v in sorted(confusion.items())}}


def summarize(rows: Sequence[Mapping[str, Any]], tunings: Mapping[str, Mapping[str, Any]],
              detectors: Sequence[str], detect_rate: float = 0.9) -> dict[str, Any]:
    """The comparison from every run's row and the searches' choices (pure).

    ``tunings[f"{scenario}/{detector}"]["scale"]`` is the chosen scale; fault-free rows count
    at it with :func:`alarms_at`; faulty rows carry ``scenario``, ``unit``,
    ``magnitude_sigma``.
    """
    out: dict[str, Any] = {}
    for det in detectors:
        mine = [r for r in rows if r["detector"] == det]
        scen_names = sorted({r["scenario"] for r in mine})
        per: dict[str, Any] = {}
        n_fa, hours, core_us, core_sets = 0, 0.0, 0.0, 0
        min_det: dict[str, Any] = {}
        for sc in scen_names:
            scale = float(tunings[f"{sc}/{det}"]["scale"])
            ff = [r for r in mine if r["scenario"] == sc and r["fault_free"]]
            faulty = [r for r in mine if r["scenario"] == sc and not r["fault_free"]
                      and not r.get("extra")]
            n, h, _ = alarms_at(ff, scale)
            timed = [r for r in ff if r["threshold_scale"] == scale] + faulty
            us, sets = sum(r.get("core_us", 0.0) for r in timed), \
                sum(r.get("core_sets", 0) for r in timed)
            n_fa, hours, core_us, core_sets = n_fa + n, hours + h, core_us + us, core_sets + sets
            md: dict[str, dict[str, dict[str, float | None]]] = {}
            for r in faulty:
                md.setdefault(r["unit"], {}).setdefault(r["kind"], {})
            for u, kinds in md.items():
                for k in kinds:
                    rs = [r for r in faulty if r["unit"] == u and r["kind"] == k]
                    kinds[k] = {f"within_{w:g}s": _min_detectable(rs, w, detect_rate)
                                for w in WITHIN_S}
            min_det[sc] = md
            per[sc] = {**fault_figures(faulty, detect_rate), "threshold_scale": scale,
                       "false_alarms": n, "fault_free_hours": h,
                       "false_alarms_per_hour": n / h if h > 0 else None,
                       "cpu_us_per_set": us / sets if sets else None,
                       "bracketed": bool(tunings[f"{sc}/{det}"].get("bracketed", True))}
        faulty_all = [r for r in mine if not r["fault_free"] and not r.get("extra")]
        out[det] = {**fault_figures(faulty_all, detect_rate), "false_alarms": n_fa,
                    "fault_free_hours": hours,
                    "false_alarms_per_hour": n_fa / hours if hours > 0 else None,
                    "min_detectable": min_det,
                    "cpu_us_per_set": core_us / core_sets if core_sets else None,
                    "threshold_scale": {sc: per[sc]["threshold_scale"] for sc in per},
                    "scenarios": per}
    return {"detectors": out, "detect_rate_threshold": detect_rate,
            "within_s": list(WITHIN_S), "runs": len(rows)}


def _f(v: Any, nd: int = 2) -> str:
    return campaign._fmt(v, nd)


def table(summary: Mapping[str, Any]) -> str:
    """The text table of :func:`summarize`: one line per detector, then the min-detectable
    magnitudes and the confusion matrices."""
    dets = summary["detectors"]
    head = (f"{'detector':<10}{'det.rate':>9}{'med s':>7}{'p95 s':>7}{'wrong iso':>10}"
            f"{'FA/h':>7}{'FF h':>7}{'us/set':>8}  scale")
    lines = [head, "-" * (len(head) + 24)]
    for d, s in dets.items():
        scales = " ".join(f"{k} {v:.3g}" for k, v in s["threshold_scale"].items())
        lines.append(f"{d:<10}{_f(s['detection_rate']):>9}{_f(s['median_delay_s']):>7}"
                     f"{_f(s['p95_delay_s']):>7}{s['wrong_isolations']:>10}"
                     f"{_f(s['false_alarms_per_hour']):>7}{_f(s['fault_free_hours'], 1):>7}"
                     f"{_f(s['cpu_us_per_set'], 1):>8}  {scales}")
    lines += ["", "smallest magnitude (sigma) detected in >= "
              f"{summary['detect_rate_threshold']:.0%} of runs within 1 s / 10 s"]
    scen = sorted({sc for s in dets.values() for sc in s["min_detectable"]})
    for sc in scen:
        lines.append(f"  {sc}: " + "  ".join(f"{d:>12}" for d in dets))
        keys = sorted({(u, k) for s in dets.values()
                       for u, ks in s["min_detectable"].get(sc, {}).items() for k in ks})
        for u, k in keys:
            cells = []
            for s in dets.values():
                m = s["min_detectable"].get(sc, {}).get(u, {}).get(k, {})
                cells.append(f"{_f(m.get('within_1s'), 1)}/{_f(m.get('within_10s'), 1)}")
            lines.append(f"  {u:>5} {k:<9}" + "  ".join(f"{c:>12}" for c in cells))
    lines += ["", "confusion (true unit: isolated unit x runs)"]
    for d, s in dets.items():
        cells = [f"{u}: " + ", ".join(f"{k} x{n}" for k, n in row.items())
                 for u, row in s["confusion"].items()]
        lines.append(f"  {d}: " + "; ".join(cells))
    return "\n".join(lines)


def plot(rows: Sequence[Mapping[str, Any]], detectors: Sequence[str], kinds: Sequence[str],
         paths: Sequence[Path]) -> None:
    """PNG: median detection delay against magnitude (sigma), one line per detector, one
    panel per kind (units and scenarios pooled; stuck, without a magnitude, as one point;
    delays below :data:`DELAY_FLOOR_S` drawn at it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ncol = min(3, len(kinds))
    nrow = math.ceil(len(kinds) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.4 * nrow), squeeze=False)
    faulty = [r for r in rows if not r["fault_free"] and not r.get("extra")]
    for ax, kind in zip(axes.flat, kinds):
        for det in detectors:
            rs = [r for r in faulty if r["detector"] == det and r["kind"] == kind]
            mags = sorted({float(r["magnitude_sigma"]) for r in rs})
            x, y = [], []
            for m in mags:
                d = [r["delay_s"] for r in rs if r["magnitude_sigma"] == m and r["detected"]]
                if d:
                    x.append(m if m > 0 else 1.0)
                    # a delay under one control tick (alarm on the onset's own set) at 4 ms
                    y.append(max(float(np.median(d)), DELAY_FLOOR_S))
            ax.plot(x, y, marker="o", label=det)
        ticks = sorted({float(r["magnitude_sigma"]) or 1.0 for r in faulty if r["kind"] == kind})
        ax.set_title(kind + (" (no magnitude, drawn at 1)" if kind == "stuck" else ""))
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
        ax.minorticks_off()
        ax.set_xlabel("magnitude (sigma of the unit's noise" +
                      (", per s)" if kind == "drift" else ")"))
        ax.set_ylabel("median delay of detected runs (s)")
        ax.grid(True, which="both", lw=0.3)
    for ax in list(axes.flat)[len(kinds):]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=8)
    fig.tight_layout()
    for p in paths:
        p.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(p, dpi=110)
    plt.close(fig)


# =========================================================================== execution
def annotate(row: dict[str, Any], scenario: str, sigma_of: Mapping[str, float],
             extra: bool = False) -> dict[str, Any]:
    """Add ``scenario``, ``unit``, ``magnitude_sigma`` (and ``extra``) to a run's row."""
    row["scenario"] = scenario
    if not row["fault_free"]:
        unit = _unit_of(row["sensor"])
        row["unit"] = unit
        row["magnitude_sigma"] = round(float(row["magnitude"]) / sigma_of[unit], 6)
        row["extra"] = extra
    return row


class _Log:
    """Appends rows to ``rows.jsonl`` as they arrive (a killed comparison keeps its runs)."""

    def __init__(self, path: Path) -> None:
        self.fh = path.open("a")
        self.rows: list[dict[str, Any]] = []

    def add(self, row: dict[str, Any]) -> dict[str, Any]:
        self.rows.append(row)
        self.fh.write(json.dumps(row, default=float) + "\n")
        self.fh.flush()
        return row


def tune(runner: campaign.Runner, rows: _Log, scenario: str, base: str, gains: str,
         detector: str, hours: float, run_s: float, target_per_hour: float,
         rel_tol: float) -> Tuning:
    """The threshold search of one detector and scenario (module docstring), on ``runner``."""
    tasks = fault_free_tasks(base, gains, detector, hours, run_s)
    ff_hours = sum(t.duration_s - 5.0 for t in tasks) / 3600.0
    budget = target_per_hour * ff_hours

    def run_batch(scale: float, idx: list[int]) -> Iterator[tuple[int, int]]:
        batch = [replace(tasks[i], threshold_scale=scale) for i in idx]
        where = {t.seed: i for t, i in zip(batch, idx)}
        for row in runner.imap(batch, f"tune {detector}/{scenario} x{scale:.3g}"):
            rows.add(annotate(row, scenario, {}))
            yield where[row["seed"]], int(row["false_alarms"])

    counter = AlarmCounter(len(tasks), budget, run_batch)
    t = search_scale(counter, rel_tol=rel_tol)
    if not t.feasible:
        # not even the highest scale keeps the budget: count all its runs for the rate
        log.warning("%s/%s: more than %g alarms even at threshold scale %g", detector,
                    scenario, budget, t.scale)
        t.alarms = counter(t.scale, stop_over_budget=False).alarms
    log.info("%s/%s: threshold scale %.4g, %d alarms in %.2f h (%d evaluations)", detector,
             scenario, t.scale, t.alarms, ff_hours, len(t.evaluations))
    return t


def code_state() -> dict[str, Any]:
    """The commit the comparison ran on and the files that differed from it (for the record)."""
    import subprocess

    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], cwd=REPO_ROOT, capture_output=True,
                                  text=True, timeout=10).stdout
        except (OSError, subprocess.SubprocessError):
            return ""
    # porcelain lines are "XY path": the first column may be a space, so no strip before
    dirty = [ln[3:] for ln in git("status", "--porcelain", "--untracked-files=no").splitlines()
             if len(ln) > 3]
    return {"commit": git("rev-parse", "HEAD").strip(), "modified": dirty}


def resolve_gains(scenarios: Sequence[str], given: Mapping[str, str], out: Path) -> dict[str, str]:
    """Gains file per scenario: ``--gains SCENARIO=PATH`` or the runner's design (cached)."""
    from shared.scenario import load_scenario
    from tools.sitl import ensure_gains

    paths = {}
    for sc in scenarios:
        if sc in given:
            if not Path(given[sc]).is_file():
                raise ValueError(f"gains file {given[sc]} not found")
            paths[sc] = str(Path(given[sc]).resolve())
        else:
            paths[sc] = str(ensure_gains(load_scenario(sc), out / "gains" / sc,
                                         cache_dir=REPO_ROOT / "runs" / ".gains-cache").resolve())
    return paths


# =========================================================================== CLI
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m tools.compare",
        description="The GOS bank against the peer detectors (PX4-style innovation gates, "
                    "CUSUM, Kalman filter bank) at a matched fault-free false-alarm rate, on "
                    "the same fault grid, in process (local pool or Dask).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--detectors", default=None,
                    help="comma list (default: every detector of companion.detectors)")
    ap.add_argument("--scenarios", default="paper,realistic", help=f"of {', '.join(SCENARIOS)}")
    ap.add_argument("--gains", action="append", default=[], metavar="SCENARIO=PATH",
                    help="gains file of a scenario (default: python -m tools.sitl's design "
                         "for it, cached in runs/.gains-cache)")
    ap.add_argument("--fault-free-hours", type=float, default=10.0,
                    help="fault-free flight per detector and scenario for the tuning (h)")
    ap.add_argument("--fault-free-run-s", type=float, default=50.0,
                    help="length of one fault-free run (s; the first 5 s do not count)")
    ap.add_argument("--target-per-hour", type=float, default=1.0,
                    help="matched false-alarm rate (alarms per hour of fault-free flight)")
    ap.add_argument("--rel-tol", type=float, default=0.05,
                    help="bisection stops when hi / lo <= 1 + this")
    ap.add_argument("--units", default=None, help="units to fault (default: every monitored one)")
    ap.add_argument("--kinds", default=",".join(KINDS), help="fault kinds")
    ap.add_argument("--sigmas", default=",".join(f"{s:g}" for s in SIGMAS),
                    help="magnitudes in sigma of the unit's noise (drift: sigma per s)")
    ap.add_argument("--seeds", type=int, default=3, help="seeds per grid point")
    ap.add_argument("--duration-s", type=float, default=22.0, help="fault run length (s)")
    ap.add_argument("--fault-start-s", type=float, default=8.0, help="fault onset (s)")
    ap.add_argument("--fault-end-s", type=float, default=20.0, help="fault end (s)")
    ap.add_argument("--detect-rate", type=float, default=0.9,
                    help="share of runs defining the smallest detectable magnitude")
    ap.add_argument("--quick", action="store_true",
                    help="tiny grid: units y,z; bias, drift; 2 and 20 sigma; a 1 m z step; "
                         "1 seed; 0.05 h fault-free; bisection to a factor 2")
    campaign.add_execution_arguments(ap)
    ap.add_argument("--out", type=Path, default=None,
                    help="run folder (default runs/compare-<UTC stamp>)")
    ap.add_argument("--from", dest="from_dir", type=Path, default=None, metavar="DIR",
                    help="recompute the table from a run folder's rows, without running")
    ap.add_argument("--figure", type=Path, default=None,
                    help="also write the delay figure here (docs/figures/compare_delay.png)")
    ap.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    ap.add_argument("--log-level", default="WARNING", help="logging level")
    return ap


def _report(out: Path, rows: Sequence[dict[str, Any]], tunings: Mapping[str, Any],
            detectors: Sequence[str], kinds: Sequence[str], a: argparse.Namespace,
            extra: Mapping[str, Any]) -> dict[str, Any]:
    summary = summarize(rows, tunings, detectors, a.detect_rate)
    summary.update(extra)
    text = table(summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    (out / "compare.txt").write_text(text + "\n")
    plot(rows, detectors, kinds, [out / "compare_delay.png"] + ([a.figure] if a.figure else []))
    if a.json:
        print(json.dumps(summary, default=float))
    else:
        print(text)
    return summary


def _recompute(a: argparse.Namespace) -> int:
    d = a.from_dir
    if not (d / "rows.jsonl").is_file() or not (d / "tuning.json").is_file():
        log.error("%s has no rows.jsonl and tuning.json (a python -m tools.compare --out)", d)
        return 2
    rows = [json.loads(line) for line in (d / "rows.jsonl").read_text().splitlines() if line]
    meta = json.loads((d / "tuning.json").read_text())
    _report(d, rows, meta["tunings"], meta["detectors"], meta["kinds"], a, meta["settings"])
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    logging.basicConfig(level=a.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if a.from_dir is not None:
        return _recompute(a)
    known = detector_names()
    detectors = campaign.comma_list(a.detectors) if a.detectors else known
    scenarios = campaign.comma_list(a.scenarios)
    kinds = QUICK["kinds"] if a.quick else campaign.comma_list(a.kinds)
    try:
        bad = ([d for d in detectors if d not in known] + [s for s in scenarios
               if s not in SCENARIOS] + [k for k in kinds if k not in KINDS])
        if bad:
            raise ValueError(f"unknown detector, scenario or kind {bad} (detectors {known}, "
                             f"scenarios {list(SCENARIOS)}, kinds {KINDS})")
        if not 0 < a.fault_start_s < a.fault_end_s <= a.duration_s:
            raise ValueError("need 0 < --fault-start-s < --fault-end-s <= --duration-s")
        if a.fault_free_hours <= 0 or a.target_per_hour <= 0:
            raise ValueError("--fault-free-hours and --target-per-hour must be positive")
        given = dict(g.split("=", 1) for g in a.gains)
        sigmas = QUICK["sigmas"] if a.quick else tuple(float(s) for s in campaign.comma_list(a.sigmas))
        hours = QUICK["fault_free_hours"] if a.quick else a.fault_free_hours
        rel_tol = QUICK["rel_tol"] if a.quick else a.rel_tol
        seeds = list(range(1, (QUICK["seeds"] if a.quick else a.seeds) + 1))
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    out = a.out or REPO_ROOT / "runs" / f"compare-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}"
    out.mkdir(parents=True, exist_ok=True)
    (out / "rows.jsonl").write_text("")
    t0 = time.monotonic()
    code = code_state()
    try:
        gains = resolve_gains(scenarios, given, out)
    except Exception as exc:  # a design that fails or a missing file: say which
        log.error("gains: %s", exc)
        return 2
    from design.gains import load as load_gains

    monitored = {sc: grid_units(load_gains(gains[sc]).monitored_sensors) for sc in scenarios}
    units = {sc: (QUICK["units"] if a.quick else campaign.comma_list(a.units) if a.units else monitored[sc])
             for sc in scenarios}
    for sc in scenarios:
        missing = [u for u in units[sc] if u not in monitored[sc]]
        if missing:
            log.error("units %s are not monitored by the %s gains (%s)", missing, sc,
                      ", ".join(monitored[sc]))
            return 2
    sigma_of = {sc: unit_sigmas(SCENARIOS[sc], units[sc]) for sc in scenarios}
    if a.scheduler is None and a.workers > 1:
        from tools.compile import compile_all

        for sc in scenarios:   # compile (or load) once here, not in every worker at once
            compile_all(gains[sc])
    rows = _Log(out / "rows.jsonl")
    tunings: dict[str, Any] = {}
    with campaign.Runner(gains[scenarios[0]], a.workers, a.scheduler) as runner:
        for sc in scenarios:
            for det in detectors:
                t = tune(runner, rows, sc, SCENARIOS[sc], gains[sc], det, hours,
                         a.fault_free_run_s, a.target_per_hour, rel_tol)
                tunings[f"{sc}/{det}"] = t.to_dict()
                (out / "tuning.json").write_text(json.dumps(
                    {"tunings": tunings, "detectors": list(detectors), "kinds": list(kinds),
                     "settings": {"code": code, "partial": True}}, indent=1, default=float))
        t_tuned = time.monotonic()
        grid: list[tuple[RunTask, str, bool]] = []
        for sc in scenarios:
            for det in detectors:
                common = (SCENARIOS[sc], gains[sc], det, tunings[f"{sc}/{det}"]["scale"])
                grid += [(t, sc, False) for t in grid_tasks(
                    *common, units[sc], kinds, sigmas, sigma_of[sc], seeds, a.duration_s,
                    a.fault_start_s, a.fault_end_s)]
                if a.quick:
                    grid += [(t, sc, True) for t in grid_tasks(
                        *common, (), (), (), sigma_of[sc], seeds, a.duration_s,
                        a.fault_start_s, a.fault_end_s, extra=[("z", "bias", QUICK_Z_STEP_M)])]
        # rows come back in completion order: match them to their task by its fields
        ctx = {_task_key(asdict(t)): (sc, ex) for t, sc, ex in grid}
        for row in runner.imap([t for t, _, _ in grid], "fault grid"):
            sc, ex = ctx[_task_key(row)]
            rows.add(annotate(row, sc, sigma_of[sc], ex))
        executor = runner.executor
    settings = {"code": code, "scenarios": scenarios, "gains": gains, "fault_free_hours_target": hours,
                "fault_free_run_s": a.fault_free_run_s, "target_per_hour": a.target_per_hour,
                "rel_tol": rel_tol, "units": units, "sigma": sigma_of, "sigmas": list(sigmas),
                "seeds": len(seeds), "fault_window_s": [a.fault_start_s, a.fault_end_s],
                "duration_s": a.duration_s, "quick": a.quick, "executor": executor,
                "tuning_wall_s": t_tuned - t0, "wall_s": time.monotonic() - t0}
    (out / "tuning.json").write_text(json.dumps(
        {"tunings": tunings, "detectors": list(detectors), "kinds": list(kinds),
         "settings": settings}, indent=1, default=float))
    _report(out, rows.rows, tunings, detectors, kinds, a, settings)
    rows.fh.close()
    log.info("comparison written to %s", out)
    return 0


_KEY_FIELDS = ("seed", "sensor", "kind", "magnitude", "base", "detector", "threshold_scale")


def _task_key(d: Mapping[str, Any]) -> tuple[Any, ...]:
    return tuple(d[k] for k in _KEY_FIELDS)


if __name__ == "__main__":
    sys.exit(main())
