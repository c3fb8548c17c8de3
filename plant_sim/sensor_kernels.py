"""Compiled (numba) :meth:`plant_sim.sensors.SensorSuite.measure`, faults included.

:func:`sensor_step` is one tick of the sensor suite -- ideal channels, bias, noise, every
fault kind of :mod:`plant_sim.faults`, the sample-and-hold, and the packing of the three
records -- callable from inside another ``@njit`` function (``tools/fastloop.py``)::

    mem = sensor_memory(scenario, noise_seed, fault_seed)       # once, at load time
    bits = sensor_step(tick, t_us, x, U, mem, rec, due, active)  # per control tick

Everything that is not per-tick arithmetic is prepared by :func:`sensor_memory` from a real
:class:`~plant_sim.sensors.SensorSuite` (so the constants, the refresh pattern, the fault
windows and parameters are *its* values, not a second derivation of them), including every
random number of the run: the noise blocks of the suite's generator and, per fault, the
draws of its child stream.  :func:`sensor_step` then does a fixed amount of work per tick
(at most 23 scalar views per fault) and allocates nothing.

Outputs (``plant_sim.sensors`` layout):

* ``rec`` (``N_REC``,) float64: ``rec[REC_LPN:+6]`` = LocalPositionNed.x .. vz (NED, m,
  m/s), ``rec[REC_ATT:+6]`` = Attitude.roll .. yawspeed (FRD w.r.t. NED, rad, rad/s),
  ``rec[REC_IMU:+13]`` = HighresImu.xacc .. temperature (FRD; m/s^2, rad/s, gauss, hPa, -,
  m AMSL, degC).  Entries of a message that is not due are NaN.
* ``due`` (3,) bool: message ``i`` of :data:`shared.channels.MESSAGES` is sent this tick.
* ``active`` (``max(1, n_faults)``,) int64: SensorSet.faults_active (1/0 per fault, file
  order; the single entry of a fault-free scenario stays 0).
* return value: HighresImu.fields_updated (the bits refreshed this tick; it is what the
  record would carry, meaningful when ``due[2]``).
* ``mem.sent`` (23,) float64: SensorSet.sent (raw channels as sent, internal frames, NaN
  where nothing was sent); ``mem.ideal`` (23,): SensorSet.ideal.

Agreement with the Python reference (``tests/test_sensor_kernels.py``): every output, for
every fault kind and view kind, within 1e-12 relative, and the same discrete outputs
(messages sent, fields_updated, faults_active, NaN where nothing was sent).  The arithmetic is
a transcription in source order (no ``fastmath``: no reassociation, no FMA contraction);
the scalar helpers of :mod:`design.conventions` and :func:`plant_sim.sensors.wrap_pi` are
compiled from their own source, and the ideal channels, bias, noise, hold and the
magnetometer rotation of the ``psi_mag`` (MAG_HEADING) write-back
(:func:`plant_sim.kernels.mag_rotate`, which :func:`plant_sim.faults.view_set` calls too)
are :mod:`plant_sim.kernels` itself: no product goes through a BLAS.

Outside the reference's own domain the two part ways: a pressure <= 0 Pa read through the
``z_baro`` view (``(p / p0) ** (1 / 5.26)`` of a negative number) is a complex number in
Python and NaN here; no scenario value reaches it (garbage ranges and ISA pressures are
positive).

Random streams: :func:`sensor_memory` spawns from *copies* of the given seed sequences
(same entropy, spawn key and spawn count), so it does not consume them: the streams are
those a ``SensorSuite(scenario, noise_seed, fault_seed)`` built from the same objects now
would draw.  The draws cover ``scenario.n_ticks`` calls with ``t_us = tick * tick_us``;
calling :func:`sensor_step` more often than that raises ``IndexError``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numba import njit

from design.conventions import (
    PA_PER_HPA,
    altitude_from_pressure,
    heading_from_mag,
    pressure_from_altitude,
)
from shared.jit_cache import drop_stale, module_files
from plant_sim import kernels
from shared.channels import (
    ALIAS,
    BARO_ALT,
    MAG_HEADING,
    MESSAGES,
    N_RAW,
    RAW,
    RPRESSURE,
)
from shared.fault_spec import FAULT_KINDS
from plant_sim.kernels import Q_BX, Q_BY, Q_BZ, Q_HOME
from shared.scenario import Scenario
from plant_sim.sensors import SensorSuite, wrap_pi
from shared.records import N_REC, REC_ATT, REC_IMU, REC_LPN

# sensor_step has plant_sim.kernels' sensor kernels and the design.conventions /
# plant_sim.sensors functions compiled into its cache: drop it when one of them changed.
drop_stale(__file__, module_files("plant_sim.kernels", "design.conventions",
                                  "plant_sim.sensors"))

if TYPE_CHECKING:
    from plant_sim.faults import _ActiveFault

_NAN = math.nan

# --------------------------------------------------------------------------- codes
#: View kinds (shared.channels target views).
V_RAW, V_ALIAS, V_BARO, V_MAG = 0, 1, 2, 3
_VIEW_CODE = {RAW: V_RAW, ALIAS: V_ALIAS, BARO_ALT: V_BARO, MAG_HEADING: V_MAG}

#: Fault kinds, in plant_sim.faults.FAULT_KINDS order.
(K_BIAS, K_DRIFT, K_SINUSOID, K_STUCK, K_NOISE, K_SCALE, K_SPIKES, K_GARBAGE, K_DROPOUT,
 K_SLOW, K_DELAYED, K_INTERMITTENT) = range(12)
_KIND_CODE = {k: i for i, k in enumerate(FAULT_KINDS)}
assert list(FAULT_KINDS) == ["bias", "drift", "sinusoid", "stuck", "noise", "scale", "spikes",
                             "garbage", "dropout", "slow", "delayed", "intermittent"]

#: Columns of SensorMemory.f_int (per fault, int64).
(FI_KIND, FI_START_US, FI_END_US, FI_MSG, FI_SLOW_TICKS, FI_DELAY_TICKS, FI_PERIOD_US,
 FI_OFF_US, FI_N_VIEWS, FI_N_CHAN, FI_HAS_VALUE, FI_N_DRAWS) = range(12)
N_FI = 12
#: Columns of SensorMemory.f_par (per fault, float64): the kind's parameters.
FP_A, FP_B, FP_C = 0, 1, 2      # bias magnitude | drift rate | sinusoid amplitude, freq, phase
#                                 stuck value | noise sigma | scale factor | spikes prob, mag
N_FP = 3
#: Entries of SensorMemory.cfg (int64).
C_NOISY, C_CYCLE, C_N_HIST, C_N_FAULTS, C_N_ROWS = range(5)
N_CFG = 5
#: Entries of SensorMemory.counters (int64): noise rows used (the suite's call count).
CT_NOISE = 0
N_COUNTERS = 1
#: Kind parameters stored in f_par columns FP_A, FP_B, FP_C (in that order).
_PARAM_NAMES = {K_BIAS: ("magnitude",), K_DRIFT: ("rate",),
                K_SINUSOID: ("amplitude", "frequency_hz", "phase_rad"), K_STUCK: ("value",),
                K_NOISE: ("sigma",), K_SCALE: ("factor",), K_SPIKES: ("probability", "magnitude")}


class SensorMemory(NamedTuple):
    """Everything :func:`sensor_step` reads and the state it keeps (numpy arrays only).

    Fixed dtypes and dimensions whatever the scenario, so one compiled :func:`sensor_step`
    serves them all.  ``nf = max(1, n_faults)``; raw-channel vectors are in
    :data:`shared.channels.RAW_NAMES` order (internal frames and units).
    """

    # constants
    cfg: np.ndarray         # int64 (N_CFG,): C_NOISY 0/1, C_CYCLE, C_N_HIST, C_N_FAULTS, C_N_ROWS
    q: np.ndarray           # float64 (8,): plant_sim.kernels.sensor_params
    bias: np.ndarray        # float64 (23,): constant bias (raw units)
    sigma: np.ndarray       # float64 (23,): noise 1-sigma (raw units)
    noise: np.ndarray       # float64 (rows, 23): the suite's standard-normal rows (zeros(1, 23) if noiseless)
    pat_msg: np.ndarray     # bool (cycle, 3): messages due at tick % cycle
    pat_fresh: np.ndarray   # bool (cycle, 23): channels refreshed (and their message due)
    pat_bits: np.ndarray    # int64 (cycle,): fields_updated of the fresh channels
    msg_of: np.ndarray      # int64 (23,): message index of each channel
    is_imu: np.ndarray      # bool (23,): channel belongs to HIGHRES_IMU
    imu_bits: np.ndarray    # int64 (23,): HIGHRES_IMU.fields_updated bits of each channel
    f_int: np.ndarray       # int64 (nf, N_FI): per fault FI_* (times in us, periods in ticks)
    f_par: np.ndarray       # float64 (nf, N_FP): per fault FP_* (target units, s, Hz)
    view_kind: np.ndarray   # int64 (nf, 23): V_* of each scalar view of the target
    view_idx: np.ndarray    # int64 (nf, 23): raw channel of each view
    view_sign: np.ndarray   # float64 (nf, 23): sign of an alias view
    chan: np.ndarray        # int64 (nf, 23): raw channels of the target
    draws: np.ndarray       # float64 (nf, max draws): each fault's random draws, in draw order
    # state (mutated by sensor_step)
    counters: np.ndarray    # int64 (N_COUNTERS,)
    draw_pos: np.ndarray    # int64 (nf,): draws used per fault
    frozen: np.ndarray      # float64 (nf, 23): stuck (no value) onset values, per target channel
    frozen_set: np.ndarray  # bool (nf,): the onset values are taken
    hist: np.ndarray        # float64 (n_hist, 23): pre-fault values of the last ticks (ring)
    held: np.ndarray        # float64 (23,): last sent value of every channel
    sent: np.ndarray        # float64 (23,): SensorSet.sent of the last tick
    ideal: np.ndarray       # float64 (23,): SensorSet.ideal of the last tick
    # scratch (per tick)
    vals: np.ndarray        # float64 (23,): measured values (truth + bias + noise, then faults)
    fresh: np.ndarray       # bool (23,)
    dropped: np.ndarray     # bool (23,)
    due_mask: np.ndarray    # bool (23,): the channel's message is due
    msg_due: np.ndarray     # bool (3,)


# --------------------------------------------------------------------------- scalar helpers
# The reference's own functions, compiled from their source (one definition of each).
_altitude_from_pressure = njit(cache=True)(altitude_from_pressure)
_pressure_from_altitude = njit(cache=True)(pressure_from_altitude)
_heading_from_mag = njit(cache=True)(heading_from_mag)
_wrap_pi = njit(cache=True)(wrap_pi)


# --------------------------------------------------------------------------- scalar views
@njit(cache=True)
def view_get(kind: int, i: int, sign: float, vals: np.ndarray, q: np.ndarray, theta: float,
             phi: float) -> float:  # pragma: no cover (compiled)
    """:func:`plant_sim.faults.view_get`: one target scalar (target units) from raw ``vals``.

    ``kind`` a ``V_*`` code, ``i`` its raw channel (mag_x for V_MAG), ``sign`` of an alias;
    ``q`` the sensor constants (home altitude m AMSL, earth field ENU gauss); ``theta``,
    ``phi`` the true pitch and roll (rad, ENU/FLU) that level the magnetometer.
    """
    if kind == V_RAW:
        return vals[i]
    if kind == V_ALIAS:
        return sign * vals[i]
    if kind == V_BARO:
        return _altitude_from_pressure(vals[i]) - q[Q_HOME]
    return _heading_from_mag((vals[i], -vals[i + 1], -vals[i + 2]), theta, phi,
                             (q[Q_BX], q[Q_BY], q[Q_BZ]))


@njit(cache=True)
def view_set(kind: int, i: int, sign: float, vals: np.ndarray, q: np.ndarray, theta: float,
             phi: float, value: float) -> None:  # pragma: no cover (compiled)
    """:func:`plant_sim.faults.view_set`: write one target scalar back into ``vals``."""
    if kind == V_RAW:
        vals[i] = value
    elif kind == V_ALIAS:
        vals[i] = sign * value
    elif kind == V_BARO:
        vals[i] = _pressure_from_altitude(value + q[Q_HOME])
    else:
        if not math.isfinite(value):
            vals[i] = value
            vals[i + 1] = value
            vals[i + 2] = value
            return
        delta = value - view_get(kind, i, sign, vals, q, theta, phi)
        # Level, turn by -delta about the vertical, tilt back (see plant_sim.faults).
        n0, n1, n2 = kernels.mag_rotate(vals[i], -vals[i + 1], -vals[i + 2], theta, phi,
                                        delta)
        vals[i] = n0
        vals[i + 1] = -n1
        vals[i + 2] = -n2


# --------------------------------------------------------------------------- faults
# The helpers take arrays, not the memory tuple: every function typed with the whole
# SensorMemory costs about half a second more to compile.
@njit(cache=True)
def _take(draw_pos: np.ndarray, k: int, n: int,
          n_draws: int) -> int:  # pragma: no cover (compiled)
    """Index of the next ``n`` of the ``n_draws`` draws of fault ``k`` (advances it)."""
    p = draw_pos[k]
    if p + n > n_draws:
        raise IndexError("sensor_step: a fault's random draws are used up (more ticks than "
                         "the scenario has, or t_us off the tick grid)")
    draw_pos[k] = p + n
    return p


@njit(cache=True)
def _drop(fi: np.ndarray, chan: np.ndarray, msg_due: np.ndarray, fresh: np.ndarray,
          dropped: np.ndarray) -> None:  # pragma: no cover (compiled)
    """Dropout (fault row ``fi``): the message not sent, or the target's fields dropped."""
    if fi[FI_MSG] >= 0:
        msg_due[fi[FI_MSG]] = False
        return
    for c in range(fi[FI_N_CHAN]):
        fresh[chan[c]] = False
        dropped[chan[c]] = True


