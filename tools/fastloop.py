"""The in-process closed loop as one compiled call: the engine of Monte Carlo campaigns.

:mod:`tools.inprocess` runs the plant session and the companion core as Python objects, one
tick at a time (about 300 us per tick, 14x real time).  This module runs the same loop with
every per-tick part compiled (numba) and the whole run inside one compiled function::

    for each control tick k (t_k = k * tick):
        plant_sim.sensor_kernels.sensor_step      # ideal sensors + bias + noise + faults
                                                  #   -> the records plant_sim would send
        companion.assembly_kernels.assemble_step  # float32 wire, validation, NED/FRD ->
                                                  #   ENU/FLU, holds, sensor timeouts
        companion.core_kernels.core_step          # bank, decision, FTC selector, tracker
        companion.core_kernels.core_propagate     # bank propagation with the lagged input
        float32 command -> plant_sim.kernels.plant_tick   # RK4 physics steps of the tick

Same scenario, seed and gains give the same measurement sets, diagnoses, commands and
trajectory as :class:`tools.inprocess.InProcessLoop` in wire mode, bit for bit
(``tests/test_fastloop.py`` compares them on fault scenarios of every kind), because each
part is the compiled twin of its Python reference and is tested against it
(``tests/test_sensor_kernels.py``, ``test_assembly_kernels.py``, ``test_core_kernels.py``).
All random numbers of a run (disturbance, sensor noise, fault draws) are drawn before the
loop from the same generators, in the same order, as the Python plant draws them.

Not here (as in :mod:`tools.inprocess`): Zenoh, logs, STATUSTEXT, link supervision; and no
per-step compute times (``LoopResult.compute_us`` is NaN: the whole run is one call).
The first call compiles (about a minute on a cold cache, then cached in ``__pycache__``).

``python -m tools.fastloop --scenario paper`` runs one scenario and prints the diagnosis
changes and the speed.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from pathlib import Path

from design.gains import Gains
from design.gains import load as load_gains
from plant_sim.scenario import Scenario, load_scenario
from tools.inprocess import CoreFactory, LoopResult, assembly_config

log = logging.getLogger(__name__)

#: Error codes of the compiled loop (0: ran to the end).
_OK, _BAD_COMMAND = 0, 1


def _compiled() -> Any:
    """The compiled loop (built at first use: importing numba costs about a second)."""
    global _run
    if _run is None:
        _run = _build_run()
    return _run


_run: Any = None


def _build_run() -> Any:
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

    @njit(cache=True)
    def run(n: int, tick_us: int, steps_per_tick: int, has_dist: bool, every: int,
            st: np.ndarray, prm: np.ndarray, rows: np.ndarray, ctl: np.ndarray,
            sens: Any, asm: Any, core: Any, ref_t: np.ndarray, ref_v: np.ndarray,
            n_faults: int, lo: float, hi: float, c_init: np.ndarray,
            out_t_us: np.ndarray, out_codes: np.ndarray, out_pos: np.ndarray,
            out_ref: np.ndarray, rejected: np.ndarray,
            flags: np.ndarray) -> int:  # pragma: no cover (compiled)
        """Run ``n`` ticks, writing the per-tick outputs; 0, or 1 for a rejected command.

        ``out_codes[k]``: state, sensor, source codes and 1 if tick k assembled no set
        (the command is then held, as the Python loop's ``apply(None)``).  ``flags``: [0] 1
        if an estimate fed to the tracker was non-finite, [1] commands clamped by the core's
        wire guard, [2] the tick of a rejected command.  ``c_init``: the plant's initial
        (hover) command, held if the first tick has no set.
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
        for k in range(n):
            t_us = k * tick_us
            for i in range(12):
                x[i] = st[S_X + i]
            for i in range(4):
                U[i] = st[S_UNOW + i]
            for i in range(4):
                out_pos[k, i] = x[i]
            bits = sensor_step(k, t_us, x, U, sens, rec, due, active)
            inv = assemble_step(t_us, rec, due, bits, asm, y, valid, rejected)
            if inv < 0:
                # No measurement set this tick: no core step, the command is held.
                out_t_us[k] = t_us
                out_codes[k, 3] = 1
                t_s = t_us * 1e-6                 # tools.inprocess's time of such a tick
            else:
                set_t_us = asm.set_t_us[0]
                out_t_us[k] = set_t_us
                t_s = set_t_us / 1e6              # MeasurementSet.t_s
            # ReferenceSchedule.at: the entry in force at t_s (the first before the start).
            j = max(np.searchsorted(ref_t, t_s, side="right") - 1, 0)
            for i in range(4):
                out_ref[k, i] = ref_v[j, i]
            if inv >= 0:
                core_step(t_s, y, valid, out_ref[k], inv, core, motors, xsrc, codes)
                core_propagate(core)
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
                        return _BAD_COMMAND
            ctl[C_STEP0] = k * steps_per_tick
            ctl[C_NEXT_ROW] = next_row
            next_row = plant_tick(st, prm, rows, ctl, c[0], c[1], c[2], c[3])
        return _OK

    return run


# --------------------------------------------------------------------------- set-up
class NotCompilable(RuntimeError):
    """The compiled engine cannot give this run's exact numbers (use tools.inprocess)."""


@dataclass
class FastLoop:
    """One scenario through the compiled engine (module docstring).

    Parameters
    ----------
    scenario : validated scenario (``Scenario.with_overrides`` for duration/seed).
    gains : loaded gains (``design.gains.load``).
    core : a fresh :class:`companion.app.Core` (``tools.inprocess.CoreFactory``); built
        (with its calibration) when None.  Only its state is copied: it is not advanced.
    ftc : fault-tolerant control on/off (when ``core`` is built here).
    """

    scenario: Scenario
    gains: Gains
    core: Any = None
    ftc: bool = True

    def run(self, max_ticks: int | None = None) -> LoopResult:
        """Run to the end (or ``max_ticks`` ticks); a :class:`tools.inprocess.LoopResult`.

        ``wall_s`` covers everything per run: the random draws, the compiled memories and
        the loop (not the core's calibration, not the first call's compilation).
        """
        from companion.assembly import REJECT_REASONS
        from companion.core_kernels import STATE_CODES, SENSOR_CODES, core_memory, source_names
        from companion.assembly_kernels import assembly_memory
        from companion.app import Core, ReferenceSchedule
        from design.measurements import output_matrix
        from plant_sim.sensor_kernels import sensor_memory
        from plant_sim.session import PlantSession, seed_streams

        run = _compiled()
        sc, gains = self.scenario, self.gains
        x0 = np.asarray(sc.initial_estimate, dtype=float)
        core = self.core if self.core is not None else Core(gains, x0, self.ftc)
        t0 = time.perf_counter()
        session = PlantSession(sc, record=False)
        plant = session.plant
        mem = plant.kernel_memory()
        if mem is None:
            raise NotCompilable("the compiled mixer product is not bit-identical to numpy's "
                                "on this CPU")
        st, prm, ctl = mem
        plant.U  # noqa: B018 -- computes U = M F into st[S_UNOW] for the first tick's sensors
        n = session.n_ticks if max_ticks is None else min(max_ticks, session.n_ticks)
        steps = session.steps_per_tick
        dist = session.disturbance
        rows = dist.draw_rows(n * steps)
        _, noise_seed, fault_seed = seed_streams(sc.seed)
        sens = sensor_memory(sc, noise_seed, fault_seed)
        asm = assembly_memory(assembly_config(sc), output_matrix() @ x0)
        cmem = core_memory(core)
        schedule = ReferenceSchedule([(r.t_s, r.x_m, r.y_m, r.z_m, r.psi_rad)
                                      for r in sc.reference])
        ref_t = np.array(schedule.times, dtype=float)
        ref_v = np.ascontiguousarray(np.array(schedule.values, dtype=float).reshape(-1, 4))
        tick_us = session.tick_us
        af = sc.airframe
        lo, hi = (-np.inf, np.inf) if af.ignore_saturation else (0.0, 1.0)
        t_us = np.zeros(n, dtype=np.int64)
        codes = np.zeros((n, 4), dtype=np.int64)
        pos = np.zeros((n, 4))
        refs = np.zeros((n, 4))
        rejected = np.zeros(len(REJECT_REASONS), dtype=np.int64)
        flags = np.zeros(3, dtype=np.int64)
        err = run(n, tick_us, steps, bool(dist.enabled), int(dist.every), st, prm, rows, ctl,
                  sens, asm, cmem, ref_t, ref_v, len(sc.faults), lo, hi,
                  np.array(session.last_command, dtype=float),
                  t_us, codes, pos, refs, rejected, flags)
        if err != _OK:
            from plant_sim.errors import CommandError
            raise CommandError(f"tick {int(flags[2])}: the compiled core sent a command the "
                               "plant rejects (the Python core clamps the same command)")
        # Codes -> names by table look-up (a Python loop over the ticks would cost several
        # per cent of a run); a tick without a set repeats the previous diagnosis.
        no_set = codes[:, 3] != 0
        t_s = t_us / 1e6                                  # MeasurementSet.t_s
        if no_set.any():
            t_s[no_set] = t_us[no_set] * 1e-6             # tools.inprocess's time of such a tick
            # The row of the last tick with a set (-1 before the first: nominal, nominal).
            last = np.maximum.accumulate(np.where(no_set, -1, np.arange(n)))
            have = last >= 0
            codes[have, :3] = codes[last[have], :3]
            codes[~have, :3] = (STATE_CODES.index("nominal"), -1, 0)
        state_of = np.array(STATE_CODES, dtype=object)
        sensor_of = np.array(SENSOR_CODES + (None,), dtype=object)   # code -1 -> None
        source_of = np.array(source_names(core), dtype=object)
        states = state_of[codes[:, 0]].tolist()
        sensors = sensor_of[codes[:, 1]].tolist()
        sources = source_of[codes[:, 2]].tolist()
        wall = time.perf_counter() - t0
        return LoopResult(
            scenario=sc.name, seed=sc.seed, t_s=t_s, state=states, sensor=sensors,
            source=sources, position=pos, reference=refs, compute_us=np.full(n, np.nan),
            compute_cpu_us=np.full(n, np.nan), finite=not flags[0], wall_s=wall, ticks=n,
            tick_s=tick_us * 1e-6,
            rejected={r: int(v) for r, v in zip(REJECT_REASONS, rejected.tolist()) if v},
            clamped=int(flags[1]))


def run_scenario(scenario: Scenario, gains: Gains, core: Any = None, ftc: bool = True,
                 max_ticks: int | None = None) -> LoopResult:
    """Convenience: :class:`FastLoop` ``(scenario, gains, core, ftc).run(max_ticks)``."""
    return FastLoop(scenario, gains, core, ftc).run(max_ticks)


# --------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m tools.fastloop",
        description="Run a scenario through the compiled in-process engine (plant, sensors, "
                    "faults, assembly, companion core in one compiled loop); print the "
                    "diagnosis changes and the speed.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--gains", type=Path, default=Path("gains/paper.json"),
                    help="gains file of python -m design")
    ap.add_argument("--scenario", default="paper", help="built-in name or TOML file")
    ap.add_argument("--duration-s", type=float, default=None, help="override duration (s)")
    ap.add_argument("--seed", type=int, default=None, help="override the seed")
    ap.add_argument("--ftc", choices=("on", "off"), default="on", help="fault-tolerant control")
    ap.add_argument("--repeat", type=int, default=1,
                    help="runs (the first includes compilation or cache loading)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--log-level", default="WARNING", help="logging level")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from tools import metrics

    sc = load_scenario(args.scenario).with_overrides(duration_s=args.duration_s, seed=args.seed)
    gains = load_gains(args.gains)
    factory = CoreFactory(gains)
    x0 = np.asarray(sc.initial_estimate, dtype=float)
    t0 = time.perf_counter()
    _compiled()
    load_s = time.perf_counter() - t0
    walls = []
    for _ in range(max(args.repeat, 1)):
        res = run_scenario(sc, gains, factory(x0, args.ftc == "on"))
        walls.append(res.wall_s)
    changes = metrics.changes_from_samples(res.t_s, res.state, res.sensor)
    out = {"scenario": sc.name, "seed": sc.seed, "ticks": res.ticks, "sim_s": res.sim_s,
           "wall_s": [round(w, 4) for w in walls], "load_s": round(load_s, 2),
           "x_real_time": round(res.sim_s / min(walls), 1),
           "estimates_finite": res.finite, "rejected": res.rejected,
           "motor_commands_clamped": res.clamped,
           "changes": [[round(c.t_s, 3), c.state, c.sensor] for c in changes]}
    if args.json:
        print(json.dumps(out))
    else:
        for c in changes:
            print(f"{c.t_s:8.3f} s  {c.state:<15} {c.sensor or ''}")
        print(f"{res.ticks} ticks, {res.sim_s:.2f} s simulated in {min(walls):.3f} s wall "
              f"(best of {len(walls)}; {out['x_real_time']}x real time); compiled engine "
              f"loaded in {load_s:.1f} s; rejected {res.rejected or 'none'}; clamped "
              f"commands {res.clamped}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
