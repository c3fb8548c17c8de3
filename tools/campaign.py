"""Monte Carlo campaign: seeds x fault kinds x sensors x magnitudes, in process, in parallel.

``python -m tools.campaign [--quick] [--workers N | --scheduler ADDRESS] [--out DIR] [--json]``

Each run is a short scenario derived from ``paper-fault-free`` (same airframe, noise,
disturbance, reference): the TOML of that file with one ``[[fault]]`` table appended
(``--fault-start-s`` to ``--fault-end-s``, a glitch ``--glitch-s`` long, on one monitored
sensor, one kind and magnitude),
validated by :func:`shared.scenario.parse_scenario` and shortened / re-seeded with
``Scenario.with_overrides(duration_s, seed)``.  Fault-free runs (the same file without a
fault, one per seed and ``--fault-free-runs``) give the false-alarm rate.  Every run goes
through the in-process engine :mod:`tools.inprocess` (plant, sensors, faults, float32 wire,
assembly and companion core in one compiled loop of the kernels both processes run).  Each
run is scored with
:mod:`tools.metrics` (detection, isolation, false alarms; convergence window and grace
period as defined there).

Kinds and what "magnitude" means (target units: m for x, y, z; rad for psi and mag; for
``baro``, the unit's group target, Pa on the pressure and degC on the temperature, about
0.083 m of altitude per Pa): ``bias`` magnitude; ``drift`` rate (unit/s); ``sinusoid`` amplitude at ``--sine-hz``;
``noise`` sigma; ``spikes`` magnitude with probability 0.05 per sample; ``scale`` factor
``1 + magnitude``; ``glitch`` a ``bias`` of the magnitude held for ``--glitch-s`` (1 s) from
``--fault-start-s``, whatever ``--fault-end-s`` says (a GNSS-like jump and back; its own
ladders :data:`DEFAULT_GLITCH_MAGNITUDES`); ``stuck`` and ``dropout`` have none (one run per
seed, magnitude 0).  Every kind but ``glitch`` lasts from ``--fault-start-s`` to
``--fault-end-s``: :attr:`RunTask.end_s` is the end every run is scored with.

Report (pure functions :func:`summarize`, :func:`table`):

* detection delay per sensor x kind (all magnitudes pooled): median, p90 and p95 (s) of the
  detected runs; detection rate;
* isolation rate per sensor x kind: runs whose first isolation names the faulty sensor;
  how many named a group with it (``a|b``: units the design cannot tell apart) and how many
  a wrong unit; the largest tilt (deg) and the runs with a loss of control;
* clearing per sensor x kind, over the detected runs: the clear delay ``cleared_s`` minus the
  fault's end (median, p95, s) and the runs whose alarm was still on :data:`CLEAR_LATE_S`
  (1 s) after the end (``clear_late_runs``; a run never cleared counts as late);
* false alarms per hour of fault-free flight, from the fault-free runs only (the time after
  the convergence window);
* smallest detectable magnitude per sensor x kind: the lowest magnitude with detection rate
  >= ``--detect-rate`` (0.9) over the seeds (None if none reaches it).

A run whose alarm is already active at the fault onset has no genuine detection of that
fault: it is counted as *masked* (not detected) and reported.

Execution: a local process pool (``concurrent.futures.ProcessPoolExecutor``, ``--workers``,
default the CPU count; the kernels are compiled or loaded once before the pool starts,
:mod:`tools.compile`), or a Dask distributed cluster with ``--scheduler tcp://host:port``
(the workers must be able to import this repository and read ``--gains``).  A tqdm bar shows
progress on stderr.  Outputs with ``--out DIR``: ``campaign.json`` (rows + summary),
``campaign.txt`` (the table), ``campaign.png`` (detection rate vs magnitude, delay per sensor
x kind).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parent.parent
BASE_SCENARIO = "paper-fault-free"
MAGNITUDE_KINDS: tuple[str, ...] = ("bias", "drift", "sinusoid", "noise", "spikes", "scale",
                                     "glitch")
FIXED_KINDS: tuple[str, ...] = ("stuck", "dropout")
#: a bias held ``glitch_s`` from the onset (a GNSS-like jump and back), not to fault_end_s
GLITCH_KIND = "glitch"
DEFAULT_GLITCH_S = 1.0
#: an alarm still on this long (s) after the fault's end counts as a late clearing
CLEAR_LATE_S = 1.0
DEFAULT_MAGNITUDES: dict[str, tuple[float, ...]] = {
    "x": (0.05, 0.1, 0.2, 0.5, 1.0), "y": (0.05, 0.1, 0.2, 0.5, 1.0),
    "z": (0.05, 0.1, 0.2, 0.5, 1.0), "psi": (0.02, 0.05, 0.1, 0.2, 0.5),
    "baro": (0.1, 0.2, 0.5, 1.0, 2.0), "mag": (0.02, 0.05, 0.1, 0.2, 0.5),
}
#: glitch ladders (m; rad for psi, mag; Pa for baro), in noise sigmas of ``realistic``
#: (``paper``): positions 3-33 (25-250) of 0.15 m (0.02), baro 1.7-17 (5-50) of its 3 Pa
#: (1 Pa; 0.4-4 m), headings 8-40 (20-100) of the magnetometer's 0.025 rad (0.01) and 20-100
#: (40-200) of the yaw's
DEFAULT_GLITCH_MAGNITUDES: dict[str, tuple[float, ...]] = {
    "x": (0.5, 1.0, 2.0, 5.0), "y": (0.5, 1.0, 2.0, 5.0), "z": (0.5, 1.0, 2.0, 5.0),
    "psi": (0.2, 0.5, 1.0), "mag": (0.2, 0.5, 1.0), "baro": (5.0, 10.0, 25.0, 50.0),
}
QUICK = {"seeds": 1, "kinds": ("bias", "sinusoid"), "sensors": ("y", "z"),
         "magnitudes": {"y": (0.2, 1.0), "z": (0.2, 1.0)}, "fault_free_runs": 1}


# =========================================================================== tasks
@dataclass(frozen=True)
class RunTask:
    """One run of the campaign (times s, magnitude in target units; see module docstring)."""

    seed: int
    sensor: str | None        # None: fault-free run
    kind: str | None
    magnitude: float
    duration_s: float
    fault_start_s: float
    fault_end_s: float
    sine_hz: float = 1.0
    #: base scenario (built-in name or TOML path) the fault table is appended to
    base: str = BASE_SCENARIO
    #: gains file of this run ('' = the campaign's ``--gains``)
    gains: str = ""
    #: alarm logic of the companion core (``companion.detectors.DETECTORS``)
    detector: str = "gos"
    #: factor on every alarm threshold of the detector (``tools.inprocess.CoreFactory``)
    threshold_scale: float = 1.0
    #: time the core with the loop's cycle counters (row keys ``core_us``, ``core_sets``)
    timed: bool = False
    #: length (s) of a ``glitch`` (its window is [fault_start_s, fault_start_s + glitch_s))
    glitch_s: float = DEFAULT_GLITCH_S

    @property
    def fault_free(self) -> bool:
        return self.sensor is None

    @property
    def end_s(self) -> float:
        """End (s) of the injected fault: ``fault_start_s + glitch_s`` for a glitch, else
        ``fault_end_s``."""
        if self.kind == GLITCH_KIND:
            return self.fault_start_s + self.glitch_s
        return self.fault_end_s


def fault_table(task: RunTask) -> str:
    """The ``[[fault]]`` TOML table of a task ('' for a fault-free run)."""
    if task.fault_free:
        return ""
    kind, m = task.kind, float(task.magnitude)
    params = {"bias": f"magnitude = {m!r}", GLITCH_KIND: f"magnitude = {m!r}",
              "drift": f"rate = {m!r}",
              "sinusoid": f"amplitude = {m!r}\nfrequency_hz = {float(task.sine_hz)!r}",
              "noise": f"sigma = {m!r}",
              "spikes": f"probability = 0.05\nmagnitude = {m!r}",
              "scale": f"factor = {1.0 + m!r}", "stuck": "", "dropout": ""}
    if kind not in params:
        raise ValueError(f"campaign kind {kind!r} not supported ({', '.join(params)})")
    plant_kind = "bias" if kind == GLITCH_KIND else kind
    return (f'\n[[fault]]\nsensor = "{task.sensor}"\nkind = "{plant_kind}"\n'
            f"start_s = {float(task.fault_start_s)!r}\nend_s = {float(task.end_s)!r}\n"
            f'label = "campaign {kind} {m:g}"\n{params[kind]}\n')


def make_scenario(task: RunTask, base: str | None = None) -> Any:
    """The validated scenario of a task: ``base`` (default ``task.base``) TOML + the fault
    table, with overrides."""
    from shared.scenario import parse_scenario, scenario_path

    path = scenario_path(task.base if base is None else base)
    sc = parse_scenario(path.read_text() + fault_table(task), source=str(path))
    return sc.with_overrides(duration_s=task.duration_s, seed=task.seed)


def build_grid(seeds: Sequence[int], kinds: Sequence[str], sensors: Sequence[str],
               magnitudes: dict[str, Sequence[float]], fault_free_runs: int,
               duration_s: float, fault_start_s: float, fault_end_s: float,
               sine_hz: float = 1.0, base: str = BASE_SCENARIO,
               glitch_s: float = DEFAULT_GLITCH_S,
               glitch_magnitudes: dict[str, Sequence[float]] | None = None) -> list[RunTask]:
    """Every task: fault-free runs first (``fault_free_runs`` seeds from 1000), then the
    fault grid; each on the ``base`` scenario.  ``glitch`` runs take their magnitudes from
    ``glitch_magnitudes`` (default ``magnitudes``) and last ``glitch_s``."""
    tasks = [RunTask(seed=1000 + i, sensor=None, kind=None, magnitude=0.0,
                     duration_s=duration_s, fault_start_s=fault_start_s,
                     fault_end_s=fault_end_s, base=base) for i in range(fault_free_runs)]
    for seed in seeds:
        for kind in kinds:
            for sensor in sensors:
                ladder = (glitch_magnitudes if kind == GLITCH_KIND and glitch_magnitudes
                          else magnitudes)
                mags = (0.0,) if kind in FIXED_KINDS else tuple(ladder[sensor])
                for m in mags:
                    tasks.append(RunTask(seed=seed, sensor=sensor, kind=kind, magnitude=m,
                                         duration_s=duration_s, fault_start_s=fault_start_s,
                                         fault_end_s=fault_end_s, sine_hz=sine_hz, base=base,
                                         glitch_s=glitch_s))
    return tasks


# =========================================================================== one run
_CACHE: dict[tuple[str, str, float], Any] = {}
_CACHE_MAX = 16          # factories kept per worker (a threshold search makes many scales)


def _factory(gains_path: str, detector: str = "gos",
             threshold_scale: float = 1.0) -> tuple[Any, Any]:
    """(gains, CoreFactory) per worker process and (gains, detector, scale), calibrated once."""
    key = (gains_path, detector, float(threshold_scale))
    if key not in _CACHE:
        from design.gains import load as load_gains
        from tools.inprocess import CoreFactory

        logging.getLogger("companion").setLevel(logging.ERROR)
        g = load_gains(gains_path)
        if len(_CACHE) >= _CACHE_MAX:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = (g, CoreFactory(g, detector=detector, threshold_scale=threshold_scale))
    return _CACHE[key]


_CYCLES_PER_US: list[float] = []


def _cycles_per_us() -> float:
    """The loop's cycle counter ticks per us, measured once per process (tools.bench_kernels)."""
    if not _CYCLES_PER_US:
        from tools import loop_kernel
        from tools.bench_kernels import _cycles_per_us as measure

        _CYCLES_PER_US.append(measure(loop_kernel.cycles))
    return _CYCLES_PER_US[0]


