"""companion.assembly_kernels: the plant-record entry (assemble_step) and the kernel's pieces.

There is one assembly (the compiled kernel); what is tested here:

* ``assemble_step`` emulates the wire (float32 rounding, messages ``struct`` cannot pack
  dropped).  Against real MAVLink bytes -- the plant's ``tick_packets`` through
  ``companion.link.Decoder.feed_sets`` into the same kernel -- every tick gives the same set
  bit for bit (or none), the same invalid sensors, stamp and counters: real plant sessions
  (the paper scenario and fault scenarios reaching every validation branch; each case
  asserts its branch was reached) and hand-made hostile records and stamps.
* the compiled conversions against :mod:`design.conventions` (1e-12 rad), the memory API,
  a call from an njit loop, same-machine determinism (a run twice, bit for bit).
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from companion.assembly import REJECT_REASONS, Assembler, AssemblyConfig, RejectCounters
from companion.assembly_kernels import (N_WHERE, SENSORS, _heading, _psi_from_yaw, assemble,
                                        assemble_step, assembly_memory, invalid_sensor_names)
from companion.link import Decoder, new_mavlink
from design.conventions import IZ, attitude_ned_to_enu, heading_from_mag, wrap_pi
from design.measurements import CHANNEL_NAMES, N_CHANNEL, output_matrix
from plant_sim.physics import hover_command
from plant_sim.sensors import SensorSet
from plant_sim.session import PlantSession
from plant_sim.testing import scenario_text
from shared.channels import MESSAGES
from shared.records import (N_REC, REC_ATT, REC_IMU, REC_LPN, Attitude, HighresImu,
                            LocalPositionNed)
from shared.scenario import Scenario, load_scenario, parse_scenario
from tools.inprocess import tick_packets

_F32_MAX = float(np.finfo(np.float32).max)
_F32_EDGE = _F32_MAX + 2.0 ** 103          # half an ulp above FLT_MAX: rounds to inf
_RECORDS = ((REC_LPN, LocalPositionNed), (REC_ATT, Attitude), (REC_IMU, HighresImu))


def rec_of(sset: Any) -> tuple[np.ndarray, np.ndarray, int]:
    """(rec, due, fields_updated) of a SensorSet: the packed layout of shared.records."""
    rec = np.zeros(N_REC)
    due = np.zeros(len(MESSAGES), dtype=np.bool_)
    for (start, _), name in zip(_RECORDS, MESSAGES):
        r = getattr(sset, name)
        if r is not None:
            due[MESSAGES.index(name)] = True
            floats = r[1:-1] if name == "highres_imu" else r[1:]
            rec[start:start + len(floats)] = floats
    imu = sset.highres_imu
    return rec, due, (imu.fields_updated if imu is not None else 0)


class Wire:
    """Real bytes (plant packets -> Decoder.feed_sets) and the record entry side by side."""

    def __init__(self, acfg: AssemblyConfig, y_init: np.ndarray, hb_every: int = 250) -> None:
        self.counters = RejectCounters()
        self.asm = Assembler(acfg, self.counters, y_init)
        self.penc = new_mavlink(None, acfg.plant_sysid, acfg.plant_compid)
        self.dec = Decoder(new_mavlink(), self.counters)
        self.hb_every = hb_every
        self.mem = assembly_memory(acfg, y_init)
        self.y = np.zeros(N_CHANNEL)
        self.valid = np.zeros(N_CHANNEL, dtype=np.bool_)
        self.rejected = np.zeros(len(REJECT_REASONS), dtype=np.int64)
        self.seen: Counter = Counter()         # what the run exercised (for the cases' checks)

    def tick(self, sset: Any) -> None:
        accepted = dict(self.asm.accepted)
        sets = self.dec.feed_sets(b"".join(tick_packets(self.penc, sset, self.hb_every)),
                                  self.asm)
        rec, due, upd = rec_of(sset)
        mask = assemble_step(sset.t_us, rec, due, upd, self.mem, self.y, self.valid,
                             self.rejected)
        where = f"tick {sset.tick} t_us {sset.t_us}"
        assert self.rejected.tolist() == self.counters.reasons.tolist(), where
        assert np.array_equal(self.mem.detail, self.counters.detail), where
        if not sets:
            assert mask == -1, where
            self.seen["no_set"] += 1
            return
        ms = sets[-1]
        assert mask >= 0, where
        assert self.y.tobytes() == ms.y.tobytes(), (where, self.y - ms.y)
        assert np.array_equal(self.valid, ms.valid), (where, self.valid, ms.valid)
        assert invalid_sensor_names(mask) == ms.invalid_sensors, where
        assert int(self.mem.set_t_us[0]) == ms.t_us, where
        self.seen["sets"] += 1
        self.seen.update(f"invalid:{s}" for s in ms.invalid_sensors)
        self.seen.update(f"not_valid:{c}" for c, v in zip(CHANNEL_NAMES, ms.valid) if not v)
        self.seen.update(f"missing:{n}" for n in MESSAGES if getattr(sset, n) is None)
        # A due message the assembler did not take: not packable (or refused by its stamp).
        self.seen.update(f"refused:{n}" for n in MESSAGES if getattr(sset, n) is not None
                         and self.asm.accepted.get(n.upper(), 0) == accepted.get(n.upper(), 0))


def loop_config(sc: Scenario, **changes: Any) -> tuple[AssemblyConfig, np.ndarray]:
    """The assembler config and y_init the companion builds for ``sc`` (plus ``changes``)."""
    x0 = np.asarray(sc.initial_estimate, dtype=float)
    acfg = AssemblyConfig(plant_sysid=1, plant_compid=1, home_alt_m=float(sc.home_alt_m),
                          z_init_m=float(x0[IZ]),
                          earth_field_enu_g=tuple(sc.earth_field_enu_gauss))
    return dataclasses.replace(acfg, **changes), output_matrix() @ x0


def run_wire(sc: Scenario, **changes: Any) -> Counter:
    """Fly ``sc`` at hover through both entries, comparing every tick; what it exercised."""
    acfg, y0 = loop_config(sc, **changes)
    w = Wire(acfg, y0, sc.rates.period_ticks("heartbeat"))
    s = PlantSession(sc, record=False)
    hover = hover_command(sc.airframe)
    while not s.done:
        w.tick(s.tick())
        s.apply(hover)
    w.seen.update({f"reject:{r}": n for r, n in w.counters.by_reason.items() if n})
    return w.seen


# --------------------------------------------------------------------------- paper scenario
def paper_short() -> Scenario:
    """The paper scenario shortened to 2 s, its fault windows (20-25 s sinusoid on y, z
    step from 45 s) moved to 0.5-1.0 s and 1.5 s so they act."""
    sc = load_scenario("paper").with_overrides(duration_s=2.0)
    moved = {20.0: (0.5, 1.0), 45.0: (1.5, None)}
    faults = tuple(dataclasses.replace(f, start_s=moved[f.start_s][0], end_s=moved[f.start_s][1])
                   for f in sc.faults)
    return dataclasses.replace(sc, faults=faults)


def test_paper_scenario_record_entry_matches_the_wire() -> None:
    sc = paper_short()
    assert all(f.start_s < sc.duration_s for f in sc.faults)
    seen = run_wire(sc)
    assert seen["sets"] == round(sc.duration_s * sc.rates.control)
    assert seen["no_set"] == 0


# --------------------------------------------------------------------------- fault scenarios
STATE = "[0.3, -0.4, 2.0, 0.7, 0.05, -0.04, 0.2, -0.1, 0.1, 0.02, -0.03, 0.04]"


def fault(sensor: str, kind: str, params: str = "", start: float = 0.2,
          end: float | None = 0.5) -> str:
    return (f'[[fault]]\nsensor = "{sensor}"\nkind = "{kind}"\nstart_s = {start}\n'
            + (f"end_s = {end}\n" if end is not None else "") + params)


def rates(**hz: int) -> str:
    return "[rates]\n" + "".join(f"{k} = {v}\n" for k, v in hz.items())


def has(*keys: str) -> Callable[[Counter], bool]:
    """The run reached every one of ``keys`` (Wire.seen / reject:<reason>)."""
    return lambda seen: all(seen[k] > 0 for k in keys)


# (id, scenario extra TOML, AssemblyConfig changes, what the run must have exercised)
CASES: list[tuple[str, str, dict, Callable[[Counter], bool]]] = [
    ("garbage-gyro-position", fault("gyro_x", "garbage", "low = -100.0\nhigh = 100.0\n")
     + fault("x", "garbage", "low = -2e4\nhigh = 2e4\n"), {},
     has("reject:out_of_range", "not_valid:p", "not_valid:x")),
    ("garbage-euler-mag-baro", fault("euler", "garbage", "low = -10.0\nhigh = 10.0\n")
     + fault("mag_y", "garbage", "low = -50.0\nhigh = 50.0\n")
     + fault("z_baro", "garbage", "low = -3000.0\nhigh = 30000.0\n"), {},
     has("reject:out_of_range", "not_valid:theta", "not_valid:psi_mag", "not_valid:z_baro")),
    ("scale-overflow", fault("x", "scale", "factor = 1e300\n")
     + fault("gyro", "scale", "factor = 1e300\n", start=0.6, end=0.8), {},
     has("refused:local_position_ned", "refused:highres_imu", "not_valid:u")),
    ("scale-beyond-limits", fault("u", "scale", "factor = 1e6\n")
     + fault("theta", "scale", "factor = 1e30\n") + fault("mag", "scale", "factor = 1e3\n")
     + fault("pressure", "scale", "factor = 3.0\n"), {},
     has("reject:out_of_range", "not_valid:u", "not_valid:theta", "not_valid:psi_mag",
         "not_valid:z_baro")),
    ("dropout-fields", fault("x", "dropout") + fault("psi", "dropout", start=0.15), {},
     has("reject:non_finite", "not_valid:x", "not_valid:psi", "invalid:psi")),
    ("timeout-position-mag", fault("local_position_ned", "dropout", end=0.6)
     + fault("mag", "dropout", start=0.3, end=0.9), {},
     has("invalid:x", "invalid:velocity", "invalid:mag", "missing:local_position_ned")),
    ("slow-rates", rates(mag=25, baro=10), {}, has("not_valid:psi_mag", "not_valid:z_baro")),
    ("ignore-fields-updated", rates(mag=25, baro=10), {"respect_fields_updated": False},
     lambda seen: seen["not_valid:z_baro"] == 0 and seen["sets"] > 0),
    ("home-zero-at-start", "[site]\nhome_alt_m = 480.0\n", {"home_alt_m": None, "z_init_m": 2.0},
     lambda seen: seen["not_valid:z_baro"] == 0),
    ("attitude-too-old-for-mag", rates(attitude=10), {},
     has("missing:attitude", "not_valid:psi_mag")),
]


@pytest.mark.parametrize("name,extra,changes,check", CASES, ids=[c[0] for c in CASES])
def test_fault_scenarios_record_entry_matches_the_wire(name: str, extra: str, changes: dict,
                                                       check: Callable[[Counter], bool]) -> None:
    sc = parse_scenario(scenario_text(extra=extra, duration_s=1.0, state=STATE))
    seen = run_wire(sc, **changes)
    assert seen["sets"] == 250
    assert check(seen), dict(seen)


# --------------------------------------------------------------------------- hostile input
HOSTILE = (math.nan, math.inf, -math.inf, 1e30, -1e30, 1e39, -1e300, _F32_MAX, -_F32_EDGE,
           _F32_EDGE, float(np.nextafter(_F32_EDGE, 0.0)), 0.0, -0.0, 1e-40, 5e-46, 3.2, -17.0,
           1.0e4, 100.0000001, 20000.0, -1000.0, 0.01)


def sensor_set(tick: int, t_us: int, rec: np.ndarray, due: Any, upd: int) -> SensorSet:
    """A SensorSet carrying ``rec`` (the plant's record types; messages not due are None)."""
    recs = []
    for (start, rtype), name in zip(_RECORDS, MESSAGES):
        n = len(rtype._fields) - (2 if rtype is HighresImu else 1)
        vals = [float(v) for v in rec[start:start + n]]
        if not due[MESSAGES.index(name)]:
            recs.append(None)
        elif rtype is HighresImu:
            recs.append(rtype(t_us, *vals, upd))
        else:
            recs.append(rtype(t_us // 1000, *vals))
    return SensorSet(tick, t_us, *recs, [], [], [])


def healthy_rec(sc: Scenario) -> tuple[np.ndarray, int]:
    """A real record (tick 1 of a noisy hover) to mutate one field at a time."""
    s = PlantSession(sc, record=False)
    s.tick()
    s.apply(hover_command(sc.airframe))
    rec, _, upd = rec_of(s.tick())
    return rec, upd


def test_hostile_values_in_every_field() -> None:
    sc = parse_scenario(scenario_text(duration_s=1.0, state=STATE))
    base, upd = healthy_rec(sc)
    acfg, y0 = loop_config(sc, home_alt_m=None)
    w = Wire(acfg, y0)
    due = np.ones(len(MESSAGES), dtype=np.bool_)
    k = 0
    for i in range(N_REC):
        for v in HOSTILE:
            rec = base.copy()
            rec[i] = v
            k += 1
            w.tick(sensor_set(k, k * 4000, rec, due, upd))
    assert w.seen["sets"] == k
    assert all(w.seen[f"refused:{n}"] > 0 for n in MESSAGES)
    for reason in ("non_finite", "out_of_range"):
        assert w.counters.by_reason[reason] > 0


def test_hostile_time_stamps() -> None:
    """Repeats, sub-ms steps, steps back, a jump past max_forward_jump_s, times that cannot
    be packed, fields_updated past uint16: every stamp reason and the no-set case."""
    sc = parse_scenario(scenario_text(duration_s=1.0, state=STATE))
    base, upd = healthy_rec(sc)
    acfg, y0 = loop_config(sc)
    w = Wire(acfg, y0)
    due = np.ones(len(MESSAGES), dtype=np.bool_)
    only_imu = np.array([n == "highres_imu" for n in MESSAGES])
    no_imu = ~only_imu
    plan = [(4000, due, upd), (8000, due, upd),
            (8000, due, upd),                      # repeated tick: duplicate
            (8500, due, upd),                      # same ms key: stale
            (6000, due, upd),                      # step back: backwards
            (12000, only_imu, upd), (12000, no_imu, upd),
            (16000, due, 70000), (16000, due, -1),  # fields_updated not uint16: IMU dropped
            (20000, due, upd),
            (20000 + 11_000_000, due, upd),        # past max_forward_jump_s: out_of_range
            (24000, due, upd),
            (-4000, due, upd),                     # cannot be packed: nothing sent
            (2 ** 32 * 1000 + 8000, due, upd),     # past uint32 ms: only the IMU is sent,
            (28000, no_imu, upd), (28500, only_imu, upd), (32000, due, upd),   # out_of_range
            (36999, due, upd), (37000, due, upd), (40000, only_imu, upd), (44000, due, upd)]
    for k, (t_us, d, u) in enumerate(plan):
        w.tick(sensor_set(k + 1, t_us, base, d, u))
    for reason in ("duplicate", "backwards", "stale", "out_of_range"):
        assert w.counters.by_reason[reason] > 0, reason
    assert w.counters.by_detail["HIGHRES_IMU.time:out_of_range"] == 2
    assert w.seen["no_set"] > 0 and w.seen["sets"] > 0


# --------------------------------------------------------------------------- pieces and API
def test_kernel_conversions_match_conventions() -> None:
    """The compiled psi and heading formulas against design.conventions' (to 1e-12 rad,
    compared modulo 2 pi: both wrap into [-pi, pi))."""
    rng = np.random.default_rng(3)
    yaws = np.concatenate([rng.uniform(-4.0, 4.0, 500),
                           [0.0, -0.0, math.pi, -math.pi, math.pi / 2, -math.pi / 2, 1e-17]])
    for yaw in yaws:
        got, want = _psi_from_yaw(float(yaw)), attitude_ned_to_enu(0.0, 0.0, float(yaw))[0]
        assert abs(wrap_pi(got - want)) <= 1e-12 and -math.pi <= got < math.pi, (yaw, got)
    field = (0.01, 0.2, -0.43)
    beta = math.atan2(field[1], field[0])
    for m, th, ph in zip(rng.normal(0, 0.3, (500, 3)), rng.uniform(-1.5, 1.5, 500),
                         rng.uniform(-3.1, 3.1, 500)):
        got, want = _heading(m[0], m[1], m[2], th, ph, beta), heading_from_mag(m, th, ph, field)
        assert abs(wrap_pi(got - want)) <= 1e-12 and -math.pi <= got < math.pi, (m, got)


def test_api_memory_and_convenience() -> None:
    sc = parse_scenario(scenario_text(duration_s=1.0, state=STATE))
    acfg, y0 = loop_config(sc)
    mem = assembly_memory(acfg, y0)
    for a in mem:
        assert isinstance(a, np.ndarray) and a.flags.c_contiguous
        assert a.dtype in (np.float64, np.int64, np.bool_)
    assert mem.set_t_us[0] == -1 and mem.detail.shape == (N_WHERE, len(REJECT_REASONS))
    rec, upd = healthy_rec(sc)
    y, valid, mask, rejected = assemble(mem, 4000, rec, np.ones(3, dtype=bool), upd)
    assert valid.all() and mask == 0 and not rejected.any() and mem.set_t_us[0] == 4000
    assert y.shape == (N_CHANNEL,) and np.isfinite(y).all()
    with pytest.raises(ValueError):
        assembly_memory(acfg, np.full(N_CHANNEL, np.nan))
    with pytest.raises(ValueError):
        assembly_memory(acfg, y0, np.zeros((2, 2), dtype=np.int64))
    assert invalid_sensor_names((1 << len(SENSORS)) - 1) == SENSORS
    assert invalid_sensor_names(-1) == ()


def test_callable_from_an_njit_loop() -> None:
    """What tools/loop_kernel does: assemble_step inside a compiled loop, same results."""
    from numba import njit

    @njit
    def run(t0: int, recs: np.ndarray, due: np.ndarray, upd: int, mem: Any,
            y: np.ndarray, valid: np.ndarray, rejected: np.ndarray) -> np.ndarray:
        masks = np.empty(recs.shape[0], dtype=np.int64)
        for k in range(recs.shape[0]):
            masks[k] = assemble_step(t0 + 4000 * k, recs[k], due, upd, mem, y, valid, rejected)
        return masks

    sc = parse_scenario(scenario_text(duration_s=1.0, state=STATE))
    base, upd = healthy_rec(sc)
    recs = np.tile(base, (3, 1))
    recs[1, REC_LPN] = np.nan
    acfg, y0 = loop_config(sc)
    due = np.ones(len(MESSAGES), dtype=np.bool_)
    mem_a, mem_b = assembly_memory(acfg, y0), assembly_memory(acfg, y0)
    y, valid = np.zeros(N_CHANNEL), np.zeros(N_CHANNEL, dtype=np.bool_)
    rejected = np.zeros(len(REJECT_REASONS), dtype=np.int64)
    masks = run(4000, recs, due, upd, mem_a, y, valid, rejected)
    for k in range(3):
        yb, vb, mb, _ = assemble(mem_b, 4000 + 4000 * k, recs[k], due, upd)
    assert masks.tolist() == [0, 0, 0] and mb == 0
    assert np.array_equal(y.view(np.int64), yb.view(np.int64)) and np.array_equal(valid, vb)
    assert rejected[REJECT_REASONS.index("non_finite")] == 1


def test_same_run_twice_is_bit_identical() -> None:
    """Determinism: a fuzzed record stream twice through fresh memories, every output
    (y bits, valid, mask, stamp, counters, detail, whole memory) equal."""
    sc = parse_scenario(scenario_text(duration_s=1.0, state=STATE))
    base, _ = healthy_rec(sc)
    acfg, y0 = loop_config(sc, home_alt_m=None)
    hostile = np.array(HOSTILE)

    def once() -> tuple:
        rng = np.random.default_rng(7)
        mem = assembly_memory(acfg, y0)
        outs = []
        for k in range(1, 600):
            rec = base.copy()
            pick = rng.random(N_REC)
            rec[pick < 0.05] = rng.choice(hostile, N_REC)[pick < 0.05]
            due = rng.random(len(MESSAGES)) < 0.85
            upd = int(rng.integers(0, 0x2000)) if rng.random() < 0.5 else 0x1FFF
            y, valid, mask, rej = assemble(mem, k * 4000, rec, due, upd)
            outs.append((y.tobytes(), valid.tobytes(), mask, int(mem.set_t_us[0]),
                         rej.tobytes()))
        return outs, tuple(a.tobytes() for a in mem)

    first, second = once(), once()
    assert first == second
    assert sum(o[2] >= 0 for o in first[0]) > 500
