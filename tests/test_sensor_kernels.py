"""plant_sim.sensor_kernels: the compiled sensor tick against SensorSuite.measure.

Each case runs a PlantSession (the reference: its SensorSuite measures every tick) with
hover commands plus a small deterministic wobble (so attitude, rates and the magnetometer
move), records the true state and input it measured, then replays exactly those inputs
through :func:`plant_sim.sensor_kernels.sensor_step` with seeds derived the same way and
compares every output of every tick.  Discrete outputs exactly: message presence,
fields_updated, faults_active, and where a record field or channel is NaN (not sent).
Values (record fields, sent, ideal) within ``REL`` = 1e-12 relative to ``max(|value|, 1)``:
the fault handlers are Python in the reference and a numba transcription here (two
implementations; in practice they agree to the last bit, as both do IEEE arithmetic in the
same order and share the plant's kernels for the channels and the magnetometer rotation).
"""

from __future__ import annotations

import numba
import numpy as np
import pytest

from plant_sim import sensor_kernels as sk
from shared.channels import MESSAGES, RAW_INDEX
from design.conventions import rot_x, rot_y, rot_z, wrap_pi
from plant_sim.faults import FaultInjector, SensorContext, view_get, view_set
from plant_sim.physics import hover_command
from shared.scenario import Scenario, load_scenario, parse_scenario
from plant_sim.sensors import SensorSet
from shared.records import N_REC, REC_ATT, REC_IMU, REC_LPN
from plant_sim.session import PlantSession
from plant_sim.testing import scenario_text

# Tilted, turning, moving start so every view (baro, tilt-compensated mag) is exercised.
STATE = "[0.3, -0.4, 2.0, 0.7, 0.05, -0.04, 0.2, -0.1, 0.1, 0.02, -0.03, 0.04]"
START, END = 0.2, 0.6          # s: a window that opens mid-run and closes before the end
DURATION = 1.0                 # s
SLOW_RATES = ("[rates]\ncontrol = 250\nlocal_position_ned = 50\nattitude = 125\n"
              "highres_imu = 125\nmag = 25\nbaro = 25\n")
REC_OFFSETS = (REC_LPN, REC_ATT, REC_IMU)
REC_LENGTHS = (6, 6, 13)
#: Agreement of the two implementations, relative to max(|reference|, 1) (module docstring).
REL = 1e-12


# --------------------------------------------------------------------------- helpers
def _fault(sensor: str, kind: str, params: str = "", start: float = START,
           end: float | None = END) -> str:
    return (f'[[fault]]\nsensor = "{sensor}"\nkind = "{kind}"\nstart_s = {start}\n'
            + ("" if end is None else f"end_s = {end}\n") + params)


def _scenario(faults: str = "", rates: str = "", noise: bool = True,
              duration: float = DURATION) -> Scenario:
    return parse_scenario(scenario_text(duration_s=duration, state=STATE, noise=noise,
                                        extra=rates + faults))


def _reference(sc: Scenario) -> tuple[list[np.ndarray], list[np.ndarray], list[SensorSet]]:
    """True states, inputs and reference sensor sets of a run (a closed tick loop)."""
    s = PlantSession(sc, record=False)
    h = np.array(hover_command(sc.airframe))
    xs, Us, sets = [], [], []
    while not s.done:
        xs.append(s.plant.x.copy())
        Us.append(s.plant.U.copy())
        sets.append(s.tick())
        k = s.k
        wobble = 1.0 + 0.03 * np.sin(0.07 * k + np.arange(4) * 1.3)
        s.apply((h * wobble).tolist())
    return xs, Us, sets


def _seeds(sc: Scenario) -> tuple[np.random.SeedSequence, np.random.SeedSequence]:
    """Noise and fault seeds as PlantSession derives them."""
    _, noise_seed, fault_seed = np.random.SeedSequence(sc.seed).spawn(3)
    return noise_seed, fault_seed