def evaluate(task: RunTask, t_s: np.ndarray, states: Sequence[str],
             sensors: Sequence[str | None], t_end_s: float) -> dict[str, Any]:
    """Score one run with :mod:`tools.metrics` (pure): detection, isolation, false alarms,
    clearing; the fault's window is [``fault_start_s``, :attr:`RunTask.end_s`] (at most
    ``t_end_s``), recorded as ``window_end_s``."""
    from tools import metrics

    changes = metrics.changes_from_samples(t_s, states, sensors)
    faults = [] if task.fault_free else [metrics.FaultWindow(
        sensor=task.sensor, kind=task.kind or "", onset_s=task.fault_start_s,
        end_s=min(task.end_s, t_end_s))]
    settings = metrics.MetricSettings()
    fa = metrics.false_alarms(changes, faults, t_end_s, settings)
    ff_s = sum(b - a for a, b in metrics.fault_free_intervals(faults, t_end_s, settings))
    row: dict[str, Any] = {**asdict(task), "fault_free": task.fault_free,
                           "false_alarms": len(fa), "fault_free_s": ff_s,
                           "changes": [[round(c.t_s, 3), c.state, c.sensor] for c in changes]}
    if faults:
        out = metrics.fault_outcome(changes, faults[0], t_end_s, settings)
        eps = 1e-6
        masked = metrics.first_alarm_in(changes, t_end_s, task.fault_start_s - eps,
                                        task.fault_start_s - eps) is not None
        row.update({"detected": out.detected_s is not None and not masked,
                    "masked": masked,
                    "delay_s": None if masked else out.detection_delay_s,
                    "isolated_sensor": out.isolated_sensor, "correct": bool(out.correct),
                    "window_end_s": faults[0].end_s, "cleared_s": out.cleared_s})
    return row