@njit(cache=True)
def _value_fault(fi: np.ndarray, fp: np.ndarray, vk: np.ndarray, vi: np.ndarray,
                 vs: np.ndarray, draws: np.ndarray, draw_pos: np.ndarray, k: int,
                 vals: np.ndarray, q: np.ndarray, t_us: int, theta: float,
                 phi: float) -> None:  # pragma: no cover (compiled)
    """Value fault ``k`` (bias, drift, sinusoid, stuck at a value, noise, scale, spikes,
    garbage) on each scalar view of its target, in view order, as the reference handlers.

    ``fi``, ``fp``, ``vk``, ``vi``, ``vs``, ``draws``: the fault's rows of SensorMemory.
    One :func:`view_get` / :func:`view_set` call site for all kinds: each is compiled with
    the magnetometer branch, and repeating them per kind multiplies the compile time.
    """
    kind, nv = fi[FI_KIND], fi[FI_N_VIEWS]
    add = 0.0
    tau = (t_us - fi[FI_START_US]) * 1e-6
    if kind == K_BIAS:
        add = fp[FP_A]
    elif kind == K_DRIFT:
        add = fp[FP_A] * tau
    elif kind == K_SINUSOID:
        add = fp[FP_A] * math.sin(2.0 * math.pi * fp[FP_B] * tau + fp[FP_C])
    p = 0
    if kind == K_NOISE or kind == K_GARBAGE:
        p = _take(draw_pos, k, nv, fi[FI_N_DRAWS])
    elif kind == K_SPIKES:
        # Both numbers every sample, as the reference (the stream ignores the outcome).
        p = _take(draw_pos, k, 2 * nv, fi[FI_N_DRAWS])
    for j in range(nv):
        if kind == K_STUCK:
            new = fp[FP_A]
        elif kind == K_GARBAGE:
            new = draws[p + j]
        else:
            cur = view_get(vk[j], vi[j], vs[j], vals, q, theta, phi)
            if kind == K_NOISE:
                new = cur + fp[FP_A] * draws[p + j]
            elif kind == K_SCALE:
                new = cur * fp[FP_A]
            elif kind == K_SPIKES:
                if not draws[p + 2 * j] < fp[FP_A]:
                    continue
                new = cur + (fp[FP_B] if draws[p + 2 * j + 1] < 0.5 else -fp[FP_B])
            else:
                new = cur + add
        view_set(vk[j], vi[j], vs[j], vals, q, theta, phi, new)


