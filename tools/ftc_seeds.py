"""``python -m tools.ftc_seeds``: what FTC achieves on each faulty axis, over many seeds.

One scenario, seeds 1..N, each run on the in-process engine (:mod:`tools.inprocess`, the
compiled kernels of both processes, lockstep semantics), FTC on (or off).  Per fault of the
scenario, the RMSE of reference - true position on the axis the fault corrupts, from the
isolation + :data:`tools.metrics.FTC_SETTLE_S` to the fault's end -- the figure
``python -m tools.sitl --compare-ftc`` prints as "from isolation + 1.5 s" for one seed,
with the same definitions (:func:`tools.metrics.fault_outcome`,
:func:`tools.metrics.faulty_axis_rmse`).  A run whose fault is not isolated on the right
unit has no such window and is counted apart.

Why many seeds: the per-seed figure moves by a factor of two between seeds (disturbance and
noise), and a small change elsewhere reshuffles it, so a mean over six seeds cannot tell a
10 % regression from noise (its standard error is about 10 %: paper y, per-seed standard
deviation 0.007 m on a 0.029 m mean); over 100 seeds it is about 2.5 %.

What the figure measures: in ``paper`` the y fault starts with the reference step of 20 s
(y 1.0 -> 1.5 m), so its window [isolation + 1.5 s, 25 s] holds the tail of the tracker's
step response, which a fault-free flight has too.  Each seed is therefore also flown
without faults (same seed: the same noise and disturbance draws, so the two runs are equal
to the bit until the onset), and per fault two more figures are given over the same
window: ``fault_free`` (reference - true position of the fault-free run) and
``deviation`` (faulty run's true position - fault-free run's: what the fault did to the
flight, the benefit FTC is there for).  Measured (100 seeds, docs/fault-decision.md): the
fault-free tail alone is 0.040 m on y, larger than the faulty run's 0.029 m.

Example::

    python -m tools.ftc_seeds --gains gains/paper.json --scenario paper --seeds 100
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

log = logging.getLogger(__name__)


def fault_windows(scenario: Any) -> list[Any]:
    """The scenario's faults as :class:`tools.metrics.FaultWindow` (open ends at the end),
    those of the run only (:func:`tools.metrics.faults_in_run`)."""
    from tools import metrics

    end = scenario.duration_s
    return metrics.faults_in_run(
        [metrics.FaultWindow(f.sensor, f.kind, f.start_s, end if f.end_s is None else f.end_s,
                             f.label) for f in scenario.faults], end)


def settled_rmse(result: Any, faults: Sequence[Any], t_end_s: float, ftc: bool,
                 fault_free: Any = None) -> list[dict[str, float] | None]:
    """Per fault, over [isolation + settle, fault end]: ``rmse`` (reference - true position
    on the faulty axis, m or rad) and, given the same seed's ``fault_free`` result,
    ``fault_free`` (its reference - true position) and ``deviation`` (true position of
    this run - of the fault-free one); None when the fault was not isolated on its unit
    (or that window is empty)."""
    from tools import metrics

    if fault_free is not None and not np.array_equal(fault_free.t_s, result.t_s):
        raise ValueError("the fault-free run has other sample times")
    changes = metrics.changes_from_samples(result.t_s, result.state, result.sensor)
    out: list[dict[str, float] | None] = []
    for f in faults:
        o = metrics.fault_outcome(changes, f, t_end_s)
        r = metrics.faulty_axis_rmse(result.t_s, result.reference, result.position, f,
                                     "on" if ftc else "off",
                                     o.isolated_s if o.correct else None)
        v, w, axis = r["rmse_settled"], r["settled_window_s"], r["axis"]
        if not isinstance(v, (int, float)):
            out.append(None)
            continue
        row = {"rmse": float(v)}
        if fault_free is not None:
            row["fault_free"] = float(metrics.tracking_rmse(
                result.t_s, fault_free.reference, fault_free.position, tuple(w))[axis])
            # the fault-free flight as the "reference": how far the fault moved the vehicle
            row["deviation"] = float(metrics.tracking_rmse(
                result.t_s, fault_free.position, result.position, tuple(w))[axis])
        out.append(row)
    return out


def summarise(values: Sequence[float | None]) -> dict[str, Any]:
    """Mean, standard error of the mean (std / sqrt(n)), min, max of the non-None values."""
    v = np.array([x for x in values if x is not None], dtype=float)
    n = int(v.size)
    return {"runs": len(values), "isolated": n,
            "mean": float(v.mean()) if n else None,
            "sem": float(v.std() / math.sqrt(n)) if n > 1 else None,
            "min": float(v.min()) if n else None, "max": float(v.max()) if n else None}


def run(gains_path: Path, scenario_name: str, seeds: Sequence[int], ftc: bool = True,
        progress: bool = True) -> dict[str, Any]:
    """The figures of the module docstring; ``per_seed`` keeps every run's values."""
    from tqdm import tqdm

    from design.gains import load as load_gains
    from shared.scenario import load_scenario
    from tools.inprocess import CoreFactory, InProcessLoop
    from tools.metrics import FTC_SETTLE_S, tracked_axis

    base = load_scenario(scenario_name)
    gains = load_gains(gains_path)
    factory = CoreFactory(gains)
    faults = fault_windows(base)
    per_seed = []
    for seed in tqdm(seeds, desc=f"{base.name} FTC {'on' if ftc else 'off'}", unit="run",
                     disable=not progress):
        sc = base.with_overrides(seed=seed)
        x0 = np.asarray(sc.initial_estimate, float)
        res = InProcessLoop(sc, gains, factory(x0, ftc)).run()
        clean = InProcessLoop(dataclasses.replace(sc, faults=()), gains,
                              factory(x0, ftc)).run()
        per_seed.append(settled_rmse(res, faults, sc.duration_s, ftc, clean))
    out_faults = []
    for i, f in enumerate(faults):
        rows = [seed_row[i] for seed_row in per_seed]
        s = summarise([None if r is None else r["rmse"] for r in rows])
        for key in ("fault_free", "deviation"):
            part = summarise([None if r is None else r[key] for r in rows])
            s[key] = {k: part[k] for k in ("mean", "sem", "min", "max")}
        out_faults.append({"sensor": f.sensor, "kind": f.kind, "onset_s": f.onset_s,
                           "end_s": f.end_s, "axis": tracked_axis(f.sensor), **s})
    return {"scenario": base.name, "gains": str(gains_path), "ftc": "on" if ftc else "off",
            "seeds": list(seeds), "settle_s": FTC_SETTLE_S, "faults": out_faults,
            "per_seed": per_seed}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m tools.ftc_seeds",
        description="Faulty-axis RMSE from isolation + 1.5 s to the fault's end, per fault "
                    "of a scenario, over seeds 1..N on the in-process engine (the "
                    "--compare-ftc figure of tools.sitl, as a distribution), with the same "
                    "seed's fault-free run over that window and the faulty run's deviation "
                    "from it.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--gains", type=Path, default=Path("gains/paper.json"),
                   help="gains file of python -m design")
    p.add_argument("--scenario", default="paper", help="built-in name or TOML file")
    p.add_argument("--seeds", type=int, default=100, help="seeds 1..N")
    p.add_argument("--ftc", choices=("on", "off"), default="on", help="fault-tolerant control")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--log-level", default="WARNING", help="logging level")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    logging.basicConfig(level=a.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if a.seeds < 1:
        print("--seeds must be at least 1", file=sys.stderr)
        return 2
    if not a.gains.is_file():
        print(f"{a.gains}: gains file not found (python -m design --out {a.gains})",
              file=sys.stderr)
        return 2
    out = run(a.gains, a.scenario, range(1, a.seeds + 1), a.ftc == "on",
              progress=not a.json)
    if a.json:
        print(json.dumps(out))
        return 0
    print(f"{out['scenario']}, FTC {out['ftc']}, seeds 1-{a.seeds}: faulty-axis RMSE from "
          f"isolation + {out['settle_s']} s to the fault's end")
    for f in out["faults"]:
        unit = "rad" if f["axis"] == "psi" else "m"
        if f["mean"] is None:
            print(f"  {f['sensor']} {f['kind']}: never isolated on its unit")
            continue
        print(f"  {f['sensor']} {f['kind']} [{f['onset_s']:g}, {f['end_s']:g}] s, axis "
              f"{f['axis']}, isolated in {f['isolated']} of {f['runs']} runs:")
        for label, d in (("reference - position", f), ("fault-free run", f["fault_free"]),
                         ("deviation from it", f["deviation"])):
            sem = f"{d['sem']:.4f}" if d["sem"] is not None else "-"
            print(f"    {label:22s} mean {d['mean']:.4f} {unit} (standard error {sem}), "
                  f"min {d['min']:.4f}, max {d['max']:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
