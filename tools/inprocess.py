"""The closed loop in one process, compiled: the in-process engine (and the campaign's).

Plant, sensors, faults, float32 wire, assembly and companion core run as one compiled call
(:func:`tools.loop_kernel.run`, numba) of the very kernels ``python -m plant_sim`` and
``python -m companion`` call; no sockets, no clocks in the loop, deterministic for a
scenario and seed.  Per control tick k (t_k = k * tick)::

    plant_sim.sensor_kernels.sensor_step      # ideal sensors + bias + noise + faults
                                              #   -> the records plant_sim would send
    companion.assembly_kernels.assemble_step  # float32 wire, validation, NED/FRD ->
                                              #   ENU/FLU, holds, sensor timeouts
    companion.core_kernels.core_step          # bank, decision, FTC selector, tracker
    companion.core_kernels.core_propagate     # bank propagation with the lagged input
    float32 command -> plant_sim.kernels.plant_tick   # RK4 physics steps of the tick

All random numbers of a run (disturbance, sensor noise, fault draws) are drawn before the
loop from the generators :func:`plant_sim.session.seed_streams` gives, in the plant's
order.  The reference is the scenario's schedule (``companion.app.ReferenceSchedule``),
the initial estimate ``initial.estimate``, the barometer home ``site.home_alt_m``, as
``python -m companion --scenario`` sets them.

Not here: Zenoh, logs, STATUSTEXT, wall-clock link supervision (no link can be lost in
process), per-step compute times (the whole run is one call: ``python -m tools.bench``
measures the companion process, ``python -m tools.bench_kernels`` the kernels inside
this loop).  The first call compiles, or loads from numba's cache
(``python -m tools.compile`` does it for every kernel at once).

``python -m tools.inprocess --gains GAINS --scenario paper [--repeat 5] [--detector NAME
[--threshold-scale S]]`` runs one scenario
and prints the diagnosis changes and the speed; ``python -m tools.fastloop`` is the same
command (a thin alias, its old name).

Also here, because harnesses and tests need them: the plant's datagram of a tick
(:func:`tick_packets`), the companion's assembly settings of a scenario
(:func:`assembly_config`) and :class:`CoreFactory` (calibrate once, a fresh core per run).
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import struct
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from companion.assembly import AssemblyConfig
from companion.detectors import DETECTORS
from design.conventions import IZ
from design.gains import Gains
from design.gains import load as load_gains
from plant_sim.link import encode_set, set_frames
from shared.scenario import Scenario, load_scenario

log = logging.getLogger(__name__)

_PLANT_SYSID, _PLANT_COMPID = 1, 1


# --------------------------------------------------------------------------- results
@dataclass
class LoopResult:
    """What one in-process run produced (one entry per tick; times sim time).

    ``t_s`` (N,) s, the measurement set's time (the tick's time where no set was
    assembled); ``state`` / ``sensor`` / ``source`` per tick (the published diagnosis
    state, its sensor or None, the observer feeding the tracker; a tick without a set
    repeats the previous one); ``position`` (N, 4) true x, y, z (m, ENU) and psi (rad) at
    t_k; ``reference`` (N, 4) the same order; ``finite`` False if any estimate fed to the
    tracker was non-finite; ``wall_s`` wall time of the run (s: random draws, memories and
    the loop; not the core's calibration nor a first compile); ``rejected`` the companion's
    rejection counters (non-zero reasons); ``clamped`` commands clamped by the wire guard.
    """

    scenario: str
    seed: int
    t_s: np.ndarray
    state: list[str]
    sensor: list[str | None]
    source: list[str]
    position: np.ndarray
    reference: np.ndarray
    finite: bool
    wall_s: float
    ticks: int
    tick_s: float
    rejected: dict[str, int] = field(default_factory=dict)
    clamped: int = 0
    #: (N,) true tilt acos(cos theta cos phi) at t_k (rad)
    tilt: np.ndarray | None = None
    #: FTC fall-backs to the nominal observer (the selected observer's own residual fired)
    ftc_fallbacks: int = 0
    #: sensor time of the companion's loss-of-control diagnosis (s), None if none
    loss_of_control_s: float | None = None

    @property
    def max_tilt_deg(self) -> float:
        """Largest true tilt of the run (deg)."""
        return float(np.degrees(np.max(self.tilt))) if self.tilt is not None else float("nan")

    @property
    def sim_s(self) -> float:
        """Simulated time covered (s)."""
        return self.ticks * self.tick_s

    @property
    def speed(self) -> float:
        """Simulated seconds per wall second (multiple of real time)."""
        return self.sim_s / self.wall_s if self.wall_s > 0 else float("inf")


# --------------------------------------------------------------------------- the plant's packets
def heartbeat_message(mav: Any) -> Any:
    """The plant's HEARTBEAT while flying (quadrotor, HIL enabled, armed, active), encoded."""
    return mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_GENERIC,
                                mavlink2.MAV_MODE_FLAG_HIL_ENABLED
                                | mavlink2.MAV_MODE_FLAG_SAFETY_ARMED, 0,
                                mavlink2.MAV_STATE_ACTIVE)


