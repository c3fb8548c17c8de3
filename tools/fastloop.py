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

Same scenario, seed and gains give the same diagnoses (state, sensor, tracker source, tick
by tick), rejection counts and clamps as :class:`tools.inprocess.InProcessLoop` in wire
mode, and the same trajectory within 1e-12 relative (``tests/test_fastloop.py`` compares
them on fault scenarios of every kind): the plant, the small matrix products and the
companion's numerical kernels are the very functions the Python objects call, and the
compiled rewrites of their Python logic are tested against it
(``tests/test_sensor_kernels.py``, ``test_assembly_kernels.py``, ``test_core_kernels.py``).
Nothing depends on a BLAS build's summation order.
All random numbers of a run (disturbance, sensor noise, fault draws) are drawn before the
loop from the same generators, in the same order, as the Python plant draws them.

Not here (as in :mod:`tools.inprocess`): Zenoh, logs, STATUSTEXT, link supervision; and no
per-step compute times (``LoopResult.compute_us`` is NaN: the whole run is one call).
The first call compiles (about a minute on a cold cache, then cached in ``__pycache__``).

``python -m tools.fastloop --scenario paper [--repeat 5]`` runs one scenario and prints the
diagnosis changes and the speed (the CLI of :mod:`tools.inprocess` with ``--engine
compiled``).
"""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from design.gains import Gains
from shared.scenario import Scenario
from tools.inprocess import LoopResult, assembly_config

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- set-up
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

    def run(self, max_ticks: int | None = None,
            cycles: np.ndarray | None = None) -> LoopResult:
        """Run to the end (or ``max_ticks`` ticks); a :class:`tools.inprocess.LoopResult`.

        ``wall_s`` covers everything per run: the random draws, the compiled memories and
        the loop (not the core's calibration, not the first call's compilation).
        ``cycles``: a float64 (``tools.loop_kernel.N_PARTS + 2``,) table to which the
        cycle-counter ticks of each part are added (``python -m tools.bench_kernels``).
        """
        from companion.assembly import REJECT_REASONS
        from companion.core_kernels import STATE_CODES, SENSOR_CODES, core_memory, source_names
        from companion.assembly_kernels import assembly_memory
        from companion.app import Core, ReferenceSchedule
        from design.measurements import output_matrix
        from plant_sim.sensor_kernels import sensor_memory
        from plant_sim.session import PlantSession, seed_streams
        from tools import loop_kernel     # numba and the compiled loop: about 1 s to import
        sc, gains = self.scenario, self.gains
        x0 = np.asarray(sc.initial_estimate, dtype=float)
        core = self.core if self.core is not None else Core(gains, x0, self.ftc)
        t0 = time.perf_counter()
        session = PlantSession(sc, record=False)
        plant = session.plant
        st, prm, ctl = plant.kernel_memory()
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
        err = loop_kernel.run(n, tick_us, steps, bool(dist.enabled), int(dist.every), st, prm, rows, ctl,
                  sens, asm, cmem, ref_t, ref_v, len(sc.faults), lo, hi,
                  np.array(session.last_command, dtype=float),
                  t_us, codes, pos, refs, rejected, flags, cycles is not None,
                  np.zeros(loop_kernel.N_PARTS + 2) if cycles is None else cycles)
        if err != loop_kernel.OK:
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
def main(argv: Sequence[str] | None = None) -> int:
    """``python -m tools.fastloop``: ``python -m tools.inprocess`` with the compiled engine."""
    from tools import inprocess

    return inprocess.main(argv, prog="python -m tools.fastloop", engine="compiled")


if __name__ == "__main__":
    sys.exit(main())
