"""Sensor models: true state -> raw channels (noise, bias, rates, faults) -> MAVLink records.

Per tick :meth:`SensorSuite.measure` computes every raw channel of
:mod:`shared.channels` from the true state (ideal value + constant bias + Gaussian
noise), applies the faults, works out which fields are fresh, holds or drops the others,
and packs the due messages into records whose fields are exactly the arguments of
pymavlink's ``*_encode`` (wire frames NED/FRD, MAVLink units):

* LOCAL_POSITION_NED: north = y, east = x, down = -z (m); vx = v, vy = u, vz = -w (m/s).
* ATTITUDE: roll = phi, pitch = -theta, yaw = wrap(pi/2 - psi) (rad); rates FRD (rad/s).
* HIGHRES_IMU: specific force FRD (m/s^2), gyro FRD (rad/s), mag FRD (gauss) of the fixed
  earth field rotated into the body, abs_pressure (hPa) and pressure_alt (m AMSL,
  = home_alt + z) through the ISA, temperature (deg C), diff_pressure 0 (no airspeed
  sensor, never flagged), fields_updated = bits of the fields refreshed in this message.

Time stamps are simulation time: time_boot_ms = t_us // 1000, time_usec = t_us.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from design.conventions import PA_PER_HPA, altitude_from_pressure
from shared.channels import (
    HIGHRES_IMU,
    MESSAGES,
    MSG_INDEX,
    N_RAW,
    RAW_CHANNELS,
    RPRESSURE,
)
from plant_sim.faults import FaultInjector, SensorContext
from shared.records import Attitude, HighresImu, LocalPositionNed
from shared.scenario import Scenario

# plant_sim.kernels (numba and the compiled functions: about 1 s to load, 5-6 s to compile on
# a cold cache) is imported at the first Plant / SensorSuite construction, not with this
# module: the plant process then opens its socket first (a peer that starts sending at once
# is buffered, not lost; a test waits only 1.5 s for that), and --help / --check stay fast.
# The compilation itself is eager (explicit signatures): nothing compiles inside the loop.
kernels: Any = None


def _load_kernels() -> None:
    global kernels
    if kernels is None:
        from plant_sim import kernels as k
        kernels = k

NAN = float("nan")
_TWO_PI = 2.0 * math.pi


class SensorSet(NamedTuple):
    """What the plant sends at one tick (a message is None when not sent this tick).

    ``sent`` holds the raw channels as sent (internal frames, :data:`shared.channels.RAW_NAMES`
    order; NaN where nothing was sent), ``ideal`` the noise-free, fault-free values and
    ``faults_active`` 1/0 per scenario fault (file order).
    """

    tick: int
    t_us: int
    local_position_ned: LocalPositionNed | None
    attitude: Attitude | None
    highres_imu: HighresImu | None
    sent: list[float]
    ideal: list[float]
    faults_active: list[int]


def wrap_pi(a: float) -> float:
    """Wrap an angle (rad) to [-pi, pi) (scalar fast path of design.conventions.wrap_pi)."""
    return (a + math.pi) % _TWO_PI - math.pi


def _sensor_params(scenario: Scenario) -> np.ndarray:
    _load_kernels()
    return kernels.sensor_params(scenario.airframe, scenario.earth_field_enu_gauss,
                                 scenario.home_alt_m)


def _as_vector(v: np.ndarray | list[float], n: int, what: str) -> np.ndarray:
    """``v`` as a C-contiguous float64 vector of at least ``n`` entries (kernels read n)."""
    a = np.ascontiguousarray(v, dtype=np.float64)
    if a.ndim != 1 or a.shape[0] < n:
        raise ValueError(f"{what} must be a vector of {n} numbers, got shape {a.shape}")
    return a


def ideal_channels(x: np.ndarray, U: np.ndarray, scenario: Scenario) -> list[float]:
    """Noise-free raw channels (:data:`shared.channels.RAW_NAMES` order) of a true state.

    Parameters
    ----------
    x : true state (12,), ENU/FLU, SI.
    U : generalised input (4,) acting at this instant (N, N, N, N m).
    scenario : gives the airframe, the earth field (gauss ENU) and home altitude (m AMSL).

    Position/velocity ENU (m, m/s); Euler angles ENU/FLU (rad); ATTITUDE rates FRD (rad/s);
    specific force FRD (m/s^2, :func:`design.vehicle.specific_force_body` flipped); gyro FRD
    (rad/s); earth field rotated into the body, FRD (gauss); ISA pressure (Pa) and
    temperature (degC) at ``home_alt_m + z``.  Compiled: :func:`plant_sim.kernels.ideal_into`
    (the same arithmetic as the former numpy version, bit for bit).
    """
    q = _sensor_params(scenario)
    out = np.empty(kernels.N_IDEAL)
    kernels.ideal_into(_as_vector(x, 12, "x"), _as_vector(U, 1, "U"), q, out)
    return out.tolist()


class SensorSuite:
    """All sensors of a scenario, with their noise streams, rates, holds and faults.

    Parameters
    ----------
    scenario : validated scenario.
    noise_seed, fault_seed : seed sequences of the noise and of the faults (independent
        streams: the same seed gives the same noise with or without faults).
    """

    _BLOCK = 1024  # noise rows drawn at once

    def __init__(self, scenario: Scenario, noise_seed: np.random.SeedSequence,
                 fault_seed: np.random.SeedSequence) -> None:
        _load_kernels()
        self.scenario = scenario
        rates = scenario.rates
        self.rng = np.random.default_rng(noise_seed)
        self.sigma = np.array([scenario.noise[c.noise_key] for c in RAW_CHANNELS], dtype=float)
        self.bias = np.array([scenario.bias.get(c.name, 0.0) for c in RAW_CHANNELS],
                             dtype=float)
        self._noisy = bool(np.any(self.sigma > 0))
        self._noise = np.zeros((0, N_RAW))
        self._ni = 0
        self.faults = FaultInjector(scenario.faults, scenario.duration_us, rates.control,
                                    {m: getattr(rates, m) for m in MESSAGES}, fault_seed)
        self.ctx = SensorContext(home_alt_m=scenario.home_alt_m,
                                 earth_field_enu_g=scenario.earth_field_enu_gauss)
        self.held = np.full(N_RAW, NAN)          # last sent value of every raw channel
        self.is_imu = np.array([c.message == HIGHRES_IMU for c in RAW_CHANNELS])
        self.bits = np.array([c.imu_bits for c in RAW_CHANNELS], dtype=np.int64)
        self.msg_of = np.array([MSG_INDEX[c.message] for c in RAW_CHANNELS])
        # The refresh pattern repeats every lcm of the periods: precompute it per phase.
        ch_period = [rates.period_ticks(c.rate_key) for c in RAW_CHANNELS]
        msg_period = [rates.period_ticks(m) for m in MESSAGES]
        self._cycle = math.lcm(*ch_period, *msg_period)
        self._pattern = []
        for k in range(self._cycle):
            due = [k % p == 0 for p in msg_period]
            due_mask = np.array([due[m] for m in self.msg_of])
            fresh = np.array([k % p == 0 for p in ch_period]) & due_mask
            self._pattern.append((due, due_mask, fresh, int(self.bits[fresh].sum())))
        n_hist = self.faults.max_delay_ticks + 1
        self._hist = np.zeros((n_hist, N_RAW)) if n_hist > 1 else None
        self._active = [0] * len(self.faults)
        # Compiled per-tick path (plant_sim.kernels): constants and work vectors.
        self._q = _sensor_params(scenario)
        self._ideal = np.empty(N_RAW)
        self._vals = np.empty(N_RAW)
        self._sent = np.empty(N_RAW)
        self._zero_row = np.zeros(N_RAW)

    def _noise_row(self) -> np.ndarray:
        if self._ni >= len(self._noise):
            self._noise = self.rng.standard_normal((self._BLOCK, N_RAW))
            self._ni = 0
        row = self._noise[self._ni]
        self._ni += 1
        return row

    def measure(self, tick: int, t_us: int, x: np.ndarray, U: np.ndarray) -> SensorSet:
        """Sensor set of tick ``tick`` at sim time ``t_us`` (us) for true state ``x``, input ``U``.

        ``x`` (12,) true state ENU/FLU SI, ``U`` (4,) generalised input (N, N m) acting at
        ``t_us``.  The numeric part runs compiled (:mod:`plant_sim.kernels`); faults, when a
        window is open, stay in Python (:mod:`plant_sim.faults`).
        """
        if (type(x) is not np.ndarray or type(U) is not np.ndarray or x.shape != (12,)
                or x.dtype != np.float64 or U.dtype != np.float64
                or not (x.flags.c_contiguous and U.flags.c_contiguous) or U.shape[0] < 1):
            x, U = _as_vector(x, 12, "x"), _as_vector(U, 1, "U")
        noisy = self._noisy
        noise = self._noise_row() if noisy else self._zero_row
        ideal_a, vals, sent = self._ideal, self._vals, self._sent
        msg_due, due_mask, fresh, bits = self._pattern[tick % self._cycle]
        active = self._active
        faulty = self.faults.any_active(t_us)
        hist = self._hist
        if not faulty and hist is None:
            # The usual tick: channels, bias, noise, hold and send in one compiled call.
            kernels.sensor_tick(x, U, self._q, self.bias, self.sigma, noise, noisy, fresh,
                                due_mask, self.held, ideal_a, vals, sent)
            if active and any(active):
                active[:] = [0] * len(active)
            return self._records(tick, t_us, sent.tolist(), ideal_a.tolist(), msg_due, bits)
        kernels.sensor_values(x, U, self._q, self.bias, self.sigma, noise, noisy, ideal_a, vals)
        if hist is not None:
            if tick == 0:
                hist[:] = vals          # before t = 0 the first sample stands in
            hist[tick % len(hist)] = vals
        dropped = None
        if faulty:
            self.ctx.theta_rad, self.ctx.phi_rad = float(x[4]), float(x[5])
            vl, fl, dl, msg_due = vals.tolist(), fresh.tolist(), [False] * N_RAW, list(msg_due)

            def history(n: int) -> list[float]:
                return hist[(tick - min(n, len(hist) - 1)) % len(hist)].tolist()

            self.faults.apply(tick, t_us, vl, fl, dl, msg_due, self.ctx,
                              history if hist is not None else None, active)
            vals = np.array(vl)
            dropped = np.array(dl)
            due_mask = np.array([msg_due[m] for m in self.msg_of])
            fresh = np.array(fl) & due_mask & ~dropped
            bits = int(self.bits[fresh].sum())
        elif active and any(active):
            active[:] = [0] * len(active)
        kernels.hold_and_send(vals, fresh, due_mask, self.held, sent)
        if dropped is not None:
            # No fields_updated bitmask outside HIGHRES_IMU: NaN says "no data" there.
            sent[dropped & ~self.is_imu] = NAN
        return self._records(tick, t_us, sent.tolist(), ideal_a.tolist(), msg_due, bits)

    def _records(self, tick: int, t_us: int, s: list[float], ideal: list[float],
                 msg_due: list[bool], bits: int) -> SensorSet:
        """The due messages' records (wire frames and units) from the sent raw values ``s``."""
        lpn = att = imu = None
        if msg_due[0]:
            lpn = LocalPositionNed(t_us // 1000, s[1], s[0], -s[2], s[4], s[3], -s[5])
        if msg_due[1]:
            att = Attitude(t_us // 1000, s[8], -s[7], wrap_pi(math.pi / 2.0 - s[6]),
                           s[9], s[10], s[11])
        if msg_due[2]:
            p = s[RPRESSURE]
            alt = altitude_from_pressure(p) if p > 0.0 else NAN
            imu = HighresImu(t_us, s[12], s[13], s[14], s[15], s[16], s[17], s[18], s[19], s[20],
                             p / PA_PER_HPA, 0.0, alt, s[22], bits)
        return SensorSet(tick, t_us, lpn, att, imu, s, ideal, list(self._active))
