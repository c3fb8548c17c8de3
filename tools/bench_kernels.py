"""Per-kernel time of the in-process engine's loop (:mod:`tools.inprocess`), in us per call.

``python -m tools.bench_kernels --scenario paper`` runs the scenario through the compiled
loop :func:`tools.loop_kernel.run` with ``timed=True``: a cycle counter
(``llvm.readcyclecounter``, the TSC on x86) is read around each kernel call, so the times are
those of the kernels *inside* the real loop (its cache state, its data), not of a kernel
called alone; the arithmetic is that of an untimed run (the same results).  Printed per kernel: us per call (best run of ``--repeat``), calls, and the
loop's total per tick.  The counter is converted to us by timing it against
``time.perf_counter`` (the TSC runs at a constant rate, not the core clock); reading it
costs a few ns, so the kernel times include about 10 ns each.

Pin it (``taskset -c 0``) and repeat: the machine's other load shows in every number.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np


def _cycles_per_us(rdcc: Callable[[], int]) -> float:
    """TSC ticks per microsecond (timed against perf_counter over 0.2 s)."""
    rdcc()
    best = []
    for _ in range(3):
        t0, c0 = time.perf_counter(), rdcc()
        while time.perf_counter() - t0 < 0.2:
            pass
        best.append((rdcc() - c0) / ((time.perf_counter() - t0) * 1e6))
    return float(np.median(best))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench_kernels",
                                 description="Per-kernel us per call inside the compiled loop.",
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--gains", type=Path, default=Path("gains/paper.json"),
                    help="gains file of python -m design")
    ap.add_argument("--scenario", default="paper", help="built-in name or TOML file")
    ap.add_argument("--repeat", type=int, default=5, help="timed runs (the best counts)")
    args = ap.parse_args(argv)

    from design.gains import load as load_gains
    from shared.scenario import load_scenario
    from tools import loop_kernel
    from tools.inprocess import CoreFactory, InProcessLoop

    sc = load_scenario(args.scenario)
    gains = load_gains(args.gains)
    factory = CoreFactory(gains)
    x0 = np.asarray(sc.initial_estimate, dtype=float)
    per_us = _cycles_per_us(loop_kernel.cycles)
    n_parts = loop_kernel.N_PARTS
    tm = np.zeros(n_parts + 2)
    results = []
    for r in range(max(args.repeat, 1) + 1):     # the first run may compile: not counted
        tm[:] = 0.0
        res = InProcessLoop(sc, gains, factory(x0, True)).run(cycles=tm)
        if r > 0:
            results.append(tm.copy())
    best = min(results, key=lambda t: t[n_parts])
    n = res.ticks
    n_core = best[n_parts + 1]
    print(f"{sc.name}: {n} ticks ({int(n_core)} with a core step), best of {len(results)} "
          f"by loop time; TSC {per_us:.0f} per us")
    calls = (n, n, n_core, n_core, n)
    for i, name in enumerate(loop_kernel.PARTS):
        print(f"  {name:<15} {best[i] / per_us / calls[i]:7.2f} us/call "
              f"{best[i] / per_us / n:7.2f} us/tick")
    other = best[n_parts] - best[:n_parts].sum()
    print(f"  {'loop rest':<15} {'':>15} {other / per_us / n:7.2f} us/tick")
    print(f"  {'loop total':<15} {'':>15} {best[n_parts] / per_us / n:7.2f} us/tick "
          f"({res.sim_s / (best[n_parts] / per_us * 1e-6):.0f}x real time, set-up excluded)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
