"""The closed loop in one process: :class:`plant_sim.session.PlantSession` + the companion core.

No sockets, no clocks in the loop, deterministic for a scenario and seed.  Per control tick::

    sset = session.tick()                                     # plant_sim: physics + sensors
    bytes = pack(HEARTBEAT?, LOCAL_POSITION_NED, ATTITUDE,    # what plant_sim.link.send_set
                 HIGHRES_IMU, SYSTEM_TIME)                    #   puts in one datagram
    ms = companion.link.Decoder.feed_sets(bytes, assembler)   # the companion's receive path:
                                                              #   CRC, validation, NED/FRD ->
                                                              #   ENU/FLU (as feed + ingest)
    r = companion.app.Core.step(t, y, valid, ref, invalid)    # bank + decision + FTC + tracker
    cmd = HIL_ACTUATOR_CONTROLS packed and parsed back        # (wire mode)
    session.apply(cmd)                                        # plant_sim validates, integrates
    core.propagate(r.du)

**Wire mode** (``wire=True``, the default) runs exactly the code paths of the two-process
rig on the companion side (encode, parse, CRC, assembly) and the command's encode/parse
on the way back, so a run here gives bit-for-bit the same measurement sets, diagnoses and
commands as ``python -m plant_sim`` + ``python -m companion`` in lockstep with the same
scenario and gains (``tests/test_bench_inprocess.py`` checks it against real processes).
``wire=False`` hands the *packed* pymavlink message objects straight to the assembler and
the command tuple straight to the plant: the byte parser (the decoder) is skipped, nothing
else; validation, conversion and assembly are the companion's own.  The values then keep
float64 precision instead of the wire's float32, so the two modes agree to about 1e-6,
not bit for bit.

What is *not* here: Zenoh publishing, ``companion.csv`` logging, STATUSTEXT, wall-clock link
supervision (no link can be lost in process).  The reference comes from the scenario's
schedule (``companion.app.ReferenceSchedule``), the initial estimate from
``initial.estimate`` and the barometer home from ``site.home_alt_m``, as
``python -m companion --scenario`` does.

``python -m tools.inprocess --gains GAINS --scenario paper [--engine compiled]`` runs one
scenario and prints the diagnosis changes and the speed (simulated seconds per wall second);
``--engine compiled`` runs it through :mod:`tools.fastloop` (``python -m tools.fastloop``
is the same command with that default).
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

from companion.app import Core, ReferenceSchedule
from companion.assembly import Assembler, AssemblyConfig, RejectCounters
from companion.link import Decoder, new_mavlink
from design.conventions import IZ
from design.gains import Gains
from design.gains import load as load_gains
from design.measurements import output_matrix
from shared.mavlink_wire import FRAME_HIL_ACTUATOR_CONTROLS, fast_parse
from plant_sim.link import encode_set, set_frames
from shared.scenario import Scenario, load_scenario
from plant_sim.session import PlantSession

log = logging.getLogger(__name__)

#: HIL_ACTUATOR_CONTROLS.flags bit 0: lockstep (what the companion sets in lockstep).
_FLAG_LOCKSTEP = 1
_PLANT_SYSID, _PLANT_COMPID = 1, 1


# --------------------------------------------------------------------------- results
@dataclass
class LoopResult:
    """What one in-process run produced (one entry per answered tick; times sim time).

    ``t_s`` (N,) s; ``state`` / ``sensor`` / ``source`` per step (the published diagnosis
    state, its sensor or None, the observer feeding the tracker); ``position`` (N, 4) true
    x, y, z (m, ENU) and psi (rad) at t_k; ``reference`` (N, 4) the same order;
    ``compute_us`` (N,) wall time of ``Core.step`` + ``Core.propagate`` per step (us);
    ``compute_cpu_us`` (N,) the same in thread CPU time (us; excludes preemption by other
    processes, which on a loaded machine adds whole scheduler slices of ~4 ms to the wall
    figure);
    ``finite`` False if any estimate fed to the tracker was non-finite; ``wall_s`` wall time
    of the loop (s); ``rejected`` the companion's rejection counters (non-zero reasons).
    """

    scenario: str
    seed: int
    t_s: np.ndarray
    state: list[str]
    sensor: list[str | None]
    source: list[str]
    position: np.ndarray
    reference: np.ndarray
    compute_us: np.ndarray
    compute_cpu_us: np.ndarray
    finite: bool
    wall_s: float
    ticks: int
    tick_s: float
    rejected: dict[str, int] = field(default_factory=dict)
    clamped: int = 0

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
    """Builds a fresh :class:`companion.app.Core` per run, calibrating the decision once.

    The companion calibrates its thresholds at start-up (about 1 s); a Monte Carlo worker
    runs many scenarios with the same gains, so the calibrated, never-updated
    :class:`companion.decision.FaultDecision` is kept and deep-copied for every run (the
    thresholds are exactly those ``python -m companion`` computes for these gains).
    """

    def __init__(self, gains: Gains) -> None:
        from companion.decision import decision_from_gains

        self.gains = gains
        t0 = time.perf_counter()
        self._decision = decision_from_gains(gains)
        self.calibration_s = time.perf_counter() - t0

    def __call__(self, x0: np.ndarray | None, ftc: bool) -> Core:
        dec = copy.deepcopy(self._decision)
        dec.reset()
        return Core(self.gains, x0, ftc, decision=dec)


# --------------------------------------------------------------------------- the loop
class InProcessLoop:
    """One scenario through the plant session and the companion core (module docstring).

    Parameters
    ----------
    scenario : validated scenario (``Scenario.with_overrides`` for duration/seed).
    gains : loaded gains (``design.gains.load``).
    core : a fresh core (``CoreFactory``); built (with calibration) when None.
    ftc : fault-tolerant control on/off (when ``core`` is built here).
    wire : True: encode to MAVLink bytes and parse them with the companion's decoder (and
        the command back); False: packed messages handed over directly (no byte parser).
    record : keep per-step records (diagnosis, true position, reference); False keeps only
        the diagnosis change points' inputs (state/sensor per step are still kept).
    """

    def __init__(self, scenario: Scenario, gains: Gains, core: Core | None = None,
                 ftc: bool = True, wire: bool = True, record: bool = True) -> None:
        self.scenario = scenario
        self.gains = gains
        self.wire = wire
        self.record = record
        x0 = np.asarray(scenario.initial_estimate, dtype=float)
        self.core = core if core is not None else Core(gains, x0, ftc)
        self.counters = RejectCounters()
        self.assembler = Assembler(assembly_config(scenario), self.counters,
                                   output_matrix() @ x0)
        self.reference = ReferenceSchedule([(r.t_s, r.x_m, r.y_m, r.z_m, r.psi_rad)
                                            for r in scenario.reference])
        self.session = PlantSession(scenario, record=False)
        # The plant's encoder (system 1, component 1) and the companion's decoder.
        self._penc = new_mavlink(None, _PLANT_SYSID, _PLANT_COMPID)
        self._decoder = Decoder(new_mavlink(), self.counters)
        # The companion's encoder (1, 191) and the plant's parser for the command.
        self._cenc = new_mavlink()
        self._pdec = new_mavlink(None, _PLANT_SYSID, _PLANT_COMPID)
        self._hb_every = scenario.rates.period_ticks("heartbeat")
        self._zeros12 = [0.0] * 12

    # ---------------------------------------------------------------- plant -> companion
    def _messages(self, sset: Any) -> list[Any]:
        return tick_messages(self._penc, sset, self._hb_every)

    def _deliver(self, sset: Any) -> list[Any]:
        """Measurement sets the companion assembles from this tick (normally exactly one)."""
        if self.wire:
            # The companion's receive path (companion.link.MavlinkEndpoint.poll_sets): the
            # same sets and counters as Decoder.feed + Assembler.ingest per message.
            return self._decoder.feed_sets(
                b"".join(tick_packets(self._penc, sset, self._hb_every)), self.assembler)
        msgs = self._messages(sset)
        pack_messages(self._penc, msgs)     # sets each message's _msgbuf (wire bytes)
        decoded = [m for m in msgs if getattr(m, "_msgbuf", None) is not None]
        out = []
        ingest = self.assembler.ingest
        for m in decoded:
            out.extend(ingest(m))
        return out

    # ---------------------------------------------------------------- companion -> plant
    def _command(self, t_us: int, motors: np.ndarray) -> list[float] | None:
        m = motors.tolist()
        if not self.wire:
            return m
        # The bytes companion.link.MavlinkEndpoint.send_actuator_controls sends (unsigned),
        # decoded the way plant_sim.link.MavlinkLink._drain decodes them.
        enc = self._cenc
        buf = FRAME_HIL_ACTUATOR_CONTROLS.pack(
            enc.seq, enc.srcSystem, enc.srcComponent,
            (int(t_us), (m[0], m[1], m[2], m[3], *self._zeros12), 0, _FLAG_LOCKSTEP))
        enc.seq = (enc.seq + 1) % 256
        msgs = fast_parse(self._pdec, buf)
        if msgs is None:
            msgs = self._pdec.parse_buffer(buf) or []
        for msg in msgs:
            if msg.get_type() == "HIL_ACTUATOR_CONTROLS" and msg.time_usec == t_us:
                return list(msg.controls[:4])
        return None

    # ---------------------------------------------------------------- run
    def run(self, max_ticks: int | None = None) -> LoopResult:
        """Run to the end of the scenario (or ``max_ticks`` ticks); see :class:`LoopResult`."""
        s, core, ref_at = self.session, self.core, self.reference.at
        n = s.n_ticks if max_ticks is None else min(max_ticks, s.n_ticks)
        t_s = np.empty(n)
        comp = np.empty(n)
        comp_cpu = np.empty(n)
        cpu = time.thread_time_ns
        pos = np.empty((n, 4)) if self.record else np.empty((0, 4))
        refs = np.empty((n, 4)) if self.record else np.empty((0, 4))
        states: list[str] = []
        sensors: list[str | None] = []
        sources: list[str] = []
        finite = True
        perf = time.perf_counter
        k = 0
        t_wall0 = perf()
        while k < n and not s.done:
            sset = s.tick()
            sets = self._deliver(sset)
            cmd = None
            if sets:
                ms = sets[-1]
                ref = ref_at(ms.t_s)
                u0 = cpu()
                c0 = perf()
                r = core.step(ms.t_s, ms.y, ms.valid, ref, ms.invalid_sensors)
                core.propagate(r.du)
                comp[k] = (perf() - c0) * 1e6
                comp_cpu[k] = (cpu() - u0) * 1e-3
                if finite and not np.isfinite(r.xhat_source).all():
                    finite = False
                cmd = self._command(ms.t_us, r.motors)
                t_s[k] = ms.t_s
                states.append(r.state)
                sensors.append(r.sensor)
                sources.append(r.source)
                if self.record:
                    x = s.plant.x
                    pos[k] = (x[0], x[1], x[2], x[3])
                    refs[k] = ref
            else:  # cannot happen with a healthy plant; keep the arrays aligned
                comp[k] = comp_cpu[k] = np.nan
                t_s[k] = sset.t_us * 1e-6
                states.append("nominal" if not states else states[-1])
                sensors.append(sensors[-1] if sensors else None)
                sources.append(sources[-1] if sources else "nominal")
                if self.record:
                    pos[k] = s.plant.x[:4]
                    refs[k] = ref_at(t_s[k])
            s.apply(cmd)
            k += 1
        wall = perf() - t_wall0
        return LoopResult(
            scenario=self.scenario.name, seed=self.scenario.seed, t_s=t_s[:k], state=states,
            sensor=sensors, source=sources, position=pos[:k], reference=refs[:k],
            compute_us=comp[:k], compute_cpu_us=comp_cpu[:k], finite=finite, wall_s=wall, ticks=k,
            tick_s=s.tick_us * 1e-6,
            rejected=self.counters.as_dict(),
            clamped=int(getattr(core, "wire_clamped", 0)))


def run_scenario(scenario: Scenario, gains: Gains, core: Core | None = None, ftc: bool = True,
                 wire: bool = True, record: bool = True,
                 max_ticks: int | None = None) -> LoopResult:
    """Convenience: build an :class:`InProcessLoop` and run it."""
    return InProcessLoop(scenario, gains, core, ftc, wire, record).run(max_ticks)


# --------------------------------------------------------------------------- CLI
#: Engines of the CLI: this module's Python loop, or the compiled one (tools.fastloop).
ENGINES: tuple[str, ...] = ("python", "compiled")


def build_parser(prog: str = "python -m tools.inprocess",
                 engine: str = "python") -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog=prog,
        description="Run a scenario through the plant and the companion core in one process "
                    "(no sockets): the Python loop of tools.inprocess (MAVLink bytes) or the "
                    "compiled engine of tools.fastloop (the same numbers); print the "
                    "diagnosis changes and the speed.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--gains", type=Path, default=Path("gains/paper.json"),
                    help="gains file of python -m design")
    ap.add_argument("--scenario", default="paper", help="built-in name or TOML file")
    ap.add_argument("--duration-s", type=float, default=None, help="override duration (s)")
    ap.add_argument("--seed", type=int, default=None, help="override the seed")
    ap.add_argument("--ftc", choices=("on", "off"), default="on", help="fault-tolerant control")
    ap.add_argument("--engine", choices=ENGINES, default=engine,
                    help="python: this module's loop; compiled: tools.fastloop")
    ap.add_argument("--direct", action="store_true",
                    help="python engine: skip the byte parser (packed messages handed to the "
                         "assembler)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="runs; the fastest counts (the compiled engine is loaded, or "
                         "compiled, by a short run before them)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--log-level", default="WARNING", help="logging level")
    return ap


def main(argv: Sequence[str] | None = None, prog: str = "python -m tools.inprocess",
         engine: str = "python") -> int:
    args = build_parser(prog, engine).parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from tools import metrics

    sc = load_scenario(args.scenario).with_overrides(duration_s=args.duration_s, seed=args.seed)
    gains = load_gains(args.gains)
    factory = CoreFactory(gains)
    x0 = np.asarray(sc.initial_estimate, dtype=float)
    ftc = args.ftc == "on"
    if args.engine == "compiled":
        from tools.fastloop import FastLoop

        # Load (or compile) the compiled loop outside the timed runs, as tools.bench does.
        FastLoop(sc, gains, factory(x0, ftc)).run(max_ticks=10)
    runs = []
    for _ in range(max(args.repeat, 1)):
        if args.engine == "compiled":
            runs.append(FastLoop(sc, gains, factory(x0, ftc)).run())
        else:
            runs.append(run_scenario(sc, gains, factory(x0, ftc), wire=not args.direct))
    res = min(runs, key=lambda r: r.wall_s)
    changes = metrics.changes_from_samples(res.t_s, res.state, res.sensor)
    timed = bool(np.isfinite(res.compute_us).any())    # the compiled loop has no step times
    out = {"scenario": sc.name, "seed": sc.seed, "engine": args.engine, "ticks": res.ticks,
           "sim_s": res.sim_s, "wall_s": [round(r.wall_s, 4) for r in runs],
           "x_real_time": round(res.speed, 2),
           "compute_median_us": float(np.nanmedian(res.compute_us)) if timed else None,
           "compute_p99_us": float(np.nanpercentile(res.compute_us, 99)) if timed else None,
           "estimates_finite": res.finite, "rejected": res.rejected,
           "motor_commands_clamped": res.clamped,
           "changes": [[round(c.t_s, 3), c.state, c.sensor] for c in changes]}
    if args.json:
        print(json.dumps(out))
    else:
        for c in changes:
            print(f"{c.t_s:8.3f} s  {c.state:<15} {c.sensor or ''}")
        step = (f"core step median {out['compute_median_us']:.0f} us, p99 "
                f"{out['compute_p99_us']:.0f} us; " if timed else "")
        print(f"{args.engine} engine: {res.ticks} ticks, {res.sim_s:.2f} s simulated in "
              f"{res.wall_s:.3f} s wall (fastest of {len(runs)}; {res.speed:.1f}x real "
              f"time); {step}rejected {res.rejected or 'none'}; clamped commands "
              f"{res.clamped}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
