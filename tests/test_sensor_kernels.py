"""The compiled sensor tick (plant_sim.sensor_kernels) against known answers.

The sensor suite measures a *constant* true state and input every tick (so the ideal value
of every channel is the same number each tick) and each fault kind is checked against what
its definition says it does to that signal (:mod:`plant_sim.faults`):

* value faults exactly (to 1e-12 of the channel's scale): bias adds its magnitude, drift
  ramps at its rate, a sinusoid follows ``a sin(2 pi f tau + phase)``, scale multiplies,
  stuck freezes the onset value (or holds its value);
* random faults by their statistics over ``N`` samples, with bounds stated per test: the
  spike count within 5 binomial sigmas of ``N p``, the extra noise's sample mean within 5
  standard errors of 0 and its mean square within 5 sigmas of the chi-square mean
  (``|mean(z^2) - 1| <= 5 sqrt(2 / N)``), garbage inside its range with its mean within 5
  standard errors of the uniform mean;
* timing faults in ticks: dropout, slow, intermittent and delayed, on fields and messages,
  with fields_updated, NaN and hold rules; faults_active exactly inside each window;
* determinism (the same seed gives bit-identical outputs, twice) and the memory contract
  (one numba type for every scenario, callable from ``@njit``, seeds not consumed, an
  ``IndexError`` past the run's draws);
* the magnetometer heading write-back against a dense numpy ``L^T Rz(-delta) L m``.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest

from design.conventions import altitude_from_pressure, rot_x, rot_y, rot_z, wrap_pi
from plant_sim import sensor_kernels as sk
from plant_sim.faults import V_MAG
from plant_sim.sensors import SensorSet, SensorSuite
from plant_sim.session import seed_streams
from plant_sim.testing import scenario_text
from shared.channels import RAW_CHANNELS, RAW_INDEX
from shared.records import N_REC
from shared.scenario import Scenario, parse_scenario

STATE = [0.3, -0.4, 2.0, 0.7, 0.05, -0.04, 0.2, -0.1, 0.1, 0.02, -0.03, 0.04]
TICK = 0.004                    # s (250 Hz: every message and channel refreshed every tick)
START, END = 0.2, 0.6           # s: the window opens and closes inside the run
K0, K1 = round(START / TICK), round(END / TICK)
WINDOW = range(K0, K1)


# --------------------------------------------------------------------------- helpers
def _fault(sensor: str, kind: str, params: str = "", start: float = START,
           end: float | None = END) -> str:
    return (f'[[fault]]\nsensor = "{sensor}"\nkind = "{kind}"\nstart_s = {start}\n'
            + ("" if end is None else f"end_s = {end}\n") + params + "\n")


def _scenario(faults: str = "", noise: bool = False, duration: float = 1.0) -> Scenario:
    return parse_scenario(scenario_text(duration_s=duration, state=str(STATE), noise=noise,
                                        extra=faults))


def _seeds(sc: Scenario) -> tuple[np.random.SeedSequence, np.random.SeedSequence]:
    _, noise_seed, fault_seed = seed_streams(sc.seed)
    return noise_seed, fault_seed


def _run(faults: str = "", noise: bool = False, duration: float = 1.0) -> list[SensorSet]:
    """Sensor sets of every tick for the constant state STATE at hover input."""
    sc = _scenario(faults, noise, duration)
    suite = SensorSuite(sc, *_seeds(sc))
    x = np.array(STATE)
    U = np.array([sc.airframe.hover_thrust_N, 0.0, 0.0, 0.0])
    return [suite.measure(k, k * sc.rates.tick_us, x, U) for k in range(sc.n_ticks)]


def _sent(sets: list[SensorSet], name: str) -> np.ndarray:
    return np.array([s.sent[RAW_INDEX[name]] for s in sets])


def _ideal(sets: list[SensorSet], name: str) -> float:
    v = {s.ideal[RAW_INDEX[name]] for s in sets}
    assert len(v) == 1          # a constant signal
    return v.pop()


def _tau(k: int) -> float:
    return k * TICK - START


# --------------------------------------------------------------------------- value faults
@pytest.mark.parametrize("kind,params,add", [
    ("bias", "magnitude = 0.5", lambda k: 0.5),
    ("drift", "rate = 2.0", lambda k: 2.0 * _tau(k)),
    ("sinusoid", "amplitude = 0.5\nfrequency_hz = 2.0\nphase_rad = 0.3",
     lambda k: 0.5 * math.sin(2 * math.pi * 2.0 * _tau(k) + 0.3)),
])
def test_additive_faults_on_a_constant_signal(kind: str, params: str, add) -> None:
    sets = _run(_fault("gyro_x", kind, params) + _fault("q", kind, params))
    for ch, sign in (("gyro_x", 1.0), ("gyro_y", -1.0)):   # raw; q = -gyro_y (FLU alias)
        v, ideal = _sent(sets, ch), _ideal(sets, ch)
        for k in range(len(sets)):
            want = ideal + (sign * add(k) if k in WINDOW else 0.0)
            assert abs(v[k] - want) <= 1e-12, (ch, k, v[k], want)
        assert np.all(v[:K0] == ideal) and np.all(v[K1:] == ideal)


def test_bias_on_derived_views_moves_the_derived_quantity() -> None:
    sets = _run(_fault("z_baro", "bias", "magnitude = 1.5")
                + _fault("psi_mag", "bias", "magnitude = 0.3"))
    k = K0 + 7
    p0, p = _ideal(sets, "pressure"), _sent(sets, "pressure")[k]
    assert altitude_from_pressure(p) - altitude_from_pressure(p0) == pytest.approx(1.5, abs=1e-6)
    assert sets[k].highres_imu.pressure_alt - sets[0].highres_imu.pressure_alt == \
        pytest.approx(1.5, abs=1e-6)
    q = sk.kernels.sensor_params(_scenario().airframe, _scenario().earth_field_enu_gauss, 0.0)
    i = RAW_INDEX["mag_x"]
    th, ph = STATE[4], STATE[5]
    h0 = sk.view_get(V_MAG, i, 1.0, np.array(sets[0].sent), q, th, ph)
    h1 = sk.view_get(V_MAG, i, 1.0, np.array(sets[k].sent), q, th, ph)
    assert abs(wrap_pi(h1 - h0 - 0.3)) <= 1e-12


def test_scale_multiplies_and_stuck_freezes() -> None:
    sets = _run(_fault("theta", "scale", "factor = 2.5") + _fault("psi", "stuck", "value = 0.3"))
    th, psi = _sent(sets, "theta"), _sent(sets, "psi")
    assert np.all(th[WINDOW.start:WINDOW.stop] == _ideal(sets, "theta") * 2.5)
    assert np.all(psi[WINDOW.start:WINDOW.stop] == 0.3)
    assert np.all(th[:K0] == _ideal(sets, "theta")) and np.all(psi[K1:] == _ideal(sets, "psi"))
    # Without a value: the noisy raw value at the onset tick, frozen for the whole window.
    base = _run(noise=True)
    sets = _run(_fault("z", "stuck"), noise=True)
    z, zb = _sent(sets, "z"), _sent(base, "z")
    assert np.all(z[K0:K1] == zb[K0]) and len(set(zb[K0:K1])) == K1 - K0
    assert np.array_equal(z[:K0], zb[:K0]) and np.array_equal(z[K1:], zb[K1:])


def test_faults_apply_in_file_order() -> None:
    sets = _run(_fault("y", "bias", "magnitude = 1.0") + _fault("y", "scale", "factor = 2.0"))
    assert _sent(sets, "y")[K0 + 1] == (_ideal(sets, "y") + 1.0) * 2.0


# --------------------------------------------------------------------------- random faults
N_LONG = 5000                   # samples: a 20 s window at 250 Hz


def _long(fault: str) -> list[SensorSet]:
    return _run(fault, duration=N_LONG * TICK)


def test_spike_rate_and_magnitude() -> None:
    p, mag = 0.2, 0.5
    sets = _long(_fault("accel_z", "spikes", f"probability = {p}\nmagnitude = {mag}", 0.0, None))
    d = _sent(sets, "accel_z") - _ideal(sets, "accel_z")
    hit = np.abs(d) > 0.0
    assert np.all(np.abs(np.abs(d[hit]) - mag) <= 1e-12)
    n = len(d)
    # spike count ~ Binomial(n, p): within 5 sigma; signs ~ Binomial(hits, 1/2): within 5 sigma
    assert abs(hit.sum() - n * p) <= 5 * math.sqrt(n * p * (1 - p)), hit.sum()
    pos = int((d > 0).sum())
    assert abs(pos - hit.sum() / 2) <= 5 * math.sqrt(hit.sum() / 4)


def test_extra_noise_sigma() -> None:
    sigma = 0.3
    sets = _long(_fault("u", "noise", f"sigma = {sigma}", 0.0, None))
    z = (_sent(sets, "u") - _ideal(sets, "u")) / sigma
    n = len(z)
    # mean of n standard normals: sd 1/sqrt(n); mean of their squares (chi-square / n):
    # mean 1, sd sqrt(2/n).  Both within 5 sd.
    assert abs(z.mean()) <= 5 / math.sqrt(n), z.mean()
    assert abs((z ** 2).mean() - 1.0) <= 5 * math.sqrt(2.0 / n), (z ** 2).mean()


@pytest.mark.parametrize("params,lo,hi", [
    ("low = -0.5\nhigh = 2.0", -0.5, 2.0),
    ("", *RAW_CHANNELS[RAW_INDEX["gyro_x"]].garbage_range),
])
def test_garbage_is_uniform_in_its_range(params: str, lo: float, hi: float) -> None:
    sets = _long(_fault("gyro_x", "garbage", params, 0.0, None))
    g = _sent(sets, "gyro_x")
    assert np.all((g >= lo) & (g <= hi))
    # uniform: sd (hi - lo) / sqrt(12); the sample mean within 5 standard errors
    assert abs(g.mean() - (lo + hi) / 2) <= 5 * (hi - lo) / math.sqrt(12 * len(g))


# --------------------------------------------------------------------------- timing faults
def test_field_dropout_nan_without_bitmask_held_with_bits_clear() -> None:
    sets = _run(_fault("x", "dropout") + _fault("mag_x", "dropout"), noise=True)
    bit = RAW_CHANNELS[RAW_INDEX["mag_x"]].imu_bits
    for k, s in enumerate(sets):
        inside = k in WINDOW
        assert math.isnan(s.local_position_ned.y) == inside            # east = x: NaN
        assert math.isnan(s.sent[RAW_INDEX["x"]]) == inside
        assert bool(s.highres_imu.fields_updated & bit) != inside
        if inside:                                                     # held, not NaN
            assert s.highres_imu.xmag == sets[K0 - 1].highres_imu.xmag
        assert s.highres_imu.fields_updated & RAW_CHANNELS[RAW_INDEX["mag_y"]].imu_bits


def test_slow_refreshes_every_nth_tick() -> None:
    # 25 Hz of 250 Hz: fresh at ticks k % 10 == 0 inside the window (noise makes each
    # refresh a new value); LOCAL_POSITION_NED repeats the stale value, HIGHRES_IMU clears
    # the field's bit.
    sets = _run(_fault("w", "slow", "rate_hz = 25") + _fault("gyro_x", "slow", "rate_hz = 25"),
                noise=True)
    w = _sent(sets, "w")
    bit = RAW_CHANNELS[RAW_INDEX["gyro_x"]].imu_bits
    for k in range(1, len(sets)):
        fresh = k not in WINDOW or k % 10 == 0
        assert (w[k] != w[k - 1]) == fresh, k
        assert bool(sets[k].highres_imu.fields_updated & bit) == fresh, k


def test_delayed_values_are_those_of_delay_ticks_ago() -> None:
    base = _run(noise=True)
    sets = _run(_fault("v", "delayed", "delay_s = 0.02"), noise=True)     # 5 ticks
    v, vb = _sent(sets, "v"), _sent(base, "v")
    assert np.array_equal(v[K0:K1], vb[K0 - 5:K1 - 5])
    assert np.array_equal(v[:K0], vb[:K0]) and np.array_equal(v[K1:], vb[K1:])
    assert [s.highres_imu.time_usec for s in sets] == [s.highres_imu.time_usec for s in base]


def test_intermittent_drops_the_first_duty_of_each_period() -> None:
    # period 0.08 s = 20 ticks, duty 0.5: off during 10 ticks from each period's start
    sets = _run(_fault("temperature", "intermittent", "period_s = 0.08\nduty = 0.5"))
    bit = RAW_CHANNELS[RAW_INDEX["temperature"]].imu_bits
    for k, s in enumerate(sets):
        off = k in WINDOW and (k - K0) % 20 < 10
        assert bool(s.highres_imu.fields_updated & bit) != off, k


def test_message_faults_suppress_the_message_by_the_tick() -> None:
    sets = _run(_fault("highres_imu", "dropout") + _fault("attitude", "slow", "rate_hz = 25")
                + _fault("local_position_ned", "intermittent", "period_s = 0.04\nduty = 0.2"))
    for k, s in enumerate(sets):
        inside = k in WINDOW
        assert (s.highres_imu is None) == inside, k
        assert (s.attitude is None) == (inside and k % 10 != 0), k
        assert (s.local_position_ned is None) == (inside and (k - K0) % 10 < 2), k


def test_faults_active_flags_exactly_inside_each_window() -> None:
    sets = _run(_fault("y", "bias", "magnitude = 1.0") + _fault("z", "bias", "magnitude = 1.0",
                                                                0.5, None))
    for k, s in enumerate(sets):
        assert s.faults_active == [int(k in WINDOW), int(k * TICK >= 0.5)], k
    assert _run()[0].faults_active == []


# --------------------------------------------------------------------------- determinism
def test_same_seed_gives_bit_identical_sets_twice() -> None:
    faults = (_fault("psi_mag", "noise", "sigma = 0.1") + _fault("gyro", "spikes",
              "probability = 0.3\nmagnitude = 0.2") + _fault("baro", "garbage"))
    a, b = _run(faults, noise=True), _run(faults, noise=True)
    for sa, sb in zip(a, b):
        assert np.array_equal(np.array(sa.sent).view(np.uint64), np.array(sb.sent).view(np.uint64))
        assert repr(sa) == repr(sb)


# --------------------------------------------------------------------------- the memory
def test_callable_from_njit_with_memory_as_one_argument() -> None:
    """A compiled loop calling sensor_step gives what SensorSuite.measure gives."""
    faults = _fault("psi_mag", "noise", "sigma = 0.1") + _fault("attitude", "slow", "rate_hz = 25")
    sc = _scenario(faults, noise=True)
    sets = _run(faults, noise=True)

    @numba.njit
    def run(n: int, x: np.ndarray, U: np.ndarray, tick_us: int, mem: sk.SensorMemory,
            recs: np.ndarray, dues: np.ndarray, bits: np.ndarray, act: np.ndarray,
            sent: np.ndarray) -> None:
        for k in range(n):
            bits[k] = sk.sensor_step(k, k * tick_us, x, U, mem, recs[k], dues[k], act[k])
            sent[k, :] = mem.sent

    n = sc.n_ticks
    recs, dues = np.empty((n, N_REC)), np.zeros((n, 3), dtype=np.bool_)
    bits, act, sent = np.zeros(n, np.int64), np.zeros((n, 2), np.int64), np.empty((n, 23))
    U = np.array([sc.airframe.hover_thrust_N, 0.0, 0.0, 0.0])
    run(n, np.array(STATE), U, sc.rates.tick_us, sk.sensor_memory(sc, *_seeds(sc)), recs,
        dues, bits, act, sent)
    for k, s in enumerate(sets):
        assert np.array_equal(sent[k], np.array(s.sent), equal_nan=True), k
        assert bool(dues[k, 1]) == (s.attitude is not None)
        assert int(bits[k]) == s.highres_imu.fields_updated and act[k].tolist() == s.faults_active


def test_memory_has_one_numba_type_for_every_scenario() -> None:
    a_sc = _scenario()
    b_sc = _scenario(_fault("x", "delayed", "delay_s = 0.02") + _fault("q", "noise",
                     "sigma = 0.1"), noise=True)
    a, b = sk.sensor_memory(a_sc, *_seeds(a_sc)), sk.sensor_memory(b_sc, *_seeds(b_sc))
    assert numba.typeof(a) == numba.typeof(b)
    for f in sk.SensorMemory._fields:
        arr = getattr(a, f)
        assert isinstance(arr, np.ndarray) and arr.flags.c_contiguous, f
        assert arr.dtype in (np.float64, np.int64, np.bool_), f


def test_seeds_are_not_consumed() -> None:
    sc = _scenario(_fault("gyro_x", "noise", "sigma = 0.1"), noise=True)
    noise_seed, fault_seed = _seeds(sc)
    m1 = sk.sensor_memory(sc, noise_seed, fault_seed)
    m2 = sk.sensor_memory(sc, noise_seed, fault_seed)
    assert fault_seed.n_children_spawned == 0
    assert np.array_equal(m1.noise, m2.noise) and np.array_equal(m1.draws, m2.draws)
    assert m1.draws[0, :m1.f_int[0, sk.FI_N_DRAWS]].std() > 0.5   # real normal draws


def test_running_past_the_scenario_raises() -> None:
    sc = _scenario(_fault("gyro_x", "noise", "sigma = 0.1", 0.0, None), noise=True,
                   duration=0.02)
    suite = SensorSuite(sc, *_seeds(sc))
    x, U = np.array(STATE), np.array([10.0, 0.0, 0.0, 0.0])
    for k in range(sc.n_ticks):
        suite.measure(k, k * sc.rates.tick_us, x, U)
    # The noise rows last one block (1024 ticks); the fault's draws only the run's 5 ticks.
    with pytest.raises(IndexError, match="draws are used up"):
        suite.measure(sc.n_ticks, 0, x, U)       # a sixth tick inside the window
    suite.mem.counters[sk.CT_NOISE] = suite.mem.cfg[sk.C_N_ROWS]
    with pytest.raises(IndexError, match="noise rows used up"):
        suite.measure(0, 0, x, U)


# --------------------------------------------------------------------------- psi_mag
def test_mag_heading_write_back() -> None:
    """view_set of psi_mag: the heading becomes the value, the tilt and the norm are kept.

    The rotated field against a dense numpy ``L^T Rz(-delta) L m`` within 1e-14 of |m|, and
    known answers: the heading read back is the value written (wrapped, to 1e-12 rad), |m|
    and the levelled vertical component are unchanged (to 1e-14 of |m|), nothing else moves.
    """
    rng = np.random.default_rng(7)
    field = (0.01, 0.2, -0.43)
    q = sk.kernels.sensor_params(_scenario().airframe, field, 120.0)
    i = RAW_INDEX["mag_x"]
    for _ in range(500):
        vals = rng.normal(0.0, 0.3, 23)
        th, ph = rng.uniform(-0.8, 0.8, 2)
        value = rng.uniform(-4.0, 4.0)
        delta = value - sk.view_get(V_MAG, i, 1.0, vals, q, th, ph)
        got = vals.copy()
        sk.view_set(V_MAG, i, 1.0, got, q, th, ph, value)
        m = np.array([vals[i], -vals[i + 1], -vals[i + 2]])             # body FLU
        m_new = np.array([got[i], -got[i + 1], -got[i + 2]])
        level = rot_y(th) @ rot_x(ph)
        dense = level.T @ (rot_z(-delta) @ (level @ m))
        scale = np.linalg.norm(m)
        assert np.all(np.abs(m_new - dense) <= 1e-14 * scale)
        assert abs(np.linalg.norm(m_new) - scale) <= 1e-14 * scale
        assert abs((level @ m_new)[2] - (level @ m)[2]) <= 1e-14 * scale
        back = sk.view_get(V_MAG, i, 1.0, got, q, th, ph)
        assert abs(wrap_pi(back - value)) <= 1e-12, (back, value)
        assert np.array_equal(np.delete(got, [i, i + 1, i + 2]),
                              np.delete(vals, [i, i + 1, i + 2]))        # nothing else
