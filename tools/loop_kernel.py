"""The compiled closed loop of :mod:`tools.inprocess` (numba; imported on first use).

A module of its own, with the kernels it calls imported at module level: numba caches a
module-level function in ``__pycache__`` (a closure built at run time would be compiled
again in every process).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from shared.jit_cache import drop_stale, module_files

# run() has the code of every kernel it calls compiled into its cache.
drop_stale(__file__, module_files(
    "companion.assembly_kernels", "companion.core_kernels", "companion.kernels",
    "companion.decision", "companion.drift_test", "plant_sim.kernels", "plant_sim.sensor_kernels",
    "design.conventions", "shared.reference"))

from companion.assembly_kernels import assemble_step  # noqa: E402 (after the cache check)
from companion.core_kernels import core_propagate, core_step  # noqa: E402
from plant_sim import kernels as pk  # noqa: E402
from plant_sim.sensor_kernels import sensor_step  # noqa: E402
from shared.records import N_REC  # noqa: E402
from shared.reference import reference_at  # noqa: E402

S_X, S_UNOW = pk.S_X, pk.S_UNOW
C_HAS_DIST, C_EVERY, C_STEP0, C_NEXT_ROW, C_N_STEPS = (
    pk.C_HAS_DIST, pk.C_EVERY, pk.C_STEP0, pk.C_NEXT_ROW, pk.C_N_STEPS)
plant_tick = pk.plant_tick


#: Return codes of :func:`run` (0: ran to the end).
OK, BAD_COMMAND = 0, 1

#: Parts timed with ``timed=True`` (rows of the cycle table ``tm``, in loop order); then
#: ``tm[N_PARTS]`` the whole loop and ``tm[N_PARTS + 1]`` the number of core steps.
PARTS: tuple[str, ...] = ("sensor_step", "assemble_step", "core_step", "core_propagate",
                          "plant_tick")
N_PARTS = len(PARTS)
_T_SENS, _T_ASM, _T_CORE, _T_PROP, _T_PLANT = range(N_PARTS)


@intrinsic
def _cycle_counter(typingctx):  # type: ignore[no-untyped-def]  # pragma: no cover
    """``llvm.readcyclecounter`` (the TSC on x86: a constant rate, a few ns to read)."""
    sig = types.int64()

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        i64 = ir.IntType(64)
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(i64, []),
                                            "llvm.readcyclecounter")
        return builder.call(fn, [])

    return sig, codegen


@njit(cache=True)
def cycles() -> int:  # pragma: no cover (compiled)
    """The cycle counter :func:`run` reads with ``timed=True`` (to calibrate it)."""
    return _cycle_counter()


@njit(inline="always")
def _clock(timed: bool) -> int:  # pragma: no cover (compiled)
    return _cycle_counter() if timed else 0


@njit(cache=True)
def run(n: int, tick_us: int, steps_per_tick: int, has_dist: bool, every: int,
        st: np.ndarray, prm: np.ndarray, rows: np.ndarray, ctl: np.ndarray,
        sens: Any, asm: Any, core: Any, ref: np.ndarray,
        n_faults: int, lo: float, hi: float, c_init: np.ndarray,
        out_t_us: np.ndarray, out_codes: np.ndarray, out_pos: np.ndarray,
        out_ref: np.ndarray, rejected: np.ndarray, flags: np.ndarray,
        timed: bool, tm: np.ndarray) -> int:  # pragma: no cover (compiled)
    """Run ``n`` ticks, writing the per-tick outputs; 0, or 1 for a rejected command.

    ``out_codes[k]``: state, sensor, source codes and 1 if tick k assembled no set
    (the command is then held, as the plant holds it without a fresh command).  ``flags``: [0] 1
    if an estimate fed to the tracker was non-finite, [1] commands clamped by the core's
    wire guard, [2] the tick of a rejected command.  ``c_init``: the plant's initial
    (hover) command, held if the first tick has no set.  ``timed``: add the cycle-counter
    ticks of each part of :data:`PARTS` to ``tm`` (``N_PARTS + 2``,), the kernels' time
    inside the real loop (``python -m tools.bench_kernels``); ``tm`` is not read otherwise.
    The arithmetic is the same either way.  ``ref``: the scenario's reference table
    (:func:`shared.reference.reference_table`), evaluated at each set's time
    (``out_ref[k]``, the companion's ``ReferenceSchedule.at``).
    """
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
    t_all = _clock(timed)
    for k in range(n):
        t_us = k * tick_us
        for i in range(12):
            x[i] = st[S_X + i]
        for i in range(4):
            U[i] = st[S_UNOW + i]
        for i in range(out_pos.shape[1]):     # x, y, z, psi (and theta, phi when 6 wide)
            out_pos[k, i] = x[i]
        t0 = _clock(timed)
        bits = sensor_step(k, t_us, x, U, sens, rec, due, active)
        t1 = _clock(timed)
        inv = assemble_step(t_us, rec, due, bits, asm, y, valid, rejected)
        if timed:
            t2 = _clock(timed)
            tm[_T_SENS] += t1 - t0
            tm[_T_ASM] += t2 - t1
        if inv < 0:
            # No measurement set this tick: no core step, the command is held.
            out_t_us[k] = t_us
            out_codes[k, 3] = 1
            t_s = t_us * 1e-6                 # the tick's own time
        else:
            set_t_us = asm.set_t_us[0]
            out_t_us[k] = set_t_us
            t_s = set_t_us / 1e6              # MeasurementSet.t_s
        # ReferenceSchedule.at: w(t_s), the same compiled evaluation.
        reference_at(t_s, ref, out_ref[k])
        if inv >= 0:
            t0 = _clock(timed)
            core_step(t_s, y, valid, out_ref[k], inv, core, motors, xsrc, codes)
            t1 = _clock(timed)
            core_propagate(core)
            if timed:
                t2 = _clock(timed)
                tm[_T_CORE] += t1 - t0
                tm[_T_PROP] += t2 - t1
                tm[N_PARTS + 1] += 1
            for i in range(12):
                if not np.isfinite(xsrc[i]):
                    flags[0] = 1
            flags[1] += codes[3]
            out_codes[k, 0] = codes[0]
            out_codes[k, 1] = codes[1]
            out_codes[k, 2] = codes[2]
            # HIL_ACTUATOR_CONTROLS carries float32; the plant validates what it decodes
            # (plant_sim.physics.validate_command: finite, and in [0, 1] unless the
            # airframe ignores saturation: lo, hi = -inf, inf).
            for i in range(4):
                c[i] = np.float64(np.float32(motors[i]))
                if not (np.isfinite(c[i]) and lo <= c[i] <= hi):
                    flags[2] = k
                    return BAD_COMMAND
        ctl[C_STEP0] = k * steps_per_tick
        ctl[C_NEXT_ROW] = next_row
        t0 = _clock(timed)
        next_row = plant_tick(st, prm, rows, ctl, c[0], c[1], c[2], c[3])
        if timed:
            tm[_T_PLANT] += _clock(timed) - t0
    if timed:
        tm[N_PARTS] += _clock(timed) - t_all
    return OK

