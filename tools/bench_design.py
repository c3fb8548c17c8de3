"""Benchmark of the design: time of every LMI with clarabel and SCS side by side.

``python -m tools.bench_design [--airframe paper] [--repeat 3] [--json]``

Each repetition starts from an empty block cache, so every distinct block LMI is really
solved; the figure per observer is the sum over its blocks that were not already solved for
an earlier observer of the same run (the pipeline solves identical blocks once).  Times are
wall seconds of ``problem.solve`` (compilation included), median over the repetitions;
``certified`` says whether the certificate accepted the solver's result.
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys
import time
import warnings

from tqdm import tqdm

SOLVERS = ("CLARABEL", "SCS")


def run_once(airframe: str, solver: str) -> dict[str, float | bool]:
    """One full design with ``solver``; per-LMI seconds, total, and the certificate verdict."""
    import design.synthesis as synthesis
    from design.errors import InfeasibleLMIError
    from design.pipeline import DesignOptions, run_design

    synthesis._BLOCK_CACHE.clear()
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            rep = run_design(DesignOptions(airframe=airframe, solver=solver))
    except InfeasibleLMIError as exc:
        return {"error": str(exc), "total_wall": time.perf_counter() - t0, "certified": False}
    out: dict[str, float | bool] = {k: v for k, v in rep.solve_seconds.items()}
    out["certified"] = rep.certified
    return out


def measure(airframe: str, repeat: int) -> dict[str, dict[str, float | bool]]:
    """Median figures per solver."""
    results: dict[str, dict[str, float | bool]] = {}
    runs = [(s, r) for s in SOLVERS for r in range(repeat)]
    per: dict[str, list[dict]] = {s: [] for s in SOLVERS}
    # one warm-up so that imports and cvxpy's first compilation are not counted
    run_once(airframe, "CLARABEL")
    for solver, _ in tqdm(runs, desc="design runs", unit="run", file=sys.stderr):
        per[solver].append(run_once(airframe, solver))
    for solver, rows in per.items():
        keys = [k for k in rows[0] if isinstance(rows[0][k], float)]
        med = {k: statistics.median(float(r[k]) for r in rows if k in r) for k in keys}
        med["certified"] = all(bool(r.get("certified")) for r in rows)
        if any("error" in r for r in rows):
            med["error"] = next(r["error"] for r in rows if "error" in r)
        results[solver] = med
    return results


def print_table(res: dict[str, dict], file=sys.stdout) -> None:
    names = [k for k in res["CLARABEL"] if k not in ("certified", "error")]
    print(f"{'LMI / stage':<16}" + "".join(f"{s + ' s':>14}" for s in SOLVERS), file=file)
    print("-" * (16 + 14 * len(SOLVERS)), file=file)
    for n in names:
        print(f"{n:<16}" + "".join(
            f"{res[s].get(n, float('nan')):>14.3f}" for s in SOLVERS), file=file)
    print(f"{'certified':<16}" + "".join(f"{str(res[s]['certified']):>14}" for s in SOLVERS),
          file=file)
    for s in SOLVERS:
        if "error" in res[s]:
            print(f"{s}: {res[s]['error']}", file=file)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench_design",
                                 description="Design time per LMI, clarabel vs SCS (median).")
    ap.add_argument("--airframe", default="paper", help="airframe (default: %(default)s)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per solver (default: 3)")
    ap.add_argument("--json", action="store_true", help="one JSON object")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    res = measure(args.airframe, args.repeat)
    if args.json:
        print(json.dumps(res))
    else:
        print_table(res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