def tick_messages(mav: Any, sset: Any, heartbeat_every: int) -> list[Any]:
    """A tick's messages in :meth:`plant_sim.link.MavlinkLink.send_set` order (encoded).

    [HEARTBEAT every ``heartbeat_every`` ticks], LOCAL_POSITION_NED, ATTITUDE, HIGHRES_IMU
    (those in the sensor set), SYSTEM_TIME (time_unix_usec 0, time_boot_ms = t_k) marker.
    """
    msgs = encode_set(mav, sset)
    if sset.tick % heartbeat_every == 0:
        msgs.insert(0, heartbeat_message(mav))
    return msgs


def pack_messages(mav: Any, msgs: Sequence[Any]) -> list[bytes]:
    """Pack (and sign, if ``mav`` signs) each message with the next sequence number.

    A message that cannot be packed (e.g. a scale fault pushed a float past float32) is
    dropped, as :mod:`plant_sim.link` does.
    """
    out = []
    for m in msgs:
        try:
            out.append(m.pack(mav))
        except (OverflowError, ValueError, TypeError, struct.error):
            continue
        mav.seq = (mav.seq + 1) % 256
    return out


def tick_packets(mav: Any, sset: Any, heartbeat_every: int) -> list[bytes]:
    """The bytes :meth:`plant_sim.link.MavlinkLink.send_set` sends for a tick (unsigned).

    The sensor messages and the marker are packed by the plant's own
    :class:`plant_sim.link.FixedFrame` path (:func:`plant_sim.link.set_frames`), the
    HEARTBEAT by pymavlink, each with the next sequence number of ``mav``; a message that
    cannot be packed is dropped without using a sequence number, as the plant does.
    """
    out = []
    if sset.tick % heartbeat_every == 0:
        out = pack_messages(mav, [heartbeat_message(mav)])
    sysid, compid = mav.srcSystem, mav.srcComponent
    for frame, values in set_frames(sset):
        try:
            out.append(frame.pack(mav.seq, sysid, compid, values))
        except (OverflowError, ValueError, TypeError, struct.error):
            continue
        mav.seq = (mav.seq + 1) % 256
    return out


# --------------------------------------------------------------------------- companion set-up
def assembly_config(scenario: Scenario) -> AssemblyConfig:
    """The companion's assembly settings for a scenario, as ``python -m companion
    --scenario`` sets them: the plant's ids, the barometer home ``site.home_alt_m``, the
    initial height of ``initial.estimate`` and the scenario's earth field."""
    return AssemblyConfig(plant_sysid=_PLANT_SYSID, plant_compid=_PLANT_COMPID,
                          home_alt_m=float(scenario.home_alt_m),
                          z_init_m=float(scenario.initial_estimate[IZ]),
                          earth_field_enu_g=tuple(scenario.earth_field_enu_gauss))


# --------------------------------------------------------------------------- core factory
class CoreFactory:
    """Builds a fresh :class:`companion.app.Core` per run, calibrating the detector once.

    The companion calibrates its thresholds at start-up (about 1 s); a Monte Carlo worker
    runs many scenarios with the same gains, so the calibrated, never-updated detector
    (:func:`companion.detectors.setup`: its :class:`companion.decision.FaultDecision`,
    Kalman gains, gates or CUSUM limits) is kept, its decision deep-copied for every run
    (the thresholds are exactly those ``python -m companion --detector NAME
    --threshold-scale S`` computes for these gains).

    ``detector``: one of :data:`companion.detectors.DETECTORS` (ValueError listing them
    otherwise); ``threshold_scale`` multiplies all its alarm thresholds.
    """

    def __init__(self, gains: Gains, detector: str = "gos",
                 threshold_scale: float = 1.0) -> None:
        from companion import detectors

        self.gains = gains
        self.detector = detectors.check_detector(detector)
        self.threshold_scale = float(threshold_scale)
        t0 = time.perf_counter()
        self._setup = detectors.setup(gains, detector, threshold_scale)
        self._decision = self._setup.decision
        self.calibration_s = time.perf_counter() - t0

    def __call__(self, x0: np.ndarray | None, ftc: bool) -> Any:
        from companion.app import Core

        dec = copy.deepcopy(self._decision)
        dec.reset()
        return Core(self.gains, x0, ftc, decision=dec, detector=self._setup)