# Inlined into sensor_step (numba IR): a second function typed with the whole memory
# tuple would cost seconds of compile time.
@njit(cache=True, inline="always")
def _apply_fault(mem: SensorMemory, k: int, tick: int, t_us: int, theta: float,
                 phi: float) -> None:  # pragma: no cover (compiled)
    """Fault ``k`` (active at ``t_us``) on ``mem.vals/fresh/dropped/msg_due``.

    The handlers of :class:`plant_sim.faults.FaultInjector`, one branch per kind.
    """
    fi = mem.f_int[k]
    kind = fi[FI_KIND]
    vals = mem.vals
    if kind == K_STUCK and fi[FI_HAS_VALUE] == 0:
        if not mem.frozen_set[k]:
            for c in range(fi[FI_N_CHAN]):
                mem.frozen[k, c] = vals[mem.chan[k, c]]
            mem.frozen_set[k] = True
        for c in range(fi[FI_N_CHAN]):
            vals[mem.chan[k, c]] = mem.frozen[k, c]
    elif kind <= K_GARBAGE:
        _value_fault(fi, mem.f_par[k], mem.view_kind[k], mem.view_idx[k], mem.view_sign[k],
                     mem.draws[k], mem.draw_pos, k, vals, mem.q, t_us, theta, phi)
    elif kind == K_DROPOUT:
        _drop(fi, mem.chan[k], mem.msg_due, mem.fresh, mem.dropped)
    elif kind == K_SLOW:
        if tick % fi[FI_SLOW_TICKS] == 0:
            return
        if fi[FI_MSG] >= 0:
            mem.msg_due[fi[FI_MSG]] = False
            return
        for c in range(fi[FI_N_CHAN]):
            mem.fresh[mem.chan[k, c]] = False
    elif kind == K_DELAYED:
        n_hist = mem.cfg[C_N_HIST]
        row = (tick - min(fi[FI_DELAY_TICKS], n_hist - 1)) % n_hist
        for c in range(fi[FI_N_CHAN]):
            i = mem.chan[k, c]
            vals[i] = mem.hist[row, i]
    else:  # K_INTERMITTENT
        if (t_us - fi[FI_START_US]) % fi[FI_PERIOD_US] < fi[FI_OFF_US]:
            _drop(fi, mem.chan[k], mem.msg_due, mem.fresh, mem.dropped)


