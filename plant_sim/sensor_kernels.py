"""Compiled (numba) sensor tick: ideal channels, bias, noise, every fault kind, hold, records.

This is the plant's one implementation of its sensors and faults.
:class:`plant_sim.sensors.SensorSuite` (the plant process, :class:`PlantSession`) and the
compiled engine (``tools/loop_kernel.py``, from inside its own ``@njit`` loop) both call
:func:`sensor_step`::

    mem = sensor_memory(scenario, noise_seed, fault_seed)       # once, at load time
    bits = sensor_step(tick, t_us, x, U, mem, rec, due, active)  # per control tick

Per tick (``tick`` counts from 0, ``t_us = tick * tick_us``):

1. ``vals = ideal(x, U) + bias + sigma * n`` (:func:`plant_sim.kernels.sensor_values`;
   ``n`` a row of standard normals, raw units of :mod:`shared.channels`);
2. the refresh pattern of the tick (``tick % cycle``): messages due, channels fresh;
3. every fault whose window ``[start_us, end_us)`` holds ``t_us``, in file order, each on
   the output of the previous one (:func:`_apply_fault`; kinds and their effect:
   :mod:`plant_sim.faults`);
4. sample-and-hold: ``held[fresh] = vals[fresh]``; ``sent = held`` where the message is due,
   NaN elsewhere; a *dropped* field outside HIGHRES_IMU (no fields_updated bitmask) is NaN;
5. the due records in wire frames and units (below).

:func:`sensor_memory` prepares everything that is not per-tick arithmetic, including every
random number of the run (the noise rows, and per fault the draws of its child stream:
:func:`plant_sim.faults.fault_tables`); :func:`sensor_step` then does a fixed amount of work
per tick and allocates nothing.

Outputs:

* ``rec`` (``N_REC``,) float64 (layout :mod:`shared.records`): ``rec[REC_LPN:+6]`` =
  LocalPositionNed.x .. vz (NED, m, m/s), ``rec[REC_ATT:+6]`` = Attitude.roll .. yawspeed
  (FRD w.r.t. NED, rad, rad/s), ``rec[REC_IMU:+13]`` = HighresImu.xacc .. temperature (FRD;
  m/s^2, rad/s, gauss, hPa, -, m AMSL, degC).  Entries of a message not due are NaN.
* ``due`` (3,) bool: message ``i`` of :data:`shared.channels.MESSAGES` is sent this tick.
* ``active`` (``max(1, n_faults)``,) int64: 1/0 per fault (window open, file order).
* return value: HighresImu.fields_updated (bits of the fields refreshed this tick).
* ``mem.sent`` (23,): the raw channels as sent (internal frames, NaN where nothing was
  sent); ``mem.ideal`` (23,): the noise-free, fault-free values.

Wire frames: LOCAL_POSITION_NED north = y, east = x, down = -z (m); vx = v, vy = u,
vz = -w (m/s).  ATTITUDE roll = phi, pitch = -theta, yaw = wrap(pi/2 - psi) in [-pi, pi)
(rad), rates FRD.  HIGHRES_IMU abs_pressure = p / 100 (hPa), pressure_alt = ISA altitude
of p (m AMSL; NaN for p <= 0), diff_pressure 0.

No ``fastmath`` (no reassociation, no FMA contraction); the scalar helpers of
:mod:`design.conventions` are compiled from their own source.  A pressure <= 0 Pa read
through the ``z_baro`` view gives NaN (no scenario value reaches it: garbage ranges and ISA
pressures are positive).

Random streams: :func:`sensor_memory` spawns from *copies* of the given seed sequences (same
entropy, spawn key and spawn count), so it does not consume them.  The draws cover
``scenario.n_ticks`` calls with ``t_us = tick * tick_us``; calling :func:`sensor_step` more
often than that raises ``IndexError``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from design.conventions import (
    PA_PER_HPA,
    altitude_from_pressure,
    heading_from_mag,
    pressure_from_altitude,
)
from plant_sim import kernels
from plant_sim.faults import (
    FI_DELAY_TICKS,
    FI_END_US,
    FI_HAS_VALUE,
    FI_KIND,
    FI_MSG,
    FI_N_CHAN,
    FI_N_DRAWS,
    FI_N_VIEWS,
    FI_OFF_US,
    FI_PERIOD_US,
    FI_START_US,
    FP_A,
    FP_B,
    FP_C,
    K_BIAS,
    K_DELAYED,
    K_DRIFT,
    K_DROPOUT,
    K_GARBAGE,
    K_LOSS,
    K_NOISE,
    K_SCALE,
    K_SINUSOID,
    K_SLOW,
    K_SPIKES,
    K_STUCK,
    V_ALIAS,
    V_BARO,
    V_RAW,
    fault_tables,
)
from plant_sim.kernels import Q_BX, Q_BY, Q_BZ, Q_HOME
from shared.channels import (
    HIGHRES_IMU,
    MESSAGES,
    MSG_INDEX,
    N_RAW,
    RAW_CHANNELS,
    RPRESSURE,
)
from shared.jit_cache import drop_stale, module_files
from shared.records import N_REC, REC_ATT, REC_IMU, REC_LPN
from shared.scenario import Scenario

# sensor_step has plant_sim.kernels' sensor kernels, the design.conventions helpers and the
# codes of plant_sim.faults / shared.records compiled into its cache: drop it when one of
# them changed.
drop_stale(__file__, module_files("plant_sim.kernels", "design.conventions", "plant_sim.faults",
                                  "shared.records", "shared.channels"))

_NAN = math.nan
_TWO_PI = 2.0 * math.pi

#: Entries of SensorMemory.cfg (int64).
C_NOISY, C_CYCLE, C_N_HIST, C_N_FAULTS, C_N_ROWS = range(5)
N_CFG = 5
#: Entries of SensorMemory.counters (int64): noise rows used (the tick count).
CT_NOISE = 0
N_COUNTERS = 1
#: Noise rows drawn per call of the noise generator (the stream is drawn block by block).
NOISE_BLOCK = 1024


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
    noise: np.ndarray       # float64 (rows, 23): standard-normal rows (zeros(1, 23) if noiseless)
    pat_msg: np.ndarray     # bool (cycle, 3): messages due at tick % cycle
    pat_fresh: np.ndarray   # bool (cycle, 23): channels refreshed (and their message due)
    pat_bits: np.ndarray    # int64 (cycle,): fields_updated of the fresh channels
    msg_of: np.ndarray      # int64 (23,): message index of each channel
    is_imu: np.ndarray      # bool (23,): channel belongs to HIGHRES_IMU
    imu_bits: np.ndarray    # int64 (23,): HIGHRES_IMU.fields_updated bits of each channel
    f_int: np.ndarray       # int64 (nf, N_FI): per fault FI_* (plant_sim.faults)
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
    sent: np.ndarray        # float64 (23,): raw channels sent at the last tick
    ideal: np.ndarray       # float64 (23,): noise-free, fault-free values of the last tick
    # scratch (per tick)
    vals: np.ndarray        # float64 (23,): measured values (truth + bias + noise, then faults)
    fresh: np.ndarray       # bool (23,)
    dropped: np.ndarray     # bool (23,)
    due_mask: np.ndarray    # bool (23,): the channel's message is due
    msg_due: np.ndarray     # bool (3,)


# --------------------------------------------------------------------------- scalar helpers
# design.conventions' own functions, compiled from their source (one definition of each).
_altitude_from_pressure = njit(cache=True)(altitude_from_pressure)
_pressure_from_altitude = njit(cache=True)(pressure_from_altitude)
_heading_from_mag = njit(cache=True)(heading_from_mag)


@njit(cache=True)
def wrap_pi(a: float) -> float:  # pragma: no cover (compiled)
    """An angle (rad) wrapped to [-pi, pi): ``(a + pi) mod 2 pi - pi`` (Python's modulo)."""
    return (a + math.pi) % _TWO_PI - math.pi


# --------------------------------------------------------------------------- scalar views
@njit(cache=True)
def view_get(kind: int, i: int, sign: float, vals: np.ndarray, q: np.ndarray, theta: float,
             phi: float) -> float:  # pragma: no cover (compiled)
    """One target scalar (target units) from the raw values ``vals``.

    raw: ``vals[i]``; alias: ``sign * vals[i]``; z_baro: ISA altitude of ``vals[i]`` (Pa)
    minus home (m); psi_mag: the tilt-compensated heading (rad, ENU, from east
    counter-clockwise) of the FRD field ``vals[i:i+3]`` (gauss), levelled with the true
    ``theta``, ``phi`` (:func:`design.conventions.heading_from_mag`).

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
    """Write one target scalar back into ``vals`` (the inverse of :func:`view_get`).

    z_baro: the ISA pressure of ``value + home`` (Pa); psi_mag: the body field turned about
    the vertical by the heading change (:func:`plant_sim.kernels.mag_rotate`: tilt, norm
    and noise kept); a non-finite heading writes itself into the three components.
    """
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
        # Level, turn by -delta about the vertical (the field seen from a vehicle
        # yawed by +delta), tilt back.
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
    """Value fault ``k`` on each scalar view ``v`` of its target, in view order.

    With ``tau = (t_us - start_us) 1e-6`` s and ``n``, ``h``, ``s``, ``g`` the fault's next
    draws: bias ``v + a``; drift ``v + a tau``; sinusoid ``v + a sin(2 pi f tau + phase)``;
    stuck at a value ``a``; noise ``v + sigma n``; scale ``v k``; spikes ``v +/- m`` when
    ``h < probability`` (``+`` when ``s < 0.5``); garbage ``g`` (uniform in its range).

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
        # Both numbers every sample (the stream does not depend on the outcome).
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

    stuck (no value): the target's raw values at onset, frozen; value faults:
    :func:`_value_fault`; dropout: the message not sent, or the fields not fresh and
    dropped; slow at ``r`` Hz: not fresh (message not sent) except at the first nominal
    refresh at or after each instant ``n / r`` s -- with the target's nominal refreshes
    every ``P = period_us`` (on multiples of P), the one tick with ``floor(t r) >
    floor((t - P) r)`` (t in s), stateless; delayed: the pre-fault values of
    ``delay_ticks`` ticks ago (the first tick's values stand in before t = 0);
    intermittent: dropout over the first ``off_us`` of each ``period_us`` since the onset;
    loss: dropout when the tick's draw is below the probability.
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
        r = mem.f_par[k, FP_A]
        if math.floor(t_us * r / 1e6) > math.floor((t_us - fi[FI_PERIOD_US]) * r / 1e6):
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
    elif kind == K_LOSS:
        # One draw per active tick, whatever the outcome (the stream ignores the rates).
        p = _take(mem.draw_pos, k, 1, fi[FI_N_DRAWS])
        if mem.draws[k, p] < mem.f_par[k, FP_A]:
            _drop(fi, mem.chan[k], mem.msg_due, mem.fresh, mem.dropped)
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
    """One tick of the sensor suite (steps 1-5 of the module docstring).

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
    (the noise rows and fault draws are consumed in call order).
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
        rec[o], rec[o + 1], rec[o + 2] = s[8], -s[7], wrap_pi(math.pi / 2.0 - s[6])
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


def refresh_pattern(scenario: Scenario) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(pat_msg, pat_fresh, pat_bits)`` over one cycle of the message and channel rates.

    At tick ``k`` message ``m`` is due when ``k % period(m) == 0`` and channel ``c`` is
    fresh when its own period divides ``k`` *and* its message is due; the pattern repeats
    every ``lcm`` of the periods (ticks).  ``pat_bits``: the fields_updated bits of the
    fresh channels.
    """
    rates = scenario.rates
    ch_period = [rates.period_ticks(c.rate_key) for c in RAW_CHANNELS]
    msg_period = [rates.period_ticks(m) for m in MESSAGES]
    msg_of = [MSG_INDEX[c.message] for c in RAW_CHANNELS]
    cycle = math.lcm(*ch_period, *msg_period)
    k = np.arange(cycle)[:, None]
    pat_msg = k % np.array(msg_period) == 0
    pat_fresh = (k % np.array(ch_period) == 0) & pat_msg[:, msg_of]
    bits = np.array([c.imu_bits for c in RAW_CHANNELS], dtype=np.int64)
    return (np.ascontiguousarray(pat_msg), np.ascontiguousarray(pat_fresh),
            (pat_fresh * bits).sum(axis=1).astype(np.int64))


def sensor_memory(scenario: Scenario, noise_seed: np.random.SeedSequence,
                  fault_seed: np.random.SeedSequence) -> SensorMemory:
    """Memory of :func:`sensor_step` for ``scenario``, with every random draw of the run.

    Noise: ``default_rng(noise_seed)``, ``ceil(n_ticks / NOISE_BLOCK)`` blocks of
    ``standard_normal((NOISE_BLOCK, 23))`` (row ``k`` is tick ``k``'s); faults:
    :func:`plant_sim.faults.fault_tables` with the fault seed.  Neither seed is consumed.
    """
    af, rates = scenario.airframe, scenario.rates
    n_ticks = scenario.n_ticks
    sigma = np.array([scenario.noise[c.noise_key] for c in RAW_CHANNELS], dtype=float)
    bias = np.array([scenario.bias.get(c.name, 0.0) for c in RAW_CHANNELS], dtype=float)
    noisy = bool(np.any(sigma > 0))
    if noisy:
        rng = np.random.default_rng(_copy_seed(noise_seed))
        n_blocks = max(1, -(-n_ticks // NOISE_BLOCK))
        noise = np.concatenate([rng.standard_normal((NOISE_BLOCK, N_RAW))
                                for _ in range(n_blocks)])
    else:
        noise = np.zeros((1, N_RAW))
    pat_msg, pat_fresh, pat_bits = refresh_pattern(scenario)
    ft = fault_tables(scenario.faults, scenario.duration_us, rates, n_ticks,
                      _copy_seed(fault_seed))
    nf = ft.f_int.shape[0]
    n_hist = ft.max_delay_ticks + 1

    cfg = np.zeros(N_CFG, dtype=np.int64)
    cfg[C_NOISY], cfg[C_CYCLE], cfg[C_N_HIST] = int(noisy), len(pat_bits), n_hist
    cfg[C_N_FAULTS], cfg[C_N_ROWS] = len(scenario.faults), len(noise)
    return SensorMemory(
        cfg=cfg,
        q=kernels.sensor_params(af, scenario.earth_field_enu_gauss, scenario.home_alt_m),
        bias=bias, sigma=sigma, noise=np.ascontiguousarray(noise), pat_msg=pat_msg,
        pat_fresh=pat_fresh, pat_bits=pat_bits,
        msg_of=np.array([MSG_INDEX[c.message] for c in RAW_CHANNELS], dtype=np.int64),
        is_imu=np.array([c.message == HIGHRES_IMU for c in RAW_CHANNELS], dtype=np.bool_),
        imu_bits=np.array([c.imu_bits for c in RAW_CHANNELS], dtype=np.int64),
        f_int=ft.f_int, f_par=ft.f_par, view_kind=ft.view_kind, view_idx=ft.view_idx,
        view_sign=ft.view_sign, chan=ft.chan, draws=ft.draws,
        counters=np.zeros(N_COUNTERS, dtype=np.int64), draw_pos=np.zeros(nf, dtype=np.int64),
        frozen=np.zeros((nf, N_RAW)), frozen_set=np.zeros(nf, dtype=np.bool_),
        hist=np.zeros((n_hist, N_RAW)), held=np.full(N_RAW, _NAN), sent=np.full(N_RAW, _NAN),
        ideal=np.full(N_RAW, _NAN), vals=np.zeros(N_RAW), fresh=np.zeros(N_RAW, dtype=np.bool_),
        dropped=np.zeros(N_RAW, dtype=np.bool_), due_mask=np.zeros(N_RAW, dtype=np.bool_),
        msg_due=np.zeros(len(MESSAGES), dtype=np.bool_))


def scratch_copy(mem: SensorMemory) -> SensorMemory:
    """A copy of ``mem`` (every array copied): for a warm-up call that must not advance it."""
    return SensorMemory(*[a.copy() for a in mem])