def _same(a: np.ndarray, b: np.ndarray, rel: float = REL) -> bool:
    """NaN exactly where the other is NaN, else ``|a - b| <= rel max(|b|, 1)``
    (``rel = 0``: the same bits)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    na, nb = np.isnan(a), np.isnan(b)
    if a.shape != b.shape or not np.array_equal(na, nb):
        return False
    if rel > 0.0:
        return bool(np.all(np.abs(a[~na] - b[~na]) <= rel * np.maximum(np.abs(b[~na]), 1.0)))
    return np.array_equal(a[~na].view(np.uint64), b[~na].view(np.uint64))


def _check_tick(k: int, ref: SensorSet, rec: np.ndarray, due: np.ndarray, bits: int,
                active: np.ndarray, sent: np.ndarray, ideal: np.ndarray) -> None:
    """Every output of tick ``k`` agrees with the reference sensor set (module docstring)."""
    nf = len(ref.faults_active)
    assert active[:nf].tolist() == ref.faults_active, k
    assert not active[nf:].any(), k
    assert _same(ideal, ref.ideal), k
    assert _same(sent, ref.sent), (k, sent, ref.sent)
    for i, m in enumerate(MESSAGES):
        r = getattr(ref, m)
        assert bool(due[i]) == (r is not None), (k, m)
        if r is None:
            continue
        o, n = REC_OFFSETS[i], REC_LENGTHS[i]
        fields = np.array(r[1:1 + n], dtype=float)
        got = rec[o:o + n]
        if i == 2:
            assert bits == r.fields_updated, (k, bits, r.fields_updated)
        assert _same(got, fields), (k, m, got, fields)


def _compare(sc: Scenario) -> list[SensorSet]:
    """Replay the reference run through the compiled kernel and compare every tick."""
    xs, Us, sets = _reference(sc)
    mem = sk.sensor_memory(sc, *_seeds(sc))
    tick_us = sc.rates.tick_us
    for k, (x, U, ref) in enumerate(zip(xs, Us, sets)):
        rec, due, bits, active = sk.measure(mem, k, k * tick_us, x, U)
        _check_tick(k, ref, rec, due, bits, active, mem.sent, mem.ideal)
    return sets


# --------------------------------------------------------------------------- cases
# Per target: a representative magnitude (target units) for the value faults.
TARGET_SCALE = {"gyro_x": 0.1, "q": 0.1, "psi": 0.3, "z_baro": 1.0, "psi_mag": 0.3,
                "attitude": 0.1, "mag": 0.05}


def _kind_params(scale: float) -> dict[str, str]:
    """Every fault kind (two variants of stuck and garbage) with parameters of ``scale``."""
    return {
        "bias": f"magnitude = {scale}\n",
        "drift": f"rate = {2 * scale}\n",
        "sinusoid": f"amplitude = {scale}\nfrequency_hz = 2.0\nphase_rad = 0.3\n",
        "stuck": "",
        "stuck-value": f"value = {scale}\n",
        "noise": f"sigma = {scale}\n",
        "scale": "factor = 1.5\n",
        "spikes": f"probability = 0.3\nmagnitude = {3 * scale}\n",
        "garbage": "",
        "garbage-range": f"low = {-scale}\nhigh = {scale}\n",
        "dropout": "",
        "slow": "rate_hz = 25\n",
        "delayed": "delay_s = 0.02\n",
        "intermittent": "period_s = 0.08\nduty = 0.4\n",
    }


# raw (IMU, ATTITUDE), alias, barometric altitude, magnetometer heading, message, group
SINGLE = [(t, v, p) for t in ("gyro_x", "psi", "q", "z_baro", "psi_mag", "attitude")
          for v, p in _kind_params(TARGET_SCALE[t]).items()]
SINGLE += [("mag", "scale", "factor = 1.5\n"), ("mag", "garbage", ""),
           ("x", "dropout", ""), ("pressure", "slow", "rate_hz = 10\n"),
           ("highres_imu", "dropout", ""), ("highres_imu", "slow", "rate_hz = 25\n"),
           ("highres_imu", "intermittent", "period_s = 0.1\n"),
           ("local_position_ned", "intermittent", "period_s = 0.06\nduty = 0.5\n"),
           ("highres_imu", "noise", "sigma = 0.01\n")]


@pytest.mark.parametrize("sensor,variant,params", SINGLE,
                         ids=[f"{s}-{v}" for s, v, _ in SINGLE])
def test_single_fault_matches_reference(sensor: str, variant: str, params: str) -> None:
    sets = _compare(_scenario(_fault(sensor, variant.split("-")[0], params)))
    # The window opens and closes inside the run (so both edges were compared).
    flags = [s.faults_active[0] for s in sets]
    assert flags[0] == 0 and flags[-1] == 0 and sum(flags) == round((END - START) * 250)


MULTI = {
    # Two or more faults on one target apply in file order, each on the previous output.
    "gyro_x-bias-scale-noise": (
        _fault("gyro_x", "bias", "magnitude = 0.1\n", 0.1, 0.7)
        + _fault("gyro_x", "scale", "factor = 2.0\n", 0.3, 0.5)
        + _fault("gyro_x", "noise", "sigma = 0.05\n", 0.2, None)),
    "psi_mag-bias-sinusoid-noise-garbage": (
        _fault("psi_mag", "bias", "magnitude = 0.3\n", 0.1, 0.8)
        + _fault("psi_mag", "sinusoid", "amplitude = 0.2\nfrequency_hz = 3.0\n", 0.2, 0.6)
        + _fault("psi_mag", "noise", "sigma = 0.1\n", 0.3, 0.7)
        + _fault("psi_mag", "garbage", "", 0.65, 0.7)),
    "z_baro-drift-stuck-delayed": (
        _fault("z_baro", "drift", "rate = 3.0\n", 0.1, 0.6)
        + _fault("z_baro", "stuck", "", 0.3, 0.5)
        + _fault("pressure", "delayed", "delay_s = 0.04\n", 0.2, None)),
    "x-two-delays-and-slow": (
        _fault("x", "delayed", "delay_s = 0.02\n", 0.1, 0.6)
        + _fault("x", "delayed", "delay_s = 0.06\n", 0.3, 0.8)
        + _fault("x", "slow", "rate_hz = 50\n", 0.2, 0.7)),
    "from-tick-0-stuck-delayed-spikes": (
        _fault("theta", "stuck", "", 0.0, 0.5)
        + _fault("v", "delayed", "delay_s = 0.1\n", 0.0, None)
        + _fault("accel", "spikes", "probability = 0.5\nmagnitude = 2.0\n", 0.0, None)),
    "availability-mix": (
        _fault("highres_imu", "slow", "rate_hz = 50\n", 0.1, 0.5)
        + _fault("gyro_x", "dropout", "", 0.2, 0.7)
        + _fault("mag", "intermittent", "period_s = 0.1\n", 0.3, None)
        + _fault("attitude", "dropout", "", 0.4, 0.45)
        + _fault("psi", "dropout", "", 0.5, 0.6)),
    "message-value-faults": (
        _fault("local_position_ned", "bias", "magnitude = 0.2\n", 0.1, 0.5)
        + _fault("highres_imu", "garbage", "", 0.3, 0.4)
        + _fault("attitude", "stuck", "", 0.35, 0.6)),
}


@pytest.mark.parametrize("name", list(MULTI))
def test_several_faults_in_file_order_match_reference(name: str) -> None:
    sets = _compare(_scenario(MULTI[name]))
    assert any(any(s.faults_active) for s in sets)


SLOW = {
    # Messages, mag and baro slower than the control rate (the [rates] table).
    "psi_mag-bias": _fault("psi_mag", "bias", "magnitude = 0.3\n"),
    "psi_mag-slow": _fault("psi_mag", "slow", "rate_hz = 5\n"),
    "z_baro-intermittent": _fault("z_baro", "intermittent", "period_s = 0.2\n"),
    "z_baro-slow-noise": (_fault("z_baro", "slow", "rate_hz = 5\n")
                          + _fault("z_baro", "noise", "sigma = 0.5\n")),
    "x-delayed": _fault("x", "delayed", "delay_s = 0.04\n"),
    "attitude-dropout": _fault("attitude", "dropout"),
    "local_position_ned-slow": _fault("local_position_ned", "slow", "rate_hz = 10\n"),
    "highres_imu-intermittent": _fault("highres_imu", "intermittent", "period_s = 0.1\n"),
    "mag-stuck-value": _fault("mag", "stuck", "value = 0.1\n"),
}


@pytest.mark.parametrize("name", list(SLOW))
def test_slow_rates_match_reference(name: str) -> None:
    sets = _compare(_scenario(SLOW[name], rates=SLOW_RATES))
    # The rates table really thins the messages out.
    assert sum(s.local_position_ned is not None for s in sets) < len(sets)


NO_FAULT = {
    "paper": lambda: load_scenario("paper").with_overrides(duration_s=2.0),
    "paper-fault-free": lambda: load_scenario("paper-fault-free").with_overrides(duration_s=1.0),
    "noise-off": lambda: _scenario(noise=False),
    "noise-off-slow-rates": lambda: _scenario(rates=SLOW_RATES, noise=False),
    "noise-off-with-faults": lambda: _scenario(
        _fault("psi_mag", "garbage") + _fault("z_baro", "spikes",
                                              "probability = 0.2\nmagnitude = 2.0\n"),
        noise=False),
}


@pytest.mark.parametrize("name", list(NO_FAULT))
def test_no_fault_and_noise_off_match_reference(name: str) -> None:
    sc = NO_FAULT[name]()
    sets = _compare(sc)
    assert len(sets) == sc.n_ticks


# --------------------------------------------------------------------------- pieces
def test_bulk_fault_draws_equal_the_scalar_draws() -> None:
    """The precomputed draws are the numbers the reference's scalar calls would give."""
    sc = _scenario(_fault("mag", "noise", "sigma = 0.1\n") + _fault("psi_mag", "spikes",
                   "probability = 0.5\nmagnitude = 0.1\n") + _fault("baro", "garbage")
                   + _fault("gyro", "garbage", "low = -0.5\nhigh = 2.0\n"))
    _, fault_seed = _seeds(sc)

    def injector() -> FaultInjector:
        r = sc.rates
        return FaultInjector(sc.faults, sc.duration_us, r.control,
                             {m: getattr(r, m) for m in MESSAGES}, sk._copy_seed(fault_seed))

    n = 37
    bulk, scalar = injector().faults, injector().faults
    for fb, fs in zip(bulk, scalar):
        kind = sk._KIND_CODE[fb.spec.kind]
        got = sk._fault_draws(fb, kind, n)
        want = []
        for _ in range(n):
            for j in range(len(fs.target.views)):
                if kind == sk.K_NOISE:
                    want.append(float(fs.rng.standard_normal()))
                elif kind == sk.K_SPIKES:
                    want.extend(fs.rng.random(2).tolist())
                else:
                    want.append(float(fs.rng.uniform(*fs.ranges[j])))
        assert got.tolist() == want, fb.spec.kind