def run_one(task: RunTask, gains_path: str) -> dict[str, Any]:
    """Run and score one task (worker entry point; loads gains once per process)."""
    from tools.inprocess import InProcessLoop

    gains, factory = _factory(task.gains or gains_path, task.detector, task.threshold_scale)
    sc = make_scenario(task)
    core = factory(np.asarray(sc.initial_estimate, dtype=float), True)
    cycles = None
    if task.timed:
        from tools import loop_kernel

        cycles = np.zeros(loop_kernel.N_PARTS + 2)
        per_us = _cycles_per_us()
    t0 = time.perf_counter()
    res = InProcessLoop(sc, gains, core).run(cycles=cycles)
    row = evaluate(task, res.t_s, res.state, res.sensor, sc.duration_s)
    row.update({"wall_s": time.perf_counter() - t0, "sim_s": res.sim_s,
                "estimates_finite": res.finite, "motor_commands_clamped": res.clamped,
                "rejected": res.rejected, "max_tilt_deg": round(float(res.max_tilt_deg), 2),
                "loss_of_control_s": res.loss_of_control_s})
    if cycles is not None:
        from tools import loop_kernel

        # the core's compute: its step (bank, decision, FTC, tracker) and its propagation
        core = sum(cycles[loop_kernel.PARTS.index(p)] for p in ("core_step", "core_propagate"))
        row.update({"core_us": float(core / per_us), "core_sets": int(cycles[loop_kernel.N_PARTS + 1])})
    return row