# --------------------------------------------------------------------------- the tick
# Without reference counting (numba's ``_nrt=False``): numba increfs every array of a tuple
# argument on entry and decrefs it on exit (atomic NRT_incref / NRT_decref calls), about
# 0.5 us a tick for the 31 arrays of SensorMemory.  The caller owns mem and the outputs for
# the whole call and nothing here allocates or keeps a reference.  (Callees compiled from
# here inherit the flag; they allocate nothing either -- numba refuses to compile an
# allocation without NRT, so that cannot slip in unnoticed.)
@njit(cache=True, _nrt=False)
def sensor_step(tick: int, t_us: int, x: np.ndarray, U: np.ndarray, mem: SensorMemory,
                rec: np.ndarray, due: np.ndarray,
                active: np.ndarray) -> int:  # pragma: no cover (compiled)
    """One tick of :meth:`plant_sim.sensors.SensorSuite.measure`, compiled.

    Parameters
    ----------
    tick, t_us : tick index and its simulation time (us, ``tick * tick_us``).
    x : (12,) float64 C-contiguous true state, ENU/FLU, SI.
    U : (4,) float64 generalised input acting at ``t_us`` (N, N, N, N m).
    mem : :func:`sensor_memory` (its state arrays are advanced).
    rec : (N_REC,) float64, written: the due records (module docstring), NaN elsewhere.
    due : (3,) bool, written: message sent this tick (MESSAGES order).
    active : (max(1, n_faults),) int64, written: faults_active.

    Returns HighresImu.fields_updated of this tick.  Call once per tick, in tick order
    (the noise rows and fault draws are consumed in call order, as in the reference).
    """
    cfg = mem.cfg
    noisy = cfg[C_NOISY] != 0
    if noisy:
        r = mem.counters[CT_NOISE]
        if r >= cfg[C_N_ROWS]:
            raise IndexError("sensor_step: noise rows used up (more ticks than the scenario has)")
        mem.counters[CT_NOISE] = r + 1
        noise = mem.noise[r]
    else:
        noise = mem.noise[0]
    ph = tick % cfg[C_CYCLE]
    msg_due, fresh, due_mask = mem.msg_due, mem.fresh, mem.due_mask
    for m in range(3):
        msg_due[m] = mem.pat_msg[ph, m]
    for i in range(N_RAW):
        fresh[i] = mem.pat_fresh[ph, i]
        due_mask[i] = msg_due[mem.msg_of[i]]
    bits = mem.pat_bits[ph]
    n_faults = cfg[C_N_FAULTS]
    faulty = False
    for k in range(n_faults):
        if mem.f_int[k, FI_START_US] <= t_us < mem.f_int[k, FI_END_US]:
            faulty = True
    vals = mem.vals
    kernels.sensor_values(x, U, mem.q, mem.bias, mem.sigma, noise, noisy, mem.ideal, vals)
    n_hist = cfg[C_N_HIST]
    if n_hist > 1:
        # Element loops, not slice assignments: numba's generic setitem compiles slowly.
        h0 = tick % n_hist
        for h in range(n_hist):
            if tick == 0 or h == h0:    # before t = 0 the first sample stands in
                for i in range(N_RAW):
                    mem.hist[h, i] = vals[i]
    for k in range(active.shape[0]):
        active[k] = 0
    if faulty:
        theta, phi = x[4], x[5]
        for i in range(N_RAW):
            mem.dropped[i] = False
        for k in range(n_faults):
            if mem.f_int[k, FI_START_US] <= t_us < mem.f_int[k, FI_END_US]:
                active[k] = 1
                _apply_fault(mem, k, tick, t_us, theta, phi)
        bits = 0
        for i in range(N_RAW):
            due_mask[i] = msg_due[mem.msg_of[i]]
            fresh[i] = fresh[i] and due_mask[i] and not mem.dropped[i]
            if fresh[i]:
                bits += mem.imu_bits[i]
    sent = mem.sent
    kernels.hold_and_send(vals, fresh, due_mask, mem.held, sent)
    if faulty:
        # No fields_updated bitmask outside HIGHRES_IMU: NaN says "no data" there.
        for i in range(N_RAW):
            if mem.dropped[i] and not mem.is_imu[i]:
                sent[i] = _NAN
    for m in range(3):
        due[m] = msg_due[m]
    for j in range(N_REC):
        rec[j] = _NAN
    s = sent
    if msg_due[0]:
        o = REC_LPN
        rec[o], rec[o + 1], rec[o + 2] = s[1], s[0], -s[2]
        rec[o + 3], rec[o + 4], rec[o + 5] = s[4], s[3], -s[5]
    if msg_due[1]:
        o = REC_ATT
        rec[o], rec[o + 1], rec[o + 2] = s[8], -s[7], _wrap_pi(math.pi / 2.0 - s[6])
        rec[o + 3], rec[o + 4], rec[o + 5] = s[9], s[10], s[11]
    if msg_due[2]:
        o = REC_IMU
        for j in range(9):
            rec[o + j] = s[12 + j]
        p = s[RPRESSURE]
        rec[o + 9] = p / PA_PER_HPA
        rec[o + 10] = 0.0
        rec[o + 11] = _altitude_from_pressure(p) if p > 0.0 else _NAN
        rec[o + 12] = s[22]
    return bits