# --------------------------------------------------------------------------- the engine
@dataclass
class InProcessLoop:
    """One scenario through the compiled loop (module docstring).

    Parameters
    ----------
    scenario : validated scenario (``Scenario.with_overrides`` for duration/seed).
    gains : loaded gains (``design.gains.load``).
    core : a fresh :class:`companion.app.Core` (:class:`CoreFactory`); built (with its
        calibration) when None.  Only its state is copied: it is not advanced.
    ftc : fault-tolerant control on/off (when ``core`` is built here).
    """

    scenario: Scenario
    gains: Gains
    core: Any = None
    ftc: bool = True

    def run(self, max_ticks: int | None = None,
            cycles: np.ndarray | None = None) -> LoopResult:
        """Run to the end (or ``max_ticks`` ticks); a :class:`LoopResult`.

        ``wall_s`` covers everything per run: the random draws, the compiled memories and
        the loop (not the core's calibration, not the first call's compilation).
        ``cycles``: a float64 (``tools.loop_kernel.N_PARTS + 2``,) table to which the
        cycle-counter ticks of each part are added (``python -m tools.bench_kernels``).
        """
        from companion.app import Core, ReferenceSchedule
        from companion.assembly import REJECT_REASONS
        from companion.assembly_kernels import assembly_memory
        from companion import core_kernels as ck
        from companion.core_kernels import SENSOR_CODES, STATE_CODES, core_memory, source_names
        from design.measurements import output_matrix
        from plant_sim.session import PlantSession
        from tools import loop_kernel  # numba and the compiled loop: about 1 s to import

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
        # the session's own sensor memory: fresh (its warm-up ran on a copy), drawn from
        # seed_streams(sc.seed) as the plant process draws it; building another would draw
        # every noise row of the run a second time
        sens = session.sensors.mem
        asm = assembly_memory(assembly_config(sc), output_matrix() @ x0)
        cmem = core_memory(core)
        ref = ReferenceSchedule([r.as_row() for r in sc.reference]).table
        tick_us = session.tick_us
        af = sc.airframe
        lo, hi = (-np.inf, np.inf) if af.ignore_saturation else (0.0, 1.0)
        t_us = np.zeros(n, dtype=np.int64)
        codes = np.zeros((n, 4), dtype=np.int64)
        pos = np.zeros((n, 6))                            # x, y, z, psi, theta, phi
        refs = np.zeros((n, 4))
        rejected = np.zeros(len(REJECT_REASONS), dtype=np.int64)
        flags = np.zeros(3, dtype=np.int64)
        err = loop_kernel.run(n, tick_us, steps, bool(dist.enabled), int(dist.every), st, prm,
                              rows, ctl, sens, asm, cmem, ref, len(sc.faults), lo, hi,
                              np.array(session.last_command, dtype=float),
                              t_us, codes, pos, refs, rejected, flags, cycles is not None,
                              np.zeros(loop_kernel.N_PARTS + 2) if cycles is None else cycles)
        if err != loop_kernel.OK:
            from plant_sim.errors import CommandError
            raise CommandError(f"tick {int(flags[2])}: the core sent a command the plant "
                               "rejects")
        # Codes -> names by table look-up (a Python loop over the ticks would cost several
        # per cent of a run); a tick without a set repeats the previous diagnosis.
        no_set = codes[:, 3] != 0
        t_s = t_us / 1e6                                  # MeasurementSet.t_s
        if no_set.any():
            t_s[no_set] = t_us[no_set] * 1e-6             # the tick's time
            # The row of the last tick with a set (-1 before the first: nominal, nominal).
            last = np.maximum.accumulate(np.where(no_set, -1, np.arange(n)))
            have = last >= 0
            codes[have, :3] = codes[last[have], :3]
            codes[~have, :3] = (STATE_CODES.index("nominal"), -1, 0)
        state_of = np.array(STATE_CODES, dtype=object)
        # code -1 -> None; codes past the units name the isolability groups
        sensor_of = np.array(SENSOR_CODES + tuple(getattr(core, "group_names", ())) + (None,),
                             dtype=object)
        source_of = np.array(source_names(core), dtype=object)
        states = state_of[codes[:, 0]].tolist()
        sensors = sensor_of[codes[:, 1]].tolist()
        sources = source_of[codes[:, 2]].tolist()
        wall = time.perf_counter() - t0
        return LoopResult(
            scenario=sc.name, seed=sc.seed, t_s=t_s, state=states, sensor=sensors,
            source=sources, position=np.ascontiguousarray(pos[:, :4]), reference=refs,
            finite=not flags[0], wall_s=wall, ticks=n, tick_s=tick_us * 1e-6,
            rejected={r: int(v) for r, v in zip(REJECT_REASONS, rejected.tolist()) if v},
            clamped=int(flags[1]),
            tilt=np.arccos(np.clip(np.cos(pos[:, 4]) * np.cos(pos[:, 5]), -1.0, 1.0)),
            ftc_fallbacks=int(cmem.ints[ck.I_FALLBACKS]),
            loss_of_control_s=(None if cmem.fs[ck.F_LOC_T] != cmem.fs[ck.F_LOC_T]
                               else float(cmem.fs[ck.F_LOC_T])))