# =========================================================================== execution
def _progress(total: int, desc: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="run", file=sys.stderr, dynamic_ncols=True)


class Runner:
    """Runs tasks on a local process pool or a Dask cluster, kept open between batches.

    ``workers`` local processes (1 = in this process) or ``scheduler`` (a Dask address or
    an existing ``Client``).  :meth:`imap` yields each task's row as it completes; a
    consumer that stops early (closes the generator) cancels the tasks not yet started, so
    a search can stop a batch whose answer is already known.
    """

    def __init__(self, gains_path: str, workers: int = 1, scheduler: str | Any = None) -> None:
        self.gains_path, self.workers, self.scheduler = gains_path, workers, scheduler
        self._pool: Any = None
        self._client: Any = None
        self._own_client = False

    def __enter__(self) -> "Runner":
        if self.scheduler is not None:
            from dask.distributed import Client

            self._own_client = not isinstance(self.scheduler, Client)
            self._client = Client(self.scheduler) if self._own_client else self.scheduler
        elif self.workers > 1:
            import multiprocessing as mp

            self._pool = ProcessPoolExecutor(max_workers=self.workers,
                                             mp_context=mp.get_context("spawn"))
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        if self._client is not None and self._own_client:
            self._client.close()

    @property
    def executor(self) -> str:
        """What runs the tasks, for the summary."""
        return f"dask {self.scheduler}" if self.scheduler is not None else \
            f"processes x{self.workers}"

    def imap(self, tasks: Sequence[RunTask], desc: str = "campaign") -> Iterable[dict[str, Any]]:
        """Rows of ``tasks`` in completion order, with a tqdm bar (``desc``)."""
        bar = _progress(len(tasks), desc)
        futs: list[Any] = []
        try:
            if self._client is not None:
                from dask.distributed import as_completed as dask_completed

                futs = self._client.map(run_one, list(tasks), gains_path=self.gains_path,
                                        pure=False)
                done: Iterable[Any] = dask_completed(futs)
            elif self._pool is not None:
                futs = [self._pool.submit(run_one, t, self.gains_path) for t in tasks]
                done = as_completed(futs)
            else:
                done = ()
                for t in tasks:
                    yield run_one(t, self.gains_path)
                    bar.update(1)
            for f in done:
                yield f.result()
                bar.update(1)
        finally:
            bar.close()
            for f in futs:
                f.cancel()


