"""Sensor suite: true state -> raw channels (noise, bias, rates, faults) -> MAVLink records.

A thin shell around the compiled sensor tick :func:`plant_sim.sensor_kernels.sensor_step`
(the one implementation of the ideal channels, noise, bias, every fault kind, the
sample-and-hold and the record packing; its docstring gives the steps, frames and units).
:class:`SensorSuite` owns the tick's memory (:class:`~plant_sim.sensor_kernels.SensorMemory`,
every random draw of the run included) and turns the packed outputs into the records whose
fields are exactly the arguments of pymavlink's ``*_encode`` (wire frames NED/FRD, MAVLink
units):

* LOCAL_POSITION_NED: north = y, east = x, down = -z (m); vx = v, vy = u, vz = -w (m/s).
* ATTITUDE: roll = phi, pitch = -theta, yaw = wrap(pi/2 - psi) (rad); rates FRD (rad/s).
* HIGHRES_IMU: specific force FRD (m/s^2), gyro FRD (rad/s), mag FRD (gauss) of the fixed
  earth field rotated into the body, abs_pressure (hPa) and pressure_alt (m AMSL,
  = home_alt + z) through the ISA, temperature (deg C), diff_pressure 0 (no airspeed
  sensor, never flagged), fields_updated = bits of the fields refreshed in this message.

Time stamps are simulation time: time_boot_ms = t_us // 1000, time_usec = t_us.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from shared.records import (
    N_REC,
    REC_ATT,
    REC_IMU,
    REC_LPN,
    Attitude,
    HighresImu,
    LocalPositionNed,
)
from shared.scenario import Scenario

# plant_sim.kernels / sensor_kernels (numba and the compiled functions: about 1 s to load,
# several seconds to compile on a cold cache) are imported at the first SensorSuite
# construction, not with this module: the plant process then opens its socket first (a peer
# that starts sending at once is buffered, not lost), and --help / --check stay fast.  The
# construction also makes the first compiled call (on a scratch copy of the memory), so
# nothing compiles inside the loop.
kernels: Any = None
sk: Any = None


def _load_kernels() -> None:
    global kernels, sk
    if sk is None:
        from plant_sim import kernels as k
        from plant_sim import sensor_kernels as s
        kernels, sk = k, s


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

    The compiled :func:`plant_sim.kernels.ideal_into` (its docstring has the equations), as
    :attr:`SensorSet.ideal` reports it.
    """
    _load_kernels()
    q = kernels.sensor_params(scenario.airframe, scenario.earth_field_enu_gauss,
                              scenario.home_alt_m)
    out = np.empty(kernels.N_IDEAL)
    kernels.ideal_into(_as_vector(x, 12, "x"), _as_vector(U, 1, "U"), q, out)
    return out.tolist()


class SensorSuite:
    """All sensors of a scenario, with their noise streams, rates, holds and faults.

    Parameters
    ----------
    scenario : validated scenario.
    noise_seed, fault_seed : seed sequences of the noise and of the faults (independent
        streams: the same seed gives the same noise with or without faults); not consumed.

    Attributes
    ----------
    mem : the compiled tick's memory (:func:`plant_sim.sensor_kernels.sensor_memory`).
    """

    def __init__(self, scenario: Scenario, noise_seed: np.random.SeedSequence,
                 fault_seed: np.random.SeedSequence) -> None:
        _load_kernels()
        self.scenario = scenario
        self.mem = sk.sensor_memory(scenario, noise_seed, fault_seed)
        self._rec = np.empty(N_REC)
        self._due = np.zeros(3, dtype=np.bool_)
        self._active = np.zeros(self.mem.f_int.shape[0], dtype=np.int64)
        self._n_faults = len(scenario.faults)
        # First call now (compiles or loads sensor_step), on a copy: the run starts afresh.
        sk.sensor_step(0, 0, np.zeros(12), np.zeros(4), sk.scratch_copy(self.mem), self._rec,
                       self._due, self._active)

    def measure(self, tick: int, t_us: int, x: np.ndarray, U: np.ndarray) -> SensorSet:
        """Sensor set of tick ``tick`` at sim time ``t_us = tick * tick_us`` (us).

        ``x`` (12,) true state ENU/FLU SI, ``U`` (4,) generalised input (N, N m) acting at
        ``t_us``.  Call once per tick, in tick order, at most ``scenario.n_ticks`` times (the
        noise rows and fault draws are consumed in call order; more raises ``IndexError``).
        """
        if (type(x) is not np.ndarray or type(U) is not np.ndarray or x.shape != (12,)
                or x.dtype != np.float64 or U.dtype != np.float64
                or not (x.flags.c_contiguous and U.flags.c_contiguous) or U.shape[0] < 1):
            x, U = _as_vector(x, 12, "x"), _as_vector(U, 1, "U")
        rec, due = self._rec, self._due
        bits = sk.sensor_step(tick, t_us, x, U, self.mem, rec, due, self._active)
        r = rec.tolist()
        lpn = att = imu = None
        if due[0]:
            lpn = LocalPositionNed(t_us // 1000, *r[REC_LPN:REC_LPN + 6])
        if due[1]:
            att = Attitude(t_us // 1000, *r[REC_ATT:REC_ATT + 6])
        if due[2]:
            imu = HighresImu(t_us, *r[REC_IMU:REC_IMU + 13], int(bits))
        return SensorSet(tick, t_us, lpn, att, imu, self.mem.sent.tolist(),
                         self.mem.ideal.tolist(), self._active[:self._n_faults].tolist())
