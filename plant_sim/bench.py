"""Plant throughput without sockets: ``python -m plant_sim.bench --scenario paper``.

Runs a scenario in process with a constant hover command, optionally including the MAVLink
encoding/decoding the link does per tick (packing the set, parsing one command), and
prints ticks per second and the real-time factor.  This is the plant's share of a lockstep
run; the peer's time and the UDP round trip come on top.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Sequence

from plant_sim import kernels  # first: its import (numba + compiled kernels) is timed there

from plant_sim.link import _valid_motors, encode_set, mavlink2
from plant_sim.physics import hover_command
from shared.scenario import load_scenario
from plant_sim.session import PlantSession


class _Sink:
    def write(self, _b: bytes) -> None:
        pass


def bench(scenario: str, duration_s: float | None, with_mavlink: bool, record: bool) -> dict[str, float]:
    """Run and time one scenario; returns ticks, seconds, ticks/s, real-time factor."""
    sc = load_scenario(scenario).with_overrides(duration_s)
    s = PlantSession(sc, record=record)
    h = hover_command(sc.airframe)
    plant_mav = mavlink2.MAVLink(_Sink(), 1, 1)
    peer_mav = mavlink2.MAVLink(_Sink(), 1, 191)
    # Per-call stamps of tick() (sensors) and apply() (command + physics): ns each, median
    # reported (the perf_counter_ns pair adds about 0.1 us to each).
    ns = time.perf_counter_ns
    t_tick, t_apply = [], []
    t0, c0 = time.perf_counter(), time.process_time()
    while not s.done:
        a = ns()
        sset = s.tick()
        b = ns()
        t_tick.append(b - a)
        if with_mavlink:
            b"".join(m.pack(plant_mav) for m in encode_set(plant_mav, sset))
            pkt = peer_mav.hil_actuator_controls_encode(sset.t_us, list(h) + [0.0] * 12, 0, 1).pack(peer_mav)
            cmd = _valid_motors(plant_mav.parse_buffer(pkt)[0].controls, s)
        else:
            cmd = h
        a = ns()
        s.apply(cmd)
        t_apply.append(ns() - a)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"ticks": s.k, "seconds": dt, "ticks_per_s": s.k / dt,
            "real_time_factor": s.k * sc.rates.tick_us * 1e-6 / dt, "us_per_tick": dt / s.k * 1e6,
            "cpu_us_per_tick": cpu / s.k * 1e6,
            "tick_median_us": statistics.median(t_tick) * 1e-3,
            "apply_median_us": statistics.median(t_apply) * 1e-3,
            "kernels_load_s": kernels.load_time_s()}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m plant_sim.bench", description=__doc__.split("\n")[0])
    p.add_argument("--scenario", default="paper")
    p.add_argument("--duration-s", type=float)
    p.add_argument("--no-mavlink", action="store_true", help="physics + sensors only")
    p.add_argument("--no-record", action="store_true", help="skip the ground-truth table")
    a = p.parse_args(argv)
    r = bench(a.scenario, a.duration_s, not a.no_mavlink, not a.no_record)
    # CPU time as well as wall time: on a shared machine the wall clock says more about the
    # neighbours than about the plant.
    print(f"{a.scenario}: {r['ticks']} ticks in {r['seconds']:.2f} s: {r['us_per_tick']:.0f} us/tick "
          f"wall, {r['cpu_us_per_tick']:.0f} us/tick CPU, "
          f"{r['ticks_per_s']:.0f} ticks/s, {r['real_time_factor']:.1f}x real time")
    print(f"  median per tick: PlantSession.tick (sensors) {r['tick_median_us']:.1f} us, "
          f"PlantSession.apply (command + physics) {r['apply_median_us']:.1f} us; "
          f"compiled kernels loaded in {r['kernels_load_s']:.2f} s")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
