"""Fault injection on what the plant sends (never on the true state).

Each fault has a target (:data:`shared.channels.TARGETS`), a kind, a window
``[start_s, end_s)`` in simulation time (``end_s`` omitted: to the end of the run) and the
parameters of its kind (:data:`FAULT_KINDS`, units of the target).  Several faults on one
target apply in file order, each to the output of the previous one.  Per tick the plant
computes every raw channel (truth + bias + noise), then calls :meth:`FaultInjector.apply`,
which changes values, marks fields stale/dropped and suppresses messages.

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
slow            rate_hz                               refreshed only at ``rate_hz``
delayed         delay_s                               value measured ``delay_s`` earlier
intermittent    period_s, duty (0.5)                  dropout during the first
                                                      ``duty * period_s`` of each period
==============  ====================================  =====================================

Dropped and stale fields: in HIGHRES_IMU a stale or dropped field keeps its last sent value
and its ``fields_updated`` bits are clear; in LOCAL_POSITION_NED and ATTITUDE (no such
bitmask) a *dropped* field is sent as NaN and a *stale* (``slow``) one repeats its last
value.  On a message target, dropout/slow/intermittent suppress the message itself.
``delayed`` delays the values, not the stamp (a lagging sensor driver).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from design.conventions import (
    altitude_from_pressure,
    heading_from_mag,
    pressure_from_altitude,
)
from shared.channels import (
    ALIAS,
    BARO_ALT,
    MAG_HEADING,
    MESSAGE,
    MSG_INDEX,
    RAW,
    RAW_CHANNELS,
    TARGETS,
    Target,
)
from shared.fault_spec import FaultSpec


@dataclass
class SensorContext:
    """What the derived views need besides the raw values (updated every tick).

    theta_rad, phi_rad : true pitch and roll (ENU/FLU) used to level the magnetometer.
    home_alt_m : altitude of the local origin (m AMSL).
    earth_field_enu_g : earth magnetic field (gauss, ENU).
    """

    theta_rad: float = 0.0
    phi_rad: float = 0.0
    home_alt_m: float = 0.0
    earth_field_enu_g: tuple[float, float, float] = (0.0, 0.2, -0.43)


# --------------------------------------------------------------------------- scalar views
def view_get(view: tuple[str, int, float], vals: list[float], ctx: SensorContext) -> float:
    """Value of one target scalar (target units) from the raw values."""
    kind, i, sign = view
    if kind == RAW:
        return vals[i]
    if kind == ALIAS:
        return sign * vals[i]
    if kind == BARO_ALT:
        return altitude_from_pressure(vals[i]) - ctx.home_alt_m
    if kind == MAG_HEADING:
        m_flu = np.array([vals[i], -vals[i + 1], -vals[i + 2]])
        return heading_from_mag(m_flu, ctx.theta_rad, ctx.phi_rad, ctx.earth_field_enu_g)
    raise ValueError(f"unknown view kind {kind!r}")


def view_set(view: tuple[str, int, float], vals: list[float], ctx: SensorContext,
             value: float) -> None:
    """Write one target scalar back into the raw values (inverse of :func:`view_get`)."""
    kind, i, sign = view
    if kind == RAW:
        vals[i] = value
    elif kind == ALIAS:
        vals[i] = sign * value
    elif kind == BARO_ALT:
        vals[i] = pressure_from_altitude(value + ctx.home_alt_m)
    elif kind == MAG_HEADING:
        if not math.isfinite(value):
            vals[i] = vals[i + 1] = vals[i + 2] = value
            return
        from plant_sim import kernels    # numba: loaded by the SensorSuite already

        delta = value - view_get(view, vals, ctx)
        # Level the body vector, turn it by -delta about the vertical (the field seen from a
        # vehicle yawed by +delta), tilt it back: only the heading changes, noise is kept.
        n0, n1, n2 = kernels.mag_rotate(vals[i], -vals[i + 1], -vals[i + 2], ctx.theta_rad,
                                        ctx.phi_rad, delta)
        vals[i], vals[i + 1], vals[i + 2] = n0, -n1, -n2
    else:
        raise ValueError(f"unknown view kind {kind!r}")


def view_garbage_range(view: tuple[str, int, float]) -> tuple[float, float]:
    """Default range of the 'garbage' fault for one scalar view (target units)."""
    kind, i, _ = view
    if kind == BARO_ALT:
        return (-100.0, 100.0)
    if kind == MAG_HEADING:
        return (-math.pi, math.pi)
    return RAW_CHANNELS[i].garbage_range


# --------------------------------------------------------------------------- runtime
class _ActiveFault:
    """Run-time state of one fault (window in integer microseconds, RNG, memory)."""

    def __init__(self, spec: FaultSpec, end_us: int, control_hz: int,
                 message_rates_hz: dict[str, int], rng: np.random.Generator) -> None:
        self.spec = spec
        self.target: Target = TARGETS[spec.sensor]
        self.start_us = round(spec.start_s * 1e6)
        self.end_us = end_us if spec.end_s is None else round(spec.end_s * 1e6)
        self.rng = rng
        self.p = spec.params
        self.msg_index = MSG_INDEX[self.target.message] if self.target.kind == MESSAGE else None
        self.frozen: list[float] | None = None
        self.slow_period_ticks = 0
        if spec.kind == "slow":
            self.slow_period_ticks = round(control_hz / float(spec.params["rate_hz"]))
        self.delay_ticks = 0
        if spec.kind == "delayed":
            self.delay_ticks = round(float(spec.params["delay_s"]) * control_hz)
        if spec.kind == "intermittent":
            self.period_us = round(float(spec.params["period_s"]) * 1e6)
            self.off_us = round(float(spec.params["duty"]) * self.period_us)
        if spec.kind == "garbage":
            self.ranges = []
            for v in self.target.views:
                lo, hi = view_garbage_range(v)
                lo = lo if spec.params.get("low") is None else float(spec.params["low"])
                hi = hi if spec.params.get("high") is None else float(spec.params["high"])
                self.ranges.append((lo, hi))

    def active(self, t_us: int) -> bool:
        return self.start_us <= t_us < self.end_us


class FaultInjector:
    """Applies a scenario's faults, tick by tick, to the raw values about to be sent.

    Parameters
    ----------
    faults : validated fault specs (file order).
    duration_us : run length (a fault with ``end_s`` None lasts until then).
    control_hz : tick rate (Hz); slow and delayed faults are counted in ticks.
    message_rates_hz : nominal rate of each sensor message (Hz).
    seed_sequence : parent seed; fault i draws from its own child stream, so adding a fault
        never changes the noise of the others.
    """

    def __init__(self, faults: Sequence[FaultSpec], duration_us: int, control_hz: int,
                 message_rates_hz: dict[str, int], seed_sequence: np.random.SeedSequence) -> None:
        children = seed_sequence.spawn(max(1, len(faults)))
        self.faults = [_ActiveFault(f, duration_us, control_hz, message_rates_hz,
                                    np.random.default_rng(children[k]))
                       for k, f in enumerate(faults)]
        self.max_delay_ticks = max((f.delay_ticks for f in self.faults), default=0)
        self._dispatch: dict[str, Callable[..., None]] = {
            "bias": self._additive, "drift": self._additive, "sinusoid": self._additive,
            "stuck": self._stuck, "noise": self._noise, "scale": self._scale,
            "spikes": self._spikes, "garbage": self._garbage, "dropout": self._dropout,
            "slow": self._slow, "delayed": self._delayed, "intermittent": self._intermittent,
        }

    def __len__(self) -> int:
        return len(self.faults)

    def any_active(self, t_us: int) -> bool:
        """True if at least one fault window contains ``t_us`` (cheap pre-check per tick)."""
        for f in self.faults:
            if f.start_us <= t_us < f.end_us:
                return True
        return False

    def apply(self, tick: int, t_us: int, vals: list[float], fresh: list[bool],
              dropped: list[bool], msg_due: list[bool], ctx: SensorContext,
              history: Callable[[int], list[float]] | None, active_out: list[int]) -> None:
        """Apply every fault active at ``t_us`` in place.

        Parameters
        ----------
        tick, t_us : tick index and its simulation time (us).
        vals : raw values (internal frames, see :mod:`shared.channels`), changed in place.
        fresh : per raw channel, True if refreshed this tick; cleared by slow/dropout.
        dropped : per raw channel, set by dropout/intermittent (NaN in messages without a
            fields_updated bitmask).
        msg_due : per message (:data:`shared.channels.MESSAGES`), cleared to suppress it.
        ctx : context of the derived views.
        history : ``history(n)`` gives the pre-fault raw values of ``n`` ticks ago.
        active_out : filled with 1/0 per fault (window active at ``t_us``).
        """
        for k, f in enumerate(self.faults):
            if f.start_us <= t_us < f.end_us:
                active_out[k] = 1
                self._dispatch[f.spec.kind](f, tick, t_us, vals, fresh, dropped, msg_due,
                                            ctx, history)
            else:
                active_out[k] = 0

    # Each handler has the same signature so that apply() is one table lookup.
    @staticmethod
    def _additive(f: _ActiveFault, tick: int, t_us: int, vals: list[float], fresh: list[bool],
                  dropped: list[bool], msg_due: list[bool], ctx: SensorContext,
                  history: Any) -> None:
        tau = (t_us - f.start_us) * 1e-6
        kind = f.spec.kind
        if kind == "bias":
            add = float(f.p["magnitude"])
        elif kind == "drift":
            add = float(f.p["rate"]) * tau
        else:
            add = float(f.p["amplitude"]) * math.sin(
                2.0 * math.pi * float(f.p["frequency_hz"]) * tau + float(f.p["phase_rad"]))
        for v in f.target.views:
            view_set(v, vals, ctx, view_get(v, vals, ctx) + add)

    @staticmethod
    def _stuck(f: _ActiveFault, tick: int, t_us: int, vals: list[float], fresh: list[bool],
               dropped: list[bool], msg_due: list[bool], ctx: SensorContext,
               history: Any) -> None:
        if f.p.get("value") is not None:
            for v in f.target.views:
                view_set(v, vals, ctx, float(f.p["value"]))
            return
        if f.frozen is None:
            f.frozen = [vals[i] for i in f.target.channels]
        for i, val in zip(f.target.channels, f.frozen):
            vals[i] = val

    @staticmethod
    def _noise(f: _ActiveFault, tick: int, t_us: int, vals: list[float], fresh: list[bool],
               dropped: list[bool], msg_due: list[bool], ctx: SensorContext,
               history: Any) -> None:
        sigma = float(f.p["sigma"])
        for v in f.target.views:
            view_set(v, vals, ctx, view_get(v, vals, ctx) + sigma * float(f.rng.standard_normal()))

    @staticmethod
    def _scale(f: _ActiveFault, tick: int, t_us: int, vals: list[float], fresh: list[bool],
               dropped: list[bool], msg_due: list[bool], ctx: SensorContext,
               history: Any) -> None:
        k = float(f.p["factor"])
        for v in f.target.views:
            view_set(v, vals, ctx, view_get(v, vals, ctx) * k)

    @staticmethod
    def _spikes(f: _ActiveFault, tick: int, t_us: int, vals: list[float], fresh: list[bool],
                dropped: list[bool], msg_due: list[bool], ctx: SensorContext,
                history: Any) -> None:
        prob, mag = float(f.p["probability"]), float(f.p["magnitude"])
        for v in f.target.views:
            # Draw both numbers every sample so the stream does not depend on the outcome.
            hit, sign = f.rng.random(2)
            if hit < prob:
                view_set(v, vals, ctx, view_get(v, vals, ctx) + (mag if sign < 0.5 else -mag))

    @staticmethod
    def _garbage(f: _ActiveFault, tick: int, t_us: int, vals: list[float], fresh: list[bool],
                 dropped: list[bool], msg_due: list[bool], ctx: SensorContext,
                 history: Any) -> None:
        for v, (lo, hi) in zip(f.target.views, f.ranges):
            view_set(v, vals, ctx, float(f.rng.uniform(lo, hi)))

    @staticmethod
    def _dropout(f: _ActiveFault, tick: int, t_us: int, vals: list[float], fresh: list[bool],
                 dropped: list[bool], msg_due: list[bool], ctx: SensorContext,
                 history: Any) -> None:
        if f.msg_index is not None:
            msg_due[f.msg_index] = False
            return
        for i in f.target.channels:
            fresh[i] = False
            dropped[i] = True

    @staticmethod
    def _slow(f: _ActiveFault, tick: int, t_us: int, vals: list[float], fresh: list[bool],
              dropped: list[bool], msg_due: list[bool], ctx: SensorContext,
              history: Any) -> None:
        if tick % f.slow_period_ticks == 0:
            return
        if f.msg_index is not None:
            msg_due[f.msg_index] = False
            return
        for i in f.target.channels:
            fresh[i] = False

    @staticmethod
    def _delayed(f: _ActiveFault, tick: int, t_us: int, vals: list[float], fresh: list[bool],
                 dropped: list[bool], msg_due: list[bool], ctx: SensorContext,
                 history: Callable[[int], list[float]] | None) -> None:
        assert history is not None
        old = history(f.delay_ticks)
        for i in f.target.channels:
            vals[i] = old[i]

    @staticmethod
    def _intermittent(f: _ActiveFault, tick: int, t_us: int, vals: list[float],
                      fresh: list[bool], dropped: list[bool], msg_due: list[bool],
                      ctx: SensorContext, history: Any) -> None:
        if (t_us - f.start_us) % f.period_us < f.off_us:
            FaultInjector._dropout(f, tick, t_us, vals, fresh, dropped, msg_due, ctx, history)