def run_local(tasks: Sequence[RunTask], gains_path: str,
              workers: int) -> list[dict[str, Any]]:
    """Run on a local process pool (``workers`` processes; 1 = in this process)."""
    with Runner(gains_path, workers) as r:
        return list(r.imap(tasks))


def run_dask(tasks: Sequence[RunTask], gains_path: str,
             scheduler: str | Any) -> list[dict[str, Any]]:
    """Run on a Dask distributed cluster (``scheduler`` address or an existing Client)."""
    with Runner(gains_path, scheduler=scheduler) as r:
        return list(r.imap(tasks, "campaign (dask)"))


# =========================================================================== report (pure)
def _q(values: Sequence[float], q: float) -> float | None:
    v = [x for x in values if x is not None and math.isfinite(x)]
    return float(np.percentile(v, q)) if v else None


def wrong_isolation(unit: str, isolated: str | None) -> bool:
    """An isolation (``None``: none) that names neither ``unit`` nor a group (``"a|b"``)
    containing it: the one rule of a wrong isolation (here and in tools.compare)."""
    return bool(isolated) and unit not in isolated.split("|")


def is_group_isolation(row: dict[str, Any]) -> bool:
    """The run's first isolation named a group (``"a|b"``) that contains its faulty unit."""
    iso = row.get("isolated_sensor")
    return bool(iso) and "|" in iso and not wrong_isolation(row["sensor"], iso)


def is_wrong_isolation(row: dict[str, Any]) -> bool:
    """The run's first isolation named neither its faulty unit nor a group with it."""
    return wrong_isolation(row["sensor"], row.get("isolated_sensor"))


def clear_delay_s(row: dict[str, Any]) -> float | None:
    """How long (s) the run's alarm outlived its fault: ``cleared_s - window_end_s`` (0 when
    nothing was on at the end; None when it never cleared)."""
    cleared = row.get("cleared_s")
    return None if cleared is None else float(cleared) - float(row["window_end_s"])


def is_late_clear(row: dict[str, Any], late_s: float = CLEAR_LATE_S) -> bool:
    """The run's alarm was still on ``late_s`` after its fault's end (or never cleared)."""
    delay = clear_delay_s(row)
    return delay is None or delay > late_s