def run_scenario(scenario: Scenario, gains: Gains, core: Any = None, ftc: bool = True,
                 max_ticks: int | None = None) -> LoopResult:
    """Convenience: :class:`InProcessLoop` ``(scenario, gains, core, ftc).run(max_ticks)``."""
    return InProcessLoop(scenario, gains, core, ftc).run(max_ticks)


# --------------------------------------------------------------------------- CLI
def build_parser(prog: str = "python -m tools.inprocess") -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog=prog,
        description="Run a scenario through the plant and the companion core in one process "
                    "(one compiled loop, no sockets); print the diagnosis changes and the "
                    "speed.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--gains", type=Path, default=Path("gains/paper.json"),
                    help="gains file of python -m design")
    ap.add_argument("--scenario", default="paper", help="built-in name or TOML file")
    ap.add_argument("--duration-s", type=float, default=None, help="override duration (s)")
    ap.add_argument("--seed", type=int, default=None, help="override the seed")
    ap.add_argument("--ftc", choices=("on", "off"), default="on", help="fault-tolerant control")
    ap.add_argument("--detector", choices=DETECTORS, default="gos",
                    help="fault detector (companion.detectors, docs/detectors.md)")
    ap.add_argument("--threshold-scale", type=float, default=1.0,
                    help="multiplies every alarm threshold of the detector")
    ap.add_argument("--repeat", type=int, default=1,
                    help="runs; the fastest counts (the loop is loaded, or compiled, by a "
                         "short run before them)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--log-level", default="WARNING", help="logging level")
    return ap


def main(argv: Sequence[str] | None = None, prog: str = "python -m tools.inprocess") -> int:
    args = build_parser(prog).parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from tools import metrics

    sc = load_scenario(args.scenario).with_overrides(duration_s=args.duration_s, seed=args.seed)
    gains = load_gains(args.gains)
    factory = CoreFactory(gains, args.detector, args.threshold_scale)
    x0 = np.asarray(sc.initial_estimate, dtype=float)
    ftc = args.ftc == "on"
    # Load (or compile) the loop outside the timed runs, as tools.bench does.
    InProcessLoop(sc, gains, factory(x0, ftc)).run(max_ticks=10)
    runs = [InProcessLoop(sc, gains, factory(x0, ftc)).run()
            for _ in range(max(args.repeat, 1))]
    res = min(runs, key=lambda r: r.wall_s)
    changes = metrics.changes_from_samples(res.t_s, res.state, res.sensor)
    out = {"scenario": sc.name, "seed": sc.seed, "detector": args.detector,
           "ticks": res.ticks, "sim_s": res.sim_s,
           "wall_s": [round(r.wall_s, 4) for r in runs], "x_real_time": round(res.speed, 2),
           "estimates_finite": res.finite, "rejected": res.rejected,
           "motor_commands_clamped": res.clamped, "max_tilt_deg": round(res.max_tilt_deg, 2),
           "ftc_fallbacks": res.ftc_fallbacks, "loss_of_control_s": res.loss_of_control_s,
           "changes": [[round(c.t_s, 3), c.state, c.sensor] for c in changes]}
    if args.json:
        print(json.dumps(out))
    else:
        for c in changes:
            print(f"{c.t_s:8.3f} s  {c.state:<15} {c.sensor or ''}")
        print(f"{res.ticks} ticks, {res.sim_s:.2f} s simulated in {res.wall_s:.3f} s wall "
              f"(fastest of {len(runs)}; {res.speed:.1f}x real time); rejected "
              f"{res.rejected or 'none'}; clamped commands {res.clamped}; max tilt "
              f"{res.max_tilt_deg:.1f} deg; FTC fall-backs {res.ftc_fallbacks}; loss of "
              f"control {res.loss_of_control_s if res.loss_of_control_s is not None else 'no'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