# --------------------------------------------------------------------------- load time
def _copy_seed(ss: np.random.SeedSequence) -> np.random.SeedSequence:
    """A seed sequence in the same state (spawning from it leaves ``ss`` untouched)."""
    return np.random.SeedSequence(ss.entropy, spawn_key=ss.spawn_key, pool_size=ss.pool_size,
                                  n_children_spawned=ss.n_children_spawned)


def _fault_draws(f: _ActiveFault, kind: int, n_active: int) -> np.ndarray:
    """All random draws of fault ``f`` over ``n_active`` active ticks, in draw order.

    The reference draws per active tick and view ``standard_normal()`` (noise),
    ``random(2)`` (spikes) or ``uniform(lo, hi)`` (garbage, ``f.ranges`` per view); numpy's
    bulk calls give the same numbers in the same order (``tests/test_sensor_kernels.py``
    compares them with the scalar calls).
    """
    nv = len(f.target.views)
    if kind == K_NOISE:
        return f.rng.standard_normal(n_active * nv)
    if kind == K_SPIKES:
        return f.rng.random(n_active * nv * 2)
    if kind == K_GARBAGE:
        lo = np.array([r[0] for r in f.ranges])
        hi = np.array([r[1] for r in f.ranges])
        return f.rng.uniform(lo, hi, (n_active, nv)).reshape(-1)
    return np.zeros(0)


