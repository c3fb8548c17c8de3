"""Fault injection on what the plant sends (never on the true state).

Each fault has a target (:data:`shared.channels.TARGETS`), a kind, a window
``[start_s, end_s)`` in simulation time (``end_s`` omitted: to the end of the run) and the
parameters of its kind (:data:`FAULT_KINDS`, units of the target).  Several faults on one
target apply in file order, each to the output of the previous one.  Per tick the plant
computes every raw channel (truth + bias + noise), then applies every active fault: it
changes values, marks fields stale/dropped and suppresses messages.  The per-tick arithmetic
is compiled, once, in :mod:`plant_sim.sensor_kernels` (``_apply_fault``); this module holds
the vocabulary of that kernel (kind, view and column codes) and :func:`fault_tables`, which
turns a scenario's fault specs into the kernel's integer/float tables and pre-draws every
random number a fault will use (no numba here: importing this is cheap).

Kinds (time ``tau = t - start_s`` inside the window):

==============  ====================================  =====================================
kind            parameters (default)                  effect on each scalar of the target
==============  ====================================  =====================================
bias            magnitude                             ``+ magnitude`` (abrupt step)
drift           rate (unit/s)                         ``+ rate * tau`` (ramp)
sinusoid        amplitude, frequency_hz,              ``+ amplitude sin(2 pi f tau + phase)``
                phase_rad (0)
stuck           value (none)                          frozen at the raw value at onset, or
                                                      at ``value`` (target units) if given
noise           sigma                                 ``+ sigma N(0, 1)`` (extra noise)
scale           factor                                ``* factor``
spikes          probability, magnitude                with probability per sample,
                                                      ``+/- magnitude`` (random sign)
garbage         low, high (channel default range)     uniform random in ``[low, high]``
dropout         -                                     field dropped / message not sent
slow            rate_hz (any, 0 < rate_hz < the       refreshed only at the first nominal
                target's nominal rate)                refresh at or after each multiple of
                                                      ``1 / rate_hz`` s (simulation time)
delayed         delay_s (whole ticks)                 value measured ``delay_s`` earlier
intermittent    period_s, duty (0.5)                  dropout during the first
                                                      ``duty * period_s`` of each period
loss            probability                           dropout of each tick's sample with
                                                      ``probability``, independently
==============  ====================================  =====================================

``slow`` at a rate that does not divide the nominal one gives uneven gaps (each a whole
number of nominal periods, averaging ``1 / rate_hz``); at a divisor it is the regular
``nominal / rate_hz``-th refresh, on ticks that are multiples of it.  ``loss`` on a
message target drops the message, on a channel or group its fields (as ``dropout``).

Dropped and stale fields: in HIGHRES_IMU a stale or dropped field keeps its last sent value
and its ``fields_updated`` bits are clear; in LOCAL_POSITION_NED and ATTITUDE (no such
bitmask) a *dropped* field is sent as NaN and a *stale* (``slow``) one repeats its last
value.  On a message target, dropout/slow/intermittent suppress the message itself.
``delayed`` delays the values, not the stamp (a lagging sensor driver).

Value faults act on a target's *scalar views* (:data:`shared.channels.TARGETS`): a raw
channel, a sign-flipped alias (``p q r`` = FLU gyro), the barometric altitude ``z_baro``
(m above home, through the ISA) or the tilt-compensated magnetometer heading ``psi_mag``
(rad; written back by turning the body field about the vertical, tilt and norm kept).

Random streams: fault ``k`` draws from child ``k`` of the fault seed sequence (so adding a
fault never changes another's numbers): ``standard_normal()`` per view and active tick
(noise), ``random(2)`` (spikes: hit, sign -- both drawn whatever the outcome),
``uniform(lo, hi)`` (garbage) and ``random()`` per active tick (loss: drawn whether or not
the target is due that tick, so the stream does not depend on the rates).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from shared.channels import (
    ALIAS,
    BARO_ALT,
    MAG_HEADING,
    MESSAGE,
    MSG_INDEX,
    N_RAW,
    RAW,
    RAW_CHANNELS,
    TARGETS,
)
from shared.fault_spec import FAULT_KINDS, FaultSpec
from shared.scenario import Rates, nominal_rate_hz

# --------------------------------------------------------------------------- codes
#: View kinds of a target scalar (shared.channels target views).
V_RAW, V_ALIAS, V_BARO, V_MAG = 0, 1, 2, 3
VIEW_CODE = {RAW: V_RAW, ALIAS: V_ALIAS, BARO_ALT: V_BARO, MAG_HEADING: V_MAG}

#: Fault kinds, in shared.fault_spec.FAULT_KINDS order (value faults first, up to garbage).
(K_BIAS, K_DRIFT, K_SINUSOID, K_STUCK, K_NOISE, K_SCALE, K_SPIKES, K_GARBAGE, K_DROPOUT,
 K_SLOW, K_DELAYED, K_INTERMITTENT, K_LOSS) = range(13)
KIND_CODE = {k: i for i, k in enumerate(FAULT_KINDS)}
assert list(FAULT_KINDS) == ["bias", "drift", "sinusoid", "stuck", "noise", "scale", "spikes",
                             "garbage", "dropout", "slow", "delayed", "intermittent", "loss"]

#: Columns of the integer table (per fault, int64).  FI_PERIOD_US: intermittent's period,
#: or slow's nominal refresh period of the target.
(FI_KIND, FI_START_US, FI_END_US, FI_MSG, FI_DELAY_TICKS, FI_PERIOD_US,
 FI_OFF_US, FI_N_VIEWS, FI_N_CHAN, FI_HAS_VALUE, FI_N_DRAWS) = range(11)
N_FI = 11
#: Columns of the float table (per fault): the kind's parameters, in PARAM_NAMES order.
FP_A, FP_B, FP_C = 0, 1, 2
N_FP = 3
PARAM_NAMES = {K_BIAS: ("magnitude",), K_DRIFT: ("rate",),
               K_SINUSOID: ("amplitude", "frequency_hz", "phase_rad"), K_STUCK: ("value",),
               K_NOISE: ("sigma",), K_SCALE: ("factor",), K_SPIKES: ("probability", "magnitude"),
               K_SLOW: ("rate_hz",), K_LOSS: ("probability",)}


def view_garbage_range(view: tuple[str, int, float]) -> tuple[float, float]:
    """Default range of the 'garbage' fault for one scalar view (target units)."""
    kind, i, _ = view
    if kind == BARO_ALT:
        return (-100.0, 100.0)
    if kind == MAG_HEADING:
        return (-math.pi, math.pi)
    return RAW_CHANNELS[i].garbage_range


class FaultTables(NamedTuple):
    """The fault part of :class:`plant_sim.sensor_kernels.SensorMemory` (``nf = max(1, n)``)."""

    f_int: np.ndarray       # int64 (nf, N_FI): FI_* (times in us, periods in ticks)
    f_par: np.ndarray       # float64 (nf, N_FP): FP_* (target units, s, Hz)
    view_kind: np.ndarray   # int64 (nf, 23): V_* of each scalar view of the target
    view_idx: np.ndarray    # int64 (nf, 23): raw channel of each view (mag_x for V_MAG)
    view_sign: np.ndarray   # float64 (nf, 23): sign of an alias view
    chan: np.ndarray        # int64 (nf, 23): raw channels of the target
    draws: np.ndarray       # float64 (nf, max draws): each fault's random draws, in order
    max_delay_ticks: int    # longest delay (ticks): the history ring keeps this + 1 rows


def _draws(rng: np.random.Generator, kind: int, views: Sequence[tuple[str, int, float]],
           ranges: list[tuple[float, float]], n_active: int) -> np.ndarray:
    """Every random draw of one fault over its ``n_active`` active ticks, in draw order."""
    nv = len(views)
    if kind == K_NOISE:
        return rng.standard_normal(n_active * nv)
    if kind == K_SPIKES:
        return rng.random(n_active * nv * 2)
    if kind == K_GARBAGE:
        lo = np.array([r[0] for r in ranges])
        hi = np.array([r[1] for r in ranges])
        return rng.uniform(lo, hi, (n_active, nv)).reshape(-1)
    if kind == K_LOSS:
        return rng.random(n_active)
    return np.zeros(0)


def fault_tables(faults: Sequence[FaultSpec], duration_us: int, rates: Rates,
                 n_ticks: int, seed: np.random.SeedSequence) -> FaultTables:
    """Tables of ``faults`` (file order) for the compiled sensor tick, draws included.

    Windows in integer microseconds (``end_s`` None: ``duration_us``); ``delayed`` in
    control ticks; ``intermittent`` period and off time in us; ``slow``: its rate (Hz) and
    the target's nominal refresh period (us, :func:`shared.scenario.nominal_rate_hz`).
    Draws cover the active ticks ``start_us <= tick * tick_us < end_us``, ``tick < n_ticks``.
    ``seed`` is spawned from (``max(1, len(faults))`` children): pass a copy to keep it.
    """
    control_hz, tick_us = rates.control, rates.tick_us
    children = seed.spawn(max(1, len(faults)))
    nf = max(1, len(faults))
    f_int = np.zeros((nf, N_FI), dtype=np.int64)
    f_int[:, FI_MSG] = -1
    f_par = np.zeros((nf, N_FP))
    view_kind = np.zeros((nf, N_RAW), dtype=np.int64)
    view_idx = np.zeros((nf, N_RAW), dtype=np.int64)
    view_sign = np.zeros((nf, N_RAW))
    chan = np.zeros((nf, N_RAW), dtype=np.int64)
    t_grid = np.arange(n_ticks, dtype=np.int64) * tick_us
    draws_of = []
    for k, spec in enumerate(faults):
        target = TARGETS[spec.sensor]
        kind, p = KIND_CODE[spec.kind], spec.params
        row = f_int[k]
        start_us = round(spec.start_s * 1e6)
        end_us = duration_us if spec.end_s is None else round(spec.end_s * 1e6)
        row[FI_KIND], row[FI_START_US], row[FI_END_US] = kind, start_us, end_us
        if target.kind == MESSAGE:
            row[FI_MSG] = MSG_INDEX[target.message]
        if kind == K_SLOW:
            # Nominal refreshes fall on ticks that are multiples of this period.
            row[FI_PERIOD_US] = control_hz // nominal_rate_hz(spec.sensor, rates) * tick_us
        if kind == K_DELAYED:
            row[FI_DELAY_TICKS] = round(float(p["delay_s"]) * control_hz)
        if kind == K_INTERMITTENT:
            row[FI_PERIOD_US] = round(float(p["period_s"]) * 1e6)
            row[FI_OFF_US] = round(float(p["duty"]) * row[FI_PERIOD_US])
        row[FI_N_VIEWS], row[FI_N_CHAN] = len(target.views), len(target.channels)
        for j, name in enumerate(PARAM_NAMES.get(kind, ())):
            if p.get(name) is not None:
                f_par[k, j] = float(p[name])
        row[FI_HAS_VALUE] = 1 if kind == K_STUCK and p.get("value") is not None else 0
        for j, (vkind, i, sign) in enumerate(target.views):
            view_kind[k, j], view_idx[k, j], view_sign[k, j] = VIEW_CODE[vkind], i, sign
        chan[k, :len(target.channels)] = target.channels
        ranges = []
        if kind == K_GARBAGE:
            for v in target.views:
                lo, hi = view_garbage_range(v)
                ranges.append((lo if p.get("low") is None else float(p["low"]),
                               hi if p.get("high") is None else float(p["high"])))
        n_active = int(np.count_nonzero((t_grid >= start_us) & (t_grid < end_us)))
        d = _draws(np.random.default_rng(children[k]), kind, target.views, ranges, n_active)
        row[FI_N_DRAWS] = len(d)
        draws_of.append(d)
    draws = np.zeros((nf, max([1] + [len(d) for d in draws_of])))
    for k, d in enumerate(draws_of):
        draws[k, :len(d)] = d
    return FaultTables(f_int, f_par, view_kind, view_idx, view_sign, chan, draws,
                       int(f_int[:, FI_DELAY_TICKS].max()))