def summarize(rows: Iterable[dict[str, Any]], detect_rate: float = 0.9) -> dict[str, Any]:
    """Campaign figures from the per-run rows (see the module docstring)."""
    rows = list(rows)
    ff = [r for r in rows if r["fault_free"]]
    faulty = [r for r in rows if not r["fault_free"]]
    ff_hours = sum(r["fault_free_s"] for r in ff) / 3600.0
    n_fa = sum(r["false_alarms"] for r in ff)
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in faulty:
        groups.setdefault((r["sensor"], r["kind"]), []).append(r)
    per: list[dict[str, Any]] = []
    for (sensor, kind), rs in sorted(groups.items()):
        detected = [r for r in rs if r["detected"]]
        delays = [r["delay_s"] for r in detected]
        clears = [d for d in map(clear_delay_s, detected) if d is not None]
        by_mag: dict[float, list[dict[str, Any]]] = {}
        for r in rs:
            by_mag.setdefault(float(r["magnitude"]), []).append(r)
        rate_by_mag = {m: sum(r["detected"] for r in v) / len(v)
                       for m, v in sorted(by_mag.items())}
        smallest = next((m for m, rate in rate_by_mag.items() if rate >= detect_rate), None)
        tilts = [r["max_tilt_deg"] for r in rs if r.get("max_tilt_deg") is not None]
        per.append({
            "sensor": sensor, "kind": kind, "runs": len(rs),
            "detection_rate": sum(r["detected"] for r in rs) / len(rs),
            "masked": sum(bool(r.get("masked")) for r in rs),
            "delay_median_s": _q(delays, 50), "delay_p90_s": _q(delays, 90),
            "delay_p95_s": _q(delays, 95),
            "isolation_rate": sum(r["correct"] for r in rs) / len(rs),
            "group_isolations": sum(is_group_isolation(r) for r in rs),
            "wrong_isolations": sum(is_wrong_isolation(r) for r in rs),
            "max_tilt_deg": max(tilts) if tilts else None,
            "clear_median_s": _q(clears, 50), "clear_p95_s": _q(clears, 95),
            "clear_late_runs": sum(is_late_clear(r) for r in detected),
            "loss_of_control_runs": sum(r.get("loss_of_control_s") is not None for r in rs),
            "detection_rate_by_magnitude": {f"{m:g}": v for m, v in rate_by_mag.items()},
            "smallest_detectable_magnitude": smallest,
        })
    return {
        "runs": len(rows), "fault_free_runs": len(ff), "faulty_runs": len(faulty),
        "false_alarms": n_fa, "fault_free_hours": ff_hours,
        "false_alarms_per_hour": (n_fa / ff_hours) if ff_hours > 0 else None,
        "detect_rate_threshold": detect_rate, "per_sensor_kind": per,
        "wrong_isolations": sum(p["wrong_isolations"] for p in per),
        "clear_late_runs": sum(p["clear_late_runs"] for p in per),
        "max_tilt_deg": max((r["max_tilt_deg"] for r in rows
                             if r.get("max_tilt_deg") is not None), default=None),
        "runs_with_non_finite_estimates": sum(not r.get("estimates_finite", True) for r in rows),
        "runs_with_clamped_commands": sum(r.get("motor_commands_clamped", 0) > 0 for r in rows),
        "sim_s": sum(r.get("sim_s", 0.0) for r in rows),
        "run_wall_s": sum(r.get("wall_s", 0.0) for r in rows),
    }


