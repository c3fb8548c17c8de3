"""companion.assembly_kernels.assemble_step against the reference path.

Reference (what ``tools.inprocess.InProcessLoop._deliver`` does in wire mode): the plant's
``tick_packets`` -> ``companion.link.Decoder.feed`` -> ``Assembler.ingest``.  Per tick the
kernel must give the same discrete outcome -- a set or none, valid, invalid_sensors, set
t_us, the cumulative rejection counts by reason -- and y within ``REL`` = 1e-12 relative
to ``max(|y|, 1)`` (two implementations of the unit and frame conversions; they agree to
the last bit in practice).  Bit equality only for the same kernel called twice.  Inputs:
real plant sessions (the paper scenario and fault scenarios that reach every validation
branch; each case also asserts that its branch was reached) and hand-made hostile records
and time stamps.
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
from companion.assembly_kernels import (
    SENSORS,
    _heading,
    _psi_from_yaw,
    assemble,
    assemble_step,
    assembly_memory,
    invalid_sensor_names,
)
from companion.link import Decoder, new_mavlink
from design.conventions import IZ, attitude_ned_to_enu, heading_from_mag, wrap_pi
from design.measurements import CHANNEL_NAMES, N_CHANNEL, output_matrix
from shared.channels import MESSAGES
from plant_sim.physics import hover_command
from shared.scenario import Scenario, load_scenario, parse_scenario
from plant_sim.sensors import SensorSet
from shared.records import N_REC, REC_ATT, REC_IMU, REC_LPN, Attitude, HighresImu, LocalPositionNed
from plant_sim.session import PlantSession
from plant_sim.testing import scenario_text
from tools.inprocess import tick_packets

_F32_MAX = float(np.finfo(np.float32).max)
_F32_EDGE = _F32_MAX + 2.0 ** 103          # half an ulp above FLT_MAX: rounds to inf
_RECORDS = ((REC_LPN, LocalPositionNed), (REC_ATT, Attitude), (REC_IMU, HighresImu))
#: Agreement of y between the two paths (module docstring).
REL = 1e-12


# --------------------------------------------------------------------------- the two paths
def rec_of(sset: Any) -> tuple[np.ndarray, np.ndarray, int]:
    """(rec, due, fields_updated) of a SensorSet: the packed layout of plant_sim.sensors."""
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


class Twin:
    """The reference path and the kernel side by side; :meth:`tick` compares one tick."""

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
        sets = []
        for m in self.dec.feed(b"".join(tick_packets(self.penc, sset, self.hb_every))):
            sets.extend(self.asm.ingest(m))
        rec, due, upd = rec_of(sset)
        mask = assemble_step(sset.t_us, rec, due, upd, self.mem, self.y, self.valid,
                             self.rejected)
        where = f"tick {sset.tick} t_us {sset.t_us}"
        assert self.rejected.tolist() == [self.counters.by_reason[r] for r in REJECT_REASONS], \
            where
        if not sets:
            assert mask == -1, where
            self.seen["no_set"] += 1
            return
        ms = sets[-1]
        assert mask >= 0, where
        assert np.array_equal(np.isnan(self.y), np.isnan(ms.y)), where
        assert np.all(np.abs(self.y - ms.y) <= REL * np.maximum(np.abs(ms.y), 1.0)), \
            (where, self.y - ms.y)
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
    """The assembler config and y_init InProcessLoop builds for ``sc`` (plus ``changes``)."""
    x0 = np.asarray(sc.initial_estimate, dtype=float)
    acfg = AssemblyConfig(plant_sysid=1, plant_compid=1, home_alt_m=float(sc.home_alt_m),
                          z_init_m=float(x0[IZ]),
                          earth_field_enu_g=tuple(sc.earth_field_enu_gauss))
    return dataclasses.replace(acfg, **changes), output_matrix() @ x0


def run_twin(sc: Scenario, **changes: Any) -> Counter:
    """Fly ``sc`` at hover through both paths, comparing every tick; what it exercised."""
    acfg, y0 = loop_config(sc, **changes)
    twin = Twin(acfg, y0, sc.rates.period_ticks("heartbeat"))
    s = PlantSession(sc, record=False)
    hover = hover_command(sc.airframe)
    while not s.done:
        twin.tick(s.tick())
        s.apply(hover)
    twin.seen.update({f"reject:{r}": n for r, n in twin.counters.by_reason.items() if n})
    return twin.seen


# --------------------------------------------------------------------------- paper scenario
def paper_short(noise: bool) -> Scenario:
    """The paper scenario shortened to 2 s, its fault windows (20-25 s sinusoid on y, z
    step from 45 s) moved to 0.5-1.0 s and 1.5 s so they act; noise as loaded, or off."""
    sc = load_scenario("paper").with_overrides(duration_s=2.0)
    moved = {20.0: (0.5, 1.0), 45.0: (1.5, None)}
    faults = tuple(dataclasses.replace(f, start_s=moved[f.start_s][0], end_s=moved[f.start_s][1])
                   for f in sc.faults)
    noise = sc.noise if noise else {k: 0.0 for k in sc.noise}
    return dataclasses.replace(sc, faults=faults, noise=noise)


@pytest.mark.parametrize("noise", [False, True], ids=["noise-off", "noise-on"])
def test_paper_scenario_matches_reference(noise: bool) -> None:
    sc = paper_short(noise)
    assert all(f.start_s < sc.duration_s for f in sc.faults)
    assert (sum(sc.noise.values()) > 0) == noise
    seen = run_twin(sc)
    assert seen["sets"] == round(sc.duration_s * sc.rates.control)
    assert seen["no_set"] == 0


def test_paper_scenario_as_loaded_first_second() -> None:
    seen = run_twin(load_scenario("paper").with_overrides(duration_s=1.0))
    assert seen["sets"] == 250


# --------------------------------------------------------------------------- fault scenarios
STATE = "[0.3, -0.4, 2.0, 0.7, 0.05, -0.04, 0.2, -0.1, 0.1, 0.02, -0.03, 0.04]"


def fault(sensor: str, kind: str, params: str = "", start: float = 0.2,
          end: float | None = 0.5) -> str:
    return (f'[[fault]]\nsensor = "{sensor}"\nkind = "{kind}"\nstart_s = {start}\n'
            + (f"end_s = {end}\n" if end is not None else "") + params)


def rates(**hz: int) -> str:
    return "[rates]\n" + "".join(f"{k} = {v}\n" for k, v in hz.items())


def has(*keys: str) -> Callable[[Counter], bool]:
    """The run reached every one of ``keys`` (Twin.seen / reject:<reason>)."""
    return lambda seen: all(seen[k] > 0 for k in keys)


# (id, scenario extra TOML, AssemblyConfig changes, what the run must have exercised)
CASES: list[tuple[str, str, dict, Callable[[Counter], bool]]] = [
    ("garbage-gyro", fault("gyro_x", "garbage", "low = -100.0\nhigh = 100.0\n"), {},
     has("reject:out_of_range", "not_valid:p")),
    ("garbage-position", fault("x", "garbage", "low = -2e4\nhigh = 2e4\n"), {},
     has("reject:out_of_range", "not_valid:x")),
    ("garbage-euler", fault("euler", "garbage", "low = -10.0\nhigh = 10.0\n"), {},
     # (the plant wraps yaw to [-pi, pi): only roll and pitch can leave their range)
     has("reject:out_of_range", "not_valid:theta", "not_valid:phi")),
    ("garbage-mag", fault("mag_y", "garbage", "low = -50.0\nhigh = 50.0\n"), {},
     has("reject:out_of_range", "not_valid:psi_mag")),
    ("garbage-baro", fault("z_baro", "garbage", "low = -3000.0\nhigh = 30000.0\n"), {},
     has("reject:out_of_range", "not_valid:z_baro")),
    ("garbage-velocity", fault("velocity", "garbage", "low = -500.0\nhigh = 500.0\n"), {},
     has("reject:out_of_range", "not_valid:u")),
    ("scale-overflow-position", fault("x", "scale", "factor = 1e300\n"), {},
     has("refused:local_position_ned", "not_valid:u")),
    ("scale-overflow-gyro", fault("gyro", "scale", "factor = 1e300\n"), {},
     has("refused:highres_imu")),
    ("scale-overflow-temperature", fault("temperature", "scale", "factor = 1e300\n"), {},
     has("refused:highres_imu", "not_valid:p", "not_valid:z_baro")),
    ("scale-beyond-limits", fault("u", "scale", "factor = 1e6\n")
     + fault("theta", "scale", "factor = 1e30\n") + fault("mag", "scale", "factor = 1e3\n"),
     {}, has("reject:out_of_range", "not_valid:u", "not_valid:theta", "not_valid:psi_mag")),
    ("scale-pressure", fault("pressure", "scale", "factor = 3.0\n"), {},
     has("reject:out_of_range", "not_valid:z_baro")),
    ("dropout-lpn-fields", fault("x", "dropout") + fault("w", "dropout", start=0.3), {},
     has("reject:non_finite", "not_valid:x", "not_valid:w")),
    ("dropout-att-fields", fault("psi", "dropout") + fault("theta", "dropout", start=0.3), {},
     has("reject:non_finite", "not_valid:psi", "not_valid:theta", "invalid:psi")),
    ("dropout-messages", fault("local_position_ned", "dropout", end=0.3)
     + fault("attitude", "dropout", start=0.4, end=0.45)
     + fault("highres_imu", "dropout", start=0.6, end=0.7), {},
     has("missing:local_position_ned", "missing:attitude", "missing:highres_imu")),
    ("timeout-position-mag", fault("local_position_ned", "dropout", end=0.6)
     + fault("mag", "dropout", start=0.3, end=0.9), {},
     has("invalid:x", "invalid:y", "invalid:z", "invalid:velocity", "invalid:mag")),
    ("slow-mag-baro", rates(mag=25, baro=10), {},
     has("not_valid:psi_mag", "not_valid:z_baro")),
    ("slow-gyro-fault", fault("gyro_y", "slow", "rate_hz = 25\n")
     + fault("pressure", "slow", "rate_hz = 10\n"), {}, has("not_valid:q", "not_valid:z_baro")),
    ("ignore-fields-updated", rates(mag=25, baro=10), {"respect_fields_updated": False},
     lambda seen: seen["not_valid:z_baro"] == 0 and seen["sets"] > 0),
    ("home-zero-at-start", "[site]\nhome_alt_m = 480.0\n", {"home_alt_m": None, "z_init_m": 2.0},
     lambda seen: seen["not_valid:z_baro"] == 0),
    ("home-from-site", "[site]\nhome_alt_m = 480.0\n", {},
     lambda seen: seen["not_valid:z_baro"] == 0),
    ("attitude-slower-than-imu", rates(attitude=50), {},   # age <= 16 ms: psi_mag kept
     lambda seen: seen["missing:attitude"] > 0 and seen["not_valid:psi_mag"] == 0),
    ("attitude-too-old-for-mag", rates(attitude=10), {},
     has("missing:attitude", "not_valid:psi_mag")),
    ("intermittent-delayed-spikes", fault("attitude", "intermittent", "period_s = 0.08\n")
     + fault("v", "delayed", "delay_s = 0.02\n") + fault("gyro_z", "spikes",
                                                          "probability = 0.3\nmagnitude = 50.0\n"),
     {}, has("missing:attitude", "reject:out_of_range")),
]


@pytest.mark.parametrize("name,extra,changes,check", CASES, ids=[c[0] for c in CASES])
def test_fault_scenarios_match_reference(name: str, extra: str, changes: dict,
                                       check: Callable[[Counter], bool]) -> None:
    sc = parse_scenario(scenario_text(extra=extra, duration_s=1.0, state=STATE))
    seen = run_twin(sc, **changes)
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


@pytest.mark.parametrize("home", [0.0, None], ids=["home-0", "home-zero-at-start"])
def test_hostile_values_in_every_field(home: float | None) -> None:
    sc = parse_scenario(scenario_text(duration_s=1.0, state=STATE))
    base, upd = healthy_rec(sc)
    acfg, y0 = loop_config(sc, home_alt_m=home)
    twin = Twin(acfg, y0)
    due = np.ones(len(MESSAGES), dtype=np.bool_)
    k = 0
    for i in range(N_REC):
        for v in HOSTILE:
            rec = base.copy()
            rec[i] = v
            k += 1
            twin.tick(sensor_set(k, k * 4000, rec, due, upd))
    assert twin.seen["sets"] == k
    assert all(twin.seen[f"refused:{n}"] > 0 for n in MESSAGES)
    for reason in ("non_finite", "out_of_range"):
        assert twin.counters.by_reason[reason] > 0


def test_random_records_bits_and_messages() -> None:
    """Fuzz: random fields (healthy, hostile, or random magnitudes), due flags, bits."""
    sc = parse_scenario(scenario_text(duration_s=1.0, state=STATE))
    base, _ = healthy_rec(sc)
    acfg, y0 = loop_config(sc, home_alt_m=None)
    twin = Twin(acfg, y0)
    rng = np.random.default_rng(7)
    hostile = np.array(HOSTILE)
    for k in range(1, 1500):
        rec = base.copy()
        pick = rng.random(N_REC)
        rec[pick < 0.05] = rng.choice(hostile, N_REC)[pick < 0.05]
        wild = (pick >= 0.05) & (pick < 0.1)
        rec[wild] = rng.standard_normal(N_REC)[wild] * 10.0 ** rng.integers(-3, 40, N_REC)[wild]
        due = rng.random(len(MESSAGES)) < 0.85
        upd = int(rng.integers(0, 0x2000)) if rng.random() < 0.5 else 0x1FFF
        twin.tick(sensor_set(k, k * 4000, rec, due, upd))
    assert twin.seen["sets"] == 1499
    assert all(twin.seen[f"refused:{n}"] > 0 for n in MESSAGES)


def test_hostile_time_stamps() -> None:
    """Repeats, sub-ms steps, steps back, a jump past max_forward_jump_s, times that cannot
    be packed, fields_updated past uint16: every time-check reason and the no-set case."""
    sc = parse_scenario(scenario_text(duration_s=1.0, state=STATE))
    base, upd = healthy_rec(sc)
    acfg, y0 = loop_config(sc)
    twin = Twin(acfg, y0)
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
            (2 ** 32 * 1000 + 8000, due, upd),     # time_boot_ms past uint32: IMU only
            (28000, no_imu, upd), (28500, only_imu, upd), (32000, due, upd),
            (36999, due, upd), (37000, due, upd), (40000, only_imu, upd), (44000, due, upd)]
    for k, (t_us, d, u) in enumerate(plan):
        twin.tick(sensor_set(k + 1, t_us, base, d, u))
    for reason in ("duplicate", "backwards", "stale", "out_of_range"):
        assert twin.counters.by_reason[reason] > 0, reason
    assert twin.seen["no_set"] > 0 and twin.seen["sets"] > 0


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
    assert mem.set_t_us[0] == -1
    rec, upd = healthy_rec(sc)
    y, valid, mask, rejected = assemble(mem, 4000, rec, np.ones(3, dtype=bool), upd)
    assert valid.all() and mask == 0 and not rejected.any() and mem.set_t_us[0] == 4000
    assert y.shape == (N_CHANNEL,) and np.isfinite(y).all()
    with pytest.raises(ValueError):
        assembly_memory(acfg, np.full(N_CHANNEL, np.nan))
    assert invalid_sensor_names((1 << len(SENSORS)) - 1) == SENSORS
    assert invalid_sensor_names(-1) == ()


def test_callable_from_an_njit_loop() -> None:
    """What tools/fastloop does: assemble_step inside a compiled loop, same results."""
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
