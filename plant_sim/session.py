"""In-process plant: scenario -> ticks of sensor sets, commands in; no sockets.

:class:`PlantSession` is what the MAVLink shell (:mod:`plant_sim.link`) drives, and what a
Monte Carlo study or a test can drive directly::

    s = PlantSession(load_scenario("paper"))
    while not s.done:
        sset = s.tick()                  # sensor set at t_k (records it)
        s.apply(my_controller(sset))     # command for [t_k, t_k+1), integrates to t_k+1
    s.write_logs("runs/x")               # truth.csv + run_meta.json

``s.stream_logs("runs/x")`` before the first tick writes them as the run goes instead
(``python -m plant_sim`` does): truth.csv in blocks of 0.1 s of sim time, a partial
run_meta.json (``"partial": true``) every second of sim time, both complete up to their last
write if the process is killed; :meth:`PlantSession.write_logs` then completes them.

Random streams: one SeedSequence(scenario.seed) is split into disturbance, sensor noise and
faults, so that the same seed gives the same disturbance and noise with or without faults.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from plant_sim.logs import TruthRecorder, run_meta, write_json_atomic
from plant_sim.physics import (
    DisturbanceGenerator,
    Plant,
    hover_command,
    validate_command,
)
from shared.scenario import Scenario
from plant_sim.sensors import SensorSet, SensorSuite

#: cmd_source codes of truth.csv: where the command applied over a tick came from.
CMD_FRESH, CMD_HELD, CMD_FAILSAFE_HOLD, CMD_FAILSAFE_DESCEND, CMD_FAILSAFE_CUT, CMD_INITIAL = range(6)
CMD_SOURCE_NAMES = ("fresh", "held", "failsafe_hold", "failsafe_descend", "failsafe_cut", "initial")


def seed_streams(seed: int) -> tuple[np.random.SeedSequence, np.random.SeedSequence,
                                     np.random.SeedSequence]:
    """The (disturbance, sensor noise, faults) seed sequences of a scenario seed.

    Every run of a scenario (this session, the compiled engine of :mod:`tools.fastloop`)
    takes its random numbers from these three streams, so the same seed gives the same
    disturbance and noise with or without faults.
    """
    dist_seed, noise_seed, fault_seed = np.random.SeedSequence(seed).spawn(3)
    return dist_seed, noise_seed, fault_seed


class PlantSession:
    """One run of a scenario, tick by tick (see the module docstring).

    Parameters
    ----------
    scenario : validated scenario (``with_overrides`` for a shorter run or another seed).
    record : keep the ground-truth rows (needed for :meth:`write_logs`; off for speed).
    """

    def __init__(self, scenario: Scenario, record: bool = True) -> None:
        self.scenario = scenario
        r = scenario.rates
        self.tick_us = r.tick_us
        self.n_ticks = scenario.n_ticks
        self.steps_per_tick = r.physics_steps_per_tick
        dist_seed, noise_seed, fault_seed = seed_streams(scenario.seed)
        # The ground plane in every mode (lockstep, real time, the in-process engine reads
        # this plant's parameters): a flight that never reaches it is unchanged.
        self.plant = Plant(scenario.airframe, scenario.x0(), 1.0 / r.physics,
                           ground_z_m=scenario.ground_z_m)
        self.disturbance = DisturbanceGenerator(scenario.disturbance, r.physics,
                                                np.random.default_rng(dist_seed))
        self.sensors = SensorSuite(scenario, noise_seed, fault_seed)
        self.k = 0                 # index of the next tick
        self._step = 0             # physics steps done
        self._awaiting = False     # tick() done, apply() pending
        self.last_command: tuple[float, float, float, float] = hover_command(scenario.airframe)
        self.recorder = TruthRecorder(scenario) if record else None

    @property
    def t_us(self) -> int:
        """Simulation time of the next (or pending) tick, us."""
        return self.k * self.tick_us

    @property
    def done(self) -> bool:
        """True once every tick of the scenario has been answered."""
        return self.k >= self.n_ticks

    def tick(self) -> SensorSet:
        """Measure at the current time t_k and return the sensor set (recorded if ``record``)."""
        if self._awaiting:
            raise RuntimeError(f"tick {self.k}: tick() called twice without apply()")
        if self.done:
            raise RuntimeError("the run is over (all ticks answered)")
        p = self.plant
        U, x = p.U, p.x
        sset = self.sensors.measure(self.k, self.t_us, x, U)
        if self.recorder is not None:
            self.recorder.record_tick(self.k, self.t_us, x, p.thrust_N, U, sset)
        self._awaiting = True
        return sset

    def apply(self, command: Sequence[float] | None, source: int = CMD_FRESH) -> None:
        """Apply a normalised motor command over [t_k, t_k+1) and integrate to t_k+1.

        Parameters
        ----------
        command : 4 normalised motor thrusts (MOTOR_NAMES order, thrust / thrust_max), or
            None to hold the previous command.  Validated (:func:`validate_command`);
            raises :class:`plant_sim.errors.CommandError` without changing anything.
        source : ``CMD_*`` code written to truth.csv (the MAVLink shell marks held and
            failsafe commands).
        """
        if not self._awaiting:
            raise RuntimeError(f"tick {self.k}: apply() called before tick()")
        if command is None:
            cmd = self.last_command
            if source == CMD_FRESH:
                source = CMD_HELD
        else:
            cmd = validate_command(command, self.scenario.airframe)
        self.last_command = cmd
        p = self.plant
        # Command and all physics steps of the tick in one compiled call (plant_sim.kernels).
        d_first = p.apply_tick(cmd, self.steps_per_tick, self.disturbance, self._step)
        self._step += self.steps_per_tick
        if self.recorder is not None:
            # Log the d of the first physics step of the tick: the one in effect at t_k.
            self.recorder.record_command(cmd, p.thrust_cmd_N, source, d_first)
        self.k += 1
        self._awaiting = False

    def run(self, controller: Callable[[SensorSet], Sequence[float] | None]) -> PlantSession:
        """Run to the end with ``controller(sensor_set) -> command`` answering every tick."""
        while not self.done:
            self.apply(controller(self.tick()))
        return self

    def meta(self, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """run_meta.json content (deterministic for a given scenario and seed)."""
        return run_meta(self.scenario, self.k, extra)

    #: sim time between two partial run_meta.json of a streamed run (s)
    META_EVERY_S = 1.0

    def stream_logs(self, log_dir: str | Path, extra_meta: dict[str, Any] | None = None,
                    on_second: Callable[[int], None] | None = None) -> Path:
        """Write truth.csv as the run goes and a partial run_meta.json now and every
        :data:`META_EVERY_S` of sim time (see the module docstring); ``on_second(ticks)``
        is called at the same moments (the MAVLink shell rewrites link_stats.json)."""
        if self.recorder is None:
            raise RuntimeError("this session does not record (record=False)")
        out = Path(log_dir)
        out.mkdir(parents=True, exist_ok=True)
        rec = self.recorder
        rec.open_stream(out / "truth.csv")
        every = max(1, round(self.META_EVERY_S * 1e6 / self.tick_us))
        next_at = [every]

        def partial(rows: int) -> None:
            if rows >= next_at[0]:
                next_at[0] = (rows // every + 1) * every
                write_json_atomic(out / "run_meta.json", self.meta({**(extra_meta or {}),
                                                                    "partial": True}))
                if on_second is not None:
                    on_second(rows)

        write_json_atomic(out / "run_meta.json", self.meta({**(extra_meta or {}),
                                                            "partial": True}))
        rec.on_flush.append(partial)
        return out

    def write_logs(self, log_dir: str | Path, extra_meta: dict[str, Any] | None = None) -> Path:
        """Write truth.csv and run_meta.json into ``log_dir`` (created if needed); a
        streamed truth.csv (:meth:`stream_logs`) is completed and closed."""
        if self.recorder is None:
            raise RuntimeError("this session does not record (record=False)")
        out = Path(log_dir)
        out.mkdir(parents=True, exist_ok=True)
        rec = self.recorder
        streamed = rec.stream_path
        if streamed is not None and streamed.resolve() == (out / "truth.csv").resolve():
            rec.on_flush.clear()
            rec.close_stream()
        else:
            rec.write_csv(out / "truth.csv")
        write_json_atomic(out / "run_meta.json", self.meta(extra_meta))
        return out