def test_mag_heading_write_back() -> None:
    """view_set of psi_mag: the heading becomes the value, the tilt and the norm are kept.

    Python (plant_sim.faults) and compiled (sensor_kernels) against each other within REL,
    the rotated field against a dense numpy ``L^T Rz(-delta) L m`` within 1e-14 of |m|, and
    known answers: the heading read back is the value written (wrapped, to 1e-12 rad),
    |m| and the levelled vertical component are unchanged (to 1e-14 of |m|).
    """
    rng = np.random.default_rng(7)
    field = (0.01, 0.2, -0.43)
    q = sk.kernels.sensor_params(_scenario().airframe, field, 120.0)
    i = RAW_INDEX["mag_x"]
    view = ("mag_heading", i, 1.0)
    for _ in range(500):
        vals = rng.normal(0.0, 0.3, 23)
        th, ph = rng.uniform(-0.8, 0.8, 2)
        value = rng.uniform(-4.0, 4.0)
        ctx = SensorContext(th, ph, 120.0, field)
        ref = vals.tolist()
        delta = value - view_get(view, ref, ctx)
        view_set(view, ref, ctx, value)
        got = vals.copy()
        sk.view_set(sk.V_MAG, i, 1.0, got, q, th, ph, value)
        ref_a = np.array(ref)
        assert _same(got, ref_a)
        m = np.array([vals[i], -vals[i + 1], -vals[i + 2]])             # body FLU
        m_new = np.array([ref_a[i], -ref_a[i + 1], -ref_a[i + 2]])
        level = rot_y(th) @ rot_x(ph)
        dense = level.T @ (rot_z(-delta) @ (level @ m))
        scale = np.linalg.norm(m)
        assert np.all(np.abs(m_new - dense) <= 1e-14 * scale)
        assert abs(np.linalg.norm(m_new) - scale) <= 1e-14 * scale
        assert abs((level @ m_new)[2] - (level @ m)[2]) <= 1e-14 * scale
        back = view_get(view, ref_a.tolist(), ctx)
        assert abs(wrap_pi(back - value)) <= 1e-12, (back, value)
        assert np.array_equal(np.delete(ref_a, [i, i + 1, i + 2]),
                              np.delete(vals, [i, i + 1, i + 2]))            # nothing else


