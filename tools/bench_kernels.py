"""Per-kernel time of the compiled closed loop (:mod:`tools.fastloop`), in us per call.

``python -m tools.bench_kernels --scenario paper`` runs the scenario through a copy of the
compiled loop :func:`tools.loop_kernel.run` with a cycle counter
(``llvm.readcyclecounter``, the TSC on x86) read around each kernel call, so the times are
those of the kernels *inside* the real loop (its cache state, its data), not of a kernel
called alone.  Printed per kernel: us per call (best run of ``--repeat``), calls, and the
loop's total per tick.  The counter is converted to us by timing it against
``time.perf_counter`` (the TSC runs at a constant rate, not the core clock); reading it
costs a few ns, so the kernel times include about 10 ns each.

Pin it (``taskset -c 0``) and repeat: the machine's other load shows in every number.
Bit-identity of the instrumented copy is not checked (it is only a timer); the loop body
must be kept the same as :func:`tools.loop_kernel.run` by hand.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

#: Timed parts, in loop order (rows of the cycle table).
PARTS = ("sensor_step", "assemble_step", "core_step", "core_propagate", "plant_tick")


def _cycle_counter() -> Any:
    """A compiled ``readcyclecounter()`` (int64 cycles of the TSC)."""
    from llvmlite import ir
    from numba import njit, types
    from numba.core import cgutils
    from numba.extending import intrinsic

    @intrinsic
    def _rdcc(typingctx):  # type: ignore[no-untyped-def]
        sig = types.int64()

        def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
            i64 = ir.IntType(64)
            fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(i64, []),
                                                "llvm.readcyclecounter")
            return builder.call(fn, [])

        return sig, codegen

    @njit
    def rdcc() -> int:
        return _rdcc()

    return _rdcc, rdcc


def _build_timed() -> Any:
    """tools.loop_kernel.run with the cycle table ``tm`` (len(PARTS) + 1,) added."""
    from numba import njit

    from companion.assembly_kernels import assemble_step
    from companion.core_kernels import core_propagate, core_step
    from plant_sim import kernels as pk
    from plant_sim.sensor_kernels import sensor_step
    from plant_sim.sensors import N_REC

    S_X, S_UNOW = pk.S_X, pk.S_UNOW
    C_HAS_DIST, C_EVERY, C_STEP0, C_NEXT_ROW, C_N_STEPS = (
        pk.C_HAS_DIST, pk.C_EVERY, pk.C_STEP0, pk.C_NEXT_ROW, pk.C_N_STEPS)
    plant_tick = pk.plant_tick
    rd, _ = _cycle_counter()

    @njit
    def run(n: int, tick_us: int, steps_per_tick: int, has_dist: bool, every: int,
            st: np.ndarray, prm: np.ndarray, rows: np.ndarray, ctl: np.ndarray,
            sens: Any, asm: Any, core: Any, ref_t: np.ndarray, ref_v: np.ndarray,
            n_faults: int, lo: float, hi: float, c_init: np.ndarray,
            out_t_us: np.ndarray, out_codes: np.ndarray, out_pos: np.ndarray,
            out_ref: np.ndarray, rejected: np.ndarray, flags: np.ndarray,
            tm: np.ndarray) -> int:  # pragma: no cover (compiled)
        x = np.empty(12)
        U = np.empty(4)
        rec = np.empty(N_REC)
        due = np.zeros(3, dtype=np.bool_)
        active = np.zeros(max(n_faults, 1), dtype=np.int64)
        y = np.empty(14)
        valid = np.zeros(14, dtype=np.bool_)
        motors = np.empty(4)
        xsrc = np.empty(12)
        codes = np.zeros(4, dtype=np.int64)
        c = c_init.copy()
        ctl[C_HAS_DIST] = 1 if has_dist else 0
        ctl[C_EVERY] = every
        ctl[C_N_STEPS] = steps_per_tick
        next_row = 0
        t_all = rd()
        for k in range(n):
            t_us = k * tick_us
            for i in range(12):
                x[i] = st[S_X + i]
            for i in range(4):
                U[i] = st[S_UNOW + i]
            for i in range(4):
                out_pos[k, i] = x[i]
            t0 = rd()
            bits = sensor_step(k, t_us, x, U, sens, rec, due, active)
            t1 = rd()
            inv = assemble_step(t_us, rec, due, bits, asm, y, valid, rejected)
            t2 = rd()
            tm[0] += t1 - t0
            tm[1] += t2 - t1
            if inv < 0:
                out_t_us[k] = t_us
                out_codes[k, 3] = 1
                t_s = t_us * 1e-6
            else:
                set_t_us = asm.set_t_us[0]
                out_t_us[k] = set_t_us
                t_s = set_t_us / 1e6
            j = max(np.searchsorted(ref_t, t_s, side="right") - 1, 0)
            for i in range(4):
                out_ref[k, i] = ref_v[j, i]
            if inv >= 0:
                t0 = rd()
                core_step(t_s, y, valid, out_ref[k], inv, core, motors, xsrc, codes)
                t1 = rd()
                core_propagate(core)
                t2 = rd()
                tm[2] += t1 - t0
                tm[3] += t2 - t1
                tm[6] += 1
                for i in range(12):
                    if not np.isfinite(xsrc[i]):
                        flags[0] = 1
                flags[1] += codes[3]
                out_codes[k, 0] = codes[0]
                out_codes[k, 1] = codes[1]
                out_codes[k, 2] = codes[2]
                for i in range(4):
                    c[i] = np.float64(np.float32(motors[i]))
                    if not (np.isfinite(c[i]) and lo <= c[i] <= hi):
                        flags[2] = k
                        return 1
            ctl[C_STEP0] = k * steps_per_tick
            ctl[C_NEXT_ROW] = next_row
            t0 = rd()
            next_row = plant_tick(st, prm, rows, ctl, c[0], c[1], c[2], c[3])
            tm[4] += rd() - t0
        tm[5] += rd() - t_all
        return 0

    return run


def _cycles_per_us(rdcc: Any) -> float:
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
                                 description="Per-kernel us per call inside the compiled loop.")
    ap.add_argument("--gains", type=Path, default=Path("gains/paper.json"))
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)

    from design.gains import load as load_gains
    from plant_sim.scenario import load_scenario
    from tools import fastloop
    from tools.inprocess import CoreFactory

    sc = load_scenario(args.scenario)
    gains = load_gains(args.gains)
    factory = CoreFactory(gains)
    x0 = np.asarray(sc.initial_estimate, dtype=float)
    timed = _build_timed()
    _, rdcc = _cycle_counter()
    per_us = _cycles_per_us(rdcc)
    tm = np.zeros(len(PARTS) + 2)
    saved = fastloop._compiled
    results = []
    try:
        fastloop._compiled = lambda: (lambda *a: timed(*a, tm))
        for r in range(max(args.repeat, 1) + 1):     # the first run compiles: not counted
            tm[:] = 0.0
            res = fastloop.run_scenario(sc, gains, factory(x0, True))
            if r > 0:
                results.append(tm.copy())
    finally:
        fastloop._compiled = saved
    best = min(results, key=lambda t: t[5])
    n = res.ticks
    n_core = best[6]
    print(f"{sc.name}: {n} ticks ({int(n_core)} with a core step), best of {len(results)} "
          f"by loop time; TSC {per_us:.0f} per us")
    calls = (n, n, n_core, n_core, n)
    for i, name in enumerate(PARTS):
        print(f"  {name:<15} {best[i] / per_us / calls[i]:7.2f} us/call "
              f"{best[i] / per_us / n:7.2f} us/tick")
    other = best[5] - best[:5].sum()
    print(f"  {'loop rest':<15} {'':>15} {other / per_us / n:7.2f} us/tick")
    print(f"  {'loop total':<15} {'':>15} {best[5] / per_us / n:7.2f} us/tick "
          f"({res.sim_s / (best[5] / per_us * 1e-6):.0f}x real time, set-up excluded)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