def sensor_memory(scenario: Scenario, noise_seed: np.random.SeedSequence,
                  fault_seed: np.random.SeedSequence) -> SensorMemory:
    """Memory of :func:`sensor_step` for ``scenario``, with every random draw of the run.

    Built from a :class:`~plant_sim.sensors.SensorSuite` of the same scenario and (copied)
    seeds: its constants, refresh pattern, fault windows and parameters, its noise generator
    (``ceil(n_ticks / 1024)`` blocks of ``standard_normal((1024, 23))``, as it draws them)
    and each fault's child generator (draws for its active ticks
    ``start_us <= tick * tick_us < end_us``, ``tick < n_ticks``).
    """
    suite = SensorSuite(scenario, _copy_seed(noise_seed), _copy_seed(fault_seed))
    n_ticks, tick_us = scenario.n_ticks, scenario.rates.tick_us
    faults = suite.faults.faults
    n_faults = len(faults)
    nf = max(1, n_faults)

    if suite._noisy:
        n_blocks = -(-n_ticks // suite._BLOCK)
        noise = np.concatenate([suite.rng.standard_normal((suite._BLOCK, N_RAW))
                                for _ in range(max(1, n_blocks))])
    else:
        noise = np.zeros((1, N_RAW))
    cycle = suite._cycle
    pat_msg = np.array([p[0] for p in suite._pattern], dtype=np.bool_).reshape(cycle, 3)
    pat_fresh = np.array([p[2] for p in suite._pattern], dtype=np.bool_).reshape(cycle, N_RAW)
    pat_bits = np.array([p[3] for p in suite._pattern], dtype=np.int64)
    n_hist = 1 if suite._hist is None else len(suite._hist)

    f_int = np.zeros((nf, N_FI), dtype=np.int64)
    f_int[:, FI_MSG] = -1
    f_par = np.zeros((nf, N_FP))
    view_kind = np.zeros((nf, N_RAW), dtype=np.int64)
    view_idx = np.zeros((nf, N_RAW), dtype=np.int64)
    view_sign = np.zeros((nf, N_RAW))
    chan = np.zeros((nf, N_RAW), dtype=np.int64)
    t_grid = np.arange(n_ticks, dtype=np.int64) * tick_us
    draws_of = []
    for k, f in enumerate(faults):
        kind, p = _KIND_CODE[f.spec.kind], f.p
        row = f_int[k]
        row[FI_KIND], row[FI_START_US], row[FI_END_US] = kind, f.start_us, f.end_us
        row[FI_MSG] = -1 if f.msg_index is None else f.msg_index
        row[FI_SLOW_TICKS], row[FI_DELAY_TICKS] = f.slow_period_ticks, f.delay_ticks
        if kind == K_INTERMITTENT:
            row[FI_PERIOD_US], row[FI_OFF_US] = f.period_us, f.off_us
        row[FI_N_VIEWS], row[FI_N_CHAN] = len(f.target.views), len(f.target.channels)
        for j, name in enumerate(_PARAM_NAMES.get(kind, ())):
            if p.get(name) is not None:
                f_par[k, j] = float(p[name])
        row[FI_HAS_VALUE] = 1 if kind == K_STUCK and p.get("value") is not None else 0
        for j, (vkind, i, sign) in enumerate(f.target.views):
            view_kind[k, j], view_idx[k, j], view_sign[k, j] = _VIEW_CODE[vkind], i, sign
        chan[k, :len(f.target.channels)] = f.target.channels
        n_active = int(np.count_nonzero((t_grid >= f.start_us) & (t_grid < f.end_us)))
        d = _fault_draws(f, kind, n_active)
        row[FI_N_DRAWS] = len(d)
        draws_of.append(d)
    draws = np.zeros((nf, max([1] + [len(d) for d in draws_of])))
    for k, d in enumerate(draws_of):
        draws[k, :len(d)] = d

    cfg = np.zeros(N_CFG, dtype=np.int64)
    cfg[C_NOISY], cfg[C_CYCLE], cfg[C_N_HIST] = int(suite._noisy), cycle, n_hist
    cfg[C_N_FAULTS], cfg[C_N_ROWS] = n_faults, len(noise)

    def vec(a: np.ndarray, dtype: type = np.float64) -> np.ndarray:
        return np.ascontiguousarray(a, dtype=dtype)

    return SensorMemory(
        cfg=cfg, q=vec(suite._q), bias=vec(suite.bias), sigma=vec(suite.sigma),
        noise=vec(noise), pat_msg=pat_msg, pat_fresh=pat_fresh, pat_bits=pat_bits,
        msg_of=vec(suite.msg_of, np.int64), is_imu=vec(suite.is_imu, np.bool_),
        imu_bits=vec(suite.bits, np.int64), f_int=f_int, f_par=f_par, view_kind=view_kind,
        view_idx=view_idx, view_sign=view_sign, chan=chan, draws=draws,
        counters=np.zeros(N_COUNTERS, dtype=np.int64), draw_pos=np.zeros(nf, dtype=np.int64),
        frozen=np.zeros((nf, N_RAW)), frozen_set=np.zeros(nf, dtype=np.bool_),
        hist=np.zeros((n_hist, N_RAW)), held=np.full(N_RAW, _NAN), sent=np.full(N_RAW, _NAN),
        ideal=np.full(N_RAW, _NAN), vals=np.zeros(N_RAW), fresh=np.zeros(N_RAW, dtype=np.bool_),
        dropped=np.zeros(N_RAW, dtype=np.bool_), due_mask=np.zeros(N_RAW, dtype=np.bool_),
        msg_due=np.zeros(len(MESSAGES), dtype=np.bool_))


def measure(mem: SensorMemory, tick: int, t_us: int, x: np.ndarray,
            U: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    """Python convenience around :func:`sensor_step`: ``(rec, due, fields_updated, active)``.

    ``x`` (12,) true state ENU/FLU SI and ``U`` (4,) input (N, N m) are copied to
    C-contiguous float64; the outputs are fresh arrays (``mem.sent`` holds SensorSet.sent).
    """
    rec = np.empty(N_REC)
    due = np.zeros(len(MESSAGES), dtype=np.bool_)
    active = np.zeros(max(1, int(mem.cfg[C_N_FAULTS])), dtype=np.int64)
    bits = sensor_step(int(tick), int(t_us), np.ascontiguousarray(x, dtype=np.float64),
                       np.ascontiguousarray(U, dtype=np.float64), mem, rec, due, active)
    return rec, due, int(bits), active