def test_callable_from_njit_with_memory_as_one_argument() -> None:
    """A compiled loop calling sensor_step gives the same outputs as the Python wrapper."""
    sc = _scenario(_fault("psi_mag", "noise", "sigma = 0.1\n") + _fault("attitude", "slow",
                   "rate_hz = 25\n"), rates=SLOW_RATES)
    xs, Us, sets = _reference(sc)

    @numba.njit
    def run(xs: np.ndarray, Us: np.ndarray, tick_us: int, mem: sk.SensorMemory,
            recs: np.ndarray, dues: np.ndarray, bits: np.ndarray, act: np.ndarray,
            sent: np.ndarray) -> None:
        for k in range(xs.shape[0]):
            bits[k] = sk.sensor_step(k, k * tick_us, xs[k], Us[k], mem, recs[k], dues[k],
                                     act[k])
            sent[k, :] = mem.sent

    n = len(xs)
    recs, dues = np.empty((n, N_REC)), np.zeros((n, 3), dtype=np.bool_)
    bits, act = np.zeros(n, dtype=np.int64), np.zeros((n, 2), dtype=np.int64)
    sent = np.empty((n, 23))
    mem = sk.sensor_memory(sc, *_seeds(sc))
    run(np.array(xs), np.array(Us), sc.rates.tick_us, mem, recs, dues, bits, act, sent)
    for k, ref in enumerate(sets):
        _check_tick(k, ref, recs[k], dues[k], int(bits[k]), act[k], sent[k], ref.ideal)