def _fmt(v: Any, nd: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def table(summary: dict[str, Any]) -> str:
    """Text table of :func:`summarize` (one line per sensor x kind, then false alarms)."""
    head = (f"{'sensor':<7}{'kind':<10}{'runs':>5}{'det.rate':>9}{'masked':>7}"
            f"{'delay med s':>12}{'delay p95 s':>12}{'iso.rate':>9}{'group':>6}{'wrong':>6}"
            f"{'max tilt':>9}{'min detect.':>12}{'clear med s':>12}{'clear p95 s':>12}"
            f"{'late':>5}")
    lines = [head, "-" * len(head)]
    for p in summary["per_sensor_kind"]:
        lines.append(f"{p['sensor']:<7}{p['kind']:<10}{p['runs']:>5}"
                     f"{p['detection_rate']:>9.2f}{p['masked']:>7}"
                     f"{_fmt(p['delay_median_s']):>12}{_fmt(p['delay_p95_s']):>12}"
                     f"{p['isolation_rate']:>9.2f}{p['group_isolations']:>6}"
                     f"{p['wrong_isolations']:>6}{_fmt(p['max_tilt_deg'], 1):>9}"
                     f"{_fmt(p['smallest_detectable_magnitude'], 3):>12}"
                     f"{_fmt(p['clear_median_s']):>12}{_fmt(p['clear_p95_s']):>12}"
                     f"{p['clear_late_runs']:>5}")
    fa = summary["false_alarms_per_hour"]
    lines.append("")
    lines.append(f"false alarms: {summary['false_alarms']} in {summary['fault_free_hours'] * 3600:.1f} s "
                 f"of fault-free flight ({summary['fault_free_runs']} fault-free runs) = "
                 f"{_fmt(fa, 1)} per hour")
    lines.append(f"wrong isolations: {summary['wrong_isolations']}; max tilt "
                 f"{_fmt(summary['max_tilt_deg'], 1)} deg; detected runs still alarmed "
                 f"{CLEAR_LATE_S:g} s after the fault's end: {summary['clear_late_runs']}")
    lines.append(f"runs {summary['runs']}, simulated {summary['sim_s']:.0f} s; runs with "
                 f"non-finite estimates {summary['runs_with_non_finite_estimates']}, with "
                 f"clamped motor commands {summary['runs_with_clamped_commands']}")
    return "\n".join(lines)


def plot(summary: dict[str, Any], rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """PNG: detection rate vs magnitude per sensor x kind, and delay per sensor x kind."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.5))
    for p in summary["per_sensor_kind"]:
        d = p["detection_rate_by_magnitude"]
        mags = [float(m) for m in d]
        a1.plot(mags, list(d.values()), marker="o", label=f"{p['sensor']} {p['kind']}")
    a1.axhline(summary["detect_rate_threshold"], color="k", ls="--", lw=0.8)
    a1.set_xscale("log")
    a1.set_xlabel("fault magnitude (m, or rad for psi)")
    a1.set_ylabel("detection rate")
    a1.set_ylim(-0.05, 1.05)
    a1.legend(fontsize=7, ncol=2)
    a1.set_title("detection rate vs magnitude")
    labels, data = [], []
    for p in summary["per_sensor_kind"]:
        ds = [r["delay_s"] for r in rows if not r["fault_free"] and r["sensor"] == p["sensor"]
              and r["kind"] == p["kind"] and r["detected"]]
        labels.append(f"{p['sensor']}\n{p['kind']}")
        data.append(ds if ds else [np.nan])
    a2.boxplot(data, showfliers=True)
    a2.set_xticks(range(1, len(labels) + 1), labels, fontsize=7)
    a2.set_ylabel("detection delay (s)")
    fa = summary["false_alarms_per_hour"]
    a2.set_title(f"detection delay (detected runs); false alarms {_fmt(fa, 1)}/h")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# =========================================================================== CLI
def comma_list(text: str) -> tuple[str, ...]:
    """``"a, b,,c"`` -> ``("a", "b", "c")`` (a command-line list)."""
    return tuple(v.strip() for v in text.split(",") if v.strip())


def add_execution_arguments(ap: argparse.ArgumentParser) -> None:
    """``--workers N`` | ``--scheduler ADDRESS``: where the runs of a grid command go
    (:class:`Runner`), for the campaign and ``tools.compare`` alike."""
    ex = ap.add_mutually_exclusive_group()
    ex.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                    help="local worker processes (1: in this process)")
    ex.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="Dask distributed scheduler, e.g. tcp://127.0.0.1:8786")


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split(",") if v.strip())


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m tools.campaign",
        description="Monte Carlo FDI campaign (seeds x kinds x sensors x magnitudes) in "
                    "process, on a local process pool or a Dask cluster.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--gains", type=Path, default=REPO_ROOT / "gains" / "paper.json",
                    help="gains file (python -m design)")
    ap.add_argument("--seeds", type=int, default=5,
                    help="seeds per grid point (0: fault-free runs only)")
    ap.add_argument("--base", default=BASE_SCENARIO,
                    help="scenario every run is built on (built-in name or TOML file; its "
                         "airframe must be the gains'), e.g. paper-fault-free-disturbance-x2 "
                         "with --seeds 0 --fault-free-runs 800 --duration-s 50 for 10 h of "
                         "fault-free flight")
    ap.add_argument("--kinds", default="bias,drift,sinusoid,noise",
                    help=f"comma list of {', '.join(MAGNITUDE_KINDS + FIXED_KINDS)}")
    ap.add_argument("--sensors", default="x,y,z,psi", help="monitored sensors to fault")
    ap.add_argument("--magnitudes", default=None,
                    help="comma list used for every sensor and kind (default: per-sensor "
                         "ladders 0.05..1 m, 0.02..0.5 rad, baro 0.1..2 Pa; glitch 0.5..5 m, "
                         "0.2..1 rad, baro 5..50 Pa)")
    ap.add_argument("--fault-free-runs", type=int, default=None,
                    help="fault-free runs for the false-alarm rate (default: 4 x seeds)")
    ap.add_argument("--duration-s", type=float, default=12.0, help="run length (s)")
    ap.add_argument("--fault-start-s", type=float, default=6.0, help="fault onset (s)")
    ap.add_argument("--fault-end-s", type=float, default=10.0,
                    help="fault end (s) of every kind but glitch")
    ap.add_argument("--glitch-s", type=float, default=DEFAULT_GLITCH_S,
                    help="length (s) of a glitch kind: a bias of the magnitude from "
                         "--fault-start-s to --fault-start-s + --glitch-s")
    ap.add_argument("--sine-hz", type=float, default=1.0, help="sinusoid frequency (Hz)")
    ap.add_argument("--detect-rate", type=float, default=0.9,
                    help="detection rate defining the smallest detectable magnitude")
    ap.add_argument("--quick", action="store_true",
                    help="tiny grid (1 seed, bias+sinusoid, y+z, 2 magnitudes, 1 fault-free)")
    add_execution_arguments(ap)
    ap.add_argument("--out", type=Path, default=None,
                    help="write campaign.json, campaign.txt, campaign.png here")
    ap.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    ap.add_argument("--log-level", default="WARNING", help="logging level")
    return ap


def tasks_from_args(a: argparse.Namespace) -> list[RunTask]:
    """The task list the options describe."""
    if a.quick:
        return build_grid(list(range(1, QUICK["seeds"] + 1)), QUICK["kinds"], QUICK["sensors"],
                          QUICK["magnitudes"], QUICK["fault_free_runs"], a.duration_s,
                          a.fault_start_s, a.fault_end_s, a.sine_hz)
    sensors = comma_list(a.sensors)
    kinds = comma_list(a.kinds)
    bad = [k for k in kinds if k not in MAGNITUDE_KINDS + FIXED_KINDS]
    if bad:
        raise ValueError(f"unknown kinds {bad}")
    if a.magnitudes:
        mags = glitch_mags = {s: _floats(a.magnitudes) for s in sensors}
    else:
        mags = {s: DEFAULT_MAGNITUDES.get(s, DEFAULT_MAGNITUDES["x"]) for s in sensors}
        glitch_mags = {s: DEFAULT_GLITCH_MAGNITUDES.get(s, DEFAULT_GLITCH_MAGNITUDES["x"])
                       for s in sensors}
    ff = a.fault_free_runs if a.fault_free_runs is not None else 4 * a.seeds
    if any(k != GLITCH_KIND for k in kinds) and \
            not 0 < a.fault_start_s < a.fault_end_s <= a.duration_s:
        raise ValueError("need 0 < --fault-start-s < --fault-end-s <= --duration-s")
    if GLITCH_KIND in kinds and not (a.fault_start_s > 0 and a.glitch_s > 0 and
                                     a.fault_start_s + a.glitch_s <= a.duration_s):
        raise ValueError("a glitch needs 0 < --fault-start-s, 0 < --glitch-s and "
                         "--fault-start-s + --glitch-s <= --duration-s")
    if a.seeds < 0 or ff < 0 or a.seeds + ff == 0:
        raise ValueError("nothing to run: --seeds and --fault-free-runs must be >= 0, not "
                         "both 0")
    return build_grid(list(range(1, a.seeds + 1)), kinds, sensors, mags, ff, a.duration_s,
                      a.fault_start_s, a.fault_end_s, a.sine_hz, a.base, a.glitch_s,
                      glitch_mags)


def main(argv: Sequence[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    logging.basicConfig(level=a.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not a.gains.exists():
        log.error("%s not found (python -m design --airframe paper --out %s)", a.gains, a.gains)
        return 2
    try:
        tasks = tasks_from_args(a)
        make_scenario(tasks[-1])  # validate the fault table once, before any worker starts
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    t0 = time.monotonic()
    gp = str(a.gains.resolve())
    if a.scheduler is None and a.workers > 1:
        # Compile (or load) the engine once here: the workers then load it from numba's
        # cache instead of each compiling it at the same time.
        from tools.compile import compile_all

        compile_all(gp)
    with Runner(gp, a.workers, a.scheduler) as runner:
        rows = list(runner.imap(tasks))
    wall = time.monotonic() - t0
    rows.sort(key=lambda r: (not r["fault_free"], r["sensor"] or "", r["kind"] or "",
                             r["magnitude"], r["seed"]))
    summary = summarize(rows, a.detect_rate)
    summary["wall_s"] = wall
    summary["executor"] = runner.executor
    text = table(summary)
    if a.out is not None:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "campaign.json").write_text(json.dumps({"summary": summary, "rows": rows},
                                                        indent=1, default=float))
        (a.out / "campaign.txt").write_text(text + "\n")
        plot(summary, rows, a.out / "campaign.png")
        log.info("campaign written to %s", a.out)
    if a.json:
        print(json.dumps(summary, default=float))
    else:
        print(text)
        print(f"wall {wall:.1f} s ({summary['executor']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