def test_memory_has_one_numba_type_for_every_scenario() -> None:
    """Fixed dtypes and dimensions: one compiled sensor_step serves every scenario."""
    a = sk.sensor_memory(load_scenario("paper").with_overrides(duration_s=1.0),
                         *_seeds(_scenario()))
    b_sc = _scenario(_fault("x", "delayed", "delay_s = 0.02\n") + _fault("q", "noise",
                     "sigma = 0.1\n"), rates=SLOW_RATES, noise=False)
    b = sk.sensor_memory(b_sc, *_seeds(b_sc))
    assert numba.typeof(a) == numba.typeof(b)
    for f in sk.SensorMemory._fields:
        arr = getattr(a, f)
        assert isinstance(arr, np.ndarray) and arr.flags.c_contiguous, f
        assert arr.dtype in (np.float64, np.int64, np.bool_), f


def test_seeds_are_not_consumed() -> None:
    sc = _scenario(_fault("gyro_x", "noise", "sigma = 0.1\n"))
    noise_seed, fault_seed = _seeds(sc)
    m1 = sk.sensor_memory(sc, noise_seed, fault_seed)
    m2 = sk.sensor_memory(sc, noise_seed, fault_seed)
    assert fault_seed.n_children_spawned == 0
    assert np.array_equal(m1.noise, m2.noise) and np.array_equal(m1.draws, m2.draws)
    assert m1.draws[0, :m1.f_int[0, sk.FI_N_DRAWS]].std() > 0.5   # real normal draws


def test_running_past_the_scenario_raises() -> None:
    sc = _scenario(_fault("gyro_x", "noise", "sigma = 0.1\n", 0.0, None), duration=0.02)
    mem = sk.sensor_memory(sc, *_seeds(sc))
    x, U = sc.x0(), np.array([10.0, 0.0, 0.0, 0.0])
    for k in range(sc.n_ticks):
        sk.measure(mem, k, k * sc.rates.tick_us, x, U)
    # The noise rows last one block (1024 ticks); the fault's draws only the run's 5 ticks.
    with pytest.raises(IndexError, match="draws are used up"):
        sk.measure(mem, sc.n_ticks, 0, x, U)       # a sixth tick inside the window
    mem.counters[sk.CT_NOISE] = mem.cfg[sk.C_N_ROWS]
    with pytest.raises(IndexError, match="noise rows used up"):
        sk.measure(mem, 0, 0, x, U)
